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

**Decision variables** are leaves of the scenario config, by dotted path
(``controller.kp``, ``controller.kd``, ``baseline.kp_V_per_rad``,
``controller.feedforward_gain_V_s_per_rad`` …; :mod:`edcjax.parameters`), each with a
feasibility transform (:class:`Parameterisation`: log for a positive leaf, a sigmoid box
for a bounded one). A :class:`Problem` says how a batch is built from their values:
:meth:`Problem.on_space` through :func:`edcjax.montecarlo.scenarios_from_values` (every
other leaf keeps the sweep's draw of that id; traceable, so ``jax.grad`` reaches the
leaf), :meth:`Problem.on_controller` by setting leaves of a controller object on a given
batch. H_c2's exponents (``controller.gain_exponent``, ``controller.kd_exponent``) and the
K_d table of :class:`GainTablePD` (family ``table``, ``controller.kd_knots``) are leaves of
the controller object, not of the config; both problems set them on the built controller.

**Adversarial variables** (:func:`mc_worst_case`) are drawn leaves of the space, searched
by projected ascent inside their distribution's support.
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
    "Problem",
    "TuneResult",
    "WorstCaseResult",
    "adversarial_variables",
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
    "worst_spec",
]


from .parameters import (  # noqa: E402  (jax-free vocabulary)
    CONTROLLER_OF,
    FAMILIES,
    NON_DIFFERENTIABLE,
    TABLE_ONLY,
    DecisionVariable,
    resolve_variable,
)


def _float_dtype():
    return jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32


@dataclass(frozen=True)
class Parameterisation:
    """Decision variables (leaf paths) ↔ the unconstrained vector z (a dict path → array).

    Each :class:`~edcjax.parameters.DecisionVariable` keeps its leaf feasible whatever z is:
    ``log``: v = exp(z) > 0; ``box``: v = lo + (hi − lo)·σ(z) ∈ (lo, hi); ``none``: v = z.
    """

    family: str
    variables: tuple[DecisionVariable, ...]

    @classmethod
    def of(cls, family: str, variables: Sequence) -> Parameterisation:
        """From path strings, ``{path, transform, min, max}`` dicts or DecisionVariables."""
        if family not in FAMILIES:
            raise ValueError(f"family must be one of {list(FAMILIES)}, got {family!r}")
        if not variables:
            raise ValueError("the parameter set is empty")
        out = tuple(resolve_variable(family, v) for v in variables)
        paths = [v.path for v in out]
        if len(set(paths)) != len(paths):
            raise ValueError(f"a decision variable is listed twice: {paths}")
        return cls(family, out)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(v.path for v in self.variables)

    def to_z(self, values: dict) -> dict:
        """z of the leaf values; a ``box`` value must lie strictly inside its interval."""
        out = {}
        for v in self.variables:
            x = jnp.asarray(values[v.path], _float_dtype())
            if v.transform == "log":
                if not bool(jnp.all(x > 0)):
                    raise ValueError(f"{v.path}: the starting value {np.asarray(x)} must be > 0 "
                                     "for the log transform")
                out[v.path] = jnp.log(x)
            elif v.transform == "box":
                if not bool(jnp.all((x > v.lower) & (x < v.upper))):
                    raise ValueError(f"{v.path}: the starting value {np.asarray(x)} is not inside "
                                     f"({v.lower:g}, {v.upper:g})")
                u = (x - v.lower) / (v.upper - v.lower)
                out[v.path] = jnp.log(u) - jnp.log1p(-u)
            else:
                out[v.path] = x
        return out

    def values(self, z: dict) -> dict:
        out = {}
        for v in self.variables:
            if v.transform == "log":
                out[v.path] = jnp.exp(z[v.path])
            elif v.transform == "box":
                out[v.path] = v.lower + (v.upper - v.lower) * jax.nn.sigmoid(z[v.path])
            else:
                out[v.path] = z[v.path]
        return out


