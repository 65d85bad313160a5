"""The one builder: a validated spec dict (the TOML tables) to a Scenario, a loop, a window.

A spec holds the tables ``motor``, ``encoder``, ``reference``, ``controller``,
``disturbance`` and ``simulation`` (:func:`edcjax.config.validate_scenario_spec` and
:func:`~edcjax.config.validate_simulation` fill the defaults), and for the observer-based
baseline a ``baseline`` table. ``controller="edc"`` builds the event-driven controller of
the ``controller`` table; ``controller="baseline"`` the :class:`~edcjax.observer.ObserverPD`
of the ``baseline`` table (its encoder, gains, sample period, delay, limit …). The scipy
references read the same dicts with their own code.

The real-time timing of issue 20 (docs/timing.md §1–§6): a ``timing`` table in ``controller``
or ``baseline`` becomes the actuator's :class:`~edcjax.timing.UpdateTiming`
(:func:`timing_from_table`: its :class:`~edcjax.timing.ExecutionTime`, the
:class:`~edcjax.timing.Interference` of the ``processor`` table's more urgent tasks, the
fixed delay, the overrun policy, the seed); the encoder's (or baseline's) fault keys its
:class:`~edcjax.timing.PulseFaults` (:func:`faults_from_table`), ``clock_drift_ppm`` and
``timer_bits`` the encoder's clock drift and timer wrap 2^bits·timer_resolution_s. Without
them every one of these is ``None`` and the scenario is the one built before issue 20 (the
fast paths).

Speed profiles (issue 21, docs/startup.md §1, §5): a ``reference`` table with ``speeds_rad_s``
becomes a :class:`~edcjax.profiles.SpeedProfile` (:func:`profile_from_table`; every entry a
leaf, traced where the Monte Carlo space draws it), and ``controller.schedule_on`` the
controller's static ``schedule_on``. Where the builder needs ONE speed of a profile (the sheet
pitch, a drawn spectrum's grid), it takes the final speed ω_m (``SpeedProfile.speed_rad_s``,
the print speed; the schema checks the pitch at the same speed). A constant ``speed_rad_s``
builds the 0.4 scenario, bit for bit.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import DiscreteTF, hc1, hc2
from .disturbances import Disturbance, GridSpectrumDisturbance
from .loops import EventDriven, TimeDriven, Window
from .motor import MotorParams
from .observer import ObserverPD
from .scenario import Scenario

__all__ = ["controller_from_spec", "faults_from_table", "loop_from_spec", "motor_from_table",
           "profile_from_table", "scenario_from_spec", "timing_from_table", "window_from_spec"]

_MOTOR_KEYS = ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad")


def _num(x):
    """A numeric leaf as it may come: a Python number (→ float), or a numpy/JAX array or a
    tracer (kept: the Monte Carlo space and the tuner build scenarios under ``vmap``/``grad``)."""
    if isinstance(x, (jax.Array, np.ndarray, np.generic)) or isinstance(x, jax.core.Tracer):
        return x
    return float(x)


def _off_if_zero(x):
    """None for an absent or concrete zero (the fast paths), else the (possibly traced) leaf."""
    if x is None:
        return None
    if isinstance(x, jax.core.Tracer):
        return x
    return None if not np.any(np.asarray(x)) else x


def motor_from_table(table: dict | None) -> MotorParams:
    """:class:`~edcjax.motor.MotorParams` from a ``motor`` table (paper motor defaults)."""
    default = MotorParams()
    table = table or {}
    return MotorParams(**{k: _num(table.get(k, getattr(default, k))) for k in _MOTOR_KEYS})


def _int_leaf(x):
    """An integer leaf (a seed): a Python int stays one; an array or tracer (drawn per scenario
    by the Monte Carlo space) is kept."""
    if isinstance(x, (jax.Array, np.ndarray, np.generic)) or isinstance(x, jax.core.Tracer):
        return x
    return int(x)


def timing_from_table(timing: dict, period_s, processor: dict | None = None, *,
                      where: str = "controller.timing"):
    """The :class:`~edcjax.timing.UpdateTiming` of a normalised ``[controller.timing]`` /
    ``[baseline.timing]`` table (:meth:`edcjax.schema.scenario.Timing.spec`).

    ``period_s``: a callable giving the update period (the pulse period 2π/(PPR·ω_r),
    traced in a drawn speed, or T_s), for ``fixed_delay_fraction`` (lecture 6.2.3: "exactly
    one sample delay" is fraction 1). ``processor``: the normalised ``[processor]`` table;
    its tasks more urgent than ``priority`` make the :class:`~edcjax.timing.Interference`.
    The execution times (``execution_time_s``, ``execution_spread_s``, each task's) are
    leaves, possibly traced: the release table is built from the static periods, offsets
    and priorities, and the tasks' execution times are put in afterwards.
    """
    from .timing import ExecutionTime, Interference, Task, UpdateTiming

    dist = timing["execution_distribution"]
    values = timing.get("execution_values_s")
    weights = timing.get("execution_weights")
    execution = ExecutionTime(
        base_s=_num(timing.get("execution_time_s", 0.0)), spread_s=_num(timing.get("execution_spread_s", 0.0)),
        distribution=dist, values_s=None if values is None else jnp.asarray(values, float),
        weights=None if weights is None else jnp.asarray(weights, float), where=where)
    interference = None
    tasks = (processor or {}).get("tasks") or []
    priority = int(timing.get("priority", 1))
    if tasks:
        # Concrete placeholders for the (possibly traced) execution times: from_tasks builds
        # the static release table; the leaves are set below.
        placeholders = [Task(name=str(t["name"]), period_s=float(t["period_s"]), execution_time_s=0.0,
                             priority=int(t["priority"]), offset_s=float(t.get("offset_s", 0.0)))
                        for t in tasks]
        interference = Interference.from_tasks(placeholders, priority)
        if interference is not None:
            hp = [t for t in tasks if int(t["priority"]) < priority]
            c = jnp.stack([jnp.asarray(_num(t["execution_time_s"]), float) for t in hp])
            interference = eqx.tree_at(lambda i: i.execution_time_s, interference, c)
    policy = timing.get("policy", "asap")
    fixed = None
    if policy == "fixed":
        if timing.get("fixed_delay_fraction") is not None:
            fixed = jnp.asarray(_num(timing["fixed_delay_fraction"])) * period_s()
        else:
            fixed = _num(timing["fixed_delay_s"])
    extra = {}
    # The loop side adds the static field UpdateTiming.allow_beyond_period (a fixed delay
    # beyond the update period, docs/timing.md §3) on its own branch: pass the config's flag
    # only where the field exists, so that this builder works before and after that merge.
    if "allow_beyond_period" in UpdateTiming.__dataclass_fields__:
        extra["allow_beyond_period"] = bool(timing.get("allow_beyond_period", False))
    return UpdateTiming(execution=execution, interference=interference, policy=policy, fixed_delay_s=fixed,
                        overrun=timing.get("overrun", "skip"), seed=_int_leaf(timing.get("seed", 0)),
                        where=where, **extra)


_FAULT_KEYS = ("missed_pulses", "spurious_pulses", "spurious_pulse_probability", "spurious_position_fraction",
               "pulse_check_window")


def faults_from_table(table: dict, *, where: str = "encoder"):
    """The :class:`~edcjax.timing.PulseFaults` of an ``[encoder]`` / ``[baseline]`` table's
    fault keys (docs/timing.md §6), or None if it has none.

    ``missed_pulse_probability`` is a fault key here unless the table also has
    ``missed_pulse_seed``: that pair is the earlier missed-pulse model of the time-driven
    loop (``Scenario.build(missed_pulse_probability=, missed_pulse_seed=)``, kind
    ``encoder-errors``), which a validated config never writes.
    """
    from .timing import PulseFaults

    legacy = "missed_pulse_seed" in table
    has = any(table.get(k) is not None for k in _FAULT_KEYS) or (
        not legacy and table.get("missed_pulse_probability") is not None)
    if not has:
        return None
    window = table.get("pulse_check_window")

    def opt(name):
        return None if table.get(name) is None else _num(table[name])

    return PulseFaults(
        missed_pulses=tuple(table.get("missed_pulses") or ()),
        missed_probability=None if legacy else opt("missed_pulse_probability"),
        spurious_pulses=tuple(table.get("spurious_pulses") or ()),
        spurious_probability=opt("spurious_pulse_probability"),
        position_fraction=opt("spurious_position_fraction"),
        window=None if window is None else (_num(window[0]), _num(window[1])),
        seed=_int_leaf(table.get("fault_seed", 0)), where=where)


def _vector(values) -> jnp.ndarray:
    """A list of leaves (numbers, arrays or tracers: a Monte Carlo space sets drawn entries
    one by one) as one array, the entries on the last axis."""
    values = list(values)
    if not values:
        return jnp.zeros((0,))
    return jnp.stack([jnp.asarray(_num(v)) for v in values], axis=-1)


def profile_from_table(reference: dict):
    """The :class:`~edcjax.profiles.SpeedProfile` of a profile's ``reference`` spec table
    (:meth:`edcjax.schema.scenario.Reference.spec`; docs/startup.md §1, §5).

    ``hold_s`` and ``ramp_s`` (the print modes in seconds): :meth:`SpeedProfile.print_modes`.
    Angles: ``ramp_start_rad`` a_i and ``ramp_rad`` Θ_i as given; a duration T_i becomes
    Θ_i as :meth:`SpeedProfile.ramp` makes it, a hold h_i the angle ω_(i−1)·h_i after the
    previous ramp. One speed: :meth:`SpeedProfile.constant`. ``acceleration_gain_V_s2_per_rad``
    absent: ``None``, K_a = R J / k filled in by the Scenario."""
    from .profiles import SpeedProfile

    w = _vector(reference["speeds_rad_s"])
    shape = str(reference.get("shape", "linear"))
    ka = reference.get("acceleration_gain_V_s2_per_rad")
    ka = None if ka is None else _num(ka)
    m = len(reference["speeds_rad_s"]) - 1
    if m == 0:
        return SpeedProfile.constant(w[..., 0], acceleration_gain_V_s2_per_rad=ka)
    starts, lengths = reference.get("ramp_start_rad"), reference.get("ramp_rad")
    if starts is None and lengths is None:
        hold = reference.get("hold_s")
        return SpeedProfile.print_modes(w, hold_s=_vector(hold if hold is not None else [0.0] * m),
                                        ramp_s=_vector(reference["ramp_s"]), shape=shape,
                                        acceleration_gain_V_s2_per_rad=ka)
    if lengths is not None:
        length = _vector(lengths)
    else:
        length = jnp.stack([SpeedProfile.ramp(w[..., i], w[..., i + 1], duration_s=_num(reference["ramp_s"][i]),
                                              shape=shape).ramp_length_rad[..., 0] for i in range(m)], axis=-1)
    if starts is not None:
        start = _vector(starts)
    else:
        # a_i = Σ_{j<i} (ω_j h_j + Θ_j) + ω_i h_i (ramp i starts after hold i at ω_(i−1)).
        hold_rad = w[..., :-1] * _vector(reference.get("hold_s") or [0.0] * m)
        start = jnp.cumsum(hold_rad + length, axis=-1) - length
    return SpeedProfile(w, start, length, ka, shape)


def controller_from_spec(spec: dict, controller: str = "edc"):
    """The controller of ``spec``: the ``controller`` table (``"edc"``: H_c1, H_c2 or a ẑ
    transfer function) or the ``baseline`` table (``"baseline"``: an ObserverPD)."""
    if controller == "baseline":
        bl = dict(spec.get("baseline", {}))
        default = ObserverPD()
        on = bl.get("schedule_on", "reference")
        if on != "reference" and "schedule_on" not in getattr(ObserverPD, "__dataclass_fields__", {}):
            # The observer-based PD has fixed gains; its feed-forward follows the reference.
            raise ValueError(f'baseline.schedule_on = {on!r}: the observer-based PD is not scheduled on a speed '
                             '(its gains are fixed, its feed-forward is the reference\'s); use "reference"')
        extra = {"schedule_on": str(on)} if "schedule_on" in getattr(ObserverPD, "__dataclass_fields__", {}) else {}
        return ObserverPD(**extra,
            **{name: _num(bl.get(name, getattr(default, name)))
               for name in default.tuning_parameters()},
            model=motor_from_table(bl.get("model", spec.get("motor", {}))),
            sample_period_s=float(bl.get("sample_period_s", default.sample_period_s)),
            realisation=str(bl.get("realisation", "direct")),
        )
    if controller != "edc":
        raise ValueError(f"controller must be 'edc' or 'baseline', got {controller!r}")
    c = dict(spec.get("controller", {}))
    conv = {
        "error_time_unit_s": float(c.get("error_time_unit_s", 1e-3)),
        "schedule_speed_unit_rad_s": float(c.get("schedule_speed_unit_rad_s", 1000.0)),
        "sign": float(c.get("sign", -1.0)),
        "realisation": str(c.get("realisation", "direct")),
        "anti_windup": bool(c.get("anti_windup", True)),
    }
    if c.get("schedule_on", "reference") != "reference":
        # Passed only when not the default, so that a 0.4 spec builds the 0.4 controller (and
        # this builder works before the field exists: then the controller refuses the key).
        conv["schedule_on"] = str(c["schedule_on"])
    kind = c.get("type", "Hc2")
    if kind in ("Hc1", "Hc2"):
        ctrl = (hc1 if kind == "Hc1" else hc2)(_num(c.get("kp", 1.0)), _num(c.get("kd", 12.0)), **conv)
        # The H_c2 exponents (eq. 9) are leaves too (tune may set them).
        for name in ("gain_exponent", "kd_exponent"):
            if name in c:
                ctrl = ctrl.replace(**{name: _num(c[name])})
        return ctrl
    if kind == "tf":
        return DiscreteTF.from_polynomials(c["num"], c["den"], **conv)
    raise ValueError(f"controller.type must be 'Hc1', 'Hc2' or 'tf', got {kind!r}")


def _timer_wrap_s(encoder: dict):
    """W = 2^timer_bits · timer_resolution_s (docs/timing.md §5), or None (no wrap)."""
    bits = encoder.get("timer_bits")
    if bits is None:
        return None
    return float(2 ** int(bits)) * _num(encoder["timer_resolution_s"])


def scenario_from_spec(spec: dict, controller: str = "edc", *, disturbance=None,
                       dtype=None) -> Scenario:
    """Build the :class:`~edcjax.scenario.Scenario` of a validated spec dict.

    Args:
        spec: the tables (module docstring).
        controller: ``"edc"`` (the ``controller`` table, the ``encoder`` table's PPR) or
            ``"baseline"`` (the ``baseline`` table: its PPR, default 12, and its actuator).
        disturbance: a :class:`~edcjax.disturbances.Disturbance` (or any disturbance) to use
            instead of the ``disturbance`` table.
        dtype: cast every floating leaf (e.g. ``jnp.float32``); default: as built (float64
            with x64 on).
    """
    ref = spec["reference"]
    profile = profile_from_table(ref) if ref.get("speeds_rad_s") is not None else None
    # One speed where the scenario needs one: the constant ω_r, or a profile's final speed
    # (the sheet pitch and a drawn spectrum's grid; the schema checks the pitch there too).
    speed = _num(ref["speed_rad_s"]) if profile is None else profile.speed_rad_s
    ctrl = controller_from_spec(spec, controller)
    d = spec.get("disturbance", {})
    if disturbance is None and "spectrum" in d:
        # A drawn spectrum (the Monte Carlo space): the static-grid disturbance, fast under vmap.
        disturbance = GridSpectrumDisturbance.from_spec(d, speed)
    elif disturbance is None:
        disturbance = Disturbance.build(load_Nm=float(d.get("load_Nm", 0.0)), sines=d.get("sine", ()),
                                        sheets=d.get("sheets", ()), speed_rad_s=speed)
    motor_table = spec.get("motor", {})
    sim = spec.get("simulation", {})
    if controller == "baseline":
        table = dict(spec.get("baseline", {}))
        ppr = int(table.get("ppr", 12))
        encoder = table
        period = lambda: float(table.get("sample_period_s", 4e-3))  # noqa: E731
    else:
        table = dict(spec.get("controller", {}))
        encoder = dict(spec.get("encoder", {}))
        ppr = int(encoder.get("ppr", 1))
        # The pulse period (a delay_fraction's or a fixed delay's base; both refused with a
        # profile by the schema, so this is the constant speed's).
        period = lambda: (2.0 * math.pi / ppr) / jnp.asarray(speed)  # noqa: E731
    where = "baseline" if controller == "baseline" else "encoder"
    timing = None
    if table.get("timing") is not None:
        timing = timing_from_table(table["timing"], period, spec.get("processor"),
                                   where=("baseline" if controller == "baseline" else "controller") + ".timing")
    faults = faults_from_table(encoder, where=where)
    legacy_missed = "missed_pulse_seed" in encoder
    delay = table.get("delay_s")
    if table.get("delay_fraction") is not None:
        # The delay as a fraction of the update period: of the pulse period 2π/(PPR·ω_r)
        # (event-driven) or of T_s (baseline); traced, as the speed may be drawn.
        f = table["delay_fraction"]
        delay = None if not isinstance(f, jax.core.Tracer) and not np.any(np.asarray(f)) else (
            jnp.asarray(f) * period())
    sc = Scenario.build(
        **({"speed_rad_s": speed} if profile is None else {"profile": profile}),
        motor=motor_from_table(motor_table),
        controller=ctrl,
        disturbance=disturbance,
        ppr=ppr,
        feedforward_gain_V_s_per_rad=table.get("feedforward_gain_V_s_per_rad"),
        initial_speed_rad_s=sim.get("initial_speed_rad_s"),
        inductance_H=motor_table.get("inductance_H"),
        slot_errors_rad=encoder.get("slot_errors_rad"),
        timer_resolution_s=_off_if_zero(encoder.get("timer_resolution_s")),
        missed_pulse_probability=encoder.get("missed_pulse_probability") if legacy_missed else None,
        missed_pulse_seed=encoder.get("missed_pulse_seed"),
        missed_slots=encoder.get("missed_slots"),
        voltage_limit_V=table.get("voltage_limit_V"),
        delay_s=None if timing is not None else _off_if_zero(delay),
        timing=timing,
        clock_drift_ppm=_off_if_zero(encoder.get("clock_drift_ppm")),
        timer_wrap_s=_timer_wrap_s(encoder),
        faults=faults,
    )
    return sc if dtype is None else sc.astype(jnp.dtype(dtype))


def loop_from_spec(spec: dict, controller: str = "edc"):
    """:class:`~edcjax.loops.EventDriven` from ``simulation`` (``"edc"``), or
    :class:`~edcjax.loops.TimeDriven` from ``baseline`` and ``simulation`` (``"baseline"``)."""
    sim = spec.get("simulation", {})
    fractions = {"min_speed_fraction": float(sim.get("min_speed_fraction", 0.1)),
                 "max_speed_fraction": float(sim.get("max_speed_fraction", 3.0))}
    if controller == "baseline":
        bl = spec.get("baseline", {})
        return TimeDriven(sample_period_s=float(bl.get("sample_period_s", 4e-3)),
                          substeps=int(bl.get("substeps", 8)),
                          pwm_substeps=bl.get("pwm_substeps"), **fractions)
    return EventDriven(substeps=int(sim.get("substeps", 4)), **fractions)


def window_from_spec(spec: dict, controller: str = "edc") -> Window:
    """The :class:`~edcjax.loops.Window` of the ``simulation`` table: ``n_pulses`` and
    ``settle_pulses`` (``"edc"``) or ``n_samples`` and ``settle_samples`` (``"baseline"``)."""
    sim = spec["simulation"]
    if controller == "baseline":
        return Window.of(int(sim["n_samples"]), int(sim.get("settle_samples", 0)))
    return Window.of(int(sim["n_pulses"]), int(sim.get("settle_pulses", 0)))
