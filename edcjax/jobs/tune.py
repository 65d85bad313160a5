"""``kind = "tune"``: gradient-based robust tuning through the simulators (:mod:`edcjax.tuning`).

Tunes, on a training batch of scenarios (ids ``[0, n_train)`` of the space that the shared
scenario tables and ``[montecarlo]`` describe), the decision variables of each controller
family named in ``[tuning.variables]`` — ``Hc2``/``Hc1`` (the event-driven controller of
``[controller]``), ``table`` (H_c2 with a per-speed K_d table) and ``baseline`` (the
time-driven loop of ``[baseline]``) — and evaluates the starting (paper/designed) and the
tuned values on held-out scenarios ``[n_train, n_train + n_heldout)`` (disjoint ids, hence
disjoint keys ``fold_in(key, i)``). A decision variable is a continuous leaf of the
scenario tables (by its dotted path) with a transform that keeps it feasible; it starts at
the config's value and must not be drawn. Schema::

    [tuning]
    n_train = 16
    n_heldout = 64
    optimizer = "adam"            # or "lbfgs"
    steps = 40
    learning_rate = 0.05          # Adam step in z (lbfgs: 1.0 = its line search)
    table_speed_knots_rad_s = [200.0, 300.0, 400.0, 500.0]
    group = 0                     # the structural group tuned on (a grid of PPR …)
    [tuning.variables]            # family = [leaf paths or {path, transform, min, max}]
    Hc2 = ["controller.kp", { path = "controller.kd", min = 4.0, max = 40.0 }]
    baseline = ["baseline.kp_V_per_rad", "baseline.kd_V_s_per_rad"]
    # default: Hc2 = controller.kp, controller.kd; baseline = its four gains (log transform)
    [tuning.objective]            # edcjax.tuning.Objective
    p_norm = 8.0
    aggregate = "cvar"            # "softmax", "mean", "max"
    cvar_alpha = 0.25
    rho_max = 0.95                # event-driven: ρ of the nominal loop over the speed grid
    baseline_rho_max = 0.95       # baseline: ρ of its sampled 4-state loop
    stability_weight = 100.0
    stability_speeds_rad_s = [200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0]
    effort_weight = 0.0
    effort_scale_V = 1.0
    max_saturated_fraction = 1.0  # < 1: leave out scenarios the supply cannot drive
    gain_weight = 1e-3            # ‖z − z_start‖² (log-gain regulariser)

Transforms (:mod:`edcjax.parameters`): ``log`` (v = e^z, default for a positive leaf),
``box`` (v = lo + (hi − lo)·σ(z), default when min and max are given; inside the leaf's
schema bounds), ``none``. H_c2's exponents ``controller.gain_exponent`` /
``controller.kd_exponent`` are leaves of the controller object (the config fixes them by
``controller.type``), tunable too.

Speed profiles (docs/startup.md §1, §5): the space's ``[reference]`` may be a profile
(``speeds_rad_s``, its entries drawn like any leaf), e.g. to tune ``controller.kd`` for the
deviation through a speed change, robust over motor tolerances; the ``baseline`` family is
then refused (the time-driven loop does not model a profile).

Timing (docs/timing.md §9): ``[controller.timing]``, ``[baseline.timing]``,
``[[processor.tasks]]`` and the clock and fault keys of ``[encoder]`` and ``[baseline]`` act
(drawn or not): the space's scenarios are the builder's
(:func:`edcjax.builder.scenario_from_spec`).
"""

from __future__ import annotations

import itertools
import time
from typing import Any, Literal

import numpy as np

from ..config import ConfigError
from ..output import Output
from ..parameters import DEFAULT_VARIABLES, FAMILIES, GRADIENT_COST, resolve_variable
from ..schema.base import Table, key, option, quantity, validate as validate_table

__all__ = ["Objective", "Tuning", "VariableEntry", "run", "validate"]

