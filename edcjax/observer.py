"""The industrial baseline: an observer-based, time-driven PD controller (paper section 4).

The paper compares its event-driven controller with "the originally implemented
observer-based controller", which "operates with an encoder having a resolution of 12 PPR
and at a sample frequency of 250 Hz" (section 4), and which has four tuning parameters
(section 5). It does not describe that observer (it is in Sandee's thesis, ref. [1]), so
this module designs one that a practitioner would recognise (docs/modelling.md §4), in the family of
the asynchronous-measurement observers of the paper's introduction (refs. [3, 8, 9]).

**Measurement.** The encoder hardware counts pulses and time-stamps each one (pulse n is
at θ = n Δθ exactly, Δθ = 2π / PPR). At a sample instant t_k the software reads the count
n and the stamp t_p of the last pulse. The measured position *at the sample instant* is
the last pulse position extrapolated with the observer's own predicted speed::

    θ_m(t_k) = n Δθ + ω̂⁻_k · (t_k − t_p)

(the ``"estimate"`` variant whose operations :func:`edcjax.cpuload.observer_op_counts`
counts). With 12 PPR at 388 rad/s there are ≈ 3 pulses per 4 ms sample, so the
extrapolation spans at most one pulse interval (1.35 ms); with 1 PPR it spans up to
16 ms and the same pulse is re-used for about four samples.

**Observer** (a Luenberger observer in "current" form on the ZOH-discretised nominal motor
model (1), no disturbance model; x = (θ, ω), u held over each sample)::

    innovation:  ε_k = θ_m(t_k) − θ̂⁻_k
    correction:  θ̂_k = θ̂⁻_k + ℓ_θ ε_k,    ω̂_k = ω̂⁻_k + ℓ_ω ε_k
    control:     u_k = u_ff + K_p (θ_r(t_k) − θ̂_k) + K_d (ω_r − ω̂_k),   u_ff = K_ff ω_r  (eq. 6)
    prediction:  x̂⁻_{k+1} = Φ x̂_k + Γ u_k,   (Φ, Γ) = ZOH of eq. (1) over T_s

The four tuning parameters (paper, section 5: "4 instead of 2") are the observer gains
ℓ_θ [rad/rad] and ℓ_ω [(rad/s)/rad = 1/s] and the PD gains K_p [V/rad] and K_d [V·s/rad].
The PD acts on the position error θ_r − θ̂ and on its derivative ω_r − ω̂ (the observer
provides the velocity, so nothing is differenced). Like the event-driven PD (section 3.2,
docs/modelling.md §4) it has no integrator: a constant load leaves a constant position error, which
is invisible in print. The observer has no load model either, so under a constant load
d its speed estimate carries a constant bias (+0.11 rad/s for d = 1 mN·m with the
defaults) and the offset is 0.0997 rad rather than (R/k) d / K_p = 0.0865 rad; again
constant, hence invisible.

**Design procedure** (pole placement at T_s; :meth:`ObserverPD.design`). With the pulse
measured at the sample instant (t_p = t_k) the separation principle holds: the closed
loop has the controller poles eig(Φ − Γ K) and the observer poles eig((I − L C) Φ),
C = [1, 0]. Each pair is placed at z = exp(s T_s) for a continuous pair
s² + 2 ζ ω_n s + ω_n² with Ackermann's formula.

- *Controller poles*, ω_n = 8.0 rad/s, ζ = 0.7. Section 3.1 says the industrial design
  took its bandwidth from the main disturbance at 8.0e-3 rad⁻¹ "in combination with the
  maximum velocity": 8.0e-3 × 388 = 3.10 rad/s. The event-driven H_c2 attenuates that
  component to |S| = 0.30 (docs/modelling.md §3). ω_n = 8.0, ζ = 0.7 gives the baseline the same
  |S| = 0.30 at 3.10 rad/s (:meth:`ObserverPD.sensitivity`: the sampled loop with its
  observer, nominal plant), so the two controllers are designed to the same
  disturbance-rejection requirement and differ in how they measure and how often they
  update. Result: K_p = 0.4127 V/rad, K_d = 0.04397 V·s/rad.
- *Observer poles*, ω_n = 60 rad/s, ζ = 0.7: 7.5 times faster than the controller, so
  the estimation lag is small next to the loop's, yet ≈ 6 samples per observer time
  constant (ζ ω_n T_s = 0.17), well inside the 250 Hz rate. The pulse positions are exact, so a
  fast observer amplifies nothing but the timer resolution. Result: ℓ_θ = 0.2725,
  ℓ_ω = 11.07 s⁻¹ (spectral radius 0.845 per sample).

With these defaults the baseline meets the 0.25 rad spec at 388 rad/s on the paper-like
disturbance of ``experiments/paper_comparison.toml``: 0.141 rad over the 5 s window, where
the event-driven H_c2 is calibrated to 0.150 rad (:mod:`edcjax.calibration`, in the
``compare`` job).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .controllers import Command, Controller, ControlLaw, Measurement, OperatingPoint
from .motor import MotorParams
from .observer_design import (  # noqa: F401  (constants re-exported)
    DEFAULT_CONTROLLER_POLES,
    DEFAULT_OBSERVER_POLES,
    DEFAULT_SAMPLE_PERIOD_S,
    ackermann_gains,
    design_gains,
)

__all__ = [
    "ObserverLaw",
    "DEFAULT_CONTROLLER_POLES",
    "DEFAULT_OBSERVER_POLES",
    "DEFAULT_SAMPLE_PERIOD_S",
    "ObserverPD",
    "ackermann_gains",
    "zoh_model",
]



def _model_constants(model: MotorParams):
    """(a, b) of the model dω/dt = −a ω + b u: a = (k²/R + B)/J [1/s], b = k/(R J) [rad/s²/V]."""
    J = model.inertia_kgm2
    return model.total_damping_Nms_per_rad / J, model.voltage_to_torque_Nm_per_V / J


def _zoh_coefficients(a, tau, xp=jnp):
    """E = e^{−aτ}, φ₁ = (1 − E)/a, φ₂ = (τ − φ₁)/a: the ZOH integrals of dω/dt = −aω + c."""
    phi1 = -xp.expm1(-a * tau) / a
    return xp.exp(-a * tau), phi1, (tau - phi1) / a


def zoh_model(model: MotorParams, sample_period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ (2×2) and Γ (2,) of eq. (1) without disturbance, x = (θ, ω), ZOH over T_s (numpy).

    x_{k+1} = Φ x_k + Γ u_k with Φ = [[1, φ₁], [0, E]], Γ = b [φ₂, φ₁].
    """
    a, b = (float(v) for v in _model_constants(model))
    E, phi1, phi2 = _zoh_coefficients(a, float(sample_period_s), np)
    return np.array([[1.0, phi1], [0.0, E]]), b * np.array([phi2, phi1])


