"""Monte Carlo robustness analysis: scenario spaces, sampling on the device, sharded sweeps.

A **scenario space** (the ``[montecarlo]`` table of a TOML config, see
:func:`validate_config` for the schema) describes random plants, speeds and disturbances:
motor tolerances around a nominal motor, the reference speed, the mean load, a random
spatial disturbance spectrum, and random sheet passing. Every scenario id is run with
every controller of ``controllers`` (H_c1, H_c2 and the observer-based baseline), on the
*same* plant and disturbance (a paired comparison). Each controller's feed-forward K_ff
(eq. 6) and the baseline's observer model use the **nominal** motor; the plant is the
perturbed one.

**Reproducibility.** Scenario ``i`` draws all of its randomness from
``jax.random.fold_in(jax.random.key(seed), i)`` (each parameter from a further
``fold_in`` with a fixed tag of its name), on the device. Results therefore do not
depend on how the ids are cut into chunks, nor on the device count, and any scenario can
be re-run alone (:func:`scenario`, :func:`rerun`). They are even *bit*-identical: every
chunk is padded (by repeating its last id) to the same size, a multiple of
``LANE_PAD · n_devices``, so each scenario is computed by the same vectorised machine
code whatever its position in a chunk. (XLA:CPU may compute a batch of one, or the
remainder of a vector loop, with other instructions, which changes the last bits; this
was measured, and tests/test_montecarlo.py checks chunk sizes 1, 7, N and 1 vs 2 devices.)

**Execution.** :func:`run_sweep` cuts the ids into chunks of ``chunk_size`` (memory stays
bounded whatever ``n_scenarios``), generates each chunk on the device, runs it vmapped and
sharded over all local devices (:func:`edcjax.sharding.shard_batch`, XLA SPMD), keeps
only the per-scenario summaries, and writes each finished chunk atomically to
``DIR/chunks/chunk_XXXXX.parquet``. A killed sweep resumes from its finished chunks
(``resume=True``) and refuses to resume when the sweep's config hash differs from the one
in ``DIR/chunks/manifest.json``; a chunk file that fails its verification (see
**Integrity** below) is recomputed.

**Multi-host.** Call ``jax.distributed.initialize()`` in every process first, then
:func:`run_sweep` with the same space and a *shared* directory in every process. Process
``p`` of ``P`` (``jax.process_index()``, ``jax.process_count()``) runs chunks ``p::P`` on its
own local devices; there is no communication between hosts except two barriers
(``jax.experimental.multihost_utils.sync_global_devices``): after process 0 has prepared
the chunk directory, and before process 0 reads all chunks and writes the tables.

**Tables.** :func:`collect` concatenates the chunks into the per-scenario table (one row
per id × controller) and :func:`aggregate` makes the per controller × speed-bin table:
quantiles of the deviation over the *valid* scenarios (status ok: every failure, a stall,
an over-speed or a non-finite state, is left out, the same way for every controller), the
pass rate against the spec, and counts of valid scenarios and of failures by status.
Empty groups are dropped; a group without any valid scenario reports ``n_valid = 0`` and
null deviation quantiles and means (:data:`QUANTILE_SENTINEL`, NaN in pandas: null in
Parquet and JSON, an empty field in CSV, ``null`` in Markdown). No other column is ever
null.

**Integrity.** Every chunk file carries an integrity record in its Parquet key-value
metadata (key ``edcjax.chunk``: id range, row count, sweep hash and the SHA-256 of its
rows), written atomically with the rows. A resume verifies each chunk file and
recomputes any that fails, with one line on stderr saying which and why; the final
table is checked to hold every (id, controller) exactly once.

Example (``run_sweep(space, "results/mc")`` would run it; ``rerun(space, 3)`` re-runs id 3):
    >>> space = MonteCarloSpace.from_table({"n_scenarios": 100, "chunk_size": 32,
    ...     "controllers": ["Hc2", "baseline"], "simulation": {"settle_s": 0.2, "print_s": 0.3}})
    >>> space.n_chunks, space.edc_window, space.baseline_window   # (pulses, settle), (samples, settle)
    (4, (40, 16), (125, 50))
"""

from __future__ import annotations

import collections
import functools
import hashlib
import io
import itertools
import json
import math
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .config import Checker, ConfigError
from .disturbances import Disturbance, SheetTrain, Sinusoids, sheet_profile
from .output import atomic_write_bytes, atomic_write_text, config_hash, manifest
from .status import Status, status_message

__all__ = [
    "CONTROLLERS",
    "LANE_PAD",
    "MAX_SCENARIOS",
    "QUANTILE_SENTINEL",
    "GridSpectrumDisturbance",
    "MonteCarloSpace",
    "SweepResult",
    "aggregate",
    "chunk_ids",
    "chunks_for_process",
    "collect",
    "load_space",
    "rerun",
    "run_sweep",
    "sample_parameters",
    "scenario",
    "scenario_spec",
    "scenarios",
    "validate_config",
]

from .montecarlo_config import *  # noqa: F401,F403  (validation, re-exported)
from .montecarlo_config import (  # noqa: F401  (private names used below)
    _NOT_HASHED, _apply_fast, _ceil,
)

# Test hook: called as hook(chunk_index) after each chunk file is written (None: nothing).
_chunk_written_hook = None



