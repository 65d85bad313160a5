"""The chunks: how the ids are cut, and the Parquet file each chunk is written to.

:func:`chunk_ids` gives the ids of a chunk (``chunk_size`` consecutive ids) and
:func:`chunks_for_process` the chunks one process of a multi-host run takes (``p::P``).
A finished chunk is one file, ``DIR/chunks/chunk_XXXXX.parquet`` (:func:`_chunk_path`),
written atomically (:func:`_write_parquet`: a temporary file, then ``os.replace``).

**Integrity.** Every chunk file carries an integrity record in its Parquet key-value
metadata (key :data:`CHUNK_META_KEY`: id range, row count, sweep hash and the SHA-256 of
its rows, :func:`_chunk_record`), written with the rows in the same atomic rename
(:func:`_write_chunk`). :func:`_verify_chunk` checks a file against it; a resume
recomputes any chunk that fails, and :func:`~edcjax.montecarlo.collect` refuses one.

Why a module of its own: the file format is shared by the writer (the sweep) and the
reader (aggregation's :func:`~edcjax.montecarlo.collect`), and is numpy and pyarrow only.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

from ..output import atomic_write_bytes
from .space import MonteCarloSpace

__all__ = ["CHUNK_META_KEY", "chunk_ids", "chunks_for_process"]


def chunk_ids(space: MonteCarloSpace, chunk: int) -> np.ndarray:
    """The ids of chunk ``chunk``: [chunk · chunk_size, min((chunk + 1) · chunk_size, n))."""
    lo = chunk * space.chunk_size
    return np.arange(lo, min(lo + space.chunk_size, space.n_scenarios), dtype=np.int64)


def chunks_for_process(space: MonteCarloSpace, process_index: int = 0, process_count: int = 1):
    """The chunks process ``process_index`` of ``process_count`` runs: chunks p::P."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index must be in [0, {process_count}), got {process_index}")
    return list(range(process_index, space.n_chunks, process_count))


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
            "row_keys": [list(k) for k in space.row_keys],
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
    lo, hi, C = int(ids[0]), int(ids[-1]) + 1, len(space.row_keys)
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
    names = [c for c, _ in space.row_keys]
    groups = [g for _, g in space.row_keys]
    if not ({"id", "controller", "group"} <= set(table.column_names)
            and np.array_equal(table.column("id").to_numpy(), np.repeat(np.arange(lo, hi), C))
            and table.column("controller").to_pylist() == names * (hi - lo)
            and table.column("group").to_pylist() == groups * (hi - lo)):
        return None, f"does not hold ids [{lo}, {hi}) × {[list(k) for k in space.row_keys]} in order"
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
