"""The event-driven loop with a speed profile (edcjax/spatial_profile.py, docs/startup.md §2).

Against the independent scipy reference (edcjax.reference, DOP853 at rtol = atol = 1e-12 in
time, which never sees the spatial form's kinks): the issue's 1e-6 rad over a whole profile.
Against the 0.4 constant-speed scan: a constant profile is the same model, so the two agree
to rounding. Gradients against finite differences, a vmapped batch against single runs,
float32 against float64 over a long profile, and the hand-over state: n pulses in one run
equal k pulses and a continuation from the state at k.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import Disturbance, EventDriven, Scenario, Window
from edcjax.controllers import hc2
from edcjax.loops import TimeDomain, TimeDriven
from edcjax.profiles import SpeedProfile
from edcjax.reference import simulate_reference
from edcjax.spatial import event_driven
from edcjax.spatial_profile import SpatialStart, event_driven_profile
from edcjax.status import Status

SPEEDS = [200.0, 388.0, 500.0]  # the print modes of the issue
HOLD_S, RAMP_S = [0.3, 0.3], [0.1, 0.1]
LOAD_NM = 1e-3
SINE = {"amplitude_Nm": 4e-4, "freq_rad_per_rad": 0.05, "phase_rad": 0.4}


def _scenario(profile, *, controller=None, disturbance=True, **build):
    """A scenario tracking ``profile`` (paper motor, 1 PPR): built at ω_0 (the initial
    speed) and given the profile."""
    w0 = float(np.asarray(profile.speeds_rad_s)[0])
    dist = Disturbance.build(load_Nm=LOAD_NM, sines=[SINE]) if disturbance else None
    sc = Scenario.build(speed_rad_s=w0, controller=controller or hc2(), disturbance=dist, **build)
    return sc.replace(reference=profile)


def _spec(reference, n, settle, *, controller=(), motor=(), encoder=()):
    """The same scenario as a spec dict for edcjax.reference (docs/startup.md §5)."""
    return {"reference": dict(reference), "controller": {"type": "Hc2", **dict(controller)},
            "motor": dict(motor), "encoder": {"ppr": 1, **dict(encoder)},
            "disturbance": {"load_Nm": LOAD_NM, "sine": [SINE]},
            "simulation": {"n_pulses": n, "settle_pulses": settle}}


N, SETTLE = 120, 20  # 1 PPR: ~10 pulses at 200, ramp, ~18 at 388, ramp (7), then 500 rad/s
# (case name, profile shape, Scenario.build keywords, spec tables, schedule_on, substeps)
CASES = [
    ("trapezoid", "linear", {}, {}, "reference", 16),
    ("s_curve", "s_curve", {}, {}, "reference", 16),
    # 11 V clips the acceleration to 388 rad/s and the climb to 500 rad/s (u_ff ≈ 14 V)
    ("delay+limit", "linear", {"delay_s": 4e-4, "voltage_limit_V": 11.0},
     {"controller": {"delay_s": 4e-4, "voltage_limit_V": 11.0}}, "reference", 16),
    ("inductance", "linear", {"inductance_H": 2e-3}, {"motor": {"inductance_H": 2e-3}},
     "reference", 32),
    ("measured", "s_curve", {"timer_resolution_s": 1e-6},
     {"encoder": {"timer_resolution_s": 1e-6}}, "measured", 16),
]


@pytest.mark.parametrize("name,shape,build,tables,schedule,substeps", CASES,
                         ids=[c[0] for c in CASES])
def test_profile_matches_scipy_reference(name, shape, build, tables, schedule, substeps):
    prof = SpeedProfile.print_modes(SPEEDS, hold_s=HOLD_S, ramp_s=RAMP_S, shape=shape)
    sc = _scenario(prof, controller=hc2(schedule_on=schedule), **build)
    res = edcjax.simulate(sc, EventDriven(substeps=substeps), Window.of(N, SETTLE))
    spec = _spec({"speeds_rad_s": SPEEDS, "hold_s": HOLD_S, "ramp_s": RAMP_S, "shape": shape}, N,
                 SETTLE, controller={"schedule_on": schedule, **tables.get("controller", {})},
                 motor=tables.get("motor", {}), encoder=tables.get("encoder", {}))
    ref = simulate_reference(spec)
    assert ref.status == 0 and int(res.summary.status) == Status.OK
    tr = res.trace
    np.testing.assert_array_equal(np.asarray(tr.update), ref.pulse)
    # the whole profile is run: the last rows are at the final speed
    assert float(tr.reference_speed_rad_s[-1]) == SPEEDS[-1]
    np.testing.assert_allclose(np.asarray(tr.reference_speed_rad_s),
                               ref.extras["reference_speed_rad_s"], rtol=1e-13)
    # The bound: 1e-6 rad on e_θ over the whole profile; pulse times to that bound
    # in time at the lowest speed (1e-6/200 = 5e-9 s). Measured ≈ 1e-10 rad (RK4 with the
    # ramp ends on sub-step boundaries; without that, 1.7e-3 rad: see spatial_profile.py).
    np.testing.assert_allclose(np.asarray(tr.position_error_rad), ref.position_error_rad,
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr.t_s), ref.t_s, rtol=0, atol=1e-6 / SPEEDS[0])
    np.testing.assert_allclose(np.asarray(tr.omega_rad_s), ref.omega_rad_s, rtol=0, atol=1e-5)
    # u: 1e-5 V, the constant-speed comparison's bound (H_c2's gain is about 1 V per ms)
    np.testing.assert_allclose(np.asarray(tr.u_V), ref.u_V, rtol=0, atol=1e-5)
    assert abs(float(res.summary.deviation_rad) - ref.deviation_rad) < 1e-6
    assert abs(float(res.summary.mean_position_error_rad) - ref.mean_position_error_rad) < 1e-6
    assert abs(float(res.summary.update_rate_Hz) - ref.update_rate_Hz) < 1e-9 * ref.update_rate_Hz
    if name == "delay+limit":  # the case exercises the limit
        assert float(res.summary.u_max_V) == 11.0 and float(res.summary.saturated_fraction) > 0
    if name == "trapezoid":  # the trace's columns
        frame = res.to_pandas("trace")
        assert "phase" not in frame.columns  # no start-up: no phase column
        theta = np.arange(1, N + 1) * 2 * math.pi
        np.testing.assert_allclose(frame["theta_rad"], theta)
        np.testing.assert_allclose(frame["reference_speed_rad_s"],
                                   np.asarray(jax.vmap(prof.speed_at)(jnp.asarray(theta))),
                                   rtol=1e-14)
        # t_s = t_r(θ_k) + δt_k, e_t = −δt_k
        tr_s = np.asarray(jax.vmap(prof.time_at)(jnp.asarray(theta)))
        np.testing.assert_allclose(frame["t_s"], tr_s - frame["time_error_s"], rtol=0, atol=1e-13)


def test_constant_speed_measured_schedule_matches_reference():
    """schedule_on="measured" with a ConstantSpeed goes to the profile loop (as
    SpeedProfile.constant) and agrees with the reference's measured schedule."""
    sc = Scenario.build(speed_rad_s=388.0, controller=hc2(schedule_on="measured"),
                        initial_speed_rad_s=370.0,
                        disturbance=Disturbance.build(load_Nm=LOAD_NM, sines=[SINE]))
    res = edcjax.simulate(sc, EventDriven(substeps=16), Window.of(80, 20))
    spec = _spec({"speed_rad_s": 388.0}, 80, 20, controller={"schedule_on": "measured"})
    spec["simulation"]["initial_speed_rad_s"] = 370.0
    ref = simulate_reference(spec)
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad,
                               rtol=0, atol=1e-6)
    # and it differs from the reference schedule (370 → 388: the schedule matters)
    base = edcjax.simulate(sc.replace(controller=hc2()), EventDriven(substeps=16),
                           Window.of(80, 20))
    assert float(jnp.max(jnp.abs(base.trace.u_V - res.trace.u_V))) > 1e-4