# =========================================================================== the space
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

    @property
    def n_chunks(self) -> int:
        return -(-self.n_scenarios // self.chunk_size)

    @property
    def dtype(self):
        return jnp.float32 if self.config["simulation"]["dtype"] == "float32" else jnp.float64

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
        from .cpuload import EventDrivenSpec, TimeDrivenBaselineSpec, baseline_load, edc_load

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
    from .config import load_toml

    cfg = load_toml(path)
    return MonteCarloSpace.from_table(cfg.get("montecarlo"), fast=fast)


# =========================================================================== disturbance
class GridSpectrumDisturbance(eqx.Module):
    """d(θ) = load + Σ_i a_i sin(ν_i θ + φ_i) + one sheet train, with a *static* ν grid.

    The same torque as the equivalent :class:`~edcjax.disturbances.Disturbance`
    (:meth:`to_disturbance`), evaluated faster on the simulator's θ grid: the frequencies
    are static, so sin(ν_i θ) and cos(ν_i θ) on the grid do not depend on the scenario and
    are computed once per batch; each scenario then contributes one coefficient vector
    (a_i cos φ_i, a_i sin φ_i), and under ``vmap`` the sum becomes a single matrix
    product over the whole batch (7× faster than per-scenario sines with 32 sinusoids).

    Attributes (per scenario; arrays of shape (n_sines,) for amplitude and phase):
        load_Nm: mean load d_e. amplitude_Nm, phase_rad: a_i, φ_i.
        sheet_*: the sheet train (torque, pitch, nip length, entry/exit widths, first sheet
            position), as in :class:`~edcjax.disturbances.SheetTrain`.
        freq_rad_per_rad: ν_i (static). edge_shape: sheet edge shape, None without sheets.
    """

    load_Nm: jnp.ndarray
    amplitude_Nm: jnp.ndarray
    phase_rad: jnp.ndarray
    sheet_torque_Nm: jnp.ndarray
    sheet_pitch_rad: jnp.ndarray
    sheet_nip_length_rad: jnp.ndarray
    sheet_entry_width_rad: jnp.ndarray
    sheet_exit_width_rad: jnp.ndarray
    first_sheet_rad: jnp.ndarray
    freq_rad_per_rad: tuple[float, ...] = eqx.field(static=True, default=())
    edge_shape: str | None = eqx.field(static=True, default=None)

    def _coefficients(self, dtype):
        """(a_i cos φ_i, a_i sin φ_i): sin(ν θ + φ) = sin(ν θ) cos φ + cos(ν θ) sin φ."""
        return ((self.amplitude_Nm * jnp.cos(self.phase_rad)).astype(dtype),
                (self.amplitude_Nm * jnp.sin(self.phase_rad)).astype(dtype))

    def _sines_on_shared_grid(self, theta):
        """Σ a_i sin(ν_i θ + φ_i) for a θ grid that is the same for every scenario.

        sin(ν_i θ) and cos(ν_i θ) do not depend on the scenario; the 2-D matrix-vector
        product becomes one (N, 2c) × (2c, B) GEMM under vmap.
        """
        if not self.freq_rad_per_rad:
            return jnp.zeros_like(theta)
        nu = jnp.asarray(self.freq_rad_per_rad, theta.dtype)
        arg = theta.reshape(-1)[:, None] * nu  # (N, c)
        basis = jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)
        cs, cc = self._coefficients(theta.dtype)
        return (basis @ jnp.concatenate([cs, cc])).reshape(theta.shape)

    def _sines(self, theta):
        """Σ a_i sin(ν_i θ + φ_i) at angles that may differ per scenario (the baseline's stages).

        On a linear frequency grid ν_i = ν_0 + i Δν the terms are rotated along with
        z_i = exp(j ν_i θ) = z_0 · w^i, w = exp(j Δν θ): four trigonometric calls per angle
        instead of one per sinusoid (the rounding error grows like i · eps).
        """
        nus = self.freq_rad_per_rad
        if not nus:
            return jnp.zeros_like(theta)
        cs, cc = self._coefficients(theta.dtype)
        step = (nus[-1] - nus[0]) / (len(nus) - 1) if len(nus) > 1 else 0.0
        linear = len(nus) > 2 and all(
            abs((nus[i + 1] - nus[i]) - step) <= 1e-9 * abs(step) for i in range(len(nus) - 1))
        if not linear:
            nu = jnp.asarray(nus, theta.dtype)
            arg = theta[..., None] * nu
            return jnp.sum(cs * jnp.sin(arg) + cc * jnp.cos(arg), axis=-1)
        a0, a1 = nus[0] * theta, step * theta
        re, im = jnp.cos(a0), jnp.sin(a0)
        wr, wi = jnp.cos(a1), jnp.sin(a1)
        acc = cs[..., 0] * im + cc[..., 0] * re
        for i in range(1, len(nus)):  # static, unrolled: a chain of FMAs per scenario
            re, im = re * wr - im * wi, re * wi + im * wr
            acc = acc + cs[..., i] * im + cc[..., i] * re
        return acc

    def _sheets(self, theta):
        if self.edge_shape is None:
            return jnp.zeros_like(theta)
        # The same centred-ramp profile as SheetTrain (edge ramps centred on the edges).
        return sheet_profile(theta, self.sheet_torque_Nm, self.sheet_pitch_rad,
                             self.sheet_nip_length_rad, self.sheet_entry_width_rad,
                             self.sheet_exit_width_rad, self.first_sheet_rad, self.edge_shape)

    def torque_Nm(self, theta_rad):
        """d(θ) [N·m] at any array of angles."""
        theta = jnp.asarray(theta_rad)
        return self.load_Nm + self._sines(theta) + self._sheets(theta)

    def torque_on_grid_Nm(self, theta_start_rad, offsets_rad):
        """d on the product grid θ_k + o_j, shape (n, m): what the spatial scan consumes.

        The grid must be the same for every scenario of a batch (it is: the pulse grid).
        """
        theta = jnp.asarray(theta_start_rad)[:, None] + jnp.asarray(offsets_rad)[None, :]
        return self.load_Nm + self._sines_on_shared_grid(theta) + self._sheets(theta)

    def to_disturbance(self) -> Disturbance:
        """The equivalent :class:`~edcjax.disturbances.Disturbance` (one unbatched scenario)."""
        one = lambda x: jnp.reshape(jnp.asarray(x), (1,))
        dtype = jnp.result_type(self.load_Nm)
        if self.edge_shape is None:
            e = jnp.zeros((0,), dtype)
            sheets = SheetTrain(e, e, e, e, e, e, edge_shape=())
        else:
            sheets = SheetTrain(
                torque_Nm=one(self.sheet_torque_Nm), pitch_rad=one(self.sheet_pitch_rad),
                nip_length_rad=one(self.sheet_nip_length_rad),
                entry_width_rad=one(self.sheet_entry_width_rad),
                exit_width_rad=one(self.sheet_exit_width_rad),
                first_sheet_rad=one(self.first_sheet_rad), edge_shape=(self.edge_shape,),
            )
        return Disturbance(
            load_Nm=jnp.asarray(self.load_Nm),
            sines=Sinusoids(jnp.asarray(self.amplitude_Nm),
                            jnp.asarray(self.freq_rad_per_rad, dtype), jnp.asarray(self.phase_rad)),
            sheets=sheets,
        )


