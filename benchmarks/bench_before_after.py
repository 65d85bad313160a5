"""Monte Carlo sweep throughput of two checkouts (before/after a change), alternated in one run.

A script, not a timed test. Usage::

    python benchmarks/bench_before_after.py --before-tree /work/wt-old \\
        [--before-config PATH] [--after-tree .] [--after-config PATH] [--n 2048] [--chunk 1024]
        [--settle-s S] [--print-s S] [--rounds 3] [--devices 2] [--out results/bench-ab]

Issue 19 asks that the sweep throughput on ``experiments/robustness.toml`` stays within
10 % of what it was before the config rewrite, "measured before and after in the same run".
Each checkout runs in its own **persistent worker process** (``--worker``, with
``PYTHONPATH`` set to that checkout: the two trees have the same package name, so they
cannot share a process), on its own copy of the config (each tree's
``experiments/robustness.toml`` by default: the old one in the old format, the new one in
the new), shortened the same way in both (``--n`` scenarios, ``--chunk`` per chunk,
``--settle-s`` + ``--print-s`` of window; every other key as in the file, i.e. the same
controllers, tolerances, spectrum and sheets). Each worker

1. builds the space and runs one untimed sweep (tracing, compilation, the one-time imports
   of pandas/pyarrow), the two workers one after the other so that they never compete;
2. then, on the orchestrator's command, runs one timed sweep at a time
   (:func:`edcjax.montecarlo.run_sweep` into a fresh temporary directory: generation on the
   device, chunking, Parquet chunk files, the per-scenario table).

The orchestrator alternates the timed sweeps, ABBA order (round k: before then after for
even k, after then before for odd k), so a drift of the shared machine's speed falls on both
alike. It reports each sweep's scenarios/s (ids × all controllers per wall second), the
ratio after/before of the medians, of the best sweeps, and the median of the per-round
paired ratios, for the wall rate and for the rate per CPU second (user + system time of the
worker, all threads: on a shared machine the steadier figure, see :func:`evaluate`); the
verdict is ``met`` when the median paired ratio of the CPU rate is ≥ 0.9 (at most 10 %
slower).

It writes ``before_after.json`` and ``before_after.md`` into ``--out``. On a CPU, unless
``XLA_FLAGS`` is set, both workers get ``bench_core.default_xla_flags(--devices)``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TARGET_RATIO = 0.9  # issue 19: "within 10 %" of today's throughput (slower by at most 10 %)


def _args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--config", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--before-tree", default="/work/wt-old", help="checkout of the code before")
    ap.add_argument("--before-config", default=None,
                    help="config for the code before (default BEFORE_TREE/experiments/robustness.toml)")
    ap.add_argument("--after-tree", default=str(ROOT), help="checkout of the code after (default: this one)")
    ap.add_argument("--after-config", default=None,
                    help="config for the code after (default AFTER_TREE/experiments/robustness.toml)")
    ap.add_argument("--n", type=int, default=2048, help="scenarios per sweep")
    ap.add_argument("--chunk", type=int, default=1024, help="chunk_size (the config's: 1024)")
    ap.add_argument("--settle-s", type=float, default=None,
                    help="simulation.settle_s (default: the config's, 2 s)")
    ap.add_argument("--print-s", type=float, default=None,
                    help="simulation.print_s (default: the config's, 5 s)")
    ap.add_argument("--rounds", type=int, default=3, help="timed sweeps per checkout")
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1,
                    help="XLA host devices (ignored if XLA_FLAGS is set)")
    ap.add_argument("--out", default="results/bench-ab", help="output directory")
    return ap.parse_args(argv)


# --- the worker (runs inside one checkout) ---------------------------------------------------
def _shorten(raw: dict, n: int, chunk: int, settle_s: float | None, print_s: float | None) -> str:
    """Apply the benchmark's size to a config of either format in place; return the format.

    Old format (before issue 19): everything under ``[montecarlo]``, the window in
    ``[montecarlo.simulation]``. New format: the scenario tables at the top level, the
    window in ``[simulation]``."""
    mc = raw["montecarlo"]
    mc.update(n_scenarios=n, chunk_size=chunk, progress=False, worst_k=0)
    old = "simulation" in mc or "motor" in mc or "edc" in mc
    sim = mc.setdefault("simulation", {}) if old else raw.setdefault("simulation", {})
    sim.update({k: v for k, v in (("settle_s", settle_s), ("print_s", print_s)) if v is not None})
    return "old" if old else "new"


def _space(raw: dict):
    from edcjax import montecarlo as mc

    cls = mc.MonteCarloSpace
    if hasattr(cls, "from_config"):  # the new format: the whole config
        return cls.from_config(raw)
    return cls.from_table(raw["montecarlo"])  # the old one: its [montecarlo] table


def _tree_commit(tree: Path) -> dict:
    def git(*a):
        r = subprocess.run(["git", "-C", str(tree), *a], capture_output=True, text=True)
        return r.stdout.strip()

    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


def _cpu_s() -> float:
    """User + system CPU seconds of this process, all its threads (XLA's included)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def worker(args) -> None:
    """Build the space, then answer commands on stdin (``warm``, ``run``, ``quit``) with one
    JSON line each on stdout."""
    import tomllib

    import jax

    jax.config.update("jax_enable_x64", True)
    import edcjax
    from edcjax import montecarlo as mc

    raw = tomllib.loads(Path(args.config).read_text())
    fmt = _shorten(raw, args.n, args.chunk, args.settle_s, args.print_s)
    space = _space(raw)
    tree = Path(edcjax.__file__).resolve().parents[1]
    hello = {"format": fmt, "edcjax": str(tree), **_tree_commit(tree), "n_scenarios": space.n_scenarios,
             "controllers": list(space.controllers), "n_chunks": space.n_chunks,
             "edc_window": list(space.edc_window), "baseline_window": list(space.baseline_window),
             "devices": jax.local_device_count(), "jax": jax.__version__}
    print(json.dumps(hello), flush=True)
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "quit":
            break
        with tempfile.TemporaryDirectory() as tmp:
            c0 = _cpu_s()
            t0 = time.perf_counter()
            res = mc.run_sweep(space, tmp, resume=False, progress=False)
            wall = time.perf_counter() - t0
            cpu = _cpu_s() - c0
            rows = len(res.table)
        print(json.dumps({"cmd": cmd, "wall_s": wall, "cpu_s": cpu,
                          "scenarios_per_s": space.n_scenarios / wall,
                          "scenarios_per_cpu_s": space.n_scenarios / cpu,
                          "loop_scenarios_per_s": res.scenarios_per_s, "rows": rows}), flush=True)


# --- the orchestrator ------------------------------------------------------------------------
class Worker:
    def __init__(self, name: str, tree: Path, config: Path, args, env: dict):
        self.name = name
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--config", str(config),
               "--n", str(args.n), "--chunk", str(args.chunk)]
        for flag, v in (("--settle-s", args.settle_s), ("--print-s", args.print_s)):
            if v is not None:
                cmd += [flag, str(v)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env={**env, "PYTHONPATH": str(tree)}, cwd=str(tree))
        self.hello = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} exited ({self.proc.wait()}) without an answer")
        return json.loads(line)

    def ask(self, cmd: str) -> dict:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=60)


