"""``kind = "cpu-load"``: CPU load of the event-driven controller vs the time-driven baseline
(paper section 5, "a factor 5 less CPU load"; docs/modelling.md §5; lecture 6.3 operation counts).

CPU load = Σ over event types of event rate [1/s] × cycles per event / clock [Hz]
(:mod:`edcjax.cpuload`). The job:

1. **Event rates.** The event-driven rate is *simulated*: :func:`edcjax.simulate` runs the
   paper scenario (the shared scenario tables ``[motor]``, ``[encoder]``, ``[controller]``,
   ``[disturbance]`` and ``[simulation]``, as in ``experiments/edc_388.toml``) at every
   speed, and ``summary.update_rate_Hz`` (pulses per second over the printing
   window) is used. On average it equals the nominal PPR·ω/2π (a PD on the time error
   keeps the error bounded, so the mean speed is ω_r); both columns are written. All
   speeds run as one vmapped batch: the window is the largest ``settle`` and total pulse
   count over the speeds (at least ``settle_s``/``print_s`` seconds at every speed). With
   ``scale_pages_per_min_with_speed`` (default) the sheet rate scales with the speed so
   that the sheet pitch in angle (ω·60/ppm) stays that of ``reference_speed_rad_s``: a
   printer that runs slower prints fewer pages per minute. The baseline's rates are
   nominal (the shared ``[baseline]`` table's ``sample_period_s`` and ``ppr``): 1/T_s
   sample interrupts (250 Hz) plus one time-stamping interrupt per 12 PPR pulse,
   12·ω/2π per second (741/s at 388 rad/s).
2. **Costs per event** from operation counts (:mod:`edcjax.realisation`) and the
   ``[processor]`` model (every field of :class:`edcjax.cpuload.ProcessorModel`; the shared
   table of :mod:`edcjax.schema.scenario`, whose ``[[processor.tasks]]`` this kind refuses:
   its loads are the two controllers' own).
3. Writes the tables ``cpu_load`` (loads and their ratio over speed), ``event_costs``,
   ``assumptions``, ``factor_sensitivity`` (the ratio against each assumption, one at a
   time), ``factor_five_conditions`` (the values at which the paper's factor 5 appears),
   ``operation_counts`` (lecture 6.3.9/6.3.10 PID, H_c1, H_c2, the baseline's observer
   and PD, computed by the realisations), the figures ``cpu_load_vs_speed`` and
   ``ratio_vs_assumptions``, and headline values (``ratio_at_388``, …).

**The factor 5 is not a consequence of the update rates.** 250 Hz / 61.75 Hz = 4.05 at
388 rad/s; the ratio of the *loads* is 4.05·C_s/C_e + 12·C_p/C_e (C_e, C_s, C_p: cycles
of one event-driven update, one baseline sample, one baseline pulse interrupt), so it
depends entirely on the assumed costs. The report says which assumptions give 5.

Config (every key optional except ``kind``; unknown keys are rejected)::

    kind = "cpu-load"
    [motor] [encoder] [controller] [disturbance] [simulation]   # the shared scenario tables
                     # default [disturbance]: the paper scenario of experiments/edc_388.toml;
                     # [encoder] ppr and [controller] (type "Hc1" | "Hc2", kp, kd,
                     # realisation) are the event-driven loop whose update is counted
    [baseline]       # the shared baseline table: sample_period_s (0.004) and ppr (12) set its rates
    [cpu_load]
    speeds_rad_s = [200, 250, 300, 350, 388, 400, 450, 500]
    factor_speed_rad_s = 388.0      # speed of the sensitivity / factor-5 tables
    target_ratio = 5.0              # the paper's "factor 5"
    rate_source = "simulated"       # or "nominal": which EDC rate the loads use
    reference_speed_rad_s = 388.0   # speed at which [disturbance] sheets are specified
    scale_pages_per_min_with_speed = true
    schedule_online = false         # H_c2's coefficients computed at every pulse
    schedule_speed = "measured"     # or "reference"
    observer_cost_scale = 1.0       # the baseline observer's cost, × its counted operations
    observer_extrapolate_with = "measured"   # or "estimate"
    hardware_capture = false        # baseline pulses time-stamped by a capture unit
    [processor]
    preset = "fixed"                # or "float" (software floating point)
    clock_Hz = 20e6
    arithmetic = "fixed"
    cycles_per_add = 2.0            # ... every ProcessorModel field, units in the names
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Literal

import numpy as np


from ..config import (ConfigError, validate_baseline, validate_scenario_spec, validate_simulation,
                      validate_top_level)
from ..cpuload import (
    DEFAULT_FACTORS,
    assumptions,
    baseline_spec,
    cpu_load,
    edc_spec,
    event_cost_table,
    factor_five_conditions,
    factor_sensitivity,
    load_table,
    operation_counts_table,
    processor_model,
    pulse_rate_Hz,
)
from ..schema import Table, option, quantity
from ..schema import validate as validate_table
from ..schema.scenario import Processor
from .common import check_positive_speeds
from .compare import FAST_PRINT_S, FAST_SETTLE_S

__all__ = [
    "DEFAULT_SPEEDS_RAD_S",
    "PAPER_DISTURBANCE",
    "PAPER_SIMULATION",
    "UPDATE_RATE_ONLY_RATIO_NOTE",
    "run",
    "validate",
]

# The shared scenario tables it reads (the speeds are [cpu_load]'s, so no [reference]) and its own.
SCENARIO_TABLES = ("motor", "encoder", "controller", "disturbance", "simulation")
OWN_TABLES = ("baseline", "cpu_load", "processor")
DEFAULT_SPEEDS_RAD_S = [200.0, 250.0, 300.0, 350.0, 388.0, 400.0, 450.0, 500.0]
PAPER_RATIO = 5.0  # section 5: "a factor 5 less CPU load"
# --fast uses the comparison's shortened window (FAST_SETTLE_S, FAST_PRINT_S, imported
# above), so that the fast 388 rad/s run is the compare section's scenario too.
UPDATE_RATE_ONLY_RATIO_NOTE = (
    "The update rates alone give 250 Hz / 61.75 Hz = 4.05 at 388 rad/s (4.03 with the "
    "paper's 'approximately 62 Hz'): that is **not** the paper's factor 5."
)

# The paper scenario of experiments/edc_388.toml (the paper gives no torque magnitudes;
# docs/modelling.md §6): mean load, a component at 8.0e-3 rad^-1, sheets at 80 pages/min at 388 rad/s.
PAPER_DISTURBANCE = {
    "load_Nm": 1.0e-3,
    "sine": [{"amplitude_Nm": 5.0e-4, "freq_rad_per_rad": 8.0e-3, "phase_rad": 0.3}],
    "sheets": [{
        "pages_per_min": 80.0, "torque_Nm": 2.0e-3, "nip_length_rad": 150.0,
        "entry_width_rad": 6.3, "exit_width_rad": 6.3, "first_sheet_rad": 20.0,
        "edge_shape": "quintic",
    }],
}
PAPER_SIMULATION = {"settle_s": 2.0, "print_s": 5.0, "substeps": 16}


# --------------------------------------------------------------------------- validation
class CpuLoadTable(Table):
    """``[cpu_load]``: the speeds, the target and the cost assumptions of the two loops.

    The controllers themselves are the shared scenario tables: ``[encoder]`` and
    ``[controller]`` (the event-driven loop whose rate is simulated and whose update is
    counted), ``[baseline]`` (the time-driven observer PD: its T_s and PPR set its rates).
    """

    speeds_rad_s: list[float] | None = option(
        None, description="speeds ω [rad/s] of the load table (default 200 … 500 rad/s)")
    factor_speed_rad_s: float = quantity(
        388.0, unit="rad/s", gt=0, description="speed of the sensitivity and factor-5 tables")
    target_ratio: float = quantity(
        PAPER_RATIO, unit="1", gt=0, description="the load ratio claimed (section 5: 5)")
    rate_source: Literal["simulated", "nominal"] = option(
        "simulated", description="event-driven rate of the loads: simulated, or PPR·ω/2π")
    reference_speed_rad_s: float = quantity(
        388.0, unit="rad/s", gt=0, description="speed at which the [disturbance] sheets are given")
    scale_pages_per_min_with_speed: bool = option(
        True, description="scale pages/min with the speed (fixed sheet pitch in angle)")
    schedule_online: bool = option(
        False, description="H_c2's coefficients computed at every pulse (counted), not precomputed")
    schedule_speed: Literal["reference", "measured"] = option(
        "measured", description="speed H_c2 is scheduled on when schedule_online (cost only)")
    observer_cost_scale: float = quantity(
        1.0, unit="1", ge=0, description="baseline observer cost × the counted operations")
    observer_extrapolate_with: Literal["measured", "estimate"] = option(
        "measured", description="baseline observer extrapolates with the measured or estimated speed")
    hardware_capture: bool = option(
        False, description="baseline pulses time-stamped by a capture unit (no interrupt)")

    def check(self, prefix: str) -> None:
        check_positive_speeds(self.speeds_rad_s, prefix, "speeds_rad_s")


ProcessorTable = Processor
"""``[processor]``: the shared table of :mod:`edcjax.schema.scenario` (its cycle costs are this
kind's assumptions; its ``[[processor.tasks]]`` are the competing tasks of ``[controller.timing]``)."""


def _processor(table) -> dict:
    p = validate_table(Processor, table, "processor")
    if p.tasks:
        # The loads here are the controllers' own (an update's cycles × its rate); the tasks'
        # utilisation is the timing kind's (edcjax.timing.response_time_analysis).
        raise ConfigError("processor.tasks", 'is not read by kind = "cpu-load" (its loads are the two '
                                             "controllers' own); the competing tasks are kind timing's")
    return p.costs()


def _edc(spec: dict, lc: CpuLoadTable) -> dict:
    """The event-driven loop of the cost model: the shared [encoder] and [controller]."""
    ctrl = spec["controller"]
    if ctrl["type"] not in ("Hc1", "Hc2"):
        raise ConfigError("controller.type", "the CPU-load model counts the operations of H_c1 "
                                             f"(eq. 8) or H_c2 (eq. 9), got {ctrl['type']!r}")
    if lc.schedule_online and ctrl["type"] != "Hc2":
        raise ConfigError("cpu_load.schedule_online",
                          "only H_c2 (eq. 9) is gain-scheduled; set controller.type = \"Hc2\"")
    return {"ppr": spec["encoder"]["ppr"], "controller": ctrl["type"], "kp": ctrl["kp"],
            "kd": ctrl["kd"], "realisation": ctrl["realisation"],
            "schedule_online": lc.schedule_online, "schedule_speed": lc.schedule_speed}


def _scenario_config(config: dict, speed: float, ref_speed: float, scale_ppm: bool):
    """The scenario tables of ``config`` at one speed (sheets rescaled); the paper
    scenario's disturbance and window where the config gives none."""
    dist = copy.deepcopy(config.get("disturbance", PAPER_DISTURBANCE))
    if scale_ppm and isinstance(dist, dict):
        sheets = dist.get("sheets", [])
        if isinstance(sheets, dict):
            sheets = [sheets]
        if isinstance(sheets, list):
            for s in sheets:
                ppm = s.get("pages_per_min") if isinstance(s, dict) else None
                if isinstance(ppm, (int, float)) and not isinstance(ppm, bool):
                    s["pages_per_min"] = float(ppm) * speed / ref_speed
            dist["sheets"] = sheets
    out = {k: copy.deepcopy(config[k]) for k in ("motor", "encoder", "controller", "baseline")
           if k in config}
    out.update(reference={"speed_rad_s": speed}, disturbance=dist,
               simulation=copy.deepcopy(config.get("simulation", PAPER_SIMULATION)))
    return out


def validate(config: dict) -> dict:
    """Check a ``kind = "cpu-load"`` config; return it normalised (defaults filled).

    Raises :class:`ConfigError` (one line, naming the dotted key) on any problem.
    """
    title = validate_top_level(config, "cpu-load", OWN_TABLES, scenario_tables=SCENARIO_TABLES,
                               seed=False, title_default=None)["title"]
    lct = validate_table(CpuLoadTable, config.get("cpu_load"), "cpu_load")
    proc = _processor(config.get("processor"))
    speeds = list(DEFAULT_SPEEDS_RAD_S) if lct.speeds_rad_s is None else lct.speeds_rad_s
    lc = {
        "speeds_rad_s": speeds,
        "factor_speed_rad_s": lct.factor_speed_rad_s,
        "target_ratio": lct.target_ratio,
        "rate_source": lct.rate_source,
        "reference_speed_rad_s": lct.reference_speed_rad_s,
        "scale_pages_per_min_with_speed": lct.scale_pages_per_min_with_speed,
    }
    # The speed list always contains the factor speed (the headline row).
    all_speeds = sorted(set(speeds) | {lc["factor_speed_rad_s"]})
    lc["table_speeds_rad_s"] = all_speeds

    # The scenario at every speed (sheets are checked against each speed's pitch).
    specs, sims = [], []
    for w in all_speeds:
        sc_cfg = _scenario_config(config, w, lc["reference_speed_rad_s"],
                                  lc["scale_pages_per_min_with_speed"])
        try:
            spec = validate_scenario_spec(sc_cfg)
        except ConfigError as exc:
            msg = str(exc)[len(exc.key) + 2:] if exc.key else str(exc)
            raise ConfigError(exc.key, f"{msg} (at cpu_load speed {w:g} rad/s)") from None
        sims.append(validate_simulation(sc_cfg, spec, batch=len(all_speeds), trace=True))
        specs.append(spec)
    lc["edc"] = _edc(specs[0], lct)
    # The time-driven baseline: the shared [baseline] table (its rates are nominal, 1/T_s and
    # PPR·ω/2π, so only its sample period and PPR enter the loads).
    bl = validate_baseline(config, specs[0])
    lc["baseline"] = {"sample_period_s": bl["sample_period_s"], "ppr": bl["ppr"],
                      "observer_cost_scale": lct.observer_cost_scale,
                      "observer_extrapolate_with": lct.observer_extrapolate_with,
                      "hardware_capture": lct.hardware_capture}
    sim = dict(sims[0])
    sim["n_pulses"] = max(s["n_pulses"] for s in sims)
    sim["settle_pulses"] = max(s["settle_pulses"] for s in sims)
    # Each speed's own window (settle_s, print_s at its pulse rate): the statistics of a speed
    # cover exactly its window, as a run of that speed alone would (the batch runs to the longest).
    sim["windows"] = [[s["n_pulses"], s["settle_pulses"]] for s in sims]

    # Check the cost model objects build (every range is already checked above).
    try:
        edc_spec(lc["edc"])
        baseline_spec(lc["baseline"])
        processor_model(proc)
    except ValueError as exc:  # pragma: no cover - the tables enforce the ranges
        raise ConfigError("cpu_load", str(exc).splitlines()[0]) from None
    out = {"kind": "cpu-load", "cpu_load": lc, "processor": proc, "specs": specs,
           "simulation": sim}
    if title is not None:
        out["title"] = title
    return out


# --------------------------------------------------------------------------- the run
def _simulated_rates(cfg: dict, fast: bool):
    """Simulate every speed in one vmapped batch; returns (rates, statuses, deviations,
    windows) with the statistics of each speed over its own window (n, settle) in pulses."""
    import jax

    from ..builder import loop_from_spec, scenario_from_spec
    from ..loops import Window
    from ..scenario import stack
    from ..simulation import simulate

    sim = cfg["simulation"]
    if sim["dtype"] == "float64" and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not
    speeds = cfg["cpu_load"]["table_speeds_rad_s"]
    ppr = cfg["cpu_load"]["edc"]["ppr"]
    windows = [tuple(w) for w in sim.get("windows", [[sim["n_pulses"], sim["settle_pulses"]]] * len(speeds))]
    if fast:
        short = []
        for w, (n, settle) in zip(speeds, windows, strict=True):
            f_p = w * ppr / (2 * math.pi)
            settle = min(settle, math.ceil(FAST_SETTLE_S * f_p - 1e-9))
            short.append((min(n, settle + math.ceil(FAST_PRINT_S * f_p - 1e-9)), settle))
        windows = short
    n_all = max(n for n, _ in windows)
    realisation = cfg["cpu_load"]["edc"]["realisation"]  # same loop up to rounding
    dtype = "float32" if sim["dtype"] == "float32" else None
    specs = [{**s, "controller": {**s["controller"], "realisation": realisation}}
             for s in cfg["specs"]]
    batch = stack([scenario_from_spec(s, dtype=dtype) for s in specs])
    res = simulate(batch, loop_from_spec({**specs[0], "simulation": sim}),
                   Window.of(n_all, min(settle for _, settle in windows)))
    jax.block_until_ready(res)
    # Per speed, over its own window (pulses settle+1 … n, rows settle … n−1 of the trace):
    # deviation max |e_θ − mean| and the pulse rate (count − 1) / (t_last − t_first), as the
    # simulator's summary defines them.
    t_s = np.asarray(res.trace.t_s, dtype=np.float64)
    e = np.asarray(res.trace.position_error_rad, dtype=np.float64)
    rates, deviations = [], []
    for i, (n, settle) in enumerate(windows):
        ew = e[i, settle:n]
        mean = float(np.mean(ew))
        deviations.append(max(float(np.max(ew)) - mean, mean - float(np.min(ew))))
        rates.append((n - settle - 1) / (t_s[i, n - 1] - t_s[i, settle]))
    return (np.asarray(rates), np.asarray(res.summary.status), np.asarray(deviations), windows)


def _load_frame(cfg, edc, bl, proc, sim_rates, statuses, deviations, windows):
    import pandas as pd

    from ..status import status_message

    lc = cfg["cpu_load"]
    speeds = lc["table_speeds_rad_s"]
    nominal = load_table(speeds, edc, bl, proc)
    ce = edc.pulse_cost().cycles(proc)
    cs = bl.sample_cost().cycles(proc)
    cp = bl.pulse_cost().cycles(proc)
    rows = []
    for i, w in enumerate(speeds):
        nom = nominal.iloc[i]
        ok = int(statuses[i]) == 0
        r_sim = float(sim_rates[i]) if ok else math.nan
        le_sim = cpu_load([("edc_pulse", r_sim, edc.pulse_cost())], proc) if ok else math.nan
        lb = float(nom["baseline_load_pct"]) / 100.0
        le_nom = float(nom["edc_load_pct"]) / 100.0
        use_sim = lc["rate_source"] == "simulated"
        le = le_sim if use_sim else le_nom
        rows.append({
            "speed_rad_s": w,
            "edc_rate_simulated_Hz": r_sim,
            "edc_rate_nominal_Hz": float(nom["edc_rate_Hz"]),
            "edc_sim_status": status_message(int(statuses[i])),
            "edc_sim_deviation_rad": float(deviations[i]),
            "edc_sim_settle_pulses": int(windows[i][1]),
            "edc_sim_window_pulses": int(windows[i][0] - windows[i][1]),
            "edc_cycles_per_pulse": ce,
            "edc_load_pct": 100.0 * le,
            "edc_load_nominal_rate_pct": 100.0 * le_nom,
            "baseline_update_rate_Hz": bl.update_rate_Hz,
            "baseline_interrupt_rate_Hz": float(nom["baseline_interrupt_rate_Hz"]),
            "baseline_cycles_per_sample": cs,
            "baseline_cycles_per_pulse": cp,
            "baseline_load_pct": 100.0 * lb,
            "update_rate_ratio": bl.update_rate_Hz / (r_sim if use_sim else float(nom["edc_rate_Hz"])),
            "ratio": (lb / le if le > 0 else math.inf) if math.isfinite(le) else math.nan,
            "ratio_nominal_rate": float(nom["ratio"]),
        })
    return pd.DataFrame(rows)


def _plot_loads(frame, target, rate_source):
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    from .. import plots  # noqa: F401  (selects the headless backend)

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10.5, 3.8))
    w = frame["speed_rad_s"]
    ax.plot(w, frame["baseline_load_pct"], "s-", color="C1",
            label="time-driven baseline (12 PPR, 250 Hz)")
    ax.plot(w, frame["edc_load_pct"], "o-", color="C0",
            label=f"event-driven (1 PPR), {rate_source} rate")
    ax.plot(w, frame["edc_load_nominal_rate_pct"], "x:", color="C0", alpha=0.7,
            label="event-driven, nominal rate PPR·ω/2π")
    ax.set_xlabel("motor speed ω [rad/s]")
    ax.set_ylabel("CPU load [% of the processor]")
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title("CPU load against speed (log scale)", fontsize=9)
    ax2.plot(w, frame["ratio"], "o-", color="C2", label="load ratio baseline / event-driven")
    ax2.plot(w, frame["update_rate_ratio"], "^--", color="0.4", label="update-rate ratio 250 Hz / f_e")
    ax2.axhline(target, color="C3", ls="-.", lw=1.0, label=f"paper: factor {target:g}")
    ax2.set_xlabel("motor speed ω [rad/s]")
    ax2.set_ylabel("ratio [-]")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=7)
    ax2.set_title("Ratio of the two loads", fontsize=9)
    fig.suptitle(f"Paper §5 (\"a factor {target:g} less CPU load\"): CPU load of both controllers, "
                 "under the assumed processor model", fontsize=10)
    fig.tight_layout()
    return fig


