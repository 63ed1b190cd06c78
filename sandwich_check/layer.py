"""The layer invariant of one box of P, re-derived and checked (docs/design.md section 13).

The file gives, on a grid of the plane (x1, s) (s = c1 x1 + c2 x2, (2.5)), the kept cells and per
column an upper and a lower barrier line L(x1) = base +- k d (x1 - anchor). The claim: every
sample x_k after entering the layer lies in a kept cell and, for every column holding x1_k, within
that column's lines. This module derives each kept cell's one-period enclosure with its own
arithmetic and checks, cell by cell:

1. X0 is covered: every cell that meets {|x1| <= b1, |s| <= eps(y)} (3.9)-(3.11) is kept, and its s
   range lies within its column's lines;
2. every kept cell keeps s in [-band, band] over its whole period, and its next sample on the grid;
3. the lines' lemma: a sample of a kept cell within a line stays within it at the next sample,
   min(0, s_top - min L) + Ts (sup S - k inf d x2) <= 0 (upper; the lower one mirrored), with
   S = s' (2.5) over the period and x1 moving by Ts x2;
4. every image: in each other column it reaches, its s range cut to its own column's lines over
   the part of its x1 range in that column lies within that column's lines, and every cell it
   meets there within those lines is kept.

The enclosure of a kept cell (the items: sign classes of y per channel, y pieces, the law's three
cases, pieces of the held command): the controller's boxes Q(y) over the y piece (outer hull,
inner intersection), the law's gains over them (the command lies in [theta K_in (1 - rtol),
theta K_out (1 + rtol)]), the actuator's input set U, the a-priori enclosure R of the period
(R' = X + [0, Ts] F(R, P, U) inside R), and S over R x P x U. An item whose image leaves the band
is halved along its widest y channel, up to six times.
"""

from __future__ import annotations

import concurrent.futures
import os

import numpy as np

from .adaptive import down_bounds, up_bound
from .arith import IN, OUT, add, dn, mul, point, up
from .model import Claim, Failed, check_signs, input_set

Y_PIECE = 0.5  # y pieces per channel, in units of 2 m rho (the width of one Q_i)
U_PIECE = 5.0  # pieces of the held command's magnitude
RAISE_PIECE = 2.5  # pieces of the adaptive DOWN command beyond the gains (4.5): its streak lemma reads their rates
DEPTH = 6  # halvings of an item's y box
ROUNDS = 8  # rounds of the a-priori enclosure
ITEM = ("cell", "x1a", "x1b", "x2a", "x2b", "sa", "sb", "ylo", "yhi", "cls", "case", "v_a", "v_b")  # v: the |v| piece
HULL = ("S_lo", "S_hi", "r2_lo", "r2_hi", "x1n_lo", "x1n_hi", "sn_lo", "sn_hi")  # per cell, over its items
PIECE = ("cell", "case", "mag_hi", "gain_hi", "S_lo", "S_hi", "r2_lo", "r2_hi", "s_lo", "s_hi")  # per kept item, for (4.5)
PARALLEL_CELLS = 20_000  # kept cells from which the enclosures run on a thread per core


def _strip(c, lo, hi, sa, sb):
    """The box [lo, hi] (x1, x2) cut to sa <= c1 x1 + c2 x2 <= sb, rounded outward."""
    c1, c2 = c
    x2_lo = np.maximum(lo[1], dn(dn(sa - up(c1 * hi[0])) / c2))
    x2_hi = np.minimum(hi[1], up(up(sb - dn(c1 * lo[0])) / c2))
    x1_lo = np.maximum(lo[0], dn(dn(sa - up(c2 * x2_hi)) / c1))
    x1_hi = np.minimum(hi[0], up(up(sb - dn(c2 * x2_lo)) / c1))
    return (x1_lo, x2_lo), (x1_hi, x2_hi)


def _s_of(c, x1, x2, r):
    return r(r(c[0] * x1) + r(c[1] * x2))


def _x2_range(c, x1a, x1b, sa, sb):
    """The x2 range of the cell [x1a, x1b] x [sa, sb] of the plane (x1, s), rounded outward."""
    return dn(dn(sa - up(c[0] * x1b)) / c[1]), up(up(sb - dn(c[0] * x1a)) / c[1])


def _classes(lo, hi, m_r, m_l, b_r, b_l):
    """Per sign class of y = phi(x) (2.2) on one channel: (possible, y_lo, y_hi) over x in [lo, hi]
    and breakpoints in the boxes b_r, b_l."""
    (br_lo, br_hi), (bl_lo, bl_hi) = b_r, b_l
    return {
        1: (hi > br_lo, np.maximum(0.0, dn(m_r * dn(lo - br_hi))), up(m_r * up(hi - br_lo))),
        -1: (lo < -bl_lo, dn(m_l * dn(lo + bl_lo)), np.minimum(0.0, up(m_l * up(hi + bl_hi)))),
        0: ((hi >= -bl_hi) & (lo <= br_hi), np.zeros_like(lo), np.zeros_like(lo)),
    }


