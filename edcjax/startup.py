"""Start-up from standstill (docs/startup.md §4, config keys §5).

- :class:`StartUp`: how the motor is started (strategy, first pulse, speed estimate,
  open-loop ramp, hand-over to the spatial loop, settling time before printing).
- :class:`StartupTrace`: one table of the whole run, one row per encoder pulse, with a
  ``phase`` column (0 open loop, 1 time-domain closed loop, 2 spatial) and a ``valid`` mask
  (the rows of a batch are padded to one length).
- :class:`StartupMetrics` and :func:`startup_metrics`: what a user reads off (§4), a pure
  function of a trace (traceable, vmappable).
- :func:`profile_metrics`: per speed change of a profile, from a spatial-loop result (§4).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = ["StartUp", "StartupMetrics", "StartupTrace", "startup_metrics", "profile_metrics"]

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


class StartupMetrics(eqx.Module):
    """What a user reads off a start-up, per scenario (docs/startup.md §4).

    Attributes:
        time_to_band_s: the first pulse time from which |ω − ω_*| ≤ 1 % ω_* at that pulse
            and every later pulse of the run; NaN if the last pulse is outside the band.
        overshoot_pct: 100 (max ω − ω_*)/ω_* over the run, clipped at 0.
        peak_current_A: max |i| over the run (just before and just after every update).
        peak_voltage_V: max |u| over the run (just before and just after every update).
        print_position_error_rad: e_θ at the first pulse at or after t_print (the time the
            reference reaches ω_* plus settle_s); NaN if the run has none.
        print_deviation_rad: max |e_θ − mean e_θ| over the pulses from that one on (the
            printing window, as ``Summary.deviation_rad``); NaN if there are none.
        print_start_s: t_print itself.
        n_pulses: the valid rows (pulses) of the run.
    """

    time_to_band_s: jnp.ndarray
    overshoot_pct: jnp.ndarray
    peak_current_A: jnp.ndarray
    peak_voltage_V: jnp.ndarray
    print_position_error_rad: jnp.ndarray
    print_deviation_rad: jnp.ndarray
    print_start_s: jnp.ndarray
    n_pulses: jnp.ndarray


def startup_metrics(t_s, omega_rad_s, current_before_A, current_after_A, u_before_V, u_V,
                    position_error_rad, valid, *, target_speed_rad_s,
                    print_start_s) -> StartupMetrics:
    """The §4 metrics of one start-up from its per-pulse arrays (shape (n,), last axis the
    pulses in order); pure jnp, so ``jax.vmap`` gives a batch's.

    ``valid`` masks padded rows (they are ignored wherever they sit). ``target_speed_rad_s``
    is ω_*, ``print_start_s`` t_print (docs/startup.md §4). NaN, not an error, where a
    metric has no pulse to read (never in the band, no pulse after t_print).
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
    return StartupMetrics(
        time_to_band_s=time_to_band, overshoot_pct=overshoot, peak_current_A=peak_current,
        peak_voltage_V=peak_voltage, print_position_error_rad=e_print,
        print_deviation_rad=jnp.where(any_print, dev, nan), print_start_s=t_print,
        n_pulses=jnp.sum(valid))


def trace_metrics(trace: StartupTrace, *, target_speed_rad_s, print_start_s) -> StartupMetrics:
    """:func:`startup_metrics` of a :class:`StartupTrace` (one scenario, or batched under
    ``jax.vmap``)."""
    return startup_metrics(trace.t_s, trace.omega_rad_s, trace.current_before_A,
                           trace.current_after_A, trace.u_before_V, trace.u_V,
                           trace.position_error_rad, trace.valid,
                           target_speed_rad_s=target_speed_rad_s, print_start_s=print_start_s)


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
    if first >= follow.size:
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
      [a_i, a_(i+1)) at every later pulse of the hold; NaN if it never settles.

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
