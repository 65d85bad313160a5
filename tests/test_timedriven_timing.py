"""The time-driven baseline under real-time timing (issue 20, docs/timing.md §1–§6).

Per-sample execution times with asap/fixed outputs (lecture 6.2, 6.2.3) and the overrun
policies, clock drift and timer wrap, missed/spurious pulses with and without detection.
The scipy reference comparison is in tests/test_timing_vs_reference.py (i20-ref).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import Disturbance, ObserverPD, SaveAt, Scenario, TimeDriven, Window, simulate, stack
from edcjax.controllers import Command, ControlLaw, Controller
from edcjax.drive import PWMDrive
from edcjax.timedriven import pulse_draw_count
from edcjax.timing import ExecutionTime, Interference, PulseFaults, Task, UpdateTiming

jax.config.update("jax_enable_x64", True)

T_S = 4e-3
W_R = 388.0
PPR = 12
DTH = 2 * math.pi / PPR
WINDOW = Window(print_updates=150, settle_updates=50)
LOOP = TimeDriven(sample_period_s=T_S, substeps=8)
DIST = Disturbance.build(load_Nm=1e-3)


def _sc(**kw):
    kw.setdefault("disturbance", DIST)
    return Scenario.build(speed_rad_s=W_R, controller=ObserverPD(sample_period_s=T_S),
                          ppr=kw.pop("ppr", PPR), **kw)


def _run(sc, window=WINDOW, trace=True):
    res = simulate(sc, LOOP, window, saveat=SaveAt(trace=trace))
    return res


def _timing(values=None, **kw):
    if values is not None:
        kw["execution"] = ExecutionTime(distribution="sequence", values_s=jnp.asarray(values))
    return UpdateTiming(**kw)


def _e(res):
    return np.asarray(res.trace.position_error_rad)


# ------------------------------------------------------------------ deterministic limit
@pytest.mark.parametrize("ppr, frac, drive", [(12, 0.3, None), (12, 0.9, None), (1, 0.5, None),
                                              (12, 0.3, "averaged")])
def test_constant_execution_time_asap_is_the_constant_delay(ppr, frac, drive):
    """docs/timing.md §3: constant C = τ, no tasks, asap ≡ actuator.delay_s = τ. Same sub-steps
    (S from the sample start to τ, S from τ to T_s), so the tolerance 1e-12 rad is rounding
    (the acceptance criterion of issue 20)."""
    tau = frac * T_S
    kw = dict(ppr=ppr, voltage_limit_V=24.0)
    if drive:
        kw = dict(ppr=ppr, drive=PWMDrive(model="averaged", supply_V=24.0))
    delayed = _run(_sc(delay_s=tau, **kw))
    timed = _run(_sc(timing=UpdateTiming(execution=ExecutionTime(base_s=tau)), **kw))
    assert int(timed.summary.status) == 0
    np.testing.assert_allclose(_e(timed), _e(delayed), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(timed.trace.u_V), np.asarray(delayed.trace.u_V),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(timed.trace.delay_s), tau, rtol=1e-12)
    s = timed.summary
    assert int(s.overruns) == 0 and int(s.skipped_updates) == 0
    assert float(s.mean_delay_s) == pytest.approx(tau, rel=1e-12)
    assert int(s.late_outputs) == 0  # asap: no fixed instant to be late for


# ------------------------------------------------------------------ fixed policy
class _OneSampleLate(Controller):
    """A controller whose output at update k is the inner controller's of update k − 1
    (the first twice): the time-driven plain loop with it is the fixed-delay policy with
    fixed_delay_s = T_s written by hand (lecture 6.2.3, "exactly one sample delay")."""

    inner: Controller

    def law(self, op, dtype=None):
        return _OneSampleLateLaw(self.inner.law(op, dtype))


class _OneSampleLateLaw(ControlLaw):
    inner: ControlLaw

    def init(self):
        return (self.inner.init(), None)

    def step(self, state, measurement, limit):
        inner_state, prev = state
        cmd, new_inner, aux = self.inner.step(inner_state, measurement, limit)
        out = cmd if prev is None else Command(*prev)
        return out, (new_inner, tuple(cmd)), aux


def test_fixed_one_sample_delay_is_the_shifted_controller():
    sc = _sc()
    fixed = _run(_sc(timing=UpdateTiming(execution=ExecutionTime(base_s=3e-4, spread_s=2e-3,
                                                                 distribution="uniform"),
                                         policy="fixed", fixed_delay_s=T_S)))
    # the hand-shifted controller, in the plain loop (its first update is run once outside
    # the scan, so the "prev is None" branch is the initial command)
    inner = sc.controller
    shifted = _OneSampleLate(inner=inner,
                             feedforward_gain_V_s_per_rad=inner.feedforward_gain_V_s_per_rad)
    res = simulate(sc.replace(controller=shifted), LOOP, WINDOW)
    assert int(fixed.summary.status) == 0 and int(res.summary.status) == 0
    # Same sub-steps up to a zero-length segment at the sample start: rounding only.
    np.testing.assert_allclose(_e(fixed), _e(res), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(fixed.trace.delay_s), T_S, rtol=1e-12)
    assert int(fixed.summary.late_outputs) == 0  # every C < T_s
    # stable: the deviation stays that of the plain loop's order (0.04 rad here)
    assert float(fixed.summary.deviation_rad) < 2 * float(_run(sc).summary.deviation_rad)


def test_fixed_policy_counts_late_outputs():
    """a_j = max(t_j + D, f_j); f_j > t_j + D is late (docs/timing.md §3)."""
    D = 0.5 * T_S
    res = _run(_sc(timing=_timing([0.3 * T_S, 0.7 * T_S], policy="fixed", fixed_delay_s=D)))
    n = res.trace.delay_s.shape[0]
    assert int(res.summary.late_outputs) == n // 2
    np.testing.assert_allclose(np.asarray(res.trace.delay_s)[:6], [D, 0.7 * T_S] * 3, rtol=1e-12)
    assert int(res.summary.overruns) == 0


# ------------------------------------------------------------------ overruns
def _overruns_by_hand(C, T, policy):
    """docs/timing.md §4 in plain Python (no edcjax): per release j, (overrun, produced, delay)."""
    f_last, s_last = 0.0, 0.0  # finish and start of the last admitted job (absolute)
    out = []
    for j, c in enumerate(C, start=1):
        t = j * T
        running = f_last > t
        if policy == "skip":
            run, s = not running, t
        elif policy == "abort":
            run, s = True, t
        else:
            run, s = not (s_last > t), (f_last if running else t)
        if not run:
            out.append((False, False, np.nan))  # no output: the trace's delay is NaN
            continue
        f = s + c
        over = f > t + T
        aborted = over and policy == "abort"
        f_last, s_last = (t + T if aborted else f), s
        out.append((over, not aborted, np.nan if aborted else f - t))
    return out


@pytest.mark.parametrize("policy", ["skip", "abort", "queue"])
@pytest.mark.parametrize("values", [[1.4, 0.4], [1.4, 0.8, 0.3, 2.5, 0.1, 0.9, 1.7]])
def test_overrun_counts_and_delays_match_a_hand_count(policy, values):
    C = [v * T_S for v in values]
    res = _run(_sc(timing=_timing(C, overrun=policy)))
    n = res.trace.delay_s.shape[0]
    want = _overruns_by_hand([C[i % len(C)] for i in range(n)], T_S, policy)
    over, produced, delay = (np.array(c) for c in zip(*want))
    np.testing.assert_array_equal(np.asarray(res.trace.overrun), over)
    # delays: exact sums of the sequence's values (1e-15 s: rounding of k T_s)
    np.testing.assert_allclose(np.asarray(res.trace.delay_s), delay, rtol=0, atol=1e-15)
    # NaN exactly at the rows without an output; the summary's delays stay finite
    np.testing.assert_array_equal(np.isnan(np.asarray(res.trace.delay_s)), ~produced)
    assert np.isfinite(float(res.summary.mean_delay_s)) and np.isfinite(float(res.summary.max_delay_s))
    assert int(res.summary.overruns) == over.sum() > 0
    assert int(res.summary.skipped_updates) == (~produced).sum()
    if values == [1.4, 0.4]:
        # every other sample overruns; skip skips and abort aborts the other half, queue none
        assert over.sum() == n // 2
        assert int(res.summary.skipped_updates) == {"skip": n // 2, "abort": n // 2, "queue": 0}[policy]
    assert int(res.summary.status) == 0


def test_interference_delays_are_the_response_times():
    """With a more urgent task the delay of update j is Interference.finish_s(t_j, C) − t_j."""
    tasks = [Task("pwm", period_s=1e-3, execution_time_s=2e-4, priority=0, offset_s=1e-4)]
    inter = Interference.from_tasks(tasks, isr_priority=1)
    C = 3e-4
    res = _run(_sc(timing=UpdateTiming(execution=ExecutionTime(base_s=C), interference=inter)))
    n = res.trace.delay_s.shape[0]
    t = np.arange(1, n + 1) * T_S
    want = np.asarray(inter.finish_s(jnp.asarray(t), jnp.full(n, C))) - t
    np.testing.assert_allclose(np.asarray(res.trace.delay_s), want, rtol=0, atol=1e-15)
    assert np.all(want >= C) and np.any(want > C + 1e-5)  # the task does preempt it


# ------------------------------------------------------------------ batches, gradients
def test_vmap_batch_with_a_diverging_neighbour():
    timing = lambda s: UpdateTiming(execution=ExecutionTime(base_s=2e-4, spread_s=s,  # noqa: E731
                                                            distribution="uniform"), seed=3)
    # the middle one's K_d is 100 × the design: the delayed loop oscillates and diverges
    unstable = ObserverPD(sample_period_s=T_S, kd_V_s_per_rad=5.0)
    scs = [_sc(timing=timing(1e-3)),
           _sc(timing=timing(2e-3)).replace(controller=unstable),
           _sc(timing=timing(3e-3))]
    batch = _run(stack(scs))
    status = np.asarray(batch.summary.status)
    assert status[0] == 0 and status[2] == 0 and status[1] != 0
    assert np.all(np.isfinite(np.asarray(batch.summary.deviation_rad)))
    for i in (0, 2):
        one = _run(scs[i])
        np.testing.assert_allclose(_e(batch)[i], _e(one), rtol=0, atol=1e-12)
        assert int(batch.summary.overruns[i]) == int(one.summary.overruns)


def test_grad_wrt_execution_spread_is_finite_and_matches_finite_differences():
    def mean_error(spread):
        sc = _sc(timing=UpdateTiming(execution=ExecutionTime(base_s=2e-4, spread_s=spread,
                                                             distribution="uniform"), seed=1))
        return simulate(sc, LOOP, WINDOW, saveat=SaveAt(trace=False)).summary.mean_position_error_rad

    s0 = 1e-3  # C ≤ 1.2 ms < T_s: no overrun, the map is smooth in the spread
    g = float(jax.grad(mean_error)(jnp.asarray(s0)))
    h = 1e-6
    fd = float((mean_error(jnp.asarray(s0 + h)) - mean_error(jnp.asarray(s0 - h))) / (2 * h))
    assert math.isfinite(g) and g != 0.0
    # central difference O(h²) ≈ 1e-10 relative, plus the pulse stamps' kinks: 1e-4 relative
    assert g == pytest.approx(fd, rel=1e-4)


# ------------------------------------------------------------------ clock and timer
def test_clock_drift_locks_to_the_controller_clock():
    """docs/timing.md §5: the loop tracks ω_r on its own clock, so the TRUE e_θ ramps by
    ρ·1e-6·ω_r per second (θ runs ahead of θ_r(t) for ρ > 0)."""
    rho = 200.0
    window = Window(print_updates=400, settle_updates=100)
    res = _run(_sc(clock_drift_ppm=rho), window)
    plain = _run(_sc(), window)
    t = np.asarray(res.trace.t_s)
    de = _e(res) - _e(plain)
    late = slice(200, None)
    slope = np.polyfit(t[late], de[late], 1)[0]
    # the ramp is the drift; 1 % covers the transients of the shifted sample instants
    assert slope == pytest.approx(-rho * 1e-6 * W_R, rel=1e-2)
    np.testing.assert_allclose(t[1] - t[0], T_S / (1 + rho * 1e-6), rtol=1e-12)


def test_no_drift_and_a_wide_timer_take_the_timed_path_and_change_nothing():
    """clock_drift_ppm = 0 given as a leaf (not folded to None by Scenario.build) and a
    16-bit 1 µs timer (W = 65.5 ms ≫ the 1.35 ms pulse interval) run the timed path (the
    wrap's per-event path) and reproduce the plain loop to rounding."""
    plain = _run(_sc(timer_resolution_s=1e-6))
    sc = _sc(timer_resolution_s=1e-6)
    sc = sc.replace(encoder=sc.encoder.replace(clock_drift_ppm=jnp.asarray(0.0),
                                               timer_wrap_s=jnp.asarray(2.0**16 * 1e-6)))
    res = _run(sc)
    np.testing.assert_allclose(_e(res), _e(plain), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(res.trace.pulse_count), np.asarray(plain.trace.pulse_count))


# ------------------------------------------------------------------ pulse faults
def _settled_offset(res, plain, tail=50):
    d = _e(res)[-tail:] - _e(plain)[-tail:]
    return float(np.mean(d)), float(np.ptp(d))


def test_spurious_pulse_without_detection_is_a_permanent_extra_count():
    """An extra counted event (docs/timing.md §6) makes the controller believe θ is one Δθ
    further: the true e_θ settles one pulse distance higher, for good."""
    window = Window(print_updates=300, settle_updates=50)
    plain = _run(_sc(), window)
    spur = PulseFaults(spurious_pulses=(20,), position_fraction=0.4)
    res = _run(_sc(faults=spur), window)
    off, spread = _settled_offset(res, plain)
    # 1.3 s after the fault the loop's slow mode still leaves ~2e-4 rad of transient:
    # 1e-3 rad (0.2 % of Δθ = 0.52 rad) tells a permanent one-pulse slip from anything else
    assert off == pytest.approx(DTH, abs=1e-3) and spread < 1e-3
    assert int(res.summary.spurious_pulses) == 1 and int(res.summary.rejected_pulses) == 0
    # with the window (0.5, 1.5): Δm = 0.4 T_e is rejected, the loop never notices
    det = _run(_sc(faults=PulseFaults(spurious_pulses=(20,), position_fraction=0.4,
                                      window=(0.5, 1.5))), window)
    np.testing.assert_allclose(_e(det), _e(plain), rtol=0, atol=1e-12)
    assert int(det.summary.rejected_pulses) == 1 and int(det.summary.corrected_pulses) == 0


def test_missed_pulse_is_a_permanent_slip_unless_detected():
    window = Window(print_updates=300, settle_updates=50)
    plain = _run(_sc(), window)
    res = _run(_sc(faults=PulseFaults(missed_pulses=(20,))), window)
    off, spread = _settled_offset(res, plain)
    assert off == pytest.approx(-DTH, abs=1e-3) and spread < 1e-3  # as for the spurious pulse
    assert int(res.summary.missed_pulses) == 1
    det = _run(_sc(faults=PulseFaults(missed_pulses=(20,), window=(0.5, 1.5))), window)
    off, spread = _settled_offset(det, plain)
    # the count is corrected at pulse 21 (Δm ≈ 2 T_e → +2); the stamp of pulse 21 replaces
    # pulse 20's for one sample only, so the loop returns to the fault-free trajectory
    assert abs(off) < 1e-6 and spread < 1e-6
    assert int(det.summary.corrected_pulses) == 1 and int(det.summary.missed_pulses) == 1


def test_random_faults_are_data_in_a_batch():
    scs = [_sc(faults=PulseFaults(missed_probability=0.02, spurious_probability=0.02,
                                  window=(0.5, 1.5), seed=s)) for s in range(3)]
    res = _run(stack(scs), trace=False)
    for i, sc in enumerate(scs):
        one = _run(sc, trace=False)
        for name in ("missed_pulses", "spurious_pulses", "rejected_pulses", "corrected_pulses"):
            assert int(getattr(res.summary, name)[i]) == int(getattr(one.summary, name))
    assert int(np.sum(res.summary.spurious_pulses)) > 0 and int(np.sum(res.summary.missed_pulses)) > 0


# ------------------------------------------------------------------ refused
def test_switched_drive_with_timing_is_refused_in_one_line():
    sc = _sc(ppr=12, drive=PWMDrive(model="switched", supply_V=24.0, f_pwm_Hz=20e3),
             inductance_H=1e-3, timing=UpdateTiming(execution=ExecutionTime(base_s=1e-4)))
    with pytest.raises(ValueError, match=r"^actuator.drive.model = 'switched' is not modelled") as exc:
        simulate(sc, TimeDriven(sample_period_s=T_S, substeps=8), WINDOW)
    assert "\n" not in str(exc.value)


def test_fixed_delay_beyond_t_s_needs_allow_beyond_period():
    """docs/timing.md §3: the baseline's update period is T_s. D = 1.5 T_s is refused in one
    line before compiling unless allow_beyond_period=True; D ≥ 2 T_s is refused even then
    (two outputs in flight at most, §4)."""
    def timing(d, allow):
        return UpdateTiming(execution=ExecutionTime(base_s=3e-4), policy="fixed", fixed_delay_s=d,
                            allow_beyond_period=allow)

    with pytest.raises(ValueError, match=r"^actuator\.timing\.fixed_delay_s = .* beyond the update "
                                         r"period \(T_s = 0\.004 s\)") as exc:
        simulate(_sc(timing=timing(1.5 * T_S, False)), LOOP, WINDOW)
    assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match="not shorter than two sample periods"):
        simulate(_sc(timing=timing(2.0 * T_S, True)), LOOP, WINDOW)
    res = _run(_sc(timing=timing(1.5 * T_S, True)))
    assert int(res.summary.status) == 0 and int(res.summary.late_outputs) == 0
    # every output 1.5 T_s after its release (1e-12 s: rounding of the relative times)
    np.testing.assert_allclose(np.asarray(res.trace.delay_s), 1.5 * T_S, rtol=0, atol=1e-12)


