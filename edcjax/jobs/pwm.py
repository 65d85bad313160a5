"""``kind = "pwm"``: the switching amplifier of lecture 6.4 under the time-driven baseline.

The motor gets an armature inductance L (third order, τ_e = L/R) and is fed by an
H-bridge (:mod:`edcjax.drive`) at f_pwm with supply V_s, bipolar or unipolar drive and
the switching delays of the lecture's TLE 6209 table. For every f_pwm of the sweep the
baseline (:func:`edcjax.simulate`, :class:`edcjax.TimeDriven`) runs with

- the **averaged** drive model (duty·V_s minus the dead-time effect, the third-order
  motor), and
- the **switched** drive model (every PWM period resolved: piecewise-constant motor
  voltage, the current ripple),

and the job reports the position deviation over the printing window, the current ripple
(largest peak-to-peak within a PWM period) and the fraction of saturated samples, against
the rule of thumb 10 T < τ_e (f_pwm > 10 R/L, lecture 6.4.4). Tables ``pwm_sweep``,
``switching_times``; figures ``ripple_vs_fpwm``, ``deviation_vs_fpwm``.

The **knee** is reported two ways: the f_pwm above which the switched model's deviation
stays within ``knee_tolerance`` (5 %) of the averaged model's, and the f_pwm at which the
ripple has fallen to half of its low-frequency plateau (2 V_s/R for bipolar drive).

Config::

    kind = "pwm"
    [motor]      # eq. (1) keys and inductance_H (required, > 0)
    [reference] [disturbance] [baseline] [simulation]   # simulation: settle_s, print_s
    [pwm]
    supply_V = 24.0
    modes = ["bipolar", "unipolar"]
    f_pwm_Hz = [250.0, 500.0, ...]      # each a whole number of periods per T_s
    switching = "typ"                   # TLE 6209 column "typ" | "max", or "ideal"
    dead_time_s = 0.0                   # inserted before every turn-on (bipolar)
    knee_tolerance = 0.05
"""

from __future__ import annotations

import copy
import math

import numpy as np

from ..config import (Checker, ConfigError, baseline_budget, validate_baseline_experiment,
                      window_sizes)
from ..progress import track

__all__ = ["run", "validate"]
FAST_SETTLE_S = 0.5
FAST_PRINT_S = 0.5
FAST_N_FREQUENCIES = 4


def validate(config: dict) -> dict:
    """Check a ``kind = "pwm"`` config (one-line ConfigError naming the key)."""
    from ..drive import DRIVE_MODES, PWMDrive, SwitchingTimes

    out = validate_baseline_experiment(config, "pwm", ("pwm",))
    if out["inductance_H"] is None:
        raise ConfigError("motor.inductance_H", "is required (the switched model needs L)")
    p = Checker(config.get("pwm"), "pwm")
    Vs = p.float("supply_V", 24.0, gt=0)
    modes = p.raw("modes", ["bipolar", "unipolar"])
    if not isinstance(modes, list) or not modes or any(m not in DRIVE_MODES for m in modes):
        raise ConfigError("pwm.modes", f"must be a non-empty list of {list(DRIVE_MODES)}, got {modes!r}")
    freqs = p.floats("f_pwm_Hz")
    if freqs is None:
        freqs = [250.0 * m for m in (1, 2, 4, 8, 16, 32, 64, 160)]
    Ts = out["baseline"]["sample_period_s"]
    for f in freqs:
        if not f > 0:
            raise ConfigError("pwm.f_pwm_Hz", f"entries must be > 0, got {f}")
        r = f * Ts
        if abs(r - round(r)) > 1e-6 * max(r, 1.0) or round(r) < 1:
            raise ConfigError("pwm.f_pwm_Hz", f"{f:g} Hz is not a whole number of PWM periods "
                              f"per sample (T_s = {Ts:g} s)")
    sw = p.str("switching", "typ", choices=("typ", "max", "ideal"))
    times = SwitchingTimes.ideal() if sw == "ideal" else SwitchingTimes.tle6209(sw)
    dead = p.float("dead_time_s", 0.0, ge=0)
    for f in freqs:
        if dead >= 1.0 / f:
            raise ConfigError("pwm.dead_time_s", f"{dead:g} s is longer than the PWM period "
                              f"{1.0 / f:g} s at {f:g} Hz")
    for f in freqs:
        try:
            PWMDrive(supply_V=Vs, f_pwm_Hz=f, switching=times, dead_time_s=dead).check("pwm")
        except ValueError as exc:
            msg = str(exc)
            key = msg.split(" ", 1)[0]
            raise ConfigError(key, msg[len(key):].strip()) from None
    # Work: each (mode, f_pwm, model) run, the switched model resolving every PWM period in
    # a few segments per sample (about 4 f_pwm T_s sub-steps), the averaged one with
    # T_s / (τ_e/4) sub-steps.
    tau_e = out["inductance_H"] / out["spec"]["motor"]["resistance_ohm"]
    sub = max(out["baseline"]["substeps"], math.ceil(Ts / (0.25 * tau_e)), 4 * max(freqs) * Ts)
    baseline_budget(out["baseline"], print_s=out["simulation"]["print_s"],
                    settle_s=out["simulation"]["settle_s"], batch=2 * len(modes) * len(freqs) + 1,
                    substeps=sub, trace=False)
    out["pwm"] = {
        "supply_V": Vs, "modes": list(modes), "f_pwm_Hz": sorted(freqs), "switching": sw,
        "dead_time_s": dead, "knee_tolerance": p.float("knee_tolerance", 0.05, gt=0, lt=1),
    }
    p.reject_unknown()
    return out


