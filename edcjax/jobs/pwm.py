"""``kind = "pwm"``: the switching amplifier of lecture 6.4 under the time-driven baseline.

The motor gets an armature inductance L (third order, τ_e = L/R) and is fed by an
H-bridge (:mod:`edcjax.drive`) at f_pwm with supply V_s, bipolar or unipolar drive and
the switching delays of the lecture's TLE 6209 table. For every f_pwm of the sweep the
baseline (:func:`edcjax.simulate`, :class:`edcjax.TimeDriven`) runs with

- the **averaged** drive model (the period-average voltage for the mean current:
  duty·V_s, the dead-time error of each edge, the DCM voltage of unipolar drive;
  :meth:`edcjax.drive.PWMDrive.mean_voltage`), and
- the **switched** drive model (every PWM period resolved: the current direction at each
  edge, diode freewheeling with discontinuous conduction, the current ripple),

and the job reports the position deviation over the printing window, the current ripple
(largest peak-to-peak within a PWM period) and the fraction of saturated samples, against
the rule of thumb 10 T < τ_e (f_pwm > 10 R/L, lecture 6.4.4). Tables ``pwm_sweep``,
``switching_times``; figures ``ripple_vs_fpwm``, ``deviation_vs_fpwm``.

The **knee** is reported three ways: the f_pwm above which the switched model's deviation
stays within ``knee_tolerance`` (5 %) of the averaged model's, the f_pwm at which the
ripple has fallen to half of its T → ∞ plateau at the operating point (2 V_s/R bipolar;
(V_s − e_b)/R unipolar, which is in DCM there: the current never goes negative), and the
f_pwm from which on both rule criteria below hold.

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
    knee_tolerance = 0.05               # rule criterion X: |switched/averaged − 1| ≤ X
    ripple_fraction = 0.1               # rule criterion Y: ripple ≤ Y · plateau

**The rule graded** (:func:`grade_rule`): an f_pwm is *fast enough* when the switched
deviation is within X = ``knee_tolerance`` of the small-ripple limit's (the averaged model
with one current direction per period and no DCM: what 10 T < τ_e promises the amplifier
acts as) and the ripple is below
Y = ``ripple_fraction`` of its T → ∞ plateau. X = 5 %: the two models differ only in the
resolved switching, and 5 % of the ≈ 0.12 rad deviation is 0.006 rad, 2.4 % of the 0.25 rad
spec: a difference no reader of the deviation would act on. Y = 10 %: the current's slope
is at most plateau·R/L, so over one period it changes by at most (T/τ_e)·plateau, and the
rule's 10 T = τ_e promises a ripple below 10 % of the plateau for every duty and mode (in
continuous conduction at D = ½ it is T/(4 τ_e), 2.5 %). The rule holds (``yes``) when every
swept f_pwm ≥ 10 R/L is fast enough in every mode and some f_pwm below is not; ``partly`` when
it is fast enough below as well.

**Reference** (:mod:`edcjax.pwm_reference`, independent of the JAX path): the analytic
constant-duty steady state at the operating point (the duty that gives the mean current at
ω_r, constant back-EMF, ideal switches): the ripple, whether unipolar drive conducts
discontinuously (DCM), and a static estimate of the shift of the mean position error that
DCM causes under the PD loop, Δu/K_p (the loop needs a smaller command, having no integrator).
The averaged model is an approximation where the ripple is not small: its ripple triangle
and DCM durations are the straight-line limit of the exponential pieces.

Timing (docs/timing.md §9): ``[controller.timing]``, ``[baseline.timing]``, the tasks and
``[encoder]``'s clock and fault keys are refused (the drive replaces the baseline's actuator;
the event-driven controller is not run). ``[baseline]``'s clock and fault keys act.
"""

from __future__ import annotations

import copy
import math
from typing import Literal

import numpy as np

from ..config import ConfigError, baseline_budget, refuse_unmodelled, validate_baseline_experiment, window_sizes
from ..progress import track
from ..schema import Table, option, quantity
from ..schema import validate as validate_table

