"""Update timing, clocks and pulse faults (issue 20): the JAX loops against the scipy references.

The references (:mod:`edcjax.reference`, :mod:`edcjax.reference_timedriven`) import nothing
from edcjax or jax. They take the per-update execution times as a given sequence
(``controller.timing.execution_sequence_s`` / ``baseline.timing.execution_sequence_s``), run
their own event-by-event fixed-priority preemptive schedulers (two different algorithms: a
release-by-release backlog walk in the event-driven reference, Reich's formula and the
response-time fixed point in the baseline's), integrate with DOP853 (rtol 1e-12 / 1e-11)
stopped at every pulse angle (terminal event) and at every job finish and output instant, so
a voltage switch anywhere, also beyond the next pulse, is exact to the solver's ~1e-13 s.

The JAX loops get the same sequence through ``ExecutionTime(distribution="sequence",
values_s=…)`` and the same scenario through ``edcjax.simulate``.

Tolerances (float64):

* position error 1e-6 rad at every true pulse (event-driven) and at every sample (baseline),
  the issue's figure. What it bounds is the JAX path's fixed-step RK4 truncation error: the
  event-driven loop integrates each part of a pulse interval up to an output switch in time
  and the rest in angle, S = 16 sub-steps each (h ≤ 0.39 rad at 1 PPR, ≤ 0.25 ms), the
  baseline 8 sub-steps per 4 ms sample cut at the switches; a random delay sequence only
  moves the cut points. The reference's own error is ≤ 1e-10 rad (its timed loop with a
  constant sequence reproduces its plain delayed loop to that, test below). Measured
  (2026-12-17, x64): event-driven ≤ 7.7e-12 rad on every timed case, 1.3e-10 rad with the
  2π slips of the missed pulses; baseline ≤ 1.1e-12 rad. The bound has 4 orders of margin
  for the integrator; the timing itself is held by the delays below.
* delays (release → output) 1e-9 s: sums of given execution times, the hp tasks' work and
  located pulse times (1e-6 rad / ω_r = 2.6e-9 s at 388 rad/s); measured ≤ 1.4e-14 s with
  competing tasks, ≤ 1.1e-16 s without.
* counts (overruns, skipped, late, spurious, rejected, corrected, missed) exactly; the
  summary's mean/max delay 1e-12 s.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import reference as ref_ed
from edcjax import reference_timedriven as ref_td
from edcjax.reference import simulate_reference
from edcjax.reference_timedriven import simulate_timedriven_reference
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.timing import ExecutionTime, Interference, PulseFaults, Task, UpdateTiming

jax.config.update("jax_enable_x64", True)

SPEED = 388.0
T_PULSE = 2.0 * math.pi / SPEED  # the event-driven update period at 1 PPR [s]
T_S = 4e-3  # the baseline's sample period [s]

# The event-driven scenario: H_c2 at 388 rad/s, 1 PPR, a load and a slow sinusoid (so the
# loop is never at rest), 120 pulses (0.3 s) of which 20 settle.
ED_SPEC = {
    "motor": {"inertia_kgm2": 1.83e-4, "torque_constant_Nm_per_A": 0.028,
              "resistance_ohm": 1.0, "damping_Nms_per_rad": 3.0e-5},
    "encoder": {"ppr": 1},
    "reference": {"speed_rad_s": SPEED},
    "controller": {"type": "Hc2"},
    "disturbance": {"load_Nm": 2e-3, "sine": [{"amplitude_Nm": 1e-3, "freq_rad_per_rad": 0.05,
                                                "phase_rad": 0.4}]},
    "simulation": {"n_pulses": 120, "settle_pulses": 20, "substeps": 16},
}
# The baseline: ObserverPD on 12 PPR at T_s = 4 ms, 100 samples (0.4 s), 1 µs timer.
TD_SPEC = {
    "motor": dict(ED_SPEC["motor"]),
    "reference": {"speed_rad_s": SPEED},
    "disturbance": dict(ED_SPEC["disturbance"]),
    "baseline": {"ppr": 12, "timer_resolution_s": 1e-6, "substeps": 8},
    "simulation": {"n_samples": 100, "settle_samples": 20},
}
SEEDS = (3, 17, 2026)


def _random_fractions(seed: int, n: int, hi: float = 0.9) -> np.ndarray:
    """Per-update delays as fractions of the update period, uniform on [0, hi): the physically
    meaningful range of an update that finishes within its period (0–90 %)."""
    return np.random.default_rng(seed).uniform(0.0, hi, n)


def _ed(**encoder) -> dict:
    spec = copy.deepcopy(ED_SPEC)
    spec["encoder"].update(encoder)
    return spec


def _td(**baseline) -> dict:
    spec = copy.deepcopy(TD_SPEC)
    spec["baseline"].update(baseline)
    return spec


# ================================================================================================
# the references on their own (no JAX)
# ================================================================================================
@pytest.mark.parametrize("tau_fraction", [0.0, 0.3, 0.9])
def test_event_driven_reference_constant_sequence_is_its_plain_delay(tau_fraction):
    """Deterministic limit inside the reference: the timed loop (time events, scheduler) with
    a constant sequence τ reproduces the plain loop's ``controller.delay_s = τ`` (a different
    code path: one solve_ivp per part of each interval). 1e-10 rad: both solvers at
    rtol 1e-12, split at different points (measured ≤ 1e-11 rad)."""
    tau = tau_fraction * T_PULSE
    plain = copy.deepcopy(ED_SPEC)
    plain["controller"]["delay_s"] = tau
    timed = copy.deepcopy(ED_SPEC)
    timed["controller"]["timing"] = {"execution_sequence_s": [tau]}
    a, b = simulate_reference(plain), simulate_reference(timed)
    assert a.status == b.status == 0
    np.testing.assert_array_equal(a.pulse, b.pulse)
    np.testing.assert_allclose(b.position_error_rad, a.position_error_rad, rtol=0, atol=1e-10)
    upd = b.extras["updates"]
    np.testing.assert_allclose(upd["delay_s"], tau, rtol=0, atol=1e-13)
    assert upd["applied"][:-1].all() and upd["applied"][-1] == (tau == 0.0)  # the last acts after the run
    assert b.extras["timing"]["overruns"] == 0


@pytest.mark.parametrize("tau_fraction", [0.0, 0.5])
def test_baseline_reference_constant_sequence_is_its_plain_delay(tau_fraction):
    tau = tau_fraction * T_S
    a = simulate_timedriven_reference(_td(delay_s=tau))
    b = simulate_timedriven_reference(_td(timing={"execution_sequence_s": [tau]}))
    assert a.status == b.status == 0
    np.testing.assert_allclose(b.position_error_rad, a.position_error_rad, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.u_V, a.u_V, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(b.pulse_count, a.pulse_count)


def _random_tasks(rng, n_tasks: int) -> list[tuple[float, float, float]]:
    """(offset, period, C): periods on a 1 µs grid, offsets below the period, load ≤ 0.6."""
    periods = rng.integers(200, 3000, n_tasks) * 1e-6
    load = rng.uniform(0.1, 0.6) * rng.dirichlet(np.ones(n_tasks))
    return [(float(rng.integers(0, int(round(p * 1e6)))) * 1e-6, float(p), float(u * p))
            for p, u in zip(periods, load)]


@pytest.mark.parametrize("seed", SEEDS)
def test_the_two_reference_schedulers_agree(seed):
    """Item 2, two independent algorithms: the event-driven reference's release-by-release walk
    against the baseline reference's Reich formula + response-time fixed point, on random task
    sets and random (non-decreasing) starts over 30 ms. 1e-12 s: float rounding of sums of
    ≤ a few hundred terms of ≤ 3 ms."""
    rng = np.random.default_rng(seed)
    tasks = _random_tasks(rng, int(rng.integers(1, 4)))
    walk = ref_ed._PreemptingWork(tasks)
    fixed_point = ref_td._HigherPriorityLoad(
        [{"offset_s": o, "period_s": p, "execution_time_s": c, "priority": 0} for o, p, c in tasks], 1)
    starts = np.sort(rng.uniform(0.0, 0.03, 200))
    execs = rng.uniform(0.0, 2e-3, 200)
    f_walk = np.array([walk.finish(s, c) for s, c in zip(starts, execs)])
    f_fp = np.array([fixed_point.finish(s, c) for s, c in zip(starts, execs)])
    np.testing.assert_allclose(f_walk, f_fp, rtol=0, atol=1e-12)
    assert np.all(f_walk >= starts + execs - 1e-15)
    assert np.any(f_walk > starts + execs + 1e-6)  # the tasks did preempt


@pytest.mark.parametrize("seed", SEEDS)
def test_reference_scheduler_against_the_model_interference(seed):
    """The reference's scheduler against :meth:`edcjax.timing.Interference.finish_s` (the
    loops' exact finish time, folded modulo the hyperperiod after the first one), on starts
    over 6 hyperperiods. 1e-12 s: float rounding only (both are the exact semantics)."""
    rng = np.random.default_rng(seed)
    n_tasks = int(rng.integers(1, 4))
    # periods with a short hyperperiod (≤ 10 ms), offsets on the 1 µs grid below the period
    periods = rng.choice([200, 250, 400, 500, 1000, 1250, 2000, 2500], n_tasks, replace=False) * 1e-6
    load = rng.uniform(0.1, 0.6) * rng.dirichlet(np.ones(n_tasks))
    tasks = [(float(rng.integers(0, int(round(p * 1e6)))) * 1e-6, float(p), float(u * p))
             for p, u in zip(periods, load)]
    model = Interference.from_tasks([Task(f"t{i}", p, c, i, o) for i, (o, p, c) in enumerate(tasks)],
                                    len(tasks))
    walk = ref_ed._PreemptingWork(tasks)
    starts = np.sort(rng.uniform(0.0, 6.0 * model.hyperperiod_s, 300))
    execs = rng.uniform(0.0, 2e-3, 300)
    f_ref = np.array([walk.finish(s, c) for s, c in zip(starts, execs)])
    f_jax = np.asarray(model.finish_s(jnp.asarray(starts), jnp.asarray(execs)))
    np.testing.assert_allclose(f_jax, f_ref, rtol=0, atol=1e-12)


def test_reference_overrun_policies_by_hand():
    """The bookkeeping of item 4 on a sequence whose fates can be read off: C (in pulse periods)
    0.3, 0.5, 1.4, 0.2, 0.6, 2.3, 0.1, 0.4 (repeating). The speed stays within ±1 % of ω_r, so a
    job of 1.4 periods overruns one release and one of 2.3 overruns two."""
    seq = list(np.array([0.3, 0.5, 1.4, 0.2, 0.6, 2.3, 0.1, 0.4]) * T_PULSE)
    fates = {}
    for policy in ("skip", "abort", "queue"):
        spec = copy.deepcopy(ED_SPEC)
        spec["simulation"]["n_pulses"] = 16
        spec["controller"]["timing"] = {"execution_sequence_s": seq, "overrun": policy}
        r = simulate_reference(spec)
        assert r.status == 0
        fates[policy] = (r.extras["updates"]["fate"], r.extras["timing"], r.extras["updates"])
    fate, counts, _ = fates["skip"]
    # update 3 (1.4) skips 4; update 6 (2.3) skips 7 and 8; then again from 11 and 14
    assert fate[:8] == ["output", "output", "output", "skipped", "output", "output", "skipped", "skipped"]
    assert counts["overruns"] == 4 and counts["skipped_updates"] == 6
    fate, counts, _ = fates["abort"]
    assert fate[:8] == ["output", "output", "aborted", "output", "output", "aborted", "output", "output"]
    assert counts["overruns"] == counts["skipped_updates"] == 4
    fate, counts, upd = fates["queue"]
    # 4 waits for 3 and starts at f_3; 7 waits for 6, 8 finds 6 running and 7 waiting: lost
    assert fate[:8] == ["output", "output", "output", "output", "output", "output", "output", "lost"]
    np.testing.assert_allclose(upd["start_s"][3], upd["finish_s"][2], rtol=0, atol=0)
    assert counts["skipped_updates"] == 2


def test_reference_missed_pulse_slips_a_revolution_unless_detected():
    """Item 6 at 1 PPR: a missed pulse without detection leaves the count one behind, so the
    loop settles one revolution ahead (true e_θ → −2π); with the window (0.5, 1.5) the doubled
    interval counts round(2.0) = 2 and nothing is lost."""
    spec = _ed(missed_pulses=[30])
    spec["simulation"]["n_pulses"] = 200
    slip = simulate_reference(spec)
    spec["encoder"]["pulse_check_window"] = [0.5, 1.5]
    caught = simulate_reference(spec)
    plain = simulate_reference({**ED_SPEC, "simulation": {**ED_SPEC["simulation"], "n_pulses": 200}})
    assert slip.status == caught.status == 0
    assert slip.extras["timing"]["missed_pulses"] == 1 and caught.extras["timing"]["corrected_pulses"] == 1
    # the slip settles (H_c2 is a PD: no integrator, the step response is over in ~100 pulses)
    assert abs(slip.position_error_rad[-1] - plain.position_error_rad[-1] + 2 * math.pi) < 1e-3
    # detected: the missed interval is a disturbance of one pulse, gone after the transient
    assert abs(caught.position_error_rad[-1] - plain.position_error_rad[-1]) < 1e-6


def test_reference_clock_drift_ramps_the_true_error():
    """Item 5: with a controller clock ρ ppm fast the loop locks to its own clock, so the TRUE
    e_θ ramps by −ρ·10⁻⁶·ω_r per second (t_k → kΔθ/(ω_r(1+ρ))); a timer wrap of 1.7 pulse
    periods, unwrapped, changes nothing: 1e-10 rad, the unwrapped time is a sum of rounded
    differences (≈1e-14 s over the run; measured 4.6e-12 rad)."""
    spec = _ed(clock_drift_ppm=100.0)
    spec["simulation"]["n_pulses"] = 400
    drift = simulate_reference(spec)
    spec["encoder"]["timer_wrap_s"] = 1.7 * T_PULSE
    wrapped = simulate_reference(spec)
    plain = simulate_reference({**ED_SPEC, "simulation": {**ED_SPEC["simulation"], "n_pulses": 400}})
    np.testing.assert_allclose(wrapped.position_error_rad, drift.position_error_rad, rtol=0, atol=1e-10)
    ramp = drift.position_error_rad - plain.position_error_rad
    late = slice(300, 400)
    slope = np.polyfit(drift.t_s[late], ramp[late], 1)[0]
    assert slope == pytest.approx(-100e-6 * SPEED, rel=1e-3)


def test_reference_spurious_pulse_detection():
    """A spurious event at α = 0.3 counts one pulse too many (a one-revolution slip the other
    way, e_θ → +2π); the window rejects it (Δm ≈ 0.3 T_e < 0.5 T_e) and the next true pulse is
    measured from the last accepted event, so nothing is left."""
    spec = _ed(spurious_pulses=[(30, 0.3)])
    spec["simulation"]["n_pulses"] = 200
    extra = simulate_reference(spec)
    spec["encoder"]["pulse_check_window"] = [0.5, 1.5]
    rejected = simulate_reference(spec)
    plain = simulate_reference({**ED_SPEC, "simulation": {**ED_SPEC["simulation"], "n_pulses": 200}})
    assert extra.extras["timing"]["spurious_pulses"] == 1 and rejected.extras["timing"]["rejected_pulses"] == 1
    assert abs(extra.position_error_rad[-1] - plain.position_error_rad[-1] - 2 * math.pi) < 1e-3
    np.testing.assert_allclose(rejected.position_error_rad, plain.position_error_rad, rtol=0, atol=1e-10)


def test_reference_timing_key_errors():
    for bad, word in [({"policy": "late"}, "policy"), ({"policy": "fixed"}, "fixed_delay_s"),
                      ({"overrun": "drop"}, "overrun"), ({"execution_sequence_s": [-1e-3]}, "execution_sequence_s"),
                      ({"tasks": [{"period_s": 1e-3, "execution_time_s": 1e-4, "priority": 0}]}, "priority"),
                      ({"typo": 1}, "typo")]:
        spec = copy.deepcopy(ED_SPEC)
        spec["controller"]["timing"] = bad
        with pytest.raises(ValueError, match=word):
            simulate_reference(spec)
    with pytest.raises(ValueError, match="pulse_check_window"):
        simulate_reference(_ed(pulse_check_window=[1.5, 0.5]))
    with pytest.raises(ValueError, match="execution_sequence_s"):
        simulate_timedriven_reference(_td(timing={"execution_sequence_s": [-1.0]}))


# ================================================================================================
# the JAX loops against the references
# ================================================================================================
def _case(spec: dict, controller: str, *, seq=None, policy="asap", fixed_delay_s=None, overrun="skip",
          tasks=None, priority=None, drift_ppm=None, wrap_s=None, missed=(), spurious=(),
          alpha=None, window=None):
    """The same case twice: the reference's spec dict and the JAX (scenario, loop, window).

    ``tasks``: (name, period_s, execution_time_s, priority, offset_s) tuples; ``spurious``:
    true pulse indices k (one spurious event after each, at the fraction ``alpha``)."""
    ref_spec = copy.deepcopy(spec)
    table = ref_spec["controller"] if controller == "edc" else ref_spec["baseline"]
    enc = ref_spec["encoder"] if controller == "edc" else ref_spec["baseline"]
    if seq is not None:
        timing = {"execution_sequence_s": [float(c) for c in seq], "policy": policy, "overrun": overrun}
        if fixed_delay_s is not None:
            timing["fixed_delay_s"] = fixed_delay_s
        if tasks:
            timing["tasks"] = [dict(zip(("name", "period_s", "execution_time_s", "priority", "offset_s"), t))
                               for t in tasks]
            timing["priority"] = priority
        table["timing"] = timing
    for key, value in (("clock_drift_ppm", drift_ppm), ("timer_wrap_s", wrap_s),
                       ("missed_pulses", list(missed)), ("spurious_pulses", [(k, alpha) for k in spurious]),
                       ("pulse_check_window", window)):
        if value not in (None, []):
            enc[key] = value

    sc = scenario_from_spec(spec, controller)
    act, encoder = sc.actuator, sc.encoder
    if seq is not None:
        act = dataclasses.replace(act, timing=UpdateTiming(
            execution=ExecutionTime(distribution="sequence", values_s=jnp.asarray(seq, float)),
            interference=None if not tasks else Interference.from_tasks([Task(*t) for t in tasks], priority),
            policy=policy, fixed_delay_s=fixed_delay_s, overrun=overrun,
            # The cases with D beyond the update period are deliberate (the references take
            # any D): simulate() refuses them unless permitted, as a config must say so too.
            allow_beyond_period=True))
    faults = None
    if missed or spurious or window is not None:
        faults = PulseFaults(missed_pulses=tuple(missed), spurious_pulses=tuple(spurious),
                             position_fraction=alpha, window=window)
    encoder = dataclasses.replace(encoder, clock_drift_ppm=drift_ppm, timer_wrap_s=wrap_s, faults=faults)
    sc = dataclasses.replace(sc, actuator=act, encoder=encoder)
    return ref_spec, (sc, loop_from_spec(spec, controller), window_from_spec(spec, controller))


def _compare_ed(ref_spec, jax_args, *, atol_rad=1e-6, counts=("overruns", "skipped_updates"),
                delay_summary=False):
    """Position error at every true pulse (1e-6 rad), the delay of each true pulse's update
    that produced an output (1e-9 s) and the named counts (exactly); ``delay_summary``: the
    summary's mean/max delay too (its own test below). Returns the measured max |Δe_θ| [rad]
    and max |Δdelay| [s], the reference's and the JAX result."""
    ref = simulate_reference(ref_spec)
    res = edcjax.simulate(*jax_args)
    assert ref.status == 0 and int(res.summary.status) == 0, ref.status_message
    tr = res.trace
    np.testing.assert_array_equal(np.asarray(tr.update), ref.pulse)
    e_err = np.abs(np.asarray(tr.position_error_rad) - ref.position_error_rad)
    assert e_err.max() < atol_rad, (e_err.max(), int(e_err.argmax()) + 1)
    upd = ref.extras["updates"]
    # the updates of the true pulses (the trace has one row per true pulse) that ran to an output
    d_ref = np.full(len(ref.pulse), np.nan)
    for k, spur, fate, d in zip(upd["pulse"], upd["spurious"], upd["fate"], upd["delay_s"]):
        if not spur and fate == "output":
            d_ref[k - 1] = d
    has = np.isfinite(d_ref)
    if tr.delay_s is None:  # no update timing: every output at its release
        np.testing.assert_array_equal(d_ref[has], 0.0)
        d_err = np.zeros(1)
    else:
        d_err = np.abs(np.asarray(tr.delay_s)[has] - d_ref[has]) if has.any() else np.zeros(1)
    assert d_err.max() < 1e-9, (d_err.max(), np.flatnonzero(has)[int(d_err.argmax())] + 1)
    summary = ref.extras["timing"]
    for name in counts:
        got = getattr(res.summary, name)
        got = 0 if got is None else int(got)  # None: not modelled by this scenario (no timing)
        assert got == summary[name], (name, got, summary[name])
    if delay_summary:
        _compare_delay_summary(res, summary)
    return float(e_err.max()), float(d_err.max()), ref, res


