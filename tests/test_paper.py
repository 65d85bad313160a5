"""The main job: experiments/paper.toml runs every section and writes the claims table."""

import json
from pathlib import Path

import pandas as pd
import pytest

from edcjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper.toml"


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["run", str(PAPER), "--out", str(out), "--fast"]) == 0
    return out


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
    assert len(sa) == len(sb) == 8 and not sa["load_Nm"].equals(sb["load_Nm"])  # other seeds
    assert sorted(p.name for p in (out / "sections" / "mc_a" / "chunks").iterdir())
    assert (out / "sections" / "mc_b" / "chunks").is_dir()
