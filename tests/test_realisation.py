"""Tests of edcjax.realisation: lecture 6.3 realisations, operation counts and C code."""

from __future__ import annotations

import math
import operator
import re
import shutil
import subprocess

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edcjax.realisation import (
    ControllerTF,
    DirectForm,
    OpCounts,
    StateSpaceForm,
    hc1_tf,
    hc2_schedule_op_counts,
    hc2_tf,
    lecture_pid_state_space,
    lecture_pid_tf,
    lincomb_op_counts,
)

# Whether the examples are derandomized is the profile's business (conftest.py): every
# example the strategies below can draw is a valid, well-conditioned case.
HYP = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- helpers


def assert_rel(a, b, rel=1e-9):
    """max |a − b| ≤ rel · max |b| (agreement relative to the signal's size)."""
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.max(np.abs(b))) if b.size else 0.0, 1e-300)
    err = float(np.max(np.abs(a - b))) if b.size else 0.0
    assert err <= rel * scale, f"max abs error {err:.3e} > {rel:g} x {scale:.3e}"


def all_realisations(tf):
    return {
        "direct": DirectForm(tf),
        "ss_observable_improved": StateSpaceForm.from_tf(tf),
        "ss_observable_basic": StateSpaceForm.from_tf(tf, improved=False),
        "ss_controllable": StateSpaceForm.from_tf(tf, form="controllable"),
    }


def loop(real, y, r):
    state = real.init()
    out = np.empty_like(y)
    for n in range(y.size):
        out[n], state = real.step(state, y[n], r[n])
    return out


def _log_uniform(lo, hi):
    """Magnitudes spread evenly over the decades lo … hi (0 < lo < hi)."""

    # A named function, not a lambda: old hypothesis versions read a lambda's source to
    # describe it, which fails when the file changed since import.
    def power_of_ten(e):
        return min(hi, max(lo, 10.0**e))

    return st.floats(math.log10(lo), math.log10(hi)).map(power_of_ten)


# A controller coefficient. Exact 0 and ±1 matter: a zero term is dropped and a unit one
# costs no multiplication (op counts, emitted C); a leading zero of S or T lowers its
# degree below deg R, a trailing one is a factor z. Other magnitudes are log-uniform over 1e-3 … 10, the span
# of real controller coefficients (lecture PID 0.024 … 20, H_c2 0.7 … 0.85), with either
# sign: never 1e-198 (its products with a state underflow, and the relative tolerance of
# assert_rel is then measured against rounding noise) nor near the overflow threshold.
_special = st.sampled_from([0.0, 1.0, -1.0])
_coef = st.one_of(
    _special, st.builds(operator.mul, st.sampled_from([1.0, -1.0]), _log_uniform(1e-3, 10.0))
)
# A pole's modulus: exactly 0 (a pole at z = 0, a pure delay: R has exact zero
# coefficients) or log-uniform over 0.01 … 0.95. The bound 0.95 keeps every realisation
# stable and well conditioned: over the 60 samples of test_realisations_agree the
# output stays within ~1/(1 − 0.95)^4 = 1.6e5 of the input, so rounding (~1e-16 each
# step) stays far below the relative tolerance 1e-9.
_pole_radius = st.one_of(st.just(0.0), _log_uniform(0.01, 0.95))


@st.composite
def stable_tfs(draw, two_input=None, max_order=4):
    """Random TF with poles of modulus ≤ 0.95 (real poles and conjugate pairs)."""
    l = draw(st.integers(0, max_order))
    roots = []
    while len(roots) < l:
        rad = draw(_pole_radius)
        if l - len(roots) >= 2 and draw(st.booleans()):
            # angles kept 0.05 rad from the real axis, so a pair is two distinct poles
            ang = draw(st.floats(0.05, np.pi - 0.05))
            roots += [rad * np.exp(1j * ang), rad * np.exp(-1j * ang)]
        else:
            roots.append(rad * draw(st.sampled_from([1.0, -1.0])))
    R = np.real(np.poly(roots)) if roots else np.array([1.0])
    # not monic on input; the leading coefficient stays ≥ 0.5 in modulus, so normalising
    # by it (ControllerTF) scales everything by at most 2
    R = R * draw(st.sampled_from([1.0, 2.0, -0.5]))
    degS = draw(st.integers(0, l))
    S = [draw(_coef) for _ in range(degS + 1)]
    if two_input is None:
        two_input = draw(st.booleans())
    T = [draw(_coef) for _ in range(draw(st.integers(0, l)) + 1)] if two_input else None
    return ControllerTF(R, S, T)


