"""Jump-linear analysis of the loop with i.i.d. random delays (edcjax.jitter, issue 20).

References: the constant-delay DelayedLoop (degenerate one-atom law); closed_loop's
disturbance_response and an independent scipy.integrate.solve_ivp simulation of the
linearised continuous loop (zero jitter); an independent numpy Monte Carlo of the linear jump
system (moment equations); and the NONLINEAR simulator's Monte Carlo (edcjax.simulate, per-pulse
execution times through actuator.timing) for the acceptance test of issue 20.
"""

import math

import jax
import numpy as np
import pytest
import scipy.integrate

from edcjax import MotorParams, hc1, hc2
from edcjax import linear as lin
from edcjax.jitter import (DelayDistribution, JumpLinearLoop, jitter_analysis, jitter_margin_s,
                           jitter_stability_map, ms_gain_margin)

jax.config.update("jax_enable_x64", True)

MOTOR = MotorParams()


def _period(w, ppr=1):
    return 2 * math.pi / (ppr * w)


def _radius(M):
    return float(np.max(np.abs(np.linalg.eigvals(M))))


# --- degenerate case: one atom = the constant-delay loop -------------------------------
@pytest.mark.parametrize("ctrl", [hc1(), hc2(), hc2(kp=2.0, kd=5.0)], ids=["Hc1", "Hc2", "Hc2b"])
@pytest.mark.parametrize("speed,frac,ppr", [(250.0, 0.0, 1), (388.0, 0.3, 1), (500.0, 0.9, 1),
                                            (388.0, 0.55, 4)])
def test_one_atom_ms_radius_is_constant_delay_radius_squared(ctrl, speed, frac, ppr):
    tau = frac * _period(speed, ppr)
    jl = JumpLinearLoop(MOTOR, ctrl, speed, DelayDistribution.constant(tau), ppr=ppr)
    rho = lin.DelayedLoop(MOTOR, ctrl, speed, ppr=ppr).spectral_radius(tau)
    # 1e-12: eigenvalues of the 16–25-dimensional A ⊗ A against those of A, both
    # well-conditioned (distinct closed-loop poles), agree to a few ulps times ρ².
    assert abs(jl.ms_spectral_radius() - rho**2) < 1e-12
    assert abs(jl.mean_spectral_radius() - rho) < 1e-12
    assert jl.constant_delay_spectral_radius() == rho


# --- known inequalities ----------------------------------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_ms_radius_bounds(seed):
    rng = np.random.default_rng(seed)
    speed = float(rng.uniform(250.0, 500.0))
    ctrl = [hc1(), hc2()][seed % 2]
    T = _period(speed)
    n = int(rng.integers(2, 6))
    dist = DelayDistribution.discrete(rng.uniform(0.0, 0.95 * T, n), rng.uniform(0.1, 1.0, n))
    jl = JumpLinearLoop(MOTOR, ctrl, speed, dist, gain=float(rng.uniform(0.5, 1.5)))
    r_ms = jl.ms_spectral_radius()
    # E xxᵀ ⪰ E x E xᵀ: the second moment decays no faster than the squared mean.
    assert jl.mean_spectral_radius() ** 2 <= r_ms * (1 + 1e-12)
    # 𝒜 ⪰ p_i A_i ⊗ A_i on the PSD cone (Krein–Rutman monotonicity) …
    for p, A in zip(jl.probabilities, jl.A):
        assert p * _radius(A) ** 2 <= r_ms * (1 + 1e-12)
    # … and ρ(𝒜) ≤ ‖𝒜‖₂ ≤ Σ p_i ‖A_i‖₂² (‖A ⊗ A‖₂ = ‖A‖₂²).
    assert r_ms <= sum(p * np.linalg.norm(A, 2) ** 2 for p, A in zip(jl.probabilities, jl.A)) * (1 + 1e-12)


def test_jitter_is_worse_than_its_mean_delay():
    """At equal mean delay, the jittered loop's ρ(𝒜) ≥ ρ(Ā)², and for H_c1 at 388 rad/s (a loop
    near its constant-delay limit) the jitter makes ρ(𝒜) exceed the squared radius of the
    constant-delay loop at the mean delay: jitter is worse than its mean."""
    T = _period(388.0)
    dist = DelayDistribution.uniform(0.0, 0.6 * T, 64)
    jl = JumpLinearLoop(MOTOR, hc1(), 388.0, dist)
    assert jl.ms_spectral_radius() > jl.constant_delay_spectral_radius() ** 2
    assert jl.ms_spectral_radius() >= jl.mean_spectral_radius() ** 2


