"""``kind = "speed-profile"``: print modes, a speed profile ω_r(θ) with ramps between held
speeds (issue 21; docs/startup.md §1, §2, §4).

A printer changes speed between print modes (e.g. 200 → 388 → 500 rad/s). The reference is a
:class:`edcjax.profiles.SpeedProfile` written in the spatial domain (``[reference]
speeds_rad_s``, ``hold_s``, ``ramp_s``, ``shape``: docs/startup.md §1, §5), with the
acceleration term K_a a_r of the feed-forward (eq. 6 extended, §1). The job runs:

- **H_c2** (eq. 9, 1 PPR) in the spatial scan (:func:`edcjax.simulate` with
  :class:`edcjax.loops.EventDriven`, which takes the profile path, docs/startup.md §2), once
  per entry of ``speed_profile.schedule_on``: ``"reference"`` (H_c2 realised at the
  profile's speed ω_r(θ_k)) and ``"measured"`` (at the speed estimate from the pulse
  stamps; docs/startup.md §2);
- **not the observer-based baseline** (paper §4: 12 PPR, 250 Hz): the time-driven RK4 loop
  does not model a profile, and the diffrax time-domain loop (:class:`edcjax.loops.TimeDomain`,
  docs/startup.md §3) models one with ``update = "pulse"`` only (its ``update = "sample"``
  takes a constant speed, :func:`edcjax.timedomain.check_time_domain`); ``"baseline"`` in
  ``speed_profile.controllers`` is refused (one line) until it does.

Per run and per speed change (table ``speed_changes``, :func:`edcjax.startup.profile_metrics`,
docs/startup.md §4): the deviation during the ramp (max |e_θ − mean e_θ of the preceding
hold|), the peak |e_θ| after the change, the steady error of the following hold and the
settling pulses and time (until |e_θ − e_θ,steady| stays within 10 % of the change's
peak). Table ``runs``: the deviation max |e_θ − mean e_θ| over the printing window
(``simulation.settle_s`` then ``simulation.print_s``, the whole profile inside), the status,
the voltage range, the wall time. Figures ``profile_traces`` (ω, ω_r and e_θ against time,
style of the paper's figs 6–7, the ramps shaded) and ``speed_change_zoom`` (e_θ about each
speed change).

Config (the scenario tables as for ``kind = "compare"``; unknown keys are rejected)::

    kind = "speed-profile"
    [motor] [encoder] [controller] [disturbance]
    [reference]      # speeds_rad_s = [200.0, 388.0, 500.0], hold_s, ramp_s, shape
    [simulation]     # settle_s, print_s (the window, in seconds), substeps
    [speed_profile]  # SpeedProfileTable below

``--fast`` cuts every hold to ``fast_hold_s`` (the ramps kept).
"""

from __future__ import annotations

import copy
import math
import time
from typing import Literal

import numpy as np

from ..config import ConfigError, check_budget, validate_scenario_spec, validate_top_level
from ..schema import Table, key, option, quantity
from ..schema import validate as validate_table
from .common import check_nonempty

__all__ = ["SpeedProfileTable", "run", "validate"]

CONTROLLER_LABEL = {"Hc2": "event-driven H_c2 (1 PPR)", "baseline": "observer-based PD (12 PPR, 250 Hz)"}


class SpeedProfileTable(Table):
    """``[speed_profile]``: the runs of the print-mode study (module docstring)."""

    controllers: list[Literal["Hc2", "baseline"]] = option(
        default_factory=lambda: ["Hc2"],
        description='"Hc2" (spatial scan); "baseline" (the observer PD in the diffrax time-domain loop) is refused '
                    'while that loop\'s sample updates model a constant speed only')
    schedule_on: list[Literal["reference", "measured"]] = option(
        default_factory=lambda: ["reference", "measured"],
        description="H_c2 scheduled on the reference speed and/or on the measured one (docs/startup.md §2)")
    spec_deviation_rad: float = quantity(0.25, unit="rad", gt=0, description="the deviation spec (paper §2)")
    fast_hold_s: float = quantity(0.25, unit="s", gt=0, description="every hold under --fast (ramps kept)")

    def check(self, prefix: str) -> None:
        for name in ("controllers", "schedule_on"):
            values = getattr(self, name)
            check_nonempty(values, prefix, name)
            if len(set(values)) != len(values):
                raise ConfigError(key(prefix, name), f"must not repeat an entry, got {values!r}")


