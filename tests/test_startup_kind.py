"""The ``startup`` and ``speed-profile`` kinds (edcjax/jobs/startup.py, speed_profile.py;
docs/startup.md §4): their ``--fast`` runs end to end through ``edcjax run`` (every table and
figure), the physics the numbers must obey (the supply limit, the full-voltage bound on the
time to speed), the tables against the saved traces, and one-line exit-2 config errors."""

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
from edcjax.config import ConfigError, load_toml
from edcjax.jobs import speed_profile as sp_job
from edcjax.jobs import startup as job

ROOT = Path(__file__).resolve().parents[1]
STARTUP = ROOT / "experiments" / "startup.toml"
PROFILE = ROOT / "experiments" / "speed_profile.toml"
CONFIG = tomllib.loads(STARTUP.read_text())
FAST_STRATEGIES = CONFIG["startup"].get("fast_strategies") or CONFIG["startup"]["strategies"][:1]
CONTROLLERS = CONFIG["startup"].get("controllers", ["Hc2", "baseline"])
PROFILE_CONFIG = tomllib.loads(PROFILE.read_text())

STARTUP_TABLES = ("metrics", "tolerance_metrics", "tolerance_events")
STARTUP_FIGURES = ("startup_speed_error", "startup_drive", "tolerance_distribution")
PROFILE_TABLES = ("runs", "speed_changes")
PROFILE_FIGURES = ("profile_traces", "speed_change_zoom")


def _run(config: Path, out: Path) -> float:
    t0 = time.perf_counter()
    assert main(["run", str(config), "--out", str(out), "--fast", "--quiet"]) == 0
    return time.perf_counter() - t0


@pytest.fixture(scope="module")
def startup_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("startup")
    return out, _run(STARTUP, out)


@pytest.fixture(scope="module")
def profile_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("speed_profile")
    return out, _run(PROFILE, out)


def _table(out, name):
    return pd.read_csv(out / "tables" / f"{name}.csv")


def _check_outputs(out, tables, figures):
    for name in tables:
        assert (out / "tables" / f"{name}.csv").is_file(), name
        assert (out / "tables" / f"{name}.md").is_file(), name
    report = (out / "report.md").read_text()
    for name in figures:
        png = out / "figures" / f"{name}.png"
        assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 5_000, name
        assert f"figures/{name}.png" in report, name
    return report


def test_startup_fast_run_writes_every_table_and_figure(startup_run):
    out, wall_s = startup_run
    report = _check_outputs(out, STARTUP_TABLES, STARTUP_FIGURES)
    assert "Headline numbers" in report
    m = _table(out, "metrics")
    assert set(m["controller"]) == set(CONTROLLERS) and set(m["strategy"]) == set(FAST_STRATEGIES)
    assert len(m) == len(CONTROLLERS) * len(FAST_STRATEGIES)
    summary = json.loads((out / "summary.json").read_text())
    row = m[(m["controller"] == "Hc2") & (m["strategy"] == "edc")].iloc[0]
    assert summary["Hc2.edc.peak_voltage_V"] == pytest.approx(float(row["peak_voltage_V"]))
    print(f"startup --fast: {wall_s:.1f} s")  # the < 40 s target on 2 cores is reported, not asserted


