"""Differentiating the loop: robust gain tuning and worst-case search (optax).

:func:`edcjax.simulate` is differentiable through both loops (:class:`~edcjax.EventDriven`,
a ``lax.scan`` of smooth arithmetic, and :class:`~edcjax.TimeDriven`), so ``jax.grad``
flows through the whole closed loop to any controller leaf and to any scenario leaf
(disturbance amplitudes, phases, frequencies, motor parameters).

**Robust objective** (:func:`make_loss`)::

    J(z) = agg_i[ s_i(z) ] + λ_ρ Σ_ω relu(ρ(ω) − ρ_max)² + λ_u agg_i[ soft-peak |u − ū| ]
           + λ_g ‖z − z_ref‖²

- s_i is a smooth soft maximum of |e_θ − mean e_θ| over the printing window of scenario i
  (``p``-norm, ``(mean |x|^p)^(1/p)``, or log-sum-exp at a ``temperature``): a surrogate of
  the print metric max |e_θ − mean e_θ| (docs/modelling.md §2);
- agg is CVaR_α (mean of the worst α fraction), a normalised soft-max or the mean, over
  the scenarios that did not fail;
- ρ(ω) is the spectral radius of the linearised loop on the nominal motor over a speed
  grid (:func:`edcjax.linear.spectral_radius_jax`; for the baseline the sampled 4-state
  loop, :func:`baseline_spectral_radius_jax`);
- an optional effort term on the peak of the voltage activity, and a log-gain
  regulariser towards the reference (paper) gains.

**Known issue.** The model has no voltage limit, no encoder noise and no quantisation, so
more gain always lowers the deviation until the loop nears instability: unregularised, the
gains grow until only the ρ-penalty stops them. Keep ``rho_max`` well below 1 and/or a
non-zero ``gain_weight`` / ``effort_weight`` so the result is a sensible controller.

**Gradient health.** A scenario that stalls or turns non-finite is frozen by the simulator
(failures as data). Here it is also *replaced*, before the differentiated pass, by a copy
of a healthy scenario of the batch (a ``where`` on finite *inputs*, with the mask computed
in a first, non-differentiated pass), and its loss is multiplied by a stop-gradient mask of
0. So no NaN or inf can reach the gradient through the failed branch, and the gradient
equals that of the batch without the failed scenarios.

Parameters are a dict of named controller leaves, optimised in log space when positive
(:class:`Parameterisation`); :class:`GainTablePD` is H_c2 with a per-speed K_d table.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import GainTablePD
from .motor import MotorParams

__all__ = [
    "FAMILIES",
    "NON_DIFFERENTIABLE",
    "GainTablePD",
    "LossFunction",
    "Objective",
    "Parameterisation",
    "TuneResult",
    "WorstCaseResult",
    "aggregate_scenarios",
    "baseline_spectral_radius_jax",
    "finite_difference_gradient",
    "make_loss",
    "mc_worst_case",
    "projected_ascent",
    "safe_batch",
    "simulate_family",
    "soft_peak",
    "spec_to_toml",
    "tune",
    "with_controller",
]


# Tunable names per controller family, and whether each is optimised in log space.
from .parameters import FAMILIES, NON_DIFFERENTIABLE  # noqa: E402  (jax-free vocabulary)


@dataclass(frozen=True)
class Parameterisation:
    """Named controller leaves ↔ the unconstrained vector z (a dict of arrays).

    Positive gains are optimised as z = log(g) (``log[i]``); exponents as themselves.
    """

    family: str
    names: tuple[str, ...]

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {sorted(FAMILIES)}, got {self.family!r}")
        if not self.names:
            raise ValueError("the parameter set is empty")
        for n in self.names:
            if n in NON_DIFFERENTIABLE:
                raise ValueError(f"{n!r} is not differentiable (static or integer)")
            if n not in FAMILIES[self.family]:
                raise ValueError(f"{n!r} is not a tunable parameter of {self.family!r}; "
                                 f"choose from {sorted(FAMILIES[self.family])}")

    def is_log(self, name: str) -> bool:
        return FAMILIES[self.family][name]

    def to_z(self, controller) -> dict:
        out = {}
        for n in self.names:
            v = jnp.asarray(getattr(controller, n), jnp.float64 if jax.config.read(
                "jax_enable_x64") else jnp.float32)
            out[n] = jnp.log(v) if self.is_log(n) else v
        return out

    def values(self, z: dict) -> dict:
        return {n: (jnp.exp(z[n]) if self.is_log(n) else z[n]) for n in self.names}

    def apply(self, controller, z: dict):
        vals = self.values(z)
        return eqx.tree_at(lambda c: [getattr(c, n) for n in self.names], controller,
                           [vals[n] for n in self.names])


def with_controller(scenario, controller):
    """The batched scenario with every row's controller replaced by ``controller``.

    A ``controller`` without a feed-forward gain (``feedforward_gain_V_s_per_rad=None``, as
    :func:`~edcjax.controllers.hc2` builds it) keeps each row's own K_ff (e.g. the nominal
    motor's, as the Monte Carlo sweep sets it); an explicit one replaces it in every row.
    """
    (n,) = scenario.batch_shape
    dtype = jnp.result_type(scenario.reference.speed_rad_s)
    if controller.feedforward_gain_V_s_per_rad is None:
        controller = eqx.tree_at(lambda c: c.feedforward_gain_V_s_per_rad, controller,
                                 jnp.zeros((), dtype), is_leaf=lambda x: x is None)
        kff = scenario.controller.feedforward_gain_V_s_per_rad
    else:
        kff = None
    ctrl = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (n,) + jnp.shape(x)),
                        controller)
    if kff is not None:
        ctrl = eqx.tree_at(lambda c: c.feedforward_gain_V_s_per_rad, ctrl, kff)
    return scenario.replace(controller=ctrl)


# =========================================================================== objective
def soft_peak(x, *, p: float = 8.0, kind: str = "pnorm", temperature: float = 50.0, axis=-1):
    """Smooth maximum of |x| along ``axis``: ``(mean |x|^p)^(1/p)`` or log-mean-exp.

    The p-norm is ≤ max |x| and → max |x| as p → ∞. |x|^p is written (x² + ε²)^(p/2) so the
    gradient is finite at x = 0. The log-sum-exp form is (1/β) log mean exp(β |x|).
    """
    eps = jnp.asarray(1e-30, x.dtype)
    if kind == "pnorm":
        m = jnp.mean((x * x + eps) ** (0.5 * p), axis=axis)
        return m ** (1.0 / p)
    a = jnp.sqrt(x * x + eps)
    return jax.nn.logsumexp(temperature * a, axis=axis) / temperature - math.log(x.shape[axis]) / temperature


def aggregate_scenarios(values, ok, *, kind: str = "cvar", alpha: float = 0.25,
                        temperature: float = 50.0):
    """Aggregate per-scenario losses over the valid scenarios (``ok`` is a 0/1 weight).

    ``"cvar"``: CVaR_α, the mean of the worst α fraction (the empirical distribution with
    weights ``ok``); ``"softmax"``: (1/β) log(Σ ok e^{β v} / Σ ok); ``"mean"``; ``"max"``.
    Failed scenarios (ok = 0) get exactly zero weight, so their (finite) values never
    enter the result or its gradient.
    """
    ok = jax.lax.stop_gradient(ok.astype(values.dtype))
    n_ok = jnp.maximum(jnp.sum(ok), 1.0)
    safe = values * ok  # values are finite (safe_batch), so this is exact
    if kind == "mean":
        return jnp.sum(safe) / n_ok
    if kind == "softmax":
        shift = jax.lax.stop_gradient(jnp.max(jnp.where(ok > 0, values, -jnp.inf), initial=0.0))
        return shift + jnp.log(jnp.sum(ok * jnp.exp(temperature * (values - shift))) / n_ok) / temperature
    if kind == "max":
        return jnp.max(jnp.where(ok > 0, values, jnp.min(values)))
    if kind != "cvar":
        raise ValueError(f"aggregate must be 'cvar', 'softmax', 'mean' or 'max', got {kind!r}")
    order = jnp.argsort(-jax.lax.stop_gradient(jnp.where(ok > 0, values, -jnp.inf)))
    v, w = values[order], ok[order]
    cap = jnp.maximum(alpha * n_ok, 1.0)
    cum = jnp.cumsum(w)
    weight = jax.lax.stop_gradient(jnp.clip(cum, 0.0, cap) - jnp.clip(cum - w, 0.0, cap))
    return jnp.sum(weight * v) / cap


def baseline_spectral_radius_jax(controller, plant: MotorParams | None = None):
    """Spectral radius of the baseline's sampled loop (4 states), differentiable.

    The same matrices as :meth:`edcjax.observer.ObserverPD.closed_loop_matrices` (pulse
    at the sample instant), written in jnp so that ``jax.grad`` reaches the four gains.
    """
    from .observer import _model_constants, _zoh_coefficients

    plant = controller.model if plant is None else plant
    T = controller.sample_period_s

    def zoh(m):
        a, b = _model_constants(m)
        E, p1, p2 = _zoh_coefficients(jnp.asarray(a), jnp.asarray(T, jnp.result_type(a)))
        return jnp.array([[1.0, p1], [0.0, E]]), b * jnp.stack([p2, p1])

    Pp, Gp = zoh(plant)
    Pm, Gm = zoh(controller.model)
    K = jnp.stack([jnp.asarray(controller.kp_V_per_rad), jnp.asarray(controller.kd_V_s_per_rad)])
    L = jnp.stack([jnp.asarray(controller.observer_position_gain),
                   jnp.asarray(controller.observer_velocity_gain_per_s)])
    LC = jnp.outer(L, jnp.array([1.0, 0.0]))
    Xh = jnp.concatenate([LC, jnp.eye(2) - LC], axis=1)
    U = -K @ Xh
    A = jnp.concatenate([jnp.concatenate([Pp, jnp.zeros((2, 2))], axis=1) + jnp.outer(Gp, U),
                         Pm @ Xh + jnp.outer(Gm, U)], axis=0)
    return jnp.max(jnp.abs(jnp.linalg.eigvals(A)))


@dataclass(frozen=True)
class Objective:
    """Weights and windows of the robust objective (module docstring).

    Attributes:
        n_updates, settle_updates: pulses (event-driven) or samples (baseline) to simulate
            and to exclude from the window.
        substeps: RK4 sub-steps per pulse / sample.
        p_norm, peak_kind, temperature: the soft maximum over the window (:func:`soft_peak`).
        aggregate, cvar_alpha, aggregate_temperature: over scenarios (:func:`aggregate_scenarios`).
        rho_max, stability_weight, stability_speeds_rad_s: relu(ρ − ρ_max)² penalty.
        effort_weight, effort_scale_V: λ_u · (soft-peak |u − ū| / scale)².
        gain_weight: λ_g ‖z − z_ref‖² (log-gain regulariser towards the reference gains).
        min_speed_fraction: stall threshold. max_speed_fraction: over-speed threshold.
    """

    n_updates: int
    settle_updates: int
    substeps: int = 4
    p_norm: float = 8.0
    peak_kind: str = "pnorm"
    temperature: float = 50.0
    aggregate: str = "cvar"
    cvar_alpha: float = 0.25
    aggregate_temperature: float = 50.0
    rho_max: float = 0.95
    stability_weight: float = 100.0
    stability_speeds_rad_s: tuple[float, ...] = (200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0)
    effort_weight: float = 0.0
    effort_scale_V: float = 1.0
    gain_weight: float = 0.0
    min_speed_fraction: float = 0.1
    max_speed_fraction: float = 3.0


def _objective_loop(family: str, scenario, obj: Objective):
    """The loop of ``family`` with the objective's sub-steps and speed thresholds:
    :class:`~edcjax.loops.TimeDriven` at the controller's sample period for the baseline,
    :class:`~edcjax.loops.EventDriven` otherwise."""
    from .loops import EventDriven, TimeDriven

    fractions = dict(min_speed_fraction=obj.min_speed_fraction,
                     max_speed_fraction=obj.max_speed_fraction)
    if family == "baseline":
        return TimeDriven(sample_period_s=scenario.controller.sample_period_s,
                          substeps=obj.substeps, **fractions)
    return EventDriven(substeps=obj.substeps, **fractions)


def simulate_family(family: str, scenario, obj: Objective, *, trace: bool):
    """Run the event-driven loop (families Hc2, table) or the baseline on a batch.

    Pure (:func:`edcjax.simulate`, no blocking): it is called inside the traced loss."""
    from .loops import Window
    from .result import SaveAt
    from .simulation import simulate

    # The losses are differentiated in reverse mode only: the hand-written adjoint of the
    # RK4 pulse map is the cheaper gradient (edcjax.adjoint). The time-driven loop has JAX's
    # reverse mode only.
    return simulate(scenario, _objective_loop(family, scenario, obj),
                    Window.of(obj.n_updates, obj.settle_updates), saveat=SaveAt(trace=trace),
                    adjoint="checkpoint" if family == "baseline" else "discrete")


def safe_batch(scenario, ok):
    """Replace the rows with ``ok == False`` by the first ok row (a ``where`` on inputs).

    The inputs are finite, so the ``where`` is NaN-safe in both directions; the replaced
    rows are then masked out of the loss. With no ok row, row 0 is used (all masked).
    """
    ok = jax.lax.stop_gradient(ok)
    idx = jnp.argmax(ok)

    def pick(x):
        x = jnp.asarray(x)
        if x.ndim == 0:
            return x
        m = ok.reshape((-1,) + (1,) * (x.ndim - 1))
        return jnp.where(m, x, x[idx][None])

    return jax.tree.map(pick, scenario)


@dataclass
class LossFunction:
    """``loss(z) -> (value, aux)`` of one family on one scenario batch (see :func:`make_loss`).

    Attributes:
        batch_size: scenarios per evaluation; ``simulations_per_call``: scenario runs per
            evaluation (a status pass and a differentiated pass per scenario).
    """

    fn: Callable
    parameterisation: Parameterisation
    base_controller: Any
    batch_size: int
    z_ref: dict

    @property
    def simulations_per_call(self) -> int:
        return 2 * self.batch_size

    def __call__(self, z):
        return self.fn(z)

    def controller(self, z):
        return self.parameterisation.apply(self.base_controller, z)


def _window_terms(res, obj: Objective, family: str):
    tr = res.trace
    e = tr.position_error_rad[:, obj.settle_updates:]
    x = e - jnp.mean(e, axis=1, keepdims=True)
    dev = soft_peak(x, p=obj.p_norm, kind=obj.peak_kind, temperature=obj.temperature)
    u = tr.u_V[:, obj.settle_updates:]
    act = soft_peak(u - jnp.mean(u, axis=1, keepdims=True), p=obj.p_norm, kind=obj.peak_kind,
                    temperature=obj.temperature / max(obj.effort_scale_V, 1e-12))
    return dev, act


def make_loss(family: str, scenario, base_controller, names: Sequence[str], obj: Objective, *,
              nominal_motor: MotorParams | None = None) -> LossFunction:
    """The robust objective J(z) of ``family`` on the batched ``scenario``.

    Args:
        family: ``"Hc2"`` (a :class:`ScheduledPD`), ``"table"`` (a :class:`GainTablePD`) or
            ``"baseline"`` (an :class:`~edcjax.observer.ObserverPD`, time-driven loop).
        scenario: a batched Scenario (e.g. :func:`edcjax.montecarlo.scenarios`); its
            controllers are replaced by ``base_controller`` with the tuned leaves.
        base_controller: the unbatched starting controller; also z_ref of the regulariser.
        names: the tuned leaves (:data:`FAMILIES`).
        obj: the :class:`Objective`.
        nominal_motor: the motor of the stability penalty (default: the paper motor).

    Returns a :class:`LossFunction`; ``aux`` holds ``performance``, ``effort``,
    ``stability_penalty``, ``max_rho``, ``n_failed``, ``deviation_max``.
    """
    param = Parameterisation(family, tuple(names))
    motor = MotorParams() if nominal_motor is None else nominal_motor
    z_ref = param.to_z(base_controller)
    speeds = jnp.asarray(obj.stability_speeds_rad_s)
    (n,) = scenario.batch_shape

    def rho_of(ctrl):
        if family == "baseline":
            return baseline_spectral_radius_jax(ctrl)[None]
        from .linear import spectral_radius_jax

        return jax.vmap(lambda w: spectral_radius_jax(motor, ctrl, w))(speeds)

    def loss(z):
        ctrl = param.apply(base_controller, z)
        sc = with_controller(scenario, ctrl)
        status = jax.lax.stop_gradient(simulate_family(family, sc, obj, trace=False).summary.status)
        res = simulate_family(family, safe_batch(sc, status == 0), obj, trace=True)
        ok = (status == 0) & (jax.lax.stop_gradient(res.summary.status) == 0)
        dev, act = _window_terms(res, obj, family)
        agg = dict(kind=obj.aggregate, alpha=obj.cvar_alpha, temperature=obj.aggregate_temperature)
        perf = aggregate_scenarios(dev, ok, **agg)
        effort = aggregate_scenarios(act, ok, **agg)
        rho = rho_of(ctrl)
        pen = obj.stability_weight * jnp.sum(jnp.maximum(rho - obj.rho_max, 0.0) ** 2)
        reg = sum(jnp.sum((z[k] - jax.lax.stop_gradient(z_ref[k])) ** 2) for k in param.names)
        total = (perf + pen + obj.effort_weight * (effort / obj.effort_scale_V) ** 2
                 + obj.gain_weight * reg)
        okf = ok.astype(res.summary.deviation_rad.dtype)
        aux = {"performance": perf, "effort": effort, "stability_penalty": pen,
               "max_rho": jnp.max(rho), "n_failed": jnp.sum(1 - ok.astype(jnp.int32)),
               "deviation_max": jnp.max(res.summary.deviation_rad * okf)}
        return total, aux

    return LossFunction(fn=loss, parameterisation=param, base_controller=base_controller,
                        batch_size=n, z_ref=z_ref)


def finite_difference_gradient(f: Callable, z: dict, *, h: float = 1e-5) -> dict:
    """Central finite differences of a scalar f over every element of the dict z."""
    out = {}
    for k, v in z.items():
        v = np.asarray(v, np.float64)
        g = np.zeros_like(v)
        for idx in np.ndindex(v.shape or ()):
            e = np.zeros_like(v)
            e[idx] = h
            zp = dict(z, **{k: jnp.asarray(v + e)})
            zm = dict(z, **{k: jnp.asarray(v - e)})
            g[idx] = (float(f(zp)) - float(f(zm))) / (2 * h)
        out[k] = g
    return out


# =========================================================================== tuning
@dataclass
class TuneResult:
    """Result of :func:`tune`.

    Attributes:
        z: the final unconstrained parameters; ``values``: the gains themselves.
        controller: the tuned controller.
        history: pandas DataFrame, one row per step (loss, aux terms, parameter values).
        n_evaluations: loss-and-gradient evaluations (L-BFGS line-search steps included).
        n_simulations: scenario runs (evaluations × LossFunction.simulations_per_call).
        wall_s: wall time including compilation; ``compile_s``: the first evaluation.
    """

    z: dict
    values: dict
    controller: Any
    history: Any
    n_evaluations: int
    n_simulations: int
    wall_s: float
    compile_s: float


def _flat_values(param: Parameterisation, z: dict) -> dict:
    out = {}
    for k, v in param.values(z).items():
        v = np.asarray(v)
        if v.ndim == 0:
            out[k] = float(v)
        else:
            for i, x in enumerate(v.reshape(-1)):
                out[f"{k}[{i}]"] = float(x)
    return out


def tune(loss: LossFunction, *, steps: int, learning_rate: float = 0.05, optimizer: str = "adam",
         z0: dict | None = None, callback: Callable | None = None) -> TuneResult:
    """Minimise ``loss`` with optax Adam or L-BFGS (``optax.lbfgs``, zoom line search).

    Returns the *best* iterate seen (the objective is noisy in the gains only through the
    finite batch, but a line-search-free Adam can overshoot near the stability edge).
    """
    if not steps >= 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if not learning_rate > 0:
        raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
    import optax
    import pandas as pd

    z = loss.z_ref if z0 is None else z0
    vg = jax.jit(jax.value_and_grad(loss.fn, has_aux=True))
    t0 = time.perf_counter()
    rows = []
    n_eval = 0
    best = (math.inf, z)
    if optimizer == "adam":
        opt = optax.adam(learning_rate)
    elif optimizer == "lbfgs":
        opt = optax.lbfgs(learning_rate=None if learning_rate == 1.0 else learning_rate)
    else:
        raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {optimizer!r}")
    state = opt.init(z)
    value_fn = jax.jit(lambda zz: loss.fn(zz)[0])
    compile_s = 0.0
    for step in range(steps + 1):
        (val, aux), g = vg(z)
        n_eval += 1
        if step == 0:
            compile_s = time.perf_counter() - t0
        val_f = float(val)
        row = {"step": step, "loss": val_f, **{k: float(v) for k, v in aux.items()},
               **_flat_values(loss.parameterisation, z), "elapsed_s": time.perf_counter() - t0}
        rows.append(row)
        if callback is not None:
            callback(row)
        finite = math.isfinite(val_f) and all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))
        if finite and val_f < best[0]:
            best = (val_f, z)
        if step == steps or not finite:
            break
        if optimizer == "adam":
            updates, state = opt.update(g, state, z)
        else:
            updates, state = opt.update(g, state, z, value=val, grad=g, value_fn=value_fn)
            n_ls = optax.tree_utils.tree_get(state, "num_linesearch_steps")
            n_eval += int(n_ls) if n_ls is not None else 0
        z = optax.apply_updates(z, updates)
    zb = best[1]
    return TuneResult(z=zb, values={k: np.asarray(v) for k, v in loss.parameterisation.values(zb).items()},
                      controller=loss.controller(zb), history=pd.DataFrame(rows),
                      n_evaluations=n_eval, n_simulations=n_eval * loss.simulations_per_call,
                      wall_s=time.perf_counter() - t0, compile_s=compile_s)


# =========================================================================== worst case
def projected_ascent(objective: Callable, x0: dict, lower: dict, upper: dict, *, steps: int,
                     learning_rate: float = 0.05, periodic: Sequence[str] = ()):
    """Projected gradient ascent (Adam) of a batch of independent objectives in a box.

    ``objective(x) -> (values (B,), true (B,))``: ``values`` is the smooth surrogate that is
    ascended (the sum over the batch is differentiated, so each row gets its own gradient),
    ``true`` the metric whose best is tracked per row. Each leaf of x (leading batch axis)
    is scaled to [0, 1] by its box; ``periodic`` leaves (phases) wrap instead of clipping.
    Returns ``(x_best, true_best (B,), history list of true (B,) per step, n_evaluations)``.
    """
    import optax

    width = {k: jnp.maximum(upper[k] - lower[k], 1e-300) for k in x0}
    fixed = {k: (upper[k] - lower[k]) <= 0 for k in x0}
    to_x = lambda s: {k: lower[k] + width[k] * s[k] for k in s}
    s = {k: jnp.where(fixed[k], 0.0, (x0[k] - lower[k]) / width[k]) for k in x0}

    def f(s):
        vals, true = objective(to_x(s))
        return -jnp.sum(vals), true

    vg = jax.jit(jax.value_and_grad(f, has_aux=True))
    opt = optax.adam(learning_rate)
    state = opt.init(s)
    best_true, best_x, hist = None, None, []
    n_eval = 0
    for step in range(steps + 1):
        (_, true), g = vg(s)
        n_eval += 1
        true = jnp.where(jnp.isfinite(true), true, -jnp.inf)
        x = to_x(s)
        if best_true is None:
            best_true, best_x = true, x
        else:
            better = true > best_true
            best_x = {k: jnp.where(better.reshape((-1,) + (1,) * (x[k].ndim - 1)), x[k], best_x[k])
                      for k in x}
            best_true = jnp.maximum(true, best_true)
        hist.append(np.asarray(true))
        if step == steps:
            break
        g = jax.tree.map(lambda v: jnp.where(jnp.isfinite(v), v, 0.0), g)
        upd, state = opt.update(g, state, s)
        s = optax.apply_updates(s, upd)
        s = {k: (jnp.mod(v, 1.0) if k in periodic else jnp.where(fixed[k], 0.0, jnp.clip(v, 0.0, 1.0)))
             for k, v in s.items()}
    return best_x, best_true, hist, n_eval


@dataclass
class WorstCaseResult:
    """Result of :func:`mc_worst_case`.

    Attributes:
        table: pandas DataFrame per start (id, MC deviation, found deviation, ratio).
        mc_max_deviation_rad, worst_deviation_rad: the MC maximum and the searched maximum.
        n_mc_simulations, n_search_simulations: scenario runs of each phase.
        worst_spec: the worst scenario as a ``kind = "simulate"`` spec dict.
        history: per-step found deviation of each start (array (steps + 1, k)).
        wall_s: total time.
    """

    table: Any
    mc_max_deviation_rad: float
    worst_deviation_rad: float
    n_mc_simulations: int
    n_search_simulations: int
    worst_spec: dict
    history: np.ndarray
    wall_s: float
    mc_deviation_rad: np.ndarray = field(repr=False, default=None)


def _motor_box(space) -> dict:
    from .montecarlo import MOTOR_KEYS

    cfg = space.config
    out = {}
    for k in MOTOR_KEYS:
        tol = cfg["tolerance"][k]
        reach = tol["abs"] * (tol["truncate_sigma"] if tol["distribution"] == "normal" else 1.0)
        if tol["distribution"] == "fixed":
            reach = 0.0
        out[k] = (cfg["motor"][k] - reach, cfg["motor"][k] + reach)
    return out


def mc_worst_case(space, ids, *, k: int = 4, steps: int = 30, learning_rate: float = 0.05,
                  p_norm: float = 16.0, controller=None, search: Sequence[str] = (
                      "amplitude_Nm", "phase_rad", "motor", "load_Nm")) -> WorstCaseResult:
    """Worst-case search from the worst Monte Carlo samples of ``space`` (event-driven loop).

    1. Run the ids with ``controller`` (default H_c2 of the space) and take the k worst
       valid ones. 2. Projected gradient ascent of the soft deviation (p-norm, ``p_norm``)
       over the spectrum amplitudes a_i ∈ [0, a_i · max level_scale], the phases (free,
       periodic), the motor parameters inside their tolerance box and the mean load in its
       support; speed and sheets stay those of the sample. The true deviation is tracked.
    """
    from . import montecarlo as mc
    from .loops import EventDriven, Window
    from .result import SaveAt
    from .scenario import Encoder
    from .simulation import simulate, simulate_batch

    t0 = time.perf_counter()
    cfg = space.config
    n_pulses, settle = space.edc_window
    loop = EventDriven(substeps=cfg["edc"]["substeps"],
                       min_speed_fraction=cfg["simulation"]["min_speed_fraction"],
                       max_speed_fraction=cfg["simulation"]["max_speed_fraction"])
    window = Window.of(n_pulses, settle)
    ids = np.asarray(ids, np.int64)
    sc_all = mc.scenarios(space, ids, "Hc2")
    if sc_all.encoder.slot_errors_rad is not None:
        # The worst case is exported as a simulate spec, which has no slot errors
        # (mc.scenario_spec): search the ideal encoder, so that the spec re-runs to the
        # deviation found (as in 0.1, where the slot errors were a simulate() argument).
        sc_all = sc_all.replace(encoder=Encoder(ppr=sc_all.encoder.ppr))
    if controller is not None:
        sc_all = with_controller(sc_all, controller)
    # On the host, outside any trace: a large id set runs in cache-sized, sharded blocks.
    s = simulate_batch(sc_all, loop, window, saveat=SaveAt(trace=False)).summary
    dev = np.asarray(s.deviation_rad)
    valid = np.asarray(s.status) == 0
    order = np.argsort(np.where(valid, -dev, np.inf))
    k = int(min(k, int(valid.sum())))
    if k < 1:
        raise ValueError("no valid Monte Carlo scenario to start the worst-case search from")
    top = order[:k]
    top_ids = ids[top]
    base = jax.tree.map(lambda x: x[top], sc_all)
    d = base.disturbance
    boxes = _motor_box(space)
    x0, lo, hi = {}, {}, {}
    if "amplitude_Nm" in search and d.amplitude_Nm.shape[-1] > 0:
        scale_hi = (cfg["spectrum"]["level_scale"]["support"][1] if cfg["spectrum"] else 1.0)
        amax = jnp.asarray(space.base_amplitude_Nm * scale_hi)
        x0["amplitude_Nm"], lo["amplitude_Nm"] = d.amplitude_Nm, jnp.zeros_like(d.amplitude_Nm)
        hi["amplitude_Nm"] = jnp.broadcast_to(amax, d.amplitude_Nm.shape)
    if "phase_rad" in search and d.phase_rad.shape[-1] > 0:
        x0["phase_rad"] = jnp.mod(d.phase_rad, 2 * math.pi)
        lo["phase_rad"] = jnp.zeros_like(d.phase_rad)
        hi["phase_rad"] = jnp.full_like(d.phase_rad, 2 * math.pi)
    if "motor" in search:
        for name, (a, b) in boxes.items():
            v = getattr(base.plant.motor, name)
            x0[name], lo[name], hi[name] = v, jnp.full_like(v, a), jnp.full_like(v, b)
    if "load_Nm" in search:
        a, b = cfg["load_Nm"]["support"]
        x0["load_Nm"] = d.load_Nm
        lo["load_Nm"], hi["load_Nm"] = jnp.full_like(d.load_Nm, a), jnp.full_like(d.load_Nm, b)

    def build(x):
        sc = base
        for name in boxes:
            if name in x:
                sc = eqx.tree_at(lambda q, n=name: getattr(q.plant.motor, n), sc, x[name])
        for name in ("amplitude_Nm", "phase_rad", "load_Nm"):
            if name in x:
                sc = eqx.tree_at(lambda q, n=name: getattr(q.disturbance, n), sc, x[name])
        return sc

    def objective(x):
        sc = build(x)
        status = jax.lax.stop_gradient(
            simulate(sc, loop, window, saveat=SaveAt(trace=False)).summary.status)
        res = simulate(safe_batch(sc, status == 0), loop, window, saveat=SaveAt(trace=True),
                       adjoint="discrete")
        e = res.trace.position_error_rad[:, settle:]
        val = soft_peak(e - jnp.mean(e, axis=1, keepdims=True), p=p_norm)
        ok = (status == 0).astype(val.dtype)
        # A failed (stalled) candidate is infinitely bad for printing but useless as a
        # config; it is not counted as a worst case.
        return val * ok, jnp.where(status == 0, res.summary.deviation_rad, -jnp.inf)

    xb, best, hist, n_eval = projected_ascent(objective, x0, lo, hi, steps=steps,
                                              learning_rate=learning_rate, periodic=("phase_rad",))
    best = np.asarray(best)
    import pandas as pd

    table = pd.DataFrame({"id": top_ids, "speed_rad_s": np.asarray(base.reference.speed_rad_s),
                          "mc_deviation_rad": dev[top], "found_deviation_rad": best,
                          "ratio": best / dev[top]})
    j = int(np.argmax(best))
    spec = mc.scenario_spec(space, int(top_ids[j]))
    for name in boxes:
        if name in xb:
            spec["motor"][name] = float(np.asarray(xb[name])[j])
    if "load_Nm" in xb:
        spec["disturbance"]["load_Nm"] = float(np.asarray(xb["load_Nm"])[j])
    for i, sine in enumerate(spec["disturbance"]["sine"]):
        if "amplitude_Nm" in xb:
            sine["amplitude_Nm"] = float(np.asarray(xb["amplitude_Nm"])[j, i])
        if "phase_rad" in xb:
            sine["phase_rad"] = float(np.asarray(xb["phase_rad"])[j, i])
    if controller is not None:
        spec["controller"]["kp"] = float(controller.kp)
        spec["controller"]["kd"] = float(controller.kd)
        if controller.feedforward_gain_V_s_per_rad is not None:
            spec["controller"]["feedforward_gain_V_s_per_rad"] = float(
                controller.feedforward_gain_V_s_per_rad)
    return WorstCaseResult(
        table=table, mc_max_deviation_rad=float(dev[valid].max()),
        worst_deviation_rad=float(best.max()), n_mc_simulations=int(ids.size),
        n_search_simulations=int(2 * k * n_eval), worst_spec=spec, history=np.stack(hist),
        wall_s=time.perf_counter() - t0, mc_deviation_rad=dev)


# =========================================================================== TOML
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def spec_to_toml(spec: dict, *, title: str = "", comment: str = "") -> str:
    """A ``kind = "simulate"`` TOML of a scenario spec (README "Config reference")."""
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines += ['kind = "simulate"', f"title = {_toml_value(title)}", ""]
    for table in ("motor", "encoder", "reference", "controller", "simulation"):
        body = {k: v for k, v in spec.get(table, {}).items() if v is not None}
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
        lines.append("")
    dist = spec.get("disturbance", {})
    lines.append("[disturbance]")
    lines.append(f"load_Nm = {_toml_value(float(dist.get('load_Nm', 0.0)))}")
    lines.append("")
    for name in ("sine", "sheets"):
        for entry in dist.get(name, []):
            lines.append(f"[[disturbance.{name}]]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in entry.items() if v is not None]
            lines.append("")
    return "\n".join(lines)
