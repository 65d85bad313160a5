"""Random variables of a scenario space: the forms a numeric leaf may take instead of a number.

Any numeric leaf of the scenario tables (``[motor]``, ``[encoder]``, ``[reference]``,
``[controller]``, ``[baseline]``, ``[disturbance]`` …) may be written as a table with a
``distribution`` key (kinds ``montecarlo``, ``tune``, ``worstcase``)::

    inertia_kgm2 = {distribution = "uniform", pct = 15.0}        # tolerance around the nominal
    speed_rad_s  = {distribution = "uniform", min = 200.0, max = 500.0}
    inductance_H = {distribution = "loguniform", min = 5e-4, max = 2e-3}
    kd           = {distribution = "normal", mean = 12.0, std = 0.5}   # truncated at ±3σ
    ppr_like     = {distribution = "choice", values = [1.0, 2.0], weights = [3, 1]}
    speed_rad_s  = {distribution = "grid", values = [200.0, 300.0]}    # id i → values[i % n]
    load_Nm      = {distribution = "fixed", value = 1e-3}

Every form has a :attr:`nominal` (what the nominal config, and so the controller design,
uses) and a :attr:`support` (lo, hi) that the field's bounds are checked against. The
generators are random variables of the same kind: :class:`SlotErrors`
(``encoder.slot_errors = {distribution = "slot_errors", ...}``) and :class:`Spectrum`
(the ``[disturbance.spectrum]`` table). Drawing them is JAX
(:mod:`edcjax.montecarlo.sampling`); this module is pure Python and numpy, so a config is
validated without importing JAX.
"""

from __future__ import annotations

import itertools
import math
from typing import Any, Literal

import numpy as np

from .base import Table, key, option, quantity, validate

__all__ = [
    "DISTRIBUTIONS", "SLOT_ERROR_TRUNCATE_SIGMA", "SPECTRUM_SHAPES", "Choice", "Fixed", "Grid",
    "LogUniform", "Normal", "SlotErrors", "Spectrum", "Tolerance", "Uniform", "frequency_grid",
    "is_random", "parse_rv", "psd_Nm2_per_rad_per_rad", "spectrum_amplitudes_Nm",
]

DISTRIBUTIONS = ("fixed", "uniform", "loguniform", "normal", "grid", "choice")
SLOT_ERROR_TRUNCATE_SIGMA = 3.0
"""The random slot errors are N(0, 1) truncated at ±3, so 3·rms + eccentricity bounds |ε|."""
SPECTRUM_SHAPES = ("band", "peak", "power_law", "table", "measured")
TABLE_SHAPES = ("table", "measured")


def _err(where: str, msg: str):
    from ..config import ConfigError

    return ConfigError(where, msg)


def is_random(value: Any) -> bool:
    """Whether a raw leaf is a random variable: a table with ``distribution``, or a tolerance
    (``pct`` or ``abs``, uniform unless ``distribution`` says otherwise)."""
    return isinstance(value, dict) and ("distribution" in value or "pct" in value or "abs" in value)


class _RV(Table):
    """Common interface: ``nominal``, ``support`` and the normalised dict ``as_dict()``."""

    stream: str | None = option(
        None, description="draw from this named stream instead of the key's own: keys with the same "
                          "stream and distribution get the same value in a scenario (one supply "
                          "voltage for both controllers)", min_length=1)

    def as_dict(self) -> dict:
        out = self.model_dump()
        if out.get("stream") is None:
            out.pop("stream", None)
        out["nominal"] = self.nominal
        out["support"] = list(self.support)
        return out


class Fixed(_RV):
    distribution: Literal["fixed"] = option(description="a fixed value")
    value: float = quantity(unit="leaf", description="the value")

    @property
    def nominal(self) -> float:
        return float(self.value)

    @property
    def support(self) -> tuple[float, float]:
        return (float(self.value), float(self.value))


