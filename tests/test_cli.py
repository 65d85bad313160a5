"""The CLI: the main job runs, and malformed configs exit 2 with one line naming the key."""

import io
import json
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from edcjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
GOOD = (ROOT / "experiments" / "edc_388.toml").read_text()


def _write(tmp_path, text, name="cfg.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD = {
    "unknown top-level key": (GOOD + "\nbogus = 1\n", "bogus: unknown key"),
    "unknown motor key": (GOOD.replace("resistance_ohm = 1.0", "resistance_ohm = 1.0\nresistanse = 2"),
                          "motor.resistanse: unknown key"),
    "negative inertia": (GOOD.replace("inertia_kgm2 = 1.83e-4", "inertia_kgm2 = -1.0"),
                         "motor.inertia_kgm2: must be > 0"),
    "zero inertia": (GOOD.replace("inertia_kgm2 = 1.83e-4", "inertia_kgm2 = 0.0"),
                     "motor.inertia_kgm2: must be > 0"),
    "ppr zero": (GOOD.replace("ppr = 1", "ppr = 0"), "encoder.ppr: must be >= 1"),
    "ppr float": (GOOD.replace("ppr = 1", "ppr = 1.5"), "encoder.ppr: must be an integer"),
    "negative speed": (GOOD.replace("speed_rad_s = 388.0", "speed_rad_s = -388.0"),
                       "reference.speed_rad_s: must be > 0"),
    "speed as string": (GOOD.replace("speed_rad_s = 388.0", 'speed_rad_s = "fast"'),
                        "reference.speed_rad_s: must be a number"),
    "missing speed": (GOOD.replace("speed_rad_s = 388.0", ""), "reference.speed_rad_s: is required"),
    "bad controller type": (GOOD.replace('type = "Hc2"', 'type = "PID"'), "controller.type: must be one of"),
    "improper tf": (GOOD.replace('type = "Hc2"', 'type = "tf"\nnum = [1.0, 2.0, 3.0]\nden = [1.0, 0.5]')
                    .replace("kp = 1.0\n", "").replace("kd = 12.0\n", ""), "controller.num: improper"),
    "negative pulses": (GOOD.replace("settle_s = 2.0", "").replace("print_s = 5.0", "n_pulses = -5"),
                        "simulation.n_pulses: must be >= 1"),
    "settle >= n": (GOOD.replace("settle_s = 2.0", "settle_pulses = 50").replace("print_s = 5.0", "n_pulses = 50"),
                    "simulation.settle_pulses: must be < n_pulses"),
    "sine with both units": (GOOD.replace("freq_rad_per_rad = 8.0e-3",
                                          "freq_rad_per_rad = 8.0e-3\nfreq_cycles_per_rad = 1e-3"),
                             "disturbance.sine[0].freq_rad_per_rad: give exactly one"),
    "nip longer than pitch": (GOOD.replace("nip_length_rad = 150.0", "nip_length_rad = 400.0"),
                              "disturbance.sheets[0].nip_length_rad"),
    "bad edge shape": (GOOD.replace('edge_shape = "quintic"', 'edge_shape = "square"'),
                       "disturbance.sheets[0].edge_shape: must be one of"),
    "bad dtype": (GOOD.replace("substeps = 16", 'substeps = 16\ndtype = "float16"'), "simulation.dtype"),
    "zero substeps": (GOOD.replace("substeps = 16", "substeps = 0"), "simulation.substeps: must be >= 1"),
    "wrong kind": (GOOD.replace('kind = "simulate"', 'kind = "linearr"'), "kind: must be one of"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_config_exits_2_with_one_line(case, tmp_path, capsys):
    text, expected = BAD[case]
    cfg = _write(tmp_path, text)
    code = main(["simulate" if "kind" not in case else "run", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert expected in err, err
    assert not (tmp_path / "o").exists()  # rejected before anything ran


def test_toml_syntax_error_reports_line_and_column(tmp_path):
    cfg = _write(tmp_path, GOOD.replace("ppr = 1", "ppr = = 1"))
    proc = subprocess.run([sys.executable, "-m", "edcjax.cli", "simulate", str(cfg), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "line" in lines[0] and "column" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_override_exits_2_in_subprocess(tmp_path):
    cfg = _write(tmp_path, GOOD)
    proc = subprocess.run([sys.executable, "-m", "edcjax.cli", "simulate", str(cfg), "--out", str(tmp_path / "o"),
                           "--set", "encoder.ppr=-3"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "edcjax: error: encoder.ppr: must be >= 1, got -3"


def test_simulate_writes_trace_summary_and_figure(tmp_path):
    cfg = _write(tmp_path, GOOD)
    out = tmp_path / "out"
    assert main(["simulate", str(cfg), "--out", str(out), "--set", "simulation.substeps=4"]) == 0
    trace = pd.read_csv(out / "trace.csv")
    assert list(trace.columns) == ["pulse", "theta_rad", "t_s", "omega_rad_s", "u_V", "time_error_s",
                                   "position_error_rad"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == 0
    # The summary is the trace's own statistic (deviation over pulses after settling).
    e = trace["position_error_rad"].to_numpy()[summary["settle_pulses"]:]
    assert abs(summary["deviation_rad"] - abs(e - e.mean()).max()) < 1e-12
    assert 0.10 < summary["deviation_rad"] < 0.20  # the documented ≈0.15 rad scenario
    assert abs(summary["update_rate_Hz"] - 388 / (2 * 3.141592653589793)) < 0.05
    png = (out / "figures" / "position_error.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == "simulate" and len(manifest["config_hash"]) == 64
    assert "position_error.png" in (out / "report.md").read_text()
    assert "overruns" not in summary and "mean_delay_s" not in summary  # no timing model: no timing numbers
    assert "Real-time effects" not in (out / "report.md").read_text()


def test_simulate_reports_the_timing_results(tmp_path):
    """summary.json and the report carry Result.summary's timing fields (docs/timing.md §4, §6)
    and say which real-time effects were active."""
    assert GOOD.count("ppr = 1\n") == 1
    text = (GOOD.replace("ppr = 1\n", "ppr = 1\nmissed_pulses = [40]\nclock_drift_ppm = 50.0\n")
            + "\n[controller.timing]\nexecution_time_s = 1.0e-3\nexecution_spread_s = 2.0e-3\n")
    cfg = _write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["simulate", str(cfg), "--out", str(out), "--set", "simulation.substeps=4",
                 "--set", "simulation.settle_s=0.5", "--set", "simulation.print_s=1.0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for k in ("overruns", "skipped_updates", "late_outputs", "mean_delay_s", "max_delay_s", "missed_pulses",
              "spurious_pulses", "rejected_pulses", "corrected_pulses"):
        assert k in summary, k
    # C ~ U[1, 3) ms, far below the 16.2 ms pulse period: no overrun, nothing skipped or late.
    assert summary["overruns"] == summary["skipped_updates"] == summary["late_outputs"] == 0
    n = summary["n_pulses"] - summary["settle_pulses"]
    # The mean of n ≈ 60 uniform draws: 2 ms ± 0.58 ms/√n ≈ ±0.075 ms; 0.4 ms is > 5 σ.
    assert abs(summary["mean_delay_s"] - 2.0e-3) < 4e-4, (summary["mean_delay_s"], n)
    # The largest of them within the support and (0.75^60 ≈ 3e-8 otherwise) above 2.5 ms.
    assert 2.5e-3 < summary["max_delay_s"] <= 3.0e-3
    assert summary["missed_pulses"] == 1 and summary["spurious_pulses"] == 0
    # No plausibility window: nothing rejected or corrected, the missed pulse is a slip of one
    # revolution at 1 PPR (docs/timing.md §6), far outside the 0.25 rad spec.
    assert summary["rejected_pulses"] == summary["corrected_pulses"] == 0
    assert summary["deviation_rad"] > 2.0 and not summary["spec_met"]
    report = (out / "report.md").read_text()
    assert "Real-time effects active" in report
    for words in ("update timing ([controller.timing]: uniform execution time", "pulse faults (encoder.missed_pulses",
                  "clock effects (encoder.clock_drift_ppm = 50.0)", "Table `timing`", "| mean_delay_s |"):
        assert words in report, words
    table = pd.read_csv(out / "tables" / "timing.csv")
    assert dict(zip(table["quantity"], table["value"], strict=True))["missed_pulses"] == 1


def test_readme_documents_every_kind():
    from edcjax.jobs import KINDS

    readme = (ROOT / "README.md").read_text()
    for kind in KINDS:
        assert f"`{kind}`" in readme, kind
    # the two quick-start commands, and .ci/run runs the README's test command
    assert "pip install -e . && edcjax run experiments/paper.toml --out results/paper" in readme
    assert 'pip install -e ".[test]" && python -m pytest -q' in readme
    assert "python -m pytest -q" in (ROOT / ".ci" / "run").read_text()


def test_quick_start_states_python_and_venv_above_exactly_two_commands():
    import tomllib

    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start\n", 1)[1].split("\n## ", 1)[0]
    intro, block = quick.split("```bash\n", 1)
    commands = [x for x in block.split("```", 1)[0].splitlines() if x.strip()]
    assert len(commands) == 2, commands
    line = intro.strip()
    assert len(line.splitlines()) == 1 and "Python ≥ 3.11" in line and "venv" in line, line
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"] == ">=3.11"
    assert ".venv" in (ROOT / ".gitignore").read_text().split()


# --- --version, the default --out ----------------------------------------------------------

def test_version_prints_the_package_version(capsys):
    import tomllib

    import edcjax

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out.strip() == f"edcjax {version}" == f"edcjax {edcjax.__version__}"


def test_out_defaults_to_results_config_stem(tmp_path, monkeypatch, capsys):
    from edcjax.cli import default_out

    assert Path(default_out("experiments/edc_388.toml")) == Path("results/edc_388")
    # The default is used (and probed) before anything runs: a file named results/ in the
    # working directory makes it unwritable, and the error names it.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").write_text("not a folder")
    assert main(["simulate", str(ROOT / "experiments" / "edc_388.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("edcjax: error: --out: ") and "edc_388" in err, err


# --- --set: indices into arrays, suggestions for unknown keys ------------------------------

def test_set_index_reaches_entries_of_arrays_of_tables():
    from edcjax.config import apply_overrides, load_toml, parse_key_path

    assert parse_key_path("disturbance.sheets[0].pages_per_min") == ["disturbance", "sheets", 0, "pages_per_min"]
    assert parse_key_path("a.b[2][1]") == ["a", "b", 2, 1]
    cfg = load_toml(ROOT / "experiments" / "edc_388.toml")
    before = dict(cfg["disturbance"]["sheets"][0])
    apply_overrides(cfg, ["disturbance.sheets[0].pages_per_min=60", "disturbance.sine[0].phase_rad=0.5"])
    assert cfg["disturbance"]["sheets"][0] == {**before, "pages_per_min": 60}
    assert cfg["disturbance"]["sine"][0]["phase_rad"] == 0.5
    # nested: an array of tables inside an entry, and an entry of an array of numbers
    nested = {"a": [{"b": [{"c": 1}, {"c": 2}]}], "v": {"xs": [1.0, 2.0, 3.0]}}
    apply_overrides(nested, ["a[0].b[1].c=5", "v.xs[2]=7.5"])
    assert nested == {"a": [{"b": [{"c": 1}, {"c": 5}]}], "v": {"xs": [1.0, 2.0, 7.5]}}
    # a whole entry, as a TOML inline table
    apply_overrides(nested, ["a[0].b[0]={c = 9}"])
    assert nested["a"][0]["b"][0] == {"c": 9}


def test_set_index_changes_the_run(tmp_path):
    """The overridden entry is what the job validates (the sheet pitch follows pages_per_min)."""
    from edcjax.config import ConfigError, apply_overrides, load_toml
    from edcjax.jobs import simulate

    cfg = apply_overrides(load_toml(ROOT / "experiments" / "edc_388.toml"), ["disturbance.sheets[0].pages_per_min=60"])
    assert simulate.validate(cfg)["disturbance"]["sheets"][0]["pages_per_min"] == 60.0
    # at 2000 pages/min the pitch (11.6 rad) is shorter than the nip: the error names the entry
    cfg = apply_overrides(load_toml(ROOT / "experiments" / "edc_388.toml"),
                          ["disturbance.sheets[0].pages_per_min=2000"])
    with pytest.raises(ConfigError, match=r"^disturbance\.sheets\[0\]\.nip_length_rad: "):
        simulate.validate(cfg)


SET_ERRORS = {
    "index out of range": ("disturbance.sheets[3].pages_per_min=60",
                           "disturbance.sheets[3]: index out of range (disturbance.sheets is an array and it has "
                           "1 entry, [0])"),
    "index into a number": ("encoder.ppr[0]=1", "encoder.ppr: is not an array (an integer); cannot index [0]"),
    "index into a table": ("motor[0].x=1", "motor: is not an array (a table); cannot index [0]"),
    "no index into an array": ("disturbance.sheets.pages_per_min=60",
                               "disturbance.sheets: is an array; pick an entry by index, e.g. "
                               "disturbance.sheets[0].pages_per_min"),
    "negative index": ("disturbance.sheets[-1].torque_Nm=1", "the index [-1] must be a non-negative integer"),
    "missing array": ("disturbance.sheet[0].torque_Nm=1",
                      "disturbance.sheet: is not in the config, so it has no entry [0] (did you mean "
                      "disturbance.sheets?)"),
    "unknown key, suggestion": ("disturbance.sheet=1",
                                "disturbance.sheet: unknown key (did you mean disturbance.sheets?)"),
    "unknown key in an entry": ("disturbance.sheets[0].pages_per_minute=60",
                                "disturbance.sheets[0].pages_per_minute: unknown key (did you mean "
                                "disturbance.sheets[0].pages_per_min?)"),
    "unknown motor key": ("motor.inertia=1", "motor.inertia: unknown key (did you mean motor.inertia_kgm2?)"),
}


@pytest.mark.parametrize("case", sorted(SET_ERRORS))
def test_set_errors_are_one_line_exit_2(case, tmp_path, capsys):
    override, expected = SET_ERRORS[case]
    code = main(["simulate", str(ROOT / "experiments" / "edc_388.toml"), "--out", str(tmp_path / "o"),
                 "--set", override])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert expected in err, err
    assert not (tmp_path / "o").exists()


def test_unknown_key_far_from_any_has_no_suggestion(tmp_path, capsys):
    code = main(["simulate", str(ROOT / "experiments" / "edc_388.toml"), "--out", str(tmp_path / "o"),
                 "--set", "motor.zzzz=1"])
    assert code == 2
    assert capsys.readouterr().err.strip() == "edcjax: error: motor.zzzz: unknown key"


def test_set_index_error_in_subprocess_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "edcjax", "simulate", str(ROOT / "experiments" / "edc_388.toml"),
                           "--out", str(tmp_path / "o"), "--set", "disturbance.sheets[1].torque_Nm=1"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("edcjax: error: disturbance.sheets[1]: index out of range (disturbance.sheets "
                                   "is an array and it has 1 entry, [0])")


# --- progress: a bar on a terminal, timestamped lines otherwise, nothing with --quiet ----------

class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self._tty = tty

    def isatty(self):
        return self._tty


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture
def progress_to():
    """Point edcjax.progress at a fake stream and clock; restore the settings afterwards."""
    from edcjax import progress

    saved = []

    def setup(tty, **kw):
        stream, clock = _Stream(tty), _Clock()
        saved.append(progress.configure(stream=stream, clock=clock, **kw))
        return stream, clock

    yield setup
    for old in reversed(saved):
        progress.configure(**old)


LINE = re.compile(r"^\[ *\d+\.\d s\] ")


def test_progress_log_lines_when_not_a_terminal(progress_to):
    from edcjax.progress import track

    stream, clock = progress_to(False, min_interval_s=10.0)
    for name in track(["linear", "compare"], "paper", unit="section", label=str, log_each=True):
        clock.t += 2.0
        for _ in track(range(30), "delay sweep", unit="delay"):
            clock.t += 1.0  # 30 s of inner work: lines at most every 10 s
        clock.t += 0.5
        assert name
    lines = stream.getvalue().splitlines()
    assert all(LINE.match(x) for x in lines), lines
    assert lines[0] == "[    0.0 s] paper: section 1/2 linear ..."
    assert lines[-1] == "[   65.0 s] paper: section 2/2 compare done in 32.5 s"
    inner = [x for x in lines if "delay sweep" in x]
    assert all(x.split("] ", 1)[1].startswith("  delay sweep: ") for x in inner)  # indented below its parent
    # per inner loop: the start line, throttled lines (10 s apart) and the last one
    first = inner[:inner.index(next(x for x in inner if "30/30" in x)) + 1]
    assert first[0].endswith("delay sweep: 0/30 delays")
    assert [x.split("delay sweep: ")[1].split(" ")[0] for x in first[1:]] == ["10/30", "20/30", "30/30"]
    assert first[1].endswith("10/30 delays (33 %), 1 s/delay, ~20.0 s left")
    assert first[-1].endswith("30/30 delays (100 %), 1 s/delay in 30.0 s")
    assert "\r" not in stream.getvalue()  # no carriage returns in a log


def test_progress_bar_on_a_terminal(progress_to):
    from edcjax.progress import Progress, track

    stream, clock = progress_to(True)
    for _ in track(["a", "b", "c"], "paper", unit="section", label=str, log_each=True):
        clock.t += 1.0
    with Progress("montecarlo", 1000, unit="scenario", unit_scale=True) as bar:
        bar.update(400)
        bar.update(600)
    text = stream.getvalue()
    assert "\r" in text and "paper" in text and "3/3" in text and "c" in text  # tqdm's bar, redrawn in place
    assert "montecarlo" in text and "1.00k/1.00k" in text
    assert not any(LINE.match(x) for x in text.replace("\r", "\n").splitlines())  # no log lines


def test_progress_quiet_and_disabled_show_nothing(progress_to):
    from edcjax.progress import Progress, track

    for tty in (True, False):
        stream, _ = progress_to(tty, quiet=True)
        assert list(track(range(5), "x", unit="step", log_each=True)) == list(range(5))
        assert stream.getvalue() == ""
    stream, _ = progress_to(False, quiet=False)
    with Progress("montecarlo", 10, disable=True) as bar:
        bar.update(10)
    assert stream.getvalue() == ""


def test_cli_quiet_flag_silences_the_paper_job(tmp_path, monkeypatch, capsys):
    """The wiring: --quiet reaches the paper's section loop and a loop inside a section.

    The section's job is replaced by a stand-in that only runs a tracked loop, so that the
    test checks the command line and the log format, not a simulation (the jobs' own tests
    run them)."""
    from edcjax.jobs import simulate
    from edcjax.progress import track

    def fake_run(cfg, out, *, fast=False):
        for _ in track(range(3), "stand-in", unit="step"):
            pass

    monkeypatch.setattr(simulate, "run", fake_run)
    paper = _write(tmp_path, f'kind = "paper"\n[[section]]\nname = "one"\nconfig = "{ROOT}/experiments/edc_388.toml"\n',
                   "paper.toml")
    from edcjax import progress

    saved = progress.configure()
    try:
        assert main(["run", str(paper), "--out", str(tmp_path / "loud")]) == 0
        err = capsys.readouterr().err.splitlines()  # capsys: stderr is not a terminal
        assert len(err) == 4 and all(LINE.match(x) for x in err), err
        msgs = [LINE.sub("", x) for x in err]
        assert msgs[0] == "paper: section 1/1 one ..."
        assert msgs[1] == "  stand-in: 0/3 steps"
        assert msgs[2].startswith("  stand-in: 3/3 steps (100 %)")
        assert msgs[3].startswith("paper: section 1/1 one done in ")
        assert main(["run", str(paper), "--out", str(tmp_path / "quiet"), "--quiet"]) == 0
        captured = capsys.readouterr()
        assert captured.err == ""
        assert "written to" in captured.out
    finally:
        progress.configure(**saved)


@pytest.mark.parametrize("unit, plural", [("batch", "batches"), ("chunk", "chunks"), ("delay", "delays"),
                                          ("scenario", "scenarios"), ("query", "queries")])
def test_progress_units_in_the_plural(unit, plural):
    from edcjax.progress import _plural

    assert _plural(unit) == plural