# =========================================================================== sampling
def _tag(name: str) -> int:
    """A fixed 31-bit tag per parameter: adding a parameter never shifts the others' streams."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def _draw(rv: dict, key, i, dtype):
    d = rv["distribution"]
    if d == "fixed":
        return jnp.asarray(rv["value"], dtype)
    if d == "uniform":
        return jax.random.uniform(key, (), dtype, rv["min"], rv["max"])
    if d == "loguniform":
        return jnp.exp(jax.random.uniform(key, (), dtype, math.log(rv["min"]), math.log(rv["max"])))
    if d == "normal":
        t = rv["truncate_sigma"]
        return rv["mean"] + rv["std"] * jax.random.truncated_normal(key, -t, t, (), dtype)
    values = jnp.asarray(rv["values"], dtype)
    if d == "grid":
        return values[i % values.shape[0]]
    return values[jax.random.randint(key, (), 0, values.shape[0])]


def _sample_one(cfg: dict, base_amp, base_key, i, dtype):
    key = jax.random.fold_in(base_key, i)

    def k(name):
        return jax.random.fold_in(key, _tag(name))

    p: dict[str, Any] = {"speed_rad_s": _draw(cfg["speed_rad_s"], k("speed_rad_s"), i, dtype)}
    for name in MOTOR_KEYS:
        tol = cfg["tolerance"][name]
        nominal = jnp.asarray(cfg["motor"][name], dtype)
        if tol["distribution"] == "uniform":
            delta = jax.random.uniform(k("motor." + name), (), dtype, -1.0, 1.0)
        elif tol["distribution"] == "normal":
            t = tol["truncate_sigma"]
            delta = jax.random.truncated_normal(k("motor." + name), -t, t, (), dtype)
        else:
            delta = jnp.zeros((), dtype)
        p[name] = nominal + tol["abs"] * delta
    if cfg["inject_stall_ids"]:
        injected = jnp.any(i == jnp.asarray(np.asarray(cfg["inject_stall_ids"], np.uint32)))
    else:
        injected = jnp.zeros((), bool)
    load = _draw(cfg["load_Nm"], k("load_Nm"), i, dtype)
    p["load_Nm"] = jnp.where(injected, jnp.asarray(cfg["inject_stall_load_Nm"], dtype), load)
    p["injected"] = injected
    sh = cfg["sheets"]
    if sh is not None:
        p["sheet_torque_Nm"] = _draw(sh["torque_Nm"], k("sheets.torque_Nm"), i, dtype)
        p["first_sheet_rad"] = _draw(sh["first_sheet_rad"], k("sheets.first_sheet_rad"), i, dtype)
        p["sheet_pitch_rad"] = (jnp.asarray(sh["pitch_rad"], dtype) if sh["pitch_rad"] is not None
                                else p["speed_rad_s"] * (60.0 / sh["pages_per_min"]))
    else:
        z = jnp.zeros((), dtype)
        p.update(sheet_torque_Nm=z, first_sheet_rad=z, sheet_pitch_rad=z + 1.0)
    sp = cfg["spectrum"]
    if sp is not None:
        scale = _draw(sp["level_scale"], k("spectrum.level_scale"), i, dtype)
        p["spectrum_scale"] = scale
        p["amplitude_Nm"] = scale * jnp.asarray(base_amp, dtype)
        p["phase_rad"] = jax.random.uniform(k("spectrum.phase_rad"), (len(base_amp),), dtype,
                                            0.0, 2.0 * math.pi)
        p["spectrum_rms_Nm"] = scale * jnp.asarray(math.sqrt(0.5 * float(np.sum(base_amp ** 2))), dtype)
    else:
        z = jnp.zeros((), dtype)
        p.update(spectrum_scale=z, amplitude_Nm=jnp.zeros((0,), dtype),
                 phase_rad=jnp.zeros((0,), dtype), spectrum_rms_Nm=z)
    enc = cfg.get("encoder")
    if enc is not None:
        # Two encoders, two independent streams (tags encoder.edc.*, encoder.baseline.*).
        for prefix, which in (("", "edc"), ("baseline_", "baseline")):
            eps, phase = _slot_errors(enc, cfg[which]["ppr"], lambda n, w=which: k(f"encoder.{w}.{n}"),
                                      dtype)
            p[prefix + "slot_errors_rad"] = eps
            p[prefix + "slot_error_rms_rad"] = jnp.sqrt(jnp.mean(eps * eps))
            p[prefix + "slot_error_max_abs_rad"] = jnp.max(jnp.abs(eps))
            p[prefix + "eccentricity_phase_rad"] = phase
    return p


def _slot_errors(enc: dict, ppr: int, key, dtype):
    """(ε (PPR,), φ): ε_j = rms·z_j + a·sin(2πj/PPR + φ), z_j ~ N(0, 1) truncated at ±3."""
    rms, ecc, phase = enc["slot_error_rms_rad"], enc["eccentricity_rad"], enc["eccentricity_phase_rad"]
    eps = jnp.zeros((ppr,), dtype)
    if rms > 0:
        t = SLOT_ERROR_TRUNCATE_SIGMA
        eps = rms * jax.random.truncated_normal(key("slot_errors_rad"), -t, t, (ppr,), dtype)
    if ecc > 0:
        phi = (jax.random.uniform(key("eccentricity_phase_rad"), (), dtype, 0.0, 2.0 * math.pi)
               if phase == "random" else jnp.asarray(phase, dtype))
        j = jnp.arange(ppr, dtype=dtype)
        eps = eps + ecc * jnp.sin((2.0 * math.pi / ppr) * j + phi)
    else:
        phi = jnp.zeros((), dtype)  # no eccentricity: its phase is moot
    return eps, phi


def _generator(space: MonteCarloSpace, controllers: tuple[str, ...]):
    """A jitted ``ids → (parameters, {controller: batched Scenario})`` for this space.

    Everything is generated on the device; with several local devices the outputs are
    constrained to the batch sharding, so the simulators' ``shard_batch`` moves nothing.
    """
    key = tuple(controllers)
    if key not in space._generators:
        cfg, amp = space.config, space.base_amplitude_Nm
        n_dev = jax.local_device_count()

        @jax.jit
        def generate(ids):
            dtype = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
            base = jax.random.key(np.uint32(cfg["seed"]))
            p = jax.vmap(lambda i: _sample_one(cfg, amp, base, i, dtype))(ids)
            out = (p, {name: _build(space, p, name) for name in key})
            if n_dev > 1:
                from jax.sharding import NamedSharding, PartitionSpec

                from .sharding import batch_mesh

                out = jax.lax.with_sharding_constraint(
                    out, NamedSharding(batch_mesh(), PartitionSpec("batch")))
            return out

        space._generators[key] = generate
    return space._generators[key]


def _padded_size(n: int, chunk_size: int) -> int:
    n_dev = jax.local_device_count()
    unit = LANE_PAD * n_dev
    return -(-max(n, chunk_size, 1) // unit) * unit


def _pad_ids(ids, size: int) -> np.ndarray:
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids.size == 0:
        raise ValueError("no scenario ids given")
    out = np.empty(size, dtype=np.uint32)
    out[: ids.size] = ids
    out[ids.size:] = ids[-1]
    return out


def _device_ids(ids_u32: np.ndarray):
    from jax.sharding import NamedSharding, PartitionSpec

    from .sharding import batch_mesh

    if jax.local_device_count() == 1:
        return jnp.asarray(ids_u32)
    return jax.device_put(ids_u32, NamedSharding(batch_mesh(), PartitionSpec("batch")))


def sample_parameters(space: MonteCarloSpace, ids) -> dict[str, np.ndarray]:
    """The sampled parameters of the given ids (host arrays), as in the per-scenario table."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    size = _padded_size(ids.size, 1)
    p, _ = _generator(space, ())(_device_ids(_pad_ids(ids, size)))
    return {k: np.asarray(v)[: ids.size] for k, v in p.items()}


def _check_ids(space: MonteCarloSpace, ids: np.ndarray) -> None:
    if ids.size and (ids.min() < 0 or ids.max() >= space.n_scenarios):
        raise ValueError(f"scenario ids must be in [0, {space.n_scenarios}), got "
                         f"{ids.min() if ids.min() < 0 else ids.max()}")


def _broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)


