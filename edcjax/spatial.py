"""The event-driven loop (:class:`~edcjax.loops.EventDriven`) in the spatial domain: one
fixed-step ``jax.lax.scan`` over pulses.

:func:`event_driven` is the kernel of one scenario; :func:`edcjax.simulate` checks, vmaps
and jits it. The controller is any of the contract (:mod:`edcjax.controllers`): at each
pulse its law steps with the pulse's time error; the scenario's actuator, encoder and plant
say whether a delay, a supply limit, a timer resolution, slot errors or an inductance act.

In the spatial domain (eq. 3) the encoder pulses are equidistant, Δθ = 2π/PPR, so the
event-driven controller, which updates at every pulse, becomes a fixed-step discrete loop:

    for each pulse k = 1 … n:
        integrate eq. (3) over [θ_{k−1}, θ_k] with u_{k−1} held (zero-order hold)
        measure t_k; e_t = t_r(θ_k) − t_k (eq. 4); u_k = u_ff + sign · H(ẑ) e_t (eqs. 6–9)

**State.** The carry holds the time error δt = t − t_r(θ) (so e_t = −δt) and the speed
deviation Δω = ω − ω_r, never absolute time or absolute speed: t grows without bound and
ω ≈ ω_r, so absolute values waste the float32 mantissa (docs/modelling.md §2). The dynamics are

    dδt/dθ = 1/ω − 1/ω_r = −Δω / (ω ω_r)
    dΔω/dθ = (k u / R − d(θ)) / (J ω) − (k²/R + B) / J

**Integrator.** Classical RK4 with ``substeps`` fixed sub-steps per pulse distance. The
disturbance d(θ)/J at the stage angles (pulse starts, half steps and ends) is streamed
pulse by pulse (:meth:`~edcjax.disturbances.Disturbance.stream`: phasors and a carried sheet
phase) or, for disturbances without a stream, evaluated before the scan on the whole θ
grid, so the scan body has one reciprocal per RK4 stage and no transcendental calls. The
time error is integrated with the same RK4 weights
(a quadrature of the stage values of 1/ω), so it is fourth order too. The scheme is
written as a chain of partial sums, one fused kernel per stage on XLA:CPU
(:func:`edcjax.adjoint.rk4_pulse`), and under ``jax.grad`` the scan is rematerialised
pulse by pulse (``jax.checkpoint``) instead of storing every stage. With
``adjoint="discrete"`` each pulse's reverse mode is the hand-written adjoint of the RK4
stages (:func:`edcjax.adjoint.rk4_pulse_adjoint`): 3.75× the forward pass for
``jax.grad`` instead of 5.9× (suite medians), but no forward mode.

**Sub-steps: unrolled, then looped.** Up to :data:`~edcjax.adjoint.SUBSTEP_UNROLL` (6)
sub-steps the RK4 stages are unrolled into the pulse body, as above. Unrolled, the program
grows with S and XLA's compile time with it (S = 202: 107 s), so above the threshold each
pulse is an inner ``jax.lax.scan`` over its sub-steps (:func:`edcjax.adjoint.rk4_pulse_loop`,
the discrete adjoint per sub-step) with d(θ) evaluated inside it: sinusoid phasors rotated
by ν h/2 per stage, sheets at the stage angle, nothing of size S stored (the slot-error
path keeps only each pulse's true start angle). Compile time then stays at 2–3 s for any S
(benchmarks/suite.py). The delayed split step loops at any S.

**Update timing, pulse faults, clocks (issue 20).** With ``actuator.timing``,
``encoder.faults``, ``encoder.clock_drift_ppm`` or ``encoder.timer_wrap_s`` set, the step is
:func:`ext_step` (all ``None``: the paths above, bit for bit). One scan step is still one
true pulse interval. Each release j (an arriving, accepted event) draws C_j by the update
counter (:meth:`~edcjax.timing.UpdateTiming.execution_times_s`; ``sequence`` feeds given
values), starts, finishes (:meth:`~edcjax.timing.Interference.finish_s` at the release's true
time k Δθ/ω_r + δt with competing tasks) and schedules its output (``asap``: at the finish;
``fixed``: at max(t_j + D, f_j), lecture 6.2.3) under the ``skip`` / ``abort`` / ``queue``
overrun policy (:func:`~edcjax.loop_state.release_update`). Pending outputs are carried
with their time from the current instant; an interval is integrated by
``switched_interval``: for each pending output (at most two) a time-domain RK4 segment up
to its instant, as in the delayed split step; if that segment's angle reaches the
interval's end the switch lies beyond the next event, so the pure spatial integration
with the voltage acting is selected (``jnp.where``) and the output is carried on with its
remaining time; the spatial rest is integrated once from the selected start. Constant
C = τ, asap, no tasks is the delayed split step's arithmetic: the deterministic limit
equals ``actuator.delay_s = τ`` bit for bit (tests/test_spatial_timing.py). The pulses
are stamped on the controller's clock c(t) = (1 + ρ·10⁻⁶)t, quantised, seen mod W and
unwrapped; e_θ is reported TRUE. Pulse faults: a missed true pulse ends its step without
an event; with spurious events each step is two segments, the first ending at the
spurious angle θ_{k−1} + α(θ_k − θ_{k−1}) (zero length, an exact no-op, when there is none);
the plausibility window rejects or corrects the count, and e_t = count·Δθ/ω_r − t_m.
Measured (2 shared CPU cores, 256 scenarios × 1,000 pulses, S = 4, float64): asap with a
uniform C ran at about 2× the time of the constant ``delay_s`` path, ``fixed`` + ``queue``
(two pending outputs, two time-domain segments per pulse) at about 5×.

**Failure as data.** If ω falls below ``min_speed_fraction · ω_r`` (stall or reversal:
``STALLED``), rises above ``max_speed_fraction · ω_r`` (a runaway: ``OVERSPEED``; checked
at every pulse, as the time-driven baseline checks at every sample) or the state turns
non-finite, the scenario gets a :class:`~edcjax.status.Status` code, its state is
frozen at the last good pulse, and the rest of the batch is
untouched. 1/ω is evaluated at max(ω, ½ · threshold) so that no stage can produce inf
on the way to a stall (which also keeps gradients finite).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .adjoint import SUBSTEP_UNROLL, rk4_pulse, rk4_pulse_adjoint, rk4_pulse_loop
from .controllers import Measurement, OperatingPoint
from .disturbances import Disturbance
from .loop_state import Jobs, WindowStats, check_update, freeze, initial_status, release_update
from .loops import EventDriven
from .result import Result, Summary, Trace
from .scenario import Scenario
from .status import Status

__all__ = ["EDCState", "ExtState", "event_driven"]


class EDCState(NamedTuple):
    """The carry of the event-driven scan (one pulse to the next).

    Attributes:
        dt: δt = t − t_r(θ) at the pulse (so e_t = −δt).
        dw: Δω = ω − ω_r.
        control: the controller law's state (:mod:`edcjax.controllers`).
        u: the voltage applied from this pulse on.
        u_prev: (u of the previous pulse,) while a computational delay keeps it acting; ().
        status, failed_at: :class:`~edcjax.status.Status` and the pulse it failed at (-1).
        pulse: the pulse index k.
        stats: the window statistics (:class:`~edcjax.loop_state.WindowStats`).
        dt_first: δt at the window's first pulse (for the update rate).
        disturbance: the streamed disturbance's state (phasors, sheet phase), or ().
        current: (armature current,) for the third-order plant, else ().
        observer_error_max: max |ê − e_θ| over the window, for controllers with an observer.
        ext: :class:`ExtState` on the update-timing / pulse-fault / clock path, else ().
    """

    dt: jnp.ndarray
    dw: jnp.ndarray
    control: tuple
    u: jnp.ndarray
    u_prev: tuple
    status: jnp.ndarray
    failed_at: jnp.ndarray
    pulse: jnp.ndarray
    stats: WindowStats
    dt_first: jnp.ndarray
    disturbance: tuple
    current: tuple
    observer_error_max: tuple
    ext: tuple = ()


class ExtState(NamedTuple):
    """The extra carry of the update-timing / pulse-fault / clock path (issue 20).

    Times are seconds relative to the current instant or to the reference time of a
    pulse index k (k Δθ/ω_r), never absolute, as for δt.

    Attributes:
        slots: pending outputs, each (r: seconds from now to its output instant, value,
            valid, release → output delay), in the order they will act; () without delay.
        jobs: :class:`~edcjax.loop_state.Jobs` (update timing) or ().
        ctrl_before: (the law's state before the busy job, the trace row of its release)
            (``overrun="abort"``; row 0: not in the trace) or ().
        u_out: the output of the latest update that ran (what the trace's ``u_V`` shows).
        delays: (sum, max, count) of release → output over the window's outputs, or ().
        clock: (stamp, k, unwrap offset) of the last event, timer wrap only, or ().
        count: the controller's pulse count (pulse faults) or ().
        accepted: (software time, k) of the last accepted event (detection) or ().
        update: the update counter j over arriving events (timing with faults) or ().
        faults: (missed, spurious, rejected, corrected) counters, or ().
        prev_row: the trace row of the latest accepted release (0: a spurious event's, not
            in the trace), so that an overrun found at the next release is put on the row
            of the update that overran (docs/timing.md §4); traced update timing only, or ().
    """

    slots: tuple
    jobs: tuple
    ctrl_before: tuple
    u_out: jnp.ndarray
    delays: tuple
    clock: tuple
    count: tuple
    accepted: tuple
    update: tuple
    faults: tuple
    prev_row: tuple = ()


PSEUDO = -2.0  # the delay marking ext0's pseudo-output (any d < 0 stays out of the statistics)


def event_driven(sc: Scenario, loop: EventDriven, n_pulses: int, settle_pulses: int,
                 trace: bool, adjoint: str = "checkpoint") -> Result:
    """The event-driven loop of one scenario (module docstring); :func:`edcjax.simulate`
    validates, vmaps and jits it."""
    substeps = loop.substeps
    min_speed_fraction = loop.min_speed_fraction
    max_speed_fraction = loop.max_speed_fraction
    substep_unroll = loop.substep_unroll
    delay_s = sc.actuator.delay_s
    slot_errors_rad = sc.encoder.slot_errors_rad
    timer_resolution_s = sc.encoder.timer_resolution_s
    inductance_H = sc.plant.inductance_H
    voltage_limit_V = sc.actuator.limit_V()
    dtype = jnp.result_type(sc.plant.initial_speed_rad_s)
    S = substeps
    # Issue 20: per-update timing, pulse faults, clock drift and timer wrap. All None: the
    # paths below are the ones without them, untouched.
    timing = getattr(sc.actuator, "timing", None)
    faults = getattr(sc.encoder, "faults", None)
    drift_ppm = getattr(sc.encoder, "clock_drift_ppm", None)
    wrap_s = getattr(sc.encoder, "timer_wrap_s", None)
    extended = not (timing is None and faults is None and drift_ppm is None and wrap_s is None)
    # Up to SUBSTEP_UNROLL sub-steps the RK4 stages are unrolled into the pulse body (the
    # fastest form); beyond it each pulse is an inner scan over sub-steps with d(θ) evaluated
    # inside it, so the program's size and compile time do not grow with S (edcjax.adjoint).
    if substep_unroll is None:
        # The delayed split step evaluates d(θ) at state-dependent angles in the time-domain
        # part: unrolled, it compiled slowest (S = 4: 14 s, S = 6: 28 s) and ran at half the
        # looped rate (S = 4, N = 4,096), so it loops at any S.
        substep_unroll = 0 if delay_s is not None or extended else SUBSTEP_UNROLL
    looped = S > substep_unroll
    dth = 2.0 * math.pi / sc.ppr
    h = dth / S
    m = sc.motor
    wr = jnp.asarray(sc.reference.speed_rad_s, dtype)
    inv_wr = 1.0 / wr
    J = m.inertia_kgm2

    # The whole θ grid is known in advance: pulse starts, half steps and ends.
    slots = slot_errors_rad is not None
    streaming = (delay_s is None and not slots and not looped and not extended
                 and hasattr(sc.disturbance, "stream"))
    if slots and looped:
        # As below, but the scan gets each pulse's true start angle instead of d on the grid
        # (n × (2S + 1) values): d is evaluated inside the sub-step loop.
        eps = jnp.asarray(slot_errors_rad, dtype)
        k_idx = jnp.arange(n_pulses + 1)
        theta_true = k_idx.astype(dtype) * jnp.asarray(dth, dtype) + eps[k_idx % sc.ppr] - eps[0]
        lengths = theta_true[1:] - theta_true[:-1]
        xs = (theta_true[:-1], lengths / S,
              (lengths - jnp.asarray(dth, dtype)) / jnp.asarray(sc.reference.speed_rad_s, dtype),
              eps[k_idx[1:] % sc.ppr] - eps[0])
        d_state0 = ()
    elif slots:
        # Encoder slot errors: pulse k sits at θ_k = kΔθ + ε_(k mod PPR) − ε_0, so the
        # pulse distances vary, but are known in advance: the step stays fixed in count,
        # with a per-pulse sub-step h_k carried in xs together with d on the true grid.
        eps = jnp.asarray(slot_errors_rad, dtype)
        k_idx = jnp.arange(n_pulses + 1)
        theta_true = k_idx.astype(dtype) * jnp.asarray(dth, dtype) + eps[k_idx % sc.ppr] - eps[0]
        lengths = theta_true[1:] - theta_true[:-1]
        hk = lengths / S
        grid = theta_true[:-1, None] + jnp.arange(2 * S + 1, dtype=dtype)[None, :] * (0.5 * hk[:, None])
        xs = ((sc.disturbance.torque_Nm(grid) / J).astype(dtype), hk,
              (lengths - jnp.asarray(dth, dtype)) / jnp.asarray(sc.reference.speed_rad_s, dtype),
              eps[k_idx[1:] % sc.ppr] - eps[0])
        d_state0 = ()
    elif streaming:
        # d(θ)/J evaluated pulse by pulse inside the scan (Disturbance.stream): no stored
        # grid, which is what limits the loop's speed on a CPU.
        # A pulse's last stage angle is the next pulse's first, so the scan carries that
        # value and the stream evaluates the 2S new angles θ_k + j h/2, j = 1 … 2S.
        inv_J = 1.0 / J
        s0, d_values, d_advance = sc.disturbance.stream(
            dth, [j * 0.5 * h for j in range(1, 2 * S + 1)], dtype, scale=inv_J)
        d_state0 = (s0, (sc.disturbance.torque_Nm(0.0) * inv_J).astype(dtype))
        xs = None
    elif delay_s is None and looped:
        d_state0 = ()
        xs = None  # looped: d(θ) at the stage angles is evaluated inside the sub-step loop
    elif delay_s is None:
        # Disturbances without a stream method are evaluated on the whole θ grid first.
        d_state0 = ()
        theta_start = jnp.arange(n_pulses, dtype=dtype) * jnp.asarray(dth, dtype)
        offsets = jnp.arange(2 * S + 1, dtype=dtype) * jnp.asarray(0.5 * h, dtype)
        # Each pulse's last stage angle is also the next pulse's first; evaluating it twice
        # is cheaper than stitching the grid together (measured: the concatenation costs
        # a third of the scan's time on XLA:CPU).
        xs = (sc.disturbance.torque_on_grid_Nm(theta_start, offsets) / J).astype(dtype)
    else:
        d_state0 = ()
        xs = None  # the split point is state dependent: d(θ) is evaluated in the scan

    c_damp = (m.total_damping_Nms_per_rad / J).astype(dtype)
    c_volt = (m.voltage_to_torque_Nm_per_V / J).astype(dtype)
    kff = sc.controller.feedforward_gain_V_s_per_rad
    if kff is None:  # a controller swapped in with eqx.tree_at: the plant's own k + BR/k
        kff = m.feedforward_gain_V_s_per_rad
    uff = (kff * wr).astype(dtype)
    thr = min_speed_fraction * wr
    thr_hi = max_speed_fraction * wr  # over-speed: ω > max_speed_fraction · ω_r
    floor = 0.5 * thr
    h_ = jnp.asarray(h, dtype)
    half = 0.5 * h_
    sixth = h_ / 6.0

    zero = jnp.zeros((), dtype)
    dt0 = zero
    dw0 = (sc.plant.initial_speed_rad_s - wr).astype(dtype)
    # The controller contract (edcjax.controllers): realised at ω_r before the scan, then
    # one step per pulse. The pulse is the update, so its age is 0 and the reference minus
    # the pulse's angle is ω_r δt (e_θ of eq. 5).
    law = sc.controller.law(OperatingPoint(speed_rad_s=wr, feedforward_V=uff), dtype)
    if voltage_limit_V is not None:
        lim = jnp.asarray(voltage_limit_V, dtype)

        def limit(u):
            return jnp.clip(u, -lim, lim)
    else:
        limit = None

    def control(dt_seen, state):
        meas = Measurement(time_error_s=-dt_seen, reference_minus_pulse_rad=wr * dt_seen,
                           pulse_age_s=zero)
        return law.step(state, meas, limit)

    cmd0, ctrl0, aux0 = control(dt0, law.init())
    u0 = cmd0.u_applied_V
    has_observer = "estimated_position_error_rad" in aux0

    pulse_map = rk4_pulse_adjoint if adjoint == "discrete" else rk4_pulse

    def integrate(dt, dw, u, xd, h_=h_, half=half, sixth=sixth):
        """S RK4 sub-steps of size h_ in θ with u held; xd = d/J at the stage angles.

        :func:`~edcjax.adjoint.rk4_pulse` on y = (Δω, τ), τ the running integral of Δω/ω,
        so that δt_new = δt − τ/ω_r. ``adjoint="discrete"`` swaps in the same map with the
        hand-written adjoint as its reverse mode. Looped (S > SUBSTEP_UNROLL), ``xd`` is the
        stage stream of ``stages_at`` and the pulse is
        :func:`~edcjax.adjoint.rk4_pulse_loop`.
        """
        # Only the weight h/6 enters; h_ and half are accepted for the signature that
        # integrate_L shares (integ() passes the same keywords to both).
        if looped:
            dw_new, tau = rk4_pulse_loop(dw, c_volt * u, xd, wr, floor, c_damp, sixth, S,
                                         discrete=adjoint == "discrete")
        else:
            dw_new, tau = pulse_map(dw, c_volt * u, tuple(xd[j] for j in range(2 * S + 1)),
                                    wr, floor, c_damp, sixth)
        return dt - inv_wr * tau, dw_new

    def sine_phasors(theta_start, step):
        """Per sinusoid of a Disturbance: the phasor d/J · (sin, cos) of ν θ_start + φ, and
        the rotation (cos, sin) of ν · step. One scalar each, not (c,) arrays: under vmap a
        (batch, c) array and its sum measured 2× the cost of the looped pulse (as in
        ``Disturbance.stream``)."""
        sn = sc.disturbance.sines
        phasors, rot = [], []
        for i in range(int(jnp.shape(sn.freq_rad_per_rad)[-1])):
            nu = jnp.asarray(sn.freq_rad_per_rad[..., i], dtype)
            amp = jnp.asarray(sn.amplitude_Nm[..., i], dtype) / J
            arg = nu * theta_start + jnp.asarray(sn.phase_rad[..., i], dtype)
            phasors.append((amp * jnp.sin(arg), amp * jnp.cos(arg)))
            rot.append((jnp.cos(nu * step), jnp.sin(nu * step)))
        return tuple(phasors), tuple(rot)

    def rotate(phasors, rot):
        return tuple((a_sin * c + a_cos * s_, a_cos * c - a_sin * s_)
                     for (a_sin, a_cos), (c, s_) in zip(phasors, rot))

    def stages_at(theta_start, half_step, phasors=None, rot=None):
        """Looped path: d/J at the stage angles θ_start + j · h/2, j = 0 … 2S, in order, as
        ``(state0, d_next)`` for :func:`~edcjax.adjoint.rk4_pulse_loop` (j traced).

        For a :class:`~edcjax.disturbances.Disturbance` the sinusoids are phasors, rotated by
        ν h/2 per stage (a ``sin`` per stage measured 3× the cost of the rest of the looped
        pulse; rounding: 2S rotations, reset every pulse). ``phasors`` at θ_start and ``rot``
        are carried and precomputed on the streamed path (rotated by ν Δθ per pulse, as
        ``Disturbance.stream`` does); otherwise they cost a sin and a cos per pulse. Load and
        sheets are evaluated at the angle (``SheetTrain.torque_Nm_at``). Other disturbances:
        ``torque_Nm`` at each angle.
        """
        dist = sc.disturbance
        inv_J = 1.0 / J

        def angle(j):  # the stored grid's angles: start + j · (h/2)
            return theta_start + j.astype(dtype) * half_step

        if type(dist) is not Disturbance:
            return (), lambda st, j: ((dist.torque_Nm(angle(j)) * inv_J).astype(dtype), st)
        if phasors is None:
            phasors, rot = sine_phasors(theta_start, half_step)
        load = jnp.asarray(dist.load_Nm, dtype) * inv_J

        def d_next(phasors, j):
            d = load + dist.sheets.torque_Nm_at(angle(j)) * inv_J
            for a_sin, _ in phasors:
                d = d + a_sin
            return d.astype(dtype), rotate(phasors, rot)

        return phasors, d_next

    # The looped streamed path carries the sinusoid phasors at the pulse start.
    carry_phasors = (looped and not slots and delay_s is None and not extended
                     and type(sc.disturbance) is Disturbance)
    if carry_phasors:
        d_state0, rot_half = sine_phasors(zero, half)
        rot_pulse = sine_phasors(zero, jnp.asarray(dth, dtype))[1]

    has_L = inductance_H is not None
    if has_L:
        L = jnp.asarray(inductance_H, dtype)
        k_t = m.torque_constant_Nm_per_A
        c_cur = (k_t / J).astype(dtype)  # torque per amp / J
        c_visc = (m.damping_Nms_per_rad / J).astype(dtype)
        inv_L = 1.0 / L
        R_ = m.resistance_ohm

    def integrate_L(dt, dw, cur, u, xd, h_=h_, half=half, sixth=sixth):
        """Third-order motor with armature inductance (issue 6), spatial form::

            dΔω/dθ = (k i − B ω − d) / (J ω),   di/dθ = (u − R i − k ω) / (L ω)

        RK4 on (Δω, i); the time error is integrated with the same stage values of 1/ω.
        Explicit RK4 needs h · R/(L ω) < 2.7: :func:`edcjax.simulate` checks the sub-step count.
        """
        tau = zero

        def f(w, i, d):
            inv = 1.0 / jnp.maximum(wr + w, floor)
            return inv, inv * (c_cur * i - c_visc * (wr + w) - d), inv * inv_L * (u - R_ * i - k_t * (wr + w))

        def sub(dw, cur, tau, d0, dm, d1):
            i1, a1, b1 = f(dw, cur, d0)
            w2, c2 = dw + half * a1, cur + half * b1
            i2, a2, b2 = f(w2, c2, dm)
            w3, c3 = dw + half * a2, cur + half * b2
            i3, a3, b3 = f(w3, c3, dm)
            w4, c4 = dw + h_ * a3, cur + h_ * b3
            i4, a4, b4 = f(w4, c4, d1)
            tau = tau + (dw * i1 + 2.0 * (w2 * i2 + w3 * i3) + w4 * i4)
            dw = dw + sixth * (a1 + 2.0 * (a2 + a3) + a4)
            cur = cur + sixth * (b1 + 2.0 * (b2 + b3) + b4)
            return dw, cur, tau

        if looped:  # xd = stages_at(...): one sub-step per iteration, d evaluated inside
            st0, d_next = xd
            d0, st0 = d_next(st0, jnp.asarray(0, jnp.int32))

            def body(carry, s_):
                dw, cur, tau, d0, st = carry
                dm, st = d_next(st, 2 * s_ + 1)
                d1, st = d_next(st, 2 * s_ + 2)
                dw, cur, tau = sub(dw, cur, tau, d0, dm, d1)
                return (dw, cur, tau, d1, st), None

            (dw, cur, tau, _, _), _ = jax.lax.scan(
                body, (dw, cur, jnp.zeros_like(dw), d0, st0), jnp.arange(S, dtype=jnp.int32))
        else:
            for s in range(S):
                dw, cur, tau = sub(dw, cur, tau, xd[2 * s], xd[2 * s + 1], xd[2 * s + 2])
        return dt - inv_wr * sixth * tau, dw, cur

    delay = None if delay_s is None else jnp.asarray(delay_s, dtype)
    dist = sc.disturbance

    def time_segment(phi, w, i, u, duration, theta0):
        """S RK4 sub-steps in *time* of ``duration``/S with u held, from the angle θ0 + φ.

        Eq. (1) in deviation form, (φ, Δω, (i,) or ()); the part of a pulse interval whose
        end is a known time (an output switch), not a known angle. The disturbance is
        evaluated at the state-dependent angles. Returns (φ, Δω, cur) at the end.
        """
        tau_t = duration / S
        g_old = c_volt * u

        def f_t(phi, w, i):  # time domain, eq. (1), in deviation form
            d = dist.torque_Nm(theta0 + phi) / J
            if has_L:  # torque k i, di/dt = (u − R i − k ω)/L
                return (wr + w, c_cur * i[0] - c_visc * (wr + w) - d,
                        (inv_L * (u - R_ * i[0] - k_t * (wr + w)),))
            return wr + w, g_old - c_damp * (wr + w) - d, ()

        def sub_t(phi, w, i):
            def ax(y, k, c):
                return tuple(a + c * b for a, b in zip(y, k))
            a1, b1, c1 = f_t(phi, w, i)
            a2, b2, c2 = f_t(phi + 0.5 * tau_t * a1, w + 0.5 * tau_t * b1, ax(i, c1, 0.5 * tau_t))
            a3, b3, c3 = f_t(phi + 0.5 * tau_t * a2, w + 0.5 * tau_t * b2, ax(i, c2, 0.5 * tau_t))
            a4, b4, c4 = f_t(phi + tau_t * a3, w + tau_t * b3, ax(i, c3, tau_t))
            phi = phi + tau_t / 6.0 * (a1 + 2.0 * (a2 + a3) + a4)
            w = w + tau_t / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)
            i = tuple(x + tau_t / 6.0 * (p + 2.0 * (q + r) + t)
                      for x, p, q, r, t in zip(i, c1, c2, c3, c4))
            return phi, w, i

        if looped:
            return jax.lax.fori_loop(0, S, lambda _, c: sub_t(*c), (phi, w, i))
        for _ in range(S):
            phi, w, i = sub_t(phi, w, i)
        return phi, w, i

    def spatial_rest(dt, w, i, u, theta0, phi, length):
        """[θ0 + φ, θ0 + length] in the spatial domain with u held: S sub-steps of
        (length − φ)/S, d(θ) evaluated at the stage angles. Returns (δt, Δω, cur)."""
        h2 = (length - phi) / S
        if looped:
            xd = stages_at(theta0 + phi, 0.5 * h2)
        else:
            offs = jnp.arange(2 * S + 1, dtype=dtype) * (0.5 * h2)
            xd = dist.torque_Nm(theta0 + phi + offs) / J
        if has_L:
            dt, w, i_new = integrate_L(dt, w, i[0], u, xd, h_=h2, half=0.5 * h2,
                                       sixth=h2 / 6.0)
            return dt, w, (i_new,)
        return integrate(dt, w, u, xd, h_=h2, half=0.5 * h2, sixth=h2 / 6.0) + ((),)

    def delayed_interval(dt, dw, cur, u_old, u_new, k_prev, theta0=None, length=None):
        """One pulse interval when the u computed at pulse k−1 acts only τ later.

        [t_{k−1}, t_{k−1} + τ]: u_old still acts. This part has a known *duration*, so it
        is integrated in the time domain (:func:`time_segment`), giving the angle φ
        covered during the delay. [θ_{k−1} + φ, θ_k]: u_new acts, integrated in the
        spatial domain with S sub-steps of (Δθ − φ)/S (:func:`spatial_rest`). The split
        point depends on the state; the number of steps is fixed. With the third-order
        plant the current is a third state of both parts (``cur``: (i,) or ()); returns
        (δt, Δω, cur).

        With encoder slot errors the interval starts at the pulse's true angle ``theta0``
        and is ``length`` long (θ_k − θ_{k−1} of the true grid) instead of (k−1)Δθ and Δθ;
        the caller adds (length − Δθ)/ω_r to δt, as for the undelayed interval.
        """
        if theta0 is None:
            theta0 = k_prev.astype(dtype) * dth
        if length is None:
            length = jnp.asarray(dth, dtype)
        phi, w, i = time_segment(zero, dw, cur, u_old, delay, theta0)
        # The pulse must not arrive before the delay is over (validated: τ < period);
        # clamp so that an overspeeding scenario stays finite.
        phi = jnp.clip(phi, 0.0, length)
        dt = dt + delay - phi * inv_wr  # δt advances by τ − φ/ω_r over the delay
        return spatial_rest(dt, w, i, u_new, theta0, phi, length)

    # --- issue 20: update timing, pulse faults, clock drift and timer wrap ---------------
    # One scan step is one TRUE pulse interval; with spurious events it is two segments
    # (docs/timing.md §6): [θ_{k−1}, θ_{k−1} + α(θ_k − θ_{k−1})] ending in the
    # spurious event (zero length when there is none: an exact no-op) and the rest ending
    # at the true pulse (no event when it is missed). An interval is integrated with up to
    # ``n_slots`` output switches inside it (switched_interval), each a time-domain
    # segment as in the delayed split step.
    t_nom = jnp.asarray(dth, dtype) * inv_wr  # T_e = 2π/(PPR ω_r): the nominal pulse period
    if extended:
        if timing is not None:
            exec_src = timing.execution
            policy, overrun_policy = timing.policy, timing.overrun
            fixed_delay = (None if timing.fixed_delay_s is None
                           else jnp.asarray(timing.fixed_delay_s, dtype))
            interference = timing.interference
        elif delay_s is not None:
            # actuator.delay_s on this path: the constant execution time τ, asap (the
            # deterministic limit, docs/timing.md §3).
            exec_src, policy, overrun_policy = None, "asap", "skip"
            fixed_delay, interference = None, None
        else:
            exec_src = policy = overrun_policy = fixed_delay = interference = None
        has_jobs = exec_src is not None or delay_s is not None
        # the release table's cumulative work, once per scenario, not per pulse
        itables = None if interference is None else interference.tables(dtype)
        # asap with skip or abort: one job at a time, so at most one output per interval
        # and in flight; fixed delays and the queue: two (docs/timing.md §4).
        n_slots = 0 if not has_jobs else (1 if policy == "asap" and overrun_policy != "queue"
                                          else 2)
        has_faults = faults is not None
        has_spurious = has_faults and faults.has_spurious
        detect = has_faults and faults.detects
        n_events = n_pulses * (2 if has_spurious else 1)  # ≥ the number of updates
        if exec_src is not None:
            # C_j by the update counter j (docs/timing.md §1; "sequence" cycles)
            c_all = jnp.asarray(timing.execution_times_s(n_events, dtype), dtype)
        elif delay_s is not None:
            c_all = jnp.full((n_events,), delay, dtype)
        else:
            c_all = None
        counts_updates = c_all is not None and has_faults  # else update j is pulse j
        ext_xs = {}
        if slots:
            ext_xs["theta0"], ext_xs["length"] = theta_true[:-1], lengths
            ext_xs["extra_dt"] = (lengths - jnp.asarray(dth, dtype)) * inv_wr
            ext_xs["slot_offset"] = eps[k_idx[1:] % sc.ppr] - eps[0]
        if c_all is not None and not has_faults:
            ext_xs["exec_s"] = c_all  # update j is pulse j
        if has_faults:
            # step k (interval θ_{k−1} → θ_k): true pulse k missed (index k − 1), a spurious
            # event after true pulse k − 1 at the fraction α_{k−1} (index k − 1)
            missed_d, spur_d, alpha_d = faults.draws(n_pulses, dtype)
            ext_xs["missed"] = jnp.asarray(missed_d, bool)
            if has_spurious:
                ext_xs["spurious"] = jnp.asarray(spur_d, bool)
                ext_xs["alpha"] = jnp.asarray(alpha_d, dtype)
        rho = None if drift_ppm is None else jnp.asarray(drift_ppm, dtype) * 1e-6
        wrap = None if wrap_s is None else jnp.asarray(wrap_s, dtype)
        if detect:
            win_lo = jnp.asarray(faults.window[0], dtype) * t_nom
            win_hi = jnp.asarray(faults.window[1], dtype) * t_nom
        cap_factor = 1.0 / floor  # an interval lasts at most length/floor (stall check)

    def stamp(k, rel):
        """The timer's stamp of a pulse at time t_ref + rel, t_ref = k Δθ/ω_r, as
        (stamp − t_ref): res · round(t / res) (res = 0: exact), eq. (4)'s t_m."""
        res = jnp.asarray(timer_resolution_s, dtype)
        t_ref = k.astype(dtype) * jnp.asarray(dth, dtype) * inv_wr
        t_meas = res * jnp.round((t_ref + rel) / jnp.where(res > 0, res, 1.0))
        return jnp.where(res > 0, t_meas - t_ref, rel)

    empty_slot = (zero, zero, jnp.asarray(False), zero)

    def tree_where(c, a, b):
        return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)

    def shift(slots, flag):
        """Drop the first slot where ``flag``: the others move up, an empty one enters."""
        return tuple(tree_where(flag, slots[i + 1] if i + 1 < len(slots) else empty_slot,
                                slots[i]) for i in range(len(slots)))

    def record(delays, d, on):
        if not delays:
            return delays
        total, mx, n = delays
        on = on & (d >= 0)  # d < 0: released before the window, or ext0's pseudo-output
        return (total + jnp.where(on, d, 0.0), jnp.where(on, jnp.maximum(mx, d), mx),
                n + on.astype(jnp.int32))

    def switched_interval(dt, dw, cur, u_act, slots, theta0, length):
        """A pulse interval [θ0, θ0 + length] with the pending outputs ``slots`` (times
        from its start; docs/timing.md §3, zero-order hold between outputs).

        Each pending output's time-domain segment (as :func:`delayed_interval`'s) is
        integrated from the last switch; if its angle reaches the interval's end, the
        switch lies beyond the next event: this and the later ones are not taken and the
        voltage acting stays (jnp.where selects; the spatial rest is done once, from the
        selected start point). Returns (δt, Δω, cur, u, fired flags, elapsed seconds).
        """
        phi, w, i, dtc, t_at, u, on = zero, dw, cur, dt, zero, u_act, jnp.asarray(True)
        cap = length * cap_factor
        fired = []
        for r, p, v, _ in slots:
            dur = r - t_at
            ok = on & v & (dur <= cap)
            dur_c = jnp.where(ok, jnp.clip(dur, 0.0, cap), zero)
            phi2, w2, i2 = time_segment(phi, w, i, u, dur_c, theta0)
            hit = ok & (phi2 < length)
            phi2 = jnp.clip(phi2, 0.0, length)
            dtc = jnp.where(hit, dtc + dur_c - (phi2 - phi) * inv_wr, dtc)
            phi, w, i = tree_where(hit, (phi2, w2, i2), (phi, w, i))
            t_at, u, on = jnp.where(hit, r, t_at), jnp.where(hit, p, u), hit
            fired.append(hit)
        dt_e, w_e, i_e = spatial_rest(dtc, w, i, u, theta0, phi, length)
        return dt_e, w_e, i_e, u, fired, length * inv_wr + (dt_e - dt)

    def segment(dt, dw, cur, u_act, es, theta0, length):
        """Integrate one segment and move the pending outputs and jobs on: fired outputs
        leave, the others' times shrink by the elapsed time, and an output that is due at
        the segment's end (r ≤ 0 by rounding) acts from there."""
        if not es.slots:
            dt, dw, cur = spatial_rest(dt, dw, cur, u_act, theta0, zero, length)
            return dt, dw, cur, u_act, es
        dt, dw, cur, u_act, fired, elapsed = switched_interval(dt, dw, cur, u_act, es.slots,
                                                               theta0, length)
        slots, delays = es.slots, es.delays
        for n_, f in enumerate(fired):
            delays = record(delays, es.slots[n_][3], f)
        for f in fired:
            slots = shift(slots, f)
        slots = tuple((r - elapsed, p, v, d) for r, p, v, d in slots)
        for _ in range(len(slots)):
            r, p, v, d = slots[0]
            due = v & (r <= 0)
            u_act = jnp.where(due, p, u_act)
            delays = record(delays, d, due)
            slots = shift(slots, due)
        # the pseudo-output of ext0 only splits the first segment: beyond it, it would
        # occupy the slot update 1 needs (its value is u0, which acts anyway)
        slots = shift(slots, slots[0][2] & (slots[0][3] == PSEUDO))
        return dt, dw, cur, u_act, es._replace(slots=slots, delays=delays,
                                               jobs=es.jobs.advance(elapsed) if es.jobs else ())

    def event(es, ctrl, u_act, is_event, base_k, rel, exec_s, in_window, row):
        """A possible event at true time base_k·T_e + rel: its stamp on the controller's
        clock (drift, resolution, wrap: item 5), the detection window and the count
        (item 6), and, if accepted, the release of an update (items 2–4).

        Returns (es, ctrl, u_act, cmd, aux, run, output delay, overran, killed): overran is
        the trace row of the previous update if this release found it still running (it
        overran), killed the row of an update aborted here; 0 if none (or not traced)."""
        t_ref = base_k.astype(dtype) * jnp.asarray(dth, dtype) * inv_wr  # as the plain path's
        c_rel = rel if rho is None else rel + rho * (t_ref + rel)  # c(t) = (1 + ρ) t
        st = c_rel if timer_resolution_s is None else stamp(base_k, c_rel)
        clock = es.clock
        if wrap is not None:
            # The software sees stamps mod W and adds (stamp_j − stamp_{j−1}) mod W.
            st_last, k_last, off = clock
            delta = (base_k - k_last).astype(dtype) * t_nom + (st - st_last)
            off_new = off - wrap * jnp.floor(delta / wrap)
            st = st + off_new
            clock = tree_where(is_event, (st - off_new, base_k, off_new), clock)
        count, acc, fcnt = es.count, es.accepted, es.faults
        accepted, inc = is_event, 1
        if detect:
            t_acc, k_acc = acc
            dm = (base_k - k_acc).astype(dtype) * t_nom + (st - t_acc)
            rejected = dm < win_lo
            corrected = dm > win_hi
            inc = jnp.where(corrected, jnp.round(dm / t_nom).astype(jnp.int32), 1)
            accepted = is_event & ~rejected
            acc = tree_where(accepted, (st, base_k), acc)
            fcnt = (fcnt[0], fcnt[1], fcnt[2] + (is_event & rejected).astype(jnp.int32),
                    fcnt[3] + jnp.where(accepted & corrected, inc - 1, 0))
        if has_faults:
            count = count + jnp.where(accepted, inc, 0)
            # e_t = count·Δθ/ω_r − t_m (eq. 4 with the controller's count)
            dt_seen = st - (count - base_k).astype(dtype) * t_nom
        else:
            dt_seen = st
        update = es.update
        if counts_updates and exec_s is None:
            update = update + is_event.astype(jnp.int32)
            exec_s = c_all[jnp.clip(update - 1, 0, n_events - 1)]
        jobs, slots, ctrl_before = es.jobs, es.slots, es.ctrl_before
        overran, killed = jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32)
        prev_row = es.prev_row
        if jobs:
            t_now = t_ref + rel

            def finish(start, c):
                if interference is None:
                    return start + c
                return interference.finish_s(t_now + start, c, tables=itables) - t_now

            jobs_r, run, aborted, out, overran = release_update(
                jobs, exec_s, overrun=overrun_policy, policy=policy,
                fixed_delay_s=fixed_delay, finish=finish)
            jobs = tree_where(accepted, jobs_r, jobs)
            run, aborted, overran = accepted & run, accepted & aborted, accepted & overran
            if trace:
                overran = jnp.where(overran, prev_row, 0)
                prev_row = jnp.where(accepted, jnp.asarray(row, jnp.int32), prev_row)
            if overrun_policy == "abort":
                # the busy job is killed: its output (the last pending one) never comes
                # and the law's state is as before it
                valid = [v for _, _, v, _ in slots]
                last = [valid[n_] & ~valid[n_ + 1] if n_ + 1 < len(valid) else valid[n_]
                        for n_ in range(len(valid))]
                slots = tuple((r, p, v & ~(aborted & lst), d)
                              for (r, p, v, d), lst in zip(slots, last))
                ctrl = tree_where(aborted, ctrl_before[0], ctrl)
                killed = jnp.where(aborted, ctrl_before[1], 0)
            cmd, ctrl_step, aux = control(dt_seen, ctrl)
            # the delay enters the statistics when the output acts, if it was released
            # in the window (d < 0: not counted)
            new = (out, cmd.u_applied_V, jnp.asarray(True), jnp.where(in_window, out, -1.0))
            free = jnp.asarray(True)
            pushed = []
            for r, p, v, d in slots:  # into the first free slot (outputs come in order)
                put = run & free & ~v
                pushed.append(tree_where(put, new, (r, p, v, d)))
                free = free & v
            slots = tuple(pushed)
            if overrun_policy == "abort":
                ctrl_before = tree_where(run, (ctrl, jnp.asarray(row, jnp.int32)), ctrl_before)
            delay_out = jnp.where(run, out, zero)
        else:
            cmd, ctrl_step, aux = control(dt_seen, ctrl)
            run, delay_out = accepted, zero
            u_act = jnp.where(run, cmd.u_applied_V, u_act)
        ctrl = tree_where(run, ctrl_step, ctrl)
        es = es._replace(slots=slots, jobs=jobs, ctrl_before=ctrl_before, clock=clock,
                         count=count, accepted=acc, update=update, faults=fcnt,
                         u_out=jnp.where(run, cmd.u_applied_V, es.u_out), prev_row=prev_row)
        return es, ctrl, u_act, cmd, aux, run, delay_out, overran, killed

    def ext_step(state: EDCState, x):
        pulse = state.pulse + 1
        es = state.ext
        in_window = pulse > settle_pulses
        if slots:
            theta0, length = x["theta0"], x["length"]
        else:
            theta0, length = (pulse - 1).astype(dtype) * jnp.asarray(dth, dtype), jnp.asarray(dth, dtype)
        dt, dw, cur, u_act, ctrl = state.dt, state.dw, state.current, state.u, state.control
        overran_a, killed_a = jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32)
        if has_spurious:
            spur = x["spurious"]
            la = jnp.where(spur, x["alpha"] * length, zero)
            dt, dw, cur, u_act, es = segment(dt, dw, cur, u_act, es, theta0, la)
            # a spurious event's update has no trace row of its own (row 0)
            es, ctrl, u_act, _, _, _, _, overran_a, killed_a = event(
                es, ctrl, u_act, spur, pulse - 1, dt + la * inv_wr, None, in_window, 0)
            es = es._replace(faults=(es.faults[0], es.faults[1] + spur.astype(jnp.int32))
                             + es.faults[2:])
            theta0, length = theta0 + la, length - la
        dt, dw, cur, u_act, es = segment(dt, dw, cur, u_act, es, theta0, length)
        if slots:
            dt = dt + x["extra_dt"]
        is_event = ~x["missed"] if has_faults else jnp.asarray(True)
        if has_faults:
            es = es._replace(faults=(es.faults[0] + x["missed"].astype(jnp.int32),)
                             + es.faults[1:])
        es, ctrl, u_act, cmd, aux, run, delay_out, overran, killed = event(
            es, ctrl, u_act, is_event, pulse, dt, x.get("exec_s"), in_window, pulse)
        finite = jnp.isfinite(dt) & jnp.isfinite(dw)
        for c_ in cur:
            finite = finite & jnp.isfinite(c_)
        good, new_status = check_update(state.status, finite, wr + dw > thr, wr + dw <= thr_hi)
        failed_at = jnp.where((state.status == Status.OK) & ~good, pulse, state.failed_at)
        dt, dw, cur, u_act, ctrl, es = freeze(
            good, (dt, dw, cur, u_act, ctrl, es),
            (state.dt, state.dw, state.current, state.u, state.control, state.ext))
        e_theta = wr * dt  # the TRUE e_θ = ω_r δt (eq. 5), whatever the controller saw
        if slots:
            e_theta = e_theta - jnp.where(good, x["slot_offset"], 0.0)
        in_win = good & in_window
        saturated = (cmd.u_applied_V != cmd.u_command_V) & run if limit is not None else False
        dt_first = jnp.where(in_win & (state.stats.count == 0), dt, state.dt_first)
        stats = state.stats.update(good, in_win, e_theta, es.u_out, saturated)
        obs = state.observer_error_max
        if has_observer:
            eh = aux["estimated_position_error_rad"]
            obs = (jnp.where(in_win & run, jnp.maximum(obs[0], jnp.abs(eh - e_theta)), obs[0]),)
        new = EDCState(dt=dt, dw=dw, control=ctrl, u=u_act, u_prev=(), status=new_status,
                       failed_at=failed_at, pulse=pulse, stats=stats, dt_first=dt_first,
                       disturbance=(), current=cur, observer_error_max=obs, ext=es)
        out = None
        if trace:
            out = (dt, dw, es.u_out, jnp.where(run, cmd.u_command_V, es.u_out),
                   aux.get("estimated_position_error_rad"), aux.get("estimated_speed_error_rad_s"),
                   jnp.where(good & run, delay_out, jnp.nan),
                   (jnp.where(good, overran_a, 0), jnp.where(good, overran, 0)),
                   jnp.where(good, killed_a, 0), jnp.where(good, killed, 0))
        return new, out

    def step(state: EDCState, x):
        if extended:
            return ext_step(state, x)
        dt, dw, u, d_state, cur = state.dt, state.dw, state.u, state.disturbance, state.current
        pulse = state.pulse + 1
        cur_new = cur
        if has_L:
            def integ(dt, dw, u, xd, **kw):
                out = integrate_L(dt, dw, cur[0], u, xd, **kw)
                return out[0], out[1], (out[2],)
        else:
            def integ(dt, dw, u, xd, **kw):
                return integrate(dt, dw, u, xd, **kw) + (cur,)
        if slots and delay is not None:
            # Delay and slot errors: the delayed split step over the true pulse interval
            # (a delay makes the loop looped, so xs holds the true start angle).
            theta_start, hk, extra_dt, _ = x
            dt_new, dw_new, cur_new = delayed_interval(dt, dw, cur, state.u_prev[0], u, pulse - 1,
                                                       theta0=theta_start, length=hk * S)
            dt_new = dt_new + extra_dt
        elif slots:
            xd, hk, extra_dt, _ = x
            if looped:  # xs holds the pulse's true start angle
                xd = stages_at(xd, 0.5 * hk)
            dt_new, dw_new, cur_new = integ(dt, dw, u, xd, h_=hk, half=0.5 * hk, sixth=hk / 6.0)
            dt_new = dt_new + extra_dt  # (true pulse distance − Δθ) / ω_r of the reference
        elif streaming:
            s_state, d_first = d_state
            xd = (d_first,) + d_values(s_state)
            dt_new, dw_new, cur_new = integ(dt, dw, u, xd)
            d_state = (d_advance(s_state), xd[-1])
        elif delay is None and looped:
            theta0 = (pulse - 1).astype(dtype) * jnp.asarray(dth, dtype)
            if carry_phasors:
                stages = stages_at(theta0, half, d_state, rot_half)
                dt_new, dw_new, cur_new = integ(dt, dw, u, stages)
                d_state = rotate(d_state, rot_pulse)
            else:
                dt_new, dw_new, cur_new = integ(dt, dw, u, stages_at(theta0, half))
        elif delay is None:
            dt_new, dw_new, cur_new = integ(dt, dw, u, x)
        else:
            dt_new, dw_new, cur_new = delayed_interval(dt, dw, cur, state.u_prev[0], u, pulse - 1)
        finite = jnp.isfinite(dt_new) & jnp.isfinite(dw_new)
        for c_ in cur_new:
            finite = finite & jnp.isfinite(c_)
        good, new_status = check_update(state.status, finite, wr + dw_new > thr,
                                        wr + dw_new <= thr_hi)
        failed_at = jnp.where((state.status == Status.OK) & ~good, pulse, state.failed_at)
        dt = jnp.where(good, dt_new, dt)
        dw = jnp.where(good, dw_new, dw)
        if timer_resolution_s is not None:
            # The pulse is time-stamped by a timer of finite resolution: the controller sees
            # the quantised measured time t_m = res · round(t / res) (res = 0: exact).
            dt_seen = stamp(pulse, dt)
        else:
            dt_seen = dt
        cmd, ctrl_new, aux = control(dt_seen, state.control)
        cur = freeze(good, cur_new, cur)
        # The previous u is only needed while a delay keeps it acting into the next step;
        # without a delay it is not carried at all (a dead loop value still costs).
        u_prev = (u,) if delay is not None else ()
        u = jnp.where(good, cmd.u_applied_V, u)
        ctrl = freeze(good, ctrl_new, state.control)

        e_theta = wr * dt  # e_θ = −ω_r e_t = ω_r δt, eq. (5)
        if slots:
            # The print sees the true position: subtract the slot's angular error.
            e_theta = e_theta - jnp.where(good, x[3], 0.0)
        in_window = good & (pulse > settle_pulses)
        saturated = (cmd.u_applied_V != cmd.u_command_V) if limit is not None else False
        dt_first = jnp.where(in_window & (state.stats.count == 0), dt, state.dt_first)
        stats = state.stats.update(good, in_window, e_theta, u, saturated)
        obs = state.observer_error_max
        if has_observer:
            eh = aux["estimated_position_error_rad"]
            obs = (jnp.where(in_window, jnp.maximum(obs[0], jnp.abs(eh - e_theta)), obs[0]),)
        new = EDCState(dt=dt, dw=dw, control=ctrl, u=u, u_prev=u_prev, status=new_status,
                       failed_at=failed_at, pulse=pulse, stats=stats, dt_first=dt_first,
                       disturbance=d_state, current=cur, observer_error_max=obs)
        out = None
        if trace:
            out = (dt, dw, u, cmd.u_command_V,
                   aux.get("estimated_position_error_rad"), aux.get("estimated_speed_error_rad_s"))
        return new, out

    status0 = initial_status(sc, jnp.asarray(dth, dtype) * inv_wr)
    ext0 = ()
    if extended:
        xs = ext_xs
        i0 = jnp.asarray(0, jnp.int32)
        slots0 = (empty_slot,) * n_slots
        if n_slots:
            # u0 "switches" to itself at update 1's output instant: physically nothing,
            # numerically the same split of the first interval as the delayed path's
            # (u_prev = u = u0), so that the deterministic limit matches it on the same
            # sub-steps. Its delay PSEUDO keeps it out of the statistics; segment() drops it
            # after the first segment.
            r0 = c_all[0] if policy == "asap" else jnp.maximum(fixed_delay, c_all[0])
            slots0 = ((r0, u0, jnp.asarray(True), jnp.asarray(PSEUDO, dtype)),) + slots0[1:]
        ext0 = ExtState(
            slots=slots0,
            jobs=Jobs.start(dtype) if has_jobs else (),
            ctrl_before=(ctrl0, i0) if overrun_policy == "abort" else (),
            u_out=u0,
            delays=(zero, zero, i0) if timing is not None else (),
            clock=(zero, i0, zero) if wrap is not None else (),
            count=i0 if has_faults else (),
            accepted=(zero, i0) if detect else (),
            update=i0 if counts_updates else (),
            faults=(i0, i0, i0, i0) if has_faults else (),
            prev_row=i0 if has_jobs and trace else ())
    state0 = EDCState(
        dt=dt0, dw=dw0, control=ctrl0, u=u0,
        u_prev=(u0,) if delay is not None and not extended else (),
        status=status0, failed_at=jnp.where(status0 == Status.OK, -1, 0).astype(jnp.int32),
        pulse=jnp.asarray(0, jnp.int32), stats=WindowStats.start(u0, dtype), dt_first=zero,
        disturbance=d_state0,
        # armature current at pulse 0: steady state of the electrical equation
        current=((u0 - m.torque_constant_Nm_per_A * sc.plant.initial_speed_rad_s)
                 / m.resistance_ohm,) if has_L else (),
        observer_error_max=(zero,) if has_observer else (),
        ext=ext0,
    )
    # jax.grad through the scan: the backward pass recomputes each pulse from its carry
    # instead of storing every RK4 stage's residuals (about a hundred batch arrays per
    # pulse, streamed through memory). 1,000 scenarios × 600 pulses: 1.25 s → 0.24 s per
    # gradient. Saving the sub-step states or the disturbance values as well measured no
    # faster. A no-op without differentiation.
    step = jax.checkpoint(step, prevent_cse=False)
    # unroll=1: unrolling pulses gained nothing on a CPU (1, 2, 4, 8 measured) and
    # multiplies the compile time of the gradient.
    final, ys = jax.lax.scan(step, state0, xs, length=n_pulses)
    stats = final.stats
    count = stats.count
    mean, deviation = stats.mean_and_deviation()
    # Average pulse rate over the window: (count − 1) pulse distances in t_last − t_first.
    span_s = (count - 1).astype(dtype) * dth * inv_wr + (final.dt - final.dt_first)
    rate = jnp.where(count > 1, (count - 1).astype(dtype) / jnp.where(count > 1, span_s, 1.0), zero)
    summary = Summary(
        deviation_rad=deviation,
        mean_position_error_rad=mean,
        update_rate_Hz=rate,
        status=final.status,
        failed_at_update=final.failed_at,
        n_window_updates=count,
        u_min_V=stats.u_min,
        u_max_V=stats.u_max,
        saturated_fraction=stats.saturated_fraction(),
        max_observer_error_rad=final.observer_error_max[0] if has_observer else None,
    )
    if extended:
        es = final.ext
        if es.delays:
            # outputs still pending at the end act after the run: their updates (released
            # in the window) produced an output too
            delays = es.delays
            for _, _, v, d in es.slots:
                delays = record(delays, d, v)
            es = es._replace(delays=delays)
        summary = _ext_summary(summary, es, timing is not None, has_faults, dtype)
    tr = None
    if trace:
        dts, dws, us, ucs, ehs, dwhs = ys[:6]
        if extended:
            slot_offset = xs["slot_offset"] if slots else 0.0
        else:
            slot_offset = xs[3] if slots else 0.0
        pulses = jnp.arange(1, n_pulses + 1, dtype=jnp.int32)
        theta = pulses.astype(dtype) * jnp.asarray(dth, dtype)
        tr = Trace(
            update=pulses,
            t_s=theta * inv_wr + dts,
            position_error_rad=wr * dts - slot_offset,
            omega_rad_s=wr + dws,
            u_V=us,
            theta_rad=theta,
            time_error_s=-dts,
            u_command_V=ucs if limit is not None else None,
            estimated_position_error_rad=ehs if has_observer else None,
            estimated_omega_rad_s=wr + dwhs if has_observer else None,
            delay_s=_without_killed(ys[6], ys[8:], n_pulses) if extended and timing is not None
            else None,
            overrun=_rows_flagged(ys[7], n_pulses) if extended and timing is not None
            else None,
        )
    return Result(summary=summary, trace=tr, loop="event_driven")


