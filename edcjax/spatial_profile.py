"""The event-driven loop with a speed profile ω_r(θ) in the spatial domain (docs/startup.md §2).

:func:`event_driven_profile` is the kernel of one scenario whose reference is a
:class:`~edcjax.profiles.SpeedProfile` (or whose controller is scheduled on the measured
speed, ``schedule_on="measured"``: a :class:`~edcjax.scenario.ConstantSpeed` is then taken
as ``SpeedProfile.constant``); :func:`edcjax.simulate` checks, vmaps and jits it, and the
start-up (:mod:`edcjax.startup`) calls it directly with a :class:`SpatialStart`, the state
handed over by the time-domain loop (docs/startup.md §4). It is a separate scan, written
for clarity: the 0.4 paths of :mod:`edcjax.spatial` (a constant reference) are not touched.

**State** (docs/modelling.md §2, docs/startup.md §2). The carry holds δt = t − t_r(θ) and
Δω = ω − ω_r(θ) at the pulse, never absolute time or speed, and for the third-order plant
the current i. With ω = ω_r(θ) + Δω, eq. (3) with a profile reads

    dδt/dθ = 1/ω − 1/ω_r(θ) = −Δω / (ω ω_r(θ))
    dΔω/dθ = (k u / R − d(θ)) / (J ω) − (k²/R + B)/J − dω_r/dθ            (second order)
    dΔω/dθ = (k i − B ω − d(θ)) / (J ω) − dω_r/dθ,  di/dθ = (u − R i − k ω)/(L ω)   (third)

integrated between pulses by classical RK4 with S = ``loop.substeps`` sub-steps per pulse
distance, u held (zero-order hold). ω_r, dω_r/dθ and d(θ) (``disturbance.torque_Nm``) are
evaluated at the 2S + 1 stage angles of each pulse (sub-step starts, midpoints, ends). As
in :mod:`edcjax.spatial`, 1/ω is evaluated at max(ω, ½ · min_speed_fraction · ω_r(θ)) so
that no stage produces inf on the way to a stall.

**Controller** (eq. 6 with the acceleration term, eqs. 8–9). At pulse k, θ_k = θ_0 + kΔθ:

    u_ff,k = K_ff ω_r(θ_k) + K_a a_r(θ_k),   a_r = ω_r dω_r/dθ,   K_a = R J / k by default
    e_t = −δt_k (eq. 4);   u_k = u_ff,k + sign · H_k(ẑ) e_t

H_k is ``controller.law(OperatingPoint(ω_e,k, u_ff,k))``, realised again at every pulse at
the scheduling speed ω_e,k (the law's state carries over: it has the same shape at every
operating point). ``schedule_on="reference"``: ω_e,k = ω_r(θ_k). ``"measured"``:
ω_e,k = Δθ / T_k, T_k = t_m,k − t_m,k−1 from the pulse stamps (docs/startup.md §4
``"period"``), formed without absolute times as
T_k = (t_r(θ_k) − t_r(θ_(k−1))) + (δt_m,k − δt_m,k−1) with the profile's exact
``time_advance_s``. Choice (the spec does not say): at pulse 0 of a run without a
:class:`SpatialStart` no interval has been measured, so the law there is realised at the
reference speed ω_r(θ_0), and the "last interval" is Δθ/ω_r(θ_0); a stamp interval of zero
(a timer coarser than the pulse period) keeps the previous interval. The measurement's
``reference_minus_pulse_rad`` is θ_r(t_k) − θ_k = ``angle_advance_rad(θ_k, δt_m,k)``
(exact; ≈ ω_r(θ_k) δt).

**Effects.** The supply limit (``actuator.voltage_limit_V``, applied by the law), the
armature inductance (third order), the timer resolution (the pulse is stamped
t_m = res · round(t / res) with t = t_r(θ_k) + δt_k, t_r anchored at the run's start), and
the computational delay ``actuator.delay_s`` = τ: the u computed at pulse k−1 acts from
t_(k−1) + τ, so each interval is a time-domain RK4 segment of duration τ with the previous
u (angle φ covered, δt advanced by τ − (t_r(θ_(k−1) + φ) − t_r(θ_(k−1))), Δω re-referred to
ω_r(θ_(k−1) + φ)) followed by the spatial rest [θ_(k−1) + φ, θ_k] with the new u, as
:mod:`edcjax.spatial`'s ``delayed_interval`` does with a constant reference. Not modelled
with a profile (refused by :func:`edcjax.simulation.check_scenario`): update timing, pulse
faults, clock drift, timer wrap (issue 20), encoder slot errors.

**Output.** The summary is the one of :mod:`edcjax.spatial` (the same fields), the
position error the true e_θ,k = θ_r(t_k) − θ_k (eq. 5) = ``angle_advance_rad(θ_k, δt_k)``;
the trace has ``t_s`` = t_r(θ_k) + δt_k, ``reference_speed_rad_s`` = ω_r(θ_k),
``omega_rad_s`` = ω_r(θ_k) + Δω_k, ``current_A`` (the third-order plant's i at t_k), and,
for a run from a :class:`SpatialStart`, ``phase`` = 2 (the start-up's spatial phase) and
rows numbered k_0 + 1, … . The update rate is (count − 1) / (t_last − t_first) over the
window, with t_last − t_first = time_advance_s(θ_first, θ_last) + δt_last − δt_first.

**Failure as data.** A pulse with ω ≤ min_speed_fraction · ω_r(θ_k) (``STALLED``),
ω > max_speed_fraction · ω_r(θ_k) (``OVERSPEED``) or a non-finite state fails the
scenario: its state is frozen at the last good pulse, the status and the failing pulse are
recorded, the rest of a batch runs on (:mod:`edcjax.loop_state`).

**Differentiation.** The scan body is ``jax.checkpoint``-ed (rematerialised pulse by pulse
under ``jax.grad``), forward and reverse mode work; ``adjoint="discrete"`` (the
hand-written adjoint of the constant-speed path) is not available here and falls back to
JAX's reverse mode (the same values).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .adjoint import SUBSTEP_UNROLL
from .controllers import Measurement, OperatingPoint
from .loop_state import WindowStats, check_update, freeze, initial_status
from .loops import EventDriven
from .result import Result, Summary, Trace
from .scenario import ConstantSpeed, Scenario
from .status import Status

__all__ = ["SpatialStart", "ProfileState", "event_driven_profile", "as_profile",
           "uses_profile_loop"]


def uses_profile_loop(sc: Scenario) -> bool:
    """Whether :func:`edcjax.simulate` routes an event-driven scenario here: its reference
    is a speed profile, or its controller is scheduled on the measured speed."""
    return (not isinstance(sc.reference, ConstantSpeed)
            or getattr(sc.controller, "schedule_on", "reference") == "measured")


def as_profile(reference):
    """The reference as a :class:`~edcjax.profiles.SpeedProfile` (a
    :class:`~edcjax.scenario.ConstantSpeed` becomes ``SpeedProfile.constant``)."""
    if isinstance(reference, ConstantSpeed):
        from .profiles import SpeedProfile
        return SpeedProfile.constant(reference.speed_rad_s)
    return reference


class SpatialStart(eqx.Module):
    """The state the spatial loop starts from (the hand-over of docs/startup.md §4).

    Every field is a leaf (a batch of start-ups hands over at different pulses), so a
    batch of starts is vmapped with its scenarios.

    Attributes:
        pulse_index: k_0, the pulse at which the loop starts (int32); rows are numbered
            k_0 + 1, … .
        theta_rad: the true angle of that pulse; pulse k_0 + j is at theta_rad + j Δθ.
        time_s: t_(k_0), its (true) time.
        dt_s: δt = t_(k_0) − t_r(theta_rad).
        dw_rad_s: Δω = ω − ω_r(theta_rad).
        current: (i,) for the third-order plant, else ().
        control: the controller law's state after the update at pulse k_0.
        u_V: the voltage acting just after the update at pulse k_0 (without a delay: that
            update's output; with ``actuator.delay_s``: the previous output, which acts
            until t_(k_0) + τ).
        u_next_V: with a delay, the output computed at pulse k_0 (acting from t_(k_0) + τ);
            ``None``: the same as ``u_V`` (choice: §4 lists one "acting u"; a delay needs
            both).
        last_interval_s: T_(k_0) = t_(k_0) − t_(k_0 − 1) (stamps), for
            ``schedule_on="measured"``.
        reference: the anchored profile: t_r(θ) = time_s − dt_s + time_advance_s(theta_rad, θ);
            evaluated at the true angles (a ``SpeedProfile``).
    """

    pulse_index: Any
    theta_rad: Any
    time_s: Any
    dt_s: Any
    dw_rad_s: Any
    current: tuple
    control: Any
    u_V: Any
    last_interval_s: Any
    reference: Any
    u_next_V: Any = None


class ProfileState(NamedTuple):
    """The carry of the profile scan (one pulse to the next).

    Attributes:
        dt, dw: δt = t − t_r(θ_k) and Δω = ω − ω_r(θ_k) at the pulse.
        current: (i,) for the third-order plant, else ().
        control: the controller law's state.
        u: the voltage computed at this pulse (acting from it, or from t_k + τ).
        u_prev: (the previous pulse's u, acting until t_k + τ,) with a delay; else ().
        dt_seen: δt of the pulse's (quantised) stamp, t_m − t_r(θ_k).
        tr: (t_r(θ_k),) with a timer resolution (the stamp needs absolute time): the run's
            anchor plus the per-pulse advances, summed (no long integral per pulse); else ().
        interval: T_k, the last stamp interval (the measured schedule's Δθ / T_k).
        status, failed_at: :class:`~edcjax.status.Status` and the pulse it failed at (-1).
        j: pulses since the start.
        j_good: the last good pulse (since the start): where a failed scenario's state is
            frozen.
        stats: :class:`~edcjax.loop_state.WindowStats`.
        dt_first, theta_first: δt and θ at the window's first pulse (the update rate).
        observer_error_max: (max |ê − e_θ|,) for controllers with an observer, else ().
    """

    dt: jnp.ndarray
    dw: jnp.ndarray
    current: tuple
    control: Any
    u: jnp.ndarray
    u_prev: tuple
    dt_seen: jnp.ndarray
    tr: tuple
    interval: jnp.ndarray
    status: jnp.ndarray
    failed_at: jnp.ndarray
    j: jnp.ndarray
    j_good: jnp.ndarray
    stats: WindowStats
    dt_first: jnp.ndarray
    theta_first: jnp.ndarray
    observer_error_max: tuple


def feedforward_gains(sc: Scenario, reference, dtype):
    """(K_ff, K_a) of eq. 6 with the acceleration term (docs/startup.md §1) as ``dtype``
    arrays: the controller's K_ff, or the plant's own k + BR/k for a controller swapped in
    with ``eqx.tree_at`` (K_ff None); the reference's K_a, or the plant's own R J / k (None,
    and for a :class:`~edcjax.scenario.ConstantSpeed`). This loop's and
    :mod:`edcjax.timedomain`'s."""
    m = sc.motor
    kff = sc.controller.feedforward_gain_V_s_per_rad
    if kff is None:
        kff = m.feedforward_gain_V_s_per_rad
    ka = getattr(reference, "acceleration_gain_V_s2_per_rad", None)
    if ka is None:
        ka = m.resistance_ohm * m.inertia_kgm2 / m.torque_constant_Nm_per_A
    return jnp.asarray(kff, dtype), jnp.asarray(ka, dtype)


def voltage_limit(sc: Scenario, dtype):
    """u ↦ clip(u, −U, U) for the supply's ``actuator.limit_V()`` U (as ``dtype``), or None
    without a limit. This loop's and :mod:`edcjax.timedomain`'s (:mod:`edcjax.spatial` keeps
    its own: the 0.4 path stays as it is)."""
    lim_V = sc.actuator.limit_V()
    if lim_V is None:
        return None
    lim = jnp.asarray(lim_V, dtype)

    def limit(u):
        return jnp.clip(u, -lim, lim)

    return limit


def window_update(stats: WindowStats, observer_error_max: tuple, good, in_window, e_theta, u,
                  cmd, limited: bool, aux):
    """One update's share of the window's statistics (this loop's and
    :mod:`edcjax.timedomain`'s): :meth:`WindowStats.update` with e_θ (eq. 5), the applied u
    and whether the limit cut it (``limited``: a supply limit exists), and the observer's
    max |ê_θ − e_θ| in the window (``observer_error_max`` (max,) with an observer, else ()).
    Returns (stats, observer_error_max)."""
    saturated = (cmd.u_applied_V != cmd.u_command_V) if limited else False
    stats = stats.update(good, in_window, e_theta, u, saturated)
    obs = observer_error_max
    if obs:
        eh = aux["estimated_position_error_rad"]
        obs = (jnp.where(in_window, jnp.maximum(obs[0], jnp.abs(eh - e_theta)), obs[0]),)
    return stats, obs


def window_summary(stats: WindowStats, span_s, status, failed_at,
                   observer_error_max: tuple = ()) -> Summary:
    """The :class:`~edcjax.result.Summary` of a window of pulse updates (this loop's and
    :mod:`edcjax.timedomain`'s): mean and deviation of e_θ (eq. 5) over the window, the
    average update rate (count − 1)/``span_s`` over its count − 1 pulse intervals (0 with
    fewer than two updates, or with ``span_s=None``: no rate), the voltages, the saturated
    fraction; ``observer_error_max``: (max |ê_θ − e_θ|,) with an observer, else ()."""
    count = stats.count
    dtype = stats.total.dtype
    zero = jnp.zeros((), dtype)
    mean, deviation = stats.mean_and_deviation()
    rate = zero
    if span_s is not None:
        rate = jnp.where(count > 1, (count - 1).astype(dtype) / jnp.where(count > 1, span_s, 1.0),
                         zero)
    return Summary(
        deviation_rad=deviation, mean_position_error_rad=mean, update_rate_Hz=rate,
        status=status, failed_at_update=failed_at, n_window_updates=count,
        u_min_V=stats.u_min, u_max_V=stats.u_max, saturated_fraction=stats.saturated_fraction(),
        max_observer_error_rad=observer_error_max[0] if observer_error_max else None)


def _cast(tree, dtype):
    def cast(x):
        if x is None:
            return None
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return jax.tree.map(cast, tree)


def event_driven_profile(sc: Scenario, loop: EventDriven, n_pulses: int, settle_pulses: int,
                         trace: bool, adjoint: str = "checkpoint",
                         start: SpatialStart | None = None, final_state: bool = False):
    """The event-driven loop of one scenario with a speed profile (module docstring).

    Args:
        sc: the scenario (one; :func:`edcjax.simulate` vmaps a batch).
        loop: :class:`~edcjax.loops.EventDriven` (substeps, speed fractions).
        n_pulses: pulses to run (rows of the trace).
        settle_pulses: the first pulses of the run that stay out of the summary.
        trace: keep the per-pulse trace.
        adjoint: accepted for the signature of :func:`edcjax.spatial.event_driven`; this
            path always differentiates with JAX's reverse (or forward) mode.
        start: a :class:`SpatialStart` (the hand-over); ``None``: pulse 0 at θ = 0, t = 0,
            ω = ``plant.initial_speed_rad_s``, the law stepped once with e_t = 0.
        final_state: also return the :class:`SpatialStart` at the last pulse (continuing
            from it with ``start=`` gives the same run as one longer run, to rounding).

    Returns:
        :class:`~edcjax.result.Result` (``loop="event_driven"``), or (Result, SpatialStart)
        with ``final_state``.
    """
    del adjoint  # docstring: one differentiation path here
    S = loop.substeps
    min_frac, max_frac = loop.min_speed_fraction, loop.max_speed_fraction
    dtype = jnp.result_type(sc.plant.initial_speed_rad_s)
    ref = _cast(as_profile(sc.reference) if start is None else start.reference, dtype)
    dth = 2.0 * math.pi / sc.ppr
    dth_ = jnp.asarray(dth, dtype)
    m = sc.motor
    J = m.inertia_kgm2
    inv_J = 1.0 / J
    dist = sc.disturbance
    c_damp = (m.total_damping_Nms_per_rad / J).astype(dtype)
    c_volt = (m.voltage_to_torque_Nm_per_V / J).astype(dtype)
    k_t = jnp.asarray(m.torque_constant_Nm_per_A, dtype)
    R_ = jnp.asarray(m.resistance_ohm, dtype)
    kff, ka = feedforward_gains(sc, ref, dtype)
    measured = getattr(sc.controller, "schedule_on", "reference") == "measured"
    has_L = sc.plant.inductance_H is not None
    if has_L:
        inv_L = 1.0 / jnp.asarray(sc.plant.inductance_H, dtype)
        c_cur = (m.torque_constant_Nm_per_A / J).astype(dtype)
        c_visc = (m.damping_Nms_per_rad / J).astype(dtype)
    delay = None if sc.actuator.delay_s is None else jnp.asarray(sc.actuator.delay_s, dtype)
    res = sc.encoder.timer_resolution_s
    res = None if res is None else jnp.asarray(res, dtype)
    limit = voltage_limit(sc, dtype)
    zero = jnp.zeros((), dtype)

    speed_v = jax.vmap(ref.speed_at)
    dspeed_v = jax.vmap(ref.dspeed_dtheta_at)

    def feedforward(theta):
        """u_ff = K_ff ω_r(θ) + K_a a_r(θ) (eq. 6 with the acceleration term, §1)."""
        return kff * ref.speed_at(theta) + ka * ref.acceleration_at(theta)

    # --- the interval integrators --------------------------------------------------------
    def rhs(w, cur, u, wr, dwr, d):
        """(dδt/dθ, dΔω/dθ, (di/dθ,)) at one stage (module docstring); d = d(θ)/J."""
        omega = wr + w
        inv = 1.0 / jnp.maximum(omega, 0.5 * min_frac * wr)
        ddt = -w * inv / wr
        if has_L:
            i = cur[0]
            return (ddt, inv * (c_cur * i - c_visc * omega - d) - dwr,
                    (inv * inv_L * (u - R_ * i - k_t * omega),))
        return ddt, inv * (c_volt * u - d) - c_damp - dwr, ()

    def substep(y, u, hs, vals):
        """One classical RK4 sub-step of size hs in θ; vals = (ω_r, dω_r/dθ, d/J), each a
        triple at the sub-step's start, midpoint and end."""
        (wr0, wrm, wr1), (dw0, dwm, dw1), (d0, dm, d1) = vals
        dt, w, cur = y

        def ax(y, k, c):
            return (y[0] + c * k[0], y[1] + c * k[1], tuple(a + c * b for a, b in zip(y[2], k[2])))
        k1 = rhs(w, cur, u, wr0, dw0, d0)
        y2 = ax(y, k1, 0.5 * hs)
        k2 = rhs(y2[1], y2[2], u, wrm, dwm, dm)
        y3 = ax(y, k2, 0.5 * hs)
        k3 = rhs(y3[1], y3[2], u, wrm, dwm, dm)
        y4 = ax(y, k3, hs)
        k4 = rhs(y4[1], y4[2], u, wr1, dw1, d1)
        c = hs / 6.0
        return (dt + c * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
                w + c * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
                tuple(a + c * (p + 2.0 * (q + r) + s)
                      for a, p, q, r, s in zip(cur, k1[2], k2[2], k3[2], k4[2])))

    # The profile's ramp ends are kinks of ω_r (dω_r/dθ jumps on a trapezoid; d²ω_r/dθ²
    # on an S-curve): RK4 across one loses its order (measured: a trapezoid 300 → 388 rad/s
    # over 200 rad, S = 16, left 0.02 rad/s in Δω and 1.7e-3 rad in e_θ behind the scipy
    # reference). So the sub-step grid of an interval puts the first ramp end inside it on
    # a sub-step boundary (S ≥ 2), and the stages at the ends of a sub-step evaluate ω_r and
    # dω_r/dθ a few ulps inside it, so that a kink on a boundary is seen from the side the
    # sub-step integrates. An interval with two ramp ends inside it (a ramp or hold shorter
    # than a pulse distance) resolves the first only (first order at the second).
    n_ramps = int(jnp.shape(ref.ramp_start_rad)[-1])
    if n_ramps and S >= 2:
        a_r = jnp.asarray(ref.ramp_start_rad, dtype)
        kinks = jnp.concatenate([a_r, a_r + jnp.asarray(ref.ramp_length_rad, dtype)])
    else:
        kinks = None
    eps = jnp.finfo(dtype).eps
    s_idx = jnp.arange(S, dtype=dtype)

    def grid(theta0, length):
        """(starts, sizes) of the S sub-steps of [θ0, θ0 + length] (the comment above)."""
        h = length / S
        starts, sizes = theta0 + s_idx * h, jnp.full((S,), h, dtype)
        if kinks is None:
            return starts, sizes
        theta1 = theta0 + length
        inside = (kinks > theta0) & (kinks < theta1)
        c = jnp.min(jnp.where(inside, kinks, theta1))
        has = jnp.any(inside)
        frac = jnp.where(has, (c - theta0) / jnp.where(length > 0, length, 1.0), 0.5)
        js = jnp.clip(jnp.round(S * frac), 1, S - 1)  # sub-steps before the kink
        h1, h2 = (c - theta0) / js, (theta1 - c) / (S - js)
        before = s_idx < js
        starts_k = jnp.where(before, theta0 + s_idx * h1, c + (s_idx - js) * h2)
        sizes_k = jnp.where(before, h1, h2)
        return jnp.where(has, starts_k, starts), jnp.where(has, sizes_k, sizes)

    def spatial_interval(dt, dw, cur, u, theta0, length):
        """[θ0, θ0 + length] in the spatial domain with u held: S RK4 sub-steps; ω_r,
        dω_r/dθ and d(θ) at the stage angles. Returns (δt, Δω, cur)."""
        starts, sizes = grid(theta0, length)
        ends = starts + sizes
        nudge = 4.0 * eps * (jnp.abs(starts) + jnp.abs(ends) + 1.0)
        ang = jnp.concatenate([starts, starts + 0.5 * sizes, ends])
        prof_ang = jnp.concatenate([starts + nudge, starts + 0.5 * sizes, ends - nudge])
        wr = speed_v(prof_ang).reshape(3, S)
        dwr = dspeed_v(prof_ang).reshape(3, S)
        d = (dist.torque_Nm(ang) * inv_J).astype(dtype).reshape(3, S)
        y = (dt, dw, cur)
        if S <= SUBSTEP_UNROLL:
            for s_ in range(S):
                vals = tuple(tuple(a[i, s_] for i in range(3)) for a in (wr, dwr, d))
                y = substep(y, u, sizes[s_], vals)
        else:  # the program does not grow with S (edcjax.adjoint: compile time)
            def body(y, v):
                hs, wr_s, dwr_s, d_s = v
                return substep(y, u, hs, (tuple(wr_s), tuple(dwr_s), tuple(d_s))), None
            y, _ = jax.lax.scan(body, y, (sizes, wr.T, dwr.T, d.T))
        return y

    def time_segment(dt, w, cur, u, duration, theta0):
        """S RK4 sub-steps in *time* of ``duration``/S with u held, from θ0 (the part of an
        interval whose end is a known time: the output of a delayed update). Eq. (1) with
        ω = ω_b + w, ω_b = ω_r(θ0) held (a constant offset: w stays small), and
        dδt/dt = 1 − ω/ω_r(θ0 + φ) (δt = t − t_r(θ), relative: no large times). d and ω_r
        at the state's angle. Returns (φ, δt, w, cur) at the end."""
        wb = ref.speed_at(theta0)
        tau = duration / S

        def f(phi, dt, w, cur):
            omega = wb + w
            d = dist.torque_Nm(theta0 + phi) * inv_J
            ddt = 1.0 - omega / ref.speed_at(theta0 + phi)
            if has_L:
                i = cur[0]
                return (omega, ddt, c_cur * i - c_visc * omega - d,
                        (inv_L * (u - R_ * i - k_t * omega),))
            return omega, ddt, c_volt * u - c_damp * omega - d, ()

        def sub(carry):
            y = carry

            def ax(k, c):
                return (y[0] + c * k[0], y[1] + c * k[1], y[2] + c * k[2],
                        tuple(a + c * b for a, b in zip(y[3], k[3])))
            k1 = f(*y)
            k2 = f(*ax(k1, 0.5 * tau))
            k3 = f(*ax(k2, 0.5 * tau))
            k4 = f(*ax(k3, tau))
            c = tau / 6.0
            return tuple(y[i] + c * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]) for i in range(3)) + (
                tuple(a + c * (p + 2.0 * (q + r) + s)
                      for a, p, q, r, s in zip(y[3], k1[3], k2[3], k3[3], k4[3])),)
        return jax.lax.fori_loop(0, S, lambda _, c: sub(c), (zero, dt, w, cur))

    def interval(dt, dw, cur, u_old, u_new, theta0):
        """One pulse interval [θ0, θ0 + Δθ]; with a delay the split step (docstring)."""
        if delay is None:
            return spatial_interval(dt, dw, cur, u_new, theta0, dth_)
        wb = ref.speed_at(theta0)
        phi, dt, w, cur = time_segment(dt, dw, cur, u_old, delay, theta0)
        # The pulse must not come before the delay is over (checked: τ < the shortest
        # pulse period); clamp so that an over-speeding scenario stays finite.
        phi = jnp.clip(phi, 0.0, dth_)
        dw = w + (wb - ref.speed_at(theta0 + phi))
        return spatial_interval(dt, dw, cur, u_new, theta0 + phi, dth_ - phi)

    # --- the start -----------------------------------------------------------------------
    if start is None:
        k0 = jnp.asarray(0, jnp.int32)
        theta_start = zero
        t_anchor = zero  # t_r(θ_start): t_r(θ) = t_anchor + time_advance_s(θ_start, θ)
    else:
        if len(start.current) != (1 if sc.plant.inductance_H is not None else 0):
            raise ValueError("SpatialStart.current must be (i,) for the third-order plant "
                             "(plant.inductance_H) and () for the second-order one")
        start = _cast(start, dtype)
        k0 = jnp.asarray(start.pulse_index, jnp.int32)
        theta_start = jnp.asarray(start.theta_rad, dtype)
        t_anchor = jnp.asarray(start.time_s, dtype) - jnp.asarray(start.dt_s, dtype)

    def t_ref(theta):
        """t_r(θ) of the run (anchored at its start); a long span: 16 Gauss–Legendre panels
        per S-curve ramp (what ``SpeedProfile.time_at`` uses)."""
        return t_anchor + ref.time_advance_s(theta_start, theta, panels=16)

    def stamp(tr, dt):
        """δt of the timer's stamp t_m = res · round(t / res), t = t_r(θ) + δt, given
        ``tr`` = (t_r(θ),) (res = 0: exact; eq. 4's t_m)."""
        if res is None:
            return dt
        t_m = res * jnp.round((tr[0] + dt) / jnp.where(res > 0, res, 1.0))
        return jnp.where(res > 0, t_m - tr[0], dt)

    def control(theta, dt_seen, interval_s, ctrl):
        """The update at a pulse at θ: the law realised at (ω_e, u_ff) and stepped."""
        wr = ref.speed_at(theta)
        w_e = dth_ / interval_s if measured else wr
        law = sc.controller.law(OperatingPoint(speed_rad_s=w_e, feedforward_V=feedforward(theta)),
                                dtype)
        meas = Measurement(time_error_s=-dt_seen,
                           reference_minus_pulse_rad=ref.angle_advance_rad(theta, dt_seen),
                           pulse_age_s=zero)
        return law.step(ctrl, meas, limit)

    wr_start = ref.speed_at(theta_start)
    if start is None:
        dt0 = zero
        dw0 = (sc.plant.initial_speed_rad_s - wr_start).astype(dtype)
        interval0 = dth_ / wr_start
        law0 = sc.controller.law(OperatingPoint(speed_rad_s=wr_start,
                                                feedforward_V=feedforward(theta_start)), dtype)
        cmd0, ctrl0, aux0 = control(theta_start, dt0, interval0, law0.init())
        u0 = cmd0.u_applied_V
        u_act0 = u0
        cur0 = ((u0 - k_t * (wr_start + dw0)) / R_,) if has_L else ()  # electrical steady state
    else:
        dt0, dw0 = jnp.asarray(start.dt_s, dtype), jnp.asarray(start.dw_rad_s, dtype)
        interval0 = jnp.asarray(start.last_interval_s, dtype)
        ctrl0 = start.control
        u_act0 = jnp.asarray(start.u_V, dtype)
        u0 = u_act0 if start.u_next_V is None else jnp.asarray(start.u_next_V, dtype)
        cur0 = tuple(jnp.asarray(c, dtype) for c in start.current) if has_L else ()
        # one law step to learn the aux keys (the observer's); its values are discarded
        _, _, aux0 = control(theta_start, dt0, interval0, ctrl0)
    has_observer = "estimated_position_error_rad" in aux0
    tr0 = (t_anchor,) if res is not None else ()
    dt_seen0 = stamp(tr0, dt0)

    w_max = jnp.max(ref.speeds_rad_s)
    status0 = initial_status(sc, dth_ / w_max)
    # The spatial form divides by ω_r: the loop needs ω_r > 0 from its first angle on. A
    # profile from standstill (the start-up's, ω_0 = 0 at θ = 0 only) is fine from a
    # SpatialStart at θ > 0; simulate refuses ω_0 = 0 on the host.
    status0 = jnp.where(wr_start > 0, status0, Status.INVALID).astype(jnp.int32)

    def step(state: ProfileState, _):
        j = state.j + 1
        theta0 = theta_start + (j - 1).astype(dtype) * dth_
        theta = theta_start + j.astype(dtype) * dth_
        u_old = state.u_prev[0] if delay is not None else state.u
        dt_n, dw_n, cur_n = interval(state.dt, state.dw, state.current, u_old, state.u, theta0)
        wr = ref.speed_at(theta)
        finite = jnp.isfinite(dt_n) & jnp.isfinite(dw_n)
        for c_ in cur_n:
            finite = finite & jnp.isfinite(c_)
        good, new_status = check_update(state.status, finite, wr + dw_n > min_frac * wr,
                                        wr + dw_n <= max_frac * wr)
        failed_at = jnp.where((state.status == Status.OK) & ~good, k0 + j, state.failed_at)
        if measured or res is not None:
            advance = ref.time_advance_s(theta0, theta)  # t_r(θ_k) − t_r(θ_(k−1)), exact
        tr = tuple(t + advance for t in state.tr)
        dt_seen = stamp(tr, dt_n)
        if measured:
            interval_s = advance + (dt_seen - state.dt_seen)
            interval_s = jnp.where(interval_s > 0, interval_s, state.interval)
        else:
            interval_s = state.interval
        cmd, ctrl_n, aux = control(theta, dt_seen, interval_s, state.control)
        u_prev = (state.u,) if delay is not None else ()
        dt, dw, cur, ctrl, u, u_prev, dt_seen, tr, interval_s = freeze(
            good, (dt_n, dw_n, cur_n, ctrl_n, cmd.u_applied_V, u_prev, dt_seen, tr, interval_s),
            (state.dt, state.dw, state.current, state.control, state.u, state.u_prev,
             state.dt_seen, state.tr, state.interval))
        j_good = jnp.where(good, j, state.j_good)
        theta_last = theta_start + j_good.astype(dtype) * dth_  # where the state is (frozen)
        e_theta = ref.angle_advance_rad(theta_last, dt)  # true e_θ = θ_r(t_k) − θ_k (eq. 5)
        in_window = good & (j > settle_pulses)
        first = in_window & (state.stats.count == 0)
        dt_first = jnp.where(first, dt, state.dt_first)
        theta_first = jnp.where(first, theta, state.theta_first)
        stats, obs = window_update(state.stats, state.observer_error_max, good, in_window,
                                   e_theta, u, cmd, limit is not None, aux)
        new = ProfileState(dt=dt, dw=dw, current=cur, control=ctrl, u=u, u_prev=u_prev,
                           dt_seen=dt_seen, tr=tr, interval=interval_s, status=new_status,
                           failed_at=failed_at, j=j, j_good=j_good, stats=stats, dt_first=dt_first,
                           theta_first=theta_first, observer_error_max=obs)
        out = None
        if trace:
            out = (dt, dw, u, cmd.u_command_V, e_theta, theta_last, cur,
                   aux.get("estimated_position_error_rad"), aux.get("estimated_speed_error_rad_s"))
        return new, out

    state0 = ProfileState(
        dt=dt0, dw=dw0, current=cur0, control=ctrl0, u=u0,
        u_prev=(u_act0,) if delay is not None else (),
        dt_seen=dt_seen0, tr=tr0, interval=interval0, status=status0,
        failed_at=jnp.where(status0 == Status.OK, -1, k0).astype(jnp.int32),
        j=jnp.asarray(0, jnp.int32), j_good=jnp.asarray(0, jnp.int32), stats=WindowStats.start(u_act0, dtype),
        dt_first=zero, theta_first=theta_start,
        observer_error_max=(zero,) if has_observer else ())
    # Rematerialise each pulse under jax.grad instead of storing every stage (as spatial.py).
    final, ys = jax.lax.scan(jax.checkpoint(step, prevent_cse=False), state0, None,
                             length=n_pulses)

    count = final.stats.count
    theta_lastw = final.theta_first + (count - 1).astype(dtype) * dth_
    span_s = (ref.time_advance_s(final.theta_first, theta_lastw, panels=16)
              + (final.dt - final.dt_first))
    summary = window_summary(final.stats, span_s, final.status, final.failed_at,
                             final.observer_error_max)
    tr = None
    if trace:
        dts, dws, us, ucs, ets, ths, curs, ehs, dwhs = ys
        rows = jnp.arange(1, n_pulses + 1, dtype=jnp.int32)
        theta = theta_start + rows.astype(dtype) * dth_
        wr_rows = speed_v(ths)
        tr = Trace(
            update=k0 + rows,
            t_s=jax.vmap(t_ref)(ths) + dts,
            position_error_rad=ets,
            omega_rad_s=wr_rows + dws,
            u_V=us,
            theta_rad=theta,
            time_error_s=-dts,
            u_command_V=ucs if limit is not None else None,
            estimated_position_error_rad=ehs if has_observer else None,
            estimated_omega_rad_s=wr_rows + dwhs if has_observer else None,
            current_A=curs[0] if has_L else None,
            reference_speed_rad_s=speed_v(theta),
            phase=None if start is None else jnp.full((n_pulses,), 2, jnp.int32),
        )
    result = Result(summary=summary, trace=tr, loop="event_driven")
    if not final_state:
        return result
    # the last good pulse (after a failure the state is frozen there)
    theta_end = theta_start + final.j_good.astype(dtype) * dth_
    end = SpatialStart(
        pulse_index=k0 + final.j_good, theta_rad=theta_end, time_s=t_ref(theta_end) + final.dt,
        dt_s=final.dt, dw_rad_s=final.dw, current=final.current, control=final.control,
        u_V=final.u_prev[0] if delay is not None else final.u, last_interval_s=final.interval,
        reference=ref, u_next_V=final.u if delay is not None else None)
    return result, end
