"""The update timing of one controller and the pulse faults of one encoder (docs/timing.md §3, §4, §6).

- :class:`UpdateTiming`: execution time, interference, output policy (lecture 6.2: "as soon as
  possible" gives a variable delay; 6.2.3: a *fixed* delay, the output held back to the release
  plus a constant, "exactly one sample delay"), overrun policy and the seed of the draws.
- :class:`PulseFaults`: missed and spurious encoder pulses and the optional plausibility window.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_nonneg, check_probability, concrete, require
from .execution import ExecutionTime
from .tasks import Interference

__all__ = ["OVERRUN_POLICIES", "OUTPUT_POLICIES", "PulseFaults", "UpdateTiming"]

OUTPUT_POLICIES = ("asap", "fixed")
OVERRUN_POLICIES = ("skip", "abort", "queue")


def _seed(x):
    if isinstance(x, jax.core.Tracer):
        return x
    if isinstance(x, jax.Array | np.ndarray):
        require(jnp.issubdtype(x.dtype, jnp.integer), f"seed must be an integer, got dtype {x.dtype}")
        return jnp.asarray(x, jnp.int32)
    require(isinstance(x, int | np.integer) and not isinstance(x, bool), f"seed must be an integer, got {x!r}")
    return jnp.asarray(int(x), jnp.int32)


def _opt_leaf(x):
    return None if x is None else jnp.asarray(x)


class UpdateTiming(eqx.Module):
    """When the controller's update j runs and when its output acts (docs/timing.md §1–§4).

    Attributes:
        execution: :class:`ExecutionTime`, drawn per update from ``uniforms``.
        interference: :class:`Interference` of the tasks that preempt the ISR, or None.
        policy: "asap" (output at the finish, a_j = f_j) or "fixed" (a_j = max(t_j + fixed_delay_s,
            f_j); a finish after t_j + fixed_delay_s is a late output). Static.
        fixed_delay_s: the fixed delay [s] (a leaf ≥ 0), required by "fixed", None otherwise.
        overrun: what happens when update j is not finished at the next release: "skip" (the
            releases while j runs are not run), "abort" (j is killed at the next release, no
            output, law state unchanged) or "queue" (one pending release waits). Static.
        seed: the int32 leaf of the execution-time draws.
        where: the config table named in error messages (static).
        allow_beyond_period: permit a ``fixed_delay_s`` longer than the update period (the
            pulse period 2π/(PPR ω_r), or T_s); :func:`edcjax.simulate` refuses one without
            it (docs/timing.md §3; config key ``allow_beyond_period``). Static.

    Deterministic limit: ``ExecutionTime(base_s=τ)`` (constant), no interference, "asap" ≡
    ``Actuator(delay_s=τ)``.
    """

    execution: ExecutionTime
    interference: Interference | None = None
    policy: str = eqx.field(static=True, default="asap")
    fixed_delay_s: jnp.ndarray | None = eqx.field(converter=_opt_leaf, default=None)
    overrun: str = eqx.field(static=True, default="skip")
    seed: jnp.ndarray = eqx.field(converter=_seed, default=0)
    where: str = eqx.field(static=True, default="timing")
    allow_beyond_period: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        w = self.where
        require(isinstance(self.allow_beyond_period, bool | np.bool_),
                f"{w}.allow_beyond_period must be true or false, got {self.allow_beyond_period!r}")
        require(isinstance(self.execution, ExecutionTime),
                f"{w}: execution must be an ExecutionTime, got {type(self.execution).__name__}")
        require(self.interference is None or isinstance(self.interference, Interference),
                f"{w}: interference must be an Interference or None, got {type(self.interference).__name__}")
        require(self.policy in OUTPUT_POLICIES,
                f"{w}.policy must be one of {', '.join(OUTPUT_POLICIES)}, got {self.policy!r}")
        require(self.overrun in OVERRUN_POLICIES,
                f"{w}.overrun must be one of {', '.join(OVERRUN_POLICIES)}, got {self.overrun!r}")
        if self.policy == "fixed":
            require(self.fixed_delay_s is not None,
                    f"{w}.policy = \"fixed\" needs fixed_delay_s (or fixed_delay_fraction)")
        else:
            require(self.fixed_delay_s is None,
                    f"{w}.fixed_delay_s is only used by policy = \"fixed\" (policy is {self.policy!r})")
        check_nonneg(f"{w}.fixed_delay_s", self.fixed_delay_s)

    def uniforms(self, n: int, dtype=None):
        """u_1 … u_n: ``jax.random.uniform(jax.random.key(seed), (n,), dtype)`` (docs/timing.md §1)."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        return jax.random.uniform(jax.random.key(self.seed), (int(n),), dtype)

    def execution_times_s(self, n: int, dtype=None):
        """C_1 … C_n (= ``execution.sample(uniforms(n))``)."""
        return self.execution.sample(self.uniforms(n, dtype))


