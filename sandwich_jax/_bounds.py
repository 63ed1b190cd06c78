"""Sound bounds over Q x P (3.12)-(3.14), recomputed at every control sample.

By default by interval arithmetic over the plant's own h and g (``_interval.inclusion``), so a new
plant needs no hand-written bound; a plant may supply a tighter one (``Plant.bound``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp

from ._interval import Interval, inclusion
from ._plant import Plant


class Bounds(NamedTuple):
    h_M: jnp.ndarray  # max |h| over Q x P (3.12)
    g_m: jnp.ndarray  # min g over Q x P
    g_M: jnp.ndarray  # max g over Q x P
    sigma_M: jnp.ndarray  # max over Q of sum_{i<n} |c_i x_{i+1}| (3.13)
    rho_M: jnp.ndarray  # sigma_M + c_n h_M (3.14)


@functools.lru_cache(maxsize=64)
def _inclusions(plant: Plant):
    names = tuple(name for name, _ in plant.params)

    def flat(fn):
        return lambda x, pv: fn(x, {name: pv[j] for j, name in enumerate(names)})

    return inclusion(flat(plant.h)), inclusion(flat(plant.g))


def sigma_bound(lo, hi, c):
    """(3.13): the sum is separable, so its maximum over the box is exact."""
    n = len(c)
    return sum(c[i] * jnp.maximum(jnp.abs(lo[i + 1]), jnp.abs(hi[i + 1])) for i in range(n - 1)) + jnp.zeros_like(lo[0])


def plant_bounds(plant: Plant, lo, hi, c, p_lo, p_hi) -> Bounds:
    """h_M, g_m, g_M, sigma_M, rho_M over the box ``Q = [lo, hi]`` (shape (n,)) and ``P = [p_lo, p_hi]``.

    ``p_lo, p_hi`` are arrays in the order of ``plant.params``. Sound: a larger h_M or g_M, or a
    smaller g_m, than the true extremum is safe, never the opposite.
    """
    if plant.bound is not None:
        h_M, g_m, g_M = plant.bound(lo, hi, p_lo, p_hi)
    else:
        h_inc, g_inc = _inclusions(plant)
        q, p = Interval(lo, hi), Interval(p_lo, p_hi)
        h_box = h_inc(q, p)
        g_box = g_inc(q, p)
        h_M = jnp.maximum(jnp.abs(h_box.lo), jnp.abs(h_box.hi))
        g_m, g_M = g_box.lo, g_box.hi
    sigma_M = sigma_bound(lo, hi, c)
    rho_M = sigma_M + c[-1] * h_M  # (3.14)
    return Bounds(h_M, g_m, g_M, sigma_M, rho_M)
