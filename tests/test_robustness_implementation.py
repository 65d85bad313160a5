"""Issue 19's acceptance: the robustness study over implementation effects.

- :mod:`edcjax.montecarlo.by_leaf` (pass rate and deviation against every drawn leaf) on
  synthetic per-scenario tables whose answers are counted by hand here;
- the figure of deviation against the computational delay, coloured by PPR
  (:func:`edcjax.plots.deviation_vs_delay_plot`), its artists read back;
- ``experiments/robustness_implementation.toml`` in its ``--fast`` form through
  ``edcjax run`` (the CLI): a column per drawn leaf, the by-leaf aggregates, the figure, and
  three PPR groups for H_c2 against one for the baseline.
"""

import math
from collections import namedtuple

import numpy as np
import pandas as pd
import pytest

from edcjax import plots
from edcjax.montecarlo import by_leaf as bl
from edcjax.status import Status

SPEC = 0.25
Variable = namedtuple("Variable", "path rv support structural column")  # the Space API's fields


def _table(n=100, seed=0):
    """Two controllers on the same ids; H_c2 in three PPR groups (ids split over them as the
    grid would), the baseline in one. Deviation = 0.5·delay (so the pass rate against the
    delay is known exactly), a few stalls with NaN deviation."""
    rng = np.random.default_rng(seed)
    ids = np.arange(n)
    delay = rng.uniform(0.0, 0.6, n)
    kd = rng.uniform(10.8, 13.2, n)
    rows = []
    for g, ppr in enumerate((1, 2, 4)):
        rows.append(pd.DataFrame({"id": ids, "controller": "Hc2", "group": g, "encoder.ppr": ppr,
                                  "controller.delay_fraction": delay, "controller.kd": kd,
                                  "baseline.delay_fraction": delay[::-1].copy(),
                                  "deviation_rad": 0.5 * delay * ppr,
                                  "status": int(Status.OK)}))
    rows.append(pd.DataFrame({"id": ids, "controller": "baseline", "group": 0, "encoder.ppr": 1,
                              "controller.delay_fraction": delay, "controller.kd": kd,
                              "baseline.delay_fraction": delay[::-1].copy(),
                              "deviation_rad": 0.3 + 0.0 * delay, "status": int(Status.OK)}))
    t = pd.concat(rows, ignore_index=True)
    return t


LEAVES = [bl.Leaf("controller.delay_fraction", "controller.delay_fraction", "continuous", (0.0, 0.6)),
          bl.Leaf("baseline.delay_fraction", "baseline.delay_fraction", "continuous", (0.0, 0.6)),
          bl.Leaf("controller.kd", "controller.kd", "continuous", (10.8, 13.2)),
          bl.Leaf("encoder.ppr", "encoder.ppr", "discrete")]


def test_continuous_leaf_equal_width_bins_and_exact_pass_rates():
    t = _table()
    agg = bl.aggregate_by_leaf(t, LEAVES, spec_deviation_rad=SPEC)
    rows = agg[(agg["controller"] == "Hc2") & (agg["group"] == -1)
               & (agg["leaf"] == "controller.delay_fraction")]
    assert len(rows) == bl.N_BINS == 5
    np.testing.assert_allclose(rows["bin_lo"], [0.0, 0.12, 0.24, 0.36, 0.48], atol=1e-12)
    np.testing.assert_allclose(rows["bin_hi"], [0.12, 0.24, 0.36, 0.48, 0.6], atol=1e-12)
    h = t[t["controller"] == "Hc2"]
    x = h["controller.delay_fraction"].to_numpy()
    for _, r in rows.iterrows():
        sel = (x >= r["bin_lo"]) & ((x < r["bin_hi"]) | (r["bin_index"] == 4))
        d = h["deviation_rad"].to_numpy()[sel]
        assert r["n"] == sel.sum() and r["n_failed"] == 0
        assert r["pass_rate"] == pytest.approx(np.mean(d <= SPEC), abs=0)
        assert r["deviation_max_rad"] == d.max()
    # every scenario is in exactly one bin: the counts add up to the controller's rows
    assert rows["n"].sum() == len(h)
    # deviation = 0.5·f·PPR: the 1 PPR group passes for f ≤ 0.5 (bins 0–3 lie below 0.48),
    # the 4 PPR group (2·f) for f ≤ 0.125 (bin 0, f < 0.12, passes; from bin 2, f ≥ 0.24, none)
    g4 = agg[(agg["controller"] == "Hc2") & (agg["group_label"] == "encoder.ppr=4")
             & (agg["leaf"] == "controller.delay_fraction")]
    assert g4["pass_rate"].iloc[0] == pytest.approx(1.0)  # f < 0.12: 2·f < 0.24
    assert (g4["pass_rate"].iloc[2:] == 0.0).all()
    g1 = agg[(agg["controller"] == "Hc2") & (agg["group_label"] == "encoder.ppr=1")
             & (agg["leaf"] == "controller.delay_fraction")]
    assert (g1["pass_rate"].iloc[:4] == 1.0).all()