def _compare_delay_summary(res, summary):
    """mean/max release → output delay over the window's updates that produced an output
    (docs/timing.md §4, the Summary fields): 1e-12 s, sums of at most a few hundred delays of ≤ 10 ms."""
    if res.summary.mean_delay_s is None:
        return
    assert abs(float(res.summary.mean_delay_s) - summary["mean_delay_s"]) < 1e-12, (
        "mean_delay_s", float(res.summary.mean_delay_s), summary["mean_delay_s"])
    assert abs(float(res.summary.max_delay_s) - summary["max_delay_s"]) < 1e-12, (
        "max_delay_s", float(res.summary.max_delay_s), summary["max_delay_s"])


@pytest.mark.parametrize("seed", SEEDS)
def test_event_driven_random_delays_asap(seed):
    """Random per-update delays, 0–90 % of the pulse period, asap: no overruns."""
    seq = _random_fractions(seed, ED_SPEC["simulation"]["n_pulses"]) * T_PULSE
    e, d, ref, _ = _compare_ed(*_case(ED_SPEC, "edc", seq=seq))
    assert ref.extras["timing"]["overruns"] == 0


def test_event_driven_run_statistics_count_the_updates_released_in_the_run():
    """Results: mean/max delay over the window's updates (released at a pulse k > settle)
    that produced an output, the last pulse's included (its output acts after the run), the
    one released at pulse ``settle`` not (its output acts inside the window); a late output
    is counted for every update released in the run, also the last one whose finish lies
    after the last pulse. The baseline tests check the same definitions."""
    seq = _random_fractions(SEEDS[0], ED_SPEC["simulation"]["n_pulses"]) * T_PULSE
    _compare_ed(*_case(ED_SPEC, "edc", seq=seq), delay_summary=True)
    seq = _random_fractions(47, 120, hi=1.6) * T_PULSE
    # C_1 < T_e (see the first-update test), and not equal to D: C_1 = D is a tie that the
    # reference's compensated time sums and the loop's plain ones may round either way.
    seq[0] = 0.45 * T_PULSE
    _compare_ed(*_case(ED_SPEC, "edc", seq=seq, policy="fixed", fixed_delay_s=0.5 * T_PULSE, overrun="queue"),
                counts=("late_outputs",))


