"""Pass rate and deviation against each drawn leaf of a sweep's space (issue 19's acceptance).

:func:`aggregate_by_leaf` takes the per-scenario table of a finished sweep (one row per
id × controller × group, one column per drawn leaf named by its dotted path) and, for every
drawn leaf, splits each controller's scenarios by the leaf's value:

- a *continuous* leaf (uniform, loguniform, normal, a ``pct``/``abs`` tolerance, a
  generator's derived column) into ``n_bins`` (default 5) equal-width bins over its support
  (the distribution's, where the space gives one; else the column's observed range); a
  ``loguniform`` leaf into bins of equal width in log (equal probability mass, as for a
  uniform leaf);
- a *discrete* leaf (``choice``, ``grid``, and every structural list leaf such as
  ``encoder.ppr``) into one bin per value;
- a slot-error generator (``encoder.slot_errors``, ``baseline.slot_errors``) by its
  realised columns: the rms over the slots (``slot_error_rms_rad``, binned over the
  observed range) and, when drawn, the eccentricity phase (over [0, 2π)),

and reports per (controller, group, leaf, bin) the number of scenarios ``n``, ``n_failed``
(simulation failures: status not ok), ``n_passed``, the ``pass_rate`` against ``spec_deviation_rad`` and the
median, 95th percentile and maximum of the deviation.

**Failures.** A failed scenario (stalled, over-speed, non-finite) fails the spec and, for the
deviation quantiles, counts as an unbounded deviation (+inf): it is worse than any finite
deviation, so a bin where failures reach the quantile shows ``inf`` there rather than
hiding them. No statistic is ever NaN: empty bins are dropped, and a failed scenario's
deviation (NaN or a number from before the failure) is never averaged in.

**Groups.** Structural leaves make compiled groups (e.g. ``encoder.ppr = [1, 2, 4]``):
every controller gets rows pooled over its groups (``group = -1``, ``group_label =
"all"``) and, when it has more than one group, rows per group (``group_label`` such as
``"encoder.ppr=4"``), so the pass rate against the delay can be read per PPR. The pooled
rows count each scenario once per group it runs in (an id of a three-PPR sweep is three
rows of "all"), so their ``n`` is n_scenarios × the controller's groups. A per-group block
has no rows for the leaf that defines the group (its one value is the group itself).

**Counts.** ``n_failed`` counts simulation failures (status ≠ ok: stalled, over-speed,
non-finite); scenarios that ran but are out of spec are ``n − n_passed − n_failed``, all
that do not pass ``n − n_passed``.

**Which leaves a controller reads.** A row is only made for leaves that act on the
controller: the time-driven baseline reads ``baseline.*`` and not ``controller.*`` /
``encoder.*`` (it has its own encoder leaves under ``baseline.``), the event-driven
controllers read ``controller.*`` and ``encoder.*`` and not ``baseline.*``; the plant,
reference and disturbance leaves act on all of them (:func:`reads_leaf`).

Pure pandas/numpy on a table, no JAX: a sweep can be re-aggregated without running anything.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..config import reference_speed_rad_s
from ..status import Status

__all__ = [
    "CONTINUOUS_DISTRIBUTIONS",
    "DISCRETE_DISTRIBUTIONS",
    "Leaf",
    "N_BINS",
    "SLOT_ERROR_COLUMNS",
    "aggregate_by_leaf",
    "by_leaf_for_space",
    "delay_frame",
    "delay_frame_for_space",
    "delay_support",
    "leaves_from_space",
    "reads_leaf",
]

#: default number of equal-width bins of a continuous leaf
N_BINS = 5
#: distributions whose draws take a continuum of values (binned)
CONTINUOUS_DISTRIBUTIONS = frozenset({"uniform", "loguniform", "normal"})
#: distributions whose draws take a few values (one bin per value); "axis": a structural list
DISCRETE_DISTRIBUTIONS = frozenset({"choice", "grid", "axis"})

#: the baseline's name in ``montecarlo.controllers`` (the one time-driven controller)
BASELINE = "baseline"

@dataclass(frozen=True)
class Leaf:
    """One drawn leaf as the aggregation sees it.

    ``column``: its column in the per-scenario table; ``path``: its dotted path (the column
    name, unless a generator names a derived column); ``kind``: ``"continuous"`` or
    ``"discrete"``; ``support``: (lo, hi) of the distribution for a continuous leaf, or None
    (the observed range is used); ``log``: bins of equal width in log (loguniform).
    """

    column: str
    path: str
    kind: str
    support: tuple[float, float] | None = None
    log: bool = False

    def __post_init__(self):
        if self.kind not in ("continuous", "discrete"):
            raise ValueError(f"{self.path}: kind must be 'continuous' or 'discrete', got {self.kind!r}")


def _get(obj, name, default=None):
    return obj.get(name, default) if isinstance(obj, dict) else getattr(obj, name, default)


#: the slot-error generator of an encoder (its path's table) → the realised per-scenario
#: columns the sweep writes for it: the rms over the slots, and the eccentricity's phase
#: when it is drawn (``eccentricity_phase_rad = "random"``, uniform on [0, 2π))
SLOT_ERROR_COLUMNS = {"encoder": ("slot_error_rms_rad", "eccentricity_phase_rad"),
                      "baseline": ("baseline_slot_error_rms_rad", "baseline_eccentricity_phase_rad")}


def _slot_error_leaves(path: str, rv: dict) -> list[Leaf]:
    """A slot-error generator draws a vector per scenario: it is aggregated against its
    realised rms (observed range) and, when random, its eccentricity phase."""
    cols = SLOT_ERROR_COLUMNS.get(path.split(".", 1)[0])
    if cols is None:
        return []
    out = [Leaf(column=cols[0], path=f"{path}.rms_rad", kind="continuous")]
    if rv.get("eccentricity_phase_rad") == "random" and float(rv.get("eccentricity_rad", 0.0)) > 0:
        out.append(Leaf(column=cols[1], path=f"{path}.eccentricity_phase_rad", kind="continuous",
                        support=(0.0, 2.0 * math.pi)))
    return out


def _leaves_from_variable(var) -> list[Leaf]:
    """The :class:`Leaf` objects of a space's ``Variable`` (path, rv, support, structural,
    column): one, none for a leaf that is not drawn (``fixed``), the realised columns of a
    slot-error generator."""
    path = str(_get(var, "path"))
    rv = _get(var, "rv", None) or {}
    if isinstance(rv, dict) and rv.get("distribution") == "slot_errors":
        return _slot_error_leaves(path, rv)
    leaf = _leaf_from_variable(var)
    return [] if leaf is None else [leaf]


def _leaf_from_variable(var) -> Leaf | None:
    path = str(_get(var, "path"))
    column = str(_get(var, "column", None) or path)
    rv = _get(var, "rv", None) or {}
    dist = rv.get("distribution") if isinstance(rv, dict) else None
    structural = bool(_get(var, "structural", False))
    if dist == "fixed" and not structural:
        return None
    if structural or dist in DISCRETE_DISTRIBUTIONS:
        return Leaf(column=column, path=path, kind="discrete")
    support = _get(var, "support", None)
    if support is not None:
        lo, hi = (float(support[0]), float(support[1]))
        support = (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and hi > lo else None
    return Leaf(column=column, path=path, kind="continuous", support=support,
                log=dist == "loguniform" and support is not None and support[0] > 0)


def leaves_from_space(space) -> list[Leaf]:
    """The drawn leaves of a :class:`~edcjax.montecarlo.MonteCarloSpace` (``space.variables``),
    in the space's order; ``fixed`` leaves are left out."""
    out = []
    for var in space.variables:
        out += _leaves_from_variable(var)
    return out


