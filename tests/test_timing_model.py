"""The timing data model of issue 20 (edcjax.timing; docs/timing.md §1, §2, §6).

- ExecutionTime: every form's sample(u) equals the formula of docs/timing.md §1 written here in numpy/scipy;
  its draws stay in support_s() and average to mean_s() (checked against quadrature where the floor
  bites); gradients with respect to base_s/spread_s are the pathwise ones; bad parameters are
  one-line ValueErrors naming the key. execution_time_from_cpuload reproduces cpuload's loads.
- Task/TaskSet/response_time_analysis: the errors; a textbook RTA example (feasible and not).
- Interference.finish_s against an independent, exact (fractions.Fraction) event-by-event
  fixed-priority preemptive scheduler written below (random task sets with offsets and lower-priority
  tasks, random starts over five hyperperiods, jobs longer than a hyperperiod): equal to 1e-12 s.
  At the synchronous release (critical instant) it equals the RTA's WCRT, and no start exceeds it.
  Its derivatives equal the exact finite differences of the scheduler; vmap and jit agree.
- UpdateTiming.uniforms and PulseFaults.draws exactly as docs/timing.md §1 and §6.
- The new Scenario fields: defaults None (the plain paths' structure is unchanged), zero drift is
  None, delay_s and timing exclusive, the wrap checked against the pulse interval.
"""

from __future__ import annotations

import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.stats

from edcjax import Scenario, stack
from edcjax.cpuload import (EventDrivenSpec, ProcessorModel, TimeDrivenBaselineSpec, baseline_load,
                            edc_load, pulse_rate_Hz)
from edcjax.timing import (ExecutionTime, Interference, PulseFaults, Task, TaskSet, UpdateTiming,
                           execution_time_from_cpuload, response_time_analysis)

jax.config.update("jax_enable_x64", True)

U_GRID = np.array([0.0, 1e-9, 0.1, 0.25, 0.5, 0.75, 0.9, 0.999, 1.0 - 2.0**-53])


# --------------------------------------------------------------------------- execution time


def _reference_sample(dist, b, s, u, values=None, weights=None):
    """docs/timing.md §1, written independently in numpy/scipy."""
    if dist == "constant":
        return np.full_like(u, b)
    if dist == "uniform":
        return b + s * u
    if dist == "normal":
        lo, hi = scipy.stats.norm.cdf(-3.0), scipy.stats.norm.cdf(3.0)
        return np.maximum(0.0, b + s * scipy.stats.norm.ppf(lo + u * (hi - lo)))
    if dist == "exponential":
        # log1p: log(1 − x) loses the relative accuracy of small x (u = 1e-9 in the grid)
        return b - s * np.log1p(-u * -np.expm1(-10.0))
    if dist == "discrete":
        w = np.asarray(weights if weights is not None else np.ones(len(values)), float)
        cum = np.cumsum(w / w.sum())
        i = np.minimum(np.array([np.sum(cum <= x) for x in u]), len(values) - 1)
        return np.asarray(values)[i]
    raise AssertionError(dist)


@pytest.mark.parametrize("dist", ["constant", "uniform", "normal", "exponential"])
@pytest.mark.parametrize("b, s", [(2e-5, 1e-5), (1e-5, 1e-5), (0.0, 3e-4)])
def test_sample_matches_semantics(dist, b, s):
    s = 0.0 if dist == "constant" else s  # a constant has no spread (refused otherwise)
    et = ExecutionTime(base_s=b, spread_s=s, distribution=dist)
    got = np.asarray(et.sample(jnp.asarray(U_GRID)))
    want = _reference_sample(dist, b, s, U_GRID)
    # 1e-12 relative: the formulas are the same, only Φ⁻¹'s and log's implementations differ
    # (jax's ndtri vs scipy's ppf agree to a few ulp, except in the far tail, clipped here at ±3σ).
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-20)


