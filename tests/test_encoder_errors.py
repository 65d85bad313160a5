"""Encoder imperfections: slot errors in the time-driven baseline (1 PPR: a constant offset,
invisible; 12 PPR: visible), missed pulses; the encoder-errors job's 1 PPR / 12 PPR contrast
for the event-driven H_c2 (paper §3.2), its analytic check, the claim's grade and config errors."""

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


@pytest.fixture(scope="module")
def fast_job(tmp_path_factory):
    """The job as configured, in --fast form (settle 0.5 s, print 0.5 s), run once."""
    out_dir = tmp_path_factory.mktemp("encoder-errors")
    out = Output(out_dir, kind="encoder-errors", config=CONFIG)
    cfg = job.validate(copy.deepcopy(CONFIG))
    job.run(cfg, out, fast=True)
    out.finish()
    table = pd.read_csv(out_dir / "tables" / "encoder_errors.csv").set_index(["ppr", "case"])
    return cfg, out_dir, table, out.summary


def test_one_ppr_slot_errors_change_nothing_the_controller_sees(fast_job):
    """Paper §3.2: at 1 PPR the same slot every revolution, ε_k − ε_k−1 = 0. The slot path
    integrates on its own θ grid, so equality is to rounding only: 1e-9 relative is six orders
    below the 12 PPR effect (tens of per cent) and ~1000× the measured ≤ 1.1e-12."""
    _, _, t, _ = fast_job
    slot = t.loc[(1, "slot errors")]
    assert slot["max_abs_slot_error_rad"] > 1e-3  # the errors are there
    for key in ("deviation_vs_clean", "interval_error_rms_vs_clean", "u_step_rms_vs_clean"):
        assert abs(slot[key] - 1.0) < 1e-9, key
    # e_t and the interval: 1e-12 s is 1e-6 of the 12 PPR change (µs)
    assert slot["time_error_change_rms_s"] < 1e-12
    assert slot["slot_interval_error_rms_s"] < 1e-12


def test_twelve_ppr_slot_errors_show_in_the_measured_interval_and_the_voltage(fast_job):
    _, _, t, s = fast_job
    slot = t.loc[(12, "slot errors")]
    # the criterion of the claim (job.INTERVAL_RATIO_CRITERION = √2: slot power above disturbance
    # power in the D term's input); measured 1.79 (fast) and 1.87 (full window)
    assert slot["interval_error_rms_vs_clean"] > job.INTERVAL_RATIO_CRITERION
    # control-effort ripple: the D gain K_d·PPR turns a µs interval error into tens of mV a
    # pulse, against the clean 0.4 mV; measured ×97 (fast), ×103 (full); 10 is a wide floor
    assert slot["u_step_rms_vs_clean"] > 10.0
    # at this bandwidth the print does not see the 741 Hz pattern: deviation within 1 %
    assert abs(slot["deviation_vs_clean"] - 1.0) < 0.01
    assert s["edc_12ppr_interval_error_rms_vs_clean"] == pytest.approx(slot["interval_error_rms_vs_clean"])


