"""Encoder imperfections in the spatial loop: slot errors and time-stamp quantisation (issue 6)."""

import math

import numpy as np
import pytest

import edcjax


def _scenario(ppr, load_only=False):
    sheets = [] if load_only else [dict(pages_per_min=80, torque_Nm=2e-3, nip_length_rad=150.0,
                                       entry_width_rad=6.3, exit_width_rad=6.3, first_sheet_rad=20.0)]
    d = edcjax.Disturbance.build(load_Nm=1e-3, sheets=sheets, speed_rad_s=388.0)
    return edcjax.Scenario.build(speed_rad_s=388.0, disturbance=d, ppr=ppr)


def test_one_ppr_slot_error_is_invisible_twelve_ppr_is_not():
    """The paper's argument for 1 PPR: the same slot every revolution → constant offset.

    With 12 PPR the slot errors show as a ±ε ripple in the *measured* position error (the
    encoder's view) and the controller reacts to it, which perturbs the *true* position;
    with 1 PPR both are unchanged to rounding. Load-only scenario, 2 mrad rms slot errors.
    """
    rng = np.random.default_rng(0)
    out = {}
    for ppr in (1, 12):
        sc = _scenario(ppr, load_only=True)
        n = 300 * ppr
        kw = dict(n_pulses=n, settle_pulses=n // 3, substeps=max(2, 16 // ppr))
        clean = edcjax.simulate(sc, **kw)
        dirty = edcjax.simulate(sc, slot_errors_rad=rng.normal(0.0, 2e-3, size=ppr), **kw)

        def measured_deviation(res):
            e = -388.0 * np.asarray(res.trace.time_error_s)[n // 3:]
            return np.max(np.abs(e - e.mean()))

        out[ppr] = dict(true=(float(clean.summary.deviation_rad), float(dirty.summary.deviation_rad)),
                        measured=(measured_deviation(clean), measured_deviation(dirty)))
    (c1, d1), (m1c, m1d) = out[1]["true"], out[1]["measured"]
    assert abs(d1 - c1) < 1e-12 and abs(m1d - m1c) < 1e-12, out
    (c12, d12), (m12c, m12d) = out[12]["true"], out[12]["measured"]
    assert m12d > m12c + 1e-3, out  # the encoder's view: a ±ε ripple
    assert abs(d12 - c12) > 1e-7, out  # the controller chases it: the true position moves


def test_slot_errors_move_the_pulse_angles_exactly():
    """Open loop (H = 0): the pulse times are those of the true, uneven pulse angles."""
    ppr = 4
    eps = np.array([0.0, 0.01, -0.02, 0.005])
    sc = edcjax.Scenario.build(speed_rad_s=300.0, ppr=ppr,
                               controller=edcjax.DiscreteTF.from_polynomials([0.0], [1.0]))
    res = edcjax.simulate(sc, n_pulses=40, substeps=4, slot_errors_rad=eps)
    # With H = 0 and K_ff exact, ω stays at ω_r: t_k = θ_true,k / ω_r.
    k = np.arange(1, 41)
    theta_true = k * 2 * math.pi / ppr + eps[k % ppr] - eps[0]
    np.testing.assert_allclose(np.asarray(res.trace.t_s), theta_true / 300.0, rtol=0, atol=1e-12)
    # the true position error removes the slot offset: zero here
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), 0.0, atol=1e-9)


def test_per_scenario_encoders_in_a_batch():
    scs = [_scenario(12, load_only=True) for _ in range(3)]
    eps = np.random.default_rng(1).normal(0, 2e-3, size=(3, 12))
    batch = edcjax.simulate(edcjax.stack(scs), n_pulses=240, settle_pulses=60, trace=False, slot_errors_rad=eps)
    for i in range(3):
        alone = edcjax.simulate(scs[i], n_pulses=240, settle_pulses=60, trace=False, slot_errors_rad=eps[i])
        assert float(alone.summary.deviation_rad) == pytest.approx(float(batch.summary.deviation_rad[i]), rel=1e-12)


def test_timer_quantisation_adds_deviation_and_zero_resolution_is_exact():
    sc = _scenario(1, load_only=True)
    kw = dict(n_pulses=300, settle_pulses=100, trace=False)
    exact = edcjax.simulate(sc, **kw)
    fine = edcjax.simulate(sc, timer_resolution_s=1e-9, **kw)
    coarse = edcjax.simulate(sc, timer_resolution_s=1e-4, **kw)
    assert abs(float(fine.summary.deviation_rad) - float(exact.summary.deviation_rad)) < 1e-6
    assert float(coarse.summary.deviation_rad) > float(exact.summary.deviation_rad) + 1e-3


def test_bad_encoder_arguments():
    sc = _scenario(12, load_only=True)
    with pytest.raises(ValueError, match="slot_errors_rad must have shape"):
        edcjax.simulate(sc, n_pulses=10, slot_errors_rad=np.zeros(5))
    with pytest.raises(ValueError, match="half a pulse distance"):
        edcjax.simulate(sc, n_pulses=10, slot_errors_rad=np.full(12, 0.3))
    with pytest.raises(ValueError, match="timer_resolution_s"):
        edcjax.simulate(sc, n_pulses=10, timer_resolution_s=-1.0)


def test_per_scenario_slot_errors_must_match_the_batch():
    import numpy as np
    import pytest

    import edcjax

    one = edcjax.Scenario.build(speed_rad_s=388.0, ppr=4)
    batch = edcjax.stack([one, one, one])
    with pytest.raises(ValueError, match="needs a batch of 2 scenarios, got 3"):
        edcjax.simulate(batch, n_pulses=8, slot_errors_rad=np.zeros((2, 4)))
    with pytest.raises(ValueError, match="got one unbatched scenario"):
        edcjax.simulate(one, n_pulses=8, slot_errors_rad=np.zeros((1, 4)))
