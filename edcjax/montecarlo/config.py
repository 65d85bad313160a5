"""The ``[montecarlo]`` schema: validation of the table, and the constants it is checked against.

:func:`validate_config` turns a raw table into the normalised, JSON-able config every
other module of the package reads; :func:`windows` converts its seconds into pulses and
samples; :func:`frequency_grid`, :func:`psd_Nm2_per_rad_per_rad` and
:func:`spectrum_amplitudes_Nm` realise its random spectrum as sinusoids.

Why a module of its own: it is pure Python and numpy, no JAX, so the CLI validates a
config (and answers a bad one in well under a second) before anything heavy is imported
or compiled (tests/test_config_errors.py runs the CLI under an import hook that refuses
JAX). Every public name here is also ``edcjax.montecarlo.<name>``.
"""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np

from ..config import EDGE_SHAPES, MIN_SAMPLE_PERIOD_S, Checker, ConfigError, check_top_level

__all__ = [
    "CONTROLLERS", "DISTRIBUTIONS", "FAST_LIMITS", "LANE_PAD", "MAX_SCENARIOS", "MAX_SPEED_RAD_S",
    "MIN_SAMPLE_PERIOD_S", "MOTOR_KEYS", "NOMINAL_MOTOR", "QUANTILE_SENTINEL",
    "SLOT_ERROR_TRUNCATE_SIGMA", "SPECTRUM_SHAPES", "SPEC_DEVIATION_RAD", "frequency_grid",
    "psd_Nm2_per_rad_per_rad", "spectrum_amplitudes_Nm", "validate_config", "validate_space",
    "windows",
]

CONTROLLERS = ("Hc2", "Hc1", "baseline")
"""Controller names: the event-driven H_c2 (eq. 9) and H_c1 (eq. 8), and the observer-based
time-driven baseline (:mod:`edcjax.observer`, :mod:`edcjax.timedriven`)."""

MAX_SCENARIOS = 2**32
"""Scenario ids are uint32 (the data type of ``jax.random.fold_in``)."""

LANE_PAD = 16
"""Chunks are padded to a multiple of ``LANE_PAD`` scenarios per device (see module doc)."""

QUANTILE_SENTINEL = math.nan
"""Deviation quantiles (and means) of a group without any valid scenario (all failed):
null — NaN in pandas, null in Parquet and JSON, an empty field in CSV, ``null`` in Markdown.
(Formerly +inf, which read as a real, if unbounded, deviation.)"""

MAX_SPEED_RAD_S = 1.0e5
"""Upper bound on every speed of the space [rad/s] (≈ 955,000 rpm: beyond any motor the
model describes; the paper runs at 200–500 rad/s)."""

SPEC_DEVIATION_RAD = 0.25  # paper, section 2
FAST_LIMITS = {"n_scenarios": 48, "chunk_size": 16, "worst_k": 2, "settle_s": 0.5, "print_s": 0.8}
"""``fast`` (CI) caps: scenarios, chunk size, worst-k traces, window lengths [s]."""

