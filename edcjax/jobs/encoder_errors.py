"""``kind = "encoder-errors"``: encoder slot errors at 1 PPR against 12 PPR (paper §3.2,
docs/modelling.md §5: "with 1 PPR ... we do not have to deal anymore with inaccurate sensor
distributions").

**Slot errors.** Pulse j of a revolution occurs at θ = jΔθ + ε_j, ε_j static per encoder:
random slot-placement errors (``slot_error_rms_rad``, drawn once from ``seed``) plus the
disc's eccentricity seen by one read head, ε_j = (e/r)·sin(2πj/PPR + φ)
(``eccentricity_rad`` = run-out e over track radius r). The controller assumes jΔθ, so
the measured time error of eq. (4) is e_t = t_r(jΔθ) − t(jΔθ + ε_j) ≈ e_t,true − ε_j/ω_r.
The default magnitudes are those of a cheap moulded or printed 12-slot disc with a slot
track of r ≈ 10 mm: slot placement within ≈ 10 µm (ε rms 1 mrad) and a mounting run-out
of ≈ 20 µm (2 mrad).

**Where they hurt.** The event-driven H_c2 (eq. 9) differentiates the measured time error:
its D term K_d ω_e (e_t,k − e_t,k−1) sees the measured pulse interval, and a slot error
enters it as (ε_k − ε_k−1)/ω_r. With 1 PPR the same slot is measured every revolution:
ε_k − ε_k−1 = 0 and the measurement is exactly that of a perfect encoder (a constant ε
only moves the angle origin). With 12 PPR the interval error repeats every revolution
(741 Hz at 388 rad/s), far above the loop's bandwidth: the print barely sees it, but the
measured interval and the voltage do. For a like-for-like loop at 12 PPR the D gain is
scaled by PPR (``scale_kd_with_ppr``): K_d (e_k − e_k−1) ≈ K_d Δθ de/dθ, so K_d·PPR keeps
the derivative per radian of the 1 PPR design (the same closed loop, sampled 12× more
often); K_p is unchanged.

Per PPR the event-driven loop runs clean and with the errors (trace on); table
``encoder_errors``: deviation (the paper's "maximum deviation from the average position
error", true position), RMS of the measured pulse-interval error Δt_k − Δθ/ω_r (the D
term's input), RMS change of the measured e_t by the slot errors, and the control-effort
ripple, RMS of the pulse-to-pulse voltage step u_k − u_k−1; the analytic slot-induced
interval error rms((ε_k − ε_k−1))/ω_r beside the simulated one. Figure
``encoder_errors_contrast``: these signals at 1 PPR and 12 PPR, clean against slot errors.
The time-driven observer baseline (12 PPR, 250 Hz) runs the same way at every PPR: table
``encoder_errors_baseline`` (its observer filters the pulse stamps before its D term).
Timer quantisation (``baseline.timer_resolution_s``) and missed pulses (probability, fixed seed)
act on the baseline only.

Config::

    kind = "encoder-errors"
    [motor] [reference] [disturbance] [baseline] [simulation]   # as for kind = "pwm"
                                  # baseline.timer_resolution_s: the timer tick of its erroneous
                                  # runs (its clean runs stamp exactly)
    [controller]                  # the event-driven controller (default H_c2, Kp 1, Kd 12)
    [encoder_errors]
    pprs = [1, 12]
    slot_error_rms_rad = 1.0e-3
    eccentricity_rad = 2.0e-3
    eccentricity_phase_rad = 0.7
    seed = 1
    missed_pulse_probability = 0.0
    include_event_driven = true
    scale_kd_with_ppr = true      # event-driven K_d · PPR at PPR > 1
    zoom_s = 0.25                 # the figure's short window, from the start of printing

Timing (docs/timing.md §9): ``[controller.timing]``, ``[baseline.timing]`` and
``[[processor.tasks]]`` act (the runs are built by :func:`edcjax.builder.scenario_from_spec`).
The clock and fault keys of ``[encoder]`` and ``[baseline]`` are refused: each case builds its
own encoder.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from ..config import ConfigError, check_budget, refuse_unmodelled, validate_baseline_experiment, window_sizes
from ..schema import Table, option, quantity
from ..schema import validate as validate_table

__all__ = ["INTERVAL_RATIO_CRITERION", "interval_error_s", "predicted_slot_interval_rms_s", "run",
           "slot_errors", "validate"]

FAST_SETTLE_S = 0.5
FAST_PRINT_S = 0.5

INTERVAL_RATIO_CRITERION = math.sqrt(2.0)
"""12 PPR is "measurably worse" when slot errors raise the RMS of the measured pulse-interval
error by more than √2: for a slot-induced part uncorrelated with the disturbance-driven one,
(total/clean)² = 1 + (slot/clean)², so a ratio above √2 means the slot errors put more power
into the D term's input than the disturbance itself does (signal-to-slot-noise below 1)."""