def test_groups_and_discrete_leaves_and_which_leaves_a_controller_reads():
    agg = bl.aggregate_by_leaf(_table(), LEAVES, spec_deviation_rad=SPEC)
    h = agg[agg["controller"] == "Hc2"]
    assert sorted(h["group"].unique()) == [-1, 0, 1, 2]
    assert set(h["group_label"]) == {"all", "encoder.ppr=1", "encoder.ppr=2", "encoder.ppr=4"}
    ppr = h[(h["leaf"] == "encoder.ppr") & (h["group"] == -1)]
    assert ppr["bin"].tolist() == ["1", "2", "4"] and (ppr["n"] == 100).all()
    assert (ppr["bin_lo"] == ppr["bin_hi"]).all() and ppr["bin_lo"].tolist() == [1.0, 2.0, 4.0]
    # the event-driven controller does not read baseline.*; the baseline reads neither
    # controller.* nor encoder.*, and has one group (no per-group rows)
    assert "baseline.delay_fraction" not in set(h["leaf"])
    b = agg[agg["controller"] == "baseline"]
    assert set(b["leaf"]) == {"baseline.delay_fraction"}
    assert set(b["group"]) == {-1}
    assert b["pass_rate"].eq(0.0).all() and b["n"].sum() == 100  # 0.3 rad > spec everywhere


def test_a_per_group_block_has_no_row_for_its_own_structural_leaf():
    agg = bl.aggregate_by_leaf(_table(), LEAVES, spec_deviation_rad=SPEC)
    h = agg[agg["controller"] == "Hc2"]
    assert set(h.loc[h["group"] == -1, "leaf"]) >= {"encoder.ppr", "controller.delay_fraction"}
    for g in (0, 1, 2):
        assert "encoder.ppr" not in set(h.loc[h["group"] == g, "leaf"])
        assert "controller.delay_fraction" in set(h.loc[h["group"] == g, "leaf"])
    # the pooled rows count each id once per group: 3 groups × 100 ids
    pooled = h[(h["group"] == -1) & (h["leaf"] == "controller.delay_fraction")]
    assert pooled["n"].sum() == 300


