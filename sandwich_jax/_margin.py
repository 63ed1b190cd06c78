"""Robustness margins on one scale (docs/design.md section 11): for a knob k (the parameter spread,
the control period dt, or theta1 = theta2 = theta), a proven lower bound, a falsified upper bound
and the Monte Carlo violation probability in between, about ONE property:

    for every x0 in X0 and every p in P(k), once |s_k| <= eps(y_k), s stays in the band
    [-eps2^max, eps1^max] (eps^max: the largest eps(y) over all measurements) at every later sample.

- lower: the largest k CERTIFIED, by the reachable-set fixpoint (``_reach.certify_layer``) where X0
  lies in the layer, else by the one-step lemmas (``_certify.certify``) with a certified layer
  inside the band;
- upper: the smallest k FALSIFIED: a closed-loop trajectory from X0 that leaves the band after it
  entered the layer, found by vertices, uniform draws and CMA-ES in the float32 engine and
  confirmed by a float64 replay with RK4 substeps (the counterexample);
- probability: the violation fraction of uniform draws from X0 x P(k), with its Clopper-Pearson
  95% upper bound.

X0 = "layer": x0 anywhere in the layer |s(x0)| <= eps(y(x0)) with |x1| <= eps^max / c1, u = 0 and
the observer's first interval (the engine's initial actuator and controller state);
X0 = "paper": the scenario's x(0).
"""

from __future__ import annotations

import collections.abc
import concurrent.futures
import concurrent.futures.process
import contextlib
import dataclasses
import functools
import math
import multiprocessing
import os
import pickle
import time

import jax
import numpy as np

from ._certify import Certificate, certify
from ._config import SimConfig
from ._laws import measured_box
from ._measurement import sliding_bounds
from ._montecarlo import simulate_draws, trace_draws
from ._period import Setup, is_adaptive
from ._reach import GRID, MAX_ITEMS, REFINE, boxes_toward, certify_layer, refinements
from ._report import clopper_pearson_upper, per_draw_arrays
from ._scenario import Scenario, SetsError, check_positive_sets
from ._uncertain import flat_names, flat_nominal_radius, is_real, structure
from .knobs import Knob, knob_of

X0_SETS = ("layer", "paper")
HORIZON = 5.0  # s simulated per falsification draw
LATE = 1.0  # s after which the samples grade a draw that does not fail (``performance``)
REPLAY_SUBSTEPS = 8  # RK4 substeps per period of the float64 replay of a counterexample
EXCESS_RTOL = 1e-6  # a counterexample leaves the band by more than this, relative (float64 replay)


def outward(v: float, way: int, digits: int = 4) -> str:
    """``v`` to ``digits`` significant digits, rounded down (way -1: a proven lower bound must not
    grow in print) or up (+1: nor a falsified value shrink)."""
    q = 10.0 ** (math.floor(math.log10(abs(v))) - digits + 1)
    return f"{(math.floor if way < 0 else math.ceil)(v / q) * q:.{digits}g}"


@dataclasses.dataclass(frozen=True)
class _Effort:
    """The budgets of one certificate inside a search: one-step cells, layer-fixpoint enclosures."""

    cells: int
    items: int
    boxes: int = 1  # boxes of P per layer certificate (a branch and bound over P; 1: P at once)


