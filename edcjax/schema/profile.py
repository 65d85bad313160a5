"""The geometry of a speed profile ω_r(θ) in plain Python (docs/startup.md §1), for the checks
and the windows that run before JAX is imported.

A ``[reference]`` spec table with ``speeds_rad_s`` (the normalised table of
:meth:`edcjax.schema.scenario.Reference.spec`) is a profile: speeds ω_0 … ω_m, ramp i
(i = 1 … m) from ω_(i−1) to ω_i starting at the angle a_i with the length Θ_i, and
``shape`` S: ω_r(θ)² = ω_0² + Σ_i (ω_i² − ω_(i−1)²)·S(x_i), x_i = clip((θ − a_i)/Θ_i, 0, 1),
S(x) = x (``"linear"``, the trapezoid) or 3x² − 2x³ (``"s_curve"``). The ramps are given by
their start angles (``ramp_start_rad``) or by the hold times before them (``hold_s``: hold
ω_(i−1) for hold_s[i] seconds, so a_i = a_(i−1) + Θ_(i−1) + ω_(i−1)·hold_s[i]), and by their
lengths (``ramp_rad``) or durations (``ramp_s``: Θ_i = (ω_(i−1) + ω_i)·T_i/2 for the
trapezoid, T_i / ∫₀¹ dx/ω_r(x) for the S-curve, Gauss–Legendre).

This is the schema's own code (:mod:`edcjax.profiles` is the JAX one, traced and
differentiable): the window of a config in seconds (:func:`angle_at`: the angle the
reference covers in settle_s + print_s) and the overlap checks need the geometry before
anything is compiled. Pure Python and numpy.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["GAUSS_NODES", "angle_at", "final_speed", "geometry", "is_profile", "max_speed", "min_speed",
           "ramp_length_rad", "reference_speeds", "time_at"]

GAUSS_NODES = 16
"""Gauss–Legendre nodes of the S-curve integrals ∫ dx/ω_r(x): ω_r is smooth and bounded away
from 0 on a ramp between two positive speeds, so 16 nodes are exact to rounding for the
windows' purpose (a pulse count, rounded up)."""

_X, _W = np.polynomial.legendre.leggauss(GAUSS_NODES)


def is_profile(reference: dict) -> bool:
    """Whether a ``reference`` table (config or spec) is a speed profile (``speeds_rad_s``)."""
    return isinstance(reference, dict) and reference.get("speeds_rad_s") is not None


def reference_speeds(reference: dict) -> list[float]:
    """The speeds of a ``reference`` spec table: ω_0 … ω_m of a profile, [ω_r] of a constant."""
    if is_profile(reference):
        return [float(w) for w in reference["speeds_rad_s"]]
    return [float(reference["speed_rad_s"])]


def final_speed(reference: dict) -> float:
    """ω_m, the speed held to the end (what ``SpeedProfile.speed_rad_s`` returns)."""
    return reference_speeds(reference)[-1]


def max_speed(reference: dict) -> float:
    """The highest speed of the reference (a profile's ω_r is monotone on every ramp, so its
    extremes are among ω_0 … ω_m)."""
    return max(reference_speeds(reference))


def min_speed(reference: dict) -> float:
    """The lowest speed of the reference (0 for a start from standstill)."""
    return min(reference_speeds(reference))


def _s(x, shape: str):
    return x if shape == "linear" else x * x * (3.0 - 2.0 * x)


def _ramp_speed(wa: float, wb: float, x, shape: str):
    """ω_r at the fraction x of a ramp from wa to wb."""
    return np.sqrt(np.maximum(wa * wa + (wb * wb - wa * wa) * _s(np.asarray(x, float), shape), 0.0))


