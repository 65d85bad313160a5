"""Which scenario leaves the tuner and the worst-case search may move, and how.

Plain data, no JAX: the configs of ``kind = "tune"`` and ``"worstcase"`` are validated
against these names before anything heavy is imported (:mod:`edcjax.tuning` uses them).

A **decision variable** of ``tune`` is a leaf path of the scenario config
(``controller.kp``, ``baseline.kd_V_s_per_rad``, ``controller.feedforward_gain_V_s_per_rad``,
``motor.inertia_kgm2`` …) with a transform that keeps it feasible while the optimiser moves
an unconstrained z (:class:`DecisionVariable`):

- ``"log"``: v = exp(z), for a leaf that must be > 0 (a gain);
- ``"box"``: v = lo + (hi − lo)·σ(z), σ the logistic sigmoid, for a leaf bounded to
  (lo, hi) (a delay fraction, or a gain the user wants kept in a range);
- ``"none"``: v = z (an exponent of H_c2, a signed leaf).

An **adversarial variable** of ``worstcase`` is a *drawn* leaf of the space; it is
searched inside its distribution's support (:func:`edcjax.tuning.mc_worst_case`).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CONTROLLER_OBJECT_LEAVES", "CONTROLLER_OF", "DEFAULT_VARIABLES", "FAMILIES", "GRADIENT_COST",
           "NON_DIFFERENTIABLE", "POSITIVE_LEAVES", "SEARCH_GROUPS", "TABLE_ONLY", "TRANSFORMS",
           "DecisionVariable", "in_search_group", "leaf_bounds", "resolve_variable"]

TRANSFORMS = ("log", "box", "none")

CONTROLLER_OF: dict[str, str] = {"Hc2": "Hc2", "Hc1": "Hc1", "table": "Hc2", "baseline": "baseline"}
"""Tuning family → the controller of the space it is built on. ``table`` is H_c2 with its
K_d replaced by a per-speed table (``controller.kd_knots``, at ``tuning.table_speed_knots_rad_s``):
a tune-side controller, so its knots are not a leaf of the scenario config."""

FAMILIES = tuple(CONTROLLER_OF)

TABLE_ONLY = ("controller.kd_knots",)
"""Decision variables that exist only in the ``table`` family (a vector, one per knot)."""

CONTROLLER_OBJECT_LEAVES = ("controller.gain_exponent", "controller.kd_exponent", "controller.kd_knots")
"""Leaves of the H_c1/H_c2 controller object that the scenario config does not have (the
exponents p, q of eq. 9 are fixed by ``controller.type``; the K_d table is the tune-side
``table`` family): tune sets them on the built controller (:meth:`edcjax.tuning.Problem.on_space`)."""

POSITIVE_LEAVES = frozenset({
    "controller.kp", "controller.kd", "controller.kd_knots", "controller.feedforward_gain_V_s_per_rad",
    "controller.voltage_limit_V", "controller.delay_s",
    "baseline.kp_V_per_rad", "baseline.kd_V_s_per_rad", "baseline.observer_position_gain",
    "baseline.observer_velocity_gain_per_s", "baseline.feedforward_gain_V_s_per_rad",
    "baseline.voltage_limit_V", "baseline.delay_s",
    "motor.inertia_kgm2", "motor.torque_constant_Nm_per_A", "motor.resistance_ohm",
    "motor.damping_Nms_per_rad", "motor.inductance_H", "reference.speed_rad_s",
})
"""Leaves whose schema bound is > 0: their default transform is ``"log"``."""

NON_DIFFERENTIABLE = (
    "encoder.ppr", "baseline.ppr", "simulation.substeps", "baseline.substeps",
    "disturbance.spectrum.n_sines", "controller.type", "baseline.sample_period_s",
    "controller.error_time_unit_s", "controller.schedule_speed_unit_rad_s", "controller.sign",
    "controller.realisation", "baseline.realisation", "controller.anti_windup",
    "encoder.timer_resolution_s", "baseline.timer_resolution_s", "simulation.settle_s",
    "simulation.print_s", "simulation.dtype",
)
"""Structural, static or quantising leaves: no gradient reaches them (integers, loop
kinds, the sample period of the time-driven loop, the timer's quantisation step, whose
derivative is zero almost everywhere)."""

SCENARIO_TABLES = ("motor", "encoder", "reference", "controller", "baseline", "disturbance")

NOT_READ = {"baseline": ("controller.", "encoder."), "event_driven": ("baseline.",)}
"""Prefixes a family never reads (the baseline has its own encoder and gains): a decision
variable there would have a zero gradient."""

DEFAULT_VARIABLES: dict[str, list[str]] = {
    "Hc2": ["controller.kp", "controller.kd"],
    "baseline": ["baseline.observer_position_gain", "baseline.observer_velocity_gain_per_s",
                 "baseline.kp_V_per_rad", "baseline.kd_V_s_per_rad"],
}
"""Today's defaults: H_c2's (K_p, K_d) and the baseline's four gains."""

