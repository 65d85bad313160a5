"""The Monte Carlo analyser: invariance to chunking and devices, resume after SIGKILL,
failures as data, config errors, and the job end to end.

The sweeps are small (20 scenarios, ~60 pulses) but go through every code path of a large
one: generation on the device, padding, sharding, chunk files, collection, aggregation.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import pandas as pd
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from edcjax import SaveAt, Status, scenario_from_spec, simulate
from edcjax.builder import loop_from_spec, window_from_spec
from edcjax import montecarlo as mc
from edcjax.config import ConfigError
from edcjax.jobs import montecarlo as job
from edcjax.montecarlo import sampling

ROOT = Path(__file__).resolve().parents[1]

# 20 scenarios, window 16 + 44 = 60 pulses at 500 rad/s (the highest speed), all three
# controllers, every random ingredient, two injected stalls. The scenario tables are at
# the top level (the shared schema); [montecarlo] holds the sweep's own keys.
MONTECARLO = {
    "n_scenarios": 20,
    "seed": 7,
    "chunk_size": 7,
    "worst_k": 2,
    "controllers": ["Hc2", "Hc1", "baseline"],
    "progress": False,
    "inject_stall_ids": [3, 11],
}
CONFIG = {
    "montecarlo": MONTECARLO,
    "reference": {"speed_rad_s": {"distribution": "uniform", "min": 200.0, "max": 500.0}},
    "simulation": {"settle_s": 0.2, "print_s": 0.55, "substeps": 4},
    "baseline": {"substeps": 2},  # compiles faster; the deviation is within 1e-7 rad of 32
    "motor": {
        "inertia_kgm2": {"distribution": "uniform", "pct": 10.0},
        "torque_constant_Nm_per_A": {"distribution": "normal", "pct": 2.0},
        "resistance_ohm": {"distribution": "uniform", "abs": 0.05},
        "damping_Nms_per_rad": {"distribution": "uniform", "pct": 30.0},
    },
    "disturbance": {
        "load_Nm": {"distribution": "normal", "mean": 1.0e-3, "std": 3.0e-4},
        "spectrum": {
            "n_sines": 16,
            "level_scale": {"distribution": "uniform", "min": 0.5, "max": 1.5},
            "component": [
                {"shape": "peak", "center_rad_per_rad": 8.0e-3, "width_rad_per_rad": 2.0e-3,
                 "rms_Nm": 3.0e-4},
                {"shape": "power_law", "freq_lo_rad_per_rad": 1.0e-3, "freq_hi_rad_per_rad": 5.0e-2,
                 "rms_Nm": 1.0e-4},
            ],
        },
        "sheets": [{
            "pages_per_min": 80.0,
            "torque_Nm": {"distribution": "uniform", "min": 1.0e-3, "max": 3.0e-3},
            "first_sheet_rad": {"distribution": "uniform", "min": 0.0, "max": 50.0},
            "nip_length_rad": 100.0, "entry_width_rad": 6.3, "exit_width_rad": 6.3,
        }],
    },
}
SPEED = "reference.speed_rad_s"


def _config(**changes) -> dict:
    """CONFIG with ``[montecarlo]`` keys changed."""
    cfg = json.loads(json.dumps(CONFIG))
    cfg["montecarlo"].update(changes)
    return cfg


def _space(**changes) -> mc.MonteCarloSpace:
    return mc.MonteCarloSpace.from_config(_config(**changes))


def _env(devices: int, cache: Path) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    # Share compiled programs between the subprocesses of this test session.
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return env


SWEEP_SCRIPT = textwrap.dedent("""
    import json, os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from edcjax import montecarlo as mc
    from edcjax.montecarlo import sweep
    table, out, kill_at, resume = json.loads(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
    if kill_at >= 0:
        def hook(chunk):
            if chunk == kill_at:
                os.kill(os.getpid(), 9)  # SIGKILL: no cleanup, no flush
        sweep._chunk_written_hook = hook
    res = mc.run_sweep(mc.MonteCarloSpace.from_config(table), out, resume=resume)
    res.table.to_parquet(os.path.join(out, "table.parquet"))
    print(json.dumps({"devices": jax.local_device_count(), "computed": res.chunks_computed,
                      "reused": res.chunks_reused}))
""")


def _sweep_process(table: dict, out: Path, *, devices=1, kill_at=-1, resume=False, cache: Path):
    return subprocess.Popen(
        [sys.executable, "-c", SWEEP_SCRIPT, json.dumps(table), str(out), str(kill_at),
         "1" if resume else "0"],
        env=_env(devices, cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The sweep with chunk_size 20 (one chunk): the table every other run must match."""
    space = _space(chunk_size=20)
    res = mc.run_sweep(space, tmp_path_factory.mktemp("ref"))
    return space, res.table


# --------------------------------------------------------------------------- invariance
@pytest.mark.parametrize("chunk_size", [1, 7])
def test_rows_bit_identical_for_any_chunk_size(reference, chunk_size, tmp_path):
    _, ref = reference
    res = mc.run_sweep(_space(chunk_size=chunk_size), tmp_path)
    assert len(res.chunks_computed) == math.ceil(20 / chunk_size)
    pd.testing.assert_frame_equal(res.table, ref, check_exact=True)


def test_rows_bit_identical_for_one_and_two_devices(reference, tmp_path, cache):
    _, ref = reference
    table = _config()
    procs = {d: _sweep_process(table, tmp_path / f"dev{d}", devices=d, cache=cache) for d in (1, 2)}
    frames = {}
    for d, p in procs.items():
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr[-3000:]
        assert json.loads(stdout.strip().splitlines()[-1])["devices"] == d
        frames[d] = pd.read_parquet(tmp_path / f"dev{d}" / "table.parquet")
    pd.testing.assert_frame_equal(frames[1], frames[2], check_exact=True)
    pd.testing.assert_frame_equal(frames[1], ref, check_exact=True)


def test_scenario_and_rerun_reproduce_the_sweep_by_id(reference):
    space, ref = reference
    for name in space.controllers:
        for i in (0, 13):
            row = ref[(ref["id"] == i) & (ref["controller"] == name)].iloc[0]
            res = mc.rerun(space, i, name, trace=True)
            assert float(res.summary.deviation_rad) == row["deviation_rad"]
            assert int(res.summary.status) == row["status"]
            assert res.trace is not None
    # The id alone fixes the draws: another n_scenarios or chunk size changes nothing.
    p = mc.sample_parameters(_space(n_scenarios=500, chunk_size=64), [13])
    row = ref[(ref["id"] == 13)].iloc[0]
    for k in (SPEED, "motor.inertia_kgm2", "disturbance.load_Nm", "disturbance.sheets[0].first_sheet_rad",
              "disturbance.spectrum.level_scale"):
        assert p[k][0] == row[k], k
    sc = mc.scenario(space, 13, "Hc2")
    assert float(sc.reference.speed_rad_s) == row[SPEED]
    assert sc.disturbance.phase_rad.shape == (16,)


def test_grid_disturbance_and_spec_match_the_plain_scenario(reference):
    """The fast GridSpectrumDisturbance is the same d(θ) as a plain Disturbance, and the
    exported spec (nominal K_ff, perturbed plant) simulates to the same deviation."""
    space, ref = reference
    sc = mc.scenario(space, 5, "Hc2")
    d = sc.disturbance
    theta = np.linspace(0.0, 400.0, 2001)
    plain = d.to_disturbance()
    np.testing.assert_allclose(d.torque_Nm(theta), plain.torque_Nm(theta), rtol=0, atol=1e-15)
    grid = d.torque_on_grid_Nm(theta[:50], np.linspace(0.0, 2 * np.pi, 9))
    np.testing.assert_allclose(grid, plain.torque_Nm(theta[:50, None] + np.linspace(0.0, 2 * np.pi, 9)),
                               rtol=0, atol=1e-15)
    spec = mc.scenario_spec(space, 5)
    plain_sc = scenario_from_spec(spec)
    res = simulate(plain_sc, loop_from_spec(spec), window_from_spec(spec), saveat=SaveAt(trace=False))
    row = ref[(ref["id"] == 5) & (ref["controller"] == "Hc2")].iloc[0]
    assert abs(float(res.summary.deviation_rad) - row["deviation_rad"]) < 1e-12
    assert float(plain_sc.controller.feedforward_gain_V_s_per_rad) == pytest.approx(0.028 + 3e-5 / 0.028)
    assert float(plain_sc.motor.inertia_kgm2) == row["motor.inertia_kgm2"] != 1.83e-4


def test_spectrum_amplitudes_realise_the_psd():
    """a_i = sqrt(2 S(ν_i) Δν_i): Σ a_i²/2 equals ∫ S dν of a component inside the grid."""
    cfg = _config()
    cfg["disturbance"]["spectrum"] = {
        "n_sines": 64, "freq_min_rad_per_rad": 1e-3, "freq_max_rad_per_rad": 2e-2,
        "component": [{"shape": "peak", "center_rad_per_rad": 8e-3, "width_rad_per_rad": 1e-3,
                       "rms_Nm": 3e-4}]}
    spectrum = mc.derive(cfg).spectra[0]
    nu, a = mc.spectrum_amplitudes_Nm(spectrum)
    _, dnu = mc.frequency_grid(spectrum)
    np.testing.assert_allclose(dnu, (2e-2 - 1e-3) / 64)
    assert math.sqrt(np.sum(a**2) / 2) == pytest.approx(3e-4, rel=1e-6)
    assert nu[np.argmax(a)] == pytest.approx(8e-3, abs=dnu[0])


def test_every_distribution_stays_in_its_support_and_grids_cycle_by_id():
    space = mc.MonteCarloSpace.from_config({
        "montecarlo": {"n_scenarios": 64, "controllers": ["Hc2"]},
        "reference": {"speed_rad_s": {"distribution": "grid", "values": [200.0, 350.0, 500.0]}},
        "motor": {"inertia_kgm2": {"distribution": "normal", "pct": 5.0, "truncate_sigma": 2.0}},
        "disturbance": {
            "load_Nm": {"distribution": "choice", "values": [0.0, 1e-3]},
            "sheets": [{"pages_per_min": 150.0, "nip_length_rad": 60.0,
                        "torque_Nm": {"distribution": "loguniform", "min": 1e-4, "max": 1e-2},
                        "first_sheet_rad": {"distribution": "normal", "mean": 20.0, "std": 5.0}}]},
    })
    assert space.specs[0]["disturbance"]["spectrum"]["freq_rad_per_rad"] == []  # no spectrum: no sinusoids
    p = mc.sample_parameters(space, np.arange(64))
    np.testing.assert_array_equal(p[SPEED], np.array([200.0, 350.0, 500.0])[np.arange(64) % 3])
    assert set(np.unique(p["disturbance.load_Nm"])) == {0.0, 1e-3}
    dj = np.abs(p["motor.inertia_kgm2"] / 1.83e-4 - 1)
    assert dj.max() <= 0.1 and dj.max() > 0.03 and dj.std() > 0
    torque = p["disturbance.sheets[0].torque_Nm"]
    assert torque.min() >= 1e-4 and torque.max() <= 1e-2
    assert np.all(np.abs(p["disturbance.sheets[0].first_sheet_rad"] - 20.0) <= 15.0)
    # No random variable: the nominal leaf, not drawn and no column.
    assert "motor.torque_constant_Nm_per_A" not in p
    sc = mc.scenarios(space, np.arange(4), "Hc2")
    np.testing.assert_array_equal(sc.motor.torque_constant_Nm_per_A, 0.028)
    assert list(space.speed_bin_edges()) == [125.0, 275.0, 425.0, 575.0]
    with pytest.raises(ValueError, match=r"ids must be in \[0, 64\)"):
        mc.sample_parameters(space, [64])


# --------------------------------------------------------------------------- failures
def test_injected_stalls_are_flagged_and_aggregates_have_no_nan(reference):
    space, ref = reference
    inj = ref[ref["injected"]]
    assert sorted(inj["id"].unique()) == [3, 11]
    assert (inj["status"] != Status.OK).all() and (inj["status_name"] != "ok").all()
    assert (inj["failed_at_update"] >= 1).all()
    assert ref.loc[~ref["injected"] & (ref["controller"] == "Hc2"), "status"].eq(0).all()
    assert np.isfinite(ref["deviation_rad"]).all()
    agg = mc.aggregate(ref, speed_bin_edges_rad_s=space.speed_bin_edges(),
                       controllers=space.controllers)
    # NaN (null) only in the valid-scenario statistics of groups without a valid scenario
    # (H_c1 stalls in the slowest bins); never elsewhere.
    assert not agg.drop(columns=list(VALID_STATS)).isna().any().any()
    assert (agg[list(VALID_STATS)].isna().any(axis=1) == (agg["n_valid"] == 0)).all()
    total = agg[agg["speed_bin"] == "all"].set_index("controller")
    assert (total["n_scenarios"] == 20).all()
    assert (total["n_valid"] + total["n_failed"] == 20).all()
    assert (total["n_failed"] >= 2).all()
    assert (total["n_stalled"] + total["n_nonfinite"] + total["n_overspeed"] == total["n_failed"]).all()
    hc2 = total.loc["Hc2"]
    assert hc2["n_failed"] == 2 and hc2["pass_rate"] <= 18 / 20
    binned = agg[agg["speed_bin"] != "all"]
    assert binned.groupby("controller")["n_scenarios"].sum().eq(20).all()


def test_injected_runaway_is_overspeed_for_every_controller(tmp_path):
    """A −1000 N·m load (the hardening issue's runaway: H_c1 and H_c2 at ~7,700 updates/s
    with status ok, the baseline "stalled") is OVERSPEED at the first update for all three
    controllers in the sweep; its neighbours are the rows of a sweep without it."""
    small = {"montecarlo": {"n_scenarios": 4, "chunk_size": 4, "controllers": ["Hc2", "Hc1", "baseline"],
                            "progress": False},
             "simulation": {"settle_s": 0.1, "print_s": 0.2}, "baseline": {"substeps": 2}}
    space = mc.MonteCarloSpace.from_config({**small, "montecarlo": {
        **small["montecarlo"], "inject_stall_ids": [1], "inject_stall_load_Nm": -1000.0}})
    t = mc.run_sweep(space, tmp_path / "runaway").table
    run = t[t["id"] == 1]
    assert (run["status"] == Status.OVERSPEED).all() and (run["status_name"] == "overspeed").all()
    assert (run["failed_at_update"] == 1).all() and not run["passed"].any()
    assert run["status_message"].str.contains("simulation.max_speed_fraction").all()
    plain = mc.run_sweep(mc.MonteCarloSpace.from_config(small), tmp_path / "plain").table
    others = t["id"] != 1
    assert (t.loc[others, "status"] == Status.OK).all()
    for col in ("deviation_rad", "update_rate_Hz", "mean_position_error_rad"):
        np.testing.assert_array_equal(t.loc[others, col].to_numpy(), plain.loc[others, col].to_numpy())
    agg = mc.aggregate(t, controllers=space.controllers)
    total = agg[agg["speed_bin"] == "all"].set_index("controller")
    assert (total["n_overspeed"] == 1).all() and (total["n_valid"] == 3).all()
    for name in space.controllers:  # the quantiles are those of the three valid rows
        valid = t[(t["controller"] == name) & others]["deviation_rad"]
        assert total.loc[name, "deviation_max_rad"] == valid.max()


def test_aggregate_drops_empty_groups_and_marks_all_failed_groups():
    t = pd.DataFrame({
        "controller": ["Hc2"] * 4, SPEED: [210.0, 220.0, 480.0, 490.0],
        "deviation_rad": [0.0, 0.0, 0.1, 0.3], "status": [1, 2, 0, 0],
        "update_rate_Hz": [0.0, 0.0, 76.0, 78.0], "cpu_load_pct": [0.1, 0.1, 0.2, 0.2],
    })
    agg = mc.aggregate(t, spec_deviation_rad=0.25, speed_bin_edges_rad_s=[200, 300, 400, 500])
    assert list(agg["speed_bin"]) == ["200–300", "400–500", "all"]  # 300–400 is empty: dropped
    low = agg.iloc[0]
    assert low["n_valid"] == 0 and low["n_stalled"] == 1 and low["n_nonfinite"] == 1
    # No valid scenario: null statistics (not +inf, which reads as a deviation), count 0.
    assert math.isnan(mc.QUANTILE_SENTINEL)
    assert low[list(VALID_STATS)].isna().all() and low["pass_rate"] == 0
    high = agg.iloc[1]
    assert high["deviation_max_rad"] == 0.3 and high["pass_rate"] == 0.5
    assert not agg.drop(columns=list(VALID_STATS)).isna().any().any()
    assert not agg.iloc[1:].isna().any().any()


VALID_STATS = ("deviation_p50_rad", "deviation_p95_rad", "deviation_p99_rad", "deviation_max_rad",
               "mean_update_rate_Hz", "mean_cpu_load_pct")
"""The aggregate statistics over the valid scenarios: null exactly when a group has none."""


# Speeds: the bin edges themselves (where a scenario could fall out of every bin, or into
# two) or anywhere in 200 … 500 rad/s. Deviations: exactly 0, the 0.25 rad spec (pass is
# <=) and 1 rad, or log-uniform over 1e-6 … 1 rad: never a subnormal (no physical
# deviation is 1e-310 rad, and quantiles over such values only measure rounding).
_SPEED_EDGES = [200.0, 300.0, 400.0, 500.0]
_speeds = st.one_of(st.sampled_from(_SPEED_EDGES), st.floats(200.0, 500.0))
def _deviation(e):  # not a lambda: old hypothesis versions read a lambda's source
    return min(1.0, max(1e-6, 10.0**e))


_deviations = st.one_of(st.sampled_from([0.0, 0.25, 1.0]), st.floats(-6.0, 0.0).map(_deviation))
_rows = st.lists(st.tuples(st.sampled_from(["Hc2", "baseline"]), _speeds, _deviations,
                           st.sampled_from([0, 0, 0, 1, 2, 3])),
                 min_size=1, max_size=60)


@settings(max_examples=40, deadline=None)
@given(rows=_rows)
# Always run, whatever a hypothesis version draws: every edge, ties, a group with no valid
# scenario (only failures), and a single row.
@example(rows=[("Hc2", 200.0, 0.0, 0), ("Hc2", 300.0, 0.25, 0), ("Hc2", 400.0, 0.25, 0),
               ("Hc2", 500.0, 1.0, 0), ("baseline", 500.0, 0.1, 1), ("baseline", 200.0, 0.0, 2)])
@example(rows=[("baseline", 350.0, 1e-6, 0)])
def test_aggregate_never_has_nan_and_counts_add_up(rows):
    t = pd.DataFrame(rows, columns=["controller", SPEED, "deviation_rad", "status"])
    t["update_rate_Hz"] = t[SPEED] / (2 * np.pi)
    t["cpu_load_pct"] = 0.01
    agg = mc.aggregate(t, speed_bin_edges_rad_s=[200.0, 300.0, 400.0, 500.0])
    # NaN only in the valid-scenario statistics, and there exactly for the groups without one.
    assert not agg.drop(columns=list(VALID_STATS)).isna().any().any()
    stats = agg[list(VALID_STATS)]
    assert (stats.isna().all(axis=1) == (agg["n_valid"] == 0)).all()
    assert (stats.isna().any(axis=1) == (agg["n_valid"] == 0)).all()
    assert (agg["n_scenarios"] > 0).all()
    assert (agg["n_valid"] + agg["n_stalled"] + agg["n_nonfinite"] + agg["n_overspeed"]
            == agg["n_scenarios"]).all()
    assert ((agg["pass_rate"] >= 0) & (agg["pass_rate"] <= 1)).all()
    for _, g in agg[agg["speed_bin"] != "all"].groupby("controller"):
        total = agg[(agg["speed_bin"] == "all") & (agg["controller"] == g["controller"].iloc[0])]
        assert g["n_scenarios"].sum() == total["n_scenarios"].iloc[0]
    valid = agg[agg["n_valid"] > 0]
    assert (valid["deviation_p50_rad"] <= valid["deviation_p95_rad"]).all()
    assert (valid["deviation_p99_rad"] <= valid["deviation_max_rad"]).all()
    assert agg.loc[agg["n_valid"] == 0, "deviation_max_rad"].isna().all()


def _failure_table(all_failed: str | None = None):
    """Every controller gets the same rows: 3 valid, a stall, a non-finite state and a
    runaway (over-speed, with the 134.7 rad it reached); ``all_failed`` fails every row."""
    rows = []
    for name in ("Hc2", "Hc1", "baseline"):
        for k, (dev, status) in enumerate([(0.1, 0), (0.2, 0), (0.3, 0), (5.0, 1), (0.0, 2), (134.7, 3)]):
            if name == all_failed:
                status = (1, 2, 3)[k % 3]
            rows.append({"controller": name, "id": k, SPEED: 250.0 + 40.0 * k,
                         "deviation_rad": dev, "status": status,
                         "update_rate_Hz": 7700.0 if status == 3 else 60.0, "cpu_load_pct": 0.1})
    return pd.DataFrame(rows)


def test_failed_rows_are_left_out_the_same_way_for_every_controller():
    agg = mc.aggregate(_failure_table(), spec_deviation_rad=0.25, speed_bin_edges_rad_s=[200, 400, 600],
                       controllers=["Hc2", "Hc1", "baseline"])
    total = agg[agg["speed_bin"] == "all"].set_index("controller")
    expected = np.quantile([0.1, 0.2, 0.3], [0.5, 0.95, 0.99, 1.0])
    for name in ("Hc2", "Hc1", "baseline"):
        row = total.loc[name]
        got = row[["deviation_p50_rad", "deviation_p95_rad", "deviation_p99_rad", "deviation_max_rad"]]
        np.testing.assert_allclose(got.to_numpy(float), expected, rtol=1e-15)  # not 134.7, not 5
        assert (row["n_valid"], row["n_stalled"], row["n_nonfinite"], row["n_overspeed"]) == (3, 1, 1, 1)
        assert row["pass_rate"] == pytest.approx(2 / 6)
        assert row["mean_update_rate_Hz"] == 60.0  # the runaway's 7,700/s is not a valid rate
    # The same numbers for every controller, bin by bin.
    per = [agg[agg["controller"] == n].drop(columns="controller").reset_index(drop=True)
           for n in ("Hc2", "Hc1", "baseline")]
    pd.testing.assert_frame_equal(per[0], per[1])
    pd.testing.assert_frame_equal(per[0], per[2])
    # The upper bin (ids 4, 5: non-finite and over-speed) has no valid scenario: count 0, null.
    high = agg[agg["speed_bin"] == "400–600"]
    assert (high["n_valid"] == 0).all() and high[list(VALID_STATS)].isna().all().all()


def test_an_all_failed_group_is_null_in_every_table_format(tmp_path):
    from edcjax.output import Output

    agg = mc.aggregate(_failure_table(all_failed="Hc1"), speed_bin_edges_rad_s=[200, 400, 600],
                       controllers=["Hc2", "Hc1", "baseline"])
    hc1 = (agg["controller"] == "Hc1").to_numpy()
    assert (agg.loc[hc1, "n_valid"] == 0).all() and (agg.loc[hc1, "n_failed"] == [4, 2, 6]).all()
    failed = (agg["n_valid"] == 0).to_numpy()  # all of H_c1's, and every upper bin
    assert failed.sum() == 5 and failed[hc1].all()
    out = Output(tmp_path, kind="montecarlo", config={})
    job.write_aggregates(out, agg, 0.25)
    job.aggregate_values(out, agg)
    out.finish()
    tables = tmp_path / "tables"
    # Parquet: null (not NaN, not inf) exactly in the valid statistics of the failed groups.
    pt = pq_read(tables / "aggregates.parquet")
    for col in VALID_STATS:
        assert pt.column(col).is_null().to_pylist() == failed.tolist(), col
    assert sum(pt.column(c).null_count for c in pt.column_names if c not in VALID_STATS) == 0
    # CSV: empty fields, read back as NaN; never "inf".
    text = (tables / "aggregates.csv").read_text()
    assert "inf" not in text and "null" not in text
    header, *lines = text.splitlines()
    cols = header.split(",")
    for line, is_failed in zip(lines, failed):
        cells = dict(zip(cols, line.split(",")))
        assert all((cells[c] == "") == is_failed for c in VALID_STATS), line
    back = pd.read_csv(tables / "aggregates.csv")
    assert (back[list(VALID_STATS)].isna().any(axis=1).to_numpy() == failed).all()
    # Markdown: "null" in those cells, "nan"/"inf" nowhere.
    md = (tables / "aggregates.md").read_text()
    assert "nan" not in md.lower().replace("nonfinite", "") and "inf" not in md
    md_rows = [r for r in md.splitlines() if r.startswith(("| Hc2 |", "| Hc1 |", "| baseline |"))]
    assert len(md_rows) == len(agg)
    for r, is_failed in zip(md_rows, failed):
        assert r.count("| null ") == (len(VALID_STATS) if is_failed else 0), r
    # JSON: strict JSON (no NaN literal), null for the statistics, count 0.
    summary = json.loads((tmp_path / "summary.json").read_text(),
                         parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert summary["Hc1.deviation_max_rad"] is None and summary["Hc1.deviation_p99_rad"] is None
    assert summary["Hc1.n_valid"] == 0 and summary["Hc1.n_overspeed"] == 2
    assert summary["Hc2.deviation_max_rad"] == pytest.approx(0.3)


def pq_read(path):
    import pyarrow.parquet as pq

    return pq.read_table(path)


# --------------------------------------------------------------------------- resume
def test_resume_after_sigkill_at_several_points(reference, tmp_path, cache):
    """Kill the sweep (3 chunks of 7) with SIGKILL after chunk 0, resume and kill after
    chunk 1, resume to the end: the tables equal an uninterrupted run, nothing is
    recomputed, no id is missing or duplicated."""
    _, ref = reference
    table = _config()
    out = tmp_path / "sweep"
    chunks = out / "chunks"
    p = _sweep_process(table, out, kill_at=0, cache=cache)
    p.communicate(timeout=300)
    assert p.returncode == -signal.SIGKILL
    assert sorted(f.name for f in chunks.glob("chunk_*.parquet")) == ["chunk_00000.parquet"]
    first = {f.name: f.stat().st_mtime_ns for f in chunks.glob("chunk_*.parquet")}
    # Debris of a kill during a write must not matter.
    (chunks / ".chunk_00002.parquet.abc.tmp").write_bytes(b"half a parquet file")

    p = _sweep_process(table, out, kill_at=1, resume=True, cache=cache)
    p.communicate(timeout=300)
    assert p.returncode == -signal.SIGKILL
    assert sorted(f.name for f in chunks.glob("chunk_*.parquet")) == [
        "chunk_00000.parquet", "chunk_00001.parquet"]
    second = {f.name: f.stat().st_mtime_ns for f in chunks.glob("chunk_*.parquet")}
    assert second["chunk_00000.parquet"] == first["chunk_00000.parquet"]

    p = _sweep_process(table, out, resume=True, cache=cache)
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr[-3000:]
    info = json.loads(stdout.strip().splitlines()[-1])
    assert info["reused"] == [0, 1] and info["computed"] == [2]
    final = {f.name: f.stat().st_mtime_ns for f in chunks.glob("chunk_*.parquet")}
    assert {k: final[k] for k in second} == second
    assert not list(chunks.glob(".*.tmp"))
    got = pd.read_parquet(out / "table.parquet")
    pd.testing.assert_frame_equal(got, ref, check_exact=True)
    assert not got.duplicated(["id", "controller", "group"]).any()
    assert sorted(got["id"].unique()) == list(range(20))
    m = json.loads((chunks / "manifest.json").read_text())
    assert m["config_hash"] == mc.MonteCarloSpace.from_config(table).sweep_hash
    assert m["seed"] == 7 and m["x64"] is True and m["devices"] and m["versions"]["jax"]


def test_resume_refuses_another_config_and_fresh_run_restarts(tmp_path):
    space = _space(controllers=["Hc2"], chunk_size=10)
    first = mc.run_sweep(space, tmp_path)
    assert first.chunks_computed == [0, 1]
    again = mc.run_sweep(space, tmp_path, resume=True)
    assert again.chunks_computed == [] and again.chunks_reused == [0, 1]
    pd.testing.assert_frame_equal(again.table, first.table, check_exact=True)
    with pytest.raises(ConfigError) as err:
        mc.run_sweep(_space(controllers=["Hc2"], chunk_size=10, seed=8), tmp_path, resume=True)
    msg = str(err.value)
    assert msg.startswith("montecarlo.resume: cannot resume") and "\n" not in msg
    # Keys that do not change a row (spec, worst_k, progress) keep the hash.
    assert _space(controllers=["Hc2"], chunk_size=10, spec_deviation_rad=0.2,
                  worst_k=9).sweep_hash == space.sweep_hash
    fresh = mc.run_sweep(_space(controllers=["Hc2"], chunk_size=10, seed=8), tmp_path)
    assert fresh.chunks_computed == [0, 1] and not fresh.table.equals(first.table)


def test_processes_take_interleaved_chunks(reference, tmp_path):
    _, ref = reference
    space = _space()
    assert mc.chunks_for_process(space, 0, 2) == [0, 2] and mc.chunks_for_process(space, 1, 2) == [1]
    a = mc.run_sweep(space, tmp_path, process_index=0, process_count=2)
    assert a.chunks_computed == [0, 2] and a.table is None and a.missing_chunks == [1]
    b = mc.run_sweep(space, tmp_path, process_index=1, process_count=2)
    assert b.chunks_computed == [1] and b.table is None  # only process 0 collects
    pd.testing.assert_frame_equal(mc.collect(space, tmp_path), ref, check_exact=True)


# --------------------------------------------------------------------------- config
def _with(path: str, value):
    """The job config (kind, [montecarlo], the scenario tables) with one dotted key set."""
    from edcjax.config import parse_key_path

    cfg = {"kind": "montecarlo", **_config()}
    node = cfg
    keys = parse_key_path(path)
    for k in keys[:-1]:
        node = node.setdefault(k, {}) if isinstance(k, str) else node[k]
    node[keys[-1]] = value
    return cfg


BAD = {
    "empty speed range": (_with(SPEED, {"distribution": "uniform", "min": 500.0, "max": 200.0}),
                          "reference.speed_rad_s.min: empty range"),
    "speed range reaching 0": (_with(SPEED, {"distribution": "normal", "mean": 300.0, "std": 150.0}),
                               "reference.speed_rad_s: the distribution reaches -150, must be > 0"),
    "negative tolerance": (_with("motor.inertia_kgm2", {"distribution": "uniform", "pct": -5.0}),
                           "motor.inertia_kgm2.pct: must be >= 0"),
    "tolerance beyond nominal": (_with("motor.resistance_ohm", {"distribution": "normal", "pct": 40.0}),
                                 "motor.resistance_ohm: the distribution reaches -0.2, must be > 0"),
    "1/f down to 0": (_with("disturbance.spectrum.component", [
        {"shape": "power_law", "freq_lo_rad_per_rad": 0.0, "freq_hi_rad_per_rad": 0.05, "rms_Nm": 1e-4}]),
        "disturbance.spectrum.component[0].freq_lo_rad_per_rad: the PSD ν^-1 is not integrable"),
    "grid too coarse": (_with("disturbance.spectrum.component", [
        {"shape": "band", "center_rad_per_rad": 8e-3, "half_width_rad_per_rad": 1e-4, "rms_Nm": 1e-4}]),
        "disturbance.spectrum.component[0].shape: the frequency grid is too coarse"),
    "too many scenarios": (_with("montecarlo.n_scenarios", 2**32 + 1),
                           "montecarlo.n_scenarios: 4294967297 scenarios exceed the uint32"),
    "unknown top-level key": ({**_with("montecarlo.seed", 7), "bogus": 1}, "bogus: unknown key"),
    "unknown montecarlo key": (_with("montecarlo.n_scenario", 5), "montecarlo.n_scenario: unknown key"),
    "old montecarlo sub-table": (_with("montecarlo.tolerance", {}), "montecarlo.tolerance: unknown key"),
    "unknown nested key": (_with("disturbance.sheets[0].torque_nm", 1.0),
                           "disturbance.sheets[0].torque_nm: unknown key"),
    "unknown distribution key": (_with("disturbance.load_Nm", {"distribution": "uniform", "min": 0.0,
                                                               "max": 1.0, "mode": 0.5}),
                                 "disturbance.load_Nm.mode: unknown key"),
    "unknown controller": (_with("montecarlo.controllers", ["Hc2", "PID"]), "montecarlo.controllers: must be"),
    "injected id out of range": (_with("montecarlo.inject_stall_ids", [3, 20]),
                                 "montecarlo.inject_stall_ids: ids must"),
    "rerun id out of range": (_with("montecarlo.rerun_id", 20), "montecarlo.rerun_id: must be < n_scenarios"),
    "nip longer than the slowest pitch": (_with("disturbance.sheets[0].nip_length_rad", 160.0),
                                          "disturbance.sheets[0].nip_length_rad: nip_length_rad + "
                                          "(entry_width_rad + exit_width_rad)/2 = 166.3 is not below"),
    "nip shorter than its centred ramps": (_with("disturbance.sheets[0].nip_length_rad", 5.0),
                                           "disturbance.sheets[0].entry_width_rad: (entry_width_rad + "
                                           "exit_width_rad)/2 = 6.3 exceeds nip_length_rad = 5"),
    "chunk size zero": (_with("montecarlo.chunk_size", 0), "montecarlo.chunk_size: must be >= 1"),
    # Sizes derived from other keys are bounded before anything is compiled (check_budget):
    # the key that made the run large, the estimate and the limit.
    "huge print window": (_with("simulation.print_s", 1e7),
                          "simulation.print_s: makes the run too large: 7.96e+08 steps "
                          "(pulses of the event-driven window) x 40 scenarios x 4 sub-steps"),
    "huge settle window": (_with("simulation.settle_s", 1e6),
                           "simulation.settle_s: makes the trace too large: 7.96e+07 steps "
                           "(pulses of the event-driven traces) x 4 scenarios x 7 fields"),
    "too many scenarios for the limit": (_with("montecarlo.n_scenarios", 200_000_000),
                                         "montecarlo.n_scenarios: makes the run too large"),
    "traces too large": ({**_with("montecarlo.worst_k", 1000),
                          "simulation": {"settle_s": 0.2, "print_s": 3e4}},
                         "simulation.print_s: makes the trace too large"),
    "absurd speed": (_with(SPEED, {"distribution": "grid", "values": [300.0, 1e9]}),
                     "reference.speed_rad_s: the distribution reaches 1e+09, must be <= 100000"),
    "absurd window speed": (_with("montecarlo.window_speed_rad_s", 2e5),
                            "montecarlo.window_speed_rad_s: 200000 rad/s, above 100000 rad/s"),
    "sample period 1 ns": (_with("baseline.sample_period_s", 1e-9),
                           "baseline.sample_period_s: must be >= 1e-05"),
    "sample period 1 us": (_with("baseline.sample_period_s", 1e-6),
                           "baseline.sample_period_s: must be >= 1e-05"),
    "baseline samples over the limit": (
        {**_with("montecarlo.n_scenarios", 2_000_000),
         "montecarlo": {**MONTECARLO, "n_scenarios": 2_000_000, "controllers": ["baseline"],
                        "inject_stall_ids": []},
         "baseline": {"sample_period_s": 2e-5}},
        "baseline.sample_period_s: makes the run too large"),
    "over-speed bound not above 1": (_with("simulation.max_speed_fraction", 1.0),
                                     "simulation.max_speed_fraction: must be > 1"),
    "static leaf drawn": (_with("controller.sign", {"distribution": "choice", "values": [-1.0, 1.0]}),
                          "controller.sign: cannot be drawn"),
    "missing table": ({"kind": "montecarlo"}, "montecarlo: is required"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_is_one_line_config_error(case):
    config, expected = BAD[case]
    with pytest.raises(ConfigError) as err:
        job.validate(config)
    msg = str(err.value)
    assert msg.startswith(expected), msg
    assert "\n" not in msg


def test_chunk_is_capped_at_the_scenario_count():
    """24 scenarios are one chunk of 24 (padded to 32), not a chunk of 1,024; the config
    (and so the sweep hash) keeps its chunk_size."""
    space = _space(n_scenarios=24, chunk_size=1024, inject_stall_ids=[])
    assert space.chunk_size == 24 and space.n_chunks == 1 and space.config["chunk_size"] == 1024
    assert sampling._padded_size(mc.chunk_ids(space, 0).size, space.chunk_size) == 32 * jax.local_device_count()
    assert _space(n_scenarios=24, chunk_size=10, inject_stall_ids=[]).chunk_size == 10


def test_experiment_configs_validate():
    from edcjax.config import load_toml

    big = mc.MonteCarloSpace(job.validate(load_toml(ROOT / "experiments" / "robustness.toml"))["space"])
    assert big.n_scenarios >= 10_000
    assert big.controllers == ("Hc2", "Hc1", "baseline")
    assert big.variable(SPEED).support == (200.0, 500.0)
    smoke = job.validate(load_toml(ROOT / "experiments" / "robustness_smoke.toml"))["montecarlo"]
    assert smoke["n_scenarios"] <= 100


def test_cpu_load_column_follows_the_cpu_load_model(reference):
    from edcjax.cpuload import EventDrivenSpec, TimeDrivenBaselineSpec, baseline_load, edc_load

    _, ref = reference
    for name, f in (("Hc2", lambda w: edc_load(w, EventDrivenSpec(ppr=1))),
                    ("baseline", lambda w: baseline_load(w, TimeDrivenBaselineSpec(Ts_s=0.004, ppr=12)))):
        rows = ref[ref["controller"] == name].head(3)
        for w, load in zip(rows[SPEED], rows["cpu_load_pct"]):
            assert load == pytest.approx(100 * f(w), rel=1e-12)


# --------------------------------------------------------------------------- the job
def test_job_writes_tables_figures_and_reruns_by_id(tmp_path, monkeypatch):
    """``edcjax run robustness_smoke.toml``: every table, figure and the worst traces; then
    ``montecarlo.rerun_id`` re-runs one scenario with its traces."""
    from edcjax import cli
    from edcjax.jobs import KINDS

    monkeypatch.setitem(KINDS, "montecarlo", "edcjax.jobs.montecarlo")
    cfg = ROOT / "experiments" / "robustness_smoke.toml"
    out = tmp_path / "smoke"
    assert cli.main(["run", str(cfg), "--out", str(out)]) == 0
    for name in ("scenarios.parquet", "scenarios.csv", "aggregates.parquet", "aggregates.csv",
                 "aggregates.md", "worst.md"):
        assert (out / "tables" / name).is_file(), name
    for name in ("deviation_histogram", "worst_case_vs_speed", "pass_rate_vs_speed", "worst_traces"):
        assert (out / "figures" / f"{name}.png").is_file(), name
    table = pd.read_parquet(out / "tables" / "scenarios.parquet")
    for col in ("id", SPEED, "controller", "group", "deviation_rad", "mean_position_error_rad",
                "status", "status_message", "update_rate_Hz", "cpu_load_pct", "motor.inertia_kgm2",
                "disturbance.load_Nm", "disturbance.sheets[0].torque_Nm",
                "disturbance.sheets[0].first_sheet_rad"):
        assert col in table.columns, col
    agg = pd.read_csv(out / "tables" / "aggregates.csv")
    assert not agg.isna().any().any()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["chunks_computed"] >= 1 and summary["chunks_reused"] == 0
    worst = pd.read_parquet(out / "traces" / "worst_Hc2.parquet")
    assert worst["id"].nunique() == 2 and "position_error_rad" in worst.columns

    # A resume through the environment recomputes nothing.
    monkeypatch.setenv("EDCJAX_RESUME", "1")
    assert cli.main(["run", str(cfg), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["chunks_computed"] == 0 and summary["chunks_reused"] >= 1
    monkeypatch.delenv("EDCJAX_RESUME")

    rerun_out = tmp_path / "rerun"
    wid = int(worst["id"].iloc[0])
    assert cli.main(["run", str(cfg), "--out", str(rerun_out), "--set", f"montecarlo.rerun_id={wid}"]) == 0
    rr = pd.read_csv(rerun_out / "tables" / "rerun.csv")
    row = table[(table["id"] == wid) & (table["controller"] == "Hc2")].iloc[0]
    assert rr.loc[rr["controller"] == "Hc2", "deviation_rad"].iloc[0] == pytest.approx(
        row["deviation_rad"], rel=1e-15)
    assert (rerun_out / "traces" / f"rerun_{wid}_Hc2.csv").is_file()
    assert not (rerun_out / "chunks").exists()


def test_cli_bad_config_exits_2(tmp_path, monkeypatch, capsys):
    from edcjax import cli
    from edcjax.jobs import KINDS

    monkeypatch.setitem(KINDS, "montecarlo", "edcjax.jobs.montecarlo")
    text = (ROOT / "experiments" / "robustness_smoke.toml").read_text() + "\n[montecarlo.bogus]\nx = 1\n"
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "edcjax: error: montecarlo.bogus: unknown key"
    assert not (tmp_path / "o").exists()


def test_aggregate_timing_statistics_are_null_safe():
    """With update timing in the sweep the aggregates carry the overrun rate per release, the
    skipped fraction, the mean of the mean delays, the largest max delay and the update's own
    utilisation, over the valid scenarios; a loop without timing (NaN utilisation and delays)
    gets null there, and no statistic is a NaN from the arithmetic (docs/timing.md §4)."""
    nan = float("nan")
    t = pd.DataFrame({
        "controller": ["Hc2"] * 4 + ["baseline"] * 2, SPEED: [300.0, 320.0, 340.0, 360.0, 300.0, 320.0],
        "deviation_rad": [0.1, 0.2, 0.3, 9.0, 0.1, 0.1], "status": [0, 0, 0, 1, 0, 0],
        "update_rate_Hz": [50.0] * 6, "cpu_load_pct": [0.125] * 6,  # binary-exact: means compare with ==
        "n_releases": [100, 100, 100, 100, 50, 50],
        "overruns": [2, 0, 4, 50, 0, 0], "skipped_updates": [1, 0, 1, 50, 0, 0],
        # the third scenario produced no output in its window: no delay measured (NaN)
        "mean_delay_s": [1e-3, 2e-3, nan, 9.0, nan, nan], "max_delay_s": [3e-3, 5e-3, nan, 9.0, nan, nan],
        "update_utilisation_pct": [1.0, 2.0, 3.0, 99.0, nan, nan],
    })
    agg = mc.aggregate(t, speed_bin_edges_rad_s=[250.0, 400.0]).set_index(["controller", "speed_bin"])
    hc2 = agg.loc[("Hc2", "all")]
    # the stalled fourth scenario is left out, as for the deviation statistics
    assert hc2["overrun_rate_per_release"] == 6 / 300 and hc2["skipped_fraction"] == 2 / 300
    assert hc2["mean_delay_s"] == 1.5e-3 and hc2["max_delay_s"] == 5e-3
    assert hc2["mean_update_utilisation_pct"] == 2.0 and hc2["mean_cpu_load_pct"] == 0.125
    assert not agg.loc["Hc2"].isna().any().any()
    base = agg.loc[("baseline", "all")]
    assert base[list(mc.TIMING_AGGREGATE_COLUMNS)].isna().all()  # no timing: null, not 0
    assert not base.drop(list(mc.TIMING_AGGREGATE_COLUMNS)).isna().any()
    # a sweep without timing keeps its columns as before
    plain = mc.aggregate(t.drop(columns=["n_releases", "update_utilisation_pct"]))
    assert not set(mc.TIMING_AGGREGATE_COLUMNS) & set(plain.columns) - {"mean_delay_s", "max_delay_s"}
    assert "mean_delay_s" not in plain.columns


def test_update_utilisation_is_the_mean_execution_time_times_the_rate():
    """update_utilisation_pct = mean C × update rate × 100 (docs/timing.md §1: uniform mean
    b + s/2; normal: the ±3σ-truncated, clipped mean), the drawn spread per scenario; NaN for a
    loop without timing. cpu_load_pct (the CPU-load model) does not read the timing."""
    from edcjax.montecarlo.sweep import update_utilisation_pct
    from edcjax.schema.scenario import execution_mean_s

    cfg = {"montecarlo": {"n_scenarios": 8, "chunk_size": 8, "seed": 1, "controllers": ["Hc2", "baseline"],
                          "progress": False},
           "reference": {"speed_rad_s": {"distribution": "uniform", "min": 300.0, "max": 400.0}},
           "controller": {"timing": {"execution_time_s": 2e-5, "execution_spread_s": {
               "distribution": "uniform", "min": 0.0, "max": 1e-4}}},
           "simulation": {"settle_s": 0.1, "print_s": 0.1}}
    space = mc.MonteCarloSpace.from_config(cfg)
    params = mc.sample_parameters(space, np.arange(8))
    rate = np.linspace(50.0, 60.0, 8)
    s = np.asarray(params["controller.timing.execution_spread_s"])
    assert len(set(s.tolist())) == 8
    np.testing.assert_allclose(update_utilisation_pct(space, "Hc2", 0, params, rate),
                               100.0 * (2e-5 + 0.5 * s) * rate, rtol=1e-14)  # two roundings apart
    assert np.isnan(update_utilisation_pct(space, "baseline", 0, params, rate)).all()
    cfg["controller"]["timing"] = {"execution_time_s": 2e-5, "execution_spread_s": 1e-5,
                                   "execution_distribution": "normal"}
    normal = mc.MonteCarloSpace.from_config(cfg)
    np.testing.assert_allclose(update_utilisation_pct(normal, "Hc2", 0, mc.sample_parameters(normal, np.arange(8)),
                                                      rate),
                               100.0 * execution_mean_s("normal", 2e-5, 1e-5) * rate, rtol=1e-14)
    np.testing.assert_array_equal(space.cpu_load_pct("Hc2", rate), normal.cpu_load_pct("Hc2", rate))
