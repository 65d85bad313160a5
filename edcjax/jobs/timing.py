"""``kind = "timing"``: the real-time timing of both controllers (issue 20; lecture 6.2,
in the manner of TrueTime and JitterTime).

The event-driven controller (H_c2, eq. 9, 1 PPR) runs in the encoder's interrupt; the
observer-based baseline (paper §4: 12 PPR, 250 Hz) in a periodic one. On the controller
board each update takes an execution time C_j that varies from update to update, and
competes with other periodic tasks under fixed priorities (the semantics are those of
``edcjax.timing``, docs/timing.md §1–§6: C_j = b + s·u_j with u_j ~ U[0, 1) drawn per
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
   plausibility window ``detection_window`` (docs/timing.md §6). Against the clean run of
   the same scenario: Δe = e_θ,fault − e_θ,clean; peak max|Δe| after the fault; permanent
   offset the mean Δe over the last fifth of the window (at 1 PPR an uncounted pulse is
   a one-revolution slip, 2π rad; at 12 PPR π/6); recovery the time after the fault until
   |Δe − offset| stays below ``RECOVERY_FRACTION`` of the peak, given only when there is no
   permanent offset (``recovered``) and the peak is at least ``RECOVERY_MIN_PEAK_RAD``
   (else NaN and ``note``). ``fault_time_s`` is from the start of printing, as in the figure.
5. **Mean-square stability boundary** of the event-driven loop (tables ``jitter_margin``,
   ``ms_gain_boundary``, ``jitter_margin_checks``, figure ``jitter_margin``), from the
   jump-linear model of :mod:`edcjax.linear` (i.i.d. delays τ_k = C_k < T_pulse): the jitter
   margin (the largest uniform spread s that is mean-square stable,
   :func:`edcjax.linear.jitter_margin_s`) against speed at the loop-gain multipliers K of
   ``margin_gains`` (K = 1: the design; at K = 1 H_c2 is MS stable for every spread up to the
   pulse period, so the margin is only finite at larger K), and the largest MS-stable K
   against the spread (:func:`edcjax.linear.ms_gain_margin`), with Monte Carlo check points of the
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

**Windows.** The event-driven loop runs the same pulses at every speed (the same angle, so
the same sheets): ``simulation.settle_s`` then ``simulation.print_s`` converted at the
reference speed's pulse rate; the baseline runs those seconds (samples at 1/T_s). Every table
row records its window (``settle_updates``, ``window_updates``). ``--fast`` shortens the
window (``FAST_SETTLE_S``, ``FAST_PRINT_S``; the fault ``FAST_FAULT_AFTER_S`` into it), takes
the ends and middle of every grid and ``FAST_BATCH`` seeds per point.

**One compilation per structure.** Every simulation is recorded first and run by
:class:`_Plan` as one batch per scenario structure (loop, window, static options: the overrun
policy, the fault pulses), whatever speeds and grid points it holds: the timing path of the
loops takes seconds to compile, the batch milliseconds to run. "No competing tasks" and an
ISR priority are expressed as tasks whose work is zero (:class:`_Study`), which is the
semantics exactly and keeps one release table; "no detection" as the window
:data:`ACCEPT_ALL_WINDOW`, ditto. The report says how many programs ran and how long.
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
FAST_PRINT_S = 1.5
FAST_FAULT_AFTER_S = 0.25  # the fault early in the short window: 1.25 s to settle after it
FAST_BATCH = 8
FAST_POINTS = 3  # points of each grid under --fast (its ends and middle)
FAST_MC_BATCH = 16

RECOVERY_FRACTION = 0.05
"""The fault has been recovered from when |Δe − permanent offset| stays below this
fraction of the peak |Δe| (a 5 % band, as a settling time is usually defined)."""

RECOVERY_MIN_PEAK_RAD = 1e-2
"""A recovery time is only given for a peak |Δe| of at least 10 mrad (4 % of the 0.25 rad
spec): below it the fault is immaterial and a 5 %-of-peak band (≤ 0.5 mrad) measures the
rounding of the trace, not a recovery (``recovery_s`` NaN, ``note`` says so)."""

RECOVERY_FLOOR_RAD = 1e-3
"""…but never a band below 1 mrad (0.4 % of the spec): a fault the detection all but removes
(a peak of a few mrad) has recovered once Δe is that small, not when its rounding settles."""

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
        description="spreads s of the MS gain boundary, as s / pulse period T (b + s < T at every speed)")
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
    if "edc" in t.controllers:  # the jump-linear model needs every delay b + s·u below T
        T_min = pulse_period_s(max(speeds), ppr)
        b_edc = float(timing["edc"].get("execution_time_s", 0.0))
        for v in t.margin_spread_fractions:
            if not b_edc + v * T_min < T_min:
                raise ConfigError("timing.margin_spread_fractions",
                                  f"entry {v:g}: b + s = {1e3 * (b_edc + v * T_min):.4g} ms reaches the pulse "
                                  f"period {1e3 * T_min:.4g} ms at {max(speeds):g} rad/s (s / T must be < 1 − b/T)")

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
    """The scenarios of the study: specs per controller and speed, built by the builder.

    **Windows.** The event-driven loop runs the same number of pulses at every speed (the
    same angle, so the same sheets pass): ``settle_s`` then ``print_s`` converted at the
    reference speed's pulse rate; the baseline runs ``settle_s`` then ``print_s`` seconds.
    One window per controller makes every scenario of one structure one batch, one
    compilation (:class:`_Plan`).

    **Competing tasks.** Every scenario carries the whole ``[[processor.tasks]]`` set with the
    ISR below all of them; a task that does not preempt the ISR at the priority studied (or a
    scenario without competing load) has execution time 0. A task with no work delays
    nothing, so this is the semantics of the priority studied exactly (docs/timing.md §2),
    while the release table, a static part of the scenario, stays one.
    """

    def __init__(self, cfg: dict, fast: bool):
        self.cfg, self.fast = cfg, fast
        self.t = cfg["timing"]
        self.print_s = min(cfg["print_s"], FAST_PRINT_S) if fast else cfg["print_s"]
        self.settle_s = min(cfg["settle_s"], FAST_SETTLE_S) if fast else cfg["settle_s"]
        self.ppr = cfg["ppr"]
        self.ref_speed = cfg["spec"]["reference"]["speed_rad_s"]
        bl = cfg.get("baseline") or {}
        self.T_s = bl.get("sample_period_s", 4e-3)
        self.bl_ppr = int(bl.get("ppr", 12))
        self.dtype = next(iter(cfg["specs"].values()))["simulation"]["dtype"]
        self.lowest = max([int(tk["priority"]) for tk in cfg["tasks"]], default=0) + 1
        self.fault_after_s = (min(self.t["fault_after_s"], FAST_FAULT_AFTER_S) if fast
                              else self.t["fault_after_s"])

    def period_s(self, which: str, w: float) -> float:
        return update_period_s(which, w, self.ppr, self.T_s)

    def window(self, which: str, w: float | None = None) -> tuple[int, int]:
        """(n, settle) updates; the same at every speed (class docstring)."""
        if which == "edc":
            return window_sizes(self.ref_speed, print_s=self.print_s, settle_s=self.settle_s, ppr=self.ppr)
        return window_sizes(1.0, print_s=self.print_s, settle_s=self.settle_s, ppr=1, sample_period_s=self.T_s)

    def tasks_at(self, load: float, isr_priority: int | None) -> list[dict]:
        """The task set at total utilisation ``load``; the tasks that do not preempt an ISR
        at ``isr_priority`` (None: none does) with execution time 0 (class docstring)."""
        f = load / self.cfg["task_utilisation"] if self.cfg["tasks"] else 0.0
        return [{**tk, "execution_time_s": float(tk["execution_time_s"]) * f
                 if isr_priority is not None and int(tk["priority"]) < isr_priority else 0.0}
                for tk in self.cfg["tasks"]]

    def spec(self, which: str, w: float, *, timing: dict | None = None, load: float = 0.0,
             isr_priority: int | None = None, faults: dict | None = None) -> dict:
        """The spec at speed ``w``: the ISR's timing table updated by ``timing``, the competing
        tasks at ``load`` preempting an ISR at ``isr_priority`` and the encoder fault keys."""
        spec = copy.deepcopy(self.cfg["specs"][w])
        tt = {**self.cfg["timing_tables"][which], **(timing or {}), "priority": self.lowest}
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
        spec["processor"] = {**(spec.get("processor") or {}), "tasks": self.tasks_at(load, isr_priority)}
        return spec

    def scenario(self, which: str, spec: dict):
        from ..builder import scenario_from_spec

        return scenario_from_spec(spec, which, dtype="float32" if self.dtype == "float32" else None)

    def loop(self, which: str, spec: dict):
        from ..builder import loop_from_spec

        return loop_from_spec(spec, which)


TRACE_ALL_UPDATES = 2_000_000
"""Up to this many updates in the whole study (≈ 0.2 GB of trace) every batch keeps its trace."""

SUMMARY_FIELDS = ("deviation_rad", "status", "overruns", "skipped_updates", "late_outputs", "mean_delay_s",
                  "max_delay_s", "missed_pulses", "spurious_pulses", "rejected_pulses", "corrected_pulses")


class _Plan:
    """Every simulation of the study, run as few batches as there are scenario structures.

    :meth:`add` records specs × seeds and returns a handle; :meth:`execute` builds every
    scenario (the builder), groups those of one structure (pytree structure, window, loop,
    trace) into one stacked batch with the seeds as the leaf ``actuator.timing.seed``, and
    runs each with :func:`edcjax.simulate_batch`: one compilation per group, however many
    speeds and grid points it holds. :meth:`result` gives a handle's summary columns (numpy,
    spec-major then seed) and its trace (t_s, position_error_rad) if asked for.
    """

    def __init__(self, st: _Study):
        self.st, self.items, self.results = st, [], {}

    def add(self, which: str, w: float, specs: list[dict], seed_list: list[int], *, trace: bool = False) -> int:
        self.items.append({"which": which, "w": w, "specs": specs, "seeds": list(seed_list), "trace": trace})
        return len(self.items) - 1

    def execute(self, progress=None) -> int:
        import equinox as eqx
        import jax
        import jax.numpy as jnp

        from ..loops import Window
        from ..result import SaveAt
        from ..scenario import stack
        from ..simulation import simulate_batch

        # A small study keeps every trace: the clean runs of item 4 then share the sweeps'
        # program (keeping a trace is a static choice: a second compilation otherwise).
        total = sum(len(it["specs"]) * len(it["seeds"]) * self.st.window(it["which"])[0] for it in self.items)
        trace_all = total <= TRACE_ALL_UPDATES
        groups: dict = {}
        for i, it in enumerate(self.items):
            it["trace"] = it["trace"] or trace_all
            scs = [self.st.scenario(it["which"], sp) for sp in it["specs"]]
            loop = self.st.loop(it["which"], it["specs"][0])
            k = (it["which"], self.st.window(it["which"]), jax.tree.structure(scs[0]), repr(loop), it["trace"])
            groups.setdefault(k, {"loop": loop, "members": []})["members"].append((i, scs))
        from ..progress import track

        for n_done, ((_which, (n, settle), _, _, trace), g) in enumerate(
                track(list(groups.items()), "timing: batches (one compiled program each)", unit="batch")):
            if progress is not None:
                progress(n_done, len(groups))
            scs, seed_all = [], []
            for i, members in g["members"]:
                for sc in members:
                    scs += [sc] * len(self.items[i]["seeds"])
                    seed_all += self.items[i]["seeds"]
            big = eqx.tree_at(lambda s: s.actuator.timing.seed, stack(scs),
                              jnp.asarray(np.asarray(seed_all, dtype=np.int32)))
            res = jax.device_get(simulate_batch(big, g["loop"], Window.of(n, settle), saveat=SaveAt(trace=trace)))
            cols = {f: np.asarray(getattr(res.summary, f), dtype=float).reshape(len(scs))
                    for f in SUMMARY_FIELDS if getattr(res.summary, f, None) is not None}
            tr = None if res.trace is None else {"t_s": np.asarray(res.trace.t_s),
                                                 "position_error_rad": np.asarray(res.trace.position_error_rad)}
            start = 0
            for i, members in g["members"]:
                m = len(members) * len(self.items[i]["seeds"])
                sl = slice(start, start + m)
                self.results[i] = {"summary": {f: v[sl] for f, v in cols.items()},
                                   "trace": None if tr is None else {f: v[sl] for f, v in tr.items()},
                                   "n": n, "settle": settle}
                start += m
        return len(groups)

    def result(self, handle: int) -> dict:
        return self.results[handle]


def _fast_subset(values: list, k: int = FAST_POINTS) -> list:
    if len(values) <= k:
        return list(values)
    idx = np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))
    return [values[i] for i in idx]


def _point_stats(summary: dict, sl: slice, n_updates: int) -> dict:
    """Batch statistics of one point (rows ``sl`` of a result's summary columns)."""
    dev = summary["deviation_rad"][sl]
    ok = summary["status"][sl] == 0
    good = dev[ok]

    def col(name):
        v = summary.get(name)
        return np.full(len(dev), np.nan) if v is None else v[sl]

    def stat(f, x):
        return float(f(x)) if len(x) else math.nan

    def mean(x):
        return float(np.nanmean(x)) if np.isfinite(x).any() else math.nan

    max_d = col("max_delay_s")
    return {
        "n_scenarios": len(dev), "n_failed": int(len(dev) - ok.sum()),
        "deviation_mean_rad": stat(np.mean, good), "deviation_q99_rad": stat(lambda x: np.quantile(x, 0.99), good),
        "deviation_max_rad": stat(np.max, good),
        "mean_delay_s": mean(col("mean_delay_s")),
        "max_delay_s": float(np.nanmax(max_d)) if np.isfinite(max_d).any() else math.nan,
        "overrun_rate": mean(col("overruns")) / n_updates, "skipped_rate": mean(col("skipped_updates")) / n_updates,
        "late_output_rate": mean(col("late_outputs")) / n_updates,
    }


def _scenario_rows(summary: dict, base: dict, sl: slice, seed_list: list[int]) -> list[dict]:
    rows = []
    for j, i in enumerate(range(sl.start, sl.stop)):
        rows.append({**base, "seed": seed_list[j],
                     **{f: (int(v[i]) if f == "status" else float(v[i])) for f, v in summary.items()}})
    return rows


def _parquet(out, name: str, frame) -> None:
    """``tables/NAME.parquet`` beside the csv and md that :meth:`Output.table` writes (in a
    paper section: under ``sections/NAME/tables/``, as the section's own files)."""
    from ..output import atomic_write_bytes

    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    atomic_write_bytes(out.root / "tables" / f"{name}.parquet", buf.getvalue())


def _table(out, name: str, frame, caption: str, *, ms: bool = False, **kw) -> None:
    """The table's csv/md/parquet in SI units; with ``ms`` the report shows it with every
    ``*_s`` column in milliseconds (``*_ms``) instead (the files keep seconds)."""
    if not ms or not len(frame):
        out.table(name, frame, caption, **kw)
        _parquet(out, name, frame)
        return
    out.table(name, frame, caption + " Shown here with times in ms (`*_ms`); the files keep seconds.",
              display=_in_ms(frame), floatfmt=".4g", **kw)
    _parquet(out, name, frame)


def _in_ms(frame):
    """A copy of ``frame`` with every ``*_s`` column as ``*_ms`` (×1e3), for the report."""
    f = frame.copy()
    for col in list(f.columns):
        if col.endswith("_s") and not col.endswith(("rad_s", "per_s")) and np.issubdtype(f[col].dtype, np.number):
            f[col] = f[col] * 1e3
            f = f.rename(columns={col: col[:-2] + "_ms"})
    return f


def _task_set(cfg, st, ctrls, speeds):
    """The task set of the report: the competing tasks at their configured (nominal) execution
    times, and each controller's ISR with its nominal b, s and update period."""
    import pandas as pd

    rows = [{"name": str(tk["name"]), "period_s": float(tk["period_s"]),
             "execution_time_s": float(tk["execution_time_s"]), "spread_s": 0.0, "priority": int(tk["priority"]),
             "utilisation": float(tk["execution_time_s"]) / float(tk["period_s"])} for tk in cfg["tasks"]]
    for c in ctrls:
        b, sp = _base_exec_s(cfg, c), _spread_s(cfg, c)
        for w in (speeds if c == "edc" else speeds[:1]):
            T = st.period_s(c, w)
            rows.append({"name": f"{c} ISR" + (f" at {w:g} rad/s" if c == "edc" else ""), "period_s": T,
                         "execution_time_s": b, "spread_s": sp,
                         "priority": int(cfg["timing_tables"][c].get("priority", st.lowest)),
                         "utilisation": (b + 0.5 * sp) / T})
    return pd.DataFrame(rows)


def _base_exec_s(cfg: dict, which: str) -> float:
    return float(cfg["timing_tables"][which].get("execution_time_s", 0.0))


def _spread_s(cfg: dict, which: str) -> float:
    return float(cfg["timing_tables"][which].get("execution_spread_s", 0.0))


# --------------------------------------------------------------------------- the run
def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Run the five studies of the module docstring and write their tables and figures."""
    import time

    import jax
    import pandas as pd

    if cfg["specs"][next(iter(cfg["specs"]))]["simulation"]["dtype"] == "float64" \
            and not jax.config.read("jax_enable_x64"):
        jax.config.update("jax_enable_x64", True)  # the CLI does this; direct callers may not
    from .. import plots_timing as pt

    t0 = time.perf_counter()
    st = _Study(cfg, fast)
    plan = _Plan(st)
    t = cfg["timing"]
    speeds = _fast_subset(t["speeds_rad_s"], 2) if fast else list(t["speeds_rad_s"])
    batch = min(t["batch"], FAST_BATCH) if fast else t["batch"]
    seed_list = seeds(0, batch)
    spec_rad = t["spec_deviation_rad"]
    ctrls = list(t["controllers"])

    # Record every simulation first (one batch per structure), then run them all.
    todo = {"spread": _add_spread(cfg, st, plan, ctrls, speeds, seed_list, fast),
            "load": _add_priority_load(cfg, st, plan, ctrls, speeds, seed_list, fast),
            "overrun": _add_overruns(cfg, st, plan, ctrls, speeds, seed_list, fast),
            "faults": _add_pulse_faults(cfg, st, plan, ctrls, speeds, fast)}
    t_analysis = time.perf_counter()
    margin, boundary, mc_add = _jitter_analysis(cfg, st, ctrls, fast)
    todo["mc"] = mc_add(plan)
    t_analysis = time.perf_counter() - t_analysis
    t_sim = time.perf_counter()
    n_groups = plan.execute()
    t_sim = time.perf_counter() - t_sim

    scen_rows: list[dict] = []
    spread = pd.DataFrame(_collect(plan, todo["spread"], scen_rows, "spread"))
    pl = pd.DataFrame(_collect(plan, todo["load"], scen_rows, "priority_load"))
    ov = pd.DataFrame(_collect(plan, todo["overrun"], scen_rows, "overrun"))
    checks = pd.DataFrame(_collect(plan, todo["mc"], scen_rows, "mc_check"))
    if len(checks):
        checks["second_moment_growth"] = _growth(plan, todo["mc"])
        checks["all_stable"] = checks["n_failed"] == 0
        checks["agrees_with_analysis"] = checks["all_stable"] == checks["predicted_ms_stable"]
    faults, traces = _fault_results(cfg, st, plan, todo["faults"])
    rta, rta_sum = _rta_tables(cfg, st, pl, ctrls, speeds, fast)
    _mark_feasibility(cfg, st, pl, priority_col="isr_priority")
    _mark_feasibility(cfg, st, ov)

    wins = []
    for c in ctrls:
        n, settle = st.window(c)
        wins.append(f"{CONTROLLER_LABEL[c]}: {settle} + {n - settle} " + ("pulses" if c == "edc" else "samples"))
    out.text(
        "## Real-time timing (issue 20; lecture 6.2)\n\n"
        "Each update of the controller takes an execution time C_j = b + s·u_j (u_j uniform, drawn "
        "per update) and competes with the other tasks of the controller board under fixed "
        "priorities; the output is written when the update finishes (policy asap: a variable "
        "delay, lecture 6.2.3). Deviation: max |e_θ − mean e_θ| over the printing window; "
        f"{batch} scenarios (seeds {seed_list[0]}…{seed_list[-1]}, the same at every point) per point. "
        f"Windows{' (shortened by --fast)' if fast else ''}: " + "; ".join(wins)
        + f" (the event-driven loop runs the same pulses, the same angle, at every speed: {st.settle_s:g} s of "
        f"settling then {st.print_s:g} s of printing at {st.ref_speed:g} rad/s; the baseline those seconds). "
        f"{len(plan.items)} batches of scenarios ran as {n_groups} compiled programs in {t_sim:.1f} s; the "
        f"jump-linear analysis took {t_analysis:.1f} s.\n\n"
        "Modelled: the execution-time distribution, preemption by higher-priority periodic tasks "
        "(fixed priorities, lower number = more urgent), overruns (skip/abort/queue), missed and "
        "spurious encoder pulses with an optional plausibility window. Not modelled: caches, pipelines, "
        "DMA and bus contention, interrupt entry/exit beyond C_j, blocking on shared resources.\n\n"
        "Nominal update timing (the sweeps vary s, the load and the priority): "
        + "; ".join(f"{CONTROLLER_LABEL[c]}: b = {1e3 * _base_exec_s(cfg, c):.4g} ms, s = "
                    f"{1e3 * _spread_s(cfg, c):.4g} ms (C = b + s·u, u ~ U[0, 1))" for c in ctrls) + ".")
    _table(out, "task_set", _task_set(cfg, st, ctrls, speeds),
           "Task set: the competing tasks of [[processor.tasks]] at their configured execution times (the "
           "load sweeps scale every C so that the tasks' total utilisation is each load; priority: smaller "
           "number = more urgent, a task with a smaller number than the ISR preempts it) and each "
           "controller's ISR at its nominal timing (its utilisation with the mean C = b + s/2; the "
           "event-driven ISR's period is the pulse period 2π/ω).", ms=True)

    _table(out, "spread_sweep", spread,
           "Execution-time jitter. Per controller, speed and execution-time spread s (uniform C = b + s·u, asap, no "
           "competing tasks): deviation over the batch (mean, 99 % quantile, max over the scenarios "
           "with status 0), the release→output delay (mean over the batch of each run's mean; the "
           "largest), overruns per release.")
    out.figure("deviation_vs_spread", pt.deviation_vs_spread_plot(spread, spec_rad, CONTROLLER_LABEL),
               "Deviation against the execution-time spread as a fraction of each loop's own update "
               "period (line: mean over the batch; band: up to the maximum; dashed: 99 % quantile); "
               "dash-dot: the spec.")
    _table(out, "response_time_analysis", rta,
           "Interrupt latency: response-time analysis (edcjax.timing.response_time_analysis: R = C + Σ_hp ⌈R/T⌉·C, "
           "deadline = period) of every task and the ISR (worst case b + s, period the update period at the "
           "speed) at each competing load and ISR priority.")
    _table(out, "rta_summary", rta_sum,
           "Interrupt latency: per point the ISR's worst-case response time, its feasibility and the whole set's, the "
           "total utilisation, beside the largest release→output delay the simulation met (≤ WCRT).", ms=True)
    _table(out, "priority_load", pl,
           "Interrupt latency. Deviation against the competing tasks' load and the ISR's priority (a task with a "
           "smaller priority number, more urgent, preempts the ISR), with the nominal execution time of "
           "[controller.timing] / [baseline.timing]. rta_feasible: the ISR's worst-case response time (C = b + s) "
           "is within its period by the response-time analysis; overruns_occur: the simulation met an overrun "
           "(an infeasible point skips updates, its deviation is that of a loop that drops samples).")
    out.figure("deviation_vs_load", pt.deviation_vs_load_plot(pl, spec_rad, CONTROLLER_LABEL),
               "Deviation (mean over the batch; bars: up to the maximum) against the competing tasks' total "
               "utilisation, one line per ISR priority, per controller and speed; red ring: infeasible by the "
               "response-time analysis or overruns occurred; each panel has its own y-scale.")
    _table(out, "overrun", ov,
           "Overruns. Overruns per release, skipped (incl. aborted and lost) updates per release and the "
           "deviation, per overrun policy, against the spread (no tasks) and against the competing load "
           "(the ISR below every task, its nominal execution time); rta_feasible / overruns_occur as in "
           "priority_load.")
    out.figure("overrun_rate", pt.overrun_plot(ov, CONTROLLER_LABEL),
               "Overrun rate (overruns per release, mean over the batch; faint: skipped updates per release) "
               "against the spread and the competing load, per policy, at the highest speed; red ring: infeasible "
               "by the response-time analysis or overruns occurred; a panel without any overrun says so.")
    _table(out, "pulse_faults", faults,
           "Pulse faults. A missed and a spurious pulse, without and with the plausibility window "
           f"{t['detection_window']} (nominal periods): Δe = e_θ,fault − e_θ,clean after the fault; peak "
           "max|Δe|; permanent offset (mean Δe over the last fifth of the window); recovery time "
           f"(|Δe − offset| < {RECOVERY_FRACTION:.0%} of the peak, at least {1e3 * RECOVERY_FLOOR_RAD:g} mrad, from "
           f"then on), given only without a permanent offset (recovered) and for a peak of at least "
           f"{1e3 * RECOVERY_MIN_PEAK_RAD:g} mrad, else NaN (note). fault_time_s: from the start of printing, as in "
           "the figure. No execution-time jitter (C = b), no competing load: the fault's own effect.", ms=True)
    out.figure("pulse_fault_traces", pt.fault_traces_plot(traces, CONTROLLER_LABEL, spec_rad),
               f"Position error around the fault at {t['trace_speed_rad_s']:g} rad/s (style of the paper's figs "
               "6–7): clean run, the fault without detection, with detection; dotted: the fault; dash-dot: the "
               "spec band about the clean run's mean.")
    _table(out, "jitter_margin", margin,
           "Jitter margin. Jitter margin of the event-driven loop: the largest uniform spread s (C = b + s·u, asap, no "
           "tasks) for which the jump-linear model (edcjax.linear.jitter_margin_s) is mean-square stable, against "
           "speed, at each loop-gain multiplier K of H (1 = the design); inf: stable for every spread up to the "
           "pulse period (beyond it an update overruns, outside the model).")
    _table(out, "ms_gain_boundary", boundary,
           "Jitter margin. The MS stability boundary in the gain–jitter plane: the largest K with ρ(Σ p_i A_i ⊗ A_i) "
           "< 1 (gain_margin_ms), with ρ(Ā) < 1 (gain_margin_mean) and for the constant delay at the mean "
           "(DelayedLoop.max_stable_gain), against the spread; spread_fraction = s / pulse period T, as in every "
           "table of this report (the config grid margin_spread_fractions is the same s / T).")
    _table(out, "jitter_margin_checks", checks,
           "Jitter margin. Monte Carlo check points of the nonlinear simulator at gains below and above the MS gain "
           "margin (at the largest spread of the boundary table): n_failed = scenarios that diverged (status ≠ 0: "
           "the speed left [0.1, 3]·ω_r); a point agrees with the analysis when no run diverged below the margin "
           "and some did above it (one-sided: a mean-square unstable loop need not diverge within the window). "
           "second_moment_growth: E(e_θ − ē)² over the last third of the window / over the first third.")
    out.figure("jitter_margin", pt.jitter_margin_plot(margin, boundary, checks, CONTROLLER_LABEL),
               "Mean-square stability boundary of the event-driven loop (jump-linear analysis). Left: the largest "
               "MS-stable loop gain K against the spread, per speed (K = 1: the design), with the Monte Carlo "
               "check points (o: every run stable, x: some diverged). Right: the jitter margin against speed per "
               "K (▲ at 1: stable up to the pulse period).")
    if "baseline" in ctrls:
        out.text("The jump-linear analysis (edcjax.linear) covers the event-driven loop; the time-driven "
                 "baseline's jitter is shown by the Monte Carlo sweeps above only.")

    scen = pd.DataFrame(scen_rows)
    _parquet(out, "scenarios", scen)
    out.value("n_scenarios", len(scen))
    out.value("n_compiled_programs", n_groups)
    out.value("wall_s", time.perf_counter() - t0)
    _values(out, spread, pl, ov, faults, margin, boundary, speeds, ctrls)
    out.text(_headline(spread, pl, ov, faults, margin, boundary, checks, ctrls, spec_rad))


def _growth(plan: _Plan, items: list) -> list[float]:
    """Per check point: E(e_θ − ē)² over the window's last third / over its first third
    (information beside the verdict: the paper scenario's disturbance is not stationary, its
    sheets pass at some instants, so this ratio moves for a stable loop too)."""
    out = []
    for handle, points in items:
        r = plan.result(handle)
        e = r["trace"]["position_error_rad"][:, r["settle"]:]
        e = e - np.mean(e, axis=1, keepdims=True)
        third = max(1, e.shape[1] // 3)
        per = e.shape[0] // len(points)
        for i in range(len(points)):
            blk = e[i * per:(i + 1) * per]
            first, last = np.mean(blk[:, :third] ** 2), np.mean(blk[:, -third:] ** 2)
            out.append(float(last / first) if first > 0 else math.inf)
    return out


def _collect(plan: _Plan, items: list, scen_rows: list, study: str) -> list[dict]:
    """Rows of a study: per recorded point its batch statistics (and its scenarios)."""
    rows = []
    for handle, points in items:
        r = plan.result(handle)
        per = len(r["summary"]["deviation_rad"]) // len(points)
        for i, (base, seed_list) in enumerate(points):
            sl = slice(i * per, (i + 1) * per)
            rows.append({**base, **_point_stats(r["summary"], sl, r["n"]), "window_updates": r["n"] - r["settle"],
                         "settle_updates": r["settle"]})
            scen_rows += [{"study": study, **x} for x in _scenario_rows(r["summary"], base, sl, seed_list)]
    return rows


def _add_spread(cfg, st, plan, ctrls, speeds, seed_list, fast):
    """Item 1: asap, uniform C = b + s·u, no competing load."""
    items = []
    fr = _fast_subset(cfg["timing"]["spread_fractions"]) if fast else list(cfg["timing"]["spread_fractions"])
    for c in ctrls:
        for w in speeds:
            T = st.period_s(c, w)
            specs = [st.spec(c, w, timing={"execution_spread_s": f * T, "policy": "asap"}) for f in fr]
            points = [({"controller": c, "speed_rad_s": w, "update_period_s": T, "spread_fraction": f,
                        "spread_s": f * T, "execution_time_s": _base_exec_s(cfg, c)}, seed_list) for f in fr]
            items.append((plan.add(c, w, specs, seed_list), points))
    return items


def _add_priority_load(cfg, st, plan, ctrls, speeds, seed_list, fast):
    """Item 2: the task set scaled to each load, the ISR at each priority."""
    t = cfg["timing"]
    loads = _fast_subset(t["task_loads"]) if fast else list(t["task_loads"])
    items = []
    for c in ctrls:
        for w in speeds:
            specs, points = [], []
            for p in t["isr_priorities"]:
                for L in loads:
                    specs.append(st.spec(c, w, load=L, isr_priority=p))
                    points.append(({"controller": c, "speed_rad_s": w, "isr_priority": p, "task_load": L,
                                    "execution_time_s": _base_exec_s(cfg, c), "spread_s": _spread_s(cfg, c)},
                                   seed_list))
            items.append((plan.add(c, w, specs, seed_list), points))
    return items


def _add_overruns(cfg, st, plan, ctrls, speeds, seed_list, fast):
    """Item 3: per policy, against the spread (no load) and the load (ISR below every task)."""
    t = cfg["timing"]
    fr = _fast_subset(t["overrun_spread_fractions"]) if fast else list(t["overrun_spread_fractions"])
    loads = _fast_subset(t["overrun_task_loads"], 2) if fast else list(t["overrun_task_loads"])
    items = []
    for c in ctrls:
        for w in (speeds[-1:] if fast else speeds):
            T = st.period_s(c, w)
            for pol in t["overrun_policies"]:
                specs = [st.spec(c, w, timing={"execution_spread_s": f * T, "overrun": pol}) for f in fr]
                points = [({"controller": c, "speed_rad_s": w, "policy": pol, "axis": "spread",
                            "spread_fraction": f, "spread_s": f * T, "task_load": 0.0}, seed_list) for f in fr]
                if cfg["tasks"]:
                    specs += [st.spec(c, w, timing={"overrun": pol}, load=L, isr_priority=st.lowest) for L in loads]
                    points += [({"controller": c, "speed_rad_s": w, "policy": pol, "axis": "load",
                                 "spread_fraction": _spread_s(cfg, c) / T, "spread_s": _spread_s(cfg, c),
                                 "task_load": L}, seed_list) for L in loads]
                items.append((plan.add(c, w, specs, seed_list), points))
    return items


def _fault_pulse(st: _Study, which: str, w: float) -> int:
    """True pulse k ``fault_after_s`` into the printing window (on the loop's own encoder;
    the event-driven window is in pulses at the reference speed, the baseline's in seconds)."""
    after = st.fault_after_s
    if which == "edc":
        return st.window("edc")[1] + int(round(after * st.ref_speed * st.ppr / (2 * math.pi)))
    return int(round((st.settle_s + after) * w * st.bl_ppr / (2 * math.pi)))


FAULT_CASES = (("clean", False), ("missed", False), ("missed", True), ("spurious", False), ("spurious", True))

ACCEPT_ALL_WINDOW = [1e-9, 1e9]
"""The plausibility window of a fault run *without* detection: every interval is accepted and
counts 1, exactly the semantics of no detection (docs/timing.md §6), while the run keeps
the structure of the run with detection (one compilation for both)."""


def _fault_keys(case: str, k: int, detect: bool, t: dict) -> dict:
    keys: dict = {}
    if case == "missed":
        keys["missed_pulses"] = [k]
    elif case == "spurious":
        keys["spurious_pulses"] = [k]
        keys["spurious_position_fraction"] = t["spurious_position_fraction"]
    if case != "clean":
        keys["pulse_check_window"] = list(t["detection_window"]) if detect else list(ACCEPT_ALL_WINDOW)
    return keys


def _add_pulse_faults(cfg, st, plan, ctrls, speeds, fast):
    """Item 4: the clean run and the four fault runs, deterministic (C = b, no load), traced."""
    t = cfg["timing"]
    items = []
    ws = [t["trace_speed_rad_s"]] + ([] if fast else [w for w in speeds if w != t["trace_speed_rad_s"]])
    for c in ctrls:
        for w in ws:
            k = _fault_pulse(st, c, w)
            handles = {}
            for case, detect in FAULT_CASES:
                spec = st.spec(c, w, timing={"execution_spread_s": 0.0}, faults=_fault_keys(case, k, detect, t))
                handles[(case, detect)] = plan.add(c, w, [spec], [0], trace=True)
            items.append((c, w, k, handles))
    return items


def fault_metrics(t_clean, e_clean, t_fault, e_fault, t_f: float, t_end: float) -> dict:
    """Peak, permanent offset and recovery of Δe = e_fault − e_clean after the fault at ``t_f``
    (``e_fault`` interpolated onto the clean run's instants; module docstring, item 4)."""
    t_clean, e_clean = np.asarray(t_clean, float), np.asarray(e_clean, float)
    de = np.interp(t_clean, np.asarray(t_fault, float), np.asarray(e_fault, float)) - e_clean
    after = t_clean >= t_f
    tt, dd = t_clean[after], de[after]
    if not len(dd):
        return {"peak_error_rad": math.nan, "permanent_offset_rad": math.nan, "recovery_s": math.nan,
                "recovered": False, "note": "no samples after the fault"}
    peak = float(np.max(np.abs(dd)))
    tail = tt >= t_f + 0.8 * (t_end - t_f)
    offset = float(np.mean(dd[tail])) if tail.any() else float(dd[-1])
    band = max(RECOVERY_FRACTION * peak, RECOVERY_FLOOR_RAD)
    outside = np.nonzero(np.abs(dd - offset) > band)[0]
    rec = 0.0 if not len(outside) else float(tt[min(outside[-1] + 1, len(tt) - 1)] - t_f)
    recovered = bool(abs(offset) < PERMANENT_OFFSET_RAD)
    note = ""
    if not recovered:
        rec, note = math.nan, f"permanent offset (|offset| >= {PERMANENT_OFFSET_RAD:g} rad): no recovery"
    elif peak < RECOVERY_MIN_PEAK_RAD:
        rec, note = math.nan, f"peak below {RECOVERY_MIN_PEAK_RAD:g} rad: immaterial, no recovery time"
    return {"peak_error_rad": peak, "permanent_offset_rad": offset, "recovery_s": rec, "recovered": recovered,
            "note": note}


def _fault_results(cfg, st, plan, items):
    import pandas as pd

    t = cfg["timing"]
    rows, traces = [], {}
    for c, w, k, handles in items:
        runs = {}
        for case, h in handles.items():
            r = plan.result(h)
            runs[case] = (r["trace"]["t_s"][0], r["trace"]["position_error_rad"][0], r["summary"])
        t_c, e_c, s_c = runs[("clean", False)]
        ppr = st.ppr if c == "edc" else st.bl_ppr
        t_f = k * 2 * math.pi / (ppr * w)  # true pulse k at the nominal speed
        t_print = float(t_c[plan.result(handles[("clean", False)])["settle"] - 1])  # the figure's origin
        for (case, detect), (tf, ef, s) in runs.items():
            if case == "clean":
                continue
            rows.append({"controller": c, "speed_rad_s": w, "fault": case, "pulse": k,
                         "fault_time_s": t_f - t_print,
                         "detection": detect, **fault_metrics(t_c, e_c, tf, ef, t_f, float(t_c[-1])),
                         "deviation_rad": float(s["deviation_rad"][0]),
                         "clean_deviation_rad": float(s_c["deviation_rad"][0]), "status": int(s["status"][0]),
                         **{f: float(s[f][0]) if f in s else math.nan
                            for f in ("missed_pulses", "spurious_pulses", "rejected_pulses", "corrected_pulses")}})
        if w == t["trace_speed_rad_s"]:
            traces[c] = {"runs": {kk: (v[0], v[1]) for kk, v in runs.items()}, "t_fault_s": t_f,
                         "settle_s": float(t_c[plan.result(handles[("clean", False)])["settle"] - 1]),
                         "speed_rad_s": w, "pulse": k}
    return pd.DataFrame(rows), traces


def _rta_tables(cfg, st, pl, ctrls, speeds, fast):
    """Item 2's response-time analysis at every (controller, speed, priority, load) point."""
    import pandas as pd

    rta_rows, sums = [], []
    for _, r in pl.iterrows():
        c, w, p, L = r["controller"], float(r["speed_rad_s"]), int(r["isr_priority"]), float(r["task_load"])
        frame, total_u, isr = _isr_rta(cfg, st, c, w, p, L, _base_exec_s(cfg, c) + _spread_s(cfg, c))
        base = {"controller": c, "speed_rad_s": w, "isr_priority": p, "task_load": L}
        rta_rows += [{**base, **x} for x in frame.to_dict("records")]
        sums.append({**base, "isr_wcrt_s": float(isr["wcrt_s"].iloc[0]),
                     "isr_deadline_s": float(isr["deadline_s"].iloc[0]),
                     "isr_feasible": bool(isr["feasible"].iloc[0]), "all_feasible": bool(frame["feasible"].all()),
                     "total_utilisation": total_u, "simulated_max_delay_s": float(r["max_delay_s"])})
    return pd.DataFrame(rta_rows), pd.DataFrame(sums)


def _isr_rta(cfg, st, c, w, p, load, wcet_s):
    """The response-time analysis of the task set at ``load`` with the ISR of controller ``c``
    at priority ``p``, worst-case execution time ``wcet_s``, period the update period at ``w``:
    (the whole table, the total utilisation, the ISR's row as a one-row frame)."""
    from ..timing import Task, response_time_analysis

    f = load / cfg["task_utilisation"] if cfg["tasks"] else 0.0
    tasks = [Task(name=str(tk["name"]), period_s=float(tk["period_s"]),
                  execution_time_s=float(tk["execution_time_s"]) * f, priority=int(tk["priority"]),
                  offset_s=float(tk.get("offset_s", 0.0))) for tk in cfg["tasks"]]
    frame, total_u = _rta(response_time_analysis, tasks, st.period_s(c, w), wcet_s, p)
    isr = frame.iloc[[int(np.nonzero(frame["priority"].to_numpy() == p)[0][0])]] \
        if (frame["priority"] == p).any() else frame.iloc[[-1]]
    return frame, total_u, isr


def _mark_feasibility(cfg, st, frame, *, priority_col: str | None = None) -> None:
    """Add ``rta_feasible`` (the ISR's worst-case response time ≤ its period by the
    response-time analysis, worst case C = b + s) and ``overruns_occur`` (the simulation met
    an overrun) to a table of points (controller, speed_rad_s, task_load, spread_s)."""
    if not len(frame):
        return
    feas = []
    for _, r in frame.iterrows():
        c = r["controller"]
        p = int(r[priority_col]) if priority_col else st.lowest
        wcet = _base_exec_s(cfg, c) + float(r["spread_s"])
        feas.append(bool(_isr_rta(cfg, st, c, float(r["speed_rad_s"]), p, float(r["task_load"]), wcet)[2]
                         ["feasible"].iloc[0]))
    frame["rta_feasible"] = feas
    frame["overruns_occur"] = frame["overrun_rate"].to_numpy(dtype=float) > 0


def _rta(fn, tasks, isr_period_s, isr_wcet_s, isr_priority):
    """:func:`edcjax.timing.response_time_analysis` and its total utilisation."""
    res = fn(tasks, isr_period_s, isr_wcet_s, isr_priority)
    frame = res[0] if isinstance(res, tuple) else res
    total = (res[1] if isinstance(res, tuple) else frame.attrs.get("total_utilisation",
             float(frame["utilisation"].sum())))
    return frame, float(total)


def _jitter_analysis(cfg, st, ctrls, fast):
    """Item 5: the mean-square stability boundary of the event-driven loop (jump-linear
    model, edcjax.linear): the jitter margin against speed at each loop gain of
    ``margin_gains`` and the MS gain margin against the spread; returns the two tables and a
    function that records the Monte Carlo check points on a :class:`_Plan`."""
    import pandas as pd

    from ..controllers import hc1, hc2
    from ..linear import DelayDistribution, DelayedLoop, jitter_margin_s, ms_gain_margin
    from ..motor import MotorParams

    t = cfg["timing"]
    margin_rows, boundary_rows = [], []
    if "edc" not in ctrls:
        return pd.DataFrame(), pd.DataFrame(), lambda plan: []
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
    n_scan = 8 if fast else 16
    b = _base_exec_s(cfg, "edc")
    fr = _fast_subset(t["margin_spread_fractions"]) if fast else list(t["margin_spread_fractions"])
    from ..progress import track

    for w in track(grid, "timing: jump-linear analysis", unit="speed"):
        T = st.period_s("edc", w)
        for K in t["margin_gains"]:
            s, note = jitter_margin_s(motor, controller, w, base_s=b, gain=K, ppr=st.ppr, n_grid=n_grid,
                                      n_scan=n_scan)
            margin_rows.append({"controller": "edc", "speed_rad_s": w, "gain": K, "update_period_s": T,
                                "base_s": b, "jitter_margin_s": s, "jitter_margin_fraction": s / T, "note": note})
        for f in fr:
            spread = f * T  # s / T, as every spread of the study (validate: b + s < T)
            d = DelayDistribution.uniform(b, b + spread, n_grid) if spread > 0 else DelayDistribution.constant(b)
            k_ms, k_mean = ms_gain_margin(motor, controller, w, d, ppr=st.ppr, n_grid=100 if fast else 400)
            k_const = DelayedLoop(motor, controller, w, ppr=st.ppr).max_stable_gain(b + 0.5 * spread)
            boundary_rows.append({"controller": "edc", "speed_rad_s": w, "update_period_s": T, "base_s": b,
                                  "spread_s": spread, "spread_fraction": spread / T, "gain_margin_ms": k_ms,
                                  "gain_margin_mean": k_mean, "gain_margin_constant_mean_delay": k_const,
                                  "analysis_atoms": len(d)})
    margin, boundary = pd.DataFrame(margin_rows), pd.DataFrame(boundary_rows)

    def add_checks(plan):
        # At the ends of the speed grid and the largest spread: the nonlinear loop with H
        # scaled by K = multiple × K_ms (kp and kd scaled: H_c1/H_c2 are linear in them).
        mc_batch = min(t["mc_check_batch"], FAST_MC_BATCH) if fast else t["mc_check_batch"]
        mc_seeds = seeds(10_000, mc_batch)  # not the sweeps' seeds
        items = []
        for w in _fast_subset(grid, 2 if fast else 3):
            row = boundary[boundary["speed_rad_s"] == w].iloc[-1]
            k_ms = float(row["gain_margin_ms"])
            if not math.isfinite(k_ms):
                continue
            specs, points = [], []
            for mult in t["mc_check_gain_multiples"]:
                sp = st.spec("edc", w, timing={"execution_spread_s": float(row["spread_s"]), "policy": "asap"})
                sp["controller"] = {**sp["controller"], "kp": float(c.get("kp", 1.0)) * mult * k_ms,
                                    "kd": float(c.get("kd", 12.0)) * mult * k_ms}
                specs.append(sp)
                points.append(({"controller": "edc", "speed_rad_s": w, "spread_s": float(row["spread_s"]),
                                "spread_fraction": float(row["spread_fraction"]), "gain_multiple_of_margin": mult,
                                "gain": mult * k_ms, "predicted_ms_stable": bool(mult < 1.0)}, mc_seeds))
            items.append((plan.add("edc", w, specs, mc_seeds, trace=True), points))
        return items

    return margin, boundary, add_checks


def _headline(spread, pl, ov, faults, margin, boundary, checks, ctrls, spec_rad) -> str:
    """The section's closing paragraph: the headline numbers, read from the tables."""
    lines = ["### Headline numbers", ""]
    for c in ctrls:
        s = spread[spread["controller"] == c]
        if len(s):
            worst = s.loc[s["deviation_max_rad"].idxmax()]
            lines.append(f"- {CONTROLLER_LABEL[c]}: deviation {s['deviation_mean_rad'].min():.4g}–"
                         f"{s['deviation_mean_rad'].max():.4g} rad (batch mean) over the spreads swept; worst "
                         f"{worst['deviation_max_rad']:.4g} rad at s = {worst['spread_fraction']:.2g} T, "
                         f"{worst['speed_rad_s']:g} rad/s (spec {spec_rad:g} rad).")
        q = pl[pl["controller"] == c] if len(pl) else pl
        if len(q):
            lo_p, hi_l = q["isr_priority"].max(), q["task_load"].max()
            a = q[(q["isr_priority"] == lo_p) & (q["task_load"] == hi_l)]
            b = q[(q["isr_priority"] == lo_p) & (q["task_load"] == q["task_load"].min())]
            change = (a["deviation_mean_rad"].to_numpy() / b["deviation_mean_rad"].to_numpy() - 1.0) * 100
            top_ov = float(a["overrun_rate"].max())
            lines.append(f"  Competing load {hi_l:g} with the ISR at priority {lo_p} (below every task): deviation "
                         f"{np.min(change):+.3g} % to {np.max(change):+.3g} % over the speeds relative to the same "
                         f"ISR priority without competing load, largest delay "
                         f"{1e3 * a['max_delay_s'].max():.3g} ms, "
                         + ("no overruns." if top_ov == 0 else f"overruns per release up to {top_ov:.3g}."))
            if "rta_feasible" in q:
                bad = q[~q["rta_feasible"].astype(bool) | q["overruns_occur"].astype(bool)]
                for _, r in bad.iterrows():
                    lines.append(f"  **Infeasible**: ISR priority {int(r['isr_priority'])}, load {r['task_load']:g}, "
                                 f"{r['speed_rad_s']:g} rad/s: "
                                 + ("the response-time analysis' WCRT exceeds the period"
                                    if not r["rta_feasible"] else "feasible by the analysis, but overruns occur")
                                 + f"; {100 * r['skipped_rate']:.3g} % of the updates skipped "
                                   f"(deviation {r['deviation_mean_rad']:.4g} rad).")
                if len(bad):
                    lines.append("  Such points show a LOWER deviation than the feasible ones, as do skip and abort "
                                 "at large spreads or loads in the overrun table: the drop follows the fraction "
                                 "of updates skipped (queue, which skips few, stays near the feasible value), "
                                 "not the delay, but why fewer updates give less deviation is not explained "
                                 "by this study (not investigated: fewer noisy updates, or the deviation's "
                                 "statistics over fewer executed updates); read these points as infeasible, "
                                 "not as better.")
        o = ov[(ov["controller"] == c) & (ov["axis"] == "spread")] if len(ov) else ov
        if len(o):
            top = o[(o["spread_fraction"] == o["spread_fraction"].max()) & (o["speed_rad_s"] == o["speed_rad_s"].max())]
            lines.append(f"  Overruns per release at s = {top['spread_fraction'].iloc[0]:.2g} T, "
                         f"{top['speed_rad_s'].iloc[0]:g} rad/s: "
                         + ", ".join(f"{r['policy']} {r['overrun_rate']:.3g}" if r["overrun_rate"] > 0
                                     else f"{r['policy']} none" for _, r in top.iterrows()) + ".")
        f = faults[faults["controller"] == c] if len(faults) else faults
        if len(f):
            f = f[f["speed_rad_s"] == f["speed_rad_s"].iloc[0]]  # the trace speed (all speeds: the table)
        for _, r in f.iterrows():
            rec = (f"recovery {1e3 * r['recovery_s']:.3g} ms" if math.isfinite(r["recovery_s"])
                   else f"no recovery time ({r['note']})")
            lines.append(f"  {r['fault']} pulse {'with' if r['detection'] else 'without'} detection at "
                         f"{r['speed_rad_s']:g} rad/s ({1e3 * r['fault_time_s']:.4g} ms after the start of "
                         f"printing): peak {r['peak_error_rad']:.4g} rad, permanent offset "
                         f"{r['permanent_offset_rad']:.4g} rad, {rec}.")
    if len(boundary):
        for w, g in boundary.groupby("speed_rad_s"):
            lines.append(f"- Event-driven MS gain margin at {w:g} rad/s: K = {g['gain_margin_ms'].iloc[0]:.4g} without "
                         f"jitter, {g['gain_margin_ms'].iloc[-1]:.4g} at s = {g['spread_fraction'].iloc[-1]:.2g} T "
                         f"(the design is K = 1).")
        m1 = margin[margin["gain"] == 1.0] if len(margin) else margin
        if len(m1):
            finite = np.isfinite(m1["jitter_margin_s"].to_numpy(dtype=float))
            lines.append("- Jitter margin at the design gain: " + (
                "mean-square stable for every spread up to the pulse period at every speed analysed."
                if not finite.any() else ", ".join(f"{r['speed_rad_s']:g} rad/s: {r['jitter_margin_fraction']:.3g} T"
                                                   for _, r in m1.iterrows()) + "."))
    if len(checks):
        agree = int((checks["all_stable"] == checks["predicted_ms_stable"]).sum())
        lines.append(f"- Monte Carlo check points agreeing with the jump-linear prediction: {agree} of {len(checks)}.")
    return "\n".join(lines)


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
