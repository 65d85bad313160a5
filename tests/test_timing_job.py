"""The ``timing`` kind (edcjax/jobs/timing.py): its ``--fast`` run end to end (every table and
figure), its numbers against direct :func:`edcjax.simulate` calls, the physics it must show
(a missed pulse at 1 PPR is a one-revolution slip unless detected; the simulated delay never
exceeds the response-time analysis' WCRT), and one-line exit-2 config errors."""

from __future__ import annotations

import copy
import json
import math
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from edcjax.cli import main
from edcjax.config import ConfigError
from edcjax.jobs import timing as job

ROOT = Path(__file__).resolve().parents[1]
CONFIG_PATH = ROOT / "experiments" / "timing.toml"
CONFIG = tomllib.loads(CONFIG_PATH.read_text())

TABLES = ("spread_sweep", "response_time_analysis", "rta_summary", "priority_load", "overrun", "pulse_faults",
          "jitter_margin", "jitter_margin_checks")
FIGURES = ("deviation_vs_spread", "deviation_vs_load", "overrun_rate", "pulse_fault_traces", "jitter_margin")


@pytest.fixture(scope="module")
def fast_run(tmp_path_factory):
    import jax

    jax.config.update("jax_enable_x64", True)
    out = tmp_path_factory.mktemp("timing")
    t0 = time.perf_counter()
    assert main(["run", str(CONFIG_PATH), "--out", str(out), "--fast", "--quiet"]) == 0
    return out, time.perf_counter() - t0


def _table(out, name):
    return pd.read_csv(out / "tables" / f"{name}.csv")


def test_fast_run_writes_every_table_and_figure(fast_run):
    out, wall_s = fast_run
    for name in TABLES:
        assert (out / "tables" / f"{name}.csv").is_file(), name
        assert (out / "tables" / f"{name}.md").is_file(), name
        # the parquet copy holds the same rows as the csv
        assert len(pd.read_parquet(out / "tables" / f"{name}.parquet")) == len(_table(out, name)), name
    assert len(pd.read_parquet(out / "tables" / "scenarios.parquet")) > 0
    for name in FIGURES:
        png = out / "figures" / f"{name}.png"
        assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 5_000, name
    report = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"figures/{name}.png" in report
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_scenarios"] > 0
    print(f"timing --fast: {wall_s:.1f} s")  # the < 60 s target on 2 cores is reported, not asserted


def test_spread_sweep_runs_ok_and_grows_with_the_spread(fast_run):
    out, _ = fast_run
    tab = _table(out, "spread_sweep")
    assert (tab["n_failed"] == 0).all()
    assert set(tab["controller"]) == {"edc", "baseline"}
    for (_c, _w), g in tab.groupby(["controller", "speed_rad_s"]):
        g = g.sort_values("spread_fraction")
        assert (g["deviation_max_rad"] >= g["deviation_q99_rad"] - 1e-15).all()
        assert (g["deviation_q99_rad"] >= g["deviation_mean_rad"] - 1e-15).all()
        # more spread, a longer delay on average: the mean delay is b + s/2 (asap, no tasks)
        assert g["mean_delay_s"].is_monotonic_increasing


