"""Amplifier models: an H-bridge PWM drive with switching delays and supply saturation
(lecture 6.4, docs/modelling.md §5).

**H-bridge** (lecture 6.4.1): two half-bridges ("legs"), left (Q1 high, Q2 low) and right
(Q3 high, Q4 low); the motor voltage is V_m = V_left − V_right, each leg output being
0 or V_s. The PWM period is T = 1/f_pwm, the duty cycle D = T_a/T.

- **Bipolar drive (fast decay, 6.4.2)**: phase a (Q1, Q4 on) V_m = +V_s for D·T, phase b
  (Q2, Q3 on) V_m = −V_s for the rest, so the average is V_s (2D − 1), D = (1 + u/V_s)/2.
- **Unipolar drive (slow decay, 6.4.3)**: in the positive direction Q1 stays on, Q4 is
  on for D·T (V_m = +V_s) and off for the rest. Off, the right leg floats and its diodes
  clamp it: a positive current freewheels through Q1 and the diode of Q3 (V_m = 0), a
  negative one (against the drive) flows through the diode of Q4 (V_m = +V_s). Neither
  lets the current change sign: once it reaches zero the leg floats, i stays 0 and
  V_m = e_b = K ω — discontinuous conduction (DCM, :func:`freewheel`), which raises the
  average voltage above D·V_s. With τ_e = L/R not long against T it is the normal case
  at light load. The negative direction is the mirror image.

Each PWM period is edge-aligned: every commanded edge is at the period start or at D·T.

**Switching delays** (TLE 6209 table of the lecture, 6.4.5). When a leg's switches are
both off the output is fixed by the current direction: a leg that *sources* current
(current flowing out of its output into the motor) is pulled low by its low-side
diode; a leg that *sinks* current is pulled high by its high-side diode. Hence the
output of a leg changes at the instant that depends on its current direction::

    output rising,  sourcing: high side turns on   t_dONH + t_RISEH/2 (+ inserted dead time)
    output rising,  sinking:  low side turns off   t_dOFFL + t_RISEL/2
    output falling, sourcing: high side turns off  t_dOFFH + t_FALLH/2
    output falling, sinking:  low side turns on    t_dONL + t_FALLL/2 (+ inserted dead time)

(each ramp counted to its midpoint: the voltage–time area of a linear ramp). The rise and
fall times are read as the output transitions caused by the named switch (datasheet
figure 6). With the typical values a sourcing leg is high 4.2 µs less than commanded and
a sinking leg 1.6 µs less, so in bipolar drive the average voltage carries the familiar
dead-time error −sgn(I)·V_s·t_eff/T with t_eff = 2.6 µs (typ), growing with f_pwm: the
upper limit on the switching frequency of 6.4.4.

**Two models** of the same drive:

- *averaged*: the motor sees the period average of the switched waveform for its mean
  current (:meth:`PWMDrive.mean_voltage`: duty·V_s, the dead-time effect of each edge with
  the current direction there from the small-ripple triangle, and the DCM voltage of
  unipolar drive after Sun et al. 2001), evaluated at every RK4 stage;
- *switched*: every PWM period is resolved, and the current direction is read where it
  acts. Bipolar (:meth:`PWMDrive.bipolar_pieces`): the output edges after each commanded
  edge (at 0 and at D·T) take the delays of the current direction *at that edge*, so a
  current that reverses within the period gets the right dead-time error at each edge.
  Unipolar (:meth:`PWMDrive.unipolar_pieces`): freewheel, on, freewheel; in a freewheel
  piece the diode voltage holds until the analytic zero crossing of the first-order
  current (:func:`freewheel`), then DCM. Each piece is integrated with its own RK4 sub-steps.
  This needs the armature inductance L (the third-order motor). The independent
  reference is :mod:`edcjax.pwm_reference` (switch-level scipy events, analytic ripple).
  Its residual: the reference reads the current direction at every instant and lets the
  current rest at zero inside the µs dead intervals; where the bipolar ripple's minimum
  sits at zero at an edge (the "sticking point", e.g. 8 kHz near u_ff here) the period
  currents differ by up to 0.1 A (tests/test_pwm_reference.py).

*averaged_small_ripple* is the T ≪ τ_e limit of the averaged model: one current direction
for the whole period (:meth:`PWMDrive.average_voltage`), no DCM — the linear amplifier with
the dead-time error that the rule 10 T < τ_e promises (the pwm job grades the rule against it).

The averaged model is an approximation where the ripple is not small (T not ≪ τ_e): its
ripple triangle and DCM durations are the straight-line limit of the exponential pieces,
and a mean current cannot show the ripple itself. :mod:`edcjax.pwm_reference` measures it.

**Rule of thumb** (6.4.4): the PWM period must be short against the electric time
constant, 10 T < τ_e = L/R, i.e. f_pwm > 10 R/L. :mod:`edcjax.jobs.pwm` sweeps f_pwm.

Example:
    >>> d = PWMDrive(supply_V=24.0, f_pwm_Hz=20e3, switching=SwitchingTimes.tle6209("typ"))
    >>> round(d.switching.effective_dead_time_s() * 1e6, 3)
    2.6
    >>> round(float(d.average_voltage(12.0, 1.0)), 4)   # 12 V − 24 V · 2.6 µs / 50 µs
    10.752
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


__all__ = [
    "DRIVE_MODES",
    "DRIVE_MODELS",
    "PWMDrive",
    "SwitchingTimes",
    "TLE6209_TABLE",
    "edge_delays",
    "freewheel",
]

DRIVE_MODES = ("bipolar", "unipolar")
DRIVE_MODELS = ("averaged", "averaged_small_ripple", "switched")

# Lecture 6.4.5, Infineon TLE 6209, V_S = 13.2 V, 12 Ω resistive load: (typ, max) [s].
TLE6209_TABLE = {
    "t_don_high_s": (4.0e-6, 10.0e-6),
    "t_doff_high_s": (0.6e-6, 1.0e-6),
    "t_don_low_s": (2.0e-6, 3.5e-6),
    "t_doff_low_s": (2.5e-6, 4.0e-6),
    "t_rise_high_s": (1.8e-6, 3.5e-6),
    "t_fall_high_s": (0.2e-6, 0.8e-6),
    "t_rise_low_s": (6.5e-6, 11.0e-6),
    "t_fall_low_s": (4.3e-6, 6.5e-6),
}


@dataclass(frozen=True)
class SwitchingTimes:
    """Output delay and switching times of the bridge's switches [s] (all ≥ 0)."""

    t_don_high_s: float = 0.0
    t_doff_high_s: float = 0.0
    t_don_low_s: float = 0.0
    t_doff_low_s: float = 0.0
    t_rise_high_s: float = 0.0
    t_fall_high_s: float = 0.0
    t_rise_low_s: float = 0.0
    t_fall_low_s: float = 0.0

    @classmethod
    def tle6209(cls, which: str = "typ") -> SwitchingTimes:
        """The lecture's TLE 6209 table, ``"typ"`` or ``"max"`` column."""
        if which not in ("typ", "max"):
            raise ValueError(f"drive.preset must be 'typ' or 'max' of the TLE 6209 table, got {which!r}")
        col = 0 if which == "typ" else 1
        return cls(**{k: v[col] for k, v in TLE6209_TABLE.items()})

    @classmethod
    def ideal(cls) -> SwitchingTimes:
        return cls()

    def check(self, prefix: str = "drive") -> None:
        for f in dataclasses.fields(self):
            v = float(getattr(self, f.name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{prefix}.{f.name} must be finite and >= 0, got {v}")

    def effective_dead_time_s(self, dead_time_s: float = 0.0) -> float:
        """t_eff: the bipolar average-voltage error is −sgn(I)·V_s·t_eff/T (module docstring)."""
        e = edge_delays(self, dead_time_s)
        return (e["rise_source"] - e["fall_source"]) - (e["rise_sink"] - e["fall_sink"])

    def longest_edge_delay_s(self, dead_time_s: float = 0.0) -> float:
        return max(edge_delays(self, dead_time_s).values())


def edge_delays(times: SwitchingTimes, dead_time_s: float = 0.0, *, unipolar: bool = False) -> dict:
    """Delay from the commanded edge to the (ramp-midpoint) output edge of one leg [s].

    Keys ``rise_source``, ``rise_sink``, ``fall_source``, ``fall_sink`` (module docstring).
    The inserted dead time delays every turn-on; unipolar drive switches one transistor
    per edge, so it inserts none.
    """
    dt = 0.0 if unipolar else float(dead_time_s)
    t = times
    return {
        "rise_source": t.t_don_high_s + 0.5 * t.t_rise_high_s + dt,
        "rise_sink": t.t_doff_low_s + 0.5 * t.t_rise_low_s,
        "fall_source": t.t_doff_high_s + 0.5 * t.t_fall_high_s,
        "fall_sink": t.t_don_low_s + 0.5 * t.t_fall_low_s + dt,
    }


@dataclass(frozen=True)
class PWMDrive:
    """An H-bridge PWM amplifier (module docstring).

    Attributes:
        supply_V: V_s; the commanded voltage saturates at ±V_s (duty 0 … 1).
        f_pwm_Hz: switching frequency 1/T.
        mode: ``"bipolar"`` (fast decay) or ``"unipolar"`` (slow decay).
        model: ``"averaged"``, ``"averaged_small_ripple"`` or ``"switched"`` (module docstring).
        switching: the switches' delays (default ideal; ``SwitchingTimes.tle6209()``).
        dead_time_s: dead time inserted by the PWM unit before every turn-on (bipolar).
    """

    supply_V: float = 24.0
    f_pwm_Hz: float = 20e3
    mode: str = "bipolar"
    model: str = "averaged"
    switching: SwitchingTimes = SwitchingTimes()
    dead_time_s: float = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / float(self.f_pwm_Hz)

    def check(self, prefix: str = "drive") -> None:
        """One-line ValueErrors naming the field."""
        f = float(self.f_pwm_Hz)
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"{prefix}.f_pwm_Hz must be > 0, got {self.f_pwm_Hz}")
        v = float(self.supply_V)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{prefix}.supply_V must be > 0, got {self.supply_V}")
        if self.mode not in DRIVE_MODES:
            raise ValueError(f"{prefix}.mode must be one of {DRIVE_MODES}, got {self.mode!r}")
        if self.model not in DRIVE_MODELS:
            raise ValueError(f"{prefix}.model must be one of {DRIVE_MODELS}, got {self.model!r}")
        d = float(self.dead_time_s)
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"{prefix}.dead_time_s must be >= 0, got {self.dead_time_s}")
        T = self.period_s
        if d >= T:
            raise ValueError(
                f"{prefix}.dead_time_s = {d:g} s is not shorter than the PWM period {T:g} s")
        self.switching.check(prefix)
        longest = self.switching.longest_edge_delay_s(d)
        if longest >= 0.5 * T:
            raise ValueError(
                f"{prefix}.f_pwm_Hz = {f:g} Hz: the longest switching delay ({longest * 1e6:.3g} µs "
                f"incl. dead time) is not shorter than half the PWM period ({0.5 * T * 1e6:.3g} µs)")

    # --- the waveform of one period (jnp; used inside the simulator's scan) -------------
    def _delays(self):
        return edge_delays(self.switching, self.dead_time_s, unipolar=self.mode == "unipolar")

    def leg_intervals(self, u, i_sign):
        """The high intervals of both legs in one period, relative to its start.

        Returns (left, right), each a pair of intervals ((a1, b1), (a2, b2)) with
        0 ≤ a ≤ b ≤ T (empty when a = b). ``u`` is the commanded voltage (saturated here
        at ±V_s), ``i_sign`` the current direction (+1: into the motor at the left leg).
        """
        import jax.numpy as jnp  # here, so that validation (check) needs no JAX

        T = jnp.asarray(self.period_s)
        Vs = jnp.asarray(self.supply_V)
        u = jnp.clip(jnp.asarray(u), -Vs, Vs)
        e = self._delays()
        pos = jnp.asarray(i_sign) >= 0

        def switched_leg(D, sourcing, always_low_when_off):
            """A leg commanded low on [0, D T), high on [D T, T) (the 'right' leg pattern)."""
            fall = jnp.where(sourcing, e["fall_source"], e["fall_sink"])
            rise = jnp.where(sourcing, e["rise_source"], e["rise_sink"])
            b1 = jnp.minimum(fall, T)
            a2 = jnp.clip(D * T + rise, b1, T)
            none = (jnp.zeros(()), jnp.zeros(()))
            i1 = (jnp.zeros(()), jnp.where(D > 0, b1, T))
            i2 = (jnp.where(D > 0, a2, T), T)
            if always_low_when_off is not None:
                # Unipolar, current against the drive direction: the leg's low-side diode
                # conducts whenever the switch is off, so the output never goes high.
                i1 = tuple(jnp.where(always_low_when_off, n, x) for n, x in zip(none, i1))
                i2 = tuple(jnp.where(always_low_when_off, n, x) for n, x in zip(none, i2))
            return i1, i2

        if self.mode == "bipolar":
            D = 0.5 * (1.0 + u / Vs)
            # Right leg: commanded low on [0, DT); it sinks when the current is positive.
            r1, r2 = switched_leg(D, ~pos, None)
            # Left leg: commanded high on [0, DT): its edges are the right leg's with
            # the delays of its own current role (sourcing when positive).
            fall_L = jnp.where(pos, e["fall_source"], e["fall_sink"])
            rise_L = jnp.where(pos, e["rise_source"], e["rise_sink"])
            a = jnp.minimum(rise_L, T)
            b = jnp.clip(D * T + fall_L, a, T)
            left = (jnp.where(D >= 1, 0.0, jnp.where(D > 0, a, T)), jnp.where(D >= 1, T, jnp.where(D > 0, b, T)))
            right1 = tuple(jnp.where(D >= 1, 0.0, x) for x in r1)
            right2 = tuple(jnp.where(D >= 1, T, x) for x in r2)
            return (left, (T, T)), (right1, right2)
        # unipolar
        D = jnp.abs(u) / Vs
        fwd = u >= 0
        # The switched leg is the right one when driving forwards, the left one backwards;
        # it sinks current when the current flows in the drive direction.
        along = jnp.where(fwd, pos, ~pos)
        s1, s2 = switched_leg(D, ~along, ~along)
        s1 = tuple(jnp.where(D >= 1, 0.0, x) for x in s1)
        s2 = tuple(jnp.where(D >= 1, T, x) for x in s2)
        high = ((jnp.zeros(()), T), (T, T))
        switched = (s1, s2)
        left = tuple(tuple(jnp.where(fwd, h, s) for h, s in zip(hh, ss)) for hh, ss in zip(high, switched))
        right = tuple(tuple(jnp.where(fwd, s, h) for h, s in zip(hh, ss)) for hh, ss in zip(high, switched))
        return left, right

    def period_segments(self, u, i_sign):
        """(durations (9,), voltages (9,)): V_m piecewise constant over one PWM period."""
        import jax.numpy as jnp  # here, so that validation (check) needs no JAX

        T = jnp.asarray(self.period_s)
        Vs = jnp.asarray(self.supply_V)
        left, right = self.leg_intervals(u, i_sign)
        pts = [jnp.zeros(())] + [x for leg in (left, right) for iv in leg for x in iv] + [T]
        pts = jnp.sort(jnp.clip(jnp.stack(jnp.broadcast_arrays(*pts)), 0.0, T))
        mid = 0.5 * (pts[1:] + pts[:-1])

        def high(leg, t):
            return sum(((t >= a) & (t < b)).astype(mid.dtype) for a, b in leg)

        V = Vs * (high(left, mid) - high(right, mid))
        return pts[1:] - pts[:-1], V

    # --- the switched model: current direction at every edge, diode freewheel (DCM) ----
    def commanded_edge_s(self, u):
        """D·T, the second commanded edge of a period (the first is at its start)."""
        import jax.numpy as jnp

        Vs = jnp.asarray(self.supply_V)
        u = jnp.clip(jnp.asarray(u), -Vs, Vs)
        D = 0.5 * (1.0 + u / Vs) if self.mode == "bipolar" else jnp.abs(u) / Vs
        return D * jnp.asarray(self.period_s)

    def bipolar_pieces(self, u, sign_a, sign_b):
        """Breakpoints (6,) and motor voltages (5,) of one bipolar period (lecture 6.4.2).

        The output edges that follow the commanded edge at 0 are timed for the current
        direction ``sign_a`` at that instant, those that follow D·T for ``sign_b`` at D·T
        (6.4.5: a leg's delay depends on whether it sources or sinks the current *at its
        edge*). Over [0, D·T) the voltage depends on ``sign_a`` only, so the simulator can
        integrate up to D·T, read the current there and then ask for the rest.
        """
        import jax.numpy as jnp

        T = jnp.asarray(self.period_s)
        Vs = jnp.asarray(self.supply_V)
        e = self._delays()
        DT = self.commanded_edge_s(u)
        D = DT / T
        pa, pb = jnp.asarray(sign_a) >= 0, jnp.asarray(sign_b) >= 0
        # Left leg, commanded high on [0, DT): it sources a positive current.
        la = jnp.where(pa, e["rise_source"], e["rise_sink"])
        lb = DT + jnp.where(pb, e["fall_source"], e["fall_sink"])
        # Right leg, commanded low on [0, DT): it sinks a positive current.
        ra = jnp.where(pa, e["fall_sink"], e["fall_source"])
        rb = DT + jnp.where(pb, e["rise_sink"], e["rise_source"])
        full, none = D >= 1, D <= 0  # saturated: no edges at all in the period
        la, ra = (jnp.where(full, 0.0, jnp.where(none, T, jnp.minimum(a, T))) for a in (la, ra))
        lb = jnp.where(full, T, jnp.where(none, T, jnp.clip(lb, la, T)))
        rb = jnp.where(full, T, jnp.where(none, T, jnp.clip(rb, ra, T)))
        pts = jnp.sort(jnp.stack(jnp.broadcast_arrays(jnp.zeros(()), la, lb, ra, rb, T)))
        mid = 0.5 * (pts[1:] + pts[:-1])
        left_high = (mid >= la) & (mid < lb)
        right_high = ~((mid >= ra) & (mid < rb))
        return pts, Vs * (left_high.astype(mid.dtype) - right_high.astype(mid.dtype))

    def unipolar_pieces(self, u):
        """One unipolar period (lecture 6.4.3) as three pieces: freewheel, on, freewheel.

        Returns (durations (3,), v_on, v_lo, v_hi). On the middle piece the switched leg
        conducts (V_m = ±V_s); on the outer ones its transistors are off and its diodes
        clamp the output (:func:`freewheel`), so V_m ∈ [v_lo, v_hi]. The edges carry the
        delays of a leg that sinks the drive-direction current; if the current runs the
        other way at an edge the leg's diode already holds the output where the switch
        puts it, so that edge changes nothing and the direction at the edge never matters.
        """
        import jax.numpy as jnp

        T = jnp.asarray(self.period_s)
        Vs = jnp.asarray(self.supply_V)
        e = self._delays()
        DT = self.commanded_edge_s(u)
        D = DT / T
        a = jnp.where(D >= 1, 0.0, jnp.where(D > 0, jnp.minimum(e["fall_sink"], T), T))
        b = jnp.where(D >= 1, T, jnp.where(D > 0, jnp.clip(DT + e["rise_sink"], a, T), T))
        fwd = jnp.asarray(u) >= 0
        zero = jnp.zeros_like(Vs)
        return (jnp.stack([a, b - a, T - b]), jnp.where(fwd, Vs, -Vs),
                jnp.where(fwd, zero, -Vs), jnp.where(fwd, Vs, zero))

    def average_voltage(self, u, i_sign):
        """Period average of the switched waveform (the averaged model's motor voltage)."""
        import jax.numpy as jnp  # here, so that validation (check) needs no JAX

        T = jnp.asarray(self.period_s)
        Vs = jnp.asarray(self.supply_V)
        left, right = self.leg_intervals(jnp.asarray(u, float), jnp.asarray(i_sign, float))
        width = lambda leg: sum(b - a for a, b in leg)
        return Vs * (width(left) - width(right)) / T

    def mean_voltage(self, u, current_A, emf_V, resistance_ohm, inductance_H):
        """The averaged model's motor voltage: the period average for the mean current ``current_A``.

        Unlike :meth:`average_voltage` (one current direction for the whole period) it accounts
        for the ripple, from the small-ripple (T ≪ τ_e) triangle of the current:

        - *bipolar*: the current is lowest at the commanded edge at 0 and highest at D·T, with
          half-ripple h = V_s D (1 − D) T / L, so the edges take the directions of i − h and
          i + h (:meth:`bipolar_pieces`); between them the dead-time errors of the two edges
          cancel, where one direction per period gives ∓V_s t_eff / T.
          (h from the on-phase slope (V_s − e_b − R i)/L: V_s D (1 − D) T / L in steady state.)
        - *unipolar*: discontinuous conduction by the averaged DCM model of Sun et al. (IEEE
          Trans. Power Electron. 16(4), 2001): with on time d₁T (the on piece of
          :meth:`unipolar_pieces`) the freewheel lasts d₂T, d₂ = min(2 L i / (d₁ T (V_s − e_b − R i)) − d₁,
          1 − d₁) (the triangle's slopes with the resistive drop at the mean current, which Sun et al.
          neglect: it matters here, where R i is 10 % of V_s − e_b), and V_m = e_b for the rest:
          V̄ = d₁ V_s + (1 − d₁ − d₂) e_b (forwards; mirrored backwards). d₂ = 1 − d₁ is
          continuous conduction. A current against the drive direction flows through the
          other diode for the whole off phase.

        DCM makes the current stiff: d₂ grows with i, an extra resistance
        2 L e_b / (d₁ T (V_s − e_b − R i)) (≈ 20 Ω at d₁ ≈ 0.4, 4 kHz here), so RK4 needs steps
        well below L/R there (the pwm job picks them).

        Without an inductance (``inductance_H`` None, the second-order motor) it is
        :meth:`average_voltage` with the direction of ``current_A``.
        """
        import jax.numpy as jnp

        T = jnp.asarray(self.period_s)
        Vs = jnp.asarray(self.supply_V)
        i = jnp.asarray(current_A)
        if inductance_H is None:
            return self.average_voltage(u, jnp.where(i >= 0, 1.0, -1.0))
        L = jnp.asarray(inductance_H)
        u = jnp.clip(jnp.asarray(u), -Vs, Vs)
        if self.mode == "bipolar":
            D = self.commanded_edge_s(u) / T
            # Half the rise over the on phase, slope (V_s − e_b − R i)/L (2 V_s D(1 − D) T/(2L)
            # in steady state).
            h = jnp.maximum(Vs - emf_V - resistance_ohm * i, 0.0) * D * T / (2.0 * L)
            pts, V = self.bipolar_pieces(u, jnp.where(i - h >= 0, 1.0, -1.0), jnp.where(i + h >= 0, 1.0, -1.0))
            return jnp.sum((pts[1:] - pts[:-1]) * V) / T
        durs, v_on, _, _ = self.unipolar_pieces(u)
        d1 = durs[1] / T
        fwd = u >= 0
        sgn = jnp.where(fwd, 1.0, -1.0)
        i_f, e_f = sgn * i, sgn * jnp.asarray(emf_V)  # in the drive direction
        room = Vs - e_f - resistance_ohm * i_f  # L × the current's slope while on
        ok = (i_f > 0) & (room > 0) & (d1 > 0)
        d2 = jnp.where(ok, 2.0 * L * i_f / jnp.where(ok, d1 * T * room, 1.0) - d1, 1.0 - d1)
        d2 = jnp.clip(d2, 0.0, 1.0 - d1)
        v_fwd = d1 * Vs + (1.0 - d1 - d2) * e_f
        against = self.average_voltage(u, -sgn)  # current against the drive: the other diode
        return jnp.where(i_f >= 0, sgn * v_fwd, against)

    def ideal_average_voltage(self, u):
        """duty·V_s without switching delays: u saturated at ±V_s."""
        import jax.numpy as jnp

        return jnp.clip(u, -self.supply_V, self.supply_V)


