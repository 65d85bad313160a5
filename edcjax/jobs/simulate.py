"""``kind = "simulate"``: one event-driven run in the spatial domain (issue: core).

Writes ``trace.csv`` (columns ``pulse, theta_rad, t_s, omega_rad_s, u_V, time_error_s,
position_error_rad``), ``summary.json``, ``figures/position_error.png`` (figs 6–7 style)
and the common report layout.

Timing (docs/timing.md §9): ``[controller.timing]``, ``[[processor.tasks]]`` and the
``[encoder]`` clock and fault keys act: the scenario is the builder's
(:func:`edcjax.builder.scenario_from_spec`).
"""

from __future__ import annotations

import math

from ..config import (reference_speed_rad_s, validate_scenario_spec, validate_simulation,
                      validate_top_level)
from ..output import Output, atomic_write_text

TRACE_COLUMNS = ("pulse", "theta_rad", "t_s", "omega_rad_s", "u_V", "time_error_s",
                 "position_error_rad")
"""The columns of ``trace.csv``, in this order."""


TIMING_FIELDS = ("overruns", "skipped_updates", "late_outputs", "mean_delay_s", "max_delay_s",
                 "missed_pulses", "spurious_pulses", "rejected_pulses", "corrected_pulses")
"""The :class:`edcjax.result.Summary` fields of the timing model (issue 20) that summary.json
and the report's ``timing`` table carry when the loop filled them (None: not modelled)."""

TIMING_CAPTION = (
    "Update timing and pulse faults (docs/timing.md §4, §6): overruns = updates still running at the next "
    "release, skipped_updates = releases that ran no law step (skipped, aborted or lost), late_outputs = "
    "outputs after the fixed delay (whole run); mean_delay_s / max_delay_s = release → output over the "
    "printing window's updates that produced an output; missed/spurious pulses = the encoder's faults, "
    "rejected/corrected pulses = what the plausibility window did with them (whole run; counts).")


def timing_summary(summary) -> dict:
    """The timing fields of a :class:`~edcjax.result.Summary` the loop filled, as plain
    numbers (counts as int, delays in seconds as float)."""
    out: dict = {}
    for k in TIMING_FIELDS:
        v = getattr(summary, k, None)
        if v is not None:
            out[k] = float(v) if k.endswith("_s") else int(v)
    return out


def active_timing_effects(cfg: dict) -> list[str]:
    """Which real-time effects of issue 20 the scenario has, in words for the report."""
    from ..schema.scenario import FAULT_KEYS

    active = []
    t = cfg["controller"].get("timing")
    if t is not None:
        tasks = (cfg.get("processor") or {}).get("tasks") or []
        active.append(f"update timing ([controller.timing]: {t['execution_distribution']} execution time, "
                      f"base {t['execution_time_s']:.4g} s, spread {t['execution_spread_s']:.4g} s, "
                      f"policy {t['policy']}, overrun {t['overrun']}"
                      + (f", {len(tasks)} competing task(s)" if tasks else "") + ")")
    enc = cfg["encoder"]
    faults = [k for k in FAULT_KEYS if enc.get(k) is not None]
    if faults:
        active.append("pulse faults (" + ", ".join(f"encoder.{k} = {enc[k]}" for k in faults) + ")")
    clock = [k for k in ("clock_drift_ppm", "timer_bits") if enc.get(k) is not None]
    if clock:
        active.append("clock effects (" + ", ".join(f"encoder.{k} = {enc[k]}" for k in clock) + ")")
    return active


