"""The scenario space: a validated space config and what follows from it.

:class:`MonteCarloSpace` holds the derivation of a space config
(:func:`~edcjax.montecarlo.config.derive`: the random leaves, the structural groups, one
validated nominal spec per group) and derives, once, what the other modules read: the
sweep hash (what a resume compares), the windows and loops of every (controller, group),
the rows of a chunk (id × (controller, group)), the spectrum's frequency grid and base
amplitudes, the columns of the per-scenario table, the aggregation speed bins and the
CPU-load model. :func:`load_space` reads one from a TOML file.

Why a module of its own: the space is plain data (numpy, no JAX) that sampling, the sweep
and aggregation all take as their first argument; the sampling and the sweep cache their
compiled programs on it.
"""

from __future__ import annotations

import copy
import functools
import json
from pathlib import Path

import numpy as np

from ..output import config_hash
from ..schema.profile import is_profile
from .config import _NOT_HASHED, MOTOR_KEYS, READS, Group, Variable, derive, spectrum_amplitudes_Nm, windows

__all__ = ["MAX_SPEED", "SLOT_ERROR_COLUMNS", "SPEED", "MonteCarloSpace", "load_space", "profile_columns"]

SPEED = "reference.speed_rad_s"
"""The speed column of the per-scenario table (and the aggregation's bins). With a speed
profile it is the profile's FINAL speed ω_m (the print speed, what ``SpeedProfile.speed_rad_s``
returns), a derived column: the spec has no such key."""

MAX_SPEED = "max_speed_rad_s"
"""With a speed profile: the derived column of each scenario's highest speed (its CPU load is
the load there, the highest update rate)."""

SLOT_ERROR_COLUMNS = {"encoder": ("slot_error_rms_rad", "slot_error_max_abs_rad", "eccentricity_phase_rad"),
                      "baseline": ("baseline_slot_error_rms_rad", "baseline_slot_error_max_abs_rad",
                                   "baseline_eccentricity_phase_rad")}
"""Derived columns of drawn slot errors (``encoder.slot_errors``, ``baseline.slot_errors``):
the realised rms and max |ε| of each scenario's draw and the eccentricity phase. The ε
themselves are reproducible by id (:func:`sample_parameters`: ``encoder.slot_errors_rad``,
``baseline.slot_errors_rad``)."""


def profile_columns(reference: dict) -> tuple[str, ...]:
    """The per-scenario columns of a speed profile's entries (docs/startup.md §1), by their
    dotted paths: ``reference.speeds_rad_s[i]``, then the start form given
    (``reference.hold_s[i]`` or ``reference.ramp_start_rad[i]``), the length form
    (``reference.ramp_s[i]`` or ``reference.ramp_rad[i]``) and K_a if given; () for a
    constant speed."""
    if not is_profile(reference):
        return ()
    cols = []
    for name in ("speeds_rad_s", "hold_s", "ramp_start_rad", "ramp_s", "ramp_rad"):
        cols += [f"reference.{name}[{i}]" for i in range(len(reference.get(name) or ()))]
    if reference.get("acceleration_gain_V_s2_per_rad") is not None:
        cols.append("reference.acceleration_gain_V_s2_per_rad")
    return tuple(cols)


def _loop_kind(controller: str) -> str:
    return "baseline" if controller == "baseline" else "edc"


