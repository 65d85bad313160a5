"""The ``delay-sweep`` job: the exact linear model of the delayed loop (against
edcjax.linear and an independent solve_ivp integration), the job end to end, and
one-line ConfigErrors naming the key."""

from __future__ import annotations

import copy
import inspect
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.integrate

import edcjax
from edcjax import MotorParams, hc1, hc2
from edcjax import linear as lin
from edcjax.config import ConfigError
from edcjax.jobs import delay_sweep as job
from edcjax.output import Output

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "experiments" / "delay_sweep.toml").read_text())
MOTOR = MotorParams()


def _needs_delay():
    # simulate has the delay_s keyword; fail loudly (not skip) if it ever disappears.
    assert "delay_s" in inspect.signature(edcjax.simulate).parameters


# --------------------------------------------------------------------------- linear model
@pytest.mark.parametrize("ctrl, speed", [(hc1, 200.0), (hc1, 388.0), (hc2, 200.0),
                                         (hc2, 388.0), (hc2, 500.0)])
def test_zero_delay_is_the_undelayed_closed_loop(ctrl, speed):
    rho = job.delayed_spectral_radius(MOTOR, ctrl(), speed, 0.0)
    assert rho == pytest.approx(lin.closed_loop(MOTOR, ctrl(), speed).spectral_radius, rel=1e-10)


def test_design_table_numbers_at_zero_delay():
    # DESIGN §3: H_c1 at 200 rad/s rho = 2.115; H_c2 at 388 rad/s rho = 0.929, K_max = 23.5.
    assert job.delayed_spectral_radius(MOTOR, hc1(), 200.0, 0.0) == pytest.approx(2.115, abs=5e-4)
    loop = job.DelayedLoop(MOTOR, hc2(), 388.0)
    assert loop.spectral_radius(0.0) == pytest.approx(0.929, abs=5e-4)
    assert loop.max_stable_gain(0.0) == pytest.approx(23.5, abs=0.05)


def test_continuous_across_one_pulse_period():
    loop = job.DelayedLoop(MOTOR, hc2(), 388.0)
    T = loop.period_s
    below, at = loop.spectral_radius(T * (1 - 1e-9)), loop.spectral_radius(T)
    assert below == pytest.approx(at, rel=1e-6)


def _ivp_pulse_times(delay_fraction, n_pulses, x0):
    """Independent: integrate eq. (7) with solve_ivp, u switched at θ_k + ω_e τ'."""
    speed, ctrl = 388.0, hc2()
    L = lin.linearise(MOTOR, speed)
    A, Bu = L.A, L.B_u
    b, _ = lin.controller_coefficients(ctrl, speed)
    dth = 2 * math.pi
    m = math.floor(delay_fraction)
    alpha = (delay_fraction - m) * dth
    x = np.array(x0, dtype=float)
    e_prev = 0.0
    u_hist = [0.0] * (m + 2)  # u_{k-1}, u_{k-2}, ... (zero before the start)
    out = []
    for _ in range(n_pulses):
        e = -x[0] / 1e-3
        u = -(b[0] * e + b[1] * e_prev)  # sign -1, e in ms
        e_prev = e
        u_hist = [u] + u_hist[:-1]  # u_hist[j] = u_{k-j}
        u_first, u_second = u_hist[m + 1], u_hist[m]
        for lo, hi, uu in ((0.0, alpha, u_first), (alpha, dth, u_second)):
            if hi > lo:
                sol = scipy.integrate.solve_ivp(lambda th, y, uu=uu: A @ y + Bu * uu, (lo, hi),
                                                x, rtol=1e-12, atol=1e-16, method="DOP853")
                x = sol.y[:, -1]
        out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("delay_fraction", [0.0, 0.35, 0.9, 1.5])
def test_delayed_model_matches_independent_integration(delay_fraction):
    loop = job.DelayedLoop(MOTOR, hc2(), 388.0)
    M = loop.matrix(delay_fraction * loop.period_s)
    x0 = [2e-4, -0.3]
    X = np.zeros(M.shape[0])
    X[:2] = x0
    states = []
    for _ in range(12):
        X = M @ X
        states.append(X[:2].copy())
    ref = _ivp_pulse_times(delay_fraction, 12, x0)
    np.testing.assert_allclose(np.array(states), ref, rtol=1e-8, atol=1e-13)


def test_stability_limit_is_a_crossing_of_one():
    loop = job.DelayedLoop(MOTOR, hc2(), 388.0)
    tau, note = loop.max_stable_delay_s(max_fraction=10.0, n_grid=120)
    assert note == "first crossing of rho = 1"
    assert 1.0 < tau / loop.period_s < 10.0
    assert loop.spectral_radius(tau) == pytest.approx(1.0, abs=1e-9)
    assert loop.spectral_radius(0.99 * tau) < 1.0
    # H_c1 at 388 rad/s has little gain margin (K_max 1.56): a fraction of a period.
    tau1, _ = job.DelayedLoop(MOTOR, hc1(), 388.0).max_stable_delay_s(max_fraction=2.0, n_grid=60)
    assert 0.0 < tau1 < loop.period_s
    # Unstable without delay: H_c1 at 200 rad/s.
    assert job.max_stable_delay_s(MOTOR, hc1(), 200.0, n_grid=20) == (0.0, "unstable without delay")


# --------------------------------------------------------------------------- the job
def _config(**delay_sweep) -> dict:
    cfg = copy.deepcopy(CONFIG)
    cfg["simulation"] = {"settle_s": 1.0, "print_s": 1.5, "substeps": 4}
    cfg["delay_sweep"].update(delay_sweep)
    return cfg