def test_uniform_grid_converges():
    """The midpoint grid of a continuous law converges (the analysis of n cells → the law's)."""
    T = _period(388.0)
    ref = JumpLinearLoop(MOTOR, hc1(), 388.0, DelayDistribution.uniform(0.0, 0.6 * T, 256)).ms_spectral_radius()
    errs = [abs(JumpLinearLoop(MOTOR, hc1(), 388.0, DelayDistribution.uniform(0.0, 0.6 * T, n))
                .ms_spectral_radius() - ref) for n in (8, 16, 32)]
    # Midpoint rule on a smooth integrand: O(1/n²), so each halving of the cell cuts the
    # error ≈ 4×; 3× leaves room for the reference's own error and higher-order terms.
    assert errs[0] > 3 * errs[1] > 9 * errs[2]
    assert errs[2] < 1e-4


# --- stationary variance, zero jitter: deterministic linear responses ---------------------
def _ivp_loop(ctrl, speed, tau, n_pulses, *, torque):
    """Independent reference: the linearised continuous loop of eq. (7), d/dθ (Δt, Δω) =
    (−Δω/ω², ((k/R)Δu − d(θ) − (k²/R + B)Δω)/(J ω)), integrated by solve_ivp, the voltage
    computed at pulse k from e_k = −Δt_k/unit (direct form of H) switched on at θ_k + ω τ.
    ``torque(theta)`` is d(θ) [N·m]. Returns Δt at pulses 1 … n_pulses."""
    J, k, R, B = 1.83e-4, 0.028, 1.0, 3.0e-5
    w = speed
    b, a = lin.controller_coefficients(ctrl, speed)
    sign, unit = ctrl.sign, ctrl.error_time_unit_s
    dth = 2 * math.pi
    alpha = w * tau

    def rhs(th, x, u):
        return [-x[1] / w**2, ((k / R) * u - torque(th) - (k * k / R + B) * x[1]) / (J * w)]

    x = np.zeros(2)
    e_hist = [0.0] * len(b)
    v_hist = [0.0] * max(len(a), 1)
    u_prev = 0.0
    out = []
    for kk in range(n_pulses):
        e_hist = [-x[0] / unit] + e_hist[:-1]
        v = sum(bi * ei for bi, ei in zip(b, e_hist)) - sum(ai * vi for ai, vi in zip(a, v_hist))
        v_hist = [v] + v_hist[:-1]
        u = sign * v
        th0 = kk * dth
        opts = dict(method="DOP853", rtol=1e-12, atol=1e-20)
        if alpha > 0:
            x = scipy.integrate.solve_ivp(rhs, (th0, th0 + alpha), x, args=(u_prev,), **opts).y[:, -1]
        x = scipy.integrate.solve_ivp(rhs, (th0 + alpha, th0 + dth), x, args=(u,), **opts).y[:, -1]
        u_prev = u
        out.append(x[0])
    return np.asarray(out)


def test_zero_jitter_white_noise_variance_is_impulse_response_energy():
    """White torque noise, variance σ², held per pulse: E e_θ² = σ² ω² Σ_k h_k², h the response
    of Δt to a unit torque held over one pulse (closed_loop's disturbance_response, τ = 0)."""
    sigma2 = 4e-8  # (2e-4 N·m)²
    for speed in (250.0, 388.0, 500.0):
        cl = lin.closed_loop(MOTOR, hc2(), speed)
        h = cl.disturbance_response(np.r_[1.0, np.zeros(1999)])["dt_s"]
        ref = sigma2 * speed**2 * float(np.sum(h**2))  # ρ^4000 ≈ 1e-130: the tail is nothing
        jl = JumpLinearLoop(MOTOR, hc2(), speed, DelayDistribution.constant(0.0))
        got = jl.position_error_variance_rad2(torque_variance_Nm2=sigma2)
        # 1e-11: two float64 routes (Lyapunov solve vs a 2000-term sum); measured ≈ 1e-14.
        assert got == pytest.approx(ref, rel=1e-11)


def test_zero_jitter_white_noise_with_delay_matches_ivp_impulse_response():
    sigma2 = 1e-8
    speed, tau = 388.0, 0.4 * _period(388.0)
    h = _ivp_loop(hc2(), speed, tau, 300, torque=lambda th: 1.0 if th < 2 * math.pi else 0.0)
    ref = sigma2 * speed**2 * float(np.sum(h**2))  # ρ = 0.93: 0.93^600 ≈ 1e-19 left out
    got = JumpLinearLoop(MOTOR, hc2(), speed, tau).position_error_variance_rad2(torque_variance_Nm2=sigma2)
    # 1e-8: solve_ivp at rtol 1e-12 over 300 pulses (the ZOH is exact, the ODE solver is not).
    assert got == pytest.approx(ref, rel=1e-8)


@pytest.mark.parametrize("ctrl,speed,frac,nu", [(hc2(), 388.0, 0.0, 0.3), (hc2(), 250.0, 0.45, 0.2),
                                               (hc1(), 500.0, 0.7, 0.37)], ids=["Hc2-0", "Hc2-d", "Hc1-d"])
