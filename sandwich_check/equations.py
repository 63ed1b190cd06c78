"""A user's plant as its certificate file carries it: h and g of (2.1) as the text of their jaxprs
(``jax.make_jaxpr`` of (x, pv) -> scalar in float64, with the values of its constants), read and
evaluated here with rules of this package's own.

The law bounds h and g over a box Q x P by the natural interval extension of that program: each
primitive by its exact image, in program order (a comparison's value unknown, so a select takes
the hull of its cases). ``Program.interval`` evaluates the same program on intervals of real
numbers, rounded outward (OUT) or inward (IN, ``arith``), so it brackets what the law computes in
real arithmetic; ``Program.point`` evaluates it in float64, for the counterexample's replay. A
primitive without a rule here, or text this reader does not know, is ``CannotCheck``: never
"holds".
"""

from __future__ import annotations

import ast
import re

import numpy as np

from . import arith
from .arith import IN, OUT, dn, up
from .errors import CannotCheck

_BINDER = re.compile(r"\s*([A-Za-z_]\w*):(\w+)\[([\d,\s]*)\]")
_LITERAL = re.compile(r"\s*(-?(?:\d[\w.+-]*|inf|nan)|True|False):(\w+)\[\]")
_VAR = re.compile(r"\s*([A-Za-z_]\w*)(?![\w:])")
_WORD = re.compile(r"\s*([A-Za-z_]\w*)")
_DEPTH = {"[": 1, "{": 1, "(": 1, "]": -1, "}": -1, ")": -1}  # brackets, for a parameter list's extent


class _Unknown:
    """A comparison's value over an interval: not known."""


UNKNOWN = _Unknown()


class Program:
    """One jaxpr: its constants' and inputs' names and ranks, its equations (out, rank, primitive,
    parameters, arguments) and its outputs; arguments are names or literal floats."""

    def __init__(self, text: str, consts=()):
        self.text, self.at, self.values = text, 0, [np.asarray(c, float) for c in consts]
        try:
            self._lambda()
        except (AttributeError, IndexError, KeyError, TypeError, ValueError, SyntaxError) as e:
            raise CannotCheck(
                f"the plant's equations are not jaxpr text this checker reads ({type(e).__name__} near character {self.at})"
            ) from None

    # ---------------------------------------------------------------- reading
    def _take(self, pattern):
        m = pattern.match(self.text, self.at)
        if m:
            self.at = m.end()
        return m

    def _expect(self, token: str):
        rest = self.text[self.at :].lstrip()
        if not rest.startswith(token):
            raise ValueError(f"expected {token!r}")
        self.at = len(self.text) - len(rest) + len(token)

    def _binders(self):
        out = []
        while m := self._take(_BINDER):
            out.append((m[1], len([d for d in m[3].split(",") if d.strip()])))
        return out

    def _lambda(self):
        self._expect("{")
        self._expect("lambda")
        self.consts = self._binders()
        self._expect(";")
        self.inputs = self._binders()
        self._expect(".")
        self._expect("let")
        self.eqns = []
        while not self.text[self.at :].lstrip().startswith("in "):
            outs = self._binders()
            self._expect("=")
            prim = self._take(_WORD)[1]
            params = self._params() if self.text.startswith("[", self.at) else {}
            args = []
            while True:
                if m := self._take(_LITERAL):
                    args.append(float({"True": 1, "False": 0}.get(m[1], m[1])))
                elif (m := _VAR.match(self.text, self.at)) and m[1] != "in":
                    self.at = m.end()
                    args.append(m[1])
                else:
                    break
            if len(outs) != 1:
                raise CannotCheck(f"the plant's equations: {prim} has {len(outs)} outputs; this checker reads one per equation")
            self.eqns.append((*outs[0], prim, params, args))
        self._expect("in")
        self._expect("(")
        self.outputs = []
        while not self.text[self.at :].lstrip().startswith(")"):
            m = self._take(_LITERAL) or self._take(_VAR)
            self.outputs.append(float(m[1]) if m.re is _LITERAL else m[1])
            self._take(re.compile(r"\s*,"))
        self._expect(")")
        self._expect("}")
        if len(self.outputs) != 1:
            raise ValueError(f"{len(self.outputs)} outputs, not one")

    def _params(self) -> dict:
        """``[k=v ...]``: the values as Python literals, a nested jaxpr as a Program, else text."""
        depth, start = 0, self.at
        for i in range(self.at, len(self.text)):
            depth += _DEPTH.get(self.text[i], 0)
            if depth == 0:
                break
        body, self.at = self.text[start + 1 : i], i + 1
        params, key, depth, begin = {}, None, 0, 0
        for j, ch in enumerate(body + " "):
            depth += _DEPTH.get(ch, 0)
            if ch == "=" and depth == 0 and key is None:
                key, begin = body[begin:j].strip(), j + 1
            elif ch.isspace() and depth == 0 and key is not None and body[begin:j].strip():
                value = body[begin:j].strip()
                params[key] = Program(value) if key == "jaxpr" else _literal(value)
                key, begin = None, j + 1
        return params

    # ---------------------------------------------------------------- evaluating
    def interval(self, x, pv, mode):
        """The program's output over x = (lo, hi) (arrays (..., n)) and pv = (lo, hi) (arrays (k,)):
        an interval that holds (OUT) or lies inside (IN) its real natural interval extension."""
        return self._run([_point(c) for c in self.values] + [x, pv], _IntervalRules(mode))

    def point(self, x, pv):
        """The program's output at the point x, pv, in float64."""
        return self._run([*self.values, np.asarray(x, float), np.asarray(pv, float)], _PointRules())

    def _run(self, args, rules):
        names = self.consts + self.inputs
        if len(args) != len(names):
            raise CannotCheck(f"the plant's equations take {len(names)} arguments, not the {len(args)} of (consts, x, p)")
        env = {name: a for (name, _), a in zip(names, args)}
        rank = dict(names)
        for out, r, prim, params, argv in self.eqns:
            vals = [env[a] if isinstance(a, str) else rules.constant(a) for a in argv]
            ranks = [rank.get(a, 0) if isinstance(a, str) else 0 for a in argv]
            env[out], rank[out] = rules.apply(prim, params, vals, ranks, r), r
        (res,) = self.outputs
        return env[res] if isinstance(res, str) else rules.constant(res)


