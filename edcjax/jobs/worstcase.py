"""``kind = "worstcase"``: gradient-based worst-case search (:func:`edcjax.tuning.mc_worst_case`).

Runs ``n_mc`` Monte Carlo scenarios (ids ``[0, n_mc)`` of the space the scenario tables
describe) with the event-driven controller, takes the ``k`` worst valid ones and ascends
the deviation by projected gradient over the drawn leaves named in ``search`` (leaf paths,
or the groups ``motor``, ``spectrum``, ``sheets``, ``load_Nm``, ``phase_rad``, ``timing``; the
timing leaves: ``controller.timing.execution_time_s`` / ``execution_spread_s``, ``baseline.timing.*``,
the tasks' ``processor.tasks[i].execution_time_s``, each when drawn from a continuous
distribution; the group ``timing`` is all of them), each kept
inside its distribution's support (ascent in support-normalised coordinates, clipped;
full-turn phases wrap). Reports the MC maximum, the found worst and whether it is worse;
writes a table per start, the ascent history and the worst scenario as a re-runnable
``worst_scenario.toml`` (``kind = "simulate"``). Schema::

    [worstcase]
    n_mc = 256
    k = 4
    steps = 30
    learning_rate = 0.05          # Adam step in support-normalised coordinates
    p_norm = 16.0                 # the smooth surrogate that is ascended
    controller = "Hc2"            # or "Hc1"; its gains are [controller]'s
    max_saturated_fraction = 1.0  # < 1: a scenario the supply cannot drive is no worst case
    search = ["controller.delay_fraction", "controller.voltage_limit_V", "disturbance.spectrum.phase_rad"]

Speed profiles (docs/startup.md §1, §5): the space's ``[reference]`` may be a profile (its
entries drawn, not searched); the worst scenario's file carries the profile's keys.

Timing (docs/timing.md §9): the timing tables and the encoder's clock and fault keys act
(the space's scenarios are the builder's, :func:`edcjax.builder.scenario_from_spec`); the
worst scenario's file carries them (:func:`edcjax.tuning.spec_to_toml`).
"""

from __future__ import annotations

import shlex
from typing import Literal

import numpy as np

from ..config import ConfigError
from ..output import Output, atomic_write_text
from ..parameters import GRADIENT_COST, NON_DIFFERENTIABLE, SEARCH_GROUPS, in_search_group
from ..schema.base import Table, key, option, quantity, validate as validate_table

__all__ = ["Worstcase", "run", "validate"]

CONTINUOUS = ("uniform", "loguniform", "normal")
"""Distributions whose leaves the ascent moves (a tolerance is one of the first three)."""
KIND_TABLE = "worstcase"
DEFAULT_SEARCH = ["spectrum", "motor", "load_Nm"]


