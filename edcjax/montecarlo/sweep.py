"""The sweep: one jitted program per chunk, dispatched ahead, written as it finishes, resumable.

**Execution.** :func:`run_sweep` cuts the ids into chunks of ``chunk_size`` (memory stays
bounded whatever ``n_scenarios``), generates each chunk on the device, runs it vmapped and
sharded over all local devices (XLA SPMD), keeps only the per-scenario summaries
(:func:`_rows`), and writes each finished chunk atomically to
``DIR/chunks/chunk_XXXXX.parquet`` (:mod:`edcjax.montecarlo.chunks`). Generation and
simulation of a chunk are one XLA program (:func:`_program`); :func:`_simulate_core` is the
one place that calls the simulators. A killed sweep resumes from its finished chunks
(``resume=True``) and refuses to resume when the sweep's config hash differs from the one
in ``DIR/chunks/manifest.json``; a chunk file that fails its verification is recomputed.
:func:`rerun` runs the same program on any ids, so a re-run reproduces a row bit for bit.

**Multi-host.** Call ``jax.distributed.initialize()`` in every process first, then
:func:`run_sweep` with the same space and a *shared* directory in every process. Process
``p`` of ``P`` (``jax.process_index()``, ``jax.process_count()``) runs chunks ``p::P`` on its
own local devices; there is no communication between hosts except two barriers
(``jax.experimental.multihost_utils.sync_global_devices``): after process 0 has prepared
the chunk directory, and before process 0 reads all chunks and writes the tables.

Why a module of its own: this is the only part that runs the simulators and owns the
output directory; the space, the draws, the file format and the tables do not depend on it.
"""

from __future__ import annotations

import collections
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ConfigError
from ..output import atomic_write_text, config_hash, manifest
from .aggregation import collect
from .chunks import _chunk_path, _verify_chunk, _write_chunk, chunk_ids, chunks_for_process
from .sampling import (
    _check_controller, _check_group, _check_ids, _device_ids, _generator, _pad_ids, _padded_size,
)
from .space import MAX_SPEED, SPEED, MonteCarloSpace

__all__ = ["SweepResult", "rerun", "run_sweep"]

# Test hook: called as hook(chunk_index) after each chunk file is written (None: nothing).
_chunk_written_hook = None


def _simulate_core(space: MonteCarloSpace, sc, controller: str, group: int, trace: bool):
    """The simulator for one controller, traced inside a jitted chunk program.

    :func:`edcjax.simulate` (pure, so it traces into the chunk program) with this space's
    loop and window; the batch sharding comes from the generator's constraint, not from
    :func:`~edcjax.simulate_batch`. The one place the package calls a simulator.
    """
    from ..result import SaveAt
    from ..simulation import simulate

    return simulate(sc, space.loop(controller, group), space.window(controller, group),
                    saveat=SaveAt(trace=bool(trace)))


def _program(space: MonteCarloSpace, pairs: tuple[tuple[str, int], ...], trace: bool):
    """A jitted ``ids → ({group: parameters}, {(controller, group): result})``: generation
    and simulation of a chunk in one XLA program, one dispatch per chunk. Each (controller,
    group) is its own computation in it (its own loop, window and static structure).

    Dispatching the generator and then each simulator separately cost 8–10 ms of host time
    per chunk of 1,024 (argument flattening, ``shard_batch``, three dispatches), time a
    2-core machine takes from the simulation. The sweep and :func:`rerun` run the same
    program, so a re-run reproduces a row bit for bit.
    """
    # Cached per generation-relevant config, not per space object: a space that differs only
    # in its scenario count or chunk size (a warm-up, a smoke run, a resumed sweep) reuses
    # the compiled program instead of compiling it again (about 1 s).
    sweep = {**space.sweep_config, "montecarlo": {k: v for k, v in space.sweep_config["montecarlo"].items()
                                                  if k not in ("n_scenarios", "chunk_size")}}
    key = (config_hash(sweep), tuple(pairs), bool(trace), bool(jax.config.read("jax_enable_x64")),
           jax.local_device_count())
    if key not in _PROGRAMS:
        generate = _generator(space, tuple(pairs))

        @jax.jit
        def program(ids):
            p, scs = generate(ids)
            return p, {pair: _simulate_core(space, scs[pair], pair[0], pair[1], trace)
                       for pair in pairs}

        while len(_PROGRAMS) >= 16:  # bounded: a long session sweeps many configs
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = program
    return _PROGRAMS[key]


_PROGRAMS: dict = {}


def _check_x64(space: MonteCarloSpace) -> None:
    if space.config["simulation"]["dtype"] == "float64" and not jax.config.read("jax_enable_x64"):
        raise ConfigError("simulation.dtype",
                          'is "float64" but jax_enable_x64 is off; call '
                          'jax.config.update("jax_enable_x64", True) first or use "float32"')


