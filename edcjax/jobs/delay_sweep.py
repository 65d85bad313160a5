"""``kind = "delay-sweep"``: how a computational delay τ degrades the event-driven loop
(lecture 6.2 "timing and computational delay"; docs/modelling.md §5).

The voltage computed at pulse k does not act at the pulse: it is written τ seconds later,
at t_k + τ, and the previous voltage stays on until then. The job sweeps τ from 0 to a
large fraction of the pulse period T_pulse = 2π/(PPR·ω) at each configured speed, for
the paper scenario (the scenario tables of ``experiments/edc_388.toml``), and reports

- the **deviation** max |e_θ − mean e_θ| over the printing window of the nonlinear
  spatial simulator, :func:`edcjax.simulate` with ``delay_s = τ``;
- the **spectral radius** ρ of the linearised delayed loop (below) and the **largest
  stable delay**: the smallest τ > 0 at which ρ reaches 1 (the loop is stable for every
  smaller delay).

The linear model is :class:`edcjax.linear.DelayedLoop`: the ZOH plant of eq. (7) with
its input switched at θ_k + ω_e τ, closed with the controller in direct form; with τ = 0
it has the poles of :func:`edcjax.linear.closed_loop`.

Config (scenario tables as for ``kind = "simulate"``; unknown keys are rejected)::

    kind = "delay-sweep"
    [motor] [encoder] [reference] [controller] [disturbance] [simulation]
    [delay_sweep]
    speeds_rad_s = [388.0]             # default: [reference.speed_rad_s]
    delay_fractions = [0.0, 0.1, ..., 0.9]   # τ / T_pulse; or delays_s = [...] (seconds)
    allow_delay_beyond_period = false  # τ ≥ T_pulse is refused unless true
    stability_search_max_fraction = 10.0   # the ρ < 1 search range, in T_pulse
    n_linear_points = 400              # grid of the ρ(τ) curve
    spec_deviation_rad = 0.25          # section 2

**The time-driven baseline** (``include_baseline = true``, the default) is swept too: the
observer-based PD of :mod:`edcjax.observer` (``[baseline]`` table as for
``kind = "compare"``: ``ppr`` (12), ``sample_period_s``, ``substeps``, gains, …) on the
same disturbance and time window, with the u computed at sample t_k acting from t_k + τ
(:func:`edcjax.simulate` with :class:`edcjax.TimeDriven` and ``delay_s``). Its delays are the same
*fractions*, of its own period T_s (with ``delays_s``, the same seconds, those ≥ T_s
skipped). Table ``baseline_delay_sweep``; figure ``deviation_vs_delay_fraction_both``.

With ``allow_delay_beyond_period = true`` the linear analysis covers τ ≥ T_pulse (m ≥ 1);
the nonlinear sweep is attempted too and, if the simulator cannot apply a voltage more
than one pulse late, the job stops with a one-line ConfigError saying so.

Timing (docs/timing.md §9): ``[controller.timing]`` and ``[baseline.timing]`` are refused
(the sweep sets the delay itself; kind ``timing`` sweeps execution times). The clock and
fault keys of ``[encoder]`` and ``[baseline]`` act in the simulations (built by
:func:`edcjax.builder.scenario_from_spec`); the linear predictions do not include them.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from ..config import (ConfigError, baseline_budget, pulse_period_s, refuse_unmodelled, validate_baseline,
                      validate_scenario_spec, validate_simulation, validate_top_level)
from ..progress import track
from ..schema import Table, key, option, quantity
from ..schema import validate as validate_table
from .common import check_nonempty, check_positive_speeds

__all__ = ["DEFAULT_DELAY_FRACTIONS", "run", "validate"]

DEFAULT_DELAY_FRACTIONS = [round(0.1 * i, 10) for i in range(10)]  # 0, 0.1, …, 0.9
FAST_SETTLE_S = 1.0
FAST_PRINT_S = 1.5
FAST_N_DELAYS = 4


# --------------------------------------------------------------------------- validation
def _spec_at(config: dict, speed: float) -> dict:
    c = {k: copy.deepcopy(config.get(k)) for k in ("motor", "encoder", "controller",
                                                   "disturbance", "simulation")}
    ref = copy.deepcopy(config.get("reference")) or {}
    if isinstance(ref, dict):
        ref["speed_rad_s"] = speed
    c["reference"] = ref
    return {k: v for k, v in c.items() if v is not None}


class DelaySweepTable(Table):
    """``[delay_sweep]``: the speeds and delays of the sweep, and the linear search."""

    speeds_rad_s: list[float] | None = option(
        None, description="speeds ω [rad/s] of the sweep (default: [reference.speed_rad_s])")
    delay_fractions: list[float] | None = option(
        None, description="delays τ as fractions of T_pulse = 2π/(PPR·ω) (default 0, 0.1, …, 0.9)")
    delays_s: list[float] | None = option(
        None, description="or the delays τ in seconds (exclusive with delay_fractions)")
    allow_delay_beyond_period: bool = option(
        False, description="analyse τ ≥ T_pulse too (refused otherwise)")
    stability_search_max_fraction: float = quantity(
        10.0, unit="T_pulse", gt=0, le=100.0, description="range of the ρ < 1 search")
    n_linear_points: int = quantity(400, unit="1", ge=10, le=100_000,
                                    description="grid of the ρ(τ) curve")
    spec_deviation_rad: float = quantity(0.25, unit="rad", gt=0,
                                         description="the deviation spec (section 2)")
    include_baseline: bool = option(True, description="sweep the time-driven baseline too")

    def check(self, prefix: str) -> None:
        check_positive_speeds(self.speeds_rad_s, prefix, "speeds_rad_s")
        if self.delay_fractions is not None and self.delays_s is not None:
            raise ConfigError(key(prefix, "delays_s"), "give either delay_fractions or delays_s, not both")
        check_nonempty(self.delay_fractions, prefix, "delay_fractions")
        check_nonempty(self.delays_s, prefix, "delays_s")


def validate(config: dict) -> dict:
    """Check a ``kind = "delay-sweep"`` config; return it normalised (defaults filled).

    Raises :class:`ConfigError` (one line, naming the dotted key) on any problem.
    """
    title = validate_top_level(config, "delay-sweep", ("delay_sweep", "baseline"),
                               title_default=None)["title"]
    # The sweep sets the computational delay itself (controller.delay_s per point, the baseline's
    # actuator delay): an update timing would replace it in the builder, and the sweep would
    # show nothing. The encoder's clock and fault keys act (the runs go through the builder).
    refuse_unmodelled(config, "delay-sweep", timing=("controller", "baseline"))
    base = validate_scenario_spec(config)
    ppr = base["encoder"]["ppr"]

    d = validate_table(DelaySweepTable, config.get("delay_sweep"), "delay_sweep")
    speeds = [base["reference"]["speed_rad_s"]] if d.speeds_rad_s is None else d.speeds_rad_s
    allow = d.allow_delay_beyond_period
    min_period = min(pulse_period_s(w, ppr) for w in speeds)
    if d.delays_s is not None:
        for v in d.delays_s:
            if v < 0:
                raise ConfigError("delay_sweep.delays_s", f"a delay must be >= 0, got {v}")
            if v >= min_period and not allow:
                raise ConfigError(
                    "delay_sweep.delays_s",
                    f"τ = {v:g} s is not shorter than the pulse period {min_period:g} s "
                    f"(2π/(PPR·ω) at {max(speeds):g} rad/s); set "
                    "delay_sweep.allow_delay_beyond_period = true to analyse it")
        mode, values = "seconds", d.delays_s
    else:
        fr = list(DEFAULT_DELAY_FRACTIONS) if d.delay_fractions is None else d.delay_fractions
        for v in fr:
            if v < 0:
                raise ConfigError("delay_sweep.delay_fractions", f"a delay must be >= 0, got {v}")
            if v >= 1.0 and not allow:
                raise ConfigError(
                    "delay_sweep.delay_fractions",
                    f"τ/T_pulse = {v:g} is a delay not shorter than the pulse period; set "
                    "delay_sweep.allow_delay_beyond_period = true to analyse it")
        mode, values = "fractions", fr
    ds = {
        "speeds_rad_s": speeds,
        "mode": mode,
        "values": values,
        "allow_delay_beyond_period": allow,
        "stability_search_max_fraction": d.stability_search_max_fraction,
        "n_linear_points": d.n_linear_points,
        "spec_deviation_rad": d.spec_deviation_rad,
        "include_baseline": d.include_baseline,
    }
    baseline = None
    if ds["include_baseline"]:
        baseline = validate_baseline(config, base)
    elif config.get("baseline") is not None:
        raise ConfigError("baseline", "given, but delay_sweep.include_baseline = false")

    specs = []
    for w in speeds:
        sc = _spec_at(config, w)
        try:
            spec = validate_scenario_spec(sc)
            spec["simulation"] = validate_simulation(sc, spec, batch=len(values), trace=False)
        except ConfigError as exc:
            msg = str(exc)[len(exc.key) + 2:] if exc.key else str(exc)
            raise ConfigError(exc.key, f"{msg} (at delay_sweep speed {w:g} rad/s)") from None
        specs.append(spec)
    if baseline is not None:
        sim0 = specs[0]["simulation"]
        n0, s0 = sim0["n_pulses"], sim0["settle_pulses"]
        f0 = speeds[0] * ppr / (2 * math.pi)  # the baseline runs the same seconds
        baseline_budget(baseline, print_s=(n0 - s0) / f0, settle_s=s0 / f0,
                        batch=len(values) * len(speeds), substeps=baseline["substeps"], trace=False)
    out = {"kind": "delay-sweep", "delay_sweep": ds, "specs": specs, "spec": base,
           "baseline": baseline}
    if title is not None:
        out["title"] = title
    return out


# --------------------------------------------------------------------------- the run
def _fast_subset(values: list[float], k: int) -> list[float]:
    if len(values) <= k:
        return list(values)
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))
    return [values[i] for i in idx]


def _processor_delay_s() -> tuple[float, float]:
    """Work before the output write of one event-driven update under the default
    :mod:`edcjax.cpuload` model: (cycles, seconds). An illustration, not a measurement."""
    from ..cpuload import EventDrivenSpec, ProcessorModel
    from ..realisation import OpCounts

    p, e = ProcessorModel(), EventDrivenSpec()
    ops = e.controller_ops + e.error_ops + e.feedforward_ops
    before = OpCounts(mul_before=ops.mul_before, add_before=ops.add_before,
                      div_before=ops.div_before, moves_before=ops.moves_before)
    cycles = (p.cycles_per_interrupt + p.cycles_per_timestamp_read + p.op_cycles(before)
              + p.cycles_per_update_overhead + p.cycles_per_output_write)
    return cycles, cycles / p.clock_Hz


def _delay_ms_axis(ax, frame, column="pulse_period_s"):
    """A top axis in milliseconds when every point shares one update period (one speed):
    τ [ms] = (τ/T) · T."""
    periods = np.unique(np.asarray(frame[column], dtype=float)) if column in frame else []
    if len(periods) != 1 or not math.isfinite(periods[0]):
        return None
    T_ms = 1e3 * float(periods[0])
    top = ax.secondary_xaxis("top", functions=(lambda f: f * T_ms, lambda ms: ms / T_ms))
    top.set_xlabel(f"computational delay τ [ms]  (T = {T_ms:.3g} ms)", fontsize=8)
    top.tick_params(labelsize=7)
    return top


def _plot_deviation(frame, limits, spec_rad):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401  (selects the headless backend)

    fig, ax = plt.subplots(figsize=(7.0, 3.9))
    notes = []
    for i, (w, sub) in enumerate(frame.groupby("speed_rad_s")):
        ok = sub["status"] == 0
        ax.plot(sub["delay_fraction"][ok], sub["deviation_rad"][ok], "o-", color=f"C{i}",
                label=f"{w:g} rad/s (nonlinear simulation)")
        bad = ~ok & np.isfinite(sub["deviation_rad"])
        if bad.any():
            ax.plot(sub["delay_fraction"][bad], sub["deviation_rad"][bad], "x", color=f"C{i}",
                    ms=9, label=f"{w:g} rad/s: failed run")
        lim = limits.loc[limits["speed_rad_s"] == w, "max_stable_delay_fraction"].iloc[0]
        x_max = float(np.nanmax(frame["delay_fraction"])) if len(frame) else 1.0
        if math.isfinite(lim) and lim <= 1.5 * max(x_max, 1e-12):
            ax.axvline(lim, color=f"C{i}", ls=":", lw=1.0,
                       label=f"{w:g} rad/s: linear stability limit τ/T = {lim:.3g}")
        else:
            notes.append(f"{w:g} rad/s: linear stability limit τ/T = {lim:.3g}")
    ax.axhline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad (paper §2)")
    if notes:
        ax.text(0.98, 0.03, "; ".join(notes) + " (beyond the axis)", transform=ax.transAxes,
                va="bottom", ha="right", fontsize=7)
    ax.set_xlabel("computational delay τ / T_pulse [-]")
    ax.set_ylabel("deviation max|e_θ − mean| [rad]")
    _delay_ms_axis(ax, frame)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Lecture §6.2 (not in the paper): deviation of the event-driven loop against "
                 "computational delay", fontsize=9)
    fig.tight_layout()
    return fig


def _plot_rho(curve, frame, limits):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401

    fig, ax = plt.subplots(figsize=(7.0, 3.9))
    for i, (w, sub) in enumerate(curve.groupby("speed_rad_s")):
        ax.plot(sub["delay_fraction"], sub["spectral_radius"], "-", color=f"C{i}",
                label=f"{w:g} rad/s, linearised delayed loop")
        pts = frame[frame["speed_rad_s"] == w]
        ax.plot(pts["delay_fraction"], pts["spectral_radius"], "o", color=f"C{i}", ms=4,
                label=f"{w:g} rad/s, delays of the nonlinear sweep")
        lim = limits.loc[limits["speed_rad_s"] == w, "max_stable_delay_fraction"].iloc[0]
        if math.isfinite(lim):
            ax.axvline(lim, color=f"C{i}", ls=":", lw=1.0,
                       label=f"{w:g} rad/s: ρ = 1 at τ/T = {lim:.3g}")
    ax.axhline(1.0, color="C3", ls="-.", lw=0.9, label="ρ = 1 (stability limit)")
    ax.axvline(1.0, color="0.5", ls="--", lw=0.8, label="τ = T_pulse (simulator's limit)")
    ax.set_xlabel("computational delay τ / T_pulse [-]")
    ax.set_ylabel("spectral radius ρ [-]")
    _delay_ms_axis(ax, frame)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Lecture §6.2 (not in the paper): spectral radius of the linearised delayed loop",
                 fontsize=9)
    fig.tight_layout()
    return fig


def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Sweep the computational delay and write tables, figures and values through ``out``."""
    import jax
    import pandas as pd

    from ..builder import loop_from_spec, scenario_from_spec
    from ..linear import DelayedLoop
    from ..loops import Window
    from ..result import SaveAt
    from ..simulation import simulate
    from ..status import status_message

    ds = cfg["delay_sweep"]
    dtype = cfg["specs"][0]["simulation"]["dtype"]
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not
    values = _fast_subset(ds["values"], FAST_N_DELAYS) if fast else list(ds["values"])
    n_lin = min(ds["n_linear_points"], 100) if fast else ds["n_linear_points"]

    def sim_window(spec):
        sim = spec["simulation"]
        n, settle = sim["n_pulses"], sim["settle_pulses"]
        if fast:
            f_p = spec["reference"]["speed_rad_s"] * spec["encoder"]["ppr"] / (2 * math.pi)
            settle = min(settle, math.ceil(FAST_SETTLE_S * f_p))
            n = min(n, settle + math.ceil(FAST_PRINT_S * f_p))
        return n, settle

    def scenario_at(spec, tau, dtype=dtype):
        """The scenario of ``spec`` with the computational delay τ (the sweep's, not the
        ``controller.delay_s`` of the config)."""
        spec = {**spec, "controller": {**spec["controller"], "delay_s": float(tau)}}
        return scenario_from_spec(spec, dtype="float32" if dtype == "float32" else None)

    def run_sim(spec, tau):
        res = simulate(scenario_at(spec, tau), loop_from_spec(spec), Window.of(*sim_window(spec)),
                       saveat=SaveAt(trace=False))
        jax.block_until_ready(res)
        return res.summary

    # τ ≥ T_pulse: refuse before the sweep if the simulator cannot apply it.
    for spec in cfg["specs"]:
        w, ppr = spec["reference"]["speed_rad_s"], spec["encoder"]["ppr"]
        T = pulse_period_s(w, ppr)
        taus = [v * T for v in values] if ds["mode"] == "fractions" else values
        big = [t for t in taus if t >= T]
        if big:
            try:
                simulate(scenario_at(spec, max(big)), loop_from_spec(spec), Window.of(3, 0),
                         saveat=SaveAt(trace=False))
            except (ValueError, NotImplementedError) as exc:
                raise ConfigError(
                    "delay_sweep.allow_delay_beyond_period",
                    f"the spatial simulator cannot handle τ ≥ T_pulse ({max(big):g} s ≥ "
                    f"{T:g} s at {w:g} rad/s): {str(exc).splitlines()[0]}") from None

    rows, curve_rows, limit_rows, windows = [], [], [], []
    for spec in cfg["specs"]:
        w, ppr = spec["reference"]["speed_rad_s"], spec["encoder"]["ppr"]
        sc64 = scenario_at(spec, 0.0, dtype="float64")  # the linear analysis is float64 numpy
        loop = DelayedLoop(sc64.motor, sc64.controller, w, ppr=ppr)
        T = loop.period_s
        taus = [v * T for v in values] if ds["mode"] == "fractions" else list(values)
        lim_s, note = loop.max_stable_delay_s(max_fraction=ds["stability_search_max_fraction"],
                                              n_grid=n_lin)
        rho0 = loop.spectral_radius(0.0)
        dev0 = None
        n_w, settle_w = sim_window(spec)  # recorded: the paper job compares windows across sections
        out.value(f"window_at_{w:g}", {"n_updates": n_w, "settle_updates": settle_w})
        f_p = w * ppr / (2 * math.pi)
        windows.append(f"{w:g} rad/s: {settle_w / f_p:.3g} s of settling ({settle_w} pulses), then "
                       f"{(n_w - settle_w) / f_p:.3g} s of printing ({n_w - settle_w} pulses)")
        for tau in track(taus, f"delay sweep {w:g} rad/s", unit="delay"):
            rho = loop.spectral_radius(tau)
            kmax = loop.max_stable_gain(tau, n_grid=100 if fast else 400)
            s = run_sim(spec, tau)
            dev, status = float(s.deviation_rad), int(s.status)
            mean_err = float(s.mean_position_error_rad)
            rate = float(s.update_rate_Hz)
            if tau == 0.0 and status == 0:
                dev0 = dev
            rows.append({
                "speed_rad_s": w, "ppr": ppr, "pulse_period_s": T,
                "delay_s": tau, "delay_fraction": tau / T, "delay_angle_rad": w * tau,
                "spectral_radius": rho, "linear_stable": bool(rho < 1.0),
                "max_stable_gain": kmax,
                "deviation_rad": dev,
                "mean_position_error_rad": mean_err, "update_rate_Hz": rate,
                "status": status,
                "status_message": status_message(status),
                "spec_met": bool(status == 0 and dev <= ds["spec_deviation_rad"]),
            })
        for r in rows:
            if r["speed_rad_s"] == w:
                r["deviation_vs_no_delay"] = (r["deviation_rad"] / dev0
                                              if dev0 and math.isfinite(r["deviation_rad"]) else math.nan)
        grid = np.linspace(0.0, ds["stability_search_max_fraction"] * T, n_lin)
        for tau in grid:
            curve_rows.append({"speed_rad_s": w, "delay_s": tau, "delay_fraction": tau / T,
                               "spectral_radius": loop.spectral_radius(tau)})
        limit_rows.append({
            "speed_rad_s": w, "ppr": ppr, "pulse_period_s": T, "rho_no_delay": rho0,
            "max_stable_delay_s": lim_s, "max_stable_delay_fraction": lim_s / T,
            "max_stable_delay_angle_rad": w * lim_s,
            "searched_up_to_fraction": ds["stability_search_max_fraction"], "note": note,
        })
    frame = pd.DataFrame(rows)
    curve = pd.DataFrame(curve_rows)
    limits = pd.DataFrame(limit_rows)

    ctrl = cfg["spec"]["controller"]
    cyc, tau_cpu = _processor_delay_s()
    T_ref = pulse_period_s(ds["speeds_rad_s"][0], cfg["spec"]["encoder"]["ppr"])
    out.text(
        "## Computational delay (lecture 6.2)\n\n"
        f"The voltage computed at pulse k acts from t_k + τ on; the previous one stays on until "
        f"then. Controller {ctrl['type']}, {cfg['spec']['encoder']['ppr']} PPR, paper scenario. "
        "Deviation: nonlinear spatial simulator (edcjax.simulate with delay_s = τ). Stability: "
        "spectral radius ρ of the linearised loop (eq. 7) whose ZOH is split exactly at "
        "θ_k + ω_e τ into two sub-intervals (Φ1, Γ1 over ω_e τ with the old voltage; Φ2, Γ2 "
        "over Δθ − ω_e τ with the new one).\n\n"
        f"Window of the deviation{' (shortened by --fast)' if fast else ''}: " + "; ".join(windows)
        + f"; {cfg['specs'][0]['simulation']['substeps']} RK4 sub-steps per pulse.\n\n"
        f"For scale: under the default CPU-load model (edcjax.cpuload, assumed 20 MHz MCU) the "
        f"work before the output write is ≈ {cyc:g} cycles = {tau_cpu * 1e6:.1f} µs, i.e. "
        f"τ/T_pulse ≈ {tau_cpu / T_ref:.1e} at {ds['speeds_rad_s'][0]:g} rad/s."
    )
    out.table("delay_sweep", frame,
              "Per speed and delay: τ, τ/T_pulse (T_pulse = 2π/(PPR·ω)), ω·τ, ρ of the "
              "linearised delayed loop, the nonlinear deviation over the printing window, its "
              "ratio to the deviation without delay, status, and whether the "
              f"{ds['spec_deviation_rad']:g} rad spec is met.")
    out.table("stability_limit", limits,
              "Largest delay for which the linearised loop is stable for every smaller delay "
              "(first crossing of ρ = 1; inf: no crossing in the searched range).")
    out.table("spectral_radius_curve", curve,
              "ρ of the linearised delayed loop on a fine grid of delays.", floatfmt=".5g")
    out.figure("deviation_vs_delay", _plot_deviation(frame, limits, ds["spec_deviation_rad"]),
               "Nonlinear deviation against τ/T_pulse per speed; dotted: the linear stability "
               "limit; dash-dot: the spec.")
    out.figure("spectral_radius_vs_delay", _plot_rho(curve, frame, limits),
               "Spectral radius of the linearised delayed loop against τ/T_pulse (dots: the "
               "sweep's delays; dotted: stability limit; dashed: one pulse period).")

    for lr in limit_rows:
        tag = f"{lr['speed_rad_s']:g}"
        out.value(f"max_stable_delay_s_at_{tag}", lr["max_stable_delay_s"])
        out.value(f"max_stable_delay_fraction_at_{tag}", lr["max_stable_delay_fraction"])
        out.value(f"rho_no_delay_at_{tag}", lr["rho_no_delay"])
        sub = frame[frame["speed_rad_s"] == lr["speed_rad_s"]]
        first, last = sub.iloc[0], sub.iloc[-1]
        out.value(f"deviation_rad_at_{tag}_delay_fraction_{first['delay_fraction']:.3g}",
                  float(first["deviation_rad"]))
        out.value(f"deviation_rad_at_{tag}_delay_fraction_{last['delay_fraction']:.3g}",
                  float(last["deviation_rad"]))
        out.value(f"max_stable_gain_at_{tag}_delay_fraction_{first['delay_fraction']:.3g}",
                  float(first["max_stable_gain"]))
        out.value(f"max_stable_gain_at_{tag}_delay_fraction_{last['delay_fraction']:.3g}",
                  float(last["max_stable_gain"]))
        out.value(f"all_runs_ok_at_{tag}", bool((sub["status"] == 0).all()))
    if cfg.get("baseline") is not None:
        _baseline_sweep(cfg, out, frame, values, sim_window)

    lines = []
    for lr in limit_rows:
        lim = lr["max_stable_delay_fraction"]
        sub = frame[frame["speed_rad_s"] == lr["speed_rad_s"]]
        first, last = sub.iloc[0], sub.iloc[-1]
        lines.append(
            f"- {lr['speed_rad_s']:g} rad/s: ρ(0) = {lr['rho_no_delay']:.4f}; "
            + (f"the linearised loop is stable for τ < {lr['max_stable_delay_s'] * 1e3:.3f} ms "
               f"= {lim:.3f} T_pulse"
               if math.isfinite(lim) and lim > 0 else lr["note"])
            + f". Gain margin (largest stable K): {first['max_stable_gain']:.3g} at τ/T = "
            f"{first['delay_fraction']:.3g}, {last['max_stable_gain']:.3g} at τ/T = "
            f"{last['delay_fraction']:.3g}; deviation {first['deviation_rad']:.4g} → "
            f"{last['deviation_rad']:.4g} rad.")
    out.text("### Stability limit\n\n" + "\n".join(lines))