@pytest.mark.parametrize("encoder", [dict(faults=PulseFaults(missed_pulses=(5,))),
                                     dict(faults=PulseFaults(spurious_probability=0.01)),
                                     dict(timer_resolution_s=1e-6, timer_wrap_s=2 ** 16 * 1e-6)])
def test_pulse_faults_and_timer_wrap_need_substeps_covering_under_two_pulses(encoder):
    """The timed path's per-event processing checks two candidate pulses per sub-step, as the
    slot-error path: 2 sub-steps of T_s at 1.5 ω_r cover 1.5·388·2e-3 = 1.16 rad ≥ 2Δθ =
    1.05 rad at 12 PPR, refused in one line naming baseline.substeps; 3 sub-steps pass."""
    sc = _sc(**encoder)
    with pytest.raises(ValueError, match=r"^baseline\.substeps = 2: .* less than two pulse "
                                         r"distances") as exc:
        simulate(sc, TimeDriven(sample_period_s=T_S, substeps=2), WINDOW)
    assert "\n" not in str(exc.value)
    from edcjax.simulation import check_scenario
    check_scenario(sc, TimeDriven(sample_period_s=T_S, substeps=3))
    check_scenario(_sc(), TimeDriven(sample_period_s=T_S, substeps=2))  # the plain path: no limit