def _baseline_spec(cfg: dict) -> dict:
    """The spec dict of the baseline on the third-order motor, for :mod:`edcjax.builder`."""
    spec = cfg["spec"]
    bl = dict(cfg["baseline"])
    kff = spec["controller"].get("feedforward_gain_V_s_per_rad")
    if kff is not None:
        bl["feedforward_gain_V_s_per_rad"] = kff
    return {**spec, "motor": {**spec["motor"], "inductance_H": cfg["inductance_H"]},
            "baseline": bl}


def _fast(cfg):
    cfg = copy.deepcopy(cfg)
    cfg["simulation"]["settle_s"] = min(cfg["simulation"]["settle_s"], FAST_SETTLE_S)
    cfg["simulation"]["print_s"] = min(cfg["simulation"]["print_s"], FAST_PRINT_S)
    return cfg


def _knee_deviation(sub, tol):
    """Lowest f_pwm from which on the switched deviation is within tol of the averaged one."""
    f = sub["f_pwm_Hz"].to_numpy()
    ok = (np.abs(sub["deviation_switched_rad"] / sub["deviation_averaged_rad"] - 1.0) <= tol).to_numpy()
    knee = math.nan
    for i in range(len(f) - 1, -1, -1):
        if not ok[i]:
            break
        knee = f[i]
    return knee


def _knee_ripple(sub, plateau):
    """f_pwm where the ripple crosses half its plateau (log-log interpolation)."""
    f = sub["f_pwm_Hz"].to_numpy()
    r = sub["current_ripple_A"].to_numpy()
    half = 0.5 * plateau
    for i in range(len(f) - 1):
        if r[i] >= half > r[i + 1]:
            x = (math.log(r[i]) - math.log(half)) / (math.log(r[i]) - math.log(r[i + 1]))
            return float(math.exp(math.log(f[i]) + x * (math.log(f[i + 1]) - math.log(f[i]))))
    return math.nan


