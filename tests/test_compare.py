"""The paper's side-by-side experiment job (kind = "compare"): outputs, values, bad input."""

import json
import math
from pathlib import Path

import matplotlib.image
import pandas as pd
import pytest

from edcjax import Disturbance, EventDriven, ObserverPD, Scenario, TimeDriven, Window, simulate
from edcjax.cli import main
from edcjax.config import ConfigError, load_toml
from edcjax.jobs import compare
from edcjax.output import Output

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments" / "paper_comparison.toml"
GOOD = CONFIG.read_text()


def _config(text=GOOD):
    import tomllib

    return tomllib.loads(text)


def test_example_config_validates_with_the_default_gains():
    cfg = compare.validate(load_toml(CONFIG))
    assert cfg["baseline"]["ppr"] == 12 and cfg["baseline"]["sample_period_s"] == 0.004
    assert cfg["simulation"]["print_s"] == 5.0
    for name, value in ObserverPD().tuning_parameters().items():
        assert cfg["baseline"][name] == pytest.approx(value, rel=1e-12), name


def test_missing_gains_are_designed_at_the_given_sample_period():
    text = "\n".join(line for line in GOOD.splitlines()
                     if not line.startswith(("observer_", "kp_V", "kd_V")))
    cfg = compare.validate(_config(text.replace("sample_period_s = 0.004", "sample_period_s = 0.002")))
    designed = ObserverPD.design(sample_period_s=0.002).tuning_parameters()
    for name, value in designed.items():
        assert cfg["baseline"][name] == pytest.approx(float(value), rel=1e-12), name