@pytest.mark.parametrize("build,substeps", [({}, 4), ({"delay_s": 3e-4, "inductance_H": 1e-3,
                                                   "voltage_limit_V": 15.0}, 16)],
                         ids=["plain", "delay+L+limit"])
def test_constant_profile_equals_constant_speed_path(build, substeps):
    """SpeedProfile.constant(ω) is the constant reference: the profile scan and the 0.4 scan
    solve the same equations with the same RK4 (dω_r/dθ = 0, a_r = 0), in a different order
    of operations. Measured: 2e-13 rad; bound 1e-11 rad (rounding over 300 pulses, far below
    any modelling error)."""
    sc = Scenario.build(speed_rad_s=388.0, initial_speed_rad_s=380.0,
                        disturbance=Disturbance.build(load_Nm=LOAD_NM, sines=[SINE]), **build)
    loop = EventDriven(substeps=substeps)
    a = jax.jit(lambda s: event_driven(s, loop, 300, 50, True))(sc)
    b = edcjax.simulate(sc.replace(reference=SpeedProfile.constant(388.0)), loop,
                        Window.of(300, 50))
    for field in ("position_error_rad", "t_s", "omega_rad_s", "u_V"):
        np.testing.assert_allclose(np.asarray(getattr(b.trace, field)),
                                   np.asarray(getattr(a.trace, field)), rtol=1e-13, atol=1e-11,
                                   err_msg=field)
    assert abs(float(a.summary.deviation_rad) - float(b.summary.deviation_rad)) < 1e-11
    assert abs(float(a.summary.update_rate_Hz) - float(b.summary.update_rate_Hz)) < 1e-9


