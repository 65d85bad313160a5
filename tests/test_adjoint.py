"""The hand-written discrete adjoint (edcjax.adjoint) against JAX's own reverse mode.

Both are exact derivatives of the same discrete map (the RK4 chain of one pulse, and the
scan of pulses), so they may differ only by rounding. The tolerance, 1e-9 relative to the
largest entry of each gradient leaf, leaves room for float64 rounding summed over a few
hundred stages (measured: below 3e-13); a wrong term in the adjoint gives an error of
order one.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from edcjax import Actuator, Disturbance, Encoder, EventDriven, Scenario, Window, simulate
from edcjax.adjoint import rk4_pulse, rk4_pulse_adjoint

RTOL = 1e-9


def _batch(n=3, seed=0):
    rng = np.random.default_rng(seed)
    scs = []
    for _ in range(n):
        speed = float(rng.uniform(250, 450))
        d = Disturbance.build(
            load_Nm=float(rng.uniform(0, 2e-3)),
            sines=[dict(amplitude_Nm=float(rng.uniform(0, 1e-3)), freq_rad_per_rad=8e-3,
                        phase_rad=float(rng.uniform(0, 6)))],
            sheets=[dict(pages_per_min=80, torque_Nm=float(rng.uniform(1e-3, 3e-3)),
                         nip_length_rad=20.0, entry_width_rad=6.3, exit_width_rad=6.3,
                         first_sheet_rad=float(rng.uniform(0, 30)))],
            speed_rad_s=speed)
        scs.append(Scenario.build(speed_rad_s=speed, disturbance=d,
                                  initial_speed_rad_s=speed * float(rng.uniform(0.97, 1.03))))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scs)


def _assert_same_gradients(g1, g2):
    leaves1 = jax.tree_util.tree_leaves_with_path(g1)
    leaves2 = jax.tree_util.tree_leaves(g2)
    assert len(leaves1) == len(leaves2)
    checked = 0
    for (path, a), b in zip(leaves1, leaves2):
        a, b = np.asarray(a), np.asarray(b)
        if not np.issubdtype(a.dtype, np.floating) or a.size == 0:
            continue
        scale = np.max(np.abs(a))
        assert np.all(np.isfinite(b)), jax.tree_util.keystr(path)
        assert np.max(np.abs(a - b)) <= RTOL * scale + 1e-300, (
            jax.tree_util.keystr(path), float(np.max(np.abs(a - b))), float(scale))
        checked += scale > 0
    assert checked >= 10  # motor, controller, disturbance and speed leaves all carry a gradient


def _loss(substep_unroll=None):
    def loss(batch, adjoint):
        res = simulate(batch, EventDriven(substeps=3, substep_unroll=substep_unroll),
                       Window.of(60, 10), adjoint=adjoint)
        e = res.trace.position_error_rad
        return jnp.sum((e - jnp.mean(e, axis=1, keepdims=True)) ** 2) + 1e-3 * jnp.sum(res.trace.omega_rad_s)
    return loss


class _GridOnly(eqx.Module):
    """A disturbance without ``stream``: simulate evaluates it on the stored θ grid."""

    inner: Disturbance

    def torque_Nm(self, theta):
        return self.inner.torque_Nm(theta)

    def torque_on_grid_Nm(self, start, offsets):
        return self.inner.torque_on_grid_Nm(start, offsets)


def _path_loss(path, substep_unroll=None):
    """(parameters, loss(parameters, adjoint)) for one path of the spatial loop."""
    batch = _batch()
    n = batch.batch_shape[0]
    if path == "grid":
        batch = eqx.tree_at(lambda s: s.disturbance, batch, _GridOnly(batch.disturbance))
    if path == "slots":
        # 1 PPR: a constant offset, drops out (one encoder per scenario: a batched leaf).
        batch = batch.replace(encoder=Encoder(1, slot_errors_rad=jnp.zeros((n, 1))))
    if path == "delay":
        # the split point depends on the state: h is differentiated
        batch = batch.replace(actuator=Actuator(delay_s=jnp.full((n,), 2e-3)))
    loss = _loss(substep_unroll)
    if path in ("slots", "delay"):
        # Held fixed, as in 0.1 (where they were keywords of simulate, not leaves): the slot
        # errors (at 1 PPR their exact gradient is 0, and both modes give rounding noise of
        # 1e-16 that a relative tolerance cannot judge) and, with the delay, the reference
        # speed (the two decide whether the delay fits in a pulse period). Every other leaf
        # is differentiated, the delay included.
        if path == "slots":
            def parts(s):
                return s.plant, s.controller, s.disturbance, s.reference
        else:
            def parts(s):
                return s.plant, s.controller, s.actuator, s.disturbance
        full, whole = loss, batch

        def loss(p, adjoint):
            return full(eqx.tree_at(parts, whole, p), adjoint)
        batch = parts(whole)
    return batch, loss


@pytest.mark.parametrize("path", ["stream", "grid", "slots", "delay"])
def test_discrete_adjoint_equals_jax_reverse_mode_for_every_leaf(path):
    batch, loss = _path_loss(path)
    v1, g1 = jax.value_and_grad(loss)(batch, "checkpoint")
    v2, g2 = jax.value_and_grad(loss)(batch, "discrete")
    assert float(v1) == float(v2)  # the forward values are the same computation
    _assert_same_gradients(g1, g2)


@pytest.mark.parametrize("path", ["stream", "grid", "slots", "delay"])
def test_discrete_adjoint_on_the_looped_substeps(path):
    """Above SUBSTEP_UNROLL sub-steps (the delay path: always) a pulse is an inner scan
    (edcjax.adjoint.rk4_pulse_loop) whose iterations carry the hand-written adjoint of one
    sub-step. Both forms are forced here at S = 3 (``substep_unroll``): the looped discrete
    gradient equals JAX's reverse mode through the unrolled pulse, leaf for leaf; for the
    stream path also JAX's reverse mode through the loop."""
    batch, loss_unrolled = _path_loss(path, substep_unroll=64)
    _, loss_looped = _path_loss(path, substep_unroll=0)
    v1, g1 = jax.value_and_grad(loss_unrolled)(batch, "checkpoint")
    v2, g2 = jax.value_and_grad(loss_looped)(batch, "discrete")
    np.testing.assert_allclose(float(v2), float(v1), rtol=1e-12)
    _assert_same_gradients(g1, g2)
    if path == "stream":
        v3, g3 = jax.value_and_grad(loss_looped)(batch, "checkpoint")
        assert float(v3) == float(v2)
        _assert_same_gradients(g1, g3)


