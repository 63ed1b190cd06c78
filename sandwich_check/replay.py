"""A margin's counterexample replayed in float64 with the checker's own loop: the sensors' dead
zones (2.2), the controller's box Q(y) (3.6, ``Claim.x_end``) and its bounds s_min, s_max (3.9),
the law of Theorem 3 (3.15) or Theorem 4 (4.4) (theta constant or raised by the engagement
observer of (4.5)), the actuator's dead zone (2.3) or sampled backlash (2.4) from u = 0, and RK4
with substeps over each period of the plant (2.1). Check 6 of ``sandwich_check``."""

from __future__ import annotations

import math

import numpy as np

from .arith import OUT
from .model import CannotCheck, Claim, Failed

EXCESS = 1e-6  # a counterexample leaves the band by more than this, relative


def _phi(x, m_r, m_l, b_r, b_l):
    return np.where(x > b_r, m_r * (x - b_r), np.where(x < -b_l, m_l * (x + b_l), 0.0))


def replay(claim: Claim, margin: dict) -> str:
    """Where the counterexample leaves the band, in words; ``Failed`` if it does not or if its
    parameters or x0 are outside the claim's sets at its knob value."""
    cex, knob = margin["counterexample"], margin["knob"]
    value, dt = float(margin["upper"]), float(cex["dt"])  # the smallest knob value falsified: this one
    if claim.inputs["spreads"]:
        raise CannotCheck("the replay of a counterexample beside a certificate with sets scaled apart (spreads)")
    if knob == "spread":
        spread = value
        if not dt == claim.dt:
            raise Failed(f"the counterexample's dt {dt!r} is not the certificate's {claim.dt!r} (check 6)")
        if not value > float(claim.inputs["spread"]):
            raise Failed(f"the counterexample at spread {value!r} lies inside the certified spread {claim.inputs['spread']!r} (check 6)")
    elif knob == "dt":
        spread = 1.0
        if not math.isclose(dt, value, rel_tol=1e-12):
            raise Failed(f"the counterexample's dt {dt!r} is not its knob value {value!r} (check 6)")
        if not (value > claim.dt and float(claim.inputs["spread"]) == 1.0):
            raise Failed(f"the counterexample at dt {value!r} lies inside the certified period {claim.dt!r} (check 6)")
    else:
        raise CannotCheck(f"the knob {knob!r}: the replay knows the spread and the period dt")
    p = {k: float(v) for k, v in cex["params"].items()}
    for name in claim.design:
        nom, rad = claim.nominal[name], claim.radius[name]
        flat = [name] if np.ndim(nom) == 0 else [f"{name}{i + 1}" for i in range(np.size(nom))]
        for i, n in enumerate(flat):
            a, b = np.atleast_1d(nom)[i], np.atleast_1d(rad)[i] * spread
            if not abs(p[n] - a) <= b * (1 + 1e-12):
                raise Failed(
                    f"the counterexample's {n} = {p[n]!r} lies outside its set [{a - b!r}, {a + b!r}] at {knob} {value:g} (check 6)"
                )
    b_r, b_l = np.array([p["b_r1"], p["b_r2"]]), np.array([p["b_l1"], p["b_l2"]])
    c = np.asarray(claim.c)
    t1, t2 = claim.theta
    backlash = claim.inputs["actuator"] == "backlash"
    if backlash:  # the gap d = c_r - c_l of the design sets, for the observer of (4.5)
        (cr_lo, cr_hi), (cl_lo, cl_hi) = claim.design["c_r"], claim.design["c_l"]
        d_min, d_max = float(cr_lo - cl_hi), float(cr_hi - cl_lo)

    def law(x, w):
        """(v, the observer's [wlo, whi] after it, eps(y) = s_max - s_min) at the state x."""
        y = _phi(x, claim.m_r, claim.m_l, b_r, b_l)
        cls = np.sign(y)
        lo = np.array([claim.x_end(y[ch : ch + 1], cls[ch : ch + 1], 0, OUT, ch)[0] for ch in (0, 1)])  # Q(y) (3.6)
        hi = np.array([claim.x_end(y[ch : ch + 1], cls[ch : ch + 1], 1, OUT, ch)[0] for ch in (0, 1)])
        s_min, s_max = c @ lo, c @ hi
        K_r, K_l = (float(K[0]) for K in claim.gains(lo[None, :], hi[None, :], OUT))
        th1, th2 = (max(t1, w[1] / K_r), max(t2, -(w[0] - d_max) / K_l)) if claim.adaptive else (t1, t2)
        v = th1 * K_r if s_max < 0 else (-th2 * K_l if s_min > 0 else 0.0)
        if backlash:
            w = (min(max(w[0], v), v + d_min), min(max(w[1], v), v + d_max))
        return v, w, s_max - s_min

    def actuate(v, u_prev):
        if backlash:  # (2.4): the play operator
            return min(max(u_prev, p["nu"] * (v - p["c_r"])), p["nu"] * (v - p["c_l"]))
        return p["mu_r"] * (v - p["beta_r"]) if v >= p["beta_r"] else (p["mu_l"] * (v + p["beta_l"]) if v <= -p["beta_l"] else 0.0)

    def f(x, u):
        return np.array([x[1], claim.plant.x2_rate(x, p, u)])

    x = np.asarray(cex["x0"], float)
    n_sub, band = int(cex["substeps"]), claim.band
    steps = int(round(float(cex.get("t_final", (cex["sample"] + 1) * dt)) / dt))
    w = tuple(float(v) for v in claim.design["c_r"]) if backlash else None  # w_0 in [c_r^min, c_r^max]
    u, eps = 0.0, law(x, w)[2]
    if not (abs(float(c @ x)) <= eps and abs(x[0]) <= claim.b1):
        raise Failed(f"the counterexample's x0 = {list(x)} is not in X0 (|s(x0)| <= eps(y(x0)), |x1| <= {claim.b1:.6g}) (check 6)")
    for k in range(steps + 1):
        v, w, _ = law(x, w)
        u = actuate(v, u)
        s = float(c @ x)
        if abs(s) > band * (1 + EXCESS):
            return f"the counterexample leaves the band at sample {k} (|s| = {abs(s):.6g} > {band:.6g}; recorded: sample {cex['sample']})"
        h = dt / n_sub
        for _ in range(n_sub):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    raise Failed(f"the counterexample does not leave the band within {steps} samples in the checker's replay (check 6)")
