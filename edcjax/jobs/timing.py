"""``kind = "timing"``: the real-time timing of both controllers (issue 20; lecture 6.2,
in the manner of TrueTime and JitterTime).

The event-driven controller (H_c2, eq. 9, 1 PPR) runs in the encoder's interrupt; the
observer-based baseline (paper §4: 12 PPR, 250 Hz) in a periodic one. On the controller
board each update takes an execution time C_j that varies from update to update, and
competes with other periodic tasks under fixed priorities (the semantics are those of
``edcjax.timing``, HELPERS "Semantics" 1–6: C_j = b + s·u_j with u_j ~ U[0, 1) drawn per
update from the scenario's seed; the output is written when the update finishes, ``asap``,
lecture 6.2.3 "shorter but unknown" delay; an update not finished at the next release
overruns and is skipped, aborted or queued). At every speed of ``timing.speeds_rad_s``
(200–500 rad/s) and for both controllers the job computes:

1. **Deviation against the execution-time spread** (table ``spread_sweep``, figure
   ``deviation_vs_spread``): policy ``asap``, C = b + s·u uniform, no competing tasks; s as a
   fraction of the loop's own update period (2π/(PPR·ω) or T_s; ``spread_fractions``). Per
   point ``batch`` scenarios with different seeds (independent per-update draws; the same
   seeds at every point: common random numbers, so the curves are not noise); the mean,
   the 99 % quantile and the maximum of the deviation max|e_θ − mean e_θ| over the
   printing window, and the mean/max release→output delay.
2. **Deviation against the ISR's priority and the competing load** (table
   ``priority_load``, figure ``deviation_vs_load``): the ``[[processor.tasks]]`` set with
   every execution time scaled so that its total utilisation is each of ``task_loads``,
   the ISR at each of ``isr_priorities`` (lower = more urgent; tasks with a smaller number
   preempt it). The response-time analysis of each point (table
   ``response_time_analysis``, one row per task and the ISR:
   :func:`edcjax.timing.response_time_analysis`, the classic R = C + Σ_hp ⌈R/T⌉ C with the
   ISR's worst case b + s and its period the update period at that speed) and its
   summary beside the simulated largest delay (table ``rta_summary``). Not modelled: caches,
   pipelines, DMA and bus contention, interrupt entry/exit beyond the execution time,
   the tasks' own jitter, blocking on shared resources (no priority inversion).
3. **Overrun rate** (table ``overrun``, figure ``overrun_rate``): overruns per release, the
   skipped (incl. aborted and lost) updates and the deviation, per overrun policy
   (``overrun_policies``), against the spread (``overrun_spread_fractions``, no tasks) and
   against the competing load (``overrun_task_loads``, the ISR below every task).
4. **A missed and a spurious pulse** (table ``pulse_faults``, figure
   ``pulse_fault_traces`` in the style of the paper's figs 6–7): true pulse k (the one
   ``fault_after_s`` into the printing window) missed, or a spurious event at fraction
   ``spurious_position_fraction`` of the interval after it; without detection and with the
   plausibility window ``detection_window`` (HELPERS "Semantics" 6). Against the clean run of
   the same scenario: Δe = e_θ,fault − e_θ,clean; peak max|Δe| after the fault; permanent
   offset the mean Δe over the last fifth of the window (at 1 PPR an uncounted pulse is
   a one-revolution slip, 2π rad; at 12 PPR π/6); recovery the time after the fault until
   |Δe − offset| stays below ``RECOVERY_FRACTION`` of the peak.
5. **Mean-square stability boundary** of the event-driven loop (tables ``jitter_margin``,
   ``ms_gain_boundary``, ``jitter_margin_checks``, figure ``jitter_margin``), from the
   jump-linear model of :mod:`edcjax.linear` (i.i.d. delays τ_k = C_k < T_pulse): the jitter
   margin (the largest uniform spread s that is mean-square stable,
   :func:`edcjax.linear.jitter_margin_s`) against speed at the loop-gain multipliers K of
   ``margin_gains`` (K = 1: the design; at K = 1 H_c2 is MS stable for every spread up to the
   pulse period, so the margin is only finite at larger K), and the largest MS-stable K
   against the spread (:func:`ms_gain_margin`), with Monte Carlo check points of the
   nonlinear simulator at ``mc_check_gain_multiples`` × that K. The baseline has no
   jump-linear model here (time-driven).

Config (scenario tables as for ``kind = "compare"``, plus the timing tables of the
scenario; unknown keys are rejected)::

    kind = "timing"
    [motor] [encoder] [reference] [controller] [disturbance] [simulation]
    [controller.timing]      # the event-driven ISR's nominal timing (the sweeps vary it)
    [[processor.tasks]]      # the competing tasks (name, period_s, execution_time_s, priority)
    [baseline] [baseline.timing]
    [timing]                 # TimingTable below

The printing window is ``simulation.settle_s`` then ``simulation.print_s`` at every speed
(pulses at ω·PPR/2π, samples at 1/T_s); ``--fast`` shortens it (``FAST_SETTLE_S``,
``FAST_PRINT_S``) and takes the ends of every grid (``FAST_*``).
"""

from __future__ import annotations

import copy
import io
import math
from typing import Literal

import numpy as np

from ..config import (ConfigError, baseline_budget, check_budget, pulse_period_s, validate_baseline,
                      validate_scenario_spec, validate_simulation, validate_top_level, window_sizes)
from ..schema import Table, key, option, quantity
from ..schema import validate as validate_table
from .common import check_nonempty, check_positive_speeds

__all__ = ["CONTROLLERS", "FAST_PRINT_S", "FAST_SETTLE_S", "RECOVERY_FRACTION", "TimingTable", "run",
           "seeds", "validate"]

CONTROLLERS = ("edc", "baseline")
CONTROLLER_LABEL = {"edc": "event-driven H_c2 (1 PPR)", "baseline": "observer-based PD (12 PPR, 250 Hz)"}
POLICIES = ("skip", "abort", "queue")

FAST_SETTLE_S = 0.5
FAST_PRINT_S = 1.0
FAST_BATCH = 8
FAST_POINTS = 3  # points of each grid under --fast (its ends and middle)
FAST_MC_BATCH = 16

RECOVERY_FRACTION = 0.05
"""The fault has been recovered from when |Δe − permanent offset| stays below this
fraction of the peak |Δe| (a 5 % band, as a settling time is usually defined)."""

PERMANENT_OFFSET_RAD = 0.01
"""A permanent offset above this (4 % of the 0.25 rad spec) counts as a permanent one."""


