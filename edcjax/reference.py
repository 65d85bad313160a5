"""Independent time-domain reference simulator (numpy + scipy only).

This module re-implements the event-driven DC-motor controller of Sandee et al.
*without sharing any code with the JAX simulator*: it imports nothing from
``edcjax`` or ``jax``. Its purpose is to be an oracle that the JAX path can be
checked against, so it favours clarity and accuracy over speed.

Model
-----
The motor is integrated in the **time domain**, eq. (1) of the paper::

    dθ/dt = ω
    dω/dt = ( −(k²/R + B) ω + (k/R) u − d(θ) ) / J

between encoder pulses at θ_n = n Δθ, Δθ = 2π / ppr, with
:func:`scipy.integrate.solve_ivp` and a terminal event at the next pulse, so the
controller output u is exactly piecewise constant (zero-order hold).

Controller
----------
At pulse n (measured time t_m = t_n) the controller forms

* the reference time t_r(θ_n) = θ_n / ω_r,
* the time error e_t = t_r − t_m (eq. 4), and the equivalent position error
  e_θ = −ω_r e_t (eq. 5),
* the input e = e_t / error_time_unit_s of a discrete transfer function
  H(ẑ) = N(ẑ)/D(ẑ) in the pulse-shift operator ẑ, realised as a direct-form
  difference equation with zero initial history, whose output is v_n,
* u_n = u_ff + sign · v_n, with the feedforward u_ff = K_ff ω_r and by default
  K_ff = k + B R / k (eq. 6).

Controller types: ``"Hc1"`` (eq. 8), ``"Hc2"`` (eq. 9, gain scheduled with the
reference speed) and ``"tf"`` (explicit numerator / denominator).

Numerics
--------
Each pulse interval is integrated in *local* variables — the time since the
pulse τ and the angle since the pulse φ = θ − θ_n — so neither the absolute
time nor the absolute angle loses digits as the simulation proceeds. Pulse
times are accumulated with a compensated (Neumaier) sum, and the time error is
formed from the compensated sum, so pulse times stay accurate to ~1e-14 s over
many seconds of simulated time.

Example
-------
>>> res = simulate_reference({"simulation": {"n_pulses": 5, "settle_pulses": 0}})
>>> res.status, len(res.pulse)
(0, 5)
>>> bool(abs(res.position_error_rad).max() < 1e-9)
True
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

__all__ = [
    "STATUS_NONFINITE",
    "STATUS_OK",
    "STATUS_STALLED",
    "ReferenceResult",
    "build_disturbance",
    "controller_coefficients",
    "edge_ramp",
    "feedforward_gain",
    "simulate_reference",
]

STATUS_OK = 0
STATUS_STALLED = 1
STATUS_NONFINITE = 2

_MOTOR_DEFAULTS = {
    "inertia_kgm2": 1.83e-4,
    "torque_constant_Nm_per_A": 0.028,
    "resistance_ohm": 1.0,
    "damping_Nms_per_rad": 3.0e-5,
}
_CONTROLLER_DEFAULTS = {
    "type": "Hc2",
    "kp": 1.0,
    "kd": 12.0,
    "error_time_unit_s": 1e-3,
    "schedule_speed_unit_rad_s": 1000.0,
    "sign": -1.0,
}
_SIM_DEFAULTS = {"n_pulses": 600, "settle_pulses": 100, "min_speed_fraction": 0.1}
_DEFAULT_PPR = 1
_DEFAULT_SPEED = 388.0


# ----------------------------------------------------------------------------------
# result container
# ----------------------------------------------------------------------------------
@dataclass
class ReferenceResult:
    """Per-pulse trace and summary of one reference simulation.

    The arrays hold one row per pulse n = 1 .. n_pulses; after a stall or a
    non-finite state the arrays end at the last pulse reached.

    Attributes:
        pulse: pulse index n (int).
        theta_rad: pulse angle θ_n = n Δθ.
        t_s: measured pulse time t_m = t_n.
        omega_rad_s: speed at the pulse.
        u_V: controller output computed at the pulse (held until the next one).
        time_error_s: e_t = t_r − t_m (eq. 4).
        position_error_rad: e_θ = −ω_r e_t (eq. 5).
        deviation_rad: max |e_θ − mean(e_θ)| over pulses n > settle_pulses.
        mean_position_error_rad: mean e_θ over the same window.
        update_rate_Hz: (pulses in window − 1) / (time spanned by the window).
        status: 0 ok, 1 stalled (speed fell below min_speed_fraction·ω_r, or no
            pulse was reached), 2 non-finite state or solver failure.
        status_message: human-readable explanation of ``status``.
        n_rhs_evals: total right-hand-side evaluations of all solver calls.
    """

    pulse: np.ndarray
    theta_rad: np.ndarray
    t_s: np.ndarray
    omega_rad_s: np.ndarray
    u_V: np.ndarray
    time_error_s: np.ndarray
    position_error_rad: np.ndarray
    deviation_rad: float = math.nan
    mean_position_error_rad: float = math.nan
    update_rate_Hz: float = math.nan
    status: int = STATUS_OK
    status_message: str = "ok"
    n_rhs_evals: int = 0
    extras: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when the run finished all pulses without a stall or non-finite state."""
        return self.status == STATUS_OK

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of all fields (arrays stay numpy arrays)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ----------------------------------------------------------------------------------
# spec helpers
# ----------------------------------------------------------------------------------
def _table(spec: dict, name: str) -> dict:
    value = spec.get(name)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TypeError(f"spec[{name!r}] must be a table/dict, got {type(value).__name__}")
    return value