@dataclass
class Problem:
    """What a loss evaluates: ``build(values) -> batched Scenario`` for the decision values.

    Attributes:
        family: the tuning family (:data:`~edcjax.parameters.FAMILIES`).
        build: leaf values (path → scalar or the table's knot vector) → the batch; pure
            and traceable in the values.
        initial: the starting leaf values (path → array); also the regulariser's reference.
        batch_size: scenarios per evaluation.
    """

    family: str
    build: Callable
    initial: dict
    batch_size: int

    @classmethod
    def on_controller(cls, family: str, scenario, base_controller, paths: Sequence[str]) -> Problem:
        """The leaves ``<table>.<attr>`` of ``base_controller`` (any of its array fields:
        gains, exponents, K_d knots, K_ff) set on every row of the batched ``scenario``
        (:func:`with_controller`); the rest of each row is kept."""
        (n,) = scenario.batch_shape
        paths = [p.path if isinstance(p, DecisionVariable) else (p if isinstance(p, str) else p["path"])
                 for p in paths]
        initial = {}
        for p in paths:
            attr = p.rsplit(".", 1)[-1]
            v = getattr(base_controller, attr)
            if v is None:  # K_ff left to the rows (the nominal motor's): start from row 0's
                v = getattr(scenario.controller, attr)[0]
            initial[p] = jnp.asarray(v, _float_dtype())

        def build(values):
            ctrl = eqx.tree_at(lambda c: [getattr(c, p.rsplit(".", 1)[-1]) for p in paths],
                               base_controller, [values[p] for p in paths],
                               is_leaf=lambda x: x is None)
            return with_controller(scenario, ctrl)

        return cls(family, build, initial, n)

    @classmethod
    def on_space(cls, family: str, space, ids, paths: Sequence[str], *, group: int = 0,
                 table_speed_knots_rad_s: Sequence[float] = (200.0, 300.0, 400.0, 500.0),
                 fixed: dict | None = None) -> Problem:
        """The scenarios ``ids`` of ``space`` for the family's controller, built by
        :func:`edcjax.montecarlo.scenarios_from_values` with the decision values (and
        ``fixed`` leaf values) replacing the nominal ones: the draws of every other leaf
        stay those of the sweep. The controller-object leaves that the config has not
        (:data:`~edcjax.parameters.CONTROLLER_OBJECT_LEAVES`: H_c2's exponents) are then
        set on the built controller; ``table`` swaps in a :class:`GainTablePD` at
        ``table_speed_knots_rad_s`` with K_d from ``controller.kd_knots`` (start: K_d at
        every knot). A decision variable must not be drawn in the space."""
        from . import montecarlo as mc
        from .parameters import CONTROLLER_OBJECT_LEAVES

        ids = np.asarray(ids, np.int64)
        n = int(ids.size)
        controller = CONTROLLER_OF[family]
        paths = [p.path if isinstance(p, DecisionVariable) else (p if isinstance(p, str) else p["path"])
                 for p in paths]
        fixed = dict(fixed or {})
        drawn = {v.path for v in space.variables}
        for p in paths:
            if p in drawn:
                raise ValueError(f"{p} is drawn in this space; a decision variable must be a fixed "
                                 "leaf (drop its distribution)")
        knots = tuple(float(s) for s in table_speed_knots_rad_s)
        obj_paths = [p for p in paths if p in CONTROLLER_OBJECT_LEAVES]

        def build(values):
            leaf_values = {p: jnp.broadcast_to(jnp.asarray(v), (n,))
                           for p, v in {**fixed, **values}.items() if p not in CONTROLLER_OBJECT_LEAVES}
            sc = mc.scenarios_from_values(space, ids, controller, leaf_values, group=group)
            c = sc.controller
            if family == "table":
                kd = values.get("controller.kd_knots")
                kd = (jnp.broadcast_to(c.kd[:, None], (n, len(knots))) if kd is None
                      else jnp.broadcast_to(kd, (n, len(knots))))
                c = GainTablePD(kp=c.kp, kd_knots=kd, gain_exponent=c.gain_exponent,
                                kd_exponent=c.kd_exponent, speed_knots_rad_s=knots,
                                error_time_unit_s=c.error_time_unit_s,
                                schedule_speed_unit_rad_s=c.schedule_speed_unit_rad_s,
                                sign=c.sign, realisation=c.realisation, anti_windup=c.anti_windup,
                                schedule_on=c.schedule_on,
                                feedforward_gain_V_s_per_rad=c.feedforward_gain_V_s_per_rad)
            rest = [p for p in obj_paths if p not in TABLE_ONLY]
            if rest:
                c = eqx.tree_at(lambda q: [getattr(q, p.rsplit(".", 1)[-1]) for p in rest], c,
                                [jnp.broadcast_to(jnp.asarray(values[p], jnp.result_type(c.kp)), (n,))
                                 for p in rest])
            return sc.replace(controller=c)

        # Starting values: the nominal config's; where it has none (K_ff: the nominal motor's,
        # the exponents: the controller type's), the built controller's.
        built = jax.tree.map(lambda x: x[0], mc.scenarios(space, ids[:1], controller, group=group).controller)
        initial = {}
        for p in paths:
            if p in TABLE_ONLY:
                initial[p] = jnp.full((len(knots),), float(built.kd), _float_dtype())
                continue
            v = None if p in CONTROLLER_OBJECT_LEAVES else _nominal_leaf(space, p)
            if v is None and p.split(".", 1)[0] in ("controller", "baseline"):
                v = getattr(built, p.rsplit(".", 1)[-1], None)
            if v is None:
                raise ValueError(f"{p} is not set in the config (give it a value to tune it from)")
            initial[p] = jnp.asarray(v, _float_dtype())
        return cls(family, build, initial, n)


