"""The time-driven loop of the industrial baseline: one ``jax.lax.scan`` over sample periods.

The baseline of the paper's section 4 samples at a fixed T_s (4 ms, 250 Hz) and reads a
12 PPR encoder whose pulses are counted and time-stamped asynchronously. Its controller
(:class:`~edcjax.observer.ObserverPD`) is an observer plus a PD. The loop is::

    for each sample k = 0 … n−1, with u_k held over [t_k, t_{k+1}) (zero-order hold):
        integrate eq. (1) over T_s (RK4, ``substeps`` sub-steps), d = d(θ) at the stages
        locate every encoder pulse θ = n Δθ crossed (Δθ = 2π/PPR) and time-stamp the last
        at t_{k+1}: observer update from (count, last stamp), then u_{k+1} (ObserverPD)

**State.** Like the spatial simulator (:mod:`edcjax.spatial`, DESIGN §2) the carry holds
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
quantised down to a multiple of ``timer_resolution_s`` (a free-running timer).

**Failure as data.** If ω falls below ``min_speed_fraction · ω_r`` at a sub-step end (stall
or reversal: the pulse counter assumes forward motion; ``STALLED``), rises above
``max_speed_fraction · ω_r`` at a sample (a runaway: ``OVERSPEED``, checked at every update
as the event-driven loop checks at every pulse) or a state turns non-finite, the
scenario gets a :class:`~edcjax.status.Status` code and its whole state is frozen at the
last good sample; the rest of a vmapped batch is untouched.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .disturbances import Disturbance
from .drive import PWMDrive
from .motor import MotorParams
from .observer import ObserverPD
from .scenario import Scenario
from .status import Status

__all__ = [
    "TimeDrivenResult",
    "TimeDrivenSummary",
    "TimeDrivenTrace",
    "baseline_from_spec",
    "baseline_scenario",
    "simulate_timedriven",
]

_NEWTON_ITERATIONS = 3
REALISATIONS = ("direct", "state_space")


class TimeDrivenTrace(eqx.Module):
    """Per-sample trace, arrays of shape (..., n_samples); row k is sample k = 1 … n.

    ``u_V`` is the voltage computed at t_k (after saturation) and held until t_{k+1}
    (from t_k + τ with a computational delay). The estimates are the
    observer's corrected values at t_k (the ones the PD used).
    """

    sample: jnp.ndarray
    t_s: jnp.ndarray
    position_error_rad: jnp.ndarray  # e_θ = θ_r − θ at t_k (true)
    omega_rad_s: jnp.ndarray
    u_V: jnp.ndarray
    estimated_position_error_rad: jnp.ndarray  # θ_r − θ̂
    estimated_omega_rad_s: jnp.ndarray
    pulse_count: jnp.ndarray  # n: pulses counted up to t_k (pulse 0 at t = 0)
    last_pulse_time_s: jnp.ndarray  # the (quantised) stamp of pulse n
    new_pulse: jnp.ndarray  # a pulse arrived in (t_{k−1}, t_k]
    u_command_V: jnp.ndarray  # the controller's output before saturation
    current_A: jnp.ndarray  # armature current at t_k ((u − kω)/R for the 2nd-order motor)


class TimeDrivenSummary(eqx.Module):
    """Per-scenario summary over the printing window (samples k > settle_samples).

    Attributes:
        deviation_rad: max |e_θ − mean(e_θ)| over the window (true position error at the
            sample instants): the print-quality metric (paper section 2).
        mean_position_error_rad: mean e_θ over the window (the constant offset).
        update_rate_Hz: control updates per second, 1/T_s.
        pulse_rate_Hz: encoder pulses time-stamped per second over the window.
        max_observer_error_rad: max |ê − e_θ| over the window.
        status: :class:`~edcjax.status.Status` code (0 = ok).
        failed_at_sample: first sample at which the scenario failed (-1 if it did not).
        n_window_samples: samples that entered the window statistics.
        u_min_V, u_max_V: extremes of the applied voltage over the whole run.
        saturated_fraction: fraction of the window samples whose command exceeded the
            voltage limit (0 without a limit).
        current_ripple_A: largest peak-to-peak armature current within one PWM period
            over the window (switched drive model; 0 otherwise).
        missed_pulses: pulses that were not counted over the whole run.
    """

    deviation_rad: jnp.ndarray
    mean_position_error_rad: jnp.ndarray
    update_rate_Hz: jnp.ndarray
    pulse_rate_Hz: jnp.ndarray
    max_observer_error_rad: jnp.ndarray
    status: jnp.ndarray
    failed_at_sample: jnp.ndarray
    n_window_samples: jnp.ndarray
    u_min_V: jnp.ndarray
    u_max_V: jnp.ndarray
    saturated_fraction: jnp.ndarray
    current_ripple_A: jnp.ndarray
    missed_pulses: jnp.ndarray


class TimeDrivenResult(eqx.Module):
    summary: TimeDrivenSummary
    trace: TimeDrivenTrace | None

    def summary_frame(self):
        """The summary as a pandas DataFrame (one row per scenario)."""
        import pandas as pd

        from .status import status_message

        cols = {
            name: np.atleast_1d(np.asarray(getattr(self.summary, name)))
            for name in TimeDrivenSummary.__dataclass_fields__
        }
        frame = pd.DataFrame(cols)
        frame["status_message"] = status_message(frame["status"].to_numpy())
        frame.index.name = "scenario"
        return frame

    def trace_frame(self, scenario: int | None = None):
        """The trace as a pandas DataFrame (one scenario)."""
        import pandas as pd

        if self.trace is None:
            raise ValueError("this result has no trace; simulate with trace=True")
        arrays = {
            name: np.asarray(getattr(self.trace, name))
            for name in TimeDrivenTrace.__dataclass_fields__
        }
        if arrays["sample"].ndim > 1:
            if scenario is None:
                raise ValueError("batched result: pass scenario=<index>")
            arrays = {k: v[scenario] for k, v in arrays.items()}
        return pd.DataFrame(arrays)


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


class _Static(NamedTuple):
    """The compile-time structure of one simulation (hashable, a jit static argument)."""

    n_samples: int
    settle_samples: int
    substeps: int
    timer_resolution_s: float
    trace: bool
    min_speed_fraction: float
    realisation: str = "direct"
    delayed: bool = False
    third_order: bool = False
    limited: bool = False
    drive: PWMDrive | None = None
    pwm_periods: int = 0  # PWM periods per sample (switched model)
    pwm_substeps: int = 1  # RK4 sub-steps per piece of a PWM period
    slot_errors: bool = False
    missed: bool = False
    max_speed_fraction: float = 3.0


def _rk4_unrolled_or_loop(body, carry, count):
    """``count`` applications of ``body``: a fori_loop (one compiled body) unless count is 1."""
    if count <= 1:
        for _ in range(count):
            carry = body(carry)
        return carry
    return jax.lax.fori_loop(0, count, lambda _, c: body(c), carry)


def _simulate_one(sc: Scenario, dyn: dict, st: _Static):
    c: ObserverPD = sc.controller
    dtype = jnp.result_type(sc.initial_speed_rad_s)
    f = lambda x: jnp.asarray(x, dtype)
    S = st.substeps
    T = c.sample_period_s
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
    uff = f(sc.feedforward_gain_V_s_per_rad) * wr
    acc0 = c_volt * uff - c_damp * wr
    i0 = (uff - k_t * wr) / R  # the current of the 2nd-order model at u_ff, ω_r
    E, phi1, phi2, a_m, b_m = c.prediction_coefficients(dtype)
    c0_m = b_m * uff - a_m * wr
    L1, L2 = f(c.observer_position_gain), f(c.observer_velocity_gain_per_s)
    Kp, Kd = f(c.kp_V_per_rad), f(c.kd_V_s_per_rad)
    thr = st.min_speed_fraction * wr
    thr_hi = st.max_speed_fraction * wr  # over-speed: ω > max_speed_fraction · ω_r
    dist: Disturbance = sc.disturbance
    L_H = f(dyn["inductance_H"]) if st.third_order else None
    delay = f(dyn["delay_s"]) if st.delayed else None
    lim = f(dyn["voltage_limit_V"]) if st.limited else None
    drive = st.drive
    eps = dyn["slot_errors_rad"].astype(dtype) if st.slot_errors else None
    ppr = sc.ppr

    # The sample grid is known in advance: θ_r(t_k) = m_k Δθ + ρ_k, 0 ≤ ρ_k < Δθ.
    k = jnp.arange(st.n_samples, dtype=dtype)
    t_k = k * T_
    theta_rk = wr * t_k
    m_k = jnp.floor(theta_rk / dth)
    rho_k = theta_rk - m_k * dth
    res = st.timer_resolution_s
    q_k = jnp.mod(t_k, res) if res > 0 else jnp.zeros_like(t_k)
    xs = (m_k.astype(jnp.int32), rho_k, theta_rk, q_k)

    # ---------------------------------------------------------------- the plant
    def deriv(x, tau, dV, theta_rk):
        """d/dt of (e_θ, Δω, Δi); dV = motor voltage − u_ff (piecewise constant), or a
        pair (for i ≥ 0, for i < 0): the averaged drive's voltage by current direction."""
        e, dw, di = x
        if isinstance(dV, tuple):
            i_now = i0 + di if st.third_order else i0 + (dV[2] - k_t * dw) / R
            dV = jnp.where(i_now >= 0, dV[0], dV[1])
        d = dist.torque_Nm(theta_rk + wr * tau - e) / J
        if st.third_order:
            # di/dt = (u − R i − k ω)/L, torque k i, in deviations from (i0, ω_r, u_ff).
            return (-dw, acc0 + k_J * di - b_damp * dw - d, (dV - R * di - k_t * dw) / L_H)
        return (-dw, acc0 + c_volt * dV - c_damp * dw - d, jnp.zeros_like(dw))

    def current(x, dV):
        """Armature current [A]: the state, or (u − k ω)/R for the 2nd-order model."""
        if st.third_order:
            return i0 + x[2]
        return i0 + (dV - k_t * x[1]) / R

    def is_missed(idx):
        out = jnp.zeros((), bool)
        if "missed_slots" in dyn:
            out = out | dyn["missed_slots"][jnp.mod(idx, ppr)]
        if "missed_probability" in dyn:
            key = jax.random.fold_in(dyn["missed_key"], idx)
            out = out | (jax.random.uniform(key, (), dtype) < dyn["missed_probability"])
        return out

    def substep(carry, h, dV, theta_rk, m_k, rho_k):
        """One RK4 sub-step of length h with the motor voltage u_ff + dV; pulse detection."""
        x, tau0, n, cnt, got, tau_p, w_min = carry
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
        if not (st.slot_errors or st.missed):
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
                if st.slot_errors:
                    level = level + eps[jnp.mod(idx, ppr)]
                crossed = ph1 >= level
                detected = crossed & ~is_missed(idx) if st.missed else crossed
                sl = _hermite_crossing(ph0, ph1, s0, s1, level)
                tau_p = jnp.where(detected, tau0 + sl * h, tau_p)
                cnt = jnp.where(detected, cnt + 1, cnt)
                got = got | detected
                n = jnp.where(crossed, idx, n)
        w_min = jnp.minimum(w_min, wr + dw_new)
        return (xn, tau0 + h, n, cnt, got, tau_p, w_min)

    def segment(carry, duration, dV, count, xk):
        _, rho, th, _ = xk
        m_ = xk[0]
        h = duration / count
        return _rk4_unrolled_or_loop(lambda cc: substep(cc, h, dV, th, m_, rho), carry, count)

    def motor_voltage(du_app, x):
        """dV for an averaged (or ideal) amplifier given the applied command u_ff + du_app."""
        if drive is None:
            return du_app
        # The dead-time effect follows the current direction at every RK4 stage.
        u = uff + du_app
        return (drive.average_voltage(u, 1.0).astype(dtype) - uff,
                drive.average_voltage(u, -1.0).astype(dtype) - uff, du_app)

    def sample_interval(x, du_old, du_new, n, cnt, xk):
        """Integrate [t_k, t_k + T_s]; the new u acts from t_k + τ (τ = 0: at once)."""
        q_k = xk[3]
        carry = (x, jnp.zeros((), dtype), n, cnt, jnp.zeros((), bool), jnp.zeros((), dtype),
                 wr + x[1])
        ripple = jnp.zeros((), dtype)
        if drive is not None and drive.model == "switched":
            Tp = f(drive.period_s)
            n_old = jnp.ceil(delay / Tp - 1e-9) if st.delayed else 0.0

            def period(j, state):
                cc, rip = state
                du = jnp.where(j < n_old, du_old, du_new) if st.delayed else du_new
                i_start = current(cc[0], du)
                durs, V = drive.period_segments(uff + du, jnp.sign(i_start))
                durs, V = durs.astype(dtype), V.astype(dtype)
                i_lo = i_hi = i_start
                for p in range(durs.shape[0]):
                    cc = segment(cc, durs[p], V[p] - uff, st.pwm_substeps, xk)
                    i_now = current(cc[0], V[p] - uff)
                    i_lo, i_hi = jnp.minimum(i_lo, i_now), jnp.maximum(i_hi, i_now)
                return cc, jnp.maximum(rip, i_hi - i_lo)

            carry, ripple = jax.lax.fori_loop(0, st.pwm_periods, period, (carry, ripple))
        elif st.delayed:
            carry = segment(carry, delay, motor_voltage(du_old, x), S, xk)
            carry = segment(carry, T_ - delay, motor_voltage(du_new, carry[0]), S, xk)
        else:
            carry = segment(carry, T_, motor_voltage(du_new, x), S, xk)
        x, _, n, cnt, got, tau_p, w_min = carry
        if res > 0:
            # Stamp = floor(t / res)·res, written relative to t_k: q_k = t_k mod res.
            tau_p = jnp.floor((q_k + tau_p) / res) * res - q_k
        return x, n, cnt, got, tau_p, w_min, ripple

    # ---------------------------------------------------------------- the controller
    # State-space, output-first form (lecture 6.3.5) of the observer + PD, controller
    # state x_c = (ê⁻, Δω̂⁻), input y = θ_r − θ_m (module docstring):
    #   Δu = C x_c + D y,  x_c⁺ = F x_c + G y + H Δu_applied + c
    Cc = (Kp * (1.0 - L1) - Kd * L2, -Kd)
    Dc = Kp * L1 + Kd * L2
    F = ((1.0 - L1) - phi1 * L2, -phi1, E * L2, E)
    G = (L1 + phi1 * L2, -E * L2)
    H = (-phi2 * b_m, phi1 * b_m)
    cst = (-phi2 * c0_m, phi1 * c0_m)

    def saturate(du):
        if not st.limited:
            return du, jnp.zeros((), bool)
        u = uff + du
        u_app = jnp.clip(u, -lim, lim)
        return u_app - uff, u_app != u

    def measurement(dwh_pr, cnt, age, m_k, rho_k):
        # θ_r(t) − n Δθ with both measured from the grid point m_k Δθ below θ_r(t_k).
        ref_minus_pulse = rho_k - (cnt - m_k).astype(dtype) * dth
        return ref_minus_pulse - (wr + dwh_pr) * age  # θ_r − θ_m, θ_m = nΔθ + ω̂⁻·age

    def control_direct(eh_pr, dwh_pr, z, cnt, age, m_k, rho_k):
        """Observer correction, PD, (write), prediction: the equations in their order."""
        y = measurement(dwh_pr, cnt, age, m_k, rho_k)
        innov = eh_pr - y  # θ_m − θ̂⁻
        eh = eh_pr - L1 * innov
        dwh = dwh_pr + L2 * innov
        du_cmd = Kp * eh - Kd * dwh
        du, sat = saturate(du_cmd)  # the observer predicts with the voltage applied
        cm = b_m * du + c0_m
        return eh, dwh, du_cmd, du, sat, eh - phi1 * dwh - phi2 * cm, E * dwh + phi1 * cm, z

    def control_state_space(eh_pr, dwh_pr, z, cnt, age, m_k, rho_k):
        """Output first: Δu = z + D y is written, then the state and z⁺ = C x_c⁺."""
        y = measurement(dwh_pr, cnt, age, m_k, rho_k)
        du_cmd = z + Dc * y
        du, sat = saturate(du_cmd)
        # --- after the output write
        eh_pr_n = F[0] * eh_pr + F[1] * dwh_pr + G[0] * y + H[0] * du + cst[0]
        dwh_pr_n = F[2] * eh_pr + F[3] * dwh_pr + G[1] * y + H[1] * du + cst[1]
        z_n = Cc[0] * eh_pr_n + Cc[1] * dwh_pr_n
        innov = eh_pr - y  # the corrected estimates, for the trace only
        return eh_pr - L1 * innov, dwh_pr + L2 * innov, du_cmd, du, sat, eh_pr_n, dwh_pr_n, z_n

    control = control_direct if st.realisation == "direct" else control_state_space

    def step(carry, xk):
        (x, n, cnt, age, eh_pr, dwh_pr, z, du, du_prev, eh, dwh, status, failed_at, kk,
         s_sum, s_max, s_min, count, obs_max, n_settle, u_min, u_max, n_sat, rip_max) = carry
        m_k, rho_k, _, _ = xk
        kk = kk + 1
        x_n, n_n, cnt_n, got, tau_p, w_min, ripple = sample_interval(x, du_prev, du, n, cnt, xk)
        age_n = jnp.where(got, T_ - tau_p, age + T_)
        eh_n, dwh_n, du_cmd_n, du_n, sat_n, eh_pr_n, dwh_pr_n, z_n = control(
            eh_pr, dwh_pr, z, cnt_n, age_n, m_k, rho_k + wr * T_)
        finite = jnp.all(jnp.isfinite(jnp.stack([*x_n, eh_pr_n, dwh_pr_n, du_n, age_n, z_n])))
        still_ok = status == Status.OK
        fast_enough = w_min > thr
        # A runaway is over-speed, checked at the update (the sample), as the event-driven
        # loop checks at the pulse. Without it, a runaway braked back later by the PD was
        # reported as the stall it ended in, or as ok.
        good = still_ok & finite & fast_enough & (wr + x_n[1] <= thr_hi)
        status = jnp.where(
            still_ok & ~good,
            jnp.where(finite, jnp.where(fast_enough, Status.OVERSPEED, Status.STALLED),
                      Status.NONFINITE),
            status,
        ).astype(status.dtype)
        failed_at = jnp.where(still_ok & ~good, kk, failed_at)
        keep = lambda new, old: jnp.where(good, new, old)
        du_prev = keep(du, du_prev)
        x = tuple(keep(a, b) for a, b in zip(x_n, x))
        n, cnt, age = keep(n_n, n), keep(cnt_n, cnt), keep(age_n, age)
        eh_pr, dwh_pr, du, z = keep(eh_pr_n, eh_pr), keep(dwh_pr_n, dwh_pr), keep(du_n, du), keep(z_n, z)
        eh, dwh = keep(eh_n, eh), keep(dwh_n, dwh)
        e = x[0]

        in_window = good & (kk > settle)
        s_sum = s_sum + jnp.where(in_window, e, 0.0)
        s_max = jnp.where(in_window, jnp.maximum(s_max, e), s_max)
        s_min = jnp.where(in_window, jnp.minimum(s_min, e), s_min)
        obs_max = jnp.where(in_window, jnp.maximum(obs_max, jnp.abs(eh - e)), obs_max)
        count = count + in_window.astype(count.dtype)
        n_sat = n_sat + (in_window & sat_n).astype(n_sat.dtype)
        rip_max = jnp.where(in_window, jnp.maximum(rip_max, ripple), rip_max)
        n_settle = jnp.where(good & (kk == settle), cnt, n_settle)
        u = uff + du
        u_min = jnp.where(good, jnp.minimum(u_min, u), u_min)
        u_max = jnp.where(good, jnp.maximum(u_max, u), u_max)
        carry = (x, n, cnt, age, eh_pr, dwh_pr, z, du, du_prev, eh, dwh, status, failed_at, kk,
                 s_sum, s_max, s_min, count, obs_max, n_settle, u_min, u_max, n_sat, rip_max)
        out = None
        if st.trace:
            out = (e, x[1], u, uff + du_cmd_n, current(x, du), eh, dwh, cnt, age, got & good, n)
        return carry, out

    settle = st.settle_samples
    zero = jnp.zeros((), dtype)
    i0_ = jnp.zeros((), jnp.int32)
    # t_0 = 0: θ = 0 is pulse 0 (stamped at 0); the observer starts on the reference.
    eh0, dwh0, du_cmd0, du0, _, eh_pr0, dwh_pr0, z0 = control(zero, zero, zero, i0_, zero, i0_, zero)
    dw0 = f(sc.initial_speed_rad_s) - wr
    # The 3rd-order motor starts with the current the 2nd-order one has: (u_0 − k ω_0)/R.
    di0 = (du0 - k_t * dw0) / R if st.third_order else zero
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    carry0 = (
        (zero, dw0, di0), i0_, i0_, zero, eh_pr0, dwh_pr0, z0, du0, du0, eh0, dwh0,
        jnp.asarray(Status.OK, jnp.int32), jnp.asarray(-1, jnp.int32), i0_,
        zero, -big, big, i0_, zero, i0_, uff + du0, uff + du0, i0_, zero,
    )
    carry, ys = jax.lax.scan(step, carry0, xs)
    (_, n_end, cnt_end, _, _, _, _, _, _, _, _, status, failed_at, _,
     s_sum, s_max, s_min, count, obs_max, n_settle, u_min, u_max, n_sat, rip_max) = carry

    cnt_f = count.astype(dtype)
    mean = s_sum / jnp.maximum(cnt_f, 1.0)
    has = count > 0
    summary = TimeDrivenSummary(
        deviation_rad=jnp.where(has, jnp.maximum(s_max - mean, mean - s_min), zero),
        mean_position_error_rad=jnp.where(has, mean, zero),
        update_rate_Hz=jnp.where(has, 1.0 / T_, zero),
        pulse_rate_Hz=jnp.where(has, (cnt_end - n_settle).astype(dtype) / (jnp.maximum(cnt_f, 1.0) * T_), zero),
        max_observer_error_rad=obs_max,
        status=status,
        failed_at_sample=failed_at,
        n_window_samples=count,
        u_min_V=u_min,
        u_max_V=u_max,
        saturated_fraction=jnp.where(has, n_sat.astype(dtype) / jnp.maximum(cnt_f, 1.0), zero),
        current_ripple_A=rip_max,
        missed_pulses=n_end - cnt_end,
    )
    tr = None
    if st.trace:
        es, dws, us, ucs, cur, ehs, dwhs, ns, ages, news, _ = ys
        samples = jnp.arange(1, st.n_samples + 1, dtype=jnp.int32)
        t = samples.astype(dtype) * T_
        tr = TimeDrivenTrace(
            sample=samples,
            t_s=t,
            position_error_rad=es,
            omega_rad_s=wr + dws,
            u_V=us,
            estimated_position_error_rad=ehs,
            estimated_omega_rad_s=wr + dwhs,
            pulse_count=ns,
            last_pulse_time_s=t - ages,
            new_pulse=news,
            u_command_V=ucs,
            current_A=cur,
        )
    return TimeDrivenResult(summary=summary, trace=tr)


