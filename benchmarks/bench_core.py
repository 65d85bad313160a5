"""Core benchmark: scenario-pulse-steps per second of the spatial EDC loop vs the scipy reference.

A script, not a timed test. Usage::

    python benchmarks/bench_core.py [--n 10000] [--pulses 600] [--substeps 6] [--ref-sample 4]

It builds N random paper-like scenarios (speeds 200–500 rad/s, mean load, a component at
8.0e-3 rad^-1, sheets at 80 pages/min, ±20 % inertia), runs them through the JAX loop
(float64 and float32; compile time and the median of 3 steady-state runs) and a subsample
through the scipy reference (edcjax.reference), and prints both rates, their ratio, and the
JAX path's accuracy against scipy on the subsample. Ratios are measured in the same run.

On a CPU it exposes one XLA host device per core, and the 512-bit vector width on an
AVX-512 CPU (:func:`default_xla_flags`), unless XLA_FLAGS is set.

The module is also the scenario set of the benchmark suite (``benchmarks/suite.py``):
:func:`random_specs` draws the spec dicts and :func:`batch_from_specs` turns them into one
batched :class:`edcjax.Scenario` (vectorised; the same leaves as stacking
``edcjax.scenario_from_spec`` per spec, which takes minutes at 100,000 scenarios). Importing
it sets no environment variable and imports neither jax nor edcjax.

The batches run through :func:`edcjax.simulate_batch` with the :class:`edcjax.EventDriven`
loop (summaries only): on a CPU it cuts a large batch into cache-sized blocks and shards each
over the host devices, as the 0.1 ``simulate`` did by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

#: the controller, feed-forward and edge shape of every scenario of the set
FEEDFORWARD_GAIN_V_S_PER_RAD = 0.029071
EDGE_SHAPE = "quintic"


def random_specs(n: int, seed: int, pulses: int, substeps: int) -> list[dict]:
    """``n`` paper-like scenario specs (the spec dict of :func:`edcjax.scenario_from_spec` and
    :func:`edcjax.reference.simulate_reference`). Prefix-stable: the first m specs of
    ``random_specs(n, seed, ...)`` are ``random_specs(m, seed, ...)``."""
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
            "controller": {"type": "Hc2", "kp": 1.0, "kd": 12.0,
                           "feedforward_gain_V_s_per_rad": FEEDFORWARD_GAIN_V_S_PER_RAD},
            "disturbance": {
                "load_Nm": float(rng.uniform(0, 2e-3)),
                "sine": [{"amplitude_Nm": float(rng.uniform(0, 1e-3)), "freq_rad_per_rad": 8e-3,
                          "phase_rad": float(rng.uniform(0, 2 * np.pi))}],
                "sheets": [{"pages_per_min": 80.0, "torque_Nm": float(rng.uniform(0, 3e-3)),
                            "nip_length_rad": 0.5 * pitch, "entry_width_rad": 6.3, "exit_width_rad": 6.3,
                            "first_sheet_rad": float(rng.uniform(0, 50)), "edge_shape": EDGE_SHAPE}],
            },
            "simulation": {"n_pulses": pulses, "settle_pulses": pulses // 6, "substeps": substeps},
        })
    return specs


def batch_from_specs(specs: list[dict]):
    """One batched :class:`edcjax.Scenario` (leading axis = len(specs)) of :func:`random_specs`
    specs, built column-wise in numpy.

    The leaves equal ``edcjax.stack([scenario_from_spec(s) for s in specs])`` (checked in
    tests/test_bench_suite.py); only the structure :func:`random_specs` produces is accepted
    (H_c2, 1 PPR, one sine, one sheet train, default unit/sign conventions, explicit K_ff).
    """
    import jax.numpy as jnp

    from edcjax.controllers import ScheduledPD
    from edcjax.disturbances import Disturbance, SheetTrain, Sinusoids
    from edcjax.motor import MotorParams
    from edcjax.scenario import ConstantSpeed, Encoder, Plant, Scenario

    if not specs:
        raise ValueError("batch_from_specs needs at least one spec")
    for s in specs:
        c, d = s["controller"], s["disturbance"]
        if (c.get("type") != "Hc2" or s.get("encoder", {}).get("ppr", 1) != 1
                or len(d["sine"]) != 1 or len(d["sheets"]) != 1
                or d["sheets"][0].get("edge_shape", "quintic") != EDGE_SHAPE
                or any(k in c for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign"))
                or "feedforward_gain_V_s_per_rad" not in c
                or "initial_speed_rad_s" in s.get("simulation", {})):
            raise ValueError("batch_from_specs takes random_specs() specs only; "
                             "use edcjax.stack([edcjax.scenario_from_spec(s) ...]) for others")

    def col(get):
        return jnp.asarray(np.array([float(get(s)) for s in specs], dtype=np.float64))

    def col2(get):
        return col(get)[:, None]

    speed = col(lambda s: s["reference"]["speed_rad_s"])
    motor = MotorParams(
        inertia_kgm2=col(lambda s: s["motor"]["inertia_kgm2"]),
        torque_constant_Nm_per_A=col(lambda s: s["motor"]["torque_constant_Nm_per_A"]),
        resistance_ohm=col(lambda s: s["motor"]["resistance_ohm"]),
        damping_Nms_per_rad=col(lambda s: s["motor"]["damping_Nms_per_rad"]),
    )
    n = len(specs)
    controller = ScheduledPD(
        kp=col(lambda s: s["controller"]["kp"]), kd=col(lambda s: s["controller"]["kd"]),
        gain_exponent=jnp.full((n,), 2.0, jnp.float64), kd_exponent=jnp.full((n,), 1.0, jnp.float64),
        feedforward_gain_V_s_per_rad=col(lambda s: s["controller"]["feedforward_gain_V_s_per_rad"]))
    sine = lambda key: col2(lambda s: s["disturbance"]["sine"][0].get(key, 0.0))
    sheet = lambda get: col2(lambda s: get(s["disturbance"]["sheets"][0]))
    disturbance = Disturbance(
        load_Nm=col(lambda s: s["disturbance"]["load_Nm"]),
        sines=Sinusoids(sine("amplitude_Nm"), sine("freq_rad_per_rad"), sine("phase_rad")),
        sheets=SheetTrain(
            torque_Nm=sheet(lambda h: h["torque_Nm"]),
            pitch_rad=speed[:, None] * 60.0 / sheet(lambda h: h["pages_per_min"]),
            nip_length_rad=sheet(lambda h: h["nip_length_rad"]),
            entry_width_rad=sheet(lambda h: h["entry_width_rad"]),
            exit_width_rad=sheet(lambda h: h["exit_width_rad"]),
            first_sheet_rad=sheet(lambda h: h.get("first_sheet_rad", 0.0)),
            edge_shape=(EDGE_SHAPE,),
        ),
    )
    return Scenario(
        plant=Plant(motor=motor, initial_speed_rad_s=speed), encoder=Encoder(ppr=1),
        controller=controller, disturbance=disturbance, reference=ConstantSpeed(speed),
    )


def default_xla_flags(devices: int | None = None) -> str:
    """The XLA_FLAGS the benchmarks set when the user has set none: one XLA host device per
    core, and on a CPU with AVX-512 the 512-bit vector width (XLA:CPU prefers 256 bits;
    512 measured +8 % on the EDC loop of this set, 2-core Xeon). Both are plain XLA
    options a user sets the same way; the suite records them in bench.json."""
    flags = f"--xla_force_host_platform_device_count={devices or os.cpu_count() or 1}"
    try:
        with open("/proc/cpuinfo") as fh:
            if " avx512f" in fh.read():
                flags += " --xla_cpu_prefer_vector_width=512"
    except OSError:
        pass
    return flags


def timed(fn, repeats=3):
    import jax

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

    if "XLA_FLAGS" not in os.environ:  # before jax is first imported
        os.environ["XLA_FLAGS"] = default_xla_flags()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's edcjax
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import edcjax
    from edcjax.reference import simulate_reference

    specs = random_specs(args.n, args.seed, args.pulses, args.substeps)
    batch = batch_from_specs(specs)
    settle = args.pulses // 6
    steps = args.n * args.pulses
    results = {"n": args.n, "pulses": args.pulses, "substeps": args.substeps,
               "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count()}

    loop = edcjax.EventDriven(substeps=args.substeps)
    window = edcjax.Window.of(args.pulses, settle)
    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        b = batch.astype(dtype)
        # simulate_batch: cache-sized, sharded blocks on a CPU (what the 0.1 simulate did)
        res, first, steady = timed(lambda b=b: edcjax.simulate_batch(
            b, loop, window, saveat=edcjax.SaveAt(trace=False)))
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
    sub = edcjax.simulate(batch_from_specs([specs[i] for i in idx]), loop, window)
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
