"""The ``delay-sweep`` job end to end, and one-line ConfigErrors naming the key. (Its linear
model, :class:`edcjax.linear.DelayedLoop`, is tested in tests/test_linear.py.)"""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from edcjax.config import ConfigError
from edcjax.jobs import delay_sweep as job
from edcjax.output import Output

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "experiments" / "delay_sweep.toml").read_text())


# --------------------------------------------------------------------------- the job
def _config(**delay_sweep) -> dict:
    cfg = copy.deepcopy(CONFIG)
    cfg["simulation"] = {"settle_s": 1.0, "print_s": 1.5, "substeps": 4}
    cfg["delay_sweep"].update(delay_sweep)
    return cfg


def test_end_to_end(tmp_path):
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
    assert 1.0 < s["max_stable_delay_fraction_at_388"] < 10.0
    assert s["rho_no_delay_at_388"] == pytest.approx(0.929, abs=5e-4)


def test_beyond_period_is_refused_by_the_simulator(tmp_path):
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
