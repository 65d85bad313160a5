"""Resume integrity of the Monte Carlo sweep: chunk files that are corrupted, swapped,
truncated or of another config are found, recomputed and reported in one line, and the
final table equals an uninterrupted run's.

Each chunk file carries its integrity record in the Parquet key-value metadata
(``edcjax.chunk``: id range, row count, sweep hash, SHA-256 of the rows). These tests break
each part of it in turn on a small sweep (12 scenarios, 3 chunks, 2 controllers, short
windows) and resume; once on a plain space and once on a space with a structural axis
(``encoder.ppr = [1, 2]``: rows keyed (id, controller, group)).
"""

from __future__ import annotations

import json
import shutil
import struct

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from edcjax import montecarlo as mc
from edcjax.montecarlo import aggregation, chunks

CONFIG = {
    "montecarlo": {"n_scenarios": 12, "seed": 3, "chunk_size": 4, "worst_k": 1,
                   "controllers": ["Hc2", "baseline"], "progress": False},
    "reference": {"speed_rad_s": {"distribution": "uniform", "min": 300.0, "max": 500.0}},
    "disturbance": {"load_Nm": {"distribution": "uniform", "min": 0.0, "max": 2.0e-3}},
    "simulation": {"settle_s": 0.05, "print_s": 0.15},
    "baseline": {"substeps": 2},
}
PREFIX = "edcjax montecarlo: resume:"
SPACES = {"plain": {}, "groups": {"encoder": {"ppr": [1, 2]}}}


def _space(kind: str = "plain", **changes) -> mc.MonteCarloSpace:
    cfg = json.loads(json.dumps(CONFIG))
    cfg.update(json.loads(json.dumps(SPACES[kind])))
    cfg["montecarlo"].update(changes)
    return mc.MonteCarloSpace.from_config(cfg)


@pytest.fixture(scope="module", params=sorted(SPACES))
def clean(request, tmp_path_factory):
    """An uninterrupted sweep: its directory and table."""
    space = _space(request.param)
    out = tmp_path_factory.mktemp("clean")
    res = mc.run_sweep(space, out)
    assert res.chunks_computed == [0, 1, 2] and space.n_chunks == 3
    space.kind = request.param
    return space, out, res.table


def _copy(clean, tmp_path):
    space, src, table = clean
    dst = tmp_path / "sweep"
    shutil.copytree(src, dst)
    return space, dst, table


def _resume(space, out, capsys):
    capsys.readouterr()
    res = mc.run_sweep(space, out, resume=True)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith(PREFIX)]
    return res, lines


def _check_recomputed(space, out, capsys, res, lines, chunk: int, why: str, reference):
    assert list(res.chunks_rejected) == [chunk], res.chunks_rejected
    assert why in res.chunks_rejected[chunk]
    assert res.chunks_computed == [chunk]
    assert res.chunks_reused == [c for c in range(space.n_chunks) if c != chunk]
    # One line, naming the chunk and the reason.
    assert len(lines) == 1, lines
    ids = mc.chunk_ids(space, chunk)
    assert lines[0].startswith(f"{PREFIX} chunk {chunk} (ids {ids[0]}–{ids[-1]}, chunk_{chunk:05d}.parquet)")
    assert why in lines[0] and lines[0].endswith("; recomputing it")
    pd.testing.assert_frame_equal(res.table, reference, check_exact=True)
    assert not res.table.duplicated(["id", "controller", "group"]).any()
    # The recomputed file is sound: a second resume trusts every chunk and says nothing.
    again, lines = _resume(space, out, capsys)
    assert again.chunks_computed == [] and again.chunks_rejected == {} and lines == []
    pd.testing.assert_frame_equal(again.table, reference, check_exact=True)
    pd.testing.assert_frame_equal(mc.collect(space, out), reference, check_exact=True)


def test_clean_resume_reuses_every_chunk_silently(clean, tmp_path, capsys):
    space, out, ref = _copy(clean, tmp_path)
    res, lines = _resume(space, out, capsys)
    assert res.chunks_reused == [0, 1, 2] and res.chunks_computed == [] and lines == []
    pd.testing.assert_frame_equal(res.table, ref, check_exact=True)
    rec = json.loads(pq.read_schema(chunks._chunk_path(out, 1)).metadata[mc.CHUNK_META_KEY])
    R = len(space.row_keys)
    assert rec["id_start"] == 4 and rec["id_stop"] == 8 and rec["n_rows"] == 4 * R
    assert rec["sweep_hash"] == space.sweep_hash and len(rec["sha256"]) == 64


