"""The scenario space of a config: its random leaves, structural axes, nominal spec and ``[montecarlo]``.

A space config is the shared scenario tables at the top level of the TOML (``[motor]``,
``[encoder]``, ``[reference]``, ``[controller]``, ``[baseline]``, ``[disturbance]``,
``[simulation]``) plus the sweep's own ``[montecarlo]`` table. Any numeric leaf of the
scenario tables may be a random variable (:mod:`edcjax.schema.variables`); the structural
leaves (:data:`STRUCTURAL`) may be lists, each value a grid axis and its own compiled
group. :func:`derive` walks the tables, pulls every random variable and every list out,
replaces them by their nominals and validates that *nominal config* with the shared
schema (:func:`edcjax.config.validate_scenario_spec`, ``validate_simulation``,
``validate_baseline``), once per group; then each random leaf is checked at both ends of
its support by validating the nominal config with that one leaf moved there, so that no
draw can leave the field's bounds (``motor.inertia_kgm2: the distribution reaches -1e-05,
must be > 0``).

Why a module of its own: it is pure Python, pydantic and numpy, no JAX, so the CLI
validates a config (and answers a bad one in well under a second) before anything heavy
is imported or compiled (tests/test_config_errors.py runs the CLI under an import hook
that refuses JAX). Every public name here is also ``edcjax.montecarlo.<name>``.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import re
from dataclasses import dataclass

from ..config import ConfigError, parse_key_path
from ..schema.base import Table, option, quantity, validate
from ..schema.profile import is_profile
from ..schema.scenario import STRUCTURAL_LEAVES
from ..schema.variables import (
    SLOT_ERROR_TRUNCATE_SIGMA, SPECTRUM_SHAPES, SlotErrors, frequency_grid, is_random, parse_rv,
    psd_Nm2_per_rad_per_rad, spectrum_amplitudes_Nm, validate_spectrum,
)

__all__ = [
    "CONTROLLERS", "FAST_LIMITS", "LANE_PAD", "MAX_SCENARIOS", "MAX_SPEED_RAD_S", "MOTOR_KEYS", "PROFILE_LEAVES",
    "MonteCarloTable", "QUANTILE_SENTINEL", "SCENARIO_TABLES", "SLOT_ERROR_TRUNCATE_SIGMA",
    "SPECTRUM_SHAPES", "SPEC_DEVIATION_RAD", "STRUCTURAL", "Group", "SpaceDerivation", "Variable",
    "derive", "frequency_grid", "psd_Nm2_per_rad_per_rad", "spectrum_amplitudes_Nm",
    "validate_space", "windows",
]

CONTROLLERS = ("Hc2", "Hc1", "baseline")
"""Controller names: the event-driven H_c2 (eq. 9) and H_c1 (eq. 8) (the ``[controller]``
table with its type set to that name), and the observer-based time-driven baseline
(the ``[baseline]`` table; :mod:`edcjax.observer`, :mod:`edcjax.timedriven`)."""

MAX_SCENARIOS = 2**32
"""Scenario ids are uint32 (the data type of ``jax.random.fold_in``)."""

LANE_PAD = 16
"""Chunks are padded to a multiple of ``LANE_PAD`` scenarios per device (see sampling)."""

QUANTILE_SENTINEL = math.nan
"""Deviation quantiles (and means) of a group without any valid scenario: null."""

MAX_SPEED_RAD_S = 1.0e5
SPEC_DEVIATION_RAD = 0.25  # paper, section 2
FAST_LIMITS = {"n_scenarios": 48, "chunk_size": 16, "worst_k": 2, "settle_s": 0.5, "print_s": 0.8}
"""``fast`` (CI) caps: scenarios, chunk size, worst-k traces, window lengths [s]."""

MOTOR_KEYS = ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad")
"""The motor parameters of eq. (1) (``motor.<key>``)."""

SCENARIO_TABLES = ("motor", "encoder", "reference", "controller", "baseline", "disturbance",
                   "simulation", "processor")
"""The shared scenario tables a space reads (the top level of the TOML)."""

STRUCTURAL = ("encoder.ppr", "baseline.ppr", "simulation.substeps", "baseline.substeps",
              "disturbance.spectrum.n_sines")
"""Leaves that are compiled into the program: a list of values makes a grid axis, each
value its own compiled group. (``controller.type`` is chosen by ``montecarlo.controllers``.)"""

READS = {"edc": ("encoder.ppr", "simulation.substeps", "disturbance.spectrum.n_sines"),
         "baseline": ("baseline.ppr", "baseline.substeps", "disturbance.spectrum.n_sines")}
"""The structural axes each loop reads: a controller gets only these groups."""

STATIC_LEAVES = ("controller.error_time_unit_s", "controller.schedule_speed_unit_rad_s",
                 "controller.sign", "baseline.sample_period_s", "simulation.min_speed_fraction",
                 "simulation.max_speed_fraction")
"""Numeric leaves the builder compiles into the program (static fields): never drawn."""

STATIC_TIMING_LEAVES = ("controller.timing.priority", "baseline.timing.priority", "controller.timing.seed",
                        "baseline.timing.seed", "encoder.fault_seed", "baseline.fault_seed",
                        "encoder.timer_bits", "baseline.timer_bits")
"""Integer keys of the timing model that are not drawn: the priority orders the release table
(static), the seeds are drawn per scenario from its key anyway (:data:`PER_SCENARIO_SEEDS`),
the timer width is a power of two."""

DRAWABLE_PROCESSOR_LEAF = re.compile(r"^processor\.tasks\[\d+\]\.execution_time_s$")
"""The only drawn keys of ``[processor]``: a task's execution time (a leaf of the
``Interference``). Its periods, offsets and priorities make the static release table, and its
cycle costs are turned into ``execution_time_s = "cpuload"`` before anything is drawn."""

PER_SCENARIO_SEEDS = ("controller.timing.seed", "baseline.timing.seed", "encoder.fault_seed",
                      "baseline.fault_seed")
"""Seeds of the per-update (execution times) and per-pulse (faults) draws. In a sweep each
scenario gets its own, drawn from its key on the stream of that name with the config's seed
folded in (:func:`edcjax.montecarlo.sampling._draw_one`): scenarios differ, and each is
reproducible by id."""

PROFILE_LEAVES = ("reference.speeds_rad_s", "reference.hold_s", "reference.ramp_start_rad", "reference.ramp_s",
                  "reference.ramp_rad")
"""The lists of a speed profile (docs/startup.md §1, §5): each entry is a leaf of the
``SpeedProfile`` (``reference.speeds_rad_s[1]``, ``reference.ramp_s[0]`` may be drawn)."""

ELEMENT_LEAVES = ("encoder.pulse_check_window", "baseline.pulse_check_window",
                  "controller.timing.execution_values_s", "baseline.timing.execution_values_s",
                  "controller.timing.execution_weights", "baseline.timing.execution_weights", *PROFILE_LEAVES)
"""Lists of numbers whose entries are leaves (``encoder.pulse_check_window[0]`` may be a random
variable, each entry drawn on its own stream)."""

GENERATORS = ("encoder.slot_errors", "baseline.slot_errors", "disturbance.spectrum")

# Keys of [montecarlo] that do not change a single per-scenario row: excluded from the
# sweep hash, so a sweep can be resumed with another progress setting or re-aggregated.
_NOT_HASHED = ("resume", "rerun_id", "worst_k", "progress", "spec_deviation_rad",
               "speed_bin_edges_rad_s", "n_speed_bins")

# Defaults of the sweep's window (the shared [simulation] table requires print_s).
_SIM_DEFAULTS = {"settle_s": 2.0, "print_s": 5.0}
_DEFAULT_SPEED = {"distribution": "uniform", "min": 200.0, "max": 500.0}


class MonteCarloTable(Table):
    """``[montecarlo]``: the sweep's own keys (the scenario tables are at the top level)."""

    n_scenarios: int = quantity(unit="1", ge=1, description="scenario ids 0 … n−1 (uint32)")
    seed: int = quantity(0, unit="1", ge=0, le=2**32 - 1, description="base key jax.random.key(seed)")
    chunk_size: int = quantity(1024, unit="1", ge=1, le=1_000_000,
                               description="scenarios per chunk (padded to LANE_PAD; capped at n)")
    worst_k: int = quantity(5, unit="1", ge=0, le=1000,
                            description="full traces of the k worst valid scenarios per controller")
    controllers: list[str] = option(default_factory=lambda: ["Hc2", "Hc1", "baseline"],
                                    description="controllers run on every scenario (paired)")
    spec_deviation_rad: float = quantity(SPEC_DEVIATION_RAD, unit="rad", gt=0,
                                         description="pass/fail threshold (paper, section 2)")
    speed_bin_edges_rad_s: list[float] | None = option(None, description="aggregation speed bins")
    n_speed_bins: int = quantity(6, unit="1", ge=1, le=1000, description="bins over the speed support")
    resume: bool = option(False, description="continue from DIR/chunks (also EDCJAX_RESUME=1)")
    rerun_id: int | None = quantity(None, unit="1", ge=0, description="re-run only this id, traced")
    progress: bool = option(True, description="progress bar on stderr")
    inject_stall_ids: list[int] = option(default_factory=list, description="test hook: stalled ids")
    inject_stall_load_Nm: float = quantity(100.0, unit="N·m", description="the stalling load")
    window_speed_rad_s: float | None = quantity(
        None, unit="rad/s", gt=0, description="speed of the event-driven window (default: highest)")

    def check(self, prefix: str) -> None:
        n = self.n_scenarios
        if n > MAX_SCENARIOS:
            raise ConfigError(f"{prefix}.n_scenarios", f"{n} scenarios exceed the uint32 scenario "
                                                       f"ids (at most 2**32 = {MAX_SCENARIOS})")
        if self.rerun_id is not None and self.rerun_id >= n:
            raise ConfigError(f"{prefix}.rerun_id", f"must be < n_scenarios = {n}, got {self.rerun_id}")
        c = self.controllers
        if not c or any(x not in CONTROLLERS for x in c):
            raise ConfigError(f"{prefix}.controllers",
                              f"must be a non-empty list drawn from {list(CONTROLLERS)}, got {c!r}")
        if len(set(c)) != len(c):
            raise ConfigError(f"{prefix}.controllers", f"lists a controller twice: {c!r}")
        bad = [v for v in self.inject_stall_ids if not 0 <= v < n]
        if bad:
            raise ConfigError(f"{prefix}.inject_stall_ids", f"ids must be in [0, n_scenarios = {n}), "
                                                            f"got {bad[0]}")
        e = self.speed_bin_edges_rad_s
        if e is not None and (len(e) < 2 or any(b <= a for a, b in itertools.pairwise(e))):
            raise ConfigError(f"{prefix}.speed_bin_edges_rad_s",
                              "must hold at least 2 strictly increasing speeds")
        if self.window_speed_rad_s is not None and self.window_speed_rad_s > MAX_SPEED_RAD_S:
            raise ConfigError(f"{prefix}.window_speed_rad_s",
                              f"{self.window_speed_rad_s:g} rad/s, above {MAX_SPEED_RAD_S:g} rad/s")