BAD = {
    "zero sample period": (("sample_period_s = 0.004", "sample_period_s = 0.0"),
                           "baseline.sample_period_s: must be >= 1e-05"),
    "negative sample period": (("sample_period_s = 0.004", "sample_period_s = -0.004"),
                               "baseline.sample_period_s: must be >= 1e-05"),
    "unstable observer (velocity gain)": (
        ("observer_velocity_gain_per_s = 11.068241029871364", "observer_velocity_gain_per_s = 2000.0"),
        "baseline.observer_velocity_gain_per_s: observer unstable"),
    "unstable observer (position gain)": (
        ("observer_position_gain = 0.27254828281768306", "observer_position_gain = 2.5"),
        "baseline.observer_position_gain: observer unstable"),
    "destabilising PD": (("kd_V_s_per_rad = 0.04397471319780364", "kd_V_s_per_rad = -0.5"),
                         "baseline.kd_V_s_per_rad: the PD does not stabilise"),
    "unknown baseline key": (("substeps = 8 ", "substeps = 8\nobserver_gain = 1.0 "),
                             "baseline.observer_gain: unknown key"),
    "unknown top-level key": (("kind = \"compare\"", "kind = \"compare\"\nbogus = 1"), "bogus: unknown key"),
    "unknown simulation key": (("print_s = 5.0", "print_s = 5.0\nprnt_s = 3.0"),
                               "simulation.prnt_s: unknown key"),
    "unknown calibration key": (("tolerance_rad = 1.0e-4", "tolerance_rad = 1.0e-4\ntarget = 0.2"),
                                "calibration.target: unknown key"),
    "timer coarser than T_s": (("timer_resolution_s = 0.0", "timer_resolution_s = 0.004"),
                               "baseline.timer_resolution_s: must be < 0.004"),
    "negative timer resolution": (("timer_resolution_s = 0.0", "timer_resolution_s = -1e-6"),
                                  "baseline.timer_resolution_s: must be >= 0"),
    "baseline ppr zero": (("ppr = 12", "ppr = 0"), "baseline.ppr: must be >= 1"),
    "pulses instead of seconds": (("print_s = 5.0", "print_s = 5.0\nn_pulses = 300"),
                                  "simulation.n_pulses: the comparison runs both"),
    "zero print time": (("print_s = 5.0", "print_s = 0.0"), "simulation.print_s: must be > 0"),
    "bad calibration scale": (('scale = "sheets"', 'scale = "everything"'), "calibration.scale: must be one of"),
    "gain as string": (("kp_V_per_rad = 0.41266907668305625", 'kp_V_per_rad = "high"'),
                       "baseline.kp_V_per_rad: must be a number"),
    "shared table checked": (("inertia_kgm2 = 1.83e-4", "inertia_kgm2 = -1.0"),
                             "motor.inertia_kgm2: must be > 0"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_gives_one_line_error_naming_the_key(case):
    (old, new), expected = BAD[case]
    assert old in GOOD, old
    with pytest.raises(ConfigError) as exc:
        compare.validate(_config(GOOD.replace(old, new, 1)))
    msg = str(exc.value)
    assert expected in msg and "\n" not in msg, msg


def test_cli_exits_2_before_running(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(GOOD.replace("sample_period_s = 0.004", "sample_period_s = 0.0"))
    assert main(["compare", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "baseline.sample_period_s" in err
    assert not (tmp_path / "out" / "tables").exists()


def _sizes(speed, print_s, settle_s, ppr=None, T=None):
    if T is None:
        rate = speed * ppr / (2 * math.pi)
        settle = math.ceil(settle_s * rate)
        return settle + math.ceil(print_s * rate), settle
    settle = round(settle_s / T)
    return settle + round(print_s / T), settle


def test_fast_job_writes_table_and_figures_matching_direct_simulator_calls(tmp_path):
    config = load_toml(CONFIG)
    cfg = compare.validate(config)
    out = Output(tmp_path, kind="compare", config=config)
    compare.run(cfg, out, fast=True)
    out.finish()

    # --- existence and shape
    table = pd.read_csv(tmp_path / "tables" / "comparison.csv")
    assert len(table) == 4
    assert {"controller", "encoder_ppr", "deviation_rad", "spec_met", "update_rate_Hz",
            "tuning_parameters"} <= set(table.columns)
    for name in ("fig6_baseline", "fig7_event_driven", "fig6_7_overlay"):
        img = matplotlib.image.imread(tmp_path / "figures" / f"{name}.png")
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400 and img.shape[2] in (3, 4)
    fig6 = matplotlib.image.imread(tmp_path / "figures" / "fig6_baseline.png")
    fig7 = matplotlib.image.imread(tmp_path / "figures" / "fig7_event_driven.png")
    assert fig6.shape == fig7.shape  # same axes, same layout
    summary = json.loads((tmp_path / "summary.json").read_text())
    report = (tmp_path / "report.md").read_text()
    assert "Verdict" in report and "fig6_baseline.png" in report and "fig7_event_driven.png" in report

    # --- the values, against direct simulator calls on the calibrated disturbance
    scale = summary["sheet_scale_factor"]
    assert f"{scale:.6g}" in report
    speed, print_s, settle_s = 388.0, compare.FAST_PRINT_S, compare.FAST_SETTLE_S
    d = Disturbance.build(
        load_Nm=1e-3,
        sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8e-3, phase_rad=0.3)],
        sheets=[dict(pages_per_min=80, torque_Nm=2e-3 * scale, nip_length_rad=150,
                     entry_width_rad=6.3, exit_width_rad=6.3, first_sheet_rad=20)],
        speed_rad_s=speed,
    )
    rows = {(r.controller.startswith("event"), int(r.encoder_ppr)): r for r in table.itertuples()}
    for ppr in (1, 12):
        n, settle = _sizes(speed, print_s, settle_s, ppr=ppr)
        edc = simulate(Scenario.build(speed_rad_s=speed, disturbance=d, ppr=ppr),
                       EventDriven(substeps=16), Window.of(n, settle)).summary
        row = rows[(True, ppr)]
        assert row.deviation_rad == pytest.approx(float(edc.deviation_rad), rel=1e-9)
        assert row.update_rate_Hz == pytest.approx(float(edc.update_rate_Hz), rel=1e-9)
        assert row.tuning_parameters == 2 and row.window_updates == n - settle
        assert bool(row.spec_met) == (float(edc.deviation_rad) <= 0.25)

        n, settle = _sizes(speed, print_s, settle_s, T=0.004)
        bl = simulate(Scenario.build(speed_rad_s=speed, controller=ObserverPD(), disturbance=d,
                                     ppr=ppr),
                      TimeDriven(sample_period_s=0.004, substeps=8), Window.of(n, settle)).summary
        row = rows[(False, ppr)]
        assert row.deviation_rad == pytest.approx(float(bl.deviation_rad), rel=1e-9)
        assert row.update_rate_Hz == 250.0 and row.tuning_parameters == 4
        assert row.encoder_pulse_rate_Hz == pytest.approx(float(bl.pulse_rate_Hz), rel=1e-9)
        assert bool(row.spec_met) == (int(bl.status) == 0 and float(bl.deviation_rad) <= 0.25)

    # the calibration hit its target; the paper setup's rates are 61.75 Hz and 250 Hz
    assert rows[(True, 1)].deviation_rad == pytest.approx(0.15, abs=1e-4)
    assert rows[(True, 1)].update_rate_Hz == pytest.approx(388 / (2 * math.pi), rel=2e-3)
    assert summary["similar_performance_reproduced"] in (True, False)


@pytest.mark.slow
def test_full_job_reproduces_both_within_spec(tmp_path):
    config = load_toml(CONFIG)
    out = Output(tmp_path, kind="compare", config=config)
    compare.run(compare.validate(config), out)
    out.finish()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["edc_1ppr_deviation_rad"] == pytest.approx(0.15, abs=1e-4)
    assert s["edc_1ppr_spec_met"] and s["baseline_12ppr_spec_met"]
    assert s["baseline_12ppr_deviation_rad"] < 0.25
