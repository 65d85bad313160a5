"""Properties of the spatial simulator: convergence order, batching, float32, failures."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import edcjax
from edcjax import (
    Disturbance,
    EventDriven,
    MotorParams,
    SaveAt,
    Scenario,
    Status,
    Window,
    hc2,
    simulate,
)
from edcjax.controllers import DiscreteTF
from edcjax.simulation import simulate_batch


def _exact_open_loop_pulse_times(motor: MotorParams, u_V, w0, dtheta, n):
    """Pulse times of eq. (1) with constant u, no load: θ(t) has a closed form; Newton."""
    J, c = motor.inertia_kgm2, motor.total_damping_Nms_per_rad
    w_ss = motor.voltage_to_torque_Nm_per_V * u_V / c
    tau = J / c
    theta_target = dtheta * np.arange(1, n + 1)
    t = theta_target / w_ss
    for _ in range(60):
        e = np.exp(-t / tau)
        f = w_ss * t + (w0 - w_ss) * tau * (1 - e) - theta_target
        t = t - f / (w_ss + (w0 - w_ss) * e)
    return t


def test_integrator_convergence_order_is_four():
    """Fit the log-log slope of the pulse-time error against the sub-step size.

    Open loop (H = 0) with a constant voltage and a fast motor (J = 5e-5) started 50 %
    above equilibrium, so the error is well above rounding for every step size tried,
    and the steps are small enough to be in the asymptotic regime (h·λ ≤ 0.4).
    """
    motor = MotorParams(inertia_kgm2=5.0e-5)
    speed, w0, n = 100.0, 150.0, 12
    sc = Scenario.build(
        speed_rad_s=speed,
        motor=motor,
        controller=DiscreteTF.from_polynomials([0.0], [1.0]),
        initial_speed_rad_s=w0,
    )
    dtheta = 2 * np.pi
    u = float(motor.feedforward_gain_V_s_per_rad) * speed
    t_exact = _exact_open_loop_pulse_times(motor, u, w0, dtheta, n)
    subs = np.array([2, 4, 8, 16])
    errs = []
    for s in subs:
        res = simulate(sc, EventDriven(substeps=int(s)), Window.of(n))
        errs.append(np.max(np.abs(np.asarray(res.trace.t_s) - t_exact)))
    errs = np.array(errs)
    assert np.all(errs > 1e-14), errs  # above rounding, so the fit means something
    slope = np.polyfit(np.log(dtheta / subs), np.log(errs), 1)[0]
    assert abs(slope - 4.0) < 0.2, (slope, errs)


def _random_batch(n, seed=0):
    rng = np.random.default_rng(seed)
    scs = []
    for _ in range(n):
        speed = rng.uniform(200, 500)
        d = Disturbance.build(
            load_Nm=rng.uniform(0, 2e-3),
            sines=[dict(amplitude_Nm=rng.uniform(0, 1e-3), freq_rad_per_rad=8e-3, phase_rad=rng.uniform(0, 6))],
            sheets=[dict(pages_per_min=80, torque_Nm=rng.uniform(0, 3e-3), nip_length_rad=0.4 * speed * 0.75,
                         entry_width_rad=6.3, exit_width_rad=6.3, first_sheet_rad=rng.uniform(0, 50))],
            speed_rad_s=speed,
        )
        motor = MotorParams(inertia_kgm2=1.83e-4 * rng.uniform(0.8, 1.2))
        scs.append(Scenario.build(speed_rad_s=speed, motor=motor, disturbance=d,
                                  feedforward_gain_V_s_per_rad=0.029))
    return scs


def test_scenario_alone_equals_scenario_in_batch_of_1000():
    scs = _random_batch(1000)
    batch = edcjax.stack(scs)
    res_b = simulate(batch, EventDriven(), Window.of(120, 20), saveat=SaveAt(trace=False))
    for i in (0, 1, 517, 999):
        res_1 = simulate(scs[i], EventDriven(), Window.of(120, 20), saveat=SaveAt(trace=False))
        for name in ("deviation_rad", "mean_position_error_rad", "update_rate_Hz", "status"):
            a = np.asarray(getattr(res_1.summary, name))
            b = np.asarray(getattr(res_b.summary, name))[i]
            # Same program, same inputs: XLA may vectorise the batch differently, so allow
            # a few ulps of difference (observed: bit-identical on x86-64 CPU).
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15, err_msg=name)


def test_float32_deviation_within_1em4_of_float64():
    scs = _random_batch(16, seed=3)
    batch = edcjax.stack(scs)
    r64 = simulate(batch, EventDriven(), Window.of(400, 100), saveat=SaveAt(trace=False))
    r32 = simulate(batch.astype(jnp.float32), EventDriven(), Window.of(400, 100),
                   saveat=SaveAt(trace=False))
    assert r32.summary.deviation_rad.dtype == jnp.float32
    d64 = np.asarray(r64.summary.deviation_rad)
    d32 = np.asarray(r32.summary.deviation_rad, dtype=np.float64)
    assert np.all(np.asarray(r64.summary.status) == 0)
    assert np.max(np.abs(d32 - d64)) < 1e-4, np.max(np.abs(d32 - d64))
    m32 = np.asarray(r32.summary.mean_position_error_rad, dtype=np.float64)
    assert np.max(np.abs(m32 - np.asarray(r64.summary.mean_position_error_rad))) < 1e-4


def test_stalled_motor_is_flagged_and_neighbours_unchanged():
    scs = _random_batch(3, seed=5)
    # Same pytree structure as its neighbours, with a load the motor cannot carry.
    stall = eqx.tree_at(lambda s: s.disturbance.load_Nm, scs[1], jnp.asarray(1.0))
    scs_with = [scs[0], stall, scs[2]]
    res = simulate(edcjax.stack(scs_with), EventDriven(), Window.of(100, 10))
    status = np.asarray(res.summary.status)
    assert status.tolist() == [Status.OK, Status.STALLED, Status.OK]
    assert int(res.summary.failed_at_update[1]) >= 1
    assert np.all(np.isfinite(np.asarray(res.trace.position_error_rad)))
    for name in ("deviation_rad", "mean_position_error_rad", "update_rate_Hz"):
        assert np.all(np.isfinite(np.asarray(getattr(res.summary, name)))), name
    for i in (0, 2):
        alone = simulate(scs_with[i], EventDriven(), Window.of(100, 10))
        np.testing.assert_allclose(
            np.asarray(alone.trace.position_error_rad), np.asarray(res.trace.position_error_rad[i]),
            rtol=1e-13, atol=1e-15,
        )
    frame = res.summary_frame()
    assert frame.loc[1, "status_message"].startswith("stalled")
    # The state is frozen: the trace stops changing after the failure.
    k = int(res.summary.failed_at_update[1])
    tail = np.asarray(res.trace.time_error_s[1, k - 1 :])
    assert np.all(tail == tail[0])


@pytest.mark.parametrize("controller", ["Hc2", "Hc1"])
def test_runaway_is_overspeed_frozen_and_neighbours_unchanged(controller):
    """A −1000 N·m load drives the motor away (≈ 7,700 updates/s, 134.7 rad of deviation,
    and status ok before the over-speed check): it must be OVERSPEED at the first pulse,
    frozen there, and its neighbours must not notice."""
    scs = _random_batch(3, seed=5)
    if controller == "Hc1":
        # K_ff (a controller field now) is kept: the scenarios were built with 0.029.
        scs = [eqx.tree_at(lambda s: s.controller, sc, edcjax.hc1(
            feedforward_gain_V_s_per_rad=sc.controller.feedforward_gain_V_s_per_rad)) for sc in scs]
    runaway = eqx.tree_at(lambda s: s.disturbance.load_Nm, scs[1], jnp.asarray(-1000.0))
    scs_with = [scs[0], runaway, scs[2]]
    res = simulate(edcjax.stack(scs_with), EventDriven(), Window.of(100, 10))
    s = res.summary
    assert np.asarray(s.status).tolist() == [Status.OK, Status.OVERSPEED, Status.OK]
    assert int(s.failed_at_update[1]) == 1
    wr = float(runaway.reference.speed_rad_s)
    omega = np.asarray(res.trace.omega_rad_s[1])
    assert np.all(omega <= 3.0 * wr)  # frozen at the last good pulse: never above the bound
    assert np.all(omega == omega[0])
    assert float(s.update_rate_Hz[1]) == 0.0  # no window pulse counted (not 7,700/s)
    assert res.summary_frame().loc[1, "status_message"].startswith("over-speed")
    assert "simulation.max_speed_fraction" in Status.OVERSPEED.message
    for i in (0, 2):
        alone = simulate(scs_with[i], EventDriven(), Window.of(100, 10))
        np.testing.assert_allclose(np.asarray(alone.trace.position_error_rad),
                                   np.asarray(res.trace.position_error_rad[i]), rtol=1e-13, atol=1e-15)
        assert int(alone.summary.status) == Status.OK


def test_max_speed_fraction_is_checked():
    for bad in (1.0, 0.5, float("nan")):
        with pytest.raises(ValueError, match="simulation.max_speed_fraction must be > 1"):
            EventDriven(max_speed_fraction=bad)


def test_nonfinite_parameter_is_flagged_not_propagated():
    good = _random_batch(2, seed=7)
    bad = eqx.tree_at(lambda s: s.disturbance.load_Nm, good[0], jnp.asarray(float("nan")))
    res = simulate(edcjax.stack([good[0], bad, good[1]]), EventDriven(), Window.of(50),
                   saveat=SaveAt(trace=False))
    assert np.asarray(res.summary.status).tolist() == [0, int(Status.NONFINITE), 0]
    assert np.all(np.isfinite(np.asarray(res.summary.deviation_rad)))


def test_summary_matches_trace():
    sc = _random_batch(1, seed=11)[0]
    res = simulate(sc, EventDriven(), Window.of(300, 60))
    e = np.asarray(res.trace.position_error_rad)[60:]
    assert abs(float(res.summary.deviation_rad) - np.max(np.abs(e - e.mean()))) < 1e-12
    assert abs(float(res.summary.mean_position_error_rad) - e.mean()) < 1e-12
    t = np.asarray(res.trace.t_s)[60:]
    assert abs(float(res.summary.update_rate_Hz) - (len(t) - 1) / (t[-1] - t[0])) < 1e-9
    # eq. (5): e_θ = −ω_r e_t
    np.testing.assert_allclose(
        np.asarray(res.trace.position_error_rad),
        -float(sc.speed_rad_s) * np.asarray(res.trace.time_error_s),
        rtol=1e-14,
    )


def test_constant_load_gives_the_dc_position_error():
    """Steady state: the PD supplies (R/k)·d_e, so e_t = (R/k) d_e / (−sign · H(1))."""
    load = 1e-3
    sc = Scenario.build(speed_rad_s=388.0, disturbance=Disturbance.build(load_Nm=load))
    res = simulate(sc, EventDriven(), Window.of(400, 380))
    b, _ = hc2().coefficients(388.0)
    dc_gain_V_per_ms = float(jnp.sum(b))
    e_t_ms = -(1.0 / 0.028) * load / dc_gain_V_per_ms
    expected = -388.0 * e_t_ms * 1e-3
    assert abs(float(res.summary.mean_position_error_rad) - expected) < 1e-9
    assert float(res.summary.deviation_rad) < 1e-9


def test_bad_arguments_raise_one_line_errors():
    # The window's checks moved from simulate(n_pulses=, settle_pulses=) to Window.
    with pytest.raises(ValueError, match="window.print_updates must be an integer >= 1"):
        Window(print_updates=0)
    with pytest.raises(ValueError, match="n_updates = 0"):
        Window.of(0)
    with pytest.raises(ValueError, match=r"settle_updates must be in \[0, n_updates = 10\)"):
        Window.of(10, 10)
    with pytest.raises(ValueError, match="a window is required"):
        simulate(Scenario.build(speed_rad_s=388.0), EventDriven())
    with pytest.raises(ValueError, match="improper"):
        DiscreteTF.from_polynomials([1.0, 2.0, 3.0], [1.0, 0.5])


def test_jit_and_grad_compose():
    """The loop is a differentiable lax.scan: d(deviation)/d(kd) exists and is finite."""

    def dev(kd):
        sc = Scenario.build(
            speed_rad_s=388.0,
            controller=edcjax.ScheduledPD(kp=1.0, kd=kd),
            disturbance=Disturbance.build(sines=[dict(amplitude_Nm=1e-3, freq_rad_per_rad=0.05)]),
        )
        return simulate(sc, EventDriven(), Window.of(200, 50),
                        saveat=SaveAt(trace=False)).summary.deviation_rad

    g = jax.grad(dev)(12.0)
    assert np.isfinite(float(g))
    fd = (dev(12.0 + 1e-4) - dev(12.0 - 1e-4)) / 2e-4
    assert abs(float(g) - float(fd)) < 1e-4 * max(1.0, abs(float(fd)))


def test_large_cpu_batches_run_in_cache_sized_blocks_with_the_same_results(monkeypatch):
    import jax
    import numpy as np

    import edcjax
    import edcjax.sharding as sharding

    scs = [edcjax.Scenario.build(speed_rad_s=w, disturbance=edcjax.Disturbance.build(load_Nm=l))
           for w, l in zip(np.linspace(250, 450, 21), np.linspace(0, 2e-3, 21))]
    # one stalling scenario in the middle: its block neighbours must be unaffected
    scs[10] = edcjax.Scenario.build(speed_rad_s=300.0, disturbance=edcjax.Disturbance.build(load_Nm=5.0))
    batch = edcjax.stack(scs)
    monkeypatch.setattr(sharding, "CPU_BLOCK_PER_DEVICE", 10_000)
    loop, window, saveat = edcjax.EventDriven(), edcjax.Window.of(60, 20), edcjax.SaveAt(trace=True)
    whole = simulate_batch(batch, loop, window, saveat=saveat)
    monkeypatch.setattr(sharding, "CPU_BLOCK_PER_DEVICE", 8 // jax.local_device_count() or 1)
    blocks = simulate_batch(batch, loop, window, saveat=saveat)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(blocks)):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)
    assert int(blocks.summary.status[10]) != 0 and int(np.sum(np.asarray(blocks.summary.status) != 0)) == 1


_TWO_DEVICE_BLOCKS = """
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
import edcjax, edcjax.sharding as sh
from edcjax.simulation import simulate_batch
assert jax.local_device_count() == 2
scs = [edcjax.Scenario.build(speed_rad_s=w, disturbance=edcjax.Disturbance.build(load_Nm=1e-3))
       for w in np.linspace(250.0, 450.0, 200)]