def test_failed_scenarios_fail_and_no_statistic_is_nan():
    t = _table(n=40)
    h = t.index[t["controller"] == "Hc2"][:7]
    t.loc[h, "status"] = int(Status.STALLED)
    t.loc[h[:4], "deviation_rad"] = np.nan          # a failure may have no deviation at all
    t.loc[h[4:], "deviation_rad"] = 1e-6            # or a small one from before it failed
    agg = bl.aggregate_by_leaf(t, LEAVES, spec_deviation_rad=SPEC)
    stats = ["n", "n_failed", "n_passed", "pass_rate", "deviation_p50_rad", "deviation_p95_rad",
             "deviation_max_rad"]
    assert not agg[stats].isna().any().any()
    allh = agg[(agg["controller"] == "Hc2") & (agg["group"] == -1)
               & (agg["leaf"] == "controller.delay_fraction")]
    assert allh["n_failed"].sum() == 7
    hc2 = t[t["controller"] == "Hc2"]
    expect_pass = ((hc2["status"] == 0) & (hc2["deviation_rad"] <= SPEC)).sum()
    assert allh["n_passed"].sum() == expect_pass  # the stalls with 1e-6 rad do not pass
    failed_bins = allh[allh["n_failed"] > 0]
    assert np.isinf(failed_bins["deviation_max_rad"]).all()
    # a bin whose failures are fewer than half keeps a finite median that is a real deviation
    for _, r in allh.iterrows():
        if r["n_failed"] < r["n"] / 2:
            assert math.isfinite(r["deviation_p50_rad"])
            assert r["deviation_p50_rad"] in set(hc2["deviation_rad"].dropna())


def test_all_failed_bin_has_zero_pass_rate_and_inf_quantiles():
    t = pd.DataFrame({"controller": "Hc2", "status": int(Status.NONFINITE), "deviation_rad": np.nan,
                      "controller.delay_fraction": [0.1, 0.2, 0.3]})
    agg = bl.aggregate_by_leaf(t, [LEAVES[0]], spec_deviation_rad=SPEC, n_bins=1)
    assert len(agg) == 1
    r = agg.iloc[0]
    assert (r["n"], r["n_failed"], r["n_passed"], r["pass_rate"]) == (3, 3, 0, 0.0)
    assert r["deviation_p50_rad"] == r["deviation_max_rad"] == math.inf


def test_observed_range_loguniform_bins_empty_bins_and_edges():
    t = pd.DataFrame({"controller": "Hc2", "status": 0,
                      "deviation_rad": [0.1, 0.2, 0.3, 0.4],
                      "motor.inductance_H": [5e-4, 6e-4, 1.9e-3, 2e-3],
                      "x": [1.0, 1.0, 3.0, 5.0]})
    ind = bl.Leaf("motor.inductance_H", "motor.inductance_H", "continuous", (5e-4, 2e-3), log=True)
    agg = bl.aggregate_by_leaf(t, [ind, "x"], spec_deviation_rad=SPEC, n_bins=2)
    li = agg[agg["leaf"] == "motor.inductance_H"]
    np.testing.assert_allclose(li["bin_hi"].iloc[0], 1e-3, rtol=1e-12)  # geometric midpoint
    assert li["n"].tolist() == [2, 2]
    x = agg[agg["leaf"] == "x"]  # a bare column: its observed range 1–5, the top edge closed
    assert x["bin_lo"].tolist() == [1.0, 3.0] and x["n"].tolist() == [2, 2]
    # empty bins are dropped
    agg5 = bl.aggregate_by_leaf(t, ["x"], spec_deviation_rad=SPEC, n_bins=4)
    assert agg5["bin_index"].tolist() == [0, 2, 3] and agg5["n"].sum() == 4
    with pytest.raises(ValueError, match="n_bins"):
        bl.aggregate_by_leaf(t, ["x"], spec_deviation_rad=SPEC, n_bins=0)


def test_leaves_from_space_variables():
    class Space:
        variables = (
            Variable("controller.delay_fraction", {"distribution": "uniform", "min": 0.0, "max": 0.6},
                     (0.0, 0.6), False, "controller.delay_fraction"),
            Variable("motor.inductance_H", {"distribution": "loguniform", "min": 5e-4, "max": 2e-3},
                     (5e-4, 2e-3), False, "motor.inductance_H"),
            Variable("encoder.ppr", {"distribution": "grid", "values": [1, 2, 4]}, None, True,
                     "encoder.ppr"),
            Variable("controller.voltage_limit_V", {"distribution": "choice", "values": [12, 24]},
                     None, False, "controller.voltage_limit_V"),
            Variable("motor.resistance_ohm", {"distribution": "fixed", "value": 1.0}, None, False,
                     "motor.resistance_ohm"),
        )

    leaves = bl.leaves_from_space(Space())
    assert [lf.path for lf in leaves] == ["controller.delay_fraction", "motor.inductance_H",
                                          "encoder.ppr", "controller.voltage_limit_V"]
    assert [lf.kind for lf in leaves] == ["continuous", "continuous", "discrete", "discrete"]
    assert leaves[1].log and not leaves[0].log and leaves[0].support == (0.0, 0.6)