def _literal(value: str):
    try:
        return ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return value


def _point(v):
    v = np.asarray(v, float)
    return v, v


def _index(prim, params, a, r):
    """The structural primitives on an array whose last r axes are the variable's (the rest: cells)."""
    if prim == "slice":
        steps = params.get("strides") or (1,) * r
        cut = tuple(slice(s, e, k) for s, e, k in zip(params["start_indices"], params["limit_indices"], steps))
        return a[(Ellipsis, *cut)]
    if prim == "squeeze":
        return np.squeeze(a, axis=tuple(d - r for d in params["dimensions"]))
    if prim == "reshape" and params.get("dimensions") is None:
        return a.reshape(a.shape[: a.ndim - r] + tuple(params["new_sizes"]))
    if prim == "broadcast_in_dim":
        batch, shape = a.shape[: a.ndim - r], tuple(params["shape"])
        full = [1] * len(shape)
        for k, d in enumerate(params["broadcast_dimensions"]):
            full[d] = a.shape[len(batch) + k]
        return np.broadcast_to(a.reshape(batch + tuple(full)), batch + shape)
    raise CannotCheck(f"the plant's equations use {prim}{params}: this checker has no rule for it")


_STRUCTURAL = ("slice", "squeeze", "reshape", "broadcast_in_dim")
_COMPARE = {"lt": np.less, "le": np.less_equal, "gt": np.greater, "ge": np.greater_equal, "eq": np.equal, "ne": np.not_equal}
_NESTED = ("jit", "pjit", "closed_call")


class _PointRules:
    """float64 at a point."""

    _FN = {
        "add": np.add,
        "sub": np.subtract,
        "mul": np.multiply,
        "div": np.divide,
        "max": np.maximum,
        "min": np.minimum,
        "neg": np.negative,
        "abs": np.abs,
        "sin": np.sin,
        "cos": np.cos,
        "exp": np.exp,
        "tanh": np.tanh,
        "log": np.log,
        "sqrt": np.sqrt,
        "square": np.square,
        **_COMPARE,
    }

    def constant(self, v):
        return np.float64(v)

    def apply(self, prim, params, vals, ranks, r):
        if prim in self._FN:
            return self._FN[prim](*vals)
        if prim == "integer_pow":
            return vals[0] ** int(params["y"])
        if prim in ("convert_element_type", "copy"):
            return np.asarray(vals[0], float)
        if prim == "select_n":
            return np.choose(np.asarray(vals[0], int), np.broadcast_arrays(*vals[1:]))
        if prim in _NESTED:
            return params["jaxpr"]._run(vals, self)
        return _index(prim, params, np.asarray(vals[0]), ranks[0])