# --------------------------------------------------------------------------- validation
class TimingTable(Table):
    """``[timing]``: the grids of the timing study (module docstring, items 1–5)."""

    speeds_rad_s: list[float] = option(
        default_factory=lambda: [200.0, 300.0, 400.0, 500.0],
        description="speeds ω [rad/s] of every sweep (the paper's range: 200–500)")
    controllers: list[Literal["edc", "baseline"]] = option(
        default_factory=lambda: list(CONTROLLERS),
        description="the controllers studied: edc (event-driven, [controller]) and/or baseline")
    batch: int = quantity(64, unit="1", ge=2, le=100_000,
                          description="scenarios (seeds of the per-update draws) per point")
    spread_fractions: list[float] = option(
        default_factory=lambda: [0.0, 0.1, 0.2, 0.4, 0.6, 0.8],
        description="execution-time spreads s of item 1, in the loop's own update period")
    task_loads: list[float] = option(
        default_factory=lambda: [0.0, 0.2, 0.4, 0.6],
        description="total utilisation of the competing tasks (their execution times scaled)")
    isr_priorities: list[int] | None = option(
        None, description="the ISR's priorities of item 2 (default: above, between and below the tasks)")
    overrun_spread_fractions: list[float] = option(
        default_factory=lambda: [0.8, 1.0, 1.2, 1.6, 2.0],
        description="spreads of the overrun study, in the update period (no tasks)")
    overrun_task_loads: list[float] = option(
        default_factory=lambda: [0.2, 0.4, 0.6, 0.8, 0.9],
        description="competing loads of the overrun study (the ISR below every task)")
    overrun_policies: list[Literal["skip", "abort", "queue"]] = option(
        default_factory=lambda: list(POLICIES), description="overrun policies compared")
    fault_after_s: float = quantity(0.5, unit="s", gt=0,
                                    description="the missed/spurious pulse, into the printing window")
    detection_window: list[float] = option(
        default_factory=lambda: [0.5, 1.5],
        description="accepted pulse interval [lo, hi] in nominal periods (the detection runs)")
    spurious_position_fraction: float = quantity(
        0.3, unit="1", gt=0, lt=1, description="where in the pulse interval the spurious event is")
    trace_speed_rad_s: float | None = quantity(
        None, unit="rad/s", gt=0, description="speed of the fault traces (default: reference.speed_rad_s)")
    spec_deviation_rad: float = quantity(0.25, unit="rad", gt=0, description="the deviation spec (paper §2)")
    margin_speeds: int = quantity(7, unit="1", ge=2, le=1000,
                                  description="speeds of the jitter-margin curve, lowest to highest")
    margin_gains: list[float] = option(
        default_factory=lambda: [1.0, 12.0, 16.0, 20.0],
        description="loop-gain multipliers K of H (1: the design) of the jitter-margin curves")
    margin_spread_fractions: list[float] = option(
        default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 0.95],
        description="spreads of the MS gain boundary, in the admissible range T − b")
    analysis_grid: int = quantity(16, unit="1", ge=2, le=1024,
                                  description="atoms of the uniform delay law in the jump-linear analysis")
    mc_check_gain_multiples: list[float] = option(
        default_factory=lambda: [0.8, 1.2],
        description="Monte Carlo check points: gains at these multiples of the MS gain margin")
    mc_check_batch: int = quantity(64, unit="1", ge=2, le=100_000,
                                   description="scenarios per Monte Carlo check point")

    def check(self, prefix: str) -> None:
        check_positive_speeds(self.speeds_rad_s, prefix, "speeds_rad_s")
        for name in ("controllers", "spread_fractions", "task_loads", "overrun_spread_fractions",
                     "overrun_task_loads", "overrun_policies", "margin_gains", "margin_spread_fractions",
                     "mc_check_gain_multiples"):
            check_nonempty(getattr(self, name), prefix, name)
        check_nonempty(self.isr_priorities, prefix, "isr_priorities")
        for name in ("controllers", "overrun_policies", "isr_priorities"):
            values = getattr(self, name) or []
            if len(set(values)) != len(values):
                raise ConfigError(key(prefix, name), f"must not repeat an entry, got {values!r}")
        for name in ("spread_fractions", "overrun_spread_fractions"):
            for v in getattr(self, name):
                if not v >= 0:
                    raise ConfigError(key(prefix, name), f"entries must be >= 0, got {v}")
        for name in ("margin_gains", "mc_check_gain_multiples"):
            for v in getattr(self, name):
                if not v > 0:
                    raise ConfigError(key(prefix, name), f"entries must be > 0, got {v}")
        for v in self.margin_spread_fractions:
            if not 0 <= v < 1:
                raise ConfigError(key(prefix, "margin_spread_fractions"),
                                  f"entries must be in [0, 1) (the jump-linear model needs every delay below "
                                  f"the pulse period), got {v}")
        for name in ("task_loads", "overrun_task_loads"):
            for v in getattr(self, name):
                if not 0 <= v < 1:
                    raise ConfigError(key(prefix, name), f"entries must be in [0, 1), got {v}")
        w = self.detection_window
        if len(w) != 2 or not 0 < w[0] < w[1]:
            raise ConfigError(key(prefix, "detection_window"), f"must be [lo, hi] with 0 < lo < hi, got {w!r}")


def _spec_at(config: dict, speed: float) -> dict:
    """The scenario tables of ``config`` at reference speed ``speed``."""
    c = {k: copy.deepcopy(v) for k, v in config.items()
         if k not in ("kind", "title", "seed", "timing", "baseline")}
    c["reference"] = {**(c.get("reference") or {}), "speed_rad_s": speed}
    return c


def update_period_s(which: str, speed_rad_s: float, ppr: int, sample_period_s: float) -> float:
    """The loop's own update period: the pulse period 2π/(PPR·ω) (event-driven) or T_s."""
    return pulse_period_s(speed_rad_s, ppr) if which == "edc" else float(sample_period_s)