def test_zero_jitter_sine_variance_matches_ivp(ctrl, speed, frac, nu):
    """A sinusoid a sin(νθ + φ) with uniform φ: E e_θ² = ½(e_θ(φ=0)² + e_θ(φ=π/2)²) at every
    stationary pulse (the two responses are the sampled sine's quadrature pair), from the
    independent solve_ivp loop after its transient."""
    a = 1e-4
    tau = frac * _period(speed)
    n_settle, n_win = 300, 60
    sq = 0.0
    for phase in (0.0, 0.5 * math.pi):
        dt = _ivp_loop(ctrl, speed, tau, n_settle + n_win, torque=lambda th, p=phase: a * math.sin(nu * th + p))
        sq = sq + 0.5 * (speed * dt[n_settle:]) ** 2
    jl = JumpLinearLoop(MOTOR, ctrl, speed, tau)
    got = jl.position_error_variance_rad2(sines=[dict(amplitude_Nm=a, freq_rad_per_rad=nu)])
    # Every window pulse separately (the quadrature sum is constant once the transient, ρ^300
    # ≤ 1e-9 of it, has gone); 1e-7: solve_ivp's accumulated error, measured ≈ 1e-9.
    np.testing.assert_allclose(sq, got, rtol=1e-7)


def test_trajectory_from_rest_matches_ivp_and_tends_to_stationary():
    """The transient second moment from rest at constant delay: E_φ e_θ,k² = ½(e_θ,k(0)² +
    e_θ,k(π/2)²) at EVERY pulse from rest (the quadrature pair, as above), against the
    independent solve_ivp loop; and the trajectory's end is the stationary solution."""
    a, nu, speed = 1e-4, 0.3, 250.0
    tau = 0.45 * _period(speed)
    sq = 0.0
    for phase in (0.0, 0.5 * math.pi):
        dt = _ivp_loop(hc2(), speed, tau, 40, torque=lambda th, p=phase: a * math.sin(nu * th + p))
        sq = sq + 0.5 * (speed * dt) ** 2
    jl = JumpLinearLoop(MOTOR, hc2(), speed, tau)
    sine = [dict(amplitude_Nm=a, freq_rad_per_rad=nu)]
    np.testing.assert_allclose(jl.second_moment_trajectory(40, sines=sine), sq, rtol=1e-7)  # solve_ivp's error
    # with jitter and white noise: ρ(𝒜)^600 ≈ 1e-38, so the end is the fixed point to rounding
    jl = JumpLinearLoop(MOTOR, hc2(), speed, DelayDistribution.uniform(0.0, 0.8 * _period(speed), 8))
    kw = dict(sines=sine, torque_variance_Nm2=1e-12)
    assert jl.second_moment_trajectory(600, **kw)[-1] == pytest.approx(jl.position_error_variance_rad2(**kw),
                                                                       rel=1e-10)
    assert jl.expected_window_mean_square_rad2(0, 1, **kw) == pytest.approx(jl.second_moment_trajectory(1, **kw)[0])


def test_moment_radii():
    """ρ₁ = ρ(Ā), ρ₂ = ρ(𝒜); Jensen (E|x|⁴ ≥ (E|x|²)²) gives ρ₄ ≥ ρ₂². Near the MS boundary
    ρ₄ > 1 while ρ₂ < 1: the case in which a Monte Carlo's SE is meaningless (see the
    acceptance test)."""
    T = _period(388.0)
    jl = JumpLinearLoop(MOTOR, hc1(), 388.0, DelayDistribution.discrete(np.array([0.05, 0.6]) * T))
    assert jl.moment_spectral_radius(1) == jl.mean_spectral_radius()
    assert jl.moment_spectral_radius(2) == pytest.approx(jl.ms_spectral_radius(), rel=1e-13)
    r4 = jl.moment_spectral_radius(4)
    assert r4 >= jl.ms_spectral_radius() ** 2 * (1 - 1e-12)
    assert jl.ms_spectral_radius() < 1 < r4  # measured 0.991 and 1.075
    with pytest.raises(ValueError, match="order"):
        jl.moment_spectral_radius(7)


def test_sines_and_white_noise_add():
    speed = 388.0
    jl = JumpLinearLoop(MOTOR, hc2(), speed, DelayDistribution.uniform(0.0, 0.8 * _period(speed), 16))
    s1, s2 = dict(amplitude_Nm=1e-4, freq_rad_per_rad=0.2), dict(amplitude_Nm=3e-4, freq_rad_per_rad=0.45)
    parts = [jl.position_error_variance_rad2(sines=[s1]), jl.position_error_variance_rad2(sines=[s2]),
             jl.position_error_variance_rad2(torque_variance_Nm2=1e-9)]
    both = jl.position_error_variance_rad2(sines=[s1, s2], torque_variance_Nm2=1e-9)
    assert both == pytest.approx(sum(parts), rel=1e-12)  # independent inputs: the moments add


