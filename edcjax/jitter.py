"""Jump-linear analysis of the event-driven loop under random computational delays (issue 20).

The linearised spatial loop of :mod:`edcjax.linear` with a computational delay τ
(:class:`~edcjax.linear.DelayedLoop`, lecture 6.2) becomes, when the delay of every update is
drawn anew (execution-time jitter, the "shorter but unknown" delay of lecture 6.2), a
*jump-linear* (Markov jump with i.i.d. modes) system::

    X_{k+1} = A(τ_k) X_k + F(τ_k) o_k + E w_k,      τ_k i.i.d. ~ {τ_i, p_i}

* ``A(τ)`` = :meth:`DelayedLoop.matrix` (the ZOH of eq. 7 split at θ_k + ω_e τ_k: the voltage
  u_{k−1} acts on [θ_k, θ_k + ω_e τ_k], the voltage computed at pulse k from there to θ_{k+1}).
  The delay of pulse k decides where in [θ_k, θ_{k+1}] the voltage switches, so only
  0 ≤ τ < T_pulse = 2π/(PPR ω_e) is a jump-linear model of the simulator: an execution time
  beyond the pulse period is an overrun (docs/timing.md §4), and two outputs could
  then switch inside one interval. Such a support is refused (ValueError), not padded.
* ``w_k``: a white torque disturbance [N·m], piecewise constant over [θ_k, θ_{k+1}], variance
  σ² [N²·m²]; ``E`` is the torque column of the ZOH over Δθ (independent of τ: the torque
  is held over the whole interval whichever voltage acts).
* ``o_k`` = a (sin(ν θ_k + φ), cos(ν θ_k + φ)): a sinusoidal torque d(θ) = a sin(ν θ + φ)
  with a uniformly random phase φ, an undamped oscillator in θ, o_{k+1} = R o_k.
  ``F(τ)`` comes from the exact matrix exponential of the augmented (plant + oscillator + held
  voltage) system over the two sub-intervals [0, α] and [α, Δθ], α = ω_e τ, so the variation
  of the sine inside the interval is exact (not a ZOH of the sine). (In the linear model the
  split moves only the voltage, so F(τ) is the same for every τ to rounding, 5e-16 measured;
  it is built per atom all the same, so the construction does not rely on it.)

Moments (τ_k is independent of X_k, o_k and w_k; mean-square stability of jump-linear
systems: Costa, Fragoso & Marques, *Discrete-Time Markov Jump Linear Systems*, 2005, ch. 3;
the same second-moment recursion JitterTime/Jitterbug solve for the cost):

* first moment: E X_{k+1} = Ā E X_k, Ā = Σ p_i A_i; *mean stable* iff ρ(Ā) < 1.
* second moment: vec P_{k+1} = 𝒜 vec P_k + (inputs), 𝒜 = Σ p_i A_i ⊗ A_i;
  *mean-square stable* iff ρ(𝒜) < 1. Always ρ(𝒜) ≥ ρ(Ā)² (E xxᵀ ⪰ E x E xᵀ) and
  ρ(𝒜) ≥ p_i ρ(A_i)² (𝒜 dominates each term on the PSD cone), and ρ(𝒜) ≤ Σ p_i ‖A_i‖₂².
  One atom: ρ(𝒜) = ρ(A)², the constant-delay loop.
* stationary covariance under the sinusoid: the augmented operator on (X, o) has the
  eigenvalue 1 (|eig R| = 1), so it is solved blockwise: E o oᵀ = a²/2 · I (uniform phase);
  the cross-covariance P_xo = Ā P_xo Rᵀ + F̄ (a²/2) Rᵀ (needs ρ(Ā) < 1 only, a Sylvester
  equation solved by Kronecker products); then
  P = Σ p_i [A_i P A_iᵀ + A_i P_xo F_iᵀ + F_i P_xoᵀ A_iᵀ + F_i (a²/2) F_iᵀ] + σ² E Eᵀ
  (needs ρ(𝒜) < 1). Independent sinusoids and the white noise add.

e_θ = ω_e Δt (eq. 5), so its stationary variance is ω_e² P[0, 0] [rad²]. The same recursions
run forward from rest give the transient (:meth:`JumpLinearLoop.second_moment_trajectory`),
and ρ₄ = ρ(Σ p_i A_i^{⊗4}) (:meth:`JumpLinearLoop.moment_spectral_radius`) says whether a
Monte Carlo's standard error of a mean square is finite (ρ₄ < 1); near the MS boundary it
is not (ρ(𝒜) < 1 < ρ₄). Almost-sure stability is weaker: the top Lyapunov exponent
λ ≤ ½ log ρ(𝒜) (:meth:`JumpLinearLoop.lyapunov_exponent`) can be < 0 for an MS-unstable loop,
so counting diverged Monte Carlo runs tests λ, not the MS boundary.

Margins: :func:`jitter_margin_s` (the largest spread, uniform or two-point family, MS or mean
criterion), :func:`ms_gain_margin` (the largest gain multiplier K under a given law) and
:func:`jitter_stability_map` (ρ over speed × K × spread); :func:`jitter_analysis` is the
one-row-per-speed table for the ``timing`` kind.

Validated (tests/test_jump_linear.py) against the constant-delay DelayedLoop (one atom: ρ(𝒜) =
ρ(A)² to 1e-12), an independent solve_ivp loop (zero jitter, white and sinusoidal torque), a
numpy Monte Carlo of the jump system, and the nonlinear simulator's Monte Carlo with per-update
execution times (10,000 scenarios at each of 250, 388, 500 rad/s: within 3 SE).

A continuous delay distribution is discretised on n cells of its support: one atom at each
cell's midpoint carrying the CDF mass of the cell (:meth:`DelayDistribution.grid`), so the
analysis of the grid converges to that of the continuous law as n grows (O(1/n²) for smooth
ρ(τ); tested).

Delays: τ = C (policy "asap"), or τ = max(D, C) (policy "fixed" with fixed delay D < T).
Not modelled: competing tasks (interrupt latency makes the delays correlated from pulse to
pulse: an :class:`~edcjax.timing.Interference` is refused), overruns, correlated delays (a
``sequence`` execution time is deterministic and periodic, not i.i.d.: refused), the
time-driven baseline (whose delay acts on a time grid, not on the pulse grid).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.special

from .motor import MotorParams

__all__ = [
    "DelayDistribution",
    "JumpLinearLoop",
    "jitter_analysis",
    "jitter_margin_s",
    "jitter_stability_map",
    "ms_gain_margin",
]


# --------------------------------------------------------------------------------------
# delay distributions
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DelayDistribution:
    """A discrete distribution of the per-update delay τ: atoms ``delays_s`` [s] with
    probabilities ``probabilities`` (normalised, > 0). ``label`` says where it came from."""

    delays_s: np.ndarray
    probabilities: np.ndarray
    label: str = "discrete"
    bounds_s: tuple[float, float] | None = None  # the continuous law's support, for a grid

    def __post_init__(self):
        d = np.atleast_1d(np.asarray(self.delays_s, dtype=np.float64)).reshape(-1)
        p = np.atleast_1d(np.asarray(self.probabilities, dtype=np.float64)).reshape(-1)
        if d.size == 0 or d.shape != p.shape:
            raise ValueError(f"delays_s and probabilities must be non-empty and of equal length, got "
                             f"{d.size} and {p.size}")
        if not (np.all(np.isfinite(d)) and np.all(d >= 0)):
            raise ValueError(f"delays_s must be finite and >= 0, got {d}")
        if not (np.all(np.isfinite(p)) and np.all(p >= 0) and p.sum() > 0):
            raise ValueError(f"probabilities must be finite, >= 0 and not all 0, got {p}")
        keep = p > 0  # atoms without mass change nothing; dropping them keeps 𝒜 small
        object.__setattr__(self, "delays_s", d[keep])
        object.__setattr__(self, "probabilities", p[keep] / p[keep].sum())

    # constructors -----------------------------------------------------------------------
    @classmethod
    def constant(cls, delay_s: float) -> DelayDistribution:
        return cls(np.array([float(delay_s)]), np.array([1.0]), "constant")

    @classmethod
    def discrete(cls, delays_s, weights=None) -> DelayDistribution:
        d = np.asarray(delays_s, dtype=np.float64).reshape(-1)
        w = np.ones_like(d) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
        return cls(d, w, "discrete")

    @classmethod
    def two_point(cls, low_s: float, high_s: float, p_high: float = 0.5) -> DelayDistribution:
        return cls(np.array([float(low_s), float(high_s)]), np.array([1.0 - p_high, p_high]), "two_point")

    @classmethod
    def grid(cls, cdf, low_s: float, high_s: float, n: int, label: str = "grid") -> DelayDistribution:
        """A continuous law on [low, high] on ``n`` equal cells: atoms at the cell midpoints
        with the CDF mass of each cell (``cdf`` vectorised; mass outside is dropped, so
        ``cdf`` must be 0 at ``low`` and 1 at ``high`` for a complete law)."""
        n = int(n)
        if n < 1:
            raise ValueError(f"n_grid must be >= 1, got {n}")
        lo, hi = float(low_s), float(high_s)
        if not hi > lo:
            return cls.constant(lo)
        edges = np.linspace(lo, hi, n + 1)
        mass = np.diff(np.asarray(cdf(edges), dtype=np.float64))
        return cls(0.5 * (edges[:-1] + edges[1:]), np.maximum(mass, 0.0), label, (lo, hi))

    @classmethod
    def uniform(cls, low_s: float, high_s: float, n: int = 64) -> DelayDistribution:
        """Uniform on [low, high] on ``n`` grid cells (equal masses at the cell midpoints)."""
        lo, hi = float(low_s), float(high_s)
        return cls.grid(lambda x: np.clip((x - lo) / max(hi - lo, 1e-300), 0.0, 1.0), lo, hi, n, "uniform")

    @classmethod
    def from_execution_time(cls, execution, n_grid: int = 64) -> DelayDistribution:
        """The delay law of an :class:`edcjax.timing.ExecutionTime` (asap policy, no competing
        tasks: τ = C), from its sampling formulas (docs/timing.md §1).

        constant → one atom b; discrete → its atoms and normalised weights; uniform,
        normal (truncated at ±3σ, clipped at 0: the clipped mass is an atom at 0) and
        exponential (truncated at 10 s) → ``n_grid`` cells (:meth:`grid`); sequence →
        ValueError (deterministic and periodic, not i.i.d.).
        """
        kind = str(getattr(execution, "distribution", "constant"))
        b = float(np.asarray(getattr(execution, "base_s", 0.0)))
        s = float(np.asarray(getattr(execution, "spread_s", 0.0) or 0.0))
        if not (math.isfinite(b) and b >= 0 and math.isfinite(s) and s >= 0):
            raise ValueError(f"execution time: base_s and spread_s must be finite and >= 0, got {b}, {s}")
        if kind == "constant" or (kind in ("uniform", "normal", "exponential") and s == 0.0):
            return cls.constant(b)
        if kind == "discrete":
            vals = getattr(execution, "values_s", None)
            if vals is None:
                raise ValueError("execution time: distribution 'discrete' needs values_s")
            w = getattr(execution, "weights", None)
            out = cls.discrete(np.asarray(vals), None if w is None else np.asarray(w))
            return cls(out.delays_s, out.probabilities, "discrete")
        if kind == "uniform":
            return cls.uniform(b, b + s, n_grid)
        if kind == "normal":
            lo_t, hi_t = b - 3.0 * s, b + 3.0 * s
            z = scipy.special.ndtr(np.array([-3.0, 3.0]))

            def cdf(x):
                return (scipy.special.ndtr((np.asarray(x) - b) / s) - z[0]) / (z[1] - z[0])

            lo = max(lo_t, 0.0)
            g = cls.grid(cdf, lo, hi_t, n_grid, "normal")
            d, p = g.delays_s, g.probabilities * (1.0 - float(cdf(lo)))
            if lo > lo_t:  # max(0, ·): the mass below 0 sits at exactly 0
                d, p = np.concatenate([[0.0], d]), np.concatenate([[float(cdf(lo))], p])
            return cls(d, p, "normal", (lo, hi_t))
        if kind == "exponential":
            top = 1.0 - math.exp(-10.0)
            return cls.grid(lambda x: np.clip((1.0 - np.exp(-(np.asarray(x) - b) / s)) / top, 0.0, 1.0),
                            b, b + 10.0 * s, n_grid, "exponential")
        if kind == "sequence":
            raise ValueError("execution time: distribution 'sequence' is a deterministic periodic delay, "
                             "not i.i.d.; use 'discrete' with the same values for the jump-linear analysis")
        raise ValueError(f"execution time: unknown distribution {kind!r}")

    # properties -------------------------------------------------------------------------
    def mean_s(self) -> float:
        return float(self.probabilities @ self.delays_s)

    def std_s(self) -> float:
        m = self.mean_s()
        return float(math.sqrt(max(self.probabilities @ (self.delays_s - m) ** 2, 0.0)))

    def support_s(self) -> tuple[float, float]:
        """(min, max) of the atoms: what the analysis sees."""
        return float(self.delays_s.min()), float(self.delays_s.max())

    def law_support_s(self) -> tuple[float, float]:
        """The support of the law itself: a grid's continuous [low, high] (its atoms are the
        cell midpoints, inside it), else the atoms' range."""
        return self.support_s() if self.bounds_s is None else tuple(map(float, self.bounds_s))

    def __len__(self) -> int:
        return int(self.delays_s.size)