def validate(config: dict) -> dict:
    """Check a ``kind = "speed-profile"`` config; return it normalised (before anything is
    compiled). Raises :class:`ConfigError` (one line, naming the dotted key)."""
    title = validate_top_level(config, "speed-profile", ("speed_profile", "baseline"), title_default=None)["title"]
    t = validate_table(SpeedProfileTable, config.get("speed_profile"), "speed_profile")
    spec = validate_scenario_spec(config)
    ref = spec["reference"]
    speeds = ref.get("speeds_rad_s")
    if speeds is None or len(speeds) < 2:
        raise ConfigError("reference.speeds_rad_s", "is required: a profile of at least two speeds "
                                                    "(e.g. [200.0, 388.0, 500.0], docs/startup.md §1)")
    if not min(float(v) for v in speeds) > 0:
        raise ConfigError("reference.speeds_rad_s", "entries must be > 0 (the spatial loop divides by ω_r; a "
                                                    "start from standstill is kind 'startup')")
    if spec["controller"].get("type", "Hc2") != "Hc2" and "Hc2" in t.controllers:
        raise ConfigError("controller.type", f"kind 'speed-profile' runs H_c2 (\"Hc2\"), got "
                                             f"{spec['controller'].get('type')!r}")
    if spec["controller"].get("schedule_on") is not None and config.get("controller", {}).get("schedule_on"):
        raise ConfigError("controller.schedule_on", "is set per run by speed_profile.schedule_on; leave it out")
    baseline = None
    if "baseline" in t.controllers:
        # edcjax.timedomain.check_time_domain refuses a profile with update="sample" (the
        # time-driven baseline), and the time-driven RK4 loop does not model one either.
        raise ConfigError("speed_profile.controllers", "'baseline' is not modelled with a speed profile: the "
                                                       "time-domain loop's sample updates (and the time-driven "
                                                       "loop) take a constant speed only; run [\"Hc2\"]")
    elif config.get("baseline") is not None:
        raise ConfigError("baseline", "given, but speed_profile.controllers has no 'baseline'")
    from ..schema.scenario import Simulation

    s = validate_table(Simulation, config.get("simulation"), "simulation")
    if s.print_s is None:
        raise ConfigError("simulation.print_s", "is required (the window in seconds: settle_s, then print_s)")
    for name in ("n_pulses", "settle_pulses", "initial_speed_rad_s"):
        if s.given(name):
            raise ConfigError(f"simulation.{name}", "unknown key for kind 'speed-profile' (the window is settle_s "
                                                    "and print_s in seconds; the run starts at ω_0)")
    settle_s = 0.0 if s.settle_s is None else float(s.settle_s)
    t_end = settle_s + float(s.print_s)
    holds = ref.get("hold_s") or [0.0] * (len(speeds) - 1)
    ramps = ref.get("ramp_s") or []
    if ramps and sum(holds) + sum(ramps) > t_end:
        raise ConfigError("simulation.print_s", f"the window ends at {t_end:g} s, before the profile's last "
                                                f"ramp ends ({sum(holds) + sum(ramps):g} s)")
    w_max = max(float(v) for v in speeds)
    pulses = w_max * t_end / (2 * math.pi) * int(spec["encoder"]["ppr"])
    check_budget("simulation.print_s", steps=pulses, batch=len(t.schedule_on), substeps=s.substeps,
                 trace_steps=pulses, what=f"pulses of {t_end:g} s up to {w_max:g} rad/s")
    out = {"kind": "speed-profile", "spec": spec, "baseline": baseline, "speed_profile": t.model_dump(),
           "simulation": {"settle_s": settle_s, "print_s": float(s.print_s), "substeps": s.substeps,
                          "dtype": s.dtype, "min_speed_fraction": s.min_speed_fraction,
                          "max_speed_fraction": s.max_speed_fraction}}
    if title is not None:
        out["title"] = title
    return out


