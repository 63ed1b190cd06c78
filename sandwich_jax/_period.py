"""The one-period enclosure of a cell (docs/design.md section 8): the seam between the plant's
maths and the two certificates that prove things about the sampled loop.

A cell is a box of measurements y (per channel one sign class), a case of the law (UP, ZERO,
DOWN) and a piece [v_a, v_b] of the held command's magnitude. ``one_period`` returns, for every
true parameter in the boxes ``Sets`` and every state consistent with the cell:

- the law's gains on the inner and outer boxes of the controller's Q(y) over the cell (Theorems
  3 and 4, ``law_gains``), so the command's range;
- the actuator's input set for the held command (``Actuator.input_set``);
- the a-priori enclosure R of the period (``enclosure``: x stays in R while u is held);
- S = s' (2.5) over R, and s and x1 at the sample.

Float64 with outward rounding everywhere (``_interval.inclusion(rounding="outward")``), the law's
inner gains with inward rounding. ``_certify`` (the one-step lemmas) and ``_reach`` (the layer
fixpoint) both call it; a checker of their certificates must re-derive it with its own code.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._bounds import flat_params
from ._interval import Interval, inclusion, round_down as _dn, round_up as _up
from ._laws import law_gains
from ._scenario import Scenario

UP, ZERO, DOWN = 1, 0, -1
# Relative widening of the gains: the controller's float32 law differs from the float64 one by up to
# 1.49e-5 relative (measured near x1 = +-pi, where float32 sin loses digits; tests/test_margin.py)
GAIN_RTOL = 3e-5
CASE_TOL = 1e-5  # a cell may take a case if its s_min/s_max is within this of the sign test (float32 decisions)
ENCLOSURE_ROUNDS = 6  # rounds of the a-priori enclosure iteration before a cell is given up


def _quotient(a, b, r):
    """a / b rounded by r (_dn or _up) for a divisor b that is the same for every item of a batch
    (a constant, or an argument broadcast over the vmap): XLA then multiplies by the reciprocal of
    b, two roundings that may put q = a / b up to 2 ulps (2^-52 |q|) off (1.41 measured). So q
    moves by 2^-50 |q| (exact: a power of two) and 4 times the smallest normal number (where that
    product would be flushed to zero), then one ulp for the sum's own rounding."""
    q = a / b
    wide = jnp.abs(q) * 2.0**-50 + 4 * jnp.finfo(jnp.result_type(q)).tiny
    return r(q + wide) if r is _up else r(q - wide)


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


def sdot(sc: Scenario):
    """(x, pv, u) -> S, the derivative of s (2.5) under the held input u."""
    h, g = flat_params(sc.plant, sc.plant.h), flat_params(sc.plant, sc.plant.g)
    n = sc.order
    return lambda x, pv, u: sum(sc.c[i] * x[i + 1] for i in range(n - 1)) + sc.c[-1] * (h(x, pv) + g(x, pv) * u)


# ------------------------------------------------------------------ the static numbers of one certificate


class Ends(NamedTuple):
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
        pos, neg = r(_quotient(y, self.m_r, r) + self.lo_pos[i]), r(_quotient(y, self.m_l, r) + self.lo_neg[i])
        return jnp.where(cls > 0, pos, jnp.where(cls < 0, neg, self.lo_neg[i]))

    def hi(self, y, cls, r):
        i = 0 if r is _dn else 1
        pos, neg = r(_quotient(y, self.m_r, r) + self.hi_pos[i]), r(_quotient(y, self.m_l, r) + self.hi_neg[i])
        return jnp.where(cls > 0, pos, jnp.where(cls < 0, neg, self.hi_pos[i]))


def state_ends(sc: Scenario, br, bl) -> Ends:
    (br_lo, br_hi), (bl_lo, bl_hi) = br, bl
    enc = lambda v: np.stack(_enclose(v))
    return Ends(
        np.asarray(sc.sensors.m_r, float),
        np.asarray(sc.sensors.m_l, float),
        enc(br_lo),
        enc(-np.asarray(bl_hi)),
        enc(br_hi),
        enc(-np.asarray(bl_lo)),
    )


class Sets(NamedTuple):
    """Float64 boxes (outward) of the TRUE sets, scaled by spread: kernel arguments, so a new
    spread needs no new compilation."""

    p_lo: np.ndarray
    p_hi: np.ndarray
    act: dict  # name -> (lo, hi)
    b_r: tuple
    b_l: tuple
    ends: Ends


def scaled_sets(sc: Scenario, spread: float, spreads=()) -> dict:
    """Every uncertain set of the scenario scaled by ``spread``, or by its own entry of ``spreads``
    ({name: spread}, structured names as in ``Scenario.uncertain_params``)."""
    own = dict(spreads)
    return {k: u.scaled(own.get(k, spread)) for k, u in sc.uncertain_params().items()}