def test_startup_obeys_the_supply_and_the_full_voltage_bound(startup_run):
    """Every run ends in status 0 inside the ±1 % band, with |u| ≤ 24 V (the supply limit of
    docs/startup.md §4: the clip is exact, 1e-9 V allows the float64 rounding of u only), and
    none reaches the band faster than the motor at the full 24 V from rest can: ω(t) =
    ω_∞ (1 − e^(−t/τ)), ω_∞ = k U/(k² + RB), τ = JR/(k² + RB) (eq. 1 without load, which only
    slows it), i.e. t ≥ −τ ln(1 − 0.99 ω_*/ω_∞) = 0.141 s for the paper motor."""
    out, _ = startup_run
    m = _table(out, "metrics")
    mot = CONFIG["motor"]
    J, k, R, B = (mot[n] for n in ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm",
                                   "damping_Nms_per_rad"))
    U, w_star = 24.0, CONFIG["reference"]["speeds_rad_s"][-1]
    w_inf, tau = k * U / (k * k + R * B), J * R / (k * k + R * B)
    t_min = -tau * math.log(1 - 0.99 * w_star / w_inf)
    assert 0.13 < t_min < 0.15
    assert (m["status"] == 0).all() and m["window_covered"].all()
    assert (m["peak_voltage_V"] <= U + 1e-9).all()
    assert np.isfinite(m["time_to_band_s"]).all()
    assert (m["time_to_band_s"] >= t_min).all()
    # the current is bounded by the stall current of the supply, U/R (ω ≥ 0 throughout)
    assert (m["peak_current_A"] <= U / R + 1e-9).all()
    assert (m["overshoot_pct"] >= 0).all()
    # printing starts after the reference reached ω_* (the edc strategy's plan: 0.3 s) + 0.2 s
    edc = m[m["strategy"] == "edc"]
    assert len(edc) or "edc" not in FAST_STRATEGIES
    assert np.allclose(edc["print_start_s"], 0.3 + CONFIG["startup"]["settle_s"], atol=1e-9)
    # H_c2 hands over to the spatial scan; the baseline does not (docs/startup.md §4)
    assert np.isfinite(m[m["controller"] == "Hc2"]["handover_time_s"]).all()
    assert np.isnan(m[m["controller"] == "baseline"]["handover_time_s"]).all()  # (empty: not run)


def test_startup_handover_is_the_last_time_domain_pulse(startup_run):
    """One definition of the hand-over (review bug 5): the table's handover_pulse is
    StartupResult.handover_pulse, the LAST pulse of the time-domain loop (phase 1), the spatial
    rows (phase 2) start at the next pulse, and handover_time_s is that pulse's time; exact
    equality, both are copied from the same trace row."""
    out, _ = startup_run
    m = _table(out, "metrics")
    tr = pd.read_parquet(out / "tables" / "traces.parquet")
    hc2 = m[m["controller"] == "Hc2"]
    assert len(hc2)
    for _, r in hc2.iterrows():
        g = tr[(tr["controller"] == "Hc2") & (tr["strategy"] == r["strategy"])].sort_values("pulse")
        k = int(r["handover_pulse"])
        at = g[g["pulse"] == k].iloc[0]
        assert int(at["phase"]) == 1 and float(at["t_s"]) == float(r["handover_time_s"])
        assert int(g[g["phase"] == 2]["pulse"].min()) == k + 1
        assert int(g[g["phase"] == 1]["pulse"].max()) == k


def test_handover_reads_the_result_not_the_first_spatial_row():
    """_handover takes StartupResult.handover_pulse (and -1 means none), whatever the trace's
    phase column says."""
    from types import SimpleNamespace

    fr = pd.DataFrame({"pulse": [1, 2, 3, 4, 5], "t_s": [0.1, 0.15, 0.18, 0.21, 0.23],
                       "phase": [1, 1, 1, 2, 2]})
    assert job._handover(SimpleNamespace(handover_pulse=np.int32(3)), fr) == (0.18, 3)
    t, k = job._handover(SimpleNamespace(handover_pulse=np.array([-1, 3])), fr, 0)
    assert math.isnan(t) and k == -1
    assert job._handover(SimpleNamespace(handover_pulse=np.array([-1, 3])), fr, 1) == (0.18, 3)
    assert job._handover(SimpleNamespace(), fr) == (0.18, 3)  # no attribute: from the trace


def test_startup_metrics_table_matches_its_saved_traces(startup_run):
    """The overshoot and the peak voltage of the metrics table, recomputed from the trace the
    job saved (tables/traces.parquet): the job's plumbing, not the metric functions (those are
    tests/test_startup.py's)."""
    out, _ = startup_run
    m = _table(out, "metrics")
    tr = pd.read_parquet(out / "tables" / "traces.parquet")
    w_star = CONFIG["reference"]["speeds_rad_s"][-1]
    for _, r in m.iterrows():
        g = tr[(tr["controller"] == r["controller"]) & (tr["strategy"] == r["strategy"])]
        assert len(g) == r["n_pulses"]
        over = max(0.0, 100 * (g["omega_rad_s"].max() - w_star) / w_star)
        assert r["overshoot_pct"] == pytest.approx(over, abs=1e-9)
        peak_u = max(g["u_V"].abs().max(), g["u_before_V"].abs().max())
        assert r["peak_voltage_V"] == pytest.approx(peak_u, abs=1e-9)