# --------------------------------------------------------------------------- the lecture's example


def test_lincomb_rule():
    assert lincomb_op_counts([1.0, 10.9, 0.65]) == (2, 2)  # u = z + 10.9*y + 0.65*r
    assert lincomb_op_counts([-0.7, 2.6, 0.024]) == (3, 2)  # xc1_next (x1 coefficient 0 dropped)
    assert lincomb_op_counts([0.0, -0.7, 2.6, 0.024]) == (3, 2)
    assert lincomb_op_counts([0.5, 1.34, -1.28, 0.013]) == (4, 3)  # xc2_next
    assert lincomb_op_counts([0.0, 4.0]) == (1, 0)  # z = 4*xc2_next
    assert lincomb_op_counts([1.0, -1.0, 1.0]) == (0, 2)
    assert lincomb_op_counts([0.0, 0.0]) == (0, 0)
    assert lincomb_op_counts([]) == (0, 0)


def test_lecture_pid_direct_form_counts():
    # 6.3.9: u = 1.35*u1 - 0.35*u2 + 0.65*r - 0.82*r1 + 0.27*r2 - 10.9*y + 20*y1 - 9*y2
    ops = DirectForm(lecture_pid_tf()).op_counts()
    assert (ops.mul_before, ops.add_before) == (8, 7)
    assert (ops.mul_after, ops.add_after) == (0, 0)
    assert ops.moves_after == 6  # u2=u1; u1=u; r2=r1; r1=r; y2=y1; y1=y
    assert (ops.mul_total, ops.add_total) == (8, 7)


def test_lecture_pid_direct_form_code_is_the_lecture_line():
    code = DirectForm(lecture_pid_tf()).to_c(name="c")
    line = next(l for l in code.splitlines() if l.strip().startswith("u = "))
    expected = "u = 1.35*c_u1 - 0.35*c_u2 + 0.65*r - 0.82*c_r1 + 0.27*c_r2 - 10.9*y + 20.0*c_y1 - 9.0*c_y2;"
    assert line.strip() == expected


def test_lecture_pid_state_space_counts_and_code():
    ss = lecture_pid_state_space()
    ops = ss.op_counts()
    # before: u = z + 10.9*y + 0.65*r → 2 mult, 2 add
    assert (ops.mul_before, ops.add_before) == (2, 2)
    # after: xc1_next = -0.7*xc2 + 2.6*y + 0.024*r          3 mult 2 add
    #        xc2_next = 0.5*xc1 + 1.34*xc2 - 1.28*y + 0.013*r 4 mult 3 add
    #        z = 4*xc2_next                                   1 mult 0 add  → 8 and 5
    assert (ops.mul_after, ops.add_after) == (8, 5)
    assert ops.moves_after == 2
    code = ss.to_c(name="c")
    body = [l.strip() for l in code.splitlines()]
    assert "u = c_z + 10.9*y + 0.65*r;" in body
    assert "x1_next = -0.7*c_x2 + 2.6*y + 0.024*r;" in body
    assert "x2_next = 0.5*c_x1 + 1.34*c_x2 - 1.28*y + 0.013*r;" in body
    assert "c_z = 4.0*x2_next;" in body


def test_lecture_state_space_is_a_rounded_sign_flipped_realisation():
    """6.3.10's matrices realise ≈ T/R r + S/R y (D = +10.9) with den z² − 1.34z + 0.35."""
    got = lecture_pid_state_space().to_tf()
    ref = lecture_pid_tf()
    np.testing.assert_allclose(got.R, [1.0, -1.34, 0.35], atol=1e-12)
    np.testing.assert_allclose(got.R, ref.R, atol=0.011)
    np.testing.assert_allclose(got.T, ref.T, atol=0.006)
    np.testing.assert_allclose(-got.S, ref.S, atol=0.3)  # y enters with the opposite sign


