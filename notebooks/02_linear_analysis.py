# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 02 — Linear analysis: linearisation, ZOH per pulse, root loci, sensitivity
#
# ## Linearisation, eq. (7)
#
# Around the steady state of eq. (6) — constant speed $\omega_e$, mean load $d_e$,
# voltage $u_e = k\omega_e + (B\omega_e + d_e)R/k$, so $t_e(\theta) = \theta/\omega_e$ —
# eq. (3) linearises, with states $(\Delta t, \Delta\omega)$ and inputs
# $(\Delta u, \Delta d)$, to
#
# $$
# \frac{d}{d\theta}\begin{bmatrix}\Delta t\\ \Delta\omega\end{bmatrix} =
# \begin{bmatrix} 0 & -1/\omega_e^2 \\ 0 & -\dfrac{k^2/R + B}{J\omega_e}\end{bmatrix}
# \begin{bmatrix}\Delta t\\ \Delta\omega\end{bmatrix} +
# \begin{bmatrix} 0 & 0 \\ \dfrac{k/R}{J\omega_e} & -\dfrac{1}{J\omega_e}\end{bmatrix}
# \begin{bmatrix}\Delta u\\ \Delta d\end{bmatrix}, \qquad \Delta y = \Delta t .
# $$
#
# The dynamics depend on the operating speed $\omega_e$: this is why the paper
# schedules the controller gain with $\omega_e$ ($H_{c2}$, eq. 9).
#
# ## Zero-order hold per pulse
#
# The voltage is held between pulses, and the pulses are equidistant in θ, so the
# exact discretisation is the ZOH over $\Delta\theta = 2\pi/\mathrm{PPR}$:
# $\Phi = e^{A\Delta\theta}$, $\Gamma = \int_0^{\Delta\theta} e^{A s}\,ds\,B$.

# %%
# %matplotlib inline
import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from IPython.display import display

import edcjax
import edcjax.linear as lin

FAST = os.environ.get("EDCJAX_NOTEBOOK_FAST", "0") == "1"
N_GAINS = 80 if FAST else 400
N_FREQ = 400 if FAST else 2000
motor = edcjax.MotorParams()


def show(fig):
    """edcjax's plot helpers draw on the Agg backend: display the figure explicitly."""
    display(fig)
    plt.close(fig)


# %%
L = lin.linearise(motor, 388.0)
plant = lin.discretise_plant(motor, 388.0, ppr=1)
print("u_e =", L.voltage_V, "V")
print("A =\n", L.A, "\nB =\n", L.B)
print("Phi =\n", plant.Phi, "\nGamma =\n", plant.Gamma)
A_jac, B_jac = lin.linearise_jacfwd(motor, 388.0)
print("closed form == jax.jacfwd:", np.allclose(A_jac, L.A) and np.allclose(B_jac, L.B))

# %% [markdown]
# ## Root loci (figs 2 and 3)
#
# The loop is closed with $H_{c1}(\hat z) = ((K_p + K_d)\hat z - K_d)/\hat z$ (eq. 8,
# fixed gains) and with the gain-scheduled
# $H_{c2}(\hat z) = \omega_e^2((K_p + K_d\omega_e)\hat z - K_d\omega_e)/\hat z$ (eq. 9,
# ω_e in rad/ms), $K_p = 1$, $K_d = 12$, and the gain multiplier $K$ swept; '+' marks
# $K = 1$.

# %%
SPEEDS = [200.0, 300.0, 400.0, 500.0]
gains = lin.gain_grid((0.0, 30.0), N_GAINS)
rl1 = lin.root_locus(motor, edcjax.hc1(), SPEEDS, gains, label="H_c1")
rl2 = lin.root_locus(motor, edcjax.hc2(), SPEEDS, gains, label="H_c2")
fig, axes = plt.subplots(1, 2, figsize=(13, 5))
lin.plot_root_locus(rl1, ax=axes[0], title="fig. 2: H_c1 (fixed gains)")
lin.plot_root_locus(rl2, ax=axes[1], title="fig. 3: H_c2 (scheduled with ω_e)")
fig.tight_layout()
show(fig)

