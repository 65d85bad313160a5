"""Linear analysis of the event-driven loop in the spatial domain (paper eqs. 6–9, figs 2–5).

The chain, each step a function here:

1. :func:`linearise` — the steady state of eq. (6) and the linearised spatial dynamics of
   eq. (7) in closed form, states (Δt, Δω), inputs (Δu, Δd), output Δt::

       A   = [[0, −1/ω_e²], [0, −(k²/R + B)/(J ω_e)]]
       B_u = [0, (k/R)/(J ω_e)]ᵀ,   B_d = [0, −1/(J ω_e)]ᵀ,   C = [1, 0]

   (:func:`linearise_jacfwd` is the same Jacobian by ``jax.jacfwd`` of the nonlinear
   eq. (3), for checking.) A does not depend on d_e: the load only moves u_e.
2. :func:`discretise` — exact zero-order-hold discretisation over the pulse distance
   Δθ = 2π/PPR (the voltage, and the disturbance, held constant between two pulses),
   by the matrix exponential of the augmented matrix [[A, B], [0, 0]] Δθ. Exported to
   python-control as a ``StateSpace`` with ``dt = Δθ``.
3. :func:`closed_loop` — the loop closed with any ẑ-domain controller (``H_c1`` eq. 8,
   ``H_c2`` eq. 9, or a :class:`~edcjax.controllers.DiscreteTF`), using the controller
   convention of :mod:`edcjax.controllers` (docs/modelling.md §3)::

       e_k  = −Δt_k / error_time_unit_s             (e_t = t_r − t_m = −δt, eq. 4)
       Δu_k = sign · K · H(ẑ) e_k                   (K: root-locus gain multiplier)

   The controller acts *at* pulse k with its direct feedthrough b0, and Δu_k is held over
   [θ_k, θ_{k+1}]. With the defaults (sign −1, ms) this is Δu = K H(ẑ) Δt / 1e-3.
4. Root locus (figs 2, 3), the largest stable gain, the sensitivity from Δd to Δu_d
   (figs 4, 5) and stability maps over (ω_e, Kp, Kd, PPR).
5. :class:`DelayedLoop` — the same loop with a computational delay τ (lecture 6.2): the
   voltage computed at pulse k acts from t_k + τ on (below).
6. :class:`JumpLinearLoop` (:mod:`edcjax.jitter`, re-exported here) — i.i.d. random delays
   τ_k per pulse (execution-time jitter): mean-square stability, stationary variance of e_θ
   under white or sinusoidal disturbances, and the jitter margin.

**Sensitivity (fig. 4).** Δu_d = Δd − (k/R) Δu is the net disturbance after the summing
junction in front of 1/(J ω_e). Since B_d = −(R/k) B_u, Δd enters the plant exactly
like −(R/k) Δu, so with Δd piecewise constant per pulse (like Δu)::

    S(ẑ) = Δu_d / Δd = 1 / (1 + L(ẑ)),   L(ẑ) = (sign K / error_time_unit_s) H(ẑ) P_u(ẑ)

where P_u(ẑ) = C (ẑI − Φ)⁻¹ Γ_u is the discretised plant from Δu to Δt.

**Spatial frequency.** A spatial frequency ν [rad/rad] (angular; "rad⁻¹" in the paper,
read as MATLAB's default rad per unit of the independent variable, docs/modelling.md §3) maps to
ẑ = exp(j ν Δθ); ``'cycles_per_rad'`` is ν / 2π. Every function that takes or returns a
frequency names its unit.

**Computational delay (lecture 6.2).** The voltage computed at pulse k is written τ
seconds later, and the previous one stays on until then. To first order the motor turns
through α = ω_e τ' while the old voltage is still on, where τ = m·T_pulse + τ' with
T_pulse = 2π/(PPR·ω_e) (:func:`pulse_period_s`) and 0 ≤ τ' < T_pulse. Over one pulse
distance Δθ the input is therefore u_{k−m−1} on [θ_k, θ_k + α] and u_{k−m} on
[θ_k + α, θ_{k+1}], and the ZOH of step 2 (:func:`discretise`) splits into two exact
sub-intervals::

    x_{k+1} = Φ2 (Φ1 x_k + Γ1 u_{k−m−1}) + Γ2 u_{k−m}
    Φ1, Γ1 = ZOH over α;   Φ2, Γ2 = ZOH over Δθ − α

closed with H(ẑ) in direct form (docs/modelling.md §3): e_k = −Δt_k / error_time_unit_s,
v_k = Σ b_i e_{k−i} − Σ a_i v_{k−i}, Δu_k = sign · K · v_k. The state is (Δt, Δω, past
errors, past v, the m + 1 voltages not yet applied). With τ = 0 it has the poles of
:func:`closed_loop`.

numpy, scipy and python-control do the analysis; jax only appears in
:func:`linearise_jacfwd` and in the differentiable :func:`spectral_radius_jax`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.optimize

from .controllers import ScheduledPD, hc1, hc2  # noqa: F401  (hc1, hc2: doctest examples)
from .motor import MotorParams

__all__ = [
    "FREQ_UNITS",
    "ClosedLoop",
    "DelayedLoop",
    "DelayDistribution",
    "DiscretePlant",
    "JumpLinearLoop",
    "RootLocus",
    "SensitivityResponse",
    "SpatialLinearisation",
    "closed_loop",
    "closed_loop_poles",
    "controller_coefficients",
    "controller_transfer_function",
    "delayed_closed_loop_matrix",
    "delayed_spectral_radius",
    "discretise",
    "discretise_plant",
    "freq_axis_label",
    "from_rad_per_rad",
    "gain_grid",
    "jitter_analysis",
    "jitter_margin_s",
    "jitter_stability_map",
    "linearise",
    "linearise_jacfwd",
    "max_stable_delay_s",
    "max_stable_gain",
    "max_stable_gain_with_delay",
    "ms_gain_margin",
    "plot_root_locus",
    "plot_sensitivity",
    "plot_stability_map",
    "plot_stability_ppr",
    "pulse_period_s",
    "root_locus",
    "sensitivity_metrics",
    "sensitivity_response",
    "spectral_radius",
    "spectral_radius_jax",
    "stability_map",
    "steady_state",
    "to_rad_per_rad",
]

from .config import FREQ_UNITS, pulse_period_s  # noqa: E402  (shared with validation)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def _motor_numbers(motor: MotorParams) -> tuple[float, float, float, float]:
    """(J, k, R, B) as Python floats (the linear analysis is plain float64 numpy)."""
    return (
        float(motor.inertia_kgm2),
        float(motor.torque_constant_Nm_per_A),
        float(motor.resistance_ohm),
        float(motor.damping_Nms_per_rad),
    )


def _check_speed(speed_rad_s) -> float:
    speed = float(speed_rad_s)
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed_rad_s must be > 0 (eq. 3 needs ω > 0), got {speed_rad_s}")
    return speed


def _pulse_distance_rad(ppr: int) -> float:
    if int(ppr) != ppr or int(ppr) < 1:
        raise ValueError(f"ppr must be an integer >= 1, got {ppr}")
    return 2.0 * math.pi / int(ppr)


def to_rad_per_rad(freq, unit: str):
    """Convert a spatial frequency in ``unit`` to angular spatial frequency ν [rad/rad]."""
    if unit == "rad_per_rad":
        return np.asarray(freq, dtype=float)
    if unit == "cycles_per_rad":
        return 2.0 * math.pi * np.asarray(freq, dtype=float)
    raise ValueError(f"freq_unit must be one of {FREQ_UNITS}, got {unit!r}")


def from_rad_per_rad(nu_rad_per_rad, unit: str):
    """Convert ν [rad/rad] to ``unit`` (``'rad_per_rad'`` or ``'cycles_per_rad'`` = ν/2π)."""
    if unit == "rad_per_rad":
        return np.asarray(nu_rad_per_rad, dtype=float)
    if unit == "cycles_per_rad":
        return np.asarray(nu_rad_per_rad, dtype=float) / (2.0 * math.pi)
    raise ValueError(f"freq_unit must be one of {FREQ_UNITS}, got {unit!r}")


def freq_axis_label(unit: str) -> str:
    """Axis label naming the spatial-frequency unit explicitly."""
    if unit == "rad_per_rad":
        return "spatial frequency ν [rad/rad]  (ẑ = exp(jνΔθ))"
    if unit == "cycles_per_rad":
        return "spatial frequency ν/2π [cycles/rad]"
    raise ValueError(f"freq_unit must be one of {FREQ_UNITS}, got {unit!r}")


# --------------------------------------------------------------------------------------
# 1. steady state (eq. 6) and linearisation (eq. 7)
# --------------------------------------------------------------------------------------
def steady_state(motor: MotorParams, speed_rad_s: float, load_Nm: float = 0.0) -> dict:
    """The steady-state trajectory of eq. (6) at constant speed ω_e and mean load d_e.

    Returns a dict with ``time_per_rad_s`` (t_e = θ / ω_e, i.e. 1/ω_e), ``speed_rad_s``,
    ``load_Nm`` and ``voltage_V`` (u_e = k ω_e + (B ω_e + d_e) R / k).
    """
    speed = _check_speed(speed_rad_s)
    _, k, R, B = _motor_numbers(motor)
    return {
        "time_per_rad_s": 1.0 / speed,
        "speed_rad_s": speed,
        "load_Nm": float(load_Nm),
        "voltage_V": k * speed + (B * speed + float(load_Nm)) * R / k,
    }


@dataclass(frozen=True)
class SpatialLinearisation:
    """The linearised spatial dynamics of eq. (7) around the steady state of eq. (6).

    d/dθ [Δt, Δω]ᵀ = A [Δt, Δω]ᵀ + B [Δu, Δd]ᵀ,   Δy = Δt = C x + D [Δu, Δd]ᵀ.

    Attributes:
        speed_rad_s: ω_e.  load_Nm: d_e.  voltage_V: u_e of eq. (6).
        A: (2, 2) [1/rad-scaled]: d(Δt, Δω)/dθ per unit (Δt [s], Δω [rad/s]).
        B: (2, 2), columns Δu [V] and Δd [N·m].
        C: (1, 2) = [1, 0].  D: (1, 2) = 0.
    """

    speed_rad_s: float
    load_Nm: float
    voltage_V: float
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    @property
    def B_u(self) -> np.ndarray:
        """[0, (k/R)/(J ω_e)]: the voltage input column of eq. (7)."""
        return self.B[:, 0]

    @property
    def B_d(self) -> np.ndarray:
        """[0, −1/(J ω_e)]: the disturbance-torque input column of eq. (7)."""
        return self.B[:, 1]

    def to_statespace(self):
        """The continuous spatial-domain model (eq. 7) as a python-control ``StateSpace``."""
        import control

        return control.StateSpace(
            self.A, self.B, self.C, self.D,
            inputs=["du_V", "dd_Nm"], outputs=["dt_s"], states=["dt_s", "domega_rad_s"],
            name=f"eq7_{self.speed_rad_s:g}rad_s",
        )


def linearise(motor: MotorParams, speed_rad_s: float, load_Nm: float = 0.0) -> SpatialLinearisation:
    """Closed-form linearisation of eq. (3) around the steady state of eq. (6): eq. (7).

    Example:
        >>> lin = linearise(MotorParams(), 388.0)
        >>> float(lin.A[0, 1]) == -1 / 388.0**2
        True
    """
    ss = steady_state(motor, speed_rad_s, load_Nm)
    J, k, R, B = _motor_numbers(motor)
    w = ss["speed_rad_s"]
    A = np.array([[0.0, -1.0 / w**2], [0.0, -(k * k / R + B) / (J * w)]])
    Bm = np.array([[0.0, 0.0], [(k / R) / (J * w), -1.0 / (J * w)]])
    return SpatialLinearisation(
        speed_rad_s=w,
        load_Nm=float(load_Nm),
        voltage_V=ss["voltage_V"],
        A=A,
        B=Bm,
        C=np.array([[1.0, 0.0]]),
        D=np.zeros((1, 2)),
    )


def linearise_jacfwd(motor: MotorParams, speed_rad_s: float, load_Nm: float = 0.0):
    """(A, B) of eq. (7) by ``jax.jacfwd`` of the nonlinear spatial field, eq. (3).

    The Jacobian of :meth:`MotorParams.spatial_vector_field` with respect to the state
    (t, ω) and the inputs (u, d), evaluated at the steady state of eq. (6). Used to check
    :func:`linearise`; runs in float64.
    """
    import jax
    import jax.numpy as jnp

    ss = steady_state(motor, speed_rad_s, load_Nm)
    with jax.enable_x64(True):
        m = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), motor)

        def field(x, inp):
            dt, dw = m.spatial_vector_field(x[0], x[1], inp[0], inp[1])
            return jnp.stack([dt, dw])

        x0 = jnp.array([ss["time_per_rad_s"] * 0.0, ss["speed_rad_s"]], jnp.float64)
        u0 = jnp.array([ss["voltage_V"], ss["load_Nm"]], jnp.float64)
        A = jax.jacfwd(field, argnums=0)(x0, u0)
        B = jax.jacfwd(field, argnums=1)(x0, u0)
        return np.asarray(A), np.asarray(B)


# --------------------------------------------------------------------------------------
# 2. exact ZOH discretisation over Δθ = 2π/PPR
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiscretePlant:
    """Eq. (7) discretised exactly (ZOH) over one pulse distance Δθ.

    x_{k+1} = Φ x_k + Γ [Δu_k, Δd_k]ᵀ,  Δt_k = C x_k, with x = (Δt [s], Δω [rad/s]).
    """

    linearisation: SpatialLinearisation
    pulse_distance_rad: float
    Phi: np.ndarray
    Gamma: np.ndarray

    @property
    def C(self) -> np.ndarray:
        return self.linearisation.C

    @property
    def D(self) -> np.ndarray:
        return self.linearisation.D

    @property
    def Gamma_u(self) -> np.ndarray:
        return self.Gamma[:, 0]

    @property
    def Gamma_d(self) -> np.ndarray:
        return self.Gamma[:, 1]

    @property
    def speed_rad_s(self) -> float:
        return self.linearisation.speed_rad_s

    def to_statespace(self):
        """python-control ``StateSpace`` with ``dt = Δθ`` (the sample *distance*, rad)."""
        import control

        return control.StateSpace(
            self.Phi, self.Gamma, self.C, self.D, self.pulse_distance_rad,
            inputs=["du_V", "dd_Nm"], outputs=["dt_s"], states=["dt_s", "domega_rad_s"],
            name=f"plant_{self.speed_rad_s:g}rad_s",
        )

    def transfer_u(self, z) -> np.ndarray:
        """P_u(ẑ) = C (ẑI − Φ)⁻¹ Γ_u, the plant from Δu [V] to Δt [s], at complex ẑ."""
        z = np.asarray(z, dtype=complex)
        # 2×2 inverse written out: (ẑI − Φ)⁻¹ = adj / det.
        p = self.Phi
        det = (z - p[0, 0]) * (z - p[1, 1]) - p[0, 1] * p[1, 0]
        g = self.Gamma_u
        # first row of adj(ẑI − Φ) = [ẑ − Φ11, Φ01]
        return ((z - p[1, 1]) * g[0] + p[0, 1] * g[1]) / det


def discretise(lin: SpatialLinearisation, pulse_distance_rad: float) -> DiscretePlant:
    """Exact ZOH discretisation of eq. (7) over the sample distance Δθ (rad).

    expm([[A, B], [0, 0]] Δθ) = [[Φ, Γ], [0, I]]: u and d are held constant over each
    pulse distance.
    """
    dth = float(pulse_distance_rad)
    if not (math.isfinite(dth) and dth > 0):
        raise ValueError(f"pulse_distance_rad must be > 0, got {pulse_distance_rad}")
    n, m = lin.A.shape[0], lin.B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = lin.A
    M[:n, n:] = lin.B
    E = scipy.linalg.expm(M * dth)
    return DiscretePlant(linearisation=lin, pulse_distance_rad=dth, Phi=E[:n, :n], Gamma=E[:n, n:])


def discretise_plant(
    motor: MotorParams, speed_rad_s: float, *, ppr: int = 1, load_Nm: float = 0.0
) -> DiscretePlant:
    """:func:`linearise` then :func:`discretise` over Δθ = 2π/PPR."""
    return discretise(linearise(motor, speed_rad_s, load_Nm), _pulse_distance_rad(ppr))


# --------------------------------------------------------------------------------------
# 3. closed loop
# --------------------------------------------------------------------------------------
def controller_coefficients(controller, speed_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of H(ẑ) at ω_e as float64 numpy (powers of ẑ⁻¹, ``a`` without the leading 1).

    Raises ``ValueError`` if the controller has no numerator coefficients or a
    non-finite one.
    """
    import jax

    with jax.enable_x64(True):
        b, a = controller.coefficients(float(speed_rad_s))
        b = np.asarray(b, dtype=np.float64).reshape(-1)
        a = np.asarray(a, dtype=np.float64).reshape(-1)
    if b.size == 0:
        raise ValueError("controller has no numerator coefficients")
    if not (np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
        raise ValueError(f"controller coefficients at {speed_rad_s} rad/s are not finite")
    return b, a


def _convention(controller) -> tuple[float, float]:
    return float(getattr(controller, "sign", -1.0)), float(getattr(controller, "error_time_unit_s", 1e-3))


def _realise(b, a, xp=np):
    """Controllable canonical realisation of H = Σ b_i ẑ⁻ⁱ / (1 + Σ a_i ẑ⁻ⁱ).

    w_k = e_k − Σ a_i w_{k−i},  v_k = b0 e_k + Σ (b_i − b0 a_i) w_{k−i};
    state [w_{k−1}, …, w_{k−N}]. Returns (Ac, Bc, Cc, Dc) with shapes (N,N), (N,), (N,), ().
    """
    nb, na = b.shape[0], a.shape[0]
    N = max(nb - 1, na)
    bp = xp.concatenate([b, xp.zeros(N + 1 - nb, dtype=b.dtype)])
    ap = xp.concatenate([a, xp.zeros(N - na, dtype=b.dtype)])
    Dc = bp[0]
    Cc = bp[1:] - bp[0] * ap
    if N == 0:
        return xp.zeros((0, 0), b.dtype), xp.zeros((0,), b.dtype), Cc, Dc
    shift = xp.eye(N - 1, N, dtype=b.dtype) if N > 1 else xp.zeros((0, N), b.dtype)
    Ac = xp.concatenate([-ap[None, :], shift], axis=0)
    Bc = xp.concatenate([xp.ones((1,), b.dtype), xp.zeros((N - 1,), b.dtype)])
    return Ac, Bc, Cc, Dc


def _closed_loop_matrices(Phi, Gu, Gd, b, a, k_over_R, s_over_unit, xp=np):
    """Closed-loop (A, B_d, rows for Δt, Δu, Δu_d) of plant + controller (see ClosedLoop).

    ``s_over_unit`` = sign · K / error_time_unit_s, so Δu = s_over_unit · H(ẑ)(−Δt).
    """
    Ac, Bc, Cc, Dc = _realise(b, a, xp)
    N = Ac.shape[0]
    C = xp.array([1.0, 0.0], dtype=Phi.dtype)
    # Δu = s (Cc xc + Dc e), e = −C x  (s = s_over_unit absorbs 1/unit in e)
    ku_x = -s_over_unit * Dc * C  # (2,)
    ku_c = s_over_unit * Cc  # (N,)
    top = xp.concatenate([Phi + Gu[:, None] * ku_x[None, :], Gu[:, None] * ku_c[None, :]], axis=1)
    bottom = xp.concatenate([-Bc[:, None] * C[None, :], Ac], axis=1)
    A = xp.concatenate([top, bottom], axis=0)
    Bd = xp.concatenate([Gd, xp.zeros((N,), Phi.dtype)])
    row_t = xp.concatenate([C, xp.zeros((N,), Phi.dtype)])
    row_u = xp.concatenate([ku_x, ku_c])
    row_ud = -k_over_R * row_u
    return A, Bd, row_t, row_u, row_ud


@dataclass(frozen=True)
class ClosedLoop:
    """The discretised plant (eq. 7, ZOH) in feedback with H(ẑ), at one ω_e.

    State X = (Δt, Δω, controller states). Input Δd [N·m] (held per pulse). Outputs at
    pulse k: Δt_k [s], Δu_k [V], Δu_d,k = Δd_k − (k/R) Δu_k [N·m] (fig. 4)::

        X_{k+1} = A X_k + B_d Δd_k

    Attributes:
        plant: the :class:`DiscretePlant`.
        b, a: H's coefficients at ω_e (powers of ẑ⁻¹).
        sign, error_time_unit_s: the controller convention (docs/modelling.md §3).
        gain: the loop-gain multiplier K that scales H (1 = the nominal controller).
    """

    plant: DiscretePlant
    b: np.ndarray
    a: np.ndarray
    sign: float
    error_time_unit_s: float
    gain: float
    A: np.ndarray = field(repr=False)
    B_d: np.ndarray = field(repr=False)
    C_t: np.ndarray = field(repr=False)
    C_u: np.ndarray = field(repr=False)
    C_ud: np.ndarray = field(repr=False)

    @property
    def speed_rad_s(self) -> float:
        return self.plant.speed_rad_s

    @property
    def poles(self) -> np.ndarray:
        """Closed-loop poles in the ẑ-plane (eigenvalues of A)."""
        return np.linalg.eigvals(self.A)

    @property
    def spectral_radius(self) -> float:
        """max |pole|; the loop is asymptotically stable iff this is < 1."""
        return float(np.max(np.abs(self.poles)))

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def controller_response(self, z) -> np.ndarray:
        """H(ẑ) at complex ẑ (the controller as written in eqs. 8, 9, without K)."""
        zi = 1.0 / np.asarray(z, dtype=complex)
        num = np.polyval(self.b[::-1], zi)
        den = 1.0 + zi * np.polyval(self.a[::-1], zi) if self.a.size else np.ones_like(zi)
        return num / den

    def loop_gain(self, z) -> np.ndarray:
        """L(ẑ) = (sign K / error_time_unit_s) H(ẑ) P_u(ẑ): the loop broken at Δu_d.

        Going round from Δu_d: Δt = −(R/k) P_u Δu_d, Δu = −(sign K/unit) H Δt, and the
        junction adds −(k/R) Δu = −L Δu_d. With the default sign −1, P_u(1⁺) < 0 (more
        voltage, earlier pulses), so L > 0 at low frequency: negative feedback.
        """
        s = self.sign * self.gain / self.error_time_unit_s
        return s * self.controller_response(z) * self.plant.transfer_u(z)

    def sensitivity(self, freq_rad_per_rad) -> np.ndarray:
        """S = Δu_d/Δd = 1/(1 + L(ẑ)) at ẑ = exp(j ν Δθ), ν in rad/rad (fig. 5)."""
        z = np.exp(1j * np.asarray(freq_rad_per_rad, dtype=float) * self.plant.pulse_distance_rad)
        return 1.0 / (1.0 + self.loop_gain(z))

    def to_statespace(self):
        """python-control ``StateSpace`` (dt = Δθ) from Δd to (Δt, Δu, Δu_d)."""
        import control

        C = np.stack([self.C_t, self.C_u, self.C_ud])
        D = np.array([[0.0], [0.0], [1.0]])
        return control.StateSpace(
            self.A, self.B_d[:, None], C, D, self.plant.pulse_distance_rad,
            inputs=["dd_Nm"], outputs=["dt_s", "du_V", "dud_Nm"],
            name=f"closed_loop_{self.speed_rad_s:g}rad_s",
        )

    def disturbance_response(self, disturbance_Nm: Sequence[float]) -> dict:
        """Response to Δd_k (held over [θ_k, θ_{k+1}]) from rest: arrays at pulses.

        Returns arrays at pulses k = 1 … n (after Δd_0 … Δd_{n−1}): ``dt_s`` (Δt_k),
        ``du_V`` (Δu_k, computed at the pulse and held over the next pulse distance) and
        ``dud_Nm`` (Δu_d,k = Δd_k − (k/R) Δu_k, with Δd_n taken equal to Δd_{n−1}).
        """
        d = np.asarray(disturbance_Nm, dtype=float).reshape(-1)
        X = np.zeros(self.A.shape[0])
        out = np.zeros((d.size, self.A.shape[0]))
        for i, dk in enumerate(d):
            X = self.A @ X + self.B_d * dk
            out[i] = X
        du = out @ self.C_u
        return {"dt_s": out @ self.C_t, "du_V": du,
                "dud_Nm": np.concatenate([d[1:], d[-1:]]) + out @ self.C_ud}


def closed_loop(
    motor: MotorParams,
    controller,
    speed_rad_s: float,
    *,
    ppr: int = 1,
    load_Nm: float = 0.0,
    gain: float = 1.0,
    plant: DiscretePlant | None = None,
    coefficients: tuple | None = None,
) -> ClosedLoop:
    """Close the loop of the ZOH plant (eq. 7) with H(ẑ) at ω_e (eqs. 8, 9; docs/modelling.md §3).

    Args:
        motor: the plant parameters.
        controller: anything with ``coefficients(speed_rad_s) -> (b, a)`` and the
            ``sign`` / ``error_time_unit_s`` convention (``hc1()``, ``hc2()``,
            ``DiscreteTF``). It is scheduled at ω_e.
        speed_rad_s: ω_e.
        ppr: encoder pulses per revolution; Δθ = 2π/PPR.
        load_Nm: d_e (moves u_e only; eq. 7 does not depend on it).
        gain: root-locus multiplier K of H.
        plant: a precomputed :func:`discretise_plant` (for speed in sweeps).
        coefficients: precomputed ``controller.coefficients(ω_e)`` (for speed in sweeps);
            the controller then only supplies its sign/unit convention.

    Example:
        >>> round(closed_loop(MotorParams(), hc1(), 200.0).spectral_radius, 3)
        2.115
    """
    if plant is None:
        plant = discretise_plant(motor, speed_rad_s, ppr=ppr, load_Nm=load_Nm)
    if coefficients is None:
        b, a = controller_coefficients(controller, plant.speed_rad_s)
    else:
        b, a = (np.asarray(c, dtype=np.float64).reshape(-1) for c in coefficients)
    sign, unit = _convention(controller)
    return _assemble(plant, b, a, sign, unit, float(gain))


def _assemble(plant: DiscretePlant, b, a, sign: float, unit: float, gain: float) -> ClosedLoop:
    lin = plant.linearisation
    k_over_R = float(-lin.B_u[1] / lin.B_d[1])  # B_u / (−B_d) = k/R (eq. 7)
    A, Bd, ct, cu, cud = _closed_loop_matrices(
        plant.Phi, plant.Gamma_u, plant.Gamma_d, b, a, k_over_R, sign * gain / unit
    )
    return ClosedLoop(plant=plant, b=b, a=a, sign=sign, error_time_unit_s=unit, gain=gain,
                      A=A, B_d=Bd, C_t=ct, C_u=cu, C_ud=cud)


def controller_transfer_function(controller, speed_rad_s: float, *, ppr: int = 1):
    """H(ẑ) at ω_e as a python-control ``TransferFunction`` with dt = 2π/PPR.

    Numerator and denominator in descending powers of ẑ. The negative-feedback
    controller seen from Δt is (sign / error_time_unit_s) · H(ẑ): Δu = −that · Δt.
    """
    import control

    b, a = controller_coefficients(controller, speed_rad_s)
    N = max(b.size - 1, a.size)
    num = np.concatenate([b, np.zeros(N + 1 - b.size)])
    den = np.concatenate([[1.0], a, np.zeros(N - a.size)])
    return control.TransferFunction(num, den, _pulse_distance_rad(ppr))


def closed_loop_poles(motor, controller, speed_rad_s, *, ppr=1, gain=1.0) -> np.ndarray:
    """Poles of :func:`closed_loop` (ẑ-plane)."""
    return closed_loop(motor, controller, speed_rad_s, ppr=ppr, gain=gain).poles


def spectral_radius(motor, controller, speed_rad_s, *, ppr=1, gain=1.0) -> float:
    """Spectral radius of :func:`closed_loop` (< 1: stable)."""
    return closed_loop(motor, controller, speed_rad_s, ppr=ppr, gain=gain).spectral_radius


# --------------------------------------------------------------------------------------
# 4. root locus and largest stable gain (figs 2, 3)
# --------------------------------------------------------------------------------------
def gain_grid(gain_range: Sequence[float] = (0.0, 30.0), n: int = 400) -> np.ndarray:
    """Gains for a root locus: geometric spacing (resolves small K), with 0 (if in range)
    and exactly 1 included."""
    lo, hi = float(gain_range[0]), float(gain_range[1])
    if not (0.0 <= lo < hi and math.isfinite(hi)):
        raise ValueError(f"gain_range must satisfy 0 <= lo < hi, got {gain_range}")
    start = lo if lo > 0 else hi * 1e-6
    g = np.geomspace(start, hi, int(n))
    extra = [1.0] if lo <= 1.0 <= hi else []
    if lo == 0.0:
        extra.append(0.0)
    return np.unique(np.concatenate([g, extra]))


def _track(poles: np.ndarray) -> np.ndarray:
    """Reorder poles (n_gains, n_poles) so that each column is a continuous branch."""
    out = poles.copy()
    for i in range(1, out.shape[0]):
        cost = np.abs(out[i - 1][:, None] - out[i][None, :])
        _, col = scipy.optimize.linear_sum_assignment(cost)
        out[i] = out[i][col]
    return out


@dataclass(frozen=True)
class RootLocus:
    """Closed-loop poles against the gain multiplier K, one locus per speed.

    Attributes:
        label: the controller's name (e.g. ``'Hc1'``).
        speeds_rad_s: (n_speeds,).
        gains: (n_gains,), includes 1.0 if in range.
        poles: (n_speeds, n_gains, n_poles) complex, tracked into continuous branches.
        spectral_radius: (n_speeds, n_gains).
        ppr: encoder pulses per revolution.
    """

    label: str
    speeds_rad_s: np.ndarray
    gains: np.ndarray
    poles: np.ndarray
    spectral_radius: np.ndarray
    ppr: int = 1

    def poles_at(self, gain: float = 1.0) -> np.ndarray:
        """(n_speeds, n_poles) poles at the grid gain nearest ``gain``."""
        i = int(np.argmin(np.abs(self.gains - gain)))
        return self.poles[:, i, :]

    def to_pandas(self):
        """Long table: speed_rad_s, gain, branch, real, imag, abs."""
        import pandas as pd

        npl = self.poles.shape[-1]
        S, G, P = np.meshgrid(self.speeds_rad_s, self.gains, np.arange(npl), indexing="ij")
        return pd.DataFrame({
            "controller": self.label,
            "speed_rad_s": S.ravel(),
            "gain": G.ravel(),
            "branch": P.ravel(),
            "real": self.poles.real.ravel(),
            "imag": self.poles.imag.ravel(),
            "abs": np.abs(self.poles).ravel(),
        })


def root_locus(
    motor: MotorParams,
    controller,
    speeds_rad_s: Sequence[float] = (200.0, 300.0, 400.0, 500.0),
    gains: Sequence[float] | None = None,
    *,
    ppr: int = 1,
    label: str | None = None,
) -> RootLocus:
    """Root locus of the closed loop (figs 2 and 3): poles for each K in ``gains``.

    Example:
        >>> rl = root_locus(MotorParams(), hc2(), [388.0], [0.0, 1.0])
        >>> rl.poles.shape
        (1, 2, 3)
    """
    gains = gain_grid() if gains is None else np.asarray(gains, dtype=float)
    speeds = np.asarray(speeds_rad_s, dtype=float).reshape(-1)
    all_poles = []
    for w in speeds:
        plant = discretise_plant(motor, w, ppr=ppr)
        coef = controller_coefficients(controller, w)
        p = np.stack([closed_loop(motor, controller, w, gain=g, plant=plant, coefficients=coef).poles
                      for g in gains])
        all_poles.append(_track(p))
    poles = np.stack(all_poles)
    return RootLocus(
        label=label or type(controller).__name__,
        speeds_rad_s=speeds,
        gains=gains,
        poles=poles,
        spectral_radius=np.max(np.abs(poles), axis=-1),
        ppr=int(ppr),
    )


def max_stable_gain(
    motor: MotorParams,
    controller,
    speed_rad_s: float,
    *,
    ppr: int = 1,
    gain_range: Sequence[float] = (0.0, 30.0),
    n_scan: int = 400,
    xtol: float = 1e-10,
) -> float:
    """The largest K such that the loop is stable for every gain in (lo, K).

    At K = 0 the plant's integrator pole sits at ẑ = 1 (ρ = 1), so the scan starts just
    above ``lo``: a geometric scan of ``n_scan`` gains finds the first gain with ρ ≥ 1
    and ``brentq`` locates the crossing of ρ(K) = 1 between it and the last stable one.

    Returns ``inf`` if the loop is stable over the whole scanned range, and ``nan`` if it
    is not stable even at the smallest scanned gain (e.g. a wrong sign convention).
    """
    plant = discretise_plant(motor, speed_rad_s, ppr=ppr)
    coef = controller_coefficients(controller, speed_rad_s)

    def rho(g):
        return closed_loop(motor, controller, speed_rad_s, gain=g, plant=plant,
                           coefficients=coef).spectral_radius

    grid = gain_grid(gain_range, n_scan)
    grid = grid[grid > 0]
    r = np.array([rho(g) for g in grid])
    bad = np.nonzero(r >= 1.0)[0]
    if bad.size == 0:
        return math.inf
    i = int(bad[0])
    if i == 0:
        return math.nan
    return float(scipy.optimize.brentq(lambda g: rho(g) - 1.0, grid[i - 1], grid[i], xtol=xtol))


# --------------------------------------------------------------------------------------
# 5. sensitivity Δd → Δu_d (figs 4, 5)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensitivityResponse:
    """|S| = |Δu_d/Δd| on a spatial-frequency grid (fig. 5).

    Attributes:
        freq: (n,) spatial frequency in ``freq_unit``.
        freq_unit: ``'rad_per_rad'`` or ``'cycles_per_rad'``.
        response: (n,) complex S(exp(j ν Δθ)).
        speed_rad_s, pulse_distance_rad, label.
    """

    freq: np.ndarray
    freq_unit: str
    response: np.ndarray
    speed_rad_s: float
    pulse_distance_rad: float
    label: str = ""

    @property
    def magnitude(self) -> np.ndarray:
        return np.abs(self.response)

    @property
    def magnitude_dB(self) -> np.ndarray:
        return 20.0 * np.log10(self.magnitude)

    @property
    def freq_rad_per_rad(self) -> np.ndarray:
        return to_rad_per_rad(self.freq, self.freq_unit)

    def to_pandas(self):
        import pandas as pd

        return pd.DataFrame({
            f"freq_{self.freq_unit}": self.freq,
            "magnitude": self.magnitude,
            "magnitude_dB": self.magnitude_dB,
            "phase_deg": np.degrees(np.angle(self.response)),
        })


def _nyquist_rad_per_rad(pulse_distance_rad: float) -> float:
    return math.pi / pulse_distance_rad


def sensitivity_response(
    motor: MotorParams,
    controller,
    speed_rad_s: float = 388.0,
    *,
    ppr: int = 1,
    freq=None,
    freq_unit: str = "rad_per_rad",
    n: int = 2000,
    gain: float = 1.0,
    label: str = "",
) -> SensitivityResponse:
    """S(ẑ) = Δu_d/Δd = 1/(1 + L(ẑ)) of the discretised loop (figs 4, 5).

    ``freq`` in ``freq_unit``; by default ``n`` log-spaced points from 1e-4 rad/rad up to
    the spatial Nyquist frequency π/Δθ (0.5 rad/rad at 1 PPR).
    """
    cl = closed_loop(motor, controller, speed_rad_s, ppr=ppr, gain=gain)
    dth = cl.plant.pulse_distance_rad
    if freq is None:
        nu = np.geomspace(1e-4, _nyquist_rad_per_rad(dth), int(n))
        freq = from_rad_per_rad(nu, freq_unit)
    freq = np.asarray(freq, dtype=float)
    return SensitivityResponse(
        freq=freq,
        freq_unit=freq_unit,
        response=cl.sensitivity(to_rad_per_rad(freq, freq_unit)),
        speed_rad_s=float(speed_rad_s),
        pulse_distance_rad=dth,
        label=label,
    )


def _first_crossing(f, grid: np.ndarray, level: float) -> float:
    """First ν in ``grid`` where f(ν) rises through ``level`` (refined by brentq); nan if none."""
    v = f(grid) - level
    idx = np.nonzero((v[:-1] < 0) & (v[1:] >= 0))[0]
    if idx.size == 0:
        return math.nan
    i = int(idx[0])
    return float(scipy.optimize.brentq(lambda x: float(f(np.array([x]))[0]) - level,
                                       grid[i], grid[i + 1], xtol=1e-14, rtol=1e-12))


def sensitivity_metrics(
    motor: MotorParams,
    controller,
    speed_rad_s: float = 388.0,
    *,
    ppr: int = 1,
    freq_unit: str = "rad_per_rad",
    probe_freq: float = 8.0e-3,
    gain: float = 1.0,
    n: int = 20000,
) -> dict:
    """Headline numbers of fig. 5, frequencies in ``freq_unit``.

    Returns a dict with ``freq_unit``; ``crossover_unity`` (first frequency where |S|
    rises through 1 — the attenuation bandwidth); ``crossover_minus3dB`` (first
    frequency where |S| rises through 1/√2); ``probe_freq`` and ``magnitude_at_probe``
    (|S| at ``probe_freq``, by default the paper's 8.0e-3 rad⁻¹, read in ``freq_unit``);
    ``peak_magnitude`` and ``peak_freq`` (max |S| up to the spatial Nyquist frequency
    π/Δθ); ``spectral_radius`` and ``stable`` (S is meaningful only when stable).
    """
    cl = closed_loop(motor, controller, speed_rad_s, ppr=ppr, gain=gain)
    dth = cl.plant.pulse_distance_rad
    nu = np.geomspace(1e-6, _nyquist_rad_per_rad(dth), int(n))

    def mag(x):
        return np.abs(cl.sensitivity(x))

    m = mag(nu)
    ipk = int(np.argmax(m))
    lo, hi = nu[max(ipk - 1, 0)], nu[min(ipk + 1, nu.size - 1)]
    if ipk in (0, nu.size - 1):
        nu_pk = nu[ipk]
    else:
        res = scipy.optimize.minimize_scalar(lambda x: -mag(np.array([x]))[0], bounds=(lo, hi),
                                             method="bounded", options={"xatol": 1e-14})
        nu_pk = float(res.x)

    def conv(x):
        return float(from_rad_per_rad(x, freq_unit))

    probe_nu = float(to_rad_per_rad(probe_freq, freq_unit))
    return {
        "speed_rad_s": float(speed_rad_s),
        "ppr": int(ppr),
        "freq_unit": freq_unit,
        "crossover_unity": conv(_first_crossing(mag, nu, 1.0)),
        "crossover_minus3dB": conv(_first_crossing(mag, nu, 10 ** (-3.0 / 20.0))),
        "probe_freq": float(probe_freq),
        "magnitude_at_probe": float(mag(np.array([probe_nu]))[0]),
        "peak_magnitude": float(mag(np.array([nu_pk]))[0]),
        "peak_freq": conv(nu_pk),
        "nyquist_freq": conv(_nyquist_rad_per_rad(dth)),
        "spectral_radius": cl.spectral_radius,
        "stable": cl.stable,
    }


# --------------------------------------------------------------------------------------
# 6. stability maps
# --------------------------------------------------------------------------------------
def stability_map(
    motor: MotorParams,
    family: ScheduledPD,
    speeds_rad_s: Sequence[float],
    kp_values: Sequence[float],
    kd_values: Sequence[float],
    *,
    ppr_values: Sequence[int] = (1,),
    label: str | None = None,
):
    """Spectral radius over the grid (PPR, ω_e, Kp, Kd) for a PD family (eqs. 8, 9).

    ``family`` fixes the scheduling exponents and the convention (e.g. ``hc2()``); its
    Kp and Kd are replaced by the grid values. Returns a long pandas table with columns
    controller, ppr, speed_rad_s, kp, kd, spectral_radius (per pulse),
    spectral_radius_per_rev (ρ^PPR: the decay per revolution, comparable across PPR) and
    stable (ρ < 1).
    """
    import pandas as pd

    KP, KD = (v.ravel() for v in np.meshgrid(np.asarray(kp_values, float),
                                             np.asarray(kd_values, float), indexing="ij"))
    # One vectorised coefficients() call per speed: kp and kd are leaves that broadcast.
    grid_ctrl = ScheduledPD(
        kp=KP, kd=KD,
        gain_exponent=float(family.gain_exponent), kd_exponent=float(family.kd_exponent),
        error_time_unit_s=family.error_time_unit_s,
        schedule_speed_unit_rad_s=family.schedule_speed_unit_rad_s,
        sign=family.sign,
    )
    sign, unit = _convention(family)
    rows = []
    for w in speeds_rad_s:
        import jax

        with jax.enable_x64(True):
            b_all, _ = grid_ctrl.coefficients(float(w))
            b_all = np.asarray(b_all, dtype=np.float64)  # (2, n_grid)
        for ppr in ppr_values:
            plant = discretise_plant(motor, w, ppr=int(ppr))
            for i in range(KP.size):
                r = _assemble(plant, b_all[:, i], np.zeros(0), sign, unit, 1.0).spectral_radius
                rows.append((label or "PD", int(ppr), float(w), float(KP[i]), float(KD[i]), r,
                             r ** int(ppr), r < 1.0))
    return pd.DataFrame(rows, columns=["controller", "ppr", "speed_rad_s", "kp", "kd",
                                       "spectral_radius", "spectral_radius_per_rev", "stable"])


# --------------------------------------------------------------------------------------
# 7. computational delay (lecture 6.2): the ZOH split at θ_k + ω_e τ
# --------------------------------------------------------------------------------------
def _split_delay(delay_s: float, period_s: float) -> tuple[int, float]:
    """(m, τ'/T) with τ = (m + τ'/T)·T, 0 ≤ τ'/T < 1 (robust to rounding at integers)."""
    r = float(delay_s) / period_s
    m = math.floor(r)
    frac = r - m
    if frac > 1.0 - 1e-12:
        m, frac = m + 1, 0.0
    return m, max(frac, 0.0)


class DelayedLoop:
    """The linearised loop with a computational delay τ at one (motor, controller, ω_e,
    PPR): the ZOH plant of eq. (7) with the input switched at θ_k + ω_e τ (module docstring).

    The linearisation and H's coefficients are computed once, so that sweeps over τ and
    the gain multiplier K are cheap.

    Example:
        >>> loop = DelayedLoop(MotorParams(), hc2(), 388.0)
        >>> round(loop.spectral_radius(0.0), 3)
        0.929
    """

    def __init__(self, motor: MotorParams, controller, speed_rad_s: float, *, ppr: int = 1):
        self.linearisation = linearise(motor, speed_rad_s)
        self.speed_rad_s = self.linearisation.speed_rad_s
        self.ppr = int(ppr)
        self.pulse_distance_rad = _pulse_distance_rad(ppr)
        self.period_s = pulse_period_s(speed_rad_s, ppr)
        self.b, self.a = controller_coefficients(controller, speed_rad_s)
        self.sign, self.error_time_unit_s = _convention(controller)

    def _zoh_u(self, angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, Γ_u) of :func:`discretise` over ``angle_rad`` ≥ 0 (identity and 0 at 0)."""
        if angle_rad == 0.0:  # τ' = 0: the old voltage is never on
            return np.eye(2), np.zeros(2)
        plant = discretise(self.linearisation, angle_rad)
        return plant.Phi, plant.Gamma_u

    def matrix(self, delay_s: float, gain: float = 1.0) -> np.ndarray:
        """Closed-loop matrix M of X_{k+1} = M X_k.

        X = (Δt [s], Δω [rad/s], e_{k−1}…, v_{k−1}…, u_{k−1}, …, u_{k−m−1}).
        """
        if not (math.isfinite(float(delay_s)) and float(delay_s) >= 0):
            raise ValueError(f"delay_s must be finite and >= 0, got {delay_s}")
        dth = self.pulse_distance_rad
        m, frac = _split_delay(delay_s, self.period_s)
        alpha = frac * dth
        Phi1, Gam1 = self._zoh_u(alpha)
        Phi2, Gam2 = self._zoh_u(dth - alpha)
        b, a = self.b, self.a
        ne, na, nq = b.size - 1, a.size, m + 1
        ie, iv, iq = 2, 2 + ne, 2 + ne + na
        n = iq + nq
        row_e = np.zeros(n)
        row_e[0] = -1.0 / self.error_time_unit_s  # e_k = t_r − t_m = −Δt_k (eq. 4)
        row_v = b[0] * row_e
        for i in range(ne):
            row_v[ie + i] += b[i + 1]
        for i in range(na):
            row_v[iv + i] -= a[i]
        row_u = self.sign * gain * row_v

        M = np.zeros((n, n))
        M[:2, :2] = Phi2 @ Phi1
        M[:2, iq + m] += Phi2 @ Gam1  # u_{k−m−1} acts over the first α rad
        if m == 0:
            M[:2, :] += np.outer(Gam2, row_u)  # u_k itself, from θ_k + α on
        else:
            M[:2, iq + m - 1] += Gam2  # u_{k−m}
        if ne:
            M[ie] = row_e
            for i in range(1, ne):
                M[ie + i, ie + i - 1] = 1.0
        if na:
            M[iv] = row_v
            for i in range(1, na):
                M[iv + i, iv + i - 1] = 1.0
        M[iq] = row_u
        for j in range(1, nq):
            M[iq + j, iq + j - 1] = 1.0
        return M

    def spectral_radius(self, delay_s: float, gain: float = 1.0) -> float:
        """max |eig M|; the loop is stable iff < 1."""
        return float(np.max(np.abs(np.linalg.eigvals(self.matrix(delay_s, gain)))))

    def max_stable_gain(self, delay_s: float, *, gain_max: float = 100.0,
                        n_grid: int = 400) -> float:
        """The largest loop-gain multiplier K such that the loop is stable for every gain in
        (0, K): the gain margin the delay leaves.

        M(K) is affine in K (only the rows fed by Δu scale), so it is assembled twice.
        Returns NaN if unstable at small K, inf if stable up to ``gain_max``.
        """
        M0 = self.matrix(delay_s, 0.0)
        dM = self.matrix(delay_s, 1.0) - M0

        def f(k):
            return float(np.max(np.abs(np.linalg.eigvals(M0 + k * dM)))) - 1.0

        ks = np.linspace(0.0, gain_max, int(n_grid))[1:]
        lo = ks[0] * 1e-3
        if f(lo) >= 0:
            return math.nan
        for k in ks:
            if f(k) >= 0:
                return float(scipy.optimize.brentq(f, lo, k, xtol=1e-10, rtol=1e-10))
            lo = k
        return math.inf

    def max_stable_delay_s(self, *, max_fraction: float = 10.0, n_grid: int = 400,
                           gain: float = 1.0) -> tuple[float, str]:
        """The largest τ such that the loop is stable for every delay in [0, τ).

        Scans ρ(τ) on ``n_grid`` points of [0, max_fraction·T_pulse] and refines the
        first crossing of ρ = 1 with brentq. Returns (τ [s], note): τ = 0 with note
        "unstable without delay" if ρ(0) ≥ 1; τ = inf if ρ < 1 over the whole range.
        """
        T = self.period_s

        def f(tau):
            return self.spectral_radius(tau, gain) - 1.0

        if f(0.0) >= 0:
            return 0.0, "unstable without delay"
        taus = np.linspace(0.0, max_fraction * T, int(n_grid))
        for lo, hi in itertools.pairwise(taus):
            if f(hi) >= 0:
                tau = scipy.optimize.brentq(f, lo, hi, xtol=1e-12 * T, rtol=1e-12)
                return float(tau), "first crossing of rho = 1"
        return math.inf, f"stable over the searched range (tau <= {max_fraction:g} T_pulse)"


def delayed_closed_loop_matrix(motor: MotorParams, controller, speed_rad_s: float,
                               delay_s: float, *, ppr: int = 1, gain: float = 1.0) -> np.ndarray:
    """Closed-loop matrix X_{k+1} = M X_k of the linearised loop with computational delay τ.

    X = (Δt [s], Δω [rad/s], e_{k−1}…, v_{k−1}…, u_{k−1}, …, u_{k−m−1}); see the module
    docstring for the model. ``controller`` is any object with ``coefficients(ω)`` and the
    ``sign`` / ``error_time_unit_s`` convention (``hc1()``, ``hc2()``, ``DiscreteTF``).

    Example:
        >>> M = delayed_closed_loop_matrix(MotorParams(), hc2(), 388.0, 0.0)
        >>> round(float(max(abs(np.linalg.eigvals(M)))), 3)
        0.929
    """
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).matrix(delay_s, gain)


def delayed_spectral_radius(motor: MotorParams, controller, speed_rad_s: float, delay_s: float,
                            *, ppr: int = 1, gain: float = 1.0) -> float:
    """max |eig| of :func:`delayed_closed_loop_matrix`; stable iff < 1."""
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).spectral_radius(delay_s, gain)


def max_stable_gain_with_delay(motor: MotorParams, controller, speed_rad_s: float,
                               delay_s: float, *, ppr: int = 1, gain_max: float = 100.0,
                               n_grid: int = 400) -> float:
    """:meth:`DelayedLoop.max_stable_gain`."""
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).max_stable_gain(
        delay_s, gain_max=gain_max, n_grid=n_grid)


def max_stable_delay_s(motor: MotorParams, controller, speed_rad_s: float, *, ppr: int = 1,
                       max_fraction: float = 10.0, n_grid: int = 400,
                       gain: float = 1.0) -> tuple[float, str]:
    """:meth:`DelayedLoop.max_stable_delay_s`."""
    return DelayedLoop(motor, controller, speed_rad_s, ppr=ppr).max_stable_delay_s(
        max_fraction=max_fraction, n_grid=n_grid, gain=gain)


# --------------------------------------------------------------------------------------
# 8. differentiable spectral radius (for gradient-based tuning)
# --------------------------------------------------------------------------------------
def spectral_radius_jax(motor: MotorParams, controller, speed_rad_s, *, ppr: int = 1, gain=1.0):
    """Closed-loop spectral radius as a differentiable JAX function.

    Same loop as :func:`closed_loop` (ZOH of eq. 7 by ``jax.scipy.linalg.expm``, the
    controller's direct-form coefficients, eigenvalues by ``jnp.linalg.eigvals``), so
    ``jax.grad`` works with respect to the motor's and the controller's leaves (e.g.
    ``kp``, ``kd``, ``gain_exponent``, ``kd_exponent`` of a :class:`ScheduledPD`), to
    ``speed_rad_s`` and ``gain``. The order of H must be static. Call it with x64 on
    for float64 accuracy; not differentiable where two poles of largest modulus that are
    not a conjugate pair coincide.

    Example:
        >>> import jax
        >>> g = jax.grad(lambda c: spectral_radius_jax(MotorParams(), c, 388.0))(hc2())
        >>> bool(g.kd < 0)   # more derivative action shrinks ρ at 388 rad/s
        True
    """
    import jax
    import jax.numpy as jnp

    dth = _pulse_distance_rad(ppr)
    w = jnp.asarray(speed_rad_s)
    J, k, R, B = (motor.inertia_kgm2, motor.torque_constant_Nm_per_A, motor.resistance_ohm,
                  motor.damping_Nms_per_rad)
    zero = jnp.zeros_like(w)
    A = jnp.stack([jnp.stack([zero, -1.0 / w**2]),
                   jnp.stack([zero, -(k * k / R + B) / (J * w)])])
    Bu = jnp.stack([zero, (k / R) / (J * w)])
    M = jnp.zeros((3, 3), dtype=A.dtype).at[:2, :2].set(A * dth).at[:2, 2].set(Bu * dth)
    E = jax.scipy.linalg.expm(M)
    Phi, Gu = E[:2, :2], E[:2, 2]
    b, a = controller.coefficients(w)
    b = jnp.asarray(b, A.dtype)
    a = jnp.asarray(a, A.dtype)
    sign, unit = _convention(controller)
    Acl, *_ = _closed_loop_matrices(Phi, Gu, jnp.zeros_like(Gu), b, a, 0.0, sign * gain / unit, xp=jnp)
    return jnp.max(jnp.abs(jnp.linalg.eigvals(Acl)))


# --------------------------------------------------------------------------------------
# 9. plots (figs 2, 3, 5 and stability heat maps): drawn by edcjax.plots
# --------------------------------------------------------------------------------------
def plot_root_locus(locus: RootLocus, *, ax=None, title: str | None = None, window=None,
                    inset="auto"):
    """Root locus in the style of figs 2 and 3 (:func:`edcjax.plots.root_locus_plot`)."""
    from .plots import root_locus_plot

    return root_locus_plot(locus, ax=ax, title=title, window=window, inset=inset)


def plot_sensitivity(responses, *, ax=None, db: bool = True, title: str | None = None,
                     marks: Sequence[float] = (8.0e-3,), **markers):
    """Bode magnitude of S = Δu_d/Δd (fig. 5; :func:`edcjax.plots.sensitivity_plot`,
    which also takes ``crossover``, ``probe`` and ``paper_bandwidth``)."""
    from .plots import sensitivity_plot

    first = responses if isinstance(responses, SensitivityResponse) else responses[0]
    markers.setdefault("freq_axis_label", freq_axis_label(first.freq_unit))
    return sensitivity_plot(responses, ax=ax, db=db, title=title, marks=marks, **markers)


def plot_stability_map(frame, *, value: str = "spectral_radius", title: str | None = None):
    """Heat maps over (Kp, Kd) (:func:`edcjax.plots.stability_map_plot`)."""
    from .plots import stability_map_plot

    return stability_map_plot(frame, value=value, title=title)


def plot_stability_ppr(frame, *, title: str | None = None):
    """Heat map of ρ over (ω_e, PPR) (:func:`edcjax.plots.stability_ppr_plot`)."""
    from .plots import stability_ppr_plot

    return stability_ppr_plot(frame, title=title)


# --------------------------------------------------------------------------------------
# 10. random delays (issue 20): the jump-linear loop, in its own module
# --------------------------------------------------------------------------------------
# edcjax.jitter uses DelayedLoop above, importing it at call time, so this import has no
# cycle whichever module is imported first.
from .jitter import (DelayDistribution, JumpLinearLoop, jitter_analysis, jitter_margin_s,  # noqa: E402
                     jitter_stability_map, ms_gain_margin)