batch, _ = sh.shard_batch(edcjax.stack(scs), 200)  # already sharded, as the suite passes it
loop, window = edcjax.EventDriven(), edcjax.Window.of(40, 10)
whole = simulate_batch(batch, loop, window)
sh.CPU_BLOCK_PER_DEVICE = 8  # 13 blocks of 16
blocks = simulate_batch(batch, loop, window)
for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(blocks)):
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
print("ok")
"""


def test_blocks_of_a_sharded_batch_on_two_devices(tmp_path):
    """Regression: with 2 XLA host devices a sharded batch was cut into blocks by device-side
    gathers (all-reduces), which, queued between the blocks' simulations, deadlocked XLA:CPU
    (a 40 s rendezvous timeout at 100,000 scenarios). The blocks are now cut on the host: no
    compiled program contains a collective, and the blocked results equal the one-call
    results bit for bit."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ)
    dump = tmp_path / "hlo"
    env["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count=2 --xla_dump_to={dump} "
                        "--xla_dump_hlo_as_text")
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", _TWO_DEVICE_BLOCKS], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")
    # No program of the run moves data between the devices.
    texts = [f.read_text() for f in dump.glob("*after_optimizations.txt")]
    assert texts
    for op in ("all-reduce(", "all-gather(", "collective-permute(", "all-to-all("):
        assert not any(op in t for t in texts), op