class Uniform(_RV):
    distribution: Literal["uniform"] = option(description="uniform on [min, max]")
    min: float = quantity(unit="leaf", description="lower end")
    max: float = quantity(unit="leaf", description="upper end")
    nominal_value: float | None = quantity(None, unit="leaf", alias="nominal",
                                           description="nominal (default: the midpoint)")

    def check(self, prefix: str) -> None:
        if not self.min < self.max:
            raise _err(key(prefix, "min"), f"empty range: min = {self.min:g} must be < max = {self.max:g}")

    @property
    def nominal(self) -> float:
        return float(0.5 * (self.min + self.max) if self.nominal_value is None else self.nominal_value)

    @property
    def support(self) -> tuple[float, float]:
        return (float(self.min), float(self.max))

    def as_dict(self) -> dict:
        out = super().as_dict()
        out.pop("nominal_value", None)
        return out


class LogUniform(Uniform):
    distribution: Literal["loguniform"] = option(description="log-uniform on [min, max], min > 0")
    nominal_value: float | None = quantity(None, unit="leaf", alias="nominal",
                                           description="nominal (default: the geometric mean)")

    def check(self, prefix: str) -> None:
        super().check(prefix)
        if not self.min > 0:
            raise _err(key(prefix, "min"), f"loguniform needs min > 0, got {self.min:g}")

    @property
    def nominal(self) -> float:
        return float(math.sqrt(self.min * self.max) if self.nominal_value is None else self.nominal_value)


class Normal(_RV):
    distribution: Literal["normal"] = option(description="normal, truncated at ±truncate_sigma")
    mean: float = quantity(unit="leaf", description="mean (the nominal)")
    std: float = quantity(unit="leaf", ge=0, description="standard deviation")
    truncate_sigma: float = quantity(3.0, unit="1", gt=0, le=10, description="truncation [σ]")

    @property
    def nominal(self) -> float:
        return float(self.mean)

    @property
    def support(self) -> tuple[float, float]:
        r = self.truncate_sigma * self.std
        return (float(self.mean - r), float(self.mean + r))


class Grid(_RV):
    distribution: Literal["grid"] = option(description="scenario i takes values[i % n]")
    values: list[float] = option(min_length=1, description="the values")

    @property
    def nominal(self) -> float:
        return float(self.values[0])

    @property
    def support(self) -> tuple[float, float]:
        return (float(min(self.values)), float(max(self.values)))


class Choice(Grid):
    distribution: Literal["choice"] = option(description="a random choice among values")
    weights: list[float] | None = option(None, description="relative weights (default: equal)")

    def check(self, prefix: str) -> None:
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise _err(key(prefix, "weights"), f"needs one weight per value ({len(self.weights)} "
                                                   f"for {len(self.values)})")
            if any(w < 0 for w in self.weights) or not sum(self.weights) > 0:
                raise _err(key(prefix, "weights"), "must be >= 0 with a positive sum")


class Tolerance(_RV):
    """plant = nominal + δ·U(−1, 1) (uniform) or nominal + δ·N(0, 1) truncated (normal);
    δ = pct/100 · nominal or δ = abs."""

    distribution: Literal["uniform", "normal"] = option("uniform", description="shape of δ")
    pct: float | None = quantity(None, unit="%", ge=0, description="δ in percent of the nominal")
    abs: float | None = quantity(None, unit="leaf", ge=0, description="δ in the leaf's unit")
    nominal_value: float | None = quantity(None, unit="leaf", alias="nominal",
                                           description="nominal (default: the field's default)")
    truncate_sigma: float = quantity(3.0, unit="1", gt=0, le=10, description="truncation [σ]")
    # Filled by parse_rv: the field default, when no nominal is given.
    default_nominal: float | None = option(None, description="internal")

    def check(self, prefix: str) -> None:
        if (self.pct is None) == (self.abs is None):
            raise _err(key(prefix, "pct"), "give exactly one of pct (percent of nominal) or abs")
        if self.nominal_value is None and self.default_nominal is None:
            raise _err(key(prefix, "nominal"), "is required (the field has no default)")

    @property
    def nominal(self) -> float:
        return float(self.default_nominal if self.nominal_value is None else self.nominal_value)

    @property
    def delta(self) -> float:
        return float(self.pct / 100.0 * self.nominal if self.pct is not None else self.abs)

    @property
    def support(self) -> tuple[float, float]:
        r = self.delta * (self.truncate_sigma if self.distribution == "normal" else 1.0)
        return (self.nominal - r, self.nominal + r)

    def as_dict(self) -> dict:
        return {"distribution": self.distribution, "tolerance": True, "delta": self.delta,
                "truncate_sigma": float(self.truncate_sigma), "nominal": self.nominal,
                "support": list(self.support)}


