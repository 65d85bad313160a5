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
   bisection (:func:`edcjax.calibration.calibrate_scale`), which the report records.
2. Run the **baseline** (:func:`edcjax.simulate` with :class:`edcjax.TimeDriven`,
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

Timing (docs/timing.md §9): ``[controller.timing]``, ``[baseline.timing]``,
``[[processor.tasks]]`` and ``[baseline]``'s clock and fault keys act (both controllers are
built by :func:`edcjax.builder.scenario_from_spec`). ``[encoder]``'s clock and fault keys are
refused: the event-driven runs rebuild the encoder at each PPR.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ..calibration import SCALE_CHOICES, calibrate_scale, scaled_disturbance
from ..config import (ConfigError, baseline_budget, check_budget, refuse_unmodelled, validate_baseline,
                      validate_scenario_spec, validate_simulation, validate_top_level, window_sizes)
from ..schema import Table, option, quantity
from ..schema import validate as validate_table

__all__ = ["FAST_PRINT_S", "FAST_SETTLE_S", "run", "validate"]

FAST_PRINT_S = 1.5
FAST_SETTLE_S = 1.0
PAPER_DEVIATION_RAD = 0.15  # section 4: "for both controllers about 0.15 rad"
EDC_TUNING_PARAMETERS = 2  # K_p, K_d (section 5)
BASELINE_TUNING_PARAMETERS = 4  # two observer gains, K_p, K_d (section 5)


# --------------------------------------------------------------------------- validation
class CalibrationTable(Table):
    """``[calibration]``: the disturbance scale that makes the event-driven deviation the
    paper's (:func:`edcjax.calibration.calibrate_scale`, bisection)."""

    enabled: bool = option(True, description="calibrate (false: the disturbance as given)")
    target_deviation_rad: float = quantity(
        PAPER_DEVIATION_RAD, unit="rad", gt=0,
        description="event-driven deviation to calibrate to (section 4: about 0.15 rad)")
    scale: Literal[SCALE_CHOICES] = option(  # type: ignore[valid-type]
        "sheets", description="what is scaled: the sheet torques, the sine amplitudes or all")
    tolerance_rad: float = quantity(1e-4, unit="rad", gt=0, description="bisection tolerance")
    max_iterations: int = quantity(60, unit="1", ge=1, le=1000, description="bisection steps at most")