def slot_errors(ppr: int, *, rms_rad: float, eccentricity_rad: float, phase_rad: float,
                seed: int) -> np.ndarray:
    """ε_j = random(rms, seed) + a·sin(2πj/PPR + φ), j = 0 … PPR−1."""
    rng = np.random.default_rng(int(seed))
    j = np.arange(int(ppr))
    return rms_rad * rng.standard_normal(int(ppr)) + eccentricity_rad * np.sin(2 * np.pi * j / ppr + phase_rad)


def predicted_slot_interval_rms_s(eps_rad: np.ndarray, speed_rad_s: float) -> float:
    """The slot errors' part of the measured pulse interval, from ε alone: pulse k is measured
    (ε_k − ε_k−1)/ω_r late relative to the interval before it (indices mod PPR, so over whole
    revolutions), RMS rms(ε_k − ε_k−1)/ω_r; exactly 0 at 1 PPR."""
    eps = np.asarray(eps_rad, float)
    return float(np.sqrt(np.mean((eps - np.roll(eps, 1)) ** 2)) / speed_rad_s)


def interval_error_s(time_error_s: np.ndarray) -> np.ndarray:
    """Measured pulse-interval error Δt_k − Δθ/ω_r = −(e_t,k − e_t,k−1), from e_t = t_r − t_m
    (eq. 4) at consecutive pulses: what the D term of H_c2 differentiates."""
    return -np.diff(np.asarray(time_error_s, float))


class EncoderErrorsTable(Table):
    """``[encoder_errors]``: the encoder resolutions compared and the slot errors of the disc."""

    pprs: list = option(default_factory=lambda: [1, 12],
                        description="encoder resolutions compared (each its own runs)")
    slot_error_rms_rad: float = quantity(1.0e-3, unit="rad", ge=0,
                                         description="RMS of the random static error of each slot")
    eccentricity_rad: float = quantity(2.0e-3, unit="rad", ge=0,
                                       description="a of ε_j = a·sin(2πj/PPR + φ): run-out over track radius")
    eccentricity_phase_rad: float = quantity(0.7, unit="rad", description="φ of the eccentricity")
    seed: int = quantity(1, unit="1", ge=0, description="seed of the random slot errors")
    missed_pulse_probability: float = quantity(0.0, unit="1", ge=0, lt=1,
                                               description="probability that the baseline misses a pulse")
    include_event_driven: bool = option(True, description="run the event-driven loop too")
    scale_kd_with_ppr: bool = option(True, description="event-driven K_d · PPR at PPR > 1")
    zoom_s: float = quantity(0.25, unit="s", gt=0,
                             description="the figure's short window, from the start of printing")

    def check(self, prefix: str) -> None:
        pprs = self.pprs
        if (not pprs or any(isinstance(p, bool) or not isinstance(p, int) or not 1 <= p <= 100_000
                            for p in pprs)):
            raise ConfigError(f"{prefix}.pprs",
                              f"must be a non-empty list of integers in [1, 100000], got {pprs!r}")
        if len(set(pprs)) != len(pprs):
            raise ConfigError(f"{prefix}.pprs", f"must not repeat a PPR, got {pprs!r}")


