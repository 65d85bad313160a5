"""The example notebooks execute cleanly (fast mode) and each .ipynb is in sync with its .py.

The jupytext percent-format ``.py`` files are the source of truth; the paired ``.ipynb``
are committed without outputs. Executed copies are written to a temporary directory only.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
KERNEL = "python3"


def _ensure_kernel() -> None:
    from jupyter_client.kernelspec import find_kernel_specs

    if KERNEL not in find_kernel_specs():
        subprocess.run([sys.executable, "-m", "ipykernel", "install", "--user", "--name", KERNEL],
                       check=True, capture_output=True)


def _sources(nb) -> list[tuple[str, str]]:
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


def test_all_four_notebooks_present():
    names = {p.stem for p in NOTEBOOKS}
    assert names == {"01_spatial_domain", "02_linear_analysis", "03_monte_carlo", "04_tuning"}
    for p in NOTEBOOKS:
        assert p.with_suffix(".py").exists(), f"{p.name} has no paired .py"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_ipynb_in_sync_with_py(path):
    nb_ipynb = jupytext.read(path)
    nb_py = jupytext.read(path.with_suffix(".py"))
    assert _sources(nb_ipynb) == _sources(nb_py), (
        f"{path.name} is out of sync with its .py: run `jupytext --sync notebooks/{path.stem}.py`"
    )
    assert nb_ipynb.metadata.get("jupytext", {}).get("formats") == "ipynb,py:percent"
    for cell in nb_ipynb.cells:
        if cell.cell_type == "code":
            assert not cell.get("outputs"), f"{path.name}: committed outputs must be empty"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    _ensure_kernel()
    # The kernel inherits the environment: fast sizes, and the notebooks' own directory.
    monkeypatch.setenv("EDCJAX_NOTEBOOK_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name=KERNEL, resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    try:
        client.execute(cwd=str(NOTEBOOK_DIR))
    finally:
        nbformat.write(nb, tmp_path / path.name)  # the executed copy, for inspection
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, f"{path.name}: cell raised {errors[0].get('ename')}: {errors[0].get('evalue')}"
