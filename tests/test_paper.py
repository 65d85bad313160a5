"""The main job: experiments/paper.toml runs every section and writes the claims table."""

import copy
import json
import re
from pathlib import Path

import pandas as pd
import pytest

from edcjax.cli import main
from edcjax.config import apply_overrides, load_toml
from edcjax.jobs import paper
from edcjax.output import INLINE_MAX_ROWS, Output, config_hash, heading_anchors, manifest, run_identity

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper.toml"
TITLE = "edcjax paper, fast test run"


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["run", str(PAPER), "--out", str(out), "--fast", "--set", f"title={TITLE}"]) == 0
    return out


def _section_names():
    return [s["name"] for s in load_toml(PAPER)["section"]]


def test_claims_table_has_the_required_columns_and_rows(paper_run):
    claims = pd.read_csv(paper_run / "tables" / "claims.csv")
    assert list(claims.columns) == ["claim_id", "source", "claim", "paper_value", "edcjax_value",
                                    "unit", "agrees", "note"]
    assert len(claims) >= 10
    assert claims["claim_id"].is_unique
    computed = claims[claims["agrees"] != "not computed"]
    assert len(computed) >= 10 and computed["edcjax_value"].notna().all()
    # Disagreements carry a reason.
    assert (claims.loc[claims["agrees"].isin(["no", "partly"]), "note"].fillna("").str.len() > 0).all()


def test_claims_values_come_from_the_run(paper_run):
    summary = json.loads((paper_run / "summary.json").read_text())
    claims = pd.read_csv(paper_run / "tables" / "claims.csv").set_index("claim_id")
    assert float(claims.loc["hc1_unstable_200", "edcjax_value"]) == pytest.approx(
        summary["linear.spectral_radius.Hc1.200rad_s"], rel=1e-3)
    assert float(claims.loc["deviation_edc", "edcjax_value"]) == pytest.approx(
        summary["compare.edc_1ppr_deviation_rad"], rel=1e-3)
    assert float(claims.loc["cpu_factor_5", "edcjax_value"]) == pytest.approx(
        summary["cpu.ratio_at_388"], rel=1e-3)


def test_paper_report_links_the_paper_figures(paper_run):
    report = (paper_run / "report.md").read_text()
    for name in ("linear_root_locus_hc1", "linear_root_locus_hc2", "linear_sensitivity",
                 "compare_fig6_baseline", "compare_fig7_event_driven", "cpu_cpu_load_vs_speed"):
        assert (paper_run / "figures" / f"{name}.png").stat().st_size > 5_000
        assert f"figures/{name}.png" in report
    assert (paper_run / "tables" / "claims.md").exists()
    manifest = json.loads((paper_run / "manifest.json").read_text())
    assert manifest["kind"] == "paper" and manifest["x64"] is True


@pytest.mark.parametrize("text,expected", [
    ('kind = "paper"\n', "section: at least one"),
    ('kind = "paper"\n[[section]]\nname = "a"\nconfig = "missing.toml"\n', "section[0].config"),
    ('kind = "paper"\n[[section]]\nname = "a"\nconfig = "linear_paper.toml"\n'
     '[[section]]\nname = "a"\nconfig = "cpu_load.toml"\n', "duplicate section name"),
    ('kind = "paper"\n[[section]]\nname = "a"\nconfig = "linear_paper.toml"\nextra = 1\n',
     "section[0].extra: unknown key"),
    ('kind = "paper"\n[[section]]\nname = "a b"\nconfig = "linear_paper.toml"\n', "must be an identifier"),
    ('kind = "paper"\n[[section]]\nname = "a"\nconfig = "timing.toml"\nset = ["timing.batch"]\n',
     "section[0].set"),
    ('kind = "paper"\n[[section]]\nname = "a"\nconfig = "timing.toml"\nset = ["timing.batch=0"]\n',
     "timing.batch"),
])
def test_malformed_paper_config_exits_2(text, expected, tmp_path, capsys):
    cfg = ROOT / "experiments" / "_tmp_bad_paper.toml"
    cfg.write_text(text)
    try:
        code = main(["run", str(cfg), "--out", str(tmp_path / "o")])
    finally:
        cfg.unlink()
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and expected in err, err


