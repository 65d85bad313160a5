"""The time-driven baseline: JAX simulator against its scipy reference, design, batching, failures.

Tolerances (float64), from the issue: position error at the sample instants 1e-7 rad,
control values 1e-6 V. The reference (edcjax.reference_timedriven) runs DOP853 at
rtol 1e-11 with a terminal event per pulse; measured here its agreement with the JAX path
at 8 RK4 sub-steps per 4 ms sample is ~1e-9 rad and ~1e-9 V, so the issue's tolerances
leave two orders of margin.
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from physical_strategies import angle, torque

import edcjax
from edcjax import (
    Disturbance,
    EventDriven,
    MotorParams,
    SaveAt,
    Scenario,
    Status,
    TimeDriven,
    Window,
    simulate,
)
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.observer import DEFAULT_SAMPLE_PERIOD_S, ObserverPD, zoh_model
from edcjax.reference_timedriven import simulate_timedriven_reference

# One loop and one window for (almost) every test, so the compiled simulator is shared
# between tests.
N_SAMPLES = 100  # 0.4 s at 4 ms: ≥ 6 pulses at 1 PPR, ≥ 300 at 12 PPR
SETTLE = 20
LOOP = TimeDriven()  # T_s = 4 ms, 8 sub-steps: the ObserverPD default
WIN = Window.of(N_SAMPLES, SETTLE)
NO_TRACE = SaveAt(trace=False)
PAPER_MOTOR = {"inertia_kgm2": 1.83e-4, "torque_constant_Nm_per_A": 0.028,
               "resistance_ohm": 1.0, "damping_Nms_per_rad": 3.0e-5}
PAPER_DIST = dict(
    load_Nm=1e-3,
    sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8.0e-3, phase_rad=0.3)],
    sheets=[dict(pages_per_min=80, torque_Nm=2e-3, nip_length_rad=150, entry_width_rad=6.3,
                 exit_width_rad=6.3, first_sheet_rad=20)],
)


def baseline(speed_rad_s, **kw):
    """The baseline scenario: an ObserverPD on a 12 PPR encoder (0.1's baseline_scenario)."""
    kw.setdefault("controller", ObserverPD())
    kw.setdefault("ppr", 12)
    return Scenario.build(speed_rad_s=speed_rad_s, **kw)


def from_spec(spec):
    """(scenario, loop, window) of a spec's baseline (0.1's baseline_from_spec)."""
    return (scenario_from_spec(spec, "baseline"), loop_from_spec(spec, "baseline"),
            window_from_spec(spec, "baseline"))


@st.composite
def baseline_specs(draw):
    speed = draw(st.floats(250.0, 500.0))
    scale = lambda: draw(st.floats(0.7, 1.3))
    motor = {k: v * scale() for k, v in PAPER_MOTOR.items()}
    # Every scenario has one sine and one sheet train (so the compiled shapes repeat);
    # the mix varies through the amplitudes, each of which may be zero.
    maybe = lambda hi: draw(torque(0.0, hi))
    ppm = draw(st.floats(60.0, 120.0))
    pitch = speed * 60.0 / ppm
    w_in = draw(st.floats(2 * math.pi, 12.0))
    w_out = draw(st.floats(2 * math.pi, 12.0))
    dist = {
        "load_Nm": draw(torque(-1e-3, 3e-3)),
        "sine": [{
            "amplitude_Nm": maybe(1e-3),
            "freq_rad_per_rad": draw(st.floats(1e-3, 0.2)),
            "phase_rad": draw(angle(0.0, 2 * math.pi)),
        }],
        "sheets": [{
            "pages_per_min": ppm,
            "torque_Nm": maybe(4e-3),
            "nip_length_rad": w_in + draw(st.floats(0.1, 0.8)) * (pitch - w_in - w_out),
            "entry_width_rad": w_in,
            "exit_width_rad": w_out,
            "first_sheet_rad": draw(angle(0.0, 40.0)),
        }],
    }
    sim = {"n_samples": N_SAMPLES, "settle_samples": SETTLE}
    if draw(st.booleans()):
        sim["initial_speed_rad_s"] = speed * draw(st.floats(0.95, 1.05))
    return {
        "motor": motor,
        "reference": {"speed_rad_s": speed},
        "disturbance": dist,
        "baseline": {
            "ppr": draw(st.sampled_from([12, 12, 1])),
            "timer_resolution_s": draw(st.sampled_from([0.0, 0.0, 1e-6])),
            "substeps": 8,
            "model": PAPER_MOTOR,  # the observer predicts with the nominal motor
        },
        "simulation": sim,
    }


# Derandomized or not is the profile's choice (conftest.py); every drawn spec is valid.
@settings(max_examples=10, deadline=None)
@given(baseline_specs())
def test_jax_matches_scipy_reference(spec):
    ref = simulate_timedriven_reference(spec)
    assert ref.status == 0, ref.status_message
    res = simulate(*from_spec(spec))
    assert res.loop == "time_driven"
    assert int(res.summary.status) == 0
    tr = res.trace
    np.testing.assert_array_equal(np.asarray(tr.update), ref.sample)
    np.testing.assert_allclose(np.asarray(tr.position_error_rad), ref.position_error_rad, rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tr.u_V), ref.u_V, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(tr.pulse_count), ref.pulse_count)
    np.testing.assert_allclose(np.asarray(tr.last_pulse_time_s), ref.last_pulse_time_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.estimated_position_error_rad),
                               ref.estimated_position_error_rad, rtol=0, atol=1e-7)
    assert float(res.summary.deviation_rad) == pytest.approx(ref.deviation_rad, abs=2e-7)


