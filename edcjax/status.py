"""Failure as data: status codes carried per scenario (in the style of diffrax's RESULTS).

A scenario that fails is frozen inside the scan carry and keeps its status; it never
raises inside a batch and never turns an aggregate into NaN.
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["Status", "status_message"]


class Status(enum.IntEnum):
    OK = 0
    STALLED = 1
    NONFINITE = 2
    OVERSPEED = 3
    INVALID = 4
    NOT_REACHED = 5

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.OK: "ok",
    Status.STALLED: (
        "stalled: the speed fell below simulation.min_speed_fraction × ω_r (or reversed); "
        "the spatial model needs ω > 0, so the state was frozen at the last good pulse"
    ),
    Status.NONFINITE: "non-finite state (NaN or inf); the state was frozen at the last good pulse",
    Status.OVERSPEED: (
        "over-speed: the speed rose above simulation.max_speed_fraction × ω_r (a runaway the "
        "controller did not hold); the state was frozen at the last good pulse"
    ),
    Status.INVALID: (
        "invalid scenario: a leaf traced under jit/grad (delay, voltage limit, inductance, "
        "timer resolution, speed) is outside its valid range; nothing was simulated"
    ),
    Status.NOT_REACHED: (
        "start-up incomplete: the motor's speed never reached the target band (within 1 % of "
        "ω_*), or the run has no pulse in the printing window (e.g. the supply "
        "limit is too low for the target speed); the metrics cover the run as it went "
        "(docs/startup.md §4)"
    ),
}


def status_message(code) -> str | np.ndarray:
    """Readable reason for a status code, or an array of reasons for an array of codes."""
    codes = np.asarray(code)
    if codes.ndim == 0:
        return Status(int(codes)).message
    return np.array([Status(int(c)).message for c in codes.ravel()]).reshape(codes.shape)
