"""The tables: a finished sweep's per-scenario table and its per (controller, group) × speed-bin summary.

:func:`collect` concatenates the chunk files into the per-scenario table (one row per
id × (controller, group), verified to hold each exactly once) and adds ``status_name``,
``status_message`` and ``passed``. :func:`aggregate` makes the per controller × speed-bin
table: quantiles of the deviation over the *valid* scenarios (status ok: every failure, a
stall, an over-speed or a non-finite state, is left out, the same way for every
controller), the pass rate against the spec, and counts of valid scenarios and of
failures by status. Empty groups are dropped; a group without any valid scenario reports
``n_valid = 0`` and null deviation quantiles and means
(:data:`~edcjax.montecarlo.config.QUANTILE_SENTINEL`, NaN in pandas: null in Parquet and
JSON, an empty field in CSV, ``null`` in Markdown). No other column is ever null, except
the per-scenario timing delays (``mean_delay_s``, ``max_delay_s``) and
``update_utilisation_pct`` of a loop without the timing model
(:data:`~edcjax.montecarlo.sweep.TIMING_DELAY_COLUMNS`), and the aggregate timing statistics
of such a loop (:data:`TIMING_AGGREGATE_COLUMNS`).
:func:`worst_ids` picks the scenarios whose traces the job re-runs.

Why a module of its own: aggregation is host-side pandas on a table, no JAX; a sweep can
be re-aggregated (another spec, other speed bins) without running anything.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..status import Status, status_message
from .chunks import _chunk_path, _verify_chunk
from .config import QUANTILE_SENTINEL, SPEC_DEVIATION_RAD
from .space import SPEED, MonteCarloSpace

__all__ = ["TIMING_AGGREGATE_COLUMNS", "aggregate", "collect", "worst_ids"]


def collect(space: MonteCarloSpace, directory: str | Path, *, in_memory: dict | None = None):
    """The per-scenario table from all chunk files (sorted by id, then controller order).

    Adds ``status_name``, ``status_message`` and ``passed`` (status ok and deviation within
    ``spec_deviation_rad``). Raises ``FileNotFoundError`` naming the first missing chunk,
    and ``ValueError`` (one line) for a chunk file that fails its verification
    (:func:`_verify_chunk`) or a final table that does not hold every (id, controller)
    exactly once. ``in_memory`` maps chunk numbers to the tables :func:`run_sweep` has just
    written or verified, so they are not read back from disk (the files are there all the
    same).
    """
    import pyarrow as pa

    directory = Path(directory)
    in_memory = in_memory or {}
    frames = []
    for ch in range(space.n_chunks):
        if ch in in_memory:
            frames.append(in_memory[ch].replace_schema_metadata(None))
            continue
        path = _chunk_path(directory, ch)
        if not path.exists():
            raise FileNotFoundError(f"missing chunk {ch} of {space.n_chunks}: {path}")
        table, why = _verify_chunk(space, path, ch)
        if why is not None:
            raise ValueError(f"chunk {ch} of {space.n_chunks} ({path}) {why}; resume the sweep "
                             "(montecarlo.resume = true) to recompute it")
        frames.append(table)
    df = pa.concat_tables(frames).to_pandas()
    _check_complete(space, df)
    codes = df["status"].to_numpy()
    uniq = [int(c) for c in np.unique(codes)]
    df["status_name"] = df["status"].map({c: Status(c).name.lower() for c in uniq})
    df["status_message"] = df["status"].map({c: status_message(c) for c in uniq})
    df["passed"] = (df["status"] == int(Status.OK)) & (df["deviation_rad"] <= space.config["spec_deviation_rad"])
    return df


def _check_complete(space: MonteCarloSpace, df) -> None:
    """The per-scenario table must hold every (id, controller, group) exactly once, id-major."""
    names = [c for c, _ in space.row_keys]
    groups = [g for _, g in space.row_keys]
    n, C = space.n_scenarios, len(space.row_keys)
    ids = df["id"].to_numpy()
    if (len(df) == n * C and np.array_equal(ids, np.repeat(np.arange(n), C))
            and df["controller"].tolist() == names * n and df["group"].tolist() == groups * n):
        return
    pairs = df[["id", "controller", "group"]]
    dup = int(pairs.duplicated().sum())
    keys = set(space.row_keys)
    have = {(i, c, g) for i, c, g in zip(ids.tolist(), df["controller"].tolist(), df["group"].tolist(),
                                         strict=True) if 0 <= i < n and (c, g) in keys}
    missing = n * C - len(have)
    raise ValueError(f"the per-scenario table is not every (id, controller, group) exactly once: "
                     f"{len(df)} rows for {n} ids × {C} (controller, group), {dup} duplicate, "
                     f"{missing} missing")


def aggregate(table, *, spec_deviation_rad: float = SPEC_DEVIATION_RAD, speed_bin_edges_rad_s=None,
              controllers=None, speed_column: str = SPEED):
    """Per (controller, group) × speed bin (plus an ``all`` row per (controller, group)) statistics.

    The speed is ``speed_column`` (default ``reference.speed_rad_s``); a table without a
    ``group`` column is one group (0). Columns: controller, group, speed_bin (label),
    speed_lo_rad_s, speed_hi_rad_s, n_scenarios,
    n_valid, n_failed, n_<status> for every failure status (stalled, nonfinite,
    overspeed), pass_rate (fraction of *all* scenarios of the group that are valid and
    within ``spec_deviation_rad``; failures fail), deviation_p50_rad, deviation_p95_rad,
    deviation_p99_rad, deviation_max_rad, mean_update_rate_Hz and mean_cpu_load_pct (over
    the valid scenarios, status ok, the same rule for every controller; null,
    :data:`QUANTILE_SENTINEL` = NaN, when the group has none).

    With update timing in the sweep (columns ``n_releases`` and ``update_utilisation_pct``),
    also ``overrun_rate_per_release``, ``skipped_fraction``, ``mean_delay_s`` (mean of the
    scenarios' mean delays), ``max_delay_s`` (the largest) and ``mean_update_utilisation_pct``
    (:func:`_timing_stats`): null where the (controller, group) has no update timing or no
    valid scenario.

    Empty groups are dropped, so only those statistics of an all-failed group (and the timing
    statistics of a loop without timing) are ever null. Speeds outside the edges are counted
    in the ``all`` rows only.
    """
    import pandas as pd

    sp = table[speed_column]
    edges = (np.asarray(speed_bin_edges_rad_s, float) if speed_bin_edges_rad_s is not None
             else np.array([sp.min(), np.nextafter(sp.max(), np.inf)]))
    controllers = list(dict.fromkeys(table["controller"])) if controllers is None else list(controllers)
    failures = [s for s in Status if s != Status.OK]
    speed = sp.to_numpy()
    group = table["group"].to_numpy() if "group" in table.columns else np.zeros(len(table), np.int64)
    bins = np.digitize(speed, edges[1:-1], right=False)
    inside = (speed >= edges[0]) & (speed <= edges[-1])
    rows = []
    # The timing statistics when the sweep has update timing (the per-scenario n_releases and
    # update_utilisation_pct columns, :func:`edcjax.montecarlo.sweep._rows`).
    timed = {"n_releases", "update_utilisation_pct", "overruns"} <= set(table.columns)

    def stats(group, label, lo, hi, name, g):
        dev = group["deviation_rad"].to_numpy()
        status = group["status"].to_numpy()
        valid = status == int(Status.OK)
        n, nv = len(group), int(valid.sum())
        row = {"controller": name, "group": int(g), "speed_bin": label, "speed_lo_rad_s": float(lo),
               "speed_hi_rad_s": float(hi), "n_scenarios": n, "n_valid": nv, "n_failed": n - nv}
        for s in failures:
            row[f"n_{s.name.lower()}"] = int(np.sum(status == int(s)))
        row["pass_rate"] = float(np.sum(valid & (dev <= spec_deviation_rad)) / n)
        dv = dev[valid]
        for q, key in ((0.5, "p50"), (0.95, "p95"), (0.99, "p99"), (1.0, "max")):
            row[f"deviation_{key}_rad"] = float(np.quantile(dv, q)) if nv else QUANTILE_SENTINEL
        row["mean_update_rate_Hz"] = (float(group["update_rate_Hz"].to_numpy()[valid].mean()) if nv
                                      else QUANTILE_SENTINEL)
        row["mean_cpu_load_pct"] = (float(group["cpu_load_pct"].to_numpy()[valid].mean()) if nv
                                    else QUANTILE_SENTINEL)
        if timed:
            row.update(_timing_stats(group, valid))
        return row

    for name in controllers:
        mine = (table["controller"] == name).to_numpy()
        for gi in dict.fromkeys(group[mine].tolist()):
            sel = mine & (group == gi)
            for b in range(len(edges) - 1):
                g = sel & inside & (bins == b)
                if g.any():
                    rows.append(stats(table[g], f"{edges[b]:.4g}–{edges[b + 1]:.4g}", edges[b],
                                      edges[b + 1], name, gi))
            rows.append(stats(table[sel], "all", speed[sel].min(), speed[sel].max(), name, gi))
    return pd.DataFrame(rows)


TIMING_AGGREGATE_COLUMNS = ("overrun_rate_per_release", "skipped_fraction", "mean_delay_s", "max_delay_s",
                            "mean_update_utilisation_pct")
"""The aggregate columns of update timing (docs/timing.md §1–§4). ``mean_update_utilisation_pct``
is the update's own CPU share from its execution time; ``mean_cpu_load_pct`` (always there) is
the CPU-load model's estimate, which does not read ``[controller.timing]``."""


def _timing_stats(group, valid) -> dict:
    """The timing statistics of one aggregate row, over its valid scenarios whose loop has
    update timing (``update_utilisation_pct`` finite; a controller without timing has NaN there):
    ``overrun_rate_per_release`` = Σ overruns / Σ n_releases, ``skipped_fraction`` = Σ
    skipped_updates / Σ n_releases (both over the whole run), ``mean_delay_s`` = the mean of
    the scenarios' mean delays, ``max_delay_s`` = the largest max delay (over the scenarios
    with a measured delay), ``mean_update_utilisation_pct`` = the mean of the update's own CPU
    share. Null (:data:`QUANTILE_SENTINEL`) where no scenario has them; never a NaN from the
    arithmetic (an unmeasured delay is left out, not averaged)."""
    util = group["update_utilisation_pct"].to_numpy(np.float64)
    timed = valid & np.isfinite(util)
    releases = group["n_releases"].to_numpy(np.float64)[timed]
    out = dict.fromkeys(TIMING_AGGREGATE_COLUMNS, QUANTILE_SENTINEL)
    if not timed.any() or releases.sum() <= 0:
        return out
    out["overrun_rate_per_release"] = float(group["overruns"].to_numpy(np.float64)[timed].sum() / releases.sum())
    if "skipped_updates" in group.columns:
        out["skipped_fraction"] = float(group["skipped_updates"].to_numpy(np.float64)[timed].sum() / releases.sum())
    for col, reduce in (("mean_delay_s", np.mean), ("max_delay_s", np.max)):
        if col in group.columns:
            d = group[col].to_numpy(np.float64)[timed]
            d = d[np.isfinite(d)]
            if d.size:
                out[col] = float(reduce(d))
    out["mean_update_utilisation_pct"] = float(util[timed].mean())
    return out


def worst_ids(table, controller: str, k: int, group: int | None = None) -> list[int]:
    """The ids of the k valid scenarios with the largest deviation for ``controller`` (in
    ``group``; None: any group)."""
    sel = (table["controller"] == controller) & (table["status"] == int(Status.OK))
    if group is not None and "group" in table.columns:
        sel = sel & (table["group"] == group)
    t = table[sel]
    return [int(i) for i in t.nlargest(k, "deviation_rad", keep="first")["id"]]