KIND_TABLE = "tuning"
STABILITY_SPEEDS_RAD_S = [200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0]


class VariableEntry(Table):
    """One decision variable written as a table (a plain string is its path alone)."""

    path: str = option(description="leaf path of the scenario config, e.g. controller.kd")
    transform: Literal["log", "box", "none"] | None = option(
        None, description='feasibility transform (default: "box" with min/max, "log" for a positive leaf, else "none")')
    min: float | None = quantity(None, unit="leaf", description="lower end of the box (transform box)")
    max: float | None = quantity(None, unit="leaf", description="upper end of the box (transform box)")


class Objective(Table):
    """The robust objective (:class:`edcjax.tuning.Objective`, module docstring of edcjax.tuning)."""

    p_norm: float = quantity(8.0, unit="1", ge=2.0, description="p of the soft maximum of |e − mean e| over the window")
    aggregate: Literal["cvar", "softmax", "mean", "max"] = option(
        "cvar", description="aggregate over the scenarios of the batch")
    cvar_alpha: float = quantity(0.25, unit="1", gt=0.0, le=1.0, description="CVaR: the worst fraction averaged")
    aggregate_temperature: float = quantity(50.0, unit="1/rad", gt=0.0, description="softmax aggregate: temperature β")
    rho_max: float = quantity(0.95, unit="1", gt=0.0,
                              description="event-driven: allowed spectral radius of the nominal loop")
    baseline_rho_max: float = quantity(0.95, unit="1", gt=0.0,
                                       description="baseline: allowed spectral radius of its sampled loop")
    stability_weight: float = quantity(100.0, unit="1", ge=0.0, description="weight of relu(ρ − ρ_max)²")
    stability_speeds_rad_s: list[float] = option(
        default_factory=lambda: list(STABILITY_SPEEDS_RAD_S), min_length=1,
        description="speeds [rad/s] of the stability penalty")
    effort_weight: float = quantity(0.0, unit="1", ge=0.0, description="weight of (soft-peak |u − ū| / scale)²")
    effort_scale_V: float = quantity(1.0, unit="V", gt=0.0, description="scale of the effort term")
    max_saturated_fraction: float = quantity(
        1.0, unit="1", ge=0.0, le=1.0,
        description="leave out scenarios at the voltage limit in more than this fraction of the window")
    gain_weight: float = quantity(1e-3, unit="1", ge=0.0,
                                  description="weight of ‖z − z_ref‖² (regulariser towards the start)")

    def check(self, prefix: str) -> None:
        if any(not w > 0 for w in self.stability_speeds_rad_s):
            raise ConfigError(key(prefix, "stability_speeds_rad_s"), "speeds must be > 0")


