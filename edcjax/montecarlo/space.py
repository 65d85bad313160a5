"""The scenario space: a validated ``[montecarlo]`` table and what follows from it.

:class:`MonteCarloSpace` holds the normalised config
(:func:`~edcjax.montecarlo.config.validate_config`) and derives, once, what the other
modules read: the sweep hash (what a resume compares), the windows of both loops, the spectrum's frequency grid and base
amplitudes, whether slot errors are simulated, the columns of sampled parameters in the
per-scenario table, the aggregation speed bins and the CPU-load model. :func:`load_space`
reads one from a TOML file.

Why a module of its own: the space is plain data (numpy, no JAX) that sampling, the sweep
and aggregation all take as their first argument; the sampling and the sweep cache their
compiled programs on it.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ..output import config_hash
from .config import (
    _NOT_HASHED, MOTOR_KEYS, _apply_fast, spectrum_amplitudes_Nm, validate_config, windows,
)

__all__ = ["PARAMETER_COLUMNS", "SLOT_ERROR_COLUMNS", "MonteCarloSpace", "load_space"]

PARAMETER_COLUMNS = ("speed_rad_s", *MOTOR_KEYS, "load_Nm", "sheet_torque_Nm", "first_sheet_rad",
                     "spectrum_scale", "spectrum_rms_Nm", "injected")
"""Sampled parameters in the per-scenario table (the phases are reproducible by id)."""
SLOT_ERROR_COLUMNS = ("slot_error_rms_rad", "slot_error_max_abs_rad", "eccentricity_phase_rad",
                      "baseline_slot_error_rms_rad", "baseline_slot_error_max_abs_rad",
                      "baseline_eccentricity_phase_rad")
"""Added after :data:`PARAMETER_COLUMNS` when the space has ``[montecarlo.encoder]``: the
realised rms and max |ε| of each scenario's drawn slot errors and the eccentricity phase,
for the event-driven encoder and (``baseline_``) the baseline's. The ε themselves are
reproducible by id (:func:`sample_parameters`: ``slot_errors_rad``,
``baseline_slot_errors_rad``)."""


class MonteCarloSpace:
    """A validated scenario space (the normalised ``[montecarlo]`` table) and what follows.

    Args:
        config: the output of :func:`validate_config` (see :meth:`from_table` for a raw table).
        fast: cap sizes for CI (:data:`FAST_LIMITS`); same code paths.

    Attributes:
        config: the normalised table (fast caps applied).
        sweep_hash: SHA-256 of everything that determines a per-scenario row (the config
            without :data:`_NOT_HASHED` keys); stored in ``DIR/chunks/manifest.json``.
        edc_window, baseline_window: (n_updates, settle_updates) of each loop.
    """

    def __init__(self, config: dict, *, fast: bool = False):
        cfg = config
        self.config = _apply_fast(cfg) if fast else json.loads(json.dumps(cfg))
        c = self.config
        self.n_scenarios: int = c["n_scenarios"]
        # Capped at the scenario count: 24 scenarios are not padded to a chunk of 1,024.
        # (The config keeps its chunk_size, so the sweep hash does not change.)
        self.chunk_size: int = min(c["chunk_size"], c["n_scenarios"])
        self.controllers: tuple[str, ...] = tuple(c["controllers"])
        self.sweep_config = {k: v for k, v in c.items() if k not in _NOT_HASHED}
        self.sweep_hash = config_hash(self.sweep_config)
        self.edc_window, self.baseline_window = windows(c)
        if c["spectrum"] is not None:
            nu, amp = spectrum_amplitudes_Nm(c["spectrum"])
        else:
            nu, amp = np.zeros(0), np.zeros(0)
        self.freq_rad_per_rad: tuple[float, ...] = tuple(float(v) for v in nu)
        self.base_amplitude_Nm = amp
        enc = c.get("encoder")
        self.slot_errors: bool = enc is not None and (
            enc["slot_error_rms_rad"] > 0 or enc["eccentricity_rad"] > 0)
        """Whether the simulators get drawn slot errors (else the ideal-encoder fast path)."""
        self.parameter_columns: tuple[str, ...] = PARAMETER_COLUMNS + (
            SLOT_ERROR_COLUMNS if enc is not None else ())
        """The sampled-parameter columns of this space's per-scenario table."""
        self._generators: dict = {}

    @classmethod
    def from_table(cls, table: dict, *, fast: bool = False) -> MonteCarloSpace:
        """Validate a raw ``[montecarlo]`` table (:func:`validate_config`) and build the space."""
        return cls(validate_config(table), fast=fast)

    def __repr__(self) -> str:
        return (f"MonteCarloSpace(n_scenarios={self.n_scenarios}, controllers={list(self.controllers)}, "
                f"hash={self.sweep_hash[:12]})")

    def loop(self, controller: str):
        """The loop that solves ``controller``'s scenarios: TimeDriven for the baseline."""
        from ..loops import EventDriven, TimeDriven

        sim = self.config["simulation"]
        fractions = {"min_speed_fraction": float(sim["min_speed_fraction"]),
                     "max_speed_fraction": float(sim["max_speed_fraction"])}
        if controller == "baseline":
            b = self.config["baseline"]
            return TimeDriven(sample_period_s=float(b["sample_period_s"]),
                              substeps=int(b["substeps"]), **fractions)
        return EventDriven(substeps=int(self.config["edc"]["substeps"]), **fractions)

    def window(self, controller: str):
        """The :class:`~edcjax.loops.Window` of ``controller``'s loop (updates)."""
        from ..loops import Window

        n, settle = self.baseline_window if controller == "baseline" else self.edc_window
        return Window.of(int(n), int(settle))

    @property
    def n_chunks(self) -> int:
        return -(-self.n_scenarios // self.chunk_size)

    def speed_bin_edges(self) -> np.ndarray:
        """Edges of the aggregation speed bins [rad/s] (grid speeds: one bin per value)."""
        c = self.config
        if c["speed_bin_edges_rad_s"] is not None:
            return np.asarray(c["speed_bin_edges_rad_s"], float)
        rv = c["speed_rad_s"]
        if rv["distribution"] in ("grid", "choice", "fixed"):
            vals = np.unique(rv["values"] if "values" in rv else [rv["value"]])
            if vals.size == 1:
                return np.array([vals[0] * (1 - 1e-9), vals[0] * (1 + 1e-9)])
            mids = 0.5 * (vals[1:] + vals[:-1])
            return np.concatenate([[vals[0] - (mids[0] - vals[0])], mids,
                                   [vals[-1] + (vals[-1] - mids[-1])]])
        lo, hi = rv["support"]
        return np.linspace(lo, hi, c["n_speed_bins"] + 1)

    # --- cpu load: linear in speed (every event rate is const + ∝ ω) -----------------
    @functools.cached_property
    def _cpu_load_coefficients(self) -> dict[str, tuple[float, float]]:
        from ..cpuload import EventDrivenSpec, TimeDrivenBaselineSpec, baseline_load, edc_load

        out = {}
        edc = EventDrivenSpec(ppr=self.config["edc"]["ppr"])
        b = self.config["baseline"]
        base = TimeDrivenBaselineSpec(Ts_s=b["sample_period_s"], ppr=b["ppr"])
        for name in self.controllers:
            f = (lambda w: edc_load(w, edc)) if name != "baseline" else (lambda w: baseline_load(w, base))
            l0, l1 = f(0.0), f(1000.0)
            out[name] = (100.0 * l0, 100.0 * (l1 - l0) / 1000.0)
        return out

    def cpu_load_pct(self, controller: str, speed_rad_s) -> np.ndarray:
        """CPU load [%] of ``controller`` at the reference speeds (:mod:`edcjax.cpuload`)."""
        a, b = self._cpu_load_coefficients[controller]
        return a + b * np.asarray(speed_rad_s, dtype=np.float64)


def load_space(path: str | Path, *, fast: bool = False) -> MonteCarloSpace:
    """The scenario space of a TOML config file (its ``[montecarlo]`` table)."""
    from ..config import load_toml

    cfg = load_toml(path)
    return MonteCarloSpace.from_table(cfg.get("montecarlo"), fast=fast)