class _IntervalRules:
    """Real intervals, rounded outward (OUT) or inward (IN): each primitive's exact image."""

    def __init__(self, mode):
        self.mode = mode

    def constant(self, v):
        return _point(v)

    def apply(self, prim, params, vals, ranks, r):
        m = self.mode
        if prim in _COMPARE:
            return UNKNOWN
        if prim in _NESTED:
            return params["jaxpr"]._run(vals, self)
        if prim == "select_n":  # the case is unknown: the hull of the cases, as the law takes it
            if any(v is UNKNOWN for v in vals[1:]):
                raise CannotCheck("the plant's equations select between comparisons: this checker has no rule for it")
            if vals[0] is not UNKNOWN:
                raise CannotCheck("the plant's equations select on a number: this checker has no rule for it")
            cases = vals[1:]
            return np.minimum.reduce([c[0] for c in cases]), np.maximum.reduce([c[1] for c in cases])
        if prim in ("convert_element_type", "copy"):
            return (np.float64(0.0), np.float64(1.0)) if vals[0] is UNKNOWN else vals[0]  # a comparison as a number: 0 or 1
        if any(v is UNKNOWN for v in vals):
            raise CannotCheck(f"the plant's equations apply {prim} to a comparison: this checker has no rule for it")
        if prim in _STRUCTURAL:
            return tuple(_index(prim, params, np.asarray(e), ranks[0]) for e in vals[0])
        if prim in ("add", "sub", "mul"):
            return getattr(arith, prim)(vals[0], vals[1], m)
        if prim == "div":
            return arith.mul(vals[0], _reciprocal(vals[1], m), m)
        if prim == "neg":
            return arith.neg(vals[0])
        if prim in ("max", "min"):
            fn = np.maximum if prim == "max" else np.minimum
            return fn(vals[0][0], vals[1][0]), fn(vals[0][1], vals[1][1])
        if prim == "abs":
            (lo, hi), straddles = vals[0], (vals[0][0] <= 0) & (vals[0][1] >= 0)
            return np.where(straddles, 0.0, np.minimum(np.abs(lo), np.abs(hi))), np.maximum(np.abs(lo), np.abs(hi))
        if prim in ("sin", "cos"):
            return getattr(arith, prim)(vals[0], m)
        if prim in ("exp", "tanh", "sqrt"):
            return arith.increasing(vals[0], getattr(np, prim), m)
        if prim == "log":  # the law's rule: -inf where the box reaches 0 or below
            lo, hi = arith.increasing(vals[0], np.log, m)
            return np.where(vals[0][0] <= 0, -np.inf, lo), hi
        if prim in ("integer_pow", "square"):
            return _integer_pow(vals[0], int(params.get("y", 2)), m)
        raise CannotCheck(f"the plant's equations use {prim}: this checker has no rule for it")


def _reciprocal(a, mode):
    """1/x over [lo, hi] (the law's rule: the whole line where it holds 0)."""
    lo, hi = a
    straddles = (lo <= 0) & (hi >= 0)
    with np.errstate(divide="ignore"):
        r_lo, r_hi = (dn(1.0 / hi), up(1.0 / lo)) if mode == OUT else (up(1.0 / hi), dn(1.0 / lo))
    return np.where(straddles, -np.inf, r_lo), np.where(straddles, np.inf, r_hi)


def _power(t, y: int, r):
    """t^y for t >= 0, each product rounded by r (up or dn): a bound on that side."""
    p = t
    for _ in range(y - 1):
        p = r(p * t)
    return p


def _integer_pow(a, y: int, mode):
    """x^y over [lo, hi], its exact image (the law's rule): 1 for y = 0, (1/x)^-y for y < 0, the
    ends' powers for odd y (increasing), and from min |x| (0 where it holds 0) to max |x| for even y."""
    if y == 0:
        return _point(np.ones_like(a[0]))
    if y < 0:
        return _integer_pow(_reciprocal(a, mode), -y, mode)
    lo, hi = a
    low, high = (dn, up) if mode == OUT else (up, dn)
    if y % 2:  # odd: -(|x|^y) below 0, rounded the other way
        end = lambda t, r, other: np.where(t < 0, -_power(np.abs(t), y, other), _power(np.abs(t), y, r))
        res = end(lo, low, high), end(hi, high, low)
    else:
        straddles = (lo <= 0) & (hi >= 0)
        small = np.where(straddles, 0.0, np.minimum(np.abs(lo), np.abs(hi)))
        res = np.where(straddles, 0.0, _power(small, y, low)), _power(np.maximum(np.abs(lo), np.abs(hi)), y, high)
    return arith.emptied(*res) if mode == IN else res