@pytest.mark.parametrize("overrun", ["skip", "queue"])
def test_event_driven_fixed_delay_beyond_the_period(overrun):
    """D = 1.3 pulse periods (allow_beyond_period): every output acts after the next pulse,
    two outputs in flight; execution times 0–90 % (skip) or 0–160 % (queue: overruns, late
    outputs, a waiting release; C_1 < T_e, see the first-update test). The late count is in
    the run-statistics test (the last update's finish lies after the run)."""
    hi = 0.9 if overrun == "skip" else 1.6
    seq = _random_fractions(43, 120, hi=hi) * T_PULSE
    seq[0] = 0.5 * T_PULSE
    _, _, ref, _ = _compare_ed(*_case(ED_SPEC, "edc", seq=seq, policy="fixed", fixed_delay_s=1.3 * T_PULSE,
                                      overrun=overrun))
    assert np.nanmin(ref.extras["updates"]["delay_s"]) >= 1.3 * T_PULSE - 1e-15


def test_event_driven_inductance_and_slot_errors():
    """The third-order motor (L = 1 mH) with random delays and a detected missed pulse; and a
    4 PPR encoder with slot errors (pulse distances vary) with random delays of 0–90 % of the
    nominal pulse period. The reference's e_θ is the timing error alone, the loop's the print's
    (minus the slot's ε_n − ε_0), as in test_robustness_implementation."""
    spec = copy.deepcopy(ED_SPEC)
    spec["motor"]["inductance_H"] = 1e-3
    _compare_ed(*_case(spec, "edc", seq=_random_fractions(43, 120) * T_PULSE, missed=(40,), window=(0.5, 1.5)),
                counts=("overruns", "missed_pulses", "corrected_pulses"))
    eps = np.array([0.0, 0.02, -0.015, 0.01])
    spec = copy.deepcopy(ED_SPEC)
    spec["encoder"] = {"ppr": 4, "slot_errors_rad": list(eps)}
    spec["simulation"] = {"n_pulses": 240, "settle_pulses": 40, "substeps": 8}
    ref_spec, args = _case(spec, "edc", seq=_random_fractions(53, 240) * T_PULSE / 4)
    ref, res = simulate_reference(ref_spec), edcjax.simulate(*args)
    slot = eps[ref.pulse % 4] - eps[0]
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad - slot,
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.trace.delay_s)[:-1], ref.extras["updates"]["delay_s"][:-1],
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_event_driven_random_delays_fixed(seed):
    """Fixed delay D = 0.5 pulse period (lecture 6.2.3) with execution times 0–90 %: about
    half the outputs are late (at f_j instead of t_j + D)."""
    seq = _random_fractions(seed, ED_SPEC["simulation"]["n_pulses"]) * T_PULSE
    _, _, ref, res = _compare_ed(*_case(ED_SPEC, "edc", seq=seq, policy="fixed", fixed_delay_s=0.5 * T_PULSE),
                                 counts=("overruns", "skipped_updates", "late_outputs"))
    assert 30 < ref.extras["timing"]["late_outputs"] < 90