class SlotErrors(Table):
    """ε_j = rms·z_j + a·sin(2πj/PPR + φ), z_j ~ N(0, 1) truncated at ±3, per scenario and
    encoder (docs/modelling.md §5; :func:`edcjax.jobs.encoder_errors.slot_errors`)."""

    distribution: Literal["slot_errors"] = option(description="static per-slot errors")
    rms_rad: float = quantity(0.0, unit="rad", ge=0, description="rms of the random part")
    eccentricity_rad: float = quantity(0.0, unit="rad", ge=0, description="eccentricity amplitude a")
    eccentricity_phase_rad: Any = option(
        "random", description='φ [rad], or "random": uniform in [0, 2π) per scenario',
        json_schema_extra={"toml_type": 'number or `"random"`'})

    def check(self, prefix: str) -> None:
        ph = self.eccentricity_phase_rad
        if ph != "random" and (isinstance(ph, bool) or not isinstance(ph, (int, float))
                               or not math.isfinite(ph)):
            raise _err(key(prefix, "eccentricity_phase_rad"),
                       f'must be a number [rad] or "random" (uniform in [0, 2π) per scenario), got {ph!r}')

    @property
    def bound_rad(self) -> float:
        """The largest |ε| a draw can reach (3 rms + a)."""
        return SLOT_ERROR_TRUNCATE_SIGMA * self.rms_rad + self.eccentricity_rad

    @property
    def nominal(self) -> float:
        """ε = 0 for every slot: the ideal encoder (what the nominal config has)."""
        return 0.0

    @property
    def support(self) -> tuple[float, float]:
        """The range of every ε_j [rad]."""
        return (-self.bound_rad, self.bound_rad)

    @property
    def active(self) -> bool:
        return self.rms_rad > 0 or self.eccentricity_rad > 0

    def as_dict(self) -> dict:
        return self.model_dump()


def parse_rv(raw: dict, prefix: str, default: float | None = None):
    """The random-variable model of a raw table with ``distribution`` (one-line errors)."""
    dist = raw.get("distribution")
    if "pct" in raw or "abs" in raw:
        model = Tolerance
        if "default_nominal" in raw:  # filled here, never by a config
            raise _err(key(prefix, "default_nominal"), "unknown key (did you mean "
                                                       f"{key(prefix, 'nominal')}?)")
        raw = {**raw, "default_nominal": default}
        if "default_nominal" in raw and raw["default_nominal"] is not None:
            raw["default_nominal"] = float(raw["default_nominal"])
    else:
        model = {"fixed": Fixed, "uniform": Uniform, "loguniform": LogUniform, "normal": Normal,
                 "grid": Grid, "choice": Choice, "slot_errors": SlotErrors}.get(dist)
        if model is None:
            raise _err(key(prefix, "distribution"),
                       f"must be one of {list(DISTRIBUTIONS)} (or a tolerance with pct/abs), "
                       f"got {dist!r}")
    return validate(model, raw, prefix)