def _ramp_time_per_length(wa: float, wb: float, x1: float, x2: float, shape: str) -> float:
    """∫_{x1}^{x2} dx / ω_r(x) over a part of one ramp [s/rad of ramp length]."""
    if x2 <= x1:
        return 0.0
    if shape == "linear":
        # ω² linear in x: the mean speed of a constant acceleration (exact, finite from rest).
        v1, v2 = float(_ramp_speed(wa, wb, x1, shape)), float(_ramp_speed(wa, wb, x2, shape))
        return 2.0 * (x2 - x1) / (v1 + v2)
    x = 0.5 * (x2 - x1) * _X + 0.5 * (x1 + x2)
    return float(0.5 * (x2 - x1) * np.sum(_W / _ramp_speed(wa, wb, x, shape)))


def ramp_length_rad(wa: float, wb: float, duration_s: float, shape: str) -> float:
    """Θ of a ramp from wa to wb that takes ``duration_s`` (docs/startup.md §1): the
    trapezoid's (wa + wb)·T/2, the S-curve's T / ∫₀¹ dx/ω_r(x). An S-curve from standstill
    (wa = 0) takes forever (ω_r ∝ x near x = 0, ∫ dx/x diverges): ``inf``."""
    if shape == "linear":
        return 0.5 * (wa + wb) * duration_s
    if wa <= 0.0 or wb <= 0.0:
        return math.inf
    return duration_s / _ramp_time_per_length(wa, wb, 0.0, 1.0, shape)


def geometry(reference: dict) -> tuple[list[float], list[float], list[float], str]:
    """(speeds ω_0 … ω_m, ramp starts a_1 … a_m [rad], ramp lengths Θ_1 … Θ_m [rad], shape) of
    a profile's spec table (``hold_s``/``ramp_start_rad``, ``ramp_s``/``ramp_rad``; absent
    holds are zeros)."""
    w = reference_speeds(reference)
    shape = reference.get("shape") or "linear"
    m = len(w) - 1
    if reference.get("ramp_rad") is not None:
        lengths = [float(v) for v in reference["ramp_rad"]]
    elif reference.get("ramp_s") is not None:
        lengths = [ramp_length_rad(w[i], w[i + 1], float(reference["ramp_s"][i]), shape) for i in range(m)]
    else:
        lengths = [0.0] * m
    if reference.get("ramp_start_rad") is not None:
        starts = [float(v) for v in reference["ramp_start_rad"]]
    else:
        hold = [float(v) for v in (reference.get("hold_s") or [0.0] * m)]
        starts, pos = [], 0.0
        for i in range(m):
            # A hold at standstill covers no angle (and is refused by the schema).
            pos += w[i] * hold[i]
            starts.append(pos)
            pos += lengths[i]
    return w, starts, lengths, shape


def time_at(reference: dict, theta_rad: float) -> float:
    """t_r(θ) = ∫₀^θ dφ/ω_r(φ) [s], a sum over the holds and ramps (docs/startup.md §1)."""
    w, starts, lengths, shape = geometry(reference)
    theta = float(theta_rad)
    t, pos = 0.0, 0.0
    for i in range(len(starts)):
        a, L = starts[i], lengths[i]
        end = min(theta, a)
        if end > pos:
            t += (end - pos) / w[i] if w[i] > 0 else math.inf
        if theta <= a:
            return t
        x2 = min(1.0, (theta - a) / L)
        t += L * _ramp_time_per_length(w[i], w[i + 1], 0.0, x2, shape)
        pos = a + L
        if theta <= pos:
            return t
    if theta > pos:
        t += (theta - pos) / w[-1] if w[-1] > 0 else math.inf
    return t


def angle_at(reference: dict, time_s: float) -> float:
    """θ_r(t), the angle the reference covers in ``time_s`` (the inverse of :func:`time_at`,
    by bisection: monotone, and only needed to count the pulses of a window)."""
    t = float(time_s)
    if t <= 0.0:
        return 0.0
    hi = max(1.0, max_speed(reference) * t)
    while time_at(reference, hi) < t:
        hi *= 2.0
    lo = 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if time_at(reference, mid) < t:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)
