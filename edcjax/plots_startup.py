"""Figures of the ``startup`` and ``speed-profile`` kinds (:mod:`edcjax.jobs.startup`,
:mod:`edcjax.jobs.speed_profile`; docs/startup.md §4): speed and position error against
time in the style of the paper's figs 6–7 with the hand-over and the start of printing
marked, voltage and current, the metrics' distribution over motor tolerances, and the
print-mode profile's traces with its speed changes.

Every function takes the job's traces (pandas DataFrames with ``t_s``, ``omega_rad_s``,
``position_error_rad``, ``u_V`` and where present ``phase``, ``current_A``,
``reference_speed_rad_s``) or tables and returns a matplotlib Figure.
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["change_zoom_plot", "current_path", "drive_plot", "print_start_s", "profile_plot", "speed_error_plot",
           "tolerance_plot", "voltage_path"]

_CTRL_COLOUR = {"Hc2": "C0", "baseline": "C1"}
_STRATEGY_STYLE = {"edc": "-", "ramp": "--"}


def _col(frame, name):
    return frame[name].to_numpy(dtype=float) if name in frame else None


def print_start_s(frame, target_rad_s: float, settle_s: float) -> float:
    """The start of printing read off a trace: the first row at which the reference speed
    ``reference_speed_rad_s`` has reached the target (to 1e-9 relative), plus ``settle_s``
    (at the trace's resolution: a pulse or a sample); NaN without that column."""
    ref = _col(frame, "reference_speed_rad_s")
    if ref is None:
        return math.nan
    idx = np.nonzero(ref >= target_rad_s * (1 - 1e-9))[0]
    return float(frame["t_s"].iloc[int(idx[0])]) + settle_s if len(idx) else math.nan


def _handover_s(frame) -> float:
    """The hand-over time as the kind's table gives it (StartupResult.handover_pulse, the last
    time-domain pulse): the row just before the first spatial-phase (2) row; NaN without one."""
    ph = _col(frame, "phase")
    if ph is None:
        return math.nan
    idx = np.nonzero(ph == 2)[0]
    return float(frame["t_s"].iloc[int(idx[0]) - 1]) if len(idx) and idx[0] >= 1 else math.nan


def _with_rest(frame):
    """The trace with the rest state of docs/startup.md §4 (t = 0, θ = 0, ω = 0, u = 0, i = 0,
    e_θ = 0) as its first row, the initial condition the first pulse row starts from."""
    import pandas as pd

    if not len(frame) or float(frame["t_s"].iloc[0]) <= 0.0:
        return frame
    rest = {c: 0.0 for c in ("t_s", "omega_rad_s", "position_error_rad", "u_V", "u_before_V", "current_before_A",
                             "current_after_A", "theta_rad") if c in frame}
    if "reference_speed_rad_s" in frame:
        rest["reference_speed_rad_s"] = np.nan
    return pd.concat([pd.DataFrame([rest]), frame], ignore_index=True)


def speed_error_plot(traces: dict, labels: dict, target_rad_s: float, spec_rad: float, metrics=None):
    """Rows: ω and ω_r; e_θ over the whole run; e_θ over the printing window (± spec about
    its mean). Columns: the strategies. One line per controller (``traces[(ctrl, strategy)]``).
    ``metrics`` (the job's table) gives each run's ``print_start_s``."""
    strategies = list(dict.fromkeys(s for _, s in traces))
    ctrls = list(dict.fromkeys(c for c, _ in traces))
    fig, axes = plt.subplots(3, max(1, len(strategies)), figsize=(5.6 * max(1, len(strategies)), 8.4),
                             squeeze=False)
    starts = {}
    if metrics is not None and "print_start_s" in metrics:
        starts = {(r["controller"], r["strategy"]): float(r["print_start_s"]) for _, r in metrics.iterrows()}
    for j, s in enumerate(strategies):
        a_w, a_e, a_p = axes[0][j], axes[1][j], axes[2][j]
        for c in ctrls:
            fr = traces.get((c, s))
            if fr is None or not len(fr):
                continue
            fr = _with_rest(fr)
            col = _CTRL_COLOUR.get(c, "C2")
            tt = _col(fr, "t_s")
            a_w.plot(tt, _col(fr, "omega_rad_s"), color=col, lw=1.1, label=labels.get(c, c))
            ref = _col(fr, "reference_speed_rad_s")
            if ref is not None:
                a_w.plot(tt, ref, color=col, lw=0.9, ls="--", alpha=0.8, label=f"ω_r ({c})")
            e = _col(fr, "position_error_rad")
            a_e.plot(tt, e, color=col, lw=1.0, label=labels.get(c, c))
            t_h = _handover_s(fr)
            if math.isfinite(t_h):
                for ax in (a_w, a_e):
                    ax.axvline(t_h, color=col, ls=":", lw=1.0)
                a_e.annotate("hand-over", (t_h, float(np.interp(t_h, tt, e))), fontsize=7, color=col,
                             xytext=(4, 6), textcoords="offset points")
            t_p = starts.get((c, s), math.nan)
            if math.isfinite(t_p):
                for ax in (a_w, a_e):
                    ax.axvline(t_p, color=col, ls="-.", lw=0.8, alpha=0.7)
                m = tt >= t_p
                if m.any():
                    mean = float(np.mean(e[m]))
                    a_p.plot(tt[m] - t_p, e[m], color=col, lw=1.0, label=labels.get(c, c))
                    for sign in (-1, 1):
                        a_p.axhline(mean + sign * spec_rad, color=col, ls="-.", lw=0.7, alpha=0.6)
        a_w.axhline(target_rad_s, color="0.5", lw=0.6)
        a_w.set_title(f"strategy `{s}`", fontsize=9)
        a_w.set_ylabel("speed ω [rad/s]")
        a_e.set_ylabel("position error e_θ [rad]")
        a_p.set_ylabel("e_θ while printing [rad]")
        a_w.set_xlabel("time [s]")
        a_e.set_xlabel("time [s]")
        a_p.set_xlabel("time since the start of printing [s]")
        for ax in (a_w, a_e, a_p):
            ax.grid(True, alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, loc="best")
        if not a_p.lines:
            a_p.text(0.5, 0.5, "no printing window in the run", transform=a_p.transAxes, ha="center")
    fig.suptitle(f"Start-up from standstill to {target_rad_s:g} rad/s (style of the paper's figs 6–7; "
                 f"spec ±{spec_rad:g} rad)", fontsize=10)
    fig.tight_layout()
    return fig


def current_path(frame):
    """(t, i) to draw: with ``current_before_A`` and ``current_after_A`` (the current just
    before and just after each update, docs/startup.md §4) both at each pulse time, so the
    jump at an update is a vertical step; else ``current_A``; else (None, None)."""
    b, a = _col(frame, "current_before_A"), _col(frame, "current_after_A")
    t = _col(frame, "t_s")
    if b is not None and a is not None:
        return np.repeat(t, 2), np.column_stack([b, a]).reshape(-1)
    cur = _col(frame, "current_A")
    return (t, cur) if cur is not None else (None, None)


def voltage_path(frame, strategy: str):
    """(t, u) to draw: from t = 0 the voltage before the first pulse (docs/startup.md §4:
    constant K_a a_r(0) for ``"edc"``, the open-loop ramp from 0 V for ``"ramp"``, drawn as a
    line to its value at pulse 1: exact unless the ramp reaches the limit before it), then at
    each pulse the voltage just before and just after the update (``u_before_V``, ``u_V``),
    joined by lines (constant between updates of H_c2; the baseline also steps at its
    samples between the pulses)."""
    t, ub, ua = _col(frame, "t_s"), _col(frame, "u_before_V"), _col(frame, "u_V")
    if ub is None:
        return t, ua
    u0 = 0.0 if strategy == "ramp" else float(ub[0])
    return (np.concatenate([[0.0], np.repeat(t, 2)]),
            np.concatenate([[u0], np.column_stack([ub, ua]).reshape(-1)]))


def drive_plot(traces: dict, labels: dict, limit_V: float | None):
    """Voltage u (top, :func:`voltage_path`) and current i (bottom, :func:`current_path`, from
    the first pulse) against time, per strategy."""
    strategies = list(dict.fromkeys(s for _, s in traces))
    fig, axes = plt.subplots(2, max(1, len(strategies)), figsize=(5.6 * max(1, len(strategies)), 5.4),
                             squeeze=False)
    for j, s in enumerate(strategies):
        a_u, a_i = axes[0][j], axes[1][j]
        for (c, s2), fr in traces.items():
            if s2 != s or not len(fr):
                continue
            col = _CTRL_COLOUR.get(c, "C2")
            a_u.plot(*voltage_path(fr, s), color=col, lw=0.9, label=labels.get(c, c))
            t_i, cur = current_path(fr)
            if cur is not None:
                a_i.plot(t_i, cur, color=col, lw=0.9, label=labels.get(c, c))
        if limit_V is not None:
            a_u.axhline(limit_V, color="C3", ls="--", lw=0.8, label=f"supply limit {limit_V:g} V")
        a_u.set_title(f"strategy `{s}`", fontsize=9)
        a_u.set_ylabel("voltage u [V]")
        a_i.set_ylabel("current i [A]")
        a_i.set_xlabel("time [s]")
        for ax in (a_u, a_i):
            ax.grid(True, alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, loc="best")
        if not a_i.lines:
            a_i.text(0.5, 0.5, "no current in the trace", transform=a_i.transAxes, ha="center")
    fig.tight_layout()
    return fig


_METRIC_LABEL = {"time_to_band_s": "time to ±1 % [s]", "overshoot_pct": "overshoot [%]",
                 "peak_current_A": "peak current [A]", "peak_voltage_V": "peak voltage [V]",
                 "print_position_error_rad": "e_θ at the start of printing [rad]",
                 "print_deviation_rad": "deviation while printing [rad]"}


def tolerance_plot(scen, metrics, labels: dict, spec_rad: float):
    """One histogram per metric over the motor batch, one colour per (controller, strategy)."""
    metrics = list(metrics)
    ncol = 3
    nrow = math.ceil(len(metrics) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.4 * ncol, 3.0 * nrow), squeeze=False)
    groups = list(scen.groupby(["controller", "strategy"])) if len(scen) else []
    for k, m in enumerate(metrics):
        ax = axes[k // ncol][k % ncol]
        allv = scen[m].to_numpy(dtype=float) if len(scen) else np.array([])
        allv = allv[np.isfinite(allv)]
        bins = np.linspace(allv.min(), allv.max(), 21) if len(allv) and np.ptp(allv) > 0 else 10
        for i, ((c, s), g) in enumerate(groups):
            v = g[m].to_numpy(dtype=float)
            n_nan = int((~np.isfinite(v)).sum())
            v = v[np.isfinite(v)]
            lab = f"{labels.get(c, c)}, `{s}`" + (f" ({n_nan} NaN)" if n_nan else "")
            if len(v):
                ax.hist(v, bins=bins, alpha=0.5, color=f"C{i}", label=lab)
            else:
                ax.plot([], [], color=f"C{i}", label=lab)
        if m == "print_deviation_rad" and len(allv) and spec_rad <= 2 * allv.max():
            ax.axvline(spec_rad, color="C3", ls="-.", lw=0.9, label=f"spec {spec_rad:g} rad")
        ax.set_xlabel(_METRIC_LABEL.get(m, m))
        ax.set_ylabel("motors")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
    for k in range(len(metrics), nrow * ncol):
        axes[k // ncol][k % ncol].axis("off")
    fig.suptitle("Start-up metrics over the motor tolerances", fontsize=10)
    fig.tight_layout()
    return fig


def profile_plot(traces: dict, labels: dict, changes=None, spec_rad: float = 0.25):
    """The print-mode profile: top, ω and ω_r against time; bottom, e_θ against time (figs
    6–7 style), one line per run (``traces[name]``); the speed changes (``changes``, the
    rows of the job's ``speed_changes`` table with ``ramp_start_s``/``ramp_end_s``) shaded."""
    fig, (a_w, a_e) = plt.subplots(2, 1, figsize=(10.0, 6.4), sharex=True)
    for i, (name, fr) in enumerate(traces.items()):
        if fr is None or not len(fr):
            continue
        tt = _col(fr, "t_s")
        a_w.plot(tt, _col(fr, "omega_rad_s"), color=f"C{i}", lw=1.0, label=labels.get(name, name))
        a_e.plot(tt, _col(fr, "position_error_rad"), color=f"C{i}", lw=1.0, label=labels.get(name, name))
        ref = _col(fr, "reference_speed_rad_s")
        if ref is not None and i == 0:
            a_w.plot(tt, ref, color="k", ls="--", lw=0.9, label="reference ω_r")
    if changes is not None and len(changes):
        seen = set()
        for _, r in changes.iterrows():
            span = (float(r["ramp_start_s"]), float(r["ramp_end_s"]))
            if span in seen or not all(map(math.isfinite, span)):
                continue
            seen.add(span)
            for ax in (a_w, a_e):
                ax.axvspan(*span, color="0.85", alpha=0.6, lw=0)
    a_w.set_ylabel("speed ω [rad/s]")
    a_e.set_ylabel("position error e_θ [rad]")
    a_e.set_xlabel("time [s]")
    for ax in (a_w, a_e):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    a_w.set_title(f"Print-mode speed profile (style of the paper's figs 6–7; grey: the speed changes; spec "
                  f"{spec_rad:g} rad)", fontsize=9)
    fig.tight_layout()
    return fig


def change_zoom_plot(traces: dict, changes):
    """One panel per speed change: e_θ − the preceding hold's mean against the time since the
    ramp's start (from half a ramp before to the next ramp, at most 0.6 s or four ramp lengths after), one
    line per run; the ramp shaded."""
    ramps = sorted(set(int(r) for r in changes["ramp"])) if changes is not None and len(changes) else []
    fig, axes = plt.subplots(1, max(1, len(ramps)), figsize=(5.0 * max(1, len(ramps)), 3.6), squeeze=False)
    for j, k in enumerate(ramps):
        ax = axes[0][j]
        rows = changes[changes["ramp"] == k]
        nxt = changes[changes["ramp"] == k + 1]
        for i, (name, fr) in enumerate(traces.items()):
            r = rows[rows["run"] == name]
            if not len(r) or fr is None or not len(fr):
                continue
            r = r.iloc[0]
            t_a, t_b = float(r["ramp_start_s"]), float(r["ramp_end_s"])
            t_next = float(nxt[nxt["run"] == name]["ramp_start_s"].iloc[0]) if len(nxt[nxt["run"] == name]) \
                else math.inf
            lo, hi = t_a - 0.5 * (t_b - t_a) - 0.05, min(t_next, t_b + max(0.6, 4 * (t_b - t_a)))
            tt = _col(fr, "t_s")
            m = (tt >= lo) & (tt <= hi)
            ax.plot(tt[m] - t_a, _col(fr, "position_error_rad")[m] - float(r["hold_error_rad"]), color=f"C{i}",
                    lw=1.0, label=name)
            if i == 0:
                ax.axvspan(0.0, t_b - t_a, color="0.85", alpha=0.6, lw=0)
            ax.set_title(f"change {k}: {r['from_speed_rad_s']:g} → {r['to_speed_rad_s']:g} rad/s", fontsize=9)
        ax.set_xlabel("time since the ramp's start [s]")
        ax.set_ylabel("e_θ − hold mean [rad]")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6, loc="best")
    if not ramps:
        axes[0][0].text(0.5, 0.5, "no speed change", transform=axes[0][0].transAxes, ha="center")
    fig.tight_layout()
    return fig
