"""The time-domain loop (:class:`~edcjax.loops.TimeDomain`): eq. (1) integrated by
``diffrax.diffeqsolve`` with an event at every encoder pulse (docs/startup.md §3).

The spatial scan (:mod:`edcjax.spatial`, eq. 3) divides by ω and so cannot start from
standstill; this loop integrates eq. (1) in *time*, y = (θ, ω) or (θ, ω, i), **absolute**::

    dθ/dt = ω
    dω/dt = (k u/R − (k²/R + B) ω − d(θ)) / J                       (second order, eq. 1)
    dω/dt = (k i − B ω − d(θ)) / J,   di/dt = (u − R i − k ω) / L     (third order)

with u held between updates (zero-order hold) and d(θ) at the state's angle.

**One iteration, one solve.** Each iteration of a ``jax.lax.scan`` is one
``diffrax.diffeqsolve`` (``loop.solver``: Tsit5, Dopri5 or Kvaerno5; a
``diffrax.PIDController(rtol, atol)``; ``diffrax.Event`` with the condition θ − θ_next,
root-found by ``optimistix.Newton``) from the current instant to the earliest of the next
pulse (the event) and the next scheduled instant (a sample instant for
``update="sample"``, the output instant t_k + τ of a computational delay); then what
happens there is applied: a pulse is stamped (true time, or quantised by
``encoder.timer_resolution_s``) and, for ``update="pulse"``, the controller steps; an output
instant switches the held voltage; a sample instant runs the baseline's update. The scan
has a fixed length (at least the window's pulses and scheduled instants); a scenario whose
window is complete masks the remaining iterations (a zero-length solve, state unchanged),
so that a batch with different event counts runs under one ``jax.vmap``.

**update="pulse"** (§2's law at each pulse event): e_t = t_r(θ_k) − t_k (eq. 4), the law
steps with ``Measurement(e_t, e_θ seen, 0)``. With a :class:`~edcjax.scenario.ConstantSpeed`
the law is realised once at ω_r (as the spatial scan does); with a speed profile (§1) it is
realised at every pulse at the scheduling speed ω_e,k (``controller.schedule_on``:
"reference": ω_r(θ_k); "measured": the period estimate Δθ/T_k from the stamps) with
u_ff,k = K_ff ω_r(θ_k) + K_a a_r(θ_k) (eq. 6 with the acceleration term, §1), as
:mod:`edcjax.spatial_profile` does. The reported position error is the true
e_θ,k = θ_r(t_k) − θ_k (eq. 5), ``angle_advance_rad(θ_k, δt_k)`` for a profile.

**update="sample"** (the time-driven baseline, as :mod:`edcjax.timedriven`): the controller
(e.g. :class:`~edcjax.observer.ObserverPD`) steps at t_j = j T_s with the newest pulse's
count n and stamp t_n (floored by a free-running timer of ``timer_resolution_s``):
``Measurement(age − (θ_r(t_j) − nΔθ)/ω_r, θ_r(t_j) − nΔθ, age)``, age = t_j − t_n; the
pulses are events in between (several per sample). θ_r(t) = ω_r t (a ConstantSpeed; the
baseline with a profile is not modelled here, refused).

**Independent check.** Both loops integrate the same physics; the spatial scan with RK4
and the adaptive time-domain solver agree on e_θ at every pulse to the solvers' accuracy,
and ``jax.grad`` through ``diffeqsolve`` and its events (implicit differentiation of the
event time) agrees with the gradient of the spatial scan (tests/test_timedomain.py).

**Failure as data.** A pulse segment that reaches no pulse within
Δθ / (``min_speed_fraction`` · ω_r) (a stall or a reversal: the mean speed over the
interval would be below the threshold), a pulse or sample with ω below
``min_speed_fraction`` · ω_r or above ``max_speed_fraction`` · ω_r, a solver that fails
(``max_steps``) or a non-finite state give the scenario a :class:`~edcjax.status.Status`
code; its state is frozen at the last good update and its remaining iterations are masked.
The trace rows after a failure repeat the last good row (as the scans' frozen rows do).

**Not modelled** (refused with one line, before compiling, by :func:`check_time_domain`):
encoder slot errors, missed pulses, the PWM drive model (``actuator.drive``), issue 20's
update timing, pulse faults, clock drift and timer wrap (docs/startup.md §3).

**Start-up** (§4): :func:`time_domain_startup` ``(sc, startup, loop, n_iterations,
handover) -> TimeDomainStartup(result, start, handover_pulse, speed_estimate_rad_s, steps)``
runs the same segments from rest (θ = ω = i = 0; pulses at (k − 1 + f) Δθ), with the
strategies "edc"/"ramp", the estimates "period"/"accel", the open-loop ramp (its kink at
the limit a scheduled stop) and the re-anchored ramp reference, and stops at the hand-over
pulse, returning the state as a :class:`~edcjax.spatial_profile.SpatialStart` for
:func:`~edcjax.spatial_profile.event_driven_profile`. :func:`edcjax.startup.startup`
calls it. ``update="sample"``: the baseline's start-up (no hand-over).

**Choices** (the spec leaves them open): θ is integrated as φ = θ − θ_k from the last
pulse's angle (still the absolute time-domain form, but the step controller's rtol then
refers to φ ≤ Δθ, not to a θ that grows without bound: with absolute θ ≈ 100 rad, rtol
1e-10 allowed 1e-8 rad per step, and a tighter rtol made the root find fail); the event's
Newton tolerances are the loop's, floored at 16 ulps of Δθ. With a computational delay one
output is in flight at a time (a pulse before the pending output replaces it: delays must
stay below the pulse period, as in the spatial loop). Sample updates: the pulses of a sample
interval are an inner ``equinox.internal.while_loop`` (at most ``max_steps`` events per
sample), because their count depends on the possibly traced speed.

**Measured** (2 shared CPU cores, float64; tests/test_timedomain.py,
benchmarks/timedomain_solvers.py): against the spatial scan run with 16 RK4 sub-steps per
pulse (``EventDriven(substeps=16)``) e_θ agrees to ≤ 3e-8 rad at the default rtol 1e-10
(constant speed and a 200 → 388 rad/s ramp; with the default 4 sub-steps the spatial scan's
own RK4 error dominates: 9.4e-7 rad, the review's figure), the gradients of the
deviation wrt Kp and Kd to ≤ 2e-7 relative; against the time-driven scan (sample updates)
to 5e-9 rad with equal pulse counts; the start-up against edcjax.reference_startup: pulse
times ≤ 3e-12 s, currents ≤ 1.3e-9 A. Third order, L/R = 10 µs (1600× below the 16 ms
pulse period): Tsit5 is stability-bound, ~600 steps per pulse at any rtol, and accurate to
1e-13 rad; Kvaerno5 needs 17–52 steps per pulse, but its e_θ error stays above ~7e-7 rad
(the event is located on its third-order Hermite interpolant) and at rtol 1e-11 its stage
solve failed; so Kvaerno5 is the cheaper one only at a loose accuracy.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .controllers import Measurement, OperatingPoint
from .loop_state import WindowStats, check_update, freeze, initial_status
from .loops import TimeDomain
from .profiles import SpeedProfile
from .result import Result, Summary, Trace
from .scenario import ConstantSpeed, Scenario
from .spatial_profile import (SpatialStart, feedforward_gains, voltage_limit, window_summary,
                              window_update)
from .status import Status

__all__ = ["check_time_domain", "pulse_loop_with_steps", "time_domain", "time_domain_startup",
           "TimeDomainStartup"]


# ------------------------------------------------------------------------------ checks
def check_time_domain(sc: Scenario, loop: TimeDomain, *, startup: bool = False) -> None:
    """Refuse what the time-domain loop does not model (docs/startup.md §3): one-line
    ``ValueError`` naming the key. Only the scenario's structure is read, so it runs before
    anything is compiled, also on a traced scenario."""
    if not isinstance(loop, TimeDomain):
        raise ValueError(f"loop must be TimeDomain(...), got {loop!r}")
    enc, act = sc.encoder, sc.actuator
    refused = (
        (enc.slot_errors_rad is not None, "encoder.slot_errors_rad"),
        (enc.counts_missed_pulses, "encoder.missed_pulse_probability / missed_slots"),
        (getattr(enc, "faults", None) is not None, "encoder.faults"),
        (getattr(enc, "clock_drift_ppm", None) is not None, "encoder.clock_drift_ppm"),
        (getattr(enc, "timer_wrap_s", None) is not None, "encoder.timer_wrap_s"),
        (act.drive is not None, "actuator.drive (the PWM drive model)"),
        (getattr(act, "timing", None) is not None, "actuator.timing (update timing)"),
    )
    for bad, key in refused:
        if bad:
            raise ValueError(f"{key} is not modelled by the TimeDomain loop (docs/startup.md §3)")
    # One output is in flight at a time (module docstring): the delay must end before the
    # next update. Checked where the values are concrete (a traced scenario skips it).
    from .scenario import _concrete

    delay = _concrete(act.delay_s)
    if delay is not None:
        if loop.update == "sample":
            period, what = float(loop.sample_period_s), "the sample period"
        else:
            ref = sc.reference
            w = _concrete(ref.speed_rad_s if isinstance(ref, ConstantSpeed) else ref.speeds_rad_s)
            period = None if w is None else 2.0 * math.pi / (sc.ppr * float(np.max(w)))
            what = "the pulse period at the highest reference speed"
        if period is not None and float(np.max(delay)) >= period:
            raise ValueError(f"actuator.delay_s = {float(np.max(delay)):g} s is not shorter than "
                             f"{what} ({period:g} s); not modelled by the TimeDomain loop")
    if loop.update == "sample" and not startup and not isinstance(sc.reference, ConstantSpeed):
        raise ValueError("reference: a speed profile with TimeDomain(update='sample') (the "
                         "time-driven baseline) is not modelled; use update='pulse'")


def _solver(name: str):
    return {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5,
            "kvaerno5": diffrax.Kvaerno5}[name]()


def _okay(result):
    return (result == diffrax.RESULTS.successful) | (result == diffrax.RESULTS.event_occurred)


class _Plant:
    """Eq. (1) of one scenario and the segment solve of the loop (module docstring)."""

    def __init__(self, sc: Scenario, loop: TimeDomain, dtype):
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        m = sc.motor
        self.dtype = dtype
        self.J = f(m.inertia_kgm2)
        self.k = f(m.torque_constant_Nm_per_A)
        self.R = f(m.resistance_ohm)
        self.B = f(m.damping_Nms_per_rad)
        self.third = sc.plant.inductance_H is not None
        self.L = f(sc.plant.inductance_H) if self.third else None
        self.dist = sc.disturbance
        self.solver = _solver(loop.solver)
        self.controller = diffrax.PIDController(rtol=loop.rtol, atol=loop.atol)
        self.max_steps = loop.max_steps
        # The event's root is a time: Newton to the step controller's tolerances (it
        # converges quadratically, so its last step bounds the error far above it), but
        # not below what φ ≤ Δθ can resolve in this dtype (a tighter one never converges).
        eps = float(jnp.finfo(dtype).eps)
        self.root = optx.Newton(rtol=max(loop.rtol, 16 * eps),
                                atol=max(loop.atol, 16 * eps * 2.0 * math.pi / sc.ppr))
        self.term = diffrax.ODETerm(self.field)
        self.event = diffrax.Event(self._cond, root_finder=self.root)

    def field(self, t, y, args):
        """Eq. (1); y = (φ, ω[, i]) with θ = θ_base + φ (args: u, gap, θ_base[, slope]);
        u(t) = u + slope · t (the start-up's open-loop ramp) when a slope is given."""
        u, _, base = args[:3]
        if len(args) > 3:
            u = u + args[3] * t
        th, w = base + y[0], y[1]
        d = jnp.asarray(self.dist.torque_Nm(th), self.dtype)
        if self.third:
            i = y[2]
            return (w, (self.k * i - self.B * w - d) / self.J,
                    (u - self.R * i - self.k * w) / self.L)
        return (w, ((self.k / self.R) * u - (self.k * self.k / self.R + self.B) * w - d) / self.J)

    @staticmethod
    def _cond(t, y, args, **kwargs):
        return y[0] - args[1]  # φ − (θ_next − θ_base): zero at the next pulse

    def current(self, y, u):
        """The armature current: the state, or (u − k ω)/R for the second-order plant."""
        return y[2] if self.third else (u - self.k * y[1]) / self.R

    def solve(self, t0, y0, t1, u, gap, base):
        """[t0, t1] with u held from y0 = (φ, ω[, i]) (θ = base + φ), stopped where φ
        reaches ``gap`` (the next pulse). Returns (t, y, hit, ok, steps)."""
        sol = diffrax.diffeqsolve(
            self.term, self.solver, t0, t1, None, y0, (u, gap, base),
            saveat=diffrax.SaveAt(t1=True), stepsize_controller=self.controller,
            event=self.event, max_steps=self.max_steps, throw=False)
        t = sol.ts[-1]
        y = tuple(c[-1] for c in sol.ys)
        hit = jnp.asarray(sol.event_mask)
        okay = _okay(sol.result)
        return t, y, hit & okay, okay, sol.stats["num_steps"]


    def solve_affine(self, t0, y0, t1, u0, slope, gap, base):
        """:meth:`solve` with u(t) = u0 + slope · t (the open-loop voltage ramp of §4).
        Returns (t, y, hit, ok, steps, (max |i|, max |u|) at :data:`PEAK_POINTS` interior
        points of the segment, from the solver's dense output)."""
        sol = diffrax.diffeqsolve(
            self.term, self.solver, t0, t1, None, y0, (u0, gap, base, slope),
            saveat=diffrax.SaveAt(t1=True, dense=True), stepsize_controller=self.controller,
            event=self.event, max_steps=self.max_steps, throw=False)
        okay = _okay(sol.result)
        t_hit = sol.ts[-1]
        # interior points of [t0, t_hit] (the ends are the caller's: the switches there)
        frac = jnp.arange(1, PEAK_POINTS + 1, dtype=t_hit.dtype) / (PEAK_POINTS + 1)
        span = jnp.where(okay & (t_hit > t0), t_hit - t0, 0.0)
        ts = t0 + span * frac
        ys = jax.vmap(sol.evaluate)(ts)
        us = u0 + slope * ts
        cur = jnp.abs(self.current(ys, us))
        peaks = (jnp.max(jnp.where(jnp.isfinite(cur), cur, 0.0)), jnp.max(jnp.abs(us)))
        return (t_hit, tuple(c[-1] for c in sol.ys), jnp.asarray(sol.event_mask) & okay,
                okay, sol.stats["num_steps"], peaks)


class _Reference:
    """ω_r(θ), t_r(θ), a_r(θ), e_θ from δt for a ConstantSpeed or a SpeedProfile (§1)."""

    def __init__(self, ref, dtype):
        self.ref = ref
        self.constant = isinstance(ref, ConstantSpeed)
        self.dtype = dtype
        if self.constant:
            self.wr = jnp.asarray(ref.speed_rad_s, dtype)

    def speed_at(self, theta):
        if self.constant:
            return self.wr
        return jnp.asarray(self.ref.speed_at(theta), self.dtype)

    def time_at(self, theta):
        if self.constant:
            return theta / self.wr
        return jnp.asarray(self.ref.time_at(theta), self.dtype)

    def position_error(self, theta, dt):
        """θ_r(t) − θ for t = t_r(θ) + dt (eq. 5): ω_r δt, or the profile's exact advance."""
        if self.constant:
            return self.wr * dt
        return jnp.asarray(self.ref.angle_advance_rad(theta, dt), self.dtype)

    def feedforward(self, theta, kff, ka):
        """u_ff = K_ff ω_r(θ) + K_a a_r(θ) (eq. 6 with the acceleration term, §1)."""
        if self.constant:
            return kff * self.wr
        return kff * self.speed_at(theta) + ka * jnp.asarray(self.ref.acceleration_at(theta),
                                                            self.dtype)


class _Common:
    """What both update kinds read off the scenario (module docstring)."""

    def __init__(self, sc: Scenario, loop: TimeDomain, startup: bool = False):
        check_time_domain(sc, loop, startup=startup)
        self.dtype = dtype = jnp.result_type(sc.plant.initial_speed_rad_s)
        self.f = f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        self.plant = _Plant(sc, loop, dtype)
        self.ref = _Reference(sc.reference, dtype)
        self.dth = f(2.0 * math.pi / sc.ppr)
        self.kff, self.ka = feedforward_gains(sc, sc.reference, dtype)
        self.limit = voltage_limit(sc, dtype)
        self.delayed = sc.actuator.delay_s is not None
        self.tau = f(sc.actuator.delay_s) if self.delayed else None
        res = sc.encoder.timer_resolution_s
        self.res = None if res is None else f(res)
        self.schedule_on = getattr(sc.controller, "schedule_on", "reference")
        self.zero = jnp.zeros((), dtype)
        self.i0 = jnp.zeros((), jnp.int32)

    def stamp_round(self, t):
        """The event-driven loop's timer: t_m = res · round(t / res) (res = 0: exact)."""
        res = self.res
        if res is None:
            return t
        return jnp.where(res > 0, res * jnp.round(t / jnp.where(res > 0, res, 1.0)), t)

    def stamp_floor(self, t):
        """The time-driven loop's free-running timer: floor(t / res) · res."""
        res = self.res
        if res is None:
            return t
        return jnp.where(res > 0, res * jnp.floor(t / jnp.where(res > 0, res, 1.0)), t)


class _PulseCarry(NamedTuple):
    t: jnp.ndarray
    y: tuple                # (φ, ω[, i]), θ = k Δθ + φ
    u: jnp.ndarray          # the acting voltage
    pend: tuple             # (t_out, u_out, valid) with a delay, else ()
    ctrl: tuple             # the law's state
    k: jnp.ndarray          # pulses so far
    stamp: jnp.ndarray      # t_m of the newest pulse
    interval: jnp.ndarray   # the last pulse interval of the stamps (period estimate)
    status: jnp.ndarray
    failed_at: jnp.ndarray
    stats: WindowStats
    t_first: jnp.ndarray
    t_last: jnp.ndarray
    obs_max: tuple
    steps: jnp.ndarray      # solver steps (whole run)


def _scatter_rows(values, rows, n):
    """Rows 1 … n of the trace from per-iteration values with their row (0: none); rows
    never written (after a failure) repeat the last written one."""
    idx = jnp.where(rows > 0, rows - 1, n)
    written = jnp.zeros((n,), bool).at[idx].set(True, mode="drop")
    src = jax.lax.cummax(jnp.where(written, jnp.arange(n), -1))
    src = jnp.clip(src, 0, n - 1)

    def one(v):
        out = jnp.zeros((n,) + v.shape[1:], v.dtype).at[idx].set(v, mode="drop")
        return out[src]

    return jax.tree.map(one, values)


def time_domain(sc: Scenario, loop: TimeDomain, n_updates: int, settle_updates: int,
                trace: bool) -> Result:
    """The time-domain loop of one scenario (module docstring, docs/startup.md §3).

    ``n_updates`` pulses (``update="pulse"``) or samples (``"sample"``), the first
    ``settle_updates`` of them settling; ``trace``: keep one row per update. Returns the
    :class:`~edcjax.result.Result` of the other loops, ``loop="time_domain"`` (pulse
    updates, rows are pulses) or ``"time_domain_sample"`` (rows are samples).
    :func:`edcjax.simulate` vmaps and jits it.
    """
    cm = _Common(sc, loop)
    if loop.update == "sample":
        return _sample_loop(sc, loop, cm, n_updates, settle_updates, trace)
    return _pulse_loop(sc, loop, cm, n_updates, settle_updates, trace)


def _pulse_loop(sc, loop, cm: _Common, n_updates, settle_updates, trace,
                with_steps: bool = False):
    """update="pulse": one scan iteration per pulse (two with a delay: the output instant).
    ``with_steps``: return (Result, the solver's steps over the run) (the benchmark's)."""
    dtype, f, plant, ref, dth, zero, i0 = cm.dtype, cm.f, cm.plant, cm.ref, cm.dth, cm.zero, cm.i0
    limit, delayed, tau = cm.limit, cm.delayed, cm.tau
    n_iter = n_updates * (2 if delayed else 1)
    scheduled = not (ref.constant and cm.schedule_on == "reference")

    def law_at(theta, interval):
        """The law at the pulse angle θ: ω_e per ``schedule_on`` ("measured": the period
        estimate Δθ/T_k of the stamps, §4), u_ff,k of §1."""
        w_e = dth / interval if cm.schedule_on == "measured" else ref.speed_at(theta)
        uff = ref.feedforward(theta, cm.kff, cm.ka)
        return sc.controller.law(OperatingPoint(speed_rad_s=w_e, feedforward_V=uff), dtype)

    # As edcjax.spatial_profile: before a pulse interval has been measured the "last
    # interval" is Δθ/ω_r(θ_0) (so pulse 0's law is realised at ω_r(θ_0)); a stamp interval
    # of zero (a timer coarser than the pulse period) keeps the previous one.
    interval0 = dth / ref.speed_at(zero)
    law0 = law_at(zero, interval0)  # ConstantSpeed: realised once at ω_r, as the spatial scan
    # Pulse 0 at θ = 0, t = 0 (as the spatial scan): the law steps with e_t = 0.
    cmd0, ctrl0, aux0 = law0.step(
        law0.init(), Measurement(time_error_s=zero, reference_minus_pulse_rad=zero,
                                 pulse_age_s=zero), limit)
    u0 = cmd0.u_applied_V
    has_observer = "estimated_position_error_rad" in aux0
    w0 = f(sc.plant.initial_speed_rad_s)
    # The third-order plant starts with the current the second-order one has (as both scans).
    y0 = (zero, w0) + (((u0 - plant.k * w0) / plant.R,) if plant.third else ())
    status0 = initial_status(sc, dth / ref.speed_at(zero))
    if not ref.constant:  # a profile through standstill is the start-up's (§1)
        status0 = jnp.where(jnp.min(sc.reference.speeds_rad_s) > 0, status0,
                            Status.INVALID).astype(jnp.int32)
    carry0 = _PulseCarry(
        t=zero, y=y0, u=u0, pend=(zero, u0, jnp.asarray(False)) if delayed else (),
        ctrl=ctrl0, k=i0, stamp=zero, interval=interval0, status=status0,
        failed_at=jnp.where(status0 == Status.OK, -1, 0).astype(jnp.int32),
        stats=WindowStats.start(u0, dtype), t_first=zero, t_last=zero,
        obs_max=(zero,) if has_observer else (), steps=i0)
    never = f(jnp.finfo(dtype).max / 4)

    def body(c: _PulseCarry, _):
        ok = c.status == Status.OK
        done = ~ok | (c.k >= n_updates)
        base = c.k.astype(dtype) * dth  # the last pulse's angle: θ = base + φ
        t_sched = jnp.where(c.pend[2], c.pend[0], never) if delayed else never
        # No pulse within Δθ/(min_speed_fraction · ω_r): a stall (module docstring).
        horizon = c.t + dth / (loop.min_speed_fraction * ref.speed_at(base))
        t_end = jnp.where(done, c.t, jnp.minimum(t_sched, horizon))
        t1, y1, hit, solved, steps = plant.solve(c.t, c.y, t_end, c.u, dth, base)
        hit = hit & ~done
        at_sched = ~hit & ~done & solved & (t_end == t_sched)
        # at a pulse, φ is measured from the new pulse's angle on (φ − Δθ ≈ 0)
        y1 = (jnp.where(hit, y1[0] - dth, y1[0]),) + tuple(y1[1:])
        w1 = y1[1]
        finite = solved & jnp.all(jnp.isfinite(jnp.stack([t1, *y1])))
        u_act, pend = c.u, c.pend
        if delayed:  # an output instant of the computational delay: the pending u acts
            is_out = at_sched & c.pend[2]
            u_act = jnp.where(is_out, c.pend[1], u_act)
            pend = (pend[0], pend[1], pend[2] & ~is_out)

        # --- the pulse: stamp, e_t = t_r(θ_k) − t_m (eq. 4), the law's step
        k1 = c.k + 1
        theta_k = k1.astype(dtype) * dth
        t_ref = ref.time_at(theta_k)
        t_m = cm.stamp_round(t1)
        interval = t_m - c.stamp
        interval = jnp.where(interval > 0, interval, c.interval)
        law = law_at(theta_k, interval) if scheduled else law0
        dt_seen = t_m - t_ref
        meas = Measurement(time_error_s=-dt_seen,
                           reference_minus_pulse_rad=ref.position_error(theta_k, dt_seen),
                           pulse_age_s=zero)
        cmd, ctrl_n, aux = law.step(c.ctrl, meas, limit)
        w_r = ref.speed_at(theta_k)
        stall = ~done & ~hit & ~at_sched
        good, status = check_update(
            c.status, finite & jnp.where(hit, jnp.isfinite(cmd.u_applied_V), True),
            ~stall & jnp.where(hit, w1 > loop.min_speed_fraction * w_r, True),
            jnp.where(hit, w1 <= loop.max_speed_fraction * w_r, True))
        status = jnp.where(done, c.status, status)
        failed_at = jnp.where(ok & ~done & ~good, k1, c.failed_at)
        upd = hit & good
        dt_true = t1 - t_ref
        e_theta = ref.position_error(theta_k, dt_true)  # the true e_θ (eq. 5)
        u_app = cmd.u_applied_V
        if delayed:  # u_k acts from t_k + τ
            pend = (jnp.where(upd, t1 + tau, pend[0]), jnp.where(upd, u_app, pend[1]),
                    pend[2] | upd)
        else:
            u_act = jnp.where(upd, u_app, u_act)
        in_win = upd & (k1 > settle_updates)
        stats, obs = window_update(c.stats, c.obs_max, upd, in_win, e_theta, u_app, cmd,
                                   limit is not None, aux)
        # a failed scenario keeps its last good state (the failing solve's end is dropped)
        adv = ~done & (status == Status.OK)
        new = _PulseCarry(
            t=jnp.where(adv, t1, c.t), y=freeze(adv, y1, c.y), u=u_act, pend=pend,
            ctrl=freeze(upd, ctrl_n, c.ctrl), k=jnp.where(upd, k1, c.k),
            stamp=jnp.where(upd, t_m, c.stamp), interval=jnp.where(upd, interval, c.interval),
            status=status, failed_at=failed_at, stats=stats,
            t_first=jnp.where(in_win & (c.stats.count == 0), t1, c.t_first),
            t_last=jnp.where(in_win, t1, c.t_last), obs_max=obs,
            steps=c.steps + jnp.where(done, 0, steps).astype(jnp.int32))
        out = None
        if trace:
            out = (jnp.where(upd, k1, 0),
                   (t1, e_theta, w1, u_app, cmd.u_command_V, -dt_true,
                    plant.current(y1, u_act), w_r,
                    aux.get("estimated_position_error_rad", zero),
                    aux.get("estimated_speed_error_rad_s", zero)))
        return new, out

    final, ys = jax.lax.scan(body, carry0, None, length=n_iter)

    summary = window_summary(final.stats, final.t_last - final.t_first, final.status,
                             final.failed_at, final.obs_max)
    tr = None
    if trace:
        rows, vals = ys
        t_s, e, w, u, ucmd, et, cur, wref, eh, dwh = _scatter_rows(vals, rows, n_updates)
        upd = jnp.arange(1, n_updates + 1, dtype=jnp.int32)
        fields = dict(
            update=upd, t_s=t_s, position_error_rad=e, omega_rad_s=w, u_V=u,
            theta_rad=upd.astype(dtype) * dth, time_error_s=et,
            u_command_V=ucmd if limit is not None else None, current_A=cur,
            estimated_position_error_rad=eh if has_observer else None,
            estimated_omega_rad_s=wref + dwh if has_observer else None)
        if not ref.constant:
            fields["reference_speed_rad_s"] = wref
        tr = Trace(**fields)
    result = Result(summary=summary, trace=tr, loop="time_domain")
    return (result, final.steps) if with_steps else result


def pulse_loop_with_steps(sc: Scenario, loop: TimeDomain, n_pulses: int):
    """(e_θ per pulse, status, solver steps) of the pulse loop (benchmarks/timedomain_solvers.py)."""
    res, steps = _pulse_loop(sc, loop, _Common(sc, loop), n_pulses, 0, True, with_steps=True)
    return res.trace.position_error_rad, res.summary.status, steps


class _Interval(NamedTuple):
    """The inner loop's state over one sample interval (update="sample")."""

    t: jnp.ndarray
    y: tuple
    k: jnp.ndarray
    stamp: jnp.ndarray
    got: jnp.ndarray
    u: jnp.ndarray
    pend: tuple
    w_min: jnp.ndarray
    ok: jnp.ndarray
    steps: jnp.ndarray
    count: jnp.ndarray


class _SampleCarry(NamedTuple):
    iv: _Interval
    ctrl: tuple
    j: jnp.ndarray
    status: jnp.ndarray
    failed_at: jnp.ndarray
    stats: WindowStats
    n_settle: jnp.ndarray
    obs_max: tuple


def _sample_loop(sc, loop, cm: _Common, n_updates, settle_updates, trace) -> Result:
    """update="sample": a scan over samples; within each sample interval a while loop of
    solves stopped at every pulse (stamped) and at the output instant of a delay.

    The scan over samples has the fixed length n_updates; the pulses within a sample are an
    ``equinox.internal.while_loop`` (checkpointed, so reverse-mode works) bounded by
    ``loop.max_steps`` events per sample, because their number depends on the (possibly
    traced) speed.
    """
    import equinox.internal as eqxi

    dtype, f, plant, ref, dth, zero, i0 = cm.dtype, cm.f, cm.plant, cm.ref, cm.dth, cm.zero, cm.i0
    limit, delayed, tau = cm.limit, cm.delayed, cm.tau
    T = f(loop.sample_period_s)
    wr = ref.wr
    kff = cm.kff
    law = sc.controller.law(OperatingPoint(speed_rad_s=wr, feedforward_V=kff * wr), dtype)

    def control(ctrl, k, stamp, t_j):
        # the newest pulse k with its stamp, read at t_j (as edcjax.timedriven)
        age = t_j - stamp
        ref_minus_pulse = wr * t_j - k.astype(dtype) * dth
        meas = Measurement(time_error_s=age - ref_minus_pulse / wr,
                           reference_minus_pulse_rad=ref_minus_pulse, pulse_age_s=age)
        return law.step(ctrl, meas, limit)

    # t_0 = 0: θ = 0 is pulse 0, stamped at 0; the controller steps there (as timedriven).
    cmd0, ctrl0, aux0 = control(law.init(), i0, zero, zero)
    u0 = cmd0.u_applied_V
    has_observer = "estimated_position_error_rad" in aux0
    w0 = f(sc.plant.initial_speed_rad_s)
    y0 = (zero, w0) + (((u0 - plant.k * w0) / plant.R,) if plant.third else ())
    status0 = initial_status(sc, T)
    iv0 = _Interval(t=zero, y=y0, k=i0, stamp=zero, got=jnp.asarray(False), u=u0,
                    pend=(zero, u0, jnp.asarray(False)) if delayed else (), w_min=w0,
                    ok=jnp.asarray(True), steps=i0, count=i0)
    carry0 = _SampleCarry(
        iv=iv0, ctrl=ctrl0, j=i0, status=status0,
        failed_at=jnp.where(status0 == Status.OK, -1, 0).astype(jnp.int32),
        stats=WindowStats.start(u0, dtype), n_settle=i0, obs_max=(zero,) if has_observer else ())

    def interval(iv: _Interval, t_j):
        """[t, t_j]: solves stopped at each pulse and at the pending output."""

        def cond(v):
            return v.ok & (v.t < t_j)

        def one(v: _Interval):
            t_end = t_j
            if delayed:
                t_end = jnp.where(v.pend[2], jnp.minimum(v.pend[0], t_j), t_j)
            base = v.k.astype(dtype) * dth
            t1, y1, hit, solved, steps = plant.solve(v.t, v.y, t_end, v.u, dth, base)
            y1 = (jnp.where(hit, y1[0] - dth, y1[0]),) + tuple(y1[1:])
            ok = solved & jnp.all(jnp.isfinite(jnp.stack([t1, *y1])))
            u, pend = v.u, v.pend
            if delayed:
                is_out = ~hit & v.pend[2] & (t_end == v.pend[0])
                u = jnp.where(is_out, v.pend[1], u)
                pend = (pend[0], pend[1], pend[2] & ~is_out)
            # the reached end is exactly t_j (diffrax stops at t1), so the loop ends there
            t1 = jnp.where(~hit & (t_end == t_j), t_j, t1)
            return _Interval(
                t=t1, y=y1, k=jnp.where(hit, v.k + 1, v.k),
                stamp=jnp.where(hit, cm.stamp_floor(t1), v.stamp), got=v.got | hit, u=u,
                pend=pend, w_min=jnp.minimum(v.w_min, y1[1]), ok=ok,
                steps=v.steps + steps.astype(jnp.int32), count=v.count + 1)

        return eqxi.while_loop(cond, one, iv, max_steps=loop.max_steps, kind="checkpointed")

    def body(c: _SampleCarry, _):
        ok = c.status == Status.OK
        j1 = c.j + 1
        t_j = j1.astype(dtype) * T
        iv = c.iv._replace(got=jnp.asarray(False), w_min=c.iv.y[1], ok=jnp.asarray(True))
        # a failed scenario solves nothing more (a zero-length interval)
        iv = interval(iv, jnp.where(ok, t_j, c.iv.t))
        cmd, ctrl_n, aux = control(c.ctrl, iv.k, iv.stamp, t_j)
        w1 = iv.y[1]
        finite = iv.ok & (iv.t == t_j) & jnp.isfinite(cmd.u_applied_V)
        good, status = check_update(c.status, finite, iv.w_min > loop.min_speed_fraction * wr,
                                    w1 <= loop.max_speed_fraction * wr)
        failed_at = jnp.where(ok & ~good, j1, c.failed_at)
        u_app = cmd.u_applied_V
        if delayed:  # u_j acts from t_j + τ
            iv_n = iv._replace(pend=(t_j + tau, u_app, jnp.asarray(True)))
        else:
            iv_n = iv._replace(u=u_app)
        e_theta = wr * t_j - (iv.k.astype(dtype) * dth + iv.y[0])  # θ_r − θ (eq. 5)
        in_win = good & (j1 > settle_updates)
        stats, obs = window_update(c.stats, c.obs_max, good, in_win, e_theta, u_app, cmd,
                                   limit is not None, aux)
        new = _SampleCarry(
            iv=freeze(good, iv_n, c.iv), ctrl=freeze(good, ctrl_n, c.ctrl),
            j=jnp.where(good, j1, c.j), status=status, failed_at=failed_at, stats=stats,
            n_settle=jnp.where(good & (j1 == settle_updates), iv.k, c.n_settle), obs_max=obs)
        out = None
        if trace:
            out = (good, (t_j, e_theta, w1, u_app, cmd.u_command_V, plant.current(iv.y, u_app),
                          iv.k, iv.stamp, iv.got, aux.get("estimated_position_error_rad", zero),
                          aux.get("estimated_speed_error_rad_s", zero)))
        return new, out

    final, ys = jax.lax.scan(body, carry0, None, length=n_updates)

    stats = final.stats
    count = stats.count
    cnt_f = count.astype(dtype)
    mean, deviation = stats.mean_and_deviation()
    has = count > 0
    summary = Summary(
        deviation_rad=deviation, mean_position_error_rad=mean,
        update_rate_Hz=jnp.where(has, 1.0 / T, zero), status=final.status,
        failed_at_update=final.failed_at, n_window_updates=count, u_min_V=stats.u_min,
        u_max_V=stats.u_max, saturated_fraction=stats.saturated_fraction(),
        pulse_rate_Hz=jnp.where(has, (final.iv.k - final.n_settle).astype(dtype)
                                / (jnp.maximum(cnt_f, 1.0) * T), zero),
        max_observer_error_rad=final.obs_max[0] if has_observer else None, missed_pulses=i0)
    tr = None
    if trace:
        good, vals = ys
        rows = jnp.where(good, jnp.arange(1, n_updates + 1, dtype=jnp.int32), 0)
        t_s, e, w, u, ucmd, cur, cnt, stamp, got, eh, dwh = _scatter_rows(vals, rows, n_updates)
        upd = jnp.arange(1, n_updates + 1, dtype=jnp.int32)
        tr = Trace(
            update=upd, t_s=upd.astype(dtype) * T, position_error_rad=e, omega_rad_s=w, u_V=u,
            pulse_count=cnt, last_pulse_time_s=stamp, new_pulse=got, u_command_V=ucmd,
            current_A=cur, estimated_position_error_rad=eh if has_observer else None,
            estimated_omega_rad_s=wr + dwh if has_observer else None)
    return Result(summary=summary, trace=tr, loop="time_domain_sample")


# ------------------------------------------------------------------ start-up (§4)
STALL_S = 5.0
"""A start-up segment with no pulse for this long [s] is a stall (as edcjax.reference_startup's
default ``max_segment_s``): from rest the pulse intervals are long, so no speed threshold
relative to ω_r applies (docs/startup.md §4)."""


PEAK_POINTS = 16
"""Interior points per start-up segment at which the dense output (the solver's own
interpolant, of the method's order) is read for the peak current and voltage (docs/startup.md
§4). A segment is at most a pulse interval or a sample period; an interior maximum of |i| is
found to within the interpolant's error plus the curvature between points: for a smooth
maximum of height I and width w ≳ the segment, (π/17)²/2 ≈ 2 % of its rise at worst, far
less in the cases measured (the peaks of the start-up lie at the switches)."""


class TimeDomainStartup(NamedTuple):
    """What :func:`time_domain_startup` returns.

    Attributes:
        result: a :class:`~edcjax.result.Result` (``loop="time_domain"``) whose trace has one
            row per pulse in pulse order, ``n_iterations`` rows: row j is pulse j + 1 where
            ``update`` ≥ 1; rows the run did not reach (or after the hand-over) have
            ``update`` = 0. Columns: ``update`` (k), ``t_s`` (true t_k), ``theta_rad`` (the true
            pulse angle (k − 1 + f) Δθ), ``omega_rad_s``, ``u_V`` (acting from pulse k: the
            open-loop ramp's value at t_k in the open loop; the update's output, after the
            limit, in the closed loop, also with a delay, where it acts from t_k + τ),
            ``u_command_V``, ``current_A`` (third order: i(t_k); second order: (u_V − k ω)/R),
            ``time_error_s`` (e_t of the stamps, 0 in the open loop), ``position_error_rad``
            (e_θ = θ_r(t_k) − θ_k, true; 0 in the open loop), ``reference_speed_rad_s`` (ω_r(θ_k),
            NaN in the open loop), ``phase`` (0 open loop, 1 time-domain closed loop). The
            summary's statistics cover the closed-loop pulses.
        start: the :class:`~edcjax.spatial_profile.SpatialStart` at the hand-over pulse (with
            ``handover=False``, or if no hand-over happened: the state at the last pulse).
        handover_pulse: k of the hand-over (int32), −1 if none.
        speed_estimate_rad_s: ω̂ at each row's pulse (NaN where no row).
        steps: the solver's steps over the run (int32).
        peak_current_A, peak_voltage_V: per scan iteration (segment), max |i| and |u| over
            it: the segment's start, :data:`PEAK_POINTS` interior points of the dense output,
            its end before and after the switches there (the ramp capped at the limit, a
            delayed output acting, the update's output); 0 where the iteration did not run
            (after the hand-over, a failure).
        peak_start_s: the start time of each segment (to mask them by the window's end).
    """

    result: Result
    start: object
    handover_pulse: jnp.ndarray
    speed_estimate_rad_s: jnp.ndarray
    steps: jnp.ndarray
    peak_current_A: jnp.ndarray = None
    peak_voltage_V: jnp.ndarray = None
    peak_start_s: jnp.ndarray = None


class _Start:
    """What both start-up engines (:func:`time_domain_startup`, ``update="pulse"``, and
    :func:`_startup_sample`, ``"sample"``) share (docs/startup.md §4): the settings read off
    the scenario and the :class:`~edcjax.startup.StartUp`, the pulse angles, the segment to
    the next pulse or scheduled instant with the open-loop ramp's and the delay's switches,
    the speed estimate from the stamps, the "ramp" strategy's anchor and re-anchored ramp,
    issuing an update's output, and the trace of the pulse rows. Their carries have the
    fields t, y, u0, slope, pend, k, est, anchor that these read."""

    def __init__(self, sc: Scenario, startup, cm: _Common):
        f, dtype = cm.f, cm.dtype
        self.cm = cm
        self.lim = f(sc.actuator.limit_V())
        self.prof = sc.reference
        speeds = f(self.prof.speeds_rad_s)
        self.w_star = speeds[-1]
        self.frac = float(startup.first_pulse_fraction)
        self.strategy = startup.strategy
        self.estimate = startup.speed_estimate
        # α of the re-anchored ramp: the profile's largest (ω_i² − ω_(i−1)²)/(2Θ_i) (§4)
        self.alpha = jnp.max((speeds[1:] ** 2 - speeds[:-1] ** 2)
                             / (2.0 * f(self.prof.ramp_length_rad)))
        # the open-loop ramp u(t) = r t ("ramp"; "edc": no ramp) and where it reaches the limit
        self.slope0 = f(startup.ramp_V_per_s) if self.strategy == "ramp" else cm.zero
        self.t_cap = self.lim / self.slope0 if self.strategy == "ramp" else None
        self.never = f(jnp.finfo(dtype).max / 4)
        z = cm.zero
        self.y0 = (z, z) + ((z,) if cm.plant.third else ())  # at rest: θ = ω = (i =) 0

    def pulse_angle(self, k):
        """Pulse k ≥ 1 at (k − 1 + f) Δθ, the rest (k = 0) at 0."""
        cm = self.cm
        return jnp.where(k >= 1, (k.astype(cm.dtype) - 1.0 + self.frac) * cm.dth, cm.zero)

    def ramp(self, w_hat, start_rad):
        """The "ramp" strategy's reference: linear from ω̂_N to ω_* at α from ``start_rad``,
        then held at ω_* (a floor of 1e-9 Δθ on its length for ω̂_N = ω_*)."""
        w_star = self.w_star
        length = jnp.maximum(jnp.abs(w_star ** 2 - w_hat ** 2) / (2.0 * self.alpha),
                             1e-9 * self.cm.dth)
        return SpeedProfile(jnp.stack([w_hat, w_star]), start_rad[None], length[None],
                            self.cm.ka, "linear")

    def segment(self, c, done, t_first=None):
        """Integrate from c.t to the earliest of the next pulse (the event), ``t_first``
        (the next sample; None: none), the pending output of a delay, the open-loop ramp's
        end at the limit and c.t + :data:`STALL_S`; then the switches at a scheduled
        instant (the ramp capped at the limit; the pending output acting, before
        ``t_first`` only). Returns (t1, y1 with φ from the new pulse's angle at a hit, hit,
        at_sched, t_end, finite, steps, (u0, slope, pend))."""
        cm, never = self.cm, self.never
        base = self.pulse_angle(c.k)
        gap = self.pulse_angle(c.k + 1) - base
        t_sched = never if t_first is None else t_first
        if cm.delayed:
            t_sched = jnp.minimum(t_sched, jnp.where(c.pend[2], c.pend[0], never))
        ramping = c.slope > 0
        if self.strategy == "ramp":
            t_sched = jnp.minimum(t_sched, jnp.where(ramping & (c.t < self.t_cap), self.t_cap,
                                                     never))
        t_end = jnp.where(done, c.t, jnp.minimum(t_sched, c.t + STALL_S))
        # u(t) = u0 + slope · t over the segment (slope > 0 only on the open-loop ramp); an
        # instant already reached (the sample at t = 0) runs without integrating
        t1, y1, hit, solved, steps, inner = cm.plant.solve_affine(c.t, c.y, t_end, c.u0,
                                                                  c.slope, gap, base)
        hit = hit & ~done
        at_sched = ~hit & ~done & solved & (t_end == t_sched)
        y1 = (jnp.where(hit, y1[0] - gap, y1[0]),) + tuple(y1[1:])
        finite = solved & jnp.all(jnp.isfinite(jnp.stack([t1, *y1])))
        u0, slope, pend = c.u0, c.slope, c.pend
        if self.strategy == "ramp":  # the ramp reaches the limit: u = limit from here
            capped = at_sched & ramping & (t1 >= self.t_cap)
            u0 = jnp.where(capped, self.lim, u0)
            slope = jnp.where(capped, cm.zero, slope)
        if cm.delayed:  # an output instant: the pending u acts
            is_out = at_sched & pend[2] & (t_end == pend[0])
            if t_first is not None:
                is_out = is_out & (t_end < t_first)
            u0 = jnp.where(is_out, pend[1], u0)
            slope = jnp.where(is_out, cm.zero, slope)
            pend = (pend[0], pend[1], pend[2] & ~is_out)
        # the segment's extremes (docs/startup.md §4): start, interior (dense output), end
        # with the voltage acting before and after the switches there
        plant = cm.plant
        u_start, u_pre, u_post = c.u0 + c.slope * c.t, c.u0 + c.slope * t1, u0 + slope * t1
        i_ends = jnp.stack([plant.current(c.y, u_start), plant.current(y1, u_pre),
                            plant.current(y1, u_post)])
        peak_i = jnp.maximum(inner[0], jnp.max(jnp.abs(i_ends)))
        peak_u = jnp.maximum(inner[1], jnp.max(jnp.abs(jnp.stack([u_start, u_pre, u_post]))))
        self.last_peaks = (peak_i, peak_u)
        return t1, y1, hit, at_sched, t_end, finite, steps, (u0, slope, pend)

    def peaks_after(self, run, t0, y1, t1, u0, slope):
        """(t0, max |i|, max |u|) of an iteration: the segment's (:meth:`segment`) and the
        update's output acting at its end; zeros where the iteration did not run."""
        u = u0 + slope * t1
        i = jnp.abs(self.cm.plant.current(y1, u))
        peak_i = jnp.maximum(self.last_peaks[0], i)
        peak_u = jnp.maximum(self.last_peaks[1], jnp.abs(u))
        ok = run & jnp.isfinite(peak_i) & jnp.isfinite(peak_u)
        return (t0, jnp.where(ok, peak_i, 0.0), jnp.where(ok, peak_u, 0.0))

    def speed_estimate(self, est, theta_k, stamp):
        """ω̂_k from the stamps (§4; the rest state counts as pulse 0): "period" v_2 =
        Δθ_k/T_k (inf for T_k = 0), "accel" v_2 + (v_2 − v_1) T_k/(T_(k−1) + T_k). Returns
        (T_k, ω̂_k, the estimator's new (stamp, θ, v, T))."""
        c_prev, th_prev, v_prev, T_prev = est
        T_k = stamp - c_prev
        # Double where: the arithmetic sees only finite values (T = 1 where T_k = 0, which
        # every iteration without a new pulse has), the inf is selected last. An inf inside
        # the product (v2 − v_prev) · T_k would give 0 · inf = NaN in the reverse pass even
        # where the forward value is masked (jax.grad through the "ramp" anchor).
        moved = T_k > 0
        v2 = (theta_k - th_prev) / jnp.where(moved, T_k, 1.0)
        if self.estimate == "period":
            w_hat = v2
        else:
            w_hat = v2 + (v2 - v_prev) * T_k / jnp.where(T_prev + T_k > 0, T_prev + T_k, 1.0)
        w_hat = jnp.where(moved, w_hat, jnp.inf)
        return T_k, w_hat, (stamp, theta_k, jnp.where(moved, v2, self.cm.zero), T_k)

    def anchor(self, starts_here, w_hat, theta_k, stamp, old):
        """The "ramp" reference's anchor (ω̂_N, θ_N, c_N) set at pulse N (ω_* for a
        non-finite ω̂_N)."""
        new = (jnp.where(jnp.isfinite(w_hat), w_hat, self.w_star), theta_k, stamp)
        return jax.tree.map(lambda a, b: jnp.where(starts_here, a, b), new, old)

    def issue(self, when, t_now, u_app, u0, slope, pend):
        """An update's output at t_now: acting at once (the ramp's slope gone), or from
        t_now + τ with a delay. Returns (u0, slope, pend)."""
        cm = self.cm
        if cm.delayed:
            return u0, slope, (jnp.where(when, t_now + cm.tau, pend[0]),
                               jnp.where(when, u_app, pend[1]), pend[2] | when)
        return jnp.where(when, u_app, u0), jnp.where(when, cm.zero, slope), pend

    @staticmethod
    def trace(rows, vals, n):
        """The pulse rows (row j: pulse j + 1 where ``update`` ≥ 1, else zeros) from the
        scan's (row, values) and ω̂ per row (NaN where no row)."""
        idx = jnp.where(rows > 0, rows - 1, n)
        t_s, th, w, u, ucmd, cur, et, e, wref, phase, what = (
            jnp.zeros((n,) + v.shape[1:], v.dtype).at[idx].set(v, mode="drop") for v in vals)
        upd_col = jnp.zeros((n,), jnp.int32).at[idx].set(rows, mode="drop")
        wref = jnp.where(upd_col > 0, wref, jnp.nan)
        what = jnp.where(upd_col > 0, what, jnp.nan)
        trace = Trace(update=upd_col, t_s=t_s, position_error_rad=e, omega_rad_s=w, u_V=u,
                      theta_rad=th, time_error_s=et, u_command_V=ucmd, current_A=cur,
                      reference_speed_rad_s=wref, phase=phase)
        return trace, what


class _StartCarry(NamedTuple):
    t: jnp.ndarray
    y: tuple                # (φ, ω[, i]), θ = θ_k + φ (θ_0 = 0: the rest)
    u0: jnp.ndarray         # acting u = u0 + slope · t (the open-loop ramp: slope > 0)
    slope: jnp.ndarray
    pend: tuple             # (t_out, u_out, valid) with a delay, else ()
    ctrl: tuple
    k: jnp.ndarray
    closed: jnp.ndarray     # the controller acts (from pulse 1 "edc", N "ramp")
    handed: jnp.ndarray
    est: tuple              # (stamp, θ, v, T) of the last pulse (the rest: zeros)
    w_hat: jnp.ndarray
    interval: jnp.ndarray   # the last stamp interval T_k
    anchor: tuple           # (ω̂_N, θ_N, t_r(θ_N)) of the "ramp" reference
    t_ref: jnp.ndarray      # t_r(θ_k) at the last pulse (accumulated per pulse, no drift)
    u_out: jnp.ndarray
    status: jnp.ndarray
    failed_at: jnp.ndarray
    stats: WindowStats
    steps: jnp.ndarray


def time_domain_startup(sc: Scenario, startup, loop: TimeDomain, n_iterations: int,
                        handover: bool) -> TimeDomainStartup:
    """The start-up from standstill in the time domain (docs/startup.md §4), the engine of
    :func:`edcjax.startup.startup`; pure, vmappable (one scenario).

    Args:
        sc: the scenario; its reference a :class:`~edcjax.profiles.SpeedProfile` (ω_* its
            final speed; ``"edc"``: from ω_0 = 0), ``actuator.voltage_limit_V`` set.
        startup: :class:`edcjax.startup.StartUp` (strategy, first_pulse_fraction,
            speed_estimate, ramp_V_per_s, open_loop_pulses, handover_fraction).
        loop: :class:`~edcjax.loops.TimeDomain` with ``update="pulse"`` (the event-driven
            controller; ``"sample"`` is not implemented here: a ValueError).
        n_iterations: the scan length (static): at least the pulses to run, plus one output
            instant per pulse with a delay, plus 2 (the end of the open-loop ramp).
        handover: stop at the hand-over pulse (static); False: run all iterations.

    At t = 0: θ = 0, ω = 0, i = 0. Pulse k at (k − 1 + f) Δθ, stamped (true, or
    res · round(t/res)). Speed estimate ω̂_k (``speed_estimate``): "period" Δθ_k/T_k;
    "accel" v_2 + (v_2 − v_1) T_k/(T_(k−1) + T_k), the rest state as pulse 0 (v_1 = 0,
    T_0 = 0, so ω̂_1 = 2θ_1/t_1). "edc": u = clip(K_a a_r(0)) before pulse 1, t_r(θ) of the
    profile; "ramp": u(t) = min(r t, limit) until pulse N = open_loop_pulses (a scheduled
    stop where the ramp reaches the limit), then the controller on the linear ramp from
    ω̂_N to ω_* at α (the profile's largest (ω_i² − ω_(i−1)²)/(2Θ_i)), anchored at pulse
    N's stamp: t_r(θ) = c_N + time_advance_s(θ_N, θ), held at ω_* after it (decelerating
    at α if ω̂_N > ω_*). At a closed-loop pulse the law is realised at ω_e = ω̂_k
    (``schedule_on="measured"``) or ω_r(θ_k) with u_ff,k = K_ff ω_r + K_a a_r (§1), stepped
    with e_t = t_r(θ_k) − c_k; its first step is the first closed-loop pulse (zero history).
    Hand-over: at the first closed-loop pulse k ≥ 3 with true ω ≥ handover_fraction · ω_*
    (after the update there) the run stops; ``start`` holds the state (δt = t_k − t_r(θ_k),
    Δω = ω − ω_r(θ_k), i, the law's state, the acting u and, with a delay, the pending one,
    T_k, the anchored reference).

    Failure as data: no pulse for :data:`STALL_S` (STALLED), ω above
    ``max_speed_fraction`` · ω_* (OVERSPEED), a solver failure or a non-finite state
    (NONFINITE): frozen, the rest of the iterations masked.
    """
    if not isinstance(sc.reference, SpeedProfile):
        raise ValueError("reference: a start-up needs a SpeedProfile (docs/startup.md §4)")
    if sc.actuator.limit_V() is None:
        raise ValueError("actuator.voltage_limit_V is required for a start-up (docs/startup.md §4)")
    if loop.update == "sample":
        return _startup_sample(sc, startup, loop, n_iterations)
    cm = _Common(sc, loop, startup=True)
    st = _Start(sc, startup, cm)
    dtype, f, plant, dth, zero, i0 = cm.dtype, cm.f, cm.plant, cm.dth, cm.zero, cm.i0
    limit, delayed = cm.limit, cm.delayed
    prof, w_star, lim, strategy = st.prof, st.w_star, st.lim, st.strategy
    pulse_angle = st.pulse_angle
    n_open = int(startup.open_loop_pulses) if strategy == "ramp" else 1
    h_speed = float(startup.handover_fraction) * w_star if handover else None
    ka = cm.ka
    measured = cm.schedule_on == "measured"

    def reference(anchor):
        return prof if strategy == "edc" else st.ramp(anchor[0], anchor[1])

    # before pulse 1: "edc" the planned acceleration's voltage; "ramp" u = r t
    if strategy == "edc":
        u_start = jnp.clip(cm.kff * f(prof.speed_at(zero)) + ka * f(prof.acceleration_at(zero)),
                           -lim, lim)
    else:
        u_start = zero
    law_template = sc.controller.law(OperatingPoint(speed_rad_s=w_star,
                                                    feedforward_V=cm.kff * w_star), dtype)
    ctrl0 = law_template.init()
    _, _, aux0 = law_template.step(ctrl0, Measurement(zero, zero, zero), limit)
    status0 = initial_status(sc, dth / w_star)
    carry0 = _StartCarry(
        t=zero, y=st.y0, u0=u_start, slope=st.slope0,
        pend=(zero, zero, jnp.asarray(False)) if delayed else (), ctrl=ctrl0, k=i0,
        closed=jnp.asarray(False), handed=jnp.asarray(False), est=(zero, zero, zero, zero),
        w_hat=zero, interval=zero, anchor=(0.5 * w_star, zero, zero), t_ref=zero,
        u_out=u_start, status=status0,
        failed_at=jnp.where(status0 == Status.OK, -1, 0).astype(jnp.int32),
        stats=WindowStats.start(u_start, dtype), steps=i0)

    def body(c: _StartCarry, _):
        ok = c.status == Status.OK
        done = ~ok | c.handed
        base = pulse_angle(c.k)
        t1, y1, hit, at_sched, _, finite, steps, (u0, slope, pend) = st.segment(c, done)
        w1 = y1[1]

        # --- pulse k1: stamp, speed estimate
        k1 = c.k + 1
        theta_k = pulse_angle(k1)
        c_k = cm.stamp_round(t1)
        T_k, w_hat, est = st.speed_estimate(c.est, theta_k, c_k)
        # the "ramp" strategy's reference starts at pulse N, anchored at its stamp
        starts_here = hit & ~c.closed & (k1 >= n_open)
        anchor = st.anchor(starts_here, w_hat, theta_k, c_k, c.anchor)
        closed = c.closed | starts_here
        ref = reference(anchor)
        # t_r(θ_k): accumulated per pulse ("edc" from t_r(0) = 0; "ramp" from c_N at θ_N)
        adv = jnp.asarray(ref.time_advance_s(base, theta_k), dtype)
        t_ref = jnp.where(starts_here & (strategy == "ramp"), c_k, c.t_ref + adv)
        w_r = jnp.asarray(ref.speed_at(theta_k), dtype)
        uff = cm.kff * w_r + ka * jnp.asarray(ref.acceleration_at(theta_k), dtype)
        w_e = jnp.where(jnp.isfinite(w_hat) & (w_hat > 0), w_hat, w_r) if measured else w_r
        law = sc.controller.law(OperatingPoint(speed_rad_s=w_e, feedforward_V=uff), dtype)
        dt_seen = c_k - t_ref
        meas = Measurement(time_error_s=-dt_seen,
                           reference_minus_pulse_rad=jnp.asarray(
                               ref.angle_advance_rad(theta_k, dt_seen), dtype),
                           pulse_age_s=zero)
        cmd, ctrl_n, aux = law.step(c.ctrl, meas, limit)
        act = hit & closed
        stall = ~done & ~hit & ~at_sched
        good, status = check_update(
            c.status, finite & jnp.where(act, jnp.isfinite(cmd.u_applied_V), True), ~stall,
            jnp.where(hit, w1 <= loop.max_speed_fraction * w_star, True))
        status = jnp.where(done, c.status, status)
        failed_at = jnp.where(ok & ~done & ~good, k1, c.failed_at)
        upd = act & good
        pulse_ok = hit & good
        u_app = cmd.u_applied_V
        u0, slope, pend = st.issue(upd, t1, u_app, u0, slope, pend)
        u_acting = u0 + slope * t1  # what acts from pulse k (open loop: the ramp's value)
        u_row = jnp.where(act, u_app, u_acting)
        e_theta = jnp.where(act, jnp.asarray(ref.angle_advance_rad(theta_k, t1 - t_ref), dtype),
                            zero)
        stats = c.stats.update(pulse_ok, upd, e_theta, u_row,
                               (cmd.u_applied_V != cmd.u_command_V) & upd)
        handed = c.handed
        if handover:
            handed = handed | (upd & (k1 >= 3) & (w1 >= h_speed))
        adv_ok = ~done & (status == Status.OK)
        keep = lambda new, old: jnp.where(pulse_ok, new, old)  # noqa: E731
        new = _StartCarry(
            t=jnp.where(adv_ok, t1, c.t), y=freeze(adv_ok, y1, c.y),
            u0=jnp.where(adv_ok, u0, c.u0), slope=jnp.where(adv_ok, slope, c.slope),
            pend=freeze(adv_ok, pend, c.pend), ctrl=freeze(upd, ctrl_n, c.ctrl),
            k=keep(k1, c.k), closed=keep(closed, c.closed), handed=handed,
            est=jax.tree.map(keep, est, c.est),
            w_hat=keep(w_hat, c.w_hat), interval=keep(T_k, c.interval),
            anchor=jax.tree.map(keep, anchor, c.anchor), t_ref=keep(t_ref, c.t_ref),
            u_out=jnp.where(upd, u_app, c.u_out), status=status, failed_at=failed_at,
            stats=stats, steps=c.steps + jnp.where(done, 0, steps).astype(jnp.int32))
        cur = plant.current(y1, u_row)
        peaks = st.peaks_after(~done & good, c.t, y1, t1, u0, slope)
        row = (jnp.where(pulse_ok, k1, 0),
               (t1, theta_k, w1, u_row, jnp.where(act, cmd.u_command_V, u_row),
                cur, jnp.where(act, -dt_seen, zero), e_theta,
                jnp.where(act, w_r, jnp.nan), jnp.where(act, 1, 0).astype(jnp.int32), w_hat),
               peaks)
        return new, row

    final, (rows, vals, peaks) = jax.lax.scan(body, carry0, None, length=n_iterations)
    trace, what = st.trace(rows, vals, n_iterations)
    summary = window_summary(final.stats, None, final.status, final.failed_at)
    result = Result(summary=summary, trace=trace, loop="time_domain")

    # --- the state at the hand-over pulse (or the last pulse) as a SpatialStart
    ref = reference(final.anchor)
    theta_k = pulse_angle(final.k)
    w_r = jnp.asarray(ref.speed_at(theta_k), dtype)
    dt_s = final.t - final.t_ref
    if delayed:
        u_V, u_next = final.u0, final.pend[1]
    else:
        u_V, u_next = final.u0, None
    start = SpatialStart(
        pulse_index=final.k, theta_rad=theta_k, time_s=final.t, dt_s=dt_s,
        dw_rad_s=final.y[1] - w_r, current=(final.y[2],) if plant.third else (),
        control=final.ctrl, u_V=u_V, last_interval_s=final.interval, reference=ref,
        u_next_V=u_next)
    k_h = jnp.where(final.handed, final.k, -1).astype(jnp.int32)
    del aux0
    return TimeDomainStartup(result=result, start=start, handover_pulse=k_h,
                             speed_estimate_rad_s=what, steps=final.steps,
                             peak_start_s=peaks[0], peak_current_A=peaks[1],
                             peak_voltage_V=peaks[2])


class _SampleStartCarry(NamedTuple):
    t: jnp.ndarray
    y: tuple
    u0: jnp.ndarray
    slope: jnp.ndarray
    pend: tuple
    obs: tuple              # the observer's absolute prediction (θ̂⁻, ω̂⁻) for the next sample
    j: jnp.ndarray          # the next sample's index (t_j = j T_s)
    k: jnp.ndarray
    stamp: jnp.ndarray      # the newest pulse's stamp (floored)
    est: tuple
    w_hat: jnp.ndarray
    anchored: jnp.ndarray   # "ramp": pulse N has come (the reference exists)
    closed: jnp.ndarray     # the PD acts (from the first sample with a reference)
    anchor: tuple
    status: jnp.ndarray
    failed_at: jnp.ndarray
    steps: jnp.ndarray


def _startup_sample(sc: Scenario, startup, loop: TimeDomain, n_iterations: int):
    """The baseline's start-up (``update="sample"``, docs/startup.md §4), as
    :mod:`edcjax.reference_startup` models it: the observer + PD steps at every sample
    t_j = j T_s from t = 0 with the newest pulse's count and (floored) stamp, the pulse at
    (n − 1 + f) Δθ; the observer starts at rest (θ̂⁻ = ω̂⁻ = 0). "edc": the PD acts from the
    sample at t = 0 on the profile (θ_r(t) = ``angle_at(t)``, u_ff = K_ff ω_r + K_a a_r at
    θ_r(t_j)); "ramp": the open-loop ramp acts until pulse N (the observer runs, predicting
    with the ramp's value at the sample), the PD from the first sample after pulse N on the
    linear ramp from ω̂_N to ω_* anchored at pulse N's stamp. The law is realised at every
    sample at (ω_r(θ_r(t_j)), u_ff) and its deviation state is carried as the absolute
    prediction (θ̂⁻, ω̂⁻) (the ObserverPD's ê⁻ = θ_r − θ̂⁻ refers to a reference moving at
    the realised ω_r; re-referred every sample), so only the ``"direct"`` realisation is
    accepted. No hand-over (§4: the baseline runs the whole window in the time domain).
    One scan iteration per pulse, sample, output instant and ramp end."""
    from .observer import ObserverPD
    ctrl = sc.controller
    if not isinstance(ctrl, ObserverPD) or ctrl.realisation != "direct":
        raise ValueError("controller: the baseline's start-up (TimeDomain(update='sample')) "
                         "needs an ObserverPD with realisation = 'direct'")
    if abs(float(ctrl.sample_period_s) - float(loop.sample_period_s)) > 1e-12:
        raise ValueError("controller.sample_period_s must equal the loop's sample_period_s")
    cm = _Common(sc, loop, startup=True)
    st = _Start(sc, startup, cm)
    dtype, f, plant, zero, i0 = cm.dtype, cm.f, cm.plant, cm.zero, cm.i0
    delayed = cm.delayed
    T = f(loop.sample_period_s)
    prof, w_star, strategy = st.prof, st.w_star, st.strategy
    pulse_angle = st.pulse_angle
    n_open = int(startup.open_loop_pulses)
    ka = cm.ka
    clip = cm.limit

    def reference_at(t, anchor):
        """(θ_r(t), ω_r, a_r) of the tracked reference; "ramp": relative to its anchor
        (θ − θ_N, t − c_N)."""
        if strategy == "edc":
            th = jnp.asarray(prof.angle_at(t), dtype)
            return th, f(prof.speed_at(th)), f(prof.acceleration_at(th))
        p = st.ramp(anchor[0], zero)
        x = jnp.asarray(p.angle_at(jnp.maximum(t - anchor[2], 0.0)), dtype)
        return anchor[1] + x, f(p.speed_at(x)), f(p.acceleration_at(x))

    def sample_update(c, t_j, anchor, closed):
        """The observer + PD at t_j: (applied u, new absolute prediction)."""
        th_r, w_r, a_r = reference_at(t_j, anchor)
        th_r = jnp.where(closed, th_r, zero)  # open loop: any reference (re-referred below)
        w_r = jnp.where(closed, w_r, zero)
        uff = jnp.where(closed, cm.kff * w_r + ka * a_r, zero)
        law = ctrl.law(OperatingPoint(speed_rad_s=w_r, feedforward_V=uff), dtype)
        state = (th_r - c.obs[0], c.obs[1] - w_r, zero)
        age = t_j - c.stamp
        rmp = th_r - pulse_angle(c.k)
        meas = Measurement(time_error_s=zero, reference_minus_pulse_rad=rmp, pulse_age_s=age)
        u_open = c.u0 + c.slope * t_j

        def limit(u):
            return jnp.where(closed, clip(u), u_open)

        cmd, (eh_n, dw_n, _), _ = law.step(state, meas, limit)
        obs = (th_r + w_r * T - eh_n, w_r + dw_n)
        return cmd, obs

    status0 = initial_status(sc, T)
    anchor0 = (0.5 * w_star, zero, zero)
    carry0 = _SampleStartCarry(
        t=zero, y=st.y0, u0=zero, slope=st.slope0,
        pend=(zero, zero, jnp.asarray(False)) if delayed else (), obs=(zero, zero), j=i0,
        k=i0, stamp=zero, est=(zero, zero, zero, zero), w_hat=zero,
        anchored=jnp.asarray(strategy == "edc"), closed=jnp.asarray(False), anchor=anchor0,
        status=status0, failed_at=jnp.where(status0 == Status.OK, -1, 0).astype(jnp.int32),
        steps=i0)

    def body(c: _SampleStartCarry, _):
        ok = c.status == Status.OK
        done = ~ok
        t_j = c.j.astype(dtype) * T
        t1, y1, hit, at_sched, t_end, finite, steps, (u0, slope, pend) = st.segment(c, done, t_j)
        # --- a pulse: stamp (floored), the estimate; "ramp": the reference at pulse N
        k1 = c.k + 1
        theta_k = pulse_angle(k1)
        stamp = cm.stamp_floor(t1)
        _, w_hat, est = st.speed_estimate(c.est, theta_k, stamp)
        starts_here = hit & ~c.anchored & (k1 == n_open)
        anchor = st.anchor(starts_here, w_hat, theta_k, stamp, c.anchor)
        anchored = c.anchored | starts_here
        # --- a sample instant: the observer + PD
        is_sample = at_sched & (t_end == t_j)
        closed_now = anchored  # from the first sample with a reference
        c_for = c._replace(k=jnp.where(hit, k1, c.k), stamp=jnp.where(hit, stamp, c.stamp),
                           u0=u0, slope=slope)
        cmd, obs_n = sample_update(c_for, t_j, anchor, closed_now)
        u_app = cmd.u_applied_V
        act = is_sample & closed_now
        u0, slope, pend = st.issue(act, t_j, u_app, u0, slope, pend)
        stall = ~done & ~hit & ~at_sched
        good, status = check_update(c.status, finite & jnp.isfinite(u_app), ~stall,
                                    jnp.where(hit, y1[1] <= loop.max_speed_fraction * w_star,
                                              True))
        status = jnp.where(done, c.status, status)
        failed_at = jnp.where(ok & ~done & ~good, k1, c.failed_at)
        pulse_ok = hit & good
        adv = ~done & (status == Status.OK)
        keep = lambda new, old: jnp.where(pulse_ok, new, old)  # noqa: E731
        samp = is_sample & good
        new = _SampleStartCarry(
            t=jnp.where(adv, t1, c.t), y=freeze(adv, y1, c.y),
            u0=jnp.where(adv, u0, c.u0), slope=jnp.where(adv, slope, c.slope),
            pend=freeze(adv, pend, c.pend),
            obs=jax.tree.map(lambda a, b: jnp.where(samp, a, b), obs_n, c.obs),
            j=jnp.where(samp, c.j + 1, c.j), k=keep(k1, c.k), stamp=keep(stamp, c.stamp),
            est=jax.tree.map(keep, est, c.est),
            w_hat=keep(w_hat, c.w_hat), anchored=keep(anchored, c.anchored),
            closed=c.closed | (samp & closed_now), anchor=jax.tree.map(keep, anchor, c.anchor),
            status=status, failed_at=failed_at,
            steps=c.steps + jnp.where(done, 0, steps).astype(jnp.int32))
        # the pulse row: u acting at t_k, e_θ = θ_r(t_k) − θ_k once the PD acts
        u_row = u0 + slope * t1
        peaks = st.peaks_after(~done & good, c.t, y1, t1, u0, slope)
        th_r, w_r, _ = reference_at(t1, anchor)
        e_theta = jnp.where(c.closed, th_r - theta_k, zero)
        row = (jnp.where(pulse_ok, k1, 0),
               (t1, theta_k, y1[1], u_row, u_row, plant.current(y1, u_row), zero, e_theta,
                jnp.where(c.closed, w_r, jnp.nan), c.closed.astype(jnp.int32), w_hat), peaks)
        return new, row

    final, (rows, vals, peaks) = jax.lax.scan(body, carry0, None, length=n_iterations)
    trace, what = st.trace(rows, vals, n_iterations)
    summary = Summary(
        deviation_rad=zero, mean_position_error_rad=zero, update_rate_Hz=1.0 / T,
        status=final.status, failed_at_update=final.failed_at, n_window_updates=i0,
        u_min_V=zero, u_max_V=zero, saturated_fraction=zero)
    result = Result(summary=summary, trace=trace, loop="time_domain_sample")
    theta_k = pulse_angle(final.k)
    start = SpatialStart(
        pulse_index=final.k, theta_rad=theta_k, time_s=final.t, dt_s=zero, dw_rad_s=zero,
        current=(final.y[2],) if plant.third else (), control=(zero, zero, zero),
        u_V=final.u0, last_interval_s=final.est[3], reference=prof, u_next_V=None)
    return TimeDomainStartup(result=result, start=start,
                             handover_pulse=jnp.asarray(-1, jnp.int32),
                             speed_estimate_rad_s=what, steps=final.steps,
                             peak_start_s=peaks[0], peak_current_A=peaks[1],
                             peak_voltage_V=peaks[2])
