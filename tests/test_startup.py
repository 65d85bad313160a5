"""The start-up (edcjax.startup, docs/startup.md §4): the StartUp checks, the metrics on
hand-made traces (exact values), profile_metrics, the hand-over's continuity, the scipy
reference (edcjax.reference_startup) and a vmapped batch over motor tolerances."""

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax.startup import StartUp, profile_metrics, startup_metrics


# --- StartUp ------------------------------------------------------------------------------


def test_startup_defaults_are_the_spec_defaults():
    s = StartUp()  # docs/startup.md §5
    assert (s.strategy, s.first_pulse_fraction, s.speed_estimate, s.ramp_V_per_s,
            s.open_loop_pulses, s.handover_fraction, s.settle_s) == ("edc", 1.0, "accel", 200.0, 2,
                                                                    0.5, 0.2)
    assert s.hands_over and not StartUp(handover_fraction=math.inf).hands_over
    assert not jax.tree.leaves(s)  # every field static


@pytest.mark.parametrize("kw, key", [
    (dict(strategy="pid"), "startup.strategy"),
    (dict(first_pulse_fraction=0.0), "startup.first_pulse_fraction"),
    (dict(first_pulse_fraction=1.01), "startup.first_pulse_fraction"),
    (dict(first_pulse_fraction=float("nan")), "startup.first_pulse_fraction"),
    (dict(speed_estimate="kalman"), "startup.speed_estimate"),
    (dict(ramp_V_per_s=0.0), "startup.ramp_V_per_s"),
    (dict(ramp_V_per_s=math.inf), "startup.ramp_V_per_s"),
    (dict(open_loop_pulses=1), "startup.open_loop_pulses"),
    (dict(open_loop_pulses=2.5), "startup.open_loop_pulses"),
    (dict(open_loop_pulses=True), "startup.open_loop_pulses"),
    (dict(handover_fraction=0.0), "startup.handover_fraction"),
    (dict(handover_fraction=-math.inf), "startup.handover_fraction"),
    (dict(settle_s=-0.1), "startup.settle_s"),
    (dict(settle_s="0.2"), "startup.settle_s"),
])
def test_startup_refuses_bad_fields_in_one_line(kw, key):
    with pytest.raises(ValueError, match=key) as err:
        StartUp(**kw)
    assert "\n" not in str(err.value)


# --- metrics on hand-made traces ----------------------------------------------------------

W_STAR = 100.0
# Six pulses of a run and two padded rows whose (absurd) values would change every metric
# if they were not masked.
T = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
OMEGA = np.array([20.0, 60.0, 105.0, 99.5, 100.5, 100.2, 500.0, 0.0])
I_BEFORE = np.array([0.0, 3.0, 2.0, 1.0, 1.0, 1.0, 99.0, 99.0])
I_AFTER = np.array([5.0, -7.0, 1.0, 1.0, 1.0, 1.0, 99.0, -99.0])
U_BEFORE = np.array([0.0, 5.0, 20.0, 3.0, 3.0, 3.0, 99.0, 99.0])
U = np.array([12.0, -24.0, 2.0, 3.0, 3.0, 3.0, 99.0, -99.0])
E = np.array([0.0, 0.0, 0.01, 0.02, -0.01, 0.03, 9.0, 9.0])
VALID = np.array([True] * 6 + [False] * 2)


def _metrics(t=T, w=OMEGA, valid=VALID, t_print=0.45, e=E):
    return startup_metrics(jnp.asarray(t), jnp.asarray(w), I_BEFORE, I_AFTER, U_BEFORE, U,
                           jnp.asarray(e), jnp.asarray(valid), target_speed_rad_s=W_STAR,
                           print_start_s=t_print)


def test_metrics_on_a_hand_made_trace():
    m = _metrics()
    # outside ±1 % (±1 rad/s): 20, 60, 105; inside from pulse 4 (t = 0.4) on
    assert float(m.time_to_band_s) == 0.4
    assert float(m.overshoot_pct) == pytest.approx(5.0, rel=1e-14)  # (105 − 100)/100
    assert float(m.peak_current_A) == 7.0  # |−7| after the update at pulse 2
    assert float(m.peak_voltage_V) == 24.0
    # printing from t_print = 0.45: pulses at 0.5 and 0.6, e = −0.01, 0.03, mean 0.01
    assert float(m.print_position_error_rad) == -0.01
    assert float(m.print_deviation_rad) == pytest.approx(0.02, rel=1e-12)
    assert float(m.print_start_s) == 0.45 and int(m.n_pulses) == 6


