"""``kind = "paper"``: the main job. Reproduce the paper and the lecture in one report.

``experiments/paper.toml`` lists *sections*, each an ordinary experiment config of another
kind (linear analysis, the side-by-side comparison, the CPU-load model, the delay sweep),
given by path relative to paper.toml. Every section is validated before anything runs,
then run into one output directory with its tables and figures prefixed by the section
name; the files a section writes itself (a trace, Monte Carlo chunks and per-scenario
tables) go under ``sections/NAME/``. A ``[limits]`` table applies to every section; a
section's own ``[limits]`` to that section.

**One scenario.** With ``[scenario] calibration_from = "NAME"`` (a ``compare`` section) every
later section whose ``[disturbance]`` is the one that section calibrates runs on the
calibrated disturbance (the torque factor found there), so the paper's one scenario is
one scenario in every section; the section says so under its heading. The table
``scenario_consistency`` then lists the reference scenario's event-driven deviation as
every section computes it, with what differs (window, sub-steps, spec keys); sections
that differ in nothing must agree to :data:`SAME_NUMBER_RTOL`.

**The report** starts with a one-screen summary (the claims, the verdict counts, links to
the sections), then one level-2 heading per section (the section job's own headings
nested below it). ``tables/claims.csv`` puts each claim of the paper and the lecture
beside the value this run computed, with a verdict (:data:`VERDICTS`) and the reason
where they disagree. ``calibrated`` marks a value that agrees because an input was fitted
to it; it is not counted in ``claims.n_agree``.

**The manifest** records every section's config as read and as resolved
(:func:`resolved_record`); its hash covers them, ``--fast`` and the ``--set`` overrides.
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd

from pydantic import field_validator

from ..config import (ConfigError, apply_overrides, load_toml, set_limits, validate_limits,
                      validate_top_level)
from ..output import Output
from ..schema import Table, option
from ..schema import key as dotted_key
from ..schema import validate as validate_table

SECTION_KINDS = ("linear", "compare", "cpu-load", "delay-sweep", "simulate", "pwm", "encoder-errors",
                 "montecarlo", "tune", "worstcase", "timing", "startup", "speed-profile")

VERDICTS = {
    "yes": "reproduced: the computed value meets the claim (within the band in the claim or the note)",
    "partly": "part of the claim holds; the note says which part does not",
    "no": "not reproduced; the note gives the reason",
    "calibrated": "agrees by construction: an input (the disturbance torque, edcjax.calibration) was "
                  "scaled until this value met its target, so it is no evidence and is not counted "
                  "as an agreement",
    "not computed": "the section that computes it is not in this run",
}
"""The claims table's ``agrees`` vocabulary, as the report explains it."""

VERDICT_SHORT = {"yes": "reproduced", "partly": "in part", "no": "not reproduced",
                 "calibrated": "agrees by construction (an input was fitted to it), not counted",
                 "not computed": "its section did not run"}

SAME_NUMBER_RTOL = 1e-6
"""Two sections running the same scenario (same spec, window and sub-steps) agree to this
relative tolerance: the same equations through different but equivalent code paths (a
vmapped batch, the delay path with τ = 0), so only rounding may differ (measured: ≲ 1e-12)."""

_ENCODER_EDC_SUBSTEPS = 16  # edcjax/jobs/encoder_errors.py: EventDriven(substeps=16)


class _SectionOutput:
    """A view of the shared Output that prefixes names and keeps the section's values.

    Tables and figures go to the shared ``tables/`` and ``figures/`` with the section name
    as prefix; every file a section writes itself (a trace, Monte Carlo chunks, the
    per-scenario table) goes under ``sections/NAME/``, so two sections of the same kind
    never overwrite each other.

    Headings: the section's first heading becomes the section's one level-2 heading of the
    report (followed by ``meta``, a line saying which config ran and on which scenario);
    the section's other headings are nested one level below it. A section that writes no
    heading before its first table gets its name as heading.
    """

    def __init__(self, out: Output, prefix: str, meta: str = ""):
        self._out, self.prefix, self.values, self.tables = out, prefix, {}, {}
        self.meta, self.heading = meta, None
        self.root = out.root / "sections" / prefix
        (self.root / "tables").mkdir(parents=True, exist_ok=True)

    def _open(self, heading: str) -> list[str]:
        self.heading = heading
        return [f"## {heading}", ""] + ([self.meta, ""] if self.meta else [])

    def _ensure_heading(self) -> None:
        if self.heading is None:
            self._out.text("\n".join(self._open(self.prefix)))

    def text(self, markdown: str) -> None:
        lines: list[str] = []
        opened = False
        for line in markdown.split("\n"):
            m = re.match(r"^(#{1,6})(\s+)(.*)$", line)
            if opened and not line.strip():
                continue  # _open ends with a blank line already
            opened = False
            if m is None:
                lines.append(line)
            elif self.heading is None:
                lines += self._open(m.group(3).strip())
                opened = True
            else:  # below the section's heading: a second level-2 heading becomes level 3
                lines.append("#" * max(3, len(m.group(1))) + m.group(2) + m.group(3))
        if self.heading is None:
            lines = self._open(self.prefix) + lines
        self._out.text("\n".join(lines))

    def table(self, name, frame, caption, **kw):
        self._ensure_heading()
        self.tables[name] = frame
        return self._out.table(f"{self.prefix}_{name}", frame, caption, **kw)

    def figure(self, name, fig, caption, **kw):
        self._ensure_heading()
        return self._out.figure(f"{self.prefix}_{name}", fig, caption, **kw)

    def value(self, key, value) -> None:
        self.values[key] = value
        self._out.value(f"{self.prefix}.{key}", value)


