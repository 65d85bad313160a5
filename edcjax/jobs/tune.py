"""``kind = "tune"``: gradient-based robust tuning through the simulators (:mod:`edcjax.tuning`).

Tunes, on a training batch of Monte Carlo scenarios (ids ``[0, n_train)`` of the
``[montecarlo]`` space), each controller family named in ``[tuning.parameters]`` —
``Hc2`` (ScheduledPD leaves), ``table`` (H_c2 with a per-speed K_d table) and
``baseline`` (the 4 ObserverPD gains, time-driven loop) — and evaluates paper/designed
and tuned gains on held-out scenarios ``[n_train, n_train + n_heldout)`` (disjoint ids,
hence disjoint keys ``fold_in(key, i)``). Schema::

    [tuning]
    n_train = 16
    n_heldout = 64
    optimizer = "adam"            # or "lbfgs"
    steps = 40
    learning_rate = 0.05          # Adam step in log-gain (lbfgs: 1.0 = its line search)
    table_speed_knots_rad_s = [200.0, 300.0, 400.0, 500.0]
    [tuning.parameters]           # family = [tuned leaves]; default Hc2 = ["kp", "kd"] and
    Hc2 = ["kp", "kd"]            # baseline = all four gains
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
    gain_weight = 1e-3
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from ..config import Checker, ConfigError
from ..montecarlo.config import validate_space
from ..output import Output
from ..parameters import GRADIENT_COST

__all__ = ["run", "validate"]

TOP_LEVEL = ("kind", "title", "montecarlo", "tuning")
DEFAULT_PARAMETERS = {"Hc2": ["kp", "kd"],
                      "baseline": ["observer_position_gain", "observer_velocity_gain_per_s",
                                   "kp_V_per_rad", "kd_V_s_per_rad"]}


def _parameters(c: Checker) -> dict:
    from ..parameters import FAMILIES, NON_DIFFERENTIABLE

    raw = c.raw("parameters", None)
    if raw is None:
        return {k: list(v) for k, v in DEFAULT_PARAMETERS.items()}
    p = Checker(raw, c.key("parameters"))
    if not raw:
        raise ConfigError(p.prefix, "is empty: name at least one family, e.g. Hc2 = [\"kp\", \"kd\"]")
    out = {}
    for fam in raw:
        key = p.key(fam)
        if fam not in FAMILIES:
            raise ConfigError(key, f"unknown controller family; choose from {sorted(FAMILIES)}")
        names = p.raw(fam)
        if not isinstance(names, list) or any(not isinstance(n, str) for n in names):
            raise ConfigError(key, f"must be a list of parameter names, got {names!r}")
        if not names:
            raise ConfigError(key, "the parameter set is empty")
        for n in names:
            if n in NON_DIFFERENTIABLE:
                raise ConfigError(key, f"{n!r} is not differentiable (static or integer); "
                                       f"choose from {sorted(FAMILIES[fam])}")
            if n not in FAMILIES[fam]:
                raise ConfigError(key, f"unknown parameter {n!r}; choose from {sorted(FAMILIES[fam])}")
        if len(set(names)) != len(names):
            raise ConfigError(key, f"lists a parameter twice: {names!r}")
        out[fam] = list(names)
    p.reject_unknown()
    return out


def validate_objective(c: Checker) -> dict:
    o = Checker(c.raw("objective", None), c.key("objective"))
    out = {
        "p_norm": o.float("p_norm", 8.0, ge=2.0),
        "aggregate": o.str("aggregate", "cvar", choices=("cvar", "softmax", "mean", "max")),
        "cvar_alpha": o.float("cvar_alpha", 0.25, gt=0.0, le=1.0),
        "aggregate_temperature": o.float("aggregate_temperature", 50.0, gt=0.0),
        "rho_max": o.float("rho_max", 0.95, gt=0.0),
        "baseline_rho_max": o.float("baseline_rho_max", 0.95, gt=0.0),
        "stability_weight": o.float("stability_weight", 100.0, ge=0.0),
        "stability_speeds_rad_s": o.floats("stability_speeds_rad_s")
        or [200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0],
        "effort_weight": o.float("effort_weight", 0.0, ge=0.0),
        "effort_scale_V": o.float("effort_scale_V", 1.0, gt=0.0),
        "gain_weight": o.float("gain_weight", 1e-3, ge=0.0),
    }
    if any(w <= 0 for w in out["stability_speeds_rad_s"]):
        raise ConfigError(o.key("stability_speeds_rad_s"), "speeds must be > 0")
    o.reject_unknown()
    return out


def _check_budget(space_cfg: dict, t: dict) -> None:
    """Refuse a tuning run over the limits: each family's steps × n_train gradients, then
    the held-out evaluation, on the event-driven window (the baseline's when tuned)."""
    from ..config import check_budget
    from ..montecarlo.config import windows

    (n_edc, _), (n_base, _) = windows(space_cfg)
    edc_fams = sum(f != "baseline" for f in t["parameters"])
    for loop, n_steps, substeps, fams in (
            ("event-driven", n_edc, space_cfg["edc"]["substeps"], edc_fams),
            ("baseline", n_base, space_cfg["baseline"]["substeps"], int("baseline" in t["parameters"]))):
        if not fams:
            continue
        per_family = (t["steps"] + 1) * t["n_train"] * GRADIENT_COST + 2 * t["n_heldout"]
        key = "tuning.steps" if t["steps"] * t["n_train"] > 40 * 16 * 10 else "montecarlo.simulation.print_s"
        check_budget(key, steps=n_steps, batch=fams * per_family, substeps=substeps,
                     what=f"{loop} updates per scenario; batch = families x (steps x n_train "
                          f"gradients at {GRADIENT_COST:g} passes + held-out)")


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it."""

    title, space_cfg = validate_space(config, TOP_LEVEL)
    c = Checker(config.get("tuning"), "tuning")
    t = {
        "n_train": c.int("n_train", 16, ge=1),
        "n_heldout": c.int("n_heldout", 64, ge=1),
        "optimizer": c.str("optimizer", "adam", choices=("adam", "lbfgs")),
        "steps": c.int("steps", 40, ge=0, le=100_000),
        "learning_rate": c.float("learning_rate", 0.05, gt=0.0),
        "table_speed_knots_rad_s": c.floats("table_speed_knots_rad_s") or [200.0, 300.0, 400.0, 500.0],
        "parameters": _parameters(c),
        "objective": validate_objective(c),
    }
    knots = t["table_speed_knots_rad_s"]
    if any(b <= a for a, b in itertools.pairwise(knots)) or knots[0] <= 0:
        raise ConfigError(c.key("table_speed_knots_rad_s"), "must be positive and strictly increasing")
    c.reject_unknown()
    need = t["n_train"] + t["n_heldout"]
    if need > space_cfg["n_scenarios"]:
        raise ConfigError("tuning.n_heldout", f"n_train + n_heldout = {need} exceeds "
                                              f"montecarlo.n_scenarios = {space_cfg['n_scenarios']}")
    _check_budget(space_cfg, t)
    return {"kind": "tune", "title": title, "montecarlo": space_cfg, "tuning": t}


def _families(space, tcfg):
    """(family, base controller, mc controller name, tuned names) per family."""
    from ..controllers import hc2
    from ..motor import MotorParams
    from ..observer import ObserverPD
    from ..tuning import GainTablePD

    e, b = space.config["edc"], space.config["baseline"]
    conv = {k: e[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign")}
    paper = hc2(e["hc2"]["kp"], e["hc2"]["kd"], **conv)
    out = []
    for fam, names in tcfg["parameters"].items():
        if fam == "Hc2":
            out.append((fam, paper, "Hc2", names))
        elif fam == "table":
            out.append((fam, GainTablePD.from_pd(paper, tcfg["table_speed_knots_rad_s"]), "Hc2", names))
        else:
            ctrl = ObserverPD(**{k: b[k] for k in DEFAULT_PARAMETERS["baseline"]},
                              model=MotorParams(**space.config["motor"]),
                              sample_period_s=b["sample_period_s"])
            out.append((fam, ctrl, "baseline", names))
    return paper, out


def _objective(space, ocfg, family):
    from ..tuning import Objective

    if family == "baseline":
        n, s = space.baseline_window
        sub, rho = space.config["baseline"]["substeps"], ocfg["baseline_rho_max"]
    else:
        n, s = space.edc_window
        sub, rho = space.config["edc"]["substeps"], ocfg["rho_max"]
    kw = {k: v for k, v in ocfg.items() if k not in ("baseline_rho_max", "stability_speeds_rad_s")}
    kw["rho_max"] = rho
    return Objective(n_updates=n, settle_updates=s, substeps=sub,
                     stability_speeds_rad_s=tuple(ocfg["stability_speeds_rad_s"]),
                     min_speed_fraction=space.config["simulation"]["min_speed_fraction"],
                     max_speed_fraction=space.config["simulation"]["max_speed_fraction"], **kw)


def _rho_row(family, ctrl, motor, speeds):
    from .. import linear
    from ..tuning import baseline_spectral_radius_jax

    if family == "baseline":
        r = float(baseline_spectral_radius_jax(ctrl))
        return {f"rho_{int(w)}": r for w in speeds}
    return {f"rho_{int(w)}": float(linear.spectral_radius_jax(motor, ctrl, float(w))) for w in speeds}


def _gains_text(ctrl, names):
    parts = []
    for n in names:
        v = np.asarray(getattr(ctrl, n), float).reshape(-1)
        parts.append(f"{n}=" + ("/".join(f"{x:.4g}" for x in v)))
    return ", ".join(parts)


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    import jax
    import matplotlib.pyplot as plt
    import pandas as pd

    from .. import montecarlo as mc
    from .. import tuning as T
    from ..motor import MotorParams

    t0 = time.perf_counter()
    space = mc.MonteCarloSpace(cfg["montecarlo"], fast=fast)
    tcfg = dict(cfg["tuning"])
    if fast:
        tcfg.update(n_train=min(tcfg["n_train"], 4), n_heldout=min(tcfg["n_heldout"], 8),
                    steps=min(tcfg["steps"], 3))
    ntr, nho = tcfg["n_train"], tcfg["n_heldout"]
    if ntr + nho > space.n_scenarios:
        ntr = max(1, space.n_scenarios // 3)
        nho = space.n_scenarios - ntr
    train_ids, held_ids = np.arange(ntr), np.arange(ntr, ntr + nho)
    motor = MotorParams(**space.config["motor"])
    speeds = [200.0, 300.0, 388.0, 400.0, 500.0]
    spec = space.config["spec_deviation_rad"]
    paper, families = _families(space, tcfg)
    rows, rho_rows, hist = [], [], {}

    def evaluate(label, family, mcname, ctrl, names, obj, extra):
        held = T.with_controller(mc.scenarios(space, held_ids, mcname), ctrl)
        s = T.simulate_family(family, held, obj, trace=False).summary
        d, st = np.asarray(s.deviation_rad), np.asarray(s.status)
        ok = d[st == 0]
        q = np.quantile(ok, [0.5, 0.9, 1.0]) if ok.size else [np.inf] * 3
        r = _rho_row(family, ctrl, motor, speeds)
        rows.append({"controller": label, "gains": _gains_text(ctrl, names),
                     "heldout_q50_rad": q[0], "heldout_q90_rad": q[1], "heldout_max_rad": q[2],
                     "pass_rate": float(np.mean(ok <= spec)) if ok.size else 0.0,
                     "n_failed": int(np.sum(st != 0)), "max_rho": max(r.values()), **extra})
        rho_rows.append({"controller": label, **r})

    for family, base, mcname, names in families:
        obj = _objective(space, tcfg["objective"], family)
        train = mc.scenarios(space, train_ids, mcname)
        loss = T.make_loss(family, train, base, names, obj, nominal_motor=motor)
        res = T.tune(loss, steps=tcfg["steps"], learning_rate=tcfg["learning_rate"],
                     optimizer=tcfg["optimizer"])
        hist[family] = res.history
        held_loss = T.make_loss(family, mc.scenarios(space, held_ids, mcname), base, names, obj,
                                nominal_motor=motor)
        hl = jax.jit(lambda z, held=held_loss: held(z)[0])  # binds this iteration's loss (ruff B023)
        before, after = float(hl(held_loss.z_ref)), float(hl(res.z))
        start = "paper" if family != "baseline" else "designed"
        if family != "table":  # the table starts at the paper H_c2: one row for both
            evaluate(f"{family} {start}", family, mcname, base, names, obj,
                     {"heldout_objective": before, "n_simulations": 0, "tune_wall_s": 0.0})
        evaluate(f"{family} tuned", family, mcname, res.controller, names, obj,
                 {"heldout_objective": after, "n_simulations": res.n_simulations,
                  "tune_wall_s": res.wall_s})
        out.value(f"{family}_tuned", {k: np.asarray(v).tolist() for k, v in res.values.items()})
        out.value(f"{family}_heldout_objective", {"start": before, "tuned": after})
        out.value(f"{family}_n_simulations", res.n_simulations)
        out.value(f"{family}_wall_s", res.wall_s)

    out.text(
        f"Tuned on {ntr} training scenarios (ids 0–{ntr - 1}) and evaluated on {nho} held-out "
        f"scenarios (ids {ntr}–{ntr + nho - 1}, disjoint keys) of the sweep space "
        f"(hash `{space.sweep_hash[:12]}`), optimizer {tcfg['optimizer']}, {tcfg['steps']} steps.\n\n"
        "**Known issue.** Without a voltage limit, encoder noise or quantisation, more gain "
        "always lowers the deviation until the loop nears instability, so unregularised gains "
        "grow until only the stability penalty relu(ρ − ρ_max)² stops them. The objective "
        f"therefore includes ρ_max = {tcfg['objective']['rho_max']:g} on the nominal loop over "
        f"{tcfg['objective']['stability_speeds_rad_s']} rad/s, a log-gain regulariser "
        f"(weight {tcfg['objective']['gain_weight']:g}) and an effort term (weight "
        f"{tcfg['objective']['effort_weight']:g}); read tuned gains as 'as high as the margin "
        "allows', not as an optimum of a complete model.\n")
    out.table("comparison", pd.DataFrame(rows),
              "Paper/designed vs tuned gains on the same held-out scenarios: deviation "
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
    out.table("history", all_hist, "Loss history: objective terms and parameter values per step.")
    out.value("wall_s", time.perf_counter() - t0)
