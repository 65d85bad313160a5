"""Report figures (edcjax.plots and the figure code of the linear, cpu-load, compare and
delay-sweep jobs): the figures draw on small inputs, and the artists a reader relies on
exist and sit at the computed values (inset, markers, sheet edges, colour-bar ticks).

No image comparison: each check reads the artists' data back from the figure.
"""

import math

import matplotlib.lines
import numpy as np
import pandas as pd
import pytest
import scipy.optimize

from edcjax import Disturbance, MotorParams, hc1, hc2
from edcjax import linear as lin
from edcjax import plots
from edcjax.cpuload import factor_sensitivity
from edcjax.jobs import compare, cpu_load, delay_sweep
from edcjax.jobs import linear as linear_job

MOTOR = MotorParams()
SPEEDS = [200.0, 300.0, 400.0, 500.0]  # the root-locus speeds of figs 2 and 3


def _lines(ax, gid):
    return [a for a in ax.get_lines() if a.get_gid() == gid]


@pytest.fixture(scope="module")
def locus_hc2():
    return lin.root_locus(MOTOR, hc2(), SPEEDS, lin.gain_grid((0.0, 30.0), 40), label="Hc2")


@pytest.fixture(scope="module")
def locus_hc1():  # as the job draws it: refined where the branches meet the real axis
    return linear_job._root_locus_refined(MOTOR, hc1(), SPEEDS, lin.gain_grid((0.0, 30.0), 40),
                                          ppr=1, label="Hc1")


# --- root loci (figs 2, 3) -------------------------------------------------------------
def test_hc2_locus_has_an_inset_on_the_crowded_gain_one_poles(locus_hc2):
    fig, ax = plots.root_locus_plot(locus_hc2)
    assert len(ax.child_axes) == 1, "fig. 3 needs the zoomed inset"
    axins = ax.child_axes[0]
    x0, x1 = axins.get_xlim()
    y0, y1 = axins.get_ylim()
    for s, w in enumerate(SPEEDS):
        (plus,) = _lines(axins, f"gain_one_{w:g}")
        # The inset's '+' markers are the computed poles at K = 1 (exact: same numbers).
        np.testing.assert_array_equal(plus.get_xdata(), locus_hc2.poles_at(1.0)[s].real)
        np.testing.assert_array_equal(plus.get_ydata(), locus_hc2.poles_at(1.0)[s].imag)
        p1 = locus_hc2.poles_at(1.0)[s]
        dom = p1[(np.abs(p1) >= np.abs(p1).max() - 1e-12) & (p1.imag > 0)]
        assert dom.size == 1 and x0 < dom[0].real < x1 and y0 < dom[0].imag < y1, w
    # The zoom is near ẑ ≈ 0.92 (where the paper's fig. 3 markers overlap), and it is a zoom:
    # a tenth of the main window's width at most.
    assert 0.85 < 0.5 * (x0 + x1) < 0.97
    assert (x1 - x0) < 0.1 * np.ptp(ax.get_xlim())
    assert not [t for t in ax.texts if t.get_gid() == "escape_note"]  # H_c2 stays in the window


def test_hc1_locus_window_shows_the_break_in_and_names_the_escaping_branches(locus_hc1):
    fig, ax = plots.root_locus_plot(locus_hc1)
    assert ax.child_axes == []  # the K = 1 poles of H_c1 are far apart: no inset
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    p = locus_hc1.poles
    off_axis = p[np.abs(p.imag) > 1e-9]
    # Every branch point off the real axis is inside the window (the circle of fig. 2 and
    # the point where it meets the real axis near Re ẑ ≈ −2.3), and the unit circle too.
    assert off_axis.real.min() > x0 and off_axis.real.max() < x1
    assert np.abs(off_axis.imag).max() < min(-y0, y1)
    assert x0 < -1.0 < 1.0 < x1 and y0 < -1.0 < 1.0 < y1
    assert off_axis.real.min() < -2.2  # the break-in of 200 rad/s is in the data ...
    # ... and the real-axis branch that runs off to −∞ is named with its end at K = 30.
    (note,) = [t for t in ax.texts if t.get_gid() == "escape_note"]
    end = p[0, -1]
    far = end[end.real < x0]
    assert far.size == 1 and f"{far[0].real:.4g}" in note.get_text()