def _validate_section(sub: dict, kind: str, own_limits: dict | None, key: str, path: str) -> dict:
    """The section config ``sub`` validated by its job, under its own ``[limits]`` if any."""
    from . import job_module

    saved = set_limits(own_limits) if own_limits is not None else None
    try:
        return job_module(kind).validate(copy.deepcopy(sub))
    except ConfigError as exc:
        raise ConfigError(key, f"{path}: {exc}") from None
    finally:
        if saved is not None:
            set_limits(saved)


class SectionTable(Table):
    """One ``[[section]]``: an experiment config of another kind, run as part of the report."""

    name: str = option(..., description="the section's name: prefix of its tables and figures")
    config: str = option(..., description="the section's config file, relative to this one")
    set: list[str] = option(
        default_factory=list,
        description='overrides of the section\'s config, as `--set` takes them (["timing.batch=16"])')

    def check(self, prefix: str) -> None:
        if not self.name.isidentifier():
            raise ConfigError(dotted_key(prefix, "name"),
                              f"must be an identifier (letters, digits, _), got {self.name!r}")


class ScenarioTable(Table):
    """``[scenario]``: the paper's one scenario across the sections."""

    calibration_from: str | None = option(
        None, description="a compare section whose calibrated disturbance the later sections use")


class PaperTables(Table):
    """The tables of ``kind = "paper"`` (the top level is :func:`edcjax.config.validate_top_level`)."""

    section: list[SectionTable] = option(default_factory=list, description="the [[section]] entries")
    scenario: ScenarioTable = option(default_factory=ScenarioTable, description="[scenario]")

    @field_validator("section", mode="before")
    @classmethod
    def _one_entry(cls, value: Any) -> Any:
        if isinstance(value, dict):  # a single [section] table is one entry
            return [value]
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise ValueError("must be an array of tables ([[...]])")
        return value


DEFAULT_TITLE = "edcjax: reproduction of Sandee et al. and KTH lecture 6"


def validate(config: dict, *, source_path: str | None = None) -> dict:
    title = validate_top_level(config, "paper", ("section", "scenario"), scenario_tables=(), seed=False,
                               title_default=DEFAULT_TITLE)["title"]
    top = validate_table(PaperTables, {k: config[k] for k in ("section", "scenario") if k in config})
    sections = top.section
    if not sections:
        raise ConfigError("section", "at least one [[section]] is required")
    base = Path(source_path).parent if source_path else Path.cwd()
    out = []
    names = set()
    for i, sec in enumerate(sections):
        where = dotted_key("section", i)
        name, path = sec.name, sec.config
        if name in names:
            raise ConfigError(dotted_key(where, "name"), f"duplicate section name {name!r}")
        names.add(name)
        sub_path = (base / path).resolve()
        try:
            sub = load_toml(sub_path)
        except ConfigError as exc:
            raise ConfigError(dotted_key(where, "config"), str(exc)) from None
        # The report may run a section at other sizes than its config file (a lighter grid in
        # the main job): the overrides are applied as `--set` applies them, before validation.
        try:
            apply_overrides(sub, sec.set)
        except ConfigError as exc:
            raise ConfigError(dotted_key(where, "set"), str(exc)) from None
        kind = sub.get("kind")
        if kind not in SECTION_KINDS:
            raise ConfigError(dotted_key(where, "config"),
                              f"{path}: kind must be one of {list(SECTION_KINDS)}, got {kind!r}")
        # A section's own [limits] apply to it; otherwise the paper's (set by the CLI).
        try:
            own = validate_limits(sub) if "limits" in sub else None
        except ConfigError as exc:
            raise ConfigError(dotted_key(where, "config"), f"{path}: {exc}") from None
        sub_cfg = _validate_section(sub, kind, own, dotted_key(where, "config"), path)
        # No absolute path here: the manifest hashes this, and a checkout elsewhere is the same run.
        out.append({"name": name, "kind": kind, "config": path, "cfg": sub_cfg, "raw": sub,
                    "limits": own})

    source = top.scenario.calibration_from
    if source is not None:
        src = next((sec for sec in out if sec["name"] == source), None)
        if src is None or src["kind"] != "compare":
            raise ConfigError("scenario.calibration_from",
                              f"must name a section of kind 'compare', got {source!r}")
        if not src["cfg"]["calibration"]["enabled"]:
            raise ConfigError("scenario.calibration_from",
                              f"section {source!r} does not calibrate (calibration.enabled = false)")
    return {"title": title, "sections": out, "calibration_from": source}