def test_state_space_from_lecture_tf_counts():
    ops = StateSpaceForm.from_tf(lecture_pid_tf()).op_counts()
    assert (ops.mul_before, ops.add_before) == (2, 2)
    # observable form: x1' = 1.35 x1 + x2 + g1 y + gc1 r (3 mult 3 add),
    # x2' = -0.35 x1 + g2 y + gc2 r (3 mult 2 add), z = x1' (free)
    assert (ops.mul_after, ops.add_after) == (6, 5)
    basic = StateSpaceForm.from_tf(lecture_pid_tf(), improved=False).op_counts()
    assert (basic.mul_before, basic.add_before) == (2, 2)  # C = [1, 0]: u = x1 - 10.9 y + 0.65 r


# --------------------------------------------------------------------------- paper's PD


def test_hc1_counts():
    tf = hc1_tf()
    np.testing.assert_array_equal(tf.S, [13.0, -12.0])
    df = DirectForm(tf).op_counts()
    assert (df.mul_before, df.add_before, df.mul_after, df.add_after, df.moves_after) == (
        2,
        1,
        0,
        0,
        1,
    )
    ss = StateSpaceForm.from_tf(tf).op_counts()
    # u = z - 13*e  | x' = 12*e ; z = x'
    assert (ss.mul_before, ss.add_before, ss.mul_after, ss.add_after) == (1, 1, 1, 0)


def test_hc2_coefficients_and_counts():
    tf = hc2_tf(388.0)
    # w = 0.388 rad/ms: s1 = w²(1 + 12w) = 0.150544·5.656 = 0.851477, s0 = −w²·12w = −0.700933
    np.testing.assert_allclose(
        tf.S, [0.388**2 * (1 + 12 * 0.388), -(0.388**2) * 12 * 0.388], rtol=1e-14
    )
    np.testing.assert_allclose(tf.S, [0.851477, -0.700933], atol=1e-6)
    assert DirectForm(tf).op_counts() == DirectForm(hc1_tf()).op_counts()
    assert hc2_schedule_op_counts("reference") == OpCounts(mul_after=4, add_after=1)
    assert hc2_schedule_op_counts("measured", "before") == OpCounts(
        mul_before=4, add_before=2, div_before=1
    )
    with pytest.raises(ValueError, match="speed"):
        hc2_schedule_op_counts("guess")