__all__ = ["run", "validate"]
FAST_SETTLE_S = 0.5
FAST_PRINT_S = 0.5
FAST_N_FREQUENCIES = 4


DEFAULT_F_PWM_HZ = [250.0 * m for m in (1, 2, 4, 8, 16, 32, 64, 160)]


class PwmTable(Table):
    """``[pwm]``: the H-bridge (:mod:`edcjax.drive`) and the f_pwm sweep."""

    supply_V: float = quantity(24.0, unit="V", gt=0, description="V_s, the bridge's supply")
    modes: list = option(default_factory=lambda: ["bipolar", "unipolar"],
                         description='drive modes swept: "bipolar" and/or "unipolar"')
    f_pwm_Hz: list[float] = option(default_factory=lambda: list(DEFAULT_F_PWM_HZ),
                                   description="PWM frequencies swept, each a whole number of periods per T_s")
    switching: Literal["typ", "max", "ideal"] = option(
        "typ", description='switching delays: TLE 6209 column "typ" | "max", or "ideal"')
    dead_time_s: float = quantity(0.0, unit="s", ge=0,
                                  description="dead time inserted before every turn-on (bipolar)")
    knee_tolerance: float = quantity(0.05, unit="1", gt=0, lt=1,
                                     description="rule criterion X: |switched/averaged − 1| ≤ X")
    ripple_fraction: float = quantity(0.1, unit="1", gt=0, lt=1,
                                      description="rule criterion Y: ripple ≤ Y · plateau")

    def check(self, prefix: str) -> None:
        from ..drive import DRIVE_MODES

        modes = self.modes
        if not modes or any(m not in DRIVE_MODES for m in modes):
            raise ConfigError(f"{prefix}.modes", f"must be a non-empty list of {list(DRIVE_MODES)}, got {modes!r}")
        if not self.f_pwm_Hz:
            raise ConfigError(f"{prefix}.f_pwm_Hz", "must not be empty")
        for f in self.f_pwm_Hz:
            if not f > 0:
                raise ConfigError(f"{prefix}.f_pwm_Hz", f"entries must be > 0, got {f}")


def validate(config: dict) -> dict:
    """Check a ``kind = "pwm"`` config (one-line ConfigError naming the key)."""
    from ..drive import PWMDrive, SwitchingTimes

    out = validate_baseline_experiment(config, "pwm", ("pwm",))
    # The PWM runs replace the baseline's actuator by the drive (its delay and timing with it),
    # and the event-driven controller is not run: its timing and encoder keys would be ignored.
    # The baseline's own clock and fault keys act (its encoder is the builder's).
    refuse_unmodelled(config, "pwm", timing=("controller", "baseline"), encoders=("encoder",))
    if out["inductance_H"] is None:
        raise ConfigError("motor.inductance_H", "is required (the switched model needs L)")
    p = validate_table(PwmTable, config.get("pwm"), "pwm")
    Vs, freqs, sw, dead = p.supply_V, p.f_pwm_Hz, p.switching, p.dead_time_s
    Ts = out["baseline"]["sample_period_s"]
    for f in freqs:
        r = f * Ts
        if abs(r - round(r)) > 1e-6 * max(r, 1.0) or round(r) < 1:
            raise ConfigError("pwm.f_pwm_Hz", f"{f:g} Hz is not a whole number of PWM periods "
                              f"per sample (T_s = {Ts:g} s)")
    times = SwitchingTimes.ideal() if sw == "ideal" else SwitchingTimes.tle6209(sw)
    for f in freqs:
        if dead >= 1.0 / f:
            raise ConfigError("pwm.dead_time_s", f"{dead:g} s is longer than the PWM period "
                              f"{1.0 / f:g} s at {f:g} Hz")
    for f in freqs:
        try:
            PWMDrive(supply_V=Vs, f_pwm_Hz=f, switching=times, dead_time_s=dead).check("pwm")
        except ValueError as exc:
            msg = str(exc)
            name = msg.split(" ", 1)[0]
            raise ConfigError(name, msg[len(name):].strip()) from None
    # Work: each (mode, f_pwm, model) run, the switched model resolving every PWM period in
    # a few segments per sample (about 4 f_pwm T_s sub-steps), the averaged one with
    # T_s / (τ_e/4) sub-steps.
    tau_e = out["inductance_H"] / out["spec"]["motor"]["resistance_ohm"]
    sub = max(out["baseline"]["substeps"], math.ceil(Ts / (0.25 * tau_e)), 4 * max(freqs) * Ts)
    baseline_budget(out["baseline"], print_s=out["simulation"]["print_s"],
                    settle_s=out["simulation"]["settle_s"], batch=2 * len(p.modes) * len(freqs) + 1,
                    substeps=sub, trace=False)
    out["pwm"] = {
        "supply_V": Vs, "modes": list(p.modes), "f_pwm_Hz": sorted(freqs), "switching": sw,
        "dead_time_s": dead, "knee_tolerance": p.knee_tolerance, "ripple_fraction": p.ripple_fraction,
    }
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
    """Lowest f_pwm from which on the switched deviation is within tol of the small-ripple limit's."""
    f = sub["f_pwm_Hz"].to_numpy()
    ok = (np.abs(sub["deviation_switched_rad"] / sub["deviation_small_ripple_rad"] - 1.0) <= tol).to_numpy()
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


