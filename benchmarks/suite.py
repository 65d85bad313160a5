"""The benchmark suite: one command for every speed, accuracy, memory and scaling figure.

A script, separate from the tests (see benchmarks/README.md)::

    python benchmarks/suite.py [--quick | --smoke] [--out results/bench] [--n-max N]
        [--repeats R] [--impls jax,baseline,numpy,numba,scipy] [--jobs 1] [--timeout S]

On one fixed scenario set (:func:`bench_core.random_specs`: H_c2 at 200–500 rad/s, mean load,
a sine at 8.0e-3 rad⁻¹, quintic sheet edges at 80 pages/min, ±20 % inertia; 600 pulses,
6 RK4 sub-steps per pulse) it measures

- the event-driven (EDC) loop, :func:`edcjax.simulate_batch` with :class:`edcjax.EventDriven`
  (summaries only; on a CPU a large batch runs in cache-sized, sharded blocks), in float64 and
  float32 at N = 1, 100, (1,000,) 10,000 and 100,000 scenarios: compile (first call) and
  steady-state time (median of ≥ 3 runs), scenario-pulse-steps/s, scenarios/s;
- the time-driven observer-based baseline, :func:`edcjax.simulate` with :class:`edcjax.TimeDriven`
  with :class:`edcjax.observer.ObserverPD` (12 PPR, 250 Hz, 8 RK4 sub-steps per sample) on
  the same plants and disturbances over the same simulated time at the centre speed
  (350 rad/s); its steps are counted as samples × scenarios;
- the numpy and the numba ``prange`` peers (benchmarks/peers.py, ``form="speed"``) of the
  same loop, and the scipy reference (:func:`edcjax.reference.simulate_reference`) on a
  subsample (rate per scenario);
- the accuracy of every implementation against the float64 scipy reference on that
  subsample (max |position error trace difference| and |deviation difference|), and an
  accuracy-vs-sub-steps sweep of the JAX path with its rate;
- peak RSS (``ru_maxrss``) per configuration: each (implementation, dtype, N) runs in its
  own child process (``--worker``), which prints one JSON line;
- ``jax.grad`` of a smooth loss with respect to the H_c2 gains (kp, kd) through 1,000
  scenarios against the forward pass of the same function;
- scaling of time and peak memory against N and against n_pulses (log–log plot);
- compile time against the RK4 sub-step count S (4 … 1,000) of the EDC loop, its
  ``jax.grad`` and the time-driven loop (``jax.jit(f).lower(...).compile()``, one process
  per S, ``jax.clear_caches()`` between the programs).

It writes ``bench.json`` (everything, plus machine facts), ``bench.md`` (tables and the
targets, evaluated from the measured numbers) and ``scaling.png`` into ``--out``.

On a CPU it exposes one XLA host device per core and, on an AVX-512 CPU, the 512-bit vector
width (``bench_core.default_xla_flags``; recorded in bench.json) unless XLA_FLAGS is set; on a
GPU it runs unchanged (the flag only concerns the host platform, the device kind is
recorded). ``--quick`` runs N = 1, 100, 1,000; ``--smoke`` is the tiny mode of the tests.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SCHEMA_VERSION = 1

# --- the baseline (time-driven) setup: paper section 4 -------------------------------------
BASELINE_PPR = 12
BASELINE_SAMPLE_PERIOD_S = 0.004
BASELINE_SUBSTEPS = 8
CENTRE_SPEED_RAD_S = 350.0  # the baseline window covers the EDC window's time at this speed
NOMINAL_MOTOR = {"inertia_kgm2": 1.83e-4, "torque_constant_Nm_per_A": 0.028,
                 "resistance_ohm": 1.0, "damping_Nms_per_rad": 3e-5}

ACCURACY_TARGET_RAD = 1e-6
IMPLS = ("jax", "baseline", "numpy", "numba", "scipy")
DTYPES = ("float64", "float32")

#: the compile-time figure: sub-step counts, and the programs compiled at each
COMPILE_SUBSTEPS = (4, 6, 16, 64, 256, 1000)
COMPILE_PROGRAMS = ("edc", "edc_grad", "baseline")
COMPILE_TARGET_S = 5.0
COMPILE_N = 8  # scenarios: the compile time hardly depends on N

MODES = {
    "default": {
        "n_list": [1, 100, 10_000, 100_000],
        "jax_extra_n": [1_000],  # JAX EDC float64 only, for the scaling plot
        "numpy_n": [1, 100, 10_000],
        "baseline_n": [1, 100, 10_000],
        "baseline_n_accelerator": [1, 100, 10_000, 100_000],
        "n_pulses": 600, "substeps": 6,
        "sweep_substeps": [3, 4, 5, 6, 8], "sweep_n": 10_000,
        "pulses_list": [150, 600, 2400], "pulses_n": 10_000,
        "ref_sample": 8, "ref_pool": 10_000, "ref_repeats": 3, "baseline_ref_sample": 2,
        "grad_n": 1_000, "repeats": 3, "min_time_s": 0.5, "numba_dtypes": list(DTYPES),
        "baseline_dtypes": list(DTYPES),
        "compile_substeps": list(COMPILE_SUBSTEPS), "compile_programs": list(COMPILE_PROGRAMS),
    },
    "quick": {
        "n_list": [1, 100, 1_000],
        "jax_extra_n": [],
        "numpy_n": [1, 100, 1_000],
        "baseline_n": [1, 100, 1_000],
        "baseline_n_accelerator": [1, 100, 1_000],
        "n_pulses": 600, "substeps": 6,
        "sweep_substeps": [3, 4, 5, 6], "sweep_n": 1_000,
        "pulses_list": [150, 600, 2400], "pulses_n": 1_000,
        "ref_sample": 4, "ref_pool": 1_000, "ref_repeats": 3, "baseline_ref_sample": 1,
        "grad_n": 1_000, "repeats": 3, "min_time_s": 0.3, "numba_dtypes": list(DTYPES),
        "baseline_dtypes": list(DTYPES),
        "compile_substeps": list(COMPILE_SUBSTEPS), "compile_programs": list(COMPILE_PROGRAMS),
    },
    "smoke": {  # the tests: every kind of measurement once, tiny
        "n_list": [8],
        "jax_extra_n": [1],
        "numpy_n": [8],
        "baseline_n": [8],
        "baseline_n_accelerator": [8],
        "n_pulses": 60, "substeps": 6,
        "sweep_substeps": [3, 6], "sweep_n": 8,
        "pulses_list": [30, 60], "pulses_n": 8,
        "ref_sample": 2, "ref_pool": 8, "ref_repeats": 1, "baseline_ref_sample": 1,
        "grad_n": 8, "grad_substeps": 2,  # the grad compile grows with S (unrolled)
        "repeats": 3, "min_time_s": 0.0, "numba_dtypes": ["float64"],
        "baseline_dtypes": ["float64"],
        "numba_n": [],  # numba compiles per process (~7 s): only its accuracy worker runs
        "compile_substeps": [64], "compile_programs": list(COMPILE_PROGRAMS),
    },
}

# --- the targets of the performance issue ----------------------------------------------------
#: id -> (description, measured quantity, comparison, threshold, unit)
TARGETS = {
    "speedup_vs_scipy": ("EDC float64 ≥ 10,000× the scipy reference at ≤ 1e-6 rad",
                         "ratio_vs_scipy", ">=", 1.0e4, "×"),
    "speedup_vs_numba": ("EDC float64 ≥ 2× the numba prange peer (same N, same run)",
                         "ratio_vs_numba", ">=", 2.0, "×"),
    "edc_throughput": ("EDC float64 ≥ 4e7 scenario-pulse-steps/s",
                       "edc_float64_pulse_steps_per_s", ">=", 4.0e7, "pulse-steps/s"),
    "grad_over_forward": ("jax.grad ≤ 4× the forward pass (1,000 scenarios)",
                          "grad_over_forward", "<=", 4.0, "×"),
    "compile": ("compile (first call − steady run) ≤ 5 s",
                "compile_s", "<=", 5.0, "s"),
}
#: evaluated only when the suite ran the compile sweep (``compile_vs_substeps`` in bench.json)
SWEEP_TARGETS = {
    "compile_vs_substeps": ((f"compile ≤ {COMPILE_TARGET_S:g} s for S ≤ 1000 (EDC loop, "
                             "trace + lower + XLA compile)"),
                            "compile_substeps_max_s", "<=", COMPILE_TARGET_S, "s"),
}


# =============================================================================================
# targets and derived numbers (pure Python: no jax; the tests feed numbers in here)
# =============================================================================================
def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def evaluate_targets(headline: dict) -> list[dict]:
    """The targets table from the measured headline numbers (:func:`headline_numbers`).

    Each row: ``id``, ``target`` (text), ``quantity``, ``comparison``, ``threshold``,
    ``unit``, ``value`` (measured, or None), ``met`` (True / False, or None when not
    measured) and ``note``. The scipy target also needs the accuracy of the same
    configuration (``accuracy_position_rad``) to be ≤ 1e-6 rad.
    """
    rows = []
    targets = dict(TARGETS)
    targets.update({tid: spec for tid, spec in SWEEP_TARGETS.items()
                    if spec[1] in headline or f"{spec[1]}_note" in headline})
    for tid, (text, key, cmp, thr, unit) in targets.items():
        value = headline.get(key)
        note = ""
        if not _finite(value):
            met, value = None, None
            note = headline.get(f"{key}_note", "not measured")
        else:
            met = value >= thr if cmp == ">=" else value <= thr
        if tid == "speedup_vs_scipy":
            acc = headline.get("accuracy_position_rad")
            if not _finite(acc):
                met = None
                note = note or "accuracy not measured"
            else:
                note = (note + "; " if note else "") + f"accuracy {acc:.2g} rad"
                if met is not None:
                    met = bool(met and acc <= ACCURACY_TARGET_RAD)
        where = {"grad_over_forward": "grad_n"}.get(tid, "headline_n")
        if tid == "compile_vs_substeps" and headline.get("compile_substeps_note_S"):
            note = (note + "; " if note else "") + headline["compile_substeps_note_S"]
        elif not tid.startswith("compile") and headline.get(where) is not None:
            note = (note + "; " if note else "") + f"N = {headline[where]:,}"
        rows.append({"id": tid, "target": text, "quantity": key, "comparison": cmp,
                     "threshold": thr, "unit": unit, "value": value, "met": met, "note": note})
    return rows


def _runs(results, **match):
    out = []
    for r in results.get("runs", []):
        if r.get("ok") and all(r.get(k) == v for k, v in match.items()):
            out.append(r)
    return out


def _one(results, **match):
    rs = _runs(results, **match)
    return rs[0] if rs else None


def headline_numbers(results: dict) -> dict:
    """The numbers the targets are evaluated on, from a results dict (``bench.json``).

    - ``headline_n``: the largest N at which both the JAX EDC float64 loop and the numba
      float64 peer ran (the largest JAX N without numba);
    - ``edc_float64_pulse_steps_per_s``: JAX EDC float64 at ``headline_n``, default sub-steps
      and pulses;
    - ``ratio_vs_scipy``: that rate over the scipy reference's per-scenario rate (same run);
      ``accuracy_position_rad``: the JAX float64 max position error vs scipy (default S);
    - ``ratio_vs_numba``: that rate over numba float64 at the same N (same run);
    - ``grad_over_forward``: jax.grad time over forward time;
    - ``compile_s``: the largest compile estimate (first call − median steady run) of the
      JAX EDC runs of the main grid (both dtypes, all N).
    """
    s = results.get("suite", {})
    P, S = s.get("n_pulses"), s.get("substeps")
    main = dict(task="edc", n_pulses=P, substeps=S)
    jax64 = {r["n"]: r for r in _runs(results, impl="jax", dtype="float64", **main)}
    nb64 = {r["n"]: r for r in _runs(results, impl="numba", dtype="float64", **main)}
    h: dict = {}
    common = sorted(set(jax64) & set(nb64))
    n_head = common[-1] if common else (max(jax64) if jax64 else None)
    h["headline_n"] = n_head
    if n_head is not None and n_head in jax64:
        rate = jax64[n_head]["steps_per_s"]
        h["edc_float64_pulse_steps_per_s"] = rate
        sc = results.get("scipy") or {}
        if _finite(sc.get("pulse_steps_per_s")):
            h["ratio_vs_scipy"] = rate / sc["pulse_steps_per_s"]
        else:
            h["ratio_vs_scipy_note"] = "scipy reference not measured"
        if n_head in nb64:
            h["ratio_vs_numba"] = rate / nb64[n_head]["steps_per_s"]
        else:
            h["ratio_vs_numba_note"] = (results.get("notes_by_key", {}).get("numba")
                                        or "numba not measured")
    else:
        h["edc_float64_pulse_steps_per_s_note"] = "JAX EDC float64 not measured"
    acc = (results.get("accuracy") or {}).get("jax_float64") or {}
    if _finite(acc.get("max_abs_position_error_rad")):
        h["accuracy_position_rad"] = acc["max_abs_position_error_rad"]
    g = results.get("grad") or {}
    if g.get("ok") and _finite(g.get("grad_over_forward")):
        h["grad_over_forward"] = g["grad_over_forward"]
        h["grad_n"] = g.get("n")
    else:
        h["grad_over_forward_note"] = g.get("error", "gradient pass not measured")
    comp = [r["compile_s"] for r in _runs(results, impl="jax", **main) if _finite(r.get("compile_s"))]
    if comp:
        h["compile_s"] = max(comp)
    if "compile_vs_substeps" in results:
        rows = compile_table(results)
        edc = [(r["substeps"], r["edc_s"]) for r in rows
               if r["substeps"] <= 1000 and _finite(r["edc_s"])]
        if edc:
            S_max, t_max = max(edc, key=lambda x: x[1])
            h["compile_substeps_max_s"] = t_max
            h["compile_substeps_note_S"] = (f"worst S = {S_max} of "
                                            f"{', '.join(str(r['substeps']) for r in rows)}")
        else:
            h["compile_substeps_max_s_note"] = "compile sweep not measured"
    return h


def compile_table(results: dict) -> list[dict]:
    """One row per sub-step count of the compile sweep: seconds (trace + lower + XLA
    compile, wall) and CPU seconds per program, sorted by S."""
    rows = []
    for rec in results.get("compile_vs_substeps") or []:
        if not rec.get("ok"):
            rows.append({"substeps": rec.get("substeps"), "ok": False, "error": rec.get("error"),
                         **{f"{p}_s": None for p in COMPILE_PROGRAMS}})
            continue
        row = {"substeps": rec["substeps"], "ok": True, "form": rec.get("form"),
               "loadavg_start": rec.get("loadavg_start"), "loadavg_end": rec.get("loadavg_end")}
        for p in COMPILE_PROGRAMS:
            m = (rec.get("programs") or {}).get(p) or {}
            row[f"{p}_s"] = m.get("total_s")
            row[f"{p}_cpu_s"] = m.get("cpu_s")
        rows.append(row)
    return sorted(rows, key=lambda r: r["substeps"] if r["substeps"] is not None else -1)


def derived_tables(results: dict) -> dict:
    """Rates, ratios (vs scipy and vs numba, same N, same dtype, same run), the sub-step
    sweep and the scaling series, from ``results["runs"]``."""
    s = results["suite"]
    P, S = s["n_pulses"], s["substeps"]
    main = dict(task="edc", n_pulses=P, substeps=S)
    scipy_rate = (results.get("scipy") or {}).get("pulse_steps_per_s")
    rows = []
    for r in sorted(_runs(results, **main) + _runs(results, task="baseline"),
                    key=lambda r: (r["impl"], r["dtype"], r["n"])):
        row = {k: r.get(k) for k in ("impl", "loop", "dtype", "n", "step_unit", "steps_per_s",
                                     "scenarios_per_s", "first_call_s", "compile_s", "steady_s",
                                     "best_s", "n_runs", "peak_rss_MiB", "failed_scenarios",
                                     "loadavg_start", "loadavg_end")}
        row["ratio_vs_scipy"] = (r["steps_per_s"] / scipy_rate
                                 if r["task"] == "edc" and _finite(scipy_rate) else None)
        nb = _one(results, impl="numba", dtype=r["dtype"], n=r["n"], **main)
        row["ratio_vs_numba"] = (r["steps_per_s"] / nb["steps_per_s"]
                                 if nb is not None and r["task"] == "edc" else None)
        rows.append(row)
    sweep = []
    acc_sweep = ((results.get("accuracy") or {}).get("jax_float64_substeps") or {})
    for S_ in s.get("sweep_substeps", []):
        r = _one(results, task="edc", impl="jax", dtype="float64", n=s["sweep_n"], n_pulses=P,
                 substeps=S_)
        a = acc_sweep.get(str(S_), {})
        sweep.append({"substeps": S_, "n": s["sweep_n"],
                      "max_abs_position_error_rad": a.get("max_abs_position_error_rad"),
                      "max_abs_deviation_rad": a.get("max_abs_deviation_rad"),
                      "max_abs_pulse_time_s": a.get("max_abs_pulse_time_s"),
                      "steps_per_s": r["steps_per_s"] if r else None,
                      "ratio_vs_scipy": (r["steps_per_s"] / scipy_rate
                                         if r and _finite(scipy_rate) else None)})
    ok = [w for w in sweep if _finite(w["max_abs_position_error_rad"])
          and w["max_abs_position_error_rad"] <= ACCURACY_TARGET_RAD and _finite(w["steps_per_s"])]
    at_target = max(ok, key=lambda w: w["steps_per_s"]) if ok else None
    vs_n = {}
    for r in _runs(results, **main) + _runs(results, task="baseline"):
        vs_n.setdefault(f"{r['impl']}_{r['dtype']}", []).append(
            {"n": r["n"], "steady_s": r["steady_s"], "peak_rss_MiB": r["peak_rss_MiB"],
             "steps_per_s": r["steps_per_s"]})
    for v in vs_n.values():
        v.sort(key=lambda x: x["n"])
    vs_p = sorted(({"n_pulses": r["n_pulses"], "n": r["n"], "steady_s": r["steady_s"],
                    "peak_rss_MiB": r["peak_rss_MiB"], "steps_per_s": r["steps_per_s"]}
                   for r in _runs(results, task="edc", impl="jax", dtype="float64",
                                  n=s["pulses_n"], substeps=S)
                   if r["n_pulses"] in s.get("pulses_list", [])), key=lambda x: x["n_pulses"])
    return {"rates": rows, "substeps_sweep": sweep, "sweep_at_accuracy_target": at_target,
            "scaling": {"vs_n": vs_n, "vs_pulses": vs_p}}


# =============================================================================================
# Markdown
# =============================================================================================
def _f(x, fmt="{:.3g}", none="—"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    if isinstance(x, bool):
        return "yes" if x else "no"
    return fmt.format(x)


def _int(x):
    return _f(x, "{:,}")


def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def render_markdown(results: dict) -> str:
    s, m, d = results["suite"], results["machine"], results["derived"]
    L = [f"# edcjax benchmark suite ({s['mode']})", ""]
    L.append(f"{m.get('date', '')} · {m.get('cpu_model', '?')} · {m.get('cpu_count', '?')} cores · "
             f"JAX {m.get('jax', '?')} on {m.get('default_backend', '?')} "
             f"({m.get('device_kind', '?')}, {m.get('n_devices', '?')} device(s)) · "
             f"numba {m.get('numba') or 'not installed'} · XLA_FLAGS `{m.get('xla_flags') or ''}`"
             f"{' (set by the suite)' if m.get('xla_flags_set_by_suite') else ''}")
    L.append("")
    L.append(f"Scenario set: {s['scenario_set']}. {s['n_pulses']} pulses ({s['settle_pulses']} "
             f"settling), {s['substeps']} RK4 sub-steps per pulse. Baseline: "
             f"{s['baseline']['description']}. Times are medians of ≥ {s['repeats']} steady runs "
             f"after a first (compiling) call, each configuration in its own process; every "
             f"ratio is between numbers of this run. Suite wall time {s.get('wall_s', 0):.0f} s.")
    if s.get("jobs", 1) > 1:
        L += ["", f"**Warning:** run with --jobs {s['jobs']}: workers ran concurrently, timings "
                  "are not comparable."]
    L += ["", "## Targets", ""]
    rows = []
    for t in results["targets"]:
        unit = t["unit"]
        val = _f(t["value"]) + (f" {unit}" if t["value"] is not None else "")
        met = {True: "**met**", False: "not met", None: "not measured"}[t["met"]]
        rows.append([t["target"], f"{t['comparison']} {t['threshold']:g} {unit}", val, met,
                     t["note"]])
    L.append(_table(["target", "threshold", "measured", "verdict", "note"], rows))
    h = results["headline"]
    L += ["", f"Headline configuration: JAX EDC float64 at N = {_int(h.get('headline_n'))}, "
              f"{s['n_pulses']} pulses, S = {s['substeps']}."]
    at = d.get("sweep_at_accuracy_target")
    if at:
        L.append(f"Fastest sub-step count meeting {ACCURACY_TARGET_RAD:g} rad in the sweep "
                 f"(N = {_int(at['n'])}): S = {at['substeps']}, {_f(at['steps_per_s'])} "
                 f"pulse-steps/s, {_f(at['ratio_vs_scipy'], '{:,.0f}')}× scipy.")

    L += ["", "## Rates", "",
          "Scenario-pulse-steps/s = N × pulses / steady time (the baseline: N × samples / "
          "steady time, its steps are sample periods of 4 ms with 8 RK4 sub-steps, not pulses). "
          "Ratios divide by the scipy reference's per-scenario rate and by the numba peer of the "
          "same dtype at the same N.", ""]
    rows = []
    for r in d["rates"]:
        rows.append([r["impl"], r["loop"], r["dtype"], _int(r["n"]), _f(r["steps_per_s"]),
                     r["step_unit"], _f(r["scenarios_per_s"]), _f(r["steady_s"]),
                     _f(r.get("best_s")), _f(r["ratio_vs_scipy"], "{:,.0f}"),
                     _f(r["ratio_vs_numba"], "{:.2f}"), r.get("failed_scenarios"),
                     f"{_f(r.get('loadavg_start'), '{:.1f}')}→{_f(r.get('loadavg_end'), '{:.1f}')}"])
    L.append(_table(["impl", "loop", "dtype", "N", "steps/s", "step", "scenarios/s",
                     "steady s", "best s", "× scipy", "× numba", "failed", "load"], rows))
    L += ["", f"steady = median, best = fastest of the steady runs; load = the machine's 1-minute "
              f"load average before → after the runs ({results['machine'].get('cpu_count')} "
              "cores: a higher load means the timings were contended)."]
    sc = results.get("scipy") or {}
    if sc.get("ok"):
        L += ["", f"scipy reference: {sc['scenarios']} scenarios × {sc['n_pulses']} pulses, "
                  f"{_f(sc['seconds_per_scenario'])} s per scenario (median of {sc['repeats']}), "
                  f"{_f(sc['pulse_steps_per_s'])} pulse-steps/s, "
                  f"{_f(sc['scenarios_per_s'])} scenarios/s."]
    bref = (results.get("accuracy") or {}).get("baseline_reference") or {}
    if bref.get("ok"):
        L.append(f"Baseline scipy reference (edcjax.reference_timedriven): "
                 f"{_f(bref['seconds_per_scenario'])} s per scenario, "
                 f"{_f(bref['sample_steps_per_s'])} sample-steps/s.")

    L += ["", "## Accuracy against the float64 scipy reference", "",
          f"On {sc.get('scenarios', '?')} scenarios of the set (ids {sc.get('ids', '?')}): the "
          "largest |position error trace difference| over all pulses, |deviation difference| "
          "and (JAX) |pulse time difference|. The baseline is compared with its own scipy "
          "reference (edcjax.reference_timedriven) at the sample instants.", ""]
    rows = []
    for key, a in sorted((results.get("accuracy") or {}).items()):
        if key == "jax_float64_substeps" or not isinstance(a, dict) or "max_abs_position_error_rad" not in a:
            continue
        rows.append([key, a.get("substeps", "—"), _f(a.get("max_abs_position_error_rad"), "{:.2e}"),
                     _f(a.get("max_abs_deviation_rad"), "{:.2e}"),
                     _f(a.get("max_abs_pulse_time_s"), "{:.2e}"), _f(a.get("status_equal")),
                     _f(a.get("meets_target"))])
    L.append(_table(["implementation", "S", "position rad", "deviation rad", "pulse time s",
                     "status equal", f"≤ {ACCURACY_TARGET_RAD:g} rad"], rows))
    L += ["", "### Accuracy against sub-steps (JAX float64)", ""]
    rows = [[w["substeps"], _f(w["max_abs_position_error_rad"], "{:.2e}"),
             _f(w["max_abs_deviation_rad"], "{:.2e}"), _f(w["max_abs_pulse_time_s"], "{:.2e}"),
             _f(w["steps_per_s"]), _f(w["ratio_vs_scipy"], "{:,.0f}")] for w in d["substeps_sweep"]]
    L.append(_table(["S", "position rad", "deviation rad", "pulse time s",
                     f"pulse-steps/s (N = {_int(s['sweep_n'])})", "× scipy"], rows))

    L += ["", "## Compile and first call", "",
          "first call = compile + one run; compile ≈ first call − median steady run.", ""]
    rows = [[r["impl"], r["loop"], r["dtype"], _int(r["n"]), _f(r["first_call_s"]),
             _f(r["compile_s"]), _f(r["steady_s"])] for r in d["rates"]
            if r["impl"] in ("jax", "baseline", "numba")]
    L.append(_table(["impl", "loop", "dtype", "N", "first call s", "compile s", "steady s"], rows))
    crow = compile_table(results)
    if crow:
        unroll = next((r.get("substep_unroll") for r in results.get("compile_vs_substeps", [])
                       if r.get("ok")), None)
        L += ["", "### Compile time against sub-steps", "",
              f"`jax.jit(f).lower(...).compile()` (trace + lowering + XLA), wall seconds (CPU "
              f"seconds in parentheses), N = {COMPILE_N}, {s['n_pulses']} pulses, one process per "
              f"S, `jax.clear_caches()` between the programs: the EDC loop (`simulate`), "
              f"`jax.grad` of the tuning loss through it (`adjoint='discrete'`) and the "
              f"time-driven loop with S sub-steps per sample. Up to S = {unroll} the RK4 stages "
              "are unrolled into the pulse body, above it each pulse loops over its sub-steps "
              "(`edcjax.adjoint.SUBSTEP_UNROLL`). The target row is the EDC loop's worst S.", ""]
        rows = []
        for r in crow:
            if not r["ok"]:
                rows.append([r["substeps"], "—", "failed", "", "", (r.get("error") or "")[:80]])
                continue
            rows.append([r["substeps"], r.get("form") or "—"]
                        + [f"{_f(r[f'{p}_s'])} ({_f(r[f'{p}_cpu_s'])})" for p in COMPILE_PROGRAMS]
                        + [f"{_f(r.get('loadavg_start'), '{:.1f}')}→{_f(r.get('loadavg_end'), '{:.1f}')}"])
        L.append(_table(["S", "pulse body", "EDC loop s", "jax.grad s", "time-driven s", "load"],
                        rows))

    L += ["", "## Peak memory", "",
          "ru_maxrss of the child process of each configuration (interpreter, imports, inputs, "
          "compilation and runs); 'setup' is ru_maxrss after the inputs were built, before the "
          "first call. 'device peak' is the accelerator's peak_bytes_in_use (— on a CPU, where "
          "the RSS holds everything).", ""]
    rows = []
    for r in sorted(_runs(results), key=lambda r: (r["task"], r["impl"], r["dtype"], r["n"],
                                                    r.get("n_pulses") or 0, r.get("substeps") or 0)):
        if r["task"] not in ("edc", "baseline"):
            continue
        base = r["task"] == "baseline"
        rows.append([r["task"], r["impl"], r["dtype"], _int(r["n"]),
                     f"{r.get('n_samples')} samples" if base else r.get("n_pulses"),
                     r.get("baseline_substeps") if base else r.get("substeps"),
                     _f(r.get("rss_after_setup_MiB"), "{:.0f}"),
                     _f(r.get("peak_rss_MiB"), "{:.0f}"), _f(r.get("device_peak_MiB"), "{:.0f}")])
    L.append(_table(["task", "impl", "dtype", "N", "steps", "S", "setup MiB", "peak RSS MiB",
                     "device peak MiB"], rows))

    g = results.get("grad") or {}
    L += ["", "## Gradient pass", ""]
    if g.get("ok"):
        L.append(f"{g['loss']}; N = {_int(g['n'])}, {g['n_pulses']} pulses, S = {g['substeps']}, "
                 f"{g['dtype']}.")
        L.append("")
        L.append(_table(["pass", "first call s", "steady s", "ratio"],
                        [["forward", _f(g["forward_first_call_s"]), _f(g["forward_steady_s"]), "1"],
                         ["jax.grad, adjoint='discrete' (edcjax.adjoint; what edcjax.tuning uses)",
                          _f(g["grad_first_call_s"]), _f(g["grad_steady_s"]),
                          _f(g["grad_over_forward"], "{:.2f}")]]
                        + ([["jax.grad, adjoint='checkpoint' (JAX reverse mode, rematerialised scan)",
                             _f(g["checkpoint_grad_first_call_s"]), _f(g["checkpoint_grad_steady_s"]),
                             _f(g["checkpoint_grad_over_forward"], "{:.2f}")]]
                           if "checkpoint_grad_steady_s" in g else [])
                        + ([["jax.jacfwd, adjoint='checkpoint' (forward mode, for comparison)",
                             _f(g["jacfwd_first_call_s"]), _f(g["jacfwd_steady_s"]),
                             _f(g["jacfwd_over_forward"], "{:.2f}")]]
                           if "jacfwd_steady_s" in g else [])))
        L.append("")
        L.append(f"∂L/∂(kp, kd) = ({_f(g['grad'][0], '{:.4g}')}, {_f(g['grad'][1], '{:.4g}')}); "
                 f"central finite differences agree to {_f(g.get('fd_rel_error'), '{:.1e}')} "
                 f"(relative), the two reverse modes to "
                 f"{_f(g.get('checkpoint_vs_discrete_rel_diff'), '{:.1e}')}. "
                 f"Peak RSS {_f(g.get('peak_rss_MiB'), '{:.0f}')} MiB.")
    else:
        L.append(f"not measured: {g.get('error', 'skipped')}")

    L += ["", "## Scaling", "", "![scaling](scaling.png)", "",
          "Steady time and peak RSS against N (default pulses and sub-steps):", ""]
    rows = []
    for key, pts in sorted(d["scaling"]["vs_n"].items()):
        for p in pts:
            rows.append([key, _int(p["n"]), _f(p["steady_s"]), _f(p["steps_per_s"]),
                         _f(p["peak_rss_MiB"], "{:.0f}")])
    L.append(_table(["series", "N", "steady s", "steps/s", "peak MiB"], rows))
    L += ["", f"Against n_pulses (JAX EDC float64, N = {_int(s['pulses_n'])}):", ""]
    rows = [[p["n_pulses"], _f(p["steady_s"]), _f(p["steps_per_s"]), _f(p["peak_rss_MiB"], "{:.0f}")]
            for p in d["scaling"]["vs_pulses"]]
    L.append(_table(["pulses", "steady s", "pulse-steps/s", "peak MiB"], rows))
    if results.get("notes"):
        L += ["", "## Notes", ""] + [f"- {n}" for n in results["notes"]]
    errs = [r for r in results.get("runs", []) if not r.get("ok")]
    if errs:
        L += ["", "## Failed workers", ""]
        L += [f"- {r.get('label')}: {r.get('error', '')[-300:]}" for r in errs]
    return "\n".join(L) + "\n"


# =============================================================================================
# plot
# =============================================================================================
def plot_scaling(results: dict, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a dependency
        return False
    sc = results["derived"]["scaling"]
    s = results["suite"]
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    style = {"jax_float64": ("C0", "o", "-"), "jax_float32": ("C0", "s", "--"),
             "baseline_float64": ("C2", "o", "-"), "baseline_float32": ("C2", "s", "--"),
             "numba_float64": ("C1", "o", "-"), "numba_float32": ("C1", "s", "--"),
             "numpy_float64": ("C3", "o", "-")}
    label = {"jax": "JAX EDC", "baseline": "JAX time-driven baseline", "numba": "numba prange",
             "numpy": "numpy"}
    for key, pts in sorted(sc["vs_n"].items()):
        impl, dtype = key.split("_", 1)
        c, mk, ls = style.get(key, ("k", "x", ":"))
        n = [p["n"] for p in pts]
        ax[0, 0].loglog(n, [p["steady_s"] for p in pts], color=c, marker=mk, ls=ls,
                        label=f"{label.get(impl, impl)}, {dtype}")
        ax[0, 1].semilogx(n, [p["peak_rss_MiB"] for p in pts], color=c, marker=mk, ls=ls,
                        label=f"{label.get(impl, impl)}, {dtype}")
    ref = sc["vs_n"].get("jax_float64")
    if ref:
        n_max, t_max = ref[-1]["n"], ref[-1]["steady_s"]
        n_all = sorted({p["n"] for pts in sc["vs_n"].values() for p in pts})
        ax[0, 0].loglog(n_all, [t_max * n / n_max for n in n_all], color="0.5", ls=":", lw=2,
                        label="linear cost guide (∝ N, through JAX float64)")
    ax[0, 0].set(xlabel="scenarios N", ylabel="steady-state time per call [s]",
                 title=f"time against N ({s['n_pulses']} pulses, S = {s['substeps']})")
    ax[0, 1].set(xlabel="scenarios N", ylabel="peak RSS of the process [MiB]",
                 title="peak memory against N")
    vp = sc["vs_pulses"]
    if vp:
        P = [p["n_pulses"] for p in vp]
        ax[1, 0].loglog(P, [p["steady_s"] for p in vp], "C0o-", label="JAX EDC, float64")
        ax[1, 0].loglog(P, [vp[-1]["steady_s"] * q / P[-1] for q in P], color="0.5", ls=":", lw=2,
                        label="linear cost guide (∝ pulses)")
        ax[1, 1].semilogx(P, [p["peak_rss_MiB"] for p in vp], "C0o-", label="JAX EDC, float64")
    ax[1, 0].set(xlabel="pulses per scenario", ylabel="steady-state time per call [s]",
                 title=f"time against n_pulses (N = {s['pulses_n']:,})")
    ax[1, 1].set(xlabel="pulses per scenario", ylabel="peak RSS of the process [MiB]",
                 title=f"peak memory against n_pulses (N = {s['pulses_n']:,})")
    from matplotlib.ticker import LogLocator, NullFormatter

    for a in ax.flat:
        a.grid(True, which="both", alpha=0.3)
        a.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        a.xaxis.set_minor_formatter(NullFormatter())
        if a in (ax[0, 1], ax[1, 1]):
            a.set_ylim(bottom=0)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8)
    m = results["machine"]
    fig.suptitle(f"edcjax benchmark scaling — {m.get('cpu_model', '?')}, {m.get('cpu_count')} cores, "
                 f"{m.get('default_backend')} ({m.get('device_kind')})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return True


# =============================================================================================
# workers (child processes; each prints one JSON line)
# =============================================================================================
def _setup_worker():
    sys.path.insert(0, str(ROOT))  # benchmark this checkout's edcjax
    sys.path.insert(0, str(HERE))
    if "XLA_FLAGS" not in os.environ:  # a worker started by hand
        from bench_core import default_xla_flags

        os.environ["XLA_FLAGS"] = default_xla_flags()
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def _loadavg():
    """The 1-minute load average (the machine may be shared: a load above the core count
    means the timings were contended)."""
    try:
        return os.getloadavg()[0]
    except (OSError, AttributeError):  # pragma: no cover
        return None


def _rss_MiB() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _device_peak_MiB():
    """Peak bytes in use summed over the local accelerator devices (None on a CPU, where
    ``memory_stats`` reports nothing: the RSS is the memory there)."""
    import jax

    total, seen = 0, False
    for d in jax.local_devices():
        try:
            st = d.memory_stats()
        except Exception:  # pragma: no cover - backend dependent
            st = None
        if st and "peak_bytes_in_use" in st:
            total += st["peak_bytes_in_use"]
            seen = True
    return total / 2.0 ** 20 if seen else None


def _measure(fn, repeats: int, min_time_s: float, max_runs: int = 200):
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    runs = []
    while len(runs) < repeats or (sum(runs) < min_time_s and len(runs) < max_runs):
        t0 = time.perf_counter()
        out = fn()
        runs.append(time.perf_counter() - t0)
    return out, first, runs


def _measure_interleaved(fns: dict, repeats: int, min_time_s: float, max_rounds: int = 200):
    """:func:`_measure` for several functions whose times are compared: after each one's
    first (compiling) call they run in rounds, one call of each per round, so that the
    drift of a shared machine falls on all of them alike. Returns name -> (out, first, runs)."""
    res = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        out = fn()
        res[name] = (out, time.perf_counter() - t0, [])
    first_name = next(iter(fns))
    while True:
        runs0 = res[first_name][2]
        if len(runs0) >= max_rounds or (len(runs0) >= repeats and sum(runs0) >= min_time_s):
            break
        for name, fn in fns.items():
            t0 = time.perf_counter()
            out = fn()
            res[name][2].append(time.perf_counter() - t0)
            res[name] = (out, res[name][1], res[name][2])
    return res


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def _baseline_window(n_pulses: int) -> tuple[int, int]:
    """Samples covering the EDC window's time at the centre speed, and the settling part."""
    n = math.ceil(n_pulses * 2 * math.pi / CENTRE_SPEED_RAD_S / BASELINE_SAMPLE_PERIOD_S)
    return n, n // 6


