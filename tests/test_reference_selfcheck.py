"""Self-checks of the scipy reference simulator (edcjax.reference) against analytic results.

These tests exercise the reference alone; they do not touch the JAX simulator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from edcjax.reference import (
    build_disturbance,
    controller_coefficients,
    edge_ramp,
    feedforward_gain,
    simulate_reference,
)

J, K, R, B = 1.83e-4, 0.028, 1.0, 3.0e-5
OMEGA_R = 388.0
KFF = K + B * R / K  # eq. (6)


def _spec(**tables):
    spec = {"reference": {"speed_rad_s": OMEGA_R}}
    spec.update(tables)
    return spec


def _dc_position_error(load, h1, *, sign=-1.0, unit=1e-3, omega_r=OMEGA_R):
    """Steady e_θ under a constant load: sign·v = (R/k)·load, v = H(1)·e_t/unit, e_θ = −ω_r e_t."""
    e_t = unit * (R / K) * load / (sign * h1)
    return -omega_r * e_t


# ----------------------------------------------------------------------------------
def test_feedforward_gain_eq6():
    assert feedforward_gain({}) == pytest.approx(KFF, rel=1e-15)
    assert feedforward_gain({"controller": {"feedforward_gain_V_s_per_rad": 0.03}}) == 0.03


@pytest.mark.parametrize("ppr", [1, 8])
@pytest.mark.parametrize("explicit_kff", [False, True])
def test_no_disturbance_zero_error(ppr, explicit_kff):
    ctrl = {"type": "Hc2"}
    if explicit_kff:
        ctrl["feedforward_gain_V_s_per_rad"] = KFF
    res = simulate_reference(
        _spec(
            encoder={"ppr": ppr}, controller=ctrl, simulation={"n_pulses": 300, "settle_pulses": 50}
        )
    )
    assert res.status == 0, res.status_message
    np.testing.assert_array_equal(res.pulse, np.arange(1, 301))
    dtheta = 2 * math.pi / ppr
    np.testing.assert_allclose(res.theta_rad, res.pulse * dtheta, rtol=1e-15)
    np.testing.assert_allclose(res.t_s, res.theta_rad / OMEGA_R, rtol=1e-12, atol=1e-13)
    assert np.max(np.abs(res.position_error_rad)) <= 1e-9
    np.testing.assert_allclose(res.omega_rad_s, OMEGA_R, rtol=1e-12)
    np.testing.assert_allclose(res.u_V, KFF * OMEGA_R, rtol=1e-9)
    assert res.deviation_rad <= 1e-9
    assert abs(res.mean_position_error_rad) <= 1e-9
    assert res.update_rate_Hz == pytest.approx(OMEGA_R / dtheta, rel=1e-9)
    assert res.n_rhs_evals > 0


@pytest.mark.parametrize(
    "ctrl, h1, load, ppr",
    [
        ({"type": "Hc2"}, (OMEGA_R / 1000) ** 2 * 1.0, 0.002, 1),
        ({"type": "Hc2"}, (OMEGA_R / 1000) ** 2 * 1.0, 0.01, 1),
        ({"type": "Hc2", "kp": 0.5, "kd": 8.0}, (OMEGA_R / 1000) ** 2 * 0.5, 0.005, 1),
        ({"type": "Hc1"}, 1.0, 0.002, 1),
        ({"type": "Hc1"}, 1.0, 0.002, 4),
    ],
)
def test_constant_load_dc_error(ctrl, h1, load, ppr):
    """At equilibrium ω = ω_r, sign·v = (R/k)·load and v = H(1)·e, H(1) = w²·Kp (Hc2) or Kp (Hc1)."""
    res = simulate_reference(
        _spec(
            encoder={"ppr": ppr},
            controller=ctrl,
            disturbance={"load_Nm": load},
            simulation={"n_pulses": 600, "settle_pulses": 500},
        )
    )
    assert res.status == 0, res.status_message
    expected = _dc_position_error(load, h1)
    assert expected > 0  # a braking load makes the motor lag: t_m > t_r, e_θ > 0
    assert res.position_error_rad[-1] == pytest.approx(expected, abs=1e-6)
    assert res.omega_rad_s[-1] == pytest.approx(OMEGA_R, abs=1e-6)
    assert res.u_V[-1] == pytest.approx(KFF * OMEGA_R + (R / K) * load, abs=1e-8)
    assert res.mean_position_error_rad == pytest.approx(expected, abs=1e-6)


def test_wrong_feedforward_acts_as_load():
    """K_ff off by δ adds a torque (k/R)·δ·ω_r, i.e. an equivalent load −(k/R)·δ·ω_r."""
    delta = 2e-4
    res = simulate_reference(
        _spec(
            controller={"type": "Hc2", "feedforward_gain_V_s_per_rad": KFF + delta},
            simulation={"n_pulses": 600, "settle_pulses": 500},
        )
    )
    expected = _dc_position_error(-(K / R) * delta * OMEGA_R, (OMEGA_R / 1000) ** 2)
    assert res.position_error_rad[-1] == pytest.approx(expected, abs=1e-6)


def test_hc2_closed_loop_contraction():
    """Hc2 at 388 rad/s, 1 PPR: the error transient decays by ≈ 0.93 per pulse."""
    res = simulate_reference(_spec(disturbance={"load_Nm": 0.002}))
    x = np.abs(res.position_error_rad - _dc_position_error(0.002, (OMEGA_R / 1000) ** 2))
    rate = (x[199] / x[99]) ** (1 / 100)
    assert 0.90 < rate < 0.95


def test_open_loop_pulse_times_analytic():
    """With H = 0 the motor is linear with constant u = u_ff: θ(t) has a closed form."""
    load, omega0, ppr, n = 0.002, 300.0, 1, 600  # spans ≈ 9.8 s
    res = simulate_reference(
        _spec(
            encoder={"ppr": ppr},
            controller={"type": "Hc1", "kp": 0.0, "kd": 0.0},
            disturbance={"load_Nm": load},
            simulation={"n_pulses": n, "settle_pulses": 0, "initial_speed_rad_s": omega0},
        )
    )
    assert res.status == 0, res.status_message
    a = (K * K / R + B) / J
    omega_ss = OMEGA_R - load / (J * a)

    def theta(t):
        return omega_ss * t - (omega0 - omega_ss) * math.expm1(-a * t) / a

    def omega(t):
        return omega_ss + (omega0 - omega_ss) * math.exp(-a * t)

    dtheta = 2 * math.pi / ppr
    t_exact = np.empty(n)
    lo = 0.0
    for i in range(n):
        target = (i + 1) * dtheta
        hi = lo + 2 * dtheta / omega_ss
        t_exact[i] = brentq(
            lambda t, target=target: theta(t) - target, lo, hi, xtol=1e-16, rtol=1e-15
        )
        lo = t_exact[i]
    assert np.max(np.abs(res.t_s - t_exact)) < 1e-11  # measured ≈ 1e-14 s
    np.testing.assert_allclose(res.omega_rad_s, [omega(t) for t in t_exact], rtol=1e-10)
    np.testing.assert_allclose(res.time_error_s, res.theta_rad / OMEGA_R - t_exact, atol=1e-10)
    np.testing.assert_allclose(res.position_error_rad, -OMEGA_R * res.time_error_s, rtol=1e-15)
    np.testing.assert_allclose(res.u_V, KFF * OMEGA_R, rtol=1e-15)


def test_tf_matches_hc1_exactly():
    kp, kd = 0.7, 9.0
    common = {
        "encoder": {"ppr": 2},
        "disturbance": {
            "load_Nm": 0.001,
            "sine": [{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 1.5}],
        },
        "simulation": {"n_pulses": 200},
    }
    a = simulate_reference(_spec(controller={"type": "Hc1", "kp": kp, "kd": kd}, **common))
    b = simulate_reference(
        _spec(controller={"type": "tf", "num": [kp + kd, -kd], "den": [1.0, 0.0]}, **common)
    )
    assert a.status == b.status == 0
    for name in ("t_s", "omega_rad_s", "u_V", "time_error_s", "position_error_rad"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.deviation_rad == b.deviation_rad


def test_tf_matches_hc2_schedule():
    kp, kd = 1.0, 12.0
    w = OMEGA_R / 1000.0
    num = [w * w * (kp + kd * w), -w * w * kd * w]
    common = {"disturbance": {"load_Nm": 0.003}, "simulation": {"n_pulses": 200}}
    a = simulate_reference(_spec(controller={"type": "Hc2", "kp": kp, "kd": kd}, **common))
    b = simulate_reference(
        _spec(controller={"type": "tf", "num": num, "den": [1.0, 0.0]}, **common)
    )
    np.testing.assert_allclose(a.position_error_rad, b.position_error_rad, rtol=0, atol=1e-9)
    ba, aa = controller_coefficients(_spec(controller={"type": "Hc2", "kp": kp, "kd": kd}))
    np.testing.assert_allclose(ba, num, rtol=1e-15)
    np.testing.assert_array_equal(aa, [1.0, 0.0])


def test_tf_normalisation_and_units():
    """Scaling num and den together, or moving the error unit into num, changes nothing."""
    base = {"disturbance": {"load_Nm": 0.003}, "simulation": {"n_pulses": 150}}
    a = simulate_reference(_spec(controller={"type": "Hc1"}, **base))
    b = simulate_reference(
        _spec(controller={"type": "tf", "num": [26.0, -24.0], "den": [2.0, 0.0]}, **base)
    )
    c = simulate_reference(
        _spec(
            controller={
                "type": "tf",
                "num": [13e3, -12e3],
                "den": [1.0, 0.0],
                "error_time_unit_s": 1.0,
            },
            **base,
        )
    )
    np.testing.assert_allclose(b.position_error_rad, a.position_error_rad, atol=1e-9)
    np.testing.assert_allclose(c.position_error_rad, a.position_error_rad, atol=1e-9)
    bb, aa = controller_coefficients(
        _spec(controller={"type": "tf", "num": [3.0], "den": [2.0, 1.0, 0.5]})
    )
    np.testing.assert_array_equal(bb, [0.0, 0.0, 1.5])
    np.testing.assert_array_equal(aa, [1.0, 0.5, 0.25])


def test_integral_action_removes_steady_error():
    """A PID tf (pole at ẑ = 1, H(1) = ∞) drives the steady error under a constant load to 0."""
    w2 = (OMEGA_R / 1000) ** 2
    kp, kd, ki = w2 * 1.0, w2 * 12.0 * (OMEGA_R / 1000), 0.01
    num = [kp + kd + ki, -kp - 2 * kd, kd]  # (Kp(1-ẑ⁻¹) + Kd(1-ẑ⁻¹)² + Ki) / (1-ẑ⁻¹)
    res = simulate_reference(
        _spec(
            controller={"type": "tf", "num": num, "den": [1.0, -1.0, 0.0]},
            disturbance={"load_Nm": 0.002},
            simulation={"n_pulses": 1200},
        )
    )
    assert res.status == 0, res.status_message
    assert abs(res.position_error_rad[-1]) < 1e-6
    assert abs(res.position_error_rad[100]) > 1e-3  # it was not trivially zero


def test_stall_under_excessive_load():
    # With an unlimited voltage, 0.05 N·m is still held (steady e_θ ≈ 4.6 rad);
    # 1 N·m decelerates the motor below 0.1·ω_r before the loop can respond.
    res = simulate_reference(_spec(disturbance={"load_Nm": 1.0}, simulation={"n_pulses": 100}))
    assert res.status == 1
    assert "speed" in res.status_message
    assert 0 < len(res.pulse) < 100
    for name in ("theta_rad", "t_s", "omega_rad_s", "u_V", "time_error_s", "position_error_rad"):
        assert len(getattr(res, name)) == len(res.pulse)
    assert math.isnan(res.deviation_rad)

    res0 = simulate_reference(_spec(disturbance={"load_Nm": 3.0}, simulation={"n_pulses": 10}))
    assert res0.status == 1 and len(res0.pulse) == 0


def test_positive_feedback_stalls():
    res = simulate_reference(
        _spec(
            controller={"type": "Hc1", "sign": 1.0},
            disturbance={"load_Nm": 0.01},
            simulation={"n_pulses": 100},
        )
    )
    assert res.status == 1


def test_invalid_specs():
    with pytest.raises(ValueError, match="improper"):
        simulate_reference(
            _spec(controller={"type": "tf", "num": [1.0, 2.0, 3.0], "den": [1.0, 0.0]})
        )
    with pytest.raises(ValueError, match="improper"):
        controller_coefficients({"controller": {"type": "tf", "num": [1.0, 0.0], "den": [1.0]}})
    with pytest.raises(ValueError):
        controller_coefficients({"controller": {"type": "PID"}})
    with pytest.raises(ValueError, match="exactly one"):
        build_disturbance(
            {
                "disturbance": {
                    "sine": [
                        {"amplitude_Nm": 1.0, "freq_rad_per_rad": 1.0, "freq_cycles_per_rad": 1.0}
                    ]
                }
            }
        )
    with pytest.raises(ValueError):
        build_disturbance({"disturbance": {"sheets": [{"torque_Nm": 1.0}]}})


def test_edge_ramp_shapes():
    for shape in ("quintic", "cosine", "linear"):
        assert edge_ramp(-0.1, shape) == 0.0 and edge_ramp(0.0, shape) == 0.0
        assert edge_ramp(1.0, shape) == 1.0 and edge_ramp(2.0, shape) == 1.0
        assert edge_ramp(0.5, shape) == pytest.approx(0.5, abs=1e-15)
    assert edge_ramp(0.25, "quintic") == pytest.approx(6 * 0.25**5 - 15 * 0.25**4 + 10 * 0.25**3)
    assert edge_ramp(0.25, "cosine") == pytest.approx((1 - math.cos(math.pi / 4)) / 2)
    with pytest.raises(ValueError):
        edge_ramp(0.5, "cubic")


def test_disturbance_profile():
    sheet = {
        "torque_Nm": 0.01,
        "pages_per_min": 60.0,
        "first_sheet_rad": 10.0,
        "nip_length_rad": 20.0,
        "entry_width_rad": 2.0,
        "exit_width_rad": 4.0,
        "edge_shape": "linear",
    }
    spec = _spec(
        disturbance={
            "load_Nm": 1e-3,
            "sine": [{"amplitude_Nm": 2e-3, "freq_cycles_per_rad": 0.5, "phase_rad": 0.3}],
            "sheets": [sheet],
        }
    )
    d, min_feature = build_disturbance(spec)
    assert min_feature == 2.0
    pitch = OMEGA_R * 60.0 / 60.0

    def expected_sheet(theta):
        # ramps centred on the edges: entry over [9, 11], exit over [28, 32] (+ j·pitch)
        if theta < 9.0:
            return 0.0
        x = (theta - 9.0) % pitch - 1.0  # from the sheet's nominal leading edge
        rise = min(max((x + 1.0) / 2.0, 0.0), 1.0)
        fall = min(max((x - 20.0 + 2.0) / 4.0, 0.0), 1.0)
        return 0.01 * rise * (1.0 - fall)

    assert expected_sheet(10.0) == expected_sheet(30.0) == 0.005  # half at each edge
    assert expected_sheet(8.99) == expected_sheet(32.0) == 0.0
    for theta in [
        0.0,
        8.9,
        9.0,
        9.5,
        9.9,
        10.0,
        11.0,
        12.0,
        25.0,
        30.0,
        32.0,
        34.0,
        100.0,
        10.0 + pitch + 1.0,
        10.0 + 3 * pitch + 21.0,
    ]:
        want = 1e-3 + 2e-3 * math.sin(math.pi * theta + 0.3) + expected_sheet(theta)
        assert d(theta) == pytest.approx(want, abs=1e-15), theta
    # freq_cycles_per_rad = ν / 2π
    d1, _ = build_disturbance(
        {"disturbance": {"sine": [{"amplitude_Nm": 1.0, "freq_rad_per_rad": 3.0}]}}
    )
    d2, _ = build_disturbance(
        {
            "disturbance": {
                "sine": [{"amplitude_Nm": 1.0, "freq_cycles_per_rad": 3.0 / (2 * math.pi)}]
            }
        }
    )
    for theta in np.linspace(0, 20, 7):
        assert d1(theta) == pytest.approx(d2(theta), abs=1e-14)
        assert d1(theta) == pytest.approx(math.sin(3.0 * theta), abs=1e-14)


def test_tolerance_convergence_with_sheets():
    """Loosening the tolerances or capping the step barely moves the pulse times."""
    spec = _spec(
        encoder={"ppr": 2},
        disturbance={
            "sine": [{"amplitude_Nm": 1e-3, "freq_rad_per_rad": 1.0}],
            "sheets": [
                {
                    "torque_Nm": 3e-3,
                    "pages_per_min": 60.0,
                    "nip_length_rad": 40.0,
                    "entry_width_rad": 0.5,
                    "exit_width_rad": 0.5,
                }
            ],
        },
        simulation={"n_pulses": 200, "settle_pulses": 20},
    )
    ref = simulate_reference(spec)
    loose = simulate_reference(spec, rtol=1e-10, atol=1e-10)
    capped = simulate_reference(spec, max_step=1e-4)
    assert ref.status == loose.status == capped.status == 0
    assert np.max(np.abs(ref.t_s - loose.t_s)) < 1e-9
    assert np.max(np.abs(ref.t_s - capped.t_s)) < 1e-11
    assert ref.deviation_rad > 1e-3  # the disturbance really acts


def test_to_dict_roundtrip():
    res = simulate_reference({"simulation": {"n_pulses": 3, "settle_pulses": 0}})
    d = res.to_dict()
    assert d["status"] == 0 and len(d["t_s"]) == 3 and d["status_message"] == "ok"
    assert res.ok
