"""``kind = "montecarlo"``: the Monte Carlo robustness analyser (:mod:`edcjax.montecarlo`).

Runs every scenario id of the space (the scenario tables at the top level, any numeric
leaf a random variable, and ``[montecarlo]``) with every controller of
``montecarlo.controllers`` (paired: the same plant and disturbance for each) in every
structural group it reads, chunk by chunk, and writes::

    DIR/chunks/chunk_XXXXX.parquet   per-scenario rows of each finished chunk (atomic)
    DIR/chunks/manifest.json         sweep hash, versions, seed, devices, x64
    DIR/tables/scenarios.{parquet,csv}            one row per id × (controller, group),
                                                  a column per drawn leaf (dotted path)
    DIR/tables/aggregates.{parquet,csv,md}        (controller, group) × speed bin
    DIR/tables/worst.{csv,md}                     the worst_k valid scenarios per controller
    DIR/traces/worst_<controller>.parquet         their full traces (re-run by id)
    DIR/figures/*.png, report.md, summary.json, manifest.json

**Resume.** ``montecarlo.resume = true`` (on the command line ``--set
montecarlo.resume=true``, or the environment variable ``EDCJAX_RESUME=1``) continues a
killed sweep from its finished chunks; it refuses (one-line ConfigError) if the sweep's
config hash differs from the one in ``DIR/chunks/manifest.json``. Each chunk file found
is verified against the integrity record written with it (id range, row count, sweep
hash, SHA-256 of its rows); one that fails is recomputed, with one line on stderr saying
which and why. Without resume the sweep starts afresh and removes earlier chunk files.

**Null statistics.** An aggregate group without a valid scenario has ``n_valid = 0`` and
null deviation quantiles and means: null in ``aggregates.parquet`` and ``summary.json``,
an empty field in ``aggregates.csv``, ``null`` in ``aggregates.md`` and the report.

**Re-run one scenario.** ``montecarlo.rerun_id = i`` runs only scenario ``i`` (for every
controller) with its full trace: ``tables/rerun.csv``, ``traces/rerun_<id>_<controller>.csv``
and a figure. No chunks are touched.

Timing (docs/timing.md §9): ``[controller.timing]``, ``[baseline.timing]``,
``[[processor.tasks]]`` and the clock and fault keys of ``[encoder]`` and ``[baseline]`` act,
and their numeric leaves may be drawn: every scenario is the builder's
(:func:`edcjax.builder.scenario_from_spec`, under ``vmap``).
"""

from __future__ import annotations

import io
import os

import numpy as np

from ..config import ConfigError
from ..montecarlo.config import validate_space
from ..montecarlo.space import SPEED
from ..output import Output, atomic_write_bytes, atomic_write_text

__all__ = ["aggregate_values", "resume_requested", "run", "validate", "write_aggregates"]

TOP_LEVEL = ("kind", "title", "montecarlo")
RESUME_ENV = "EDCJAX_RESUME"
#: the group label of a controller that reads no structural axis (or a space without groups)
NO_GROUP = "—"


def validate(config: dict) -> dict:
    """Check the whole config (one-line :class:`ConfigError` naming the key); normalise it
    (``space``: the space config :class:`~edcjax.montecarlo.MonteCarloSpace` takes)."""
    title, space = validate_space(config, TOP_LEVEL)
    return {"kind": "montecarlo", "title": title, "space": space,
            "montecarlo": space["montecarlo"]}


def resume_requested(cfg: dict) -> bool:
    """``montecarlo.resume`` or the environment variable ``EDCJAX_RESUME`` (1/true/yes)."""
    env = os.environ.get(RESUME_ENV, "").strip().lower()
    if env not in ("", "0", "false", "no", "1", "true", "yes"):
        raise ConfigError(RESUME_ENV, f"must be 1/true/yes or 0/false/no, got {env!r}")
    return bool(cfg["montecarlo"].get("resume", False)) or env in ("1", "true", "yes")