def test_section_overrides_reach_the_section_config():
    """A [[section]]'s ``set`` is applied to its config as ``--set`` would be, before it is
    validated: the main job runs timing.toml at 16 draws per point, the file says 64."""
    cfg = load_toml(ROOT / "experiments" / "paper.toml")
    sections = {s["name"]: s for s in paper.validate(
        cfg, source_path=str(ROOT / "experiments" / "paper.toml"))["sections"]}
    assert load_toml(ROOT / "experiments" / "timing.toml")["timing"]["batch"] == 64
    assert sections["timing"]["raw"]["timing"]["batch"] == 16
    assert sections["timing"]["cfg"]["timing"]["batch"] == 16


def test_sections_of_one_kind_do_not_overwrite_each_other(tmp_path):
    """Two simulate sections (two traces) and two montecarlo sections (two chunk sets and
    per-scenario tables) each write under sections/NAME/."""
    exp = ROOT / "experiments"
    for name, speed in (("slow", 300.0), ("fast", 450.0)):
        text = (exp / "edc_388.toml").read_text().replace("speed_rad_s = 388.0", f"speed_rad_s = {speed}")
        (tmp_path / f"sim_{name}.toml").write_text(text)
    for seed in (1, 2):
        text = (exp / "robustness_smoke.toml").read_text().replace("seed = 1", f"seed = {seed}")
        text = text.replace("n_scenarios = 24", "n_scenarios = 8").replace("inject_stall_ids = [5]", "")
        text = text.replace('controllers = ["Hc2", "baseline"]', 'controllers = ["Hc2"]')
        (tmp_path / f"mc_{seed}.toml").write_text(text)
    (tmp_path / "paper.toml").write_text(
        'kind = "paper"\n'
        + "".join(f'[[section]]\nname = "{n}"\nconfig = "{f}"\n' for n, f in (
            ("sim_a", "sim_slow.toml"), ("sim_b", "sim_fast.toml"),
            ("mc_a", "mc_1.toml"), ("mc_b", "mc_2.toml"))))
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "paper.toml"), "--out", str(out), "--fast"]) == 0
    a = pd.read_csv(out / "sections" / "sim_a" / "trace.csv")
    b = pd.read_csv(out / "sections" / "sim_b" / "trace.csv")
    # ω_r is the speed of each section's own config.
    assert a["omega_rad_s"].mean() == pytest.approx(300.0, rel=0.05)
    assert b["omega_rad_s"].mean() == pytest.approx(450.0, rel=0.05)
    assert not (out / "trace.csv").exists()
    sa = pd.read_csv(out / "sections" / "mc_a" / "tables" / "scenarios.csv")
    sb = pd.read_csv(out / "sections" / "mc_b" / "tables" / "scenarios.csv")
    assert len(sa) == len(sb) == 8 and not sa["disturbance.load_Nm"].equals(sb["disturbance.load_Nm"])  # other seeds
    assert sorted(p.name for p in (out / "sections" / "mc_a" / "chunks").iterdir())
    assert (out / "sections" / "mc_b" / "chunks").is_dir()


# --------------------------------------------------------------------------- the report
def test_report_starts_with_a_summary_whose_links_work(paper_run):
    report = (paper_run / "report.md").read_text()
    claims = pd.read_csv(paper_run / "tables" / "claims.csv", keep_default_na=False)
    lines = report.splitlines()
    assert lines[0] == f"# {TITLE}"
    assert "**fast**" in lines[2] and "wall time" in lines[2] and "config hash" in lines[2]
    head = heading_anchors(report)
    assert [h[1] for h in head[:2]] == [TITLE, "Summary"]
    summary = report.split("\n## ", 2)[1]  # from "Summary" to the next level-2 heading
    assert len(summary.splitlines()) < 60  # one screen
    for claim, verdict in zip(claims["claim"], claims["agrees"], strict=True):
        assert re.search(re.escape(claim.replace("|", "\\|")) + r" \|.*\| " + re.escape(verdict) + r" \|",
                         summary), claim
    counts = claims["agrees"].value_counts()
    for verdict in paper.VERDICTS:
        assert f"{counts.get(verdict, 0)} {verdict}" in summary
    # Every in-page link (the summary's links to the sections) lands on a heading.
    anchors = {a for _, _, a in head}
    links = re.findall(r"\]\(#([^)]+)\)", report)
    assert len(links) >= len(_section_names()) and set(links) <= anchors