class Tuning(Table):
    """``[tuning]``: the robust tuning run (module docstring)."""

    n_train: int = quantity(16, unit="scenarios", ge=1, description="training scenarios (ids 0 … n_train − 1)")
    n_heldout: int = quantity(64, unit="scenarios", ge=1, description="held-out scenarios (the next ids)")
    optimizer: Literal["adam", "lbfgs"] = option("adam", description="optax optimiser")
    steps: int = quantity(40, unit="1", ge=0, le=100_000, description="optimiser steps")
    learning_rate: float = quantity(0.05, unit="1", gt=0.0, description="Adam step in z (lbfgs: 1.0 = its line search)")
    table_speed_knots_rad_s: list[float] = option(
        default_factory=lambda: [200.0, 300.0, 400.0, 500.0], min_length=1,
        description="speed knots [rad/s] of the table family's K_d table")
    group: int = quantity(0, unit="1", ge=0, description="the structural group (grid point) tuned on")
    variables: dict[str, list[Any]] | None = option(
        None, description="family (Hc2, Hc1, table, baseline) → decision variables: leaf paths or "
                          "{path, transform, min, max} tables (default: Hc2 kp, kd and the baseline's 4 gains)")
    objective: Objective = option(default_factory=Objective, description="the robust objective")

    def check(self, prefix: str) -> None:
        knots = self.table_speed_knots_rad_s
        if knots[0] <= 0 or any(b <= a for a, b in itertools.pairwise(knots)):
            raise ConfigError(key(prefix, "table_speed_knots_rad_s"), "must be positive and strictly increasing")
        if self.variables is None:
            return
        vk = key(prefix, "variables")
        if not self.variables:
            raise ConfigError(vk, 'is empty: name at least one family, e.g. Hc2 = ["controller.kp", "controller.kd"]')
        for fam, entries in self.variables.items():
            fk = key(vk, fam)
            if fam not in FAMILIES:
                raise ConfigError(fk, f"unknown controller family; choose from {list(FAMILIES)}")
            if not entries:
                raise ConfigError(fk, "the parameter set is empty")
            paths = []
            for i, entry in enumerate(entries):
                ek = key(fk, i)
                if isinstance(entry, dict):
                    entry = validate_table(VariableEntry, entry, ek).model_dump()
                elif not isinstance(entry, str):
                    raise ConfigError(ek, "must be a leaf path or a {path, transform, min, max} table, "
                                          f"got {entry!r}")
                try:
                    paths.append(resolve_variable(fam, entry).path)
                except ValueError as exc:
                    raise ConfigError(ek, str(exc)) from None
            if len(set(paths)) != len(paths):
                raise ConfigError(fk, f"lists a leaf twice: {paths!r}")

    def resolved(self) -> dict[str, list]:
        """family → list of DecisionVariable (the defaults when none are given)."""
        raw = self.variables if self.variables is not None else DEFAULT_VARIABLES
        return {fam: [resolve_variable(fam, e) for e in entries] for fam, entries in raw.items()}


def _check_budget(space: dict, t: dict) -> None:
    """Refuse a tuning run over the limits: each family's steps × n_train gradients, then
    the held-out evaluation, on the event-driven window (the baseline's when tuned)."""
    from ..config import check_budget

    fams = list(t["variables"])
    edc_fams = sum(f != "baseline" for f in fams)
    for loop, n_steps, substeps, n in (
            ("event-driven", space["edc_window"][0], space["edc_substeps"], edc_fams),
            ("baseline", space["baseline_window"][0], space["baseline_substeps"], int("baseline" in fams))):
        if not n:
            continue
        per_family = (t["steps"] + 1) * t["n_train"] * GRADIENT_COST + 2 * t["n_heldout"]
        k = "tuning.steps" if t["steps"] * t["n_train"] > 40 * 16 * 10 else "simulation.print_s"
        check_budget(k, steps=n_steps, batch=n * per_family, substeps=substeps,
                     what=f"{loop} updates per scenario; batch = families x (steps x n_train "
                          f"gradients at {GRADIENT_COST:g} passes + held-out)")


