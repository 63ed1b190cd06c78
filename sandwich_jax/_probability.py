"""The probability of failure on the margin's scale (docs/design.md section 12): at a knob value,
a PROVEN upper bound and an estimate, about the margin's property and its band.

Draws: p uniform in the box P(k) (independent coordinates, the Monte Carlo's "uniform" sampling)
and x0 uniform in X0 = the layer |s(x0)| <= eps(y(x0)), |x1| <= eps^max / c1. Failure: after s
has entered the layer, |s_k| > eps^max at a later sample within the horizon. Two probabilities:

- P_exists = P_p(some x0 in X0 fails) <= ``upper``: the mass of the boxes of P that the layer
  fixpoint did not certify (``_reach.uncertified_boxes``; an undecided box counts as failing), for
  every horizon;
- P_joint = P_(p, x0)(fail) <= P_exists: the ``estimate``, drawn only inside the undecided boxes
  (certified ones contribute exactly 0): P_joint = M_u P(fail | p in U), with U the undecided
  boxes and M_u their mass. First stratified sampling (p in U with each box's share of M_u, so the
  count of failures is binomial and its Clopper-Pearson interval exact): that is the estimate.
  Where it sees fewer than ``FEW`` failures, subset simulation (``_subset``) of the same
  conditional probability runs beside it and is reported (``subset``), never used as the estimate:
  its interval comes from its replicas' spread, and on Section 5's loop at spread 1.4, where every
  replica reached the threshold, it came out at 0.56 times a million-draw crude Monte Carlo, far
  outside both intervals (docs/design.md section 12); g = max |s| / eps^max plateaus below 1 over
  most of P, and chains held there most likely reach only some of the failing corners.

The estimate's draws are a function of uniform numbers u in (0, 1)^(1 + P + 2K): u_0 picks the box
(by mass), the next P place p in it, and K candidate states x0 in the rectangle around X0 of which
the first one in the layer is taken (rejection sampling, so x0 is uniform in X0). A draw whose K
candidates all miss X0 (about 0.57^K for the paper's scenario) is counted as failing.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np

from ._certfile import write_bound
from ._margin import HORIZON, check_keep, layer_starts, performance, point
from ._reach import GRID, MAX_DEPTH, MAX_ITEMS, REFINE, uncertified_boxes
from ._report import clopper_pearson_interval
from ._scenario import Scenario
from ._subset import MAX_LEVELS, P0, SIGMA, check_settings, subset_simulation
from ._uncertain import SetsError, is_real
from .knobs import Knob, knob_of

X0_CANDIDATES = 64  # K: candidate x0 per draw, of which the first in the layer is taken
FEW = 10  # stratified sampling with fewer failures than this runs subset simulation beside it
CHUNK = 8192  # draws simulated per call of the engine
PROGRESS_CHUNKS = 8  # a progress line per this many chunks of draws


@dataclasses.dataclass(frozen=True)
class FailureProbability:
    """A proven bound and an estimate of the probability of failure at one knob value.

    ``upper``: proven, P_exists <= upper (the undecided boxes' mass, rounded up). ``boxes``: the
    tiling of P, each {"lo", "hi"} (by flat parameter name), "mass", "status" ("certified" or
    "undecided") and "depth" (cuts of P). ``estimate``, ``ci95``: of P_joint (<= upper), by
    ``method`` ("proven: every box certified", or "stratified", with why subset simulation was set
    aside where it ran) from ``simulations`` closed-loop runs; ``cov``: the estimate's coefficient
    of variation. ``failures``: the failing draws the stratified sampling saw; ``x0_missed``: draws
    without an x0 candidate in X0, counted as failing. ``crude``: where asked for, crude Monte
    Carlo over all of P for comparison, {"n", "failures", "fraction", "ci95"} (Clopper-Pearson) of
    P(p, x0 fails). ``subset``: where subset simulation ran beside the stratified sampling, its own
    answer for P_joint, {"estimate", "ci95", "cov", "replicas", "reached", "thresholds",
    "simulations"} (estimates scaled by the undecided mass, as ``estimate`` is)."""

    knob: str
    value: float
    dt: float
    horizon: float
    upper: float
    boxes: list
    estimate: float
    ci95: tuple
    method: str
    simulations: int
    cov: float
    seconds: float
    fixpoints: int
    stopped: str
    seed: int
    failures: int
    x0_missed: int
    crude: dict | None = None
    subset: dict | None = None
    tiling: dict | None = dataclasses.field(default=None, repr=False, compare=False)  # the proof: boxes with invariants

    def summary(self) -> str:
        """The answer in one sentence, with its X0, its horizon and which probability is which."""
        undecided = sum(b["status"] != "certified" for b in self.boxes)
        return (
            f"At {self.knob} = {self.value:g} (Ts = {self.dt:g} s, x0 uniform in the layer, p uniform in P): "
            f"P(some x0 fails) <= {self.upper:.3g}, proven ({undecided} of {len(self.boxes)} boxes of P undecided after "
            f"{self.fixpoints} fixpoints, every horizon); P(p, x0 fails within {self.horizon:g} s) estimated "
            f"{self.estimate:.3g}, 95% interval [{self.ci95[0]:.3g}, {self.ci95[1]:.3g}] ({self.method}, "
            f"{self.simulations} loop simulations)."
        )

    def to_dict(self) -> dict:
        """The result as JSON numbers and strings (a NaN, such as an unknown cov, as None); the
        proof's invariants are not in it (``save`` writes them)."""
        out = dataclasses.asdict(dataclasses.replace(self, tiling=None))
        del out["tiling"]
        out |= {"ci95": list(self.ci95), "summary": self.summary()}
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in out.items()}

    def save(self, folder) -> tuple:
        """Write the proven bound's certificate file into ``folder`` (``certificate.json`` and
        ``.npz``, as ``Certificate.save``; status "bound"): every certified box of P with its
        invariant, every undecided box by its ends, and ``upper``. ``sj.check_certificate`` (and
        ``experiments/check.py``) re-proves each certified box and recomputes the undecided mass."""
        if self.tiling is None:
            raise ValueError("this result holds no tiling to write (it was made without its proof): rerun sj.failure_probability")
        band = self.tiling["inputs"]["band"]
        claim = (
            f"P(some x0 in X0 fails) <= {self.upper:.6g} at {self.knob} = {self.value:g} (Ts = {self.dt:g} s) for p uniform in P "
            f"(independent coordinates): the mass of the undecided boxes of P; in every other box, for every parameter and every "
            f"x0 with |s(x0)| <= eps(y(x0)), |x1(0)| <= {self.tiling['inputs']['b1']:.6g}, s stays in [-{band:.6g}, {band:.6g}] "
            "at every later sample and between samples"
        )
        return write_bound(self.tiling, claim, self.upper, folder)