def test_one_level_2_heading_per_section(paper_run):
    report = (paper_run / "report.md").read_text()
    level2 = [text for level, text, _ in heading_anchors(report) if level == 2]
    # Summary, one per section, the scenario table, the claims; no doubled "## name (kind…)".
    assert len(level2) == len(_section_names()) + 3, level2
    assert level2[0] == "Summary" and level2[-1] == "Claims, with notes"
    for name in _section_names():
        assert f"*Section `{name}`:" in report
        assert not re.search(rf"^## {name} \(", report, re.M)


def test_long_tables_are_linked_not_inlined(paper_run):
    report = (paper_run / "report.md").read_text()
    long = []
    for csv in sorted((paper_run / "tables").glob("*.csv")):
        frame = pd.read_csv(csv)
        header = "| " + " | ".join(frame.columns) + " |"
        if len(frame) > INLINE_MAX_ROWS:
            long.append(csv.stem)
            assert f"**Table `{csv.stem}`** ({len(frame)} rows" in report
            assert f"(tables/{csv.stem}.csv)" in report and f"(tables/{csv.stem}.md)" in report
            assert header not in report, csv.stem
        else:
            assert f"**Table `{csv.stem}`** ([csv](tables/{csv.stem}.csv))" in report
    assert "delay_spectral_radius_curve" in long  # the ρ(τ) grid (100 rows with --fast)


def test_output_table_inline_threshold(tmp_path):
    out = Output(tmp_path, kind="simulate", config={})
    frame = pd.DataFrame({"a": range(3)})
    out.table("short", frame, "three rows", inline=3)
    out.table("long", frame, "three rows", inline=2)
    out.table("never", frame.head(1), "one row", inline=False)
    out.finish()
    report = (tmp_path / "report.md").read_text()
    assert report.count("| a |") == 1  # only "short" is shown
    assert "**Table `long`** (3 rows × 1 columns, not shown here" in report
    assert "**Table `never`** (1 rows" in report
    assert (tmp_path / "tables" / "long.md").read_text().count("\n| ") == 5  # header, rule, 3 rows


# --------------------------------------------------------------------------- verdicts
def test_calibrated_claim_has_its_own_verdict_and_is_not_counted(paper_run):
    claims = pd.read_csv(paper_run / "tables" / "claims.csv", keep_default_na=False).set_index("claim_id")
    summary = json.loads((paper_run / "summary.json").read_text())
    assert claims.loc["deviation_edc", "agrees"] == "calibrated"
    assert "calibrated" in claims.loc["deviation_edc", "note"]
    assert set(claims["agrees"]) <= set(paper.VERDICTS)
    assert summary["claims.n_agree"] == int((claims["agrees"] == "yes").sum())
    assert summary["claims.verdict_counts"]["calibrated"] >= 1
    assert sum(summary["claims.verdict_counts"].values()) == summary["claims.n_rows"] == len(claims)
    report = (paper_run / "report.md").read_text()
    for verdict in paper.VERDICTS:  # the vocabulary is explained
        assert f"- **{verdict}**: " in report


def test_uncalibrated_deviation_is_graded_normally():
    values = {"compare": {"edc_1ppr_deviation_rad": 0.151, "baseline_12ppr_deviation_rad": 0.3,
                          "_calibrated": False}}
    claims = paper.claims_table(values).set_index("claim_id")
    assert claims.loc["deviation_edc", "agrees"] == "yes"
    assert claims.loc["deviation_baseline", "agrees"] == "no"
    values["compare"]["_calibrated"] = True
    assert paper.claims_table(values).set_index("claim_id").loc["deviation_edc", "agrees"] == "calibrated"


# --------------------------------------------------------------------------- one scenario
def test_one_scenario_gives_one_number_in_every_section(paper_run):
    """The 388 rad/s event-driven nominal deviation of compare, delay (τ = 0), cpu (its
    388 rad/s run) and encoder (clean, 1 PPR): equal where nothing differs, and where it
    differs the difference is stated."""
    scen = pd.read_csv(paper_run / "tables" / "scenario_consistency.csv", keep_default_na=False)
    summary = json.loads((paper_run / "summary.json").read_text())
    ref = scen[scen["differences"] == "reference"]
    assert list(ref["section"]) == ["compare"]
    ref_dev = float(ref["deviation_rad"].iloc[0])
    assert ref_dev == pytest.approx(summary["compare.edc_1ppr_deviation_rad"], rel=1e-12)
    same = scen[scen["differences"] == "none"]
    # delay and cpu run the paper scenario on the calibrated disturbance, window and sub-steps.
    assert {"delay", "cpu"} <= set(same["section"])
    # Same equations by other code paths (a vmapped batch, the delay path at τ = 0): rounding only.
    assert same["deviation_rad"].to_numpy() == pytest.approx(ref_dev, rel=paper.SAME_NUMBER_RTOL)
    differs = scen[(scen["deviation_rad"] - ref_dev).abs() > paper.SAME_NUMBER_RTOL * ref_dev]
    assert not differs["differences"].isin(["none", ""]).any(), differs
    assert scen["consistent"].all()
    report = (paper_run / "report.md").read_text()
    for name in ("cpu", "delay"):  # the calibrated disturbance is stated in the section
        assert re.search(rf"\*Section `{name}`:.*calibrated in section `compare`", report)