def test_discrete_and_sequence_match_semantics():
    values = np.array([1e-5, 4e-5, 2e-5])
    weights = np.array([1.0, 2.0, 1.0])  # cumulative 0.25, 0.75, 1.0
    et = ExecutionTime(distribution="discrete", values_s=jnp.asarray(values), weights=jnp.asarray(weights))
    u = np.array([0.0, 0.2499, 0.25, 0.5, 0.7499, 0.75, 0.99999])
    np.testing.assert_array_equal(np.asarray(et.sample(jnp.asarray(u))),
                                  _reference_sample("discrete", 0, 0, u, values, weights))
    # "i = number of cumulative weights ≤ u": u = 0.25 is already the second atom.
    assert float(et.sample(jnp.asarray(0.25))) == 4e-5
    eq = ExecutionTime(distribution="discrete", values_s=jnp.asarray(values))
    np.testing.assert_array_equal(np.asarray(eq.sample(jnp.asarray([0.0, 0.34, 0.67]))), values)

    seq = ExecutionTime(distribution="sequence", values_s=jnp.asarray(values))
    np.testing.assert_array_equal(np.asarray(seq.sample(jnp.zeros(7))), values[np.arange(7) % 3])
    np.testing.assert_array_equal(np.asarray(seq.sample(jnp.zeros(2), index=jnp.array([4, 9]))),
                                  values[[1, 0]])
    assert seq.mean_s() == pytest.approx(values.mean(), rel=1e-15)
    assert seq.support_s() == (1e-5, 4e-5)


@pytest.mark.parametrize("dist, b, s", [("uniform", 2e-5, 1e-5), ("normal", 2e-5, 1e-5),
                                        ("normal", 3e-5, 5e-6), ("exponential", 1e-5, 2e-5),
                                        ("constant", 5e-5, 0.0)])
def test_draws_within_support_and_mean(dist, b, s):
    et = ExecutionTime(base_s=b, spread_s=s, distribution=dist)
    n = 200_000
    c = np.asarray(et.sample(UpdateTiming(execution=et, seed=7).uniforms(n)))
    lo, hi = et.support_s()
    assert isinstance(lo, float) and isinstance(hi, float)
    assert c.min() >= lo and c.max() <= hi
    # 5 standard errors of the sample mean (a false alarm has probability 6e-7).
    se = c.std() / math.sqrt(n)
    assert abs(c.mean() - et.mean_s()) <= 5 * se + 1e-18


def test_normal_mean_with_floor_against_quadrature():
    # b < 3σ: the floor at 0 bites and raises the mean above b.
    b, s = 1e-5, 1e-5
    et = ExecutionTime(base_s=b, spread_s=s, distribution="normal")
    mass = scipy.stats.norm.cdf(3) - scipy.stats.norm.cdf(-3)
    ref, _ = scipy.integrate.quad(lambda z: max(0.0, b + s * z) * scipy.stats.norm.pdf(z) / mass, -3, 3,
                                  points=[-1.0], epsabs=1e-20, epsrel=1e-13)
    assert et.mean_s() > b
    assert et.mean_s() == pytest.approx(ref, rel=1e-10)  # quad's own accuracy is ~1e-13
    ex = ExecutionTime(base_s=0.0, spread_s=1.0, distribution="exponential")
    ref_e, _ = scipy.integrate.quad(lambda x: x * np.exp(-x) / (1 - np.exp(-10)), 0, 10, epsrel=1e-13)
    assert ex.mean_s() == pytest.approx(ref_e, rel=1e-12)


def test_sample_gradients_are_pathwise():
    u = UpdateTiming(execution=ExecutionTime(), seed=3).uniforms(1000)

    def mean_c(b, s, dist):
        return ExecutionTime(base_s=b, spread_s=s, distribution=dist).sample(u).mean()

    gb, gs = jax.grad(mean_c, argnums=(0, 1))(2e-5, 1e-5, "uniform")
    assert float(gb) == pytest.approx(1.0, rel=1e-14) and float(gs) == pytest.approx(float(u.mean()), rel=1e-12)
    gb, gs = jax.grad(mean_c, argnums=(0, 1))(1e-5, 1e-5, "normal")
    z = scipy.stats.norm.ppf(scipy.stats.norm.cdf(-3) + np.asarray(u) * (1 - 2 * scipy.stats.norm.cdf(-3)))
    alive = 1e-5 + 1e-5 * z > 0
    assert float(gb) == pytest.approx(alive.mean(), rel=1e-12)
    assert float(gs) == pytest.approx((z * alive).mean(), rel=1e-9)
    gb, gs = jax.grad(mean_c, argnums=(0, 1))(1e-5, 2e-5, "exponential")
    assert float(gs) == pytest.approx(float(-jnp.log1p(-u * (1 - math.exp(-10))).mean()), rel=1e-12)
    # batched distributions under vmap
    bs = jnp.array([1e-5, 2e-5, 3e-5])
    batched = jax.vmap(lambda b: ExecutionTime(base_s=b, spread_s=1e-5, distribution="uniform").sample(u[:4]))(bs)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(bs)[:, None] + 1e-5 * np.asarray(u[:4]), rtol=1e-15)


