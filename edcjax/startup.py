"""Start-up from standstill (docs/startup.md §4, config keys §5).

- :class:`StartUp`: how the motor is started (strategy, first pulse, speed estimate,
  open-loop ramp, hand-over to the spatial loop, settling time before printing).
- :class:`StartupTrace`: one table of the whole run, one row per encoder pulse, with a
  ``phase`` column (0 open loop, 1 time-domain closed loop, 2 spatial) and a ``valid`` mask
  (the rows of a batch are padded to one length).
- :class:`StartupMetrics` and :func:`startup_metrics`: what a user reads off (§4), a pure
  function of a trace (traceable, vmappable).
- :func:`profile_metrics`: per speed change of a profile, from a spatial-loop result (§4).
- :func:`startup`: the run itself: :func:`edcjax.timedomain.time_domain_startup` (diffrax,
  §3) from rest to the hand-over pulse, then
  :func:`edcjax.spatial_profile.event_driven_profile` from its
  :class:`~edcjax.spatial_profile.SpatialStart` (§2) to the end of the window.

Choices where docs/startup.md leaves room (reported with the issue):

- The window ends ``print_s`` after t_print (t_print = the time the reference reaches ω_*
  plus ``settle_s``): for ``"edc"`` t_r at the end of the profile's last ramp; for
  ``"ramp"`` t_N + |ω_* − ω̂_N|/α (the re-anchored linear ramp, pulse N =
  ``open_loop_pulses``, ω̂_N the engine's estimate). Rows after t_end are not valid.
- The pulse counts of the fixed-length scans are sized on the host from the concrete
  leaves (the largest of a batch, +5 % and 4 pulses; ``StartupResult.window_covered``
  checks that the rows reached t_end), so :func:`startup` vmaps a batch itself and is not
  traceable under an outer ``jax.vmap``/``jit`` (the leaves must be concrete).
- The spatial part runs ``n_total − 3`` pulses (the hand-over is at pulse 3 at the
  earliest), masked by t_end; the time-domain part 1.5× the pulses the reference needs to
  reach handover_fraction · ω_*, so a scenario that has not handed over by then (a motor
  far slower than its reference) continues in the spatial loop from its last pulse.
- Currents at a pulse, just before and after the update: second order i = (u − kω)/R
  with u before/after; third order the state i(t_k); with a computational delay (or for
  the baseline, which updates at samples) the voltage does not switch at the pulse, so
  before = after and the switches at t_k + τ (or at the samples) are not rows. The peak
  current and voltage are not read off the rows alone: the time-domain engine reports each
  segment's extremes (t = 0+, the switches at the scheduled instants, 16 dense-output
  points inside, :data:`edcjax.timedomain.PEAK_POINTS`), the spatial part adds its pulses.
- The ``"ramp"`` strategy's α is the largest (ω_i² − ω_(i−1)²)/(2Θ_i) of the profile's
  ramps (for an S-curve its mean acceleration; the engine and the scipy reference agree).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["StartUp", "StartupMetrics", "StartupResult", "StartupTrace", "profile_metrics",
           "startup", "startup_metrics"]

BAND_FRACTION = 0.01
"""§4: the speed band, ±1 % of ω_*."""

SETTLE_FRACTION = 0.1
"""§4: a speed change has settled when |e_θ − e_θ,steady| stays within 10 % of its peak."""

STRATEGIES = ("edc", "ramp")
SPEED_ESTIMATES = ("accel", "period")


def _real(key, value):
    """A real number (not a bool), as a float; one-line ValueError naming ``startup.<key>``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"startup.{key} must be a number, got {value!r}")
    return float(value)


class StartUp(eqx.Module):
    """The start-up from standstill, docs/startup.md §4 (config table ``[startup]``, §5).

    At t = 0: θ = 0, ω = 0, i = 0, u = 0. Every field is static (a Python value): they
    choose the structure of the run (which strategy, how many open-loop pulses, when the
    spatial loop takes over), not a differentiable parameter.

    Attributes:
        strategy: ``"edc"``: the event-driven controller from the first pulse, tracking the
            scenario's profile from standstill (before the first pulse u = K_a a_r(0),
            clipped); ``"ramp"``: an open-loop voltage ramp u(t) = min(ramp_V_per_s · t,
            limit) until pulse ``open_loop_pulses``, then the event-driven controller on a
            linear ramp from ω̂ there to ω_* at the profile's acceleration, anchored there.
        first_pulse_fraction: f in (0, 1]: pulse 1 at f·Δθ, pulse k at (k − 1 + f)·Δθ.
            1 (default) is the worst case, a whole pulse distance.
        speed_estimate: ω̂_k from the pulse stamps: ``"accel"`` (default; the parabola
            through the last three pulses, the rest state counting as a pulse) or
            ``"period"`` (Δθ_k / T_k).
        ramp_V_per_s: slope of the open-loop ramp, > 0 (``"ramp"`` only).
        open_loop_pulses: pulse at which the controller starts, an integer ≥ 2 (the
            estimate needs two intervals; ``"ramp"`` only).
        handover_fraction: hand over to the spatial loop at the first pulse (≥ 3) with
            true ω ≥ handover_fraction · ω_*; > 0, ``math.inf``: never (the whole window in
            the time domain, the reference check of the hand-over).
        settle_s: printing starts settle_s ≥ 0 after the reference reaches ω_*.
    """

    strategy: str = eqx.field(static=True, default="edc")
    first_pulse_fraction: float = eqx.field(static=True, default=1.0)
    speed_estimate: str = eqx.field(static=True, default="accel")
    ramp_V_per_s: float = eqx.field(static=True, default=200.0)
    open_loop_pulses: int = eqx.field(static=True, default=2)
    handover_fraction: float = eqx.field(static=True, default=0.5)
    settle_s: float = eqx.field(static=True, default=0.2)

    def __check_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"startup.strategy must be one of {', '.join(STRATEGIES)}, "
                             f"got {self.strategy!r}")
        if self.speed_estimate not in SPEED_ESTIMATES:
            raise ValueError(f"startup.speed_estimate must be one of "
                             f"{', '.join(SPEED_ESTIMATES)}, got {self.speed_estimate!r}")
        f = _real("first_pulse_fraction", self.first_pulse_fraction)
        if not 0.0 < f <= 1.0:  # NaN fails too
            raise ValueError(f"startup.first_pulse_fraction must be in (0, 1], got {f}")
        r = _real("ramp_V_per_s", self.ramp_V_per_s)
        if not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"startup.ramp_V_per_s must be a finite number > 0, got {r}")
        n = self.open_loop_pulses
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
            raise ValueError(f"startup.open_loop_pulses must be an integer >= 2, got {n!r}")
        h = _real("handover_fraction", self.handover_fraction)
        if not h > 0.0:  # inf allowed: no hand-over; NaN fails
            raise ValueError(f"startup.handover_fraction must be > 0 (inf: no hand-over), got {h}")
        s = _real("settle_s", self.settle_s)
        if not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"startup.settle_s must be a finite number >= 0, got {s}")

    @property
    def hands_over(self) -> bool:
        """Whether the spatial loop takes over (``handover_fraction`` finite)."""
        return math.isfinite(float(self.handover_fraction))


