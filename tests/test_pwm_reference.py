"""The switched H-bridge model (edcjax.drive + edcjax.timedriven) against the independent
reference of edcjax.pwm_reference: the scipy event-per-switch simulation and the analytic ripple.

The reference shares no code with the JAX path: it models the four switches and their diodes,
finds current zero crossings with solve_ivp events and treats discontinuous conduction (DCM)
explicitly. The JAX model is driven open loop (a controller that replays a voltage table), so the
two see the same command sequence: forward drive near the operating point, a reverse command that
reverses the current, a large forward command and a small one that puts unipolar drive into DCM.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import Disturbance, SaveAt, Scenario, TimeDriven, Window, simulate
from edcjax.controllers import Command, ControlLaw, Controller
from edcjax.drive import TLE6209_TABLE, PWMDrive, SwitchingTimes, freewheel
from edcjax.motor import MotorParams
from edcjax.pwm_reference import simulate_bridge, steady_ripple

jax.config.update("jax_enable_x64", True)

K, R, L, J, B = 0.028, 1.0, 1e-3, 1.83e-4, 3e-5
W0, LOAD, VS, TS = 388.0, 1e-3, 24.0, 4e-3
TYP = {k: v[0] for k, v in TLE6209_TABLE.items()}
# 11.5 V: near the operating point (DCM in unipolar drive below ~8 kHz); −6 V: the current
# reverses; 14 V: forward again, with a current against the drive direction at the switch-over;
# 2 V: far below the back-EMF, deep DCM (unipolar) / a negative mean current (bipolar).
U_TABLE = np.r_[np.full(10, 11.5), np.full(5, -6.0), np.full(10, 14.0), np.full(5, 2.0)]


class _TableLaw(ControlLaw):
    u: jnp.ndarray
    uff: jnp.ndarray

    def init(self):
        return (jnp.zeros((), jnp.int32),)

    def step(self, state, measurement, limit):
        k = state[0]
        u = self.u[jnp.minimum(k, self.u.shape[0] - 1)]
        ua = u if limit is None else limit(u)
        return Command(u_command_V=u, u_applied_V=ua, du_applied_V=ua - self.uff), (k + 1,), {}


class OpenLoop(Controller):
    """Replays u_V[k] over sample k (the controller contract, without feedback)."""

    u_V: jnp.ndarray

    def law(self, op, dtype=None):
        return _TableLaw(u=jnp.asarray(self.u_V, dtype), uff=jnp.asarray(op.feedforward_V, dtype))


def _jax_run(u, mode, f_pwm_Hz, times, inertia_kgm2=J, settle=0):
    drv = PWMDrive(supply_V=VS, f_pwm_Hz=f_pwm_Hz, mode=mode, model="switched", switching=times)
    sc = Scenario.build(speed_rad_s=W0, motor=MotorParams(inertia_kgm2=inertia_kgm2),
                        controller=OpenLoop(u_V=jnp.asarray(u)), ppr=12,
                        disturbance=Disturbance.build(load_Nm=LOAD, speed_rad_s=W0),
                        inductance_H=L, drive=drv)
    return simulate(sc, TimeDriven(sample_period_s=TS), Window.of(len(u), settle), saveat=SaveAt(trace=True))


def _reference(u, mode, f_pwm_Hz, times, inertia_kgm2=J):
    # The JAX loop starts with the current of the 2nd-order motor at u_0: (u_0 − K ω_0)/R.
    return simulate_bridge(u_per_sample_V=u, sample_period_s=TS, f_pwm_Hz=f_pwm_Hz, supply_V=VS, mode=mode,
                           resistance_ohm=R, inductance_H=L, torque_constant_Nm_per_A=K,
                           inertia_kgm2=inertia_kgm2, damping_Nms_per_rad=B, load_Nm=LOAD,
                           initial_speed_rad_s=W0, initial_current_A=(u[0] - K * W0) / R, switch_times=times)


@pytest.mark.parametrize("mode", ["bipolar", "unipolar"])
@pytest.mark.parametrize("f_pwm_Hz", [250.0, 2000.0])
def test_event_reference_matches_the_analytic_steady_state(mode, f_pwm_Hz):
    # Ideal switches, a huge inertia (constant speed, constant back-EMF): after 20 samples
    # (80 τ_e) the event simulation is in the periodic steady state of the closed form.
    # Both solve the same ideal circuit two ways (solve_ivp at rtol 1e-10 vs exponentials),
    # so they agree to 1e-6 A.
    u = np.full(20, 11.5)
    ref = _reference(u, mode, f_pwm_Hz, None, inertia_kgm2=1e3)
    a = steady_ripple(mode, 11.5, supply_V=VS, f_pwm_Hz=f_pwm_Hz, resistance_ohm=R, inductance_H=L,
                      emf_V=K * ref["omega_rad_s"][-1])
    assert ref["ripple_A"][-1] == pytest.approx(a["ripple_A"], abs=1e-6)
    assert ref["current_A"][-1] == pytest.approx(a["i_min_A"], abs=1e-6)  # a period starts at the minimum
    assert a["dcm"] == (mode == "unipolar")  # T ≥ τ_e/2 at 11.5 V: unipolar drive is in DCM
    assert (ref["dcm_fraction"][-1] > 0.05) == a["dcm"]
    if a["dcm"]:  # in DCM the average voltage exceeds D·V_s: V_m = e_b while i = 0
        assert a["v_mean_V"] > 11.5 + 0.5


@pytest.mark.parametrize("mode", ["bipolar", "unipolar"])
@pytest.mark.parametrize("f_pwm_Hz", [250.0, 4000.0])
def test_switched_model_matches_the_event_reference(mode, f_pwm_Hz):
    """Open loop over 30 samples (120 ms), TLE 6209 typical switching times: T = 4 τ_e and τ_e/4."""
    ref = _reference(U_TABLE, mode, f_pwm_Hz, TYP)
    res = _jax_run(U_TABLE, mode, f_pwm_Hz, SwitchingTimes.tle6209("typ"))
    tr = res.trace
    i = np.asarray(tr.current_A)
    w = np.asarray(tr.omega_rad_s)
    theta = W0 * np.asarray(tr.t_s) - np.asarray(tr.position_error_rad)
    i_ref = ref["current_A"][1:]
    # The scenario really crosses a current reversal and (unipolar) DCM, so the test can fail
    # where the old model froze the current direction for a period.
    # (i at a sample end is a period's start; adding the period's ripple bounds its peak).
    assert i_ref.min() < -5.0 and (i_ref + ref["ripple_A"]).max() > 1.0
    if mode == "unipolar":
        assert ref["dcm_fraction"].max() > 0.3
        assert np.all(i_ref[-5:] == 0.0) and np.all(i[-5:] == 0.0)  # the period ends in DCM
    # Tolerances: RK4 with h ≤ τ_e/4 per piece (a relative error of ~1e-4 of the current swing,
    # ≤ 35 A), plus the edges the JAX model places per period where the reference lets a switch's
    # delay run into the next period when the drive direction changes (a few µs at ≤ 35 A/ms:
    # ~0.1 A for one period, diluted by the mechanical time constant). Measured: |Δi| ≤ 1.7e-3 A,
    # |Δω| ≤ 0.018 rad/s, |Δθ| ≤ 1.6e-3 rad, ripple within 0.2 %.
    assert np.max(np.abs(i - i_ref)) < 5e-3
    assert np.max(np.abs(w - ref["omega_rad_s"][1:])) < 0.05
    assert np.max(np.abs(theta - ref["theta_rad"][1:])) < 5e-3
    assert float(res.summary.current_ripple_A) == pytest.approx(ref["ripple_A"].max(), rel=0.01)


def test_freewheel_zero_crossing_and_dcm():
    tau = L / R
    emf = K * W0
    # Forward drive, i > 0: V_m = 0, i → −e_b/R; the crossing of the exponential.
    v1, tz = freewheel(3.0, emf, 0.0, VS, R, L, 1.0)
    assert float(v1) == 0.0
    assert float(tz) == pytest.approx(tau * np.log((3.0 + emf / R) / (emf / R)), rel=1e-12)
    # i < 0 against the drive: the other diode, V_m = V_s, i → (V_s − e_b)/R > 0.
    v1, tz = freewheel(-2.0, emf, 0.0, VS, R, L, 1.0)
    assert float(v1) == VS
    assert float(tz) == pytest.approx(tau * np.log((-2.0 - (VS - emf) / R) / (-(VS - emf) / R)), rel=1e-12)
    # i = 0 with 0 < e_b < V_s: DCM at once; beyond V_s the current leaves zero (negative).
    assert float(freewheel(0.0, emf, 0.0, VS, R, L, 1e-3)[1]) == 0.0
    v1, tz = freewheel(0.0, 30.0, 0.0, VS, R, L, 1e-3)
    assert float(v1) == VS and float(tz) == 1e-3
    # Short piece: no crossing within it.
    assert float(freewheel(3.0, emf, 0.0, VS, R, L, 1e-5)[1]) == 1e-5
    # Differentiable (the simulator is grad-traceable through the crossing time).
    g = jax.grad(lambda i, e: freewheel(i, e, 0.0, VS, R, L, 1.0)[1], argnums=(0, 1))(3.0, emf)
    assert all(np.isfinite(float(x)) for x in g)
    assert float(g[0]) == pytest.approx(tau / (3.0 + emf / R), rel=1e-9)


def test_bipolar_edges_follow_the_current_at_each_edge():
    # Positive current at the first edge, negative at the second: each output edge takes the
    # delay of its own leg's role at its own edge (lecture 6.4.5), not one sign per period.
    d = PWMDrive(supply_V=VS, f_pwm_Hz=10e3, switching=SwitchingTimes.tle6209("typ"))
    e = {"rise_source": 4.9e-6, "rise_sink": 5.75e-6, "fall_source": 0.7e-6, "fall_sink": 4.15e-6}
    pts, V = d.bipolar_pieces(0.0, 1.0, -1.0)
    DT = 0.5 * d.period_s
    expect = sorted([0.0, e["rise_source"], e["fall_sink"], DT + e["fall_sink"], DT + e["rise_source"], d.period_s])
    np.testing.assert_allclose(np.asarray(pts), expect, atol=1e-15)
    # Left high for DT + fall_sink − rise_source, right high for T − DT − (rise_source − fall_sink):
    # both shrink by 0.75 µs, so the dead-time errors of the two edges cancel (mean V_s(2D − 1) = 0),
    # where one sign per period would give ∓V_s·t_eff/T = ∓6.24 V.
    assert float(jnp.sum(jnp.diff(pts) * V)) / d.period_s == pytest.approx(0.0, abs=1e-9)
    # Same sign at both edges: the constant-sign waveform of the averaged model.
    for s in (1.0, -1.0):
        pts, V = d.bipolar_pieces(3.0, s, s)
        assert float(jnp.sum(jnp.diff(pts) * V)) / d.period_s == pytest.approx(float(d.average_voltage(3.0, s)),
                                                                              abs=1e-9)


# 16 kHz bipolar and 4 kHz unipolar repeat what 8 kHz bipolar and 2 kHz unipolar check by default.
@pytest.mark.parametrize("mode, f_pwm_Hz", [("bipolar", 8000.0), ("unipolar", 2000.0),
                                             pytest.param("bipolar", 16000.0, marks=pytest.mark.slow),
                                             pytest.param("unipolar", 4000.0, marks=pytest.mark.slow)])
def test_averaged_model_mean_current_matches_the_event_reference(mode, f_pwm_Hz):
    """The averaged model's steady current (drive.mean_voltage) against the reference's mean current.

    Constant speed (huge inertia), TLE 6209 typical times, four commands around the operating point
    (u_ff ≈ 11.3 V), each held for 3 samples (12 τ_e: settled). Bipolar at 8 and 16 kHz: the ripple's
    minimum crosses zero, so the dead-time errors of the two edges cancel and the mean current sticks
    where the minimum is at zero; unipolar at 2 and 4 kHz: DCM. One current direction per period
    (drive.average_voltage) is off by 0.4–1.0 A here.
    """
    levels = [11.0, 11.3, 11.6, 12.0]
    u = np.repeat(levels, 3)
    ref = _reference(u, mode, f_pwm_Hz, TYP, inertia_kgm2=1e3)
    drv = PWMDrive(supply_V=VS, f_pwm_Hz=f_pwm_Hz, mode=mode, model="averaged", switching=SwitchingTimes.tle6209("typ"))
    sc = Scenario.build(speed_rad_s=W0, motor=MotorParams(inertia_kgm2=1e3), controller=OpenLoop(u_V=jnp.asarray(u)),
                        ppr=12, disturbance=Disturbance.build(load_Nm=LOAD, speed_rad_s=W0), inductance_H=L, drive=drv)
    tr = simulate(sc, TimeDriven(sample_period_s=TS, substeps=16), Window.of(len(u), 0),
                  saveat=SaveAt(trace=True)).trace
    i_avg = np.asarray(tr.current_A)[2::3]  # the end of each block: the averaged model has no ripple
    i_ref = ref["mean_current_A"][2::3]
    old = np.array([(float(drv.average_voltage(x, 1.0)) - K * W0) / R for x in levels])
    # Tolerance 0.12 A: the model's ripple triangle and DCM durations are the straight-line limit of
    # the exponential pieces, and at the bipolar sticking point the step of the mean voltage sits at
    # the triangle's half-ripple (4 % off), where the reference's current also depends on the side
    # it comes from (hysteresis of a few 0.01 A). Measured: ≤ 0.09 A bipolar, ≤ 0.04 A unipolar; the
    # constant-direction average misses by 0.4–1.0 A.
    assert np.max(np.abs(i_avg - i_ref)) < 0.12, (i_avg, i_ref)
    assert np.max(np.abs(old - i_ref)) > 0.36, (old, i_ref)


def test_bipolar_sticking_point_residual_is_bounded():
    """Where the bipolar ripple's minimum is at zero at an edge (8 kHz near u_ff), the dead-time error
    switches on and off with the load: the mean current sticks there. The JAX model reads the current
    direction at the commanded edge; the reference at every instant, letting the current rest at zero
    within the µs dead intervals. The residual of the period-start current is bounded here (measured
    0.08 A, against 0.5 A for one current direction per period in the averaged sense), so the section's
    8 kHz bipolar deviation rests on a model within 0.1 V (R = 1 Ω) of the reference's voltage.
    """
    u = np.repeat([11.0, 11.3, 11.45, 11.6, 12.0], 3)
    ref = _reference(u, "bipolar", 8000.0, TYP, inertia_kgm2=1e3)
    res = _jax_run(u, "bipolar", 8000.0, SwitchingTimes.tle6209("typ"), inertia_kgm2=1e3)
    i_jax = np.asarray(res.trace.current_A)[2::3]
    i_ref = ref["current_A"][1:][2::3]
    assert np.all(np.abs(i_ref[2:]) < 0.2)  # the period starts near zero current: the sticking point
    assert np.max(np.abs(i_jax - i_ref)) < 0.1, (i_jax, i_ref)


# bipolar (no DCM) is what the open-loop test checks already: slow only.
@pytest.mark.parametrize("mode", [pytest.param("bipolar", marks=pytest.mark.slow), "unipolar"])
def test_closed_loop_commands_replayed_in_the_reference(mode):
    """The baseline loop (ObserverPD, 12 PPR, 250 Hz) on the switched drive at 1 kHz (T = τ_e: large
    ripple, DCM in unipolar drive) for 0.24 s from rest at ω_r; its commands, replayed open loop in the
    event reference, give the same trajectory. Tolerances as for the open-loop test (same error
    sources). Measured: |Δθ| ≤ 2.2e-3 rad, |Δω| ≤ 0.010 rad/s, |Δi| = 0 (DCM at every sample end)
    unipolar; ≤ 1e-7 rad, 1.2e-5 rad/s, 8e-5 A bipolar.
    """
    from edcjax import ObserverPD

    n = 60
    drv = PWMDrive(supply_V=VS, f_pwm_Hz=1000.0, mode=mode, model="switched", switching=SwitchingTimes.tle6209("typ"))
    sc = Scenario.build(speed_rad_s=W0, controller=ObserverPD(), ppr=12,
                        disturbance=Disturbance.build(load_Nm=LOAD, speed_rad_s=W0), inductance_H=L, drive=drv)
    tr = simulate(sc, TimeDriven(sample_period_s=TS), Window.of(n, 0), saveat=SaveAt(trace=True)).trace
    u_trace = np.asarray(tr.u_V)  # u after the update at the end of sample k: applied over sample k + 1
    i = np.asarray(tr.current_A)
    # The first command (at t_0, not traced): an ObserverPD starting on the reference, with no error,
    # commands u_ff = K_ff ω_r (eq. 6, K_ff = k + BR/k); the test fails if that is not so.
    u_first = (K + B * R / K) * W0
    u = np.r_[u_first, u_trace[:-1]]
    ref = simulate_bridge(u_per_sample_V=u, sample_period_s=TS, f_pwm_Hz=1000.0, supply_V=VS, mode=mode,
                          resistance_ohm=R, inductance_H=L, torque_constant_Nm_per_A=K, inertia_kgm2=J,
                          damping_Nms_per_rad=B, load_Nm=LOAD, initial_speed_rad_s=W0,
                          initial_current_A=(u_first - K * W0) / R, switch_times=TYP)
    theta = W0 * np.asarray(tr.t_s) - np.asarray(tr.position_error_rad)
    if mode == "unipolar":
        assert ref["dcm_fraction"][10:].min() > 0.1  # the loop runs in DCM
    assert np.max(np.abs(i - ref["current_A"][1:])) < 5e-3
    assert np.max(np.abs(np.asarray(tr.omega_rad_s) - ref["omega_rad_s"][1:])) < 0.05
    assert np.max(np.abs(theta - ref["theta_rad"][1:])) < 5e-3