def _nominal_leaf(space, path: str):
    """The nominal value of a leaf path in the space's nominal spec (None where unset)."""
    import re

    node = space.nominal_spec
    for part in path.split("."):
        m = re.fullmatch(r"(\w+)\[(\d+)\]", part)
        if m:
            node = node.get(m.group(1), [])[int(m.group(2))] if isinstance(node, dict) else None
        else:
            node = node.get(part) if isinstance(node, dict) else None
        if node is None:
            return None
    return node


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
        max_saturated_fraction: a scenario whose voltage is at the limit in more than this
            fraction of the window's updates is left out of the objective like a failed one
            (1.0: none is). Such a supply cannot drive the reference (V_lim below
            K_ff·ω_r): no gain changes its deviation (a ramp), so it would only shift a
            CVaR by a constant and dilute its gradient.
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
    max_saturated_fraction: float = 1.0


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
        problem: the :class:`Problem` (its ``build`` gives the batch of any values).
    """

    fn: Callable
    parameterisation: Parameterisation
    problem: Problem
    batch_size: int
    z_ref: dict

    @property
    def simulations_per_call(self) -> int:
        return 2 * self.batch_size

    def __call__(self, z):
        return self.fn(z)

    def values(self, z) -> dict:
        """The leaf values (path → array) of z."""
        return self.parameterisation.values(z)

    def scenario(self, z):
        """The batch the loss simulates at z."""
        return self.problem.build(self.values(z))

    def controller(self, z):
        """The (unbatched) controller at z: row 0 of the batch's controllers."""
        return jax.tree.map(lambda x: x[0], self.scenario(z).controller)


def _window_terms(res, obj: Objective, family: str):
    tr = res.trace
    e = tr.position_error_rad[:, obj.settle_updates:]
    x = e - jnp.mean(e, axis=1, keepdims=True)
    dev = soft_peak(x, p=obj.p_norm, kind=obj.peak_kind, temperature=obj.temperature)
    u = tr.u_V[:, obj.settle_updates:]
    act = soft_peak(u - jnp.mean(u, axis=1, keepdims=True), p=obj.p_norm, kind=obj.peak_kind,
                    temperature=obj.temperature / max(obj.effort_scale_V, 1e-12))
    return dev, act


