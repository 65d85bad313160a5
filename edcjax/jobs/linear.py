"""Experiment kind ``linear``: the spatial-domain linear analysis of the paper (eqs. 6–9,
figs 2, 3, 5) and its extensions (stability maps over gains and encoder resolution).

Config (every key optional except ``kind``; unknown keys are rejected)::

    kind = "linear"
    [motor]        # as for the spatial simulator: inertia_kgm2, torque_constant_Nm_per_A, ...
    [controller]   # type = "Hc1" | "Hc2" | "tf", kp, kd, num, den,
                   # error_time_unit_s, schedule_speed_unit_rad_s, sign
    [linear]
    speeds_rad_s = [200, 300, 400, 500]   # root-locus / table speeds ω_e
    sensitivity_speed_rad_s = 388         # fig. 5
    ppr = 1                               # Δθ = 2π/PPR of the tables, loci and sensitivity
    load_Nm = 0                           # d_e (moves u_e only; eq. 7 does not depend on it)
    freq_unit = "rad_per_rad"             # or "cycles_per_rad"
    probe_freq = 8.0e-3                   # |S| reported here, in freq_unit
    gain_range = [0.0, 30.0]              # root-locus gains K and the max-stable-gain search
    n_gains = 400
    kp_values = [...]                     # stability map grid (Hc1 and Hc2 families)
    kd_values = [...]
    ppr_values = [1, 2, 4, 12]

The paper comparison (tables, figs 2 and 3, claims) always uses H_c1 and H_c2 at the
paper's gains Kp = 1, Kd = 12, with the unit/sign convention of ``[controller]`` (the
defaults are the docs/modelling.md §3 reconstruction), beside the configured controller. The claims
table is evaluated at 1 PPR, as in the paper.

Timing (docs/timing.md §9): ``[controller.timing]`` is refused: this is the constant-delay
analysis; the random-delay (jump-linear) analysis of §8 is kind ``timing``'s.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ..config import FREQ_UNITS, ConfigError, refuse_unmodelled, validate_scenario_spec, validate_top_level
from ..output import atomic_write_text
from ..schema import Table, key, option, quantity
from ..schema import validate as validate_table
from .common import check_nonempty, check_positive_speeds

__all__ = ["DEFAULTS", "run", "validate"]

DEFAULTS = {
    "speeds_rad_s": [200.0, 300.0, 400.0, 500.0],
    "sensitivity_speed_rad_s": 388.0,
    "ppr": 1,
    "load_Nm": 0.0,
    "freq_unit": "rad_per_rad",
    "probe_freq": 8.0e-3,
    "gain_range": [0.0, 30.0],
    "n_gains": 400,
    "kp_values": [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0],
    "kd_values": [0.0, 2.0, 4.0, 8.0, 12.0, 16.0, 24.0, 32.0],
    "ppr_values": [1, 2, 4, 12],
}

PAPER_SPEEDS_RAD_S = (200.0, 300.0, 400.0, 500.0)
PAPER_SENSITIVITY_SPEED_RAD_S = 388.0
PAPER_PROBE_RAD_PER_RAD = 8.0e-3
PAPER_BANDWIDTH_RAD_PER_RAD = 0.01


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------
class LinearTable(Table):
    """``[linear]``: the speeds, gains and frequencies of the linear analysis (eqs. 6–9)."""

    speeds_rad_s: list[float] = option(
        default_factory=lambda: list(DEFAULTS["speeds_rad_s"]),
        description="root-locus and table speeds ω_e [rad/s]")
    sensitivity_speed_rad_s: float = quantity(
        DEFAULTS["sensitivity_speed_rad_s"], unit="rad/s", gt=0,
        description="speed of the sensitivity function (fig. 5)")
    ppr: int = quantity(DEFAULTS["ppr"], unit="pulses/rev", ge=1, le=100_000,
                        description="Δθ = 2π/PPR of the tables, loci and sensitivity")
    load_Nm: float = quantity(DEFAULTS["load_Nm"], unit="N·m",
                              description="d_e: moves u_e only (eq. 7 does not depend on it)")
    freq_unit: Literal[FREQ_UNITS] = option(  # type: ignore[valid-type]
        DEFAULTS["freq_unit"], description='"rad_per_rad" or "cycles_per_rad"')
    probe_freq: float = quantity(DEFAULTS["probe_freq"], unit="freq_unit", gt=0,
                                 description="|S| is reported at this spatial frequency")
    n_gains: int = quantity(DEFAULTS["n_gains"], unit="1", ge=10, le=100_000,
                            description="gains of the root locus")
    gain_range: list[float] = option(
        default_factory=lambda: list(DEFAULTS["gain_range"]),
        description="[lo, hi]: root-locus gains K and the max-stable-gain search")
    kp_values: list[float] = option(default_factory=lambda: list(DEFAULTS["kp_values"]),
                                    description="K_p grid of the stability map")
    kd_values: list[float] = option(default_factory=lambda: list(DEFAULTS["kd_values"]),
                                    description="K_d grid of the stability map")
    ppr_values: list[int] = option(default_factory=lambda: list(DEFAULTS["ppr_values"]),
                                   description="PPR values of the stability map")

    def check(self, prefix: str) -> None:
        check_positive_speeds(self.speeds_rad_s, prefix, "speeds_rad_s")
        gr = self.gain_range
        if len(gr) != 2 or not (0.0 <= gr[0] < gr[1]):
            raise ConfigError(key(prefix, "gain_range"), f"must be [lo, hi] with 0 <= lo < hi, got {gr}")
        for name in ("kp_values", "kd_values", "ppr_values"):
            check_nonempty(getattr(self, name), prefix, name)
        for v in self.ppr_values:
            if not 1 <= v <= 100_000:
                raise ConfigError(key(prefix, "ppr_values"), f"entries must be in [1, 100000], got {v}")


def _build_controller(ctrl: dict):
    from ..controllers import DiscreteTF, hc1, hc2

    conv = {k: ctrl[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign")}
    if ctrl["type"] == "Hc1":
        return hc1(ctrl["kp"], ctrl["kd"], **conv)
    if ctrl["type"] == "Hc2":
        return hc2(ctrl["kp"], ctrl["kd"], **conv)
    return DiscreteTF.from_polynomials(ctrl["num"], ctrl["den"], **conv)


def validate(config: dict) -> dict:
    """Check a ``kind = "linear"`` config; return it normalised (defaults filled).

    Raises :class:`ConfigError` (one line, naming the dotted key) on any problem.
    """
    title = validate_top_level(config, "linear", ("linear",), scenario_tables=("motor", "controller"),
                               seed=False, title_default=None)["title"]
    # The analysis is of the constant-delay loop (eq. 7); the random delays of an update's
    # timing are edcjax.linear's jump-linear analysis (docs/timing.md §8), run by kind timing.
    refuse_unmodelled(config, "linear", timing=("controller",))
    lcfg = validate_table(LinearTable, config.get("linear"), "linear").model_dump()
    speeds = lcfg["speeds_rad_s"]

    # Motor and controller tables: the spatial simulator's schema, so that one
    # [controller] table serves both kinds. The linear analysis linearises around u_e,
    # so a feed-forward gain has no effect here and is refused rather than ignored.
    ctrl_table = config.get("controller")
    if isinstance(ctrl_table, dict) and "feedforward_gain_V_s_per_rad" in ctrl_table:
        raise ConfigError("controller.feedforward_gain_V_s_per_rad",
                          "not used by the linear analysis (eq. 7 linearises around u_e of eq. 6)")
    spec = validate_scenario_spec({
        "motor": config.get("motor"),
        "controller": ctrl_table,
        "reference": {"speed_rad_s": speeds[0]},
    })
    ctrl = spec["controller"]
    if ctrl["type"] == "tf" and all(v == 0 for v in ctrl["num"]):
        raise ConfigError("controller.num", "all coefficients are zero: there is no controller to analyse")
    # The controller itself is built (and its coefficients checked at every speed) at the
    # start of run(): that needs JAX, and validation answers without it. The checks above
    # (causal, non-zero) are what could fail for a validated [controller] table.
    out = {"kind": "linear", "motor": spec["motor"], "controller": ctrl, "linear": lcfg}
    if title is not None:
        out["title"] = title
    return out


# --------------------------------------------------------------------------------------
# run
# --------------------------------------------------------------------------------------
def _fmt_poles(p: np.ndarray) -> str:
    p = p[np.lexsort((p.imag, -np.abs(p)))]
    return "; ".join(f"{z.real:.5f}{z.imag:+.5f}j" for z in p)


def _describe(ctrl: dict) -> str:
    if ctrl["type"] == "tf":
        return f"tf num={ctrl['num']} den={ctrl['den']}"
    return f"{ctrl['type']} Kp={ctrl['kp']:g} Kd={ctrl['kd']:g}"


def run(cfg: dict, out, *, fast: bool = False) -> None:
    """Run the linear analysis and write its tables, figures and claims through ``out``."""
    import pandas as pd

    from .. import linear as lin
    from .. import plots
    from ..controllers import hc1, hc2
    from ..motor import MotorParams

    L = cfg["linear"]
    motor = MotorParams(**cfg["motor"])
    cc = cfg["controller"]
    conv = {k: cc[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign")}
    try:
        configured = _build_controller(cc)
        for w in sorted(set(L["speeds_rad_s"]) | {L["sensitivity_speed_rad_s"]}):
            lin.controller_coefficients(configured, w)
    except ValueError as exc:  # before any analysis: the CLI prints it as a config error
        raise ConfigError("controller", str(exc).splitlines()[0]) from None
    cname = f"configured: {_describe(cc)}"
    controllers = {"Hc1": hc1(**conv), "Hc2": hc2(**conv), cname: configured}
    ppr = L["ppr"]
    unit = L["freq_unit"]
    n_gains = 80 if fast else L["n_gains"]
    n_scan = 150 if fast else 400
    gains = lin.gain_grid(L["gain_range"], n_gains)
    speeds = sorted(set(L["speeds_rad_s"]) | {L["sensitivity_speed_rad_s"]})

    out.text(
        "## Spatial-domain linear analysis (eqs. 6–9)\n\n"
        f"Plant: eq. (7) at d_e = {L['load_Nm']:g} N·m, discretised exactly (ZOH) over "
        f"Δθ = 2π/{ppr} rad. Controller convention: e = −Δt / {conv['error_time_unit_s']:g} s, "
        f"Δu = {conv['sign']:+g} · K · H(ẑ) e, H_c2 scheduled on ω_e / "
        f"{conv['schedule_speed_unit_rad_s']:g} rad/s (docs/modelling.md §3 reconstruction by default). "
        "The paper controllers are H_c1 and H_c2 at Kp = 1, Kd = 12."
    )

    # --- closed loop at gain 1, and the largest stable gain ---------------------------
    rows, pole_rows = [], []
    for name, ctrl in controllers.items():
        for w in speeds:
            cl = lin.closed_loop(motor, ctrl, w, ppr=ppr, load_Nm=L["load_Nm"])
            kmax = lin.max_stable_gain(motor, ctrl, w, ppr=ppr, gain_range=L["gain_range"],
                                       n_scan=n_scan)
            rows.append({
                "controller": name, "speed_rad_s": w, "ppr": ppr,
                "spectral_radius": cl.spectral_radius, "stable": cl.stable,
                "max_stable_gain": kmax,
                "b": " ".join(f"{v:.6g}" for v in cl.b), "a": " ".join(f"{v:.6g}" for v in cl.a),
                "poles": _fmt_poles(cl.poles),
            })
            for i, p in enumerate(cl.poles):
                pole_rows.append({"controller": name, "speed_rad_s": w, "ppr": ppr, "index": i,
                                  "real": p.real, "imag": p.imag, "abs": abs(p)})
    cl_frame = pd.DataFrame(rows)
    out.table("closed_loop", cl_frame,
              "Closed loop at gain 1 per speed and controller: spectral radius ρ (stable iff "
              "ρ < 1), the largest stable gain multiplier K (upper end of the stable interval "
              f"starting at K = 0⁺, searched in {L['gain_range']}; inf: stable over the whole "
              "range; nan: not stable at small K), H's coefficients (powers of ẑ⁻¹) and poles.")
    out.table("closed_loop_poles", pd.DataFrame(pole_rows), "Closed-loop poles at gain 1 (ẑ-plane).")
    wide = {"speed_rad_s": speeds}
    for name in controllers:
        sub = cl_frame[cl_frame["controller"] == name].set_index("speed_rad_s")
        short = "configured" if name == cname else name
        wide[f"{short}_rho"] = sub.loc[speeds, "spectral_radius"].to_numpy()
        wide[f"{short}_max_stable_gain"] = sub.loc[speeds, "max_stable_gain"].to_numpy()
    out.table("spectral_radius_max_gain", pd.DataFrame(wide),
              "Spectral radius at gain 1 and largest stable gain (the docs/modelling.md §3 table; "
              f"configured = {_describe(cc)}).", floatfmt=".4g")
    for r in rows:
        short = "configured" if r["controller"] == cname else r["controller"]
        out.value(f"spectral_radius.{short}.{r['speed_rad_s']:g}rad_s", r["spectral_radius"])
        out.value(f"max_stable_gain.{short}.{r['speed_rad_s']:g}rad_s", r["max_stable_gain"])

    # --- root loci (figs 2, 3) ---------------------------------------------------------
    locus_frames = []
    fig_names = {"Hc1": ("root_locus_hc1", "Paper fig. 2"), "Hc2": ("root_locus_hc2", "Paper fig. 3"),
                 cname: ("root_locus_configured", "Configured controller (not a paper figure)")}
    for name, ctrl in controllers.items():
        rl = _root_locus_refined(motor, ctrl, L["speeds_rad_s"], gains, ppr=ppr, label=name)
        locus_frames.append(rl.to_pandas())
        fname, ref = fig_names[name]
        what = f"{name} (Kp = 1, Kd = 12)" if name in ("Hc1", "Hc2") else _describe(cc)
        fig, _ = plots.root_locus_plot(
            rl, title=f"{ref}: root locus of {what} × K, K ∈ [{gains[0]:g}, {gains[-1]:g}], "
                      f"PPR = {ppr}")
        out.figure(fname, fig, f"{ref}: root locus of {name} — closed-loop poles in the ẑ-plane "
                   f"for K ∈ [{gains[0]:g}, {gains[-1]:g}] times the controller, 'x' at "
                   f"K = {gains[0]:g}, '+' at K = 1; PPR = {ppr}. The window takes in the unit "
                   "circle and every branch off the real axis; real-axis branches running "
                   "further are clipped, and the note in the corner gives their end at the "
                   "largest K. Where the K = 1 poles crowd, an inset zooms on them.")
    # Through the shared table writer (linked, not inlined: it is long), so that the link is
    # right in a paper run too, where a section's own root is sections/NAME/.
    out.table("root_locus_data", pd.concat(locus_frames, ignore_index=True),
              "Root-locus data: every gain of every tracked branch.", inline=False)

    # --- sensitivity (figs 4, 5) -------------------------------------------------------
    ws = L["sensitivity_speed_rad_s"]
    sens_ctrls = {"Hc2": controllers["Hc2"]}
    b2, a2 = lin.controller_coefficients(controllers["Hc2"], ws)
    bc, ac = lin.controller_coefficients(configured, ws)
    if not (b2.shape == bc.shape and a2.shape == ac.shape and np.allclose(b2, bc) and np.allclose(a2, ac)):
        sens_ctrls[cname] = configured
    n_freq = 4000 if fast else 20000
    srows, responses = [], []
    for name, ctrl in sens_ctrls.items():
        for u in lin.FREQ_UNITS:
            probe = L["probe_freq"] if u == unit else float(
                lin.from_rad_per_rad(lin.to_rad_per_rad(L["probe_freq"], unit), u))
            m = lin.sensitivity_metrics(motor, ctrl, ws, ppr=ppr, freq_unit=u, probe_freq=probe,
                                        n=n_freq)
            srows.append({"controller": name, **m})
        responses.append(lin.sensitivity_response(motor, ctrl, ws, ppr=ppr, freq_unit=unit,
                                                  n=2000, label=f"{name}, ω_e = {ws:g} rad/s"))
    sframe = pd.DataFrame(srows)
    out.table("sensitivity", sframe,
              f"Sensitivity S = Δu_d/Δd at ω_e = {ws:g} rad/s in both frequency units: first "
              "frequency where |S| rises through 1 and through −3 dB, |S| at the probe "
              f"frequency ({L['probe_freq']:g} {unit}, converted), and the peak up to the "
              "spatial Nyquist frequency π/Δθ.")
    fig, m2, paper_bw = _sensitivity_figure(responses, srows, unit, ws, ppr, motor, controllers["Hc2"])
    out.figure("sensitivity", fig, f"Paper fig. 5: Bode magnitude of S = Δu_d/Δd at "
               f"ω_e = {ws:g} rad/s, PPR = {ppr}, against spatial frequency in {unit}. Markers "
               f"(H_c2): the computed |S| = 1 crossing ({m2['crossover_unity']:.4g} {unit}), the "
               f"main disturbance component ({m2['probe_freq']:g} {unit}, |S| = "
               f"{m2['magnitude_at_probe']:.3f}) and the paper's bandwidth 0.01 rad⁻¹ "
               f"({paper_bw:.4g} {unit}).")
    atomic_write_text(out.root / "tables" / "sensitivity_response.csv",
                      pd.concat([r.to_pandas().assign(controller=r.label) for r in responses])
                      .to_csv(index=False))
    for r in srows:
        if r["freq_unit"] != unit:
            continue
        short = "configured" if r["controller"] == cname else r["controller"]
        for k in ("crossover_unity", "crossover_minus3dB", "magnitude_at_probe", "peak_magnitude",
                  "peak_freq"):
            out.value(f"sensitivity.{short}.{k}", r[k])
    out.value("sensitivity.freq_unit", unit)

    # --- stability maps ----------------------------------------------------------------
    maps = []
    for fam_name, fam in (("Hc1", controllers["Hc1"]), ("Hc2", controllers["Hc2"])):
        frame = lin.stability_map(motor, fam, L["speeds_rad_s"], L["kp_values"], L["kd_values"],
                                  ppr_values=L["ppr_values"], label=fam_name)
        maps.append(frame)
        fig, _ = plots.stability_map_plot(
            frame, value="spectral_radius_per_rev",
            title=f"Extension (not in the paper): decay per revolution ρ^PPR of the {fam_name} "
                  "family over (Kp, Kd)")
        out.figure(f"stability_map_{fam_name.lower()}", fig,
                   f"Closed-loop decay per revolution ρ^PPR of the {fam_name} family over "
                   "(Kp, Kd), one panel per PPR (rows) and ω_e (columns), the same H per pulse; "
                   "×: unstable or marginal (ρ ≥ 1; Kp = 0 keeps the pole at ẑ = 1).")
    smap = pd.concat(maps, ignore_index=True)
    out.table("stability_map_data", smap, "Stability map: every (Kp, Kd, PPR, ω_e) grid point.", inline=False)
    summ = (smap.groupby(["controller", "ppr", "speed_rad_s"])
            .agg(n_points=("stable", "size"), n_stable=("stable", "sum"),
                 min_spectral_radius=("spectral_radius", "min"),
                 min_spectral_radius_per_rev=("spectral_radius_per_rev", "min"))
            .reset_index())
    best = smap.loc[smap.groupby(["controller", "ppr", "speed_rad_s"])["spectral_radius"].idxmin()]
    summ["kp_at_min"] = best["kp"].to_numpy()
    summ["kd_at_min"] = best["kd"].to_numpy()
    out.table("stability_map", summ,
              f"Stability map summary over Kp ∈ {L['kp_values']}, Kd ∈ {L['kd_values']}: number "
              "of stable grid points and the smallest spectral radius with its gains "
              "(the full grid: table `stability_map_data`).")
    ppr_rows = []
    for name, ctrl in controllers.items():
        for p in L["ppr_values"]:
            for w in L["speeds_rad_s"]:
                r = lin.spectral_radius(motor, ctrl, w, ppr=p)
                ppr_rows.append({"controller": name, "ppr": p, "speed_rad_s": w,
                                 "spectral_radius": r, "spectral_radius_per_rev": r ** p,
                                 "stable": r < 1.0})
    pframe = pd.DataFrame(ppr_rows)
    out.table("stability_ppr", pframe,
              "Spectral radius at gain 1 against encoder resolution (the same H per pulse, "
              "Δθ = 2π/PPR); ρ^PPR is the decay per revolution.")
    fig, _ = plots.stability_ppr_plot(
        pframe, title="Extension (not in the paper): spectral radius at gain 1 against encoder "
                      "resolution (the same H per pulse)")
    out.figure("stability_ppr", fig, "Spectral radius at gain 1 over (ω_e, PPR) per controller.")

    # --- claims ------------------------------------------------------------------------
    claims = _claims(motor, controllers["Hc1"], controllers["Hc2"], n_freq=n_freq)
    out.table("claims", pd.DataFrame(claims),
              "Each paper claim beside the value reproduced here (H_c1/H_c2 at Kp = 1, Kd = 12, "
              "1 PPR, the [controller] convention; docs/modelling.md §3 rows are our own reconstruction).")
    out.value("claims.n_agree", sum(c["verdict"].startswith("agrees") for c in claims))
    out.value("claims.n_total", len(claims))


def _sensitivity_figure(responses, srows: list[dict], unit: str, speed_rad_s: float, ppr: int,
                        motor, hc2_controller):
    """Fig. 5 with its markers: the |S| = 1 crossing and |S| at the probe (the main
    disturbance component) from the H_c2 row of ``srows``
    (:func:`edcjax.linear.sensitivity_metrics` in ``unit``), and |S| of H_c2 at the
    paper's bandwidth 0.01 rad⁻¹ converted to ``unit``. Returns (fig, that row, the
    bandwidth in ``unit``)."""
    from .. import linear as lin
    from .. import plots

    m2 = next(r for r in srows if r["controller"] == "Hc2" and r["freq_unit"] == unit)
    paper_bw = float(lin.from_rad_per_rad(PAPER_BANDWIDTH_RAD_PER_RAD, unit))
    s_bw = float(lin.sensitivity_response(motor, hc2_controller, speed_rad_s, ppr=ppr, freq=[paper_bw],
                                          freq_unit=unit).magnitude[0])
    fig, _ = plots.sensitivity_plot(
        responses, crossover=m2["crossover_unity"],
        probe=(m2["probe_freq"], m2["magnitude_at_probe"]), paper_bandwidth=(paper_bw, s_bw),
        freq_axis_label=lin.freq_axis_label(unit),
        title=f"Paper fig. 5: sensitivity S = Δu_d/Δd of H_c2 (Kp = 1, Kd = 12) at "
              f"ω_e = {speed_rad_s:g} rad/s, PPR = {ppr}")
    return fig, m2, paper_bw


def _root_locus_refined(motor, ctrl, speeds, gains, *, ppr: int, label: str,
                        n_insert: int = 12, passes: int = 3):
    """:func:`edcjax.linear.root_locus` on ``gains`` plus extra gains where a branch meets
    or leaves the real axis.

    A conjugate pair meets the real axis at a double pole, where the poles move like
    √(K − K_b): between two grid gains the branch jumps, and the figure would show the
    break-in point (e.g. Re ẑ ≈ −2.3 for H_c1 at 200 rad/s) as a gap. Each pass inserts
    ``n_insert`` gains into every grid interval in which some branch changes between real
    and complex, shrinking that interval ``n_insert + 1`` times.
    """
    from .. import linear as lin

    g = np.asarray(gains, dtype=float)
    for _ in range(passes):
        rl = lin.root_locus(motor, ctrl, speeds, g, ppr=ppr, label=label)
        tol = 1e-9 * max(1.0, float(np.max(np.abs(rl.poles[:, :2]))))
        real = np.abs(rl.poles.imag) <= tol                    # (speeds, gains, poles)
        change = np.any(real[:, 1:] != real[:, :-1], axis=(0, 2))  # per grid interval
        idx = np.nonzero(change)[0]
        if idx.size == 0:
            return rl
        extra = [np.linspace(g[i], g[i + 1], n_insert + 2)[1:-1] for i in idx]
        g = np.unique(np.concatenate([g, *extra]))
    return lin.root_locus(motor, ctrl, speeds, g, ppr=ppr, label=label)


def _claims(motor, c1, c2, *, n_freq: int) -> list[dict]:
    from .. import linear as lin

    r1 = {w: lin.spectral_radius(motor, c1, w) for w in PAPER_SPEEDS_RAD_S}
    dense = np.linspace(200.0, 500.0, 61)
    r2 = np.array([lin.spectral_radius(motor, c2, w) for w in dense])
    ws = PAPER_SENSITIVITY_SPEED_RAD_S
    m_rad = lin.sensitivity_metrics(motor, c2, ws, freq_unit="rad_per_rad",
                                    probe_freq=PAPER_PROBE_RAD_PER_RAD, n=n_freq)
    m_cyc = lin.sensitivity_metrics(motor, c2, ws, freq_unit="cycles_per_rad",
                                    probe_freq=PAPER_PROBE_RAD_PER_RAD, n=n_freq)
    cl = lin.closed_loop(motor, c2, ws)
    s_bw_rad = float(np.abs(cl.sensitivity(PAPER_BANDWIDTH_RAD_PER_RAD)))
    s_bw_cyc = float(np.abs(cl.sensitivity(2 * math.pi * PAPER_BANDWIDTH_RAD_PER_RAD)))
    kff = float(motor.feedforward_gain_V_s_per_rad)
    others_unstable = [w for w in PAPER_SPEEDS_RAD_S[1:] if r1[w] >= 1]
    claims = [
        {
            "source": "paper §3.2",
            "claim": "K_ff = k + BR/k = 0.029 V·s/rad",
            "paper": "0.029",
            "reproduced": f"{kff:.6f}",
            "verdict": "agrees" if round(kff, 3) == 0.029 else "disagrees",
        },
        {
            "source": "paper fig. 2",
            "claim": "H_c1 (Kp=1, Kd=12) unstable at 200 rad/s at gain 1",
            "paper": "unstable",
            "reproduced": f"ρ = {r1[200.0]:.4f}",
            "verdict": "agrees" if r1[200.0] >= 1 else "disagrees: stable",
        },
        {
            "source": "paper fig. 2",
            "claim": "H_c1: only 200 rad/s named unstable (300, 400, 500 rad/s implied stable)",
            "paper": "stable at 300, 400, 500",
            "reproduced": ", ".join(f"ρ({w:g}) = {r1[w]:.4f}" for w in PAPER_SPEEDS_RAD_S[1:]),
            "verdict": "agrees" if not others_unstable else
            "disagrees: also unstable at " + ", ".join(f"{w:g}" for w in others_unstable)
            + " rad/s under our reconstruction",
        },
        {
            "source": "paper fig. 3",
            "claim": "H_c2 (Kp=1, Kd=12) stable over 200–500 rad/s",
            "paper": "stable",
            "reproduced": f"max ρ over 61 speeds in [200, 500] = {r2.max():.4f} "
                          f"(at {dense[int(np.argmax(r2))]:g} rad/s)",
            "verdict": "agrees" if r2.max() < 1 else "disagrees",
        },
        {
            "source": "paper §3.1, fig. 5",
            "claim": "the main disturbance at 8.0e-3 rad⁻¹ is attenuated (|S| < 1) at 388 rad/s",
            "paper": "attenuated",
            "reproduced": f"|S| = {m_rad['magnitude_at_probe']:.4f} reading rad⁻¹ as rad/rad; "
                          f"|S| = {m_cyc['magnitude_at_probe']:.4f} reading it as cycles/rad",
            "verdict": ("agrees (rad/rad reading)" if m_rad["magnitude_at_probe"] < 1 else
                        "disagrees (rad/rad reading)")
            + ("; also under cycles/rad" if m_cyc["magnitude_at_probe"] < 1 else
               "; not under the cycles/rad reading"),
        },
        {
            "source": "paper fig. 5",
            "claim": "spatial frequencies up to 0.01 rad⁻¹ are attenuated (bandwidth)",
            "paper": "|S| < 1 up to 0.01",
            "reproduced": f"|S| = 1 at {m_rad['crossover_unity']:.4g} rad/rad "
                          f"(−3 dB at {m_rad['crossover_minus3dB']:.4g}; |S(0.01)| = {s_bw_rad:.3f}); "
                          f"in cycles/rad |S| = 1 at {m_cyc['crossover_unity']:.4g} "
                          f"(|S(0.01 cycles/rad)| = {s_bw_cyc:.3f})",
            "verdict": (
                "agrees in kind (rad/rad): attenuated at 0.01, but the |S| = 1 crossing is "
                f"{m_rad['crossover_unity'] / PAPER_BANDWIDTH_RAD_PER_RAD:.2g}× the paper's 0.01"
                if s_bw_rad < 1 else "disagrees (rad/rad reading)"
            ),
        },
        {
            "source": "docs/modelling.md §3",
            "claim": "rad/rad reading: |S| < 1 up to ≈ 0.019, |S(8e-3)| = 0.30, peak ≈ 1.23",
            "paper": "(not stated in the paper)",
            "reproduced": f"{m_rad['crossover_unity']:.4f}, {m_rad['magnitude_at_probe']:.3f}, "
                          f"peak {m_rad['peak_magnitude']:.3f} at {m_rad['peak_freq']:.4f} rad/rad",
            "verdict": "agrees" if (abs(m_rad["crossover_unity"] - 0.019) < 0.0005
                                    and abs(m_rad["magnitude_at_probe"] - 0.30) < 0.005
                                    and abs(m_rad["peak_magnitude"] - 1.23) < 0.005) else "disagrees",
        },
    ]
    return claims
