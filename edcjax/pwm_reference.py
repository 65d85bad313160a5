"""Independent reference for the switched H-bridge: exact switching instants and the analytic ripple.

Shares no code with :mod:`edcjax.drive` or :mod:`edcjax.timedriven` (numpy and scipy only), and
models the bridge the other way round: at the level of the four switches and their
freewheel diodes (lecture 6.4.1–6.4.3), not of the legs' output edges.

- :func:`simulate_bridge`: the H-bridge and the third-order DC motor (eq. 1 with the armature
  inductance L) for a voltage command held per sample, integrated with ``scipy.integrate.solve_ivp``
  from one switch transition to the next. Every switch changes state at its commanded instant plus
  its own delay (the TLE 6209 turn-on/-off delay plus half the ramp it causes, lecture 6.4.5);
  a leg whose two switches are both off is clamped by a diode chosen by the sign of the current
  *at every instant* (a terminal ``solve_ivp`` event at i = 0), and where no diode can conduct the
  current stays zero and V_m equals the back-EMF (discontinuous conduction, DCM) until a switch
  changes or the back-EMF leaves the range the floating legs allow (further events).
- :func:`steady_ripple`: the periodic steady state for a constant duty cycle at constant speed
  (constant back-EMF): closed-form first-order RL pieces, i(t) = i_∞ + (i₀ − i_∞) e^{−t/τ_e},
  in continuous conduction and, for unipolar drive, in DCM.

Sign convention: i > 0 flows out of the left leg (Q1 high, Q2 low) through the motor into the
right leg (Q3 high, Q4 low), V_m = V_left − V_right.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["simulate_bridge", "steady_ripple", "switch_delays"]

_SWITCHES = ("Q1", "Q2", "Q3", "Q4")  # left high, left low, right high, right low


def switch_delays(times: dict | None, dead_time_s: float = 0.0, unipolar: bool = False) -> dict:
    """Delay from a commanded switch transition to the midpoint of the output ramp it causes [s].

    ``times`` holds the eight datasheet times of the lecture's TLE 6209 table (t_don_high_s, …,
    t_fall_low_s), or ``None`` for ideal switches. A high-side switch turning on raises the output
    (rise time of the high side), turning off lets it fall (fall time of the high side); likewise
    for the low side. The inserted dead time delays every turn-on; unipolar drive inserts none.
    """
    t = {} if times is None else times
    g = lambda k: float(t.get(k, 0.0))  # noqa: E731
    dead = 0.0 if unipolar else float(dead_time_s)
    return {
        ("high", True): g("t_don_high_s") + 0.5 * g("t_rise_high_s") + dead,
        ("high", False): g("t_doff_high_s") + 0.5 * g("t_fall_high_s"),
        ("low", True): g("t_don_low_s") + 0.5 * g("t_fall_low_s") + dead,
        ("low", False): g("t_doff_low_s") + 0.5 * g("t_rise_low_s"),
    }


def _commands(u_per_period, supply_V, period_s, mode):
    """Commanded switch transitions (t, switch, on) for an edge-aligned PWM, one u per period."""
    cmds = []
    for j, u in enumerate(u_per_period):
        t0 = j * period_s
        u = min(max(float(u), -supply_V), supply_V)
        if mode == "bipolar":
            D = 0.5 * (1.0 + u / supply_V)
            a_on, b_on = ("Q1", "Q4"), ("Q2", "Q3")  # phase a: +V_s, phase b: −V_s
            if D > 0:
                cmds += [(t0, s, False) for s in b_on] + [(t0, s, True) for s in a_on]
                if D < 1:
                    cmds += [(t0 + D * period_s, s, False) for s in a_on]
                    cmds += [(t0 + D * period_s, s, True) for s in b_on]
            else:
                cmds += [(t0, s, False) for s in a_on] + [(t0, s, True) for s in b_on]
        else:
            D = abs(u) / supply_V
            fixed, switched = ("Q1", "Q4") if u >= 0 else ("Q3", "Q2")
            others = [s for s in _SWITCHES if s not in (fixed, switched)]
            cmds += [(t0, s, False) for s in others] + [(t0, fixed, True)]
            if D > 0:
                cmds.append((t0, switched, True))
                if D < 1:
                    cmds.append((t0 + D * period_s, switched, False))
            else:
                cmds.append((t0, switched, False))
    return cmds


def _transitions(cmds, delays):
    """Actual switch transitions (t, switch, on), sorted, skipping commands that change nothing."""
    state = dict.fromkeys(_SWITCHES, False)
    out = []
    for t, s, on in cmds:  # in command order per switch
        if state[s] == on:
            continue
        state[s] = on
        side = "high" if s in ("Q1", "Q3") else "low"
        out.append((t + delays[(side, on)], s, on))
    out.sort(key=lambda e: e[0])
    return out


def _leg(high_on, low_on, i_out, supply_V):
    """(lowest, highest) output voltage of a leg for the current i_out out of its output.

    A conducting switch fixes the output; with both off the diodes clamp it (sourcing: the low
    diode, 0; sinking: the high diode, V_s) and at zero current it floats in [0, V_s]. Both on
    (the short overlap of a turn-on that is faster than the other switch's turn-off) counts as the
    switch that carries the current's direction: high for a sourcing current, low for a sinking one.
    """
    if high_on and not low_on:
        return supply_V, supply_V
    if low_on and not high_on:
        return 0.0, 0.0
    if i_out > 0:
        return (supply_V, supply_V) if high_on else (0.0, 0.0)
    if i_out < 0:
        return (0.0, 0.0) if low_on else (supply_V, supply_V)
    return 0.0, supply_V


def simulate_bridge(*, u_per_sample_V, sample_period_s, f_pwm_Hz, supply_V, mode, resistance_ohm,
                    inductance_H, torque_constant_Nm_per_A, inertia_kgm2, damping_Nms_per_rad,
                    load_Nm=0.0, initial_speed_rad_s, initial_current_A, switch_times=None,
                    dead_time_s=0.0, rtol=1e-10):
    """The H-bridge and third-order motor for a voltage command held per sample (module docstring).

    Args:
        u_per_sample_V: the commanded voltage of each sample (every PWM period of sample k uses u_k).
        switch_times: the eight datasheet times (dict) or ``None`` for ideal switches.
        load_Nm: a constant load torque (opposing positive speed).

    Returns:
        dict of numpy arrays: ``t_s``, ``theta_rad``, ``omega_rad_s``, ``current_A`` at the sample
        ends (index 0 = t = 0), ``ripple_A`` (largest peak-to-peak current within a PWM period, per
        sample), ``dcm_fraction`` (share of each sample spent at zero current with a floating leg),
        ``mean_current_A`` (per sample: with the speed constant, e_b + R·i_mean is the average V_m).
    """
    R, L, K, J, B = (float(x) for x in (resistance_ohm, inductance_H, torque_constant_Nm_per_A,
                                          inertia_kgm2, damping_Nms_per_rad))
    Vs, Ts = float(supply_V), float(sample_period_s)
    Tp = 1.0 / float(f_pwm_Hz)
    per = int(round(Ts / Tp))
    if abs(per * Tp - Ts) > 1e-9 * Ts or per < 1:
        raise ValueError("simulate_bridge needs a whole number of PWM periods per sample")
    u = np.asarray(u_per_sample_V, float)
    n = len(u)
    delays = switch_delays(switch_times, dead_time_s, unipolar=mode == "unipolar")
    trans = _transitions(_commands(np.repeat(u, per), Vs, Tp, mode), delays)
    sw = dict.fromkeys(_SWITCHES, False)
    y = np.array([0.0, float(initial_speed_rad_s), float(initial_current_A), 0.0])  # θ, ω, i, ∫i dt
    samples = [y.copy()]
    ripple = np.zeros(n)
    dcm_time = np.zeros(n)
    opts = dict(method="DOP853", rtol=rtol, atol=1e-12)

    def voltage_range(i_sign):
        lo_l, hi_l = _leg(sw["Q1"], sw["Q2"], i_sign, Vs)
        lo_r, hi_r = _leg(sw["Q3"], sw["Q4"], -i_sign, Vs)  # the right leg's output current is −i
        return lo_l - hi_r, hi_l - lo_r

    def advance(t, t_stop, k):
        """Integrate y from t to t_stop with the switches fixed; returns the current extremes."""
        nonlocal y
        lo = hi = y[2]
        while t < t_stop - 1e-15:
            emf = K * y[1]
            if y[2] == 0.0:
                vmin, vmax = voltage_range(0.0)
                if vmin < vmax and vmin <= emf <= vmax:
                    # DCM: a leg floats, i = 0 and V_m = e_b while the range allows it.
                    ev = [lambda _t, z, v=vmin: K * z[1] - v, lambda _t, z, v=vmax: v - K * z[1]]
                    for e in ev:
                        e.terminal, e.direction = True, -1
                    sol = solve_ivp(lambda _t, z: [z[1], (-B * z[1] - load_Nm) / J, 0.0, 0.0],
                                    (t, t_stop), y, events=ev, **opts)
                    dcm_time[k] += sol.t[-1] - t
                    t, y = sol.t[-1], sol.y[:, -1].copy()
                    lo, hi = min(lo, 0.0), max(hi, 0.0)
                    y[2] = 0.0
                    if sol.status == 1:  # e_b left the range: the current leaves zero that way
                        y[2] = math.copysign(1e-300, vmin - K * y[1])
                    continue
                direction = 1.0 if emf < vmin else -1.0
            else:
                direction = 1.0 if y[2] > 0 else -1.0
            vm = voltage_range(direction)[0]  # a definite current direction fixes both legs
            clamped = voltage_range(-direction) != voltage_range(direction)

            def rhs(_t, z, vm=vm):
                return [z[1], (K * z[2] - B * z[1] - load_Nm) / J, (vm - R * z[2] - K * z[1]) / L, z[2]]

            def zero(_t, z):
                return z[2]

            zero.terminal, zero.direction = True, -direction
            sol = solve_ivp(rhs, (t, t_stop), y, events=[zero] if clamped else None, **opts)
            lo, hi = min(lo, float(sol.y[2].min())), max(hi, float(sol.y[2].max()))
            t, y = sol.t[-1], sol.y[:, -1].copy()
            if clamped and sol.status == 1:
                y[2] = 0.0  # the current reached zero: the next pass decides DCM or reversal
                lo, hi = min(lo, 0.0), max(hi, 0.0)
        return lo, hi

    ti = 0
    for j in range(n * per):
        t0, t1 = j * Tp, (j + 1) * Tp
        k = j // per
        lo = hi = y[2]
        t = t0
        while True:
            while ti < len(trans) and trans[ti][0] <= t + 1e-15:
                sw[trans[ti][1]] = trans[ti][2]
                ti += 1
            t_next = min(trans[ti][0] if ti < len(trans) else t1, t1)
            a, b = advance(t, t_next, k)
            lo, hi = min(lo, a), max(hi, b)
            t = t_next
            if t >= t1:
                break
        ripple[k] = max(ripple[k], hi - lo)
        if (j + 1) % per == 0:
            samples.append(y.copy())
    s = np.array(samples)
    return {"t_s": np.arange(n + 1) * Ts, "theta_rad": s[:, 0], "omega_rad_s": s[:, 1],
            "current_A": s[:, 2], "ripple_A": ripple, "dcm_fraction": dcm_time / Ts,
            "mean_current_A": np.diff(s[:, 3]) / Ts}


def _segment(i_start, v, emf, R, tau, dur):
    """End current and ∫ i dt of a first-order RL piece at constant V and back-EMF."""
    i_inf = (v - emf) / R
    a = math.exp(-dur / tau)
    return i_inf + (i_start - i_inf) * a, i_inf * dur + (i_start - i_inf) * tau * (1.0 - a)


def steady_ripple(mode, u_V, *, supply_V, f_pwm_Hz, resistance_ohm, inductance_H, emf_V):
    """Periodic steady state of the ideal bridge for a constant duty at constant back-EMF.

    Returns a dict: ``ripple_A`` (peak-to-peak), ``i_min_A``, ``i_max_A``, ``i_mean_A``,
    ``v_mean_V`` (the period average of V_m), ``dcm`` (the current stops at zero: unipolar only;
    bipolar drive always conducts). Unipolar DCM needs the back-EMF between the freewheel clamps
    (0 < e_b < V_s forwards, −V_s < e_b < 0 backwards).
    """
    R, L, Vs = float(resistance_ohm), float(inductance_H), float(supply_V)
    tau, T = L / R, 1.0 / float(f_pwm_Hz)
    u = min(max(float(u_V), -Vs), Vs)
    if mode == "unipolar" and u < 0:  # the mirror image
        r = steady_ripple(mode, -u, supply_V=Vs, f_pwm_Hz=f_pwm_Hz, resistance_ohm=R,
                          inductance_H=L, emf_V=-emf_V)
        return {**r, "i_min_A": -r["i_max_A"], "i_max_A": -r["i_min_A"], "i_mean_A": -r["i_mean_A"],
                "v_mean_V": -r["v_mean_V"]}
    if mode == "bipolar":
        D = 0.5 * (1.0 + u / Vs)
        v1, v2 = Vs, -Vs
    else:
        D = u / Vs
        v1, v2 = Vs, 0.0
    t1, t2 = D * T, (1.0 - D) * T
    i1_inf, i2_inf = (v1 - emf_V) / R, (v2 - emf_V) / R
    a1, a2 = math.exp(-t1 / tau), math.exp(-t2 / tau)
    # i0 = i(0) = i(T): i1 = i1∞ + (i0 − i1∞) a1,  i0 = i2∞ + (i1 − i2∞) a2.
    i0 = (i2_inf * (1.0 - a2) + a2 * i1_inf * (1.0 - a1)) / (1.0 - a1 * a2)
    dcm = mode == "unipolar" and i0 < 0.0
    if not dcm:
        i1, q1 = _segment(i0, v1, emf_V, R, tau, t1)
        _, q2 = _segment(i1, v2, emf_V, R, tau, t2)
        lo, hi = min(i0, i1), max(i0, i1)
        return {"ripple_A": hi - lo, "i_min_A": lo, "i_max_A": hi, "i_mean_A": (q1 + q2) / T,
                "v_mean_V": (v1 * t1 + v2 * t2) / T, "dcm": False}
    if not 0.0 < emf_V < Vs:
        raise ValueError(f"steady_ripple: unipolar DCM needs 0 < e_b < V_s, got e_b = {emf_V:g} V")
    i1, q1 = _segment(0.0, v1, emf_V, R, tau, t1)
    t_zero = tau * math.log((i1 - i2_inf) / (-i2_inf))  # freewheel current reaches zero
    _, q2 = _segment(i1, v2, emf_V, R, tau, t_zero)
    return {"ripple_A": i1, "i_min_A": 0.0, "i_max_A": i1, "i_mean_A": (q1 + q2) / T,
            "v_mean_V": (v1 * t1 + v2 * t_zero + emf_V * (t2 - t_zero)) / T, "dcm": True}
