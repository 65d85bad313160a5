"""Independent scipy reference of the start-up from standstill (numpy + scipy only).

An oracle for :mod:`edcjax.startup` / :mod:`edcjax.timedomain` (docs/startup.md §3–§4, §6):
it imports nothing from ``jax`` nor from the JAX path of ``edcjax``, and shares no code
with it. From the other scipy references (which are oracles too, and import nothing from
the JAX path either) it takes, rather than copies: the speed profile
(:class:`edcjax.reference.ReferenceProfile`, :func:`edcjax.reference.reference_profile`
with standstill allowed), the disturbance (:func:`edcjax.reference.build_disturbance`, the
sheets' pitch at the profile's final speed ω_*), the controller coefficients
(:func:`edcjax.reference.controller_coefficients` at the scheduling speed) and the
baseline's default pole placement (:mod:`edcjax.reference_timedriven`).

Plant
-----
Eq. (1) in the **time domain** from rest, t = 0: θ = 0, ω = 0, i = 0, u = 0::

    dθ/dt = ω
    dω/dt = ( −(k²/R + B) ω + (k/R) u − d(θ) ) / J                 (second order)
    dω/dt = ( k i − B ω − d(θ) ) / J,  di/dt = (u − R i − k ω) / L  (third, motor.inductance_H)

integrated with :func:`scipy.integrate.solve_ivp` (DOP853, rtol 1e-12, atol 1e-14) in local
variables (angle and time since the last stop; absolute time kept as a compensated pair),
stopped by a **terminal event at every pulse angle** and at **every scheduled instant** (the
sample instants of the baseline, the output instants t + τ of a computational delay, the
instant the open-loop ramp reaches the supply limit), so every voltage switch and kink is
exact. The whole window runs in time (no hand-over to the spatial loop).

Encoder: pulse k (k = 1, 2, …) at θ_k = (k − 1 + f) Δθ, f = ``startup.first_pulse_fraction``,
Δθ = 2π/PPR; stamped at the true time, or ``res · round(t/res)`` with
``encoder.timer_resolution_s`` (the event-driven reference's convention; the baseline's
encoder floors, as :mod:`edcjax.reference_timedriven` does).

Event-driven controller (``update="pulse"``, docs/startup.md §2, §4)
-------------------------------------------------------------------
Speed estimate ω̂_k from the stamps (the rest state t = 0, θ = 0 counts as a pulse):
``"period"`` Δθ_k/T_k; ``"accel"`` v_2 + (v_2 − v_1) T_k/(T_(k−1) + T_k) with
v_1 = Δθ_(k−1)/T_(k−1), v_2 = Δθ_k/T_k; before the first interval v_1 = 0, T_0 = 0, which
gives ω̂_1 = 2 θ_1/t_1 (the parabola from rest).

At a closed-loop pulse: e_t = t_r(θ_k) − c_k (c_k the stamp), u_ff,k = K_ff ω_r(θ_k) +
K_a a_r(θ_k), u_k = clip(u_ff,k + sign · H(ẑ; ω_e,k) e_t), H in direct form with zero
initial history (its first step is the first closed-loop pulse), ω_e,k = ω̂_k
(``controller.schedule_on = "measured"``) or ω_r(θ_k) (``"reference"``); anti-windup as
:mod:`edcjax.reference`. u_k acts from the true t_k (or t_k + τ with ``controller.delay_s``).

* ``strategy = "edc"``: t_r(θ) = ∫₀^θ dφ/ω_r of the profile (ω_0 = 0); before pulse 1
  u = clip(K_ff ω_r(0) + K_a a_r(0)) = clip(K_a a_r(0)); every pulse is closed loop.
* ``strategy = "ramp"``: u(t) = min(r t, limit) until pulse N = ``open_loop_pulses``;
  there the controller starts on a linear ramp from ω̂_N to ω_* (the profile's final speed)
  at α = max_i (ω_i² − ω_(i−1)²)/(2Θ_i) (the largest ramp's constant-torque acceleration),
  anchored at that pulse: t_r(θ) = c_N + ∫_(θ_N)^θ dφ/ω_ramp(φ), then held at ω_*.

Observer-based baseline (``update="sample"``)
---------------------------------------------
The ObserverPD of :mod:`edcjax.reference_timedriven` (its own PPR, default 12, its own
``baseline`` table), stepping at every sample t_j = j T_s from t = 0 with the newest pulse's
count n and stamp t_p: θ_m = θ_(p,n) + ω̂⁻ (t_j − t_p) with θ_(p,0) = 0, t_p,0 = 0 (the rest)
and θ_(p,n) = (n − 1 + f) Δθ_b; corrected θ̂, ω̂; u_j = u_ff(t_j) + K_p (θ_r(t_j) − θ̂) +
K_d (ω_r(t_j) − ω̂), u_ff(t) = K_ff ω_r + K_a a_r at θ_r(t), clipped; the prediction with the
applied u. At t = 0: θ̂⁻ = 0, ω̂⁻ = 0 (the motor is known to be at rest). ``"edc"``: the PD
acts from the sample at t = 0 on the profile (its first u is K_a a_r(0), clipped, as the
event-driven start). ``"ramp"``: the open-loop ramp acts until baseline pulse N (the
observer runs meanwhile: it corrects and predicts with the ramp's value at the sample
instant, its ZOH model's best guess); from the first sample after pulse N the PD acts, on
the linear ramp from ω̂_N (the stamps' estimate, ``startup.speed_estimate``) to ω_*,
anchored at pulse N's stamp and angle, as the event-driven "ramp". Rows of the pulses have
phase 1 once the PD acts.

Keys of ``[startup]`` read here: strategy, first_pulse_fraction, speed_estimate,
ramp_V_per_s, open_loop_pulses; ``handover_fraction`` and ``settle_s`` are not (the whole
window runs in time; the metrics are the caller's). A constant ``reference.speed_rad_s`` is
refused: "edc" needs ω_0 = 0, "ramp" the profile's acceleration α. An S-curve cannot start
from standstill (ω_r ∝ x near x = 0, so t_r = ∫ dθ/ω_r diverges): refused.

Output: :func:`simulate_startup` returns a dict of numpy arrays, one row per pulse (and,
for the baseline, the ``sample_*`` arrays per sample); docs/startup.md §4.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from edcjax.reference import (
    _CONTROLLER_DEFAULTS,
    _MOTOR_DEFAULTS,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_STALLED,
    ReferenceProfile,
    _DirectForm,
    _pair_add,
    _schedule_on,
    _table,
    build_disturbance,
    controller_coefficients,
    reference_profile,
)
from edcjax.reference import _motor as _motor_table
from edcjax.reference_timedriven import _observer_design

__all__ = ["StartupProfile", "simulate_startup", "startup_profile"]

_STARTUP = {"strategy": "edc", "first_pulse_fraction": 1.0, "speed_estimate": "accel",
            "ramp_V_per_s": 200.0, "open_loop_pulses": 2}

StartupProfile = ReferenceProfile
"""The start-up's profile is :class:`edcjax.reference.ReferenceProfile` (ω_0 = 0 allowed)."""