def test_metrics_nan_where_nothing_to_read_and_padding_anywhere():
    w = OMEGA.copy()
    w[5] = 98.0  # the last pulse leaves the band: never settled
    m = _metrics(w=w, t_print=0.65)  # no pulse of the run after t_print
    assert np.isnan(float(m.time_to_band_s))
    assert np.isnan(float(m.print_position_error_rad)) and np.isnan(float(m.print_deviation_rad))
    assert float(m.overshoot_pct) == pytest.approx(5.0, rel=1e-14)
    under = _metrics(w=np.minimum(OMEGA, 99.9))  # never above ω_*: no overshoot, not negative
    assert float(under.overshoot_pct) == 0.0
    # a padded row in the middle (as between the time-domain and the spatial part) is skipped
    order = [0, 1, 2, 6, 3, 4, 7, 5]
    mid = startup_metrics(T[order], OMEGA[order], I_BEFORE[order], I_AFTER[order],
                          U_BEFORE[order], U[order], E[order], VALID[order],
                          target_speed_rad_s=W_STAR, print_start_s=0.45)
    ref = _metrics()
    for name in ("time_to_band_s", "overshoot_pct", "peak_current_A", "peak_voltage_V",
                 "print_position_error_rad", "print_deviation_rad", "n_pulses"):
        assert float(getattr(mid, name)) == pytest.approx(float(getattr(ref, name)), rel=1e-14), name


def test_metrics_vmap_per_scenario():
    w = np.stack([OMEGA, np.minimum(OMEGA, 99.9)])
    f = jax.vmap(lambda w, tp: startup_metrics(T, w, I_BEFORE, I_AFTER, U_BEFORE, U, E, VALID,
                                               target_speed_rad_s=W_STAR, print_start_s=tp))
    m = f(jnp.asarray(w), jnp.asarray([0.45, 0.25]))
    np.testing.assert_array_equal(np.asarray(m.overshoot_pct) > 0, [True, False])
    # second scenario: 20, 60 outside, 99.9 from pulse 3 on; printing from 0.3: e mean 0.0125
    np.testing.assert_allclose(np.asarray(m.time_to_band_s), [0.4, 0.3], rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(m.print_position_error_rad), [-0.01, 0.01], rtol=0)
    np.testing.assert_allclose(np.asarray(m.print_deviation_rad), [0.02, 0.0225], rtol=1e-12)


# --- profile_metrics on a hand-made trace -------------------------------------------------


def test_profile_metrics_on_a_hand_made_trace():
    theta = np.arange(1.0, 21.0)  # Δθ = 1 rad, pulses 1 … 20
    e = np.array([0.1, 0.1, 0.1, 0.1,            # hold before ramp 1 (θ < 5)
                  0.1, 0.3, 0.5, 0.4,            # ramp 1, θ ∈ [5, 8]
                  0.3, 0.2, 0.21, 0.2, 0.2,      # hold after it, θ ∈ (8, 14)
                  0.2, -0.1, 0.0,                # ramp 2, θ ∈ [14, 16]
                  0.05, 0.0, 0.0, 0.0])          # hold after it
    result = SimpleNamespace(trace=SimpleNamespace(theta_rad=theta, t_s=0.01 * theta,
                                                   position_error_rad=e))
    profile = SimpleNamespace(speeds_rad_s=np.array([100.0, 200.0, 300.0]),
                              ramp_start_rad=np.array([5.0, 14.0]),
                              ramp_length_rad=np.array([3.0, 2.0]))
    df = profile_metrics(result, profile)
    assert list(df["ramp"]) == [1, 2] and list(df["to_speed_rad_s"]) == [200.0, 300.0]
    r1, r2 = df.iloc[0], df.iloc[1]
    assert r1.hold_error_rad == pytest.approx(0.1, rel=1e-14)
    assert r1.ramp_deviation_rad == pytest.approx(0.4, rel=1e-14)   # 0.5 − 0.1
    assert r1.peak_error_rad == 0.5
    assert r1.steady_error_rad == 0.2                               # last quarter: θ = 13
    # peak |e − 0.2| = 0.3 → band 0.03: θ = 9 (0.1 off) outside, θ = 10 … 13 inside
    assert r1.settling_pulses == 1 and r1.settling_time_s == pytest.approx(0.01, rel=1e-12)
    hold2 = np.mean([0.4, 0.3, 0.2, 0.21, 0.2, 0.2])                 # θ ∈ [8, 14)
    assert r2.hold_error_rad == pytest.approx(hold2, rel=1e-14)
    assert r2.ramp_deviation_rad == pytest.approx(0.1 + hold2, rel=1e-14)
    assert r2.peak_error_rad == 0.2 and r2.steady_error_rad == 0.0
    assert r2.settling_pulses == 1                                  # 0.05 > 10 % of 0.2


