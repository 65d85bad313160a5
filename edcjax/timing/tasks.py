"""Competing periodic tasks under fixed-priority preemptive scheduling (docs/timing.md §2).

The controller's interrupt (the ISR) shares the CPU with periodic tasks, as TrueTime's kernel
blocks model it: each task i is released at offset_i + n·period_i (n ≥ 0, from the simulation
start), runs execution_time_s_i, and has a priority number (lower = more urgent, as TrueTime;
all numbers distinct). A task whose number is below the ISR's preempts it at once; the
others never delay it (the ISR preempts them; its own execution is never split by them).

- :func:`response_time_analysis`: the classic worst-case response time of every task and of
  the ISR (Joseph & Pandya; Liu & Layland's critical instant): R = C + Σ_hp ⌈R/T_j⌉ C_j,
  iterated from R = C to a fixed point, infeasible once R exceeds the deadline (= period).
- :class:`Interference`: the in-loop form, the exact finish time of an ISR job that starts at
  a given time, against the actual (offset) release pattern of the preempting tasks.
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import StaticArray, concrete, require

__all__ = ["Interference", "Task", "TaskSet", "response_time_analysis"]

_MAX_RELEASES_PER_HYPERPERIOD = 1_000_000
_US = 1_000_000  # the release grid: periods and offsets are rationalised to 1 µs


def _to_us(name: str, x: float, *, allow_zero: bool) -> int:
    n = round(float(x) * _US)
    require(n >= (0 if allow_zero else 1),
            f"{name} = {float(x):g} s is below the 1 µs grid on which the releases are placed")
    return int(n)


@dataclasses.dataclass(frozen=True)
class Task:
    """One periodic task: released at ``offset_s + n·period_s`` (n ≥ 0), runs
    ``execution_time_s`` each time (its WCET in the analysis), priority number ``priority``
    (lower = more urgent; distinct within a set and from the ISR's). 0 ≤ offset < period."""

    name: str
    period_s: float
    execution_time_s: float
    priority: int
    offset_s: float = 0.0

    def __post_init__(self):
        where = f"processor.tasks[{self.name!r}]"
        p = concrete(self.period_s)
        require(p is None or (np.isfinite(p) and p > 0),
                f"{where}.period_s must be > 0 and finite, got {self.period_s!r}")
        c = concrete(self.execution_time_s)
        require(c is None or (np.isfinite(c) and c >= 0),
                f"{where}.execution_time_s must be >= 0 and finite, got {self.execution_time_s!r}")
        o = concrete(self.offset_s)
        require(o is None or (np.isfinite(o) and o >= 0),
                f"{where}.offset_s must be >= 0 and finite, got {self.offset_s!r}")
        require(o is None or p is None or o < p,
                f"{where}.offset_s ({float(o):g} s) must be below its period_s ({float(p):g} s)")
        require(isinstance(self.priority, int | np.integer) and not isinstance(self.priority, bool),
                f"{where}.priority must be an integer, got {self.priority!r}")

    @property
    def utilisation(self) -> float:
        return float(self.execution_time_s) / float(self.period_s)


@dataclasses.dataclass(frozen=True)
class TaskSet:
    """A tuple of :class:`Task` s with distinct priorities and utilisation ≤ 1.

    ``TaskSet([...])`` or ``TaskSet.of(Task(...), ...)``; iterable, indexable, ``len``.
    """

    tasks: tuple[Task, ...] = ()

    def __post_init__(self):
        tasks = tuple(self.tasks)
        object.__setattr__(self, "tasks", tasks)
        for t in tasks:
            require(isinstance(t, Task), f"processor.tasks: expected Task entries, got {type(t).__name__}")
        seen: dict[int, str] = {}
        for t in tasks:
            require(t.priority not in seen,
                    f"processor.tasks: tasks {seen.get(t.priority)!r} and {t.name!r} share priority "
                    f"{t.priority} (priorities must be distinct)")
            seen[t.priority] = t.name
        u = self.utilisation()
        require(u <= 1.0, f"processor.tasks: utilisation {u:.6g} > 1 (Σ execution_time_s / period_s): "
                          "the CPU cannot keep up")

    @classmethod
    def of(cls, *tasks: Task) -> TaskSet:
        return cls(tuple(tasks))

    def __iter__(self):
        return iter(self.tasks)

    def __len__(self):
        return len(self.tasks)

    def __getitem__(self, i):
        return self.tasks[i]

    def utilisation(self) -> float:
        """Σ C_i / T_i."""
        return float(sum(t.utilisation for t in self.tasks))

    def hyperperiod_s(self) -> float:
        """The least common multiple of the periods, each rationalised to 1 µs (a period of
        1/3 ms is taken as 333 µs). Refuses sets whose hyperperiod holds more than 10⁶
        releases (the in-loop release table would not fit)."""
        return self._hyperperiod_us() / _US

    def _hyperperiod_us(self) -> int:
        if not self.tasks:
            return 0
        periods = [_to_us(f"processor.tasks[{t.name!r}].period_s", t.period_s, allow_zero=False)
                   for t in self.tasks]
        h = 1
        for p in periods:
            h = h * p // math.gcd(h, p)
            n = sum(h // q for q in periods)
            require(n <= _MAX_RELEASES_PER_HYPERPERIOD,
                    f"processor.tasks: the hyperperiod (lcm of the periods on a 1 µs grid) holds more than "
                    f"{_MAX_RELEASES_PER_HYPERPERIOD:,} releases (≥ {n:,}); choose commensurate periods")
        return h

    def check_utilisation(self, isr_period_s: float, isr_execution_s: float,
                          where: str = "processor.tasks") -> float:
        """Total utilisation with the ISR (C_isr / T_isr added); ValueError if > 1. Returns it."""
        u = self.utilisation() + float(isr_execution_s) / float(isr_period_s)
        require(u <= 1.0, f"{where}: utilisation with the controller's interrupt {u:.6g} > 1 "
                          f"(tasks {self.utilisation():.6g} + ISR {float(isr_execution_s):g} s every "
                          f"{float(isr_period_s):g} s): the CPU cannot keep up")
        return u


def _as_taskset(tasks) -> TaskSet:
    return tasks if isinstance(tasks, TaskSet) else TaskSet(tuple(tasks))


def _wcrt(c: float, deadline: float, hp: list[tuple[float, float]]) -> float:
    """R = C + Σ ⌈R/T_j⌉ C_j from R = C; inf once R > deadline. Exact rational arithmetic
    (Fraction of the float inputs), so that ⌈R/T⌉ at R = k·T is not misjudged by rounding."""
    C = Fraction(c)
    hpf = [(Fraction(t), Fraction(cj)) for t, cj in hp]
    D = Fraction(deadline)
    # Start from C + Σ C_j: every more urgent task is released with the job at the critical
    # instant and runs first (also for C = 0, matching Interference.finish_s at that instant).
    r = C + sum(cj for _, cj in hpf)
    while True:
        if r > D:
            return math.inf
        nxt = C + sum(-(-r // t) * cj for t, cj in hpf)
        if nxt == r:
            return float(r)
        r = nxt


def response_time_analysis(tasks, isr_period_s: float, isr_wcet_s: float, isr_priority: int,
                           isr_name: str = "controller_isr"):
    """Classic fixed-priority response-time analysis of the tasks and the ISR.

    Returns a pandas DataFrame, one row per task and one for the ISR (ordered by priority):
    ``name, priority, period_s, wcet_s, utilisation, wcrt_s, deadline_s, feasible`` and
    ``total_utilisation`` (the same number in every row, also ``df.attrs["total_utilisation"]``).
    ``wcrt_s`` = R of R = C + Σ_{j more urgent} ⌈R/T_j⌉ C_j (the synchronous release, Liu &
    Layland's critical instant; offsets are ignored, so the bound is safe for any offsets);
    deadline = period; ``inf`` and ``feasible = False`` once R exceeds the deadline.
    ``isr_period_s`` is the ISR's minimum inter-arrival time (event-driven: the shortest pulse
    interval, 2π/(PPR·ω_max); baseline: T_s); ``isr_wcet_s`` its execution time's upper end.
    """
    import pandas as pd

    ts = _as_taskset(tasks)
    require(isinstance(isr_priority, int | np.integer) and not isinstance(isr_priority, bool),
            f"controller.timing.priority must be an integer, got {isr_priority!r}")
    for t in ts:
        require(t.priority != isr_priority,
                f"processor.tasks[{t.name!r}].priority {t.priority} equals the controller's interrupt "
                "priority (priorities must be distinct)")
    require(np.isfinite(isr_period_s) and isr_period_s > 0,
            f"the ISR period must be > 0 and finite, got {isr_period_s!r}")
    require(np.isfinite(isr_wcet_s) and isr_wcet_s >= 0,
            f"the ISR execution time must be >= 0 and finite, got {isr_wcet_s!r}")
    rows = [(t.name, int(t.priority), float(t.period_s), float(t.execution_time_s)) for t in ts]
    rows.append((isr_name, int(isr_priority), float(isr_period_s), float(isr_wcet_s)))
    rows.sort(key=lambda r: r[1])
    total = sum(c / p for _, _, p, c in rows)
    out = []
    for name, prio, period, c in rows:
        hp = [(p, cj) for _, pj, p, cj in rows if pj < prio]
        r = _wcrt(c, period, hp)
        out.append({"name": name, "priority": prio, "period_s": period, "wcet_s": c,
                    "utilisation": c / period, "wcrt_s": r, "deadline_s": period,
                    "feasible": bool(r <= period), "total_utilisation": total})
    df = pd.DataFrame(out)
    df.attrs["total_utilisation"] = total
    return df


# --------------------------------------------------------------------------- in the loop


class Interference(eqx.Module):
    """The tasks that preempt the ISR, in the form the loops use (docs/timing.md §2).

    The release table (times and task index, sorted) covers two hyperperiods from t = 0 and is
    static (part of the structure, not a leaf); the tasks' ``execution_time_s`` are leaves
    (drawable in Monte Carlo, differentiable). The preempting tasks' pending work W(t) jumps by
    C_i at each release and drains at rate 1 while positive (a Lindley recursion). Because the
    release pattern repeats with the hyperperiod H and the preempting utilisation is < 1, W on
    [H, 2H) is the steady state: W(t + H) = W(t) for t ≥ H (a window of length H holds exactly one
    hyperperiod's work, so the Lindley maximum never needs to look back further than H). Starts
    t < H use the first hyperperiod (the transient from an idle CPU at t = 0), later starts are
    taken modulo H onto [H, 2H): both exact for the semantics' "releases from the simulation start".

    Build with :meth:`from_tasks`. Periods and offsets are rationalised to 1 µs.
    """

    execution_time_s: jnp.ndarray               # (n_tasks,) the preempting tasks' C_i [s]
    release_times_s: StaticArray = eqx.field(static=True)   # (N,) sorted, in [0, 2H)
    release_task: StaticArray = eqx.field(static=True)      # (N,) index into execution_time_s
    hyperperiod_s: float = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    periods_s: tuple[float, ...] = eqx.field(static=True)
    priorities: tuple[int, ...] = eqx.field(static=True)
    max_iterations: int = eqx.field(static=True, default=1_000_000)

    @classmethod
    def from_tasks(cls, tasks, isr_priority: int) -> Interference | None:
        """The interference of the tasks more urgent than ``isr_priority`` (lower number), or
        None if there are none. Refuses a task with the ISR's priority and preempting tasks
        that use the whole CPU (the ISR would never finish)."""
        ts = _as_taskset(tasks)
        require(isinstance(isr_priority, int | np.integer) and not isinstance(isr_priority, bool),
                f"controller.timing.priority must be an integer, got {isr_priority!r}")
        for t in ts:
            require(t.priority != isr_priority,
                    f"processor.tasks[{t.name!r}].priority {t.priority} equals the controller's "
                    "interrupt priority (priorities must be distinct)")
        hp = TaskSet(tuple(t for t in ts if t.priority < isr_priority))
        if len(hp) == 0:
            return None
        require(hp.utilisation() < 1.0,
                f"processor.tasks: the tasks more urgent than the controller's interrupt (priority "
                f"< {isr_priority}) use {hp.utilisation():.6g} of the CPU: the interrupt would never finish")
        h_us = hp._hyperperiod_us()
        times, index = [], []
        for i, t in enumerate(hp):
            p = _to_us(f"processor.tasks[{t.name!r}].period_s", t.period_s, allow_zero=False)
            o = _to_us(f"processor.tasks[{t.name!r}].offset_s", t.offset_s, allow_zero=True)
            require(o < p, f"processor.tasks[{t.name!r}].offset_s must be below its period_s")
            n = np.arange(2 * h_us // p, dtype=np.int64)
            times.append(o + n * p)
            index.append(np.full(n.shape, i, dtype=np.int32))
        times_us = np.concatenate(times)
        index = np.concatenate(index)
        order = np.argsort(times_us, kind="stable")
        return cls(
            execution_time_s=jnp.asarray([float(t.execution_time_s) for t in hp]),
            release_times_s=StaticArray(times_us[order].astype(np.float64) / _US),
            release_task=StaticArray(index[order]),
            hyperperiod_s=h_us / _US,
            names=tuple(t.name for t in hp),
            periods_s=tuple(_to_us("period_s", t.period_s, allow_zero=False) / _US for t in hp),
            priorities=tuple(int(t.priority) for t in hp),
        )

    def __check_init__(self):
        c = concrete(self.execution_time_s)
        if c is not None:
            require(bool(np.all(np.isfinite(c) & (c >= 0))),
                    f"processor.tasks.execution_time_s must be >= 0 and finite, got {c}")
            if c.ndim == 1 and c.shape[0] == len(self.periods_s):
                u = float(np.sum(c / np.asarray(self.periods_s)))
                require(u < 1.0, f"processor.tasks: the tasks more urgent than the controller's interrupt "
                                 f"use {u:.6g} of the CPU: the interrupt would never finish")

    @property
    def n_releases(self) -> int:
        return int(self.release_times_s.array.shape[0])

    def utilisation(self):
        """Σ C_i/T_i of the preempting tasks (traced if their execution times are)."""
        return jnp.sum(jnp.asarray(self.execution_time_s) / jnp.asarray(self.periods_s))

    def tables(self, dtype=None):
        """The per-scenario tables that :meth:`finish_s` needs (depend on the execution-time
        leaves only): pass them to many ``finish_s`` calls to compute them once."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        r = jnp.asarray(self.release_times_s.array, dtype=dtype)
        c = jnp.asarray(self.execution_time_s, dtype=dtype)[jnp.asarray(self.release_task.array)]
        cum = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(c)])      # S_0 … S_N
        # Lindley in closed form: W(t) = max(0, S_n − t + max_{k ≤ n}(r_k − S_{k−1})), n = #releases ≤ t.
        m = jax.lax.cummax(r - cum[:-1])
        n_h = int(np.searchsorted(self.release_times_s.array, self.hyperperiod_s, side="left"))
        per_h = cum[-1] - cum[n_h]                                          # one hyperperiod's work
        return r, cum, m, per_h

    def _cum(self, t, tbl, side):
        """Work released in [0, t] (side="right") or [0, t) (side="left"), t ≥ 0 in the frame
        in which the table starts at 0, with the periodic extension beyond 2H."""
        r, cum, _, per_h = tbl
        h = self.hyperperiod_s
        k = jnp.maximum(jnp.floor((t - h) / h), 0.0)  # whole hyperperiods beyond [0, 2H)
        t_in = t - k * h
        return cum[jnp.searchsorted(r, t_in, side=side)] + k * per_h

    def backlog_s(self, start_s, tables=None):
        """W(t): the preempting tasks' pending work at true time ``start_s`` (releases at
        exactly ``start_s`` included), s ≥ 0."""
        tbl = self.tables(jnp.result_type(start_s, float)) if tables is None else tables
        s_in, _ = self._fold(start_s)
        return self._backlog_in(s_in, tbl)

    def _fold(self, start_s):
        h = self.hyperperiod_s
        s = jnp.asarray(start_s)
        k = jnp.maximum(jnp.floor(s / h) - 1.0, 0.0)  # s in [0, 2H) stays; later ones onto [H, 2H)
        return s - k * h, k

    def _backlog_in(self, s_in, tbl):
        r, cum, m, _ = tbl
        n = jnp.searchsorted(r, s_in, side="right")
        w = cum[n] - s_in + m[jnp.maximum(n - 1, 0)]
        return jnp.where(n > 0, jnp.maximum(w, 0.0), 0.0)

    def finish_s(self, start_s, exec_s, tables=None):
        """The finish time f of an ISR job that starts at true time ``start_s`` ≥ 0 and needs
        ``exec_s`` of CPU: the least f ≥ s with W(s) + C + (work released in (s, f)) = f − s.

        Elementwise over broadcast ``start_s``/``exec_s`` (vmappable). The fixed point is
        found by the monotone iteration R ← W(s) + C + A(s, s + R) from R = W(s) + C, where A
        counts the releases in the open interval (s, s + R): each iteration that does not stop
        takes in at least one more release, so it stops after at most 1 + (the number of
        releases in the response window) iterations, and it stops at the least fixed point
        (it starts below it and the map is monotone). The loop (``jax.lax.while_loop``, capped
        at ``max_iterations``) runs on stopped gradients; the result is then re-expressed as
        s + W(s) + C + A(s, f) with the releases in (s, f) held, which is exact and carries
        the derivatives (df/dC = 1, df/dC_i = the number of task i's jobs counted, df/ds =
        1 − [W(s) > 0]), valid almost everywhere (not where f meets a release).

        ``tables``: :meth:`tables`, to compute them once for many calls (e.g. outside a scan).
        To jit, pass the Interference as an argument (``jax.jit(lambda i, s, c: i.finish_s(s, c))``)
        or use ``eqx.filter_jit``: a bound method is not a hashable static argument.
        """
        dtype = jnp.result_type(start_s, exec_s, float)
        tbl = self.tables(dtype) if tables is None else tables
        s = jnp.asarray(start_s, dtype)
        c = jnp.asarray(exec_s, dtype)
        s, c = jnp.broadcast_arrays(s, c)
        s_in, _ = self._fold(s)
        w = self._backlog_in(s_in, tbl)

        tbl_ng = jax.lax.stop_gradient(tbl)
        s_ng = jax.lax.stop_gradient(s_in)
        base_ng = jax.lax.stop_gradient(w + c)
        cum_s_ng = self._cum(s_ng, tbl_ng, "right")

        def step(resp):
            return base_ng + (self._cum(s_ng + resp, tbl_ng, "left") - cum_s_ng)

        def cond(carry):
            i, old, new = carry
            # "new > old" (not "!="): stops on nan/inf instead of looping for ever.
            return (i < self.max_iterations) & jnp.any(new > old)

        def body(carry):
            i, _, new = carry
            return i + 1, new, step(new)

        _, _, resp = jax.lax.while_loop(cond, body, (0, base_ng, step(base_ng)))
        f_in = jax.lax.stop_gradient(s_ng + resp)
        # Re-expressed with the counted releases held: exact, and differentiable.
        released = self._cum(f_in, tbl, "left") - self._cum(s_in, tbl, "right")
        return s + (w + c + released)

    def response_s(self, start_s, exec_s, tables=None):
        """f − s (start to finish) of :meth:`finish_s`."""
        return self.finish_s(start_s, exec_s, tables) - jnp.asarray(start_s)
