"""The layer certificate on the states a trajectory can visit after it has entered the layer
(docs/design.md section 11): for every p in P, every x0 with |s(x0)| <= eps(y(x0)) in the region,
s stays in the band [-eps2^max, eps1^max] at every later sample and between samples.

No sign lemma is needed. The argument is an inductive invariant found as a fixpoint on a grid of
the plane (x1, s) (n = 2), in which the region |x1| <= B1, |s| <= eps^max is a rectangle:

    X_0 = the grid cells that meet the entered set {x : |s(x)| <= eps(y(x))},
    X_{j+1} = X_j  union  the cells, within the barriers, that meet the image of a cell of X_j,

stopping when nothing changes. The image of a cell is the certificate's own one-period enclosure
(``_period.one_period``: the law's gains on the inner and outer boxes of the cell's measurements, the
actuator's input set for the held command, the a-priori enclosure R of the period, S = s' over R):
x1 moves by Ts [inf x2, sup x2] over R and s by Ts [inf S, sup S].

Cell by cell alone the fixpoint creeps: the image of a cell meets the cell itself, so wherever
s' may be > 0 it climbs a cell per period, however slowly s really rises while x1 sweeps past.
So every column of cells also carries two barriers, lines in (x1, s) from the s range the column
is entered with, s <= b + sigma d (x1 - edge) and s >= a - tau d' (x1 - edge'): a sample of a
cell below the upper line stays below it if  min(0, s_top - b) + Ts (sup S - sigma inf d x2) <= 0
(the lemma of ``_slope``: s rises by at most Ts sup S while the line rises by sigma times the
motion along x1). Cells beyond the lines are not visited, and successors entering other columns
obey the lines too. Every x_k after entering lies in the fixpoint (induction), and every cell of
it keeps s in the band over its whole period, or the result is "undecided" and says where the
image leaves it. The dead zone's Theorem 3 law is memoryless; for the backlash the held input is
covered by its input set whatever the history, and the adaptive command (4.5) by the bounds of
``_certify``: on DOWN samples, a bound per column of the grid from the proven decrease of the
fixpoint's own DOWN cells near it (``streak_bounds``), raised until it holds every streak.
"""

from __future__ import annotations

import collections
import fractions
import functools
import itertools
import math
import time

import jax
import numpy as np

from ._certfile import claim_inputs
from ._certify import (
    U_PIECE,
    UP_DRIFT_REACH,
    Certificate,
    check_arguments,
    command_bounds,
    cut_pieces,
    engagement_top,
    streak_bounds,
    streak_start,
    up_drift_bound,
)
from ._config import check_int
from ._period import (
    DOWN,
    ENCLOSURE_ROUNDS,
    FULL_PIECE,
    UP,
    ZERO,
    Region,
    Setup,
    batch_rows,
    is_adaptive,
    may_take,
    one_period,
    scaled_sets,
    state_ends,
    true_sets,
)
from ._scenario import Scenario, check_positive_sets, described
from ._uncertain import is_int

GRID = (192, 48)  # cells along x1 and s of the first grid; each refinement doubles both
X1_MARGIN = 1.125  # the grid reaches this many times B1 along x1: room for the images of cells at |x1| = B1
REFINE = 2  # refinements of the grid after an image leaves the band or the region
Y_PIECE = 0.5  # pieces of a cell's measurements, in units of the width 2 m rho_b of one Q_i
STREAK_SLACK = 0.01  # a short column's next DOWN bound: its streak bound widened by this, relative, doubled each round
STREAK_ROUNDS = 5  # raises of the adaptive DOWN bound (4.5) per grid, after the fixpoint with the gains alone
MAX_ITEMS = 30_000_000  # kept one-period enclosures per certificate (the halved parents and command pieces evaluated on the way are not counted): a bound on time
SPLITS = 6  # halvings of P that lead to a box before it is given up (1/64 of P): past them a failing box is
# most likely a corner chase, its failing cell reached from every smaller box around it
MAX_DEPTH = 16  # cuts of P at most in uncertified_boxes (halvings: a box of 2^-16 of P): its budget, not this, should stop it
CUTS = (0.75, 0.875, 0.9375)  # the clean side's shares of a box tried by uncertified_boxes' one-sided cuts (_cut)
REFINE_DEPTH = 6  # halvings of an item's measurement box before its image is given up
BATCH = 1024  # items per kernel call: most calls are a round's remainder, padded to a full batch
# (backlash at spread 1.2: 15.7-17.8 s against 19.5-22.4 s with 2048 in alternating runs; 512 no faster)
IN_FLIGHT = 16  # batches dispatched ahead of the one read back (outputs of about 120 kB each)
FIRST_ROUNDS = 2  # rounds of the a-priori enclosure in the kernel's first pass: enough for all but a few items
ENTRY_STEPS = 8  # entry ranges are rounded outward to 1/ENTRY_STEPS of a cell's height


def _dn(v):
    return np.nextafter(v, -np.inf)


def _up(v):
    return np.nextafter(v, np.inf)


class _Grid:
    """Cells [e1_i, e1_{i+1}] x [es_j, es_{j+1}] of the rectangle |x1| <= B1, |s| <= band."""

    def __init__(self, b1: float, band: float, shape):
        self.e1 = np.linspace(-b1, b1, shape[0] + 1)
        self.es = np.linspace(-band, band, shape[1] + 1)
        self.shape = shape

    def boxes(self, idx):
        """(x1_lo, x1_hi, s_lo, s_hi) of the cells with flat indices idx."""
        i, j = np.unravel_index(idx, self.shape)
        return self.e1[i], self.e1[i + 1], self.es[j], self.es[j + 1]

    def columns(self, x1a, x1b):
        """The first and last column (closed) met by each x1 range [x1a, x1b]."""
        n1 = self.shape[0]
        i0 = np.clip(np.searchsorted(self.e1[1:], x1a, "left"), 0, n1 - 1)
        return i0, np.clip(np.searchsorted(self.e1[:-1], x1b, "right") - 1, 0, n1 - 1)

    def touched(self, x1a, x1b, sa, sb, cols=None) -> np.ndarray:
        """The cells that meet any of the boxes [x1a, x1b] x [sa, sb] (closed), as a mask
        (``cols``: their ``columns`` where known)."""
        n1, ns = self.shape
        i0, i1 = self.columns(x1a, x1b) if cols is None else cols
        j0 = np.clip(np.searchsorted(self.es[1:], sa, "left"), 0, ns - 1)
        j1 = np.clip(np.searchsorted(self.es[:-1], sb, "right") - 1, 0, ns - 1)
        diff = np.zeros((n1 + 1, ns + 1), np.int64)  # 2-D difference array: one rectangle per box
        np.add.at(diff, (i0, j0), 1)
        np.add.at(diff, (i0, j1 + 1), -1)
        np.add.at(diff, (i1 + 1, j0), -1)
        np.add.at(diff, (i1 + 1, j1 + 1), 1)
        return np.cumsum(np.cumsum(diff, 0), 1)[:n1, :ns] > 0


def _classes(x_lo, x_hi, m_r, m_l, br, bl):
    """Per channel, the sign classes of y = phi(x) (2.2) possible for x in [x_lo, x_hi] and true
    breakpoints in br, bl, with their y ranges (rounded outward): {cls: (ylo, yhi, possible)}."""
    (br_lo, br_hi), (bl_lo, bl_hi) = br, bl
    pos = (np.maximum(0.0, _dn(m_r * _dn(x_lo - br_hi))), _up(m_r * _up(x_hi - br_lo)), x_hi > br_lo)
    neg = (_dn(m_l * _dn(x_lo + bl_lo)), np.minimum(0.0, _up(m_l * _up(x_hi + bl_hi))), x_lo < -bl_lo)
    zero = (np.zeros_like(x_lo), np.zeros_like(x_lo), (x_hi >= -bl_hi) & (x_lo <= br_hi))
    return {1: pos, -1: neg, 0: zero}


def _x2_range(c, x1_lo, x1_hi, s_lo, s_hi):
    c1, c2 = c
    return _dn(_dn(s_lo - _up(c1 * x1_hi)) / c2), _up(_up(s_hi - _dn(c1 * x1_lo)) / c2)


def _split_range(lo, hi, width):
    """Pieces of [lo_r, hi_r] of at most ``width`` each, per row r: (row, piece lo, piece hi)."""
    n = np.where(hi > lo, np.ceil((hi - lo) / width), 1).astype(int)
    rep, a, b = cut_pieces(lo, hi, np.maximum(n, 1))
    return rep, a, b