@functools.partial(jax.jit, static_argnames=("st", "batched"))
def _simulate_jit(scenario, dyn, *, st, batched):
    fn = functools.partial(_simulate_one, st=st)
    if batched:
        # Per-scenario slot errors (batch, PPR) are mapped with the scenario; everything
        # else in dyn is shared by the batch.
        axes = {k: 0 if k == "slot_errors_rad" and jnp.ndim(v) == 2 else None for k, v in dyn.items()}
        return jax.vmap(fn, in_axes=(0, axes))(scenario, dyn)
    return fn(scenario, dyn)


def simulate_timedriven(
    scenario: Scenario,
    *,
    n_samples: int,
    settle_samples: int = 0,
    substeps: int = 8,
    timer_resolution_s: float = 0.0,
    trace: bool = True,
    min_speed_fraction: float = 0.1,
    max_speed_fraction: float = 3.0,
    delay_s: float = 0.0,
    realisation: str = "direct",
    inductance_H: float | None = None,
    voltage_limit_V: float | None = None,
    drive: PWMDrive | None = None,
    pwm_substeps: int | None = None,
    slot_errors_rad=None,
    missed_pulse_probability: float = 0.0,
    missed_pulse_seed: int = 0,
    missed_slots=None,
) -> TimeDrivenResult:
    """Simulate the observer-based time-driven baseline (paper section 4) in the time domain.

    Args:
        scenario: a :class:`~edcjax.scenario.Scenario` whose ``controller`` is an
            :class:`~edcjax.observer.ObserverPD` (see :func:`baseline_scenario`), or a
            batch of them (leaves with a leading axis), which is vmapped. ``scenario.ppr``
            is the baseline's encoder resolution (12 in the paper).
        n_samples: sample periods to simulate (samples 1 … n after t_0 = 0).
        settle_samples: samples excluded from the summary statistics.
        substeps: RK4 sub-steps per sample period (default 8: h = 0.5 ms at 4 ms); with a
            delay, per part of the split period.
        timer_resolution_s: pulse time stamps are quantised down to multiples of this
            (0 = exact time stamps).
        trace: keep the per-sample trace.
        min_speed_fraction: stall threshold as a fraction of ω_r.
        max_speed_fraction: over-speed threshold as a multiple of ω_r (> 1): a scenario
            whose speed exceeds it at a sample gets ``Status.OVERSPEED`` and is frozen at
            the last good sample (the meaning of :func:`~edcjax.spatial.simulate`'s).
        delay_s: computational delay τ, 0 ≤ τ < T_s (lecture 6.2): the u computed at t_k
            acts from t_k + τ; the previous one stays on until then. The observer does
            not know about it (it predicts with u_k held over the whole period).
        realisation: ``"direct"`` (the observer and PD equations in their natural
            order: correct, control, write, predict) or ``"state_space"`` (output
            first, lecture 6.3.5: u = z + D y is written, then the state and z are
            updated). The same closed loop up to rounding.
        inductance_H: armature inductance L (None: the 2nd-order motor of eq. 1). With L
            the motor is third order, di/dt = (u − R i − k ω)/L, torque k i; choose
            ``substeps`` so that h = T_s/substeps stays below ≈ L/R.
        voltage_limit_V: saturate the voltage at ±this (None: no limit; with a ``drive``
            the default is its supply voltage). The PD has no integrator, so there is
            nothing to wind up; the observer predicts with the voltage actually applied.
        drive: a :class:`~edcjax.drive.PWMDrive` amplifier (None: an ideal voltage
            source). ``model="switched"`` resolves every PWM period, needs
            ``inductance_H`` and f_pwm·T_s an integer.
        pwm_substeps: RK4 sub-steps per piece of a PWM period (switched model); default
            enough for h ≤ L/(4R).
        slot_errors_rad: per-slot angular errors ε_j (shape (PPR,)): pulse n occurs at
            θ = nΔθ + ε_{n mod PPR}; the observer assumes nΔθ. Static per encoder. For a
            batched scenario also shape (batch, PPR): one encoder per scenario (row i for
            scenario i), as the Monte Carlo sweep draws them.
        missed_pulse_probability: each pulse is missed (not counted, not stamped) with
            this probability, drawn from ``missed_pulse_seed`` by pulse index.
        missed_slots: boolean mask (PPR,): these slots never produce a pulse.

    Returns:
        :class:`TimeDrivenResult` with ``summary`` and (optionally) ``trace``.

    Example:
        >>> sc = baseline_scenario(388.0, disturbance=Disturbance.build(load_Nm=1e-3))
        >>> res = simulate_timedriven(sc, n_samples=1000, settle_samples=900)
        >>> round(float(res.summary.mean_position_error_rad), 4)
        0.0998

        (R/k) d / K_p alone would be 0.0865 rad: the observer has no load model, so under
        the load its speed estimate is biased by ≈ +0.11 rad/s and K_d adds to the offset
        (see :mod:`edcjax.observer`).
    """
    if not isinstance(scenario.controller, ObserverPD):
        raise ValueError(
            "simulate_timedriven needs scenario.controller to be an ObserverPD, got "
            f"{type(scenario.controller).__name__}"
        )
    if int(n_samples) < 1:
        raise ValueError(f"simulation.n_samples must be >= 1, got {n_samples}")
    if not 0 <= int(settle_samples) < int(n_samples):
        raise ValueError(f"simulation.settle_samples must be in [0, n_samples), got {settle_samples}")
    if int(substeps) < 1:
        raise ValueError(f"baseline.substeps must be >= 1, got {substeps}")
    if not (float(timer_resolution_s) >= 0 and math.isfinite(float(timer_resolution_s))):
        raise ValueError(f"baseline.timer_resolution_s must be >= 0, got {timer_resolution_s}")
    if not 0.0 < float(min_speed_fraction) < 1.0:
        raise ValueError(f"simulation.min_speed_fraction must be in (0, 1), got {min_speed_fraction}")
    if not float(max_speed_fraction) > 1.0:  # NaN fails too; +inf switches the check off
        raise ValueError(f"simulation.max_speed_fraction must be > 1, got {max_speed_fraction}")
    T = scenario.controller.sample_period_s
    if not T > 0:
        raise ValueError(f"baseline.sample_period_s must be > 0, got {T}")
    if realisation not in REALISATIONS:
        raise ValueError(f"realisation must be one of {REALISATIONS}, got {realisation!r}")
    delay_s = float(delay_s)
    if not (math.isfinite(delay_s) and 0.0 <= delay_s < T):
        raise ValueError(f"delay_s must be in [0, T_s = {T:g} s), got {delay_s:g}")
    dyn = {}
    if delay_s > 0:
        dyn["delay_s"] = delay_s
    if inductance_H is not None:
        L = float(inductance_H)
        if not (math.isfinite(L) and L > 0):
            raise ValueError(f"motor.inductance_H must be > 0 (or None), got {inductance_H}")
        dyn["inductance_H"] = L
    if drive is not None:
        drive.check()
        if voltage_limit_V is None:
            voltage_limit_V = float(drive.supply_V)
    if voltage_limit_V is not None:
        v = float(voltage_limit_V)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"baseline.voltage_limit_V must be > 0 (or None), got {voltage_limit_V}")
        dyn["voltage_limit_V"] = v
    pwm_periods, q = 0, 1
    if drive is not None and drive.model == "switched":
        if inductance_H is None:
            raise ValueError("drive.model = 'switched' needs motor.inductance_H (the current ripple)")
        ratio = drive.f_pwm_Hz * T
        pwm_periods = int(round(ratio))
        if pwm_periods < 1 or abs(ratio - pwm_periods) > 1e-6 * max(ratio, 1.0):
            raise ValueError(
                f"drive.f_pwm_Hz = {drive.f_pwm_Hz:g} Hz: the switched model needs a whole number "
                f"of PWM periods per sample (f_pwm·T_s = {ratio:g})")
        if pwm_substeps is None:
            tau_e = float(inductance_H) / float(np.min(np.asarray(scenario.motor.resistance_ohm)))
            q = max(1, math.ceil(drive.period_s / (0.25 * tau_e)))
        else:
            q = int(pwm_substeps)
            if q < 1:
                raise ValueError(f"drive.pwm_substeps must be >= 1, got {pwm_substeps}")
    ppr = int(scenario.ppr)
    dth = 2.0 * math.pi / ppr
    if slot_errors_rad is not None:
        eps = np.asarray(slot_errors_rad, dtype=float)
        if jnp.ndim(scenario.initial_speed_rad_s) > 0 and eps.ndim == 2:
            n_batch = int(jnp.shape(scenario.initial_speed_rad_s)[0])
            if eps.shape != (n_batch, ppr):
                raise ValueError(f"encoder.slot_errors_rad must have shape ({ppr},) or (batch, {ppr}) = "
                                 f"({n_batch}, {ppr}) (one encoder per scenario), got {eps.shape}")
        elif eps.shape != (ppr,):
            raise ValueError(f"encoder.slot_errors_rad must have shape ({ppr},) (one per slot), got {eps.shape}")
        if not np.all(np.isfinite(eps)) or np.max(np.abs(eps)) >= 0.25 * dth:
            raise ValueError(f"encoder.slot_errors_rad must be finite and below Δθ/4 = {0.25 * dth:g} rad in magnitude")
        # Keep a device array where it is (a sharded batch stays sharded); the check above
        # only needed its values.
        dyn["slot_errors_rad"] = (slot_errors_rad if isinstance(slot_errors_rad, jax.Array)
                                  else jnp.asarray(eps))
    missed = False
    p = float(missed_pulse_probability)
    if not (math.isfinite(p) and 0.0 <= p < 1.0):
        raise ValueError(f"encoder.missed_pulse_probability must be in [0, 1), got {missed_pulse_probability}")
    if p > 0:
        dyn["missed_probability"] = p
        dyn["missed_key"] = jax.random.PRNGKey(int(missed_pulse_seed))
        missed = True
    if missed_slots is not None:
        mask = np.asarray(missed_slots, dtype=bool)
        if mask.shape != (ppr,):
            raise ValueError(f"encoder.missed_slots must have shape ({ppr},), got {mask.shape}")
        if mask.any():
            dyn["missed_slots"] = jnp.asarray(mask)
            missed = True
    if slot_errors_rad is not None or missed:
        w_max = float(np.max(np.asarray(scenario.reference.speed_rad_s)))
        e_max = float(np.max(np.abs(dyn["slot_errors_rad"]))) if "slot_errors_rad" in dyn else 0.0
        if 1.5 * w_max * T / int(substeps) >= 2.0 * (dth - 2.0 * e_max):
            # Two candidate pulses are checked per sub-step.
            raise ValueError(
                f"baseline.substeps = {substeps}: with slot errors or missed pulses a sub-step "
                "(at 1.5 ω_r) must cover less than two pulse distances; raise substeps")
    st = _Static(
        n_samples=int(n_samples), settle_samples=int(settle_samples), substeps=int(substeps),
        timer_resolution_s=float(timer_resolution_s), trace=bool(trace),
        min_speed_fraction=float(min_speed_fraction), realisation=realisation,
        delayed=delay_s > 0, third_order=inductance_H is not None,
        limited=voltage_limit_V is not None, drive=drive, pwm_periods=pwm_periods,
        pwm_substeps=q, slot_errors=slot_errors_rad is not None, missed=missed,
        max_speed_fraction=float(max_speed_fraction),
    )
    batched = jnp.ndim(scenario.initial_speed_rad_s) > 0
    return _simulate_jit(scenario, dyn, st=st, batched=bool(batched))