@dataclass(frozen=True)
class Variable:
    """A random leaf of the space.

    Attributes:
        path: its dotted path in the scenario tables (``disturbance.sheets[0].torque_Nm``).
        rv: the normalised random variable (``distribution``, its parameters, ``nominal``,
            ``support``); for a structural axis ``{"distribution": "axis", "values": [...]}``.
        support: (lo, hi), or None (generators, axes).
        structural: a list of values making groups.
        column: its column in the per-scenario table (the dotted path).
        stream: the name whose crc32 tags its draws (0.1/0.2 names kept, :func:`stream_name`).
    """

    path: str
    rv: dict
    support: tuple[float, float] | None
    structural: bool
    column: str
    stream: str


@dataclass(frozen=True)
class Group:
    """One value of every structural axis: its own compiled program."""

    index: int
    values: dict


_LEGACY_STREAMS = {
    "reference.speed_rad_s": "speed_rad_s",
    "disturbance.load_Nm": "load_Nm",
    "disturbance.sheets[0].torque_Nm": "sheets.torque_Nm",
    "disturbance.sheets[0].first_sheet_rad": "sheets.first_sheet_rad",
    "disturbance.spectrum.level_scale": "spectrum.level_scale",
    "disturbance.spectrum.phase_rad": "spectrum.phase_rad",
    "encoder.slot_errors": "encoder.edc",
    "baseline.slot_errors": "encoder.baseline",
}