# --------------------------------------------------------------------------- one scenario
def _disturbance_table(raw: dict | None, speed_rad_s: float) -> dict | None:
    """The normalised ``[disturbance]`` of a section config at ``speed_rad_s`` (None if absent
    or not a scenario disturbance)."""
    from ..config import validate_scenario_spec

    if not isinstance(raw, dict) or not isinstance(raw.get("disturbance"), dict):
        return None
    try:
        return validate_scenario_spec({"disturbance": copy.deepcopy(raw["disturbance"]),
                                       "reference": {"speed_rad_s": speed_rad_s}})["disturbance"]
    except ConfigError:
        return None


def _scale_entries(entries, field: str, factor: float):
    if isinstance(entries, dict):
        entries = [entries]
    return [{**e, field: e[field] * factor} if isinstance(e, dict) and field in e else e
            for e in entries or []]


def _scaled_table(dist: dict, factor: float, which: str) -> dict:
    """A ``[disturbance]`` table with the sheet torques and/or sine amplitudes times
    ``factor`` (as :func:`edcjax.calibration.scaled_disturbance` does to the built one)."""
    dist = copy.deepcopy(dist)
    if which in ("sheets", "all") and "sheets" in dist:
        dist["sheets"] = _scale_entries(dist["sheets"], "torque_Nm", factor)
    if which in ("sines", "all") and "sine" in dist:
        dist["sine"] = _scale_entries(dist["sine"], "amplitude_Nm", factor)
    return dist


def _calibration_of(sec: dict, view: _SectionOutput) -> dict:
    cal = sec["cfg"]["calibration"]
    key = "sheet_scale_factor" if cal["scale"] == "sheets" else f"{cal['scale']}_scale_factor"
    speed = sec["cfg"]["spec"]["reference"]["speed_rad_s"]
    return {"section": sec["name"], "factor": float(view.values[key]), "which": cal["scale"],
            "speed_rad_s": speed, "disturbance": _disturbance_table(sec["raw"], speed)}


def _calibrated_section(sec: dict, calib: dict | None) -> dict:
    """``sec`` on the calibrated disturbance if its ``[disturbance]`` is the one the
    calibration scaled (the paper's one scenario); else ``sec`` unchanged."""
    if calib is None or sec["name"] == calib["section"] or calib["disturbance"] is None:
        return sec
    if _disturbance_table(sec["raw"], calib["speed_rad_s"]) != calib["disturbance"]:
        return sec
    raw = {**sec["raw"], "disturbance": _scaled_table(sec["raw"]["disturbance"], calib["factor"],
                                                      calib["which"])}
    cfg = _validate_section(raw, sec["kind"], sec["limits"], f"section {sec['name']!r}", sec["config"])
    return {**sec, "raw": raw, "cfg": cfg, "calibrated_by": calib}


def _meta(sec: dict, source: str | None = None) -> str:
    line = f"*Section `{sec['name']}`: `kind = \"{sec['kind']}\"`, {sec['config']}."
    if sec["name"] == source:
        line += (" Its calibrated disturbance is the scenario of every later section with the same "
                 "`[disturbance]` (`[scenario] calibration_from` of the paper config).")
    calib = sec.get("calibrated_by")
    if calib is not None:
        line += (f" Disturbance: the paper scenario as calibrated in section `{calib['section']}` "
                 f"({calib['which']} torque × {calib['factor']:.6g}), not the unscaled one of the file.")
    return line + "*"


