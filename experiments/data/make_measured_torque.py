"""Write ``measured_torque.csv``: a synthetic "measured" torque log with a known answer.

The example of docs/measured_disturbance.md and the data of tests/test_measured_disturbance.py.
It is the torque of a known :class:`edcjax.Disturbance`, sampled every 4 rad of motor angle
over 24,000 rad (about 62 s at 388 rad/s), plus white sensor noise of 1e-4 N·m RMS:

- the mean load d_e = 1.0e-3 N·m of experiments/edc_388.toml;
- 5.0e-4 N·m at 8.0e-3 rad/rad (the paper scenario's component, a period of 785 rad);
- 2.0e-4 N·m at 2.2e-2 rad/rad (a drive-train roller, 286 rad);
- 1.0e-4 N·m at 0.11 rad/rad (an eccentric idler, 57 rad).

None of the frequencies is a harmonic of 2π/24,000 rad/rad, as in a real log. Run from the
repository root (it overwrites the CSV; the seed makes it reproducible):

    python experiments/data/make_measured_torque.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

OUT = Path(__file__).with_name("measured_torque.csv")
STEP_RAD = 4.0
SPAN_RAD = 24_000.0
NOISE_RMS_NM = 1.0e-4
SEED = 17
TRUE_DISTURBANCE = {
    "load_Nm": 1.0e-3,
    "sines": [
        {"amplitude_Nm": 5.0e-4, "freq_rad_per_rad": 8.0e-3, "phase_rad": 0.3},
        {"amplitude_Nm": 2.0e-4, "freq_rad_per_rad": 2.2e-2, "phase_rad": 1.0},
        {"amplitude_Nm": 1.0e-4, "freq_rad_per_rad": 0.11, "phase_rad": 2.0},
    ],
}
"""The known disturbance (:meth:`edcjax.Disturbance.build` arguments)."""


def make_record() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(θ [rad], clean torque [N·m], measured torque = clean + noise [N·m])."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from edcjax import Disturbance

    theta = np.arange(0.0, SPAN_RAD + 0.5 * STEP_RAD, STEP_RAD)
    clean = np.asarray(Disturbance.build(**TRUE_DISTURBANCE).torque_Nm(theta))
    noise = NOISE_RMS_NM * np.random.default_rng(SEED).standard_normal(theta.size)
    return theta, clean, clean + noise


def main() -> None:
    theta, _, measured = make_record()
    lines = ["# synthetic torque log, written by make_measured_torque.py (known answer in its docstring)",
             "theta_rad,torque_Nm"]
    lines += [f"{t:.1f},{d:.6e}" for t, d in zip(theta, measured, strict=True)]
    OUT.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {OUT} ({theta.size} samples)")


if __name__ == "__main__":
    main()