class ObserverPD(Controller):
    """The observer-based time-driven PD baseline (module docstring; paper section 4).

    Attributes:
        observer_position_gain: ℓ_θ [rad/rad], the fraction of the innovation added to θ̂.
        observer_velocity_gain_per_s: ℓ_ω [1/s], rad/s added to ω̂ per rad of innovation.
        kp_V_per_rad: K_p, volts per rad of estimated position error θ_r − θ̂.
        kd_V_s_per_rad: K_d, volts per rad/s of estimated speed error ω_r − ω̂.
        model: the nominal motor the observer predicts with (may differ from the plant).
        sample_period_s: T_s (static; default 4 ms = 250 Hz): the period the gains are
            designed for and the observer predicts over. A
            :class:`~edcjax.loops.TimeDriven` loop must sample at it; in an
            :class:`~edcjax.loops.EventDriven` loop it should be the nominal pulse period.

    The defaults come from :meth:`design` with :data:`DEFAULT_CONTROLLER_POLES` and
    :data:`DEFAULT_OBSERVER_POLES` at T_s = 4 ms on the paper motor.

    Example:
        >>> c = ObserverPD.design()
        >>> round(float(c.kp_V_per_rad), 4), round(float(c.observer_velocity_gain_per_s), 3)
        (0.4127, 11.068)
        >>> round(c.observer_spectral_radius(), 4)
        0.8454

        The baseline of the paper: 12 PPR, sampled by the :class:`~edcjax.loops.TimeDriven`
        loop at the controller's T_s, under a constant load of 1 mN·m:

        >>> from edcjax import Disturbance, Scenario, TimeDriven, Window, simulate
        >>> sc = Scenario.build(speed_rad_s=388.0, controller=c, ppr=12,
        ...                     disturbance=Disturbance.build(load_Nm=1e-3))
        >>> res = simulate(sc, TimeDriven(sample_period_s=c.sample_period_s), Window.of(1000, 900))
        >>> res.loop, round(float(res.summary.mean_position_error_rad), 4)
        ('time_driven', 0.0998)

        (R/k) d / K_p alone would be 0.0865 rad: the observer has no load model, so under
        the load its speed estimate is biased by ≈ +0.11 rad/s and K_d adds to the offset
        (module docstring).
    """

    observer_position_gain: float = 0.27254828281768306
    observer_velocity_gain_per_s: float = 11.068241029871364
    kp_V_per_rad: float = 0.41266907668305625
    kd_V_s_per_rad: float = 0.04397471319780364
    model: MotorParams = MotorParams()
    sample_period_s: float = eqx.field(static=True, default=DEFAULT_SAMPLE_PERIOD_S)

    @classmethod
    def design(
        cls,
        *,
        sample_period_s: float = DEFAULT_SAMPLE_PERIOD_S,
        model: MotorParams | None = None,
        controller_natural_freq_rad_s: float = DEFAULT_CONTROLLER_POLES["natural_freq_rad_s"],
        controller_damping_ratio: float = DEFAULT_CONTROLLER_POLES["damping_ratio"],
        observer_natural_freq_rad_s: float = DEFAULT_OBSERVER_POLES["natural_freq_rad_s"],
        observer_damping_ratio: float = DEFAULT_OBSERVER_POLES["damping_ratio"],
    ) -> ObserverPD:
        """Pole placement at T_s (module docstring): PD and observer pole pairs z = e^{sT_s}.

        Controller: eig(Φ − Γ K) with K = (K_p, K_d) acting on (θ − θ_r, ω − ω_r).
        Observer: eig((I − L C) Φ) = eig(Φ − Φ L C) is the dual problem on (Φᵀ, (C Φ)ᵀ).
        """
        model = MotorParams() if model is None else model
        T = float(sample_period_s)
        if not T > 0:
            raise ValueError(f"baseline.sample_period_s must be > 0, got {T}")
        gains = design_gains(
            model, T, controller_natural_freq_rad_s=controller_natural_freq_rad_s,
            controller_damping_ratio=controller_damping_ratio,
            observer_natural_freq_rad_s=observer_natural_freq_rad_s,
            observer_damping_ratio=observer_damping_ratio)
        return cls(
            **gains,
            model=model,
            sample_period_s=T,
        )

    # --- analysis (numpy, outside jit) -------------------------------------------------
    def observer_matrix(self) -> np.ndarray:
        """(I − L C) Φ: the observer error map per sample with the pulse at the sample instant."""
        Phi, _ = zoh_model(self.model, self.sample_period_s)
        L = np.array([float(self.observer_position_gain), float(self.observer_velocity_gain_per_s)])
        return (np.eye(2) - np.outer(L, [1.0, 0.0])) @ Phi

    def controller_matrix(self) -> np.ndarray:
        """Φ − Γ K: the state-feedback map per sample on the nominal model."""
        Phi, Gam = zoh_model(self.model, self.sample_period_s)
        K = np.array([float(self.kp_V_per_rad), float(self.kd_V_s_per_rad)])
        return Phi - np.outer(Gam, K)

    def observer_spectral_radius(self) -> float:
        """Spectral radius of :meth:`observer_matrix` (< 1: the observer converges)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.observer_matrix()))))

    def controller_spectral_radius(self) -> float:
        """Spectral radius of :meth:`controller_matrix` (< 1: the PD stabilises the model)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.controller_matrix()))))

    def closed_loop_matrices(self, plant: MotorParams | None = None):
        """(A, B_d, C_S) of the sampled loop, pulse at the sample instant (age 0), numpy.

        State (θ − θ_r, ω − ω_r, θ̂⁻ − θ_r, ω̂⁻ − ω_r) at the sample instants; input the
        disturbance torque d held over the sample; output the net torque
        (k/R) Δu − d on the plant. ``plant`` defaults to the observer's model.
        """
        plant = self.model if plant is None else plant
        T = self.sample_period_s
        Phi_p, Gam_p = zoh_model(plant, T)
        Phi, Gam = zoh_model(self.model, T)
        k_R = float(plant.voltage_to_torque_Nm_per_V)
        K = np.array([float(self.kp_V_per_rad), float(self.kd_V_s_per_rad)])
        L = np.array([float(self.observer_position_gain), float(self.observer_velocity_gain_per_s)])
        LC = np.outer(L, [1.0, 0.0])
        Xh = np.hstack([LC, np.eye(2) - LC])  # x̂ = x̂⁻ + L C (x − x̂⁻)
        U = -K @ Xh  # Δu = −K x̂
        A = np.vstack([np.hstack([Phi_p, np.zeros((2, 2))]) + np.outer(Gam_p, U), Phi @ Xh + np.outer(Gam, U)])
        B_d = np.concatenate([-Gam_p / k_R, np.zeros(2)])
        return A, B_d, k_R * U

    def sensitivity(self, freq_rad_s, plant: MotorParams | None = None) -> np.ndarray:
        """|S| at temporal frequencies ω [rad/s]: net torque over disturbance torque.

        The transfer from Δd to Δu_d of the paper's fig. 4/5, for the sampled baseline loop
        (:meth:`closed_loop_matrices`) evaluated at z = e^{jωT_s}. A spatial frequency ν
        [rad/rad] at speed ω_r is ω = ν ω_r (section 3.1).
        """
        A, B_d, C_u = self.closed_loop_matrices(plant)
        w = np.atleast_1d(np.asarray(freq_rad_s, float))
        z = np.exp(1j * w * self.sample_period_s)
        H = np.array([C_u @ np.linalg.solve(zi * np.eye(4) - A, B_d) for zi in z])
        return np.abs(1.0 - H).reshape(np.shape(freq_rad_s))

    def tuning_parameters(self) -> dict:
        """The four tuning parameters (paper, section 5)."""
        return {
            "observer_position_gain": self.observer_position_gain,
            "observer_velocity_gain_per_s": self.observer_velocity_gain_per_s,
            "kp_V_per_rad": self.kp_V_per_rad,
            "kd_V_s_per_rad": self.kd_V_s_per_rad,
        }

    # --- the per-sample maps (jnp; used inside the time-driven scan) -------------------
    def prediction_coefficients(self, dtype=None):
        """(E, φ₁, φ₂, a, b) of the model over T_s as jnp scalars (see :func:`zoh_model`)."""
        a, b = _model_constants(self.model)
        a = jnp.asarray(a, dtype)
        b = jnp.asarray(b, dtype)
        E, phi1, phi2 = _zoh_coefficients(a, jnp.asarray(self.sample_period_s, dtype))
        return E, phi1, phi2, a, b

    def law(self, op: OperatingPoint, dtype=None) -> ObserverLaw:
        """The observer + PD at ω_r with the ZOH prediction over T_s (module docstring)."""
        dtype = jnp.result_type(op.speed_rad_s) if dtype is None else dtype
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        E, phi1, phi2, a_m, b_m = self.prediction_coefficients(dtype)
        uff, wr = f(op.feedforward_V), f(op.speed_rad_s)
        return ObserverLaw(
            L1=f(self.observer_position_gain), L2=f(self.observer_velocity_gain_per_s),
            Kp=f(self.kp_V_per_rad), Kd=f(self.kd_V_s_per_rad), E=E, phi1=phi1, phi2=phi2,
            b_m=b_m, c0_m=b_m * uff - a_m * wr, feedforward_V=uff, speed_rad_s=wr,
            realisation=self.realisation)


