"""Limit-cycle detection, carried in the scan: a persistent oscillation of x1 at the end of a run.

Over the last half of the run, split into window A = [T/2, 3T/4) and window B = [3T/4, T), the
scan keeps the range of x1 in each window and the number of sign changes of x2 in B. A limit
cycle is an oscillation in B (at least ``MIN_CROSSINGS`` sign changes of x2, an x1 range above
``AMPLITUDE_TOL``) that has not decayed since A (range in B at least ``PERSISTENCE`` x range in A).
A converging oscillation shrinks from A to B and is not flagged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

AMPLITUDE_TOL = 1e-3  # rad: below this an oscillation is noise, not a cycle
PERSISTENCE = 0.8
MIN_CROSSINGS = 4  # two periods


class CycleStats(NamedTuple):
    lo_a: jnp.ndarray
    hi_a: jnp.ndarray
    lo_b: jnp.ndarray
    hi_b: jnp.ndarray
    crossings: jnp.ndarray  # int32: sign changes of x2 in window B
    last_sign: jnp.ndarray  # int8: sign of x2 at the last sample where it was nonzero


def init_cycle_stats(dtype) -> CycleStats:
    inf = jnp.full((), jnp.inf, dtype)
    return CycleStats(inf, -inf, inf, -inf, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int8))


def update_cycle_stats(st: CycleStats, k, n_steps: int, x1, x2) -> CycleStats:
    in_a = (k >= n_steps // 2) & (k < (3 * n_steps) // 4)
    in_b = k >= (3 * n_steps) // 4
    sign = jnp.where(x2 > 0, 1, jnp.where(x2 < 0, -1, st.last_sign)).astype(jnp.int8)
    flipped = in_b & (sign != st.last_sign) & (st.last_sign != 0)
    return CycleStats(
        lo_a=jnp.where(in_a, jnp.minimum(st.lo_a, x1), st.lo_a),
        hi_a=jnp.where(in_a, jnp.maximum(st.hi_a, x1), st.hi_a),
        lo_b=jnp.where(in_b, jnp.minimum(st.lo_b, x1), st.lo_b),
        hi_b=jnp.where(in_b, jnp.maximum(st.hi_b, x1), st.hi_b),
        crossings=st.crossings + flipped.astype(jnp.int32),
        last_sign=sign,
    )


def is_limit_cycle(lo_a, hi_a, lo_b, hi_b, crossings) -> np.ndarray:
    """The detector's verdict per draw, from the carried statistics (NumPy arrays)."""
    amp_a = np.asarray(hi_a) - np.asarray(lo_a)
    amp_b = np.asarray(hi_b) - np.asarray(lo_b)
    return (np.asarray(crossings) >= MIN_CROSSINGS) & (amp_b > AMPLITUDE_TOL) & (amp_b >= PERSISTENCE * amp_a)
