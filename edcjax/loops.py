"""How a scenario is solved: the loop and the window (the ``solver`` of ``diffeqsolve``).

- :class:`EventDriven`: the paper's controller, updated at every encoder pulse, solved in
  the spatial domain (eq. 3) as a fixed-step scan over pulses (:mod:`edcjax.spatial`).
- :class:`TimeDriven`: the industrial baseline's sampling, updated every T_s, solved in
  the time domain with every pulse located and time-stamped (:mod:`edcjax.timedriven`).
- :class:`TimeDomain`: eq. (1) integrated in time with ``diffrax.diffeqsolve`` (adaptive
  step, a ``diffrax.Event`` root-found at every encoder pulse), the event-driven controller
  at the pulses (``update="pulse"``) or the baseline at its samples (``update="sample"``);
  it starts at rest, so it runs the start-up (:mod:`edcjax.timedomain`, docs/startup.md §3,
  §4). With ``update="sample"`` a speed profile is refused: the baseline runs the start-up
  from standstill, not print modes.

All take the same :class:`~edcjax.scenario.Scenario` and every controller of
:mod:`edcjax.controllers` (the controller contract). A :class:`Window` says how many updates
to run and which of them enter the summary statistics.
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

__all__ = ["EventDriven", "TIME_DOMAIN_SOLVERS", "TimeDomain", "TimeDriven", "Window"]


def _check_fractions(name, lo, hi):
    if not 0.0 < float(lo) < 1.0:
        raise ValueError(f"{name}.min_speed_fraction must be in (0, 1), got {lo}")
    if not float(hi) > 1.0:  # NaN fails too; +inf switches the check off
        raise ValueError(f"{name}.max_speed_fraction must be > 1, got {hi}")


class EventDriven(eqx.Module):
    """Update at every encoder pulse; RK4 in θ with ``substeps`` sub-steps per pulse.

    Attributes:
        substeps: RK4 sub-steps per pulse distance. Up to
            :data:`~edcjax.adjoint.SUBSTEP_UNROLL` (6) they are unrolled into the pulse body;
            above (and with a computational delay, always) each pulse loops over them, so the
            compile time does not grow with S; the values agree to rounding.
        min_speed_fraction: stall threshold, a fraction of ω_r (``Status.STALLED`` below).
        max_speed_fraction: over-speed threshold, a multiple of ω_r (``Status.OVERSPEED``).
        substep_unroll: override of the unroll threshold (tests and benchmarks).
    """

    substeps: int = eqx.field(static=True, default=4)
    min_speed_fraction: float = eqx.field(static=True, default=0.1)
    max_speed_fraction: float = eqx.field(static=True, default=3.0)
    substep_unroll: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if not (isinstance(self.substeps, int | np.integer) and self.substeps >= 1):
            raise ValueError(f"simulation.substeps must be an integer >= 1, got {self.substeps!r}")
        _check_fractions("simulation", self.min_speed_fraction, self.max_speed_fraction)

    name = "event_driven"
    update = "pulse"


class TimeDriven(eqx.Module):
    """Update every ``sample_period_s``; RK4 in t, every pulse located and time-stamped.

    Attributes:
        sample_period_s: T_s (default 4 ms: the paper's 250 Hz). An
            :class:`~edcjax.observer.ObserverPD` must be designed at the same T_s.
        substeps: RK4 sub-steps per sample period (per part of it with a delay).
        pwm_substeps: RK4 sub-steps per piece of a PWM period (switched drive model);
            ``None``: enough for h ≤ L/(4R).
        min_speed_fraction, max_speed_fraction: as for :class:`EventDriven`.
    """

    sample_period_s: float = eqx.field(static=True, default=4e-3)
    substeps: int = eqx.field(static=True, default=8)
    pwm_substeps: int | None = eqx.field(static=True, default=None)
    min_speed_fraction: float = eqx.field(static=True, default=0.1)
    max_speed_fraction: float = eqx.field(static=True, default=3.0)

    def __check_init__(self):
        T = float(self.sample_period_s)
        if not (math.isfinite(T) and T > 0):
            raise ValueError(f"baseline.sample_period_s must be > 0, got {self.sample_period_s}")
        if not (isinstance(self.substeps, int | np.integer) and self.substeps >= 1):
            raise ValueError(f"baseline.substeps must be an integer >= 1, got {self.substeps!r}")
        if self.pwm_substeps is not None and not int(self.pwm_substeps) >= 1:
            raise ValueError(f"drive.pwm_substeps must be >= 1, got {self.pwm_substeps}")
        _check_fractions("simulation", self.min_speed_fraction, self.max_speed_fraction)

    name = "time_driven"
    update = "sample"


def _ceil(x: float) -> int:  # 5.0 / 0.004 must give 1250, not 1251
    return math.ceil(x - 1e-9)


class Window(eqx.Module):
    """Which updates to run: ``settle_updates`` of settling, then ``print_updates`` whose
    position errors enter the summary (the printing window). Updates are pulses for
    :class:`EventDriven` and samples for :class:`TimeDriven`.

    :meth:`from_seconds` gives the window in seconds instead; it is turned into updates
    for the loop and the scenario (:meth:`updates`) at the reference speed (the fastest
    of a batch, so that every scenario is covered for at least ``print_s``). With a
    :class:`~edcjax.profiles.SpeedProfile` the pulses are counted along the profile: up to
    θ_r(settle_s + print_s) = ``angle_at(settle_s + print_s)`` (docs/startup.md §1), the
    settling ones up to θ_r(settle_s), the largest of a batch.

    Example:
        >>> Window(print_updates=50, settle_updates=150).updates(EventDriven())
        (200, 150)
    """

    print_updates: int | None = eqx.field(static=True, default=None)
    settle_updates: int = eqx.field(static=True, default=0)
    print_s: float | None = eqx.field(static=True, default=None)
    settle_s: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if self.print_updates is None and self.print_s is None:
            raise ValueError("Window needs print_updates or print_s (Window.from_seconds)")
        if self.print_updates is not None:
            if not (isinstance(self.print_updates, int | np.integer) and self.print_updates >= 1):
                raise ValueError(f"window.print_updates must be an integer >= 1, got "
                                 f"{self.print_updates!r}")
            if not (isinstance(self.settle_updates, int | np.integer) and self.settle_updates >= 0):
                raise ValueError(f"window.settle_updates must be an integer >= 0, got "
                                 f"{self.settle_updates!r}")
        else:
            for name in ("print_s", "settle_s"):
                v = float(getattr(self, name))
                if not (math.isfinite(v) and (v > 0 if name == "print_s" else v >= 0)):
                    raise ValueError(f"window.{name} must be {'> 0' if name == 'print_s' else '>= 0'}, "
                                     f"got {v}")

    @classmethod
    def from_seconds(cls, print_s: float, settle_s: float = 0.0) -> Window:
        """``settle_s`` of settling, then a printing window of ``print_s`` [s]; turned into
        updates by :meth:`updates` (pulses at the fastest reference speed of a batch, or
        samples at T_s), rounding up."""
        return cls(print_s=float(print_s), settle_s=float(settle_s))

    @classmethod
    def of(cls, n_updates: int, settle_updates: int = 0) -> Window:
        """The window of ``n_updates`` in all, the first ``settle_updates`` settling."""
        n, s = int(n_updates), int(settle_updates)
        if not 0 <= s < n:
            raise ValueError(f"window: settle_updates must be in [0, n_updates = {n}), got {s}")
        return cls(print_updates=n - s, settle_updates=s)

    def updates(self, loop, scenario=None) -> tuple[int, int]:
        """(n_updates, settle_updates) for ``loop`` (and ``scenario``, for seconds)."""
        if self.print_updates is not None:
            return self.settle_updates + self.print_updates, self.settle_updates
        if isinstance(loop, TimeDriven) or getattr(loop, "update", None) == "sample":
            T = float(loop.sample_period_s)
            settle = _ceil(self.settle_s / T)
            return settle + _ceil(self.print_s / T), settle
        if scenario is None:
            raise ValueError("Window.from_seconds with EventDriven needs the scenario (its speed)")
        from .profiles import SpeedProfile  # lazy: edcjax.loops imports no JAX module at load

        if isinstance(scenario.reference, SpeedProfile):
            return _profile_pulses(scenario, self.settle_s, self.print_s)
        try:
            speed = float(np.max(np.asarray(scenario.reference.speed_rad_s, dtype=float)))
        except Exception as err:  # a tracer
            raise ValueError("Window.from_seconds needs concrete speeds; resolve it outside "
                             "jit with Window.of(*window.updates(loop, scenario))") from err
        rate = speed * scenario.encoder.ppr / (2 * math.pi)
        settle = _ceil(self.settle_s * rate)
        return settle + _ceil(self.print_s * rate), settle


def _profile_pulses(scenario, settle_s: float, print_s: float) -> tuple[int, int]:
    """(n_pulses, settle_pulses) along a speed profile: the pulses up to the angles the
    reference reaches at settle_s + print_s and at settle_s (host-side; the largest of a
    batch, whose leaves have leading batch axes: angle_at broadcasts over them)."""
    import jax
    import jax.numpy as jnp

    profile = scenario.reference
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(profile)):
        raise ValueError("Window.from_seconds needs concrete speeds; resolve it outside "
                         "jit with Window.of(*window.updates(loop, scenario))")
    batch = scenario.batch_shape
    t = jnp.asarray([settle_s, settle_s + print_s], dtype=jnp.result_type(profile.speeds_rad_s))
    # (2, *batch): angle_at broadcasts over the batch axes of the leaves.
    t = jnp.broadcast_to(t.reshape((2,) + (1,) * len(batch)), (2,) + batch)
    theta = np.asarray(jax.device_get(_angle_at_jit()(profile, t)), dtype=float)
    theta = theta.reshape(2, -1).max(axis=1)
    per_rad = scenario.encoder.ppr / (2 * math.pi)
    settle, total = _ceil(theta[0] * per_rad), _ceil(theta[1] * per_rad)
    return max(total, settle + 1), settle


_ANGLE_AT = []


def _angle_at_jit():
    """angle_at compiled once per profile structure (eagerly, its ops compile one by one: 5 s)."""
    if not _ANGLE_AT:
        import jax

        _ANGLE_AT.append(jax.jit(lambda profile, t: profile.angle_at(t)))
    return _ANGLE_AT[0]


TIME_DOMAIN_SOLVERS = ("tsit5", "dopri5", "kvaerno5")
"""The diffrax solvers :class:`TimeDomain` offers (docs/startup.md §3)."""


class TimeDomain(eqx.Module):
    """Eq. (1) integrated in *time* by ``diffrax.diffeqsolve`` with an adaptive step and an
    event at every encoder pulse (docs/startup.md §3; solved by :mod:`edcjax.timedomain`).

    y = (θ, ω) or (θ, ω, i), absolute, so that it also starts from standstill (§4), where
    the spatial form (eq. 3) divides by ω = 0. One loop iteration is one ``diffeqsolve``
    from the current instant to the earliest of the next pulse (a ``diffrax.Event`` on
    θ − θ_next, root-found with optimistix Newton) and the next scheduled instant.

    Attributes:
        update: ``"pulse"``: the event-driven controller at every pulse (§2's law);
            ``"sample"``: the time-driven baseline, stepping every ``sample_period_s``.
        sample_period_s: T_s of ``update="sample"`` (default 4 ms, the paper's 250 Hz).
        solver: ``"tsit5"`` (explicit 5th order, the default), ``"dopri5"`` or
            ``"kvaerno5"`` (implicit, L-stable: the third-order plant with L/R far below a
            pulse period is stiff).
        rtol, atol: the PID step-size controller's tolerances (per segment).
        max_steps: the most solver steps of one segment (between two events).
        min_speed_fraction, max_speed_fraction: stall and over-speed thresholds, as for
            :class:`EventDriven` (a segment that reaches no pulse within
            Δθ / (min_speed_fraction · ω_r) is a stall).
    """

    update: str = eqx.field(static=True, default="pulse")
    sample_period_s: float = eqx.field(static=True, default=4e-3)
    solver: str = eqx.field(static=True, default="tsit5")
    rtol: float = eqx.field(static=True, default=1e-10)
    atol: float = eqx.field(static=True, default=1e-12)
    max_steps: int = eqx.field(static=True, default=4096)
    min_speed_fraction: float = eqx.field(static=True, default=0.1)
    max_speed_fraction: float = eqx.field(static=True, default=3.0)

    def __check_init__(self):
        if self.update not in ("pulse", "sample"):
            raise ValueError(f"time_domain.update must be 'pulse' or 'sample', got {self.update!r}")
        if self.solver not in TIME_DOMAIN_SOLVERS:
            raise ValueError(f"time_domain.solver must be one of {TIME_DOMAIN_SOLVERS}, got "
                             f"{self.solver!r}")
        T = float(self.sample_period_s)
        if not (math.isfinite(T) and T > 0):
            raise ValueError(f"time_domain.sample_period_s must be > 0, got {self.sample_period_s}")
        for name in ("rtol", "atol"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"time_domain.{name} must be > 0, got {v}")
        if not (isinstance(self.max_steps, int | np.integer) and self.max_steps >= 16):
            raise ValueError(f"time_domain.max_steps must be an integer >= 16, got "
                             f"{self.max_steps!r}")
        _check_fractions("time_domain", self.min_speed_fraction, self.max_speed_fraction)

    name = "time_domain"