def test_delay_frame_converts_fractions_to_ms():
    t = _table(n=10)
    t["reference.speed_rad_s"] = 314.0
    f = bl.delay_frame(t, sample_period_s=0.004)
    h = f[f["controller"] == "Hc2"]
    b = f[f["controller"] == "baseline"]
    assert sorted(h["ppr"].unique()) == [1, 2, 4] and (b["ppr"] == 0).all()
    np.testing.assert_allclose(h["delay_ms"], h["delay_fraction"] * 2 * np.pi / (h["ppr"] * 314.0) * 1e3,
                               rtol=1e-12)
    np.testing.assert_allclose(b["delay_ms"], b["delay_fraction"] * 4.0, rtol=1e-12)
    # the baseline's delay is its own leaf, not the event-driven one
    np.testing.assert_array_equal(b["delay_fraction"],
                                  t.loc[t["controller"] == "baseline", "baseline.delay_fraction"])


def test_deviation_vs_delay_plot_artists(tmp_path):
    t = _table(n=60)
    t["reference.speed_rad_s"] = 300.0
    stalled = t.index[(t["controller"] == "Hc2") & (t["group"] == 2)][:3]
    t.loc[stalled, "status"] = int(Status.STALLED)
    t.loc[stalled, "deviation_rad"] = np.nan
    runaway = t.index[(t["controller"] == "Hc2") & (t["group"] == 0)][:2]
    t.loc[runaway, "deviation_rad"] = 150.0  # a voltage-limited runaway: off the axis
    f = bl.delay_frame(t, sample_period_s=0.004)
    fig, axes = plots.deviation_vs_delay_plot(f, spec_rad=SPEC, n_bins=4)

    def line(ax, gid):
        (a,) = [a for a in ax.get_lines() if a.get_gid() == gid]
        return a

    top = axes[0].get_ylim()[1]
    assert top < 150.0 and top >= 3 * SPEC
    for ax in axes:
        assert np.allclose(line(ax, "spec").get_ydata(), SPEC)
        assert line(ax, "dots_baseline").get_color() == "0.55"  # the baseline in grey
        for s in ("baseline", "Hc2_ppr1", "Hc2_ppr2", "Hc2_ppr4"):
            line(ax, f"median_{s}"), line(ax, f"p90_{s}")
        assert len(line(ax, "failed_Hc2_ppr4").get_xdata()) == 3
        off = line(ax, "offscale_Hc2_ppr1")
        assert len(off.get_xdata()) == 2 and np.allclose(off.get_ydata(), top)
        assert max(line(ax, "dots_Hc2_ppr1").get_ydata()) <= top
    # the median line per bin (panel 1: delay fraction) is the median of the valid
    # deviations in that bin: deviation = f·PPR/2 here, so it rises with the delay
    part = f[(f["controller"] == "Hc2") & (f["ppr"] == 2) & f["ok"]]
    x, y = part["delay_fraction"].to_numpy(), part["deviation_rad"].to_numpy()
    edges = np.linspace(x.min(), x.max() + 1e-12, 5)
    idx = np.clip(np.digitize(x, edges[1:-1]), 0, 3)
    want = [np.quantile(y[idx == k], 0.5, method="inverted_cdf") for k in range(4)]
    np.testing.assert_allclose(line(axes[0], "median_Hc2_ppr2").get_ydata(), want, rtol=1e-12)
    assert np.all(np.diff(want) > 0)
    fig.savefig(tmp_path / "d.png")
    assert (tmp_path / "d.png").stat().st_size > 10_000
    # one tick label size on both panels, both axes
    sizes = {t.get_fontsize() for ax in axes for axis in (ax.xaxis, ax.yaxis)
             for t in axis.get_ticklabels(which="both") if t.get_text()}
    assert len(sizes) == 1


