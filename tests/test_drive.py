"""The PWM amplifier (edcjax.drive), its use in the time-driven baseline, and the pwm job."""

import copy
import json
import math
import tomllib
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from edcjax import Actuator, Disturbance, ObserverPD, SaveAt, Scenario, TimeDriven, Window, simulate
from edcjax.config import ConfigError
from edcjax.drive import TLE6209_TABLE, PWMDrive, SwitchingTimes
from edcjax.jobs import pwm as job
from edcjax.output import Output

jax.config.update("jax_enable_x64", True)
ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "experiments" / "pwm.toml").read_text())


def test_tle6209_preset_and_dead_time_error():
    typ, mx = SwitchingTimes.tle6209("typ"), SwitchingTimes.tle6209("max")
    assert typ.t_don_high_s == 4e-6 and mx.t_rise_low_s == 11e-6
    assert set(TLE6209_TABLE) == {f.name for f in SwitchingTimes.__dataclass_fields__.values()}
    assert typ.effective_dead_time_s() == pytest.approx(2.6e-6)
    d = PWMDrive(supply_V=24.0, f_pwm_Hz=20e3, switching=typ)
    # bipolar average: V_s(2D − 1) − sgn(I) V_s t_eff / T
    for u in (-12.0, 0.0, 5.0, 12.0):
        for s in (1.0, -1.0):
            assert float(d.average_voltage(u, s)) == pytest.approx(u - s * 24 * 2.6e-6 * 20e3, abs=1e-9)
    assert float(PWMDrive(f_pwm_Hz=20e3).average_voltage(30.0, 1.0)) == 24.0  # saturation


@pytest.mark.parametrize("mode", ["bipolar", "unipolar"])
def test_segments_integrate_to_the_average(mode):
    d = PWMDrive(supply_V=24.0, f_pwm_Hz=10e3, mode=mode, switching=SwitchingTimes.tle6209("max"),
                 dead_time_s=1e-6 if mode == "bipolar" else 0.0)
    for u in np.linspace(-30, 30, 25):
        for s in (1.0, -1.0):
            dur, V = d.period_segments(u, s)
            assert float(dur.sum()) == pytest.approx(d.period_s, rel=1e-12)
            assert np.all(np.asarray(dur) >= 0)
            assert set(np.round(np.asarray(V) / 24.0, 9)) <= {-1.0, 0.0, 1.0}
            assert float((dur * V).sum()) / d.period_s == pytest.approx(float(d.average_voltage(u, s)), abs=1e-9)
    ideal = PWMDrive(supply_V=24.0, f_pwm_Hz=10e3, mode=mode)
    assert float(ideal.average_voltage(7.0, 1.0)) == pytest.approx(7.0)


@pytest.mark.parametrize("kw, match", [
    ({"f_pwm_Hz": 0.0}, r"^drive.f_pwm_Hz must be > 0"),
    ({"f_pwm_Hz": 1e4, "dead_time_s": 2e-4}, r"^drive.dead_time_s = 0.0002 s is not shorter than the PWM period"),
    ({"supply_V": -1.0}, r"^drive.supply_V must be > 0"),
    ({"mode": "tripolar"}, r"^drive.mode must be one of"),
    ({"f_pwm_Hz": 2e5, "switching": SwitchingTimes.tle6209("max")}, r"^drive.f_pwm_Hz = 200000 Hz: the longest"),
])
def test_bad_drive_is_refused(kw, match):
    with pytest.raises(ValueError, match=match) as exc:
        PWMDrive(**kw).check()
    assert "\n" not in str(exc.value)
    # ... and the Actuator that holds it checks it too, naming the field
    with pytest.raises(ValueError, match=match.replace("^drive.", "^actuator.drive.")) as exc:
        Actuator(drive=PWMDrive(**kw))
    assert "\n" not in str(exc.value)


def test_averaged_vs_switched_at_high_f_pwm_within_one_percent():
    dist = Disturbance.build(load_Nm=1e-3, sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8e-3, phase_rad=0.3)],
                             speed_rad_s=388.0)
    def baseline(**kw):
        return Scenario.build(speed_rad_s=388.0, controller=ObserverPD(), ppr=12, disturbance=dist,
                              **kw)

    loop, window = TimeDriven(substeps=16), Window.of(300, 100)
    out = {}
    for model in ("averaged", "switched"):
        # Ideal switches: with the TLE delays the dead-time offset (−2.6 µs·V_s·f_pwm) sets
        # off a slow transient that a short window would count as deviation.
        drv = PWMDrive(supply_V=24.0, f_pwm_Hz=20e3, model=model)
        sc = baseline(inductance_H=1e-3, drive=drv)
        assert float(sc.actuator.limit_V()) == 24.0  # the drive's supply is the limit
        out[model] = simulate(sc, loop, window, saveat=SaveAt(trace=False)).summary
    a, s = float(out["averaged"].deviation_rad), float(out["switched"].deviation_rad)
    assert abs(s / a - 1.0) < 0.01, (a, s)
    assert float(out["switched"].current_ripple_A) > 0.05  # the ripple is resolved
    assert float(out["averaged"].current_ripple_A) == 0.0
    # 0.1 refused these in simulate_timedriven; 0.2 in simulate (check_scenario)
    with pytest.raises(ValueError, match="needs plant.inductance_H"):
        simulate(baseline(drive=PWMDrive(model="switched")), TimeDriven(), Window.of(5))
    with pytest.raises(ValueError, match="whole number of PWM periods"):
        simulate(baseline(inductance_H=1e-3, drive=PWMDrive(f_pwm_Hz=1100.0, model="switched")),
                 TimeDriven(), Window.of(5))


