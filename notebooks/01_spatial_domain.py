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
# # 01 — The event-driven loop in the spatial domain
#
# Sandee et al. control a DC motor from a 1-pulse-per-revolution encoder: the
# controller runs **at every encoder pulse**, not on a clock. This notebook shows why
# that loop becomes an ordinary fixed-step discrete system once the motor is written
# with the angle θ, not the time t, as the independent variable.
#
# ## The motor in the time domain, eq. (1)
#
# $$
# \frac{d\theta}{dt} = \omega, \qquad
# J\,\frac{d\omega}{dt} = -\Big(\frac{k^2}{R} + B\Big)\,\omega + \frac{k}{R}\,u - d
# $$
#
# with inertia $J$, motor constant $k$, armature resistance $R$, viscous damping $B$,
# voltage $u$ and disturbance torque $d$.
#
# ## The spatial domain, eq. (3)
#
# While $\omega > 0$ the angle is strictly increasing, so $t(\theta)$ exists and
# $dt/d\theta = 1/\omega$. Dividing eq. (1) by $d\theta/dt = \omega$:
#
# $$
# \frac{dt}{d\theta} = \frac{1}{\omega}, \qquad
# \frac{d\omega}{d\theta} = \frac{1}{J}\Big(-\frac{d(\theta)}{\omega} - \Big(\frac{k^2}{R}+B\Big)
#   + \frac{k}{R}\,\frac{u}{\omega}\Big)
# $$
#
# The state is now $(t, \omega)$ and θ plays the role of "time".
#
# ## Why the pulses are equidistant in θ
#
# An encoder with PPR pulses per revolution emits pulse $k$ when the shaft passes
# $\theta_k = k\,\Delta\theta$, $\Delta\theta = 2\pi/\mathrm{PPR}$, *whatever the speed*.
# In time the pulses are irregular (they come later when the motor slows down); in
# θ they are exactly equidistant. So the event-driven controller, which updates $u$ at
# every pulse and holds it in between, is a **zero-order hold with a constant sample
# distance Δθ** in the spatial domain. Its input is the time error at the pulse
# (eq. 4) $e_t = t_r(\theta_k) - t_m(\theta_k)$, with the position error
# $e_\theta = -\omega_r e_t$ (eq. 5).
#
# That is what `edcjax.simulate` does with the `EventDriven` loop: one `jax.lax.scan` over
# pulses, RK4 in θ within a pulse, `vmap` over scenarios.
#
# ## The API in one call
#
# edcjax 0.2 has the shape of `diffrax.diffeqsolve`: *what* is simulated is data, *how*
# is an argument.
#
# - a `Scenario` (a pytree: plant, encoder, controller, actuator, disturbance, reference);
#   `Scenario.build(...)` fills it from flat keywords with the paper's defaults;
# - a loop: `EventDriven(substeps=...)` (update at every pulse, the paper's controller) or
#   `TimeDriven(sample_period_s=...)` (the sampled baseline);
# - a `Window`: `Window.of(n_updates, settle_updates)` or `Window.from_seconds(...)`;
# - `simulate(scenario, loop, window)` returns a `Result`; `res.to_pandas()` is the
#   summary, `res.to_pandas("trace")` the per-pulse trace.

# %%
# %matplotlib inline
import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import edcjax
from edcjax.builder import loop_from_spec, scenario_from_spec, window_from_spec
from edcjax.reference import simulate_reference

FAST = os.environ.get("EDCJAX_NOTEBOOK_FAST", "0") == "1"
N_PULSES = 150 if FAST else 433
SETTLE = 50 if FAST else 124
N_REF = 80 if FAST else 300
print(f"FAST={FAST}: n_pulses={N_PULSES}, reference pulses={N_REF}")

# %% [markdown]
# ## One run at 388 rad/s with a sheet disturbance
#
# Constant load, a slow spatial sinusoid and a sheet train at 80 pages/min (pitch
# ω_r · 60 / 80 ≈ 291 rad; each sheet 150 rad in the nip from 20 rad on, its edges 6.3 rad
# ramps centred on the nominal edges), controlled by $H_{c2}$ with $K_p = 1$, $K_d = 12$.

# %%
SPEED = 388.0
SHEET = dict(pages_per_min=80, torque_Nm=2e-3, nip_length_rad=150.0,
             entry_width_rad=6.3, exit_width_rad=6.3, first_sheet_rad=20.0)
dist = edcjax.Disturbance.build(
    load_Nm=1e-3,
    sines=[dict(amplitude_Nm=5e-4, freq_rad_per_rad=8e-3)],
    sheets=[SHEET],
    speed_rad_s=SPEED,
)
sc = edcjax.Scenario.build(speed_rad_s=SPEED, controller=edcjax.hc2(kp=1.0, kd=12.0),
                           disturbance=dist, ppr=1)