@pytest.mark.parametrize("kwargs, match", [
    (dict(base_s=-1e-6), r"^controller\.timing\.execution_time_s must be >= 0"),
    (dict(spread_s=-1e-6, distribution="uniform"), r"^controller\.timing\.execution_spread_s must be >= 0"),
    (dict(base_s=float("nan")), r"^controller\.timing\.execution_time_s must be >= 0 and finite"),
    (dict(base_s=1e-5, spread_s=1e-6), r"^controller\.timing\.execution_spread_s must be 0 with .*constant"),
    (dict(distribution="gamma"), r"^controller\.timing\.execution_distribution must be one of"),
    (dict(distribution="discrete"), r"^controller\.timing\.execution_values_s is required"),
    (dict(distribution="sequence", values_s=jnp.array([1e-5, -1e-5])),
     r"^controller\.timing\.execution_values_s must be >= 0"),
    (dict(distribution="uniform", values_s=jnp.array([1e-5])), r"execution_values_s is only used by"),
    (dict(distribution="discrete", values_s=jnp.array([1e-5, 2e-5]), weights=jnp.array([1.0])),
     r"execution_weights must have one weight per value"),
    (dict(distribution="discrete", values_s=jnp.array([1e-5, 2e-5]), weights=jnp.array([0.0, 0.0])),
     r"execution_weights must not all be 0"),
])
def test_execution_time_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ExecutionTime(where="controller.timing", **kwargs)


@pytest.mark.parametrize("processor", [ProcessorModel(), ProcessorModel.software_float(),
                                       ProcessorModel(clock_Hz=8e6)])
def test_execution_time_from_cpuload_reproduces_the_load(processor):
    for ppr in (1, 4):
        c = execution_time_from_cpuload("event_driven", processor, ppr=ppr)
        for w in (200.0, 388.0, 500.0):
            # the ISR's utilisation C·(pulse rate) is cpuload's edc_load at that speed
            assert c * float(pulse_rate_Hz(w, ppr)) == pytest.approx(
                edc_load(w, EventDrivenSpec(ppr=ppr), processor), rel=1e-14)
    spec = EventDrivenSpec(schedule_online=True)
    c = execution_time_from_cpuload("controller", processor, spec=spec)
    assert c * float(pulse_rate_Hz(388.0)) == pytest.approx(edc_load(388.0, spec, processor), rel=1e-14)
    cb = execution_time_from_cpuload("baseline", processor)
    hw = TimeDrivenBaselineSpec(hardware_capture=True)  # the sample interrupt alone
    assert cb / hw.Ts_s == pytest.approx(baseline_load(388.0, hw, processor), rel=1e-14)
    et = ExecutionTime.from_cpuload("event_driven", processor, spread_s=1e-6)
    assert et.distribution == "uniform" and float(et.base_s) == execution_time_from_cpuload("event_driven", processor)
    assert ExecutionTime.from_cpuload("baseline", processor).distribution == "constant"
    with pytest.raises(ValueError, match="kind must be"):
        execution_time_from_cpuload("observer", processor)


# --------------------------------------------------------------------------- update timing, faults


def test_uniforms_and_update_timing_checks():
    et = ExecutionTime(base_s=1e-5)
    t = UpdateTiming(execution=et, seed=11)
    np.testing.assert_array_equal(np.asarray(t.uniforms(5)),
                                  np.asarray(jax.random.uniform(jax.random.key(11), (5,), jnp.float64)))
    assert t.uniforms(3, jnp.float32).dtype == jnp.float32
    assert t.seed.dtype == jnp.int32 and t.overrun == "skip" and t.policy == "asap"
    seeds = jnp.array([1, 2], jnp.int32)
    batched = jax.vmap(lambda s: UpdateTiming(execution=et, seed=s).uniforms(4))(seeds)
    np.testing.assert_array_equal(np.asarray(batched[1]), np.asarray(UpdateTiming(execution=et, seed=2).uniforms(4)))
    UpdateTiming(execution=et, policy="fixed", fixed_delay_s=1e-3, overrun="queue")
    # the permission for a fixed delay beyond the update period (docs/timing.md §3): static,
    # off by default, the config's key name
    assert t.allow_beyond_period is False
    allowed = UpdateTiming(execution=et, policy="fixed", fixed_delay_s=1e-3, allow_beyond_period=True)
    plain = UpdateTiming(execution=et, policy="fixed", fixed_delay_s=1e-3)
    assert allowed.allow_beyond_period is True
    # static: no extra leaf, a different tree structure (so a different compiled program)
    assert len(jax.tree.leaves(allowed)) == len(jax.tree.leaves(plain))
    assert jax.tree.structure(allowed) != jax.tree.structure(plain)
    for kw, match in [(dict(policy="fixed"), r'^baseline\.timing\.policy = "fixed" needs fixed_delay_s'),
                      (dict(fixed_delay_s=1e-3), r"^baseline\.timing\.fixed_delay_s is only used by"),
                      (dict(policy="fixed", fixed_delay_s=-1e-3), r"^baseline\.timing\.fixed_delay_s must be >= 0"),
                      (dict(policy="late"), r"^baseline\.timing\.policy must be one of asap, fixed"),
                      (dict(overrun="drop"), r"^baseline\.timing\.overrun must be one of skip, abort, queue"),
                      (dict(seed=1.5), r"seed must be an integer"),
                      (dict(allow_beyond_period="yes"),
                       r"^baseline\.timing\.allow_beyond_period must be true or false")]:
        with pytest.raises(ValueError, match=match):
            UpdateTiming(execution=et, where="baseline.timing", **kw)