class Worstcase(Table):
    """``[worstcase]``: the search (module docstring)."""

    n_mc: int = quantity(256, unit="scenarios", ge=1, description="Monte Carlo scenarios run first (ids 0 … n_mc − 1)")
    k: int = quantity(4, unit="starts", ge=1, le=1024, description="worst MC scenarios the ascent starts from")
    steps: int = quantity(30, unit="1", ge=0, le=100_000, description="ascent steps")
    learning_rate: float = quantity(0.05, unit="1", gt=0.0,
                                    description="Adam step in support-normalised coordinates")
    p_norm: float = quantity(16.0, unit="1", ge=2.0, description="p of the soft deviation that is ascended")
    controller: Literal["Hc2", "Hc1"] = option("Hc2", description="the event-driven controller searched")
    max_saturated_fraction: float = quantity(
        1.0, unit="1", ge=0.0, le=1.0,
        description="a scenario at the voltage limit in more than this fraction of the window is no worst case")
    group: int = quantity(0, unit="1", ge=0,
                          description="the structural group (grid point) searched")
    search: list[str] = option(default_factory=lambda: list(DEFAULT_SEARCH),
                               description="drawn leaf paths, or groups: motor, spectrum, sheets, load_Nm, "
                                           "phase_rad, timing")

    def check(self, prefix: str) -> None:
        k = key(prefix, "search")
        if not self.search:
            raise ConfigError(k, "the parameter set is empty")
        for s in self.search:
            if s in NON_DIFFERENTIABLE:
                raise ConfigError(k, f"{s!r} is not differentiable (structural, static or quantising)")
            if s not in SEARCH_GROUPS and "." not in s:
                raise ConfigError(k, f"{s!r} is unknown: a drawn leaf path (e.g. controller.delay_fraction) "
                                     f"or a group {list(SEARCH_GROUPS)}")


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it.

    That each ``search`` entry is a drawn, continuous, bounded leaf of the space is checked
    against the space's variables (``worstcase.search``)."""
    from .tune import space_summary

    title, space_cfg, space = space_summary(config, KIND_TABLE)
    w = validate_table(Worstcase, config.get(KIND_TABLE), KIND_TABLE).model_dump()
    w["search"] = list(dict.fromkeys(w["search"]))
    drawn = {v["path"]: v for v in space["variables"]}
    for s in w["search"]:
        if s in SEARCH_GROUPS:
            if not any(in_search_group(p, s) for p in drawn):
                raise ConfigError("worstcase.search", f"{s!r}: no drawn leaf of this group in the space")
        elif s not in drawn:
            raise ConfigError("worstcase.search", f"{s!r} is not a drawn leaf of the space; drawn: "
                                                  f"{sorted(drawn)}")
        elif drawn[s]["structural"]:
            raise ConfigError("worstcase.search", f"{s!r} is structural (a grid axis), not continuous")
        elif s.startswith("reference.") and s.endswith("]"):
            # The worst scenario's file is written leaf by scalar leaf
            # (edcjax.tuning.worst_spec); a profile's list entries are not ascended.
            raise ConfigError("worstcase.search", f"{s!r}: a speed profile's entries are not searched (they are "
                                                  "drawn; the ascent moves scalar leaves only)")
        else:
            # What the ascent can move (edcjax.tuning._searchable, checked here without JAX):
            # a continuous distribution with a bounded support, or a phase over its turn.
            v = drawn[s]
            dist = v.get("distribution")
            if dist not in CONTINUOUS and not (s.endswith("phase_rad") and v["support"] is not None):
                raise ConfigError("worstcase.search", f"{s!r} is drawn from a {dist!r} distribution; only "
                                                      f"{list(CONTINUOUS)} leaves can be ascended")
    if w["n_mc"] > space["n_scenarios"]:
        raise ConfigError("worstcase.n_mc", f"{w['n_mc']} exceeds montecarlo.n_scenarios = "
                                            f"{space['n_scenarios']}")
    from ..config import check_budget

    ascent = w["k"] * (w["steps"] + 1) * GRADIENT_COST
    k = "worstcase.steps" if ascent > w["n_mc"] and w["steps"] > 30 else (
        "worstcase.n_mc" if w["n_mc"] > ascent else "worstcase.k")
    check_budget(k, steps=space["edc_window"][0], batch=w["n_mc"] + ascent,
                 substeps=space["edc_substeps"], what="event-driven pulses; batch = n_mc + k x steps gradients")
    return {"kind": "worstcase", "title": title, "space": space_cfg, KIND_TABLE: w}


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    import matplotlib.pyplot as plt

    from .. import montecarlo as mc
    from .. import tuning as T
    from ..builder import loop_from_spec, scenario_from_spec, window_from_spec
    from ..result import SaveAt
    from ..simulation import simulate
    from . import job_module

    space = mc.MonteCarloSpace(cfg["space"], fast=fast)
    w = dict(cfg[KIND_TABLE])
    if fast:
        w.update(n_mc=min(w["n_mc"], 48), k=min(w["k"], 2), steps=min(w["steps"], 3))
    n_mc = min(w["n_mc"], space.n_scenarios)
    res = T.mc_worst_case(space, np.arange(n_mc), k=w["k"], steps=w["steps"],
                          learning_rate=w["learning_rate"], p_norm=w["p_norm"],
                          controller=w["controller"], group=w["group"], search=w["search"],
                          max_saturated_fraction=w["max_saturated_fraction"])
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
    worse = bool(res.worst_deviation_rad > res.mc_max_deviation_rad)
    found = ", ".join(f"`{p}` = " + np.array2string(np.asarray(v), precision=4)
                      for p, v in res.found_values.items())
    out.text(
        f"Monte Carlo: {res.n_mc_simulations} scenarios"
        + (f" ({res.n_mc_saturated} at the voltage limit in more than "
           f"{w['max_saturated_fraction']:g} of the window, a supply below the feed-forward "
           "voltage: not counted as worst cases)" if w["max_saturated_fraction"] < 1 else "")
        + ", maximum deviation "
        f"**{res.mc_max_deviation_rad:.4g} rad**. Projected gradient ascent from the {len(res.table)} "
        f"worst, {w['steps']} steps over {list(res.variables)} (each inside its distribution's "
        f"support): **{res.worst_deviation_rad:.4g} rad** "
        f"({100 * (gain - 1):+.1f} % vs the MC maximum: "
        f"**{'worse than' if worse else 'not worse than'} the Monte Carlo maximum**) at {found}, "
        f"for {res.n_search_simulations} further "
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
    out.value("worse_than_mc", worse)
    out.value("found_values", {p: np.asarray(v).tolist() for p, v in res.found_values.items()})
    out.value("n_mc_simulations", res.n_mc_simulations)
    out.value("n_mc_saturated", res.n_mc_saturated)
    out.value("n_search_simulations", res.n_search_simulations)
    out.value("rerun_deviation_rad", rerun)
    out.value("wall_s", res.wall_s)