def _items(sc: Scenario, sets, grid: _Grid, idx) -> dict:
    """Every (cell, sign classes of y, y-piece, case) of the cells idx: the inputs of ``one_period``.
    A cell's measurements are cut in pieces of at most Y_PIECE * 2 m rho_b per channel, so that
    the controller's boxes Q(y) over a piece share an inner box (the law's lower gains)."""
    x1a, x1b, sa, sb = grid.boxes(idx)
    x2a, x2b = _x2_range(sc.c, x1a, x1b, sa, sb)
    lo, hi = np.stack([x1a, x2a], 1), np.stack([x1b, x2b], 1)
    per = [
        _classes(
            lo[:, i], hi[:, i], sc.sensors.m_r[i], sc.sensors.m_l[i], (sets.b_r[0][i], sets.b_r[1][i]), (sets.b_l[0][i], sets.b_l[1][i])
        )
        for i in range(2)
    ]
    rho = np.minimum(np.asarray(sc.sensors.b_r.radius, float), np.asarray(sc.sensors.b_l.radius, float))
    width = [Y_PIECE * 2.0 * rho[i] * min(sc.sensors.m_r[i], sc.sensors.m_l[i]) for i in range(2)]
    parts = []
    for k1, k2 in itertools.product((-1, 0, 1), repeat=2):
        (a1, b1, ok1), (a2, b2, ok2) = per[0][k1], per[1][k2]
        rows = np.flatnonzero(ok1 & ok2)
        r1, p1a, p1b = _split_range(a1[rows], b1[rows], width[0]) if k1 else (np.arange(len(rows)), a1[rows], b1[rows])
        # every piece of channel 1 with every piece of channel 2 of the same cell
        r2, p2a, p2b = _split_range(a2[rows], b2[rows], width[1]) if k2 else (np.arange(len(rows)), a2[rows], b2[rows])
        start2 = np.searchsorted(r2, np.arange(len(rows)))
        count2 = np.bincount(r2, minlength=len(rows))
        take1 = np.repeat(np.arange(len(r1)), count2[r1])
        take2 = start2[r1[take1]] + (np.arange(len(take1)) - np.repeat(np.cumsum(count2[r1]) - count2[r1], count2[r1]))
        cell_rows = rows[r1[take1]]
        parts.append((cell_rows, np.stack([p1a[take1], p2a[take2]], 1), np.stack([p1b[take1], p2b[take2]], 1), (k1, k2)))
    # per class pair, its pieces under each case in turn (UP, ZERO, DOWN)
    cases = (UP, ZERO, DOWN)
    tri = lambda v: np.concatenate([v] * len(cases))
    at = np.concatenate([tri(p[0]) for p in parts])
    n = len(at)
    return {
        "cell": idx[at],
        "ylo": np.concatenate([tri(p[1]) for p in parts]),
        "yhi": np.concatenate([tri(p[2]) for p in parts]),
        "cls": np.repeat(np.array([p[3] for p in parts], np.int8), [len(cases) * len(p[0]) for p in parts], axis=0),
        "case": np.concatenate([np.repeat(np.array(cases, np.int8), len(p[0])) for p in parts]),
        "x_lo": lo[at],
        "x_hi": hi[at],
        "s_a": sa[at],
        "s_b": sb[at],
        "v_a": np.full(n, FULL_PIECE[0]),
        "v_b": np.full(n, FULL_PIECE[1]),
    }


def refinements(x1_edges, first: int) -> int:
    """How often a grid of ``first`` columns was doubled to have the column edges ``x1_edges``."""
    return round(math.log2((len(x1_edges) - 1) / first))


def _entered(sc: Scenario, sts: Setup, sets, grid: _Grid, b1: float) -> np.ndarray:
    """The cells that meet the entered set |s| <= eps(y) (3.9)-(3.11), |x1| <= b1: for some possible
    sign class of the measurements, the cell holds an s with |s| <= eps of that class (an outer cover)."""
    idx = np.arange(grid.shape[0] * grid.shape[1])
    x1a, x1b, sa, sb = grid.boxes(idx)
    x2a, x2b = _x2_range(sc.c, x1a, x1b, sa, sb)
    lo, hi = (x1a, x2a), (x1b, x2b)
    rho_r, rho_l = np.asarray(sc.sensors.b_r.radius, float), np.asarray(sc.sensors.b_l.radius, float)
    wide = np.asarray(sc.sensors.b_r.nominal) + rho_r + np.asarray(sc.sensors.b_l.nominal) + rho_l  # width of Q_i at y_i = 0
    eps = np.zeros(len(idx))
    for i in range(2):
        cl = _classes(
            lo[i], hi[i], sc.sensors.m_r[i], sc.sensors.m_l[i], (sets.b_r[0][i], sets.b_r[1][i]), (sets.b_l[0][i], sets.b_l[1][i])
        )
        width = np.where(cl[0][2], wide[i], 2.0 * max(rho_r[i], rho_l[i]))  # the widest class possible in the cell
        eps = eps + sc.c[i] * width
    s_abs = np.where((sa <= 0) & (sb >= 0), 0.0, np.minimum(np.abs(sa), np.abs(sb)))
    return ((s_abs <= _up(eps * (1 + 1e-12))) & (x1a <= b1) & (x1b >= -b1)).reshape(grid.shape)


OUTPUTS = (
    "S_lo",
    "S_hi",
    "mag_lo",
    "mag_hi",
    "gain_hi",
    "s_lo",
    "s_hi",
    "x1_lo",
    "x1_hi",
    "r2_lo",
    "r2_hi",
    "valid",
    "bounds_ok",
    "gains_ok",
)
INPUTS = ("ylo", "yhi", "cls", "case", "v_a", "v_b", "x_lo", "x_hi", "s_a", "s_b", "vdn")


@functools.lru_cache(maxsize=16)
def _kernel(sts: Setup):
    # only the outputs the fixpoint reads: XLA drops the rest (the one-step lemma's status, the
    # split score's gradient). One device: on the CPU its program already runs on every core
    # (a batch split over one device per core ran no faster, docs/performance.md). The rounds of
    # the a-priori enclosure are an argument: one program for FIRST_ROUNDS and ENCLOSURE_ROUNDS
    cell = lambda sets, rounds, *a: {k: v for k, v in one_period(sts, sets, *a, rounds=rounds).items() if k in OUTPUTS}
    # fully optimised (the default): about 3x the throughput of _certify's level 0, for a longer compile
    return jax.jit(jax.vmap(cell, in_axes=(None, None, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, None, 0)))


def _evaluate(sts: Setup, sets, items: dict, vup_hi) -> dict:
    """``one_period`` on every item (the fixpoint's OUTPUTS), each with its column's DOWN command
    bound ``vdn``. Items whose case the law cannot take (``may_take``: a third of them at spread
    1.2) get no enclosure: their outputs are 0 and not valid, as the kernel would find. The others
    go through the kernel with FIRST_ROUNDS rounds of the a-priori enclosure, and the few valid
    ones whose bounds it did not find through the kernel with all ENCLOSURE_ROUNDS: a found
    enclosure stays as it is in later rounds, so every output of a valid item is the one of the
    full kernel. Only the valid items' outputs mean anything: every caller reads no others."""
    n = len(items["case"])
    rows = np.flatnonzero(may_take(sts, items["ylo"], items["yhi"], items["cls"], items["case"]))
    rows = rows if len(rows) else np.arange(min(n, 1))  # one row at least: every output gets its shape
    kernel = _kernel(sts)
    got = _batches(functools.partial(kernel, sets, FIRST_ROUNDS), {k: items[k][rows] for k in INPUTS}, vup_hi)
    again = np.flatnonzero(got["valid"] & ~got["bounds_ok"])
    if len(again):
        more = _batches(functools.partial(kernel, sets, ENCLOSURE_ROUNDS), {k: items[k][rows[again]] for k in INPUTS}, vup_hi)
        for k, v in more.items():
            got[k][again] = v
    if len(rows) == n:
        return got
    res = {k: np.zeros((n,) + v.shape[1:], v.dtype) for k, v in got.items()}
    for k, v in got.items():
        res[k][rows] = v
    return res


def _batches(kernel, todo: dict, vup_hi) -> dict:
    """``kernel`` on the rows of ``todo`` in batches of BATCH, the last one padded. Up to
    IN_FLIGHT batches are dispatched before the first is read back, so that on an accelerator the
    host prepares the next while the device computes (on the CPU a batch keeps both cores busy
    itself, docs/performance.md), and the outputs held at once stay bounded."""
    m = len(todo["case"])
    got, running = {}, collections.deque()

    def collect():
        start, size, out = running.popleft()
        for k, v in out.items():
            if k not in got:
                got[k] = np.empty((m,) + v.shape[1:], v.dtype)
            got[k][start : start + size] = np.asarray(v)[:size]

    for start in range(0, m, BATCH):
        part = [todo[k][start : start + BATCH] for k in INPUTS]
        size = len(part[0])
        part = [batch_rows(v, BATCH) for v in part]
        running.append((start, size, kernel(*part[:-1], vup_hi, part[-1])))
        if len(running) > IN_FLIGHT:
            collect()
    while running:
        collect()
    return got


