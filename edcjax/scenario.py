"""A scenario: everything that can differ between two runs, as one pytree.

A :class:`Scenario` is an equinox Module of six parts, each a Module of its own::

    Scenario(plant=Plant(...),            # the motor (eq. 1), optional armature inductance
             encoder=Encoder(...),        # PPR, slot errors, timer resolution/wrap, clock drift,
                                          #   missed pulses, pulse faults (edcjax.timing)
             controller=hc2(),            # any Controller (edcjax.controllers, edcjax.observer)
             actuator=Actuator(...),      # voltage limit, PWM drive, computational delay or
                                          #   the update timing (edcjax.timing.UpdateTiming)
             disturbance=Disturbance.build(...),
             reference=ConstantSpeed(388.0))   # or a SpeedProfile (docs/startup.md §1)

Every float is a leaf: ``jax.vmap`` runs a batch (leaves with a leading axis, e.g. from
:func:`stack`), ``jax.grad`` differentiates with respect to any of them, and a Monte Carlo
sweep can draw any of them. Optional effects are ``None`` when absent: that is part of the
pytree's *structure* (as are the PPR, the controller's type and realisation, the number of
sines and sheet trains), so a batch groups scenarios of one structure, and a scenario
without a delay, a limit or an inductance costs nothing for them. How a scenario is
*solved* (the loop, its sub-steps, the window) is not part of it: see :func:`edcjax.simulate`.

The constructors check what they can (``__check_init__``) and raise one-line
``ValueError``s naming the field; values that are traced (inside ``jit``/``grad``) are
checked when the scenario is built outside.

The *spec* form (a nested dict with the TOML tables ``motor``, ``encoder``, ``reference``,
``controller``, ``baseline``, ``actuator``, ``disturbance``, ``simulation``) is read by the
one builder :func:`edcjax.builder.scenario_from_spec`. The scipy references
(:mod:`edcjax.reference`) read the same dicts with their own, independent code.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import Controller, hc2
from .disturbances import Disturbance
from .drive import PWMDrive
from .motor import MotorParams
from .profiles import SpeedProfile
from .timing import PulseFaults, UpdateTiming
# One host-side "concrete or traced" test for the whole package (the timing modules' checks).
from .timing._checks import check_nonneg as _check_nonneg
from .timing._checks import concrete as _concrete
from .timing._checks import require as _require

__all__ = ["Actuator", "ConstantSpeed", "Encoder", "Plant", "Scenario", "stack"]


def _check_positive(name, x, *, allow_zero=False):
    """``x`` finite and > 0 (>= 0 with ``allow_zero``); silent when traced. The package's one
    check (:func:`edcjax.timing._checks.check_nonneg`, also :mod:`edcjax.profiles`')."""
    _check_nonneg(name, x, positive=not allow_zero)


def _leaf(x):
    return None if x is None else jnp.asarray(x)


def _num(x):
    """A leaf as a JAX array: arrays and tracers as they are, Python numbers via float()."""
    if isinstance(x, (jax.Array, np.ndarray, np.generic)) or isinstance(x, jax.core.Tracer):
        return jnp.asarray(x)
    return jnp.asarray(float(x))


def _is_concrete_zero(x) -> bool:
    """None, or a concrete all-zero value (the "none" of an optional effect); a traced
    value is never taken for zero (it is drawn or tuned)."""
    if x is None:
        return True
    v = _concrete(x)
    return v is not None and not np.any(v)


class _Part(eqx.Module):
    def replace(self, **changes):
        """A copy with fields changed (the constructor's checks run again):
        ``sc.actuator.replace(delay_s=jnp.asarray(2e-3))`` keeps the voltage limit."""
        return dataclasses.replace(self, **changes)


class ConstantSpeed(_Part):
    """Constant reference speed ω_r: t_r(θ) = θ / ω_r.

    The 0.4 loops only ask the reference for ``speed_rad_s`` and for the reference time
    advance over a pulse distance, ``time_advance_s``. A speed profile ω_r(θ) is
    :class:`~edcjax.profiles.SpeedProfile` (docs/startup.md §1); this class has the same
    methods (``angle_at``, ``angle_advance_rad``, ``acceleration_at`` = 0, …) for code that
    takes either, and stays the 0.4 path bit for bit.
    """

    speed_rad_s: jnp.ndarray

    def __check_init__(self):
        _check_positive("reference.speed_rad_s", self.speed_rad_s)

    def speed_at(self, theta_rad):
        return jnp.broadcast_to(jnp.asarray(self.speed_rad_s), jnp.shape(theta_rad))

    def time_at(self, theta_rad):
        """t_r(θ), the time at which the reference passes θ."""
        return jnp.asarray(theta_rad) / self.speed_rad_s

    def time_advance_s(self, theta_from_rad, theta_to_rad):
        """t_r(θ_to) − t_r(θ_from), computed without forming large absolute times."""
        return (jnp.asarray(theta_to_rad) - theta_from_rad) / self.speed_rad_s

    # The rest of the SpeedProfile interface (docs/startup.md §1), for code that takes either
    # reference (the time-domain loop, the start-up); the 0.4 loops do not call these.
    def angle_at(self, time_s):
        """θ_r(t) = ω_r t."""
        return self.speed_rad_s * jnp.asarray(time_s)

    def angle_advance_rad(self, theta_rad, dt_s):
        """θ_r(t_r(θ) + δt) − θ = ω_r δt."""
        return jnp.broadcast_to(self.speed_rad_s * jnp.asarray(dt_s),
                                jnp.broadcast_shapes(jnp.shape(theta_rad), jnp.shape(dt_s)))

    def acceleration_at(self, theta_rad):
        """a_r = 0."""
        return jnp.zeros_like(self.speed_at(theta_rad))

    def dspeed_dtheta_at(self, theta_rad):
        """dω_r/dθ = 0."""
        return jnp.zeros_like(self.speed_at(theta_rad))

    def feedforward_V(self, theta_rad, kff):
        """u_ff = K_ff ω_r (eq. 6; no acceleration term)."""
        return kff * self.speed_at(theta_rad)

    @property
    def final_speed_rad_s(self):
        """ω_r (host-side numpy), as :attr:`SpeedProfile.final_speed_rad_s`."""
        return np.asarray(self.speed_rad_s, dtype=float)

    min_speed_rad_s = max_speed_rad_s = final_speed_rad_s


class Plant(_Part):
    """The motor of eq. (1), optionally with its armature inductance (third order).

    Attributes:
        motor: J, k, R, B (:class:`~edcjax.motor.MotorParams`). May differ from the nominal
            motor a controller assumes.
        inductance_H: L; ``None`` is the paper's second-order model. With L the current is
            a state, di/dt = (u − R i − k ω)/L, and the integrator must resolve L/R.
        initial_speed_rad_s: ω at θ = 0, t = 0; ``None`` means ω_r (filled in by
            :class:`Scenario`).
    """

    motor: MotorParams = MotorParams()
    inductance_H: jnp.ndarray | None = None
    initial_speed_rad_s: jnp.ndarray | None = None

    def __check_init__(self):
        _check_positive("motor.inductance_H", self.inductance_H)
        _check_positive("simulation.initial_speed_rad_s", self.initial_speed_rad_s)
        for name in ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm"):
            _check_positive(f"motor.{name}", getattr(self.motor, name))
        _check_positive("motor.damping_Nms_per_rad", self.motor.damping_Nms_per_rad,
                        allow_zero=True)

    @property
    def third_order(self) -> bool:
        return self.inductance_H is not None


class Encoder(_Part):
    """The encoder and the timer that stamps its pulses.

    Attributes:
        ppr: pulses per revolution (static); pulse distance Δθ = 2π / ppr.
        slot_errors_rad: ε_j, shape (ppr,): pulse n sits at n Δθ + ε_(n mod ppr) (the
            event-driven loop takes the angles relative to ε_0) while the controller
            assumes n Δθ. Eccentricity: ε_j = a sin(2πj/PPR + φ). ``None``: a perfect disc.
        timer_resolution_s: the pulse time stamps are quantised to multiples of this
            (event-driven: rounded; time-driven: a free-running timer, floored). ``None``
            or 0: exact stamps.
        missed_pulse_probability: each pulse is lost (not counted, not stamped) with this
            probability, drawn from ``missed_pulse_seed`` by pulse index (time-driven loop).
        missed_pulse_seed: the seed of those draws (an integer leaf).
        missed_slots: boolean mask (ppr,) of slots that never produce a pulse.
        clock_drift_ppm: ρ, the controller clock's rate error: c(t) = (1 + ρ·10⁻⁶)·t (issue 20,
            docs/timing.md §5). Pulses are stamped on c, the reference time t_r(θ) = θ/ω_r and the
            baseline's sample instants k·T_s are on c; execution times, fixed delays and task
            periods stay true seconds. The reported e_θ = θ_r − θ is the TRUE one, so with drift it
            ramps by −ρ·10⁻⁶·ω_r·t (the motor runs fast by ρ when ρ > 0). ``None`` or 0: a perfect clock.
        timer_wrap_s: W = 2^bits·timer_resolution_s: the software sees the stamps modulo W and
            unwraps by adding (stamp_j − stamp_(j−1)) mod W. Must exceed the pulse interval
            2π/(PPR·ω_r) at the reference speed (else every interval loses whole wraps).
            ``None``: a timer that never wraps.
        faults: :class:`~edcjax.timing.PulseFaults` (missed and spurious pulses, plausibility
            window; both loops, docs/timing.md §6), or ``None``. The older
            ``missed_pulse_probability``/``missed_slots`` above stay the time-driven loop's
            encoder-errors model.
    """

    ppr: int = eqx.field(static=True, default=1)
    slot_errors_rad: jnp.ndarray | None = None
    timer_resolution_s: jnp.ndarray | None = None
    missed_pulse_probability: jnp.ndarray | None = None
    missed_pulse_seed: jnp.ndarray | None = None
    missed_slots: jnp.ndarray | None = None
    clock_drift_ppm: jnp.ndarray | None = None
    timer_wrap_s: jnp.ndarray | None = None
    faults: PulseFaults | None = None

    def __check_init__(self):
        _require(isinstance(self.ppr, int | np.integer) and self.ppr >= 1,
                 f"encoder.ppr must be an integer >= 1, got {self.ppr!r}")
        eps = _concrete(self.slot_errors_rad)
        if eps is not None:
            _require(eps.shape[-1:] == (self.ppr,),
                     f"encoder.slot_errors_rad must have shape ({self.ppr},) (one per slot), "
                     f"got {eps.shape}")
            _require(bool(np.all(np.isfinite(eps)))
                     and float(np.max(np.abs(eps), initial=0.0)) < math.pi / self.ppr,
                     "encoder.slot_errors_rad must be finite and smaller than half a pulse "
                     "distance")
        _check_positive("encoder.timer_resolution_s", self.timer_resolution_s, allow_zero=True)
        p = _concrete(self.missed_pulse_probability)
        if p is not None:
            _require(bool(np.all(np.isfinite(p) & (p >= 0) & (p < 1))),
                     f"encoder.missed_pulse_probability must be in [0, 1), got {p}")
        if self.missed_slots is not None and not isinstance(self.missed_slots, jax.core.Tracer):
            shape = np.shape(self.missed_slots)
            _require(shape[-1:] == (self.ppr,),
                     f"encoder.missed_slots must have shape ({self.ppr},), got {shape}")
        rho = _concrete(self.clock_drift_ppm)
        if rho is not None:
            # |ρ| < 10⁶ keeps the clock running forwards; real crystals are within ±100 ppm.
            _require(bool(np.all(np.isfinite(rho) & (np.abs(rho) < 1e6))),
                     f"encoder.clock_drift_ppm must be finite and within ±1e6, got {rho.ravel()[0]:g}")
        _check_positive("encoder.timer_wrap_s", self.timer_wrap_s)
        wrap, res = _concrete(self.timer_wrap_s), _concrete(self.timer_resolution_s)
        if wrap is not None and res is not None:
            _require(bool(np.all(wrap > res)),
                     "encoder.timer_wrap_s must exceed encoder.timer_resolution_s (2^timer_bits "
                     "ticks with timer_bits >= 1)")
        _require(self.faults is None or isinstance(self.faults, PulseFaults),
                 f"encoder.faults must be a PulseFaults or None, got {type(self.faults).__name__}")

    @property
    def pulse_distance_rad(self) -> float:
        return 2.0 * math.pi / self.ppr

    @property
    def counts_missed_pulses(self) -> bool:
        return self.missed_pulse_probability is not None or self.missed_slots is not None


class Actuator(_Part):
    """Between the controller's output and the motor's terminals.

    Attributes:
        voltage_limit_V: supply limit; the applied voltage is clipped to ±limit (``None``:
            no limit; with a ``drive``, its supply voltage).
        delay_s: computational delay τ (lecture 6.2): the u computed at an update acts τ
            later; until then the previous u acts. ``None``: no delay (τ = 0 costs the
            delayed path's extra work, so leave it ``None`` when there is none).
        drive: a :class:`~edcjax.drive.PWMDrive` H-bridge (static: its mode and model are
            structure), or ``None`` for an ideal voltage source. Modelled by the
            time-driven loop.
        timing: the update timing (:class:`~edcjax.timing.UpdateTiming`: a per-update
            execution time, competing tasks, the "asap"/"fixed" output policy of lecture
            6.2/6.2.3, overruns), or ``None``. Exclusive with ``delay_s``: a constant
            execution time τ with policy "asap" and no tasks is ``delay_s = τ``.
    """

    voltage_limit_V: jnp.ndarray | None = None
    delay_s: jnp.ndarray | None = None
    drive: PWMDrive | None = eqx.field(static=True, default=None)
    timing: UpdateTiming | None = None

    def __check_init__(self):
        _check_positive("actuator.voltage_limit_V", self.voltage_limit_V)
        _check_positive("actuator.delay_s", self.delay_s, allow_zero=True)
        _require(self.timing is None or isinstance(self.timing, UpdateTiming),
                 f"actuator.timing must be an UpdateTiming or None, got {type(self.timing).__name__}")
        _require(self.timing is None or self.delay_s is None,
                 "actuator.delay_s and actuator.timing are exclusive (controller.delay_s/delay_fraction "
                 "and [controller.timing]): a constant execution time with policy \"asap\" is the delay")
        if self.drive is not None:
            self.drive.check("actuator.drive")

    def limit_V(self):
        """The effective supply limit: ``voltage_limit_V``, else the drive's supply, else None."""
        if self.voltage_limit_V is not None:
            return self.voltage_limit_V
        if self.drive is not None:
            return jnp.asarray(float(self.drive.supply_V))
        return None


class Scenario(eqx.Module):
    """One closed-loop scenario (module docstring): plant, encoder, controller, actuator,
    disturbance and reference.

    ``controller.feedforward_gain_V_s_per_rad`` (K_ff of eq. 6) defaults to the plant's
    own k + BR/k and ``plant.initial_speed_rad_s`` to ω_r; both are filled in here, so
    that every leaf of a built scenario is a number.

    The reference is a :class:`ConstantSpeed` (the 0.4 paths) or a
    :class:`~edcjax.profiles.SpeedProfile` (docs/startup.md §1). For a profile the initial
    speed defaults to ω_r(0) = ω_0 (0 for a start-up from standstill: filled in without
    the plant's positivity check, which stays for a speed given explicitly; the spatial loop
    refuses ω_0 = 0), the acceleration gain K_a (``None``) to the plant's R J / k, the batch
    shape is that of ``speeds_rad_s[..., 0]``, and the timer-wrap check is made at the
    profile's slowest speed (the longest pulse interval).

    Example:
        >>> sc = Scenario.build(speed_rad_s=388.0, delay_s=1e-4, voltage_limit_V=24.0)
        >>> sc.encoder.ppr, float(sc.actuator.delay_s), sc.plant.third_order
        (1, 0.0001, False)
    """

    plant: Plant
    encoder: Encoder
    controller: Controller
    actuator: Actuator
    disturbance: Disturbance
    reference: ConstantSpeed | SpeedProfile

    def __init__(self, *, plant: Plant | None = None, encoder: Encoder | None = None,
                 controller: Controller | None = None, actuator: Actuator | None = None,
                 disturbance=None, reference: ConstantSpeed | SpeedProfile):
        if not isinstance(reference, ConstantSpeed | SpeedProfile):
            raise ValueError("scenario.reference must be a ConstantSpeed or a SpeedProfile, got "
                             f"{type(reference).__name__}")
        plant = Plant() if plant is None else plant
        controller = hc2() if controller is None else controller
        if not isinstance(controller, Controller):
            raise ValueError("scenario.controller must be an edcjax Controller (hc1, hc2, "
                             f"DiscreteTF, GainTablePD, ObserverPD), got {type(controller).__name__}")
        if controller.feedforward_gain_V_s_per_rad is None:
            controller = eqx.tree_at(
                lambda c: c.feedforward_gain_V_s_per_rad, controller,
                jnp.asarray(plant.motor.feedforward_gain_V_s_per_rad),
                is_leaf=lambda x: x is None)
        profile = isinstance(reference, SpeedProfile)
        if plant.initial_speed_rad_s is None:
            # eqx.tree_at does not rerun Plant's checks: ω_0 = 0 (standstill) is allowed here.
            initial = reference.speeds_rad_s[..., 0] if profile else reference.speed_rad_s
            plant = eqx.tree_at(lambda p: p.initial_speed_rad_s, plant,
                                jnp.asarray(initial) + 0.0,
                                is_leaf=lambda x: x is None)
        if profile and reference.acceleration_gain_V_s2_per_rad is None:
            m = plant.motor  # K_a = R J / k (docs/startup.md §1): the voltage per rad/s² of J dω/dt
            reference = eqx.tree_at(
                lambda r: r.acceleration_gain_V_s2_per_rad, reference,
                jnp.asarray(m.resistance_ohm) * m.inertia_kgm2 / m.torque_constant_Nm_per_A,
                is_leaf=lambda x: x is None)
        self.plant = plant
        self.encoder = Encoder() if encoder is None else encoder
        self.controller = controller
        self.actuator = Actuator() if actuator is None else actuator
        self.disturbance = Disturbance.build() if disturbance is None else disturbance
        self.reference = reference
        speeds = _concrete(reference.speeds_rad_s if profile else reference.speed_rad_s)
        speed = None if speeds is None else (np.min(speeds, axis=-1) if profile else speeds)
        wrap = _concrete(self.encoder.timer_wrap_s)
        if wrap is not None and speed is not None:
            with np.errstate(divide="ignore"):  # a profile from standstill: an infinite interval
                interval = 2.0 * math.pi / (self.encoder.ppr * speed)
            at = " at the profile's slowest speed" if profile else ""
            _require(bool(np.all(wrap > interval)),
                     f"encoder.timer_wrap_s ({float(np.min(wrap)):g} s) must exceed the pulse interval "
                     f"2π/(PPR·ω_r) = {float(np.max(interval)):g} s{at}, or the unwrapped time loses "
                     "whole wraps")

    # --- conveniences ------------------------------------------------------------------
    @property
    def motor(self) -> MotorParams:
        return self.plant.motor

    @property
    def ppr(self) -> int:
        return self.encoder.ppr

    @property
    def pulse_distance_rad(self) -> float:
        return self.encoder.pulse_distance_rad

    @property
    def speed_rad_s(self):
        """The reference speed (a profile's final speed ω_m)."""
        return self.reference.speed_rad_s

    @property
    def has_profile(self) -> bool:
        """True when the reference is a :class:`~edcjax.profiles.SpeedProfile`."""
        return isinstance(self.reference, SpeedProfile)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """() for one scenario, (n,) for a batch of n (the reference speed's shape; for a
        profile that of ``speeds_rad_s[..., 0]``)."""
        if isinstance(self.reference, SpeedProfile):
            return tuple(jnp.shape(self.reference.speeds_rad_s)[:-1])
        return tuple(jnp.shape(self.reference.speed_rad_s))

    @classmethod
    def build(
        cls,
        *,
        speed_rad_s: float | None = None,
        profile: SpeedProfile | None = None,
        motor: MotorParams | None = None,
        controller: Controller | None = None,
        disturbance: Disturbance | None = None,
        ppr: int = 1,
        feedforward_gain_V_s_per_rad: float | None = None,
        initial_speed_rad_s: float | None = None,
        inductance_H: float | None = None,
        slot_errors_rad=None,
        timer_resolution_s: float | None = None,
        missed_pulse_probability: float | None = None,
        missed_pulse_seed: int | None = None,
        missed_slots=None,
        voltage_limit_V: float | None = None,
        delay_s: float | None = None,
        drive: PWMDrive | None = None,
        timing: UpdateTiming | None = None,
        clock_drift_ppm: float | None = None,
        timer_wrap_s: float | None = None,
        faults: PulseFaults | None = None,
    ) -> Scenario:
        """One scenario from flat keywords, with the paper's defaults (H_c2, paper motor,
        1 PPR, no delay, no limit). ``delay_s = 0``, ``timer_resolution_s = 0`` and
        ``clock_drift_ppm = 0`` (concrete) mean none (``None``), so that the fast paths are
        taken. ``timing`` (an :class:`~edcjax.timing.UpdateTiming`) and ``delay_s`` are
        exclusive; ``faults`` is a :class:`~edcjax.timing.PulseFaults`. The reference is
        ``speed_rad_s`` (a :class:`ConstantSpeed`) or ``profile`` (a
        :class:`~edcjax.profiles.SpeedProfile`, docs/startup.md §1), exactly one."""
        if (speed_rad_s is None) == (profile is None):
            raise ValueError("Scenario.build needs exactly one of speed_rad_s (a constant speed) "
                             "and profile (a SpeedProfile)")
        motor = MotorParams() if motor is None else motor
        controller = hc2() if controller is None else controller
        # Numeric leaves may be traced (built under vmap or grad): no float() on them.
        if feedforward_gain_V_s_per_rad is not None:
            controller = eqx.tree_at(lambda c: c.feedforward_gain_V_s_per_rad, controller,
                                     _num(feedforward_gain_V_s_per_rad),
                                     is_leaf=lambda x: x is None)
        if missed_slots is not None and _concrete(missed_slots) is not None and not np.any(
                np.asarray(missed_slots)):
            missed_slots = None
        if _is_concrete_zero(missed_pulse_probability):
            missed_pulse_probability = None
        return cls(
            plant=Plant(motor=jax.tree.map(jnp.asarray, motor), inductance_H=_leaf(inductance_H),
                        initial_speed_rad_s=None if initial_speed_rad_s is None
                        else _num(initial_speed_rad_s)),
            encoder=Encoder(
                ppr=int(ppr), slot_errors_rad=_leaf(slot_errors_rad),
                timer_resolution_s=None if _is_concrete_zero(timer_resolution_s)
                else _leaf(timer_resolution_s),
                missed_pulse_probability=_leaf(missed_pulse_probability),
                missed_pulse_seed=None if missed_pulse_probability is None else
                jnp.asarray(0 if missed_pulse_seed is None else int(missed_pulse_seed), jnp.int32),
                missed_slots=None if missed_slots is None else jnp.asarray(missed_slots, bool),
                clock_drift_ppm=None if _is_concrete_zero(clock_drift_ppm) else _leaf(clock_drift_ppm),
                timer_wrap_s=_leaf(timer_wrap_s), faults=faults),
            controller=controller,
            actuator=Actuator(voltage_limit_V=_leaf(voltage_limit_V),
                              delay_s=None if _is_concrete_zero(delay_s) else _leaf(delay_s),
                              drive=drive, timing=timing),
            disturbance=Disturbance.build() if disturbance is None else disturbance,
            reference=ConstantSpeed(_num(speed_rad_s)) if profile is None else profile,
        )

    def replace(self, **parts) -> Scenario:
        """A copy with whole parts replaced, through the constructor (so a new controller's
        K_ff is filled in and the checks run)::

            sc.replace(controller=hc2(kd=10.0))
            sc.replace(actuator=sc.actuator.replace(delay_s=jnp.asarray(2e-3)))  # one leaf

        To move leaves inside a traced function, ``eqx.tree_at`` works on any of them:
        ``eqx.tree_at(lambda s: (s.actuator.delay_s, s.controller.kd), sc, (d, kd))``.
        ``plant.initial_speed_rad_s`` is kept when only the reference changes.
        """
        unknown = set(parts) - {"plant", "encoder", "controller", "actuator", "disturbance",
                                "reference"}
        if unknown:
            raise ValueError(f"Scenario.replace: unknown part(s) {sorted(unknown)}; the parts are "
                             "plant, encoder, controller, actuator, disturbance, reference (a leaf "
                             "inside one: sc.replace(actuator=sc.actuator.replace(delay_s=...)))")
        return dataclasses.replace(self, **parts)

    def astype(self, dtype) -> Scenario:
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
    for i, sc in enumerate(scenarios[1:], start=1):
        if jax.tree.structure(sc) != treedef:
            raise ValueError(f"stack: scenario {i} differs in structure from scenario 0 "
                             f"({_first_difference(scenarios[0], sc)}); a batch needs one "
                             "controller type and realisation, PPR, number of sines and sheet "
                             "trains, and the same effects present (None in both or in neither)")
    host = jax.device_get(leaves)
    return jax.tree.unflatten(treedef, [jnp.asarray(np.stack(col)) for col in zip(*host)])


def _first_difference(a, b) -> str:
    """The first field at which two scenarios' structures differ, for error messages."""
    for name in ("plant", "encoder", "controller", "actuator", "disturbance", "reference"):
        pa, pb = getattr(a, name), getattr(b, name)
        if jax.tree.structure(pa) == jax.tree.structure(pb):
            continue
        if type(pa) is not type(pb):
            return f"{name}: {type(pa).__name__} vs {type(pb).__name__}"
        for f in getattr(pa, "__dataclass_fields__", {}):
            va, vb = getattr(pa, f, None), getattr(pb, f, None)
            if jax.tree.structure(va) != jax.tree.structure(vb) or (
                    not jax.tree.leaves(va) and va != vb):
                return f"{name}.{f}"
        return name
    return "unknown"