def _check(scenario, value, knob, dt, budget_s, target, draws, replicas, horizon, crude, subset_n) -> Knob:
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario={scenario!r} is invalid: give an sj.Scenario")
    if scenario.order != 2:
        raise ValueError(
            f"order={scenario.order} is invalid: the proven bound needs the layer fixpoint, which grids the plane (x1, s) of an "
            "order-2 plant; for this plant use sj.run_montecarlo for a sampled violation probability"
        )
    kn = knob_of(knob)
    kn.check(value, "value")
    for name, v, ok, words in (
        ("dt", dt, lambda v: v > 0, "the control period, a number > 0"),
        ("budget_s", budget_s, lambda v: v > 0, "seconds for the branch and bound, a number > 0"),
        ("target", target, lambda v: 0 <= v < 1, "the undecided mass to stop at, in [0, 1)"),
        ("horizon", horizon, lambda v: v > 0, "seconds simulated per draw, a number > 0"),
    ):
        if not (is_real(v) and math.isfinite(float(v)) and ok(float(v))):
            raise ValueError(f"{name}={v!r} is invalid: give {words}")
    for name, v, least in (("draws", draws, 1), ("replicas", replicas, 2), ("crude", crude, 0)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= least):
            raise ValueError(f"{name}={v!r} is invalid: give an integer >= {least}")
    check_settings(subset_n, P0, replicas, MAX_LEVELS, SIGMA, n_name="subset_n")  # before the branch and bound, not after it
    return kn