def test_pulse_fault_draws_follow_semantics():
    n, seed = 2000, 5
    f = PulseFaults(missed_pulses=[3, 7], missed_probability=0.05, spurious_pulses=[0, 4],
                    spurious_probability=0.02, seed=seed)
    missed, spurious, alpha = f.draws(n)
    key = jax.random.key(seed)
    um = np.asarray(jax.random.uniform(jax.random.fold_in(key, 0), (n,)))
    us = np.asarray(jax.random.uniform(jax.random.fold_in(key, 1), (n,)))
    ua = np.asarray(jax.random.uniform(jax.random.fold_in(key, 2), (n,)))
    k1, k0 = np.arange(1, n + 1), np.arange(n)
    np.testing.assert_array_equal(np.asarray(missed), np.isin(k1, [3, 7]) | (um < 0.05))
    np.testing.assert_array_equal(np.asarray(spurious), np.isin(k0, [0, 4]) | (us < 0.02))
    np.testing.assert_array_equal(np.asarray(alpha), ua)
    assert bool(missed[2]) and bool(missed[6]) and bool(spurious[0]) and bool(spurious[4])

    only = PulseFaults(missed_pulses=[1], spurious_pulses=[2], position_fraction=0.3, window=(0.5, 1.5))
    m, s, a = only.draws(4)
    assert np.asarray(m).tolist() == [True, False, False, False]
    assert np.asarray(s).tolist() == [False, False, True, False]
    np.testing.assert_array_equal(np.asarray(a), 0.3)
    assert only.detects and only.has_missed and only.has_spurious
    assert not PulseFaults().has_missed and not PulseFaults().detects


@pytest.mark.parametrize("kwargs, match", [
    (dict(missed_pulses=[0]), r"^baseline\.missed_pulses must be pulse numbers >= 1, got 0"),
    (dict(spurious_pulses=[-1]), r"^baseline\.spurious_pulses must be pulse numbers >= 0"),
    (dict(missed_pulses=[1.5]), r"^baseline\.missed_pulses must be a list of integer"),
    (dict(missed_probability=1.0), r"^baseline\.missed_pulse_probability must be in \[0, 1\)"),
    (dict(spurious_probability=-0.1), r"^baseline\.spurious_pulse_probability must be in \[0, 1\)"),
    (dict(position_fraction=1.0), r"^baseline\.spurious_position_fraction must be in \(0, 1\)"),
    (dict(window=(1.5, 0.5)), r"^baseline\.pulse_check_window must have lo < hi"),
    (dict(window=(0.0, 1.5)), r"^baseline\.pulse_check_window lo must be > 0"),
])
def test_pulse_fault_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PulseFaults(where="baseline", **kwargs)


# --------------------------------------------------------------------------- tasks and RTA


