"""Report figures (matplotlib). Every function returns ``(fig, ax)``; nothing is shown.

Pure plotting: the numbers come from the simulators and analysis modules, never from here.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: reports are written to files, CI has no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["position_error_plot"]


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
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig, ax