def validate(config: dict) -> dict:
    """Check a ``kind = "timing"`` config; return it normalised.

    Raises :class:`ConfigError` (one line, naming the dotted key) on any problem, before
    anything is compiled.
    """
    title = validate_top_level(config, "timing", ("timing", "baseline"), title_default=None)["title"]
    t = validate_table(TimingTable, config.get("timing"), "timing")
    base = validate_scenario_spec(config)
    ppr = base["encoder"]["ppr"]
    tasks = [dict(tk) for tk in (base.get("processor") or {}).get("tasks", [])]
    task_prios = {int(tk["priority"]): tk["name"] for tk in tasks}
    if not tasks and (any(v > 0 for v in t.task_loads) or t.given("overrun_task_loads")):
        raise ConfigError("processor.tasks", "the load study of timing.task_loads needs at least one "
                                             "[[processor.tasks]]")
    u_tasks = sum(tk["execution_time_s"] / tk["period_s"] for tk in tasks)
    if tasks and not u_tasks > 0:
        raise ConfigError("processor.tasks", "the tasks' execution times are all 0: the load cannot be scaled")

    prios = t.isr_priorities
    if prios is None:  # above every task, between each two, below every task
        ps = sorted(task_prios)
        prios = ([max(ps[0] - 1, 0)] + [a + 1 for a, b in zip(ps, ps[1:], strict=False) if b - a > 1]
                 + [ps[-1] + 1]) if ps else [0]
        prios = [p for i, p in enumerate(prios) if p not in task_prios and p not in prios[:i]]
    for p in prios:
        if p in task_prios:
            raise ConfigError("timing.isr_priorities",
                              f"priority {p} is task {task_prios[p]!r}'s (priorities are distinct)")
    trace_speed = t.trace_speed_rad_s or base["reference"]["speed_rad_s"]
    speeds = list(t.speeds_rad_s)

    baseline = validate_baseline(config, base) if "baseline" in t.controllers else None
    if baseline is None and config.get("baseline") is not None:
        raise ConfigError("baseline", "given, but timing.controllers has no 'baseline'")
    T_s = baseline["sample_period_s"] if baseline is not None else 4e-3
    # The ISR's timing as normalised by the schema ("cpuload" resolved to seconds); a
    # controller without its [*.timing] table runs the defaults (C = 0 nominal).
    timing = {"edc": dict(base["controller"].get("timing") or {}),
              "baseline": dict((baseline or {}).get("timing") or {})}
    for c in t.controllers:
        tt = timing[c]
        T = update_period_s(c, max(speeds), ppr, T_s)
        u_isr = (float(tt.get("execution_time_s", 0.0)) + 0.5 * float(tt.get("execution_spread_s", 0.0))) / T
        for name, loads in (("task_loads", t.task_loads), ("overrun_task_loads", t.overrun_task_loads)):
            for load in loads:
                if load + u_isr > 1.0:
                    raise ConfigError(
                        key("timing", name),
                        f"load {load:g} with the {CONTROLLER_LABEL[c]} ISR's mean utilisation "
                        f"{u_isr:.3g} at {max(speeds):g} rad/s is over 1")

    specs = {}
    for w in sorted(set(speeds) | {trace_speed} | set(margin_grid(speeds, t.margin_speeds))
                    | set(margin_grid(speeds, 2))):
        sc = _spec_at(config, w)
        try:
            spec = validate_scenario_spec(sc)
            spec["simulation"] = validate_simulation(sc, spec, batch=t.batch, trace=False)
        except ConfigError as exc:
            msg = str(exc)[len(exc.key) + 2:] if exc.key else str(exc)
            raise ConfigError(exc.key, f"{msg} (at timing speed {w:g} rad/s)") from None
        specs[w] = spec
    sim_table = config.get("simulation") or {}
    if "print_s" not in sim_table:
        raise ConfigError("simulation.print_s", "is required: both controllers run the same seconds")
    print_s = float(sim_table["print_s"])
    settle_s = float(sim_table.get("settle_s", 0.0))
    if t.fault_after_s >= print_s:
        raise ConfigError("timing.fault_after_s",
                          f"must be inside the printing window (simulation.print_s = {print_s:g} s)")

    # Budget: every batch of the study, the largest window (lowest speed of the highest
    # pulse rate) for each, checked before anything is compiled.
    n_points = (len(t.spread_fractions) + len(t.task_loads) * len(prios)
                + len(t.overrun_policies) * (len(t.overrun_spread_fractions) + len(t.overrun_task_loads)))
    scen = n_points * t.batch * len(speeds) + len(t.mc_check_gain_multiples) * t.mc_check_batch * 3
    n_edc, _ = window_sizes(max(speeds), print_s=print_s, settle_s=settle_s, ppr=ppr)
    if "edc" in t.controllers:
        check_budget("timing.batch", steps=n_edc, batch=scen, substeps=base.get("simulation", {}).get(
            "substeps", specs[speeds[0]]["simulation"]["substeps"]), what="event-driven pulses")
    if baseline is not None:
        baseline_budget(baseline, print_s=print_s, settle_s=settle_s, batch=scen,
                        substeps=baseline["substeps"], trace=False)
    out = {
        "kind": "timing",
        "timing": {**t.model_dump(), "isr_priorities": prios, "trace_speed_rad_s": trace_speed},
        "spec": base, "specs": specs, "baseline": baseline, "tasks": tasks,
        "task_utilisation": u_tasks, "print_s": print_s, "settle_s": settle_s, "ppr": ppr,
        "timing_tables": timing,
    }
    if title is not None:
        out["title"] = title
    return out


def margin_grid(speeds: list[float], n: int) -> list[float]:
    """The speeds of the jitter-margin curve: ``n`` equally spaced from the lowest to the highest."""
    return [float(w) for w in np.linspace(min(speeds), max(speeds), int(n))]


def seeds(base_seed: int, n: int) -> list[int]:
    """The seeds of a batch of ``n``: base_seed, base_seed + 1, … (the same at every point
    of a sweep: common random numbers)."""
    return [int(base_seed) + i for i in range(int(n))]


