"""Self-checks of the scipy references for speed profiles and the start-up (docs/startup.md §1–§4, §6).

They exercise :mod:`edcjax.reference` (profiles, the profile loop) and
:mod:`edcjax.reference_startup` alone, against closed forms, ``scipy.integrate.quad``,
analytic solutions of eq. (1) and each other; no JAX.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from edcjax.reference import reference_profile, simulate_reference
from edcjax.reference_startup import simulate_startup, startup_profile

J, K, R, B = 1.83e-4, 0.028, 1.0, 3.0e-5
KFF = K + B * R / K  # eq. (6)
KA = R * J / K  # K_a of docs/startup.md §1
DAMP, GAIN = (K * K / R + B) / J, (K / R) / J  # eq. (1): dω/dt = GAIN u − DAMP ω

PRINT_MODES = {"speeds_rad_s": [200.0, 388.0, 500.0], "hold_s": [0.3, 0.2], "ramp_s": [0.2, 0.15]}


def _both(ref_table: dict, *, standstill=False):
    """The profile through both entry points (reference.py's reference_profile and
    reference_startup.py's startup_profile, which is reference_profile with standstill allowed)."""
    spec = {"reference": ref_table}
    return [reference_profile(spec, allow_standstill=standstill), startup_profile(spec)]


def _quad_time(p, a, b):
    """∫_a^b dθ/ω_r by adaptive quadrature, split at the profile's breakpoints."""
    pts = sorted({a, b, *[x for s, L in zip(p.starts, p.lengths) for x in (s, s + L) if a < x < b]})
    return sum(quad(lambda th: 1.0 / p.speed(th), lo, hi, epsabs=0.0, epsrel=1e-13, limit=400)[0]
               for lo, hi in zip(pts[:-1], pts[1:]))


# ---------------------------------------------------------------------------------- §1 profiles
@pytest.mark.parametrize("shape", ["linear", "s_curve"])
def test_profile_closed_forms_vs_quad(shape):
    for p in _both({**PRINT_MODES, "shape": shape}):
        starts, lengths = p.starts, p.lengths
        # holds given in seconds: the hold angle is ω·hold
        assert starts[0] == pytest.approx(200.0 * 0.3, rel=1e-15)
        # each ramp takes its given duration (linear: (w1 + w2) T / 2; S-curve: T / ∫dx/ω)
        for (a, L), T in zip(zip(starts, lengths), PRINT_MODES["ramp_s"]):
            assert p.time_advance(a, a + L) == pytest.approx(T, rel=1e-12)
            assert _quad_time(p, a, a + L) == pytest.approx(T, rel=1e-12)
        # hold 2 lasts hold_s[1] at 388 rad/s
        end1 = starts[0] + lengths[0]
        assert p.time_advance(end1, starts[1]) == pytest.approx(0.2, rel=1e-14)
        # t_r over arbitrary intervals, across pieces, vs quad; 1e-12 relative: quad's own accuracy
        for a, b in [(0.0, 500.0), (50.0, 70.0), (61.3, 140.2), (133.0, 300.0), (260.0, 261.0), (0.0, 5.0)]:
            assert p.time_advance(a, b) == pytest.approx(_quad_time(p, a, b), rel=1e-12, abs=1e-16)
            assert p.time_advance(b, a) == -p.time_advance(a, b)
        # pointwise: ω_r², a_r = ½ d(ω_r²)/dθ (central difference, h = 1e-4 rad), dω_r/dθ = a_r/ω_r
        for th in [10.0, starts[0] + 0.37 * lengths[0], starts[1] + 0.61 * lengths[1], 400.0]:
            h = 1e-4
            fd = (p.speed(th + h) ** 2 - p.speed(th - h) ** 2) / (4 * h)
            assert p.acceleration(th) == pytest.approx(fd, rel=1e-7, abs=1e-9)
            assert p.dspeed_dtheta(th) == pytest.approx(p.acceleration(th) / p.speed(th), rel=1e-15)
        # the linear ramp's acceleration in time is constant, α = (ω_i² − ω_(i−1)²)/(2Θ_i)
        if shape == "linear":
            mid = starts[0] + 0.5 * lengths[0]
            assert p.acceleration(mid) == pytest.approx((388.0**2 - 200.0**2) / (2 * lengths[0]), rel=1e-14)
            assert p.acceleration(starts[0]) == p.acceleration(mid)  # right-continuous at the start
            assert p.acceleration(starts[0] + lengths[0]) == 0.0  # the hold at its end
        else:  # S-curve: peak 1.5× the trapezoid's, at mid-ramp, 0 at both ends
            a0, L0 = starts[0], lengths[0]
            assert p.acceleration(a0 + 0.5 * L0) == pytest.approx(1.5 * (388.0**2 - 200.0**2) / (2 * L0), rel=1e-14)
            assert p.acceleration(a0) == 0.0 and p.acceleration(a0 + L0) == 0.0
        # θ_r(t) inverts t_r; the angle advance over ±δt
        for t in [0.01, 0.35, 0.61, 1.3]:
            assert p.time_at(p.angle_at(t)) == pytest.approx(t, rel=1e-14)
        for th, dt in [(70.0, 1e-3), (70.0, -2e-3), (starts[1] + 1.0, 5e-4)]:
            s = p.angle_advance(th, dt)
            assert p.time_advance(th, th + s) == pytest.approx(dt, rel=1e-13)
        assert p.feedforward(90.0, KFF) == pytest.approx(KFF * p.speed(90.0) + KA * p.acceleration(90.0))


def test_profile_from_standstill_analytic():
    """0 → 388 rad/s, linear, in 0.3 s: ω_r² = 2αθ, so t_r(θ) = √(2θ/α) exactly (finite at θ = 0)."""
    alpha = 388.0 / 0.3
    for p in _both({"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.3]}, standstill=True):
        L = p.lengths[0]
        assert L == pytest.approx(0.5 * 388.0 * 0.3, rel=1e-15)
        for th in [1e-6, 0.5, 2 * math.pi, 30.0, L]:
            assert p.time_at(th) == pytest.approx(math.sqrt(2 * th / alpha), rel=1e-14)
            assert p.speed(th) == pytest.approx(math.sqrt(2 * alpha * th), rel=1e-14)
            assert p.acceleration(th) == pytest.approx(alpha if th < L else 0.0, rel=1e-14)
        assert p.time_at(L + 10.0) == pytest.approx(0.3 + 10.0 / 388.0, rel=1e-14)
        assert p.angle_at(0.1) == pytest.approx(0.5 * alpha * 0.01, rel=1e-14)
        assert p.feedforward(0.0, KFF) == pytest.approx(KA * alpha, rel=1e-15)  # u = K_a a_r(0)


def test_profile_spec_errors():
    bad = [
        ({"speed_rad_s": 388.0, "speeds_rad_s": [200.0, 388.0], "ramp_s": [0.1]}, "exclusive"),
        ({"speeds_rad_s": [200.0, 388.0]}, "ramp_s or reference.ramp_rad"),
        ({"speeds_rad_s": [200.0, 388.0], "ramp_s": [0.1, 0.2]}, "1 values"),
        ({"speeds_rad_s": [200.0, 388.0], "ramp_s": [0.1], "shape": "cubic"}, "shape"),
        ({"speeds_rad_s": [200.0, 388.0, 500.0], "ramp_start_rad": [0.0, 1.0], "ramp_rad": [5.0, 5.0]},
         "overlap|before"),
        ({"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.1], "shape": "s_curve"}, "standstill"),
        ({"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.1], "hold_s": [0.5]}, "hold_s"),
    ]
    for table, match in bad:
        with pytest.raises(ValueError, match=match):
            reference_profile({"reference": table}, allow_standstill=True)
        with pytest.raises(ValueError, match=match):
            startup_profile({"reference": table})
    # the spatial-loop reference refuses standstill (it divides by ω_r); the start-up takes it
    with pytest.raises(ValueError, match="standstill"):
        simulate_reference({"reference": {"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.3]}})
    with pytest.raises(ValueError, match="controller.timing"):
        simulate_reference({"reference": {"speeds_rad_s": [388.0]},
                            "controller": {"timing": {"execution_sequence_s": [1e-3]}}})
    with pytest.raises(ValueError, match="schedule_on"):
        simulate_reference({"controller": {"schedule_on": "plan"}})


# ---------------------------------------------------------------------------------- §2 the profile loop
@pytest.mark.parametrize("extra", [
    {},
    {"controller": {"voltage_limit_V": 12.2, "delay_s": 4e-3}},
    {"motor": {"inductance_H": 1e-3}},
    {"encoder": {"timer_resolution_s": 1e-5, "ppr": 2}},
])
def test_constant_profile_equals_constant_reference(extra):
    """speeds_rad_s = [388] takes the profile loop; it must reproduce the 0.4 constant-speed
    reference (the plain loop, or the timed loop for the timer resolution) to 1e-12."""
    base = {"disturbance": {"load_Nm": 0.004, "sine": [{"amplitude_Nm": 0.002, "freq_rad_per_rad": 0.05}]},
            "simulation": {"n_pulses": 120, "settle_pulses": 20}, **extra}
    old = simulate_reference({**base, "reference": {"speed_rad_s": 388.0}})
    new = simulate_reference({**base, "reference": {"speeds_rad_s": [388.0]}})
    assert old.status == new.status == 0
    assert "profile" in new.extras and "profile" not in old.extras  # the two paths really ran
    np.testing.assert_array_equal(new.pulse, old.pulse)
    np.testing.assert_allclose(new.t_s, old.t_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.omega_rad_s, old.omega_rad_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.u_V, old.u_V, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.time_error_s, old.time_error_s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.position_error_rad, old.position_error_rad, rtol=0, atol=1e-12)
    assert new.deviation_rad == pytest.approx(old.deviation_rad, abs=1e-12)


def test_profile_loop_semantics():
    """Print modes 200 → 388 → 500: the trace's e_t, e_θ, u_ff and the schedule follow §2."""
    spec = {"reference": {**PRINT_MODES, "shape": "s_curve"}, "disturbance": {"load_Nm": 0.003},
            "simulation": {"n_pulses": 140, "settle_pulses": 10}}
    res = simulate_reference(spec)
    assert res.status == 0, res.status_message
    p = res.extras["profile"]
    th, t = res.theta_rad, res.t_s
    np.testing.assert_allclose(res.time_error_s, [p.time_at(x) for x in th] - t, atol=1e-13)
    # e_θ = θ_r(t_k) − θ_k: θ_r by its own inverse, here recomputed with brentq on t_r
    for i in [5, 40, 75, 139]:
        th_r = brentq(lambda x, i=i: p.time_at(x) - t[i], th[i] - 5.0, th[i] + 5.0, xtol=1e-13)
        assert res.position_error_rad[i] == pytest.approx(th_r - th[i], abs=1e-10)
    np.testing.assert_allclose(res.extras["u_ff_V"], [KFF * p.speed(x) + KA * p.acceleration(x) for x in th],
                               rtol=1e-15)
    np.testing.assert_array_equal(res.extras["schedule_speed_rad_s"], res.extras["reference_speed_rad_s"])
    # after the last ramp the loop settles to the constant-load error at 500 rad/s (eq. 9's H(1))
    e_dc = -500.0 * 1e-3 * (R / K) * 0.003 / (-(500.0 / 1000) ** 2)
    assert res.position_error_rad[-1] == pytest.approx(e_dc, abs=2e-3)
    # measured scheduling: ω_e = Δθ/T_k from the pulse times
    res_m = simulate_reference({**spec, "controller": {"schedule_on": "measured"}})
    w_e = res_m.extras["schedule_speed_rad_s"]
    np.testing.assert_allclose(w_e[1:], 2 * math.pi / np.diff(res_m.t_s), rtol=1e-12)
    assert not np.allclose(res_m.position_error_rad, res.position_error_rad, atol=1e-6)


def test_profile_loop_all_effects_converged():
    """Every effect §2 keeps with a profile at once (S-curve, measured schedule, delay, supply
    limit acting, inductance, timer resolution): rtol 1e-12 and 1e-10 agree to 1e-9 rad, far
    below the 1e-6 rad the spatial loop is held to (docs/startup.md §6)."""
    spec = {"reference": {**PRINT_MODES, "shape": "s_curve"},
            "controller": {"schedule_on": "measured", "delay_s": 3e-3, "voltage_limit_V": 17.0},
            "motor": {"inductance_H": 5e-4}, "encoder": {"timer_resolution_s": 1e-6},
            "disturbance": {"load_Nm": 0.003}, "simulation": {"n_pulses": 100, "settle_pulses": 0}}
    fine = simulate_reference(spec, rtol=1e-12, atol=1e-14)
    coarse = simulate_reference(spec, rtol=1e-10, atol=1e-12)
    assert fine.status == coarse.status == 0, fine.status_message
    assert 0 < np.sum(fine.u_V == 17.0) < 30  # the limit acts (13 pulses, on the ramps), not throughout
    assert np.max(np.abs(fine.position_error_rad - coarse.position_error_rad)) < 1e-9
    assert np.max(np.abs(fine.t_s - coarse.t_s)) < 1e-11


def test_acceleration_feedforward_reduces_ramp_error():
    """K_a a_r supplies the torque J dω_r/dt (§1): with it the ramp's error is far smaller
    than with K_a = 0 (the loop alone must then make the acceleration torque)."""
    spec = {"reference": {**PRINT_MODES}, "simulation": {"n_pulses": 110, "settle_pulses": 0}}
    with_ka = simulate_reference(spec)
    without = simulate_reference({**spec, "reference": {**PRINT_MODES, "acceleration_gain_V_s2_per_rad": 0.0}})
    assert with_ka.status == without.status == 0
    peak_with, peak_without = (np.max(np.abs(r.position_error_rad)) for r in (with_ka, without))
    assert peak_with < 0.2 * peak_without, (peak_with, peak_without)


# ---------------------------------------------------------------------------------- §4 the start-up
START = {"reference": {"speeds_rad_s": [0.0, 388.0], "ramp_s": [0.3]},
         "controller": {"voltage_limit_V": 24.0}, "baseline": {"voltage_limit_V": 24.0, "ppr": 1}}


def _open_loop_theta(t, u_rate=None, u_const=None):
    """θ(t) of eq. (1) from rest (second order, no load) under u = r·t or u = U (closed forms
    of the linear ODE dω/dt = GAIN u − DAMP ω, written with expm1 against cancellation)."""
    x = DAMP * t
    if u_rate is not None:  # ω = (g r/a²)(x − 1 + e^−x), θ = (g r/a³)(x²/2 − x + 1 − e^−x)
        return GAIN * u_rate / DAMP**3 * (0.5 * x * x - x - math.expm1(-x))
    return GAIN * u_const / DAMP**2 * (x + math.expm1(-x))


@pytest.mark.parametrize("f", [1.0, 0.4])
def test_open_loop_ramp_vs_analytic(f):
    """"ramp": no controller before pulse N = 3, so pulses 1 and 2 are those of eq. (1) under
    u = r t (before the limit): within 1e-10 s (measured ≈ 1e-15 s)."""
    rate = 150.0
    spec = {**START, "startup": {"strategy": "ramp", "ramp_V_per_s": rate, "open_loop_pulses": 3,
                                 "first_pulse_fraction": f}}
    res = simulate_startup(spec, n_pulses=3)
    assert res["status"] == 0, res["message"]
    assert 24.0 / rate > res["t_s"][1]  # both pulses before the ramp reaches the limit
    for i in range(2):
        target = (i + f) * 2 * math.pi
        t_exact = brentq(lambda t, target=target: _open_loop_theta(t, u_rate=rate) - target, 1e-6, 1.0,
                         xtol=1e-16, rtol=1e-15)
        assert abs(res["t_s"][i] - t_exact) < 1e-10
        assert res["u_V"][i] == pytest.approx(rate * t_exact, rel=1e-9)  # the acting ramp voltage
        assert res["phase"][i] == 0 and math.isnan(res["position_error_rad"][i])
    assert res["phase"][2] == 1
    # the estimates from the stamps (the rest counts as a pulse): ω̂_1 = 2θ_1/t_1 (accel)
    assert res["speed_estimate_rad_s"][0] == pytest.approx(2 * f * 2 * math.pi / res["t_s"][0], rel=1e-15)
    # at pulse 3 the controller starts on the ramp anchored there: e_t = 0, u = K_ff ω̂ + K_a α
    assert abs(res["time_error_s"][2]) < 1e-16  # t_a − (hi + lo): rounding only
    alpha = 388.0**2 / (2 * 0.5 * 388.0 * 0.3)
    assert res["u_V"][2] == pytest.approx(KFF * res["speed_estimate_rad_s"][2] + KA * alpha, rel=1e-13)


def test_open_loop_edc_first_pulse_vs_analytic():
    """"edc": before pulse 1, u = K_a a_r(0) (clipped): pulse 1 of eq. (1) under a constant u."""
    res = simulate_startup(START, n_pulses=2)
    u0 = min(KA * 388.0 / 0.3, 24.0)
    t_exact = brentq(lambda t: _open_loop_theta(t, u_const=u0) - 2 * math.pi, 1e-6, 1.0, xtol=1e-16, rtol=1e-15)
    assert abs(res["t_s"][0] - t_exact) < 1e-10
    assert res["current_before_A"][0] == pytest.approx((u0 - K * res["omega_rad_s"][0]) / R, rel=1e-12)
    # the second-order current jumps with u at the update: Δi = Δu / R
    assert res["current_after_A"][0] - res["current_before_A"][0] == pytest.approx((res["u_V"][0] - u0) / R,
                                                                                     rel=1e-12)


def test_speed_estimates_are_the_parabola():
    """"accel" is the slope at t_k of the parabola through the last three stamps; "period"
    the last interval's mean speed (§4)."""
    for est in ("accel", "period"):
        res = simulate_startup({**START, "controller": {"voltage_limit_V": 24.0, "schedule_on": "measured"},
                                "startup": {"speed_estimate": est, "first_pulse_fraction": 0.7}}, n_pulses=6)
        t = np.concatenate([[0.0], res["t_s"]])
        th = np.concatenate([[0.0], res["theta_rad"]])
        for kk in range(2, 6):
            if est == "accel":
                c = np.polyfit(t[kk - 2:kk + 1], th[kk - 2:kk + 1], 2)
                expected = 2 * c[0] * t[kk] + c[1]
            else:
                expected = (th[kk] - th[kk - 1]) / (t[kk] - t[kk - 1])
            assert res["speed_estimate_rad_s"][kk - 1] == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("case", ["edc", "ramp_delay_L", "baseline"])
def test_two_tolerances_agree(case):
    """rtol 1e-12 vs 1e-10: pulse times within 1e-9 s, current within 1e-6 A (the §6 targets,
    so the reference itself is converged well below them)."""
    spec, kw = dict(START), {"n_pulses": 40}
    if case == "ramp_delay_L":
        spec = {**START, "controller": {"voltage_limit_V": 24.0, "delay_s": 2e-3, "schedule_on": "measured"},
                "motor": {"inductance_H": 1e-3}, "startup": {"strategy": "ramp"},
                "disturbance": {"load_Nm": 0.002}}
    if case == "baseline":  # its own encoder: 12 PPR (the 1-PPR START table is for the open-loop check)
        spec = {**START, "baseline": {"voltage_limit_V": 24.0}}
        kw = {"n_pulses": 240, "update": "sample"}
    fine = simulate_startup(spec, rtol=1e-12, atol=1e-14, **kw)
    coarse = simulate_startup(spec, rtol=1e-10, atol=1e-12, **kw)
    assert fine["status"] == coarse["status"] == 0
    assert len(fine["t_s"]) == len(coarse["t_s"]) == kw["n_pulses"]
    assert np.max(np.abs(fine["t_s"] - coarse["t_s"])) < 1e-9
    for key in ("current_before_A", "current_after_A"):
        assert np.max(np.abs(fine[key] - coarse[key])) < 1e-6
    # the start-up reaches the target speed (a run that does nothing would also "agree")
    assert abs(fine["omega_rad_s"][-1] - 388.0) < 0.05 * 388.0
    if case == "baseline":  # "edc": the PD acts from t = 0, where the error is 0: u = K_a a_r(0)
        assert fine["sample_t_s"][0] == 0.0 and fine["sample_phase"][0] == 1
        assert fine["sample_u_V"][0] == pytest.approx(min(KA * 388.0 / 0.3, 24.0), rel=1e-14)


def test_baseline_open_loop_matches_pulse_loop():
    """The baseline's sample stops do not disturb the open-loop ramp: with the same PPR its
    open-loop pulses equal the event-driven run's (two different sets of solver stops)."""
    spec = {**START, "encoder": {"ppr": 12}, "baseline": {"voltage_limit_V": 24.0, "ppr": 12},
            "startup": {"strategy": "ramp", "open_loop_pulses": 6}}
    edc = simulate_startup(spec, n_pulses=6)
    base = simulate_startup(spec, n_pulses=6, update="sample")
    assert edc["status"] == base["status"] == 0
    assert len(base["sample_t_s"]) > 10  # many sample stops before pulse 6
    # 1e-12 s: both at rtol 1e-12 over ≈ 0.06 s; they differ only in where the solver restarts
    np.testing.assert_allclose(base["t_s"][:5], edc["t_s"][:5], rtol=0, atol=1e-12)
    assert base["sample_u_V"][0] == 0.0 and base["sample_phase"][0] == 0


def test_startup_spec_errors():
    with pytest.raises(ValueError, match="controller.voltage_limit_V"):
        simulate_startup({"reference": START["reference"]}, n_pulses=3)
    with pytest.raises(ValueError, match="speeds_rad_s"):
        simulate_startup({**START, "reference": {"speed_rad_s": 388.0}}, n_pulses=3)
    with pytest.raises(ValueError, match="startup.strategy"):
        simulate_startup({**START, "startup": {"strategy": "kick"}}, n_pulses=3)
    with pytest.raises(ValueError, match="first_pulse_fraction"):
        simulate_startup({**START, "startup": {"first_pulse_fraction": 0.0}}, n_pulses=3)


def test_references_import_nothing_from_edcjax_or_jax():
    """The references are independent of the JAX path (docs/startup.md §6): their own imports
    are numpy, scipy, the standard library and each other (the scipy references
    edcjax.reference*, which share their profile, disturbance, controller and observer
    design rather than copy them), read from the source, so a lazy import counts too."""
    import ast
    import importlib

    references = {"edcjax.reference", "edcjax.reference_timedriven", "edcjax.reference_startup"}
    for name in sorted(references):
        tree = ast.parse(open(importlib.import_module(name).__file__, encoding="utf-8").read())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported |= {a.name if a.name in references else a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                module = "." if node.level else node.module
                imported.add(module if module in references else module.split(".")[0])
        assert imported <= {"__future__", "math", "heapq", "collections", "dataclasses", "typing", "numpy",
                            "scipy"} | references, (name, imported)