def _baseline_batch(batch):
    """The baseline scenario on the plants and disturbances of an EDC batch (ObserverPD with
    its default design on the nominal motor, 12 PPR, the nominal K_ff)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from edcjax.observer import ObserverPD
    from edcjax.scenario import Encoder, Scenario

    (n,) = batch.batch_shape
    ctrl = ObserverPD(sample_period_s=BASELINE_SAMPLE_PERIOD_S)
    ctrl = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float64), (n,) + jnp.shape(x)),
                        ctrl)
    ctrl = eqx.tree_at(lambda c: c.feedforward_gain_V_s_per_rad, ctrl,
                       batch.controller.feedforward_gain_V_s_per_rad, is_leaf=lambda x: x is None)
    return Scenario(plant=batch.plant, encoder=Encoder(ppr=BASELINE_PPR), controller=ctrl,
                    disturbance=batch.disturbance, reference=batch.reference)


def _baseline_loop(substeps: int = BASELINE_SUBSTEPS):
    from edcjax import TimeDriven

    return TimeDriven(sample_period_s=BASELINE_SAMPLE_PERIOD_S, substeps=substeps)


def _sharded_in_trace(sc, n: int):
    """``shard_batch`` of a batch built inside a traced function (a sharding constraint on
    the device mesh), as the 0.1 ``simulate`` placed every batch itself; the new, pure
    ``simulate`` leaves the placement to its caller. Returns ``(sc, padded)``."""
    from edcjax.sharding import shard_batch

    return shard_batch(sc, n)


def _baseline_spec(spec: dict, n_samples: int, settle: int) -> dict:
    """The spec of :func:`edcjax.reference_timedriven.simulate_timedriven_reference` for the
    baseline on ``spec``'s plant and disturbance."""
    return {"motor": dict(spec["motor"]), "reference": dict(spec["reference"]),
            "disturbance": spec["disturbance"],
            "baseline": {"ppr": BASELINE_PPR, "sample_period_s": BASELINE_SAMPLE_PERIOD_S,
                         "substeps": BASELINE_SUBSTEPS, "model": dict(NOMINAL_MOTOR),
                         "feedforward_gain_V_s_per_rad":
                             spec["controller"]["feedforward_gain_V_s_per_rad"]},
            "simulation": {"n_samples": n_samples, "settle_samples": settle}}