# --------------------------------------------------------------------------- building
class _Study:
    """The scenarios of the study: specs per controller and speed, built by the builder."""

    def __init__(self, cfg: dict, fast: bool):
        self.cfg, self.fast = cfg, fast
        self.t = cfg["timing"]
        self.print_s = min(cfg["print_s"], FAST_PRINT_S) if fast else cfg["print_s"]
        self.settle_s = min(cfg["settle_s"], FAST_SETTLE_S) if fast else cfg["settle_s"]
        self.ppr = cfg["ppr"]
        bl = cfg.get("baseline") or {}
        self.T_s = bl.get("sample_period_s", 4e-3)
        self.dtype = cfg["spec"].get("simulation", {}).get("dtype") or next(
            iter(cfg["specs"].values()))["simulation"]["dtype"]

    def period_s(self, which: str, w: float) -> float:
        return update_period_s(which, w, self.ppr, self.T_s)

    def window(self, which: str, w: float) -> tuple[int, int]:
        if which == "edc":
            return window_sizes(w, print_s=self.print_s, settle_s=self.settle_s, ppr=self.ppr)
        return window_sizes(w, print_s=self.print_s, settle_s=self.settle_s, ppr=1,
                            sample_period_s=self.T_s)

    def spec(self, which: str, w: float, *, timing: dict | None = None, tasks: list[dict] | None = None,
             faults: dict | None = None) -> dict:
        """The spec at speed ``w`` with the ISR's timing table updated by ``timing``, the
        competing tasks ``tasks`` ([] = none) and the encoder fault keys ``faults``."""
        spec = copy.deepcopy(self.cfg["specs"][w])
        tt = {**self.cfg["timing_tables"][which], **(timing or {})}
        if which == "edc":
            spec["controller"] = {**spec["controller"], "timing": tt}
            if faults:
                spec["encoder"] = {**spec["encoder"], **faults}
        else:
            bl = dict(self.cfg["baseline"])
            kff = spec["controller"].get("feedforward_gain_V_s_per_rad")
            if kff is not None:  # both controllers share u_ff = K_ff ω_r (eq. 6)
                bl["feedforward_gain_V_s_per_rad"] = kff
            spec["baseline"] = {**bl, "timing": tt, **(faults or {})}
        proc = dict(spec.get("processor") or {})
        proc["tasks"] = [dict(x) for x in (self.cfg["tasks"] if tasks is None else tasks)]
        spec["processor"] = proc
        return spec

    def scaled_tasks(self, load: float) -> list[dict]:
        """The competing tasks with every execution time scaled to total utilisation ``load``."""
        f = load / self.cfg["task_utilisation"]
        return [{**tk, "execution_time_s": float(tk["execution_time_s"]) * f} for tk in self.cfg["tasks"]]

    def scenario(self, which: str, spec: dict):
        from ..builder import scenario_from_spec

        return scenario_from_spec(spec, which, dtype="float32" if self.dtype == "float32" else None)

    def loop(self, which: str, spec: dict):
        from ..builder import loop_from_spec

        return loop_from_spec(spec, which)

    def batch(self, which: str, w: float, specs: list[dict], seed_list: list[int]):
        """One batched Scenario: every spec (same structure) × every seed, spec-major."""
        import equinox as eqx
        import jax.numpy as jnp

        from ..scenario import stack

        scs = []
        for sp in specs:
            sc = self.scenario(which, sp)
            scs += [sc] * len(seed_list)
        big = stack(scs)
        seed_arr = jnp.asarray(np.tile(np.asarray(seed_list, dtype=np.int32), len(specs)))
        return eqx.tree_at(lambda s: s.actuator.timing.seed, big, seed_arr)

    def run_batch(self, which: str, w: float, specs: list[dict], seed_list: list[int], *, trace=False):
        """Simulate ``specs`` × ``seed_list`` at speed ``w``; the summary as numpy arrays."""
        import jax

        from ..loops import Window
        from ..result import SaveAt
        from ..simulation import simulate_batch

        n, settle = self.window(which, w)
        res = simulate_batch(self.batch(which, w, specs, seed_list), self.loop(which, specs[0]),
                             Window.of(n, settle), saveat=SaveAt(trace=trace))
        res = jax.device_get(res)
        return res, n, settle


def _fast_subset(values: list, k: int = FAST_POINTS) -> list:
    if len(values) <= k:
        return list(values)
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))
    return [values[i] for i in idx]


def _field(summary, name: str, n: int) -> np.ndarray:
    v = getattr(summary, name, None)
    return np.full(n, np.nan) if v is None else np.asarray(v, dtype=float).reshape(n)


def _point_stats(summary, sl: slice, n_updates: int) -> dict:
    """Batch statistics of one point (rows ``sl`` of a batched summary)."""
    dev = np.asarray(summary.deviation_rad, dtype=float)[sl]
    status = np.asarray(summary.status)[sl]
    ok = status == 0
    good = dev[ok]
    nb = len(dev)

    def stat(f, x):
        return float(f(x)) if len(x) else math.nan

    over = _field(summary, "overruns", len(np.asarray(summary.status)))[sl]
    skipped = _field(summary, "skipped_updates", len(np.asarray(summary.status)))[sl]
    mean_d = _field(summary, "mean_delay_s", len(np.asarray(summary.status)))[sl]
    max_d = _field(summary, "max_delay_s", len(np.asarray(summary.status)))[sl]
    return {
        "n_scenarios": nb, "n_failed": int(nb - ok.sum()),
        "deviation_mean_rad": stat(np.mean, good), "deviation_q99_rad": stat(lambda x: np.quantile(x, 0.99), good),
        "deviation_max_rad": stat(np.max, good),
        "mean_delay_s": float(np.nanmean(mean_d)) if np.isfinite(mean_d).any() else math.nan,
        "max_delay_s": float(np.nanmax(max_d)) if np.isfinite(max_d).any() else math.nan,
        "overrun_rate": float(np.nanmean(over) / n_updates) if np.isfinite(over).any() else math.nan,
        "skipped_rate": float(np.nanmean(skipped) / n_updates) if np.isfinite(skipped).any() else math.nan,
    }


def _scenario_rows(summary, base: dict, sl: slice, seed_list: list[int]) -> list[dict]:
    status = np.asarray(summary.status)
    nb = len(status)
    rows = []
    for j, i in enumerate(range(sl.start, sl.stop)):
        r = {**base, "seed": seed_list[j], "deviation_rad": float(np.asarray(summary.deviation_rad)[i]),
             "status": int(status[i])}
        for name in ("overruns", "skipped_updates", "late_outputs", "mean_delay_s", "max_delay_s"):
            r[name] = float(_field(summary, name, nb)[i])
        rows.append(r)
    return rows


def _parquet(out, name: str, frame) -> None:
    """``tables/NAME.parquet`` beside the csv and md that :meth:`Output.table` writes (in a
    paper section: under ``sections/NAME/tables/``, as the section's own files)."""
    from ..output import atomic_write_bytes

    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    atomic_write_bytes(out.root / "tables" / f"{name}.parquet", buf.getvalue())


def _table(out, name: str, frame, caption: str, **kw) -> None:
    out.table(name, frame, caption, **kw)
    _parquet(out, name, frame)