def _build(space: MonteCarloSpace, p: dict, controller: str):
    """A batched Scenario (leading axis = len of the sampled arrays) for one controller."""
    from .controllers import hc1, hc2
    from .motor import MotorParams
    from .observer import ObserverPD
    from .scenario import ConstantSpeed, Scenario

    cfg = space.config
    n = p["speed_rad_s"].shape[0]
    dtype = p["speed_rad_s"].dtype
    nominal = MotorParams(**cfg["motor"])
    plant = MotorParams(**{k: p[k] for k in MOTOR_KEYS})
    sh = cfg["sheets"] or {"nip_length_rad": 1.0, "entry_width_rad": 1.0, "exit_width_rad": 1.0,
                           "edge_shape": None}
    full = lambda v: jnp.full((n,), v, dtype)
    dist = GridSpectrumDisturbance(
        load_Nm=p["load_Nm"], amplitude_Nm=p["amplitude_Nm"], phase_rad=p["phase_rad"],
        sheet_torque_Nm=p["sheet_torque_Nm"], sheet_pitch_rad=p["sheet_pitch_rad"],
        sheet_nip_length_rad=full(sh["nip_length_rad"]),
        sheet_entry_width_rad=full(sh["entry_width_rad"]),
        sheet_exit_width_rad=full(sh["exit_width_rad"]),
        first_sheet_rad=p["first_sheet_rad"],
        freq_rad_per_rad=space.freq_rad_per_rad if cfg["spectrum"] is not None else (),
        edge_shape=sh["edge_shape"],
    )
    if controller == "baseline":
        b = cfg["baseline"]
        ctrl = ObserverPD(
            observer_position_gain=b["observer_position_gain"],
            observer_velocity_gain_per_s=b["observer_velocity_gain_per_s"],
            kp_V_per_rad=b["kp_V_per_rad"], kd_V_s_per_rad=b["kd_V_s_per_rad"],
            model=nominal, sample_period_s=b["sample_period_s"],
        )
        ppr = b["ppr"]
    else:
        e = cfg["edc"]
        conv = {k: e[k] for k in ("error_time_unit_s", "schedule_speed_unit_rad_s", "sign")}
        make = hc1 if controller == "Hc1" else hc2
        ctrl = make(e[controller.lower()]["kp"], e[controller.lower()]["kd"], **conv)
        ppr = e["ppr"]
    ctrl = _broadcast(jax.tree.map(lambda x: jnp.asarray(x, dtype), ctrl), n)
    kff = jnp.full((n,), float(nominal.feedforward_gain_V_s_per_rad), dtype)
    sc = Scenario(
        motor=plant, controller=ctrl, disturbance=dist,
        reference=ConstantSpeed(p["speed_rad_s"]),
        feedforward_gain_V_s_per_rad=kff, initial_speed_rad_s=p["speed_rad_s"], ppr=ppr,
    )
    if space.config["simulation"]["dtype"] == "float32":
        sc = sc.astype(jnp.float32)
    return sc


def _check_controller(space: MonteCarloSpace, controller: str) -> None:
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {list(CONTROLLERS)}, got {controller!r}")


def scenarios(space: MonteCarloSpace, ids, controller: str = "Hc2"):
    """The batched :class:`~edcjax.scenario.Scenario` of the given ids (leading axis)."""
    _check_controller(space, controller)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    _, scs = _generator(space, (controller,))(_device_ids(_pad_ids(ids, _padded_size(ids.size, 1))))
    return jax.tree.map(lambda x: x[: ids.size], scs[controller])


def scenario(space: MonteCarloSpace, i: int, controller: str = "Hc2"):
    """Scenario ``i`` alone (unbatched), exactly as the sweep samples it."""
    return jax.tree.map(lambda x: x[0], scenarios(space, [int(i)], controller))


def scenario_spec(space: MonteCarloSpace, i: int) -> dict:
    """Scenario ``i`` as a spec dict for :meth:`Scenario.from_spec` and the scipy reference
    (:func:`edcjax.reference.simulate_reference`), with controller H_c2 and the event-driven
    window of the sweep. The feed-forward is the nominal motor's K_ff.

    Encoder slot errors (``[montecarlo.encoder]``) are *not* in the spec: neither the
    scenario schema (``encoder`` has only ``ppr``) nor the scipy reference
    (:mod:`edcjax.reference`) model them. The scenario's drawn ε are
    ``sample_parameters(space, [i])["slot_errors_rad"][0]`` (deterministic by id), to be
    passed as ``simulate(..., slot_errors_rad=...)``."""
    p = sample_parameters(space, [i])
    cfg = space.config
    speed = float(p["speed_rad_s"][0])
    sines = [{"amplitude_Nm": float(a), "freq_rad_per_rad": float(nu), "phase_rad": float(ph)}
             for a, nu, ph in zip(p["amplitude_Nm"][0], space.freq_rad_per_rad, p["phase_rad"][0])]
    sheets = []
    if cfg["sheets"] is not None:
        sh = cfg["sheets"]
        sheets = [{"pages_per_min": speed * 60.0 / float(p["sheet_pitch_rad"][0]),
                   "torque_Nm": float(p["sheet_torque_Nm"][0]),
                   "nip_length_rad": sh["nip_length_rad"], "entry_width_rad": sh["entry_width_rad"],
                   "exit_width_rad": sh["exit_width_rad"],
                   "first_sheet_rad": float(p["first_sheet_rad"][0]), "edge_shape": sh["edge_shape"]}]
    from .motor import MotorParams

    e = cfg["edc"]
    n, settle = space.edc_window
    return {
        "motor": {k: float(p[k][0]) for k in MOTOR_KEYS},
        "encoder": {"ppr": e["ppr"]},
        "reference": {"speed_rad_s": speed},
        "controller": {"type": "Hc2", "kp": e["hc2"]["kp"], "kd": e["hc2"]["kd"],
                       "error_time_unit_s": e["error_time_unit_s"],
                       "schedule_speed_unit_rad_s": e["schedule_speed_unit_rad_s"], "sign": e["sign"],
                       "feedforward_gain_V_s_per_rad":
                           float(MotorParams(**cfg["motor"]).feedforward_gain_V_s_per_rad)},
        "disturbance": {"load_Nm": float(p["load_Nm"][0]), "sine": sines, "sheets": sheets},
        "simulation": {"n_pulses": n, "settle_pulses": settle, "substeps": e["substeps"],
                       "min_speed_fraction": cfg["simulation"]["min_speed_fraction"],
                       "max_speed_fraction": cfg["simulation"]["max_speed_fraction"]},
    }


# =========================================================================== running
def _slot_errors_of(space: MonteCarloSpace, p: dict, controller: str):
    """The drawn per-scenario slot errors (batch, PPR) for ``controller``'s encoder, or None
    (no ``[montecarlo.encoder]`` or only zero errors: the ideal-encoder path)."""
    if not space.slot_errors:
        return None
    return p["baseline_slot_errors_rad" if controller == "baseline" else "slot_errors_rad"]


def _simulate(space: MonteCarloSpace, sc, controller: str, trace: bool, slot_errors_rad=None):
    """Dispatch one padded batch (asynchronously); returns the result pytree.

    ``slot_errors_rad``: None, or (batch, PPR) per-scenario encoder slot errors."""
    from .sharding import shard_batch

    sim = space.config["simulation"]
    kw = {} if slot_errors_rad is None else {"slot_errors_rad": slot_errors_rad}
    if controller == "baseline":
        from .timedriven import simulate_timedriven

        b = space.config["baseline"]
        n, settle = space.baseline_window
        n_batch = int(jnp.shape(sc.initial_speed_rad_s)[0])
        sc, _ = shard_batch(sc, n_batch)
        if slot_errors_rad is not None:
            kw["slot_errors_rad"], _ = shard_batch(slot_errors_rad, n_batch)
        return simulate_timedriven(
            sc, n_samples=n, settle_samples=settle, substeps=b["substeps"],
            timer_resolution_s=b["timer_resolution_s"], trace=trace,
            min_speed_fraction=sim["min_speed_fraction"],
            max_speed_fraction=sim["max_speed_fraction"], **kw,
        )
    from .spatial import simulate

    n, settle = space.edc_window
    return simulate(sc, n_pulses=n, settle_pulses=settle, substeps=space.config["edc"]["substeps"],
                    trace=trace, min_speed_fraction=sim["min_speed_fraction"],
                    max_speed_fraction=sim["max_speed_fraction"], **kw)


