"""The README's config reference is the one generated from the schema (edcjax.schema.reference).

The text between the ``config-reference`` markers of README.md must equal
:func:`edcjax.schema.reference.render`: a field added, renamed, re-bounded or re-described in
:mod:`edcjax.schema.scenario` without regenerating the README
(``python -m edcjax.schema.reference --write README.md``) fails here. The generator itself is
checked to list every field of every table with its unit, default and bounds.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from edcjax.schema import reference
from edcjax.schema.scenario import TABLES

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_readme_config_reference_is_up_to_date():
    text = README.read_text(encoding="utf-8")
    assert text.count(reference.START) == 1 and text.count(reference.END) == 1
    assert reference.replace_between_markers(text, reference.render()) == text, (
        "README.md's config reference is out of date: run python -m edcjax.schema.reference --write README.md")


def test_check_mode_fails_on_a_stale_copy(tmp_path):
    stale = tmp_path / "README.md"
    stale.write_text(f"# x\n\n{reference.START}\nold table\n{reference.END}\n\ntail\n", encoding="utf-8")
    assert reference.main(["--check", str(stale)]) == 1
    assert reference.main(["--write", str(stale)]) == 0
    assert reference.main(["--check", str(stale)]) == 0
    text = stale.read_text(encoding="utf-8")
    assert text.startswith("# x\n\n") and text.endswith("\n\ntail\n") and "old table" not in text


def test_markers_must_be_there_once(tmp_path):
    with pytest.raises(ValueError, match="expected one"):
        reference.replace_between_markers("no markers", "body")
    with pytest.raises(ValueError, match="expected one"):
        reference.replace_between_markers(f"{reference.END} {reference.START}", "body")


def test_every_field_is_listed_with_unit_default_and_bounds():
    text = reference.render()
    for name, model in TABLES.items():
        section = text.split(f"### `{reference._heading(name)}`\n", 1)[1].split("\n### ", 1)[0]
        for field, info in model.model_fields.items():
            if reference._type(info.annotation) == "array of tables":
                continue
            row = next((ln for ln in section.splitlines() if ln.startswith(f"| `{field}` |")), None)
            assert row is not None, f"{name}.{field} missing from the reference"
            cells = [c.strip() for c in row.strip("|").split(" | ")]
            assert len(cells) == 6, row
            assert cells[5], f"{name}.{field} has no description"
    motor = text.split("### `[motor]`", 1)[1]
    assert "| `inertia_kgm2` | number | kg·m² | 0.000183 | > 0 |" in motor
    assert "| `speed_rad_s` | number | rad/s | required | > 0, ≤ 100000 |" in text
    assert "| `delay_fraction` | number |  | — | ≥ 0, < 1 |" in text
    assert "| `max_steps` | number |  | 2e10 | > 0 |" in text
    # a description with |u| keeps the Markdown table intact
    assert "\\|u\\| ≤ voltage_limit_V" in text


def test_write_copies_the_job_docstrings():
    """--write also refreshes the kinds' "schema (from edcjax/jobs/X.py)" blocks, which
    tests/test_readme_snippets.py compares with the module docstrings."""
    from edcjax.jobs import simulate

    stale = ("<summary>schema (from <code>edcjax/jobs/simulate.py</code>)</summary>\n\n"
             "```text\nold words\n```\n")
    fresh = reference.sync_job_blocks(stale)
    assert "old words" not in fresh and simulate.__doc__.strip() in fresh
    assert reference.sync_job_blocks(fresh) == fresh
    text = README.read_text(encoding="utf-8")
    assert reference.sync_job_blocks(text) == text