# --------------------------------------------------------------------------- the run
def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Run the five studies of the module docstring and write their tables and figures."""
    import jax

    if cfg["specs"][next(iter(cfg["specs"]))]["simulation"]["dtype"] == "float64" \
            and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not
    from .. import plots_timing as pt

    st = _Study(cfg, fast)
    t = cfg["timing"]
    speeds = _fast_subset(t["speeds_rad_s"], 2) if fast else list(t["speeds_rad_s"])
    batch = min(t["batch"], FAST_BATCH) if fast else t["batch"]
    seed_list = seeds(0, batch)
    spec_rad = t["spec_deviation_rad"]
    ctrls = list(t["controllers"])

    wins = []
    for c in ctrls:
        for w in speeds:
            n, settle = st.window(c, w)
            wins.append(f"{CONTROLLER_LABEL[c]} at {w:g} rad/s: {settle} + {n - settle} updates")
    out.text(
        "## Real-time timing (issue 20; lecture 6.2)\n\n"
        "Each update of the controller takes an execution time C_j = b + s·u_j (u_j uniform, drawn "
        "per update) and competes with the other tasks of the controller board under fixed "
        "priorities; the output is written when the update finishes (policy asap: a variable "
        "delay, lecture 6.2.3). Deviation: max |e_θ − mean e_θ| over the printing window, "
        f"{st.settle_s:g} s of settling then {st.print_s:g} s of printing"
        f"{' (shortened by --fast)' if fast else ''}; {batch} scenarios (seeds "
        f"{seed_list[0]}…{seed_list[-1]}, the same at every point) per point. Windows: "
        + "; ".join(wins) + ".\n\nModelled: execution-time distribution, preemption by "
        "higher-priority periodic tasks, overruns (skip/abort/queue), missed and spurious "
        "encoder pulses. Not modelled: caches, pipelines, DMA and bus contention, interrupt "
        "entry/exit beyond C_j, blocking on shared resources.")

    # 1. deviation against the spread
    spread_rows, scen_rows = [], []
    for c in ctrls:
        fr = _fast_subset(t["spread_fractions"]) if fast else list(t["spread_fractions"])
        for w in speeds:
            T = st.period_s(c, w)
            specs = [st.spec(c, w, timing={"execution_spread_s": f * T, "policy": "asap"}, tasks=[])
                     for f in fr]
            res, n, _ = st.run_batch(c, w, specs, seed_list)
            for i, f in enumerate(fr):
                sl = slice(i * batch, (i + 1) * batch)
                base = {"controller": c, "speed_rad_s": w, "update_period_s": T, "spread_fraction": f,
                        "spread_s": f * T,
                        "execution_time_s": _base_exec_s(cfg, c)}
                spread_rows.append({**base, **_point_stats(res.summary, sl, n)})
                scen_rows += [{"study": "spread", **r} for r in _scenario_rows(res.summary, base, sl, seed_list)]
    import pandas as pd

    spread = pd.DataFrame(spread_rows)
    _table(out, "spread_sweep", spread,
           "Item 1. Per controller, speed and execution-time spread s (uniform C = b + s·u, asap, no "
           "competing tasks): deviation over the batch (mean, 99 % quantile, max over the scenarios "
           "with status 0), the release→output delay (mean over the batch of each run's mean; the "
           "largest), overruns per release.")
    out.figure("deviation_vs_spread", pt.deviation_vs_spread_plot(spread, spec_rad, CONTROLLER_LABEL),
               "Deviation against the execution-time spread as a fraction of each loop's own update "
               "period (line: mean over the batch; band: up to the maximum; dashed: 99 % quantile); "
               "dash-dot: the spec.")

    # 2. priority and load, with the response-time analysis
    rta_rows, rta_sum, pl_rows = _priority_load(cfg, st, out, ctrls, speeds, seed_list, batch, fast, scen_rows)
    rta = pd.DataFrame(rta_rows)
    pl = pd.DataFrame(pl_rows)
    _table(out, "response_time_analysis", rta,
           "Item 2. Response-time analysis (edcjax.timing.response_time_analysis: R = C + Σ_hp ⌈R/T⌉·C, "
           "deadline = period) of every task and the ISR (worst case b + s, period the update period at the "
           "speed) at each competing load and ISR priority.")
    _table(out, "rta_summary", pd.DataFrame(rta_sum),
           "Item 2. Per point: the ISR's worst-case response time, feasibility of the whole set, the total "
           "utilisation, beside the largest release→output delay the simulation met (≤ WCRT).")
    _table(out, "priority_load", pl,
           "Item 2. Deviation against the competing tasks' load and the ISR's priority (lower number = more "
           "urgent), with the nominal execution time of [controller.timing]/[baseline.timing].")
    out.figure("deviation_vs_load", pt.deviation_vs_load_plot(pl, spec_rad, CONTROLLER_LABEL),
               "Deviation (mean over the batch; bars: up to the maximum) against the competing tasks' total "
               "utilisation, one line per ISR priority, per controller and speed.")

    # 3. overruns
    ov = pd.DataFrame(_overruns(cfg, st, ctrls, speeds, seed_list, batch, fast, scen_rows))
    _table(out, "overrun", ov,
           "Item 3. Overruns per release, skipped (incl. aborted and lost) updates per release and the "
           "deviation, per overrun policy, against the spread (no tasks) and against the competing load "
           "(the ISR below every task).")
    out.figure("overrun_rate", pt.overrun_plot(ov, CONTROLLER_LABEL),
               "Overrun rate (overruns per release; mean over the batch) against the spread and the competing "
               "load, per policy, at the highest speed; markers: the deviation does not fit the axis.")

    # 4. pulse faults
    faults, traces = _pulse_faults(cfg, st, ctrls, speeds, fast)
    _table(out, "pulse_faults", faults,
           "Item 4. A missed and a spurious pulse, without and with the plausibility window: Δe = e_θ,fault − "
           "e_θ,clean after the fault; peak max|Δe|; permanent offset (mean Δe over the last fifth of the "
           f"window); recovery time (|Δe − offset| < {RECOVERY_FRACTION:.0%} of the peak from then on).")
    out.figure("pulse_fault_traces", pt.fault_traces_plot(traces, CONTROLLER_LABEL, spec_rad),
               f"Position error around the fault at {t['trace_speed_rad_s']:g} rad/s (style of the paper's figs "
               "6–7): clean run, the fault without detection, with detection; dotted: the fault.")

    # 5. the mean-square stability boundary
    margin, boundary, checks = _jitter_margin(cfg, st, ctrls, fast)
    _table(out, "jitter_margin", margin,
           "Item 5. Jitter margin of the event-driven loop: the largest uniform spread s (C = b + s·u, asap, no "
           "tasks) for which the jump-linear model (edcjax.linear.jitter_margin_s) is mean-square stable, against "
           "speed, at each loop-gain multiplier K of H (1 = the design); inf: stable for every spread up to the "
           "pulse period (beyond it an update overruns, outside the model).")
    _table(out, "ms_gain_boundary", boundary,
           "Item 5. The MS stability boundary in the gain–jitter plane: the largest K with ρ(Σ p_i A_i ⊗ A_i) < 1 "
           "(gain_margin_ms), with ρ(Ā) < 1 (gain_margin_mean) and for the constant delay at the mean "
           "(DelayedLoop.max_stable_gain), against the spread (fraction of the pulse period).")
    _table(out, "jitter_margin_checks", checks,
           "Item 5. Monte Carlo check points of the nonlinear simulator at gains below and above the MS gain "
           "margin (the largest spread of the boundary table): n_failed = scenarios that diverged (status ≠ 0).")
    out.figure("jitter_margin", pt.jitter_margin_plot(margin, boundary, checks, CONTROLLER_LABEL),
               "Mean-square stability boundary of the event-driven loop (jump-linear analysis). Left: the largest "
               "MS-stable loop gain K against the spread, per speed (K = 1: the design), with the Monte Carlo "
               "check points (o: every run stable, x: some diverged). Right: the jitter margin against speed per "
               "K (top of the axis: stable up to the pulse period).")
    if "baseline" in ctrls:
        out.text("The jump-linear analysis (edcjax.linear) covers the event-driven loop; the time-driven "
                 "baseline's jitter is shown by the Monte Carlo sweeps above only.")

    scen = pd.DataFrame(scen_rows)
    _parquet(out, "scenarios", scen)
    out.value("n_scenarios", len(scen))
    _values(out, spread, pl, ov, faults, margin, boundary, speeds, ctrls)


def _base_exec_s(cfg: dict, which: str) -> float:
    b = cfg["timing_tables"][which].get("execution_time_s", 0.0)
    return math.nan if isinstance(b, str) else float(b)


def _isr_wcet_s(cfg: dict, which: str, spread_s: float | None = None) -> float:
    tt = cfg["timing_tables"][which]
    s = float(tt.get("execution_spread_s", 0.0)) if spread_s is None else spread_s
    return _base_exec_s(cfg, which) + s


def _priority_load(cfg, st, out, ctrls, speeds, seed_list, batch, fast, scen_rows):
    from ..timing import Task, response_time_analysis

    t = cfg["timing"]
    loads = _fast_subset(t["task_loads"]) if fast else list(t["task_loads"])
    rta_rows, rta_sum, pl_rows = [], [], []
    for c in ctrls:
        for w in speeds:
            T = st.period_s(c, w)
            for p in t["isr_priorities"]:
                specs = [st.spec(c, w, timing={"priority": p}, tasks=st.scaled_tasks(L)) for L in loads]
                res, n, _ = st.run_batch(c, w, specs, seed_list)
                for i, L in enumerate(loads):
                    sl = slice(i * batch, (i + 1) * batch)
                    stats = _point_stats(res.summary, sl, n)
                    base = {"controller": c, "speed_rad_s": w, "isr_priority": p, "task_load": L}
                    pl_rows.append({**base, **stats})
                    scen_rows += [{"study": "priority_load", **r}
                                  for r in _scenario_rows(res.summary, base, sl, seed_list)]
                    tasks = [Task(name=str(tk.get("name", f"task{j}")), period_s=float(tk["period_s"]),
                                  execution_time_s=float(tk["execution_time_s"]), priority=int(tk["priority"]),
                                  offset_s=float(tk.get("offset_s", 0.0)))
                             for j, tk in enumerate(st.scaled_tasks(L))]
                    frame, total_u = _rta(response_time_analysis, tasks, T, _isr_wcet_s(cfg, c), p)
                    for r in frame.to_dict("records"):
                        rta_rows.append({**base, **r})
                    isr = frame[frame["name"] == "ISR"] if "ISR" in set(frame["name"]) else frame.iloc[[-1]]
                    rta_sum.append({**base, "isr_wcrt_s": float(isr["wcrt_s"].iloc[0]),
                                    "isr_deadline_s": float(isr["deadline_s"].iloc[0]),
                                    "isr_feasible": bool(isr["feasible"].iloc[0]),
                                    "all_feasible": bool(frame["feasible"].all()),
                                    "total_utilisation": total_u,
                                    "simulated_max_delay_s": stats["max_delay_s"]})
    return rta_rows, rta_sum, pl_rows


def _rta(fn, tasks, isr_period_s, isr_wcet_s, isr_priority):
    """:func:`edcjax.timing.response_time_analysis` and its total utilisation."""
    res = fn(tasks, isr_period_s, isr_wcet_s, isr_priority)
    frame = res[0] if isinstance(res, tuple) else res
    total = (res[1] if isinstance(res, tuple) else frame.attrs.get("total_utilisation",
             float(frame["utilisation"].sum())))
    return frame, float(total)


def _overruns(cfg, st, ctrls, speeds, seed_list, batch, fast, scen_rows):
    t = cfg["timing"]
    rows = []
    w_list = speeds[-1:] if fast else speeds
    fr = _fast_subset(t["overrun_spread_fractions"]) if fast else list(t["overrun_spread_fractions"])
    loads = _fast_subset(t["overrun_task_loads"], 2) if fast else list(t["overrun_task_loads"])
    lowest = max([int(tk["priority"]) for tk in cfg["tasks"]], default=0) + 1
    for c in ctrls:
        for w in w_list:
            T = st.period_s(c, w)
            for pol in t["overrun_policies"]:
                specs = [st.spec(c, w, timing={"execution_spread_s": f * T, "overrun": pol}, tasks=[])
                         for f in fr]
                res, n, _ = st.run_batch(c, w, specs, seed_list)
                for i, f in enumerate(fr):
                    sl = slice(i * batch, (i + 1) * batch)
                    base = {"controller": c, "speed_rad_s": w, "policy": pol, "axis": "spread",
                            "spread_fraction": f, "spread_s": f * T, "task_load": 0.0}
                    rows.append({**base, **_point_stats(res.summary, sl, n)})
                    scen_rows += [{"study": "overrun", **r} for r in _scenario_rows(res.summary, base, sl, seed_list)]
                if cfg["tasks"]:
                    specs = [st.spec(c, w, timing={"overrun": pol, "priority": lowest}, tasks=st.scaled_tasks(L))
                             for L in loads]
                    res, n, _ = st.run_batch(c, w, specs, seed_list)
                    s_nom = float(cfg["timing_tables"][c].get("execution_spread_s", 0.0))
                    for i, L in enumerate(loads):
                        sl = slice(i * batch, (i + 1) * batch)
                        base = {"controller": c, "speed_rad_s": w, "policy": pol, "axis": "load",
                                "spread_fraction": s_nom / T, "spread_s": s_nom, "task_load": L}
                        rows.append({**base, **_point_stats(res.summary, sl, n)})
                        scen_rows += [{"study": "overrun", **r}
                                      for r in _scenario_rows(res.summary, base, sl, seed_list)]
    return rows


def _fault_pulse(st, which: str, w: float) -> int:
    """True pulse k at ``fault_after_s`` into the printing window (the loop's own encoder)."""
    ppr = st.ppr if which == "edc" else int(st.cfg["baseline"]["ppr"])
    return int(round((st.settle_s + st.cfg["timing"]["fault_after_s"]) * w * ppr / (2 * math.pi)))


FAULT_CASES = (("clean", None, False), ("missed", "missed", False), ("missed", "missed", True),
               ("spurious", "spurious", False), ("spurious", "spurious", True))


def _fault_keys(case: str | None, k: int, detect: bool, t: dict) -> dict:
    keys: dict = {}
    if case == "missed":
        keys["missed_pulses"] = [k]
    elif case == "spurious":
        keys["spurious_pulses"] = [k]
        keys["spurious_position_fraction"] = t["spurious_position_fraction"]
    if detect:
        keys["pulse_check_window"] = list(t["detection_window"])
    return keys


def fault_metrics(t_clean, e_clean, t_fault, e_fault, t_f: float, t_end: float) -> dict:
    """Peak, permanent offset and recovery of Δe = e_fault − e_clean after the fault at ``t_f``
    (``e_fault`` interpolated onto the clean run's instants; module docstring, item 4)."""
    t_clean, e_clean = np.asarray(t_clean, float), np.asarray(e_clean, float)
    de = np.interp(t_clean, np.asarray(t_fault, float), np.asarray(e_fault, float)) - e_clean
    after = t_clean >= t_f
    tt, dd = t_clean[after], de[after]
    if not len(dd):
        return {"peak_error_rad": math.nan, "permanent_offset_rad": math.nan, "recovery_s": math.nan}
    peak = float(np.max(np.abs(dd)))
    tail = tt >= t_f + 0.8 * (t_end - t_f)
    offset = float(np.mean(dd[tail])) if tail.any() else float(dd[-1])
    band = max(RECOVERY_FRACTION * peak, 1e-9)
    outside = np.nonzero(np.abs(dd - offset) > band)[0]
    rec = 0.0 if not len(outside) else float(tt[min(outside[-1] + 1, len(tt) - 1)] - t_f)
    return {"peak_error_rad": peak, "permanent_offset_rad": offset, "recovery_s": rec,
            "recovered": bool(abs(offset) < PERMANENT_OFFSET_RAD)}


def _pulse_faults(cfg, st, ctrls, speeds, fast):
    import pandas as pd

    t = cfg["timing"]
    rows, traces = [], {}
    ws = [t["trace_speed_rad_s"]] + ([] if fast else [w for w in speeds if w != t["trace_speed_rad_s"]])
    for c in ctrls:
        for w in ws:
            k = _fault_pulse(st, c, w)
            runs = {}
            for name, case, detect in FAULT_CASES:
                # No execution-time jitter here: the fault's own effect, deterministic.
                spec = st.spec(c, w, timing={"execution_spread_s": 0.0}, tasks=[],
                               faults=_fault_keys(case, k, detect, t))
                res, n, settle = st.run_batch(c, w, [spec], [0], trace=True)
                tr = res.trace
                runs[(name, detect)] = (np.asarray(tr.t_s)[0], np.asarray(tr.position_error_rad)[0], res.summary)
            t_c, e_c, _ = runs[("clean", False)]
            t_f = st.settle_s + t["fault_after_s"]
            t_end = float(t_c[-1])
            for (name, detect), (tf, ef, s) in runs.items():
                if name == "clean":
                    continue
                m = fault_metrics(t_c, e_c, tf, ef, t_f, t_end)
                nb = len(np.asarray(s.status))
                rows.append({"controller": c, "speed_rad_s": w, "fault": name, "pulse": k,
                             "detection": detect, **m,
                             "deviation_rad": float(np.asarray(s.deviation_rad)[0]),
                             "clean_deviation_rad": float(np.asarray(runs[("clean", False)][2].deviation_rad)[0]),
                             "status": int(np.asarray(s.status)[0]),
                             **{f: float(_field(s, f, nb)[0]) for f in
                                ("missed_pulses", "spurious_pulses", "rejected_pulses", "corrected_pulses")}})
            if w == t["trace_speed_rad_s"]:
                traces[c] = {"runs": {kk: (v[0], v[1]) for kk, v in runs.items()}, "t_fault_s": t_f,
                             "settle_s": st.settle_s, "speed_rad_s": w, "pulse": k}
    return pd.DataFrame(rows), traces


def ms_gain_margin(motor, controller, speed_rad_s: float, delays, *, ppr: int = 1, gain_max: float = 100.0,
                   rtol: float = 1e-6) -> tuple[float, float]:
    """The largest loop-gain multiplier K (of H, as the root loci of figs 2–3) for which the
    jump-linear loop with i.i.d. delays ``delays`` (an :class:`edcjax.linear.DelayDistribution`)
    is mean-square stable for every gain in (0, K), and the same for the first moment:
    (K_ms, K_mean).

    :class:`edcjax.linear.DelayedLoop`'s matrix is affine in K (``M(τ, K) = M0(τ) + K·dM(τ)``,
    only the rows fed by Δu scale), so each atom's matrix is assembled twice and
    ρ(Σ p_i A_i(K) ⊗ A_i(K)) (Costa, Fragoso & Marques 2005, ch. 3; the operator of
    :meth:`edcjax.linear.JumpLinearLoop.second_moment_operator`) is bisected in K.
    inf if stable up to ``gain_max``, NaN if unstable at small K.
    """
    import scipy.optimize

    from ..linear import DelayedLoop

    loop = DelayedLoop(motor, controller, speed_rad_s, ppr=ppr)
    p = np.asarray(delays.probabilities, dtype=float)
    M0 = np.stack([loop.matrix(float(tau), 0.0) for tau in delays.delays_s])
    dM = np.stack([loop.matrix(float(tau), 1.0) for tau in delays.delays_s]) - M0

    def rho_ms(k):
        A = M0 + k * dM
        op = sum(pi * np.kron(a, a) for pi, a in zip(p, A, strict=True))
        return float(np.max(np.abs(np.linalg.eigvals(op)))) - 1.0

    def rho_mean(k):
        return float(np.max(np.abs(np.linalg.eigvals(np.tensordot(p, M0 + k * dM, axes=1))))) - 1.0

    out = []
    for f in (rho_ms, rho_mean):
        # K → 0: the plant's integrator pole at 1; start the geometric scan just above it.
        grid = np.geomspace(1e-3, gain_max, 60)
        if f(grid[0]) >= 0:
            out.append(math.nan)
            continue
        k_out = math.inf
        for lo, hi in zip(grid[:-1], grid[1:], strict=True):
            if f(hi) >= 0:
                k_out = float(scipy.optimize.brentq(f, lo, hi, rtol=rtol))
                break
        out.append(k_out)
    return out[0], out[1]


def _jitter_margin(cfg, st, ctrls, fast):
    """Item 5: the mean-square stability boundary of the event-driven loop (jump-linear
    model, edcjax.linear): the jitter margin against speed at each loop gain of
    ``margin_gains``, the MS gain margin against the spread, and Monte Carlo check points of
    the nonlinear simulator on both sides of that boundary."""
    import pandas as pd

    from ..controllers import hc1, hc2
    from ..linear import DelayDistribution, DelayedLoop, jitter_margin_s
    from ..motor import MotorParams

    t = cfg["timing"]
    margin_rows, boundary_rows, checks = [], [], []
    if "edc" not in ctrls:
        return pd.DataFrame(margin_rows), pd.DataFrame(boundary_rows), pd.DataFrame(checks)
    spec0 = cfg["spec"]
    m = spec0["motor"]
    motor = MotorParams(**{k: float(m[k]) for k in ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm",
                                                    "damping_Nms_per_rad") if k in m})
    c = spec0["controller"]
    conv = {k: c[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign") if k in c}
    controller = (hc2 if c.get("type", "Hc2") == "Hc2" else hc1)(float(c.get("kp", 1.0)), float(c.get("kd", 12.0)),
                                                                 **conv)
    grid = margin_grid(t["speeds_rad_s"], 2 if fast else t["margin_speeds"])
    n_grid = min(t["analysis_grid"], 8) if fast else t["analysis_grid"]
    n_scan = 8 if fast else 32
    b = _base_exec_s(cfg, "edc")
    fr = _fast_subset(t["margin_spread_fractions"]) if fast else list(t["margin_spread_fractions"])
    for w in grid:
        T = st.period_s("edc", w)
        for K in t["margin_gains"]:
            s, note = jitter_margin_s(motor, controller, w, base_s=b, gain=K, ppr=st.ppr, n_grid=n_grid,
                                      n_scan=n_scan)
            margin_rows.append({"controller": "edc", "speed_rad_s": w, "gain": K, "update_period_s": T,
                                "base_s": b, "jitter_margin_s": s, "jitter_margin_fraction": s / T, "note": note})
        for f in fr:
            spread = f * (T - b)  # the admissible range: every delay b + s·u below T
            d = DelayDistribution.uniform(b, b + spread, n_grid) if spread > 0 else DelayDistribution.constant(b)
            k_ms, k_mean = ms_gain_margin(motor, controller, w, d, ppr=st.ppr)
            k_const = DelayedLoop(motor, controller, w, ppr=st.ppr).max_stable_gain(b + 0.5 * spread)
            boundary_rows.append({"controller": "edc", "speed_rad_s": w, "update_period_s": T, "base_s": b,
                                  "spread_s": spread, "spread_fraction": spread / T, "gain_margin_ms": k_ms,
                                  "gain_margin_mean": k_mean, "gain_margin_constant_mean_delay": k_const})
    margin, boundary = pd.DataFrame(margin_rows), pd.DataFrame(boundary_rows)

    # Monte Carlo check points: at the ends of the speed grid and the largest spread, the
    # nonlinear loop with H scaled by K = multiple × K_ms (kp and kd scaled: H_c1/H_c2 are
    # linear in them), policy asap, no tasks.
    mc_batch = min(t["mc_check_batch"], FAST_MC_BATCH) if fast else t["mc_check_batch"]
    mc_seeds = seeds(10_000, mc_batch)  # not the sweeps' seeds
    for w in _fast_subset(grid, 2 if fast else 3):
        row = boundary[(boundary["speed_rad_s"] == w)].iloc[-1]
        k_ms = float(row["gain_margin_ms"])
        if not math.isfinite(k_ms):
            continue
        specs = []
        for mult in t["mc_check_gain_multiples"]:
            sp = st.spec("edc", w, timing={"execution_spread_s": float(row["spread_s"]), "policy": "asap"}, tasks=[])
            sp["controller"] = {**sp["controller"], "kp": float(c.get("kp", 1.0)) * mult * k_ms,
                                "kd": float(c.get("kd", 12.0)) * mult * k_ms}
            specs.append(sp)
        res, n, _ = st.run_batch("edc", w, specs, mc_seeds)
        for i, mult in enumerate(t["mc_check_gain_multiples"]):
            sl = slice(i * mc_batch, (i + 1) * mc_batch)
            stats = _point_stats(res.summary, sl, n)
            checks.append({"controller": "edc", "speed_rad_s": w, "spread_s": float(row["spread_s"]),
                           "spread_fraction": float(row["spread_fraction"]), "gain_multiple_of_margin": mult,
                           "gain": mult * k_ms, "predicted_ms_stable": bool(mult < 1.0), **stats,
                           "all_stable": bool(stats["n_failed"] == 0)})
    return margin, boundary, pd.DataFrame(checks)


def _values(out, spread, pl, ov, faults, margin, boundary, speeds, ctrls) -> None:
    for c in ctrls:
        for w in speeds:
            sub = spread[(spread["controller"] == c) & (spread["speed_rad_s"] == w)]
            if len(sub):
                last = sub.iloc[-1]
                out.value(f"{c}.deviation_max_rad_at_{w:g}_spread_{last['spread_fraction']:g}",
                          float(last["deviation_max_rad"]))
                out.value(f"{c}.deviation_mean_rad_at_{w:g}_spread_0", float(sub.iloc[0]["deviation_mean_rad"]))
        if len(ov):
            sub = ov[(ov["controller"] == c) & (ov["axis"] == "spread")]
            for pol, g in sub.groupby("policy"):
                out.value(f"{c}.overrun_rate_{pol}_at_spread_{g.iloc[-1]['spread_fraction']:g}",
                          float(g.iloc[-1]["overrun_rate"]))
        if len(faults):
            for _, r in faults[faults["controller"] == c].iterrows():
                tag = f"{c}.{r['fault']}_{'detected' if r['detection'] else 'undetected'}_at_{r['speed_rad_s']:g}"
                out.value(f"{tag}.permanent_offset_rad", float(r["permanent_offset_rad"]))
                out.value(f"{tag}.peak_error_rad", float(r["peak_error_rad"]))
        if len(margin) and c == "edc":
            for _, r in margin.iterrows():
                out.value(f"edc.jitter_margin_s_at_{r['speed_rad_s']:g}_gain_{r['gain']:g}",
                          float(r["jitter_margin_s"]))
            for w, g in boundary.groupby("speed_rad_s"):
                out.value(f"edc.ms_gain_margin_at_{w:g}_spread_{g.iloc[-1]['spread_fraction']:.3g}",
                          float(g.iloc[-1]["gain_margin_ms"]))