def freewheel(current_A, emf_V, v_lo, v_hi, resistance_ohm, inductance_H, duration_s):
    """The freewheel (off) phase of unipolar drive, with discontinuous conduction.

    Lecture 6.4.3: driving forwards, Q1 stays on and Q4 is off, so the right leg floats
    and its diodes clamp it: a positive current (the leg sinks it) flows up through the
    diode of Q3, V_m = 0 = v_lo; a negative one flows through the diode of Q4, V_m = V_s =
    v_hi. Neither lets the current change sign: once it reaches zero the leg floats at
    V_s − e_b, V_m = e_b (the back-EMF K ω) and i stays 0 — discontinuous conduction
    (DCM) — as long as v_lo ≤ e_b ≤ v_hi. Backwards is the mirror image (v_lo = −V_s,
    v_hi = 0).

    Returns (v1, t_zero_s): V_m until the current reaches zero at t_zero (≤ duration),
    DCM after. t_zero is the first-order RL solution at constant back-EMF,
    i(t) = i_∞ + (i₀ − i_∞) e^{−t R/L}, i_∞ = (v1 − e_b)/R, so t_zero = (L/R) ln((i₀ − i_∞)/(−i_∞));
    the speed changes by a fraction T/τ_m of its deviation over a period, which the
    simulator absorbs by setting i = 0 at t_zero. With i₀ = 0 and e_b in range, t_zero = 0
    (DCM throughout); with e_b out of range the current leaves zero the way the diode lets it.
    """
    import jax.numpy as jnp

    i = jnp.asarray(current_A)
    v1 = jnp.where(i > 0, v_lo, jnp.where(i < 0, v_hi, jnp.where(emf_V < v_lo, v_lo, v_hi)))
    i_inf = (v1 - emf_V) / resistance_ohm
    crosses = i * i_inf < 0
    safe = jnp.where(crosses, -i_inf, 1.0)
    ratio = jnp.where(crosses, (i - i_inf) / safe, 1.0)
    t_zero = jnp.where(crosses, (inductance_H / resistance_ohm) * jnp.log(jnp.maximum(ratio, 1.0)), duration_s)
    floating = (i == 0) & (emf_V >= v_lo) & (emf_V <= v_hi)
    t_zero = jnp.where(floating, 0.0, jnp.clip(t_zero, 0.0, duration_s))
    return v1, t_zero