def _sim_seconds(specs, n_pulses):
    return sum(n_pulses * 2 * math.pi / s["reference"]["speed_rad_s"] for s in specs)


def worker_facts(cfg):
    jax = _setup_worker()
    devs = jax.devices()
    out = {"jax": jax.__version__, "default_backend": jax.default_backend(),
           "devices": [str(d) for d in devs], "n_devices": len(devs),
           "device_kind": devs[0].device_kind, "platform": devs[0].platform,
           "xla_flags": os.environ.get("XLA_FLAGS")}
    try:
        import jaxlib

        out["jaxlib"] = jaxlib.__version__
    except Exception:  # pragma: no cover
        out["jaxlib"] = None
    import numpy
    import scipy

    out["numpy"], out["scipy"] = numpy.__version__, scipy.__version__
    try:
        import numba

        out["numba"] = numba.__version__
        out["numba_threads"] = numba.get_num_threads()
    except ImportError as exc:
        out["numba"] = None
        out["numba_error"] = str(exc)
    return out


def worker_timing(cfg):
    """One (impl, dtype, N, pulses, S) configuration: first call and steady runs."""
    jax = _setup_worker()
    import jax.numpy as jnp
    import numpy as np
    from bench_core import batch_from_specs, random_specs

    impl, dtype, n = cfg["impl"], cfg["dtype"], int(cfg["n"])
    P, S = int(cfg["n_pulses"]), int(cfg["substeps"])
    settle = P // 6
    t0 = time.perf_counter()
    specs = random_specs(n, cfg["seed"], P, S)
    batch = batch_from_specs(specs)
    rec = {"loop": "edc", "step_unit": "pulse", "settle_pulses": settle}
    if impl in ("jax", "baseline"):
        from edcjax.sharding import shard_batch

        ndev = jax.local_device_count()
        from edcjax import EventDriven, SaveAt, Window, simulate, simulate_batch

        if impl == "baseline":
            n_s, settle_s = _baseline_window(P)
            sc = _baseline_batch(batch).astype(jnp.dtype(dtype))
            sc, padded = shard_batch(sc, n)  # placed once; simulate itself does not shard
            loop, window = _baseline_loop(), Window.of(n_s, settle_s)

            def call():
                # one call, unblocked (as the 0.1 simulate_timedriven ran it)
                return jax.block_until_ready(simulate(sc, loop, window,
                                                      saveat=SaveAt(trace=False)))

            steps_per_scenario = n_s
            rec.update(loop="timedriven", step_unit="sample", n_samples=n_s, settle_samples=settle_s,
                       baseline_substeps=BASELINE_SUBSTEPS, padded_batch=padded)
            sim_s = n * n_s * BASELINE_SAMPLE_PERIOD_S
        else:
            # Pad and place the batch once (simulate_batch would pad and re-shard it on every
            # call, which costs more than the run at small N); the padded rows are not counted.
            sc, padded = shard_batch(batch.astype(jnp.dtype(dtype)), n)
            rec["padded_batch"] = padded
            loop, window = EventDriven(substeps=S), Window.of(P, settle)

            def call():
                # simulate_batch: cache-sized blocks on a CPU above CPU_BLOCK_PER_DEVICE per
                # device, as the 0.1 simulate blocked by itself
                return jax.block_until_ready(simulate_batch(sc, loop, window,
                                                            saveat=SaveAt(trace=False)))

            steps_per_scenario = P
            sim_s = _sim_seconds(specs, P)
        rec["n_devices"] = ndev
    else:
        import peers

        inputs = peers.peer_inputs(batch)
        del batch
        if impl == "numba":
            import numba

            rec["numba_threads"] = numba.get_num_threads()

            def call():
                return peers.run_numba(inputs, P, settle, S, trace=False, form="speed", dtype=dtype)
        elif impl == "numpy":
            if dtype != "float64":
                raise ValueError("the numpy peer is float64 only")

            def call():
                return peers.run_numpy(inputs, P, settle, S, trace=False, form="speed")
        else:
            raise ValueError(f"unknown impl {impl!r}")
        steps_per_scenario = P
        sim_s = _sim_seconds(specs, P)
    rec["build_s"] = time.perf_counter() - t0
    rec["rss_after_setup_MiB"] = _rss_MiB()
    rec["loadavg_start"] = _loadavg()
    out, first, runs = _measure(call, cfg["repeats"], cfg["min_time_s"])
    rec["loadavg_end"] = _loadavg()
    steady = _median(runs)
    if impl in ("jax", "baseline"):
        summ = out.summary
        dev = np.asarray(summ.deviation_rad, np.float64)[:n]
        status = np.asarray(summ.status)[:n]
    else:
        dev, status = np.asarray(out["deviation_rad"], np.float64), np.asarray(out["status"])
    rec.update({
        "first_call_s": first, "steady_s": steady, "best_s": min(runs), "runs_s": runs,
        "n_runs": len(runs),
        "compile_s": max(first - steady, 0.0),
        "steps_per_scenario": steps_per_scenario, "steps_total": n * steps_per_scenario,
        "steps_per_s": n * steps_per_scenario / steady, "scenarios_per_s": n / steady,
        "simulated_s_per_s": sim_s / steady,
        "failed_scenarios": int(np.sum(status != 0)),
        "mean_deviation_rad": float(np.mean(dev)), "max_deviation_rad": float(np.max(dev)),
        "peak_rss_MiB": _rss_MiB(),
        "device_peak_MiB": _device_peak_MiB() if impl in ("jax", "baseline") else None,
    })
    return rec