def _as_distribution(delays, n_grid: int) -> DelayDistribution:
    if isinstance(delays, DelayDistribution):
        return delays
    if hasattr(delays, "distribution") and hasattr(delays, "base_s"):  # an ExecutionTime
        return DelayDistribution.from_execution_time(delays, n_grid)
    if hasattr(delays, "execution") and hasattr(delays, "policy"):  # an UpdateTiming
        return _from_update_timing(delays, n_grid)
    arr = np.asarray(delays, dtype=np.float64)
    if arr.ndim == 0:
        return DelayDistribution.constant(float(arr))
    return DelayDistribution.discrete(arr)


def _from_update_timing(timing, n_grid: int) -> DelayDistribution:
    """τ of an :class:`edcjax.timing.UpdateTiming`: asap → τ = C; fixed → τ = max(D, C)
    (item 3), a constant D when no execution time exceeds it. Competing tasks are refused."""
    if getattr(timing, "interference", None) is not None:
        raise ValueError("timing.interference: the jump-linear analysis models the execution time alone "
                         "(competing tasks make the delays correlated across pulses)")
    dist = DelayDistribution.from_execution_time(timing.execution, n_grid)
    if str(timing.policy) == "fixed":
        D = float(np.asarray(timing.fixed_delay_s))
        d = np.maximum(dist.delays_s, D)
        b = None if dist.bounds_s is None else tuple(max(x, D) for x in dist.bounds_s)
        return DelayDistribution(d, dist.probabilities, "fixed", b)
    return dist