def _motor(spec: dict) -> dict[str, float]:
    motor = {**_MOTOR_DEFAULTS, **_table(spec, "motor")}
    out = {key: float(motor[key]) for key in _MOTOR_DEFAULTS}
    for key in ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm"):
        if not out[key] > 0:
            raise ValueError(f"motor.{key} must be > 0, got {out[key]}")
    if not out["damping_Nms_per_rad"] >= 0:
        raise ValueError(
            f"motor.damping_Nms_per_rad must be >= 0, got {out['damping_Nms_per_rad']}"
        )
    return out


def _reference_speed(spec: dict) -> float:
    omega_r = float(_table(spec, "reference").get("speed_rad_s", _DEFAULT_SPEED))
    if not (omega_r > 0 and math.isfinite(omega_r)):
        raise ValueError(f"reference.speed_rad_s must be finite and > 0, got {omega_r}")
    return omega_r


def feedforward_gain(spec: dict) -> float:
    """K_ff [V·s/rad]: ``controller.feedforward_gain_V_s_per_rad`` if given, else eq. (6).

    Eq. (6): holding a constant speed ω without load needs u = (k + B R / k) ω.
    """
    ctrl = _table(spec, "controller")
    given = ctrl.get("feedforward_gain_V_s_per_rad")
    if given is not None:
        return float(given)
    m = _motor(spec)
    k, R, B = m["torque_constant_Nm_per_A"], m["resistance_ohm"], m["damping_Nms_per_rad"]
    return k + B * R / k