@pytest.mark.parametrize("first_sheet_rad", [0.0, 40.0])
def test_streamed_disturbance_equals_direct_evaluation(first_sheet_rad):
    """Disturbance.stream (carried phasors and sheet phases, one scalar table per
    offset) against torque_Nm evaluated directly at every stage angle of 400 pulses.

    Tolerance 1e-12 of the largest torque: the phasor rotation rounds like k · eps
    (k ≤ 400 pulses) and the sheet phase is wrapped by a floor each pulse; an error in
    the offset bookkeeping would be of the order of the torque itself.
    """
    d = Disturbance.build(
        load_Nm=1e-3,
        sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8e-3, phase_rad=0.3),
               dict(amplitude_Nm=2e-4, freq_rad_per_rad=1.7, phase_rad=-1.0)],
        sheets=[dict(pages_per_min=80, torque_Nm=3e-3, nip_length_rad=120.0, entry_width_rad=6.3,
                     exit_width_rad=3.0, first_sheet_rad=first_sheet_rad),
                dict(pages_per_min=80, torque_Nm=1e-3, nip_length_rad=60.0, entry_width_rad=2.0,
                     exit_width_rad=2.0, first_sheet_rad=first_sheet_rad + 25.0, edge_shape="cosine")],
        speed_rad_s=388.0)
    dth, S, n, scale = 2 * np.pi, 3, 400, 7.0
    offsets = [j * 0.5 * dth / S for j in range(1, 2 * S + 1)]
    state, values, advance = d.stream(dth, offsets, jnp.float64, scale=scale)

    @jax.jit
    def run(state):
        # The pulses as one scan, as simulate carries the stream (400 steps op by op took
        # ~10 s of dispatch); row k is values(state_k), then the state advances a pulse.
        def step(s, _):
            return advance(s), jnp.stack(values(s))

        return jax.lax.scan(step, state, None, length=n)[1]

    got = np.asarray(run(state))  # (n, 2S)
    theta = np.arange(n)[:, None] * dth + np.asarray(offsets)[None, :]
    want = scale * np.asarray(d.torque_Nm(jnp.asarray(theta)))
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    assert np.ptp(want[:, 0]) > 1e-3 * scale  # the sheets did enter the window