def _simulate_core(space: MonteCarloSpace, sc, controller: str, trace: bool, slot_errors_rad=None):
    """The simulator for one controller, traceable inside a jitted chunk program.

    The compiled cores behind :func:`~edcjax.spatial.simulate` and
    :func:`~edcjax.timedriven.simulate_timedriven` with the arguments :func:`_simulate` passes
    them (their checks of those arguments are done once, by :func:`validate_config`); the
    batch sharding comes from the generator's constraint, not from ``shard_batch``.
    """
    sim = space.config["simulation"]
    if controller == "baseline":
        from .timedriven import _simulate_jit as timedriven_core
        from .timedriven import _Static

        b = space.config["baseline"]
        n, settle = space.baseline_window
        st = _Static(n_samples=int(n), settle_samples=int(settle), substeps=int(b["substeps"]),
                     timer_resolution_s=float(b["timer_resolution_s"]), trace=bool(trace),
                     min_speed_fraction=float(sim["min_speed_fraction"]),
                     max_speed_fraction=float(sim["max_speed_fraction"]),
                     slot_errors=slot_errors_rad is not None)
        dyn = {} if slot_errors_rad is None else {"slot_errors_rad": slot_errors_rad}
        return timedriven_core(sc, dyn, st=st, batched=True)
    from .spatial import _simulate_jit as spatial_core

    n, settle = space.edc_window
    return spatial_core(sc, None, slot_errors_rad, None, n_pulses=int(n), settle_pulses=int(settle),
                        substeps=int(space.config["edc"]["substeps"]), trace=bool(trace),
                        min_speed_fraction=float(sim["min_speed_fraction"]),
                        max_speed_fraction=float(sim["max_speed_fraction"]), batched=True,
                        realisation="direct", timer_resolution_s=0.0, voltage_limit_V=None,
                        anti_windup=True)


def _program(space: MonteCarloSpace, controllers: tuple[str, ...], trace: bool):
    """A jitted ``ids → (parameters, {controller: result})``: generation and simulation of a
    chunk in one XLA program, one dispatch per chunk.

    Dispatching the generator and then each simulator separately cost 8–10 ms of host time
    per chunk of 1,024 (argument flattening, ``shard_batch``, three dispatches), time a
    2-core machine takes from the simulation. The sweep and :func:`rerun` run the same
    program, so a re-run reproduces a row bit for bit.
    """
    # Cached per generation-relevant config, not per space object: a space that differs only
    # in its scenario count or chunk size (a warm-up, a smoke run, a resumed sweep) reuses
    # the compiled program instead of compiling it again (about 1 s).
    key = (config_hash({k: v for k, v in space.sweep_config.items()
                        if k not in ("n_scenarios", "chunk_size")}),
           tuple(controllers), bool(trace), bool(jax.config.read("jax_enable_x64")),
           jax.local_device_count())
    if key not in _PROGRAMS:
        generate = _generator(space, tuple(controllers))

        @jax.jit
        def program(ids):
            p, scs = generate(ids)
            return p, {name: _simulate_core(space, scs[name], name, trace,
                                            _slot_errors_of(space, p, name))
                       for name in controllers}

        while len(_PROGRAMS) >= 16:  # bounded: a long session sweeps many configs
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = program
    return _PROGRAMS[key]


_PROGRAMS: dict = {}


def _check_x64(space: MonteCarloSpace) -> None:
    if space.config["simulation"]["dtype"] == "float64" and not jax.config.read("jax_enable_x64"):
        raise ConfigError("montecarlo.simulation.dtype",
                          'is "float64" but jax_enable_x64 is off; call '
                          'jax.config.update("jax_enable_x64", True) first or use "float32"')


def rerun(space: MonteCarloSpace, ids, controller: str = "Hc2", *, trace: bool = True):
    """Re-run scenarios by id, bit-identical to the sweep, optionally with full traces.

    Args:
        ids: one id (the result is then unbatched) or a sequence of ids.
        controller: "Hc2", "Hc1" or "baseline".
        trace: keep the per-pulse (per-sample for the baseline) trace.

    Returns:
        :class:`~edcjax.spatial.EDCResult` or :class:`~edcjax.timedriven.TimeDrivenResult`.
    """
    _check_controller(space, controller)
    _check_x64(space)
    single = np.ndim(ids) == 0
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    size = _padded_size(ids.size, 1)
    _, results = _program(space, (controller,), trace)(_device_ids(_pad_ids(ids, size)))
    res = jax.tree.map(lambda x: x[: ids.size], results[controller])
    return jax.tree.map(lambda x: x[0], res) if single else res


def chunk_ids(space: MonteCarloSpace, chunk: int) -> np.ndarray:
    """The ids of chunk ``chunk``: [chunk · chunk_size, min((chunk + 1) · chunk_size, n))."""
    lo = chunk * space.chunk_size
    return np.arange(lo, min(lo + space.chunk_size, space.n_scenarios), dtype=np.int64)


def chunks_for_process(space: MonteCarloSpace, process_index: int = 0, process_count: int = 1):
    """The chunks process ``process_index`` of ``process_count`` runs: chunks p::P."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index must be in [0, {process_count}), got {process_index}")
    return list(range(process_index, space.n_chunks, process_count))


_SUMMARY_COLUMNS = ("deviation_rad", "mean_position_error_rad", "update_rate_Hz", "status",
                    "u_min_V", "u_max_V")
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


_FLOAT_COLUMNS = ("deviation_rad", "mean_position_error_rad", "update_rate_Hz", "u_min_V", "u_max_V")


@jax.jit
def _pack(tree):
    """The leaves of ``tree`` (each with the batch axis first) as one (batch, k) float64
    (or float32) matrix and one (batch, m) int32 matrix, in leaf order."""
    leaves = [x.reshape(x.shape[0], -1) for x in jax.tree.leaves(tree)]
    floats = [x for x in leaves if jnp.issubdtype(x.dtype, jnp.floating)]
    ints = [x.astype(jnp.int32) for x in leaves if not jnp.issubdtype(x.dtype, jnp.floating)]
    dtype = jnp.result_type(*floats) if floats else jnp.float32
    n = leaves[0].shape[0]
    return (jnp.concatenate([x.astype(dtype) for x in floats], axis=1) if floats else jnp.zeros((n, 0), dtype),
            jnp.concatenate(ints, axis=1) if ints else jnp.zeros((n, 0), jnp.int32))


def _to_host(*trees):
    """Host (numpy) copies of pytrees of batched device arrays, in two transfers."""
    leaves, treedef = jax.tree.flatten(trees)
    f_mat, i_mat = jax.device_get(_pack(leaves))
    out, fi, ii = [], 0, 0
    for x in leaves:
        width = int(np.prod(x.shape[1:], dtype=np.int64))
        if jnp.issubdtype(x.dtype, jnp.floating):
            out.append(f_mat[:, fi:fi + width].astype(x.dtype).reshape(x.shape)); fi += width
        else:
            out.append(i_mat[:, ii:ii + width].astype(x.dtype).reshape(x.shape)); ii += width
    return jax.tree.unflatten(treedef, out)


class _Host:
    """A host copy of a result's summary, with the attribute access of the result."""

    def __init__(self, summary):
        self.summary = summary


