"""``kind = "compare"``: the paper's side-by-side printer experiment (section 4, figs 6–7).

The claim under test (sections 4–5): at 388 rad/s and 80 pages/min the event-driven
controller with a 1 PPR encoder and ≈ 62 Hz of updates performs about as well as the
industrial observer-based controller with 12 PPR at 250 Hz; both keep the deviation from
the mean position error below the 0.25 rad spec (≈ 0.15 rad each in the paper).

What the job does:

1. **Calibrate** the one disturbance scenario of the config (mean load, sheet passing,
   a component at 8.0e-3 rad⁻¹; the paper gives no magnitudes) so that the event-driven
   controller (``[encoder]`` PPR, ``[controller]``, :func:`edcjax.simulate`) deviates by
   ``calibration.target_deviation_rad`` (0.15 rad) over the printing window: the torque
   of the ``calibration.scale`` component(s) is multiplied by a factor found by
   bisection (:func:`calibrate_scale`), which the report records.
2. Run the **baseline** (:func:`edcjax.timedriven.simulate_timedriven`,
   :class:`edcjax.observer.ObserverPD`, ``[baseline]``) on the *same* calibrated
   disturbance, with its own gains (not tuned to it).
3. Run each controller at the other's encoder resolution (event-driven at the baseline's
   PPR, baseline at the event-driven PPR), to show what the resolution buys.
4. Write the table ``comparison`` (deviation, spec met, average update rate, number of
   tuning parameters, …), ``disturbance`` (the calibrated scenario), the figures
   ``fig6_baseline`` and ``fig7_event_driven`` (same axes) and ``fig6_7_overlay``, and a
   verdict paragraph.

Both controllers share the feed-forward u_ff = K_ff ω_r (eq. 6) and the printing window:
``simulation.settle_s`` of settling, then ``simulation.print_s`` (5 s) of printing. The
event-driven window is ⌈settle_s · f_p⌉ pulses, then ⌈print_s · f_p⌉ pulses with
f_p = ω_r · PPR / 2π (as :func:`edcjax.config.validate_simulation`); the baseline's is
⌈settle_s / T_s⌉ samples, then ⌈print_s / T_s⌉ samples. ``fast`` shortens both to
``FAST_SETTLE_S`` and ``FAST_PRINT_S``.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import (Checker, ConfigError, check_budget, check_top_level, validate_scenario_spec,
                      validate_simulation)

__all__ = [
    "FAST_PRINT_S",
    "baseline_budget",
    "FAST_SETTLE_S",
    "calibrate_scale",
    "run",
    "scaled_disturbance",
    "validate",
    "window_sizes",
]

MIN_SAMPLE_PERIOD_S = 1e-5
"""Shortest baseline sample period accepted [s] (100 kHz)."""

TOP_LEVEL = ("kind", "title", "motor", "encoder", "reference", "controller", "disturbance",
             "baseline", "simulation", "calibration", "comparison")
FAST_PRINT_S = 1.5
FAST_SETTLE_S = 1.0
SCALE_CHOICES = ("sheets", "sines", "all")
PAPER_DEVIATION_RAD = 0.15  # section 4: "for both controllers about 0.15 rad"
EDC_TUNING_PARAMETERS = 2  # K_p, K_d (section 5)
BASELINE_TUNING_PARAMETERS = 4  # two observer gains, K_p, K_d (section 5)


# --------------------------------------------------------------------------- validation
def _validate_baseline(config: dict, spec: dict) -> dict:
    from ..observer_design import (DEFAULT_CONTROLLER_POLES, DEFAULT_OBSERVER_POLES, design_gains,
                                   spectral_radii)

    b = Checker(config.get("baseline"), "baseline")
    # 10 µs (100 kHz) to 1 s: beyond either end the pole placement and the simulation
    # budget stop making sense, and the message should say so rather than blame a gain.
    T = b.float("sample_period_s", 0.004, gt=0, le=1.0)
    if T < MIN_SAMPLE_PERIOD_S:
        raise ConfigError(b.key("sample_period_s"),
                          f"must be >= {MIN_SAMPLE_PERIOD_S:g} s (100 kHz; a controller sampled faster "
                          f"is not this baseline), got {T:g}")
    out = {
        "ppr": b.int("ppr", 12, ge=1, le=100_000),
        "sample_period_s": T,
        "substeps": b.int("substeps", 8, ge=1, le=1024),
        "timer_resolution_s": b.float("timer_resolution_s", 0.0, ge=0, lt=T),
    }
    designed = design_gains(
        spec["motor"], T,
        controller_natural_freq_rad_s=DEFAULT_CONTROLLER_POLES["natural_freq_rad_s"],
        controller_damping_ratio=DEFAULT_CONTROLLER_POLES["damping_ratio"],
        observer_natural_freq_rad_s=DEFAULT_OBSERVER_POLES["natural_freq_rad_s"],
        observer_damping_ratio=DEFAULT_OBSERVER_POLES["damping_ratio"])
    for name, default in designed.items():
        out[name] = b.float(name, float(default))
    b.reject_unknown()
    rho_o, rho_c = spectral_radii(out, spec["motor"], T)
    if not rho_o < 1.0:
        l1 = out["observer_position_gain"]
        key = "observer_velocity_gain_per_s" if 0.0 < l1 < 2.0 else "observer_position_gain"
        raise ConfigError(
            b.key(key),
            f"observer unstable at sample_period_s = {T:g}: spectral radius of (I − L C) Φ is "
            f"{rho_o:.4g} ≥ 1 (observer_position_gain = {l1:g}, observer_velocity_gain_per_s = "
            f"{out['observer_velocity_gain_per_s']:g}; roughly 0 < ℓ_θ < 2 and "
            f"0 < ℓ_ω T_s < 4 − 2 ℓ_θ)",
        )
    if not rho_c < 1.0:
        raise ConfigError(
            b.key("kd_V_s_per_rad" if out["kp_V_per_rad"] > 0 else "kp_V_per_rad"),
            f"the PD does not stabilise the nominal motor at sample_period_s = {T:g}: spectral "
            f"radius of Φ − Γ K is {rho_c:.4g} ≥ 1 (kp_V_per_rad = {out['kp_V_per_rad']:g}, "
            f"kd_V_s_per_rad = {out['kd_V_s_per_rad']:g})",
        )
    return out


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it."""
    title = check_top_level(config, TOP_LEVEL)
    spec = validate_scenario_spec(config)
    sim_table = config.get("simulation") or {}
    if isinstance(sim_table, dict):
        for key in ("n_pulses", "settle_pulses"):
            if key in sim_table:
                raise ConfigError(
                    f"simulation.{key}",
                    "the comparison runs both controllers on the same time window: "
                    "give print_s and settle_s",
                )
    s = Checker(sim_table, "simulation")
    print_s = s.float("print_s", 5.0, gt=0)
    settle_s = s.float("settle_s", 2.0, ge=0)
    sim = validate_simulation({"simulation": {**sim_table, "print_s": print_s,
                                              "settle_s": settle_s}}, spec)
    sim.update(print_s=print_s, settle_s=settle_s)
    baseline = _validate_baseline(config, spec)

    c = Checker(config.get("calibration"), "calibration")
    cal = {
        "enabled": c.bool("enabled", True),
        "target_deviation_rad": c.float("target_deviation_rad", PAPER_DEVIATION_RAD, gt=0),
        "scale": c.str("scale", "sheets", choices=SCALE_CHOICES),
        "tolerance_rad": c.float("tolerance_rad", 1e-4, gt=0),
        "max_iterations": c.int("max_iterations", 60, ge=1, le=1000),
    }
    c.reject_unknown()
    dist = spec["disturbance"]
    if cal["enabled"]:
        need = {"sheets": ("sheets",), "sines": ("sine",), "all": ("sheets", "sine")}[cal["scale"]]
        if not any(dist[k] for k in need):
            raise ConfigError(
                "calibration.scale",
                f"{cal['scale']!r} needs at least one disturbance.{' or disturbance.'.join(need)} entry",
            )

    p = Checker(config.get("comparison"), "comparison")
    comparison = {
        "spec_deviation_rad": p.float("spec_deviation_rad", 0.25, gt=0),
        "swap_resolutions": p.bool("swap_resolutions", True),
        "similar_ratio": p.float("similar_ratio", 1.3, ge=1),
    }
    p.reject_unknown()
    # Budget: the calibration's bisection and the two event-driven runs (the swapped one at
    # the baseline's PPR, which has the most pulses), then the two baseline runs.
    speed = spec["reference"]["speed_rad_s"]
    n_edc, _ = window_sizes(speed, print_s=print_s, settle_s=settle_s,
                            ppr=max(spec["encoder"]["ppr"], baseline["ppr"]))
    window_key = "simulation.settle_s" if settle_s > print_s else "simulation.print_s"
    check_budget(window_key, steps=n_edc, batch=cal["max_iterations"] + 2, substeps=sim["substeps"],
                 trace_steps=n_edc, trace_batch=2, trace_fields=7, what="event-driven pulses")
    baseline_budget(baseline, print_s=print_s, settle_s=settle_s, batch=2, substeps=baseline["substeps"])
    return {
        "kind": "compare",
        "title": title,
        "spec": spec,
        "simulation": sim,
        "baseline": baseline,
        "calibration": cal,
        "comparison": comparison,
    }


