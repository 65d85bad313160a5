"""``kind = "encoder-errors"``: encoder imperfections under the time-driven baseline
(DESIGN §5; the paper's argument for 1 PPR).

Pulse j of a revolution occurs at θ = jΔθ + ε_j, ε_j static per encoder: random slot
errors (``slot_error_rms_rad``, drawn once from ``seed``) plus eccentricity
ε_j = a·sin(2πj/PPR + φ). The controller assumes jΔθ. With 1 PPR the same slot is seen
every revolution: ε is a constant, a constant position offset, invisible in the
deviation. With 12 PPR the error pattern repeats 12 times per revolution and, sampled at
250 Hz, aliases into the loop's band: it shows in the deviation. Timer quantisation of
the stamps and missed pulses (probability, fixed seed) are optional.

For each PPR the baseline runs clean and with the errors; table ``encoder_errors``, figure
``encoder_errors_traces``. With ``include_event_driven`` the event-driven controller is run
the same way at every PPR (:func:`edcjax.simulate` with ``slot_errors_rad``).

Config::

    kind = "encoder-errors"
    [motor] [reference] [disturbance] [baseline] [simulation]   # as for kind = "pwm"
    [encoder_errors]
    pprs = [1, 12]
    slot_error_rms_rad = 0.005
    eccentricity_rad = 0.005
    eccentricity_phase_rad = 0.7
    seed = 1
    timer_resolution_s = 0.0
    missed_pulse_probability = 0.0
    include_event_driven = true
"""

from __future__ import annotations

import copy
import math

import numpy as np

from ..config import (Checker, ConfigError, check_budget, validate_baseline_experiment,
                      window_sizes)

__all__ = ["run", "slot_errors", "validate"]

FAST_SETTLE_S = 0.5
FAST_PRINT_S = 0.5


def slot_errors(ppr: int, *, rms_rad: float, eccentricity_rad: float, phase_rad: float,
                seed: int) -> np.ndarray:
    """ε_j = random(rms, seed) + a·sin(2πj/PPR + φ), j = 0 … PPR−1."""
    rng = np.random.default_rng(int(seed))
    j = np.arange(int(ppr))
    return rms_rad * rng.standard_normal(int(ppr)) + eccentricity_rad * np.sin(2 * np.pi * j / ppr + phase_rad)


def validate(config: dict) -> dict:
    out = validate_baseline_experiment(config, "encoder-errors", ("encoder_errors",))
    e = Checker(config.get("encoder_errors"), "encoder_errors")
    pprs = e.raw("pprs", [1, 12])
    if (not isinstance(pprs, list) or not pprs
            or any(isinstance(p, bool) or not isinstance(p, int) or not 1 <= p <= 100_000 for p in pprs)):
        raise ConfigError("encoder_errors.pprs",
                          f"must be a non-empty list of integers in [1, 100000], got {pprs!r}")
    ee = {
        "pprs": pprs,
        "slot_error_rms_rad": e.float("slot_error_rms_rad", 0.005, ge=0),
        "eccentricity_rad": e.float("eccentricity_rad", 0.005, ge=0),
        "eccentricity_phase_rad": e.float("eccentricity_phase_rad", 0.7),
        "seed": e.int("seed", 1, ge=0),
        "timer_resolution_s": e.float("timer_resolution_s", 0.0, ge=0,
                                      lt=out["baseline"]["sample_period_s"]),
        "missed_pulse_probability": e.float("missed_pulse_probability", 0.0, ge=0, lt=1),
        "include_event_driven": e.bool("include_event_driven", True),
    }
    e.reject_unknown()
    for p in pprs:
        dth = 2 * math.pi / p
        bound = 3.0 * ee["slot_error_rms_rad"] + ee["eccentricity_rad"]
        if bound >= 0.25 * dth:
            raise ConfigError("encoder_errors.slot_error_rms_rad",
                              f"errors up to {bound:g} rad (3 rms + eccentricity) are not below "
                              f"Δθ/4 = {0.25 * dth:g} rad at {p} PPR")
    if ee["include_event_driven"]:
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