# --- the moment equations against a Monte Carlo of the linear jump system ----------------
def test_moments_match_linear_jump_monte_carlo():
    """An independent numpy Monte Carlo of X_{k+1} = A(τ_k) X_k + F(τ_k) o_k + E w_k over the
    same atoms (τ_k drawn per pulse and scenario, φ per scenario, w per pulse): the mean of the
    per-scenario window mean squares of e_θ within 3 standard errors of the stationary value.
    The SE is std(window mean squares)/√N over the i.i.d. scenarios (the pulses of one
    scenario are correlated; the scenarios are not). Seeded: the outcome is fixed, and the
    seed was not chosen (first tried)."""
    rng = np.random.default_rng(20)
    speed, nu, a, sigma2 = 388.0, 0.3, 1e-4, 1e-12
    jl = JumpLinearLoop(MOTOR, hc2(), speed, DelayDistribution.uniform(0.05 * _period(speed),
                                                                       0.9 * _period(speed), 16))
    F, R = jl.sine_input(nu)
    N, settle, win = 4000, 150, 150
    X = np.zeros((N, jl.n_states))
    ph = rng.uniform(0.0, 2 * math.pi, N)
    o = a * np.stack([np.sin(ph), np.cos(ph)], axis=1)
    acc = np.zeros(N)
    for k in range(settle + win):
        i = rng.choice(len(jl.probabilities), size=N, p=jl.probabilities)
        w = rng.normal(0.0, math.sqrt(sigma2), N)
        X = np.einsum("nij,nj->ni", jl.A[i], X) + np.einsum("nij,nj->ni", F[i], o) + w[:, None] * jl.E
        o = o @ R.T
        if k >= settle:
            acc += (speed * X[:, 0]) ** 2
    ms = acc / win
    mean, se = ms.mean(), ms.std(ddof=1) / math.sqrt(N)
    want = jl.position_error_variance_rad2(sines=[dict(amplitude_Nm=a, freq_rad_per_rad=nu)],
                                           torque_variance_Nm2=sigma2)
    assert abs(mean - want) < 3 * se
    # and the test can fail: the constant-delay analysis at the mean delay is far outside
    const = JumpLinearLoop(MOTOR, hc2(), speed, jl.distribution.mean_s()).position_error_variance_rad2(
        sines=[dict(amplitude_Nm=a, freq_rad_per_rad=nu)], torque_variance_Nm2=sigma2)
    assert abs(mean - const) > 20 * se


# --- jitter margin -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def hc1_margin_s():
    """H_c1's MS jitter margin at 388 rad/s (uniform on [0, s]), computed once for the tests."""
    return jitter_margin_s(MOTOR, hc1(), 388.0)


def test_jitter_margin_hc1_388(hc1_margin_s):
    """H_c1 at 388 rad/s tolerates a constant delay up to 0.35 T_pulse; a uniform delay on
    [0, s] is MS stable up to s ≈ 0.68 T (mean 0.34 T: the jitter costs little here), the
    mean (first-moment) radius allows more, and at the margin ρ(𝒜) = 1."""
    T = _period(388.0)
    s_ms, note = hc1_margin_s
    s_mean, _ = jitter_margin_s(MOTOR, hc1(), 388.0, criterion="mean")
    s_two, _ = jitter_margin_s(MOTOR, hc1(), 388.0, family="two_point")
    assert note == "first crossing of rho = 1"
    assert 0.5 * T < s_ms < T and s_ms <= s_mean and s_two <= s_mean
    for s, fam in ((s_ms, "uniform"), (s_two, "two_point")):
        dist = DelayDistribution.uniform(0.0, s, 32) if fam == "uniform" else DelayDistribution.two_point(0.0, s)
        assert JumpLinearLoop(MOTOR, hc1(), 388.0, dist).ms_spectral_radius() == pytest.approx(1.0, abs=1e-8)
    # a base delay eats into the margin; beyond the constant-delay limit nothing is left
    s_b, _ = jitter_margin_s(MOTOR, hc1(), 388.0, base_s=0.2 * T)
    assert s_b < s_ms
    tau_max, _ = lin.max_stable_delay_s(MOTOR, hc1(), 388.0)
    assert jitter_margin_s(MOTOR, hc1(), 388.0, base_s=1.01 * tau_max) == (0.0, "unstable at zero spread")


def test_jitter_margin_infinite_when_stable_over_the_period():
    # H_c2 at 388 rad/s is stable for constant delays up to 7.6 T: no spread below T hurts.
    s, note = jitter_margin_s(MOTOR, hc2(), 388.0)
    assert s == math.inf and "below the pulse period" in note


# --- distributions and errors ----------------------------------------------------------
class _ET:
    """Duck-typed stand-in for edcjax.timing.ExecutionTime (its sampling formulas)."""

    def __init__(self, distribution, base_s, spread_s=0.0, values_s=None, weights=None):
        self.distribution, self.base_s, self.spread_s = distribution, base_s, spread_s
        self.values_s, self.weights = values_s, weights


def _sample(et, u):
    """docs/timing.md §1, written out in numpy (reference for the grids)."""
    from scipy.special import ndtr, ndtri
    b, s = et.base_s, et.spread_s
    if et.distribution == "uniform":
        return b + s * u
    if et.distribution == "normal":
        return np.maximum(0.0, b + s * ndtri(ndtr(-3.0) + u * (ndtr(3.0) - ndtr(-3.0))))
    if et.distribution == "exponential":
        return b - s * np.log(1.0 - u * (1.0 - math.exp(-10.0)))
    raise AssertionError