def rerun(space: MonteCarloSpace, ids, controller: str = "Hc2", *, group: int = 0,
          trace: bool = True):
    """Re-run scenarios by id, bit-identical to the sweep, optionally with full traces.

    Args:
        ids: one id (the result is then unbatched) or a sequence of ids.
        controller: "Hc2", "Hc1" or "baseline".
        group: the structural group (:attr:`MonteCarloSpace.groups`).
        trace: keep the per-pulse (per-sample for the baseline) trace.

    Returns:
        :class:`~edcjax.result.Result` (``loop`` says which).
    """
    _check_controller(space, controller)
    _check_x64(space)
    single = np.ndim(ids) == 0
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    _check_ids(space, ids)
    _check_group(space, controller, group)
    size = _padded_size(ids.size, 1)
    pair = (controller, int(group))
    _, results = _program(space, (pair,), trace)(_device_ids(_pad_ids(ids, size)))
    res = jax.tree.map(lambda x: x[: ids.size], results[pair])
    return jax.tree.map(lambda x: x[0], res) if single else res


_FLOAT_COLUMNS = ("deviation_rad", "mean_position_error_rad", "update_rate_Hz", "u_min_V", "u_max_V")

TIMING_COUNT_COLUMNS = ("overruns", "skipped_updates", "late_outputs", "spurious_pulses", "rejected_pulses",
                        "corrected_pulses")
TIMING_DELAY_COLUMNS = ("mean_delay_s", "max_delay_s")
"""The Summary fields of the timing model (issue 20; :class:`edcjax.result.Summary`), per-scenario
columns when some row of the sweep has them: a count is 0 in a row whose loop has no timing
model (a constant delay below the period never overruns; without faults there are no spurious,
rejected or corrected pulses), a delay is NaN there (not measured). With pulse faults in
the space, ``missed_pulses`` too. With update timing in the space, also ``n_releases`` (the
run's releases: the loop's whole window of pulses or samples) and ``update_utilisation_pct`` =
mean execution time × update_rate_Hz × 100, the update's own CPU share (NaN for a loop without
timing); the ``cpu_load_pct`` column stays the CPU-load model's (:mod:`edcjax.cpuload`), which
does not read ``[controller.timing]``: the two are different numbers."""


def _timing_columns(summaries: dict, faults: bool = False) -> tuple[str, ...]:
    """The timing columns some (controller, group) of the chunk fills (a pytree structure:
    the same for every chunk of a sweep); with pulse faults in the space (``faults``) also
    ``missed_pulses`` (which the time-driven loop fills anyway: a column only where faults
    make it news, so that the tables of earlier sweeps keep their columns)."""
    names = (*TIMING_COUNT_COLUMNS, *TIMING_DELAY_COLUMNS, *(("missed_pulses",) if faults else ()))
    return tuple(k for k in names if any(getattr(s, k, None) is not None for s in summaries.values()))


def _has_faults(space: MonteCarloSpace) -> bool:
    from ..schema.scenario import FAULT_KEYS

    return any(spec[t].get(k) is not None for spec in space.specs for t in ("encoder", "baseline")
               for k in FAULT_KEYS)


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
            out.append(f_mat[:, fi:fi + width].astype(x.dtype).reshape(x.shape))
            fi += width
        else:
            out.append(i_mat[:, ii:ii + width].astype(x.dtype).reshape(x.shape))
            ii += width
    return jax.tree.unflatten(treedef, out)


