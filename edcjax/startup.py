"""Start-up from standstill (docs/startup.md §4, config keys §5).

- :class:`StartUp`: how the motor is started (strategy, first pulse, speed estimate,
  open-loop ramp, hand-over to the spatial loop, settling time before printing).
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

__all__ = ["StartUp"]

STRATEGIES = ("edc", "ramp")
SPEED_ESTIMATES = ("accel", "period")


def _real(key, value):
    """A real number (not a bool), as a float; one-line ValueError naming ``startup.<key>``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"startup.{key} must be a number, got {value!r}")
    return float(value)


class StartUp(eqx.Module):
    """The start-up from standstill, docs/startup.md §4 (config table ``[startup]``, §5).

    At t = 0: θ = 0, ω = 0, i = 0, u = 0. Every field is static (a Python value): they
    choose the structure of the run (which strategy, how many open-loop pulses, when the
    spatial loop takes over), not a differentiable parameter.

    Attributes:
        strategy: ``"edc"``: the event-driven controller from the first pulse, tracking the
            scenario's profile from standstill (before the first pulse u = K_a a_r(0),
            clipped); ``"ramp"``: an open-loop voltage ramp u(t) = min(ramp_V_per_s · t,
            limit) until pulse ``open_loop_pulses``, then the event-driven controller on a
            linear ramp from ω̂ there to ω_* at the profile's acceleration, anchored there.
        first_pulse_fraction: f in (0, 1]: pulse 1 at f·Δθ, pulse k at (k − 1 + f)·Δθ.
            1 (default) is the worst case, a whole pulse distance.
        speed_estimate: ω̂_k from the pulse stamps: ``"accel"`` (default; the parabola
            through the last three pulses, the rest state counting as a pulse) or
            ``"period"`` (Δθ_k / T_k).
        ramp_V_per_s: slope of the open-loop ramp, > 0 (``"ramp"`` only).
        open_loop_pulses: pulse at which the controller starts, an integer ≥ 2 (the
            estimate needs two intervals; ``"ramp"`` only).
        handover_fraction: hand over to the spatial loop at the first pulse (≥ 3) with
            true ω ≥ handover_fraction · ω_*; > 0, ``math.inf``: never (the whole window in
            the time domain, the reference check of the hand-over).
        settle_s: printing starts settle_s ≥ 0 after the reference reaches ω_*.
    """

    strategy: str = eqx.field(static=True, default="edc")
    first_pulse_fraction: float = eqx.field(static=True, default=1.0)
    speed_estimate: str = eqx.field(static=True, default="accel")
    ramp_V_per_s: float = eqx.field(static=True, default=200.0)
    open_loop_pulses: int = eqx.field(static=True, default=2)
    handover_fraction: float = eqx.field(static=True, default=0.5)
    settle_s: float = eqx.field(static=True, default=0.2)

    def __check_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"startup.strategy must be one of {', '.join(STRATEGIES)}, "
                             f"got {self.strategy!r}")
        if self.speed_estimate not in SPEED_ESTIMATES:
            raise ValueError(f"startup.speed_estimate must be one of "
                             f"{', '.join(SPEED_ESTIMATES)}, got {self.speed_estimate!r}")
        f = _real("first_pulse_fraction", self.first_pulse_fraction)
        if not 0.0 < f <= 1.0:  # NaN fails too
            raise ValueError(f"startup.first_pulse_fraction must be in (0, 1], got {f}")
        r = _real("ramp_V_per_s", self.ramp_V_per_s)
        if not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"startup.ramp_V_per_s must be a finite number > 0, got {r}")
        n = self.open_loop_pulses
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
            raise ValueError(f"startup.open_loop_pulses must be an integer >= 2, got {n!r}")
        h = _real("handover_fraction", self.handover_fraction)
        if not h > 0.0:  # inf allowed: no hand-over; NaN fails
            raise ValueError(f"startup.handover_fraction must be > 0 (inf: no hand-over), got {h}")
        s = _real("settle_s", self.settle_s)
        if not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"startup.settle_s must be a finite number >= 0, got {s}")

    @property
    def hands_over(self) -> bool:
        """Whether the spatial loop takes over (``handover_fraction`` finite)."""
        return math.isfinite(float(self.handover_fraction))