def worker_scipy(cfg):
    """The scipy reference on the subsample: timing (median of repeats) and its traces."""
    _setup_worker()
    import numpy as np
    from bench_core import random_specs

    from edcjax.reference import simulate_reference

    P, S = cfg["n_pulses"], cfg["substeps"]
    specs = random_specs(cfg["ref_pool"], cfg["seed"], P, S)
    ids = [int(i) for i in cfg["ids"]]
    walls, refs = [], None
    for _ in range(max(1, cfg["repeats"])):
        t0 = time.perf_counter()
        refs = [simulate_reference(specs[i]) for i in ids]
        walls.append(time.perf_counter() - t0)
    wall = _median(walls)
    k = len(ids)
    ok = [r.status == 0 and len(r.position_error_rad) == P for r in refs]
    np.savez(cfg["traces_path"], ids=np.asarray(ids),
             position_error_rad=np.stack([np.resize(np.asarray(r.position_error_rad, float), P)
                                          for r in refs]),
             t_s=np.stack([np.resize(np.asarray(r.t_s, float), P) for r in refs]),
             deviation_rad=np.asarray([r.deviation_rad for r in refs]),
             status=np.asarray([r.status for r in refs]), ok=np.asarray(ok))
    return {"scenarios": k, "ids": ids, "n_pulses": P, "repeats": len(walls), "walls_s": walls,
            "wall_s": wall, "seconds_per_scenario": wall / k, "pulse_steps_per_s": k * P / wall,
            "scenarios_per_s": k / wall, "all_ok": bool(all(ok)),
            "n_rhs_evals_per_scenario": float(np.mean([r.n_rhs_evals for r in refs])),
            "peak_rss_MiB": _rss_MiB()}


