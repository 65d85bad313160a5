"""The parts of a loop's state both loops share: window statistics and failure as data.

Each loop carries a NamedTuple of named fields (:class:`~edcjax.spatial.EDCState`,
:class:`~edcjax.timedriven.TimeDrivenState`); these are the fields and updates they have
in common, written once:

- :class:`WindowStats`: running sums and extremes of the position error over the printing
  window, and the voltage extremes and saturation count;
- :func:`check_update`: the status of an update (stall, over-speed, non-finite state) and
  the mask that freezes a failed scenario at its last good update, so that its neighbours
  in a vmapped batch are untouched and no NaN reaches an aggregate.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .status import Status

__all__ = ["WindowStats", "check_update", "freeze", "initial_status"]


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
    return jnp.where(ok, Status.OK, Status.INVALID).astype(jnp.int32)


def freeze(good, new, old):
    """``new`` where the update was good, else ``old``, leaf by leaf (a failed scenario's
    state stays at its last good update)."""
    return jax.tree.map(lambda a, b: jnp.where(good, a, b), new, old)
