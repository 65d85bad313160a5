"""Encoder imperfections in the time-driven baseline: slot errors (1 PPR: a constant offset,
invisible; 12 PPR: visible), missed pulses, the encoder-errors job and its config errors."""

import copy
import tomllib
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from edcjax import Disturbance, ObserverPD, SaveAt, Scenario, TimeDriven, Window, simulate
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.config import ConfigError
from edcjax.jobs import encoder_errors as job
from edcjax.output import Output
from edcjax.reference_timedriven import simulate_timedriven_reference

jax.config.update("jax_enable_x64", True)
ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "experiments" / "encoder_errors.toml").read_text())
LOOP = TimeDriven(sample_period_s=0.004, substeps=8)
WINDOW = Window.of(600, 400)


def _dev(ppr, eps=None, **extra):
    sc = Scenario.build(speed_rad_s=388.0, controller=ObserverPD(),
                        disturbance=Disturbance.build(load_Nm=1e-3), ppr=ppr, slot_errors_rad=eps,
                        **extra)
    return simulate(sc, LOOP, WINDOW, saveat=SaveAt(trace=False)).summary


def test_one_ppr_slot_error_is_an_invisible_offset_twelve_ppr_shows():
    clean1, err1 = _dev(1), _dev(1, np.array([0.01]))
    assert abs(float(err1.deviation_rad) - float(clean1.deviation_rad)) < 1e-6
    # the constant error only shifts the mean (by about the slot error)
    assert abs(float(err1.mean_position_error_rad) - float(clean1.mean_position_error_rad)) > 5e-3
    eps12 = job.slot_errors(12, rms_rad=0.005, eccentricity_rad=0.005, phase_rad=0.7, seed=1)
    clean12, err12 = _dev(12), _dev(12, eps12)
    assert float(err12.deviation_rad) > float(clean12.deviation_rad) + 1e-3
    assert float(err12.deviation_rad) > 10 * float(clean12.deviation_rad)


def test_slot_errors_match_scipy_reference():
    eps = list(0.01 * np.sin(np.arange(12)))
    spec = {"reference": {"speed_rad_s": 388.0}, "disturbance": {"load_Nm": 1e-3},
            "simulation": {"n_samples": 150, "settle_samples": 20},
            "baseline": {"ppr": 12, "substeps": 8, "slot_errors_rad": eps}}
    ref = simulate_timedriven_reference(spec)
    tr = simulate(scenario_from_spec(spec, "baseline"), loop_from_spec(spec, "baseline"),
                  window_from_spec(spec, "baseline")).trace
    np.testing.assert_allclose(np.asarray(tr.position_error_rad), ref.position_error_rad, atol=1e-7, rtol=0)
    np.testing.assert_array_equal(np.asarray(tr.pulse_count), ref.pulse_count)


def test_missed_pulses_counted_and_seeded():
    a = _dev(12, missed_pulse_probability=0.01, missed_pulse_seed=3)
    b = _dev(12, missed_pulse_probability=0.01, missed_pulse_seed=3)
    assert int(a.missed_pulses) > 0 and int(a.missed_pulses) == int(b.missed_pulses)
    assert int(_dev(12).missed_pulses) == 0
    mask = np.zeros(12, bool)
    mask[5] = True
    assert int(_dev(12, missed_slots=mask).missed_pulses) > 10
    with pytest.raises(ValueError, match=r"^encoder.slot_errors_rad must have shape \(12,\)"):
        _dev(12, np.zeros(3))


def test_job_end_to_end(tmp_path):
    cfg = copy.deepcopy(CONFIG)
    cfg["disturbance"] = {"load_Nm": 1e-3}
    cfg["simulation"] = {"settle_s": 1.6, "print_s": 0.8}  # the 1 PPR offset step settles
    out = Output(tmp_path, kind="encoder-errors", config=cfg)
    job.run(job.validate(cfg), out, fast=False)
    out.finish()
    t = pd.read_csv(tmp_path / "tables" / "encoder_errors.csv")
    b = t[t["controller"] == "baseline"].set_index(["ppr", "case"])
    d1 = abs(b.loc[(1, "slot errors"), "deviation_rad"] - b.loc[(1, "clean"), "deviation_rad"])
    d12 = b.loc[(12, "slot errors"), "deviation_rad"] - b.loc[(12, "clean"), "deviation_rad"]
    assert d12 > 1e-4 and d1 < 0.05 * d12
    assert (tmp_path / "figures" / "encoder_errors_traces.png").is_file()


@pytest.mark.parametrize("key, value, match", [
    ("pprs", [0], r"^encoder_errors.pprs: must be a non-empty list"),
    ("slot_error_rms_rad", -1.0, r"^encoder_errors.slot_error_rms_rad: must be >= 0"),
    ("slot_error_rms_rad", 0.05, r"^encoder_errors.slot_error_rms_rad: errors up to"),
    ("missed_pulse_probability", 1.0, r"^encoder_errors.missed_pulse_probability: must be < 1"),
    ("bogus", 1, r"^encoder_errors.bogus: unknown key"),
])
def test_bad_config_is_one_line_error(key, value, match):
    cfg = copy.deepcopy(CONFIG)
    cfg["encoder_errors"][key] = value
    with pytest.raises(ConfigError, match=match) as exc:
        job.validate(cfg)
    assert "\n" not in str(exc.value)