MAIN = _Effort(cells=400_000, items=MAX_ITEMS)  # the margin's own search
SENSITIVITY = _Effort(cells=100_000, items=MAX_ITEMS // 3)  # each per-parameter search (9 or 10 of them)
SENSITIVITY_BUDGET = 4  # the per-parameter falsifications take budget / 4 simulations
AUTO_BOXES = 64  # boxes="auto", adaptive law: at most this many fixpoints in the branch and bound at the gap goal
CHECK_DEPTH = 2  # with a goal, the consistency check walks P and its halves toward the counterexample this deep


@dataclasses.dataclass(frozen=True)
class Margin:
    """The result of :func:`margin` (field names are a contract; docs/design.md section 11).

    ``lower``: the largest knob value certified (nan if none was); ``upper``: the smallest one
    falsified (inf if none up to the search limit); ``gap = (upper - lower) / upper``.
    ``counterexample``: ``x0``, ``params`` (flat names as in ``Report.params``), ``sample`` (the
    first sample after entering where s leaves the band), ``width`` (the largest |s| after
    entering), ``band``, ``knob_value``, ``dt``, ``substeps`` of the float64 replay.
    ``sensitivity``: {parameter: (lower, upper)} with only that parameter's set scaled.
    ``probability``: rows {knob value, n, violations, fraction, cp95, per-run violations}.
    ``certificate``: the lower value's ``Certificate`` (its ``save`` writes the file that
    ``sj.check_certificate`` checks); not part of ``summary()``.
    """

    knob: str | Knob  # as the caller gave it: a knob's name or the Knob itself (summaries hold its name)
    x0_set: str
    lower: float
    upper: float
    lower_certificate: dict | None
    counterexample: dict | None
    sensitivity: dict
    probability: list
    band: float
    dt: float
    tol: float
    seconds: float
    settings: dict
    log: tuple = ()
    certificate: object = dataclasses.field(default=None, repr=False, compare=False)  # the lower Certificate, for its file (.save)

    @property
    def gap(self) -> float:
        if not (math.isfinite(self.upper) and math.isfinite(self.lower)) or self.upper <= 0:
            return math.inf
        return (self.upper - self.lower) / self.upper

    def headline(self) -> str:
        """The result in the form engineers know."""
        kn = knob_of(self.knob)
        low = f"certified up to {outward(self.lower, -1)} {kn.words}" if math.isfinite(self.lower) else "not certified at any value tried"
        if self.counterexample is None:
            return f"{low}; no trajectory left the layer up to {kn.limit:g}"
        c = self.counterexample
        return (
            f"{low}; a trajectory leaves the layer at {outward(self.upper, 1)} "
            f"(replay: x0 = ({', '.join(f'{v:.4g}' for v in c['x0'])}), sample {c['sample']}, |s| = {c['width']:.4g} > {self.band:.4g}); "
            f"gap {100 * self.gap:.3g}%"
        )

    def summary(self) -> dict:
        num = lambda v: float(v) if math.isfinite(v) else None
        return {
            "knob": knob_of(self.knob).name,
            "knob_label": knob_of(self.knob).label,
            "x0_set": self.x0_set,
            "lower": num(self.lower),
            "upper": num(self.upper),
            "gap": num(self.gap),
            "headline": self.headline(),
            "band": self.band,
            "dt": self.dt,
            "tol": self.tol,
            "lower_certificate": self.lower_certificate,
            "counterexample": self.counterexample,
            "sensitivity": {k: [num(a), num(b)] for k, (a, b) in self.sensitivity.items()},
            "probability": self.probability,
            "seconds": self.seconds,
            "settings": self.settings,
            "log": list(self.log),
        }


# ------------------------------------------------------------------ one knob value: scenario, sets, period


@dataclasses.dataclass(frozen=True)
class _Point:
    """The closed loop at one knob value."""

    sc: Scenario
    dt: float
    spread: float
    spreads: tuple  # ((name, spread), ...)

    def scale(self) -> np.ndarray:
        """Per flat parameter, the factor on its radius."""
        own = dict(self.spreads)
        return np.concatenate([np.full(u.size, own.get(name, self.spread)) for name, u in self.sc.uncertain_params().items()])


def point(sc: Scenario, knob: str | Knob, k: float, dt: float, only: str | None = None) -> _Point:
    """The closed loop at knob value ``k`` (``only``: one parameter's set alone)."""
    return _Point(*knob_of(knob).at(sc, k, dt, only))


def _band(sc: Scenario) -> float:
    """eps^max, the band the certificates prove (the width of Q along c when every sensor reads zero)."""
    return Setup(sc, 0.0).eps_max


@functools.lru_cache(maxsize=8)
def _eps_kernel(sc: Scenario):
    def eps(x, b_r, b_l):
        y = sc.sensors.output(x, b_r, b_l)
        return sliding_bounds(*measured_box(sc, y), sc.c)[2]

    return jax.jit(eps)


def _eps(sc: Scenario, x, b_r, b_l) -> np.ndarray:
    """eps(y(x)) (3.9)-(3.11) per row of x (k, n) for true breakpoints b_r, b_l (k, n) or (n,):
    the sensors (2.2) and the controller's own box (3.6), in float64. The rows are padded to a
    power of two, so that the rejection sampling's shrinking batches reuse a few compilations."""
    x = np.asarray(x, float)
    k = len(x)
    rows = 1 << max(0, k - 1).bit_length()
    pad = lambda a: np.concatenate([a, np.repeat(a[:1], rows - k, axis=0)])
    b_r, b_l = (np.broadcast_to(np.asarray(b, float), x.shape) for b in (b_r, b_l))
    with jax.enable_x64(True):
        return np.asarray(_eps_kernel(sc)(pad(x), pad(b_r), pad(b_l)))[:k]


def _breakpoints(sc: Scenario, flat: np.ndarray):
    """The true sensor breakpoints (k, n) of flat parameter rows (k, P)."""
    p = structure(sc.uncertain_params(), flat)
    return p["b_r"], p["b_l"]


# ------------------------------------------------------------------ from below: certificates


def _layer_applies(pt: _Point, x0_set: str) -> bool:
    """The layer fixpoint (``certify_layer``) certifies this point: an order-2 sampled loop whose
    X0 lies in the layer."""
    return pt.sc.order == 2 and pt.dt > 0 and (x0_set == "layer" or _paper_x0_in_layer(pt))


def _certified(pt: _Point, x0_set: str, effort: _Effort = MAIN, level: int = 0, progress=None) -> Certificate | None:
    """A certificate of the band at this knob value, or None; ``level``: the layer fixpoint starts
    on its grid refined that many times (where a smaller knob value needed it)."""
    spreads = dict(pt.spreads) or None
    try:
        check_positive_sets(pt.sc, pt.spread, spreads)
    except SetsError:
        return None
    band = _band(pt.sc) * (1 + 1e-9)
    if _layer_applies(pt, x0_set):
        # the one-step lemmas fail from about 1.11 times the spread (docs/design.md section 10),
        # short of the fixpoint's reach: where the fixpoint does not certify they are not tried
        level = min(level, REFINE)
        grid = tuple(g * 2**level for g in GRID)
        cert = certify_layer(
            pt.sc,
            dt=pt.dt,
            spread=pt.spread,
            spreads=spreads,
            grid=grid,
            refine=REFINE - level,
            max_items=effort.items,
            boxes=effort.boxes,
            progress=progress,
        )
        return cert if cert.status == "certified" else None
    if pt.sc.order != 2:  # the one-step certificate needs a user region there: nothing to certify with
        return None
    cert = certify(pt.sc, dt=pt.dt, spread=pt.spread, spreads=spreads, max_cells=effort.cells)
    if cert.status == "certified" and cert.lam1 <= band and cert.lam2 <= band:
        return cert
    return None


def _grid_level(cert) -> int:
    """How often the layer fixpoint's first grid was refined for ``cert`` (0 for the one-step
    certificate)."""
    edges = (getattr(cert, "cell_boxes", None) or {}).get("x1_edges")
    return 0 if edges is None else refinements(edges, GRID[0])


def _paper_x0_in_layer(pt: _Point) -> bool:
    """x(0) lies in the layer for every true breakpoint: |s(x0)| <= eps(y(x0)) at the worst one
    (then the layer certificate covers the paper's start too)."""
    sc = pt.sc
    x0 = np.asarray(sc.x0, float)
    own = dict(pt.spreads)
    br, bl = sc.sensors.b_r.scaled(own.get("b_r", pt.spread)), sc.sensors.b_l.scaled(own.get("b_l", pt.spread))
    # the smallest dead zones read zero least often: the smallest eps over the breakpoint sets
    eps = float(_eps(sc, x0[None], br.lo, bl.lo)[0])
    return abs(float(np.dot(sc.c, x0))) <= eps and abs(x0[0]) <= _band(sc) / sc.c[0]


# ------------------------------------------------------------------ from above: falsification


def horizon_config(dt: float, horizon: float) -> SimConfig:
    """The simulation of ``horizon`` seconds (a whole number of periods, at least one) at period dt."""
    return SimConfig(t_final=dt * max(1, round(horizon / dt)), dt=dt)


def _in_layer(sc: Scenario, x1, s, b_r, b_l) -> tuple[np.ndarray, np.ndarray]:
    """The states (x1, s) (k,) and whether each lies in the layer |s| <= eps(y) for its true
    breakpoints b_r, b_l (k, n)."""
    x = np.stack([x1, (s - sc.c[0] * x1) / sc.c[1]], 1)
    return x, np.abs(s) <= _eps(sc, x, b_r, b_l)


def _layer_x0(sc: Scenario, flat: np.ndarray, rng, band: float) -> np.ndarray:
    """One x0 per draw in X0 = the layer |s| <= eps(y) (with the draw's true breakpoints),
    |x1| <= band / c1: uniform in (x1, s) by rejection."""
    n = len(flat)
    b_r, b_l = _breakpoints(sc, flat)
    b1 = band / sc.c[0]
    out = np.full((n, sc.order), np.nan)
    todo = np.arange(n)
    for _ in range(200):
        if not len(todo):
            break
        x, ok = _in_layer(sc, rng.uniform(-b1, b1, len(todo)), rng.uniform(-band, band, len(todo)), b_r[todo], b_l[todo])
        out[todo[ok]] = x[ok]
        todo = todo[~ok]
    return out


def layer_starts(sc: Scenario, flat: np.ndarray, unit: np.ndarray) -> np.ndarray:
    """x0 in X0 (the layer, |x1| <= eps^max / c1) per draw as a function of uniform numbers: of
    the candidates unit (k, K, 2) in [0, 1], mapped onto the rectangle |x1| <= eps^max / c1,
    |s| <= eps^max, the first one in the layer for the draw's true breakpoints (flat (k, P)): so x0 is
    uniform in X0 (rejection sampling), for every draw with a candidate inside; NaN where none is."""
    band = _band(sc)
    k, K = unit.shape[:2]
    b_r, b_l = (np.repeat(b, K, axis=0) for b in _breakpoints(sc, flat))
    x, ok = _in_layer(sc, ((2 * unit[..., 0] - 1) * band / sc.c[0]).ravel(), ((2 * unit[..., 1] - 1) * band).ravel(), b_r, b_l)
    ok = ok.reshape(k, K)
    first = np.argmax(ok, axis=1)
    return np.where(ok.any(1)[:, None], x.reshape(k, K, -1)[np.arange(k), first], np.nan)


def performance(pt: _Point, flat: np.ndarray, x0, horizon: float, late: float = LATE) -> np.ndarray:
    """The margin's property as one number per draw (true parameters flat (k, P), x0 (k, n)), over
    ``horizon`` seconds of the float32 engine: g = max |s| after entering the layer / eps^max where
    that is > 1 (the draw fails; inf for a failed draw, NaN or divergence), else the largest |s|
    of every 10th sample from ``late`` seconds on / eps^max, <= 1. So g > 1 is exactly the failure,
    and below it g grades how close the trajectory comes once the start has settled (the start
    itself, |s(x0)| up to eps(y(x0)), says nothing of a later failure: graded by it, the levels of
    subset simulation rise only to the layer's edge)."""
    cfg = horizon_config(pt.dt, horizon)
    every = 10
    m, rec, t = trace_draws(pt.sc, cfg, structure(pt.sc.uncertain_params(), flat), x0, points=max(1, cfg.n_steps // every))
    band = _band(pt.sc)
    width = np.maximum(m["width_upper"], m["width_lower"])
    s = np.abs(np.asarray(rec["s"], float))
    settled = np.where(t[None, :] >= late, np.where(np.isfinite(s), s, 0.0), 0.0).max(1) / band
    fails = np.maximum(width / band, np.nextafter(1.0, 2.0))  # > 1 even where width / band rounds to 1
    g = np.where(m["reached"] & (width > band), fails, np.minimum(settled, 1.0))
    return np.where(m["nonfinite"], np.inf, g)


def excursions(pt: _Point, flat: np.ndarray, x0, horizon: float) -> np.ndarray:
    """max |s| after entering the layer minus eps^max per draw (true parameters flat (k, P), x0 (k,
    n) or None for the scenario's), over ``horizon`` seconds of the float32 engine: -inf for a draw
    that never enters, inf for a failed one (NaN, divergence), counted as leaving."""
    cfg = horizon_config(pt.dt, horizon)
    m = per_draw_arrays(simulate_draws(pt.sc, cfg, structure(pt.sc.uncertain_params(), flat), x0), cfg.n_steps, cfg.dt)
    width = np.maximum(m["width_upper"], m["width_lower"])
    value = np.where(m["reached"], width - _band(pt.sc), -np.inf)
    return np.where(m["nonfinite"], np.inf, value)


class _Falsifier:
    """Batched searches for a trajectory from X0 that leaves the band after entering the layer."""

    def __init__(self, x0_set: str, seed: int, budget: int, horizon: float):
        self.x0_set, self.seed, self.budget, self.horizon = x0_set, seed, budget, horizon

    def config(self, dt: float) -> SimConfig:
        return horizon_config(dt, self.horizon)

    def excursion(self, pt: _Point, z: np.ndarray, x0) -> np.ndarray:
        """max |s| after entering minus the band, per draw (inf for a failed draw)."""
        nom, rad = flat_nominal_radius(pt.sc.uncertain_params())
        return excursions(pt, nom + pt.scale() * rad * z, x0, self.horizon)

    def in_x0(self, pt: _Point, x0: np.ndarray, flat: np.ndarray) -> bool:
        """x0 in X0, rechecked in float64 with the draw's own true breakpoints."""
        if self.x0_set == "paper":
            return bool(np.all(x0 == np.asarray(pt.sc.x0, float)))
        s0 = float(np.dot(pt.sc.c, x0))
        return abs(s0) <= float(_eps(pt.sc, x0[None], *_breakpoints(pt.sc, flat[None]))[0]) and abs(x0[0]) <= _band(pt.sc) / pt.sc.c[0]

    def initial(self, pt: _Point, flat: np.ndarray, rng) -> np.ndarray | None:
        if self.x0_set == "paper":
            return None
        return _layer_x0(pt.sc, flat, rng, _band(pt.sc))

    def _continued(self, pt: _Point, cex: dict | None):
        """(z, x0) of a counterexample found at another knob value, its parameters projected onto
        P at this one (z clipped to [-1, 1]); None without one, or where its x0 is not in X0 here."""
        if cex is None:
            return None
        sets = pt.sc.uncertain_params()
        nom, rad = flat_nominal_radius(sets)
        flat = np.array([cex["params"][k] for k in flat_names(sets)])
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.clip(np.where(rad > 0, (flat - nom) / (pt.scale() * rad), 0.0), -1.0, 1.0)
        if self.x0_set == "paper":
            return z, None
        x0 = np.asarray(cex["x0"], float)
        return (z, x0) if self.in_x0(pt, x0, nom + pt.scale() * rad * z) else None

    def search(self, pt: _Point, previous: dict | None = None) -> dict | None:
        """Vertices, uniform draws, then CMA-ES from the best; the worst draw if it leaves the band.
        ``previous``: the counterexample at a larger knob value; projected onto P here it joins the
        first draws, and CMA-ES searches near it (a step of 0.05, not 0.3), since the exits just
        above a threshold lie in a small corner of P."""
        import cma

        sets = pt.sc.uncertain_params()
        names = flat_names(sets)
        nom, rad = flat_nominal_radius(sets)
        rng = np.random.default_rng(self.seed)
        P = len(names)
        n_first = self.budget // 2
        z = np.where(np.arange(n_first)[:, None] < n_first // 2, rng.choice([-1.0, 1.0], (n_first, P)), rng.uniform(-1, 1, (n_first, P)))
        flat = nom + pt.scale() * rad * z
        x0 = self.initial(pt, flat, rng)
        keep = np.ones(n_first, bool) if x0 is None else np.all(np.isfinite(x0), axis=1)
        z, x0 = z[keep], None if x0 is None else x0[keep]
        if (near := self._continued(pt, previous)) is not None:  # the previous exit, as the first draw
            z, x0 = np.concatenate([near[0][None], z[1:]]), None if x0 is None else np.concatenate([near[1][None], x0[1:]])
        value = self.excursion(pt, z, x0)
        best = int(np.argmax(value))
        best_value, best_z, best_x0 = float(value[best]), z[best], None if x0 is None else x0[best]
        # CMA-ES over (z, and x0 as (x1, s)) from the best draw; x0 outside the layer scores -inf
        band, b1 = _band(pt.sc), _band(pt.sc) / pt.sc.c[0]
        # from the previous exit, near it, whatever the first draws found; else from their best
        (sz, sx0), step = ((z[0], None if x0 is None else x0[0]), 0.05) if near is not None else ((best_z, best_x0), 0.3)
        start = sz if x0 is None else np.concatenate([sz, [sx0[0] / b1, pt.sc.c @ sx0 / band]])
        es = cma.CMAEvolutionStrategy(start, step, {"bounds": [-1.0, 1.0], "popsize": 64, "seed": self.seed + 1, "verbose": -9})
        used = len(z)
        while used + 64 <= self.budget and best_value <= 0:
            cand = np.clip(np.asarray(es.ask()), -1.0, 1.0)
            cz = cand[:, :P]
            cx0 = None
            ok = np.ones(len(cand), bool)
            if x0 is not None:
                x1, s = cand[:, P] * b1, cand[:, P + 1] * band
                cx0 = np.stack([x1, (s - pt.sc.c[0] * x1) / pt.sc.c[1]], 1)
                ok = np.abs(s) <= _eps(pt.sc, cx0, *_breakpoints(pt.sc, nom + pt.scale() * rad * cz))
            v = self.excursion(pt, cz, cx0)
            v = np.where(ok, v, -np.inf)
            es.tell(list(cand), list(-np.where(np.isfinite(v), v, np.where(v > 0, 1e6, -1e6))))
            used += len(cand)
            j = int(np.argmax(v))
            if v[j] > best_value:
                best_value, best_z, best_x0 = float(v[j]), cz[j], None if cx0 is None else cx0[j]
        if not best_value > 0:
            return None
        return self.confirm(pt, nom + pt.scale() * rad * best_z, best_x0)

    def confirm(self, pt: _Point, flat: np.ndarray, x0) -> dict | None:
        """Replay one draw in float64 with RK4 substeps: the counterexample, or None if it stays."""
        sets = pt.sc.uncertain_params()
        names = flat_names(sets)
        band = _band(pt.sc)
        with jax.enable_x64(True):
            cfg = dataclasses.replace(self.config(pt.dt), substeps=REPLAY_SUBSTEPS, dtype="float64")
            _, rec, t = trace_draws(
                pt.sc, cfg, structure(sets, flat[None]), None if x0 is None else np.asarray(x0)[None], points=cfg.n_steps
            )
        s = np.asarray(rec["s"][0], float)
        eps = np.minimum(np.asarray(rec["eps1"][0]), np.asarray(rec["eps2"][0]))
        entered = np.flatnonzero(np.abs(s) <= eps)
        x0_used = np.asarray(pt.sc.x0 if x0 is None else x0, float)
        if not len(entered) or not self.in_x0(pt, x0_used, flat):
            return None
        after = np.arange(len(s)) >= entered[0]
        finite = np.isfinite(s)
        first_bad = np.flatnonzero(~finite)
        end = first_bad[0] if len(first_bad) else len(s)  # a failed draw is counted by the Monte Carlo, not a counterexample
        out = after & (np.arange(len(s)) < end) & (np.abs(np.where(finite, s, 0.0)) > band * (1 + EXCESS_RTOL))
        if not out.any():
            return None
        width = float(np.max(np.abs(s[after & (np.arange(len(s)) < end)])))
        return {
            "x0": [float(v) for v in x0_used],
            "params": {k: float(v) for k, v in zip(names, flat)},
            "entered_sample": int(entered[0]),
            "sample": int(np.flatnonzero(out)[0]),
            "t": float(t[np.flatnonzero(out)[0]]),
            "width": width,
            "band": band,
            "dt": pt.dt,
            "substeps": REPLAY_SUBSTEPS,
            "dtype": "float64",
            "t_final": cfg.t_final,
            "s": s.tolist() if len(s) <= 20000 else s[:: math.ceil(len(s) / 20000)].tolist(),
            "scenario_theta": list(pt.sc.controller.theta),
        }


# ------------------------------------------------------------------ the search along the knob


class _Steps:
    """The search's finished steps (falsifications, certificates, Monte Carlo rows) in the caller's
    ``keep`` mapping (:func:`margin`'s): a step found there is not computed again, and the lines
    it logged are logged again, so a resumed margin says and returns what an uninterrupted one
    does."""

    def __init__(self, keep):
        self.keep = keep

    def __contains__(self, key: str) -> bool:
        return self.keep is not None and key in self.keep

    def __call__(self, key: str, compute, log):
        """``compute(say)``'s value, ``say`` logging a line of the step."""
        if self.keep is None:
            return compute(log)
        try:
            value, said = self.keep[key]
        except KeyError:
            pass
        else:
            for line in said:
                log(line)
            return value
        said = []
        value = compute(lambda line: (said.append(line), log(line)))
        self.keep[key] = (value, said)
        return value


def check_keep(keep) -> None:
    """``keep`` of the long proofs (:func:`margin`, ``failure_probability``): None or a mapping."""
    if not (keep is None or isinstance(keep, collections.abc.MutableMapping)):
        raise ValueError(f"keep={keep!r} is invalid: give a mapping (a dict, or experiments/_args.Steps) or None")


def _cert_key(only, k: float, level: int, effort: _Effort) -> str:
    return f"certify_{only or 'all'}_{k!r}_level{level}_cells{effort.cells}_items{effort.items}_boxes{effort.boxes}"


def _bisect(test, lo: float, hi: float, tol: float, log, what: str, found_at: str, floor: float = 0.0) -> tuple[float, float, object]:
    """Shrink (lo, hi) until (hi - lo) <= tol * hi (or hi <= floor); ``test(k)`` gives a result or
    None, and a result moves the end named by ``found_at`` ("lo": certified below, "hi": falsified
    above) to k. Returns (lo, hi, the last result found)."""
    best = None
    while hi - lo > tol * hi and hi > floor:
        mid = 0.5 * (lo + hi)
        res = test(mid) if mid > 0 else None
        log(f"{what} {mid:.4g}: {'yes' if res is not None else 'no'}  [{lo:.4g}, {hi:.4g}]")
        if (res is not None) == (found_at == "lo"):
            lo = mid
        else:
            hi = mid
        best = res if res is not None else best
    return lo, hi, best


def _search(sc, knob, x0_set, dt, tol, only, falsifier, log, effort=MAIN, goal=None, side=None, steps=None):
    """(lower, certificate, upper, counterexample) for one knob (only: a single parameter's
    spread); ``goal``: (gap_goal, boxes), the main search's branch and bound over P (``_at_goal``);
    ``side``: an executor that runs the consistency check beside it (``_beside``); ``steps``: the
    finished steps kept (``_Steps``)."""
    knob, steps = knob_of(knob), steps or _Steps(None)
    k0, limit = knob.start(sc, dt), knob.limit
    at = lambda k: point(sc, knob, k, dt, only)

    def falsified(k, previous=None, what="falsify"):  # previous: the last exit, to continue from
        def compute(say):
            try:
                return falsifier.search(at(k), previous)
            except SetsError:
                return None

        return steps(f"{what}_{only or 'all'}_{k!r}", compute, log)

    # from above: walk up from the design value until a trajectory leaves the band, then bisect
    upper, cex, k, below = math.inf, None, k0, k0
    while k <= limit:
        cex = falsified(k)
        log(f"falsify {k:.4g}: {'yes' if cex else 'no'}")
        if cex is not None:
            upper = k
            break
        below, k = k, k * 1.25 if k > 0 else 0.1
    if cex is not None and upper > k0:
        _, upper, found = _bisect(falsified, below, upper, tol / 2, log, "falsify", "hi")
        cex = found or cex
    # from below: the certified range under the smallest falsified value; a larger knob value
    # starts on the finest grid a smaller one needed (the coarser ones failed there)
    level = 0

    def cert_of(k, effort=effort, indent=None, start=None):  # start: this grid, not the search's; indent: its progress lines
        nonlocal level
        first = level if start is None else start
        say_lines = lambda say: None if indent is None else lambda line: say(indent + line)
        cert = steps(_cert_key(only, k, first, effort), lambda say: _certified(at(k), x0_set, effort, first, say_lines(say)), log)
        level = max(level, _grid_level(cert)) if start is None else level
        return cert

    top = upper if math.isfinite(upper) else limit
    # the consistency check: with a goal the lower bound may come from boxes of P, so the check
    # walks the boxes that hold the counterexample's parameters, with the branch and bound's pieces
    toward, check = goal is not None and cex is not None, None
    check_key = f"check_{only or 'all'}_{upper!r}_depth{CHECK_DEPTH}"
    if toward and side is not None and check_key not in steps:  # beside the goal's branch and bound
        check = side.submit(_boxes_check, at(upper), x0_set, cex, effort)
    tried = _at_goal(at, x0_set, k0, upper, goal, cert_of, log) if goal is not None else None
    if tried is not None and tried[1] is not None and len(tried[1].cell_boxes.get("boxes", ())) > 1:
        lo, cert = tried  # the gap is at most the goal, by boxes of P: the search stops there
    else:
        if tried is not None and tried[1] is not None:  # P at once certifies the goal: the bisection above it
            (lo, cert), hi = tried, top
        else:  # no goal, or it failed: the bisection from the design value (the certified set is not an interval)
            cert = cert_of(k0) if k0 < top else None
            log(f"certify {k0:.4g}: {'yes' if cert else 'no'}")
            if cert is not None and not math.isfinite(upper):
                c_top = cert_of(top)
                if c_top is not None:
                    return top, c_top, upper, cex
            # not certified at the design value: look below it, down to the knob's least (from 0: 6 halvings at most)
            lo, hi = (k0, top) if cert is not None else (knob.least, k0)
        lo, _, found = _bisect(cert_of, lo, hi, tol / 2, log, "certify", "lo", floor=0.0 if cert is not None else k0 / 64)
        cert = found or cert
    if cex is not None:
        log(f"check {upper:.4g}: a trajectory leaves the band there, so no certificate may hold ...")
        here = lambda say: _boxes_check(at(upper), x0_set, cex, effort, lambda line: say("  " + line))
        walked = lambda k: steps(check_key, lambda say: here(say) if check is None else _result(check, lambda: here(say)), log)
        check_consistent(walked if toward else cert_of, upper, cex)
        log(f"check {upper:.4g}: none holds, as it must be")
        upper, cex = _tighten(falsified, lo if cert is not None else below, upper, cex, tol, log)
    return (lo if cert is not None else math.nan), cert, upper, cex


def _tighten(falsified, lo: float, upper: float, cex: dict, tol: float, log) -> tuple[float, dict]:
    """The falsified bound brought down from ``upper`` towards ``lo`` (certified, or the largest
    value the first bisection did not falsify), each falsification continuing from the last exit
    (its parameters projected onto P there, CMA-ES near it), to the same relative width: the
    exits just above a threshold lie in a small corner of P, which plain searches miss. It comes
    last, after the certificates, so that their bisection, and with it every certified bound, is
    the plain search's."""
    last = cex

    def test(k):
        nonlocal last
        found = falsified(k, last, "continue")
        last = found or last
        return found

    _, hi, found = _bisect(test, lo, upper, tol / 2, log, "falsify from the last exit", "hi")
    return (hi, found) if found is not None else (upper, cex)


@contextlib.contextmanager
def _beside(boxes: int, wanted: bool):
    """An executor of one more process for the consistency check, beside the goal's branch and
    bound (both take one core; for the backlash the check is three fixpoints on the finest
    grid), or None where not ``wanted``, with one core or with ``boxes`` = 1 (then the check runs
    after the search). On an error the worker is not waited for."""
    if not wanted or boxes == 1 or (os.cpu_count() or 1) < 2:
        yield None
        return
    pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _result(check, here):
    """The check's answer from the second process, or ``here()``'s where that one could not run
    (a scenario that does not pickle, a worker that died)."""
    try:
        return check.result()
    except (pickle.PicklingError, AttributeError, TypeError, concurrent.futures.process.BrokenProcessPool):
        return here()


def _boxes_check(pt: _Point, x0_set: str, cex: dict, effort: _Effort = MAIN, progress=None) -> dict | Certificate | None:
    """The first box of P that holds the counterexample's parameters and certifies, from P down
    ``CHECK_DEPTH`` halvings as the branch and bound over P halves (``_reach.boxes_toward``,
    ``progress``: a line per box), every box on the finest grid as in the goal's branch and
    bound (``_at_goal``), or None as it must be; where the layer fixpoint does not apply, the
    plain certificate's."""
    if not _layer_applies(pt, x0_set):
        return _certified(pt, x0_set, effort, 0)
    point = [cex["params"][k] for k in flat_names(pt.sc.uncertain_params())]
    spreads = dict(pt.spreads) or None
    boxes = boxes_toward(
        pt.sc,
        point,
        dt=pt.dt,
        spread=pt.spread,
        spreads=spreads,
        depth=CHECK_DEPTH,
        max_items=effort.items,
        start=REFINE,
        progress=progress,
    )
    return boxes[-1] if boxes[-1]["status"] == "certified" else None


def _at_goal(at, x0_set, k0, upper, goal, cert_of, log):
    """(k, certificate or None) at the knob value k where the gap is ``gap_goal`` (upper times
    (1 - gap_goal), rounded up to 4 digits, so the gap is at most the goal), by a branch and
    bound over P of at most ``boxes`` fixpoints, each on the finest grid (the goal is where the
    plain fixpoint is expected to fail: its coarser grids would fail first, and the halves of a
    P that failed from the coarsest grid start where it stopped refining and fail too: measured
    on the backlash at 1.239); None where it is not tried (no falsified value, or where the layer
    fixpoint does not apply, or the goal is not above the design value ``k0``)."""
    gap_goal, boxes = goal
    k = float(outward(upper * (1 - gap_goal), 1)) if math.isfinite(upper) else math.nan
    if not (math.isfinite(k) and k0 < k < upper and _layer_applies(at(k), x0_set)):
        return None
    log(f"certify {k:.4g} by a branch and bound over P (at most {boxes} fixpoints) ...")
    found = cert_of(k, dataclasses.replace(MAIN, boxes=boxes), "  ", REFINE)
    n = len(found.cell_boxes.get("boxes", ())) if found else 0
    said = "no" if not found else f"yes, {n} boxes cover P ({found.boxes} fixpoints)" if n > 1 else "yes, P at once"
    log(f"certify {k:.4g} by a branch and bound over P: {said}")
    return k, found


class InconsistentMargin(RuntimeError):
    """A knob value is both certified and falsified: a certificate or the replay is wrong."""


def check_consistent(cert_of, upper: float, cex: dict) -> None:
    """The certificates must fail where a replayed trajectory leaves the band (a guard against an
    unsound certificate, at the cost of one more certificate per search, or of the boxes of P
    that hold the counterexample's parameters where the branch and bound may give the bound)."""
    cert = cert_of(upper)
    if cert is not None:
        what = f"a box of P {cert['depth']} halvings deep that holds its parameters" if isinstance(cert, dict) else "it"
        lam1 = cert["lam1"] if isinstance(cert, dict) else cert.lam1
        raise InconsistentMargin(
            f"knob value {upper:g} is certified ({what}: Lam {lam1:.4g}) and falsified (x0 {cex['x0']}, "
            f"sample {cex['sample']}, |s| {cex['width']:.4g} > {cex['band']:.4g}): report this as a bug"
        )


def _probability(sc, knob, x0_set, dt, values, n, seed, falsifier, steps, log) -> list:
    """Monte Carlo violation fraction of the band at each knob value, X0 x P(k) uniform (a value
    whose sets leave the model gives no row)."""
    rows = (steps(f"probability_{k!r}_{n}", lambda say, k=k: _probability_row(sc, knob, dt, k, n, seed, falsifier), log) for k in values)
    return [r for r in rows if r is not None]


def _probability_row(sc, knob, dt, k, n, seed, falsifier) -> dict | None:
    pt = point(sc, knob, k, dt, None)
    try:
        check_positive_sets(pt.sc, pt.spread)
    except SetsError:
        return None
    rng = np.random.default_rng(seed + 7)
    sets = pt.sc.uncertain_params()
    nom, rad = flat_nominal_radius(sets)
    z = rng.uniform(-1, 1, (n, len(nom)))
    x0 = falsifier.initial(pt, nom + pt.scale() * rad * z, rng)
    keep = np.ones(n, bool) if x0 is None else np.all(np.isfinite(x0), axis=1)
    cfg = falsifier.config(pt.dt)
    flat = nom + pt.scale() * rad * z[keep]
    m = per_draw_arrays(simulate_draws(pt.sc, cfg, structure(sets, flat), None if x0 is None else x0[keep]), cfg.n_steps, cfg.dt)
    width = np.maximum(m["width_upper"], m["width_lower"])
    bad = m["nonfinite"] | (m["reached"] & (width > _band(pt.sc)))
    kk, nn = int(bad.sum()), int(keep.sum())
    return {
        "knob_value": float(k),
        "n": nn,
        "violations": kk,
        "fraction": kk / nn if nn else None,
        "cp95": clopper_pearson_upper(kk, nn),
        "per_run_violations": int(m["violated"].sum()),
        "failed": int(m["nonfinite"].sum()),
    }


@dataclasses.dataclass(frozen=True)
class MarginSettings:
    """How hard :func:`margin` searches, and what it adds beside the bounds.

    ``budget``: simulations per falsification (half vertices and uniform draws, half CMA-ES);
    ``horizon``: seconds simulated per draw; ``seed``: fixes the falsifications and the Monte
    Carlo rows; ``sensitivity``: also the (lower, upper) of each uncertain parameter alone (spread
    knob only, at ``sensitivity_tol``, with a quarter of the budget); ``probability_points``
    knob values of ``probability_draws`` uniform draws each; ``boxes`` > 1: first a certificate at
    the knob value where the gap is ``gap_goal`` (rounded up to 4 digits) by a branch and bound
    over P of at most ``boxes`` layer fixpoints (layer certificates only; its time grows with
    ``boxes``): where boxes of P certify it the search stops there, where P at once does the
    bisection goes on above it, else the search is the plain one. "auto" (the default) is
    ``AUTO_BOXES`` for the adaptive law (4.5) of an actuator with memory, whose plain fixpoint
    falls short (the backlash: 1.209 against 1.248 by boxes), and 1 otherwise, where the plain
    search reaches past the goal (the dead zone: 1.248 against a goal of 1.23); ``check_process``: with ``boxes`` > 1 and two cores, the consistency check runs in a
    second, spawned process beside the branch and bound (the calling script needs an ``if
    __name__ == "__main__":`` guard; a scenario that does not pickle is checked here, after the
    search)."""

    budget: int = 4096
    horizon: float = HORIZON
    seed: int = 0
    sensitivity: bool = True
    sensitivity_tol: float = 0.05
    probability_points: int = 8
    probability_draws: int = 2000
    boxes: int | str = "auto"
    gap_goal: float = 0.05
    check_process: bool = False

    def __post_init__(self):
        for name, v, lo, hi in (("sensitivity_tol", self.sensitivity_tol, 0, 1), ("gap_goal", self.gap_goal, 0.001, 1)):
            if not (is_real(v) and lo < v < hi):
                raise ValueError(f"{name}={v!r} is invalid: give a number in ({lo}, {hi})")
        for name, v, least in (
            ("budget", self.budget, 128),
            ("seed", self.seed, 0),
            ("probability_draws", self.probability_draws, 1),
            ("probability_points", self.probability_points, 0),
            ("boxes", AUTO_BOXES if self.boxes == "auto" else self.boxes, 1),
        ):
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= least):
                raise ValueError(f"{name}={v!r} is invalid: give an integer >= {least}" + (' or "auto"' if name == "boxes" else ""))
        for name in ("sensitivity", "check_process"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: give True or False")
        if not (is_real(self.horizon) and math.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon={self.horizon!r} is invalid: give the simulated time in s, a number > 0")
        for name in ("sensitivity_tol", "gap_goal", "horizon"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("budget", "seed", "probability_draws", "probability_points") + (("boxes",) if self.boxes != "auto" else ()):
            object.__setattr__(self, name, int(getattr(self, name)))

    def fixpoints(self, scenario: Scenario) -> int:
        """The branch and bound's size for ``scenario``: ``boxes``, with "auto" resolved."""
        if self.boxes != "auto":
            return self.boxes
        return AUTO_BOXES if is_adaptive(scenario) else 1


def margin(
    scenario: Scenario,
    *,
    knob: str | Knob = "spread",
    dt: float = 1e-3,
    x0_set: str = "layer",
    tol: float = 0.01,
    settings: MarginSettings | None = None,
    progress=None,
    keep=None,
) -> Margin:
    """The robustness margin of ``scenario`` along ``knob`` (docs/design.md section 11): "spread",
    "dt" or "theta", or a knob object (``sandwich_jax.knobs``: Spread, Period, Theta, a user's own
    subclass of Knob).

    ``dt``: the control period (the knob's start when the knob is the period); ``x0_set``:
    "layer" or "paper"; ``tol``: relative width of the brackets of both bisections; ``settings``:
    an ``sj.MarginSettings`` (its defaults when None); ``progress``: called with one line per
    step; ``keep``: a mapping (a dict, or one kept on disk) in which every finished
    falsification, certificate and Monte Carlo row is stored under a key naming it: steps found
    there are not computed again, so a margin interrupted with the same ``keep`` resumes where it
    stopped and returns what an uninterrupted one does (margin.py keeps them in its output
    folder). The keys are file-name safe; ``keep`` must hold values for one scenario, dt, x0_set
    and settings only.
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario={scenario!r} is invalid: give an sj.Scenario (sj.paper_scenario or sj.make_scenario)")
    given, knob = knob, knob_of(knob)
    st = MarginSettings() if settings is None else settings
    if not isinstance(st, MarginSettings):
        raise ValueError(f"settings={settings!r} is invalid: give an sj.MarginSettings")
    if x0_set not in X0_SETS:
        raise ValueError(f"x0_set={x0_set!r} is invalid: use one of {X0_SETS}")
    if x0_set == "layer" and scenario.order != 2:
        raise ValueError(f"x0_set='layer' is invalid for an order-{scenario.order} plant: use x0_set='paper'")
    if not (is_real(tol) and 0 < tol < 1):
        raise ValueError(f"tol={tol!r} is invalid: give a number in (0, 1)")
    if not (is_real(dt) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt!r} is invalid: give the control period, a number > 0")
    if st.horizon < dt:
        raise ValueError(f"horizon={st.horizon:g} is invalid: give the simulated time in s, at least dt = {float(dt):g}")
    if (k0 := knob.start(scenario, float(dt))) != knob.least:  # the walk up starts at the design value (at least: nothing below)
        knob.check(k0)
    check_keep(keep)
    dt, tol = float(dt), float(tol)
    t_start = time.perf_counter()
    lines = []
    steps = _Steps(keep)

    def log(line):
        lines.append(line)
        if progress:
            progress(line)

    log(
        f"the {knob.name} margin of {scenario.name!r} at dt = {dt:g}: falsifications up from the design value, then certificates "
        f"below the first failure (the first of each compiles its program) ..."
    )
    falsifier = _Falsifier(x0_set, st.seed, st.budget, st.horizon)
    boxes = st.fixpoints(scenario)
    goal = (st.gap_goal, boxes) if boxes > 1 else None
    with _beside(boxes, st.check_process) as side:
        lower, cert, upper, cex = _search(scenario, knob, x0_set, dt, tol, None, falsifier, log, goal=goal, side=side, steps=steps)
    sens = {}
    if st.sensitivity and knob.per_parameter:
        quick = _Falsifier(x0_set, st.seed, st.budget // SENSITIVITY_BUDGET, st.horizon)
        for name in scenario.uncertain_params():
            say = lambda line, n=name: log(f"[{n}] {line}")
            lo_p, _, up_p, _ = _search(scenario, knob, x0_set, dt, st.sensitivity_tol, name, quick, say, SENSITIVITY, steps=steps)
            sens[name] = (lo_p, up_p)
    top = upper if math.isfinite(upper) else knob.limit
    base = lower if math.isfinite(lower) else 0.5 * top
    values = np.linspace(min(base, top) * 0.9, top * 1.15, st.probability_points) if st.probability_points else []
    prob = _probability(scenario, knob, x0_set, dt, values, st.probability_draws, st.seed, falsifier, steps, log)
    recorded = {
        "budget": st.budget,
        "horizon": st.horizon,
        "seed": st.seed,
        "sensitivity_tol": st.sensitivity_tol,
        "probability_draws": st.probability_draws,
        "certify_max_cells": MAIN.cells,
        "certify_max_items": MAIN.items,
        "sensitivity_budget": st.budget // SENSITIVITY_BUDGET,
        "sensitivity_max_cells": SENSITIVITY.cells,
        "sensitivity_max_items": SENSITIVITY.items,
        "replay_substeps": REPLAY_SUBSTEPS,
        "limit": knob.limit,
        "boxes": boxes,
        "boxes_setting": st.boxes,
        "gap_goal": st.gap_goal,
    }
    return Margin(
        knob=given,
        x0_set=x0_set,
        lower=float(lower),
        upper=float(upper),
        lower_certificate=None if cert is None else cert.summary(),
        counterexample=cex,
        sensitivity=sens,
        probability=prob,
        band=_band(scenario),
        dt=dt,
        tol=tol,
        seconds=time.perf_counter() - t_start,
        settings=recorded,
        log=tuple(lines),
        certificate=cert,
    )
