"""Figures of the ``timing`` kind (:mod:`edcjax.jobs.timing`): deviation against the
execution-time spread and the competing load, the overrun rate, the missed/spurious pulse
traces (in the style of the paper's figs 6–7) and the mean-square stability boundary.

Every function takes the job's tables (pandas DataFrames) and returns a matplotlib Figure.
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

__all__ = ["deviation_vs_load_plot", "deviation_vs_spread_plot", "fault_traces_plot", "jitter_margin_plot",
           "overrun_plot"]

_POLICY_STYLE = {"skip": ("o", "-", "C0"), "abort": ("s", "--", "C1"), "queue": ("^", ":", "C2")}


def _spec_line(ax, spec_rad: float, values, *, note: bool = True) -> bool:
    """The spec as a dash-dot line if it is near the data, else as a note: a line far above
    would squash the curves into a flat band. Near: the gap from the data's top to the spec
    at most twice the data's own range (so the data keep at least a third of the axis), the
    range taken as at least 5 % of the top (nearly flat data)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v):
        top, rng = float(np.max(v)), float(np.ptp(v))
        if spec_rad - top <= 2.0 * max(rng, 0.05 * top):
            ax.axhline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad")
            return True
    if note:
        ax.text(0.98, 0.03, f"spec {spec_rad:g} rad: above the axis", transform=ax.transAxes, va="bottom",
                ha="right", fontsize=7, color="C3")
    return False


def _mark_infeasible(ax, x, y, bad) -> bool:
    """A red ring round the points the response-time analysis calls infeasible or where
    overruns occurred (the job's ``rta_feasible`` / ``overruns_occur``)."""
    bad = np.asarray(bad, dtype=bool)
    if bad.any():
        ax.plot(np.asarray(x)[bad], np.asarray(y)[bad], "o", mfc="none", mec="red", ms=11, mew=1.6, zorder=5)
    return bool(bad.any())


def _bad(g):
    if "rta_feasible" not in g:
        return np.zeros(len(g), dtype=bool)
    return (~g["rta_feasible"].astype(bool) | g["overruns_occur"].astype(bool)).to_numpy()


_INFEASIBLE = Line2D([], [], ls="", marker="o", mfc="none", mec="red", ms=9, mew=1.6,
                     label="infeasible (RTA) or overruns")


def _controllers(frame, labels):
    present = list(dict.fromkeys(frame["controller"])) if len(frame) else []
    return [c for c in labels if c in present]


def deviation_vs_spread_plot(frame, spec_rad: float, labels: dict):
    """Item 1: deviation (mean, band to the max, q99 dashed) against s / update period,
    one panel per controller, one colour per speed."""
    ctrls = _controllers(frame, labels) or list(labels)[:1]
    fig, axes = plt.subplots(1, len(ctrls), figsize=(5.2 * len(ctrls), 3.9), squeeze=False)
    for ax, c in zip(axes[0], ctrls, strict=True):
        sub = frame[frame["controller"] == c]
        for i, (w, g) in enumerate(sub.groupby("speed_rad_s")):
            x = g["spread_fraction"].to_numpy()
            ax.plot(x, g["deviation_mean_rad"], "o-", color=f"C{i}", ms=4, label=f"{w:g} rad/s: mean")
            ax.fill_between(x, g["deviation_mean_rad"], g["deviation_max_rad"], color=f"C{i}", alpha=0.15,
                            lw=0)
            ax.plot(x, g["deviation_q99_rad"], "--", color=f"C{i}", lw=0.9)
        _spec_line(ax, spec_rad, sub["deviation_max_rad"])
        ax.set_title(labels.get(c, c), fontsize=9)
        ax.set_xlabel("execution-time spread s / update period T [-]")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("deviation max|e_θ − mean| [rad]")
    for ax in axes[0]:
        h, _ = ax.get_legend_handles_labels()
        h += [Line2D([], [], color="0.3", ls="--", lw=0.9, label="99 % quantile (dashed)"),
              Patch(color="0.3", alpha=0.15, label="band: mean to max over the batch")]
        ax.legend(handles=h, fontsize=7, loc="upper left")
    fig.suptitle("Deviation against execution-time jitter (C = b + s·u, asap, no competing tasks)", fontsize=10)
    fig.tight_layout()
    return fig