def _motor(spec: dict) -> tuple[float, float, float, float]:
    """(J, k, R, B) of ``spec["motor"]``, checked by :func:`edcjax.reference._motor`."""
    m = _motor_table(spec)
    return tuple(m[key] for key in _MOTOR_DEFAULTS)


def startup_profile(spec: dict) -> ReferenceProfile:
    """The profile of ``spec["reference"]`` (docs/startup.md §5 keys), standstill allowed:
    :func:`edcjax.reference.reference_profile` with ``allow_standstill``."""
    return reference_profile(spec, allow_standstill=True)


class _Anchored:
    """A reference anchored at (θ_a, t_a): t_r(θ) = t_a + ∫_(θ_a)^θ dφ/ω_p(φ − θ_a)."""

    def __init__(self, prof: ReferenceProfile, theta_a: float = 0.0, t_a: float = 0.0):
        self.prof, self.theta_a, self.t_a = prof, theta_a, t_a

    def time_error(self, theta: float, t: tuple[float, float]) -> float:
        """t_r(θ) − t (t a compensated pair)."""
        return ((self.t_a + self.prof.time_advance(0.0, theta - self.theta_a)) - t[0]) - t[1]

    def angle(self, t: float) -> float:
        return self.theta_a + self.prof.angle_advance(0.0, t - self.t_a) if t > self.t_a else self.theta_a

    def speed(self, theta: float) -> float:
        return self.prof.speed(theta - self.theta_a)

    def feedforward(self, theta: float, kff: float) -> float:
        return self.prof.feedforward(theta - self.theta_a, kff)


