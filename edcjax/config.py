"""TOML experiment configs: loading and validation with one-line errors.

Every error is a :class:`ConfigError` that names the dotted key and what is wrong, e.g.
``motor.inertia_kgm2: must be > 0, got -1.0``. The CLI prints it on one line and exits
with status 2, before anything is compiled.

Validation is written with a few small helpers (:func:`get_float`, :func:`get_int`, …)
that every experiment kind uses on its own tables; each helper records the keys it has
read so that :meth:`Checker.reject_unknown` can refuse typos.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = [
    "BASELINE_EXPERIMENT_TABLES",
    "EDGE_SHAPES",
    "FREQ_UNITS",
    "MIN_SAMPLE_PERIOD_S",
    "ConfigError",
    "Checker",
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
    "validate_baseline",
    "validate_baseline_experiment",
    "validate_scenario_spec",
    "validate_simulation",
    "window_sizes",
]


EDGE_SHAPES = ("quintic", "cosine", "linear")
"""Sheet-edge ramp shapes (:func:`edcjax.disturbances.edge_ramp`); here so that validation
needs no JAX."""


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
    ``montecarlo.spectrum.component`` entries (:mod:`edcjax.measured`). A config then runs
    from any working directory; ``--set`` values, applied later, stay relative to it.
    Values of the wrong type are left for validation to report."""
    base = Path(base_dir)

    def fix(table, key):
        if isinstance(table, dict) and isinstance(table.get(key), str) and table[key]:
            table[key] = str(base / Path(table[key]).expanduser())

    fix(config.get("disturbance"), "measured_csv")
    mc = config.get("montecarlo")
    spectrum = mc.get("spectrum") if isinstance(mc, dict) else None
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