def test_scenario_differences_name_window_and_keys():
    base = {"section": "a", "kind": "compare", "speed_rad_s": 388.0, "ppr": 1, "deviation_rad": 0.15,
            "settle_pulses": 124, "print_pulses": 309, "settle_s": 2.008, "print_s": 5.004, "substeps": 16,
            "_spec": {"motor": {"inertia_kgm2": 1.83e-4}, "controller": {"kd": 12.0},
                      "disturbance": {"sheets": [{"torque_Nm": 2e-3}]}}, "run": "x"}
    other = copy.deepcopy(base)
    other.update(section="b", kind="encoder-errors", print_pulses=124, print_s=2.008, deviation_rad=0.155)
    other["_spec"]["disturbance"]["sheets"][0]["torque_Nm"] = 2.1e-3
    same = copy.deepcopy(base)
    same.update(section="c", deviation_rad=0.15 * (1 + 1e-3))  # same definition, other number
    table = paper.scenario_table([base, other, same], "a").set_index("section")
    d = table.loc["b", "differences"]
    assert "printing 2.01 s (124 pulses) instead of 5 s (309)" in d
    assert "disturbance.sheets[0].torque_Nm = 0.0021 instead of 0.002" in d
    assert table.loc["b", "consistent"] and not table.loc["c", "consistent"]


# --------------------------------------------------------------------------- the manifest
def test_manifest_records_flags_overrides_and_every_section_resolved(paper_run):
    m = json.loads((paper_run / "manifest.json").read_text())
    assert m["fast"] is True and m["flags"] == {"fast": True}
    assert m["overrides"] == [f"title={TITLE}"] and m["config"]["title"] == TITLE
    secs = m["resolved"]["sections"]
    assert [s["name"] for s in secs] == _section_names()
    by_name = {s["name"]: s for s in secs}
    assert by_name["compare"]["resolved"]["simulation"]["print_s"] == 5.0  # the resolved config
    assert by_name["delay"]["resolved"]["specs"][0]["simulation"]["substeps"] == 16
    assert by_name["delay"]["raw"]["kind"] == "delay-sweep"  # and the file as read
    assert m["resolved"]["calibration_from"] == "compare"
    # The hash is that of what the manifest records: anyone can check it.
    assert m["config_hash"] == config_hash(run_identity(m["config"], resolved=m["resolved"],
                                                        flags=m["flags"], overrides=m["overrides"]))


def test_config_hash_covers_fast_overrides_and_section_configs():
    config = load_toml(PAPER)
    cfg = paper.validate(copy.deepcopy(config), source_path=str(PAPER))
    resolved = paper.resolved_record(cfg)

    def h(config=config, resolved=resolved, fast=False, overrides=()):
        return manifest(config, kind="paper", resolved=resolved, flags={"fast": fast},
                        overrides=list(overrides))["config_hash"]

    full = h()
    assert h(fast=True) != full  # a fast and a full run differ
    over = copy.deepcopy(config)
    apply_overrides(over, ["title=another"])
    assert h(config=over, overrides=["title=another"]) != full
    assert h(overrides=["title=another"]) != full  # the override strings themselves too
    edited = copy.deepcopy(resolved)  # a section file edited: same paper.toml, other hash
    delay = next(s for s in edited["sections"] if s["name"] == "delay")
    delay["resolved"]["specs"][0]["simulation"]["n_pulses"] += 1
    assert h(resolved=edited) != full
    assert h() == full  # and it is deterministic
    # No absolute path in what is hashed: a checkout elsewhere is the same run.
    assert str(ROOT) not in json.dumps(resolved)
