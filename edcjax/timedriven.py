"""The time-driven loop (:class:`~edcjax.loops.TimeDriven`): one ``jax.lax.scan`` over samples.

The baseline of the paper's section 4 samples at a fixed T_s (4 ms, 250 Hz) and reads a
12 PPR encoder whose pulses are counted and time-stamped asynchronously. Its controller
(:class:`~edcjax.observer.ObserverPD`) is an observer plus a PD; any controller of the
contract (:mod:`edcjax.controllers`) runs here, fed the newest pulse's reading. The loop
is::

    for each sample k = 0 … n−1, with u_k held over [t_k, t_{k+1}) (zero-order hold):
        integrate eq. (1) over T_s (RK4, ``loop.substeps`` sub-steps), d = d(θ) at the stages
        locate every encoder pulse θ = n Δθ crossed (Δθ = 2π/PPR) and time-stamp the last
        at t_{k+1}: the controller law's step with (count, last stamp), then u_{k+1}

:func:`time_driven` is the kernel of one scenario; :func:`edcjax.simulate` checks, vmaps
and jits it. The scenario supplies every effect (``actuator.delay_s``, ``actuator.drive``,
``plant.inductance_H``, ``encoder.timer_resolution_s``, slot errors, missed pulses), the
loop the sample period, the sub-steps and the speed thresholds.

**State.** Like the spatial simulator (:mod:`edcjax.spatial`, docs/modelling.md §2) the carry holds
deviations from the reference, never absolute values: the position error
e_θ = θ_r − θ with θ_r = ω_r t (eq. 5's e_θ, the print-quality signal) and Δω = ω − ω_r;
the observer likewise carries ê = θ_r − θ̂ and Δω̂ = ω̂ − ω_r. The dynamics (eq. 1) are::

    de_θ/dt = −Δω
    dΔω/dt  = a₀ + (k/(R J)) Δu − ((k²/R + B)/J) Δω − d(θ)/J,   θ = θ_r − e_θ

with u = u_ff + Δu and a₀ = (k/(R J)) u_ff − ((k²/R + B)/J) ω_r (zero for K_ff of eq. 6).
Angles are measured from the pulse grid point just below θ_r(t_k), which is computed
before the scan, so pulse detection only ever compares small numbers.

**Pulses.** On each sub-step [τ₀, τ₀ + h] the angle is interpolated with the cubic
Hermite polynomial through θ and ω = dθ/dt at both ends (exact to O(h⁴), the order of the
integrator), and the crossing of the last grid angle n Δθ passed is found with Newton's
method on that cubic, starting from the linear interpolant. The stamp is optionally
quantised down to a multiple of ``encoder.timer_resolution_s`` (a free-running timer).

**Switched drive** (``actuator.drive.model = "switched"``, :mod:`edcjax.drive`): every PWM
period of a sample is integrated piece by piece. Bipolar: up to D·T with the edge delays of
the current direction at 0, then the rest with those of the direction at D·T. Unipolar: the
diode-clamped freewheel pieces are split at the analytic zero crossing of the current; after
it the current is set to 0 and held there (V_m = R i + k ω at every RK4 stage: DCM).

**Timing** (issue 20; docs/timing.md §1–§6; entered only when the scenario has
``actuator.timing``, ``encoder.faults``, ``encoder.clock_drift_ppm`` or
``encoder.timer_wrap_s``: with all four ``None`` the scan is the one above, op for op). The
update of sample k is released at the sample instant, k T_s on the controller clock, i.e.
t_k = k T_s/(1 + ρ·10⁻⁶) in true time; it reads the encoder as of t_k and needs C_k
(:class:`~edcjax.timing.ExecutionTime`, drawn from ``UpdateTiming.uniforms(n)[k − 1]``),
preempted by the more urgent tasks (``Interference.finish_s``). Its output acts from
a_k = f_k (``asap``: a variable delay, lecture 6.2) or max(t_k + D, f_k) (``fixed``: "exactly
one sample delay" for D = T_s, lecture 6.2.3; f_k > t_k + D is a late output). As
durations are known at the release, so are f_k, the overrun f_k > t_{k+1} and the policy's
verdict (``skip``: the releases while it runs are not run; ``abort``: no law step, no
output; ``queue``: one pending release starts at the finish, a second is lost). The
outputs in flight (at most two) switch the held u inside the next sample interval: the
delayed path's two S-sub-step segments with the switch at a per-sample instant (three
segments under ``queue``, where two outputs can land in one interval); an output beyond
the interval is carried to the next. A constant C = τ with ``asap`` integrates on exactly
the sub-steps of ``actuator.delay_s = τ``.

Clock and timer: the stamps are c(t) = (1 + ρ·10⁻⁶) t, floored to the resolution as
today; with a wrap W the software sees them mod W and unwraps by (stamp − previous) mod W
at every accepted event, so an interval of W or more loses whole wraps (the measured
pulse age grows by them). The reported e_θ = θ_r − θ is the true one (it ramps by −ρ·10⁻⁶·ω_r·t as
the loop locks to its own clock: the motor runs fast by ρ when ρ > 0).

Pulse faults (:class:`~edcjax.timing.PulseFaults`) and a wrapping timer run the
candidate-pulse path of the slot errors event by event: true pulse k is missed per the
list or its draw; a spurious event of the interval after pulse k sits at θ_k + α_k Δθ_k
(one more crossing level per interval); with a window (lo, hi) each event's measured
interval Δm since the last accepted one is compared with T_e = 2π/(PPR ω_r): below
lo·T_e it is rejected, above hi·T_e it counts round(Δm/T_e). The draws are
``PulseFaults.draws(pulse_draw_count(...))``, read per sample through a window from the
last pulse. The switched PWM drive is not modelled with update timing or clock drift
(refused in one line).

**Failure as data.** If ω falls below ``min_speed_fraction · ω_r`` at a sub-step end (stall
or reversal: the pulse counter assumes forward motion; ``STALLED``), rises above
``max_speed_fraction · ω_r`` at a sample (a runaway: ``OVERSPEED``, checked at every update
as the event-driven loop checks at every pulse) or a state turns non-finite, the
scenario gets a :class:`~edcjax.status.Status` code and its whole state is frozen at the
last good sample; the rest of a vmapped batch is untouched.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .controllers import Measurement, OperatingPoint
from .drive import freewheel
from .disturbances import Disturbance
from .loop_state import WindowStats, check_update, freeze, initial_status
from .loops import TimeDriven
from .result import Result, Summary, Trace
from .scenario import Scenario
from .status import Status

__all__ = ["TimeDrivenState", "pulse_draw_count", "time_driven"]

_NEWTON_ITERATIONS = 3
_ESTIMATES = ("estimated_position_error_rad", "estimated_speed_error_rad_s")


class _Averaged(NamedTuple):
    """The averaged drive's input: the command u and u − u_ff (for the 2nd-order current)."""

    u: jnp.ndarray
    du: jnp.ndarray