def _compare(ref, pos, dev, status=None, t_s=None):
    import numpy as np

    ok = ref["ok"]
    pos = np.asarray(pos, np.float64)
    out = {"scenarios_compared": int(ok.sum()),
           "max_abs_position_error_rad": float(np.max(np.abs(pos[ok] - ref["position_error_rad"][ok]))),
           "max_abs_deviation_rad": float(np.max(np.abs(np.asarray(dev, np.float64)[ok]
                                                        - ref["deviation_rad"][ok])))}
    if t_s is not None:
        out["max_abs_pulse_time_s"] = float(np.max(np.abs(np.asarray(t_s, np.float64)[ok]
                                                          - ref["t_s"][ok])))
    if status is not None:
        out["status_equal"] = bool(np.all(np.asarray(status) == ref["status"]))
    out["meets_target"] = out["max_abs_position_error_rad"] <= ACCURACY_TARGET_RAD
    return out


def worker_accuracy(cfg):
    """One implementation on the subsample with traces, against the scipy traces."""
    _setup_worker()
    import jax.numpy as jnp
    import numpy as np
    from bench_core import batch_from_specs, random_specs

    P, S = cfg["n_pulses"], cfg["substeps"]
    settle = P // 6
    ref = dict(np.load(cfg["traces_path"]))
    ids = [int(i) for i in ref["ids"]]
    specs = random_specs(cfg["ref_pool"], cfg["seed"], P, S)
    sub = [specs[i] for i in ids]
    batch = batch_from_specs(sub)
    impl = cfg["impl"]
    out = {}
    if impl == "jax":
        from edcjax import EventDriven, SaveAt, Window, simulate

        def run(dtype, s):
            res = simulate(batch.astype(jnp.dtype(dtype)), EventDriven(substeps=s),
                           Window.of(P, settle), saveat=SaveAt(trace=True))
            return _compare(ref, res.trace.position_error_rad, res.summary.deviation_rad,
                            res.summary.status, res.trace.t_s)

        for dtype in cfg["dtypes"]:
            out[f"jax_{dtype}"] = {**run(dtype, S), "substeps": S}
        out["jax_float64_substeps"] = {
            str(s): ({k: v for k, v in out["jax_float64"].items() if k != "substeps"}
                     if s == S and "jax_float64" in out else run("float64", s))
            for s in cfg["sweep_substeps"]}
    elif impl in ("numpy", "numba"):
        import peers

        inputs = peers.peer_inputs(batch)
        for dtype in cfg["dtypes"]:
            if impl == "numpy":
                r = peers.run_numpy(inputs, P, settle, S, trace=True, form="speed")
            else:
                r = peers.run_numba(inputs, P, settle, S, trace=True, form="speed", dtype=dtype)
            out[f"{impl}_{dtype}"] = {**_compare(ref, r["position_error_rad"], r["deviation_rad"],
                                                 r["status"]), "substeps": S}
    elif impl == "baseline":
        from edcjax import SaveAt, Window, simulate
        from edcjax.reference_timedriven import simulate_timedriven_reference

        n_s, settle_s = _baseline_window(P)
        k = int(cfg["baseline_ref_sample"])
        bspecs = [_baseline_spec(s, n_s, settle_s) for s in sub[:k]]
        t0 = time.perf_counter()
        brefs = [simulate_timedriven_reference(s) for s in bspecs]
        wall = time.perf_counter() - t0
        bref = {"ok": np.asarray([r.status == 0 and len(r.position_error_rad) == n_s for r in brefs]),
                "position_error_rad": np.stack([np.resize(np.asarray(r.position_error_rad, float), n_s)
                                                for r in brefs]),
                "deviation_rad": np.asarray([r.deviation_rad for r in brefs]),
                "status": np.asarray([r.status for r in brefs])}
        out["baseline_reference"] = {"ok": True, "scenarios": k, "n_samples": n_s, "wall_s": wall,
                                     "seconds_per_scenario": wall / k,
                                     "sample_steps_per_s": k * n_s / wall}
        bsc = _baseline_batch(batch_from_specs(sub[:k]))
        for dtype in cfg["dtypes"]:
            res = simulate(bsc.astype(jnp.dtype(dtype)), _baseline_loop(), Window.of(n_s, settle_s),
                           saveat=SaveAt(trace=True))
            out[f"baseline_{dtype}"] = {**_compare(bref, res.trace.position_error_rad,
                                                   res.summary.deviation_rad, res.summary.status),
                                        "substeps": BASELINE_SUBSTEPS,
                                        "reference": "edcjax.reference_timedriven"}
    else:
        raise ValueError(f"unknown impl {impl!r}")
    out["peak_rss_MiB"] = _rss_MiB()
    return out


