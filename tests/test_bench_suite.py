"""The benchmark suite (benchmarks/suite.py): schema, targets from numbers, accuracy.

The suite is a script, not a timed test: here it runs once in its tiny ``--smoke`` mode
(N = 1 and 8, 60 pulses) into a temporary directory, and its output is checked for
structure, not speed (no timing assertions). Its children are subprocesses; nothing here
sets XLA_FLAGS in the pytest process. The target evaluation is fed synthetic numbers to
check that every verdict follows the measured value.
"""

import copy
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name, file):
    key = f"edcjax_bench_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, BENCH / file)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        spec.loader.exec_module(mod)
    return sys.modules[key]


_env_before = os.environ.get("XLA_FLAGS")
suite = _load("suite", "suite.py")
bench_core = _load("core", "bench_core.py")


def test_importing_the_suite_sets_no_xla_flags():
    assert os.environ.get("XLA_FLAGS") == _env_before


def test_batch_from_specs_equals_stacked_from_spec():
    import jax

    import edcjax

    specs = bench_core.random_specs(5, 11, 600, 6)
    a = bench_core.batch_from_specs(specs)
    b = edcjax.stack([edcjax.scenario_from_spec(s) for s in specs])
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # prefix-stable: the scenario ids of the suite's subsample mean the same at every N
    assert bench_core.random_specs(3, 11, 600, 6) == specs[:3]
    with pytest.raises(ValueError):
        bench_core.batch_from_specs([dict(specs[0], controller={"type": "Hc1"})])


# ------------------------------------------------------------------------------ targets
GOOD = {"ratio_vs_scipy": 2e4, "accuracy_position_rad": 5e-7, "ratio_vs_numba": 3.0,
        "edc_float64_pulse_steps_per_s": 5e7, "grad_over_forward": 3.0, "compile_s": 2.0,
        "headline_n": 100_000, "grad_n": 1000}
BAD = {"ratio_vs_scipy": 5e3, "ratio_vs_numba": 1.5, "edc_float64_pulse_steps_per_s": 3e7,
       "grad_over_forward": 5.0, "compile_s": 6.0}


def _verdicts(headline):
    return {t["id"]: t["met"] for t in suite.evaluate_targets(headline)}


def test_targets_flip_with_the_measured_values():
    assert set(_verdicts(GOOD).values()) == {True}
    for key, bad in BAD.items():
        h = dict(GOOD, **{key: bad})
        v = _verdicts(h)
        tid = next(t for t, spec in suite.TARGETS.items() if spec[1] == key)
        assert v[tid] is False, key
        assert all(m is True for t, m in v.items() if t != tid), key
    # exactly at the threshold counts as met
    edge = dict(GOOD, ratio_vs_scipy=1e4, ratio_vs_numba=2.0, grad_over_forward=4.0, compile_s=5.0,
                edc_float64_pulse_steps_per_s=4e7)
    assert set(_verdicts(edge).values()) == {True}
    rows = suite.evaluate_targets(GOOD)
    assert all(r["value"] == GOOD[r["quantity"]] for r in rows)


def test_scipy_target_needs_the_accuracy():
    assert _verdicts(dict(GOOD, accuracy_position_rad=2e-6))["speedup_vs_scipy"] is False
    no_acc = {k: v for k, v in GOOD.items() if k != "accuracy_position_rad"}
    assert _verdicts(no_acc)["speedup_vs_scipy"] is None


def test_unmeasured_targets_are_not_judged():
    rows = suite.evaluate_targets({"ratio_vs_numba_note": "numba is not importable"})
    assert all(r["met"] is None and r["value"] is None for r in rows)
    assert next(r for r in rows if r["id"] == "speedup_vs_numba")["note"] == "numba is not importable"
    assert _verdicts(dict(GOOD, compile_s=float("nan")))["compile"] is None


def _run(impl, dtype, n, steps_per_s, *, task="edc", P=600, S=6, compile_s=1.0):
    return {"ok": True, "task": task, "impl": impl, "dtype": dtype, "n": n, "n_pulses": P,
            "substeps": S, "steps_per_s": steps_per_s, "steady_s": n * P / steps_per_s,
            "compile_s": compile_s, "peak_rss_MiB": 300.0, "loop": "edc", "step_unit": "pulse",
            "scenarios_per_s": steps_per_s / P, "first_call_s": compile_s + 0.1, "n_runs": 3,
            "failed_scenarios": 0}