def test_refined_locus_resolves_the_real_axis_meetings():
    gains = lin.gain_grid((0.0, 30.0), 40)
    coarse = lin.root_locus(MOTOR, hc1(), [200.0, 500.0], gains)
    fine = linear_job._root_locus_refined(MOTOR, hc1(), [200.0, 500.0], gains, ppr=1, label="Hc1")
    assert np.all(np.isin(gains, fine.gains))  # the configured grid stays in

    def meeting_widths(rl):  # relative width of each gain interval where a branch turns real
        real = np.abs(rl.poles.imag) <= 1e-9
        i = np.nonzero(np.any(real[:, 1:] != real[:, :-1], axis=(0, 2)))[0]
        return (rl.gains[i + 1] - rl.gains[i]) / rl.gains[i + 1]

    assert meeting_widths(coarse).max() > 0.1
    # 3 passes of 12 inserted gains shrink each such interval 13³ times (absolute width). A
    # coarse interval [g, g·1.425] (0.3 of its upper end) gives a fine one of 0.3 g·1.425/13³,
    # which is at most 0.3/13³/(1 − 0.3) of the fine interval's upper end (≥ g).
    assert meeting_widths(coarse).max() < 0.3
    assert meeting_widths(fine).max() < 0.3 / 13**3 / (1 - 0.3)


# --- sensitivity (fig. 5) --------------------------------------------------------------
@pytest.mark.parametrize("unit", ["rad_per_rad", "cycles_per_rad"])
def test_sensitivity_markers_sit_at_the_computed_values(unit):
    probe = float(lin.from_rad_per_rad(8.0e-3, unit))
    m = lin.sensitivity_metrics(MOTOR, hc2(), 388.0, freq_unit=unit, probe_freq=probe, n=2000)
    resp = [lin.sensitivity_response(MOTOR, hc2(), 388.0, freq_unit=unit, n=200, label="Hc2")]
    fig, m2, bw = linear_job._sensitivity_figure(resp, [{"controller": "Hc2", **m}], unit, 388.0, 1,
                                                 MOTOR, hc2())
    ax = fig.axes[0]
    (cross,) = _lines(ax, "crossover")
    assert cross.get_xdata()[0] == m["crossover_unity"] and cross.get_ydata()[0] == 0.0
    assert f"{m['crossover_unity']:.4g}" in cross.get_label()
    (pr,) = _lines(ax, "probe")
    assert pr.get_xdata()[0] == probe
    assert pr.get_ydata()[0] == pytest.approx(20 * math.log10(m["magnitude_at_probe"]), rel=1e-12)
    (bw_line,) = _lines(ax, "paper_bandwidth")
    assert bw_line.get_xdata()[0] == pytest.approx(float(lin.from_rad_per_rad(0.01, unit)), rel=1e-12)
    assert bw == bw_line.get_xdata()[0]
    (bw_point,) = _lines(ax, "paper_bandwidth_value")  # |S| there, from the closed loop itself
    s_bw = abs(lin.closed_loop(MOTOR, hc2(), 388.0).sensitivity(0.01))  # 0.01 rad/rad in either unit
    assert bw_point.get_ydata()[0] == pytest.approx(20 * math.log10(s_bw), rel=1e-12)
    # The crossing really is where the drawn |S| passes 0 dB (a check independent of the
    # metrics: brentq on the closed loop's own sensitivity).
    cl = lin.closed_loop(MOTOR, hc2(), 388.0)
    nu = scipy.optimize.brentq(lambda x: abs(cl.sensitivity(x)) - 1.0, 1e-3, 0.025, xtol=1e-14)
    assert float(lin.to_rad_per_rad(m["crossover_unity"], unit)) == pytest.approx(nu, rel=1e-9)
    assert "Paper fig. 5" in ax.get_title() and "[dB]" in ax.get_ylabel()


