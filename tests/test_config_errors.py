"""Malformed configs across every kind: exit 2, one line naming the key, nothing compiled, fast.

All cases run in one fresh Python process (:data:`RUNNER`) through the real CLI entry point
(:func:`edcjax.cli.main`), with an import hook that refuses ``jax``: a config that passed
validation would have to import JAX to run, so a case that reaches the hook is a config the
CLI failed to reject. That the process never imported JAX at all is the proof that nothing
was compiled. Each answer is timed in-process; the bound of 1 s is ~20× the typical time
(validation is pure Python), so it flags a regression (e.g. validation importing scipy's
solvers or pandas per call) without being a benchmark.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"

# (case id, base config in experiments/, --set overrides, text the one-line error must contain)
SET_CASES = [
    # --- simulate
    ("sim negative inertia", "edc_388.toml", ["motor.inertia_kgm2=-1.0"], "motor.inertia_kgm2: must be > 0"),
    ("sim inertia as string", "edc_388.toml", ['motor.inertia_kgm2="heavy"'], "motor.inertia_kgm2: must be a number"),
    ("sim unknown motor key", "edc_388.toml", ["motor.inertia=1.0"], "motor.inertia: unknown key"),
    ("sim ppr zero", "edc_388.toml", ["encoder.ppr=0"], "encoder.ppr"),
    ("sim ppr float", "edc_388.toml", ["encoder.ppr=1.5"], "encoder.ppr: must be an integer"),
    ("sim zero speed", "edc_388.toml", ["reference.speed_rad_s=0"], "reference.speed_rad_s"),
    ("sim absurd speed", "edc_388.toml", ["reference.speed_rad_s=1e12"], "reference.speed_rad_s"),
    ("sim nan speed", "edc_388.toml", ["reference.speed_rad_s=nan"], "reference.speed_rad_s: must be finite"),
    ("sim controller type", "edc_388.toml", ['controller.type="PID"'], "controller.type: must be one of"),
    ("sim controller sign", "edc_388.toml", ["controller.sign=2"], "controller.sign"),
    ("sim delay beyond period", "edc_388.toml", ["controller.delay_s=1.0"], "controller.delay_s"),
    ("sim tf without num", "edc_388.toml", ['controller.type="tf"'], "controller.num: is required"),
    ("sim huge print_s", "edc_388.toml", ["simulation.print_s=1e9"], "simulation.print_s"),
    ("sim huge settle_s", "edc_388.toml", ["simulation.settle_s=1e9"], "simulation.settle_s"),
    ("sim n_pulses with print_s", "edc_388.toml", ["simulation.n_pulses=100"], "simulation.print_s"),
    ("sim substeps zero", "edc_388.toml", ["simulation.substeps=0"], "simulation.substeps"),
    ("sim substeps huge", "edc_388.toml", ["simulation.substeps=5000"], "simulation.substeps"),
    ("sim dtype", "edc_388.toml", ['simulation.dtype="float16"'], "simulation.dtype: must be one of"),
    ("sim title as table", "edc_388.toml", ["title={a=1}"], "title: must be a string"),
    ("sim seed as string", "edc_388.toml", ['seed="one"'], "seed"),
    ("sim unknown top-level", "edc_388.toml", ["bogus=1"], "bogus: unknown key"),
    ("sim kind unknown", "edc_388.toml", ['kind="linearr"'], "kind: must be one of"),
    ("sim nip beyond pitch", "edc_388.toml",
     ["disturbance.sheets=[{pages_per_min=80.0, torque_Nm=2e-3, nip_length_rad=400.0}]"],
     "disturbance.sheets[0]"),
    ("sim sine without freq", "edc_388.toml", ["disturbance.sine=[{amplitude_Nm=1e-3}]"],
     "disturbance.sine[0].freq_rad_per_rad"),
    ("sim sheets not tables", "edc_388.toml", ["disturbance.sheets=3"], "disturbance.sheets"),
    ("sim limits negative", "edc_388.toml", ["limits.max_steps=-1"], "limits.max_steps: must be > 0"),
    ("sim limits unknown", "edc_388.toml", ["limits.max_memory=1"], "limits.max_memory: unknown key"),
    ("sim over a tight step limit", "edc_388.toml", ["limits.max_steps=1000"], "simulation.print_s"),
    ("sim over a tight trace limit", "edc_388.toml", ["limits.max_trace_GiB=1e-9"], "simulation.print_s"),
    ("sim set without equals", "edc_388.toml", ["simulation.print_s"], "--set"),
    ("sim set into a value", "edc_388.toml", ["title.x=1"], "title: is not a table"),
    ("sim top-level typo", "edc_388.toml", ["motr.ppr=1"], "motr: unknown key (did you mean motor?)"),
    ("sim delay_s and delay_fraction", "edc_388.toml", ["controller.delay_fraction=0.1", "controller.delay_s=1e-4"],
     "controller.delay_fraction: give either delay_s or delay_fraction"),
    ("sim delay fraction 1", "edc_388.toml", ["controller.delay_fraction=1.0"],
     "controller.delay_fraction: must be < 1"),
    ("sim voltage limit zero", "edc_388.toml", ["controller.voltage_limit_V=0"],
     "controller.voltage_limit_V: must be > 0"),
    ("sim negative inductance", "edc_388.toml", ["motor.inductance_H=-1e-3"], "motor.inductance_H: must be > 0"),
    ("sim timer beyond period", "edc_388.toml", ["encoder.timer_resolution_s=1.0"], "encoder.timer_resolution_s"),
    ("sim window speed", "edc_388.toml", ["simulation.window_speed_rad_s=300.0"], "simulation.window_speed_rad_s"),
    # issue 20's acceptance examples (tests/test_timing_config.py has every timing error)
    ("sim negative execution time", "edc_388.toml", ["controller.timing.execution_time_s=-1e-5"],
     "controller.timing.execution_time_s: must be >= 0"),
    ("sim task set over-utilised", "edc_388.toml",
     ["processor.tasks=[{period_s=1e-3, execution_time_s=9.99e-4, priority=0}]",
      "controller.timing.execution_time_s=1e-4"], "processor.tasks: the task-set utilisation is 1.005 > 1"),
    ("sim fixed delay beyond the pulse period", "edc_388.toml",
     ['controller.timing.policy="fixed"', "controller.timing.fixed_delay_s=0.02"],
     "controller.timing.fixed_delay_s: 0.02 s is beyond the update period"),
    # --- compare
    ("compare sample period zero", "paper_comparison.toml", ["baseline.sample_period_s=0"], "baseline.sample_period_s"),
    ("compare sample period 1 ns", "paper_comparison.toml", ["baseline.sample_period_s=1e-9"],
     "baseline.sample_period_s"),
    ("compare huge print_s", "paper_comparison.toml", ["simulation.print_s=1e8"], "simulation.print_s"),
    ("compare baseline ppr", "paper_comparison.toml", ["baseline.ppr=0"], "baseline.ppr"),
    ("compare baseline unknown", "paper_comparison.toml", ["baseline.typo=1"], "baseline.typo: unknown key"),
    ("compare n_pulses", "paper_comparison.toml", ["simulation.n_pulses=100"], "simulation.n_pulses"),
    ("compare title as list", "paper_comparison.toml", ["title=[1]"], "title: must be a string"),
    ("compare baseline delay fraction", "paper_comparison.toml", ["baseline.delay_fraction=1.5"],
     "baseline.delay_fraction: must be < 1"),
    ("compare baseline delay beyond T_s", "paper_comparison.toml", ["baseline.delay_s=0.004"], "baseline.delay_s"),
    ("compare baseline voltage limit", "paper_comparison.toml", ["baseline.voltage_limit_V=-1"],
     "baseline.voltage_limit_V: must be > 0"),
    ("compare baseline unstable", "paper_comparison.toml", ["baseline.kd_V_s_per_rad=10.0"],
     "baseline.kd_V_s_per_rad: the PD does not stabilise"),
    # --- cpu-load
    ("cpu empty speeds", "cpu_load.toml", ["cpu_load.speeds_rad_s=[]"], "cpu_load.speeds_rad_s"),
    ("cpu negative speed", "cpu_load.toml", ["cpu_load.speeds_rad_s=[-1.0]"], "cpu_load.speeds_rad_s"),
    ("cpu huge print_s", "cpu_load.toml", ["simulation.print_s=1e8"], "simulation.print_s"),
    ("cpu controller type", "cpu_load.toml", ['controller.type="X"'], "controller.type: must be one of"),
    ("cpu old edc table", "cpu_load.toml", ["cpu_load.edc.kp=1.0"], "cpu_load.edc: unknown key"),
    ("cpu rate source", "cpu_load.toml", ['cpu_load.rate_source="guess"'], "cpu_load.rate_source"),
    ("cpu title as table", "cpu_load.toml", ["title={a=1}"], "title: must be a string"),
    # --- delay-sweep
    ("delay fraction > 1", "delay_sweep.toml", ["delay_sweep.delay_fractions=[1.5]"], "delay_sweep.delay_fractions"),
    ("delay huge print_s", "delay_sweep.toml", ["simulation.print_s=1e8"], "simulation.print_s"),
    ("delay zero speed", "delay_sweep.toml", ["delay_sweep.speeds_rad_s=[0.0]"], "delay_sweep.speeds_rad_s"),
    ("delay unknown", "delay_sweep.toml", ["delay_sweep.typo=1"], "delay_sweep.typo: unknown key"),
    # --- pwm
    ("pwm zero frequency", "pwm.toml", ["pwm.f_pwm_Hz=[0.0]"], "pwm.f_pwm_Hz"),
    ("pwm mode", "pwm.toml", ['pwm.modes=["tripolar"]'], "pwm.modes"),
    ("pwm huge print_s", "pwm.toml", ["simulation.print_s=1e8"], "simulation.print_s"),
    ("pwm negative inductance", "pwm.toml", ["motor.inductance_H=-1.0"], "motor.inductance_H"),
    ("pwm zero supply", "pwm.toml", ["pwm.supply_V=0"], "pwm.supply_V"),
    ("pwm title as table", "pwm.toml", ["title={a=1}"], "title: must be a string"),
    # --- encoder-errors
    ("encoder ppr zero", "encoder_errors.toml", ["encoder_errors.pprs=[0]"], "encoder_errors.pprs"),
    ("encoder huge print_s", "encoder_errors.toml", ["simulation.print_s=1e8"], "simulation.print_s"),
    ("encoder slot error too big", "encoder_errors.toml", ["encoder_errors.slot_error_rms_rad=10.0"],
     "encoder_errors.slot_error_rms_rad"),
    ("encoder missed probability", "encoder_errors.toml", ["encoder_errors.missed_pulse_probability=2.0"],
     "encoder_errors.missed_pulse_probability"),
    # --- linear
    ("linear negative speed", "linear_paper.toml", ["linear.speeds_rad_s=[-200.0]"], "linear.speeds_rad_s"),
    ("linear zero gains", "linear_paper.toml", ["linear.n_gains=0"], "linear.n_gains"),
    ("linear freq unit", "linear_paper.toml", ['linear.freq_unit="hz"'], "linear.freq_unit"),
    ("linear title as table", "linear_paper.toml", ["title={a=1}"], "title: must be a string"),
    # --- montecarlo
    ("mc zero scenarios", "robustness_smoke.toml", ["montecarlo.n_scenarios=0"], "montecarlo.n_scenarios"),
    ("mc huge print_s", "robustness_smoke.toml", ["simulation.print_s=1e7"], "simulation.print_s"),
    ("mc absurd speed grid", "robustness_smoke.toml",
     ['reference.speed_rad_s={distribution="grid", values=[1e9]}'], "reference.speed_rad_s"),
    ("mc sample period 1 ns", "robustness_smoke.toml", ["baseline.sample_period_s=1e-9"],
     "baseline.sample_period_s"),
    ("mc sample period 1 us", "robustness_smoke.toml", ["baseline.sample_period_s=1e-6"],
     "baseline.sample_period_s"),
    ("mc support beyond the bounds", "robustness_smoke.toml",
     ['motor.inertia_kgm2={distribution="uniform", min=-1e-5, max=1e-4}'], "motor.inertia_kgm2"),
    ("mc loguniform from zero", "robustness_smoke.toml",
     ['motor.inductance_H={distribution="loguniform", min=0.0, max=1e-3}'], "motor.inductance_H"),
    ("mc unknown distribution", "robustness_smoke.toml",
     ['controller.kd={distribution="gauss", mean=12.0, std=1.0}'], "controller.kd.distribution"),
    ("mc old motor table", "robustness_smoke.toml", ["montecarlo.motor.inertia_kgm2=1e-4"],
     "montecarlo.motor: unknown key"),
    ("mc controller", "robustness_smoke.toml", ['montecarlo.controllers=["PID"]'], "montecarlo.controllers"),
    ("mc chunk size zero", "robustness_smoke.toml", ["montecarlo.chunk_size=0"], "montecarlo.chunk_size"),
    ("mc title as table", "robustness_smoke.toml", ["title={a=1}"], "title: must be a string"),
    # --- tune / worstcase
    ("tune negative steps", "tuning.toml", ["tuning.steps=-1"], "tuning.steps"),
    ("tune unknown", "tuning.toml", ["tuning.typo=1"], "tuning.typo: unknown key"),
    ("tune too many steps", "tuning.toml",
     ["tuning.steps=100000", "tuning.n_train=1000", "montecarlo.n_scenarios=100000"], "tuning.steps"),
    ("worstcase too many steps", "worstcase.toml", ["worstcase.steps=100000", "worstcase.k=1000"],
     "worstcase.steps"),
    ("worstcase zero k", "worstcase.toml", ["worstcase.k=0"], "worstcase.k"),
    ("worstcase search", "worstcase.toml", ['worstcase.search=["nothing"]'], "worstcase.search"),
    # --- paper
    ("paper no sections", "paper.toml", ["section=[]"], "section"),
    ("paper section missing file", "paper.toml", ['section=[{name="x", config="missing.toml"}]'], "section[0].config"),
    ("paper section name", "paper.toml", ['section=[{name="a b", config="edc_388.toml"}]'], "section[0].name"),
    ("paper section of bad kind", "paper.toml", ['section=[{name="p", config="paper.toml"}]'], "section[0].config"),
]

if (EXP / "timing.toml").exists():  # kind "timing" (issue 20), where its branch is merged
    SET_CASES += [
        ("timing unknown top-level", "timing.toml", ["bogus=1"], "bogus: unknown key"),
        ("timing negative spread", "timing.toml", ["controller.timing.execution_spread_s=-1e-5"],
         "controller.timing.execution_spread_s: must be >= 0"),
    ]

if (EXP / "startup.toml").exists():  # kinds "startup" and "speed-profile" (issue 21)
    SET_CASES += [
        ("startup unknown key", "startup.toml", ["startup.bogus=1"], "startup.bogus: unknown key"),
        ("startup not from standstill", "startup.toml", ["reference.speeds_rad_s=[100.0, 388.0]"],
         "reference.speeds_rad_s"),
        ("speed-profile unknown key", "speed_profile.toml", ["speed_profile.bogus=1"],
         "speed_profile.bogus: unknown key"),
        ("speed-profile from standstill", "speed_profile.toml", ["reference.speeds_rad_s=[0.0, 388.0, 500.0]"],
         "reference.speeds_rad_s"),
    ]

# (case id, file name, file bytes, extra CLI arguments, expected text). "{tmp}" is the case's folder.
FILE_CASES = [
    ("file not UTF-8", "cfg.toml", b'kind = "simulate"\ntitle = "caf\xe9"\n', [], "not valid UTF-8"),
    ("file TOML syntax", "cfg.toml", b'kind = "simulate"\n[motor\n', [], "TOML syntax error"),
    ("file missing", None, b"", [], "config file not found"),
    ("file is a folder", "dir.toml", None, [], "cannot be read"),
    ("paper section not UTF-8", "paper.toml",
     b'kind = "paper"\n[[section]]\nname = "s"\nconfig = "bad.toml"\n', [], "section[0].config"),
    ("out is a file", "cfg.toml", (EXP / "edc_388.toml").read_bytes(), ["--out", "{tmp}/afile"], "--out"),
    ("out under a file", "cfg.toml", (EXP / "edc_388.toml").read_bytes(), ["--out", "{tmp}/afile/sub"], "--out"),
    ("out in /proc", "cfg.toml", (EXP / "edc_388.toml").read_bytes(), ["--out", "/proc/edcjax-out"], "--out"),
    ("set with unencodable bytes", "cfg.toml", (EXP / "edc_388.toml").read_bytes(),
     ["--set", "title=caf\udce9"], "title"),
    ("kind command mismatch", "cfg.toml", (EXP / "edc_388.toml").read_bytes(), ["@linear"], "kind"),
]

RUNNER = r'''
import contextlib, io, json, sys, time

class _NoJax:
    """Refuse to import JAX: reaching it means validation let a bad config through."""
    def find_spec(self, name, path=None, target=None):
        if name == "jax" or name.startswith("jax.") or name == "jaxlib" or name.startswith("jaxlib."):
            raise ImportError("JAX_IMPORT_REFUSED")
        return None

sys.meta_path.insert(0, _NoJax())
from edcjax.cli import main

cases = json.loads(sys.stdin.read())
out = []
for case in cases:
    err = io.StringIO()
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(case["argv"])
    except SystemExit as exc:
        rc = exc.code
    except ImportError as exc:
        rc = "reached JAX" if "JAX_IMPORT_REFUSED" in str(exc) else f"ImportError: {exc}"
    except BaseException as exc:
        rc = f"{type(exc).__name__}: {exc}"
    out.append({"id": case["id"], "rc": rc, "stderr": err.getvalue(), "s": time.perf_counter() - t0})
out.append({"jax_imported": any(m == "jax" or m.startswith("jax.") for m in sys.modules)})
print(json.dumps(out))
'''


def _cases(tmp: Path) -> list[dict]:
    cases = []
    for cid, base, sets, expected in SET_CASES:
        argv = ["run", str(EXP / base), "--out", str(tmp / "out")]
        for s in sets:
            argv += ["--set", s]
        cases.append({"id": cid, "argv": argv, "expected": expected})
    for i, (cid, name, data, extra, expected) in enumerate(FILE_CASES):
        d = tmp / f"file{i}"
        d.mkdir()
        (d / "afile").write_bytes(b"x")
        (d / "bad.toml").write_bytes(b'kind = "simulate"\ntitle = "\xff\xfe"\n')
        if name is None:
            path = d / "missing.toml"
        elif data is None:
            path = d / name
            path.mkdir()
        else:
            path = d / name
            path.write_bytes(data)
        args = [a.replace("{tmp}", str(d)) for a in extra]
        command = "run"
        if args and args[0].startswith("@"):
            command, args = args[0][1:], args[1:]
        if "--out" not in args:
            args += ["--out", str(d / "out")]
        cases.append({"id": cid, "argv": [command, str(path), *args], "expected": expected})
    return cases


@pytest.fixture(scope="module")
def answers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad_configs")
    cases = _cases(tmp)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    proc = subprocess.run([sys.executable, "-c", RUNNER], input=json.dumps(cases, ensure_ascii=True),
                          capture_output=True, text=True, cwd=str(tmp), env=env, timeout=600,
                          errors="surrogateescape")
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    return {c["id"]: c for c in cases}, {r["id"]: r for r in results[:-1]}, results[-1]


def test_at_least_sixty_cases_over_every_kind():
    from edcjax.jobs import KINDS

    assert len(SET_CASES) + len(FILE_CASES) >= 60
    bases = {base for _, base, _, _ in SET_CASES}
    kinds = set()
    import tomllib

    for base in bases:
        kinds.add(tomllib.loads((EXP / base).read_text())["kind"])
    assert kinds == set(KINDS), sorted(set(KINDS) - kinds)


ALL_IDS = [c[0] for c in SET_CASES] + [c[0] for c in FILE_CASES]


@pytest.mark.parametrize("cid", ALL_IDS)
def test_bad_config_is_one_line_exit_2_naming_the_key(answers, cid):
    cases, results, _ = answers
    case, res = cases[cid], results[cid]
    assert res["rc"] == 2, f"{cid}: rc = {res['rc']!r}, stderr = {res['stderr']!r}"
    lines = res["stderr"].strip().splitlines()
    assert len(lines) == 1, f"{cid}: {res['stderr']!r}"
    assert lines[0].startswith("edcjax: error: "), lines[0]
    assert case["expected"] in lines[0], f"{cid}: expected {case['expected']!r} in {lines[0]!r}"
    assert "Traceback" not in res["stderr"]
    assert res["s"] < 1.0, f"{cid}: answered in {res['s']:.2f} s"


def test_nothing_was_compiled(answers):
    """No case imported JAX (so none compiled anything), the whole run included."""
    _, _, tail = answers
    assert tail["jax_imported"] is False
