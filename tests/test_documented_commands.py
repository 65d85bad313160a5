"""Every ``edcjax ...`` command that the README, the docs and the generated reports print runs
as written, in ``--fast`` form.

Where the commands come from:

- ``README.md`` and ``docs/*.md``: shell code blocks (``pip install -e . && edcjax run ...``:
  the part after ``&&``) and inline code (the gallery caption ``edcjax simulate
  experiments/edc_388.toml``). A line with placeholders in capitals (``CONFIG.toml``,
  ``DIR``, ``KIND``) or ``[--option]`` brackets is syntax, not a command;
- the ``# Run:`` comments of ``experiments/*.toml``;
- the reports the tests generate: the worstcase report's command that re-runs the worst
  scenario (generated here at a tiny size).

A command runs in-process through :func:`edcjax.cli.main` (no interpreter start, no second
JAX import), from a temporary working directory: a relative config path is anchored at the
repository root, ``--fast`` is added, and ``--out`` stays as written, so a relative one
lands under the temporary directory and a command without ``--out`` exercises the default
``results/<config stem>``. It must exit 0 and write ``report.md`` where the command says.

Every command is *checked* (parsed, its config validated, its output directory made) with
the job's ``run`` stubbed: that is what "fails as written" was about, and it is cheap. The
README's and the reports' commands are also *run*. The main job's command is run only under
``-m slow``: ``tests/test_paper.py`` runs the same command (``run experiments/paper.toml
--out DIR --fast``) in every default run. The ``# Run:`` comments of the other configs are
run by each kind's own tests.
"""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest

from edcjax.cli import default_out, main

ROOT = Path(__file__).resolve().parents[1]

SHELL_FENCE = re.compile(r"^```(?:bash|sh|shell|console)?[ \t]*\n(.*?)^```", re.S | re.M)
ANY_FENCE = re.compile(r"^```.*?^```", re.S | re.M)
INLINE = re.compile(r"`(edcjax [^`\n]+)`")
PLACEHOLDER = re.compile(r"\b[A-Z]{3,}\b|\[--")


def _runnable(command: str) -> bool:
    """A command, not syntax (placeholders) or a mention of a subcommand (``edcjax simulate``)."""
    if PLACEHOLDER.search(command):
        return False
    words = shlex.split(command)
    return len(words) >= 2 and (words[1].startswith("--") or len(words) >= 3)


def commands_in_markdown(text: str) -> list[str]:
    """The ``edcjax`` commands of a Markdown text (shell code blocks, inline code)."""
    found = []
    for block in SHELL_FENCE.findall(text):
        for line in block.splitlines():
            line = line.strip().removeprefix("$ ")
            for part in re.split(r"&&|\|\||;", line):
                part = part.split(" #", 1)[0].strip()
                if part.startswith("edcjax "):
                    found.append(part)
    found += INLINE.findall(ANY_FENCE.sub("", text))
    return [c for c in dict.fromkeys(found) if _runnable(c)]


def commands_in_toml_comments(text: str) -> list[str]:
    """The commands of a config's ``# Run:`` / ``# Resume:`` / ``#   edcjax ...`` comments."""
    found = []
    for line in text.splitlines():
        m = re.match(r"#\s*(?:[A-Za-z]+:)?\s*(edcjax .+)$", line.strip())
        if m:
            found.append(m.group(1).strip())
    return [c for c in found if _runnable(c)]


def _documented() -> dict[str, list[str]]:
    docs = {"README.md": commands_in_markdown((ROOT / "README.md").read_text())}
    for page in sorted((ROOT / "docs").glob("**/*.md")):
        docs[str(page.relative_to(ROOT))] = commands_in_markdown(page.read_text())
    for cfg in sorted((ROOT / "experiments").glob("*.toml")):
        docs[str(cfg.relative_to(ROOT))] = commands_in_toml_comments(cfg.read_text())
    return docs


DOCUMENTED = _documented()
ALL = sorted({c for cmds in DOCUMENTED.values() for c in cmds})
PRINTED = sorted({c for src, cmds in DOCUMENTED.items() if src.endswith(".md") for c in cmds})


def as_argv(command: str) -> list[str]:
    """The command's arguments, in --fast form, with a relative config anchored at the repository."""
    words = shlex.split(command)
    assert words[0] == "edcjax", command
    argv = words[1:]
    if argv[0].startswith("--"):  # edcjax --version
        return argv
    if not Path(argv[1]).is_absolute():
        argv[1] = str(ROOT / argv[1])
    if "--fast" not in argv:
        argv.append("--fast")
    return argv


def _out_dir(argv: list[str]) -> str:
    return argv[argv.index("--out") + 1] if "--out" in argv else default_out(argv[1])