def test_taskset_errors_and_hyperperiod():
    ts = TaskSet([Task("a", 1e-3, 1e-4, 1), Task("b", 2.5e-3, 1e-4, 2), Task("c", 4e-3, 1e-4, 3, 1e-3)])
    assert ts.hyperperiod_s() == pytest.approx(0.02, rel=1e-15)
    assert ts.utilisation() == pytest.approx(0.1 + 0.04 + 0.025, rel=1e-14)
    for make, match in [
        (lambda: Task("a", 0.0, 1e-4, 1), r"^processor\.tasks\['a'\]\.period_s must be > 0"),
        (lambda: Task("a", -1e-3, 1e-4, 1), r"^processor\.tasks\['a'\]\.period_s must be > 0"),
        (lambda: Task("a", 1e-3, -1e-4, 1), r"^processor\.tasks\['a'\]\.execution_time_s must be >= 0"),
        (lambda: Task("a", 1e-3, 1e-4, 1, 1e-3), r"offset_s \(0.001 s\) must be below its period_s"),
        (lambda: Task("a", 1e-3, 1e-4, 1.0), r"priority must be an integer"),
        (lambda: TaskSet([Task("a", 1e-3, 1e-4, 1), Task("b", 2e-3, 1e-4, 1)]),
         r"^processor\.tasks: tasks 'a' and 'b' share priority 1"),
        (lambda: TaskSet([Task("a", 1e-3, 6e-4, 1), Task("b", 2e-3, 1e-3, 2)]),
         r"^processor\.tasks: utilisation 1\.1 > 1"),
        (lambda: TaskSet([Task("a", 1.000001, 0.0, 1), Task("b", 0.999999, 0.0, 2)]).hyperperiod_s(),
         r"more than 1,000,000 releases"),
        (lambda: TaskSet([Task("a", 1e-7, 0.0, 1)]).hyperperiod_s(), r"below the 1 µs grid"),
        (lambda: Interference.from_tasks(ts, 2), r"\['b'\]\.priority 2 equals the controller's interrupt"),
        (lambda: Interference.from_tasks([Task("a", 1e-3, 1e-3, 1)], 5), r"would never finish"),
        (lambda: ts.check_utilisation(1e-3, 9e-4), r"utilisation with the controller's interrupt 1\.065 > 1"),
    ]:
        with pytest.raises(ValueError, match=match):
            make()
    assert Interference.from_tasks(ts, 0) is None  # nothing more urgent than priority 0


def test_rta_textbook_example():
    # Buttazzo, Hard Real-Time Computing Systems, RTA example: (C, T) = (1, 4), (2, 6), (3, 10) →
    # R = 1, 3, 10 (R3: 6 → 7 → 9 → 10 → 10). Times in ms, the third one is the ISR.
    ms = 1e-3
    tasks = [Task("t1", 4 * ms, 1 * ms, 1), Task("t2", 6 * ms, 2 * ms, 2), Task("low", 20 * ms, 1 * ms, 9)]
    df = response_time_analysis(tasks, 10 * ms, 3 * ms, 5)
    assert list(df["name"]) == ["t1", "t2", "controller_isr", "low"]
    # low (C = 1, T = 20) below the ISR: R = 7 → 10 → 11 → 14 → 17 → 18 → 18 ms
    np.testing.assert_allclose(df["wcrt_s"], [1 * ms, 3 * ms, 10 * ms, 18 * ms], rtol=1e-14)
    assert df["feasible"].all()
    # with a 15 ms period its iteration passes the deadline at 17 ms: infeasible, R = inf
    tight = response_time_analysis(tasks[:2] + [Task("low", 15 * ms, 1 * ms, 9)], 10 * ms, 3 * ms, 5)
    assert tight["feasible"].tolist() == [True, True, True, False] and math.isinf(tight["wcrt_s"][3])
    u = 1 / 4 + 2 / 6 + 3 / 10 + 1 / 20
    assert df.attrs["total_utilisation"] == pytest.approx(u, rel=1e-14)
    np.testing.assert_allclose(df["total_utilisation"], u, rtol=1e-14)
    np.testing.assert_allclose(df["deadline_s"], df["period_s"])
    # the in-loop model at the critical instant gives the same 10 ms
    inter = Interference.from_tasks(tasks, 5)
    assert float(inter.finish_s(0.0, 3 * ms)) == pytest.approx(10 * ms, abs=1e-15)
    # one more 0.5 ms and R exceeds the 10 ms deadline (6.5 → 9.5 → 10.5): infeasible
    bad = response_time_analysis(tasks, 10 * ms, 3.5 * ms, 5)
    assert not bool(bad["feasible"][2]) and math.isinf(bad["wcrt_s"][2])


# --------------------------------------------------------------------------- exact scheduler (test only)


