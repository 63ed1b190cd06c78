"""The paper's sliding-mode laws: Theorem 3 (3.15) for the dead-zone actuator, Theorem 4 (4.4)-(4.5)
for the backlash, with the engagement-point interval observer that makes (4.5) computable
(docs/design.md section 3).

The law is split in two, so that the Monte Carlo and the certificate share one implementation:

- ``law_gains(box, design, law)``: the bounds (3.12)-(3.14) over a box Q x P and the gains K_r, K_l of
  (3.15)/(4.4). Built from natural inclusions, so a smaller box gives gains inside the gains of a
  larger one (inclusion isotonicity; the certificate evaluates them on an inner and an outer box).
- ``law_v(s_min, s_max, gains, state, design, law)``: the switching rule and, for the backlash, theta of
  (4.5) and the observer update.

Each takes the ``Design`` (what a controller may know) and the ``law`` (Theorem3 or Theorem4: its
own theta, theta_rule and gain). Only the sensor outputs y, the nominal values and the
uncertainty bounds enter: never the true plant.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Protocol

import jax.numpy as jnp

from ._actuators import Actuator
from ._bounds import directed, plant_bounds
from ._measurement import Sensors, sliding_bounds
from ._plant import Plant


@dataclasses.dataclass(frozen=True)
class Design:
    """What a controller may know (the design): the plant's model and parameter sets, the
    actuator's and the sensors' sets, the surface c (2.5) and eta. A Scenario is one (it adds x0,
    the controller and a name); the true parameters of a draw are never in it."""

    plant: Plant
    actuator: Actuator  # its fields are its uncertain parameters (sj.DeadZone, sj.Backlash, a user's own)
    sensors: Sensors  # the sensor dead zones (2.2): exact slopes, uncertain breakpoints
    c: tuple  # sliding surface (2.5)
    eta: float


class Law(Protocol):
    """What the laws read of the paper's controller (Theorem3, Theorem4): its own settings."""

    theta: tuple  # (theta1, theta2), or the minimum of (4.5)
    theta_rule: str  # "constant" or "adaptive" (4.5)
    gain: str  # "derived" or "as_printed" (4.4b)


class EngagementInterval(NamedTuple):
    """``[wlo, whi]``, an interval that contains the backlash's right engagement point w = u/nu + c_r."""

    wlo: jnp.ndarray
    whi: jnp.ndarray


class Gains(NamedTuple):
    """What ``law_gains`` computes from a box: the gains K_r, K_l of both branches."""

    K_r: jnp.ndarray
    K_l: jnp.ndarray


def measured_box(sc: Design, y):
    """The box Q (3.6) of the states consistent with y, from the KNOWN sensor data: ``(lo, hi)``."""
    return sc.sensors.box(y)


def plant_set_arrays(sc: Design, dtype):
    """``(p_lo, p_hi)``: the box P of the plant parameters, in the order of ``plant.params``."""
    p_lo, p_hi = sc.plant.param_box()
    return jnp.asarray(p_lo, dtype), jnp.asarray(p_hi, dtype)


def allowances(sc: Design, law: Law) -> tuple[float, float, float, float]:
    """``(A_r, A_l, D_r, D_l)``: K = (eta + rho_M + g_M A) / (g_m D) for each branch, the
    actuator's own terms (``Actuator.allowances``: (3.15) for the dead zone, (4.4) for the
    backlash); Theorem 4's ``gain="as_printed"`` takes A_l as printed in (4.4b) instead."""
    A_r, A_l, D_r, D_l = sc.actuator.allowances(sc.c[-1])
    if law.gain == "as_printed":
        A_l = sc.actuator.printed_left_allowance(sc.c[-1])
    return A_r, A_l, D_r, D_l


def law_gains(box, sc: Design, law: Law, rounding: str | None = None) -> Gains:
    """K_r and K_l of (3.15)/(4.4) over the box ``box = (lo, hi)`` (each shape (n,)) and P.

    Undefined (NaN, reported as a failed draw) where g_m <= 0: Assumption 2.1 fails on the box.
    ``rounding`` "outward" / "inward" gives gains at least / at most the real-arithmetic ones
    (the certificate's upper and lower gains, docs/design.md section 8); None rounds to nearest.
    """
    lo, hi = box
    p_lo, p_hi = plant_set_arrays(sc, jnp.result_type(lo))
    b = plant_bounds(sc.plant, lo, hi, sc.c, p_lo, p_hi, rounding)  # (3.12)-(3.14)
    A_r, A_l, D_r, D_l = allowances(sc, law)
    g_m = jnp.where(b.g_m > 0, b.g_m, jnp.nan)
    up = lambda x: directed(x, rounding, up=True)
    down = lambda x: directed(x, rounding, up=False)
    K_r = up(up(up(sc.eta + b.rho_M) + up(b.g_M * A_r)) / down(g_m * D_r))
    K_l = up(up(up(sc.eta + b.rho_M) + up(b.g_M * A_l)) / down(g_m * D_l))
    return Gains(K_r, K_l)


def law_v(s_min, s_max, gains: Gains, state, sc: Design, law: Law):
    """The switching rule of (3.15)/(4.4): ``(v, new state)``.

    v = theta1 K_r if s_max < 0, -theta2 K_l if s_min > 0, 0 otherwise. For the backlash with the
    adaptive rule (4.5), theta1 = max(theta1_min, v_r^max / K_r) with v_r^max = whi and
    theta2 = max(theta2_min, -v_l^min / K_l) with v_l^min = wlo - d_max, so v reaches the
    engagement point; the observer then takes the command in. ``state`` is an
    :class:`EngagementInterval` for an actuator with memory (the backlash) and ``()`` otherwise.
    """
    K_r, K_l = gains.K_r, gains.K_l
    theta1, theta2 = law.theta
    observed = sc.actuator.memory  # the backlash: Theorem 4 observes its engagement point
    if observed:
        d_min, d_max = sc.actuator.gap()
        if law.theta_rule == "adaptive":
            theta1 = jnp.maximum(theta1, state.whi / K_r)
            theta2 = jnp.maximum(theta2, -(state.wlo - d_max) / K_l)
    v = jnp.where(s_max < 0, theta1 * K_r, jnp.where(s_min > 0, -theta2 * K_l, jnp.zeros_like(K_r)))
    if observed:
        state = observe_engagement(state, v, d_min, d_max)
    return v, state


def observe_engagement(state: EngagementInterval, v, d_min: float, d_max: float) -> EngagementInterval:
    """Interval observer of the right engagement point w = u/nu + c_r after the command v.

    The sampled backlash gives w_{k+1} = clip(w_k, v_k, v_k + d) with the gap d = c_r - c_l; clip is
    non-decreasing in w and in d, so [wlo, whi] maps to [clip(wlo, v, v + d_min), clip(whi, v, v + d_max)].
    """
    return EngagementInterval(jnp.clip(state.wlo, v, v + d_min), jnp.clip(state.whi, v, v + d_max))


def init_engagement(sc: Design, dtype) -> EngagementInterval:
    """w_0 = u_0/nu + c_r = c_r in [c_r^min, c_r^max] (the backlash starts at u = 0)."""
    lo, hi = sc.actuator.engagement()
    return EngagementInterval(jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))


def paper_step(state, y, sc: Design, law: Law):
    """One sample of the law of Theorem 3 or 4: ``(v, new state)`` from the sensor outputs y (n,)."""
    box = measured_box(sc, y)
    s_min, s_max, _, _ = sliding_bounds(*box, sc.c)  # (3.9)-(3.11)
    return law_v(s_min, s_max, law_gains(box, sc, law), state, sc, law)
