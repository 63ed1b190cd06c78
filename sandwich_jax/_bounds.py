"""Sound bounds over Q x P (3.12)-(3.14), recomputed at every control sample.

By default by interval arithmetic over the plant's own h and g (``_interval.inclusion``), so a new
plant needs no hand-written bound; a plant may supply a tighter one (``Plant.bound``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp

from ._interval import Interval, inclusion, round_down, round_up
from ._plant import Plant


class Bounds(NamedTuple):
    h_M: jnp.ndarray  # max |h| over Q x P (3.12)
    g_m: jnp.ndarray  # min g over Q x P
    g_M: jnp.ndarray  # max g over Q x P
    sigma_M: jnp.ndarray  # max over Q of sum_{i<n} |c_i x_{i+1}| (3.13)
    rho_M: jnp.ndarray  # sigma_M + c_n h_M (3.14)


def flat_params(plant: Plant, fn):
    """``fn(x, p)`` as ``(x, pv)`` with the parameters as one array in the order of ``plant.params``."""
    names = tuple(name for name, _ in plant.params)
    return lambda x, pv: fn(x, {name: pv[j] for j, name in enumerate(names)})


@functools.lru_cache(maxsize=64)
def _inclusions(plant: Plant, rounding: str | None = None):
    return inclusion(flat_params(plant, plant.h), rounding), inclusion(flat_params(plant, plant.g), rounding)


def directed(x, rounding: str | None, up: bool):
    """One ulp up or down when the bound must round that way ("outward" rounds bounds up, g_m down,
    "inward" the opposite; ``round_up``/``round_down``); unchanged without rounding."""
    if rounding is None:
        return x
    return round_up(x) if up == (rounding == "outward") else round_down(x)


def sigma_bound(lo, hi, c, rounding=None):
    """(3.13): the sum is separable, so its maximum over the box is exact."""
    n = len(c)
    up = lambda x: directed(x, rounding, up=True)
    terms = [up(c[i] * jnp.maximum(jnp.abs(lo[i + 1]), jnp.abs(hi[i + 1]))) for i in range(n - 1)]
    total = jnp.zeros_like(lo[0])
    for t in terms:
        total = up(total + t)
    return total


def plant_bounds(plant: Plant, lo, hi, c, p_lo, p_hi, rounding: str | None = None) -> Bounds:
    """h_M, g_m, g_M, sigma_M, rho_M over the box ``Q = [lo, hi]`` (shape (n,)) and ``P = [p_lo, p_hi]``.

    ``p_lo, p_hi`` are arrays in the order of ``plant.params``. Sound: a larger h_M or g_M, or a
    smaller g_m, than the true extremum is safe, never the opposite.

    ``rounding`` (for the certificate, docs/design.md section 8): "outward" returns values at
    least the real-arithmetic ones (g_m at most), "inward" at most (g_m at least; NaN where the
    inward interval of h or g is empty). A hand-written ``plant.bound`` is used as given.
    """
    if plant.bound is not None:
        h_M, g_m, g_M = plant.bound(lo, hi, p_lo, p_hi)
    else:
        h_inc, g_inc = _inclusions(plant, rounding)
        q, p = Interval(lo, hi), Interval(p_lo, p_hi)
        h_box = h_inc(q, p)
        g_box = g_inc(q, p)
        h_M = jnp.maximum(jnp.abs(h_box.lo), jnp.abs(h_box.hi))
        g_m, g_M = g_box.lo, g_box.hi
    up = lambda x: directed(x, rounding, up=True)
    sigma_M = sigma_bound(lo, hi, c, rounding)
    rho_M = up(sigma_M + up(c[-1] * h_M))  # (3.14)
    return Bounds(h_M, g_m, g_M, sigma_M, rho_M)
