"""The certificate: for EVERY parameter in the set, the SAMPLED closed loop keeps s in [-Lam2, Lam1]
(docs/design.md section 8), or a real point where the argument fails, or "undecided".

The paper's argument (Lemma 2, Theorems 3 and 4) as three one-step lemmas about one control period
Ts with the command held, proven by interval arithmetic over boxes ("cells") of measurements y,
pieces of the held command v, every state consistent with y and every p in P:

- UP (s_max(y) < 0, v = theta1 K_r > 0): inf S >= 0 over the period (>= eta when dt = 0), so s rises
  and s_{k+1} <= s_max + Ts sup S;
- ZERO (s_min <= 0 <= s_max, v = 0): s_{k+1} in [s_min + Ts inf S, s_max + Ts sup S];
- DOWN (s_min(y) > 0): symmetric to UP,

with S = sum_{i<n} c_i x_{i+1} + c_n (h + g u) the derivative of s (2.5) under the held input u.
By induction on the samples, once |s_k| <= eps(y_k), s stays in [-Lam2, Lam1] (Lam = the largest
of eps^max and the cells' bounds on s over the next period).

Soundness: float64 with outward rounding everywhere (every interval result widened by the ulps it
rounds, ``_interval.inclusion(rounding="outward")``), transcendental functions trusted to 1 ulp;
the law's gains come from the law's own code (``law_gains``) on an inner box Q_in (a lower bound
of the gain the controller computes anywhere in the cell, with inward rounding) and the outer box
Q_out (an upper bound); the gains are further widened by GAIN_RTOL, which covers the controller's
own float32 evaluation of the law. The plant's h and g enter S through their natural inclusions;
a hand-written ``Plant.bound`` enters only through the law's gains, as the controller uses it.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import numbers
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._bounds import flat_params
from ._interval import Interval, NoRuleError, inclusion, round_down as _dn, round_up as _up
from ._laws import law_gains, measured_box
from ._measurement import sliding_bounds
from ._scenario import Scenario, SetsError, check_positive_sets

UP, ZERO, DOWN = 1, 0, -1
CASE_NAMES = {UP: "UP", ZERO: "ZERO", DOWN: "DOWN"}
STATUSES = ("certified", "falsified", "undecided")  # certify() itself never falsifies: see _margin
# Relative widening of the gains: the controller's float32 law differs from the float64 one by up to
# 1.49e-5 relative (measured near x1 = +-pi, where float32 sin loses digits; tests/test_certify_soundness.py)
GAIN_RTOL = 3e-5
CASE_TOL = 1e-5  # a cell may take a case if its s_min/s_max is within this of the sign test (float32 decisions)
OBSERVER_ULPS = 8  # float32 rounding of (4.5) and its observer per DOWN sample, in ulps of the largest command
STREAK_MAX = 1_000_000  # DOWN samples a streak bound follows at most (beyond: no bound proven)
U_PIECE = 5.0  # initial width of the pieces of the held command (docs/design.md section 8)
ENCLOSURE_ROUNDS = 6  # rounds of the a-priori enclosure iteration before a cell is given up
REGION_ROUNDS = 4  # rounds of the n = 2 region iteration X -> Lam -> X
BATCH = 2048  # cells per vmapped evaluation (larger batches compiled slower on the CPU, no faster to run)
DIAGNOSTIC_ITEMS = 32  # failed cells searched for a point where the lemma is false, per round
# The kernels are compiled without XLA's backend optimisations: on the 2-core CPU this compiled 3x
# faster (6 s against 19 s under load) and ran 2x slower (0.026 s per batch), the same results.
_JIT = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


@dataclasses.dataclass(frozen=True)
class Certificate:
    """The result of :func:`certify` (field names are a contract).

    ``status``: "certified" (every lemma proven: for every p in P, once |s_k| <= eps(y_k), s stays
    in [-lam2, lam1] while the state is in the region) or "undecided" (``reason`` says why;
    ``diagnostic``, when set, is a real point where a one-step lemma's sign is wrong: a place where
    the proof fails, NOT a trajectory that leaves the layer, docs/design.md section 11).
    ``eta_up``/``eta_down``: the smallest proven s' on UP cells and -s' on DOWN cells.
    ``region``: the bounding box (lo, hi) of the states the lemmas were proven on; for a derived
    region (n = 2) the region itself is the parallelogram |x1| <= ``region[1][0]``,
    |s| <= ``region_s`` (``region_s`` is inf for a user box). ``region_proven``: the region was
    derived (n = 2) and closed, not given.
    ``cells``: cell evaluations; ``undecided_cells``: cells left unproven. ``cell_boxes``: the
    final cells, {"proven": ..., "undecided": ...}, each a dict of arrays: ``ylo``, ``yhi``,
    ``cls`` (sign class of y per channel), ``case`` (1 UP, 0 ZERO, -1 DOWN), the command piece
    ``v_a``, ``v_b`` (absolute |v| range); proven cells also ``v_lo``, ``v_hi`` (the piece
    intersected with the cell's own |v| range: what was proven) and their
    ``lam1``, ``lam2`` bounds on s after one period. A ``certify_layer`` certificate has instead
    the fixpoint's grid: ``reach`` (the visited cells), ``x1_edges``, ``s_edges`` and ``v_down``
    (per column of x1, the bound of |v| on its DOWN samples); after a branch and bound over P
    (``boxes`` > 1) those of its leaf on the finest grid, and ``boxes``: every certified box of P
    ({flat name: [lo, hi]}).
    """

    status: str
    lam1: float
    lam2: float
    eps1_max: float
    eps2_max: float
    eta_up: float
    eta_down: float
    region: tuple
    region_proven: bool
    cells: int
    undecided_cells: int
    diagnostic: dict | None
    seconds: float
    dt: float = 0.0
    spread: float = 1.0
    reason: str = ""
    v_bounds: tuple = (math.nan, math.nan)  # largest |v| on UP / DOWN cells: theta K over the region, or the observer's bound (4.5)
    region_s: float = math.inf
    spreads: tuple = ()  # ((name, spread), ...) where a parameter's set is scaled apart from ``spread``
    cell_boxes: dict = dataclasses.field(default_factory=dict, repr=False)
    boxes: int = 1  # certify_layer: the boxes of P a fixpoint ran on (a branch and bound over P; 1: P at once)

    @property
    def allowance(self) -> tuple[float, float]:
        """The certified sampling allowance (Lam1 - eps1^max, Lam2 - eps2^max)."""
        return self.lam1 - self.eps1_max, self.lam2 - self.eps2_max

    def claim(self) -> str:
        """What was proven, as a sentence: the property, the parameter set, the states and the
        period; for "undecided", that it was not proven and why (``reason``)."""
        band = self.eps1_max
        layer = "reach" in self.cell_boxes  # a certify_layer certificate: the band from every start in the layer
        scale = "" if self.spread == 1 else f" scaled by {self.spread:g}"
        scale += "".join(f", {name}'s by {v:g}" for name, v in self.spreads)
        params = f"every parameter in the design set{scale}"
        if self.boxes > 1:
            leaves = len(self.cell_boxes.get("boxes", ())) if self.status == "certified" else 0
            params += (
                f" (a branch and bound over P: {leaves} boxes cover it, of {self.boxes} tried)"
                if leaves
                else f" ({self.boxes} boxes of P tried)"
            )
        when = f"at every later sample (dt = {self.dt:g} s)" if self.dt > 0 else "for all later t (the continuous-time theorem, dt = 0)"
        if layer:
            what = f"every trajectory that starts in the layer (|s(x0)| <= eps(y(x0))) stays in the band [-{band:.4g}, {band:.4g}] {when}"
        else:
            bound = f"[-{self.lam2:.4g}, {self.lam1:.4g}]" if self.status == "certified" else "some band [-Lam2, Lam1]"
            lo, hi = self.region
            states = (
                f"the parallelogram |x1| <= {hi[0]:.4g}, |s| <= {self.region_s:.4g}"
                if math.isfinite(self.region_s)
                else "the box " + " x ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(lo, hi))
            )
            how = "derived and closed" if self.region_proven else "derived, not closed" if math.isfinite(self.region_s) else "given"
            what = f"once |s_k| <= eps(y_k), s stays in {bound} {when}, for states in {states} ({how})"
        if self.status == "certified":
            return f"Proven for {params}: {what}."
        return f"Not proven ({self.status}) for {params}: that {what}. Why: {self.reason}."

    def witness(self) -> str | None:
        """The diagnostic point in words (where the proof fails; not a trajectory that leaves the
        layer), or None."""
        d = self.diagnostic
        if d is None:
            return None
        if "s_over_period" in d:  # certify_layer: the cell whose one-period image leaves the band
            return (
                f"a {d['case']} cell x1 in [{d['x1'][0]:.4g}, {d['x1'][1]:.4g}], s in [{d['s'][0]:.4g}, {d['s'][1]:.4g}] "
                f"whose one-period image reaches s in [{d['s_over_period'][0]:.4g}, {d['s_over_period'][1]:.4g}], outside the band"
            )
        vec = lambda v: "(" + ", ".join(f"{a:.4g}" for a in v) + ")"
        params = ", ".join(f"{k} = {v:.4g}" for k, v in d["p"].items())
        up, down = ("s' >= eta", "s' <= -eta") if self.dt == 0 else ("s' >= 0", "s' <= 0")  # the reaching condition; sampled: the right way
        needs = {"UP": f"s below the layer must rise, {up}", "DOWN": f"s above the layer must fall, {down}"}.get(d["case"], "")
        return (
            f"the one-step {d['case']} lemma ({needs}) is false at the real point y = {vec(d['y'])}, x = {vec(d['x'])}, "
            f"with {params} and u = {d['u']:.4g}: s' = {d['s_dot']:+.4g} there; this proof cannot succeed on this region, "
            "but it is not a trajectory that leaves the layer"
        )

    def __str__(self) -> str:
        lines = [self.claim()]
        if self.status == "certified" and math.isfinite(self.eta_up):
            lines.append(f"Reaching margins proven: eta_up = {self.eta_up:.4g}, eta_down = {self.eta_down:.4g}.")
        if (w := self.witness()) is not None:
            lines.append(f"Witness: {w}.")
        lines.append(f"{self.cells} cell evaluations, {self.undecided_cells} left undecided, {self.seconds:.1f} s.")
        return "\n".join(lines)

    def summary(self) -> dict:
        """Every field but the cell list, JSON-safe (inf as None), with the claim and the witness in words."""
        num = lambda v: float(v) if math.isfinite(v) else None
        return {
            "status": self.status,
            "lam1": num(self.lam1),
            "lam2": num(self.lam2),
            "eps1_max": num(self.eps1_max),
            "eps2_max": num(self.eps2_max),
            "allowance": [num(a) for a in self.allowance],
            "eta_up": num(self.eta_up),
            "eta_down": num(self.eta_down),
            "region": [[float(v) for v in self.region[0]], [float(v) for v in self.region[1]]],
            "region_shape": "parallelogram |x1| <= B1, |s| <= S" if math.isfinite(self.region_s) else "box",
            "region_s": num(self.region_s),
            "region_proven": bool(self.region_proven),
            "cells": int(self.cells),
            "undecided_cells": int(self.undecided_cells),
            "diagnostic": self.diagnostic,
            "seconds": float(self.seconds),
            "dt": float(self.dt),
            "spread": float(self.spread),
            "reason": self.reason,
            "v_bounds": [num(v) for v in self.v_bounds],
            "spreads": dict(self.spreads),
            "boxes": int(self.boxes),
            "claim": self.claim(),
            "witness": self.witness(),
        }


# ------------------------------------------------------------------ float64, directed rounding


def _enclose(v):
    """A real number computed in float64 by numpy: the float64 interval around it."""
    v = np.asarray(v, float)
    return np.nextafter(v, -np.inf), np.nextafter(v, np.inf)


def _dot_c(c, x, r):
    """sum_i c_i x_i (2.5), every operation rounded by r (_dn or _up)."""
    total = r(c[0] * x[..., 0])
    for i in range(1, len(c)):
        total = r(total + r(c[i] * x[..., i]))
    return total


def _rhs(sc: Scenario):
    """(x, pv, u) -> x' of (2.1) with the held input u."""
    h, g = flat_params(sc.plant, sc.plant.h), flat_params(sc.plant, sc.plant.g)
    return lambda x, pv, u: jnp.concatenate([x[1:], jnp.reshape(h(x, pv) + g(x, pv) * u, (1,))])


def _sdot(sc: Scenario):
    """(x, pv, u) -> S, the derivative of s (2.5) under the held input u."""
    h, g = flat_params(sc.plant, sc.plant.h), flat_params(sc.plant, sc.plant.g)
    n = sc.order
    return lambda x, pv, u: sum(sc.c[i] * x[i + 1] for i in range(n - 1)) + sc.c[-1] * (h(x, pv) + g(x, pv) * u)


# ------------------------------------------------------------------ the static numbers of one certificate


class _Ends(NamedTuple):
    """The ends of the box of states consistent with y per channel (3.1)-(3.5), for breakpoints in
    a box (a true set, or the controller's b^ +- rho):

        y > 0: x = y/m_r + b_r;   y < 0: x = y/m_l - b_l;   y = 0: x in [-b_l, b_r].

    ``lo(y, cls, r)`` / ``hi(y, cls, r)`` evaluate an end rounded by r (_dn or _up): both are
    increasing in y on each class, so a cell [ylo, yhi] has the outer box [lo(ylo), hi(yhi)] and
    the inner box [lo(yhi), hi(ylo)] (docs/design.md section 8). The offsets are enclosed in
    float64: row 0 below, row 1 above the real number.
    """

    m_r: np.ndarray
    m_l: np.ndarray
    lo_pos: np.ndarray  # b_r^min
    lo_neg: np.ndarray  # -b_l^max (also the y = 0 lower end)
    hi_pos: np.ndarray  # b_r^max (also the y = 0 upper end)
    hi_neg: np.ndarray  # -b_l^min

    def lo(self, y, cls, r):
        i = 0 if r is _dn else 1
        pos, neg = r(r(y / self.m_r) + self.lo_pos[i]), r(r(y / self.m_l) + self.lo_neg[i])
        return jnp.where(cls > 0, pos, jnp.where(cls < 0, neg, self.lo_neg[i]))

    def hi(self, y, cls, r):
        i = 0 if r is _dn else 1
        pos, neg = r(r(y / self.m_r) + self.hi_pos[i]), r(r(y / self.m_l) + self.hi_neg[i])
        return jnp.where(cls > 0, pos, jnp.where(cls < 0, neg, self.hi_pos[i]))


def _ends(sc: Scenario, br, bl) -> _Ends:
    (br_lo, br_hi), (bl_lo, bl_hi) = br, bl
    enc = lambda v: np.stack(_enclose(v))
    return _Ends(
        np.asarray(sc.m_r, float), np.asarray(sc.m_l, float), enc(br_lo), enc(-np.asarray(bl_hi)), enc(br_hi), enc(-np.asarray(bl_lo))
    )


class _Sets(NamedTuple):
    """Float64 boxes (outward) of the TRUE sets, scaled by spread: kernel arguments, so a new
    spread needs no new compilation."""

    p_lo: np.ndarray
    p_hi: np.ndarray
    act: dict  # name -> (lo, hi)
    b_r: tuple
    b_l: tuple
    ends: _Ends


def scaled_sets(sc: Scenario, spread: float, spreads=()) -> dict:
    """Every uncertain set of the scenario scaled by ``spread``, or by its own entry of ``spreads``
    ({name: spread}, structured names as in ``Scenario.uncertain_params``)."""
    own = dict(spreads)
    return {k: u.scaled(own.get(k, spread)) for k, u in sc.uncertain_params().items()}


def _true_sets(sc: Scenario, spread: float, spreads=()) -> _Sets:
    sets = scaled_sets(sc, spread, spreads)
    out = lambda name: (np.nextafter(np.asarray(sets[name].lo, float), -np.inf), np.nextafter(np.asarray(sets[name].hi, float), np.inf))
    p = [out(k) for k in sc.plant.param_sets]
    br, bl = out("b_r"), out("b_l")
    return _Sets(np.array([a for a, _ in p]), np.array([b for _, b in p]), {k: out(k) for k in sc.act}, br, bl, _ends(sc, br, bl))


class Region(NamedTuple):
    """The states the lemmas are proven on: the box [lo, hi] and, for n = 2, inside it the
    parallelogram |s| <= s_max with s = c . x (2.5) (s_max = inf: the box alone, a user region)."""

    lo: np.ndarray
    hi: np.ndarray
    c: tuple
    s_max: float = math.inf

    def contains(self, x, tol: float = 0.0) -> np.ndarray:
        """Which states x (..., n) lie in the region (within ``tol``)."""
        x = np.asarray(x, float)
        inside = np.all((x >= self.lo - tol) & (x <= self.hi + tol), axis=-1)
        return inside & (np.abs(x @ np.asarray(self.c, float)) <= self.s_max + tol)


@dataclasses.dataclass(frozen=True)
class _Setup:
    """The static part of a certificate (hashable: the compiled kernels close over it)."""

    sc: Scenario
    dt: float

    @functools.cached_property
    def ctrl_ends(self) -> _Ends:
        """The controller's Q(y): breakpoints b^ +- rho (the law knows only these)."""
        sc = self.sc
        br = (np.asarray(sc.b_r.nominal) - sc.b_r.radius, np.asarray(sc.b_r.nominal) + sc.b_r.radius)
        bl = (np.asarray(sc.b_l.nominal) - sc.b_l.radius, np.asarray(sc.b_l.nominal) + sc.b_l.radius)
        return _ends(sc, br, bl)

    @functools.cached_property
    def eps_max(self) -> float:
        """eps^max = sum_i c_i (width of the widest Q_i, the y = 0 box) (3.9)-(3.11), rounded up."""
        sc = self.sc
        w = (np.asarray(sc.b_r.nominal) + sc.b_r.radius) + (np.asarray(sc.b_l.nominal) + sc.b_l.radius)
        return float(np.nextafter(np.sum(np.asarray(sc.c) * np.nextafter(w, np.inf)), np.inf) * (1 + 1e-14))


# ------------------------------------------------------------------ one cell: the lemma of its case


def enclosure(sts: _Setup, sets: _Sets, x_lo, x_hi, u_lo, u_hi):
    """The one-period a-priori enclosure R (docs/design.md section 8): ``(R, found)``.

    R_{j+1} = X0 + [0, Ts] F(R_j, P, U), from an inflated first guess; once R_{j+1} is inside R_j,
    every trajectory from X0 with u in U and p in P stays in R_{j+1} over the period.
    """
    dt = sts.dt
    p_lo, p_hi = sets.p_lo, sets.p_hi
    f_inc = inclusion(_rhs(sts.sc), rounding="outward")
    P, U = Interval(jnp.asarray(p_lo), jnp.asarray(p_hi)), Interval(u_lo, u_hi)

    def grow(r_lo, r_hi):
        F = f_inc(Interval(r_lo, r_hi), P, U)
        return _dn(x_lo + _dn(dt * jnp.minimum(F.lo, 0.0))), _up(x_hi + _up(dt * jnp.maximum(F.hi, 0.0)))

    def inflate(lo, hi):
        w = 0.1 * (hi - lo) + 1e-12 * (1.0 + jnp.abs(lo) + jnp.abs(hi))
        return lo - w, hi + w

    def round_(_, carry):
        r_lo, r_hi, f_lo, f_hi, done = carry
        n_lo, n_hi = grow(r_lo, r_hi)
        inside = jnp.all((n_lo >= r_lo) & (n_hi <= r_hi))
        take = inside & ~done
        f_lo, f_hi = jnp.where(take, n_lo, f_lo), jnp.where(take, n_hi, f_hi)
        done = done | inside
        g_lo, g_hi = inflate(jnp.minimum(n_lo, r_lo), jnp.maximum(n_hi, r_hi))
        return jnp.where(done, r_lo, g_lo), jnp.where(done, r_hi, g_hi), f_lo, f_hi, done

    r_lo, r_hi = inflate(*grow(x_lo, x_hi))
    _, _, f_lo, f_hi, done = jax.lax.fori_loop(0, ENCLOSURE_ROUNDS, round_, (r_lo, r_hi, r_lo, r_hi, jnp.zeros((), bool)))
    return (f_lo, f_hi), done


FULL_PIECE = (0.0, math.inf)  # the first piece of the held command: every |v|


def piece_ends(mag_lo, mag_hi, v_a, v_b):
    """The |v| a piece [v_a, v_b] (absolute) covers in a cell whose law commands |v| in
    [mag_lo, mag_hi]: their intersection (empty when the first end exceeds the second). Absolute
    ranges, so that the pieces of a cell still cover its command range after a y-split."""
    return jnp.maximum(mag_lo, v_a), jnp.minimum(mag_hi, v_b)


def carried_piece(items: dict, a, b):
    """The piece a child of a cell inherits: the evaluated absolute range [a, b] of its parent
    (``a``, ``b`` are FULL_PIECE where the parent's gains did not bound its command)."""
    return np.asarray(a, float), np.asarray(b, float)


def cut_pieces(a, b, n):
    """``n`` pieces covering [a, b] (the evaluated piece), as absolute ranges ``(v_a, v_b)``; the
    first starts at a and the last ends at b exactly, and neighbours share their end."""
    rep = np.repeat(np.arange(len(n)), n)
    k = np.concatenate([np.arange(m) for m in n]) if len(n) else np.zeros(0, int)
    a, b, m = a[rep], b[rep], n[rep]
    with np.errstate(invalid="ignore"):  # an uncut infinite piece (n = 1) never takes the middle branch
        edge = lambda j: np.where(j <= 0, a, np.where(j >= m, b, a + (b - a) * j / m))
        return rep, edge(k), edge(k + 1)


def _region_clip(c, x_lo, x_hi, s_a, s_b):
    """The box [x_lo, x_hi] cut to the strip s_a <= s <= s_b (n = 2; the parallelogram of
    docs/design.md section 8 is s_a = -S, s_b = S), rounded outward:
    x2 in [(s_a - c1 x1_hi)/c2, (s_b - c1 x1_lo)/c2], then x1 likewise from x2."""
    if len(c) != 2:
        return x_lo, x_hi
    c1, c2 = float(c[0]), float(c[1])
    x2_lo = jnp.maximum(x_lo[1], _dn(_dn(s_a - _up(c1 * x_hi[0])) / c2))
    x2_hi = jnp.minimum(x_hi[1], _up(_up(s_b - _dn(c1 * x_lo[0])) / c2))
    x1_lo = jnp.maximum(x_lo[0], _dn(_dn(s_a - _up(c2 * x2_hi)) / c1))
    x1_hi = jnp.minimum(x_hi[0], _up(_up(s_b - _dn(c2 * x2_lo)) / c1))
    return jnp.stack([x1_lo, x2_lo]), jnp.stack([x1_hi, x2_hi])


def _cell(sts: _Setup, sets: _Sets, ylo, yhi, cls, case, v_a, v_b, x_reg_lo, x_reg_hi, s_a, s_b, vup_hi, vdn_hi):
    """One cell (y-box x piece [v_a, v_b] of |v|) under one case, for the true states in the box
    [x_reg_lo, x_reg_hi] with s in [s_a, s_b]: its lemma and its one-period bounds."""
    sc, dt = sts.sc, sts.dt
    c = np.asarray(sc.c)
    ce, te = sts.ctrl_ends, sets.ends
    # the controller's boxes: outer hull and inner intersection of Q(y) over the cell
    q_out = (ce.lo(ylo, cls, _dn), ce.hi(yhi, cls, _up))
    q_in = (ce.lo(yhi, cls, _up), ce.hi(ylo, cls, _dn))
    in_ok = jnp.all(q_in[0] <= q_in[1])
    smax_lo, smax_hi = _dot_c(c, q_in[1], _dn), _dot_c(c, q_out[1], _up)
    smin_lo, smin_hi = _dot_c(c, q_out[0], _dn), _dot_c(c, q_in[0], _up)
    possible = jnp.where(
        case == UP, smax_lo < CASE_TOL, jnp.where(case == DOWN, smin_hi > -CASE_TOL, (smin_lo <= CASE_TOL) & (smax_hi >= -CASE_TOL))
    )
    # the TRUE states consistent with the cell (breakpoints in their true sets), inside the region
    x_lo = jnp.maximum(te.lo(ylo, cls, _dn), x_reg_lo)
    x_hi = jnp.minimum(te.hi(yhi, cls, _up), x_reg_hi)
    x_lo, x_hi = _region_clip(c, x_lo, x_hi, s_a, s_b)
    nonempty = jnp.all(x_lo <= x_hi)
    # the law's own gains: K(Q_in) <= K(Q(y)) <= K(Q_out) for every y in the cell (isotonicity)
    g_in, g_out = law_gains(q_in, sc, rounding="inward"), law_gains(q_out, sc, rounding="outward")
    theta1, theta2 = sc.theta
    lo_r, lo_l = _dn(_dn(theta1 * g_in.K_r) * (1 - GAIN_RTOL)), _dn(_dn(theta2 * g_in.K_l) * (1 - GAIN_RTOL))
    hi_r, hi_l = _up(_up(theta1 * g_out.K_r) * (1 + GAIN_RTOL)), _up(_up(theta2 * g_out.K_l) * (1 + GAIN_RTOL))
    gain_hi = jnp.where(case == UP, hi_r, hi_l)  # theta K from the gains alone
    if is_adaptive(sc):  # (4.5): v is the running max, bounded over the region
        hi_r, hi_l = jnp.maximum(hi_r, vup_hi), jnp.maximum(hi_l, vdn_hi)
    mag_lo, mag_hi = jnp.where(case == UP, lo_r, lo_l), jnp.where(case == UP, hi_r, hi_l)
    gains_ok = (case == ZERO) | (in_ok & (mag_lo > 0) & jnp.isfinite(mag_lo) & jnp.isfinite(mag_hi) & (mag_hi >= mag_lo))
    if dt == 0:  # continuous time: x is the sample's state, and S grows with u (g > 0): the least |v| decides
        a = b = mag_lo
        in_piece = jnp.ones((), bool)
    else:
        a, b = piece_ends(mag_lo, mag_hi, v_a, v_b)
        # an empty piece: the law commands no |v| of it here (NaN gains are no empty piece: they fail)
        in_piece = (case == ZERO) | ~gains_ok | (a <= b)
    va = jnp.where(case == UP, a, jnp.where(case == DOWN, -b, 0.0))
    vb = jnp.where(case == UP, b, jnp.where(case == DOWN, -a, 0.0))
    u_lo, u_hi = sc.actuator.input_set(sets.act, case, va, vb)  # every output for a held v in [va, vb]
    p_lo, p_hi = sets.p_lo, sets.p_hi
    P = Interval(jnp.asarray(p_lo), jnp.asarray(p_hi))
    if dt == 0:
        (r_lo, r_hi), found = (x_lo, x_hi), jnp.ones((), bool)
        g_pos = inclusion(flat_params(sc.plant, sc.plant.g), rounding="outward")(Interval(r_lo, r_hi), P).lo > 0
    else:
        (r_lo, r_hi), found = enclosure(sts, sets, x_lo, x_hi, u_lo, u_hi)
        g_pos = jnp.ones((), bool)
    S = inclusion(_sdot(sc), rounding="outward")(Interval(r_lo, r_hi), P, Interval(u_lo, u_hi))
    margin = sc.eta if dt == 0 else 0.0  # dt = 0: the reaching condition of Theorems 3/4 itself
    lemma = jnp.where(case == UP, S.lo >= margin, jnp.where(case == DOWN, S.hi <= -margin, True))
    bounds_ok = found & gains_ok & g_pos & jnp.isfinite(S.lo) & jnp.isfinite(S.hi)
    ok = bounds_ok & lemma
    status = jnp.where(possible & nonempty & in_piece, jnp.where(ok, 1, 2), 0).astype(jnp.int8)
    s_lo, s_hi = jnp.maximum(_dot_c(c, x_lo, _dn), s_a), jnp.minimum(_dot_c(c, x_hi, _up), s_b)
    lam1 = _up(s_hi + _up(jnp.maximum(0.0, dt * S.hi)))  # s over the next period, from above
    lam2 = _up(-s_lo + _up(jnp.maximum(0.0, -dt * S.lo)))
    lam1 = jnp.where(case == DOWN, -jnp.inf, lam1)  # s falls on DOWN cells, rises on UP cells
    lam2 = jnp.where(case == UP, -jnp.inf, lam2)
    sign_failed = found & gains_ok & ~lemma
    # where to split: the y direction along which S changes most over the cell (a heuristic only)
    centre = lambda lo, hi: jnp.where(jnp.isfinite(lo) & jnp.isfinite(hi), 0.5 * (lo + hi), 0.0)
    grad = jax.grad(_sdot(sc))(centre(x_lo, x_hi), jnp.asarray(0.5 * (p_lo + p_hi)), centre(u_lo, u_hi))
    score = jnp.where(cls != 0, jnp.abs(grad) * (yhi - ylo) / np.minimum(sc.m_r, sc.m_l), -1.0)
    return {
        "status": status,
        "S_lo": S.lo,
        "S_hi": S.hi,
        "lam1": lam1,
        "lam2": lam2,
        "mag_lo": a,
        "mag_hi": b,
        "gain_hi": gain_hi,
        "s_lo": s_lo,
        "s_hi": s_hi,
        "sign_failed": sign_failed,
        "score": score,
        "valid": possible & nonempty & in_piece,  # the law can be in this case and piece here
        "bounds_ok": bounds_ok,  # every enclosure found and finite: the raw bounds are sound
        "gains_ok": gains_ok,  # [mag_lo, mag_hi] bounds the command (else the children start from every |v|)
        "x1_lo": x_lo[0],
        "x1_hi": x_hi[0],
        "r2_lo": r_lo[min(1, sc.order - 1)],  # the period's enclosure of x2
        "r2_hi": r_hi[min(1, sc.order - 1)],
    }


@functools.lru_cache(maxsize=16)
def _batch_kernel(sts: _Setup):
    cell = functools.partial(_cell, sts)
    return _JIT(jax.vmap(cell, in_axes=(None, 0, 0, 0, 0, 0, 0, None, None, None, None, None, None)))


# ------------------------------------------------------------------ diagnostics: real points, true values


def _point_sdot(sts: _Setup, y, x, pv, a1, a2, case):
    """At a real point: the case the law decides from y, its command v (the law's own code, round to
    nearest) and S with the TRUE plant and actuator values (a1, a2 = nu, c_r / c_l or mu, beta)."""
    sc = sts.sc
    s_min, s_max, _, _ = sliding_bounds(*measured_box(sc, y), sc.c)
    gains = law_gains(measured_box(sc, y), sc)
    theta1, theta2 = sc.theta
    v = jnp.where(case == UP, theta1 * gains.K_r, -theta2 * gains.K_l)
    u = sc.actuator.engaged_input(a1, a2, v, case)
    in_case = jnp.where(case == UP, s_max < 0, s_min > 0)
    return _sdot(sc)(x, pv, u), in_case, u


@functools.lru_cache(maxsize=16)
def _diagnostic_kernel(sts: _Setup):
    return _JIT(jax.vmap(functools.partial(_point_sdot, sts)))


def _diagnostic_points(sts: _Setup, true: dict, ylo, yhi, cls, case, region: Region):
    """Candidate real points of a cell: y at 3 levels per channel, breakpoints, plant and actuator
    parameters at the corners of their TRUE sets (``true``: scaled_sets); x consistent with y (2.2)
    and inside the region."""
    sc = sts.sc
    n = sc.order
    levels = []
    for i in range(n):
        if cls[i] == 0:
            levels.append([0.0])
        else:
            w = yhi[i] - ylo[i]
            levels.append([ylo[i] + f * w for f in (1e-6, 0.5, 1 - 1e-6)])
    sets = [true[k] for k in sc.plant.param_sets]
    p_corners = np.array(list(itertools.product(*[(float(u.lo), float(u.hi)) for u in sets])))
    pair = [true[k] for k in sc.actuator.line(case == UP)]
    a_corners = np.array(list(itertools.product((float(pair[0].lo), float(pair[0].hi)), (float(pair[1].lo), float(pair[1].hi)))))
    br, bl = true["b_r"], true["b_l"]
    rows = []
    for y in itertools.product(*levels):
        y = np.array(y)
        choices = []
        for i in range(n):
            if y[i] > 0:
                choices.append([y[i] / sc.m_r[i] + br.lo[i], y[i] / sc.m_r[i] + br.hi[i]])
            elif y[i] < 0:
                choices.append([y[i] / sc.m_l[i] - bl.lo[i], y[i] / sc.m_l[i] - bl.hi[i]])
            else:
                choices.append([-bl.hi[i], br.hi[i]])
        for x in itertools.product(*choices):
            x = np.array(x)
            if region.contains(x):
                rows.append(np.concatenate([y, x]))
    if not rows:
        return None
    yx = np.array(rows)
    grid = np.array(list(itertools.product(range(len(yx)), range(len(p_corners)), range(len(a_corners)))))
    return yx[grid[:, 0], :n], yx[grid[:, 0], n:], p_corners[grid[:, 1]], a_corners[grid[:, 2]]


def _find_diagnostic(sts: _Setup, true: dict, items: dict, order, region: Region) -> dict | None:
    """A real point among the failed cells where the lemma's sign is wrong (the most violated one):
    the one-step argument cannot be proven there (not a counterexample to the layer)."""
    sc = sts.sc
    margin = sc.eta if sts.dt == 0 else 0.0
    pts, owner = [], []
    for j in order:
        got = _diagnostic_points(sts, true, items["ylo"][j], items["yhi"][j], items["cls"][j], int(items["case"][j]), region)
        if got is not None:
            pts.append(got)
            owner.append(np.full(len(got[0]), j))
    if not pts:
        return None
    y, x, pv, a = (np.concatenate([p[i] for p in pts]) for i in range(4))
    owner = np.concatenate(owner)
    case = items["case"][owner].astype(np.int32)
    S, in_case, u = map(np.asarray, _diagnostic_kernel(sts)(y, x, pv, a[:, 0], a[:, 1], case))
    tol = 1e-9 * (1.0 + np.abs(S))
    wrong = np.where(case == UP, margin - S, S + margin)  # > 0: the lemma's sign is wrong
    bad = in_case & (wrong > tol)
    if not bad.any():
        return None
    k = int(np.flatnonzero(bad)[np.argmax(wrong[bad])])
    up = case[k] == UP
    act = sc.actuator.line(up)
    p = {name: float(pv[k, i]) for i, (name, _) in enumerate(sc.plant.params)}
    p.update({act[0]: float(a[k, 0]), act[1]: float(a[k, 1])})
    return {"case": CASE_NAMES[int(case[k])], "y": y[k].tolist(), "x": x[k].tolist(), "p": p, "u": float(u[k]), "s_dot": float(S[k])}


# ------------------------------------------------------------------ branch and bound over the cells


def _initial_cells(sts: _Setup, sets: _Sets, region: Region, width: float) -> dict:
    """Cells covering phi(region) (2.2): per channel y < 0, y = 0 and y > 0 never share a cell."""
    sc = sts.sc
    (br_lo, _), (bl_lo, _) = sets.b_r, sets.b_l
    per_channel = []
    for i in range(sc.order):
        y_min = min(0.0, sc.m_l[i] * (region.lo[i] + bl_lo[i]))
        y_max = max(0.0, sc.m_r[i] * (region.hi[i] - br_lo[i]))
        pieces = [(0.0, 0.0, 0)]
        for lo, hi, cls in ((y_min, 0.0, -1), (0.0, y_max, 1)):
            if hi > lo:
                edges = np.linspace(lo, hi, max(1, math.ceil((hi - lo) / width)) + 1)
                pieces += [(a, b, cls) for a, b in zip(edges[:-1], edges[1:])]
        per_channel.append(pieces)
    combos = list(itertools.product(*per_channel))
    ylo = np.array([[p[0] for p in cmb] for cmb in combos])
    yhi = np.array([[p[1] for p in cmb] for cmb in combos])
    cls = np.array([[p[2] for p in cmb] for cmb in combos], dtype=np.int8)
    m = len(combos)
    cases = np.repeat(np.array([UP, ZERO, DOWN], np.int8)[None], m, 0).reshape(-1)
    rep = lambda a: np.repeat(a, 3, axis=0)
    return {
        "ylo": rep(ylo),
        "yhi": rep(yhi),
        "cls": rep(cls),
        "case": cases,
        "v_a": np.full(3 * m, float(FULL_PIECE[0])),
        "v_b": np.full(3 * m, float(FULL_PIECE[1])),
    }


def _take(items: dict, idx) -> dict:
    return {k: v[idx] for k, v in items.items()}


def _concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _split(sts: _Setup, items: dict, a, b, split_y, score, min_width: float):
    """Children of cells: halves along the y direction of the largest ``score`` among those wider
    than ``min_width``, where ``split_y`` (cells too narrow are returned as left over), and the
    evaluated command piece [a, b] cut into absolute pieces of at most U_PIECE (halved once it is
    that narrow). A child inherits absolute ranges: its own command range lies inside its parent's
    (isotonicity), so the pieces still cover it."""
    w = np.where(items["cls"] != 0, items["yhi"] - items["ylo"], 0.0)
    wide = w > min_width
    splittable = ~split_y | wide.any(axis=1)
    par, sy = _take(items, splittable), split_y[splittable]
    par["v_a"], par["v_b"] = (p[splittable] for p in carried_piece(items, a, b))
    dim = np.argmax(np.where(wide, np.nan_to_num(score, nan=0.0) + 1e-30, -1.0)[splittable], axis=1)
    rows = np.flatnonzero(sy)
    mid = 0.5 * (par["ylo"][rows, dim[rows]] + par["yhi"][rows, dim[rows]])
    low = {k: v.copy() for k, v in par.items()}
    low["yhi"][rows, dim[rows]] = mid
    high = _take(par, rows)
    high["ylo"][np.arange(len(rows)), dim[rows]] = mid
    children = _concat([low, high])
    width = children["v_b"] - children["v_a"]
    cut = (children["case"] != ZERO) & (sts.dt > 0) & np.isfinite(width)
    n_pieces = np.where(cut, np.clip(np.ceil(np.where(cut, width, 0.0) / U_PIECE), 2, 64), 1).astype(int)
    rep, v_a, v_b = cut_pieces(children["v_a"], children["v_b"], n_pieces)
    out = _take(children, rep)
    out["v_a"], out["v_b"] = v_a, v_b
    return out, _take(items, ~splittable)


def _bnb(sts: _Setup, sets: _Sets, true: dict, region: Region, vup_hi, vdn_hi, width0, min_width, max_cells):
    """Branch and bound until every cell is proven, a lemma is found false at a real point, or the
    budget runs out."""
    kernel = _batch_kernel(sts)
    drift = sts.dt > 0 and is_adaptive(sts.sc)
    queue = _initial_cells(sts, sets, region, width0)
    reg, reg_s = (jnp.asarray(region.lo), jnp.asarray(region.hi)), jnp.asarray(region.s_max)
    acc = {"lam1": -np.inf, "lam2": -np.inf, "eta_up": np.inf, "eta_down": np.inf}
    proven, stuck, down = [], [], []
    evaluated, diagnostic = 0, None
    while len(queue["case"]) and evaluated < max_cells and diagnostic is None:
        m = min(len(queue["case"]), BATCH, max_cells - evaluated)
        batch, queue = _take(queue, slice(0, m)), _take(queue, slice(m, None))
        pad = {k: np.concatenate([v, np.repeat(v[:1], BATCH - m, axis=0)]) for k, v in batch.items()}
        out = kernel(sets, pad["ylo"], pad["yhi"], pad["cls"], pad["case"], pad["v_a"], pad["v_b"], *reg, -reg_s, reg_s, vup_hi, vdn_hi)
        out = {k: np.asarray(v)[:m] for k, v in out.items()}
        evaluated += m
        ok, failed = out["status"] == 1, out["status"] == 2
        ok_final = ok & ~((batch["case"] == DOWN) & drift & (out["mag_hi"] - out["mag_lo"] > U_PIECE))
        if ok_final.any():
            acc["lam1"] = max(acc["lam1"], float(out["lam1"][ok_final].max()))
            acc["lam2"] = max(acc["lam2"], float(out["lam2"][ok_final].max()))
            up_ok, dn_ok = ok_final & (batch["case"] == UP), ok_final & (batch["case"] == DOWN)
            if up_ok.any():
                acc["eta_up"] = min(acc["eta_up"], float(out["S_lo"][up_ok].min()))
            if dn_ok.any():
                acc["eta_down"] = min(acc["eta_down"], float((-out["S_hi"][dn_ok]).min()))
                down.append({"mag": out["mag_hi"][dn_ok], "rate": -out["S_hi"][dn_ok], "s_lo": out["s_lo"][dn_ok]})
            extra = {"v_lo": out["mag_lo"], "v_hi": out["mag_hi"], "lam1": out["lam1"], "lam2": out["lam2"]}
            proven.append(_take({**batch, **extra}, ok_final))
        # DOWN pieces of the adaptive rule are cut to U_PIECE even when proven: the streak bound
        # (streak_bounds) needs the decrease as a function of |v|
        refine = ok & ~ok_final
        if failed.any():
            bad = _take(batch, failed)
            sign = out["sign_failed"][failed]
            if sign.any():
                wrong = np.where(batch["case"][failed] == UP, out["S_lo"][failed], -out["S_hi"][failed])
                order = [j for j in np.argsort(wrong) if sign[j]][:DIAGNOSTIC_ITEMS]
                diagnostic = _find_diagnostic(sts, true, bad, order, region)
        again = failed | refine
        if again.any():
            more = _take(batch, again)
            # a parent without valid gains (an empty inner box, NaN) does not bound the command:
            # its children start again from every |v|
            valid = out["gains_ok"][again]
            a = np.where(valid, out["mag_lo"][again], FULL_PIECE[0])
            b = np.where(valid, out["mag_hi"][again], FULL_PIECE[1])
            children, left = _split(sts, more, a, b, failed[again], out["score"][again], min_width)
            stuck.append(left)
            queue = _concat([queue, children]) if len(children["case"]) else queue
    at_min = sum(len(s["case"]) for s in stuck)
    undecided = at_min + len(queue["case"])
    cells = {"proven": _concat(proven) if proven else None, "undecided": _concat([*stuck, queue]) if undecided else None}
    return acc, evaluated, (at_min, len(queue["case"])), diagnostic, cells, down


def _undecided_reason(at_min: int, queued: int, cells: dict, min_width: float) -> str:
    """Which limit stopped the branch and bound, where, and what to try."""
    parts = []
    if at_min:
        parts.append(f"{at_min} cells unproven at the minimum width {min_width:g} (try a smaller min_width)")
    if queued:
        parts.append(f"the cell budget ran out with {queued} cells still queued (try a larger max_cells)")
    box = cells.get("undecided")
    if box is not None:
        lo, hi = box["ylo"].min(axis=0), box["yhi"].max(axis=0)
        parts.append("undecided y in " + ", ".join(f"y{i + 1} [{a:.4g}, {b:.4g}]" for i, (a, b) in enumerate(zip(lo, hi))))
    return "; ".join(parts)


def streak_bounds(dt: float, down: dict, drop: float, base: float, delta: float, n: int = 1, width: float = math.inf) -> np.ndarray:
    """Largest |v| a DOWN sample can get under the adaptive rule (4.5), per column i of x1 of
    ``width`` (the region as one column when n = 1), from the proven DOWN pieces ``down``: arrays
    ``col`` (the column of the piece's cell), ``mag`` (the largest |v| it covers), ``rate`` (its
    proven -sup S), ``r2`` (its sup |x2| over the period) and ``gain`` (its sup theta2 K_l from the
    gains alone; absent: ``base`` bounds them all).

    In a streak of DOWN samples 0..j the observer's left end becomes v + d_min after each, so
    |v_m| >= |v_{m-1}| + delta >= m delta, and |v_j| <= max(base, the streak's gains) + j delta
    (delta = d_max - d_min, widened by the controller's float32 rounding). Sample m lowers s by at
    least Ts psi(m delta), psi: the least rate of the pieces, in the columns the streak can have
    visited, that reach m delta (no piece reaches it: no sample there commands it, by induction
    over the samples), and s falls by at most ``drop`` in a streak. The streak's samples lie within
    j Ts sup|x2| of its last one, so a window of columns around i bounds a short streak with only
    its own pieces; a streak of j samples whose fall exceeds ``drop`` in its window does not exist,
    nor does a longer one in the same window. Returns (n,) bounds; inf where none is proven."""
    mag, rate = np.asarray(down["mag"], float), np.asarray(down["rate"], float)
    if not len(mag):
        return np.full(n, base)
    col = np.asarray(down.get("col", np.zeros(len(mag), int)))
    vmax = max(float(mag.max()), base)
    err = OBSERVER_ULPS * 2.0**-23 * 3.0 * vmax  # ulps of the largest command the bound can give (<= 2 vmax, with room)
    d_lo, d_hi = delta - err, delta + err
    m_max = int(vmax / d_lo) + 2 if d_lo > 0 else STREAK_MAX + 1
    if m_max > STREAK_MAX or not np.all(np.isfinite(mag)):
        return np.full(n, math.inf)
    first_m = np.zeros((n, m_max), float) + np.inf  # rate of a piece at the largest m with m d_lo <= its |v|
    np.minimum.at(first_m, (col, np.floor(mag / d_lo).astype(int)), rate)
    psi = np.minimum.accumulate(first_m[:, ::-1], axis=1)[:, ::-1]  # psi[c, m]: least rate of column c reaching m d_lo
    gain = np.full(n, base)
    if "gain" in down:
        np.maximum.at(gain, col, np.asarray(down["gain"], float))
    reach = float(np.nextafter(dt * float(np.max(down["r2"])), np.inf)) if "r2" in down else math.inf

    def longest(p):  # the last j whose fall sum_{m<j} Ts psi(m) may not exceed drop, per row
        terms = np.nextafter(dt * p, -np.inf)
        finite = np.isfinite(terms)
        t = np.where(finite, np.minimum(terms, 2.0 * abs(drop) + 1.0), 0.0)  # one term past drop ends the streak anyway
        j = np.arange(1, p.shape[1] + 1)
        fall = np.cumsum(t, axis=1) - j * 2.0**-52 * np.cumsum(np.abs(t), axis=1)  # a lower bound of the sum
        fall = np.where(np.logical_or.accumulate(~finite, axis=1), np.inf, fall)
        over = np.concatenate([np.zeros((p.shape[0], 1), bool), fall > drop], axis=1)  # over[:, j]: j samples fell too far
        return np.argmax(over, axis=1) - 1  # psi is inf past the last m: the fall ends over drop

    j_all = int(longest(psi.min(0, keepdims=True))[0])  # any window: the whole region
    psi = psi[:, : j_all + 2]
    rows = np.arange(n)
    longest_j, top, j_prev = np.zeros(n, int), gain.copy(), np.full(n, -1)
    psi_h, gain_h = psi.copy(), gain.copy()
    for h in range(n):
        if h:  # the window of columns i - h .. i + h
            np.minimum(psi_h[h:], psi[:-h], out=psi_h[h:])  # column i - h
            np.minimum(psi_h[:-h], psi[h:], out=psi_h[:-h])  # column i + h
            np.maximum(gain_h[h:], gain[:-h], out=gain_h[h:])
            np.maximum(gain_h[:-h], gain[h:], out=gain_h[:-h])
        if reach == 0:  # the streaks stay in their column
            fits = j_all
        elif math.isfinite(reach) and math.isfinite(width):  # a streak of j samples moves x1 by at most j reach
            fits = j_all if h * width >= j_all * reach else int(h * width / reach * (1 - 1e-12))  # rounded down
        else:  # no bound on the motion: only the whole region holds a streak
            fits = 0
        j_top = np.where((rows - h <= 0) & (rows + h >= n - 1), j_all, fits)
        j = np.minimum(j_top, longest(psi_h))  # the longest streak of j_prev < j <= j_top samples in this window
        new = j > j_prev
        longest_j, top = np.where(new, j, longest_j), np.where(new, gain_h, top)
        j_prev = j_top
        if np.all(j_top >= j_all):
            break
    return top + longest_j * d_hi


# ------------------------------------------------------------------ the public functions


def _check(scenario, dt, spread, spreads, region, min_width, max_cells, width) -> Region | None:
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario={scenario!r} is invalid: give an sj.Scenario (sj.paper_scenario or sj.make_scenario)")
    from ._controllers import PAPER_LAWS

    if not isinstance(scenario.controller, PAPER_LAWS):
        raise ValueError(
            f"controller={scenario.controller.name!r} is invalid: the certificate covers the paper's laws (controller='paper')"
        )
    plant = scenario.plant
    box = lambda m: Interval(*[jax.ShapeDtypeStruct((m,), jnp.float32)] * 2)
    for name in ("h", "g"):  # the lemmas evaluate h and g over boxes themselves: a bound= is not enough
        try:
            jax.eval_shape(inclusion(flat_params(plant, getattr(plant, name))), box(plant.order), box(len(plant.params)))
        except NoRuleError as e:
            raise ValueError(
                f"plant {plant.name!r}: {name}(x, p) uses the primitive '{e.primitive}', which has no interval rule, and the certificate "
                f"needs one for every primitive of h and g (a hand-written bound= serves the Monte Carlo's law only): "
                "write it with the primitives listed in docs/python.md"
            ) from None
    real = lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    if not (real(dt) and dt >= 0):
        raise ValueError(f"dt={dt!r} is invalid: the control period must be a finite number >= 0 (0: the continuous-time theorem)")
    if not (real(spread) and spread > 0):
        raise ValueError(f"spread={spread!r} is invalid: it must be a finite number > 0 (1 = the design set)")
    names = scenario.uncertain_params()
    for name, v in dict(spreads or {}).items():
        if name not in names:
            raise ValueError(f"spreads key {name!r} is invalid: use the uncertain parameters {tuple(names)}")
        if not (real(v) and v > 0):
            raise ValueError(f"spreads[{name!r}]={v!r} is invalid: it must be a finite number > 0")
    if not (isinstance(max_cells, numbers.Integral) and not isinstance(max_cells, bool) and max_cells >= 1):
        raise ValueError(f"max_cells={max_cells!r} is invalid: give an integer >= 1")
    for name, v in (("min_width", min_width), ("cell_width", width)):
        if not (real(v) and v > 0):
            raise ValueError(f"{name}={v!r} is invalid: give a number > 0")
    n = scenario.order
    if region is None:
        if n != 2:
            raise ValueError(
                f"region=None is invalid for an order-{n} plant: give region=(lo, hi), arrays of {n} numbers (derived only for n = 2)"
            )
        return None
    try:
        lo, hi = (np.asarray(r, float) for r in region)
    except (TypeError, ValueError):
        raise ValueError(f"region={region!r} is invalid: give (lo, hi), two arrays of {n} numbers") from None
    if lo.shape != (n,) or hi.shape != (n,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise ValueError(f"region={region!r} is invalid: give (lo, hi), two arrays of {n} finite numbers with lo < hi")
    return Region(lo, hi, scenario.c)


def region_n2(sc: Scenario, S: float) -> Region:
    """docs/design.md section 8: |s| <= S for all t and x1' = (s - c1 x1)/c2 give |x1| <= B1 =
    max(|x1(0)|, S/c1): the parallelogram |x1| <= B1, |s| <= S (rounded up), in the box
    |x2| <= (S + c1 B1)/c2. Its corners outside |s| <= S are not invariant, so the cells are cut to it."""
    c1, c2 = sc.c
    b1 = np.nextafter(max(abs(sc.x0[0]), np.nextafter(S / c1, np.inf)), np.inf)
    b2 = np.nextafter(np.nextafter(S + np.nextafter(c1 * b1, np.inf), np.inf) / c2, np.inf)
    return Region(np.array([-b1, -b2]), np.array([b1, b2]), sc.c, float(S))


def certify(
    scenario: Scenario,
    *,
    dt: float,
    spread: float = 1.0,
    spreads: dict | None = None,
    region=None,
    min_width: float = 1e-3,
    max_cells: int = 2_000_000,
    cell_width: float = 0.02,
) -> Certificate:
    """Certify the sampled loop (period ``dt``; 0: the continuous-time theorem) for every true
    parameter in the sets scaled by ``spread`` (docs/design.md section 8); ``spreads``
    ({name: spread}, names of ``Scenario.uncertain_params``) scales single sets apart.

    ``region``: the box (lo, hi) of states the lemmas are proven on; derived for n = 2 (the
    parallelogram |x1| <= B1, |s| <= S, and ``region_proven=True`` when the derivation closes),
    required for n >= 3. ``cell_width``: the first width of the y-cells; ``min_width``: the
    narrowest cell before a lemma is given up (then a point where it is false is searched, a
    diagnostic); ``max_cells``: the budget of cell evaluations.
    """
    user_region = _check(scenario, dt, spread, spreads, region, min_width, max_cells, cell_width)
    spreads = tuple(sorted((k, float(v)) for k, v in dict(spreads or {}).items()))
    check_positive_sets(scenario, spread, dict(spreads))
    t_start = time.perf_counter()
    with jax.enable_x64(True):
        cert = _certify(scenario, float(dt), float(spread), spreads, user_region, float(min_width), int(max_cells), float(cell_width))
    return dataclasses.replace(cert, seconds=time.perf_counter() - t_start)


def is_adaptive(sc: Scenario) -> bool:
    """The law of an actuator with memory (the backlash) under the adaptive rule (4.5): its command
    is a running max, not a function of y."""
    return sc.actuator.memory and sc.theta_rule == "adaptive"


def command_bounds(sts: _Setup, sets: _Sets, region: Region, width0: float) -> tuple[float, float, float]:
    """Bounds of the held command over the region, from the sup of the law's gains (every y lies in
    some first cell of width ``width0``): (sup |v| on UP cells, the bound of |v_0| on DOWN cells,
    delta, the growth of the adaptive left command per DOWN sample (4.5)); the actuator gives what
    its engagement point adds (``Actuator.engagement_reach``: nothing for a memoryless one)."""
    sc = sts.sc
    up, _, delta = sc.actuator.engagement_reach()
    K_r_max, K_l_max = _gain_sup(sts, _initial_cells(sts, sets, region, width0))
    vup_hi = max(sc.theta[0] * K_r_max, up) * (1 + GAIN_RTOL)
    base = max(sc.theta[1] * K_l_max * (1 + GAIN_RTOL), streak_start(sc))
    return vup_hi, base, delta


def streak_start(sc: Scenario) -> float:
    """What the adaptive rule (4.5) may add to the first DOWN command of a streak, beyond theta2 K_l
    (``Actuator.engagement_reach``: d_max - min(0, c_r^min); 0 for a memoryless actuator), widened
    as the gains are."""
    return sc.actuator.engagement_reach()[1] * (1 + GAIN_RTOL)


def _certify(sc: Scenario, dt, spread, spreads, user_region, min_width, max_cells, width0) -> Certificate:
    sts, sets, true = _Setup(sc, dt), _true_sets(sc, spread, spreads), scaled_sets(sc, spread, spreads)
    s0 = abs(sum(ci * xi for ci, xi in zip(sc.c, sc.x0)))
    eps = sts.eps_max
    S_reg = max(s0, eps)
    adaptive = is_adaptive(sc)
    vdn_hi = None
    budget, evaluated, reason = max_cells, 0, ""
    for _ in range(REGION_ROUNDS):
        region = user_region if user_region is not None else region_n2(sc, S_reg)
        vup_hi, base, delta = command_bounds(sts, sets, region, width0)
        if vdn_hi is None:
            vdn_hi = 2.0 * base if (adaptive and dt > 0) else base
        acc, n_eval, (at_min, queued), diagnostic, cells, down = _bnb(sts, sets, true, region, vup_hi, vdn_hi, width0, min_width, budget)
        evaluated += n_eval
        budget -= n_eval
        lam1, lam2 = max(eps, acc["lam1"]), max(eps, acc["lam2"])
        complete = diagnostic is None and at_min + queued == 0
        redo = False
        if complete and adaptive and dt > 0:  # the left branch of (4.5) drifts during a DOWN streak
            need = base
            if down:
                pieces = _concat(down)
                s_floor = min(0.0, float(pieces["s_lo"].min()))
                need = float(streak_bounds(sts.dt, pieces, max(S_reg, lam1) - s_floor, base, delta)[0])
            if need > vdn_hi:
                if not math.isfinite(need):
                    complete, reason = False, "the adaptive left-branch command (4.5) is not bounded by the proven DOWN decrease"
                else:
                    vdn_hi, redo = need * 1.1, True
        if complete and user_region is None:
            S_new = max(s0, lam1, lam2)
            if S_new > S_reg:
                S_reg, redo = S_new * 1.02, True
        if not (complete and redo) or budget <= 0:
            break
    else:
        complete, reason = False, f"the region iteration did not close in {REGION_ROUNDS} rounds"
    if complete and redo:
        complete, reason = False, "the budget ran out before the region iteration closed (try a larger max_cells)"
    status = "certified" if complete else "undecided"
    if diagnostic is not None:
        reason = (
            f"the one-step {diagnostic['case']} lemma is false at a real point (diagnostic): s' has the wrong sign there, "
            "so this proof cannot succeed on this region; it is not a trajectory that leaves the layer"
        )
    elif status == "undecided" and not reason:
        reason = _undecided_reason(at_min, queued, cells, min_width)
    return Certificate(
        status=status,
        lam1=lam1 if status == "certified" else math.inf,
        lam2=lam2 if status == "certified" else math.inf,
        eps1_max=eps,
        eps2_max=eps,
        eta_up=acc["eta_up"],
        eta_down=acc["eta_down"],
        region=(np.asarray(region.lo), np.asarray(region.hi)),
        region_proven=user_region is None and status == "certified",
        cells=evaluated,
        undecided_cells=at_min + queued,
        diagnostic=diagnostic,
        seconds=0.0,
        dt=dt,
        spread=spread,
        reason=reason,
        v_bounds=(float(vup_hi), float(vdn_hi)),
        region_s=float(region.s_max),
        spreads=spreads,
        cell_boxes=cells,
    )


@functools.lru_cache(maxsize=16)
def _gain_kernel(sts: _Setup):
    ce = sts.ctrl_ends

    def gains(ylo, yhi, cls):
        g = jax.vmap(lambda a, b, k: law_gains((ce.lo(a, k, _dn), ce.hi(b, k, _up)), sts.sc, rounding="outward"))(ylo, yhi, cls)
        return jnp.max(g.K_r), jnp.max(g.K_l)

    return _JIT(gains)


def _gain_sup(sts: _Setup, cells: dict) -> tuple[float, float]:
    """Upper bounds of K_r, K_l over every y of the region: the largest K on the cells' outer boxes."""
    one = cells["case"] == UP  # each y-cell once
    K_r, K_l = _gain_kernel(sts)(cells["ylo"][one], cells["yhi"][one], cells["cls"][one])
    return float(K_r), float(K_l)


def certified_spread(scenario: Scenario, *, dt: float, tol: float = 0.01, hi: float = 4.0, **options) -> float:
    """The largest spread (to ``tol``) whose enlarged parameter sets still certify: the certified
    robustness margin (bisection; 0.0 if even the smallest spread tried does not certify).
    ``options`` go to :func:`certify` (min_width, max_cells, ...)."""
    if not (isinstance(tol, (int, float)) and 0 < tol < 1):
        raise ValueError(f"tol={tol!r} is invalid: give a number in (0, 1)")

    def ok(s):
        try:
            return certify(scenario, dt=dt, spread=s, **options).status == "certified"
        except SetsError:  # the enlarged sets leave the model (slopes <= 0)
            return False

    lo, up = 0.0, hi
    if ok(1.0):
        lo = 1.0
    else:
        up = 1.0
    while up - lo > tol:
        mid = 0.5 * (lo + up)
        if ok(mid):
            lo = mid
        else:
            up = mid
    return lo
