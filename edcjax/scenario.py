"""A scenario: the plant, the controller, the disturbance and the reference of one run.

A :class:`Scenario` is an equinox Module (a pytree): a batch of scenarios is a Scenario
whose numeric leaves carry a leading batch axis, and ``jax.vmap`` runs them in one call.

The *spec* form (a nested dict with the tables ``motor``, ``encoder``, ``reference``,
``controller``, ``disturbance``) is the same structure as the TOML config; see
:func:`Scenario.from_spec`. The scipy reference (:mod:`edcjax.reference`) reads the same
spec dict with its own, independent code.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import Controller, DiscreteTF, hc1, hc2
from .disturbances import Disturbance
from .motor import MotorParams

__all__ = ["Scenario", "ConstantSpeed"]


class ConstantSpeed(eqx.Module):
    """Constant reference speed ω_r: t_r(θ) = θ / ω_r.

    The simulators only ask the reference for ``speed_rad_s`` at the pulses and for the
    reference time advance over a pulse distance, ``time_advance_s``, so a speed profile
    ω_r(θ) can be added as another class with the same two methods.
    """

    speed_rad_s: float

    def speed_at(self, theta_rad):
        return jnp.broadcast_to(jnp.asarray(self.speed_rad_s), jnp.shape(theta_rad))

    def time_at(self, theta_rad):
        """t_r(θ), the time at which the reference passes θ."""
        return jnp.asarray(theta_rad) / self.speed_rad_s

    def time_advance_s(self, theta_from_rad, theta_to_rad):
        """t_r(θ_to) − t_r(θ_from), computed without forming large absolute times."""
        return (jnp.asarray(theta_to_rad) - theta_from_rad) / self.speed_rad_s


class Scenario(eqx.Module):
    """One event-driven control scenario.

    Attributes:
        motor: the plant (eq. 1). May differ from the nominal motor the controller assumes.
        controller: H(ẑ), e.g. :func:`~edcjax.controllers.hc2`.
        disturbance: d(θ).
        reference: the reference speed (constant for now).
        feedforward_gain_V_s_per_rad: K_ff of eq. (6); u_ff = K_ff ω_r. Defaults to the
            plant's own k + BR/k.
        initial_speed_rad_s: ω at θ = 0, t = 0 (default ω_r).
        ppr: encoder pulses per revolution (static); pulse distance 2π / ppr.
    """

    motor: MotorParams
    controller: Controller
    disturbance: Disturbance
    reference: ConstantSpeed
    feedforward_gain_V_s_per_rad: jnp.ndarray
    initial_speed_rad_s: jnp.ndarray
    ppr: int = eqx.field(static=True, default=1)

    @property
    def pulse_distance_rad(self) -> float:
        return 2.0 * jnp.pi / self.ppr

    @property
    def speed_rad_s(self):
        return self.reference.speed_rad_s

    @classmethod
    def build(
        cls,
        *,
        speed_rad_s: float,
        motor: MotorParams | None = None,
        controller: Controller | None = None,
        disturbance: Disturbance | None = None,
        ppr: int = 1,
        feedforward_gain_V_s_per_rad: float | None = None,
        initial_speed_rad_s: float | None = None,
    ) -> "Scenario":
        """Convenience constructor with the paper's defaults (H_c2, paper motor, 1 PPR)."""
        motor = MotorParams() if motor is None else motor
        controller = hc2() if controller is None else controller
        disturbance = Disturbance.build() if disturbance is None else disturbance
        kff = motor.feedforward_gain_V_s_per_rad if feedforward_gain_V_s_per_rad is None else (
            feedforward_gain_V_s_per_rad
        )
        w0 = speed_rad_s if initial_speed_rad_s is None else initial_speed_rad_s
        return cls(
            motor=jax.tree.map(jnp.asarray, motor),
            controller=controller,
            disturbance=disturbance,
            reference=ConstantSpeed(jnp.asarray(float(speed_rad_s))),
            feedforward_gain_V_s_per_rad=jnp.asarray(kff),
            initial_speed_rad_s=jnp.asarray(float(w0)),
            ppr=int(ppr),
        )

    @classmethod
    def from_spec(cls, spec: dict) -> "Scenario":
        """Build from a validated spec dict (the TOML tables; see the README's schema)."""
        m = spec.get("motor", {})
        motor = MotorParams(
            inertia_kgm2=float(m.get("inertia_kgm2", 1.83e-4)),
            torque_constant_Nm_per_A=float(m.get("torque_constant_Nm_per_A", 0.028)),
            resistance_ohm=float(m.get("resistance_ohm", 1.0)),
            damping_Nms_per_rad=float(m.get("damping_Nms_per_rad", 3.0e-5)),
        )
        speed = float(spec["reference"]["speed_rad_s"])
        c = dict(spec.get("controller", {}))
        conv = {
            "error_time_unit_s": float(c.get("error_time_unit_s", 1e-3)),
            "schedule_speed_unit_rad_s": float(c.get("schedule_speed_unit_rad_s", 1000.0)),
            "sign": float(c.get("sign", -1.0)),
        }
        kind = c.get("type", "Hc2")
        if kind == "Hc1":
            controller = hc1(float(c.get("kp", 1.0)), float(c.get("kd", 12.0)), **conv)
        elif kind == "Hc2":
            controller = hc2(float(c.get("kp", 1.0)), float(c.get("kd", 12.0)), **conv)
        elif kind == "tf":
            controller = DiscreteTF.from_polynomials(c["num"], c["den"], **conv)
        else:
            raise ValueError(f"controller.type must be 'Hc1', 'Hc2' or 'tf', got {kind!r}")
        d = spec.get("disturbance", {})
        disturbance = Disturbance.build(
            load_Nm=float(d.get("load_Nm", 0.0)),
            sines=d.get("sine", ()),
            sheets=d.get("sheets", ()),
            speed_rad_s=speed,
        )
        sim = spec.get("simulation", {})
        return cls.build(
            speed_rad_s=speed,
            motor=motor,
            controller=controller,
            disturbance=disturbance,
            ppr=int(spec.get("encoder", {}).get("ppr", 1)),
            feedforward_gain_V_s_per_rad=c.get("feedforward_gain_V_s_per_rad"),
            initial_speed_rad_s=sim.get("initial_speed_rad_s"),
        )

    def astype(self, dtype) -> "Scenario":
        """The same scenario with every floating leaf cast to ``dtype`` (e.g. float32)."""

        def cast(x):
            x = jnp.asarray(x)
            return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

        return jax.tree.map(cast, self)


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios of identical structure into one batched Scenario."""
    scenarios = list(scenarios)
    leaves = [jax.tree.leaves(sc) for sc in scenarios]
    if any(isinstance(x, jax.core.Tracer) for row in leaves for x in row):
        return jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)
    # Concrete leaves: one batched transfer to the host and a numpy stack per field
    # (jnp.stack of 10,000 scalar device arrays took 18 s; this takes 4).
    treedef = jax.tree.structure(scenarios[0])
    for sc in scenarios[1:]:
        if jax.tree.structure(sc) != treedef:
            raise ValueError("stack: scenarios differ in structure (controller type, number of "
                             "sines or sheet trains, PPR, edge shapes)")
    host = jax.device_get(leaves)
    return jax.tree.unflatten(treedef, [jnp.asarray(np.stack(col)) for col in zip(*host)])


__all__ += ["stack"]
