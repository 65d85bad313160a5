"""Event-driven controllers in the spatial ẑ-domain (paper eqs. 6, 8, 9; DESIGN §3–4).

**Unit and sign convention** (the paper states none; this is our reconstruction,
DESIGN §3, and it is configurable on every controller):

- the controller input is the time error e_t = t_r − t_m (eq. 4) expressed in units of
  ``error_time_unit_s`` (default 1e-3: milliseconds);
- the gain-scheduling speed of H_c2 is ω_e / ``schedule_speed_unit_rad_s``
  (default 1000: rad/ms);
- the voltage is ``u = u_ff + sign · H(ẑ) e_t`` with ``sign = −1`` by default, i.e.
  u = u_ff − H(ẑ) e_t: the voltage rises when a pulse comes late (e_t < 0).

With this convention Kp = 1, Kd = 12 reproduce the paper's root-locus claims (H_c1
unstable at 200 rad/s, H_c2 stable over 200–500 rad/s).

Every controller exposes ``coefficients(speed_rad_s) -> (b, a)``: the direct-form
coefficients of H in powers of ẑ⁻¹, ``H = (b0 + b1 ẑ⁻¹ + …) / (1 + a1 ẑ⁻¹ + …)``, with
``a`` holding a1, a2, … (the leading 1 omitted). The simulators realise H from these.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = ["ScheduledPD", "DiscreteTF", "hc1", "hc2", "Controller"]


class _Convention(eqx.Module):
    error_time_unit_s: float = eqx.field(static=True, default=1e-3, kw_only=True)
    schedule_speed_unit_rad_s: float = eqx.field(static=True, default=1000.0, kw_only=True)
    sign: float = eqx.field(static=True, default=-1.0, kw_only=True)


class ScheduledPD(_Convention):
    """The paper's PD family, eqs. (8) and (9), with the scheduling made explicit::

        H(ẑ) = w^p · ((Kp + Kd w^q) ẑ − Kd w^q) / ẑ,   w = ω_e / schedule_speed_unit_rad_s

    H_c1 (eq. 8) is p = q = 0; H_c2 (eq. 9) is p = 2, q = 1. The exponents are leaves, so
    they can be tuned with ``jax.grad`` like the gains. ω_e is the reference speed.

    Example:
        >>> b, a = hc2().coefficients(388.0)
        >>> [round(float(x), 4) for x in b], a.shape
        ([0.8515, -0.7009], (0,))
    """

    kp: float = 1.0
    kd: float = 12.0
    gain_exponent: float = 2.0
    kd_exponent: float = 1.0

    def coefficients(self, speed_rad_s):
        w = jnp.asarray(speed_rad_s) / self.schedule_speed_unit_rad_s
        gain = w**self.gain_exponent
        kd = self.kd * w**self.kd_exponent
        b = jnp.stack([gain * (self.kp + kd), -gain * kd])
        return b, jnp.zeros((0,), dtype=b.dtype)

    @property
    def order(self) -> tuple[int, int]:
        """(number of past errors, number of past outputs) the realisation keeps."""
        return 1, 0

    def tuning_parameters(self) -> dict:
        return {"kp": self.kp, "kd": self.kd}


class DiscreteTF(_Convention):
    """Any causal ẑ-domain controller N(ẑ)/D(ẑ), coefficients in descending powers of ẑ.

    Example (H_c1 written out, Kp = 1, Kd = 12):
        >>> b, a = DiscreteTF.from_polynomials([13.0, -12.0], [1.0, 0.0]).coefficients(0.0)
        >>> [float(x) for x in b], [float(x) for x in a]
        ([13.0, -12.0], [0.0])
    """

    b: jnp.ndarray
    a: jnp.ndarray

    @classmethod
    def from_polynomials(
        cls, num: Sequence[float], den: Sequence[float], **convention
    ) -> "DiscreteTF":
        """Build from N and D in descending powers of ẑ (scipy.signal's convention).

        Raises ``ValueError`` if the controller is improper (deg N > deg D), empty, or has
        a zero leading denominator coefficient.
        """
        num = np.atleast_1d(np.asarray(num, dtype=np.float64))
        den = np.atleast_1d(np.asarray(den, dtype=np.float64))
        if num.size == 0 or den.size == 0:
            raise ValueError("controller.num and controller.den must not be empty")
        if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
            raise ValueError("controller.num and controller.den must be finite")
        num = np.trim_zeros(num, "f")
        den = np.trim_zeros(den, "f")
        if den.size == 0:
            raise ValueError("controller.den must have a non-zero coefficient")
        if num.size == 0:
            num = np.zeros(1)
        if num.size > den.size:
            raise ValueError(
                f"controller is improper (non-causal): deg num = {num.size - 1} > "
                f"deg den = {den.size - 1}"
            )
        num = np.concatenate([np.zeros(den.size - num.size), num]) / den[0]
        den = den / den[0]
        return cls(b=jnp.asarray(num), a=jnp.asarray(den[1:]), **convention)

    def coefficients(self, speed_rad_s):
        del speed_rad_s  # not scheduled
        return self.b, self.a

    @property
    def order(self) -> tuple[int, int]:
        return self.b.shape[-1] - 1, self.a.shape[-1]

    def tuning_parameters(self) -> dict:
        return {"b": self.b, "a": self.a}


Controller = ScheduledPD | DiscreteTF


def hc1(kp: float = 1.0, kd: float = 12.0, **convention) -> ScheduledPD:
    """H_c1(ẑ) = ((Kp + Kd) ẑ − Kd) / ẑ, eq. (8)."""
    return ScheduledPD(kp=kp, kd=kd, gain_exponent=0.0, kd_exponent=0.0, **convention)


def hc2(kp: float = 1.0, kd: float = 12.0, **convention) -> ScheduledPD:
    """H_c2(ẑ) = ω_e² ((Kp + Kd ω_e) ẑ − Kd ω_e) / ẑ, eq. (9), ω_e in rad/ms by default."""
    return ScheduledPD(kp=kp, kd=kd, gain_exponent=2.0, kd_exponent=1.0, **convention)