def _as_leaves(leaves) -> list[Leaf]:
    out = []
    for item in leaves:
        if isinstance(item, Leaf):
            out.append(item)
        elif isinstance(item, str):  # a bare column name: binned over its observed range
            out.append(Leaf(column=item, path=item, kind="continuous"))
        else:
            out += _leaves_from_variable(item)
    return out


def reads_leaf(controller: str, path: str) -> bool:
    """Whether the leaf at ``path`` acts on ``controller`` (see the module docstring)."""
    head = path.split(".", 1)[0]
    if controller == BASELINE:
        return head not in ("controller", "encoder")
    return head != "baseline"


def _bins(leaf: Leaf, values: np.ndarray, n_bins: int):
    """[(label, lo, hi, mask)] of the bins of ``leaf`` over ``values`` (NaN: not in any bin)."""
    finite = np.isfinite(values) if values.dtype.kind == "f" else np.ones(values.shape, bool)
    if leaf.kind == "discrete":
        out = []
        for v in sorted(set(values[finite].tolist()), key=lambda x: (str(type(x)), x)):
            num = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            label = f"{v:g}" if num else str(v)
            out.append((label, float(v) if num else math.nan, float(v) if num else math.nan,
                        finite & (values == v)))
        return out
    x = values.astype(float)
    if leaf.support is not None:
        lo, hi = leaf.support
    elif finite.any():
        lo, hi = float(np.min(x[finite])), float(np.max(x[finite]))
    else:
        return []
    if not hi > lo:  # one value only: one bin
        return [(f"{lo:.4g}", lo, hi, finite)]
    if leaf.log:
        edges = np.geomspace(lo, hi, n_bins + 1)
        pos = (np.log(np.where(finite & (x > 0), x, lo)) - math.log(lo)) / (math.log(hi) - math.log(lo))
    else:
        edges = np.linspace(lo, hi, n_bins + 1)
        pos = (np.where(finite, x, lo) - lo) / (hi - lo)
    # Bin k holds [edge_k, edge_k+1); the last bin is closed. Draws on the support's edge
    # (or a hair outside it from rounding) go into the end bins.
    idx = np.clip(np.floor(pos * n_bins).astype(int), 0, n_bins - 1)
    return [(f"{edges[k]:.4g}–{edges[k + 1]:.4g}", float(edges[k]), float(edges[k + 1]),
             finite & (idx == k)) for k in range(n_bins)]