def _rows(space: MonteCarloSpace, ids: np.ndarray, params: dict, results: dict):
    """The per-scenario rows of one chunk as a pyarrow Table (id-major: row k·C + c is id
    k with the c-th configured controller)."""
    import pyarrow as pa

    n, names = ids.size, space.controllers
    C = len(names)
    # Everything the rows need leaves the device as two packed arrays: a transfer per
    # summary field costs a synchronisation each (4–5 ms per chunk of 1024, measured),
    # host time that a 2-core machine takes from the simulation.
    params, summaries = _to_host(params, {c: results[c].summary for c in names})
    results = {c: _Host(summaries[c]) for c in names}

    def per_controller(get):  # (n, C) → id-major column
        return np.stack([np.asarray(get(name))[:n] for name in names], axis=1).reshape(-1)

    cols: dict[str, Any] = {"id": np.repeat(ids.astype(np.int64), C),
                            "controller": np.tile(np.asarray(names, dtype=object), n)}
    for k in space.parameter_columns:
        v = np.asarray(params[k])[:n]
        cols[k] = np.repeat(v if k == "injected" else v.astype(np.float64), C)
    for k in _FLOAT_COLUMNS:
        cols[k] = per_controller(lambda c, k=k: getattr(results[c].summary, k)).astype(np.float64)
    cols["status"] = per_controller(lambda c: results[c].summary.status).astype(np.int32)
    is_b = lambda c: c == "baseline"
    cols["failed_at_update"] = per_controller(lambda c: getattr(
        results[c].summary, "failed_at_sample" if is_b(c) else "failed_at_pulse")).astype(np.int32)
    cols["n_window_updates"] = per_controller(lambda c: getattr(
        results[c].summary, "n_window_samples" if is_b(c) else "n_window_pulses")).astype(np.int32)
    speed = np.asarray(params["speed_rad_s"])[:n].astype(np.float64)
    cols["cpu_load_pct"] = per_controller(lambda c: space.cpu_load_pct(c, speed))
    return pa.table(cols)


def _dispatch_chunk(space: MonteCarloSpace, ids: np.ndarray):
    size = _padded_size(ids.size, space.chunk_size)
    p, results = _program(space, space.controllers, False)(_device_ids(_pad_ids(ids, size)))
    return ids, p, results


def _chunk_path(directory: Path, chunk: int) -> Path:
    return directory / "chunks" / f"chunk_{chunk:05d}.parquet"


CHUNK_META_KEY = b"edcjax.chunk"
"""Key of a chunk file's integrity record in its Parquet key-value (schema) metadata."""


def _chunk_digest(table) -> str:
    """SHA-256 of a chunk's content, independent of the file's encoding: every column in
    name order, as its name, type, length and null count, then its values (the raw bytes
    of a numeric column; a string column as its offsets from 0 and its UTF-8 bytes)."""
    import pyarrow as pa

    h = hashlib.sha256()
    for name in sorted(table.column_names):
        chunked = table.column(name)
        col = chunked.chunk(0) if chunked.num_chunks == 1 else chunked.combine_chunks()
        h.update(f"{name}\0{col.type}\0{len(col)}\0{col.null_count}\0".encode())
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            _, offsets, data = col.buffers()
            width = np.int64 if pa.types.is_large_string(col.type) else np.int32
            off = np.frombuffer(offsets, width)[col.offset:col.offset + len(col) + 1]
            h.update((off - off[0]).astype(np.int64).tobytes())
            h.update(b"" if data is None else data.to_pybytes()[off[0]:off[-1]])
        else:
            h.update(np.ascontiguousarray(col.to_numpy(zero_copy_only=False)).tobytes())
    return h.hexdigest()


def _chunk_record(space: MonteCarloSpace, chunk: int, table) -> dict:
    """The integrity record stored with a chunk: what it should hold and a checksum of
    what it holds."""
    ids = chunk_ids(space, chunk)
    return {"format": 1, "chunk": int(chunk), "id_start": int(ids[0]), "id_stop": int(ids[-1]) + 1,
            "n_rows": int(table.num_rows), "controllers": list(space.controllers),
            "sweep_hash": space.sweep_hash, "sha256": _chunk_digest(table)}


def _write_chunk(space: MonteCarloSpace, path: Path, chunk: int, table) -> None:
    """Write a chunk's rows with its integrity record in the file's key-value metadata:
    one file, one atomic rename, so the record and the rows cannot disagree."""
    meta = dict(table.schema.metadata or {})
    meta[CHUNK_META_KEY] = json.dumps(_chunk_record(space, chunk, table), sort_keys=True).encode()
    _write_parquet(path, table.replace_schema_metadata(meta))


def _verify_chunk(space: MonteCarloSpace, path: Path, chunk: int):
    """(table, None) if ``path`` is chunk ``chunk`` of this sweep, intact; else (None, why).

    Checked: the file reads (a read that raises fails the chunk; Parquet's optional page
    CRCs are not relied on), its record names this sweep's config hash and the chunk's id
    range and row count, the SHA-256 of the rows read equals the recorded one, and the
    rows are the chunk's ids × the controllers, in order.
    """
    import pyarrow.parquet as pq

    ids = chunk_ids(space, chunk)
    lo, hi, C = int(ids[0]), int(ids[-1]) + 1, len(space.controllers)
    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        return None, "is missing"
    except Exception as exc:  # noqa: BLE001  (any failed read fails the chunk)
        first = (str(exc).strip().splitlines() or [""])[0][:120]
        return None, f"is unreadable ({type(exc).__name__}: {first})"
    raw = (table.schema.metadata or {}).get(CHUNK_META_KEY)
    if raw is None:
        return None, "has no integrity record (written by an older edcjax, or not a chunk)"
    try:
        rec = json.loads(raw)
        if not isinstance(rec, dict):
            raise ValueError(rec)
    except ValueError:
        return None, "has an unreadable integrity record"
    if rec.get("sweep_hash") != space.sweep_hash:
        return None, (f"belongs to another sweep (config hash {str(rec.get('sweep_hash'))[:12]}…, "
                      f"this sweep's is {space.sweep_hash[:12]}…)")
    if (rec.get("id_start"), rec.get("id_stop")) != (lo, hi):
        return None, (f"holds ids [{rec.get('id_start')}, {rec.get('id_stop')}) instead of "
                      f"[{lo}, {hi}) (a chunk copied over another?)")
    if rec.get("n_rows") != (hi - lo) * C or table.num_rows != (hi - lo) * C:
        return None, (f"has {table.num_rows} rows (its record: {rec.get('n_rows')}), expected "
                      f"{(hi - lo) * C}")
    table = table.replace_schema_metadata(None)
    if _chunk_digest(table) != rec.get("sha256"):
        return None, "fails its content checksum (SHA-256 of the rows differs from its record)"
    names = space.controllers
    if not ({"id", "controller"} <= set(table.column_names)
            and np.array_equal(table.column("id").to_numpy(), np.repeat(np.arange(lo, hi), C))
            and table.column("controller").to_pylist() == list(names) * (hi - lo)):
        return None, f"does not hold ids [{lo}, {hi}) × {list(names)} in order"
    return table, None


