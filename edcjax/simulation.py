"""One entry point: ``simulate(scenario, loop, window)``, in the shape of ``diffeqsolve``.

What varies is data (the :class:`~edcjax.scenario.Scenario`, a pytree); how it is solved
is an argument (the loop, :mod:`edcjax.loops`); what is kept is ``saveat``. The same
scenario runs through both loops (and the diffrax time-domain loop, docs/startup.md §3)::

    result = simulate(scenario, EventDriven(substeps=4), Window.from_seconds(print_s=5, settle_s=2))
    result = simulate(scenario, TimeDriven(sample_period_s=4e-3), window)
    result.to_pandas()            # the summary; result.to_pandas("trace", scenario=0)

:func:`simulate` is pure: under ``jax.jit``, ``jax.vmap`` and ``jax.grad`` it is one
traced program. A batch (leaves with a leading axis, :func:`~edcjax.scenario.stack`) is
vmapped inside it. The checks of values (a delay shorter than the update period, an
integrator that resolves L/R, …) run on the host when the values are concrete and are
skipped when they are traced; the structural checks always run.

:func:`simulate_batch` is the host helper for large batches: it cuts the batch into
cache-sized blocks on a CPU and shards each block over the local devices
(:mod:`edcjax.sharding`). The Monte Carlo sweep uses it too.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import loops as _loops
from .adjoint import ADJOINTS
from .loops import EventDriven, TimeDriven, Window
from .observer import ObserverPD
from .result import Result, SaveAt
from .scenario import ConstantSpeed, Scenario, _concrete
from .sharding import cpu_block_size, shard_batch
from .spatial import event_driven
from .spatial_profile import event_driven_profile, uses_profile_loop
from .timedriven import time_driven

__all__ = ["simulate", "simulate_batch", "check_scenario"]

Loop = EventDriven | TimeDriven


def _is_time_domain(loop) -> bool:
    """``loop`` is an :class:`edcjax.loops.TimeDomain` (docs/startup.md §3; the class is
    looked up at call time, so this module does not need it to exist)."""
    cls = getattr(_loops, "TimeDomain", None)
    return cls is not None and isinstance(loop, cls)


def _check_profile(scenario: Scenario, loop: EventDriven) -> EventDriven:
    """The event-driven loop with a speed profile or ``schedule_on="measured"``
    (:mod:`edcjax.spatial_profile`, docs/startup.md §2): what it does not model is refused,
    one line, before anything is compiled."""
    enc, act, plant = scenario.encoder, scenario.actuator, scenario.plant
    why = ("is not modelled by the event-driven loop with a speed profile or "
           "schedule_on = 'measured' (docs/startup.md §2)")
    for name, value in (("actuator.timing", getattr(act, "timing", None)),
                        ("encoder.faults", getattr(enc, "faults", None)),
                        ("encoder.clock_drift_ppm", getattr(enc, "clock_drift_ppm", None)),
                        ("encoder.timer_wrap_s", getattr(enc, "timer_wrap_s", None)),
                        ("encoder.slot_errors_rad", enc.slot_errors_rad)):
        if value is not None:
            raise ValueError(f"{name} {why}")
    ref = scenario.reference
    speeds = _concrete(ref.speed_rad_s if isinstance(ref, ConstantSpeed) else ref.speeds_rad_s)
    dth = 2.0 * math.pi / enc.ppr
    if speeds is not None:
        if not float(np.min(speeds)) > 0.0:
            raise ValueError(
                "reference.speeds_rad_s: a speed of 0 (standstill) is modelled by the start-up "
                "only (edcjax.simulate_startup): the spatial loop divides by ω_r")
        delay = _max(act.delay_s)
        period = dth / float(np.max(speeds))
        if delay is not None and delay >= period:
            raise ValueError(
                f"actuator.delay_s = {delay:g} s is not shorter than the shortest pulse period "
                f"{period:g} s (at the profile's highest speed); delays beyond one pulse period "
                "are not modelled by the EventDriven loop")
        L, R = _min(plant.inductance_H), _max(plant.motor.resistance_ohm)
        if L is not None and R is not None:
            stiff = (dth / loop.substeps) * R / (L * 0.5 * float(np.min(speeds)))
            if stiff > 2.5:
                need = int(np.ceil(loop.substeps * stiff / 2.5))
                raise ValueError(
                    f"substeps = {loop.substeps} is too few for the electrical time constant "
                    f"L/R at the profile's lowest speed: explicit RK4 needs h·R/(L·ω) ≤ 2.5; "
                    f"use substeps >= {need}")
    return loop


def _check_time_domain(scenario: Scenario, loop):
    """What the diffrax time-domain loop does not model (docs/startup.md §3):
    :func:`edcjax.timedomain.check_time_domain`'s refusals, and standstill (simulate runs
    from a moving state; the start-up from rest is :func:`edcjax.startup.startup`)."""
    from .timedomain import check_time_domain  # lazy: diffrax is imported only when used

    check_time_domain(scenario, loop)
    ref = scenario.reference
    speeds = _concrete(ref.speed_rad_s if isinstance(ref, ConstantSpeed) else ref.speeds_rad_s)
    if speeds is not None and not float(np.min(speeds)) > 0.0:
        raise ValueError("reference.speeds_rad_s: a speed of 0 (standstill) is the start-up's "
                         "(edcjax.simulate_startup), not simulate's")
    return loop


def _max(x) -> float | None:
    v = _concrete(x)
    return None if v is None else float(np.max(v))


def _min(x) -> float | None:
    v = _concrete(x)
    return None if v is None else float(np.min(v))


def check_scenario(scenario: Scenario, loop: Loop) -> Loop:
    """Check that ``loop`` can solve ``scenario``; one-line ``ValueError`` naming the key.

    Returns the loop with defaults that depend on the scenario filled in (the switched
    PWM model's sub-steps). Concrete values are checked; traced ones are skipped.
    """
    enc, act, plant = scenario.encoder, scenario.actuator, scenario.plant
    ppr = enc.ppr
    dth = 2.0 * math.pi / ppr
    w_max = _max(scenario.reference.speed_rad_s)
    if _is_time_domain(loop):
        return _check_time_domain(scenario, loop)
    if isinstance(loop, TimeDriven) and not isinstance(scenario.reference, ConstantSpeed):
        raise ValueError("reference: a speed profile is not modelled by the TimeDriven loop; "
                         "use the TimeDomain loop (edcjax.TimeDomain, docs/startup.md §3)")
    if isinstance(loop, TimeDriven) and getattr(scenario.controller, "schedule_on",
                                                "reference") == "measured":
        raise ValueError("controller.schedule_on = 'measured' is not modelled by the TimeDriven "
                         "loop; use EventDriven or TimeDomain (docs/startup.md §2)")
    if isinstance(loop, EventDriven):
        if act.drive is not None:
            raise ValueError("actuator.drive (the PWM amplifier) is modelled by the TimeDriven "
                             "loop only; use voltage_limit_V for the supply limit")
        if enc.counts_missed_pulses:
            raise ValueError("encoder missed pulses are modelled by the TimeDriven loop only")
        if uses_profile_loop(scenario):
            return _check_profile(scenario, loop)
        w = _concrete(scenario.reference.speed_rad_s)
        _check_timing(scenario, None if w is None else float(np.min(2.0 * np.pi / (ppr * w))),
                      "the pulse period 2π/(PPR·ω_r) at the highest speed", "pulse periods")
        speeds, delay = _concrete(scenario.reference.speed_rad_s), _concrete(act.delay_s)
        if speeds is not None and delay is not None:
            period = 2.0 * np.pi / (ppr * speeds)
            eps = _concrete(enc.slot_errors_rad)
            if eps is not None:
                # Slot errors make some pulse intervals shorter than Δθ: the delay must end
                # before the shortest, Δθ + ε_(j+1) − ε_j, at the reference speed.
                shortest = np.min(dth + np.roll(eps, -1, axis=-1) - eps, axis=-1)
                period = shortest / speeds
            if np.any(np.broadcast_to(delay, np.broadcast_shapes(delay.shape, period.shape)) >= period):
                # The split-step model needs the delay to end before the next pulse.
                raise ValueError(
                    f"actuator.delay_s = {np.max(delay):g} s is not shorter than the pulse period "
                    f"{np.min(period):g} s; delays beyond one pulse period are not modelled by the "
                    "EventDriven loop")
        L, R = _concrete(plant.inductance_H), _concrete(plant.motor.resistance_ohm)
        speeds = _concrete(scenario.reference.speed_rad_s)
        if L is not None and R is not None and speeds is not None:
            stiff = float(np.max((dth / loop.substeps) * R / (L * 0.5 * speeds)))
            if stiff > 2.5:
                need = int(np.ceil(loop.substeps * stiff / 2.5))
                raise ValueError(
                    f"substeps = {loop.substeps} is too few for the electrical time constant "
                    f"L/R: explicit RK4 needs h·R/(L·ω) ≤ 2.5; use substeps >= {need}")
        return loop
    if not isinstance(loop, TimeDriven):
        raise ValueError(f"loop must be EventDriven(...), TimeDriven(...) or TimeDomain(...), "
                         f"got {loop!r}")
    T = float(loop.sample_period_s)
    c = scenario.controller
    if isinstance(c, ObserverPD) and not math.isclose(c.sample_period_s, T, rel_tol=1e-9):
        raise ValueError(
            f"controller.sample_period_s = {c.sample_period_s:g} s differs from the loop's "
            f"sample_period_s = {T:g} s: design the ObserverPD at the loop's period "
            "(ObserverPD.design(sample_period_s=...))")
    _check_timing(scenario, T, "T_s", "sample periods")
    d = _max(act.delay_s)
    if d is not None and not d < T:
        raise ValueError(f"actuator.delay_s must be in [0, T_s = {T:g} s), got {d:g}")
    drive = act.drive
    if drive is not None and drive.model == "switched":
        if plant.inductance_H is None:
            raise ValueError("drive.model = 'switched' needs plant.inductance_H (the current ripple)")
        ratio = drive.f_pwm_Hz * T
        periods = int(round(ratio))
        if periods < 1 or abs(ratio - periods) > 1e-6 * max(ratio, 1.0):
            raise ValueError(
                f"drive.f_pwm_Hz = {drive.f_pwm_Hz:g} Hz: the switched model needs a whole number "
                f"of PWM periods per sample (f_pwm·T_s = {ratio:g})")
        if loop.pwm_substeps is None:
            L, R = _min(plant.inductance_H), _min(plant.motor.resistance_ohm)
            if L is None or R is None:
                raise ValueError("TimeDriven.pwm_substeps must be given when the inductance or "
                                 "the resistance is traced")
            q = max(1, math.ceil(drive.period_s / (0.25 * L / R)))
            loop = TimeDriven(sample_period_s=loop.sample_period_s, substeps=loop.substeps,
                              pwm_substeps=q, min_speed_fraction=loop.min_speed_fraction,
                              max_speed_fraction=loop.max_speed_fraction)
    eps = _concrete(enc.slot_errors_rad)
    if eps is not None and not float(np.max(np.abs(eps))) < 0.25 * dth:
        raise ValueError(f"encoder.slot_errors_rad must be below Δθ/4 = {0.25 * dth:g} rad in "
                         "magnitude for the TimeDriven loop")
    # The candidate-pulse path (slot errors, missed pulses, and the timed path's pulse faults
    # and timer wrap, which process every event) checks two candidate pulses per sub-step.
    candidates = (enc.slot_errors_rad is not None or enc.counts_missed_pulses
                  or getattr(enc, "faults", None) is not None
                  or getattr(enc, "timer_wrap_s", None) is not None)
    if candidates and w_max is not None:
        e_max = 0.0 if eps is None else float(np.max(np.abs(eps)))
        if 1.5 * w_max * T / loop.substeps >= 2.0 * (dth - 2.0 * e_max):
            raise ValueError(
                f"baseline.substeps = {loop.substeps}: with slot errors, missed pulses, pulse "
                "faults or a timer wrap a sub-step (at 1.5 ω_r) must cover less than two pulse "
                "distances; raise substeps")
    return loop


def _check_timing(scenario: Scenario, period_s: float | None, period_name: str,
                  periods: str) -> None:
    """Both loops' checks of the update timing and the pulse faults (issue 20).

    ``period_s``: the update period the fixed delay is measured against (event-driven: the
    pulse period at the highest speed of the batch; time-driven: T_s), None if traced;
    ``period_name`` says which in the message, ``periods`` names two of them.
    """
    act, enc = scenario.actuator, scenario.encoder
    timing = getattr(act, "timing", None)
    faults = getattr(enc, "faults", None)
    if timing is not None:
        if act.delay_s is not None:
            raise ValueError("actuator.timing and actuator.delay_s are exclusive: the timing's "
                             "execution time is the delay (a constant one is delay_s)")
        if timing.policy == "fixed" and timing.fixed_delay_s is None:
            raise ValueError("actuator.timing.policy = 'fixed' needs fixed_delay_s")
        fixed = _concrete(timing.fixed_delay_s)
        if fixed is not None:
            d = float(np.max(fixed))
            if float(np.min(fixed)) < 0:
                raise ValueError(f"actuator.timing.fixed_delay_s must be >= 0, got {np.min(fixed):g}")
            if period_s is not None and d > period_s and not timing.allow_beyond_period:
                # docs/timing.md §3: a delay beyond the update period needs the permission
                # (config: allow_beyond_period).
                raise ValueError(
                    f"actuator.timing.fixed_delay_s = {d:g} s is beyond the update period "
                    f"({period_name} = {period_s:g} s); set UpdateTiming(allow_beyond_period=True) "
                    "to model it")
            if period_s is not None and d >= 2.0 * period_s:
                # A model limit, not a permission: both loops hold two outputs in flight at
                # most (docs/timing.md §4); a third would replace one.
                raise ValueError(
                    f"actuator.timing.fixed_delay_s = {d:g} s is not shorter than two {periods} "
                    f"({2.0 * period_s:g} s): at most two outputs are in flight")
        for name in ("base_s", "spread_s"):
            v = _min(getattr(timing.execution, name))
            if v is not None and v < 0:
                raise ValueError(f"actuator.timing.execution.{name} must be >= 0, got {v:g}")
    if faults is not None and faults.window is not None:
        lo, hi = (_concrete(x) for x in faults.window)
        if lo is not None and hi is not None and not (np.all(lo > 0) and np.all(lo < hi)):
            raise ValueError(f"encoder.faults.window = ({np.min(lo):g}, {np.max(hi):g}) needs "
                             "0 < lo < hi (multiples of the pulse period)")
    wrap = _min(getattr(enc, "timer_wrap_s", None))
    if wrap is not None and not wrap > 0:
        raise ValueError(f"encoder.timer_wrap_s must be > 0, got {wrap:g}")


def _check_pulse_indices(scenario: Scenario, loop: Loop, n: int) -> None:
    """Refuse ``encoder.faults`` pulse indices the run never reaches (docs/timing.md §6): a
    listed fault that cannot happen is a mistake in the input, not a fault-free run.

    Event-driven: the window has true pulses 1 … n, so missed k ≤ n and spurious k ≤ n − 1
    (the interval after pulse k is simulated before pulse k + 1). Time-driven: the motor
    turns at most max_speed_fraction·ω_r (faster is OVERSPEED, frozen at the next sample),
    so the window reaches at most (n + 1)·T_s·max_speed_fraction·ω_r,max·PPR/2π pulses (one
    sample of slack for the sample that detects the over-speed); skipped when ω_r is traced.
    """
    faults = getattr(scenario.encoder, "faults", None)
    if faults is None or not (faults.missed_pulses or faults.spurious_pulses):
        return
    if isinstance(loop, EventDriven):
        bound_missed, bound_spurious = n, n - 1
        what = f"the window's {n} pulses"
    else:
        w_max = _max(scenario.reference.speed_rad_s)
        if w_max is None:
            return
        reach = (n + 1) * float(loop.sample_period_s) * loop.max_speed_fraction * w_max \
            * scenario.encoder.ppr / (2.0 * math.pi)
        bound_missed = bound_spurious = math.ceil(reach)
        what = (f"the {bound_missed} pulses the window can reach ((n_samples + 1)·T_s·"
                f"max_speed_fraction·ω_r·PPR/2π with n_samples = {n})")
    for key, ks, bound in (("missed_pulses", faults.missed_pulses, bound_missed),
                           ("spurious_pulses", faults.spurious_pulses, bound_spurious)):
        beyond = [int(k) for k in ks if int(k) > bound]
        if beyond:
            raise ValueError(f"encoder.faults.{key}: pulse {beyond[0]} is beyond {what} "
                             f"(at most {bound}); the run never reaches it")


def _check_batch_axes(scenario: Scenario, shape: tuple[int, ...]) -> None:
    """Every leaf of a batch has the batch's leading axis; the slot errors are (PPR,) per
    scenario. Catches a mixed-up batch with a line naming the leaf, not a vmap error."""
    eps = scenario.encoder.slot_errors_rad
    if eps is not None and jnp.ndim(eps) != len(shape) + 1:
        raise ValueError(
            f"encoder.slot_errors_rad must have shape {shape + (scenario.encoder.ppr,)} "
            + ("(one per slot) for one scenario" if not shape else "(batch, PPR)")
            + f", got {tuple(jnp.shape(eps))}")
    if not shape:
        return
    for path, leaf in jax.tree_util.tree_leaves_with_path(scenario):
        if jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] != shape[0]:
            name = "".join(str(p) for p in path).lstrip(".")
            raise ValueError(
                f"scenario.{name} has shape {tuple(jnp.shape(leaf))}, but the batch has "
                f"{shape[0]} scenarios (every leaf needs that leading axis; see edcjax.stack)")


@functools.partial(jax.jit, static_argnames=("loop", "n", "settle", "trace", "adjoint", "batched"))
def _solve(scenario, *, loop, n, settle, trace, adjoint, batched):
    if _is_time_domain(loop):
        from .timedomain import time_domain  # lazy: diffrax is imported only when used

        fn = functools.partial(time_domain, loop=loop, n_updates=n, settle_updates=settle,
                               trace=trace)
    elif isinstance(loop, EventDriven) and uses_profile_loop(scenario):
        # docs/startup.md §2: a speed profile, or H_c2 scheduled on the measured speed; the
        # 0.4 path below is not touched.
        fn = functools.partial(event_driven_profile, loop=loop, n_pulses=n, settle_pulses=settle,
                               trace=trace, adjoint=adjoint)
    elif isinstance(loop, EventDriven):
        fn = functools.partial(event_driven, loop=loop, n_pulses=n, settle_pulses=settle,
                               trace=trace, adjoint=adjoint)
    else:
        fn = functools.partial(time_driven, loop=loop, n_samples=n, settle_samples=settle,
                               trace=trace)
    return jax.vmap(fn)(scenario) if batched else fn(scenario)


def simulate(scenario: Scenario, loop: Loop | None = None, window: Window | None = None, *,
             saveat: SaveAt | None = None, adjoint: str = "checkpoint") -> Result:
    """Simulate ``scenario`` (one, or a batch) with ``loop`` over ``window``.

    Args:
        scenario: a :class:`~edcjax.scenario.Scenario`, or a batch of them (every leaf with
            a leading axis of the same length, e.g. from :func:`~edcjax.scenario.stack`),
            which is vmapped: the delay, the voltage limit, the timer resolution, the
            inductance, the gains, the motor, the disturbance … may all differ per scenario.
            The update timing (``actuator.timing``: execution times, competing tasks,
            asap/fixed outputs, overruns), the pulse faults (``encoder.faults``), the clock
            drift and the timer wrap (issue 20) are modelled by both loops; the summary
            then reports overruns, skipped updates, late outputs, the delays and the fault
            counts (:class:`~edcjax.result.Summary`).
        loop: :class:`~edcjax.loops.EventDriven` (default; updates at every pulse, solved in
            the spatial domain, eqs. 3–9; with a :class:`~edcjax.profiles.SpeedProfile`
            reference or ``controller.schedule_on="measured"`` by
            :func:`edcjax.spatial_profile.event_driven_profile`, docs/startup.md §2),
            :class:`~edcjax.loops.TimeDriven` (updates every T_s, solved in time with every
            pulse located, paper section 4; constant references only) or
            ``edcjax.loops.TimeDomain`` (diffrax, adaptive steps and pulse events,
            :func:`edcjax.timedomain.time_domain`, docs/startup.md §3).
        window: :class:`~edcjax.loops.Window`: the settling and printing updates (or
            seconds, :meth:`~edcjax.loops.Window.from_seconds`).
        saveat: :class:`~edcjax.result.SaveAt`: keep the per-update trace (default,
            ``None``) or only the summary (``SaveAt(trace=False)``, for large batches).
        adjoint: how ``jax.grad`` differentiates the event-driven loop. ``"checkpoint"``
            (default): JAX's reverse mode through the scan, each pulse rematerialised;
            forward mode works too. ``"discrete"``: the hand-written discrete adjoint of each
            pulse's RK4 map (:mod:`edcjax.adjoint`), the faster reverse mode, but ``jax.jvp``
            raises. The forward values are identical. The third-order plant, the delayed
            loop, the profile loop (:mod:`edcjax.spatial_profile`) and the time-driven loop
            always use ``"checkpoint"``.

    Returns:
        :class:`~edcjax.result.Result` (``summary``, ``trace``, ``to_pandas()``).

    The computation runs in the dtype of the scenario's leaves; ``scenario.astype(jnp.float32)``
    gives the float32 path.

    Example:
        >>> from edcjax import Disturbance, EventDriven, Scenario, Window
        >>> sc = Scenario.build(speed_rad_s=388.0, disturbance=Disturbance.build(load_Nm=1e-3))
        >>> res = simulate(sc, EventDriven(substeps=4), Window(print_updates=50, settle_updates=150))
        >>> round(float(res.summary.mean_position_error_rad), 4)
        0.092
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"simulate: scenario must be a Scenario, got {type(scenario).__name__}")
    loop = EventDriven() if loop is None else loop
    saveat = SaveAt() if saveat is None else saveat
    if window is None:
        raise ValueError("simulate: a window is required, e.g. Window(print_updates=1000) or "
                         "Window.from_seconds(print_s=5, settle_s=2)")
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint must be one of {ADJOINTS}, got {adjoint!r}")
    loop = check_scenario(scenario, loop)
    if _is_time_domain(loop) and loop.update == "sample":
        # the baseline's updates are samples at T_s, counted as the TimeDriven loop's
        n, settle = window.updates(TimeDriven(sample_period_s=loop.sample_period_s), scenario)
    else:
        n, settle = window.updates(loop, scenario)
    _check_pulse_indices(scenario, loop, int(n))
    shape = scenario.batch_shape
    if len(shape) > 1:
        raise ValueError(f"simulate: a batch has one leading axis, got shape {shape}")
    _check_batch_axes(scenario, shape)
    return _solve(scenario, loop=loop, n=int(n), settle=int(settle), trace=bool(saveat.trace),
                  adjoint=adjoint, batched=bool(shape))