# --- the trace and the metrics (§4) ---------------------------------------------------------


class StartupTrace(eqx.Module):
    """The whole start-up as one table, arrays of shape (..., n_rows); one row per pulse.

    A batch's rows are padded to one length: ``valid`` says which rows are pulses of the
    run (the valid rows come first, in pulse order, so row j is pulse j + 1 in every
    scenario of a batch up to its own count). Invalid rows hold finite filler and are
    ignored by :func:`startup_metrics` and left out of :meth:`StartupResult.to_pandas`.

    Attributes:
        pulse: k = 1, 2, … (pulse k at the true angle (k − 1 + f) Δθ, docs/startup.md §4).
        phase: 0 open loop (no controller update at the pulse), 1 time-domain closed loop
            (diffrax, docs/startup.md §3), 2 spatial loop (§2, after the hand-over).
        valid: the row is a pulse of the run (t_k within the window).
        t_s: the true pulse time t_k.
        theta_rad: the true pulse angle (k − 1 + f) Δθ.
        omega_rad_s: ω at t_k.
        current_before_A, current_after_A: the armature current just before and just after
            the update at pulse k (second order: i = (u − k ω)/R, eq. 1, jumps with u).
        u_before_V: the voltage acting just before pulse k (the open-loop ramp's value at
            t_k, or the previous update's output).
        u_V: the voltage acting from pulse k (after the limit).
        position_error_rad: e_θ,k = θ_r(t_k) − θ_k (true, eq. 5); 0 in the open loop, where
            no reference is tracked yet.
        reference_speed_rad_s: ω_r at the pulse (NaN where no reference is tracked yet).
        planned_speed_rad_s: the plan's speed at the pulse's *time*, ω_r(θ_r(t_k)):
            ``"edc"`` ``speed_at(angle_at(t_k))`` of the profile; ``"ramp"`` the re-anchored
            linear ramp min(ω̂_N + α (t_k − t_N), ω_*) (NaN before pulse N). For plots of
            speed against time; no gradient flows through it.
    """

    pulse: jnp.ndarray
    phase: jnp.ndarray
    valid: jnp.ndarray
    t_s: jnp.ndarray
    theta_rad: jnp.ndarray
    omega_rad_s: jnp.ndarray
    current_before_A: jnp.ndarray
    current_after_A: jnp.ndarray
    u_before_V: jnp.ndarray
    u_V: jnp.ndarray
    position_error_rad: jnp.ndarray
    reference_speed_rad_s: jnp.ndarray
    planned_speed_rad_s: jnp.ndarray


class StartupMetrics(eqx.Module):
    """What a user reads off a start-up, per scenario (docs/startup.md §4).

    Attributes:
        time_to_band_s: the first pulse time from which |ω − ω_*| ≤ 1 % ω_* at that pulse
            and every later pulse of the run; NaN if the last pulse is outside the band.
        overshoot_pct: 100 (max ω − ω_*)/ω_* over the run, clipped at 0.
        peak_current_A: max |i| over the run (docs/startup.md §4): the rows (just before and
            just after every update) and, in the time-domain part, every segment's start
            (t = 0+ included), end before and after its switch, and its dense-output
            interior (:func:`startup` adds these; :func:`startup_metrics` alone sees the
            rows).
        peak_voltage_V: max |u| over the run, the same instants.
        print_position_error_rad: e_θ at the first pulse at or after t_print (the time the
            reference reaches ω_* plus settle_s); NaN if the run has none.
        print_deviation_rad: max |e_θ − mean e_θ| over the pulses from that one on (the
            printing window, as ``Summary.deviation_rad``); NaN if there are none.
        print_start_s: t_print itself.
        n_pulses: the valid rows (pulses) of the run.
        saturated_fraction: the fraction of the closed-loop rows (phase ≥ 1: an update at
            the pulse, or for the baseline the voltage its last sample set) at which the
            supply limit clipped the output, |u_V| ≥ limit (to 1e-9 relative); NaN if the
            run has no closed-loop row or no limit was given to :func:`startup_metrics`.
    """

    time_to_band_s: jnp.ndarray
    overshoot_pct: jnp.ndarray
    peak_current_A: jnp.ndarray
    peak_voltage_V: jnp.ndarray
    print_position_error_rad: jnp.ndarray
    print_deviation_rad: jnp.ndarray
    print_start_s: jnp.ndarray
    n_pulses: jnp.ndarray
    saturated_fraction: jnp.ndarray