class _Floating(NamedTuple):
    """A motor voltage dV (− u_ff), or, where ``floating``, the DCM voltage R i + k ω."""

    dV: jnp.ndarray
    floating: jnp.ndarray


class TimeDrivenState(NamedTuple):
    """The carry of the time-driven scan (one sample to the next).

    Attributes:
        x: the plant, (e_θ, Δω, Δi): position error θ_r − θ, speed and current deviations.
        n: the last pulse index passed; cnt: pulses counted (n − missed).
        age: t_k − t_stamp of the newest counted pulse.
        control: the controller law's state (:mod:`edcjax.controllers`).
        du, du_prev: u − u_ff applied from this sample, and from the previous one (which
            acts on until t_k + τ with a computational delay).
        estimate: the observer's corrected (ê, Δω̂) at t_k, or () for controllers without.
        status, failed_at, sample: :class:`~edcjax.status.Status`, its sample, and k.
        stats: the window statistics (:class:`~edcjax.loop_state.WindowStats`).
        observer_error_max: (max |ê − e_θ| over the window,) with an observer, else ().
        n_settle: the pulse count at the end of the settling (for the pulse rate).
        ripple_max: the largest current ripple within a sample over the window.
        timed: the update-timing, clock and pulse-fault state (:class:`_Timed`), or ()
            when the scenario has none of them (then the scan is exactly today's).
    """

    x: tuple
    n: jnp.ndarray
    cnt: jnp.ndarray
    age: jnp.ndarray
    control: tuple
    du: jnp.ndarray
    du_prev: jnp.ndarray
    estimate: tuple
    status: jnp.ndarray
    failed_at: jnp.ndarray
    sample: jnp.ndarray
    stats: WindowStats
    observer_error_max: tuple
    n_settle: jnp.ndarray
    ripple_max: jnp.ndarray
    timed: tuple = ()


class _Events(NamedTuple):
    """The pulse-event state of the timed loop, carried through a sample's sub-steps.

    ``last`` is the newest accepted event's stamp on the controller clock, relative to the
    sample's start c(t_k) (so −age at the start); ``loss`` what the timer unwrapping has
    lost so far (a multiple of the wrap W); ``spurious_done``: the spurious event of the
    interval after the last true pulse has occurred; then the counters (whole run).
    """

    last: jnp.ndarray
    loss: jnp.ndarray
    spurious_done: jnp.ndarray
    missed: jnp.ndarray
    spurious: jnp.ndarray
    rejected: jnp.ndarray
    corrected: jnp.ndarray


class _Timed(NamedTuple):
    """The state the timed loop adds (issue 20), from one sample to the next.

    Attributes:
        du_app: u − u_ff acting at the start of the sample (zero-order hold).
        pend_a, pend_du, pend_valid: the outputs in flight, oldest first (at most two):
            instant (true s after the sample's start), value, present.
        f_last, s_last: finish and start of the last admitted job, relative to the
            sample's start (true s; ≤ 0 once done/started).
        overruns, skipped, late: counts over the whole run (docs/timing.md §4, §3).
        delay_sum, delay_max, n_delay: release → output over the window's outputs.
        events: the :class:`_Events` counters and unwrap loss (its ``last`` unused here).
    """

    du_app: jnp.ndarray
    pend_a: jnp.ndarray
    pend_du: jnp.ndarray
    pend_valid: jnp.ndarray
    f_last: jnp.ndarray
    s_last: jnp.ndarray
    overruns: jnp.ndarray
    skipped: jnp.ndarray
    late: jnp.ndarray
    delay_sum: jnp.ndarray
    delay_max: jnp.ndarray
    n_delay: jnp.ndarray
    events: _Events


def _hermite_crossing(phi0, phi1, slope0, slope1, level):
    """s ∈ [0, 1] where the cubic Hermite p (p(0)=φ₀, p(1)=φ₁, p'(0)=m₀, p'(1)=m₁) hits level.

    Newton from the linear interpolant; the slopes are h·ω > 0, so p is close to linear.
    """
    span = phi1 - phi0
    s = jnp.clip((level - phi0) / jnp.where(span > 0, span, 1.0), 0.0, 1.0)
    for _ in range(_NEWTON_ITERATIONS):
        s2 = s * s
        s3 = s2 * s
        p = (
            (2 * s3 - 3 * s2 + 1) * phi0
            + (s3 - 2 * s2 + s) * slope0
            + (-2 * s3 + 3 * s2) * phi1
            + (s3 - s2) * slope1
        )
        dp = (6 * s2 - 6 * s) * (phi0 - phi1) + (3 * s2 - 4 * s + 1) * slope0 + (3 * s2 - 2 * s) * slope1
        s = jnp.clip(s - (p - level) / jnp.where(dp > 0, dp, 1.0), 0.0, 1.0)
    return s


def _substeps_per_sample(sc: Scenario, loop: TimeDriven) -> int | None:
    """RK4 sub-steps per sample of the non-switched paths (None for the switched drive)."""
    drive = sc.actuator.drive
    if drive is not None and drive.model == "switched":
        return None
    timing = sc.actuator.timing
    if timing is not None:
        return loop.substeps * (3 if timing.overrun == "queue" else 2)
    return loop.substeps * (2 if sc.actuator.delay_s is not None else 1)


def pulse_draw_count(sc: Scenario, loop: TimeDriven, n_samples: int) -> int:
    """The n of ``PulseFaults.draws(n)`` the time-driven loop uses for ``n_samples``.

    The candidate-pulse path passes at most two true pulses per sub-step, so no run reaches
    a pulse index above 2 × (sub-steps per sample) × n_samples: that is n (+2), static
    while ω_r may be traced. With JAX's partitionable threefry (the default since 0.5) the
    draws are prefix-consistent (``draws(m)[:k] == draws(k)``), so a reference may replay
    them with any n that covers its pulses. The switched drive's pieces are not bounded
    this way: 8 revolutions per sample there.
    """
    sub = _substeps_per_sample(sc, loop)
    if sub is None:
        return int(n_samples) * sc.ppr * 8 + 2
    return int(n_samples) * 2 * sub + 2


def _rk4_unrolled_or_loop(body, carry, count):
    """``count`` applications of ``body``: a fori_loop (one compiled body) unless count is 1."""
    if count <= 1:
        for _ in range(count):
            carry = body(carry)
        return carry
    return jax.lax.fori_loop(0, count, lambda _, c: body(c), carry)


