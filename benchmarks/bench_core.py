"""Core benchmark: scenario-pulse-steps per second of the spatial EDC loop vs the scipy reference.

A script, not a timed test. Usage::

    python benchmarks/bench_core.py [--n 10000] [--pulses 600] [--substeps 6] [--ref-sample 4]

It builds N random paper-like scenarios (speeds 200–500 rad/s, mean load, a component at
8.0e-3 rad^-1, sheets at 80 pages/min, ±20 % inertia), runs them through the JAX loop
(float64 and float32; compile time and the median of 3 steady-state runs) and a subsample
through the scipy reference (edcjax.reference), and prints both rates, their ratio, and the
JAX path's accuracy against scipy on the subsample. Ratios are measured in the same run.

On a CPU it exposes one XLA host device per core (XLA_FLAGS) unless XLA_FLAGS is set.
"""

from __future__ import annotations

import argparse
import json
import os
import time

if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import edcjax  # noqa: E402
from edcjax.reference import simulate_reference  # noqa: E402


def random_specs(n: int, seed: int, pulses: int, substeps: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    specs = []
    for _ in range(n):
        speed = float(rng.uniform(200, 500))
        pitch = speed * 60 / 80
        specs.append({
            "motor": {"inertia_kgm2": 1.83e-4 * float(rng.uniform(0.8, 1.2)),
                      "torque_constant_Nm_per_A": 0.028, "resistance_ohm": 1.0, "damping_Nms_per_rad": 3e-5},
            "encoder": {"ppr": 1},
            "reference": {"speed_rad_s": speed},
            "controller": {"type": "Hc2", "kp": 1.0, "kd": 12.0, "feedforward_gain_V_s_per_rad": 0.029071},
            "disturbance": {
                "load_Nm": float(rng.uniform(0, 2e-3)),
                "sine": [{"amplitude_Nm": float(rng.uniform(0, 1e-3)), "freq_rad_per_rad": 8e-3,
                          "phase_rad": float(rng.uniform(0, 2 * np.pi))}],
                "sheets": [{"pages_per_min": 80.0, "torque_Nm": float(rng.uniform(0, 3e-3)),
                            "nip_length_rad": 0.5 * pitch, "entry_width_rad": 6.3, "exit_width_rad": 6.3,
                            "first_sheet_rad": float(rng.uniform(0, 50)), "edge_shape": "quintic"}],
            },
            "simulation": {"n_pulses": pulses, "settle_pulses": pulses // 6, "substeps": substeps},
        })
    return specs


def timed(fn, repeats=3):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return out, first, float(np.median(runs))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--pulses", type=int, default=600)
    ap.add_argument("--substeps", type=int, default=6)  # ≤ 1e-6 rad vs scipy on this set
    ap.add_argument("--ref-sample", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = ap.parse_args()

    specs = random_specs(args.n, args.seed, args.pulses, args.substeps)
    batch = edcjax.stack([edcjax.Scenario.from_spec(s) for s in specs])
    settle = args.pulses // 6
    steps = args.n * args.pulses
    results = {"n": args.n, "pulses": args.pulses, "substeps": args.substeps,
               "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count()}

    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        b = batch.astype(dtype)
        res, first, steady = timed(lambda: edcjax.simulate(
            b, n_pulses=args.pulses, settle_pulses=settle, substeps=args.substeps, trace=False))
        results[name] = {"compile_and_first_run_s": first, "steady_s": steady,
                         "pulse_steps_per_s": steps / steady, "scenarios_per_s": args.n / steady,
                         "deviation_rad": np.asarray(res.summary.deviation_rad, dtype=np.float64)}
        print(f"JAX {name}: first call {first:.2f} s, steady {steady:.3f} s, "
              f"{steps / steady:.3g} pulse-steps/s, {args.n / steady:.3g} scenarios/s")

    # scipy reference on a subsample of the same scenarios.
    idx = np.linspace(0, args.n - 1, args.ref_sample).astype(int)
    t0 = time.perf_counter()
    refs = [simulate_reference(specs[i]) for i in idx]
    ref_s = time.perf_counter() - t0
    ref_rate = args.ref_sample * args.pulses / ref_s
    sub = edcjax.simulate(edcjax.stack([edcjax.Scenario.from_spec(specs[i]) for i in idx]),
                          n_pulses=args.pulses, settle_pulses=settle, substeps=args.substeps)
    pos_err = max(float(np.max(np.abs(np.asarray(sub.trace.position_error_rad[j]) - r.position_error_rad)))
                  for j, r in enumerate(refs))
    t_err = max(float(np.max(np.abs(np.asarray(sub.trace.t_s[j]) - r.t_s))) for j, r in enumerate(refs))
    dev_err = max(abs(float(results["float64"]["deviation_rad"][i]) - r.deviation_rad) for i, r in zip(idx, refs))
    f32_err = float(np.max(np.abs(results["float32"]["deviation_rad"] - results["float64"]["deviation_rad"])))
    results["scipy"] = {"scenarios": int(args.ref_sample), "wall_s": ref_s, "pulse_steps_per_s": ref_rate}
    results["ratio_float64_vs_scipy"] = results["float64"]["pulse_steps_per_s"] / ref_rate
    results["accuracy"] = {"max_abs_position_error_rad": pos_err, "max_abs_pulse_time_s": t_err,
                           "max_abs_deviation_rad": dev_err, "float32_vs_float64_deviation_rad": f32_err}
    print(f"scipy reference: {args.ref_sample} scenarios in {ref_s:.2f} s, {ref_rate:.3g} pulse-steps/s")
    print(f"ratio JAX float64 / scipy: {results['ratio_float64_vs_scipy']:.0f}x")
    print(f"accuracy vs scipy (float64, subsample): position {pos_err:.2e} rad, pulse time {t_err:.2e} s, "
          f"deviation {dev_err:.2e} rad; float32 vs float64 deviation {f32_err:.2e} rad")
    if args.json:
        for name in ("float64", "float32"):
            results[name].pop("deviation_rad")
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
