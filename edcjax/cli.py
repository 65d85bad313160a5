"""The ``edcjax`` command.

::

    edcjax run CONFIG.toml [--out DIR] [--set key=value ...] [--fast] [--quiet]
    edcjax simulate CONFIG.toml [--out DIR]    # alias: run, requiring kind = "simulate"
    edcjax linear | compare | cpu-load ...     # the same for the other kinds
    edcjax --version

``--out`` defaults to ``results/<config stem>`` (relative to the working directory); the
command prints where it wrote. ``--set`` reaches entries of arrays of tables by index
(``--set disturbance.sheets[0].pages_per_min=60``, :func:`edcjax.config.apply_overrides`).
Progress goes to stderr (:mod:`edcjax.progress`: a bar on a terminal, timestamped lines
otherwise); ``--quiet`` silences it.

Config errors (unknown keys, wrong types, out-of-range values, TOML syntax errors) are
reported on one line naming the dotted key, with exit status 2 and no traceback, before
anything is compiled.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .config import (ConfigError, apply_overrides, check_encodable, load_toml, set_limits,
                     validate_limits)
from . import __version__, progress
from .jobs import KINDS, job_module

EXIT_CONFIG = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="edcjax",
        description="Event-driven motor control: spatial-domain JAX simulation and analysis.",
    )
    p.add_argument("--version", action="version", version=f"edcjax {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("run", *KINDS):
        help_text = (
            "run any experiment config (dispatch on its `kind`)" if name == "run"
            else f"run a kind = \"{name}\" config (alias of `run`)"
        )
        sp = sub.add_parser(name, help=help_text)
        sp.add_argument("config", help="experiment config (TOML)")
        sp.add_argument("--out", default=None,
                        help="output directory (default: results/<config file name without .toml>)")
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set reference.speed_rad_s=300")
        sp.add_argument("--fast", action="store_true",
                        help="small sizes for a quick check (CI); same code paths")
        sp.add_argument("--quiet", action="store_true",
                        help="no progress on stderr (errors and the final line still print)")
    return p


def _fail(message: str) -> int:
    print(f"edcjax: error: {message}", file=sys.stderr)
    return EXIT_CONFIG


def default_out(config_path: str) -> str:
    """``results/<config stem>``: where a run writes without ``--out``."""
    return os.path.join("results", Path(config_path).stem)


def _probe_out(path: str) -> None:
    """Make sure DIR can be created and written, before any work (one-line error if not)."""
    import tempfile

    out = os.path.abspath(path)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ConfigError("--out", f"{path} exists and is not a directory")
    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".edcjax-probe-"):
            pass
    except OSError as exc:
        raise ConfigError("--out", f"{path} cannot be written ({exc.strerror or exc})") from None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.out is None:
        args.out = default_out(args.config)
    progress.configure(quiet=args.quiet)
    try:
        config = load_toml(args.config)
        apply_overrides(config, args.set)
        check_encodable(config)
        # [limits] applies to the whole run (every section of a paper config).
        set_limits(validate_limits(config))
        kind = config.get("kind", None if args.command == "run" else args.command)
        if kind is None:
            raise ConfigError("kind", f"is required (one of {sorted(KINDS)})")
        if not isinstance(kind, str) or kind not in KINDS:
            raise ConfigError("kind", f"must be one of {sorted(KINDS)}, got {kind!r}")
        if args.command != "run" and kind != args.command:
            raise ConfigError("kind", f"is {kind!r} but the command is `edcjax {args.command}`")
        config["kind"] = kind
        job = job_module(kind)
        if kind == "paper":  # its sections name configs relative to this file
            cfg = job.validate(config, source_path=args.config)
        else:
            cfg = job.validate(config)
        _probe_out(args.out)
    except ConfigError as exc:
        return _fail(str(exc))

    # Only now import jax (validation never compiles anything).
    import jax

    jax.config.update("jax_enable_x64", True)
    from .output import Output

    # The manifest hashes the config with its resolved form, --fast and the --set overrides.
    out = Output(args.out, kind=kind, config=config, resolved=cfg, fast=args.fast, overrides=args.set,
                 argv=sys.argv[1:] if argv is None else list(argv))
    try:
        job.run(cfg, out, fast=args.fast)
    except ConfigError as exc:  # a check that needs computed values (rare)
        return _fail(str(exc))
    out.finish(title=config.get("title") or None)
    print(f"edcjax: {kind} written to {os.path.abspath(args.out)} (report.md)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