@pytest.mark.parametrize("et", [_ET("uniform", 1e-3, 4e-3), _ET("normal", 3e-3, 1e-3),
                                _ET("normal", 1e-3, 1e-3), _ET("exponential", 5e-4, 1e-3)],
                         ids=["uniform", "normal", "normal-clipped", "exponential"])
def test_execution_time_grid_moments(et):
    d = DelayDistribution.from_execution_time(et, n_grid=256)
    u = (np.arange(200000) + 0.5) / 200000  # quasi-exact quantile average
    c = _sample(et, u)
    # midpoint grid of 256 cells: mean and std to O((width/256)²) ≈ 1e-4 of the spread
    assert d.mean_s() == pytest.approx(c.mean(), rel=2e-4, abs=1e-9)
    assert d.std_s() == pytest.approx(c.std(), rel=2e-3)
    assert d.support_s()[0] >= 0.0
    if et.base_s < 3 * et.spread_s and et.distribution == "normal":
        assert d.delays_s[0] == 0.0 and d.probabilities[0] == pytest.approx(np.mean(c == 0.0), abs=1e-5)


@pytest.mark.parametrize("kw", [dict(distribution="uniform", base_s=1e-3, spread_s=4e-3),
                                dict(distribution="normal", base_s=1e-3, spread_s=1e-3),
                                dict(distribution="exponential", base_s=5e-4, spread_s=1e-3),
                                dict(distribution="discrete", values_s=[1e-3, 4e-3], weights=[3.0, 1.0]),
                                dict(distribution="constant", base_s=2e-3)],
                         ids=["uniform", "normal-clipped", "exponential", "discrete", "constant"])
def test_real_execution_time_and_update_timing(kw):
    """edcjax.timing.ExecutionTime → atoms: the mean matches ExecutionTime.mean_s (exact for
    atoms, O(h²) for a grid) and the support lies inside support_s()."""
    import jax.numpy as jnp

    from edcjax.timing import ExecutionTime, UpdateTiming
    kw = {k: (jnp.asarray(v) if isinstance(v, list) else v) for k, v in kw.items()}
    et = ExecutionTime(**kw)
    d = DelayDistribution.from_execution_time(et, n_grid=256)
    # A midpoint atom vs the cell's conditional mean differs by h²/12 · |f'/f| (h the cell):
    # exponential h = 10 s/256, f'/f = −1/s: 1.3e-4 s = 8.5e-5 of this mean; uniform/atoms: exact.
    assert d.mean_s() == pytest.approx(et.mean_s(), rel=1.5e-4, abs=1e-12)
    lo, hi = et.support_s()
    assert lo - 1e-15 <= d.support_s()[0] and d.support_s()[1] <= hi + 1e-15
    # the same through an UpdateTiming (asap), and the jump-linear loop accepts either
    ut = UpdateTiming(execution=et)
    np.testing.assert_array_equal(JumpLinearLoop(MOTOR, hc2(), 388.0, ut, n_grid=256).delays_s, d.delays_s)
    # fixed policy: τ = max(D, C) — every delay at least D
    fixed = JumpLinearLoop(MOTOR, hc2(), 388.0, UpdateTiming(execution=et, policy="fixed", fixed_delay_s=3e-3))
    assert fixed.delays_s.min() == pytest.approx(max(3e-3, float(d.delays_s.min())))


def test_execution_time_discrete_constant_sequence():
    d = DelayDistribution.from_execution_time(_ET("discrete", 0.0, 0.0, [1e-3, 2e-3, 3e-3], [1.0, 1.0, 2.0]))
    np.testing.assert_allclose(d.probabilities, [0.25, 0.25, 0.5])
    assert len(DelayDistribution.from_execution_time(_ET("constant", 2e-3))) == 1
    assert len(DelayDistribution.from_execution_time(_ET("uniform", 2e-3, 0.0))) == 1
    with pytest.raises(ValueError, match="sequence"):
        DelayDistribution.from_execution_time(_ET("sequence", 0.0, 0.0, [1e-3, 2e-3]))


def test_support_beyond_the_pulse_period_is_refused():
    T = _period(500.0)
    with pytest.raises(ValueError, match=r"^delays_s: .*reaches the pulse period"):
        JumpLinearLoop(MOTOR, hc2(), 500.0, DelayDistribution.uniform(0.0, 1.2 * T, 8))
    with pytest.raises(ValueError, match="delays_s"):
        JumpLinearLoop(MOTOR, hc2(), 500.0, T)  # τ = T is the next pulse itself
    with pytest.raises(ValueError, match="family"):
        jitter_margin_s(MOTOR, hc2(), 500.0, family="triangle")
    with pytest.raises(ValueError, match="delays_s must be finite"):
        DelayDistribution.discrete([-1e-3])
    with pytest.raises(ValueError, match="criterion"):
        jitter_margin_s(MOTOR, hc2(), 500.0, criterion="median")
    with pytest.raises(ValueError, match=r"base_s must be in \[0, T"):
        jitter_margin_s(MOTOR, hc2(), 500.0, base_s=T)
    with pytest.raises(ValueError, match="sines: unknown key"):
        JumpLinearLoop(MOTOR, hc2(), 500.0, 0.0).stationary_covariance(sines=[dict(amplitude_Nm=1.0, freq=0.3)])
    with pytest.raises(ValueError, match="probabilities must be"):
        DelayDistribution.discrete([1e-3, 2e-3], [0.0, 0.0])