def _median(xs):
    return statistics.median(xs) if xs else float("nan")


def _ratios(before: list[float], after: list[float]) -> dict:
    paired = [a / b for a, b in zip(after, before, strict=True)]
    return {"before_median": _median(before), "after_median": _median(after),
            "before_best": max(before), "after_best": max(after),
            "ratio_of_medians": _median(after) / _median(before),
            "ratio_of_best": max(after) / max(before),
            "paired_ratios": paired, "median_paired_ratio": _median(paired)}


def evaluate(sweeps: dict) -> dict:
    """After/before ratios of two rates: scenarios per wall second and per CPU second (the
    process's user + system time, all threads). Of each: the ratio of the medians, of the
    best sweeps, and the median of the per-round paired ratios (each pair ran back to back).

    On a shared machine the wall rate of one sweep moves by up to 2× with the other
    processes' load; the CPU time is what the sweep itself spent and moves far less, so the
    verdict is on the median paired ratio of the CPU rate, and the wall figures are
    reported next to it."""
    rate = {k: _ratios([r[k] for r in sweeps["before"]], [r[k] for r in sweeps["after"]])
            for k in ("scenarios_per_s", "scenarios_per_cpu_s")}
    verdict = rate["scenarios_per_cpu_s"]["median_paired_ratio"]
    return {"wall": rate["scenarios_per_s"], "cpu": rate["scenarios_per_cpu_s"],
            "target": f"after/before >= {TARGET_RATIO} (median paired ratio of scenarios per CPU second)",
            "verdict_ratio": verdict, "met": bool(verdict >= TARGET_RATIO)}


def _window_text(setup: dict) -> str:
    parts = [f"{setup[k]:g} s" if setup[k] is not None else "the config's" for k in ("settle_s", "print_s")]
    return f"settle {parts[0]} + print {parts[1]}"