def validate(config: dict) -> dict:
    out = validate_baseline_experiment(config, "encoder-errors", ("encoder_errors", "controller"))
    # Each case builds its own encoder (clean, slot errors, quantisation, missed pulses) at each
    # PPR: the configured encoders' clock and fault keys would be dropped or mixed into the
    # cases. The update timings act (the controller and baseline tables go to the builder).
    refuse_unmodelled(config, "encoder-errors", encoders=("encoder", "baseline"))
    e = validate_table(EncoderErrorsTable, config.get("encoder_errors"), "encoder_errors")
    ee = e.model_dump()
    pprs = ee["pprs"]
    for p in pprs:
        dth = 2 * math.pi / p
        bound = 3.0 * ee["slot_error_rms_rad"] + ee["eccentricity_rad"]
        if bound >= 0.25 * dth:
            raise ConfigError("encoder_errors.slot_error_rms_rad",
                              f"errors up to {bound:g} rad (3 rms + eccentricity) are not below "
                              f"Δθ/4 = {0.25 * dth:g} rad at {p} PPR")
    if ee["include_event_driven"]:
        if ee["scale_kd_with_ppr"] and "kd" not in out["spec"]["controller"]:
            raise ConfigError("encoder_errors.scale_kd_with_ppr",
                              f"needs a controller with a kd (Hc1 or Hc2), got controller.type = "
                              f"{out['spec']['controller']['type']!r}")
        sim = out["simulation"]
        n, _ = window_sizes(out["spec"]["reference"]["speed_rad_s"], print_s=sim["print_s"],
                            settle_s=sim["settle_s"], ppr=max(pprs))
        check_budget("simulation.settle_s" if sim["settle_s"] > sim["print_s"] else "simulation.print_s",
                     steps=n, batch=2 * len(pprs), substeps=16, what=f"event-driven pulses at {max(pprs)} PPR")
    out["encoder_errors"] = ee
    return out


def _fast(cfg: dict) -> dict:
    cfg = copy.deepcopy(cfg)
    cfg["simulation"]["settle_s"] = min(cfg["simulation"]["settle_s"], FAST_SETTLE_S)
    cfg["simulation"]["print_s"] = min(cfg["simulation"]["print_s"], FAST_PRINT_S)
    return cfg


def _baseline_spec(cfg: dict, ppr: int, errors: dict) -> dict:
    """The spec dict of the baseline at ``ppr`` with the encoder ``errors`` (slot errors,
    timer resolution, missed pulses; none for the clean encoder), for :mod:`edcjax.builder`."""
    spec = cfg["spec"]
    bl = {**cfg["baseline"], "ppr": int(ppr), "timer_resolution_s": 0.0, **errors}
    kff = spec["controller"].get("feedforward_gain_V_s_per_rad")
    if kff is not None:
        bl["feedforward_gain_V_s_per_rad"] = kff
    return {**spec, "baseline": bl}


_EDC_COLUMNS = ("controller", "ppr", "kd", "case", "settle_s", "print_s", "deviation_rad", "deviation_vs_clean",
                "interval_error_rms_s", "interval_error_rms_vs_clean", "u_step_rms_V", "u_step_rms_vs_clean",
                "time_error_change_rms_s", "slot_interval_error_rms_s", "predicted_slot_interval_error_rms_s",
                "slot_u_step_rms_V", "max_abs_slot_error_rad", "mean_position_error_rad", "status")


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def _eps(ee: dict, ppr: int) -> np.ndarray:
    return slot_errors(ppr, rms_rad=ee["slot_error_rms_rad"], eccentricity_rad=ee["eccentricity_rad"],
                       phase_rad=ee["eccentricity_phase_rad"], seed=ee["seed"])


def _baseline_rows(cfg: dict, fractions: dict) -> list[dict]:
    """The time-driven observer baseline, clean and with the errors, at every PPR."""
    from ..builder import scenario_from_spec
    from ..loops import TimeDriven, Window
    from ..simulation import simulate
    from ..status import status_message

    ee, bl, sim = cfg["encoder_errors"], cfg["baseline"], cfg["simulation"]
    w = cfg["spec"]["reference"]["speed_rad_s"]
    rows = []
    for ppr in ee["pprs"]:
        n, settle = window_sizes(w, print_s=sim["print_s"], settle_s=sim["settle_s"], ppr=ppr,
                                 sample_period_s=bl["sample_period_s"])
        eps = _eps(ee, ppr)
        # enough sub-steps for the two-candidate pulse search
        sub = max(bl["substeps"], math.ceil(1.5 * w * bl["sample_period_s"]
                                            / (2 * math.pi / ppr - 2 * np.max(np.abs(eps)))) + 1)
        loop = TimeDriven(sample_period_s=bl["sample_period_s"], substeps=sub, **fractions)
        clean = None
        for label, errors in (("clean", {}),
                              ("slot errors", {"slot_errors_rad": eps,
                                               "timer_resolution_s": bl["timer_resolution_s"],
                                               "missed_pulse_probability": ee["missed_pulse_probability"],
                                               "missed_pulse_seed": ee["seed"]})):
            sc = scenario_from_spec(_baseline_spec(cfg, ppr, errors), "baseline")
            r = simulate(sc, loop, Window.of(n, settle))
            s = r.summary
            u = np.asarray(r.trace.u_V)[settle - 1:]
            row = {"controller": "baseline (observer PD, 250 Hz)", "ppr": ppr, "case": label,
                   "max_abs_slot_error_rad": float(np.max(np.abs(eps))) if errors else 0.0,
                   "settle_s": sim["settle_s"], "print_s": sim["print_s"],
                   "deviation_rad": float(s.deviation_rad),
                   "mean_position_error_rad": float(s.mean_position_error_rad),
                   "u_step_rms_V": _rms(np.diff(u)),
                   "missed_pulses": int(s.missed_pulses),
                   "status": status_message(int(s.status))}
            clean = clean or row
            row["deviation_vs_clean"] = row["deviation_rad"] / clean["deviation_rad"]
            row["u_step_rms_vs_clean"] = row["u_step_rms_V"] / clean["u_step_rms_V"]
            rows.append(row)
    return rows