def make_loss(problem: Problem, variables: Sequence, obj: Objective, *,
              nominal_motor: MotorParams | None = None) -> LossFunction:
    """The robust objective J(z) of ``problem.family`` over its batch (module docstring).

    Args:
        problem: the batch as a function of the decision values (:meth:`Problem.on_space`:
            scenarios of a Monte Carlo space; :meth:`Problem.on_controller`: the leaves of a
            controller on a given batch). Families ``"Hc2"``/``"Hc1"`` (ScheduledPD),
            ``"table"`` (:class:`GainTablePD`): the event-driven loop; ``"baseline"``
            (ObserverPD): the time-driven loop.
        variables: the decision variables (paths, ``{path, transform, min, max}`` dicts or
            :class:`~edcjax.parameters.DecisionVariable`); z starts at ``problem.initial``,
            which is also z_ref of the regulariser.
        obj: the :class:`Objective`.
        nominal_motor: the motor of the stability penalty (default: the paper motor).

    Returns a :class:`LossFunction`; ``aux`` holds ``performance``, ``effort``,
    ``stability_penalty``, ``max_rho``, ``n_failed`` (scenarios left out of the objective:
    failed, or at the voltage limit beyond ``obj.max_saturated_fraction``), ``n_saturated``
    (those of them at the limit) and ``deviation_max``.

    The stability penalty uses each row's controller (the tuned leaves and any drawn ones)
    on the nominal motor at the batch's PPR; its maximum over the rows and the speed grid
    enters relu(ρ − ρ_max)².
    """
    family = problem.family
    param = Parameterisation.of(family, variables)
    missing = [p for p in param.names if p not in problem.initial]
    if missing:
        raise ValueError(f"the problem has no starting value for {missing}")
    motor = MotorParams() if nominal_motor is None else nominal_motor
    z_ref = param.to_z(problem.initial)
    speeds = jnp.asarray(obj.stability_speeds_rad_s)

    def rho_of(sc):
        if family == "baseline":
            return jax.vmap(baseline_spectral_radius_jax)(sc.controller)
        from .linear import spectral_radius_jax

        ppr = sc.encoder.ppr
        per_row = lambda c: jax.vmap(lambda w: spectral_radius_jax(motor, c, w, ppr=ppr))(speeds)
        return jax.vmap(per_row)(sc.controller)

    def loss(z):
        sc = problem.build(param.values(z))
        first = jax.lax.stop_gradient(simulate_family(family, sc, obj, trace=False).summary)
        usable = (first.status == 0) & (first.saturated_fraction <= obj.max_saturated_fraction)
        res = simulate_family(family, safe_batch(sc, usable), obj, trace=True)
        ok = usable & (jax.lax.stop_gradient(res.summary.status) == 0)
        dev, act = _window_terms(res, obj, family)
        agg = dict(kind=obj.aggregate, alpha=obj.cvar_alpha, temperature=obj.aggregate_temperature)
        perf = aggregate_scenarios(dev, ok, **agg)
        effort = aggregate_scenarios(act, ok, **agg)
        # ρ of every row, but the rows are identical unless a controller leaf is drawn:
        # the max over rows is then the max over the speed grid, as before.
        rho = jnp.max(rho_of(sc), axis=0)
        pen = obj.stability_weight * jnp.sum(jnp.maximum(rho - obj.rho_max, 0.0) ** 2)
        reg = sum(jnp.sum((z[k] - jax.lax.stop_gradient(z_ref[k])) ** 2) for k in param.names)
        total = (perf + pen + obj.effort_weight * (effort / obj.effort_scale_V) ** 2
                 + obj.gain_weight * reg)
        okf = ok.astype(res.summary.deviation_rad.dtype)
        aux = {"performance": perf, "effort": effort, "stability_penalty": pen,
               "max_rho": jnp.max(rho), "n_failed": jnp.sum(1 - ok.astype(jnp.int32)),
               "n_saturated": jnp.sum(((first.status == 0)
                                       & (first.saturated_fraction > obj.max_saturated_fraction)).astype(jnp.int32)),
               "deviation_max": jnp.max(res.summary.deviation_rad * okf)}
        return total, aux

    return LossFunction(fn=loss, parameterisation=param, problem=problem,
                        batch_size=problem.batch_size, z_ref=z_ref)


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
        found_values: the searched leaves' values of the worst case (path → value);
            ``variables``: the searched leaf paths. ``n_mc_saturated``: MC scenarios left
            out for being at the voltage limit (``max_saturated_fraction``).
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
    found_values: dict = field(repr=False, default=None)
    variables: tuple = ()
    n_mc_saturated: int = 0