class Checker:
    """Reads values from one table, checking type and range, and remembers the keys."""

    def __init__(self, table: Any, prefix: str):
        if table is None:
            table = {}
        if not isinstance(table, dict):
            raise ConfigError(prefix, f"must be a table, got {type(table).__name__}")
        self.table = table
        self.prefix = prefix
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def has(self, name: str) -> bool:
        return name in self.table

    def raw(self, name: str, default: Any = None) -> Any:
        self.seen.add(name)
        return self.table.get(name, default)

    def float(
        self,
        name: str,
        default: float | None = None,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
        required: bool = False,
    ) -> float | None:
        self.seen.add(name)
        if name not in self.table:
            if required:
                raise ConfigError(self.key(name), "is required")
            return default
        value = self.table[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(self.key(name), f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(self.key(name), f"must be finite, got {value}")
        _check_range(self.key(name), value, gt, ge, lt, le)
        return value

    def int(
        self,
        name: str,
        default: int | None = None,
        *,
        ge: int | None = None,
        le: int | None = None,
        required: bool = False,
    ) -> int | None:
        self.seen.add(name)
        if name not in self.table:
            if required:
                raise ConfigError(self.key(name), "is required")
            return default
        value = self.table[name]
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(name), f"must be an integer, got {value!r}")
        _check_range(self.key(name), value, None, ge, None, le)
        return value

    def bool(self, name: str, default: bool) -> bool:
        self.seen.add(name)
        value = self.table.get(name, default)
        if not isinstance(value, bool):
            raise ConfigError(self.key(name), f"must be true or false, got {value!r}")
        return value

    def str(self, name: str, default: str | None = None, *, choices: Iterable[str] | None = None,
            required: bool = False) -> str | None:
        self.seen.add(name)
        if name not in self.table:
            if required:
                raise ConfigError(self.key(name), "is required")
            return default
        value = self.table[name]
        if not isinstance(value, str):
            raise ConfigError(self.key(name), f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(self.key(name), f"must be one of {sorted(choices)}, got {value!r}")
        return value

    def floats(self, name: str, *, required: bool = False, nonempty: bool = True) -> list[float] | None:
        self.seen.add(name)
        if name not in self.table:
            if required:
                raise ConfigError(self.key(name), "is required")
            return None
        value = self.table[name]
        if not isinstance(value, list) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in value
        ):
            raise ConfigError(self.key(name), f"must be a list of numbers, got {value!r}")
        if nonempty and not value:
            raise ConfigError(self.key(name), "must not be empty")
        if any(not math.isfinite(v) for v in value):
            raise ConfigError(self.key(name), "must contain finite numbers only")
        return [float(v) for v in value]

    def tables(self, name: str) -> list[dict]:
        self.seen.add(name)
        value = self.table.get(name, [])
        if isinstance(value, dict):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise ConfigError(self.key(name), "must be an array of tables ([[...]])")
        return value

    def reject_unknown(self, allowed_extra: Iterable[str] = ()) -> None:
        valid = self.seen | set(allowed_extra)
        unknown = set(self.table) - valid
        if unknown:
            name = sorted(unknown)[0]
            raise ConfigError(self.key(name), "unknown key" + _suggest(name, valid, self.prefix))


def _check_range(key, value, gt, ge, lt, le):
    if gt is not None and not value > gt:
        raise ConfigError(key, f"must be > {gt}, got {value}")
    if ge is not None and not value >= ge:
        raise ConfigError(key, f"must be >= {ge}, got {value}")
    if lt is not None and not value < lt:
        raise ConfigError(key, f"must be < {lt}, got {value}")
    if le is not None and not value <= le:
        raise ConfigError(key, f"must be <= {le}, got {value}")


def check_top_level(config: dict, allowed) -> str:
    """Reject unknown top-level keys of a config; return its (validated) ``title``."""
    top = Checker(config, "")
    for key in allowed:
        top.raw(key)
    top.reject_unknown()
    if "seed" in allowed:
        top.int("seed", None, ge=0, le=2**32 - 1)
    return top.str("title", "") or ""


# --- resource bounds, checked before anything is compiled -----------------------------

MAX_SPEED_RAD_S = 1.0e5
"""Largest reference speed accepted [rad/s] (about 955,000 rpm: beyond any printer motor)."""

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
    c = Checker(config.pop("limits", None), "limits")
    out = {
        "max_steps": c.float("max_steps", DEFAULT_LIMITS["max_steps"], gt=0),
        "max_trace_GiB": c.float("max_trace_GiB", DEFAULT_LIMITS["max_trace_GiB"], gt=0),
    }
    c.reject_unknown()
    return out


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

SCENARIO_TABLES = ("motor", "encoder", "reference", "controller", "disturbance")


def validate_scenario_spec(config: dict) -> dict:
    """Validate the scenario tables and return a normalised spec dict (defaults filled).

    The returned dict is what :func:`edcjax.builder.scenario_from_spec` and
    :func:`edcjax.reference.simulate_reference` both accept.
    """
    spec: dict[str, Any] = {}
    m = Checker(config.get("motor"), "motor")
    spec["motor"] = {
        "inertia_kgm2": m.float("inertia_kgm2", 1.83e-4, gt=0),
        "torque_constant_Nm_per_A": m.float("torque_constant_Nm_per_A", 0.028, gt=0),
        "resistance_ohm": m.float("resistance_ohm", 1.0, gt=0),
        "damping_Nms_per_rad": m.float("damping_Nms_per_rad", 3.0e-5, ge=0),
    }
    m.reject_unknown()

    e = Checker(config.get("encoder"), "encoder")
    spec["encoder"] = {"ppr": e.int("ppr", 1, ge=1, le=100_000)}
    e.reject_unknown()

    r = Checker(config.get("reference"), "reference")
    speed = r.float("speed_rad_s", required=True, gt=0, le=MAX_SPEED_RAD_S)
    spec["reference"] = {"speed_rad_s": speed}
    r.reject_unknown()

    c = Checker(config.get("controller"), "controller")
    kind = c.str("type", "Hc2", choices=("Hc1", "Hc2", "tf"))
    ctrl: dict[str, Any] = {
        "type": kind,
        "error_time_unit_s": c.float("error_time_unit_s", 1e-3, gt=0),
        "schedule_speed_unit_rad_s": c.float("schedule_speed_unit_rad_s", 1000.0, gt=0),
        "sign": c.float("sign", -1.0),
    }
    if ctrl["sign"] not in (-1.0, 1.0):
        raise ConfigError("controller.sign", f"must be -1 or +1, got {ctrl['sign']}")
    if kind == "tf":
        num = c.floats("num", required=True)
        den = c.floats("den", required=True)
        if all(v == 0 for v in den):
            raise ConfigError("controller.den", "must have a non-zero coefficient")
        while len(num) > 1 and num[0] == 0:
            num = num[1:]
        while den and den[0] == 0:
            den = den[1:]
        if len(num) > len(den):
            raise ConfigError(
                "controller.num",
                f"improper (non-causal) controller: deg num = {len(num) - 1} > deg den = {len(den) - 1}",
            )
        ctrl.update(num=num, den=den)
    else:
        ctrl["kp"] = c.float("kp", 1.0)
        ctrl["kd"] = c.float("kd", 12.0)
    ctrl["delay_s"] = c.float("delay_s", 0.0, ge=0)
    period_s = 2 * math.pi / (spec["encoder"]["ppr"] * speed)
    if ctrl["delay_s"] >= period_s:
        raise ConfigError(
            "controller.delay_s",
            f"must be shorter than the pulse period 2π/(ppr·speed) = {period_s:.6g} s, "
            f"got {ctrl['delay_s']}",
        )
    ctrl["realisation"] = c.str("realisation", "direct", choices=("direct", "state_space"))
    kff = c.float("feedforward_gain_V_s_per_rad", None, ge=0)
    if kff is not None:
        ctrl["feedforward_gain_V_s_per_rad"] = kff
    c.reject_unknown()
    spec["controller"] = ctrl

    d = Checker(config.get("disturbance"), "disturbance")
    dist: dict[str, Any] = {"load_Nm": d.float("load_Nm", 0.0), "sine": [], "sheets": []}
    for i, s in enumerate(d.tables("sine")):
        sc = Checker(s, f"disturbance.sine[{i}]")
        entry = {"amplitude_Nm": sc.float("amplitude_Nm", required=True)}
        has_rad, has_cyc = sc.has("freq_rad_per_rad"), sc.has("freq_cycles_per_rad")
        if has_rad == has_cyc:
            raise ConfigError(
                sc.key("freq_rad_per_rad"),
                "give exactly one of freq_rad_per_rad or freq_cycles_per_rad",
            )
        if has_rad:
            entry["freq_rad_per_rad"] = sc.float("freq_rad_per_rad", ge=0)
        else:
            entry["freq_cycles_per_rad"] = sc.float("freq_cycles_per_rad", ge=0)
        entry["phase_rad"] = sc.float("phase_rad", 0.0)
        sc.reject_unknown()
        dist["sine"].append(entry)
    for i, s in enumerate(d.tables("sheets")):
        sc = Checker(s, f"disturbance.sheets[{i}]")
        entry = {
            "pages_per_min": sc.float("pages_per_min", required=True, gt=0),
            "torque_Nm": sc.float("torque_Nm", required=True),
            "nip_length_rad": sc.float("nip_length_rad", required=True, gt=0),
            "entry_width_rad": sc.float("entry_width_rad", 2 * math.pi, gt=0),
            "exit_width_rad": sc.float("exit_width_rad", 2 * math.pi, gt=0),
            "first_sheet_rad": sc.float("first_sheet_rad", 0.0, ge=0),
            "edge_shape": sc.str("edge_shape", "quintic", choices=EDGE_SHAPES),
        }
        pitch = speed * 60.0 / entry["pages_per_min"]
        # Edge ramps are centred on the edges (edcjax.disturbances.sheet_profile): the entry
        # ramp must end before the exit ramp starts, and a sheet must have left the nip
        # before the next one's entry ramp starts.
        half = 0.5 * (entry["entry_width_rad"] + entry["exit_width_rad"])
        if half > entry["nip_length_rad"]:
            raise ConfigError(
                sc.key("entry_width_rad"),
                f"(entry_width_rad + exit_width_rad)/2 = {half:.4g} exceeds nip_length_rad = "
                f"{entry['nip_length_rad']:.4g} (the centred entry ramp must end before the exit "
                f"ramp starts)",
            )
        if entry["nip_length_rad"] + half >= pitch:
            raise ConfigError(
                sc.key("nip_length_rad"),
                f"nip_length_rad + (entry_width_rad + exit_width_rad)/2 = "
                f"{entry['nip_length_rad'] + half:.4g} is not below the sheet pitch {pitch:.4g} rad "
                f"(= speed_rad_s · 60 / pages_per_min; a sheet must have left before the next one "
                f"enters)",
            )
        sc.reject_unknown()
        dist["sheets"].append(entry)
    if d.has("measured_csv"):  # a logged torque: fitted load + sinusoids (edcjax.measured)
        from .measured import disturbance_entries_from_config

        disturbance_entries_from_config(d, dist)
    elif stray := sorted(k for k in d.table if str(k).startswith("measured_")):
        raise ConfigError(d.key(stray[0]), "needs disturbance.measured_csv (the CSV it describes)")
    d.reject_unknown()
    spec["disturbance"] = dist
    return spec


def validate_simulation(config: dict, spec: dict, *, batch: int = 1, trace: bool = True) -> dict:
    """Validate the ``[simulation]`` table of the spatial simulator; return it normalised.

    ``batch`` scenarios of this length will be simulated (``trace``: with a per-pulse
    trace); the run is refused if that is over the limits (:func:`check_budget`).
    """
    s = Checker(config.get("simulation"), "simulation")
    ppr = spec["encoder"]["ppr"]
    speed = spec["reference"]["speed_rad_s"]
    pulses_per_s = speed * ppr / (2 * math.pi)
    if s.has("print_s") or s.has("settle_s"):
        if s.has("n_pulses") or s.has("settle_pulses"):
            raise ConfigError(
                "simulation.print_s", "give either print_s/settle_s or n_pulses/settle_pulses, not both"
            )
        print_s = s.float("print_s", required=True, gt=0)
        settle_s = s.float("settle_s", 0.0, ge=0)
        settle = int(math.ceil(settle_s * pulses_per_s))
        n = settle + int(math.ceil(print_s * pulses_per_s))
    else:
        n = s.int("n_pulses", required=True, ge=1, le=100_000_000)
        settle = s.int("settle_pulses", 0, ge=0)
        if settle >= n:
            raise ConfigError("simulation.settle_pulses", f"must be < n_pulses = {n}, got {settle}")
    substeps = s.int("substeps", 4, ge=1, le=1024)
    if s.has("print_s"):
        # The window came from seconds: blame the longer of the two.
        key = "simulation.settle_s" if s.table.get("settle_s", 0.0) > s.table["print_s"] else "simulation.print_s"
        what = f"settle_s + print_s at {pulses_per_s:.4g} pulses/s"
    else:
        key, what = "simulation.n_pulses", "n_pulses"
    check_budget(key, steps=n, batch=batch, substeps=substeps, trace_steps=n if trace else 0,
                 trace_fields=7, what=what)
    out = {
        "n_pulses": n,
        "settle_pulses": settle,
        "substeps": substeps,
        "min_speed_fraction": s.float("min_speed_fraction", 0.1, gt=0, lt=1),
        # over-speed (Status.OVERSPEED) above this multiple of ω_r
        "max_speed_fraction": s.float("max_speed_fraction", 3.0, gt=1, le=1e6),
        "dtype": s.str("dtype", "float64", choices=("float64", "float32")),
    }
    w0 = s.float("initial_speed_rad_s", None, gt=0)
    if w0 is not None:
        out["initial_speed_rad_s"] = w0
    s.reject_unknown()
    return out


# --- windows in seconds, and the time-driven baseline's table -------------------------

MIN_SAMPLE_PERIOD_S = 1.0e-5
"""Shortest baseline sample period accepted [s]: 100 kHz, faster than the PWM period of
any drive modelled here (the paper's baseline samples at 250 Hz). Below it the discretised
observer and PD lose their meaning (and, at 1 ns, their numerical stability)."""


def pulse_period_s(speed_rad_s: float, ppr: int = 1) -> float:
    """T_pulse = 2π / (PPR · ω) [s]: 16.2 ms at 388 rad/s and 1 PPR."""
    return 2.0 * math.pi / (int(ppr) * float(speed_rad_s))


def window_sizes(speed_rad_s: float, *, print_s: float, settle_s: float, ppr: int,
                 sample_period_s: float | None = None) -> tuple[int, int]:
    """(n, settle) updates of a window of ``settle_s`` then ``print_s`` seconds: pulses of
    the event-driven loop (f_p = ω · PPR / 2π), or samples if T_s is given."""

    def ceil(x):  # 5.0 / 0.004 must give 1250, not 1251
        return math.ceil(x - 1e-9)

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
    to be stable on the nominal motor ``spec["motor"]``.
    """
    from .observer_design import (DEFAULT_CONTROLLER_POLES, DEFAULT_OBSERVER_POLES, design_gains,
                                  spectral_radii)

    b = Checker(config.get("baseline"), "baseline")
    # 10 µs (100 kHz) to 1 s: beyond either end the pole placement and the simulation
    # budget stop making sense, and the message should say so rather than blame a gain.
    T = b.float("sample_period_s", 0.004, gt=0, le=1.0)
    if T < MIN_SAMPLE_PERIOD_S:
        raise ConfigError(b.key("sample_period_s"),
                          f"must be >= {MIN_SAMPLE_PERIOD_S:g} s (100 kHz; a controller sampled "
                          f"faster is not this baseline), got {T:g}")
    out = {
        "ppr": b.int("ppr", 12, ge=1, le=100_000),
        "sample_period_s": T,
        "substeps": b.int("substeps", 8, ge=1, le=1024),
        "timer_resolution_s": b.float("timer_resolution_s", 0.0, ge=0, lt=T),
    }
    designed = design_gains(
        spec["motor"], T,
        controller_natural_freq_rad_s=DEFAULT_CONTROLLER_POLES["natural_freq_rad_s"],
        controller_damping_ratio=DEFAULT_CONTROLLER_POLES["damping_ratio"],
        observer_natural_freq_rad_s=DEFAULT_OBSERVER_POLES["natural_freq_rad_s"],
        observer_damping_ratio=DEFAULT_OBSERVER_POLES["damping_ratio"])
    for name, default in designed.items():
        out[name] = b.float(name, float(default))
    b.reject_unknown()
    rho_o, rho_c = spectral_radii(out, spec["motor"], T)
    if not rho_o < 1.0:
        l1 = out["observer_position_gain"]
        key = "observer_velocity_gain_per_s" if 0.0 < l1 < 2.0 else "observer_position_gain"
        raise ConfigError(
            b.key(key),
            f"observer unstable at sample_period_s = {T:g}: spectral radius of (I − L C) Φ is "
            f"{rho_o:.4g} ≥ 1 (observer_position_gain = {l1:g}, observer_velocity_gain_per_s = "
            f"{out['observer_velocity_gain_per_s']:g}; roughly 0 < ℓ_θ < 2 and "
            f"0 < ℓ_ω T_s < 4 − 2 ℓ_θ)",
        )
    if not rho_c < 1.0:
        raise ConfigError(
            b.key("kd_V_s_per_rad" if out["kp_V_per_rad"] > 0 else "kp_V_per_rad"),
            f"the PD does not stabilise the nominal motor at sample_period_s = {T:g}: spectral "
            f"radius of Φ − Γ K is {rho_c:.4g} ≥ 1 (kp_V_per_rad = {out['kp_V_per_rad']:g}, "
            f"kd_V_s_per_rad = {out['kd_V_s_per_rad']:g})",
        )
    return out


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
                              "controller", "disturbance", "baseline", "simulation")
"""Top-level keys of the kinds built on the time-driven baseline (``pwm``,
``encoder-errors``); each kind adds its own table."""


def validate_baseline_experiment(config: dict, kind: str, extra_top: tuple[str, ...] = ()) -> dict:
    """The shared part of the kinds built on the time-driven baseline (``pwm``,
    ``encoder-errors``): the top level (:data:`BASELINE_EXPERIMENT_TABLES` and
    ``extra_top``), the scenario tables (``motor.inductance_H`` allowed), ``[baseline]``
    and a ``[simulation]`` window in seconds.

    Returns ``{"kind", "title", "spec", "baseline", "simulation", "inductance_H"}``:
    ``spec`` without the inductance (``None`` if not given), ``simulation`` with
    ``settle_s``, ``print_s``, ``min_speed_fraction`` and ``max_speed_fraction``. The budget
    is checked for one baseline run; the kinds multiply by their own run counts.
    """
    import copy

    top = Checker(config, "")
    top.str("kind", required=True, choices=(kind,))
    for key in BASELINE_EXPERIMENT_TABLES[1:] + tuple(extra_top):
        top.raw(key)
    top.reject_unknown()
    title = top.str("title", None)
    top.int("seed", None, ge=0, le=2**32 - 1)
    cfg = copy.deepcopy(config)
    motor = cfg.get("motor")
    L = None
    if isinstance(motor, dict) and "inductance_H" in motor:
        v = motor.pop("inductance_H")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError("motor.inductance_H", f"must be a number, got {v!r}")
        if not v > 0:
            raise ConfigError("motor.inductance_H", f"must be > 0, got {v}")
        L = float(v)
    spec = validate_scenario_spec(cfg)
    baseline = validate_baseline(cfg, spec)
    s = Checker(cfg.get("simulation"), "simulation")
    sim = {
        "settle_s": s.float("settle_s", 1.0, ge=0),
        "print_s": s.float("print_s", 2.0, gt=0),
        "min_speed_fraction": s.float("min_speed_fraction", 0.1, gt=0, lt=1),
        "max_speed_fraction": s.float("max_speed_fraction", 3.0, gt=1, le=1e6),
    }
    s.reject_unknown()
    baseline_budget(baseline, print_s=sim["print_s"], settle_s=sim["settle_s"], batch=1,
                    substeps=baseline["substeps"])
    return {"kind": kind, "title": title, "spec": spec, "baseline": baseline,
            "simulation": sim, "inductance_H": L}