def run(cfg: dict, out, *, fast: bool = False) -> None:
    import jax
    import matplotlib.pyplot as plt
    import pandas as pd

    from .. import plots  # noqa: F401
    from ..builder import scenario_from_spec
    from ..loops import EventDriven, TimeDriven, Window
    from ..result import SaveAt
    from ..simulation import simulate
    from ..status import status_message

    if not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
    if fast:
        cfg = _fast(cfg)
    ee, bl, sim = cfg["encoder_errors"], cfg["baseline"], cfg["simulation"]
    w = cfg["spec"]["reference"]["speed_rad_s"]
    fractions = {"min_speed_fraction": sim["min_speed_fraction"],
                 "max_speed_fraction": sim["max_speed_fraction"]}
    rows, traces = [], {}
    for ppr in ee["pprs"]:
        n, settle = window_sizes(w, print_s=sim["print_s"], settle_s=sim["settle_s"], ppr=ppr,
                                 sample_period_s=bl["sample_period_s"])
        eps = slot_errors(ppr, rms_rad=ee["slot_error_rms_rad"], eccentricity_rad=ee["eccentricity_rad"],
                          phase_rad=ee["eccentricity_phase_rad"], seed=ee["seed"])
        # enough sub-steps for the two-candidate pulse search
        sub = max(bl["substeps"], math.ceil(1.5 * w * bl["sample_period_s"]
                                            / (2 * math.pi / ppr - 2 * np.max(np.abs(eps)))) + 1)
        loop = TimeDriven(sample_period_s=bl["sample_period_s"], substeps=sub, **fractions)
        for label, errors in (("clean", {}),
                              ("slot errors", {"slot_errors_rad": eps,
                                               "timer_resolution_s": ee["timer_resolution_s"],
                                               "missed_pulse_probability": ee["missed_pulse_probability"],
                                               "missed_pulse_seed": ee["seed"]})):
            sc = scenario_from_spec(_baseline_spec(cfg, ppr, errors), "baseline")
            r = simulate(sc, loop, Window.of(n, settle))
            s = r.summary
            traces[(ppr, label)] = (np.asarray(r.trace.t_s)[settle:], np.asarray(r.trace.position_error_rad)[settle:])
            rows.append({"controller": "baseline", "ppr": ppr, "case": label,
                         "max_abs_slot_error_rad": float(np.max(np.abs(eps))) if errors else 0.0,
                         "deviation_rad": float(s.deviation_rad),
                         "mean_position_error_rad": float(s.mean_position_error_rad),
                         "missed_pulses": int(s.missed_pulses),
                         "status": status_message(int(s.status))})
    frame = pd.DataFrame(rows)
    for ppr in ee["pprs"]:
        sub = frame[(frame["ppr"] == ppr) & (frame["controller"] == "baseline")]
        clean = float(sub.loc[sub["case"] == "clean", "deviation_rad"].iloc[0])
        frame.loc[sub.index, "deviation_vs_clean"] = sub["deviation_rad"] / clean

    edc_note = "Event-driven runs skipped (encoder_errors.include_event_driven = false)."
    if ee["include_event_driven"]:
        edc_note = "Event-driven runs: edcjax.simulate with Encoder(slot_errors_rad=...)."
        loop = EventDriven(substeps=16, **fractions)
        for ppr in ee["pprs"]:
            n, settle = window_sizes(w, print_s=sim["print_s"], settle_s=sim["settle_s"], ppr=ppr)
            eps = slot_errors(ppr, rms_rad=ee["slot_error_rms_rad"], eccentricity_rad=ee["eccentricity_rad"],
                              phase_rad=ee["eccentricity_phase_rad"], seed=ee["seed"])
            devs = {}
            for label, encoder in (("clean", {"ppr": ppr}),
                                   ("slot errors", {"ppr": ppr, "slot_errors_rad": eps})):
                sc = scenario_from_spec({**cfg["spec"], "encoder": encoder})
                s = simulate(sc, loop, Window.of(n, settle), saveat=SaveAt(trace=False)).summary
                devs[label] = float(s.deviation_rad)
                frame.loc[len(frame)] = {"controller": "event-driven", "ppr": ppr, "case": label,
                                         "max_abs_slot_error_rad": float(np.max(np.abs(eps)))
                                         if label != "clean" else 0.0,
                                         "deviation_rad": devs[label],
                                         "mean_position_error_rad": float(s.mean_position_error_rad),
                                         "missed_pulses": 0, "status": status_message(int(s.status)),
                                         "deviation_vs_clean": devs[label] / devs["clean"]}
    out.text(
        "## Encoder imperfections (DESIGN §5)\n\n"
        f"Static slot errors: random, rms {ee['slot_error_rms_rad']:g} rad (seed {ee['seed']}), plus "
        f"eccentricity {ee['eccentricity_rad']:g} rad at phase {ee['eccentricity_phase_rad']:g} rad; "
        f"timer resolution {ee['timer_resolution_s']:g} s; missed-pulse probability "
        f"{ee['missed_pulse_probability']:g}. With 1 PPR the one slot error is a constant "
        f"offset (see the mean column), invisible in the deviation; with more PPR it is not. "
        + edc_note)
    out.table("encoder_errors", frame,
              "Deviation and mean position error per controller, PPR and case; "
              "deviation_vs_clean = deviation with the errors / deviation without.")
    fig, axes = plt.subplots(len(ee["pprs"]), 1, figsize=(7.0, 2.4 * len(ee["pprs"])), squeeze=False)
    for ax, ppr in zip(axes[:, 0], ee["pprs"], strict=True):
        for label, color in (("clean", "C0"), ("slot errors", "C1")):
            t, e = traces[(ppr, label)]
            ax.plot(t, e - np.mean(e), color=color, lw=0.8, label=label)
        ax.set_title(f"baseline, {ppr} PPR (mean removed)", fontsize=9)
        ax.set_ylabel("e_θ − mean [rad]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    out.figure("encoder_errors_traces", fig, "Position error over the printing window, clean "
               "encoder against the encoder with slot errors.")
    for _, r in frame.iterrows():
        tag = f"{'edc' if r['controller'] == 'event-driven' else 'baseline'}_{r['ppr']}ppr"
        if r["case"] != "clean":
            out.value(f"{tag}_deviation_vs_clean", float(r["deviation_vs_clean"]))
            out.value(f"{tag}_mean_error_shift_rad", float(
                r["mean_position_error_rad"] - frame[(frame["controller"] == r["controller"])
                                                     & (frame["ppr"] == r["ppr"])
                                                     & (frame["case"] == "clean")]["mean_position_error_rad"].iloc[0]))
