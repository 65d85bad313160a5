"""Speed profiles ω_r(θ): the reference written in the spatial domain (docs/startup.md §1).

A :class:`SpeedProfile` has m + 1 speeds ω_0 … ω_m, m ramp start angles a_i and m ramp
lengths Θ_i. With x_i(θ) = clip((θ − a_i)/Θ_i, 0, 1)::

    ω_r(θ)² = ω_0² + Σ_i (ω_i² − ω_(i−1)²) · S(x_i(θ))

S(x) = x (``shape="linear"``: the trapezoid, constant acceleration in time) or
S(x) = 3x² − 2x³ (``shape="s_curve"``: the jerk-limited ramp). The reference time is
t_r(θ) = ∫₀^θ dφ/ω_r(φ) (the paper's spatial reference, eq. 3, generalised), the
feed-forward eq. (6) gains the acceleration term K_a a_r with a_r = ω_r dω_r/dθ and
K_a = R J / k (docs/startup.md §1).

The profile is a piecewise function of 2m + 1 *pieces*: hold 0 (ω_0, up to a_1), ramp 1
(a_1 … a_1 + Θ_1), hold 1 (ω_1), …, ramp m, hold m (ω_m, to +∞). Hold 0 extends to −∞ and
hold m to +∞, so every method is defined for every angle (and time). Every quantity is
computed per piece on its intersection with the interval asked for, from *local*
coordinates (a length c₂ − c₁, a ramp coordinate x), never as the difference of two large
absolute times, so a float32 loop that sums per-pulse advances does not drift.

Write-once, batch-anywhere: the methods are written for one scenario (leaves (m+1,), (m,),
(m,)) and broadcast over leading batch axes of the leaves when the argument has the batch
shape (``θ[..., None]`` against ``(..., m)``); the loops ``jax.vmap`` over scenarios.
Every leaf is differentiable (``jax.grad`` is finite, also from standstill ω_0 = 0 where it
matters: the square roots use the safe pattern ``sqrt(where(q > 0, q, 1))``).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .timing._checks import check_nonneg as _check_nonneg
from .timing._checks import concrete as _concrete
from .timing._checks import require as _req

__all__ = ["SpeedProfile"]

_SHAPES = ("linear", "s_curve")
# Gauss–Legendre, 8 nodes on [−1, 1] (docs/startup.md §1): the S-curve ramp's 1/ω_r over a
# pulse-length piece, where ω_r² is a smooth cubic in x; the error is below 1e-15 relative.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
# Panels of 8 nodes for integrals over a whole ramp (time_at, angle_at, ramp(duration_s=),
# print_modes): 16 panels integrate a whole S-curve ramp 200 → 500 rad/s to 1e-15 relative
# (tests/test_profiles.py checks against scipy.integrate.quad).
_LONG_PANELS = 16
# Newton steps of the S-curve inverse: from s₀ = ω τ + ½ a τ² the iteration is monotone
# (t(s) is concave while accelerating, convex while decelerating); 3 steps are exact to
# rounding for the small δt of angle_advance_rad, 12 for a whole ramp (angle_at).
_NEWTON_SHORT, _NEWTON_LONG = 3, 12


def _safe_sqrt(q):
    """√q with a finite gradient at q = 0 (standstill): the gradient there is taken as 0."""
    pos = q > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, q, 1.0)), 0.0)


def _safe_div(num, den):
    """num/den, 0 where num == 0 (an empty piece, also at den = 0); ±inf where only den = 0
    (a hold at standstill of non-zero length: the reference never gets there)."""
    nz = num != 0
    return jnp.where(nz, num / jnp.where(nz, den, 1.0), 0.0)


def _excl_cumsum(x):
    """Σ_{q<p} x_q along the last axis, without ever touching x[..., -1] (which may be inf)."""
    zero = jnp.zeros_like(x[..., :1])
    return jnp.cumsum(jnp.concatenate([zero, x[..., :-1]], axis=-1), axis=-1)


def _excl_revcumsum(x):
    """Σ_{q>p} x_q along the last axis, without ever touching x[..., 0] (which may be inf)."""
    return jnp.flip(_excl_cumsum(jnp.flip(x, -1)), -1)


class SpeedProfile(eqx.Module):
    """A reference speed profile ω_r(θ) (docs/startup.md §1).

    Attributes:
        speeds_rad_s: ω_0 … ω_m, shape (..., m + 1). ω_i > 0 for i ≥ 1; ω_0 ≥ 0, where
            ω_0 = 0 (standstill) is for the start-up (docs/startup.md §4) and needs the first
            ramp at θ = 0 with ``shape="linear"`` (an S-curve from standstill never starts:
            ω_r ∝ x near x = 0, so ∫dθ/ω_r diverges). The spatial loop refuses ω_0 = 0.
        ramp_start_rad: a_1 … a_m, shape (..., m); a_1 ≥ 0, a_i + Θ_i ≤ a_(i+1).
        ramp_length_rad: Θ_1 … Θ_m, shape (..., m); Θ_i > 0.
        acceleration_gain_V_s2_per_rad: K_a of the feed-forward K_ff ω_r + K_a a_r; ``None``
            means the plant's R J / k, filled in by :class:`~edcjax.scenario.Scenario`
            (as K_ff is); 0 switches the acceleration term off.
        shape: ``"linear"`` (trapezoid) or ``"s_curve"`` (jerk-limited), static.

    Example:
        >>> p = SpeedProfile.ramp(200.0, 400.0, length_rad=300.0)
        >>> round(float(p.time_at(300.0)), 6)  # 2Θ/(ω_a + ω_b)
        1.0
    """

    speeds_rad_s: jnp.ndarray
    ramp_start_rad: jnp.ndarray
    ramp_length_rad: jnp.ndarray
    acceleration_gain_V_s2_per_rad: jnp.ndarray | None = None
    shape: str = eqx.field(static=True, default="linear")

    def __init__(self, speeds_rad_s, ramp_start_rad=None, ramp_length_rad=None,
                 acceleration_gain_V_s2_per_rad=None, shape="linear"):
        speeds = _arr(speeds_rad_s)
        if ramp_start_rad is None:
            ramp_start_rad = jnp.zeros(jnp.shape(speeds)[:-1] + (0,), jnp.result_type(speeds))
        if ramp_length_rad is None:
            ramp_length_rad = jnp.zeros(jnp.shape(speeds)[:-1] + (0,), jnp.result_type(speeds))
        self.speeds_rad_s = speeds
        self.ramp_start_rad = _arr(ramp_start_rad)
        self.ramp_length_rad = _arr(ramp_length_rad)
        self.acceleration_gain_V_s2_per_rad = (None if acceleration_gain_V_s2_per_rad is None
                                               else _arr(acceleration_gain_V_s2_per_rad))
        self.shape = shape

    def __check_init__(self):
        _req(self.shape in _SHAPES,
             f"reference.shape must be one of {list(_SHAPES)}, got {self.shape!r}")
        ns, na, nl = (jnp.shape(x) for x in (self.speeds_rad_s, self.ramp_start_rad,
                                              self.ramp_length_rad))
        _req(len(ns) >= 1, "reference.speeds_rad_s must be an array of m + 1 speeds, got a scalar")
        m = ns[-1] - 1
        _req(m >= 0, "reference.speeds_rad_s needs at least one speed")
        _req(na[-1:] == (m,), f"reference.ramp_start_rad must have {m} entries (one per ramp, "
                              f"len(speeds_rad_s) - 1), got shape {na}")
        _req(nl[-1:] == (m,), f"reference.ramp_length_rad must have {m} entries (one per ramp, "
                              f"len(speeds_rad_s) - 1), got shape {nl}")
        w = _concrete(self.speeds_rad_s)
        if w is not None:
            _req(bool(np.all(np.isfinite(w))), "reference.speeds_rad_s must be finite")
            if not np.all(w[..., 1:] > 0):
                raise ValueError("reference.speeds_rad_s[1:] must be > 0, got "
                                 f"{float(np.min(w[..., 1:])):g}")
            if not np.all(w[..., 0] >= 0):
                raise ValueError("reference.speeds_rad_s[0] must be >= 0, got "
                                 f"{float(np.min(w[..., 0])):g}")
        a, L = _concrete(self.ramp_start_rad), _concrete(self.ramp_length_rad)
        if L is not None:
            _check_nonneg("reference.ramp_length_rad", L, positive=True)
        if a is not None:
            _req(bool(np.all(np.isfinite(a))), "reference.ramp_start_rad must be finite")
            if m >= 1 and not np.all(a[..., 0] >= 0):
                raise ValueError("reference.ramp_start_rad[0] must be >= 0, got "
                                 f"{float(np.min(a[..., 0])):g}")
        if a is not None and L is not None and m >= 2:
            gap = a[..., 1:] - (a[..., :-1] + L[..., :-1])
            if not np.all(gap >= 0):
                i = int(np.argmin(np.min(gap.reshape(-1, m - 1), 0))) + 2
                raise ValueError("reference.ramp_start_rad: ramps must be ordered and not overlap "
                                 f"(a_i + Θ_i <= a_(i+1)): ramp {i} starts before ramp {i - 1} ends")
        if w is not None and bool(np.any(w[..., 0] == 0)):
            _req(m >= 1, "reference.speeds_rad_s[0] = 0 (standstill) needs a ramp: a constant "
                         "speed of 0 never moves")
            _req(self.shape == "linear",
                 "reference.shape = \"s_curve\" cannot start from standstill (speeds_rad_s[0] = 0): "
                 "ω_r ∝ x near the start, so t_r = ∫dθ/ω_r diverges; use shape = \"linear\"")
            _req(a is None or bool(np.all(a[..., 0][w[..., 0] == 0] == 0)),
                 "reference.ramp_start_rad[0] must be 0 when speeds_rad_s[0] = 0 (a hold at "
                 "standstill never ends)")
        K = _concrete(self.acceleration_gain_V_s2_per_rad)
        if K is not None:
            _req(bool(np.all(np.isfinite(K))),
                 "reference.acceleration_gain_V_s2_per_rad must be finite")

    # --- constructors -------------------------------------------------------------------
    @classmethod
    def constant(cls, speed_rad_s, *, acceleration_gain_V_s2_per_rad=None) -> SpeedProfile:
        """The constant speed ω (m = 0); t_r(θ) = θ/ω as :class:`~edcjax.scenario.ConstantSpeed`."""
        w = _arr(speed_rad_s)
        return cls(jnp.asarray(w)[..., None], acceleration_gain_V_s2_per_rad=
                   acceleration_gain_V_s2_per_rad, shape="linear")

    @classmethod
    def ramp(cls, speed_from_rad_s, speed_to_rad_s, *, start_rad=0.0, length_rad=None,
             duration_s=None, shape="linear", acceleration_gain_V_s2_per_rad=None) -> SpeedProfile:
        """One ramp from ω_a to ω_b starting at ``start_rad``, given by its angle
        ``length_rad`` or its duration ``duration_s`` (exactly one). Linear:
        Θ = (ω_a + ω_b) T / 2; S-curve: Θ = T / I with I = ∫₀¹ dx/ω_r(x) (Gauss–Legendre,
        docs/startup.md §1). Traceable in every argument."""
        _req((length_rad is None) != (duration_s is None),
             "SpeedProfile.ramp needs exactly one of length_rad and duration_s")
        wa, wb = _arr(speed_from_rad_s), _arr(speed_to_rad_s)
        speeds = jnp.stack(jnp.broadcast_arrays(wa, wb), axis=-1)
        if duration_s is not None:
            _check_nonneg("reference.ramp_s", duration_s, positive=True)
            length = _arr(duration_s)[..., None] / _unit_ramp_time(speeds[..., :1], speeds[..., 1:],
                                                                   shape)
        else:
            length = jnp.asarray(_arr(length_rad))[..., None]
        start = jnp.broadcast_to(jnp.asarray(_arr(start_rad))[..., None], jnp.shape(length))
        return cls(speeds, start, length, acceleration_gain_V_s2_per_rad, shape)

    @classmethod
    def print_modes(cls, speeds_rad_s, *, hold_s, ramp_s, shape="linear",
                    acceleration_gain_V_s2_per_rad=None) -> SpeedProfile:
        """Hold ω_0 for ``hold_s[0]``, ramp to ω_1 in ``ramp_s[0]``, hold ω_1 for
        ``hold_s[1]``, …, the last speed held to the end (docs/startup.md §1);
        ``len(hold_s) == len(ramp_s) == m``. A hold of h seconds at ω is the angle ω h (the
        exact advance of a hold); a ramp's angle as in :meth:`ramp`. With ω_0 = 0,
        ``hold_s[0]`` must be 0 (a hold at standstill covers no angle)."""
        speeds = _arr(speeds_rad_s)
        hold, ramp = _arr(hold_s), _arr(ramp_s)
        m = jnp.shape(speeds)[-1] - 1
        _req(jnp.shape(hold)[-1:] == (m,) and jnp.shape(ramp)[-1:] == (m,),
             f"reference.hold_s and reference.ramp_s must have {m} entries each (len(speeds_rad_s) "
             f"- 1), got {jnp.shape(hold)} and {jnp.shape(ramp)}")
        _check_nonneg("reference.hold_s", hold)
        _check_nonneg("reference.ramp_s", ramp, positive=True)
        w, h = _concrete(speeds), _concrete(hold)
        if w is not None and h is not None and m >= 1:
            _req(bool(np.all(h[..., 0][w[..., 0] == 0] == 0)),
                 "reference.hold_s[0] must be 0 when speeds_rad_s[0] = 0 (a hold at standstill "
                 "covers no angle)")
        length = ramp / _unit_ramp_time(speeds[..., :-1], speeds[..., 1:], shape)
        hold_rad = speeds[..., :-1] * hold
        # a_i = Σ_{j<i} (hold_j + Θ_j) + hold_i: an exclusive cumulative sum.
        start = _excl_cumsum(hold_rad + length) + hold_rad
        return cls(speeds, start, length, acceleration_gain_V_s2_per_rad, shape)

    def replace(self, **changes) -> SpeedProfile:
        """A copy with fields changed (the checks run again)."""
        return dataclasses.replace(self, **changes)

    # --- host-side properties -----------------------------------------------------------
    @property
    def n_ramps(self) -> int:
        """m, the number of ramps (static, from the leaves' shape)."""
        return int(jnp.shape(self.speeds_rad_s)[-1]) - 1

    @property
    def min_speed_rad_s(self):
        """min_i ω_i (host-side numpy; one value per scenario of a batch)."""
        return np.min(np.asarray(self.speeds_rad_s, dtype=float), axis=-1)

    @property
    def max_speed_rad_s(self):
        """max_i ω_i (host-side numpy; one value per scenario of a batch)."""
        return np.max(np.asarray(self.speeds_rad_s, dtype=float), axis=-1)

    @property
    def final_speed_rad_s(self):
        """ω_m (host-side numpy), the speed held to the end (the start-up's target ω_*)."""
        return np.asarray(self.speeds_rad_s, dtype=float)[..., -1]

    @property
    def speed_rad_s(self):
        """ω_m as a JAX value: duck typing with :class:`~edcjax.scenario.ConstantSpeed` for
        code that reads ``reference.speed_rad_s`` (the final speed)."""
        return self.speeds_rad_s[..., -1]

    @property
    def ramp_accelerations_rad_s2(self):
        """α_i = (ω_i² − ω_(i−1)²)/(2Θ_i), shape (..., m), traced: the trapezoid's constant
        acceleration in time, the S-curve's mean over the ramp's angle (its peak is 1.5 α_i).
        The start-up's "ramp" strategy tracks the largest (docs/startup.md §4)."""
        w = self.speeds_rad_s
        return (w[..., 1:] ** 2 - w[..., :-1] ** 2) / (2.0 * self.ramp_length_rad)

    # --- the pieces ---------------------------------------------------------------------
    def _dtype(self, *args):
        return jnp.result_type(self.speeds_rad_s, self.ramp_start_rad, self.ramp_length_rad,
                               *args)

    def _S(self, x):
        return x if self.shape == "linear" else x * x * (3.0 - 2.0 * x)

    def _dS(self, x):
        return jnp.ones_like(x) if self.shape == "linear" else 6.0 * x * (1.0 - x)

    def _ramp_speed(self, x, w_lo, w_hi):
        """ω on a ramp at coordinate x ∈ [0, 1] (ω² interpolated by S)."""
        return _safe_sqrt(w_lo * w_lo + (w_hi * w_hi - w_lo * w_lo) * self._S(x))

    def _bounds(self):
        """(hold lo, hold hi, ramp lo = a, ramp hi = a + Θ), the holds (..., m+1)."""
        a, L = self.ramp_start_rad, self.ramp_length_rad
        dt = self._dtype()
        e = a + L
        inf = jnp.full(jnp.shape(a)[:-1] + (1,), jnp.inf, dt)
        return (jnp.concatenate([-inf, e.astype(dt)], -1),
                jnp.concatenate([a.astype(dt), inf], -1), a, e)

    def _ramp_time(self, x1, length, panels):
        """∫ dθ/ω_r over ramp-local pieces starting at coordinate x1 (..., m) and of signed
        angle ``length`` (..., m): linear 2L/(w₁ + w₂), S-curve Gauss–Legendre."""
        w = self.speeds_rad_s
        w_lo, w_hi, Th = w[..., :-1], w[..., 1:], self.ramp_length_rad
        if self.shape == "linear":
            w1 = self._ramp_speed(x1, w_lo, w_hi)
            w2 = self._ramp_speed(x1 + length / Th, w_lo, w_hi)
            # Mean speed of a constant acceleration (ω² linear in θ): exact, finite from rest.
            return _safe_div(2.0 * length, w1 + w2)
        dt = jnp.result_type(x1, length, w)
        u = ((np.arange(panels)[:, None] + 0.5 * (1.0 + _GL_X[None, :])) / panels).ravel()
        wts = np.tile(_GL_W / (2.0 * panels), panels)
        u, wts = jnp.asarray(u, dt), jnp.asarray(wts, dt)
        x = x1[..., None] + (length / Th)[..., None] * u
        om = self._ramp_speed(x, w_lo[..., None], w_hi[..., None])
        pos = om > 0
        inv = jnp.where(pos, 1.0 / jnp.where(pos, om, 1.0), 0.0)
        return length * jnp.sum(wts * inv, axis=-1)

    def _piece_times(self, theta_from, theta_to, panels):
        """Per-piece times (holds (..., m+1), ramps (..., m)) of [θ_from, θ_to] (signed)."""
        h_lo, h_hi, a, e = self._bounds()
        tf = jnp.asarray(theta_from)[..., None]
        tt = jnp.asarray(theta_to)[..., None]
        hold = _safe_div(jnp.clip(tt, h_lo, h_hi) - jnp.clip(tf, h_lo, h_hi), self.speeds_rad_s)
        c1 = jnp.clip(tf, a, e)
        ramp = self._ramp_time((c1 - a) / self.ramp_length_rad, jnp.clip(tt, a, e) - c1, panels)
        return hold, ramp

    # --- ω_r, dω_r/dθ, a_r --------------------------------------------------------------
    def _in_ramp(self, theta):
        """(θ[..., None], ramp coordinates x (..., m), in-ramp mask (right-continuous:
        a_i ≤ θ < a_i + Θ_i), number of ramps finished)."""
        th = jnp.asarray(theta)[..., None]
        a, L = self.ramp_start_rad, self.ramp_length_rad
        e = a + L
        x = jnp.clip((th - a) / L, 0.0, 1.0)
        inside = (th >= a) & (th < e)
        done = jnp.sum(th >= e, axis=-1)
        return x, inside, done

    def speed_at(self, theta_rad):
        """ω_r(θ) [rad/s]: ω_i exactly on hold i, √(ω_(i−1)² + (ω_i² − ω_(i−1)²) S(x)) on
        ramp i (docs/startup.md §1)."""
        w = self.speeds_rad_s
        x, inside, done = self._in_ramp(theta_rad)
        on_ramp = jnp.sum(jnp.where(inside, self._ramp_speed(x, w[..., :-1], w[..., 1:]), 0.0), -1)
        idx = jnp.arange(self.n_ramps + 1)
        held = jnp.sum(jnp.where(done[..., None] == idx, w, 0.0), -1)
        return jnp.where(jnp.any(inside, axis=-1), on_ramp, held)

    def acceleration_at(self, theta_rad):
        """a_r(θ) = ω_r dω_r/dθ = ½ d(ω_r²)/dθ = ½ Σ (ω_i² − ω_(i−1)²) S'(x_i)/Θ_i [rad/s²]
        (finite at standstill; right-continuous at the ramp ends of a trapezoid)."""
        w = self.speeds_rad_s
        x, inside, _ = self._in_ramp(theta_rad)
        dw2 = w[..., 1:] ** 2 - w[..., :-1] ** 2
        return 0.5 * jnp.sum(jnp.where(inside, dw2 * self._dS(x) / self.ramp_length_rad, 0.0), -1)

    def dspeed_dtheta_at(self, theta_rad):
        """dω_r/dθ = a_r/ω_r [1/s] (+inf at standstill on a ramp: ω_r ∝ √θ there)."""
        om, acc = self.speed_at(theta_rad), self.acceleration_at(theta_rad)
        pos = om > 0
        return jnp.where(pos, acc / jnp.where(pos, om, 1.0), jnp.where(acc == 0, 0.0, jnp.inf))

    def feedforward_V(self, theta_rad, kff):
        """u_ff = K_ff ω_r(θ) + K_a a_r(θ) (eq. 6 with the acceleration term, docs/startup.md
        §1). K_a is ``acceleration_gain_V_s2_per_rad`` (filled in by the Scenario)."""
        if self.acceleration_gain_V_s2_per_rad is None:
            raise ValueError("reference.acceleration_gain_V_s2_per_rad is None: build the "
                             "Scenario (it fills in R J / k) or set it")
        return (kff * self.speed_at(theta_rad)
                + self.acceleration_gain_V_s2_per_rad * self.acceleration_at(theta_rad))

    # --- t_r and its inverse ------------------------------------------------------------
    def time_advance_s(self, theta_from_rad, theta_to_rad, *, panels: int = 1):
        """t_r(θ_to) − t_r(θ_from) [s], exact and without drift (docs/startup.md §1): the
        sum over the pieces of the integral over their intersection with [θ_from, θ_to];
        a hold L/ω, a linear ramp 2(s₂ − s₁)/(w₁ + w₂), an S-curve ramp Gauss–Legendre
        (8 nodes × ``panels``, static: 1 for pulse-length pieces; over a whole S-curve ramp
        200 → 500 rad/s one panel errs by 2.5e-8 relative, 16 panels (:meth:`time_at`) by
        1e-16). Signed (θ_to < θ_from gives a negative advance)."""
        hold, ramp = self._piece_times(theta_from_rad, theta_to_rad, panels)
        return jnp.sum(hold, -1) + jnp.sum(ramp, -1)

    def time_at(self, theta_rad):
        """t_r(θ) = time_advance_s(0, θ) [s] (a whole ramp at once: 16 panels)."""
        th = jnp.asarray(theta_rad)
        return self.time_advance_s(jnp.zeros_like(th), th, panels=_LONG_PANELS)

    def _advance(self, theta0, tau, panels, newton_steps):
        """The angle s the reference covers from θ₀ in the signed time τ: each piece's share
        of τ (from its entry time relative to θ₀), inverted in closed form (holds ω τ, linear
        ramps w τ + ½ α τ²) or by Newton (S-curves)."""
        h_lo, h_hi, a, e = self._bounds()
        w, Th = self.speeds_rad_s, self.ramp_length_rad
        w_lo, w_hi = w[..., :-1], w[..., 1:]
        th0 = jnp.asarray(theta0)[..., None]
        tau = jnp.asarray(tau)
        # Holds: entry angle, the time forwards to the end and backwards to the start (the
        # open ends' inf is a constant: no inf ever enters a gradient).
        c0h = jnp.clip(th0, h_lo, h_hi)
        fin_hi, fin_lo = jnp.isfinite(h_hi), jnp.isfinite(h_lo)
        fwd_h = jnp.where(fin_hi, _safe_div(jnp.where(fin_hi, h_hi - c0h, 0.0), w), jnp.inf)
        back_h = jnp.where(fin_lo, _safe_div(jnp.where(fin_lo, c0h - h_lo, 0.0), w), jnp.inf)
        # Ramps.
        c0r = jnp.clip(th0, a, e)
        x0 = (c0r - a) / Th
        fwd_r = self._ramp_time(x0, e - c0r, panels)
        back_r = self._ramp_time(jnp.zeros_like(x0), c0r - a, panels)
        m = self.n_ramps

        def interleave(h, r):  # hold 0, ramp 1, hold 1, …, ramp m, hold m
            if m == 0:
                return h
            hr = jnp.stack([h[..., :m], r], axis=-1).reshape(jnp.shape(r)[:-1] + (2 * m,))
            return jnp.concatenate([hr, h[..., m:]], axis=-1)

        fwd, back = interleave(fwd_h, fwd_r), interleave(back_h, back_r)
        entry = _excl_cumsum(fwd) - _excl_revcumsum(back)
        loc = jnp.clip(tau[..., None] - entry, -back, fwd)
        loc_h, loc_r = loc[..., 0::2], loc[..., 1::2]
        s_hold = w * loc_h
        lo, hi = a - c0r, e - c0r
        w0 = self._ramp_speed(x0, w_lo, w_hi)
        dw2 = w_hi * w_hi - w_lo * w_lo
        a0 = 0.5 * dw2 * self._dS(x0) / Th
        s = jnp.clip(w0 * loc_r + 0.5 * a0 * loc_r * loc_r, lo, hi)
        if self.shape == "s_curve":
            def newton(_, s):
                g = self._ramp_time(x0, s, panels) - loc_r
                return jnp.clip(s - g * self._ramp_speed(x0 + s / Th, w_lo, w_hi), lo, hi)

            # A fixed-length loop (a scan: reverse-differentiable), not unrolled: the compile
            # time stays that of one step.
            s = jax.lax.fori_loop(0, newton_steps, newton, s)
        return jnp.sum(s_hold, -1) + jnp.sum(s, -1)

    def angle_at(self, time_s):
        """θ_r(t), the inverse of t_r (docs/startup.md §1): closed form on holds and linear
        ramps (s = w₁ τ + ½ α τ²), Newton on S-curve ramps."""
        t = jnp.asarray(time_s)
        return self._advance(jnp.zeros_like(t), t, _LONG_PANELS, _NEWTON_LONG)

    def angle_advance_rad(self, theta_rad, dt_s):
        """θ_r(t_r(θ) + δt) − θ: the angle the reference covers in δt from θ (signed), e.g.
        the position error θ_r(t_k) − θ_k = angle_advance_rad(θ_k, δt_k) of docs/startup.md
        §2. Exact on holds and linear ramps (also from standstill); Newton from ω_r δt on
        S-curves (3 steps: exact to rounding for the small δt of a position error)."""
        return self._advance(theta_rad, dt_s, 1, _NEWTON_SHORT)


# --- helpers --------------------------------------------------------------------------------
def _arr(x):
    """A leaf as a JAX array (tracers as they are, Python numbers and lists via jnp.asarray)."""
    if isinstance(x, jax.core.Tracer):
        return x
    if isinstance(x, (list, tuple)):
        if any(isinstance(v, jax.core.Tracer) for v in x):
            return jnp.stack([jnp.asarray(v) for v in x])
        return jnp.asarray(np.asarray(x, dtype=float))
    if isinstance(x, (int, float)):
        return jnp.asarray(float(x))
    return jnp.asarray(x)


def _unit_ramp_time(w_lo, w_hi, shape):
    """I = ∫₀¹ dx/ω_r(x): the time of a ramp per radian of its length (Θ = T / I). Linear:
    2/(ω_a + ω_b); S-curve: Gauss–Legendre, 16 panels of 8 nodes (scale-free in Θ)."""
    w_lo, w_hi = jnp.asarray(w_lo), jnp.asarray(w_hi)
    if shape == "linear":
        return 2.0 / (w_lo + w_hi)
    _req(shape in _SHAPES, f"reference.shape must be one of {list(_SHAPES)}, got {shape!r}")
    dt = jnp.result_type(w_lo, w_hi)
    u = ((np.arange(_LONG_PANELS)[:, None] + 0.5 * (1.0 + _GL_X[None, :])) / _LONG_PANELS).ravel()
    wts = np.tile(_GL_W / (2.0 * _LONG_PANELS), _LONG_PANELS)
    u, wts = jnp.asarray(u, dt), jnp.asarray(wts, dt)
    q = w_lo[..., None] ** 2 + (w_hi[..., None] ** 2 - w_lo[..., None] ** 2) * u * u * (3 - 2 * u)
    return jnp.sum(wts / jnp.sqrt(q), axis=-1)
