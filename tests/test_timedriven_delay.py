"""The time-driven baseline with lecture-6 effects: computational delay and realisations
(against the independent scipy reference), armature inductance, voltage saturation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import Actuator, ObserverPD, SaveAt, Scenario, TimeDriven, Window, simulate
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.reference_timedriven import simulate_timedriven_reference

jax.config.update("jax_enable_x64", True)

T_S = 0.004
N, SETTLE = 250, 50
DIST = {
    "load_Nm": 1e-3,
    "sine": [{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 8e-3, "phase_rad": 0.3}],
    "sheets": [{"pages_per_min": 80, "torque_Nm": 2e-3, "nip_length_rad": 150,
                "entry_width_rad": 6.3, "exit_width_rad": 6.3, "first_sheet_rad": 20}],
}


def _spec(baseline=None, motor=None, ppr=12):
    spec = {"reference": {"speed_rad_s": 388.0}, "disturbance": DIST,
            "simulation": {"n_samples": N, "settle_samples": SETTLE},
            "baseline": {"ppr": ppr, "substeps": 8, **(baseline or {})}}
    if motor:
        spec["motor"] = motor
    return spec


def _from_spec(spec):
    """(scenario, loop, window) of the spec's baseline."""
    return (scenario_from_spec(spec, "baseline"), loop_from_spec(spec, "baseline"),
            window_from_spec(spec, "baseline"))


def _both(spec):
    ref = simulate_timedriven_reference(spec)
    assert ref.status == 0, ref.status_message
    res = simulate(*_from_spec(spec))
    assert int(res.summary.status) == 0
    return res, ref


def _with_delay(sc, delay_s):
    """``sc`` with the computational delay τ (MIGRATION: sc.replace(actuator=Actuator(...)))."""
    return sc.replace(actuator=Actuator(voltage_limit_V=sc.actuator.voltage_limit_V,
                                        delay_s=jnp.asarray(delay_s), drive=sc.actuator.drive))


@pytest.mark.parametrize("ppr", [12, 1])
def test_delay_matches_scipy_reference(ppr):
    res, ref = _both(_spec({"delay_s": 0.3 * T_S}, ppr=ppr))
    err = np.max(np.abs(np.asarray(res.trace.position_error_rad) - ref.position_error_rad))
    assert err < 1e-6, err
    np.testing.assert_allclose(np.asarray(res.trace.u_V), ref.u_V, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(res.trace.pulse_count), ref.pulse_count)
    # ... and the delay does change the loop (it is not a no-op).
    res0, _ = _both(_spec(ppr=ppr)) if ppr == 12 else (None, None)
    if res0 is not None:
        d = np.max(np.abs(np.asarray(res0.trace.position_error_rad)
                          - np.asarray(res.trace.position_error_rad)))
        assert d > 1e-4


def test_delay_is_validated():
    """A negative or NaN delay is refused by the Actuator; one of T_s or more by simulate()
    with the TimeDriven loop (0.1: both by simulate_timedriven(delay_s=...))."""
    for bad in (-1e-4, math.nan):
        with pytest.raises(ValueError, match=r"^actuator.delay_s must be >= 0 and finite") as exc:
            Actuator(delay_s=jnp.asarray(bad))
        assert "\n" not in str(exc.value)
    for ppr in (12, 1):
        sc = Scenario.build(speed_rad_s=388.0, controller=ObserverPD(), ppr=ppr)
        for bad in (T_S, 1.5 * T_S):
            with pytest.raises(ValueError, match=r"^actuator.delay_s must be in \[0, T_s") as exc:
                simulate(_with_delay(sc, bad), TimeDriven(), Window.of(5))
            assert "\n" not in str(exc.value)
    # at 1 PPR (pulse period 16 ms > T_s) the flat keyword reaches the same check
    sc = Scenario.build(speed_rad_s=388.0, controller=ObserverPD(), ppr=1, delay_s=T_S)
    with pytest.raises(ValueError, match=r"^actuator.delay_s must be in \[0, T_s"):
        simulate(sc, TimeDriven(), Window.of(5))