def _write_parquet(path: Path, table) -> None:
    """Write a pyarrow Table (or a DataFrame) atomically: a temporary file, then os.replace."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    buf = io.BytesIO()
    # No column statistics and a dictionary only for the string column: the same file
    # for every reader, written in 0.4 ms instead of 0.9 ms per chunk of 1,024 rows (host
    # time that a 2-core machine takes from the simulation).
    strings = [f.name for f in table.schema if pa.types.is_string(f.type)]
    pq.write_table(table, buf, use_dictionary=strings or False, write_statistics=False)
    atomic_write_bytes(path, buf.getvalue())


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes:
        table: the per-scenario table (:func:`collect`), or None if chunks of other
            processes are still missing (multi-process runs without ``jax.distributed``).
        chunks_computed: chunks this call computed. chunks_reused: finished chunks found
            on disk (resume), verified (:func:`_verify_chunk`) and not recomputed.
        chunks_rejected: chunk → why, for the chunk files a resume found but did not trust
            (unreadable, another sweep's, another chunk's ids, a failed checksum, ...);
            they were recomputed. wall_s: wall time of this call.
        scenarios_per_s: scenario ids per second this call computed (× controllers runs).
        missing_chunks: chunks not on disk at the end.
    """

    table: Any
    chunks_computed: list[int] = field(default_factory=list)
    chunks_reused: list[int] = field(default_factory=list)
    chunks_rejected: dict[int, str] = field(default_factory=dict)
    wall_s: float = 0.0
    scenarios_per_s: float = 0.0
    missing_chunks: list[int] = field(default_factory=list)


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _remove_debris(chunks: Path) -> None:
    """Temporary files of a process killed while writing a chunk (never renamed into place)."""
    for tmp in chunks.glob(".chunk_*.tmp"):
        tmp.unlink(missing_ok=True)