def simulate_isr_finish(tasks, isr_priority, start, c_isr):
    """Independent event-by-event fixed-priority preemptive scheduler in exact rational arithmetic.

    Every task (more and less urgent than the ISR) releases jobs at offset + n·period from t = 0;
    one ISR job is released at ``start`` needing ``c_isr``; at every instant the most urgent
    pending job runs. Returns the ISR job's finish time (a Fraction). A job finishing at the same
    instant as a release finishes first (the release does not delay it)."""
    us = Fraction(1, 1_000_000)
    per = [round(t.period_s * 1e6) * us for t in tasks]
    nxt = [round(t.offset_s * 1e6) * us for t in tasks]
    cost = [Fraction(t.execution_time_s) for t in tasks]
    prio = [t.priority for t in tasks]
    start, c_isr = Fraction(start), Fraction(c_isr)
    pending = []  # [priority, remaining, is_isr]
    isr_released = False
    t = Fraction(0)
    while True:
        for i in range(len(tasks)):
            while nxt[i] <= t:
                if cost[i] > 0:
                    pending.append([prio[i], cost[i], False])
                nxt[i] += per[i]
        if not isr_released and start <= t:
            pending.append([isr_priority, c_isr, True])
            isr_released = True
            if c_isr == 0 and not any(p[0] < isr_priority for p in pending):
                return t
        next_event = min(nxt + ([start] if not isr_released else []))
        if not pending:
            t = next_event
            continue
        job = min(pending, key=lambda p: p[0])
        run = min(job[1], next_event - t)
        t += run
        job[1] -= run
        if job[1] == 0:
            pending.remove(job)
            if job[2]:
                return t
            isr = [p for p in pending if p[2]]
            if isr and isr[0][1] == 0 and not any(p[0] < isr_priority for p in pending):
                return t  # a zero-length ISR job waiting for the more urgent work to clear


def random_taskset(rng, n_tasks, util, with_offsets=True):
    periods_us = rng.choice([200, 250, 400, 500, 1000, 1250, 2000, 2500, 5000], size=n_tasks)
    share = rng.dirichlet(np.ones(n_tasks)) * util
    prios = rng.permutation(np.arange(1, 2 * n_tasks + 2, 2))[:n_tasks]  # odd; the ISR gets an even one
    tasks = []
    for i in range(n_tasks):
        p = int(periods_us[i]) * 1e-6
        off = int(rng.integers(0, periods_us[i])) * 1e-6 if with_offsets else 0.0
        tasks.append(Task(f"task{i}", p, float(share[i] * p), int(prios[i]), off))
    return tasks


@pytest.mark.parametrize("case", range(10))
def test_finish_matches_event_by_event_scheduler(case):
    rng = np.random.default_rng(100 + case)
    n = int(rng.integers(1, 5))
    tasks = random_taskset(rng, n, util=float(rng.uniform(0.3, 0.9)))
    # even numbers between the tasks' odd ones: mostly tasks on both sides of the ISR
    isr_priority = int(rng.choice(np.arange(2, 2 * n + 1, 2)))
    inter = Interference.from_tasks(tasks, isr_priority)
    if inter is None:  # the ISR is the most urgent: f = s + C, nothing to check against tasks
        isr_priority = max(t.priority for t in tasks) + 1
        inter = Interference.from_tasks(tasks, isr_priority)
    h = inter.hyperperiod_s
    starts = np.concatenate([rng.uniform(0, 5 * h, 12), [0.0, h, 2 * h, 3.5 * h]])
    # short jobs, and a few as long as one or two hyperperiods (finish far beyond the table's 2H)
    execs = np.concatenate([rng.uniform(0, 3e-4, 10), rng.uniform(0.5 * h, 2 * h, 4), [0.0, 0.0]])
    got = np.asarray(jax.jit(lambda i, s, c: i.finish_s(s, c))(inter, jnp.asarray(starts), jnp.asarray(execs)))
    want = np.array([float(simulate_isr_finish(tasks, isr_priority, s, c)) for s, c in zip(starts, execs)])
    # 1e-12 s: the model is exact; float64 rounding of sums of ~1e4 terms of ≤ 10 ms is ~1e-15 s.
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.all(got >= starts + execs - 1e-15)