def test_startup_tolerance_batch_varies_with_the_motor(startup_run):
    """The batch is one vmapped call per strategy; the drawn motors stay inside their bands
    and change the result (the peak current follows R)."""
    out, _ = startup_run
    from edcjax.schema import validate

    scen = pd.read_parquet(out / "tables" / "tolerance_scenarios.parquet")
    t = validate(job.StartupTable, CONFIG["startup"], "startup").model_dump()
    # the nominal motor (scenario 0, the metrics table's run) and the drawn ones, per strategy
    n_batches = len(FAST_STRATEGIES) * len(t["tolerance_controllers"])
    assert len(scen) == (t["fast_tolerance_batch"] + 1) * n_batches
    assert scen["nominal"].sum() == n_batches
    for name, tol in job.TOLERANCE_FIELDS.items():
        nominal = CONFIG["motor"][name]
        assert (np.abs(scen[name] / nominal - 1) <= t[tol] / 100 + 1e-12).all(), name
    assert (scen["status"] == 0).all()
    assert scen["peak_current_A"].std() > 0
    ev = _table(out, "tolerance_events")
    assert (ev["throughput_scenarios_per_s"] > 0).all()
    assert len(ev) == n_batches and (ev["pulses_min"] <= ev["pulses_max"]).all()
    # the motors reach the end of the window with different pulse counts, in one vmapped call
    assert (ev["pulses_min"] < ev["pulses_max"]).any()
    for (c, s), g in scen.groupby(["controller", "strategy"]):
        e = ev[(ev["controller"] == c) & (ev["strategy"] == s)].iloc[0]
        assert g["n_pulses"].min() == e["pulses_min"] and g["n_pulses"].max() == e["pulses_max"]


def test_speed_profile_fast_run_writes_every_table_and_figure(profile_run):
    out, wall_s = profile_run
    _check_outputs(out, PROFILE_TABLES, PROFILE_FIGURES)
    runs = _table(out, "runs")
    assert set(runs["schedule_on"].dropna()) == {"reference", "measured"}
    assert (runs["status"] == 0).all()
    ch = _table(out, "speed_changes")
    assert len(ch) == 2 * len(runs)  # two speed changes per run
    assert list(ch["from_speed_rad_s"][:2]) == [200.0, 388.0] and list(ch["to_speed_rad_s"][:2]) == [388.0, 500.0]
    assert (ch["ramp_deviation_rad"] > 0).all() and np.isfinite(ch["peak_error_rad"]).all()
    print(f"speed-profile --fast: {wall_s:.1f} s")


def test_example_configs_validate():
    cfg = job.validate(copy.deepcopy(CONFIG))
    assert cfg["target_speed_rad_s"] == 388.0
    assert cfg["reference_ramp_end_s"] == pytest.approx(0.3)
    assert cfg["startup"]["strategies"] == ["edc", "ramp"]
    p = sp_job.validate(copy.deepcopy(PROFILE_CONFIG))
    assert p["speed_profile"]["schedule_on"] == ["reference", "measured"]


def test_paper_report_has_the_startup_section_with_its_overrides():
    from edcjax.jobs import paper

    cfg = load_toml(ROOT / "experiments" / "paper.toml")
    sections = {s["name"]: s for s in paper.validate(cfg, source_path=str(ROOT / "experiments" / "paper.toml"))
                ["sections"]}
    assert sections["startup"]["kind"] == "startup"
    assert sections["startup"]["cfg"]["startup"]["tolerance_batch"] == 16