class ObserverLaw(ControlLaw):
    """The observer + PD of :class:`ObserverPD` as one update (module docstring).

    State (ê⁻, Δω̂⁻, z): the predicted position error θ_r − θ̂⁻ and speed deviation
    ω̂⁻ − ω_r (deviations, as the loops carry), and, for the output-first form, the
    precomputed part z = C x_c of the next output. Measurement y = θ_r − θ_m with
    θ_m = n Δθ + ω̂⁻ · (t_k − t_p): the newest pulse extrapolated with the predicted speed.

    ``"direct"``: correct, control, (write), predict — the equations in their order.
    ``"state_space"`` (lecture 6.3.5): Δu = z + D y is written first, then
    x_c⁺ = F x_c + G y + H Δu_applied + c and z⁺ = C x_c⁺. The same loop up to rounding.
    The observer always predicts with the voltage actually applied (after the limit).
    """

    L1: jnp.ndarray
    L2: jnp.ndarray
    Kp: jnp.ndarray
    Kd: jnp.ndarray
    E: jnp.ndarray
    phi1: jnp.ndarray
    phi2: jnp.ndarray
    b_m: jnp.ndarray
    c0_m: jnp.ndarray
    feedforward_V: jnp.ndarray
    speed_rad_s: jnp.ndarray
    realisation: str = eqx.field(static=True)

    def init(self):
        zero = jnp.zeros((), self.feedforward_V.dtype)
        return (zero, zero, zero)

    def _saturate(self, du, limit):
        if limit is None:
            return du
        return limit(self.feedforward_V + du) - self.feedforward_V

    def step(self, state, measurement: Measurement, limit):
        L1, L2, Kp, Kd = self.L1, self.L2, self.Kp, self.Kd
        E, phi1, phi2, b_m, c0_m = self.E, self.phi1, self.phi2, self.b_m, self.c0_m
        uff = self.feedforward_V
        eh_pr, dwh_pr, z = state
        y = (measurement.reference_minus_pulse_rad
             - (self.speed_rad_s + dwh_pr) * measurement.pulse_age_s)
        if self.realisation == "direct":
            innov = eh_pr - y  # θ_m − θ̂⁻
            eh = eh_pr - L1 * innov
            dwh = dwh_pr + L2 * innov
            du_cmd = Kp * eh - Kd * dwh
            du = self._saturate(du_cmd, limit)  # the observer predicts with the voltage applied
            cm = b_m * du + c0_m
            state = (eh - phi1 * dwh - phi2 * cm, E * dwh + phi1 * cm, z)
        else:
            Cc = (Kp * (1.0 - L1) - Kd * L2, -Kd)
            Dc = Kp * L1 + Kd * L2
            F = ((1.0 - L1) - phi1 * L2, -phi1, E * L2, E)
            G = (L1 + phi1 * L2, -E * L2)
            H = (-phi2 * b_m, phi1 * b_m)
            cst = (-phi2 * c0_m, phi1 * c0_m)
            du_cmd = z + Dc * y
            du = self._saturate(du_cmd, limit)
            # --- after the output write
            eh_pr_n = F[0] * eh_pr + F[1] * dwh_pr + G[0] * y + H[0] * du + cst[0]
            dwh_pr_n = F[2] * eh_pr + F[3] * dwh_pr + G[1] * y + H[1] * du + cst[1]
            z_n = Cc[0] * eh_pr_n + Cc[1] * dwh_pr_n
            innov = eh_pr - y  # the corrected estimates, for the trace only
            eh, dwh = eh_pr - L1 * innov, dwh_pr + L2 * innov
            state = (eh_pr_n, dwh_pr_n, z_n)
        aux = {"estimated_position_error_rad": eh, "estimated_speed_error_rad_s": dwh}
        return Command(uff + du_cmd, uff + du, du), state, aux