def _pieces(rows, lo, hi, width):
    """[lo, hi] per row cut in ceil(width) pieces: (row, piece lo, piece hi), the ends exact."""
    with np.errstate(divide="ignore", invalid="ignore"):  # a width of 0 (a set of one value): one piece
        n = np.where((hi > lo) & (width > 0), np.ceil((hi - lo) / width), 1).astype(int)
    rep = np.repeat(np.arange(len(rows)), n)
    k = np.arange(len(rep)) - np.repeat(np.cumsum(n) - n, n)
    a, b, m = lo[rep], hi[rep], n[rep]
    edge = lambda j: np.where(j <= 0, a, np.where(j >= m, b, a + (b - a) * j / m))
    return rows[rep], edge(k), edge(k + 1)


def _rows(v, rows):
    """The rows ``rows`` of an array, of each array of a tuple or of each value of a dict."""
    if isinstance(v, dict):
        return {k: x[rows] for k, x in v.items()}
    return tuple(x[rows] for x in v) if isinstance(v, tuple) else v[rows]


def _placed(n: int, rows, out: dict) -> dict:
    """Arrays of n rows with ``out`` at ``rows``; the other rows False or NaN (not valid: unread)."""
    full = {k: np.full((n,) + v.shape[1:], False if v.dtype == bool else np.nan, v.dtype) for k, v in out.items()}
    for k, v in out.items():
        full[k][rows] = v
    return full