DISTRIBUTIONS = ("fixed", "uniform", "loguniform", "normal", "grid", "choice")
MOTOR_KEYS = ("inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "damping_Nms_per_rad")
NOMINAL_MOTOR = {"inertia_kgm2": 1.83e-4, "torque_constant_Nm_per_A": 0.028,
                 "resistance_ohm": 1.0, "damping_Nms_per_rad": 3.0e-5}
SPECTRUM_SHAPES = ("band", "peak", "power_law", "table", "measured")
TABLE_SHAPES = ("table", "measured")
"""Spectrum components given as a PSD table (ν_k, S_k), linearly interpolated and 0 outside:
inline (``table``) or the Welch estimate of a measured CSV (``measured``, :mod:`edcjax.measured`)."""

# Keys that do not change a single per-scenario row: excluded from the sweep hash, so a
# sweep can be resumed with another progress setting or re-aggregated with another spec.
_NOT_HASHED = ("resume", "rerun_id", "worst_k", "progress", "spec_deviation_rad",
               "speed_bin_edges_rad_s", "n_speed_bins")


# =========================================================================== validation
def _rv(c: Checker, name: str, default: Any, *, gt: float | None = None,
        ge: float | None = None) -> dict:
    """A scalar random variable: a number, or a table ``{distribution = ..., ...}``.

    Forms (units are those of the parameter's name):

    - ``x = 1.0``: fixed;
    - ``{distribution = "uniform", min, max}`` and ``{distribution = "loguniform", min, max}``;
    - ``{distribution = "normal", mean, std, truncate_sigma = 3}`` (truncated at ±t σ);
    - ``{distribution = "grid", values = [...]}``: scenario i takes ``values[i % len]``;
    - ``{distribution = "choice", values = [...]}``: a uniform random choice.

    ``gt``/``ge`` bound the whole support (checked here, so no draw can leave it).
    """
    key = c.key(name)
    raw = c.raw(name, default)
    if isinstance(raw, bool) or raw is None:
        raise ConfigError(key, f"must be a number or a distribution table, got {raw!r}")
    if isinstance(raw, (int, float)):
        raw = {"distribution": "fixed", "value": raw}
    if not isinstance(raw, dict):
        raise ConfigError(key, f"must be a number or a distribution table, got {raw!r}")
    t = Checker(raw, key)
    dist = t.str("distribution", required=True, choices=DISTRIBUTIONS)
    out: dict[str, Any] = {"distribution": dist}
    if dist == "fixed":
        out["value"] = t.float("value", required=True)
        lo = hi = out["value"]
    elif dist in ("uniform", "loguniform"):
        lo = t.float("min", required=True)
        hi = t.float("max", required=True)
        if not lo < hi:
            raise ConfigError(t.key("min"), f"empty range: min = {lo:g} must be < max = {hi:g}")
        if dist == "loguniform" and not lo > 0:
            raise ConfigError(t.key("min"), f"loguniform needs min > 0, got {lo:g}")
        out.update(min=lo, max=hi)
    elif dist == "normal":
        mean = t.float("mean", required=True)
        std = t.float("std", required=True, ge=0)
        trunc = t.float("truncate_sigma", 3.0, gt=0, le=10)
        out.update(mean=mean, std=std, truncate_sigma=trunc)
        lo, hi = mean - trunc * std, mean + trunc * std
    else:
        values = t.floats("values", required=True)
        out["values"] = values
        lo, hi = min(values), max(values)
    t.reject_unknown()
    what = "the support" if dist != "fixed" else "the value"
    if gt is not None and not lo > gt:
        raise ConfigError(key, f"{what} must be > {gt:g}, but it reaches {lo:g}")
    if ge is not None and not lo >= ge:
        raise ConfigError(key, f"{what} must be >= {ge:g}, but it reaches {lo:g}")
    out["support"] = [lo, hi]
    return out


def _tolerance(c: Checker, name: str, nominal: float, positive: bool) -> dict:
    """``name = {distribution = "uniform" | "normal", pct = x}`` (or ``abs = x``).

    Uniform: plant = nominal + U(−δ, δ); normal: plant = nominal + δ · N(0, 1) truncated at
    ±``truncate_sigma`` (3); δ = pct/100 · nominal or δ = abs (in the parameter's unit).
    """
    key = c.key(name)
    raw = c.raw(name, None)
    if raw is None:
        return {"distribution": "fixed", "abs": 0.0, "truncate_sigma": 3.0}
    if not isinstance(raw, dict):
        raise ConfigError(key, f"must be a table {{distribution = ..., pct = ...}}, got {raw!r}")
    t = Checker(raw, key)
    dist = t.str("distribution", "uniform", choices=("uniform", "normal"))
    if t.has("pct") == t.has("abs"):
        raise ConfigError(t.key("pct"), "give exactly one of pct (percent of nominal) or abs")
    if t.has("pct"):
        pct = t.float("pct", ge=0)
        delta = pct / 100.0 * nominal
    else:
        delta = t.float("abs", ge=0)
    trunc = t.float("truncate_sigma", 3.0, gt=0, le=10)
    t.reject_unknown()
    reach = delta * (trunc if dist == "normal" else 1.0)
    lowest = nominal - reach
    if positive and not lowest > 0:
        raise ConfigError(key, f"the plant value can reach {lowest:g}; it must stay > 0")
    if not positive and not lowest >= 0:
        raise ConfigError(key, f"the plant value can reach {lowest:g}; it must stay >= 0")
    return {"distribution": dist, "abs": delta, "truncate_sigma": trunc}


def _psd_integral(comp: dict, lo: float, hi: float) -> float:
    """∫_lo^hi s(ν) dν of a component's unnormalised shape s (lo ≥ 0; may be inf)."""
    shape = comp["shape"]
    if shape in TABLE_SHAPES:  # the piecewise-linear table, exactly (trapezoids)
        f, p = np.asarray(comp["freq_rad_per_rad"]), np.asarray(comp["psd_Nm2_per_rad_per_rad"])
        a, b = max(lo, float(f[0])), min(hi, float(f[-1]))
        if not b > a:
            return 0.0
        x = np.concatenate([[a], f[(f > a) & (f < b)], [b]])
        return float(np.trapezoid(np.interp(x, f, p), x))
    if shape == "band":
        a, b = comp["center_rad_per_rad"] - comp["half_width_rad_per_rad"], (
            comp["center_rad_per_rad"] + comp["half_width_rad_per_rad"])
        return max(0.0, min(b, hi) - max(a, lo))
    if shape == "peak":
        c, s = comp["center_rad_per_rad"], comp["width_rad_per_rad"]
        cdf = lambda x: 0.5 * math.erf((x - c) / (s * math.sqrt(2.0)))
        top = 0.5 if math.isinf(hi) else cdf(hi)
        return s * math.sqrt(2.0 * math.pi) * (top - cdf(max(lo, 0.0)))
    a, b = max(lo, comp["freq_lo_rad_per_rad"]), min(hi, comp["freq_hi_rad_per_rad"])
    if not b > a:
        return 0.0
    alpha = comp["exponent"]
    if alpha == 1.0:
        return math.log(b / a) if a > 0 else math.inf
    if a == 0.0 and alpha > 1.0:
        return math.inf
    return (b ** (1.0 - alpha) - a ** (1.0 - alpha)) / (1.0 - alpha)


def _psd_shape(comp: dict, nu: np.ndarray) -> np.ndarray:
    shape = comp["shape"]
    if shape in TABLE_SHAPES:
        return np.interp(nu, comp["freq_rad_per_rad"], comp["psd_Nm2_per_rad_per_rad"], left=0.0, right=0.0)
    if shape == "band":
        c, w = comp["center_rad_per_rad"], comp["half_width_rad_per_rad"]
        return ((nu >= c - w) & (nu <= c + w)).astype(float)
    if shape == "peak":
        c, s = comp["center_rad_per_rad"], comp["width_rad_per_rad"]
        return np.exp(-0.5 * ((nu - c) / s) ** 2)
    lo, hi = comp["freq_lo_rad_per_rad"], comp["freq_hi_rad_per_rad"]
    inside = (nu >= lo) & (nu <= hi) & (nu > 0)
    return np.where(inside, np.power(np.where(nu > 0, nu, 1.0), -comp["exponent"]), 0.0)


def frequency_grid(spectrum: dict) -> tuple[np.ndarray, np.ndarray]:
    """(ν_i, Δν_i) [rad/rad] of the spectrum's sinusoids: midpoints of n equal cells
    (``grid = "linear"``) or of n log-equal cells (``"log"``) over [freq_min, freq_max]."""
    n, lo, hi = spectrum["n_sines"], spectrum["freq_min_rad_per_rad"], spectrum["freq_max_rad_per_rad"]
    if spectrum["grid"] == "linear":
        edges = np.linspace(lo, hi, n + 1)
        return 0.5 * (edges[1:] + edges[:-1]), np.diff(edges)
    edges = np.geomspace(lo, hi, n + 1)
    return np.sqrt(edges[1:] * edges[:-1]), np.diff(edges)


def psd_Nm2_per_rad_per_rad(spectrum: dict, nu) -> np.ndarray:
    """The one-sided PSD S(ν) [N²·m² per rad/rad] of the spectrum at ν (sum of components).

    Component j contributes S_j(ν) = rms_j² · s_j(ν) / ∫₀^∞ s_j, so ∫ S_j dν = rms_j².
    """
    nu = np.asarray(nu, dtype=float)
    total = np.zeros_like(nu)
    for comp in spectrum["components"]:
        total = total + comp["rms_Nm"] ** 2 * _psd_shape(comp, nu) / comp["shape_integral"]
    return total


def spectrum_amplitudes_Nm(spectrum: dict) -> tuple[np.ndarray, np.ndarray]:
    """(ν_i, a_i): the sinusoids realising the PSD, a_i = sqrt(2 S(ν_i) Δν_i)."""
    nu, dnu = frequency_grid(spectrum)
    return nu, np.sqrt(2.0 * psd_Nm2_per_rad_per_rad(spectrum, nu) * dnu)


def _validate_spectrum(c: Checker, name: str) -> dict | None:
    raw = c.raw(name, None)
    if raw is None:
        return None
    t = Checker(raw, c.key(name))
    out = {
        "n_sines": t.int("n_sines", 32, ge=1, le=4096),
        "freq_min_rad_per_rad": t.float("freq_min_rad_per_rad", 1.0e-3, ge=0),
        "freq_max_rad_per_rad": t.float("freq_max_rad_per_rad", 5.0e-2, gt=0),
        "grid": t.str("grid", "linear", choices=("linear", "log")),
    }
    if not out["freq_min_rad_per_rad"] < out["freq_max_rad_per_rad"]:
        raise ConfigError(t.key("freq_min_rad_per_rad"),
                          f"empty frequency range: {out['freq_min_rad_per_rad']:g} must be < "
                          f"freq_max_rad_per_rad = {out['freq_max_rad_per_rad']:g}")
    if out["grid"] == "log" and not out["freq_min_rad_per_rad"] > 0:
        raise ConfigError(t.key("freq_min_rad_per_rad"), "a log grid needs freq_min_rad_per_rad > 0")
    out["level_scale"] = _rv(t, "level_scale", 1.0, ge=0)
    comps = []
    for j, raw_c in enumerate(t.tables("component")):
        k = Checker(raw_c, f"{t.key('component')}[{j}]")
        shape = k.str("shape", required=True, choices=SPECTRUM_SHAPES)
        if shape in TABLE_SHAPES:
            comp = _table_component(k, shape)
        else:
            comp = {"shape": shape, "rms_Nm": k.float("rms_Nm", required=True, ge=0)}
        if shape == "band":
            comp["center_rad_per_rad"] = k.float("center_rad_per_rad", required=True, gt=0)
            comp["half_width_rad_per_rad"] = k.float("half_width_rad_per_rad", required=True, gt=0)
            if comp["half_width_rad_per_rad"] > comp["center_rad_per_rad"]:
                raise ConfigError(k.key("half_width_rad_per_rad"),
                                  "the band must not reach below 0 rad/rad")
        elif shape == "peak":
            comp["center_rad_per_rad"] = k.float("center_rad_per_rad", required=True, gt=0)
            comp["width_rad_per_rad"] = k.float("width_rad_per_rad", required=True, gt=0)
        elif shape == "power_law":
            comp["exponent"] = k.float("exponent", 1.0, ge=0)
            comp["freq_lo_rad_per_rad"] = k.float("freq_lo_rad_per_rad", required=True, ge=0)
            comp["freq_hi_rad_per_rad"] = k.float("freq_hi_rad_per_rad", required=True, gt=0)
            if not comp["freq_lo_rad_per_rad"] < comp["freq_hi_rad_per_rad"]:
                raise ConfigError(k.key("freq_lo_rad_per_rad"),
                                  f"empty range: must be < freq_hi_rad_per_rad = "
                                  f"{comp['freq_hi_rad_per_rad']:g}")
        k.reject_unknown()
        total = _psd_integral(comp, 0.0, math.inf)
        if not math.isfinite(total):
            raise ConfigError(
                k.key("freq_lo_rad_per_rad"),
                f"the PSD ν^-{comp['exponent']:g} is not integrable down to "
                f"{comp['freq_lo_rad_per_rad']:g} rad/rad (∫ S dν diverges, so no finite rms_Nm "
                "can define it); give freq_lo_rad_per_rad > 0 or an exponent < 1",
            )
        comp["shape_integral"] = total
        if shape in TABLE_SHAPES:
            _finish_table(k, comp, out)
        comps.append((k, comp))
    out["components"] = [comp for _, comp in comps]
    # The grid must resolve each component: the discrete power Σ S(ν_i) Δν_i against the
    # continuous power inside the grid's range.
    nu, dnu = frequency_grid(out)
    lo, hi = out["freq_min_rad_per_rad"], out["freq_max_rad_per_rad"]
    for k, comp in comps:
        inside = _psd_integral(comp, lo, hi) / comp["shape_integral"]
        if inside < 1e-3:
            raise ConfigError(k.key("shape"), f"the component lies outside the frequency grid "
                                              f"[{lo:g}, {hi:g}] rad/rad (it has {100 * inside:.2g} % "
                                              "of its power there)")
        discrete = float(np.sum(_psd_shape(comp, nu) * dnu)) / comp["shape_integral"]
        if not 0.5 <= discrete / inside <= 2.0:
            raise ConfigError(
                k.key("shape"),
                f"the frequency grid is too coarse for this component: its {out['n_sines']} "
                f"sinusoids carry {discrete / inside:.3g}× its power in [{lo:g}, {hi:g}] rad/rad; "
                "raise n_sines or narrow the grid",
            )
        comp["power_fraction_realised"] = discrete
    t.reject_unknown()
    return out


def _table_component(k: Checker, shape: str) -> dict:
    """A PSD table component: inline ``freq_rad_per_rad``/``psd_Nm2_per_rad_per_rad`` lists
    (``table``), or the Welch PSD of a CSV (``measured``: keys of
    :func:`edcjax.measured.spectrum_component_from_config`); ``rms_Nm`` optional."""
    if shape == "measured":
        from ..measured import spectrum_component_from_config

        comp = spectrum_component_from_config(k)
    else:
        comp = {"shape": shape, "freq_rad_per_rad": k.floats("freq_rad_per_rad", required=True),
                "psd_Nm2_per_rad_per_rad": k.floats("psd_Nm2_per_rad_per_rad", required=True)}
        f, p = comp["freq_rad_per_rad"], comp["psd_Nm2_per_rad_per_rad"]
        if len(f) != len(p) or len(f) < 2:
            raise ConfigError(k.key("psd_Nm2_per_rad_per_rad"),
                              f"needs one value per frequency and at least 2 ({len(p)} for {len(f)})")
        if f[0] < 0 or any(b <= a for a, b in itertools.pairwise(f)):
            raise ConfigError(k.key("freq_rad_per_rad"), "must be >= 0 and strictly increasing")
        if any(v < 0 for v in p):
            raise ConfigError(k.key("psd_Nm2_per_rad_per_rad"), "a PSD must be >= 0")
    comp["rms_Nm"] = k.float("rms_Nm", None, ge=0)
    return comp


def _finish_table(k: Checker, comp: dict, grid: dict) -> None:
    """A table's RMS (given, or the table's own sqrt(∫ S dν)); a measured table is cut to
    the grid's range (one bin beyond each end, for the interpolation): the rest is never
    evaluated and would only bloat the normalised config."""
    total = comp["shape_integral"]
    if not total > 0:
        raise ConfigError(k.key("psd_Nm2_per_rad_per_rad" if comp["shape"] == "table" else "csv"),
                          "the PSD is zero everywhere")
    if comp["rms_Nm"] is None:
        comp["rms_Nm"] = math.sqrt(total)
    if comp["shape"] == "measured":
        f = np.asarray(comp["freq_rad_per_rad"])
        i0 = max(int(np.searchsorted(f, grid["freq_min_rad_per_rad"], side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(f, grid["freq_max_rad_per_rad"], side="left")) + 1, f.size)
        comp["freq_rad_per_rad"] = comp["freq_rad_per_rad"][i0:i1]
        comp["psd_Nm2_per_rad_per_rad"] = comp["psd_Nm2_per_rad_per_rad"][i0:i1]


def _validate_sheets(c: Checker, name: str, speed_support: list[float]) -> dict | None:
    raw = c.raw(name, None)
    if raw is None:
        return None
    t = Checker(raw, c.key(name))
    if t.has("pages_per_min") == t.has("pitch_rad"):
        raise ConfigError(t.key("pages_per_min"), "give exactly one of pages_per_min or pitch_rad")
    out: dict[str, Any] = {
        "pages_per_min": t.float("pages_per_min", None, gt=0),
        "pitch_rad": t.float("pitch_rad", None, gt=0),
        "torque_Nm": _rv(t, "torque_Nm", 2.0e-3),
        "first_sheet_rad": _rv(t, "first_sheet_rad", 0.0, ge=0),
        "nip_length_rad": t.float("nip_length_rad", required=True, gt=0),
        "entry_width_rad": t.float("entry_width_rad", 2 * math.pi, gt=0),
        "exit_width_rad": t.float("exit_width_rad", 2 * math.pi, gt=0),
        "edge_shape": t.str("edge_shape", "quintic", choices=EDGE_SHAPES),
    }
    t.reject_unknown()
    # Edge ramps are centred on the edges (edcjax.disturbances.sheet_profile): the entry
    # ramp must end before the exit ramp starts, and a sheet must have left the nip before
    # the next one's entry ramp starts.
    half = 0.5 * (out["entry_width_rad"] + out["exit_width_rad"])
    if half > out["nip_length_rad"]:
        raise ConfigError(t.key("entry_width_rad"),
                          f"(entry_width_rad + exit_width_rad)/2 = {half:.4g} exceeds "
                          f"nip_length_rad = {out['nip_length_rad']:.4g} (the centred entry ramp "
                          f"must end before the exit ramp starts)")
    if out["pitch_rad"] is not None:
        pitch, where = out["pitch_rad"], "pitch_rad"
    else:
        pitch = speed_support[0] * 60.0 / out["pages_per_min"]
        where = f"the sheet pitch at the lowest speed, {speed_support[0]:g} · 60 / pages_per_min"
    if out["nip_length_rad"] + half >= pitch:
        raise ConfigError(t.key("nip_length_rad"),
                          f"nip_length_rad + (entry_width_rad + exit_width_rad)/2 = "
                          f"{out['nip_length_rad'] + half:.4g} is not below {where} = "
                          f"{pitch:.4g} rad (a sheet must have left before the next one enters)")
    return out


def _validate_edc(c: Checker, name: str) -> dict:
    t = Checker(c.raw(name, None), c.key(name))
    out: dict[str, Any] = {
        "ppr": t.int("ppr", 1, ge=1, le=100_000),
        "substeps": t.int("substeps", 4, ge=1, le=1024),
        "error_time_unit_s": t.float("error_time_unit_s", 1e-3, gt=0),
        "schedule_speed_unit_rad_s": t.float("schedule_speed_unit_rad_s", 1000.0, gt=0),
        "sign": t.float("sign", -1.0),
    }
    if out["sign"] not in (-1.0, 1.0):
        raise ConfigError(t.key("sign"), f"must be -1 or +1, got {out['sign']:g}")
    for ctrl in ("hc1", "hc2"):
        g = Checker(t.raw(ctrl, None), t.key(ctrl))
        out[ctrl] = {"kp": g.float("kp", 1.0), "kd": g.float("kd", 12.0)}
        g.reject_unknown()
    t.reject_unknown()
    return out


def _validate_baseline(c: Checker, name: str, nominal: dict) -> dict:
    from ..observer_design import (DEFAULT_CONTROLLER_POLES, DEFAULT_OBSERVER_POLES, design_gains,
                                  spectral_radii)

    t = Checker(c.raw(name, None), c.key(name))
    T = t.float("sample_period_s", 0.004, gt=0)
    if T < MIN_SAMPLE_PERIOD_S:  # before the design, which would blame a gain
        raise ConfigError(t.key("sample_period_s"),
                          f"{T:g} s is below {MIN_SAMPLE_PERIOD_S:g} s: a time-driven loop "
                          f"sampled faster than {1 / MIN_SAMPLE_PERIOD_S / 1e3:g} kHz is faster "
                          "than any drive's PWM period (the paper's baseline samples every 4 ms)")
    out: dict[str, Any] = {
        "ppr": t.int("ppr", 12, ge=1, le=100_000),
        "sample_period_s": T,
        "substeps": t.int("substeps", 4, ge=1, le=1024),
        "timer_resolution_s": t.float("timer_resolution_s", 0.0, ge=0, lt=T),
    }
    designed = design_gains(
        nominal, T,
        controller_natural_freq_rad_s=DEFAULT_CONTROLLER_POLES["natural_freq_rad_s"],
        controller_damping_ratio=DEFAULT_CONTROLLER_POLES["damping_ratio"],
        observer_natural_freq_rad_s=DEFAULT_OBSERVER_POLES["natural_freq_rad_s"],
        observer_damping_ratio=DEFAULT_OBSERVER_POLES["damping_ratio"])
    for key, default in designed.items():
        out[key] = t.float(key, float(default))
    t.reject_unknown()
    rho_o, rho_c = spectral_radii(out, nominal, T)
    if not rho_o < 1.0:
        raise ConfigError(t.key("observer_velocity_gain_per_s"),
                          f"observer unstable on the nominal motor (spectral radius "
                          f"{rho_o:.4g} >= 1)")
    if not rho_c < 1.0:
        raise ConfigError(t.key("kd_V_s_per_rad"),
                          f"the PD does not stabilise the nominal motor (spectral radius "
                          f"{rho_c:.4g} >= 1)")
    return out


SLOT_ERROR_TRUNCATE_SIGMA = 3.0
"""The random slot errors are N(0, 1) truncated at ±3, so 3·rms + eccentricity bounds |ε|."""


def _validate_encoder(c: Checker, name: str, cfg: dict) -> dict | None:
    """``[montecarlo.encoder]``: static per-slot errors, drawn per scenario (docs/modelling.md §5).

    ε_j = rms · z_j + a · sin(2πj/PPR + φ), z_j ~ N(0, 1) truncated at ±3, j = 0 … PPR−1
    (the model of :func:`edcjax.jobs.encoder_errors.slot_errors`). The event-driven encoder
    (``edc.ppr``) and the baseline's (``baseline.ppr``) are two encoders with their own draws.
    """
    raw = c.raw(name, None)
    if raw is None:
        return None
    t = Checker(raw, c.key(name))
    out: dict[str, Any] = {
        "slot_error_rms_rad": t.float("slot_error_rms_rad", 0.0, ge=0),
        "eccentricity_rad": t.float("eccentricity_rad", 0.0, ge=0),
    }
    phase = t.raw("eccentricity_phase_rad", "random")
    if phase != "random" and (isinstance(phase, bool) or not isinstance(phase, (int, float))
                              or not math.isfinite(phase)):
        raise ConfigError(t.key("eccentricity_phase_rad"),
                          f'must be a number [rad] or "random" (uniform in [0, 2π) per scenario), '
                          f"got {phase!r}")
    out["eccentricity_phase_rad"] = phase if phase == "random" else float(phase)
    t.reject_unknown()
    rms, ecc = out["slot_error_rms_rad"], out["eccentricity_rad"]
    bound = SLOT_ERROR_TRUNCATE_SIGMA * rms + ecc
    blame = t.key("eccentricity_rad" if ecc > SLOT_ERROR_TRUNCATE_SIGMA * rms else "slot_error_rms_rad")
    encoders = []
    if any(x != "baseline" for x in cfg["controllers"]):
        encoders.append(("edc", cfg["edc"]["ppr"]))
    if "baseline" in cfg["controllers"]:
        encoders.append(("baseline", cfg["baseline"]["ppr"]))
    for which, ppr in encoders:
        dth = 2 * math.pi / ppr
        if bound >= 0.25 * dth:
            raise ConfigError(blame, f"errors up to {bound:g} rad (3 rms + eccentricity) are not "
                                     f"below Δθ/4 = {0.25 * dth:g} rad of the {which} encoder "
                                     f"({ppr} PPR)")
    if "baseline" in cfg["controllers"] and bound > 0:
        # The time-driven loop checks at most two pulses per sub-step (at 1.5 ω_r).
        b = cfg["baseline"]
        dth = 2 * math.pi / b["ppr"]
        w_max = cfg["speed_rad_s"]["support"][1]
        if 1.5 * w_max * b["sample_period_s"] / b["substeps"] >= 2.0 * (dth - 2.0 * bound):
            need = math.floor(1.5 * w_max * b["sample_period_s"] / (2.0 * (dth - 2.0 * bound))) + 1
            raise ConfigError(c.key("baseline.substeps"),
                              f"{b['substeps']} is too few with slot errors: a sub-step at 1.5 × "
                              f"{w_max:g} rad/s must cover less than two pulse distances; use "
                              f"substeps >= {need}")
    return out


def validate_config(table: dict, *, prefix: str = "montecarlo") -> dict:
    """Check a ``[montecarlo]`` table and return it normalised (defaults filled, JSON-able).

    Every error is a one-line :class:`~edcjax.config.ConfigError` naming the dotted key,
    raised before anything is compiled. The schema (units in the key names)::

        [montecarlo]
        n_scenarios = 10000          # ids 0 … n−1 (at most 2**32: ids are uint32)
        seed = 0                     # base key jax.random.key(seed), 0 ≤ seed < 2**32
        chunk_size = 1024            # scenarios per chunk (memory bound; padded, see LANE_PAD;
                                     #   capped at n_scenarios)
        worst_k = 5                  # full traces of the k worst valid scenarios per controller
        controllers = ["Hc2", "Hc1", "baseline"]
        spec_deviation_rad = 0.25    # pass/fail threshold (paper, section 2)
        speed_rad_s = {distribution = "uniform", min = 200.0, max = 500.0}   # ≤ 1e5 rad/s
        load_Nm = {distribution = "uniform", min = 0.0, max = 2.0e-3}   # mean load d_e
        n_speed_bins = 6             # aggregation bins (or speed_bin_edges_rad_s = [...])
        resume = false               # continue from DIR/chunks (also EDCJAX_RESUME=1); every
                                     #   chunk file is verified, a failing one recomputed
        rerun_id = 17                # optional: re-run only this id, with full traces
        inject_stall_ids = [3, 11]   # optional test hook: these ids get a stalling load
        inject_stall_load_Nm = 100.0  # N·m: stalls any scenario within a pulse or two
        progress = true              # tqdm progress bar on stderr

        [montecarlo.simulation]
        settle_s = 2.0               # excluded start-up, at window_speed_rad_s (see below)
        print_s = 5.0                # printing window
        window_speed_rad_s = 500.0   # default: the highest speed of the space
        dtype = "float64"            # or "float32"
        min_speed_fraction = 0.1     # stall threshold, fraction of ω_r
        max_speed_fraction = 3.0     # over-speed threshold, multiple of ω_r (> 1), both loops

        [montecarlo.motor]           # nominal motor (eq. 1): what K_ff and the observer use
        inertia_kgm2 = 1.83e-4       # … torque_constant_Nm_per_A, resistance_ohm,
                                     #     damping_Nms_per_rad
        [montecarlo.tolerance]       # plant = nominal + δ (any subset of the motor keys)
        inertia_kgm2 = {distribution = "uniform", pct = 10.0}   # ±10 % of nominal
        resistance_ohm = {distribution = "normal", abs = 0.05}  # σ in Ω, truncated at 3σ

        [montecarlo.spectrum]        # random spatial spectrum, n_sines sinusoids
        n_sines = 32                 # on a grid of cell midpoints ν_i, cell width Δν_i
        freq_min_rad_per_rad = 1.0e-3
        freq_max_rad_per_rad = 5.0e-2
        grid = "linear"              # or "log"
        level_scale = 1.0            # random variable: per-scenario factor on all a_i
        [[montecarlo.spectrum.component]]   # S = Σ components; a_i = sqrt(2 S(ν_i) Δν_i)
        shape = "peak"               # Gaussian: center_rad_per_rad, width_rad_per_rad (σ)
        center_rad_per_rad = 8.0e-3  # "band": center_rad_per_rad, half_width_rad_per_rad
        width_rad_per_rad = 1.0e-3   # "power_law": exponent (1 = 1/f), freq_lo/hi_rad_per_rad
        rms_Nm = 3.0e-4              # RMS torque of the component, sqrt(∫ S dν)
                                     # (phases: uniform in [0, 2π) per scenario and sinusoid)
        # "table": freq_rad_per_rad = [...], psd_Nm2_per_rad_per_rad = [...] (S_k [N²m² per
        #   rad/rad], interpolated linearly, 0 outside); "measured": the Welch PSD of a CSV log,
        #   csv = "data/x.csv" (relative to the config), angle_column = "theta_rad" or
        #   time_column + speed_rad_s, torque_column = "torque_Nm", segment_rad (Welch
        #   segment; default 8 half-overlapping). For both rms_Nm is optional (default: the
        #   table's own level). See docs/measured_disturbance.md and edcjax.measured.

        [montecarlo.sheets]          # one random sheet train
        pages_per_min = 80.0         # pitch = ω_r · 60 / ppm (or pitch_rad = 291.0)
        torque_Nm = {distribution = "uniform", min = 1.0e-3, max = 3.0e-3}
        first_sheet_rad = {distribution = "uniform", min = 0.0, max = 100.0}  # arrival jitter
        nip_length_rad = 140.0
        entry_width_rad = 6.3
        exit_width_rad = 6.3
        edge_shape = "quintic"

        [montecarlo.edc]             # event-driven controllers (section 3, eqs. 8–9)
        ppr = 1
        substeps = 4                 # RK4 sub-steps per pulse
        error_time_unit_s = 1e-3     # docs/modelling.md §3 reconstruction
        schedule_speed_unit_rad_s = 1000.0
        sign = -1
        hc1 = {kp = 1.0, kd = 12.0}
        hc2 = {kp = 1.0, kd = 12.0}

        [montecarlo.baseline]        # observer-based time-driven baseline (section 4)
        ppr = 12
        sample_period_s = 0.004      # ≥ 1e-5 s
        substeps = 4                 # RK4 sub-steps per sample
        timer_resolution_s = 0.0
        # observer_position_gain, observer_velocity_gain_per_s, kp_V_per_rad,
        # kd_V_s_per_rad: default ObserverPD.design on the nominal motor

        [montecarlo.encoder]         # optional: static encoder slot errors per scenario
        slot_error_rms_rad = 0.002   # ε_j = rms·z_j + a·sin(2πj/PPR + φ), z_j ~ N(0, 1)
        eccentricity_rad = 0.001     #   truncated at ±3; a = eccentricity_rad
        eccentricity_phase_rad = "random"   # φ [rad], or "random": uniform in [0, 2π)
                                     # per scenario. Each encoder (edc.ppr, baseline.ppr)
                                     # gets its own draws; 3·rms + a must stay below Δθ/4.
                                     # Absent: ideal encoders (the fast path, unchanged).

    **Windows.** The event-driven window is a fixed *angle* (a fixed amount of paper): the
    pulses that pass in ``settle_s`` and ``print_s`` at ``window_speed_rad_s`` (default the
    highest speed, so every scenario prints for at least ``print_s``). The baseline's
    window is ``settle_s`` and ``print_s`` of time. Both agree at ``window_speed_rad_s``.

**Limits.** Before anything is compiled, the work (pulses × scenarios × event-driven
controllers × ``edc.substeps``, plus samples × scenarios × ``baseline.substeps``) and the
per-step memory (the worst_k traces, a chunk's disturbance and sample grids) are checked
against ``[limits]`` (:func:`edcjax.config.check_budget`); over a limit, one line names
the key that made the run large (``simulation.print_s``, ``n_scenarios``,
``baseline.sample_period_s``, ...), the estimate and the limit.

    **Encoder slot errors.** With ``[montecarlo.encoder]``, scenario ``i`` draws its own
    static ε per encoder (from ``fold_in`` streams tagged ``encoder.edc.*`` and
    ``encoder.baseline.*``); pulse k of the event-driven loop sits at
    kΔθ + ε_(k mod PPR) − ε_0 (:func:`edcjax.simulate`), pulse n of the baseline at
    nΔθ + ε_(n mod PPR) (the :class:`~edcjax.loops.TimeDriven` loop). The table gains
    ``slot_error_rms_rad``, ``slot_error_max_abs_rad``, ``eccentricity_phase_rad`` (the
    event-driven encoder) and the same with a ``baseline_`` prefix. Only ``kind =
    "montecarlo"`` simulates them (``tune`` and ``worstcase`` refuse the table), and
    :func:`scenario_spec` leaves them out (the scipy reference has no slot errors).
    """
    c = Checker(table, prefix)
    n = c.int("n_scenarios", required=True, ge=1)
    if n > MAX_SCENARIOS:
        raise ConfigError(c.key("n_scenarios"),
                          f"{n} scenarios exceed the uint32 scenario ids (at most 2**32 = {MAX_SCENARIOS})")
    cfg: dict[str, Any] = {
        "n_scenarios": n,
        "seed": c.int("seed", 0, ge=0, le=2**32 - 1),
        "chunk_size": c.int("chunk_size", 1024, ge=1, le=1_000_000),
        "worst_k": c.int("worst_k", 5, ge=0, le=1000),
        "spec_deviation_rad": c.float("spec_deviation_rad", SPEC_DEVIATION_RAD, gt=0),
        "resume": c.bool("resume", False),
        "progress": c.bool("progress", True),
        "rerun_id": c.int("rerun_id", None, ge=0),
        "inject_stall_load_Nm": c.float("inject_stall_load_Nm", 100.0),
    }
    if cfg["rerun_id"] is not None and cfg["rerun_id"] >= n:
        raise ConfigError(c.key("rerun_id"), f"must be < n_scenarios = {n}, got {cfg['rerun_id']}")
    ctrls = c.raw("controllers", ["Hc2", "Hc1", "baseline"])
    if (not isinstance(ctrls, list) or not ctrls
            or any(not isinstance(x, str) or x not in CONTROLLERS for x in ctrls)):
        raise ConfigError(c.key("controllers"),
                          f"must be a non-empty list drawn from {list(CONTROLLERS)}, got {ctrls!r}")
    if len(set(ctrls)) != len(ctrls):
        raise ConfigError(c.key("controllers"), f"lists a controller twice: {ctrls!r}")
    cfg["controllers"] = list(ctrls)
    inject = c.raw("inject_stall_ids", [])
    if not isinstance(inject, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in inject):
        raise ConfigError(c.key("inject_stall_ids"), f"must be a list of integer ids, got {inject!r}")
    bad = [v for v in inject if not 0 <= v < n]
    if bad:
        raise ConfigError(c.key("inject_stall_ids"), f"ids must be in [0, n_scenarios = {n}), got {bad[0]}")
    cfg["inject_stall_ids"] = sorted(set(inject))

    cfg["speed_rad_s"] = _rv(c, "speed_rad_s", {"distribution": "uniform", "min": 200.0, "max": 500.0},
                             gt=0)
    _check_speed(c.key("speed_rad_s"), cfg["speed_rad_s"]["support"][1], "the support reaches")
    cfg["load_Nm"] = _rv(c, "load_Nm", 0.0)
    speed_support = cfg["speed_rad_s"]["support"]

    s = Checker(c.raw("simulation", None), c.key("simulation"))
    sim = {
        "settle_s": s.float("settle_s", 2.0, ge=0),
        "print_s": s.float("print_s", 5.0, gt=0),
        "window_speed_rad_s": s.float("window_speed_rad_s", speed_support[1], gt=0),
        "dtype": s.str("dtype", "float64", choices=("float64", "float32")),
        "min_speed_fraction": s.float("min_speed_fraction", 0.1, gt=0, lt=1),
        "max_speed_fraction": s.float("max_speed_fraction", 3.0, gt=1, le=1e6),
    }
    s.reject_unknown()
    _check_speed(s.key("window_speed_rad_s"), sim["window_speed_rad_s"], "")
    cfg["simulation"] = sim

    m = Checker(c.raw("motor", None), c.key("motor"))
    nominal = {k: m.float(k, v, **({"ge": 0} if k == "damping_Nms_per_rad" else {"gt": 0}))
               for k, v in NOMINAL_MOTOR.items()}
    m.reject_unknown()
    cfg["motor"] = nominal
    tol = Checker(c.raw("tolerance", None), c.key("tolerance"))
    cfg["tolerance"] = {k: _tolerance(tol, k, nominal[k], positive=k != "damping_Nms_per_rad")
                        for k in MOTOR_KEYS}
    tol.reject_unknown()

    cfg["spectrum"] = _validate_spectrum(c, "spectrum")
    cfg["sheets"] = _validate_sheets(c, "sheets", speed_support)
    cfg["edc"] = _validate_edc(c, "edc")
    cfg["baseline"] = _validate_baseline(c, "baseline", nominal)
    encoder = _validate_encoder(c, "encoder", cfg)
    if encoder is not None:  # absent: no key at all, so the sweep hash of older configs stays
        cfg["encoder"] = encoder

    edges = c.floats("speed_bin_edges_rad_s")
    nbins = c.int("n_speed_bins", 6, ge=1, le=1000)
    if edges is not None and (len(edges) < 2 or any(b <= a for a, b in itertools.pairwise(edges))):
        raise ConfigError(c.key("speed_bin_edges_rad_s"),
                          "must hold at least 2 strictly increasing speeds")
    cfg["speed_bin_edges_rad_s"] = edges
    cfg["n_speed_bins"] = nbins
    c.reject_unknown()
    _check_budgets(c, cfg, explicit_window_speed=s.has("window_speed_rad_s"))
    return cfg


def validate_space(config: dict, top_level) -> tuple[str, dict]:
    """The shared part of the kinds built on a scenario space (montecarlo, tune, worstcase):
    top-level keys, the title, and the ``[montecarlo]`` table. Returns (title, space)."""
    title = check_top_level(config, top_level)
    if "montecarlo" not in config:
        raise ConfigError("montecarlo", "is required (the scenario space)")
    space = validate_config(config["montecarlo"])
    kind = config.get("kind")
    if "encoder" in space and kind != "montecarlo":
        # tune and worstcase build their losses from the scenarios alone: they would
        # silently run with ideal encoders.
        raise ConfigError("montecarlo.encoder", f'slot errors are simulated by kind = "montecarlo" '
                                                f"only; kind = {kind!r} would ignore them: remove it")
    return title, space


def _check_speed(key: str, speed: float, what: str) -> None:
    if speed > MAX_SPEED_RAD_S:
        raise ConfigError(key, f"{what + ' ' if what else ''}{speed:g} rad/s, above "
                               f"{MAX_SPEED_RAD_S:g} rad/s (≈ 955,000 rpm, beyond any motor "
                               "this models; the paper runs at 200–500 rad/s)")


def windows(cfg: dict) -> tuple[tuple[int, int], tuple[int, int]]:
    """((n_pulses, settle_pulses), (n_samples, settle_samples)) of a validated config.

    The event-driven window is a fixed angle: the pulses that pass in ``settle_s`` and
    ``print_s`` at ``window_speed_rad_s``; the baseline's is ``settle_s`` and ``print_s``
    of time at its sample period.
    """
    sim = cfg["simulation"]
    f_p = sim["window_speed_rad_s"] * cfg["edc"]["ppr"] / (2 * math.pi)
    settle = _ceil(sim["settle_s"] * f_p)
    T = cfg["baseline"]["sample_period_s"]
    settle_b = _ceil(sim["settle_s"] / T)
    return ((settle + max(1, _ceil(sim["print_s"] * f_p)), settle),
            (settle_b + max(1, _ceil(sim["print_s"] / T)), settle_b))


# Reference sizes for blaming one key when a run is over a limit: the key whose value is
# the largest multiple of its reference (the defaults of the schema) made the run large.
_REF = {"n_scenarios": 10_000, "time_s": 7.0, "window_speed_rad_s": 500.0, "ppr": 1,
        "substeps": 4, "sample_period_s": 0.004, "worst_k": 5, "chunk_size": 1024}


def _blame(*candidates: tuple[str, float]) -> str:
    return max(candidates, key=lambda kv: kv[1])[0]


def _check_budgets(c: Checker, cfg: dict, *, explicit_window_speed: bool) -> None:
    """Bound the work and the per-step memory of the sweep before anything is compiled
    (:func:`edcjax.config.check_budget`): integration steps summed over every scenario and
    loop, the full traces kept (worst_k per controller, or the re-run), and the per-step
    arrays a chunk holds (the disturbance on the θ grid of the event-driven loop, the
    sample grid of the baseline). A config over a limit gets one line naming the key
    that made it large, with the estimate and the limit."""
    from ..config import check_budget

    sim, edc, b = cfg["simulation"], cfg["edc"], cfg["baseline"]
    (n_edc, _), (n_base, _) = windows(cfg)
    edc_ctrls = sum(x != "baseline" for x in cfg["controllers"])
    has_base = "baseline" in cfg["controllers"]
    rerun = cfg["rerun_id"] is not None
    n = 1 if rerun else cfg["n_scenarios"]
    chunk = LANE_PAD * -(-min(cfg["chunk_size"], n) // LANE_PAD)
    traced = 1 if rerun else cfg["worst_k"]
    time_s = sim["settle_s"] + sim["print_s"]
    window_key = c.key("simulation." + ("print_s" if sim["print_s"] >= sim["settle_s"] else "settle_s"))
    speed_key = c.key("simulation.window_speed_rad_s" if explicit_window_speed else "speed_rad_s")
    ref = _REF
    window = [(window_key, time_s / ref["time_s"])]
    batch_key = (c.key("n_scenarios"), n / ref["n_scenarios"])
    work = {}
    if edc_ctrls:
        edc_window = window + [(speed_key, sim["window_speed_rad_s"] / ref["window_speed_rad_s"]),
                               (c.key("edc.ppr"), edc["ppr"] / ref["ppr"])]
        key = _blame(*edc_window, batch_key, (c.key("edc.substeps"), edc["substeps"] / ref["substeps"]))
        work[key] = float(n_edc) * n * edc_ctrls * edc["substeps"]
        check_budget(key, steps=n_edc, batch=n * edc_ctrls, substeps=edc["substeps"],
                     what="pulses of the event-driven window")
        if traced:
            check_budget(_blame(*edc_window, (c.key("worst_k"), traced / ref["worst_k"])),
                         steps=0, trace_steps=n_edc, trace_batch=traced * edc_ctrls, trace_fields=7,
                         what="pulses of the event-driven traces")
        check_budget(_blame(*edc_window, (c.key("chunk_size"), chunk / ref["chunk_size"]),
                            (c.key("edc.substeps"), edc["substeps"] / ref["substeps"])),
                     steps=0, trace_steps=n_edc, trace_batch=chunk, trace_fields=2 * edc["substeps"] + 1,
                     what="pulses of the disturbance grid of a chunk")
    if has_base:
        base_window = window + [(c.key("baseline.sample_period_s"),
                                 ref["sample_period_s"] / b["sample_period_s"])]
        key = _blame(*base_window, batch_key, (c.key("baseline.substeps"), b["substeps"] / ref["substeps"]))
        work[key] = work.get(key, 0.0) + float(n_base) * n * b["substeps"]
        check_budget(key, steps=n_base, batch=n, substeps=b["substeps"], what="samples of the baseline window")
        if traced:
            check_budget(_blame(*base_window, (c.key("worst_k"), traced / ref["worst_k"])),
                         steps=0, trace_steps=n_base, trace_batch=traced, trace_fields=12,
                         what="samples of the baseline traces")
        check_budget(_blame(*base_window, (c.key("chunk_size"), chunk / ref["chunk_size"])),
                     steps=0, trace_steps=n_base, trace_batch=chunk, trace_fields=4,
                     what="samples of the sample grid of a chunk")
    if len(work) > 1:  # each loop within the limit: both together too
        check_budget(max(work, key=work.get), steps=sum(work.values()),
                     what="integration steps of both loops together")


def _apply_fast(cfg: dict) -> dict:
    cfg = json.loads(json.dumps(cfg))
    if cfg["rerun_id"] is None:  # a re-run keeps its id: draws do not depend on n_scenarios
        cfg["n_scenarios"] = min(cfg["n_scenarios"], FAST_LIMITS["n_scenarios"])
    cfg["chunk_size"] = min(cfg["chunk_size"], FAST_LIMITS["chunk_size"])
    cfg["worst_k"] = min(cfg["worst_k"], FAST_LIMITS["worst_k"])
    sim = cfg["simulation"]
    sim["settle_s"] = min(sim["settle_s"], FAST_LIMITS["settle_s"])
    sim["print_s"] = min(sim["print_s"], FAST_LIMITS["print_s"])
    cfg["inject_stall_ids"] = [i for i in cfg["inject_stall_ids"] if i < cfg["n_scenarios"]]
    return cfg


def _ceil(x: float) -> int:
    return math.ceil(x - 1e-9)  # 5.0 / 0.004 must give 1250, not 1251
