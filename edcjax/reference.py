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

Real-time timing (issue 20, docs/timing.md §1–§6)
-----------------------------------------------------
With ``controller.timing`` (``execution_sequence_s``: the given execution time of each
update, cycled; ``policy`` "asap"/"fixed" with ``fixed_delay_s``; ``overrun``
"skip"/"abort"/"queue"; ``tasks`` (name, period_s, execution_time_s, priority, offset_s)
and the ISR's ``priority``) or the encoder's ``clock_drift_ppm``, ``timer_wrap_s``,
``timer_resolution_s``, ``missed_pulses``, ``spurious_pulses`` ((k, α) pairs) and
``pulse_check_window``, the loop of :func:`_simulate_timed` runs: the solver is stopped at
every pulse angle (true and spurious) and at every job finish and output instant, its own
release-by-release scheduler (:class:`_PreemptingWork`) gives the finish times, and
``extras["updates"]`` / ``extras["timing"]`` hold the per-update release, start, finish,
output, delay and fate and the overrun/skip/late/fault counts. The rows stay one per true
pulse (missed ones included: the motor still passes the angle), e_θ the true one.

Example
-------
>>> res = simulate_reference({"simulation": {"n_pulses": 5, "settle_pulses": 0}})
>>> res.status, len(res.pulse)
(0, 5)
>>> bool(abs(res.position_error_rad).max() < 1e-9)
True
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from scipy.integrate import quad, solve_ivp
from scipy.optimize import brentq

__all__ = [
    "STATUS_NONFINITE",
    "STATUS_OK",
    "STATUS_STALLED",
    "ReferenceProfile",
    "ReferenceResult",
    "build_disturbance",
    "controller_coefficients",
    "edge_ramp",
    "feedforward_gain",
    "reference_profile",
    "simulate_reference",
    "uses_profile",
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
    """ω_r of a constant reference; with a profile (``reference.speeds_rad_s``) its final
    speed ω_m (what the sheets' pitch and the default H_c2 schedule then use)."""
    ref = _table(spec, "reference")
    if "speeds_rad_s" in ref:
        if "speed_rad_s" in ref:
            raise ValueError("reference.speed_rad_s and reference.speeds_rad_s are exclusive")
        speeds = np.atleast_1d(np.asarray(ref["speeds_rad_s"], dtype=float)).reshape(-1)
        if speeds.size == 0:
            raise ValueError("reference.speeds_rad_s must not be empty")
        omega_r = float(speeds[-1])
        if not (omega_r > 0 and math.isfinite(omega_r)):
            raise ValueError(f"reference.speeds_rad_s[-1] must be finite and > 0, got {omega_r}")
        return omega_r
    omega_r = float(ref.get("speed_rad_s", _DEFAULT_SPEED))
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


def controller_coefficients(spec: dict, speed_rad_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Direct-form coefficients (b, a) of H(ẑ) in powers of ẑ⁻¹, with a[0] == 1.

    * ``"Hc1"`` (eq. 8): H = ((Kp + Kd) ẑ − Kd) / ẑ.
    * ``"Hc2"`` (eq. 9): H = w² ((Kp + Kd w) ẑ − Kd w) / ẑ, w = ω_e / schedule_speed_unit_rad_s,
      ω_e = ``speed_rad_s`` (the scheduling speed of docs/startup.md §2) or, by default, the
      reference speed ω_r.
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
        w_e = _reference_speed(spec) if speed_rad_s is None else float(speed_rad_s)
        w = w_e / float(ctrl["schedule_speed_unit_rad_s"])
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
# speed profiles ω_r(θ) (docs/startup.md §1), written here without the JAX code
# ----------------------------------------------------------------------------------
_SHAPES = ("linear", "s_curve")
_QUAD_EPSREL = 1e-13  # quad's relative tolerance on the S-curve's ∫ dθ/ω_r (its floor is 50 eps)


def _shape_value(x: float, shape: str) -> float:
    """S(x) on the clipped ramp coordinate: x (trapezoid) or 3x² − 2x³ (S-curve)."""
    x = min(max(x, 0.0), 1.0)
    return x if shape == "linear" else x * x * (3.0 - 2.0 * x)


def _shape_slope(x: float, shape: str) -> float:
    """S'(x) inside the ramp, 0 outside. The linear ramp's slope is taken on [0, 1)
    (right-continuous: a pulse exactly at the ramp's start sees its acceleration, one exactly
    at its end sees the hold's 0); the S-curve's 6x(1 − x) is 0 at both ends anyway."""
    if shape == "linear":
        return 1.0 if 0.0 <= x < 1.0 else 0.0
    return 6.0 * x * (1.0 - x) if 0.0 <= x <= 1.0 else 0.0


class ReferenceProfile:
    """ω_r(θ) of docs/startup.md §1, with t_r, θ_r and the feed-forward, in plain floats.

    ω_r(θ)² = ω_0² + Σ_i (ω_i² − ω_(i−1)²) S(x_i(θ)), x_i = clip((θ − a_i)/Θ_i, 0, 1).

    The reference time of an angle interval is a sum over the pieces (holds, ramps) of
    their intersection with it: a hold gives length/ω, a linear ramp 2 (s2 − s1)/(w1 + w2)
    (ω² is linear in θ there, so this is the exact integral of 1/ω, finite from
    standstill), an S-curve ramp ``scipy.integrate.quad`` of 1/ω_r (relative 1e-13). The
    inverse θ_r(t) and the angle advance over a time δt are ``brentq`` roots of it. An
    independent implementation: it shares no code with :mod:`edcjax.profiles`.

    Attributes:
        speeds: ω_0 … ω_m [rad/s]; starts: a_1 … a_m [rad]; lengths: Θ_1 … Θ_m [rad];
        shape: "linear" | "s_curve"; ka: K_a [V·s²/rad] of the feed-forward (eq. 6 with
        the acceleration term, docs/startup.md §1).
    """

    def __init__(self, speeds, starts=(), lengths=(), shape: str = "linear", ka: float = 0.0):
        self.speeds = [float(w) for w in speeds]
        self.starts = [float(a) for a in starts]
        self.lengths = [float(L) for L in lengths]
        self.shape = str(shape)
        self.ka = float(ka)
        m = len(self.speeds) - 1
        if m < 0:
            raise ValueError("reference.speeds_rad_s must not be empty")
        if len(self.starts) != m or len(self.lengths) != m:
            raise ValueError(f"reference: {m} ramps need {m} ramp starts and {m} ramp lengths")
        if self.shape not in _SHAPES:
            raise ValueError(f'reference.shape must be "linear" or "s_curve", got {self.shape!r}')
        if not all(math.isfinite(w) for w in self.speeds) or self.speeds[0] < 0.0:
            raise ValueError(f"reference.speeds_rad_s must be finite, ω_0 >= 0, got {self.speeds}")
        if any(w <= 0.0 for w in self.speeds[1:]):
            raise ValueError(f"reference.speeds_rad_s[1:] must be > 0, got {self.speeds}")
        if any(not (math.isfinite(L) and L > 0.0) for L in self.lengths):
            raise ValueError(f"reference.ramp_rad: ramp lengths must be > 0, got {self.lengths}")
        if m and not (self.starts[0] >= 0.0 and math.isfinite(self.starts[0])):
            raise ValueError(f"reference.ramp_start_rad[0] must be >= 0, got {self.starts[0]}")
        for i in range(m - 1):
            if self.starts[i] + self.lengths[i] > self.starts[i + 1]:
                raise ValueError(f"reference.ramp_start_rad: ramp {i + 2} starts before ramp {i + 1} ends")
        if self.speeds[0] == 0.0 and m and self.starts[0] > 0.0:
            raise ValueError("reference: from standstill (ω_0 = 0) the first ramp must start at θ = 0")
        if self.shape == "s_curve" and self.speeds[0] == 0.0:
            # ω_r ≈ √3 ω_1 x near x = 0: ∫ dθ/ω_r diverges (log), the reference never leaves θ = 0.
            raise ValueError("reference.shape \"s_curve\" cannot start from standstill (t_r(θ) is infinite)")
        # pieces (lo, hi, ramp index or None, speed of a hold) in increasing θ
        pieces: list[tuple[float, float, int | None, float]] = []
        edge = -math.inf
        for i in range(m):
            a, L = self.starts[i], self.lengths[i]
            if a > edge:
                pieces.append((edge, a, None, self.speeds[i]))
            pieces.append((a, a + L, i, math.nan))
            edge = a + L
        pieces.append((edge, math.inf, None, self.speeds[m]))
        self._pieces = pieces

    # ---- pointwise -------------------------------------------------------------------
    def speed_squared(self, theta: float) -> float:
        w = self.speeds
        total = w[0] * w[0]
        for i, (a, L) in enumerate(zip(self.starts, self.lengths)):
            total += (w[i + 1] ** 2 - w[i] ** 2) * _shape_value((theta - a) / L, self.shape)
        return total

    def speed(self, theta: float) -> float:
        """ω_r(θ) [rad/s]."""
        return math.sqrt(max(self.speed_squared(theta), 0.0))

    def acceleration(self, theta: float) -> float:
        """a_r(θ) = ω_r dω_r/dθ = ½ d(ω_r²)/dθ [rad/s²] (finite from standstill)."""
        w = self.speeds
        total = 0.0
        for i, (a, L) in enumerate(zip(self.starts, self.lengths)):
            total += (w[i + 1] ** 2 - w[i] ** 2) * _shape_slope((theta - a) / L, self.shape) / L
        return 0.5 * total

    def dspeed_dtheta(self, theta: float) -> float:
        """dω_r/dθ = a_r/ω_r [1/s] (inf at standstill on a ramp)."""
        acc = self.acceleration(theta)
        if acc == 0.0:
            return 0.0
        w = self.speed(theta)
        return acc / w if w > 0.0 else math.inf

    def feedforward(self, theta: float, kff: float) -> float:
        """u_ff = K_ff ω_r(θ) + K_a a_r(θ) [V] (eq. 6 with the acceleration term, §1)."""
        return kff * self.speed(theta) + self.ka * self.acceleration(theta)

    @property
    def min_speed(self) -> float:
        return min(self.speeds)

    @property
    def max_speed(self) -> float:
        return max(self.speeds)

    @property
    def final_speed(self) -> float:
        return self.speeds[-1]

    @property
    def max_acceleration(self) -> float:
        """max_i |ω_i² − ω_(i−1)²|/(2Θ_i) [rad/s²]: the largest ramp's constant-torque
        acceleration (the "ramp" start-up's α, docs/startup.md §4); 0 without a ramp."""
        w = self.speeds
        return max((abs(w[i + 1] ** 2 - w[i] ** 2) / (2 * L) for i, L in enumerate(self.lengths)),
                   default=0.0)

    # ---- time ------------------------------------------------------------------------
    def _advance(self, theta: float, s: float) -> float:
        """t_r(θ + s) − t_r(θ) for s ≥ 0, in coordinates relative to θ: a hold that holds
        [θ, θ + s] gives s/ω with s as given (no θ + s − θ rounding), so a small advance from
        a large angle keeps its digits."""
        total = 0.0
        for lo, hi, i, w_hold in self._pieces:
            r1, r2 = max(lo - theta, 0.0), min(hi - theta, s)
            if not r2 > r1:
                continue
            if i is None:
                total += (r2 - r1) / w_hold
            elif self.shape == "linear":
                # ω² is linear in θ on the ramp: ∫ dθ/ω = 2 (r2 − r1)/(w1 + w2), exact
                total += 2.0 * (r2 - r1) / (self.speed(theta + r1) + self.speed(theta + r2))
            else:
                val, _ = quad(lambda r: 1.0 / self.speed(theta + r), r1, r2, epsabs=0.0,
                              epsrel=_QUAD_EPSREL, limit=200)
                total += val
        return total

    def time_advance(self, theta_from: float, theta_to: float) -> float:
        """t_r(θ_to) − t_r(θ_from) [s]: the pieces' integrals over their intersection."""
        if theta_to < theta_from:
            return -self._advance(theta_to, theta_from - theta_to)
        return self._advance(theta_from, theta_to - theta_from)

    def time_at(self, theta: float) -> float:
        """t_r(θ) = ∫₀^θ dφ/ω_r(φ) [s]."""
        return self.time_advance(0.0, theta)

    def angle_advance(self, theta: float, dt: float, *, lowest_rad: float | None = None) -> float:
        """s with t_r(θ + s) − t_r(θ) = dt [rad] (a brentq root; dt < 0 gives s < 0).

        Backwards (dt < 0) the reference reaches no further than ``lowest_rad``: where
        t_r(θ) − t_r(lowest) < −dt the answer is lowest − θ (the reference had not started
        yet). By default it is unbounded (a hold at ω_0 extends below θ = 0), except from
        standstill (ω_0 = 0), where t_r starts at θ = 0 and ``lowest_rad`` is 0.
        """
        if dt == 0.0:
            return 0.0
        g = lambda s: (self._advance(theta, s) if s >= 0.0 else -self._advance(theta + s, -s)) - dt
        reach = 2.0 * self.max_speed * abs(dt)
        if lowest_rad is None and self.speeds[0] == 0.0:
            lowest_rad = 0.0
        if dt < 0 and lowest_rad is not None:
            reach = min(reach, theta - lowest_rad)
            if g(-reach) > 0:
                return -reach
        lo, hi = (0.0, reach) if dt > 0 else (-reach, 0.0)
        return brentq(g, lo, hi, xtol=1e-300, rtol=4.0 * np.finfo(float).eps, maxiter=400)

    def angle_at(self, t: float) -> float:
        """θ_r(t) [rad], the inverse of t_r (brentq)."""
        if t <= 0.0:
            return 0.0
        hi = max(self.max_speed * t * 2.0, 1e-12)
        while self.time_at(hi) < t:
            hi *= 2.0
        return brentq(lambda th: self.time_at(th) - t, 0.0, hi, xtol=1e-300,
                      rtol=4.0 * np.finfo(float).eps, maxiter=400)


def _ramp_duration_angle(w_from: float, w_to: float, duration_s: float, shape: str) -> float:
    """Θ of a ramp given by its duration T: (w_from + w_to) T/2 (linear), T / ∫₀¹ dx/ω_r(x)
    (S-curve, the integral by quad; scale-free in Θ) — docs/startup.md §1."""
    if shape == "linear":
        return 0.5 * (w_from + w_to) * duration_s
    inv, _ = quad(lambda x: 1.0 / math.sqrt(w_from**2 + (w_to**2 - w_from**2) * _shape_value(x, shape)),
                  0.0, 1.0, epsabs=0.0, epsrel=_QUAD_EPSREL, limit=200)
    return duration_s / inv


def _float_list(value, where: str) -> list[float]:
    try:
        out = [float(v) for v in np.atleast_1d(np.asarray(value, dtype=float)).reshape(-1)]
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a list of numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{where} must be finite, got {out}")
    return out


def uses_profile(spec: dict) -> bool:
    """Whether ``spec`` takes the profile path: ``reference.speeds_rad_s`` or
    ``controller.schedule_on = "measured"`` (docs/startup.md §2)."""
    return ("speeds_rad_s" in _table(spec, "reference")
            or _schedule_on(spec) == "measured")


def _schedule_on(spec: dict) -> str:
    value = str(_table(spec, "controller").get("schedule_on", "reference"))
    if value not in ("reference", "measured"):
        raise ValueError(f'controller.schedule_on must be "reference" or "measured", got {value!r}')
    return value


def reference_profile(spec: dict, *, allow_standstill: bool = False) -> ReferenceProfile:
    """The :class:`ReferenceProfile` of ``spec["reference"]`` (docs/startup.md §1, §5).

    Keys: ``speed_rad_s`` (a constant speed) or ``speeds_rad_s`` (ω_0 … ω_m), exclusive;
    ``hold_s`` (time at ω_(i−1) before ramp i, default zeros) or ``ramp_start_rad`` (a_i);
    ``ramp_s`` (durations) or ``ramp_rad`` (Θ_i), one of them with m ≥ 1; ``shape``
    ("linear" | "s_curve"); ``acceleration_gain_V_s2_per_rad`` (K_a; absent: R J / k of
    the motor). A hold given in seconds is the angle ω_(i−1)·hold; at standstill
    (ω_0 = 0, only with ``allow_standstill``, the start-up) hold_s[0] must be 0: a wait at
    rest has no angle, so the spatial reference cannot hold it.
    """
    ref = _table(spec, "reference")
    if "speeds_rad_s" in ref and "speed_rad_s" in ref:
        raise ValueError("reference.speed_rad_s and reference.speeds_rad_s are exclusive")
    m_tab = _motor(spec)
    ka = ref.get("acceleration_gain_V_s2_per_rad")
    ka = (m_tab["resistance_ohm"] * m_tab["inertia_kgm2"] / m_tab["torque_constant_Nm_per_A"]
          if ka is None else float(ka))
    if not math.isfinite(ka):
        raise ValueError(f"reference.acceleration_gain_V_s2_per_rad must be finite, got {ka}")
    if "speeds_rad_s" not in ref:
        return ReferenceProfile([_reference_speed(spec)], ka=ka)
    speeds = _float_list(ref["speeds_rad_s"], "reference.speeds_rad_s")
    if not speeds:
        raise ValueError("reference.speeds_rad_s must not be empty")
    if speeds[0] == 0.0 and not allow_standstill:
        raise ValueError("reference.speeds_rad_s[0] must be > 0 (standstill only for the start-up, "
                         "edcjax.reference_startup)")
    m = len(speeds) - 1
    shape = str(ref.get("shape", "linear"))
    if shape not in _SHAPES:
        raise ValueError(f'reference.shape must be "linear" or "s_curve", got {shape!r}')
    for a_key, b_key in (("hold_s", "ramp_start_rad"), ("ramp_s", "ramp_rad")):
        if a_key in ref and b_key in ref:
            raise ValueError(f"reference.{a_key} and reference.{b_key} are exclusive")
    for key in ("hold_s", "ramp_start_rad", "ramp_s", "ramp_rad"):
        if key in ref and len(_float_list(ref[key], f"reference.{key}")) != m:
            raise ValueError(f"reference.{key} must have {m} values (one per ramp)")
    if m and "ramp_s" not in ref and "ramp_rad" not in ref:
        raise ValueError("reference.ramp_s or reference.ramp_rad is required with more than one speed")
    if "ramp_rad" in ref:
        lengths = _float_list(ref["ramp_rad"], "reference.ramp_rad")
    else:
        durations = _float_list(ref.get("ramp_s", []), "reference.ramp_s")
        if any(T <= 0.0 for T in durations):
            raise ValueError(f"reference.ramp_s must be > 0, got {durations}")
        if shape == "s_curve" and speeds[0] == 0.0:
            raise ValueError("reference.shape \"s_curve\" cannot start from standstill (t_r(θ) is infinite)")
        lengths = [_ramp_duration_angle(speeds[i], speeds[i + 1], durations[i], shape) for i in range(m)]
    if "ramp_start_rad" in ref:
        starts = _float_list(ref["ramp_start_rad"], "reference.ramp_start_rad")
    else:
        holds = _float_list(ref.get("hold_s", [0.0] * m), "reference.hold_s")
        if any(h < 0.0 for h in holds):
            raise ValueError(f"reference.hold_s must be >= 0, got {holds}")
        if m and speeds[0] == 0.0 and holds[0] > 0.0:
            raise ValueError("reference.hold_s[0] must be 0 from standstill (a wait at rest has no angle)")
        starts, edge = [], 0.0
        for i in range(m):
            starts.append(edge + speeds[i] * holds[i])
            edge = starts[-1] + lengths[i]
    return ReferenceProfile(speeds, starts, lengths, shape, ka)


# ----------------------------------------------------------------------------------
# simulation
# ----------------------------------------------------------------------------------
def _two_sum(a: float, b: float) -> tuple[float, float]:
    """Error-free transformation: a + b = s + err exactly (Knuth's TwoSum)."""
    s = a + b
    bb = s - a
    err = (a - (s - bb)) + (b - bb)
    return s, err


class _DirectForm:
    """H(ẑ) = N(ẑ)/D(ẑ) as a direct-form difference equation in powers of ẑ⁻¹ (histories most
    recent first, zero initially) and the output stage u = u_ff + sign · v, clipped to
    ±``v_limit`` (None: unlimited); with ``anti_windup`` the newest output v_n is replaced by
    the one that was applied, sign · (u_applied − u_ff). The coefficients (b, a) are given at
    every step: H_c2 scheduled on a changing speed (docs/startup.md §2) keeps its past errors
    and outputs, only its coefficients change."""

    def __init__(self, order: int, sign: float, v_limit: float | None, anti_windup: bool):
        self.e_hist, self.v_hist = [0.0] * order, [0.0] * order  # e_n, e_(n−1), …; v_n, v_(n−1), …
        self.order, self.sign, self.v_limit, self.anti_windup = order, sign, v_limit, anti_windup

    def law(self, e: float, b, a, u_ff: float) -> float:
        """The voltage for the input e (the time error in error_time_unit_s)."""
        e_hist, v_hist, order = self.e_hist, self.v_hist, self.order
        e_hist.insert(0, e)
        e_hist.pop()
        v = sum(b[i] * e_hist[i] for i in range(order)) - sum(a[j] * v_hist[j - 1] for j in range(1, order))
        v_hist.insert(0, v)
        v_hist.pop()
        u = u_ff + self.sign * v
        if self.v_limit is None:
            return u
        applied = min(max(u, -float(self.v_limit)), float(self.v_limit))
        if self.anti_windup and applied != u:
            v_hist[0] = self.sign * (applied - u_ff)
        return applied


def _plant_rhs(u_v: float, theta0: float, d: Callable[[float], float], J: float, k: float, R: float,
               B: float, inductance) -> Callable:
    """Eq. (1) from the pulse at θ0 in local variables y = (φ, ω[, i]), φ = θ − θ0, with the
    voltage u_v held; with ``inductance`` L the third-order motor (torque k i,
    di/dt = (u − R i − k ω)/L)."""
    if inductance is None:
        damp, accel_u = (k * k / R + B) / J, ((k / R) / J) * u_v  # 1/s, rad/s²
        return lambda _tau, y: [y[1], accel_u - damp * y[1] - d(theta0 + y[0]) / J]
    L_H = float(inductance)
    return lambda _tau, y: [y[1], (k * y[2] - B * y[1] - d(theta0 + y[0])) / J,
                            (u_v - R * y[2] - k * y[1]) / L_H]


def _pulse_interval(n: int, t: tuple[float, float], omega: float, current: float | None, u: float,
                    u_old: float, theta_n: float, length_n: float, rhs: Callable[[float, float], Callable], *,
                    delay: float,
                    horizon: float, omega_min: float, solver: dict) -> tuple[int, str, int, tuple]:
    """Integrate from pulse n − 1 to pulse n (the loop of :func:`simulate_reference`, shared
    by :func:`_simulate_profile`).

    ``rhs(u, θ_(n−1))`` is the plant with u held from pulse n − 1 at θ_(n−1) = ``theta_n``
    (:func:`_plant_rhs`); the pulse is the
    terminal event φ = ``length_n`` (direction +1), a stall the event ω = ``omega_min``
    (direction −1), within ``horizon`` seconds. With a computational ``delay`` the previous
    ``u_old`` acts for the first ``delay`` seconds (lecture 6.2: two solve_ivp segments, the
    pulse may not come before the delay ends). ``t`` is the compensated (hi, lo) time of
    pulse n − 1. ``solver``: solve_ivp's method, rtol, atol, max_step.

    Returns:
        (status, message, rhs evaluations, (t_hi, t_lo, ω, i) at pulse n); on a stall or a
        non-finite state the status says so and the state is that of pulse n − 1.
    """
    state = (t[0], t[1], omega, current)
    if not (math.isfinite(omega) and math.isfinite(u)):
        return STATUS_NONFINITE, f"non-finite state before pulse {n}", 0, state
    if omega < omega_min:
        return STATUS_STALLED, f"speed {omega:.6g} rad/s below minimum before pulse {n}", 0, state

    def pulse_event(_tau, y):
        return y[0] - length_n

    pulse_event.terminal, pulse_event.direction = True, 1.0

    def stall_event(_tau, y):
        return y[1] - omega_min

    stall_event.terminal, stall_event.direction = True, -1.0
    events = (pulse_event, stall_event)

    nfev = 0
    y0 = [0.0, omega] if current is None else [0.0, omega, current]
    if delay > 0.0:
        first = solve_ivp(rhs(u_old, theta_n), (0.0, delay), y0, events=events, **solver)
        nfev += int(first.nfev)
        if len(first.t_events[0]) or len(first.t_events[1]) or first.status != 0:
            return (STATUS_STALLED if len(first.t_events[1]) else STATUS_NONFINITE,
                    f"the delay did not end before pulse {n} (or the motor stalled)", nfev, state)
        y_start, tau_offset = [float(v) for v in first.y[:, -1]], delay
    else:
        y_start, tau_offset = y0, 0.0
    sol = solve_ivp(rhs(u, theta_n), (0.0, horizon), y_start, events=events, **solver)
    nfev += int(sol.nfev)
    if sol.status == -1:
        return STATUS_NONFINITE, f"solver failed before pulse {n}: {sol.message}", nfev, state
    if len(sol.t_events[1]) and (not len(sol.t_events[0]) or sol.t_events[1][0] <= sol.t_events[0][0]):
        return STATUS_STALLED, f"speed fell below {omega_min:.6g} rad/s before pulse {n}", nfev, state
    if not len(sol.t_events[0]):
        if not np.all(np.isfinite(sol.y[:, -1])):
            return STATUS_NONFINITE, f"non-finite state before pulse {n}", nfev, state
        return STATUS_STALLED, f"pulse {n} not reached within {horizon:.6g} s", nfev, state

    tau = float(sol.t_events[0][0])
    omega = float(sol.y_events[0][0][1])
    if current is not None:
        current = float(sol.y_events[0][0][2])
    # compensated sum of the two parts of the interval
    tau, tau_err = _two_sum(tau_offset, tau)
    if not (math.isfinite(tau) and math.isfinite(omega)):
        return STATUS_NONFINITE, f"non-finite state at pulse {n}", nfev, state
    # compensated accumulation of the pulse time t_n = Σ τ
    t_hi, err = _two_sum(t[0], tau)
    t_lo = t[1] + (err + tau_err)
    t_hi, t_lo = _two_sum(t_hi, t_lo)
    return STATUS_OK, "ok", nfev, (t_hi, t_lo, omega, current)


def _window_summary(status: int, pulse: np.ndarray, e_theta: np.ndarray, t_s: np.ndarray,
                    settle: int) -> tuple[float, float, float]:
    """(deviation, mean e_θ, update rate) over the pulses n > settle of a finished run
    (NaN otherwise): max |e_θ − mean|, the mean, (pulses − 1)/(time they span)."""
    deviation = mean_err = rate = math.nan
    if status == STATUS_OK:
        window = pulse > settle
        if window.any():
            ew = e_theta[window]
            mean_err = float(np.mean(ew))
            deviation = float(np.max(np.abs(ew - mean_err)))
            tw = t_s[window]
            if len(tw) >= 2 and tw[-1] > tw[0]:
                rate = (len(tw) - 1) / float(tw[-1] - tw[0])
    return deviation, mean_err, rate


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

    With ``controller.timing`` (per-update execution times, competing tasks, overrun
    policy) or the encoder's clock, timer and fault keys, the loop of :func:`_simulate_timed`
    runs instead (docs/timing.md §1–§6, issue 20); without them this plain loop, unchanged.

    With a speed profile (``reference.speeds_rad_s``) or ``controller.schedule_on =
    "measured"`` the loop of :func:`_simulate_profile` runs (docs/startup.md §1–§2: e_t =
    t_r(θ_k) − t_k, u_k = K_ff ω_r(θ_k) + K_a a_r(θ_k) + sign·H e_t with H_c2 at the
    scheduling speed, e_θ = θ_r(t_k) − θ_k; delay, limit, inductance, timer resolution).

    Returns:
        A :class:`ReferenceResult`.
    """
    if uses_profile(spec):
        return _simulate_profile(spec, rtol=rtol, atol=atol, method=method, max_step=max_step)
    if _uses_timing(spec):
        return _simulate_timed(spec, rtol=rtol, atol=atol, method=method, max_step=max_step)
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

    rows: list[tuple[int, float, float, float, float, float]] = []
    status, message, nfev = STATUS_OK, "ok", 0

    # pulse 0: t = 0, θ = 0, e_t = 0
    t_hi, t_lo = 0.0, 0.0
    omega = omega0
    # H(ẑ) with zero initial history, the voltage limit and anti-windup
    h = _DirectForm(len(a), sign, ctrl.get("voltage_limit_V"), bool(ctrl.get("anti_windup", True)))
    u = h.law(0.0, b, a, u_ff)
    u_old = u  # the voltage acting before pulse 0 (relevant with a delay)
    delay = float(ctrl.get("delay_s", 0.0))
    if not (math.isfinite(delay) and delay >= 0.0):
        raise ValueError(f"controller.delay_s must be >= 0, got {delay}")
    inductance = _table(spec, "motor").get("inductance_H")
    current = None if inductance is None else (u - k * omega0) / R  # electrical steady state

    def rhs(u_v: float, theta0: float):
        return _plant_rhs(u_v, theta0, d, J, k, R, B, inductance)

    solver = {"method": method, "rtol": rtol, "atol": atol, "max_step": max_step}
    for n in range(1, n_pulses + 1):
        theta_n = true_angle(n - 1)
        length_n = true_angle(n) - theta_n  # Δθ, or the true pulse distance with slot errors
        status, message, evals, (t_hi, t_lo, omega, current) = _pulse_interval(
            n, (t_hi, t_lo), omega, current, u, u_old, theta_n, length_n, rhs, delay=delay, horizon=horizon,
            omega_min=omega_min, solver=solver)
        nfev += evals
        if status != STATUS_OK:
            break

        theta = n * dtheta
        t_ref = theta / omega_r
        e_t = (t_ref - t_hi) - t_lo  # eq. (4)
        u_old = u
        u = h.law(e_t / err_unit, b, a, u_ff)
        rows.append((n, theta, t_hi + t_lo, omega, u, e_t))

    arr = np.array(rows, dtype=float).reshape(-1, 6)
    pulse = arr[:, 0].astype(int)
    e_t = arr[:, 5]
    e_theta = -omega_r * e_t  # eq. (5)

    if not all(math.isfinite(x) for x in arr.ravel()) and status == STATUS_OK:
        status, message = STATUS_NONFINITE, "non-finite values in the trace"

    deviation, mean_err, rate = _window_summary(status, pulse, e_theta, arr[:, 2], settle)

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


# ----------------------------------------------------------------------------------
# a speed profile, or H_c2 scheduled on the measured speed (docs/startup.md §2)
# ----------------------------------------------------------------------------------
_PROFILE_REFUSED_ENCODER = ("clock_drift_ppm", "timer_wrap_s", "timer_bits", "missed_pulses",
                            "spurious_pulses", "pulse_check_window", "slot_errors_rad",
                            "missed_pulse_probability", "missed_slots")


def _simulate_profile(spec: dict, *, rtol: float, atol: float, method: str,
                      max_step: float | None) -> ReferenceResult:
    """The event-driven loop tracking a speed profile ω_r(θ) (docs/startup.md §1–§2).

    The plant is integrated in time as in :func:`simulate_reference` (local variables,
    terminal pulse event, compensated pulse times, a delay as two solve_ivp segments). At
    pulse k (θ_k = k Δθ, true time t_k, stamp c_k = t_k or res·round(t_k/res) with
    ``encoder.timer_resolution_s``):

    * e_t = t_r(θ_k) − c_k (eq. 4 with the profile's reference time, §2);
    * the scheduling speed ω_e,k = ω_r(θ_k) (``controller.schedule_on = "reference"``) or
      Δθ/(c_k − c_(k−1)) (``"measured"``, the "period" estimate of §4; at pulse 0, where
      no interval exists, the initial speed: it multiplies e_0 = 0 only);
    * u_k = K_ff ω_r(θ_k) + K_a a_r(θ_k) + sign · H(ẑ; ω_e,k) e_t, H in direct form with its
      past errors and outputs carried over from pulse to pulse (only the coefficients change
      with ω_e); clipped to ``controller.voltage_limit_V`` with anti-windup as today;
    * the reported position error e_θ,k = θ_r(t_k) − θ_k (true t_k; eq. 5 generalised),
      the root of t_r(θ_k + e_θ) − t_r(θ_k) = t_k − t_r(θ_k).

    Pulse 0 is θ = 0, t = 0 with ω = ``simulation.initial_speed_rad_s`` (default ω_r(0))
    and u_0 = u_ff,0 (e_0 = 0). The stall threshold is min_speed_fraction · min_k ω_i (the
    profile's lowest speed). Refused (one-line ValueError): ``controller.timing``, clock
    drift, timer wrap, pulse faults, slot errors (§2: not modelled with a profile).
    """
    ctrl_tab = _table(spec, "controller")
    if ctrl_tab.get("timing") is not None:
        raise ValueError("controller.timing is not modelled with a speed profile or schedule_on = \"measured\"")
    enc = _table(spec, "encoder")
    for key in _PROFILE_REFUSED_ENCODER:
        if enc.get(key) not in (None, [], (), 0, 0.0):
            raise ValueError(f"encoder.{key} is not modelled with a speed profile or schedule_on = \"measured\"")
    m = _motor(spec)
    J, k, R, B = (m["inertia_kgm2"], m["torque_constant_Nm_per_A"], m["resistance_ohm"],
                  m["damping_Nms_per_rad"])
    prof = reference_profile(spec)
    schedule_on = _schedule_on(spec)
    ppr = int(enc.get("ppr", _DEFAULT_PPR))
    if ppr < 1:
        raise ValueError(f"encoder.ppr must be >= 1, got {ppr}")
    dtheta = 2.0 * math.pi / ppr
    res = _float(enc.get("timer_resolution_s", 0.0) or 0.0, "encoder.timer_resolution_s", lo=0.0)

    ctrl = {**_CONTROLLER_DEFAULTS, **ctrl_tab}
    err_unit = float(ctrl["error_time_unit_s"])
    sign = float(ctrl["sign"])
    kff = feedforward_gain(spec)
    _, a0 = controller_coefficients(spec, prof.speed(0.0))
    order = len(a0)

    sim = {**_SIM_DEFAULTS, **_table(spec, "simulation")}
    n_pulses = int(sim["n_pulses"])
    settle = int(sim["settle_pulses"])
    omega_min = float(sim["min_speed_fraction"]) * prof.min_speed
    omega0 = sim.get("initial_speed_rad_s")
    omega0 = prof.speed(0.0) if omega0 is None else float(omega0)

    d, min_feature = build_disturbance(spec)
    if max_step is None:
        max_step = 0.5 * min_feature / prof.max_speed if math.isfinite(min_feature) else math.inf
    horizon = dtheta / max(omega_min, 1e-3 * prof.min_speed) * 1.5

    h = _DirectForm(order, sign, ctrl.get("voltage_limit_V"), bool(ctrl.get("anti_windup", True)))

    def schedule_speed(theta: float, interval: float) -> float:
        return prof.speed(theta) if schedule_on == "reference" else dtheta / interval

    u_ff = prof.feedforward(0.0, kff)
    b, a = controller_coefficients(spec, prof.speed(0.0) if schedule_on == "reference" else omega0)
    u = h.law(0.0, b, a, u_ff)
    u_old = u
    delay = float(ctrl.get("delay_s", 0.0) or 0.0)
    if not (math.isfinite(delay) and delay >= 0.0):
        raise ValueError(f"controller.delay_s must be >= 0, got {delay}")
    inductance = _table(spec, "motor").get("inductance_H")
    current = None if inductance is None else (u - k * omega0) / R

    def rhs(u_v: float, theta0: float):
        return _plant_rhs(u_v, theta0, d, J, k, R, B, inductance)

    solver = {"method": method, "rtol": rtol, "atol": atol, "max_step": max_step}
    rows: list[tuple] = []
    status, message, nfev = STATUS_OK, "ok", 0
    t_hi, t_lo = 0.0, 0.0
    c_prev = (0.0, 0.0)
    omega = omega0
    for n in range(1, n_pulses + 1):
        theta_n = (n - 1) * dtheta
        length_n = n * dtheta - theta_n  # as simulate_reference forms it (not Δθ to the last bit)
        status, message, evals, (t_hi, t_lo, omega, current) = _pulse_interval(
            n, (t_hi, t_lo), omega, current, u, u_old, theta_n, length_n, rhs, delay=delay, horizon=horizon,
            omega_min=omega_min, solver=solver)
        nfev += evals
        if status != STATUS_OK:
            break

        theta = n * dtheta
        t_ref = prof.time_at(theta)
        e_true = (t_ref - t_hi) - t_lo  # eq. (4) at the true pulse time
        c = (res * round((t_hi + t_lo) / res), 0.0) if res > 0.0 else (t_hi, t_lo)
        e_t = (t_ref - c[0]) - c[1]  # what the controller sees (the stamp)
        interval = (c[0] - c_prev[0]) + (c[1] - c_prev[1])
        c_prev = c
        w_ref = prof.speed(theta)
        w_e = schedule_speed(theta, interval)
        u_ff = prof.feedforward(theta, kff)
        b, a = controller_coefficients(spec, w_e)
        u_old = u
        u = h.law(e_t / err_unit, b, a, u_ff)
        e_theta = prof.angle_advance(theta, -e_true)  # θ_r(t_k) − θ_k
        rows.append((n, theta, t_hi + t_lo, omega, u, e_true, e_theta, w_ref, w_e, u_ff))

    arr = np.array(rows, dtype=float).reshape(-1, 10)
    pulse = arr[:, 0].astype(int)
    e_theta = arr[:, 6].copy()
    if not np.all(np.isfinite(arr)) and status == STATUS_OK:
        status, message = STATUS_NONFINITE, "non-finite values in the trace"
    deviation, mean_err, rate = _window_summary(status, pulse, e_theta, arr[:, 2], settle)
    return ReferenceResult(
        pulse=pulse, theta_rad=arr[:, 1].copy(), t_s=arr[:, 2].copy(), omega_rad_s=arr[:, 3].copy(),
        u_V=arr[:, 4].copy(), time_error_s=arr[:, 5].copy(), position_error_rad=e_theta,
        deviation_rad=deviation, mean_position_error_rad=mean_err, update_rate_Hz=rate,
        status=status, status_message=message, n_rhs_evals=nfev,
        extras={"dtheta_rad": dtheta, "profile": prof, "schedule_on": schedule_on,
                "reference_speed_rad_s": arr[:, 7].copy(), "schedule_speed_rad_s": arr[:, 8].copy(),
                "u_ff_V": arr[:, 9].copy(), "acceleration_gain_V_s2_per_rad": prof.ka},
    )


# ----------------------------------------------------------------------------------
# real-time timing, clock and pulse faults (issue 20)
# ----------------------------------------------------------------------------------
_TIMING_KEYS = {"execution_sequence_s", "policy", "fixed_delay_s", "overrun", "tasks", "priority"}
_ENCODER_TIMING_KEYS = ("clock_drift_ppm", "timer_wrap_s", "timer_resolution_s", "missed_pulses",
                        "spurious_pulses", "pulse_check_window")


def _float(value, where: str, *, lo: float | None = None, strict: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{where} must be finite, got {x}")
    if lo is not None and (x <= lo if strict else x < lo):
        raise ValueError(f"{where} must be {'>' if strict else '>='} {lo}, got {x}")
    return x


def _priority(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{where} must be an integer, got {value!r}")
    return int(value)


def _timing(ctrl: dict) -> dict | None:
    """The validated ``controller.timing`` table, or None when absent."""
    tab = ctrl.get("timing")
    if tab is None:
        return None
    if not isinstance(tab, dict):
        raise TypeError(f"controller.timing must be a table/dict, got {type(tab).__name__}")
    unknown = set(tab) - _TIMING_KEYS
    if unknown:
        raise ValueError(f"controller.timing: unknown key(s) {sorted(unknown)}")
    seq = [_float(v, "controller.timing.execution_sequence_s[]", lo=0.0)
           for v in np.atleast_1d(np.asarray(tab.get("execution_sequence_s", [0.0]), dtype=float))]
    if not seq:
        raise ValueError("controller.timing.execution_sequence_s must not be empty")
    policy = str(tab.get("policy", "asap"))
    if policy not in ("asap", "fixed"):
        raise ValueError(f'controller.timing.policy must be "asap" or "fixed", got {policy!r}')
    fixed = tab.get("fixed_delay_s")
    if policy == "fixed":
        if fixed is None:
            raise ValueError('controller.timing.policy "fixed" needs fixed_delay_s')
        fixed = _float(fixed, "controller.timing.fixed_delay_s", lo=0.0)
    overrun = str(tab.get("overrun", "skip"))
    if overrun not in ("skip", "abort", "queue"):
        raise ValueError(f'controller.timing.overrun must be "skip", "abort" or "queue", got {overrun!r}')
    tasks = []
    for i, task in enumerate(tab.get("tasks", []) or []):
        where = f"controller.timing.tasks[{i}]"
        tasks.append({
            "name": str(task.get("name", f"task{i}")),
            "period_s": _float(task.get("period_s"), f"{where}.period_s", lo=0.0, strict=True),
            "execution_time_s": _float(task.get("execution_time_s"), f"{where}.execution_time_s", lo=0.0),
            "priority": _priority(task.get("priority"), f"{where}.priority"),
            "offset_s": _float(task.get("offset_s", 0.0), f"{where}.offset_s", lo=0.0),
        })
    priority = tab.get("priority")
    if tasks and priority is None:
        raise ValueError("controller.timing.priority (the ISR's) is needed with tasks")
    if priority is not None:
        priority = _priority(priority, "controller.timing.priority")
    prios = [t["priority"] for t in tasks] + ([int(priority)] if priority is not None else [])
    if len(set(prios)) != len(prios):
        raise ValueError(f"controller.timing: duplicate priorities {prios}")
    # Tasks with a lower priority number than the ISR preempt it (TrueTime's convention); the
    # others never delay it and are dropped here.
    hp = [t for t in tasks if t["priority"] < int(priority)] if tasks else []
    if sum(t["execution_time_s"] / t["period_s"] for t in hp) >= 1.0:
        raise ValueError("controller.timing.tasks: the tasks preempting the ISR use >= 100 % of the CPU")
    return {"sequence": seq, "policy": policy, "fixed_delay_s": fixed, "overrun": overrun,
            "preempting": [(t["offset_s"], t["period_s"], t["execution_time_s"]) for t in hp]}


class _PreemptingWork:
    """The work of the higher-priority tasks, simulated release by release (docs/timing.md §2).

    W(t) is the pending higher-priority work at true time t: it jumps by C_i at each release
    offset_i + n·period_i (n ≥ 0, a release at exactly t included) and drains at rate 1 while
    positive. A job of the ISR starting at s with execution time C runs only while W = 0, so
    it finishes at the least f ≥ s with W(s) + C + (work released in (s, f)) = f − s.
    Releases are enumerated from t = 0 in time order (a merge of the tasks' release streams);
    nothing is taken modulo a hyperperiod, so the first hyperperiod's empty start is exact.
    """

    def __init__(self, tasks: list[tuple[float, float, float]]):
        self._tasks = tasks
        self._next_n = [0] * len(tasks)
        self._heap = [(offset, i) for i, (offset, _, _) in enumerate(tasks)]
        self._heapq = heapq
        heapq.heapify(self._heap)
        self._times: list[float] = []  # all releases generated so far, in time order
        self._work: list[float] = []
        # backlog walk: backlog _bw just after the releases at _bt, next release index _bi
        self._bt, self._bw, self._bi = 0.0, 0.0, 0

    def _generate(self, t: float) -> None:
        """Generate every release at time ≤ t."""
        heap, hq = self._heap, self._heapq
        while heap and heap[0][0] <= t:
            r, i = hq.heappop(heap)
            self._times.append(r)
            self._work.append(self._tasks[i][2])
            self._next_n[i] += 1
            offset, period, _ = self._tasks[i]
            hq.heappush(heap, (offset + self._next_n[i] * period, i))

    def backlog(self, t: float) -> tuple[float, int]:
        """(W(t), index of the first release after t); queries must not go back in time."""
        if t < self._bt:  # not needed by the loops (starts are non-decreasing): restart
            self._bt, self._bw, self._bi = 0.0, 0.0, 0
        self._generate(t)
        while self._bi < len(self._times) and self._times[self._bi] <= t:
            r = self._times[self._bi]
            self._bw = max(0.0, self._bw - (r - self._bt)) + self._work[self._bi]
            self._bt = r
            self._bi += 1
        self._bw = max(0.0, self._bw - (t - self._bt))
        self._bt = t
        return self._bw, self._bi

    def finish(self, s: float, c: float) -> float:
        """Finish time of an ISR job of execution time c starting at s."""
        if not self._tasks:
            return s + c
        w, i = self.backlog(s)
        t, rem = s, c
        while True:
            done = t + w + rem  # finish if nothing more is released before it
            self._generate(done)
            if i >= len(self._times) or self._times[i] >= done:
                return done  # a release at exactly f does not delay the job: (s, f) is open
            r = self._times[i]
            elapsed = r - t
            if elapsed >= w:
                rem -= elapsed - w
                w = 0.0
            else:
                w -= elapsed
            t = r
            while i < len(self._times) and self._times[i] == r:
                w += self._work[i]
                i += 1


def _pair_add(p: tuple[float, float], x: float) -> tuple[float, float]:
    """(hi, lo) + x, renormalised (compensated time keeping)."""
    hi, err = _two_sum(p[0], x)
    return _two_sum(hi, p[1] + err)


def _pair_sub(p: tuple[float, float], q: tuple[float, float]) -> float:
    return (p[0] - q[0]) + (p[1] - q[1])


def _encoder_timing(enc: dict, n_pulses: int) -> dict:
    """Validated clock, timer and pulse-fault keys of the event-driven encoder (docs/timing.md §5, §6)."""
    drift = _float(enc.get("clock_drift_ppm", 0.0) or 0.0, "encoder.clock_drift_ppm")
    wrap = enc.get("timer_wrap_s")
    wrap = None if wrap is None else _float(wrap, "encoder.timer_wrap_s", lo=0.0, strict=True)
    res = _float(enc.get("timer_resolution_s", 0.0) or 0.0, "encoder.timer_resolution_s", lo=0.0)
    missed = set()
    for k in enc.get("missed_pulses", []) or []:
        if int(k) != k or k < 1:
            raise ValueError(f"encoder.missed_pulses: pulse indices are integers >= 1, got {k!r}")
        missed.add(int(k))
    spurious: dict[int, float] = {}
    for item in enc.get("spurious_pulses", []) or []:
        k, alpha = item
        if int(k) != k or k < 0:
            raise ValueError(f"encoder.spurious_pulses: k must be an integer >= 0, got {k!r}")
        alpha = _float(alpha, "encoder.spurious_pulses alpha")
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"encoder.spurious_pulses: alpha must be in (0, 1), got {alpha}")
        spurious[int(k)] = alpha
    window = enc.get("pulse_check_window")
    if window is not None:
        lo, hi = (_float(v, "encoder.pulse_check_window") for v in window)
        if not 0.0 < lo < hi:
            raise ValueError(f"encoder.pulse_check_window needs 0 < lo < hi, got {window!r}")
        window = (lo, hi)
    return {"drift": drift, "wrap": wrap, "res": res, "missed": missed, "spurious": spurious,
            "window": window}


def _uses_timing(spec: dict) -> bool:
    enc = _table(spec, "encoder")
    return (_table(spec, "controller").get("timing") is not None
            or any(enc.get(key) not in (None, [], (), 0, 0.0) for key in _ENCODER_TIMING_KEYS))


def _simulate_timed(spec: dict, *, rtol: float, atol: float, method: str,
                    max_step: float | None) -> ReferenceResult:
    """The event-driven loop with update timing, clock and pulse faults (docs/timing.md §1–§6).

    Time domain, as :func:`simulate_reference`, but the solver is stopped at every *time*
    event too: each stretch is integrated with ``solve_ivp`` up to the next job finish or
    output instant, with a terminal event at the next pulse angle (true or spurious), so a
    voltage switch anywhere (also beyond the next pulse) is exact.

    What happens, in order of true time:

    * **An encoder event** (true pulse k at θ_k unless k is missed; a spurious one at
      θ_k + α(θ_{k+1} − θ_k)) is captured: stamped on the controller clock
      c = (1 + ρ·10⁻⁶)·t, quantised res·round(c/res), seen modulo the timer wrap W and
      unwrapped by adding (seen_j − seen_{j−1}) mod W to the running time t_m (over
      consecutive events, so it is exact whenever those intervals are < W); the plausibility
      window (if any) then rejects it, counts it once, or counts round(Δm/T_e) pulses, and
      the count and t_m are the measurement of update j. Capture, unwrap and count are
      hardware/top-half work: they happen for every event, whatever the CPU is doing.
      Every arriving event, rejected or not, takes the next execution time of the sequence
      (update j = the j-th interrupt, C_j = v[(j − 1) mod m]); a rejected event is then
      neglected (no update, not a release: it cannot overrun, skip or abort anything).
    * **A release** (an accepted event) starts a job at s = t_j (or waits, ``queue``), with
      finish f from :class:`_PreemptingWork`; a release while a job runs is skipped (``skip``),
      kills the running job (``abort``), or waits (``queue``: one pending slot, a further
      release is lost).
    * **A job finish** steps the law with the measurement of its release and schedules the
      output at a = f (``asap``) or max(t_j + D, f) (``fixed``; f > t_j + D is a late output).
    * **An output** switches the applied voltage (zero-order hold from a to the next output).

    Overruns are counted afterwards by the definition: a job that started overruns iff its
    finish f_j lies after the next release t_{j+1}.
    """
    m = _motor(spec)
    J, k_t, R, B = (m["inertia_kgm2"], m["torque_constant_Nm_per_A"], m["resistance_ohm"],
                    m["damping_Nms_per_rad"])
    omega_r = _reference_speed(spec)
    enc = _table(spec, "encoder")
    ppr = int(enc.get("ppr", _DEFAULT_PPR))
    if ppr < 1:
        raise ValueError(f"encoder.ppr must be >= 1, got {ppr}")
    dtheta = 2.0 * math.pi / ppr
    eps = enc.get("slot_errors_rad")
    eps = None if eps is None else [float(v) for v in np.asarray(eps, dtype=float).reshape(-1)]
    if eps is not None and len(eps) != ppr:
        raise ValueError(f"encoder.slot_errors_rad must have {ppr} values (one per slot), got {len(eps)}")

    def true_angle(n: int) -> float:
        return n * dtheta + (eps[n % ppr] - eps[0] if eps is not None else 0.0)

    ctrl = {**_CONTROLLER_DEFAULTS, **_table(spec, "controller")}
    timing = _timing(ctrl)
    if timing is not None and ctrl.get("delay_s") not in (None, 0.0):
        raise ValueError("controller.timing and controller.delay_s are exclusive")
    if timing is None:  # the plain loop's delay (or none) as a constant execution time
        delay = _float(ctrl.get("delay_s", 0.0) or 0.0, "controller.delay_s", lo=0.0)
        timing = {"sequence": [delay], "policy": "asap", "fixed_delay_s": None, "overrun": "skip",
                  "preempting": []}
    seq, policy, fixed_delay = timing["sequence"], timing["policy"], timing["fixed_delay_s"]
    overrun_policy = timing["overrun"]
    work = _PreemptingWork(timing["preempting"])

    sim = {**_SIM_DEFAULTS, **_table(spec, "simulation")}
    n_pulses = int(sim["n_pulses"])
    settle = int(sim["settle_pulses"])
    omega_min = float(sim["min_speed_fraction"]) * omega_r
    omega0 = sim.get("initial_speed_rad_s")
    omega0 = omega_r if omega0 is None else float(omega0)
    clk = _encoder_timing(enc, n_pulses)
    rho = clk["drift"] * 1e-6
    wrap, res, window = clk["wrap"], clk["res"], clk["window"]
    t_e = dtheta / omega_r  # the nominal pulse period (controller clock), for the window

    err_unit, sign = float(ctrl["error_time_unit_s"]), float(ctrl["sign"])
    b, a = controller_coefficients(spec)
    u_ff = feedforward_gain(spec) * omega_r
    d, min_feature = build_disturbance(spec)
    if max_step is None:
        max_step = 0.5 * min_feature / omega_r if math.isfinite(min_feature) else math.inf
    horizon = dtheta / max(omega_min, 1e-3 * omega_r) * 1.5
    inductance = _table(spec, "motor").get("inductance_H")

    h = _DirectForm(len(a), sign, ctrl.get("voltage_limit_V"), bool(ctrl.get("anti_windup", True)))

    def law(e: float) -> float:
        """One step of H(ẑ) and the voltage limit (as simulate_reference)."""
        return h.law(e, b, a, u_ff)

    # Angle events in order: (absolute true angle, kind, true pulse index k).
    angles: list[tuple[float, str, int]] = []
    for kk in range(1, n_pulses + 1):
        if kk - 1 in clk["spurious"]:
            lo_a, hi_a = true_angle(kk - 1), true_angle(kk)
            angles.append((lo_a + clk["spurious"][kk - 1] * (hi_a - lo_a), "spurious", kk - 1))
        angles.append((true_angle(kk), "pulse", kk))

    # state
    t = (0.0, 0.0)  # true time, compensated
    theta_a, phi = 0.0, 0.0  # last angle event's angle and the angle covered since
    omega = omega0
    u_applied = law(0.0)  # pulse 0: the law's first step with e_t = 0 acts from t = 0
    current = None if inductance is None else (u_applied - k_t * omega0) / R
    # controller-side capture state
    t_m = (0.0, 0.0)  # unwrapped measured time (controller clock)
    seen_prev = 0.0
    t_m_accepted = (0.0, 0.0)
    count = 0
    j_event = 0
    # jobs: dicts with release t, C, measurement e, start s, finish f, output a, fate
    jobs: list[dict] = []
    running: dict | None = None
    waiting: dict | None = None
    time_events: list[tuple[tuple[float, float], int, str, Any]] = []  # (time, seq, kind, payload)
    seq_no = 0
    counts = {"missed_pulses": 0, "spurious_pulses": 0, "rejected_pulses": 0, "corrected_pulses": 0,
              "late_outputs": 0}
    rows: list[tuple] = []
    status, message, nfev = STATUS_OK, "ok", 0

    def push(time: tuple[float, float], kind: str, payload) -> None:
        nonlocal seq_no
        time_events.append((time, seq_no, kind, payload))
        seq_no += 1
        time_events.sort(key=lambda ev: (ev[0][0] + ev[0][1], ev[1]))

    def start(job: dict, s: tuple[float, float]) -> None:
        nonlocal running
        job["s"] = s
        s_f = s[0] + s[1]
        job["f"] = _pair_add(s, work.finish(s_f, job["C"]) - s_f)
        running = job
        if job["f"] == s:  # zero duration: finishes at once
            finish(job)
        else:
            push(job["f"], "finish", job)

    def finish(job: dict) -> None:
        nonlocal running, waiting, u_applied
        job["u"] = law(job["e"] / err_unit)
        job["fate"] = "output"
        f = job["f"]
        if policy == "fixed":
            due = _pair_add(job["t"], fixed_delay)
            if _pair_sub(f, due) > 0.0:
                counts["late_outputs"] += 1
                due = f
        else:
            due = f
        job["a"] = due
        push(due, "output", job)  # due == now: applied before the solver moves on
        running = None
        if waiting is not None:
            nxt, waiting = waiting, None
            start(nxt, f)

    def release(job: dict) -> None:
        nonlocal running, waiting
        jobs.append(job)
        if running is not None:
            if overrun_policy == "skip":
                job["fate"] = "skipped"
                return
            if overrun_policy == "abort":
                running["fate"] = "aborted"
                time_events[:] = [ev for ev in time_events if ev[3] is not running]
                running = None
            elif waiting is None:
                job["fate"] = "waiting"
                waiting = job
                return
            else:
                job["fate"] = "lost"
                return
        start(job, job["t"])

    def capture(kind: str, k: int) -> None:
        """An encoder event at true time t (docstring): stamp, unwrap, count, release."""
        nonlocal t_m, seen_prev, t_m_accepted, count, j_event
        j_event += 1
        c_exec = seq[(j_event - 1) % len(seq)]
        c = _pair_add(t, (t[0] + t[1]) * rho) if rho else t
        if res > 0.0:
            c = (res * round((c[0] + c[1]) / res), 0.0)
        if wrap is not None:
            seen = (math.fmod(c[0], wrap) + c[1]) % wrap
            t_m = _pair_add(t_m, (seen - seen_prev) % wrap)
            seen_prev = seen
        else:
            t_m = c
        if kind == "spurious":
            counts["spurious_pulses"] += 1
        if window is not None:
            dm = _pair_sub(t_m, t_m_accepted)
            if dm < window[0] * t_e:
                counts["rejected_pulses"] += 1
                return
            if dm > window[1] * t_e:
                # corrected_pulses: the pulses the detection assumed missed, round(Δm/T_e) − 1
                counts["corrected_pulses"] += round(dm / t_e) - 1
                count += round(dm / t_e)
            else:
                count += 1
            t_m_accepted = t_m
        else:
            count += 1
        e_t = ((count * dtheta) / omega_r - t_m[0]) - t_m[1]  # eq. (4) with the controller's count
        release({"j": j_event, "k": k, "kind": kind, "t": t, "C": c_exec, "e": e_t, "count": count,
                 "t_m": t_m[0] + t_m[1], "fate": "running", "s": None, "f": None, "a": None})

    def make_rhs(u_v: float, theta0: float):
        return _plant_rhs(u_v, theta0, d, J, k_t, R, B, inductance)

    def stall_event(_tau, y):
        return y[1] - omega_min

    stall_event.terminal, stall_event.direction = True, -1.0

    ai = 0
    while ai < len(angles):
        if not (math.isfinite(omega) and math.isfinite(u_applied)):
            status, message = STATUS_NONFINITE, f"non-finite state before pulse {angles[ai][2]}"
            break
        if omega < omega_min:
            status, message = STATUS_STALLED, f"speed {omega:.6g} rad/s below minimum"
            break
        if time_events:
            due = _pair_sub(time_events[0][0], t)
            if due <= 0.0:  # a time event now
                time, _, kind, job = time_events.pop(0)
                t = time if _pair_sub(time, t) > 0 else t
                if kind == "finish":
                    finish(job)
                else:
                    u_applied = job["u"]
                    job["applied_at"] = t
                continue
        else:
            due = math.inf
        target = (angles[ai][0] - theta_a) - phi

        def pulse_event(_tau, y, target=target):
            return y[0] - target

        pulse_event.terminal, pulse_event.direction = True, 1.0
        span = min(due, horizon)
        y0 = [0.0, omega] + ([current] if inductance is not None else [])
        sol = solve_ivp(make_rhs(u_applied, theta_a + phi), (0.0, span), y0, method=method,
                        rtol=rtol, atol=atol, max_step=max_step, events=(pulse_event, stall_event))
        nfev += int(sol.nfev)
        if sol.status == -1 or not np.all(np.isfinite(sol.y[:, -1])):
            status, message = STATUS_NONFINITE, f"solver failed before pulse {angles[ai][2]}"
            break
        if len(sol.t_events[1]) and (not len(sol.t_events[0]) or sol.t_events[1][0] <= sol.t_events[0][0]):
            status, message = STATUS_STALLED, f"speed fell below {omega_min:.6g} rad/s"
            break
        if len(sol.t_events[0]):
            tau = float(sol.t_events[0][0])
            y = sol.y_events[0][0]
            t = _pair_add(t, tau)
            omega = float(y[1])
            current = float(y[2]) if inductance is not None else None
            ang, kind, kk = angles[ai]
            theta_a, phi = ang, 0.0
            ai += 1
            if kind == "pulse":
                e_t = ((kk * dtheta) / omega_r - t[0]) - t[1]
                rows.append([kk, kk * dtheta, t[0] + t[1], omega, math.nan, e_t])
                if kk in clk["missed"]:
                    counts["missed_pulses"] += 1
                    continue
            capture(kind, kk)
            if kind == "pulse":
                job = jobs[-1] if jobs and jobs[-1]["k"] == kk and jobs[-1]["kind"] == "pulse" else None
                rows[-1].append(job)  # its u_V is filled in once the run is over
            continue
        if span < due:  # neither the pulse nor a time event within the horizon
            status, message = STATUS_STALLED, f"pulse {angles[ai][2]} not reached within {horizon:.6g} s"
            break
        # reached the time event: advance exactly to it
        t = time_events[0][0]
        phi += float(sol.y[0, -1])
        omega = float(sol.y[1, -1])
        current = float(sol.y[2, -1]) if inductance is not None else None

    # The jobs still running at the last pulse finish without the plant (their outputs and
    # delays are known; those due after the last pulse are not applied within the run).
    while status == STATUS_OK and time_events:
        time, _, kind, job = time_events.pop(0)
        if kind == "finish":
            finish(job)
        elif _pair_sub(time, t) <= 0.0:
            u_applied = job["u"]
            job["applied_at"] = t
    # overruns by the definition: f_j > the next release t_{j+1}
    releases = jobs
    overruns = 0
    for i, job in enumerate(releases):
        job["overrun"] = False
        if job["f"] is not None and i + 1 < len(releases):
            if _pair_sub(job["f"], releases[i + 1]["t"]) > 0.0:
                job["overrun"] = True
                overruns += 1
    skipped = sum(job["fate"] in ("skipped", "aborted", "lost") for job in releases)

    for r in rows:  # u_V: the output of the update released at the pulse (NaN: none)
        if len(r) > 6 and r[6] is not None and r[6].get("u") is not None:
            r[4] = r[6]["u"]
    arr = np.array([r[:6] for r in rows], dtype=float).reshape(-1, 6)
    pulse = arr[:, 0].astype(int)
    e_t = arr[:, 5]
    e_theta = -omega_r * e_t
    deviation, mean_err, rate = _window_summary(status, pulse, e_theta, arr[:, 2], settle)

    def col(fn):
        return np.array([fn(job) for job in releases], dtype=float)

    def tsum(p):
        return math.nan if p is None else p[0] + p[1]

    output = [job["fate"] == "output" for job in releases]  # a job that ran to its end
    delays = np.array([_pair_sub(job["a"], job["t"]) if out else math.nan
                       for job, out in zip(releases, output)])
    updates = {
        "update": np.array([job["j"] for job in releases], dtype=int),
        "pulse": np.array([job["k"] for job in releases], dtype=int),
        "spurious": np.array([job["kind"] == "spurious" for job in releases], dtype=bool),
        "release_s": col(lambda jb: tsum(jb["t"])),
        "start_s": col(lambda jb: tsum(jb["s"])),
        "finish_s": col(lambda jb: tsum(jb["f"])),
        "response_s": np.array([_pair_sub(jb["f"], jb["t"]) if jb["f"] is not None else math.nan
                                for jb in releases]),
        "output_s": np.array([tsum(jb["a"]) if out else math.nan for jb, out in zip(releases, output)]),
        "delay_s": delays,
        "applied": np.array([job.get("applied_at") is not None for job in releases], dtype=bool),
        "execution_s": col(lambda jb: jb["C"]),
        "count": np.array([job["count"] for job in releases], dtype=int),
        "measured_time_s": col(lambda jb: jb["t_m"]),
        "overrun": np.array([job["overrun"] for job in releases], dtype=bool),
        "fate": [job["fate"] for job in releases],
    }
    # mean/max delay: the updates released in the window that produced an output (also
    # one that acts after the last pulse)
    in_window = np.array([job["k"] > settle and out for job, out in zip(releases, output)], dtype=bool)
    wd = delays[in_window] if len(delays) else delays
    summary = {"overruns": overruns, "skipped_updates": skipped, **counts,
               "mean_delay_s": float(np.mean(wd)) if len(wd) else math.nan,
               "max_delay_s": float(np.max(wd)) if len(wd) else math.nan,
               "events": j_event}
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
        extras={"u_ff_V": u_ff, "dtheta_rad": dtheta, "b": b, "a": a, "updates": updates,
                "timing": summary},
    )