def deviation_vs_load_plot(frame, spec_rad: float, labels: dict):
    """Item 2: deviation against competing load, one line per ISR priority; rows =
    controllers, columns = speeds."""
    ctrls = _controllers(frame, labels) or list(labels)[:1]
    speeds = sorted(set(frame["speed_rad_s"])) if len(frame) else [0.0]
    fig, axes = plt.subplots(len(ctrls), len(speeds), figsize=(3.3 * len(speeds) + 0.6, 3.0 * len(ctrls)),
                             squeeze=False, sharex=True)
    styles = (("o", "-"), ("s", "--"), ("^", ":"), ("D", "-."))
    any_bad, above = False, []
    for r, c in enumerate(ctrls):
        for k, w in enumerate(speeds):
            ax = axes[r][k]
            sub = frame[(frame["controller"] == c) & (frame["speed_rad_s"] == w)]
            for i, (p, g) in enumerate(sub.groupby("isr_priority")):
                y, top = g["deviation_mean_rad"].to_numpy(), g["deviation_max_rad"].to_numpy()
                mk, ls = styles[i % len(styles)]
                ax.errorbar(g["task_load"], y, yerr=[np.zeros_like(y), np.maximum(top - y, 0)], marker=mk, ls=ls,
                            color=f"C{i}", ms=4, capsize=2, lw=1.0, label=f"ISR priority {p}")
                any_bad |= _mark_infeasible(ax, g["task_load"], y, _bad(g))
            if not _spec_line(ax, spec_rad, sub["deviation_max_rad"], note=False):
                above.append(f"{labels.get(c, c).split(' (')[0]} {w:g} rad/s")
            ax.set_title(f"{labels.get(c, c)}, {w:g} rad/s", fontsize=8)
            ax.grid(True, alpha=0.3)
            if r == len(ctrls) - 1:
                ax.set_xlabel("competing tasks' utilisation [-]")
            if k == 0:
                ax.set_ylabel("deviation [rad]")
    h, lab = [], []
    for a in axes.flat:
        for hh, ll in zip(*a.get_legend_handles_labels(), strict=True):
            if ll not in lab:
                h.append(hh)
                lab.append(ll)
    if any_bad:
        h, lab = h + [_INFEASIBLE], lab + [_INFEASIBLE.get_label()]
    fig.legend(h, lab, loc="lower center", ncol=min(len(h), 5), fontsize=7, frameon=False)
    fig.suptitle("Deviation against interrupt priority and competing load (smaller number = more urgent)\n"
                 "note: each panel has its own y-scale (the speeds differ by up to 2×, the load effect is small)"
                 + (f"\nthe spec {spec_rad:g} rad is above every panel" if len(above) == len(ctrls) * len(speeds)
                    else (f"\nthe spec {spec_rad:g} rad is above the panels " + ", ".join(above) if above else "")),
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    return fig


def overrun_plot(frame, labels: dict):
    """Item 3: overruns per release against the spread (left) and the load (right) per
    policy, one row per controller, at the highest speed of the table."""
    ctrls = _controllers(frame, labels) or list(labels)[:1]
    fig, axes = plt.subplots(len(ctrls), 2, figsize=(9.0, 3.1 * len(ctrls) + 0.8), squeeze=False)
    w = max(frame["speed_rad_s"]) if len(frame) else math.nan
    any_bad = False
    for r, c in enumerate(ctrls):
        sub = frame[(frame["controller"] == c) & (frame["speed_rad_s"] == w)]
        for k, (axis, xcol, xlabel) in enumerate((("spread", "spread_fraction", "spread s / update period [-]"),
                                                  ("load", "task_load", "competing tasks' utilisation [-]"))):
            ax = axes[r][k]
            g0 = sub[sub["axis"] == axis]
            # the policies coincide where nothing overruns: offset them a little along x to keep
            # every curve visible (the offset is ≤ 2 % of the axis range, stated in the legend)
            span = float(np.ptp(g0[xcol])) if len(g0) else 0.0
            for j, (pol, g) in enumerate(g0.groupby("policy")):
                m, ls, col = _POLICY_STYLE.get(pol, ("o", "-", "C3"))
                x = g[xcol].to_numpy(dtype=float) + (j - 1) * 0.01 * span
                ax.plot(x, g["overrun_rate"], marker=m, ls=ls, ms=5, color=col, label=f"{pol}: overruns")
                ax.plot(x, g["skipped_rate"], marker=m, ls=ls, ms=4, color=col, alpha=0.45, mfc="none",
                        lw=0.8, label=f"{pol}: skipped")
                any_bad |= _mark_infeasible(ax, x, g["overrun_rate"], _bad(g))
            ax.set_title(f"{labels.get(c, c)}, {w:g} rad/s", fontsize=8)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("per release [-]")
            ax.grid(True, alpha=0.3)
            if not len(g0):
                ax.text(0.5, 0.5, "not run", transform=ax.transAxes, ha="center")
            elif not (g0[["overrun_rate", "skipped_rate"]].to_numpy(dtype=float) > 0).any():
                ax.set_ylim(0, 1)
                ax.text(0.5, 0.55, "no overruns (WCRT < T)", transform=ax.transAxes, ha="center", fontsize=9)
            else:
                ax.set_ylim(bottom=0)
    h, lab = [], []
    for a in axes.flat:
        for hh, ll in zip(*a.get_legend_handles_labels(), strict=True):
            if ll not in lab:
                h.append(hh)
                lab.append(ll)
    if any_bad:
        h, lab = h + [_INFEASIBLE], lab + [_INFEASIBLE.get_label()]
    fig.legend(h, lab, loc="lower center", ncol=4, fontsize=7, frameon=False,
               title="policies offset by ±1 % of the x-range where they coincide", title_fontsize=7)
    fig.suptitle("Overrun rate per policy (skip / abort / queue)", fontsize=10)
    fig.tight_layout(rect=(0, 0.16 / len(ctrls), 1, 1))
    return fig


_CASE_STYLE = {("clean", False): ("0.45", "-", "clean"), ("missed", False): ("C3", "-", "no detection"),
               ("missed", True): ("C0", "--", "with detection"), ("spurious", False): ("C3", "-", "no detection"),
               ("spurious", True): ("C0", "--", "with detection")}


def fault_traces_plot(traces: dict, labels: dict, spec_rad: float):
    """Item 4: e_θ around the fault, rows = controllers, columns = missed / spurious; the
    clean run, the fault without and with detection (figs 6–7 style: time from the start of
    printing, spec band about the clean run's mean)."""
    ctrls = [c for c in labels if c in traces] or list(labels)[:1]
    fig, axes = plt.subplots(len(ctrls), 2, figsize=(10.0, 3.0 * len(ctrls)), squeeze=False)
    for r, c in enumerate(ctrls):
        tr = traces.get(c)
        for k, fault in enumerate(("missed", "spurious")):
            ax = axes[r][k]
            if tr is None:
                ax.text(0.5, 0.5, "not run", transform=ax.transAxes, ha="center")
                continue
            t0 = tr["settle_s"]
            tc, ec = tr["runs"][("clean", False)]
            w = tc >= t0
            mean = float(np.mean(ec[w])) if w.any() else 0.0
            for case in (("clean", False), (fault, False), (fault, True)):
                if case not in tr["runs"]:
                    continue
                tt, ee = tr["runs"][case]
                col, ls, lab = _CASE_STYLE[case]
                m = tt >= t0
                ax.plot(tt[m] - t0, ee[m], ls=ls, color=col, lw=1.0, label=lab)
            ax.axvline(tr["t_fault_s"] - t0, color="k", ls=":", lw=0.9, label=f"{fault} pulse {tr['pulse']}")
            for s in (-1, 1):
                ax.axhline(mean + s * spec_rad, color="C3", lw=0.7, ls="-.", alpha=0.6)
            ax.set_title(f"{labels.get(c, c)}: {fault} pulse, {tr['speed_rad_s']:g} rad/s", fontsize=8)
            ax.set_xlabel("time since the start of printing [s]")
            ax.set_ylabel("position error e_θ [rad]")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6, loc="best")
    fig.suptitle("A missed and a spurious encoder pulse (style of the paper's figs 6–7)", fontsize=10)
    fig.tight_layout()
    return fig


