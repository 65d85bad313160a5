"""The start-up (edcjax.startup, docs/startup.md §4): the StartUp checks, the metrics on
hand-made traces (exact values), profile_metrics, the hand-over's continuity, the scipy
reference (edcjax.reference_startup) and a vmapped batch over motor tolerances."""

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax.startup import StartUp, profile_metrics, startup_metrics


# --- StartUp ------------------------------------------------------------------------------


def test_startup_defaults_are_the_spec_defaults():
    s = StartUp()  # docs/startup.md §5
    assert (s.strategy, s.first_pulse_fraction, s.speed_estimate, s.ramp_V_per_s,
            s.open_loop_pulses, s.handover_fraction, s.settle_s) == ("edc", 1.0, "accel", 200.0, 2,
                                                                    0.5, 0.2)
    assert s.hands_over and not StartUp(handover_fraction=math.inf).hands_over
    assert not jax.tree.leaves(s)  # every field static


@pytest.mark.parametrize("kw, key", [
    (dict(strategy="pid"), "startup.strategy"),
    (dict(first_pulse_fraction=0.0), "startup.first_pulse_fraction"),
    (dict(first_pulse_fraction=1.01), "startup.first_pulse_fraction"),
    (dict(first_pulse_fraction=float("nan")), "startup.first_pulse_fraction"),
    (dict(speed_estimate="kalman"), "startup.speed_estimate"),
    (dict(ramp_V_per_s=0.0), "startup.ramp_V_per_s"),
    (dict(ramp_V_per_s=math.inf), "startup.ramp_V_per_s"),
    (dict(open_loop_pulses=1), "startup.open_loop_pulses"),
    (dict(open_loop_pulses=2.5), "startup.open_loop_pulses"),
    (dict(open_loop_pulses=True), "startup.open_loop_pulses"),
    (dict(handover_fraction=0.0), "startup.handover_fraction"),
    (dict(handover_fraction=-math.inf), "startup.handover_fraction"),
    (dict(settle_s=-0.1), "startup.settle_s"),
    (dict(settle_s="0.2"), "startup.settle_s"),
])
def test_startup_refuses_bad_fields_in_one_line(kw, key):
    with pytest.raises(ValueError, match=key) as err:
        StartUp(**kw)
    assert "\n" not in str(err.value)


# --- metrics on hand-made traces ----------------------------------------------------------

W_STAR = 100.0
# Six pulses of a run and two padded rows whose (absurd) values would change every metric
# if they were not masked.
T = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
OMEGA = np.array([20.0, 60.0, 105.0, 99.5, 100.5, 100.2, 500.0, 0.0])
I_BEFORE = np.array([0.0, 3.0, 2.0, 1.0, 1.0, 1.0, 99.0, 99.0])
I_AFTER = np.array([5.0, -7.0, 1.0, 1.0, 1.0, 1.0, 99.0, -99.0])
U_BEFORE = np.array([0.0, 5.0, 20.0, 3.0, 3.0, 3.0, 99.0, 99.0])
U = np.array([12.0, -24.0, 2.0, 3.0, 3.0, 3.0, 99.0, -99.0])
E = np.array([0.0, 0.0, 0.01, 0.02, -0.01, 0.03, 9.0, 9.0])
VALID = np.array([True] * 6 + [False] * 2)


def _metrics(t=T, w=OMEGA, valid=VALID, t_print=0.45, e=E):
    return startup_metrics(jnp.asarray(t), jnp.asarray(w), I_BEFORE, I_AFTER, U_BEFORE, U,
                           jnp.asarray(e), jnp.asarray(valid), target_speed_rad_s=W_STAR,
                           print_start_s=t_print)


def test_metrics_on_a_hand_made_trace():
    m = _metrics()
    # outside ±1 % (±1 rad/s): 20, 60, 105; inside from pulse 4 (t = 0.4) on
    assert float(m.time_to_band_s) == 0.4
    assert float(m.overshoot_pct) == pytest.approx(5.0, rel=1e-14)  # (105 − 100)/100
    assert float(m.peak_current_A) == 7.0  # |−7| after the update at pulse 2
    assert float(m.peak_voltage_V) == 24.0
    # printing from t_print = 0.45: pulses at 0.5 and 0.6, e = −0.01, 0.03, mean 0.01
    assert float(m.print_position_error_rad) == -0.01
    assert float(m.print_deviation_rad) == pytest.approx(0.02, rel=1e-12)
    assert float(m.print_start_s) == 0.45 and int(m.n_pulses) == 6


