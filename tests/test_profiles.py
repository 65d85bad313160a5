"""Speed profiles ω_r(θ) (docs/startup.md §1): edcjax.profiles.SpeedProfile and the Scenario
that carries one.

- t_r(θ) = ∫dθ/ω_r against scipy.integrate.quad (1e-12 relative), for trapezoids, S-curves
  and a ramp from standstill; the inverse θ_r(t) and the per-pulse inverse angle_advance_rad.
- dω_r/dθ against jax.grad of speed_at and finite differences; a_r = ω_r dω_r/dθ; the
  S-curve's acceleration is continuous (zero at the ramp ends), the trapezoid's jumps.
- float32: the per-pulse advances of a 10⁵-pulse profile carry no bias (their sum is the
  float64 t_r to 1e-6 relative).
- jax.grad finite in every leaf (also from standstill) and equal to finite differences.
- The constructors (ramp by angle or duration, print modes with holds in seconds), the
  one-line checks, and Scenario/stack/Window with a profile.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

from edcjax import ConstantSpeed, EventDriven, Scenario, SpeedProfile, TimeDriven, Window, stack

jax.config.update("jax_enable_x64", True)

SHAPES = ("linear", "s_curve")


@functools.cache
def _jitted(name):
    if name == "time_advance_s":
        return jax.jit(lambda q, a, b, panels=1: q.time_advance_s(a, b, panels=panels),
                       static_argnames=("panels",))
    return jax.jit(lambda q, *args: getattr(q, name)(*args))


class _Jit:
    """J.method(profile, *args): the profile's method, compiled once per profile structure
    and argument shape (eagerly, every primitive compiles on first use: seconds per test)."""

    def __getattr__(self, name):
        return _jitted(name)


J = _Jit()


def modes(shape="linear"):
    """Print modes 200 → 388 → 500 rad/s (the speed-profile kind's example)."""
    return SpeedProfile.print_modes([200.0, 388.0, 500.0], hold_s=[0.2, 0.1], ramp_s=[0.1, 0.15],
                                    shape=shape)


def quad_time(p, lo, hi):
    """∫_lo^hi dθ/ω_r(θ) by adaptive quadrature (scipy), split at the piece boundaries."""
    cuts = np.r_[np.asarray(p.ramp_start_rad), np.asarray(p.ramp_start_rad + p.ramp_length_rad)]
    pts = sorted({lo, hi, *[c for c in cuts if lo < c < hi]})
    return sum(quad(lambda th: 1.0 / float(J.speed_at(p, th)), a, b, epsabs=0.0, epsrel=1e-13,
                    limit=200)[0] for a, b in zip(pts[:-1], pts[1:]))


# --- t_r against quadrature --------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
def test_time_at_matches_quadrature(shape):
    p = modes(shape)
    a, e = np.asarray(p.ramp_start_rad), np.asarray(p.ramp_start_rad + p.ramp_length_rad)
    # Points in every piece: hold 0, mid-ramp 1, hold 1, mid-ramp 2, far into hold 2.
    for th in [10.0, 0.5 * (a[0] + e[0]), 0.5 * (e[0] + a[1]), a[1] + 0.3 * (e[1] - a[1]), 2000.0]:
        ref = quad_time(p, 0.0, th)
        # 1e-12: quad's own tolerance is 1e-13; the closed forms and 16×8-node Gauss–Legendre
        # are exact to a few ulp.
        assert float(J.time_at(p, th)) == pytest.approx(ref, rel=1e-12), th


@pytest.mark.parametrize("shape", SHAPES)
def test_pulse_advances_match_quadrature(shape):
    """time_advance_s over pulse-length pieces (the loop's use: one panel of 8 nodes),
    including pieces that straddle a ramp's start and end, and a backwards one."""
    p = modes(shape)
    a, e = np.asarray(p.ramp_start_rad), np.asarray(p.ramp_start_rad + p.ramp_length_rad)
    dth = 2 * math.pi
    for th in [a[0] - 1.0, a[0] + 3.0, 0.5 * (a[0] + e[0]), e[0] - 2.0, a[1] + 7.0, e[1] - 0.5]:
        ref = quad_time(p, th, th + dth)
        assert float(J.time_advance_s(p, th, th + dth)) == pytest.approx(ref, rel=1e-12), th
        assert float(J.time_advance_s(p, th + dth, th)) == pytest.approx(-ref, rel=1e-12), th


def test_ramp_from_standstill_is_exact_and_finite():
    """ω_0 = 0: t_r(θ) = √(2θ/α) on the first ramp (constant acceleration from rest),
    and the mean-speed form 2θ/(0 + ω_r) is finite at θ → 0."""
    p = SpeedProfile.ramp(0.0, 388.0, duration_s=0.5)
    alpha = 388.0 / 0.5
    assert float(p.ramp_length_rad[0]) == pytest.approx(388.0 * 0.5 / 2, rel=1e-15)
    for th in [1e-9, 0.01, 1.0, 50.0, 97.0]:
        assert float(J.time_at(p, th)) == pytest.approx(math.sqrt(2 * th / alpha), rel=1e-13)
    assert float(J.time_at(p, 0.0)) == 0.0
    assert float(J.speed_at(p, 0.0)) == 0.0
    assert float(J.acceleration_at(p, 0.0)) == pytest.approx(alpha, rel=1e-14)
    # quad with the integrable 1/√θ end point singularity, as a cross-check of the closed form
    assert float(J.time_at(p, 50.0)) == pytest.approx(quad_time(p, 0.0, 50.0), rel=1e-10)


def test_constant_profile_equals_constant_speed():
    """m = 0: the same arithmetic as ConstantSpeed ((θ_to − θ_from)/ω; the empty ramp sum
    adds 0.0), so the 0.4 numbers carry over: bit for bit per scalar call; XLA's vectorised
    division may differ by 1 ulp between array shapes, hence 4e-16 for the arrays."""
    p, c = SpeedProfile.constant(388.0), ConstantSpeed(jnp.asarray(388.0))
    for a, b in [(0.0, 900.0), (900.0, 906.283), (1e4, 1e4 + 2 * math.pi)]:
        assert float(p.time_advance_s(a, b)) == float(c.time_advance_s(a, b))
        assert float(p.time_at(b)) == float(c.time_at(b))
    th = jnp.linspace(0.0, 1e4, 101)
    np.testing.assert_allclose(p.time_advance_s(th[:-1], th[1:]), c.time_advance_s(th[:-1], th[1:]),
                               rtol=4e-16, atol=0)
    np.testing.assert_allclose(p.time_at(th), c.time_at(th), rtol=4e-16, atol=0)
    np.testing.assert_array_equal(p.speed_at(th), c.speed_at(th))
    np.testing.assert_array_equal(p.acceleration_at(th), 0.0)
    assert p.n_ramps == 0 and float(p.speed_rad_s) == 388.0


# --- the inverse -------------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
def test_angle_at_inverts_time_at(shape):
    p = modes(shape)
    th = jnp.linspace(0.0, 400.0, 97)
    # 1e-12 rad on angles up to 400 rad: closed forms, and 12 Newton steps on S-curves.
    np.testing.assert_allclose(J.angle_at(p, J.time_at(p, th)), th, rtol=0, atol=1e-12)
    t = jnp.linspace(0.0, 0.8, 61)
    np.testing.assert_allclose(J.time_at(p, J.angle_at(p, t)), t, rtol=0, atol=1e-15)


@pytest.mark.parametrize("shape", SHAPES)
def test_angle_advance_is_the_local_inverse(shape):
    """angle_advance_rad(θ, δt) = θ_r(t_r(θ) + δt) − θ for position-error-sized δt of both
    signs, in holds, in ramps and across ramp ends; and time_advance_s(θ, θ + s) = δt."""
    p = modes(shape)
    a, e = np.asarray(p.ramp_start_rad), np.asarray(p.ramp_start_rad + p.ramp_length_rad)
    th = jnp.asarray([5.0, a[0] - 0.01, a[0] + 2.0, 0.5 * (a[0] + e[0]), e[0] - 0.02, a[1] + 30.0])
    for dt in [1e-5, -1e-5, 3e-4, -3e-4]:
        s = J.angle_advance_rad(p, th, dt)
        # 2e-15 s: θ + s rounds to ulp(θ ≤ 400 rad) ≈ 6e-14 rad, i.e. 3e-16 s at ω ≥ 200 rad/s
        np.testing.assert_allclose(J.time_advance_s(p, th, th + s), dt, rtol=0, atol=2e-15)
        np.testing.assert_allclose(s, J.angle_at(p, J.time_at(p, th) + dt) - th, rtol=1e-9, atol=1e-12)


def test_angle_advance_from_standstill():
    p = SpeedProfile.ramp(0.0, 388.0, duration_s=0.5)
    alpha = 388.0 / 0.5
    for dt in [1e-4, 1e-2, 0.3]:
        assert float(J.angle_advance_rad(p, 0.0, dt)) == pytest.approx(0.5 * alpha * dt * dt, rel=1e-13)
        assert float(J.angle_at(p, dt)) == pytest.approx(0.5 * alpha * dt * dt, rel=1e-13)


# --- derivatives of ω_r ------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
def test_dspeed_dtheta_and_acceleration(shape):
    p = modes(shape)
    a, e = np.asarray(p.ramp_start_rad), np.asarray(p.ramp_start_rad + p.ramp_length_rad)
    th = np.r_[np.linspace(a[0] + 0.1, e[0] - 0.1, 7), np.linspace(a[1] + 0.1, e[1] - 0.1, 7),
               5.0, 0.5 * (e[0] + a[1]), e[1] + 10.0]
    d = J.dspeed_dtheta_at(p, jnp.asarray(th))
    g = jax.vmap(jax.grad(p.speed_at))(jnp.asarray(th))
    np.testing.assert_allclose(d, g, rtol=1e-12, atol=1e-15)
    h = 1e-5  # central differences: O(h²) truncation ≈ 1e-10 relative; rounding
    fd = (J.speed_at(p, th + h) - J.speed_at(p, th - h)) / (2 * h)  # ulp(500)/2h ≈ 3e-9 absolute
    np.testing.assert_allclose(d, fd, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(J.acceleration_at(p, th), J.speed_at(p, th) * d, rtol=1e-13, atol=1e-12)


def test_trapezoid_acceleration_is_constant_in_time():
    p = modes("linear")
    a, e = np.asarray(p.ramp_start_rad), np.asarray(p.ramp_start_rad + p.ramp_length_rad)
    th = jnp.linspace(a[0], e[0], 50, endpoint=False)
    alpha = (388.0**2 - 200.0**2) / (2 * (e[0] - a[0]))
    np.testing.assert_allclose(J.acceleration_at(p, th), alpha, rtol=1e-13)
    assert alpha == pytest.approx((388.0 - 200.0) / 0.1, rel=1e-12)  # Δω / T of the ramp
    np.testing.assert_allclose(p.ramp_accelerations_rad_s2, [alpha, (500.0 - 388.0) / 0.15],
                               rtol=1e-12)


def test_s_curve_acceleration_is_continuous():
    """S(x) = 3x² − 2x³: a_r rises from 0 and falls back to 0 (continuous at the ramp ends,
    where the trapezoid's jumps), its peak is 1.5× the trapezoid's for the same angle."""
    p, q = modes("s_curve"), modes("linear")
    for prof in (p, q):
        a = np.asarray(prof.ramp_start_rad)
        e = a + np.asarray(prof.ramp_length_rad)
        eps = 1e-7
        jumps = [abs(float(J.acceleration_at(prof, b + eps) - J.acceleration_at(prof, b - eps)))
                 for b in (*a, *e)]
        if prof is p:
            assert max(jumps) < 1e-2  # a_r = O(x): 6 Δ(ω²) x/Θ ≈ 1e-3 at x = 1e-7/Θ
        else:
            assert min(jumps) > 1e2  # α ≈ 1880 and 747 rad/s²
    a, L = float(p.ramp_start_rad[0]), float(p.ramp_length_rad[0])
    th = jnp.linspace(a, a + L, 2001)
    peak = float(jnp.max(J.acceleration_at(p, th)))
    assert peak == pytest.approx(1.5 * (388.0**2 - 200.0**2) / (2 * L), rel=1e-6)
    # the jerk ω da/dθ is bounded: finite differences of a_r stay finite across the ramp
    jerk = np.asarray(J.speed_at(p, th[1:]) * jnp.diff(J.acceleration_at(p, th)) / jnp.diff(th))
    assert np.all(np.isfinite(jerk))


# --- float32: no drift -------------------------------------------------------------------
def test_float32_pulse_advances_do_not_drift():
    """10⁵ pulses (1 PPR, θ up to 6.3e5 rad, ≈ 1500 s) over holds, a trapezoid and an
    S-curve-free stretch: the float32 per-pulse advances (pulse angles rounded to float32, as
    a float32 loop has them) summed equal the float64 t_r(θ_N) of the same profile to 1e-6
    relative, and each advance is within 1e-5 relative of its float64 value. A difference of
    absolute float32 times t_r(θ_(k+1)) − t_r(θ_k) would err by ulp(1500 s)/16 ms ≈ 1e-2 per
    pulse."""
    for shape in SHAPES:
        p64 = SpeedProfile.print_modes([200.0, 388.0, 500.0], hold_s=[300.0, 300.0],
                                       ramp_s=[400.0, 300.0], shape=shape)
        p32 = jax.tree.map(lambda x: x.astype(jnp.float32), p64)
        p64 = jax.tree.map(lambda x: x.astype(jnp.float64), p32)  # the same profile, in float64
        n = 100_000
        theta = (np.arange(n + 1) * (2 * np.pi)).astype(np.float32)
        adv32 = np.asarray(J.time_advance_s(p32, jnp.asarray(theta[:-1]), jnp.asarray(theta[1:])))
        assert adv32.dtype == np.float32
        adv64 = np.asarray(J.time_advance_s(p64, jnp.asarray(theta[:-1], jnp.float64),
                                              jnp.asarray(theta[1:], jnp.float64)))
        t64 = float(J.time_at(p64, jnp.asarray(theta[-1], jnp.float64)))
        assert t64 > 1000.0
        # 1e-6: each advance rounds at ~1e-7 relative without a sign bias; the pulse angles
        # are exact float32 values for both, so the sum telescopes.
        assert abs(adv32.astype(np.float64).sum() - t64) < 1e-6 * t64, shape
        np.testing.assert_allclose(adv32, adv64, rtol=1e-5)
        assert abs(adv64.sum() - t64) < 1e-12 * t64  # float64: the advances add up to t_r


# --- gradients ---------------------------------------------------------------------------
def _fd_grad(f, p, field, i, h):
    x = np.asarray(getattr(p, field), dtype=float)
    up, dn = x.copy(), x.copy()
    up[i] += h
    dn[i] -= h
    return (f(p.replace(**{field: jnp.asarray(up)})) - f(p.replace(**{field: jnp.asarray(dn)}))) / (2 * h)


@pytest.mark.parametrize("shape", SHAPES)
def test_gradients_finite_and_match_finite_differences(shape):
    p = modes(shape).replace(acceleration_gain_V_s2_per_rad=jnp.asarray(6.5e-3))
    th = 0.5 * float(p.ramp_start_rad[1] + p.ramp_start_rad[1] + p.ramp_length_rad[1])
    names = ["time_at", "time_advance", "angle_at", "angle_advance", "feedforward", "dspeed"]

    def values(q):  # one vector function: one compile for the values, one for the Jacobian
        return jnp.stack([q.time_at(th), q.time_advance_s(th, th + 2 * math.pi), q.angle_at(0.45),
                          q.angle_advance_rad(th, 2e-4), q.feedforward_V(th, 0.029),
                          q.dspeed_dtheta_at(th)])

    f, jac = jax.jit(values), jax.jit(jax.jacrev(values))(p)
    f0 = np.asarray(f(p))
    assert np.isfinite(np.asarray(jac.acceleration_gain_V_s2_per_rad)).all()
    for field in ("speeds_rad_s", "ramp_start_rad", "ramp_length_rad"):
        jv = np.asarray(getattr(jac, field))  # (6, n)
        assert np.all(np.isfinite(jv)), field
        for i in range(jv.shape[1]):
            h = 1e-4 * max(1.0, abs(float(np.asarray(getattr(p, field))[i])))
            fd = np.asarray(_fd_grad(f, p, field, i, h))
            # central differences, h = 1e-4 relative: O(h²) truncation ≈ 1e-8, rounding 1e-12
            for k, name in enumerate(names):
                assert jv[k, i] == pytest.approx(fd[k], rel=1e-5, abs=1e-9 * max(1.0, abs(f0[k]))), (
                    name, field, i)


def test_gradients_finite_from_standstill():
    """ω_0 = 0: time_advance from θ = 0, the inverse near t = 0, the feed-forward at θ = 0
    (u = K_a a_r(0) before the first pulse) have finite gradients in every leaf (the safe
    square root); those of the first pulse's advance match finite differences."""
    p = SpeedProfile.ramp(0.0, 388.0, duration_s=0.5, acceleration_gain_V_s2_per_rad=6.5e-3)

    def values(q):
        return jnp.stack([q.time_advance_s(0.0, 2 * math.pi), q.time_at(0.0), q.angle_at(0.05),
                          q.angle_advance_rad(0.0, 1e-3), q.feedforward_V(0.0, 0.029),
                          q.speed_at(0.0)])

    jac = jax.jit(jax.jacrev(values))(p)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(jac))
    f = jax.jit(values)
    for field, i in (("speeds_rad_s", 1), ("ramp_length_rad", 0)):
        fd = np.asarray(_fd_grad(f, p, field, i, 1e-4))
        # t = √(2θΘ)/ω_1 of the first pulse, its angle ½ α δt²: smooth in ω_1 and Θ
        np.testing.assert_allclose(np.asarray(getattr(jac, field))[[0, 2, 3], i], fd[[0, 2, 3]],
                                   rtol=1e-6)


def test_jit_vmap_batch_matches_single():
    ps = [modes("s_curve").replace(speeds_rad_s=jnp.asarray([200.0 + d, 388.0, 500.0 - d]))
          for d in (0.0, 5.0, 10.0)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *ps)
    th = jnp.asarray([70.0, 120.0, 300.0])
    f = jax.jit(jax.vmap(lambda q, t: jnp.stack([J.time_advance_s(q, t, t + 1.0), J.speed_at(q, t),
                                                 J.angle_advance_rad(q, t, 1e-4)])))
    got = f(batch, th)
    for i, q in enumerate(ps):
        want = jnp.stack([J.time_advance_s(q, th[i], th[i] + 1.0), J.speed_at(q, th[i]),
                          J.angle_advance_rad(q, th[i], 1e-4)])
        np.testing.assert_allclose(got[i], want, rtol=1e-14)
    # the leaves broadcast too: a batch-shaped argument without vmap
    np.testing.assert_allclose(J.time_at(batch, th), [J.time_at(q, th[i]) for i, q in enumerate(ps)],
                               rtol=1e-14)


# --- constructors ------------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
def test_ramp_by_duration_takes_that_duration(shape):
    p = SpeedProfile.ramp(200.0, 500.0, start_rad=10.0, duration_s=0.25, shape=shape)
    a, L = float(p.ramp_start_rad[0]), float(p.ramp_length_rad[0])
    assert a == 10.0
    assert float(J.time_advance_s(p, a, a + L, panels=16)) == pytest.approx(0.25, rel=1e-13)
    assert quad_time(p, a, a + L) == pytest.approx(0.25, rel=1e-12)
    if shape == "linear":
        assert L == pytest.approx((200.0 + 500.0) * 0.25 / 2, rel=1e-15)
    q = SpeedProfile.ramp(200.0, 500.0, length_rad=L, shape=shape)
    assert float(q.ramp_length_rad[0]) == L and float(q.ramp_start_rad[0]) == 0.0
    # decelerating ramps too
    d = SpeedProfile.ramp(500.0, 200.0, duration_s=0.25, shape=shape)
    assert float(J.time_at(d, d.ramp_length_rad[0])) == pytest.approx(0.25, rel=1e-13)
    # the duration is a differentiable input: dΘ/dT = Θ/T
    dL = jax.grad(lambda T: SpeedProfile.ramp(200.0, 500.0, duration_s=T, shape=shape)
                  .ramp_length_rad[0])(0.25)
    assert float(dL) == pytest.approx(L / 0.25, rel=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
def test_print_modes_holds_and_ramps_in_seconds(shape):
    hold, ramp = [0.2, 0.1, 0.05], [0.1, 0.15, 0.3]
    p = SpeedProfile.print_modes([200.0, 388.0, 500.0, 250.0], hold_s=hold, ramp_s=ramp, shape=shape)
    assert p.n_ramps == 3
    a = np.asarray(p.ramp_start_rad)
    e = a + np.asarray(p.ramp_length_rad)
    starts = np.r_[0.0, e[:-1]]
    for i in range(3):
        assert float(J.time_advance_s(p, starts[i], a[i], panels=16)) == pytest.approx(hold[i], rel=1e-14)
        assert float(J.time_advance_s(p, a[i], e[i], panels=16)) == pytest.approx(ramp[i], rel=1e-13)
    assert float(J.time_at(p, e[-1])) == pytest.approx(sum(hold) + sum(ramp), rel=1e-13)
    assert p.min_speed_rad_s == 200.0 and p.max_speed_rad_s == 500.0
    assert p.final_speed_rad_s == 250.0 and float(p.speed_rad_s) == 250.0
    assert float(J.speed_at(p, e[-1] + 1.0)) == 250.0 and float(J.speed_at(p, 0.5 * (e[0] + a[1]))) == 388.0


# --- checks ------------------------------------------------------------------------------
@pytest.mark.parametrize("build, match", [
    (lambda: SpeedProfile([200.0, 300.0, 400.0], [0.0, 5.0], [10.0, 10.0]), "not overlap"),
    (lambda: SpeedProfile([200.0, 300.0], [-1.0], [10.0]), r"ramp_start_rad\[0\] must be >= 0"),
    (lambda: SpeedProfile([200.0, 300.0], [0.0], [0.0]), "ramp_length_rad must be > 0"),
    (lambda: SpeedProfile([200.0, 0.0], [0.0], [1.0]), r"speeds_rad_s\[1:\] must be > 0"),
    (lambda: SpeedProfile([-1.0, 300.0], [0.0], [1.0]), r"speeds_rad_s\[0\] must be >= 0"),
    (lambda: SpeedProfile([200.0, math.nan], [0.0], [1.0]), "speeds_rad_s must be finite"),
    (lambda: SpeedProfile.constant(0.0), "standstill"),
    (lambda: SpeedProfile([0.0, 300.0], [1.0], [1.0]), "must be 0 when"),
    (lambda: SpeedProfile.ramp(0.0, 300.0, length_rad=5.0, shape="s_curve"), "diverges"),
    (lambda: SpeedProfile([200.0, 300.0], [0.0], [1.0], shape="cubic"), "reference.shape"),
    (lambda: SpeedProfile([200.0, 300.0], [0.0, 2.0], [1.0]), "ramp_start_rad must have 1"),
    (lambda: SpeedProfile([200.0, 300.0], [0.0], [1.0, 2.0]), "ramp_length_rad must have 1"),
    (lambda: SpeedProfile.ramp(200.0, 300.0), "exactly one of length_rad and duration_s"),
    (lambda: SpeedProfile.ramp(200.0, 300.0, length_rad=1.0, duration_s=1.0), "exactly one"),
    (lambda: SpeedProfile.ramp(200.0, 300.0, duration_s=-1.0), "reference.ramp_s must be > 0"),
    (lambda: SpeedProfile.print_modes([200.0, 300.0], hold_s=[0.1, 0.1], ramp_s=[0.1]), "1 entries"),
    (lambda: SpeedProfile.print_modes([0.0, 300.0], hold_s=[0.1], ramp_s=[0.1]), r"hold_s\[0\] must be 0"),
    (lambda: SpeedProfile.print_modes([200.0, 300.0], hold_s=[-0.1], ramp_s=[0.1]), "hold_s must be >= 0"),
    (lambda: Scenario.build(), "exactly one of speed_rad_s"),
    (lambda: Scenario.build(speed_rad_s=388.0, profile=SpeedProfile.constant(388.0)), "exactly one"),
    (lambda: Scenario(reference=388.0), "ConstantSpeed or a SpeedProfile"),
    (lambda: Scenario.build(profile=modes(), ppr=1, timer_resolution_s=1e-6, timer_wrap_s=0.02),
     "slowest speed"),
])
def test_checks_raise_one_line_errors(build, match):
    with pytest.raises(ValueError, match=match) as err:
        build()
    assert "\n" not in str(err.value)


def test_feedforward_needs_the_gain():
    with pytest.raises(ValueError, match="acceleration_gain_V_s2_per_rad is None"):
        modes().feedforward_V(0.0, 0.029)


# --- Scenario, stack, Window -------------------------------------------------------------
def test_scenario_with_a_profile():
    p = modes()
    sc = Scenario.build(profile=p, ppr=4)
    m = sc.motor
    assert sc.has_profile and sc.batch_shape == ()
    assert float(sc.plant.initial_speed_rad_s) == 200.0
    ka = float(m.resistance_ohm) * float(m.inertia_kgm2) / float(m.torque_constant_Nm_per_A)
    assert float(sc.reference.acceleration_gain_V_s2_per_rad) == pytest.approx(ka, rel=1e-15)
    assert float(sc.speed_rad_s) == 500.0  # duck typing: the final speed
    th = 0.5 * float(p.ramp_start_rad[0] + p.ramp_start_rad[0] + p.ramp_length_rad[0])
    kff = float(sc.controller.feedforward_gain_V_s_per_rad)
    assert float(J.feedforward_V(sc.reference, th, kff)) == pytest.approx(
        kff * float(J.speed_at(p, th)) + ka * float(J.acceleration_at(p, th)), rel=1e-15)
    # an explicit K_a (0: off) is kept; a start-up profile gives ω_0 = 0 as the initial speed
    sc0 = Scenario.build(profile=SpeedProfile.ramp(0.0, 388.0, duration_s=0.5,
                                                   acceleration_gain_V_s2_per_rad=0.0))
    assert float(sc0.reference.acceleration_gain_V_s2_per_rad) == 0.0
    assert float(sc0.plant.initial_speed_rad_s) == 0.0
    # replace keeps the filled-in leaves; the 0.4 constant path is unchanged
    assert float(sc.replace(encoder=sc.encoder).reference.acceleration_gain_V_s2_per_rad) == ka
    c = Scenario.build(speed_rad_s=388.0)
    assert isinstance(c.reference, ConstantSpeed) and not c.has_profile and c.batch_shape == ()


def test_stack_and_window_with_profiles():
    p = modes()
    scs = [Scenario.build(profile=p.replace(speeds_rad_s=jnp.asarray([200.0 + d, 388.0, 500.0])),
                          ppr=4) for d in (0.0, 20.0)]
    b = stack(scs)
    assert b.batch_shape == (2,) and b.reference.speeds_rad_s.shape == (2, 3)
    np.testing.assert_array_equal(b.plant.initial_speed_rad_s, [200.0, 220.0])
    assert b.reference.acceleration_gain_V_s2_per_rad.shape == (2,)
    got = jax.vmap(lambda s: J.time_advance_s(s.reference, 10.0, 20.0))(b)  # in hold 0
    np.testing.assert_allclose(got, [10 / 200.0, 10 / 220.0], rtol=1e-15)
    w = Window.from_seconds(print_s=0.4, settle_s=0.3)
    per_rad = 4 / (2 * math.pi)
    for sc in scs:
        n, s = w.updates(EventDriven(), sc)
        assert n == math.ceil(float(J.angle_at(sc.reference, 0.7)) * per_rad - 1e-9)
        assert s == math.ceil(float(J.angle_at(sc.reference, 0.3)) * per_rad - 1e-9)
    nb, sb = w.updates(EventDriven(), b)
    assert (nb, sb) == tuple(max(x) for x in zip(*(w.updates(EventDriven(), sc) for sc in scs)))
    assert w.updates(TimeDriven(), b) == (175, 75)  # samples: unchanged by a profile


def test_constant_speed_has_the_profile_interface():
    """ConstantSpeed answers the SpeedProfile methods that take either reference."""
    c, p = ConstantSpeed(jnp.asarray(388.0)), SpeedProfile.constant(388.0, acceleration_gain_V_s2_per_rad=1.0)
    th = jnp.asarray([0.0, 10.0, 1e3])
    for name, args in [("angle_at", (th,)), ("angle_advance_rad", (th, 1e-4)),
                       ("acceleration_at", (th,)), ("dspeed_dtheta_at", (th,)),
                       ("feedforward_V", (th, 0.029))]:
        np.testing.assert_allclose(getattr(c, name)(*args), getattr(p, name)(*args), rtol=1e-15,
                                   atol=1e-15, err_msg=name)
    assert c.final_speed_rad_s == c.min_speed_rad_s == c.max_speed_rad_s == 388.0


@pytest.mark.parametrize("shape", SHAPES)
def test_print_modes_differentiable_in_seconds(shape):
    """At an angle θ* in the last hold, t_r(θ*) = Σ hold + Σ ramp + (θ* − e_m)/ω_m, and a
    longer hold i (ramp i) moves e_m by ω_i (by the ramp's mean speed Θ_i/T_i):
    ∂t/∂hold_i = 1 − ω_(i)/ω_m, ∂t/∂T_i = 1 − (Θ_i/T_i)/ω_m."""
    speeds, hold, ramp = jnp.asarray([200.0, 388.0, 250.0]), jnp.asarray([0.2, 0.1]), jnp.asarray([0.1, 0.3])

    def t_star(h, r):
        return SpeedProfile.print_modes(speeds, hold_s=h, ramp_s=r, shape=shape).time_at(1000.0)

    gh, gr = jax.jit(jax.grad(t_star, argnums=(0, 1)))(hold, ramp)
    p = SpeedProfile.print_modes(speeds, hold_s=hold, ramp_s=ramp, shape=shape)
    mean = np.asarray(p.ramp_length_rad) / np.asarray(ramp)
    np.testing.assert_allclose(gh, 1 - np.asarray(speeds[:-1]) / 250.0, rtol=1e-12)
    np.testing.assert_allclose(gr, 1 - mean / 250.0, rtol=1e-12)
