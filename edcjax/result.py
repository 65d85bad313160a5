"""What a simulation returns: one :class:`Result` type for both loops.

``Result.summary`` (:class:`Summary`) has one row per scenario; ``Result.trace``
(:class:`Trace`) one row per update (pulse or sample), or is ``None``
(``saveat=SaveAt(trace=False)``). Fields that one loop does not produce are ``None``
and are left out of the frames. :meth:`Result.to_pandas` gives either as a DataFrame.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = ["Result", "SaveAt", "Summary", "Trace"]


class SaveAt(NamedTuple):
    """What to keep: the summary always; the per-update trace if ``trace`` (default)."""

    trace: bool = True


class Summary(eqx.Module):
    """Per-scenario summary over the printing window (the updates after the settling).

    Attributes:
        deviation_rad: max |e_θ − mean(e_θ)| over the window: the print-quality metric.
        mean_position_error_rad: mean e_θ over the window (the constant offset, invisible
            in print).
        update_rate_Hz: average control-update rate over the window (pulses for the
            event-driven loop, 1/T_s for the time-driven one).
        status: :class:`~edcjax.status.Status` code (0 = ok).
        failed_at_update: first update at which the scenario failed (-1 if it did not).
        n_window_updates: updates that entered the window statistics.
        u_min_V, u_max_V: extremes of the applied voltage over the whole run.
        saturated_fraction: fraction of the window's updates at which the voltage limit
            clipped u.
        pulse_rate_Hz: encoder pulses per second over the window (time-driven loop).
        max_observer_error_rad: max |ê − e_θ| over the window (controllers with an observer).
        current_ripple_A: largest peak-to-peak current within a sample (switched PWM drive).
        missed_pulses: pulses that were not counted (time-driven loop; event-driven loop
            with pulse faults: the true pulses that produced no event).
        overruns: updates that were still running at the next release (whole run;
            update timing, issue 20).
        skipped_updates: releases that ran no law step: skipped, aborted or lost from the
            queue (whole run).
        late_outputs: outputs after t_j + fixed_delay_s (``policy="fixed"``; whole run).
        mean_delay_s, max_delay_s: release → output over the window's updates that
            produced an output (update timing).
        spurious_pulses: spurious events the encoder produced (whole run).
        rejected_pulses: events the plausibility window rejected (pulse-fault detection).
        corrected_pulses: count corrections by the detection (missed pulses assumed).

    For a failed scenario the statistics cover the window updates before the failure;
    they are finite, and the status says not to trust them.
    """

    deviation_rad: jnp.ndarray
    mean_position_error_rad: jnp.ndarray
    update_rate_Hz: jnp.ndarray
    status: jnp.ndarray
    failed_at_update: jnp.ndarray
    n_window_updates: jnp.ndarray
    u_min_V: jnp.ndarray
    u_max_V: jnp.ndarray
    saturated_fraction: jnp.ndarray
    pulse_rate_Hz: jnp.ndarray | None = None
    max_observer_error_rad: jnp.ndarray | None = None
    current_ripple_A: jnp.ndarray | None = None
    missed_pulses: jnp.ndarray | None = None
    overruns: jnp.ndarray | None = None
    skipped_updates: jnp.ndarray | None = None
    late_outputs: jnp.ndarray | None = None
    mean_delay_s: jnp.ndarray | None = None
    max_delay_s: jnp.ndarray | None = None
    spurious_pulses: jnp.ndarray | None = None
    rejected_pulses: jnp.ndarray | None = None
    corrected_pulses: jnp.ndarray | None = None


class Trace(eqx.Module):
    """Per-update trace, arrays of shape (..., n_updates); row k is update k = 1 … n.

    ``u_V`` is the voltage applied from update k (after the limit) until update k + 1
    (from t_k + τ with a computational delay; with update timing, the output of the latest
    update that ran by pulse k, acting from its output instant).

    Attributes:
        update: k = 1 … n (a pulse index for the event-driven loop, a sample index for the
            time-driven one).
        t_s: t_k.
        position_error_rad: the true e_θ = θ_r − θ at update k (eq. 5).
        omega_rad_s: ω at update k.
        u_V: the applied voltage.
        theta_rad: the nominal pulse angle k Δθ (event-driven).
        time_error_s: e_t = t_r − t_m at the pulse (eq. 4; event-driven). The true one
            (t_m = t): with clock drift, timer effects or pulse faults the controller's e_t
            differs.
        estimated_position_error_rad, estimated_omega_rad_s: the observer's corrected
            estimates at t_k (controllers with an observer).
        pulse_count, last_pulse_time_s, new_pulse: the encoder reading (time-driven).
        u_command_V: the controller's output before the limit.
        current_A: the armature current at t_k (time-driven).
        delay_s: release → output of update k; NaN where it produced no output (skipped,
            aborted, lost, or a row frozen after a failure; update timing, issue 20). The
            summary's mean/max delay count only the updates with an output, so stay finite.
        overrun: True at update k when update k overran: it was still running at the
            next release (f_k > t_(k+1), docs/timing.md §4), in both loops. The event-driven
            loop learns it only at that release and puts it back on row k after the scan.
            Event-driven: a spurious event's update has no row, so its overrun is counted
            in ``Summary.overruns`` but not flagged in the trace.
        reference_speed_rad_s: ω_r(θ_k), the reference speed at the pulse (a speed
            profile, docs/startup.md §2).
        phase: the start-up's phase of the row: 0 open loop, 1 time-domain closed loop,
            2 spatial (docs/startup.md §4); ``None`` outside a start-up.
    """

    update: jnp.ndarray
    t_s: jnp.ndarray
    position_error_rad: jnp.ndarray
    omega_rad_s: jnp.ndarray
    u_V: jnp.ndarray
    theta_rad: jnp.ndarray | None = None
    time_error_s: jnp.ndarray | None = None
    estimated_position_error_rad: jnp.ndarray | None = None
    estimated_omega_rad_s: jnp.ndarray | None = None
    pulse_count: jnp.ndarray | None = None
    last_pulse_time_s: jnp.ndarray | None = None
    new_pulse: jnp.ndarray | None = None
    u_command_V: jnp.ndarray | None = None
    current_A: jnp.ndarray | None = None
    delay_s: jnp.ndarray | None = None
    overrun: jnp.ndarray | None = None
    reference_speed_rad_s: jnp.ndarray | None = None
    phase: jnp.ndarray | None = None


def _columns(module) -> dict[str, np.ndarray]:
    return {name: np.asarray(getattr(module, name)) for name in module.__dataclass_fields__
            if getattr(module, name) is not None}


class Result(eqx.Module):
    """The result of :func:`edcjax.simulate`: ``summary``, ``trace`` (or None), and which
    loop produced it (``loop``: ``"event_driven"`` or ``"time_driven"``)."""

    summary: Summary
    trace: Trace | None
    loop: str = eqx.field(static=True, default="event_driven")

    @property
    def update_name(self) -> str:
        """What an update is: ``"pulse"`` or ``"sample"``."""
        return "pulse" if self.loop == "event_driven" else "sample"

    def summary_frame(self):
        """The summary as a pandas DataFrame, one row per scenario."""
        import pandas as pd

        from .status import status_message

        cols = {k: np.atleast_1d(v) for k, v in _columns(self.summary).items()}
        frame = pd.DataFrame(cols)
        frame["status_message"] = status_message(frame["status"].to_numpy())
        frame.index.name = "scenario"
        return frame

    def trace_frame(self, scenario: int | None = None):
        """The trace of one scenario as a pandas DataFrame, one row per update; the
        ``update`` column is named ``pulse`` or ``sample``."""
        import pandas as pd

        if self.trace is None:
            raise ValueError("this result has no trace; simulate with saveat=SaveAt(trace=True)")
        arrays = _columns(self.trace)
        if arrays["update"].ndim > 1:
            if scenario is None:
                raise ValueError("batched result: pass scenario=<index>")
            arrays = {k: v[scenario] for k, v in arrays.items()}
        arrays[self.update_name] = arrays.pop("update")
        return pd.DataFrame(arrays).set_index(self.update_name).reset_index()

    def to_pandas(self, which: str = "summary", scenario: int | None = None):
        """``"summary"`` (one row per scenario) or ``"trace"`` (one row per update)."""
        if which == "summary":
            return self.summary_frame()
        if which == "trace":
            return self.trace_frame(scenario)
        raise ValueError(f"to_pandas: which must be 'summary' or 'trace', got {which!r}")