def test_pulse_map_vjp_with_the_speed_floor_active():
    """The adjoint of one pulse map on its own, with stages below the stall floor (where
    1/max(ω, floor) has no ω derivative but a floor derivative)."""
    rng = np.random.default_rng(3)
    S = 2
    args = (jnp.asarray(-60.0), jnp.asarray(0.5), tuple(jnp.asarray(x) for x in rng.normal(0, 5, 2 * S + 1)),
            jnp.asarray(100.0), jnp.asarray(45.0), jnp.asarray(0.3), jnp.asarray(0.2))
    out1, vjp1 = jax.vjp(rk4_pulse, *args)
    out2, vjp2 = jax.vjp(rk4_pulse_adjoint, *args)
    assert [float(o) for o in out1] == [float(o) for o in out2]
    for ct in ((1.0, 0.0), (0.0, 1.0), (0.7, -2.0)):
        cts = tuple(jnp.asarray(c) for c in ct)
        g1, g2 = vjp1(cts), vjp2(cts)
        _ = [np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-12)
             for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2))]
    # the floor was active for some stage (otherwise this test would not test it)
    assert float(jax.grad(lambda f: rk4_pulse(*args[:4], f, *args[5:])[0])(args[4])) != 0.0


def test_adjoint_argument_is_checked_and_forward_mode_needs_checkpoint():
    sc = Scenario.build(speed_rad_s=388.0)
    with pytest.raises(ValueError, match="adjoint must be one of"):
        simulate(sc, EventDriven(), Window.of(10), adjoint="backsolve")

    def f(speed, adjoint):
        s = eqx.tree_at(lambda q: q.reference.speed_rad_s, sc, speed)
        return simulate(s, EventDriven(), Window.of(10),
                        adjoint=adjoint).summary.mean_position_error_rad

    x = jnp.asarray(388.0)
    jax.jvp(lambda v: f(v, "checkpoint"), (x,), (jnp.asarray(1.0),))  # forward mode works
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda v: f(v, "discrete"), (x,), (jnp.asarray(1.0),))


def test_discrete_adjoint_in_float32():
    """The float32 path: the cotangents keep the leaves' dtype, and the two reverse modes
    agree to float32 rounding (1e-3 relative: a few hundred stages of 6e-8 each, through
    a loss that subtracts the window mean)."""
    batch = _batch(n=2, seed=5).astype(jnp.float32)
    loss = _loss()
    g1 = jax.grad(loss)(batch, "checkpoint")
    g2 = jax.grad(loss)(batch, "discrete")
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating) and a.size:
            assert b.dtype == np.float32
            assert np.max(np.abs(a - b)) <= 1e-3 * np.max(np.abs(a)) + 1e-30