def test_reference_rederives_the_default_gains():
    """The reference derives its default gains independently (charpoly matching)."""
    spec = {"reference": {"speed_rad_s": 388.0}, "simulation": {"n_samples": 2}}
    gains = simulate_timedriven_reference(spec).extras["gains"]
    for name, value in ObserverPD().tuning_parameters().items():
        assert gains[name] == pytest.approx(value, rel=1e-9), name


# --------------------------------------------------------------------------- design
def test_defaults_are_the_documented_pole_placement():
    c = ObserverPD()
    d = ObserverPD.design()
    for name, value in c.tuning_parameters().items():
        assert value == pytest.approx(float(d.tuning_parameters()[name]), rel=1e-12), name
    T = DEFAULT_SAMPLE_PERIOD_S
    for matrix, (wn, zeta) in ((c.controller_matrix(), (8.0, 0.7)), (c.observer_matrix(), (60.0, 0.7))):
        s = -zeta * wn + 1j * wn * math.sqrt(1 - zeta**2)
        eig = np.sort_complex(np.linalg.eigvals(matrix))
        np.testing.assert_allclose(eig, np.sort_complex([np.exp(s * T), np.exp(np.conj(s) * T)]), atol=1e-12)
    # separation: the closed loop has exactly the controller and observer poles
    A = c.closed_loop_matrices()[0]
    both = np.concatenate([np.linalg.eigvals(c.controller_matrix()), np.linalg.eigvals(c.observer_matrix())])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A)), np.sort_complex(both), atol=1e-9)
    # the design target: |S| = 0.30 at the paper's main disturbance, 8.0e-3 rad/rad at 388 rad/s
    assert float(c.sensitivity(8.0e-3 * 388.0)) == pytest.approx(0.30, abs=0.01)
    assert float(c.sensitivity(1e-3)) < 1e-3  # a constant load is rejected by the loop


