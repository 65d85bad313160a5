"""The timing config of issue 20 (docs/timing.md §9): ``[controller.timing]``,
``[baseline.timing]``, the shared ``[processor]`` with ``[[processor.tasks]]``, the encoder's
clock / wrap / fault keys (and the same in ``[baseline]``).

1. Every error docs/timing.md §9 lists is a one-line exit 2 through the real CLI, answered without
   importing JAX (the runner of tests/test_config_errors.py: an import hook refuses JAX), and
   a good timing config of each kind gets past validation (it reaches the hook).
2. A config round trip: config → validated spec → :func:`edcjax.builder.scenario_from_spec`
   → the Scenario's timing fields (UpdateTiming, ExecutionTime, Interference, PulseFaults,
   clock drift, timer wrap), the fixed delay traced in the speed, "cpuload" equal to the
   data model's own helper.
3. Monte Carlo: a space drawing ``controller.timing.execution_spread_s`` builds scenarios whose
   timing differs per scenario and is bit-reproducible with the seed; adding a timing random
   variable leaves every other draw unchanged.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_config_errors import RUNNER

from edcjax.builder import scenario_from_spec
from edcjax.config import ConfigError, validate_baseline, validate_scenario_spec, validate_simulation

jax.config.update("jax_enable_x64", True)

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"

TASK = "{period_s=1e-3, execution_time_s=1e-4, priority=0}"
TIMED = "controller.timing.execution_time_s=1e-5"  # the tasks are read with a timed update only

# (case id, base config in experiments/, --set overrides, text the one-line error must contain)
ERROR_CASES = [
    # --- negative times
    ("negative execution time", "edc_388.toml", ["controller.timing.execution_time_s=-1e-5"],
     "controller.timing.execution_time_s: must be >= 0, got -1e-05"),
    ("negative spread", "edc_388.toml", ["controller.timing.execution_spread_s=-1e-6"],
     "controller.timing.execution_spread_s: must be >= 0"),
    ("negative fixed delay", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_s=-1e-3"],
     "controller.timing.fixed_delay_s: must be >= 0"),
    ("negative fixed fraction", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_fraction=-0.5"],
     "controller.timing.fixed_delay_fraction: must be >= 0"),
    ("negative sequence value", "edc_388.toml",
     ['controller.timing.execution_distribution="sequence"', "controller.timing.execution_values_s=[1e-5, -1e-5]"],
     "controller.timing.execution_values_s: execution times must be >= 0"),
    ("negative task execution time", "edc_388.toml",
     [TIMED, "processor.tasks=[{period_s=1e-3, execution_time_s=-1e-4, priority=0}]"],
     "processor.tasks[0].execution_time_s: must be >= 0"),
    ("zero task period", "edc_388.toml", [TIMED, "processor.tasks=[{period_s=0.0, execution_time_s=1e-4, priority=0}]"],
     "processor.tasks[0].period_s: must be > 0"),
    ("negative task offset", "edc_388.toml",
     [TIMED, "processor.tasks=[{period_s=1e-3, execution_time_s=1e-4, priority=0, offset_s=-1e-4}]"],
     "processor.tasks[0].offset_s: must be >= 0"),
    ("baseline negative execution time", "paper_comparison.toml", ["baseline.timing.execution_time_s=-1.0"],
     "baseline.timing.execution_time_s: must be >= 0"),
    # --- execution_time_s a string other than "cpuload"
    ("execution time a word", "edc_388.toml", ['controller.timing.execution_time_s="fast"'],
     'controller.timing.execution_time_s: must be a number [s] >= 0 or "cpuload", got \'fast\''),
    ("baseline execution time a word", "paper_comparison.toml", ['baseline.timing.execution_time_s="CPULOAD"'],
     'baseline.timing.execution_time_s: must be a number [s] >= 0 or "cpuload"'),
    # --- utilisation > 1 (the ISR at its mean, at the highest reference speed)
    ("tasks over-utilised", "edc_388.toml",
     ["processor.tasks=[{period_s=1e-3, execution_time_s=9.99e-4, priority=0}]",
      "controller.timing.execution_time_s=1e-4"],
     "processor.tasks: the task-set utilisation is 1.005 > 1"),
    ("interrupt alone over-utilised", "edc_388.toml",
     ["controller.timing.execution_time_s=0.01", "controller.timing.execution_spread_s=0.013"],
     # the base alone fits (0.01 s every 0.0162 s): the spread pushed it over 1, so it is named
     "controller.timing.execution_spread_s: the task-set utilisation is 1.019 > 1"),
    ("the base alone over-utilised", "edc_388.toml",
     ["controller.timing.execution_time_s=0.017", "controller.timing.execution_spread_s=1e-3"],
     "controller.timing.execution_time_s: the task-set utilisation is 1.081 > 1: tasks 0 + the controller's "
     "interrupt 0.0175 s (mean: execution_time_s 0.017 s plus the share of execution_spread_s 0.001 s, uniform)"),
    ("baseline over-utilised", "paper_comparison.toml",
     ["processor.tasks=[{period_s=1e-3, execution_time_s=5e-4, priority=0}]",
      "baseline.timing.execution_time_s=2.1e-3"],
     "the task-set utilisation is 1.025 > 1"),
    ("utilisation at the top of a speed grid", "robustness_smoke.toml",
     ["controller.timing.execution_time_s=1.3e-2", 'controller.timing.execution_distribution="constant"'],
     "controller.timing.execution_time_s: the task-set utilisation is 1.035 > 1"),
    ("utilisation pushed over by a drawn spread", "robustness_smoke.toml",
     ["controller.timing.execution_time_s=1e-2",
      'controller.timing.execution_spread_s={distribution="uniform", min=0.0, max=6e-3}'],
     # the base alone fits at 500 rad/s (0.01 s every 0.0126 s): the drawn spread is named
     "controller.timing.execution_spread_s: the task-set utilisation is 1.035 > 1"),
    ("utilisation at the worst corner", "worstcase.toml",
     ["controller.timing.execution_time_s=1e-2",
      'controller.timing.execution_spread_s={distribution="uniform", min=0.0, max=6e-3}'],
     "at the top of their distributions, together"),
    # --- a fixed delay beyond the update period without allow_beyond_period
    ("fixed delay beyond the pulse period", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_s=0.02"],
     "controller.timing.fixed_delay_s: 0.02 s is beyond the update period 2π/(ppr·speed) = 0.0161938 s"),
    ("fixed fraction beyond the pulse period", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_fraction=1.5"],
     "controller.timing.fixed_delay_fraction: 1.5 × the update period"),
    ("baseline fixed delay beyond T_s", "paper_comparison.toml",
     ['baseline.timing.policy="fixed"', "baseline.timing.fixed_delay_s=5e-3"],
     "baseline.timing.fixed_delay_s: 0.005 s is beyond the update period sample_period_s = 0.004 s"),
    # --- policy "fixed" without a fixed delay (and a fixed delay without "fixed")
    ("fixed without delay", "edc_388.toml", ['controller.timing.policy="fixed"'],
     'controller.timing.policy: "fixed" needs a fixed delay'),
    ("baseline fixed without delay", "paper_comparison.toml", ['baseline.timing.policy="fixed"'],
     'baseline.timing.policy: "fixed" needs a fixed delay'),
    ("fixed delay with asap", "edc_388.toml", ["controller.timing.fixed_delay_s=1e-3"],
     'controller.timing.fixed_delay_s: is used by policy = "fixed" only'),
    ("both fixed delays", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_s=1e-3",
      "controller.timing.fixed_delay_fraction=0.5"],
     "controller.timing.fixed_delay_fraction: give either fixed_delay_s or fixed_delay_fraction"),
    # --- controller.timing together with delay_s / delay_fraction
    ("timing with delay_s", "edc_388.toml", ["controller.timing.execution_time_s=1e-5", "controller.delay_s=1e-4"],
     "controller.delay_s: give either controller.delay_s or [controller.timing], not both"),
    ("timing with delay_fraction", "edc_388.toml",
     ["controller.timing.execution_time_s=1e-5", "controller.delay_fraction=0.1"],
     "controller.delay_fraction: give either controller.delay_fraction or [controller.timing]"),
    ("baseline timing with delay_s", "paper_comparison.toml",
     ["baseline.timing.execution_time_s=1e-5", "baseline.delay_s=1e-4"],
     "baseline.delay_s: give either baseline.delay_s or [baseline.timing]"),
    # --- duplicate priorities
    ("tasks share a priority", "edc_388.toml",
     [TIMED, f"processor.tasks=[{TASK}, {{period_s=2e-3, execution_time_s=1e-4, priority=0}}]"],
     "processor.tasks[1].priority: 0 is also the priority of task 'task0'"),
    ("interrupt shares a task's priority", "edc_388.toml",
     [f"processor.tasks=[{TASK}]", "controller.timing.priority=0"],
     "controller.timing.priority: 0 is also the priority of processor.tasks[0]"),
    ("baseline interrupt shares a task's priority", "paper_comparison.toml",
     [f"processor.tasks=[{TASK}]", "baseline.timing.priority=0"],
     "baseline.timing.priority: 0 is also the priority of processor.tasks[0]"),
    # --- the plausibility window
    ("window lo above hi", "edc_388.toml", ["encoder.pulse_check_window=[1.5, 0.5]"],
     "encoder.pulse_check_window: lo must be < hi, got [1.5, 0.5]"),
    ("window lo equal to hi", "paper_comparison.toml", ["baseline.pulse_check_window=[0.5, 0.5]"],
     "baseline.pulse_check_window: lo must be < hi"),
    ("window lo zero", "edc_388.toml", ["encoder.pulse_check_window=[0.0, 1.5]"],
     "encoder.pulse_check_window: lo must be > 0, got 0.0"),
    ("window lo negative", "paper_comparison.toml", ["baseline.pulse_check_window=[-0.5, 1.5]"],
     "baseline.pulse_check_window: lo must be > 0"),
    ("window of three", "edc_388.toml", ["encoder.pulse_check_window=[0.5, 1.0, 1.5]"],
     "encoder.pulse_check_window: must be [lo, hi]"),
    # --- the other keys' own checks
    ("timer bits without a resolution", "edc_388.toml", ["encoder.timer_bits=16"],
     "encoder.timer_bits: needs timer_resolution_s > 0"),
    ("timer wraps within a pulse", "edc_388.toml", ["encoder.timer_resolution_s=1e-6", "encoder.timer_bits=12"],
     "encoder.timer_bits: the timer wraps at 2^12 · timer_resolution_s = 0.004096 s, not beyond the pulse interval"),
    ("baseline timer wraps within a pulse", "paper_comparison.toml",
     ["baseline.timer_resolution_s=1e-6", "baseline.timer_bits=10"], "baseline.timer_bits: the timer wraps"),
    ("drift beyond 1 %", "edc_388.toml", ["encoder.clock_drift_ppm=2e4"],
     "encoder.clock_drift_ppm: must be <= 10000"),
    ("missed pulse 0", "edc_388.toml", ["encoder.missed_pulses=[0, 3]"],
     "encoder.missed_pulses: pulse numbers must be >= 1"),
    ("missed probability 1", "edc_388.toml", ["encoder.missed_pulse_probability=1.0"],
     "encoder.missed_pulse_probability: must be < 1"),
    ("position without spurious pulses", "edc_388.toml", ["encoder.spurious_position_fraction=0.5"],
     "encoder.spurious_position_fraction: needs spurious_pulses or spurious_pulse_probability"),
    ("discrete without values", "edc_388.toml", ['controller.timing.execution_distribution="discrete"'],
     "controller.timing.execution_values_s: is required"),
    ("weights per value", "edc_388.toml",
     ['controller.timing.execution_distribution="discrete"', "controller.timing.execution_values_s=[1e-5, 2e-5]",
      "controller.timing.execution_weights=[1.0]"],
     "controller.timing.execution_weights: has 1 entries for 2 execution_values_s"),
    ("overrun policy", "edc_388.toml", ['controller.timing.overrun="drop"'],
     "controller.timing.overrun: must be one of"),
    ("timing typo", "edc_388.toml", ["controller.timing.execution_time=1e-5"],
     "controller.timing.execution_time: unknown key (did you mean controller.timing.execution_time_s?)"),
    ("hyperperiod too long", "edc_388.toml",
     [TIMED, "processor.tasks=[{period_s=1e-6, execution_time_s=0.0, priority=0}, "
      "{period_s=1.000003, execution_time_s=0.0, priority=2}]"],
     # the count exactly, so that it does not read as equal to the limit (1e+06 vs 1e+06)
     "processor.tasks: the hyperperiod of the periods (rationalised to 1 µs) is 1 s with 1,000,004 releases "
     "> 1,000,000"),
    ("task offset beyond its period", "edc_388.toml",
     [TIMED, "processor.tasks=[{period_s=0.01, execution_time_s=1e-4, priority=0, offset_s=0.5}]"],
     "processor.tasks[0].offset_s: 0.5 s must be below its period_s (0.01 s)"),
    ("task offset equal to its period", "edc_388.toml",
     [TIMED, f"processor.tasks=[{TASK}, {{period_s=2e-3, execution_time_s=1e-4, priority=2, offset_s=2e-3}}]"],
     "processor.tasks[1].offset_s: 0.002 s must be below its period_s (0.002 s)"),
    # a misspelt timing table with tasks: the typo, not "tasks need a timed update"
    ("misspelt timing table with tasks", "edc_388.toml",
     ["controller.timming.execution_time_s=1e-5", f"processor.tasks=[{TASK}]"],
     "controller.timming: unknown key (did you mean controller.timing?)"),
    ("misspelt baseline timing table with tasks", "paper_comparison.toml",
     ["baseline.timng.execution_time_s=1e-5", f"processor.tasks=[{TASK}]"],
     "baseline.timng: unknown key (did you mean baseline.timing?)"),
    ("tasks without a timed update", "edc_388.toml", [f"processor.tasks=[{TASK}]"],
     "processor.tasks: compete with the controller's interrupt only when it has an execution time"),
    ("cpu-load does not read tasks", "cpu_load.toml", [f"processor.tasks=[{TASK}]"],
     'processor.tasks: is not read by kind = "cpu-load"'),
    # --- kinds that would accept a timing key without using it refuse it (the others build
    # their scenarios through edcjax.builder.scenario_from_spec, where it acts)
    ("linear refuses controller.timing", "linear_paper.toml", [TIMED],
     "controller.timing: kind 'linear' does not model update timing; use kind 'timing' or 'montecarlo'"),
    ("delay-sweep refuses controller.timing", "delay_sweep.toml", [TIMED],
     "controller.timing: kind 'delay-sweep' does not model update timing; use kind 'timing' or 'montecarlo'"),
    ("delay-sweep refuses baseline.timing", "delay_sweep.toml",
     ["delay_sweep.include_baseline=true", "baseline.timing.execution_time_s=1e-5"],
     "baseline.timing: kind 'delay-sweep' does not model update timing"),
    ("pwm refuses baseline.timing", "pwm.toml", ["baseline.timing.execution_time_s=1e-5"],
     "baseline.timing: kind 'pwm' does not model update timing; use kind 'timing' or 'montecarlo'"),
    ("pwm refuses controller.timing", "pwm.toml", [TIMED], "controller.timing: kind 'pwm' does not model"),
    ("pwm refuses tasks", "pwm.toml", [f"processor.tasks=[{TASK}]"],
     "processor.tasks: kind 'pwm' does not model competing tasks; use kind 'timing' or 'montecarlo'"),
    ("pwm refuses the event-driven encoder's drift", "pwm.toml", ["encoder.clock_drift_ppm=50.0"],
     "encoder.clock_drift_ppm: kind 'pwm' does not model the controller's clock, timer wrap or pulse faults"),
    ("encoder-errors refuses encoder faults", "encoder_errors.toml", ["encoder.missed_pulses=[3]"],
     "encoder.missed_pulses: kind 'encoder-errors' does not model the controller's clock"),
    ("encoder-errors refuses baseline faults", "encoder_errors.toml", ["baseline.spurious_pulse_probability=0.01"],
     "baseline.spurious_pulse_probability: kind 'encoder-errors' does not model"),
    ("compare refuses encoder drift", "paper_comparison.toml", ["encoder.clock_drift_ppm=50.0"],
     "encoder.clock_drift_ppm: kind 'compare' does not model the controller's clock"),
    ("compare refuses the timer wrap", "paper_comparison.toml",
     ["encoder.timer_resolution_s=1e-6", "encoder.timer_bits=20"], "encoder.timer_bits: kind 'compare'"),
    ("cpu-load refuses baseline.timing", "cpu_load.toml", ["baseline.timing.execution_time_s=1e-5"],
     "baseline.timing: kind 'cpu-load' does not model update timing"),
    ("cpu-load refuses baseline faults", "cpu_load.toml", ["baseline.missed_pulses=[2]"],
     "baseline.missed_pulses: kind 'cpu-load' does not model"),
    # --- what a sweep may draw
    ("drawn priority", "robustness_smoke.toml",
     ["controller.timing.execution_time_s=1e-5", 'controller.timing.priority={distribution="choice", values=[1, 2]}'],
     "controller.timing.priority: cannot be drawn"),
    ("drawn clock", "robustness_smoke.toml", ['processor.clock_Hz={distribution="uniform", min=1e7, max=2e7}'],
     "processor.clock_Hz: cannot be drawn"),
    ("drawn spread below 0", "robustness_smoke.toml",
     ['controller.timing.execution_spread_s={distribution="uniform", min=-1e-5, max=1e-5}'],
     "controller.timing.execution_spread_s: the distribution reaches -1e-05, must be >= 0"),
]

# (case id, base, --set overrides): good timing configs; validation passes, the run reaches JAX.
GOOD_CASES = [
    ("event-driven timing", "edc_388.toml",
     ["controller.timing.execution_time_s=2e-5", "controller.timing.execution_spread_s=1e-5",
      'controller.timing.policy="fixed"', "controller.timing.fixed_delay_fraction=1.0", "controller.timing.priority=2",
      f"processor.tasks=[{TASK}, {{period_s=5e-3, execution_time_s=1e-3, priority=3}}]",
      "encoder.timer_resolution_s=1e-6", "encoder.timer_bits=16", "encoder.clock_drift_ppm=50.0",
      "encoder.missed_pulses=[40]", "encoder.pulse_check_window=[0.5, 1.5]"]),
    ("fixed delay beyond the period, allowed", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_s=0.02",
      "controller.timing.allow_beyond_period=true"]),
    ("cpuload", "edc_388.toml", ['controller.timing.execution_time_s="cpuload"', 'processor.preset="float"']),
    ("baseline timing", "paper_comparison.toml",
     ['baseline.timing.execution_time_s="cpuload"', "baseline.timing.execution_spread_s=1e-4",
      'baseline.timing.overrun="queue"', "baseline.spurious_pulse_probability=0.01", "baseline.fault_seed=3"]),
    ("sweep over the timing", "robustness_smoke.toml",
     ['controller.timing.execution_spread_s={distribution="uniform", min=0.0, max=1e-4}',
      "processor.tasks=[{period_s=1e-3, execution_time_s={distribution=\"uniform\", min=1e-5, max=2e-4}, "
      "priority=0}]", 'encoder.clock_drift_ppm={distribution="uniform", min=-100.0, max=100.0}']),
    # kinds whose scenarios are the builder's: there the timing keys act
    ("compare with timings and baseline faults", "paper_comparison.toml",
     [TIMED, "baseline.timing.execution_time_s=1e-5", f"processor.tasks=[{TASK}]",
      "baseline.missed_pulses=[5]", "baseline.clock_drift_ppm=20.0"]),
    ("encoder-errors with timings", "encoder_errors.toml", [TIMED, "baseline.timing.execution_time_s=1e-5"]),
    ("cpu-load with the controller's timing and encoder keys", "cpu_load.toml",
     ['controller.timing.execution_time_s="cpuload"', "encoder.clock_drift_ppm=20.0"]),
    ("delay-sweep with encoder faults", "delay_sweep.toml", ["encoder.missed_pulses=[5]"]),
    ("pwm with baseline faults", "pwm.toml", ["baseline.missed_pulses=[5]", "baseline.clock_drift_ppm=20.0"]),
    ("worstcase over the timing", "worstcase.toml",
     ["controller.timing.execution_time_s=1e-5",
      'controller.timing.execution_spread_s={distribution="uniform", min=0.0, max=1e-4}',
      "processor.tasks=[{period_s=1e-3, execution_time_s={distribution=\"uniform\", min=1e-5, max=2e-4}, "
      "priority=0}]",
      'worstcase.search=["controller.timing.execution_spread_s", "processor.tasks[0].execution_time_s"]']),
]


def _argv(tmp: Path, base: str, sets: list[str]) -> list[str]:
    argv = ["run", str(EXP / base), "--out", str(tmp / "out")]
    for s in sets:
        argv += ["--set", s]
    return argv


@pytest.fixture(scope="module")
def answers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("timing_configs")
    cases = [{"id": cid, "argv": _argv(tmp, base, sets)} for cid, base, sets, _ in ERROR_CASES]
    cases += [{"id": cid, "argv": _argv(tmp, base, sets)} for cid, base, sets in GOOD_CASES]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", RUNNER], input=json.dumps(cases, ensure_ascii=True),
                          capture_output=True, text=True, cwd=str(tmp), env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    return {r["id"]: r for r in results[:-1]}, results[-1]


@pytest.mark.parametrize("cid, base, sets, expected", ERROR_CASES, ids=[c[0] for c in ERROR_CASES])
def test_timing_error_is_one_line_exit_2(answers, cid, base, sets, expected):
    res = answers[0][cid]
    assert res["rc"] == 2, f"{cid}: rc = {res['rc']!r}, stderr = {res['stderr']!r}"
    lines = res["stderr"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edcjax: error: "), res["stderr"]
    assert expected in lines[0], f"{cid}: expected {expected!r} in {lines[0]!r}"
    # The bound of tests/test_config_errors.py (~20x the typical time): validation is pure
    # Python (the utilisation check and "cpuload" use numpy only).
    assert res["s"] < 1.0, f"{cid}: answered in {res['s']:.2f} s"


@pytest.mark.parametrize("cid", [c[0] for c in GOOD_CASES])
def test_good_timing_config_passes_validation(answers, cid):
    """The errors above are specific: these configs get past validation and reach JAX (the
    import hook), i.e. the run would start."""
    assert answers[0][cid]["rc"] == "reached JAX", answers[0][cid]


def test_no_timing_config_imported_jax(answers):
    assert answers[1]["jax_imported"] is False


# --- 2. config → spec → Scenario ------------------------------------------------------

def _spec(config: dict, baseline: bool = False) -> dict:
    spec = validate_scenario_spec(config)
    spec["simulation"] = validate_simulation({"simulation": {"n_pulses": 100}}, spec)
    if baseline:
        spec["baseline"] = validate_baseline(config, spec)
    return spec


FULL = {
    "reference": {"speed_rad_s": 388.0},
    "encoder": {"ppr": 2, "timer_resolution_s": 1e-6, "timer_bits": 14, "clock_drift_ppm": -40.0,
                "missed_pulses": [7, 3], "spurious_pulse_probability": 0.02, "spurious_position_fraction": 0.25,
                "pulse_check_window": [0.5, 1.5], "fault_seed": 9},
    "controller": {"timing": {"execution_time_s": 2e-5, "execution_spread_s": 1e-5, "execution_distribution": "normal",
                              "policy": "fixed", "fixed_delay_fraction": 0.5, "overrun": "abort", "priority": 2,
                              "seed": 17}},
    "processor": {"tasks": [{"name": "comms", "period_s": 1e-3, "execution_time_s": 1e-4, "priority": 0},
                            {"name": "ui", "period_s": 2.5e-3, "execution_time_s": 2e-4, "priority": 1,
                             "offset_s": 5e-4},
                            {"name": "log", "period_s": 1e-2, "execution_time_s": 1e-3, "priority": 5}]},
    "baseline": {"timing": {"execution_time_s": "cpuload", "policy": "fixed", "fixed_delay_s": 1e-3, "priority": 4},
                 "missed_pulse_probability": 0.01, "clock_drift_ppm": 10.0, "timer_resolution_s": 1e-6,
                 "timer_bits": 11},
}


def test_config_round_trip_to_the_scenario_fields():
    spec = _spec(FULL, baseline=True)
    sc = scenario_from_spec(spec)
    t = sc.actuator.timing
    assert sc.actuator.delay_s is None
    assert (float(t.execution.base_s), float(t.execution.spread_s), t.execution.distribution) == (2e-5, 1e-5, "normal")
    assert (t.policy, t.overrun, int(t.seed)) == ("fixed", "abort", 17)
    # fixed_delay_fraction × the pulse period 2π/(PPR·ω_r) (lecture 6.2.3), exact to rounding.
    assert float(t.fixed_delay_s) == pytest.approx(0.5 * 2 * math.pi / (2 * 388.0), rel=1e-15)
    # Priorities 0 and 1 preempt the interrupt (priority 2), 5 does not (TrueTime's convention).
    inter = t.interference
    assert inter.names == ("comms", "ui") and inter.priorities == (0, 1)
    np.testing.assert_array_equal(np.asarray(inter.execution_time_s), [1e-4, 2e-4])
    assert inter.hyperperiod_s == pytest.approx(5e-3, rel=1e-12)
    enc = sc.encoder
    assert float(enc.clock_drift_ppm) == -40.0
    assert float(enc.timer_wrap_s) == 2**14 * 1e-6
    f = enc.faults
    assert f.missed_pulses == (3, 7) and f.spurious_pulses == () and f.missed_probability is None
    assert (float(f.spurious_probability), float(f.position_fraction), int(f.seed)) == (0.02, 0.25, 9)
    assert tuple(float(x) for x in f.window) == (0.5, 1.5)

    from edcjax.cpuload import ProcessorModel
    from edcjax.timing import execution_time_from_cpuload

    sb = scenario_from_spec(spec, "baseline")
    tb = sb.actuator.timing
    # "cpuload": the data model's own helper on the default processor gives the same base.
    assert float(tb.execution.base_s) == execution_time_from_cpuload("baseline", ProcessorModel(), ppr=12)
    assert (tb.policy, float(tb.fixed_delay_s), tb.interference.names) == ("fixed", 1e-3, ("comms", "ui"))
    assert float(sb.encoder.clock_drift_ppm) == 10.0 and float(sb.encoder.timer_wrap_s) == 2**11 * 1e-6
    assert float(sb.encoder.faults.missed_probability) == 0.01 and sb.encoder.faults.window is None


def test_cpuload_base_is_the_data_models_helper():
    from edcjax.cpuload import ProcessorModel
    from edcjax.timing import execution_time_from_cpuload

    for preset, proc in (("fixed", ProcessorModel()), ("float", ProcessorModel.software_float())):
        spec = _spec({"reference": {"speed_rad_s": 388.0}, "encoder": {"ppr": 3}, "processor": {"preset": preset},
                      "controller": {"timing": {"execution_time_s": "cpuload", "execution_spread_s": 2e-6}}})
        t = spec["controller"]["timing"]
        assert t["execution_source"] == "cpuload"
        assert t["execution_time_s"] == execution_time_from_cpuload("event_driven", proc, ppr=3), preset
        assert float(scenario_from_spec(spec).actuator.timing.execution.spread_s) == 2e-6


def test_no_timing_keys_build_the_plain_scenario():
    """Without the new keys the spec and the Scenario are those of before issue 20 (the fast
    paths: every timing field None)."""
    spec = _spec({"reference": {"speed_rad_s": 388.0}})
    assert "processor" not in spec and "timing" not in spec["controller"] and spec["encoder"] == {"ppr": 1}
    sc = scenario_from_spec(spec)
    assert sc.actuator.timing is None and sc.encoder.faults is None
    assert sc.encoder.clock_drift_ppm is None and sc.encoder.timer_wrap_s is None


def test_fixed_delay_fraction_is_traced_in_the_speed():
    spec = _spec({"reference": {"speed_rad_s": 388.0},
                  "controller": {"timing": {"policy": "fixed", "fixed_delay_fraction": 0.75}}})

    def delay(w):
        s = {**spec, "reference": {"speed_rad_s": w}}
        return scenario_from_spec(s).actuator.timing.fixed_delay_s

    w = jnp.asarray(300.0)
    assert float(jax.jit(delay)(w)) == pytest.approx(0.75 * 2 * math.pi / 300.0, rel=1e-14)
    # d/dω (f·2π/ω) = −f·2π/ω²
    assert float(jax.grad(delay)(w)) == pytest.approx(-0.75 * 2 * math.pi / 300.0**2, rel=1e-12)


def test_task_execution_times_may_be_traced():
    """A drawn task execution time reaches the Interference leaf under vmap (the release table
    stays static)."""
    spec = _spec(FULL)

    def leaf(c):
        s = {**spec, "processor": {**spec["processor"],
                                   "tasks": [{**spec["processor"]["tasks"][0], "execution_time_s": c},
                                             *spec["processor"]["tasks"][1:]]}}
        return scenario_from_spec(s).actuator.timing.interference.execution_time_s

    out = jax.vmap(leaf)(jnp.asarray([1e-5, 3e-5]))
    np.testing.assert_array_equal(np.asarray(out), [[1e-5, 2e-4], [3e-5, 2e-4]])


def test_python_errors_name_the_key():
    cfg = {"reference": {"speed_rad_s": 388.0}, "controller": {"timing": {"execution_time_s": -1.0}}}
    with pytest.raises(ConfigError, match=r"^controller\.timing\.execution_time_s: must be >= 0"):
        validate_scenario_spec(cfg)
    tf = {"reference": {"speed_rad_s": 388.0},
          "controller": {"type": "tf", "num": [1.0], "den": [1.0], "timing": {"execution_time_s": "cpuload"}}}
    with pytest.raises(ConfigError, match=r'^controller\.timing\.execution_time_s: "cpuload" counts the operations'):
        validate_scenario_spec(tf)


# --- 3. Monte Carlo -------------------------------------------------------------------

def _space(extra: dict | None = None, seed: int = 1, timing_seed: int = 0):
    from edcjax.montecarlo import MonteCarloSpace

    cfg = {"montecarlo": {"n_scenarios": 16, "chunk_size": 16, "seed": seed, "controllers": ["Hc2"],
                          "progress": False},
           "reference": {"speed_rad_s": {"distribution": "uniform", "min": 200.0, "max": 500.0}},
           "controller": {"kd": {"distribution": "uniform", "pct": 10.0}},
           "simulation": {"settle_s": 0.2, "print_s": 0.3}}
    for table, body in (extra or {}).items():
        cfg.setdefault(table, {}).update(body)
    if "timing" in cfg["controller"]:
        cfg["controller"]["timing"] = {**cfg["controller"]["timing"], "seed": timing_seed}
    return MonteCarloSpace.from_config(cfg)


TIMING = {"controller": {"timing": {"execution_time_s": 2e-5,
                                    "execution_spread_s": {"distribution": "uniform", "min": 0.0, "max": 1e-4}}}}


def test_drawn_spread_gives_each_scenario_its_own_timing():
    from edcjax.montecarlo import sample_parameters, scenarios

    space = _space(TIMING)
    ids = np.arange(8)
    sc = scenarios(space, ids)
    t = sc.actuator.timing
    spread = np.asarray(t.execution.spread_s)
    seeds = np.asarray(t.seed)
    assert spread.shape == (8,) and len(set(spread.tolist())) == 8
    assert np.all((spread >= 0) & (spread <= 1e-4))
    assert len(set(seeds.tolist())) == 8, seeds  # each scenario its own per-update draws
    # The per-update execution times of two scenarios differ (their seeds and spreads do).
    c = jax.vmap(lambda tt: tt.execution_times_s(32))(t)
    assert c.shape == (8, 32) and not np.array_equal(np.asarray(c[0]), np.asarray(c[1]))
    # The drawn spread is a column of the per-scenario table; the seed is reproducible by id.
    assert "controller.timing.execution_spread_s" in space.parameter_columns
    p = sample_parameters(space, ids)
    np.testing.assert_array_equal(p["controller.timing.execution_spread_s"], spread)
    np.testing.assert_array_equal(p["controller.timing.seed"], seeds)

    # Bit-reproducible: a fresh space of the same config, ids in another batch.
    again = scenarios(_space(TIMING), [5, 2])
    np.testing.assert_array_equal(np.asarray(again.actuator.timing.execution.spread_s), spread[[5, 2]])
    np.testing.assert_array_equal(np.asarray(again.actuator.timing.seed), seeds[[5, 2]])
    c_again = jax.vmap(lambda tt: tt.execution_times_s(32))(again.actuator.timing)
    np.testing.assert_array_equal(np.asarray(c_again), np.asarray(c)[[5, 2]])

    # Another montecarlo.seed draws other timings; another controller.timing.seed other
    # per-update draws on the same spreads.
    other = scenarios(_space(TIMING, seed=2), ids).actuator.timing
    assert not np.array_equal(np.asarray(other.execution.spread_s), spread)
    reseeded = scenarios(_space(TIMING, timing_seed=5), ids).actuator.timing
    np.testing.assert_array_equal(np.asarray(reseeded.execution.spread_s), spread)
    assert not np.any(np.asarray(reseeded.seed) == seeds)


def test_adding_a_timing_variable_leaves_the_other_draws_unchanged():
    from edcjax.montecarlo import sample_parameters

    ids = np.arange(16)
    plain = sample_parameters(_space(), ids)
    timed = sample_parameters(_space({**TIMING, "encoder": {"clock_drift_ppm": {
        "distribution": "uniform", "min": -50.0, "max": 50.0}}}), ids)
    for path in ("reference.speed_rad_s", "controller.kd"):
        np.testing.assert_array_equal(timed[path], plain[path])
    assert {"controller.timing.execution_spread_s", "controller.timing.seed", "encoder.clock_drift_ppm"} <= set(timed)


def test_drawn_task_execution_time_reaches_the_interference():
    from edcjax.montecarlo import scenarios

    space = _space({"controller": {"timing": {"execution_time_s": 1e-5, "priority": 2}},
                    "processor": {"tasks": [{"period_s": 1e-3, "priority": 0, "execution_time_s": {
                        "distribution": "uniform", "min": 1e-5, "max": 2e-4}}]}})
    c = np.asarray(scenarios(space, np.arange(4)).actuator.timing.interference.execution_time_s)
    assert c.shape == (4, 1) and len(set(c[:, 0].tolist())) == 4
    assert np.all((c >= 1e-5) & (c <= 2e-4))


def test_timing_columns_are_the_summary_fields_some_row_has():
    """The per-scenario table's timing columns: the Summary fields that some (controller,
    group) of the sweep fills (a pytree structure, the same for every chunk)."""
    from types import SimpleNamespace

    from edcjax.montecarlo.sweep import TIMING_COUNT_COLUMNS, TIMING_DELAY_COLUMNS, _timing_columns

    plain = SimpleNamespace(deviation_rad=0.0)
    timed = SimpleNamespace(overruns=1, skipped_updates=0, late_outputs=0, mean_delay_s=1e-3, max_delay_s=2e-3)
    faulty = SimpleNamespace(spurious_pulses=2, rejected_pulses=1, corrected_pulses=0)
    assert _timing_columns({("Hc2", 0): plain, ("baseline", 0): plain}) == ()
    assert _timing_columns({("Hc2", 0): timed, ("baseline", 0): plain}) == (
        "overruns", "skipped_updates", "late_outputs", "mean_delay_s", "max_delay_s")
    assert set(_timing_columns({("Hc2", 0): timed, ("baseline", 0): faulty})) == {
        *TIMING_COUNT_COLUMNS, *TIMING_DELAY_COLUMNS}
    # missed_pulses (the time-driven loop always fills it) only where the space has faults.
    counted = SimpleNamespace(missed_pulses=0)
    assert _timing_columns({("baseline", 0): counted}) == ()
    assert _timing_columns({("baseline", 0): counted}, faults=True) == ("missed_pulses",)


@pytest.mark.slow
def test_sweep_writes_the_timing_columns_per_scenario(tmp_path):
    """End to end (about 30 s on 2 cores, mostly compiling the timed loop; the columns' choice
    is covered fast above): a sweep drawing the execution-time spread writes each scenario's
    overruns and delays. With C = b + s·u, u ∈ [0, 1), and no competing tasks, every delay lies
    in [b, b + s) (asap: output at the finish), and no update overruns while b + s is below
    the pulse period (the spread's top, 2e-3 + 8e-3 s, is below 2π/500 = 12.6 ms)."""
    from edcjax.montecarlo import MonteCarloSpace, aggregate, run_sweep

    cfg = {"montecarlo": {"n_scenarios": 4, "chunk_size": 4, "seed": 1, "controllers": ["Hc2"],
                          "progress": False, "worst_k": 0},
           "reference": {"speed_rad_s": {"distribution": "uniform", "min": 300.0, "max": 500.0}},
           "controller": {"timing": {"execution_time_s": 2e-3, "execution_spread_s": {
               "distribution": "uniform", "min": 0.0, "max": 8e-3}}},
           "simulation": {"settle_s": 0.05, "print_s": 0.1}}
    df = run_sweep(MonteCarloSpace.from_config(cfg), tmp_path / "mc").table
    s = df["controller.timing.execution_spread_s"].to_numpy()
    assert len(set(s.tolist())) == 4
    assert np.all(df["overruns"] == 0) and np.all(df["skipped_updates"] == 0) and np.all(df["late_outputs"] == 0)
    lo, mean, hi = 2e-3, df["mean_delay_s"].to_numpy(), df["max_delay_s"].to_numpy()
    assert np.all((mean >= lo) & (mean <= hi) & (hi < lo + s)), df[["mean_delay_s", "max_delay_s"]]
    assert np.all(df["status"] == 0)
    # The update's own CPU share: mean C = b + s/2 (uniform) × the measured update rate.
    np.testing.assert_allclose(df["update_utilisation_pct"], 100.0 * (lo + 0.5 * s) * df["update_rate_Hz"],
                               rtol=1e-12)  # float64 throughout; a few roundings apart
    assert (df["n_releases"] > 0).all()
    agg = aggregate(df)
    total = agg[agg["speed_bin"] == "all"].iloc[0]
    assert total["overrun_rate_per_release"] == 0.0 and total["skipped_fraction"] == 0.0
    assert total["max_delay_s"] == df["max_delay_s"].max()
    np.testing.assert_allclose(total["mean_delay_s"], df["mean_delay_s"].mean(), rtol=1e-15)
    np.testing.assert_allclose(total["mean_update_utilisation_pct"], df["update_utilisation_pct"].mean(),
                               rtol=1e-15)
    assert not agg.isna().any().any()


def test_worstcase_hook_sets_the_timing_leaves():
    """``scenarios_from_values`` (the hook of worstcase and tune) puts given values of the
    timing leaves into the scenarios, and gradients flow from them to the Scenario's leaves."""
    from edcjax.montecarlo import scenarios_from_values

    space = _space({"controller": {"timing": {"execution_time_s": 1e-5, "priority": 2, "execution_spread_s": {
        "distribution": "uniform", "min": 0.0, "max": 1e-4}}},
        "processor": {"tasks": [{"period_s": 1e-3, "priority": 0, "execution_time_s": {
            "distribution": "uniform", "min": 1e-5, "max": 2e-4}}]}})
    ids = np.arange(2)
    vals = {"controller.timing.execution_spread_s": jnp.asarray([3e-5, 7e-5]),
            "controller.timing.execution_time_s": jnp.asarray([1e-5, 2e-5]),
            "processor.tasks[0].execution_time_s": jnp.asarray([5e-5, 6e-5])}
    t = scenarios_from_values(space, ids, "Hc2", vals).actuator.timing
    np.testing.assert_array_equal(np.asarray(t.execution.spread_s), [3e-5, 7e-5])
    np.testing.assert_array_equal(np.asarray(t.execution.base_s), [1e-5, 2e-5])
    np.testing.assert_array_equal(np.asarray(t.interference.execution_time_s)[:, 0], [5e-5, 6e-5])

    def mean_execution(s):
        tt = scenarios_from_values(space, ids, "Hc2", {**vals, "controller.timing.execution_spread_s": s})
        return jnp.sum(jax.vmap(lambda x: x.execution.mean_s())(tt.actuator.timing))

    # uniform: mean = b + s/2, so d(Σ mean)/ds_i = 1/2 exactly.
    np.testing.assert_allclose(np.asarray(jax.grad(mean_execution)(vals["controller.timing.execution_spread_s"])),
                               [0.5, 0.5], rtol=1e-12)


@pytest.mark.parametrize("dist, b, s, values, weights", [
    ("constant", 2e-5, 0.0, None, None), ("uniform", 2e-5, 1e-5, None, None),
    ("normal", 2e-5, 1e-5, None, None), ("normal", 1e-5, 2e-5, None, None),  # max(0, ·) cuts
    ("normal", 0.0, 1e-5, None, None), ("exponential", 1e-5, 3e-5, None, None),
    ("discrete", 0.0, 0.0, [1e-5, 4e-5, 9e-5], [1.0, 2.0, 1.0]), ("discrete", 0.0, 0.0, [1e-5, 4e-5], None),
    ("sequence", 0.0, 0.0, [1e-5, 2e-5, 6e-5], None)])
def test_schema_mean_is_the_data_models(dist, b, s, values, weights):
    """The utilisation check's mean execution time (plain Python, before JAX) is
    ``ExecutionTime.mean_s()`` of the data model, to rounding (rtol 1e-12: two evaluations
    of the same closed forms)."""
    from edcjax.schema.scenario import execution_mean_s
    from edcjax.timing import ExecutionTime

    et = ExecutionTime(base_s=b, spread_s=s, distribution=dist,
                       values_s=None if values is None else jnp.asarray(values),
                       weights=None if weights is None else jnp.asarray(weights))
    assert execution_mean_s(dist, b, s, values, weights) == pytest.approx(float(et.mean_s()), rel=1e-12, abs=1e-20)


def test_entries_of_the_window_and_the_atoms_may_be_drawn():
    """``encoder.pulse_check_window[0]`` and ``controller.timing.execution_values_s[1]`` are
    leaves: each entry drawn on its own stream, checked at its support's ends (lo < hi)."""
    from edcjax.montecarlo import MonteCarloSpace, scenarios

    space = _space({"encoder": {"pulse_check_window": [{"distribution": "uniform", "min": 0.3, "max": 0.7}, 1.5]},
                    "controller": {"timing": {"execution_distribution": "discrete", "execution_values_s": [
                        1e-5, {"distribution": "uniform", "min": 2e-5, "max": 5e-5}]}}})
    assert {"encoder.pulse_check_window[0]", "controller.timing.execution_values_s[1]"} <= {
        v.path for v in space.variables}
    sc = scenarios(space, np.arange(4))
    lo = np.asarray(sc.encoder.faults.window[0])
    v = np.asarray(sc.actuator.timing.execution.values_s)
    assert lo.shape == (4,) and np.all((lo >= 0.3) & (lo <= 0.7)) and len(set(lo.tolist())) == 4
    assert v.shape == (4, 2) and np.all(v[:, 0] == 1e-5) and len(set(v[:, 1].tolist())) == 4
    bad = {"montecarlo": {"n_scenarios": 4}, "encoder": {"pulse_check_window": [
        {"distribution": "uniform", "min": 0.5, "max": 2.0}, 1.5]}}
    with pytest.raises(ConfigError, match=r"^encoder\.pulse_check_window: lo must be < hi.*an end of its distribution"):
        MonteCarloSpace.from_config(bad)


def test_written_config_keeps_the_timing():
    """:func:`edcjax.tuning.spec_to_toml` (worstcase's ``worst_scenario.toml``, a ``kind =
    "simulate"`` config) carries the scenario's ``[controller.timing]``, ``[processor]`` with its
    ``[[processor.tasks]]`` and the encoder's clock and fault keys: validated again it gives the
    same spec (the re-run simulates the same scenario)."""
    import tomllib

    from edcjax.jobs import job_module
    from edcjax.tuning import spec_to_toml

    cfg = {k: v for k, v in FULL.items() if k != "baseline"}
    spec = _spec(cfg)
    text = spec_to_toml(spec, title="t")
    assert "[controller.timing]" in text and "[[processor.tasks]]" in text
    again = job_module("simulate").validate(tomllib.loads(text))
    assert again["controller"]["timing"] == spec["controller"]["timing"]
    assert again["processor"] == spec["processor"] and again["encoder"] == spec["encoder"]
    assert again["controller"] == spec["controller"]


def test_written_config_keeps_the_baseline_timing():
    """With ``baseline=True`` the file carries ``[baseline]`` and ``[baseline.timing]``; validated
    again it is the same baseline table. The one difference is ``execution_source``: the
    "cpuload" base is written as the number it resolved to, so the re-read says "config"."""
    import tomllib

    from edcjax.tuning import spec_to_toml

    spec = _spec(FULL, baseline=True)
    assert spec["baseline"]["timing"]["execution_source"] == "cpuload"
    cfg = tomllib.loads(spec_to_toml(spec, kind="compare", baseline=True))
    again = validate_scenario_spec(cfg)
    bl = validate_baseline(cfg, again)
    assert bl["timing"] == {**spec["baseline"]["timing"], "execution_source": "config"}
    assert {k: v for k, v in bl.items() if k != "timing"} == {
        k: v for k, v in spec["baseline"].items() if k != "timing"}
    assert "[baseline]" not in spec_to_toml(spec)  # kind "simulate" refuses the table


def test_timing_search_group():
    """``worstcase.search = ["timing"]`` stands for the drawn timing leaves, as ``["motor"]``
    for the motor's: the continuous ones are searched, the others (and the motor's) are not;
    a space that draws none of them is refused at validation."""
    from edcjax.jobs import worstcase
    from edcjax.parameters import in_search_group
    from edcjax.tuning import adversarial_variables

    space = _space({"controller": {"timing": {"execution_time_s": {"distribution": "uniform", "min": 1e-6,
                                                                   "max": 1e-5}, "priority": 2,
                                              "execution_spread_s": {"distribution": "uniform", "min": 0.0,
                                                                     "max": 1e-4}}},
                    "motor": {"inertia_kgm2": {"distribution": "uniform", "pct": 10.0}},
                    "processor": {"tasks": [{"period_s": 1e-3, "priority": 0, "execution_time_s": {
                        "distribution": "uniform", "min": 1e-5, "max": 2e-4}}]}})
    paths = [v.path for v in adversarial_variables(space, ["timing"])]
    assert sorted(paths) == ["controller.timing.execution_spread_s", "controller.timing.execution_time_s",
                             "processor.tasks[0].execution_time_s"]
    assert [v.path for v in adversarial_variables(space, ["motor"])] == ["motor.inertia_kgm2"]
    assert in_search_group("baseline.timing.execution_spread_s", "timing")
    assert not in_search_group("processor.tasks[0].period_s", "timing")
    assert not in_search_group("controller.timing.priority", "timing")
    base = {"kind": "worstcase", "montecarlo": {"n_scenarios": 16, "controllers": ["Hc2"]},
            "reference": {"speed_rad_s": 388.0}, "simulation": {"settle_s": 0.2, "print_s": 0.3},
            "worstcase": {"search": ["timing"], "n_mc": 16, "k": 1, "steps": 1}}
    with pytest.raises(ConfigError, match=r"^worstcase\.search: 'timing': no drawn leaf of this group"):
        worstcase.validate(base)
    ok = worstcase.validate({**base, "controller": {"timing": {"execution_spread_s": {
        "distribution": "uniform", "min": 0.0, "max": 1e-4}}}})
    assert ok["worstcase"]["search"] == ["timing"]


def test_builder_passes_allow_beyond_period():
    """The config's ``allow_beyond_period`` reaches ``UpdateTiming.allow_beyond_period`` where
    the loop side has the field (docs/timing.md §3); without it the builder still builds."""
    from edcjax.timing import UpdateTiming

    cfg = {"reference": {"speed_rad_s": 388.0}, "controller": {"timing": {
        "policy": "fixed", "fixed_delay_s": 0.02, "allow_beyond_period": True}}}
    t = scenario_from_spec(_spec(cfg)).actuator.timing
    if "allow_beyond_period" not in UpdateTiming.__dataclass_fields__:
        pytest.skip("UpdateTiming has no allow_beyond_period yet (the loop side adds it)")
    assert t.allow_beyond_period is True
    cfg["controller"]["timing"].update(fixed_delay_s=1e-3, allow_beyond_period=False)
    assert scenario_from_spec(_spec(cfg)).actuator.timing.allow_beyond_period is False
