"""The parts of a loop's state both loops share: window statistics and failure as data.

Each loop carries a NamedTuple of named fields (:class:`~edcjax.spatial.EDCState`,
:class:`~edcjax.timedriven.TimeDrivenState`); these are the fields and updates they have
in common, written once:

- :class:`WindowStats`: running sums and extremes of the position error over the printing
  window, and the voltage extremes and saturation count;
- :func:`check_update`: the status of an update (stall, over-speed, non-finite state) and
  the mask that freezes a failed scenario at its last good update, so that its neighbours
  in a vmapped batch are untouched and no NaN reaches an aggregate;
- :class:`Jobs` and :func:`release_update`: the controller's update jobs under per-update
  timing (issue 20; docs/timing.md §2–§4): start, finish and output instant of each
  release, overruns and the skip / abort / queue policies, the same for both loops.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .status import Status

__all__ = ["Jobs", "WindowStats", "check_update", "freeze", "initial_status", "release_update"]


class WindowStats(NamedTuple):
    """Running statistics of e_θ over the window, and of the applied voltage.

    ``total``/``maximum``/``minimum``/``count`` cover the window's good updates;
    ``u_min``/``u_max`` every good update; ``n_saturated`` the window's clipped updates.
    """

    total: jnp.ndarray
    maximum: jnp.ndarray
    minimum: jnp.ndarray
    count: jnp.ndarray
    u_min: jnp.ndarray
    u_max: jnp.ndarray
    n_saturated: jnp.ndarray

    @classmethod
    def start(cls, u0, dtype) -> WindowStats:
        big = jnp.asarray(jnp.finfo(dtype).max, dtype)
        zero_i = jnp.asarray(0, jnp.int32)
        return cls(jnp.zeros((), dtype), -big, big, zero_i, u0, u0, zero_i)

    def update(self, good, in_window, e, u, saturated) -> WindowStats:
        return WindowStats(
            total=self.total + jnp.where(in_window, e, 0.0),
            maximum=jnp.where(in_window, jnp.maximum(self.maximum, e), self.maximum),
            minimum=jnp.where(in_window, jnp.minimum(self.minimum, e), self.minimum),
            count=self.count + in_window.astype(self.count.dtype),
            u_min=jnp.where(good, jnp.minimum(self.u_min, u), self.u_min),
            u_max=jnp.where(good, jnp.maximum(self.u_max, u), self.u_max),
            n_saturated=self.n_saturated + (in_window & saturated).astype(self.n_saturated.dtype),
        )

    def mean_and_deviation(self):
        """(mean e_θ, max |e_θ − mean|) over the window; 0 for an empty window."""
        dtype = self.total.dtype
        zero = jnp.zeros((), dtype)
        has = self.count > 0
        mean = self.total / jnp.maximum(self.count, 1).astype(dtype)
        deviation = jnp.where(has, jnp.maximum(self.maximum - mean, mean - self.minimum), zero)
        return jnp.where(has, mean, zero), deviation

    def saturated_fraction(self):
        dtype = self.total.dtype
        return jnp.where(self.count > 0, self.n_saturated.astype(dtype)
                         / jnp.maximum(self.count, 1).astype(dtype), jnp.zeros((), dtype))


def check_update(status, finite, fast_enough, not_too_fast):
    """(good, new_status): ``good`` if the scenario was ok and this update is too.

    A failing update gets ``NONFINITE``, else ``STALLED`` (too slow or reversing), else
    ``OVERSPEED``; a scenario that has failed stays failed with its first status.
    """
    still_ok = status == Status.OK
    good = still_ok & finite & fast_enough & not_too_fast
    new_status = jnp.where(
        still_ok & ~good,
        jnp.where(finite, jnp.where(fast_enough, Status.OVERSPEED, Status.STALLED),
                  Status.NONFINITE),
        status,
    ).astype(status.dtype)
    return good, new_status


def initial_status(scenario, max_delay_s):
    """``Status.OK``, or ``Status.INVALID`` if a leaf is out of range.

    The constructors and :func:`edcjax.simulate` check concrete values on the host; under
    ``jit``/``grad`` the values are traced, so the same ranges are checked here, in the
    program, and an invalid scenario is frozen before its first update (failure as data:
    its neighbours in a batch run on). ``max_delay_s``: the loop's limit on the delay (the
    pulse period, or T_s).
    """
    ok = jnp.asarray(scenario.reference.speed_rad_s) > 0
    act, enc, plant = scenario.actuator, scenario.encoder, scenario.plant
    if act.delay_s is not None:
        ok = ok & (act.delay_s >= 0) & (act.delay_s < max_delay_s)
    if act.voltage_limit_V is not None:
        ok = ok & (act.voltage_limit_V > 0)
    if plant.inductance_H is not None:
        ok = ok & (plant.inductance_H > 0)
    if enc.timer_resolution_s is not None:
        ok = ok & (enc.timer_resolution_s >= 0)
    timing = getattr(act, "timing", None)
    if timing is not None:
        ex = timing.execution
        ok = ok & (ex.base_s >= 0) & (ex.spread_s >= 0)
        if timing.fixed_delay_s is not None:
            ok = ok & (timing.fixed_delay_s >= 0)
    wrap = getattr(enc, "timer_wrap_s", None)
    if wrap is not None:
        ok = ok & (wrap > 0)
    return jnp.where(ok, Status.OK, Status.INVALID).astype(jnp.int32)


class Jobs(NamedTuple):
    """The update jobs' state at the current instant (issue 20); times are seconds
    RELATIVE to that instant (so nothing grows with the run's length; :meth:`advance`
    moves them on).

    Attributes:
        busy_finish_s: finish of the last accepted job (≤ 0: the processor is idle).
        busy_start_s: its start (> 0: it is still waiting, ``queue`` only).
        prev_ran: whether the previous release ran (was not skipped or lost); if it did,
            its job is the last accepted one.
        overruns, skipped, late: counters over the whole run (int32).
        busy_late: whether the last accepted job finishes after its fixed instant (it was
            counted in ``late``; an abort of it takes the count back: docs/timing.md §3–§4
            count only outputs that happen).
    """

    busy_finish_s: jnp.ndarray
    busy_start_s: jnp.ndarray
    prev_ran: jnp.ndarray
    overruns: jnp.ndarray
    skipped: jnp.ndarray
    late: jnp.ndarray
    busy_late: jnp.ndarray

    @classmethod
    def start(cls, dtype) -> Jobs:
        z, i0 = jnp.zeros((), dtype), jnp.asarray(0, jnp.int32)
        return cls(z, z, jnp.asarray(False), i0, i0, i0, jnp.asarray(False))

    def advance(self, elapsed_s) -> Jobs:
        """The same jobs ``elapsed_s`` later."""
        return self._replace(busy_finish_s=self.busy_finish_s - elapsed_s,
                             busy_start_s=self.busy_start_s - elapsed_s)


def release_update(jobs: Jobs, exec_s, *, overrun: str, policy: str, fixed_delay_s, finish):
    """A release of the controller's update at the current instant (relative time 0).

    docs/timing.md §2–§4: the job released at the previous release overran iff it
    has not finished now. ``overrun="skip"``: a busy processor runs no update;
    ``"abort"``: the busy job is killed now (the caller drops its output and restores the
    law's state) and the new one runs; ``"queue"``: the release waits for the busy job
    (one pending bit), and is lost if one is already waiting. ``finish(start_s, exec_s)``
    gives the finish (relative) of a job starting at ``start_s`` (competing tasks:
    :meth:`edcjax.timing.Interference.finish_s`). Output: ``"asap"`` at the finish,
    ``"fixed"`` at max(fixed_delay_s, finish) (later than the fixed instant: *late*).
    A late output is counted when its job is accepted and uncounted if that job is aborted:
    an aborted job is still running (its finish, hence its output, lies after the abort),
    so ``late`` counts exactly the late outputs that are applied or pending at the end, as
    the time-driven loop and the references do (§3).

    Returns (jobs, run, aborted, output_s, overran): whether the update runs (its law
    step and output count), whether the busy job was aborted, its output instant
    (relative), and whether the previous release's job overran (found unfinished now).
    """
    busy = jobs.busy_finish_s > 0
    overran = jobs.prev_ran & busy
    zero = jnp.zeros_like(jobs.busy_finish_s)
    if overrun == "skip":
        run, aborted, start = ~busy, jnp.asarray(False), zero
    elif overrun == "abort":
        run, aborted, start = jnp.asarray(True), busy, zero
    elif overrun == "queue":
        run, aborted = ~(busy & (jobs.busy_start_s > 0)), jnp.asarray(False)
        start = jnp.where(busy, jobs.busy_finish_s, zero)
    else:
        raise ValueError(f"timing.overrun must be 'skip', 'abort' or 'queue', got {overrun!r}")
    f = finish(start, exec_s)
    if policy == "asap":
        out, late = f, jnp.asarray(False)
    elif policy == "fixed":
        out, late = jnp.maximum(fixed_delay_s, f), run & (f > fixed_delay_s)
    else:
        raise ValueError(f"timing.policy must be 'asap' or 'fixed', got {policy!r}")
    # the killed job's output never comes: take back its late count (busy ⇒ not yet output)
    unlate = aborted & jobs.busy_late
    i32 = jnp.int32
    jobs = Jobs(
        busy_finish_s=jnp.where(run, f, jobs.busy_finish_s),
        busy_start_s=jnp.where(run, start, jobs.busy_start_s),
        prev_ran=run,
        overruns=jobs.overruns + overran.astype(i32),
        skipped=jobs.skipped + ((~run) | aborted).astype(i32),
        late=jobs.late + late.astype(i32) - unlate.astype(i32),
        busy_late=jnp.where(run, late, jobs.busy_late))
    return jobs, run, aborted, out, overran


def freeze(good, new, old):
    """``new`` where the update was good, else ``old``, leaf by leaf (a failed scenario's
    state stays at its last good update)."""
    return jax.tree.map(lambda a, b: jnp.where(good, a, b), new, old)
