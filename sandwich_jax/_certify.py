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
The one-period enclosure of a cell (gains, input set, R, S) is ``_period.one_period``; this
module adds the lemmas' branch and bound over cells, the region and the command's bounds.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import functools
import itertools
import math
import numbers
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import _certfile
from ._bounds import flat_params
from ._interval import Interval, NoRuleError, inclusion, round_down as _dn, round_up as _up
from ._laws import law_gains, measured_box
from ._measurement import sliding_bounds
from ._period import (
    DOWN,
    FULL_PIECE,
    GAIN_RTOL,
    UP,
    ZERO,
    Region,
    Sets,
    Setup,
    batch_rows,
    is_adaptive,
    one_period,
    scaled_sets,
    sdot,
    true_sets,
)
from ._scenario import Scenario, check_positive_sets, described

CASE_NAMES = {UP: "UP", ZERO: "ZERO", DOWN: "DOWN"}
STATUSES = ("certified", "falsified", "undecided")  # certify() itself never falsifies: see _margin
OBSERVER_ULPS = 8  # float32 rounding of (4.5) and its observer per DOWN sample, in ulps of the largest command
STREAK_MAX = 1_000_000  # DOWN samples a streak bound follows at most (beyond: no bound proven)
U_PIECE = 5.0  # initial width of the pieces of the held command (docs/design.md section 8)
REGION_ROUNDS = 4  # rounds of the n = 2 region iteration X -> Lam -> X
BATCH = 2048  # cells per vmapped evaluation (larger batches compiled slower on the CPU, no faster to run)
DIAGNOSTIC_ITEMS = 32  # failed cells searched for a point where the lemma is false, per round
DIAGNOSTIC_BATCH = 256  # their points are evaluated in batches of a power of two, at least this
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
    ({flat name: [lo, hi]}). ``scenario``: the ``describe()`` of the scenario certified (a
    Monte Carlo refuses the certificate of another, ``Scenario.differences``).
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
    scenario: dict = dataclasses.field(default_factory=dict, repr=False)  # the certified scenario's describe(), as JSON reads it
    inputs: dict = dataclasses.field(default_factory=dict, repr=False)  # certify_layer: every input of the claim, for its file

    def save(self, folder) -> tuple:
        """Write ``certificate.json`` and ``certificate.npz`` (docs/design.md section 13) of a
        certified ``certify_layer`` certificate into ``folder``: the claim with its inputs and
        the invariant, for ``sj.check_certificate`` or ``python experiments/check.py FOLDER``.
        Returns the two paths."""
        return _certfile.write(self, folder)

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
            x1 = f", |x1(0)| <= {self.inputs['b1']:.4g}" if "b1" in self.inputs else ""  # X0: the layer within the grid's reach
            what = (
                f"every trajectory that starts in the layer (|s(x0)| <= eps(y(x0)){x1}) stays in the band [-{band:.4g}, {band:.4g}] {when}"
            )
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


# ------------------------------------------------------------------ the command's pieces (host side)


def carried_piece(items: dict, a, b):
    """The piece a child of a cell inherits: the evaluated absolute range [a, b] of its parent
    (``a``, ``b`` are FULL_PIECE where the parent's gains did not bound its command)."""
    return np.asarray(a, float), np.asarray(b, float)


def cut_pieces(a, b, n):
    """``n`` pieces covering [a, b] (the evaluated piece), as absolute ranges ``(v_a, v_b)``; the
    first starts at a and the last ends at b exactly, and neighbours share their end."""
    rep = np.repeat(np.arange(len(n)), n)
    k = np.arange(len(rep)) - np.repeat(np.cumsum(n) - n, n)  # 0 ... n_r - 1 for each row r
    a, b, m = a[rep], b[rep], n[rep]
    with np.errstate(invalid="ignore"):  # an uncut infinite piece (n = 1) never takes the middle branch
        edge = lambda j: np.where(j <= 0, a, np.where(j >= m, b, a + (b - a) * j / m))
        return rep, edge(k), edge(k + 1)


@functools.lru_cache(maxsize=16)
def _batch_kernel(sts: Setup):
    cell = functools.partial(one_period, sts)
    return _JIT(jax.vmap(cell, in_axes=(None, 0, 0, 0, 0, 0, 0, None, None, None, None, None, None)))


# ------------------------------------------------------------------ diagnostics: real points, true values