def _null_md(frame):
    """The frame for the Markdown table (and the report): NaN cells as the text ``null``."""
    out = frame.copy()
    for col in out.columns:
        if out[col].dtype.kind == "f" and out[col].isna().any():
            out[col] = [("null" if v != v else float(v)) for v in out[col]]
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if x == x else None  # NaN (no valid scenario): null in summary.json


def write_aggregates(out: Output, agg, spec_deviation_rad: float) -> None:
    """``tables/aggregates.{parquet,csv,md}`` and the report's table. A group without a
    valid scenario has null statistics: null in Parquet, an empty CSV field, ``null`` in
    Markdown."""
    _parquet(out.root / "tables" / "aggregates.parquet", agg)
    out.table(
        "aggregates", _null_md(agg),
        f"Per controller × speed bin: deviation quantiles over the VALID scenarios (status ok; "
        f"stalled, over-speed and non-finite runs are left out, for every controller alike; "
        f"null: no valid scenario in the group), pass rate = share of all scenarios that are "
        f"valid and ≤ {spec_deviation_rad:g} rad, counts of valid and failed scenarios "
        "and failures by status. Empty groups are dropped.",
    )
    # The CSV with empty fields for null (what CSV readers take for missing), not "null".
    atomic_write_text(out.root / "tables" / "aggregates.csv", agg.to_csv(index=False))


def aggregate_values(out: Output, agg, labels: dict | None = None) -> None:
    """The per-controller headline numbers of summary.json (null: no valid scenario).

    Keys ``<controller>.<stat>``; with several groups ``<controller>[<label>].<stat>``
    where ``labels`` maps (controller, group) to a readable label such as
    ``encoder.ppr=4`` (else ``<controller>_g<group>``); a controller that reads no
    structural axis (label "—") keeps the plain ``<controller>.<stat>``."""
    n_groups = agg["group"].nunique() if "group" in agg.columns else 1
    for _, row in agg[agg["speed_bin"] == "all"].iterrows():
        c, g = row["controller"], int(row["group"]) if "group" in agg.columns else 0
        if n_groups == 1:
            name = c
        elif labels is not None and (c, g) in labels:
            name = c if labels[(c, g)] == NO_GROUP else f"{c}[{labels[(c, g)]}]"
        else:
            name = f"{c}_g{g}"
        out.value(f"{name}.pass_rate", float(row["pass_rate"]))
        out.value(f"{name}.deviation_max_rad", _finite_or_none(row["deviation_max_rad"]))
        out.value(f"{name}.deviation_p99_rad", _finite_or_none(row["deviation_p99_rad"]))
        out.value(f"{name}.n_valid", int(row["n_valid"]))
        out.value(f"{name}.n_failed", int(row["n_failed"]))
        for s in ("stalled", "nonfinite", "overspeed"):
            out.value(f"{name}.n_{s}", int(row[f"n_{s}"]))


def _parquet(path, frame) -> None:
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    atomic_write_bytes(path, buf.getvalue())


def _trace_frame(res, controller: str, sid: int):
    frame = res.trace_frame()
    frame.insert(0, "controller", controller)
    frame.insert(0, "id", sid)
    return frame


def _trace_xy(frame):
    """(t_s, e_θ) of a trace: both loops record the true position error at their updates."""
    return frame["t_s"].to_numpy(), frame["position_error_rad"].to_numpy()


def _window_start_s(space, controller: str, frame, group: int = 0) -> float | None:
    edc, base = space.windows(group)
    settle = base[1] if controller == "baseline" else edc[1]
    t = frame["t_s"].to_numpy()
    return float(t[settle]) if settle < len(t) else None