def _halve_y(items: dict, m) -> dict:
    """Both halves of each item's measurement box along its widest channel in x units (``m``: the
    sensors' least slope per channel): the low halves, then the high ones."""
    w = np.where(items["cls"] != 0, (items["yhi"] - items["ylo"]) / np.minimum(m, 1.0), -1.0)
    dim = np.argmax(w, axis=1)
    n = len(dim)
    rows = np.arange(n)
    mid = 0.5 * (items["ylo"][rows, dim] + items["yhi"][rows, dim])
    out = {k: np.concatenate([v, v]) for k, v in items.items()}
    out["yhi"][rows, dim] = mid
    out["ylo"][n + rows, dim] = mid
    return out


def _step_bounds(dt: float, out: dict) -> dict:
    """From one item's enclosure: s over the period and the box (x1, s) at the next sample,
    rounded outward."""
    S_lo, S_hi = out["S_lo"], out["S_hi"]
    s_next_lo, s_next_hi = _dn(out["s_lo"] + _dn(dt * S_lo)), _up(out["s_hi"] + _up(dt * S_hi))
    return {
        "t_lo": np.where(S_lo >= 0, out["s_lo"], s_next_lo),  # exact when s cannot fall
        "t_hi": np.where(S_hi <= 0, out["s_hi"], s_next_hi),
        "s_next_lo": s_next_lo,
        "s_next_hi": s_next_hi,
        "x1_next_lo": _dn(out["x1_lo"] + _dn(dt * out["r2_lo"])),
        "x1_next_hi": _up(out["x1_hi"] + _up(dt * out["r2_hi"])),
    }


def _images(sts: Setup, sets, items: dict, vup_hi, band: float, b1: float, cap: int, absorb, absorbed=None) -> tuple[int, dict | None]:
    """The one-period images of the items that the law can take. UP/DOWN items whose command range
    is wider than U_PIECE are evaluated again in absolute pieces of it (the same cell: the pieces
    cover its range); items whose image leaves the band or the region are refined, halving their
    measurement box up to REFINE_DEPTH times (a local branch and bound; the halves cover the box).
    At most ``cap`` items are evaluated in all: past it, loose items are kept as they are (sound)
    and an item that still leaves the band ends the evaluation as {"budget": True}.
    The final items go to ``absorb(items, results)`` as they are found (memory: one depth at a
    time), with the keys ``absorbed`` (of the items, of the results; default ``_ABSORBED``).
    Returns (items absorbed, None) or, if an item stays outside after refinement, (0, its
    record)."""
    used = kept = 0
    dt, sensors = sts.dt, sts.sc.sensors
    least_slope = np.minimum(np.asarray(sensors.m_r, float), np.asarray(sensors.m_l, float))
    todo, wanted = items, absorbed or _ABSORBED
    for depth in range(REFINE_DEPTH + 1):
        used += len(todo["case"])
        out = _evaluate(sts, sets, todo, vup_hi)
        width = out["mag_hi"] - out["mag_lo"]
        wide = out["valid"] & out["gains_ok"] & (todo["case"] != ZERO) & (dt > 0) & np.isfinite(width) & (width > U_PIECE)
        parts = [(todo, out, np.flatnonzero(~wide & out["valid"]))]  # the items the law can take: the narrow ones,
        if wide.any():  # then the pieces of the wide ones
            n = np.clip(np.ceil(width[wide] / U_PIECE), 2, 64).astype(int)
            rep, v_a, v_b = cut_pieces(out["mag_lo"][wide], out["mag_hi"][wide], n)
            sub = {k: v[np.flatnonzero(wide)[rep]] for k, v in todo.items()}
            sub["v_a"], sub["v_b"] = v_a, v_b
            out2 = _evaluate(sts, sets, sub, vup_hi)
            parts.append((sub, out2, np.flatnonzero(out2["valid"])))
        rows = functools.partial(_rows, parts)
        out = {k: rows(k, of=1) for k in _STEPPED}
        cls, case = rows("cls"), rows("case")
        b = _step_bounds(dt, out)
        bad = ~out["bounds_ok"] | ~(b["t_hi"] <= band) | ~(b["t_lo"] >= -band) | ~(b["x1_next_lo"] >= -b1) | ~(b["x1_next_hi"] <= b1)
        # sound but loose: an UP (DOWN) item whose s may fall (rise) lets the fixpoint creep along s;
        # refine it while the depth allows, then keep it as it is
        splittable = (depth < REFINE_DEPTH) & np.any(cls != 0, axis=1)  # a point y-box cannot be halved
        wrong_way = ((case == UP) & (out["S_lo"] <= 0)) | ((case == DOWN) & (out["S_hi"] >= 0))
        loose = ~bad & splittable & wrong_way
        keep = ~bad & ~loose
        res = {**out, **b}
        final = lambda sel, rows=rows, res=res: absorb({k: rows(k, sel) for k in wanted[0]}, {k: res[k][sel] for k in wanted[1]})
        final(keep)
        kept += int(keep.sum())
        if not (bad | loose).any():
            break
        if (bad & ~splittable).any():
            bad = bad & ~splittable
            j = int(np.flatnonzero(bad)[np.argmax(np.maximum(b["t_hi"] - band, -band - b["t_lo"])[bad])])
            one = np.arange(len(case)) == j
            item = {k: rows(k, one) for k in todo}
            where = {
                "case": {UP: "UP", ZERO: "ZERO", DOWN: "DOWN"}[int(case[j])],
                "x1": [float(item["x_lo"][0, 0]), float(item["x_hi"][0, 0])],
                "s": [float(item["s_a"][0]), float(item["s_b"][0])],
                "y": [[float(a), float(c)] for a, c in zip(item["ylo"][0], item["yhi"][0])],
                "s_over_period": [float(b["t_lo"][j]), float(b["t_hi"][j])],
                "enclosure_found": bool(out["bounds_ok"][j]),
                "_item": item,  # for the split of P (popped there)
            }
            return 0, where
        if used + 2 * int((bad | loose).sum()) > cap:  # the budget: no more halving
            if bad.any():
                return 0, {"budget": True}
            final(loose)
            kept += int(loose.sum())
            break
        # the halves keep their command piece [v_a, v_b]: the law's |v| over a half lies inside the
        # parent's range (isotonicity), whose other pieces were kept over the whole parent box
        todo = _halve_y({k: rows(k, bad | loose) for k in todo}, least_slope)
    return kept, None


_STEPPED = ("S_lo", "S_hi", "s_lo", "s_hi", "x1_lo", "x1_hi", "r2_lo", "r2_hi", "mag_lo", "mag_hi", "gain_hi", "bounds_ok")
_ABSORBED = (  # what the fixpoint's cells and bounds take from a kept item: its keys, its results' keys
    ("cell", "case"),
    (
        "S_lo",
        "S_hi",
        "s_lo",
        "s_hi",
        "r2_lo",
        "r2_hi",
        "mag_hi",
        "gain_hi",
        "t_lo",
        "t_hi",
        "x1_next_lo",
        "x1_next_hi",
        "s_next_lo",
        "s_next_hi",
    ),
)


def _rows(parts, key: str, sel=None, of: int = 0) -> np.ndarray:
    """The values of ``key`` of the items (``of`` 0) or of their results (1) that the law can
    take, over every part (items, results, the rows taken) in turn; ``sel``: a mask over them."""
    got, at = [], 0
    for part in parts:
        idx = part[2]
        got.append(part[of][key][idx if sel is None else idx[sel[at : at + len(idx)]]])
        at += len(idx)
    return np.concatenate(got)


_HULL = (  # per cell, over its items: (key, item output, reduction, empty value)
    ("S_hi", "S_hi", np.maximum, -np.inf),
    ("S_lo", "S_lo", np.minimum, np.inf),
    ("r2_lo", "r2_lo", np.minimum, np.inf),
    ("r2_hi", "r2_hi", np.maximum, -np.inf),
    ("x1n_lo", "x1_next_lo", np.minimum, np.inf),
    ("x1n_hi", "x1_next_hi", np.maximum, -np.inf),
    ("sn_lo", "s_next_lo", np.minimum, np.inf),
    ("sn_hi", "s_next_hi", np.maximum, -np.inf),
)


def _slope(dt: float, gap, rise, progress, met):
    """Per column (row), the least slope sigma >= 0 of a barrier s = b + sigma * (progress along
    x1) that no sample crosses: for each cell met by the line (``met``), gap = min(0, distance
    from the cell to the barrier's base), ``rise`` an upper bound of the barrier-ward s' over the
    period and ``progress`` a lower bound of the motion along x1 in the barrier's direction; the
    cell keeps its samples below the barrier if gap + Ts (rise - sigma progress) <= 0 (checked
    rounded outward). NaN where no sigma does, 0 where the line meets no cell."""
    with np.errstate(all="ignore"):  # the cells not met may hold empty hulls (+-inf): masked out
        need = _up(gap + _up(dt * rise))  # the crossing distance with sigma = 0
        fwd = met & (progress > 0)
        ratio = np.where(fwd, _up(need / _dn(dt * progress)), -np.inf)
        sigma = _up(np.max(ratio, axis=1, initial=0.0) * (1 + 1e-9))[:, None]
        gain = np.where(progress > 0, _dn(_dn(dt * sigma) * progress), _dn(_up(dt * sigma) * progress))
        holds = np.all(~met | (_up(need - gain) <= 0), axis=1)
    return np.where(met.any(axis=1), np.where(holds, sigma[:, 0], np.nan), 0.0)


