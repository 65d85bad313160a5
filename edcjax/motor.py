"""The DC motor of Sandee et al., in the time domain (eq. 1) and the spatial domain (eq. 3).

Time domain, eq. (1)::

    dθ/dt = ω
    dω/dt = ( −(k²/R + B) ω + (k/R) u − d ) / J

Spatial domain, eq. (3), valid while ω > 0 (θ is the independent variable)::

    dt/dθ = 1/ω
    dω/dθ = ( −d(θ)/ω − (k²/R + B) + (k/R) u/ω ) / J

All quantities are SI: rad, s, V, N·m, kg·m².
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

__all__ = ["MotorParams", "PAPER_MOTOR"]


class MotorParams(eqx.Module):
    """Parameters of the DC motor (eq. 1), with the paper's values as defaults.

    Every field is a JAX leaf, so a batch of motors (one per Monte Carlo scenario) is
    simply a ``MotorParams`` whose fields have a leading batch axis.

    Attributes:
        inertia_kgm2: total inertia J = J_m + J_l = 0.83e-4 + 1.0e-4 kg·m².
        torque_constant_Nm_per_A: motor constant k (N·m/A, equal to V·s/rad).
        resistance_ohm: armature resistance R (Ω).
        damping_Nms_per_rad: viscous damping B (N·m·s/rad).

    Example:
        >>> m = MotorParams()
        >>> round(float(m.feedforward_gain_V_s_per_rad), 6)
        0.029071
    """

    inertia_kgm2: float = 1.83e-4
    torque_constant_Nm_per_A: float = 0.028
    resistance_ohm: float = 1.0
    damping_Nms_per_rad: float = 3.0e-5

    # --- derived quantities --------------------------------------------------------
    @property
    def total_damping_Nms_per_rad(self):
        """k²/R + B: back-EMF damping through the armature resistance plus viscous damping."""
        k, R = self.torque_constant_Nm_per_A, self.resistance_ohm
        return k * k / R + self.damping_Nms_per_rad

    @property
    def voltage_to_torque_Nm_per_V(self):
        """k/R: torque per volt at standstill."""
        return self.torque_constant_Nm_per_A / self.resistance_ohm

    @property
    def feedforward_gain_V_s_per_rad(self):
        """K_ff = k + B R / k (eq. 6): the voltage per rad/s that holds a constant speed unloaded."""
        k = self.torque_constant_Nm_per_A
        return k + self.damping_Nms_per_rad * self.resistance_ohm / k

    def steady_state_voltage_V(self, speed_rad_s, load_Nm=0.0):
        """u_e = k ω_e + (B ω_e + d_e) R / k (eq. 6): the voltage that holds ω_e against load d_e."""
        k = self.torque_constant_Nm_per_A
        return k * speed_rad_s + (self.damping_Nms_per_rad * speed_rad_s + load_Nm) * (
            self.resistance_ohm / k
        )

    def steady_state_speed_rad_s(self, voltage_V, load_Nm=0.0):
        """The speed reached with a constant voltage and load (inverse of eq. 6)."""
        return (self.voltage_to_torque_Nm_per_V * voltage_V - load_Nm) / self.total_damping_Nms_per_rad

    # --- vector fields --------------------------------------------------------------
    def time_vector_field(self, theta_rad, omega_rad_s, voltage_V, torque_Nm):
        """Right-hand side of eq. (1): returns (dθ/dt, dω/dt)."""
        domega = (
            -self.total_damping_Nms_per_rad * omega_rad_s
            + self.voltage_to_torque_Nm_per_V * voltage_V
            - torque_Nm
        ) / self.inertia_kgm2
        return omega_rad_s, domega

    def spatial_vector_field(self, time_s, omega_rad_s, voltage_V, torque_Nm):
        """Right-hand side of eq. (3): returns (dt/dθ, dω/dθ). Requires ω > 0."""
        inv_omega = 1.0 / omega_rad_s
        domega = (
            -torque_Nm * inv_omega
            - self.total_damping_Nms_per_rad
            + self.voltage_to_torque_Nm_per_V * voltage_V * inv_omega
        ) / self.inertia_kgm2
        return inv_omega, domega

    def check(self) -> None:
        """Raise ``ValueError`` (one line, naming the field) if a parameter is not physical."""
        for name in (
            "inertia_kgm2",
            "torque_constant_Nm_per_A",
            "resistance_ohm",
        ):
            value = jnp.asarray(getattr(self, name))
            if not bool(jnp.all(value > 0)):
                raise ValueError(f"motor.{name} must be > 0, got {value}")
        if not bool(jnp.all(jnp.asarray(self.damping_Nms_per_rad) >= 0)):
            raise ValueError(
                f"motor.damping_Nms_per_rad must be >= 0, got {self.damping_Nms_per_rad}"
            )


PAPER_MOTOR = MotorParams()
"""The motor of section 2 of the paper: J = 1.83e-4, k = 0.028, R = 1.0, B = 3.0e-5."""