def test_ms_unstable_stationary_covariance_is_inf():
    jl = JumpLinearLoop(MOTOR, hc1(), 250.0, 0.0)  # H_c1 is unstable at 250 rad/s (fig. 2)
    assert jl.ms_spectral_radius() > 1
    assert jl.position_error_variance_rad2(torque_variance_Nm2=1.0) == math.inf


def test_jitter_analysis_frame():
    et = _ET("uniform", 1e-3, 6e-3)
    sines = [dict(amplitude_Nm=1e-4, freq_rad_per_rad=0.3)]
    df = jitter_analysis(MOTOR, hc2(), [250.0, 388.0, 500.0, 1000.0], et, n_grid=16, sines=sines,
                         label="Hc2", margins=False)
    assert list(df.speed_rad_s) == [250.0, 388.0, 500.0, 1000.0]
    ok = df[df.speed_rad_s < 1000]
    assert ok.ms_stable.all() and (ok.rho_ms >= ok.rho_mean**2).all()
    # rho_ms_root = √ρ(𝒜) is the radius comparable with ρ(Ā): never below it (Jensen), and
    # ρ(𝒜) < 1 ⇔ √ρ(𝒜) < 1 (1e-15: float64 rounding of a sqrt)
    assert np.allclose(ok.rho_ms_root**2, ok.rho_ms, rtol=1e-15, atol=0)
    assert (ok.rho_ms_root >= ok.rho_mean).all() and (ok.rho_ms_root < 1).all()
    assert (ok.e_theta_std_rad > ok.e_theta_std_constant_rad).all()  # jitter costs here
    # at 1000 rad/s T = 6.3 ms < 7 ms: the support reaches the period, a row of NaNs with a note
    bad = df[df.speed_rad_s == 1000].iloc[0]
    assert math.isnan(bad.rho_ms) and math.isnan(bad.rho_ms_root) and "pulse period" in bad.note
    # margins: H_c1 at 388 rad/s from the law's lower end (1 ms)
    m = jitter_analysis(MOTOR, hc1(), [388.0], et, n_grid=16, almost_sure=True).iloc[0]
    assert m.lyapunov_per_pulse < 0.5 * math.log(m.rho_ms) < 0
    assert m.jitter_margin_ms_s == pytest.approx(jitter_margin_s(MOTOR, hc1(), 388.0, base_s=1e-3)[0])
    assert m.jitter_margin_ms_s <= m.jitter_margin_mean_s
    assert m.ms_stable and m.jitter_margin_ms_s > 6e-3  # 6 ms of spread, inside the ≈ 9.1 ms margin


def test_stability_map_matches_margin(hc1_margin_s):
    """The map's boundary (ρ(𝒜) = 1 along the spread axis) sits at the jitter margin."""
    T = _period(388.0)
    s_ms, _ = hc1_margin_s
    df = jitter_stability_map(MOTOR, hc1(), [388.0], [0.0, 0.5 * s_ms / T, 0.99 * s_ms / T, 1.01 * s_ms / T],
                              label="Hc1")
    assert list(df.ms_stable) == [True, True, True, False]
    assert (df.rho_ms >= df.rho_mean**2 * (1 - 1e-12)).all() and set(df.controller) == {"Hc1"}
    assert list(df.rho_ms_root < 1) == list(df.ms_stable)  # the root carries the same verdict
    with pytest.raises(ValueError, match="spread_fractions"):
        jitter_stability_map(MOTOR, hc1(), [388.0], [0.5], base_fraction=0.6)


