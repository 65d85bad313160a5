"""Pole placement of the observer-based baseline in plain numpy (paper section 4).

No JAX here: the config of every kind with a ``[baseline]`` table is checked (default
gains designed, observer and PD stability verified) before anything heavy is imported.
:class:`edcjax.observer.ObserverPD` builds on these functions.

A motor is anything with the attributes ``inertia_kgm2``, ``torque_constant_Nm_per_A``,
``resistance_ohm`` and ``damping_Nms_per_rad`` (a :class:`~edcjax.motor.MotorParams`, or
a spec dict through :func:`motor_constants`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DEFAULT_CONTROLLER_POLES", "DEFAULT_OBSERVER_POLES", "DEFAULT_SAMPLE_PERIOD_S",
           "ackermann_gains", "design_gains", "desired_polynomial", "motor_constants",
           "spectral_radii", "zoh_matrices"]

DEFAULT_SAMPLE_PERIOD_S = 0.004
"""T_s of the industrial controller: 250 Hz (paper, section 4)."""

DEFAULT_CONTROLLER_POLES = {"natural_freq_rad_s": 8.0, "damping_ratio": 0.7}
"""Continuous-time closed-loop pole pair of the PD (see :mod:`edcjax.observer`)."""

DEFAULT_OBSERVER_POLES = {"natural_freq_rad_s": 60.0, "damping_ratio": 0.7}
"""Continuous-time pole pair of the observer error (see :mod:`edcjax.observer`)."""


def motor_constants(motor) -> tuple[float, float]:
    """(a, b) of dω/dt = −a ω + b u: a = (k²/R + B)/J [1/s], b = k/(R J) [rad/s²/V].

    ``motor``: a dict of the four motor keys or an object with them as attributes.
    """
    get = motor.get if isinstance(motor, dict) else lambda k: getattr(motor, k)
    J, k = float(get("inertia_kgm2")), float(get("torque_constant_Nm_per_A"))
    R, B = float(get("resistance_ohm")), float(get("damping_Nms_per_rad"))
    return (k * k / R + B) / J, k / (R * J)


def zoh_matrices(motor, sample_period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ (2×2) and Γ (2,) of eq. (1) without disturbance, x = (θ, ω), ZOH over T_s.

    x_{k+1} = Φ x_k + Γ u_k with Φ = [[1, φ₁], [0, E]], Γ = b [φ₂, φ₁], E = e^{−aT},
    φ₁ = (1 − E)/a, φ₂ = (T − φ₁)/a.
    """
    a, b = motor_constants(motor)
    T = float(sample_period_s)
    phi1 = -math.expm1(-a * T) / a
    E, phi2 = math.exp(-a * T), (T - phi1) / a
    return np.array([[1.0, phi1], [0.0, E]]), b * np.array([phi2, phi1])


def desired_polynomial(natural_freq_rad_s: float, damping_ratio: float, T: float):
    """Coefficients (c1, c0) of z² + c1 z + c0 whose roots are exp(s T) of the s-pair."""
    wn, zeta = float(natural_freq_rad_s), float(damping_ratio)
    if not (wn > 0 and zeta > 0):
        raise ValueError(f"poles need natural_freq_rad_s > 0 and damping_ratio > 0, got {wn}, {zeta}")
    if zeta < 1.0:
        r = math.exp(-zeta * wn * T)
        return -2.0 * r * math.cos(wn * math.sqrt(1.0 - zeta * zeta) * T), r * r
    s1 = -wn * (zeta - math.sqrt(zeta * zeta - 1.0))
    s2 = -wn * (zeta + math.sqrt(zeta * zeta - 1.0))
    z1, z2 = math.exp(s1 * T), math.exp(s2 * T)
    return -(z1 + z2), z1 * z2


def ackermann_gains(A: np.ndarray, B: np.ndarray, c1: float, c0: float) -> np.ndarray:
    """K (2,) with eig(A − B Kᵀ) the roots of z² + c1 z + c0 (Ackermann's formula, SISO)."""
    A, B = np.asarray(A, float), np.asarray(B, float).reshape(2)
    W = np.column_stack([B, A @ B])
    p = A @ A + c1 * A + c0 * np.eye(2)
    return np.array([0.0, 1.0]) @ np.linalg.solve(W, p)



def design_gains(motor, sample_period_s: float, *, controller_natural_freq_rad_s: float,
                 controller_damping_ratio: float, observer_natural_freq_rad_s: float,
                 observer_damping_ratio: float) -> dict[str, float]:
    """The four tuning parameters by pole placement at T_s (the :mod:`edcjax.observer` doc).

    Controller: eig(Φ − Γ K) with K = (K_p, K_d) acting on (θ − θ_r, ω − ω_r).
    Observer: eig((I − L C) Φ) = eig(Φ − Φ L C) is the dual problem on (Φᵀ, (C Φ)ᵀ).
    """
    T = float(sample_period_s)
    Phi, Gam = zoh_matrices(motor, T)
    K = ackermann_gains(Phi, Gam, *desired_polynomial(controller_natural_freq_rad_s,
                                                      controller_damping_ratio, T))
    C = np.array([1.0, 0.0])
    L = ackermann_gains(Phi.T, Phi.T @ C, *desired_polynomial(observer_natural_freq_rad_s,
                                                              observer_damping_ratio, T))
    return {"observer_position_gain": float(L[0]), "observer_velocity_gain_per_s": float(L[1]),
            "kp_V_per_rad": float(K[0]), "kd_V_s_per_rad": float(K[1])}


def spectral_radii(gains: dict, motor, sample_period_s: float) -> tuple[float, float]:
    """(ρ of the observer error map (I − L C) Φ, ρ of the state feedback Φ − Γ K)."""
    Phi, Gam = zoh_matrices(motor, sample_period_s)
    L = np.array([float(gains["observer_position_gain"]), float(gains["observer_velocity_gain_per_s"])])
    K = np.array([float(gains["kp_V_per_rad"]), float(gains["kd_V_s_per_rad"])])
    obs = (np.eye(2) - np.outer(L, [1.0, 0.0])) @ Phi
    ctrl = Phi - np.outer(Gam, K)
    rho = lambda M: float(np.max(np.abs(np.linalg.eigvals(M))))  # noqa: E731
    return rho(obs), rho(ctrl)