@pytest.mark.parametrize("overrun", ["skip", "abort", "queue"])
def test_event_driven_overrun_policies(overrun):
    """Execution times 0–160 % of the pulse period (random, seed fixed): about a quarter of
    the updates overrun; each policy's trajectory, delays and counts against the reference.
    C_1 is set to half a period here: a first update beyond the period is the next test."""
    seq = _random_fractions(5, 40, hi=1.6) * T_PULSE
    seq[0] = 0.5 * T_PULSE
    _, _, ref, _ = _compare_ed(*_case(ED_SPEC, "edc", seq=seq, overrun=overrun))
    assert ref.extras["timing"]["overruns"] > 10


@pytest.mark.parametrize("overrun", ["skip", "abort", "queue"])
def test_event_driven_first_update_beyond_the_period(overrun):
    """C_1 = 1.29 pulse periods (the same random sequence, seed 5, as drawn): update 1 overruns
    pulse 2. Under ``skip`` its output acts at t_1 + C_1, in the interval after pulse 2, and
    update 2 is skipped; under ``abort`` it is killed at t_2; under ``queue`` update 2 waits."""
    seq = _random_fractions(5, 40, hi=1.6) * T_PULSE
    assert seq[0] > T_PULSE
    _compare_ed(*_case(ED_SPEC, "edc", seq=seq, overrun=overrun))


