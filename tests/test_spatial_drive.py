"""Armature inductance and voltage saturation in the spatial loop (issue 6), against scipy."""

import copy
import math

import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import Actuator, EventDriven, Plant, Window
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.config import validate_scenario_spec, validate_simulation
from edcjax.reference import simulate_reference


def _spec(n=200):
    config = {
        "reference": {"speed_rad_s": 388.0},
        "disturbance": {
            "load_Nm": 1e-3,
            "sine": [{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 2e-2, "phase_rad": 0.3}],
            "sheets": [{"pages_per_min": 80.0, "torque_Nm": 2e-3, "nip_length_rad": 150.0,
                        "entry_width_rad": 2 * math.pi, "exit_width_rad": 2 * math.pi,
                        "first_sheet_rad": 20.0}],
        },
        "simulation": {"n_pulses": n, "settle_pulses": 50, "substeps": 16},
    }
    spec = validate_scenario_spec(config)
    spec["simulation"] = validate_simulation(config, spec)
    return spec


def _run(spec, inductance_H=None, voltage_limit_V=None, anti_windup=None, realisation=None):
    """Simulate ``spec`` with the inductance (plant), the voltage limit (actuator), and the
    anti-windup and realisation (controller) set in its tables, as the reference reads them."""
    spec = copy.deepcopy(spec)
    if inductance_H is not None:
        spec["motor"]["inductance_H"] = inductance_H
    for key, value in (("voltage_limit_V", voltage_limit_V), ("anti_windup", anti_windup),
                       ("realisation", realisation)):
        if value is not None:
            spec["controller"][key] = value
    sc = scenario_from_spec(spec)
    assert sc.plant.inductance_H is None if inductance_H is None else \
        float(sc.plant.inductance_H) == inductance_H
    assert sc.actuator.voltage_limit_V is None if voltage_limit_V is None else \
        float(sc.actuator.voltage_limit_V) == voltage_limit_V
    assert sc.controller.anti_windup == (True if anti_windup is None else anti_windup)
    assert sc.controller.realisation == (realisation or "direct")
    return edcjax.simulate(sc, loop_from_spec(spec), window_from_spec(spec))


def test_inductance_matches_scipy_third_order_reference():
    spec = _spec()
    ref_spec = copy.deepcopy(spec)
    ref_spec["motor"]["inductance_H"] = 1e-3
    ref = simulate_reference(ref_spec)
    res = _run(spec, inductance_H=1e-3)
    assert ref.status == 0 and int(res.summary.status) == 0
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad, atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.trace.t_s), ref.t_s, atol=1e-9)


def test_inductance_to_zero_tends_to_the_second_order_model():
    spec = _spec(n=150)
    second = float(_run(spec).summary.deviation_rad)
    gaps = []
    for L, sub in ((2e-3, 16), (1e-3, 16), (5e-4, 32)):
        s = copy.deepcopy(spec)
        s["simulation"]["substeps"] = sub
        gaps.append(abs(float(_run(s, inductance_H=L).summary.deviation_rad) - second))
    assert gaps[0] > gaps[1] > gaps[2]
    # first order in L: halving L roughly halves the gap
    assert 1.6 < gaps[0] / gaps[1] < 2.5 and 1.6 < gaps[1] / gaps[2] < 2.5, gaps


def test_saturation_is_engaged_reported_and_matches_scipy():
    spec = _spec()
    res0 = _run(spec)
    lo, hi = float(res0.summary.u_min_V), float(res0.summary.u_max_V)
    limit = lo + 0.8 * (hi - lo)  # clips the peaks of the sheet passing
    res = _run(spec, voltage_limit_V=limit)
    frac = float(res.summary.saturated_fraction)
    assert 0.05 < frac < 0.95
    assert float(res.summary.u_max_V) <= limit + 1e-12
    # saturated_fraction is over the printing window (0.2; 0.1 counted every pulse): the
    # window's pulses (after settle_pulses = 50) whose applied voltage sits at the limit.
    u = np.asarray(res.trace.u_V)[spec["simulation"]["settle_pulses"]:]
    assert frac == pytest.approx(np.mean(np.abs(u) >= limit * (1 - 1e-12)), abs=1e-12)
    ref_spec = copy.deepcopy(spec)
    ref_spec["controller"]["voltage_limit_V"] = limit
    ref = simulate_reference(ref_spec)
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad, atol=1e-6)
    assert float(res0.summary.saturated_fraction) == 0.0


def test_bad_drive_arguments():
    # The value checks moved to the constructors; the loop-specific one is simulate's.
    with pytest.raises(ValueError, match="motor.inductance_H must be > 0"):
        Plant(inductance_H=jnp.asarray(-1e-3))
    with pytest.raises(ValueError, match="motor.inductance_H must be > 0"):
        edcjax.Scenario.build(speed_rad_s=388.0, inductance_H=-1e-3)
    stiff = edcjax.Scenario.build(speed_rad_s=388.0, inductance_H=1e-5)
    with pytest.raises(ValueError, match="substeps = 4 is too few for the electrical time constant"):
        edcjax.simulate(stiff, EventDriven(substeps=4), Window.of(10))
    with pytest.raises(ValueError, match="actuator.voltage_limit_V must be > 0"):
        Actuator(voltage_limit_V=jnp.asarray(0.0))
    with pytest.raises(ValueError, match="actuator.voltage_limit_V must be > 0"):
        edcjax.Scenario.build(speed_rad_s=388.0, voltage_limit_V=0.0)


@pytest.mark.parametrize("realisation", ["direct", "state_space"])
def test_anti_windup_for_a_controller_with_an_integrator_matches_scipy(realisation):
    # PD + a small integral action, H = [(kp+kd+ki) − (kp+2kd) ẑ⁻¹ + kd ẑ⁻²] / (1 − ẑ⁻¹):
    # the pole at ẑ = 1 winds up while the supply clips the sheet's torque peak.
    kp, kd, ki = 1.0, 12.0, 0.05
    spec = _spec(n=260)
    ctrl = {"type": "tf", "num": [kp + kd + ki, -(kp + 2 * kd), kd], "den": [1.0, -1.0, 0.0]}
    config = {k: v for k, v in spec.items() if k in ("reference", "disturbance")}
    config.update({"controller": ctrl,
                   "simulation": {"n_pulses": 260, "settle_pulses": 50, "substeps": 16}})
    spec = validate_scenario_spec(config)
    spec["simulation"] = validate_simulation(config, spec)
    free = _run(spec, realisation=realisation)
    assert int(free.summary.status) == 0
    lo, hi = float(free.summary.u_min_V), float(free.summary.u_max_V)
    limit = lo + 0.7 * (hi - lo)
    devs = {}
    for aw in (True, False):
        res = _run(spec, voltage_limit_V=limit, anti_windup=aw, realisation=realisation)
        ref_spec = copy.deepcopy(spec)
        ref_spec["controller"].update({"voltage_limit_V": limit, "anti_windup": aw})
        ref = simulate_reference(ref_spec)
        assert 0.02 < float(res.summary.saturated_fraction) < 0.9
        np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad,
                                   atol=1e-6)
        devs[aw] = float(res.summary.deviation_rad)
    # Without anti-windup the integrator overshoots after the clipped interval.
    assert devs[True] < devs[False], devs