# --- THE ACCEPTANCE TEST: the MS analysis against the NONLINEAR simulator's Monte Carlo ------
def test_ms_variance_matches_nonlinear_monte_carlo():
    """Issue 20 acceptance: at 250, 388 and 500 rad/s (H_c2, 1 PPR), 10,000 scenarios each of the
    nonlinear event-driven loop (edcjax.simulate, vmapped) with a per-update execution time
    C_j ~ uniform[0.05 T, 0.90 T] drawn through actuator.timing (asap: the voltage computed at
    pulse j acts from t_j + C_j; seed per scenario) and a small torque sinusoid a sin(νθ + φ),
    φ uniform per scenario: the mean over scenarios of the per-scenario window mean square of
    e_θ agrees with the stationary E e_θ² of the jump-linear analysis within 3 standard errors.

    SE: each scenario yields one number, m_j = (1/W) Σ_window e_θ,k² (its window mean square);
    the scenarios are i.i.d. (independent delay streams and phases), so the estimate is mean(m_j)
    with SE = std(m_j, ddof=1)/√N. (The pulses within one scenario are correlated; averaging
    them first and treating only the scenarios as samples makes that irrelevant.) With a
    stationary start this estimator is unbiased for E e_θ² in the linear model.

    Bias budget, far below the SE (≈ 1.5e-3 of the value): RK4 with 2 sub-steps per pulse,
    measured against the exact ZOH at constant delay 1.2e-4 relative (4 sub-steps: 7e-6); the
    64… 128-cell grid of the uniform law 2.5e-5; the transient after 100 settling pulses
    ρ(𝒜)^100 ≤ 0.88^100 ≈ 3e-6; nonlinearity: a = 1e-4 N·m gives e_θ ≈ 1e-4 rad, Δω/ω ≈ 1e-6.
    The SE means something: ρ₄ (the fourth-moment radius, the variance of m_j) < 1 here
    (asserted). The test can fail: the constant-delay analysis at the mean delay (jitter ignored) lies
    250–300 SE away (checked below at 20 SE). Measured (seeded, fixed): z = −0.26, +0.13, −0.28
    (another seed: +0.31, −1.49, +0.73); 37 s on 2 shared cores, half of it compiling.
    """
    import equinox as eqx
    import jax.numpy as jnp

    from edcjax import Disturbance, EventDriven, Scenario, Window, simulate
    from edcjax.timing import ExecutionTime, UpdateTiming

    a, nu = 1e-4, 0.3
    lo_frac, hi_frac = 0.05, 0.90
    N, settle, win = 10_000, 100, 200
    sine = dict(amplitude_Nm=a, freq_rad_per_rad=nu)
    rng = np.random.default_rng(2020)

    def const_value(speed):
        return JumpLinearLoop(MOTOR, hc2(), speed, 0.5 * (lo_frac + hi_frac) * _period(speed)
                              ).position_error_variance_rad2(sines=[sine])

    for i_speed, speed in enumerate((250.0, 388.0, 500.0)):
        T = _period(speed)
        sc = Scenario.build(
            speed_rad_s=speed, controller=hc2(), disturbance=Disturbance.build(sines=[sine]),
            timing=UpdateTiming(execution=ExecutionTime(base_s=lo_frac * T, spread_s=(hi_frac - lo_frac) * T,
                                                        distribution="uniform")))
        batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (N,) + jnp.shape(x)), sc)
        batch = eqx.tree_at(lambda s: s.disturbance.sines.phase_rad, batch,
                            jnp.asarray(rng.uniform(0.0, 2 * math.pi, (N, 1))))
        batch = eqx.tree_at(lambda s: s.actuator.timing.seed, batch,
                            jnp.arange(N, dtype=jnp.int32) + i_speed * N)
        res = simulate(batch, EventDriven(substeps=2), Window(print_updates=win, settle_updates=settle))
        assert int(np.sum(np.asarray(res.summary.status))) == 0 and int(np.sum(res.summary.overruns)) == 0
        e = np.asarray(res.trace.position_error_rad)[:, settle:]
        assert e.shape == (N, win)
        ms = np.mean(e**2, axis=1)
        mc, se = float(ms.mean()), float(ms.std(ddof=1) / math.sqrt(N))
        jl = JumpLinearLoop(MOTOR, hc2(), speed, DelayDistribution.uniform(lo_frac * T, hi_frac * T, 128))
        want = jl.position_error_variance_rad2(sines=[sine])
        assert jl.moment_spectral_radius(4) < 1
        assert jl.expected_window_mean_square_rad2(settle, win, sines=[sine]) == pytest.approx(want, rel=1e-5)
        print(f"{speed:g} rad/s: MC {mc:.6e} ± {se:.2e} (SE), MS analysis {want:.6e}, z = {(mc - want) / se:+.2f}, "
              f"constant mean delay {(mc - const_value(speed)) / se:+.1f} SE")
        assert abs(mc - want) < 3 * se, (speed, mc, want, se, (mc - want) / se)
        assert abs(mc - const_value(speed)) > 20 * se


