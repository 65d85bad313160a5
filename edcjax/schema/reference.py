"""The README's config reference, generated from the schema (:mod:`edcjax.schema.scenario`).

::

    python -m edcjax.schema.reference                    # print the Markdown
    python -m edcjax.schema.reference --write README.md  # replace it between the markers
    python -m edcjax.schema.reference --check README.md  # exit 1 if README.md is out of date

The text replaces what lies between ``<!-- config-reference:start -->`` and
``<!-- config-reference:end -->`` in the README (``--write`` also copies the kinds' module
docstrings into their "schema (from edcjax/jobs/X.py)" blocks, :func:`sync_job_blocks`);
``tests/test_config_reference.py`` fails when the README's copy differs from :func:`render`.
Per table: key, type, unit, default, bounds and the one-line description, each from the
field's declaration (nothing here is typed twice). The random-variable forms of the sweeps
are described once, after the tables.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal

from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from .base import Table
from .scenario import TABLES, TopLevel

__all__ = ["END", "START", "render", "replace_between_markers", "sync_job_blocks", "table_markdown"]

START = "<!-- config-reference:start -->"
END = "<!-- config-reference:end -->"

_INTRO = """\
Generated from the schema (`edcjax/schema/scenario.py`) by `python -m edcjax.schema.reference
--write README.md`; `tests/test_config_reference.py` fails when this copy is out of date.