def true_sets(sc: Scenario, spread: float, spreads=()) -> Sets:
    sets = scaled_sets(sc, spread, spreads)
    out = lambda name: (np.nextafter(np.asarray(sets[name].lo, float), -np.inf), np.nextafter(np.asarray(sets[name].hi, float), np.inf))
    p = [out(k) for k in sc.plant.param_sets]
    br, bl = out("b_r"), out("b_l")
    return Sets(
        np.array([a for a, _ in p]), np.array([b for _, b in p]), {k: out(k) for k in sc.actuator.params()}, br, bl, state_ends(sc, br, bl)
    )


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
class Setup:
    """The static part of a certificate (hashable: the compiled kernels close over it)."""

    sc: Scenario
    dt: float

    @functools.cached_property
    def ctrl_ends(self) -> Ends:
        """The controller's Q(y): breakpoints b^ +- rho (the law knows only these)."""
        sc = self.sc
        br = (np.asarray(sc.sensors.b_r.nominal) - sc.sensors.b_r.radius, np.asarray(sc.sensors.b_r.nominal) + sc.sensors.b_r.radius)
        bl = (np.asarray(sc.sensors.b_l.nominal) - sc.sensors.b_l.radius, np.asarray(sc.sensors.b_l.nominal) + sc.sensors.b_l.radius)
        return state_ends(sc, br, bl)

    @functools.cached_property
    def eps_max(self) -> float:
        """eps^max = sum_i c_i (width of the widest Q_i, the y = 0 box) (3.9)-(3.11), rounded up."""
        sc = self.sc
        w = (np.asarray(sc.sensors.b_r.nominal) + sc.sensors.b_r.radius) + (np.asarray(sc.sensors.b_l.nominal) + sc.sensors.b_l.radius)
        return float(np.nextafter(np.sum(np.asarray(sc.c) * np.nextafter(w, np.inf)), np.inf) * (1 + 1e-14))


# ------------------------------------------------------------------ one cell: the lemma of its case


