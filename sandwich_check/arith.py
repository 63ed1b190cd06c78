"""Intervals in NumPy float64 with the checker's own directed rounding (no code shared with
sandwich_jax). Every operation returns an interval that contains (mode OUT) or lies inside (mode
IN) the exact image of its real arguments, whatever the FPU does near zero: a result closer to
zero than the smallest normal number moves past +-that number (so a flushed subnormal cannot end
on the wrong side), and every result at least one ulp outward (inward). sin and cos are widened by
``TRIG_ULPS`` (the C library's 1 ulp plus what NumPy's differ from it, probed at import), and exp,
tanh, log and sqrt by ``MONO_ULPS`` alike.
Intervals are pairs (lo, hi) of arrays; an IN interval that would invert is (nan, nan).
"""

from __future__ import annotations

import math

import numpy as np

TINY, _MAX = np.finfo(float).tiny, np.finfo(float).max
_EXPONENT = np.int64(0x7FF0000000000000)  # the exponent bits of a float64
OUT, IN = 1, -1
PI_LO = math.pi  # below pi by 1.2e-16


def _ulps(pairs, x) -> int:
    """How far the NumPy functions of ``pairs`` ((numpy, math) each) are widened: the C library's
    1 ulp plus the most NumPy's differ from it on the probe points x (0 here; some SIMD builds of
    NumPy differ by up to 4), at least 2."""
    worst = 0.0
    for fn, ref in pairs:
        r = np.array([ref(v) for v in x])
        worst = max(worst, float(np.max(np.abs(fn(x) - r) / np.spacing(np.abs(r)))))
    return max(2, 1 + math.ceil(worst))


_PROBE = np.concatenate([np.linspace(-8.0, 8.0, 10_000), np.random.default_rng(0).uniform(-1e3, 1e3, 10_000)])
TRIG_ULPS = _ulps(((np.sin, math.sin), (np.cos, math.cos)), _PROBE)
# exp, tanh and log, the increasing functions a user's plant may use (``equations``), probed alike
MONO_ULPS = max(
    _ulps(((np.exp, math.exp), (np.tanh, math.tanh)), _PROBE[np.abs(_PROBE) < 700]), _ulps(((np.log, math.log),), np.abs(_PROBE) + 1e-3)
)


def _pad(x):
    """One ulp of a normal x (2^(exponent - 52), read off its bits), at least the smallest normal
    number, at most 1e300 (so that -inf + pad stays -inf)."""
    e = (np.ascontiguousarray(x).view(np.int64) & _EXPONENT).view(np.float64).reshape(np.shape(x))
    e *= 2.0**-52
    return np.clip(e, TINY, 1e300, out=e)


def up(x):
    """An upper bound of the real number whose float64 rounding (or flush to zero) is x: x plus
    one ulp (its successor, for a normal x), or plus the smallest normal number near zero (where a
    flushed or subnormal result may stand for anything closer to zero); inf stays inf."""
    x = np.asarray(x, float)
    return np.maximum(x + _pad(x), -_MAX)  # a finite result that overflowed to -inf: its bound is -max, not -inf


def dn(x):
    x = np.asarray(x, float)
    return np.minimum(x - _pad(x), _MAX)


def emptied(lo, hi):
    """An IN interval: (nan, nan) where it would invert (the image has no inner interval there)."""
    bad = ~(lo <= hi)
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def _ends(lo, hi, mode):
    """Round an exact image's computed ends outward (OUT) or inward (IN, NaN where empty)."""
    if mode == OUT:
        return dn(lo), up(hi)
    return emptied(up(lo), dn(hi))


def point(v):
    v = np.asarray(v, float)
    return v, v


def add(a, b, mode=OUT):
    return _ends(a[0] + b[0], a[1] + b[1], mode)


def sub(a, b, mode=OUT):
    return _ends(a[0] - b[1], a[1] - b[0], mode)


def neg(a):
    return -a[1], -a[0]