def test_spread_sweep_numbers_equal_direct_simulate_calls(fast_run):
    """The last spread point of the event-driven loop at the highest fast speed, re-run one
    seed at a time through the builder and simulate() (no batching, no tree surgery).
    Tolerance 1e-9 rad: the batched (vmapped) and the single program are the same float64
    arithmetic, compiled twice; measured differences are at the 1e-15 level."""
    import jax

    from edcjax.builder import loop_from_spec, scenario_from_spec
    from edcjax.loops import Window
    from edcjax.result import SaveAt
    from edcjax.simulation import simulate

    jax.config.update("jax_enable_x64", True)
    out, _ = fast_run
    tab = _table(out, "spread_sweep")
    row = tab[tab["controller"] == "edc"].sort_values(["speed_rad_s", "spread_fraction"]).iloc[-1]
    cfg = job.validate(copy.deepcopy(CONFIG))
    w = float(row["speed_rad_s"])
    spec = copy.deepcopy(cfg["specs"][w])
    spec["processor"] = {**spec.get("processor", {}), "tasks": []}
    # The event-driven window is the same pulses at every speed (the reference speed's
    # seconds), recorded in the table; and it is what --fast makes of the config's.
    settle, n = int(row["settle_updates"]), int(row["settle_updates"] + row["window_updates"])
    assert (n, settle) == job.window_sizes(cfg["spec"]["reference"]["speed_rad_s"],
                                           print_s=min(cfg["print_s"], job.FAST_PRINT_S),
                                           settle_s=min(cfg["settle_s"], job.FAST_SETTLE_S), ppr=cfg["ppr"])
    devs = []
    for seed in job.seeds(0, int(row["n_scenarios"])):
        spec["controller"]["timing"] = {**spec["controller"]["timing"], "execution_spread_s": float(row["spread_s"]),
                                        "policy": "asap", "seed": seed}
        res = simulate(scenario_from_spec(spec), loop_from_spec(spec), Window.of(n, settle),
                       saveat=SaveAt(trace=False))
        assert int(res.summary.status) == 0
        devs.append(float(res.summary.deviation_rad))
    assert row["deviation_mean_rad"] == pytest.approx(np.mean(devs), abs=1e-9)
    assert row["deviation_max_rad"] == pytest.approx(np.max(devs), abs=1e-9)
    assert row["deviation_q99_rad"] == pytest.approx(np.quantile(devs, 0.99), abs=1e-9)


def test_priority_load_numbers_equal_direct_simulate_calls_with_the_real_priority(fast_run):
    """The job runs every priority as the whole task set with the non-preempting tasks' work
    zeroed (one release table, one program); here the row of the middle priority at the
    largest load is re-run as the config would state it: the tasks at their scaled execution
    times and [controller.timing] priority = p (the builder then keeps only the tasks that
    preempt). Same semantics, so the same numbers; 1e-9 rad as above (different release
    tables sum the same work in a different order: rounding only)."""
    import jax

    from edcjax.builder import loop_from_spec, scenario_from_spec
    from edcjax.loops import Window
    from edcjax.result import SaveAt
    from edcjax.simulation import simulate

    jax.config.update("jax_enable_x64", True)
    out, _ = fast_run
    tab = _table(out, "priority_load")
    sub = tab[(tab["controller"] == "edc") & (tab["isr_priority"] == 2)]
    row = sub.sort_values(["task_load", "speed_rad_s"]).iloc[-1]
    assert row["task_load"] > 0
    cfg = job.validate(copy.deepcopy(CONFIG))
    spec = copy.deepcopy(cfg["specs"][float(row["speed_rad_s"])])
    f = row["task_load"] / cfg["task_utilisation"]
    spec["processor"] = {**spec.get("processor", {}),
                         "tasks": [{**tk, "execution_time_s": tk["execution_time_s"] * f} for tk in cfg["tasks"]]}
    settle, n = int(row["settle_updates"]), int(row["settle_updates"] + row["window_updates"])
    devs, delays = [], []
    for seed in job.seeds(0, int(row["n_scenarios"])):
        spec["controller"]["timing"] = {**spec["controller"]["timing"], "priority": 2, "seed": seed}
        res = simulate(scenario_from_spec(spec), loop_from_spec(spec), Window.of(n, settle),
                       saveat=SaveAt(trace=False))
        devs.append(float(res.summary.deviation_rad))
        delays.append(float(res.summary.max_delay_s))
    assert row["deviation_mean_rad"] == pytest.approx(np.mean(devs), abs=1e-9)
    assert row["deviation_max_rad"] == pytest.approx(np.max(devs), abs=1e-9)
    assert row["max_delay_s"] == pytest.approx(np.max(delays), abs=1e-12)
    # the communication task (priority 1) preempts: the largest delay exceeds the largest C = b + s
    assert row["max_delay_s"] > cfg["timing_tables"]["edc"]["execution_time_s"] + \
        cfg["timing_tables"]["edc"]["execution_spread_s"]