def _kind(argv: list[str]) -> str:
    return tomllib.loads(Path(argv[1]).read_text())["kind"]


def _run(command: str, cwd: Path, monkeypatch, capsys) -> Path | None:
    """Run a command as written (module docstring); return its output directory."""
    monkeypatch.chdir(cwd)
    argv = as_argv(command)
    if argv[0].startswith("--"):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0, command
        assert capsys.readouterr().out.startswith("edcjax "), command
        return None
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, f"{command}: exit {code}: {captured.err.strip()[-500:]}"
    out = (cwd / _out_dir(argv)).resolve()
    assert (out / "report.md").is_file(), command
    assert f"written to {out}" in captured.out, captured.out  # it says where
    return out


def test_the_sources_hold_the_commands_we_know_of():
    """The extraction finds the commands (so the tests below are not vacuous)."""
    readme = DOCUMENTED["README.md"]
    assert "edcjax run experiments/paper.toml --out results/paper" in readme
    assert "edcjax simulate experiments/edc_388.toml" in readme  # the gallery caption, no --out
    assert "edcjax --version" in readme
    assert not any("CONFIG" in c or "DIR" in c for c in ALL)
    assert "edcjax run experiments/worstcase.toml --out results/worstcase" in DOCUMENTED["experiments/worstcase.toml"]
    assert all(DOCUMENTED[f"experiments/{p.name}"] for p in (ROOT / "experiments").glob("*.toml")), (
        "a config without a `# Run:` command")


@pytest.mark.parametrize("command", ALL)
def test_documented_command_is_valid_as_written(command, tmp_path, monkeypatch, capsys):
    """Parsed, validated and its output directory made, with the job's run stubbed (cheap)."""
    from edcjax.jobs import job_module

    argv = as_argv(command)
    if argv[0].startswith("--"):
        _run(command, tmp_path, monkeypatch, capsys)
        return
    calls = []
    monkeypatch.setattr(job_module(_kind(argv)), "run", lambda cfg, out, *, fast=False: calls.append(fast))
    _run(command, tmp_path, monkeypatch, capsys)
    assert calls == [True]


def _printed_params():
    """PRINTED, the main job's command marked slow (tests/test_paper.py runs it by default)."""
    params = []
    for c in PRINTED:
        argv = as_argv(c)
        heavy = not argv[0].startswith("--") and _kind(argv) == "paper"
        params.append(pytest.param(c, marks=pytest.mark.slow) if heavy else c)
    return params


@pytest.mark.parametrize("command", _printed_params())
def test_printed_command_runs(command, tmp_path, monkeypatch, capsys):
    """The README's (and docs') commands run in --fast form and exit 0."""
    _run(command, tmp_path, monkeypatch, capsys)


@pytest.fixture(scope="module")
def worstcase_report(tmp_path_factory):
    """A worstcase report at a tiny size: 8 Monte Carlo scenarios, one start, no ascent step
    (the report prints the same command at any size)."""
    out = tmp_path_factory.mktemp("worstcase") / "out"
    assert main(["run", str(ROOT / "experiments" / "worstcase.toml"), "--out", str(out), "--fast", "--quiet",
                 "--set", "montecarlo.n_scenarios=8", "--set", 'montecarlo.controllers=["Hc2"]',
                 "--set", "worstcase.n_mc=8", "--set", "worstcase.k=1", "--set", "worstcase.steps=0"]) == 0
    return out


def test_worstcase_report_command_runs(worstcase_report, tmp_path, monkeypatch, capsys):
    """The report's re-run command works from the directory the job ran in and reproduces
    the deviation the job computed from the same file: same window (checked below), same
    number to the float64 noise of two compilations (with and without a trace) of one
    simulation; 1e-9 rad is far below the 4 digits the report prints."""
    import json

    commands = commands_in_markdown((worstcase_report / "report.md").read_text())
    assert len(commands) == 1, commands
    (command,) = commands
    assert "worst_scenario.toml" in command and command.startswith("edcjax simulate ")
    # --fast caps a simulate window at 50 settling + 100 counted pulses; this one is inside
    # the cap (speeds ≤ 500 rad/s: ≤ 24 + 80 pulses), so the re-run is the job's own window.
    sim = tomllib.loads((worstcase_report / "worst_scenario.toml").read_text())["simulation"]
    assert sim["settle_pulses"] <= 50 and sim["n_pulses"] - sim["settle_pulses"] <= 100, sim
    out = _run(command, tmp_path, monkeypatch, capsys)
    rerun = json.loads((out / "summary.json").read_text())["deviation_rad"]
    expected = json.loads((worstcase_report / "summary.json").read_text())["rerun_deviation_rad"]
    assert rerun == pytest.approx(expected, abs=1e-9)
