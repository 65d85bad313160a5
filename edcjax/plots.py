"""Report figures (matplotlib). Every function returns ``(fig, ax)`` (or ``(fig, axes)``);
nothing is shown.

Pure plotting: the numbers come from the simulators and analysis modules, never from here.
Markers and annotations (a crossing frequency, a probe value, sheet edges) are passed in
by the caller from its own computation, so a figure cannot show a number the report does
not have.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # headless: reports are written to files, CI has no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import ticker  # noqa: E402
from matplotlib.colors import ListedColormap, Normalize, TwoSlopeNorm  # noqa: E402

__all__ = [
    "deviation_vs_delay_plot",
    "mark_sheet_passages",
    "position_error_plot",
    "rho_colour_scale",
    "root_locus_plot",
    "sensitivity_plot",
    "stability_map_plot",
    "stability_ppr_plot",
]

_UNIT_TEXT = {"rad_per_rad": "rad/rad", "cycles_per_rad": "cycles/rad"}


# --------------------------------------------------------------------------------------
# position error against time (figs 6, 7)
# --------------------------------------------------------------------------------------
def position_error_plot(
    t_s,
    position_error_rad,
    *,
    window_start_s: float | None = None,
    spec_rad: float | None = 0.25,
    title: str = "",
    label: str | None = None,
    ax=None,
    color: str = "C0",
):
    """Position error against time, in the style of the paper's figs 6–7.

    Draws the trace, the mean position error over the printing window (the constant
    offset, invisible in print), the band mean ± deviation actually reached, and the
    spec band mean ± ``spec_rad`` (0.25 rad in the paper).
    """
    t = np.asarray(t_s)
    e = np.asarray(position_error_rad)
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.0, 3.2))
    else:
        fig = ax.figure
    ax.plot(t, e, "-", lw=1.0, color=color, label=label or "position error $e_\\theta$")
    if window_start_s is not None:
        w = t >= window_start_s
        if np.any(w):
            mean = float(np.mean(e[w]))
            dev = float(np.max(np.abs(e[w] - mean)))
            ax.axvline(window_start_s, color="0.6", lw=0.8, ls=":")
            ax.axhline(mean, color=color, lw=0.8, ls="--", alpha=0.7)
            ax.axhspan(mean - dev, mean + dev, color=color, alpha=0.10,
                       label=f"mean ± deviation ({dev:.3f} rad)")
            if spec_rad is not None:
                for s in (-1, 1):
                    ax.axhline(mean + s * spec_rad, color="C3", lw=0.9, ls="-.",
                               label="spec ±%.2f rad" % spec_rad if s == 1 else None)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("position error $e_\\theta$ [rad]")
    if title:
        ax.set_title(title, fontsize=10)  # fits the axes: figs 6 and 7 keep the same size
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig, ax


def mark_sheet_passages(ax, entry_s: Sequence[float], exit_s: Sequence[float], *,
                        legend: bool = True):
    """Shade the intervals a sheet is in the nip, with a line at each entry and exit.

    ``entry_s``/``exit_s``: the times at which the sheet's leading and trailing edges pass
    the nip (paired; an entry before the axis or an exit after it may be ±inf), computed
    by the caller from the disturbance's sheet schedule. Returns the list of artists.
    With ``legend``, the axis legend is redrawn below the axes (the traces fill the plot).
    """
    entry = np.asarray(entry_s, dtype=float).reshape(-1)
    exit_ = np.asarray(exit_s, dtype=float).reshape(-1)
    if entry.shape != exit_.shape:
        raise ValueError(f"entry_s and exit_s must pair up, got {entry.size} and {exit_.size}")
    x0, x1 = ax.get_xlim()
    artists = []
    for i, (a, b) in enumerate(zip(entry, exit_, strict=True)):
        lo, hi = max(a, x0), min(b, x1)
        if hi > lo:
            artists.append(ax.axvspan(lo, hi, color="0.5", alpha=0.12, lw=0,
                                      label="sheet in the nip" if i == 0 else None, zorder=0))
    first_in, first_out = True, True
    for a in entry:
        if x0 <= a <= x1:
            artists.append(ax.axvline(a, color="C2", lw=0.9, ls="-",
                                      label="sheet entry (leading edge)" if first_in else None))
            first_in = False
    for b in exit_:
        if x0 <= b <= x1:
            artists.append(ax.axvline(b, color="C4", lw=0.9, ls="--",
                                      label="sheet exit (trailing edge)" if first_out else None))
            first_out = False
    ax.set_xlim(x0, x1)
    if legend:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=7,
                  frameon=False)
    return artists


# --------------------------------------------------------------------------------------
# root locus (figs 2, 3)
# --------------------------------------------------------------------------------------
def _locus_window(locus, i1: int, margin: float = 0.08):
    """(x0, x1, y0, y1): the unit circle, every off-axis branch point and the poles at
    K = 0 and K = 1, plus ``margin`` of the span. Real-axis branches that run further
    (towards ±∞ as K grows) are clipped at this window and annotated."""
    p = locus.poles
    scale = max(1.0, float(np.nanmax(np.abs(p[:, [0, i1], :]))))
    off_axis = p[np.abs(p.imag) > 1e-9 * scale]
    keep = np.concatenate([off_axis.ravel(), p[:, 0, :].ravel(), p[:, i1, :].ravel(),
                           np.array([1.0, -1.0, 1.0j, -1.0j])])
    keep = keep[np.isfinite(keep)]
    x0, x1 = float(np.min(keep.real)), float(np.max(keep.real))
    y1 = float(np.max(np.abs(keep.imag)))
    dx, dy = x1 - x0, 2 * y1
    pad = margin * max(dx, dy)
    return x0 - pad, x1 + pad, -y1 - pad, y1 + pad


def _inset_box(locus, i1: int, crowd_fraction: float, window_width: float):
    """The zoom box around the dominant poles at K = 1 (largest |ẑ| per speed), or None
    when they are not crowded (their spread above ``crowd_fraction`` of the window)."""
    if len(locus.speeds_rad_s) < 2:
        return None
    p1 = locus.poles[:, i1, :]
    rho = np.max(np.abs(p1), axis=1, keepdims=True)
    dom = p1[np.abs(p1) >= rho - 1e-9 * np.maximum(rho, 1.0)]
    conj = bool(np.all(np.abs(dom.imag) > 1e-12))
    if conj:  # the locus is symmetric about the real axis: zoom on the upper half
        dom = dom[dom.imag > 0]
    x0, x1 = float(dom.real.min()), float(dom.real.max())
    y0, y1 = float(dom.imag.min()), float(dom.imag.max())
    spread = max(x1 - x0, y1 - y0)
    if spread > crowd_fraction * window_width:
        return None
    if conj:
        y0 = min(y0, 0.0)  # show the real axis and the open-loop poles on it
    # Take in the open-loop poles ('x') and the unit circle if they are close by.
    p0 = locus.poles[:, 0, :].ravel()
    half = max(spread, 0.02 * window_width)
    near = p0[(np.abs(p0.real - 0.5 * (x0 + x1)) < 1.5 * half)
              & (np.abs(p0.imag - 0.5 * (y0 + y1)) < 1.5 * half)]
    if near.size:
        x0, x1 = min(x0, near.real.min()), max(x1, near.real.max())
        y0, y1 = min(y0, near.imag.min()), max(y1, near.imag.max())
    side = 1.3 * max(x1 - x0, y1 - y0, 0.02 * window_width)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return cx - side / 2, cx + side / 2, cy - side / 2, cy + side / 2


def _draw_locus(ax, locus, i1: int, colors, *, ms_x: float, ms_plus: float, labels: bool):
    th = np.linspace(0, 2 * np.pi, 721)
    ax.plot(np.cos(th), np.sin(th), color="0.4", lw=0.8, ls="--",
            label="unit circle |ẑ| = 1" if labels else None)
    for s, w in enumerate(locus.speeds_rad_s):
        c = colors[s % len(colors)]
        p = locus.poles[s]
        tol = 1e-9 * max(1.0, float(np.nanmax(np.abs(p[[0, i1]]))))
        for j in range(p.shape[1]):
            # Where a conjugate pair meets the real axis (or splits off it) between two
            # grid gains, a straight segment would cut across the plane: the branch is
            # drawn in pieces, broken where it changes between real and complex.
            real = np.abs(p[:, j].imag) <= tol
            cuts = np.nonzero(real[1:] != real[:-1])[0] + 1
            for k, seg in enumerate(np.split(np.arange(p.shape[0]), cuts)):
                ax.plot(p[seg, j].real, p[seg, j].imag, color=c, lw=1.2,
                        label=f"ω_e = {w:g} rad/s (ρ = {locus.spectral_radius[s, i1]:.3f} at K = 1)"
                        if (j == 0 and k == 0 and labels) else None)
        ax.plot(p[0].real, p[0].imag, "x", color=c, ms=ms_x, gid=f"open_loop_{w:g}")
        ax.plot(p[i1].real, p[i1].imag, "+", color=c, ms=ms_plus, mew=2, gid=f"gain_one_{w:g}")
    ax.axhline(0, color="0.8", lw=0.5)
    ax.axvline(0, color="0.8", lw=0.5)


def root_locus_plot(locus, *, ax=None, title: str | None = None, window=None,
                    inset: bool | str = "auto", crowd_fraction: float = 0.15):
    """Root locus in the style of figs 2 and 3: unit circle, one locus per speed, 'x' at
    K = 0 (open loop), '+' at K = 1 (the controller's own gains).

    ``window`` (x0, x1, y0, y1): the axis limits; by default they take in the unit circle,
    every branch point off the real axis and the poles at K = 0 and K = 1. A branch that
    runs along the real axis beyond that window (towards ∞ as K grows) is clipped at its
    edge, and the note in the corner says where it ends at the largest gain.

    ``inset``: ``'auto'`` draws a zoomed inset around the dominant poles at K = 1 when
    their spread is below ``crowd_fraction`` of the window (the '+' markers overlap, as
    near ẑ ≈ 0.92 in fig. 3); ``True`` forces it, ``False`` never. The inset's speed
    labels sit next to each speed's dominant '+' (upper half-plane).

    Returns (fig, ax); the inset, when drawn, is ``ax.child_axes[0]``.
    """
    # On its own figure the inset and the note go beside the axes (they hide nothing);
    # on a caller's axes (e.g. one panel of several) they stay inside it.
    beside = ax is None
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.4, 5.6))
    else:
        fig = ax.figure
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    g = locus.gains
    i1 = int(np.argmin(np.abs(g - 1.0)))
    _draw_locus(ax, locus, i1, colors, ms_x=6, ms_plus=12, labels=True)
    x0, x1, y0, y1 = _locus_window(locus, i1) if window is None else window
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("Re ẑ [-]  (ẑ: shift by one encoder pulse)")
    ax.set_ylabel("Im ẑ [-]")
    # Branches leaving the window: say where they end, at the largest gain.
    notes = []
    for s, w in enumerate(locus.speeds_rad_s):
        end = locus.poles[s, -1, :]
        out = end[(end.real < x0) | (end.real > x1) | (end.imag < y0) | (end.imag > y1)]
        for z in out:
            txt = f"{z.real:.4g}" if abs(z.imag) < 1e-9 * max(1.0, abs(z)) else f"{z:.3g}"
            notes.append(f"{w:g} rad/s: ẑ = {txt}")
    box = None
    if inset:
        box = _inset_box(locus, i1, np.inf if inset is True else crowd_fraction, x1 - x0)
    if notes:  # beside the axes under the legend, or inside (lower left)
        where = dict(x=1.02, y=0.0) if (beside and box is None) else dict(x=0.01, y=0.01)
        ax.text(where["x"], where["y"], f"real-axis branches leave the window;\nat K = {g[-1]:g}:\n"
                + "\n".join(notes), transform=ax.transAxes, fontsize=7, va="bottom", ha="left",
                bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9), gid="escape_note")
    ax.plot([], [], "x", color="0.2", ms=6, label=f"K = {g[0]:g} (open-loop poles)")
    ax.plot([], [], "+", color="0.2", ms=10, mew=2, label=f"K = {g[i1]:g} (the design gains)")
    if box is not None:
        # Beside the main axes, under the legend: it hides no part of the locus.
        axins = ax.inset_axes([1.14, 0.0, 0.62, 0.62] if beside else [0.6, 0.6, 0.38, 0.38])
        _draw_locus(axins, locus, i1, colors, ms_x=8, ms_plus=14, labels=False)
        axins.set_xlim(box[0], box[1])
        axins.set_ylim(box[2], box[3])
        axins.set_aspect("equal")
        axins.tick_params(labelsize=6)
        axins.grid(True, alpha=0.3)
        zc = complex(0.5 * (box[0] + box[1]), 0.5 * (box[2] + box[3]))
        half = " (upper half)" if box[2] > -0.25 * (box[3] - box[2]) else ""
        axins.set_title(f"zoom near ẑ ≈ {zc.real:.2f}{zc.imag:+.2f}j{half}", fontsize=7)
        for s, w in enumerate(locus.speeds_rad_s):
            p1 = locus.poles[s, i1, :]
            z = p1[np.argmax(np.abs(p1) + 1e-6 * np.sign(p1.imag))]
            axins.annotate(f"{w:g}", (z.real, z.imag), xytext=(4, 4), textcoords="offset points",
                           fontsize=6, color=colors[s % len(colors)])
        ax.indicate_inset_zoom(axins, edgecolor="0.3")
    ax.set_title(title or f"Root locus of {locus.label}, K ∈ [{g[0]:g}, {g[-1]:g}], "
                 f"PPR = {locus.ppr}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    return fig, ax


# --------------------------------------------------------------------------------------
# sensitivity (fig. 5)
# --------------------------------------------------------------------------------------
def sensitivity_plot(responses, *, ax=None, db: bool = True, title: str | None = None,
                     marks: Sequence[float] = (), crossover: float | None = None,
                     probe: tuple[float, float] | None = None,
                     paper_bandwidth: float | None = None, freq_axis_label: str | None = None):
    """Bode magnitude of S = Δu_d/Δd against spatial frequency (fig. 5), log frequency axis.

    ``responses``: one :class:`edcjax.linear.SensitivityResponse` or a list (same
    ``freq_unit``). ``db``: magnitude in dB (else linear). All frequencies below are in
    the responses' unit and come from the caller's computation:

    - ``crossover``: where |S| rises through 1 (``sensitivity_metrics``'s
      ``crossover_unity``), drawn as a point on the |S| = 1 line with its value;
    - ``probe``: (frequency, |S|) of the main disturbance component (8.0e-3 rad⁻¹ in
      section 3.1), a vertical line and a point with the value of |S|;
    - ``paper_bandwidth``: the paper's bandwidth (0.01 rad⁻¹, fig. 5), a vertical line; or
      (frequency, |S|) to mark |S| there too;
    - ``marks``: further plain vertical lines.

    Returns (fig, ax). Artists carry ``gid`` ``'crossover'``, ``'probe'``,
    ``'paper_bandwidth'`` and ``'paper_bandwidth_value'``.
    """
    if not isinstance(responses, (list, tuple)):
        responses = [responses]
    units = {r.freq_unit for r in responses}
    if len(units) != 1:
        raise ValueError(f"responses have mixed frequency units {sorted(units)}")
    unit = units.pop()
    ut = _UNIT_TEXT[unit]
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.0, 4.4))
    else:
        fig = ax.figure

    def to_y(mag):
        return 20.0 * np.log10(mag) if db else mag

    for r in responses:
        y = r.magnitude_dB if db else r.magnitude
        ax.semilogx(r.freq, y, label=r.label or f"ω_e = {r.speed_rad_s:g} rad/s")
    ax.axhline(to_y(1.0), color="0.4", lw=0.8, ls="--", label="|S| = 1 (0 dB)")
    for f in marks:
        ax.axvline(f, color="0.5", lw=0.8, ls=":", label=f"{f:g} {ut}")
    if paper_bandwidth is not None:
        f_bw, m_bw = (paper_bandwidth, None) if np.ndim(paper_bandwidth) == 0 else paper_bandwidth
        ax.axvline(f_bw, color="C2", lw=1.0, ls="-.", gid="paper_bandwidth",
                   label=f"paper's bandwidth (fig. 5): {f_bw:g} {ut}")
        if m_bw is not None:
            ax.plot([f_bw], [to_y(m_bw)], "s", color="C2", ms=5, gid="paper_bandwidth_value",
                    label=f"|S| at the paper's bandwidth: {m_bw:.3f}")
    if probe is not None:
        f, m = float(probe[0]), float(probe[1])
        ax.axvline(f, color="C3", lw=0.8, ls=":")
        ax.plot([f], [to_y(m)], "o", color="C3", ms=6, gid="probe",
                label=f"main disturbance {f:g} {ut}: |S| = {m:.3f} ({20 * np.log10(m):.1f} dB)")
        ax.annotate(f"|S| = {m:.3f}", (f, to_y(m)), xytext=(-8, 6), textcoords="offset points",
                    ha="right", fontsize=7, color="C3")
    if crossover is not None and np.isfinite(crossover):
        ax.plot([crossover], [to_y(1.0)], "D", color="C1", ms=6, mfc="none", mew=1.5,
                gid="crossover", label=f"computed |S| = 1 crossing: {crossover:.4g} {ut}")
        ax.annotate(f"|S| = 1 at {crossover:.4g} {ut}", (crossover, to_y(1.0)), xytext=(6, -14),
                    textcoords="offset points", ha="left", fontsize=7, color="C1")
    ax.set_xlabel(freq_axis_label or f"spatial frequency [{ut}]")
    ax.set_ylabel("|S| = |Δu_d/Δd| [dB]" if db else "|S| = |Δu_d/Δd| [-]")
    ax.set_title(title or "Sensitivity from Δd to Δu_d (discretised, spatial domain)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return fig, ax


# --------------------------------------------------------------------------------------
# spectral-radius heat maps
# --------------------------------------------------------------------------------------
def rho_colour_scale(values, *, clip: float = 2.0):
    """Colour scale for a spectral radius (or ρ^PPR): white at 1, blue below, red above.

    Returns ``(cmap, norm, ticks, extend)``. With no value at or above 1 only the blue half
    is used, so the bar spans the data rather than an empty red half; values above
    ``clip`` saturate (``extend = 'max'``). The ticks span the data on both sides of 1,
    and always include 1.
    """
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    vmin = float(np.min(v)) if v.size else 0.9
    vmax_data = float(np.max(v)) if v.size else 1.0
    vmin = min(vmin, 0.999)
    base = plt.get_cmap("RdBu_r")
    below = ticker.MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]).tick_values(vmin, 1.0)
    ticks = [t for t in below if vmin - 1e-12 <= t < 1.0 - 0.08 * (1.0 - vmin)]
    if vmax_data <= 1.0 + 1e-9:  # stable or marginal (Kp = 0 keeps a pole at ẑ = 1) only
        cmap = ListedColormap(base(np.linspace(0.0, 0.5, 128)), name="RdBu_r_lower")
        norm = Normalize(vmin=vmin, vmax=1.0)
        return cmap, norm, ticks + [1.0], "neither"
    vmax = max(min(vmax_data, clip), 1.001)
    above = ticker.MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]).tick_values(1.0, vmax)
    ticks += [1.0] + [t for t in above if 1.0 + 0.08 * (vmax - 1.0) < t <= vmax + 1e-12]
    return base, TwoSlopeNorm(vmin=vmin, vcenter=1.0, vmax=vmax), ticks, (
        "max" if vmax_data > clip else "neither")


def _rho_colorbar(fig, im, axes, ticks, extend, label):
    cb = fig.colorbar(im, ax=axes, shrink=0.8, extend=extend, label=label)
    cb.set_ticks(ticks)
    cb.set_ticklabels(["1 (ρ = 1)" if t == 1.0 else f"{t:g}" for t in ticks])
    cb.ax.axhline(1.0, color="k", lw=1.2)
    return cb


def stability_map_plot(frame, *, value: str = "spectral_radius", title: str | None = None,
                       clip: float = 2.0):
    """Heat maps over (Kp, Kd): one panel per (PPR row, ω_e column); '×' marks ρ ≥ 1.

    ``frame`` is one controller's :func:`edcjax.linear.stability_map` table. ``value`` is
    the column shown: ``'spectral_radius'`` (per pulse) or ``'spectral_radius_per_rev'``
    (ρ^PPR, the decay per revolution, comparable across encoder resolutions; same stability
    verdict). Colour scale: :func:`rho_colour_scale`. Returns (fig, axes).
    """
    pprs = sorted(frame["ppr"].unique())
    speeds = sorted(frame["speed_rad_s"].unique())
    kps = np.sort(frame["kp"].unique())
    kds = np.sort(frame["kd"].unique())
    cmap, norm, ticks, extend = rho_colour_scale(frame[value].to_numpy(dtype=float), clip=clip)
    fig, axes = plt.subplots(len(pprs), len(speeds), squeeze=False,
                             figsize=(2.6 * len(speeds) + 1.4, 2.3 * len(pprs) + 0.8),
                             sharex=True, sharey=True)
    im = None
    for i, ppr in enumerate(pprs):
        for j, w in enumerate(speeds):
            ax = axes[i, j]
            sub = frame[(frame["ppr"] == ppr) & (frame["speed_rad_s"] == w)]
            grid = sub.pivot(index="kd", columns="kp", values=value).reindex(
                index=kds, columns=kps).to_numpy()
            rho = sub.pivot(index="kd", columns="kp", values="spectral_radius").reindex(
                index=kds, columns=kps).to_numpy()
            im = ax.imshow(np.clip(grid, None, clip), origin="lower", aspect="auto", cmap=cmap,
                           norm=norm)
            # A contour of ρ = 1 is noisy on a coarse grid with marginal points (Kp = 0
            # keeps the pole at ẑ = 1), so unstable or marginal cells are marked instead.
            for (ii, jj), r in np.ndenumerate(rho):
                if not r < 1.0 - 1e-12:
                    ax.text(jj, ii, "×", ha="center", va="center", fontsize=7, color="k")
            ax.set_xticks(range(len(kps)), [f"{v:g}" for v in kps], fontsize=6, rotation=90)
            ax.set_yticks(range(len(kds)), [f"{v:g}" for v in kds], fontsize=6)
            if i == 0:
                ax.set_title(f"ω_e = {w:g} rad/s", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"PPR {ppr}\nKd [-]", fontsize=8)
            if i == len(pprs) - 1:
                ax.set_xlabel("Kp [-]", fontsize=8)
    what = "ρ^PPR (decay per revolution)" if value == "spectral_radius_per_rev" else "spectral radius ρ"
    _rho_colorbar(fig, im, axes, ticks, extend, f"{what} [-], clipped at {clip:g}; ×: ρ ≥ 1")
    label = frame["controller"].iloc[0] if len(frame) else ""
    fig.suptitle(title or f"Closed-loop {what}, {label}", fontsize=10)
    return fig, axes


def stability_ppr_plot(frame, *, title: str | None = None, clip: float = 2.0):
    """Heat map of ρ over (ω_e, PPR), one panel per controller, each cell labelled with its
    value. ``frame`` columns: controller, ppr, speed_rad_s, spectral_radius.
    Colour scale: :func:`rho_colour_scale`. Returns (fig, axes)."""
    ctrls = list(dict.fromkeys(frame["controller"]))
    cmap, norm, ticks, extend = rho_colour_scale(frame["spectral_radius"].to_numpy(dtype=float),
                                                 clip=clip)
    fig, axes = plt.subplots(1, len(ctrls), squeeze=False, figsize=(3.6 * len(ctrls) + 1.4, 3.4))
    im = None
    for j, c in enumerate(ctrls):
        ax = axes[0, j]
        sub = frame[frame["controller"] == c]
        grid = sub.pivot(index="ppr", columns="speed_rad_s", values="spectral_radius")
        im = ax.imshow(np.clip(grid.to_numpy(), None, clip), origin="lower", aspect="auto",
                       cmap=cmap, norm=norm)
        for (ii, jj), v in np.ndenumerate(grid.to_numpy()):
            ax.text(jj, ii, f"{v:.3f}", ha="center", va="center", fontsize=6)
        ax.set_xticks(range(grid.shape[1]), [f"{v:g}" for v in grid.columns], fontsize=7)
        ax.set_yticks(range(grid.shape[0]), [f"{v:g}" for v in grid.index], fontsize=7)
        ax.set_xlabel("ω_e [rad/s]", fontsize=8)
        ax.set_ylabel("encoder resolution [PPR]", fontsize=8)
        ax.set_title(str(c), fontsize=8)
    _rho_colorbar(fig, im, axes, ticks, extend, f"spectral radius ρ [-] (clipped at {clip:g})")
    fig.suptitle(title or "Spectral radius at gain 1 against encoder resolution", fontsize=10)
    return fig, axes


# --------------------------------------------------------------------------------------
# Monte Carlo: deviation against the computational delay (issue 19's acceptance)
# --------------------------------------------------------------------------------------
def _binned_quantiles(x, y, edges, qs, min_count: int = 1):
    """(bin centres, [q-quantile of y per bin for q in qs]) over the bins with at least
    ``min_count`` points (values outside the edges go into the end bins)."""
    idx = np.clip(np.digitize(x, edges[1:-1]), 0, len(edges) - 2)
    mids, out = [], [[] for _ in qs]
    for k in range(len(edges) - 1):
        sel = idx == k
        if np.count_nonzero(sel) >= max(1, min_count):
            mids.append(0.5 * (edges[k] + edges[k + 1]))
            for j, q in enumerate(qs):
                out[j].append(float(np.quantile(y[sel], q, method="inverted_cdf")))
    return np.asarray(mids), [np.asarray(o) for o in out]


def deviation_vs_delay_plot(frame, *, spec_rad: float = 0.25, controller: str = "Hc2",
                            baseline: str = "baseline", n_bins: int = 6,
                            title: str | None = None, support: dict | None = None,
                            min_bin_count: int = 5):
    """Deviation against the computational delay, coloured by encoder resolution (PPR).

    ``frame``: :func:`edcjax.montecarlo.by_leaf.delay_frame` (columns controller, ppr,
    delay_fraction, delay_ms, deviation_rad, ok). Two panels: the delay as a fraction of
    the update period (the pulse period 2π/(PPR·ω_r) for the event-driven controller, T_s
    for the baseline), and in ms. Every valid scenario is a dot, the event-driven
    controller's coloured by its PPR group, the baseline's grey. Per group and per each of
    ``n_bins`` equal delay bins, the median deviation (solid line) and the 90th percentile
    (dashed; both sample values, over the valid scenarios of the bin), drawn only for bins
    with at least ``min_bin_count`` (5) valid scenarios; the spec (``spec_rad``) is the
    dash-dotted red line.

    **Bins.** Over the delay's support where it is known: ``support`` maps a column
    (``"delay_fraction"``, ``"delay_ms"``) to (lo, hi) for every series, or to a dict series
    → (lo, hi) (series as in the gids below);
    :func:`edcjax.montecarlo.by_leaf.delay_frame_for_space` puts the space's in
    ``frame.attrs["support"]``, used when ``support`` is None. A series without a support
    is binned over its own valid data range.

    The axis ends at 3 × spec or 1.3 × the 90th percentile of the valid deviations,
    whichever is larger: a few runaway scenarios (a supply limit below the back-EMF at the
    reference speed loses the speed, and the deviation grows by tens of radians) would
    otherwise squash the rest. Deviations above it are drawn as triangles on the top
    edge, failed scenarios (stalled, over-speed, non-finite: no deviation) as crosses there;
    the legend counts both. Log deviation axis when every deviation is > 0.
    Artists carry gids ``dots_<series>``, ``median_<series>``, ``p90_<series>``,
    ``offscale_<series>``, ``failed_<series>`` (series: the baseline's name, or
    ``<controller>_ppr<P>``) and ``spec``. Returns (fig, axes).
    """
    if support is None:
        support = frame.attrs.get("support") or {}

    def _support(col, gid):
        sup = support.get(col)
        if isinstance(sup, dict):
            sup = sup.get(gid)
        if sup is None:
            return None
        lo, hi = float(sup[0]), float(sup[1])
        return (lo, hi) if np.isfinite(lo) and np.isfinite(hi) and hi > lo else None

    ok = frame["ok"].to_numpy(dtype=bool)
    dev_ok = frame["deviation_rad"].to_numpy(dtype=float)[ok]
    log = dev_ok.size > 0 and bool(np.all(dev_ok > 0))
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0), sharey=True)
    edc = frame[frame["controller"] == controller]
    pprs = sorted(int(p) for p in edc["ppr"].unique())
    colours = {p: plt.get_cmap("viridis")(0.85 * k / max(1, len(pprs) - 1)) for k, p in enumerate(pprs)}
    series = [(baseline, frame[frame["controller"] == baseline], "0.55", f"{baseline} (T_s)",
               baseline)]
    series += [(controller, edc[edc["ppr"] == p], colours[p], f"{controller}, {p} PPR",
                f"{controller}_ppr{p}") for p in pprs]
    q90 = float(np.quantile(dev_ok, 0.9)) if dev_ok.size else spec_rad
    top = max(3.0 * spec_rad, 1.3 * q90)
    for ax, col, xlabel in (
            (axes[0], "delay_fraction", "computational delay / update period [-]\n"
                                        "(event-driven: 2π/(PPR·ω_r); baseline: T_s)"),
            (axes[1], "delay_ms", "computational delay [ms]")):
        for name, part, colour, label, gid in series:
            if not len(part):
                continue
            good = part["ok"].to_numpy(dtype=bool)
            x = part[col].to_numpy(dtype=float)
            y = part["deviation_rad"].to_numpy(dtype=float)
            off = good & (y > top)
            inside = good & ~off
            n_bad, n_off = int((~good).sum()), int(off.sum())
            is_base = name == baseline
            ax.plot(x[inside], y[inside], ".", ms=2.5 if is_base else 3.0, alpha=0.35 if is_base else 0.5,
                    color=colour, zorder=1 if is_base else 2, rasterized=True, gid=f"dots_{gid}")
            notes = [f"{n_off} above the axis: ▲" if n_off else "", f"{n_bad} failed: ×" if n_bad else ""]
            note = "; ".join(t for t in notes if t)
            sup = _support(col, gid)
            if good.sum() >= 2 or (sup is not None and good.any()):
                xs = x[good]
                lo, hi = sup if sup is not None else (float(np.min(xs)), float(np.max(xs)) + 1e-12)
                edges = np.linspace(lo, hi, n_bins + 1)
                mids, (med, p90) = _binned_quantiles(xs, y[good], edges, (0.5, 0.9),
                                                     min_count=min_bin_count)
                ax.plot(mids, np.minimum(med, top), "-o", ms=3.5, lw=1.4, color=colour, zorder=3,
                        gid=f"median_{gid}", label=f"{label}: median per delay bin "
                                                   f"(bins with ≥ {min_bin_count} scenarios)"
                                                   + (f" ({note})" if note else ""))
                ax.plot(mids, np.minimum(p90, top), "--", lw=1.0, color=colour, zorder=3,
                        gid=f"p90_{gid}", label=f"{label}: 90th percentile")
            elif note:
                ax.plot([], [], "-o", color=colour, label=f"{label} ({note})")
            if n_off:
                ax.plot(x[off], np.full(n_off, top), "^", ms=5, color=colour, zorder=4, clip_on=False,
                        gid=f"offscale_{gid}")
            if n_bad:
                ax.plot(x[~good], np.full(n_bad, top), "x", ms=5, color=colour, zorder=4,
                        clip_on=False, gid=f"failed_{gid}")
        ax.axhline(spec_rad, color="C3", ls="-.", lw=1.1, label=f"spec {spec_rad:g} rad", zorder=5,
                   gid="spec")
        ax.set_xlabel(xlabel, fontsize=8)
        ax.grid(True, alpha=0.3, which="both")
    if log:
        axes[0].set_yscale("log")
        plain = ticker.FuncFormatter(lambda v, _: f"{v:g}")  # 0.2, not 2 × 10⁻¹
        axes[0].yaxis.set_major_formatter(plain)
        axes[0].yaxis.set_minor_formatter(plain)
    for ax in axes:  # one tick label size for both panels, both axes, major and minor ticks
        ax.tick_params(axis="both", which="both", labelsize=7)
    axes[0].set_ylim(top=top)
    axes[0].set_ylabel("deviation max |e_θ − mean e_θ| [rad]", fontsize=8)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.02), ncol=2, fontsize=7,
               frameon=False)
    fig.suptitle(title or f"Deviation against the computational delay: {controller} by encoder "
                          f"resolution, {baseline} in grey", fontsize=10)
    fig.tight_layout()
    return fig, axes
