"""``kind = "paper"``: the main job. Reproduce the paper and the lecture in one report.

``experiments/paper.toml`` lists *sections*, each an ordinary experiment config of another
kind (linear analysis, the side-by-side comparison, the CPU-load model, the delay sweep),
given by path relative to paper.toml. Every section is validated before anything runs,
then run into one output directory with its tables and figures prefixed by the section
name; the files a section writes itself (a trace, Monte Carlo chunks and per-scenario
tables) go under ``sections/NAME/``. A ``[limits]`` table applies to every section; a
section's own ``[limits]`` to that section. Finally ``tables/claims.csv`` puts each claim of the
paper and the lecture beside the
value this run computed, with a verdict and the reason where they disagree.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd

from ..config import Checker, ConfigError, load_toml, set_limits, validate_limits
from ..output import Output

SECTION_KINDS = ("linear", "compare", "cpu-load", "delay-sweep", "simulate", "pwm", "encoder-errors",
                 "montecarlo", "tune", "worstcase")


class _SectionOutput:
    """A view of the shared Output that prefixes names and keeps the section's values.

    Tables and figures go to the shared ``tables/`` and ``figures/`` with the section name
    as prefix; every file a section writes itself (a trace, Monte Carlo chunks, the
    per-scenario table) goes under ``sections/NAME/``, so two sections of the same kind
    never overwrite each other.
    """

    def __init__(self, out: Output, prefix: str):
        self._out, self.prefix, self.values, self.tables = out, prefix, {}, {}
        self.root = out.root / "sections" / prefix
        (self.root / "tables").mkdir(parents=True, exist_ok=True)

    def text(self, markdown: str) -> None:
        self._out.text(markdown)

    def table(self, name, frame, caption, **kw):
        self.tables[name] = frame
        return self._out.table(f"{self.prefix}_{name}", frame, caption, **kw)

    def figure(self, name, fig, caption, **kw):
        return self._out.figure(f"{self.prefix}_{name}", fig, caption, **kw)

    def value(self, key, value) -> None:
        self.values[key] = value
        self._out.value(f"{self.prefix}.{key}", value)


def validate(config: dict, *, source_path: str | None = None) -> dict:
    from . import job_module

    top = Checker(config, "")
    top.str("kind")
    title = top.str("title", "edcjax: reproduction of Sandee et al. and KTH lecture 6")
    sections = top.tables("section")
    top.reject_unknown()
    if not sections:
        raise ConfigError("section", "at least one [[section]] is required")
    base = Path(source_path).parent if source_path else Path.cwd()
    out = []
    names = set()
    for i, sec in enumerate(sections):
        c = Checker(sec, f"section[{i}]")
        name = c.str("name", required=True)
        path = c.str("config", required=True)
        c.reject_unknown()
        if not name.isidentifier():
            raise ConfigError(c.key("name"), f"must be an identifier (letters, digits, _), got {name!r}")
        if name in names:
            raise ConfigError(c.key("name"), f"duplicate section name {name!r}")
        names.add(name)
        sub_path = (base / path).resolve()
        try:
            sub = load_toml(sub_path)
        except ConfigError as exc:
            raise ConfigError(c.key("config"), str(exc)) from None
        kind = sub.get("kind")
        if kind not in SECTION_KINDS:
            raise ConfigError(c.key("config"), f"{path}: kind must be one of {list(SECTION_KINDS)}, got {kind!r}")
        try:
            # A section's own [limits] apply to it; otherwise the paper's (set by the CLI).
            own = validate_limits(sub) if "limits" in sub else None
            saved = set_limits(own) if own is not None else None
            try:
                sub_cfg = job_module(kind).validate(sub)
            finally:
                if saved is not None:
                    set_limits(saved)
        except ConfigError as exc:
            raise ConfigError(c.key("config"), f"{path}: {exc}") from None
        out.append({"name": name, "kind": kind, "path": str(sub_path), "cfg": sub_cfg, "raw": sub})
    return {"title": title, "sections": out}


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    from . import job_module

    from tqdm.auto import tqdm

    values: dict[str, dict[str, Any]] = {}
    bar = tqdm(cfg["sections"], desc="edcjax paper", unit="section", disable=None)
    for sec in bar:
        bar.set_postfix_str(sec["name"])
        out.text(f"## {sec['name']} (`{sec['kind']}`, {Path(sec['path']).name})\n")
        view = _SectionOutput(out, sec["name"])
        job_module(sec["kind"]).run(sec["cfg"], view, fast=fast)
        # The claims read the first section of each kind (a later one is extra material).
        values.setdefault(sec["kind"], dict(view.values, _tables=view.tables))
    claims = claims_table(values)
    out.text("## Claims\n")
    out.table(
        "claims",
        claims,
        "Each claim of the paper and the lecture beside the value computed by this run. "
        "`agrees` is yes / partly / no / not computed; the note gives the reason.",
    )
    out.value("claims.n_rows", len(claims))
    out.value("claims.n_agree", int((claims["agrees"] == "yes").sum()))


def _get(values, kind, key):
    v = values.get(kind, {}).get(key)
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def _row(claim_id, source, claim, paper_value, edcjax_value, unit, agrees, note=""):
    if edcjax_value is None:
        edcjax_value, agrees = "", "not computed"
        note = note or "the section that computes it is not in this run"
    return dict(claim_id=claim_id, source=source, claim=claim, paper_value=paper_value,
                edcjax_value=edcjax_value, unit=unit, agrees=agrees, note=note)


def _fmt(x, nd=4):
    return None if x is None else (f"{x:.{nd}g}" if isinstance(x, float) else str(x))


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
                     "under the DESIGN §3 unit reconstruction H_c1 is also unstable at 300 rad/s"))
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
                     f"{bw / 0.01:.2g}× the paper's figure (axis read as rad/rad, DESIGN §3)"))
    cmp_ = lambda k: _get(values, "compare", k)  # noqa: E731
    for who, key, label in (("edc", "edc_1ppr_deviation_rad", "event-driven (1 PPR, H_c2)"),
                            ("baseline", "baseline_12ppr_deviation_rad", "observer-based (12 PPR, 250 Hz)")):
        dev = cmp_(key)
        rows.append(_row(f"deviation_{who}", "paper §4, figs 6–7",
                         f"deviation of the {label} controller is about 0.15 rad", 0.15, _fmt(dev), "rad",
                         None if dev is None else ("yes" if abs(dev - 0.15) <= 0.05 else "no"),
                         "the disturbance is calibrated so that the event-driven deviation is ≈ 0.15 rad; "
                         "the baseline runs on the same disturbance, untuned for it" if who == "edc" else
                         "same disturbance as the event-driven run; agreement band ±0.05 rad"))
    e, b = cmp_("edc_1ppr_deviation_rad"), cmp_("baseline_12ppr_deviation_rad")
    both = None if e is None or b is None else max(e, b)
    rows.append(_row("both_within_spec", "paper §4", "both controllers stay within the 0.25 rad spec", 0.25,
                     _fmt(both), "rad (larger of the two deviations)",
                     None if both is None else ("yes" if both <= 0.25 else "no")))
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
    r1, r12 = enc("edc_1ppr_deviation_vs_clean"), enc("edc_12ppr_deviation_vs_clean")
    rows.append(_row("slot_errors_1ppr", "paper §3.2",
                     "with 1 PPR, inaccurate slot positions no longer matter (same slot every revolution)",
                     "deviation unchanged", _fmt(r1, 12), "deviation with slot errors / without (1 PPR)",
                     None if r1 is None else ("yes" if abs(r1 - 1) < 1e-9 else "no"),
                     "" if r12 is None else
                     f"at 12 PPR the ratio is {r12:.6g}: the error shows in the measured position (a ±ε "
                     "ripple) but the loop barely passes it to the true position on this scenario"))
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
