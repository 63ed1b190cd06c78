"""The paper's nonsmooth nonlinearities: dead zone (2.2)/(2.3) and sampled backlash (2.4)/(4.1)-(4.2).

All functions are elementwise jnp code, safe under jit, vmap and grad.
"""

from __future__ import annotations

import jax.numpy as jnp

# Backlash modes, decided structurally by which bound of the clip was taken.
GAP, RIGHT, LEFT = 0, 1, -1


def dead_zone(x, m_r, m_l, b_r, b_l):
    """Dead zone (2.2) (sensor, with m, b) or (2.3) (actuator, with mu, beta).

    ``m_r (x - b_r)`` for ``x >= b_r``, ``0`` for ``-b_l < x < b_r``, ``m_l (x + b_l)`` for ``x <= -b_l``.
    Continuous at both breakpoints (value 0 there); the derivative is 0 inside the zone.
    """
    right = m_r * (x - b_r)
    left = m_l * (x + b_l)
    return jnp.where(x >= b_r, right, jnp.where(x <= -b_l, left, jnp.zeros_like(right)))


def backlash_mode(u_prev, v, nu, c_r, c_l, rtol=None):
    """Sampled backlash (2.4) for an input held at ``v``: ``(u, mode)``.

    The play operator ``u = clip(u_prev, nu (v - c_r), nu (v - c_l))`` (docs/design.md section 1) is the
    exact response (4.1)-(4.2) to a monotone move of the input from its previous value to ``v``.
    ``mode`` is RIGHT (+1) when the right line ``nu (v - c_r)`` was taken, LEFT (-1) when the left
    line was, GAP (0) when the output was held. It is decided from the comparisons that choose the
    clip's bound, with a relative tolerance ``rtol`` (default ``64 * eps`` of the dtype), never by
    float equality of recomputed expressions, so a command held exactly at the engagement point
    counts as engaged.
    """
    right_line = nu * (v - c_r)
    left_line = nu * (v - c_l)
    u = jnp.minimum(jnp.maximum(u_prev, right_line), left_line)
    if rtol is None:
        rtol = 64 * jnp.finfo(jnp.result_type(u)).eps
    tol = rtol * (jnp.abs(u_prev) + jnp.abs(right_line) + jnp.abs(left_line))
    on_right = right_line >= u_prev - tol
    on_left = left_line <= u_prev + tol
    mode = jnp.where(on_right, RIGHT, jnp.where(on_left, LEFT, GAP)).astype(jnp.int8)
    return u, mode


def backlash(u_prev, v, nu, c_r, c_l):
    """Sampled backlash (2.4): the output for input ``v`` held after output ``u_prev``."""
    return backlash_mode(u_prev, v, nu, c_r, c_l)[0]