def test_missed_pulse_at_1ppr_is_a_revolution_slip_unless_detected(fast_run):
    """docs/timing.md §6: without detection an uncounted pulse at 1 PPR shifts the count by
    one revolution, a permanent e_θ offset of ∓2π rad; the plausibility window restores the
    count (offset below PERMANENT_OFFSET_RAD). 5 % on 2π: the loop's own residual transient
    at the end of the (short, --fast) window."""
    out, _ = fast_run
    tab = _table(out, "pulse_faults")
    edc = tab[(tab["controller"] == "edc") & (tab["fault"] == "missed")].set_index("detection")
    assert abs(abs(edc.loc[False, "permanent_offset_rad"]) - 2 * math.pi) < 0.05 * 2 * math.pi
    assert abs(edc.loc[True, "permanent_offset_rad"]) < job.PERMANENT_OFFSET_RAD
    assert edc.loc[True, "corrected_pulses"] >= 1
    # The baseline (12 PPR): one pulse is π/6 of shaft angle.
    bl = tab[(tab["controller"] == "baseline") & (tab["fault"] == "missed")].set_index("detection")
    assert abs(abs(bl.loc[False, "permanent_offset_rad"]) - math.pi / 6) < 0.05 * math.pi / 6
    # A spurious pulse is rejected by the window (it comes 0.3 of a period after a true one).
    sp = tab[(tab["fault"] == "spurious") & tab["detection"]]
    assert (sp["rejected_pulses"] >= 1).all()
    assert (sp["permanent_offset_rad"].abs() < job.PERMANENT_OFFSET_RAD).all()


def test_simulated_delays_within_the_response_time_analysis(fast_run):
    """The largest release→output delay any scenario met is at most the ISR's WCRT wherever the
    task set is feasible (the RTA bounds every job; 1e-12 s: float64 rounding of times ~1 s)."""
    out, _ = fast_run
    s = _table(out, "rta_summary")
    feasible = s[s["isr_feasible"]]
    assert len(feasible)
    assert (feasible["simulated_max_delay_s"] <= feasible["isr_wcrt_s"] + 1e-12).all()
    # Utilisation = the tasks' (the grid's load) + the ISR's mean share.
    rta = _table(out, "response_time_analysis")
    assert len(rta) >= len(s)


def test_overrun_policies_count_overruns_beyond_the_period(fast_run):
    out, _ = fast_run
    ov = _table(out, "overrun")
    spread = ov[ov["axis"] == "spread"]
    # C = b + s·u with s ≥ 1.2 T overruns in a positive fraction of the releases; below T − b, never.
    assert (spread.loc[spread["spread_fraction"] >= 1.2, "overrun_rate"] > 0).all()
    for pol in ("skip", "abort", "queue"):
        assert pol in set(ov["policy"])