# =========================================================================== spectrum
class Component(Table):
    """One component of the spectrum's PSD (S = Σ components, a_i = sqrt(2 S(ν_i) Δν_i))."""

    shape: Literal["band", "peak", "power_law", "table"] = option(
        description='the PSD\'s shape (or "measured": the Welch PSD of a logged torque, with the keys '
                    "of edcjax.measured.MeasuredLog and an optional rms_Nm)")
    rms_Nm: float | None = quantity(None, unit="N·m", ge=0, description="RMS torque sqrt(∫ S dν)")
    center_rad_per_rad: float | None = quantity(None, unit="rad/rad", gt=0, description="centre (band, peak)")
    half_width_rad_per_rad: float | None = quantity(None, unit="rad/rad", gt=0, description="band half width")
    width_rad_per_rad: float | None = quantity(None, unit="rad/rad", gt=0, description="peak σ")
    exponent: float = quantity(1.0, unit="1", ge=0, description="power law ν^-exponent")
    freq_lo_rad_per_rad: float | None = quantity(None, unit="rad/rad", ge=0, description="power law low end")
    freq_hi_rad_per_rad: float | None = quantity(None, unit="rad/rad", gt=0, description="power law high end")
    freq_rad_per_rad: list[float] | None = option(None, description="table: frequencies")
    psd_Nm2_per_rad_per_rad: list[float] | None = option(None, description="table: PSD values")

    def check(self, prefix: str) -> None:
        need = {"band": ("rms_Nm", "center_rad_per_rad", "half_width_rad_per_rad"),
                "peak": ("rms_Nm", "center_rad_per_rad", "width_rad_per_rad"),
                "power_law": ("rms_Nm", "freq_lo_rad_per_rad", "freq_hi_rad_per_rad"),
                "table": ("freq_rad_per_rad", "psd_Nm2_per_rad_per_rad")}[self.shape]
        for name in need:
            if getattr(self, name) is None:
                raise _err(key(prefix, name), "is required")
        if self.shape == "band" and self.half_width_rad_per_rad > self.center_rad_per_rad:
            raise _err(key(prefix, "half_width_rad_per_rad"), "the band must not reach below 0 rad/rad")
        if self.shape == "power_law" and not self.freq_lo_rad_per_rad < self.freq_hi_rad_per_rad:
            raise _err(key(prefix, "freq_lo_rad_per_rad"),
                       f"empty range: must be < freq_hi_rad_per_rad = {self.freq_hi_rad_per_rad:g}")
        if self.shape == "table":
            f, p = self.freq_rad_per_rad, self.psd_Nm2_per_rad_per_rad
            if len(f) != len(p) or len(f) < 2:
                raise _err(key(prefix, "psd_Nm2_per_rad_per_rad"),
                           f"needs one value per frequency and at least 2 ({len(p)} for {len(f)})")
            if f[0] < 0 or any(b <= a for a, b in itertools.pairwise(f)):
                raise _err(key(prefix, "freq_rad_per_rad"), "must be >= 0 and strictly increasing")
            if any(v < 0 for v in p):
                raise _err(key(prefix, "psd_Nm2_per_rad_per_rad"), "a PSD must be >= 0")


def _measured_component_model():
    """A ``shape = "measured"`` component: the log's keys (:class:`edcjax.measured.MeasuredLog`)
    plus the shape and an optional RMS to rescale to. Built on first use: edcjax.measured
    imports numpy/pandas, which a config without a measured component never needs."""
    global _MEASURED_COMPONENT
    if _MEASURED_COMPONENT is None:
        from ..measured import MeasuredLog

        class MeasuredComponent(MeasuredLog):
            shape: Literal["measured"] = option(description="a logged torque's Welch PSD")
            rms_Nm: float | None = quantity(None, unit="N·m", ge=0,
                                            description="rescale the PSD to this RMS (default: as logged)")

        _MEASURED_COMPONENT = MeasuredComponent
    return _MEASURED_COMPONENT


