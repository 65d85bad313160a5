"""Disturbance.stream (the spatial scan's hot path) against direct evaluation, and the sheet
profile's centred edges.

The stream carries each sheet train's phase from pulse to pulse; before the first sheet the
phase is carried unwrapped (negative), which masks the torque there. The property test
draws the geometries where a parked or wrapped phase would go wrong: gaps between sheets
shorter than one pulse distance, first sheets far beyond the gap (or straddling θ = 0),
pitches shorter than a pulse, PPR 1 to 12 and every edge shape. Every drawn example is a
valid, physically sized train (widths 0.05–20 rad, nip lengths up to 300 rad, gaps from a
thousandth of a pulse), so the test does not depend on which examples a hypothesis
version generates.
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edcjax.config import EDGE_SHAPES
from edcjax.disturbances import Disturbance
from edcjax.reference import build_disturbance

SPEED = 388.0
SPAN_RAD = 2500.0  # the angle each example streams over


@st.composite
def sheet_train(draw, dth, shape):
    w_in = draw(st.floats(0.05, 20.0))
    w_out = draw(st.floats(0.05, 20.0))
    half = 0.5 * (w_in + w_out)
    length = half + draw(st.floats(0.0, 300.0))  # the entry ramp ends before the exit starts
    gap = draw(st.one_of(
        st.floats(1e-3, 1.0).map(lambda f: f * dth),  # shorter than one pulse distance
        st.floats(1.0, 200.0)))
    pitch = length + half + gap
    first = draw(st.one_of(
        st.floats(0.0, 0.5 * w_in),  # the first entry ramp straddles θ = 0
        st.floats(gap, gap + 2.0 * pitch),  # the first sheet beyond the gap
        st.floats(0.0, 800.0)))
    return {"pages_per_min": SPEED * 60.0 / pitch, "torque_Nm": draw(st.floats(1e-4, 5e-3)),
            "nip_length_rad": length, "entry_width_rad": w_in, "exit_width_rad": w_out,
            "first_sheet_rad": first, "edge_shape": shape}


@st.composite
def examples(draw):
    """PPR 1–12 and one independently drawn train per edge shape."""
    ppr = draw(st.integers(1, 12))
    dth = 2.0 * math.pi / ppr
    return ppr, [draw(sheet_train(dth, shape)) for shape in EDGE_SHAPES]


SUBSTEPS = 3  # stage offsets j h/2, j = 1 … 6: from Δθ/6 to the pulse's end, Δθ
N_PULSES = math.ceil(SPAN_RAD * 12 / (2.0 * math.pi))  # one scan length for every PPR


@functools.cache
def _streamer(ppr: int):
    """A jitted scan over the stream (the values at θ_k + j h/2 of every pulse) and the θ grid.

    Compiled once per PPR (the offsets are static); the disturbance is an argument."""
    dth = 2.0 * math.pi / ppr
    offsets = tuple(j * 0.5 * dth / SUBSTEPS for j in range(1, 2 * SUBSTEPS + 1))

    @jax.jit
    def run(d):
        state, values, advance = d.stream(dth, offsets, jnp.float64)

        def step(s, _):
            return advance(s), jnp.stack(values(s))

        return jax.lax.scan(step, state, None, length=N_PULSES)[1]

    theta = np.arange(N_PULSES)[:, None] * dth + np.asarray(offsets)[None, :]
    return run, jnp.asarray(theta)


_direct = jax.jit(lambda d, theta: d.torque_Nm(theta))


@settings(max_examples=60)
@given(examples())
def test_stream_matches_direct_evaluation(example):
    ppr, sheets = example
    d = Disturbance.build(sheets=sheets, speed_rad_s=SPEED)
    run, theta = _streamer(ppr)
    torques = d.sheets.torque_Nm
    for i, sheet in enumerate(sheets):  # one train at a time: the others' torque set to 0
        di = eqx.tree_at(lambda x: x.sheets.torque_Nm, d, jnp.where(jnp.arange(3) == i, torques, 0.0))
        got, want = np.asarray(run(di)), np.asarray(_direct(di, theta))
        # The carried phase rounds like k · eps · (pitch + first) over k ≤ 4,800 pulses
        # (~1e-9 rad); through a ramp's slope (≤ 1.9 / width) that is ≤ 1e-7 of the torque
        # at the narrowest 0.05 rad edge. A phase or mask error costs a fraction of the
        # torque itself.
        torque = sheet["torque_Nm"]
        tol = 1e-9 * torque * (1.0 + 1.0 / min(sheet["entry_width_rad"], sheet["exit_width_rad"]))
        np.testing.assert_allclose(got, want, rtol=0, atol=tol, err_msg=sheet["edge_shape"])
        # the window holds the first two sheets (first ≤ 1,280 rad, pitch ≤ 540 rad)
        pitch = SPEED * 60.0 / sheet["pages_per_min"]
        mid = sheet["first_sheet_rad"] + pitch + 0.5 * sheet["nip_length_rad"]
        assert mid < SPAN_RAD and float(_direct(di, jnp.asarray([mid]))[0]) > 0.0


def test_stream_issue_reproducer():
    """The issue's geometry (gap 0.7 rad < 2π, first sheet at 20 rad): no torque before the
    first sheet, and the streamed simulation equals the stored-grid one."""
    import edcjax

    d = Disturbance.build(sheets=[dict(pages_per_min=388.0 * 60 / 160.0, torque_Nm=2e-3,
                                       nip_length_rad=150.0, entry_width_rad=2.0,
                                       exit_width_rad=6.3, first_sheet_rad=20.0)],
                          speed_rad_s=388.0)
    sc = edcjax.Scenario.build(speed_rad_s=388.0, disturbance=d)
    loop, window = edcjax.EventDriven(substeps=16), edcjax.Window.of(60)
    a = edcjax.simulate(sc, loop, window)  # streamed
    grid = sc.replace(encoder=edcjax.Encoder(1, slot_errors_rad=jnp.zeros(1)))  # d on the θ grid
    b = edcjax.simulate(grid, loop, window)
    np.testing.assert_allclose(np.asarray(a.trace.position_error_rad),
                               np.asarray(b.trace.position_error_rad), rtol=0, atol=1e-12)
    assert float(d.torque_Nm(20.0 - 1.0 - 1e-9)) == 0.0  # before the first entry ramp


# ------------------------------------------------------------------ centred sheet edges
def _sheet(shape, w_in, w_out, first=20.0, length=150.0):
    return {"pages_per_min": 80.0, "torque_Nm": 2e-3, "nip_length_rad": length,
            "entry_width_rad": w_in, "exit_width_rad": w_out, "first_sheet_rad": first,
            "edge_shape": shape}


@pytest.mark.parametrize("shape", EDGE_SHAPES)
def test_ramps_are_centred_on_the_nominal_edges(shape):
    """Half the torque at each nominal edge, none / all of it half a width away, the same
    in edcjax and in the independent reference; the impulse of a sheet is exactly T · L."""
    w_in, w_out, first, length = 6.0, 3.0, 20.0, 150.0
    sh = _sheet(shape, w_in, w_out, first, length)
    d = Disturbance.build(sheets=[sh], speed_rad_s=SPEED)
    ref, _ = build_disturbance({"reference": {"speed_rad_s": SPEED},
                                "disturbance": {"sheets": [sh]}})
    pitch = SPEED * 60.0 / 80.0
    T = sh["torque_Nm"]
    points = []
    for j in (0, 3):
        lead, trail = first + j * pitch, first + j * pitch + length
        points += [(lead - w_in / 2, 0.0), (lead, T / 2), (lead + w_in / 2, T),
                   (trail - w_out / 2, T), (trail, T / 2), (trail + w_out / 2, 0.0)]
    theta, want = np.array(points).T
    np.testing.assert_allclose(np.asarray(d.torque_Nm(jnp.asarray(theta))), want, rtol=0, atol=1e-15)
    np.testing.assert_allclose([ref(x) for x in theta], want, rtol=0, atol=1e-15)
    # The impulse over one pitch (midpoint rule on a fine grid: exact up to ~1e-12 for these
    # C⁰–C² profiles): T · L for every shape, as for the rectangle.
    n = 2_000_000
    theta = pitch + (np.arange(n) + 0.5) * (pitch / n)
    impulse = float(np.sum(np.asarray(d.torque_Nm(jnp.asarray(theta))))) * pitch / n
    assert impulse == pytest.approx(T * length, rel=1e-9)


def test_first_sheet_straddling_theta_zero():
    """first_sheet_rad < w_in/2: the train starts at first_sheet_rad, its first entry ramp
    starts before θ = 0, so at θ = 0 the sheet is partly in (edcjax and reference agree)."""
    sh = _sheet("quintic", 8.0, 8.0, first=1.0)
    d = Disturbance.build(sheets=[sh], speed_rad_s=SPEED)
    ref, _ = build_disturbance({"reference": {"speed_rad_s": SPEED},
                                "disturbance": {"sheets": [sh]}})
    x = 0.5 - 1.0 / 8.0  # r((0 − (1 − 4)) / 8)
    want = 2e-3 * x ** 3 * (x * (6 * x - 15) + 10)
    assert float(d.torque_Nm(0.0)) == pytest.approx(want, rel=1e-12)
    assert ref(0.0) == pytest.approx(want, rel=1e-12)
    # no sheet before the first one: nothing at the previous pitch's trailing edge
    pitch = SPEED * 60.0 / 80.0
    assert float(d.torque_Nm(1.0 + 150.0 - pitch)) == 0.0 and ref(1.0 + 150.0 - pitch) == 0.0


@pytest.mark.parametrize("bad, match", [
    (dict(entry_width_rad=20.0, exit_width_rad=12.0, nip_length_rad=15.0),
     r"disturbance\.sheets\[0\]\.entry_width_rad: \(entry_width_rad \+ exit_width_rad\)/2 = 16"),
    (dict(nip_length_rad=285.0), (r"disturbance\.sheets\[0\]\.nip_length_rad: nip_length_rad \+ "
                                  r"\(entry_width_rad \+ exit_width_rad\)/2 = 291\.3 is not below")),
])
def test_geometry_checks_use_centred_ramps(bad, match):
    sh = {**_sheet("quintic", 6.3, 6.3), **bad}
    with pytest.raises(ValueError, match=match):
        Disturbance.build(sheets=[sh], speed_rad_s=SPEED)
    # the limits themselves: ramps that just touch, a gap of one micro-radian
    ok = {**_sheet("quintic", 20.0, 12.0, length=16.0)}
    Disturbance.build(sheets=[ok], speed_rad_s=SPEED)
    Disturbance.build(sheets=[_sheet("quintic", 6.3, 6.3, length=291.0 - 6.3 - 1e-6)],
                      speed_rad_s=SPEED)


@pytest.mark.parametrize("bad, key, text", [
    (dict(nip_length_rad=5.0), "entry_width_rad",
     "(entry_width_rad + exit_width_rad)/2 = 6.3 exceeds nip_length_rad = 5"),
    (dict(nip_length_rad=285.0), "nip_length_rad",
     "nip_length_rad + (entry_width_rad + exit_width_rad)/2 = 291.3 is not below the sheet pitch 291"),
])
def test_config_sheet_checks_name_the_key(bad, key, text):
    from edcjax.config import ConfigError, validate_scenario_spec

    config = {"reference": {"speed_rad_s": SPEED},
              "disturbance": {"sheets": [{**_sheet("quintic", 6.3, 6.3), **bad}]}}
    with pytest.raises(ConfigError) as err:
        validate_scenario_spec(config)
    msg = str(err.value)
    assert msg.startswith(f"disturbance.sheets[0].{key}: {text}") and "\n" not in msg, msg
