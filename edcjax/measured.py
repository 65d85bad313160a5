"""Measured disturbances: a logged torque against angle (or time) as a Disturbance and a PSD.

A printer's disturbance is best known from a measurement: the motor current times k_t (or a
torque sensor) logged while the paper path runs at constant speed. This module turns such a
log into the two forms edcjax simulates (docs/modelling.md §6, paper section 3.1: every disturbance is
a function of the angle θ):

- :func:`disturbance_from_samples`: a deterministic :class:`~edcjax.disturbances.Disturbance`
  that reproduces the logged d(θ): its mean load plus a sum of spatial sinusoids
  a_i sin(ν_i θ + φ_i), the representation both jitted loops already evaluate (phasors in the
  event-driven scan, :meth:`Disturbance.stream`).
- :func:`spectrum_from_samples`: the record's one-sided PSD S(ν) [N²·m² per rad/rad], Welch's
  estimate in the spatial domain, as a ``[disturbance.spectrum]`` table, so a sweep draws
  random-phase realisations with the measured PSD (:mod:`edcjax.montecarlo`).

**Units and conventions.** Angles in rad, torque in N·m, time in s; spatial frequencies are
*angular*, ν in rad/rad (a sinusoid sin(ν θ) has period 2π/ν rad), as everywhere in edcjax
(docs/modelling.md §3: the paper's Bode axis in rad⁻¹ read as rad/rad). The PSD is one-sided in ν:
∫₀^∞ S(ν) dν is the variance of the torque about its mean.

**Why a sum of fitted sinusoids (and not an FFT table or a periodic table).** The loops
evaluate only load + sinusoids + sheet trains; a sinusoid costs a phasor rotation per pulse,
so the representation must be short (tens of terms). Keeping the N largest FFT bins of the
record would smear every line that does not sit exactly on the record's harmonic grid 2πk/L
over several bins (rectangular-window leakage: a line between two bins keeps only ≈ 40 % of
its power in the largest), and the FFT's periodic extension would repeat the record with a
jump at its ends. Instead :func:`fit_sines` finds the lines one by one (the peak of a
zero-padded periodogram of the residual, then a joint linear least-squares fit of all
amplitudes and phases), and finally refines every frequency, amplitude and phase together by
nonlinear least squares (:func:`scipy.optimize.least_squares`) on the measured samples
themselves. A true sine sum is then recovered to the noise level, at any frequency, and
outside the record the lines simply continue. What is not a line (broadband noise, the sharp
edges of sheet passing) is left in the residual: the fit reports its RMS
(:attr:`SineFit.rms_error_Nm`), and the PSD (:func:`spectrum_from_samples`) is the tool for
that part.

The module is numpy/scipy/pandas only at import (the CLI validates configs without JAX);
:func:`disturbance_from_samples` imports the JAX side when called.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from .schema import Table, key, option, quantity

__all__ = ["MIN_SAMPLES", "MeasuredDataError", "MeasuredLog", "SineFit", "disturbance_entries_from_table",
           "disturbance_from_samples", "fit_sines", "load_torque_csv", "spectrum_component_from_table",
           "spectrum_from_samples", "uniform_resample", "welch_psd"]

MIN_SAMPLES = 16
"""Fewest samples a record may have: below this neither a sinusoid nor a Welch segment of
more than a few bins can be estimated."""

MAX_TABLE_BINS = 4096
"""Most frequency bins a spectrum table may hold (the ``n_sines`` limit of the Monte Carlo
spectrum grid)."""


class MeasuredDataError(ValueError):
    """A measured record cannot be used. ``key`` names the argument (or config key suffix)
    that is wrong, e.g. ``"torque_column"``; the message is one line."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(message)