_MEASURED_COMPONENT = None


class Spectrum(Table):
    """``[disturbance.spectrum]``: a random spatial spectrum of ``n_sines`` sinusoids on a
    grid of cell midpoints ν_i (cell width Δν_i), amplitudes a_i = level_scale·sqrt(2 S(ν_i) Δν_i),
    phases uniform in [0, 2π) per scenario and sinusoid."""

    n_sines: int = quantity(32, unit="1", ge=1, le=4096, description="number of sinusoids")
    freq_min_rad_per_rad: float = quantity(1.0e-3, unit="rad/rad", ge=0, description="grid low end")
    freq_max_rad_per_rad: float = quantity(5.0e-2, unit="rad/rad", gt=0, description="grid high end")
    grid: Literal["linear", "log"] = option("linear", description="equal or log-equal cells")
    level_scale: float | dict = option(1.0, description="per-scenario factor on every a_i (an RV)")
    component: list[dict] = option(default_factory=list, description="the PSD components")

    @property
    def nominal(self) -> float:
        """The nominal level scale (the spectrum's amplitudes at their PSD's level)."""
        scale = self.level_scale
        return float(scale) if not isinstance(scale, dict) else parse_rv(scale, "level_scale", 1.0).nominal

    @property
    def support(self) -> tuple[float, float]:
        """The support of the level scale (the phases are uniform in [0, 2π))."""
        scale = self.level_scale
        return ((float(scale),) * 2 if not isinstance(scale, dict)
                else parse_rv(scale, "level_scale", 1.0).support)

    def check(self, prefix: str) -> None:
        if not self.freq_min_rad_per_rad < self.freq_max_rad_per_rad:
            raise _err(key(prefix, "freq_min_rad_per_rad"),
                       f"empty frequency range: {self.freq_min_rad_per_rad:g} must be < "
                       f"freq_max_rad_per_rad = {self.freq_max_rad_per_rad:g}")
        if self.grid == "log" and not self.freq_min_rad_per_rad > 0:
            raise _err(key(prefix, "freq_min_rad_per_rad"), "a log grid needs freq_min_rad_per_rad > 0")


def validate_spectrum(raw: dict, prefix: str) -> dict:
    """Validate ``[disturbance.spectrum]`` (with ``n_sines`` possibly already one group's value)
    and return it normalised: components with their shape integrals (JSON-able)."""
    sp = validate(Spectrum, raw, prefix)
    out: dict[str, Any] = {"n_sines": sp.n_sines, "freq_min_rad_per_rad": sp.freq_min_rad_per_rad,
                           "freq_max_rad_per_rad": sp.freq_max_rad_per_rad, "grid": sp.grid}
    scale = sp.level_scale
    where = key(prefix, "level_scale")
    rv = parse_rv(scale, where, 1.0) if isinstance(scale, dict) else validate(
        Fixed, {"distribution": "fixed", "value": scale}, where)
    if rv.support[0] < 0:
        raise _err(where, f"the distribution reaches {rv.support[0]:g}, must be >= 0")
    out["level_scale"] = rv.as_dict()
    comps = []
    for j, raw_c in enumerate(sp.component):
        k = key(key(prefix, "component"), j)
        if isinstance(raw_c, dict) and raw_c.get("shape") == "measured":
            from ..measured import spectrum_component_from_table

            m = validate(_measured_component_model(), raw_c, k)
            comp = spectrum_component_from_table(m, k)
            comp["rms_Nm"] = m.rms_Nm
        else:
            m = validate(Component, raw_c, k)
            comp = {name: v for name, v in m.model_dump().items() if v is not None}
            if m.shape != "power_law":
                comp.pop("exponent", None)
            comp.setdefault("rms_Nm", None)
        total = _psd_integral(comp, 0.0, math.inf)
        if not math.isfinite(total):
            raise _err(key(k, "freq_lo_rad_per_rad"),
                       f"the PSD ν^-{comp['exponent']:g} is not integrable down to "
                       f"{comp['freq_lo_rad_per_rad']:g} rad/rad (∫ S dν diverges, so no finite rms_Nm "
                       "can define it); give freq_lo_rad_per_rad > 0 or an exponent < 1")
        comp["shape_integral"] = total
        if comp["shape"] in TABLE_SHAPES:
            _finish_table(k, comp, out)
        comps.append((k, comp))
    out["components"] = [comp for _, comp in comps]
    nu, dnu = frequency_grid(out)
    lo, hi = out["freq_min_rad_per_rad"], out["freq_max_rad_per_rad"]
    for k, comp in comps:
        inside = _psd_integral(comp, lo, hi) / comp["shape_integral"]
        if inside < 1e-3:
            raise _err(key(k, "shape"), f"the component lies outside the frequency grid "
                                        f"[{lo:g}, {hi:g}] rad/rad (it has {100 * inside:.2g} % "
                                        "of its power there)")
        discrete = float(np.sum(_psd_shape(comp, nu) * dnu)) / comp["shape_integral"]
        if not 0.5 <= discrete / inside <= 2.0:
            raise _err(key(k, "shape"),
                       f"the frequency grid is too coarse for this component: its {out['n_sines']} "
                       f"sinusoids carry {discrete / inside:.3g}× its power in [{lo:g}, {hi:g}] rad/rad; "
                       "raise n_sines or narrow the grid")
        comp["power_fraction_realised"] = discrete
    return out