def run(cfg: dict, out, *, fast: bool = False) -> None:
    import jax
    import matplotlib.pyplot as plt
    import pandas as pd

    from .. import plots  # noqa: F401
    from ..builder import scenario_from_spec
    from ..drive import PWMDrive, SwitchingTimes, TLE6209_TABLE, edge_delays
    from ..loops import TimeDriven, Window
    from ..result import SaveAt
    from ..scenario import Actuator
    from ..simulation import simulate
    from ..status import status_message

    if not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
    if fast:
        cfg = _fast(cfg)
    p, bl = cfg["pwm"], cfg["baseline"]
    L = cfg["inductance_H"]
    R = cfg["spec"]["motor"]["resistance_ohm"]
    tau_e = L / R
    f_rule = 10.0 / tau_e
    freqs = p["f_pwm_Hz"]
    if fast and len(freqs) > FAST_N_FREQUENCIES:
        idx = np.unique(np.round(np.linspace(0, len(freqs) - 1, FAST_N_FREQUENCIES)).astype(int))
        freqs = [freqs[i] for i in idx]
    times = SwitchingTimes.ideal() if p["switching"] == "ideal" else SwitchingTimes.tle6209(p["switching"])
    spec = _baseline_spec(cfg)
    sim = cfg["simulation"]
    window = Window.of(*window_sizes(spec["reference"]["speed_rad_s"], print_s=sim["print_s"],
                                     settle_s=sim["settle_s"], ppr=bl["ppr"],
                                     sample_period_s=bl["sample_period_s"]))

    def loop(substeps):
        return TimeDriven(sample_period_s=bl["sample_period_s"], substeps=substeps,
                          min_speed_fraction=sim["min_speed_fraction"],
                          max_speed_fraction=sim["max_speed_fraction"])

    # The averaged runs need h below τ_e: sub-steps per sample.
    sub_avg = max(bl["substeps"], math.ceil(bl["sample_period_s"] / (0.25 * tau_e)))

    ideal_spec = {**spec, "baseline": {**spec["baseline"], "voltage_limit_V": p["supply_V"]}}
    ideal = simulate(scenario_from_spec(ideal_spec, "baseline"), loop(sub_avg), window,
                     saveat=SaveAt(trace=False)).summary
    sc = scenario_from_spec(spec, "baseline")
    rows = []
    for mode in p["modes"]:
        for f in track(freqs, f"pwm {mode}", unit="frequency"):
            res = {}
            for model in ("averaged", "switched"):
                drv = PWMDrive(supply_V=p["supply_V"], f_pwm_Hz=f, mode=mode, model=model,
                               switching=times, dead_time_s=p["dead_time_s"])
                s = simulate(sc.replace(actuator=Actuator(drive=drv)),
                             loop(sub_avg if model == "averaged" else 2), window,
                             saveat=SaveAt(trace=False)).summary
                jax.block_until_ready(s)
                res[model] = s
            a, sw = res["averaged"], res["switched"]
            rows.append({
                "mode": mode, "f_pwm_Hz": f, "pwm_period_s": 1.0 / f,
                "tau_e_over_T": tau_e * f, "rule_10T_lt_tau_e": bool(10.0 / f < tau_e),
                "deviation_averaged_rad": float(a.deviation_rad),
                "deviation_switched_rad": float(sw.deviation_rad),
                "switched_vs_averaged": float(sw.deviation_rad) / float(a.deviation_rad) - 1.0,
                "current_ripple_A": float(sw.current_ripple_A),
                "mean_position_error_switched_rad": float(sw.mean_position_error_rad),
                "saturated_fraction": float(sw.saturated_fraction),
                "dead_time_voltage_error_V": -p["supply_V"] * times.effective_dead_time_s(p["dead_time_s"]) * f
                if mode == "bipolar" else math.nan,
                "status": status_message(int(sw.status)) if int(a.status) == 0 else status_message(int(a.status)),
            })
    frame = pd.DataFrame(rows)

    knees = []
    for mode, sub in frame.groupby("mode", sort=False):
        plateau = (2.0 if mode == "bipolar" else 1.0) * p["supply_V"] / R
        knees.append({"mode": mode, "rule_f_pwm_Hz": f_rule,
                      "knee_deviation_f_pwm_Hz": _knee_deviation(sub, p["knee_tolerance"]),
                      "knee_ripple_half_f_pwm_Hz": _knee_ripple(sub, plateau),
                      "ripple_plateau_A": plateau})
    knee_frame = pd.DataFrame(knees)

    trow = [{"quantity": k, "typ_us": v[0] * 1e6, "max_us": v[1] * 1e6} for k, v in TLE6209_TABLE.items()]
    for k, v in edge_delays(times, p["dead_time_s"]).items():
        trow.append({"quantity": f"edge delay {k} (used, {p['switching']})", "typ_us": v * 1e6, "max_us": math.nan})
    trow.append({"quantity": "t_eff (bipolar dead-time error)", "typ_us":
                 times.effective_dead_time_s(p["dead_time_s"]) * 1e6, "max_us": math.nan})

    out.text(
        "## Switching amplifier (lecture 6.4)\n\n"
        f"Time-driven baseline ({bl['ppr']} PPR, T_s = {bl['sample_period_s'] * 1e3:g} ms) on the "
        f"third-order motor, L = {L * 1e3:g} mH, R = {R:g} Ω: τ_e = L/R = {tau_e * 1e3:.3g} ms, so "
        f"the rule of thumb 10 T < τ_e asks for f_pwm > {f_rule:g} Hz. H-bridge at V_s = "
        f"{p['supply_V']:g} V, switching times: {p['switching']} (TLE 6209 table), dead time "
        f"{p['dead_time_s']:g} s. Without a PWM amplifier (ideal source, same saturation) the "
        f"deviation is {float(ideal.deviation_rad):.6g} rad.")
    out.table("pwm_sweep", frame,
              "Per drive mode and f_pwm: deviation with the averaged and the switched drive "
              "model, their relative difference, the current ripple (largest peak-to-peak within "
              "a PWM period, switched model), the fraction of saturated samples, and the bipolar "
              "dead-time voltage error −V_s·t_eff·f_pwm (for positive current).")
    out.table("pwm_knee", knee_frame,
              f"The knee against the rule 10 T < τ_e (f_pwm > {f_rule:g} Hz): the lowest f_pwm from "
              f"which on the switched deviation is within {p['knee_tolerance']:.0%} of the averaged "
              "one, and where the ripple has fallen to half its plateau.")
    out.table("switching_times", pd.DataFrame(trow),
              "The lecture's TLE 6209 table and the output-edge delays derived from it.")

    for name, col, ylabel in (("ripple_vs_fpwm", "current_ripple_A", "current ripple p-p [A]"),
                              ("deviation_vs_fpwm", "deviation_switched_rad", "deviation [rad]")):
        fig, ax = plt.subplots(figsize=(7.0, 3.6))
        for i, (mode, sub) in enumerate(frame.groupby("mode", sort=False)):
            ax.loglog(sub["f_pwm_Hz"], sub[col], "o-", color=f"C{i}", label=f"{mode}, switched")
            if col == "deviation_switched_rad":
                ax.loglog(sub["f_pwm_Hz"], sub["deviation_averaged_rad"], "s--", color=f"C{i}",
                          mfc="none", label=f"{mode}, averaged")
        ax.axvline(f_rule, color="C3", ls=":", label="10 T = τ_e")
        ax.set_xlabel("PWM frequency f_pwm [Hz]")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        out.figure(name, fig, f"{ylabel} against f_pwm; dotted: the rule of thumb f_pwm = 10 R/L.")

    out.value("tau_e_s", tau_e)
    out.value("rule_f_pwm_Hz", f_rule)
    out.value("deviation_ideal_source_rad", float(ideal.deviation_rad))
    for k in knees:
        out.value(f"knee_deviation_f_pwm_Hz_{k['mode']}", k["knee_deviation_f_pwm_Hz"])
        out.value(f"knee_ripple_half_f_pwm_Hz_{k['mode']}", k["knee_ripple_half_f_pwm_Hz"])
    top = frame[frame["f_pwm_Hz"] == frame["f_pwm_Hz"].max()]
    for _, r in top.iterrows():
        out.value(f"switched_vs_averaged_at_max_f_{r['mode']}", float(r["switched_vs_averaged"]))