def _rows(space: MonteCarloSpace, ids: np.ndarray, params: dict, results: dict):
    """The per-scenario rows of one chunk as a pyarrow Table (id-major: row k·R + r is id
    k with the r-th (controller, group) of :attr:`MonteCarloSpace.row_keys`)."""
    import pyarrow as pa

    n, keys = ids.size, space.row_keys
    R = len(keys)
    # Everything the rows need leaves the device as two packed arrays: a transfer per
    # summary field costs a synchronisation each (4–5 ms per chunk of 1024, measured),
    # host time that a 2-core machine takes from the simulation.
    groups = sorted({g for _, g in keys})
    params = {g: {k: v for k, v in params[g].items() if k in space.parameter_columns} for g in groups}
    params, summaries = _to_host(params, {k: results[k].summary for k in keys})

    def per_row(get):  # (n, R) → id-major column
        return np.stack([np.asarray(get(key))[:n] for key in keys], axis=1).reshape(-1)

    cols: dict[str, Any] = {"id": np.repeat(ids.astype(np.int64), R),
                            "controller": np.tile(np.asarray([c for c, _ in keys], dtype=object), n),
                            "group": np.tile(np.asarray([g for _, g in keys], dtype=np.int32), n)}
    for axis in space.axes:  # structural values; NaN for a controller that does not read it
        vals = [float(space.groups[g].values[axis]) if axis in space.axes_of(c) else np.nan
                for c, g in keys]
        cols[axis] = np.tile(np.asarray(vals, np.float64), n)
    for k in space.parameter_columns:
        if k == "injected":
            cols[k] = per_row(lambda key: params[key[1]]["injected"])
        else:
            cols[k] = per_row(lambda key, k=k: params[key[1]][k]).astype(np.float64)
    for k in _FLOAT_COLUMNS:
        cols[k] = per_row(lambda key, k=k: getattr(summaries[key], k)).astype(np.float64)
    cols["status"] = per_row(lambda key: summaries[key].status).astype(np.int32)
    cols["failed_at_update"] = per_row(lambda key: summaries[key].failed_at_update).astype(np.int32)
    cols["n_window_updates"] = per_row(lambda key: summaries[key].n_window_updates).astype(np.int32)
    # The load at the reference speed; with a profile at its highest speed (the highest
    # update rate: the load the processor must carry).
    speed_col = MAX_SPEED if space.is_profile else SPEED
    cols["cpu_load_pct"] = per_row(
        lambda key: space.cpu_load_pct(key[0], np.asarray(params[key[1]][speed_col])[:n], key[1]))
    for k in _timing_columns(summaries, _has_faults(space)):
        absent = np.nan if k in TIMING_DELAY_COLUMNS else 0.0

        def get(key, k=k, absent=absent):
            v = getattr(summaries[key], k, None)
            return np.full(n, absent) if v is None else v

        cols[k] = per_row(get).astype(np.float64)
    if any(timing_table(space, c, g) is not None for c, g in keys):
        # The run's releases: the loop's whole window (pulses, or baseline samples), the
        # denominator of the aggregates' overrun rate and skipped fraction.
        cols["n_releases"] = per_row(lambda key: np.full(
            n, int(space.windows(key[1])[1 if key[0] == "baseline" else 0][0]), np.int64))
        cols["update_utilisation_pct"] = per_row(lambda key: update_utilisation_pct(
            space, key[0], key[1], params[key[1]], np.asarray(summaries[key].update_rate_Hz)[:n]))
    return pa.table(cols)


def timing_table(space: MonteCarloSpace, controller: str, group: int) -> dict | None:
    """The normalised ``[controller.timing]`` (``[baseline.timing]`` for the baseline) of
    ``group``, or None when that loop has no update timing."""
    table = space.specs[group].get("baseline" if controller == "baseline" else "controller") or {}
    return table.get("timing")


def update_utilisation_pct(space: MonteCarloSpace, controller: str, group: int, params: dict,
                           update_rate_Hz) -> np.ndarray:
    """The controller update's own CPU share [%] per scenario: its mean execution time
    (docs/timing.md §1; the drawn base and spread where the space draws them) × the measured
    update rate × 100. NaN where the loop has no update timing. Not ``cpu_load_pct``, the
    CPU-load model's estimate of the whole controller software (:mod:`edcjax.cpuload`), which
    does not read ``[controller.timing]``."""
    from ..schema.scenario import execution_mean_s

    rate = np.asarray(update_rate_Hz, np.float64)
    t = timing_table(space, controller, group)
    if t is None:
        return np.full(rate.shape, np.nan)
    prefix = "baseline.timing." if controller == "baseline" else "controller.timing."

    def leaf(name):
        v = params.get(prefix + name)
        x = np.asarray(t[name] if v is None else v, np.float64)
        return np.broadcast_to(x[: rate.size] if x.ndim else x, rate.shape)  # drawn: padded to the chunk

    mean = np.vectorize(lambda b, s_: execution_mean_s(
        t["execution_distribution"], b, s_, t.get("execution_values_s"), t.get("execution_weights")),
        otypes=[np.float64])(leaf("execution_time_s"), leaf("execution_spread_s"))
    return 100.0 * mean * rate


def _dispatch_chunk(space: MonteCarloSpace, ids: np.ndarray):
    size = _padded_size(ids.size, space.chunk_size)
    p, results = _program(space, space.row_keys, False)(_device_ids(_pad_ids(ids, size)))
    return ids, p, results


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
             row_keys=[list(k) for k in space.row_keys],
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
        progress: progress on stderr (:mod:`edcjax.progress`: a tqdm bar on a terminal, log
            lines otherwise); default the config's ``progress``.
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
    from ..progress import Progress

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
    bar = Progress("montecarlo", total, initial=done0, unit="scenario", unit_scale=True, disable=not show)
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