def failure_probability(
    scenario: Scenario,
    value: float,
    *,
    knob: str | Knob = "spread",
    dt: float = 1e-3,
    budget_s: float = 600.0,
    target: float = 0.0,
    max_depth: int = MAX_DEPTH,
    draws: int = 200_000,
    crude: int = 0,
    subset_n: int = 2000,
    replicas: int = 4,
    seed: int = 0,
    horizon: float = HORIZON,
    grid: tuple = GRID,
    refine: int = REFINE,
    max_items: int = MAX_ITEMS,
    progress=None,
    keep=None,
) -> FailureProbability:
    """The proven upper bound and the estimate of the probability of failure at knob value
    ``value`` (module docstring): a branch and bound over P for ``budget_s`` seconds (or until the
    undecided mass is <= ``target``, or ``max_depth`` cuts deep), then ``draws`` stratified draws
    in the undecided boxes (the estimate) and, where they see fewer than FEW failures, subset
    simulation beside them (reported in ``subset``, not used) with ``subset_n`` points per level
    and ``replicas`` replicas; ``crude`` > 0: that many crude draws over all of P as well, for
    comparison (``FailureProbability.crude``). ``seed`` fixes every draw; ``horizon``: seconds
    simulated per draw; ``grid``, ``refine``, ``max_items``: each fixpoint's, as in
    ``certify_layer``; ``progress``: called with a line per fixpoint and per stage; ``keep``: a
    mapping (as :func:`sj.margin`'s) in which the branch and bound's state is stored after each
    fixpoint, under ``"tiling_<knob>_<value>"``; given again, the boxes already decided there are
    not decided again (it must hold one scenario and these settings only)."""
    kn = _check(scenario, value, knob, dt, budget_s, target, draws, replicas, horizon, crude, subset_n)
    check_keep(keep)
    t0 = time.perf_counter()
    say = progress or (lambda line: None)
    pt = point(scenario, kn, float(value), float(dt))
    key = f"tiling_{kn.name}_{float(value)!r}"
    resume = None if keep is None else keep.get(key)
    if resume is not None:
        say(f"resuming {len(resume['tiles'])} boxes of P decided in {resume['spent']['seconds']:.0f} s")
    try:
        tiling = uncertified_boxes(
            pt.sc,
            dt=pt.dt,
            spread=pt.spread,
            spreads=dict(pt.spreads) or None,
            budget_s=float(budget_s),
            target=float(target),
            max_depth=max_depth,
            grid=grid,
            refine=refine,
            max_items=max_items,
            progress=say,
            keep=None if keep is None else functools.partial(keep.__setitem__, key),
            resume=resume,
        )
    except SetsError as e:
        raise ValueError(f"value={value!r} is invalid for the knob {kn.name}: {e}") from None
    names, open_ = tiling["names"], [b for b in tiling["boxes"] if b["status"] != "certified" and b["mass"] > 0]
    m_u = min(1.0, float(np.nextafter(float(tiling["upper"]), np.inf))) if tiling["upper"] > 0 else 0.0  # rounded up
    boxes = [
        {
            "lo": dict(zip(names, map(float, b["lo"]))),
            "hi": dict(zip(names, map(float, b["hi"]))),
            "mass": float(b["mass"]),
            "status": b["status"],
            "depth": b["depth"],
        }
        for b in tiling["boxes"]
    ]
    out = {"estimate": 0.0, "ci95": (0.0, 0.0), "method": "proven: every box certified", "simulations": 0, "cov": 0.0}
    failures = missed = 0
    subset = None
    if open_:
        g = _Draws(pt, open_, tiling["p_lo"], tiling["p_hi"], horizon)
        say(f"stratified sampling: {draws} draws in the undecided {m_u:.3g} of P")
        failures = g.count(np.random.default_rng(seed), draws, say)
        missed = g.missed  # misses of these draws (those of subset simulation fail too, uncounted)
        lo, hi = clopper_pearson_interval(failures, draws)
        out = {"estimate": m_u * failures / draws, "ci95": (m_u * lo, m_u * hi), "method": "stratified", "simulations": draws}
        p = failures / draws
        out["cov"] = math.sqrt((1 - p) / (p * draws)) if failures else math.nan
        if failures < FEW:
            say(f"stratified sampling saw {failures} failures (< {FEW}): subset simulation")
            sus = subset_simulation(g, g.dim, n=subset_n, replicas=replicas, seed=seed, progress=say)
            subset = {
                "estimate": m_u * sus.estimate,
                "ci95": [m_u * sus.ci95[0], m_u * sus.ci95[1]],
                "cov": sus.cov if math.isfinite(sus.cov) else None,
                "replicas": [m_u * r for r in sus.replicas],
                "reached": list(sus.reached),
                "thresholds": [list(map(float, t)) for t in sus.thresholds],
                "simulations": sus.simulations,
            }
            stalled = sum(not r for r in sus.reached)
            why = (
                f"{stalled} of {replicas} replicas stalled below the threshold (g's levels do not lead to the failures)"
                if stalled
                else f"its estimate {m_u * sus.estimate:.3g} lies outside the stratified 95% interval"
                if not lo <= sus.estimate <= hi
                else f"it agrees, {m_u * sus.estimate:.3g} with CoV {sus.cov:.2g}, but its interval, from its replicas' spread, is not exact"
            )
            out = {**out, "method": f"stratified (subset simulation set aside: {why})", "simulations": draws + sus.simulations}
    if crude:
        g = _Draws(pt, [{"lo": tiling["p_lo"], "hi": tiling["p_hi"], "mass": 1}], tiling["p_lo"], tiling["p_hi"], horizon)
        say(f"crude Monte Carlo for comparison: {crude} draws over all of P")
        k = g.count(np.random.default_rng([seed, 1]), crude, say)
        crude_row = {"n": crude, "failures": k, "fraction": k / crude, "ci95": list(clopper_pearson_interval(k, crude))}
    return FailureProbability(
        crude=crude_row if crude else None,
        subset=subset,
        knob=kn.name,
        value=float(value),
        dt=float(pt.dt),
        horizon=float(horizon),
        upper=m_u,
        boxes=boxes,
        seconds=time.perf_counter() - t0,
        fixpoints=tiling["fixpoints"],
        stopped=tiling["stopped"],
        seed=seed,
        failures=failures,
        x0_missed=missed,
        tiling={"inputs": tiling["inputs"], "boxes": tiling["boxes"]},
        **out,
    )