def worker_grad(cfg):
    """jax.grad of a smooth loss wrt (kp, kd) against the forward pass of the same function."""
    jax = _setup_worker()
    import jax.numpy as jnp
    import numpy as np
    from bench_core import batch_from_specs, random_specs

    from edcjax import EventDriven, SaveAt, Window, simulate
    from edcjax.controllers import hc2
    from edcjax.tuning import soft_peak, with_controller

    n, P, S = int(cfg["n"]), int(cfg["n_pulses"]), int(cfg["substeps"])
    settle = P // 6
    p_norm = 8.0
    batch = batch_from_specs(random_specs(n, cfg["seed"], P, S))
    base = hc2()
    loop, window = EventDriven(substeps=S), Window.of(P, settle)

    def loss(theta, adjoint="discrete"):
        ctrl = base.__class__(kp=theta[0], kd=theta[1], gain_exponent=base.gain_exponent,
                              kd_exponent=base.kd_exponent)
        sc, _ = _sharded_in_trace(with_controller(batch, ctrl), n)
        res = simulate(sc, loop, window, saveat=SaveAt(trace=True), adjoint=adjoint)
        e = res.trace.position_error_rad[:n, settle:]
        return jnp.mean(soft_peak(e - jnp.mean(e, axis=1, keepdims=True), p=p_norm))

    def loss_checkpoint(theta):
        return loss(theta, "checkpoint")

    theta = jnp.asarray([float(base.kp), float(base.kd)], jnp.float64)
    fwd = jax.jit(loss)
    # The headline: jax.grad with the hand-written adjoint (what edcjax.tuning uses); JAX's
    # own reverse mode through the rematerialised scan is measured beside it.
    grd = jax.jit(jax.grad(loss))
    grd_ck = jax.jit(jax.grad(loss_checkpoint))
    rss0 = _rss_MiB()
    load0 = _loadavg()
    passes = {"forward": lambda: jax.block_until_ready(fwd(theta)),
              "grad": lambda: jax.block_until_ready(grd(theta)),
              "checkpoint": lambda: jax.block_until_ready(grd_ck(theta))}
    if cfg.get("jacfwd"):
        # Forward mode, for comparison: two parameters, so two tangents instead of a reverse
        # sweep over the stored scan (not the target's number; needs adjoint="checkpoint").
        jf = jax.jit(jax.jacfwd(loss_checkpoint))
        passes["jacfwd"] = lambda: jax.block_until_ready(jf(theta))
    # Interleaved rounds: every ratio below is between calls of the same rounds.
    timed = _measure_interleaved(passes, cfg["repeats"], cfg["min_time_s"])
    v, f_first, f_runs = timed["forward"]
    g, g_first, g_runs = timed["grad"]
    g = np.asarray(g, np.float64)
    gc, gc_first, gc_runs = timed["checkpoint"]
    gc = np.asarray(gc, np.float64)
    extra = {"checkpoint_grad_first_call_s": gc_first, "checkpoint_grad_steady_s": _median(gc_runs),
             "checkpoint_grad_runs_s": gc_runs,
             "checkpoint_grad_over_forward": _median(gc_runs) / _median(f_runs),
             "checkpoint_vs_discrete_rel_diff": float(np.max(np.abs(gc - g))
                                                      / max(np.max(np.abs(g)), 1e-300))}
    if cfg.get("jacfwd"):
        gf, jf_first, jf_runs = timed["jacfwd"]
        gf = np.asarray(gf, np.float64)
        extra |= {"jacfwd_first_call_s": jf_first, "jacfwd_steady_s": _median(jf_runs),
                 "jacfwd_runs_s": jf_runs,
                 "jacfwd_over_forward": _median(jf_runs) / _median(f_runs),
                 "jacfwd_vs_grad_rel_diff": float(np.max(np.abs(gf - g))
                                                  / max(np.max(np.abs(g)), 1e-300))}
    fd = []
    for i in range(2):
        h = 1e-4 * float(theta[i])
        e = jnp.zeros(2).at[i].set(h)
        fd.append((float(fwd(theta + e)) - float(fwd(theta - e))) / (2 * h))
    fd = np.asarray(fd)
    f_st, g_st = _median(f_runs), _median(g_runs)
    return {"loss": (f"L(kp, kd) = mean over scenarios of the p-norm (p = {p_norm:g}) of the window "
                     "position error minus its mean (edcjax.tuning.soft_peak), "
                     "simulate(EventDriven, saveat=SaveAt(trace=True)) "
                     "on edcjax.tuning.with_controller(batch, H_c2(kp, kd))"),
            "n": n, "n_pulses": P, "substeps": S, "dtype": "float64", "value": float(v),
            "grad": [float(x) for x in g], "grad_finite": bool(np.all(np.isfinite(g))),
            "fd_grad": [float(x) for x in fd],
            "fd_rel_error": float(np.max(np.abs(g - fd)) / max(np.max(np.abs(fd)), 1e-300)),
            "forward_first_call_s": f_first, "forward_steady_s": f_st, "forward_runs_s": f_runs,
            "grad_first_call_s": g_first, "grad_steady_s": g_st, "grad_runs_s": g_runs,
            "grad_over_forward": g_st / f_st, **extra, "rss_after_setup_MiB": rss0,
            "peak_rss_MiB": _rss_MiB(), "device_peak_MiB": _device_peak_MiB(),
            "loadavg_start": load0, "loadavg_end": _loadavg()}