# --- the start-up runs (time domain → spatial) ---------------------------------------------
# H_c2 at 1 PPR, 0 → 388 rad/s, 24 V (docs/startup.md §4; experiments/startup.toml's case).
# The ramp takes 0.2 s (α = 1940 rad/s²; the motor's 24 V standstill acceleration is
# k·24/(R J) = 3672 rad/s², so it can follow but saturates near the end of the ramp).

from edcjax.loops import EventDriven, TimeDomain  # noqa: E402
from edcjax.motor import MotorParams  # noqa: E402
from edcjax.profiles import SpeedProfile  # noqa: E402
from edcjax.reference_startup import simulate_startup  # noqa: E402
from edcjax.scenario import Scenario, stack  # noqa: E402
from edcjax.startup import startup  # noqa: E402

RAMP_S, TARGET, PRINT_S = 0.2, 388.0, 0.3
TD = TimeDomain()  # Tsit5, rtol 1e-10, atol 1e-12 (the §5 defaults)
# 16 RK4 sub-steps per pulse after the hand-over: the spatial scan's truncation error at
# 1 PPR is then ~6e-10 rad (measured: 2e-7 rad at 4 sub-steps, 16^-4 · 4^4 = 1/256 of it),
# below the time-domain solver's, so the comparisons below measure the hand-over.
SPATIAL = EventDriven(substeps=16)


def _scenario(motor=None):
    sc = Scenario.build(speed_rad_s=TARGET, voltage_limit_V=24.0, motor=motor)
    return sc.replace(reference=SpeedProfile.ramp(0.0, TARGET, duration_s=RAMP_S))


def _spec(strategy):
    return {"encoder": {"ppr": 1},
            "reference": {"speeds_rad_s": [0.0, TARGET], "ramp_s": [RAMP_S]},
            "controller": {"type": "Hc2", "voltage_limit_V": 24.0},
            "startup": {"strategy": strategy}}


def _rows(result, scenario=None):
    return result.to_pandas("trace", scenario=scenario)


@pytest.fixture(scope="module")
def edc_runs():
    sc = _scenario()
    handed = startup(sc, StartUp(), TD, print_s=PRINT_S, spatial_loop=SPATIAL)
    whole = startup(sc, StartUp(handover_fraction=math.inf), TD, print_s=PRINT_S)
    return handed, whole


def test_handover_is_continuous(edc_runs):
    handed, whole = edc_runs
    a, b = _rows(handed), _rows(whole)
    k_h = int(handed.handover_pulse)
    # §4: the first pulse ≥ 3 with ω ≥ ω_*/2 (207 rad/s at pulse 2, but pulse 3 at the earliest)
    assert k_h == 3 and int(whole.handover_pulse) == -1
    assert bool(handed.window_covered) and bool(whole.window_covered)
    assert int(handed.status) == int(whole.status) == 0
    assert list(a.pulse) == list(b.pulse) == list(range(1, len(a) + 1))
    np.testing.assert_array_equal(a.phase, np.where(a.pulse <= k_h, 1, 2))
    assert set(b.phase) == {1}
    later = a.pulse >= k_h
    # The same physics in both: the difference is the two integrators' error. The time
    # domain holds rtol 1e-10 on θ (≤ 250 rad here: 2.5e-8 rad per step allowed); the
    # spatial scan's RK4 at 16 sub-steps ~6e-10 rad. Measured: 6e-10 rad, 1.5e-12 s. The
    # bound, 1e-7 rad (and 1e-7 rad / ω ≥ 194 rad/s after the hand-over: 1e-9 s), is 4× the
    # solver's per-step allowance: a jump at the switch (a lost interval, a wrong anchor,
    # the law's state not carried: ≥ 1e-4 rad) fails it.
    np.testing.assert_allclose(a.position_error_rad[later], b.position_error_rad[later], rtol=0, atol=1e-7)
    np.testing.assert_allclose(a.t_s[later], b.t_s[later], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.omega_rad_s[later], b.omega_rad_s[later], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.u_V[later], b.u_V[later], rtol=0, atol=1e-6)
    for name in ("time_to_band_s", "overshoot_pct", "peak_current_A", "peak_voltage_V",
                 "print_position_error_rad", "print_deviation_rad"):
        assert float(getattr(handed.metrics, name)) == pytest.approx(
            float(getattr(whole.metrics, name)), rel=1e-6, abs=1e-7), name