def _rows_flagged(flag_rows, n: int):
    """The trace's overrun column: True on the rows (1 … n; 0 = none) named in
    ``flag_rows`` (per step, the row of an update found overrun there; the overrun is known
    only at the next release, hence placed after the scan, docs/timing.md §4)."""
    flags = jnp.zeros((n,), bool)
    for rows in flag_rows:
        flags = flags.at[jnp.where(rows > 0, rows - 1, n)].set(True, mode="drop")
    return flags


def _without_killed(delays, killed_rows, n: int):
    """The trace's release → output delays with those of aborted updates set to NaN (they
    produced no output; the abort is known only at a later release, hence after the scan).
    ``killed_rows``: per row, the pulses (1 … n; 0 = none) whose update was killed there."""
    for rows in killed_rows:
        delays = delays.at[jnp.where(rows > 0, rows - 1, n)].set(jnp.nan, mode="drop")
    return delays


def _ext_summary(summary: Summary, es: ExtState, has_timing: bool, has_faults: bool,
                 dtype) -> Summary:
    """The issue-20 fields of :class:`~edcjax.result.Summary` from the final carry."""
    fields = {}
    if has_timing:
        total, mx, n = es.delays
        has = n > 0
        fields.update(overruns=es.jobs.overruns, skipped_updates=es.jobs.skipped,
                      late_outputs=es.jobs.late,
                      mean_delay_s=jnp.where(has, total / jnp.maximum(n, 1).astype(dtype), 0.0),
                      max_delay_s=jnp.where(has, mx, 0.0))
    if has_faults:
        missed, spurious, rejected, corrected = es.faults
        fields.update(missed_pulses=missed, spurious_pulses=spurious, rejected_pulses=rejected,
                      corrected_pulses=corrected)
    return dataclasses.replace(summary, **fields)