class Box:
    """One box of P with its grid, kept cells and lines."""

    def __init__(self, claim: Claim, box: dict, arrays, name: str):
        self.claim, self.name = claim, name
        get = lambda key: np.asarray(arrays[f"{box['arrays']}_{key}"])
        self.e1, self.es, self.kept = get("x1_edges").astype(float), get("s_edges").astype(float), get("kept").astype(bool)
        self.lines = {
            side: {p: get(f"{word}_{p}").astype(float) for p in ("k", "d", "base", "anchor")}
            for side, word in ((1, "upper"), (-1, "lower"))
        }
        n1, ns = len(self.e1) - 1, len(self.es) - 1
        if self.kept.shape != (n1, ns) or any(v.shape != (n1,) for side in self.lines.values() for v in side.values()):
            raise Failed(f"{name}: the arrays' shapes do not match its grid of {n1} x {ns} cells")
        if not (np.all(np.diff(self.e1) > 0) and np.all(np.diff(self.es) > 0)):
            raise Failed(f"{name}: the grid's edges are not increasing")
        if not (np.all(np.abs(self.e1) < 1e6) and np.all(np.abs(self.es) < 1e6)):  # finite, and in the reach of sin's slack
            raise Failed(f"{name}: the grid's edges are not finite numbers below 1e6")
        for side in self.lines.values():
            held = np.isfinite(side["k"])
            if not (np.all(np.isin(side["d"], (-1.0, 1.0))) and np.all((side["k"] >= 0) & (np.abs(side["anchor"]) < 1e6))):
                raise Failed(f"{name}: a barrier line has a slope k < 0 or NaN, a direction d other than +-1 or an anchor not below 1e6")
            if not np.all(np.abs(side["base"][held]) < 1e6):
                raise Failed(f"{name}: a barrier line has a base that is not a finite number below 1e6")
        if claim.adaptive:  # (4.5): the command's bounds on UP samples and per column on DOWN samples
            self.v_up, self.v_down = float(box["v_up"]), get("v_down").astype(float)
            if self.v_down.shape != (n1,) or not (0 <= self.v_up < np.inf and np.all((self.v_down >= 0) & (self.v_down < np.inf))):
                raise Failed(f"{name}: the command's bounds of (4.5) (v_up and v_down per column) are not finite numbers >= 0")
        band, b1 = claim.band, claim.b1
        if not (self.e1[0] <= -b1 and self.e1[-1] >= b1 and self.es[0] <= -band and self.es[-1] >= band):
            raise Failed(
                f"{name}: the grid [{self.e1[0]:.6g}, {self.e1[-1]:.6g}] x [{self.es[0]:.6g}, {self.es[-1]:.6g}] does not hold X0 (|x1| <= {b1:.6g}, |s| <= {band:.6g})"
            )
        lo, hi = box["lo"], box["hi"]
        pair = lambda k: (np.float64(lo[k]), np.float64(hi[k]))
        vec = lambda k: (np.array([lo[f"{k}1"], lo[f"{k}2"]]), np.array([hi[f"{k}1"], hi[f"{k}2"]]))
        self.p = {k: pair(k) for k in claim.plant.names}
        acts = ("mu_r", "mu_l", "beta_r", "beta_l") if claim.inputs["actuator"] == "deadzone" else ("nu", "c_r", "c_l")
        self.act = {k: pair(k) for k in acts}
        self.b_r, self.b_l = vec("b_r"), vec("b_l")
        check_signs(claim.inputs["actuator"], {**self.p, **self.act, "b_r": self.b_r, "b_l": self.b_l}, name)
        rho = np.minimum(claim.radius["b_r"], claim.radius["b_l"])
        self.y_width = Y_PIECE * 2.0 * rho * np.minimum(claim.m_r, claim.m_l)

    # ------------------------------------------------------------------ the enclosure of one period

    def classes(self, lo, hi, ch):
        """``_classes`` of channel ch over x in [lo, hi], with the box's true breakpoints."""
        cl = self.claim
        return _classes(lo, hi, cl.m_r[ch], cl.m_l[ch], (self.b_r[0][ch], self.b_r[1][ch]), (self.b_l[0][ch], self.b_l[1][ch]))

    def items(self, cells):
        """Every (cell, sign classes, y piece, case) of the cells (flat indices), as arrays."""
        c = self.claim.c
        ns = len(self.es) - 1
        i, j = cells // ns, cells % ns
        x1a, x1b, sa, sb = self.e1[i], self.e1[i + 1], self.es[j], self.es[j + 1]
        x2a, x2b = _x2_range(c, x1a, x1b, sa, sb)
        per = [self.classes(lo, hi, ch) for ch, (lo, hi) in enumerate(((x1a, x1b), (x2a, x2b)))]
        out = []
        for k1 in (-1, 0, 1):
            for k2 in (-1, 0, 1):
                (ok1, a1, b1), (ok2, a2, b2) = per[0][k1], per[1][k2]
                rows = np.flatnonzero(ok1 & ok2)
                r1, p1a, p1b = self._cut(rows, a1, b1, 0, k1)
                r2, p2a, p2b = self._cut(rows, a2, b2, 1, k2)
                count2 = np.bincount(r2, minlength=len(rows))
                start2 = np.cumsum(count2) - count2
                take1 = np.repeat(np.arange(len(r1)), count2[r1])
                take2 = start2[r1[take1]] + (np.arange(len(take1)) - np.repeat(np.cumsum(count2[r1]) - count2[r1], count2[r1]))
                at = rows[r1[take1]]
                y = (np.stack([p1a[take1], p2a[take2]], 1), np.stack([p1b[take1], p2b[take2]], 1))
                cell = (cells[at], x1a[at], x1b[at], x2a[at], x2b[at], sa[at], sb[at], *y, np.tile([k1, k2], (len(at), 1)))
                for case in (1, 0, -1):
                    out.append(dict(zip(ITEM, (*cell, np.full(len(at), case), np.zeros(len(at)), np.full(len(at), np.inf)))))
        return {k: np.concatenate([o[k] for o in out]) for k in out[0]}

    def _cut(self, rows, a, b, ch, cls):
        """The y pieces of one channel on the rows (a single y = 0 on class 0)."""
        at = np.arange(len(rows))
        return _pieces(at, a[rows], b[rows], self.y_width[ch]) if cls else (at, a[rows], b[rows])

    def period(self, it):
        """The one-period bounds of the items ``it``: which the law can take (``valid``), whether the
        enclosure is found and the gains bound the command (``ok``), the command's |v| range, S,
        s and x1 at the sample, x2 over the period."""
        cl, c = self.claim, self.claim.c
        cls, case, ylo, yhi = it["cls"], it["case"], it["ylo"], it["yhi"]
        q = lambda y, end, mode, sets=(): np.stack([cl.x_end(y[:, ch], cls[:, ch], end, mode, ch, *sets) for ch in (0, 1)], 1)
        q_out = (q(ylo, 0, OUT), q(yhi, 1, OUT))
        q_in = (q(yhi, 0, IN), q(ylo, 1, IN))
        in_ok = np.all(q_in[0] <= q_in[1], axis=1)
        dot = lambda x, r: _s_of(c, x[:, 0], x[:, 1], r)
        smax_lo, smax_hi = dot(q_in[1], dn), dot(q_out[1], up)
        smin_lo, smin_hi = dot(q_out[0], dn), dot(q_in[0], up)
        tol = cl.case_tol
        # NaN counts as possible: a case is left out only where its sign test surely fails
        possible = np.where(case > 0, ~(smax_lo >= tol), np.where(case < 0, ~(smin_hi <= -tol), ~(smin_lo > tol) & ~(smax_hi < -tol)))
        # the true states of the item: breakpoints in the box's sets, inside the cell
        true_lo, true_hi = q(ylo, 0, OUT, (self.b_r, self.b_l)), q(yhi, 1, OUT, (self.b_r, self.b_l))
        lo = (np.maximum(true_lo[:, 0], it["x1a"]), np.maximum(true_lo[:, 1], it["x2a"]))
        hi = (np.minimum(true_hi[:, 0], it["x1b"]), np.minimum(true_hi[:, 1], it["x2b"]))
        lo, hi = _strip(c, lo, hi, it["sa"], it["sb"])
        nonempty = (lo[0] <= hi[0]) & (lo[1] <= hi[1])
        # the rest only on the items the law may take: the others are not valid, and no caller reads their outputs
        take = np.flatnonzero(possible & nonempty)
        it, q_in, q_out, in_ok, lo, hi = (_rows(v, take) for v in (it, q_in, q_out, in_ok, lo, hi))
        case = it["case"]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            K_in, K_out = cl.gains(*q_in, IN), cl.gains(*q_out, OUT)
            up_case = case > 0
            t1, t2 = cl.theta
            mag_lo = np.where(up_case, dn(dn(t1 * K_in[0]) * dn(1 - cl.gain_rtol)), dn(dn(t2 * K_in[1]) * dn(1 - cl.gain_rtol)))
            mag_hi = gain_hi = np.where(up_case, up(up(t1 * K_out[0]) * up(1 + cl.gain_rtol)), up(up(t2 * K_out[1]) * up(1 + cl.gain_rtol)))
            if cl.adaptive:  # (4.5) raises the command up to the file's bounds (proven in ``commands``), never below the gains
                bound = np.where(up_case, self.v_up, self.v_down[it["cell"] // (len(self.es) - 1)])
                mag_hi = np.where(case == 0, mag_hi, np.maximum(mag_hi, bound))
            gains_ok = (case == 0) | (in_ok & (mag_lo > 0) & np.isfinite(mag_lo) & np.isfinite(mag_hi) & (mag_hi >= mag_lo))
            a, b = np.maximum(mag_lo, it["v_a"]), np.minimum(mag_hi, it["v_b"])
            in_piece = (case == 0) | ~gains_ok | (a <= b)
            a, b = np.where(gains_ok, a, 0.0), np.where(gains_ok, b, 0.0)
            # the period only where the piece holds a command (the law commands no |v| of an empty one)
            held = np.flatnonzero(in_piece)
            case_h, a_h, b_h = _rows((case, a, b), held)
            va = np.where(case_h > 0, a_h, np.where(case_h < 0, -b_h, 0.0))
            vb = np.where(case_h > 0, b_h, np.where(case_h < 0, -a_h, 0.0))
            u = input_set(cl.inputs["actuator"], self.act, case_h, va, vb)
            (r_lo, r_hi), found = self.enclose(_rows(lo, held), _rows(hi, held), u)
            x1r, x2r = (r_lo[0], r_hi[0]), (r_lo[1], r_hi[1])
            S = add(mul(point(c[0]), x2r), mul(point(c[1]), self.x2_rate(x1r, x2r, u)))
            ok = found & gains_ok[held] & np.isfinite(S[0]) & np.isfinite(S[1])
        enclosed = _placed(len(take), held, {"ok": ok, "S_lo": S[0], "S_hi": S[1], "r2_lo": r_lo[1], "r2_hi": r_hi[1]})
        return _placed(
            len(cls),
            take,
            {
                "valid": in_piece,
                "gains_ok": gains_ok,
                "mag_lo": a,
                "mag_hi": b,
                "gain_hi": gain_hi,
                "s_lo": np.maximum(_s_of(c, lo[0], lo[1], dn), it["sa"]),
                "s_hi": np.minimum(_s_of(c, hi[0], hi[1], up), it["sb"]),
                "x1_lo": lo[0],
                "x1_hi": hi[0],
                **enclosed,
            },
        )

    def x2_rate(self, x1, x2, u):
        """x2' = h + g u (2.1) over x1 x x2, the box's P and the inputs u (g = 1: h + u)."""
        plant = self.claim.plant
        g = plant.interval("g", x1, x2, self.p)
        return add(plant.interval("h", x1, x2, self.p), u if g is None else mul(g, u))

    def enclose(self, lo, hi, u):
        """R with X + [0, Ts] F(R) inside R (then x stays in it over the period): ((lo, hi), found).
        A found R stays as it is, so each round evaluates only the items still without one."""
        dt = self.claim.dt

        def image(r_lo, r_hi, at):  # X + [0, Ts] F(R) of the items ``at``
            f1 = (r_lo[1], r_hi[1])
            f2 = self.x2_rate((r_lo[0], r_hi[0]), (r_lo[1], r_hi[1]), _rows(u, at))
            step = lambda x_lo, x_hi, f: (dn(x_lo + dn(dt * np.minimum(f[0], 0.0))), up(x_hi + up(dt * np.maximum(f[1], 0.0))))
            (a1, b1), (a2, b2) = (step(lo[i][at], hi[i][at], f) for i, f in ((0, f1), (1, f2)))
            return (a1, a2), (b1, b2)

        def widen(r_lo, r_hi):
            w = [0.1 * (b - a) + 1e-12 * (1.0 + np.abs(a) + np.abs(b)) for a, b in zip(r_lo, r_hi)]
            return tuple(a - x for a, x in zip(r_lo, w)), tuple(b + x for b, x in zip(r_hi, w))

        r = widen(*image(lo, hi, slice(None)))
        best, done = [[np.array(v) for v in end] for end in r], np.zeros(len(lo[0]), bool)
        at = np.arange(len(done))  # the items whose R is not found yet; r holds theirs alone
        for _ in range(ROUNDS):
            if not at.size:
                break
            n = image(*r, at)
            inside = np.all([(n[0][i] >= r[0][i]) & (n[1][i] <= r[1][i]) for i in (0, 1)], axis=0)
            for e in (0, 1):
                for i in (0, 1):
                    best[e][i][at[inside]] = n[e][i][inside]
            done[at[inside]] = True
            g = widen(tuple(np.minimum(n[0][i], r[0][i]) for i in (0, 1)), tuple(np.maximum(n[1][i], r[1][i]) for i in (0, 1)))
            r, at = tuple(tuple(v[~inside] for v in end) for end in g), at[~inside]
        return tuple(tuple(end) for end in best), done

    # ------------------------------------------------------------------ the kept cells' images

    def images(self, cells):
        """Per kept cell, the hull over its items of S, x2 over the period, s over the period and
        the next sample's (x1, s) box; raises ``Failed`` where an item's image leaves the band or
        the grid after every halving (check 2)."""
        n = len(self.e1) - 1
        ns = len(self.es) - 1
        H = {k: np.full(n * ns, np.inf if k.endswith("_lo") else -np.inf) for k in HULL}  # empty hulls
        pieces = []
        dt, band = self.claim.dt, self.claim.band
        todo = self.items(cells)
        for depth in range(DEPTH + 1):
            out = self.period(todo)
            wide, rows, a, b = _command_cuts(out, todo["case"], self.claim.adaptive)
            narrow = ~wide & out["valid"]
            parts = [(_rows(todo, narrow), _rows(out, narrow))]
            if wide.any():
                sub = _rows(todo, rows)
                sub["v_a"], sub["v_b"] = a, b
                o2 = self.period(sub)
                parts.append((_rows(sub, o2["valid"]), _rows(o2, o2["valid"])))
            it = {k: np.concatenate([p[0][k] for p in parts]) for k in todo}
            o = {k: np.concatenate([p[1][k] for p in parts]) for k in out}
            with np.errstate(invalid="ignore"):
                nxt = {
                    "sn_lo": dn(o["s_lo"] + dn(dt * o["S_lo"])),
                    "sn_hi": up(o["s_hi"] + up(dt * o["S_hi"])),
                    "x1n_lo": dn(o["x1_lo"] + dn(dt * o["r2_lo"])),
                    "x1n_hi": up(o["x1_hi"] + up(dt * o["r2_hi"])),
                }
                # s over the period: between the sample's and the next sample's (s moves one way: S has a sign or not)
                t_lo = np.where(o["S_lo"] >= 0, o["s_lo"], nxt["sn_lo"])
                t_hi = np.where(o["S_hi"] <= 0, o["s_hi"], nxt["sn_hi"])
                bad = ~o["ok"] | ~(t_hi <= band) | ~(t_lo >= -band) | ~(nxt["x1n_lo"] >= self.e1[0]) | ~(nxt["x1n_hi"] <= self.e1[-1])
            splittable = (depth < DEPTH) & np.any(it["cls"] != 0, axis=1)
            wrong_way = ((it["case"] > 0) & (o["S_lo"] <= 0)) | ((it["case"] < 0) & (o["S_hi"] >= 0))
            loose = ~bad & splittable & wrong_way
            keep = ~bad & ~loose
            for key in HULL:
                (np.minimum if key.endswith("_lo") else np.maximum).at(H[key], it["cell"][keep], (nxt if key in nxt else o)[key][keep])
            if self.claim.adaptive:
                pieces.append({k: (it if k in it else o)[k][keep & (it["case"] != 0)] for k in PIECE})
            stuck = bad & ~splittable
            if stuck.any():
                j = int(np.flatnonzero(stuck)[0])
                i1, i2 = divmod(int(it["cell"][j]), ns)
                what = (
                    "its enclosure is not found or its gains do not bound the command"
                    if not o["ok"][j]
                    else (
                        f"s over the period in [{t_lo[j]:.6g}, {t_hi[j]:.6g}] leaves the band {band:.6g}, or the next x1 in [{nxt['x1n_lo'][j]:.6g}, {nxt['x1n_hi'][j]:.6g}] leaves the grid"
                    )
                )
                case = {1: "UP", 0: "ZERO", -1: "DOWN"}[int(it["case"][j])]
                raise Failed(
                    f"{self.name}: kept cell ({i1}, {i2}) (x1 in [{self.e1[i1]:.6g}, {self.e1[i1 + 1]:.6g}], s in [{self.es[i2]:.6g}, {self.es[i2 + 1]:.6g}]), a {case} item: {what} (check 2)"
                )
            if not (bad | loose).any():
                break
            todo = _halve(_rows(it, bad | loose), self.claim)
        return {k: v.reshape(n, ns) for k, v in H.items()}, pieces

    def _hulls(self, cells):
        """``images`` of the cells, in parts on every core (each part alone, then their hulls)."""
        workers = min(os.cpu_count() or 1, 8)
        if workers == 1 or len(cells) < PARALLEL_CELLS:
            hulls, pieces = self.images(cells)
            return hulls, _joined(pieces)
        with concurrent.futures.ThreadPoolExecutor(workers) as pool:  # NumPy's loops run without the GIL
            parts = list(pool.map(self.images, np.array_split(cells, 2 * workers)))
        hulls = {k: (np.minimum if k.endswith("_lo") else np.maximum).reduce([p[0][k] for p in parts]) for k in parts[0][0]}
        return hulls, _joined([piece for p in parts for piece in p[1]])

    def commands(self, pieces):
        """(4.5): the file's v_down and v_up bound every command after entering (``adaptive``,
        from the kept items ``pieces``; part of check 2)."""
        cl, ns = self.claim, len(self.es) - 1
        ups, downs = pieces["case"] > 0, pieces["case"] < 0
        if downs.any():
            col = pieces["cell"][downs] // ns
            falling = {
                "col": col,
                "mag": pieces["mag_hi"][downs],
                "rate": -pieces["S_hi"][downs],
                "r2": np.maximum(np.abs(pieces["r2_lo"][downs]), np.abs(pieces["r2_hi"][downs])),
                "gain": pieces["gain_hi"][downs],
            }
            drop = float(up(cl.band - min(0.0, float(pieces["s_lo"][downs].min()))))  # from the band's top to the lowest DOWN sample
            need = down_bounds(cl.observer, falling, len(self.e1) - 1, float(np.min(dn(np.diff(self.e1)))), cl.dt, drop)
            short = np.flatnonzero(np.isin(np.arange(len(need)), col) & ~(need <= self.v_down))
            if short.size:
                i = int(short[0])
                raise Failed(
                    f"{self.name}: column {i}'s DOWN command bound v_down = {self.v_down[i]:.6g} is below the {need[i]:.6g} "
                    f"the streak lemma of (4.5) proves there (check 2)"
                )
        rising = {k: pieces[key][ups] for k, key in (("gain", "gain_hi"), ("mag", "mag_hi"), ("rate", "S_lo"), ("s_hi", "s_hi"))}
        need = up_bound(cl.observer, cl.gain_rtol, rising, cl.band, cl.dt)
        if not need <= self.v_up:
            raise Failed(f"{self.name}: the UP command's bound v_up = {self.v_up:.6g} is below the {need:.6g} (4.5) proves (check 2)")

    # ------------------------------------------------------------------ the invariant on the grid

    def line(self, side, cols, x):
        """An enclosure (lo, hi) of the real value at x1 = x of the columns' ``cols`` upper (side +1)
        or lower (-1) line, base + side k d (x - anchor) with k >= 0; +-inf (no bound) where a column
        has no line (k = inf). Exact where the line's term is 0, so a line at its anchor is its base."""
        L = self.lines[side]
        k, d, base, anchor = (L[p][cols] for p in ("k", "d", "base", "anchor"))
        diff = np.asarray(x, float) - anchor  # its sign is exact, and 0 only where x = anchor
        a, b = np.where(diff == 0, 0.0, dn(diff)), np.where(diff == 0, 0.0, up(diff))
        t_lo, t_hi = np.where(d > 0, a, -b), np.where(d > 0, b, -a)  # d (x - anchor)
        held = np.isfinite(k)
        kk = np.where(held, k, 0.0)
        with np.errstate(invalid="ignore"):  # k t >= m_lo, with the sign of t (k >= 0): an underflow stays 0
            m_lo = np.where(t_lo >= 0, np.maximum(0.0, dn(kk * t_lo)), dn(kk * t_lo))
            m_hi = np.where(t_hi <= 0, np.minimum(0.0, up(kk * t_hi)), up(kk * t_hi))
        exact_lo, exact_hi = m_lo == 0, m_hi == 0  # the term's bound is 0: the base itself, no rounding
        if side > 0:
            lo = np.where(exact_lo, base, dn(base + m_lo))
            hi = np.where(exact_hi, base, up(base + m_hi))
        else:
            lo = np.where(exact_hi, base, dn(base - m_hi))
            hi = np.where(exact_lo, base, up(base - m_lo))
        far = side * np.inf
        return np.where(held, lo, far), np.where(held, hi, far)

    def cut(self, cols, xa, xb, s_lo, s_hi):
        """[s_lo, s_hi] of samples at x1 in [xa, xb], cut to the lines of the columns ``cols``
        (linear in x1: their values at xa and xb bound them)."""
        hi = np.minimum(s_hi, np.maximum(self.line(1, cols, xa)[1], self.line(1, cols, xb)[1]))
        lo = np.maximum(s_lo, np.minimum(self.line(-1, cols, xa)[0], self.line(-1, cols, xb)[0]))
        return lo, hi

    def check(self) -> int:
        """Checks 1-4 on this box; returns the number of kept cells."""
        cl, dt = self.claim, self.claim.dt
        n1, ns = self.kept.shape
        H, pieces = self._hulls(np.flatnonzero(self.kept.reshape(-1)))
        if cl.adaptive:
            self.commands(pieces)
        live = self.kept & np.isfinite(H["sn_lo"])
        cols = np.arange(n1)
        ends = [self.line(side, cols, self.e1[:-1]) for side in (1, -1)] + [self.line(side, cols, self.e1[1:]) for side in (1, -1)]
        up_min, up_max = np.minimum(ends[0][0], ends[2][0]), np.maximum(ends[0][1], ends[2][1])  # the upper line over the column
        lo_min, lo_max = np.minimum(ends[1][0], ends[3][0]), np.maximum(ends[1][1], ends[3][1])
        if any(np.isnan(v).any() for v in (up_min, up_max, lo_min, lo_max)):
            raise Failed(f"{self.name}: a barrier line's value is not a number (check 3)")
        bottom, top = self.es[:-1][None, :], self.es[1:][None, :]
        # 1. X0: the cells that meet |s| <= eps(y), |x1| <= b1 are kept, inside their column's lines
        x0 = self._x0_cells()
        lost = x0 & ~self.kept
        if lost.any():
            i, j = np.argwhere(lost)[0]
            raise Failed(
                f"{self.name}: cell ({i}, {j}) meets X0 (|s| <= eps(y) (3.9)-(3.11), |x1| <= {cl.b1:.6g}) and is not kept (check 1)"
            )
        out = x0 & ~((top <= up_min[:, None]) & (bottom >= lo_max[:, None]))  # every test below fails on NaN
        if out.any():
            i, j = np.argwhere(out)[0]
            raise Failed(
                f"{self.name}: cell ({i}, {j}) meets X0 but its s range [{self.es[j]:.6g}, {self.es[j + 1]:.6g}] is not inside column {i}'s lines (check 1)"
            )
        # 3. the lines' lemma on every live cell that can hold a sample within them
        for side, word in ((1, "upper"), (-1, "lower")):
            L = self.lines[side]
            held = np.isfinite(L["k"])
            d = L["d"][:, None]
            move = np.where(d > 0, H["r2_lo"], -H["r2_hi"])  # inf of d x2 over the period
            k = np.where(held, L["k"], 0.0)[:, None]
            kdt_lo, kdt_hi = dn(k * dt), up(k * dt)
            with np.errstate(invalid="ignore", over="ignore"):  # the cells without items hold +-inf hulls: masked
                push = np.where(move >= 0, dn(kdt_lo * move), dn(kdt_hi * move))  # a lower bound of k Ts inf(d x2)
                if side > 0:
                    near = live & ~(bottom > up_max[:, None]) & held[:, None]
                    gap = np.minimum(0.0, up(top - up_min[:, None]))
                    worst = up(up(gap + up(dt * H["S_hi"])) - push)
                    fails = near & ~(worst <= 0)
                else:
                    near = live & ~(top < lo_min[:, None]) & held[:, None]
                    gap = np.maximum(0.0, dn(bottom - lo_max[:, None]))
                    worst = dn(dn(gap + dn(dt * H["S_lo"])) + push)
                    fails = near & ~(worst >= 0)
            if fails.any():
                i, j = np.argwhere(fails)[0]
                raise Failed(
                    f"{self.name}: column {i}'s {word} line (k = {L['k'][i]:.6g}, base {L['base'][i]:.6g}) does not hold on cell ({i}, {j}): "
                    f"a sample within it may cross it at the next sample ({'<= 0' if side > 0 else '>= 0'} fails: {worst[i, j]:.3g}) (check 3)"
                )
        # 4. the images: inside the lines of every other column they reach, their cells kept
        src = np.flatnonzero(live.reshape(-1))
        si = src // ns
        a, b = H["x1n_lo"].reshape(-1)[src], H["x1n_hi"].reshape(-1)[src]
        sn_lo, sn_hi = H["sn_lo"].reshape(-1)[src], H["sn_hi"].reshape(-1)[src]
        c0 = np.searchsorted(self.e1[1:], a, "left")  # the first column whose right edge is >= a
        c1 = np.searchsorted(self.e1[:-1], b, "right") - 1
        missing = np.concatenate([np.zeros((n1, 1), int), np.cumsum(~self.kept, axis=1)], axis=1)
        for off in range(int(np.max(c1 - c0, initial=-1)) + 1):
            j = c0 + off
            on = j <= c1
            jj = np.where(on, j, 0)
            # the part of the image in column jj, its s cut to its own column's lines there (linear in x1: their ends)
            s_lo, s_hi = self.cut(si, np.maximum(a, self.e1[jj]), np.minimum(b, self.e1[jj + 1]), sn_lo, sn_hi)
            on &= ~(s_lo > s_hi)
            other = on & (jj != si)
            bad_entry = other & ~((s_hi <= up_min[jj]) & (s_lo >= lo_max[jj]))
            if bad_entry.any():
                r = int(np.flatnonzero(bad_entry)[0])
                raise Failed(
                    f"{self.name}: the image of kept cell {divmod(int(src[r]), ns)} (s in [{s_lo[r]:.6g}, {s_hi[r]:.6g}] at the next sample) enters column {jj[r]} "
                    f"outside its lines [{lo_max[jj[r]]:.6g}, {up_min[jj[r]]:.6g}] (check 4)"
                )
            lo, hi = np.maximum(s_lo, lo_min[jj]), np.minimum(s_hi, up_max[jj])
            some = on & ~(lo > hi)
            k0 = np.clip(np.searchsorted(self.es[1:], lo, "left"), 0, ns - 1)
            k1 = np.clip(np.searchsorted(self.es[:-1], hi, "right") - 1, 0, ns - 1)
            holes = some & (missing[jj, k1 + 1] - missing[jj, k0] > 0)
            if holes.any():
                r = int(np.flatnonzero(holes)[0])
                row = ~self.kept[jj[r], k0[r] : k1[r] + 1]
                raise Failed(
                    f"{self.name}: the image of kept cell {divmod(int(src[r]), ns)} meets cell ({jj[r]}, {k0[r] + int(np.argmax(row))}), "
                    f"which is not kept (check 4)"
                )
        return int(self.kept.sum())

    def _x0_cells(self):
        """The cells that may meet X0 = {|x1| <= b1, |s| <= eps(y)}: for the widest Q_i of the
        classes possible in the cell, eps = sum c_i width_i (3.9)-(3.11), rounded up."""
        cl, c = self.claim, self.claim.c
        n1, ns = self.kept.shape
        i, j = np.divmod(np.arange(n1 * ns), ns)
        x1a, x1b, sa, sb = self.e1[i], self.e1[i + 1], self.es[j], self.es[j + 1]
        x2a, x2b = _x2_range(c, x1a, x1b, sa, sb)
        (brd_lo, brd_hi), (bld_lo, bld_hi) = cl.design["b_r"], cl.design["b_l"]
        eps = np.zeros(len(i))
        for ch, (lo, hi) in enumerate(((x1a, x1b), (x2a, x2b))):
            k = self.classes(lo, hi, ch)
            # the width of Q_i (3.6) on each class possible in the cell: y > 0 b_r's, y < 0 b_l's, y = 0 [-b_l^max, b_r^max]
            widths = [np.where(k[1][0], up(brd_hi[ch] - brd_lo[ch]), 0.0), np.where(k[-1][0], up(bld_hi[ch] - bld_lo[ch]), 0.0)]
            widths.append(np.where(k[0][0], up(brd_hi[ch] + bld_hi[ch]), 0.0))
            eps = up(eps + up(c[ch] * np.maximum.reduce(widths)))
        s_abs = np.where((sa <= 0) & (sb >= 0), 0.0, np.minimum(np.abs(sa), np.abs(sb)))
        return ((s_abs <= eps) & (x1a <= cl.b1) & (x1b >= -cl.b1)).reshape(n1, ns)


def _command_cuts(out, case, adaptive: bool):
    """The UP/DOWN items whose command range |v| in [mag_lo, mag_hi] is cut, and its pieces (row,
    v_a, v_b): at most U_PIECE wide, and for (4.5) a DOWN range split where the gains' own range
    ends, so that the observer's raise beyond theta K is pieces of its own (the least |v| bounds
    sup s' of a DOWN item)."""
    lo, hi, gain = out["mag_lo"], out["mag_hi"], out["gain_hi"]
    some = out["valid"] & out["gains_ok"] & (case != 0) & np.isfinite(hi - lo)
    mid = np.where(adaptive & some & (case < 0) & (lo < gain) & (gain < hi), gain, hi)
    wide = some & ((mid < hi) | (hi - lo > U_PIECE))
    w = np.flatnonzero(wide)
    raised = w[mid[w] < hi[w]]
    cuts = [_pieces(w, lo[w], mid[w], U_PIECE), _pieces(raised, mid[raised], hi[raised], RAISE_PIECE)]
    return (wide, *(np.concatenate(part) for part in zip(*cuts)))


def _joined(parts):
    """One dict of arrays from those of a list (None for none: a constant theta collects none)."""
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else None


def _halve(it, claim):
    """Both halves of each item's y box along its widest channel (in units of x)."""
    m = np.minimum(np.minimum(claim.m_r, claim.m_l), 1.0)
    w = np.where(it["cls"] != 0, (it["yhi"] - it["ylo"]) / m, -1.0)
    ch = np.argmax(w, axis=1)
    rows = np.arange(len(ch))
    mid = 0.5 * (it["ylo"][rows, ch] + it["yhi"][rows, ch])
    low = {k: v.copy() for k, v in it.items()}
    high = {k: v.copy() for k, v in it.items()}
    low["yhi"][rows, ch] = mid
    high["ylo"][rows, ch] = mid
    return {k: np.concatenate([low[k], high[k]]) for k in it}