BAD = {
    "unknown key": ({"startup": {"bogus": 1}}, "startup.bogus: unknown key"),
    "negative hand-over": ({"startup": {"handover_fraction": -1.0}}, "startup.handover_fraction"),
    "both strategy forms": ({"startup": {"strategy": "edc"}}, "startup.strategies"),
    "bad strategy": ({"startup": {"strategies": ["coast"]}}, "startup.strategies[0]"),
    "tolerance controller not run": ({"startup": {"controllers": ["Hc2"], "tolerance_controllers": ["baseline"]}},
                                     "startup.tolerance_controllers"),
    "window key": ({"simulation": {"print_s": 1.0}}, "simulation.print_s"),
    "no standstill": ({"reference": {"speeds_rad_s": [100.0, 388.0]}}, "reference.speeds_rad_s"),
    "no supply limit": ({"controller": {"voltage_limit_V": None}}, "controller.voltage_limit_V"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_startup_config_is_one_line_config_error(case):
    change, expected = BAD[case]
    cfg = copy.deepcopy(CONFIG)
    for table, keys in change.items():
        for k, v in keys.items():
            if v is None:
                cfg[table].pop(k, None)
            else:
                cfg.setdefault(table, {})[k] = v
    with pytest.raises(ConfigError) as exc:
        job.validate(cfg)
    msg = str(exc.value)
    assert expected in msg and "\n" not in msg, msg


@pytest.mark.parametrize("config, override, expected", [
    (STARTUP, "startup.bogus=1", "startup.bogus: unknown key"),
    (STARTUP, "startup.rtol=2.0", "startup.rtol"),
    (PROFILE, "speed_profile.bogus=1", "speed_profile.bogus: unknown key"),
    (PROFILE, "speed_profile.schedule_on=[]", "speed_profile.schedule_on"),
    (PROFILE, 'speed_profile.controllers=["Hc2", "baseline"]', "speed_profile.controllers: 'baseline' is not "
                                                               "modelled"),
    (PROFILE, "reference.speeds_rad_s=[0.0, 388.0]", "reference.speeds_rad_s"),
])
def test_bad_key_exits_2_with_one_line(capsys, config, override, expected):
    code = main(["run", str(config), "--fast", "--set", override])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and expected in err, err


def test_draw_motors_is_reproducible_and_inside_the_bands():
    from edcjax.schema import validate

    t = validate(job.StartupTable, CONFIG["startup"], "startup").model_dump()
    a = job.draw_motors(CONFIG["motor"], t, 1000, 3)
    b = job.draw_motors(CONFIG["motor"], t, 1000, 3)
    for name, tol in job.TOLERANCE_FIELDS.items():
        assert np.array_equal(a[name], b[name])
        rel = a[name] / CONFIG["motor"][name] - 1
        assert np.abs(rel).max() <= t[tol] / 100
        # uniform on the band: 1000 draws reach within 2 % of its edges (P(miss) ~ 2e-9)
        assert np.abs(rel).max() > 0.98 * t[tol] / 100


def test_plots_on_a_hand_made_trace():
    """The figures from hand-made traces (no simulation): the hand-over and the printing
    window are read off the phase and reference-speed columns."""
    from edcjax import plots_startup as ps

    t = np.linspace(0.01, 1.0, 80)
    w = 388.0 * np.minimum(t / 0.3, 1.0)
    fr = pd.DataFrame({"t_s": t, "omega_rad_s": w, "reference_speed_rad_s": w, "position_error_rad": 0.1 * np.sin(t),
                       "u_V": np.minimum(80 * t, 24.0), "u_before_V": np.minimum(80 * t, 24.0),
                       "current_before_A": np.ones_like(t), "current_after_A": 2 * np.ones_like(t),
                       "phase": np.where(t > 0.2, 2, 1)})
    assert ps.print_start_s(fr, 388.0, 0.2) == pytest.approx(float(t[np.argmax(w >= 388.0)]) + 0.2)
    tt, ii = ps.current_path(fr)
    assert len(tt) == 2 * len(t) and ii[0] == 1 and ii[1] == 2
    tu, uu = ps.voltage_path(fr, "edc")  # before pulse 1: the constant K_a a_r(0), i.e. u_before at pulse 1
    assert tu[0] == 0 and uu[0] == uu[1] == fr["u_before_V"].iloc[0] and len(tu) == 2 * len(t) + 1
    assert ps.voltage_path(fr, "ramp")[1][0] == 0.0  # the open-loop ramp starts at 0 V
    traces = {("Hc2", "edc"): fr, ("baseline", "edc"): fr.drop(columns="phase")}
    metrics = pd.DataFrame([{"controller": c, "strategy": s, "print_start_s": 0.5} for c, s in traces])
    for fig in (ps.speed_error_plot(traces, job.CONTROLLER_LABEL, 388.0, 0.25, metrics),
                ps.drive_plot(traces, job.CONTROLLER_LABEL, 24.0)):
        assert len(fig.axes) >= 2
    scen = pd.DataFrame({"controller": ["Hc2"] * 4, "strategy": ["edc"] * 4,
                         **{m: np.arange(4.0) for m in job.METRICS}})
    assert len(ps.tolerance_plot(scen, job.METRICS, job.CONTROLLER_LABEL, 0.25).axes) == 6