class PulseFaults(eqx.Module):
    """Missed and spurious encoder pulses, and the plausibility window (docs/timing.md §6).

    True pulse k (k = 1, 2, …) is missed if k ∈ ``missed_pulses`` or its draw is below
    ``missed_probability``. A spurious event occurs after true pulse k (k ≥ 0), at the fraction
    α_k of the interval to pulse k + 1, if k ∈ ``spurious_pulses`` or its draw is below
    ``spurious_probability``; α_k = ``position_fraction``, or a uniform draw when None.
    ``window`` = (lo, hi), 0 < lo < hi: an event whose measured interval since the last accepted
    one is below lo·T_e is rejected; above hi·T_e it counts round(Δm/T_e) pulses. None: no check.

    Attributes (the config keys named in errors are those of the ``where`` table):
        missed_pulses: static tuple of pulse numbers k ≥ 1 (``missed_pulses``).
        missed_probability: leaf in [0, 1) or None (``missed_pulse_probability``).
        spurious_pulses: static tuple of k ≥ 0 (``spurious_pulses``).
        spurious_probability: leaf in [0, 1) or None (``spurious_pulse_probability``).
        position_fraction: leaf in (0, 1) or None (``spurious_position_fraction``).
        window: (lo, hi) leaves or None (``pulse_check_window``).
        seed: int32 leaf (``fault_seed``).
    """

    missed_pulses: tuple[int, ...] = eqx.field(static=True, default=())
    missed_probability: jnp.ndarray | None = eqx.field(converter=_opt_leaf, default=None)
    spurious_pulses: tuple[int, ...] = eqx.field(static=True, default=())
    spurious_probability: jnp.ndarray | None = eqx.field(converter=_opt_leaf, default=None)
    position_fraction: jnp.ndarray | None = eqx.field(converter=_opt_leaf, default=None)
    window: tuple[jnp.ndarray, jnp.ndarray] | None = None
    seed: jnp.ndarray = eqx.field(converter=_seed, default=0)
    where: str = eqx.field(static=True, default="encoder")

    def __init__(self, missed_pulses=(), missed_probability=None, spurious_pulses=(),
                 spurious_probability=None, position_fraction=None, window=None, seed=0,
                 where: str = "encoder"):
        self.where = where
        self.missed_pulses = self._pulses(missed_pulses, "missed_pulses", 1)
        self.spurious_pulses = self._pulses(spurious_pulses, "spurious_pulses", 0)
        self.missed_probability = _opt_leaf(missed_probability)
        self.spurious_probability = _opt_leaf(spurious_probability)
        self.position_fraction = _opt_leaf(position_fraction)
        if window is not None:
            require(len(window) == 2, f"{where}.pulse_check_window must be [lo, hi], got {window!r}")
            window = (jnp.asarray(window[0]), jnp.asarray(window[1]))
        self.window = window
        self.seed = _seed(seed)

    def _pulses(self, pulses, key, lowest):
        try:
            out = tuple(sorted({int(k) for k in pulses}))
            ok = all(float(k) == int(k) for k in pulses)
        except (TypeError, ValueError):
            out, ok = (), False
        require(ok, f"{self.where}.{key} must be a list of integer pulse numbers, got {pulses!r}")
        if out and out[0] < lowest:
            raise ValueError(f"{self.where}.{key} must be pulse numbers >= {lowest}, got {out[0]}")
        return out

    def __check_init__(self):
        w = self.where
        check_probability(f"{w}.missed_pulse_probability", self.missed_probability)
        check_probability(f"{w}.spurious_pulse_probability", self.spurious_probability)
        a = concrete(self.position_fraction)
        if a is not None:
            require(bool(np.all(np.isfinite(a) & (a > 0) & (a < 1))),
                    f"{w}.spurious_position_fraction must be in (0, 1) (strictly between two pulses), got {a}")
        if self.window is not None:
            lo, hi = concrete(self.window[0]), concrete(self.window[1])
            if lo is not None:
                require(bool(np.all(np.isfinite(lo) & (lo > 0))),
                        f"{w}.pulse_check_window lo must be > 0, got {lo}")
            if lo is not None and hi is not None:
                require(bool(np.all(np.isfinite(hi) & (hi > lo))),
                        f"{w}.pulse_check_window must have lo < hi, got [{lo}, {hi}]")

    @property
    def detects(self) -> bool:
        return self.window is not None

    @property
    def has_missed(self) -> bool:
        return bool(self.missed_pulses) or self.missed_probability is not None

    @property
    def has_spurious(self) -> bool:
        return bool(self.spurious_pulses) or self.spurious_probability is not None

    def draws(self, n: int, dtype=None):
        """(missed, spurious, alpha), each shape (n,) (docs/timing.md §6):

        - ``missed[k − 1]``: true pulse k (k = 1 … n) is missed;
        - ``spurious[k]``: a spurious event after true pulse k (k = 0 … n − 1);
        - ``alpha[k]``: its position as a fraction of the interval (θ_k, θ_{k+1}).

        From ``key(seed)``: ``fold_in(·, 0)`` missed, 1 spurious, 2 alpha, each
        ``jax.random.uniform(·, (n,), dtype)``, compared with the probability (``<``).
        """
        n = int(n)
        dtype = jnp.result_type(float) if dtype is None else dtype
        key = jax.random.key(self.seed)
        k1 = np.arange(1, n + 1)
        k0 = np.arange(n)
        missed = jnp.asarray(np.isin(k1, np.asarray(self.missed_pulses, dtype=np.int64)))
        if self.missed_probability is not None:
            u = jax.random.uniform(jax.random.fold_in(key, 0), (n,), dtype)
            missed = missed | (u < jnp.asarray(self.missed_probability, dtype))
        spurious = jnp.asarray(np.isin(k0, np.asarray(self.spurious_pulses, dtype=np.int64)))
        if self.spurious_probability is not None:
            u = jax.random.uniform(jax.random.fold_in(key, 1), (n,), dtype)
            spurious = spurious | (u < jnp.asarray(self.spurious_probability, dtype))
        if self.position_fraction is None:
            alpha = jax.random.uniform(jax.random.fold_in(key, 2), (n,), dtype)
        else:
            alpha = jnp.broadcast_to(jnp.asarray(self.position_fraction, dtype), (n,))
        return missed, spurious, alpha