SEARCH_GROUPS: dict[str, tuple[str, ...]] = {
    "motor": ("motor.",),
    "spectrum": ("disturbance.spectrum.",),
    "sheets": ("disturbance.sheets",),
    "load_Nm": ("disturbance.load_Nm",),
    "phase_rad": ("disturbance.spectrum.phase_rad",),
    # docs/timing.md §1, §2: the execution times of the updates and of the competing tasks (a
    # task's period, offset and priority are static: they shape the release table).
    "timing": ("controller.timing.execution_time_s", "controller.timing.execution_spread_s", "baseline.timing.",
               "processor.tasks[*].execution_time_s"),
}
"""``worstcase.search`` group names → the drawn leaf paths they stand for: prefixes, where
``[*]`` stands for any list index (:func:`in_search_group`)."""


def in_search_group(path: str, group: str) -> bool:
    """Whether the drawn leaf ``path`` belongs to the :data:`SEARCH_GROUPS` entry ``group``:
    it starts with one of the group's prefixes, ``[*]`` matching any index ``[i]``."""
    import re

    for pre in SEARCH_GROUPS[group]:
        if "[*]" not in pre:
            if path.startswith(pre):
                return True
        elif re.match(re.escape(pre).replace(re.escape("[*]"), r"\[\d+\]"), path):
            return True
    return False

GRADIENT_COST = 5.0
"""A gradient of the loss with respect to these parameters costs about this many forward
passes (4.0× measured for the discrete adjoint, 6× for JAX's reverse mode; README,
Benchmarks): the budgets of ``kind = "tune"`` and ``"worstcase"`` count each step at it."""


def leaf_bounds(path: str) -> tuple[float | None, float | None, bool]:
    """(lower, upper, lower is strict) of a continuous leaf of the scenario tables, from its
    schema declaration (:data:`edcjax.schema.scenario.TABLES`); ``ValueError`` if ``path``
    is not a number leaf there (a list entry is written ``disturbance.sheets[0].torque_Nm``)."""
    import re

    from .schema.scenario import TABLES

    table, _, leaf = path.rpartition(".")
    table = re.sub(r"\[\d+\]", "", table)
    model = TABLES.get(table)
    info = None if model is None else model.model_fields.get(leaf)
    ann = "" if info is None else str(info.annotation)
    if info is None or "float" not in ann or "list" in ann:
        raise ValueError(f"{path!r} is not a continuous leaf of the scenario tables "
                         f"({', '.join(SCENARIO_TABLES)}), e.g. 'controller.kd'")
    lo = hi = None
    strict = False
    for m in info.metadata:
        if getattr(m, "gt", None) is not None:
            lo, strict = float(m.gt), True
        if getattr(m, "ge", None) is not None:
            lo = float(m.ge)
        if getattr(m, "lt", None) is not None:
            hi = float(m.lt)
        if getattr(m, "le", None) is not None:
            hi = float(m.le)
    return lo, hi, strict


