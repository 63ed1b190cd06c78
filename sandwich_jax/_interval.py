"""Natural inclusion functions: interval bounds of a plain jnp function, by interval arithmetic.

``inclusion(f)`` turns ``f(*arrays)`` into ``F(*intervals)`` that returns an ``Interval`` containing
``f`` over the box of its arguments. It walks the jaxpr of ``f`` and replaces every primitive by its
interval extension. This is what ``immrax.natif`` does; we keep our own because the bound is
evaluated at every control sample of every draw, inside a vmapped scan, and immrax's rules for
sin, cos and integer powers use ``lax.switch``/``lax.cond``, which made the whole closed loop 5x
slower here (measured; see docs/architecture.md). Every rule below is branch-free
elementwise jnp code, so XLA fuses it with the rest of the step. The tests check soundness on
random boxes and compare with immrax.

By default rounding is not directed: the bounds are exact up to the float rounding of the
endpoints (the Monte Carlo's path). ``inclusion(f, rounding="outward")`` widens every rounded
result by as many ulps as the rule rounds (``toward``: ``jnp.nextafter``, from +-the smallest
normal number where the result is closer to zero, since XLA flushes subnormals to zero), so the
interval contains the real-arithmetic natural inclusion; ``rounding="inward"`` narrows instead,
so the interval lies inside it (NaN where it would invert). Transcendental functions (sin, exp,
...) are trusted to 1 ulp; tan, arctan2, sinh and erf to the ulps in ``_ULPS``. The certificate
(docs/design.md section 8) uses both. Besides the paper's functions, a user's plant may use sign (Coulomb friction), tan (the
whole line over a box that holds a pole), arctan2, sinh and erf.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core as jcore


class Interval(NamedTuple):
    """A box ``[lo, hi]`` (elementwise)."""

    lo: jax.Array
    hi: jax.Array


class NoRuleError(NotImplementedError):
    """A primitive without an interval rule here."""

    def __init__(self, primitive):
        self.primitive = str(primitive)
        super().__init__(
            f"no interval rule for the primitive '{primitive}' in this plant function; give the Plant a hand-written bound= instead"
        )


class _Unknown:
    """A boolean computed from intervals: its value is not known, so selects take the hull."""


_UNKNOWN = _Unknown()

_TWO_PI = 2.0 * math.pi


def _hull(*xs: Interval) -> Interval:
    lo = xs[0].lo
    hi = xs[0].hi
    for x in xs[1:]:
        lo = jnp.minimum(lo, x.lo)
        hi = jnp.maximum(hi, x.hi)
    return Interval(lo, hi)


def _contains_point(lo, hi, phase, period=_TWO_PI):
    """Whether [lo, hi] contains ``phase + k * period`` for some integer k (branch-free)."""
    return jnp.ceil((lo - phase) / period) <= jnp.floor((hi - phase) / period)


def _iv(x) -> Interval:
    return x if isinstance(x, Interval) else Interval(x, x)


def _add(x, y, **_):
    x, y = _iv(x), _iv(y)
    return Interval(x.lo + y.lo, x.hi + y.hi)


def _sub(x, y, **_):
    x, y = _iv(x), _iv(y)
    return Interval(x.lo - y.hi, x.hi - y.lo)


def _neg(x, **_):
    return Interval(-x.hi, -x.lo)


def _times(a, b):
    """a * b with 0 * inf = 0: an endpoint product of interval arithmetic, never NaN."""
    return jnp.where((a == 0) | (b == 0), 0.0, a * b)


def _mul(x, y):
    if not isinstance(y, Interval):
        x, y = y, x
    if not isinstance(x, Interval):  # constant times interval
        a, b = _times(x, y.lo), _times(x, y.hi)
        return Interval(jnp.minimum(a, b), jnp.maximum(a, b))
    p = (_times(x.lo, y.lo), _times(x.lo, y.hi), _times(x.hi, y.lo), _times(x.hi, y.hi))
    return Interval(
        jnp.minimum(jnp.minimum(p[0], p[1]), jnp.minimum(p[2], p[3])),
        jnp.maximum(jnp.maximum(p[0], p[1]), jnp.maximum(p[2], p[3])),
    )


def _reciprocal(x: Interval) -> Interval:
    straddles = (x.lo <= 0) & (x.hi >= 0)
    inf = jnp.full_like(x.lo, jnp.inf)
    return Interval(jnp.where(straddles, -inf, 1 / x.hi), jnp.where(straddles, inf, 1 / x.lo))


def _div(x, y, **_):
    if isinstance(y, Interval):
        return _mul(x, _reciprocal(y))
    return _mul(x, 1 / y)


def _integer_pow(x, *, y):
    if y == 0:
        return Interval(jnp.ones_like(x.lo), jnp.ones_like(x.hi))
    if y < 0:
        return _integer_pow(_reciprocal(x), y=-y)
    a, b = x.lo**y, x.hi**y
    if y % 2:  # odd powers are increasing
        return Interval(a, b)
    straddles = (x.lo <= 0) & (x.hi >= 0)
    return Interval(jnp.where(straddles, 0.0, jnp.minimum(a, b)), jnp.maximum(a, b))


def _abs(x, **_):
    a, b = jnp.abs(x.lo), jnp.abs(x.hi)
    straddles = (x.lo <= 0) & (x.hi >= 0)
    return Interval(jnp.where(straddles, 0.0, jnp.minimum(a, b)), jnp.maximum(a, b))


def _sin(x, **_):
    a, b = jnp.sin(x.lo), jnp.sin(x.hi)
    hi = jnp.where(_contains_point(x.lo, x.hi, 0.5 * math.pi), 1.0, jnp.maximum(a, b))
    lo = jnp.where(_contains_point(x.lo, x.hi, -0.5 * math.pi), -1.0, jnp.minimum(a, b))
    return Interval(lo, hi)


def _cos(x, **_):
    a, b = jnp.cos(x.lo), jnp.cos(x.hi)
    hi = jnp.where(_contains_point(x.lo, x.hi, 0.0), 1.0, jnp.maximum(a, b))
    lo = jnp.where(_contains_point(x.lo, x.hi, math.pi), -1.0, jnp.minimum(a, b))
    return Interval(lo, hi)


def _tan(x, **_):
    """Increasing between its poles pi/2 + k pi; the whole line over a box that holds one (or may,
    within rounding: the endpoints on two branches, or a box a period wide)."""
    a, b = jnp.tan(x.lo), jnp.tan(x.hi)
    pole = _contains_point(x.lo, x.hi, 0.5 * math.pi, math.pi) | (a > b) | (x.hi - x.lo >= math.pi)
    inf = jnp.full_like(a, jnp.inf)
    return Interval(jnp.where(pole, -inf, a), jnp.where(pole, inf, b))


def _atan2(y, x, **_):
    """The angle of the box x + iy: from its corners, or all of [-pi, pi] where the box touches
    the branch cut (x <= 0, y = 0, the origin included)."""
    y, x = _iv(y), _iv(x)
    corners = [jnp.arctan2(a, b) for a in (y.lo, y.hi) for b in (x.lo, x.hi)]
    cut = (x.lo <= 0) & (y.lo <= 0) & (y.hi >= 0)
    lo = jnp.minimum(jnp.minimum(corners[0], corners[1]), jnp.minimum(corners[2], corners[3]))
    hi = jnp.maximum(jnp.maximum(corners[0], corners[1]), jnp.maximum(corners[2], corners[3]))
    return Interval(jnp.where(cut, -math.pi, lo), jnp.where(cut, math.pi, hi))


def _increasing(fn):
    return lambda x, **kw: Interval(fn(x.lo), fn(x.hi))


def _minmax(fn):
    def rule(x, y, **_):
        x, y = _iv(x), _iv(y)
        return Interval(fn(x.lo, y.lo), fn(x.hi, y.hi))

    return rule


def _passthrough(prim):
    """Structural primitives (slicing, reshaping, broadcasting) act on both endpoints alike."""

    def rule(*args, **params):
        if len(args) > 1 and any(not isinstance(a, Interval) for a in args):
            args = tuple(_iv(a) for a in args)
        lo = prim.bind(*(a.lo for a in args), **params)
        hi = prim.bind(*(a.hi for a in args), **params)
        return Interval(lo, hi)

    return rule


def _index_passthrough(prim):
    """Gather-like primitives: the data operand is an interval, index operands are plain arrays."""

    def rule(operand, *indices, **params):
        return Interval(prim.bind(operand.lo, *indices, **params), prim.bind(operand.hi, *indices, **params))

    return rule


def _reduce_sum(x, **params):
    return Interval(lax.reduce_sum_p.bind(x.lo, **params), lax.reduce_sum_p.bind(x.hi, **params))


def _convert(x, **params):
    if x is _UNKNOWN:  # a boolean of unknown value, as a number: somewhere in [0, 1]
        dtype = params["new_dtype"]
        return Interval(jnp.zeros((), dtype), jnp.ones((), dtype))
    return Interval(lax.convert_element_type_p.bind(x.lo, **params), lax.convert_element_type_p.bind(x.hi, **params))


def _compare(*_, **__):
    return _UNKNOWN


def _select_n(pred, *cases):
    if pred is _UNKNOWN:
        return _hull(*(_iv(c) for c in cases))
    cases = [_iv(c) for c in cases]
    return Interval(lax.select_n(pred, *(c.lo for c in cases)), lax.select_n(pred, *(c.hi for c in cases)))


def _integer_power_of(x, y):
    """``x ** y`` for a constant y: integer exponents use the integer rule, others need x >= 0."""
    if isinstance(y, Interval):
        raise NotImplementedError("x ** y with an uncertain exponent y has no interval rule here")
    y = float(y)
    if y.is_integer():
        return _integer_pow(x, y=int(y))
    if y > 0:
        return Interval(jnp.where(x.lo < 0, jnp.nan, x.lo**y), x.hi**y)
    return Interval(x.hi**y, jnp.where(x.lo <= 0, jnp.inf, x.lo**y))


def _sqrt(x, **_):
    return Interval(jnp.where(x.lo < 0, jnp.nan, jnp.sqrt(jnp.maximum(x.lo, 0.0))), jnp.sqrt(x.hi))


def _log(x, **_):
    return Interval(jnp.where(x.lo <= 0, -jnp.inf, jnp.log(x.lo)), jnp.log(x.hi))


_RULES: dict = {
    lax.add_p: _add,
    lax.sub_p: _sub,
    lax.mul_p: lambda x, y, **_: _mul(x, y),
    lax.div_p: _div,
    lax.neg_p: _neg,
    lax.integer_pow_p: _integer_pow,
    lax.square_p: lambda x, **_: _integer_pow(x, y=2),
    lax.abs_p: _abs,
    lax.sin_p: _sin,
    lax.cos_p: _cos,
    lax.exp_p: _increasing(jnp.exp),
    lax.log_p: _log,
    lax.sqrt_p: _sqrt,
    lax.tanh_p: _increasing(jnp.tanh),
    lax.atan_p: _increasing(jnp.arctan),
    lax.tan_p: _tan,
    lax.atan2_p: _atan2,
    lax.sinh_p: _increasing(jnp.sinh),
    lax.erf_p: _increasing(lax.erf),
    lax.sign_p: _increasing(jnp.sign),  # nondecreasing: Coulomb friction's sign(x2)
    lax.logistic_p: _increasing(jax.nn.sigmoid),
    lax.log1p_p: _increasing(jnp.log1p),
    lax.expm1_p: _increasing(jnp.expm1),
    lax.max_p: _minmax(jnp.maximum),
    lax.min_p: _minmax(jnp.minimum),
    lax.pow_p: lambda x, y, **_: _integer_power_of(x, y),
    lax.convert_element_type_p: _convert,
    lax.reduce_sum_p: _reduce_sum,
    lax.select_n_p: _select_n,
    lax.copy_p: _passthrough(lax.copy_p),
    lax.broadcast_in_dim_p: _passthrough(lax.broadcast_in_dim_p),
    lax.reshape_p: _passthrough(lax.reshape_p),
    lax.squeeze_p: _passthrough(lax.squeeze_p),
    lax.slice_p: _passthrough(lax.slice_p),
    lax.concatenate_p: _passthrough(lax.concatenate_p),
    lax.transpose_p: _passthrough(lax.transpose_p),
    lax.gather_p: _index_passthrough(lax.gather_p),
    lax.dynamic_slice_p: _index_passthrough(lax.dynamic_slice_p),
}
for _p in (lax.lt_p, lax.le_p, lax.gt_p, lax.ge_p, lax.eq_p, lax.ne_p, lax.and_p, lax.or_p, lax.not_p):
    _RULES[_p] = _compare


# Roundings a rule makes per endpoint (ulps to widen by); primitives absent here are exact
# (negation, abs, min/max, selects, slicing and other structural ones).
_ULPS: dict = {
    lax.add_p: 1,
    lax.sub_p: 1,
    lax.mul_p: 1,
    lax.div_p: 3,
    lax.square_p: 1,
    lax.sin_p: 1,
    lax.cos_p: 1,
    lax.exp_p: 1,
    lax.log_p: 1,
    lax.sqrt_p: 1,
    lax.tanh_p: 1,
    lax.atan_p: 1,
    lax.tan_p: 2,  # these four: twice the worst error measured against mpmath on random arguments
    lax.atan2_p: 3,
    lax.sinh_p: 32,
    lax.erf_p: 8,
    lax.logistic_p: 4,
    lax.log1p_p: 1,
    lax.expm1_p: 1,
    lax.pow_p: 4,
    lax.convert_element_type_p: 1,
}

ROUNDINGS = (None, "outward", "inward")


def toward(x, up: bool, k: int = 1):
    """``x`` moved k ulps towards +inf (``up``) or -inf, from at least +-the smallest normal
    number: XLA flushes subnormal results to zero, so a result that reads 0 (or a subnormal) may
    stand for any true value closer to zero than the smallest normal, and a rule's k ulps of error
    come on top of that."""
    dtype = jnp.result_type(x)
    tiny = jnp.finfo(dtype).tiny
    y = jnp.where(jnp.abs(x) < tiny, jnp.asarray(tiny if up else -tiny, dtype), x)
    for _ in range(k):
        y = jnp.nextafter(y, jnp.asarray(jnp.inf if up else -jnp.inf, dtype))
    return y


def round_down(x):
    """A lower bound of a rounded result: one ulp towards -inf (``toward``)."""
    return toward(x, up=False)


def round_up(x):
    """An upper bound of a rounded result: one ulp towards +inf (``toward``)."""
    return toward(x, up=True)


def times_range(z, a_lo, a_hi):
    """[min, max] of a * z over a in [a_lo, a_hi] for an exact z, rounded outward."""
    p, q = a_lo * z, a_hi * z
    return round_down(jnp.minimum(p, q)), round_up(jnp.maximum(p, q))


def _directed(out: Interval, k: int, rounding: str) -> Interval:
    """``out`` moved k ulps outward (a superset) or inward (a subset; NaN where it would invert)."""
    if rounding == "outward":
        return Interval(toward(out.lo, False, k), toward(out.hi, True, k))
    lo, hi = toward(out.lo, True, k), toward(out.hi, False, k)
    bad = lo > hi
    return Interval(jnp.where(bad, jnp.nan, lo), jnp.where(bad, jnp.nan, hi))


def _rounded(prim, out, invals, params, rounding: str):
    if not isinstance(out, Interval):
        return out
    if prim is lax.reduce_sum_p:  # m - 1 additions: error <= (m - 1) u sum |x_i|, not relative to the sum
        x = invals[0]
        m = math.prod(x.lo.shape[a] for a in params["axes"])
        err = lambda e: (m * jnp.finfo(e.dtype).eps) * lax.reduce_sum_p.bind(jnp.abs(e), **params)
        sign = 1.0 if rounding == "outward" else -1.0
        return _directed(Interval(out.lo - sign * err(x.lo), out.hi + sign * err(x.hi)), 1, rounding)
    if prim is lax.integer_pow_p:
        return _directed(out, abs(params["y"]) + 1, rounding)
    k = _ULPS.get(prim, 0)
    return _directed(out, k, rounding) if k else out


def _eval_jaxpr(jaxpr, consts, *args, rounding=None):
    env: dict = {}

    def read(v):
        return v.val if isinstance(v, jcore.Literal) else env[v]

    for var, val in zip(jaxpr.constvars, consts):
        env[var] = val
    for var, val in zip(jaxpr.invars, args):
        env[var] = val
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        if not any(isinstance(v, (Interval, _Unknown)) for v in invals):
            out = eqn.primitive.bind(*invals, **eqn.params)
        elif "jaxpr" in eqn.params or "call_jaxpr" in eqn.params:  # pjit, closed_call, custom_jvp
            inner = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
            out = _eval_jaxpr(inner.jaxpr, inner.consts, *invals, rounding=rounding)
        elif eqn.primitive in _RULES:
            out = _RULES[eqn.primitive](*invals, **eqn.params)
            if rounding is not None:
                out = _rounded(eqn.primitive, out, invals, eqn.params, rounding)
        else:
            raise NoRuleError(eqn.primitive)
        if eqn.primitive.multiple_results:
            for var, val in zip(eqn.outvars, out):
                env[var] = val
        else:
            env[eqn.outvars[0]] = out
    return [read(v) for v in jaxpr.outvars]


def inclusion(f: Callable, rounding: str | None = None) -> Callable:
    """The natural inclusion function of ``f``: ``F(*args)`` with Interval args returns an Interval.

    ``f`` takes positional arrays and returns one array. Arguments that are not ``Interval`` are
    treated as exact. Use inside jit/vmap freely: the jaxpr is traced on the lower endpoints.
    ``rounding``: None (round to nearest), "outward" (contains the real-arithmetic inclusion) or
    "inward" (inside it), see the module docstring.
    """
    if rounding not in ROUNDINGS:
        raise ValueError(f"rounding={rounding!r} is invalid: use one of {ROUNDINGS}")

    def wrapped(*args):
        lows = [a.lo if isinstance(a, Interval) else a for a in args]
        closed = jax.make_jaxpr(f)(*lows)
        (out,) = _eval_jaxpr(closed.jaxpr, closed.consts, *args, rounding=rounding)
        return _iv(out)

    return wrapped