def _nominal_rows(sec: dict, view: _SectionOutput, fast: bool) -> list[dict]:
    """The event-driven run(s) of a section on its nominal scenario (no delay, clean
    encoder): the deviation with what defines it (spec, window in pulses, sub-steps)."""
    from ..config import window_sizes

    cfg, kind, v, tables = sec["cfg"], sec["kind"], view.values, view.tables
    rows = []

    def row(spec, ctrl, dev, n, settle, substeps, note):
        speed, ppr = spec["reference"]["speed_rad_s"], spec["encoder"]["ppr"]
        f_p = speed * ppr / (2 * math.pi)
        rows.append({"section": sec["name"], "kind": kind, "speed_rad_s": speed, "ppr": ppr,
                     "deviation_rad": None if dev is None else float(dev),
                     "settle_pulses": int(settle), "print_pulses": int(n - settle),
                     "settle_s": settle / f_p, "print_s": (n - settle) / f_p, "substeps": int(substeps),
                     "_spec": {"motor": spec["motor"], "controller": ctrl, "disturbance": spec["disturbance"]},
                     "run": note})

    if kind == "compare":
        spec, cal = cfg["spec"], cfg["calibration"]
        ppr, speed = spec["encoder"]["ppr"], spec["reference"]["speed_rad_s"]
        n, settle = window_sizes(speed, print_s=v["print_s"], settle_s=v["settle_s"], ppr=ppr)
        dist = spec["disturbance"]
        if cal["enabled"]:
            c = _calibration_of(sec, view)
            dist = _disturbance_table({"disturbance": _scaled_table(sec["raw"]["disturbance"],
                                                                    c["factor"], c["which"])}, speed)
        row({**spec, "disturbance": dist}, spec["controller"], v.get(f"edc_{ppr}ppr_deviation_rad"), n, settle,
            cfg["simulation"]["substeps"], "event-driven run of the comparison (fig. 7)")
    elif kind == "delay-sweep" and "delay_sweep" in tables:
        frame = tables["delay_sweep"]
        for spec in cfg["specs"]:
            w = spec["reference"]["speed_rad_s"]
            hit = frame[(frame["speed_rad_s"] == w) & (frame["delay_s"] == 0.0)]
            win = v.get(f"window_at_{w:g}")
            if len(hit) and win:
                row(spec, {**spec["controller"], "delay_s": 0.0}, hit["deviation_rad"].iloc[0],
                    win["n_updates"], win["settle_updates"], spec["simulation"]["substeps"], "τ = 0 of the sweep")
    elif kind == "cpu-load" and "cpu_load" in tables:
        frame = tables["cpu_load"]
        real = cfg["cpu_load"]["edc"]["realisation"]
        for w, spec in zip(cfg["cpu_load"]["table_speeds_rad_s"], cfg["specs"], strict=True):
            hit = frame[frame["speed_rad_s"] == w]
            if len(hit) and "edc_sim_window_pulses" in frame:
                h = hit.iloc[0]
                row(spec, {**spec["controller"], "realisation": real}, h["edc_sim_deviation_rad"],
                    int(h["edc_sim_settle_pulses"] + h["edc_sim_window_pulses"]), int(h["edc_sim_settle_pulses"]),
                    cfg["simulation"]["substeps"], "the rate simulation at this speed")
    elif kind == "encoder-errors" and "encoder_errors" in tables:
        from . import encoder_errors

        frame, sim, spec = tables["encoder_errors"], cfg["simulation"], cfg["spec"]
        print_s, settle_s = sim["print_s"], sim["settle_s"]
        if fast:  # as encoder_errors._fast
            print_s = min(print_s, getattr(encoder_errors, "FAST_PRINT_S", print_s))
            settle_s = min(settle_s, getattr(encoder_errors, "FAST_SETTLE_S", settle_s))
        need = {"controller", "ppr", "case", "deviation_rad"}
        if need <= set(frame.columns):
            for ppr in cfg["encoder_errors"]["pprs"]:
                # the job labels its rows "event-driven <controller type>"
                hit = frame[frame["controller"].astype(str).str.startswith("event-driven") & (frame["ppr"] == ppr)
                            & (frame["case"] == "clean")]
                if len(hit):
                    n, settle = window_sizes(spec["reference"]["speed_rad_s"], print_s=print_s,
                                             settle_s=settle_s, ppr=ppr)
                    ctrl = dict(spec["controller"])
                    if cfg["encoder_errors"].get("scale_kd_with_ppr") and ppr != 1 and "kd" in ctrl:
                        ctrl["kd"] = ctrl["kd"] * ppr  # as the job runs it: the same derivative per radian
                    row({**spec, "encoder": {"ppr": ppr}}, ctrl, hit["deviation_rad"].iloc[0],
                        n, settle, _ENCODER_EDC_SUBSTEPS, "clean encoder")
    return rows