def markdown(res: dict) -> str:
    h, ev = res["workers"], res["result"]
    lines = [
        "# Monte Carlo sweep throughput before/after (issue 19)", "",
        f"{res['setup']['n']} scenarios × {', '.join(h['before']['controllers'])} "
        f"(chunks of {res['setup']['chunk']}), window {_window_text(res['setup'])} "
        f"(event-driven {h['before']['edc_window'][0]} pulses; baseline "
        f"{h['before']['baseline_window'][0]} samples), {h['before']['devices']} XLA device(s), "
        f"{res['machine']['cpu']} ({res['machine']['cores']} cores, shared), {res['machine']['date']}.", "",
        "| checkout | commit | config | sweeps: scenarios/s (wall) | median | scenarios/CPU-s | median |",
        "| --- | --- | --- | --- | --- | --- | --- |"]
    for side in ("before", "after"):
        w = h[side]
        lines.append(f"| {side} | `{w['commit'][:10]}`{' (+ uncommitted)' if w['dirty'] else ''} | "
                     f"`{res['setup'][side + '_config']}` ({w['format']} format) | "
                     + " / ".join(f"{r['scenarios_per_s']:.0f}" for r in res["sweeps"][side])
                     + f" | {ev['wall'][side + '_median']:.0f} | "
                     + " / ".join(f"{r['scenarios_per_cpu_s']:.0f}" for r in res["sweeps"][side])
                     + f" | {ev['cpu'][side + '_median']:.0f} |")
    lines += ["", "| after/before | wall rate | CPU rate |", "| --- | --- | --- |"]
    for key, text in (("ratio_of_medians", "ratio of the medians"), ("ratio_of_best", "ratio of the best"),
                      ("median_paired_ratio", "median per-round ratio")):
        lines.append(f"| {text} | {ev['wall'][key]:.3f} | {ev['cpu'][key]:.3f} |")
    lines.append("| per round (back to back) | " + ", ".join(f"{r:.3f}" for r in ev["wall"]["paired_ratios"])
                 + " | " + ", ".join(f"{r:.3f}" for r in ev["cpu"]["paired_ratios"]) + " |")
    lines += ["", f"Target: {ev['target']}: {ev['verdict_ratio']:.3f}, "
                  f"**{'met' if ev['met'] else 'NOT met'}**.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    args = _args(argv)
    if args.worker:
        worker(args)
        return
    env = dict(os.environ)
    if "XLA_FLAGS" not in env:
        sys.path.insert(0, str(HERE))
        from bench_core import default_xla_flags

        env["XLA_FLAGS"] = default_xla_flags(args.devices)
    trees = {"before": Path(args.before_tree).resolve(), "after": Path(args.after_tree).resolve()}
    configs = {"before": Path(args.before_config or trees["before"] / "experiments" / "robustness.toml"),
               "after": Path(args.after_config or trees["after"] / "experiments" / "robustness.toml")}
    t_start = time.perf_counter()
    workers, warm = {}, {}
    try:
        for side in ("before", "after"):  # one at a time: compilation never overlaps a run
            workers[side] = Worker(side, trees[side], configs[side].resolve(), args, env)
            warm[side] = workers[side].ask("warm")
            print(f"{side}: {workers[side].hello['format']} format, {workers[side].hello['commit'][:10]}, "
                  f"warm-up sweep {warm[side]['wall_s']:.1f} s", file=sys.stderr)
        sweeps = {"before": [], "after": []}
        for k in range(args.rounds):
            order = ("before", "after") if k % 2 == 0 else ("after", "before")
            for side in order:
                r = workers[side].ask("run")
                sweeps[side].append(r)
                print(f"round {k + 1} {side}: {r['wall_s']:.2f} s, {r['scenarios_per_s']:.1f} scenarios/s",
                      file=sys.stderr)
    finally:
        for w in workers.values():
            w.close()
    result = evaluate(sweeps)
    cpu = "unknown"
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    res = {"schema_version": 1,
           "setup": {"n": args.n, "chunk": args.chunk, "settle_s": args.settle_s, "print_s": args.print_s,
                     "rounds": args.rounds, "order": "ABBA (before first in even rounds)",
                     "before_config": str(configs["before"]), "after_config": str(configs["after"]),
                     "argv": sys.argv, "wall_s": time.perf_counter() - t_start},
           "machine": {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
                       "XLA_FLAGS": env.get("XLA_FLAGS"),
                       "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")},
           "workers": {s: w.hello for s, w in workers.items()}, "warmup": warm, "sweeps": sweeps,
           "result": result}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "before_after.json").write_text(json.dumps(res, indent=2) + "\n")
    md = markdown(res)
    (out / "before_after.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