def _baseline_sweep(cfg, out, edc_frame, values, sim_window) -> None:
    """Sweep the same delays (as fractions of T_s) on the time-driven baseline."""
    import jax
    import jax.numpy as jnp
    import pandas as pd

    from ..builder import loop_from_spec, scenario_from_spec
    from ..loops import Window
    from ..result import SaveAt
    from ..scenario import Actuator
    from ..simulation import simulate
    from ..status import status_message

    ds, bl = cfg["delay_sweep"], cfg["baseline"]
    Ts = bl["sample_period_s"]
    rows = []
    for spec in cfg["specs"]:
        w = spec["reference"]["speed_rad_s"]
        n_p, settle_p = sim_window(spec)
        T_p = pulse_period_s(w, spec["encoder"]["ppr"])
        settle = math.ceil(settle_p * T_p / Ts - 1e-9)
        n = max(settle + 1, math.ceil(n_p * T_p / Ts - 1e-9))
        bspec = {**spec, "baseline": dict(bl)}
        kff = spec["controller"].get("feedforward_gain_V_s_per_rad")
        if kff is not None:  # both controllers share u_ff = K_ff ω_r (eq. 6)
            bspec["baseline"]["feedforward_gain_V_s_per_rad"] = kff
        loop = loop_from_spec(bspec, "baseline")
        sc0 = scenario_from_spec(bspec, "baseline")
        taus = ([v * Ts for v in values] if ds["mode"] == "fractions"
                else [v for v in values if v < Ts])
        dev0 = None
        for tau in track(taus, f"delay sweep, baseline {w:g} rad/s", unit="delay"):
            if tau >= Ts:
                continue  # the split-step baseline needs τ < T_s
            # The delay is set on the built scenario: Scenario's constructor bounds it by
            # the pulse period (the event-driven limit); the time-driven loop checks τ < T_s.
            act = sc0.actuator
            sc = sc0 if tau == 0.0 else sc0.replace(actuator=Actuator(
                voltage_limit_V=act.voltage_limit_V, delay_s=jnp.asarray(float(tau)),
                drive=act.drive))
            if spec["simulation"]["dtype"] == "float32":
                sc = sc.astype(jnp.float32)
            res = simulate(sc, loop, Window.of(n, settle), saveat=SaveAt(trace=False))
            jax.block_until_ready(res)
            s = res.summary
            dev, status = float(s.deviation_rad), int(s.status)
            if tau == 0.0 and status == 0:
                dev0 = dev
            rows.append({"speed_rad_s": w, "ppr": bl["ppr"], "sample_period_s": Ts,
                         "delay_s": tau, "delay_fraction": tau / Ts, "deviation_rad": dev,
                         "mean_position_error_rad": float(s.mean_position_error_rad),
                         "status": status, "status_message": status_message(status),
                         "spec_met": bool(status == 0 and dev <= ds["spec_deviation_rad"])})
        for r in rows:
            if r["speed_rad_s"] == w:
                r["deviation_vs_no_delay"] = (r["deviation_rad"] / dev0 if dev0 else math.nan)
    frame = pd.DataFrame(rows)
    out.table("baseline_delay_sweep", frame,
              f"Time-driven baseline (observer-based PD, {bl['ppr']} PPR, T_s = {Ts * 1e3:g} ms): "
              "deviation over the same printing window with the u computed at t_k acting from "
              "t_k + τ; τ/T_s as for the event-driven sweep's τ/T_pulse.")
    out.figure("deviation_vs_delay_fraction_both", _plot_both(edc_frame, frame, ds["spec_deviation_rad"]),
               "Deviation against the delay as a fraction of each controller's own update "
               "period: T_pulse = 2π/(PPR·ω) for the event-driven loop, T_s for the baseline.")
    for w, sub in frame.groupby("speed_rad_s"):
        first, last = sub.iloc[0], sub.iloc[-1]
        out.value(f"baseline_deviation_rad_at_{w:g}_delay_fraction_{first['delay_fraction']:.3g}",
                  float(first["deviation_rad"]))
        out.value(f"baseline_deviation_rad_at_{w:g}_delay_fraction_{last['delay_fraction']:.3g}",
                  float(last["deviation_rad"]))
        out.value(f"baseline_all_runs_ok_at_{w:g}", bool((sub["status"] == 0).all()))


def _plot_both(edc, base, spec_rad):
    import matplotlib.pyplot as plt

    from .. import plots  # noqa: F401

    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for i, (w, sub) in enumerate(edc.groupby("speed_rad_s")):
        ok = sub["status"] == 0
        ax.plot(sub["delay_fraction"][ok], sub["deviation_rad"][ok], "o-", color=f"C{i}",
                label=f"event-driven, {w:g} rad/s (τ/T_pulse)")
    for i, (w, sub) in enumerate(base.groupby("speed_rad_s")):
        ok = sub["status"] == 0
        ax.plot(sub["delay_fraction"][ok], sub["deviation_rad"][ok], "s--", color=f"C{i}",
                mfc="none", label=f"baseline, {w:g} rad/s (τ/T_s)")
    ax.axhline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad (paper §2)")
    ax.set_xlabel("computational delay / the loop's own update period [-]")
    ax.set_ylabel("deviation max|e_θ − mean| [rad]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Lecture §6.2 (not in the paper): computational delay, event-driven vs "
                 "time-driven baseline", fontsize=9)
    fig.tight_layout()
    return fig