def _fast_spec(spec: dict, hold_s: float) -> dict:
    """The spec with every hold cut to at most ``hold_s`` (the ramps kept)."""
    spec = copy.deepcopy(spec)
    ref = spec["reference"]
    if ref.get("hold_s") is not None:
        ref["hold_s"] = [min(float(h), hold_s) for h in ref["hold_s"]]
    return spec


def _window(cfg: dict, spec: dict, fast: bool, hold_s: float) -> tuple[float, float]:
    """(settle_s, print_s): the config's; under --fast the settling and the printing are cut
    by what the holds lost, so the window still ends one (fast) hold after the last ramp."""
    sim = cfg["simulation"]
    if not fast:
        return sim["settle_s"], sim["print_s"]
    ref = spec["reference"]
    n = len(ref["speeds_rad_s"]) - 1
    end = sum(ref.get("hold_s") or [0.0] * n) + sum(ref.get("ramp_s") or [0.0] * n) + hold_s
    settle = min(sim["settle_s"], 0.5 * min(ref.get("hold_s") or [hold_s]))
    return settle, max(end - settle, 1e-3)


def _frame(res):
    """The result's trace as a DataFrame (one scenario)."""
    fr = res.trace_frame()
    return fr[np.isfinite(fr["t_s"].to_numpy(dtype=float))].reset_index(drop=True)