_CONTINUOUS = ("uniform", "loguniform", "normal")


@dataclass(frozen=True)
class _Drawn:
    """A drawn leaf the space lists apart from its variables (the spectrum's phases)."""

    path: str
    rv: dict
    support: tuple
    structural: bool = False
    column: str = ""


def _drawn_leaves(space, group: int = 0) -> list:
    """The space's variables, plus the spectrum's phases (uniform on [0, 2π) per sine)."""
    out = list(space.variables)
    if space.spectra[group] is not None and all(v.path != _PHASE for v in out):
        out.append(_Drawn(_PHASE, {"distribution": "uniform", "min": 0.0, "max": 2 * math.pi},
                          (0.0, 2 * math.pi), False, _PHASE))
    return out


_PHASE = "disturbance.spectrum.phase_rad"


def adversarial_variables(space, search: Sequence[str], group: int = 0) -> list:
    """The drawn leaves of ``space`` that ``search`` names: leaf paths or today's group
    names (:data:`~edcjax.parameters.SEARCH_GROUPS`: ``motor``, ``spectrum``, ``sheets``,
    ``load_Nm``, ``phase_rad``, ``timing``). Each must be drawn from a continuous distribution with a
    bounded support (a truncated normal's ±truncate_sigma·std, a uniform's [min, max]);
    a group keeps the members that are. Raises ``ValueError`` naming the entry."""
    from .parameters import SEARCH_GROUPS, in_search_group

    drawn = _drawn_leaves(space, group)
    by_path = {v.path: v for v in drawn}
    out: dict[str, Any] = {}
    for entry in search:
        if entry in SEARCH_GROUPS:
            hits = [v for v in drawn if in_search_group(v.path, entry) and _searchable(v) is None]
            if not hits:
                raise ValueError(f"{entry!r}: no drawn continuous leaf of this group in the space")
            out.update({v.path: v for v in hits})
            continue
        if entry in NON_DIFFERENTIABLE:
            raise ValueError(f"{entry!r} is not differentiable (structural, static or quantising)")
        v = by_path.get(entry)
        if v is None:
            raise ValueError(f"{entry!r} is not a drawn leaf of this space; drawn: "
                             f"{sorted(by_path)} or a group {sorted(SEARCH_GROUPS)}")
        why = _searchable(v)
        if why is not None:
            raise ValueError(f"{entry!r} {why}")
        out[v.path] = v
    return list(out.values())


def _searchable(v) -> str | None:
    if v.structural:
        return "is structural (a grid axis), not a continuous variable"
    dist = (v.rv or {}).get("distribution")
    if dist not in _CONTINUOUS and not (v.path.endswith("phase_rad") and v.support is not None):
        return f"is drawn from a {dist!r} distribution; only {list(_CONTINUOUS)} can be ascended"
    if v.support is None or not all(math.isfinite(float(s)) for s in v.support):
        return "has an unbounded support"
    return None