def test_deviation_vs_delay_bins_over_the_support_and_skip_sparse_bins():
    t = _table(n=60)
    t["reference.speed_rad_s"] = 300.0
    f = bl.delay_frame(t, sample_period_s=0.004)
    # a support wider than the data (0–1.2 against draws in 0–0.6): 4 bins of 0.3, so the
    # draws fill the first two; a bin edge is never a series' own min/max
    fig, axes = plots.deviation_vs_delay_plot(f, spec_rad=SPEC, n_bins=4,
                                              support={"delay_fraction": (0.0, 1.2)})
    (med,) = [a for a in axes[0].get_lines() if a.get_gid() == "median_Hc2_ppr2"]
    np.testing.assert_allclose(med.get_xdata(), [0.15, 0.45], atol=1e-12)
    part = f[(f["controller"] == "Hc2") & (f["ppr"] == 2)]
    x, y = part["delay_fraction"].to_numpy(), part["deviation_rad"].to_numpy()
    want = [np.quantile(y[(x >= lo) & (x < lo + 0.3)], 0.5, method="inverted_cdf") for lo in (0.0, 0.3)]
    np.testing.assert_allclose(med.get_ydata(), want, rtol=1e-12)
    assert any("≥ 5 scenarios" in lbl for lbl in axes[0].get_legend_handles_labels()[1])
    # a bin with fewer than 5 valid scenarios gets no median / 90th percentile point
    hi = f.index[(f["controller"] == "Hc2") & (f["delay_fraction"] >= 0.3)]
    few = f.drop(index=hi[(f.loc[hi, "ppr"] == 2).to_numpy()][3:])  # 3 left above 0.3 for 2 PPR
    fig, axes = plots.deviation_vs_delay_plot(few, spec_rad=SPEC, n_bins=2,
                                              support={"delay_fraction": (0.0, 0.6)})
    n_hi = int(((few["controller"] == "Hc2") & (few["ppr"] == 2) & (few["delay_fraction"] >= 0.3)).sum())
    assert n_hi < 5
    (med,) = [a for a in axes[0].get_lines() if a.get_gid() == "median_Hc2_ppr2"]
    np.testing.assert_allclose(med.get_xdata(), [0.15], atol=1e-12)
    # the space's supports travel with delay_frame_for_space's frame
    class Space:
        controllers = ("Hc2", "baseline")
        nominal_spec = {"baseline": {"sample_period_s": 0.004}, "encoder": {"ppr": 1},
                        "reference": {"speed_rad_s": 300.0}}

        def variable(self, path):
            sup = {"controller.delay_fraction": (0.0, 0.6), "baseline.delay_fraction": (0.0, 0.6),
                   "reference.speed_rad_s": (200.0, 500.0)}.get(path)
            return None if sup is None else Variable(path, {}, sup, False, path)

    sf = bl.delay_frame_for_space(Space(), t)
    sup = sf.attrs["support"]
    assert sup["delay_fraction"]["Hc2_ppr4"] == (0.0, 0.6)
    assert sup["delay_ms"]["baseline"] == pytest.approx((0.0, 2.4))
    assert sup["delay_ms"]["Hc2_ppr2"] == pytest.approx((0.0, 0.6 * 2 * np.pi / (2 * 200.0) * 1e3))