def _read_manifest(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _check_manifest(space: MonteCarloSpace, path: Path) -> None:
    old = _read_manifest(path).get("config_hash")
    if old != space.sweep_hash:
        raise ConfigError(
            "montecarlo.resume",
            f"cannot resume: the sweep's config hash {space.sweep_hash[:12]}… differs from "
            f"{str(old)[:12]}… of the first run in {path}; use the same config (or another "
            "output directory)",
        )


def _prepare(space: MonteCarloSpace, directory: Path, resume: bool) -> None:
    """Process 0: check (resume) or reset (fresh) ``directory/chunks`` and its manifest."""
    chunks = directory / "chunks"
    path = chunks / "manifest.json"
    chunks.mkdir(parents=True, exist_ok=True)
    _remove_debris(chunks)
    if resume and path.exists():
        _check_manifest(space, path)
        return
    # A fresh sweep: finished chunks of an earlier one must not be mixed in.
    for old_chunk in chunks.glob("chunk_*.parquet"):
        old_chunk.unlink()
    m = manifest(space.sweep_config, kind="montecarlo", seed=space.config["seed"])
    m.update(sweep_hash=space.sweep_hash, n_scenarios=space.n_scenarios, chunk_size=space.chunk_size,
             n_chunks=space.n_chunks, controllers=list(space.controllers),
             process_count=jax.process_count(), local_devices=[str(d) for d in jax.local_devices()])
    atomic_write_text(path, json.dumps(m, indent=2) + "\n")


_PIPELINE_DEPTH = 2  # chunks in flight ahead of the one being written (see run_sweep)


def run_sweep(
    space: MonteCarloSpace,
    directory: str | Path,
    *,
    resume: bool = False,
    progress: bool | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
) -> SweepResult:
    """Run (or resume) the whole sweep, chunk by chunk, into ``directory/chunks``.

    Args:
        space: the scenario space.
        directory: output directory; chunk files go to ``directory/chunks``.
        resume: keep finished chunks of an earlier run of the *same* sweep (same
            ``space.sweep_hash``, else :class:`~edcjax.config.ConfigError`). Without it,
            earlier chunk files are removed and the sweep starts afresh.
        progress: tqdm progress bar (scenarios/s) on stderr; default the config's
            ``progress``.
        process_index, process_count: which chunks to run (p::P); default
            ``jax.process_index()`` / ``jax.process_count()`` (see the module docstring
            for multi-host runs).

    Returns:
        :class:`SweepResult`; its ``table`` is the per-scenario table once every chunk is
        on disk.

    Each chunk is generated and run for every controller in one jitted program on the
    device (vmapped and sharded over the local devices), reduced to per-scenario rows and
    written atomically. Chunks j + 1 and j + 2 are dispatched before chunk j is converted
    and written, so the host work overlaps the device work; memory holds at most three
    chunks.
    """
    from tqdm.auto import tqdm

    _check_x64(space)
    directory = Path(directory)
    pi = jax.process_index() if process_index is None else process_index
    pc = jax.process_count() if process_count is None else process_count
    t0 = time.perf_counter()
    if pi == 0:
        _prepare(space, directory, resume)
    _barrier("edcjax.montecarlo.prepared")
    if pi != 0:  # the other processes only check that they run the sweep process 0 prepared
        path = directory / "chunks" / "manifest.json"
        if not path.exists():
            raise ConfigError("montecarlo.resume", f"no {path}: process 0 has not prepared the sweep")
        _check_manifest(space, path)
    mine = chunks_for_process(space, pi, pc)
    todo, reused, rejected = [], [], {}
    kept: dict = {}  # verified chunk tables of an earlier run, kept for the final table
    for ch in mine:
        path = _chunk_path(directory, ch)
        if resume and path.exists():
            table, why = _verify_chunk(space, path, ch)
            if why is None:
                reused.append(ch)
                kept[ch] = table
                continue
            rejected[ch] = why
            ids = chunk_ids(space, ch)
            print(f"edcjax montecarlo: resume: chunk {ch} (ids {ids[0]}–{ids[-1]}, {path.name}) "
                  f"{why}; recomputing it", file=sys.stderr, flush=True)
        todo.append(ch)
    show = space.config["progress"] if progress is None else progress
    total = sum(chunk_ids(space, ch).size for ch in mine)
    done0 = sum(chunk_ids(space, ch).size for ch in reused)
    bar = tqdm(total=total, initial=done0, unit="scenario", unit_scale=True, disable=not show,
               desc="montecarlo", mininterval=1.0, smoothing=0.1)
    computed, n_computed = [], 0
    t_run = time.perf_counter()

    # Chunks are dispatched (asynchronously) up to _PIPELINE_DEPTH ahead of the one being
    # converted and written, so the device always has queued work while the host converts
    # and writes; at most _PIPELINE_DEPTH + 1 chunks are alive. (100,000 scenarios: 88 % of
    # the bare simulator's rate with two ahead, 80 % with one; a writer thread measured no
    # faster in session 1, as the host work competes with XLA for the same cores.)
    depth = _PIPELINE_DEPTH
    pending: collections.deque = collections.deque()
    written: dict = {}  # this run's chunk tables, kept for the final table (no read-back)
    try:
        for j in range(len(todo) + depth):
            if j < len(todo):
                pending.append((todo[j], _dispatch_chunk(space, chunk_ids(space, todo[j]))))
            if len(pending) > depth or (j >= len(todo) and pending):
                ch, (ids, p, results) = pending.popleft()
                written[ch] = _rows(space, ids, p, results)
                _write_chunk(space, _chunk_path(directory, ch), ch, written[ch])
                computed.append(ch)
                n_computed += ids.size
                bar.update(ids.size)
                if _chunk_written_hook is not None:
                    _chunk_written_hook(ch)
    finally:
        bar.close()
    run_s = time.perf_counter() - t_run
    _barrier("edcjax.montecarlo.finished")
    missing = [ch for ch in range(space.n_chunks) if not _chunk_path(directory, ch).exists()]
    table = (collect(space, directory, in_memory={**kept, **written})
             if not missing and pi == 0 else None)
    return SweepResult(
        table=table, chunks_computed=computed, chunks_reused=reused, chunks_rejected=rejected,
        wall_s=time.perf_counter() - t0,
        scenarios_per_s=n_computed / run_s if run_s > 0 and n_computed else 0.0,
        missing_chunks=missing,
    )


def collect(space: MonteCarloSpace, directory: str | Path, *, in_memory: dict | None = None):
    """The per-scenario table from all chunk files (sorted by id, then controller order).

    Adds ``status_name``, ``status_message`` and ``passed`` (status ok and deviation within
    ``spec_deviation_rad``). Raises ``FileNotFoundError`` naming the first missing chunk,
    and ``ValueError`` (one line) for a chunk file that fails its verification
    (:func:`_verify_chunk`) or a final table that does not hold every (id, controller)
    exactly once. ``in_memory`` maps chunk numbers to the tables :func:`run_sweep` has just
    written or verified, so they are not read back from disk (the files are there all the
    same).
    """
    import pyarrow as pa

    directory = Path(directory)
    in_memory = in_memory or {}
    frames = []
    for ch in range(space.n_chunks):
        if ch in in_memory:
            frames.append(in_memory[ch].replace_schema_metadata(None))
            continue
        path = _chunk_path(directory, ch)
        if not path.exists():
            raise FileNotFoundError(f"missing chunk {ch} of {space.n_chunks}: {path}")
        table, why = _verify_chunk(space, path, ch)
        if why is not None:
            raise ValueError(f"chunk {ch} of {space.n_chunks} ({path}) {why}; resume the sweep "
                             "(montecarlo.resume = true) to recompute it")
        frames.append(table)
    df = pa.concat_tables(frames).to_pandas()
    _check_complete(space, df)
    codes = df["status"].to_numpy()
    uniq = [int(c) for c in np.unique(codes)]
    df["status_name"] = df["status"].map({c: Status(c).name.lower() for c in uniq})
    df["status_message"] = df["status"].map({c: status_message(c) for c in uniq})
    df["passed"] = (df["status"] == int(Status.OK)) & (df["deviation_rad"] <= space.config["spec_deviation_rad"])
    return df


def _check_complete(space: MonteCarloSpace, df) -> None:
    """The per-scenario table must hold every (id, controller) exactly once, id-major."""
    names = list(space.controllers)
    n, C = space.n_scenarios, len(names)
    ids = df["id"].to_numpy()
    if (len(df) == n * C and np.array_equal(ids, np.repeat(np.arange(n), C))
            and df["controller"].tolist() == names * n):
        return
    pairs = df[["id", "controller"]]
    dup = int(pairs.duplicated().sum())
    have = {(i, c) for i, c in zip(ids.tolist(), df["controller"].tolist())
            if 0 <= i < n and c in names}
    missing = n * C - len(have)
    raise ValueError(f"the per-scenario table is not every (id, controller) exactly once: "
                     f"{len(df)} rows for {n} ids × {C} controllers, {dup} duplicate, "
                     f"{missing} missing")


# =========================================================================== aggregation
def aggregate(table, *, spec_deviation_rad: float = SPEC_DEVIATION_RAD, speed_bin_edges_rad_s=None,
              controllers=None):
    """Per controller × speed bin (plus an ``all`` row per controller) statistics.

    Columns: controller, speed_bin (label), speed_lo_rad_s, speed_hi_rad_s, n_scenarios,
    n_valid, n_failed, n_<status> for every failure status (stalled, nonfinite,
    overspeed), pass_rate (fraction of *all* scenarios of the group that are valid and
    within ``spec_deviation_rad``; failures fail), deviation_p50_rad, deviation_p95_rad,
    deviation_p99_rad, deviation_max_rad, mean_update_rate_Hz and mean_cpu_load_pct (over
    the valid scenarios, status ok, the same rule for every controller; null,
    :data:`QUANTILE_SENTINEL` = NaN, when the group has none).

    Empty groups are dropped, so only those statistics of an all-failed group are ever
    null. Speeds outside the edges are counted in the ``all`` rows only.
    """
    import pandas as pd

    edges = (np.asarray(speed_bin_edges_rad_s, float) if speed_bin_edges_rad_s is not None
             else np.array([table["speed_rad_s"].min(), np.nextafter(table["speed_rad_s"].max(), np.inf)]))
    controllers = list(dict.fromkeys(table["controller"])) if controllers is None else list(controllers)
    failures = [s for s in Status if s != Status.OK]
    speed = table["speed_rad_s"].to_numpy()
    bins = np.digitize(speed, edges[1:-1], right=False)
    inside = (speed >= edges[0]) & (speed <= edges[-1])
    rows = []

    def stats(group, label, lo, hi, name):
        dev = group["deviation_rad"].to_numpy()
        status = group["status"].to_numpy()
        valid = status == int(Status.OK)
        n, nv = len(group), int(valid.sum())
        row = {"controller": name, "speed_bin": label, "speed_lo_rad_s": float(lo),
               "speed_hi_rad_s": float(hi), "n_scenarios": n, "n_valid": nv, "n_failed": n - nv}
        for s in failures:
            row[f"n_{s.name.lower()}"] = int(np.sum(status == int(s)))
        row["pass_rate"] = float(np.sum(valid & (dev <= spec_deviation_rad)) / n)
        dv = dev[valid]
        for q, key in ((0.5, "p50"), (0.95, "p95"), (0.99, "p99"), (1.0, "max")):
            row[f"deviation_{key}_rad"] = float(np.quantile(dv, q)) if nv else QUANTILE_SENTINEL
        row["mean_update_rate_Hz"] = (float(group["update_rate_Hz"].to_numpy()[valid].mean()) if nv
                                      else QUANTILE_SENTINEL)
        row["mean_cpu_load_pct"] = (float(group["cpu_load_pct"].to_numpy()[valid].mean()) if nv
                                    else QUANTILE_SENTINEL)
        return row

    for name in controllers:
        sel = (table["controller"] == name).to_numpy()
        if not sel.any():
            continue
        for b in range(len(edges) - 1):
            g = sel & inside & (bins == b)
            if g.any():
                rows.append(stats(table[g], f"{edges[b]:.4g}–{edges[b + 1]:.4g}", edges[b],
                                  edges[b + 1], name))
        rows.append(stats(table[sel], "all", speed[sel].min(), speed[sel].max(), name))
    return pd.DataFrame(rows)


def worst_ids(table, controller: str, k: int) -> list[int]:
    """The ids of the k valid scenarios with the largest deviation for ``controller``."""
    t = table[(table["controller"] == controller) & (table["status"] == int(Status.OK))]
    return [int(i) for i in t.nlargest(k, "deviation_rad", keep="first")["id"]]


__all__ += ["PARAMETER_COLUMNS", "SLOT_ERROR_COLUMNS", "frequency_grid", "psd_Nm2_per_rad_per_rad",
            "spectrum_amplitudes_Nm", "worst_ids"]