def _barrier(dt: float, w, es, col: dict, cells, base, side: int):
    """The barriers of columns (rows) of widths w: s <= base + k dist (``side`` +1) or
    s >= base - k dist (-1), dist = d (x1 - the column's edge where motion in direction d starts),
    k >= 0, that no sample of the column's cells ``cells`` crosses (``_slope``, over the cells that
    meet the barrier's side). The successor of a sample on its side obeys the same line at its own
    x1, in the column or not. Returns per column (k, d), the least k and on a tie d = -1; k = inf
    (d = 1) where neither direction holds."""
    near = es[1:] if side > 0 else es[:-1]  # the cell's edge towards the barrier
    far = es[:-1] if side > 0 else es[1:]
    with np.errstate(invalid="ignore"):
        gap = np.minimum(0.0, _up(side * (near[None, :] - base[:, None])))
    rise = col["S_hi"] if side > 0 else -col["S_lo"]
    best_k, best_d = np.full(len(base), np.inf), np.ones(len(base))
    for d in (1, -1):
        prog = col["r2_lo"] if d > 0 else -col["r2_hi"]
        k, k_new, active = np.zeros(len(base)), np.full(len(base), np.nan), np.ones(len(base), bool)
        while active.any():  # per column: steepen the line until the cells it meets need no more
            a = np.flatnonzero(active)
            edge = _up(base[a] + _up(k[a] * w[a])) if side > 0 else _dn(base[a] - _up(k[a] * w[a]))
            met = cells[a] & ((far[None, :] <= edge[:, None]) if side > 0 else (far[None, :] >= edge[:, None]))
            found = _slope(dt, gap[a], rise[a], prog[a], met)
            stop = np.isnan(found) | (found <= k[a])
            k_new[a] = found
            k[a[~stop]] = found[~stop]
            active[a[stop]] = False
        # proven on the cells met by the line of slope k >= k_new; the least k, d = -1 on a tie
        take = ~np.isnan(k_new) & ((k_new < best_k) if d > 0 else (k_new <= best_k))
        best_k, best_d = np.where(take, k_new, best_k), np.where(take, d, best_d)
    return best_k, best_d


def _line(barriers: dict, rows, side: int, x):
    """Upper (``side`` +1) or lower (-1) barrier bounds on s at x1 = x of the columns ``rows``
    (rounded outward); where a column has no barrier: none."""
    k, d, base, anchor = (barriers[side][key][rows] for key in ("k", "d", "base", "anchor"))
    dist = d * (np.asarray(x) - anchor)
    held = np.isfinite(k)
    return np.where(held, base + side * _up(np.where(held, k, 0.0) * _up(dist)), side * np.inf)


