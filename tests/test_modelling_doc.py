"""docs/modelling.md §3 states what edcjax computes: the candidate unit conventions, the
stability boundary of H_c1, the loop-gain factor that would reconcile the paper and the
bandwidth numbers.

The numbers are read from the page itself (its §3.2 table and the sentences of §3.3 and
§3.5), so a change of either the code or the page without the other fails here. Each is
compared to the digits the page prints: half a unit of the last printed digit. The
linear analysis (edcjax.linear) is exact up to eigenvalue round-off, far below that.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import scipy.optimize

from edcjax import MotorParams, hc1, hc2
from edcjax import linear as lin

DOC = (Path(__file__).resolve().parent.parent / "docs" / "modelling.md").read_text(encoding="utf-8")
MOTOR = MotorParams()
TIME_UNIT_S = {"s": 1.0, "ms": 1e-3, "µs": 1e-6}
SPEED_UNIT_RAD_S = {"rad/s": 1.0, "rad/ms": 1e3, "rad/µs": 1e6}


def _section(start: str, end: str) -> str:
    i = DOC.index(start)
    return DOC[i:DOC.index(end, i)]


def _close_to_printed(value: float, printed: str) -> bool:
    """``value`` rounds to ``printed`` (plain decimals or mantissa-e-exponent)."""
    mantissa, _, exponent = printed.partition("e")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    unit = 10.0 ** (-decimals + (int(exponent) if exponent else 0))
    return abs(value - float(printed)) <= 0.5 * unit * (1 + 1e-9)


def _candidate_rows():
    rows = []
    for line in _section("### 3.2", "### 3.3").splitlines():
        cells = [c.strip().strip("*").strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 7 or cells[0] not in TIME_UNIT_S:
            continue
        sign = 1.0 if cells[2].startswith("+") else -1.0
        values = [tuple(x.strip() for x in cell.split("/")) for cell in cells[3:6]]
        rows.append((cells[0], cells[1], sign, values))
    return rows


ROWS = _candidate_rows()


def test_the_candidates_table_is_there():
    assert len(ROWS) == 6
    assert ("ms", "rad/ms", -1.0) in [r[:3] for r in ROWS]  # the chosen convention


@pytest.mark.parametrize("time_unit,speed_unit,sign,values", ROWS,
                         ids=[f"{r[0]}-{r[1]}-{'+' if r[2] > 0 else '-'}" for r in ROWS])
def test_candidate_spectral_radii(time_unit, speed_unit, sign, values):
    conv = dict(error_time_unit_s=TIME_UNIT_S[time_unit],
                schedule_speed_unit_rad_s=SPEED_UNIT_RAD_S[speed_unit], sign=sign)
    for speed, (rho1, rho2) in zip((200.0, 300.0, 500.0), values):
        got1 = lin.spectral_radius(MOTOR, hc1(**conv), speed)
        got2 = lin.spectral_radius(MOTOR, hc2(**conv), speed)
        assert _close_to_printed(got1, rho1), (speed, "Hc1", got1, rho1)
        assert _close_to_printed(got2, rho2), (speed, "Hc2", got2, rho2)


def _number_after(text: str, phrase: str) -> str:
    m = re.search(re.escape(phrase) + r"\s*\**(-?\d+\.\d+)", text)
    assert m, f"docs/modelling.md no longer says {phrase!r} followed by a number"
    return m.group(1)


def test_hc1_boundary_and_the_reconciling_gain():
    s35 = _section("### 3.5", "## 4.")
    boundary = scipy.optimize.brentq(lambda w: lin.spectral_radius(MOTOR, hc1(), w) - 1.0, 300.0, 350.0)
    assert _close_to_printed(boundary, _number_after(s35, "its ρ crosses 1 at"))
    # c between the largest stable gains of H_c1 at 200 and 300 rad/s
    lo, hi = re.search(r"any c between (\d\.\d+) and (\d\.\d+)", s35).groups()
    assert _close_to_printed(lin.max_stable_gain(MOTOR, hc1(), 200.0), lo)
    assert _close_to_printed(lin.max_stable_gain(MOTOR, hc1(), 300.0), hi)
    for c in (float(lo) * 1.01, float(hi) * 0.99):  # H_c2 stays stable over that interval
        assert all(lin.spectral_radius(MOTOR, hc2(), w, gain=c) < 1 for w in (200.0, 300.0, 400.0, 500.0))
    # c = 0.33 puts |S| = 1 at 0.0100 rad/rad and fixes both H_c1 claims
    c = float(_number_after(s35, "would reconcile it: c ="))
    assert float(lo) < c < float(hi)
    m = lin.sensitivity_metrics(MOTOR, hc2(), 388.0, gain=c)
    assert _close_to_printed(m["crossover_unity"], _number_after(s35, "puts |S| = 1 at"))
    assert lin.spectral_radius(MOTOR, hc1(), 200.0, gain=c) > 1 > lin.spectral_radius(MOTOR, hc1(), 300.0, gain=c)


def test_bandwidth_numbers_and_the_frequency_axis():
    s35 = _section("### 3.5", "## 4.")
    m = lin.sensitivity_metrics(MOTOR, hc2(), 388.0)
    assert _close_to_printed(m["crossover_unity"], _number_after(s35, "|S| < 1 up to"))
    assert _close_to_printed(m["crossover_minus3dB"], _number_after(s35, "|S| = 1/√2 at"))
    assert _close_to_printed(m["peak_magnitude"], _number_after(s35, "peak |S| ="))
    assert _close_to_printed(m["peak_freq"], _number_after(s35, "peak |S| = 1.23 at"))
    assert _close_to_printed(m["magnitude_at_probe"], _number_after(s35, "|S| ="))
    # Read as cycles per rad, the main component at 8.0e-3 would be amplified (§3.3).
    cyc = lin.sensitivity_metrics(MOTOR, hc2(), 388.0, freq_unit="cycles_per_rad", probe_freq=8.0e-3)
    s33 = _section("### 3.3", "### 3.4")
    assert _close_to_printed(cyc["magnitude_at_probe"], _number_after(s33, "*amplified* (|S| ="))