res = edcjax.simulate(sc, edcjax.EventDriven(substeps=16), edcjax.Window.of(N_PULSES, SETTLE))
res.to_pandas()

# %%
tr = res.to_pandas("trace")
theta = tr["theta_rad"].to_numpy()
fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
axes[0].plot(tr["t_s"], tr["position_error_rad"], ".-", ms=3)
axes[0].axvline(tr["t_s"].iloc[SETTLE - 1], color="0.5", ls=":", label="end of settling")
axes[0].set_ylabel("e_θ [rad]")
axes[0].legend(fontsize=8)
axes[1].plot(tr["t_s"], tr["u_V"], ".-", ms=3)
axes[1].set_ylabel("u [V]")
axes[2].plot(tr["t_s"], np.asarray(dist.torque_Nm(theta)) * 1e3)
axes[2].set_ylabel("d(θ) [mN·m]")
axes[2].set_xlabel("t at the pulse [s]")
fig.suptitle("H_c2 at 388 rad/s with a sheet train (one point per encoder pulse)")
fig.tight_layout()

# %% [markdown]
# The controller only acts at the pulses, and the sheet's torque switches on and off
# within one pulse distance, yet the position error does not jump: the torque acts
# through the inertia (torque → speed → angle), so $e_\theta$ rises smoothly while a
# sheet is in the nip and falls after it leaves. At each sheet edge it is the *slope* of
# the error that turns, over a few pulses. The largest change from one pulse to the next
# (below) is a small fraction of the printing metric, the **deviation**
# $\max |e_\theta - \overline{e_\theta}|$ after settling.

# %%
e_print = tr["position_error_rad"].to_numpy()[SETTLE:]
step_max = np.abs(np.diff(e_print)).max()
deviation = float(res.summary.deviation_rad)
print(f"deviation {deviation:.4f} rad; largest change of e_θ between two pulses "
      f"{step_max:.4f} rad ({step_max / deviation:.0%} of the deviation)")
# A jump at a sheet edge would move e_θ by a good part of the deviation in one pulse.
assert step_max < 0.2 * deviation

# %% [markdown]
# ## Agreement with the scipy time-domain reference
#
# `edcjax.reference.simulate_reference` is an independent implementation: it
# integrates eq. (1) in **time** with `solve_ivp` (DOP853, tolerances 1e-12) and finds
# each pulse with an event function. It reads the same spec dict as the TOML config;
# `edcjax.builder` turns that dict into the scenario, the loop and the window.

# %%
spec = {
    "motor": {"inertia_kgm2": 1.83e-4, "torque_constant_Nm_per_A": 0.028,
              "resistance_ohm": 1.0, "damping_Nms_per_rad": 3.0e-5},
    "encoder": {"ppr": 1},
    "reference": {"speed_rad_s": SPEED},
    "controller": {"type": "Hc2", "kp": 1.0, "kd": 12.0},
    "disturbance": {
        "load_Nm": 1e-3,
        "sine": [{"amplitude_Nm": 5e-4, "freq_rad_per_rad": 8e-3}],
        "sheets": [SHEET],
    },
    "simulation": {"n_pulses": N_REF, "settle_pulses": N_REF // 4, "substeps": 16},
}
ref = simulate_reference(spec)
jx = edcjax.simulate(scenario_from_spec(spec), loop_from_spec(spec), window_from_spec(spec))
jt = jx.to_pandas("trace")
diff_t = np.abs(jt["t_s"].to_numpy() - ref.t_s)
diff_e = np.abs(jt["position_error_rad"].to_numpy() - ref.position_error_rad)
pd.DataFrame({
    "quantity": ["max |Δ pulse time| [s]", "max |Δ e_θ| [rad]", "deviation JAX [rad]",
                 "deviation scipy [rad]", "update rate JAX [Hz]", "update rate scipy [Hz]"],
    "value": [diff_t.max(), diff_e.max(), float(jx.summary.deviation_rad), ref.deviation_rad,
              float(jx.summary.update_rate_Hz), ref.update_rate_Hz],
})

# %%
fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
axes[0].plot(ref.pulse, ref.position_error_rad, "o", ms=4, mfc="none", label="scipy reference")
axes[0].plot(jt["pulse"], jt["position_error_rad"], ".", ms=3, label="edcjax (RK4 in θ)")
axes[0].set_ylabel("e_θ [rad]")
axes[0].legend(fontsize=8)
axes[1].semilogy(ref.pulse, np.maximum(diff_e, 1e-16))
axes[1].set_ylabel("|Δ e_θ| [rad]")
axes[1].set_xlabel("pulse k")
fig.tight_layout()
assert diff_t.max() < 1e-8 and diff_e.max() < 1e-5

# %% [markdown]
# The two simulators agree to far below a micro-radian: the spatial-domain
# transformation is exact, and the only difference is the RK4 truncation error.