def _periodic(v) -> bool:
    """A phase drawn over a full turn: it wraps instead of clipping."""
    lo, hi = (float(s) for s in v.support)
    return v.path.endswith("phase_rad") and abs((hi - lo) - 2 * math.pi) < 1e-9


def mc_worst_case(space, ids, *, k: int = 4, steps: int = 30, learning_rate: float = 0.05,
                  p_norm: float = 16.0, controller: str = "Hc2", group: int = 0,
                  fixed: dict | None = None, max_saturated_fraction: float = 1.0,
                  search: Sequence[str] = ("spectrum", "motor", "load_Nm")) -> WorstCaseResult:
    """Worst-case search from the worst Monte Carlo samples of ``space`` (event-driven loop).

    1. Run the ids with ``controller`` (``fixed``: leaf values replacing the config's, e.g.
       tuned gains) and take the k worst valid ones. 2. Projected gradient ascent
       (:func:`projected_ascent`) of the soft deviation (p-norm, ``p_norm``) over the drawn
       leaves ``search`` (:func:`adversarial_variables`) in support-normalised coordinates
       s = (x − lo)/(hi − lo) ∈ [0, 1], clipped after each step, so every candidate lies in
       its distribution's support (full-turn phases wrap). Every other leaf keeps its draw
       (:func:`edcjax.montecarlo.scenarios_from_values`). The true deviation is tracked.

    ``max_saturated_fraction`` < 1: a scenario at the voltage limit in more than this
    fraction of the window (a supply that cannot drive the reference, whose deviation is a
    ramp) is not counted as a worst case, in the Monte Carlo maximum or in the search,
    like a failed one (:class:`Objective`).

    Drawn encoder slot errors are left out of the search (the ideal encoder): the worst case
    is exported as a ``kind = "simulate"`` spec, whose encoder has no slot errors, so that it
    re-runs to the deviation found.
    """
    from . import montecarlo as mc
    from .loops import EventDriven, Window
    from .result import SaveAt
    from .simulation import simulate, simulate_batch

    if controller == "baseline":
        raise ValueError("the worst-case search runs the event-driven loop (Hc2 or Hc1)")
    t0 = time.perf_counter()
    variables = adversarial_variables(space, search, group)
    spec0 = space.nominal_spec
    sim = spec0["simulation"]
    loop = EventDriven(substeps=int(sim["substeps"]), min_speed_fraction=sim["min_speed_fraction"],
                       max_speed_fraction=sim["max_speed_fraction"])
    n_pulses, settle = space.edc_window
    window = Window.of(n_pulses, settle)
    ids = np.asarray(ids, np.int64)
    fixed = {p: jnp.asarray(v) for p, v in (fixed or {}).items()}

    def build(sel_ids, x):
        n = len(sel_ids)
        vals = {p: jnp.broadcast_to(v, (n,) + jnp.shape(v)) for p, v in fixed.items()}
        sc = mc.scenarios_from_values(space, sel_ids, controller, {**vals, **x}, group=group)
        if sc.encoder.slot_errors_rad is not None:
            sc = sc.replace(encoder=eqx.tree_at(lambda e: e.slot_errors_rad, sc.encoder, None,
                                                is_leaf=lambda q: q is None))
        return sc

    drawn = mc.sample_parameters(space, ids, group=group)
    cols = {v.path: v.column for v in variables}
    x_all = {p: jnp.asarray(drawn[c]) for p, c in cols.items()}
    # On the host, outside any trace: a large id set runs in cache-sized, sharded blocks.
    s = simulate_batch(build(ids, x_all), loop, window, saveat=SaveAt(trace=False)).summary
    dev = np.asarray(s.deviation_rad)
    valid = (np.asarray(s.status) == 0) & (np.asarray(s.saturated_fraction) <= max_saturated_fraction)
    order = np.argsort(np.where(valid, -dev, np.inf))
    k = int(min(k, int(valid.sum())))
    if k < 1:
        raise ValueError("no valid Monte Carlo scenario to start the worst-case search from")
    top = order[:k]
    top_ids = ids[top]
    x0 = {p: v[top] for p, v in x_all.items()}
    lo = {v.path: jnp.full_like(x0[v.path], float(v.support[0])) for v in variables}
    hi = {v.path: jnp.full_like(x0[v.path], float(v.support[1])) for v in variables}
    periodic = tuple(v.path for v in variables if _periodic(v))
    for p in periodic:
        x0[p] = lo[p] + jnp.mod(x0[p] - lo[p], 2 * math.pi)

    def objective(x):
        sc = build(top_ids, x)
        first = jax.lax.stop_gradient(simulate(sc, loop, window, saveat=SaveAt(trace=False)).summary)
        good = (first.status == 0) & (first.saturated_fraction <= max_saturated_fraction)
        res = simulate(safe_batch(sc, good), loop, window, saveat=SaveAt(trace=True),
                       adjoint="discrete")
        e = res.trace.position_error_rad[:, settle:]
        val = soft_peak(e - jnp.mean(e, axis=1, keepdims=True), p=p_norm)
        ok = good.astype(val.dtype)
        # A failed (stalled) candidate is infinitely bad for printing but useless as a
        # config; it is not counted as a worst case.
        return val * ok, jnp.where(good, res.summary.deviation_rad, -jnp.inf)

    xb, best, hist, n_eval = projected_ascent(objective, x0, lo, hi, steps=steps,
                                              learning_rate=learning_rate, periodic=periodic)
    best = np.asarray(best)
    import pandas as pd

    table = pd.DataFrame({"id": top_ids, "mc_deviation_rad": dev[top], "found_deviation_rad": best,
                          "ratio": best / dev[top]})
    for v in variables:
        a0, ab = np.asarray(x0[v.path]), np.asarray(xb[v.path])
        if a0.ndim == 1:
            table[f"{v.path} (MC)"] = a0
            table[f"{v.path} (found)"] = ab
    j = int(np.argmax(best))
    found = {p: np.asarray(x)[j] for p, x in xb.items()}
    spec = worst_spec(space, int(top_ids[j]), controller,
                      {**{p: np.asarray(v) for p, v in fixed.items()}, **found}, group=group,
                      drawn={p: np.asarray(x)[top[j]] for p, x in x_all.items()})
    return WorstCaseResult(
        table=table, mc_max_deviation_rad=float(dev[valid].max()),
        worst_deviation_rad=float(best.max()), n_mc_simulations=int(ids.size),
        n_search_simulations=int(2 * k * n_eval), worst_spec=spec, history=np.stack(hist),
        wall_s=time.perf_counter() - t0, mc_deviation_rad=dev, found_values=found,
        variables=tuple(v.path for v in variables),
        n_mc_saturated=int(np.sum((np.asarray(s.status) == 0)
                                  & (np.asarray(s.saturated_fraction) > max_saturated_fraction))))