def _stats(dev: np.ndarray, ok: np.ndarray, spec: float) -> dict:
    n = int(dev.size)
    passed = ok & (dev <= spec)
    # Failures as +inf: they fail, and they rank above every finite deviation. The
    # quantiles are sample values (inverted CDF): interpolating towards an inf would give
    # NaN (0·inf), and a sample value is a deviation some scenario really had.
    d = np.where(ok, dev, np.inf)
    d = np.where(np.isnan(d), np.inf, d)
    return {"n": n, "n_failed": int(n - ok.sum()), "n_passed": int(passed.sum()),
            "pass_rate": float(passed.sum() / n),
            "deviation_p50_rad": float(np.quantile(d, 0.5, method="inverted_cdf")),
            "deviation_p95_rad": float(np.quantile(d, 0.95, method="inverted_cdf")),
            "deviation_max_rad": float(np.max(d))}


def _group_labels(table, group_columns: Sequence[str]) -> dict:
    """group index → "path=value, …" from the structural columns of its rows."""
    out = {}
    for g, rows in table.groupby("group", sort=True):
        parts = []
        for col in group_columns:
            vals = rows[col].dropna().unique() if col in rows else []
            if len(vals) == 1:
                v = vals[0]
                parts.append(f"{col}={v:g}" if isinstance(v, (int, float, np.number)) else f"{col}={v}")
        out[int(g)] = ", ".join(parts) if parts else f"group {int(g)}"
    return out