def _point_sdot(sts: Setup, y, x, pv, a1, a2, case):
    """At a real point: the case the law decides from y, its command v (the law's own code, round to
    nearest) and S with the TRUE plant and actuator values (a1, a2 = nu, c_r / c_l or mu, beta)."""
    sc = sts.sc
    s_min, s_max, _, _ = sliding_bounds(*measured_box(sc, y), sc.c)
    gains = law_gains(measured_box(sc, y), sc, sc.controller)
    theta1, theta2 = sc.controller.theta
    v = jnp.where(case == UP, theta1 * gains.K_r, -theta2 * gains.K_l)
    u = sc.actuator.engaged_input(a1, a2, v, case)
    in_case = jnp.where(case == UP, s_max < 0, s_min > 0)
    return sdot(sc)(x, pv, u), in_case, u


@functools.lru_cache(maxsize=16)
def _diagnostic_kernel(sts: Setup):
    return _JIT(jax.vmap(functools.partial(_point_sdot, sts)))


def _diagnostic_points(sts: Setup, true: dict, ylo, yhi, cls, case, region: Region):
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
                choices.append([y[i] / sc.sensors.m_r[i] + br.lo[i], y[i] / sc.sensors.m_r[i] + br.hi[i]])
            elif y[i] < 0:
                choices.append([y[i] / sc.sensors.m_l[i] - bl.lo[i], y[i] / sc.sensors.m_l[i] - bl.hi[i]])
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


def _find_diagnostic(sts: Setup, true: dict, items: dict, order, region: Region) -> dict | None:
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
    m = len(case)
    size = max(DIAGNOSTIC_BATCH, 1 << (m - 1).bit_length())  # a few compiled sizes, not one per count of points
    padded = (batch_rows(v, size) for v in (y, x, pv, a[:, 0], a[:, 1], case))
    S, in_case, u = (np.asarray(v)[:m] for v in _diagnostic_kernel(sts)(*padded))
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


def _initial_cells(sts: Setup, sets: Sets, region: Region, width: float) -> dict:
    """Cells covering phi(region) (2.2): per channel y < 0, y = 0 and y > 0 never share a cell."""
    sc = sts.sc
    (br_lo, _), (bl_lo, _) = sets.b_r, sets.b_l
    per_channel = []
    for i in range(sc.order):
        y_min = min(0.0, sc.sensors.m_l[i] * (region.lo[i] + bl_lo[i]))
        y_max = max(0.0, sc.sensors.m_r[i] * (region.hi[i] - br_lo[i]))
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


def _split(sts: Setup, items: dict, a, b, split_y, score, min_width: float):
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


def _bnb(sts: Setup, sets: Sets, true: dict, region: Region, vup_hi, vdn_hi, width0, min_width, max_cells):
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
        pad = {k: batch_rows(v, BATCH) for k, v in batch.items()}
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


UP_DRIFT_REACH = 1 - 2.0**-21  # an UP piece whose command reaches top times this may hold a drifting sample (up_drift_bound)


def up_drift_bound(dt: float, up: dict, top: float, drop: float) -> float:
    """Largest |v| an UP sample can get under the adaptive rule (4.5) with the float32 rounding of
    the law and its observer, from the proven UP pieces ``up``: arrays ``mag`` (the largest |v|
    the piece covers) and ``rate`` (its proven inf S), and ``s_hi`` (the highest s of an UP sample).

    Exactly, v = max(theta1, whi / K_r) K_r <= top = max(theta1 K_r, whi_0) over the region (whi
    follows v on UP samples, and a ZERO or DOWN sample puts it at most d_max). In float32 the
    product (whi / K_r) K_r may exceed whi by a factor 1 + 2^-22, so whi grows past top only along
    a run of UP samples whose commands are all at least top (1 - 2^-22): samples of the pieces
    reaching that far, on which s rises by at least Ts r per sample (r their least rate). From
    -``drop`` to the highest UP sample that is at most N = (drop + max(0, s_hi)) / (Ts r) + 1
    samples, so |v| <= top (1 + 2^-22)^(N + 1). inf where r is not > 0 or N > STREAK_MAX."""
    mag, rate = np.asarray(up["mag"], float), np.asarray(up["rate"], float)
    high = mag >= top * UP_DRIFT_REACH  # reaching top (1 - 2^-22), with room for the threshold's rounding
    if not high.any():
        return top
    per = float(np.nextafter(dt * float(rate[high].min()), -np.inf))  # the least rise of s per sample
    rise = float(np.nextafter(max(0.0, float(up["s_hi"])) + drop, np.inf))
    if not (per > 0 and rise / per < STREAK_MAX):
        return math.inf
    n = math.floor(rise / per * (1 + 1e-15)) + 1
    return top * math.exp((n + 1) * 2.0**-22) * (1 + 1e-12)  # (1 + 2^-22)^(n+1) <= exp((n+1) 2^-22), exp's rounding in the slack