def _flat(d, prefix=""):
    if isinstance(d, dict):
        out = {}
        for k, x in d.items():
            out.update(_flat(x, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(d, list):
        out = {}
        for i, x in enumerate(d):
            out.update(_flat(x, f"{prefix}[{i}]"))
        return out or {prefix: "[]"}
    return {prefix: d}


def _differences(ref: dict, row: dict) -> list[str]:
    """What defines ``row``'s number differently from ``ref``'s: window, sub-steps, spec keys."""
    diffs = []
    for key, label in (("settle_pulses", "settling"), ("print_pulses", "printing")):
        if row[key] != ref[key]:
            diffs.append(f"{label} {row[key.replace('pulses', 's')]:.3g} s ({row[key]} pulses) "
                         f"instead of {ref[key.replace('pulses', 's')]:.3g} s ({ref[key]})")
    if row["substeps"] != ref["substeps"]:
        diffs.append(f"{row['substeps']} RK4 sub-steps per pulse instead of {ref['substeps']}")
    a, b = _flat(ref["_spec"]), _flat(row["_spec"])
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            diffs.append(f"{k} = {b.get(k)!r} instead of {a.get(k)!r}")
    return diffs


def scenario_table(rows: list[dict], reference: str | None) -> pd.DataFrame | None:
    """The 388 rad/s (the reference section's speed and PPR) event-driven deviation of
    every section that computes it, with the differences in what defines it."""
    import pandas as pd

    ref = next((r for r in rows if r["section"] == reference), None)
    if ref is None:
        ref = next((r for r in rows if r["kind"] == "compare"), None)
    if ref is None or ref["deviation_rad"] is None:
        return None
    out = []
    for r in rows:
        if r["speed_rad_s"] != ref["speed_rad_s"] or r["ppr"] != ref["ppr"] or r["deviation_rad"] is None:
            continue
        diffs = [] if r is ref else _differences(ref, r)
        rel = r["deviation_rad"] / ref["deviation_rad"] - 1.0
        out.append({"section": r["section"], "kind": r["kind"], "run": r["run"],
                    "speed_rad_s": r["speed_rad_s"], "ppr": r["ppr"], "deviation_rad": r["deviation_rad"],
                    "vs_reference": rel,
                    "settle_s": r["settle_s"], "print_s": r["print_s"], "settle_pulses": r["settle_pulses"],
                    "print_pulses": r["print_pulses"], "substeps": r["substeps"],
                    "differences": "reference" if r is ref else ("; ".join(diffs) or "none"),
                    "consistent": bool(diffs or abs(rel) <= SAME_NUMBER_RTOL)})
    return pd.DataFrame(out)


# --------------------------------------------------------------------------- the job
def run(cfg: dict, out, *, fast: bool = False) -> None:
    from ..progress import track
    from . import job_module

    if isinstance(out, Output):  # the manifest records (and hashes) every section's resolved config
        out.resolved = resolved_record(cfg)
    values: dict[str, dict[str, Any]] = {}
    views: list[tuple[dict, _SectionOutput]] = []
    calib = None
    nominal: list[dict] = []
    for sec in track(cfg["sections"], "paper", unit="section", label=lambda s: s["name"], log_each=True):
        sec = _calibrated_section(sec, calib)
        view = _SectionOutput(out, sec["name"], _meta(sec, cfg.get("calibration_from")))
        job_module(sec["kind"]).run(sec["cfg"], view, fast=fast)
        view._ensure_heading()
        views.append((sec, view))
        if sec["name"] == cfg.get("calibration_from"):
            calib = _calibration_of(sec, view)
        if sec.get("calibrated_by"):
            view.value("scenario_scale_factor", sec["calibrated_by"]["factor"])
        nominal += _nominal_rows(sec, view, fast)
        # The claims read the first section of each kind (a later one is extra material).
        vals = dict(view.values, _tables=view.tables)
        if sec["kind"] == "compare":
            vals["_calibrated"] = bool(sec["cfg"]["calibration"]["enabled"])
        values.setdefault(sec["kind"], vals)

    scen = scenario_table(nominal, cfg.get("calibration_from"))
    scen_heading = None
    if scen is not None and len(scen):
        ref = scen.iloc[0]
        scen_heading = f"The {ref['speed_rad_s']:g} rad/s event-driven scenario in every section"
        same = scen[scen["differences"] == "none"]
        bad = scen[~scen["consistent"]]
        out.text(
            f"## {scen_heading}\n\n"
            f"Every section of this report that runs the event-driven controller ({int(ref['ppr'])} PPR, no delay, "
            f"clean encoder) on the paper scenario at {ref['speed_rad_s']:g} rad/s, with the deviation it gets "
            f"and what defines that number. The reference is section `{ref['section']}` (the paper's "
            f"experiment: {ref['settle_s']:.3g} s of settling, then {ref['print_s']:.3g} s of printing"
            f"{', shortened by --fast' if fast else ''}). A section with the same scenario, window and "
            f"sub-steps must give the same number (relative tolerance {SAME_NUMBER_RTOL:g}); "
            f"where it does not, the differences column says what it runs instead.\n\n"
            + (f"Same scenario, same number: {', '.join(f'`{s}`' for s in same['section'])}. " if len(same) else "")
            + (f"**Inconsistent** (same definition, another number): {', '.join(bad['section'])}."
               if len(bad) else "")
        )
        out.table("scenario_consistency", scen,
                  "The reference section's event-driven scenario as every section runs it: deviation "
                  "max |e_θ − mean e_θ| over the printing window, relative difference to the reference, "
                  "the window (settling, then printing; pulses at ω·PPR/2π) and what differs.")
        for _, r in scen.iterrows():
            out.value(f"scenario.{r['section']}.deviation_rad", float(r["deviation_rad"]))
            out.value(f"scenario.{r['section']}.differences", r["differences"])

    claims = claims_table(values)
    out.text("## Claims, with notes\n\n" + _vocabulary_markdown())
    out.table(
        "claims",
        claims,
        "Each claim of the paper and the lecture beside the value computed by this run. "
        "`agrees` is one of " + " / ".join(VERDICTS) + " (above); the note gives the reason.",
    )
    counts = {k: int((claims["agrees"] == k).sum()) for k in VERDICTS}
    out.value("claims.n_rows", len(claims))
    out.value("claims.n_agree", counts["yes"])  # `calibrated` is not an agreement
    out.value("claims.verdict_counts", counts)
    _summary(out, claims, counts, views, scen_heading)


def resolved_record(cfg: dict) -> dict:
    """What the manifest records of a paper config: every section's file, its config as
    read and as resolved by its job (defaults filled in), and the scenario rule."""
    return {"title": cfg["title"], "calibration_from": cfg.get("calibration_from"),
            "sections": [{"name": s["name"], "kind": s["kind"], "config": s["config"], "raw": s["raw"],
                          "limits": s["limits"], "resolved": s["cfg"]} for s in cfg["sections"]]}


def _vocabulary_markdown() -> str:
    return "Verdicts (`agrees`):\n\n" + "\n".join(f"- **{k}**: {v}." for k, v in VERDICTS.items()) + "\n"


def _summary(out, claims, counts, views, scen_heading) -> None:
    """The one-screen summary at the top of report.md: claims, verdicts, links."""
    from ..output import _frame_to_markdown, heading_anchors

    doc = "## Summary\n" + "\n".join(out.sections)
    level2 = [(text, anchor) for level, text, anchor in heading_anchors(doc) if level == 2]
    anchors = dict(level2[::-1])  # the first heading of a text wins

    def link(text):
        return f"[{text}](#{anchors[text]})" if text in anchors else text

    compact = claims[["claim", "paper_value", "edcjax_value", "unit", "agrees"]].rename(
        columns={"paper_value": "paper", "edcjax_value": "edcjax", "agrees": "verdict"})
    counted = " · ".join(f"{n} {k}" for k, n in counts.items())
    sections = " · ".join(link(v.heading) for _, v in views if v.heading)
    extra = " · ".join(link(h) for h in (scen_heading, "Claims, with notes") if h)
    out.front_text(
        "## Summary\n\n"
        f"{len(claims)} claims of the paper and the lecture: **{counted}**. "
        f"Agreements counted: {counts['yes']} (`calibrated` is not one).\n\n"
        + _frame_to_markdown(compact)
        + "\nVerdicts: " + "; ".join(f"**{k}**: {v}" for k, v in VERDICT_SHORT.items())
        + f". Units, reasons and the full wording: {link('Claims, with notes')}.\n\n"
        f"**Sections:** {sections}\n\n" + (f"**Across sections:** {extra}\n" if extra else "")
    )


def _get(values, kind, key):
    v = values.get(kind, {}).get(key)
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def _row(claim_id, source, claim, paper_value, edcjax_value, unit, agrees, note=""):
    if edcjax_value is None:
        edcjax_value, agrees = "", "not computed"
        note = note or "the section that computes it is not in this run"
    if paper_value is None:  # read from a section that did not run
        paper_value = ""
    return dict(claim_id=claim_id, source=source, claim=claim, paper_value=paper_value,
                edcjax_value=edcjax_value, unit=unit, agrees=agrees, note=note)


def _fmt(x, nd=4):
    return None if x is None else (f"{x:.{nd}g}" if isinstance(x, float) else str(x))


def _slot_errors_row(enc) -> dict:
    """The ``slot_errors_1ppr`` claim (paper §3.2) from the encoder-errors section's values.

    "yes" needs both halves of the contrast: at 1 PPR the slot errors change neither the
    deviation nor the measured pulse interval nor the voltage ripple (ratios within 1e-9 of 1:
    numerical precision; the slot path integrates on its own θ grid, measured differences
    ≤ 1.1e-12 relative), and at 12 PPR they raise the RMS of the measured pulse-interval
    error (the D term's input) by more than the section's criterion (√2: more slot power
    than disturbance power in it). 1 PPR changed: "no"; 1 PPR unchanged but no 12 PPR contrast: "partly".
    """
    r1, i1, u1 = (enc(f"edc_1ppr_{k}_vs_clean") for k in ("deviation", "interval_error_rms", "u_step_rms"))
    d12, i12, u12 = (enc(f"edc_12ppr_{k}_vs_clean") for k in ("deviation", "interval_error_rms", "u_step_rms"))
    crit = enc("interval_ratio_criterion")
    vals = (r1, i1, u1, d12, i12, u12, crit)
    value = verdict = None
    note = ""
    if all(v is not None for v in vals):
        value = f"1 PPR: deviation ×{r1:.12g}; 12 PPR: interval-error RMS ×{i12:.4g}"
        one_unchanged = all(abs(v - 1) < 1e-9 for v in (r1, i1, u1))
        twelve_worse = i12 > crit
        verdict = "yes" if one_unchanged and twelve_worse else ("partly" if one_unchanged else "no")
        note = (f"1 PPR: deviation, measured-interval RMS and voltage-step RMS ratios "
                f"{r1:.12g}, {i1:.12g}, {u1:.12g} (unchanged: within 1e-9 of 1"
                f"{'' if one_unchanged else ', NOT met'}); 12 PPR (K_d·PPR): measured pulse-interval "
                f"error RMS ×{i12:.4g} (criterion > {crit:.4g}{'' if twelve_worse else ', NOT met'}), "
                f"voltage pulse-to-pulse step RMS ×{u12:.4g}, but the true deviation ×{d12:.6g}: at this "
                "loop bandwidth the slot pattern (12 × the rotation frequency) reaches the measurement and the "
                "voltage, not the print")
    return _row("slot_errors_1ppr", "paper §3.2",
                "with 1 PPR, inaccurate slot positions no longer matter (same slot every revolution)",
                "unchanged at 1 PPR (worse at 12 PPR)", value,
                "with slot errors / without (event-driven H_c2)", verdict, note)


def _tuning_parameter_counts(tables) -> tuple[int | None, int | None]:
    """(event-driven, baseline) tuning-parameter counts from the comparison table."""
    for frame in tables.values():
        cols = [c for c in frame.columns if "tuning" in str(c)]
        if cols:
            col = cols[0]
            names = frame.iloc[:, 0].astype(str).str.lower()
            edc = frame.loc[names.str.contains("event"), col]
            base = frame.loc[names.str.contains("observer|baseline"), col]
            if len(edc) and len(base):
                return int(edc.iloc[0]), int(base.iloc[0])
    return None, None


def claims_table(values: dict[str, dict[str, Any]]) -> pd.DataFrame:
    """Build the claims table from the values the sections recorded (never typed in)."""
    import pandas as pd

    rows = []
    lin = lambda k: _get(values, "linear", k)  # noqa: E731
    rho200, rho300 = lin("spectral_radius.Hc1.200rad_s"), lin("spectral_radius.Hc1.300rad_s")
    rows.append(_row("hc1_unstable_200", "paper fig. 2", "H_c1 (Kp=1, Kd=12) is unstable at 200 rad/s at gain 1",
                     "unstable (ρ > 1)", _fmt(rho200), "spectral radius",
                     None if rho200 is None else ("yes" if rho200 > 1 else "no")))
    rows.append(_row("hc1_stable_300", "paper fig. 2", "H_c1 is unstable only at 200 rad/s (300 rad/s stable)",
                     "stable (ρ < 1)", _fmt(rho300), "spectral radius",
                     None if rho300 is None else ("yes" if rho300 < 1 else "no"),
                     "" if rho300 is None or rho300 < 1 else
                     "under the docs/modelling.md §3 unit reconstruction H_c1 is also unstable at 300 rad/s"))
    hc2 = [lin(f"spectral_radius.Hc2.{w}rad_s") for w in (200, 300, 400, 500)]
    hc2_max = None if any(v is None for v in hc2) else max(hc2)
    rows.append(_row("hc2_stable_200_500", "paper fig. 3", "H_c2 (Kp=1, Kd=12) is stable over 200–500 rad/s",
                     "stable (ρ < 1)", _fmt(hc2_max), "max spectral radius at 200/300/400/500 rad/s",
                     None if hc2_max is None else ("yes" if hc2_max < 1 else "no")))
    s8 = lin("sensitivity.Hc2.magnitude_at_probe")
    rows.append(_row("attenuation_8e-3", "paper §3.1, fig. 5",
                     "the main disturbance component at 8.0e-3 rad⁻¹ is attenuated at 388 rad/s",
                     "|S| < 1", _fmt(s8), "|S| at 8.0e-3 rad/rad",
                     None if s8 is None else ("yes" if s8 < 1 else "no")))
    bw = lin("sensitivity.Hc2.crossover_unity")
    rows.append(_row("bandwidth_0.01", "paper fig. 5", "spatial frequencies up to 0.01 rad⁻¹ are attenuated",
                     0.01, _fmt(bw), "rad/rad (|S| = 1 crossing)",
                     None if bw is None else ("partly" if bw >= 0.01 else "no"),
                     "" if bw is None else
                     f"|S| < 1 up to {bw:.4g} rad/rad: 0.01 is attenuated, but the crossing is "
                     f"{bw / 0.01:.2g}× the paper's figure (axis read as rad/rad, docs/modelling.md §3)"))
    cmp_ = lambda k: _get(values, "compare", k)  # noqa: E731
    calibrated = bool(values.get("compare", {}).get("_calibrated"))
    for who, key, label in (("edc", "edc_1ppr_deviation_rad", "event-driven (1 PPR, H_c2)"),
                            ("baseline", "baseline_12ppr_deviation_rad", "observer-based (12 PPR, 250 Hz)")):
        dev = cmp_(key)
        verdict = None if dev is None else ("yes" if abs(dev - 0.15) <= 0.05 else "no")
        if who == "edc" and calibrated and verdict is not None:
            # The disturbance was scaled until this deviation was 0.15 rad: no evidence.
            verdict = "calibrated"
        rows.append(_row(f"deviation_{who}", "paper §4, figs 6–7",
                         f"deviation of the {label} controller is about 0.15 rad", 0.15, _fmt(dev), "rad",
                         verdict,
                         ("the disturbance (sheet torque) is calibrated so that this deviation is 0.15 rad "
                          "(compare section), so it agrees by construction; the baseline runs on the same "
                          "disturbance, untuned for it" if calibrated else
                          "uncalibrated disturbance; agreement band ±0.05 rad") if who == "edc" else
                         "same disturbance as the event-driven run; agreement band ±0.05 rad"))
    e, b = cmp_("edc_1ppr_deviation_rad"), cmp_("baseline_12ppr_deviation_rad")
    both = None if e is None or b is None else max(e, b)
    rows.append(_row("both_within_spec", "paper §4", "both controllers stay within the 0.25 rad spec", 0.25,
                     _fmt(both), "rad (larger of the two deviations)",
                     None if both is None else ("yes" if both <= 0.25 else "no"),
                     "the event-driven deviation is 0.15 rad by calibration; the baseline's is a result"
                     if calibrated else ""))
    re_, rb = cmp_("edc_1ppr_update_rate_Hz"), cmp_("baseline_12ppr_update_rate_Hz")
    rows.append(_row("update_rate", "paper §4", "average update rate ≈ 62 Hz (event-driven) against 250 Hz",
                     "62 / 250", None if re_ is None or rb is None else f"{re_:.4g} / {rb:.4g}", "Hz",
                     None if re_ is None or rb is None else
                     ("yes" if abs(re_ - 62) < 1.0 and abs(rb - 250) < 1e-6 else "no")))
    cpu = lambda k: _get(values, "cpu-load", k)  # noqa: E731
    ratio = cpu("ratio_at_388")
    rows.append(_row("cpu_factor_5", "paper §5", "the event-driven controller needs 5× less CPU", 5.0,
                     _fmt(ratio), "baseline load / event-driven load at 388 rad/s",
                     None if ratio is None else ("yes" if abs(ratio - 5) <= 1.0 else "no"),
                     "depends on the processor cost model (see the cpu-load section); update rates "
                     "alone give 250/61.75 = 4.05"))
    ne, nb = _tuning_parameter_counts(values.get("compare", {}).get("_tables", {}))
    rows.append(_row("tuning_parameters", "paper §5", "2 tuning parameters instead of 4", "2 / 4",
                     None if ne is None or nb is None else f"{ne} / {nb}", "count",
                     None if ne is None or nb is None else ("yes" if (ne, nb) == (2, 4) else "no")))
    for key, claim, paper in (
        ("lecture_pid_direct_before",
         "direct form of the PID example: 8 multiplications and 7 additions before the output", "8 / 7"),
        ("lecture_pid_state_space_before",
         "state-space form: 2 multiplications and 2 additions before the output", "2 / 2"),
        ("lecture_pid_state_space_after",
         "state-space form: 8 multiplications and 5 additions after the output", "8 / 5"),
    ):
        stem, when = key.rsplit("_", 1)
        m, a = cpu(f"{stem}_mul_{when}"), cpu(f"{stem}_add_{when}")
        rows.append(_row(key, "lecture §6.3.9–6.3.10", claim, paper,
                         None if m is None or a is None else f"{m} / {a}", "mul / add",
                         None if m is None or a is None else ("yes" if f"{m} / {a}" == paper else "no")))
    enc = lambda k: _get(values, "encoder-errors", k)  # noqa: E731
    rows.append(_slot_errors_row(enc))
    pwm = lambda k: _get(values, "pwm", k)  # noqa: E731
    rule = pwm("rule_f_pwm_Hz")
    above, below = pwm("rule_10T_holds_above"), pwm("rule_10T_fails_below")
    knees = {m: pwm(f"knee_fast_enough_f_pwm_Hz_{m}") for m in ("bipolar", "unipolar")}
    x_tol, y_frac = pwm("rule_10T_deviation_tolerance"), pwm("rule_10T_ripple_fraction")
    graded = None not in (rule, above, below, x_tol, y_frac)
    rows.append(_row("pwm_rule_10T", "lecture §6.4.4", "PWM period rule of thumb 10T < τ_e = L/R",
                     None if rule is None else f"f_pwm > {rule:.4g} Hz",
                     None if not graded else "fast enough from " + ", ".join(
                         f"{m} {'none swept' if k is None else f'{k:.4g} Hz'}" for m, k in knees.items()),
                     "Hz (switched model vs its small-ripple limit, both drive modes)",
                     None if not graded else ("yes" if above and below else "partly" if above else "no"),
                     "" if not graded else
                     f"an f_pwm is fast enough when the switched deviation is within {x_tol:.0%} of the small-"
                     f"ripple limit's (one current direction per period, no DCM) and the current ripple below "
                     f"{y_frac:.0%} of its T → ∞ plateau (pwm section); the rule "
                     f"holds if every swept f_pwm ≥ 10 R/L is fast enough (here: {above}) and some f_pwm below "
                     f"is not ({below}); partly if it is fast enough below as well"))
    return pd.DataFrame(rows)