# --- colour scale of the stability maps ------------------------------------------------
@pytest.mark.parametrize("values", [[0.82, 0.9, 0.97, 1.0], [0.21, 0.7, 1.3, 2.6], [0.5, 1.0, 1.05]])
def test_rho_colour_scale_ticks_span_the_data_on_both_sides_of_one(values):
    cmap, norm, ticks, extend = plots.rho_colour_scale(values)
    assert 1.0 in ticks
    below = [t for t in ticks if t < 1.0]
    assert len(below) >= 2 and min(below) - min(values) < 0.25 * (1.0 - min(values))
    assert norm(1.0) == pytest.approx(1.0 if max(values) <= 1.0 + 1e-9 else 0.5)
    if max(values) > 1.0:
        assert max(ticks) > 1.0 and norm(min(max(values), 2.0)) == pytest.approx(1.0)
        assert extend == ("max" if max(values) > 2.0 else "neither")


def test_stability_map_and_ppr_colour_bars_have_ticks_below_one():
    frame = lin.stability_map(MOTOR, hc2(), [200.0, 500.0], [0.0, 1.0, 2.0], [4.0, 12.0],
                              ppr_values=[1, 4], label="Hc2")
    fig, axes = plots.stability_map_plot(frame, value="spectral_radius_per_rev")
    cbar_ax = fig.axes[-1]
    ticks = cbar_ax.get_yticks()
    lo = frame["spectral_radius_per_rev"].min()
    assert np.any((ticks < 1.0) & (ticks >= lo - 1e-12)) and np.any(np.isclose(ticks, 1.0))
    assert axes[-1, 0].get_xlabel() == "Kp [-]"
    ppr = pd.DataFrame([{"controller": n, "ppr": p, "speed_rad_s": w,
                         "spectral_radius": lin.spectral_radius(MOTOR, c, w, ppr=p)}
                        for n, c in (("Hc1", hc1()), ("Hc2", hc2())) for p in (1, 4) for w in SPEEDS])
    fig, _ = plots.stability_ppr_plot(ppr)
    ticks = fig.axes[-1].get_yticks()
    assert np.sum(ticks < 1.0) >= 2 and np.sum(ticks > 1.0) >= 2  # H_c1 at 200 rad/s: ρ = 2.1


# --- CPU load (paper §5) ---------------------------------------------------------------
def test_cpu_ratio_plot_has_units_and_bars_for_categories():
    sens = factor_sensitivity(388.0)
    fig = cpu_load._plot_sensitivity(sens, 5.0, 4.05)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == sens["factor"].nunique()
    for ax in axes:
        factor = ax.get_title()
        sub = sens[sens["factor"] == factor]
        assert "[" in ax.get_xlabel() and ax.get_xlabel().endswith("]"), factor
        categorical = not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                              for v in sub["value"])
        joined = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2
                  or (len(ln.get_xdata()) == 2 and ln.get_linestyle() == "-"
                      and ln.get_xdata()[0] != ln.get_xdata()[1] and ln.get_ydata()[0] != ln.get_ydata()[1])]
        if categorical:
            # One bar per category at its ratio; no line joins the categories.
            heights = sorted(p.get_height() for p in ax.patches)
            assert heights == pytest.approx(sorted(sub["ratio"]), rel=1e-12), factor
            assert not joined, factor
        else:
            assert len(ax.patches) == 0 and joined, factor
    ts = [ax for ax in axes if ax.get_title() == "baseline.Ts_s"][0]
    (line,) = [ln for ln in ts.get_lines() if len(ln.get_xdata()) > 2]
    np.testing.assert_allclose(line.get_xdata(), 1e3 * np.asarray(sens[sens["factor"] == "baseline.Ts_s"]["value"],
                                                                 dtype=float))  # in ms
    assert "[ms]" in ts.get_xlabel()


# --- figs 6-7: sheet entry and exit ----------------------------------------------------
def _sheets(first=20.0, ppm=80.0, length=150.0, speed=388.0):
    d = Disturbance.build(sheets=[dict(pages_per_min=ppm, torque_Nm=2e-3, nip_length_rad=length,
                                       entry_width_rad=6.3, exit_width_rad=6.3,
                                       first_sheet_rad=first)], speed_rad_s=speed)
    return d.sheets


