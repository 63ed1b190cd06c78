"""A minimal hand-written JAX kernel of the Section 5 backlash loop: bench.py's reference row.

The same plant (the one-link robot), sensor dead zones, sampled backlash and switching law as the
engine, written straight on batched arrays: the gains come from a hand-written bound (|sin|, |cos|
<= 1, so no interval arithmetic), theta is constant (no engagement observer) and one metric is
carried (max |s| over the run). It is what the engine's generic parts (interval bounds, observer,
every metric of docs/design.md section 5, the recording) are measured against.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

import sandwich_jax as sj


def kernel(sc, n_steps: int, dt: float):
    """``(params, x0) -> max |s|`` per draw for the backlash scenario ``sc`` (params as
    ``sj.maths.sample_true`` gives them, batched over draws; x0 shape (n, 2))."""
    P = sc.plant.param_sets
    a1M, a2M, a3M = (float(P[k].hi) for k in ("a1", "a2", "a3"))
    c1, c2 = sc.c
    A_r, A_l, D_r, D_l = sj.maths.allowances(sc, sc.controller)
    th1, th2 = sc.controller.theta
    sen = sc.sensors
    m_r, m_l = sen.m_r[0], sen.m_l[0]
    br_hat, bl_hat, rbr, rbl = float(sen.b_r.nominal[0]), float(sen.b_l.nominal[0]), float(sen.b_r.radius[0]), float(sen.b_l.radius[0])

    def box(y):  # (3.1)-(3.5) with the same nominal breakpoints on both channels (Section 5)
        pos, neg = y > 0, y < 0
        centre = jnp.where(pos, y / m_r + br_hat, y / m_l - bl_hat)
        half = jnp.where(pos, rbr, rbl)
        zero = ~(pos | neg)
        return jnp.where(zero, -(bl_hat + rbl), centre - half), jnp.where(zero, br_hat + rbr, centre + half)

    def run(p, x0):
        def sense(x, i):
            return jnp.where(
                x >= p["b_r"][:, i], m_r * (x - p["b_r"][:, i]), jnp.where(x <= -p["b_l"][:, i], m_l * (x + p["b_l"][:, i]), 0.0)
            )

        def f(x1, x2, u):
            return x2, -p["a1"] * x2 + p["a2"] * x2**2 * jnp.cos(x1) - p["a3"] * jnp.sin(x1) + u

        def step(c, _):
            x1, x2, u, s_abs = c
            lo1, hi1 = box(sense(x1, 0))
            lo2, hi2 = box(sense(x2, 1))
            w2 = jnp.maximum(jnp.abs(lo2), jnp.abs(hi2))
            h_M = a1M * w2 + a2M * w2 * w2 + a3M  # the hand-written bound of |h| over Q x P
            rho_M = c1 * w2 + c2 * h_M
            s_min, s_max = c1 * lo1 + c2 * lo2, c1 * hi1 + c2 * hi2
            K_r, K_l = (sc.eta + rho_M + A_r) / D_r, (sc.eta + rho_M + A_l) / D_l
            v = jnp.where(s_max < 0, th1 * K_r, jnp.where(s_min > 0, -th2 * K_l, 0.0))
            u = jnp.minimum(jnp.maximum(u, p["nu"] * (v - p["c_r"])), p["nu"] * (v - p["c_l"]))
            s_abs = jnp.maximum(s_abs, jnp.abs(c1 * x1 + c2 * x2))
            k1 = f(x1, x2, u)
            k2 = f(x1 + 0.5 * dt * k1[0], x2 + 0.5 * dt * k1[1], u)
            k3 = f(x1 + 0.5 * dt * k2[0], x2 + 0.5 * dt * k2[1], u)
            k4 = f(x1 + dt * k3[0], x2 + dt * k3[1], u)
            x1 = x1 + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            x2 = x2 + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            return (x1, x2, u, s_abs), None

        zero = jnp.zeros_like(x0[:, 0])
        return lax.scan(step, (x0[:, 0], x0[:, 1], zero, zero), None, length=n_steps)[0][3]

    return run


def compiled(sc, n_steps: int, dt: float, mesh, spec):
    """:func:`kernel`, jitted and sharded over the draws of ``mesh``."""
    return jax.jit(jax.shard_map(kernel(sc, n_steps, dt), mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))