def _check_against_reference(result, strategy):
    a = _rows(result)
    ref = simulate_startup(_spec(strategy), n_pulses=len(a))
    assert ref["status"] == 0 and len(ref["t_s"]) == len(a)
    np.testing.assert_array_equal(a.pulse, ref["pulse"])
    np.testing.assert_array_equal(a.phase > 0, ref["phase"] > 0)
    # docs/startup.md §6: pulse times within 1e-9 s, the current within 1e-6 A
    np.testing.assert_allclose(a.t_s, ref["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.current_before_A, ref["current_before_A"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.current_after_A, ref["current_after_A"], rtol=0, atol=1e-6)
    closed = ref["phase"] > 0  # the reference's e_θ is NaN in the open loop
    np.testing.assert_allclose(a.position_error_rad[closed], ref["position_error_rad"][closed],
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.omega_rad_s, ref["omega_rad_s"], rtol=0, atol=1e-6)
    return a, ref


def test_edc_startup_matches_scipy_reference(edc_runs):
    for result in edc_runs:
        _check_against_reference(result, "edc")
    m = edc_runs[0].metrics
    # what a user reads off (values of this run, for the record; the reference fixes them)
    assert 0.4 < float(m.time_to_band_s) < 0.7 and float(m.peak_voltage_V) == 24.0
    assert float(m.print_start_s) == pytest.approx(RAMP_S + 0.2, rel=1e-12)


@pytest.fixture(scope="module")
def ramp_run():
    return startup(_scenario(), StartUp(strategy="ramp"), TD, print_s=PRINT_S, spatial_loop=SPATIAL)


def test_ramp_startup_matches_scipy_reference(ramp_run):
    res = ramp_run
    a, ref = _check_against_reference(res, "ramp")
    assert list(a.phase[:3]) == [0, 1, 1]  # open loop until pulse 2, where the controller starts
    # t_print: the re-anchored ramp reaches ω_* at t_2 + (ω_* − ω̂_2)/α, α = 388²/(2·38.8)
    alpha = TARGET ** 2 / (TARGET * RAMP_S)
    t_reach = ref["t_s"][1] + (TARGET - ref["speed_estimate_rad_s"][1]) / alpha
    assert float(res.metrics.print_start_s) == pytest.approx(t_reach + 0.2, abs=1e-9)


def test_vmapped_batch_over_motor_tolerances(ramp_run):
    # ±20 % on J, k, R; the "ramp" strategy, whose open loop (and so the window's end, t_print
    # + print_s) depends on the motor: 8 start-ups with 36 or 37 pulses, in one call
    rng = np.random.default_rng(21)
    scale = rng.uniform(0.8, 1.2, size=(8, 3))
    scale[0] = 1.0  # scenario 0: the nominal motor, compared with the single run
    motors = [MotorParams(inertia_kgm2=1.83e-4 * s[0], torque_constant_Nm_per_A=0.028 * s[1],
                          resistance_ohm=1.0 * s[2]) for s in scale]
    batch = stack([_scenario(m) for m in motors])
    res = startup(batch, StartUp(strategy="ramp"), TD, print_s=PRINT_S, spatial_loop=SPATIAL)
    assert np.asarray(res.handover_pulse).shape == (8,)
    assert np.all(np.asarray(res.status) == 0) and np.all(np.asarray(res.window_covered))
    counts = np.asarray(res.metrics.n_pulses)
    assert len(set(counts.tolist())) > 1, counts  # each scenario's own event count
    # scenario 0 of the batch is the single run (the batch's longer scans are masked)
    one, single = _rows(res, 0), _rows(ramp_run)
    assert len(one) == len(single)
    np.testing.assert_allclose(one.t_s, single.t_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(one.position_error_rad, single.position_error_rad, rtol=0, atol=1e-10)
    # and scenario 3 its own reference run (the tolerance of the single runs)
    m = motors[3]
    spec = _spec("ramp")
    spec["motor"] = {n: float(getattr(m, n)) for n in ("inertia_kgm2", "torque_constant_Nm_per_A",
                                                       "resistance_ohm", "damping_Nms_per_rad")}
    three = _rows(res, 3)
    ref = simulate_startup(spec, n_pulses=len(three))
    np.testing.assert_allclose(three.t_s, ref["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(three.current_after_A, ref["current_after_A"], rtol=0, atol=1e-6)
    frame = res.to_pandas()
    assert len(frame) == 8 and {"time_to_band_s", "peak_current_A", "handover_pulse"} <= set(frame)
    long = res.to_pandas("trace")
    assert len(long) == counts.sum() and set(long.scenario) == set(range(8))


def test_delayed_startup_matches_scipy_reference():
    # a 1 ms computational delay: u_k acts from t_k + τ, the hand-over carries the pending
    # output (the first spatial pulse sees pulse k_h's output, not the one before it)
    sc = _scenario().replace(actuator=_scenario().actuator.replace(delay_s=jnp.asarray(1e-3)))
    res = startup(sc, StartUp(), TD, print_s=PRINT_S, spatial_loop=SPATIAL)
    a = _rows(res)
    spec = _spec("edc")
    spec["controller"]["delay_s"] = 1e-3
    ref = simulate_startup(spec, n_pulses=len(a))
    np.testing.assert_allclose(a.t_s, ref["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.current_before_A, ref["current_before_A"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.u_before_V, np.r_[a.u_before_V[0], ref["u_V"][:-1]], rtol=0, atol=1e-6)


@pytest.mark.parametrize("change, key", [
    (dict(actuator=None), "actuator.voltage_limit_V"),
    (dict(reference="constant"), "reference"),
    (dict(reference="moving"), r"reference.speeds_rad_s\[0\]"),
    (dict(print_s=0.0), "startup.print_s"),
    (dict(loop=EventDriven()), "TimeDomain"),
])
def test_startup_refuses_in_one_line_before_compiling(change, key):
    from edcjax.scenario import Actuator, ConstantSpeed

    sc = _scenario()
    if "actuator" in change:
        sc = sc.replace(actuator=Actuator())
    if change.get("reference") == "constant":
        sc = sc.replace(reference=ConstantSpeed(jnp.asarray(TARGET)))
    if change.get("reference") == "moving":
        sc = sc.replace(reference=SpeedProfile.ramp(100.0, TARGET, duration_s=RAMP_S))
    with pytest.raises(ValueError, match=key) as err:
        startup(sc, StartUp(), change.get("loop", TD), print_s=change.get("print_s", PRINT_S))
    assert "\n" not in str(err.value)


def test_baseline_startup_matches_scipy_reference():
    # the observer baseline (update="sample", 12 PPR, 250 Hz): the whole window in time
    # (§4), its rows the pulses, u at a pulse the voltage acting there (before = after)
    from edcjax.observer import ObserverPD

    prof = SpeedProfile.ramp(0.0, TARGET, duration_s=RAMP_S)
    sc = Scenario.build(profile=prof, controller=ObserverPD.design(), ppr=12, voltage_limit_V=24.0)
    res = startup(sc, StartUp(strategy="ramp"), TimeDomain(update="sample"), print_s=0.1)
    a = _rows(res)
    assert int(res.handover_pulse) == -1 and bool(res.window_covered) and int(res.status) == 0
    spec = {"reference": {"speeds_rad_s": [0.0, TARGET], "ramp_s": [RAMP_S]},
            "baseline": {"ppr": 12, "voltage_limit_V": 24.0}, "startup": {"strategy": "ramp"}}
    ref = simulate_startup(spec, n_pulses=len(a), update="sample")
    np.testing.assert_allclose(a.t_s, ref["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.current_before_A, ref["current_before_A"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.current_after_A, ref["current_after_A"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(a.phase, ref["phase"])


def test_profile_metrics_of_a_spatial_run():
    # print modes 200 → 388 → 500 rad/s (0.5 s holds, 0.1 s ramps) through the spatial loop,
    # a batch of two derivative gains: one row per (scenario, ramp)
    import edcjax
    from edcjax.controllers import hc2
    from edcjax.loops import Window

    prof = SpeedProfile.print_modes([200.0, TARGET, 500.0], hold_s=[0.5, 0.5], ramp_s=[0.1, 0.1])
    scs = [Scenario.build(profile=prof, controller=hc2(kd=kd), voltage_limit_V=24.0) for kd in (12.0, 8.0)]
    res = edcjax.simulate(stack(scs), EventDriven(), Window(print_updates=150, settle_updates=0))
    df = profile_metrics(res, prof)
    assert list(df.scenario) == [0, 0, 1, 1] and list(df.ramp) == [1, 2, 1, 2]
    first = df[df.ramp == 1]
    # the loop starts on the reference at 200 rad/s without load: no error before ramp 1
    assert np.all(np.abs(first.hold_error_rad) < 1e-12)
    th = np.asarray(res.trace.theta_rad)[0]
    e = np.asarray(res.trace.position_error_rad)[0]
    on_ramp = (th >= 100.0 - 1e-9) & (th <= prof.ramp_start_rad[0] + prof.ramp_length_rad[0])
    assert first.ramp_deviation_rad.iloc[0] == pytest.approx(np.max(np.abs(e[on_ramp])), abs=1e-12)
    assert np.all(df.peak_error_rad >= df.ramp_deviation_rad - np.abs(df.hold_error_rad) - 1e-12)
    nominal = df[df.scenario == 0]  # kd = 12 settles within each 0.5 s hold
    assert np.all(np.isfinite(nominal.settling_time_s)) and np.all(nominal.settling_time_s > 0)
    # kd = 8 rings longer: where it does not settle before the hold's last quarter, NaN
    np.testing.assert_array_equal(np.isnan(df.settling_time_s), np.isnan(df.settling_pulses))


# --- review 21: the engine's fixes (bugs 1, 3, 4, 6; saveat, to_pandas) ----------------------


def test_saturated_fraction_on_a_hand_made_trace():
    phase = np.array([0, 1, 1, 1, 1, 1, 1, 1])
    m = startup_metrics(T, OMEGA, I_BEFORE, I_AFTER, U_BEFORE, U, E, VALID,
                        target_speed_rad_s=W_STAR, print_start_s=0.45, phase=phase,
                        voltage_limit_V=24.0)
    # closed-loop valid rows: pulses 2..6 (5 rows), at the limit only pulse 2 (|−24| = 24 V);
    # pulse 1 (12 V) is open loop, the padded rows (99 V, above the limit) are masked: 1/5
    assert float(m.saturated_fraction) == pytest.approx(0.2, abs=1e-15)
    assert np.isnan(float(_metrics().saturated_fraction))  # no limit given: NaN, not 0


def test_outcome_status_of_incomplete_startups():
    from edcjax.startup import _outcome
    from edcjax.status import Status, status_message

    def outcome(w, valid, e_print=0.1, covered=True, status=0):
        tr = SimpleNamespace(valid=jnp.asarray(valid), omega_rad_s=jnp.asarray(w, float))
        m = SimpleNamespace(n_pulses=jnp.sum(jnp.asarray(valid)),
                            print_position_error_rad=jnp.asarray(e_print, float))
        return int(_outcome(jnp.asarray(status), tr, m, jnp.asarray(covered), 100.0))

    w, v = [50.0, 99.0, 101.0, 300.0], [True, True, True, False]
    assert outcome(w, v) == Status.OK  # 99 ≥ (1 − 1 %) · 100 at a valid pulse
    assert outcome([50.0, 98.9, 80.0, 300.0], v) == Status.NOT_REACHED  # 300 is padding
    assert outcome(w, [False] * 4) == Status.STALLED  # no pulse at all (bug 4)
    assert outcome(w, v, e_print=math.nan) == Status.NOT_REACHED  # no printing pulse
    assert outcome(w, v, covered=False) == Status.NOT_REACHED
    assert outcome(w, v, status=Status.OVERSPEED) == Status.OVERSPEED  # a failure stands
    assert "target band" in status_message(Status.NOT_REACHED)


def test_speed_estimate_gradient_finite_without_a_new_pulse():
    # Bug 1: every scan iteration computes ω̂; one without a new pulse (T_k = 0: after the
    # hand-over, a scheduled instant) gave ω̂ = inf inside (v2 − v1) · T_k, and 0 · inf = NaN
    # in the reverse pass although the forward value was masked by a where.
    from edcjax.timedomain import _Common, _Start

    sc = _scenario()
    su = StartUp(strategy="ramp")
    st = _Start(sc, su, _Common(sc, TD, startup=True))

    def masked(c):  # the stamp equals the last one: no interval; the estimate is discarded
        est = (c, 1.0, 50.0, 0.01)
        _, w_hat, new = st.speed_estimate(est, 2.0 + c, c)
        return jnp.where(jnp.isfinite(w_hat), w_hat, 0.0) + sum(new)

    g = jax.grad(masked)(0.02)
    assert bool(jnp.isfinite(g))
    assert float(jax.grad(lambda c: st.speed_estimate((0.0, 0.0, 0.0, 0.0), 1.0, c)[1])(0.02)) \
        == pytest.approx(-2.0 / 0.02 ** 2, rel=1e-12)  # ω̂_1 = 2 θ_1 / t_1 (§4), d/dt_1


def test_spatial_substeps_chosen_or_refused_for_the_inductance():
    # Bug 3: after the hand-over (ω ≥ ω_*/2 = 194 rad/s) the spatial RK4 needs
    # h·R/(L·ω/2) ≤ 2.5 (edcjax.simulate's check, reused): L = 1 mH needs 26 sub-steps.
    from edcjax.simulation import _check_profile
    from edcjax.startup import _spatial_substeps

    sc = _scenario().replace(plant=_scenario().plant.replace(inductance_H=1e-3))
    chosen = _spatial_substeps(sc, StartUp(), TD, None)
    assert chosen.substeps == 26
    probe = sc.replace(reference=SpeedProfile.constant(TARGET / 2))
    _check_profile(probe, chosen)  # passes at 26 …
    with pytest.raises(ValueError, match="substeps >= 26"):
        _check_profile(probe, EventDriven(substeps=25))  # … and 25 is too few
    with pytest.raises(ValueError, match=r"startup: spatial_loop\.substeps = 4 .* >= 26") as err:
        startup(sc, StartUp(), TD, print_s=PRINT_S, spatial_loop=EventDriven(substeps=4))
    assert "\n" not in str(err.value)
    # no inductance, or no hand-over: the loop as given
    assert _spatial_substeps(_scenario(), StartUp(), TD, None).substeps == 4
    assert _spatial_substeps(sc, StartUp(handover_fraction=math.inf), TD, None).substeps == 4


def test_unreachable_target_is_not_ok():
    # Bug 6: at 5 V the motor's no-load speed (~166 rad/s here) is below ω_* = 388 rad/s
    from edcjax.status import Status

    sc = _scenario().replace(actuator=_scenario().actuator.replace(voltage_limit_V=5.0))
    res = startup(sc, StartUp(), TD, print_s=0.1)
    m = res.metrics
    n = int(m.n_pulses)
    assert int(res.status) == Status.NOT_REACHED and n > 0
    # the hand-over pulse is never past the valid rows (here: none within the window)
    k_h = int(res.handover_pulse)
    assert k_h == -1 and math.isnan(float(res.handover_time_s)) or 1 <= k_h <= n
    assert float(m.saturated_fraction) > 0.9  # the limit clips (nearly) every update
    assert float(np.max(res.to_pandas("trace").omega_rad_s)) < 0.5 * TARGET
    # bug 2b: the peak current is i(0+) = u(0)/R, the limit applied from rest (omega = 0)
    R = float(sc.plant.motor.resistance_ohm)
    assert float(m.peak_current_A) == pytest.approx(5.0 / R, rel=1e-12)


@pytest.mark.slow
def test_ramp_handover_gradient_matches_central_differences():
    # Bug 1 on the whole path (the fast test above pins the op); ~2 min, so marked slow.
    # rel 1e-3: central differences with h = 1e-3 have a truncation error ~h^2 f'''/6, far
    # below 1e-6 relative here; the adaptive steps move smoothly with kd (measured: 1e-8
    # relative at h = 1e-4). A NaN, a dropped dependence or a wrong sign fails it.
    from edcjax.controllers import hc2

    prof = SpeedProfile.ramp(0.0, TARGET, duration_s=0.3)  # the review's case

    def m(kd):
        sc = Scenario.build(speed_rad_s=TARGET, voltage_limit_V=24.0, controller=hc2(kd=kd))
        sc = sc.replace(reference=prof)
        return startup(sc, StartUp(strategy="ramp"), TD, print_s=0.1).metrics.print_position_error_rad

    g = float(jax.grad(m)(12.0))
    h = 1e-3
    fd = (float(m(12.0 + h)) - float(m(12.0 - h))) / (2 * h)
    assert np.isfinite(g) and g == pytest.approx(fd, rel=1e-3)


def test_saveat_and_to_pandas_alias(edc_runs):
    from edcjax.result import SaveAt

    handed, _ = edc_runs
    assert handed.to_pandas("summary").equals(handed.to_pandas())  # the alias of "metrics"
    k_h = int(handed.handover_pulse)
    row = handed.to_pandas("trace").set_index("pulse").loc[k_h]
    assert float(handed.handover_time_s) == float(row.t_s)  # the last time-domain pulse
    assert int(row.phase) == 1
    sc = _scenario()
    lean = startup(sc, StartUp(), TD, print_s=PRINT_S, spatial_loop=SPATIAL,
                   saveat=SaveAt(trace=False))  # the same compiled run: a cache hit
    assert lean.trace is None
    assert float(lean.metrics.print_deviation_rad) == float(handed.metrics.print_deviation_rad)
    with pytest.raises(ValueError, match="saveat"):
        startup(sc, StartUp(), TD, print_s=PRINT_S, saveat=True)


def test_ramp_peak_current_between_pulses_vs_scipy_dense(ramp_run):
    # Bug 2: the open-loop ramp u = min(200 t, 24 V) drives i = (u − k ω)/R up to its peak at
    # t = 0.12 s, where u reaches the limit, between pulses 1 and 2: no pulse row sees it.
    # Independent: solve_ivp (DOP853, rtol 1e-12) of eq. (1) from rest, its dense output on a
    # 1 µs grid over [0, t_2] (pulse 2 at θ = 4π); the run's peak is the larger of that and
    # the closed-loop rows (from pulse 2 on, where u switches at the pulses).
    from scipy.integrate import solve_ivp

    sc = _scenario()
    m = sc.plant.motor
    J, k, R, B = (float(getattr(m, n)) for n in ("inertia_kgm2", "torque_constant_Nm_per_A",
                                                   "resistance_ohm", "damping_Nms_per_rad"))
    assert float(sc.disturbance.load_Nm) == 0.0  # the test's plant has no load

    def u(t):
        return min(200.0 * t, 24.0)

    def rhs(t, y):
        return [y[1], (k * (u(t) - k * y[1]) / R - B * y[1]) / J]

    pulse2 = lambda t, y: y[0] - 4.0 * math.pi  # noqa: E731
    pulse2.terminal = True
    # max_step 1 ms: the kink of u at 0.12 s is not stepped over blindly
    sol = solve_ivp(rhs, (0.0, 1.0), [0.0, 0.0], method="DOP853", rtol=1e-12, atol=1e-12,
                    dense_output=True, events=pulse2, max_step=1e-3)
    # a 1 µs grid and the kink itself (i has its corner at 0.12 s: a grid point beside it
    # would miss ~slope · 1 µs ≈ 1e-4 A; elsewhere i is smooth, its grid error ≪ 1e-6 A)
    ts = np.union1d(np.linspace(0.0, sol.t[-1], 200001), [0.12])
    i_open = (np.minimum(200.0 * ts, 24.0) - k * sol.sol(ts)[1]) / R
    rows = ramp_run.to_pandas("trace")
    closed = rows[rows.pulse >= 2]
    true_peak = max(float(np.max(np.abs(i_open))),
                    float(np.max(np.abs(closed[["current_before_A", "current_after_A"]].to_numpy()))))
    t_peak = float(ts[np.argmax(i_open)])
    assert t_peak == pytest.approx(0.12, abs=1e-12)  # the ramp reaches 24 V there
    # the engine's dense output at 16 points per segment plus the segment ends (t_cap is a
    # scheduled instant): the true peak to the solvers' accuracy (1e-6 A)
    assert float(ramp_run.metrics.peak_current_A) == pytest.approx(true_peak, abs=1e-6)
    assert float(ramp_run.metrics.peak_current_A) > float(np.max(np.abs(
        rows[["current_before_A", "current_after_A"]].to_numpy()))) + 0.5  # rows miss it
    assert float(ramp_run.metrics.peak_voltage_V) == 24.0


def test_planned_speed_column_is_the_plan_in_time(edc_runs):
    handed, _ = edc_runs
    rows = handed.to_pandas("trace")
    # "edc" on ramp(0, 388, 0.2 s), linear in ω²(θ): constant α = 388/0.2 rad/s², so the
    # plan in time is ω = α t up to 0.2 s, then 388 (closed form, rounding only)
    expected = np.minimum(TARGET / RAMP_S * rows.t_s.to_numpy(), TARGET)
    np.testing.assert_allclose(rows.planned_speed_rad_s, expected, rtol=1e-12, atol=1e-9)