def space_summary(config: dict, kind_table: str) -> tuple[str | None, dict, dict]:
    """(title, space config, summary) of a kind built on a scenario space: the top level,
    the scenario tables and ``[montecarlo]`` validated by
    :func:`edcjax.montecarlo.config.validate_space` (no JAX); the summary has what the kind
    tables are checked against (scenario count, the drawn leaves, windows, sub-steps)."""
    import math

    from ..montecarlo.config import derive, validate_space, windows

    title, space = validate_space(config, ("kind", "title", "montecarlo", kind_table))
    d = derive(space)
    variables = [{"path": v.path, "structural": v.structural, "support": v.support,
                  "distribution": (v.rv or {}).get("distribution")} for v in d.variables]
    if d.spectra[0] is not None:  # the spectrum's phases: uniform on [0, 2π) per sine
        variables.append({"path": "disturbance.spectrum.phase_rad", "structural": False,
                          "support": (0.0, 2 * math.pi), "distribution": "uniform"})
    edc, base = windows(d.simulation, d.specs[0])
    spec = d.specs[0]
    return title, space, {"n_scenarios": d.montecarlo["n_scenarios"], "variables": variables,
                          "profile": spec["reference"].get("speeds_rad_s") is not None,
                          "edc_window": edc, "baseline_window": base,
                          "edc_substeps": spec["simulation"]["substeps"],
                          "baseline_substeps": spec["baseline"]["substeps"]}


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it.

    The scenario tables and ``[montecarlo]`` are the space's (:func:`space_summary`);
    ``[tuning]`` is :class:`Tuning`. A decision variable must not be drawn."""
    title, space_cfg, space = space_summary(config, KIND_TABLE)
    t = validate_table(Tuning, config.get(KIND_TABLE), KIND_TABLE)
    tcfg = t.model_dump()
    tcfg["variables"] = {fam: [v.__dict__ for v in vs] for fam, vs in t.resolved().items()}
    if space["profile"] and "baseline" in tcfg["variables"]:
        # The time-driven loop (edcjax.timedriven) does not model a speed profile.
        raise ConfigError("tuning.variables" + (".baseline" if t.variables is not None else ""),
                          "the time-driven baseline does not model a speed profile (reference.speeds_rad_s): "
                          'tune the event-driven families only, e.g. [tuning.variables] Hc2 = ["controller.kd"]'
                          + ("" if t.variables is not None else " (the default tunes the baseline too)"))
    drawn = {v["path"] for v in space["variables"]}
    for fam, vs in tcfg["variables"].items():
        for i, v in enumerate(vs):
            if v["path"] in drawn:
                raise ConfigError(f"tuning.variables.{fam}[{i}]",
                                  f"{v['path']} is drawn in this space; a decision variable must be a "
                                  "fixed leaf (drop its distribution)")
    need = tcfg["n_train"] + tcfg["n_heldout"]
    if need > space["n_scenarios"]:
        raise ConfigError("tuning.n_heldout", f"n_train + n_heldout = {need} exceeds "
                                              f"montecarlo.n_scenarios = {space['n_scenarios']}")
    _check_budget(space, tcfg)
    return {"kind": "tune", "title": title, "space": space_cfg, KIND_TABLE: tcfg}


def _objective(space, ocfg, family):
    from ..tuning import Objective as Obj

    sim = space.nominal_spec["simulation"]
    if family == "baseline":
        n, s = space.baseline_window
        sub, rho = space.nominal_spec["baseline"]["substeps"], ocfg["baseline_rho_max"]
    else:
        n, s = space.edc_window
        sub, rho = sim["substeps"], ocfg["rho_max"]
    kw = {k: v for k, v in ocfg.items() if k not in ("baseline_rho_max", "stability_speeds_rad_s")}
    kw["rho_max"] = rho
    return Obj(n_updates=n, settle_updates=s, substeps=sub,
               stability_speeds_rad_s=tuple(ocfg["stability_speeds_rad_s"]),
               min_speed_fraction=sim["min_speed_fraction"],
               max_speed_fraction=sim["max_speed_fraction"], **kw)


def _rho_row(family, ctrl, motor, speeds, ppr):
    from .. import linear
    from ..tuning import baseline_spectral_radius_jax

    if family == "baseline":
        r = float(baseline_spectral_radius_jax(ctrl))
        return {f"rho_{int(w)}": r for w in speeds}
    return {f"rho_{int(w)}": float(linear.spectral_radius_jax(motor, ctrl, float(w), ppr=ppr))
            for w in speeds}


def _values_text(values: dict) -> str:
    parts = []
    for p, v in values.items():
        v = np.asarray(v, float).reshape(-1)
        parts.append(f"{p}=" + ("/".join(f"{x:.4g}" for x in v)))
    return ", ".join(parts)


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    import jax
    import matplotlib.pyplot as plt
    import pandas as pd

    from .. import montecarlo as mc
    from .. import tuning as T
    from ..builder import motor_from_table
    from ..parameters import DecisionVariable

    t0 = time.perf_counter()
    space = mc.MonteCarloSpace(cfg["space"], fast=fast)
    tcfg = dict(cfg[KIND_TABLE])
    if fast:
        tcfg.update(n_train=min(tcfg["n_train"], 4), n_heldout=min(tcfg["n_heldout"], 8),
                    steps=min(tcfg["steps"], 3))
    ntr, nho = tcfg["n_train"], tcfg["n_heldout"]
    if ntr + nho > space.n_scenarios:
        ntr = max(1, space.n_scenarios // 3)
        nho = space.n_scenarios - ntr
    train_ids, held_ids = np.arange(ntr), np.arange(ntr, ntr + nho)
    group = tcfg["group"]
    motor = motor_from_table(space.nominal_spec["motor"])
    speeds = [200.0, 300.0, 388.0, 400.0, 500.0]
    spec = space.config["spec_deviation_rad"]
    rows, rho_rows, hist = [], [], {}
    knots = tcfg["table_speed_knots_rad_s"]

    def evaluate(label, family, loss, z, extra):
        sc = loss.scenario(z)
        s = T.simulate_family(family, sc, loss_obj[family], trace=False).summary
        d, st = np.asarray(s.deviation_rad), np.asarray(s.status)
        ok = d[st == 0]
        q = np.quantile(ok, [0.5, 0.9, 1.0]) if ok.size else [np.inf] * 3
        ctrl = jax.tree.map(lambda x: x[0], sc.controller)
        r = _rho_row(family, ctrl, motor, speeds, sc.encoder.ppr)
        # Scenarios at the voltage limit for most of the window (the objective's
        # max_saturated_fraction) are counted apart: no gain can drive them.
        sat = np.asarray(s.saturated_fraction) > loss_obj[family].max_saturated_fraction
        drivable = d[(st == 0) & ~sat]
        rows.append({"controller": label, "values": _values_text(loss.values(z)),
                     "heldout_q50_rad": q[0], "heldout_q90_rad": q[1], "heldout_max_rad": q[2],
                     "heldout_max_drivable_rad": float(drivable.max()) if drivable.size else np.inf,
                     "pass_rate": float(np.mean(ok <= spec)) if ok.size else 0.0,
                     "n_failed": int(np.sum(st != 0)), "n_saturated": int(np.sum(sat & (st == 0))),
                     "max_rho": max(r.values()), **extra})
        rho_rows.append({"controller": label, **r})
        return q, (float(drivable.max()) if drivable.size else np.inf)

    loss_obj = {}
    for family, variables in tcfg["variables"].items():
        variables = [DecisionVariable(**v) for v in variables]
        paths = [v.path for v in variables]
        obj = loss_obj[family] = _objective(space, tcfg["objective"], family)
        problem = lambda ids, family=family, paths=paths: T.Problem.on_space(
            family, space, ids, paths, group=group, table_speed_knots_rad_s=knots)
        loss = T.make_loss(problem(train_ids), variables, obj, nominal_motor=motor)
        res = T.tune(loss, steps=tcfg["steps"], learning_rate=tcfg["learning_rate"],
                     optimizer=tcfg["optimizer"])
        hist[family] = res.history
        held_loss = T.make_loss(problem(held_ids), variables, obj, nominal_motor=motor)
        hl = jax.jit(lambda z, held=held_loss: held(z)[0])  # binds this iteration's loss (ruff B023)
        before, after = float(hl(held_loss.z_ref)), float(hl(res.z))
        start = "paper" if family != "baseline" else "designed"
        q0 = None
        if family != "table":  # the table starts at the paper H_c2: one row for both
            q0 = evaluate(f"{family} {start}", family, held_loss, held_loss.z_ref,
                          {"heldout_objective": before, "n_simulations": 0, "tune_wall_s": 0.0})
        q1 = evaluate(f"{family} tuned", family, held_loss, res.z,
                      {"heldout_objective": after, "n_simulations": res.n_simulations,
                       "tune_wall_s": res.wall_s})
        out.value(f"{family}_start", {k: np.asarray(v).tolist() for k, v in problem(train_ids).initial.items()})
        out.value(f"{family}_tuned", {k: np.asarray(v).tolist() for k, v in res.values.items()})
        out.value(f"{family}_heldout_objective", {"start": before, "tuned": after})
        if q0 is not None:
            (q0, m0), (q1, m1) = q0, q1
            out.value(f"{family}_heldout_max_deviation_rad", {"start": float(q0[2]), "tuned": float(q1[2])})
            out.value(f"{family}_heldout_q90_deviation_rad", {"start": float(q0[1]), "tuned": float(q1[1])})
            out.value(f"{family}_heldout_q50_deviation_rad", {"start": float(q0[0]), "tuned": float(q1[0])})
            out.value(f"{family}_heldout_max_drivable_deviation_rad", {"start": m0, "tuned": m1})
        out.value(f"{family}_n_simulations", res.n_simulations)
        out.value(f"{family}_wall_s", res.wall_s)

    drawn = ", ".join(f"`{v.path}`" for v in space.variables) or "none"
    out.text(
        f"Tuned on {ntr} training scenarios (ids 0–{ntr - 1}) and evaluated on {nho} held-out "
        f"scenarios (ids {ntr}–{ntr + nho - 1}, disjoint keys) of the sweep space "
        f"(hash `{space.sweep_hash[:12]}`, group {group}), optimizer {tcfg['optimizer']}, "
        f"{tcfg['steps']} steps. Drawn leaves: {drawn}. Decision variables: "
        + "; ".join(f"{fam}: " + ", ".join(f"`{v['path']}` ({v['transform']})" for v in vs)
                    for fam, vs in tcfg["variables"].items()) + ".\n\n"
        "**Known issue.** Without a voltage limit, encoder noise or quantisation, more gain "
        "always lowers the deviation until the loop nears instability, so unregularised gains "
        "grow until only the stability penalty relu(ρ − ρ_max)² stops them. A drawn voltage "
        "limit and computational delay (experiments/tune_implementation.toml) can price gain "
        "inside the simulated loop, but need not stop it: check in the history table whether "
        "the gains stopped moving. The objective "
        f"therefore includes ρ_max = {tcfg['objective']['rho_max']:g} on the nominal loop over "
        f"{tcfg['objective']['stability_speeds_rad_s']} rad/s, a regulariser towards the start "
        f"(weight {tcfg['objective']['gain_weight']:g}) and an effort term (weight "
        f"{tcfg['objective']['effort_weight']:g}); read tuned gains as 'as high as the margin "
        "allows', not as an optimum of a complete model.\n")
    out.table("comparison", pd.DataFrame(rows),
              "Paper/designed vs tuned values on the same held-out scenarios: deviation "
              "quantiles over valid scenarios [rad], pass rate against the spec, max spectral "
              "radius over 200–500 rad/s (baseline: its sampled loop), scenario runs and time.")
    out.table("spectral_radius", pd.DataFrame(rho_rows),
              "Spectral radius of the linearised nominal loop per speed [rad/s] (baseline: "
              "sampled loop, speed independent).")
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    for fam, h in hist.items():
        ax.plot(h["step"], h["loss"] / h["loss"].iloc[0], "o-", ms=3, label=f"{fam} (loss / initial)")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("training objective (normalised)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    out.figure("loss_history", fig, "Training objective per step, normalised by its initial value.")
    all_hist = pd.concat([h.assign(family=f) for f, h in hist.items()], ignore_index=True)
    out.table("history", all_hist, "Loss history: objective terms and decision values per step.")
    out.value("wall_s", time.perf_counter() - t0)
