"""Per-update timing, pulse faults and clocks in the event-driven spatial loop (issue 20).

docs/timing.md §1–§6 as implemented by :func:`edcjax.spatial.event_driven`: the
deterministic limit against today's constant computational delay (lecture 6.2), the fixed
delay of lecture 6.2.3, overruns on a constructed sequence of execution times, a missed and a
spurious pulse at 1 PPR with and without the plausibility window, clock drift, failure as
data in a batch, and gradients with respect to the execution-time spread.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import Disturbance, EventDriven, Scenario, Window
from edcjax.scenario import Actuator, Encoder, stack
from edcjax.timing import ExecutionTime, PulseFaults, UpdateTiming

jax.config.update("jax_enable_x64", True)

SPEED = 388.0
PERIOD = 2.0 * math.pi / SPEED  # the pulse period at 1 PPR
WINDOW = Window(print_updates=100, settle_updates=100)
DIST = Disturbance.build(load_Nm=1e-3)


def _timing(base_s, spread_s=0.0, distribution="constant", **kw):
    return UpdateTiming(execution=ExecutionTime(base_s=base_s, spread_s=spread_s,
                                                distribution=distribution), **kw)


def _sequence(values_s, **kw):
    return UpdateTiming(execution=ExecutionTime(base_s=0.0, spread_s=0.0, distribution="sequence",
                                                values_s=jnp.asarray(values_s)), **kw)


def _with(sc, timing=None, **encoder):
    out = sc
    if timing is not None:
        out = out.replace(actuator=Actuator(timing=timing))
    if encoder:
        out = out.replace(encoder=Encoder(ppr=sc.ppr, **encoder))
    return out


def _close(a, b):
    """Deviation and whole trace (e_θ, ω, u) agree to 1e-12 rad (docs/timing.md §3: same
    sub-steps, so only rounding separates them; the paths measured bit-identical)."""
    np.testing.assert_allclose(float(a.summary.deviation_rad), float(b.summary.deviation_rad),
                               rtol=0, atol=1e-12)
    for name in ("position_error_rad", "omega_rad_s", "u_V", "t_s"):
        np.testing.assert_allclose(np.asarray(getattr(a.trace, name)),
                                   np.asarray(getattr(b.trace, name)), rtol=0,
                                   atol=1e-12 if name != "omega_rad_s" else 1e-9, err_msg=name)


@pytest.mark.parametrize("ppr,substeps,inductance_H", [(1, 4, None), (4, 8, None), (4, 4, 2e-3)])
def test_deterministic_limit_equals_constant_delay(ppr, substeps, inductance_H):
    # constant C = τ, no tasks, asap ≡ actuator.delay_s = τ (issue 20 acceptance, 1e-12)
    tau = 0.3 * PERIOD / ppr
    kw = dict(speed_rad_s=SPEED, ppr=ppr, disturbance=DIST, inductance_H=inductance_H)
    loop = EventDriven(substeps=substeps)
    ref = edcjax.simulate(Scenario.build(delay_s=tau, **kw), loop, WINDOW)
    res = edcjax.simulate(Scenario.build(timing=_timing(tau), **kw), loop, WINDOW)
    _close(ref, res)
    assert int(res.summary.overruns) == 0 and int(res.summary.skipped_updates) == 0
    # release → output is τ for every update
    np.testing.assert_allclose(float(res.summary.max_delay_s), tau, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.trace.delay_s), tau, rtol=1e-12)


def test_fixed_policy_without_spread_equals_constant_delay():
    # lecture 6.2.3: the output held back to t_j + D; any C ≤ D gives the constant delay D
    tau = 0.4 * PERIOD
    ref = edcjax.simulate(Scenario.build(speed_rad_s=SPEED, delay_s=tau, disturbance=DIST),
                          EventDriven(substeps=4), WINDOW)
    for execution in (_timing(0.25 * tau, policy="fixed", fixed_delay_s=tau),
                      _timing(0.1 * tau, 0.5 * tau, "uniform", policy="fixed", fixed_delay_s=tau)):
        sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=execution)
        res = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
        _close(ref, res)
        assert int(res.summary.late_outputs) == 0


def test_variable_delay_changes_the_response_and_spread_zero_does_not():
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)
    const = edcjax.simulate(_with(sc, _timing(2e-3)), EventDriven(substeps=4), WINDOW)
    zero_spread = edcjax.simulate(_with(sc, _timing(2e-3, 0.0, "uniform")), EventDriven(substeps=4),
                                  WINDOW)
    spread = edcjax.simulate(_with(sc, _timing(2e-3, 6e-3, "uniform")), EventDriven(substeps=4),
                             WINDOW)
    _close(const, zero_spread)
    delays = np.asarray(spread.trace.delay_s)
    assert delays.min() >= 2e-3 and delays.max() <= 8e-3 and np.std(delays) > 1e-3
    # the jitter moves the trajectory (the constant load's settled e_θ is ~1e-5 rad off)
    diff = np.abs(np.asarray(spread.trace.position_error_rad)
                  - np.asarray(const.trace.position_error_rad))
    assert diff[100:].max() > 1e-7


# Constructed overruns: C cycles through (0.2, 1.5, 0.2, 0.2) pulse periods, so update j with
# j ≡ 2 (mod 4) is still running at the next release (1.5 T lies between T and 2T; the pulse
# intervals stay within 1e-4 of T here). 200 updates: j = 2, 6, …, 198 → 50 overruns.
SEQ = np.array([0.2, 1.5, 0.2, 0.2]) * PERIOD


@pytest.mark.parametrize("overrun,skipped,max_delay_periods", [
    ("skip", 50, 1.5),    # update j + 1 is not run
    ("abort", 50, 0.2),   # update j is killed: its 1.5 T output never comes
    ("queue", 0, 1.5),    # update j + 1 waits: it finishes 1.7 T after t_j, before t_{j+2}
])
def test_overrun_counts_on_a_constructed_sequence(overrun, skipped, max_delay_periods):
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=_sequence(SEQ, overrun=overrun))
    res = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
    s = res.summary
    assert int(s.status) == 0
    assert int(s.overruns) == 50
    assert int(s.skipped_updates) == skipped
    assert int(np.sum(np.asarray(res.trace.overrun))) == 50
    np.testing.assert_allclose(float(s.max_delay_s), max_delay_periods * PERIOD, rtol=1e-9)
    # docs/timing.md §4: the flag is on the row of the update that overran, j = 2, 6, …
    # (found at release j + 1, placed on row j), as in the time-driven loop.
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(res.trace.overrun)),
                                  np.arange(1, 200, 4))
    d = np.asarray(res.trace.delay_s)
    if overrun == "abort":
        assert np.all(np.isnan(d[1::4]))  # rows of the killed updates j = 2, 6, …: no output
    else:
        np.testing.assert_allclose(d[1::4], 1.5 * PERIOD, rtol=1e-12)
    if overrun == "skip":
        assert np.all(np.isnan(d[2::4]))  # the skipped updates j = 3, 7, …: no output
    # NaN only where no output was produced; the summary stays finite
    assert int(np.isnan(d).sum()) == skipped
    assert np.isfinite(float(s.mean_delay_s)) and np.isfinite(float(s.max_delay_s))
    if overrun == "queue":
        # the queued update waits 1.5 T − T_interval and then runs 0.2 T: 0.7 T after its release
        np.testing.assert_allclose(d[2::4], 0.7 * PERIOD, rtol=2e-3)  # rows: update j = 3, 7, …


def test_late_outputs_under_the_fixed_policy():
    # D = 0.5 T: the 1.5 T update of every block of four is late (and its successor skipped)
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST,
                        timing=_sequence(SEQ, policy="fixed", fixed_delay_s=0.5 * PERIOD))
    s = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW).summary
    assert (int(s.overruns), int(s.skipped_updates), int(s.late_outputs)) == (50, 50, 50)


def test_late_outputs_count_only_outputs_that_happen_under_fixed_and_abort():
    # docs/timing.md §3–§4: C cycles (0.2, 1.5, 0.7, 0.2) T with D = 0.5 T and abort. Update
    # j ≡ 2 (mod 4) finishes after t_j + D (late) but is killed at t_{j+1}: no output, so it
    # is not a late output. Update j + 1 (0.7 T, started at once after the abort) is late and
    # its output acts at 0.7 T. Per block of four: 1 overrun, 1 aborted, 1 late; 50 blocks.
    # (The late count at the release, before this fix, gave 100.)
    seq = np.array([0.2, 1.5, 0.7, 0.2]) * PERIOD
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST,
                        timing=_sequence(seq, policy="fixed", fixed_delay_s=0.5 * PERIOD,
                                         overrun="abort"))
    res = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
    s = res.summary
    assert int(s.status) == 0
    assert (int(s.overruns), int(s.skipped_updates), int(s.late_outputs)) == (50, 50, 50)
    d = np.asarray(res.trace.delay_s)
    assert np.all(np.isnan(d[1::4]))  # the killed updates: no output (NaN)
    np.testing.assert_allclose(d[2::4], 0.7 * PERIOD, rtol=1e-12)  # the late ones that act
    np.testing.assert_allclose(d[0::4], 0.5 * PERIOD, rtol=1e-12)  # on time: at t_j + D


def test_missed_pulse_at_1ppr_slips_one_revolution_unless_detected():
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)
    loop, win = EventDriven(substeps=4), Window(print_updates=300, settle_updates=100)
    clean = edcjax.simulate(sc, loop, win)
    lost = edcjax.simulate(_with(sc, faults=PulseFaults(missed_pulses=(150,))), loop, win)
    found = edcjax.simulate(_with(sc, faults=PulseFaults(missed_pulses=(150,), window=(0.5, 1.5))),
                            loop, win)
    e0 = np.asarray(clean.trace.position_error_rad)
    e_lost = np.asarray(lost.trace.position_error_rad)
    e_found = np.asarray(found.trace.position_error_rad)
    # the same before the fault (the fault path loops its sub-steps, the clean one unrolls
    # them: rounding only)
    np.testing.assert_allclose(e_lost[:149], e0[:149], rtol=0, atol=1e-12)
    # without detection the count is one short for ever: e_t is off by one pulse period,
    # the loop locks 2π/PPR behind (settled to 1e-6 rad 250 pulses later)
    np.testing.assert_allclose(e_lost[-1] - e0[-1], -2.0 * math.pi, atol=1e-6)
    # with the window the two-period interval counts 2: back on the clean trajectory
    np.testing.assert_allclose(e_found[-1], e0[-1], atol=1e-6)
    assert int(found.summary.corrected_pulses) == 1 and int(found.summary.missed_pulses) == 1
    assert int(lost.summary.corrected_pulses) == 0


def test_spurious_pulse_counts_one_too_many_unless_rejected():
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)
    loop, win = EventDriven(substeps=4), Window(print_updates=300, settle_updates=100)
    clean = edcjax.simulate(sc, loop, win)
    extra = PulseFaults(spurious_pulses=(150,), position_fraction=0.3)
    bounce = edcjax.simulate(_with(sc, faults=extra), loop, win)
    kept = edcjax.simulate(
        _with(sc, faults=PulseFaults(spurious_pulses=(150,), position_fraction=0.3,
                                     window=(0.5, 1.5))), loop, win)
    e0 = np.asarray(clean.trace.position_error_rad)
    np.testing.assert_allclose(np.asarray(bounce.trace.position_error_rad)[-1] - e0[-1],
                               2.0 * math.pi, atol=1e-6)
    # rejected (0.3 T < 0.5 T): no count, no update, the trajectory is the clean one
    np.testing.assert_allclose(np.asarray(kept.trace.position_error_rad), e0, atol=1e-12)
    assert (int(kept.summary.spurious_pulses), int(kept.summary.rejected_pulses)) == (1, 1)


def test_clock_drift_ramps_the_true_position_error():
    # c(t) = (1 + ρ) t: the loop locks to its own clock, pulses come (1 + ρ) too often, so the
    # motor runs ahead and the TRUE e_θ = θ_r − θ ramps by −ρ ω_r t
    rho_ppm = 100.0
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, clock_drift_ppm=rho_ppm)
    res = edcjax.simulate(sc, EventDriven(substeps=4), Window(print_updates=300, settle_updates=100))
    t = np.asarray(res.trace.t_s)[150:]
    e = np.asarray(res.trace.position_error_rad)[150:]
    slope = np.polyfit(t, e, 1)[0]
    # 1e-3 relative: the H_c2 loop's tracking lag of the ramp is settled after 150 pulses
    np.testing.assert_allclose(slope, -rho_ppm * 1e-6 * SPEED, rtol=1e-3)


def test_timer_wrap_longer_than_every_interval_changes_nothing():
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timer_resolution_s=1e-6)
    ref = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
    wrapped = edcjax.simulate(_with(sc, timer_resolution_s=jnp.asarray(1e-6),
                                    timer_wrap_s=jnp.asarray(2 ** 16 * 1e-6)),
                              EventDriven(substeps=4), WINDOW)
    # the stamps agree mod W and every interval is shorter than W: the unwrapped time is exact
    np.testing.assert_allclose(np.asarray(wrapped.trace.position_error_rad),
                               np.asarray(ref.trace.position_error_rad), atol=1e-12)


def test_batch_with_a_diverging_scenario_leaves_the_neighbours_unchanged():
    # C = 0.3 s holds each voltage for ~20 pulse periods: the loop runs away (failure as data)
    scs = [Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=_timing(c, 1e-3, "uniform"))
           for c in (1e-3, 0.3, 2e-3)]
    batch = edcjax.simulate(stack(scs), EventDriven(substeps=4), WINDOW)
    status = np.asarray(batch.summary.status)
    assert status[1] != 0 and status[0] == 0 and status[2] == 0
    for i in (0, 2):
        one = edcjax.simulate(scs[i], EventDriven(substeps=4), WINDOW)
        assert float(one.summary.deviation_rad) == float(batch.summary.deviation_rad[i])
        np.testing.assert_array_equal(np.asarray(one.trace.position_error_rad),
                                      np.asarray(batch.trace.position_error_rad[i]))
    assert np.all(np.isfinite(np.asarray(batch.summary.deviation_rad)))


def test_gradient_with_respect_to_the_execution_spread_is_finite():
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)

    def deviation(spread):
        t = UpdateTiming(execution=ExecutionTime(base_s=1e-3, spread_s=spread,
                                                 distribution="uniform"))
        return edcjax.simulate(_with(sc, t), EventDriven(substeps=4), WINDOW).summary.deviation_rad

    value, grad = jax.value_and_grad(deviation)(jnp.asarray(3e-3))
    assert np.isfinite(float(grad)) and float(grad) != 0.0
    # a central difference agrees (the max over the window is piecewise smooth; 5 % covers
    # the kink-free neighbourhood of this step)
    h = 1e-6
    fd = (float(deviation(jnp.asarray(3e-3 + h))) - float(deviation(jnp.asarray(3e-3 - h)))) / (2 * h)
    np.testing.assert_allclose(float(grad), fd, rtol=5e-2)


def test_plain_paths_report_no_timing_fields():
    res = edcjax.simulate(Scenario.build(speed_rad_s=SPEED, delay_s=1e-3), EventDriven(substeps=4),
                          WINDOW)
    assert res.summary.overruns is None and res.trace.delay_s is None
    assert res.summary.missed_pulses is None


def test_simulate_refuses_bad_timing_before_compiling():
    sc = Scenario.build(speed_rad_s=SPEED)
    # the model limit (two outputs in flight, docs/timing.md §4) holds even with the permission
    with pytest.raises(ValueError, match="two pulse periods"):
        edcjax.simulate(_with(sc, _timing(1e-3, policy="fixed", fixed_delay_s=2.5 * PERIOD,
                                          allow_beyond_period=True)),
                        EventDriven(substeps=4), WINDOW)
    with pytest.raises(ValueError, match="exclusive"):
        Actuator(delay_s=jnp.asarray(1e-3), timing=_timing(1e-3))


def test_fixed_delay_beyond_the_pulse_period_needs_allow_beyond_period():
    # docs/timing.md §3: D > 2π/(PPR ω_r) at the batch's highest speed is refused (one line,
    # before compiling) unless UpdateTiming(allow_beyond_period=True)
    def timing(allow):
        return _timing(1e-3, policy="fixed", fixed_delay_s=1.2 * PERIOD, allow_beyond_period=allow)

    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)
    with pytest.raises(ValueError, match=r"^actuator\.timing\.fixed_delay_s = .* beyond the update "
                                         r"period .*allow_beyond_period=True") as exc:
        edcjax.simulate(_with(sc, timing(False)), EventDriven(substeps=4), WINDOW)
    assert "\n" not in str(exc.value)
    # 1.2 T is within the period of a speed 1.25 × lower: the batch's fastest scenario decides
    slow = Scenario.build(speed_rad_s=SPEED / 1.25, disturbance=DIST)
    edcjax.simulate(_with(slow, timing(False)), EventDriven(substeps=4), WINDOW)
    with pytest.raises(ValueError, match="beyond the update period"):
        edcjax.simulate(stack([_with(slow, timing(False)), _with(sc, timing(False))]),
                        EventDriven(substeps=4), WINDOW)
    # permitted: it runs, every output 1.2 T after its release (C = 1 ms < D: none late)
    res = edcjax.simulate(_with(sc, timing(True)), EventDriven(substeps=4), WINDOW)
    assert int(res.summary.status) == 0 and int(res.summary.late_outputs) == 0
    np.testing.assert_allclose(np.asarray(res.trace.delay_s), 1.2 * PERIOD, rtol=1e-12)


def test_competing_task_delays_each_update_by_its_response_time():
    # docs/timing.md §2: one task more urgent than the ISR (period 7 ms, 2 ms of work); each
    # update's release → output delay is Interference.finish_s at the release's TRUE time
    from edcjax.timing import Interference, Task

    inter = Interference.from_tasks([Task("comms", 7e-3, 2e-3, priority=0)], isr_priority=1)
    c = 1e-3
    timing = UpdateTiming(execution=ExecutionTime(base_s=c, spread_s=0.0), interference=inter)
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=timing)
    res = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
    t = np.asarray(res.trace.t_s)
    expected = np.asarray(inter.finish_s(jnp.asarray(t), jnp.full(t.shape, c))) - t
    # 1e-12 s: the loop evaluates finish_s at base + rel instead of t (rounding of the sum)
    np.testing.assert_allclose(np.asarray(res.trace.delay_s), expected, rtol=0, atol=1e-12)
    assert expected.max() > c + 1e-3  # the task does preempt some updates
    assert int(res.summary.overruns) == 0


@pytest.mark.parametrize("overrun,policy", [("abort", "asap"), ("queue", "fixed")])
def test_everything_at_once_in_float32(overrun, policy):
    # timing with a competing task, drift, resolution, wrap and random faults with detection:
    # one program, float32 carry types consistent, counts equal to the fault draws
    from edcjax.timing import Interference, Task

    inter = Interference.from_tasks([Task("comms", 7e-3, 2e-3, priority=0)], isr_priority=1)
    timing = UpdateTiming(execution=ExecutionTime(base_s=1e-3, spread_s=14e-3, distribution="uniform"),
                          interference=inter, policy=policy,
                          fixed_delay_s=4e-3 if policy == "fixed" else None, overrun=overrun)
    faults = PulseFaults(missed_probability=0.02, spurious_probability=0.02, window=(0.5, 1.5))
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=timing, clock_drift_ppm=50.0,
                        timer_resolution_s=1e-6, timer_wrap_s=2 ** 16 * 1e-6, faults=faults)
    res = edcjax.simulate(sc.astype(jnp.float32), EventDriven(substeps=4), WINDOW)
    s = res.summary
    assert s.deviation_rad.dtype == jnp.float32 and int(s.status) == 0
    missed, spurious, _ = faults.draws(200, jnp.float32)  # the loop draws in its dtype
    assert int(s.missed_pulses) == int(np.sum(missed))
    assert int(s.spurious_pulses) == int(np.sum(spurious))
    assert int(s.overruns) > 0  # C up to 15 ms + 2 ms of the task against T = 16.2 ms
    assert np.all(np.isfinite(np.asarray(res.trace.position_error_rad)))


def test_queue_loses_a_release_that_finds_one_running_and_one_waiting():
    # C cycles (2.5, 0.1, 0.1, 0.1) T: update 1 runs to 2.5 T, update 2 waits for it (to
    # 2.6 T), update 3 at 2 T finds both and is lost, update 4 at 3 T finds the CPU idle.
    # Per block of four: 2 overruns (updates 1 and 2), 1 lost; 200 updates = 50 blocks.
    seq = np.array([2.5, 0.1, 0.1, 0.1]) * PERIOD
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=_sequence(seq, overrun="queue"))
    res = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
    s = res.summary
    assert int(s.status) == 0
    assert (int(s.overruns), int(s.skipped_updates)) == (100, 50)
    d = np.asarray(res.trace.delay_s)
    np.testing.assert_allclose(d[0::4], 2.5 * PERIOD, rtol=1e-12)
    np.testing.assert_allclose(d[1::4], 1.6 * PERIOD, rtol=2e-3)  # waits 1.5 T, runs 0.1 T
    assert np.all(np.isnan(d[2::4]))  # lost: no output (NaN)


def test_first_update_beyond_the_period_under_skip():
    # C_1 = 1.5 T: update 1's output acts after pulse 2 (update 2 skipped); the same blocks
    # of four as above, shifted by one update
    seq = np.array([1.5, 0.2, 0.2, 0.2]) * PERIOD
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, timing=_sequence(seq))
    res = edcjax.simulate(sc, EventDriven(substeps=4), WINDOW)
    assert (int(res.summary.overruns), int(res.summary.skipped_updates)) == (50, 50)
    d = np.asarray(res.trace.delay_s)
    np.testing.assert_allclose(d[0::4], 1.5 * PERIOD, rtol=1e-12)
    assert np.all(np.isnan(d[1::4]))  # skipped: no output (NaN)
    # the overrun is flagged on the update that overran (1, 5, …), not on the skipped one
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(res.trace.overrun)),
                                  np.arange(0, 200, 4))
    # the window's outputs: updates 101 … 200, the last one's acting after the run included
    np.testing.assert_allclose(float(res.summary.mean_delay_s),
                               np.mean(d[100:][d[100:] > 0]), rtol=1e-12)


def test_gradients_with_respect_to_the_fixed_delay_and_a_task_execution_time_are_finite():
    import equinox as eqx

    from edcjax.timing import Interference, Task

    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)
    inter = Interference.from_tasks([Task("comms", 7e-3, 2e-3, priority=0)], isr_priority=1)

    def deviation(fixed_s, task_s):
        tasks = eqx.tree_at(lambda m: m.execution_time_s, inter, jnp.reshape(task_s, (1,)))
        t = UpdateTiming(execution=ExecutionTime(base_s=1e-3, spread_s=2e-3, distribution="uniform"),
                         interference=tasks, policy="fixed", fixed_delay_s=fixed_s)
        return edcjax.simulate(_with(sc, t), EventDriven(substeps=4), WINDOW).summary.deviation_rad

    g = jax.grad(deviation, argnums=(0, 1))(jnp.asarray(4e-3), jnp.asarray(2e-3))
    assert all(np.isfinite(float(x)) for x in g) and float(g[0]) != 0.0


@pytest.mark.parametrize("key", ["missed_pulses", "spurious_pulses"])
def test_pulse_fault_indices_beyond_the_run_are_refused(key):
    # docs/timing.md §6: the window has pulses 1 … 200; a listed fault that the run never
    # reaches is an input mistake (one line naming the key), refused before compiling.
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST)
    n = 200  # WINDOW: 100 settling + 100 printed pulses
    last = n if key == "missed_pulses" else n - 1  # the last index the run reaches
    edcjax.simulate(_with(sc, faults=PulseFaults(**{key: (last,)})), EventDriven(substeps=4), WINDOW)
    with pytest.raises(ValueError, match=f"encoder.faults.{key}: pulse 100000 is beyond"):
        edcjax.simulate(_with(sc, faults=PulseFaults(**{key: (5, 100000)})),
                        EventDriven(substeps=4), WINDOW)
