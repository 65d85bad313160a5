"""Recompute the table of docs/choosing_ranges.md §1: how much each range moves the deviation.

One-at-a-time changes around the calibrated paper-like scenario of
``experiments/paper_comparison.toml`` (388 rad/s; H_c2 at 1 PPR and the observer-based
baseline at 12 PPR and 250 Hz; 5 s of printing after 2 s of settling). The sheet torque is
calibrated first, as the ``compare`` job does; the plant changes while both controllers keep
the nominal motor's K_ff and gains (``sc.replace(plant=...)``). Run from the repository root::

    python docs/choosing_ranges_table.py        # about two minutes on a 2-core CPU

Prints a Markdown table and the sheet-torque factors at which each controller reaches the
0.25 rad spec.
"""

from __future__ import annotations

import dataclasses

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from edcjax import SaveAt, Window, simulate, stack  # noqa: E402
from edcjax.builder import loop_from_spec, scenario_from_spec  # noqa: E402
from edcjax.calibration import calibrate_scale, scaled_disturbance  # noqa: E402
from edcjax.config import load_toml  # noqa: E402
from edcjax.jobs import compare  # noqa: E402

CONFIG = "experiments/paper_comparison.toml"
SPEC_RAD = 0.25
MOTOR_CHANGES = (("resistance_ohm", "R", 20), ("torque_constant_Nm_per_A", "k", 10),
                 ("inertia_kgm2", "J", 15), ("damping_Nms_per_rad", "B", 50))


def main() -> None:
    cfg = compare.validate(load_toml(CONFIG))
    spec = {**cfg["spec"], "simulation": cfg["simulation"]}
    base_spec = {**spec, "baseline": {**cfg["baseline"], "ppr": 12}}
    window = Window.from_seconds(print_s=cfg["simulation"]["print_s"], settle_s=cfg["simulation"]["settle_s"])
    edc, edc_loop = scenario_from_spec(spec), loop_from_spec(spec)
    bl, bl_loop = scenario_from_spec(base_spec, "baseline"), loop_from_spec(base_spec, "baseline")

    cal = cfg["calibration"]
    scale = calibrate_scale(edc, edc_loop, window, target_deviation_rad=cal["target_deviation_rad"],
                            which=cal["scale"], tolerance_rad=cal["tolerance_rad"])["scale"]
    dist = scaled_disturbance(edc.disturbance, scale, cal["scale"])
    edc, bl = edc.replace(disturbance=dist), bl.replace(disturbance=dist)
    torque_mNm = float(dist.sheets.torque_Nm[0]) * 1e3
    print(f"calibrated sheet torque {torque_mNm:.3f} mN·m (factor {scale:.4f})\n")

    # Variants of the disturbance and of the plant, one batch per controller.
    nominal = edc.plant.motor
    variants = [("none (calibrated)", 1.0, nominal)]
    variants += [(f"sheet torque × {s:g}", s, nominal) for s in (0.5, 1.5, 2.0)]
    for field, name, pct in MOTOR_CHANGES:
        for sign in (-1, 1):
            motor = dataclasses.replace(nominal, **{field: getattr(nominal, field) * (1 + sign * pct / 100)})
            variants.append((f"{name} {sign * pct:+d} %", 1.0, motor))

    def batch(sc):
        return stack([sc.replace(disturbance=scaled_disturbance(dist, s, "sheets"),
                                 plant=sc.plant.replace(motor=m)) for _, s, m in variants])

    no_trace = SaveAt(trace=False)
    dev_edc = simulate(batch(edc), edc_loop, window, saveat=no_trace).summary.deviation_rad
    dev_bl = simulate(batch(bl), bl_loop, window, saveat=no_trace).summary.deviation_rad
    print("| change | event-driven deviation [rad] | baseline deviation [rad] |")
    print("| --- | --- | --- |")
    for i, (name, _, _) in enumerate(variants):
        print(f"| {name} | {float(dev_edc[i]):.4f} | {float(dev_bl[i]):.4f} |")

    delayed = stack([edc.replace(actuator=edc.actuator.replace(delay_s=jnp.asarray(d)))
                     for d in (1e-3, 2e-3, 4e-3, 8e-3)])
    dev = simulate(delayed, edc_loop, window, saveat=no_trace).summary.deviation_rad
    print("| delay 1 / 2 / 4 / 8 ms (event-driven) | " + " / ".join(f"{float(x):.4f}" for x in dev) + " | |")

    first = [20.0 + 50.0 * j for j in range(6)]  # within one pitch (291 rad)
    arrivals = stack([eqx.tree_at(lambda s: s.disturbance.sheets.first_sheet_rad, edc, jnp.asarray([f]))
                      for f in first])
    dev = simulate(arrivals, edc_loop, window, saveat=no_trace).summary.deviation_rad
    print(f"| first sheet at {first[0]:g} … {first[-1]:g} rad (event-driven) | "
          f"{float(dev.min()):.4f} … {float(dev.max()):.4f} | |\n")

    for name, sc, loop in (("event-driven", edc, edc_loop), ("baseline", bl, bl_loop)):
        f = calibrate_scale(sc, loop, window, target_deviation_rad=SPEC_RAD, which="sheets")["scale"]
        print(f"{name}: {SPEC_RAD} rad at {f:.2f}× the calibrated sheet torque ({f * torque_mNm:.2f} mN·m)")


if __name__ == "__main__":
    main()