# --------------------------------------------------------------------------------------
# the jump-linear loop
# --------------------------------------------------------------------------------------
def _check_sines(sines) -> None:
    for sine in sines:
        unknown = set(sine) - {"amplitude_Nm", "freq_rad_per_rad", "phase_rad"}
        missing = {"amplitude_Nm", "freq_rad_per_rad"} - set(sine)
        if unknown or missing:
            what = (f"unknown key(s) {sorted(unknown)}" if unknown else f"missing key(s) {sorted(missing)}")
            raise ValueError(f"sines: {what}; the keys are amplitude_Nm and freq_rad_per_rad "
                             "(the phase is uniformly random)")


def _spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


class JumpLinearLoop:
    """The linearised event-driven loop at (motor, controller, ω_e, PPR) with i.i.d. random
    delays τ_k ~ ``delays`` (module docstring).

    Args:
        motor, controller, speed_rad_s, ppr, gain: as :class:`~edcjax.linear.DelayedLoop`.
        delays: a :class:`DelayDistribution`, an :class:`edcjax.timing.ExecutionTime`, an
            :class:`edcjax.timing.UpdateTiming`, a float (constant) or a sequence of
            equally likely delays [s].
        n_grid: cells for a continuous execution-time law.

    Raises ValueError (naming ``delays_s``) if the support reaches the pulse period.

    Example:
        >>> from edcjax import hc2
        >>> jl = JumpLinearLoop(MotorParams(), hc2(), 388.0, DelayDistribution.uniform(0.0, 8e-3, 32))
        >>> jl.ms_spectral_radius() < 1.0
        True
    """

    def __init__(self, motor: MotorParams, controller, speed_rad_s: float, delays, *, ppr: int = 1,
                 gain: float = 1.0, n_grid: int = 64, loop=None):
        from .linear import DelayedLoop  # at call time: edcjax.linear re-exports this module

        # ``loop``: a DelayedLoop of the same (motor, controller, ω_e, PPR), reused in sweeps
        # (its linearisation and H's coefficients are the costly part of the construction).
        self.loop = DelayedLoop(motor, controller, speed_rad_s, ppr=ppr) if loop is None else loop
        self.distribution = _as_distribution(delays, n_grid)
        self.speed_rad_s = self.loop.speed_rad_s
        self.period_s = self.loop.period_s
        self.gain = float(gain)
        lo, hi = self.distribution.support_s()
        # τ = T exactly is the next pulse itself (DelayedLoop maps it to m = 1): refused too.
        if hi >= self.period_s * (1.0 - 1e-12):
            raise ValueError(
                f"delays_s: the delay support [{lo:.6g}, {hi:.6g}] s reaches the pulse period "
                f"T = {self.period_s:.6g} s at {self.speed_rad_s:g} rad/s, PPR {self.loop.ppr}; the "
                "jump-linear analysis needs every delay < T (a longer execution is an overrun)")
        self.delays_s = self.distribution.delays_s
        self.probabilities = self.distribution.probabilities
        self.A = np.stack([self.loop.matrix(float(t), self.gain) for t in self.delays_s])
        self.n_states = self.A.shape[1]
        # the white torque noise column: ZOH of B_d over the whole pulse distance
        E = np.zeros(self.n_states)
        E[:2] = self._zoh_augmented(self.loop.pulse_distance_rad, 0.0)[3]
        self.E = E

    # helpers -----------------------------------------------------------------------------
    def _zoh_augmented(self, angle_rad: float, nu_rad_per_rad: float):
        """(Φ, G, Γ_u, Γ_d, Rot) over ``angle_rad`` of the continuous system
        d/dθ (x, s, c, u, d) with ṡ = ν c, ċ = −ν s, u and d held, torque s + d:
        the exact response of the plant to a unit sine (through (s, c)), the held voltage
        and a held torque."""
        lin = self.loop.linearisation
        M = np.zeros((6, 6))
        M[:2, :2] = lin.A
        M[:2, 2] = lin.B_d  # the sinusoid's torque a·s enters as a load
        M[:2, 4] = lin.B_u
        M[:2, 5] = lin.B_d
        M[2, 3] = nu_rad_per_rad
        M[3, 2] = -nu_rad_per_rad
        Ex = scipy.linalg.expm(M * angle_rad) if angle_rad > 0 else np.eye(6)
        return Ex[:2, :2], Ex[:2, 2:4], Ex[:2, 4], Ex[:2, 5], Ex[2:4, 2:4]

    def sine_input(self, nu_rad_per_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, R): F[i] (n, 2) the effect of o_k = (sin, cos)(ν θ_k + φ) (unit amplitude) on
        X_{k+1} under delay τ_i, exact over both sub-intervals; R (2, 2) the rotation of o
        over one pulse distance."""
        nu = float(nu_rad_per_rad)
        dth = self.loop.pulse_distance_rad
        F = np.zeros((len(self.delays_s), self.n_states, 2))
        for i, tau in enumerate(self.delays_s):
            alpha = min(self.speed_rad_s * float(tau), dth)
            Phi1, G1, _, _, R1 = self._zoh_augmented(alpha, nu)
            Phi2, G2, _, _, _ = self._zoh_augmented(dth - alpha, nu)
            F[i, :2] = Phi2 @ G1 + G2 @ R1
        c, s = math.cos(nu * dth), math.sin(nu * dth)
        R = np.array([[c, s], [-s, c]])  # (sin, cos)(x + νΔθ) = R (sin, cos)(x)
        return F, R

    # moments -----------------------------------------------------------------------------
    def mean_matrix(self) -> np.ndarray:
        """Ā = Σ p_i A_i (first moment)."""
        return np.tensordot(self.probabilities, self.A, axes=1)

    def second_moment_operator(self) -> np.ndarray:
        """𝒜 = Σ p_i A_i ⊗ A_i, acting on vec P (n² × n²)."""
        return sum(p * np.kron(A, A) for p, A in zip(self.probabilities, self.A))

    def ms_spectral_radius(self) -> float:
        """ρ(𝒜): mean-square stable iff < 1."""
        return _spectral_radius(self.second_moment_operator())

    def mean_spectral_radius(self) -> float:
        """ρ(Ā): mean (first-moment) stable iff < 1; ρ(Ā)² ≤ ρ(𝒜)."""
        return _spectral_radius(self.mean_matrix())

    def moment_spectral_radius(self, order: int) -> float:
        """ρ(Σ p_i A_i^{⊗order}): the decay rate of the order-th moments of X (1: ρ(Ā), 2:
        ρ(𝒜)). ``order = 4`` says whether a Monte Carlo's standard error means anything: the
        variance of a window mean square is a fourth moment, so an MS-stable loop with
        ρ₄ ≥ 1 has per-scenario mean squares of unbounded variance (heavy tails; near the MS
        boundary), and "within 3 SE" is then no test. Refused above n^order = 4096."""
        order = int(order)
        if order < 1 or self.n_states ** order > 4096:
            raise ValueError(f"order must be >= 1 with n_states**order <= 4096, got {order} "
                             f"(n_states = {self.n_states})")
        total = 0.0
        for p, A in zip(self.probabilities, self.A):
            K = A
            for _ in range(order - 1):
                K = np.kron(K, A)
            total = total + p * K
        return _spectral_radius(np.asarray(total))

    def lyapunov_exponent(self, n_pulses: int = 20_000, *, seed: int = 0, n_paths: int = 8) -> float:
        """The top Lyapunov exponent λ [per pulse] of the random product A(τ_k) … A(τ_1),
        estimated by ``n_paths`` renormalised products of ``n_pulses`` i.i.d. draws (after
        n_pulses/10 uncounted ones; numpy, seeded): the loop is *almost surely* stable iff
        λ < 0. Always λ ≤ ½ log ρ(𝒜) (Jensen), so an MS-unstable loop may still have almost
        every sample path decay: a Monte Carlo that counts diverged runs measures λ, not
        ρ(𝒜). One atom: log ρ(A).
        Statistical error ≈ std/√(n_pulses·n_paths); not for a 1e-12 comparison."""
        rng = np.random.default_rng(int(seed))
        n, n_pulses = self.n_states, int(n_pulses)
        # The state's units differ by orders of magnitude (s, rad/s, V), so the start vector's
        # projection is far from the top direction: the first tenth of the product only
        # aligns it and is not counted (otherwise a log-of-constant/n bias remains).
        burn = n_pulses // 10
        X = rng.standard_normal((int(n_paths), n))
        X /= np.linalg.norm(X, axis=1, keepdims=True)
        log_growth = np.zeros(int(n_paths))
        for k in range(burn + n_pulses):
            idx = rng.choice(len(self.probabilities), size=int(n_paths), p=self.probabilities)
            X = np.einsum("pij,pj->pi", self.A[idx], X)
            norm = np.linalg.norm(X, axis=1)
            if k >= burn:
                log_growth += np.log(norm)
            X /= norm[:, None]
        return float(np.mean(log_growth) / n_pulses)

    def constant_delay_spectral_radius(self, delay_s: float | None = None) -> float:
        """ρ(A(τ)) of the constant-delay loop, at the mean delay by default (the analysis that
        ignores the jitter)."""
        tau = self.distribution.mean_s() if delay_s is None else float(delay_s)
        return self.loop.spectral_radius(tau, self.gain)

    def stationary_covariance(self, *, torque_variance_Nm2: float = 0.0,
                              sines: Sequence[dict] = ()) -> np.ndarray:
        """The stationary E X Xᵀ (n × n) under white per-pulse torque noise of variance
        ``torque_variance_Nm2`` [N²·m²] and independent sinusoids with uniformly random phase
        (dicts with ``amplitude_Nm`` and ``freq_rad_per_rad``, as :meth:`Disturbance.build`).

        Returns an all-inf matrix if the loop is not mean-square stable (ρ(𝒜) ≥ 1).
        """
        n = self.n_states
        _check_sines(sines)
        Aop = self.second_moment_operator()
        if _spectral_radius(Aop) >= 1.0:
            return np.full((n, n), np.inf)
        Q = float(torque_variance_Nm2) * np.outer(self.E, self.E)
        Abar = self.mean_matrix()
        for sine in sines:
            a2 = float(sine["amplitude_Nm"]) ** 2
            F, R = self.sine_input(float(sine["freq_rad_per_rad"]))
            Poo = 0.5 * a2 * np.eye(2)
            Fbar = np.tensordot(self.probabilities, F, axes=1)
            # P_xo = Ā P_xo Rᵀ + F̄ P_oo Rᵀ; vec(Ā X Rᵀ) = (R ⊗ Ā) vec X (column-major vec)
            rhs = (Fbar @ Poo @ R.T).reshape(-1, order="F")
            Pxo = np.linalg.solve(np.eye(2 * n) - np.kron(R, Abar), rhs).reshape((n, 2), order="F")
            for p, A, Fi in zip(self.probabilities, self.A, F):
                cross = A @ Pxo @ Fi.T
                Q = Q + p * (cross + cross.T + Fi @ Poo @ Fi.T)
        vecP = np.linalg.solve(np.eye(n * n) - Aop, Q.reshape(-1, order="F"))
        P = vecP.reshape((n, n), order="F")
        return 0.5 * (P + P.T)

    def second_moment_trajectory(self, n_pulses: int, *, torque_variance_Nm2: float = 0.0,
                                 sines: Sequence[dict] = ()) -> np.ndarray:
        """E e_θ,k² [rad²] at pulses k = 1 … n_pulses from rest (X_0 = 0: the simulator's start
        at the operating point, with the sinusoid at its random phase from θ = 0): the
        transient the settling window must outlast, by the moment recursions of the
        module docstring run forward instead of solved for the fixed point."""
        n = self.n_states
        _check_sines(sines)
        P = np.zeros((n, n))
        parts = []
        for sine in sines:
            F, R = self.sine_input(float(sine["freq_rad_per_rad"]))
            parts.append((F, R, 0.5 * float(sine["amplitude_Nm"]) ** 2 * np.eye(2), np.zeros((n, 2))))
        Qw = float(torque_variance_Nm2) * np.outer(self.E, self.E)
        Abar = self.mean_matrix()
        out = np.empty(int(n_pulses))
        for k in range(int(n_pulses)):
            Pn = Qw + sum(p * A @ P @ A.T for p, A in zip(self.probabilities, self.A))
            new_parts = []
            for F, R, Poo, Pxo in parts:
                for p, A, Fi in zip(self.probabilities, self.A, F):
                    cross = A @ Pxo @ Fi.T
                    Pn = Pn + p * (cross + cross.T + Fi @ Poo @ Fi.T)
                Fbar = np.tensordot(self.probabilities, F, axes=1)
                new_parts.append((F, R, Poo, (Abar @ Pxo + Fbar @ Poo) @ R.T))
            P, parts = 0.5 * (Pn + Pn.T), new_parts
            out[k] = self.speed_rad_s ** 2 * P[0, 0]
        return out

    def expected_window_mean_square_rad2(self, settle_pulses: int, window_pulses: int, **disturbance) -> float:
        """E of (1/W) Σ e_θ,k² over pulses settle + 1 … settle + W from rest: what a Monte
        Carlo of the simulator with ``Window(print_updates=W, settle_updates=settle)``
        estimates, transient included."""
        traj = self.second_moment_trajectory(int(settle_pulses) + int(window_pulses), **disturbance)
        return float(np.mean(traj[int(settle_pulses):]))

    def position_error_variance_rad2(self, **disturbance) -> float:
        """Stationary E e_θ² [rad²], e_θ = ω_e Δt (eq. 5), under
        :meth:`stationary_covariance`'s disturbance (the mean is 0: the variance)."""
        return float(self.speed_rad_s ** 2 * self.stationary_covariance(**disturbance)[0, 0])

    def position_error_std_rad(self, **disturbance) -> float:
        """√ of :meth:`position_error_variance_rad2`. A disturbance the sampled loop cannot see
        (ν Δθ a multiple of 2π: a whole number of periods per pulse) leaves a variance at the
        rounding level (≈ 1e-22 rad² against 1e-8 for ν = 0.2), which may come out negative:
        it is read as 0."""
        return math.sqrt(max(self.position_error_variance_rad2(**disturbance), 0.0))


