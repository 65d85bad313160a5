"""Event-driven controllers in the spatial ẑ-domain (paper eqs. 6, 8, 9; docs/modelling.md §3–4).

**Unit and sign convention** (the paper states none; this is our reconstruction,
docs/modelling.md §3, and it is configurable on every controller):

- the controller input is the time error e_t = t_r − t_m (eq. 4) expressed in units of
  ``error_time_unit_s`` (default 1e-3: milliseconds);
- the gain-scheduling speed of H_c2 is ω_e / ``schedule_speed_unit_rad_s``
  (default 1000: rad/ms);
- the voltage is ``u = u_ff + sign · H(ẑ) e_t`` with ``sign = −1`` by default, i.e.
  u = u_ff − H(ẑ) e_t: the voltage rises when a pulse comes late (e_t < 0).

With this convention Kp = 1, Kd = 12 reproduce the paper's root-locus claims (H_c1
unstable at 200 rad/s, H_c2 stable over 200–500 rad/s).

**The controller contract** (optax style: parameters, then pure ``init``/``step``). Every
controller is a :class:`Controller`; both loops (:class:`~edcjax.loops.EventDriven`,
:class:`~edcjax.loops.TimeDriven`) call it the same way::

    law = controller.law(OperatingPoint(speed_rad_s=ω_r, feedforward_V=u_ff))  # before the scan
    state = law.init()
    command, state, aux = law.step(state, measurement, limit)               # at each update

``law`` realises the controller at the operating point (the scheduled coefficients, the
observer's ZOH prediction), outside the scan. ``measurement`` is a :class:`Measurement`:
the time error of the newest pulse, the reference minus the newest pulse's angle at the
update instant, and the age of that pulse (0 in the event-driven loop, which updates at
the pulse). ``limit`` is the actuator's saturation u ↦ u_applied (or ``None``); the law
applies it itself, because what a controller remembers of a clipped output (anti-windup,
the observer's prediction with the applied voltage) is part of its realisation.

The ẑ-domain controllers (:class:`ScheduledPD`, :class:`GainTablePD`, :class:`DiscreteTF`)
expose ``coefficients(speed_rad_s) -> (b, a)``: H in powers of ẑ⁻¹,
``H = (b0 + b1 ẑ⁻¹ + …) / (1 + a1 ẑ⁻¹ + …)``, ``a`` holding a1, a2, … (the leading 1
omitted), realised by :class:`TransferFunctionLaw` in the direct form (lecture 6.3.2) or
the output-first state-space form (lecture 6.3.5). The observer-based PD of the
baseline (:class:`~edcjax.observer.ObserverPD`) has its own law.

**In the other loop.** In the time-driven loop a ẑ-domain controller steps at every sample
with the newest pulse's time error: between two pulses it sees the same e_t again, so its
ẑ⁻¹ is a sample, not a pulse (a D term then differentiates across one sample only at the
sample after a pulse). In the event-driven loop the observer-based PD updates at every
pulse with the pulse's own position (age 0) and predicts over its ``sample_period_s``:
design it at the nominal pulse period 2π/(PPR ω_r).
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = ["Command", "Controller", "ControlLaw", "DiscreteTF", "GainTablePD", "Measurement",
           "OperatingPoint", "ScheduledPD", "TransferFunctionLaw", "hc1", "hc2", "REALISATIONS",
           "SCHEDULES"]

REALISATIONS = ("direct", "state_space")
"""How a controller is realised in code: the difference equation in its natural order
(lecture 6.3.2) or the output-first state-space form (lecture 6.3.5)."""

SCHEDULES = ("reference", "measured")
"""Where a ẑ-domain controller's scheduling speed ω_e comes from (docs/startup.md §2):
``"reference"``, the reference speed ω_r(θ_k) at the pulse (what a drive does with a speed
set-point; with a constant reference the 0.4 behaviour), or ``"measured"``, the speed
estimate Δθ/T_k from the pulse stamps (it follows the motor, not the plan; noisier)."""


class Measurement(NamedTuple):
    """What a loop hands the controller at an update instant t_k.

    Attributes:
        time_error_s: e_t = t_r(θ_n) − t_n of the newest pulse n, with t_n its (quantised)
            time stamp (eq. 4).
        reference_minus_pulse_rad: θ_r(t_k) − θ_n, the reference angle at the update minus
            the newest pulse's nominal angle n Δθ.
        pulse_age_s: t_k − t_n, how old that pulse is (0 in the event-driven loop).
    """

    time_error_s: Any
    reference_minus_pulse_rad: Any
    pulse_age_s: Any


class OperatingPoint(NamedTuple):
    """Where a controller is realised: the reference speed ω_r and u_ff = K_ff ω_r (eq. 6)."""

    speed_rad_s: Any
    feedforward_V: Any


class Command(NamedTuple):
    """A controller's output at one update.

    Attributes:
        u_command_V: what the control law asks for (before the supply limit).
        u_applied_V: what reaches the amplifier (after it).
        du_applied_V: u_applied − u_ff (the time-driven loop integrates deviations).
    """

    u_command_V: Any
    u_applied_V: Any
    du_applied_V: Any


Limit = Callable[[Any], Any] | None


class ControlLaw(eqx.Module):
    """A controller realised at an operating point: pure ``init`` and ``step``."""

    @abc.abstractmethod
    def init(self):
        """The controller state before the first update (a pytree of zeros)."""

    @abc.abstractmethod
    def step(self, state, measurement: Measurement, limit: Limit):
        """One update: ``(command, new_state, aux)``; ``aux`` is a dict for the trace."""


class Controller(eqx.Module):
    """Base class of every controller (module docstring: the contract).

    Attributes (keyword-only, shared by every controller):
        feedforward_gain_V_s_per_rad: K_ff of eq. (6), u_ff = K_ff ω_r; ``None`` means the
            plant's own k + BR/k, filled in by :class:`~edcjax.scenario.Scenario`.
        realisation: ``"direct"`` or ``"state_space"`` (static; :data:`REALISATIONS`).
        anti_windup: with a voltage limit, remember the applied (clipped) output (static).
    """

    feedforward_gain_V_s_per_rad: Any = eqx.field(default=None, kw_only=True)
    realisation: str = eqx.field(static=True, default="direct", kw_only=True)
    anti_windup: bool = eqx.field(static=True, default=True, kw_only=True)

    def __check_init__(self):
        if self.realisation not in REALISATIONS:
            raise ValueError(f"controller.realisation must be one of {REALISATIONS}, "
                             f"got {self.realisation!r}")

    @abc.abstractmethod
    def law(self, op: OperatingPoint, dtype=None) -> ControlLaw:
        """Realise the controller at ``op`` (called once per run, outside the scan)."""

    def replace(self, **changes) -> Controller:
        """A copy with fields changed, static ones too:
        ``hc2().replace(realisation="state_space", anti_windup=False)``."""
        return dataclasses.replace(self, **changes)


class _Convention(Controller):
    """The ẑ-domain controllers' unit and sign convention (module docstring) and where
    their scheduling speed comes from: ``schedule_on`` (static, :data:`SCHEDULES`;
    docs/startup.md §2). ``"measured"`` is solved by the profile loop
    (:mod:`edcjax.spatial_profile`); ``"reference"`` with a constant reference is the
    0.4 loop, unchanged."""

    error_time_unit_s: float = eqx.field(static=True, default=1e-3, kw_only=True)
    schedule_speed_unit_rad_s: float = eqx.field(static=True, default=1000.0, kw_only=True)
    sign: float = eqx.field(static=True, default=-1.0, kw_only=True)
    schedule_on: str = eqx.field(static=True, default="reference", kw_only=True)

    def __check_init__(self):
        if self.schedule_on not in SCHEDULES:
            raise ValueError(f"controller.schedule_on must be one of {SCHEDULES}, "
                             f"got {self.schedule_on!r}")

    @property
    @abc.abstractmethod
    def order(self) -> tuple[int, int]:
        """(number of past errors, number of past outputs) the direct form keeps."""

    @abc.abstractmethod
    def coefficients(self, speed_rad_s):
        """(b, a) of H(ẑ) in powers of ẑ⁻¹ at ω_e = ``speed_rad_s`` (module docstring)."""

    def law(self, op: OperatingPoint, dtype=None) -> TransferFunctionLaw:
        b, a = self.coefficients(op.speed_rad_s)
        dtype = jnp.result_type(op.speed_rad_s) if dtype is None else dtype
        n_e, n_v = self.order
        return TransferFunctionLaw(
            b=b.astype(dtype), a=a.astype(dtype), feedforward_V=jnp.asarray(op.feedforward_V, dtype),
            sign=self.sign, error_time_unit_s=self.error_time_unit_s, n_e=n_e, n_v=n_v,
            realisation=self.realisation, anti_windup=self.anti_windup)


class TransferFunctionLaw(ControlLaw):
    """u = u_ff + sign · H(ẑ) e_t, with e_t in ``error_time_unit_s`` (module docstring).

    ``"direct"`` (lecture 6.3.2): v = b0 e + Σ b_i e_{k−i} − Σ a_i v_{k−i}, state the past
    errors and outputs (newest first). ``"state_space"`` (lecture 6.3.5), observable
    canonical form: v = b0 e + s1 is written at once (one multiplication and one addition
    before the output), then s_i ← s_{i+1} + b_i e − a_i v.

    Anti-windup: with a limit the law remembers the *applied* output. The direct form
    stores it as v_k; the state-space form corrects its state by −a_i (v_applied − v), so
    an integrator (a pole at ẑ = 1) cannot wind up (back-calculation for the realised
    difference equation). H_c1 and H_c2 have no integrator and are unaffected.
    """

    b: Any
    a: Any
    feedforward_V: Any
    sign: float = eqx.field(static=True)
    error_time_unit_s: float = eqx.field(static=True)
    n_e: int = eqx.field(static=True)
    n_v: int = eqx.field(static=True)
    realisation: str = eqx.field(static=True)
    anti_windup: bool = eqx.field(static=True)

    def init(self):
        zero = jnp.zeros((), self.feedforward_V.dtype)
        if self.realisation == "direct":
            return ((zero,) * self.n_e, (zero,) * self.n_v)
        return ((zero,) * max(self.n_e, self.n_v), ())

    def step(self, state, measurement: Measurement, limit: Limit):
        b, a, sign, uff = self.b, self.a, self.sign, self.feedforward_V
        e = measurement.time_error_s * (1.0 / self.error_time_unit_s)
        e_hist, v_hist = state
        if self.realisation == "direct":
            # Explicit sums over the (static, short) histories: under vmap a dot would
            # become a batched matmul that XLA cannot fuse with the rest of the step.
            v = b[0] * e
            for i in range(len(e_hist)):
                v = v + b[i + 1] * e_hist[i]
            for i in range(len(v_hist)):
                v = v - a[i] * v_hist[i]
            e_hist = (e,) + tuple(e_hist[:-1]) if e_hist else ()
            v_hist = (v,) + tuple(v_hist[:-1]) if v_hist else ()
        else:
            s = e_hist
            n = len(s)
            v = b[0] * e + (s[0] if n else 0.0)
            new = []
            for i in range(n):
                bi = b[i + 1] if i + 1 < b.shape[0] else 0.0
                ai = a[i] if i < a.shape[0] else 0.0
                nxt = s[i + 1] if i + 1 < n else 0.0
                new.append(nxt + bi * e - ai * v)
            e_hist, v_hist = tuple(new), ()
        u = uff + sign * v
        u_app = u
        if limit is not None:
            u_app = limit(u)
            if self.anti_windup:
                dv = sign * (u_app - u)  # v = sign (u − u_ff), sign = ±1
                if self.realisation == "direct":
                    v_hist = (v_hist[0] + dv,) + tuple(v_hist[1:]) if v_hist else v_hist
                else:
                    e_hist = tuple(s_ - a[i] * dv if i < a.shape[0] else s_
                                   for i, s_ in enumerate(e_hist))
        return Command(u, u_app, u_app - uff), (e_hist, v_hist), {}


class _ScheduledPDFamily(_Convention):
    """Eqs. (8)–(9): H = w^p ((Kp + Kd(ω_e) w^q) ẑ − Kd(ω_e) w^q) / ẑ, w = ω_e / unit;
    subclasses say where K_d at ω_e comes from (``kd_at``)."""

    @abc.abstractmethod
    def kd_at(self, speed_rad_s):
        """K_d at the scheduling speed ω_e."""

    def coefficients(self, speed_rad_s):
        w = jnp.asarray(speed_rad_s) / self.schedule_speed_unit_rad_s
        gain = w**self.gain_exponent
        kd = self.kd_at(speed_rad_s) * w**self.kd_exponent
        b = jnp.stack([gain * (self.kp + kd), -gain * kd])
        return b, jnp.zeros((0,), dtype=b.dtype)

    @property
    def order(self) -> tuple[int, int]:
        return 1, 0


class ScheduledPD(_ScheduledPDFamily):
    """The paper's PD family, eqs. (8) and (9), with the scheduling made explicit::

        H(ẑ) = w^p · ((Kp + Kd w^q) ẑ − Kd w^q) / ẑ,   w = ω_e / schedule_speed_unit_rad_s

    H_c1 (eq. 8) is p = q = 0; H_c2 (eq. 9) is p = 2, q = 1. The exponents are leaves, so
    they can be tuned with ``jax.grad`` like the gains. ω_e is the reference speed.

    Example:
        >>> b, a = hc2().coefficients(388.0)
        >>> [round(float(x), 4) for x in b], a.shape
        ([0.8515, -0.7009], (0,))
    """

    kp: float = 1.0
    kd: float = 12.0
    gain_exponent: float = 2.0
    kd_exponent: float = 1.0

    def kd_at(self, speed_rad_s):
        del speed_rad_s  # one K_d for every speed
        return self.kd

    def tuning_parameters(self) -> dict:
        return {"kp": self.kp, "kd": self.kd}


class DiscreteTF(_Convention):
    """Any causal ẑ-domain controller N(ẑ)/D(ẑ), coefficients in descending powers of ẑ.

    Example (H_c1 written out, Kp = 1, Kd = 12):
        >>> b, a = DiscreteTF.from_polynomials([13.0, -12.0], [1.0, 0.0]).coefficients(0.0)
        >>> [float(x) for x in b], [float(x) for x in a]
        ([13.0, -12.0], [0.0])
    """

    b: jnp.ndarray
    a: jnp.ndarray

    @classmethod
    def from_polynomials(
        cls, num: Sequence[float], den: Sequence[float], **convention
    ) -> "DiscreteTF":
        """Build from N and D in descending powers of ẑ (scipy.signal's convention).

        Raises ``ValueError`` if the controller is improper (deg N > deg D), empty, or has
        a zero leading denominator coefficient.
        """
        num = np.atleast_1d(np.asarray(num, dtype=np.float64))
        den = np.atleast_1d(np.asarray(den, dtype=np.float64))
        if num.size == 0 or den.size == 0:
            raise ValueError("controller.num and controller.den must not be empty")
        if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
            raise ValueError("controller.num and controller.den must be finite")
        num = np.trim_zeros(num, "f")
        den = np.trim_zeros(den, "f")
        if den.size == 0:
            raise ValueError("controller.den must have a non-zero coefficient")
        if num.size == 0:
            num = np.zeros(1)
        if num.size > den.size:
            raise ValueError(
                f"controller is improper (non-causal): deg num = {num.size - 1} > "
                f"deg den = {den.size - 1}"
            )
        num = np.concatenate([np.zeros(den.size - num.size), num]) / den[0]
        den = den / den[0]
        return cls(b=jnp.asarray(num), a=jnp.asarray(den[1:]), **convention)

    def coefficients(self, speed_rad_s):
        del speed_rad_s  # not scheduled
        return self.b, self.a

    @property
    def order(self) -> tuple[int, int]:
        return self.b.shape[-1] - 1, self.a.shape[-1]

    def tuning_parameters(self) -> dict:
        return {"b": self.b, "a": self.a}


class GainTablePD(_ScheduledPDFamily):
    """H_c2 (eq. 9) with K_d read from a per-speed table, linearly interpolated::

        H(ẑ) = w^p ((Kp + Kd(ω_e) w^q) ẑ − Kd(ω_e) w^q) / ẑ,  w = ω_e / schedule_speed_unit_rad_s

    ``kd_knots`` (leaves) are K_d at the static ``speed_knots_rad_s`` (held constant outside).
    With every knot at 12 it is exactly :func:`~edcjax.controllers.hc2`.

    Example:
        >>> c = GainTablePD.from_pd(hc2(), (200.0, 500.0))
        >>> [round(float(x), 4) for x in c.coefficients(388.0)[0]]
        [0.8515, -0.7009]
    """

    kp: Any = 1.0
    kd_knots: Any = (12.0, 12.0)
    gain_exponent: Any = 2.0
    kd_exponent: Any = 1.0
    speed_knots_rad_s: tuple[float, ...] = eqx.field(static=True, default=(200.0, 500.0))

    @classmethod
    def from_pd(cls, pd: ScheduledPD, speed_knots_rad_s: Sequence[float]) -> GainTablePD:
        knots = tuple(float(s) for s in speed_knots_rad_s)
        if len(knots) < 1 or any(b <= a for a, b in zip(knots, knots[1:])):
            raise ValueError("speed_knots_rad_s must be a non-empty increasing list")
        return cls(kp=jnp.asarray(pd.kp, float), kd_knots=jnp.full((len(knots),), float(pd.kd)),
                   gain_exponent=jnp.asarray(pd.gain_exponent, float),
                   kd_exponent=jnp.asarray(pd.kd_exponent, float), speed_knots_rad_s=knots,
                   error_time_unit_s=pd.error_time_unit_s,
                   schedule_speed_unit_rad_s=pd.schedule_speed_unit_rad_s, sign=pd.sign,
                   schedule_on=pd.schedule_on)

    def kd_at(self, speed_rad_s):
        s = jnp.asarray(speed_rad_s)
        knots = jnp.asarray(self.speed_knots_rad_s, jnp.result_type(self.kd_knots))
        return jnp.interp(s, knots, jnp.asarray(self.kd_knots))

    def tuning_parameters(self) -> dict:
        return {"kp": self.kp, "kd_knots": self.kd_knots}


def hc1(kp: float = 1.0, kd: float = 12.0, **convention) -> ScheduledPD:
    """H_c1(ẑ) = ((Kp + Kd) ẑ − Kd) / ẑ, eq. (8)."""
    return ScheduledPD(kp=kp, kd=kd, gain_exponent=0.0, kd_exponent=0.0, **convention)


def hc2(kp: float = 1.0, kd: float = 12.0, **convention) -> ScheduledPD:
    """H_c2(ẑ) = ω_e² ((Kp + Kd ω_e) ẑ − Kd ω_e) / ẑ, eq. (9), ω_e in rad/ms by default."""
    return ScheduledPD(kp=kp, kd=kd, gain_exponent=2.0, kd_exponent=1.0, **convention)