def time_driven(sc: Scenario, loop: TimeDriven, n_samples: int, settle_samples: int,
                trace: bool) -> Result:
    """The time-driven loop of one scenario (module docstring); :func:`edcjax.simulate`
    validates, vmaps and jits it."""
    dtype = jnp.result_type(sc.plant.initial_speed_rad_s)
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    S = loop.substeps
    T = loop.sample_period_s
    T_ = f(T)
    dth = f(2.0 * math.pi / sc.ppr)
    m = sc.motor
    wr = f(sc.reference.speed_rad_s)
    J = f(m.inertia_kgm2)
    k_t = f(m.torque_constant_Nm_per_A)
    R = f(m.resistance_ohm)
    c_damp = f(m.total_damping_Nms_per_rad) / J
    c_volt = f(m.voltage_to_torque_Nm_per_V) / J
    b_damp = f(m.damping_Nms_per_rad) / J
    k_J = k_t / J
    kff = sc.controller.feedforward_gain_V_s_per_rad
    if kff is None:  # a controller swapped in with eqx.tree_at: the plant's own k + BR/k
        kff = m.feedforward_gain_V_s_per_rad
    uff = f(kff) * wr
    acc0 = c_volt * uff - c_damp * wr
    i0 = (uff - k_t * wr) / R  # the current of the 2nd-order model at u_ff, ω_r
    thr = loop.min_speed_fraction * wr
    thr_hi = loop.max_speed_fraction * wr  # over-speed: ω > max_speed_fraction · ω_r
    dist: Disturbance = sc.disturbance
    enc, act = sc.encoder, sc.actuator
    third_order = sc.plant.inductance_H is not None
    delayed = act.delay_s is not None
    limited = act.limit_V() is not None
    slot_errors = enc.slot_errors_rad is not None
    missed = enc.counts_missed_pulses
    L_H = f(sc.plant.inductance_H) if third_order else None
    delay = f(act.delay_s) if delayed else None
    lim = f(act.limit_V()) if limited else None
    drive = act.drive
    pwm_periods = int(round(drive.f_pwm_Hz * T)) if drive is not None else 0
    eps = enc.slot_errors_rad.astype(dtype) if slot_errors else None
    ppr = sc.ppr
    res = None if enc.timer_resolution_s is None else f(enc.timer_resolution_s)

    # ------------------------------------------------ issue 20: timing, clock, pulse faults
    # Entered only when the scenario has one of them (None is structure): otherwise the
    # scan below is exactly the one before issue 20, bit for bit.
    timing = act.timing
    faults = enc.faults
    drifting = enc.clock_drift_ppm is not None
    wrapping = enc.timer_wrap_s is not None
    timed = timing is not None or faults is not None or drifting or wrapping
    if timed and drive is not None and drive.model == "switched" and (
            timing is not None or drifting):
        raise ValueError("actuator.drive.model = 'switched' is not modelled with update timing "
                         "or clock drift by the TimeDriven loop; use drive.model = 'averaged'")
    # Outputs that can switch within one sample (docs/timing.md §4): with skip or abort only
    # one job runs at a time and its output lands in one interval; a queued job can finish
    # in the same interval as the one before it.
    n_switch = 2 if timing is not None and timing.overrun == "queue" else 1
    # Per-event processing (a wrapped timer unwraps at every event, detection judges every
    # event): the candidate-pulse path, extended by the spurious events.
    events = timed and (slot_errors or missed or faults is not None or wrapping)
    spurious = faults is not None and (bool(faults.spurious_pulses)
                                       or faults.spurious_probability is not None)
    detect = faults is not None and faults.window is not None
    clk = 1.0 + f(enc.clock_drift_ppm) * 1e-6 if drifting else None  # c(t) = clk·t
    Tt = T_ / clk if drifting else T_  # the true sample period: k T_s on the controller clock
    W = f(enc.timer_wrap_s) if wrapping else None
    # The nominal pulse period the detection compares with [controller s].
    Te = dth / wr if detect else None

    # The sample grid is known in advance: θ_r(t_k) = m_k Δθ + ρ_k, 0 ≤ ρ_k < Δθ.
    k = jnp.arange(n_samples, dtype=dtype)
    t_k = k * T_
    theta_rk = wr * t_k
    m_k = jnp.floor(theta_rk / dth)
    rho_k = theta_rk - m_k * dth
    # A free-running timer of resolution res: t_k mod res, so that stamps are floored
    # relative to t_k (res = 0: exact stamps).
    q_k = (jnp.mod(t_k, jnp.where(res > 0, res, 1.0)) * (res > 0) if res is not None
           else jnp.zeros_like(t_k))
    xs = (m_k.astype(jnp.int32), rho_k, theta_rk, q_k)
    if timed:
        # True sample instants t_k = k T_s / clk (the controller's k T_s, docs/timing.md §5):
        # the plant and θ_r(t) = ω_r t run in true time, the stamps and the controller's
        # reference on its own clock.
        t_k = k * Tt
        theta_rk = wr * t_k
        m_k = jnp.floor(theta_rk / dth)
        rho_k = theta_rk - m_k * dth
        c_k = k * T_  # the same instants on the controller clock: the timer's phase
        q_k = (jnp.mod(c_k, jnp.where(res > 0, res, 1.0)) * (res > 0) if res is not None
               else jnp.zeros_like(t_k))
        # The controller's θ_r(c_{k+1}) − m_k Δθ: ω_r (k+1) T_s, i.e. the true one plus
        # ω_r (c − t) at t_{k+1} (the drift it locks to).
        ref_k = rho_k + wr * Tt
        if drifting:
            ref_k = ref_k + wr * ((k + 1.0) * (T_ - Tt))
        t_rel = (k + 1.0) * Tt  # the true release instant of update k + 1
        if timing is not None:
            # C_j of update j = k + 1 from u_j = uniforms(n)[j − 1] (docs/timing.md §1).
            C_k = timing.execution.sample(timing.uniforms(n_samples, dtype),
                                          index=jnp.arange(n_samples)).astype(dtype)
        else:
            C_k = jnp.zeros_like(t_k)
        xs = (m_k.astype(jnp.int32), rho_k, theta_rk, q_k, ref_k, t_rel, C_k)

    # ---------------------------------------------------------------- the plant
    def deriv(x, tau, dV, theta_rk):
        """d/dt of (e_θ, Δω, Δi); dV = motor voltage − u_ff (piecewise constant), the
        averaged drive's command (its voltage for the current and speed at the stage), or
        a DCM-capable piece (:class:`_Floating`)."""
        e, dw, di = x
        if isinstance(dV, _Averaged):
            i_now = i0 + di if third_order else i0 + (dV.du - k_t * dw) / R
            ripple_L = L_H if drive.model == "averaged" else None  # small-ripple limit: no L
            dV = drive.mean_voltage(dV.u, i_now, k_t * (wr + dw), R, ripple_L).astype(dtype) - uff
        elif isinstance(dV, _Floating):
            # DCM: the floating leg makes V_m = R i + k ω, so di/dt = 0 (i held at 0).
            dV = jnp.where(dV.floating, R * di + k_t * dw, dV.dV)
        d = dist.torque_Nm(theta_rk + wr * tau - e) / J
        if third_order:
            # di/dt = (u − R i − k ω)/L, torque k i, in deviations from (i0, ω_r, u_ff).
            return (-dw, acc0 + k_J * di - b_damp * dw - d, (dV - R * di - k_t * dw) / L_H)
        return (-dw, acc0 + c_volt * dV - c_damp * dw - d, jnp.zeros_like(dw))

    def current(x, dV):
        """Armature current [A]: the state, or (u − k ω)/R for the 2nd-order model."""
        if third_order:
            return i0 + x[2]
        return i0 + (dV - k_t * x[1]) / R

    def is_missed(idx):
        out = jnp.zeros((), bool)
        if enc.missed_slots is not None:
            out = out | enc.missed_slots[jnp.mod(idx, ppr)]
        if enc.missed_pulse_probability is not None:
            seed = 0 if enc.missed_pulse_seed is None else enc.missed_pulse_seed
            key = jax.random.fold_in(jax.random.PRNGKey(seed), idx)
            out = out | (jax.random.uniform(key, (), dtype) < enc.missed_pulse_probability)
        return out

    # ---------------------------------------------------------------- timed: the encoder
    def stamp(tau, q_k):
        """The controller's stamp of an event at tau (true s after t_k), relative to
        c(t_k) = k T_s: c advances clk per true second (docs/timing.md §5), floored to the
        free-running timer's resolution as today."""
        tc = tau * clk if drifting else tau
        if res is not None:
            tq = jnp.floor((q_k + tc) / jnp.where(res > 0, res, 1.0)) * res - q_k
            tc = jnp.where(res > 0, tq, tc)
        return tc

    def level(idx, m_k):
        """Angle of true pulse idx past the grid point m_k Δθ (slot errors included)."""
        lev = (idx - m_k).astype(dtype) * dth
        if slot_errors:
            lev = lev + eps[jnp.mod(idx, ppr)]
        return lev

    if faults is not None:
        # One draw per pulse index (docs/timing.md §6): missed[k − 1], spurious[k], alpha[k].
        n_draw = pulse_draw_count(sc, loop, n_samples)
        # (no spurious events: no alpha draws; they were a third of the cost of the draws)
        draw_missed, draw_spur, draw_alpha = (faults if spurious else eqx.tree_at(
            lambda fa: fa.position_fraction, faults, jnp.asarray(0.5, dtype),
            is_leaf=lambda v: v is None)).draws(n_draw, dtype)
        missed_list = tuple(int(p) for p in faults.missed_pulses)
        spur_list = tuple(int(p) for p in faults.spurious_pulses)
        # The drawn arrays, as opposed to the lists, are read through a per-sample window
        # starting at the last pulse index of the previous sample: the candidate path
        # passes at most 2 true pulses per sub-step, so 2 per sub-step of the sample (+2)
        # bound the indices a sample can reach. Gathering from the whole (batch × n_draw)
        # arrays in every sub-step took 2.2 × as long (64 scenarios × 500 samples, CPU).
        sub_per_sample = _substeps_per_sample(sc, loop)
        windowed = sub_per_sample is not None
        n_win = min(n_draw, 2 * sub_per_sample + 2) if windowed else n_draw
        drawn = (faults.missed_probability is not None, faults.spurious_probability is not None,
                 faults.position_fraction is None)

    def draw_window(n0):
        """(base, missed, spurious, alpha) windows of the draws from pulse index n0."""
        if not (windowed and any(drawn)):
            return ()
        base = jnp.clip(n0, 0, n_draw - n_win)
        cut = lambda a, on: jax.lax.dynamic_slice(a, (base,), (n_win,)) if on else None  # noqa: E731
        return (base, *(cut(a, on) for a, on in zip((draw_missed, draw_spur, draw_alpha), drawn)))

    def drawn_at(win, which, i):
        """Draw ``which`` (0 missed, 1 spurious, 2 alpha) at index i (≥ the window base)."""
        if win:
            return win[1 + which][jnp.clip(i - win[0], 0, n_win - 1)]
        return (draw_missed, draw_spur, draw_alpha)[which][jnp.clip(i, 0, n_draw - 1)]

    def fault_missed(idx, win):
        out = jnp.zeros((), bool)
        for p in missed_list:
            out = out | (idx == p)
        if faults.missed_probability is not None:
            out = out | drawn_at(win, 0, idx - 1)
        return out

    def spurious_after(idx, win):
        out = jnp.zeros((), bool)
        for p in spur_list:
            out = out | (idx == p)
        if faults.spurious_probability is not None:
            out = out | drawn_at(win, 1, idx)
        return out

    def alpha_after(idx, win):
        if faults.position_fraction is not None:
            return f(faults.position_fraction)
        return drawn_at(win, 2, idx)

    def pulse_events(ph0, ph1, s0, s1, tau0, h, n, cnt, got, tau_p, ev, win, m_k, q_k):
        """Every event of one sub-step in order (docs/timing.md §5, §6): the true pulses (at
        most two per sub-step, as the candidate path), each missed or not, and the spurious
        event of each pulse interval; each accepted event's stamp and count."""
        last, loss, sp_done, n_mis, n_sp, n_rej, n_cor = ev
        one = jnp.ones((), jnp.int32)
        for _ in range(4 if spurious else 2):
            idx = n + 1
            lev_next = level(idx, m_k)
            if spurious:
                lev_n = level(n, m_k)
                is_sp = spurious_after(n, win) & ~sp_done
                lev = jnp.where(is_sp, lev_n + alpha_after(n, win) * (lev_next - lev_n), lev_next)
            else:
                is_sp = jnp.zeros((), bool)
                lev = lev_next
            crossed = ph1 >= lev
            true_pulse = crossed & ~is_sp
            lost = jnp.zeros((), bool)
            if missed:
                lost = is_missed(idx)
            if faults is not None:
                lost = lost | fault_missed(idx, win)
            lost = true_pulse & lost
            event = crossed & ~lost
            sl = _hermite_crossing(ph0, ph1, s0, s1, lev)
            qs = stamp(tau0 + sl * h, q_k)
            delta = qs - last  # the true interval since the last accepted event [ctrl s]
            if wrapping:
                # The software sees stamps mod W and unwraps by the interval mod W: an
                # interval of W or more loses whole wraps (docs/timing.md §5).
                d_meas = jnp.mod(delta, W)
                lose = delta - d_meas
            else:
                d_meas = delta
            inc = one
            rej = jnp.zeros((), bool)
            cor = jnp.zeros((), bool)
            if detect:
                lo, hi = faults.window
                rej = event & (d_meas < f(lo) * Te)
                cor = event & (d_meas > f(hi) * Te)
                inc = jnp.where(cor, jnp.round(d_meas / Te).astype(jnp.int32), one)
            acc = event & ~rej
            cnt = jnp.where(acc, cnt + inc, cnt)
            last = jnp.where(acc, qs, last)
            tau_p = jnp.where(acc, qs, tau_p)
            got = got | acc
            if wrapping:
                loss = jnp.where(acc, loss + lose, loss)
            n = jnp.where(true_pulse, idx, n)
            if spurious:
                sp_done = jnp.where(true_pulse, False, sp_done | (crossed & is_sp))
                n_sp = n_sp + (crossed & is_sp).astype(jnp.int32)
            n_mis = n_mis + lost.astype(jnp.int32)
            n_rej = n_rej + rej.astype(jnp.int32)
            n_cor = n_cor + jnp.where(cor & acc, inc - 1, 0)
        return n, cnt, got, tau_p, _Events(last, loss, sp_done, n_mis, n_sp, n_rej, n_cor)

    def substep(carry, h, dV, theta_rk, m_k, rho_k, q_k=None):
        """One RK4 sub-step of length h with the motor voltage u_ff + dV; pulse detection."""
        x, tau0, n, cnt, got, tau_p, w_min = carry[:7]
        extra = carry[7:]  # the pulse-event state of the timed loop (_Events), else ()
        half = 0.5 * h
        k1 = deriv(x, tau0, dV, theta_rk)
        x2 = tuple(a + half * b for a, b in zip(x, k1))
        k2 = deriv(x2, tau0 + half, dV, theta_rk)
        x3 = tuple(a + half * b for a, b in zip(x, k2))
        k3 = deriv(x3, tau0 + half, dV, theta_rk)
        x4 = tuple(a + h * b for a, b in zip(x, k3))
        k4 = deriv(x4, tau0 + h, dV, theta_rk)
        xn = tuple(a + (h / 6.0) * (b1 + 2.0 * (b2 + b3) + b4)
                   for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4))
        e, dw = x[0], x[1]
        e_new, dw_new = xn[0], xn[1]
        # Angle past the grid point m_k Δθ at both ends of the sub-step.
        ph0 = rho_k + wr * tau0 - e
        ph1 = rho_k + wr * (tau0 + h) - e_new
        s0, s1 = h * (wr + dw), h * (wr + dw_new)
        if events:
            n, cnt, got, tau_p, extra = pulse_events(
                ph0, ph1, s0, s1, tau0, h, n, cnt, got, tau_p, extra[0], extra[1], m_k, q_k)
            extra = (extra, carry[8])
        elif not (slot_errors or missed):
            j = jnp.floor(ph1 / dth)
            idx = m_k + j.astype(jnp.int32)
            crossed = idx > n
            sl = _hermite_crossing(ph0, ph1, s0, s1, j * dth)
            tau_p = jnp.where(crossed, tau0 + sl * h, tau_p)
            n = jnp.where(crossed, idx, n)
            cnt = jnp.where(crossed, idx, cnt)
            got = got | crossed
        else:
            for _ in range(2):  # at most two pulses per sub-step (validated)
                idx = n + 1
                level = (idx - m_k).astype(dtype) * dth
                if slot_errors:
                    level = level + eps[jnp.mod(idx, ppr)]
                crossed = ph1 >= level
                detected = crossed & ~is_missed(idx) if missed else crossed
                sl = _hermite_crossing(ph0, ph1, s0, s1, level)
                tau_p = jnp.where(detected, tau0 + sl * h, tau_p)
                cnt = jnp.where(detected, cnt + 1, cnt)
                got = got | detected
                n = jnp.where(crossed, idx, n)
        w_min = jnp.minimum(w_min, wr + dw_new)
        return (xn, tau0 + h, n, cnt, got, tau_p, w_min, *extra)

    def segment(carry, duration, dV, count, xk):
        _, rho, th, q = xk[:4]
        m_ = xk[0]
        h = duration / count
        return _rk4_unrolled_or_loop(lambda cc: substep(cc, h, dV, th, m_, rho, q), carry, count)

    def motor_voltage(du_app, x):
        """dV for an averaged (or ideal) amplifier given the applied command u_ff + du_app."""
        if drive is None:
            return du_app
        # The period average for the current at every RK4 stage (drive.mean_voltage).
        return _Averaged(uff + du_app, du_app)


    def switches(carry, pend, Ts, xk):
        """[t_k, t_k + T_s] with the held u switched at the outputs in flight that land in
        it (lecture 6.2: the delayed path's two segments, at per-sample instants): segment
        p runs S sub-steps from the previous switch to output p (or to the sample's end)."""
        pend_a, pend_du, pend_valid, du_cur = pend
        t_prev = jnp.zeros((), dtype)
        hits = []
        for p in range(n_switch):
            hit = pend_valid[p] & (pend_a[p] < Ts)
            t_sw = jnp.where(hit, jnp.clip(pend_a[p], t_prev, Ts), Ts)
            carry = segment(carry, t_sw - t_prev, motor_voltage(du_cur, carry[0]), S, xk)
            du_cur = jnp.where(hit, pend_du[p], du_cur)
            t_prev = t_sw
            hits.append(hit)
        carry = segment(carry, Ts - t_prev, motor_voltage(du_cur, carry[0]), S, xk)
        hits += [jnp.zeros((), bool)] * (2 - n_switch)
        return carry, (du_cur, hits[0], hits[1])

    def sample_interval(x, du_old, du_new, n, cnt, xk, extra=(), Ts=T_, pend=None):
        """Integrate [t_k, t_k + T_s]; the new u acts from t_k + τ (τ = 0: at once).

        Timed loop only: ``extra`` is the pulse-event state carried through the sub-steps,
        ``Ts`` the true sample period, ``pend`` the outputs in flight (:func:`switches`)."""
        q_k = xk[3]
        carry = (x, jnp.zeros((), dtype), n, cnt, jnp.zeros((), bool), jnp.zeros((), dtype),
                 wr + x[1], *extra)
        switched_at = None
        ripple = jnp.zeros((), dtype)
        if drive is not None and drive.model == "switched":
            Tp = f(drive.period_s)
            zero_dv = jnp.zeros((), dtype)
            n_old = jnp.ceil(delay / Tp - 1e-9) if delayed else 0.0

            q = loop.pwm_substeps

            def run_pieces(cc, durs, V, i_lo, i_hi):
                for p in range(durs.shape[0]):
                    cc = segment(cc, durs[p], V[p] - uff, q, xk)
                    i_now = current(cc[0], V[p] - uff)
                    i_lo, i_hi = jnp.minimum(i_lo, i_now), jnp.maximum(i_hi, i_now)
                return cc, i_lo, i_hi

            def bipolar_period(cc, u):
                # The current direction is read at each commanded edge (0 and D·T): the
                # output edges after it are timed for it (drive.bipolar_pieces).
                i_a = current(cc[0], u - uff)
                t_b = drive.commanded_edge_s(u).astype(dtype)
                pts, V = drive.bipolar_pieces(u, jnp.sign(i_a), jnp.sign(i_a))
                pts, V = pts.astype(dtype), V.astype(dtype)
                durs = jnp.clip(pts[1:], 0.0, t_b) - jnp.clip(pts[:-1], 0.0, t_b)
                cc, i_lo, i_hi = run_pieces(cc, durs, V, i_a, i_a)
                i_b = current(cc[0], u - uff)
                pts, V = drive.bipolar_pieces(u, jnp.sign(i_a), jnp.sign(i_b))
                pts, V = pts.astype(dtype), V.astype(dtype)
                durs = jnp.clip(pts[1:], t_b, Tp) - jnp.clip(pts[:-1], t_b, Tp)
                return run_pieces(cc, durs, V, i_lo, i_hi)

            def freewheel_piece(cc, duration, v_lo, v_hi, i_lo, i_hi):
                # Diode-clamped off phase: V_m = v_lo or v_hi until the current reaches
                # zero (analytic first-order crossing), then DCM: i = 0, V_m = e_b.
                x = cc[0]
                v1, t_z = freewheel(i0 + x[2], k_t * (wr + x[1]), v_lo, v_hi, R, L_H, duration)
                cc, i_lo, i_hi = run_pieces(cc, t_z[None], v1[None], i_lo, i_hi)
                x = cc[0]
                dcm = t_z < duration
                x = (x[0], x[1], jnp.where(dcm, -i0, x[2]))
                cc = (x, *cc[1:])
                cc = segment(cc, duration - t_z, _Floating(zero_dv, dcm), q, xk)
                i_now = current(cc[0], zero_dv)
                return cc, jnp.minimum(i_lo, i_now), jnp.maximum(i_hi, i_now)

            def unipolar_period(cc, u):
                i_a = current(cc[0], u - uff)
                durs, v_on, v_lo, v_hi = (a.astype(dtype) for a in drive.unipolar_pieces(u))
                cc, i_lo, i_hi = freewheel_piece(cc, durs[0], v_lo, v_hi, i_a, i_a)
                cc, i_lo, i_hi = run_pieces(cc, durs[1:2], v_on[None], i_lo, i_hi)
                return freewheel_piece(cc, durs[2], v_lo, v_hi, i_lo, i_hi)

            one_period = bipolar_period if drive.mode == "bipolar" else unipolar_period

            def period(j, state):
                cc, rip = state
                du = jnp.where(j < n_old, du_old, du_new) if delayed else du_new
                cc, i_lo, i_hi = one_period(cc, uff + du)
                return cc, jnp.maximum(rip, i_hi - i_lo)

            carry, ripple = jax.lax.fori_loop(0, pwm_periods, period, (carry, ripple))
        elif pend is not None:
            carry, switched_at = switches(carry, pend, Ts, xk)
        elif delayed:
            carry = segment(carry, delay, motor_voltage(du_old, x), S, xk)
            carry = segment(carry, Ts - delay, motor_voltage(du_new, carry[0]), S, xk)
        else:
            carry = segment(carry, Ts, motor_voltage(du_new, x), S, xk)
        x, _, n, cnt, got, tau_p, w_min = carry[:7]
        if timed:
            # The events path stamps each event as it is found (controller clock, quantised).
            tau_c = tau_p if events else stamp(tau_p, q_k)
            return x, n, cnt, got, tau_c, w_min, ripple, carry[7:], switched_at
        if res is not None:
            # Stamp = floor(t / res)·res, written relative to t_k: q_k = t_k mod res.
            tau_q = jnp.floor((q_k + tau_p) / jnp.where(res > 0, res, 1.0)) * res - q_k
            tau_p = jnp.where(res > 0, tau_q, tau_p)
        return x, n, cnt, got, tau_p, w_min, ripple

    # ---------------------------------------------------------------- the controller
    # The controller contract (edcjax.controllers), realised at ω_r before the scan. At
    # t_k the encoder reading is the newest pulse n, its stamp age t_k − t_n and the
    # reference minus its angle, θ_r(t_k) − n Δθ; its time error is then
    # e_t = t_r(nΔθ) − t_n = age − (θ_r(t_k) − nΔθ)/ω_r.
    law = sc.controller.law(OperatingPoint(speed_rad_s=wr, feedforward_V=uff), dtype)

    def limit(u):
        return jnp.clip(u, -lim, lim)

    def control(state, cnt, age, m_k, rho_k):
        # θ_r(t) − n Δθ with both measured from the grid point m_k Δθ below θ_r(t_k).
        ref_minus_pulse = rho_k - (cnt - m_k).astype(dtype) * dth
        meas = Measurement(time_error_s=age - ref_minus_pulse / wr,
                           reference_minus_pulse_rad=ref_minus_pulse, pulse_age_s=age)
        return law.step(state, meas, limit if limited else None)

    def advance(state, kk, good, status, failed_at, x_n, n_n, cnt_n, age_n, ctrl_n, du_n, aux,
                cmd, ripple, timed=None):
        """The new state after update kk, for both steps: a failed update freezes the old
        one (docs: "a diverging scenario is data"), then the window statistics.

        ``timed``: the timed step's (new timing state, in_window, produce): its in_window
        is computed before (the delay statistics need it) and a skipped update's command
        is not counted as saturated. None on the plain step, whose operations (and so its
        program and numbers) are exactly those it had before this helper.
        Returns (new state, (x, n, cnt, age, du, est, e, u)) for the trace."""
        keep = lambda new, old: freeze(good, new, old)  # noqa: E731
        du_prev = keep(state.du, state.du_prev)
        x = keep(x_n, state.x)
        n, cnt, age = keep(n_n, state.n), keep(cnt_n, state.cnt), keep(age_n, state.age)
        ctrl, du = keep(ctrl_n, state.control), keep(du_n, state.du)
        est = keep(tuple(aux[k] for k in _ESTIMATES if k in aux), state.estimate)
        extra = {}
        if timed is not None:
            tm_n, in_window, produce = timed
            extra["timed"] = keep(tm_n, state.timed)
        e = x[0]
        if timed is None:
            in_window = good & (kk > settle)
        u = uff + du
        saturated = (cmd.u_applied_V != cmd.u_command_V) if limited else False
        if timed is not None and limited:
            saturated = produce & saturated
        stats = state.stats.update(good, in_window, e, u, saturated)
        obs_max = state.observer_error_max
        if est:
            obs_max = (jnp.where(in_window, jnp.maximum(obs_max[0], jnp.abs(est[0] - e)),
                                 obs_max[0]),)
        rip_max = jnp.where(in_window, jnp.maximum(state.ripple_max, ripple), state.ripple_max)
        n_settle = jnp.where(good & (kk == settle), cnt, state.n_settle)
        new = TimeDrivenState(x=x, n=n, cnt=cnt, age=age, control=ctrl, du=du, du_prev=du_prev,
                              estimate=est, status=status, failed_at=failed_at, sample=kk,
                              stats=stats, observer_error_max=obs_max, n_settle=n_settle,
                              ripple_max=rip_max, **extra)
        return new, (x, n, cnt, age, du, est, e, u)

    def step(state: TimeDrivenState, xk):
        m_k, rho_k, _, _ = xk
        kk = state.sample + 1
        x, du = state.x, state.du
        x_n, n_n, cnt_n, got, tau_p, w_min, ripple = sample_interval(
            x, state.du_prev, du, state.n, state.cnt, xk)
        age_n = jnp.where(got, T_ - tau_p, state.age + T_)
        cmd, ctrl_n, aux = control(state.control, cnt_n, age_n, m_k, rho_k + wr * T_)
        du_n = cmd.du_applied_V
        finite = jnp.all(jnp.isfinite(jnp.stack(
            [*x_n, *jax.tree.leaves(ctrl_n), du_n, age_n])))
        # A runaway is over-speed, checked at the update (the sample), as the event-driven
        # loop checks at the pulse. Without it, a runaway braked back later by the PD was
        # reported as the stall it ended in, or as ok.
        good, status = check_update(state.status, finite, w_min > thr, wr + x_n[1] <= thr_hi)
        failed_at = jnp.where((state.status == Status.OK) & ~good, kk, state.failed_at)
        new, (x, n, cnt, age, du, est, e, u) = advance(
            state, kk, good, status, failed_at, x_n, n_n, cnt_n, age_n, ctrl_n, du_n, aux, cmd,
            ripple)
        out = None
        if trace:
            out = (e, x[1], u, cmd.u_command_V, current(x, du), est, cnt, age, got & good, n)
        return new, out

    def release(tm, du_n, C, t_abs, hits):
        """Update j released at t_j = t_abs with execution time C (docs/timing.md §2–§4):
        whether it runs, its finish and output instant, overrun/skip/late; and the outputs
        in flight moved to the next sample (relative to t_j)."""
        du_end, hit0, hit1 = hits
        pa, pdu, pv = tm.pend_a, tm.pend_du, tm.pend_valid
        # Drop the outputs that switched in this sample (oldest first), shift the rest.
        v0 = jnp.where(hit0, pv[1] & ~hit1, pv[0])
        a0 = jnp.where(hit0, pa[1], pa[0]) - Tt
        d0 = jnp.where(hit0, pdu[1], pdu[0])
        v1 = pv[1] & ~hit0
        a1, d1 = pa[1] - Tt, pdu[1]
        f_prev, s_prev = tm.f_last - Tt, tm.s_last - Tt
        running = f_prev > 0
        zero_t = jnp.zeros((), dtype)
        if timing.overrun == "skip":
            run, start = ~running, zero_t
        elif timing.overrun == "abort":
            run, start = jnp.ones((), bool), zero_t  # the running job was killed at t_j
        else:  # queue: one pending bit; a release finding one running, one waiting is lost
            run = ~(s_prev > 0)
            start = jnp.where(running, f_prev, zero_t)
        if timing.interference is not None:
            fin = timing.interference.finish_s(t_abs + start, C).astype(dtype) - t_abs
        else:
            fin = start + C
        over = run & (fin > Tt)
        aborted = over if timing.overrun == "abort" else jnp.zeros((), bool)
        produce = run & ~aborted
        if timing.policy == "fixed":
            D = f(timing.fixed_delay_s)
            a_new = jnp.maximum(D, fin)
            late = produce & (fin > D)
        else:
            a_new = fin
            late = jnp.zeros((), bool)
        put0 = produce & ~v0
        put1 = produce & v0  # a third output in flight (not reachable, docs/timing.md §4) replaces the newer
        pend_a = jnp.stack([jnp.where(put0, a_new, a0), jnp.where(put1, a_new, a1)])
        pend_du = jnp.stack([jnp.where(put0, du_n, d0), jnp.where(put1, du_n, d1)])
        pend_valid = jnp.stack([v0 | put0, v1 | put1])
        f_last = jnp.where(run, jnp.where(aborted, Tt, fin), f_prev)
        s_last = jnp.where(run, start, s_prev)
        i32 = lambda b: b.astype(jnp.int32)  # noqa: E731
        tm = tm._replace(du_app=du_end, pend_a=pend_a, pend_du=pend_du, pend_valid=pend_valid,
                         f_last=f_last, s_last=s_last, overruns=tm.overruns + i32(over),
                         skipped=tm.skipped + i32(~produce), late=tm.late + i32(late))
        return tm, produce, over, jnp.where(produce, a_new, zero_t)

    def step_timed(state: TimeDrivenState, xk):
        """:func:`step` of the timed loop (module docstring, "Timing")."""
        m_k, rho_k, _, _, ref_k, t_abs, C = xk
        kk = state.sample + 1
        x, tm = state.x, state.timed
        ev0 = ()
        if events:
            win = draw_window(state.n) if faults is not None else ()
            ev0 = (tm.events._replace(last=-state.age), win)
        pend = None
        if timing is not None:
            pend = (tm.pend_a, tm.pend_du, tm.pend_valid, tm.du_app)
        x_n, n_n, cnt_n, got, tau_c, w_min, ripple, ev_n, hits = sample_interval(
            x, state.du_prev, state.du, state.n, state.cnt, xk, ev0, Tt, pend)
        ev_n = ev_n[0] if events else tm.events
        # The stamps and the age are on the controller clock; a wrapped timer's lost wraps
        # make the software's pulse time older than it is.
        age_n = jnp.where(got, T_ - tau_c, state.age + T_)
        age_meas = age_n + ev_n.loss if wrapping else age_n
        cmd, ctrl_n, aux = control(state.control, cnt_n, age_meas, m_k, ref_k)
        du_n = cmd.du_applied_V
        tm_n = tm._replace(events=ev_n)
        if timing is not None:
            tm_n, produce, over, delay_k = release(tm_n, du_n, C, t_abs, hits)
            # skip/abort/lost: no law step (the law's state stays), no output.
            ctrl_n = jax.tree.map(lambda a, b: jnp.where(produce, a, b), ctrl_n, state.control)
            du_n = jnp.where(produce, du_n, state.du)
        else:
            produce, over, delay_k = jnp.ones((), bool), jnp.zeros((), bool), jnp.zeros((), dtype)
        finite = jnp.all(jnp.isfinite(jnp.stack(
            [*x_n, *jax.tree.leaves(ctrl_n), du_n, age_n])))
        good, status = check_update(state.status, finite, w_min > thr, wr + x_n[1] <= thr_hi)
        failed_at = jnp.where((state.status == Status.OK) & ~good, kk, state.failed_at)
        in_window = good & (kk > settle)
        with_output = in_window & produce
        tm_n = tm_n._replace(
            delay_sum=tm.delay_sum + jnp.where(with_output, delay_k, 0.0),
            delay_max=jnp.where(with_output, jnp.maximum(tm.delay_max, delay_k), tm.delay_max),
            n_delay=tm.n_delay + with_output.astype(jnp.int32))
        new, (x, n, cnt, age, du, est, e, u) = advance(
            state, kk, good, status, failed_at, x_n, n_n, cnt_n, age_n, ctrl_n, du_n, aux, cmd,
            ripple, timed=(tm_n, in_window, produce))
        tm = new.timed
        out = None
        if trace:
            # the encoder reading as the software sees it: its age includes lost wraps
            age_seen = age + tm.events.loss if wrapping else age
            out = (e, x[1], u, cmd.u_command_V, current(x, du), est, cnt, age_seen, got & good,
                   n, jnp.where(good & produce, delay_k, jnp.nan), good & over)
        return new, out

    settle = settle_samples
    zero = jnp.zeros((), dtype)
    i0_ = jnp.zeros((), jnp.int32)
    # t_0 = 0: θ = 0 is pulse 0 (stamped at 0); an observer starts on the reference.
    cmd0, ctrl0, aux0 = control(law.init(), i0_, zero, i0_, zero)
    du0 = cmd0.du_applied_V
    dw0 = f(sc.plant.initial_speed_rad_s) - wr
    # The 3rd-order motor starts with the current the 2nd-order one has: (u_0 − k ω_0)/R.
    di0 = (du0 - k_t * dw0) / R if third_order else zero
    est0 = tuple(aux0[k] for k in _ESTIMATES if k in aux0)
    status0 = initial_status(sc, T_)
    state0 = TimeDrivenState(
        x=(zero, dw0, di0), n=i0_, cnt=i0_, age=zero, control=ctrl0, du=du0, du_prev=du0,
        estimate=est0, status=status0,
        failed_at=jnp.where(status0 == Status.OK, -1, 0).astype(jnp.int32), sample=i0_,
        stats=WindowStats.start(uff + du0, dtype),
        observer_error_max=(zero,) if est0 else (), n_settle=i0_, ripple_max=zero)
    if timed:
        z_i = jnp.zeros((), jnp.int32)
        ev_init = _Events(last=zero, loss=zero, spurious_done=jnp.zeros((), bool), missed=z_i,
                          spurious=z_i, rejected=z_i, corrected=z_i)
        state0 = state0._replace(timed=_Timed(
            du_app=du0, pend_a=jnp.zeros((2,), dtype), pend_du=jnp.zeros((2,), dtype),
            pend_valid=jnp.zeros((2,), bool), f_last=zero, s_last=zero, overruns=z_i,
            skipped=z_i, late=z_i, delay_sum=zero, delay_max=zero, n_delay=z_i,
            events=ev_init))
    final, ys = jax.lax.scan(step_timed if timed else step, state0, xs)

    stats = final.stats
    count = stats.count
    cnt_f = count.astype(dtype)
    mean, deviation = stats.mean_and_deviation()
    has = count > 0
    T_rate = Tt if timed else T_  # true seconds per sample
    extra = {}
    if timed:
        tm, ev = final.timed, final.timed.events
        if timing is not None:
            n_out = jnp.maximum(tm.n_delay, 1).astype(dtype)
            extra.update(overruns=tm.overruns, skipped_updates=tm.skipped,
                         late_outputs=tm.late,  # 0 under asap: no fixed instant to miss
                         mean_delay_s=jnp.where(tm.n_delay > 0, tm.delay_sum / n_out, zero),
                         max_delay_s=tm.delay_max)
        if faults is not None:
            extra.update(spurious_pulses=ev.spurious, rejected_pulses=ev.rejected,
                         corrected_pulses=ev.corrected)
    summary = Summary(
        deviation_rad=deviation,
        mean_position_error_rad=mean,
        update_rate_Hz=jnp.where(has, 1.0 / T_rate, zero),
        status=final.status,
        failed_at_update=final.failed_at,
        n_window_updates=count,
        u_min_V=stats.u_min,
        u_max_V=stats.u_max,
        saturated_fraction=stats.saturated_fraction(),
        pulse_rate_Hz=jnp.where(has, (final.cnt - final.n_settle).astype(dtype)
                                / (jnp.maximum(cnt_f, 1.0) * T_rate), zero),
        max_observer_error_rad=final.observer_error_max[0] if est0 else None,
        current_ripple_A=final.ripple_max,
        missed_pulses=final.timed.events.missed if events else final.n - final.cnt,
        **extra,
    )
    tr = None
    if trace:
        es, dws, us, ucs, cur, ests, ns, ages, news = ys[:9]
        samples = jnp.arange(1, n_samples + 1, dtype=jnp.int32)
        t = samples.astype(dtype) * T_rate
        trace_extra = {}
        if timing is not None:
            trace_extra = dict(delay_s=ys[10], overrun=ys[11])
        tr = Trace(
            update=samples,
            t_s=t,
            position_error_rad=es,
            omega_rad_s=wr + dws,
            u_V=us,
            estimated_position_error_rad=ests[0] if est0 else None,
            estimated_omega_rad_s=wr + ests[1] if est0 else None,
            pulse_count=ns,
            # The encoder reading is the software's (docs/timing.md §5): the stamp on the
            # controller clock, c(t_k) − age with c(t_k) = k T_s, while t_s is true time.
            last_pulse_time_s=samples.astype(dtype) * T_ - ages if timed else t - ages,
            new_pulse=news,
            u_command_V=ucs,
            current_A=cur,
            time_error_s=None,
            **trace_extra,
        )
    return Result(summary=summary, trace=tr, loop="time_driven")
