"""``kind = "worstcase"``: gradient-based worst-case search (:func:`edcjax.tuning.mc_worst_case`).

Runs ``n_mc`` Monte Carlo scenarios (ids ``[0, n_mc)`` of the ``[montecarlo]`` space) with
H_c2, takes the ``k`` worst valid ones and ascends the deviation by projected gradient
over the spectrum amplitudes and phases, the motor parameters inside their tolerance box
and the mean load in its support. Writes a table per start, the ascent history and the
worst scenario as a re-runnable ``worst_scenario.toml`` (``kind = "simulate"``). Schema::

    [worstcase]
    n_mc = 256
    k = 4
    steps = 30
    learning_rate = 0.05          # Adam step in box-normalised coordinates
    p_norm = 16.0                 # the smooth surrogate that is ascended
    search = ["amplitude_Nm", "phase_rad", "motor", "load_Nm"]
    kp = 1.0                      # optional: H_c2 gains (default montecarlo.edc.hc2)
    kd = 12.0
"""

from __future__ import annotations

import shlex

import numpy as np

from ..config import Checker, ConfigError
from ..montecarlo.config import validate_space
from ..output import Output, atomic_write_text
from ..parameters import GRADIENT_COST

__all__ = ["run", "validate"]

TOP_LEVEL = ("kind", "title", "montecarlo", "worstcase")
SEARCHABLE = ("amplitude_Nm", "phase_rad", "motor", "load_Nm")


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it."""
    from ..parameters import NON_DIFFERENTIABLE

    title, space_cfg = validate_space(config, TOP_LEVEL)
    c = Checker(config.get("worstcase"), "worstcase")
    w = {
        "n_mc": c.int("n_mc", 256, ge=1),
        "k": c.int("k", 4, ge=1, le=1024),
        "steps": c.int("steps", 30, ge=0, le=100_000),
        "learning_rate": c.float("learning_rate", 0.05, gt=0.0),
        "p_norm": c.float("p_norm", 16.0, ge=2.0),
        "kp": c.float("kp", None, gt=0.0),
        "kd": c.float("kd", None, gt=0.0),
    }
    search = c.raw("search", list(SEARCHABLE))
    if not isinstance(search, list) or any(not isinstance(s, str) for s in search):
        raise ConfigError(c.key("search"), f"must be a list of names, got {search!r}")
    if not search:
        raise ConfigError(c.key("search"), "the parameter set is empty")
    for s in search:
        if s in NON_DIFFERENTIABLE or s not in SEARCHABLE:
            why = "is not differentiable" if s in NON_DIFFERENTIABLE else "is unknown"
            raise ConfigError(c.key("search"), f"{s!r} {why}; choose from {list(SEARCHABLE)}")
    w["search"] = list(dict.fromkeys(search))
    c.reject_unknown()
    if w["n_mc"] > space_cfg["n_scenarios"]:
        raise ConfigError("worstcase.n_mc", f"{w['n_mc']} exceeds montecarlo.n_scenarios = "
                                            f"{space_cfg['n_scenarios']}")
    from ..config import check_budget
    from ..montecarlo.config import windows

    (n_edc, _), _ = windows(space_cfg)
    ascent = w["k"] * (w["steps"] + 1) * GRADIENT_COST
    key = "worstcase.steps" if ascent > w["n_mc"] and w["steps"] > 30 else (
        "worstcase.n_mc" if w["n_mc"] > ascent else "worstcase.k")
    check_budget(key, steps=n_edc, batch=w["n_mc"] + ascent, substeps=space_cfg["edc"]["substeps"],
                 what="event-driven pulses; batch = n_mc + k x steps gradients")
    return {"kind": "worstcase", "title": title, "montecarlo": space_cfg, "worstcase": w}


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    import matplotlib.pyplot as plt

    from .. import montecarlo as mc
    from .. import tuning as T
    from ..builder import loop_from_spec, scenario_from_spec, window_from_spec
    from ..controllers import hc2
    from ..result import SaveAt
    from ..simulation import simulate
    from . import job_module

    space = mc.MonteCarloSpace(cfg["montecarlo"], fast=fast)
    w = dict(cfg["worstcase"])
    if fast:
        w.update(n_mc=min(w["n_mc"], 48), k=min(w["k"], 2), steps=min(w["steps"], 3))
    n_mc = min(w["n_mc"], space.n_scenarios)
    e = space.config["edc"]
    ctrl = None
    if w["kp"] is not None or w["kd"] is not None:
        conv = {k: e[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign")}
        ctrl = hc2(w["kp"] or e["hc2"]["kp"], w["kd"] or e["hc2"]["kd"], **conv)
    res = T.mc_worst_case(space, np.arange(n_mc), k=w["k"], steps=w["steps"],
                          learning_rate=w["learning_rate"], p_norm=w["p_norm"], controller=ctrl,
                          search=w["search"])
    worst_id = int(res.table["id"].iloc[int(np.argmax(res.table["found_deviation_rad"]))])
    toml = T.spec_to_toml(res.worst_spec, title="worst case found by edcjax worstcase",
                          comment=f"Found from MC id {worst_id} "
                                  f"of sweep {space.sweep_hash[:12]}; deviation {res.worst_deviation_rad:.6g} rad.")
    atomic_write_text(out.root / "worst_scenario.toml", toml)
    # Re-run the written config as kind = "simulate" would: its validation, the builder.
    import tomllib

    spec = job_module("simulate").validate(tomllib.loads(toml))
    rerun = float(simulate(scenario_from_spec(spec), loop_from_spec(spec), window_from_spec(spec),
                           saveat=SaveAt(trace=False)).summary.deviation_rad)
    gain = res.worst_deviation_rad / res.mc_max_deviation_rad
    # The command as it runs from the directory this job ran in (out.root is --out as given).
    path = out.root / "worst_scenario.toml"
    command = f"edcjax simulate {shlex.quote(str(path))} --out {shlex.quote(str(out.root / 'worst_scenario'))}"
    out.text(
        f"Monte Carlo: {res.n_mc_simulations} scenarios, maximum deviation "
        f"**{res.mc_max_deviation_rad:.4g} rad**. Projected gradient ascent from the {len(res.table)} "
        f"worst, {w['steps']} steps over {w['search']}: **{res.worst_deviation_rad:.4g} rad** "
        f"({100 * (gain - 1):+.1f} % vs the MC maximum) for {res.n_search_simulations} further "
        f"scenario runs (each step: a status pass and a differentiated pass per start), "
        f"{res.wall_s:.1f} s in all. The worst scenario is written to `worst_scenario.toml`; "
        f"re-run it (from the directory this job ran in) with\n\n```bash\n{command}\n```\n\n"
        f"Re-run from that file here: {rerun:.6g} rad.\n")
    out.table("starts", res.table, "Per start: MC deviation and the deviation found by the search [rad].")
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    h = np.where(np.isfinite(res.history), res.history, np.nan)
    for j in range(h.shape[1]):
        ax.plot(h[:, j], "o-", ms=3, label=f"id {int(res.table['id'].iloc[j])}")
    ax.axhline(res.mc_max_deviation_rad, color="k", ls="--", lw=0.8, label="MC maximum")
    ax.set_xlabel("ascent step")
    ax.set_ylabel("deviation [rad]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    out.figure("ascent", fig, "Deviation of each start during the projected gradient ascent.")
    out.value("mc_max_deviation_rad", res.mc_max_deviation_rad)
    out.value("worst_deviation_rad", res.worst_deviation_rad)
    out.value("worst_over_mc", gain)
    out.value("n_mc_simulations", res.n_mc_simulations)
    out.value("n_search_simulations", res.n_search_simulations)
    out.value("rerun_deviation_rad", rerun)
    out.value("wall_s", res.wall_s)
