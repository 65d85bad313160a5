"""Independent scipy reference of the time-driven, observer-based baseline (numpy + scipy only).

An oracle for the :class:`~edcjax.loops.TimeDriven` loop (:mod:`edcjax.timedriven`) with an
:class:`~edcjax.observer.ObserverPD`: it imports nothing from ``edcjax`` or ``jax`` and
shares no code with the JAX path (not even with :mod:`edcjax.reference`). It favours
clarity and accuracy over speed.

Plant
-----
Eq. (1) of the paper in the time domain, with absolute θ and ω::

    dθ/dt = ω
    dω/dt = ( −(k²/R + B) ω + (k/R) u − d(θ) ) / J

integrated with :func:`scipy.integrate.solve_ivp` (DOP853, rtol 1e-11) over each sample
period [t_k, t_k + T_s] with u held. Every encoder pulse θ = n Δθ, Δθ = 2π/PPR, is a
terminal event (the integration restarts at it), so each pulse is located to solver
accuracy and time-stamped; the stamp is optionally rounded down to a multiple of the
timer resolution.

Controller (section 4 of the paper; our design, see :mod:`edcjax.observer` for the why)
-------------------------------------------------------------------------------------
At each sample instant t_k, with n pulses counted, the last one stamped t_p:

* measured position  θ_m = n Δθ + ω̂⁻ (t_k − t_p)
* correction         θ̂ = θ̂⁻ + ℓ_θ (θ_m − θ̂⁻),  ω̂ = ω̂⁻ + ℓ_ω (θ_m − θ̂⁻)
* control            u_k = K_ff ω_r + K_p (ω_r t_k − θ̂) + K_d (ω_r − ω̂)
* prediction         (θ̂⁻, ω̂⁻)(t_{k+1}) = expm(A_c T_s) applied to (θ̂, ω̂, u_k), with
  A_c the continuous model dθ/dt = ω, dω/dt = −a ω + b u of the nominal motor (the
  ``baseline.model`` table, default the ``motor`` table), a = (k²/R + B)/J, b = k/(R J).

At t_0 = 0: θ = 0 (pulse 0, stamped at 0), ω = ω_0, θ̂⁻ = 0, ω̂⁻ = ω_r.

Real-time effects (lecture 6; optional spec keys)
-------------------------------------------------
* ``baseline.delay_s`` τ (0 ≤ τ < T_s): the u computed at t_k acts from t_k + τ: each
  sample period is integrated as two solve_ivp segments, [t_k, t_k + τ] with the old u
  and [t_k + τ, t_{k+1}] with the new one (the observer still predicts with u_k over
  the whole period: the delay is not modelled by the controller).
* ``motor.inductance_H`` L: third-order motor, state (θ, ω, i), di/dt = (u − R i − kω)/L,
  dω/dt = (k i − B ω − d)/J; i(0) = (u_0 − k ω_0)/R.
* ``baseline.voltage_limit_V``: u saturated at ±limit; the observer predicts with the
  applied voltage (the PD has no integrator, so there is nothing to wind up).
* ``baseline.slot_errors_rad`` (PPR values): pulse n occurs at θ = nΔθ + ε_{n mod PPR};
  the observer still assumes nΔθ.

* ``baseline.timing`` (issue 20: ``execution_sequence_s``, ``policy``, ``fixed_delay_s``,
  ``overrun``, ``tasks``, ``priority``, ``held_state``) and the baseline encoder's
  ``clock_drift_ppm``, ``timer_wrap_s``, ``missed_pulses``, ``spurious_pulses``,
  ``pulse_check_window``: :func:`_simulate_timed_baseline` (docs/timing.md §1–§6), with
  its own scheduler (:class:`_HigherPriorityLoad`, a different algorithm from
  :mod:`edcjax.reference`'s).

Example
-------
>>> spec = {"reference": {"speed_rad_s": 388.0}, "simulation": {"n_samples": 20}}
>>> res = simulate_timedriven_reference(spec)
>>> res.status, len(res.sample), bool(abs(res.position_error_rad).max() < 1e-9)
(0, 20, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import expm

__all__ = ["TimeDrivenReferenceResult", "disturbance_function", "simulate_timedriven_reference"]

STATUS_OK, STATUS_STALLED, STATUS_NONFINITE = 0, 1, 2

_MOTOR = {
    "inertia_kgm2": 1.83e-4,
    "torque_constant_Nm_per_A": 0.028,
    "resistance_ohm": 1.0,
    "damping_Nms_per_rad": 3.0e-5,
}
_BASELINE = {
    "ppr": 12,
    "sample_period_s": 0.004,
    "timer_resolution_s": 0.0,
    # Pole placement at T_s = 4 ms (edcjax.observer): controller ω_n = 8 rad/s, ζ = 0.7;
    # observer ω_n = 60 rad/s, ζ = 0.7. Re-derived here from the closed forms below.
    "observer_position_gain": None,
    "observer_velocity_gain_per_s": None,
    "kp_V_per_rad": None,
    "kd_V_s_per_rad": None,
}


@dataclass
class TimeDrivenReferenceResult:
    """Per-sample trace (rows k = 1 … n_samples, shorter after a failure) and summary."""

    sample: np.ndarray
    t_s: np.ndarray
    position_error_rad: np.ndarray  # ω_r t_k − θ(t_k)
    omega_rad_s: np.ndarray
    u_V: np.ndarray  # computed at t_k, held over [t_k, t_{k+1})
    estimated_position_error_rad: np.ndarray  # ω_r t_k − θ̂
    estimated_omega_rad_s: np.ndarray
    pulse_count: np.ndarray
    last_pulse_time_s: np.ndarray
    pulse_times_s: np.ndarray  # every pulse's exact (unquantised) time, pulses 1, 2, …
    deviation_rad: float = math.nan
    mean_position_error_rad: float = math.nan
    status: int = STATUS_OK
    status_message: str = "ok"
    extras: dict = field(default_factory=dict)


def _motor(table: dict | None) -> tuple[float, float, float, float]:
    m = {**_MOTOR, **(table or {})}
    return tuple(float(m[k]) for k in _MOTOR)


def _edge(x: float, shape: str) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if shape == "quintic":
        return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
    if shape == "cosine":
        return 0.5 - 0.5 * math.cos(math.pi * x)
    if shape == "linear":
        return x
    raise ValueError(f"unknown edge_shape {shape!r}")


def disturbance_function(spec: dict):
    """(d(θ) [N·m], narrowest sheet feature [rad]) from ``spec["disturbance"]`` (docs/modelling.md §6)."""
    d = spec.get("disturbance", {}) or {}
    speed = float(spec["reference"]["speed_rad_s"])
    load = float(d.get("load_Nm", 0.0))
    sines = []
    for s in d.get("sine", []) or []:
        nu = s["freq_rad_per_rad"] if "freq_rad_per_rad" in s else 2 * math.pi * s["freq_cycles_per_rad"]
        sines.append((float(s["amplitude_Nm"]), float(nu), float(s.get("phase_rad", 0.0))))
    sheets, narrowest = [], math.inf
    for s in d.get("sheets", []) or []:
        pitch = speed * 60.0 / float(s["pages_per_min"])
        sheets.append((
            float(s["torque_Nm"]), pitch, float(s.get("first_sheet_rad", 0.0)),
            float(s["nip_length_rad"]), float(s["entry_width_rad"]), float(s["exit_width_rad"]),
            s.get("edge_shape", "quintic"),
        ))
        narrowest = min(narrowest, float(s["entry_width_rad"]), float(s["exit_width_rad"]))

    def torque(theta: float) -> float:
        total = load
        for amp, nu, ph in sines:
            total += amp * math.sin(nu * theta + ph)
        for tq, pitch, first, length, w_in, w_out, shape in sheets:
            # Ramps centred on the nominal edges (sheet j's leading edge at first + j·pitch,
            # trailing edge `length` later); the train starts with sheet 0's entry ramp at
            # first − w_in/2, which may lie before θ = 0.
            start = theta - first + 0.5 * w_in
            if start < 0.0:
                continue
            x = start % pitch - 0.5 * w_in  # from the current sheet's leading edge
            total += tq * _edge((x + 0.5 * w_in) / w_in, shape) * (
                1.0 - _edge((x - length + 0.5 * w_out) / w_out, shape))
        return total

    return torque, narrowest


def _design_gains(model, T: float) -> dict:
    """The default gains by pole placement, via characteristic-polynomial matching.

    Controller: det(zI − Φ + Γ K) = z² + c₁ z + c₀; observer: det(zI − (I − L C)Φ) likewise.
    Both are linear in the gains for this 2-state model, so each is a 2×2 solve.
    """
    J, k, R, B = model
    a, b = (k * k / R + B) / J, k / (R * J)
    E = math.exp(-a * T)
    p1 = (1 - E) / a
    p2 = (T - p1) / a
    Phi = np.array([[1.0, p1], [0.0, E]])
    G = b * np.array([p2, p1])

    def target(wn, zeta):
        r = math.exp(-zeta * wn * T)
        return -2 * r * math.cos(wn * math.sqrt(1 - zeta * zeta) * T), r * r

    def charpoly(M):
        return -np.trace(M), np.linalg.det(M)

    def solve(build, c):
        base = np.array(charpoly(build(0.0, 0.0)))
        cols = [np.array(charpoly(build(1.0, 0.0))) - base, np.array(charpoly(build(0.0, 1.0))) - base]
        # charpoly is affine in each gain for these rank-one updates
        return np.linalg.solve(np.column_stack(cols), np.array(c) - base)

    kp, kd = solve(lambda x, y: Phi - np.outer(G, [x, y]), target(8.0, 0.7))
    l1, l2 = solve(lambda x, y: (np.eye(2) - np.outer([x, y], [1.0, 0.0])) @ Phi, target(60.0, 0.7))
    return {"kp_V_per_rad": kp, "kd_V_s_per_rad": kd,
            "observer_position_gain": l1, "observer_velocity_gain_per_s": l2}


def _observer_design(bl: dict, model, T: float) -> tuple[dict, np.ndarray]:
    """The baseline's gains and the observer's prediction over one sample period.

    Gains: the pole placement of :func:`_design_gains` for ``model`` (J, k, R, B) at the
    sample period T, each replaced by the ``bl`` (baseline table) value where one is given.
    Prediction: M = expm(A_c T) on (θ, ω, u) with u held, A_c the model's dθ/dt = ω,
    dω/dt = −a ω + b u, a = (k²/R + B)/J, b = k/(R J).
    """
    gains = _design_gains(model, T)
    for name in gains:
        if bl.get(name) is not None:
            gains[name] = float(bl[name])
    Jm, km, Rm, Bm = model
    am, bm = (km * km / Rm + Bm) / Jm, km / (Rm * Jm)
    M = expm(np.array([[0.0, 1.0, 0.0], [0.0, -am, bm], [0.0, 0.0, 0.0]]) * T)
    return gains, M


def simulate_timedriven_reference(
    spec: dict,
    *,
    rtol: float = 1e-11,
    atol: float = 1e-12,
    method: str = "DOP853",
) -> TimeDrivenReferenceResult:
    """Simulate the baseline described by ``spec``.

    The spec is the one the JAX path reads with its own builder (:mod:`edcjax.builder`)::

        simulate(scenario_from_spec(spec, "baseline"), loop_from_spec(spec, "baseline"),
                 window_from_spec(spec, "baseline"))

    ``simulation.n_samples`` sample periods are simulated; the summary covers samples
    k > ``simulation.settle_samples`` (``saturated_fraction`` in ``extras`` too).

    With ``baseline.timing`` (execution-time sequence, policy, tasks, overrun) or the
    baseline encoder's ``clock_drift_ppm``, ``timer_wrap_s``, ``missed_pulses``,
    ``spurious_pulses`` or ``pulse_check_window``, :func:`_simulate_timed_baseline` runs
    instead (issue 20); ``extras["updates"]`` and ``extras["timing"]`` then hold the
    per-update delays and the overrun/skip/fault counts.
    """
    if _has_timing(spec.get("baseline", {}) or {}):
        return _simulate_timed_baseline(spec, rtol=rtol, atol=atol, method=method)
    J, k, R, B = _motor(spec.get("motor"))
    speed = float(spec["reference"]["speed_rad_s"])
    bl = {**_BASELINE, **(spec.get("baseline", {}) or {})}
    model = _motor(bl.get("model", spec.get("motor")))
    T = float(bl["sample_period_s"])
    res_t = float(bl["timer_resolution_s"])
    ppr = int(bl["ppr"])
    dth = 2 * math.pi / ppr
    gains, M = _observer_design(bl, model, T)
    l1, l2 = gains["observer_position_gain"], gains["observer_velocity_gain_per_s"]
    kp, kd = gains["kp_V_per_rad"], gains["kd_V_s_per_rad"]
    kff = bl.get("feedforward_gain_V_s_per_rad")
    kff = k + B * R / k if kff is None else float(kff)  # eq. (6), the plant's own
    u_ff = kff * speed

    sim = spec.get("simulation", {}) or {}
    n_samples = int(sim["n_samples"])
    settle = int(sim.get("settle_samples", 0))
    w_min = float(sim.get("min_speed_fraction", 0.1)) * speed
    w0 = sim.get("initial_speed_rad_s")
    w0 = speed if w0 is None else float(w0)

    dist, narrowest = disturbance_function(spec)
    max_step = 0.25 * narrowest / speed if math.isfinite(narrowest) else math.inf

    damp, gain = (k * k / R + B) / J, (k / R) / J
    motor_tab = spec.get("motor", {}) or {}
    L_H = motor_tab.get("inductance_H")
    L_H = None if L_H is None else float(L_H)
    delay = float(bl.get("delay_s", 0.0) or 0.0)
    if not (0.0 <= delay < T):
        raise ValueError(f"baseline.delay_s must be in [0, T_s), got {delay}")
    vlim = bl.get("voltage_limit_V")
    vlim = None if vlim is None else float(vlim)
    eps = bl.get("slot_errors_rad")
    eps = [0.0] * ppr if eps is None else [float(v) for v in eps]

    # t_0: pulse 0 at θ = 0, t = 0; observer on the reference.
    theta, omega = 0.0, w0
    n, stamp = 0, 0.0
    th_pr, w_pr = 0.0, speed
    n_sat = 0

    def control(t, th_pr, w_pr, n, stamp):
        theta_m = n * dth + w_pr * (t - stamp)
        innov = theta_m - th_pr
        th_hat, w_hat = th_pr + l1 * innov, w_pr + l2 * innov
        u_cmd = u_ff + kp * (speed * t - th_hat) + kd * (speed - w_hat)
        u = u_cmd if vlim is None else min(max(u_cmd, -vlim), vlim)
        pred = M @ np.array([th_hat, w_hat, u])  # the observer predicts with the applied u
        return u, th_hat, w_hat, pred[0], pred[1], u != u_cmd

    u, _, _, th_pr, w_pr, _ = control(0.0, th_pr, w_pr, n, stamp)
    # Third-order motor: the current starts where the 2nd-order model has it, (u − kω)/R.
    current = (u - k * omega) / R
    u_old = u
    rows, pulse_times = [], []
    status, message = STATUS_OK, "ok"
    for kk in range(1, n_samples + 1):
        t_start = (kk - 1) * T
        t_end = kk * T
        # Local angle φ = θ − θ(t_k), so the tolerances act on small numbers.
        y = [0.0, omega] + ([current] if L_H is not None else [])

        def make_rhs(volt, theta0=theta):
            if L_H is None:
                accel_u = gain * volt
                return lambda _t, yy: [yy[1], accel_u - damp * yy[1] - dist(theta0 + yy[0]) / J]
            return lambda _t, yy: [yy[1], (k * yy[2] - B * yy[1] - dist(theta0 + yy[0])) / J,
                                   (volt - R * yy[2] - k * yy[1]) / L_H]

        def stall(_t, yy):
            return yy[1] - w_min

        stall.terminal, stall.direction = True, -1.0
        failed = False
        # Two segments with a computational delay: [0, τ] the old u, [τ, T_s] the new one.
        segments = [(0.0, delay, u_old), (delay, T, u)] if delay > 0 else [(0.0, T, u)]
        for seg_lo, seg_hi, volt in segments:
            rhs = make_rhs(volt)
            tau = seg_lo
            while True:
                target = (n + 1) * dth + eps[(n + 1) % ppr] - theta

                def pulse(_t, yy, target=target):
                    return yy[0] - target

                pulse.terminal, pulse.direction = True, 1.0
                sol = solve_ivp(rhs, (tau, seg_hi), y, method=method, rtol=rtol, atol=atol,
                                max_step=max_step, events=(pulse, stall))
                if sol.status == -1 or not np.all(np.isfinite(sol.y[:, -1])):
                    status, message, failed = STATUS_NONFINITE, f"solver failed in sample {kk}", True
                    break
                if len(sol.t_events[1]):
                    status, message, failed = STATUS_STALLED, f"speed below {w_min:.6g} rad/s in sample {kk}", True
                    break
                if len(sol.t_events[0]):
                    tau = float(sol.t_events[0][0])
                    y = [target] + [float(v) for v in sol.y_events[0][0][1:]]
                    n += 1
                    t_p = t_start + tau
                    pulse_times.append(t_p)
                    stamp = math.floor(t_p / res_t) * res_t if res_t > 0 else t_p
                    continue
                y = [float(v) for v in sol.y[:, -1]]
                break
            if failed:
                break
        if failed:
            break
        theta, omega = theta + y[0], y[1]
        current = y[2] if L_H is not None else (u - k * omega) / R
        u_old = u
        u, th_hat, w_hat, th_pr, w_pr, sat = control(t_end, th_pr, w_pr, n, stamp)
        n_sat += int(sat and kk > settle)
        rows.append((kk, t_end, speed * t_end - theta, omega, u, speed * t_end - th_hat, w_hat, n, stamp))

    arr = np.array(rows, dtype=float).reshape(-1, 9)
    e = arr[:, 2]
    window = arr[:, 0] > settle
    dev = mean = math.nan
    if status == STATUS_OK and window.any():
        mean = float(np.mean(e[window]))
        dev = float(np.max(np.abs(e[window] - mean)))
    return TimeDrivenReferenceResult(
        sample=arr[:, 0].astype(int),
        t_s=arr[:, 1],
        position_error_rad=e,
        omega_rad_s=arr[:, 3],
        u_V=arr[:, 4],
        estimated_position_error_rad=arr[:, 5],
        estimated_omega_rad_s=arr[:, 6],
        pulse_count=arr[:, 7].astype(int),
        last_pulse_time_s=arr[:, 8],
        pulse_times_s=np.array(pulse_times),
        deviation_rad=dev,
        mean_position_error_rad=mean,
        status=status,
        status_message=message,
        extras={"gains": gains, "u_ff_V": u_ff,
                "saturated_fraction": n_sat / max(int(window.sum()), 1)},
    )


# ---------------------------------------------------------------------------------------------
# Update timing, clock and pulse faults of the baseline (issue 20; docs/timing.md §1–§6)
# ---------------------------------------------------------------------------------------------
_TIMING_KEYS = ("execution_sequence_s", "policy", "fixed_delay_s", "overrun", "tasks", "priority",
                "held_state")
_CLOCK_KEYS = ("clock_drift_ppm", "timer_wrap_s", "missed_pulses", "spurious_pulses", "pulse_check_window")


def _has_timing(bl: dict) -> bool:
    return bl.get("timing") is not None or any(bl.get(key) not in (None, [], (), 0, 0.0)
                                               for key in _CLOCK_KEYS)


class _HigherPriorityLoad:
    """The preempting tasks' demand, written as the two formulas of docs/timing.md §2.

    Deliberately not the release-by-release walk of :mod:`edcjax.reference` (whose loop this
    module shares no code with): here the backlog is Reich's formula over the release list,
    W(s) = max(0, max over releases r ≤ s of [A[r, s] − (s − r)]) with A the work released
    in the closed interval, and the finish time is the response-time fixed point
    f = s + W(s) + C + A(s, f) (releases strictly inside (s, f)), iterated upwards from
    f = s + W(s) + C, which converges to the least solution when the load is < 1.
    """

    def __init__(self, tasks: list[dict], isr_priority):
        self.tasks = [(t["offset_s"], t["period_s"], t["execution_time_s"]) for t in tasks
                      if t["priority"] < isr_priority]
        self.horizon = -1.0
        self.r = np.zeros(0)
        self.c = np.zeros(0)

    def _cover(self, t: float) -> None:
        if t <= self.horizon:
            return
        self.horizon = max(2.0 * t, 1e-3)
        times, works = [], []
        for offset, period, work in self.tasks:
            n = np.arange(int(math.floor((self.horizon - offset) / period)) + 1)
            times.append(offset + n * period)
            works.append(np.full(n.size, work))
        if times:
            self.r = np.concatenate(times)
            order = np.argsort(self.r, kind="stable")
            self.r, self.c = self.r[order], np.concatenate(works)[order]
        self.cum = np.concatenate([[0.0], np.cumsum(self.c)])  # cum[i] = work of releases < i

    def backlog(self, s: float) -> float:
        self._cover(s)
        m = int(np.searchsorted(self.r, s, side="right"))  # releases at ≤ s
        if m == 0:
            return 0.0
        demand = (self.cum[m] - self.cum[:m]) - (s - self.r[:m])
        return max(0.0, float(demand.max()))

    def released(self, lo: float, hi: float) -> float:
        """Work released in the open interval (lo, hi)."""
        self._cover(hi)
        i = int(np.searchsorted(self.r, lo, side="right"))
        j = int(np.searchsorted(self.r, hi, side="left"))
        return float(self.cum[j] - self.cum[i]) if j > i else 0.0

    def finish(self, s: float, work: float) -> float:
        if not self.tasks:
            return s + work
        base = s + self.backlog(s) + work
        f = base
        for _ in range(100000):
            f_new = base + self.released(s, f)
            if f_new == f:
                return f
            f = f_new
        raise RuntimeError("response-time iteration did not converge")


def _baseline_timing(bl: dict) -> dict:
    """The validated ``baseline.timing`` and encoder clock/fault keys."""
    tab = bl.get("timing") or {}
    bad = set(tab) - set(_TIMING_KEYS)
    if bad:
        raise ValueError(f"baseline.timing: unknown key(s) {sorted(bad)}")
    seq = [float(v) for v in np.atleast_1d(np.asarray(tab.get("execution_sequence_s", [0.0]), dtype=float))]
    if not seq or min(seq) < 0 or not all(math.isfinite(v) for v in seq):
        raise ValueError("baseline.timing.execution_sequence_s must be non-empty, finite and >= 0")
    policy = tab.get("policy", "asap")
    if policy not in ("asap", "fixed"):
        raise ValueError(f"baseline.timing.policy must be asap or fixed, got {policy!r}")
    fixed = tab.get("fixed_delay_s")
    if policy == "fixed" and (fixed is None or not float(fixed) >= 0):
        raise ValueError("baseline.timing.policy fixed needs fixed_delay_s >= 0")
    overrun = tab.get("overrun", "skip")
    if overrun not in ("skip", "abort", "queue"):
        raise ValueError(f"baseline.timing.overrun must be skip, abort or queue, got {overrun!r}")
    tasks = []
    for i, t in enumerate(tab.get("tasks", []) or []):
        missing = [key for key in ("period_s", "execution_time_s", "priority") if key not in t]
        if missing:
            raise ValueError(f"baseline.timing.tasks[{i}] needs {', '.join(missing)}")
        tasks.append({"offset_s": float(t.get("offset_s", 0.0)), "period_s": float(t["period_s"]),
                      "execution_time_s": float(t["execution_time_s"]), "priority": int(t["priority"])})
    prio = tab.get("priority")
    if tasks and prio is None:
        raise ValueError("baseline.timing.priority (the ISR's) is needed with tasks")
    if any(t["period_s"] <= 0 or t["execution_time_s"] < 0 or t["offset_s"] < 0 for t in tasks):
        raise ValueError("baseline.timing.tasks: period_s > 0, execution_time_s >= 0, offset_s >= 0")
    load = _HigherPriorityLoad(tasks, int(prio) if prio is not None else 0)
    if sum(c / p for _, p, c in load.tasks) >= 1.0:
        raise ValueError("baseline.timing.tasks: the tasks preempting the ISR use >= 100 % of the CPU")
    window = bl.get("pulse_check_window")
    if window is not None:
        window = (float(window[0]), float(window[1]))
        if not 0.0 < window[0] < window[1]:
            raise ValueError(f"baseline.pulse_check_window needs 0 < lo < hi, got {window}")
    wrap = bl.get("timer_wrap_s")
    if wrap is not None and not float(wrap) > 0:
        raise ValueError(f"baseline.timer_wrap_s must be > 0, got {wrap}")
    spurious = {}
    for k, alpha in bl.get("spurious_pulses", []) or []:
        if not (int(k) == k and k >= 0 and 0.0 < float(alpha) < 1.0):
            raise ValueError(f"baseline.spurious_pulses: (k >= 0, 0 < alpha < 1), got {(k, alpha)}")
        spurious[int(k)] = float(alpha)
    held = tab.get("held_state", "tracking_error")
    if held not in ("tracking_error", "absolute"):
        raise ValueError(f"baseline.timing.held_state must be tracking_error or absolute, got {held!r}")
    return {"seq": seq, "policy": policy, "fixed": None if fixed is None else float(fixed),
            "held": held,
            "overrun": overrun, "load": load, "window": window,
            "wrap": None if wrap is None else float(wrap),
            "drift": float(bl.get("clock_drift_ppm", 0.0) or 0.0) * 1e-6,
            "missed": {int(k) for k in bl.get("missed_pulses", []) or []}, "spurious": spurious}


def _simulate_timed_baseline(spec: dict, *, rtol: float, atol: float, method: str):
    """The baseline with update timing, clock and pulse faults (docs/timing.md §1–§6).

    Updates are the samples k = 1 … n, released at the true instants k·T_s / (1 + ρ·10⁻⁶)
    (the sample clock is the controller's). Update k's job (execution time
    C_k = v[(k − 1) mod m], preempted by the higher-priority tasks of
    :class:`_HigherPriorityLoad`) reads its measurement at the release (count n, stamp t_p,
    controller time k·T_s) and, at its finish, corrects and predicts the observer with it
    and computes u_k; u_k acts from a_k = f_k (``asap``) or max(t_k + D, f_k) (``fixed``).
    A release while a job runs is skipped, kills the running job (``abort``) or waits
    (``queue``, one slot; a further release is lost). A sample whose update produces no
    law step leaves the observer's state as it was, read (``baseline.timing.held_state``)
    as the estimated tracking error ω_r t − θ̂⁻ and ω̂⁻ (``"tracking_error"``, default: θ̂⁻
    moves on with the reference, ω_r T_s per sample without a step) or as the absolute
    prediction θ̂⁻, ω̂⁻ made for an earlier sample (``"absolute"``: stale by ω T_s, a large
    innovation at the next step). An update overruns iff its finish lies after the next
    sample instant (after the last sample: the instant of sample n + 1). The time line is
    cut at every release, finish and output instant and at every encoder event (terminal
    solver events), so the voltage switches are exact.

    The encoder (its own, PPR of the baseline): true pulse n at nΔθ + ε_(n mod PPR) is
    missed if n ∈ missed_pulses; a spurious event lies at θ_q + α(θ_{q+1} − θ_q) after true
    pulse q (θ_0 = 0). Every event is captured by hardware: stamped on the controller clock
    c = (1 + ρ·10⁻⁶)·t, floored to the timer resolution, seen modulo the wrap W and unwrapped
    by adding (seen − seen_prev) mod W over consecutive events; the plausibility window on
    the interval since the last accepted event rejects it (no count, no new stamp), counts
    round(Δm/T_e), or counts 1. The reported e_θ = ω_r t − θ(t) at the true sample instant.
    """
    J, k, R, B = _motor(spec.get("motor"))
    speed = float(spec["reference"]["speed_rad_s"])
    bl = {**_BASELINE, **(spec.get("baseline", {}) or {})}
    if bl.get("delay_s") and bl.get("timing") is not None:
        raise ValueError("baseline.timing and baseline.delay_s are exclusive")
    tm = _baseline_timing(bl)
    if bl.get("timing") is None:  # the plain delay as a constant execution time
        tm["seq"] = [float(bl.get("delay_s", 0.0) or 0.0)]
    model = _motor(bl.get("model", spec.get("motor")))
    T = float(bl["sample_period_s"])
    res_t = float(bl["timer_resolution_s"])
    ppr = int(bl["ppr"])
    dth = 2 * math.pi / ppr
    t_e = dth / speed
    gains, M = _observer_design(bl, model, T)
    l1, l2 = gains["observer_position_gain"], gains["observer_velocity_gain_per_s"]
    kp, kd = gains["kp_V_per_rad"], gains["kd_V_s_per_rad"]
    kff = bl.get("feedforward_gain_V_s_per_rad")
    kff = k + B * R / k if kff is None else float(kff)
    u_ff = kff * speed
    sim = spec.get("simulation", {}) or {}
    n_samples = int(sim["n_samples"])
    settle = int(sim.get("settle_samples", 0))
    w_min = float(sim.get("min_speed_fraction", 0.1)) * speed
    w0 = sim.get("initial_speed_rad_s")
    w0 = speed if w0 is None else float(w0)
    dist, narrowest = disturbance_function(spec)
    max_step = 0.25 * narrowest / speed if math.isfinite(narrowest) else math.inf
    damp, gain = (k * k / R + B) / J, (k / R) / J
    L_H = (spec.get("motor", {}) or {}).get("inductance_H")
    L_H = None if L_H is None else float(L_H)
    vlim = bl.get("voltage_limit_V")
    vlim = None if vlim is None else float(vlim)
    eps = bl.get("slot_errors_rad")
    eps = [0.0] * ppr if eps is None else [float(v) for v in eps]
    rho, wrap, window = tm["drift"], tm["wrap"], tm["window"]

    def pulse_angle(q: int) -> float:
        return 0.0 if q == 0 else q * dth + eps[q % ppr]

    obs = {"th": 0.0, "w": speed}  # the observer's prediction for the next sample

    def control(t_c, n_c, stamp):
        theta_m = n_c * dth + obs["w"] * (t_c - stamp)
        innov = theta_m - obs["th"]
        th_hat, w_hat = obs["th"] + l1 * innov, obs["w"] + l2 * innov
        u_cmd = u_ff + kp * (speed * t_c - th_hat) + kd * (speed - w_hat)
        u = u_cmd if vlim is None else min(max(u_cmd, -vlim), vlim)
        pred = M @ np.array([th_hat, w_hat, u])
        obs["th"], obs["w"] = float(pred[0]), float(pred[1])
        return u, th_hat, w_hat, u != u_cmd

    # plant and time
    theta, omega, t_now = 0.0, w0, 0.0
    u_applied = control(0.0, 0, 0.0)[0]
    current = (u_applied - k * omega) / R
    # encoder capture
    cap = {"n": 0, "stamp": 0.0, "t_m": 0.0, "seen": 0.0, "acc": 0.0}
    true_next = 1  # the next true pulse
    spur_done: set[int] = set()
    stats = {"missed_pulses": 0, "spurious_pulses": 0, "rejected_pulses": 0, "corrected_pulses": 0,
             "late_outputs": 0}
    pulse_times = []
    rows: list[list] = []
    jobs: list[dict] = []
    events: list = []  # (time, order, kind, payload), kept sorted
    order = [0]
    cpu = {"run": None, "wait": None}
    n_sat = 0
    status, message = STATUS_OK, "ok"

    def schedule(time, kind, payload):
        order[0] += 1
        events.append((time, order[0], kind, payload))
        events.sort(key=lambda e: (e[0], e[1]))

    def begin(job, s):
        job["s"] = s
        job["f"] = tm["load"].finish(s, job["C"])
        cpu["run"] = job
        schedule(job["f"], "finish", job)

    last_step = [0]  # the sample of the last law step (0: the initial one at t = 0)

    def complete(job):
        nonlocal n_sat
        if tm["held"] == "tracking_error":
            # The samples since the last law step ran none: the observer's state held as the
            # estimated tracking error ω_r t − θ̂⁻ (and ω̂⁻), i.e. θ̂⁻ moves with the reference.
            obs["th"] += speed * T * (job["k"] - last_step[0] - 1)
        last_step[0] = job["k"]
        u, th_hat, w_hat, sat = control(job["t_c"], job["n"], job["stamp"])
        job.update(u=u, fate="output")
        row = rows[job["k"] - 1]
        row[4], row[5], row[6] = u, speed * job["t_c"] - th_hat, w_hat
        n_sat += int(sat and job["k"] > settle)
        due = job["f"]
        if tm["policy"] == "fixed":
            due = job["t"] + tm["fixed"]
            if job["f"] > due:
                stats["late_outputs"] += 1
                due = job["f"]
        job["a"] = due
        schedule(due, "output", job)
        cpu["run"] = None
        if cpu["wait"] is not None:
            nxt, cpu["wait"] = cpu["wait"], None
            begin(nxt, job["f"])

    def release(kk, t_true):
        job = {"k": kk, "t": t_true, "t_c": kk * T, "C": tm["seq"][(kk - 1) % len(tm["seq"])],
               "n": cap["n"], "stamp": cap["stamp"], "s": None, "f": None, "a": None, "fate": "running"}
        jobs.append(job)
        if cpu["run"] is not None:
            if tm["overrun"] == "skip":
                job["fate"] = "skipped"
                return
            if tm["overrun"] == "abort":
                cpu["run"]["fate"] = "aborted"
                events[:] = [e for e in events if e[3] is not cpu["run"]]
                cpu["run"] = None
            else:
                if cpu["wait"] is None:
                    cpu["wait"] = job
                    job["fate"] = "waiting"
                else:
                    job["fate"] = "lost"
                return
        begin(job, t_true)

    def arrive(t_p, spurious):
        c = t_p * (1.0 + rho)
        stamp = math.floor(c / res_t) * res_t if res_t > 0 else c
        if wrap is not None:
            seen = math.fmod(stamp, wrap)
            cap["t_m"] += (seen - cap["seen"]) % wrap
            cap["seen"] = seen
        else:
            cap["t_m"] = stamp
        stats["spurious_pulses"] += int(spurious)
        if window is not None:
            dm = cap["t_m"] - cap["acc"]
            if dm < window[0] * t_e:
                stats["rejected_pulses"] += 1
                return
            if dm > window[1] * t_e:
                # corrected_pulses: the pulses the detection assumed missed, round(Δm/T_e) − 1
                stats["corrected_pulses"] += round(dm / t_e) - 1
                cap["n"] += round(dm / t_e)
            else:
                cap["n"] += 1
            cap["acc"] = cap["t_m"]
        else:
            cap["n"] += 1
        cap["stamp"] = cap["t_m"]

    def rhs_for(volt, theta0):
        if L_H is None:
            accel_u = gain * volt
            return lambda _t, yy: [yy[1], accel_u - damp * yy[1] - dist(theta0 + yy[0]) / J]
        return lambda _t, yy: [yy[1], (k * yy[2] - B * yy[1] - dist(theta0 + yy[0])) / J,
                               (volt - R * yy[2] - k * yy[1]) / L_H]

    def stall(_t, yy):
        return yy[1] - w_min

    stall.terminal, stall.direction = True, -1.0
    schedule(1 * T / (1.0 + rho), "sample", 1)
    done = False
    while not done:
        t_ev, _, kind, payload = events[0]
        # integrate [t_now, t_ev] with the applied voltage, stopping at every encoder event
        while t_ev > t_now:
            q = true_next - 1  # the interval after true pulse q
            spur = q in tm["spurious"] and q not in spur_done
            lo_a = pulse_angle(q)
            target = (lo_a + tm["spurious"][q] * (pulse_angle(q + 1) - lo_a) if spur
                      else pulse_angle(true_next)) - theta

            def hit(_t, yy, target=target):
                return yy[0] - target

            hit.terminal, hit.direction = True, 1.0
            y = [0.0, omega] + ([current] if L_H is not None else [])
            sol = solve_ivp(rhs_for(u_applied, theta), (0.0, t_ev - t_now), y, method=method,
                            rtol=rtol, atol=atol, max_step=max_step, events=(hit, stall))
            if sol.status == -1 or not np.all(np.isfinite(sol.y[:, -1])):
                status, message = STATUS_NONFINITE, f"solver failed before t = {t_ev:.6g} s"
                break
            if len(sol.t_events[1]):
                status, message = STATUS_STALLED, f"speed below {w_min:.6g} rad/s before t = {t_ev:.6g} s"
                break
            if len(sol.t_events[0]):
                yy = sol.y_events[0][0]
                t_now += float(sol.t_events[0][0])
                theta += target
                omega = float(yy[1])
                current = float(yy[2]) if L_H is not None else current
                if spur:
                    spur_done.add(q)
                    arrive(t_now, True)
                else:
                    pulse_times.append(t_now)
                    if true_next in tm["missed"]:
                        stats["missed_pulses"] += 1
                    else:
                        arrive(t_now, False)
                    true_next += 1
                continue
            theta += float(sol.y[0, -1])
            omega = float(sol.y[1, -1])
            current = float(sol.y[2, -1]) if L_H is not None else (u_applied - k * omega) / R
            t_now = t_ev
        if status != STATUS_OK:
            break
        events.pop(0)
        if kind == "sample":
            rows.append([payload, t_ev, speed * t_ev - theta, omega, math.nan, math.nan, math.nan,
                         cap["n"], cap["stamp"]])
            release(payload, t_ev)
            if payload == n_samples:
                done = True
            else:
                schedule((payload + 1) * T / (1.0 + rho), "sample", payload + 1)
        elif kind == "finish":
            complete(payload)
        else:
            u_applied = payload["u"]
            payload["applied"] = t_ev
    # the jobs still running at the end finish without the plant (their u fills the trace)
    while status == STATUS_OK and events:
        _, _, kind, payload = events.pop(0)
        if kind == "finish":
            complete(payload)

    overruns = 0
    for i, job in enumerate(jobs):
        # the next release; after the last sample it is the (known) instant of sample n + 1
        t_next = jobs[i + 1]["t"] if i + 1 < len(jobs) else (job["k"] + 1) * T / (1.0 + rho)
        job["overrun"] = bool(job["f"] is not None and job["f"] > t_next)
        overruns += job["overrun"]
        if job["overrun"] and tm["overrun"] == "abort" and job["fate"] == "output":
            job["fate"] = "aborted"  # the last one, killed at sample n + 1 (after the run)
    arr = np.array(rows, dtype=float).reshape(-1, 9)
    e = arr[:, 2]
    win = arr[:, 0] > settle
    dev = mean = math.nan
    if status == STATUS_OK and win.any():
        mean = float(np.mean(e[win]))
        dev = float(np.max(np.abs(e[win] - mean)))
    applied = np.array([job.get("applied") is not None for job in jobs], dtype=bool)
    delay = np.array([job["a"] - job["t"] if job.get("a") is not None else math.nan for job in jobs])
    # mean/max delay: the updates released in the window that produced an output (also
    # one that acts after the last sample)
    wd = delay[np.array([job["k"] > settle and job["fate"] == "output" for job in jobs], dtype=bool)]
    updates = {
        "sample": np.array([job["k"] for job in jobs], dtype=int),
        "release_s": np.array([job["t"] for job in jobs]),
        "start_s": np.array([math.nan if job["s"] is None else job["s"] for job in jobs]),
        "finish_s": np.array([math.nan if job["f"] is None else job["f"] for job in jobs]),
        "response_s": np.array([math.nan if job["f"] is None else job["f"] - job["t"] for job in jobs]),
        "output_s": np.array([math.nan if job["a"] is None else job["a"] for job in jobs]),
        "delay_s": delay,
        "applied": applied,  # the output acted within the run
        "overrun": np.array([job["overrun"] for job in jobs], dtype=bool),
        "fate": [job["fate"] for job in jobs],
    }
    summary = {"overruns": overruns,
               "skipped_updates": sum(job["fate"] in ("skipped", "aborted", "lost") for job in jobs),
               **stats,
               "mean_delay_s": float(np.mean(wd)) if wd.size else math.nan,
               "max_delay_s": float(np.max(wd)) if wd.size else math.nan}
    return TimeDrivenReferenceResult(
        sample=arr[:, 0].astype(int), t_s=arr[:, 1], position_error_rad=e, omega_rad_s=arr[:, 3],
        u_V=arr[:, 4], estimated_position_error_rad=arr[:, 5], estimated_omega_rad_s=arr[:, 6],
        pulse_count=arr[:, 7].astype(int), last_pulse_time_s=arr[:, 8],
        pulse_times_s=np.array(pulse_times), deviation_rad=dev, mean_position_error_rad=mean,
        status=status, status_message=message,
        extras={"gains": gains, "u_ff_V": u_ff, "saturated_fraction": n_sat / max(int(win.sum()), 1),
                "updates": updates, "timing": summary},
    )