def _prod(x, y):
    """x * y with 0 * inf = 0 for interval ends (NaN stays NaN otherwise)."""
    with np.errstate(invalid="ignore"):
        p = np.multiply(x, y)
    nan = np.isnan(p)
    if nan.any():
        p = np.where(nan & ((np.asarray(x) == 0) | (np.asarray(y) == 0)), 0.0, p)
    return p


def mul(a, b, mode=OUT):
    p = [_prod(x, y) for x in a for y in b]
    return _ends(
        np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3])), np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3])), mode
    )


def div(a, b, mode=OUT):
    """a / b for b > 0 (every divisor here is a positive constant interval)."""
    if not np.all(b[0] > 0):
        raise ValueError("division by an interval that is not > 0")
    q = [x / y for x in a for y in b]
    return _ends(
        np.minimum(np.minimum(q[0], q[1]), np.minimum(q[2], q[3])), np.maximum(np.maximum(q[0], q[1]), np.maximum(q[2], q[3])), mode
    )


def sqr(a, mode=OUT):
    """x^2 over [lo, hi] (its exact image: 0 where the interval holds 0)."""
    lo2, hi2 = a[0] * a[0], a[1] * a[1]
    straddles = (a[0] <= 0) & (a[1] >= 0)
    return _ends(np.where(straddles, 0.0, np.minimum(lo2, hi2)), np.maximum(lo2, hi2), mode)


def _holds(lo, hi, phase, mode):
    """Whether [lo, hi] holds (phase + 2k) pi for an integer k: possibly (OUT) or surely (IN).
    The divisions by pi err by about 1e-16 relative, far inside the slack of 1e-9 half-turns
    for the |x| < 1e6 of a grid."""
    d = 1e-9 if mode == OUT else -1e-9
    with np.errstate(invalid="ignore"):
        k_lo = np.ceil((lo / PI_LO - phase) / 2 - d)
        k_hi = np.floor((hi / PI_LO - phase) / 2 + d)
        far = ~((np.abs(lo) < 1e6) & (np.abs(hi) < 1e6))  # beyond the slack's reach (or NaN): possibly, never surely
    return (k_lo <= k_hi) | far if mode == OUT else (k_lo <= k_hi) & ~far


def sin(a, mode=OUT):
    """The image of sin over [lo, hi]: the ends' values, 1 where pi/2 + 2k pi may lie inside
    (OUT) or surely lies inside (IN), -1 likewise at -pi/2; the ends' sin widened by TRIG_ULPS."""
    return _trig(a, mode, np.sin, 0.5, -0.5)


def cos(a, mode=OUT):
    return _trig(a, mode, np.cos, 0.0, 1.0)


def _widened(lo, hi, mode, ulps):
    for _ in range(ulps):
        lo, hi = (dn(lo), up(hi)) if mode == OUT else (up(lo), dn(hi))
    return lo, hi


def increasing(a, fn, mode=OUT):
    """The image of an increasing NumPy function (exp, tanh, log) over [lo, hi]: its ends' values
    widened by ``MONO_ULPS`` (NaN where an IN interval would invert)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = _widened(fn(a[0]), fn(a[1]), mode, MONO_ULPS)
    return emptied(lo, hi) if mode == IN else (lo, hi)


def _trig(a, mode, fn, top, bottom):
    fa, fb = fn(a[0]), fn(a[1])
    lo, hi = _widened(np.minimum(fa, fb), np.maximum(fa, fb), mode, TRIG_ULPS)
    hi = np.where(_holds(a[0], a[1], top, mode), 1.0, np.minimum(hi, 1.0))
    lo = np.where(_holds(a[0], a[1], bottom, mode), -1.0, np.maximum(lo, -1.0))
    return emptied(lo, hi) if mode == IN else (lo, hi)


def hull(a, b):
    return np.minimum(a[0], b[0]), np.maximum(a[1], b[1])


def mag(a):
    """max |x| over the interval."""
    return np.maximum(np.abs(a[0]), np.abs(a[1]))
