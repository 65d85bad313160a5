"""The measured-disturbance importer (edcjax.measured): CSV → Disturbance, CSV → Monte Carlo PSD.

Known answers come from a known Disturbance (sampled with its own JAX evaluation) and from
numpy sine sums; the fit and the PSD are computed by edcjax.measured (numpy/scipy).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from edcjax import Disturbance
from edcjax.cli import main
from edcjax.config import ConfigError, load_toml
from edcjax.measured import (MeasuredDataError, disturbance_from_samples, fit_sines, load_torque_csv,
                             spectrum_from_samples, welch_psd)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_CSV = ROOT / "experiments" / "data" / "measured_torque.csv"
EXAMPLE_TOML = ROOT / "experiments" / "measured_disturbance.toml"


def _generator():
    spec = importlib.util.spec_from_file_location("make_measured_torque",
                                                  ROOT / "experiments" / "data" / "make_measured_torque.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


GEN = _generator()
TRUE = Disturbance.build(**GEN.TRUE_DISTURBANCE)
THETA = np.arange(0.0, GEN.SPAN_RAD + 0.5 * GEN.STEP_RAD, GEN.STEP_RAD)


def _write(path: Path, header: str, rows) -> Path:
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return path


# ------------------------------------------------------------------ round trip: Disturbance
def test_round_trip_noiseless_is_exact():
    """No noise, lines off the record's harmonic grid: the fit recovers load, amplitudes,
    frequencies and phases to least-squares rounding (1e-9 relative; float64 sums of 6,001
    samples round at ~1e-13)."""
    d = np.asarray(TRUE.torque_Nm(THETA))
    dist, fit = disturbance_from_samples(THETA, d, n_sines=16, return_fit=True)
    assert len(fit.amplitude_Nm) == 3  # stops when the residual is at rounding level
    scale = np.max(np.abs(d))
    assert fit.rms_error_Nm < 1e-9 * scale
    theta_out = np.linspace(-5000.0, 40_000.0, 3001)  # beyond the record: the lines continue
    err = np.max(np.abs(np.asarray(dist.torque_Nm(theta_out)) - np.asarray(TRUE.torque_Nm(theta_out))))
    assert err < 1e-8 * scale
    for s_true, a, nu, ph in zip(GEN.TRUE_DISTURBANCE["sines"], fit.amplitude_Nm, fit.freq_rad_per_rad,
                                 fit.phase_rad, strict=True):
        assert a == pytest.approx(s_true["amplitude_Nm"], rel=1e-9)
        assert nu == pytest.approx(s_true["freq_rad_per_rad"], rel=1e-9)
        assert ph == pytest.approx(s_true["phase_rad"], abs=1e-6)


def test_round_trip_example_csv_reproduces_the_known_disturbance():
    """The committed example log (known Disturbance + white noise σ = 1e-4 N·m, 6,001 samples)
    is what its script writes, and the fit reproduces the *clean* torque.

    Tolerance: a least-squares fit of p = 1 + 3·3 parameters (load; amplitude, phase and
    frequency of each line) to M = 6,001 samples with white noise σ has a fitted-curve error
    whose mean square is σ²/M · χ²_p (the projection of the noise on the p-dimensional,
    linearised model space): RMS σ·sqrt(p/M) = 4.1e-6 N·m on average; the bound is its 99.9 %
    quantile, σ·sqrt(χ²_10(0.999)/M) = 7.0e-6 N·m (this record: 6.1e-6). The residual RMS
    must be the noise σ (the RMS of M normal samples has relative sd 1/sqrt(2M) = 0.9 %:
    3 % is 3.3 sd) and no spurious line may be fitted (Schuster's test at false_alarm = 1e-3).
    """
    from scipy.stats import chi2

    theta, d = load_torque_csv(EXAMPLE_CSV)
    theta_gen, clean, measured = GEN.make_record()
    np.testing.assert_allclose(theta, theta_gen)
    np.testing.assert_allclose(d, measured, rtol=1e-6, atol=1e-12)  # the CSV keeps 7 digits
    dist, fit = disturbance_from_samples(theta, d, n_sines=16, return_fit=True)
    assert len(fit.amplitude_Nm) == 3
    sigma, p, m = GEN.NOISE_RMS_NM, 10, theta.size
    err = float(np.sqrt(np.mean((np.asarray(dist.torque_Nm(theta)) - clean) ** 2)))
    assert err < sigma * math.sqrt(chi2.ppf(0.999, p) / m), err
    assert fit.rms_error_Nm == pytest.approx(sigma, rel=0.03)
    assert fit.load_Nm == pytest.approx(GEN.TRUE_DISTURBANCE["load_Nm"], abs=3 * sigma / math.sqrt(m))


def test_max_frequency_and_n_sines_limit_the_fit():
    d = np.asarray(TRUE.torque_Nm(THETA))
    fit = fit_sines(THETA, d, n_sines=16, max_freq_rad_per_rad=0.05)
    assert sorted(np.round(fit.freq_rad_per_rad, 6)) == [0.008, 0.022]
    # what is not fitted is the residual: the 0.11 rad/rad line, RMS a/√2
    assert fit.rms_error_Nm == pytest.approx(1e-4 / math.sqrt(2), rel=1e-3)
    assert len(fit_sines(THETA, d, n_sines=1).amplitude_Nm) == 1
    assert fit_sines(THETA, d, n_sines=0).load_Nm == pytest.approx(np.mean(d))


# ------------------------------------------------------------------------------- the PSD
def test_welch_psd_puts_a_sine_sum_at_its_frequencies_with_its_variance():
    """Parseval in ν: ∫ S dν = Σ a²/2, and each line's power sits within ±2 bins of ν_i.

    Tolerances: the Hann window's main lobe is ±2 bins wide and its side lobes hold < 0.1 %
    of a line's power; with 7 to 93 cycles per 5,328 rad segment the segment-mean removal
    and the window's partial cycles bias each line's power by O(1/cycles) < 1 % after
    averaging. So 2 % per line, 1 % in total.
    """
    amps, nus, phases = np.array([5e-4, 2e-4, 1e-4]), np.array([8e-3, 2.2e-2, 0.11]), np.array([0.3, 1, 2])
    x = 0.7e-3 + np.sum(amps * np.sin(nus * THETA[:, None] + phases), axis=1)
    nu, s = welch_psd(THETA, x)
    dnu = nu[1] - nu[0]
    # 8 half-overlapping segments of 2·6001//9 = 1333 samples, made even: 1332 (5,328 rad)
    assert dnu == pytest.approx(2 * math.pi / (1332 * GEN.STEP_RAD))
    assert np.sum(s) * dnu == pytest.approx(np.sum(amps ** 2) / 2, rel=0.01)
    for a, nu0 in zip(amps, nus, strict=True):
        near = np.abs(nu - nu0) <= 2 * dnu
        assert abs(nu[near][np.argmax(s[near])] - nu0) <= 0.5 * dnu
        assert np.sum(s[near]) * dnu == pytest.approx(a ** 2 / 2, rel=0.02)


def test_welch_psd_of_white_noise_has_the_level_sigma2_h_over_pi():
    """White noise of variance σ² sampled every h rad: one-sided S(ν) = σ² h / π up to the
    Nyquist frequency π/h. The band mean over ~2,600 bins and the variance estimate of 6,001
    samples have relative sd sqrt(2/6001) ≈ 1.8 %: tolerance 6 % (3 sd). Each bin averages
    8 half-overlapping Hann segments: relative sd ≈ sqrt(1.06/8) ≈ 0.36 (Welch 1967)."""
    sigma, h = 2e-4, GEN.STEP_RAD
    e = sigma * np.random.default_rng(3).standard_normal(THETA.size)
    nu, s = welch_psd(THETA, e)
    assert nu[-1] == pytest.approx(math.pi / h)
    assert np.mean(s[1:-1]) == pytest.approx(sigma ** 2 * h / math.pi, rel=0.06)
    assert np.sum(s) * (nu[1] - nu[0]) == pytest.approx(sigma ** 2, rel=0.06)
    assert 0.28 < np.std(s[1:-1]) / np.mean(s[1:-1]) < 0.45


def test_spectrum_table_realises_the_welch_variance_in_the_sweep():
    """spectrum_from_samples → [disturbance.spectrum] → the sweep's sinusoids: one per Welch bin,
    a_i = sqrt(2 S_k Δν), so Σ a_i²/2 is the Welch variance in the band (exact up to
    rounding); a scenario the sweep draws has that variance over a long record (random phases:
    the cross terms average out to O(1/(ν_min L)) = 1 %, tolerance 3 %)."""
    from edcjax.montecarlo import MonteCarloSpace
    from edcjax.montecarlo.sampling import scenario

    theta, d = load_torque_csv(EXAMPLE_CSV)
    table = spectrum_from_samples(theta, d, freq_max_rad_per_rad=0.2)
    json.dumps(table)  # TOML/JSON-able
    nu, s = welch_psd(theta, d)
    band = (nu > 0) & (nu <= 0.2)
    welch_var = float(np.sum(s[band]) * (nu[1] - nu[0]))
    space = MonteCarloSpace.from_config({"montecarlo": {"n_scenarios": 4, "controllers": ["Hc2"]},
                                         "reference": {"speed_rad_s": 388.0}, "disturbance": {"spectrum": table}})
    realised = space.specs[0]["disturbance"]["spectrum"]
    np.testing.assert_allclose(realised["freq_rad_per_rad"], nu[band], rtol=1e-12)
    assert 0.5 * np.sum(np.asarray(realised["base_amplitude_Nm"]) ** 2) == pytest.approx(welch_var, rel=1e-9)
    theta_long = np.arange(0.0, 2e5, 5.0)
    for i in range(2):
        dist = scenario(space, i).disturbance
        x = np.asarray(dist.torque_Nm(theta_long))
        assert np.var(x) == pytest.approx(welch_var, rel=0.03)


def test_measured_component_in_a_montecarlo_config(tmp_path):
    """``shape = "measured"`` in [disturbance.spectrum]: the CSV's Welch PSD on the config's own
    grid. Its realised variance is the midpoint rule of ∫ S over the grid (the validation's
    own check keeps it within [0.5, 2] of the integral; here, with 48 cells of 1.0e-3 rad/rad
    over a PSD sampled every 1.2e-3, within 10 %), and the strongest sinusoid is the cell of the
    8.0e-3 rad/rad line."""
    cfg_path = tmp_path / "sub" / "mc.toml"
    cfg_path.parent.mkdir()
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "log.csv").write_bytes(EXAMPLE_CSV.read_bytes())
    cfg_path.write_text(
        'kind = "montecarlo"\n[montecarlo]\nn_scenarios = 4\ncontrollers = ["Hc2"]\n'
        "[reference]\nspeed_rad_s = 388.0\n"
        "[disturbance.spectrum]\nn_sines = 48\nfreq_min_rad_per_rad = 1.0e-3\nfreq_max_rad_per_rad = 4.9e-2\n"
        '[[disturbance.spectrum.component]]\nshape = "measured"\ncsv = "../data/log.csv"\n')
    from edcjax.montecarlo import MonteCarloSpace, psd_Nm2_per_rad_per_rad, spectrum_amplitudes_Nm
    from edcjax.schema.variables import _psd_integral

    config = load_toml(cfg_path)  # the csv path is relative to the config file
    space = MonteCarloSpace.from_config(config)
    spectrum = space.spectra[0]
    comp = spectrum["components"][0]
    assert comp["source"] == "log.csv" and len(comp["freq_rad_per_rad"]) < 50  # cut to the grid
    nu, s = welch_psd(*load_torque_csv(EXAMPLE_CSV))
    grid_nu, amp = spectrum_amplitudes_Nm(spectrum)
    np.testing.assert_allclose(psd_Nm2_per_rad_per_rad(spectrum, grid_nu),
                               np.interp(grid_nu, nu, s), rtol=1e-12)
    integral = _psd_integral(comp, 1.0e-3, 4.9e-2)
    assert 0.5 * np.sum(amp ** 2) == pytest.approx(integral, rel=0.10)
    assert abs(grid_nu[np.argmax(amp)] - 8.0e-3) <= 1.0e-3
    # rms_Nm rescales the measured level
    config["disturbance"]["spectrum"]["component"][0]["rms_Nm"] = 2 * comp["rms_Nm"]
    doubled = MonteCarloSpace.from_config(config)
    np.testing.assert_allclose(spectrum_amplitudes_Nm(doubled.spectra[0])[1], 2 * amp, rtol=1e-12)


def test_inline_table_component_is_validated():
    from edcjax.montecarlo import derive

    def space(spectrum):
        return {"montecarlo": {"n_scenarios": 2, "controllers": ["Hc2"]}, "reference": {"speed_rad_s": 388.0},
                "disturbance": {"spectrum": spectrum}}

    ok = derive(space({"component": [
        {"shape": "table", "freq_rad_per_rad": [0.0, 0.1], "psd_Nm2_per_rad_per_rad": [1e-6, 1e-6]}]}))
    comp = ok.spectra[0]["components"][0]
    assert comp["rms_Nm"] == pytest.approx(math.sqrt(1e-7))
    for bad, key in (({"freq_rad_per_rad": [0.1, 0.05], "psd_Nm2_per_rad_per_rad": [1.0, 1.0]},
                      "component[0].freq_rad_per_rad"),
                     ({"freq_rad_per_rad": [0.0, 0.1], "psd_Nm2_per_rad_per_rad": [1.0]},
                      "component[0].psd_Nm2_per_rad_per_rad"),
                     ({"freq_rad_per_rad": [0.0, 0.1], "psd_Nm2_per_rad_per_rad": [0.0, 0.0]},
                      "component[0].psd_Nm2_per_rad_per_rad")):
        with pytest.raises(ConfigError) as exc:
            derive(space({"component": [{"shape": "table", **bad}]}))
        assert exc.value.key == f"disturbance.spectrum.{key}"


# ------------------------------------------------------------------------------ the CSV
def test_time_column_is_converted_with_the_stated_speed(tmp_path):
    """θ = ω t: the same log against time at 388 rad/s gives the angles of the angle log."""
    speed = 388.0
    t = THETA / speed
    d = np.asarray(TRUE.torque_Nm(THETA))
    rows = zip([repr(float(v)) for v in t], [0.0] * t.size, [repr(float(v)) for v in d], strict=True)
    path = _write(tmp_path / "t.csv", "t_s,current_A,torque_Nm", rows)
    theta, torque = load_torque_csv(path, time_column="t_s", speed_rad_s=speed)
    np.testing.assert_allclose(theta, THETA, rtol=1e-14, atol=1e-9)
    np.testing.assert_array_equal(torque, d)
    fit = fit_sines(theta, torque)
    assert fit.freq_rad_per_rad[0] == pytest.approx(8.0e-3, rel=1e-9)


@pytest.mark.parametrize("text, kwargs, key, words", [
    ("theta_rad,torque\n" + "".join(f"{i},1\n" for i in range(20)), {}, "torque_column",
     "no column 'torque_Nm' (the columns are 'theta_rad', 'torque')"),
    ("angle,torque_Nm\n" + "".join(f"{i},1\n" for i in range(20)), {}, "angle_column", "no column 'theta_rad'"),
    ("theta_rad,torque_Nm\n" + "".join(f"{i},1\n" for i in range(20)) + "5,1\n", {}, "angle_column",
     "must strictly increase, but data row 21 (5) follows 19"),
    ("theta_rad,torque_Nm\n" + "".join(f"{i},{'nan' if i == 7 else 1}\n" for i in range(20)), {},
     "torque_column", "not finite numbers, the first nan in data row 8"),
    ("theta_rad,torque_Nm\n" + "".join(f"{i},{'x' if i == 3 else 1}\n" for i in range(20)), {},
     "torque_column", "the first 'x' in data row 4"),
    ("theta_rad,torque_Nm\n" + "".join(f"{i},1\n" for i in range(5)), {}, "csv", "5 samples, too few (at least 16)"),
    ("t_s,torque_Nm\n" + "".join(f"{i},1\n" for i in range(20)), {"time_column": "t_s"}, "speed_rad_s",
     "is required with time_column"),
    ("t_s,torque_Nm\n" + "".join(f"{i},1\n" for i in range(20)), {"time_column": "t_s", "speed_rad_s": -1.0},
     "speed_rad_s", "must be a finite speed > 0"),
    ("t_s,torque_Nm\n", {"time_column": "t_s", "angle_column": "t_s"}, "time_column", "not both"),
])
def test_csv_errors_are_one_line(tmp_path, text, kwargs, key, words):
    path = tmp_path / "log.csv"
    path.write_text(text)
    with pytest.raises(MeasuredDataError) as exc:
        load_torque_csv(path, **kwargs)
    assert exc.value.key == key
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_missing_file_and_too_few_samples_in_the_fit(tmp_path):
    with pytest.raises(MeasuredDataError, match="file not found"):
        load_torque_csv(tmp_path / "nope.csv")
    with pytest.raises(MeasuredDataError, match="too few"):
        disturbance_from_samples(np.arange(5.0), np.ones(5))
    with pytest.raises(MeasuredDataError, match="strictly increase"):
        fit_sines(np.r_[np.arange(20.0), 3.0], np.ones(21))
    with pytest.raises(MeasuredDataError, match="NaN"):
        spectrum_from_samples(np.arange(40.0), np.r_[np.ones(39), np.nan])


# --------------------------------------------------------------------------- the config
def _config(tmp_path, disturbance: str, csv_text: str | None = None) -> Path:
    base = EXAMPLE_TOML.read_text()
    head, rest = base.split("[disturbance]", 1)
    tail = rest[rest.index("[simulation]"):]
    if csv_text is not None:
        (tmp_path / "log.csv").write_text(csv_text)
    path = tmp_path / "c.toml"
    path.write_text(head + "[disturbance]\n" + disturbance + "\n" + tail)
    return path


@pytest.mark.parametrize("disturbance, csv_text, message", [
    ('measured_csv = "log.csv"\nmeasured_torque_column = "T"', "theta_rad,torque_Nm\n0,1\n",
     "disturbance.measured_torque_column: "),
    ('measured_csv = "missing.csv"', None, "disturbance.measured_csv: "),
    ('measured_csv = "log.csv"', "theta_rad,torque_Nm\n" + "".join(f"{i},1\n" for i in range(3)),
     "disturbance.measured_csv: "),
    ('measured_csv = "log.csv"', "theta_rad,torque_Nm\n" + "".join(f"{-i},1\n" for i in range(30)),
     "disturbance.measured_angle_column: "),
    ('measured_csv = "log.csv"\nmeasured_time_column = "theta_rad"',
     "theta_rad,torque_Nm\n" + "".join(f"{i},1\n" for i in range(30)), "disturbance.measured_speed_rad_s: "),
    ('measured_csv = "log.csv"\nload_Nm = 1e-3', "theta_rad,torque_Nm\n0,1\n", "disturbance.load_Nm: "),
    ('measured_n_sines = 4', None, "disturbance.measured_n_sines: needs disturbance.measured_csv"),
    ('measured_csv = "log.csv"\nmeasured_n_sines = -1',
     "theta_rad,torque_Nm\n" + "".join(f"{i},1\n" for i in range(30)), "disturbance.measured_n_sines: "),
    ('measured_csv = "log.csv"\nmeasured_colour = "red"',
     "theta_rad,torque_Nm\n" + "".join(f"{i},1\n" for i in range(30)), "disturbance.measured_colour: unknown key"),
])
def test_config_errors_name_the_key(tmp_path, capsys, disturbance, csv_text, message):
    code = main(["run", str(_config(tmp_path, disturbance, csv_text)), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert message in err and "\n" not in err, err


def test_example_config_runs_and_matches_the_known_disturbance(tmp_path, monkeypatch):
    """``edcjax run experiments/measured_disturbance.toml --fast`` from another directory (the
    CSV path is relative to the config), and the fitted scenario's deviation against the one
    with the known disturbance, same window and loop.

    Tolerance: the fit's torque error (4e-6 N·m RMS, above) against the 1e-3 N·m scale of the
    disturbances that make the 0.13 rad deviation: ~0.5 %; the bound is 2 %.
    """
    from edcjax.builder import loop_from_spec, scenario_from_spec
    from edcjax.jobs import simulate as simulate_job
    from edcjax.loops import Window
    from edcjax.simulation import simulate

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    assert main(["run", str(EXAMPLE_TOML), "--out", str(out), "--fast"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == 0

    spec = simulate_job.validate(load_toml(EXAMPLE_TOML))
    assert spec["disturbance"]["measured"]["n_sines"] == 3
    window = Window.of(summary["n_pulses"], summary["settle_pulses"])
    fitted = simulate(scenario_from_spec(spec), loop_from_spec(spec), window).summary
    assert float(fitted.deviation_rad) == pytest.approx(summary["deviation_rad"], rel=1e-12)
    true = Disturbance.build(**GEN.TRUE_DISTURBANCE, sheets=spec["disturbance"]["sheets"],
                             speed_rad_s=spec["reference"]["speed_rad_s"])
    known = simulate(scenario_from_spec(spec, disturbance=true), loop_from_spec(spec), window).summary
    assert float(fitted.deviation_rad) == pytest.approx(float(known.deviation_rad), rel=0.02)


def test_config_hash_covers_the_data_file_not_its_location(tmp_path):
    """The manifest hash of a config with a measured CSV is that of the file's bytes: the same
    file in two checkouts hashes the same, an edited file hashes differently."""
    import shutil

    from edcjax.output import config_hash, run_identity

    src = Path(__file__).resolve().parents[1] / "experiments" / "data" / "measured_torque.csv"
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
        shutil.copy(src, d / "log.csv")

    def digest(d):
        return config_hash(run_identity({"disturbance": {"measured_csv": str(d / "log.csv")}}, flags={}))

    assert digest(a) == digest(b)
    (b / "log.csv").write_text((b / "log.csv").read_text() + "0.0,0.0\n")
    assert digest(a) != digest(b)