# --------------------------------------------------------------------------------------
# jitter margin
# --------------------------------------------------------------------------------------
_FAMILIES = ("uniform", "two_point")


def _family(family: str, base_s: float, spread_s: float, n_grid: int) -> DelayDistribution:
    if family == "uniform":
        return DelayDistribution.uniform(base_s, base_s + spread_s, n_grid)
    if family == "two_point":
        return DelayDistribution.two_point(base_s, base_s + spread_s)
    raise ValueError(f"family must be one of {_FAMILIES}, got {family!r}")


def jitter_margin_s(motor: MotorParams, controller, speed_rad_s: float, *, base_s: float = 0.0,
                    family: str = "uniform", criterion: str = "mean_square", ppr: int = 1,
                    gain: float = 1.0, n_grid: int = 32, n_scan: int = 24,
                    tol_fraction: float = 1e-9, loop=None) -> tuple[float, str]:
    """The jitter margin: the largest spread s such that the delay law of ``family`` on
    [base, base + s] (``"uniform"``: uniform; ``"two_point"``: τ = base or base + s, ½ each)
    is stable for every spread in [0, s).

    ``criterion``: ``"mean_square"`` (ρ(𝒜) < 1, the margin) or ``"mean"`` (ρ(Ā) < 1, the
    first-moment radius, always ≥ the mean-square one). Scans s over [0, T − base) on
    ``n_scan`` points (T the pulse period, the admissible range; a stable pocket narrower than
    T/n_scan beyond an unstable one is not looked for) and refines the first crossing of
    ρ = 1 by brentq to ``tol_fraction``·T. Returns (s [s], note): 0 with
    "unstable at zero spread" if the loop is unstable at τ = base; inf with a note if stable
    over the whole admissible range.
    """
    if criterion not in ("mean_square", "mean"):
        raise ValueError(f"criterion must be 'mean_square' or 'mean', got {criterion!r}")
    from .linear import DelayedLoop

    _family(family, 0.0, 0.0, 1)  # validate the name before any work
    if loop is None:  # ``loop``: a DelayedLoop of the same arguments, reused in sweeps
        loop = DelayedLoop(motor, controller, speed_rad_s, ppr=ppr)
    T = loop.period_s
    base = float(base_s)
    if not (math.isfinite(base) and 0.0 <= base < T):
        raise ValueError(f"base_s must be in [0, T = {T:.6g} s), got {base_s}")
    top = (T - base) * (1.0 - 1e-9)

    def f(s):
        jl = JumpLinearLoop(motor, controller, speed_rad_s, _family(family, base, s, n_grid), gain=gain,
                            loop=loop)
        r = jl.ms_spectral_radius() if criterion == "mean_square" else jl.mean_spectral_radius()
        return r - 1.0

    if f(0.0) >= 0:
        return 0.0, "unstable at zero spread"
    grid = np.linspace(0.0, top, int(n_scan))
    for lo, hi in itertools.pairwise(grid):
        if f(hi) >= 0:
            s = scipy.optimize.brentq(f, lo, hi, xtol=tol_fraction * T, rtol=1e-12)
            return float(s), "first crossing of rho = 1"
    return math.inf, "stable for every spread below the pulse period"


