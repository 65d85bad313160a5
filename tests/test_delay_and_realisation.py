"""Computational delay and controller realisations inside the spatial loop (lecture 6.2–6.3)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import Actuator, EventDriven, Window
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.config import validate_scenario_spec, validate_simulation
from edcjax.reference import simulate_reference


def _spec(delay_fraction, ppr=1, speed=388.0, kind="Hc2"):
    period = 2 * math.pi / (ppr * speed)
    config = {
        "encoder": {"ppr": ppr},
        "reference": {"speed_rad_s": speed},
        "controller": {"type": kind, "delay_s": delay_fraction * period},
        "disturbance": {
            "load_Nm": 1e-3,
            "sine": [{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 2e-2, "phase_rad": 0.3}],
            "sheets": [{"pages_per_min": 80.0, "torque_Nm": 2e-3, "nip_length_rad": 150.0,
                        "entry_width_rad": 2 * math.pi, "exit_width_rad": 2 * math.pi,
                        "first_sheet_rad": 20.0}],
        },
        "simulation": {"n_pulses": 300 * ppr, "settle_pulses": 50 * ppr, "substeps": max(2, 16 // ppr)},
    }
    spec = validate_scenario_spec(config)
    spec["simulation"] = validate_simulation(config, spec)
    return spec


@pytest.mark.parametrize("ppr,fraction", [(1, 0.3), (4, 0.3), (1, 0.7)])
def test_delay_matches_scipy_reference(ppr, fraction):
    spec = _spec(fraction, ppr=ppr)
    ref = simulate_reference(spec)
    sc = scenario_from_spec(spec)  # the delay is the actuator's now, read from the spec
    assert float(sc.actuator.delay_s) == spec["controller"]["delay_s"]
    res = edcjax.simulate(sc, loop_from_spec(spec), window_from_spec(spec))
    assert ref.status == 0 and int(res.summary.status) == 0
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), ref.position_error_rad,
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.trace.t_s), ref.t_s, rtol=0, atol=1e-9)
    assert abs(float(res.summary.deviation_rad) - ref.deviation_rad) < 1e-6


def test_delay_changes_the_response_and_zero_delay_is_the_plain_loop():
    spec = _spec(0.0)
    sc = scenario_from_spec(spec)
    assert sc.actuator.delay_s is None  # delay_s = 0: no delay, the plain loop

    def delayed(d):
        return sc.replace(actuator=Actuator(delay_s=jnp.asarray(d)))

    loop, window = EventDriven(substeps=16), Window.of(300, 50)
    base = edcjax.simulate(sc, loop, window)
    tiny = edcjax.simulate(delayed(1e-12), loop, window)
    late = edcjax.simulate(delayed(0.5 * 2 * math.pi / 388), loop, window)
    # the delayed code path with a negligible delay reproduces the undelayed loop
    np.testing.assert_allclose(np.asarray(tiny.trace.position_error_rad),
                               np.asarray(base.trace.position_error_rad), atol=1e-8)
    assert float(late.summary.deviation_rad) > float(base.summary.deviation_rad)


def test_delay_validation():
    # The sign check moved from simulate(delay_s=...) to the Actuator constructor; the check
    # against the pulse period is the event-driven loop's, in simulate.
    with pytest.raises(ValueError, match="actuator.delay_s must be >= 0"):
        Actuator(delay_s=jnp.asarray(-1e-3))
    with pytest.raises(ValueError, match="actuator.delay_s must be >= 0"):
        edcjax.Scenario.build(speed_rad_s=388.0, delay_s=-1e-3)
    sc = edcjax.Scenario.build(speed_rad_s=388.0)
    # Built with the delay, or given it later with Scenario.replace (which runs no check).
    for late in (edcjax.Scenario.build(speed_rad_s=388.0, delay_s=0.02),
                 sc.replace(actuator=Actuator(delay_s=jnp.asarray(0.02)))):
        with pytest.raises(ValueError, match="actuator.delay_s = 0.02 s is not shorter than the "
                                             "pulse period"):
            edcjax.simulate(late, EventDriven(), Window.of(10))


@pytest.mark.parametrize("num,den", [
    ([0.8515, -0.7009], [1.0, 0.0]),  # H_c2 at 388 rad/s
    ([1.2, -1.5, 0.4], [1.0, -0.6, 0.05]),  # a second-order lead with a pole pair
    ([0.3, 0.2], [1.0, -0.5, 0.1]),  # strictly proper in ẑ (one pulse of delay)
])
def test_direct_and_state_space_realisations_give_the_same_closed_loop(num, den):
    d = edcjax.Disturbance.build(load_Nm=1e-3, sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=0.02)])
    a, b = (edcjax.simulate(
        edcjax.Scenario.build(speed_rad_s=388.0, disturbance=d,
                              controller=edcjax.DiscreteTF.from_polynomials(num, den, realisation=r)),
        EventDriven(), Window.of(200)) for r in ("direct", "state_space"))
    np.testing.assert_allclose(np.asarray(a.trace.u_V), np.asarray(b.trace.u_V), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.trace.position_error_rad), np.asarray(b.trace.position_error_rad),
                               rtol=1e-10, atol=1e-12)