# --------------------------------------------------------------------------- building runs
def baseline_budget(baseline: dict, *, print_s: float, settle_s: float, batch: int,
                    substeps: float, trace: bool = True, prefix: str = "") -> None:
    """Refuse a baseline run over the limits (:func:`edcjax.config.check_budget`).

    The number of samples is (settle_s + print_s)/T_s: the key blamed is the sample period
    when it is further below its default (4 ms) than the window is above its (7 s).
    """
    T = baseline["sample_period_s"]
    n, _ = window_sizes(1.0, print_s=print_s, settle_s=settle_s, ppr=1, sample_period_s=T)
    if 0.004 / T > (settle_s + print_s) / 7.0:
        key = f"{prefix}baseline.sample_period_s"
    else:
        key = f"{prefix}simulation.settle_s" if settle_s > print_s else f"{prefix}simulation.print_s"
    check_budget(key, steps=n, batch=batch, substeps=substeps, trace_steps=n if trace else 0,
                 trace_fields=8, what=f"baseline samples of {T:g} s")


def window_sizes(speed_rad_s: float, *, print_s: float, settle_s: float, ppr: int,
                 sample_period_s: float | None = None) -> tuple[int, int]:
    """(n, settle) updates: pulses for the event-driven loop, or samples if T_s is given."""

    def ceil(x):  # 5.0 / 0.004 must give 1250, not 1251
        return math.ceil(x - 1e-9)

    if sample_period_s is None:
        rate = speed_rad_s * ppr / (2 * math.pi)
        settle = ceil(settle_s * rate)
        return settle + ceil(print_s * rate), settle
    settle = ceil(settle_s / sample_period_s)
    return settle + ceil(print_s / sample_period_s), settle


