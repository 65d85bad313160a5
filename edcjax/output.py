"""The output directory of an experiment, the same layout for every kind.

::

    DIR/
      manifest.json   config, resolved config, flags (--fast), --set overrides, their
                      hash, versions, seed, devices, wall time
      summary.json    the headline numbers of the run
      tables/         NAME.csv and NAME.md for every table
      figures/        NAME.png for every figure
      report.md       run facts, then every table (short ones inline, long ones linked)
                      and figure with its caption

Files are written atomically (a temporary file, then ``os.replace``), so an interrupted
run never leaves a half-written table behind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import re
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["INLINE_MAX_ROWS", "Output", "atomic_write_bytes", "atomic_write_text", "config_hash",
           "github_anchor", "heading_anchors", "run_identity"]

INLINE_MAX_ROWS = 25
"""Tables longer than this go only to ``tables/`` and are linked from report.md with their
row count: a 400-row table inline buries the text around it (issue 17)."""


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
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _jsonable(dataclasses.asdict(x))
    if isinstance(x, (set, frozenset)):
        return sorted((_jsonable(v) for v in x), key=repr)
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if hasattr(x, "__array__"):  # a JAX array
        import numpy as np

        return _jsonable(np.asarray(x))
    # Anything else (an object in a resolved config): its type, never an address, so that
    # the manifest is always written and its hash stays reproducible.
    return f"<{type(x).__module__}.{type(x).__qualname__}>"


def config_hash(config: dict) -> str:
    """SHA-256 of the canonical JSON form of a config (order of keys does not matter)."""
    blob = json.dumps(_jsonable(config), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def run_identity(config: dict, *, resolved: Any = None, flags: dict | None = None,
                 overrides: list[str] | None = None) -> dict:
    """What determines a run's results, the object the manifest's ``config_hash`` covers.

    ``config``: the TOML as loaded, with the ``--set`` overrides applied; ``resolved``: the
    job's validated config (defaults filled in; for ``kind = "paper"`` every section's own
    config, resolved); ``flags``: the command-line flags that change the computation
    (``fast``); ``overrides``: the ``--set KEY=VALUE`` strings, in order. A full and a
    ``--fast`` run of one config therefore have different hashes, and so do two runs that
    differ by an override.
    """
    return {"config": _data_files_by_content(config), "resolved": _data_files_by_content(resolved),
            "flags": dict(flags or {}), "overrides": list(overrides or [])}


# Keys whose value is a data file read by the run (edcjax.measured): config.resolve_data_paths
# makes them absolute, so the hash would depend on where the checkout sits and not on what the
# file holds. For the hash they are replaced by the file's name and the SHA-256 of its bytes.
DATA_FILE_KEYS = ("measured_csv", "csv")


def _data_files_by_content(x: Any) -> Any:
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if k in DATA_FILE_KEYS and isinstance(v, (str, Path)) and Path(v).is_file():
                out[k] = {"file": Path(v).name, "sha256": hashlib.sha256(Path(v).read_bytes()).hexdigest()}
            else:
                out[k] = _data_files_by_content(v)
        return out
    if isinstance(x, (list, tuple)):
        return [_data_files_by_content(v) for v in x]
    return x


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case, punctuation removed (letters,
    digits, ``_``, ``-`` and spaces kept), spaces turned into ``-``. Repeats get ``-1``,
    ``-2``, … (:func:`heading_anchors`)."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def heading_anchors(markdown: str) -> list[tuple[int, str, str]]:
    """(level, text, anchor) of every ATX heading of ``markdown`` outside code fences, with
    GitHub's numbering of repeated anchors."""
    seen: dict[str, int] = {}
    out = []
    fence = False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
            continue
        m = None if fence else re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if m is None:
            continue
        base = github_anchor(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.append((len(m.group(1)), m.group(2), base if n == 0 else f"{base}-{n}"))
    return out


def _duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(round(seconds), 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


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

    def __init__(self, root: str | Path, *, kind: str, config: dict, resolved: Any = None,
                 fast: bool = False, flags: dict | None = None, overrides: list[str] | None = None,
                 argv: list[str] | None = None):
        """``config``: the config as loaded (with the overrides applied); ``resolved``: the
        job's validated config; ``fast`` and the other ``flags``, the ``--set`` strings
        ``overrides`` and the command line ``argv`` are recorded in manifest.json (all but
        ``argv`` enter its hash, :func:`run_identity`)."""
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "tables").mkdir(exist_ok=True)
        (self.root / "figures").mkdir(exist_ok=True)
        self.kind = kind
        self.config = config
        self.resolved = resolved
        self.flags = {"fast": bool(fast), **(flags or {})}
        self.overrides = list(overrides or [])
        self.argv = None if argv is None else list(argv)
        self.sections: list[str] = []
        self.front: list[str] = []
        self.summary: dict[str, Any] = {}
        self.t0 = time.time()

    @property
    def fast(self) -> bool:
        return bool(self.flags.get("fast"))

    def text(self, markdown: str) -> None:
        """Add a paragraph or heading to report.md."""
        self.sections.append(markdown.rstrip() + "\n")

    def front_text(self, markdown: str) -> None:
        """Add text to the top of report.md, right after the title and the run facts (a
        summary; written by the job at its end, shown first)."""
        self.front.append(markdown.rstrip() + "\n")

    def table(self, name: str, frame, caption: str, *, floatfmt: str = ".6g",
              inline: bool | int | None = None, display=None) -> Path:
        """Write ``tables/NAME.csv`` and ``tables/NAME.md`` and link them in the report.

        The table is shown in report.md too if it has at most ``inline`` rows (``None``:
        :data:`INLINE_MAX_ROWS`; ``True``: always; ``False``: never); a longer one is only
        linked, with its row count. ``display``: the frame the report shows instead (the same
        rows in other units, e.g. milliseconds); the files keep ``frame``.
        """
        csv_path = self.root / "tables" / f"{name}.csv"
        atomic_write_text(csv_path, frame.to_csv(index=False))
        md = _frame_to_markdown(frame, floatfmt)
        atomic_write_text(self.root / "tables" / f"{name}.md", f"{caption}\n\n{md}")
        limit = INLINE_MAX_ROWS if inline is None else inline
        show = limit if isinstance(limit, bool) else len(frame) <= int(limit)
        if show:
            shown = md if display is None else _frame_to_markdown(display, floatfmt)
            self.sections.append(
                f"**Table `{name}`** ([csv](tables/{name}.csv)). {caption}\n\n{shown}"
            )
        else:
            self.sections.append(
                f"**Table `{name}`** ({len(frame)} rows × {len(frame.columns)} columns, not shown "
                f"here: [csv](tables/{name}.csv), [md](tables/{name}.md)). {caption}\n"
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
        wall_s = time.time() - self.t0
        atomic_write_text(self.root / "summary.json", json.dumps(self.summary, indent=2) + "\n")
        m = manifest(self.config, kind=self.kind, wall_s=wall_s, resolved=self.resolved,
                     flags=self.flags, overrides=self.overrides)
        if self.argv is not None:
            m["argv"] = self.argv
        atomic_write_text(self.root / "manifest.json", json.dumps(m, indent=2) + "\n")
        head = f"# {title or 'edcjax ' + self.kind + ' report'}\n\n{self.run_facts(wall_s, m)}\n"
        atomic_write_text(self.root / "report.md", head + "\n".join(self.front + self.sections))

    def run_facts(self, wall_s: float, m: dict) -> str:
        """The report's first line: fast or full, overrides, wall time, version, hash."""
        mode = ("**fast** (`--fast`: shortened windows and sweeps, a check of the code paths, "
                "not the numbers to quote)" if self.fast else "**full** (no `--fast`)")
        sets = (" · overrides: " + ", ".join(f"`--set {o}`" for o in self.overrides)
                if self.overrides else "")
        return (f"Run: {mode}{sets} · wall time {_duration(wall_s)} · edcjax "
                f"{m['versions'].get('edcjax')} · config hash `{m['config_hash'][:12]}` "
                "([manifest.json](manifest.json))\n")


def manifest(config: dict, *, kind: str, wall_s: float | None = None, seed: int | None = None,
             resolved: Any = None, flags: dict | None = None,
             overrides: list[str] | None = None) -> dict:
    """Provenance of a run: config and its hash, versions, devices, x64 flag, wall time.

    Without ``resolved``, ``flags`` and ``overrides`` the hash is that of ``config`` alone
    (a Monte Carlo sweep's chunk manifest); with any of them it covers
    :func:`run_identity`, all recorded here too.
    """
    import importlib.metadata as md

    from . import __version__

    # edcjax's own version from the code that runs, not the installed metadata (an editable
    # install keeps the version of its last `pip install`).
    versions = {"edcjax": __version__}
    for pkg in ("jax", "jaxlib", "numpy", "scipy", "equinox", "optax", "pydantic",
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
    extra = {}
    hashed = config
    if resolved is not None or flags is not None or overrides is not None:
        ident = run_identity(config, resolved=resolved, flags=flags, overrides=overrides)
        hashed = ident
        extra = {"flags": _jsonable(ident["flags"]), "fast": bool(ident["flags"].get("fast", False)),
                 "overrides": ident["overrides"], "resolved": _jsonable(resolved)}
    return {
        "kind": kind,
        "config": _jsonable(config),
        **extra,
        "config_hash": config_hash(hashed),
        "versions": versions,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "devices": devices,
        "x64": x64,
        "seed": seed,
        "wall_s": wall_s,
        "created_unix_s": time.time(),
    }