def _finish_table(k: str, comp: dict, grid: dict) -> None:
    total = comp["shape_integral"]
    if not total > 0:
        raise _err(key(k, "psd_Nm2_per_rad_per_rad" if comp["shape"] == "table" else "csv"),
                   "the PSD is zero everywhere")
    if comp.get("rms_Nm") is None:
        comp["rms_Nm"] = math.sqrt(total)
    if comp["shape"] == "measured":
        f = np.asarray(comp["freq_rad_per_rad"])
        i0 = max(int(np.searchsorted(f, grid["freq_min_rad_per_rad"], side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(f, grid["freq_max_rad_per_rad"], side="left")) + 1, f.size)
        comp["freq_rad_per_rad"] = comp["freq_rad_per_rad"][i0:i1]
        comp["psd_Nm2_per_rad_per_rad"] = comp["psd_Nm2_per_rad_per_rad"][i0:i1]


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
        a = comp["center_rad_per_rad"] - comp["half_width_rad_per_rad"]
        b = comp["center_rad_per_rad"] + comp["half_width_rad_per_rad"]
        return max(0.0, min(b, hi) - max(a, lo))
    if shape == "peak":
        c, s = comp["center_rad_per_rad"], comp["width_rad_per_rad"]
        cdf = lambda x: 0.5 * math.erf((x - c) / (s * math.sqrt(2.0)))  # noqa: E731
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
    """The one-sided PSD S(ν) [N²·m² per rad/rad] at ν: component j contributes
    S_j(ν) = rms_j² · s_j(ν) / ∫₀^∞ s_j, so ∫ S_j dν = rms_j²."""
    nu = np.asarray(nu, dtype=float)
    total = np.zeros_like(nu)
    for comp in spectrum["components"]:
        total = total + comp["rms_Nm"] ** 2 * _psd_shape(comp, nu) / comp["shape_integral"]
    return total


def spectrum_amplitudes_Nm(spectrum: dict) -> tuple[np.ndarray, np.ndarray]:
    """(ν_i, a_i): the sinusoids realising the PSD, a_i = sqrt(2 S(ν_i) Δν_i)."""
    nu, dnu = frequency_grid(spectrum)
    return nu, np.sqrt(2.0 * psd_Nm2_per_rad_per_rad(spectrum, nu) * dnu)