def test_flipped_bytes_are_caught_by_the_checksum(clean, tmp_path, capsys):
    space, out, ref = _copy(clean, tmp_path)
    path = chunks._chunk_path(out, 1)
    data = bytearray(path.read_bytes())
    row = ref[(ref["id"] == 5) & (ref["controller"] == "Hc2")].iloc[-1]
    raw = struct.pack("<d", row["deviation_rad"])
    at = bytes(data).find(raw)
    assert at >= 0, "the deviation's bytes are stored verbatim (plain encoding)"
    data[at + 6] ^= 0x10  # two flipped bytes in the value
    data[at + 7] ^= 0x40
    path.write_bytes(bytes(data))
    # Parquet reads it without complaint (no page CRCs): the value is simply wrong.
    bad = pq.read_table(path).to_pandas()
    R = len(space.row_keys)
    assert (bad["deviation_rad"] != ref.iloc[4 * R:8 * R]["deviation_rad"].to_numpy()).sum() == 1
    res, lines = _resume(space, out, capsys)
    _check_recomputed(space, out, capsys, res, lines, 1, "fails its content checksum", ref)


def test_a_chunk_copied_over_another_is_caught_by_its_id_range(clean, tmp_path, capsys):
    space, out, ref = _copy(clean, tmp_path)
    shutil.copyfile(chunks._chunk_path(out, 0), chunks._chunk_path(out, 1))  # same row count
    with pytest.raises(ValueError, match=r"chunk 1 of 3 .* holds ids \[0, 4\) instead of \[4, 8\)"):
        mc.collect(space, out)  # collecting without a resume refuses it too
    res, lines = _resume(space, out, capsys)
    _check_recomputed(space, out, capsys, res, lines, 1, "holds ids [0, 4) instead of [4, 8)", ref)


def test_a_truncated_chunk_is_recomputed(clean, tmp_path, capsys):
    space, out, ref = _copy(clean, tmp_path)
    path = chunks._chunk_path(out, 2)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    res, lines = _resume(space, out, capsys)
    _check_recomputed(space, out, capsys, res, lines, 2, "is unreadable", ref)


def test_a_chunk_of_another_config_is_recomputed(clean, tmp_path, capsys):
    """A sound chunk of another sweep (seed 4): right ids, right row count, a valid
    checksum of its own rows, other results. Only the sweep hash tells."""
    space, out, ref = _copy(clean, tmp_path)
    other = _space(space.kind, seed=4)
    assert other.sweep_hash != space.sweep_hash
    table = pq.read_table(chunks._chunk_path(out, 0)).replace_schema_metadata(None)
    dev = table.column("deviation_rad").to_numpy() * 3.0 + 0.01  # other results
    table = table.set_column(table.schema.get_field_index("deviation_rad"), "deviation_rad",
                             [dev])
    chunks._write_chunk(other, chunks._chunk_path(out, 0), 0, table)
    res, lines = _resume(space, out, capsys)
    _check_recomputed(space, out, capsys, res, lines, 0, "belongs to another sweep", ref)


def test_a_chunk_without_a_record_is_recomputed(clean, tmp_path, capsys):
    """A chunk of an older edcjax (rows only): trusted by nothing but its row count before."""
    space, out, ref = _copy(clean, tmp_path)
    table = pq.read_table(chunks._chunk_path(out, 2)).replace_schema_metadata(None)
    chunks._write_parquet(chunks._chunk_path(out, 2), table)
    res, lines = _resume(space, out, capsys)
    _check_recomputed(space, out, capsys, res, lines, 2, "has no integrity record", ref)


def test_the_final_table_holds_every_id_and_controller_once(clean):
    space, _, ref = clean
    R = len(space.row_keys)
    aggregation._check_complete(space, ref)
    # Chunk 0's rows in place of chunk 1's: 4R duplicate rows, 4R (id, controller, group) missing.
    bad = pd.concat([ref.iloc[:4 * R], ref.iloc[:4 * R], ref.iloc[8 * R:]], ignore_index=True)
    with pytest.raises(ValueError, match=f"not every \\(id, controller, group\\) exactly once: "
                                         f"{12 * R} rows for 12 ids × {R} \\(controller, group\\), "
                                         f"{4 * R} duplicate, {4 * R} missing"):
        aggregation._check_complete(space, bad)
    with pytest.raises(ValueError, match=f"{8 * R} rows .* 0 duplicate, {4 * R} missing"):
        aggregation._check_complete(space, ref.iloc[:8 * R])
    assert np.array_equal(ref["id"].to_numpy(), np.repeat(np.arange(12), R))
    # The group column of the structural space: H_c2 in both PPR groups, the baseline once.
    assert ref["group"].tolist()[:R] == [g for _, g in space.row_keys]
