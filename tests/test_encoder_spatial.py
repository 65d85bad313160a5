"""Encoder imperfections in the spatial loop: slot errors and time-stamp quantisation (issue 6)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import Encoder, EventDriven, SaveAt, Window


def _scenario(ppr, load_only=False):
    sheets = [] if load_only else [dict(pages_per_min=80, torque_Nm=2e-3, nip_length_rad=150.0,
                                       entry_width_rad=6.3, exit_width_rad=6.3, first_sheet_rad=20.0)]
    d = edcjax.Disturbance.build(load_Nm=1e-3, sheets=sheets, speed_rad_s=388.0)
    return edcjax.Scenario.build(speed_rad_s=388.0, disturbance=d, ppr=ppr)


def _with_encoder(sc, **encoder):
    """``sc`` with its encoder replaced (same PPR): slot errors, timer resolution."""
    return sc.replace(encoder=Encoder(sc.ppr, **{k: jnp.asarray(v) for k, v in encoder.items()}))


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
        loop, window = EventDriven(substeps=max(2, 16 // ppr)), Window.of(n, n // 3)
        clean = edcjax.simulate(sc, loop, window)
        dirty = edcjax.simulate(_with_encoder(sc, slot_errors_rad=rng.normal(0.0, 2e-3, size=ppr)),
                                loop, window)

        def measured_deviation(res, n=n):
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
    res = edcjax.simulate(_with_encoder(sc, slot_errors_rad=eps), EventDriven(substeps=4),
                          Window.of(40))
    # With H = 0 and K_ff exact, ω stays at ω_r: t_k = θ_true,k / ω_r.
    k = np.arange(1, 41)
    theta_true = k * 2 * math.pi / ppr + eps[k % ppr] - eps[0]
    np.testing.assert_allclose(np.asarray(res.trace.t_s), theta_true / 300.0, rtol=0, atol=1e-12)
    # the true position error removes the slot offset: zero here
    np.testing.assert_allclose(np.asarray(res.trace.position_error_rad), 0.0, atol=1e-9)


def test_per_scenario_encoders_in_a_batch():
    scs = [_scenario(12, load_only=True) for _ in range(3)]
    eps = np.random.default_rng(1).normal(0, 2e-3, size=(3, 12))
    scs = [_with_encoder(sc, slot_errors_rad=e) for sc, e in zip(scs, eps)]  # one encoder each
    kw = dict(loop=EventDriven(), window=Window.of(240, 60), saveat=SaveAt(trace=False))
    batch = edcjax.simulate(edcjax.stack(scs), **kw)
    for i in range(3):
        alone = edcjax.simulate(scs[i], **kw)
        assert float(alone.summary.deviation_rad) == pytest.approx(float(batch.summary.deviation_rad[i]), rel=1e-12)


def test_timer_quantisation_adds_deviation_and_zero_resolution_is_exact():
    sc = _scenario(1, load_only=True)
    kw = dict(loop=EventDriven(), window=Window.of(300, 100), saveat=SaveAt(trace=False))
    exact = edcjax.simulate(sc, **kw)
    fine = edcjax.simulate(_with_encoder(sc, timer_resolution_s=1e-9), **kw)
    coarse = edcjax.simulate(_with_encoder(sc, timer_resolution_s=1e-4), **kw)
    assert abs(float(fine.summary.deviation_rad) - float(exact.summary.deviation_rad)) < 1e-6
    assert float(coarse.summary.deviation_rad) > float(exact.summary.deviation_rad) + 1e-3


def test_bad_encoder_arguments():
    # The checks moved from simulate(...) to the Encoder constructor.
    with pytest.raises(ValueError, match=r"encoder.slot_errors_rad must have shape \(12,\)"):
        Encoder(12, slot_errors_rad=jnp.zeros(5))
    with pytest.raises(ValueError, match="encoder.slot_errors_rad must be finite and smaller than "
                                         "half a pulse distance"):
        Encoder(12, slot_errors_rad=jnp.full(12, 0.3))
    with pytest.raises(ValueError, match="encoder.timer_resolution_s must be >= 0"):
        Encoder(12, timer_resolution_s=jnp.asarray(-1.0))
    with pytest.raises(ValueError, match="encoder.slot_errors_rad must have shape"):
        edcjax.Scenario.build(speed_rad_s=388.0, ppr=12, slot_errors_rad=np.zeros(5))


def test_per_scenario_slot_errors_must_match_the_batch():
    import pytest

    import edcjax

    one = edcjax.Scenario.build(speed_rad_s=388.0, ppr=4)
    batch = edcjax.stack([one, one, one])
    loop, window = EventDriven(), Window.of(8)
    # Per-scenario slot errors are a leaf with a leading batch axis; one of 2 rows in a batch
    # of 3 is refused by simulate, naming the leaf and both sizes.
    with pytest.raises(ValueError, match=r"scenario.encoder.slot_errors_rad has shape \(2, 4\), "
                                         r"but the batch has 3 scenarios"):
        edcjax.simulate(batch.replace(encoder=Encoder(4, slot_errors_rad=jnp.zeros((2, 4)))),
                        loop, window)
    # A batch of slot errors in one unbatched scenario is refused too.
    with pytest.raises(ValueError, match=r"encoder.slot_errors_rad must have shape \(4,\) "
                                         r"\(one per slot\) for one scenario, got \(1, 4\)"):
        edcjax.simulate(one.replace(encoder=Encoder(4, slot_errors_rad=jnp.zeros((1, 4)))),
                        loop, window)