Every kind that simulates reads these scenario tables at the top level of its TOML and adds
its own table (the kinds' sections below). Every key is checked before anything is compiled,
and without importing JAX: an unknown key (with the closest valid one), a wrong type, an
out-of-range value or two keys that contradict each other exit with status 2 and one line
naming the dotted key, e.g. `edcjax: error: motor.inertia_kgm2: must be > 0, got -1.0`. Any
key can be overridden from the command line with `--set key=value` (TOML syntax; `[i]` picks
an entry of an array of tables: `--set disturbance.sheets[0].pages_per_min=60`).
`tests/test_config_errors.py` holds the malformed configs across every kind that check this.

Types: *number* (an integer is accepted), *integer*, *string*, *true/false*, a list, or one of
the quoted names. A default "—" means absent (the description says what that means); "required"
must be given. Checks between keys: `controller.delay_s` (or `delay_fraction`) below the pulse
period 2π/(PPR·ω_r), `encoder.timer_resolution_s` below it too; the baseline's delay and timer
below T_s, its gains stable on the nominal motor; a sheet's ramps within its nip, and the nip
plus ramps below the sheet pitch ω_r·60/pages_per_min; either the pulse or the seconds form of
the window. The update timing (`[controller.timing]`, `[baseline.timing]`, issue 20): exclusive
with `delay_s`/`delay_fraction`; `policy = "fixed"` needs `fixed_delay_s` or
`fixed_delay_fraction`, within the update period (2π/(PPR·ω_r), or T_s) unless
`allow_beyond_period`; `execution_time_s = "cpuload"` is the update's cycles on `[processor]`
(H_c1/H_c2, or the baseline's sample) over its clock; priorities distinct (the interrupt's among
`[[processor.tasks]]`); the utilisation of the tasks plus the interrupt at its mean execution
time, at the reference speed (in a sweep: at the top of the speed and of every drawn timing key,
together), at most 1; the periods' hyperperiod on a 1 µs grid at most 10⁶ releases. The
encoder's `pulse_check_window = [lo, hi]` needs 0 < lo < hi, `timer_bits` a
`timer_resolution_s` and a wrap 2^bits·resolution beyond the pulse interval.

A speed profile (`[reference]` `speeds_rad_s` instead of `speed_rad_s`, docs/startup.md §1, §5):
m + 1 speeds and m entries in each of `hold_s` (or `ramp_start_rad`) and `ramp_s` (or
`ramp_rad`); speeds > 0 (ω_0 = 0, standstill, for kind `startup` only, with a `"linear"` first
ramp starting at 0); ramps ordered and not overlapping. With a profile the pulse-period checks
(a delay, the timer resolution) are at its highest speed, the sheet pitch at its final speed, and
a window in seconds is the pulses up to the angle the reference covers in `settle_s` + `print_s`.
Not modelled with a profile, and refused: `[controller.timing]`, the encoder's clock, wrap and
fault keys, `controller.delay_fraction` (give `delay_s`), the kinds `linear`, `delay-sweep`,
`pwm`, `encoder-errors`, `compare`, `cpu-load` and `timing`, and the time-driven baseline in
`montecarlo`, `tune` and `worstcase`.

**Limits.** Before anything is compiled, every kind estimates the integration sub-steps of the
whole run and the memory of the per-step arrays it keeps; over a limit the run exits 2 with one
line naming the key that made it large, the estimate and the limit (`[limits]`, below; in a
`paper` config it applies to every section, a section's own `[limits]` to that section).
"""

_RV_HEAD = """\
### Random variables (kinds `montecarlo`, `tune`, `worstcase`)

Any numeric key of the tables above may be given as a random variable instead of a number:
a table with `distribution = ...` (or `pct`/`abs`, a tolerance, uniform unless `distribution`
says otherwise), in one of the forms below. Every form may also name a `stream`: keys with the
same stream (and the same distribution, or the config is refused) take the same value in a
scenario, e.g. one supply voltage for both controllers.
"""

_RV_FORMS = """\
| form | keys | nominal |
| --- | --- | --- |
| `fixed` | `value` | `value` |
| `uniform` | `min`, `max` | the midpoint (or `nominal`) |
| `loguniform` | `min`, `max` (> 0) | the geometric mean (or `nominal`) |
| `normal` | `mean`, `std`, `truncate_sigma` (3) | `mean` |
| `choice` | `values = [...]`, optional `weights` | `values[0]` |
| `grid` | `values = [...]` (scenario i takes `values[i % n]`) | `values[0]` |
| tolerance | `"uniform"` or `"normal"`, `pct` or `abs`, opt. `nominal` | `nominal` (default: the key's default) |
"""

_RV_PROSE = """\
The nominal config (every variable replaced by its nominal) is what the tables above validate,
and what the controllers are designed on (K_ff of eq. 6, the observer's model). A support that
the key's bounds refuse is an error naming the key (`motor.inertia_kgm2: the distribution
reaches -1e-05, must be > 0`). The structural keys `encoder.ppr`, `baseline.ppr`,
`simulation.substeps`, `baseline.substeps` and `disturbance.spectrum.n_sines`
may take a list of values instead: each value is a grid axis, simulated as its own compiled
group (the loop kinds themselves are listed in `montecarlo.controllers`). The generators are
random variables of the same kind: `[disturbance.spectrum]` (a random
spatial spectrum: amplitudes and phases drawn per scenario), `[[disturbance.sheets]]` entries
whose keys are random variables, and the encoder slot errors `encoder.slot_errors` /
`baseline.slot_errors` (`distribution = "slot_errors"`). The spectrum's phases are the leaf
`disturbance.spectrum.phase_rad` (one per sinusoid, uniform on [0, 2π)), which
`worstcase.search` may ascend like any drawn key. Scenario i draws key P from
`fold_in(fold_in(key(seed), i), crc32(name))`, the name being P's dotted path (the leaves
of earlier versions keep their stream names, so that their sweeps draw the same values):
adding a random key never changes the draws of the others. Every drawn key is a column of the
per-scenario table, named by its dotted path. The timing keys are leaves like any other
(`controller.timing.execution_spread_s`, `processor.tasks[0].execution_time_s`,
`encoder.clock_drift_ppm`, …; not the priorities, seeds, `timer_bits`, or the `[processor]`
costs and periods); the seeds of the per-update and per-pulse draws (`controller.timing.seed`,
`baseline.timing.seed`, `encoder.fault_seed`, `baseline.fault_seed`) are drawn per scenario
from its key on the stream of that name, the config's seed folded in, so that every scenario
has its own execution times and faults. A speed profile's entries are leaves too
(`reference.speeds_rad_s[1]`, `reference.ramp_s[0]`, …; each a column, with every entry of the
profile, and the speed column `reference.speed_rad_s` its final speed); its event-driven window
is the pulses of the angle the nominal profile covers in `settle_s` + `print_s`; K_a is the
nominal motor's R J / k unless given; `montecarlo.controllers` takes no `baseline` with it.

"""


def _number(value: float) -> str:
    """A float as written in a TOML file: ``1.83e-4``, ``2e10``, ``0.004``, ``2π``."""
    if math.isclose(value, 2 * math.pi, rel_tol=1e-12):
        return "2π"
    text = f"{value:.6g}"
    if "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}e{int(exponent)}"
    return text


def _markdown(doc: str) -> str:
    """A docstring's reST roles and literals as Markdown code."""
    doc = re.sub(r":(?:mod|func|class|meth|data|attr):`~?([^`]+)`", r"`\1`", doc)
    return doc.replace("``", "`")


def _words(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return _number(value)
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, list):
        return "[" + ", ".join(_words(v) for v in value) + "]"
    return str(value)


def _type(annotation: Any) -> str:
    """The TOML type of an annotation, in words."""
    origin = typing.get_origin(annotation)
    if origin is typing.Union or isinstance(annotation, types.UnionType):
        parts = [a for a in typing.get_args(annotation) if a is not type(None)]
        return " or ".join(_type(a) for a in parts)
    if origin is Literal:
        return " or ".join(f'`"{v}"`' for v in typing.get_args(annotation))
    if origin is list:
        (inner,) = typing.get_args(annotation)
        if isinstance(inner, type) and issubclass(inner, Table):
            return "array of tables"
        return f"list of {_type(inner)}s"
    return {float: "number", int: "integer", str: "string", bool: "true/false"}.get(annotation, "table")


def _default(info: FieldInfo) -> str:
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    if extra.get("default_text"):
        return str(extra["default_text"])
    if info.is_required():
        return "required"
    if info.default_factory is not None:
        value = info.default_factory()
        if isinstance(value, list) and all(isinstance(v, (str, int, float, bool)) for v in value):
            return _words(value)
        return "(table)"
    if info.default is None or info.default is PydanticUndefined:
        return "—"
    return _words(info.default)


def _bounds(info: FieldInfo) -> str:
    ops = {"gt": ">", "ge": "≥", "lt": "<", "le": "≤"}
    out = []
    for meta in info.metadata:
        for name, op in ops.items():
            bound = getattr(meta, name, None)
            if bound is not None:
                out.append(f"{op} {_number(bound) if isinstance(bound, float) else bound}")
        if getattr(meta, "min_length", None):
            out.append("not empty")
    return ", ".join(out)


def _unit(info: FieldInfo) -> str:
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    unit = extra.get("unit", "")
    return {"1": "", "leaf": "the key's"}.get(unit, str(unit))


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def table_markdown(model: type[Table], name: str, level: int = 3, skip: tuple[str, ...] = ()) -> str:
    """One table's reference: a heading, the model's docstring line, and a row per key
    (by the name a config writes: a field's alias if it has one; not the fields in ``skip``)."""
    doc = _markdown(" ".join((model.__doc__ or "").split()))
    rows = [f"{'#' * level} `{name}`", "", *((doc, "") if doc else ()),
            "| key | type | unit | default | bounds | description |",
            "| --- | --- | --- | --- | --- | --- |"]
    for field, info in model.model_fields.items():
        if _type(info.annotation) == "array of tables" or (
                isinstance(info.annotation, type) and issubclass(info.annotation, Table)):
            continue  # its own section
        if info.description == "internal" or field in skip:
            continue  # filled by the code, not a config key (or said once, elsewhere)
        rows.append("| " + " | ".join(_cell(c) for c in (
            f"`{info.alias or field}`",
            (info.json_schema_extra or {}).get("toml_type") or _type(info.annotation),
            _unit(info), _default(info), _bounds(info),
            _markdown(info.description or ""))) + " |")
    return "\n".join(rows) + "\n"


def _heading(name: str) -> str:
    return f"[[{name}]]" if name in ("disturbance.sine", "disturbance.sheets", "processor.tasks") else f"[{name}]"


_RV_MODELS = (("Fixed", '`distribution = "fixed"`'), ("Uniform", '`distribution = "uniform"`'),
              ("LogUniform", '`distribution = "loguniform"`'), ("Normal", '`distribution = "normal"`'),
              ("Choice", '`distribution = "choice"`'), ("Grid", '`distribution = "grid"`'),
              ("Tolerance", "a tolerance around the nominal (`pct` or `abs`)"),
              ("SlotErrors", '`distribution = "slot_errors"` (`encoder.slot_errors`, `baseline.slot_errors`)'),
              ("Spectrum", "`[disturbance.spectrum]`"), ("Component", "`[[disturbance.spectrum.component]]`"))
"""The random-variable and generator models of :mod:`edcjax.schema.variables`, in the
order the reference lists them, with their headings."""


def _variables_section() -> str:
    """The random-variable forms: the models of :mod:`edcjax.schema.variables` (a table
    each, from their declarations) when that module is there, else the summary here."""
    try:
        from . import variables  # type: ignore[attr-defined]
    except ImportError:
        return "\n".join((_RV_HEAD, _RV_FORMS, _RV_PROSE))
    parts = [_RV_HEAD, _RV_PROSE]
    for name, heading in _RV_MODELS:
        model = getattr(variables, name, None)
        if isinstance(model, type) and issubclass(model, Table):
            parts.append(table_markdown(model, heading, level=4, skip=("stream",))
                         .replace(f"#### `{heading}`", f"#### {heading}"))
    return "\n".join(p.rstrip("\n") + "\n" for p in parts)


_KIND_TABLES = (
    # (module, model, heading, the kinds that read it)
    ("edcjax.montecarlo.config", "MonteCarloTable", "[montecarlo]", "montecarlo, tune, worstcase"),
    ("edcjax.jobs.tune", "Tuning", "[tuning]", "tune"),
    ("edcjax.jobs.tune", "Objective", "[tuning.objective]", "tune"),
    ("edcjax.jobs.tune", "VariableEntry", "[tuning.variables] entry (a table form)", "tune"),
    ("edcjax.jobs.worstcase", "Worstcase", "[worstcase]", "worstcase"),
    ("edcjax.jobs.cpu_load", "CpuLoadTable", "[cpu_load]", "cpu-load"),
    ("edcjax.jobs.delay_sweep", "DelaySweepTable", "[delay_sweep]", "delay-sweep"),
    ("edcjax.jobs.compare", "ComparisonTable", "[comparison]", "compare"),
    ("edcjax.jobs.compare", "CalibrationTable", "[calibration]", "compare"),
    ("edcjax.jobs.linear", "LinearTable", "[linear]", "linear"),
    ("edcjax.jobs.encoder_errors", "EncoderErrorsTable", "[encoder_errors]", "encoder-errors"),
    ("edcjax.jobs.pwm", "PwmTable", "[pwm]", "pwm"),
    ("edcjax.jobs.timing", "TimingTable", "[timing]", "timing"),
    ("edcjax.jobs.startup", "StartupTable", "[startup]", "startup"),
    ("edcjax.jobs.speed_profile", "SpeedProfileTable", "[speed_profile]", "speed-profile"),
    ("edcjax.jobs.paper", "ScenarioTable", "[scenario] (paper)", "paper"),
    ("edcjax.jobs.paper", "SectionTable", "[[section]]", "paper"),
)
"""The kinds' own tables, generated from their models like the scenario tables (none of
these modules imports JAX)."""


def _kinds_section() -> str:
    import importlib

    parts = ["### The kinds' own tables\n\nEach kind adds one table (or a few) on top of the "
             "scenario tables; the module docstrings (below, per kind) show them in a full config.\n"]
    for module, name, heading, kinds in _KIND_TABLES:
        model = getattr(importlib.import_module(module), name, None)
        if not (isinstance(model, type) and issubclass(model, Table)):
            raise RuntimeError(f"{module}.{name} is not a schema Table (update _KIND_TABLES)")
        text = table_markdown(model, heading, level=4).replace(f"#### `{heading}`", f"#### `{heading}`"
                                                               f" — kind {kinds}")
        parts.append(text)
    return "\n".join(p.rstrip("\n") + "\n" for p in parts)


def render() -> str:
    """The whole config reference (Markdown), between and excluding the markers."""
    parts = [_INTRO, table_markdown(TopLevel, "top level").replace("### `top level`", "### Top level")]
    for name, model in TABLES.items():
        parts.append(table_markdown(model, _heading(name)))
    parts.append(_variables_section())
    parts.append(_kinds_section())
    return "\n".join(p.rstrip("\n") + "\n" for p in parts)


def replace_between_markers(text: str, body: str) -> str:
    """``text`` with what lies between :data:`START` and :data:`END` replaced by ``body``."""
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise ValueError(f"expected one {START} before one {END}")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{body.rstrip()}\n{END}{tail}"


_JOB_BLOCK = re.compile(r"(<summary>schema \(from <code>edcjax/jobs/(\w+)\.py</code>\)</summary>\n\n"
                        r"```text\n)(.*?)(\n```\n)", re.S)


def sync_job_blocks(text: str) -> str:
    """``text`` with each README block "schema (from edcjax/jobs/X.py)" replaced by that
    module's docstring (what ``tests/test_readme_snippets.py`` checks): the kinds' own
    tables are documented in their modules, and copied, never retyped."""
    import importlib

    def body(m: re.Match) -> str:
        doc = importlib.import_module(f"edcjax.jobs.{m.group(2)}").__doc__ or ""
        return f"{m.group(1)}{doc.strip()}{m.group(4)}"

    return _JOB_BLOCK.sub(body, text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m edcjax.schema.reference", description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--write", metavar="README", help="replace the reference between the markers of this file")
    g.add_argument("--check", metavar="README", help="exit 1 if this file's reference is out of date")
    args = p.parse_args(argv)
    body = render()
    if args.write is None and args.check is None:
        sys.stdout.write(body)
        return 0
    path = Path(args.write or args.check)
    text = path.read_text(encoding="utf-8")
    new = sync_job_blocks(replace_between_markers(text, body))
    if args.check is not None:
        if new != text:
            print(f"{path}: the config reference is out of date; run python -m edcjax.schema.reference "
                  f"--write {path}", file=sys.stderr)
            return 1
        return 0
    if new != text:
        path.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