def jitter_margin_plot(margin, boundary, checks, labels: dict):
    """Item 5: left, the largest mean-square-stable loop gain K against the spread per speed
    (the boundary in the gain–jitter plane; K = 1 the design) with the Monte Carlo check
    points; right, the jitter margin against speed per K (inf drawn at the pulse period)."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13.5, 4.3), gridspec_kw={"width_ratios": [1.0, 1.0],
                                                                          "wspace": 0.8})
    if len(boundary):
        for i, (w, g) in enumerate(boundary.groupby("speed_rad_s")):
            # the constant-delay boundary lies close to the MS one: drawn wide and pale beneath it
            ax.plot(g["spread_fraction"], g["gain_margin_constant_mean_delay"], "-", color=f"C{i}", lw=5,
                    alpha=0.3, zorder=1, label=f"{w:g} rad/s: constant delay b + s/2 (wide, pale)")
            ax.plot(g["spread_fraction"], g["gain_margin_ms"], "o-", color=f"C{i}", ms=4, lw=1.2, zorder=3,
                    label=f"{w:g} rad/s: mean-square (jump-linear)")
            if len(checks):
                ch = checks[checks["speed_rad_s"] == w]
                ok = ch["all_stable"].to_numpy(dtype=bool)
                ax.plot(ch["spread_fraction"][ok], ch["gain"][ok], "o", color=f"C{i}", mfc="none", ms=9)
                ax.plot(ch["spread_fraction"][~ok], ch["gain"][~ok], "x", color=f"C{i}", ms=9, mew=2)
        ax.axhline(1.0, color="k", lw=0.9, ls="-.", label="K = 1 (the design)")
        if len(checks):
            ax.plot([], [], "o", color="0.3", mfc="none", ms=8, label="Monte Carlo: every run stable")
            ax.plot([], [], "x", color="0.3", ms=8, mew=2, label="Monte Carlo: some diverged")
    else:
        ax.text(0.5, 0.5, "event-driven loop not in this run", transform=ax.transAxes, ha="center")
    ax.set_xlabel("execution-time spread s / pulse period T [-]")
    ax.set_ylabel("largest stable loop gain K [-]")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=6, ncol=1, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.set_title("MS stability boundary in the gain–jitter plane (o/x: Monte Carlo)", fontsize=9)
    if len(margin):
        for i, (K, g) in enumerate(margin.groupby("gain")):
            y = g["jitter_margin_fraction"].to_numpy(dtype=float)
            cap = np.where(np.isfinite(y), y, 1.0)
            bx.plot(g["speed_rad_s"], cap, "o-", color=f"C{i}", ms=4, label=f"K = {K:g}")
            inf = ~np.isfinite(y)
            if inf.any():
                bx.plot(g["speed_rad_s"][inf], cap[inf], "^", color=f"C{i}", ms=8)
        bx.axhline(1.0, color="0.4", ls=":", lw=0.9, label="pulse period T\n(▲: stable up to T)")
    bx.set_xlabel("speed ω_r [rad/s]")
    bx.set_ylabel("jitter margin s / pulse period [-]")
    bx.set_ylim(0, 1.08)
    bx.grid(True, alpha=0.3)
    bx.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    bx.set_title("Jitter margin (uniform C = b + s·u, asap) against speed", fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.87, bottom=0.13, top=0.9)
    return fig