@pytest.mark.parametrize("timed", [False, True])
@pytest.mark.parametrize("detect", [False, True])
def test_event_driven_missed_pulses(detect, timed):
    """Missed pulses 30 and 61, without update timing and with random delays (0–90 %): without
    detection each one is a revolution of slip; with the window (0.5, 1.5) the doubled
    interval counts 2."""
    seq = _random_fractions(11, 130) * T_PULSE if timed else None
    _compare_ed(*_case(ED_SPEC, "edc", seq=seq, missed=(30, 61), window=(0.5, 1.5) if detect else None),
                counts=("overruns", "skipped_updates", "missed_pulses")
                + (("corrected_pulses",) if detect else ()))


@pytest.mark.parametrize("timed", [False, True])
@pytest.mark.parametrize("detect", [False, True])
def test_event_driven_spurious_pulse(detect, timed):
    """A spurious event at α = 0.3 after pulses 30 and 70, without update timing and with
    random delays of 0–25 % (so the update of the spurious event itself does not overrun
    into the next true pulse)."""
    seq = _random_fractions(13, 130, hi=0.25) * T_PULSE if timed else None
    _compare_ed(*_case(ED_SPEC, "edc", seq=seq, spurious=(30, 70), alpha=0.3,
                       window=(0.5, 1.5) if detect else None),
                counts=("overruns", "skipped_updates", "spurious_pulses")
                + (("rejected_pulses",) if detect else ()))