def test_metrics_nan_where_nothing_to_read_and_padding_anywhere():
    w = OMEGA.copy()
    w[5] = 98.0  # the last pulse leaves the band: never settled
    m = _metrics(w=w, t_print=0.65)  # no pulse of the run after t_print
    assert np.isnan(float(m.time_to_band_s))
    assert np.isnan(float(m.print_position_error_rad)) and np.isnan(float(m.print_deviation_rad))
    assert float(m.overshoot_pct) == pytest.approx(5.0, rel=1e-14)
    under = _metrics(w=np.minimum(OMEGA, 99.9))  # never above ω_*: no overshoot, not negative
    assert float(under.overshoot_pct) == 0.0
    # a padded row in the middle (as between the time-domain and the spatial part) is skipped
    order = [0, 1, 2, 6, 3, 4, 7, 5]
    mid = startup_metrics(T[order], OMEGA[order], I_BEFORE[order], I_AFTER[order],
                          U_BEFORE[order], U[order], E[order], VALID[order],
                          target_speed_rad_s=W_STAR, print_start_s=0.45)
    ref = _metrics()
    for name in ("time_to_band_s", "overshoot_pct", "peak_current_A", "peak_voltage_V",
                 "print_position_error_rad", "print_deviation_rad", "n_pulses"):
        assert float(getattr(mid, name)) == pytest.approx(float(getattr(ref, name)), rel=1e-14), name


def test_metrics_vmap_per_scenario():
    w = np.stack([OMEGA, np.minimum(OMEGA, 99.9)])
    f = jax.vmap(lambda w, tp: startup_metrics(T, w, I_BEFORE, I_AFTER, U_BEFORE, U, E, VALID,
                                               target_speed_rad_s=W_STAR, print_start_s=tp))
    m = f(jnp.asarray(w), jnp.asarray([0.45, 0.25]))
    np.testing.assert_array_equal(np.asarray(m.overshoot_pct) > 0, [True, False])
    # second scenario: 20, 60 outside, 99.9 from pulse 3 on; printing from 0.3: e mean 0.0125
    np.testing.assert_allclose(np.asarray(m.time_to_band_s), [0.4, 0.3], rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(m.print_position_error_rad), [-0.01, 0.01], rtol=0)
    np.testing.assert_allclose(np.asarray(m.print_deviation_rad), [0.02, 0.0225], rtol=1e-12)


# --- profile_metrics on a hand-made trace -------------------------------------------------


def test_profile_metrics_on_a_hand_made_trace():
    theta = np.arange(1.0, 21.0)  # Δθ = 1 rad, pulses 1 … 20
    e = np.array([0.1, 0.1, 0.1, 0.1,            # hold before ramp 1 (θ < 5)
                  0.1, 0.3, 0.5, 0.4,            # ramp 1, θ ∈ [5, 8]
                  0.3, 0.2, 0.21, 0.2, 0.2,      # hold after it, θ ∈ (8, 14)
                  0.2, -0.1, 0.0,                # ramp 2, θ ∈ [14, 16]
                  0.05, 0.0, 0.0, 0.0])          # hold after it
    result = SimpleNamespace(trace=SimpleNamespace(theta_rad=theta, t_s=0.01 * theta,
                                                   position_error_rad=e))
    profile = SimpleNamespace(speeds_rad_s=np.array([100.0, 200.0, 300.0]),
                              ramp_start_rad=np.array([5.0, 14.0]),
                              ramp_length_rad=np.array([3.0, 2.0]))
    df = profile_metrics(result, profile)
    assert list(df["ramp"]) == [1, 2] and list(df["to_speed_rad_s"]) == [200.0, 300.0]
    r1, r2 = df.iloc[0], df.iloc[1]
    assert r1.hold_error_rad == pytest.approx(0.1, rel=1e-14)
    assert r1.ramp_deviation_rad == pytest.approx(0.4, rel=1e-14)   # 0.5 − 0.1
    assert r1.peak_error_rad == 0.5
    assert r1.steady_error_rad == 0.2                               # last quarter: θ = 13
    # peak |e − 0.2| = 0.3 → band 0.03: θ = 9 (0.1 off) outside, θ = 10 … 13 inside
    assert r1.settling_pulses == 1 and r1.settling_time_s == pytest.approx(0.01, rel=1e-12)
    hold2 = np.mean([0.4, 0.3, 0.2, 0.21, 0.2, 0.2])                 # θ ∈ [8, 14)
    assert r2.hold_error_rad == pytest.approx(hold2, rel=1e-14)
    assert r2.ramp_deviation_rad == pytest.approx(0.1 + hold2, rel=1e-14)
    assert r2.peak_error_rad == 0.2 and r2.steady_error_rad == 0.0
    assert r2.settling_pulses == 1                                  # 0.05 > 10 % of 0.2
