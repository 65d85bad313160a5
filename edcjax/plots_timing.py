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

__all__ = ["deviation_vs_load_plot", "deviation_vs_spread_plot", "fault_traces_plot", "jitter_margin_plot",
           "overrun_plot"]

_POLICY_STYLE = {"skip": ("o", "-", "C0"), "abort": ("s", "--", "C1"), "queue": ("^", ":", "C2")}


def _spec_line(ax, spec_rad: float, values) -> None:
    """The spec as a dash-dot line if it is near the data, else as a note: a line far above
    would squash the curves into a flat band."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) and spec_rad <= 1.5 * float(np.max(v)):
        ax.axhline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad")
    else:
        ax.text(0.02, 0.97, f"spec {spec_rad:g} rad: above the axis", transform=ax.transAxes, va="top",
                fontsize=7, color="C3")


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
        ax.set_xlabel("execution-time spread s / update period [-]")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("deviation max|e_θ − mean| [rad]")
    for ax in axes[0]:
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("Deviation against execution-time jitter (C = b + s·u, asap, no competing tasks)", fontsize=10)
    fig.tight_layout()
    return fig


def deviation_vs_load_plot(frame, spec_rad: float, labels: dict):
    """Item 2: deviation against competing load, one line per ISR priority; rows =
    controllers, columns = speeds."""
    ctrls = _controllers(frame, labels) or list(labels)[:1]
    speeds = sorted(set(frame["speed_rad_s"])) if len(frame) else [0.0]
    fig, axes = plt.subplots(len(ctrls), len(speeds), figsize=(3.3 * len(speeds) + 0.6, 2.8 * len(ctrls)),
                             squeeze=False, sharex=True)
    for r, c in enumerate(ctrls):
        for k, w in enumerate(speeds):
            ax = axes[r][k]
            sub = frame[(frame["controller"] == c) & (frame["speed_rad_s"] == w)]
            for i, (p, g) in enumerate(sub.groupby("isr_priority")):
                y, top = g["deviation_mean_rad"].to_numpy(), g["deviation_max_rad"].to_numpy()
                ax.errorbar(g["task_load"], y, yerr=[np.zeros_like(y), np.maximum(top - y, 0)], fmt="o-",
                            color=f"C{i}", ms=4, capsize=2, lw=1.0, label=f"ISR priority {p}")
            _spec_line(ax, spec_rad, sub["deviation_max_rad"])
            ax.set_title(f"{labels.get(c, c)}, {w:g} rad/s", fontsize=8)
            ax.grid(True, alpha=0.3)
            if r == len(ctrls) - 1:
                ax.set_xlabel("competing tasks' utilisation [-]")
            if k == 0:
                ax.set_ylabel("deviation [rad]")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle("Deviation against interrupt priority and competing load (lower number = more urgent)",
                 fontsize=10)
    fig.tight_layout()
    return fig


def overrun_plot(frame, labels: dict):
    """Item 3: overruns per release against the spread (left) and the load (right) per
    policy, one row per controller, at the highest speed of the table."""
    ctrls = _controllers(frame, labels) or list(labels)[:1]
    fig, axes = plt.subplots(len(ctrls), 2, figsize=(9.0, 2.9 * len(ctrls)), squeeze=False)
    w = max(frame["speed_rad_s"]) if len(frame) else math.nan
    for r, c in enumerate(ctrls):
        sub = frame[(frame["controller"] == c) & (frame["speed_rad_s"] == w)]
        for k, (axis, xcol, xlabel) in enumerate((("spread", "spread_fraction", "spread s / update period [-]"),
                                                  ("load", "task_load", "competing tasks' utilisation [-]"))):
            ax = axes[r][k]
            g0 = sub[sub["axis"] == axis]
            for pol, g in g0.groupby("policy"):
                m, ls, col = _POLICY_STYLE.get(pol, ("o", "-", "C3"))
                ax.plot(g[xcol], g["overrun_rate"], marker=m, ls=ls, ms=5, color=col, label=f"{pol}: overruns")
                ax.plot(g[xcol], g["skipped_rate"], marker=m, ls=ls, ms=4, color=col, alpha=0.4, mfc="none",
                        lw=0.8, label=f"{pol}: skipped")
            ax.set_title(f"{labels.get(c, c)}, {w:g} rad/s", fontsize=8)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("per release [-]")
            ax.grid(True, alpha=0.3)
            if not len(g0):
                ax.text(0.5, 0.5, "not run", transform=ax.transAxes, ha="center")
    axes[0][0].legend(fontsize=6, ncol=2)
    fig.suptitle("Overrun rate per policy (skip / abort / queue)", fontsize=10)
    fig.tight_layout()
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
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.0, 4.0))
    if len(boundary):
        for i, (w, g) in enumerate(boundary.groupby("speed_rad_s")):
            ax.plot(g["spread_fraction"], g["gain_margin_ms"], "o-", color=f"C{i}", ms=4,
                    label=f"{w:g} rad/s: mean-square")
            ax.plot(g["spread_fraction"], g["gain_margin_constant_mean_delay"], ":", color=f"C{i}", lw=0.9,
                    label=f"{w:g} rad/s: constant delay b + s/2")
            if len(checks):
                ch = checks[checks["speed_rad_s"] == w]
                ok = ch["all_stable"].to_numpy(dtype=bool)
                ax.plot(ch["spread_fraction"][ok], ch["gain"][ok], "o", color=f"C{i}", mfc="none", ms=9)
                ax.plot(ch["spread_fraction"][~ok], ch["gain"][~ok], "x", color=f"C{i}", ms=9, mew=2)
        ax.axhline(1.0, color="k", lw=0.9, ls="-.", label="K = 1 (the design)")
    else:
        ax.text(0.5, 0.5, "event-driven loop not in this run", transform=ax.transAxes, ha="center")
    ax.set_xlabel("execution-time spread s / pulse period [-]")
    ax.set_ylabel("largest stable loop gain K [-]")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=6, ncol=2)
    ax.set_title("MS stability boundary in the gain–jitter plane (o/x: Monte Carlo)", fontsize=9)
    if len(margin):
        for i, (K, g) in enumerate(margin.groupby("gain")):
            y = g["jitter_margin_fraction"].to_numpy(dtype=float)
            cap = np.where(np.isfinite(y), y, 1.0)
            bx.plot(g["speed_rad_s"], cap, "o-", color=f"C{i}", ms=4, label=f"K = {K:g}")
            inf = ~np.isfinite(y)
            if inf.any():
                bx.plot(g["speed_rad_s"][inf], cap[inf], "^", color=f"C{i}", ms=8)
        bx.axhline(1.0, color="0.4", ls=":", lw=0.9, label="pulse period (▲: stable up to it)")
    bx.set_xlabel("speed ω_r [rad/s]")
    bx.set_ylabel("jitter margin s / pulse period [-]")
    bx.set_ylim(0, 1.08)
    bx.grid(True, alpha=0.3)
    bx.legend(fontsize=7)
    bx.set_title("Jitter margin (uniform C = b + s·u, asap) against speed", fontsize=9)
    fig.tight_layout()
    return fig