def aggregate_by_leaf(table, leaves: Iterable, *, spec_deviation_rad: float,
                      n_bins: int = N_BINS, controllers: Sequence[str] | None = None,
                      reads: Callable[[str, str], bool] = reads_leaf):
    """Pass rate and deviation quantiles per (controller, group, leaf, bin).

    ``table``: the per-scenario table (columns ``controller``, ``status``, ``deviation_rad``,
    optional ``group``, and the leaves' columns). ``leaves``: :class:`Leaf` objects, a
    space's ``Variable`` objects, or bare column names (continuous over the observed
    range). A leaf whose column is missing, or that ``reads(controller, path)`` says does
    not act on the controller, or whose column is all-NaN for it, gets no rows.

    Columns: controller, group (-1 = all groups pooled), group_label, leaf (dotted path),
    column, kind, bin (label), bin_index, bin_lo, bin_hi (equal for a discrete value; NaN
    only for a non-numeric discrete value such as a loop kind), n, n_failed, n_passed,
    pass_rate, deviation_p50_rad, deviation_p95_rad, deviation_max_rad (failures as +inf;
    see the module docstring). Empty bins are dropped.
    """
    import pandas as pd

    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    leaves = _as_leaves(leaves)
    controllers = (list(dict.fromkeys(table["controller"])) if controllers is None
                   else list(controllers))
    has_group = "group" in table.columns
    structural = [lf.column for lf in leaves if lf.kind == "discrete" and lf.column in table.columns]
    labels = _group_labels(table, structural) if has_group else {}
    rows = []
    for name in controllers:
        sub = table[table["controller"] == name]
        if not len(sub):
            continue
        parts = [(-1, "all", sub)]
        if has_group and sub["group"].nunique() > 1:
            parts += [(int(g), labels[int(g)], rows_g) for g, rows_g in sub.groupby("group", sort=True)]
        for g, glabel, part in parts:
            dev = part["deviation_rad"].to_numpy(dtype=float)
            ok = part["status"].to_numpy() == int(Status.OK)
            for leaf in leaves:
                if leaf.column not in part.columns or not reads(name, leaf.path):
                    continue
                if g != -1 and leaf.column in structural and part[leaf.column].nunique() <= 1:
                    continue  # the group's own structural value: one bin, the group itself
                values = part[leaf.column].to_numpy()
                if values.dtype == object:
                    values = np.asarray([v if v is not None else math.nan for v in values], dtype=object)
                for k, (label, lo, hi, mask) in enumerate(_bins(leaf, values, n_bins)):
                    if not mask.any():
                        continue
                    rows.append({"controller": name, "group": g, "group_label": glabel,
                                 "leaf": leaf.path, "column": leaf.column, "kind": leaf.kind,
                                 "bin": label, "bin_index": k, "bin_lo": lo, "bin_hi": hi,
                                 **_stats(dev[mask], ok[mask], spec_deviation_rad)})
    cols = ["controller", "group", "group_label", "leaf", "column", "kind", "bin", "bin_index",
            "bin_lo", "bin_hi", "n", "n_failed", "n_passed", "pass_rate", "deviation_p50_rad",
            "deviation_p95_rad", "deviation_max_rad"]
    return pd.DataFrame(rows, columns=cols)


def by_leaf_for_space(space, table, *, n_bins: int = N_BINS):
    """:func:`aggregate_by_leaf` with the space's leaves, spec and controller order: what the
    montecarlo job writes as ``tables/by_leaf.*``."""
    return aggregate_by_leaf(table, leaves_from_space(space),
                             spec_deviation_rad=float(space.config["spec_deviation_rad"]),
                             n_bins=n_bins, controllers=list(space.controllers))


def delay_frame(table, *, sample_period_s: float, controller: str = "Hc2",
                baseline: str = BASELINE, speed_column: str = "reference.speed_rad_s",
                ppr_column: str = "encoder.ppr", nominal_ppr: int = 1,
                nominal_speed_rad_s: float | None = None,
                edc_delay_column: str = "controller.delay_fraction",
                baseline_delay_column: str = "baseline.delay_fraction"):
    """The computational delay of every row of ``controller`` and ``baseline``, as a
    fraction of its update period and in ms, for :func:`edcjax.plots.deviation_vs_delay_plot`.

    Event-driven: the update period is the pulse period 2π/(PPR·ω_r) (the delay's reference
    in ``controller.delay_fraction``), so delay_ms = f·2π/(PPR·ω_r)·1e3, with the row's own
    speed and PPR (``nominal_speed_rad_s`` / ``nominal_ppr`` where the speed or the PPR
    is not drawn and so has no column). Baseline: the sample
    period T_s (``sample_period_s``), delay_ms = f·T_s·1e3. Columns: controller, group, id,
    ppr (the event-driven encoder's; the baseline's rows carry 0: it has its own encoder),
    delay_fraction, delay_ms, deviation_rad, status, ok.
    """
    import pandas as pd

    frames = []
    for name, col in ((controller, edc_delay_column), (baseline, baseline_delay_column)):
        part = table[table["controller"] == name]
        if not len(part) or col not in part.columns:
            continue
        f = part[col].to_numpy(dtype=float)
        if name == baseline:
            period_s = np.full(f.shape, float(sample_period_s))
            ppr = np.zeros(f.shape, dtype=int)
        else:
            ppr = (part[ppr_column].to_numpy().astype(int) if ppr_column in part.columns
                   else np.full(f.shape, int(nominal_ppr)))
            if speed_column in part.columns:
                speed = part[speed_column].to_numpy(dtype=float)
            elif nominal_speed_rad_s is not None:
                speed = np.full(f.shape, float(nominal_speed_rad_s))
            else:
                raise ValueError(f"no column {speed_column!r}: give nominal_speed_rad_s")
            period_s = 2.0 * np.pi / (ppr * speed)
        status = part["status"].to_numpy()
        frames.append(pd.DataFrame({
            "controller": name,
            "group": part["group"].to_numpy() if "group" in part.columns else 0,
            "id": part["id"].to_numpy(), "ppr": ppr, "delay_fraction": f,
            "delay_ms": f * period_s * 1e3, "deviation_rad": part["deviation_rad"].to_numpy(dtype=float),
            "status": status, "ok": status == int(Status.OK)}))
    if not frames:
        raise ValueError(f"no rows of {controller!r} or {baseline!r} with their delay columns "
                         f"({edc_delay_column}, {baseline_delay_column})")
    return pd.concat(frames, ignore_index=True)