class _Fixpoint:
    """The reachable-cell fixpoint on one grid: its cells, its bounds, or where it fails.

    Cell by cell (every cell met by the one-period image of a visited cell is visited), the image
    of a cell meets the cell itself, so s could creep up a cell per period wherever s' may be > 0.
    So each column also carries two barriers in the plane (x1, s) (``_barrier``), based on the s
    range the column is entered with: no sample of the column crosses them, so cells beyond them
    are not visited, and the successors that other columns are entered with obey the lines too.
    Induction over the samples (columns closed: a sample on an edge is in both): each sample after
    entering the layer lies in a visited cell and within the barriers of every column it is in.
    Entry ranges and visited cells only grow, the barriers are recomputed from them each round,
    and the fixpoint is a round that changes neither.

    ``vdn``: the bound of the DOWN command per column (the adaptive rule (4.5); the gains alone for
    a constant theta). ``raise_down`` widens it where the streak bound needs more: the DOWN items
    of the evaluated cells there get the new part of the command range, and ``run`` goes on from
    where it stopped (the images only grow with the command, so the fixpoint is the one a fresh
    start with the wider bound would reach, and nothing evaluated before is lost)."""

    def __init__(self, sts: Setup, sets, grid: _Grid, band: float, b1: float, vup_hi, vdn):
        self.sts, self.sets, self.grid, self.band, self.b1, self.vup_hi = sts, sets, grid, band, b1, vup_hi
        self.vdn = np.asarray(vdn, float)
        n1 = grid.shape[0]
        r0 = _entered(sts.sc, sts, sets, grid, b1)
        self.visited, self.evaluated = r0.copy(), np.zeros_like(r0)
        self.cells = {k: np.full(grid.shape, empty) for k, _, _, empty in _HULL}
        self.entry = np.stack([np.where(r0, grid.es[:-1], np.inf).min(1), np.where(r0, grid.es[1:], -np.inf).max(1)], 1)
        self.edges = np.stack([grid.e1[:-1], grid.e1[1:]], 1)
        self.barriers = {
            side: {"k": np.full(n1, np.inf), "d": np.ones(n1), "base": np.zeros(n1), "anchor": self.edges[:, 0].copy()} for side in (1, -1)
        }
        self.bound = {1: np.full(n1, np.inf), -1: np.full(n1, -np.inf)}  # the highest and lowest s of a column's samples
        self.key = np.full((n1, 3), np.nan)  # per column: the entry range and live cells its barriers were found for
        self.cols = np.zeros((2, r0.size), np.intp)  # per cell: the first and last column its image meets
        self.dirty = np.zeros(r0.size, bool)  # cells whose image grew since ``cols`` was found
        self.lam = [-np.inf, -np.inf]
        self.down, self.evaluated_n, self.rounds = [], 0, 0
        # the UP pieces near the top of the command (4.5), for the observer's float32 drift
        # (up_drift_bound): no piece below the floor can reach it; the UP samples' highest gain and s
        self.up, self.up_floor, self.up_gain, self.up_s = [], engagement_top(sts.sc) * UP_DRIFT_REACH, -np.inf, -np.inf

    def _absorb(self, items, out):  # an evaluated part of the frontier: into the cells' hulls and the bounds
        for key, src, op, _ in _HULL:
            op.at(self.cells[key].reshape(-1), items["cell"], out[src])
        self.dirty[items["cell"]] = True
        self.lam[0] = max(self.lam[0], float(out["t_hi"].max(initial=-np.inf)))
        self.lam[1] = max(self.lam[1], float((-out["t_lo"]).max(initial=-np.inf)))
        up = items["case"] == UP
        if up.any():
            self.up_gain = max(self.up_gain, float(out["gain_hi"][up].max()))
            self.up_s = max(self.up_s, float(out["s_hi"][up].max()))
            high = up & (out["mag_hi"] >= self.up_floor)
            self.up.append({"mag": out["mag_hi"][high], "rate": out["S_lo"][high]})
        dn = items["case"] == DOWN
        if dn.any():
            r2 = np.maximum(np.abs(out["r2_lo"][dn]), np.abs(out["r2_hi"][dn]))
            col = items["cell"][dn] // self.grid.shape[1]
            self.down.append(
                {
                    "mag": out["mag_hi"][dn],
                    "rate": -out["S_hi"][dn],
                    "s_lo": out["s_lo"][dn],
                    "col": col,
                    "gain": out["gain_hi"][dn],
                    "r2": r2,
                }
            )

    def _image(self, items, max_items):  # None, or the run's end: budget or where an image leaves
        if self.evaluated_n + len(items["case"]) > max_items:
            return {"status": "budget", "evaluated": self.evaluated_n}
        kept, where = _images(
            self.sts, self.sets, items, self.vup_hi, self.band, self.grid.e1[-1], max_items - self.evaluated_n, self._absorb
        )
        if where is not None:
            if where.get("budget"):
                return {"status": "budget", "where": where, "evaluated": max_items}
            return {"status": "leaves", "where": where}
        self.evaluated_n += kept
        return None

    def raise_down(self, vdn, max_items):
        """The DOWN bound per column becomes ``vdn`` (>= the old one): the evaluated cells of the
        columns that grew get their DOWN items over the new part of the command range (absolute
        pieces [old, new], cut and refined as any item). Returns None, or how the run ended."""
        grew = np.flatnonzero(vdn > self.vdn)
        idx = np.flatnonzero(self.evaluated.reshape(-1))
        idx = idx[np.isin(idx // self.grid.shape[1], grew)]
        old, self.vdn = self.vdn, np.asarray(vdn, float)
        self.key[grew] = np.nan  # the columns' hulls may change: their barriers again
        if not len(idx):
            return None
        items = _items(self.sts.sc, self.sets, self.grid, idx)
        items = {k: v[items["case"] == DOWN] for k, v in items.items()}
        col = items["cell"] // self.grid.shape[1]
        items["v_a"], items["v_b"], items["vdn"] = old[col], self.vdn[col], self.vdn[col]
        return self._image(items, max_items)

    def run(self, max_items: int) -> dict:
        """Go on until the fixpoint closes (status "closed", with lam1, lam2 and the DOWN pieces),
        an image leaves the band or the grid ("leaves", with where), or ``max_items`` ("budget")."""
        dt, grid = self.sts.dt, self.grid
        cells, entry, barriers, bound, edges = self.cells, self.entry, self.barriers, self.bound, self.edges
        while True:
            frontier = np.flatnonzero((self.visited & ~self.evaluated).reshape(-1))
            if len(frontier):
                items = _items(self.sts.sc, self.sets, grid, frontier)
                items["vdn"] = self.vdn[items["cell"] // grid.shape[1]]
                stop = self._image(items, max_items)
                if stop is not None:
                    return self.ended(stop)
                self.evaluated.reshape(-1)[frontier] = True
            self.rounds += 1
            before = (self.visited.copy(), entry.copy())
            live = self.visited & np.isfinite(cells["sn_lo"])
            # the barriers of the columns whose entry range or visited cells changed
            key = np.column_stack([entry, live.sum(1)])
            changed = ~np.all(key == self.key, axis=1)
            self.key[changed] = key[changed]
            ch = np.flatnonzero(changed)
            held = ch[live[ch].any(1) & (entry[ch, 0] <= entry[ch, 1])]  # the changed columns that can hold a barrier
            col = {k: cells[k][held] for k in ("S_hi", "S_lo", "r2_lo", "r2_hi")}
            for side, base in ((1, entry[:, 1]), (-1, entry[:, 0])):
                bar = barriers[side]
                bar["k"][ch], bar["d"][ch], bar["base"][ch] = np.inf, 1.0, base[ch]
                bar["k"][held], bar["d"][held] = _barrier(dt, edges[held, 1] - edges[held, 0], grid.es, col, live[held], base[held], side)
                bar["anchor"][ch] = np.where(bar["d"][ch] > 0, edges[ch, 0], edges[ch, 1])
                ends = _line(barriers, ch, side, edges[ch, 0]), _line(barriers, ch, side, edges[ch, 1])
                bound[side][ch] = np.maximum(*ends) if side > 0 else np.minimum(*ends)
            allowed = (grid.es[:-1][None, :] <= bound[1][:, None]) & (grid.es[1:][None, :] >= bound[-1][:, None])
            # the images of the visited cells near a changed column, within the barriers
            grew = np.flatnonzero(self.dirty)
            self.cols[:, grew] = grid.columns(cells["x1n_lo"].reshape(-1)[grew], cells["x1n_hi"].reshape(-1)[grew])
            self.dirty[grew] = False
            src = np.flatnonzero(live.reshape(-1))
            i0, i1 = self.cols[:, src]
            near = np.concatenate([[0], np.cumsum(changed)])
            redo = (near[i1 + 1] > near[i0]) | changed[src // grid.shape[1]]
            src, i0, i1 = src[redo], i0[redo], i1[redo]
            src_col = src // grid.shape[1]
            x1a, x1b, sa, sb = (cells[k].reshape(-1)[src] for k in ("x1n_lo", "x1n_hi", "sn_lo", "sn_hi"))
            self.visited |= grid.touched(x1a, x1b, sa, sb, (i0, i1)) & allowed
            # a successor in another column obeys the lines of its sample's column
            hi = np.maximum(_line(barriers, src_col, 1, x1a), _line(barriers, src_col, 1, x1b))
            lo = np.minimum(_line(barriers, src_col, -1, x1a), _line(barriers, src_col, -1, x1b))
            sa, sb = np.maximum(sa, lo), np.minimum(sb, hi)
            ok = sa <= sb
            _enter(grid, entry, src_col[ok], i0[ok], i1[ok], sa[ok], sb[ok])
            unchanged = np.array_equal(self.visited, before[0]) and np.array_equal(entry, before[1])
            if unchanged and not (self.visited & ~self.evaluated).any():
                break
        down, up = self.down, self.up
        return self.ended(
            {
                "status": "closed",
                "lam1": self.lam[0],
                "lam2": self.lam[1],
                "down": {k: np.concatenate([d[k] for d in down]) for k in down[0]} if down else None,
                "up": {"mag": np.concatenate([u["mag"] for u in up]), "rate": np.concatenate([u["rate"] for u in up]), "s_hi": self.up_s}
                if up
                else None,
            }
        )

    def ended(self, out: dict) -> dict:
        """A run's end ``out`` with the enclosures used, the visited cells, the barrier lines of
        the columns (``_line``: per side k, d, base, anchor) and the rounds."""
        lines = {side: {k: v.copy() for k, v in bar.items()} for side, bar in self.barriers.items()}
        return {"evaluated": self.evaluated_n, **out, "visited": self.visited, "barriers": lines, "rounds": self.rounds}


def _enter(grid: _Grid, entry, source, i0, i1, sa, sb) -> None:
    """Widen the entry s range of each of the columns i0 ... i1 that a box meets with its s range
    [sa, sb], except the column ``source`` of the box (its own samples are bounded there already)."""
    q = (grid.es[1] - grid.es[0]) / ENTRY_STEPS  # outward to a fixed lattice: finitely many ranges, so the fixpoint ends
    sa_q = grid.es[0] + np.floor(_dn(sa - grid.es[0]) / q) * q
    sb_q = grid.es[0] + np.ceil(_up(sb - grid.es[0]) / q) * q
    sa, sb = np.minimum(_dn(sa_q), sa), np.maximum(_up(sb_q), sb)
    for d in range(int(np.max(i1 - i0, initial=-1)) + 1):
        col = i0 + d
        ok = (col <= i1) & (col != source)
        np.minimum.at(entry[:, 0], col[ok], sa[ok])
        np.maximum.at(entry[:, 1], col[ok], sb[ok])


def certify_layer(
    scenario: Scenario,
    *,
    dt: float,
    spread: float = 1.0,
    spreads: dict | None = None,
    grid: tuple = GRID,
    refine: int = REFINE,
    max_items: int = MAX_ITEMS,
    boxes: int = 1,
    progress=None,
) -> Certificate:
    """Certify the band [-eps^max, eps^max] for every trajectory that starts in the layer
    (|s(x0)| <= eps(y(x0)), |x1| <= eps^max / c1; u = 0 and the observer's first interval), for
    every true parameter in the sets scaled by ``spread`` (``spreads``: single sets apart), with
    the sampled law of period ``dt`` > 0 (docs/design.md section 11). Order-2 plants only.

    ``grid``: cells along x1 and s of the first grid; ``refine``: how often the grid is doubled
    after an image leaves the band; ``max_items``: the budget of kept one-period enclosures (the
    certificate's ``cells``) per box of P; ``boxes``: the most fixpoints of a branch and bound over
    the parameter box P (1: P at once). A true parameter is constant along a trajectory, so a
    cover of P by boxes each certified alone certifies P; a box whose image leaves the band is
    halved along the parameter that narrows that image most (``_split``); a split needs two more
    fixpoints, so ``boxes`` = 2 splits nothing; a box SPLITS halvings deep that still fails
    ends it. ``progress``: called with a line per box of the branch and bound.
    """
    if isinstance(scenario, Scenario) and scenario.order != 2:
        raise ValueError(f"order={scenario.order} is invalid: certify_layer grids the plane (x1, s) of an order-2 plant")
    check_arguments(scenario, dt, spread, spreads, None, 1.0, 1, 1.0)
    if not dt > 0:
        raise ValueError(f"dt={dt!r} is invalid: certify_layer is about the sampled loop, give dt > 0")
    shape, refine, max_items = _fixpoint_settings(grid, refine, max_items)
    check_int("boxes", boxes)
    spreads = tuple(sorted((k, float(v)) for k, v in dict(spreads or {}).items()))
    check_positive_sets(scenario, spread, dict(spreads))
    t_start = time.perf_counter()
    with jax.enable_x64(True):
        cert = _certify_layer(scenario, float(dt), float(spread), spreads, shape, refine, int(max_items), boxes, progress)
    return Certificate(**{**cert, "seconds": time.perf_counter() - t_start, "scenario": described(scenario)})


def _fixpoint_settings(grid, refine, max_items) -> tuple[tuple[int, int], int, int]:
    """(the first grid's shape, refine, max_items) as Python ints, or a one-line ValueError for
    ``grid`` (cells along x1 and s), ``refine`` or ``max_items``."""
    pair = tuple(grid) if isinstance(grid, (tuple, list, np.ndarray)) else ()
    if not (len(pair) == 2 and all(is_int(g) and g >= 2 for g in pair)):
        shown = grid.tolist() if isinstance(grid, np.ndarray) else grid  # one line
        raise ValueError(f"grid={shown!r} is invalid: give (cells along x1, cells along s), two integers >= 2")
    check_int("refine", refine, minimum=0)
    check_int("max_items", max_items)
    return (int(pair[0]), int(pair[1])), int(refine), int(max_items)


def _setup(sc: Scenario, dt: float, spread: float, spreads) -> tuple:
    """(the period's setup, the true sets of P, the region of the grids, the layer's |x1| bound b1)."""
    sts, full = Setup(sc, dt), true_sets(sc, spread, spreads)
    band = sts.eps_max
    c1, c2 = sc.c
    b1 = float(_up(_up(band / c1)))
    b1_grid = X1_MARGIN * b1
    x2_max = float(_up((band + c1 * b1_grid) / c2))
    return sts, full, Region(np.array([-b1_grid, -x2_max]), np.array([b1_grid, x2_max]), sc.c, band), b1


def _certify_layer(sc: Scenario, dt, spread, spreads, shape, refine, max_items, boxes, progress=None) -> dict:
    sts, full, region, b1 = _setup(sc, dt, spread, spreads)
    band = sts.eps_max
    names, p_lo, p_hi = _coordinates(sc, full)
    share = lambda box: float(np.prod((box[1] - box[0]) / (p_hi - p_lo)))  # of P's volume (its ends differ: rounded outward)
    # depth first over boxes of P (flat coordinates); the low half of a split first. A half in
    # which the failing item of its parent's fixpoint still leaves the band (``_split``'s excess)
    # is halved again at once, without a fixpoint of its own (a heuristic: a fixpoint there would
    # most likely fail at the same cell); its halves run theirs. A half starts on the grid its
    # parent failed on (the coarser ones failed there); a box SPLITS halvings deep that still
    # fails ends the search
    todo, leaves, runs, evaluated = [(p_lo, p_hi, None, 0, 0)], [], 0, 0

    def say(box, what, fixpoint=True):
        if progress and boxes > 1:
            proven = sum(share(lf["box"]) for lf in leaves)
            head = f"box {runs} of at most {boxes}" if fixpoint else "no fixpoint"
            progress(f"{head} ({share(box):.3g} of P): {what}; {proven:.1%} of P proven")

    while todo:
        lo, hi, hint, level, depth = todo.pop()
        if hint is not None and runs + len(todo) + 2 <= boxes and depth < SPLITS:
            (item, vup_hi, parent), out = hint, None
        else:
            sets = _box_sets(sc, full, lo, hi)
            out = _one_box(sts, sets, region, b1, shape, refine, max_items, level)
            level = refinements(out["cell_boxes"]["x1_edges"], shape[0])
            runs += 1
            evaluated += out["cells"]
            item, vup_hi = (out["diagnostic"] or {}).pop("_item", None), out["v_bounds"][0]
            if out["status"] == "certified":
                leaves.append({**out, "box": (lo, hi)})
                say((lo, hi), "certified")
                continue
            if item is None or runs + len(todo) + 2 > boxes or depth == SPLITS:  # the budgets: undecided, with the box left
                say((lo, hi), "undecided, not split further")
                if boxes > 1:
                    proven = sum(share(lf["box"]) for lf in leaves)
                    box = {n: [float(a), float(b)] for n, a, b, a0, b0 in zip(names, lo, hi, p_lo, p_hi) if (a, b) != (a0, b0)}
                    out["reason"] += (
                        f"; a branch and bound over P proved {proven:.1%} of its volume in {runs} of at most {boxes} boxes, "
                        f"and this box is left (with {len(todo)} others not tried"
                        + (f"; it is {SPLITS} halvings of P deep, the most" if depth == SPLITS else "")
                        + f"): {box}"
                    )
                    if out["diagnostic"] is not None:
                        out["diagnostic"]["box"] = box
                return {**out, "cells": evaluated, "boxes": runs, "spread": spread, "spreads": spreads}
        k, excess = _split(sts, sc, full, lo, hi, p_hi - p_lo, item, vup_hi, band, region.hi[0])
        if out is None:
            say((lo, hi), f"the failing cell's image above leaves the band here too, halved along {names[k]}", False)
        else:
            say((lo, hi), f"undecided, halved along {names[k]}")
        low, high = _halves(lo, hi, k)
        if not _cover(lo, hi, low, high):  # a guard: then the leaves of the tree cover P, by induction
            out = {
                **(out or parent),
                "status": "undecided",
                "lam1": math.inf,
                "lam2": math.inf,
                "region_proven": False,
                "undecided_cells": 1,
            }
            return {
                **out,
                "reason": "the halves of a box of P do not cover it",
                "cells": evaluated,
                "boxes": runs,
                "spread": spread,
                "spreads": spreads,
            }
        hints = [(item, vup_hi, out) if out is not None and e > 0 else None for e in excess]
        todo += [(*high, hints[1], level, depth + 1), (*low, hints[0], level, depth + 1)]
    finest = max(leaves, key=lambda lf: len(lf["cell_boxes"]["x1_edges"]))
    cell_boxes = dict(finest["cell_boxes"])
    if len(leaves) > 1:
        cell_boxes["boxes"] = [
            {"box": {n: [float(a), float(b)] for n, a, b in zip(names, *lf["box"])}, **lf["cell_boxes"]} for lf in leaves
        ]
    return {
        **{k: v for k, v in finest.items() if k != "box"},
        "inputs": claim_inputs(sts, region, b1, names, p_lo, p_hi, spread, spreads),
        "lam1": max(lf["lam1"] for lf in leaves),  # every leaf's <= band
        "lam2": max(lf["lam2"] for lf in leaves),
        "v_bounds": tuple(max(lf["v_bounds"][i] for lf in leaves) for i in range(2)),
        "cells": evaluated,
        "boxes": runs,
        "cell_boxes": cell_boxes,
        "spread": spread,
        "spreads": spreads,
    }


def uncertified_boxes(
    scenario: Scenario,
    *,
    dt: float,
    spread: float = 1.0,
    spreads: dict | None = None,
    budget_s: float = 600.0,
    target: float = 0.0,
    max_depth: int = MAX_DEPTH,
    grid: tuple = GRID,
    refine: int = REFINE,
    max_items: int = MAX_ITEMS,
    progress=None,
    keep=None,
    resume: dict | None = None,
) -> dict:
    """The branch and bound over P as an anytime engine (docs/design.md section 12): a tiling of
    the box P (the sets scaled by ``spread``, ``spreads``) into boxes that the layer fixpoint
    certified and boxes it did not. It certifies P, then cuts the undecided box of largest mass in
    two (along the coordinate ``_split`` picks from the failing cell, at the point ``_cut`` picks;
    the widest coordinate, halved, where a budget ended the fixpoint) and certifies each side with
    its own fixpoint, until the undecided mass is <= ``target``, ``budget_s`` seconds have passed
    (checked between fixpoints: one fixpoint may run past it) or every undecided box is
    ``max_depth`` cuts deep. A side in which the failing cell's image still leaves the band is left
    undecided without a fixpoint (a heuristic: it would most likely fail there too) and cut when
    its turn comes. Every state on the way is a
    valid tiling; ``progress`` gets a line per fixpoint, and ``keep`` (if given) the state after
    each (picklable), which ``resume`` goes on from: the same boxes, and the budget less the
    seconds already spent (for the same scenario and settings: the caller's to check).

    The mass of a box is its share of P under the uniform distribution of independent coordinates,
    exact (``fractions.Fraction`` of the float ends), so the masses sum to 1 exactly (checked)."""
    check_arguments(scenario, dt, spread, spreads, None, 1.0, 1, 1.0)
    if not dt > 0:
        raise ValueError(f"dt={dt!r} is invalid: the layer fixpoint is about the sampled loop, give dt > 0")
    spreads = tuple(sorted((k, float(v)) for k, v in dict(spreads or {}).items()))
    check_positive_sets(scenario, spread, dict(spreads))
    shape, refine, max_items = _fixpoint_settings(grid, refine, max_items)
    if not (isinstance(max_depth, int) and not isinstance(max_depth, bool) and max_depth >= 0):
        raise ValueError(f"max_depth={max_depth!r} is invalid: give the most cuts of P, an integer >= 0")
    t0 = time.perf_counter()
    with jax.enable_x64(True):
        sts, full, region, b1 = _setup(scenario, float(dt), float(spread), spreads)
        names, lo0, hi0 = _coordinates(scenario, full)
        exact = scaled_sets(scenario, spread, spreads)
        p_lo = np.concatenate([np.atleast_1d(np.asarray(u.lo, float)) for u in exact.values()])
        p_hi = np.concatenate([np.atleast_1d(np.asarray(u.hi, float)) for u in exact.values()])
        width = np.where(hi0 > lo0, hi0 - lo0, 1.0)
        free = p_hi > p_lo  # a coordinate with a set of one value is never cut: both sides would hold all its mass

        def mass(lo, hi):
            m = fractions.Fraction(1)
            for a, b, pa, pb in zip(lo, hi, p_lo, p_hi):
                pa, pb = fractions.Fraction(pa), fractions.Fraction(pb)
                a, b = max(fractions.Fraction(a), pa), min(fractions.Fraction(b), pb)
                m *= (b - a) / (pb - pa) if pb > pa else fractions.Fraction(int(a <= pa <= b))
                if m <= 0:
                    return fractions.Fraction(0)
            return m

        spent = dict(resume["spent"]) if resume else {"fixpoints": 0, "cells": 0, "seconds": 0.0}
        t0 -= spent["seconds"]

        def certify(lo, hi, depth, level):
            spent["fixpoints"] += 1
            out = _one_box(sts, _box_sets(scenario, full, lo, hi), region, b1, shape, refine, max_items, level)
            spent["cells"] += out["cells"]
            item = (out["diagnostic"] or {}).pop("_item", None)
            box = {"lo": lo, "hi": hi, "mass": mass(lo, hi), "depth": depth, "status": out["status"], "reason": out["reason"]}
            box["level"] = refinements(out["cell_boxes"]["x1_edges"], shape[0])
            box["fixpoint"] = {k: out[k] for k in ("cells", "lam1", "lam2", "v_bounds")}
            box["hint"] = None if item is None else (item, out["v_bounds"][0])
            if out["status"] == "certified":  # its invariant, for the bound's certificate file (_certfile.write_bound)
                box["invariant"] = out["cell_boxes"]
            return box

        tiles = list(resume["tiles"]) if resume else [certify(lo0, hi0, 0, 0)]
        stopped = "every box of P is certified"
        while True:
            open_ = [t for t in tiles if t["status"] != "certified"]
            upper = sum((t["mass"] for t in open_), fractions.Fraction(0))
            spent["seconds"] = time.perf_counter() - t0
            if keep:
                keep({"tiles": tiles, "spent": dict(spent)})
            if progress:
                progress(
                    f"{spent['fixpoints']} fixpoints, {len(tiles)} boxes: undecided mass {float(upper):.3g} ({time.perf_counter() - t0:.0f} s)"
                )
            if not open_:
                break
            splittable = [t for t in open_ if t["depth"] < max_depth] if free.any() else []
            if upper <= target:
                stopped = f"the undecided mass is at most the target {target:g}"
                break
            if not splittable:
                stopped = (
                    f"every undecided box is {max_depth} cuts of P deep (max_depth)"
                    if free.any()
                    else "P is a single point: nothing to halve"
                )
                break
            if time.perf_counter() - t0 >= budget_s:
                stopped = f"the budget of {budget_s:g} s ran out"
                break
            box = max(splittable, key=lambda t: t["mass"])
            lo, hi = box["lo"], box["hi"]
            k, excess = (
                (-1, None) if box["hint"] is None else _split(sts, scenario, full, lo, hi, width, *box["hint"], sts.eps_max, region.hi[0])
            )
            if k < 0 or not free[k]:  # a budget ended the fixpoint, or a set of one value was picked: the widest coordinate against P
                k, excess, at = int(np.argmax(np.where(free, (hi - lo) / width, -1.0))), (0.0, 0.0), None
            else:
                at, excess = _cut(sts, scenario, full, lo, hi, k, excess, *box["hint"], sts.eps_max, region.hi[0])
            halves = _halves(lo, hi, k, at)
            if not _cover(lo, hi, *halves):
                raise RuntimeError(f"the two sides of a box of P cut along {names[k]} do not cover it: report this as a bug")
            tiles = [t for t in tiles if t is not box]
            for (a, b), e in zip(halves, excess):
                if e > 0:  # the parent's failing image leaves here too: undecided, no fixpoint
                    tiles.append(
                        {
                            **box,
                            "lo": a,
                            "hi": b,
                            "mass": mass(a, b),
                            "depth": box["depth"] + 1,
                            "fixpoint": None,
                            "status": "undecided",
                            "reason": "the failing cell's image of the box it was cut from leaves the band here too",
                        }
                    )
                else:
                    tiles.append(certify(a, b, box["depth"] + 1, box["level"]))
        total = sum((t["mass"] for t in tiles), fractions.Fraction(0))
        if total != 1:
            raise RuntimeError(f"the boxes of P have mass {float(total)!r}, not 1: report this as a bug")
        for t in tiles:
            if t["status"] == "certified" and not (
                t["fixpoint"] and t["fixpoint"]["lam1"] <= sts.eps_max and t["fixpoint"]["lam2"] <= sts.eps_max
            ):
                raise RuntimeError(
                    f"a box of P is reported certified without a certified fixpoint of its own: report this as a bug ({t['lo']}, {t['hi']})"
                )
    return {
        "names": names,
        "p_lo": p_lo,
        "p_hi": p_hi,
        "boxes": [{k: v for k, v in t.items() if k != "hint"} for t in tiles],
        "upper": upper,  # the last round's: the tiles have not changed since
        **spent,
        "band": sts.eps_max,
        "stopped": stopped,
        "inputs": claim_inputs(sts, region, b1, names, p_lo, p_hi, spread, spreads),
    }


def boxes_toward(
    scenario: Scenario,
    point,
    *,
    dt: float,
    spread: float = 1.0,
    spreads: dict | None = None,
    depth: int = 1,
    grid: tuple = GRID,
    refine: int = REFINE,
    max_items: int = MAX_ITEMS,
    start: int = 0,
    progress=None,
) -> list[dict]:
    """The boxes of P that the branch and bound over P visits toward the flat parameters
    ``point`` (``_coordinates``' order, inside P): P, then at each halving (along the coordinate
    ``_split`` picks from the failing cell, the widest one where a budget ended the fixpoint, as
    the branch and bound picks it) the half that holds ``point``, down to ``depth`` halvings, each
    with its own fixpoint (``_box_sets``, ``_one_box``: the branch and bound's own pieces). The
    list ends at the first box that certifies. A margin's consistency check: where a trajectory
    with these parameters leaves the band, no box that holds them may certify. ``start``: P's
    fixpoint starts on ``grid`` refined this many times (a box, as in the branch and bound, on
    the grid its parent stopped on); ``progress``: called with a line per box."""
    shape, refine, max_items = _fixpoint_settings(grid, refine, max_items)
    spreads = tuple(sorted((k, float(v)) for k, v in dict(spreads or {}).items()))
    out = []
    with jax.enable_x64(True):
        sts, full, region, b1 = _setup(scenario, float(dt), float(spread), spreads)
        names, lo, hi = _coordinates(scenario, full)
        point = np.asarray(point, float)
        if point.shape != lo.shape or not np.all((lo <= point) & (point <= hi)):
            raise ValueError(f"point={point.tolist()} is invalid: give the flat parameters {names}, inside P")
        width, level = np.where(hi > lo, hi - lo, 1.0), start
        for d in range(depth + 1):
            res = _one_box(sts, _box_sets(scenario, full, lo, hi), region, b1, shape, refine, max_items, level)
            level = refinements(res["cell_boxes"]["x1_edges"], shape[0])
            out.append({"lo": lo, "hi": hi, "depth": d, **{k: res[k] for k in ("status", "lam1", "lam2", "cells", "reason")}})
            if progress:
                progress(f"{'P' if d == 0 else f'the box of 1/{2**d} of P'} that holds the point: {res['status']}")
            if res["status"] == "certified" or d == depth:
                break
            item = (res["diagnostic"] or {}).pop("_item", None)
            k = -1 if item is None else _split(sts, scenario, full, lo, hi, width, item, res["v_bounds"][0], sts.eps_max, region.hi[0])[0]
            if k < 0 or not hi[k] > lo[k]:
                k = int(np.argmax((hi - lo) / width))
            low, high = _halves(lo, hi, k)
            lo, hi = low if point[k] <= low[1][k] else high
    return out


def _coordinates(sc: Scenario, sets):
    """The true parameter box P as flat coordinates (names as in ``Report.params``): (names, lo, hi)."""
    names, lo, hi = [], [], []
    for name, unc in sc.uncertain_params().items():
        if name in sc.plant.param_sets:
            i = list(sc.plant.param_sets).index(name)
            a, b = sets.p_lo[i : i + 1], sets.p_hi[i : i + 1]
        else:
            a, b = sets.act[name] if name in sets.act else getattr(sets, name)
        a, b = np.atleast_1d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float))
        names += [name] if isinstance(unc.nominal, float) else [f"{name}{j + 1}" for j in range(len(a))]
        lo += list(a)
        hi += list(b)
    return names, np.array(lo), np.array(hi)


def _box_sets(sc: Scenario, full, lo, hi):
    """The true sets ``full`` with the box [lo, hi] of flat coordinates (``_coordinates``' order)."""
    p_lo, p_hi, act, rest, j = full.p_lo.copy(), full.p_hi.copy(), dict(full.act), {}, 0
    for name in sc.uncertain_params():
        if name in sc.plant.param_sets:
            i = list(sc.plant.param_sets).index(name)
            p_lo[i], p_hi[i] = lo[j], hi[j]
            j += 1
            continue
        a = np.asarray(full.act[name][0] if name in full.act else getattr(full, name)[0], float)
        m = a.size
        box = (lo[j : j + m].reshape(a.shape), hi[j : j + m].reshape(a.shape))
        j += m
        if name in full.act:
            act[name] = box
        else:
            rest[name] = box
    b_r, b_l = rest.get("b_r", full.b_r), rest.get("b_l", full.b_l)
    return full._replace(p_lo=p_lo, p_hi=p_hi, act=act, b_r=b_r, b_l=b_l, ends=state_ends(sc, b_r, b_l))


def _halves(lo, hi, k: int, mid: float | None = None):
    """The box [lo, hi] cut along coordinate k at ``mid`` (None: the midpoint): two closed boxes
    that share the face there, so that together they cover it."""
    mid = 0.5 * (lo[k] + hi[k]) if mid is None else mid
    low_hi, high_lo = hi.copy(), lo.copy()
    low_hi[k], high_lo[k] = mid, mid
    return (lo, low_hi), (high_lo, hi)


def _cover(lo, hi, low, high) -> bool:
    """Two boxes are [lo, hi] cut in two along one coordinate k: the same ranges elsewhere, and
    along k [lo_k, m] and [m, hi_k] with lo_k <= m <= hi_k."""
    (a1, b1), (a2, b2) = low, high
    cut = np.flatnonzero((b1 != hi) | (a2 != lo))
    if len(cut) != 1:
        return False
    k = cut[0]
    return bool(np.array_equal(a1, lo) and np.array_equal(b2, hi) and b1[k] == a2[k] and lo[k] <= b1[k] <= hi[k])


def _excess(sts: Setup, sc: Scenario, full, lo, hi, item: dict, vup_hi, band: float, b1: float) -> float:
    """How far the failing item's one-period image over the box [lo, hi] of P leaves the band and
    the region (> 0: outside; inf where its enclosure is not found)."""
    out = _evaluate(sts, _box_sets(sc, full, lo, hi), item, vup_hi)
    st = _step_bounds(sts.dt, out)
    e = np.max([st["t_hi"] - band, -band - st["t_lo"], -b1 - st["x1_next_lo"], st["x1_next_hi"] - b1], axis=0)
    return float(np.where(out["valid"], np.where(out["bounds_ok"], e, np.inf), -np.inf).max())


def _split(sts: Setup, sc: Scenario, full, lo, hi, width, item: dict, vup_hi, band: float, b1: float):
    """The coordinate k of P to halve: the one whose worse half takes the failing item's one-period
    image least far outside the band and the region (a heuristic: any choice keeps the cover);
    ties go to the coordinate widest against P. Returns (k, how far the image leaves in its low
    and its high half: > 0 outside)."""
    best, pick = None, (0, (np.inf, np.inf))
    for k in range(len(lo)):
        if not hi[k] > lo[k]:
            continue
        excess = [_excess(sts, sc, full, *side, item, vup_hi, band, b1) for side in _halves(lo, hi, k)]
        key = (max(excess), -(hi[k] - lo[k]) / width[k])
        if best is None or key < best:
            best, pick = key, (k, tuple(excess))
    return pick


def _cut(sts: Setup, sc: Scenario, full, lo, hi, k: int, excess, item: dict, vup_hi, band: float, b1: float):
    """Where to cut the box [lo, hi] of P along k (``_split``'s pick, ``excess`` its halves'): where
    the failing item's image leaves the band from one half only, the cut nearest the failing end
    (the clean side's share of the box in CUTS) whose clean side it still does not leave, so that
    the side left undecided without a fixpoint is as small as the item allows; else the midpoint.
    A heuristic: the two sides cover the box at any cut. Returns (the cut, None for the midpoint
    as ``_halves`` takes it; each side's excess)."""
    if (excess[0] > 0) == (excess[1] > 0):
        return None, excess
    up = excess[1] > 0  # the high side fails
    pick = (None, excess)
    for f in CUTS:
        m = lo[k] + f * (hi[k] - lo[k]) if up else hi[k] - f * (hi[k] - lo[k])
        sides = [_excess(sts, sc, full, *side, item, vup_hi, band, b1) for side in _halves(lo, hi, k, m)]
        if sides[1 - up] > 0:  # the clean side no longer is: the image grows with the box
            break
        pick = (m, tuple(sides))
    return pick


def _one_box(sts: Setup, sets, region: Region, b1: float, shape, refine, max_items, start: int = 0) -> dict:
    """The layer fixpoint for the true sets ``sets`` (one box of P), refining the grid (from
    ``shape`` refined ``start`` times, at most ``refine`` times)."""
    sc, dt = sts.sc, sts.dt
    band = sts.eps_max
    b1_grid = float(region.hi[0])
    adaptive = is_adaptive(sc)
    vup_hi, base, delta = command_bounds(sts, sets, region, 0.02)
    first = streak_start(sc)
    evaluated, status, reason, where, result = 0, "undecided", "", None, None
    for level in range(start, refine + 1):
        g = _Grid(b1_grid, band, (shape[0] * 2**level, shape[1] * 2**level))
        vdn = np.zeros(g.shape[0]) if adaptive else np.full(g.shape[0], base)  # adaptive: the gains alone, then the streak bounds
        fp, budget = _Fixpoint(sts, sets, g, band, b1, vup_hi, vdn), max_items - evaluated
        result = fp.run(budget)
        for rnd in range(STREAK_ROUNDS + 1):
            if result["status"] != "closed" or not adaptive or result["down"] is None:
                break
            pieces = result["down"]
            s_floor = min(0.0, float(pieces["s_lo"].min()))
            need = streak_bounds(dt, pieces, band - s_floor, first, delta, g.shape[0], float(np.min(np.diff(g.e1))))
            short = np.isin(np.arange(g.shape[0]), pieces["col"]) & ~(need <= fp.vdn)  # columns with DOWN samples
            if not short.any():
                break
            if rnd == STREAK_ROUNDS or not np.all(np.isfinite(need[short])):
                result = {**result, "status": "streak"}
                break
            stop = fp.raise_down(np.where(short, need * (1 + STREAK_SLACK * 2**rnd), fp.vdn), budget)  # more room each round
            result = fp.ended(stop) if stop is not None else fp.run(budget)
        if result["status"] == "closed" and adaptive and dt > 0 and result["up"] is not None:
            top = max(engagement_top(sc), fp.up_gain)
            if not up_drift_bound(dt, result["up"], top, band) <= vup_hi:  # the float32 drift of the observer along UP runs
                result = {**result, "status": "drift"}
        evaluated += result["evaluated"]
        vdn = fp.vdn
        if result["status"] == "closed":
            status, reason, where = "certified", "", None
            break
        if result["status"] == "budget":
            reason = (
                f"the budget of {max_items} one-period enclosures ran out on the {g.shape[0]} x {g.shape[1]} grid (try a larger max_items)"
            )
            break
        if result["status"] == "streak":
            reason = "the adaptive left-branch command (4.5) is not bounded by the proven DOWN decrease on the fixpoint"
            break
        if result["status"] == "drift":
            reason = f"the adaptive right-branch command (4.5) may drift past v_up = {vup_hi:.6g} by the float32 rounding of its observer"
            break
        where = result["where"]
        reason = (
            f"on the {g.shape[0]} x {g.shape[1]} grid the one-period image of a {where['case']} cell "
            f"(x1 in [{where['x1'][0]:.4g}, {where['x1'][1]:.4g}], s in [{where['s'][0]:.4g}, {where['s'][1]:.4g}]) "
            f"leaves the band or the region (s over the period in [{where['s_over_period'][0]:.4g}, {where['s_over_period'][1]:.4g}], "
            f"band {band:.4g}); a finer grid or a smaller spread may prove it"
        )
    if where is not None and result["status"] != "leaves":
        where.pop("_item", None)  # P is split where an image leaves the band, not where a budget ran out
    lam1 = result["lam1"] if status == "certified" else math.inf  # <= band, checked cell by cell
    lam2 = result["lam2"] if status == "certified" else math.inf
    return {
        "status": status,
        "lam1": lam1,
        "lam2": lam2,
        "eps1_max": band,
        "eps2_max": band,
        "eta_up": math.nan,
        "eta_down": math.nan,
        "region": (region.lo, region.hi),
        "region_proven": status == "certified",
        "cells": evaluated,
        "undecided_cells": 0 if status == "certified" else 1,
        "diagnostic": where if status != "certified" else None,
        "seconds": 0.0,
        "dt": dt,
        "reason": reason,
        "v_bounds": (float(vup_hi), float(vdn.max())),
        "region_s": band,
        "cell_boxes": {
            "reach": result["visited"],
            "x1_edges": g.e1,
            "s_edges": g.es,
            "v_down": vdn,
            "v_up": float(vup_hi),
            "barriers": result["barriers"],
        },
    }