def test_consecutive_missed_pulses_are_corrected_as_two():
    """Two missed pulses in a row: with detection the interval of 3 T_e counts 3, and
    ``corrected_pulses`` counts the 2 pulses the detection assumed missed (both loops)."""
    _, _, ref, _ = _compare_ed(*_case(ED_SPEC, "edc", missed=(30, 31), window=(0.5, 1.5)),
                               counts=("missed_pulses", "corrected_pulses"))
    assert ref.extras["timing"]["corrected_pulses"] == 2
    _, _, ref, _ = _compare_td(*_case(TD_SPEC, "baseline", missed=(100, 101), window=(0.5, 1.5)),
                               counts=("missed_pulses", "corrected_pulses"))
    assert ref.extras["timing"]["corrected_pulses"] == 2


@pytest.mark.parametrize("drift_ppm", [100.0, -100.0])
def test_event_driven_clock_drift_and_timer_wrap(drift_ppm):
    """±100 ppm controller clock, a 1 µs timer (stamps res·round(c/res)) that wraps every
    1.7 pulse periods, random delays."""
    seq = _random_fractions(17, 120) * T_PULSE
    _compare_ed(*_case(_ed(timer_resolution_s=1e-6), "edc", seq=seq, drift_ppm=drift_ppm, wrap_s=1.7 * T_PULSE))