def _event_driven(cfg: dict, fractions: dict) -> tuple[list[dict], dict]:
    """The event-driven loop at every PPR, clean and with slot errors: table rows and traces
    (window pulses only, plus the pulse before the window for the differences)."""
    from ..builder import scenario_from_spec
    from ..loops import EventDriven, Window
    from ..simulation import simulate
    from ..status import status_message

    ee, sim = cfg["encoder_errors"], cfg["simulation"]
    w = cfg["spec"]["reference"]["speed_rad_s"]
    loop = EventDriven(substeps=16, **fractions)
    rows, traces = [], {}
    for ppr in ee["pprs"]:
        n, settle = window_sizes(w, print_s=sim["print_s"], settle_s=sim["settle_s"], ppr=ppr)
        eps = _eps(ee, ppr)
        controller = dict(cfg["spec"]["controller"])
        if ee["scale_kd_with_ppr"]:
            controller["kd"] = controller["kd"] * ppr
        clean = None
        for label, encoder in (("clean", {"ppr": ppr}),
                               ("slot errors", {"ppr": ppr, "slot_errors_rad": eps})):
            sc = scenario_from_spec({**cfg["spec"], "controller": controller, "encoder": encoder})
            r = simulate(sc, loop, Window.of(n, settle))
            s, tr = r.summary, r.trace
            # from the pulse before the window, so that every window pulse has its interval
            sl = slice(settle - 1, None)
            tr_np = {"t_s": np.asarray(tr.t_s)[sl], "time_error_s": np.asarray(tr.time_error_s)[sl],
                     "u_V": np.asarray(tr.u_V)[sl], "position_error_rad": np.asarray(tr.position_error_rad)[sl],
                     "u_ff_V": float(sc.controller.feedforward_gain_V_s_per_rad * w)}
            traces[(ppr, label)] = tr_np
            row = {"controller": f"event-driven {controller['type']}", "ppr": ppr,
                   "kd": controller.get("kd", float("nan")), "case": label,
                   "max_abs_slot_error_rad": float(np.max(np.abs(eps))) if label != "clean" else 0.0,
                   "settle_s": sim["settle_s"], "print_s": sim["print_s"],
                   "deviation_rad": float(s.deviation_rad),
                   "mean_position_error_rad": float(s.mean_position_error_rad),
                   "interval_error_rms_s": _rms(interval_error_s(tr_np["time_error_s"])),
                   "u_step_rms_V": _rms(np.diff(tr_np["u_V"])),
                   "status": status_message(int(s.status))}
            if clean is None:
                clean = row
                row["slot_interval_error_rms_s"] = 0.0
                row["time_error_change_rms_s"] = 0.0
                row["slot_u_step_rms_V"] = 0.0
            else:
                c = traces[(ppr, "clean")]
                row["slot_interval_error_rms_s"] = _rms(interval_error_s(tr_np["time_error_s"])
                                                        - interval_error_s(c["time_error_s"]))
                row["time_error_change_rms_s"] = _rms(tr_np["time_error_s"][1:] - c["time_error_s"][1:])
                row["slot_u_step_rms_V"] = _rms(np.diff(tr_np["u_V"]) - np.diff(c["u_V"]))
            row["predicted_slot_interval_error_rms_s"] = (predicted_slot_interval_rms_s(eps, w)
                                                          if label != "clean" else 0.0)
            for key in ("deviation", "interval_error_rms", "u_step_rms"):
                unit = "_rad" if key == "deviation" else ("_s" if key == "interval_error_rms" else "_V")
                row[f"{key}_vs_clean"] = row[key + unit] / clean[key + unit]
            rows.append(row)
    return rows, traces