@pytest.mark.parametrize("case", range(4))
def test_wcrt_is_the_critical_instant(case):
    rng = np.random.default_rng(200 + case)
    n = int(rng.integers(1, 5))
    tasks = random_taskset(rng, n, util=float(rng.uniform(0.3, 0.85)), with_offsets=False)
    isr_priority = max(t.priority for t in tasks) + 1  # all tasks preempt it
    inter = Interference.from_tasks(tasks, isr_priority)
    h = inter.hyperperiod_s
    c_isr = float(rng.uniform(1e-5, 0.1 * h))
    df = response_time_analysis(tasks, 100 * h, c_isr, isr_priority)
    wcrt = float(df.loc[df["name"] == "controller_isr", "wcrt_s"].iloc[0])
    # synchronous release at t = 0: the critical instant; the in-loop model and the scheduler give it
    assert float(inter.finish_s(0.0, c_isr)) == pytest.approx(wcrt, abs=1e-12)
    assert float(simulate_isr_finish(tasks, isr_priority, 0.0, c_isr)) == pytest.approx(wcrt, abs=1e-12)
    starts = jnp.asarray(rng.uniform(0, 3 * h, 400))
    resp = np.asarray(inter.response_s(starts, c_isr))
    assert np.all(resp <= wcrt + 1e-12) and np.all(resp >= c_isr - 1e-15)
    # steady state: a start moved by whole hyperperiods (up to 10⁴ H) has the same response
    shifted = np.asarray(inter.response_s(starts + h * 10_000, c_isr))
    np.testing.assert_allclose(shifted[np.asarray(starts) >= h], resp[np.asarray(starts) >= h], atol=1e-12)


def test_finish_gradients_equal_exact_finite_differences():
    rng = np.random.default_rng(7)
    tasks = random_taskset(rng, 3, util=0.7)
    isr_priority = max(t.priority for t in tasks) + 1
    inter = Interference.from_tasks(tasks, isr_priority)
    h = inter.hyperperiod_s
    eps = Fraction(1, 10**12)  # exact central differences of the rational scheduler: exact slopes
    grads = jax.jit(jax.grad(lambda i, s, c: i.finish_s(s, c), argnums=(0, 1, 2)))
    for s, c in zip(rng.uniform(0, 3 * h, 5), rng.uniform(1e-5, 1e-3, 5)):
        g_i, g_s, g_c = grads(inter, s, c)
        g_tasks = g_i.execution_time_s
        fd_s = (simulate_isr_finish(tasks, isr_priority, Fraction(s) + eps, c)
                - simulate_isr_finish(tasks, isr_priority, Fraction(s) - eps, c)) / (2 * eps)
        fd_c = (simulate_isr_finish(tasks, isr_priority, s, Fraction(c) + eps)
                - simulate_isr_finish(tasks, isr_priority, s, Fraction(c) - eps)) / (2 * eps)
        assert float(g_s) == pytest.approx(float(fd_s), abs=1e-9)
        assert float(g_c) == pytest.approx(float(fd_c), abs=1e-9)
        for i, t in enumerate(tasks):  # all preempt the ISR here, in from_tasks' order
            up = [Task(x.name, x.period_s, Fraction(x.execution_time_s) + (eps if x is t else 0), x.priority,
                       x.offset_s) for x in tasks]
            dn = [Task(x.name, x.period_s, Fraction(x.execution_time_s) - (eps if x is t else 0), x.priority,
                       x.offset_s) for x in tasks]
            fd = (simulate_isr_finish(up, isr_priority, s, c) - simulate_isr_finish(dn, isr_priority, s, c)) / (2 * eps)
            assert float(g_tasks[i]) == pytest.approx(float(fd), abs=1e-9)


def test_interference_batches_under_vmap():
    tasks = [Task("a", 1e-3, 2e-4, 0), Task("b", 2.5e-3, 3e-4, 2, 1e-4)]
    i1 = Interference.from_tasks(tasks, 3)
    i2 = Interference.from_tasks([Task("a", 1e-3, 1e-4, 0), Task("b", 2.5e-3, 6e-4, 2, 1e-4)], 3)
    both = jax.tree.map(lambda *x: jnp.stack(x), i1, i2)
    s = jnp.array([1.05e-3, 7.3e-3])
    finish = jax.jit(lambda i, s: i.finish_s(s, 1e-4))
    got = jax.jit(jax.vmap(finish))(both, s)
    np.testing.assert_allclose(np.asarray(got), [float(finish(i1, s[0])), float(finish(i2, s[1]))],
                               rtol=0, atol=1e-15)
    assert i1.n_releases == 2 * (5 + 2)
    assert float(i1.utilisation()) == pytest.approx(0.2 + 0.12, rel=1e-14)


# --------------------------------------------------------------------------- scenario fields