def test_single_input_ignores_r_and_sign():
    d = DirectForm(hc1_tf())
    e = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(d.simulate(e), [-13.0, 12.0, 0.0])
    np.testing.assert_allclose(d.simulate(e, r_seq=np.ones(3)), [-13.0, 12.0, 0.0])
    s = StateSpaceForm.from_tf(hc1_tf())
    assert not s.two_input
    np.testing.assert_allclose(s.simulate(e, np.ones(3)), [-13.0, 12.0, 0.0])


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "R,S,T,field",
    [
        ([1.0, 0.5], [1.0, 2.0, 3.0], None, "S"),
        ([1.0, 0.5], [1.0], [1.0, 0.0, 0.0], "T"),
        ([0.0, 1.0], [1.0, 1.0], None, "S"),
    ],
)
def test_improper_raises(R, S, T, field):
    with pytest.raises(ValueError, match="improper") as info:
        ControllerTF(R, S, T)
    assert "non-causal" in str(info.value) and f"deg {field}" in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_inputs():
    with pytest.raises(ValueError, match="R"):
        ControllerTF([0.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        ControllerTF([1.0, np.nan], [1.0])
    with pytest.raises(ValueError, match="square"):
        StateSpaceForm(np.zeros((2, 3)), [1, 2], None, [1, 2], 0.0)
    with pytest.raises(ValueError, match="StateSpaceForm.G "):
        StateSpaceForm(np.eye(2), [1, 2, 3], None, [1, 2], 0.0)
    with pytest.raises(ValueError, match="name"):
        DirectForm(hc1_tf()).to_c(name="1bad")
    with pytest.raises(ValueError, match="form"):
        StateSpaceForm.from_tf(hc1_tf(), form="modal")


def test_normalisation_and_leading_zeros():
    tf = ControllerTF([0.0, 2.0, -1.0], [4.0], [0.0, 2.0])
    np.testing.assert_allclose(tf.R, [1.0, -0.5])
    np.testing.assert_allclose(tf.S, [0.0, 2.0])
    np.testing.assert_allclose(tf.T, [0.0, 1.0])
    assert tf.order == 1


def test_static_gain_order_zero():
    tf = ControllerTF([2.0], [4.0], [1.0])
    y, r = np.array([1.0, 2.0]), np.array([3.0, 5.0])
    for real in all_realisations(tf).values():
        np.testing.assert_allclose(real.simulate(y, r), 0.5 * r - 2.0 * y)
        np.testing.assert_allclose(loop(real, y, r), 0.5 * r - 2.0 * y)


# --------------------------------------------------------------------------- equivalence


@HYP
@given(tf=stable_tfs(), seed=st.integers(0, 2**32 - 1))
def test_realisations_agree(tf, seed):
    rng = np.random.default_rng(seed)
    n = 60
    y, r = rng.standard_normal(n), rng.standard_normal(n)
    reals = all_realisations(tf)
    ref = reals["direct"].simulate(y, r)
    assert_rel(loop(reals["direct"], y, r), ref)
    for real in reals.values():
        assert_rel(real.simulate(y, r), ref)
        assert_rel(loop(real, y, r), ref)


@HYP
@given(tf=stable_tfs())
def test_observable_form_round_trips(tf):
    back = StateSpaceForm.from_tf(tf).to_tf()
    assert back.order == tf.order
    np.testing.assert_allclose(back.R, tf.R, atol=1e-10)
    np.testing.assert_allclose(back.S, tf.S, atol=1e-10 * max(1.0, np.abs(tf.S).max()))
    if tf.two_input:
        np.testing.assert_allclose(back.T, tf.T, atol=1e-10 * max(1.0, np.abs(tf.T).max()))


def test_step_is_pure():
    for real in all_realisations(lecture_pid_tf()).values():
        s0 = real.init()
        snap = [np.array(a, copy=True) for a in s0]
        u1, _s1 = real.step(s0, 1.0, 0.5)
        u2, _ = real.step(s0, 1.0, 0.5)
        assert u1 == u2
        for a, b in zip(s0, snap):
            np.testing.assert_array_equal(a, b)


def test_simulate_batch_and_from_state():
    tf = lecture_pid_tf()
    rng = np.random.default_rng(0)
    y, r = rng.standard_normal((40, 3)), rng.standard_normal((40, 3))
    for real in (DirectForm(tf), StateSpaceForm.from_tf(tf)):
        u = real.simulate(y, r)
        assert u.shape == (40, 3)
        for j in range(3):
            assert_rel(u[:, j], real.simulate(y[:, j], r[:, j]))
    # continuing from a state equals simulating the whole sequence
    d = DirectForm(tf)
    yy, rr = y[:, 0], r[:, 0]
    state = d.init()
    for n in range(10):
        _, state = d.step(state, yy[n], rr[n])
    assert_rel(d.simulate(yy[10:], rr[10:], state=state), d.simulate(yy, rr)[10:])


# --------------------------------------------------------------------------- counts vs code


def _count_c(code: str):
    """Count '*' and binary '+'/'-' in the statements before/after the write marker."""
    body = code[code.index("_step(") :]
    before, after = body.split("write point", 1)

    def count(part):
        mul = add = 0
        for line in part.splitlines():
            line = line.strip()
            if "=" not in line or line.startswith(("/*", "double", "float", "return", "(void)")):
                continue
            rhs = line.split("=", 1)[1].strip().rstrip(";")
            mul += rhs.count("*")
            add += len(re.findall(r"\s[+-]\s", rhs))
        return mul, add

    return count(before), count(after)


@HYP
@given(tf=stable_tfs())
def test_op_counts_match_emitted_code(tf):
    for real in all_realisations(tf).values():
        ops = real.op_counts()
        (mb, ab), (ma, aa) = _count_c(real.to_c())
        assert (ops.mul_before, ops.add_before, ops.mul_after, ops.add_after) == (mb, ab, ma, aa)


# --------------------------------------------------------------------------- C round trip

_MAIN = r"""
#include <stdio.h>
%s
int main(void)
{
    int n, i;
    double y, r;
    if (scanf("%%d", &n) != 1) return 1;
    for (i = 0; i < n; i++) {
        if (scanf("%%lf %%lf", &y, &r) != 2) return 2;
        printf("%%.17g\n", ctl_step(y, r));
    }
    return 0;
}
"""


def _run_c(code: str, y, r, tmp_path, tag: str):
    src = tmp_path / f"{tag}.c"
    exe = tmp_path / tag
    src.write_text(_MAIN % code)
    subprocess.run(
        ["gcc", "-O0", "-std=c99", "-Wall", "-Werror", "-o", str(exe), str(src)],
        check=True,
        capture_output=True,
        text=True,
    )
    stdin = f"{len(y)}\n" + "".join(f"{float(a)!r} {float(b)!r}\n" for a, b in zip(y, r))
    out = subprocess.run([str(exe)], input=stdin, check=True, capture_output=True, text=True).stdout
    return np.array([float(v) for v in out.split()])


@pytest.mark.skipif(
    shutil.which("gcc") is None, reason="gcc not found on PATH: cannot compile the emitted C"
)
def test_c_code_matches_python(tmp_path):
    rng = np.random.default_rng(1)
    y, r = rng.standard_normal(200), rng.standard_normal(200)
    cases = {
        "pid_direct": DirectForm(lecture_pid_tf()),
        "pid_ss_lecture": lecture_pid_state_space(),
        "pid_ss_obs": StateSpaceForm.from_tf(lecture_pid_tf()),
        "pid_ss_ctrb": StateSpaceForm.from_tf(lecture_pid_tf(), form="controllable"),
        "pid_ss_basic": StateSpaceForm.from_tf(lecture_pid_tf(), improved=False),
        "hc1_direct": DirectForm(hc1_tf()),
        "hc2_ss": StateSpaceForm.from_tf(hc2_tf(388.0)),
        "order3": DirectForm(
            ControllerTF(
                np.poly([0.9, 0.5 + 0.3j, 0.5 - 0.3j]).real, [1.0, -0.3, 0.0, 1.0], [0.2, 1.0]
            )
        ),
    }
    for tag, real in cases.items():
        got = _run_c(real.to_c(name="ctl"), y, r, tmp_path, tag)
        assert got.shape == y.shape, tag
        assert_rel(got, loop(real, y, r), rel=1e-12)
        assert_rel(got, real.simulate(y, r), rel=1e-12)


@pytest.mark.skipif(
    shutil.which("gcc") is None, reason="gcc not found on PATH: cannot compile the emitted C"
)
def test_c_code_float_compiles(tmp_path):
    for i, real in enumerate((DirectForm(lecture_pid_tf()), lecture_pid_state_space())):
        src = tmp_path / f"f{i}.c"
        src.write_text(real.to_c(name="ctl", dtype="float"))
        subprocess.run(
            [
                "gcc",
                "-O0",
                "-std=c99",
                "-Wall",
                "-Werror",
                "-c",
                str(src),
                "-o",
                str(tmp_path / f"f{i}.o"),
            ],
            check=True,
            capture_output=True,
            text=True,
        )


def test_agrees_with_edcjax_controllers():
    """Cross-check H_c1/H_c2 against edcjax.controllers (jax), when it is importable."""
    pytest.importorskip("jax")
    controllers = pytest.importorskip("edcjax.controllers")
    for speed in (200.0, 388.0, 500.0):
        for ours, theirs in ((hc1_tf(), controllers.hc1()), (hc2_tf(speed), controllers.hc2())):
            b, a = theirs.coefficients(speed)
            np.testing.assert_allclose(np.asarray(b, dtype=np.float64), ours.S, rtol=1e-6)
            assert np.asarray(a).size == 0 and np.all(ours.R[1:] == 0.0)
