"""TOML experiment configs: loading and validation with one-line errors.

Every error is a :class:`ConfigError` that names the dotted key and what is wrong, e.g.
``motor.inertia_kgm2: must be > 0, got -1.0``. The CLI prints it on one line and exits
with status 2, before anything is compiled (and before JAX is imported).

The scenario tables every kind shares (``[motor]``, ``[encoder]``, ``[reference]``,
``[controller]`` (with ``[controller.timing]``), ``[baseline]`` (with ``[baseline.timing]``),
``[processor]``, ``[disturbance]``, ``[simulation]``, ``[limits]``) are
declared once, as pydantic models, in :mod:`edcjax.schema.scenario`; the functions here
validate a config's tables with them and return the normalised dicts that the builder
(:mod:`edcjax.builder`) and the scipy references read: :func:`validate_scenario_spec`,
:func:`validate_simulation`, :func:`validate_baseline`, :func:`validate_baseline_experiment`,
:func:`validate_limits`, and the top level of a kind, :func:`validate_top_level`.
:func:`check_budget` refuses a run over the limits before it is compiled.

A kind's own table is a :class:`~edcjax.schema.base.Table` of its module, validated with
:func:`edcjax.schema.validate` on top of these.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .schema import profile as _profile
from .schema.base import validate
from .schema.scenario import (EDGE_SHAPES, FAULT_KEYS, MAX_SPEED_RAD_S, MIN_SAMPLE_PERIOD_S, PROFILE_KEYS,
                              SCENARIO_TABLES, Baseline, Limits, ScenarioConfig, Simulation, TopLevel,
                              standstill_allowed)

__all__ = [
    "BASELINE_EXPERIMENT_TABLES",
    "CLOCK_AND_FAULT_KEYS",
    "EDGE_SHAPES",
    "FREQ_UNITS",
    "MAX_SPEED_RAD_S",
    "MIN_SAMPLE_PERIOD_S",
    "PROFILE_KEYS",
    "PROFILE_UNMODELLED_KINDS",
    "SCENARIO_TABLES",
    "STANDSTILL_KINDS",
    "TOP_SCENARIO_TABLES",
    "ConfigError",
    "DEFAULT_LIMITS",
    "baseline_budget",
    "check_budget",
    "check_encodable",
    "check_top_level",
    "set_limits",
    "validate_limits",
    "load_toml",
    "resolve_data_paths",
    "parse_key_path",
    "parse_override",
    "apply_overrides",
    "pulse_period_s",
    "reference_speed_rad_s",
    "refuse_profile",
    "refuse_unmodelled",
    "scenario_config",
    "validate_baseline",
    "validate_baseline_experiment",
    "validate_scenario_spec",
    "validate_simulation",
    "validate_top_level",
    "window_sizes",
]

TOP_SCENARIO_TABLES = ("motor", "encoder", "reference", "controller", "disturbance", "simulation", "processor")
"""The scenario tables a simulating kind accepts at the top level by default
(:func:`validate_top_level`); a kind that runs the baseline adds ``"baseline"``."""


FREQ_UNITS = ("rad_per_rad", "cycles_per_rad")
"""Units of a spatial frequency in the linear analysis (:mod:`edcjax.linear`)."""


class ConfigError(ValueError):
    """A config value is missing, of the wrong type, or out of range."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}" if key else message)


