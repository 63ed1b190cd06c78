"""The sensors and what the controller can know from their outputs y (Sections 2 and 3).

``Sensors``: the sensor dead zones (2.2); the box Q of states consistent with y (3.1)-(3.6), and
the bounds of the sliding variable over it (Lemma 2, (3.9)-(3.11)).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ._nonlinearities import dead_zone
from ._uncertain import SetsError, Uncertain, is_int, spread_words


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


@dataclasses.dataclass(frozen=True)
class Sensors:
    """The sensor dead zones (2.2), one channel per state: exact slopes ``m_r``, ``m_l`` (Assumption
    2.3, one number per channel) and uncertain breakpoints ``b_r``, ``b_l`` (``sj.Uncertain`` with
    one nominal per channel). The controller knows the slopes, the nominals and the radii."""

    m_r: tuple
    m_l: tuple
    b_r: Uncertain
    b_l: Uncertain

    def __post_init__(self):
        for what in ("m_r", "m_l"):
            value = np.atleast_1d(np.asarray(getattr(self, what), dtype=float))
            if value.ndim != 1:
                raise ValueError(f"Sensors {what}={getattr(self, what)!r} is invalid: give one slope per channel")
            object.__setattr__(self, what, tuple(float(v) for v in value))
        for what in ("b_r", "b_l"):
            if not isinstance(getattr(self, what), Uncertain):
                raise ValueError(
                    f"Sensors {what}={getattr(self, what)!r} is invalid: give an sj.Uncertain(nominals, rho), one nominal per channel"
                )

    @classmethod
    def paper(cls, n: int = 2, rho: float = 0.15) -> Sensors:
        """Section 5's sensors on each of ``n`` channels: slopes 1 and 0.7 (exact), breakpoints
        0.1 with relative uncertainty ``rho``."""
        if not (is_int(n) and n >= 1):
            raise ValueError(f"n={n!r} is invalid: give the number of sensor channels, an integer >= 1")
        return cls((1.0,) * n, (0.7,) * n, Uncertain((0.1,) * n, rho), Uncertain((0.1,) * n, rho))

    def check(self, n: int) -> None:
        """Raise ValueError unless there is one channel per state of an order-``n`` plant, slopes > 0."""
        for what, vec in (("m_r", self.m_r), ("m_l", self.m_l)):
            if len(vec) != n:
                raise ValueError(f"{what} has {len(vec)} entries but the plant has order {n}: give one per state")
        for what, unc in (("b_r", self.b_r), ("b_l", self.b_l)):
            if unc.size != n:
                raise ValueError(f"{what} has {unc.size} channels but the plant has order {n}: give one per sensor")
        for what, vec in (("m_r", self.m_r), ("m_l", self.m_l)):
            for i, m in enumerate(vec):
                if not m > 0:
                    raise ValueError(f"{what}{i + 1}={m} is invalid: sensor slopes (2.2) must be > 0")

    def check_sets(self, spread: float = 1.0, spreads=None) -> None:
        """The breakpoints, their sets scaled by ``spread`` (``spreads[name]`` for b_r, b_l), must
        stay >= 0 (2.2): a ``SetsError`` naming the channel otherwise."""
        spreads = spreads or {}
        for what in ("b_r", "b_l"):
            k = spreads.get(what, spread)
            u = getattr(self, what).scaled(k)
            lows = np.atleast_1d(u.lo)
            if (bad := np.flatnonzero(~(lows >= 0))).size:
                rho, where = spread_words(u, k)
                i = int(bad[0])
                raise SetsError(f"{rho} makes {what}{i + 1}^min = {lows[i]:g} < 0{where}: sensor breakpoints (2.2) must stay >= 0")

    def output(self, x, b_r, b_l):
        """y = phi(x) (2.2): the sensor dead zones with breakpoints ``b_r``, ``b_l`` (a draw's true
        ones, or the nominals), in the float dtype of x."""
        dtype = jnp.result_type(x, 1.0)
        return dead_zone(x, jnp.asarray(self.m_r, dtype), jnp.asarray(self.m_l, dtype), b_r, b_l)

    def box(self, y):
        """The box Q (3.6) of the states consistent with y, from the KNOWN sensor data: ``(lo, hi)``."""
        arr = lambda v: jnp.asarray(v, dtype=jnp.result_type(y))
        b_r, b_l = self.b_r, self.b_l
        return state_box(y, arr(self.m_r), arr(self.m_l), arr(b_r.nominal), arr(b_l.nominal), arr(b_r.radius), arr(b_l.radius))