def _run_rerun(space, out: Output, sid: int) -> None:
    import matplotlib.pyplot as plt
    import pandas as pd

    from .. import montecarlo as mc
    from .. import plots

    rows = []

    keys = space.row_keys
    fig, axes = plt.subplots(len(keys), 1, figsize=(7.0, 2.8 * len(keys)), squeeze=False)
    for j, (name, g) in enumerate(keys):
        params = mc.sample_parameters(space, [sid], g)
        res = mc.rerun(space, sid, name, group=g, trace=True)
        frame = _trace_frame(res, name, sid)
        tag = name if len(space.groups) == 1 else f"{name}_g{g}"
        atomic_write_text(out.root / "traces" / f"rerun_{sid}_{tag}.csv", frame.to_csv(index=False))
        s = res.summary
        row = {"id": sid, "controller": name, "group": g}
        row.update({k: float(np.asarray(params[k])[0]) for k in space.parameter_columns if k != "injected"})
        row.update(deviation_rad=float(s.deviation_rad), mean_position_error_rad=float(
            s.mean_position_error_rad), update_rate_Hz=float(s.update_rate_Hz), status=int(s.status))
        rows.append(row)
        t, e = _trace_xy(frame)
        plots.position_error_plot(t, e, window_start_s=_window_start_s(space, name, frame, g),
                                  spec_rad=space.config["spec_deviation_rad"],
                                  title=f"scenario {sid}, {_label(space, name, g)}", ax=axes[j, 0])
    table = pd.DataFrame(rows)
    from ..status import status_message

    table["status_message"] = [status_message(int(c)) for c in table["status"]]
    out.text(f"Re-run of scenario **{sid}** of the sweep (hash `{space.sweep_hash[:12]}`) with "
             "full traces; its randomness comes from `fold_in(key(seed), id)`, so it is the same "
             "scenario as in the sweep.\n")
    out.table("rerun", table, f"Scenario {sid}: sampled parameters and summary per controller.")
    fig.tight_layout()
    out.figure("rerun", fig, f"Position error e_θ of scenario {sid} per controller; dotted line: "
                             "start of the printing window; dash-dotted: the spec band.")
    for row in rows:
        tag = _tag(space, row["controller"], row["group"])
        out.value(f"deviation_rad_{tag}", row["deviation_rad"])
        out.value(f"status_{tag}", row["status"])
    out.value("rerun_id", sid)


def _label(space, name: str, group: int) -> str:
    """``Hc2``, or ``Hc2 (encoder.ppr=4)`` when the space has structural groups."""
    axes = space.axes_of(name)
    if not axes:
        return name
    vals = space.groups[group].values
    return f"{name} (" + ", ".join(f"{a}={vals[a]}" for a in axes) + ")"


def _group_label(space, name: str, group: int) -> str:
    """``encoder.ppr=4`` (the structural axes ``name`` reads, at ``group``'s values), or
    "—" when the space has no groups or the controller reads none of its axes."""
    axes = space.axes_of(name)
    if not axes:
        return NO_GROUP
    vals = space.groups[group].values
    return ", ".join(f"{a}={vals[a]}" for a in axes)


def _tag(space, name: str, group: int) -> str:
    """A summary key prefix: ``Hc2``, or ``Hc2[encoder.ppr=4]`` with structural groups."""
    label = _group_label(space, name, group)
    return name if label == NO_GROUP else f"{name}[{label}]"


def _headline(space, table):
    """Per controller × group: n, pass rate, median / 95th pct / max deviation (failures
    as +inf, as in tables/by_leaf) and the simulation failures (status ≠ ok)."""
    import pandas as pd

    from ..montecarlo.by_leaf import _stats

    spec = float(space.config["spec_deviation_rad"])
    rows = []
    for name, g in space.row_keys:
        part = table[(table["controller"] == name) & (table["group"] == g)]
        if not len(part):
            continue
        st = _stats(part["deviation_rad"].to_numpy(dtype=float), part["status"].to_numpy() == 0, spec)
        rows.append({"controller": name, "group": _group_label(space, name, g), "n": st["n"],
                     "pass_rate": st["pass_rate"], "deviation_p50_rad": st["deviation_p50_rad"],
                     "deviation_p95_rad": st["deviation_p95_rad"],
                     "deviation_max_rad": st["deviation_max_rad"], "n_failed": st["n_failed"]})
    return pd.DataFrame(rows)


def _series(space, table):
    """(label, rows of table) per (controller, group) of the sweep."""
    for name, g in space.row_keys:
        sel = table["controller"] == name
        if "group" in table.columns:
            sel = sel & (table["group"] == g)
        yield _label(space, name, g), sel


