"""Calibration: scale a disturbance until the event-driven deviation reaches a target.

The paper describes the printer's disturbances only qualitatively (section 4: a mean load,
sheets entering and leaving the nip at 80 pages/min, a component at 8.0e-3 rad⁻¹) and gives
no torque magnitudes. What it does give is the result: a deviation max |e_θ − mean e_θ| over
the printing window of about 0.15 rad for both controllers, inside the 0.25 rad spec
(section 2). Calibrating means choosing the magnitudes from that result:
:func:`calibrate_scale` multiplies the torque of one part of the configured scenario (the
sheets, the sines, or both) by the factor s at which the event-driven loop
(:func:`edcjax.simulate`) deviates by the target. The time-driven baseline then runs on the
same calibrated disturbance (:func:`scaled_disturbance`) with its own gains, so its
deviation is a result of the comparison, not an input to it.

Example:
    >>> from edcjax import Disturbance
    >>> d = Disturbance.build(sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8e-3)])
    >>> round(float(scaled_disturbance(d, 2.0, "sines").sines.amplitude_Nm[0]), 6)
    0.001
"""

from __future__ import annotations

import math

from .config import ConfigError

__all__ = ["SCALE_CHOICES", "calibrate_scale", "scaled_disturbance"]

SCALE_CHOICES = ("sheets", "sines", "all")
"""Which torques the factor multiplies: the sheet torques, the sine amplitudes, or both."""


def scaled_disturbance(disturbance, scale, which: str = "sheets"):
    """The disturbance with the sheet torques and/or sine amplitudes multiplied by ``scale``.

    ``which`` is one of :data:`SCALE_CHOICES`; the mean load is never scaled.
    """
    import equinox as eqx

    if which in ("sheets", "all"):
        disturbance = eqx.tree_at(
            lambda d: d.sheets.torque_Nm, disturbance, disturbance.sheets.torque_Nm * scale
        )
    if which in ("sines", "all"):
        disturbance = eqx.tree_at(
            lambda d: d.sines.amplitude_Nm, disturbance, disturbance.sines.amplitude_Nm * scale
        )
    return disturbance


def calibrate_scale(
    scenario,
    loop=None,
    window=None,
    *,
    target_deviation_rad: float,
    which: str = "sheets",
    tolerance_rad: float = 1e-4,
    max_iterations: int = 60,
) -> dict:
    """Bisect the factor on the ``which`` torques so the event-driven deviation hits the target.

    ``scenario`` is simulated with ``loop`` (default :class:`~edcjax.loops.EventDriven`)
    over ``window`` (:class:`~edcjax.loops.Window`) by :func:`edcjax.simulate`, with its
    disturbance scaled (:func:`scaled_disturbance`).

    The deviation is a continuous function of the factor s with dev(0) < target (checked);
    the upper end of the bracket is doubled from s = 1 until dev > target. A run that fails
    (non-zero status) counts as an infinite deviation. Returns a dict with ``scale``,
    ``deviation_rad``, ``iterations`` (simulations run) and ``deviation_unscaled_rad``.

    Raises :class:`~edcjax.config.ConfigError` naming ``calibration.target_deviation_rad``
    if the target cannot be reached by scaling the ``which`` torques.
    """
    from .result import SaveAt
    from .simulation import simulate

    if window is None:
        raise ValueError("calibrate_scale: a window is required (edcjax.Window)")
    base = scenario.disturbance

    def deviation(s):
        sc = scenario.replace(disturbance=scaled_disturbance(base, s, which))
        res = simulate(sc, loop, window, saveat=SaveAt(trace=False))
        if int(res.summary.status) != 0:
            return math.inf
        return float(res.summary.deviation_rad)

    dev1 = deviation(1.0)
    dev0 = deviation(0.0)
    if not dev0 < target_deviation_rad:
        raise ConfigError(
            "calibration.target_deviation_rad",
            f"the disturbance without its {which} already deviates by {dev0:.4g} rad ≥ the target "
            f"{target_deviation_rad:g}; scaling the {which} cannot reach it",
        )
    lo, hi, dev_hi = 0.0, 1.0, dev1
    iterations = 2
    while dev_hi < target_deviation_rad:
        lo, hi = hi, 2.0 * hi
        dev_hi = deviation(hi)
        iterations += 1
        if hi > 1e6:
            raise ConfigError("calibration.target_deviation_rad",
                              f"not reached by scaling the {which} up to 1e6")
    s, dev = hi, dev_hi
    while abs(dev - target_deviation_rad) > tolerance_rad and iterations < max_iterations:
        s = 0.5 * (lo + hi)
        dev = deviation(s)
        iterations += 1
        if dev < target_deviation_rad:
            lo = s
        else:
            hi = s
    return {"scale": s, "deviation_rad": dev, "iterations": iterations,
            "deviation_unscaled_rad": dev1}