def test_event_driven_competing_tasks():
    """Two tasks preempt the ISR (priorities 1 and 2 < 3), one does not (priority 4); execution
    times 0–40 % of the pulse period. The reference's scheduler gives the finish times, the
    JAX loop its delays: 1e-9 s (both the exact semantics; float rounding only)."""
    tasks = [("fast", 1e-3, 1.5e-4, 1, 0.0), ("medium", 2.5e-3, 6e-4, 2, 3e-4),
             ("background", 7e-3, 3e-3, 4, 0.0)]
    seq = _random_fractions(19, 120, hi=0.4) * T_PULSE
    _, _, ref, _ = _compare_ed(*_case(ED_SPEC, "edc", seq=seq, tasks=tasks, priority=3))
    upd = ref.extras["updates"]
    preempted = upd["response_s"] - upd["execution_s"]
    assert preempted.max() > 1e-4  # the tasks did delay the ISR


def _compare_td(ref_spec, jax_args, *, atol_rad=1e-6, counts=("overruns", "skipped_updates"),
                stamps=True):
    """The baseline: position error at every sample (1e-6 rad), the pulse count (exactly),
    the last stamp (1e-9 s; ``stamps=False``: not compared, see the stamp test), the delay of
    each update that produced an output (1e-9 s) and the named counts (exactly)."""
    ref = simulate_timedriven_reference(ref_spec)
    res = edcjax.simulate(*jax_args)
    assert ref.status == 0 and int(res.summary.status) == 0, ref.status_message
    tr = res.trace
    np.testing.assert_array_equal(np.asarray(tr.update), ref.sample)
    e_err = np.abs(np.asarray(tr.position_error_rad) - ref.position_error_rad)
    assert e_err.max() < atol_rad, (e_err.max(), int(e_err.argmax()) + 1)
    np.testing.assert_array_equal(np.asarray(tr.pulse_count), ref.pulse_count)
    if stamps:
        np.testing.assert_allclose(np.asarray(tr.last_pulse_time_s), ref.last_pulse_time_s, rtol=0, atol=1e-9)
    upd = ref.extras["updates"]
    out = np.array([fate == "output" for fate in upd["fate"]])
    if tr.delay_s is None:
        np.testing.assert_array_equal(upd["delay_s"][out], 0.0)
        d_err = np.zeros(1)
    else:
        d_err = np.abs(np.asarray(tr.delay_s)[out] - upd["delay_s"][out]) if out.any() else np.zeros(1)
        assert d_err.max() < 1e-9, (d_err.max(), np.flatnonzero(out)[int(d_err.argmax())] + 1)
    summary = ref.extras["timing"]
    for name in counts:
        got = getattr(res.summary, name)
        got = 0 if got is None else int(got)
        assert got == summary[name], (name, got, summary[name])
    _compare_delay_summary(res, summary)
    return float(e_err.max()), float(d_err.max()), ref, res


