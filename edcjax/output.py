"""The output directory of an experiment, the same layout for every kind.

::

    DIR/
      manifest.json   config, config hash, versions, seed, devices, wall time
      summary.json    the headline numbers of the run
      tables/         NAME.csv and NAME.md for every table
      figures/        NAME.png for every figure
      report.md       links every table and figure with its caption

Files are written atomically (a temporary file, then ``os.replace``), so an interrupted
run never leaves a half-written table behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["Output", "atomic_write_bytes", "atomic_write_text", "config_hash"]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(x: Any) -> Any:
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def config_hash(config: dict) -> str:
    """SHA-256 of the canonical JSON form of a config (order of keys does not matter)."""
    blob = json.dumps(_jsonable(config), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def _frame_to_markdown(frame, floatfmt: str = ".6g") -> str:
    """A GitHub Markdown table (no dependency on `tabulate`)."""
    cols = [str(c) for c in frame.columns]
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for row in frame.itertuples(index=False):
        cells = []
        for v in row:
            if isinstance(v, float):
                cells.append(format(v, floatfmt))
            else:
                cells.append(str(v).replace("|", "\\|").replace("\n", " "))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


class Output:
    """Collects tables, figures and text of one run and writes the report at the end."""

    def __init__(self, root: str | Path, *, kind: str, config: dict):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "tables").mkdir(exist_ok=True)
        (self.root / "figures").mkdir(exist_ok=True)
        self.kind = kind
        self.config = config
        self.sections: list[str] = []
        self.summary: dict[str, Any] = {}
        self.t0 = time.time()

    def text(self, markdown: str) -> None:
        """Add a paragraph or heading to report.md."""
        self.sections.append(markdown.rstrip() + "\n")

    def table(self, name: str, frame, caption: str, *, floatfmt: str = ".6g") -> Path:
        """Write ``tables/NAME.csv`` and ``tables/NAME.md`` and link them in the report."""
        csv_path = self.root / "tables" / f"{name}.csv"
        atomic_write_text(csv_path, frame.to_csv(index=False))
        md = _frame_to_markdown(frame, floatfmt)
        atomic_write_text(self.root / "tables" / f"{name}.md", f"{caption}\n\n{md}")
        self.sections.append(
            f"**Table `{name}`** ([csv](tables/{name}.csv)). {caption}\n\n{md}"
        )
        return csv_path

    def figure(self, name: str, fig, caption: str, *, dpi: int = 130) -> Path:
        """Write ``figures/NAME.png`` and link it in the report; closes the figure."""
        import io

        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        path = self.root / "figures" / f"{name}.png"
        atomic_write_bytes(path, buf.getvalue())
        self.sections.append(f"![{name}](figures/{name}.png)\n\n*Figure `{name}`.* {caption}\n")
        return path

    def value(self, key: str, value: Any) -> None:
        """Record a headline number in summary.json."""
        self.summary[key] = _jsonable(value)

    def finish(self, title: str | None = None) -> None:
        """Write summary.json, manifest.json and report.md."""
        atomic_write_text(self.root / "summary.json", json.dumps(self.summary, indent=2) + "\n")
        atomic_write_text(
            self.root / "manifest.json",
            json.dumps(manifest(self.config, kind=self.kind, wall_s=time.time() - self.t0), indent=2)
            + "\n",
        )
        head = f"# {title or 'edcjax ' + self.kind + ' report'}\n\n"
        atomic_write_text(self.root / "report.md", head + "\n".join(self.sections))


def manifest(config: dict, *, kind: str, wall_s: float | None = None, seed: int | None = None) -> dict:
    """Provenance of a run: config and its hash, versions, devices, x64 flag, wall time."""
    import importlib.metadata as md

    versions = {}
    for pkg in ("edcjax", "jax", "jaxlib", "numpy", "scipy", "equinox", "optax",
                "control", "pandas", "matplotlib"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    try:
        import jax

        devices = [str(d) for d in jax.devices()]
        x64 = bool(jax.config.read("jax_enable_x64"))
    except Exception:  # pragma: no cover - jax always present in practice
        devices, x64 = [], None
    if seed is None:
        seed = config.get("seed") if isinstance(config, dict) else None
    return {
        "kind": kind,
        "config": _jsonable(config),
        "config_hash": config_hash(config),
        "versions": versions,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "devices": devices,
        "x64": x64,
        "seed": seed,
        "wall_s": wall_s,
        "created_unix_s": time.time(),
    }