def scaled_disturbance(disturbance, scale, which: str = "sheets"):
    """The disturbance with the sheet torques and/or sine amplitudes multiplied by ``scale``."""
    import equinox as eqx

    if which in ("sheets", "all"):
        disturbance = eqx.tree_at(
            lambda d: d.sheets.torque_Nm, disturbance, disturbance.sheets.torque_Nm * scale
        )
    if which in ("sines", "all"):
        disturbance = eqx.tree_at(
            lambda d: d.sines.amplitude_Nm, disturbance, disturbance.sines.amplitude_Nm * scale
        )
    return disturbance


def calibrate_scale(
    scenario,
    *,
    n_pulses: int,
    settle_pulses: int,
    substeps: int,
    target_deviation_rad: float,
    which: str = "sheets",
    tolerance_rad: float = 1e-4,
    max_iterations: int = 60,
    min_speed_fraction: float = 0.1,
    max_speed_fraction: float = 3.0,
) -> dict:
    """Bisect the factor on the ``which`` torques so the event-driven deviation hits the target.

    The deviation is a continuous function of the factor s with dev(0) < target (checked);
    the upper end of the bracket is doubled from s = 1 until dev > target. Returns a dict
    with ``scale``, ``deviation_rad``, ``iterations`` and ``deviation_unscaled_rad``.
    """
    import equinox as eqx

    from ..spatial import simulate

    base = scenario.disturbance

    def deviation(s):
        sc = eqx.tree_at(lambda x: x.disturbance, scenario, scaled_disturbance(base, s, which))
        res = simulate(sc, n_pulses=n_pulses, settle_pulses=settle_pulses, substeps=substeps,
                       trace=False, min_speed_fraction=min_speed_fraction,
                       max_speed_fraction=max_speed_fraction)
        if int(res.summary.status) != 0:
            return math.inf
        return float(res.summary.deviation_rad)

    dev1 = deviation(1.0)
    dev0 = deviation(0.0)
    if not dev0 < target_deviation_rad:
        raise ConfigError(
            "calibration.target_deviation_rad",
            f"the disturbance without its {which} already deviates by {dev0:.4g} rad ≥ the target "
            f"{target_deviation_rad:g}; scaling the {which} cannot reach it",
        )
    lo, hi, dev_hi = 0.0, 1.0, dev1
    iterations = 2
    while dev_hi < target_deviation_rad:
        lo, hi = hi, 2.0 * hi
        dev_hi = deviation(hi)
        iterations += 1
        if hi > 1e6:
            raise ConfigError("calibration.target_deviation_rad",
                              f"not reached by scaling the {which} up to 1e6")
    s, dev = hi, dev_hi
    while abs(dev - target_deviation_rad) > tolerance_rad and iterations < max_iterations:
        s = 0.5 * (lo + hi)
        dev = deviation(s)
        iterations += 1
        if dev < target_deviation_rad:
            lo = s
        else:
            hi = s
    return {"scale": s, "deviation_rad": dev, "iterations": iterations,
            "deviation_unscaled_rad": dev1}