def worker_compile(cfg):
    """Compile time at one sub-step count S: ``jax.jit(f).lower(args).compile()`` for the EDC
    loop (``simulate`` with ``EventDriven``, summaries only), ``jax.grad`` of the tuning loss
    through it (``adjoint="discrete"``, with the trace) and the time-driven loop (``TimeDriven``,
    S sub-steps per sample), each after ``jax.clear_caches()``; wall and CPU seconds of the
    trace + lowering and of XLA's compilation. Nothing is run."""
    jax = _setup_worker()
    import jax.numpy as jnp
    from bench_core import batch_from_specs, random_specs

    from edcjax import EventDriven, SaveAt, Window, simulate
    from edcjax.adjoint import SUBSTEP_UNROLL
    from edcjax.controllers import hc2
    from edcjax.sharding import shard_batch
    from edcjax.tuning import soft_peak, with_controller

    S, n, P = int(cfg["substeps"]), int(cfg["n"]), int(cfg["n_pulses"])
    settle = P // 6
    batch, _ = shard_batch(batch_from_specs(random_specs(n, cfg["seed"], P, S)), n)
    base = hc2()

    loop, window = EventDriven(substeps=S), Window.of(P, settle)

    def edc(b):
        return simulate(b, loop, window, saveat=SaveAt(trace=False)).summary

    def loss(theta, b):
        ctrl = base.__class__(kp=theta[0], kd=theta[1], gain_exponent=base.gain_exponent,
                              kd_exponent=base.kd_exponent)
        sc, _ = _sharded_in_trace(with_controller(b, ctrl), n)
        res = simulate(sc, loop, window, saveat=SaveAt(trace=True), adjoint="discrete")
        e = res.trace.position_error_rad[:n, settle:]
        return jnp.mean(soft_peak(e - jnp.mean(e, axis=1, keepdims=True), p=8.0))

    n_s, settle_s = _baseline_window(P)
    bl, _ = shard_batch(_baseline_batch(batch_from_specs(random_specs(n, cfg["seed"], P, S))), n)

    def baseline(sc):
        return simulate(sc, _baseline_loop(S), Window.of(n_s, settle_s),
                        saveat=SaveAt(trace=False)).summary

    theta = jnp.asarray([float(base.kp), float(base.kd)], jnp.float64)
    programs = {"edc": (edc, (batch,)), "edc_grad": (jax.grad(loss), (theta, batch)),
                "baseline": (baseline, (bl,))}
    jax.jit(lambda x: x + 1.0).lower(1.0).compile()  # the backend is up before timing
    out = {"substeps": S, "n": n, "n_pulses": P, "substep_unroll": SUBSTEP_UNROLL,
           "form": "unrolled" if S <= SUBSTEP_UNROLL else "looped", "programs": {},
           "loadavg_start": _loadavg()}
    for name in cfg.get("compile_programs", COMPILE_PROGRAMS):
        fn, args = programs[name]
        jax.clear_caches()
        t0, c0 = time.perf_counter(), time.process_time()
        lowered = jax.jit(fn).lower(*args)
        t1 = time.perf_counter()
        lowered.compile()
        t2, c2 = time.perf_counter(), time.process_time()
        out["programs"][name] = {"trace_lower_s": t1 - t0, "xla_compile_s": t2 - t1,
                                 "total_s": t2 - t0, "cpu_s": c2 - c0}
    out["loadavg_end"] = _loadavg()
    out["peak_rss_MiB"] = _rss_MiB()
    return out


WORKERS = {"facts": worker_facts, "edc": worker_timing, "baseline": worker_timing,
           "scipy": worker_scipy, "accuracy": worker_accuracy, "grad": worker_grad,
           "compile": worker_compile}


def run_worker(cfg: dict) -> int:
    t0 = time.perf_counter()
    try:
        out = WORKERS[cfg["task"]](cfg)
        out["ok"] = True
    except Exception as exc:  # reported, not raised: the suite goes on
        import traceback

        out = {"ok": False, "error": f"{type(exc).__name__}: {exc}",
               "traceback": traceback.format_exc()[-4000:]}
    out["worker_wall_s"] = time.perf_counter() - t0
    sys.stdout.flush()
    print("\n" + json.dumps(out, default=float), flush=True)
    return 0


# =============================================================================================
# orchestrator
# =============================================================================================
def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_total_GiB():
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 1024.0 ** 2
    except OSError:
        pass
    return None