def ms_gain_margin(motor: MotorParams, controller, speed_rad_s: float, delays, *, ppr: int = 1,
                   gain_max: float = 100.0, n_grid: int = 400, n_atoms: int = 32,
                   loop=None) -> tuple[float, float]:
    """The largest loop-gain multiplier K of H (as the root loci of figs 2–3) such that the
    jump-linear loop with i.i.d. delays ``delays`` is mean-square stable for every gain in
    (0, K), and the same for the first moment: (K_ms, K_mean), K_ms ≤ K_mean.

    The jitter counterpart of :meth:`DelayedLoop.max_stable_gain` (same scan: ``n_grid``
    points of (0, gain_max], brentq on the first crossing; one atom gives its K for both):
    each A_i(K) = M0_i + K dM_i is affine in K (only the rows fed by Δu scale), so every atom
    is assembled twice. NaN if unstable at small K, inf if stable up to ``gain_max``.
    ``n_atoms``: cells for a continuous execution-time law.
    """
    from .linear import DelayedLoop

    if loop is None:
        loop = DelayedLoop(motor, controller, speed_rad_s, ppr=ppr)
    jl0 = JumpLinearLoop(motor, controller, speed_rad_s, delays, gain=0.0, n_grid=n_atoms, loop=loop)
    M0 = jl0.A
    dM = JumpLinearLoop(motor, controller, speed_rad_s, jl0.distribution, gain=1.0, loop=loop).A - M0
    p = jl0.probabilities

    def rho_ms(k):
        return _spectral_radius(sum(pi * np.kron(a, a) for pi, a in zip(p, M0 + k * dM))) - 1.0

    def rho_mean(k):
        return _spectral_radius(np.tensordot(p, M0 + k * dM, axes=1)) - 1.0

    ks = np.linspace(0.0, float(gain_max), int(n_grid))[1:]
    out = []
    for f in (rho_ms, rho_mean):
        lo = ks[0] * 1e-3  # K → 0: the plant's integrator pole at 1; start just above it
        if f(lo) >= 0:
            out.append(math.nan)
            continue
        k_out = math.inf
        for k in ks:
            if f(k) >= 0:
                k_out = float(scipy.optimize.brentq(f, lo, k, xtol=1e-10, rtol=1e-10))
                break
            lo = k
        out.append(k_out)
    return out[0], out[1]


