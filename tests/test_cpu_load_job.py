"""The ``cpu-load`` job: end-to-end output, a hand-computed load, the lecture's operation
counts, and one-line ConfigErrors naming the key."""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import pandas as pd
import pytest

from edcjax.config import ConfigError
from edcjax.jobs import cpu_load as job
from edcjax.output import Output

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "experiments" / "cpu_load.toml").read_text())

# Short simulations keep the test fast: same code path, fewer pulses and sub-steps.
SMALL = {"simulation": {"settle_s": 0.5, "print_s": 1.0, "substeps": 4}}
SPEEDS = [300.0, 388.0]

# A processor on which every operation and every fixed item costs exactly one cycle.
UNIT_PROCESSOR = {
    "clock_Hz": 1.0e6, "cycles_per_add": 1.0, "cycles_per_mul": 1.0, "cycles_per_div": 1.0,
    "cycles_per_move": 1.0, "cycles_per_interrupt": 1.0, "cycles_per_timestamp_read": 1.0,
    "cycles_per_output_write": 1.0, "cycles_per_update_overhead": 1.0,
}


def _config(**tables) -> dict:
    cfg = copy.deepcopy(CONFIG)
    cfg.update(copy.deepcopy(SMALL))
    cfg["cpu_load"]["speeds_rad_s"] = list(SPEEDS)
    for name, value in tables.items():
        cfg[name] = value
    return cfg


def _run(cfg: dict, root: Path) -> Path:
    out = Output(root, kind="cpu-load", config=cfg)
    job.run(job.validate(cfg), out, fast=True)
    out.finish()
    return root


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    return _run(_config(), tmp_path_factory.mktemp("cpu_default"))


@pytest.fixture(scope="module")
def unit_run(tmp_path_factory):
    return _run(_config(processor=dict(UNIT_PROCESSOR)), tmp_path_factory.mktemp("cpu_unit"))


def test_example_config_validates():
    cfg = job.validate(copy.deepcopy(CONFIG))
    assert cfg["cpu_load"]["table_speeds_rad_s"] == [200.0, 250.0, 300.0, 350.0, 388.0, 400.0,
                                                      450.0, 500.0]


def test_end_to_end_writes_tables_figures_values(default_run):
    root = default_run
    for name in ("cpu_load", "assumptions", "event_costs", "factor_sensitivity",
                 "factor_five_conditions", "operation_counts"):
        assert (root / "tables" / f"{name}.csv").is_file(), name
        assert (root / "tables" / f"{name}.md").is_file(), name
    for name in ("cpu_load_vs_speed", "ratio_vs_assumptions"):
        png = root / "figures" / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((root / "summary.json").read_text())
    report = (root / "report.md").read_text()
    assert "4.05" in report and "not** the paper's factor 5" in report
    table = pd.read_csv(root / "tables" / "cpu_load.csv")
    assert list(table["speed_rad_s"]) == SPEEDS
    assert (table["edc_sim_status"] == "ok").all()
    # The simulated rate is ω·PPR/2π on average.
    assert table["edc_rate_simulated_Hz"].to_numpy() == pytest.approx(
        table["edc_rate_nominal_Hz"].to_numpy(), rel=2e-3)
    row = table[table["speed_rad_s"] == 388.0].iloc[0]
    assert summary["ratio_at_388"] == pytest.approx(row["ratio"])
    assert summary["update_rate_ratio_at_388"] == pytest.approx(250.0 / 61.752, rel=1e-3)
    # Defaults of edcjax.cpuload: 96, 202 and 48 cycles → ratio 14.52 with nominal rates.
    assert summary["ratio_nominal_rate_at_388"] == pytest.approx(14.5186, rel=1e-4)
    assert summary["ratio_at_388"] == pytest.approx(14.5186, rel=2e-3)
    assert not summary["factor_five_reproduced_with_configured_assumptions"]
    ff = pd.read_csv(root / "tables" / "factor_five_conditions.csv")
    assert set(ff["scenario"]) >= {"configured", "configured + hardware capture"}


def test_hand_computed_load_with_one_cycle_per_item(unit_run):
    """Every item costs one cycle, so the cycles per event are plain counts:

    event-driven pulse: H_c2 direct form u = s1*e + s0*e1 (2 mul, 1 add, 1 move), error
    t_r − t_m and the next t_r (2 add), feed-forward (1 add), interrupt, time-stamp read,
    output write, update overhead: 2 + 1 + 1 + 2 + 1 + 4 = 11 cycles.
    baseline sample: PD (2 mul, 5 add) + observer (8 mul, 9 add, 1 div) + 4 fixed = 29.
    baseline pulse: count++ (1 add), t_prev = t_last (1 move), interrupt, read = 4.
    """
    table = pd.read_csv(unit_run / "tables" / "cpu_load.csv")
    for row in table.itertuples():
        f = row.speed_rad_s / (2.0 * math.pi)
        assert row.edc_cycles_per_pulse == 11
        assert row.baseline_cycles_per_sample == 29
        assert row.baseline_cycles_per_pulse == 4
        assert row.edc_rate_nominal_Hz == pytest.approx(f, rel=1e-12)
        assert row.edc_load_nominal_rate_pct == pytest.approx(100.0 * f * 11 / 1e6, rel=1e-12)
        assert row.edc_load_pct == pytest.approx(100.0 * row.edc_rate_simulated_Hz * 11 / 1e6,
                                                 rel=1e-12)
        lb = 250.0 * 29 + 12 * f * 4
        assert row.baseline_load_pct == pytest.approx(100.0 * lb / 1e6, rel=1e-12)
        assert row.ratio_nominal_rate == pytest.approx(lb / (f * 11), rel=1e-12)
        assert row.ratio == pytest.approx(lb / (row.edc_rate_simulated_Hz * 11), rel=1e-12)
    at388 = table[table["speed_rad_s"] == 388.0].iloc[0]
    assert at388.ratio_nominal_rate == pytest.approx(
        (250 * 29 + 12 * 388 / (2 * math.pi) * 4) / (388 / (2 * math.pi) * 11), rel=1e-12)