class _Draws:
    """g(u) (``_margin.performance``: > 1 exactly where the draw fails) of the draw that the uniform
    numbers u (k, 1 + P + 2K) make in the undecided boxes ``open_`` (module docstring), clipped to P."""

    def __init__(self, pt, open_, p_lo, p_hi, horizon: float):
        self.pt, self.horizon, self.missed = pt, horizon, 0
        self.lo = np.array([np.maximum(b["lo"], p_lo) for b in open_])
        self.hi = np.array([np.minimum(b["hi"], p_hi) for b in open_])
        mass = np.array([float(b["mass"]) for b in open_])
        self.cum = np.cumsum(mass) / mass.sum()
        self.dim = 1 + len(p_lo) + 2 * X0_CANDIDATES

    def __call__(self, u: np.ndarray) -> np.ndarray:
        return np.concatenate([self._chunk(u[i : i + CHUNK]) for i in range(0, len(u), CHUNK)])

    def count(self, rng: np.random.Generator, n: int, say) -> int:
        """The failures (g > 1) among n draws of u from ``rng``, CHUNK at a time (the same u as one
        call of ``rng.uniform`` for all n); a line to ``say`` every PROGRESS_CHUNKS chunks."""
        failures = 0
        for j, i in enumerate(range(0, n, CHUNK), 1):
            failures += int((self._chunk(rng.uniform(size=(min(CHUNK, n - i), self.dim))) > 1).sum())
            if j % PROGRESS_CHUNKS == 0 and i + CHUNK < n:
                say(f"  {i + CHUNK} of {n} draws, {failures} failures")
        return failures

    def _chunk(self, u):
        k, P = len(u), self.lo.shape[1]
        box = np.minimum(np.searchsorted(self.cum, u[:, 0], "right"), len(self.cum) - 1)
        flat = self.lo[box] + u[:, 1 : 1 + P] * (self.hi[box] - self.lo[box])
        x0 = layer_starts(self.pt.sc, flat, u[:, 1 + P :].reshape(k, X0_CANDIDATES, 2))
        none = ~np.all(np.isfinite(x0), axis=1)
        self.missed += int(none.sum())
        return np.where(none, np.inf, performance(self.pt, flat, np.where(none[:, None], 0.0, x0), self.horizon))