def controller_coefficients(spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """Direct-form coefficients (b, a) of H(ẑ) in powers of ẑ⁻¹, with a[0] == 1.

    * ``"Hc1"`` (eq. 8): H = ((Kp + Kd) ẑ − Kd) / ẑ.
    * ``"Hc2"`` (eq. 9): H = w² ((Kp + Kd w) ẑ − Kd w) / ẑ, w = ω_r / schedule_speed_unit_rad_s.
    * ``"tf"``: ``num`` / ``den`` in descending powers of ẑ (scipy.signal convention).

    The numerator is left-padded with zeros to the length of the denominator;
    both are divided by the leading denominator coefficient.

    Raises:
        ValueError: unknown type, len(num) > len(den) ("improper"), or a zero
            leading denominator coefficient.
    """
    ctrl = {**_CONTROLLER_DEFAULTS, **_table(spec, "controller")}
    kind = str(ctrl["type"])
    kp, kd = float(ctrl["kp"]), float(ctrl["kd"])
    if kind == "Hc1":
        num, den = [kp + kd, -kd], [1.0, 0.0]
    elif kind == "Hc2":
        w = _reference_speed(spec) / float(ctrl["schedule_speed_unit_rad_s"])
        w2 = w * w
        num, den = [w2 * (kp + kd * w), -w2 * kd * w], [1.0, 0.0]
    elif kind == "tf":
        if "num" not in ctrl or "den" not in ctrl:
            raise ValueError('controller.type "tf" needs both "num" and "den"')
        num = [float(c) for c in np.atleast_1d(ctrl["num"])]
        den = [float(c) for c in np.atleast_1d(ctrl["den"])]
    else:
        raise ValueError(f'controller.type must be "Hc1", "Hc2" or "tf", got {kind!r}')
    if len(den) == 0 or len(num) == 0:
        raise ValueError("controller num and den must be non-empty")
    if len(num) > len(den):
        raise ValueError(f"improper transfer function: len(num)={len(num)} > len(den)={len(den)}")
    if den[0] == 0.0:
        raise ValueError("controller den[0] (leading coefficient) must be non-zero")
    b = np.array([0.0] * (len(den) - len(num)) + num, dtype=float) / den[0]
    a = np.array(den, dtype=float) / den[0]
    return b, a


# ----------------------------------------------------------------------------------
# disturbance d(θ)
# ----------------------------------------------------------------------------------
def edge_ramp(x: float, shape: str = "quintic") -> float:
    """Edge profile r(x): 0 for x ≤ 0, 1 for x ≥ 1, smooth step in between.

    ``"quintic"``: 6x⁵ − 15x⁴ + 10x³; ``"cosine"``: (1 − cos πx)/2; ``"linear"``: x.
    """
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if shape == "quintic":
        return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    if shape == "cosine":
        return 0.5 * (1.0 - math.cos(math.pi * x))
    if shape == "linear":
        return x
    raise ValueError(f'edge_shape must be "quintic", "cosine" or "linear", got {shape!r}')


def _scaled_ramp(y: float, width: float, shape: str) -> float:
    """r(y / width); a zero width is the limit width → 0⁺ (a hard step at y > 0)."""
    if width > 0.0:
        return edge_ramp(y / width, shape)
    return 1.0 if y > 0.0 else 0.0


def _require(entry: dict, key: str, where: str) -> float:
    if key not in entry:
        raise ValueError(f"{where} needs {key!r}")
    return float(entry[key])


def build_disturbance(spec: dict) -> tuple[Callable[[float], float], float]:
    """Build the disturbance torque d(θ) [N·m] described by ``spec["disturbance"]``.

    d(θ) is the sum of

    * the constant ``load_Nm``;
    * for each ``sine`` entry: amplitude_Nm · sin(ν θ + phase_rad), with
      ν = freq_rad_per_rad, or ν = 2π · freq_cycles_per_rad (exactly one given);
    * for each ``sheets`` entry (sheet passing with pitch P = ω_r · 60 / pages_per_min):
      sheet j = 0, 1, … has its nominal leading edge at θ_j = θ0 + j P (θ0 =
      first_sheet_rad) and its trailing edge at θ_j + L; each edge ramp is centred on
      its edge, so with x = θ − θ_j for the sheet whose entry ramp last started,
      torque_Nm · r((x + w_in/2) / w_in) · (1 − r((x − L + w_out/2) / w_out)),
      and 0 before θ0 − w_in/2 (the train starts with sheet 0; with θ0 < w_in/2 its
      entry ramp starts before θ = 0). Widths of 0 give the rectangular sheet.

    Returns:
        (d, min_feature_rad): the scalar function d(θ) and the narrowest angular
        feature of the sheet profiles (entry/exit widths, nip lengths; ``inf`` if
        none), which the integrator uses to bound its step so no pulse of load
        can be stepped over.
    """
    dist = _table(spec, "disturbance")
    omega_r = _reference_speed(spec)
    load = float(dist.get("load_Nm", 0.0))

    sines: list[tuple[float, float, float]] = []
    for i, s in enumerate(dist.get("sine", []) or []):
        where = f"disturbance.sine[{i}]"
        has_rad, has_cyc = "freq_rad_per_rad" in s, "freq_cycles_per_rad" in s
        if has_rad == has_cyc:
            raise ValueError(
                f"{where} needs exactly one of 'freq_rad_per_rad' and 'freq_cycles_per_rad'"
            )
        nu = (
            float(s["freq_rad_per_rad"])
            if has_rad
            else 2.0 * math.pi * float(s["freq_cycles_per_rad"])
        )
        sines.append((_require(s, "amplitude_Nm", where), nu, float(s.get("phase_rad", 0.0))))

    sheets: list[tuple[float, float, float, float, float, float, str]] = []
    min_feature = math.inf
    for i, s in enumerate(dist.get("sheets", []) or []):
        where = f"disturbance.sheets[{i}]"
        ppm = _require(s, "pages_per_min", where)
        if not ppm > 0:
            raise ValueError(f"{where}.pages_per_min must be > 0, got {ppm}")
        pitch = omega_r * 60.0 / ppm
        torque = _require(s, "torque_Nm", where)
        nip = _require(s, "nip_length_rad", where)
        w_in = _require(s, "entry_width_rad", where)
        w_out = _require(s, "exit_width_rad", where)
        if w_in < 0 or w_out < 0:
            raise ValueError(f"{where}: entry/exit widths must be >= 0")
        shape = str(s.get("edge_shape", "quintic"))
        edge_ramp(0.5, shape)  # validate the shape name early
        theta0 = float(s.get("first_sheet_rad", 0.0))
        sheets.append((torque, pitch, theta0, nip, w_in, w_out, shape))
        for width in (w_in, w_out, nip):
            if width > 0:
                min_feature = min(min_feature, width)

    def d(theta: float) -> float:
        total = load
        for amp, nu, phase in sines:
            total += amp * math.sin(nu * theta + phase)
        for torque, pitch, theta0, nip, w_in, w_out, shape in sheets:
            # the sheet whose (centred) entry ramp started last: j = ⌊(θ − θ0 + w_in/2) / P⌋
            j = math.floor((theta - theta0 + 0.5 * w_in) / pitch)
            if j < 0:
                continue  # before the train's first entry ramp
            x = theta - (theta0 + j * pitch)  # from sheet j's nominal leading edge
            total += (
                torque
                * _scaled_ramp(x + 0.5 * w_in, w_in, shape)
                * (1.0 - _scaled_ramp(x - nip + 0.5 * w_out, w_out, shape))
            )
        return total

    return d, min_feature


# ----------------------------------------------------------------------------------
# simulation
# ----------------------------------------------------------------------------------
def _two_sum(a: float, b: float) -> tuple[float, float]:
    """Error-free transformation: a + b = s + err exactly (Knuth's TwoSum)."""
    s = a + b
    bb = s - a
    err = (a - (s - bb)) + (b - bb)
    return s, err


def simulate_reference(
    spec: dict,
    *,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    method: str = "DOP853",
    max_step: float | None = None,
) -> ReferenceResult:
    """Simulate the event-driven controller on the DC motor (eq. 1) for n_pulses pulses.

    Between pulses the motor ODE (eq. 1) is integrated with ``solve_ivp`` in local
    variables (τ = t − t_n, φ = θ − θ_n) with constant u_n, until the terminal event
    φ = Δθ (next pulse, direction +1) or ω = min_speed_fraction · ω_r (stall,
    direction −1). At each pulse the time error e_t = t_r − t_m (eq. 4) is fed
    through H(ẑ) (eq. 8, eq. 9 or an explicit tf) to give u = u_ff + sign · v with
    u_ff = K_ff ω_r (eq. 6); the position error is e_θ = −ω_r e_t (eq. 5). With encoder
    slot errors (``encoder.slot_errors_rad``, one per slot) pulse n sits at
    n Δθ + ε_(n mod PPR) − ε_0 and the event is that true angle; the reference time stays
    n Δθ / ω_r, so e_θ here is the timing error alone (:mod:`edcjax.spatial` also subtracts
    the slot's angular error for the print).

    Args:
        spec: configuration dict (tables motor, encoder, reference, controller,
            disturbance, simulation); missing keys take the documented defaults.
        rtol, atol: solver tolerances (atol applies to φ [rad] and ω [rad/s]).
        method: ``solve_ivp`` method.
        max_step: largest solver step [s]; by default half the narrowest sheet
            feature at the reference speed (unbounded without sheets).

    Returns:
        A :class:`ReferenceResult`.
    """
    m = _motor(spec)
    J, k, R, B = (
        m["inertia_kgm2"],
        m["torque_constant_Nm_per_A"],
        m["resistance_ohm"],
        m["damping_Nms_per_rad"],
    )
    omega_r = _reference_speed(spec)
    ppr = int(_table(spec, "encoder").get("ppr", _DEFAULT_PPR))
    if ppr < 1:
        raise ValueError(f"encoder.ppr must be >= 1, got {ppr}")
    dtheta = 2.0 * math.pi / ppr
    # Static encoder slot errors ε_j (encoder.slot_errors_rad, one per slot): pulse n sits at
    # n Δθ + ε_(n mod PPR) − ε_0, while the controller still takes n Δθ / ω_r for its
    # reference time (as edcjax.spatial does).
    eps = _table(spec, "encoder").get("slot_errors_rad")
    eps = None if eps is None else [float(v) for v in np.asarray(eps, dtype=float).reshape(-1)]
    if eps is not None and len(eps) != ppr:
        raise ValueError(f"encoder.slot_errors_rad must have {ppr} values (one per slot), got {len(eps)}")

    def true_angle(n: int) -> float:
        return n * dtheta + (eps[n % ppr] - eps[0] if eps is not None else 0.0)

    ctrl = {**_CONTROLLER_DEFAULTS, **_table(spec, "controller")}
    err_unit = float(ctrl["error_time_unit_s"])
    sign = float(ctrl["sign"])
    b, a = controller_coefficients(spec)
    u_ff = feedforward_gain(spec) * omega_r

    sim = {**_SIM_DEFAULTS, **_table(spec, "simulation")}
    n_pulses = int(sim["n_pulses"])
    settle = int(sim["settle_pulses"])
    omega_min = float(sim["min_speed_fraction"]) * omega_r
    omega0 = sim.get("initial_speed_rad_s")
    omega0 = omega_r if omega0 is None else float(omega0)

    d, min_feature = build_disturbance(spec)
    if max_step is None:
        max_step = 0.5 * min_feature / omega_r if math.isfinite(min_feature) else math.inf

    # Horizon for one interval: if ω stays ≥ ω_min the pulse comes within Δθ / ω_min.
    horizon = dtheta / max(omega_min, 1e-3 * omega_r) * 1.5

    damp = (k * k / R + B) / J  # 1/s
    gain = (k / R) / J  # (rad/s²)/V

    # controller history (most recent first), zero initial history
    order = len(a)
    e_hist = [0.0] * order  # e_n, e_{n-1}, ...
    v_hist = [0.0] * order  # v_n, v_{n-1}, ...

    def controller_step(e: float) -> float:
        e_hist.insert(0, e)
        e_hist.pop()
        v = sum(b[i] * e_hist[i] for i in range(order)) - sum(
            a[j] * v_hist[j - 1] for j in range(1, order)
        )
        v_hist.insert(0, v)
        v_hist.pop()
        return v

    rows: list[tuple[int, float, float, float, float, float]] = []
    status, message, nfev = STATUS_OK, "ok", 0

    # pulse 0: t = 0, θ = 0, e_t = 0
    t_hi, t_lo = 0.0, 0.0
    omega = omega0
    v_limit = ctrl.get("voltage_limit_V")

    anti_windup = bool(ctrl.get("anti_windup", True))

    def clip(u):
        """The applied voltage; with anti-windup the controller's newest output v_n is
        replaced by the one that was applied, sign · (u_applied − u_ff)."""
        if v_limit is None:
            return u
        applied = min(max(u, -float(v_limit)), float(v_limit))
        if anti_windup and applied != u:
            v_hist[0] = sign * (applied - u_ff)
        return applied

    u = clip(u_ff + sign * controller_step(0.0))
    u_old = u  # the voltage acting before pulse 0 (relevant with a delay)
    delay = float(ctrl.get("delay_s", 0.0))
    if not (math.isfinite(delay) and delay >= 0.0):
        raise ValueError(f"controller.delay_s must be >= 0, got {delay}")
    inductance = _table(spec, "motor").get("inductance_H")
    current = None if inductance is None else (u - k * omega0) / R  # electrical steady state

    for n in range(1, n_pulses + 1):
        if not (math.isfinite(omega) and math.isfinite(u)):
            status, message = STATUS_NONFINITE, f"non-finite state before pulse {n}"
            break
        if omega < omega_min:
            status, message = (
                STATUS_STALLED,
                f"speed {omega:.6g} rad/s below minimum before pulse {n}",
            )
            break
        theta_n = true_angle(n - 1)
        length_n = true_angle(n) - theta_n  # Δθ, or the true pulse distance with slot errors
        accel_u = gain * u

        def rhs(_tau, y, theta_n=theta_n, accel_u=accel_u, u_n=u):
            if inductance is None:
                return [y[1], accel_u - damp * y[1] - d(theta_n + y[0]) / J]
            # third-order motor: torque k·i, di/dt = (u − R i − k ω) / L
            return [y[1], (k * y[2] - B * y[1] - d(theta_n + y[0])) / J,
                    (u_n - R * y[2] - k * y[1]) / float(inductance)]

        def pulse_event(_tau, y, length_n=length_n):
            return y[0] - length_n

        pulse_event.terminal = True
        pulse_event.direction = 1.0

        def stall_event(_tau, y):
            return y[1] - omega_min

        stall_event.terminal = True
        stall_event.direction = -1.0

        if delay > 0.0:
            # Computational delay: the u computed at the last pulse acts only `delay`
            # seconds after it; until then the previous u still acts (lecture 6.2).
            accel_old = gain * u_old

            def rhs_old(_tau, y, theta_n=theta_n, accel_old=accel_old, u_o=u_old):
                if inductance is None:
                    return [y[1], accel_old - damp * y[1] - d(theta_n + y[0]) / J]
                return [y[1], (k * y[2] - B * y[1] - d(theta_n + y[0])) / J,
                        (u_o - R * y[2] - k * y[1]) / float(inductance)]

            y0 = [0.0, omega] if inductance is None else [0.0, omega, current]
            first = solve_ivp(rhs_old, (0.0, delay), y0, method=method, rtol=rtol,
                              atol=atol, max_step=max_step, events=(pulse_event, stall_event))
            nfev += int(first.nfev)
            if len(first.t_events[0]) or len(first.t_events[1]) or first.status != 0:
                status, message = (
                    STATUS_STALLED if len(first.t_events[1]) else STATUS_NONFINITE,
                    f"the delay did not end before pulse {n} (or the motor stalled)",
                )
                break
            y_start, tau_offset = [float(v) for v in first.y[:, -1]], delay
        else:
            y_start, tau_offset = [0.0, omega], 0.0
            if inductance is not None:
                y_start = [0.0, omega, current]
        sol = solve_ivp(
            rhs,
            (0.0, horizon),
            y_start,
            method=method,
            rtol=rtol,
            atol=atol,
            max_step=max_step,
            events=(pulse_event, stall_event),
        )
        nfev += int(sol.nfev)
        if sol.status == -1:
            status, message = STATUS_NONFINITE, f"solver failed before pulse {n}: {sol.message}"
            break
        if len(sol.t_events[1]) > 0 and (
            len(sol.t_events[0]) == 0 or sol.t_events[1][0] <= sol.t_events[0][0]
        ):
            status, message = (
                STATUS_STALLED,
                f"speed fell below {omega_min:.6g} rad/s before pulse {n}",
            )
            break
        if len(sol.t_events[0]) == 0:
            if not np.all(np.isfinite(sol.y[:, -1])):
                status, message = STATUS_NONFINITE, f"non-finite state before pulse {n}"
            else:
                status, message = STATUS_STALLED, f"pulse {n} not reached within {horizon:.6g} s"
            break

        tau = float(sol.t_events[0][0])
        omega = float(sol.y_events[0][0][1])
        if inductance is not None:
            current = float(sol.y_events[0][0][2])
        # compensated sum of the two parts of the interval
        tau, tau_err = _two_sum(tau_offset, tau)
        if not (math.isfinite(tau) and math.isfinite(omega)):
            status, message = STATUS_NONFINITE, f"non-finite state at pulse {n}"
            break
        # compensated accumulation of the pulse time t_n = Σ τ
        t_hi, err = _two_sum(t_hi, tau)
        t_lo += err + tau_err
        t_hi, t_lo = _two_sum(t_hi, t_lo)

        theta = n * dtheta
        t_ref = theta / omega_r
        e_t = (t_ref - t_hi) - t_lo  # eq. (4)
        u_old = u
        u = clip(u_ff + sign * controller_step(e_t / err_unit))
        rows.append((n, theta, t_hi + t_lo, omega, u, e_t))

    arr = np.array(rows, dtype=float).reshape(-1, 6)
    pulse = arr[:, 0].astype(int)
    e_t = arr[:, 5]
    e_theta = -omega_r * e_t  # eq. (5)

    if not all(math.isfinite(x) for x in arr.ravel()) and status == STATUS_OK:
        status, message = STATUS_NONFINITE, "non-finite values in the trace"

    deviation = mean_err = rate = math.nan
    if status == STATUS_OK:
        window = pulse > settle
        if window.any():
            ew = e_theta[window]
            mean_err = float(np.mean(ew))
            deviation = float(np.max(np.abs(ew - mean_err)))
            tw = arr[window, 2]
            if len(tw) >= 2 and tw[-1] > tw[0]:
                rate = (len(tw) - 1) / float(tw[-1] - tw[0])

    return ReferenceResult(
        pulse=pulse,
        theta_rad=arr[:, 1].copy(),
        t_s=arr[:, 2].copy(),
        omega_rad_s=arr[:, 3].copy(),
        u_V=arr[:, 4].copy(),
        time_error_s=e_t.copy(),
        position_error_rad=e_theta,
        deviation_rad=deviation,
        mean_position_error_rad=mean_err,
        update_rate_Hz=rate,
        status=status,
        status_message=message,
        n_rhs_evals=nfev,
        extras={"u_ff_V": u_ff, "dtheta_rad": dtheta, "b": b, "a": a},
    )