def _pretty(controller_type: str) -> str:
    """H_c1 / H_c2 as the paper writes them (mathtext), other types as they are."""
    return {"Hc1": "$H_{c1}$", "Hc2": "$H_{c2}$"}.get(controller_type, controller_type)


def _figure(plt, traces: dict, frame, ee: dict, w: float):
    """Four rows per PPR column: measured interval error, change of the measured e_t, voltage
    (all over the first ``zoom_s`` of printing) and the true position error (whole window)."""
    pprs = ee["pprs"]
    fig, axes = plt.subplots(4, len(pprs), figsize=(5.0 * len(pprs), 10.5), squeeze=False)
    style = {"clean": {"color": "C0", "lw": 1.4, "ls": "-", "marker": "o", "ms": 2.5},
             "slot errors": {"color": "C3", "lw": 0.9, "ls": "--", "marker": "x", "ms": 4.0}}
    for col, ppr in enumerate(pprs):
        fr = frame[frame["ppr"] == ppr].set_index("case")
        clean, slot = traces[(ppr, "clean")], traces[(ppr, "slot errors")]
        t0 = clean["t_s"][1]
        zoom = clean["t_s"][1:] - t0 <= ee["zoom_s"]
        kd = fr.loc["clean", "kd"]
        head = f"{ppr} PPR, event-driven {_pretty(fr.loc['clean', 'controller'].split()[-1])} (K_d = {kd:g})"
        ax = axes[0, col]
        for label, tr in (("clean", clean), ("slot errors", slot)):
            di = interval_error_s(tr["time_error_s"]) * 1e6
            ax.plot(tr["t_s"][1:][zoom] - t0, di[zoom], **style[label],
                    label=f"{label}: RMS {fr.loc[label, 'interval_error_rms_s'] * 1e6:.3g} µs")
        ax.set_title(f"{head}\nmeasured pulse interval error (D-term input)", fontsize=9)
        ax.set_ylabel("Δt_k − Δθ/ω_r [µs]")
        ax = axes[1, col]
        de = (slot["time_error_s"][1:] - clean["time_error_s"][1:]) * 1e6
        ax.plot(clean["t_s"][1:][zoom] - t0, de[zoom], color="C3", lw=0.9, marker="x", ms=4.0,
                label=f"RMS {fr.loc['slot errors', 'time_error_change_rms_s'] * 1e6:.3g} µs")
        ax.set_title("measured time error e_t (eq. 4): slot errors − clean", fontsize=9)
        ax.set_ylabel("Δe_t [µs]")
        ax = axes[2, col]
        for label, tr in (("clean", clean), ("slot errors", slot)):
            ax.plot(tr["t_s"][1:][zoom] - t0, (tr["u_V"][1:] - tr["u_ff_V"])[zoom], **style[label],
                    label=f"{label}: pulse-to-pulse step RMS {fr.loc[label, 'u_step_rms_V'] * 1e3:.3g} mV")
        ax.set_title("controller output", fontsize=9)
        ax.set_ylabel("u − u_ff [V]")
        ax.set_xlabel(f"time from start of printing [s] (first {ee['zoom_s']:g} s)")
        ax = axes[3, col]
        for label, tr in (("clean", clean), ("slot errors", slot)):
            e = tr["position_error_rad"][1:]
            ax.plot(tr["t_s"][1:] - t0, e - np.mean(e), color=style[label]["color"], ls=style[label]["ls"],
                    lw=style[label]["lw"], label=f"{label}: deviation {fr.loc[label, 'deviation_rad']:.4g} rad")
        ax.set_title("true position error (what the print sees), mean removed", fontsize=9)
        ax.set_ylabel("e_θ − mean [rad]")
        ax.set_xlabel("time from start of printing [s]")
        for ax in axes[:, col]:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
    # the same scale for the e_t change, so that the flat 1 PPR line reads as zero
    lo = min(ax.get_ylim()[0] for ax in axes[1])
    hi = max(ax.get_ylim()[1] for ax in axes[1])
    for ax in axes[1]:
        ax.set_ylim(lo, hi)
    fig.suptitle(f"Slot errors (rms {ee['slot_error_rms_rad'] * 1e3:g} mrad + eccentricity "
                 f"{ee['eccentricity_rad'] * 1e3:g} mrad) at {w:g} rad/s, event-driven loop", fontsize=10)
    fig.tight_layout()
    return fig