def test_sheet_passages_follow_the_schedule_and_the_run_angle():
    speed = 388.0
    sheets = _sheets()
    pitch = speed * 60.0 / 80.0
    t = np.linspace(0.5, 3.0, 4001)
    e = 0.2 + 0.1 * np.sin(2 * np.pi * 1.3 * t)  # a position error of the size of figs 6-7
    entry, exit_ = compare.sheet_passages_s(sheets, t, e, speed)
    theta0, theta1 = speed * t[0] - e[0], speed * t[-1] - e[-1]
    j = np.arange(0, 10)
    a, b = 20.0 + j * pitch, 170.0 + j * pitch
    keep = (b >= theta0) & (a <= theta1)
    assert entry.size == exit_.size == int(keep.sum()) >= 3

    def time_at(angle):  # an independent inverse: brentq on θ(t) = ω t − e(t)
        if angle < theta0:
            return -np.inf
        if angle > theta1:
            return np.inf
        return scipy.optimize.brentq(lambda s: speed * s - (0.2 + 0.1 * np.sin(2 * np.pi * 1.3 * s)) - angle,
                                     t[0], t[-1], xtol=1e-13)

    # Linear interpolation of θ(t) between trace points 0.6 ms apart: the curvature of e
    # gives an angle error below 0.1·(2π·1.3)²·(0.6 ms)²/8 ≈ 3e-7 rad, i.e. < 1e-9 s.
    np.testing.assert_allclose(entry, [time_at(x) for x in a[keep]], atol=1e-8)
    np.testing.assert_allclose(exit_, [time_at(x) for x in b[keep]], atol=1e-8)
    assert np.all(np.diff(entry) > 0) and np.all(exit_ > entry)


def test_position_error_figure_marks_sheet_entry_and_exit():
    t = np.linspace(0.0, 1.5, 300)
    fig, ax = plots.position_error_plot(t, 0.1 * np.sin(5 * t), window_start_s=0.0)
    ax.set_xlim(0.0, 1.5)
    entry, exit_ = np.array([-0.2, 0.55, 1.3]), np.array([0.18, 0.94, 1.69])
    plots.mark_sheet_passages(ax, entry, exit_)
    vlines = [ln for ln in ax.get_lines() if isinstance(ln, matplotlib.lines.Line2D)
              and (ln.get_label().startswith("sheet") or ln.get_label().startswith("_"))
              and ln.get_color() in ("C2", "C4")]
    xs = sorted(float(ln.get_xdata()[0]) for ln in vlines)
    assert xs == pytest.approx([0.18, 0.55, 0.94, 1.3])  # only the edges inside the axis
    labels = [h.get_label() for h in ax.get_legend().legend_handles]
    assert "sheet entry (leading edge)" in labels and "sheet exit (trailing edge)" in labels
    assert "sheet in the nip" in labels and ax.get_xlim() == (0.0, 1.5)
    with pytest.raises(ValueError, match="pair up"):
        plots.mark_sheet_passages(ax, entry, exit_[:2])


# --- delay sweep (lecture 6.2) ---------------------------------------------------------
def test_delay_figures_have_a_millisecond_axis_and_the_limit_in_the_legend():
    T = 2 * np.pi / 388.0
    frame = pd.DataFrame({"speed_rad_s": 388.0, "pulse_period_s": T, "delay_fraction": [0.0, 0.5, 0.9],
                          "deviation_rad": [0.144, 0.150, 0.157], "status": 0,
                          "spectral_radius": [0.929, 0.931, 0.933]})
    limits = pd.DataFrame({"speed_rad_s": [388.0], "max_stable_delay_fraction": [7.63]})
    curve = pd.DataFrame({"speed_rad_s": 388.0, "delay_fraction": np.linspace(0, 10, 11),
                          "spectral_radius": np.linspace(0.929, 1.013, 11)})
    for fig in (delay_sweep._plot_deviation(frame, limits, 0.25), delay_sweep._plot_rho(curve, frame, limits)):
        ax = fig.axes[0]
        assert "Lecture §6.2" in ax.get_title()
        top = [a for a in ax.child_axes if "[ms]" in a.get_xlabel()]
        assert len(top) == 1 and f"{1e3 * T:.3g} ms" in top[0].get_xlabel()
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert "388 rad/s: ρ = 1 at τ/T = 7.63" in labels