def _operating_point_reference(mode, f_pwm_Hz, *, supply_V, R, L, emf_V, current_A):
    """The analytic constant-duty steady state (:func:`edcjax.pwm_reference.steady_ripple`, ideal
    switches, constant speed) at the duty that delivers the operating point's mean current."""
    from scipy.optimize import brentq

    from ..pwm_reference import steady_ripple

    def ss(u):
        return steady_ripple(mode, u, supply_V=supply_V, f_pwm_Hz=f_pwm_Hz, resistance_ohm=R,
                             inductance_H=L, emf_V=emf_V)

    u = brentq(lambda u: ss(u)["i_mean_A"] - current_A, -supply_V, supply_V, xtol=1e-12)
    return {**ss(u), "u_V": u}


def _averaged_substeps(ref, substeps, sample_period_s, f_pwm_Hz, supply_V, R, L, emf_V, current_A):
    """RK4 sub-steps per sample for the averaged model: in DCM its current is stiff.

    The DCM voltage falls with the current (drive.mean_voltage: d₂ ∝ i), an extra resistance
    G = 2 L e_b / (d₁ T (V_s − e_b − R i)), so the current's rate is λ = (R + G)/L, far above
    R/L at small d₁. h λ ≤ 0.5 keeps RK4 accurate (and stable down to d₁/5, h λ < 2.78);
    with 16 sub-steps (h = τ_e/4) the unipolar 2 kHz loop ran unstable in the current and
    settled at a mean error of −26.8 rad instead of −11.4 rad.
    """
    if not ref["dcm"]:
        return substeps
    d1 = abs(ref["u_V"]) / supply_V
    room = max(supply_V - abs(emf_V) - R * abs(current_A), 1e-9)
    lam = (R + 2.0 * L * abs(emf_V) / (d1 * room / f_pwm_Hz)) / L
    return max(substeps, math.ceil(sample_period_s * lam / 0.5))


