"""The sliding-mode laws: Theorem 3 (3.15) for the dead-zone actuator, Theorem 4 (4.4)-(4.5) for
the backlash, with the engagement-point interval observer that makes (4.5) computable.

A law is a pure function ``(controller state, y, scenario) -> (v, new controller state)``: it sees
only the sensor outputs y, the nominal values and the uncertainty bounds, never the true plant.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._bounds import Bounds, plant_bounds
from ._measurement import sliding_bounds, state_box
from ._scenario import Scenario


class ControllerState(NamedTuple):
    """Interval ``[wlo, whi]`` that contains the backlash's right engagement point w = u/nu + c_r.

    Unused (carried unchanged) by the dead-zone law.
    """

    wlo: jnp.ndarray
    whi: jnp.ndarray


class LawInfo(NamedTuple):
    """What the law computed on the way to v (for the analyser)."""

    s_min: jnp.ndarray
    s_max: jnp.ndarray
    eps1: jnp.ndarray
    eps2: jnp.ndarray
    bounds: Bounds


def init_controller(sc: Scenario, dtype=jnp.float32) -> ControllerState:
    """w_0 = u_0/nu + c_r = c_r in [c_r^min, c_r^max] (the backlash starts at u = 0)."""
    if sc.actuator == "backlash":
        c_r = sc.act["c_r"]
        return ControllerState(jnp.asarray(c_r.lo, dtype), jnp.asarray(c_r.hi, dtype))
    return ControllerState(jnp.zeros((), dtype), jnp.zeros((), dtype))


def box_of(sc: Scenario, y):
    """The box Q (3.6) of the states consistent with y, from the KNOWN sensor data."""
    arr = lambda v: jnp.asarray(v, dtype=jnp.result_type(y))
    return state_box(y, arr(sc.m_r), arr(sc.m_l), arr(sc.b_r.nominal), arr(sc.b_l.nominal), arr(sc.b_r.radius), arr(sc.b_l.radius))


def _plant_set_arrays(sc: Scenario, dtype):
    sets = sc.plant.param_sets.values()
    return jnp.asarray([float(u.lo) for u in sets], dtype), jnp.asarray([float(u.hi) for u in sets], dtype)


def allowances(sc: Scenario) -> tuple[float, float, float, float]:
    """``(A_r, A_l, D_r, D_l)``: K = (eta + rho_M + g_M A) / (g_m D) for each branch.

    Dead zone (3.15): A = c_n mu^max beta^max, D = c_n mu^min. Backlash (4.4): A_r = c_n nu^max
    |c_r|^max; A_l = c_n nu^max |c_l|^max (derived from the reaching condition on the left line,
    DESIGN.md section 3) or c_n nu^max (c^_l + rho_cl) as printed in (4.4b); D = c_n nu^min.
    |c_r|^max equals the printed c^_r + rho_cr whenever c^_r > 0 (Section 5); for a c_r that may
    be negative it is the value that keeps the reaching condition, as |c_l|^max does on the left.
    """
    a, c_n = sc.act, sc.c[-1]
    if sc.actuator == "deadzone":
        A_r = c_n * float(a["mu_r"].hi) * float(a["beta_r"].hi)
        A_l = c_n * float(a["mu_l"].hi) * float(a["beta_l"].hi)
        return A_r, A_l, c_n * float(a["mu_r"].lo), c_n * float(a["mu_l"].lo)
    nu_max, nu_min = float(a["nu"].hi), float(a["nu"].lo)
    A_r = c_n * nu_max * float(a["c_r"].abs_max)
    if sc.gain == "derived":
        A_l = c_n * nu_max * float(a["c_l"].abs_max)
    else:  # as printed in (4.4b): (c^_l + rho_cl), too small for a negative c^_l
        A_l = c_n * nu_max * (a["c_l"].nominal + float(a["c_l"].radius))
    return A_r, A_l, c_n * nu_min, c_n * nu_min


def backlash_gap(sc: Scenario) -> tuple[float, float]:
    """``(d_min, d_max)`` of the backlash gap d = c_r - c_l over the sets."""
    a = sc.act
    return float(a["c_r"].lo - a["c_l"].hi), float(a["c_r"].hi - a["c_l"].lo)


def law_step(state: ControllerState, y, sc: Scenario):
    """One control sample: ``(v, new state, LawInfo)`` from the sensor outputs y (shape (n,)).

    ``sc.controller`` selects the paper's law (Theorem 3 or 4) or a baseline; the band of Lemma 2
    is computed for every controller, since the analyser measures all of them against it.
    """
    lo, hi = box_of(sc, y)
    s_min, s_max, eps1, eps2 = sliding_bounds(lo, hi, sc.c)  # (3.9)-(3.11)
    if sc.controller == "pd":
        return pd_baseline(y, sc), state, LawInfo(s_min, s_max, eps1, eps2, None)
    p_lo, p_hi = _plant_set_arrays(sc, jnp.result_type(y))
    if sc.controller == "naive_smc":
        b = plant_bounds(sc.plant, y, y, sc.c, p_lo, p_hi)  # treats y as the state: Q = {y}
        return naive_smc_baseline(y, b, sc), state, LawInfo(s_min, s_max, eps1, eps2, b)
    b = plant_bounds(sc.plant, lo, hi, sc.c, p_lo, p_hi)  # (3.12)-(3.14)
    A_r, A_l, D_r, D_l = allowances(sc)
    # The fractions of (3.15)/(4.4); undefined (NaN, reported as a failed draw) if g_m <= 0.
    g_m = jnp.where(b.g_m > 0, b.g_m, jnp.nan)
    K_r = (sc.eta + b.rho_M + b.g_M * A_r) / (g_m * D_r)
    K_l = (sc.eta + b.rho_M + b.g_M * A_l) / (g_m * D_l)
    theta1, theta2 = sc.theta
    if sc.actuator == "backlash":
        d_min, d_max = backlash_gap(sc)
        if sc.theta_rule == "adaptive":
            # (4.5) with v_r^max = whi and v_l^min = wlo - d_max: v reaches the engagement point.
            theta1 = jnp.maximum(theta1, state.whi / K_r)
            theta2 = jnp.maximum(theta2, -(state.wlo - d_max) / K_l)
    v = jnp.where(s_max < 0, theta1 * K_r, jnp.where(s_min > 0, -theta2 * K_l, jnp.zeros_like(K_r)))
    if sc.actuator == "backlash":
        state = observe_engagement(state, v, d_min, d_max)
    return v, state, LawInfo(s_min, s_max, eps1, eps2, b)


def pd_baseline(y, sc: Scenario):
    """The PD loop the paper's introduction argues against: v = -sum_i k_i y_i (y taken as x)."""
    return -sum(k * y[i] for i, k in enumerate(sc.baseline_gains))


