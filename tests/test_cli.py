"""The CLI: the main job runs, and malformed configs exit 2 with one line naming the key."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from edcjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
GOOD = (ROOT / "experiments" / "edc_388.toml").read_text()


def _write(tmp_path, text, name="cfg.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD = {
    "unknown top-level key": (GOOD + "\nbogus = 1\n", "bogus: unknown key"),
    "unknown motor key": (GOOD.replace("resistance_ohm = 1.0", "resistance_ohm = 1.0\nresistanse = 2"),
                          "motor.resistanse: unknown key"),
    "negative inertia": (GOOD.replace("inertia_kgm2 = 1.83e-4", "inertia_kgm2 = -1.0"),
                         "motor.inertia_kgm2: must be > 0"),
    "zero inertia": (GOOD.replace("inertia_kgm2 = 1.83e-4", "inertia_kgm2 = 0.0"),
                     "motor.inertia_kgm2: must be > 0"),
    "ppr zero": (GOOD.replace("ppr = 1", "ppr = 0"), "encoder.ppr: must be >= 1"),
    "ppr float": (GOOD.replace("ppr = 1", "ppr = 1.5"), "encoder.ppr: must be an integer"),
    "negative speed": (GOOD.replace("speed_rad_s = 388.0", "speed_rad_s = -388.0"),
                       "reference.speed_rad_s: must be > 0"),
    "speed as string": (GOOD.replace("speed_rad_s = 388.0", 'speed_rad_s = "fast"'),
                        "reference.speed_rad_s: must be a number"),
    "missing speed": (GOOD.replace("speed_rad_s = 388.0", ""), "reference.speed_rad_s: is required"),
    "bad controller type": (GOOD.replace('type = "Hc2"', 'type = "PID"'), "controller.type: must be one of"),
    "improper tf": (GOOD.replace('type = "Hc2"', 'type = "tf"\nnum = [1.0, 2.0, 3.0]\nden = [1.0, 0.5]')
                    .replace("kp = 1.0\n", "").replace("kd = 12.0\n", ""), "controller.num: improper"),
    "negative pulses": (GOOD.replace("settle_s = 2.0", "").replace("print_s = 5.0", "n_pulses = -5"),
                        "simulation.n_pulses: must be >= 1"),
    "settle >= n": (GOOD.replace("settle_s = 2.0", "settle_pulses = 50").replace("print_s = 5.0", "n_pulses = 50"),
                    "simulation.settle_pulses: must be < n_pulses"),
    "sine with both units": (GOOD.replace("freq_rad_per_rad = 8.0e-3",
                                          "freq_rad_per_rad = 8.0e-3\nfreq_cycles_per_rad = 1e-3"),
                             "disturbance.sine[0].freq_rad_per_rad: give exactly one"),
    "nip longer than pitch": (GOOD.replace("nip_length_rad = 150.0", "nip_length_rad = 400.0"),
                              "disturbance.sheets[0].nip_length_rad"),
    "bad edge shape": (GOOD.replace('edge_shape = "quintic"', 'edge_shape = "square"'),
                       "disturbance.sheets[0].edge_shape: must be one of"),
    "bad dtype": (GOOD.replace("substeps = 16", 'substeps = 16\ndtype = "float16"'), "simulation.dtype"),
    "zero substeps": (GOOD.replace("substeps = 16", "substeps = 0"), "simulation.substeps: must be >= 1"),
    "wrong kind": (GOOD.replace('kind = "simulate"', 'kind = "linearr"'), "kind: must be one of"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_config_exits_2_with_one_line(case, tmp_path, capsys):
    text, expected = BAD[case]
    cfg = _write(tmp_path, text)
    code = main(["simulate" if "kind" not in case else "run", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert expected in err, err
    assert not (tmp_path / "o").exists()  # rejected before anything ran


def test_toml_syntax_error_reports_line_and_column(tmp_path):
    cfg = _write(tmp_path, GOOD.replace("ppr = 1", "ppr = = 1"))
    proc = subprocess.run([sys.executable, "-m", "edcjax.cli", "simulate", str(cfg), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "line" in lines[0] and "column" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_override_exits_2_in_subprocess(tmp_path):
    cfg = _write(tmp_path, GOOD)
    proc = subprocess.run([sys.executable, "-m", "edcjax.cli", "simulate", str(cfg), "--out", str(tmp_path / "o"),
                           "--set", "encoder.ppr=-3"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "edcjax: error: encoder.ppr: must be >= 1, got -3"


def test_simulate_writes_trace_summary_and_figure(tmp_path):
    cfg = _write(tmp_path, GOOD)
    out = tmp_path / "out"
    assert main(["simulate", str(cfg), "--out", str(out), "--set", "simulation.substeps=4"]) == 0
    trace = pd.read_csv(out / "trace.csv")
    assert list(trace.columns) == ["pulse", "theta_rad", "t_s", "omega_rad_s", "u_V", "time_error_s",
                                   "position_error_rad"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == 0
    # The summary is the trace's own statistic (deviation over pulses after settling).
    e = trace["position_error_rad"].to_numpy()[summary["settle_pulses"]:]
    assert abs(summary["deviation_rad"] - abs(e - e.mean()).max()) < 1e-12
    assert 0.10 < summary["deviation_rad"] < 0.20  # the documented ≈0.15 rad scenario
    assert abs(summary["update_rate_Hz"] - 388 / (2 * 3.141592653589793)) < 0.05
    png = (out / "figures" / "position_error.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == "simulate" and len(manifest["config_hash"]) == 64
    assert "position_error.png" in (out / "report.md").read_text()


def test_readme_documents_every_kind():
    from edcjax.jobs import KINDS

    readme = (ROOT / "README.md").read_text()
    for kind in KINDS:
        assert f"`{kind}`" in readme, kind
    # the two quick-start commands, and .ci/run runs the README's test command
    assert "pip install -e . && edcjax run experiments/paper.toml --out results/paper" in readme
    assert 'pip install -e ".[test]" && python -m pytest -q' in readme
    assert "python -m pytest -q" in (ROOT / ".ci" / "run").read_text()