# %%
rows = []
for w in SPEEDS:
    for name, c in [("H_c1", edcjax.hc1()), ("H_c2", edcjax.hc2())]:
        cl = lin.closed_loop(motor, c, w)
        rows.append({"controller": name, "speed_rad_s": w, "spectral_radius": cl.spectral_radius,
                     "stable": cl.stable, "max_stable_gain": lin.max_stable_gain(motor, c, w)})
rho_table = pd.DataFrame(rows).pivot(index="speed_rad_s", columns="controller",
                                     values=["spectral_radius", "stable", "max_stable_gain"])
rho_table

# %%
r1 = {w: lin.closed_loop(motor, edcjax.hc1(), w).spectral_radius for w in SPEEDS}
r2 = {w: lin.closed_loop(motor, edcjax.hc2(), w).spectral_radius for w in SPEEDS}
print(f"H_c1: rho(200) = {r1[200.0]:.3f}, rho(300) = {r1[300.0]:.3f} -> UNSTABLE at 200 and 300 rad/s")
print("H_c2: stable at every speed:", all(r < 1 for r in r2.values()))
assert r1[200.0] > 1 and r1[300.0] > 1
assert all(r < 1 for r in r2.values())

# %% [markdown]
# **$H_{c1}$ is unstable at 200 rad/s and at 300 rad/s** (closed-loop poles outside the
# unit circle at $K = 1$): with fixed gains the effective loop gain grows as the speed
# drops (the time error responds to a speed change through $-1/\omega_e^2$ in eq. 7).
# The speed-scheduled $H_{c2}$ keeps the poles at nearly the same place and is stable
# over 200–500 rad/s, as in fig. 3.

# %% [markdown]
# ## Sensitivity (fig. 5)
#
# From the disturbance torque to the net disturbance after the summing junction,
# $S(\hat z) = \Delta u_d/\Delta d = 1/(1 + L(\hat z))$, evaluated at
# $\hat z = e^{j\nu\Delta\theta}$ for spatial frequencies ν up to the spatial Nyquist
# frequency π/Δθ. The paper's probe frequency is 8.0e-3 rad⁻¹.

# %%
resp = [lin.sensitivity_response(motor, edcjax.hc2(), w, n=N_FREQ, label=f"H_c2, {w:g} rad/s")
        for w in SPEEDS]
fig, ax = lin.plot_sensitivity(resp, title="fig. 5: sensitivity Δd → Δu_d, H_c2")
show(fig)

# %%
metrics = pd.DataFrame([lin.sensitivity_metrics(motor, edcjax.hc2(), w, n=4 * N_FREQ)
                        for w in SPEEDS]).set_index("speed_rad_s")
metrics[["crossover_unity", "crossover_minus3dB", "magnitude_at_probe", "peak_magnitude",
         "peak_freq", "spectral_radius", "stable"]]

# %% [markdown]
# ## A small stability map
#
# Spectral radius over a (Kp, Kd) grid at a few speeds, for both families; '×' marks
# an unstable (or marginal) cell.

# %%
kp_vals = np.linspace(0.25, 3.0, 4 if FAST else 8)
kd_vals = np.linspace(2.0, 24.0, 4 if FAST else 8)
map_speeds = [200.0, 388.0] if FAST else [200.0, 300.0, 400.0, 500.0]
for name, fam in [("H_c1", edcjax.hc1()), ("H_c2", edcjax.hc2())]:
    frame = lin.stability_map(motor, fam, map_speeds, kp_vals, kd_vals, label=name)
    print(f"{name}: stable fraction of the grid = {frame['stable'].mean():.2f}")
    fig, _ = lin.plot_stability_map(frame, title=f"{name}: spectral radius over (Kp, Kd)")
    show(fig)