def simulate_batch(scenario: Scenario, loop: Loop | None = None, window: Window | None = None,
                   *, saveat: SaveAt | None = None, adjoint: str = "checkpoint",
                   block_size: int | None = None) -> Result:
    """:func:`simulate` for a large batch, on the host: cache-sized blocks, sharded.

    On a CPU the batch runs as blocks of :data:`~edcjax.sharding.CPU_BLOCK_PER_DEVICE`
    scenarios per device (the loop's working set falls out of the caches above that),
    dispatched back to back and joined; on an accelerator (``block_size=None`` there) as one
    call. Every block is sharded over the local devices. The last block is padded with
    copies of the last scenario, so one compiled program serves them all; the padded rows
    are dropped. Not traceable (it moves data between host and devices).
    """
    shape = scenario.batch_shape
    if not shape:
        return simulate(scenario, loop, window, saveat=saveat, adjoint=adjoint)
    n_batch = shape[0]
    block = cpu_block_size() if block_size is None else int(block_size)
    if block is None or n_batch <= block:
        sharded, padded = shard_batch(scenario, n_batch)
        res = simulate(sharded, loop, window, saveat=saveat, adjoint=adjoint)
        return res if padded == n_batch else jax.tree.map(lambda x: x[:n_batch], res)
    # Equal blocks (10,000 in blocks of 4,096 would compute 12,288 scenarios).
    n_blocks = -(-n_batch // block)
    unit = 8 * jax.local_device_count()
    per_block = -(-n_batch // n_blocks)  # ceil division
    block = -(-per_block // unit) * unit
    # Blocks are cut and joined on the host. Indexing or concatenating a batch-sharded array
    # on the devices compiles to collectives (an all-reduce per gather); queued between the
    # blocks' simulations they deadlocked XLA:CPU on a 2-core machine (a rendezvous timeout
    # at 100,000 scenarios on 2 devices).
    host = jax.tree.map(np.asarray, scenario)
    parts = []
    for start in range(0, n_batch, block):
        idx = np.minimum(np.arange(start, start + block), n_batch - 1)
        part = jax.tree.map(lambda x: x[idx], host)  # noqa: B023
        sharded, padded = shard_batch(part, block)
        res = simulate(sharded, loop, window, saveat=saveat, adjoint=adjoint)
        parts.append(res if padded == block else jax.tree.map(lambda x: x[:block], res))
    parts = jax.device_get(parts)
    return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate(xs, axis=0)[:n_batch]), *parts)
