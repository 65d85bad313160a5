"""Hypothesis strategies from physical ranges, shared by the property tests.

Torques are exactly 0 or log-uniform magnitudes (never 1e-300 N·m or subnormal), angles
are bounded floats without subnormals: what a test draws never depends on which examples
a hypothesis version happens to generate.
"""

import math
import operator

from hypothesis import strategies as st

__all__ = ["angle", "log_uniform", "torque"]


def log_uniform(lo, hi):
    """Magnitudes spread evenly over the decades lo … hi (0 < lo < hi)."""

    # A named function, not a lambda: old hypothesis versions read a lambda's source to
    # describe it, which fails when the file changed since import.
    def power_of_ten(e):
        return min(hi, max(lo, 10.0**e))

    return st.floats(math.log10(lo), math.log10(hi)).map(power_of_ten)


def torque(lo, hi):
    """A torque in [lo, hi] N·m (lo ≤ 0 < hi): exactly 0 (this disturbance off), or a
    magnitude log-uniform over 1e-6 N·m (a thousandth of the paper's 1e-3 N·m load) … the
    bound, of either sign where lo < 0. Never 1e-300 N·m or subnormal: no physical torque."""
    pos = log_uniform(1e-6, hi)
    if lo >= 0.0:
        return st.one_of(st.just(0.0), pos)
    return st.one_of(st.just(0.0), pos, log_uniform(1e-6, -lo).map(operator.neg))


def angle(lo, hi):
    """A position or phase in rad: a plain bounded float, never subnormal (any value near 0
    is as valid as 0 itself, and the tolerances are absolute)."""
    return st.floats(lo, hi, allow_subnormal=False)