def _ramp_scenario(kp, kd):
    prof = SpeedProfile.print_modes(SPEEDS[:2], hold_s=HOLD_S[:1], ramp_s=RAMP_S[:1])
    return eqx.tree_at(lambda s: (s.controller.kp, s.controller.kd), _scenario(prof), (kp, kd))


def test_grad_wrt_kp_kd_matches_finite_differences():
    """jax.grad of Σ e_θ² over a ramp 200 → 388 rad/s w.r.t. (Kp, Kd) is finite and equals
    central differences (step 1e-5: truncation ~1e-10 relative, rounding ~1e-9)."""
    window = Window.of(60, 0)

    def loss(p):
        res = edcjax.simulate(_ramp_scenario(p[0], p[1]), EventDriven(substeps=2), window)
        return jnp.sum(res.trace.position_error_rad ** 2)

    p0 = jnp.asarray([1.0, 12.0])
    g = jax.grad(loss)(p0)
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.min(jnp.abs(g))) > 0
    eps = 1e-5
    for i in range(2):
        e = jnp.zeros(2).at[i].set(eps)
        fd = (loss(p0 + e) - loss(p0 - e)) / (2 * eps)
        assert abs(float(g[i]) - float(fd)) <= 1e-6 * abs(float(fd)), (i, g, fd)


def test_vmapped_batch_equals_single_runs_and_a_stall_is_data():
    """A batch of three profiles (different ramp lengths and loads) in one vmapped call
    equals each run alone; the third stalls (a load far beyond the motor's torque) and is
    frozen with its status while its neighbours are untouched."""
    profs = [SpeedProfile.ramp(200.0, 388.0, start_rad=60.0, length_rad=L) for L in (80.0, 150.0, 150.0)]
    # 1 N·m needs 36 A, 36 V at standstill: beyond the 24 V supply
    loads = [1e-3, -5e-4, 1.0]
    scs = [Scenario.build(speed_rad_s=200.0, disturbance=Disturbance.build(load_Nm=ld),
                          voltage_limit_V=24.0).replace(reference=p) for p, ld in zip(profs, loads)]
    window = Window.of(100, 10)
    batch = edcjax.simulate(edcjax.stack(scs), EventDriven(substeps=4), window)
    status = np.asarray(batch.summary.status)
    assert status[0] == Status.OK and status[1] == Status.OK and status[2] == Status.STALLED
    assert int(batch.summary.failed_at_update[2]) > 0
    for i in range(3):
        one = edcjax.simulate(scs[i], EventDriven(substeps=4), window)
        for field in ("position_error_rad", "u_V", "omega_rad_s", "t_s"):
            np.testing.assert_allclose(np.asarray(getattr(batch.trace, field)[i]),
                                       np.asarray(getattr(one.trace, field)), rtol=1e-12,
                                       atol=1e-13, err_msg=f"{field} {i}")
    assert np.all(np.isfinite(np.asarray(batch.trace.position_error_rad)))
    assert np.all(np.isfinite(np.asarray(batch.summary.deviation_rad)))


def test_float32_has_no_drift_over_a_long_profile():
    """float32 against float64 over 1,500 pulses (200 → 388 → 500 rad/s, then ~18 s at
    500 rad/s: θ up to 9.4e3 rad, where a float32 angle's ulp is 1e-3 rad). The state is
    relative (δt, Δω), so the difference stays at the float32 rounding of the state and
    does not grow: the last 400 pulses differ no more than 2× the pulses 100–500, and
    below 1e-4 rad."""
    prof = SpeedProfile.print_modes(SPEEDS, hold_s=HOLD_S, ramp_s=RAMP_S)
    sc = _scenario(prof)
    window = Window.of(1500, 100)
    e64 = np.asarray(edcjax.simulate(sc, EventDriven(substeps=4), window).trace.position_error_rad)
    r32 = edcjax.simulate(sc.astype(jnp.float32), EventDriven(substeps=4), window)
    assert r32.trace.position_error_rad.dtype == jnp.float32
    diff = np.abs(np.asarray(r32.trace.position_error_rad, dtype=float) - e64)
    early, late = diff[100:500].max(), diff[-400:].max()
    assert late < 1e-4 and late <= 2.0 * max(early, 1e-6), (early, late)