@pytest.mark.slow
def test_discrete_two_point_hc1_matches_nonlinear_monte_carlo_with_transient():
    """The same comparison for a discrete law (two atoms {0.05 T, 0.40 T}, ½ each) and H_c1 at
    388 and 500 rad/s (ρ(𝒜) = 0.90 and 0.85, ρ₄ = 0.86 and 0.72), after only 50 settling
    pulses: the reference is the expected window mean square from rest
    (:meth:`expected_window_mean_square_rad2`, transient included), not the stationary value.
    Measured: z = −1.05, −1.01 (17 s). Slow: the fast acceptance test covers the path; this adds
    the discrete law, H_c1 and the transient. (At {0.05, 0.60} T, 388 rad/s, ρ(𝒜) = 0.991 but
    ρ₄ = 1.07: the per-scenario mean squares are heavy-tailed and the MC is no test there.)"""
    import equinox as eqx
    import jax.numpy as jnp

    from edcjax import Disturbance, EventDriven, Scenario, Window, simulate
    from edcjax.timing import ExecutionTime, UpdateTiming

    a, nu, N, settle, win = 1e-4, 0.3, 10_000, 50, 200
    sine = dict(amplitude_Nm=a, freq_rad_per_rad=nu)
    fr = np.array([0.05, 0.4])
    rng = np.random.default_rng(5)
    for speed in (388.0, 500.0):
        T = _period(speed)
        et = ExecutionTime(distribution="discrete", values_s=jnp.asarray(fr * T), weights=jnp.asarray([1.0, 1.0]))
        sc = Scenario.build(speed_rad_s=speed, controller=hc1(), timing=UpdateTiming(execution=et),
                            disturbance=Disturbance.build(sines=[sine]))
        b = jax.tree.map(lambda x: jnp.broadcast_to(x, (N,) + jnp.shape(x)), sc)
        b = eqx.tree_at(lambda s: s.disturbance.sines.phase_rad, b, jnp.asarray(rng.uniform(0, 2 * math.pi, (N, 1))))
        b = eqx.tree_at(lambda s: s.actuator.timing.seed, b, jnp.arange(N, dtype=jnp.int32) + 7 * N)
        res = simulate(b, EventDriven(substeps=2), Window(print_updates=win, settle_updates=settle))
        assert int(np.sum(np.asarray(res.summary.status))) == 0
        ms = np.mean(np.asarray(res.trace.position_error_rad)[:, settle:] ** 2, axis=1)
        mc, se = float(ms.mean()), float(ms.std(ddof=1) / math.sqrt(N))
        jl = JumpLinearLoop(MOTOR, hc1(), speed, et)
        assert jl.moment_spectral_radius(4) < 1
        want = jl.expected_window_mean_square_rad2(settle, win, sines=[sine])
        assert abs(mc - want) < 3 * se, (speed, mc, want, se, (mc - want) / se)


def test_ms_gain_margin():
    """One atom: K_ms = K_mean = DelayedLoop.max_stable_gain (ρ(𝒜) = ρ² crosses 1 where ρ
    does; same scan). With jitter: K_ms ≤ K_mean, and jitter at equal mean costs gain."""
    T = _period(388.0)
    loop = lin.DelayedLoop(MOTOR, hc2(), 388.0)
    k_ms, k_mean = ms_gain_margin(MOTOR, hc2(), 388.0, 0.3 * T)
    k_ref = loop.max_stable_gain(0.3 * T)
    assert k_ms == pytest.approx(k_ref, rel=1e-9) and k_mean == pytest.approx(k_ref, rel=1e-9)
    k_ms_j, k_mean_j = ms_gain_margin(MOTOR, hc2(), 388.0, DelayDistribution.uniform(0.0, 0.6 * T, 16), loop=loop)
    assert k_ms_j <= k_mean_j and k_ms_j < k_ref  # measured 15.42 (K_mean 15.89) against 15.52 at 0.3 T
    jl = JumpLinearLoop(MOTOR, hc2(), 388.0, DelayDistribution.uniform(0.0, 0.6 * T, 16), gain=k_ms_j)
    assert jl.ms_spectral_radius() == pytest.approx(1.0, abs=1e-8)


def test_lyapunov_exponent_almost_sure_vs_mean_square():
    """One atom: λ = log ρ(A). With jitter λ ≤ ½ log ρ(𝒜) (Jensen), and there are loops between
    the two margins: H_c1 at 388 rad/s with τ uniform on [0, 0.72 T] is MS unstable (ρ(𝒜) =
    1.015) yet almost surely stable (λ ≈ −0.008 per pulse, 4 seeds within ±7e-4): a Monte
    Carlo counting diverged runs does not see the MS boundary."""
    T = _period(388.0)
    jl = JumpLinearLoop(MOTOR, hc1(), 388.0, 0.2 * T)
    # O(1/n) with a complex dominant pair (the norm oscillates): measured 3.4e-5 at n = 20,000
    assert jl.lyapunov_exponent(20_000) == pytest.approx(math.log(jl.constant_delay_spectral_radius(0.2 * T)),
                                                         abs=2e-4)
    jl = JumpLinearLoop(MOTOR, hc1(), 388.0, DelayDistribution.uniform(0.0, 0.72 * T, 32))
    lam = jl.lyapunov_exponent(5_000, seed=1)
    assert lam < -0.004 and 0.5 * math.log(jl.ms_spectral_radius()) > 0.005
    jl = JumpLinearLoop(MOTOR, hc2(), 500.0, DelayDistribution.two_point(0.0, 0.9 * _period(500.0)))
    assert jl.lyapunov_exponent(5_000) < 0.5 * math.log(jl.ms_spectral_radius())
