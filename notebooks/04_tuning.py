# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 — Gradient-based tuning of H_c2 through the simulator
#
# `edcjax.simulate` is a `lax.scan` of smooth arithmetic, so `jax.grad` flows through
# the whole event-driven closed loop. Here the gains $(K_p, K_d)$ of
# $H_{c2}(\hat z) = \omega_e^2((K_p + K_d\omega_e)\hat z - K_d\omega_e)/\hat z$ are tuned
# with optax Adam on a small training batch of random scenarios, and checked on a
# held-out batch.
#
# **Objective.** The print metric, the deviation $\max_k|e_{\theta,k} - \bar e_\theta|$, is a
# max and so only piecewise differentiable. We minimise a smooth surrogate, the
# $p$-norm (a soft maximum) of $e_\theta - \bar e_\theta$ over the printing window,
#
# $$
# J(K_p, K_d) = \frac{1}{N}\sum_{i=1}^N \Big(\frac{1}{n}\sum_k
#   |e_{\theta,k}^{(i)} - \bar e_\theta^{(i)}|^p\Big)^{1/p}
#   + \lambda \sum_{\omega_e} \max(0, \rho(\omega_e) - \rho_{\max})^2 ,
# $$
#
# where the second term is a **stability penalty** on the spectral radius of the
# linearised closed loop (`edcjax.linear.spectral_radius_jax`, itself differentiable),
# at a few speeds across the operating range. The gains are optimised in log space
# (so they stay positive).

# %%
# %matplotlib inline
import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax
import pandas as pd

import edcjax
from edcjax.linear import spectral_radius_jax

FAST = os.environ.get("EDCJAX_NOTEBOOK_FAST", "0") == "1"
N_TRAIN = 4 if FAST else 12
N_TEST = 16 if FAST else 64
N_PULSES = 120 if FAST else 300
SETTLE = 40 if FAST else 100
N_STEPS = 5 if FAST else 40
P_NORM = 8.0
RHO_MAX, PENALTY = 0.97, 100.0
PENALTY_SPEEDS = jnp.array([200.0, 300.0, 400.0, 500.0])
print(f"FAST={FAST}: train {N_TRAIN}, test {N_TEST}, {N_PULSES} pulses, {N_STEPS} steps")

# %% [markdown]
# ## Scenarios
#
# Random speed (200–500 rad/s), ±10 % motor parameters and random sinusoid and sheet
# disturbances. The motor and disturbance of each scenario are fixed; the controller is
# rebuilt from the current $(K_p, K_d)$ inside the loss, and the scenarios are stacked
# into one batch (one vmapped call).

# %%
nominal_kff = float(edcjax.MotorParams().feedforward_gain_V_s_per_rad)


def random_plants(rng, n):
    out = []
    for _ in range(n):
        speed = float(rng.uniform(200.0, 500.0))
        f = rng.uniform(0.9, 1.1, size=4)
        motor = edcjax.MotorParams(
            inertia_kgm2=1.83e-4 * f[0], torque_constant_Nm_per_A=0.028 * f[1],
            resistance_ohm=1.0 * f[2], damping_Nms_per_rad=3.0e-5 * f[3])
        dist = edcjax.Disturbance.build(
            load_Nm=rng.uniform(0.0, 2e-3),
            sines=[dict(amplitude_Nm=rng.uniform(0.0, 1e-3), freq_rad_per_rad=8e-3,
                        phase_rad=rng.uniform(0, 2 * np.pi))],
            sheets=[dict(pages_per_min=80, torque_Nm=rng.uniform(1e-3, 4e-3),
                         nip_length_rad=0.5 * speed * 60 / 80,  # half the sheet pitch
                         entry_width_rad=6.3, exit_width_rad=6.3,
                         first_sheet_rad=rng.uniform(0.0, 60.0))],
            speed_rad_s=speed)
        out.append((speed, motor, dist))
    return out


def make_batch(plants, kp, kd):
    ctrl = edcjax.hc2(kp=kp, kd=kd)
    return edcjax.stack([
        edcjax.Scenario.build(speed_rad_s=w, motor=m, controller=ctrl, disturbance=d,
                              feedforward_gain_V_s_per_rad=nominal_kff)
        for w, m, d in plants])


rng = np.random.default_rng(7)
train = random_plants(rng, N_TRAIN)
test = random_plants(rng, N_TEST)

# %% [markdown]
# ## Loss and its gradient
#
# The gains are leaves of the `Scenario` pytree (its `controller`), so `jax.grad` reaches
# them through `simulate(scenario, loop, window)`; the loop (`EventDriven(substeps=4)`)
# and the window (`Window.of(n, settle)`) are static: how to solve, not what.

# %%
motor0 = edcjax.MotorParams()
LOOP = edcjax.EventDriven(substeps=4)
WINDOW = edcjax.Window.of(N_PULSES, SETTLE)