# --- the event-driven loop with a computational delay AND encoder slot errors ----------------
# The acceptance config draws both for H_c2; until issue 19 the EventDriven loop refused the
# combination. The oracle is the scipy reference (edcjax.reference), which integrates each
# true pulse interval (Δθ + ε_n − ε_(n−1)) with the delayed voltage switch as an event-free
# two-part solve at rtol = atol = 1e-12; tolerances as tests/test_delay_and_realisation.py
# (1e-6 rad, 1e-9 s: the RK4 error at 16 sub-steps per pulse).
def _delay_slots_spec(fraction, eps, ppr, speed=388.0):
    import math

    from edcjax.config import validate_scenario_spec, validate_simulation

    period = 2 * math.pi / (ppr * speed)
    config = {
        "encoder": {"ppr": ppr},
        "reference": {"speed_rad_s": speed},
        "controller": {"type": "Hc2", "delay_s": fraction * period},
        "disturbance": {
            "load_Nm": 1e-3,
            "sine": [{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 2e-2, "phase_rad": 0.3}],
            "sheets": [{"pages_per_min": 80.0, "torque_Nm": 2e-3, "nip_length_rad": 150.0,
                        "entry_width_rad": 2 * math.pi, "exit_width_rad": 2 * math.pi,
                        "first_sheet_rad": 20.0}],
        },
        "simulation": {"n_pulses": 200 * ppr, "settle_pulses": 50 * ppr, "substeps": 16},
    }
    spec = validate_scenario_spec(config)
    spec["simulation"] = validate_simulation(config, spec)
    spec["encoder"]["slot_errors_rad"] = list(eps)
    return spec


@pytest.mark.parametrize("ppr,fraction,eps", [(4, 0.3, (0.0, 0.02, -0.015, 0.01)),
                                              (2, 0.55, (0.004, -0.01))])
def test_delay_with_slot_errors_matches_scipy_reference(ppr, fraction, eps):
    import edcjax
    from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
    from edcjax.reference import simulate_reference

    spec = _delay_slots_spec(fraction, eps, ppr)
    ref = simulate_reference(spec)
    sc = scenario_from_spec(spec)
    assert sc.actuator.delay_s is not None and sc.encoder.slot_errors_rad is not None
    res = edcjax.simulate(sc, loop_from_spec(spec), window_from_spec(spec))
    assert ref.status == 0 and int(res.summary.status) == 0
    np.testing.assert_allclose(np.asarray(res.trace.t_s), ref.t_s, rtol=0, atol=1e-9)
    # the print sees the true position: the loop's e_θ is the timing error minus the slot's
    # angular error ε_n − ε_0 (the reference reports the timing error ω_r δt alone)
    n = np.asarray(ref.pulse)
    slot = np.asarray(eps)[n % ppr] - eps[0]
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad - slot,
                               rtol=0, atol=1e-6)


def test_delay_with_zero_slot_errors_is_the_delayed_loop():
    import edcjax
    from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec

    spec = _delay_slots_spec(0.4, (0.0, 0.0), 2)
    plain = dict(spec, encoder={k: v for k, v in spec["encoder"].items() if k != "slot_errors_rad"})
    a = edcjax.simulate(scenario_from_spec(spec), loop_from_spec(spec), window_from_spec(spec))
    b = edcjax.simulate(scenario_from_spec(plain), loop_from_spec(plain), window_from_spec(plain))
    np.testing.assert_allclose(np.asarray(a.trace.position_error_rad),
                               np.asarray(b.trace.position_error_rad), rtol=0, atol=1e-12)


# --- the acceptance config through the CLI ------------------------------------------------------
CONFIG = __import__("pathlib").Path(__file__).resolve().parents[1] / "experiments" / "robustness_implementation.toml"

#: what issue 19 asks the config to draw: leaf path → its support
DRAWN = {
    "controller.delay_fraction": (0.0, 0.6), "baseline.delay_fraction": (0.0, 0.6),
    "controller.voltage_limit_V": (12.0, 24.0), "baseline.voltage_limit_V": (12.0, 24.0),
    "motor.inductance_H": (0.5e-3, 2.0e-3),
    "encoder.timer_resolution_s": (0.0, 50e-6), "baseline.timer_resolution_s": (0.0, 50e-6),
    "controller.kd": (10.8, 13.2), "reference.speed_rad_s": (200.0, 500.0),
}