def test_end_to_end(tmp_path):
    _needs_delay()
    cfg = _config(delay_fractions=[0.0, 0.5, 0.9], n_linear_points=60,
                  stability_search_max_fraction=10.0)
    out = Output(tmp_path, kind="delay-sweep", config=cfg)
    job.run(job.validate(cfg), out, fast=True)
    out.finish()
    for name in ("delay_sweep", "stability_limit", "spectral_radius_curve"):
        assert (tmp_path / "tables" / f"{name}.csv").is_file()
    for name in ("deviation_vs_delay", "spectral_radius_vs_delay"):
        assert (tmp_path / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    table = pd.read_csv(tmp_path / "tables" / "delay_sweep.csv")
    assert list(table["delay_fraction"]) == pytest.approx([0.0, 0.5, 0.9])
    assert (table["status"] == 0).all()
    assert np.isfinite(table["deviation_rad"]).all()
    # More delay, less gain margin, and (here) a larger deviation.
    assert table["max_stable_gain"].is_monotonic_decreasing
    assert table["deviation_rad"].iloc[-1] > table["deviation_rad"].iloc[0]
    base = pd.read_csv(tmp_path / "tables" / "baseline_delay_sweep.csv")
    assert list(base["delay_fraction"]) == pytest.approx([0.0, 0.5, 0.9])
    assert (base["status"] == 0).all() and np.isfinite(base["deviation_rad"]).all()
    assert (tmp_path / "figures" / "deviation_vs_delay_fraction_both.png").is_file()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["nonlinear_delay_supported"] is True
    assert 1.0 < s["max_stable_delay_fraction_at_388"] < 10.0
    assert s["rho_no_delay_at_388"] == pytest.approx(0.929, abs=5e-4)


def test_beyond_period_is_refused_by_the_simulator(tmp_path):
    _needs_delay()
    cfg = _config(delay_fractions=[0.0, 1.5], allow_delay_beyond_period=True)
    checked = job.validate(cfg)  # allowed by the config...
    out = Output(tmp_path, kind="delay-sweep", config=cfg)
    with pytest.raises(ConfigError) as exc:  # ...but the spatial loop cannot apply it
        job.run(checked, out, fast=True)
    msg = str(exc.value)
    assert msg.startswith("delay_sweep.allow_delay_beyond_period:") and "\n" not in msg


BAD = {
    "negative fraction": ({"delay_fractions": [0.0, -0.1]},
                          "delay_sweep.delay_fractions: a delay must be >= 0"),
    "negative seconds": ({"delays_s": [-1e-3]}, "delay_sweep.delays_s: a delay must be >= 0"),
    "fraction beyond period": ({"delay_fractions": [0.5, 1.2]},
                               "delay_sweep.delay_fractions: τ/T_pulse = 1.2"),
    "seconds beyond period": ({"delays_s": [0.02]}, "delay_sweep.delays_s: τ = 0.02 s"),
    "empty list": ({"delay_fractions": []}, "delay_sweep.delay_fractions: must not be empty"),
    "empty speeds": ({"speeds_rad_s": []}, "delay_sweep.speeds_rad_s: must not be empty"),
    "negative speed": ({"speeds_rad_s": [-388.0]}, "delay_sweep.speeds_rad_s: entries must be > 0"),
    "unknown key": ({"delay_fraction": [0.1]}, "delay_sweep.delay_fraction: unknown key"),
    "allow not bool": ({"allow_delay_beyond_period": "yes"},
                       "delay_sweep.allow_delay_beyond_period: must be true or false"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_config_error_naming_the_key(case):
    table, expected = BAD[case]
    cfg = copy.deepcopy(CONFIG)
    if "delays_s" in table:
        cfg["delay_sweep"].pop("delay_fractions")
    cfg["delay_sweep"].update(table)
    with pytest.raises(ConfigError) as exc:
        job.validate(cfg)
    msg = str(exc.value)
    assert expected in msg, msg
    assert "\n" not in msg


def test_both_delay_lists_and_scenario_errors():
    cfg = copy.deepcopy(CONFIG)
    cfg["delay_sweep"]["delays_s"] = [0.001]
    with pytest.raises(ConfigError, match=r"^delay_sweep.delays_s: give either"):
        job.validate(cfg)
    cfg = copy.deepcopy(CONFIG)
    cfg["motor"]["inertia_kgm2"] = -1.0
    with pytest.raises(ConfigError, match=r"^motor.inertia_kgm2: must be > 0"):
        job.validate(cfg)
    cfg = copy.deepcopy(CONFIG)
    cfg["bogus"] = 1
    with pytest.raises(ConfigError, match=r"^bogus: unknown key"):
        job.validate(cfg)
    # The sheets of the paper scenario do not fit the pitch at 200 rad/s: named with the speed.
    cfg = copy.deepcopy(CONFIG)
    cfg["delay_sweep"]["speeds_rad_s"] = [388.0, 200.0]
    with pytest.raises(ConfigError, match=r"^disturbance.sheets\[0\].nip_length_rad: .*200 rad/s"):
        job.validate(cfg)


def test_example_config_validates():
    cfg = job.validate(copy.deepcopy(CONFIG))
    assert cfg["delay_sweep"]["values"] == pytest.approx([0.1 * i for i in range(10)])
    assert cfg["delay_sweep"]["speeds_rad_s"] == [388.0]