def grade_rule(frame, f_rule, deviation_tolerance, ripple_fraction):
    """Grade the lecture's rule 10 T < τ_e (6.4.4) on the sweep: the criteria and the verdict.

    At each (mode, f_pwm) the PWM counts as *fast enough* when both hold:

    - the switched model's deviation is within ``deviation_tolerance`` of the small-ripple
      limit's (``averaged_small_ripple``: the linear amplifier with its dead-time error that
      the rule promises; the ripple-aware averaged model would follow DCM too), and
    - the current ripple is below ``ripple_fraction`` of its T → ∞ plateau (the current is
      nearly constant over a period: the premise of averaging).

    The rule *holds* when every swept f_pwm ≥ 10 R/L is fast enough, in every mode, and some
    swept f_pwm below it is not (the rule separates): verdict ``yes``. Fast enough everywhere,
    also below the rule: ``partly`` (sufficient but conservative on this sweep). Some f_pwm above
    the rule not fast enough: ``no``. Returns (frame with a ``fast_enough`` column, dict).
    """
    frame = frame.copy()
    dev_ok = (frame["switched_vs_small_ripple"].abs() <= deviation_tolerance)
    rip_ok = frame["current_ripple_A"] <= ripple_fraction * frame["ripple_plateau_A"]
    frame["deviation_ok"], frame["ripple_ok"] = dev_ok, rip_ok
    frame["fast_enough"] = dev_ok & rip_ok
    above = frame["f_pwm_Hz"] >= f_rule
    holds_above = bool(frame.loc[above, "fast_enough"].all()) if above.any() else None
    fails_below = bool((~frame.loc[~above, "fast_enough"]).any()) if (~above).any() else None
    if holds_above is None or fails_below is None:
        verdict = "not computed"
    else:
        verdict = "yes" if holds_above and fails_below else ("partly" if holds_above else "no")
    return frame, {"holds_above": holds_above, "fails_below": fails_below, "verdict": verdict}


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
    m = cfg["spec"]["motor"]
    w_r = spec["reference"]["speed_rad_s"]
    K = m["torque_constant_Nm_per_A"]
    emf = K * w_r
    # The mean current at ω_r: damping plus the constant load (the sheets and sine average out).
    i_op = (m["damping_Nms_per_rad"] * w_r + cfg["spec"]["disturbance"]["load_Nm"]) / K
    u_lin = emf + R * i_op  # what a linear amplifier (and the averaged model in CCM) needs
    kp = bl["kp_V_per_rad"]

    def reference(mode, f):
        return _operating_point_reference(mode, f, supply_V=p["supply_V"], R=R, L=L, emf_V=emf,
                                          current_A=i_op)

    # T → ∞ (T = 100 τ_e): the ripple plateau of the knee, at the operating point's mean current.
    plateau = {mode: reference(mode, 0.01 / tau_e)["ripple_A"] for mode in p["modes"]}
    rows = []
    for mode in p["modes"]:
        for f in track(freqs, f"pwm {mode}", unit="frequency"):
            res = {}
            ref = reference(mode, f)
            for model in ("averaged", "averaged_small_ripple", "switched"):
                drv = PWMDrive(supply_V=p["supply_V"], f_pwm_Hz=f, mode=mode, model=model,
                               switching=times, dead_time_s=p["dead_time_s"])
                s = simulate(sc.replace(actuator=Actuator(drive=drv)),
                             loop(2 if model == "switched" else sub_avg if model != "averaged" else
                                  _averaged_substeps(ref, sub_avg, bl["sample_period_s"], f, p["supply_V"], R, L,
                                                     emf, i_op)), window,
                             saveat=SaveAt(trace=False)).summary
                jax.block_until_ready(s)
                res[model] = s
            a, sw, lim = res["averaged"], res["switched"], res["averaged_small_ripple"]
            rows.append({
                "mode": mode, "f_pwm_Hz": f, "pwm_period_s": 1.0 / f,
                "tau_e_over_T": tau_e * f, "rule_10T_lt_tau_e": bool(10.0 / f < tau_e),
                "deviation_averaged_rad": float(a.deviation_rad),
                "deviation_switched_rad": float(sw.deviation_rad),
                "switched_vs_averaged": float(sw.deviation_rad) / float(a.deviation_rad) - 1.0,
                "deviation_small_ripple_rad": float(lim.deviation_rad),
                "switched_vs_small_ripple": float(sw.deviation_rad) / float(lim.deviation_rad) - 1.0,
                "current_ripple_A": float(sw.current_ripple_A),
                "ripple_reference_A": ref["ripple_A"],
                "ripple_plateau_A": plateau[mode],
                "dcm_reference": ref["dcm"],
                "mean_position_error_averaged_rad": float(a.mean_position_error_rad),
                "mean_position_error_switched_rad": float(sw.mean_position_error_rad),
                # DCM raises the average voltage above D·V_s: the loop settles at a smaller
                # command, and with a PD (no integrator) at a mean error shifted by about
                # Δu/K_p from the linear amplifier's (the static estimate; the observer's
                # model of the amplifier is off by the same Δu, which the estimate ignores).
                "mean_error_shift_switched_rad": float(sw.mean_position_error_rad)
                - float(ideal.mean_position_error_rad),
                "mean_error_shift_static_estimate_rad": (ref["u_V"] - u_lin) / kp,
                "saturated_fraction": float(sw.saturated_fraction),
                "dead_time_voltage_error_V": -p["supply_V"] * times.effective_dead_time_s(p["dead_time_s"]) * f
                if mode == "bipolar" else math.nan,
                "status": status_message(int(sw.status)) if int(a.status) == 0 else status_message(int(a.status)),
            })
    frame = pd.DataFrame(rows)

    frame, grade = grade_rule(frame, f_rule, p["knee_tolerance"], p["ripple_fraction"])
    knees = []
    for mode, sub in frame.groupby("mode", sort=False):
        ok = sub["fast_enough"].to_numpy()
        fs = sub["f_pwm_Hz"].to_numpy()
        tail = np.flatnonzero(~ok)
        knees.append({"mode": mode, "rule_f_pwm_Hz": f_rule,
                      "knee_deviation_f_pwm_Hz": _knee_deviation(sub, p["knee_tolerance"]),
                      "knee_ripple_half_f_pwm_Hz": _knee_ripple(sub, plateau[mode]),
                      "knee_fast_enough_f_pwm_Hz": math.nan if tail.size and tail[-1] == len(fs) - 1
                      else float(fs[tail[-1] + 1] if tail.size else fs[0]),
                      "ripple_plateau_A": plateau[mode]})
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
              "a PWM period, switched model) and the analytic constant-duty ripple at the operating "
              "point (reference), whether that steady state is discontinuous (DCM), the mean "
              "position errors, their shift from the ideal source's (switched model) and the static "
              "estimate of that shift, Δu/K_p with Δu the extra command DCM makes unneeded, the "
              "fraction of saturated samples, the bipolar dead-time voltage error −V_s·t_eff·f_pwm "
              "(for positive current), and the rule criteria.")
    out.table("pwm_knee", knee_frame,
              f"The knee against the rule 10 T < τ_e (f_pwm > {f_rule:g} Hz): the lowest f_pwm from "
              f"which on the switched deviation is within {p['knee_tolerance']:.0%} of the small-ripple "
              "limit's; where the ripple has fallen to half its plateau (the T → ∞ ripple at the "
              "operating point: 2 V_s/R bipolar, (V_s − e_b)/R unipolar, which is in DCM there); "
              "and the lowest f_pwm from which both rule criteria hold.")
    out.table("switching_times", pd.DataFrame(trow),
              "The lecture's TLE 6209 table and the output-edge delays derived from it.")
    out.text(
        f"**Rule 10 T < τ_e graded.** An f_pwm counts as fast enough when the switched deviation is "
        f"within {p['knee_tolerance']:.0%} of the small-ripple limit's and the ripple is below "
        f"{p['ripple_fraction']:.0%} of its plateau. Every swept f_pwm ≥ {f_rule:g} Hz fast enough: "
        f"{grade['holds_above']}; some f_pwm below not: {grade['fails_below']}; verdict: "
        f"**{grade['verdict']}**.")

    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for i, (mode, sub) in enumerate(frame.groupby("mode", sort=False)):
        ax.loglog(sub["f_pwm_Hz"], sub["current_ripple_A"], "o-", color=f"C{i}", label=f"{mode}, switched (loop)")
        ax.loglog(sub["f_pwm_Hz"], sub["ripple_reference_A"], "x--", color=f"C{i}",
                  label=f"{mode}, reference (constant duty)")
        ax.axhline(plateau[mode], color=f"C{i}", lw=0.8, alpha=0.5)
        ax.axhline(p["ripple_fraction"] * plateau[mode], color=f"C{i}", lw=0.8, ls="-.", alpha=0.7,
                   label=f"{mode}: plateau and {p['ripple_fraction']:.0%} of it")
    ax.axvline(f_rule, color="C3", ls=":", label="10 T = τ_e")
    ax.set_xlabel("PWM frequency f_pwm [Hz]")
    ax.set_ylabel("current ripple p-p [A]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6)
    fig.tight_layout()
    out.figure("ripple_vs_fpwm", fig, "Current ripple against f_pwm: the switched model in the loop (largest "
               "peak-to-peak within a period) and the analytic constant-duty steady state at the operating "
               "point (edcjax.pwm_reference); thin lines: the T → ∞ plateau and the rule criterion; "
               "dotted: f_pwm = 10 R/L.")

    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for i, (mode, sub) in enumerate(frame.groupby("mode", sort=False)):
        ax.loglog(sub["f_pwm_Hz"], sub["deviation_switched_rad"], "o-", color=f"C{i}", label=f"{mode}, switched")
        ax.loglog(sub["f_pwm_Hz"], sub["deviation_averaged_rad"], "s--", color=f"C{i}", mfc="none",
                  label=f"{mode}, averaged (ripple, DCM)")
        ax.loglog(sub["f_pwm_Hz"], sub["deviation_small_ripple_rad"], "^:", color=f"C{i}", mfc="none", alpha=0.7,
                  label=f"{mode}, small-ripple limit")
    ax.axhline(0.25, color="k", ls="--", lw=1.0, label="spec 0.25 rad")
    ax.axvline(f_rule, color="C3", ls=":", label="10 T = τ_e")
    ax.set_xlabel("PWM frequency f_pwm [Hz]")
    ax.set_ylabel("deviation [rad]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out.figure("deviation_vs_fpwm", fig, "Position deviation over the printing window against f_pwm, "
               "switched and averaged drive model and the averaged model's small-ripple limit (the rule's "
               "criterion compares against it); dashed black: the paper's 0.25 rad spec; dotted red: f_pwm = 10 R/L.")

    out.value("tau_e_s", tau_e)
    out.value("rule_f_pwm_Hz", f_rule)
    out.value("deviation_ideal_source_rad", float(ideal.deviation_rad))
    out.value("mean_position_error_ideal_source_rad", float(ideal.mean_position_error_rad))
    out.value("rule_10T_deviation_tolerance", p["knee_tolerance"])
    out.value("rule_10T_ripple_fraction", p["ripple_fraction"])
    out.value("rule_10T_holds_above", grade["holds_above"])
    out.value("rule_10T_fails_below", grade["fails_below"])
    out.value("rule_10T_verdict", grade["verdict"])
    for k in knees:
        out.value(f"knee_fast_enough_f_pwm_Hz_{k['mode']}", k["knee_fast_enough_f_pwm_Hz"])
        out.value(f"knee_deviation_f_pwm_Hz_{k['mode']}", k["knee_deviation_f_pwm_Hz"])
        out.value(f"knee_ripple_half_f_pwm_Hz_{k['mode']}", k["knee_ripple_half_f_pwm_Hz"])
    top = frame[frame["f_pwm_Hz"] == frame["f_pwm_Hz"].max()]
    for _, r in top.iterrows():
        out.value(f"switched_vs_averaged_at_max_f_{r['mode']}", float(r["switched_vs_averaged"]))