def _synthetic_results():
    runs = [_run("jax", "float64", 100, 1e6), _run("jax", "float64", 10_000, 3e7, compile_s=3.0),
            _run("jax", "float64", 100_000, 5e7), _run("jax", "float32", 100_000, 6e7, compile_s=4.0),
            _run("numba", "float64", 10_000, 1e7), _run("numba", "float64", 100_000, 2e7),
            _run("jax", "float64", 10_000, 1e8, S=3),  # not the main grid: ignored
            {"ok": False, "task": "edc", "impl": "jax", "dtype": "float64", "n": 1}]
    return {"suite": {"n_pulses": 600, "substeps": 6, "sweep_substeps": [3, 6], "sweep_n": 10_000,
                      "pulses_list": [600], "pulses_n": 10_000},
            "runs": runs, "scipy": {"ok": True, "pulse_steps_per_s": 4e3},
            "accuracy": {"jax_float64": {"max_abs_position_error_rad": 4e-7},
                         "jax_float64_substeps": {"3": {"max_abs_position_error_rad": 3e-6},
                                                  "6": {"max_abs_position_error_rad": 4e-7}}},
            "grad": {"ok": True, "grad_over_forward": 3.5, "n": 1000}}


def test_headline_is_computed_from_the_runs():
    res = _synthetic_results()
    h = suite.headline_numbers(res)
    assert h["headline_n"] == 100_000
    assert h["edc_float64_pulse_steps_per_s"] == 5e7
    assert h["ratio_vs_scipy"] == pytest.approx(5e7 / 4e3)
    assert h["ratio_vs_numba"] == pytest.approx(2.5)
    assert h["compile_s"] == 4.0 and h["grad_over_forward"] == 3.5
    assert set(_verdicts(h).values()) == {True}
    # a faster numba peer, measured in the same run, flips the numba target only
    slow = copy.deepcopy(res)
    next(r for r in slow["runs"] if r["impl"] == "numba" and r["n"] == 100_000)["steps_per_s"] = 4e7
    v = _verdicts(suite.headline_numbers(slow))
    assert v["speedup_vs_numba"] is False and v["edc_throughput"] is True
    # without numba at 100,000 the headline N is the largest common one
    res["runs"] = [r for r in res["runs"] if not (r["impl"] == "numba" and r["n"] == 100_000)]
    h = suite.headline_numbers(res)
    assert h["headline_n"] == 10_000 and h["ratio_vs_numba"] == pytest.approx(3.0)
    assert _verdicts(h)["edc_throughput"] is False  # 3e7 at N = 10,000
    d = suite.derived_tables(res)
    assert d["sweep_at_accuracy_target"]["substeps"] == 6


# ------------------------------------------------------------------------------ the smoke run
@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    p = subprocess.run([sys.executable, str(BENCH / "suite.py"), "--smoke", "--jobs", "2",
                        "--out", str(out)], env=env, capture_output=True, text=True, timeout=600,
                       check=False)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, json.loads((out / "bench.json").read_text()), p.stdout


def test_smoke_schema(smoke):
    out, res, _ = smoke
    for key in ("schema_version", "suite", "machine", "scipy", "runs", "accuracy", "grad", "derived",
                "headline", "targets", "notes", "files"):
        assert key in res, key
    m = res["machine"]
    for key in ("cpu_model", "cpu_count", "jax", "jaxlib", "numpy", "scipy", "numba", "xla_flags",
                "devices", "device_kind", "default_backend", "date"):
        assert key in m, key
    if m["default_backend"] == "cpu":
        assert m["xla_flags_set_by_suite"] and "device_count" in m["xla_flags"]
    assert (out / "bench.md").read_text().startswith("# edcjax benchmark suite")
    assert (out / "scaling.png").stat().st_size > 10_000
    assert res["files"]["plot"] == "scaling.png"
    assert res["suite"]["mode"] == "smoke" and res["suite"]["jobs"] == 2
    assert res["suite"]["timings_valid"] is False