def _figures(space, out: Output, table, agg) -> None:
    import matplotlib.pyplot as plt

    spec = space.config["spec_deviation_rad"]
    valid = table[table["status"] == 0]
    # Histogram of the deviation over valid scenarios.
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    finite = valid["deviation_rad"].to_numpy()
    hi = float(np.quantile(finite, 0.995)) if finite.size else 1.0
    bins = np.linspace(0.0, max(hi, 1.2 * spec), 60)
    for j, (name, sel) in enumerate(_series(space, valid)):
        d = valid.loc[sel, "deviation_rad"].to_numpy()
        ax.hist(np.clip(d, 0, bins[-1]), bins=bins, histtype="step", lw=1.3, color=f"C{j}",
                label=f"{name} ({d.size} valid)")
    ax.axvline(spec, color="C3", ls="-.", lw=1.0, label=f"spec {spec:g} rad")
    ax.set_xlabel("deviation max |e_θ − mean e_θ| [rad] (last bin: ≥)")
    ax.set_ylabel("scenarios")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    out.figure("deviation_histogram", fig, "Histogram of the deviation over the valid scenarios "
                                           "per controller; dash-dotted: the spec.")
    binned = agg[agg["speed_bin"] != "all"]
    # Worst case vs speed (scatter of all valid scenarios + max per bin).
    fig, ax = plt.subplots(figsize=(7.0, 3.4))
    for j, ((name, sel), (c, g)) in enumerate(zip(_series(space, valid), space.row_keys, strict=True)):
        v = valid[sel]
        ax.plot(v[SPEED], v["deviation_rad"], ".", ms=2, alpha=0.25, color=f"C{j}")
        b = binned[(binned["controller"] == c) & (binned["group"] == g)
                   & np.isfinite(binned["deviation_max_rad"])]
        mid = 0.5 * (b["speed_lo_rad_s"] + b["speed_hi_rad_s"])
        ax.plot(mid, b["deviation_max_rad"], "o-", color=f"C{j}", label=f"{name}: max per bin")
        ax.plot(mid, b["deviation_p99_rad"], "s--", ms=3, lw=0.8, color=f"C{j}", label=f"{name}: p99")
    ax.axhline(spec, color="C3", ls="-.", lw=1.0, label="spec")
    if len(valid) and (valid["deviation_rad"] > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel("speed ω_r [rad/s]")
    ax.set_ylabel("deviation [rad]")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    out.figure("worst_case_vs_speed", fig, "Deviation against speed: every valid scenario (dots), "
                                           "the worst case and the 99th percentile per speed bin.")
    # Pass rate vs speed.
    fig, ax = plt.subplots(figsize=(7.0, 3.0))
    for j, (c, g) in enumerate(space.row_keys):
        b = binned[(binned["controller"] == c) & (binned["group"] == g)]
        mid = 0.5 * (b["speed_lo_rad_s"] + b["speed_hi_rad_s"])
        ax.plot(mid, 100 * b["pass_rate"], "o-", color=f"C{j}", label=_label(space, c, g))
    ax.set_ylim(-3, 103)
    ax.set_xlabel("speed ω_r [rad/s]")
    ax.set_ylabel(f"pass rate [%] (≤ {spec:g} rad, failures fail)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    out.figure("pass_rate_vs_speed", fig, "Fraction of all scenarios per speed bin that are valid "
                                          "and within the spec.")


def run(cfg: dict, out: Output, *, fast: bool = False) -> None:
    import jax
    import pandas as pd

    from .. import montecarlo as mc

    space = mc.MonteCarloSpace(cfg["space"], fast=fast)
    (out.root / "traces").mkdir(exist_ok=True)
    c = space.config
    sid = c["rerun_id"]
    if sid is not None:
        _run_rerun(space, out, sid)
        return
    resume = resume_requested(cfg)
    res = mc.run_sweep(space, out.root, resume=resume)
    if res.table is None:  # another process of a multi-process run aggregates
        out.text(f"Process {jax.process_index()}: chunks {res.chunks_computed} computed.\n")
        return
    table = res.table
    agg = mc.aggregate(table, spec_deviation_rad=c["spec_deviation_rad"],
                       speed_bin_edges_rad_s=space.speed_bin_edges(), controllers=space.controllers,
                       speed_column=SPEED)
    _parquet(out.root / "tables" / "scenarios.parquet", table)
    atomic_write_text(out.root / "tables" / "scenarios.csv", table.to_csv(index=False))

    nb, settle_b = space.baseline_window
    # The event-driven window is a fixed angle: its pulse count differs per PPR group.
    edc = next((name for name in space.controllers if name != "baseline"), None)
    wins = ({g: space.windows(g)[0] for g in space.groups_of(edc)} if edc is not None
            else {0: space.edc_window})
    if len(set(wins.values())) == 1:
        n, settle = next(iter(wins.values()))
        edc_window = f"{n} pulses, the first {settle} settling"
    else:
        edc_window = "; ".join(f"{_group_label(space, edc, g)}: {w[0]} pulses, the first {w[1]} "
                               "settling" for g, w in wins.items())
    out.text(
        f"{space.n_scenarios} scenarios × {len(space.controllers)} controllers "
        f"({', '.join(space.controllers)})"
        + (f" × {len(space.groups)} structural groups ({', '.join(space.axes)})" if space.axes else "")
        + f", seed {c['seed']}, sweep hash `{space.sweep_hash[:12]}`; "
        f"{space.n_chunks} chunks of {space.chunk_size} "
        f"({len(res.chunks_computed)} computed now, {len(res.chunks_reused)} resumed), "
        f"{jax.local_device_count()} local device(s), {c['simulation']['dtype']}. "
        f"Event-driven window: {edc_window} (a fixed angle: "
        f"{c['simulation']['settle_s']:g} s + {c['simulation']['print_s']:g} s at "
        f"{c['simulation']['window_speed_rad_s']:g} rad/s); baseline window: {nb} samples, "
        f"the first {settle_b} settling. Plant = nominal motor perturbed; K_ff and the "
        "observer model use the nominal motor. Drawn leaves: "
        + ", ".join(f"`{v.path}`" for v in space.variables if not v.structural) + ".\n"
    )
    if res.chunks_rejected:
        out.text("Resume: chunk files that failed their verification and were recomputed: "
                 + "; ".join(f"chunk {k} {v}" for k, v in sorted(res.chunks_rejected.items())) + ".\n")
    out.table("headline", _headline(space, table),
              f"Headline per controller × group (— : no structural group): n scenarios, pass rate "
              f"(valid and ≤ {c['spec_deviation_rad']:g} rad), median / 95th percentile / max deviation "
              "[rad] (sample values; simulation failures count as +inf), n_failed = simulation "
              "failures (status ≠ ok; stalled, over-speed, non-finite).", inline=True)
    for which, e in space.slot_error_generators.items():
        ph = e["eccentricity_phase_rad"]
        ppr = ", ".join(str(p) for p in dict.fromkeys(spec[which]["ppr"] for spec in space.specs))
        enc = "event-driven" if which == "encoder" else "baseline's"
        out.text(
            f"Slot errors of the {enc} encoder ({ppr} PPR) drawn per scenario (static): rms "
            f"{e['rms_rad']:g} rad (normal, truncated at ±3σ) plus eccentricity "
            f"{e['eccentricity_rad']:g} rad at phase {ph if ph == 'random' else f'{ph:g} rad'}; "
            "realised per scenario: columns "
            + ("slot_error_rms_rad" if which == "encoder" else "baseline_slot_error_rms_rad") + ".\n"
        )
    write_aggregates(out, agg, c["spec_deviation_rad"])
    from ..montecarlo.by_leaf import by_leaf_for_space, delay_frame_for_space
    by_leaf = by_leaf_for_space(space, table)
    _parquet(out.root / "tables" / "by_leaf.parquet", by_leaf)
    out.table("by_leaf", by_leaf, f"Pass rate (≤ {c['spec_deviation_rad']:g} rad; failures fail) and deviation "
              "quantiles (failures as +inf) per controller, group and bin of each drawn leaf. "
              "n_failed = simulation failures (status ≠ ok); all scenarios that do not pass "
              "(out of spec or failed) = n − n_passed. The group_label \"all\" rows pool the "
              "groups: each scenario is counted once per group it runs in (n = n_scenarios × "
              "the controller's groups). A per-group block has no rows for the structural leaf "
              "that defines the group.", inline=False)
    worst_rows, traces = [], []
    for name, g in space.row_keys:
        ids = mc.worst_ids(table, name, c["worst_k"], group=g)
        if not ids:
            continue
        rr = mc.rerun(space, ids, name, group=g, trace=True)
        for j, i in enumerate(ids):
            one = jax.tree.map(lambda x, j=j: x[j], rr)
            frame = _trace_frame(one, name, i)
            frame.insert(2, "group", g)
            traces.append(frame)
        sel = table[(table["controller"] == name) & (table["group"] == g) & table["id"].isin(ids)]
        worst_rows.append(sel.sort_values("deviation_rad", ascending=False))
    if worst_rows:
        worst = pd.concat(worst_rows, ignore_index=True)
        cols = ["controller", "group", *space.axes, "id", SPEED, "deviation_rad",
                "mean_position_error_rad"]
        cols += [k for k in space.parameter_columns if k not in cols and k != "injected"]
        cols.append("cpu_load_pct")
        out.table("worst", worst[cols], f"The {c['worst_k']} valid scenarios with the largest "
                                        "deviation per controller and group (full traces in traces/; "
                                        "re-run one with montecarlo.rerun_id = ID).")
        tr = pd.concat(traces, ignore_index=True)
        for name in space.controllers:
            part = tr[tr["controller"] == name]
            if len(part):
                _parquet(out.root / "traces" / f"worst_{name}.parquet", part)
    failed = table[table["status"] != 0]
    if len(failed):
        out.table("failures", failed[["controller", "group", "id", SPEED, "status_name", "failed_at_update",
                                      "disturbance.load_Nm", "injected"]].head(20),
                  f"Failed scenarios (the first 20 of {len(failed)}; all of them are in "
                  "tables/scenarios.*, with status_message saying why).")
    _figures(space, out, table, agg)
    import matplotlib.pyplot as plt

    from .. import plots

    if (frame := delay_frame_for_space(space, table)) is not None:
        fig = plots.deviation_vs_delay_plot(frame, spec_rad=c["spec_deviation_rad"],
                                            support=frame.attrs.get("support"))[0]
        out.figure("deviation_vs_delay", fig,
                   "Deviation against the computational delay, coloured by PPR; baseline in grey; "
                   "dash-dotted: spec. Median (solid) and 90th percentile (dashed) per delay bin, "
                   "the bins equal-width over the delay's distribution support, drawn for bins "
                   "with ≥ 5 scenarios.")

    if traces:
        keys = space.row_keys
        fig, axes = plt.subplots(len(keys), 1, squeeze=False, figsize=(7.0, 2.8 * len(keys)))
        for j, (name, g) in enumerate(keys):
            part = tr[(tr["controller"] == name) & (tr["group"] == g)]
            if not len(part):
                continue
            first = part[part["id"] == part["id"].iloc[0]]
            t, e = _trace_xy(first)
            plots.position_error_plot(t, e, window_start_s=_window_start_s(space, name, first, g),
                                      spec_rad=c["spec_deviation_rad"], ax=axes[j, 0],
                                      title=f"worst {_label(space, name, g)}: scenario "
                                            f"{int(first['id'].iloc[0])}")
        fig.tight_layout()
        out.figure("worst_traces", fig, "Position error of the worst valid scenario per controller "
                                        "(re-run by id with its full trace).")
    aggregate_values(out, agg, {(n, g): _group_label(space, n, g) for n, g in space.row_keys})
    out.value("n_scenarios", space.n_scenarios)
    out.value("sweep_hash", space.sweep_hash)
    out.value("chunks_computed", len(res.chunks_computed))
    out.value("chunks_reused", len(res.chunks_reused))
    out.value("chunks_rejected", {str(k): v for k, v in res.chunks_rejected.items()})
    out.value("scenarios_per_s", res.scenarios_per_s)
    out.value("sweep_wall_s", res.wall_s)