# --------------------------------------------------------------------------------------
# pandas-friendly front end (for the `timing` kind)
# --------------------------------------------------------------------------------------
def jitter_analysis(motor: MotorParams, controller, speeds_rad_s, execution, *, ppr: int = 1,
                    n_grid: int = 64, sines: Sequence[dict] = (), torque_variance_Nm2: float = 0.0,
                    margins: bool = True, almost_sure: bool = False, label: str | None = None):
    """The jump-linear analysis of the loop with per-pulse execution time ``execution`` (an
    :class:`edcjax.timing.ExecutionTime`, an :class:`edcjax.timing.UpdateTiming` or a
    :class:`DelayDistribution`) at each speed, as a pandas DataFrame, one row per speed:

    controller, speed_rad_s, ppr, pulse_period_s, distribution, n_atoms, delay_mean_s,
    delay_std_s, delay_min_s, delay_max_s, rho_ms (ρ(𝒜) = ρ(Σ p_i A_i ⊗ A_i), the radius of the
    second moment: a SQUARED-radius quantity), rho_ms_root (√ρ(𝒜), the per-pulse growth of the
    RMS state, the one to compare with the next two), rho_mean (ρ(Ā)),
    rho_constant_mean_delay (ρ(A(E τ))), ms_stable (ρ(𝒜) < 1 ⇔ √ρ(𝒜) < 1), e_theta_std_rad (stationary, under
    ``sines``/``torque_variance_Nm2``; NaN without a disturbance, inf if MS unstable),
    e_theta_std_constant_rad (the same at the constant mean delay), and with ``margins``
    jitter_margin_ms_s / jitter_margin_mean_s (uniform family from the law's lower end,
    :meth:`DelayDistribution.law_support_s`) and jitter_margin_ms_two_point_s, and with
    ``almost_sure`` lyapunov_per_pulse (:meth:`JumpLinearLoop.lyapunov_exponent`, 5,000 pulses ×
    8 paths: λ < 0 ⇔ almost surely stable; the column a Monte Carlo of divergences checks). A
    speed whose
    pulse period the support reaches gets NaNs and ``note`` says why (it is data, not an
    error, so that a sweep runs through).
    """
    import pandas as pd

    from .linear import DelayedLoop

    rows = []
    speeds = np.atleast_1d(np.asarray(speeds_rad_s, dtype=np.float64))
    dist = _as_distribution(execution, n_grid)
    name = label or type(controller).__name__
    has_dist = bool(sines) or float(torque_variance_Nm2) > 0
    for w in speeds:
        w = float(w)
        loop = DelayedLoop(motor, controller, w, ppr=ppr)
        T = loop.period_s
        lo, hi = dist.support_s()
        base = dist.law_support_s()[0]
        row = {"controller": name, "speed_rad_s": w, "ppr": int(ppr), "pulse_period_s": T,
               "distribution": dist.label, "n_atoms": len(dist), "delay_mean_s": dist.mean_s(),
               "delay_std_s": dist.std_s(), "delay_min_s": lo, "delay_max_s": hi}
        try:
            jl = JumpLinearLoop(motor, controller, w, dist, loop=loop)
        except ValueError as exc:
            row.update(rho_ms=math.nan, rho_ms_root=math.nan, rho_mean=math.nan, rho_constant_mean_delay=math.nan,
                       ms_stable=False, e_theta_std_rad=math.nan, e_theta_std_constant_rad=math.nan,
                       note=str(exc))
            if margins:
                row.update(jitter_margin_ms_s=math.nan, jitter_margin_mean_s=math.nan,
                           jitter_margin_ms_two_point_s=math.nan)
            rows.append(row)
            continue
        rms = jl.ms_spectral_radius()
        row.update(rho_ms=rms, rho_ms_root=math.sqrt(rms), rho_mean=jl.mean_spectral_radius(),
                   rho_constant_mean_delay=jl.constant_delay_spectral_radius(), ms_stable=rms < 1.0)
        if has_dist:
            kw = {"sines": tuple(sines), "torque_variance_Nm2": torque_variance_Nm2}
            row["e_theta_std_rad"] = jl.position_error_std_rad(**kw)
            const = JumpLinearLoop(motor, controller, w, DelayDistribution.constant(dist.mean_s()), loop=loop)
            row["e_theta_std_constant_rad"] = const.position_error_std_rad(**kw)
        else:
            row["e_theta_std_rad"] = row["e_theta_std_constant_rad"] = math.nan
        row["note"] = "" if rms < 1.0 else "mean-square unstable"
        if almost_sure:
            row["lyapunov_per_pulse"] = jl.lyapunov_exponent(5_000)
        if margins:
            ms, _ = jitter_margin_s(motor, controller, w, base_s=base, ppr=ppr, loop=loop)
            mean, _ = jitter_margin_s(motor, controller, w, base_s=base, ppr=ppr, loop=loop, criterion="mean")
            two, _ = jitter_margin_s(motor, controller, w, base_s=base, ppr=ppr, loop=loop, family="two_point")
            row.update(jitter_margin_ms_s=ms, jitter_margin_mean_s=mean, jitter_margin_ms_two_point_s=two)
        rows.append(row)
    return pd.DataFrame(rows)