def validate(config: dict) -> dict:
    title = validate_top_level(config, "simulate")["title"]
    spec = validate_scenario_spec(config)
    spec["simulation"] = validate_simulation(config, spec)
    spec["title"] = title
    return spec


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    import jax

    from .. import plots
    from ..builder import loop_from_spec, scenario_from_spec
    from ..loops import Window
    from ..simulation import simulate
    from ..status import status_message

    sim = cfg["simulation"]
    n_pulses, settle = sim["n_pulses"], sim["settle_pulses"]
    if fast:
        settle = min(settle, 50)
        n_pulses = min(n_pulses, settle + 100)
    # The controller table's delay_s and realisation are part of the scenario.
    scenario = scenario_from_spec(cfg, dtype="float32" if sim["dtype"] == "float32" else None)
    res = simulate(scenario, loop_from_spec(cfg), Window.of(n_pulses, settle))
    jax.block_until_ready(res)
    trace = res.trace_frame()
    trace = trace[list(TRACE_COLUMNS) + [c for c in trace.columns if c not in TRACE_COLUMNS]]
    atomic_write_text(out.root / "trace.csv", trace.to_csv(index=False))
    s = res.summary
    status = int(s.status)
    speed = reference_speed_rad_s(cfg["reference"], "final")  # a profile's held print speed
    summary = {
        "deviation_rad": float(s.deviation_rad),
        "mean_position_error_rad": float(s.mean_position_error_rad),
        "update_rate_Hz": float(s.update_rate_Hz),
        "status": status,
        "status_message": status_message(status),
        "failed_at_update": int(s.failed_at_update),
        "spec_rad": 0.25,
        "spec_met": bool(status == 0 and float(s.deviation_rad) <= 0.25),
        "n_pulses": n_pulses,
        "settle_pulses": settle,
        "speed_rad_s": speed,
        "ppr": cfg["encoder"]["ppr"],
        "controller": cfg["controller"]["type"],
        "u_min_V": float(s.u_min_V),
        "u_max_V": float(s.u_max_V),
    }
    timing = timing_summary(s)
    summary.update(timing)
    for k, v in summary.items():
        out.value(k, v)
    import pandas as pd

    active = active_timing_effects(cfg)
    out.text(
        f"Event-driven controller {cfg['controller']['type']} at {speed:g} rad/s, "
        f"{cfg['encoder']['ppr']} PPR; {n_pulses} pulses, the first {settle} excluded as settling.\n"
        + (f"\nReal-time effects active (docs/timing.md): {'; '.join(active)}.\n" if active else "")
    )
    out.table(
        "summary",
        pd.DataFrame([{k: v for k, v in summary.items() if k not in timing}]),
        "Deviation = max |e_θ − mean e_θ| over the printing window (pulses after settling); "
        "spec 0.25 rad (paper, section 2).",
    )
    if timing:
        out.table("timing", pd.DataFrame([{"quantity": k, "value": v} for k, v in timing.items()]),
                  TIMING_CAPTION, inline=True)
    measured = cfg["disturbance"].get("measured")
    if measured is not None:  # a logged torque: show what the fit made of it
        rows = [{"component": "load", "amplitude_Nm": cfg["disturbance"]["load_Nm"],
                 "freq_rad_per_rad": 0.0, "phase_rad": 0.0}]
        rows += [{"component": f"sine {i}", "amplitude_Nm": e["amplitude_Nm"],
                  "freq_rad_per_rad": e.get("freq_rad_per_rad", 2 * math.pi * e.get("freq_cycles_per_rad", 0.0)),
                  "phase_rad": e.get("phase_rad", 0.0)}
                 for i, e in enumerate(cfg["disturbance"]["sine"])]
        out.table("measured_disturbance", pd.DataFrame(rows),
                  f"The disturbance fitted to the torque log `{measured.get('csv')}` "
                  f"({measured.get('n_sines')} lines, reconstruction error "
                  f"{measured.get('rms_error_Nm', float('nan')):.3g} N·m RMS): its mean load and spatial "
                  "sinusoids a·sin(νθ + φ), plus any [[disturbance.sine]] entries of the config "
                  "(docs/measured_disturbance.md).")
    t0 = float(trace["t_s"].iloc[settle]) if settle < len(trace) else None
    fig, _ = plots.position_error_plot(
        trace["t_s"], trace["position_error_rad"], window_start_s=t0,
        title=f"Event-driven {cfg['controller']['type']}, {cfg['encoder']['ppr']} PPR, {speed:g} rad/s",
    )
    out.figure(
        "position_error",
        fig,
        "Position error e_θ = −ω_r e_t (eq. 5) at each pulse against time, in the style of the "
        "paper's figs 6–7; dotted line: start of the printing window.",
    )