def run(cfg: dict, out, *, fast: bool = False) -> None:
    """The runs of the module docstring; their tables and figures."""
    import jax
    import pandas as pd

    if cfg["simulation"]["dtype"] == "float64" and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)
    from .. import plots_startup as ps
    from ..builder import scenario_from_spec
    from ..loops import EventDriven, Window
    from ..progress import track
    from ..simulation import simulate
    from ..startup import profile_metrics

    t0 = time.perf_counter()
    t = cfg["speed_profile"]
    sim = cfg["simulation"]
    spec = _fast_spec(cfg["spec"], t["fast_hold_s"]) if fast else copy.deepcopy(cfg["spec"])
    settle_s, print_s = _window(cfg, spec, fast, t["fast_hold_s"])
    window = Window.from_seconds(print_s, settle_s)
    dtype = "float32" if sim["dtype"] == "float32" else None
    todo = [("Hc2", on) for on in t["schedule_on"]]
    rows, changes, traces = [], [], {}
    fractions = {"min_speed_fraction": sim["min_speed_fraction"], "max_speed_fraction": sim["max_speed_fraction"]}
    for c, on in track(todo, "speed-profile: runs", unit="run", label=lambda x: f"{x[0]} {x[1]}"):
        sp = copy.deepcopy(spec)
        sp["controller"] = {**sp["controller"], "schedule_on": on}
        sc = scenario_from_spec(sp, "edc", dtype=dtype)
        loop = EventDriven(substeps=int(sim["substeps"]), **fractions)
        name = f"Hc2, schedule_on = {on}"
        w0 = time.perf_counter()
        res = simulate(sc, loop, window)
        jax.block_until_ready(jax.tree.leaves(res))
        wall = time.perf_counter() - w0
        s = res.summary
        rows.append({"run": name, "controller": c, "schedule_on": on, "deviation_rad": float(s.deviation_rad),
                     "mean_position_error_rad": float(s.mean_position_error_rad), "status": int(s.status),
                     "u_min_V": float(s.u_min_V), "u_max_V": float(s.u_max_V), "wall_s": wall})
        pm = profile_metrics(res, sc.reference)
        pm.insert(0, "run", name)
        pm["ramp_start_s"] = [float(sc.reference.time_at(a)) for a in pm["ramp_start_rad"]]
        pm["ramp_end_s"] = [float(sc.reference.time_at(b)) for b in pm["ramp_end_rad"]]
        changes.append(pm)
        traces[name] = _frame(res)
    runs = pd.DataFrame(rows)
    ch = pd.concat(changes, ignore_index=True) if changes else pd.DataFrame()
    if "scenario" in ch:
        ch = ch.drop(columns="scenario")

    ref = spec["reference"]
    out.text(
        "## Print modes: a speed profile (issue 21; docs/startup.md §1, §2, §4)\n\n"
        f"The reference holds {' → '.join(f'{float(v):g}' for v in ref['speeds_rad_s'])} rad/s "
        f"(holds {ref.get('hold_s')} s, {ref.get('shape', 'linear')} ramps {ref.get('ramp_s')} s"
        f"{', holds shortened by --fast' if fast else ''}), with the acceleration term K_a a_r in the "
        f"feed-forward. Window: {settle_s:g} s of settling, then {print_s:g} s of printing (the whole profile). "
        "H_c2 runs in the spatial scan scheduled on the reference speed and/or on the measured one. The "
        "observer-based baseline is not run: neither the time-driven loop nor the time-domain loop's sample "
        "updates model a speed profile.")
    out.table("runs", runs, "Per run: deviation max |e_θ − mean e_θ| over the printing window (spec "
                            f"{t['spec_deviation_rad']:g} rad), mean e_θ, status (0 ok), the voltage range, the wall "
                            "time (with compilation).")
    out.table("speed_changes", ch,
              "Per speed change (docs/startup.md §4, edcjax.startup.profile_metrics): hold_error_rad = mean e_θ over "
              "the preceding hold; ramp_deviation_rad = max |e_θ − hold_error| during the ramp; peak_error_rad = "
              "max |e_θ| over the ramp and the following hold; steady_error_rad = mean e_θ over the last quarter of "
              "the following hold; settling_pulses / settling_time_s from the ramp's end until |e_θ − steady| stays "
              "within 10 % of the change's peak (NaN: never); ramp_start_s / ramp_end_s: the reference's times.")
    out.figure("profile_traces", ps.profile_plot(traces, {}, ch, t["spec_deviation_rad"]),
               "Speed ω and reference ω_r (dashed), and the position error e_θ (eq. 5) against time for each run "
               "(style of the paper's figs 6–7); grey: the speed changes (ramps).")
    out.figure("speed_change_zoom", ps.change_zoom_plot(traces, ch),
               "The position error about each speed change, relative to the preceding hold's mean, against the "
               "time since the ramp's start (one panel per change; grey: the ramp).")
    for _, r in runs.iterrows():
        tag = r["controller"] + (f".{r['schedule_on']}" if r["schedule_on"] else "")
        out.value(f"{tag}.deviation_rad", float(r["deviation_rad"]))
    for _, r in ch.iterrows():
        run_row = runs[runs["run"] == r["run"]].iloc[0]
        tag = run_row["controller"] + (f".{run_row['schedule_on']}" if run_row["schedule_on"] else "")
        for m in ("ramp_deviation_rad", "peak_error_rad", "settling_time_s"):
            out.value(f"{tag}.ramp{int(r['ramp'])}.{m}", float(r[m]))
    out.value("wall_s", time.perf_counter() - t0)
    out.text(_headline(runs, ch, t["spec_deviation_rad"]))


def _headline(runs, ch, spec_rad) -> str:
    lines = ["### Headline numbers", ""]
    for _, r in runs.iterrows():
        sub = ch[ch["run"] == r["run"]] if len(ch) else ch
        parts = [f"{q['from_speed_rad_s']:g} → {q['to_speed_rad_s']:g} rad/s: deviation during the ramp "
                 f"{q['ramp_deviation_rad']:.4g} rad, peak {q['peak_error_rad']:.4g} rad, settled "
                 + (f"{1e3 * q['settling_time_s']:.4g} ms" if math.isfinite(q["settling_time_s"]) else "never")
                 + " after it" for _, q in sub.iterrows()]
        lines.append(f"- {r['run']}: deviation over the window {r['deviation_rad']:.4g} rad (spec {spec_rad:g})"
                     + ("" if r["status"] == 0 else f", **status {int(r['status'])}**") + "; " + "; ".join(parts)
                     + ".")
    return "\n".join(lines)