N_TD = TD_SPEC["simulation"]["n_samples"]


@pytest.mark.parametrize("seed", SEEDS)
def test_baseline_random_delays_asap(seed):
    """Random per-sample delays, 0–90 % of T_s, asap."""
    seq = _random_fractions(seed, N_TD) * T_S
    _compare_td(*_case(TD_SPEC, "baseline", seq=seq))


def test_baseline_random_delays_fixed():
    """Fixed delay D = T_s/2 with execution times 0–90 % of T_s: late outputs counted."""
    seq = _random_fractions(23, N_TD) * T_S
    _, _, ref, _ = _compare_td(*_case(TD_SPEC, "baseline", seq=seq, policy="fixed", fixed_delay_s=0.5 * T_S),
                               counts=("overruns", "skipped_updates", "late_outputs"))
    assert ref.extras["timing"]["late_outputs"] > 20


@pytest.mark.parametrize("overrun", ["skip", "queue"])
def test_baseline_fixed_delay_beyond_the_period(overrun):
    """D = 1.3 T_s: two outputs in flight; 0–90 % (skip) or 0–160 % of T_s (queue, overruns)."""
    hi = 0.9 if overrun == "skip" else 1.6
    seq = _random_fractions(47, N_TD, hi=hi) * T_S
    _compare_td(*_case(TD_SPEC, "baseline", seq=seq, policy="fixed", fixed_delay_s=1.3 * T_S, overrun=overrun),
                counts=("overruns", "skipped_updates", "late_outputs"))


@pytest.mark.parametrize("overrun", ["skip", "abort", "queue"])
def test_baseline_overrun_policies(overrun):
    """Execution times 0–160 % of T_s (random, seed fixed; C_1 < T_s): overruns under each policy."""
    seq = _random_fractions(29, N_TD, hi=1.6) * T_S
    _, _, ref, _ = _compare_td(*_case(TD_SPEC, "baseline", seq=seq, overrun=overrun))
    assert ref.extras["timing"]["overruns"] > 20


@pytest.mark.parametrize("timed", [False, True])
@pytest.mark.parametrize("detect", [False, True])
def test_baseline_missed_and_spurious_pulses(detect, timed):
    """The baseline's own 12 PPR encoder: pulses 100 and 201 missed, a spurious event at
    α = 0.3 after pulse 150; without update timing and with random delays (0–90 % of T_s)."""
    seq = _random_fractions(31, N_TD) * T_S if timed else None
    counts = ("overruns", "skipped_updates", "missed_pulses", "spurious_pulses")
    if detect:
        counts += ("rejected_pulses", "corrected_pulses")
    _compare_td(*_case(TD_SPEC, "baseline", seq=seq, missed=(100, 201), spurious=(150,), alpha=0.3,
                       window=(0.5, 1.5) if detect else None), counts=counts)


@pytest.mark.parametrize("drift_ppm", [100.0, -100.0])
def test_baseline_clock_drift_and_timer_wrap(drift_ppm):
    """±100 ppm and a timer wrapping every 2.9 ms (2.1 pulse intervals at 12 PPR), random
    delays. The trace's stamps are compared in the test below (a convention apart)."""
    seq = _random_fractions(37, N_TD) * T_S
    _compare_td(*_case(TD_SPEC, "baseline", seq=seq, drift_ppm=drift_ppm, wrap_s=2.9e-3), stamps=False)


def test_baseline_trace_stamp_is_on_the_controller_clock():
    """Semantics item 5: a pulse at true time t is stamped c(t) = (1 + ρ·10⁻⁶)·t (floored to
    the 1 µs timer): the encoder reading ``last_pulse_time_s`` is what the software sees, so
    with drift it is the controller-clock stamp (the reference's), not true time."""
    _compare_td(*_case(TD_SPEC, "baseline", drift_ppm=100.0))


def test_baseline_competing_tasks():
    """The task set of the event-driven test against the sampled controller (priority 3),
    execution times 0–40 % of T_s: finish times from the reference's scheduler."""
    tasks = [("fast", 1e-3, 1.5e-4, 1, 0.0), ("medium", 2.5e-3, 6e-4, 2, 3e-4),
             ("background", 7e-3, 3e-3, 4, 0.0)]
    seq = _random_fractions(41, N_TD, hi=0.4) * T_S
    _, _, ref, _ = _compare_td(*_case(TD_SPEC, "baseline", seq=seq, tasks=tasks, priority=3))
    upd = ref.extras["updates"]
    assert (upd["response_s"] - seq).max() > 1e-4
