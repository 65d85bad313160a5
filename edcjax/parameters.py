"""Which parameters of a scenario the tuner and the worst-case search may move.

Plain data, no JAX: the configs of ``kind = "tune"`` and ``"worstcase"`` are validated
against these names before anything heavy is imported (:mod:`edcjax.tuning` uses them).
"""

from __future__ import annotations

__all__ = ["FAMILIES", "GRADIENT_COST", "NON_DIFFERENTIABLE"]

FAMILIES: dict[str, dict[str, bool]] = {
    "Hc2": {"kp": True, "kd": True, "gain_exponent": False, "kd_exponent": False},
    "table": {"kp": True, "kd_knots": True, "gain_exponent": False, "kd_exponent": False},
    "baseline": {"observer_position_gain": True, "observer_velocity_gain_per_s": True,
                 "kp_V_per_rad": True, "kd_V_s_per_rad": True},
}
"""Family → {parameter: optimised in log space (positive gain)}."""

NON_DIFFERENTIABLE = ("ppr", "substeps", "sample_period_s", "error_time_unit_s",
                      "schedule_speed_unit_rad_s", "sign", "speed_knots_rad_s", "realisation",
                      "n_pulses", "timer_resolution_s")
"""Static / integer settings that cannot be tuned by gradient."""

GRADIENT_COST = 5.0
"""A gradient of the loss with respect to these parameters costs about this many forward
passes (4.0× measured for the discrete adjoint, 6× for JAX's reverse mode; README,
Benchmarks): the budgets of ``kind = "tune"`` and ``"worstcase"`` count each step at it."""