def test_operation_counts_are_the_lectures(default_run):
    s = json.loads((default_run / "summary.json").read_text())
    # Lecture 6.3.9: direct form, 8 multiplications and 7 additions before the output.
    assert (s["lecture_pid_direct_mul_before"], s["lecture_pid_direct_add_before"]) == (8, 7)
    # Lecture 6.3.10: 2 mult + 2 add before the output, +8 mult and 5 add after.
    assert (s["lecture_pid_state_space_mul_before"], s["lecture_pid_state_space_add_before"],
            s["lecture_pid_state_space_mul_after"], s["lecture_pid_state_space_add_after"]) == (2, 2, 8, 5)
    # H_c1/H_c2 direct form u = s1*e + s0*e1: 2 mult, 1 add, all before the write.
    for key in ("hc1_direct", "hc2_direct"):
        assert (s[f"{key}_mul_before"], s[f"{key}_add_before"]) == (2, 1)
    ops = pd.read_csv(default_run / "tables" / "operation_counts.csv")
    direct = ops[(ops["controller"] == "lecture PID (6.3.8)") & (ops["realisation"] == "direct")].iloc[0]
    assert (direct.mul_before, direct.add_before) == (8, 7)


BAD = {
    "negative clock": (("processor", "clock_Hz", -1.0), "processor.clock_Hz: must be > 0"),
    "zero clock": (("processor", "clock_Hz", 0.0), "processor.clock_Hz: must be > 0"),
    "negative cycles": (("processor", "cycles_per_mul", -2.0), "processor.cycles_per_mul: must be >= 0"),
    "negative interrupt": (("processor", "cycles_per_interrupt", -1.0),
                           "processor.cycles_per_interrupt: must be >= 0"),
    "unknown processor key": (("processor", "cycles_per_sqrt", 3.0), "processor.cycles_per_sqrt: unknown key"),
    "bad preset": (("processor", "preset", "quantum"), "processor.preset: must be one of"),
    "empty speeds": (("cpu_load", "speeds_rad_s", []), "cpu_load.speeds_rad_s: must not be empty"),
    "negative speed": (("cpu_load", "speeds_rad_s", [-1.0]), "cpu_load.speeds_rad_s: entries must be > 0"),
    "unknown cpu_load key": (("cpu_load", "speedz", [1.0]), "cpu_load.speedz: unknown key"),
    "bad rate source": (("cpu_load", "rate_source", "guess"), "cpu_load.rate_source: must be one of"),
    # The event-driven loop and the baseline are the shared scenario tables.
    "unknown encoder key": (("encoder", "pprr", 1), "encoder.pprr: unknown key"),
    "edc ppr zero": (("encoder", "ppr", 0), "encoder.ppr: must be >= 1"),
    "edc controller": (("controller", "type", "PID"), "controller.type: must be one of"),
    "baseline period": (("baseline", "sample_period_s", -0.004), "baseline.sample_period_s: must be >= 1e-05"),
    "baseline unknown key": (("baseline", "pprr", 12), "baseline.pprr: unknown key"),
    "old edc table": (("cpu_load", "edc", {"ppr": 1}), "cpu_load.edc: unknown key"),
    "observer scale": (("cpu_load", "observer_cost_scale", -1.0),
                       "cpu_load.observer_cost_scale: must be >= 0"),
    "unknown top-level": (("", "bogus", 1), "bogus: unknown key"),
    "sheets do not fit": (("cpu_load", "scale_pages_per_min_with_speed", False),
                          "disturbance.sheets[0].nip_length_rad"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_config_error_naming_the_key(case):
    (table, key, value), expected = BAD[case]
    cfg = copy.deepcopy(CONFIG)
    node = cfg
    for part in [p for p in table.split(".") if p]:
        node = node.setdefault(part, {})
    node[key] = value
    with pytest.raises(ConfigError) as exc:
        job.validate(cfg)
    msg = str(exc.value)
    assert expected in msg, msg
    assert "\n" not in msg


def test_cost_model_counts_hc1_and_hc2_only():
    cfg = copy.deepcopy(CONFIG)
    cfg["controller"] = {"type": "tf", "num": [1.0], "den": [1.0, 0.0]}
    with pytest.raises(ConfigError, match=r"^controller.type: the CPU-load model counts"):
        job.validate(cfg)
    cfg["controller"] = {"type": "Hc1", "kp": 1.0, "kd": 12.0}
    cfg["cpu_load"]["schedule_online"] = True
    with pytest.raises(ConfigError, match=r"^cpu_load.schedule_online: only H_c2"):
        job.validate(cfg)


def test_cli_reports_config_error_on_one_line(tmp_path, capsys):
    from edcjax.cli import main

    text = (ROOT / "experiments" / "cpu_load.toml").read_text().replace(
        "clock_Hz = 20.0e6", "clock_Hz = -20.0e6")
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code = main(["cpu-load", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "processor.clock_Hz" in err
    assert not (tmp_path / "o").exists()