def worst_spec(space, i: int, controller: str, values: dict, *, group: int = 0,
               drawn: dict | None = None) -> dict:
    """Scenario ``i`` of ``space`` as a ``kind = "simulate"`` spec dict with the leaf
    ``values`` (path → value) replacing its draws (the found worst case).

    The spectrum is written out as its sines (:func:`edcjax.montecarlo.scenario_spec`):
    ``disturbance.spectrum.phase_rad`` sets each sine's phase and
    ``disturbance.spectrum.level_scale`` rescales their amplitudes by found / drawn
    (``drawn``: the drawn values, path → value)."""
    import re

    from . import montecarlo as mc

    spec = mc.scenario_spec(space, i, controller=controller, group=group)
    drawn = drawn or {}
    n_spec = len(space.specs[group]["disturbance"]["spectrum"]["freq_rad_per_rad"])
    for path, v in values.items():
        v = np.asarray(v, np.float64)
        # The spectrum's sines are the last n_sines entries (after any [[disturbance.sine]]).
        spectral = spec["disturbance"]["sine"][len(spec["disturbance"]["sine"]) - n_spec:]
        if path == _PHASE:
            for sine, ph in zip(spectral, v.reshape(-1), strict=True):
                sine["phase_rad"] = float(ph)
            continue
        if path == "disturbance.spectrum.level_scale":
            ratio = float(v) / float(np.asarray(drawn[path]))
            for sine in spectral:
                sine["amplitude_Nm"] = float(sine["amplitude_Nm"]) * ratio
            continue
        node = spec
        parts = path.split(".")
        for part in parts[:-1]:
            m = re.fullmatch(r"(\w+)\[(\d+)\]", part)
            node = node[m.group(1)][int(m.group(2))] if m else node.setdefault(part, {})
        node[parts[-1]] = float(v) if v.ndim == 0 else v.tolist()
    return spec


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