def test_scenario_fields():
    plain = Scenario.build(speed_rad_s=388.0)
    assert plain.actuator.timing is None and plain.encoder.faults is None
    assert plain.encoder.clock_drift_ppm is None and plain.encoder.timer_wrap_s is None
    # concrete zero drift is "none" (the plain path's structure); a nonzero one is a leaf
    assert jax.tree.structure(Scenario.build(speed_rad_s=388.0, clock_drift_ppm=0.0)) == jax.tree.structure(plain)
    timing = UpdateTiming(execution=ExecutionTime(base_s=1e-4, spread_s=5e-5, distribution="uniform"),
                          interference=Interference.from_tasks([Task("a", 1e-3, 1e-4, 0)], 1), seed=2)
    sc = Scenario.build(speed_rad_s=388.0, timing=timing, clock_drift_ppm=50.0, timer_wrap_s=0.065536,
                        timer_resolution_s=1e-6, faults=PulseFaults(missed_pulses=[3], window=(0.5, 1.5)))
    assert float(sc.encoder.clock_drift_ppm) == 50.0 and sc.actuator.timing.seed.dtype == jnp.int32
    batch = stack([sc, sc.replace(actuator=sc.actuator.replace(
        timing=UpdateTiming(execution=ExecutionTime(base_s=2e-4, spread_s=5e-5, distribution="uniform"),
                            interference=Interference.from_tasks([Task("a", 1e-3, 1e-4, 0)], 1), seed=3)))])
    np.testing.assert_array_equal(np.asarray(batch.actuator.timing.seed), [2, 3])
    assert batch.actuator.timing.interference.execution_time_s.shape == (2, 1)
    with pytest.raises(ValueError, match=r"^actuator\.delay_s and actuator\.timing are exclusive"):
        Scenario.build(speed_rad_s=388.0, timing=timing, delay_s=1e-4)
    Scenario.build(speed_rad_s=388.0, timing=timing, delay_s=0.0)  # zero delay is "none"
    with pytest.raises(ValueError, match=r"^encoder\.timer_wrap_s \(0\.01 s\) must exceed the pulse interval"):
        Scenario.build(speed_rad_s=388.0, timer_wrap_s=0.01)
    with pytest.raises(ValueError, match=r"^encoder\.timer_wrap_s must exceed encoder\.timer_resolution_s"):
        Scenario.build(speed_rad_s=388.0, timer_wrap_s=0.5, timer_resolution_s=0.5)
    with pytest.raises(ValueError, match=r"^encoder\.timer_wrap_s must be > 0"):
        Scenario.build(speed_rad_s=388.0, timer_wrap_s=-1.0)
    with pytest.raises(ValueError, match=r"^encoder\.clock_drift_ppm must be finite"):
        Scenario.build(speed_rad_s=388.0, clock_drift_ppm=float("inf"))
    with pytest.raises(ValueError, match=r"^actuator\.timing must be an UpdateTiming"):
        Scenario.build(speed_rad_s=388.0, timing=ExecutionTime(base_s=1e-4))
    # built under vmap (traced leaves are checked outside, not refused)
    drifts = jax.vmap(lambda r: Scenario.build(speed_rad_s=388.0, clock_drift_ppm=r).encoder.clock_drift_ppm)(
        jnp.array([10.0, -20.0]))
    np.testing.assert_array_equal(np.asarray(drifts), [10.0, -20.0])


def test_boundaries_release_at_finish_and_zero_jobs():
    ms = 1e-3
    inter = Interference.from_tasks([Task("t1", 4 * ms, 1 * ms, 1)], 2)
    # W(0) = 1 ms (t1 released with the job), C = 3 ms: f = 4 ms, exactly t1's next release,
    # which is in (s, f] but not in the open (s, f): it does not delay the finished job.
    assert float(inter.finish_s(0.0, 3 * ms)) == 4 * ms
    # a job of zero length waits for the backlog (docs/timing.md §2), none when the CPU is free
    assert float(inter.finish_s(0.5 * ms, 0.0)) == pytest.approx(1 * ms, abs=1e-15)
    assert float(inter.finish_s(2 * ms, 0.0)) == 2 * ms
    # a start at a release includes it (W jumps at the release); just before, it is in (s, f)
    assert float(inter.finish_s(4 * ms, 1 * ms)) == pytest.approx(6 * ms, abs=1e-15)
    assert float(inter.finish_s(4 * ms - 1e-9, 1 * ms)) == pytest.approx(6 * ms - 1e-9, abs=1e-15)
    # non-finite input stops the iteration instead of looping
    assert math.isinf(float(inter.finish_s(0.0, math.inf)))
    assert math.isnan(float(inter.finish_s(0.0, math.nan)))