# ------------------------------------------------------------------------ reading a log
def load_torque_csv(path, *, angle_column: str | None = None, time_column: str | None = None,
                    torque_column: str = "torque_Nm", speed_rad_s: float | None = None,
                    min_samples: int = MIN_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Read a CSV log of torque against angle or time; return (θ [rad], d [N·m]).

    The file has a header row; the column ``torque_column`` holds the torque in N·m, and
    either ``angle_column`` the motor angle in rad or ``time_column`` the time in s (then the
    log was taken at the constant speed ``speed_rad_s`` and θ = ω·t, the relation of the
    simulations, which start at θ = 0 at t = 0 at the reference speed). With neither column
    named, ``angle_column = "theta_rad"``. Other columns are ignored.

    Raises:
        MeasuredDataError: one line naming the problem: a missing file or column, a value
            that is not a finite number (with its line in the file), angles or times that do
            not strictly increase, fewer than ``min_samples`` rows, a missing speed.
    """
    import pandas as pd

    if angle_column is not None and time_column is not None:
        raise MeasuredDataError("time_column", "give either angle_column or time_column, not both")
    if time_column is None:
        angle_column = angle_column or "theta_rad"
        if speed_rad_s is not None:
            raise MeasuredDataError("speed_rad_s", "is used only with time_column (θ = speed · t); "
                                                   "remove it for a log against angle")
        x_column, x_name = angle_column, "angle_column"
    else:
        if speed_rad_s is None:
            raise MeasuredDataError("speed_rad_s", "is required with time_column (θ = speed_rad_s · t)")
        if not (math.isfinite(speed_rad_s) and speed_rad_s > 0):
            raise MeasuredDataError("speed_rad_s", f"must be a finite speed > 0 rad/s, got {speed_rad_s}")
        x_column, x_name = time_column, "time_column"
    path = Path(path)
    if not path.is_file():
        raise MeasuredDataError("csv", f"{path}: file not found")
    try:
        frame = pd.read_csv(path, skipinitialspace=True, comment="#")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MeasuredDataError("csv", f"{path}: not a readable CSV ({first})") from None
    frame.columns = [str(c).strip() for c in frame.columns]
    for name, column in ((x_name, x_column), ("torque_column", torque_column)):
        if column not in frame.columns:
            raise MeasuredDataError(name, f"{path}: no column {column!r} (the columns are "
                                          f"{', '.join(map(repr, frame.columns))})")
    if len(frame) < min_samples:
        raise MeasuredDataError("csv", f"{path}: {len(frame)} samples, too few (at least {min_samples})")
    values = {}
    for name, column in ((x_name, x_column), ("torque_column", torque_column)):
        v = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            # Data rows count from 1 (the header and comment lines aside).
            first = frame[column].iloc[bad[0]]
            shown = repr(first) if isinstance(first, str) else f"{float(first):g}"
            raise MeasuredDataError(name, f"{path}: column {column!r} has {bad.size} value(s) that "
                                          f"are not finite numbers, the first {shown} in data row "
                                          f"{bad[0] + 1}")
        values[name] = v
    x = values[x_name]
    steps = np.diff(x)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise MeasuredDataError(x_name, f"{path}: column {x_column!r} must strictly increase, but data "
                                        f"row {k + 2} ({x[k + 1]:g}) follows {x[k]:g}")
    theta = x * speed_rad_s if time_column is not None else x
    return theta, values["torque_column"]


def _check_samples(theta_rad, torque_Nm, min_samples: int = MIN_SAMPLES):
    theta = np.asarray(theta_rad, dtype=np.float64).reshape(-1)
    d = np.asarray(torque_Nm, dtype=np.float64).reshape(-1)
    if theta.shape != d.shape:
        raise MeasuredDataError("torque_Nm", f"{d.size} torques for {theta.size} angles")
    if theta.size < min_samples:
        raise MeasuredDataError("theta_rad", f"{theta.size} samples, too few (at least {min_samples})")
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(d))):
        raise MeasuredDataError("torque_Nm", "the samples contain NaN or infinite values")
    if np.any(np.diff(theta) <= 0):
        raise MeasuredDataError("theta_rad", "the angles must strictly increase")
    return theta, d


def uniform_resample(theta_rad, torque_Nm) -> tuple[np.ndarray, np.ndarray, float]:
    """(θ_u, d_u, h): the record linearly interpolated onto a uniform grid of step h, the
    median sample spacing, over the record's span (the FFT and Welch need uniform samples;
    a uniformly sampled record is returned unchanged up to rounding)."""
    theta, d = _check_samples(theta_rad, torque_Nm)
    h = float(np.median(np.diff(theta)))
    n = int(math.floor((theta[-1] - theta[0]) / h * (1 + 1e-12))) + 1
    grid = theta[0] + h * np.arange(n)
    return grid, np.interp(grid, theta, d), h


# ------------------------------------------------------------- deterministic: sinusoids
@dataclass(frozen=True)
class SineFit:
    """A record fitted as load + Σ a_i sin(ν_i θ + φ_i) (:func:`fit_sines`).

    Attributes:
        load_Nm: the mean load d_e.
        amplitude_Nm, freq_rad_per_rad, phase_rad: the sinusoids (arrays of shape (n,)),
            phases referred to θ = 0 (the simulations' start), largest amplitude first.
        rms_error_Nm: RMS of measured − fitted torque over the samples (the reconstruction
            error: the noise plus whatever is not a line).
        record_rms_Nm: RMS of the record about its mean (what a fit with no sinusoid misses).
        span_rad: the angle the record covers; ν below 2π/span (less than one cycle in the
            record) is not fitted: it cannot be told from the load.
    """

    load_Nm: float
    amplitude_Nm: np.ndarray
    freq_rad_per_rad: np.ndarray
    phase_rad: np.ndarray
    rms_error_Nm: float
    record_rms_Nm: float
    span_rad: float
    n_samples: int = field(default=0)

    def sines(self) -> list[dict]:
        """The sinusoids as ``[[disturbance.sine]]`` entries (plain floats)."""
        return [{"amplitude_Nm": float(a), "freq_rad_per_rad": float(nu), "phase_rad": float(p)}
                for a, nu, p in zip(self.amplitude_Nm, self.freq_rad_per_rad, self.phase_rad, strict=True)]

    def torque_Nm(self, theta_rad) -> np.ndarray:
        """The fitted d(θ) in numpy (the same formula as :class:`~edcjax.disturbances.Sinusoids`)."""
        theta = np.asarray(theta_rad, dtype=np.float64)[..., None]
        return self.load_Nm + np.sum(self.amplitude_Nm * np.sin(self.freq_rad_per_rad * theta
                                                                + self.phase_rad), axis=-1)


def _design(theta_c, nus):
    cols = [np.ones_like(theta_c)]
    for nu in nus:
        cols += [np.sin(nu * theta_c), np.cos(nu * theta_c)]
    return np.stack(cols, axis=1)


def _refine(tc, d, coef, nus, nu_lo, nu_hi, scale_d):
    """Nonlinear least squares over (load, b_sin, b_cos, ν) from a linear fit at ``nus``."""
    from scipy.optimize import least_squares

    n = nus.size

    def residual(x):
        return (_design(tc, x[1 + 2 * n:]) @ x[: 1 + 2 * n] - d) / scale_d

    def jacobian(x):
        nu = x[1 + 2 * n:]
        arg = tc[:, None] * nu[None, :]
        s_, c_ = np.sin(arg), np.cos(arg)
        # ∂/∂ν_i of b_s sin(ν t) + b_c cos(ν t) = t (b_s cos(ν t) − b_c sin(ν t)).
        d_nu = tc[:, None] * (x[1:1 + 2 * n:2] * c_ - x[2:2 + 2 * n:2] * s_)
        return np.concatenate([_design(tc, nu), d_nu], axis=1) / scale_d

    x0 = np.concatenate([coef, nus])
    # Levenberg–Marquardt (MINPACK, QR-based): the bounded trust-region method spent its time
    # in an SVD per step (the example log: 1.9 s against 0.4 s on a loaded 2-core machine); a
    # frequency that leaves the search range (or a worse fit) keeps the linear fit instead.
    sol = least_squares(residual, x0, jac=jacobian, method="lm",
                        x_scale=np.concatenate([np.full(1 + 2 * n, scale_d), np.full(n, nu_lo)]),
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100)
    nu_new = sol.x[1 + 2 * n:]
    if (np.any(nu_new < nu_lo) or np.any(nu_new > nu_hi)
            or np.sum(residual(sol.x) ** 2) > np.sum(residual(x0) ** 2)):
        return coef, nus
    return sol.x[: 1 + 2 * n], nu_new


def fit_sines(theta_rad, torque_Nm, *, n_sines: int = 16, max_freq_rad_per_rad: float | None = None,
              false_alarm: float | None = 1e-3, pad: int = 8, refine: bool = True) -> SineFit:
    """Fit load + Σ_{i ≤ n_sines} a_i sin(ν_i θ + φ_i) to a record (module docstring).

    Greedy line search, then a joint refinement:

    1. the residual (initially the record minus its mean) is resampled uniformly
       (:func:`uniform_resample`) and its periodogram, zero-padded ``pad``-fold, gives the
       frequency of the largest remaining line (parabolic interpolation between bins), in
       [2π/span, ``max_freq_rad_per_rad``] (default the Nyquist frequency π/h);
    2. all amplitudes and phases found so far, and the load, are fitted jointly by linear
       least squares on the measured samples (so a later line corrects the earlier ones);
    3. the search stops early when the new peak is not a line but noise: Schuster's
       periodogram test, peak power below μ · ln(K/``false_alarm``), with μ the local mean
       power of the residual's (unpadded) periodogram (median of the 64 bins around the
       peak / ln 2: periodogram ordinates of noise are exponential) and K the number of
       bins searched; white noise alone then adds a spurious line with probability
       ``false_alarm`` (None: always fit ``n_sines``);
    4. after each new line, ``refine`` fits all frequencies, amplitudes and phases together
       by nonlinear least squares (scipy.optimize.least_squares, Levenberg–Marquardt,
       analytic Jacobian; a step that takes a frequency out of the search range is not
       taken), which removes the leakage bias of step 1 before the next peak is looked for.

    Angles are centred on the record's midpoint during the fit (conditioning) and the phases
    are referred back to θ = 0.
    """
    theta, d = _check_samples(theta_rad, torque_Nm)
    if not (isinstance(n_sines, int) and 0 <= n_sines <= 256):
        raise MeasuredDataError("n_sines", f"must be an integer in [0, 256], got {n_sines!r}")
    span = float(theta[-1] - theta[0])
    _, _, h = uniform_resample(theta, d)
    nyquist = math.pi / h
    nu_lo = 2.0 * math.pi / span
    nu_hi = nyquist if max_freq_rad_per_rad is None else float(max_freq_rad_per_rad)
    if not nu_hi > nu_lo:
        raise MeasuredDataError(
            "max_freq_rad_per_rad", f"{nu_hi:g} rad/rad is not above one cycle per record, "
                                    f"2π/span = {nu_lo:g} rad/rad (span {span:g} rad)")
    centre = 0.5 * (theta[0] + theta[-1])
    tc = theta - centre
    mean = float(np.mean(d))
    record_rms = float(np.sqrt(np.mean((d - mean) ** 2)))
    nus: list[float] = []
    coef = np.array([mean])
    resid = d - mean
    tiny = 1e-12 * max(record_rms, np.finfo(float).tiny)
    for _ in range(n_sines):
        if np.sqrt(np.mean(resid ** 2)) <= tiny:
            break
        grid, r_u, _ = uniform_resample(theta, resid)
        n_fft = pad * grid.size
        power = np.abs(np.fft.rfft(r_u, n=n_fft)) ** 2
        nu_bins = 2.0 * math.pi * np.fft.rfftfreq(n_fft, d=h)
        allowed = (nu_bins >= nu_lo) & (nu_bins <= nu_hi)
        for nu in nus:  # a found line is fitted already: do not pick its lobe again
            allowed &= np.abs(nu_bins - nu) > 0.5 * nu_lo
        if not np.any(allowed):
            break
        k = int(np.flatnonzero(allowed)[np.argmax(power[allowed])])
        if false_alarm is not None:
            raw = power[::pad]  # the unpadded periodogram: independent ordinates for noise
            j = k // pad
            local = raw[max(1, j - 32): j + 33]
            mu = float(np.median(local)) / math.log(2.0)
            searched = max(1, int(np.count_nonzero(allowed[::pad])))
            if power[k] < mu * math.log(searched / false_alarm):
                break
        nu_new = float(nu_bins[k])
        if 0 < k < power.size - 1:  # parabolic peak interpolation (in log power)
            a, b, c = np.log(power[k - 1: k + 2] + 1e-300)
            denom = a - 2 * b + c
            if denom < 0:
                nu_new += float(0.5 * (a - c) / denom) * (nu_bins[1] - nu_bins[0])
        nus.append(float(np.clip(nu_new, nu_lo, nu_hi)))
        coef, *_ = np.linalg.lstsq(_design(tc, nus), d, rcond=None)
        if refine:
            coef, nu_ref = _refine(tc, d, coef, np.asarray(nus), nu_lo, nu_hi,
                                   max(record_rms, abs(mean), np.finfo(float).tiny))
            nus = [float(v) for v in nu_ref]
        resid = d - _design(tc, nus) @ coef
    nu_arr = np.asarray(nus, dtype=np.float64)
    b_sin, b_cos = coef[1::2], coef[2::2]
    amp = np.hypot(b_sin, b_cos)
    # b_s sin(ν(θ − c)) + b_c cos(ν(θ − c)) = a sin(νθ + φ), φ = atan2(b_c, b_s) − ν c.
    phase = np.mod(np.arctan2(b_cos, b_sin) - nu_arr * centre, 2.0 * math.pi)
    order = np.argsort(-amp, kind="stable")
    fit = SineFit(load_Nm=float(coef[0]), amplitude_Nm=amp[order], freq_rad_per_rad=nu_arr[order],
                  phase_rad=phase[order], rms_error_Nm=0.0, record_rms_Nm=record_rms, span_rad=span,
                  n_samples=int(theta.size))
    err = float(np.sqrt(np.mean((d - fit.torque_Nm(theta)) ** 2)))
    return SineFit(**{**fit.__dict__, "rms_error_Nm": err})


def disturbance_from_samples(theta_rad, torque_Nm, *, n_sines: int = 16,
                             max_freq_rad_per_rad: float | None = None, return_fit: bool = False):
    """A :class:`~edcjax.disturbances.Disturbance` reproducing a measured d(θ).

    The load and ``n_sines`` sinusoids of :func:`fit_sines`; with ``return_fit`` also the
    :class:`SineFit` (its ``rms_error_Nm`` is the reconstruction error on the samples).
    """
    from .disturbances import Disturbance

    fit = fit_sines(theta_rad, torque_Nm, n_sines=n_sines, max_freq_rad_per_rad=max_freq_rad_per_rad)
    dist = Disturbance.build(load_Nm=fit.load_Nm, sines=fit.sines())
    return (dist, fit) if return_fit else dist


# ------------------------------------------------------------------ stochastic: the PSD
def welch_psd(theta_rad, torque_Nm, *, segment_rad: float | None = None,
              n_segments: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(ν [rad/rad], S(ν) [N²·m² per rad/rad]): Welch's one-sided PSD of the record in ν.

    :func:`scipy.signal.welch` on the uniformly resampled record (Hann window, 50 % overlap,
    each segment's mean removed) at the sampling rate 1/h samples per rad gives P(f) per
    cycle/rad at f cycles/rad; in angular spatial frequency ν = 2π f the density is
    S(ν) = P(f)/2π, so ∫ S dν = ∫ P df is the variance about the mean. Segments are
    ``segment_rad`` long (default: the length that gives ``n_segments`` half-overlapping
    segments, rounded down to an even sample count); the bin spacing, the resolution, is
    Δν = 2π/segment_rad.
    """
    from scipy.signal import welch

    grid, d_u, h = uniform_resample(theta_rad, torque_Nm)
    if segment_rad is None:
        if not (isinstance(n_segments, int) and n_segments >= 1):
            raise MeasuredDataError("n_segments", f"must be an integer >= 1, got {n_segments!r}")
        nperseg = int(2 * grid.size // (n_segments + 1))
        nperseg -= nperseg % 2  # even: the last bin is the Nyquist frequency π/h
    else:
        if not (math.isfinite(segment_rad) and segment_rad > 0):
            raise MeasuredDataError("segment_rad", f"must be a finite angle > 0 rad, got {segment_rad}")
        nperseg = int(round(segment_rad / h))
    if nperseg > grid.size:
        raise MeasuredDataError("segment_rad", f"a segment of {nperseg * h:g} rad is longer than the "
                                               f"record ({(grid.size - 1) * h:g} rad)")
    if nperseg < MIN_SAMPLES:
        raise MeasuredDataError("segment_rad", f"a segment of {nperseg} samples ({nperseg * h:g} rad) is too "
                                               f"short (at least {MIN_SAMPLES} samples)")
    f, p = welch(d_u, fs=1.0 / h, window="hann", nperseg=nperseg, noverlap=nperseg // 2,
                 detrend="constant", scaling="density", return_onesided=True)
    return 2.0 * math.pi * f, p / (2.0 * math.pi)


def spectrum_from_samples(theta_rad, torque_Nm, *, segment_rad: float | None = None, n_segments: int = 8,
                          freq_min_rad_per_rad: float | None = None,
                          freq_max_rad_per_rad: float | None = None) -> dict:
    """The record's Welch PSD as a raw ``[disturbance.spectrum]`` table (TOML-able dict).

    One ``shape = "table"`` component holds the Welch bins (ν_k, S_k) (:func:`welch_psd`)
    from the first bin above 0 (the mean is the load, ``disturbance.load_Nm``) up to the
    Nyquist frequency, or within [``freq_min_rad_per_rad``, ``freq_max_rad_per_rad``]; the
    grid has one sinusoid per bin, centred on it (``grid = "linear"``, cells of the Welch
    spacing Δν), so the sweep's sinusoid i has amplitude sqrt(2 S_k Δν) and a uniform random
    phase: its variance Σ S_k Δν is the Welch estimate of the record's variance in that band.

    Write it into a config as ``[disturbance.spectrum]``; the
    ``shape = "measured"`` component of a config computes the same S(ν) from a CSV.
    """
    nu, s = welch_psd(theta_rad, torque_Nm, segment_rad=segment_rad, n_segments=n_segments)
    dnu = float(nu[1] - nu[0])
    keep = nu > 0
    if freq_min_rad_per_rad is not None:
        keep &= nu >= freq_min_rad_per_rad
    if freq_max_rad_per_rad is not None:
        keep &= nu <= freq_max_rad_per_rad
    if not np.any(keep):
        raise MeasuredDataError("freq_min_rad_per_rad", f"no Welch bin (spacing {dnu:g} rad/rad, up to "
                                                        f"{nu[-1]:g}) in the requested band")
    nu_k, s_k = nu[keep], s[keep]
    if nu_k.size > MAX_TABLE_BINS:
        raise MeasuredDataError("freq_max_rad_per_rad",
                                f"{nu_k.size} Welch bins in the band, over {MAX_TABLE_BINS}: give a lower "
                                f"freq_max_rad_per_rad or a shorter segment_rad")
    return {
        "n_sines": int(nu_k.size),
        "freq_min_rad_per_rad": float(max(nu_k[0] - 0.5 * dnu, 0.0)),
        "freq_max_rad_per_rad": float(nu_k[-1] + 0.5 * dnu),
        "grid": "linear",
        "component": [{"shape": "table", "freq_rad_per_rad": [float(v) for v in nu_k],
                       "psd_Nm2_per_rad_per_rad": [float(v) for v in s_k]}],
    }


# ------------------------------------------------------------------ config hook-ups
# The config tables are declared once, as pydantic models: the ``measured_*`` keys of
# ``[disturbance]`` in :class:`edcjax.schema.scenario.Disturbance`, a ``shape = "measured"``
# spectrum component's keys here (:class:`MeasuredLog`). The hooks below read an already
# validated table by attribute; they only add what a model cannot check: the file itself.
class MeasuredLog(Table):
    """The keys of a logged torque (a CSV of torque against angle or time), as a spectrum
    component ``shape = "measured"`` names them (a component model subclasses it and adds its
    own keys, e.g. ``rms_Nm``)."""

    csv: str = option(..., description="the log (CSV; relative to the config file)")
    angle_column: str | None = option(None, description='the motor-angle column [rad] (default "theta_rad")')
    time_column: str | None = option(None, description="or a time column [s], with speed_rad_s (θ = ω·t)")
    speed_rad_s: float | None = quantity(None, unit="rad/s", gt=0,
                                         description="the constant speed of a time-stamped log")
    torque_column: str = option("torque_Nm", description="the torque column [N·m]")
    segment_rad: float | None = quantity(
        None, unit="rad", gt=0, description="Welch segment length; default 8 half-overlapping segments")


def _read_log(prefix: str, names: str, *, csv: str, angle_column: str | None, time_column: str | None,
              torque_column: str, speed_rad_s: float | None):
    """(θ, d, path) of a log; a MeasuredDataError becomes a ConfigError naming the key
    ``prefix.names + key`` (``names``: the key prefix, ``"measured_"`` in ``[disturbance]``)."""
    from .config import ConfigError

    try:
        theta, d = load_torque_csv(csv, angle_column=angle_column, time_column=time_column,
                                   torque_column=torque_column, speed_rad_s=speed_rad_s)
    except MeasuredDataError as exc:
        raise ConfigError(key(prefix, names + exc.key), str(exc)) from None
    return theta, d, csv


def disturbance_entries_from_table(table, dist: dict, prefix: str = "disturbance") -> None:
    """``[disturbance] measured_csv = ...``: add the fitted load and sinusoids to ``dist``.

    ``table`` is the validated ``[disturbance]`` table (:class:`edcjax.schema.scenario.Disturbance`:
    ``measured_csv``, ``measured_angle_column`` or ``measured_time_column`` with
    ``measured_speed_rad_s``, ``measured_torque_column``, ``measured_n_sines``,
    ``measured_max_freq_rad_per_rad`` (absent: the record's Nyquist frequency),
    ``measured_false_alarm``). The record's mean becomes ``load_Nm`` (so ``load_Nm`` itself
    is refused: it would be counted twice); ``[[disturbance.sine]]`` and
    ``[[disturbance.sheets]]`` entries add to the fitted ones. ``dist["measured"]`` records
    the file, the fitted line count and the reconstruction error.
    """
    from .config import ConfigError

    if table.given("load_Nm"):
        raise ConfigError(key(prefix, "load_Nm"), "cannot be given with measured_csv: the measured "
                                                  "record's mean is the load")
    theta, d, path = _read_log(prefix, "measured_", csv=table.measured_csv,
                               angle_column=table.measured_angle_column,
                               time_column=table.measured_time_column,
                               torque_column=table.measured_torque_column,
                               speed_rad_s=table.measured_speed_rad_s)
    try:
        fit = fit_sines(theta, d, n_sines=table.measured_n_sines,
                        max_freq_rad_per_rad=table.measured_max_freq_rad_per_rad,
                        false_alarm=table.measured_false_alarm)
    except MeasuredDataError as exc:
        raise ConfigError(key(prefix, "measured_" + exc.key), str(exc)) from None
    dist["load_Nm"] = fit.load_Nm
    dist["sine"] = fit.sines() + dist["sine"]
    dist["measured"] = {"csv": Path(path).name, "n_samples": fit.n_samples, "span_rad": fit.span_rad,
                        "n_sines": len(fit.amplitude_Nm), "rms_error_Nm": fit.rms_error_Nm,
                        "record_rms_Nm": fit.record_rms_Nm}


def spectrum_component_from_table(table: MeasuredLog, prefix: str) -> dict:
    """A ``shape = "measured"`` spectrum component: the Welch PSD of the CSV of ``table``
    (a validated :class:`MeasuredLog`). Returns the normalised component: the Welch table
    (ν, S(ν)); the caller rescales it to its ``rms_Nm`` if given."""
    from .config import ConfigError

    theta, d, path = _read_log(prefix, "", csv=table.csv, angle_column=table.angle_column,
                               time_column=table.time_column, torque_column=table.torque_column,
                               speed_rad_s=table.speed_rad_s)
    try:
        nu, s = welch_psd(theta, d, segment_rad=table.segment_rad)
    except MeasuredDataError as exc:
        raise ConfigError(key(prefix, exc.key), str(exc)) from None
    return {"shape": "measured", "source": Path(path).name,
            "freq_rad_per_rad": [float(v) for v in nu], "psd_Nm2_per_rad_per_rad": [float(v) for v in s]}