def test_random_faults_are_the_documented_draws():
    """missed[k − 1] of PulseFaults.draws(pulse_draw_count(...)) for every true pulse k
    passed: the per-sample draw window reads the same numbers as the whole array. The
    trace's pulse_count is the controller's count: true pulses − missed + spurious."""
    faults = PulseFaults(missed_probability=0.05, seed=7)
    res = _run(_sc(faults=faults))
    n = res.trace.update.shape[0]
    missed, _, _ = faults.draws(pulse_draw_count(_sc(faults=faults), LOOP, n))
    n_missed = int(res.summary.missed_pulses)
    last = int(res.trace.pulse_count[-1]) + n_missed  # the last true pulse passed
    assert n_missed == int(np.sum(np.asarray(missed)[:last])) > 0
    faults = PulseFaults(spurious_probability=0.05, seed=7)
    res = _run(_sc(faults=faults))
    _, spur, _ = faults.draws(pulse_draw_count(_sc(faults=faults), LOOP, n))
    n_spur = int(res.summary.spurious_pulses)
    last = int(res.trace.pulse_count[-1]) - n_spur
    # the interval after the last pulse may or may not have reached its spurious event
    assert 0 < int(np.sum(np.asarray(spur)[:last])) <= n_spur <= int(np.sum(np.asarray(spur)[:last + 1]))


@pytest.mark.parametrize("key", ["missed_pulses", "spurious_pulses"])
def test_pulse_fault_indices_beyond_the_run_are_refused(key):
    # docs/timing.md §6: 200 samples of 4 ms at most 3 ω_r (max_speed_fraction) reach
    # ceil(201·T_s·3·ω_r·PPR/2π) = 1788 pulses; pulse 100000 can never happen.
    sc = _sc(faults=PulseFaults(**{key: (5, 100000)}))
    with pytest.raises(ValueError, match=f"encoder.faults.{key}: pulse 100000 is beyond the 1788 "):
        _run(sc)
    res = _run(_sc(faults=PulseFaults(**{key: (5,)})), trace=False)  # reachable: it runs
    assert int(res.summary.status) == 0