# ------------------------------------------------------------------ the public functions


def check_arguments(scenario, dt, spread, spreads, region, min_width, max_cells, width) -> Region | None:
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
    if spreads is not None and not isinstance(spreads, collections.abc.Mapping):
        raise ValueError(f"spreads={spreads!r} is invalid: give a mapping {{parameter: spread}} (or None)")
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
    user_region = check_arguments(scenario, dt, spread, spreads, region, min_width, max_cells, cell_width)
    spreads = tuple(sorted((k, float(v)) for k, v in dict(spreads or {}).items()))
    check_positive_sets(scenario, spread, dict(spreads))
    t_start = time.perf_counter()
    with jax.enable_x64(True):
        cert = _certify(scenario, float(dt), float(spread), spreads, user_region, float(min_width), int(max_cells), float(cell_width))
    return dataclasses.replace(cert, seconds=time.perf_counter() - t_start, scenario=described(scenario))


def command_bounds(sts: Setup, sets: Sets, region: Region, width0: float) -> tuple[float, float, float]:
    """Bounds of the held command over the region, from the sup of the law's gains (every y lies in
    some first cell of width ``width0``): (sup |v| on UP cells, the bound of |v_0| on DOWN cells,
    delta, the growth of the adaptive left command per DOWN sample (4.5)); the actuator gives what
    its engagement point adds (``Actuator.engagement_reach``: nothing for a memoryless one)."""
    sc = sts.sc
    up, _, delta = sc.actuator.engagement_reach()
    K_r_max, K_l_max = _gain_sup(sts, _initial_cells(sts, sets, region, width0))
    vup_hi = max(sc.controller.theta[0] * K_r_max, up) * (1 + GAIN_RTOL)
    base = max(sc.controller.theta[1] * K_l_max * (1 + GAIN_RTOL), streak_start(sc))
    return vup_hi, base, delta


def engagement_top(sc: Scenario) -> float:
    """What the adaptive rule (4.5) may command on the right beyond theta1 K_r, widened as the gains
    are: whi <= max(c_r^max, d_max) (``Actuator.engagement_reach``; 0 for a memoryless actuator)."""
    return sc.actuator.engagement_reach()[0] * (1 + GAIN_RTOL)


def streak_start(sc: Scenario) -> float:
    """What the adaptive rule (4.5) may add to the first DOWN command of a streak, beyond theta2 K_l
    (``Actuator.engagement_reach``: d_max - min(0, c_r^min); 0 for a memoryless actuator), widened
    as the gains are."""
    return sc.actuator.engagement_reach()[1] * (1 + GAIN_RTOL)


def _certify(sc: Scenario, dt, spread, spreads, user_region, min_width, max_cells, width0) -> Certificate:
    sts, sets, true = Setup(sc, dt), true_sets(sc, spread, spreads), scaled_sets(sc, spread, spreads)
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
def _gain_kernel(sts: Setup):
    ce = sts.ctrl_ends

    def gains(ylo, yhi, cls):
        g = jax.vmap(lambda a, b, k: law_gains((ce.lo(a, k, _dn), ce.hi(b, k, _up)), sts.sc, sts.sc.controller, rounding="outward"))(
            ylo, yhi, cls
        )
        return jnp.max(g.K_r), jnp.max(g.K_l)

    return _JIT(gains)


def _gain_sup(sts: Setup, cells: dict) -> tuple[float, float]:
    """Upper bounds of K_r, K_l over every y of the region: the largest K on the cells' outer boxes."""
    one = cells["case"] == UP  # each y-cell once
    K_r, K_l = _gain_kernel(sts)(cells["ylo"][one], cells["yhi"][one], cells["cls"][one])
    return float(K_r), float(K_l)
