"""The 0.2 shape (issue 18): one Scenario pytree, one ``simulate``, both loops, one contract.

- A batch in which the delay, the voltage limit, the timer resolution, the inductance and
  K_d all differ per scenario is one call, and agrees with a loop over single scenarios to
  1e-13 relative (vmap must not couple scenarios or change the arithmetic).
- The same scenarios run through both loops.
- ``jax.grad`` with respect to the delay and the voltage limit matches central finite
  differences (they are leaves now, not static arguments).
- Every controller implements the contract and runs through both loops; its two
  realisations agree; an observer designed at the pulse period gives the same steady state
  event-driven as time-driven sampled at that period.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import (
    Actuator,
    DiscreteTF,
    Disturbance,
    EventDriven,
    GainTablePD,
    ObserverPD,
    PWMDrive,
    SaveAt,
    Scenario,
    TimeDriven,
    Window,
    hc1,
    hc2,
    simulate,
    stack,
)
from edcjax.controllers import Measurement, OperatingPoint

SPEED = 388.0
DIST = Disturbance.build(
    load_Nm=1e-3,
    sines=[{"amplitude_Nm": 4e-3, "freq_rad_per_rad": 0.05, "phase_rad": 0.4}],
    sheets=[{"pages_per_min": 40, "torque_Nm": 6e-3, "nip_length_rad": 20.0,
             "entry_width_rad": 4.0, "exit_width_rad": 4.0, "first_sheet_rad": 10.0}],
    speed_rad_s=SPEED)

# One row per scenario: delay [s], voltage limit [V], timer resolution [s], L [H], K_d.
# Zero delay and zero resolution are in the batch too (leaves, not structure).
ROWS = [
    (0.0, 30.0, 0.0, 2e-3, 12.0),
    (1e-3, 11.38, 1e-5, 3e-3, 10.0),
    (2.5e-3, 11.42, 2e-6, 1.5e-3, 14.0),
    (3.5e-3, 11.36, 5e-5, 4e-3, 8.0),
]


def _scenario(delay, limit, res, L, kd, ppr=1):
    return Scenario.build(speed_rad_s=SPEED, controller=hc2(kd=kd), disturbance=DIST, ppr=ppr,
                          inductance_H=L, voltage_limit_V=limit, timer_resolution_s=res,
                          delay_s=delay)


def _explicit(delay, limit, res, L, kd, ppr=1):
    """The same scenario with every effect present as a leaf (Scenario.build maps a zero
    delay or resolution to None), so that all rows share one structure."""
    sc = _scenario(0.0, limit, 0.0, L, kd, ppr)
    sc = eqx.tree_at(lambda s: s.actuator.delay_s, sc, jnp.asarray(delay), is_leaf=lambda x: x is None)
    return eqx.tree_at(lambda s: s.encoder.timer_resolution_s, sc, jnp.asarray(res),
                       is_leaf=lambda x: x is None)


LOOPS = {
    "event_driven": (EventDriven(substeps=16), Window.of(260, 60)),
    "time_driven": (TimeDriven(sample_period_s=4e-3, substeps=8), Window.of(1200, 300)),
}


@pytest.mark.parametrize("loop_name", list(LOOPS))
def test_a_mixed_batch_is_one_call_and_matches_single_scenarios(loop_name):
    loop, window = LOOPS[loop_name]
    singles = [_explicit(*row) for row in ROWS]
    batch = simulate(stack(singles), loop, window)
    assert batch.loop == loop_name and batch.summary.status.shape == (len(ROWS),)
    assert np.all(np.asarray(batch.summary.status) == 0)
    # The limits bind in some rows and not in others, so the batch really mixes regimes.
    sat = np.asarray(batch.summary.saturated_fraction)
    assert sat[0] == 0.0 and np.any(sat > 0.0)
    for i, sc in enumerate(singles):
        one = simulate(sc, loop, window)
        # 1e-13 relative to the signal's scale: vmapped and single code differ in vector
        # width (XLA may contract or reorder differently), so an element near a zero crossing
        # can differ by a few ulps of the trace's amplitude, not of its own value.
        e_one = np.asarray(one.trace.position_error_rad)
        e_batch = np.asarray(batch.trace.position_error_rad[i])
        scale = np.max(np.abs(e_one))
        # The time-driven loop's position error is the integral of its speed error, so that
        # ulp-level difference accumulates: measured ≈ 1e-15 rad per sample (4e-13 rad after
        # 1,200 samples). 1e-13 relative holds over the first 300 samples; 2e-12 over all.
        head = 300 if loop_name == "time_driven" else e_one.size
        np.testing.assert_allclose(e_batch[:head], e_one[:head], rtol=1e-13, atol=1e-13 * scale)
        np.testing.assert_allclose(e_batch, e_one, rtol=2e-12, atol=2e-12 * scale)
        np.testing.assert_allclose(np.asarray(batch.trace.u_V[i]), np.asarray(one.trace.u_V),
                                   rtol=1e-13 if loop_name == "event_driven" else 2e-12)
        rtol = 1e-13 if loop_name == "event_driven" else 2e-12
        for name in ("deviation_rad", "mean_position_error_rad", "u_max_V", "saturated_fraction"):
            np.testing.assert_allclose(float(getattr(batch.summary, name)[i]),
                                       float(getattr(one.summary, name)), rtol=rtol, atol=1e-16)
    # A zero delay and a zero resolution as leaves are the effect-free scenario.
    plain = simulate(_scenario(*ROWS[0]), loop, window)
    np.testing.assert_allclose(np.asarray(batch.trace.position_error_rad[0]),
                               np.asarray(plain.trace.position_error_rad), rtol=1e-9, atol=1e-13)


def test_the_effects_change_the_result():
    """Each leaf of the batch acts: moving one changes the deviation."""
    loop, window = LOOPS["event_driven"]
    base = simulate(_explicit(*ROWS[1]), loop, window).summary.deviation_rad
    for k, bump in enumerate((5e-4, -0.03, 4e-5, 1e-3, 2.0)):
        row = list(ROWS[1])
        row[k] += bump
        dev = simulate(_explicit(*row), loop, window).summary.deviation_rad
        assert abs(float(dev) - float(base)) > 1e-9 * float(base), k


def _deviation_of(delay, limit):
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, controller=hc2())
    sc = sc.replace(actuator=Actuator(voltage_limit_V=limit, delay_s=delay))
    return simulate(sc, EventDriven(substeps=8), Window.of(260, 60),
                    saveat=SaveAt(trace=False)).summary.deviation_rad


def test_grad_with_respect_to_delay_and_voltage_limit_matches_finite_differences():
    delay, limit = jnp.asarray(2e-3), jnp.asarray(11.40)
    assert float(simulate(Scenario.build(speed_rad_s=SPEED, disturbance=DIST, delay_s=2e-3,
                                         voltage_limit_V=11.40),
                          EventDriven(substeps=8), Window.of(260, 60)).summary.saturated_fraction) > 0
    g_delay, g_limit = jax.grad(_deviation_of, argnums=(0, 1))(delay, limit)
    for g, x, h in ((g_delay, delay, 1e-7), (g_limit, limit, 1e-5)):
        args_p = (delay + h, limit) if x is delay else (delay, limit + h)
        args_m = (delay - h, limit) if x is delay else (delay, limit - h)
        fd = (float(_deviation_of(*args_p)) - float(_deviation_of(*args_m))) / (2 * h)
        assert abs(float(g)) > 1e-6, "the effect must matter at this operating point"
        # Central differences of a smooth piece: truncation O(h²), rounding ~1e-16/h.
        assert float(g) == pytest.approx(fd, rel=1e-4), (float(g), fd)


# ------------------------------------------------------------------ the controller contract
def _controllers():
    tf = DiscreteTF.from_polynomials([13.05, -25.0, 12.0], [1.0, -1.0, 0.0])  # PD + small I
    return {
        "Hc1": lambda r: hc1(realisation=r),
        "Hc2": lambda r: hc2(realisation=r),
        "tf": lambda r: tf.replace(realisation=r),
        "table": lambda r: GainTablePD.from_pd(hc2(), (200.0, 500.0)).replace(realisation=r),
        "ObserverPD": lambda r: ObserverPD(realisation=r),
    }


@pytest.mark.parametrize("name", list(_controllers()))
def test_every_controller_runs_through_both_loops_in_both_realisations(name):
    make = _controllers()[name]
    for loop, window in LOOPS.values():
        # H_c1 is unstable at 200 rad/s (the paper's root locus); run every controller at a
        # speed where it is stable in both loops.
        speed = 388.0
        period = 2 * np.pi / (12 * speed)
        runs = {}
        for r in ("direct", "state_space"):
            c = make(r)
            if isinstance(c, ObserverPD) and isinstance(loop, EventDriven):
                # The observer predicts over its design period: the nominal pulse period.
                c = ObserverPD.design(sample_period_s=period).replace(realisation=r)
            ppr = 12 if isinstance(c, ObserverPD) else 1
            sc = Scenario.build(speed_rad_s=speed, controller=c, ppr=ppr,
                                disturbance=Disturbance.build(load_Nm=1e-3))
            res = simulate(sc, loop, window)
            assert int(res.summary.status) == 0, (name, loop, r)
            assert np.all(np.isfinite(np.asarray(res.trace.position_error_rad)))
            runs[r] = res
        # The two realisations of one controller are one closed loop, up to rounding.
        np.testing.assert_allclose(np.asarray(runs["direct"].trace.position_error_rad),
                                   np.asarray(runs["state_space"].trace.position_error_rad),
                                   rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", list(_controllers()))
def test_the_law_is_pure_init_and_step(name):
    c = _controllers()[name]("direct")
    op = OperatingPoint(speed_rad_s=jnp.asarray(388.0), feedforward_V=jnp.asarray(11.3))
    law = c.law(op)
    state = law.init()
    meas = Measurement(time_error_s=jnp.asarray(-2e-5), reference_minus_pulse_rad=jnp.asarray(388.0 * 2e-5),
                       pulse_age_s=jnp.asarray(0.0))
    cmd, state1, aux = jax.jit(lambda s, m: law.step(s, m, None))(state, meas)
    # A late pulse (e_t < 0, the reference is ahead) raises the voltage above u_ff.
    assert float(cmd.u_command_V) > 11.3 and float(cmd.u_applied_V) == float(cmd.u_command_V)
    assert jax.tree.structure(state1) == jax.tree.structure(state)
    lim = lambda u: jnp.clip(u, -11.30001, 11.30001)  # noqa: E731
    cmd_l, _, _ = law.step(state, meas, lim)
    assert float(cmd_l.u_applied_V) == pytest.approx(11.30001)
    assert float(cmd_l.du_applied_V) == pytest.approx(11.30001 - 11.3, rel=1e-9)


def test_an_observer_at_the_pulse_period_has_one_steady_state_in_both_loops():
    """ObserverPD designed at T = 2π/(PPR ω_r): event-driven (updated at each pulse, age 0)
    and time-driven at that T see the same pulses at constant speed, so under a constant
    load both settle to the same position error, up to the time-driven extrapolation
    θ_m = nΔθ + ω̂⁻·age: the observer has no load model, its speed estimate is biased by
    ≈ 0.11 rad/s (edcjax.observer), and age < T, so the two differ by less than 0.2 rad/s · T."""
    speed, ppr = 388.0, 12
    T = 2 * np.pi / (ppr * speed)
    c = ObserverPD.design(sample_period_s=T)
    sc = Scenario.build(speed_rad_s=speed, controller=c, ppr=ppr, disturbance=Disturbance.build(load_Nm=1e-3))
    edc = simulate(sc, EventDriven(substeps=4), Window.of(3000, 2500)).summary
    td = simulate(sc, TimeDriven(sample_period_s=T, substeps=4), Window.of(3000, 2500)).summary
    assert float(edc.deviation_rad) < 1e-6 and float(td.deviation_rad) < 1e-6
    gap = abs(float(edc.mean_position_error_rad) - float(td.mean_position_error_rad))
    assert gap < 0.2 * T, (gap, 0.2 * T)
    assert float(edc.mean_position_error_rad) == pytest.approx(0.0997, rel=1e-2)  # edcjax.observer


# ------------------------------------------------------------------ results and errors
def test_one_result_type_with_frames_for_both_loops():
    sc = Scenario.build(speed_rad_s=SPEED, controller=ObserverPD(), ppr=12, disturbance=DIST)
    td = simulate(sc, TimeDriven(), Window.from_seconds(print_s=0.4, settle_s=0.2))
    edc = simulate(Scenario.build(speed_rad_s=SPEED, disturbance=DIST), EventDriven(),
                   Window.from_seconds(print_s=0.4, settle_s=0.2))
    assert type(td) is type(edc)
    assert int(td.summary.n_window_updates) == 100  # 0.4 s at 250 Hz
    assert int(edc.summary.n_window_updates) == int(np.ceil(0.4 * SPEED / (2 * np.pi) - 1e-9))
    s_td, s_edc = td.to_pandas(), edc.to_pandas()
    assert {"deviation_rad", "status_message", "pulse_rate_Hz", "max_observer_error_rad"} <= set(s_td.columns)
    assert "pulse_rate_Hz" not in s_edc.columns and s_edc.index.name == "scenario"
    assert td.to_pandas("trace").columns[0] == "sample" and edc.to_pandas("trace").columns[0] == "pulse"
    with pytest.raises(ValueError, match="which must be 'summary' or 'trace'"):
        edc.to_pandas("both")


def test_clear_errors():
    sc = Scenario.build(speed_rad_s=SPEED)
    with pytest.raises(ValueError, match="a window is required"):
        simulate(sc, EventDriven())
    with pytest.raises(ValueError, match=r"^actuator.voltage_limit_V must be > 0"):
        Actuator(voltage_limit_V=jnp.asarray(0.0))
    with pytest.raises(ValueError, match=r"^actuator.delay_s = .* is not shorter than the pulse period"):
        simulate(Scenario.build(speed_rad_s=SPEED, delay_s=0.02), EventDriven(), Window.of(10))
    # The time-driven loop models any delay below T_s, longer than a 12 PPR pulse period.
    assert int(simulate(Scenario.build(speed_rad_s=SPEED, controller=ObserverPD(), ppr=12, delay_s=2e-3),
                        TimeDriven(), Window.of(10)).summary.status) == 0
    with pytest.raises(ValueError, match="modelled by the TimeDriven loop only"):
        simulate(Scenario.build(speed_rad_s=SPEED, drive=PWMDrive()), EventDriven(), Window.of(10))
    with pytest.raises(ValueError, match="design the ObserverPD at the loop's period"):
        simulate(Scenario.build(speed_rad_s=SPEED, controller=ObserverPD(), ppr=12),
                 TimeDriven(sample_period_s=2e-3), Window.of(10))
    with pytest.raises(ValueError, match=r"^scenario.plant.inductance_H has shape \(\), but the batch has 2"):
        two = stack([Scenario.build(speed_rad_s=SPEED, inductance_H=2e-3)] * 2)
        simulate(eqx.tree_at(lambda s: s.plant.inductance_H, two, jnp.asarray(2e-3)),
                 EventDriven(substeps=16), Window.of(10))
    with pytest.raises(ValueError, match=r"^simulation.substeps must be an integer >= 1"):
        EventDriven(substeps=0)
    with pytest.raises(ValueError, match=r"^window: settle_updates must be in \[0, n_updates"):
        Window.of(10, 10)


def test_traced_values_out_of_range_are_an_invalid_status_not_a_result():
    """Under jit the host checks cannot see a value: a negative or too long delay, a zero
    limit … is ``Status.INVALID`` from update 0, and its neighbours in the batch run on."""
    from edcjax import Status

    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, voltage_limit_V=12.0)

    @jax.jit
    def run(delay, limit):
        act = sc.actuator.replace(delay_s=delay, voltage_limit_V=limit)
        return simulate(sc.replace(actuator=act), EventDriven(), Window.of(60, 10),
                        saveat=SaveAt(trace=False)).summary

    for delay, limit, expected in ((1e-3, 12.0, Status.OK), (-1e-3, 12.0, Status.INVALID),
                                   (0.02, 12.0, Status.INVALID), (1e-3, 0.0, Status.INVALID)):
        s = run(jnp.asarray(delay), jnp.asarray(limit))
        assert int(s.status) == expected, (delay, limit)
        if expected == Status.INVALID:
            assert int(s.failed_at_update) == 0 and int(s.n_window_updates) == 0
    batch = jax.vmap(run)(jnp.asarray([1e-3, -1e-3, 2e-3]), jnp.asarray([12.0, 12.0, 12.0]))
    assert list(np.asarray(batch.status)) == [0, Status.INVALID, 0]
    alone = run(jnp.asarray(2e-3), jnp.asarray(12.0))
    assert float(batch.deviation_rad[2]) == pytest.approx(float(alone.deviation_rad), rel=1e-13)


def test_replacing_a_part_or_one_leaf():
    sc = Scenario.build(speed_rad_s=SPEED, disturbance=DIST, voltage_limit_V=12.0)
    swapped = sc.replace(controller=hc2(kd=10.0))
    assert float(swapped.controller.feedforward_gain_V_s_per_rad) == pytest.approx(0.028 + 3e-5 / 0.028)
    one = sc.replace(actuator=sc.actuator.replace(delay_s=jnp.asarray(2e-3)))
    assert float(one.actuator.voltage_limit_V) == 12.0 and float(one.actuator.delay_s) == 2e-3
    with pytest.raises(ValueError, match=r"unknown part\(s\) \['delay_s'\]"):
        sc.replace(delay_s=2e-3)
    with pytest.raises(ValueError,
                       match=r"^stack: scenario 1 differs in structure from scenario 0 \(actuator.delay_s\)"):
        stack([sc, one])
    with pytest.raises(ValueError, match=r"^disturbance.sine: unknown key\(s\) \['freq'\]"):
        Disturbance.build(sines=[{"amplitude_Nm": 5e-4, "freq": 8e-3}])
    # A controller put in with eqx.tree_at (no constructor) uses the plant's own K_ff.
    raw = eqx.tree_at(lambda s: s.controller, sc, hc2(kd=10.0))
    a = simulate(raw, EventDriven(), Window.of(60, 10)).summary.deviation_rad
    b = simulate(swapped, EventDriven(), Window.of(60, 10)).summary.deviation_rad
    assert float(a) == float(b)