def test_continuation_from_the_state_at_k_equals_one_run():
    """SpatialStart: n pulses in one run equal k pulses, then a run of n − k pulses from
    the state at pulse k (rows numbered k + 1 …), with every piece of state the start
    carries: the delayed output, the current, the controller's history, the last stamp
    interval (measured schedule), the stamps' time base (timer). To rounding: the anchor
    t_r(θ_k) is re-formed as t_k − δt_k (t ≈ 0.5 s, ulp 1e-16 s), and the loop carries
    it on; measured 1.3e-12 rad, bound 1e-10 rad."""
    prof = SpeedProfile.print_modes(SPEEDS, hold_s=HOLD_S, ramp_s=RAMP_S)
    sc = _scenario(prof, controller=hc2(schedule_on="measured"), delay_s=3e-4,
                   inductance_H=2e-3, timer_resolution_s=1e-6)
    loop = EventDriven(substeps=8)
    n, k = 140, 70  # through both ramps
    full = jax.jit(lambda s: event_driven_profile(s, loop, n, 0, True))(sc)
    first, state = jax.jit(lambda s: event_driven_profile(s, loop, k, 0, True,
                                                          final_state=True))(sc)
    assert isinstance(state, SpatialStart) and int(state.pulse_index) == k
    rest = jax.jit(lambda s, st: event_driven_profile(s, loop, n - k, 0, True, start=st))(sc, state)
    np.testing.assert_array_equal(np.asarray(rest.trace.update), np.arange(k + 1, n + 1))
    np.testing.assert_array_equal(np.asarray(rest.trace.phase), 2)
    for field in ("position_error_rad", "t_s", "omega_rad_s", "u_V", "theta_rad"):
        joined = np.concatenate([np.asarray(getattr(first.trace, field)),
                                 np.asarray(getattr(rest.trace, field))])
        np.testing.assert_allclose(joined, np.asarray(getattr(full.trace, field)), rtol=1e-12,
                                   atol=1e-10, err_msg=field)


def test_refusals_name_the_key_before_compiling():
    prof = SpeedProfile.print_modes(SPEEDS, hold_s=HOLD_S, ramp_s=RAMP_S)
    sc = _scenario(prof)
    window = Window.of(10, 0)
    with pytest.raises(ValueError, match="TimeDomain"):
        edcjax.simulate(sc, TimeDriven(), window)
    with pytest.raises(ValueError, match="encoder.slot_errors_rad"):
        edcjax.simulate(sc.replace(encoder=sc.encoder.replace(
            slot_errors_rad=jnp.asarray([0.0]))), EventDriven(), window)
    # simulate's dispatch to the diffrax loop checks before compiling too (docs/startup.md §3)
    with pytest.raises(ValueError, match="encoder.slot_errors_rad.*TimeDomain"):
        edcjax.simulate(sc.replace(encoder=sc.encoder.replace(
            slot_errors_rad=jnp.asarray([0.0]))), TimeDomain(), window)
    with pytest.raises(ValueError, match="encoder.clock_drift_ppm"):
        edcjax.simulate(sc.replace(encoder=sc.encoder.replace(
            clock_drift_ppm=jnp.asarray(50.0))), EventDriven(), window)
    # the delay must end before the shortest pulse period, at 500 rad/s (12.6 ms)
    with pytest.raises(ValueError, match="actuator.delay_s.*highest speed"):
        edcjax.simulate(sc.replace(actuator=sc.actuator.replace(delay_s=jnp.asarray(0.0130))),
                        EventDriven(), window)
    standstill = SpeedProfile.ramp(0.0, 388.0, length_rad=100.0)
    with pytest.raises(ValueError, match="standstill"):
        edcjax.simulate(Scenario.build(speed_rad_s=388.0, initial_speed_rad_s=1.0)
                        .replace(reference=standstill), EventDriven(), window)
    with pytest.raises(ValueError, match="schedule_on"):
        hc2(schedule_on="estimate")
    with pytest.raises(ValueError, match="schedule_on"):
        edcjax.simulate(Scenario.build(speed_rad_s=388.0, controller=hc2(schedule_on="measured")),
                        TimeDriven(), window)