def test_smoke_runs(smoke):
    _, res, _ = smoke
    runs = res["runs"]
    assert runs and all(r["ok"] for r in runs), [r.get("error") for r in runs if not r["ok"]]
    seen = {(r["impl"], r["dtype"]) for r in runs}
    assert {("jax", "float64"), ("jax", "float32"), ("numpy", "float64"),
            ("baseline", "float64")} <= seen
    # smoke mode times no numba configuration (its kernel compiles per process); the numba
    # peer runs in the accuracy worker, or is skipped with a note
    if res["machine"]["numba"] is None:
        assert any("numba" in n for n in res["notes"])
    else:
        assert "numba_float64" in res["accuracy"]
    for r in runs:
        assert r["n_runs"] >= 3 and len(r["runs_s"]) == r["n_runs"]
        assert r["steady_s"] > 0 and r["first_call_s"] > 0 and r["peak_rss_MiB"] > 50
        assert r["steps_per_s"] == pytest.approx(r["steps_total"] / r["steady_s"])
        assert r["scenarios_per_s"] == pytest.approx(r["n"] / r["steady_s"])
        assert r["failed_scenarios"] == 0
        if r["task"] == "baseline":
            assert r["step_unit"] == "sample" and r["steps_per_scenario"] == r["n_samples"]
        else:
            assert r["step_unit"] == "pulse" and r["steps_per_scenario"] == r["n_pulses"]
    assert res["scipy"]["ok"] and res["scipy"]["pulse_steps_per_s"] > 0
    g = res["grad"]
    assert g["ok"] and g["grad_finite"] and g["grad_over_forward"] > 0
    assert g["fd_rel_error"] < 1e-3


def test_smoke_accuracy(smoke):
    _, res, _ = smoke
    acc = res["accuracy"]
    limits = {"jax_float64": 1e-6, "numpy_float64": 1e-6, "numba_float64": 1e-6,
              "jax_float32": 1e-4, "baseline_float64": 1e-6}
    for key, lim in limits.items():
        if key == "numba_float64" and res["machine"]["numba"] is None:
            continue
        a = acc[key]
        for q in ("max_abs_position_error_rad", "max_abs_deviation_rad"):
            assert math.isfinite(a[q]) and a[q] < lim, (key, q, a[q])
        assert a["status_equal"]
    sweep = acc["jax_float64_substeps"]
    assert set(sweep) == {str(s) for s in res["suite"]["sweep_substeps"]}
    assert all(math.isfinite(v["max_abs_position_error_rad"]) for v in sweep.values())
    rows = res["derived"]["substeps_sweep"]
    assert [w["substeps"] for w in rows] == res["suite"]["sweep_substeps"]
    assert all(w["steps_per_s"] > 0 for w in rows)


def test_smoke_targets_follow_the_numbers(smoke):
    out, res, _ = smoke
    h = res["headline"]
    assert res["targets"] == suite.evaluate_targets(h)
    assert h == suite.headline_numbers(res)
    jax64 = [r for r in res["runs"] if r["impl"] == "jax" and r["dtype"] == "float64"
             and r["n"] == h["headline_n"] and r["n_pulses"] == res["suite"]["n_pulses"]
             and r["substeps"] == res["suite"]["substeps"]]
    assert h["edc_float64_pulse_steps_per_s"] == jax64[0]["steps_per_s"]
    assert h["ratio_vs_scipy"] == pytest.approx(jax64[0]["steps_per_s"]
                                                / res["scipy"]["pulse_steps_per_s"])
    # feed other numbers in: the Markdown verdicts change with them
    md = (out / "bench.md").read_text()
    assert "## Targets" in md
    for target in ("compile", "grad_over_forward"):
        for value, verdict in ((1e9, "not met"), (1e-9, "**met**")):
            r2 = copy.deepcopy(res)
            key = suite.TARGETS[target][1]
            r2["headline"][key] = value
            r2["targets"] = suite.evaluate_targets(r2["headline"])
            row = next(line for line in suite.render_markdown(r2).splitlines()
                       if line.startswith("| " + suite.TARGETS[target][0]))
            assert verdict in row, row


def test_smoke_scaling_series(smoke):
    _, res, _ = smoke
    sc = res["derived"]["scaling"]
    assert [p["n"] for p in sc["vs_n"]["jax_float64"]] == sorted(
        res["suite"]["n_list"] + res["suite"]["jax_extra_n"])
    assert [p["n_pulses"] for p in sc["vs_pulses"]] == res["suite"]["pulses_list"]
