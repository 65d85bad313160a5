"""Tsit5 (explicit) vs Kvaerno5 (implicit, L-stable) in the time-domain loop at equal accuracy.

docs/startup.md §3: with the armature inductance the third-order plant (eq. 1 with
di/dt = (u − R i − k ω)/L) is stiff when L/R is far below the pulse period: an explicit
solver's step is then bounded by stability (h ≲ 3.5 L/R for Tsit5), not by accuracy, while
an L-stable implicit solver steps by accuracy, at the price of a Newton solve per stage.

The run: the paper motor at 388 rad/s (1 PPR: a pulse every 16.2 ms), H_c2, 24 V, a load
and a sinusoidal disturbance, ``--pulses`` pulses (default 20), for two inductances (L/R =
100 µs and 10 µs, 160× and 1600× below the pulse period). For each solver and rtol
(atol = rtol/100) it measures the max |e_θ − e_θ,ref| over the pulses against a Tsit5 run
at rtol 1e-12 (the accuracy), the solver steps and the wall time of the compiled run
(median of 3, one scenario, the compile excluded), and prints one table per inductance.
"At equal accuracy" is read off the table: the cheapest run of each solver below an error.

    PYTHONPATH=. python benchmarks/timedomain_solvers.py [--pulses 20]

Keeps under a minute on 2 CPU cores (compiles dominate: one per solver and tolerance).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from edcjax import Disturbance, Scenario  # noqa: E402
from edcjax.loops import TimeDomain  # noqa: E402
from edcjax.timedomain import pulse_loop_with_steps  # noqa: E402

RTOLS = {"tsit5": (1e-6,), "kvaerno5": (1e-5, 1e-9)}
"""Per solver. Measured (2 shared cores): Tsit5 is stability-bound here, so it is accurate far
below its rtol (3e-13 rad at rtol 1e-5, ~600 steps per pulse at any rtol 1e-5 … 1e-9);
Kvaerno5 steps by accuracy (17–52 steps per pulse) but its e_θ error stalls near 1e-6 rad
(9e-7 at rtol 1e-9 for L = 1e-4, 7e-7 for L = 1e-5), and at rtol 1e-11 its implicit stage
solve failed (max_steps, status 2): so one loose and one tight rtol for it."""
TARGETS_RAD = (1e-3, 1e-6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pulses", type=int, default=20)
    ap.add_argument("--inductances", type=float, nargs="+", default=[1e-5],
                    help="L [H] (R = 1 Ω); default 1e-5: L/R 1600× below the pulse period")
    args = ap.parse_args()
    n = args.pulses
    dist = Disturbance.build(load_Nm=1e-3, sines=[dict(amplitude_Nm=2e-3, freq_rad_per_rad=0.2,
                                                        phase_rad=0.3)])
    print(f"time-domain loop, 3rd-order plant, 388 rad/s, 1 PPR, {n} pulses (one scenario, "
          f"{jax.devices()[0].platform}, float64)")
    for L in args.inductances:
        sc = Scenario.build(speed_rad_s=388.0, initial_speed_rad_s=380.0, inductance_H=L,
                            voltage_limit_V=24.0, disturbance=dist)
        ref_loop = TimeDomain(solver="tsit5", rtol=1e-12, atol=1e-14, max_steps=1 << 16)
        e_ref, _, _ = jax.jit(lambda s, loop=ref_loop: pulse_loop_with_steps(s, loop, n))(sc)
        e_ref = np.asarray(e_ref)
        print(f"\nL = {L:g} H (L/R = {L / 1.0 * 1e6:.0f} µs; pulse period 16.2 ms)")
        print(f"{'solver':>9} {'rtol':>7} {'max|Δe_θ| [rad]':>16} {'steps':>7} "
              f"{'steps/pulse':>11} {'wall [ms]':>9}")
        rows = []
        for solver in ("tsit5", "kvaerno5"):
            for rtol in RTOLS[solver]:
                loop = TimeDomain(solver=solver, rtol=rtol, atol=rtol / 100, max_steps=1 << 16)
                fn = jax.jit(lambda s, loop=loop: pulse_loop_with_steps(s, loop, n))
                e, status, steps = jax.block_until_ready(fn(sc))  # compile + first run
                times = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(sc))
                    times.append(time.perf_counter() - t0)
                err = float(np.max(np.abs(np.asarray(e) - e_ref)))
                ok = "" if int(status) == 0 else f"  status {int(status)}"
                wall = 1e3 * statistics.median(times)
                print(f"{solver:>9} {rtol:7.0e} {err:16.2e} {int(steps):7d} "
                      f"{int(steps) / n:11.1f} {wall:9.1f}{ok}")
                rows.append((solver, err, int(steps), wall))
        for target in TARGETS_RAD:
            best = []
            for solver in ("tsit5", "kvaerno5"):
                ok = [r for r in rows if r[0] == solver and r[1] <= target]
                if ok:
                    r = min(ok, key=lambda r: r[3])
                    best.append(f"{solver} {r[3]:.1f} ms ({r[2]} steps)")
                else:
                    best.append(f"{solver}: none of its rtols reached it")
            print(f"at max|Δe_θ| ≤ {target:g} rad: " + ", ".join(best))


if __name__ == "__main__":
    main()
