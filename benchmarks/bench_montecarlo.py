"""Monte Carlo sweep throughput against the bare simulator on one chunk.

A script, not a timed test. Usage::

    python benchmarks/bench_montecarlo.py [--n 100000] [--chunk 1024] [--devices 2]
        [--sines 32] [--controllers Hc2] [--dtype float64] [--repeats 3] [--json out.json]

The space: H_c2 at 388 rad/s (1 PPR), 2 s of settling and 5 s of printing (433 pulses,
4 RK4 sub-steps), ±10 % inertia and resistance, a uniform mean load, a random spectrum of
``--sines`` sinusoids (a peak at 8.0e-3 rad⁻¹ plus 1/f) and random sheets at 80
pages/min. It reports

- the **bare** rate: the core simulator alone (:func:`bare_simulate`, i.e.
  :func:`edcjax.simulate` on the sweep's shapes and shardings) on one pre-generated chunk,
  dispatched back to back as the sweep dispatches its chunks (up to 40 times, one wait at
  the end). Counted per real scenario (the chunk's padding is overhead the sweep pays too),
  in scenarios per second;
- the **sweep**: :func:`edcjax.montecarlo.run_sweep` over all ``--n`` scenarios
  (generation on the device, chunking, sharding, per-chunk Parquet files, table
  collection), wall time and scenarios per second. It runs ``--repeats`` times (default 3),
  each between two bare measurements; each sweep's ratio uses the mean of the two around
  it, because the machine may be shared and its speed drifts, and the reported figure is
  the median sweep;
- the peak resident memory of the process (``resource.getrusage``).

On a CPU it exposes one XLA host device per core (``--devices``, default ``os.cpu_count()``),
with ``bench_core.default_xla_flags``, unless ``XLA_FLAGS`` is already set.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

# Benchmark the checkout this script lives in, whatever edcjax is installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="scenarios in the sweep")
    ap.add_argument("--chunk", type=int, default=1024, help="chunk_size")
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1,
                    help="XLA host devices (ignored if XLA_FLAGS is set)")
    ap.add_argument("--sines", type=int, default=32, help="sinusoids of the random spectrum")
    ap.add_argument("--substeps", type=int, default=4)
    ap.add_argument("--controllers", default="Hc2", help="comma-separated, e.g. Hc2,baseline")
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--out", default=None, help="sweep directory (default: a temporary one)")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("--repeats", type=int, default=3,
                    help="sweeps, each between two bare measurements (the ratio is their median)")
    return ap.parse_args()


def space_config(n: int, chunk: int, sines: int, substeps: int, controllers, dtype: str) -> dict:
    """The benchmark's config in the shared scenario schema (issue 19): the sweep's own keys
    in ``[montecarlo]``, the random leaves in the scenario tables."""
    return {
        "montecarlo": {"n_scenarios": n, "seed": 2024, "chunk_size": chunk, "worst_k": 0,
                       "controllers": controllers, "progress": sys.stderr.isatty(),
                       "window_speed_rad_s": 388.0},
        "reference": {"speed_rad_s": 388.0},
        "simulation": {"settle_s": 2.0, "print_s": 5.0, "dtype": dtype, "substeps": substeps},
        "motor": {"inertia_kgm2": {"distribution": "uniform", "pct": 10.0, "nominal": 1.83e-4},
                  "resistance_ohm": {"distribution": "uniform", "pct": 10.0, "nominal": 1.0}},
        "disturbance": {
            "load_Nm": {"distribution": "uniform", "min": 0.0, "max": 2.0e-3},
            "spectrum": {"n_sines": sines, "freq_min_rad_per_rad": 1.0e-3, "freq_max_rad_per_rad": 5.0e-2,
                         "component": [
                             {"shape": "peak", "center_rad_per_rad": 8.0e-3, "width_rad_per_rad": 2.0e-3,
                              "rms_Nm": 3.0e-4},
                             {"shape": "power_law", "exponent": 1.0, "freq_lo_rad_per_rad": 1.0e-3,
                              "freq_hi_rad_per_rad": 5.0e-2, "rms_Nm": 1.0e-4}]},
            "sheets": [{"pages_per_min": 80.0,
                        "torque_Nm": {"distribution": "uniform", "min": 1.0e-3, "max": 3.0e-3},
                        "first_sheet_rad": {"distribution": "uniform", "min": 0.0, "max": 100.0},
                        "nip_length_rad": 140.0, "entry_width_rad": 6.3, "exit_width_rad": 6.3}]},
    }


def bare_simulate(space, sc, controller: str, trace: bool = False, group: int = 0):
    """One padded batch of ``controller`` through the public simulator (dispatched
    asynchronously), with the loop and window the sweep's chunk program uses
    (``space.loop``, ``space.window``; ``edcjax.montecarlo.sweep._simulate_core``): the bare
    rate's reference. The EDC batch goes through :func:`edcjax.simulate_batch` (sharded, in
    cache-sized blocks on a CPU, as the 0.1 ``simulate`` ran it); the baseline is sharded
    once and run as one :func:`edcjax.simulate` call (as the 0.1 ``simulate_timedriven``)."""
    from edcjax import SaveAt, simulate, simulate_batch
    from edcjax.sharding import shard_batch

    loop, window = space.loop(controller, group), space.window(controller, group)
    saveat = SaveAt(trace=bool(trace))
    if controller == "baseline":
        sc, _ = shard_batch(sc, sc.batch_shape[0])
        return simulate(sc, loop, window, saveat=saveat)
    return simulate_batch(sc, loop, window, saveat=saveat)


def main() -> None:
    args = _args()
    if "XLA_FLAGS" not in os.environ:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_core import default_xla_flags

        os.environ["XLA_FLAGS"] = default_xla_flags(args.devices)
    import jax

    jax.config.update("jax_enable_x64", True)

    from edcjax import montecarlo as mc
    from edcjax.montecarlo import sampling

    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    space = mc.MonteCarloSpace.from_config(
        space_config(args.n, args.chunk, args.sines, args.substeps, controllers, args.dtype))
    (n_pulses, settle), _ = space.windows()

    # --- bare simulate on one chunk (before and after the sweep: the machine is shared) --
    # The chunk exactly as the sweep generates it (same shapes and shardings, so the sweep
    # reuses these compiled programs and its time is all execution).
    ids = mc.chunk_ids(space, 0)
    ids_dev = sampling._device_ids(sampling._pad_ids(ids, sampling._padded_size(ids.size,
                                                                                space.chunk_size)))
    _, chunk_sc = sampling._generator(space, space.row_keys)(ids_dev)

    def bare_rates(n_chunks=None):
        """The core simulator alone, pipelined as the sweep is: the same pre-generated chunk
        dispatched back to back ``n_chunks`` times (asynchronously), then one wait."""
        n_chunks = n_chunks or min(space.n_chunks, 40)
        out = {}
        for (name, g), sc in chunk_sc.items():
            t0 = time.perf_counter()
            jax.block_until_ready(bare_simulate(space, sc, name, group=g))
            first_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(n_chunks):
                r = bare_simulate(space, sc, name, group=g)
            jax.block_until_ready(r)
            per_chunk = (time.perf_counter() - t0) / n_chunks
            batch = int(sc.batch_shape[0])
            out[name] = {"batch": batch, "first_call_s": first_s, "per_chunk_s": per_chunk,
                         "chunks_timed": n_chunks, "scenarios_per_s": space.chunk_size / per_chunk}
        return out, 1.0 / sum(1.0 / b["scenarios_per_s"] for b in out.values())  # ids/s, all ctrls

    # One-time costs (imports of pandas/pyarrow/tqdm and of the CPU-load model, the compile
    # of the chunk program) out of the timed sweep: a one-chunk sweep of the same shapes.
    warm_cfg = space_config(space.chunk_size, args.chunk, args.sines, args.substeps, controllers,
                            args.dtype)
    warm_cfg["montecarlo"]["progress"] = False
    warm = mc.MonteCarloSpace.from_config(warm_cfg)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        mc.run_sweep(warm, tmp)
        warmup_s = time.perf_counter() - t0

    # --- sweeps between bare measurements ----------------------------------------------------
    # The machine is shared and its speed drifts by up to 2× within a minute, so each sweep
    # is compared with the bare rate measured just before and just after it, and the
    # figure reported is the median over --repeats sweeps.
    bare, bare_rate = bare_rates()
    bare_series, sweeps = [bare_rate], []
    for _ in range(max(1, args.repeats)):
        with tempfile.TemporaryDirectory() as tmp:
            out = args.out or tmp
            t0 = time.perf_counter()
            res = mc.run_sweep(space, out, resume=False)
            wall = time.perf_counter() - t0
            n_rows = len(res.table)
        _, bare_after = bare_rates()
        bare_series.append(bare_after)
        b = 0.5 * (bare_series[-2] + bare_series[-1])
        sweeps.append({"wall_s": wall, "scenarios_per_s": space.n_scenarios / wall,
                       "loop_scenarios_per_s": res.scenarios_per_s, "bare_scenarios_per_s": b,
                       "sweep_over_bare": space.n_scenarios / wall / b})
    rss_MiB = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    mid = sorted(sweeps, key=lambda r: r["sweep_over_bare"])[len(sweeps) // 2]
    wall, sweep_rate, bare_rate = mid["wall_s"], mid["scenarios_per_s"], mid["bare_scenarios_per_s"]
    bare_rate_before, bare_rate_after = bare_series[0], bare_series[-1]
    figures = {
        "n_scenarios": space.n_scenarios,
        "controllers": controllers,
        "chunk_size": space.chunk_size,
        "n_chunks": space.n_chunks,
        "devices": jax.local_device_count(),
        "dtype": args.dtype,
        "n_pulses": n_pulses,
        "settle_pulses": settle,
        "substeps": args.substeps,
        "n_sines": args.sines,
        "bare": bare,
        "bare_scenarios_per_s": bare_rate,
        "bare_scenarios_per_s_before": bare_rate_before,
        "bare_scenarios_per_s_after": bare_rate_after,
        "sweep_wall_s": wall,
        "warmup_one_chunk_sweep_s": warmup_s,
        "sweep_scenarios_per_s": sweep_rate,
        "sweep_loop_scenarios_per_s": mid["loop_scenarios_per_s"],
        "sweep_over_bare": mid["sweep_over_bare"],
        "sweeps": sweeps,
        "bare_series_scenarios_per_s": bare_series,
        "pulse_steps_per_s": sweep_rate * n_pulses * (len([c for c in controllers if c != "baseline"])
                                                     / max(1, len(controllers))),
        "rows": n_rows,
        "peak_rss_MiB": rss_MiB,
    }
    print(f"space: {space.n_scenarios} scenarios × {controllers}, {n_pulses} pulses "
          f"({settle} settling) × {args.substeps} RK4 sub-steps, {args.sines} sines, "
          f"{jax.local_device_count()} device(s), {args.dtype}, chunk {space.chunk_size}")
    for name, b in bare.items():
        print(f"bare simulate ({name}, one chunk of {b['batch']}): {b['scenarios_per_s']:,.0f} "
              f"scenarios/s (first call incl. compile {b['first_call_s']:.1f} s)")
    print("bare rate between the sweeps: " + " / ".join(f"{b:,.0f}" for b in bare_series)
          + " scenarios/s")
    for k, r in enumerate(sweeps):
        print(f"sweep {k + 1}: {r['wall_s']:.1f} s wall, {r['scenarios_per_s']:,.0f} scenarios/s, "
              f"{100 * r['sweep_over_bare']:.0f} % of the bare rate around it")
    print(f"median: {wall:.1f} s wall, {sweep_rate:,.0f} scenarios/s "
          f"({100 * mid['sweep_over_bare']:.0f} % of bare; loop only {mid['loop_scenarios_per_s']:,.0f}/s), "
          f"peak RSS {rss_MiB:.0f} MiB")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=2)


if __name__ == "__main__":
    main()