def startup_metrics(t_s, omega_rad_s, current_before_A, current_after_A, u_before_V, u_V,
                    position_error_rad, valid, *, target_speed_rad_s,
                    print_start_s, phase=None, voltage_limit_V=None) -> StartupMetrics:
    """The §4 metrics of one start-up from its per-pulse arrays (shape (n,), last axis the
    pulses in order); pure jnp, so ``jax.vmap`` gives a batch's.

    ``valid`` masks padded rows (they are ignored wherever they sit). ``target_speed_rad_s``
    is ω_*, ``print_start_s`` t_print (docs/startup.md §4). NaN, not an error, where a
    metric has no pulse to read (never in the band, no pulse after t_print).
    ``phase`` (the trace's, None: every row closed loop) and ``voltage_limit_V`` give
    ``saturated_fraction`` (NaN without a limit).
    """
    t = jnp.asarray(t_s)
    w = jnp.asarray(omega_rad_s)
    e = jnp.asarray(position_error_rad)
    valid = jnp.asarray(valid, bool)
    w_star = jnp.asarray(target_speed_rad_s, t.dtype)
    t_print = jnp.asarray(print_start_s, t.dtype)
    nan = jnp.asarray(jnp.nan, t.dtype)
    idx = jnp.arange(t.shape[-1])

    # time to band: the first valid row after the last valid row outside the band.
    outside = valid & (jnp.abs(w - w_star) > BAND_FRACTION * w_star)
    last_out = jnp.max(jnp.where(outside, idx, -1))
    after = valid & (idx > last_out)
    time_to_band = jnp.where(jnp.any(after), t[jnp.argmax(after)], nan)

    over = jnp.max(jnp.where(valid, w - w_star, 0.0))
    overshoot = 100.0 * jnp.maximum(over, 0.0) / w_star

    def peak(*xs):
        return jnp.max(jnp.stack([jnp.max(jnp.where(valid, jnp.abs(x), 0.0)) for x in xs]))

    peak_current = peak(current_before_A, current_after_A)
    peak_voltage = peak(u_before_V, u_V)

    printing = valid & (t >= t_print)
    any_print = jnp.any(printing)
    e_print = jnp.where(any_print, e[jnp.argmax(printing)], nan)
    n_print = jnp.sum(printing)
    mean = jnp.sum(jnp.where(printing, e, 0.0)) / jnp.maximum(n_print, 1)
    dev = jnp.max(jnp.where(printing, jnp.abs(e - mean), 0.0))
    closed = valid if phase is None else valid & (jnp.asarray(phase) >= 1)
    n_closed = jnp.sum(closed)
    if voltage_limit_V is None:
        saturated = nan
    else:
        lim = jnp.asarray(voltage_limit_V, t.dtype)
        # the limit clips to exactly ±lim; 1e-9 relative absorbs the rounding of a clip
        clipped = closed & (jnp.abs(jnp.asarray(u_V)) >= lim * (1.0 - 1e-9))
        saturated = jnp.where(n_closed > 0, jnp.sum(clipped) / jnp.maximum(n_closed, 1), nan)
    return StartupMetrics(
        time_to_band_s=time_to_band, overshoot_pct=overshoot, peak_current_A=peak_current,
        peak_voltage_V=peak_voltage, print_position_error_rad=e_print,
        print_deviation_rad=jnp.where(any_print, dev, nan), print_start_s=t_print,
        n_pulses=jnp.sum(valid), saturated_fraction=jnp.asarray(saturated, t.dtype))


def trace_metrics(trace: StartupTrace, *, target_speed_rad_s, print_start_s,
                  voltage_limit_V=None) -> StartupMetrics:
    """:func:`startup_metrics` of a :class:`StartupTrace` (one scenario, or batched under
    ``jax.vmap``)."""
    return startup_metrics(trace.t_s, trace.omega_rad_s, trace.current_before_A,
                           trace.current_after_A, trace.u_before_V, trace.u_V,
                           trace.position_error_rad, trace.valid,
                           target_speed_rad_s=target_speed_rad_s, print_start_s=print_start_s,
                           phase=trace.phase, voltage_limit_V=voltage_limit_V)


# --- per speed change of a profile (§4, the speed-profile kind) ------------------------------