def _edc_scenario(cfg, disturbance, ppr):
    import equinox as eqx

    from ..scenario import Scenario

    spec = dict(cfg["spec"])
    spec["encoder"] = {"ppr": int(ppr)}
    sim = cfg["simulation"]
    if "initial_speed_rad_s" in sim:
        spec["simulation"] = {"initial_speed_rad_s": sim["initial_speed_rad_s"]}
    sc = Scenario.from_spec(spec)
    return eqx.tree_at(lambda x: x.disturbance, sc, disturbance)


def _baseline_scenario(cfg, disturbance, ppr):
    from ..motor import MotorParams
    from ..observer import ObserverPD
    from ..timedriven import baseline_scenario

    spec, bl = cfg["spec"], cfg["baseline"]
    motor = MotorParams(**spec["motor"])
    ctrl = ObserverPD(
        **{k: bl[k] for k in ObserverPD().tuning_parameters()},
        model=motor,
        sample_period_s=bl["sample_period_s"],
    )
    return baseline_scenario(
        spec["reference"]["speed_rad_s"],
        controller=ctrl,
        motor=motor,
        disturbance=disturbance,
        ppr=int(ppr),
        feedforward_gain_V_s_per_rad=spec["controller"].get("feedforward_gain_V_s_per_rad"),
        initial_speed_rad_s=cfg["simulation"].get("initial_speed_rad_s"),
    )


def _cast(sc, dtype):
    import jax.numpy as jnp

    return sc.astype(jnp.float32) if dtype == "float32" else sc