def naive_smc_baseline(y, b: Bounds, sc: Scenario):
    """A textbook sliding-mode law that ignores the nonlinearities: y is taken as the state, and
    the gain has no dead-zone or backlash allowance: v = -K sign(c.y) with
    K = (eta + rho_M) / (c_n g_m) evaluated at x = y."""
    s_hat = sum(c_i * y[i] for i, c_i in enumerate(sc.c))
    K = (sc.eta + b.rho_M) / (sc.c[-1] * b.g_m)
    return -K * jnp.sign(s_hat)


def observe_engagement(state: ControllerState, v, d_min: float, d_max: float) -> ControllerState:
    """Interval observer of the right engagement point w = u/nu + c_r after the command v.

    The sampled backlash gives w_{k+1} = clip(w_k, v_k, v_k + d) with the gap d = c_r - c_l; clip is
    non-decreasing in w and in d, so [wlo, whi] maps to [clip(wlo, v, v + d_min), clip(whi, v, v + d_max)].
    """
    return ControllerState(jnp.clip(state.wlo, v, v + d_min), jnp.clip(state.whi, v, v + d_max))


def control_law(state: ControllerState, y, sc: Scenario):
    """The law of Theorem 3 or 4 for ``sc``: ``(v, new controller state)`` from y."""
    v, state, _ = law_step(state, y, sc)
    return v, state