def test_zoh_model_matches_matrix_exponential():
    from scipy.linalg import expm

    m = MotorParams()
    a = float(m.total_damping_Nms_per_rad / m.inertia_kgm2)
    b = float(m.voltage_to_torque_Nm_per_V / m.inertia_kgm2)
    M = expm(np.array([[0, 1, 0], [0, -a, b], [0, 0, 0]]) * 0.004)
    Phi, Gam = zoh_model(m, 0.004)
    np.testing.assert_allclose(Phi, M[:2, :2], rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(Gam, M[:2, 2], rtol=1e-12)


# --------------------------------------------------------------------------- physics
def _paper_dist(scale=1.0, load_Nm=1e-3):
    sines = [dict(x, amplitude_Nm=x["amplitude_Nm"] * scale) for x in PAPER_DIST["sines"]]
    sheets = [dict(x, torque_Nm=x["torque_Nm"] * scale) for x in PAPER_DIST["sheets"]]
    return Disturbance.build(load_Nm=load_Nm, sines=sines, sheets=sheets, speed_rad_s=388.0)


def test_no_disturbance_tracks_exactly():
    sc = baseline(388.0, disturbance=_paper_dist(0.0, 0.0))
    res = simulate(sc, LOOP, WIN)
    tr = res.trace
    assert np.max(np.abs(np.asarray(tr.position_error_rad))) < 1e-12
    np.testing.assert_allclose(np.asarray(tr.u_V), 0.029071428571428571 * 388.0, rtol=1e-12)
    assert float(res.summary.update_rate_Hz) == 250.0
    assert float(res.summary.pulse_rate_Hz) == pytest.approx(12 * 388 / (2 * math.pi), rel=1e-2)


def _paper_spec(**baseline):
    return {
        "reference": {"speed_rad_s": 388.0},
        "disturbance": {"load_Nm": PAPER_DIST["load_Nm"], "sine": PAPER_DIST["sines"],
                        "sheets": PAPER_DIST["sheets"]},
        "baseline": baseline,
        "simulation": {"n_samples": 60, "initial_speed_rad_s": 300.0},
    }


def test_integrator_converges_with_order_four():
    """Log-log slope of the e_θ error against the sub-step size (start-up from 300 rad/s).

    Measured against the scipy reference, whose own error (~1e-10 rad) is below the errors
    fitted here.
    """
    spec = _paper_spec()
    ref = simulate_timedriven_reference(spec)
    sc, loop, window = from_spec(spec)
    subs = np.array([1, 2, 4])
    errs = []
    for s in subs:
        loop = dataclasses.replace(loop, substeps=int(s))
        e = np.asarray(simulate(sc, loop, window).trace.position_error_rad)
        errs.append(np.max(np.abs(e - ref.position_error_rad)))
    errs = np.array(errs)
    assert np.all(errs > 1e-9), errs
    slope = np.polyfit(np.log(1.0 / subs), np.log(errs), 1)[0]
    assert slope > 3.5, (slope, errs)


def test_timer_quantisation_rounds_stamps_down():
    res_s = 5e-5
    spec = _paper_spec(timer_resolution_s=res_s)
    ref = simulate_timedriven_reference(spec)
    tr = simulate(*from_spec(spec)).trace
    stamps = np.asarray(tr.last_pulse_time_s)
    np.testing.assert_allclose(stamps / res_s, np.round(stamps / res_s), atol=1e-6)
    np.testing.assert_allclose(stamps, ref.last_pulse_time_s, atol=1e-9)
    exact = ref.pulse_times_s[np.asarray(tr.pulse_count) - 1]  # the exact time of pulse n
    assert np.all(stamps <= exact + 1e-12) and np.all(exact < stamps + res_s)
    np.testing.assert_allclose(np.asarray(tr.u_V), ref.u_V, atol=1e-6)


def test_spec_holds_at_388_with_default_gains():
    res = simulate(baseline(388.0, disturbance=_paper_dist()), LOOP, Window.of(1750, 500),
                   saveat=NO_TRACE)
    assert int(res.summary.status) == 0
    assert float(res.summary.deviation_rad) < 0.25
    assert float(res.summary.max_observer_error_rad) < 0.02


# --------------------------------------------------------------------------- batching, failures
def _batch(n, seed=0):
    """Random speeds, inertias and disturbance amplitudes, all with the paper's shapes."""
    rng = np.random.default_rng(seed)
    scs = []
    for _ in range(n):
        speed = float(rng.uniform(250, 500))
        d = Disturbance.build(
            load_Nm=float(rng.uniform(0, 2e-3)),
            sines=[dict(PAPER_DIST["sines"][0], amplitude_Nm=float(rng.uniform(0, 1e-3)))],
            sheets=[dict(PAPER_DIST["sheets"][0], torque_Nm=float(rng.uniform(0, 3e-3)),
                         nip_length_rad=0.3 * speed * 0.75)],
            speed_rad_s=speed,
        )
        scs.append(baseline(speed, disturbance=d,
                            motor=MotorParams(inertia_kgm2=1.83e-4 * float(rng.uniform(0.8, 1.2)))))
    return scs


def test_vmap_equals_python_loop():
    scs = _batch(16)
    batch = edcjax.stack(scs)
    rb = simulate(batch, LOOP, WIN)
    for i in (0, 7, 15):
        r1 = simulate(scs[i], LOOP, WIN)
        for name in ("deviation_rad", "mean_position_error_rad", "u_max_V", "pulse_rate_Hz"):
            assert float(getattr(rb.summary, name)[i]) == pytest.approx(
                float(getattr(r1.summary, name)), rel=1e-12, abs=1e-15), name
    frame = rb.summary_frame()
    assert len(frame) == 16 and (frame["status_message"] == "ok").all()


def test_stall_is_flagged_frozen_and_neighbours_unchanged():
    scs = _batch(16)  # the batch shape of test_vmap_equals_python_loop: one compile for both
    # 5 N·m of load stops the motor within ~15 ms, long before the PD can respond
    scs[1] = eqx.tree_at(lambda s: s.disturbance.load_Nm, scs[1], jnp.asarray(5.0))
    res = simulate(edcjax.stack(scs), LOOP, WIN)
    status = np.asarray(res.summary.status)
    assert status[1] == Status.STALLED and np.all(np.delete(status, 1) == Status.OK)
    k = int(res.summary.failed_at_update[1])
    assert 1 <= k <= N_SAMPLES
    e = np.asarray(res.trace.position_error_rad[1])
    assert np.all(np.isfinite(e)) and np.all(e[k - 1:] == e[k - 1])  # frozen at the last good sample
    assert np.all(np.isfinite(np.asarray(res.summary.deviation_rad)))
    for j in (0, 2):
        alone = simulate(scs[j], LOOP, WIN)
        np.testing.assert_allclose(np.asarray(res.trace.u_V[j]), np.asarray(alone.trace.u_V), rtol=1e-14)


def test_runaway_is_overspeed_not_stalled_and_neighbours_unchanged():
    """A −1000 N·m load drives the motor to ~20,000 rad/s within a sample; the PD then
    brakes it with −37 kV until it stalls, which the loop used to report (STALLED at sample
    139 of the default window, ok in a short one). It is OVERSPEED, at the first sample."""
    scs = _batch(16)  # the batch shape of test_vmap_equals_python_loop: one compile for all
    scs[1] = eqx.tree_at(lambda s: s.disturbance.load_Nm, scs[1], jnp.asarray(-1000.0))
    res = simulate(edcjax.stack(scs), LOOP, WIN)
    status = np.asarray(res.summary.status)
    assert status[1] == Status.OVERSPEED and np.all(np.delete(status, 1) == Status.OK)
    assert int(res.summary.failed_at_update[1]) == 1
    wr = float(scs[1].reference.speed_rad_s)
    omega = np.asarray(res.trace.omega_rad_s[1])
    assert np.all(omega <= 3.0 * wr) and np.all(omega == omega[0])  # frozen at t_0
    assert int(res.summary.n_window_updates[1]) == 0
    assert res.summary_frame().loc[1, "status_message"].startswith("over-speed")
    for j in (0, 2):
        alone = simulate(scs[j], LOOP, WIN)
        np.testing.assert_allclose(np.asarray(res.trace.u_V[j]), np.asarray(alone.trace.u_V), rtol=1e-14)


def test_overspeed_threshold_means_the_same_in_both_loops():
    """ω > max_speed_fraction · ω_r at an update is over-speed in the event-driven loop
    (checked at every pulse) and in the baseline (at every sample): a start at 2 ω_r is
    over-speed for a bound of 1.5 in both, at the first update, and fine for the default 3."""
    wr = 388.0
    edc = Scenario.build(speed_rad_s=wr, disturbance=_paper_dist(), initial_speed_rad_s=2 * wr)
    base = baseline(wr, disturbance=_paper_dist(), initial_speed_rad_s=2 * wr)
    for frac, expected, at in ((1.5, Status.OVERSPEED, 1), (3.0, Status.OK, -1)):
        e = simulate(edc, EventDriven(max_speed_fraction=frac), Window.of(60, 10),
                     saveat=NO_TRACE).summary
        b = simulate(base, TimeDriven(max_speed_fraction=frac), WIN, saveat=NO_TRACE).summary
        assert (int(e.status), int(e.failed_at_update)) == (expected, at), frac
        assert (int(b.status), int(b.failed_at_update)) == (expected, at), frac
    for loop in (EventDriven, TimeDriven):
        with pytest.raises(ValueError, match="simulation.max_speed_fraction must be > 1"):
            loop(max_speed_fraction=1.0)


def test_nonfinite_parameter_is_flagged():
    sc = baseline(388.0, disturbance=_paper_dist())
    sc = eqx.tree_at(lambda s: s.controller.kp_V_per_rad, sc, jnp.nan)
    res = simulate(sc, LOOP, WIN)
    assert int(res.summary.status) == Status.NONFINITE
    assert np.isfinite(float(res.summary.deviation_rad))


def test_float32_close_to_float64():
    sc = baseline(388.0, disturbance=_paper_dist(4.0))
    r64 = simulate(sc, LOOP, WIN)
    r32 = simulate(sc.astype(jnp.float32), LOOP, WIN)
    assert r32.summary.deviation_rad.dtype == jnp.float32
    assert float(r32.summary.deviation_rad) == pytest.approx(float(r64.summary.deviation_rad), abs=1e-4)


def test_derivative_through_the_loop_matches_finite_differences():
    """Forward-mode derivative of the deviation w.r.t. K_p (jax.jvp; grad is its transpose)."""
    sc = baseline(388.0, disturbance=_paper_dist(4.0))

    def dev(kp):  # 2 sub-steps and 50 samples keep the compile short
        s = eqx.tree_at(lambda x: x.controller.kp_V_per_rad, sc, kp)
        return simulate(s, TimeDriven(substeps=2), Window.of(50, 10),
                        saveat=NO_TRACE).summary.deviation_rad

    kp, eps = 0.41266907668305625, 1e-5
    value, g = jax.jvp(dev, (kp,), (1.0,))
    fd = (float(dev(kp + eps)) - float(dev(kp - eps))) / (2 * eps)
    assert np.isfinite(float(value)) and float(g) == pytest.approx(fd, rel=1e-4)


def test_trace_and_summary_frames():
    res = simulate(baseline(388.0, disturbance=_paper_dist()), LOOP, WIN)
    tr = res.trace_frame()
    assert len(tr) == N_SAMPLES and {"sample", "t_s", "position_error_rad", "u_V",
                                     "pulse_count"} <= set(tr.columns)
    assert res.to_pandas("trace").equals(tr)
    e = tr["position_error_rad"].to_numpy()[SETTLE:]
    assert float(res.summary.deviation_rad) == pytest.approx(np.max(np.abs(e - e.mean())), rel=1e-12)
    assert res.summary_frame().loc[0, "status_message"] == "ok"
    assert res.to_pandas().equals(res.summary_frame())


# 0.1 checked these keywords in simulate_timedriven; 0.2 checks them where the value
# lives: the Window, the TimeDriven loop, the Encoder (all constructors).
@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: Window.of(0), r"^window: settle_updates must be in \[0, n_updates = 0\)"),
        (lambda: Window(print_updates=0), r"^window.print_updates must be an integer >= 1"),
        (lambda: Window.of(10, 10), r"^window: settle_updates must be in \[0, n_updates = 10\)"),
        (lambda: TimeDriven(substeps=0), r"^baseline.substeps must be an integer >= 1"),
        (lambda: baseline(388.0, timer_resolution_s=-1e-6),
         r"^encoder.timer_resolution_s must be >= 0"),
    ],
    ids=["n_samples", "print_samples", "settle_samples", "substeps", "timer_resolution_s"],
)
def test_bad_arguments_raise_one_line_errors(build, match):
    with pytest.raises(ValueError, match=match) as exc:
        build()
    assert "\n" not in str(exc.value)


def test_controller_the_loop_cannot_run_is_refused():
    """0.1 refused an event-driven scenario (an H_c2 controller) in simulate_timedriven. In
    0.2 every controller runs through both loops (the controller contract), so what is
    left to refuse is a controller that is not one, and an ObserverPD designed for
    another sample period than the loop's."""
    with pytest.raises(ValueError, match="must be an edcjax Controller") as exc:
        Scenario.build(speed_rad_s=388.0, controller="ObserverPD")
    assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match=r"^controller.sample_period_s = 0.004 s differs .*ObserverPD") as exc:
        simulate(baseline(388.0), TimeDriven(sample_period_s=2e-3), Window.of(10))
    assert "\n" not in str(exc.value)
    # ... and one designed at the loop's period runs
    c = ObserverPD.design(sample_period_s=2e-3)
    res = simulate(baseline(388.0, controller=c), TimeDriven(sample_period_s=2e-3), Window.of(10),
                   saveat=NO_TRACE)
    assert int(res.summary.status) == Status.OK