def _small():
    cfg = copy.deepcopy(CONFIG)
    cfg["pwm"]["modes"] = ["unipolar"]
    cfg["pwm"]["f_pwm_Hz"] = [1000.0, 40000.0]
    cfg["simulation"] = {"settle_s": 0.4, "print_s": 0.4}
    return cfg


def test_job_end_to_end(tmp_path):
    cfg = _small()
    out = Output(tmp_path, kind="pwm", config=cfg)
    job.run(job.validate(cfg), out, fast=True)
    out.finish()
    t = pd.read_csv(tmp_path / "tables" / "pwm_sweep.csv")
    assert list(t["f_pwm_Hz"]) == [1000.0, 40000.0]
    assert t["current_ripple_A"].iloc[0] > 10 * t["current_ripple_A"].iloc[1]  # ripple ∝ T
    assert abs(t["switched_vs_averaged"].iloc[1]) < 0.01
    # The analytic reference at the operating point: DCM at 1 kHz (unipolar, T = τ_e), not at 40 kHz,
    # where the loop's ripple is the constant-duty one (its command moves by a few 0.1 V: < 5 %).
    assert list(t["dcm_reference"]) == [True, False]
    assert t["current_ripple_A"].iloc[1] == pytest.approx(t["ripple_reference_A"].iloc[1], rel=0.05)
    assert t["ripple_plateau_A"].iloc[0] < 24.0  # DCM: (V_s − e_b)/R, not V_s/R
    for name in ("ripple_vs_fpwm", "deviation_vs_fpwm"):
        assert (tmp_path / "figures" / f"{name}.png").is_file()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["rule_f_pwm_Hz"] == pytest.approx(10000.0)


BAD = {
    "f_pwm zero": (("pwm", "f_pwm_Hz", [0.0, 1000.0]), r"^pwm.f_pwm_Hz: entries must be > 0"),
    "f_pwm not whole": (("pwm", "f_pwm_Hz", [1100.0]), r"^pwm.f_pwm_Hz: 1100 Hz is not a whole number"),
    "dead time": (("pwm", "dead_time_s", 2e-3), r"^pwm.dead_time_s: 0.002 s is longer than the PWM period"),
    "negative L": (("motor", "inductance_H", -1e-3), r"^motor.inductance_H: must be > 0"),
    "unknown key": (("pwm", "f_pwm", [1.0]), r"^pwm.f_pwm: unknown key"),
    "unknown top": (("", "bogus", 1), r"^bogus: unknown key"),
    "bad mode": (("pwm", "modes", ["tripolar"]), r"^pwm.modes: must be a non-empty list"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_is_one_line_error_naming_the_key(case):
    (table, key, value), match = BAD[case]
    cfg = copy.deepcopy(CONFIG)
    (cfg[table] if table else cfg)[key] = value
    with pytest.raises(ConfigError, match=match) as exc:
        job.validate(cfg)
    assert "\n" not in str(exc.value)
    cfg = copy.deepcopy(CONFIG)
    del cfg["motor"]["inductance_H"]
    with pytest.raises(ConfigError, match=r"^motor.inductance_H: is required"):
        job.validate(cfg)


def test_example_config_validates():
    cfg = job.validate(copy.deepcopy(CONFIG))
    assert cfg["inductance_H"] == 1e-3 and cfg["pwm"]["f_pwm_Hz"][-1] == 40000.0
    assert not math.isnan(cfg["baseline"]["kp_V_per_rad"])


def _sweep(dev_ratio, ripple):
    f = [250.0, 1000.0, 8000.0, 16000.0, 40000.0]
    return pd.DataFrame({"mode": "unipolar", "f_pwm_Hz": f, "switched_vs_small_ripple": dev_ratio,
                         "current_ripple_A": ripple, "ripple_plateau_A": 10.0})


def test_rule_grading_criteria_and_verdict():
    ripple = [8.0, 3.0, 1.2, 0.6, 0.2]  # plateau 10 A: 10 % = 1 A, met from 16 kHz
    frame, g = job.grade_rule(_sweep([0.5, 0.2, 0.01, 0.01, 0.0], ripple), 10000.0, 0.05, 0.1)
    assert list(frame["fast_enough"]) == [False, False, False, True, True]
    assert g == {"holds_above": True, "fails_below": True, "verdict": "yes"}
    # the deviation criterion fails above the rule: no
    _, g = job.grade_rule(_sweep([0.5, 0.2, 0.01, 0.06, 0.0], ripple), 10000.0, 0.05, 0.1)
    assert g["verdict"] == "no" and g["holds_above"] is False
    # fast enough everywhere: the rule is sufficient but does not separate: partly
    _, g = job.grade_rule(_sweep([0.0] * 5, [0.1] * 5), 10000.0, 0.05, 0.1)
    assert g["verdict"] == "partly" and g["fails_below"] is False
    # and the paper's claims row takes the verdict from these recorded values, never typed in
    from edcjax.jobs.paper import claims_table

    vals = {"pwm": {"rule_f_pwm_Hz": 1e4, "rule_10T_holds_above": True, "rule_10T_fails_below": False,
                    "rule_10T_deviation_tolerance": 0.05, "rule_10T_ripple_fraction": 0.1,
                    "knee_fast_enough_f_pwm_Hz_unipolar": 250.0}}
    row = claims_table(vals).set_index("claim_id").loc["pwm_rule_10T"]
    assert row["agrees"] == "partly" and "unipolar 250 Hz" in row["edcjax_value"]
    vals["pwm"]["rule_10T_holds_above"] = False
    assert claims_table(vals).set_index("claim_id").loc["pwm_rule_10T", "agrees"] == "no"
    assert claims_table({}).set_index("claim_id").loc["pwm_rule_10T", "agrees"] == "not computed"