def soft_deviation(log_gains, plants):
    kp, kd = jnp.exp(log_gains)
    res = edcjax.simulate(make_batch(plants, kp, kd), LOOP, WINDOW)  # keeps the trace
    e = res.trace.position_error_rad[:, SETTLE:]
    x = e - jnp.mean(e, axis=1, keepdims=True)
    return jnp.mean(jnp.mean(jnp.abs(x) ** P_NORM, axis=1) ** (1.0 / P_NORM))


def stability_penalty(log_gains):
    kp, kd = jnp.exp(log_gains)
    ctrl = edcjax.hc2(kp=kp, kd=kd)
    rho = jax.vmap(lambda w: spectral_radius_jax(motor0, ctrl, w))(PENALTY_SPEEDS)
    return PENALTY * jnp.sum(jnp.maximum(rho - RHO_MAX, 0.0) ** 2), jnp.max(rho)


def loss(log_gains):
    perf = soft_deviation(log_gains, train)
    pen, rho = stability_penalty(log_gains)
    return perf + pen, (perf, rho)


# One jit around loss and gradient: the simulator, its adjoint and the penalty compile once.
loss_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
x0 = jnp.log(jnp.array([1.0, 12.0]))  # the paper's Kp = 1, Kd = 12
(l0, (p0, rho0)), g0 = loss_and_grad(x0)
print(f"loss {float(l0):.5f}, max rho {float(rho0):.3f}, d loss / d log(Kp, Kd) = {np.asarray(g0)}")

# %% [markdown]
# ## Adam

# %%
opt = optax.adam(0.1)
x = x0
state = opt.init(x)
history = []
for step in range(N_STEPS + 1):
    (l, (perf, rho)), g = loss_and_grad(x)
    kp, kd = np.exp(np.asarray(x))
    history.append(dict(step=step, loss=float(l), soft_deviation=float(perf),
                        max_rho=float(rho), kp=kp, kd=kd))
    if step == N_STEPS:
        break
    updates, state = opt.update(g, state)
    x = optax.apply_updates(x, updates)
history = pd.DataFrame(history).set_index("step")
history.tail()

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
axes[0].plot(history.index, history["loss"], "o-", label="loss")
axes[0].plot(history.index, history["soft_deviation"], ".--", label="soft deviation (p-norm)")
axes[0].set_xlabel("Adam step")
axes[0].set_ylabel("[rad]")
axes[0].legend()
axes[1].plot(history["kp"], history["kd"], "o-")
axes[1].plot(history["kp"].iloc[0], history["kd"].iloc[0], "k*", ms=12, label="start (1, 12)")
axes[1].set_xlabel("Kp")
axes[1].set_ylabel("Kd")
axes[1].legend()
fig.tight_layout()

# %% [markdown]
# ## Held-out check: the true deviation before and after

# %%
kp_opt, kd_opt = (float(v) for v in np.exp(np.asarray(x)))


def held_out(kp, kd):
    res = edcjax.simulate(make_batch(test, kp, kd), LOOP, WINDOW,
                          saveat=edcjax.SaveAt(trace=False))
    return res.to_pandas()


before = held_out(1.0, 12.0)
after = held_out(kp_opt, kd_opt)
compare = pd.DataFrame({
    "Kp": [1.0, kp_opt], "Kd": [12.0, kd_opt],
    "mean deviation [rad]": [before["deviation_rad"].mean(), after["deviation_rad"].mean()],
    "worst deviation [rad]": [before["deviation_rad"].max(), after["deviation_rad"].max()],
    "max u [V]": [before["u_max_V"].max(), after["u_max_V"].max()],
    "all status ok": [bool((before["status"] == 0).all()), bool((after["status"] == 0).all())],
    "max rho (nominal, 200–500)": [float(jax.jit(stability_penalty)(jnp.log(jnp.array(g)))[1])
                                   for g in ([1.0, 12.0], [kp_opt, kd_opt])],
}, index=["paper (before)", "tuned (after)"])
compare

# %%
fig, ax = plt.subplots(figsize=(5, 4))
ax.scatter(before["deviation_rad"], after["deviation_rad"], s=12)
lim = float(max(before["deviation_rad"].max(), after["deviation_rad"].max())) * 1.05
ax.plot([0, lim], [0, lim], "k--", lw=0.8)
ax.set_xlabel("deviation, Kp = 1, Kd = 12 [rad]")
ax.set_ylabel("deviation, tuned [rad]")
ax.set_title("held-out scenarios")
fig.tight_layout()

# %% [markdown]
# **Caveat.** The model has no voltage limit, encoder quantisation or measurement noise,
# so more gain always reduces the deviation until the loop nears instability: with
# enough steps Adam keeps raising $(K_p, K_d)$ and it is the stability penalty
# (ρ ≤ 0.97 on the nominal plant at 200–500 rad/s) that bounds them. A practical tuning
# would add a control-effort or noise-sensitivity term (e.g. on `u_max_V`, or the peak of
# the sensitivity of notebook 02) to the objective.