# The issue's acceptance run, in CI: the --fast form through the CLI, with 16 scenarios and
# no worst-case trace re-runs (compiling the traced programs of 4 groups would double the
# time; the traces are tested in test_montecarlo.py). Every group is still compiled and run.
CI_OVERRIDES = ["montecarlo.n_scenarios=16", "montecarlo.worst_k=0"]


def test_robustness_implementation_fast_through_the_cli(tmp_path):
    from edcjax import montecarlo as mc
    from edcjax.cli import main
    from edcjax.config import apply_overrides, load_toml

    out = tmp_path / "ri"
    sets = [a for o in CI_OVERRIDES for a in ("--set", o)]
    assert main(["run", str(CONFIG), "--fast", "--out", str(out), "--quiet", *sets]) == 0
    space = mc.MonteCarloSpace.from_config(apply_overrides(load_toml(CONFIG), CI_OVERRIDES), fast=True)
    table = pd.read_parquet(out / "tables" / "scenarios.parquet")

    # the space draws what the issue asks, over the supports it asks
    var = {v.path: v for v in space.variables}
    for path, (lo, hi) in DRAWN.items():
        assert var[path].support == pytest.approx((lo, hi), rel=1e-12), path
    for path in ("encoder.slot_errors", "baseline.slot_errors"):
        assert var[path].rv["distribution"] == "slot_errors"
    assert var["encoder.ppr"].structural and list(var["encoder.ppr"].rv["values"]) == [1, 2, 4]
    for k in ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad"):
        assert f"motor.{k}" in var

    # a column per drawn leaf (generators: their realised columns), values inside the supports
    for v in space.variables:
        if v.rv.get("distribution") == "slot_errors":
            continue
        assert v.column in table.columns, v.column
    for c in ("slot_error_rms_rad", "baseline_slot_error_rms_rad", "spectrum_rms_Nm"):
        assert c in table.columns and (table[c] > 0).all(), c
    for path, (lo, hi) in DRAWN.items():
        x = table[path].to_numpy()
        assert (x >= lo).all() and (x <= hi).all(), path

    # three PPR groups for H_c2, one for the baseline, every id in each
    h = table[table["controller"] == "Hc2"]
    assert sorted(h.groupby("group")["encoder.ppr"].first().astype(int)) == [1, 2, 4]
    assert (h.groupby("group").size() == space.n_scenarios).all()
    b = table[table["controller"] == "baseline"]
    assert b["group"].nunique() == 1 and len(b) == space.n_scenarios

    # the by-leaf aggregates: written, a block per drawn leaf, and what by_leaf computes
    # from the per-scenario table (the file is not a stale or partial copy)
    agg = pd.read_parquet(out / "tables" / "by_leaf.parquet")
    assert (out / "tables" / "by_leaf.csv").exists()
    want = {lf.path for lf in bl.leaves_from_space(space)}
    assert want >= set(DRAWN) | {"encoder.ppr", "encoder.slot_errors.rms_rad", "baseline.slot_errors.rms_rad"}
    assert set(agg["leaf"]) == want
    again = bl.by_leaf_for_space(space, table)
    pd.testing.assert_frame_equal(agg.reset_index(drop=True), again.reset_index(drop=True))
    stats = ["n", "n_failed", "pass_rate", "deviation_p50_rad", "deviation_max_rad"]
    assert not agg[stats].isna().any().any()
    # every controller's scenarios are all in the bins of each of its leaves (pooled groups)
    pooled = agg[agg["group"] == -1].groupby(["controller", "leaf"])["n"].sum()
    for (ctrl, _), n in pooled.items():
        assert n == (table["controller"] == ctrl).sum()
    # H_c2 per PPR group against the delay; the baseline against its own delay only
    hd = agg[(agg["controller"] == "Hc2") & (agg["leaf"] == "controller.delay_fraction")]
    assert set(hd["group_label"]) == {"all", "encoder.ppr=1", "encoder.ppr=2", "encoder.ppr=4"}
    bd = agg[agg["controller"] == "baseline"]
    assert "baseline.delay_fraction" in set(bd["leaf"]) and "controller.delay_fraction" not in set(bd["leaf"])

    # the headline table in report.md per controller × group, with readable group labels,
    # and the same labels in summary.json's keys
    import json

    report = (out / "report.md").read_text()
    head = pd.read_csv(out / "tables" / "headline.csv")
    assert head["group"].tolist() == ["encoder.ppr=1", "encoder.ppr=2", "encoder.ppr=4", "—"]
    assert head["controller"].tolist() == ["Hc2"] * 3 + ["baseline"]
    assert (head["n"] == space.n_scenarios).all()
    assert "| encoder.ppr=4 |" in report.replace("  ", " ") or "encoder.ppr=4" in report
    assert "Slot errors of the event-driven encoder (1, 2, 4 PPR)" in report
    assert "encoder encoder" not in report and "12, 12, 12" not in report
    assert "encoder.ppr=4: " in report  # the event-driven window per PPR group
    summary = json.loads((out / "summary.json").read_text())
    assert not [k for k in summary if "_g0" in k or "_g1" in k]
    for _, r in head.iterrows():
        key = r["controller"] if r["group"] == "—" else f"{r['controller']}[{r['group']}]"
        assert summary[f"{key}.pass_rate"] == pytest.approx(r["pass_rate"])
        assert summary[f"{key}.n_failed"] == r["n_failed"]

    # the figure
    png = out / "figures" / "deviation_vs_delay.png"
    assert png.stat().st_size > 20_000
    assert "deviation_vs_delay" in (out / "report.md").read_text()