# ----------------------------------------------------------------------------------
# the start-up
# ----------------------------------------------------------------------------------
def simulate_startup(
    spec: dict,
    n_pulses: int | None = None,
    *,
    t_end_s: float | None = None,
    update: str = "pulse",
    strategy: str | None = None,
    speed_estimate: str | None = None,
    rtol: float = 1e-12,
    atol: float = 1e-14,
    method: str = "DOP853",
    max_segment_s: float = 5.0,
) -> dict[str, np.ndarray]:
    """Simulate the start-up from standstill (docs/startup.md §4) in the time domain.

    Args:
        spec: the spec dict (tables motor, encoder, reference, controller or baseline,
            disturbance, startup, simulation); ``controller.voltage_limit_V`` (or
            ``baseline.voltage_limit_V``) is required.
        n_pulses: run until this pulse of the loop's encoder (default
            ``simulation.n_pulses``); ``t_end_s``: or until this time, whichever comes first.
        update: ``"pulse"`` (the event-driven controller) or ``"sample"`` (the baseline).
        strategy, speed_estimate: override ``startup.strategy`` / ``startup.speed_estimate``.
        rtol, atol: solve_ivp tolerances (atol on the local angle [rad], ω [rad/s], i [A]).
        max_segment_s: a stretch without any pulse or scheduled instant longer than this
            is a stall (status 1).

    Returns:
        dict of numpy arrays, one row per pulse k = 1 … : ``pulse``, ``t_s`` (true),
        ``stamp_s``, ``theta_rad`` θ_k, ``omega_rad_s``, ``current_before_A`` /
        ``current_after_A`` (just before / after the update at the pulse; with a delay the
        voltage changes later, see ``output_*``), ``u_V`` (computed at the pulse; the acting
        voltage at open-loop pulses and for the baseline), ``time_error_s`` e_t as the
        controller sees it, ``position_error_rad`` e_θ = θ_r(t_k) − θ_k (NaN before a
        reference exists: the "ramp" strategy's open loop), ``speed_estimate_rad_s`` ω̂_k,
        ``reference_speed_rad_s`` ω_r(θ_k), ``phase`` (0 open loop, 1 closed loop); for a
        delay ``output_t_s``, ``output_u_V``, ``output_current_before_A`` /
        ``..._after_A``; for the baseline ``sample_t_s``, ``sample_u_V``,
        ``sample_omega_rad_s``, ``sample_position_error_rad`` (θ_r(t_j) − θ(t_j)),
        ``sample_current_before_A`` / ``..._after_A``, ``sample_phase``; scalars ``status``
        (0 ok, 1 stalled, 2 non-finite), ``message``, ``n_rhs_evals``.
    """
    if update not in ("pulse", "sample"):
        raise ValueError(f'update must be "pulse" or "sample", got {update!r}')
    J, k, R, B = _motor(spec)
    L_H = _table(spec, "motor").get("inductance_H")
    L_H = None if L_H is None else float(L_H)
    st = {**_STARTUP, **_table(spec, "startup")}
    strategy = str(st["strategy"] if strategy is None else strategy)
    estimate = str(st["speed_estimate"] if speed_estimate is None else speed_estimate)
    if strategy not in ("edc", "ramp"):
        raise ValueError(f'startup.strategy must be "edc" or "ramp", got {strategy!r}')
    if estimate not in ("accel", "period"):
        raise ValueError(f'startup.speed_estimate must be "accel" or "period", got {estimate!r}')
    f = float(st["first_pulse_fraction"])
    if not 0.0 < f <= 1.0:
        raise ValueError(f"startup.first_pulse_fraction must be in (0, 1], got {f}")
    ramp_rate = float(st["ramp_V_per_s"])
    if strategy == "ramp" and not ramp_rate > 0:
        raise ValueError(f"startup.ramp_V_per_s must be > 0, got {ramp_rate}")
    n_open = int(st["open_loop_pulses"])
    if strategy == "ramp" and n_open < 2:
        raise ValueError(f"startup.open_loop_pulses must be >= 2, got {n_open}")

    prof = startup_profile(spec)
    w_star = prof.final_speed
    if strategy == "edc" and prof.speeds[0] != 0.0:
        raise ValueError("reference.speeds_rad_s[0] must be 0 for the \"edc\" start-up (it tracks from standstill)")
    if strategy == "ramp" and prof.max_acceleration <= 0.0:
        raise ValueError("startup.strategy \"ramp\" needs a profile with a ramp (its acceleration α)")

    if update == "pulse":
        tab = _table(spec, "controller")
        ctrl = {**_CONTROLLER_DEFAULTS, **tab}
        schedule_on = _schedule_on(spec)
        enc = _table(spec, "encoder")
        ppr = int(enc.get("ppr", 1))
        res = float(enc.get("timer_resolution_s", 0.0) or 0.0)
        kff = ctrl.get("feedforward_gain_V_s_per_rad")
        where = "controller"
    else:
        tab = _table(spec, "baseline")
        ctrl = dict(tab)
        ppr = int(tab.get("ppr", 12))
        res = float(tab.get("timer_resolution_s", 0.0) or 0.0)
        kff = tab.get("feedforward_gain_V_s_per_rad")
        where = "baseline"
    kff = k + B * R / k if kff is None else float(kff)  # eq. (6)
    vlim = tab.get("voltage_limit_V")
    if vlim is None:
        raise ValueError(f"{where}.voltage_limit_V is required for a start-up (docs/startup.md §4)")
    vlim = float(vlim)
    if not (math.isfinite(vlim) and vlim > 0):
        raise ValueError(f"{where}.voltage_limit_V must be finite and > 0, got {vlim}")
    delay = float(tab.get("delay_s", 0.0) or 0.0)
    if not (math.isfinite(delay) and delay >= 0):
        raise ValueError(f"{where}.delay_s must be >= 0, got {delay}")
    if ppr < 1:
        raise ValueError(f"{where} ppr must be >= 1, got {ppr}")
    dtheta = 2.0 * math.pi / ppr
    if n_pulses is None:
        n_pulses = _table(spec, "simulation").get("n_pulses")
    if n_pulses is None and t_end_s is None:
        raise ValueError("simulate_startup needs n_pulses (or simulation.n_pulses) or t_end_s")
    n_pulses = math.inf if n_pulses is None else int(n_pulses)
    t_end = math.inf if t_end_s is None else float(t_end_s)
    d, narrow = build_disturbance(spec)  # the sheets' pitch at ω_* (the profile's final speed)
    max_step = 0.5 * narrow / w_star if math.isfinite(narrow) else math.inf
    damp, gain = (k * k / R + B) / J, (k / R) / J

    def clip(u: float) -> float:
        return min(max(u, -vlim), vlim)

    # ---- the acting voltage: a constant, or the open-loop ramp min(r t, limit) ----------
    acting = {"ramp": strategy == "ramp", "u": 0.0}
    if strategy == "edc":
        acting["u"] = clip(prof.feedforward(0.0, kff))  # K_a a_r(0) (ω_r(0) = 0)

    def u_at(t_abs: float) -> float:
        return clip(ramp_rate * t_abs) if acting["ramp"] else acting["u"]

    # ---- scheduled instants (time, order, kind, payload) ----------------------------------
    queue: list = []
    order = [0]

    def schedule(time: float, kind: str, payload=None) -> None:
        order[0] += 1
        queue.append((time, order[0], kind, payload))
        queue.sort(key=lambda e: (e[0], e[1]))

    if strategy == "ramp":
        schedule(vlim / ramp_rate, "kink")  # the ramp reaches the limit: the RHS kinks

    # ---- the event-driven controller -----------------------------------------------------
    order_h = len(controller_coefficients(spec, 1.0)[1]) if update == "pulse" else 0
    err_unit = float(ctrl.get("error_time_unit_s", 1e-3))
    sign = float(ctrl.get("sign", -1.0))
    # H(ẑ) with zero history (its first step is the first closed-loop pulse), limit, anti-windup
    h = _DirectForm(order_h, sign, vlim, bool(ctrl.get("anti_windup", True)))

    def law(e: float, w_e: float, u_ff: float) -> float:
        b, a = controller_coefficients(spec, w_e)
        return h.law(e, b, a, u_ff)

    est = {"c": (0.0, 0.0), "theta": 0.0, "v": 0.0, "T": 0.0}  # the rest state as pulse 0

    def estimate_speed(c: tuple[float, float], theta: float) -> float:
        T = (c[0] - est["c"][0]) + (c[1] - est["c"][1])
        v2 = (theta - est["theta"]) / T if T > 0 else math.inf
        w_hat = v2 if estimate == "period" else v2 + (v2 - est["v"]) * T / (est["T"] + T)
        est.update(c=c, theta=theta, v=v2, T=T)
        return w_hat

    reference: dict = {"ref": _Anchored(prof) if strategy == "edc" else None, "closed": False}

    def ramp_reference(w_hat: float, theta_a: float, t_a: float) -> _Anchored:
        alpha = prof.max_acceleration
        if w_hat == w_star:
            p = ReferenceProfile([w_star], ka=prof.ka)
        else:
            p = ReferenceProfile([w_hat, w_star], [0.0], [abs(w_star**2 - w_hat**2) / (2 * alpha)], "linear",
                                 prof.ka)
        return _Anchored(p, theta_a, t_a)

    # ---- the baseline (ObserverPD, as edcjax.reference_timedriven) ------------------------
    if update == "sample":
        bl = {"sample_period_s": 0.004, **tab}
        T_s = float(bl["sample_period_s"])
        model = _motor({"motor": bl.get("model", _table(spec, "motor"))})
        gains, M = _observer_design(bl, model, T_s)
        gains = {name: float(value) for name, value in gains.items()}  # plain floats
        obs = {"th": 0.0, "w": 0.0}  # the prediction for the next sample: at rest
        cap = {"n": 0, "stamp": 0.0}
        schedule(0.0, "sample", 0)

    # ---- state ----------------------------------------------------------------------------
    t = (0.0, 0.0)
    theta, omega = 0.0, 0.0
    current = 0.0  # third order: i(0) = 0; second order: (u − kω)/R, computed when needed
    next_k = 1
    t_last_pulse = 0.0
    rows: list[dict] = []
    outputs: list[tuple] = []
    samples: list[tuple] = []
    status, message, nfev = STATUS_OK, "ok", 0

    def i_now(u_v: float) -> float:
        return current if L_H is not None else (u_v - k * omega) / R

    def pulse_angle(kk: int) -> float:
        return (kk - 1 + f) * dtheta

    def stamp_of(tt: tuple[float, float]) -> tuple[float, float]:
        if res <= 0:
            return tt
        x = (tt[0] + tt[1]) / res
        return ((math.floor(x) if update == "sample" else round(x)) * res, 0.0)

    def tsum(tt):
        return tt[0] + tt[1]

    def apply(u_new: float) -> tuple[float, float]:
        """Switch the acting voltage now; the current just before and after."""
        before = i_now(u_at(tsum(t)))
        acting["ramp"], acting["u"] = False, u_new
        return before, i_now(u_new)

    def on_pulse(kk: int) -> None:
        th_k = pulse_angle(kk)
        c = stamp_of(t)
        u_before = u_at(tsum(t))
        i_before = i_now(u_before)
        row = {"pulse": kk, "t_s": tsum(t), "stamp_s": tsum(c), "theta_rad": th_k, "omega_rad_s": omega,
               "current_before_A": i_before, "current_after_A": i_before, "u_V": u_before,
               "time_error_s": math.nan, "speed_estimate_rad_s": math.nan, "reference_speed_rad_s": math.nan,
               "phase": 0}
        w_hat = estimate_speed(c, th_k)
        row["speed_estimate_rad_s"] = w_hat
        if update == "sample":
            cap["n"], cap["stamp"] = kk, tsum(c)
            if strategy == "ramp" and kk == n_open:
                reference["ref"] = ramp_reference(w_hat, th_k, tsum(c))
            row["phase"] = int(reference["closed"])  # the PD acts (from its first closed sample)
            if reference["closed"]:
                row["reference_speed_rad_s"] = reference["ref"].speed(reference["ref"].angle(tsum(t)))
            rows.append(row)
            return
        if strategy == "ramp" and kk == n_open:
            reference["ref"] = ramp_reference(w_hat, th_k, tsum(c))
        ref = reference["ref"]
        if ref is not None:
            e_t = ref.time_error(th_k, c)
            w_r = ref.speed(th_k)
            w_e = w_hat if schedule_on == "measured" else w_r
            u_ff = ref.feedforward(th_k, kff)
            u_new = law(e_t / err_unit, w_e, u_ff)
            row.update(time_error_s=e_t, reference_speed_rad_s=w_r, u_V=u_new, phase=1)
            if delay > 0:
                schedule(tsum(t) + delay, "output", u_new)
            else:
                row["current_before_A"], row["current_after_A"] = apply(u_new)
        rows.append(row)

    def on_sample(j: int) -> None:
        t_j = j * T_s
        ref = reference["ref"]
        closed = ref is not None
        theta_m = (0.0 if cap["n"] == 0 else pulse_angle(cap["n"])) + obs["w"] * (t_j - cap["stamp"])
        innov = theta_m - obs["th"]
        th_hat = obs["th"] + gains["observer_position_gain"] * innov
        w_hat = obs["w"] + gains["observer_velocity_gain_per_s"] * innov
        if closed:
            th_r = ref.angle(t_j)
            w_r = ref.speed(th_r)
            u_cmd = (ref.feedforward(th_r, kff) + gains["kp_V_per_rad"] * (th_r - th_hat)
                     + gains["kd_V_s_per_rad"] * (w_r - w_hat))
            u_new = clip(u_cmd)
        else:
            u_new = u_at(t_j)  # the open-loop ramp's value at the sample (the observer's model)
        with np.errstate(all="ignore"):  # a diverging observer is data: the loop stops with status 2
            pred = M @ np.array([th_hat, w_hat, u_new])
        obs["th"], obs["w"] = float(pred[0]), float(pred[1])
        i_b = i_now(u_at(tsum(t)))
        i_a = i_b
        if closed:
            if delay > 0:
                schedule(t_j + delay, "output", u_new)
            else:
                i_b, i_a = apply(u_new)
        e_theta = ref.angle(t_j) - theta if closed else math.nan
        samples.append((j, t_j, u_new, omega, e_theta, i_b, i_a, int(closed)))
        reference["closed"] = reference["closed"] or closed

    # ---- the loop ------------------------------------------------------------------------
    def rhs_for(theta0: float, t0: float):
        def rhs(tau, y):
            u_v = u_at(t0 + tau)
            if L_H is None:
                return [y[1], gain * u_v - damp * y[1] - d(theta0 + y[0]) / J]
            return [y[1], (k * y[2] - B * y[1] - d(theta0 + y[0])) / J, (u_v - R * y[2] - k * y[1]) / L_H]
        return rhs

    while True:
        if next_k > n_pulses or tsum(t) >= t_end:
            break
        if not (math.isfinite(omega) and math.isfinite(u_at(tsum(t)))
                and (update == "pulse" or (math.isfinite(obs["th"]) and math.isfinite(obs["w"])))):
            status, message = STATUS_NONFINITE, f"non-finite state before pulse {next_k}"
            break
        if tsum(t) - t_last_pulse > max_segment_s:  # also with sample instants in between
            status, message = STATUS_STALLED, f"pulse {next_k} not reached within {max_segment_s} s"
            break
        t_sched = min(queue[0][0] if queue else math.inf, t_end)
        if t_sched <= tsum(t):  # a scheduled instant now
            if not queue or queue[0][0] > t_end:
                break
            _, _, kind, payload = queue.pop(0)
            if kind == "output":
                before, after = apply(payload)
                outputs.append((tsum(t), payload, before, after))
            elif kind == "sample":
                on_sample(payload)
                schedule((payload + 1) * T_s, "sample", payload + 1)
            continue
        span = min(t_sched - tsum(t), max_segment_s)
        target = pulse_angle(next_k) - theta

        def hit(_tau, y, target=target):
            return y[0] - target

        hit.terminal, hit.direction = True, 1.0
        y0 = [0.0, omega] + ([current] if L_H is not None else [])
        sol = solve_ivp(rhs_for(theta, tsum(t)), (0.0, span), y0, method=method, rtol=rtol, atol=atol,
                        max_step=max_step, events=(hit,))
        nfev += int(sol.nfev)
        if sol.status == -1 or not np.all(np.isfinite(sol.y[:, -1])):
            status, message = STATUS_NONFINITE, f"solver failed before pulse {next_k}"
            break
        if len(sol.t_events[0]):
            tau_e = float(sol.t_events[0][0])
            yy = sol.y_events[0][0]
            if len(sol.t) >= 2 and sol.t[-2] < tau_e:
                # The event state comes from the dense output, less accurate than a step (the
                # current of the third-order plant: 4e-8 A against 2e-11 A at rtol 1e-12); so
                # step again from the last accepted point to the event time.
                fin = solve_ivp(rhs_for(theta, tsum(t)), (float(sol.t[-2]), tau_e), sol.y[:, -2], method=method,
                                rtol=rtol, atol=atol, max_step=max_step)
                nfev += int(fin.nfev)
                if fin.status == 0 and np.all(np.isfinite(fin.y[:, -1])):
                    yy = fin.y[:, -1]
            t = _pair_add(t, tau_e)
            theta, omega = pulse_angle(next_k), float(yy[1])
            current = float(yy[2]) if L_H is not None else current
            on_pulse(next_k)
            t_last_pulse = tsum(t)
            next_k += 1
            continue
        if span < t_sched - tsum(t):
            status, message = STATUS_STALLED, f"pulse {next_k} not reached within {max_segment_s} s"
            break
        # reached the scheduled instant: exactly there
        t = (t_sched, 0.0) if not queue or t_sched != queue[0][0] else (queue[0][0], 0.0)
        theta += float(sol.y[0, -1])
        omega = float(sol.y[1, -1])
        current = float(sol.y[2, -1]) if L_H is not None else current
        if t_sched >= t_end:
            break

    def col(name, dtype=float):
        return np.array([r[name] for r in rows], dtype=dtype)

    out: dict = {name: col(name) for name in ("t_s", "stamp_s", "theta_rad", "omega_rad_s", "current_before_A",
                                              "current_after_A", "u_V", "time_error_s",
                                              "speed_estimate_rad_s", "reference_speed_rad_s")}
    out["pulse"] = col("pulse", int)
    out["phase"] = col("phase", int)
    # e_θ = θ_r(t_k) − θ_k at the true pulse time, where a reference exists (docs/startup.md §2)
    ref_final = reference["ref"]
    e_theta = []
    for r in rows:
        if r["phase"] == 0 or ref_final is None:
            e_theta.append(math.nan)
        elif update == "pulse":
            e_theta.append(ref_final.prof.angle_advance(r["theta_rad"] - ref_final.theta_a,
                                                        -(r["time_error_s"] + (r["stamp_s"] - r["t_s"])),
                                                        lowest_rad=0.0))  # not before the anchor
        else:
            e_theta.append(ref_final.angle(r["t_s"]) - r["theta_rad"])
    out["position_error_rad"] = np.array(e_theta, dtype=float)
    out["output_t_s"] = np.array([o[0] for o in outputs], dtype=float)
    out["output_u_V"] = np.array([o[1] for o in outputs], dtype=float)
    out["output_current_before_A"] = np.array([o[2] for o in outputs], dtype=float)
    out["output_current_after_A"] = np.array([o[3] for o in outputs], dtype=float)
    if update == "sample":
        arr = np.array(samples, dtype=float).reshape(-1, 8)
        out.update(sample=arr[:, 0].astype(int), sample_t_s=arr[:, 1], sample_u_V=arr[:, 2],
                   sample_omega_rad_s=arr[:, 3], sample_position_error_rad=arr[:, 4],
                   sample_current_before_A=arr[:, 5], sample_current_after_A=arr[:, 6],
                   sample_phase=arr[:, 7].astype(int))
    out.update(status=status, message=message, n_rhs_evals=nfev, target_speed_rad_s=w_star,
               dtheta_rad=dtheta)
    return out