# --------------------------------------------------------------------------- config errors
BAD = {
    "unknown key": ({"speed_rad_s": [300.0]}, "timing.speed_rad_s: unknown key"),
    "negative speed": ({"speeds_rad_s": [-1.0]}, "timing.speeds_rad_s: entries must be > 0"),
    "priority clash": ({"isr_priorities": [1, 4]}, "timing.isr_priorities: priority 1 is task 'communication'"),
    "load over 1": ({"task_loads": [0.99]}, "timing.task_loads: load 0.99"),
    "bad window": ({"detection_window": [1.5, 0.5]}, "timing.detection_window: must be [lo, hi]"),
    "fault outside": ({"fault_after_s": 10.0}, "timing.fault_after_s: must be inside the printing window"),
    "batch too small": ({"batch": 1}, "timing.batch: must be >= 2"),
    "bad policy": ({"overrun_policies": ["drop"]}, "timing.overrun_policies[0]"),
    "margin spread reaches T": ({"margin_spread_fractions": [0.9999]},
                                "timing.margin_spread_fractions: entry 0.9999: b + s"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_timing_table_is_one_line_config_error(case):
    table, expected = BAD[case]
    cfg = copy.deepcopy(CONFIG)
    cfg["timing"].update(table)
    with pytest.raises(ConfigError) as exc:
        job.validate(cfg)
    msg = str(exc.value)
    assert expected in msg, msg
    assert "\n" not in msg


def test_bad_timing_key_exits_2_with_one_line(capsys):
    code = main(["run", str(CONFIG_PATH), "--fast", "--set", "timing.bogus=1"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and "timing.bogus: unknown key" in err, err


def test_example_config_validates():
    cfg = job.validate(copy.deepcopy(CONFIG))
    assert cfg["timing"]["speeds_rad_s"] == [200.0, 300.0, 400.0, 500.0]
    assert cfg["timing"]["isr_priorities"] == [0, 2, 4]
    assert cfg["task_utilisation"] == pytest.approx(0.2)
    # The default priorities: above, between, below the tasks.
    c = copy.deepcopy(CONFIG)
    c["timing"].pop("isr_priorities")
    assert job.validate(c)["timing"]["isr_priorities"] == [0, 2, 4]


def test_fault_metrics_on_a_known_signal():
    """A step of 1 rad at t = 1 s that decays to 0.2 rad: peak 1, offset 0.2, recovery when
    the decay is within 5 % of the peak of the offset."""
    t = np.linspace(0, 5, 5001)
    clean = np.sin(t)
    de = np.where(t >= 1, 0.2 + 0.8 * np.exp(-(t - 1) / 0.1), 0.0)
    m = job.fault_metrics(t, clean, t, clean + de, 1.0, 5.0)
    assert m["peak_error_rad"] == pytest.approx(1.0, abs=1e-3)
    assert m["permanent_offset_rad"] == pytest.approx(0.2, abs=1e-6)
    # a permanent offset (0.2 rad ≥ PERMANENT_OFFSET_RAD): not recovered, so no recovery time
    assert not m["recovered"] and math.isnan(m["recovery_s"]) and "permanent offset" in m["note"]
    # the same decay to 0: recovered; 0.8·exp(−x/0.1) = 0.04 (5 % of the 0.8 peak) → x = 0.1·ln 20
    # = 0.300 s (2e-3: the 1 ms grid of t)
    de0 = np.where(t >= 1, 0.8 * np.exp(-(t - 1) / 0.1), 0.0)
    m = job.fault_metrics(t, clean, t, clean + de0, 1.0, 5.0)
    assert m["recovered"] and m["recovery_s"] == pytest.approx(0.1 * math.log(20), abs=2e-3) and m["note"] == ""
    # a 1.2 mrad peak (the detected missed pulse at 1 PPR) is below RECOVERY_MIN_PEAK_RAD: NaN, with a note
    m = job.fault_metrics(t, clean, t, clean + 1.5e-3 * de0, 1.0, 5.0)
    assert m["recovered"] and math.isnan(m["recovery_s"]) and "peak below" in m["note"]


def test_report_tables_mark_infeasible_points_and_use_one_spread_definition(fast_run):
    """Every point of priority_load and overrun carries rta_feasible / overruns_occur; a point
    with overruns is never called feasible-without-overruns; the baseline at the lowest ISR
    priority and load 0.6 is infeasible (WCRT 4.66 ms > T_s = 4 ms: 0.6 + 0.04 of load leaves too
    little) and the headline says so; the boundary's spread_fraction is s / T exactly (1e-12:
    rounding); pulse-fault times are from the start of printing (inside the printing window)."""
    out, _ = fast_run
    pl, ov = _table(out, "priority_load"), _table(out, "overrun")
    for tab in (pl, ov):
        assert {"rta_feasible", "overruns_occur"} <= set(tab.columns)
        assert (tab["overruns_occur"] == (tab["overrun_rate"] > 0)).all()
    bad = pl[(pl["controller"] == "baseline") & (pl["isr_priority"] == pl["isr_priority"].max())
             & (pl["task_load"] == 0.6)]
    assert len(bad) and not bad["rta_feasible"].any() and bad["overruns_occur"].all()
    report = (out / "report.md").read_text()
    assert "**Infeasible**: ISR priority 4, load 0.6" in report
    assert "overruns per release up to 0.\n" not in report and "Item " not in report
    b = _table(out, "ms_gain_boundary")
    assert np.allclose(b["spread_fraction"], b["spread_s"] / b["update_period_s"], rtol=1e-12, atol=0)
    assert set(np.round(b["spread_fraction"], 12)) <= set(CONFIG["timing"]["margin_spread_fractions"])
    f = _table(out, "pulse_faults")
    assert ((f["fault_time_s"] > 0) & (f["fault_time_s"] < job.FAST_PRINT_S)).all()
    assert (f.loc[~f["recovered"], "recovery_s"].isna()).all()
    # The report shows the task set in milliseconds; its files keep seconds.
    ts = _table(out, "task_set")
    assert "period_s" in ts.columns and "period_ms" not in ts.columns
    section = report.split("**Table `task_set`**", 1)[1].split("**Table", 1)[0]
    assert "times in ms" in section and "period_ms" in section and "period_s " not in section


def test_monte_carlo_check_points_agree_with_the_jump_linear_analysis(fast_run):
    """Below the MS gain margin no run diverges; above it some do (seeds fixed, so this is
    deterministic; one-sided as the table's caption says)."""
    out, _ = fast_run
    ch = _table(out, "jitter_margin_checks")
    assert len(ch) >= 4
    assert ch["agrees_with_analysis"].all(), ch[["speed_rad_s", "gain_multiple_of_margin", "n_failed"]]


def test_ms_gain_boundary_table_against_the_jump_linear_model(fast_run):
    """The boundary table's K_ms: at zero spread the constant-delay gain margin
    (DelayedLoop.max_stable_gain at τ = b; 1e-6 relative: two root searches), at the largest
    spread the gain where edcjax.linear.JumpLinearLoop's second-moment radius ρ(𝒜) is 1
    (to 1e-6: brentq's tolerance on K moves ρ by less), with K_ms ≤ K_mean (ρ(𝒜) ≥ ρ(Ā)²)."""
    from edcjax.controllers import hc2
    from edcjax.linear import DelayDistribution, DelayedLoop, JumpLinearLoop
    from edcjax.motor import MotorParams

    out, _ = fast_run
    tab = _table(out, "ms_gain_boundary")
    m, c = MotorParams(), hc2(1.0, 12.0)
    for w, g in tab.groupby("speed_rad_s"):
        g = g.sort_values("spread_fraction")
        first, last = g.iloc[0], g.iloc[-1]
        assert first["spread_s"] == 0.0
        assert first["gain_margin_ms"] == pytest.approx(DelayedLoop(m, c, w).max_stable_gain(first["base_s"]), rel=1e-6)
        d = DelayDistribution.uniform(last["base_s"], last["base_s"] + last["spread_s"], int(last["analysis_atoms"]))
        rho = JumpLinearLoop(m, c, w, d, gain=last["gain_margin_ms"]).ms_spectral_radius()
        assert rho == pytest.approx(1.0, abs=1e-6)
        assert (g["gain_margin_ms"] <= g["gain_margin_mean"] + 1e-9).all()
        # jitter costs gain margin: the boundary falls with the spread
        assert g["gain_margin_ms"].is_monotonic_decreasing