class MonteCarloSpace:
    """A validated scenario space and what follows from it.

    Args:
        config: a space config, ``{"montecarlo": {...}, "motor": {...}, ...}`` (the TOML's
            ``[montecarlo]`` and scenario tables; :func:`~edcjax.montecarlo.config.validate_space`
            returns one). Validated here.
        fast: cap sizes for CI (:data:`FAST_LIMITS`); same code paths.

    Attributes:
        config: the normalised ``[montecarlo]`` table (fast caps applied), with the sweep's
            ``simulation`` (settle_s, print_s, window_speed_rad_s, dtype, speed fractions).
        variables: the random leaves and structural axes (:class:`Variable`).
        groups: the structural groups (:class:`Group`; one, index 0, without lists).
        nominal_spec: the validated nominal spec of group 0 (what the design uses: K_ff
            and the observer model are the nominal motor's unless given).
        row_keys: the (controller, group) pairs of a chunk's rows, in order.
        sweep_hash: SHA-256 of everything that determines a per-scenario row.
    """

    def __init__(self, config: dict, *, fast: bool = False):
        self.source = json.loads(json.dumps(config))
        d = derive(self.source, fast=fast)
        self._d = d
        self.config = {**d.montecarlo, "simulation": dict(d.simulation)}
        c = self.config
        self.n_scenarios: int = c["n_scenarios"]
        # Capped at the scenario count: 24 scenarios are not padded to a chunk of 1,024.
        self.chunk_size: int = min(c["chunk_size"], c["n_scenarios"])
        self.controllers: tuple[str, ...] = tuple(c["controllers"])
        self.variables: tuple[Variable, ...] = d.variables
        self.groups: tuple[Group, ...] = d.groups
        self.specs: tuple[dict, ...] = tuple(self._design_spec(s, sp) for s, sp in zip(d.specs, d.spectra,
                                                                                       strict=True))
        self.nominal_spec: dict = self.specs[0]
        self.is_profile: bool = is_profile(self.nominal_spec["reference"])
        self.spectra = d.spectra
        self.slot_error_generators: dict = d.slot_errors
        self.axes: tuple[str, ...] = tuple(v.path for v in self.variables if v.structural)
        self.row_keys: tuple[tuple[str, int], ...] = tuple(
            (name, g) for name in self.controllers for g in self.groups_of(name))
        self.sweep_config = {
            "montecarlo": {k: v for k, v in d.montecarlo.items() if k not in _NOT_HASHED},
            "simulation": d.simulation,
            "variables": [[v.path, v.rv] for v in self.variables],
            "specs": list(self.specs),
            "row_keys": [list(k) for k in self.row_keys],
        }
        self.sweep_hash = config_hash(self.sweep_config)
        self.edc_window, self.baseline_window = windows(d.simulation, self.specs[0])
        self._generators: dict = {}

    # --- construction ------------------------------------------------------------------
    @classmethod
    def from_config(cls, config: dict, *, fast: bool = False) -> MonteCarloSpace:
        """The space of a raw config dict (the TOML's tables; other keys are ignored)."""
        from .config import SCENARIO_TABLES

        return cls({k: config[k] for k in ("montecarlo", *SCENARIO_TABLES) if k in config}, fast=fast)

    def _design_spec(self, spec: dict, spectrum: dict | None) -> dict:
        """The nominal spec with what the design takes from the NOMINAL motor made explicit:
        K_ff (eq. 6) of both loops and the baseline's observer model; and the realised
        nominal spectrum (the base amplitudes, zero phases) on the static grid."""
        spec = copy.deepcopy(spec)
        m = spec["motor"]
        k, b, r = m["torque_constant_Nm_per_A"], m["damping_Nms_per_rad"], m["resistance_ohm"]
        kff = k + b * r / k
        spec["controller"].setdefault("feedforward_gain_V_s_per_rad", kff)
        spec["baseline"].setdefault("feedforward_gain_V_s_per_rad", kff)
        spec["baseline"].setdefault("model", {name: m[name] for name in MOTOR_KEYS})
        if is_profile(spec["reference"]):
            # K_a of the acceleration feed-forward (docs/startup.md §1) is the design's too:
            # R J / k of the NOMINAL motor, not of each drawn one (the controller knows no other).
            spec["reference"].setdefault("acceleration_gain_V_s2_per_rad",
                                         r * m["inertia_kgm2"] / k)
        if spectrum is not None:
            nu, amp = spectrum_amplitudes_Nm(spectrum)
            scale = spectrum["level_scale"]["nominal"]
            spec["disturbance"]["spectrum"] = {
                "freq_rad_per_rad": [float(v) for v in nu],
                "base_amplitude_Nm": [float(v) for v in amp],
                "amplitude_Nm": [float(scale * v) for v in amp], "phase_rad": [0.0] * len(amp)}
        else:
            spec["disturbance"]["spectrum"] = {"freq_rad_per_rad": [], "base_amplitude_Nm": [],
                                               "amplitude_Nm": [], "phase_rad": []}
        return spec

    def __repr__(self) -> str:
        return (f"MonteCarloSpace(n_scenarios={self.n_scenarios}, controllers={list(self.controllers)}, "
                f"groups={len(self.groups)}, hash={self.sweep_hash[:12]})")

    # --- groups, loops, windows --------------------------------------------------------
    def groups_of(self, controller: str) -> tuple[int, ...]:
        """The groups ``controller`` runs: those whose axes it does not read are at their
        first value (the baseline ignores ``encoder.ppr``)."""
        reads = READS[_loop_kind(controller)]
        first = {p: self._axis_values(p)[0] for p in self.axes}
        return tuple(g.index for g in self.groups
                     if all(g.values[p] == first[p] for p in self.axes if p not in reads))

    def _axis_values(self, path: str) -> list:
        return next(v.rv["values"] for v in self.variables if v.structural and v.path == path)

    def axes_of(self, controller: str) -> tuple[str, ...]:
        """The structural axes ``controller`` reads."""
        reads = READS[_loop_kind(controller)]
        return tuple(p for p in self.axes if p in reads)

    def spec(self, controller: str, group: int = 0) -> dict:
        """The nominal spec of ``controller`` in ``group`` (controller.type set)."""
        spec = copy.deepcopy(self.specs[group])
        if controller != "baseline":
            spec["controller"]["type"] = controller
        return spec

    def loop(self, controller: str, group: int = 0):
        """The loop that solves ``controller``'s scenarios: TimeDriven for the baseline."""
        from ..builder import loop_from_spec

        return loop_from_spec(self.specs[group], _loop_kind(controller))

    def windows(self, group: int = 0):
        """((n_pulses, settle_pulses), (n_samples, settle_samples)) of ``group``."""
        return windows(self._d.simulation, self.specs[group])

    def window(self, controller: str, group: int = 0):
        """The :class:`~edcjax.loops.Window` of ``controller``'s loop (updates) in ``group``."""
        from ..loops import Window

        edc, base = self.windows(group)
        n, settle = base if controller == "baseline" else edc
        return Window.of(int(n), int(settle))

    @property
    def n_chunks(self) -> int:
        return -(-self.n_scenarios // self.chunk_size)

    # --- columns -----------------------------------------------------------------------
    def variable(self, path: str) -> Variable | None:
        return next((v for v in self.variables if v.path == path), None)

    @functools.cached_property
    def parameter_columns(self) -> tuple[str, ...]:
        """The drawn-leaf and derived columns of the per-scenario table (after id,
        controller, group and the structural columns): every drawn scalar leaf by its
        dotted path (and always the speed and the mean load), ``spectrum_rms_Nm`` with a
        spectrum, ``injected``, then the slot-error columns with slot errors."""
        cols = [SPEED, "disturbance.load_Nm"]
        if self.is_profile:  # every entry of the profile, drawn or not, and its top speed
            cols += [*profile_columns(self.nominal_spec["reference"]), MAX_SPEED]
        for v in self.variables:
            if v.structural or v.path.endswith("slot_errors") or v.path in cols:
                continue
            cols.append(v.column)
        if self.spectra[0] is not None:
            cols.append("spectrum_rms_Nm")
        cols.append("injected")
        for which in ("encoder", "baseline"):
            if which in self.slot_error_generators:
                cols.extend(SLOT_ERROR_COLUMNS[which])
        return tuple(cols)

    def speed_bin_edges(self) -> np.ndarray:
        """Edges of the aggregation speed bins [rad/s] (grid speeds: one bin per value)."""
        c = self.config
        if c["speed_bin_edges_rad_s"] is not None:
            return np.asarray(c["speed_bin_edges_rad_s"], float)
        ref = self.nominal_spec["reference"]
        # A profile's speed column is its final speed ω_m: binned by that entry's draws.
        v = self.variable(f"reference.speeds_rad_s[{len(ref['speeds_rad_s']) - 1}]" if self.is_profile else SPEED)
        rv = v.rv if v is not None else {"distribution": "fixed",
                                         "value": ref["speeds_rad_s"][-1] if self.is_profile else ref["speed_rad_s"]}
        if rv["distribution"] in ("grid", "choice", "fixed") and "delta" not in rv:
            vals = np.unique(rv["values"] if "values" in rv else [rv["value"]])
            if vals.size == 1:
                return np.array([vals[0] * (1 - 1e-9), vals[0] * (1 + 1e-9)])
            mids = 0.5 * (vals[1:] + vals[:-1])
            return np.concatenate([[vals[0] - (mids[0] - vals[0])], mids,
                                   [vals[-1] + (vals[-1] - mids[-1])]])
        lo, hi = rv["support"]
        return np.linspace(lo, hi, c["n_speed_bins"] + 1)

    # --- cpu load: linear in speed (every event rate is const + ∝ ω) -----------------
    @functools.lru_cache(maxsize=None)  # noqa: B019  (a space lives as long as its sweep)
    def _cpu_load_coefficients(self, controller: str, group: int) -> tuple[float, float]:
        from ..cpuload import EventDrivenSpec, TimeDrivenBaselineSpec, baseline_load, edc_load, processor_model

        spec = self.specs[group]
        # The space's [processor] costs when it gives the table (else the model's defaults, as
        # before issue 20); its tasks are not the controllers' load.
        proc = spec.get("processor")
        proc = None if proc is None else processor_model({k: v for k, v in proc.items() if k != "tasks"})
        if controller == "baseline":
            base = TimeDrivenBaselineSpec(Ts_s=spec["baseline"]["sample_period_s"],
                                          ppr=spec["baseline"]["ppr"])
            f = lambda w: baseline_load(w, base, proc)  # noqa: E731
        else:
            edc = EventDrivenSpec(ppr=spec["encoder"]["ppr"])
            f = lambda w: edc_load(w, edc, proc)  # noqa: E731
        l0, l1 = f(0.0), f(1000.0)
        return 100.0 * l0, 100.0 * (l1 - l0) / 1000.0

    def cpu_load_pct(self, controller: str, speed_rad_s, group: int = 0) -> np.ndarray:
        """CPU load [%] of ``controller`` at the reference speeds (:mod:`edcjax.cpuload`)."""
        a, b = self._cpu_load_coefficients(controller, group)
        return a + b * np.asarray(speed_rad_s, dtype=np.float64)


def load_space(path: str | Path, *, fast: bool = False) -> MonteCarloSpace:
    """The scenario space of a TOML config file (its ``[montecarlo]`` and scenario tables)."""
    from ..config import load_toml

    cfg = load_toml(path)
    return MonteCarloSpace.from_config(cfg, fast=fast)