def load_toml(path: str | Path) -> dict:
    """Read a TOML file; a syntax error becomes a ConfigError with line and column."""
    path = Path(path)
    if not path.exists():
        raise ConfigError("", f"config file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:  # a folder, no permission, a broken device
        raise ConfigError("", f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:  # TOML is UTF-8 by definition
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError("", f"{path}: not valid UTF-8 (byte 0x{data[exc.start]:02x} on line "
                              f"{line}); save the file as UTF-8") from None
    try:
        config = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # tomllib's message already carries "(at line L, column C)".
        raise ConfigError("", f"{path}: TOML syntax error: {exc}") from None
    return resolve_data_paths(config, path.resolve().parent)


def resolve_data_paths(config: dict, base_dir: str | Path) -> dict:
    """Make the data-file paths of a config absolute, relative to ``base_dir`` (the config
    file's folder), in place: ``disturbance.measured_csv`` and the ``csv`` of
    ``disturbance.spectrum.component`` (and ``montecarlo.spectrum.component``) entries
    (:mod:`edcjax.measured`). A config then runs from any working directory; ``--set``
    values, applied later, stay relative to it. Values of the wrong type are left for validation to report."""
    base = Path(base_dir)

    def fix(table, key):
        if isinstance(table, dict) and isinstance(table.get(key), str) and table[key]:
            table[key] = str(base / Path(table[key]).expanduser())

    fix(config.get("disturbance"), "measured_csv")
    mc = config.get("montecarlo")
    # [disturbance.spectrum] (the new place), [montecarlo.spectrum] (until the sweeps move)
    for table in (config.get("disturbance"), mc):
        spectrum = table.get("spectrum") if isinstance(table, dict) else None
        comps = spectrum.get("component") if isinstance(spectrum, dict) else None
        for comp in [comps] if isinstance(comps, dict) else comps if isinstance(comps, list) else []:
            fix(comp, "csv")
    return config


def check_encodable(config: Any, prefix: str = "") -> None:
    """Refuse strings that cannot be written as UTF-8 (e.g. undecodable bytes in ``--set``).

    Python maps undecodable command-line bytes to lone surrogates; they would pass
    validation and fail only when the report is written, after the whole run.
    """
    if isinstance(config, dict):
        for k, v in config.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            check_encodable(k, key)
            check_encodable(v, key)
    elif isinstance(config, list):
        for i, v in enumerate(config):
            check_encodable(v, f"{prefix}[{i}]")
    elif isinstance(config, str):
        try:
            config.encode("utf-8")
        except UnicodeEncodeError:
            raise ConfigError(prefix, f"contains bytes that are not valid UTF-8: {config!a}") from None


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key.sub=value`` (value in TOML syntax; bare words are strings)."""
    if "=" not in text:
        raise ConfigError("--set", f"expected key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError("--set", f"empty key in {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


_SEGMENT = re.compile(r"([^.\[\]]+)((?:\[[^\]]*\])*)")
_INDEX = re.compile(r"\[([^\]]*)\]")


def parse_key_path(key: str) -> list[str | int]:
    """Split a ``--set`` key into table keys and array indices.

    ``disturbance.sheets[0].pages_per_min`` → ``["disturbance", "sheets", 0, "pages_per_min"]``;
    several indices may follow a name (``a[0][1]``). An index is a non-negative integer.
    """
    path: list[str | int] = []
    for part in key.split("."):
        m = _SEGMENT.fullmatch(part.strip())
        if m is None:
            raise ConfigError("--set", f"cannot read the key {key!r} (expected name.name[0].name, "
                                       f"got the part {part!r})")
        path.append(m.group(1).strip())
        for idx in _INDEX.findall(m.group(2)):
            if not idx.strip().isdigit():
                raise ConfigError("--set", f"{key}: the index [{idx}] must be a non-negative integer")
            path.append(int(idx))
    return path


def _dotted(path: list[str | int]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _suggest(name: str, valid: Iterable[str], prefix: str) -> str:
    """`` (did you mean PREFIX.KEY?)`` for the valid key closest to ``name``, or ``""``."""
    close = difflib.get_close_matches(name, sorted(str(v) for v in valid), n=1)
    if not close:
        return ""
    return f" (did you mean {prefix + '.' if prefix else ''}{close[0]}?)"


def apply_overrides(config: dict, overrides: Iterable[str]) -> dict:
    """Apply ``--set`` overrides in place (creating tables as needed) and return config.

    A key is dotted, with ``[i]`` to pick entry i of an array (of tables or of values):
    ``--set disturbance.sheets[0].pages_per_min=60``. An index reaches only an entry the
    config has (one-line error otherwise, naming the array and its length); a missing key
    before an index is an error that suggests the closest key at that level.
    """
    for text in overrides:
        key, value = parse_override(text)
        path = parse_key_path(key)
        node: Any = config
        for i, part in enumerate(path[:-1]):
            here, nxt = _dotted(path[: i + 1]), path[i + 1]
            if isinstance(part, int):
                child = _index(node, part, _dotted(path[:i]))
            else:
                if part not in node and isinstance(nxt, int):
                    raise ConfigError(here, f"is not in the config, so it has no entry [{nxt}]"
                                            + _suggest(part, node, _dotted(path[:i])))
                child = node.setdefault(part, {})
            if isinstance(nxt, int):
                if not isinstance(child, list):
                    raise ConfigError(here, f"is not an array ({_type_name(child)}); cannot index [{nxt}]")
            elif isinstance(child, list):
                rest = _dotted([0, *path[i + 1:]])
                raise ConfigError(here, f"is an array; pick an entry by index, e.g. {here}{rest}")
            elif not isinstance(child, dict):
                raise ConfigError(here, f"is not a table ({_type_name(child)}); cannot set a sub-key")
            node = child
        last = path[-1]
        if isinstance(last, int):
            _index(node, last, _dotted(path[:-1]))
        node[last] = value
    return config


def _index(array: list, i: int, where: str) -> Any:
    if i >= len(array):
        have = "it is empty" if not array else (
            f"it has {len(array)} entr{'y' if len(array) == 1 else 'ies'}, [0]"
            + (f" to [{len(array) - 1}]" if len(array) > 1 else ""))
        raise ConfigError(f"{where}[{i}]", f"index out of range ({where} is an array and {have})")
    return array[i]


def _type_name(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


def validate_top_level(config: dict, kind: str | None, extra_tables: Iterable[str] = (), *,
                       scenario_tables: Iterable[str] = TOP_SCENARIO_TABLES, seed: bool = True,
                       title_default: str | None = "") -> dict:
    """The top level of a config of ``kind``: ``kind`` (required, and this kind; ``None``:
    not checked), ``title``, ``seed`` (``seed=False``: a kind that draws nothing refuses it),
    and no other keys than the scenario tables (``scenario_tables``) and the kind's own
    (``extra_tables``: its table, ``"baseline"`` …). An unknown key is refused with the
    closest valid one (did-you-mean).

    Returns ``{"kind", "title", "seed"}`` (``title``: ``title_default`` when absent; ``seed``:
    ``None`` when absent). ``[limits]`` is read by the CLI before (:func:`validate_limits`).
    """
    if not isinstance(config, dict):
        raise ConfigError("", f"a config must be a table, got {type(config).__name__}")
    allowed = {"kind", "title", *(("seed",) if seed else ()), *scenario_tables, *extra_tables}
    if kind in PROFILE_UNMODELLED_KINDS:
        # Before the unknown keys: a kind that reads no [reference] (linear) still says why.
        refuse_profile(config, kind)
    unknown = sorted(str(k) for k in config if k not in allowed)
    if unknown:
        raise ConfigError(unknown[0], "unknown key" + _suggest(unknown[0], allowed, ""))
    top = validate(TopLevel, {k: config[k] for k in ("kind", "title", "seed") if k in config})
    proc = config.get("processor")
    if "processor" in scenario_tables and isinstance(proc, dict) and proc.get("tasks"):
        # The tasks delay an update only through its timing: without one they would be ignored.
        if not any(isinstance(config.get(t), dict) and config[t].get("timing") is not None
                   for t in ("controller", "baseline")):
            # A misspelt table ([controller.timming]) is the likelier mistake: its unknown-key
            # error, with the did-you-mean, comes first.
            _refuse_unknown_scenario_keys(config, scenario_tables)
            raise ConfigError("processor.tasks", "compete with the controller's interrupt only when it has an "
                                                 "execution time: give [controller.timing] (or [baseline.timing])")
    if kind is not None:
        if top.kind is None:
            raise ConfigError("kind", "is required")
        if top.kind != kind:
            raise ConfigError("kind", f"must be one of {[kind]}, got {top.kind!r}")
    return {"kind": top.kind, "title": title_default if top.title is None else top.title,
            "seed": top.seed}


def _refuse_unknown_scenario_keys(config: dict, scenario_tables: Iterable[str]) -> None:
    """Raise the first unknown-key error of the scenario tables (and ``[baseline]``), if any;
    other errors are left to the kinds' own validation, in its order."""
    checks = [lambda: scenario_config(config)]
    if isinstance(config.get("baseline"), dict):
        checks.append(lambda: validate(Baseline, config.get("baseline"), "baseline"))
    for check in checks:
        try:
            check()
        except ConfigError as exc:
            if str(exc).split(": ", 1)[-1].startswith("unknown key"):
                raise
        except ValueError:  # another one-line error: reported later, where it belongs
            pass


def check_top_level(config: dict, allowed) -> str:
    """Reject unknown top-level keys of a config; return its (validated) ``title``.

    ``allowed``: every top-level key the kind reads (``kind``, ``title``, its tables; ``seed``
    only if listed). See :func:`validate_top_level` for the form that knows the scenario tables.
    """
    allowed = tuple(allowed)
    return validate_top_level(config, None, allowed, scenario_tables=(), seed="seed" in allowed)["title"] or ""


CLOCK_AND_FAULT_KEYS = ("timer_bits", "clock_drift_ppm", *FAULT_KEYS, "fault_seed")
"""The keys of issue 20 in ``[encoder]`` and ``[baseline]``: the controller's clock, the timer
wrap-around and the pulse faults (docs/timing.md §5, §6)."""


PROFILE_UNMODELLED_KINDS = ("linear", "delay-sweep", "pwm", "encoder-errors", "compare", "cpu-load", "timing")
"""The kinds that do not model a speed profile (docs/startup.md §1): their analyses and loops
are at one constant speed (the linear model, the time-driven baseline's kinds, the timing
study). They refuse ``reference.speeds_rad_s`` (:func:`refuse_profile`, called by
:func:`validate_top_level` and :func:`refuse_unmodelled`)."""

PROFILE_KINDS = "kind 'simulate', 'speed-profile', 'startup', 'montecarlo', 'tune' or 'worstcase'"
"""The kinds that do, as the refusal names them."""


def refuse_profile(config: dict, kind: str, *, use: str = PROFILE_KINDS) -> None:
    """Refuse the speed-profile keys of ``[reference]`` (:data:`PROFILE_KEYS`, the first one
    given) for a ``kind`` that does not model profiles: one line naming the key and the kinds
    that do."""
    ref = config.get("reference") if isinstance(config, dict) else None
    if not isinstance(ref, dict):
        return
    given = [k for k in PROFILE_KEYS if ref.get(k) is not None]
    if given:
        raise ConfigError(f"reference.{given[0]}", f"kind {kind!r} does not model a speed profile (it runs at "
                                                   f"one constant speed, reference.speed_rad_s); use {use}")


def refuse_unmodelled(config: dict, kind: str, *, timing: Iterable[str] = (), encoders: Iterable[str] = (),
                      use: str = "kind 'timing' or 'montecarlo'", profile: bool = False) -> None:
    """Refuse the timing keys of docs/timing.md §9 that ``kind`` would accept but not use,
    and (unless ``profile``: the kind models speed profiles) the speed-profile keys of
    ``[reference]`` (:func:`refuse_profile`, docs/startup.md §1).

    ``timing``: the tables (``"controller"``, ``"baseline"``) whose ``timing`` sub-table the kind
    does not model; when every timed table the config could have is refused, so are
    ``[[processor.tasks]]`` (they act only through an update's timing, §2). ``encoders``: the
    tables (``"encoder"``, ``"baseline"``) whose clock, wrap and fault keys
    (:data:`CLOCK_AND_FAULT_KEYS`) the kind does not model. One-line :class:`ConfigError`
    naming the key and the kinds that do model it; a kind that builds its scenarios through
    :func:`edcjax.builder.scenario_from_spec` keeps them (there they act).
    """
    if not profile:
        refuse_profile(config, kind)
    timing = tuple(timing)
    for t in timing:
        table = config.get(t)
        if isinstance(table, dict) and table.get("timing") is not None:
            raise ConfigError(f"{t}.timing", f"kind {kind!r} does not model update timing; use {use}")
    proc = config.get("processor")
    if {"controller", "baseline"} <= set(timing) and isinstance(proc, dict) and proc.get("tasks"):
        raise ConfigError("processor.tasks", f"kind {kind!r} does not model competing tasks; use {use}")
    for e in encoders:
        table = config.get(e)
        if not isinstance(table, dict):
            continue
        for name in CLOCK_AND_FAULT_KEYS:
            if table.get(name) is not None:
                raise ConfigError(f"{e}.{name}", f"kind {kind!r} does not model the controller's clock, timer "
                                                 f"wrap or pulse faults; use {use}")


# --- resource bounds, checked before anything is compiled -----------------------------

DEFAULT_LIMITS = {"max_steps": 2.0e10, "max_trace_GiB": 2.0}
"""What one run may compute and allocate (override in a config's ``[limits]`` table, or
with ``--set limits.max_steps=...``):

- ``max_steps``: integration work, RK4 sub-steps summed over every scenario and loop
  (2e10 is about two minutes of the event-driven loop on a 2-core CPU);
- ``max_trace_GiB``: memory of the per-step arrays the run keeps (traces), in GiB.
"""

_limits: dict = dict(DEFAULT_LIMITS)


def validate_limits(config: dict) -> dict:
    """Read and remove a config's optional ``[limits]`` table; return the limits in force."""
    return validate(Limits, config.pop("limits", None), "limits").model_dump()


def set_limits(limits: dict | None) -> dict:
    """Set the limits that :func:`check_budget` enforces (None: the defaults); return the old."""
    global _limits
    old, _limits = _limits, dict(DEFAULT_LIMITS if limits is None else limits)
    return old


def check_budget(key: str, *, steps: float, batch: float = 1, substeps: float = 1,
                 trace_steps: float = 0, trace_batch: float | None = None,
                 trace_fields: int = 8, what: str = "") -> None:
    """Refuse a run whose estimated work or trace memory is over the limits in force.

    Args:
        key: the dotted config key that made the run this large (named in the error).
        steps: loop steps per scenario (pulses or samples).
        batch: scenarios simulated (summed over controllers and sweep points).
        substeps: integration sub-steps per loop step.
        trace_steps: steps kept per traced scenario (0: no trace).
        trace_batch: scenarios traced (default ``batch``).
        trace_fields: arrays of 8 bytes kept per traced step.
        what: a few words on where the steps come from, for the message.
    """
    work = float(steps) * float(batch) * float(substeps)
    how = f" ({what})" if what else ""
    if not math.isfinite(work) or work > _limits["max_steps"]:
        raise ConfigError(
            key, f"makes the run too large: {float(steps):.3g} steps{how} x {float(batch):.3g} "
                 f"scenarios x {float(substeps):.3g} sub-steps = {work:.3g} integration steps, over "
                 f"limits.max_steps = {_limits['max_steps']:.3g} (raise it with --set limits.max_steps=...)")
    nb = float(batch if trace_batch is None else trace_batch)
    gib = float(trace_steps) * nb * trace_fields * 8 / 2**30
    if not math.isfinite(gib) or gib > _limits["max_trace_GiB"]:
        raise ConfigError(
            key, f"makes the trace too large: {float(trace_steps):.3g} steps{how} x {nb:.3g} scenarios x "
                 f"{trace_fields} fields x 8 bytes = {gib:.3g} GiB, over limits.max_trace_GiB = "
                 f"{_limits['max_trace_GiB']:.3g} (raise it with --set limits.max_trace_GiB=...)")


# --- the scenario tables shared by every experiment kind ------------------------------
# Declared once in edcjax.schema.scenario; the functions below return the normalised dicts
# that edcjax.builder.scenario_from_spec and the scipy references read.

STANDSTILL_KINDS = ("startup",)
"""The kinds whose speed profile may start at ω_0 = 0 (docs/startup.md §4)."""


def scenario_config(config: dict, *, standstill: bool | None = None) -> ScenarioConfig:
    """The validated :class:`~edcjax.schema.scenario.ScenarioConfig` of a config's scenario
    tables (:data:`SCENARIO_TABLES`; other top-level keys are not looked at, but ``kind``).

    ``standstill``: accept a speed profile that starts at ω_0 = 0 (the start-up, docs/startup.md
    §4); the spatial loop divides by ω_r, so every other kind refuses it. ``None``: when the
    config's ``kind`` is one of :data:`STANDSTILL_KINDS`."""
    if standstill is None:
        standstill = config.get("kind") in STANDSTILL_KINDS
    raw = {name: config[name] for name in SCENARIO_TABLES if config.get(name) is not None}
    raw.setdefault("reference", {})  # so that a missing table names reference.speed_rad_s
    with standstill_allowed(standstill):
        return validate(ScenarioConfig, raw)


def reference_speed_rad_s(reference: dict, which: str = "final") -> float:
    """A speed of a ``reference`` spec table [rad/s]: the constant ω_r, or a profile's
    ``"final"`` (ω_m, held to the end; what ``SpeedProfile.speed_rad_s`` returns), ``"max"``
    (the shortest pulse period: delays, timer resolution, update rates, CPU load) or
    ``"min"`` (the longest pulse interval; 0 from standstill)."""
    if which not in ("final", "max", "min"):
        raise ValueError(f"which must be 'final', 'max' or 'min', got {which!r}")
    return {"final": _profile.final_speed, "max": _profile.max_speed, "min": _profile.min_speed}[which](reference)


def validate_scenario_spec(config: dict, *, standstill: bool | None = None) -> dict:
    """Validate the scenario tables and return a normalised spec dict (defaults filled).

    The returned dict is what :func:`edcjax.builder.scenario_from_spec` and
    :func:`edcjax.reference.simulate_reference` both accept: ``motor`` (with
    ``inductance_H`` if given), ``encoder`` (``ppr``; ``timer_resolution_s`` if given),
    ``reference``, ``controller`` (``delay_s`` in seconds; with ``delay_fraction`` given,
    ``delay_s`` is that fraction of the pulse period at ``reference.speed_rad_s`` and
    ``delay_fraction`` is kept; ``feedforward_gain_V_s_per_rad`` and ``voltage_limit_V`` if
    given) and ``disturbance`` (``load_Nm``, ``sine``, ``sheets``; ``measured`` with a log).

    Issue 20: ``controller.timing`` (:meth:`edcjax.schema.scenario.Timing.spec`: the execution
    time in seconds, ``"cpuload"`` resolved on ``[processor]``; then no ``delay_s``),
    ``processor`` (its costs with the preset filled in and ``tasks``, only when the config
    gives ``[processor]``) and the encoder's ``clock_drift_ppm``, ``timer_bits`` and fault keys
    when given (``fault_seed`` with a fault).

    Issue 21 (docs/startup.md §1, §5): a speed profile's ``reference`` is
    :meth:`edcjax.schema.scenario.Reference.spec` (``speeds_rad_s``, ``shape``, ``hold_s`` or
    ``ramp_start_rad``, ``ramp_s`` or ``ramp_rad``, ``acceleration_gain_V_s2_per_rad`` if
    given; no ``speed_rad_s``: :func:`reference_speed_rad_s` says which speed a use needs);
    ``controller.schedule_on`` when given. ``standstill``: see :func:`scenario_config`.
    """
    return scenario_config(config, standstill=standstill).spec()


def validate_simulation(config: dict, spec: dict, *, batch: int = 1, trace: bool = True) -> dict:
    """Validate the ``[simulation]`` table of the spatial simulator; return it normalised.

    The window is ``n_pulses`` (+ ``settle_pulses``), or ``print_s`` (+ ``settle_s``, default
    0) converted at f_p = ω_r · PPR / 2π. ``batch`` scenarios of this length will be
    simulated (``trace``: with a per-pulse trace); the run is refused if that is over the
    limits (:func:`check_budget`).
    """
    s = validate(Simulation, config.get("simulation"), "simulation")
    ppr = spec["encoder"]["ppr"]
    ref = spec["reference"]
    if s.seconds_form():
        if s.print_s is None:
            raise ConfigError("simulation.print_s", "is required")
        settle_s = 0.0 if s.settle_s is None else s.settle_s
        if _profile.is_profile(ref):
            # A profile: the pulses up to the angle the reference covers in settle_s, then in
            # settle_s + print_s (docs/startup.md §1; Window.from_seconds does the same).
            n, settle = window_sizes(ref, print_s=s.print_s, settle_s=settle_s, ppr=ppr)
            what = f"settle_s + print_s of the speed profile, {n / (settle_s + s.print_s):.4g} pulses/s on average"
        else:
            pulses_per_s = ref["speed_rad_s"] * ppr / (2 * math.pi)
            settle = int(math.ceil(settle_s * pulses_per_s))
            n = settle + int(math.ceil(s.print_s * pulses_per_s))
            what = f"settle_s + print_s at {pulses_per_s:.4g} pulses/s"
        # The window came from seconds: blame the longer of the two.
        key = "simulation.settle_s" if settle_s > s.print_s else "simulation.print_s"
    else:
        if s.n_pulses is None:
            raise ConfigError("simulation.n_pulses", "is required")
        n, settle = s.n_pulses, 0 if s.settle_pulses is None else s.settle_pulses
        key, what = "simulation.n_pulses", "n_pulses"
    check_budget(key, steps=n, batch=batch, substeps=s.substeps, trace_steps=n if trace else 0,
                 trace_fields=7, what=what)
    out = {"n_pulses": n, "settle_pulses": settle, "substeps": s.substeps,
           "min_speed_fraction": s.min_speed_fraction,
           # over-speed (Status.OVERSPEED) above this multiple of ω_r
           "max_speed_fraction": s.max_speed_fraction, "dtype": s.dtype}
    if s.initial_speed_rad_s is not None:
        out["initial_speed_rad_s"] = s.initial_speed_rad_s
    return out


# --- windows in seconds, and the time-driven baseline's table -------------------------

def pulse_period_s(speed_rad_s: float, ppr: int = 1) -> float:
    """T_pulse = 2π / (PPR · ω) [s]: 16.2 ms at 388 rad/s and 1 PPR."""
    return 2.0 * math.pi / (int(ppr) * float(speed_rad_s))


def window_sizes(speed_rad_s: float | dict, *, print_s: float, settle_s: float, ppr: int,
                 sample_period_s: float | None = None, exact: bool = False) -> tuple[int, int]:
    """(n, settle) updates of a window of ``settle_s`` then ``print_s`` seconds: pulses of
    the event-driven loop (f_p = ω · PPR / 2π), or samples if T_s is given.

    ``speed_rad_s`` may be a ``reference`` spec table: a constant speed, or a speed profile,
    whose window is the pulses up to the angles θ_r(settle_s) and θ_r(settle_s + print_s) the
    reference covers (docs/startup.md §1), n = ⌈θ_r(settle_s + print_s)/Δθ⌉. ``exact``: round
    up exactly (``math.ceil``, as :func:`validate_simulation` always did) instead of with the
    1e-9 slack that makes 5.0/0.004 give 1250."""

    def ceil(x):  # 5.0 / 0.004 must give 1250, not 1251
        return math.ceil(x) if exact else math.ceil(x - 1e-9)

    if isinstance(speed_rad_s, dict):
        if _profile.is_profile(speed_rad_s) and sample_period_s is None:
            dtheta = 2 * math.pi / int(ppr)
            settle = ceil(_profile.angle_at(speed_rad_s, settle_s) / dtheta)
            return max(settle + 1, ceil(_profile.angle_at(speed_rad_s, settle_s + print_s) / dtheta)), settle
        speed_rad_s = _profile.final_speed(speed_rad_s) if _profile.is_profile(speed_rad_s) else \
            float(speed_rad_s["speed_rad_s"])
    if sample_period_s is None:
        rate = speed_rad_s * ppr / (2 * math.pi)
        settle = ceil(settle_s * rate)
        return settle + ceil(print_s * rate), settle
    settle = ceil(settle_s / sample_period_s)
    return settle + ceil(print_s / sample_period_s), settle


def validate_baseline(config: dict, spec: dict) -> dict:
    """Validate the ``[baseline]`` table of the time-driven observer-based PD (paper section
    4, :mod:`edcjax.observer`); return it normalised.

    Gains not given are designed by pole placement at the given sample period
    (:func:`edcjax.observer_design.design_gains`); the observer and the PD are then checked
    to be stable on the nominal motor ``spec["motor"]`` (:meth:`Baseline.resolve
    <edcjax.schema.scenario.Baseline.resolve>`). ``delay_s`` (or ``delay_fraction`` of T_s,
    then also ``delay_s``), ``voltage_limit_V``, ``feedforward_gain_V_s_per_rad``,
    ``realisation`` and ``pwm_substeps`` are in the result when given.
    """
    # Its timer wrap must exceed the LONGEST pulse interval: at a profile's lowest speed (none
    # from standstill, where the interval is unbounded; the start-up kind stamps no wrap).
    slowest = _profile.min_speed(spec["reference"])
    return validate(Baseline, config.get("baseline"), "baseline").resolve(
        spec["motor"], processor=spec.get("processor"), speed_rad_s=slowest if slowest > 0 else None)


def baseline_budget(baseline: dict, *, print_s: float, settle_s: float, batch: int,
                    substeps: float, trace: bool = True) -> None:
    """Refuse a baseline run over the limits (:func:`check_budget`).

    The number of samples is (settle_s + print_s)/T_s: the key blamed is the sample period
    when it is further below its default (4 ms) than the window is above its (7 s).
    """
    T = baseline["sample_period_s"]
    n, _ = window_sizes(1.0, print_s=print_s, settle_s=settle_s, ppr=1, sample_period_s=T)
    if 0.004 / T > (settle_s + print_s) / 7.0:
        key = "baseline.sample_period_s"
    else:
        key = "simulation.settle_s" if settle_s > print_s else "simulation.print_s"
    check_budget(key, steps=n, batch=batch, substeps=substeps, trace_steps=n if trace else 0,
                 trace_fields=8, what=f"baseline samples of {T:g} s")


BASELINE_EXPERIMENT_TABLES = ("kind", "title", "seed", "motor", "encoder", "reference",
                              "controller", "disturbance", "baseline", "simulation", "processor")
"""Top-level keys of the kinds built on the time-driven baseline (``pwm``,
``encoder-errors``); each kind adds its own table."""


def validate_baseline_experiment(config: dict, kind: str, extra_top: tuple[str, ...] = ()) -> dict:
    """The shared part of the kinds built on the time-driven baseline (``pwm``,
    ``encoder-errors``): the top level (:data:`BASELINE_EXPERIMENT_TABLES` and
    ``extra_top``), the scenario tables, ``[baseline]`` and a ``[simulation]`` window in
    seconds.

    Returns ``{"kind", "title", "spec", "baseline", "simulation", "inductance_H"}``:
    ``spec`` without the inductance (``motor.inductance_H`` is returned on its own, ``None``
    if not given: these kinds decide where the inductance is modelled), ``simulation`` with
    ``settle_s`` (default 1), ``print_s`` (default 2), ``min_speed_fraction`` and
    ``max_speed_fraction``. The budget is checked for one baseline run; the kinds multiply
    by their own run counts.
    """
    top = validate_top_level(config, kind, BASELINE_EXPERIMENT_TABLES[3:] + tuple(extra_top),
                             scenario_tables=(), title_default=None)
    spec = validate_scenario_spec(config)
    L = spec["motor"].pop("inductance_H", None)
    baseline = validate_baseline(config, spec)
    s = validate(Simulation, config.get("simulation"), "simulation")
    s.refuse(("n_pulses", "settle_pulses", "substeps", "dtype", "initial_speed_rad_s"),
             "simulation", "this kind's window is settle_s and print_s, its sub-steps baseline.substeps")
    sim = {"settle_s": 1.0 if s.settle_s is None else s.settle_s,
           "print_s": 2.0 if s.print_s is None else s.print_s,
           "min_speed_fraction": s.min_speed_fraction, "max_speed_fraction": s.max_speed_fraction}
    baseline_budget(baseline, print_s=sim["print_s"], settle_s=sim["settle_s"], batch=1,
                    substeps=baseline["substeps"])
    return {"kind": kind, "title": top["title"], "spec": spec, "baseline": baseline,
            "simulation": sim, "inductance_H": L}