# x-axis name and unit of each swept assumption (cpuload.DEFAULT_FACTORS), and a scale
# for the tick values: the axis says what was varied and in what unit.
_FACTOR_AXES = {
    "Ts_s": ("baseline sample period T_s [ms]", 1e3),
    "observer_cost_scale": ("observer cost scale [× the counted observer operations]", 1.0),
    "preset": ("arithmetic preset [category]", 1.0),
    "hardware_capture": ("pulses time-stamped by a capture unit [category]", 1.0),
    "schedule_online": ("H_c2 coefficients computed at every pulse [category]", 1.0),
}


def _factor_axis(factor: str) -> tuple[str, float]:
    """(label with unit, scale) for a factor 'where.field'. Fields named cycles_per_X are
    counts of processor cycles per X; the others are listed in _FACTOR_AXES."""
    field = factor.partition(".")[2]
    if field in _FACTOR_AXES:
        return _FACTOR_AXES[field]
    if field.startswith("cycles_per_"):
        what = field.removeprefix("cycles_per_").replace("_", " ")
        return f"cost of one {what} [processor cycles]", 1.0
    return f"{field} [as configured]", 1.0


def _plot_sensitivity(sens, target, update_ratio):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401

    factors = list(dict.fromkeys(sens["factor"]))
    ncol = 3
    nrow = math.ceil(len(factors) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(11.0, 3.0 * nrow), squeeze=False)
    for ax, factor in zip(axes.ravel(), factors, strict=False):  # spare axes hidden below
        sub = sens[sens["factor"] == factor]
        vals = list(sub["value"])
        ratio = sub["ratio"].to_numpy(dtype=float)
        d = sub["is_default"].to_numpy()
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
        label, scale = _factor_axis(factor)
        if numeric:
            # A numeric sweep: points joined in order of the value.
            x = np.asarray(vals, dtype=float) * scale
            ax.plot(x, ratio, "o-", color="C2", label="load ratio")
            ax.plot(x[d], ratio[d], "o", mfc="none", ms=11, color="k", label="value in use")
            if np.all(x > 0) and x.max() / x.min() > 50:
                ax.set_xscale("log")
            elif np.any(x > 0) and x.max() > 50 * max(np.min(x[x > 0]), 1e-300):
                ax.set_xscale("symlog", linthresh=float(np.min(x[x > 0])))
        else:
            # Categories have no order: one bar each, nothing joined.
            x = np.arange(len(vals))
            bars = ax.bar(x, ratio, width=0.5, color=np.where(d, "C2", "0.75"), edgecolor="k",
                          lw=0.6)
            for bar, name in zip(bars, vals, strict=True):
                bar.set_gid(f"category={name}")
            for xi, r in zip(x, ratio, strict=True):
                ax.text(xi, r, f"{r:.1f}", ha="center", va="bottom", fontsize=7)
            ax.set_xticks(x, [str(v) for v in vals])
            ax.set_xlim(-0.75, len(vals) - 0.25)
        ax.axhline(target, color="C3", ls="-.", lw=0.9)
        ax.axhline(update_ratio, color="0.4", ls="--", lw=0.9)
        ax.set_title(factor, fontsize=8)
        ax.set_xlabel(label, fontsize=7)
        ax.set_ylabel("load ratio [-]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    for ax in axes.ravel()[len(factors):]:
        ax.set_visible(False)
    fig.suptitle(f"Paper §5 (\"factor {target:g}\"): load ratio baseline / event-driven against each "
                 f"assumption, one at a time\n(dash-dot: the paper's factor {target:g}; dashed: "
                 f"update-rate ratio {update_ratio:.2f}; open circle / green bar: value in use)",
                 fontsize=9)
    fig.tight_layout()
    return fig


def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Compute the CPU-load comparison and write its tables, figures and values."""
    import pandas as pd

    lc = cfg["cpu_load"]
    w_f = lc["factor_speed_rad_s"]
    target = lc["target_ratio"]
    edc = edc_spec(lc["edc"], w_f)
    bl = baseline_spec(lc["baseline"])
    proc = processor_model(cfg["processor"])
    tag = f"{w_f:g}"

    # 1. event rates from the simulation, loads over speed ------------------------------
    sim_rates, statuses, deviations, windows = _simulated_rates(cfg, fast)
    frame = _load_frame(cfg, edc, bl, proc, sim_rates, statuses, deviations, windows)
    n, settle = windows[cfg["cpu_load"]["table_speeds_rad_s"].index(w_f)]
    f_w = w_f * edc.ppr / (2 * math.pi)
    row = frame[frame["speed_rad_s"] == w_f].iloc[0]
    f_e = float(pulse_rate_Hz(w_f, edc.ppr))
    rate_only = bl.update_rate_Hz / f_e

    out.text(
        "## CPU load: event-driven vs time-driven baseline (paper section 5)\n\n"
        "CPU load = Σ over event types of rate [1/s] × cycles per event / clock [Hz]. "
        f"Event-driven: {lc['edc']['controller']} (Kp = {lc['edc']['kp']:g}, Kd = "
        f"{lc['edc']['kd']:g}) in {lc['edc']['realisation']} form, {edc.ppr} PPR, one pulse "
        "interrupt + one control update per pulse; its rate is "
        + ("simulated" if lc["rate_source"] == "simulated" else "nominal")
        + f" (edcjax.simulate on the paper scenario at each speed, over that speed's own window: "
        f"at {tag} rad/s {settle} pulses ({settle / f_w:.3g} s) of settling, then {n - settle} pulses "
        f"({(n - settle) / f_w:.3g} s) of printing{' (shortened by --fast)' if fast else ''}, "
        f"{cfg['simulation']['substeps']} RK4 sub-steps per pulse; the nominal PPR·ω/2π is shown "
        "beside it). Baseline: "
        f"{bl.update_rate_Hz:g} Hz observer + PD updates and "
        + ("no pulse interrupts (hardware capture)" if bl.hardware_capture else
           f"one time-stamping interrupt per {bl.ppr} PPR pulse ({bl.ppr}·ω/2π per second)")
        + ".\n\n"
        f"{UPDATE_RATE_ONLY_RATIO_NOTE} Here: {bl.update_rate_Hz:g} / {f_e:.2f} = "
        f"{rate_only:.2f} at {tag} rad/s. The load ratio is "
        f"{rate_only:.2f}·C_s/C_e + {bl.ppr / edc.ppr:g}·C_p/C_e "
        f"(C_e = {edc.pulse_cost().cycles(proc):g}, C_s = {bl.sample_cost().cycles(proc):g}, "
        f"C_p = {bl.pulse_cost().cycles(proc):g} cycles), so it is set by the assumed costs, "
        f"not by the rates: with the assumptions below it is **{row['ratio']:.2f}** at "
        f"{tag} rad/s."
    )
    out.table(
        "cpu_load", frame,
        "CPU load of both controllers against speed. edc_rate_simulated_Hz: update rate of the "
        "simulated event-driven loop over the printing window (NaN if the run failed, see "
        "edc_sim_status); edc_sim_settle_pulses, edc_sim_window_pulses: that speed's window; "
        "edc_rate_nominal_Hz = PPR·ω/2π. edc_load_pct uses the "
        f"{lc['rate_source']} rate; ratio = baseline_load_pct / edc_load_pct; "
        "ratio_nominal_rate uses PPR·ω/2π; update_rate_ratio = 250 Hz / f_e (the rates alone).",
    )

    # 2. assumptions -------------------------------------------------------------------
    lines = assumptions(edc, bl, proc)
    lines.append(
        "Event-driven rates: " + (
            "simulated with edcjax.simulate (paper scenario; sheet rate scaled with the speed "
            "so that the pitch in angle is fixed)" if lc["scale_pages_per_min_with_speed"]
            else "simulated with edcjax.simulate (paper scenario, pages/min as configured)")
        if lc["rate_source"] == "simulated" else "Event-driven rates: nominal PPR·ω/2π.")
    lines.append("Baseline rates: nominal (1/T_s, and PPR·ω/2π pulse interrupts).")
    out.text("### Assumptions\n\n" + "\n".join(f"- {s}" for s in lines))
    out.table("assumptions", pd.DataFrame({"index": range(1, len(lines) + 1), "assumption": lines}),
              "The CPU-load model's assumptions with the numbers in use (every processor number "
              "is an assumption; the paper gives none).")
    costs = event_cost_table(edc.events(w_f) + bl.events(w_f), proc)
    out.table("event_costs", costs,
              f"Cost of each event type at {tag} rad/s (nominal rates): operation counts, fixed "
              "per-event items and cycles under the processor model.")

    # 3. sensitivity and factor 5 ---------------------------------------------------------
    sens = factor_sensitivity(w_f, DEFAULT_FACTORS, edc, bl, proc)
    out.table("factor_sensitivity", sens,
              f"How the load ratio at {tag} rad/s (nominal rates) moves with each assumption, "
              "one at a time around the configured model (is_default marks the value in use).")
    scenarios = [
        ("configured", edc, bl),
        ("configured + hardware capture", edc, dataclasses.replace(bl, hardware_capture=True)),
    ]
    if lc["edc"]["controller"] == "Hc2":
        scenarios.append((
            "configured + hardware capture + H_c2 scheduled online (measured speed)",
            dataclasses.replace(edc, schedule_online=True, schedule_speed="measured"),
            dataclasses.replace(bl, hardware_capture=True)))
    ff = factor_five_conditions(w_f, target, proc, scenarios)
    out.table("factor_five_conditions", ff,
              f"Under which assumptions the model gives the paper's factor {target:g} at {tag} "
              "rad/s: for each scenario the ratio with the configured processor, and the value of "
              "one factor (everything else unchanged) at which the ratio equals the target "
              "(NaN: not reachable).")
    reach = ff[np.isfinite(ff["value_for_ratio"])]
    ff_lines = [f"- {r.scenario}: ratio {r.ratio_at_defaults:.2f}; {r.factor} = "
                f"{r.value_for_ratio:.4g} gives {target:g}" for r in reach.itertuples()]
    out.text(
        f"### When does the factor {target:g} appear?\n\n"
        f"With the configured assumptions the model gives {row['ratio']:.2f}, not {target:g}. "
        "The factor appears only under the conditions below (one factor moved at a time); "
        "each rests on an assumed cycle cost, so the paper's number cannot be derived from the "
        "paper itself.\n\n" + ("\n".join(ff_lines) if ff_lines else "- (none within the search bounds)")
    )

    # 4. operation counts (lecture 6.3.9-6.3.10) -------------------------------------------
    ops = operation_counts_table(lc["edc"]["kp"], lc["edc"]["kd"], w_f)
    out.table("operation_counts", ops,
              "Operation counts before and after the output write (lecture rule: 0 coefficients "
              "cost nothing, ±1 no multiplication, m terms m − 1 additions; moves = state copies), "
              "computed by edcjax.realisation. The lecture states 8 mult + 7 add before the "
              "output for the direct form, 2 + 2 before and 8 + 5 after for the state-space form.")

    def ops_of(controller_prefix, realisation):
        sel = ops[ops["controller"].str.startswith(controller_prefix) & (ops["realisation"] == realisation)]
        return sel.iloc[0]

    for key, (pref, real) in {
        "lecture_pid_direct": ("lecture PID", "direct"),
        "lecture_pid_state_space": ("lecture PID", "state_space"),
        "hc1_direct": ("H_c1", "direct"),
        "hc1_state_space": ("H_c1", "state_space"),
        "hc2_direct": ("H_c2", "direct"),
        "hc2_state_space": ("H_c2", "state_space"),
    }.items():
        r = ops_of(pref, real)
        for col in ("mul_before", "add_before", "mul_after", "add_after"):
            out.value(f"{key}_{col}", int(r[col]))

    # 5. figures -------------------------------------------------------------------------
    out.figure("cpu_load_vs_speed", _plot_loads(frame, target, lc["rate_source"]),
               "Left: CPU load of both controllers against speed (log scale). Right: their ratio "
               f"and the update-rate ratio 250 Hz / f_e; dash-dot: the paper's factor {target:g}.")
    out.figure("ratio_vs_assumptions", _plot_sensitivity(sens, target, rate_only),
               f"Load ratio at {tag} rad/s against each assumption, one at a time (open circle: "
               "the value in use).")

    # 6. headline values ---------------------------------------------------------------
    out.value(f"ratio_at_{tag}", float(row["ratio"]))
    out.value(f"ratio_nominal_rate_at_{tag}", float(row["ratio_nominal_rate"]))
    out.value(f"update_rate_ratio_at_{tag}", rate_only)
    out.value(f"edc_rate_simulated_Hz_at_{tag}", float(row["edc_rate_simulated_Hz"]))
    out.value(f"edc_rate_nominal_Hz_at_{tag}", float(row["edc_rate_nominal_Hz"]))
    out.value(f"edc_load_pct_at_{tag}", float(row["edc_load_pct"]))
    out.value(f"baseline_load_pct_at_{tag}", float(row["baseline_load_pct"]))
    out.value("edc_cycles_per_pulse", float(edc.pulse_cost().cycles(proc)))
    out.value("baseline_cycles_per_sample", float(bl.sample_cost().cycles(proc)))
    out.value("baseline_cycles_per_pulse", float(bl.pulse_cost().cycles(proc)))
    out.value("target_ratio", target)
    out.value("factor_five_reproduced_with_configured_assumptions",
              bool(abs(float(row["ratio"]) - target) < 0.05 * target))
    out.value("rate_source", lc["rate_source"])
    out.value("all_simulations_ok", bool(np.all(statuses == 0)))