def test_delay_degrades_deviation_monotonically_at_large_delay():
    sc, loop, window = _from_spec(_spec())
    assert sc.actuator.delay_s is None
    devs = [float(simulate(sc if f == 0.0 else _with_delay(sc, f * T_S), loop, window,
                           saveat=SaveAt(trace=False)).summary.deviation_rad)
            for f in (0.0, 0.5, 0.9)]
    assert devs[2] > devs[0]



# A delay longer than a 12 PPR pulse period (1.35 ms) but shorter than T_s is modelled by the
# time-driven loop; only the event-driven loop refuses it (edcjax.simulation.check_scenario).
def test_large_delay_builds_for_the_time_driven_loop():
    sc, loop, window = _from_spec(_spec({"delay_s": 0.9 * T_S}))
    res = simulate(sc, loop, window, saveat=SaveAt(trace=False))
    via_replace = simulate(_with_delay(_from_spec(_spec())[0], 0.9 * T_S), loop, window,
                           saveat=SaveAt(trace=False))
    assert float(res.summary.deviation_rad) == float(via_replace.summary.deviation_rad)


@pytest.mark.parametrize("extra", [{}, {"delay_s": 0.3 * T_S}, {"voltage_limit_V": 11.4}])
def test_realisations_give_the_same_closed_loop(extra):
    a = simulate(*_from_spec(_spec({**extra, "realisation": "direct"})))
    b = simulate(*_from_spec(_spec({**extra, "realisation": "state_space"})))
    for name in ("position_error_rad", "u_V", "estimated_position_error_rad", "estimated_omega_rad_s"):
        np.testing.assert_allclose(np.asarray(getattr(a.trace, name)), np.asarray(getattr(b.trace, name)),
                                   rtol=1e-9, atol=1e-10, err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.trace.pulse_count), np.asarray(b.trace.pulse_count))
    with pytest.raises(ValueError, match="realisation must be one of"):
        scenario_from_spec(_spec({**extra, "realisation": "ladder"}), "baseline")


def test_inductance_matches_scipy_reference():
    res, ref = _both(_spec({"substeps": 32}, motor={"inductance_H": 1e-3}))
    err = np.max(np.abs(np.asarray(res.trace.position_error_rad) - ref.position_error_rad))
    assert err < 1e-7, err


def test_inductance_to_zero_tends_to_second_order_model():
    """|dev(L) − dev(2nd order)| shrinks ~linearly with L (first-order perturbation in L/R)."""
    no_trace = SaveAt(trace=False)
    sc, loop, window = _from_spec(_spec({"substeps": 64}))
    assert sc.plant.inductance_H is None
    dev0 = float(simulate(sc, loop, window, saveat=no_trace).summary.deviation_rad)
    diffs = []
    for L in (1e-3, 0.5e-3, 0.25e-3):
        scL = scenario_from_spec(_spec({"substeps": 64}, motor={"inductance_H": L}), "baseline")
        dev = float(simulate(scL, loop, window, saveat=no_trace).summary.deviation_rad)
        diffs.append(abs(dev - dev0))
    assert diffs[0] > diffs[1] > diffs[2] > 0
    for big, small in zip(diffs, diffs[1:]):
        assert 1.6 < big / small < 2.5, diffs
    with pytest.raises(ValueError, match=r"^motor.inductance_H must be > 0"):
        scenario_from_spec(_spec({"substeps": 64}, motor={"inductance_H": -1e-3}), "baseline")


def test_saturation_engaged_and_reported():
    spec = _spec({"voltage_limit_V": 11.4})
    res, ref = _both(spec)
    frac = float(res.summary.saturated_fraction)
    assert 0.05 < frac < 0.95
    assert frac == pytest.approx(ref.extras["saturated_fraction"], abs=1e-12)
    assert float(res.summary.u_max_V) <= 11.4 + 1e-12
    assert np.max(np.asarray(res.trace.u_command_V)) > 11.4  # the command did exceed it
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad,
                               rtol=0, atol=1e-7)
    free, _ = _both(_spec())
    assert float(free.summary.saturated_fraction) == 0.0
    assert float(res.summary.deviation_rad) > float(free.summary.deviation_rad)
    assert res.summary_frame()["saturated_fraction"].iloc[0] == pytest.approx(frac)
