"""The scenario tables of a config, declared once: ``[motor]``, ``[encoder]``, ``[reference]``,
``[controller]``, ``[baseline]``, ``[disturbance]``, ``[simulation]``, ``[limits]``.

Every kind that simulates reads these same tables at the top level of its TOML and adds
its own table on top (``[montecarlo]``, ``[tuning]``, ``[cpu_load]`` …). Each field states
its unit, default, bounds and a one-line description here and nowhere else: the
validation in :mod:`edcjax.config`, the README's config reference
(:mod:`edcjax.schema.reference`) and the random-variable bounds of the sweeps
(:mod:`edcjax.schema.variables`) all read them.

Checks between fields of one table are in that table's :meth:`~edcjax.schema.base.Table.check`;
checks between tables (a delay shorter than the pulse period 2π/(PPR·ω_r), a sheet that
leaves the nip before the next one arrives, the baseline's stability on the nominal motor)
are in :class:`ScenarioConfig` and :meth:`Baseline.resolve`, which know the reference
speed and the motor.

Pure Python (pydantic and, for the baseline's pole placement, numpy): no JAX.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import re
import typing
from typing import Any, Literal

from pydantic import PrivateAttr, field_validator, model_validator

from .base import Table, key, option, quantity

__all__ = ["EDGE_SHAPES", "EXECUTION_DISTRIBUTIONS", "FAULT_KEYS", "MAX_CLOCK_DRIFT_PPM", "MAX_SEED",
           "MAX_SPEED_RAD_S", "MIN_SAMPLE_PERIOD_S", "PROFILE_KEYS", "SCENARIO_TABLES", "Baseline", "Controller",
           "Disturbance", "Encoder", "EncoderFaults", "Limits", "Motor", "Processor", "Reference",
           "ScenarioConfig", "Leaf", "STRUCTURAL_LEAVES", "Sheet", "Simulation", "Sine", "TABLES", "Task",
           "Timing", "TopLevel", "config_error", "cpuload_execution_s", "execution_max_s", "execution_mean_s",
           "leaf", "releases_per_hyperperiod", "standstill_allowed", "validate_processor"]

MAX_SPEED_RAD_S = 1.0e5
"""Largest reference speed accepted [rad/s] (about 955,000 rpm: beyond any printer motor)."""

MAX_CLOCK_DRIFT_PPM = 1.0e4
"""Largest controller-clock drift accepted [ppm] (1 %: an uncalibrated RC oscillator; a
crystal is below 100 ppm). The loops neglect the drift of execution times and task periods
(docs/timing.md §5), which is only right while ρ·1e-6 is small."""

MAX_SEED = 2**31 - 1
"""Seeds of the per-update and per-pulse draws are int32 leaves of the scenario."""

MIN_SAMPLE_PERIOD_S = 1.0e-5
"""Shortest baseline sample period accepted [s]: 100 kHz, faster than the PWM period of
any drive modelled here (the paper's baseline samples at 250 Hz). Below it the discretised
observer and PD lose their meaning (and, at 1 ns, their numerical stability)."""

EDGE_SHAPES = ("quintic", "cosine", "linear")
"""Sheet-edge ramp shapes (:func:`edcjax.disturbances.edge_ramp`); here so that validation
needs no JAX."""


def config_error(where: str, what: str) -> Exception:
    """A :class:`edcjax.config.ConfigError` (imported at call time: config imports this module)."""
    from ..config import ConfigError

    return ConfigError(where, what)


def _as_list(value: Any) -> Any:
    """A single ``[disturbance.sine]`` table is one entry (TOML's ``[[...]]`` is the list)."""
    return [value] if isinstance(value, dict) else value


# --- the plant and its sensor ----------------------------------------------------------

class Motor(Table):
    """The DC motor of eq. (1): J dω/dt = k i − B ω − d, u = R i + k ω (+ L di/dt)."""

    inertia_kgm2: float = quantity(1.83e-4, unit="kg·m²", gt=0,
                                   description="J = J_m + J_l, motor and load inertia (eq. 1)")
    torque_constant_Nm_per_A: float = quantity(0.028, unit="N·m/A", gt=0,
                                               description="k, torque and back-emf constant (eq. 1)")
    resistance_ohm: float = quantity(1.0, unit="Ω", gt=0, description="R, armature resistance (eq. 1)")
    damping_Nms_per_rad: float = quantity(3.0e-5, unit="N·m·s/rad", ge=0,
                                          description="B, viscous friction (eq. 1)")
    inductance_H: float | None = quantity(
        None, unit="H", gt=0,
        description="L, armature inductance; absent: the paper's first-order motor (L = 0)")


class EncoderFaults(Table):
    """The keys of the controller's clock, timer wrap-around and pulse faults (issue 20;
    docs/timing.md §5 and §6), shared by ``[encoder]`` (the event-driven controller's
    encoder) and ``[baseline]`` (the baseline's own encoder). Not a table of its own: its
    fields are declared here once and inherited by both."""

    timer_bits: int | None = quantity(
        None, unit="bits", ge=1, le=63,
        description="width of the stamping timer: stamps wrap at 2^timer_bits · timer_resolution_s; "
                    "absent: no wrap")
    clock_drift_ppm: float | None = quantity(
        None, unit="ppm", ge=-MAX_CLOCK_DRIFT_PPM, le=MAX_CLOCK_DRIFT_PPM,
        description="ρ: the controller's clock runs at (1 + ρ·1e-6)·t (its timer, its reference time, its "
                    "samples); absent: exact")
    missed_pulses: list[int] | None = option(
        None, description="true pulses k = 1, 2, … that produce no event (not counted, not stamped)")
    missed_pulse_probability: float | None = quantity(
        None, unit="1", ge=0, lt=1, description="each true pulse is missed with this probability (drawn)")
    spurious_pulses: list[int] | None = option(
        None, description="k = 0, 1, …: a spurious event in the interval after true pulse k")
    spurious_pulse_probability: float | None = quantity(
        None, unit="1", ge=0, lt=1, description="a spurious event after each true pulse with this probability")
    spurious_position_fraction: float | None = quantity(
        None, unit="1", gt=0, lt=1,
        description="α: a spurious event at θ_k + α(θ_k+1 − θ_k); absent: α drawn per pulse")
    pulse_check_window: list[float] | None = option(
        None, description="[lo, hi] × the nominal pulse interval: shorter rejected, longer corrected "
                          "(round(Δ/T_e) pulses); absent: no detection")
    fault_seed: int = quantity(0, unit="1", ge=0, le=MAX_SEED,
                               description="seed of the per-pulse fault draws (montecarlo: per scenario)")

    def has_faults(self) -> bool:
        """Whether the pulse-fault model is on (a fault or the detection given)."""
        return any(getattr(self, name) is not None for name in FAULT_KEYS)

    def check_faults(self, prefix: str, resolution_s: float | None) -> None:
        for name, lo in (("missed_pulses", 1), ("spurious_pulses", 0)):
            ks = getattr(self, name)
            if ks is None:
                continue
            bad = [k for k in ks if k < lo]
            if bad:
                raise config_error(key(prefix, name), f"pulse numbers must be >= {lo}, got {bad[0]}")
            if len(set(ks)) != len(ks):
                raise config_error(key(prefix, name), f"lists a pulse twice: {ks!r}")
        if self.spurious_position_fraction is not None and (
                self.spurious_pulses is None and self.spurious_pulse_probability is None):
            raise config_error(key(prefix, "spurious_position_fraction"),
                               "needs spurious_pulses or spurious_pulse_probability (the events it places)")
        w = self.pulse_check_window
        if w is not None:
            if len(w) != 2:
                raise config_error(key(prefix, "pulse_check_window"),
                                   f"must be [lo, hi] (2 numbers), got {len(w)} entries")
            lo, hi = w
            if not lo > 0:
                raise config_error(key(prefix, "pulse_check_window"), f"lo must be > 0, got {lo}")
            if not lo < hi:
                raise config_error(key(prefix, "pulse_check_window"), f"lo must be < hi, got [{lo}, {hi}]")
        if self.timer_bits is not None and not (resolution_s or 0.0) > 0:
            raise config_error(key(prefix, "timer_bits"),
                               "needs timer_resolution_s > 0 (the wrap is 2^timer_bits · timer_resolution_s)")

    def check_wrap(self, prefix: str, resolution_s: float | None, ppr: int, speed_rad_s: float) -> None:
        """The wrap W = 2^timer_bits · timer_resolution_s longer than the pulse interval
        2π/(PPR·ω_r): the software unwraps by the stamp differences mod W
        (docs/timing.md §5), which loses whole wraps otherwise."""
        if self.timer_bits is None or not (resolution_s or 0.0) > 0:
            return
        wrap = float(2 ** self.timer_bits) * float(resolution_s)
        interval = 2 * math.pi / (ppr * speed_rad_s)
        if not wrap > interval:
            raise config_error(key(prefix, "timer_bits"),
                               f"the timer wraps at 2^{self.timer_bits} · timer_resolution_s = {wrap:.6g} s, not "
                               f"beyond the pulse interval 2π/(ppr·speed) = {interval:.6g} s at {speed_rad_s:g} rad/s "
                               "(the unwrapped time would lose whole wraps): use more bits")

    def fault_spec(self) -> dict:
        """The keys given, as the builder reads them (config keys only, so that a spec can be
        written back as a config; the builder derives timer_wrap_s = 2^timer_bits ·
        timer_resolution_s)."""
        out: dict[str, Any] = {}
        for name in (*FAULT_KEYS, "clock_drift_ppm", "timer_bits"):
            v = getattr(self, name)
            if v is not None:
                out[name] = list(v) if isinstance(v, list) else v
        if self.has_faults():
            out["fault_seed"] = self.fault_seed
        return out


FAULT_KEYS = ("missed_pulses", "missed_pulse_probability", "spurious_pulses", "spurious_pulse_probability",
              "spurious_position_fraction", "pulse_check_window")
"""The keys of :class:`EncoderFaults` that switch the pulse-fault model on (a ``PulseFaults``)."""


class _EncoderCore(Table):
    ppr: int = quantity(1, unit="pulses/rev", ge=1, le=100_000,
                        description="encoder resolution; the event-driven controller runs once per pulse")
    timer_resolution_s: float | None = quantity(
        None, unit="s", ge=0,
        description="tick of the timer that stamps the pulses (< pulse period); absent: exact")


class Encoder(EncoderFaults, _EncoderCore):
    """The incremental encoder of the event-driven controller (its pulses are the events),
    its timer and the controller's clock."""

    def check(self, prefix: str) -> None:
        self.check_faults(prefix, self.timer_resolution_s)

    def spec(self) -> dict:
        out: dict[str, Any] = {"ppr": self.ppr}
        if self.timer_resolution_s is not None:
            out["timer_resolution_s"] = self.timer_resolution_s
        out.update(self.fault_spec())
        return out


PROFILE_KEYS = ("speeds_rad_s", "hold_s", "ramp_start_rad", "ramp_s", "ramp_rad", "shape",
                "acceleration_gain_V_s2_per_rad")
"""The keys of ``[reference]`` that make a speed profile (docs/startup.md §1, §5)."""

_STANDSTILL: contextvars.ContextVar[bool] = contextvars.ContextVar("edcjax_schema_standstill", default=False)
"""Whether the kind being validated starts from standstill (the ``startup`` kind): only then is a
profile's ω_0 = 0 accepted (:func:`edcjax.config.scenario_config`'s ``standstill``)."""


@contextlib.contextmanager
def standstill_allowed(allowed: bool = True):
    """Within the block, a profile may start at ω_0 = 0 (the start-up, docs/startup.md §4)."""
    token = _STANDSTILL.set(bool(allowed))
    try:
        yield
    finally:
        _STANDSTILL.reset(token)


class Reference(Table):
    """The speed reference: a constant speed ``speed_rad_s`` (as in 0.4), or a speed profile
    ω_r(θ) (docs/startup.md §1): the speeds ``speeds_rad_s`` ω_0 … ω_m, and for each of the m
    ramps its start (``hold_s``: the time at ω_(i−1) before it; or ``ramp_start_rad``) and its
    length (``ramp_s``: its duration; or ``ramp_rad``), all of one ``shape``."""

    speed_rad_s: float | None = quantity(
        None, unit="rad/s", gt=0, le=MAX_SPEED_RAD_S, default_text="required",
        description="ω_r, constant reference speed (required unless speeds_rad_s gives a profile; exclusive with it)")
    speeds_rad_s: list[float] | None = quantity(
        None, unit="rad/s", min_length=1,
        description="a speed profile's ω_0 … ω_m (ω_i > 0; ω_0 = 0, standstill, for kind startup only)")
    hold_s: list[float] | None = quantity(
        None, unit="s",
        description="m times at ω_(i−1) before ramp i (≥ 0; default zeros); exclusive with ramp_start_rad")
    ramp_start_rad: list[float] | None = quantity(
        None, unit="rad",
        description="m angles a_i where ramp i starts (≥ 0, ramps not overlapping); exclusive with hold_s")
    ramp_s: list[float] | None = quantity(
        None, unit="s", description="m ramp durations T_i (> 0); exclusive with ramp_rad; one of them is required")
    ramp_rad: list[float] | None = quantity(
        None, unit="rad", description="m ramp lengths Θ_i (> 0); exclusive with ramp_s")
    shape: Literal["linear", "s_curve"] | None = option(
        None, default_text='`"linear"`',
        description='"linear": the trapezoid (constant acceleration on a ramp); '
                    '"s_curve": jerk-limited, S(x) = 3x² − 2x³')
    acceleration_gain_V_s2_per_rad: float | None = quantity(
        None, unit="V·s²/rad", ge=0,
        description="K_a of the feed-forward u_ff = K_ff ω_r + K_a a_r (a profile only); "
                    "absent: R J / k of [motor]; 0: off")

    # --- the form, one speed or a profile --------------------------------------------------
    def is_profile(self) -> bool:
        return self.speeds_rad_s is not None

    def speeds(self) -> list[float]:
        """ω_0 … ω_m (a constant speed: [ω_r])."""
        return list(self.speeds_rad_s) if self.is_profile() else [self.speed_rad_s]

    def final_speed_rad_s(self) -> float:
        """The speed held to the end (a profile's ω_m; ``SpeedProfile.speed_rad_s``)."""
        return self.speeds()[-1]

    def max_speed_rad_s(self) -> float:
        return max(self.speeds())

    def min_speed_rad_s(self) -> float:
        return min(self.speeds())

    def check(self, prefix: str) -> None:
        if not self.is_profile():
            if self.speed_rad_s is None:
                raise config_error(key(prefix, "speed_rad_s"),
                                   f"is required (or {key(prefix, 'speeds_rad_s')}, a speed profile)")
            stray = [k for k in PROFILE_KEYS if self.given(k)]
            if stray:
                raise config_error(key(prefix, stray[0]),
                                   f"is a key of a speed profile: give {key(prefix, 'speeds_rad_s')} "
                                   f"(instead of speed_rad_s)")
            return
        if self.given("speed_rad_s"):
            raise config_error(key(prefix, "speeds_rad_s"),
                               "give either speed_rad_s (a constant speed) or speeds_rad_s (a profile), not both")
        w = self.speeds_rad_s
        m = len(w) - 1
        where = key(prefix, "speeds_rad_s")
        for i, v in enumerate(w):
            if v > MAX_SPEED_RAD_S:
                raise config_error(key(where, i), f"must be <= {MAX_SPEED_RAD_S:g}, got {v!r}")
            if i > 0 and not v > 0:
                raise config_error(key(where, i), f"must be > 0, got {v!r} (only ω_0 may be 0, a start from "
                                                  "standstill)")
        if not w[0] >= 0:
            raise config_error(key(where, 0), f"must be >= 0, got {w[0]!r}")
        if w[0] == 0 and not _STANDSTILL.get():
            raise config_error(key(where, 0), "must be > 0: the spatial loop divides by ω_r (ω_0 = 0, a start "
                                              "from standstill, is for kind 'startup', docs/startup.md §4)")
        if m == 0 and not w[0] > 0:
            raise config_error(key(where, 0), "a profile of one speed is a constant speed: it must be > 0")
        for a, b in (("hold_s", "ramp_start_rad"), ("ramp_s", "ramp_rad")):
            if self.given(a) and self.given(b) and getattr(self, a) is not None and getattr(self, b) is not None:
                raise config_error(key(prefix, b), f"give either {a} or {b}, not both")
        for name in ("hold_s", "ramp_start_rad", "ramp_s", "ramp_rad"):
            v = getattr(self, name)
            if v is not None and len(v) != m:
                raise config_error(key(prefix, name),
                                   f"has {len(v)} entr{'y' if len(v) == 1 else 'ies'} for the {m} ramp"
                                   f"{'' if m == 1 else 's'} of speeds_rad_s ({m + 1} speeds: one entry per ramp)")
        if m and self.ramp_s is None and self.ramp_rad is None:
            raise config_error(key(prefix, "ramp_s"),
                               f"is required: the {m} ramp{'' if m == 1 else 's'} of speeds_rad_s need durations "
                               f"(ramp_s) or lengths (ramp_rad)")
        for name, strict in (("hold_s", False), ("ramp_start_rad", False), ("ramp_s", True), ("ramp_rad", True)):
            for i, v in enumerate(getattr(self, name) or ()):
                if not (v > 0 if strict else v >= 0):
                    raise config_error(key(key(prefix, name), i), f"must be {'>' if strict else '>='} 0, got {v!r}")
        shape = self.shape or "linear"
        if w[0] == 0 and m:
            if self.hold_s is not None and self.hold_s[0] > 0:
                raise config_error(key(key(prefix, "hold_s"), 0),
                                   "a hold at ω_0 = 0 (standstill) never moves: it must be 0")
            if self.ramp_start_rad is not None and self.ramp_start_rad[0] > 0:
                raise config_error(key(key(prefix, "ramp_start_rad"), 0),
                                   "the first ramp must start at 0 rad when ω_0 = 0 (standstill never reaches "
                                   f"{self.ramp_start_rad[0]:g} rad)")
            if shape == "s_curve":
                raise config_error(key(prefix, "shape"),
                                   '"s_curve" cannot start from standstill: ω_r ∝ θ − a_1 near its start, so '
                                   't_r = ∫ dθ/ω_r diverges; use "linear" for the first ramp from ω_0 = 0')
        if self.ramp_start_rad is not None:
            from .profile import geometry

            _, starts, lengths, _ = geometry(self.spec())
            for i in range(1, m):
                if starts[i] < starts[i - 1] + lengths[i - 1] * (1.0 - 1e-12):
                    raise config_error(key(key(prefix, "ramp_start_rad"), i),
                                       f"ramp {i + 1} starts at {starts[i]:g} rad, before ramp {i} ends at "
                                       f"{starts[i - 1] + lengths[i - 1]:g} rad (ramps are ordered and do not "
                                       "overlap: a_i + Θ_i ≤ a_(i+1))")

    def spec(self) -> dict:
        """The normalised table: ``{"speed_rad_s"}`` for a constant speed (as in 0.4); for a
        profile ``speeds_rad_s``, ``shape``, the start form given (``hold_s``, zeros if
        neither, or ``ramp_start_rad``), the length form given (``ramp_s`` or ``ramp_rad``;
        neither with one speed) and ``acceleration_gain_V_s2_per_rad`` if given. The keys
        keep the config's form, so that a drawn ``reference.ramp_s[0]`` is a leaf of the
        spec and a spec written back as a config is the same profile."""
        if not self.is_profile():
            return {"speed_rad_s": self.speed_rad_s}
        m = len(self.speeds_rad_s) - 1
        out: dict[str, Any] = {"speeds_rad_s": list(self.speeds_rad_s), "shape": self.shape or "linear"}
        if self.ramp_start_rad is not None:
            out["ramp_start_rad"] = list(self.ramp_start_rad)
        else:
            out["hold_s"] = list(self.hold_s) if self.hold_s is not None else [0.0] * m
        if self.ramp_rad is not None:
            out["ramp_rad"] = list(self.ramp_rad)
        elif self.ramp_s is not None:
            out["ramp_s"] = list(self.ramp_s)
        else:
            out["ramp_s"] = []
        if self.acceleration_gain_V_s2_per_rad is not None:
            out["acceleration_gain_V_s2_per_rad"] = self.acceleration_gain_V_s2_per_rad
        return out


# --- the processor and the controllers' update timing (issue 20) ------------------------

EXECUTION_DISTRIBUTIONS = ("constant", "uniform", "normal", "exponential", "discrete", "sequence")
"""Forms of the per-update execution time C_j (docs/timing.md §1; ``edcjax.timing.ExecutionTime``)."""

MAX_RELEASES_PER_HYPERPERIOD = 1_000_000
"""A task set whose hyperperiod (periods rationalised to 1 µs) holds more releases is refused
(``edcjax.timing.TaskSet.hyperperiod_s`` refuses it too: its release table is static)."""

_PROCESSOR_COSTS = ("cycles_per_add", "cycles_per_mul", "cycles_per_div", "cycles_per_move",
                    "cycles_per_interrupt", "cycles_per_timestamp_read", "cycles_per_output_write",
                    "cycles_per_update_overhead")


class Task(Table):
    """``[[processor.tasks]]``: a periodic task on the controller's processor (fixed priority,
    preemptive; TrueTime's convention: a lower number is more urgent). A task with a smaller
    priority number than the controller interrupt's (``controller.timing.priority``), i.e. more
    urgent, preempts it; the others never delay it. Every job of a task takes ``execution_time_s`` (caches, DMA and bus
    contention are not modelled)."""

    name: str | None = option(None, description="its name in the tables (default task<i>)")
    period_s: float = quantity(..., unit="s", gt=0, description="T_i, release period (rationalised to 1 µs)")
    execution_time_s: float = quantity(..., unit="s", ge=0,
                                       description="C_i, execution time of every job (a leaf: drawable)")
    priority: int = quantity(..., unit="1", ge=0, description="fixed priority; lower = more urgent (distinct)")
    offset_s: float = quantity(0.0, unit="s", ge=0, description="first release (then every period_s)")

    def check(self, prefix: str) -> None:
        if round(self.period_s * 1e6) < 1:
            raise config_error(key(prefix, "period_s"),
                               f"must be at least 1 µs (periods are rationalised to 1 µs), got {self.period_s}")
        if self.offset_s >= self.period_s:  # edcjax.timing.Task: 0 ≤ offset < period
            raise config_error(key(prefix, "offset_s"),
                               f"{self.offset_s:g} s must be below its period_s ({self.period_s:g} s): "
                               "a release pattern repeats with the period")

    def spec(self, i: int) -> dict:
        return {"name": self.name or f"task{i}", "period_s": self.period_s,
                "execution_time_s": self.execution_time_s, "priority": self.priority,
                "offset_s": self.offset_s}


class Processor(Table):
    """``[processor]``: the controller's processor, shared by every kind: the ASSUMED cycle
    costs of :class:`edcjax.cpuload.ProcessorModel` (kind ``cpu-load``; ``execution_time_s =
    "cpuload"`` of ``[controller.timing]``) and the periodic tasks that compete with the
    controller's interrupt."""

    preset: Literal["fixed", "float"] = option(
        "fixed", description="defaults of the costs: fixed point, or software floating point")
    clock_Hz: float | None = quantity(None, unit="Hz", gt=0, description="CPU clock (default: the preset's, 20 MHz)")
    arithmetic: Literal["fixed", "float"] | None = option(None, description="arithmetic label (default: the preset's)")
    cycles_per_add: float | None = quantity(None, unit="cycles", ge=0,
                                            description="cycles of one add (default: the preset's)")
    cycles_per_mul: float | None = quantity(None, unit="cycles", ge=0,
                                            description="cycles of one mul (default: the preset's)")
    cycles_per_div: float | None = quantity(None, unit="cycles", ge=0,
                                            description="cycles of one div (default: the preset's)")
    cycles_per_move: float | None = quantity(None, unit="cycles", ge=0,
                                             description="cycles of one move (default: the preset's)")
    cycles_per_interrupt: float | None = quantity(None, unit="cycles", ge=0,
                                                  description="cycles of one interrupt (default: the preset's)")
    cycles_per_timestamp_read: float | None = quantity(
        None, unit="cycles", ge=0, description="cycles of one timestamp read (default: the preset's)")
    cycles_per_output_write: float | None = quantity(
        None, unit="cycles", ge=0, description="cycles of one output write (default: the preset's)")
    cycles_per_update_overhead: float | None = quantity(
        None, unit="cycles", ge=0, description="cycles of one update overhead (default: the preset's)")
    tasks: list[Task] = option(default_factory=list, description="[[processor.tasks]] entries")

    @field_validator("tasks", mode="before")
    @classmethod
    def _one_task(cls, value: Any) -> Any:
        return _as_list(value)

    def check(self, prefix: str) -> None:
        names = [t.name or f"task{i}" for i, t in enumerate(self.tasks)]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise config_error(key(key(key(prefix, "tasks"), i), "name"),
                                   f"{name!r} is also task {names.index(name)}")
        prios = [t.priority for t in self.tasks]
        for i, p in enumerate(prios):
            if p in prios[:i]:
                raise config_error(key(key(key(prefix, "tasks"), i), "priority"),
                                   f"{p} is also the priority of task {names[prios.index(p)]!r} "
                                   "(priorities are distinct)")
        if self.tasks:
            releases, hyper_us = releases_per_hyperperiod([t.period_s for t in self.tasks])
            if releases > MAX_RELEASES_PER_HYPERPERIOD:
                raise config_error(key(prefix, "tasks"),
                                   f"the hyperperiod of the periods (rationalised to 1 µs) is {hyper_us * 1e-6:.6g} s "
                                   f"with {round(releases):,} releases > {MAX_RELEASES_PER_HYPERPERIOD:,}: choose "
                                   "periods with a shorter common multiple")

    def costs(self) -> dict:
        """The cost model as :func:`edcjax.cpuload.processor_model` takes it (preset filled in)."""
        from ..cpuload import ProcessorModel

        base = ProcessorModel.software_float() if self.preset == "float" else ProcessorModel.fixed_point()
        out: dict[str, Any] = {"preset": self.preset}
        for f in dataclasses.fields(ProcessorModel):
            v = getattr(self, f.name)
            out[f.name] = getattr(base, f.name) if v is None else v
        return out

    def spec(self) -> dict:
        """The normalised table: the costs (preset filled in) and ``tasks`` (names filled in)."""
        return {**self.costs(), "tasks": [t.spec(i) for i, t in enumerate(self.tasks)]}


def releases_per_hyperperiod(periods_s: list[float]) -> tuple[float, int]:
    """(releases in one hyperperiod, the hyperperiod [µs]) of periods rationalised to 1 µs."""
    ticks = [max(1, round(T * 1e6)) for T in periods_s]
    hyper = 1
    for t in ticks:
        hyper = hyper * t // math.gcd(hyper, t)
        if hyper > 10**15:  # beyond any table: stop before the integers grow further
            break
    return float(sum(hyper / t for t in ticks)), hyper


def _normal_mean(b: float, s: float) -> float:
    """E[max(0, b + s·Z)], Z standard normal truncated at ±3 (docs/timing.md §1)."""
    if s == 0:
        return max(b, 0.0)

    def phi(z):
        return math.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)

    def Phi(z):
        return 0.5 * (1 + math.erf(z / math.sqrt(2)))

    lo = max(-b / s, -3.0)
    if lo >= 3.0:
        return 0.0
    return (b * (Phi(3.0) - Phi(lo)) + s * (phi(lo) - phi(3.0))) / (Phi(3.0) - Phi(-3.0))


def execution_mean_s(distribution: str, base_s: float, spread_s: float, values_s=None, weights=None) -> float:
    """The mean of the execution time C (docs/timing.md §1), in plain Python: the
    utilisation check runs before JAX is imported."""
    b, s = float(base_s), float(spread_s)
    if distribution == "constant":
        return b
    if distribution == "uniform":
        return b + 0.5 * s
    if distribution == "normal":
        return _normal_mean(b, s)
    if distribution == "exponential":
        # C = b − s·log(1 − u(1 − e⁻¹⁰)): s times Exp(1) truncated at 10.
        e = math.exp(-10.0)
        return b + s * (1.0 - 10.0 * e / (1.0 - e))
    v = [float(x) for x in values_s]
    if distribution == "discrete":
        w = [1.0] * len(v) if weights is None else [float(x) for x in weights]
        return sum(a * c for a, c in zip(v, w, strict=True)) / sum(w)
    return sum(v) / len(v)  # sequence: the values cycle


def execution_max_s(distribution: str, base_s: float, spread_s: float, values_s=None) -> float:
    """The largest execution time C can take (the support's upper end)."""
    b, s = float(base_s), float(spread_s)
    if distribution == "constant":
        return b
    if distribution == "uniform":
        return b + s
    if distribution == "normal":
        return max(0.0, b + 3.0 * s)
    if distribution == "exponential":
        return b + 10.0 * s
    return max(float(x) for x in values_s)


class Timing(Table):
    """``[controller.timing]`` / ``[baseline.timing]``: the controller's update timing
    (issue 20; lecture 6.2): the execution time C_j of every update, drawn per update; when
    the output is applied (``asap``: at the finish, a variable delay; ``fixed``: held to
    the release + a fixed delay, lecture 6.2.3); the interrupt's priority among
    ``[[processor.tasks]]``; and what an overrun (an update still running at the next
    release) does. Exclusive with the constant ``delay_s`` / ``delay_fraction``."""

    execution_time_s: float = quantity(
        0.0, unit="s", ge=0, toml_type='number or `"cpuload"`',
        description='b, base execution time; "cpuload": the update\'s cycles on [processor] (edcjax.cpuload)')
    execution_spread_s: float = quantity(0.0, unit="s", ge=0,
                                         description="s, the random part's scale (uniform: width; normal: σ; "
                                                     "exponential: mean)")
    execution_distribution: Literal[EXECUTION_DISTRIBUTIONS] = option(
        "uniform", description="C = b (constant), b + s·u (uniform), max(0, b + s·z), z ~ N(0,1) within ±3 "
                               "(normal), b + s·Exp(1) truncated at 10·s, s = execution_spread_s (exponential), "
                               "atoms (discrete), cycled values (sequence)")
    execution_values_s: list[float] | None = option(
        None, min_length=1, description="the atoms (discrete) or the per-update sequence (sequence) [s]")
    execution_weights: list[float] | None = option(
        None, min_length=1, description="the atoms' weights (discrete; default equal, normalised)")
    policy: Literal["asap", "fixed"] = option(
        "asap", description='"asap": output at the finish; "fixed": held to the release + the fixed delay')
    fixed_delay_s: float | None = quantity(
        None, unit="s", ge=0, description='the fixed delay of policy = "fixed" (or fixed_delay_fraction)')
    fixed_delay_fraction: float | None = quantity(
        None, unit="1", ge=0, description="the fixed delay as a fraction of the update period (2π/(PPR·ω_r) or T_s)")
    allow_beyond_period: bool = option(False, description="allow a fixed delay longer than the update period")
    overrun: Literal["skip", "abort", "queue"] = option(
        "skip", description="an update still running at the next release: skip the next, abort this, or queue")
    priority: int = quantity(1, unit="1", ge=0,
                             description="the interrupt's priority among [[processor.tasks]] (lower = more urgent)")
    seed: int = quantity(0, unit="1", ge=0, le=MAX_SEED,
                         description="seed of the per-update draws (montecarlo: folded into each scenario's key)")
    _from_cpuload: bool = PrivateAttr(False)

    @model_validator(mode="wrap")
    @classmethod
    def _cpuload(cls, data: Any, handler) -> Any:
        # "cpuload" is resolved against [processor] and the controller by ScenarioConfig /
        # Baseline (they know both); here it only marks the table.
        cpuload = isinstance(data, dict) and data.get("execution_time_s") == "cpuload"
        out = handler({**data, "execution_time_s": 0.0} if cpuload else data)
        out._from_cpuload = cpuload
        return out

    @field_validator("execution_time_s", mode="before")
    @classmethod
    def _number_or_cpuload(cls, value: Any) -> Any:
        if isinstance(value, str):
            raise ValueError(f'must be a number [s] >= 0 or "cpuload", got {value!r}')
        return value

    def check(self, prefix: str) -> None:
        d = self.execution_distribution
        if d in ("discrete", "sequence"):
            if self.execution_values_s is None:
                raise config_error(key(prefix, "execution_values_s"), f"is required by execution_distribution = {d!r}")
            bad = [v for v in self.execution_values_s if not v >= 0]
            if bad:
                raise config_error(key(prefix, "execution_values_s"), f"execution times must be >= 0, got {bad[0]}")
            for name in ("execution_time_s", "execution_spread_s"):
                if self.given(name):
                    raise config_error(key(prefix, name), f"is not used by execution_distribution = {d!r} "
                                                          "(execution_values_s are the execution times)")
        elif self.execution_values_s is not None:
            raise config_error(key(prefix, "execution_values_s"),
                               f'is used by execution_distribution = "discrete" or "sequence" only, not {d!r}')
        if self.execution_weights is not None:
            w = self.execution_weights
            if d != "discrete":
                raise config_error(key(prefix, "execution_weights"),
                                   f'is used by execution_distribution = "discrete" only, not {d!r}')
            if len(w) != len(self.execution_values_s):
                raise config_error(key(prefix, "execution_weights"),
                                   f"has {len(w)} entries for {len(self.execution_values_s)} execution_values_s")
            if any(not x >= 0 for x in w) or not sum(w) > 0:
                raise config_error(key(prefix, "execution_weights"), f"must be >= 0 with a positive sum, got {w}")
        if d == "constant" and self.execution_spread_s != 0:
            raise config_error(key(prefix, "execution_spread_s"),
                               'is not used by execution_distribution = "constant" (C = execution_time_s)')
        if self.given("fixed_delay_s") and self.given("fixed_delay_fraction"):
            raise config_error(key(prefix, "fixed_delay_fraction"),
                               "give either fixed_delay_s or fixed_delay_fraction, not both")
        if self.policy == "fixed":
            if self.fixed_delay_s is None and self.fixed_delay_fraction is None:
                raise config_error(key(prefix, "policy"),
                                   '"fixed" needs a fixed delay: fixed_delay_s or fixed_delay_fraction')
        else:
            for name in ("fixed_delay_s", "fixed_delay_fraction"):
                if getattr(self, name) is not None:
                    raise config_error(key(prefix, name), f'is used by policy = "fixed" only, not {self.policy!r}')

    def base_s(self, cpuload_s: float | None) -> float:
        return float(cpuload_s) if self._from_cpuload else self.execution_time_s

    def mean_s(self, cpuload_s: float | None = None) -> float:
        """The mean execution time [s] (the ISR's share of the utilisation)."""
        return execution_mean_s(self.execution_distribution, self.base_s(cpuload_s), self.execution_spread_s,
                                self.execution_values_s, self.execution_weights)

    def check_period(self, prefix: str, period_s: float, what: str) -> None:
        """The fixed delay within the update period ``period_s`` (``what`` says which) unless
        ``allow_beyond_period``."""
        if self.allow_beyond_period:
            return
        if self.fixed_delay_s is not None and self.fixed_delay_s > period_s:
            raise config_error(key(prefix, "fixed_delay_s"),
                               f"{self.fixed_delay_s:g} s is beyond the update period {what} = {period_s:.6g} s "
                               "(set allow_beyond_period = true to allow it)")
        if self.fixed_delay_fraction is not None and self.fixed_delay_fraction > 1.0:
            raise config_error(key(prefix, "fixed_delay_fraction"),
                               f"{self.fixed_delay_fraction:g} × the update period {what} is beyond the update "
                               "period (set allow_beyond_period = true to allow it)")

    def check_processor(self, prefix: str, processor: Processor, period_s: float, where: str,
                        cpuload_s: float | None) -> None:
        """Distinct priorities (the interrupt's among the tasks'), and the utilisation of the
        task set with the interrupt at its mean execution time, at the update rate 1/period_s
        (the highest reference speed, for the event-driven controller), at most 1."""
        for i, t in enumerate(processor.tasks):
            if t.priority == self.priority:
                raise config_error(key(prefix, "priority"),
                                   f"{self.priority} is also the priority of processor.tasks[{i}] "
                                   f"({t.name or f'task{i}'!r}); priorities are distinct")
        tasks_u = sum(t.execution_time_s / t.period_s for t in processor.tasks)
        mean = self.mean_s(cpuload_s)
        isr_u = mean / period_s
        if tasks_u + isr_u > 1.0:
            # The mean with no spread: when that alone fits, the spread is what pushed the
            # utilisation over 1, so the message names execution_spread_s (and the base).
            mean0 = execution_mean_s(self.execution_distribution, self.base_s(cpuload_s), 0.0,
                                     self.execution_values_s, self.execution_weights)
            by_spread = self.execution_spread_s > 0 and tasks_u + mean0 / period_s <= 1.0
            if tasks_u >= isr_u:
                blame = "processor.tasks"
            else:
                blame = key(prefix, "execution_spread_s" if by_spread else "execution_time_s")
            how = (f": execution_time_s {self.base_s(cpuload_s):.4g} s plus the share of "
                   f"execution_spread_s {self.execution_spread_s:.4g} s, {self.execution_distribution}"
                   if self.execution_spread_s > 0 else "")
            raise config_error(blame, f"the task-set utilisation is {tasks_u + isr_u:.4g} > 1: tasks {tasks_u:.4g} + "
                                      f"the controller's interrupt {mean:.4g} s (mean{how}) every {period_s:.6g} s "
                                      f"({where}) = {isr_u:.4g}")

    def spec(self, period_s: float, cpuload_s: float | None = None) -> dict:
        """The normalised table: ``execution_time_s`` in seconds (from the CPU-load model for
        ``"cpuload"``, ``execution_source`` says which), ``fixed_delay_s`` (from
        ``fixed_delay_fraction`` × the update period at the reference speed; the fraction is
        kept, and the builder re-derives the delay from it, traced in the speed)."""
        out: dict[str, Any] = {
            "execution_time_s": self.base_s(cpuload_s), "execution_spread_s": self.execution_spread_s,
            "execution_distribution": self.execution_distribution,
            "execution_source": "cpuload" if self._from_cpuload else "config",
            "policy": self.policy, "allow_beyond_period": self.allow_beyond_period,
            "overrun": self.overrun, "priority": self.priority, "seed": self.seed}
        for name in ("execution_values_s", "execution_weights"):
            if getattr(self, name) is not None:
                out[name] = list(getattr(self, name))
        if self.fixed_delay_fraction is not None:
            out["fixed_delay_fraction"] = self.fixed_delay_fraction
            out["fixed_delay_s"] = self.fixed_delay_fraction * period_s
        elif self.fixed_delay_s is not None:
            out["fixed_delay_s"] = self.fixed_delay_s
        return out


def cpuload_execution_s(processor: Processor, controller: dict | None = None, baseline: dict | None = None,
                        speed_rad_s: float = 388.0) -> float:
    """The execution time [s] of one update from the CPU-load model (:mod:`edcjax.cpuload`,
    numpy only): the cycles of one event-driven pulse update (``controller``: its
    type, gains, realisation; H_c1 or H_c2) or of one baseline sample (``baseline``: its T_s
    and PPR) on ``processor``, over its clock."""
    from ..cpuload import baseline_spec, edc_spec, processor_model

    proc = processor_model(processor.costs())
    if baseline is not None:
        cost = baseline_spec({"sample_period_s": baseline["sample_period_s"], "ppr": baseline["ppr"],
                              "observer_extrapolate_with": "measured", "observer_cost_scale": 1.0,
                              "hardware_capture": False}).sample_cost()
    else:
        c = controller
        cost = edc_spec({"ppr": c["ppr"], "controller": c["type"], "kp": c["kp"], "kd": c["kd"],
                         "realisation": c["realisation"], "schedule_online": False,
                         "schedule_speed": "measured"}, speed_rad_s).pulse_cost()
    return float(cost.cycles(proc)) / float(proc.clock_Hz)


# --- the controllers -------------------------------------------------------------------

class Controller(Table):
    """The event-driven controller (section 3): H_c1 (eq. 8), H_c2 (eq. 9) or a transfer
    function in ẑ, with the feed-forward of eq. (6) and the actuator it drives."""

    type: Literal["Hc1", "Hc2", "tf"] = option(
        "Hc2", description='"Hc1" (eq. 8), "Hc2" (eq. 9, speed-scheduled) or "tf" (num/den in ẑ)')
    kp: float = quantity(1.0, unit="1", description="K_p of H_c1/H_c2 (not for tf)")
    kd: float = quantity(12.0, unit="1", description="K_d of H_c1/H_c2 (not for tf)")
    num: list[float] | None = option(
        None, min_length=1, description="H(ẑ) numerator, descending powers of ẑ (tf: required)")
    den: list[float] | None = option(
        None, min_length=1, description="H(ẑ) denominator, descending powers of ẑ; causal (tf: required)")
    error_time_unit_s: float = quantity(1e-3, unit="s", gt=0,
                                        description="unit of the time error e_t at the controller input")
    schedule_speed_unit_rad_s: float = quantity(1000.0, unit="rad/s", gt=0,
                                                description="unit of ω_e in the schedule of H_c2")
    schedule_on: Literal["reference", "measured"] = option(
        "reference", description='the scheduling speed ω_e of H_c2 at a pulse: "reference", the profile\'s '
                                 'ω_r(θ_k); "measured", the speed estimated from the pulse stamps '
                                 "(docs/startup.md §2)")
    sign: float = quantity(-1.0, unit="1", description="±1: u = u_ff + sign · H(ẑ) · e_t")
    delay_s: float = quantity(
        0.0, unit="s", ge=0, description="computational delay τ (< pulse period); exclusive with delay_fraction")
    delay_fraction: float | None = quantity(
        None, unit="1", ge=0, lt=1,
        description="the delay as a fraction of the pulse period 2π/(PPR·ω_r); exclusive with delay_s")
    realisation: Literal["direct", "state_space"] = option(
        "direct", description='"direct" or "state_space" (output first, lecture 6.3.5)')
    feedforward_gain_V_s_per_rad: float | None = quantity(
        None, unit="V·s/rad", ge=0, description="K_ff of eq. (6); absent: k + BR/k of [motor]")
    voltage_limit_V: float | None = quantity(
        None, unit="V", gt=0, description="supply limit: |u| ≤ voltage_limit_V; absent: unlimited")
    timing: Timing | None = option(
        None, description="[controller.timing]: the update's execution time, output policy and priority; "
                          "absent: the constant delay_s")

    def check(self, prefix: str) -> None:
        if self.timing is not None:
            for name in ("delay_s", "delay_fraction"):
                if self.given(name):
                    raise config_error(key(prefix, name), f"give either {key(prefix, name)} or "
                                                          f"[{key(prefix, 'timing')}], not both")
        if self.sign not in (-1.0, 1.0):
            raise config_error(key(prefix, "sign"), f"must be -1 or +1, got {self.sign}")
        if self.type == "tf":
            for name in ("num", "den"):
                if getattr(self, name) is None:
                    raise config_error(key(prefix, name), "is required")
            for name in ("kp", "kd"):
                if self.given(name):
                    raise config_error(key(prefix, name), 'is not used by type = "tf" (give num and den)')
            if all(v == 0 for v in self.den):
                raise config_error(key(prefix, "den"), "must have a non-zero coefficient")
            num, den = self.polynomials()
            if len(num) > len(den):
                raise config_error(
                    key(prefix, "num"),
                    f"improper (non-causal) controller: deg num = {len(num) - 1} > deg den = {len(den) - 1}")
        else:
            for name in ("num", "den"):
                if self.given(name):
                    raise config_error(key(prefix, name), f'is used by type = "tf" only, not {self.type!r}')
        if self.given("delay_s") and self.given("delay_fraction"):
            raise config_error(key(prefix, "delay_fraction"), "give either delay_s or delay_fraction, not both")

    def polynomials(self) -> tuple[list[float], list[float]]:
        """(num, den) of a ``tf`` controller with leading zeros stripped."""
        num, den = list(self.num or []), list(self.den or [])
        while len(num) > 1 and num[0] == 0:
            num = num[1:]
        while den and den[0] == 0:
            den = den[1:]
        return num, den

    def check_delay(self, prefix: str, period_s: float) -> None:
        """A delay below the pulse period T_p = 2π/(PPR·ω_r) (the next pulse must find the
        previous update applied)."""
        if self.delay_s >= period_s:
            raise config_error(
                key(prefix, "delay_s"),
                f"must be shorter than the pulse period 2π/(ppr·speed) = {period_s:.6g} s, got {self.delay_s}")

    def spec(self, period_s: float) -> dict:
        """The normalised spec table (``validate_scenario_spec``'s ``"controller"``):
        ``delay_s`` in seconds at the reference speed (from ``delay_fraction`` if given)."""
        out: dict[str, Any] = {"type": self.type, "error_time_unit_s": self.error_time_unit_s,
                               "schedule_speed_unit_rad_s": self.schedule_speed_unit_rad_s,
                               "sign": self.sign}
        if self.given("schedule_on"):  # absent: the spec (and a sweep's hash) as in 0.4
            out["schedule_on"] = self.schedule_on
        if self.type == "tf":
            out["num"], out["den"] = self.polynomials()
        else:
            out["kp"], out["kd"] = self.kp, self.kd
        if self.delay_fraction is not None:
            out["delay_s"] = self.delay_fraction * period_s
            out["delay_fraction"] = self.delay_fraction
        else:
            out["delay_s"] = self.delay_s
        out["realisation"] = self.realisation
        for name in ("feedforward_gain_V_s_per_rad", "voltage_limit_V"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out


GAIN_NAMES = ("observer_position_gain", "observer_velocity_gain_per_s", "kp_V_per_rad", "kd_V_s_per_rad")
"""The baseline's tuning parameters, in the order of :func:`edcjax.observer_design.design_gains`."""


class _BaselineCore(Table):

    ppr: int = quantity(12, unit="pulses/rev", ge=1, le=100_000, description="the baseline's encoder resolution")
    sample_period_s: float = quantity(
        0.004, unit="s", ge=MIN_SAMPLE_PERIOD_S, le=1.0,
        description="T_s, sample period (250 Hz in the paper; faster than 100 kHz is not this baseline)")
    substeps: int = quantity(8, unit="1", ge=1, le=1024, description="RK4 sub-steps per sample")
    timer_resolution_s: float = quantity(0.0, unit="s", ge=0,
                                         description="tick of the timer that stamps the pulses (< T_s)")
    observer_position_gain: float | None = quantity(
        None, unit="1", description="ℓ_θ of the observer; absent: pole placement (ω_n = 60 rad/s, ζ = 0.7)")
    observer_velocity_gain_per_s: float | None = quantity(
        None, unit="1/s", description="ℓ_ω of the observer; absent: pole placement (ω_n = 60 rad/s, ζ = 0.7)")
    kp_V_per_rad: float | None = quantity(
        None, unit="V/rad", description="K_p of the PD; absent: pole placement (ω_n = 8 rad/s, ζ = 0.7)")
    kd_V_s_per_rad: float | None = quantity(
        None, unit="V·s/rad", description="K_d of the PD; absent: pole placement (ω_n = 8 rad/s, ζ = 0.7)")
    delay_s: float | None = quantity(
        None, unit="s", ge=0, description="computational delay (< T_s); default 0; exclusive with delay_fraction")
    delay_fraction: float | None = quantity(
        None, unit="1", ge=0, lt=1, description="the delay as a fraction of T_s; exclusive with delay_s")
    voltage_limit_V: float | None = quantity(
        None, unit="V", gt=0, description="supply limit: |u| ≤ voltage_limit_V; absent: unlimited")
    feedforward_gain_V_s_per_rad: float | None = quantity(
        None, unit="V·s/rad", ge=0, description="K_ff of eq. (6); absent: k + BR/k of [motor]")
    realisation: Literal["direct", "state_space"] | None = option(
        None, description='"direct" (default) or "state_space" form of the observer-PD')
    pwm_substeps: int | None = quantity(
        None, unit="1", ge=1, le=100_000,
        description="RK4 sub-steps per piece of a PWM period (switched drive); absent: from L/R")
    schedule_on: Literal["reference", "measured"] | None = option(
        None, default_text='`"reference"`',
        description='the speed its operating point (feed-forward, observer model) follows: "reference", ω_r '
                    '(the only one modelled: its gains are fixed; "measured" is refused); docs/startup.md §5')

    def check(self, prefix: str) -> None:
        T = self.sample_period_s
        if self.schedule_on == "measured":
            # The observer-based PD has fixed gains and its operating point is the
            # reference's (edcjax.observer): a measured schedule is not modelled.
            raise config_error(key(prefix, "schedule_on"),
                               '"measured" is not modelled for the observer-based PD (its gains are fixed, its '
                               'feed-forward follows the reference speed): use "reference"')
        if not self.timer_resolution_s < T:
            raise config_error(key(prefix, "timer_resolution_s"), f"must be < {T}, got {self.timer_resolution_s}")
        if self.given("delay_s") and self.given("delay_fraction"):
            raise config_error(key(prefix, "delay_fraction"), "give either delay_s or delay_fraction, not both")
        if self.delay_s is not None and not self.delay_s < T:
            raise config_error(key(prefix, "delay_s"),
                               f"must be shorter than the sample period sample_period_s = {T:g} s, "
                               f"got {self.delay_s}")

    def resolve(self, motor: dict, prefix: str = "baseline") -> dict:
        """The normalised table (``validate_baseline``'s result): the gains not given designed
        on ``motor`` (the nominal motor's spec dict), then the observer and the PD checked to
        be stable on it (spectral radii of (I − LC)Φ and Φ − ΓK below 1)."""
        from ..observer_design import (DEFAULT_CONTROLLER_POLES, DEFAULT_OBSERVER_POLES, design_gains,
                                       spectral_radii)

        T = self.sample_period_s
        out: dict[str, Any] = {"ppr": self.ppr, "sample_period_s": T, "substeps": self.substeps,
                               "timer_resolution_s": self.timer_resolution_s}
        designed = design_gains(
            motor, T,
            controller_natural_freq_rad_s=DEFAULT_CONTROLLER_POLES["natural_freq_rad_s"],
            controller_damping_ratio=DEFAULT_CONTROLLER_POLES["damping_ratio"],
            observer_natural_freq_rad_s=DEFAULT_OBSERVER_POLES["natural_freq_rad_s"],
            observer_damping_ratio=DEFAULT_OBSERVER_POLES["damping_ratio"])
        for name, default in designed.items():
            given = getattr(self, name)
            out[name] = float(default) if given is None else given
        if self.delay_fraction is not None:
            out["delay_s"] = self.delay_fraction * T
            out["delay_fraction"] = self.delay_fraction
        for name in ("delay_s", "voltage_limit_V", "feedforward_gain_V_s_per_rad", "realisation",
                     "pwm_substeps", "schedule_on"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        rho_o, rho_c = spectral_radii(out, motor, T)
        if not rho_o < 1.0:
            l1 = out["observer_position_gain"]
            name = "observer_velocity_gain_per_s" if 0.0 < l1 < 2.0 else "observer_position_gain"
            raise config_error(
                key(prefix, name),
                f"observer unstable at sample_period_s = {T:g}: spectral radius of (I − L C) Φ is "
                f"{rho_o:.4g} ≥ 1 (observer_position_gain = {l1:g}, observer_velocity_gain_per_s = "
                f"{out['observer_velocity_gain_per_s']:g}; roughly 0 < ℓ_θ < 2 and "
                f"0 < ℓ_ω T_s < 4 − 2 ℓ_θ)")
        if not rho_c < 1.0:
            raise config_error(
                key(prefix, "kd_V_s_per_rad" if out["kp_V_per_rad"] > 0 else "kp_V_per_rad"),
                f"the PD does not stabilise the nominal motor at sample_period_s = {T:g}: spectral "
                f"radius of Φ − Γ K is {rho_c:.4g} ≥ 1 (kp_V_per_rad = {out['kp_V_per_rad']:g}, "
                f"kd_V_s_per_rad = {out['kd_V_s_per_rad']:g})")
        return out


class Baseline(EncoderFaults, _BaselineCore):
    """The industrial time-driven baseline (paper section 4): an observer-based PD sampled
    every T_s on its own encoder (:mod:`edcjax.observer`). Gains not given are designed by
    pole placement at T_s on the nominal motor (:func:`edcjax.observer_design.design_gains`).
    Its encoder's clock, timer wrap and pulse faults are the keys of ``[encoder]``; its
    update timing is ``[baseline.timing]``."""

    timing: Timing | None = option(
        None, description="[baseline.timing]: the sample's execution time, output policy and priority; "
                          "absent: the constant delay_s")

    def check(self, prefix: str) -> None:
        super().check(prefix)
        self.check_faults(prefix, self.timer_resolution_s)
        if self.timing is not None:
            for name in ("delay_s", "delay_fraction"):
                if self.given(name):
                    raise config_error(key(prefix, name), f"give either {key(prefix, name)} or "
                                                          f"[{key(prefix, 'timing')}], not both")

    def resolve(self, motor: dict, prefix: str = "baseline", processor: dict | None = None,
                speed_rad_s: float | None = None) -> dict:
        """:meth:`_BaselineCore.resolve` plus the encoder's clock, wrap (checked against the
        pulse interval at ``speed_rad_s``) and faults, and the update timing checked against
        T_s and ``processor`` (the validated ``[processor]`` table's spec; None: no tasks,
        the default costs)."""
        out = super().resolve(motor, prefix)
        if speed_rad_s is not None:
            self.check_wrap(prefix, self.timer_resolution_s, self.ppr, speed_rad_s)
        out.update(self.fault_spec())
        if self.timing is not None:
            T = self.sample_period_s
            proc = validate_processor(processor)
            t = self.timing
            cpuload_s = cpuload_execution_s(proc, baseline=out) if t._from_cpuload else None
            where = key(prefix, "timing")
            t.check_period(where, T, "sample_period_s")
            t.check_processor(where, proc, T, f"the sample period {key(prefix, 'sample_period_s')}", cpuload_s)
            out["timing"] = t.spec(T, cpuload_s)
        return out


def validate_processor(processor: dict | None) -> Processor:
    """The :class:`Processor` of a normalised ``processor`` spec (or None: the defaults)."""
    if processor is None:
        return Processor()
    raw = {k: v for k, v in processor.items() if k not in ("tasks",) and k in Processor.model_fields}
    raw["tasks"] = [{k: v for k, v in t.items()} for t in processor.get("tasks", [])]
    return Processor.model_validate(raw)


# --- the disturbance -------------------------------------------------------------------

class Sine(Table):
    """One sinusoid of the spatial disturbance: a·sin(νθ + φ)."""

    amplitude_Nm: float = quantity(..., unit="N·m", description="a, amplitude")
    freq_rad_per_rad: float | None = quantity(
        None, unit="rad/rad", ge=0, description="ν, spatial frequency (or freq_cycles_per_rad: exactly one)")
    freq_cycles_per_rad: float | None = quantity(
        None, unit="cycles/rad", ge=0, description="ν/2π (or freq_rad_per_rad: exactly one)")
    phase_rad: float = quantity(0.0, unit="rad", description="φ, phase")

    def check(self, prefix: str) -> None:
        if (self.freq_rad_per_rad is None) == (self.freq_cycles_per_rad is None):
            raise config_error(key(prefix, "freq_rad_per_rad"),
                               "give exactly one of freq_rad_per_rad or freq_cycles_per_rad")

    def spec(self) -> dict:
        out: dict[str, Any] = {"amplitude_Nm": self.amplitude_Nm}
        for name in ("freq_rad_per_rad", "freq_cycles_per_rad"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        out["phase_rad"] = self.phase_rad
        return out


class Sheet(Table):
    """A train of sheets through the nip: a torque while a sheet is in it, with smooth
    entry and exit ramps centred on its edges (:func:`edcjax.disturbances.sheet_profile`)."""

    pages_per_min: float = quantity(..., unit="1/min", gt=0,
                                    description="sheet rate; pitch = ω_r · 60 / pages_per_min [rad]")
    torque_Nm: float = quantity(..., unit="N·m", description="torque while a sheet is in the nip")
    nip_length_rad: float = quantity(..., unit="rad", gt=0,
                                     description="motor angle during which a sheet is in the nip")
    entry_width_rad: float = quantity(2 * math.pi, unit="rad", gt=0,
                                      description="width of the entry ramp, centred on the edge")
    exit_width_rad: float = quantity(2 * math.pi, unit="rad", gt=0,
                                     description="width of the exit ramp, centred on the edge")
    first_sheet_rad: float = quantity(0.0, unit="rad", ge=0,
                                      description="nominal leading edge of the first sheet (no sheet before it)")
    edge_shape: Literal[EDGE_SHAPES] = option(
        "quintic", description='ramp shape: "quintic" (C²), "cosine" (C¹) or "linear" (C⁰)')

    def half_widths_rad(self) -> float:
        return 0.5 * (self.entry_width_rad + self.exit_width_rad)

    def check(self, prefix: str) -> None:
        # Edge ramps are centred on the edges (edcjax.disturbances.sheet_profile): the entry
        # ramp must end before the exit ramp starts.
        half = self.half_widths_rad()
        if half > self.nip_length_rad:
            raise config_error(
                key(prefix, "entry_width_rad"),
                f"(entry_width_rad + exit_width_rad)/2 = {half:.4g} exceeds nip_length_rad = "
                f"{self.nip_length_rad:.4g} (the centred entry ramp must end before the exit ramp starts)")

    def check_pitch(self, prefix: str, speed_rad_s: float) -> None:
        """A sheet must have left the nip before the next one's entry ramp starts."""
        pitch = speed_rad_s * 60.0 / self.pages_per_min
        extent = self.nip_length_rad + self.half_widths_rad()
        if extent >= pitch:
            raise config_error(
                key(prefix, "nip_length_rad"),
                f"nip_length_rad + (entry_width_rad + exit_width_rad)/2 = {extent:.4g} is not below the "
                f"sheet pitch {pitch:.4g} rad (= speed_rad_s · 60 / pages_per_min at speed_rad_s = "
                f"{speed_rad_s:g} rad/s; a sheet must have left before the next one enters)")

    def spec(self) -> dict:
        return self.model_dump()


MEASURED_KEYS = ("measured_csv", "measured_angle_column", "measured_time_column", "measured_speed_rad_s",
                 "measured_torque_column", "measured_n_sines", "measured_max_freq_rad_per_rad",
                 "measured_false_alarm")


class Disturbance(Table):
    """The load torque d(θ) of eq. (1), a function of the motor angle: a mean load, sinusoids,
    sheets, or a logged torque fitted by :mod:`edcjax.measured`."""

    load_Nm: float = quantity(0.0, unit="N·m", description="d_e, constant mean load")
    sine: list[Sine] = option(default_factory=list, description="[[disturbance.sine]] entries")
    sheets: list[Sheet] = option(default_factory=list, description="[[disturbance.sheets]] entries")
    measured_csv: str | None = option(
        None, description="a logged torque (CSV, relative to the config file): mean load + fitted sines "
                          "(docs/measured_disturbance.md); load_Nm is then refused")
    measured_angle_column: str | None = option(None, description='the motor-angle column [rad] (default "theta_rad")')
    measured_time_column: str | None = option(
        None, description="or a time column [s], with measured_speed_rad_s (θ = ω·t)")
    measured_speed_rad_s: float | None = quantity(None, unit="rad/s", gt=0,
                                                  description="the constant speed of a time-stamped log")
    measured_torque_column: str = option("torque_Nm", description="the torque column [N·m]")
    measured_n_sines: int = quantity(16, unit="1", ge=0, le=256,
                                     description="at most this many fitted lines; fewer when the rest is noise")
    measured_max_freq_rad_per_rad: float | None = quantity(
        None, unit="rad/rad", gt=0, description="highest fitted spatial frequency; absent: the log's Nyquist")
    measured_false_alarm: float = quantity(1e-3, unit="1", gt=0, lt=1,
                                           description="significance of a fitted line (Schuster's test)")

    @field_validator("sine", "sheets", mode="before")
    @classmethod
    def _one_entry(cls, value: Any) -> Any:
        return _as_list(value)

    def check(self, prefix: str) -> None:
        if self.measured_csv is None:
            stray = sorted(k for k in self.model_fields_set if k.startswith("measured_"))
            if stray:
                raise config_error(key(prefix, stray[0]), f"needs {key(prefix, 'measured_csv')} (the CSV it describes)")

    def spec(self, prefix: str = "disturbance") -> dict:
        dist: dict[str, Any] = {"load_Nm": self.load_Nm,
                                "sine": [s.spec() for s in self.sine],
                                "sheets": [s.spec() for s in self.sheets]}
        if self.measured_csv is not None:
            from ..measured import disturbance_entries_from_table

            disturbance_entries_from_table(self, dist, prefix)
        return dist


# --- the run ---------------------------------------------------------------------------

class Simulation(Table):
    """The simulated window and the loop's numerics. The window is given in pulses
    (``n_pulses``, ``settle_pulses``) or in seconds (``print_s``, ``settle_s``; converted at
    ω_r, along a speed profile (the pulses of the angle it covers), or for the time-driven
    baseline at T_s); the kinds say which they take."""

    n_pulses: int | None = quantity(None, unit="pulses", ge=1, le=100_000_000,
                                    description="pulses to simulate (or print_s/settle_s)")
    settle_pulses: int | None = quantity(None, unit="pulses", ge=0,
                                         description="first pulses excluded from the statistics (default 0)")
    print_s: float | None = quantity(None, unit="s", gt=0,
                                     description="printing window (or n_pulses); the paper's is 5 s")
    settle_s: float | None = quantity(None, unit="s", ge=0,
                                      description="start-up excluded from the statistics; the paper's is 2 s")
    substeps: int = quantity(4, unit="1", ge=1, le=1024, description="RK4 sub-steps per pulse distance")
    min_speed_fraction: float = quantity(0.1, unit="1", gt=0, lt=1,
                                         description="stall threshold, fraction of ω_r")
    max_speed_fraction: float = quantity(3.0, unit="1", gt=1, le=1e6,
                                         description="over-speed threshold, multiple of ω_r")
    dtype: Literal["float64", "float32"] = option("float64", description='"float64" or "float32"')
    initial_speed_rad_s: float | None = quantity(None, unit="rad/s", gt=0,
                                                 description="speed at θ = 0; absent: ω_r (a profile's ω_0)")

    def seconds_form(self) -> bool:
        return self.given("print_s") or self.given("settle_s")

    def check(self, prefix: str) -> None:
        pulses = self.given("n_pulses") or self.given("settle_pulses")
        if self.seconds_form() and pulses:
            raise config_error(key(prefix, "print_s"),
                               "give either print_s/settle_s or n_pulses/settle_pulses, not both")
        if (self.n_pulses is not None and self.settle_pulses is not None
                and self.settle_pulses >= self.n_pulses):
            raise config_error(key(prefix, "settle_pulses"),
                               f"must be < n_pulses = {self.n_pulses}, got {self.settle_pulses}")

    def refuse(self, names, prefix: str, why: str) -> None:
        """Refuse the keys ``names`` that this kind does not read (like an unknown key)."""
        for name in names:
            if self.given(name):
                raise config_error(key(prefix, name), f"unknown key ({why})")


class Limits(Table):
    """What one run may compute and keep (checked before anything is compiled)."""

    max_steps: float = quantity(2.0e10, unit="1", gt=0,
                                description="RK4 sub-steps of the whole run (2e10: about two minutes of the "
                                            "event-driven loop on a 2-core CPU)")
    max_trace_GiB: float = quantity(2.0, unit="GiB", gt=0, description="memory of the per-step arrays kept")


class TopLevel(Table):
    """The keys at the top of every config (beside the tables)."""

    kind: str | None = option(None, description="the experiment kind (edcjax run dispatches on it)")
    title: str | None = option(None, description="report title")
    seed: int | None = quantity(None, unit="1", ge=0, le=2**32 - 1,
                                description="base of every random draw, jax.random.key(seed)")


# --- the scenario as a whole -----------------------------------------------------------

SCENARIO_TABLES = ("motor", "encoder", "reference", "controller", "disturbance", "processor")
"""The tables of :class:`ScenarioConfig` (what ``validate_scenario_spec`` reads)."""


class ScenarioConfig(Table):
    """The scenario tables of a config, and the checks between them."""

    motor: Motor = option(default_factory=Motor, description="the motor (eq. 1)")
    encoder: Encoder = option(default_factory=Encoder, description="the event-driven controller's encoder")
    reference: Reference = option(..., description="the speed reference")
    controller: Controller = option(default_factory=Controller, description="the event-driven controller")
    disturbance: Disturbance = option(default_factory=Disturbance, description="the load torque d(θ)")
    processor: Processor = option(default_factory=Processor,
                                  description="the controller's processor: cycle costs and competing tasks")

    def pulse_period_s(self) -> float:
        """T_p = 2π/(PPR·ω_r) [s]; with a profile at its HIGHEST speed, the shortest pulse
        period: what a delay and the timer resolution must stay below at every pulse."""
        return 2 * math.pi / (self.encoder.ppr * self.reference.max_speed_rad_s())

    def check_profile(self, prefix: str) -> None:
        """What the spatial loop with a profile does not model (docs/startup.md §2), refused
        with one line: issue 20's update timing, the controller's clock, the timer wrap and
        the pulse faults; and ``controller.delay_fraction`` (a fraction of which pulse period,
        when the speed changes? The loop's delay is a time: ``controller.delay_s``)."""
        if not self.reference.is_profile():
            return
        why = "not modelled with a speed profile (reference.speeds_rad_s, docs/startup.md §2)"
        if self.controller.timing is not None:
            raise config_error(key(prefix, "controller.timing"), f"update timing is {why}")
        for name in ("timer_bits", "clock_drift_ppm", *FAULT_KEYS):
            if getattr(self.encoder, name) is not None:
                raise config_error(key(prefix, f"encoder.{name}"),
                                   f"the controller's clock, timer wrap and pulse faults are {why}")
        if self.controller.delay_fraction is not None:
            raise config_error(key(prefix, "controller.delay_fraction"),
                               "a fraction of the pulse period is ambiguous when the speed changes: give the "
                               "delay in seconds, controller.delay_s (the loop's delay is a time)")

    def check(self, prefix: str) -> None:
        # The reference's own checks first (parents are checked before children, and every
        # check below reads its speeds).
        self.reference.check(key(prefix, "reference"))
        self.check_profile(prefix)
        period = self.pulse_period_s()
        self.controller.check(key(prefix, "controller"))  # its own checks first (parents run first)
        self.controller.check_delay(key(prefix, "controller"), period)
        res = self.encoder.timer_resolution_s
        # The wrap must exceed the LONGEST pulse interval (the lowest speed; refused with a
        # profile above, so this is the constant speed).
        self.encoder.check_wrap(key(prefix, "encoder"), res, self.encoder.ppr, self.reference.min_speed_rad_s())
        if res is not None and not res < period:
            raise config_error(key(prefix, "encoder.timer_resolution_s"),
                               f"must be shorter than the pulse period 2π/(ppr·speed) = {period:.6g} s, got {res}"
                               + (f" (at the profile's highest speed {self.reference.max_speed_rad_s():g} rad/s)"
                                  if self.reference.is_profile() else ""))
        for i, sheet in enumerate(self.disturbance.sheets):
            where = key(key(prefix, "disturbance.sheets"), i)
            sheet.check(where)
            # The sheets are fixed in angle (d(θ)); pages_per_min is their rate at the FINAL
            # speed of a profile (the print speed; the builder's pitch uses the same speed).
            sheet.check_pitch(where, self.reference.final_speed_rad_s())
        t = self.controller.timing
        if t is not None:
            where = key(prefix, "controller.timing")
            # Its own checks and the processor's first (children are checked after parents).
            t.check(where)
            self.processor.check(key(prefix, "processor"))
            t.check_period(where, period, "2π/(ppr·speed)")
            t.check_processor(where, self.processor, period,
                              f"the pulse period at reference.speed_rad_s = {self.reference.max_speed_rad_s():g} rad/s",
                              self._cpuload_s())

    def _cpuload_s(self) -> float | None:
        t = self.controller.timing
        if t is None or not t._from_cpuload:
            return None
        if self.controller.type == "tf":
            raise config_error("controller.timing.execution_time_s",
                               '"cpuload" counts the operations of H_c1 (eq. 8) or H_c2 (eq. 9), not type = "tf"')
        c = {"ppr": self.encoder.ppr, "type": self.controller.type, "kp": self.controller.kp,
             "kd": self.controller.kd, "realisation": self.controller.realisation}
        # The highest speed: the update rate, and so the load, is largest there (timing is
        # refused with a profile, so this is the constant speed).
        return cpuload_execution_s(self.processor, controller=c, speed_rad_s=self.reference.max_speed_rad_s())

    def spec(self) -> dict:
        """The normalised spec dict (:func:`edcjax.config.validate_scenario_spec`)."""
        motor = self.motor.model_dump(exclude_none=True)
        controller = self.controller.spec(self.pulse_period_s())
        if self.controller.timing is not None:
            # The timing replaces the constant delay (exclusive): no delay_s in the spec.
            controller.pop("delay_s", None)
            controller["timing"] = self.controller.timing.spec(self.pulse_period_s(), self._cpuload_s())
        out = {"motor": motor, "encoder": self.encoder.spec(),
               "reference": self.reference.spec(),
               "controller": controller,
               "disturbance": self.disturbance.spec("disturbance")}
        if self.given("processor"):  # absent: the spec (and a sweep's hash) as before issue 20
            out["processor"] = self.processor.spec()
        return out


TABLES: dict[str, type[Table]] = {
    "motor": Motor, "encoder": Encoder, "reference": Reference, "controller": Controller,
    "controller.timing": Timing, "baseline": Baseline, "baseline.timing": Timing,
    "processor": Processor, "processor.tasks": Task, "disturbance": Disturbance,
    "disturbance.sine": Sine, "disturbance.sheets": Sheet, "simulation": Simulation, "limits": Limits,
}
"""Every scenario table by its dotted name (the config reference lists them in this order)."""


STRUCTURAL_LEAVES = ("encoder.ppr", "baseline.ppr", "simulation.substeps", "baseline.substeps",
                     "disturbance.spectrum.n_sines")
"""Leaves that change the compiled program: in a sweep they take a list of values, each a
grid axis and its own compiled group (issue 19)."""


class Leaf(typing.NamedTuple):
    """One numeric leaf of the scenario tables, as declared (for the sweeps' random variables)."""

    path: str            # dotted, entries by index: "disturbance.sheets[0].torque_Nm"
    table: type[Table]
    name: str
    unit: str
    default: Any         # None: optional (absent); ...: required
    bounds: dict         # {"gt": 0.0, ...} as declared
    integer: bool

    def violation(self, value: float) -> str | None:
        """``"must be > 0"`` if ``value`` is outside the bounds, else None."""
        ops = {"gt": (">", lambda v, b: v > b), "ge": (">=", lambda v, b: v >= b),
               "lt": ("<", lambda v, b: v < b), "le": ("<=", lambda v, b: v <= b)}
        for op, bound in self.bounds.items():
            sign, ok = ops[op]
            if not ok(value, bound):
                shown = int(bound) if float(bound).is_integer() and abs(bound) < 1e15 else bound
                return f"must be {sign} {shown}"
        return None


_PATH_TABLE = {"motor": Motor, "encoder": Encoder, "reference": Reference, "controller": Controller,
               "baseline": Baseline, "disturbance": Disturbance, "simulation": Simulation, "limits": Limits,
               "processor": Processor}


def leaf(path: str) -> Leaf:
    """The declaration of the numeric leaf at ``path`` (``"motor.inertia_kgm2"``,
    ``"disturbance.sheets[2].torque_Nm"``); ConfigError naming ``path`` if there is none."""
    parts = path.split(".")
    model: type[Table] | None = _PATH_TABLE.get(parts[0])
    for part in parts[1:-1]:
        if model is None:
            break
        info = model.model_fields.get(re.sub(r"\[\d+\]$", "", part))
        inner = [a for a in typing.get_args(info.annotation)
                 if isinstance(a, type) and issubclass(a, Table)] if info is not None else []
        model = inner[0] if inner else None
    name = re.sub(r"\[\d+\]$", "", parts[-1]) if len(parts) > 1 else ""
    info = model.model_fields.get(name) if model is not None else None
    kinds = [a for a in (typing.get_args(info.annotation) or (info.annotation,)) if a in (float, int)] \
        if info is not None else []
    if not kinds:
        raise config_error(path, "is not a numeric key of the scenario tables")
    bounds = {op: getattr(m, op) for m in info.metadata for op in ("gt", "ge", "lt", "le")
              if getattr(m, op, None) is not None}
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    return Leaf(path=path, table=model, name=name, unit=str(extra.get("unit", "")),
                # "required" unless another key is given (reference.speed_rad_s): no default either.
                default=... if info.is_required() or extra.get("default_text") == "required" else info.default,
                bounds=bounds,
                integer=kinds[0] is int)