def baseline_scenario(
    speed_rad_s: float,
    *,
    controller: ObserverPD | None = None,
    motor: MotorParams | None = None,
    disturbance: Disturbance | None = None,
    ppr: int = 12,
    feedforward_gain_V_s_per_rad: float | None = None,
    initial_speed_rad_s: float | None = None,
) -> Scenario:
    """A :class:`~edcjax.scenario.Scenario` for the baseline: ObserverPD, 12 PPR by default.

    The controller's ``model`` is the nominal motor it predicts with; ``motor`` is the
    plant (both default to the paper motor).
    """
    return Scenario.build(
        speed_rad_s=speed_rad_s,
        motor=motor,
        controller=ObserverPD() if controller is None else controller,
        disturbance=disturbance,
        ppr=ppr,
        feedforward_gain_V_s_per_rad=feedforward_gain_V_s_per_rad,
        initial_speed_rad_s=initial_speed_rad_s,
    )


_MOTOR_KEYS = ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad")


def _motor_from(table: dict) -> MotorParams:
    default = MotorParams()
    return MotorParams(**{k: float(table.get(k, getattr(default, k))) for k in _MOTOR_KEYS})


def baseline_from_spec(spec: dict) -> tuple[Scenario, dict]:
    """Build a baseline scenario and the simulator keywords from a spec dict.

    The spec is the one :func:`edcjax.reference_timedriven.simulate_timedriven_reference`
    reads: tables ``motor``, ``reference``, ``disturbance`` (as for the event-driven
    simulator), ``baseline`` (``ppr``, ``sample_period_s``, ``substeps``,
    ``timer_resolution_s``, the four gains, optionally ``feedforward_gain_V_s_per_rad``,
    ``delay_s``, ``realisation``, ``voltage_limit_V``, ``slot_errors_rad`` and a ``model``
    table of motor keys, default the ``motor`` table; ``motor.inductance_H`` gives the
    third-order motor) and ``simulation``
    (``n_samples``, ``settle_samples``, ``initial_speed_rad_s``, ``min_speed_fraction``,
    ``max_speed_fraction``).

    Returns:
        (scenario, keywords for :func:`simulate_timedriven`).
    """
    plant = _motor_from(spec.get("motor", {}))
    speed = float(spec["reference"]["speed_rad_s"])
    bl = dict(spec.get("baseline", {}))
    model = _motor_from(bl.get("model", spec.get("motor", {})))
    default = ObserverPD()
    ctrl = ObserverPD(
        **{
            name: float(bl.get(name, getattr(default, name)))
            for name in default.tuning_parameters()
        },
        model=model,
        sample_period_s=float(bl.get("sample_period_s", default.sample_period_s)),
    )
    d = spec.get("disturbance", {})
    disturbance = Disturbance.build(
        load_Nm=float(d.get("load_Nm", 0.0)),
        sines=d.get("sine", ()),
        sheets=d.get("sheets", ()),
        speed_rad_s=speed,
    )
    sim = spec.get("simulation", {})
    sc = baseline_scenario(
        speed,
        controller=ctrl,
        motor=plant,
        disturbance=disturbance,
        ppr=int(bl.get("ppr", 12)),
        feedforward_gain_V_s_per_rad=bl.get("feedforward_gain_V_s_per_rad"),
        initial_speed_rad_s=sim.get("initial_speed_rad_s"),
    )
    kwargs = {
        "n_samples": int(sim["n_samples"]),
        "settle_samples": int(sim.get("settle_samples", 0)),
        "substeps": int(bl.get("substeps", 8)),
        "timer_resolution_s": float(bl.get("timer_resolution_s", 0.0)),
        "min_speed_fraction": float(sim.get("min_speed_fraction", 0.1)),
        "max_speed_fraction": float(sim.get("max_speed_fraction", 3.0)),
        "delay_s": float(bl.get("delay_s", 0.0) or 0.0),
        "realisation": str(bl.get("realisation", "direct")),
        "inductance_H": spec.get("motor", {}).get("inductance_H"),
        "voltage_limit_V": bl.get("voltage_limit_V"),
        "slot_errors_rad": bl.get("slot_errors_rad"),
    }
    return sc, kwargs