def stream_name(path: str) -> str:
    """The name whose crc32 tags the draws of ``path``: the 0.1/0.2 name for the leaves that
    had one (so today's sweeps reproduce their draws), else the dotted path itself
    (``motor.X`` is both)."""
    return _LEGACY_STREAMS.get(path, path)


# ====================================================================== the derivation
@dataclass
class SpaceDerivation:
    """Everything that follows from a space config (pure Python; see :func:`derive`)."""

    montecarlo: dict
    tables: dict
    variables: tuple
    groups: tuple
    specs: tuple           # validated nominal spec per group
    spectra: tuple         # normalised spectrum per group (or None)
    slot_errors: dict      # "encoder"/"baseline" → normalised SlotErrors dict
    simulation: dict       # settle_s, print_s, dtype, fractions, window_speed_rad_s


def _get(tree, path: str):
    node = tree
    for part in parse_key_path(path):
        node = node[part]
    return node


def _set(tree, path: str, value) -> None:
    parts = parse_key_path(path)
    node = tree
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value


def _has(tree, path: str) -> bool:
    try:
        _get(tree, path)
    except (KeyError, IndexError, TypeError):
        return False
    return True


def _walk(node, prefix: str, found: list, axes: list):
    """Replace RVs and structural lists in ``node`` (in place) by placeholders; record them."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in list(items):
        path = f"{prefix}[{k}]" if isinstance(k, int) else (f"{prefix}.{k}" if prefix else k)
        if path in GENERATORS:
            continue
        if is_random(v):
            found.append((path, v))
        elif path in STRUCTURAL and isinstance(v, list):
            if not v or len(set(map(repr, v))) != len(v):
                raise ConfigError(path, f"a structural list needs distinct values, got {v!r}")
            axes.append((path, list(v)))
        elif isinstance(v, dict):
            _walk(v, path, found, axes)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            _walk(v, path, found, axes)
        elif path in ELEMENT_LEAVES and isinstance(v, list):
            _walk(v, path, found, axes)


def _validate_nominal(tables: dict, *, batch: int = 1) -> dict:
    """The validated spec of a nominal config (numbers only): the shared schema
    (:func:`edcjax.config.validate_scenario_spec`, ``validate_simulation``,
    ``validate_baseline``)."""
    from ..config import validate_baseline, validate_scenario_spec, validate_simulation

    scen = {k: v for k, v in tables.items() if k not in ("baseline", "simulation")}
    spec = validate_scenario_spec(scen)
    spec["simulation"] = validate_simulation(tables, spec, batch=batch, trace=False)
    spec["baseline"] = validate_baseline(tables, spec)
    return spec


def _nominal_tables(tables: dict, found: list, axes_values: dict, rvs: dict) -> dict:
    out = copy.deepcopy(tables)
    for path, _ in found:
        _set(out, path, rvs[path].nominal if rvs[path].nominal is not None else 0.0)
    for path, value in axes_values.items():
        if _has(out, path):
            _set(out, path, value)
    return out


def _simulation(tables: dict, mc: MonteCarloTable) -> dict:
    sim = dict(tables.get("simulation") or {})
    for k, v in _SIM_DEFAULTS.items():
        sim.setdefault(k, v)
    return sim


def derive(config: dict, *, fast: bool = False) -> SpaceDerivation:
    """Validate a space config (``{"montecarlo": {...}, <scenario tables>}``; other top-level
    keys are ignored here) and derive the space: variables, groups, nominal specs."""
    raw_mc = config.get("montecarlo")
    if raw_mc is None:
        raise ConfigError("montecarlo", "is required (the sweep's table)")
    for legacy in ("motor", "tolerance", "edc", "baseline", "spectrum", "sheets", "encoder",
                   "simulation", "speed_rad_s", "load_Nm"):
        if isinstance(raw_mc, dict) and legacy in raw_mc:
            where = {"tolerance": "motor", "edc": "controller", "spectrum": "disturbance.spectrum",
                     "sheets": "disturbance.sheets", "speed_rad_s": "reference.speed_rad_s",
                     "load_Nm": "disturbance.load_Nm"}.get(legacy, legacy)
            raise ConfigError(f"montecarlo.{legacy}", f"unknown key: the scenario tables are at the "
                                                      f"top level now ([{where}])")
    mc = validate(MonteCarloTable, raw_mc, "montecarlo")
    mcd = mc.model_dump()
    mcd["inject_stall_ids"] = sorted(set(mcd["inject_stall_ids"]))
    tables = {k: copy.deepcopy(config[k]) for k in SCENARIO_TABLES if k in config}
    for k in SCENARIO_TABLES:
        if k in tables and not isinstance(tables[k], dict):
            raise ConfigError(k, f"must be a table, got {type(tables[k]).__name__}")
    if isinstance(tables.get("controller", {}).get("type"), list):
        raise ConfigError("controller.type", "the loop kinds of a sweep are montecarlo.controllers "
                                             '(e.g. ["Hc2", "Hc1", "baseline"]), each its own '
                                             "compiled program: list them there")
    if not isinstance(tables.get("reference"), dict) or tables["reference"].get("speeds_rad_s") is None:
        tables.setdefault("reference", {}).setdefault("speed_rad_s", copy.deepcopy(_DEFAULT_SPEED))
    else:
        _check_profile_space(tables, mcd)
    if isinstance(tables.get("simulation"), dict) and "window_speed_rad_s" in tables["simulation"]:
        raise ConfigError("simulation.window_speed_rad_s", "unknown key (the sweep's window speed is "
                                                           "montecarlo.window_speed_rad_s)")
    sim = _simulation(tables, mc)
    if fast:
        if mcd["rerun_id"] is None:  # a re-run keeps its id: draws do not depend on n_scenarios
            mcd["n_scenarios"] = min(mcd["n_scenarios"], FAST_LIMITS["n_scenarios"])
        mcd["chunk_size"] = min(mcd["chunk_size"], FAST_LIMITS["chunk_size"])
        mcd["worst_k"] = min(mcd["worst_k"], FAST_LIMITS["worst_k"])
        sim["settle_s"] = min(sim["settle_s"], FAST_LIMITS["settle_s"])
        sim["print_s"] = min(sim["print_s"], FAST_LIMITS["print_s"])
        mcd["inject_stall_ids"] = [i for i in mcd["inject_stall_ids"] if i < mcd["n_scenarios"]]
    tables["simulation"] = sim

    # Generators: pulled out, validated on their own.
    gens = {}
    for path in GENERATORS:
        if _has(tables, path):
            gens[path] = _get(tables, path)
            parent, name = path.rsplit(".", 1)
            del _get(tables, parent)[name]
    slot = {}
    for path in ("encoder.slot_errors", "baseline.slot_errors"):
        if path in gens:
            raw = gens[path]
            if not isinstance(raw, dict) or raw.get("distribution") != "slot_errors":
                raise ConfigError(path, 'must be {distribution = "slot_errors", rms_rad, '
                                        'eccentricity_rad, eccentricity_phase_rad}')
            m = parse_rv(raw, path)
            assert isinstance(m, SlotErrors)
            slot[path.split(".")[0]] = m.model_dump()
    spectrum_raw = gens.get("disturbance.spectrum")
    if spectrum_raw is not None and not isinstance(spectrum_raw, dict):
        raise ConfigError("disturbance.spectrum", "must be a table")

    found: list = []
    axes: list = []
    _walk(tables, "", found, axes)
    if spectrum_raw is not None:
        sp_copy = copy.deepcopy(spectrum_raw)
        n = sp_copy.get("n_sines")
        if isinstance(n, list):
            if not n or len(set(map(repr, n))) != len(n):
                raise ConfigError("disturbance.spectrum.n_sines", f"a structural list needs distinct "
                                                                  f"values, got {n!r}")
            axes.append(("disturbance.spectrum.n_sines", list(n)))
    # Random leaves: the model, checked; static leaves refused.
    rvs = {}
    for path, raw in found:
        if path in STATIC_LEAVES:
            raise ConfigError(path, "cannot be drawn: it is compiled into the program (static)")
        if path in STATIC_TIMING_LEAVES:
            raise ConfigError(path, "cannot be drawn: an integer of the timing model (the seeds are drawn per "
                                    "scenario from its key; priorities and the timer width are static)")
        if path.startswith("processor.") and not DRAWABLE_PROCESSOR_LEAF.match(path):
            raise ConfigError(path, "cannot be drawn: of [processor] only processor.tasks[i].execution_time_s is "
                                    "a scenario leaf (periods, offsets and priorities make the static release "
                                    "table; the cycle costs are resolved before the draws)")
        if path in PROFILE_LEAVES:
            raise ConfigError(path, f"draw its entries ({path}[0] = {{distribution = ...}}, …), not the whole list: "
                                    "each entry of a speed profile is a leaf of its own")
        if path in STRUCTURAL_LEAVES:
            raise ConfigError(path, "is structural (compiled into the program): it is not drawn; give a "
                                    "list of values instead, each a group of its own (e.g. ppr = [1, 2, 4])")
        if isinstance(raw, dict) and raw.get("distribution") == "slot_errors":
            raise ConfigError(path, "slot_errors is the generator of encoder.slot_errors and "
                                    "baseline.slot_errors only")
        rvs[path] = None
    # Nominal defaults for tolerances without a nominal: the schema's default of the field.
    need_default = [p for p, r in found if isinstance(r, dict) and ("pct" in r or "abs" in r)
                    and "nominal" not in r]
    defaults = {}
    if need_default:
        stripped = copy.deepcopy(tables)
        for p, r in found:
            if p in need_default:
                parent, name = p.rsplit(".", 1)
                del _get(stripped, parent)[name]
            else:
                _set(stripped, p, parse_rv(r, p).nominal)
        for p, v in axes:
            if _has(stripped, p):
                _set(stripped, p, v[0])
        try:
            spec0 = _validate_nominal(stripped)
        except ConfigError as exc:
            if exc.key in need_default:  # a required field: no default to take
                raise ConfigError(f"{exc.key}.nominal", "is required (the field has no default)") from None
            raise
        for p in need_default:
            if not _has(spec0, p):
                raise ConfigError(f"{p}.nominal", "is required (the field has no default)")
            defaults[p] = float(_get(spec0, p))
    for path, raw in found:
        rvs[path] = parse_rv(raw, path, defaults.get(path))
        lo, hi = rvs[path].support
        nominal = rvs[path].nominal
        if not lo <= nominal <= hi:
            raise ConfigError(f"{path}.nominal", f"{nominal:g} lies outside the distribution's support "
                                                 f"[{lo:g}, {hi:g}]")
    # A named stream ties leaves: the same random numbers, so the same distribution is
    # required (otherwise two "same supply" leaves would differ, perfectly correlated).
    first: dict = {}
    for path, _ in found:
        rv = rvs[path]
        if rv.stream is None:
            continue
        here = {k: v for k, v in rv.as_dict().items() if k != "stream"}
        if rv.stream in first and first[rv.stream][1] != here:
            raise ConfigError(f"{path}.stream", f"{rv.stream!r} is also the stream of {first[rv.stream][0]}, "
                                                f"with another distribution: tied leaves must draw the same "
                                                f"distribution ({first[rv.stream][1]})")
        first.setdefault(rv.stream, (path, here))

    # Groups: the product of the structural axes.
    axis_paths = [p for p, _ in axes]
    combos = list(itertools.product(*[v for _, v in axes])) or [()]
    groups, specs, spectra = [], [], []
    for g, combo in enumerate(combos):
        values = dict(zip(axis_paths, combo, strict=True))
        groups.append(Group(g, values))
        nominal = _nominal_tables(tables, found, values, rvs)
        spec = _validate_nominal(nominal)
        spectrum = None
        if spectrum_raw is not None:
            sp = copy.deepcopy(spectrum_raw)
            if "disturbance.spectrum.n_sines" in values:
                sp["n_sines"] = values["disturbance.spectrum.n_sines"]
            spectrum = validate_spectrum(sp, "disturbance.spectrum")
        specs.append(spec)
        spectra.append(spectrum)

    # Support ends against the field's bounds: the nominal config with one leaf at an end.
    variables = []
    for path, _ in found:
        rv = rvs[path]
        lo, hi = rv.support
        if not _has(specs[0], path):
            raise ConfigError(path, "cannot be drawn: it is not a numeric leaf of the scenario spec")
        for end in ((lo, hi) if lo != hi else (lo,)):
            for group in groups:
                trial = _nominal_tables(tables, found, group.values, rvs)
                _set(trial, path, end)
                try:
                    _validate_nominal(trial)
                except ConfigError as exc:
                    raise _support_error(exc, path, end) from None
        # A named stream ties leaves together (the same draws: one printer's supply for both
        # controllers); it is prefixed so that it can never collide with a leaf's own stream.
        stream = stream_name(path) if rv.stream is None else f"stream:{rv.stream}"
        variables.append(Variable(path, rv.as_dict(), (lo, hi), False, path, stream))
    if spectrum_raw is not None:
        ls = spectra[0]["level_scale"]
        if ls["distribution"] != "fixed":
            variables.append(Variable("disturbance.spectrum.level_scale", ls, tuple(ls["support"]),
                                      False, "disturbance.spectrum.level_scale",
                                      stream_name("disturbance.spectrum.level_scale")))
    for path, values in axes:
        variables.append(Variable(path, {"distribution": "axis", "values": values}, None, True,
                                  path, path))
    for which, s in slot.items():
        path = f"{which}.slot_errors"
        variables.append(Variable(path, s, None, False, path, stream_name(path)))

    # The sweep's window, speed and controllers.
    speed = next((v for v in variables if v.path == "reference.speed_rad_s"), None)
    if is_profile(specs[0]["reference"]):
        # A profile's window is its nominal angle in settle_s + print_s (windows()); this
        # speed is only the scale of the budget's blame: the highest speed it can reach.
        top_speed = _speed_support(variables, specs[0])[1]
    else:
        top_speed = speed.support[1] if speed is not None else float(specs[0]["reference"]["speed_rad_s"])
    sim_out = {"settle_s": float(sim["settle_s"]), "print_s": float(sim["print_s"]),
               "window_speed_rad_s": float(mcd["window_speed_rad_s"] or top_speed),
               "dtype": specs[0]["simulation"]["dtype"],
               "min_speed_fraction": specs[0]["simulation"]["min_speed_fraction"],
               "max_speed_fraction": specs[0]["simulation"]["max_speed_fraction"]}
    if sim_out["window_speed_rad_s"] > MAX_SPEED_RAD_S:
        raise ConfigError("montecarlo.window_speed_rad_s",
                          f"{sim_out['window_speed_rad_s']:g} rad/s, above {MAX_SPEED_RAD_S:g} rad/s")
    d = SpaceDerivation(montecarlo=mcd, tables=tables, variables=tuple(variables),
                        groups=tuple(groups), specs=tuple(specs), spectra=tuple(spectra),
                        slot_errors=slot, simulation=sim_out)
    for spec in specs:
        if len(spec["disturbance"]["sheets"]) > 1:
            raise ConfigError("disturbance.sheets", "a Monte Carlo space takes at most one sheet train")
    _check_slot_errors(d)
    _check_timing_corner(d, tables, found, rvs)
    _check_profile_corner(d, tables, found, rvs)
    _check_stiffness(d)
    _check_budgets(d, explicit_window_speed=mcd["window_speed_rad_s"] is not None)
    return d


def _support_error(exc: ConfigError, path: str, end: float) -> ConfigError:
    msg = str(exc)[len(exc.key) + 2:] if exc.key else str(exc)
    if exc.key == path:
        # "must be > 0, got -1e-05" → "the distribution reaches -1e-05, must be > 0"
        head = msg.split(", got ")[0]
        return ConfigError(path, f"the distribution reaches {end:g}, {head}")
    return ConfigError(exc.key, f"{msg} (with {path} = {end:g}, an end of its distribution)")


def _check_slot_errors(d: SpaceDerivation) -> None:
    ctrls = d.montecarlo["controllers"]
    for which, s in d.slot_errors.items():
        if which == "encoder" and not any(c != "baseline" for c in ctrls):
            continue
        if which == "baseline" and "baseline" not in ctrls:
            continue
        bound = SLOT_ERROR_TRUNCATE_SIGMA * s["rms_rad"] + s["eccentricity_rad"]
        blame = f"{which}.slot_errors." + (
            "eccentricity_rad" if s["eccentricity_rad"] > SLOT_ERROR_TRUNCATE_SIGMA * s["rms_rad"]
            else "rms_rad")
        for spec in d.specs:
            ppr = spec[which]["ppr"]
            dth = 2 * math.pi / ppr
            if bound >= 0.25 * dth:
                raise ConfigError(blame, f"errors up to {bound:g} rad (3 rms + eccentricity) are not "
                                         f"below Δθ/4 = {0.25 * dth:g} rad of the "
                                         f"{'event-driven' if which == 'encoder' else 'baseline'} encoder "
                                         f"({ppr} PPR)")
            if which == "baseline" and bound > 0:
                # The time-driven loop checks at most two pulses per sub-step (at 1.5 ω_r).
                b = spec["baseline"]
                w_max = _speed_max(d)
                if 1.5 * w_max * b["sample_period_s"] / b["substeps"] >= 2.0 * (dth - 2.0 * bound):
                    need = math.floor(1.5 * w_max * b["sample_period_s"] / (2.0 * (dth - 2.0 * bound))) + 1
                    raise ConfigError("baseline.substeps",
                                      f"{b['substeps']} is too few with slot errors: a sub-step at 1.5 × "
                                      f"{w_max:g} rad/s must cover less than two pulse distances; use "
                                      f"substeps >= {need}")


_TIMING_PREFIXES = ("controller.timing.", "baseline.timing.", "processor.tasks[")


def _check_timing_corner(d: SpaceDerivation, tables: dict, found: list, rvs: dict) -> None:
    """The utilisation and the fixed delay at the worst corner of the space: every drawn
    execution time, spread, fixed delay and task execution time at the top of its support,
    and the speed at its top (the highest update rate), together. Each is monotone in all of
    them, so the corner bounds every scenario; the support ends of one leaf at a time
    (:func:`derive`) do not."""
    paths = [p for p, _ in found if p.startswith(_TIMING_PREFIXES)]
    if not paths:
        return
    speed = [p for p, _ in found if p == "reference.speed_rad_s"]
    corner = paths + speed
    if len(corner) < 2:
        return  # one leaf alone: its ends are checked already
    _validate_corner(d, tables, found, rvs, corner, lambda p: rvs[p].support[1],
                     "at the top of their distributions, together")


def _validate_corner(d: SpaceDerivation, tables: dict, found: list, rvs: dict, corner: list,
                     end, where: str) -> None:
    """The nominal tables of every group with each leaf p of ``corner`` set to ``end(p)`` (an
    end of its support) validated together; a refusal names the key, the corner and
    ``where`` (which ends)."""
    for group in d.groups:
        trial = _nominal_tables(tables, found, group.values, rvs)
        for p in corner:
            _set(trial, p, end(p))
        try:
            _validate_nominal(trial)
        except ConfigError as exc:
            msg = str(exc)[len(exc.key) + 2:] if exc.key else str(exc)
            raise ConfigError(exc.key, f"{msg} (with {', '.join(corner)} {where})") from None


def _support(d: SpaceDerivation, path: str, spec: dict) -> tuple[float, float] | None:
    """(lo, hi) of a drawn leaf, or (v, v) of its nominal value, or None if absent."""
    v = next((v for v in d.variables if v.path == path and v.support is not None), None)
    if v is not None:
        return float(v.support[0]), float(v.support[1])
    if not _has(spec, path):
        return None
    x = _get(spec, path)
    return None if x is None else (float(x), float(x))


def _check_stiffness(d: SpaceDerivation) -> None:
    """Refuse a space whose armature inductance makes the fixed-step RK4 unstable somewhere
    in its support (the check :func:`edcjax.simulate` makes for one scenario, over the whole
    space: smallest L, largest R, lowest speed). Without it the sweep would report RK4
    blow-ups as controller failures (over-speed within a few pulses)."""
    ctrls = d.montecarlo["controllers"]
    for spec in d.specs:
        L = _support(d, "motor.inductance_H", spec)
        R = _support(d, "motor.resistance_ohm", spec)
        if L is None or R is None or L[0] <= 0:
            continue
        if any(c != "baseline" for c in ctrls):
            w = _speed_support(d.variables, spec)  # the lowest speed: the stiffest step
            substeps = int(spec["simulation"]["substeps"])
            dth = 2 * math.pi / int(spec["encoder"]["ppr"])
            # h_t = Δθ / (substeps · ω) with ω down to half the reference (start-up, dips).
            stiff = (dth / substeps) * R[1] / (L[0] * 0.5 * w[0])
            if stiff > 2.5:
                need = math.ceil(substeps * stiff / 2.5)
                raise ConfigError("simulation.substeps",
                                  f"{substeps} is too few for the electrical time constant L/R down to "
                                  f"{L[0] / R[1]:.3g} s at {w[0]:g} rad/s and {spec['encoder']['ppr']} PPR: "
                                  f"explicit RK4 needs h·R/(L·ω/2) <= 2.5; use substeps >= {need}")
        if "baseline" in ctrls:
            b = spec["baseline"]
            h = float(b["sample_period_s"]) / int(b["substeps"])
            stiff = h * R[1] / L[0]
            if stiff > 2.5:
                need = math.ceil(int(b["substeps"]) * stiff / 2.5)
                raise ConfigError("baseline.substeps",
                                  f"{b['substeps']} is too few for the electrical time constant L/R down to "
                                  f"{L[0] / R[1]:.3g} s: explicit RK4 needs h·R/L <= 2.5 with "
                                  f"h = sample_period_s / substeps; use substeps >= {need}")


def _speed_max(d: SpaceDerivation) -> float:
    return _speed_support(d.variables, d.specs[0])[1]


def _speed_support(variables, spec: dict) -> tuple[float, float]:
    """(lowest, highest) reference speed over the space [rad/s]: the constant speed's support,
    or over a profile's speeds ω_0 … ω_m, each at its support's ends where it is drawn (a
    profile's ω_r is monotone on every ramp: its extremes are among the ω_i)."""
    ref = spec["reference"]
    by_path = {v.path: v for v in variables if v.support is not None}
    if not is_profile(ref):
        v = by_path.get("reference.speed_rad_s")
        w = float(ref["speed_rad_s"])
        return (float(v.support[0]), float(v.support[1])) if v is not None else (w, w)
    lo, hi = math.inf, -math.inf
    for i, w in enumerate(ref["speeds_rad_s"]):
        v = by_path.get(f"reference.speeds_rad_s[{i}]")
        a, b = (float(v.support[0]), float(v.support[1])) if v is not None else (float(w), float(w))
        lo, hi = min(lo, a), max(hi, b)
    return lo, hi


def _check_profile_space(tables: dict, mcd: dict) -> None:
    """What a space with a speed profile (docs/startup.md §1) refuses, before anything is
    derived: the time-driven baseline (its loop, edcjax.timedriven, does not model a profile;
    the start-up and speed-profile kinds run it in the TimeDomain loop) and the window speed
    (a profile's window is its nominal angle in settle_s + print_s, :func:`windows`)."""
    if "baseline" in mcd["controllers"]:
        raise ConfigError("montecarlo.controllers",
                          "'baseline' with a speed profile (reference.speeds_rad_s): the time-driven loop does not "
                          'model a profile; list the event-driven controllers only, e.g. controllers = ["Hc2"] '
                          "(the baseline's start-up and profiles: kinds 'startup' and 'speed-profile')")
    if mcd.get("window_speed_rad_s") is not None:
        raise ConfigError("montecarlo.window_speed_rad_s",
                          "not used with a speed profile (reference.speeds_rad_s): the window is the pulses of the "
                          "nominal profile's angle in simulation.settle_s + print_s")
    if isinstance(tables.get("encoder"), dict) and tables["encoder"].get("slot_errors") is not None:
        raise ConfigError("encoder.slot_errors", "slot errors are not modelled with a speed profile "
                                                 "(reference.speeds_rad_s, docs/startup.md §2)")


def _check_profile_corner(d: SpaceDerivation, tables: dict, found: list, rvs: dict) -> None:
    """Ramps given by their start angles must not overlap in any scenario: ramp i ends at
    a_i + Θ_i, with Θ_i growing with its duration and its speeds, so the corner with every
    drawn speed and ramp length (or duration) at the top, a_i at the top and a_(i+1) at the
    bottom bounds every draw; the support ends of one leaf at a time (:func:`derive`) do not."""
    ref = d.specs[0]["reference"]
    if not is_profile(ref) or "ramp_start_rad" not in ref:
        return
    paths = [p for p, _ in found]
    grow = [p for p in paths if p.startswith(("reference.speeds_rad_s[", "reference.ramp_s[", "reference.ramp_rad["))]
    m = len(ref["speeds_rad_s"]) - 1
    for i in range(1, m):
        a0, a1 = f"reference.ramp_start_rad[{i - 1}]", f"reference.ramp_start_rad[{i}]"
        corner = grow + [p for p in (a0, a1) if p in paths]
        if len(corner) < 2:
            continue  # one leaf alone: its ends are checked already
        _validate_corner(d, tables, found, rvs, corner,
                         lambda p, a1=a1: rvs[p].support[0] if p == a1 else rvs[p].support[1],
                         "at the ends of their distributions that bring the ramps closest, together")


def _ceil(x: float) -> int:
    return math.ceil(x - 1e-9)  # 5.0 / 0.004 must give 1250, not 1251


def windows(sim: dict, spec: dict) -> tuple[tuple[int, int], tuple[int, int]]:
    """((n_pulses, settle_pulses), (n_samples, settle_samples)) of one group.

    The event-driven window is a fixed angle: the pulses that pass in ``settle_s`` and
    ``print_s`` at ``window_speed_rad_s``; with a speed profile, the pulses up to the angles
    the NOMINAL profile covers in ``settle_s`` and ``settle_s + print_s``
    (:func:`edcjax.config.window_sizes`; a drawn profile covers the same angle in its own
    time). The baseline's is ``settle_s`` and ``print_s`` of time at its sample period.
    """
    T = spec["baseline"]["sample_period_s"]
    settle_b = _ceil(sim["settle_s"] / T)
    base = (settle_b + max(1, _ceil(sim["print_s"] / T)), settle_b)
    if is_profile(spec["reference"]):
        from ..config import window_sizes

        return window_sizes(spec["reference"], print_s=sim["print_s"], settle_s=sim["settle_s"],
                            ppr=spec["encoder"]["ppr"]), base
    f_p = sim["window_speed_rad_s"] * spec["encoder"]["ppr"] / (2 * math.pi)
    settle = _ceil(sim["settle_s"] * f_p)
    return (settle + max(1, _ceil(sim["print_s"] * f_p)), settle), base


_REF = {"n_scenarios": 10_000, "time_s": 7.0, "window_speed_rad_s": 500.0, "ppr": 1,
        "substeps": 4, "sample_period_s": 0.004, "worst_k": 5, "chunk_size": 1024}


def _blame(*candidates: tuple[str, float]) -> str:
    return max(candidates, key=lambda kv: kv[1])[0]


def _check_budgets(d: SpaceDerivation, *, explicit_window_speed: bool) -> None:
    """Bound the work and the per-step memory of the sweep before anything is compiled
    (:func:`edcjax.config.check_budget`), summed over the groups; one line names the key
    that made it large, with the estimate and the limit."""
    from ..config import check_budget

    mc, sim = d.montecarlo, d.simulation
    edc_ctrls = sum(x != "baseline" for x in mc["controllers"])
    has_base = "baseline" in mc["controllers"]
    rerun = mc["rerun_id"] is not None
    n = 1 if rerun else mc["n_scenarios"]
    chunk = LANE_PAD * -(-min(mc["chunk_size"], n) // LANE_PAD)
    traced = 1 if rerun else mc["worst_k"]
    time_s = sim["settle_s"] + sim["print_s"]
    window_key = "simulation." + ("print_s" if sim["print_s"] >= sim["settle_s"] else "settle_s")
    speed_key = "montecarlo.window_speed_rad_s" if explicit_window_speed else (
        "reference.speeds_rad_s" if is_profile(d.specs[0]["reference"]) else "reference.speed_rad_s")
    ref = _REF
    window = [(window_key, time_s / ref["time_s"])]
    batch_key = ("montecarlo.n_scenarios", n / ref["n_scenarios"])
    work: dict[str, float] = {}
    for spec in d.specs:
        (n_edc, _), (n_base, _) = windows(sim, spec)
        sub, ppr = spec["simulation"]["substeps"], spec["encoder"]["ppr"]
        b = spec["baseline"]
        if edc_ctrls:
            edc_window = window + [(speed_key, sim["window_speed_rad_s"] / ref["window_speed_rad_s"]),
                                   ("encoder.ppr", ppr / ref["ppr"])]
            key = _blame(*edc_window, batch_key, ("simulation.substeps", sub / ref["substeps"]))
            work[key] = work.get(key, 0.0) + float(n_edc) * n * edc_ctrls * sub
            check_budget(key, steps=n_edc, batch=n * edc_ctrls, substeps=sub,
                         what="pulses of the event-driven window")
            if traced:
                check_budget(_blame(*edc_window, ("montecarlo.worst_k", traced / ref["worst_k"])),
                             steps=0, trace_steps=n_edc, trace_batch=traced * edc_ctrls, trace_fields=7,
                             what="pulses of the event-driven traces")
            check_budget(_blame(*edc_window, ("montecarlo.chunk_size", chunk / ref["chunk_size"]),
                                ("simulation.substeps", sub / ref["substeps"])),
                         steps=0, trace_steps=n_edc, trace_batch=chunk, trace_fields=2 * sub + 1,
                         what="pulses of the disturbance grid of a chunk")
        if has_base:
            base_window = window + [("baseline.sample_period_s",
                                     ref["sample_period_s"] / b["sample_period_s"])]
            key = _blame(*base_window, batch_key, ("baseline.substeps", b["substeps"] / ref["substeps"]))
            work[key] = work.get(key, 0.0) + float(n_base) * n * b["substeps"]
            check_budget(key, steps=n_base, batch=n, substeps=b["substeps"],
                         what="samples of the baseline window")
            if traced:
                check_budget(_blame(*base_window, ("montecarlo.worst_k", traced / ref["worst_k"])),
                             steps=0, trace_steps=n_base, trace_batch=traced, trace_fields=12,
                             what="samples of the baseline traces")
            check_budget(_blame(*base_window, ("montecarlo.chunk_size", chunk / ref["chunk_size"])),
                         steps=0, trace_steps=n_base, trace_batch=chunk, trace_fields=4,
                         what="samples of the sample grid of a chunk")
    if len(work) > 1 or len(d.specs) > 1:  # each within the limit: all together too
        check_budget(max(work, key=work.get), steps=sum(work.values()),
                     what="integration steps of all loops and groups together")


def validate_space(config: dict, top_level) -> tuple[str | None, dict]:
    """The shared part of the kinds built on a scenario space (montecarlo, tune, worstcase):
    top-level keys, the title, the scenario tables and ``[montecarlo]``. Returns (title,
    space config): the JSON-able config :class:`~edcjax.montecarlo.MonteCarloSpace` takes."""
    from ..config import check_top_level

    title = check_top_level(config, tuple(top_level) + SCENARIO_TABLES)
    if "montecarlo" not in config:
        raise ConfigError("montecarlo", "is required (the scenario space)")
    space = {k: copy.deepcopy(config[k]) for k in ("montecarlo", *SCENARIO_TABLES) if k in config}
    d = derive(space)
    kind = config.get("kind")
    if d.slot_errors and kind != "montecarlo":
        # tune and worstcase build their losses from the scenarios alone: they would
        # silently run with ideal encoders.
        which = sorted(d.slot_errors)[0]
        raise ConfigError(f"{which}.slot_errors", f'slot errors are simulated by kind = "montecarlo" '
                                                  f"only; kind = {kind!r} would ignore them: remove it")
    return title, json.loads(json.dumps(space))
