"""The README's Python code blocks run as written and compute what their comments say.

Every ```python block of README.md is executed in a fresh namespace from the repository root
(one block reads ``experiments/edc_388.toml``), with its README line numbers kept, so a
traceback points at the README line. Then:

- the numbers the Python API example states in its comments are what it computed, to the
  digits it prints (both the comment and the code are read from the README, so a change of
  either without the other fails here);
- the example keeps the promise of its comments: every run uses one loop and one window, so
  the R = 1.0 Ω row of the motor batch and the no-delay row of the delay batch are the single
  run ``res``.

The blocks run at the README's own sizes (433 pulses, 16 sub-steps): about 20 s of CPU.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def _python_blocks() -> list[tuple[int, str]]:
    """(first line number, source) of every ```python block of the README."""
    text = README.read_text(encoding="utf-8")
    blocks = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M):
        blocks.append((text.count("\n", 0, m.start(1)) + 1, m.group(1)))
    return blocks


BLOCKS = _python_blocks()


def _run(line: int, source: str, monkeypatch) -> dict:
    monkeypatch.chdir(ROOT)
    namespace: dict = {"__name__": "__readme__"}
    # Pad with blank lines so that the code object's line numbers are the README's.
    exec(compile("\n" * (line - 1) + source, str(README), "exec"), namespace)
    return namespace


def _stated(source: str, after: str) -> list[str]:
    """The numbers (as written) in the comment of the line of ``source`` containing ``after``."""
    line = next(ln for ln in source.splitlines() if after in ln)
    comment = line.split("#", 1)[1]
    return re.findall(r"-?\d+\.\d+", comment)


def _api_block() -> tuple[int, str]:
    found = [b for b in BLOCKS if "by_motor" in b[1]]
    assert len(found) == 1, "the README's Python API example (the block with by_motor) is missing"
    return found[0]


def test_readme_has_the_python_examples():
    assert len(BLOCKS) >= 2, "README.md should have the architecture and the Python API examples"
    _api_block()


OTHER_BLOCKS = [b for b in BLOCKS if "by_motor" not in b[1]]


@pytest.mark.parametrize("line,source", OTHER_BLOCKS, ids=[f"README_line_{b[0]}" for b in OTHER_BLOCKS])
def test_other_blocks_run(line, source, monkeypatch):
    _run(line, source, monkeypatch)


def test_python_api_example_runs_and_says_what_it_computes(monkeypatch):
    line, source = _api_block()
    ns = _run(line, source, monkeypatch)
    dev = float(ns["res"].summary.deviation_rad)
    by_motor = np.asarray(ns["by_motor"].summary.deviation_rad)
    by_delay = np.asarray(ns["by_delay"].summary.deviation_rad)

    # One loop and one window for every run. The motor batch's R = 1.0 Ω row is the same
    # scenario through the same code, vmapped: 1e-12 relative (README "Tests": batch against
    # single scenarios agree to 1e-13). The zero-delay row runs the delayed split step with a
    # first part of zero length, the same RK4 in θ by another code path: 1e-9 relative, far
    # below the 1e-4 rad the README prints.
    np.testing.assert_allclose(by_motor[1], dev, rtol=1e-12)
    np.testing.assert_allclose(by_delay[0], dev, rtol=1e-9)

    # The numbers in the comments, to the digits printed there (half a unit of the last digit).
    def check(values, marker):
        stated = _stated(source, marker)
        assert len(stated) == len(values), (marker, stated, values)
        for s, v in zip(stated, values):
            decimals = len(s.split(".")[1])
            assert abs(v - float(s)) <= 0.5 * 10.0 ** -decimals + 1e-12, (marker, stated, values)

    check([dev, float(ns["res"].summary.mean_position_error_rad)], "print(res.to_pandas())")
    check([float(ns["warm"].summary.deviation_rad)], "print(warm.summary")
    check(list(by_motor), "print(by_motor")
    check(list(by_delay), "print(by_delay")
    check([float(ns["d_deviation_d_kd"])], "print(d_deviation_d_kd)")

    # The motor example: Scenario.build takes K_ff from the motor it is given; replacing the
    # plant keeps the controller's nominal K_ff (what a tolerance study needs).
    from edcjax import MotorParams

    kff_nominal = float(MotorParams().feedforward_gain_V_s_per_rad)
    kff_motor = float(ns["motor"].feedforward_gain_V_s_per_rad)
    assert kff_motor != pytest.approx(kff_nominal, rel=1e-6)
    assert float(ns["sc_designed"].controller.feedforward_gain_V_s_per_rad) == pytest.approx(kff_motor, rel=1e-15)
    assert float(ns["sc_warm"].controller.feedforward_gain_V_s_per_rad) == pytest.approx(kff_nominal, rel=1e-15)
    assert float(ns["sc_warm"].plant.motor.resistance_ohm) == 1.2


def test_readme_schema_blocks_are_the_job_docstrings():
    """Each "schema (from edcjax/jobs/X.py)" block of the README is that module's docstring,
    so the README's config reference cannot fall behind the code it copies."""
    import importlib

    text = README.read_text(encoding="utf-8")
    blocks = re.findall(r"<summary>schema \(from <code>edcjax/jobs/(\w+)\.py</code>\)</summary>\n\n"
                        r"```text\n(.*?)\n```\n", text, re.S)
    assert len(blocks) >= 9
    stale = [name for name, body in blocks
             if body.strip() != importlib.import_module(f"edcjax.jobs.{name}").__doc__.strip()]
    assert not stale, f"README schema blocks out of date: {stale} (copy the module docstrings)"


def test_timing_example_says_what_it_computes(monkeypatch):
    """The update-timing example's comments state its mean and largest delay (ms, to the
    digits written) and its counts."""
    found = [b for b in BLOCKS if "UpdateTiming" in b[1]]
    assert len(found) == 1, "the README's update-timing example is missing"
    line, source = found[0]
    rt = _run(line, source, monkeypatch)["rt"]
    mean_ms, max_ms = (float(x) for x in _stated(source, "1e3 * rt.mean_delay_s"))
    assert round(1e3 * float(rt.mean_delay_s), 3) == mean_ms
    assert round(1e3 * float(rt.max_delay_s), 3) == max_ms
    comment = next(ln for ln in source.splitlines() if "rt.overruns" in ln).split("#", 1)[1]
    overruns, corrected = (int(x) for x in re.findall(r"\d+", comment)[:2])
    assert (int(rt.overruns), int(rt.corrected_pulses)) == (overruns, corrected)
