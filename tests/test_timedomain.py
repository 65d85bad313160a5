"""The diffrax time-domain loop (edcjax.timedomain, docs/startup.md §3) against the scans.

The time-domain loop integrates eq. (1) in time with an adaptive 5th-order solver and
root-found pulse events; the spatial scan (eq. 3) and the time-driven scan integrate the
same physics with fixed-step RK4. Agreement between them is the independent check of §3.

Tolerances. With rtol = 1e-10 (the default) the adaptive solver's local error on ω
(≈ 388 rad/s) is ≈ 4e-8 rad/s per step; integrated over a run of ~0.2–0.8 s this gives a
measured global e_θ difference of 1–3e-8 rad against a converged spatial scan (S = 64 differs
from S = 8 by < 6e-8 rad on these scenarios). 1e-7 rad is therefore the solver tolerance
with a factor ≈ 3 of margin; a wrong pulse time, a missed ZOH switch or a sign error shows
up at 1e-3 rad or more. Gradients: both loops differentiate their own discretisation of
the same map; measured relative agreement 1e-8–2e-7, asserted at 1e-4 (the brief's).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import Disturbance, EventDriven, ObserverPD, Scenario, TimeDriven, Window, simulate
from edcjax.controllers import hc2
from edcjax.loops import TimeDomain
from edcjax.profiles import SpeedProfile
from edcjax.status import Status
from edcjax.timedomain import check_time_domain, time_domain

DIST_SINES = [dict(amplitude_Nm=2e-3, freq_rad_per_rad=0.2, phase_rad=0.3)]
DIST = Disturbance.build(load_Nm=1e-3, sines=DIST_SINES)
E_TOL_RAD = 1e-7   # module docstring: the solver's rtol carried through a run, ×3 margin
GRAD_RTOL = 1e-4


def _constant(**kw):
    kw.setdefault("disturbance", DIST)
    return Scenario.build(speed_rad_s=388.0, initial_speed_rad_s=380.0, **kw)


def _profile(**kw):
    # 200 → 388 rad/s, linear ramp of 0.3 s from θ = 20 rad, under a 24 V supply.
    prof = SpeedProfile.ramp(200.0, 388.0, start_rad=20.0, duration_s=0.3, shape="linear")
    kw.setdefault("disturbance", DIST)
    return Scenario.build(profile=prof, initial_speed_rad_s=198.0, voltage_limit_V=24.0, **kw)


def _deviation(sc, loop, n, settle, g):
    s = eqx.tree_at(lambda s: (s.controller.kp, s.controller.kd), sc, (g[0], g[1]))
    return simulate(s, loop, Window.of(n, settle)).summary.deviation_rad


@pytest.mark.parametrize("make", [_constant, _profile], ids=["constant", "profile"])
def test_pulse_updates_agree_with_the_spatial_scan(make):
    sc = make()
    n, settle = 40, 10
    sp = simulate(sc, EventDriven(substeps=8), Window.of(n, settle))
    td = simulate(sc, TimeDomain(), Window.of(n, settle))
    assert int(td.summary.status) == Status.OK
    e_sp, e_td = np.asarray(sp.trace.position_error_rad), np.asarray(td.trace.position_error_rad)
    assert np.max(np.abs(e_sp)) > 0.1  # a run with something to agree on
    np.testing.assert_allclose(e_td, e_sp, rtol=0, atol=E_TOL_RAD)
    # the pulse times (t_k ≈ 0.1–0.8 s): 1e-7 rad at ≥ 200 rad/s is ≤ 5e-10 s
    np.testing.assert_allclose(np.asarray(td.trace.t_s), np.asarray(sp.trace.t_s), rtol=0,
                               atol=5e-10)
    np.testing.assert_allclose(np.asarray(td.trace.u_V), np.asarray(sp.trace.u_V), rtol=0,
                               atol=1e-5)  # H_c2's gain ≈ 0.6 V per 1e-3 s ... per rad: ~1e-6 V
    np.testing.assert_allclose(float(td.summary.deviation_rad), float(sp.summary.deviation_rad),
                               rtol=0, atol=2 * E_TOL_RAD)
    np.testing.assert_allclose(float(td.summary.update_rate_Hz), float(sp.summary.update_rate_Hz),
                               rtol=1e-8)
    assert td.loop == "time_domain"


@pytest.mark.parametrize("make", [_constant, pytest.param(_profile, marks=pytest.mark.slow)],
                         ids=["constant", "profile"])
def test_gradients_wrt_kp_kd_agree_with_the_spatial_scan(make):
    # The constant case runs by default (~17 s on an idle core, most of it compiling
    # jax.grad through diffeqsolve and its events); the profile case (the same events and
    # adjoint, the law re-realised at every pulse) is slow-marked: ~50 s on 2 shared cores.
    sc = make()
    n, settle = 24, 6
    g0 = jnp.array([1.0, 12.0])
    g_sp = jax.grad(lambda g: _deviation(sc, EventDriven(substeps=8), n, settle, g))(g0)
    g_td = jax.grad(lambda g: _deviation(sc, TimeDomain(), n, settle, g))(g0)
    assert np.all(np.isfinite(g_td)) and np.all(np.abs(g_sp) > 1e-3)
    np.testing.assert_allclose(np.asarray(g_td), np.asarray(g_sp), rtol=GRAD_RTOL)


def test_sample_updates_agree_with_the_time_driven_loop():
    # The observer baseline at 12 PPR, 250 Hz, with a delay, a timer and a supply limit.
    c = ObserverPD.design()
    sc = Scenario.build(speed_rad_s=388.0, controller=c, ppr=12, initial_speed_rad_s=385.0,
                        disturbance=DIST, delay_s=1e-3, timer_resolution_s=1e-6,
                        voltage_limit_V=24.0)
    n, settle = 60, 10
    ref = simulate(sc, TimeDriven(substeps=32), Window.of(n, settle))
    td = simulate(sc, TimeDomain(update="sample"), Window.of(n, settle))
    assert int(td.summary.status) == Status.OK and td.loop == "time_domain_sample"
    np.testing.assert_array_equal(np.asarray(td.trace.pulse_count), np.asarray(ref.trace.pulse_count))
    # stamps floored to 1 µs: equal unless a pulse lies within the solvers' error of a tick
    np.testing.assert_allclose(np.asarray(td.trace.last_pulse_time_s),
                               np.asarray(ref.trace.last_pulse_time_s), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(td.trace.position_error_rad),
                               np.asarray(ref.trace.position_error_rad), rtol=0, atol=E_TOL_RAD)
    np.testing.assert_allclose(np.asarray(td.trace.u_V), np.asarray(ref.trace.u_V), rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(float(td.summary.pulse_rate_Hz), float(ref.summary.pulse_rate_Hz))


def test_third_order_plant_kvaerno5_and_tsit5_agree():
    # L/R = 0.1 ms, 160× below the 16 ms pulse period: stiff for the explicit solver.
    sc = _constant(inductance_H=1e-4, voltage_limit_V=24.0, delay_s=2e-3)
    n, settle = 30, 10
    sp = simulate(sc, EventDriven(substeps=256), Window.of(n, settle))  # h·R/(Lω) ≤ 2.5 needs ≥ 130
    e_sp = np.asarray(sp.trace.position_error_rad)
    runs = {}
    for solver in ("tsit5", "kvaerno5"):
        td = simulate(sc, TimeDomain(solver=solver), Window.of(n, settle))
        assert int(td.summary.status) == Status.OK
        np.testing.assert_allclose(np.asarray(td.trace.position_error_rad), e_sp, rtol=0,
                                   atol=E_TOL_RAD, err_msg=solver)
        runs[solver] = td
    # the current at the pulses (≈ 0.5 A; the spatial trace has none): rtol 1e-10 on i
    np.testing.assert_allclose(np.asarray(runs["kvaerno5"].trace.current_A),
                               np.asarray(runs["tsit5"].trace.current_A), rtol=0, atol=1e-7)


def test_vmapped_batch_with_different_event_counts():
    # Sample updates at 200 and 388 rad/s: 1.5 and 3 pulses per sample, so the inner event
    # loops run different counts; the third scenario stalls under a load it cannot carry
    # at the 24 V limit (failure as data: its status, a frozen state, its neighbours untouched). Each row
    # equals its own unbatched run.
    from edcjax import stack

    c = ObserverPD.design()

    def make(w, load):  # the structure of the sample-update test above: its program is reused
        return Scenario.build(speed_rad_s=w, controller=c, ppr=12, initial_speed_rad_s=w - 2.0,
                              disturbance=Disturbance.build(load_Nm=load, sines=DIST_SINES),
                              delay_s=1e-3, timer_resolution_s=1e-6, voltage_limit_V=24.0)

    scs = [make(200.0, 1e-3), make(388.0, 1e-3), make(388.0, 1.0)]
    loop, win = TimeDomain(update="sample"), Window.of(60, 10)
    batch = simulate(stack(scs), loop, win)
    assert list(np.asarray(batch.summary.status)) == [Status.OK, Status.OK, Status.STALLED]
    for i, s in enumerate(scs[:2]):
        one = simulate(s, loop, win)
        np.testing.assert_allclose(np.asarray(batch.trace.position_error_rad[i]),
                                   np.asarray(one.trace.position_error_rad), rtol=0, atol=1e-12)
    counts = np.asarray(batch.trace.pulse_count[:, -1])
    assert counts[1] > 1.8 * counts[0]
    failed = int(batch.summary.failed_at_update[2])
    assert 1 <= failed <= 60
    rows = np.asarray(batch.trace.position_error_rad[2])
    assert np.all(np.isfinite(rows)) and np.all(rows[failed - 1:] == rows[failed - 2])


def test_a_stalled_pulse_run_is_data():
    # No pulse within Δθ/(min_speed_fraction·ω_r): STALLED, the state frozen (same program
    # as the constant-speed agreement test: only the load differs).
    sc = _constant(disturbance=Disturbance.build(load_Nm=1.0, sines=DIST_SINES))
    res = simulate(sc, TimeDomain(), Window.of(40, 10))
    assert int(res.summary.status) == Status.STALLED
    failed = int(res.summary.failed_at_update)
    rows = np.asarray(res.trace.t_s)
    assert 1 <= failed <= 40 and np.all(np.isfinite(rows))
    assert np.all(rows[failed - 1:] == rows[failed - 2])


@pytest.mark.parametrize("change, key", [
    (dict(slot_errors_rad=[1e-3]), "encoder.slot_errors_rad"),
    (dict(clock_drift_ppm=50.0), "encoder.clock_drift_ppm"),
])
def test_refuses_what_it_does_not_model(change, key):
    sc = _constant(**change)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")) as err:
        check_time_domain(sc, TimeDomain())
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        simulate(sc, TimeDomain(), Window.of(5, 1))


def test_refuses_the_baseline_with_a_profile_and_bad_loop_fields():
    with pytest.raises(ValueError, match="update='sample'"):
        time_domain(_profile(controller=ObserverPD.design()), TimeDomain(update="sample"), 5, 1,
                    False)
    with pytest.raises(ValueError, match="time_domain.solver"):
        TimeDomain(solver="euler")
    with pytest.raises(ValueError, match="time_domain.update"):
        TimeDomain(update="both")


def test_measured_schedule_on_a_profile_agrees_with_the_spatial_scan():
    sc = _profile(controller=hc2(schedule_on="measured"), timer_resolution_s=1e-6)
    n, settle = 30, 5
    sp = simulate(sc, EventDriven(substeps=8), Window.of(n, settle))
    td = simulate(sc, TimeDomain(), Window.of(n, settle))
    np.testing.assert_allclose(np.asarray(td.trace.position_error_rad),
                               np.asarray(sp.trace.position_error_rad), rtol=0, atol=E_TOL_RAD)


# ------------------------------------------------------------------ start-up engine (§4)
def _startup_scenario(**kw):
    from edcjax.controllers import hc2 as _hc2

    prof = SpeedProfile.ramp(0.0, 388.0, duration_s=0.3)
    kw.setdefault("controller", _hc2())
    return Scenario.build(profile=prof, voltage_limit_V=24.0, **kw)


def _startup_spec(strategy, estimate, schedule_on, **ctrl):
    return {"motor": {}, "encoder": {"ppr": 1},
            "reference": {"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.3]},
            "controller": {"type": "Hc2", "kp": 1.0, "kd": 12.0, "voltage_limit_V": 24.0,
                           "schedule_on": schedule_on, **ctrl},
            "startup": {"strategy": strategy, "speed_estimate": estimate}}


@pytest.mark.parametrize("strategy, estimate, schedule_on", [
    ("edc", "accel", "reference"), ("ramp", "period", "measured")])
def test_startup_engine_agrees_with_reference_startup(strategy, estimate, schedule_on):
    # docs/startup.md §6 acceptance: pulse times within 1e-9 s, the current within 1e-6 A
    # (measured here: ≤ 3e-12 s and ≤ 4e-10 A; the scipy reference runs DOP853 at rtol 1e-12).
    from edcjax.reference_startup import simulate_startup
    from edcjax.startup import StartUp
    from edcjax.timedomain import time_domain_startup

    sc = _startup_scenario(controller=hc2(schedule_on=schedule_on))
    su = StartUp(strategy=strategy, speed_estimate=estimate, handover_fraction=float("inf"))
    n = 30
    out = jax.jit(lambda s: time_domain_startup(s, su, TimeDomain(), n + 3, False))(sc)
    ref = simulate_startup(_startup_spec(strategy, estimate, schedule_on), n_pulses=n)
    assert int(out.result.summary.status) == Status.OK and int(ref["status"]) == 0
    tr = out.result.trace
    np.testing.assert_array_equal(np.asarray(tr.update)[:n], ref["pulse"])
    np.testing.assert_allclose(np.asarray(tr.t_s)[:n], ref["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.current_A)[:n], ref["current_after_A"], rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr.u_V)[:n], ref["u_V"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(tr.phase)[:n], ref["phase"])
    np.testing.assert_allclose(np.asarray(out.speed_estimate_rad_s)[:n],
                               ref["speed_estimate_rad_s"], rtol=1e-8)
    closed = ref["phase"] == 1
    np.testing.assert_allclose(np.asarray(tr.position_error_rad)[:n][closed],
                               ref["position_error_rad"][closed], rtol=0, atol=1e-7)


def test_startup_engine_hands_over_a_consistent_state_and_vmaps():
    # A batch over the inertia (0.55×, 1×, 2.2×): each scenario hands over at its own pulse (the
    # event counts differ under one vmap); the SpatialStart is the state at that pulse.
    from edcjax import stack
    from edcjax.motor import MotorParams
    from edcjax.startup import StartUp
    from edcjax.timedomain import time_domain_startup

    scs = [_startup_scenario(motor=MotorParams(inertia_kgm2=J)) for J in (1.0e-4, 1.83e-4, 4.0e-4)]
    su = StartUp(handover_fraction=0.8)
    n_iter = 24
    fn = jax.jit(jax.vmap(lambda s: time_domain_startup(s, su, TimeDomain(), n_iter, True)))
    out = fn(stack(scs))
    k_h = np.asarray(out.handover_pulse)
    assert np.all(k_h >= 3) and len(set(k_h.tolist())) > 1
    tr = out.result.trace
    for i, k in enumerate(k_h):
        rows = np.asarray(tr.update[i])
        assert rows[k - 1] == k and np.all(rows[k:] == 0)  # nothing after the hand-over
        w = np.asarray(tr.omega_rad_s[i])[k - 1]
        assert w >= 0.8 * 388.0 and np.asarray(tr.omega_rad_s[i])[k - 2] < 0.8 * 388.0
        st = jax.tree.map(lambda x, i=i: x[i], out.start)
        assert int(st.pulse_index) == k
        np.testing.assert_allclose(float(st.time_s), np.asarray(tr.t_s[i])[k - 1], rtol=0,
                                   atol=0)
        w_r = float(st.reference.speed_at(st.theta_rad))
        np.testing.assert_allclose(float(st.dw_rad_s) + w_r, w, rtol=1e-12)
        # e_θ = θ_r(t_k) − θ_k from the handed-over δt, as the spatial loop will read it
        np.testing.assert_allclose(float(st.reference.angle_advance_rad(st.theta_rad, st.dt_s)),
                                   np.asarray(tr.position_error_rad[i])[k - 1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(float(st.u_V), np.asarray(tr.u_V[i])[k - 1], rtol=0, atol=0)


def test_baseline_startup_agrees_with_reference_startup():
    # The observer baseline (update="sample", 12 PPR, 250 Hz) from rest: open-loop ramp to
    # pulse 2, then the PD on the re-anchored ramp, a 1 ms delay; pulses, samples and output
    # instants are events/stops of one scan. Tolerances as the pulse-update start-up's.
    from edcjax.reference_startup import simulate_startup
    from edcjax.startup import StartUp
    from edcjax.timedomain import time_domain_startup

    prof = SpeedProfile.ramp(0.0, 388.0, duration_s=0.3)
    sc = Scenario.build(profile=prof, controller=ObserverPD.design(), ppr=12,
                        voltage_limit_V=24.0, delay_s=1e-3)
    su = StartUp(strategy="ramp", speed_estimate="accel", handover_fraction=float("inf"))
    n = 40
    out = jax.jit(lambda s: time_domain_startup(s, su, TimeDomain(update="sample"), 170,
                                                False))(sc)
    spec = {"motor": {}, "reference": {"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.3]},
            "baseline": {"ppr": 12, "voltage_limit_V": 24.0, "delay_s": 1e-3},
            "startup": {"strategy": "ramp", "speed_estimate": "accel"}}
    ref = simulate_startup(spec, n_pulses=n, update="sample")
    tr = out.result.trace
    assert int(out.result.summary.status) == Status.OK and int(np.sum(np.asarray(tr.update) > 0)) > n
    np.testing.assert_array_equal(np.asarray(tr.phase)[:n], ref["phase"])
    np.testing.assert_allclose(np.asarray(tr.t_s)[:n], ref["t_s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.current_A)[:n], ref["current_after_A"], rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr.u_V)[:n], ref["u_V"], rtol=0, atol=1e-6)


def test_refuses_a_delay_beyond_the_update_period():
    # one output in flight at a time: τ must end before the next pulse (16.2 ms at 388 rad/s)
    with pytest.raises(ValueError, match=r"actuator\.delay_s"):
        check_time_domain(_constant(delay_s=0.02), TimeDomain())
    with pytest.raises(ValueError, match=r"actuator\.delay_s"):
        check_time_domain(_constant(delay_s=5e-3), TimeDomain(update="sample"))
    check_time_domain(_constant(delay_s=5e-3), TimeDomain())  # below the pulse period: fine