def enclosure(sts: Setup, sets: Sets, x_lo, x_hi, u_lo, u_hi, rounds: int = ENCLOSURE_ROUNDS):
    """The one-period a-priori enclosure R (docs/design.md section 8): ``(R, found)``.

    R_{j+1} = X0 + [0, Ts] F(R_j, P, U), from an inflated first guess; once R_{j+1} is inside R_j,
    every trajectory from X0 with u in U and p in P stays in R_{j+1} over the period. Up to
    ``rounds`` rounds; a found R stays as it is in later rounds, so fewer rounds give the same R
    wherever they find one.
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
    _, _, f_lo, f_hi, done = jax.lax.fori_loop(0, rounds, round_, (r_lo, r_hi, r_lo, r_hi, jnp.zeros((), bool)))
    return (f_lo, f_hi), done


def case_possible(c, q_in, q_out, case):
    """The sign test of the law's case on the controller's boxes over a cell (inner ``q_in``,
    outer ``q_out``), within CASE_TOL: UP needs s_max < 0 somewhere, DOWN s_min > 0, ZERO
    s_min <= 0 <= s_max (s = c . x (2.5) at the boxes' ends)."""
    smax_lo, smax_hi = _dot_c(c, q_in[1], _dn), _dot_c(c, q_out[1], _up)
    smin_lo, smin_hi = _dot_c(c, q_out[0], _dn), _dot_c(c, q_in[0], _up)
    zero = (smin_lo <= CASE_TOL) & (smax_hi >= -CASE_TOL)
    return jnp.where(case == UP, smax_lo < CASE_TOL, jnp.where(case == DOWN, smin_hi > -CASE_TOL, zero))


HOST_SLACK = 1e-9  # may_take's slack, relative to the size of a row's terms


def may_take(sts: Setup, ylo, yhi, cls, case) -> np.ndarray:
    """Per row, False only where ``case_possible`` fails by far more than any rounding: NumPy on
    the host, so that rows no law can take are not sent to the kernel. The kernel stays the judge
    of every row it gets; a slack of HOST_SLACK of the size of the row's terms (against rounding
    errors of about 1e-15 of it) keeps every row it could find possible."""
    ce, c = sts.ctrl_ends, np.asarray(sts.sc.c, float)
    pos, neg = cls > 0, cls < 0
    # the ends of Ends.lo and .hi as y k + offset (k = 0 for y = 0)
    k = np.where(pos, 1.0 / ce.m_r, np.where(neg, 1.0 / ce.m_l, 0.0))
    off_lo, off_hi = np.where(pos, ce.lo_pos[0], ce.lo_neg[0]), np.where(neg, ce.hi_neg[1], ce.hi_pos[1])
    yk_lo, yk_hi = ylo * k, yhi * k
    smax_lo, smax_hi = (yk_lo + off_hi) @ c, (yk_hi + off_hi) @ c  # as case_possible: q_in[1], q_out[1]
    smin_lo, smin_hi = (yk_lo + off_lo) @ c, (yk_hi + off_lo) @ c
    offsets = np.max(np.abs(np.stack([ce.lo_pos, ce.lo_neg, ce.hi_pos, ce.hi_neg])), axis=(0, 1)) @ np.abs(c)
    tol = CASE_TOL + HOST_SLACK * (1.0 + (np.abs(yk_lo) + np.abs(yk_hi)) @ np.abs(c) + offsets)  # per row, from its terms
    never = np.where(case == UP, smax_lo >= tol, np.where(case == DOWN, smin_hi <= -tol, (smin_lo > tol) | (smax_hi < -tol)))
    return ~never


FULL_PIECE = (0.0, math.inf)  # the first piece of the held command: every |v|


def piece_ends(mag_lo, mag_hi, v_a, v_b):
    """The |v| a piece [v_a, v_b] (absolute) covers in a cell whose law commands |v| in
    [mag_lo, mag_hi]: their intersection (empty when the first end exceeds the second). Absolute
    ranges, so that the pieces of a cell still cover its command range after a y-split."""
    return jnp.maximum(mag_lo, v_a), jnp.minimum(mag_hi, v_b)


def _region_clip(c, x_lo, x_hi, s_a, s_b):
    """The box [x_lo, x_hi] cut to the strip s_a <= s <= s_b (n = 2; the parallelogram of
    docs/design.md section 8 is s_a = -S, s_b = S), rounded outward:
    x2 in [(s_a - c1 x1_hi)/c2, (s_b - c1 x1_lo)/c2], then x1 likewise from x2."""
    if len(c) != 2:
        return x_lo, x_hi
    c1, c2 = float(c[0]), float(c[1])
    x2_lo = jnp.maximum(x_lo[1], _quotient(_dn(s_a - _up(c1 * x_hi[0])), c2, _dn))
    x2_hi = jnp.minimum(x_hi[1], _quotient(_up(s_b - _dn(c1 * x_lo[0])), c2, _up))
    x1_lo = jnp.maximum(x_lo[0], _quotient(_dn(s_a - _up(c2 * x2_hi)), c1, _dn))
    x1_hi = jnp.minimum(x_hi[0], _quotient(_up(s_b - _dn(c2 * x2_lo)), c1, _up))
    return jnp.stack([x1_lo, x2_lo]), jnp.stack([x1_hi, x2_hi])


def one_period(
    sts: Setup, sets: Sets, ylo, yhi, cls, case, v_a, v_b, x_reg_lo, x_reg_hi, s_a, s_b, vup_hi, vdn_hi, rounds: int = ENCLOSURE_ROUNDS
):
    """One cell (y-box x piece [v_a, v_b] of |v|) under one case, for the true states in the box
    [x_reg_lo, x_reg_hi] with s in [s_a, s_b]: its lemma and its one-period bounds (``rounds``:
    of the a-priori enclosure)."""
    sc, dt = sts.sc, sts.dt
    c = np.asarray(sc.c)
    ce, te = sts.ctrl_ends, sets.ends
    # the controller's boxes: outer hull and inner intersection of Q(y) over the cell
    q_out = (ce.lo(ylo, cls, _dn), ce.hi(yhi, cls, _up))
    q_in = (ce.lo(yhi, cls, _up), ce.hi(ylo, cls, _dn))
    in_ok = jnp.all(q_in[0] <= q_in[1])
    possible = case_possible(c, q_in, q_out, case)
    # the TRUE states consistent with the cell (breakpoints in their true sets), inside the region
    x_lo = jnp.maximum(te.lo(ylo, cls, _dn), x_reg_lo)
    x_hi = jnp.minimum(te.hi(yhi, cls, _up), x_reg_hi)
    x_lo, x_hi = _region_clip(c, x_lo, x_hi, s_a, s_b)
    nonempty = jnp.all(x_lo <= x_hi)
    # the law's own gains: K(Q_in) <= K(Q(y)) <= K(Q_out) for every y in the cell (isotonicity)
    g_in, g_out = law_gains(q_in, sc, sc.controller, rounding="inward"), law_gains(q_out, sc, sc.controller, rounding="outward")
    theta1, theta2 = sc.controller.theta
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
        (r_lo, r_hi), found = enclosure(sts, sets, x_lo, x_hi, u_lo, u_hi, rounds)
        g_pos = jnp.ones((), bool)
    S = inclusion(sdot(sc), rounding="outward")(Interval(r_lo, r_hi), P, Interval(u_lo, u_hi))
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
    grad = jax.grad(sdot(sc))(centre(x_lo, x_hi), jnp.asarray(0.5 * (p_lo + p_hi)), centre(u_lo, u_hi))
    score = jnp.where(cls != 0, jnp.abs(grad) * (yhi - ylo) / np.minimum(sc.sensors.m_r, sc.sensors.m_l), -1.0)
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


def batch_rows(v, size: int):
    """``v`` (a leading axis of at most ``size`` rows) filled up to ``size`` rows with copies of its
    first: one compiled batch shape for the kernels of :func:`one_period`, whose outputs for the
    copies the caller drops."""
    return v if len(v) == size else np.concatenate([v, np.repeat(v[:1], size - len(v), axis=0)])


def is_adaptive(sc: Scenario) -> bool:
    """The law of an actuator with memory (the backlash) under the adaptive rule (4.5): its command
    is a running max, not a function of y."""
    return sc.actuator.memory and sc.controller.theta_rule == "adaptive"