class ComparisonTable(Table):
    """``[comparison]``: how the two controllers are compared."""

    spec_deviation_rad: float = quantity(0.25, unit="rad", gt=0,
                                         description="the deviation spec (section 2)")
    swap_resolutions: bool = option(
        True, description="also run each controller at the other's encoder resolution")
    similar_ratio: float = quantity(1.3, unit="1", ge=1,
                                    description="deviations within this ratio are 'similar'")


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it."""
    title = validate_top_level(config, "compare", ("baseline", "calibration", "comparison"),
                               seed=False)["title"]
    # The event-driven runs rebuild [encoder] at each PPR (its own and the baseline's): the
    # clock and fault keys of the configured encoder would be dropped. The update timings and
    # the baseline's own encoder keys act (both controllers are built by the builder).
    refuse_unmodelled(config, "compare", encoders=("encoder",))
    spec = validate_scenario_spec(config)
    sim_table = config.get("simulation")
    if isinstance(sim_table, dict):
        for name in ("n_pulses", "settle_pulses"):
            if name in sim_table:
                raise ConfigError(
                    f"simulation.{name}",
                    "the comparison runs both controllers on the same time window: "
                    "give print_s and settle_s",
                )
        # The paper's window (section 4: 2 s of settling, 5 s of printing) where not given.
        sim_table = {"print_s": 5.0, "settle_s": 2.0, **sim_table}
    sim = validate_simulation({"simulation": sim_table}, spec)
    print_s, settle_s = float(sim_table["print_s"]), float(sim_table["settle_s"])
    sim.update(print_s=print_s, settle_s=settle_s)
    baseline = validate_baseline(config, spec)

    cal = validate_table(CalibrationTable, config.get("calibration"), "calibration").model_dump()
    dist = spec["disturbance"]
    if cal["enabled"]:
        need = {"sheets": ("sheets",), "sines": ("sine",), "all": ("sheets", "sine")}[cal["scale"]]
        if not any(dist[k] for k in need):
            raise ConfigError(
                "calibration.scale",
                f"{cal['scale']!r} needs at least one disturbance.{' or disturbance.'.join(need)} entry",
            )

    comparison = validate_table(ComparisonTable, config.get("comparison"), "comparison").model_dump()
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
def _spec(cfg: dict, ppr: int) -> dict:
    """The spec dict of both controllers at encoder resolution ``ppr``: the scenario tables,
    ``simulation`` and ``baseline`` (with the shared K_ff), for :mod:`edcjax.builder`."""
    spec = {**cfg["spec"], "encoder": {"ppr": int(ppr)}, "simulation": cfg["simulation"]}
    bl = {**cfg["baseline"], "ppr": int(ppr)}
    kff = cfg["spec"]["controller"].get("feedforward_gain_V_s_per_rad")
    if kff is not None:  # both controllers share u_ff = K_ff ω_r (eq. 6)
        bl["feedforward_gain_V_s_per_rad"] = kff
    spec["baseline"] = bl
    return spec


# --------------------------------------------------------------------------- figures
def sheet_passages_s(sheets, t_s, position_error_rad, speed_rad_s: float):
    """Times at which each sheet's leading and trailing edges pass the nip, for figs 6–7.

    ``sheets`` is the :class:`edcjax.disturbances.SheetTrain` the run used: sheet j of a
    train enters at θ_j = first_sheet_rad + j · pitch_rad and leaves at θ_j +
    nip_length_rad (the centres of its entry and exit ramps). The motor angle at update k
    is θ_k = ω_r t_k − e_θ,k (e_θ = θ_r − θ with θ_r = ω_r t, eq. 5), so an edge's time is
    θ_k → t_k interpolated at the edge angle (θ_k increases: ω > 0 throughout a run).

    Returns ``(entry_s, exit_s)``, paired, sorted by entry, for every sheet in the nip at
    some time of the trace; an edge outside the trace's angle range is ∓inf.
    """
    t = np.asarray(t_s, dtype=float)
    theta = speed_rad_s * t - np.asarray(position_error_rad, dtype=float)
    lo, hi = float(theta[0]), float(theta[-1])
    entries, exits = [], []
    for first, pitch, length in zip(np.atleast_1d(np.asarray(sheets.first_sheet_rad, dtype=float)),
                                    np.atleast_1d(np.asarray(sheets.pitch_rad, dtype=float)),
                                    np.atleast_1d(np.asarray(sheets.nip_length_rad, dtype=float)),
                                    strict=True):
        j0 = max(0, math.floor((lo - first - length) / pitch))
        j1 = math.ceil((hi - first) / pitch)
        j = np.arange(j0, j1 + 1)
        a, b = first + j * pitch, first + j * pitch + length
        keep = (b >= lo) & (a <= hi)
        entries.append(np.interp(a[keep], theta, t, left=-np.inf, right=np.inf))
        exits.append(np.interp(b[keep], theta, t, left=-np.inf, right=np.inf))
    entry, exit_ = np.concatenate(entries), np.concatenate(exits)
    order = np.argsort(entry, kind="stable")
    return entry[order], exit_[order]


# --------------------------------------------------------------------------- the job
def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Run the comparison and write its tables, figures and verdict through ``out``."""
    import jax

    import pandas as pd

    from .. import plots
    from ..builder import loop_from_spec, scenario_from_spec
    from ..loops import Window
    from ..simulation import simulate
    from ..status import status_message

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
    dtype = "float32" if sim["dtype"] == "float32" else None
    edc_spec = _spec(cfg, edc_ppr)
    edc_loop = loop_from_spec(edc_spec)
    base_dist = scenario_from_spec(edc_spec).disturbance

    # 1. calibration on the event-driven controller at its own resolution
    if cal["enabled"]:
        calib = calibrate_scale(
            scenario_from_spec(edc_spec, disturbance=base_dist, dtype=dtype), edc_loop,
            Window.of(*window_sizes(speed, print_s=print_s, settle_s=settle_s, ppr=edc_ppr)),
            target_deviation_rad=cal["target_deviation_rad"], which=cal["scale"],
            tolerance_rad=cal["tolerance_rad"], max_iterations=cal["max_iterations"],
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
        sp = _spec(cfg, ppr)
        res = simulate(scenario_from_spec(sp, disturbance=dist, dtype=dtype), loop_from_spec(sp),
                       Window.of(n, settle))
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
        sp = _spec(cfg, ppr)
        res = simulate(scenario_from_spec(sp, "baseline", disturbance=dist, dtype=dtype),
                       loop_from_spec(sp, "baseline"), Window.of(n, settle))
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

    # figures: same axes for fig 6 and fig 7, with the sheets' passages through the nip
    def window(r):  # rows after the settling updates, time measured from settle_s
        return r["t"][r["settle"]:] - settle_s, r["e"][r["settle"]:]

    def passages(r):  # sheet entry/exit times of this run, from the start of printing
        t, e = r["t"][r["settle"]:], r["e"][r["settle"]:]
        entry, exit_ = sheet_passages_s(dist.sheets, t, e, speed)
        return entry - settle_s, exit_ - settle_s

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
    sheet_text = (f" Shaded: a sheet in the nip ({d['sheets'][0]['pages_per_min']:g} pages/min; "
                  "solid line: entry of its leading edge, dashed: exit of its trailing edge, "
                  "from the disturbance's sheet schedule and the run's own angle)."
                  if d["sheets"] else "")
    captions = (
        (f"Paper fig. 6 analogue: observer-based baseline, {bl_ppr} PPR, {1 / T:g} Hz — position "
         f"error e_θ = θ_r − θ at the sample instants during printing (deviation "
         f"{base['deviation_rad']:.4f} rad).{sheet_text}"),
        (f"Paper fig. 7 analogue: event-driven {spec['controller']['type']}, {edc_ppr} PPR — position "
         f"error e_θ = −ω_r e_t (eq. 5) at the pulses during printing (deviation "
         f"{edc['deviation_rad']:.4f} rad). Same axes as fig. 6.{sheet_text}"),
    )
    fig_refs = ("Paper fig. 6", "Paper fig. 7")
    for r, (tw, ew), name, caption, ref in zip(main, wins, names, captions, fig_refs, strict=True):
        fig, ax = plots.position_error_plot(
            tw, ew, window_start_s=0.0, spec_rad=spec_rad,
            title=f"{ref} analogue: {r['controller']}, {r['ppr']} PPR, {speed:g} rad/s",
        )
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_xlabel("time since the start of printing [s]")
        if d["sheets"]:
            plots.mark_sheet_passages(ax, *passages(r))
        out.figure(name, fig, caption)
    fig, ax = plots.position_error_plot(wins[0][0], wins[0][1], window_start_s=0.0, spec_rad=None,
                                        label=f"baseline, {bl_ppr} PPR, {1 / T:g} Hz", color="C0")
    plots.position_error_plot(wins[1][0], wins[1][1], window_start_s=0.0, spec_rad=None, ax=ax,
                              label=f"event-driven, {edc_ppr} PPR", color="C1",
                              title=f"Paper figs 6–7 overlaid, {speed:g} rad/s")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel("time since the start of printing [s]")
    if d["sheets"]:
        plots.mark_sheet_passages(ax, *passages(runs[0]))
    out.figure("fig6_7_overlay", fig, "Both position-error traces on one axis (dashed: each "
               "trace's mean over the window; band: mean ± deviation)." + (
                   sheet_text.replace("the run's own angle", "the event-driven run's angle")))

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
        if d["sheets"] and not fast else ""  # a --fast window is short on purpose
    )
    out.text("\n\n".join(x for x in lines if x) + "\n")

    out.value("sheet_scale_factor" if cal["scale"] == "sheets" else f"{cal['scale']}_scale_factor", scale)
    out.value("calibration_iterations", calib["iterations"])
    out.value("print_s", print_s)
    out.value("settle_s", settle_s)
    for r, row in zip(runs, rows, strict=True):
        tag = ("edc" if "event" in r["controller"] else "baseline") + f"_{r['ppr']}ppr"
        out.value(f"{tag}_deviation_rad", row["deviation_rad"])
        out.value(f"{tag}_spec_met", row["spec_met"])
        out.value(f"{tag}_update_rate_Hz", row["update_rate_Hz"])
        out.value(f"{tag}_status", row["status"])
    out.value("similar_performance_reproduced", bool(similar))