def _ramp_rows(theta, t, e, a, length, prev_end, next_start):
    """The §4 figures of one speed change of one scenario (numpy, host side)."""
    nan = float("nan")
    end = a + length
    hold = (theta >= prev_end) & (theta < a)
    hold_mean = float(np.mean(e[hold])) if hold.any() else 0.0
    ramp = (theta >= a) & (theta <= end)
    after = (theta >= a) & (theta < next_start)
    follow = np.flatnonzero((theta > end) & (theta < next_start))
    dev = float(np.max(np.abs(e[ramp] - hold_mean))) if ramp.any() else nan
    peak = float(np.max(np.abs(e[after]))) if after.any() else nan
    if follow.size == 0:
        return hold_mean, dev, peak, nan, nan, nan
    tail = follow[-max(1, follow.size // 4):]
    steady = float(np.mean(e[tail]))
    change_peak = float(np.max(np.abs(e[after] - steady)))
    inside = np.abs(e[follow] - steady) <= SETTLE_FRACTION * change_peak
    # first row from which every later row of the following hold is inside
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    if first >= follow.size - tail.size:  # settles only inside the tail that defines "steady"
        return hold_mean, dev, peak, steady, nan, nan
    j = follow[first]
    return hold_mean, dev, peak, steady, float(first), float(t[j] - t[follow[0]])


def profile_metrics(result, profile):
    """Per speed change of ``profile`` (a :class:`~edcjax.profiles.SpeedProfile`), read from
    the trace of a spatial-loop :class:`~edcjax.result.Result` (or a
    :class:`StartupResult`): a pandas DataFrame, one row per (scenario, ramp)
    (docs/startup.md §4).

    Choices (the spec leaves them open), for ramp i from a_i to b_i = a_i + Θ_i and the next
    ramp's start a_(i+1) (or the run's end):

    - ``hold_error_rad``: mean e_θ over the preceding hold's pulses (from the previous ramp's
      end to a_i); 0 if the hold has no pulse (a ramp from the start).
    - ``ramp_deviation_rad``: max |e_θ − hold_error| over the pulses in [a_i, b_i].
    - ``peak_error_rad``: max |e_θ| over the pulses in [a_i, a_(i+1)): the ramp and the
      hold that follows it (the error of a change peaks where the acceleration changes).
    - ``steady_error_rad`` e_θ,steady: mean e_θ over the last quarter of the following
      hold's pulses (b_i, a_(i+1)).
    - ``settling_pulses``, ``settling_time_s``: counted from the first pulse after b_i to the
      first pulse from which |e_θ − e_θ,steady| ≤ 10 % of max |e_θ − e_θ,steady| over
      [a_i, a_(i+1)) at every later pulse of the hold; NaN if it does not settle before the
      last quarter (the tail that defines e_θ,steady: a hold too short to tell).

    Pulse angles are the trace's ``theta_rad`` (the nominal k Δθ of the spatial loop).
    """
    import pandas as pd

    trace = result.trace
    if trace is None:
        raise ValueError("profile_metrics needs a trace; simulate with saveat=SaveAt(trace=True)")
    theta = np.atleast_2d(np.asarray(trace.theta_rad, float))
    t = np.atleast_2d(np.asarray(trace.t_s, float))
    e = np.atleast_2d(np.asarray(trace.position_error_rad, float))
    valid = getattr(trace, "valid", None)
    valid = np.ones(theta.shape, bool) if valid is None else np.atleast_2d(np.asarray(valid, bool))
    n_sc = theta.shape[0]
    starts = np.broadcast_to(np.asarray(profile.ramp_start_rad, float), (n_sc,) + np.shape(
        profile.ramp_start_rad)[-1:])
    lengths = np.broadcast_to(np.asarray(profile.ramp_length_rad, float), starts.shape)
    speeds = np.broadcast_to(np.asarray(profile.speeds_rad_s, float), (n_sc, starts.shape[-1] + 1))
    rows = []
    for s in range(n_sc):
        th, ts, es = theta[s][valid[s]], t[s][valid[s]], e[s][valid[s]]
        m = starts.shape[-1]
        for i in range(m):
            a, length = starts[s, i], lengths[s, i]
            prev_end = 0.0 if i == 0 else starts[s, i - 1] + lengths[s, i - 1]
            next_start = np.inf if i == m - 1 else starts[s, i + 1]
            hold, dev, peak, steady, n_settle, t_settle = _ramp_rows(th, ts, es, a, length,
                                                                     prev_end, next_start)
            rows.append(dict(scenario=s, ramp=i + 1, from_speed_rad_s=speeds[s, i],
                             to_speed_rad_s=speeds[s, i + 1], ramp_start_rad=a,
                             ramp_end_rad=a + length, hold_error_rad=hold,
                             ramp_deviation_rad=dev, peak_error_rad=peak,
                             steady_error_rad=steady, settling_pulses=n_settle,
                             settling_time_s=t_settle))
    return pd.DataFrame(rows)


# --- the result ---------------------------------------------------------------------------


class StartupResult(eqx.Module):
    """What :func:`startup` returns (one scenario, or a batch: a leading axis on every leaf).

    Attributes:
        trace: the whole run, :class:`StartupTrace` (rows: pulses; padded, ``valid``).
        metrics: :class:`StartupMetrics` (docs/startup.md §4).
        handover_pulse: the **last time-domain pulse** k_h: the pulse whose state (after
            the controller's update there) is the spatial loop's
            :class:`~edcjax.spatial_profile.SpatialStart`; the trace's rows up to k_h are
            phase 0/1, the first spatial row (phase 2) is pulse k_h + 1. It is the first
            pulse ≥ 3 with ω ≥ handover_fraction · ω_*, or the time-domain scan's last pulse
            if it has none. -1 when there was no hand-over within the run: the whole window
            in the time domain, the time domain failed, or k_h lies past the window's end
            (never a pulse beyond the valid rows).
        handover_time_s: t_(k_h), the true time of that pulse (NaN where handover_pulse is
            -1).
        status: :class:`~edcjax.status.Status` of the run: a failure of either loop (a
            stall or an over-speed freezes the rows there, as in the spatial loop); else
            ``STALLED`` if the run has no pulse, ``NOT_REACHED`` if ω never reached
            (1 − 1 %) ω_* at a pulse, the run has no pulse in the printing window or its rows
            stop short of t_end (``window_covered`` False); 0 ``OK`` only for a complete
            start-up.
        window_covered: the rows reached the end of the window (t_end = t_print + print_s);
            False means the host-side pulse estimate was too small (then the metrics cover
            a shorter run: a bug to report, not a result).
        end_s: t_end, the end of the window.
    """

    trace: StartupTrace | None
    metrics: StartupMetrics
    handover_pulse: jnp.ndarray
    handover_time_s: jnp.ndarray
    status: jnp.ndarray
    window_covered: jnp.ndarray
    end_s: jnp.ndarray

    def trace_frame(self, scenario: int | None = None):
        """The valid rows as a DataFrame (units in the column names); for a batch, one
        scenario (``scenario=i``) or all with a ``scenario`` column (``None``)."""
        import pandas as pd

        if self.trace is None:
            raise ValueError("to_pandas('trace'): the run kept no trace (saveat=SaveAt(trace=False))")
        cols = {name: np.asarray(getattr(self.trace, name)) for name in
                self.trace.__dataclass_fields__}
        valid = cols.pop("valid").astype(bool)
        if valid.ndim == 1:
            return pd.DataFrame({k: v[valid] for k, v in cols.items()})
        if scenario is not None:
            return pd.DataFrame({k: v[scenario][valid[scenario]] for k, v in cols.items()})
        frames = []
        for s in range(valid.shape[0]):
            frame = pd.DataFrame({k: v[s][valid[s]] for k, v in cols.items()})
            frame.insert(0, "scenario", s)
            frames.append(frame)
        return pd.concat(frames, ignore_index=True)

    def metrics_frame(self):
        """The metrics, one row per scenario (with the hand-over pulse and the status)."""
        import pandas as pd

        from .status import status_message

        cols = {name: np.atleast_1d(np.asarray(getattr(self.metrics, name)))
                for name in self.metrics.__dataclass_fields__}
        cols["handover_pulse"] = np.atleast_1d(np.asarray(self.handover_pulse))
        cols["handover_time_s"] = np.atleast_1d(np.asarray(self.handover_time_s))
        cols["end_s"] = np.atleast_1d(np.asarray(self.end_s))
        cols["window_covered"] = np.atleast_1d(np.asarray(self.window_covered))
        cols["status"] = np.atleast_1d(np.asarray(self.status))
        frame = pd.DataFrame(cols)
        frame["status_message"] = status_message(frame["status"].to_numpy())
        frame.index.name = "scenario"
        return frame

    def to_pandas(self, which: str = "metrics", scenario: int | None = None):
        """``"metrics"`` (default; one row per scenario, the start-up's counterpart of
        :meth:`edcjax.result.Result.to_pandas`'s default ``"summary"``, which is accepted as
        an alias) or ``"trace"`` (one row per pulse)."""
        if which in ("metrics", "summary"):
            return self.metrics_frame()
        if which == "trace":
            return self.trace_frame(scenario)
        raise ValueError(f"to_pandas: which must be 'metrics' (alias 'summary') or 'trace', "
                         f"got {which!r}")


# --- host-side plan: how many rows the fixed-length parts need -------------------------------

_PULSE_MARGIN = 1.05
"""The motor's angle at t_end differs from the reference's by its position error (a few
tenths of a radian after the start; more in an overshoot): 5 % of the angle plus
:data:`_EXTRA_PULSES` covers it; :attr:`StartupResult.window_covered` checks it."""
_EXTRA_PULSES = 4


def _np(x):
    return np.asarray(x, dtype=float)


def _ramp_acceleration(speeds, starts, lengths):
    """α of the "ramp" strategy (docs/startup.md §4): the largest of the profile's ramps'
    accelerations (ω_i² − ω_(i−1)²)/(2Θ_i) (exact for a linear ramp; for an S-curve its
    mean, the trapezoid's of the same ramp: the choice written here). Works on numpy and
    jnp arrays alike, ramps on the last axis."""
    xp = jnp if isinstance(speeds, jnp.ndarray) or isinstance(starts, jnp.ndarray) else np
    acc = (speeds[..., 1:] ** 2 - speeds[..., :-1] ** 2) / (2.0 * lengths)
    return xp.max(acc, axis=-1)


def _open_loop_estimate(sc, su):
    """(t, ω) at pulse ``open_loop_pulses`` under the open-loop ramp u = min(r t, U), for
    the host-side window (closed form of eq. 1, second order, no load; bisection on θ)."""
    m = sc.plant.motor
    J, k, R, B = (_np(getattr(m, n)) for n in ("inertia_kgm2", "torque_constant_Nm_per_A",
                                                "resistance_ohm", "damping_Nms_per_rad"))
    U = _np(sc.actuator.voltage_limit_V)
    r = float(su.ramp_V_per_s)
    a = k / (R * J)
    b = (k * k / R + B) / J
    tc = U / r
    target = (su.open_loop_pulses - 1 + su.first_pulse_fraction) * sc.encoder.pulse_distance_rad

    def ramp(t):
        e = -np.expm1(-b * t)
        return a * r * (t / b - e / b ** 2), a * r * (t * t / (2 * b) - t / b ** 2 + e / b ** 3)

    def state(t):
        wr, th = ramp(np.minimum(t, tc))
        wc, thc = ramp(tc)
        tau = np.maximum(t - tc, 0.0)
        w_inf = a * U / b
        e = -np.expm1(-b * tau)
        w = np.where(t <= tc, wr, w_inf + (wc - w_inf) * (1.0 - e))
        th = np.where(t <= tc, th, thc + w_inf * tau + (wc - w_inf) * e / b)
        return w, th

    lo, hi = np.zeros_like(b), np.ones_like(b)
    for _ in range(60):  # the angle reached is unbounded in t (w_inf > 0): grow, then bisect
        hi = np.where(state(hi)[1] < target, 2.0 * hi, hi)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        below = state(mid)[1] < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return hi, state(hi)[0]


def _np_speed(speeds, starts, lengths, shape, theta):
    """ω_r(θ) of docs/startup.md §1 in numpy (host-side sizing only): speeds (..., m+1),
    ramps (..., m), θ (n,) → (..., n)."""
    x = np.clip((theta[..., None] - starts[..., None, :]) / lengths[..., None, :], 0.0, 1.0)
    s = x if shape == "linear" else x * x * (3.0 - 2.0 * x)
    jumps = speeds[..., 1:] ** 2 - speeds[..., :-1] ** 2
    w2 = speeds[..., :1] ** 2 + np.sum(jumps[..., None, :] * s, axis=-1)
    return np.sqrt(np.maximum(w2, 0.0))


class _Plan(NamedTuple):
    n_iterations: int   # the time-domain scan's length
    n_spatial: int      # the spatial scan's pulses (0: no hand-over)
    n_total: int        # pulses of the window (the largest of the batch, with margin)


def _plan(sc, su, loop, print_s) -> _Plan:
    """Host-side sizes from the concrete leaves (the largest of a batch)."""
    ref = sc.reference
    dth = sc.encoder.pulse_distance_rad
    f = float(su.first_pulse_fraction)
    speeds, starts, lengths = _np(ref.speeds_rad_s), _np(ref.ramp_start_rad), _np(ref.ramp_length_rad)
    w_star = speeds[..., -1]
    if su.strategy == "edc":
        ramp_end = starts[..., -1] + lengths[..., -1]
        t_reach, theta_reach = _np(ref.time_at(jnp.asarray(ramp_end))), ramp_end
        alpha = theta_ol = w_ol = None
    else:
        alpha = _ramp_acceleration(speeds, starts, lengths)
        t_ol, w_ol = _open_loop_estimate(sc, su)
        theta_ol = (su.open_loop_pulses - 1 + f) * dth
        gain = np.maximum(w_star - w_ol, 0.0)
        t_reach = t_ol + gain / alpha
        theta_reach = theta_ol + np.maximum(w_star ** 2 - w_ol ** 2, 0.0) / (2.0 * alpha)
    hold_s = float(su.settle_s) + float(print_s)
    theta_end = theta_reach + w_star * hold_s
    t_end = float(np.max(t_reach + hold_s))

    def pulses_to(theta):  # pulse k at (k − 1 + f) Δθ
        return int(np.max(np.ceil(_PULSE_MARGIN * np.asarray(theta) / dth + 1.0 - f))) + _EXTRA_PULSES

    n_total = pulses_to(theta_end)
    hands_over = su.hands_over and loop.update == "pulse"
    if not hands_over:
        n_td, n_sp = n_total, 0
    else:
        h = float(su.handover_fraction) * w_star
        if su.strategy == "edc":
            k = np.arange(1, n_total + 1)
            w_r = _np_speed(speeds, starts, lengths, ref.shape, (k - 1 + f) * dth)
            reach = np.atleast_2d(w_r >= np.asarray(h)[..., None])
            k_h = np.where(reach.any(-1), np.argmax(reach, -1) + 1, n_total)
            theta_h = (k_h - 1 + f) * dth
        else:
            theta_h = theta_ol + np.maximum(h ** 2 - w_ol ** 2, 0.0) / (2.0 * alpha)
        # the motor lags the reference in speed while accelerating: half as many pulses again
        n_td = min(n_total, max(3 + _EXTRA_PULSES, int(np.ceil(1.5 * pulses_to(theta_h)))))
        n_sp = max(1, n_total - 3)  # the hand-over is at pulse 3 at the earliest
    n_iter = n_td
    if sc.actuator.delay_s is not None:
        n_iter += n_td  # an output instant t_k + τ per pulse
    if loop.update == "sample":
        n_iter += int(math.ceil(t_end / float(loop.sample_period_s))) + 2
    n_iter += 2 + _EXTRA_PULSES  # the end of the open-loop ramp (u reaches the limit), slack
    return _Plan(n_iterations=int(n_iter), n_spatial=int(n_sp), n_total=int(n_total))


# --- the start-up ---------------------------------------------------------------------------


def _profile_parts(ref, dtype):
    speeds = jnp.asarray(ref.speeds_rad_s, dtype)
    starts = jnp.asarray(ref.ramp_start_rad, dtype)
    lengths = jnp.asarray(ref.ramp_length_rad, dtype)
    return speeds, starts, lengths


def _rows_from_trace(tr, *, phase_default, f, dth, k_t, R, delayed, has_L, u_first_before,
                     at_pulse=False):
    """(StartupTrace fields without ``valid``) from a loop's :class:`~edcjax.result.Trace`.

    u before pulse k is the previous row's output (the first row's: ``u_first_before``);
    the current: third order, the state i(t_k) (continuous: before = after); second order
    i = (u − k ω)/R with u before and after the update (eq. 1). With a delay the update's
    output acts from t_k + τ, so the current does not jump at the pulse (before = after;
    the jump at t_k + τ is not a row: a documented limit of the peak current).
    ``at_pulse``: no update at the pulses (the baseline steps at its samples): ``u_V`` is
    the voltage acting at t_k, before as after (the samples' switches are not rows).
    """
    k = jnp.asarray(tr.update, jnp.int32)
    w = tr.omega_rad_s
    u = tr.u_V
    if at_pulse:
        u_before = u
    else:
        u_before = jnp.concatenate([jnp.reshape(u_first_before, (1,)).astype(u.dtype), u[:-1]])
    if has_L and tr.current_A is not None:
        i_before = i_after = tr.current_A
    else:
        i_before = (u_before - k_t * w) / R
        i_after = i_before if (delayed or at_pulse) else (u - k_t * w) / R
    phase = tr.phase if getattr(tr, "phase", None) is not None else jnp.full(k.shape, phase_default,
                                                                             jnp.int32)
    wref = getattr(tr, "reference_speed_rad_s", None)
    return dict(pulse=k, phase=jnp.asarray(phase, jnp.int32), t_s=tr.t_s,
                theta_rad=(k.astype(w.dtype) - 1.0 + f) * dth, omega_rad_s=w,
                current_before_A=i_before, current_after_A=i_after, u_before_V=u_before, u_V=u,
                position_error_rad=tr.position_error_rad,
                reference_speed_rad_s=jnp.full(w.shape, jnp.nan, w.dtype) if wref is None else wref)


def _compact(rows: dict, valid):
    """The valid rows first, in their order (a stable sort on ~valid): row j is then pulse
    j + 1 in every scenario of a batch."""
    order = jnp.argsort(~valid, stable=True)
    out = {name: x[order] for name, x in rows.items()}
    return StartupTrace(valid=valid[order], **out)


def _before_failure(pulse, failed_at):
    """Rows up to the last good pulse (a failed scan's later rows repeat the frozen state)."""
    return (failed_at < 0) | (pulse < failed_at)


def _one_startup(sc, su: StartUp, loop, spatial_loop, print_s: float, plan: _Plan):
    """One scenario's start-up (docs/startup.md §4); :func:`startup` jits and vmaps it."""
    from .timedomain import time_domain_startup

    dtype = jnp.result_type(sc.plant.initial_speed_rad_s)
    dth = 2.0 * math.pi / sc.ppr
    f = float(su.first_pulse_fraction)
    m = sc.plant.motor
    k_t = jnp.asarray(m.torque_constant_Nm_per_A, dtype)
    R = jnp.asarray(m.resistance_ohm, dtype)
    J = jnp.asarray(m.inertia_kgm2, dtype)
    lim = jnp.asarray(sc.actuator.voltage_limit_V, dtype)
    delayed = sc.actuator.delay_s is not None
    has_L = sc.plant.inductance_H is not None
    ref = sc.reference
    speeds, starts, lengths = _profile_parts(ref, dtype)
    w_star = speeds[-1]
    hands_over = plan.n_spatial > 0

    td = time_domain_startup(sc, su, loop, plan.n_iterations, hands_over)
    tr_td = td.result.trace
    status = jnp.asarray(td.result.summary.status, jnp.int32)
    if hands_over:
        # the hand-over pulse; a scenario that did not reach handover_fraction · ω_* within
        # the time-domain scan switches at its last pulse (the engine's start is there)
        k_h = jnp.asarray(td.handover_pulse, jnp.int32)
        k_h = jnp.where(k_h >= 1, k_h, jnp.asarray(td.start.pulse_index, jnp.int32))
        k_h = jnp.where(status == 0, k_h, -1)  # a failed time domain hands nothing over
    else:
        k_h = jnp.asarray(-1, jnp.int32)
    if su.strategy == "edc":
        ka = getattr(ref, "acceleration_gain_V_s2_per_rad", None)
        ka = R * J / k_t if ka is None else jnp.asarray(ka, dtype)
        u_first = jnp.clip(ka * ref.acceleration_at(jnp.zeros((), dtype)), -lim, lim)
    else:
        u_first = jnp.minimum(su.ramp_V_per_s * tr_td.t_s[0], lim)
    sample = loop.update == "sample"
    rows = _rows_from_trace(tr_td, phase_default=1, f=f, dth=dth, k_t=k_t, R=R, delayed=delayed,
                            has_L=has_L, u_first_before=u_first, at_pulse=sample)
    if su.strategy == "ramp" and not sample:
        # open-loop rows: u is the ramp's value at the pulse, before as after; the
        # controller's first update is at pulse open_loop_pulses (it acts after it)
        ramp_u = jnp.minimum(su.ramp_V_per_s * rows["t_s"], lim)
        open_rows = rows["pulse"] <= su.open_loop_pulses
        rows["u_before_V"] = jnp.where(open_rows, ramp_u, rows["u_before_V"])
        if not has_L:
            rows["current_before_A"] = jnp.where(open_rows, (ramp_u - k_t * rows["omega_rad_s"]) / R,
                                                 rows["current_before_A"])
    valid_td = (rows["pulse"] >= 1) & _before_failure(rows["pulse"], td.result.summary.failed_at_update)
    if hands_over:
        valid_td = valid_td & ((status != 0) | (rows["pulse"] <= k_h))

    # the time the reference reaches ω_* (printing starts settle_s later)
    if su.strategy == "edc":
        t_reach = ref.time_at(starts[-1] + lengths[-1])
    else:
        # the re-anchored ramp (§4): from ω̂_N at pulse N = open_loop_pulses to ω_* at α
        n = su.open_loop_pulses
        w_hat = td.speed_estimate_rad_s[n - 1]
        alpha = _ramp_acceleration(speeds, starts, lengths)
        t_reach = rows["t_s"][n - 1] + jnp.abs(w_star - w_hat) / alpha
    t_print = t_reach + su.settle_s
    t_end = t_print + print_s

    if hands_over:
        from .spatial_profile import event_driven_profile

        start = td.start
        res = event_driven_profile(sc, spatial_loop, plan.n_spatial, 0, True, start=start)
        sp = _rows_from_trace(res.trace, phase_default=2, f=f, dth=dth, k_t=k_t, R=R,
                              delayed=delayed, has_L=has_L,
                              # just before pulse k_h + 1 acts the output of pulse k_h (with a
                              # delay from t_(k_h) + τ: the start's pending u_next_V)
                              u_first_before=start.u_V if start.u_next_V is None else start.u_next_V)
        valid_sp = (k_h >= 1) & _before_failure(sp["pulse"], res.summary.failed_at_update)
        status = jnp.where(k_h >= 1, jnp.maximum(status, res.summary.status), status)
        rows = {name: jnp.concatenate([rows[name], sp[name]]) for name in rows}
        valid = jnp.concatenate([valid_td, valid_sp])
    else:
        valid = valid_td
    # the plan's ω_r at each row's time (a display column: no gradient flows through it,
    # so the reference's √ at standstill cannot put 0 · inf into the pulse times' cotangent)
    t_rows = jax.lax.stop_gradient(rows["t_s"])
    if su.strategy == "edc":
        planned = jnp.asarray(ref.speed_at(ref.angle_at(jnp.maximum(t_rows, 0.0))), dtype)
    else:
        n = su.open_loop_pulses
        t_n = jax.lax.stop_gradient(tr_td.t_s[n - 1])
        w_n = jax.lax.stop_gradient(td.speed_estimate_rad_s[n - 1])
        a_n = jax.lax.stop_gradient(_ramp_acceleration(speeds, starts, lengths))
        tau = t_rows - t_n
        up = jnp.minimum(w_n + a_n * tau, w_star)
        down = jnp.maximum(w_n - a_n * tau, w_star)
        planned = jnp.where(tau >= 0, jnp.where(w_n <= w_star, up, down), jnp.nan)
    rows["planned_speed_rad_s"] = jax.lax.stop_gradient(planned)
    # the window ends at t_end; the last row must lie beyond it, or the plan was short
    covered = jnp.any(valid & (rows["t_s"] > t_end))
    valid = valid & (rows["t_s"] <= t_end)
    trace = _compact(rows, valid)
    metrics = trace_metrics(trace, target_speed_rad_s=w_star, print_start_s=t_print,
                            voltage_limit_V=lim)
    # the peaks between the pulses (docs/startup.md §4): every time-domain segment that
    # starts before t_end (t = 0+, the ramp's cap, delayed outputs, samples, dense interior)
    if td.peak_current_A is not None:
        seg = td.peak_start_s < t_end
        metrics = eqx.tree_at(
            lambda m: (m.peak_current_A, m.peak_voltage_V), metrics,
            (jnp.maximum(metrics.peak_current_A, jnp.max(jnp.where(seg, td.peak_current_A, 0.0))),
             jnp.maximum(metrics.peak_voltage_V, jnp.max(jnp.where(seg, td.peak_voltage_V, 0.0)))))
    # the hand-over is reported only where its pulse is a row of the run (within the window)
    if hands_over:
        in_run = (k_h >= 1) & jnp.any(trace.valid & (trace.pulse == k_h))
        k_h = jnp.where(in_run, k_h, -1)
        t_h = jnp.where(in_run, jnp.asarray(td.start.time_s, dtype), jnp.nan)
    else:
        t_h = jnp.asarray(jnp.nan, dtype)
    status = _outcome(status, trace, metrics, covered, w_star)
    return StartupResult(trace=trace, metrics=metrics, handover_pulse=k_h, handover_time_s=t_h,
                         status=status, window_covered=covered, end_s=t_end)


def _outcome(status, trace, metrics, covered, w_star):
    """The run's status (docs/startup.md §4): a failure of the loops stands; otherwise a run
    with no pulse is ``STALLED`` (the motor never turned one pulse distance) and one whose
    speed never reached the band's lower edge (1 − 1 %) ω_* at a pulse, that has no pulse in
    the printing window, or whose rows stop before t_end is ``NOT_REACHED``; ``OK`` only for
    a complete start-up. (A run that reached ω_* but oscillates out of the band at its end
    is OK with ``time_to_band_s`` NaN: the band is a metric, reaching ω_* the outcome.)"""
    from .status import Status

    w_max = jnp.max(jnp.where(trace.valid, trace.omega_rad_s, -jnp.inf))
    reached = w_max >= (1.0 - BAND_FRACTION) * w_star
    incomplete = ~reached | jnp.isnan(metrics.print_position_error_rad) | ~covered
    outcome = jnp.where(metrics.n_pulses == 0, Status.STALLED,
                        jnp.where(incomplete, Status.NOT_REACHED, Status.OK))
    return jnp.where(status == Status.OK, outcome, status).astype(jnp.int32)


def _check(sc, su, loop, print_s, spatial_loop):
    """The one-line ValueErrors of :func:`startup`, before anything is compiled."""
    from .loops import EventDriven, TimeDomain
    from .profiles import SpeedProfile
    from .scenario import Scenario, _concrete

    if not isinstance(sc, Scenario):
        raise ValueError(f"startup: scenario must be a Scenario, got {type(sc).__name__}")
    if not isinstance(su, StartUp):
        raise ValueError(f"startup: startup must be a StartUp, got {type(su).__name__}")
    if not isinstance(loop, TimeDomain):
        raise ValueError(f"startup: loop must be a TimeDomain (the diffrax loop), got "
                         f"{type(loop).__name__}")
    if spatial_loop is not None and not isinstance(spatial_loop, EventDriven):
        raise ValueError(f"startup: spatial_loop must be an EventDriven or None, got "
                         f"{type(spatial_loop).__name__}")
    if isinstance(print_s, bool) or not isinstance(print_s, int | float | np.integer | np.floating) \
            or not (math.isfinite(float(print_s)) and float(print_s) > 0):
        raise ValueError(f"startup.print_s must be a finite number > 0, got {print_s!r}")
    if sc.actuator.voltage_limit_V is None:
        raise ValueError("actuator.voltage_limit_V is required for a start-up (docs/startup.md §4: "
                         "every strategy runs under the supply's limit)")
    ref = sc.reference
    if not isinstance(ref, SpeedProfile) or ref.n_ramps < 1:
        raise ValueError("reference: a start-up needs a SpeedProfile with at least one ramp "
                         "(reference.speeds_rad_s = [0.0, ω_*] and ramp_s or ramp_rad)")
    w0 = _concrete(ref.speeds_rad_s)
    if su.strategy == "edc" and w0 is not None and np.any(w0[..., 0] != 0):
        raise ValueError("reference.speeds_rad_s[0] must be 0 for startup.strategy = 'edc' (the "
                         "controller tracks the profile from standstill)")
    for leaf in (ref.speeds_rad_s, ref.ramp_start_rad, ref.ramp_length_rad,
                 sc.actuator.voltage_limit_V, sc.plant.motor.inertia_kgm2):
        if _concrete(leaf) is None:
            raise ValueError("startup: the profile, the voltage limit and the motor must be "
                             "concrete (the window's pulse count is sized on the host)")


def _spatial_substeps(sc, su, loop, spatial_loop):
    """The spatial part's loop, with enough RK4 sub-steps for the inductance.

    The spatial loop's explicit RK4 is stable for the third-order plant only with
    h·R/(L·ω) ≤ 2.5 (h = Δθ/substeps), the check of :func:`edcjax.simulate`
    (``edcjax.simulation._check_profile``, reused here, not copied). After the hand-over the
    motor runs at ≥ ``handover_fraction`` · ω_*, so the check is made for a profile from
    that speed (or the profile's lowest non-zero speed, if lower) to its highest.
    ``spatial_loop=None``: ``EventDriven()`` with its default 4 sub-steps, or the fewest
    sub-steps that pass the check if 4 are too few (doubling, then bisection; host side).
    An explicit ``spatial_loop`` with too few sub-steps is refused in one line (the check's
    message names the sub-steps needed). No check without a hand-over (nothing spatial).
    """
    import dataclasses

    from .loops import EventDriven
    from .profiles import SpeedProfile
    from .simulation import _check_profile

    chosen = EventDriven() if spatial_loop is None else spatial_loop
    if not (su.hands_over and loop.update == "pulse") or sc.plant.inductance_H is None:
        return chosen
    speeds = _np(sc.reference.speeds_rad_s)
    w_star = speeds[..., -1]
    w_lo = float(np.min(np.minimum(float(su.handover_fraction) * w_star,
                                   np.min(speeds[..., 1:], axis=-1))))
    w_hi = float(np.max(speeds))
    ref = SpeedProfile.ramp(w_lo, w_hi, length_rad=1.0) if w_hi > w_lo \
        else SpeedProfile.constant(w_lo)
    probe = eqx.tree_at(lambda s: s.reference, sc, ref)

    def passes(n):
        try:
            _check_profile(probe, dataclasses.replace(chosen, substeps=n))
        except ValueError as err:
            if "substeps" not in str(err):
                raise
            return False
        return True

    if spatial_loop is not None:
        try:
            _check_profile(probe, spatial_loop)
        except ValueError as err:
            if "substeps" in str(err):
                raise ValueError(f"startup: spatial_loop.{err} (after the hand-over at "
                                 f">= {w_lo:g} rad/s)") from None
        return spatial_loop
    n = chosen.substeps
    if passes(n):
        return chosen
    lo, hi = n, 2 * n
    while not passes(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if passes(mid) else (mid, hi)
    return dataclasses.replace(chosen, substeps=hi)


@functools.partial(jax.jit, static_argnames=("su", "loop", "spatial_loop", "print_s", "plan",
                                             "batched"))
def _solve(sc, *, su, loop, spatial_loop, print_s, plan, batched):
    fn = functools.partial(_one_startup, su=su, loop=loop, spatial_loop=spatial_loop,
                           print_s=print_s, plan=plan)
    return jax.vmap(fn)(sc) if batched else fn(sc)


def startup(sc, startup: StartUp, loop, *, print_s: float, spatial_loop=None,
            saveat=None) -> StartupResult:
    """The start-up of ``sc`` from standstill (docs/startup.md §4): ``loop`` (a
    :class:`~edcjax.loops.TimeDomain`, diffrax) from rest until the hand-over pulse, then
    ``spatial_loop`` (an :class:`~edcjax.loops.EventDriven`, the spatial scan of §2; default
    ``EventDriven()``) from that pulse's state, until ``print_s`` after the start of
    printing (t_print = the time the reference reaches ω_*, plus ``startup.settle_s``).

    ``sc`` may be a batch (every leaf with a leading axis): it is vmapped, each scenario
    with its own pulse count and hand-over pulse. The time-domain part is a fixed-length
    scan, masked after each scenario's hand-over; the spatial part starts from each
    scenario's own state; the two are joined into one table and compacted so that the
    valid rows come first (:class:`StartupTrace`). ``startup.handover_fraction = inf``
    (and ``loop.update = "sample"``, the baseline) runs the whole window in time.

    ``spatial_loop=None``: ``EventDriven()`` (4 RK4 sub-steps), raised to the fewest
    sub-steps the inductance needs after the hand-over (:func:`_spatial_substeps`); an
    explicit ``spatial_loop`` with too few is refused in one line naming the sub-steps
    needed.

    ``saveat`` (:class:`~edcjax.result.SaveAt`, or None: keep the trace):
    ``SaveAt(trace=False)`` returns the metrics only (``trace`` is None; the metrics are
    still computed from the whole run inside the compiled function).

    Returns:
        :class:`StartupResult` (``trace``, ``metrics``, ``to_pandas()``).
    """
    from .result import SaveAt

    if saveat is not None and not isinstance(saveat, SaveAt):
        raise ValueError(f"startup: saveat must be an edcjax.SaveAt or None, got "
                         f"{type(saveat).__name__}")
    keep_trace = saveat is None or bool(saveat.trace)
    _check(sc, startup, loop, print_s, spatial_loop)

    spatial_loop = _spatial_substeps(sc, startup, loop, spatial_loop)
    plan = _plan(sc, startup, loop, float(print_s))
    shape = sc.batch_shape
    if len(shape) > 1:
        raise ValueError(f"startup: a batch has one leading axis, got shape {shape}")
    res = _solve(sc, su=startup, loop=loop, spatial_loop=spatial_loop, print_s=float(print_s),
                 plan=plan, batched=bool(shape))
    return res if keep_trace else eqx.tree_at(lambda r: r.trace, res, None,
                                              is_leaf=lambda x: x is None)