# --- the before/after throughput benchmark's verdict (benchmarks/bench_before_after.py) --------
def test_before_after_verdict_flips_at_ten_percent():
    import importlib.util

    path = CONFIG.parents[1] / "benchmarks" / "bench_before_after.py"
    spec = importlib.util.spec_from_file_location("bench_before_after", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def sweeps(before, after, cpu_factor):
        return {"before": [{"scenarios_per_s": b, "scenarios_per_cpu_s": 2 * b} for b in before],
                "after": [{"scenarios_per_s": a, "scenarios_per_cpu_s": 2 * a * cpu_factor} for a in after]}

    ok = bench.evaluate(sweeps([100, 120, 110], [95, 150, 100], 1.0))
    assert ok["met"] and ok["verdict_ratio"] == pytest.approx(0.95)  # median of 0.95, 1.25, 0.91
    assert ok["wall"]["paired_ratios"] == pytest.approx([0.95, 1.25, 100 / 110])
    assert ok["wall"]["ratio_of_best"] == pytest.approx(150 / 120)
    # the verdict is on the CPU rate: a wall-rate ratio above 1 does not save a CPU ratio of 0.89
    bad = bench.evaluate(sweeps([100, 100, 100], [110, 110, 110], 0.89 / 1.1))
    assert not bad["met"] and bad["verdict_ratio"] == pytest.approx(0.89)
    md = bench.markdown({"setup": {"n": 8, "chunk": 8, "settle_s": None, "print_s": 1.0,
                                   "before_config": "a.toml", "after_config": "b.toml"},
                         "machine": {"cpu": "cpu", "cores": 2, "date": "today"},
                         "workers": {s: {"controllers": ["Hc2"], "edc_window": [10, 2],
                                         "baseline_window": [20, 4], "devices": 1, "commit": "0" * 40,
                                         "dirty": False, "format": "new"} for s in ("before", "after")},
                         "sweeps": sweeps([100, 100, 100], [110, 110, 110], 0.89 / 1.1), "result": bad})
    assert "**NOT met**" in md and "0.890" in md