def run(cfg: dict, out, *, fast: bool = False) -> None:
    import jax
    import matplotlib.pyplot as plt
    import pandas as pd

    from .. import plots  # noqa: F401

    if not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
    if fast:
        cfg = _fast(cfg)
    ee, sim = cfg["encoder_errors"], cfg["simulation"]
    w = cfg["spec"]["reference"]["speed_rad_s"]
    fractions = {"min_speed_fraction": sim["min_speed_fraction"],
                 "max_speed_fraction": sim["max_speed_fraction"]}
    window = (f"settle {sim['settle_s']:g} s, print {sim['print_s']:g} s"
              + (" (--fast: shortened from the config's window)" if fast else ""))
    text = ("## Encoder slot errors: 1 PPR against 12 PPR (paper §3.2, docs/modelling.md §5)\n\n"
            f"Static slot errors: random, rms {ee['slot_error_rms_rad']:g} rad (seed {ee['seed']}), plus "
            f"eccentricity {ee['eccentricity_rad']:g} rad at phase {ee['eccentricity_phase_rad']:g} rad "
            "(a cheap disc with a 10 mm slot track: ≈ 10 µm slot placement, ≈ 20 µm run-out). "
            f"Window: {window}. ")
    if ee["include_event_driven"]:
        scaled = " K_d scaled by PPR (the same derivative per radian)." if ee["scale_kd_with_ppr"] else ""
        text += ("The event-driven controller differentiates the measured time error, so a slot error "
                 "enters its D term as (ε_k − ε_k−1)/ω_r. With 1 PPR that is zero: the measured e_t, the "
                 "interval and the voltage equal the clean run's to numerical precision. With more PPR "
                 "the measured interval and the voltage carry the slot pattern." + scaled)
        out.text(text)
        rows, traces = _event_driven(cfg, fractions)
        frame = pd.DataFrame(rows)[list(_EDC_COLUMNS)]
        out.table("encoder_errors", frame,
                  "Event-driven loop per PPR, clean and with slot errors. deviation: max |e_θ − mean| of "
                  "the true position; interval_error_rms_s: RMS of the measured Δt_k − Δθ/ω_r (the D "
                  "term's input); u_step_rms_V: RMS of u_k − u_k−1 (control-effort ripple); *_vs_clean: "
                  "with / without slot errors; time_error_change_rms_s: RMS change of the measured e_t by "
                  "the slot errors; slot_interval_error_rms_s: the same for the interval, beside the "
                  "analytic rms(ε_k − ε_k−1)/ω_r; slot_u_step_rms_V: the same for the voltage step.")
        out.figure("encoder_errors_contrast", _figure(plt, traces, frame, ee, w),
                   "Measured pulse-interval error, change of the measured time error, voltage (first "
                   f"{ee['zoom_s']:g} s of printing) and true position error (whole window), clean "
                   "encoder against slot errors, at each PPR.")
        for _, r in frame[frame["case"] != "clean"].iterrows():
            tag = f"edc_{r['ppr']}ppr"
            for key in ("deviation_vs_clean", "interval_error_rms_vs_clean", "u_step_rms_vs_clean",
                        "time_error_change_rms_s", "slot_interval_error_rms_s",
                        "predicted_slot_interval_error_rms_s", "slot_u_step_rms_V"):
                out.value(f"{tag}_{key}", float(r[key]))
        out.value("interval_ratio_criterion", INTERVAL_RATIO_CRITERION)
    else:
        out.text(text + "Event-driven runs skipped (encoder_errors.include_event_driven = false).")
    base = pd.DataFrame(_baseline_rows(cfg, fractions))
    out.text("The time-driven baseline runs the same encoders (its observer filters the pulse stamps "
             f"before its D term; timer resolution {cfg['baseline']['timer_resolution_s']:g} s, missed-pulse "
             f"probability {ee['missed_pulse_probability']:g}).")
    out.table("encoder_errors_baseline", base,
              "Time-driven observer baseline per PPR, clean and with the encoder errors; u_step_rms_V: "
              "RMS of the sample-to-sample voltage step.")
    for _, r in base[base["case"] != "clean"].iterrows():
        tag = f"baseline_{r['ppr']}ppr"
        c = base[(base["ppr"] == r["ppr"]) & (base["case"] == "clean")].iloc[0]
        out.value(f"{tag}_deviation_vs_clean", float(r["deviation_vs_clean"]))
        out.value(f"{tag}_u_step_rms_vs_clean", float(r["u_step_rms_vs_clean"]))
        out.value(f"{tag}_mean_error_shift_rad", float(r["mean_position_error_rad"] - c["mean_position_error_rad"]))