def jitter_stability_map(motor: MotorParams, controller, speeds_rad_s, spread_fractions, *,
                         base_fraction: float = 0.0, family: str = "uniform", gains=(1.0,),
                         ppr: int = 1, n_grid: int = 32, label: str | None = None):
    """ρ(𝒜) and ρ(Ā) over (speed, gain multiplier K, spread) for the delay family ``family`` on
    [base, base + spread], base and spread given as fractions of each speed's pulse period
    (so one grid serves every speed; base + spread must stay < 1). A long pandas table:
    controller, speed_rad_s, gain, pulse_period_s, base_s, spread_s, spread_fraction (s / T), rho_ms
    (ρ(𝒜), squared-radius), rho_ms_root (√ρ(𝒜), comparable with rho_mean), rho_mean, ms_stable,
    mean_stable — the mean-square stability boundary is the contour
    rho_ms = 1 (for a figure: spread against speed or gain)."""
    import pandas as pd

    from .linear import DelayedLoop

    _family(family, 0.0, 0.0, 1)
    fr = np.asarray(spread_fractions, dtype=np.float64).reshape(-1)
    if not (0.0 <= base_fraction and np.all(fr >= 0) and np.all(base_fraction + fr < 1.0)):
        raise ValueError(f"spread_fractions: base_fraction + spread must lie in [0, 1) of the pulse period, got "
                         f"base {base_fraction} and spreads {fr.min():g} … {fr.max():g}")
    rows = []
    for w in np.atleast_1d(np.asarray(speeds_rad_s, dtype=np.float64)):
        loop = DelayedLoop(motor, controller, float(w), ppr=ppr)
        T = loop.period_s
        for g in gains:
            for f in fr:
                jl = JumpLinearLoop(motor, controller, float(w), _family(family, base_fraction * T, f * T, n_grid),
                                    gain=float(g), loop=loop)
                r_ms, r_m = jl.ms_spectral_radius(), jl.mean_spectral_radius()
                rows.append((label or type(controller).__name__, float(w), float(g), T, base_fraction * T,
                             float(f) * T, float(f), r_ms, math.sqrt(r_ms), r_m, r_ms < 1.0, r_m < 1.0))
    return pd.DataFrame(rows, columns=["controller", "speed_rad_s", "gain", "pulse_period_s", "base_s", "spread_s",
                                       "spread_fraction", "rho_ms", "rho_ms_root", "rho_mean", "ms_stable",
                                       "mean_stable"])