def delay_frame_for_space(space, table):
    """:func:`delay_frame` for a sweep: the first event-driven controller of the space, the
    baseline, the nominal speed, PPR and T_s where they are not drawn. None when the space
    draws no delay (neither ``controller.delay_fraction`` nor ``baseline.delay_fraction``
    is a column), so the job draws the figure only for spaces that vary the delay."""
    cols = ("controller.delay_fraction", "baseline.delay_fraction")
    if not any(c in table.columns for c in cols):
        return None
    spec = space.nominal_spec
    edc = [c for c in space.controllers if c != BASELINE]
    ts = float(spec["baseline"]["sample_period_s"])
    frame = delay_frame(table, sample_period_s=ts,
                        controller=edc[0] if edc else "", nominal_ppr=int(spec["encoder"]["ppr"]),
                        nominal_speed_rad_s=reference_speed_rad_s(spec["reference"], "final"))
    frame.attrs["support"] = delay_support(space, frame, controller=edc[0] if edc else "")
    return frame


def _variable_support(space, path: str):
    var = space.variable(path) if hasattr(space, "variable") else None
    sup = _get(var, "support", None) if var is not None else None
    if sup is None:
        return None
    lo, hi = float(sup[0]), float(sup[1])
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and hi > lo else None


def delay_support(space, frame, *, controller: str, baseline: str = BASELINE) -> dict:
    """The supports of the delay for :func:`edcjax.plots.deviation_vs_delay_plot`, from the
    space's distributions (not the drawn values): ``{"delay_fraction": {series: (lo, hi)},
    "delay_ms": {series: (lo, hi)}}`` with series ``baseline`` and ``<controller>_ppr<P>``.
    In ms: the fraction's support times the update period, T_s for the baseline and
    2π/(PPR·ω_r) over the speed's support (the nominal speed where it is not drawn) for
    the event-driven controller. A leaf without a finite support is left out (the plot
    bins that series over its data)."""
    frac, ms = {}, {}
    base = _variable_support(space, "baseline.delay_fraction")
    if base is not None:
        ts = float(space.nominal_spec["baseline"]["sample_period_s"])
        frac[baseline], ms[baseline] = base, (base[0] * ts * 1e3, base[1] * ts * 1e3)
    edc = _variable_support(space, "controller.delay_fraction")
    if edc is not None:
        speed = _variable_support(space, "reference.speed_rad_s")
        if speed is None:  # a profile's speed column is its final speed (SPEED)
            w = reference_speed_rad_s(space.nominal_spec["reference"], "final")
            speed = (w, w)
        part = frame[frame["controller"] == controller]
        for p in sorted({int(v) for v in part["ppr"].unique()}):
            frac[f"{controller}_ppr{p}"] = edc
            ms[f"{controller}_ppr{p}"] = (edc[0] * 2 * math.pi / (p * speed[1]) * 1e3,
                                          edc[1] * 2 * math.pi / (p * speed[0]) * 1e3)
    return {"delay_fraction": frac, "delay_ms": ms}