# --------------------------------------------------------------------------- the job
def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Run the comparison and write its tables, figures and verdict through ``out``."""
    import jax

    import pandas as pd

    from .. import plots
    from ..disturbances import Disturbance
    from ..spatial import simulate
    from ..status import status_message
    from ..timedriven import simulate_timedriven

    if cfg["simulation"]["dtype"] == "float64" and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not

    spec, sim, bl, cal, cmp_ = (cfg[k] for k in ("spec", "simulation", "baseline", "calibration",
                                                  "comparison"))
    speed = spec["reference"]["speed_rad_s"]
    print_s = min(sim["print_s"], FAST_PRINT_S) if fast else sim["print_s"]
    settle_s = min(sim["settle_s"], FAST_SETTLE_S) if fast else sim["settle_s"]
    edc_ppr, bl_ppr = spec["encoder"]["ppr"], bl["ppr"]
    T = bl["sample_period_s"]
    spec_rad = cmp_["spec_deviation_rad"]
    d = spec["disturbance"]
    base_dist = Disturbance.build(load_Nm=d["load_Nm"], sines=d["sine"], sheets=d["sheets"],
                                  speed_rad_s=speed)

    # 1. calibration on the event-driven controller at its own resolution
    n_edc, settle_edc = window_sizes(speed, print_s=print_s, settle_s=settle_s, ppr=edc_ppr)
    sc_edc = _cast(_edc_scenario(cfg, base_dist, edc_ppr), sim["dtype"])
    if cal["enabled"]:
        calib = calibrate_scale(
            sc_edc, n_pulses=n_edc, settle_pulses=settle_edc, substeps=sim["substeps"],
            target_deviation_rad=cal["target_deviation_rad"], which=cal["scale"],
            tolerance_rad=cal["tolerance_rad"], max_iterations=cal["max_iterations"],
            min_speed_fraction=sim["min_speed_fraction"],
            max_speed_fraction=sim["max_speed_fraction"],
        )
    else:
        calib = {"scale": 1.0, "deviation_rad": math.nan, "iterations": 0,
                 "deviation_unscaled_rad": math.nan}
    scale = float(calib["scale"])
    dist = scaled_disturbance(base_dist, scale, cal["scale"])

    # 2–3. the four runs
    runs = []

    def run_edc(ppr, setup):
        n, settle = window_sizes(speed, print_s=print_s, settle_s=settle_s, ppr=ppr)
        sc = _cast(_edc_scenario(cfg, dist, ppr), sim["dtype"])
        res = simulate(sc, n_pulses=n, settle_pulses=settle, substeps=sim["substeps"],
                       min_speed_fraction=sim["min_speed_fraction"],
                       max_speed_fraction=sim["max_speed_fraction"])
        s = res.summary
        tr = res.trace
        runs.append({
            "controller": f"event-driven {spec['controller']['type']}",
            "setup": setup, "ppr": ppr, "summary": s, "n": n, "settle": settle,
            "t": np.asarray(tr.t_s), "e": np.asarray(tr.position_error_rad),
            "update_rate_Hz": float(s.update_rate_Hz),
            "pulse_rate_Hz": float(s.update_rate_Hz),
            "tuning": EDC_TUNING_PARAMETERS,
        })

    def run_baseline(ppr, setup):
        n, settle = window_sizes(speed, print_s=print_s, settle_s=settle_s, ppr=ppr,
                                 sample_period_s=T)
        sc = _cast(_baseline_scenario(cfg, dist, ppr), sim["dtype"])
        res = simulate_timedriven(sc, n_samples=n, settle_samples=settle, substeps=bl["substeps"],
                                  timer_resolution_s=bl["timer_resolution_s"],
                                  min_speed_fraction=sim["min_speed_fraction"],
                                  max_speed_fraction=sim["max_speed_fraction"])
        s = res.summary
        tr = res.trace
        runs.append({
            "controller": "observer-based PD (baseline)",
            "setup": setup, "ppr": ppr, "summary": s, "n": n, "settle": settle,
            "t": np.asarray(tr.t_s), "e": np.asarray(tr.position_error_rad),
            "update_rate_Hz": float(s.update_rate_Hz),
            "pulse_rate_Hz": float(s.pulse_rate_Hz),
            "tuning": BASELINE_TUNING_PARAMETERS,
        })

    run_edc(edc_ppr, "paper")
    run_baseline(bl_ppr, "paper")
    if cmp_["swap_resolutions"]:
        run_edc(bl_ppr, "swapped resolution")
        run_baseline(edc_ppr, "swapped resolution")

    rows = []
    for r in runs:
        s = r["summary"]
        status = int(s.status)
        dev = float(s.deviation_rad)
        rows.append({
            "controller": r["controller"],
            "setup": r["setup"],
            "encoder_ppr": r["ppr"],
            "deviation_rad": dev,
            "mean_position_error_rad": float(s.mean_position_error_rad),
            "spec_met": bool(status == 0 and dev <= spec_rad),
            "update_rate_Hz": r["update_rate_Hz"],
            "encoder_pulse_rate_Hz": r["pulse_rate_Hz"],
            "tuning_parameters": r["tuning"],
            "window_updates": r["n"] - r["settle"],
            "status": status_message(status),
            "paper_deviation_rad": PAPER_DEVIATION_RAD if r["setup"] == "paper" else math.nan,
        })
    table = pd.DataFrame(rows)
    edc, base = rows[0], rows[1]

    # 4. outputs
    out.text(
        f"## The paper's printer experiment (section 4, figs 6–7)\n\n"
        f"Reference speed {speed:g} rad/s; {settle_s:g} s of settling, then {print_s:g} s of "
        f"printing{' (fast mode: shortened)' if fast else ''}. Event-driven: "
        f"{spec['controller']['type']} at {edc_ppr} PPR, updated at every pulse. Baseline: "
        f"observer-based PD at T_s = {T * 1e3:g} ms ({1 / T:g} Hz), {bl_ppr} PPR, timer "
        f"resolution {bl['timer_resolution_s']:g} s; gains ℓ_θ = {bl['observer_position_gain']:.4g}, "
        f"ℓ_ω = {bl['observer_velocity_gain_per_s']:.4g} 1/s, K_p = {bl['kp_V_per_rad']:.4g} V/rad, "
        f"K_d = {bl['kd_V_s_per_rad']:.4g} V·s/rad (pole placement at T_s, "
        f"`edcjax.observer`).\n"
    )
    if cal["enabled"]:
        out.text(
            f"**Calibration.** The paper gives no torque magnitudes. The {cal['scale']} torque of "
            f"the configured scenario was multiplied by **{scale:.6g}** (bisection, "
            f"{calib['iterations']} event-driven runs) so that the event-driven controller "
            f"deviates by {calib['deviation_rad']:.4f} rad (target "
            f"{cal['target_deviation_rad']:g} ± {cal['tolerance_rad']:g} rad; unscaled: "
            f"{calib['deviation_unscaled_rad']:.4f} rad). The baseline runs on this same "
            f"disturbance with its own gains, not tuned for it.\n"
        )
    dist_rows = [{"component": "mean load", "parameter": "load_Nm", "value": d["load_Nm"]}]
    f_sine = scale if cal["scale"] in ("sines", "all") else 1.0
    f_sheet = scale if cal["scale"] in ("sheets", "all") else 1.0
    for i, sn in enumerate(d["sine"]):
        nu = sn.get("freq_rad_per_rad", 2 * math.pi * sn.get("freq_cycles_per_rad", 0.0))
        dist_rows += [
            {"component": f"sine[{i}]", "parameter": "amplitude_Nm", "value": sn["amplitude_Nm"] * f_sine},
            {"component": f"sine[{i}]", "parameter": "freq_rad_per_rad", "value": nu},
            {"component": f"sine[{i}]", "parameter": "phase_rad", "value": sn["phase_rad"]},
        ]
    for i, sh in enumerate(d["sheets"]):
        dist_rows += [
            {"component": f"sheets[{i}]", "parameter": "torque_Nm", "value": sh["torque_Nm"] * f_sheet},
            {"component": f"sheets[{i}]", "parameter": "pages_per_min", "value": sh["pages_per_min"]},
            {"component": f"sheets[{i}]", "parameter": "pitch_rad", "value": speed * 60 / sh["pages_per_min"]},
            {"component": f"sheets[{i}]", "parameter": "nip_length_rad", "value": sh["nip_length_rad"]},
            {"component": f"sheets[{i}]", "parameter": "entry_width_rad", "value": sh["entry_width_rad"]},
            {"component": f"sheets[{i}]", "parameter": "exit_width_rad", "value": sh["exit_width_rad"]},
            {"component": f"sheets[{i}]", "parameter": "first_sheet_rad", "value": sh["first_sheet_rad"]},
        ]
    dist_rows.append({"component": "calibration", "parameter": f"{cal['scale']}_scale_factor",
                      "value": scale})
    out.table("disturbance", pd.DataFrame(dist_rows),
              "The one disturbance scenario d(θ) both controllers run on (after calibration).")
    out.table(
        "comparison", table,
        f"Deviation = max |e_θ − mean e_θ| over the printing window; spec {spec_rad:g} rad "
        f"(section 2). Update rate: control updates per second (average over the window for "
        f"the event-driven loop). Paper (section 4): ≈ 0.15 rad for both, 250 Hz vs ≈ 62 Hz, "
        f"4 vs 2 tuning parameters.",
    )

    # figures: same axes for fig 6 and fig 7
    def window(r):  # rows after the settling updates, time measured from settle_s
        return r["t"][r["settle"]:] - settle_s, r["e"][r["settle"]:]

    main = [runs[1], runs[0]]  # fig 6 = baseline, fig 7 = event-driven (paper's order)
    wins = [window(r) for r in main]
    finite = np.concatenate([w[1][np.isfinite(w[1])] for w in wins])
    lo, hi = float(np.min(finite)), float(np.max(finite))
    means = [float(np.mean(w[1])) for w in wins]
    lo = min(lo, *(m - spec_rad for m in means))
    hi = max(hi, *(m + spec_rad for m in means))
    pad = 0.05 * (hi - lo)
    ylim, xlim = (lo - pad, hi + pad), (0.0, print_s)
    names = ("fig6_baseline", "fig7_event_driven")
    captions = (
        (f"Fig. 6 analogue: observer-based baseline, {bl_ppr} PPR, {1 / T:g} Hz — position "
         f"error e_θ = θ_r − θ at the sample instants during printing (deviation "
         f"{base['deviation_rad']:.4f} rad)."),
        (f"Fig. 7 analogue: event-driven {spec['controller']['type']}, {edc_ppr} PPR — position "
         f"error e_θ = −ω_r e_t (eq. 5) at the pulses during printing (deviation "
         f"{edc['deviation_rad']:.4f} rad). Same axes as fig. 6."),
    )
    for r, (tw, ew), name, caption in zip(main, wins, names, captions):
        fig, ax = plots.position_error_plot(
            tw, ew, window_start_s=0.0, spec_rad=spec_rad,
            title=f"{r['controller']}, {r['ppr']} PPR, {speed:g} rad/s",
        )
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_xlabel("time since the start of printing [s]")
        out.figure(name, fig, caption)
    fig, ax = plots.position_error_plot(wins[0][0], wins[0][1], window_start_s=0.0, spec_rad=None,
                                        label=f"baseline, {bl_ppr} PPR, {1 / T:g} Hz", color="C0")
    plots.position_error_plot(wins[1][0], wins[1][1], window_start_s=0.0, spec_rad=None, ax=ax,
                              label=f"event-driven, {edc_ppr} PPR", color="C1",
                              title=f"Figs 6–7 overlaid, {speed:g} rad/s")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel("time since the start of printing [s]")
    out.figure("fig6_7_overlay", fig, "Both position-error traces on one axis.")

    # verdict
    both_ok = edc["spec_met"] and base["spec_met"]
    ratio = max(edc["deviation_rad"], base["deviation_rad"]) / max(
        min(edc["deviation_rad"], base["deviation_rad"]), 1e-300)
    similar = both_ok and ratio <= cmp_["similar_ratio"]
    verdict = "is reproduced" if similar else "is NOT reproduced"
    lines = [(
        f"**Verdict.** The paper's claim \"similar performance, both within spec\" {verdict} "
        f"here. Event-driven ({edc_ppr} PPR, {edc['update_rate_Hz']:.2f} Hz average; paper: "
        f"≈ 62 Hz): deviation {edc['deviation_rad']:.4f} rad "
        f"({'within' if edc['spec_met'] else 'NOT within'} the {spec_rad:g} rad spec). "
        f"Observer-based baseline ({bl_ppr} PPR, {base['update_rate_Hz']:.0f} Hz): deviation "
        f"{base['deviation_rad']:.4f} rad ({'within' if base['spec_met'] else 'NOT within'} "
        f"spec). Ratio of the larger to the smaller deviation: {ratio:.3f} (\"similar\" here "
        f"means ≤ {cmp_['similar_ratio']:g}). The paper reports ≈ 0.15 rad for both."
    )]
    if cal["enabled"]:
        lines.append(
            f"The event-driven deviation equals the {cal['target_deviation_rad']:g} rad target by "
            "construction (calibration); the baseline's deviation is the actual result of the "
            "comparison."
        )
    if cmp_["swap_resolutions"]:
        e12, b1 = rows[2], rows[3]

        def versus(other, own):
            if other["status"] != "ok":
                return "it fails"
            change = other["deviation_rad"] / own["deviation_rad"] - 1.0
            return f"{abs(change) * 100:.0f} % {'worse' if change > 0 else 'better'} than at its own resolution"

        lines.append(
            f"At the other's resolution: the event-driven controller at {bl_ppr} PPR (the same "
            f"{spec['controller']['type']} coefficients, now acting per 1/{bl_ppr} revolution, "
            f"not retuned) deviates by {e12['deviation_rad']:.4f} rad ({versus(e12, edc)}; status: "
            f"{e12['status']}); the baseline at {edc_ppr} PPR (same gains; the last pulse is "
            f"extrapolated over up to {2 * math.pi / speed / edc_ppr * 1e3:.1f} ms) deviates by "
            f"{b1['deviation_rad']:.4f} rad ({versus(b1, base)}; status: {b1['status']})."
        )
    n_sheets = print_s * d["sheets"][0]["pages_per_min"] / 60.0 if d["sheets"] else 0.0
    lines.append(
        f"Mismatch with the paper's text: at 80 pages/min, {print_s:g} s of printing passes "
        f"{n_sheets:.2f} sheet pitches, while section 4 speaks of 5 sheets in 5 s."
        if d["sheets"] else ""
    )
    out.text("\n\n".join(x for x in lines if x) + "\n")

    out.value("sheet_scale_factor" if cal["scale"] == "sheets" else f"{cal['scale']}_scale_factor", scale)
    out.value("calibration_iterations", calib["iterations"])
    out.value("print_s", print_s)
    out.value("settle_s", settle_s)
    for r, row in zip(runs, rows):
        tag = ("edc" if "event" in r["controller"] else "baseline") + f"_{r['ppr']}ppr"
        out.value(f"{tag}_deviation_rad", row["deviation_rad"])
        out.value(f"{tag}_spec_met", row["spec_met"])
        out.value(f"{tag}_update_rate_Hz", row["update_rate_Hz"])
        out.value(f"{tag}_status", row["status"])
    out.value("similar_performance_reproduced", bool(similar))