def test_slot_induced_signals_match_the_analytic_estimate(fast_job):
    """Independent of the simulator: a slot error ε_k makes the pulse measured ε_k/ω_r late, so
    the interval changes by (ε_k − ε_k−1)/ω_r and, through eq. (9) coded here with numpy, the
    voltage step by −(v_k − v_k−1), v = ω²[(Kp + Kd ω) e_k − Kd ω e_k−1] (ω in rad/ms, e in
    ms, e_slot = −(ε_k − mean ε)/ω_r: the PD keeps the mean of the measured error, which the
    load sets). 2 %: the loop's own reaction to the ripple, measured 0.3 % on the interval and
    0.2 % on the voltage."""
    cfg, _, t, _ = fast_job
    ee = cfg["encoder_errors"]
    eps = job.slot_errors(12, rms_rad=ee["slot_error_rms_rad"], eccentricity_rad=ee["eccentricity_rad"],
                          phase_rad=ee["eccentricity_phase_rad"], seed=ee["seed"])
    wr = 388.0
    slot = t.loc[(12, "slot errors")]
    d_eps = eps - np.concatenate([eps[-1:], eps[:-1]])
    assert slot["slot_interval_error_rms_s"] == pytest.approx(np.sqrt(np.mean(d_eps ** 2)) / wr, rel=0.02)
    assert slot["time_error_change_rms_s"] == pytest.approx(np.std(eps) / wr, rel=0.02)
    w, kp, kd = wr / 1000.0, CONFIG["controller"]["kp"], CONFIG["controller"]["kd"] * 12
    assert slot["kd"] == kd
    e_ms = -(eps - eps.mean()) / wr * 1e3
    v = w ** 2 * ((kp + kd * w) * e_ms - kd * w * np.concatenate([e_ms[-1:], e_ms[:-1]]))
    du = v - np.concatenate([v[-1:], v[:-1]])
    assert slot["slot_u_step_rms_V"] == pytest.approx(np.sqrt(np.mean(du ** 2)), rel=0.02)


def test_job_writes_the_contrast_figure_and_the_baseline_table(fast_job):
    _, out_dir, _, s = fast_job
    assert (out_dir / "figures" / "encoder_errors_contrast.png").is_file()
    b = pd.read_csv(out_dir / "tables" / "encoder_errors_baseline.csv").set_index(["ppr", "case"])
    assert set(b.index) == {(1, "clean"), (1, "slot errors"), (12, "clean"), (12, "slot errors")}
    assert (b["status"] == "ok").all()
    # 1 PPR baseline: the constant slot error moves the mean position error by about ε_0
    assert abs(s["baseline_1ppr_mean_error_shift_rad"]) > 0.5 * abs(b.loc[(1, "slot errors"),
                                                                        "max_abs_slot_error_rad"])


def test_claim_row_is_graded_from_the_computed_contrast(fast_job):
    from edcjax.jobs.paper import _slot_errors_row

    _, _, _, s = fast_job
    assert _slot_errors_row(s.get)["agrees"] == "yes"
    # the grade follows the numbers: no 12 PPR contrast -> partly; 1 PPR changed -> no
    weak = {**s, "edc_12ppr_interval_error_rms_vs_clean": 1.2}
    assert _slot_errors_row(weak.get)["agrees"] == "partly"
    broken = {**s, "edc_1ppr_interval_error_rms_vs_clean": 1.0 + 1e-6}
    assert _slot_errors_row(broken.get)["agrees"] == "no"
    assert _slot_errors_row({}.get)["agrees"] == "not computed"


@pytest.mark.parametrize("key, value, match", [
    ("pprs", [0], r"^encoder_errors.pprs: must be a non-empty list"),
    ("slot_error_rms_rad", -1.0, r"^encoder_errors.slot_error_rms_rad: must be >= 0"),
    ("slot_error_rms_rad", 0.05, r"^encoder_errors.slot_error_rms_rad: errors up to"),
    ("missed_pulse_probability", 1.0, r"^encoder_errors.missed_pulse_probability: must be < 1"),
    ("bogus", 1, r"^encoder_errors.bogus: unknown key"),
    ("pprs", [12, 12], r"^encoder_errors.pprs: must not repeat a PPR"),
    ("zoom_s", 0.0, r"^encoder_errors.zoom_s: must be > 0"),
    ("scale_kd_with_ppr", "yes", r"^encoder_errors.scale_kd_with_ppr: must be"),
])
def test_bad_config_is_one_line_error(key, value, match):
    cfg = copy.deepcopy(CONFIG)
    cfg["encoder_errors"][key] = value
    with pytest.raises(ConfigError, match=match) as exc:
        job.validate(cfg)
    assert "\n" not in str(exc.value)