@dataclass(frozen=True)
class DecisionVariable:
    """A leaf path and its feasibility transform (module docstring).

    Attributes:
        path: the dotted leaf path of the scenario config (``controller.kd``).
        transform: ``"log"``, ``"box"`` or ``"none"``.
        lower, upper: the open interval of a ``"box"`` (None otherwise).
    """

    path: str
    transform: str
    lower: float | None = None
    upper: float | None = None

    @property
    def leaf(self) -> str:
        return self.path.rsplit(".", 1)[-1]


def resolve_variable(family: str, entry) -> DecisionVariable:
    """A :class:`DecisionVariable` from a path string or a ``{path, transform, min, max}``
    dict; raises ``ValueError`` with what is wrong (the job adds the dotted key).

    The path must be a continuous leaf of the scenario schema (:func:`leaf_bounds`) read by
    the family's controller. Default transform: ``"box"`` when min and max are given,
    ``"log"`` for a positive leaf (:data:`POSITIVE_LEAVES`, or a schema bound > 0),
    ``"none"`` otherwise. A box must stay inside the leaf's schema bounds."""
    if isinstance(entry, DecisionVariable):
        return entry
    if isinstance(entry, str):
        entry = {"path": entry}
    path = entry["path"]
    lo, hi, transform = entry.get("min"), entry.get("max"), entry.get("transform")
    if family not in CONTROLLER_OF:
        raise ValueError(f"unknown controller family {family!r}; choose from {list(FAMILIES)}")
    if path in NON_DIFFERENTIABLE:
        raise ValueError(f"{path!r} is not differentiable (structural, static or quantising)")
    if path in TABLE_ONLY:
        bounds = (0.0, None, True)
    elif path in CONTROLLER_OBJECT_LEAVES:
        bounds = (None, None, False)
    else:
        bounds = leaf_bounds(path)  # raises for a path that is no continuous leaf
    if path in TABLE_ONLY and family != "table":
        raise ValueError(f"{path!r} is a leaf of the 'table' family only")
    if path in CONTROLLER_OBJECT_LEAVES and family == "baseline":
        raise ValueError(f"{path!r} is not read by the baseline controller (zero gradient)")
    loop = "baseline" if family == "baseline" else "event_driven"
    if any(path.startswith(p) for p in NOT_READ[loop]):
        raise ValueError(f"{path!r} is not read by the {family} controller (zero gradient)")
    positive = path in POSITIVE_LEAVES or (bounds[0] == 0.0 and bounds[2])
    if (lo is None) != (hi is None):
        raise ValueError(f"{path!r}: a box needs both min and max, got min={lo}, max={hi}")
    if transform is None:
        transform = "box" if (lo is not None and hi is not None) else ("log" if positive else "none")
    if transform not in TRANSFORMS:
        raise ValueError(f"transform must be one of {list(TRANSFORMS)}, got {transform!r}")
    if transform == "box":
        if lo is None or hi is None or not hi > lo:
            raise ValueError(f"{path!r}: a box transform needs min < max, got min={lo}, max={hi}")
        blo, bhi, _ = bounds
        if (blo is not None and lo < blo) or (bhi is not None and hi > bhi):
            raise ValueError(f"{path!r}: the box [{lo:g}, {hi:g}] leaves the leaf's bounds "
                             f"[{blo}, {bhi}]")
    elif lo is not None or hi is not None:
        raise ValueError(f"{path!r}: min/max go with transform = \"box\" (the {transform!r} "
                         "transform is unbounded)")
    if transform == "log" and not (positive or (bounds[0] is not None and bounds[0] >= 0)):
        raise ValueError(f"{path!r} is not a positive leaf: use transform \"box\" or \"none\"")
    return DecisionVariable(path, transform, None if lo is None else float(lo),
                            None if hi is None else float(hi))
