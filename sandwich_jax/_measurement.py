"""What the controller can know from the sensor outputs y (Section 3).

The box Q of states consistent with y (3.1)-(3.6), and the bounds of the sliding variable over it
(Lemma 2, (3.9)-(3.11)).
"""

from __future__ import annotations

import jax.numpy as jnp


def state_box(y, m_r, m_l, b_r_hat, b_l_hat, rho_br, rho_bl):
    """Interval ``[lo, hi]`` of each x_i consistent with the measurement y_i (3.1)-(3.5), elementwise.

    ``rho_br, rho_bl`` are the paper's ABSOLUTE bounds (2.8) on the breakpoint errors.

        y > 0:  [y/m_r + b^_r - rho_br,  y/m_r + b^_r + rho_br]
        y < 0:  [y/m_l - b^_l - rho_bl,  y/m_l - b^_l + rho_bl]
        y = 0:  [-(b^_l + rho_bl),       b^_r + rho_br]
    """
    pos = y > 0
    neg = y < 0
    # (3.1): b^_i and m_i depend on the sign of y_i; (3.3): rho_b1 = -rho_b2 = -rho.
    centre = jnp.where(pos, y / m_r + b_r_hat, y / m_l - b_l_hat)
    half = jnp.where(pos, rho_br, rho_bl)
    zero = ~(pos | neg)
    lo = jnp.where(zero, -(b_l_hat + rho_bl), centre - half)  # (3.4)
    hi = jnp.where(zero, b_r_hat + rho_br, centre + half)  # (3.5)
    return lo, hi


def sliding_bounds(lo, hi, c):
    """``(s_min, s_max, eps1, eps2)`` of ``s = sum_i c_i x_i`` (2.5) over the box Q; lo, hi (..., n).

    ``s_min = sum c_i lo_i`` and ``s_max = sum c_i hi_i`` (Section 3, c_i > 0). eps1 = eps2 =
    ``s_max - s_min``, the width of Q along c: (3.10)-(3.11) with the KNOWN ``b^ + rho`` in the
    ``y = 0`` terms where the printed paper has the unknown true breakpoints (docs/design.md section 2).
    Lemma 2: outside ``-eps2 < s < eps1`` the sign of s equals the sign of s_min and of s_max.
    """
    c = jnp.asarray(c, dtype=jnp.result_type(lo))
    # An explicit sum (not a dot product) keeps this fused with the rest of the step on the CPU.
    s_min = sum(c[i] * lo[..., i] for i in range(c.shape[0]))
    s_max = sum(c[i] * hi[..., i] for i in range(c.shape[0]))
    eps = s_max - s_min
    return s_min, s_max, eps, eps
