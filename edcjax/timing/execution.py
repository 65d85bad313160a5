"""Execution time C_j of one controller update (docs/timing.md §1).

Lecture 6.2: the computational delay is "shorter but unknown"; here it is a random variable
drawn once per update from a uniform u_j ∈ [0, 1) by inverse-CDF sampling, so that a draw is
a differentiable function of the distribution's parameters (reparametrisation): ``grad``
of a cost with respect to ``base_s``/``spread_s`` is the pathwise derivative.

With b = ``base_s`` and s = ``spread_s``:

=============  ==========================================================================
constant       C = b
uniform        C = b + s·u                                   (on [b, b + s])
normal         C = max(0, b + s·Φ⁻¹(Φ(−3) + u(Φ(3) − Φ(−3))))  (±3σ truncated, floored at 0)
exponential    C = b − s·log(1 − u(1 − e⁻¹⁰))                (mean ≈ s above b, cut at b + 10 s)
discrete       C = v[i], i = #{cumulative normalised weights ≤ u} (clipped to m − 1)
sequence       C_j = v[(j − 1) mod m]                       (no draw; feeds the references)
=============  ==========================================================================

:func:`execution_time_from_cpuload` gives the base execution time of one update from the
operation counts of :mod:`edcjax.cpuload` (the same cycles as its CPU-load figures).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_nonneg, concrete, require

__all__ = ["DISTRIBUTIONS", "ExecutionTime", "execution_time_from_cpuload"]

DISTRIBUTIONS = ("constant", "uniform", "normal", "exponential", "discrete", "sequence")

# Φ(±3): the normal form is truncated to ±3σ (99.73 % of the mass) so that its support is finite.
_PHI_M3 = 0.5 * math.erfc(3.0 / math.sqrt(2.0))
_PHI_P3 = 1.0 - _PHI_M3
_PHI_MASS = _PHI_P3 - _PHI_M3
# The exponential form is cut at 10 mean spreads: 1 − e⁻¹⁰ of the mass (4.5e-5 cut off).
_EXP_MASS = -math.expm1(-10.0)
# E[X] of that cut exponential X = −log(1 − u(1 − e⁻¹⁰)), u ~ U[0, 1): 1 − 10 e⁻¹⁰ / (1 − e⁻¹⁰).
_EXP_MEAN = 1.0 - 10.0 * math.exp(-10.0) / _EXP_MASS


def _std_normal_pdf(z):
    return jnp.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)


class ExecutionTime(eqx.Module):
    """The distribution of one update's execution time [s] (module docstring).

    Attributes:
        base_s: b ≥ 0 (a leaf): the constant, the lower end (uniform, exponential) or the
            centre (normal). Not used by "discrete"/"sequence" (0 there by default).
        spread_s: s ≥ 0 (a leaf): width (uniform), σ (normal), mean excess (exponential);
            0 for "constant" (refused otherwise), not used by "discrete"/"sequence".
        distribution: one of :data:`DISTRIBUTIONS` (static: it is structure).
        values_s: the atoms ("discrete") or the sequence ("sequence"), shape (m,), ≥ 0;
            ``None`` for the other forms.
        weights: "discrete" only: the atoms' weights (normalised here; default equal).
        where: the config table named in error messages (static), e.g. "controller.timing".

    Example:
        >>> et = ExecutionTime(base_s=2e-5, spread_s=1e-5, distribution="uniform")
        >>> [round(float(c) * 1e6, 3) for c in et.sample(jnp.array([0.0, 0.5]))]
        [20.0, 25.0]
    """

    base_s: jnp.ndarray = eqx.field(converter=jnp.asarray, default=0.0)
    spread_s: jnp.ndarray = eqx.field(converter=jnp.asarray, default=0.0)
    distribution: str = eqx.field(static=True, default="constant")
    values_s: jnp.ndarray | None = None
    weights: jnp.ndarray | None = None
    where: str = eqx.field(static=True, default="timing")

    def __check_init__(self):
        w = self.where
        require(self.distribution in DISTRIBUTIONS,
                f"{w}.execution_distribution must be one of {', '.join(DISTRIBUTIONS)}, "
                f"got {self.distribution!r}")
        check_nonneg(f"{w}.execution_time_s", self.base_s)
        check_nonneg(f"{w}.execution_spread_s", self.spread_s)
        if self.distribution == "constant":
            sp = concrete(self.spread_s)
            require(sp is None or not np.any(sp),
                    f"{w}.execution_spread_s must be 0 with execution_distribution = \"constant\" "
                    "(choose uniform, normal or exponential for a spread)")
        needs_values = self.distribution in ("discrete", "sequence")
        if needs_values:
            require(self.values_s is not None,
                    f"{w}.execution_values_s is required by execution_distribution = "
                    f"{self.distribution!r}")
            require(jnp.ndim(self.values_s) >= 1 and jnp.shape(self.values_s)[-1] >= 1,
                    f"{w}.execution_values_s must be a non-empty list, got shape "
                    f"{jnp.shape(self.values_s)}")
            check_nonneg(f"{w}.execution_values_s", self.values_s)
        else:
            require(self.values_s is None,
                    f"{w}.execution_values_s is only used by the discrete and sequence "
                    f"distributions, not {self.distribution!r}")
        if self.weights is not None:
            require(self.distribution == "discrete",
                    f"{w}.execution_weights is only used by the discrete distribution, "
                    f"not {self.distribution!r}")
            require(jnp.shape(self.weights)[-1:] == jnp.shape(self.values_s)[-1:],
                    f"{w}.execution_weights must have one weight per value "
                    f"({jnp.shape(self.values_s)[-1]}), got {jnp.shape(self.weights)[-1:]}")
            check_nonneg(f"{w}.execution_weights", self.weights)
            v = concrete(self.weights)
            if v is not None:
                require(bool(np.all(v.sum(axis=-1) > 0)),
                        f"{w}.execution_weights must not all be 0")

    @classmethod
    def from_cpuload(cls, kind: str, processor=None, *, spread_s=0.0, distribution: str | None = None,
                     spec=None, ppr: int | None = None, where: str = "timing") -> ExecutionTime:
        """b from the CPU-load model (:func:`execution_time_from_cpuload`) plus a random part of
        spread s: ``distribution`` defaults to "constant" without a spread, else "uniform"."""
        base = execution_time_from_cpuload(kind, processor, spec=spec, ppr=ppr)
        if distribution is None:
            sp = concrete(spread_s)
            distribution = "constant" if sp is not None and not np.any(sp) else "uniform"
        return cls(base_s=base, spread_s=spread_s, distribution=distribution, where=where)

    # --- sampling ---------------------------------------------------------------------
    def _normalised_weights(self):
        v = jnp.asarray(self.values_s)
        if self.weights is None:
            return jnp.full(v.shape[-1:], 1.0 / v.shape[-1], dtype=v.dtype)
        w = jnp.asarray(self.weights, dtype=v.dtype)
        return w / jnp.sum(w)

    def sample(self, u, index=None):
        """C for uniforms ``u`` (any shape; elementwise, differentiable in base_s/spread_s
        and the values). ``index`` (integers, broadcast with ``u``) is the update number
        j − 1, used only by "sequence"; ``None`` there means u's last axis enumerates the
        updates 1, 2, … (so ``sample(timing.uniforms(n))`` is C_1 … C_n for every form)."""
        u = jnp.asarray(u)
        if not jnp.issubdtype(u.dtype, jnp.floating):
            u = u.astype(jnp.result_type(float))
        b = jnp.asarray(self.base_s, dtype=u.dtype)
        s = jnp.asarray(self.spread_s, dtype=u.dtype)
        d = self.distribution
        if d == "constant":
            return jnp.broadcast_to(b, u.shape) + jnp.zeros_like(u)
        if d == "uniform":
            return b + s * u
        if d == "normal":
            z = jax.scipy.special.ndtri(_PHI_M3 + u * _PHI_MASS)
            # ndtri(Φ(±3)) is ±3 up to rounding; the clip keeps the support exactly ±3σ.
            return jnp.maximum(0.0, b + s * jnp.clip(z, -3.0, 3.0))
        if d == "exponential":
            return b - s * jnp.log1p(-u * _EXP_MASS)
        v = jnp.asarray(self.values_s, dtype=u.dtype)
        m = v.shape[-1]
        if d == "discrete":
            cum = jnp.cumsum(self._normalised_weights().astype(u.dtype))
            i = jnp.sum(cum <= u[..., None], axis=-1)
            return v[jnp.clip(i, 0, m - 1)]
        # sequence
        if index is None:
            index = jnp.broadcast_to(jnp.arange(u.shape[-1] if u.ndim else 1), u.shape)
        return v[jnp.mod(jnp.asarray(index), m)] + jnp.zeros_like(u)

    def support_s(self):
        """(lo, hi): the smallest and largest C [s]. Python floats when the parameters are
        concrete, else JAX scalars (traced). For "discrete", atoms of weight 0 are left out."""
        b, s, d = self.base_s, self.spread_s, self.distribution
        if d == "constant":
            lo, hi = b, b
        elif d == "uniform":
            lo, hi = b, b + s
        elif d == "normal":
            lo, hi = jnp.maximum(0.0, b - 3.0 * s), jnp.maximum(0.0, b + 3.0 * s)
        elif d == "exponential":
            lo, hi = b, b + 10.0 * s
        else:
            v = jnp.asarray(self.values_s)
            if d == "discrete" and self.weights is not None:
                keep = jnp.asarray(self.weights) > 0
                lo = jnp.min(jnp.where(keep, v, jnp.inf))
                hi = jnp.max(jnp.where(keep, v, -jnp.inf))
            else:
                lo, hi = jnp.min(v), jnp.max(v)
        return _maybe_float(lo), _maybe_float(hi)

    def mean_s(self):
        """E[C] [s] of the form as sampled (the truncations and the floor included); for
        "sequence", the mean over one period of the sequence. Concrete → Python float."""
        b, s, d = jnp.asarray(self.base_s), jnp.asarray(self.spread_s), self.distribution
        if d == "constant":
            m = b
        elif d == "uniform":
            m = b + 0.5 * s
        elif d == "normal":
            # E[max(0, b + sZ)], Z standard normal truncated to [−3, 3]: the floor bites for
            # z < −b/s, so integrate (b + s z) φ(z) over [a, 3], a = max(−3, −b/s).
            safe_s = jnp.where(s > 0, s, 1.0)
            a = jnp.where(s > 0, jnp.maximum(-3.0, -b / safe_s), -3.0)
            phi_a = jax.scipy.special.ndtr(a)
            m_pos = (b * (_PHI_P3 - phi_a) + s * (_std_normal_pdf(a) - _std_normal_pdf(3.0))) / _PHI_MASS
            m = jnp.where(s > 0, m_pos, b)
        elif d == "exponential":
            m = b + s * _EXP_MEAN
        elif d == "discrete":
            m = jnp.sum(self._normalised_weights() * jnp.asarray(self.values_s), axis=-1)
        else:
            m = jnp.mean(jnp.asarray(self.values_s), axis=-1)
        return _maybe_float(m)


def _maybe_float(x):
    v = concrete(x)
    if v is not None and v.ndim == 0:
        return float(v)
    return x


def execution_time_from_cpuload(kind: str, processor=None, *, spec=None, ppr: int | None = None) -> float:
    """The base execution time [s] of ONE update from the CPU-load model
    (:mod:`edcjax.cpuload`, docs/modelling.md §5): cycles of the update / clock.

    - ``kind = "event_driven"`` (or "controller"): one pulse interrupt,
      ``EventDrivenSpec(ppr=...).pulse_cost().cycles(processor) / processor.clock_Hz``;
      then C·(pulse rate) equals :func:`edcjax.cpuload.edc_load` at every speed.
    - ``kind = "baseline"`` (or "time_driven"): the baseline's sample interrupt,
      ``TimeDrivenBaselineSpec().sample_cost()``; then C / T_s is the baseline's load without
      its pulse interrupts (:func:`~edcjax.cpuload.baseline_load` with ``hardware_capture``);
      the pulse-time-stamping interrupts are separate, shorter ISRs, not this update.

    ``processor``: a :class:`~edcjax.cpuload.ProcessorModel` (default: its defaults);
    ``spec``: an ``EventDrivenSpec``/``TimeDrivenBaselineSpec`` (default: built with ``ppr``).
    The cycle costs are ASSUMPTIONS of that model, not measurements.
    """
    from ..cpuload import EventDrivenSpec, ProcessorModel, TimeDrivenBaselineSpec

    p = ProcessorModel() if processor is None else processor
    if kind in ("event_driven", "controller"):
        if spec is None:
            spec = EventDrivenSpec() if ppr is None else EventDrivenSpec(ppr=int(ppr))
        cycles = spec.pulse_cost().cycles(p)
    elif kind in ("baseline", "time_driven"):
        if spec is None:
            spec = TimeDrivenBaselineSpec() if ppr is None else TimeDrivenBaselineSpec(ppr=int(ppr))
        cycles = spec.sample_cost().cycles(p)
    else:
        raise ValueError(f"execution_time_from_cpuload: kind must be 'event_driven' or 'baseline', got {kind!r}")
    return float(cycles) / float(p.clock_Hz)