def _spawn(cfg: dict, env: dict, timeout: float) -> dict:
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(cfg)],
                           env=env, capture_output=True, text=True, timeout=timeout, cwd=str(ROOT),
                           check=False)
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": f"timed out after {timeout:.0f} s",
                "process_wall_s": time.perf_counter() - t0}
    rec = None
    for line in reversed(p.stdout.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                rec = json.loads(line)
                break
            except json.JSONDecodeError:
                continue
    if rec is None:
        rec = {"ok": False, "error": f"worker exited with {p.returncode} and no JSON line: "
                                     f"{p.stderr.strip()[-1500:]}"}
    rec["process_wall_s"] = time.perf_counter() - t0
    rec["returncode"] = p.returncode
    return rec


def _label(cfg):
    keys = ("task", "impl", "dtype", "n", "n_pulses", "substeps")
    return " ".join(f"{k}={cfg[k]}" for k in keys if k in cfg)


def build_plan(mc: dict, impls: set, have_numba: bool, accelerator: bool, seed: int) -> list[dict]:
    """The timing configurations (one child process each), in run order."""
    P, S = mc["n_pulses"], mc["substeps"]
    common = {"seed": seed, "repeats": mc["repeats"], "min_time_s": mc["min_time_s"]}
    plan = []

    def add(task, impl, dtype, n, pulses=P, substeps=S):
        cfg = {"task": task, "impl": impl, "dtype": dtype, "n": int(n), "n_pulses": int(pulses),
               "substeps": int(substeps), **common}
        if not any(all(c.get(k) == cfg[k] for k in ("task", "impl", "dtype", "n", "n_pulses",
                                                    "substeps")) for c in plan):
            plan.append(cfg)

    if "jax" in impls:
        for n in sorted(set(mc["n_list"]) | set(mc["jax_extra_n"])):
            for dt in DTYPES if n in mc["n_list"] else ("float64",):
                add("edc", "jax", dt, n)
    if "numba" in impls and have_numba:
        for n in mc.get("numba_n", mc["n_list"]):
            for dt in mc["numba_dtypes"]:
                add("edc", "numba", dt, n)
    if "numpy" in impls:
        for n in mc["numpy_n"]:
            add("edc", "numpy", "float64", n)
    if "baseline" in impls:
        for n in mc["baseline_n_accelerator" if accelerator else "baseline_n"]:
            for dt in mc["baseline_dtypes"]:
                add("baseline", "baseline", dt, n)
    if "jax" in impls:
        for s_ in mc["sweep_substeps"]:
            add("edc", "jax", "float64", mc["sweep_n"], substeps=s_)
        for p_ in mc["pulses_list"]:
            add("edc", "jax", "float64", mc["pulses_n"], pulses=p_)
    return plan


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="N = 1, 100, 1,000 (a few minutes)")
    g.add_argument("--smoke", action="store_true", help="tiny sizes (the tests)")
    ap.add_argument("--out", default="results/bench", help="output directory")
    ap.add_argument("--n-max", type=int, default=None, help="drop every N above this")
    ap.add_argument("--repeats", type=int, default=None, help="steady runs per configuration (≥ 3)")
    ap.add_argument("--impls", default=",".join(IMPLS),
                    help=f"comma-separated subset of {','.join(IMPLS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1,
                    help="workers at a time (> 1 spoils the timings; for smoke runs)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per worker")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    if args.worker is not None:
        return run_worker(json.loads(args.worker))
    t_start = time.perf_counter()
    mode = "smoke" if args.smoke else "quick" if args.quick else "default"
    mc = json.loads(json.dumps(MODES[mode]))
    if args.repeats is not None:
        if args.repeats < 1:
            raise SystemExit("--repeats must be >= 1")
        mc["repeats"] = args.repeats
    if args.n_max is not None:
        for key in ("n_list", "jax_extra_n", "numpy_n", "baseline_n", "baseline_n_accelerator",
                    "numba_n"):
            if key in mc:
                mc[key] = [n for n in mc[key] if n <= args.n_max]
        for key in ("sweep_n", "pulses_n", "grad_n", "ref_pool"):
            mc[key] = min(mc[key], args.n_max)
        mc["ref_sample"] = min(mc["ref_sample"], mc["ref_pool"])
    impls = {x.strip() for x in args.impls.split(",") if x.strip()}
    unknown = impls - set(IMPLS)
    if unknown:
        raise SystemExit(f"--impls: unknown {sorted(unknown)}; choose from {IMPLS}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    xla_set = "XLA_FLAGS" not in env
    if xla_set:
        from bench_core import default_xla_flags

        env["XLA_FLAGS"] = default_xla_flags()
    env["PYTHONUNBUFFERED"] = "1"
    P, S, seed = mc["n_pulses"], mc["substeps"], args.seed
    notes, notes_by_key = [], {}

    def log(msg):
        print(f"[{time.perf_counter() - t_start:7.1f} s] {msg}", flush=True)

    log(f"mode {mode}; out {out}; XLA_FLAGS={env['XLA_FLAGS']!r}"
        f"{' (set by the suite)' if xla_set else ''}")
    facts = _spawn({"task": "facts"}, env, args.timeout)
    if not facts.get("ok"):
        raise SystemExit(f"the facts worker failed: {facts.get('error')}\n{facts.get('traceback', '')}")
    accelerator = facts["default_backend"] != "cpu"
    have_numba = facts.get("numba") is not None
    if "numba" in impls and not have_numba:
        msg = (f"numba is not importable ({facts.get('numba_error')}): the numba peer is skipped "
               "(pip install -e '.[bench]')")
        notes.append(msg)
        notes_by_key["numba"] = msg
    log(f"{facts['default_backend']} ({facts['device_kind']}, {facts['n_devices']} device(s)); "
        f"numba {facts.get('numba')}")

    # ---- scipy reference on the subsample (its traces are the accuracy oracle) --------------
    pool = mc["ref_pool"]
    k = mc["ref_sample"]
    ids = sorted({round(i * (pool - 1) / max(k - 1, 1)) for i in range(k)})
    traces = out / "scipy_reference_traces.npz"
    scipy_rec = None
    accuracy = {}
    acc_cfgs = []
    if "scipy" in impls:
        cfg = {"task": "scipy", "seed": seed, "n_pulses": P, "substeps": S, "ref_pool": pool,
               "ids": ids, "repeats": mc["ref_repeats"], "traces_path": str(traces)}
        log(f"scipy reference on {len(ids)} scenarios")
        scipy_rec = _spawn(cfg, env, args.timeout)
        log(f"  -> {scipy_rec.get('seconds_per_scenario', float('nan')):.3g} s per scenario"
            if scipy_rec.get("ok") else f"  -> FAILED {scipy_rec.get('error')}")
        if scipy_rec.get("ok"):
            acc = {"task": "accuracy", "seed": seed, "n_pulses": P, "substeps": S, "ref_pool": pool,
                   "traces_path": str(traces)}
            if "jax" in impls:
                acc_cfgs.append({**acc, "impl": "jax", "dtypes": list(DTYPES),
                                 "sweep_substeps": mc["sweep_substeps"]})
            if "numpy" in impls:
                acc_cfgs.append({**acc, "impl": "numpy", "dtypes": ["float64"]})
            if "numba" in impls and have_numba:
                acc_cfgs.append({**acc, "impl": "numba", "dtypes": mc["numba_dtypes"]})
        else:
            notes.append("the scipy reference failed: no ratios vs scipy and no accuracy")
    else:
        notes.append("scipy not in --impls: no ratios vs scipy and no accuracy")
    if "baseline" in impls:
        acc_cfgs.append({"task": "accuracy", "impl": "baseline", "seed": seed, "n_pulses": P,
                         "substeps": S, "ref_pool": pool, "traces_path": str(traces),
                         "dtypes": mc["baseline_dtypes"],
                         "baseline_ref_sample": min(mc["baseline_ref_sample"], len(ids))})
        if not traces.exists() and "scipy" not in impls:
            acc_cfgs.pop()  # the baseline accuracy reads the subsample ids from the traces

    plan = acc_cfgs + build_plan(mc, impls, have_numba, accelerator, seed)
    if "jax" in impls:
        plan.append({"task": "grad", "seed": seed, "n": mc["grad_n"], "n_pulses": P,
                     "substeps": mc.get("grad_substeps") or S, "repeats": mc["repeats"],
                     "jacfwd": mode != "smoke",
                     "min_time_s": mc["min_time_s"]})
    if "jax" in impls:
        for s_ in mc.get("compile_substeps", []):
            plan.append({"task": "compile", "seed": seed, "n": COMPILE_N, "n_pulses": P,
                         "substeps": int(s_), "compile_programs": mc["compile_programs"]})
    if args.jobs > 1:  # the long ones first, so that they do not run alone at the end
        plan.sort(key=lambda c: (c["task"] != "grad", c.get("impl") != "numba"))
    if "baseline" in impls and not accelerator and mode == "default":
        notes.append("the time-driven baseline runs at N ≤ 10,000 on a CPU (one 100,000-scenario "
                     "call takes minutes on 2 cores); on an accelerator it also runs at 100,000")

    def one(i_cfg):
        i, cfg = i_cfg
        rec = _spawn(cfg, env, args.timeout)
        rec.update({k_: v for k_, v in cfg.items() if k_ not in ("traces_path",)})
        rec["label"] = _label(cfg)
        if rec.get("ok") and rec["task"] == "compile":
            log(f"[{i + 1}/{len(plan)}] {rec['label']}: compile "
                + ", ".join(f"{k} {v['total_s']:.2f} s" for k, v in rec["programs"].items())
                + f" ({rec.get('process_wall_s', 0):.1f} s)")
            return rec
        status = (f"{rec.get('steady_s', float('nan')):.4g} s steady, "
                  f"{rec.get('steps_per_s', float('nan')):.3g} steps/s, "
                  f"{rec.get('peak_rss_MiB', float('nan')):.0f} MiB"
                  if rec.get("ok") and "steady_s" in rec else
                  ("ok" if rec.get("ok") else f"FAILED {rec.get('error')}"))
        log(f"[{i + 1}/{len(plan)}] {rec['label']}: {status} ({rec.get('process_wall_s', 0):.1f} s)")
        return rec

    if args.jobs > 1:
        with ThreadPoolExecutor(args.jobs) as ex:
            recs = list(ex.map(one, enumerate(plan)))
    else:
        recs = [one(x) for x in enumerate(plan)]

    runs, grad, compiles = [], None, []
    for rec in recs:
        if rec["task"] == "compile":
            compiles.append(rec)
        elif rec["task"] == "accuracy":
            if rec.get("ok"):
                for key, v in rec.items():
                    if isinstance(v, dict):
                        accuracy[key] = v
            else:
                notes.append(f"accuracy worker {rec['impl']} failed: {rec.get('error')}")
                runs.append(rec)
        elif rec["task"] == "grad":
            grad = rec
        else:
            runs.append(rec)

    results = {
        "schema_version": SCHEMA_VERSION,
        "suite": {
            "mode": mode, "argv": sys.argv[1:] if argv is None else list(argv), "seed": seed,
            "scenario_set": ("bench_core.random_specs: H_c2 (kp 1, kd 12) at ω_r ~ U(200, 500) rad/s, "
                             "1 PPR, load ~ U(0, 2e-3) N·m, sine 8.0e-3 rad⁻¹ of U(0, 1e-3) N·m, "
                             "sheets at 80 pages/min of U(0, 3e-3) N·m with 6.3 rad quintic edges, "
                             "inertia 1.83e-4 kg·m² ± 20 %"),
            "n_pulses": P, "settle_pulses": P // 6, "substeps": S, "repeats": mc["repeats"],
            "min_time_s": mc["min_time_s"], "jobs": args.jobs, "timings_valid": args.jobs == 1,
            "n_list": mc["n_list"], "jax_extra_n": mc["jax_extra_n"], "numpy_n": mc["numpy_n"],
            "baseline_n": mc["baseline_n_accelerator" if accelerator else "baseline_n"],
            "sweep_substeps": mc["sweep_substeps"], "sweep_n": mc["sweep_n"],
            "pulses_list": mc["pulses_list"], "pulses_n": mc["pulses_n"], "grad_n": mc["grad_n"],
            "ref_ids": ids, "impls": sorted(impls),
            "baseline": {
                "description": (f"ObserverPD (default design on the nominal motor), {BASELINE_PPR} PPR, "
                                f"T_s = {BASELINE_SAMPLE_PERIOD_S * 1e3:g} ms, {BASELINE_SUBSTEPS} RK4 "
                                f"sub-steps per sample, {_baseline_window(P)[0]} samples "
                                f"({P} pulses' time at {CENTRE_SPEED_RAD_S:g} rad/s)"),
                "ppr": BASELINE_PPR, "sample_period_s": BASELINE_SAMPLE_PERIOD_S,
                "substeps": BASELINE_SUBSTEPS, "n_samples": _baseline_window(P)[0],
                "settle_samples": _baseline_window(P)[1], "step_unit": "sample"},
        },
        "machine": {
            "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
            "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "mem_total_GiB": _mem_total_GiB(), "python": platform.python_version(),
            "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "xla_flags": env.get("XLA_FLAGS"), "xla_flags_set_by_suite": xla_set,
            **{k_: v for k_, v in facts.items() if k_ not in ("ok", "worker_wall_s", "process_wall_s",
                                                             "returncode", "xla_flags")},
        },
        "scipy": scipy_rec,
        "runs": runs,
        "accuracy": accuracy,
        "grad": grad,
        "notes": notes,
        "notes_by_key": notes_by_key,
    }
    if "jax" in impls and mc.get("compile_substeps"):
        results["compile_vs_substeps"] = compiles
        results["suite"]["compile_substeps"] = mc["compile_substeps"]
    results["derived"] = derived_tables(results)
    results["headline"] = headline_numbers(results)
    results["targets"] = evaluate_targets(results["headline"])
    results["suite"]["wall_s"] = time.perf_counter() - t_start
    png = out / "scaling.png"
    results["files"] = {"json": "bench.json", "markdown": "bench.md",
                        "plot": png.name if plot_scaling(results, png) else None,
                        "scipy_traces": traces.name if traces.exists() else None}
    results["suite"]["wall_s"] = time.perf_counter() - t_start
    (out / "bench.md").write_text(render_markdown(results))
    with open(out / "bench.json", "w") as fh:
        json.dump(results, fh, indent=2, default=float)
    log(f"wrote {out / 'bench.json'}, {out / 'bench.md'}, {png}")
    for t in results["targets"]:
        v = "—" if t["value"] is None else f"{t['value']:.3g}"
        log(f"target {t['id']}: {v} {t['unit']} ({t['comparison']} {t['threshold']:g}): "
            f"{ {True: 'met', False: 'not met', None: 'not measured'}[t['met']]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