def _timing_lines(name: str, timing: dict | None) -> list[str]:
    """A normalised ``[controller.timing]`` / ``[baseline.timing]`` table
    (:meth:`edcjax.schema.scenario.Timing.spec`) as config lines: the values in place
    (``execution_source`` dropped: the base is a number, the one ``"cpuload"`` resolved to;
    ``fixed_delay_s`` dropped where ``fixed_delay_fraction`` is the leaf, as the builder
    derives the delay from it), the seed kept, so that a re-run draws the same execution times."""
    if timing is None:
        return []
    body = {k: v for k, v in timing.items() if k != "execution_source" and v is not None}
    if "fixed_delay_fraction" in body:
        body.pop("fixed_delay_s", None)
    return [f"[{name}]", *(f"{k} = {_toml_value(v)}" for k, v in body.items()), ""]


def _flat(table: dict) -> dict:
    body = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict)}
    if body.get("delay_fraction") is not None:
        body.pop("delay_s", None)  # the fraction is the leaf; delay_s was derived from it
    return body


def spec_to_toml(spec: dict, *, title: str = "", comment: str = "", kind: str = "simulate",
                 baseline: bool = False) -> str:
    """A config of ``kind`` (default ``"simulate"``) that re-runs the scenario of ``spec``
    (README "Config reference"): the flat tables, ``[controller.timing]``, ``[processor]``
    with its ``[[processor.tasks]]`` (docs/timing.md §9), the encoder's clock and fault keys
    (flat keys of ``[encoder]``) and the disturbance's entries. ``baseline``: write
    ``[baseline]`` and ``[baseline.timing]`` too, for a kind that runs the baseline
    (``kind = "simulate"`` refuses the table). Round trip: the written config, validated
    again, builds the same scenario (tests/test_tuning.py, tests/test_timing_config.py)."""
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines += [f"kind = {_toml_value(kind)}", f"title = {_toml_value(title)}", ""]
    for table in ("motor", "encoder", "reference", "controller", "simulation"):
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in _flat(spec.get(table, {})).items()]
        lines.append("")
        if table == "controller":
            lines += _timing_lines("controller.timing", spec.get("controller", {}).get("timing"))
    if baseline and spec.get("baseline") is not None:
        lines += ["[baseline]", *(f"{k} = {_toml_value(v)}" for k, v in _flat(spec["baseline"]).items()), ""]
        lines += _timing_lines("baseline.timing", spec["baseline"].get("timing"))
    proc = spec.get("processor")
    if proc is not None:
        lines += ["[processor]", *(f"{k} = {_toml_value(v)}" for k, v in proc.items()
                                   if k != "tasks" and v is not None), ""]
        for task in proc.get("tasks") or []:
            lines += ["[[processor.tasks]]", *(f"{k} = {_toml_value(v)}" for k, v in task.items()
                                               if v is not None), ""]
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
