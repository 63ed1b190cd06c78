"""The probability of failure: subset simulation against exact probabilities, the branch and bound's
tiling of P (planted fixpoints), and the bound and the estimate together (planted failures)."""

import dataclasses
import fractions
import json
import math

import numpy as np
import pytest
from cases import mutant
from cli_helpers import ROOT

import sandwich_jax as sj
from sandwich_jax import _margin as M, _probability as Pr, _reach as R
from sandwich_jax._report import clopper_pearson_interval
from sandwich_jax._subset import SubsetResult, student_t_quantile, subset_simulation

P_TRUE = 1e-6
CORNER = math.sqrt(2 * P_TRUE)  # P(u1 + u2 > 2 - t) = t^2 / 2 for u uniform, t <= 1


def _linear(u):
    """A linear limit state of uniform coordinates with P(g > 1) = 1e-6 exactly (the other
    coordinates do not matter)."""
    return (u[:, 0] + u[:, 1]) / (2 - CORNER)


def _within_three_errors(sus):
    se = np.std(sus.replicas, ddof=1) / math.sqrt(len(sus.replicas))
    return abs(sus.estimate - P_TRUE) <= 3 * se, se


def test_subset_simulation_finds_a_probability_of_1e_6_within_three_standard_errors():
    sus = subset_simulation(_linear, 6, n=1000, replicas=20, seed=1)
    ok, se = _within_three_errors(sus)
    assert ok, (sus.estimate, se)
    assert all(sus.reached) and 4 <= min(sus.levels) and max(sus.levels) <= 7  # about log10(1e-6) levels of p0 = 0.1
    assert 0 < sus.cov < 1 and sus.ci95[0] <= P_TRUE <= sus.ci95[1]
    # every level's sample: n at level 0, then n (1 - p0) new ones per level (the seeds are kept)
    assert sus.simulations == sum(1000 + 900 * k for k in sus.levels)
    assert sus.simulations < 20 * 7000  # crude sampling would need about 1e7 per replica


@pytest.mark.parametrize("df", [1, 2, 3, 7, 30, 200])
def test_the_student_t_quantile_of_the_replicas_interval_is_scipys(df):
    """The 95% interval's t quantile (from the incomplete Beta, without scipy.stats' import) is
    scipy.stats.t.ppf's, at the interval's 0.975 and elsewhere."""
    from scipy.stats import t

    for q in (0.6, 0.975, 0.999):
        assert student_t_quantile(q, df) == pytest.approx(t.ppf(q, df), rel=1e-12)


def test_subset_simulation_is_fixed_by_its_seed_and_its_replicas_differ():
    a, b = (subset_simulation(_linear, 3, n=200, replicas=3, seed=5, max_levels=3) for _ in range(2))
    c = subset_simulation(_linear, 3, n=200, replicas=3, seed=6, max_levels=3)
    assert a == b and a.thresholds != c.thresholds
    assert len(set(a.thresholds)) == 3


@pytest.mark.parametrize(
    "old, new",
    [
        ("ok = cand_g >= b[:, None]", "ok = np.ones_like(cand_g, bool)"),  # chains leave the level's event
        ("(values[rows] >= b[:, None]).sum(1) / n", "seeds / n * 0.5"),  # a level's fraction miscounted
    ],
)
def test_mutants_of_subset_simulation_miss_the_exact_probability(old, new):
    sus = mutant(subset_simulation, old, new)(_linear, 6, n=1000, replicas=20, seed=1)
    assert not _within_three_errors(sus)[0], sus.estimate


def test_subset_simulation_on_a_plateau_stops_and_says_so():
    flat = lambda u: np.where(u[:, 0] > 1 - 1e-9, 2.0, 0.5)  # no level leads to the failures
    sus = subset_simulation(flat, 2, n=100, replicas=2, seed=0)
    assert sus.reached == (False, False) and sus.levels == (1, 1) and sus.estimate == 0.0


@pytest.mark.parametrize(
    "kw, words",
    [({"p0": 0.3}, "p0=0.3"), ({"n": 105}, "n=105"), ({"replicas": 0}, "replicas=0"), ({"sigma": -1.0}, "sigma=-1.0")],
)
def test_subset_simulation_refuses_bad_settings_by_name(kw, words):
    with pytest.raises(ValueError, match=words):
        subset_simulation(_linear, 2, **kw)


# ------------------------------------------------------------------ the tiling of P


def _planted(monkeypatch, sc, hit, excess=(0.0, 0.0), along=None):
    """Fixpoints that certify a box of P unless it meets the flat box ``hit`` (lo, hi) (a planted
    failing region); a split along ``along`` (None: the widest coordinate against P)."""
    calls = []

    def one_box(sts, sets, region, b1, shape, refine, max_items, start):
        _, a, b = R._coordinates(sc, sets)
        ok = not bool(np.all((a <= hit[1]) & (hit[0] <= b)))
        calls.append(ok)
        out = {"status": "certified" if ok else "undecided", "cells": 1, "lam1": 0.3, "lam2": 0.3, "reason": "" if ok else "leaves"}
        out |= {"v_bounds": (1.0, 2.0), "diagnostic": None if ok else {"_item": {}}, "cell_boxes": {"x1_edges": np.zeros(shape[0] + 1)}}
        return out

    def split(sts, sc, full, lo, hi, width, *a):
        return (int(np.argmax((hi - lo) / width)) if along is None else along), excess

    monkeypatch.setattr(R, "_one_box", one_box)
    monkeypatch.setattr(R, "_split", split)
    return calls


def test_the_boxes_tile_p_and_the_planted_failure_holds_the_undecided_mass(monkeypatch):
    sc = sj.paper_scenario("deadzone")
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    hit = lo + 0.9 * (hi - lo)  # inside P, off every midpoint
    _planted(monkeypatch, sc, (hit, hit))
    uppers = []
    for depth in (2, 6, 10):
        out = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=depth)
        boxes = out["boxes"]
        width = out["p_hi"] - out["p_lo"]
        share = [np.prod((np.minimum(b["hi"], out["p_hi"]) - np.maximum(b["lo"], out["p_lo"])) / width) for b in boxes]
        assert abs(sum(share) - 1) < 1e-12 and sum(b["mass"] for b in boxes) == 1  # exact in fractions
        # every point of P in some box, and in the interior of at most one
        pts = out["p_lo"] + np.random.default_rng(depth).uniform(size=(4000, len(names))) * width
        inside = np.array([np.all((b["lo"] <= pts) & (pts <= b["hi"]), axis=1) for b in boxes])
        interior = np.array([np.all((b["lo"] < pts) & (pts < b["hi"]), axis=1) for b in boxes])
        assert inside.any(0).all() and (interior.sum(0) <= 1).all()
        undecided = [b for b in boxes if b["status"] != "certified"]
        assert len(undecided) == 1 and np.all((undecided[0]["lo"] <= hit) & (hit <= undecided[0]["hi"]))
        assert out["upper"] == undecided[0]["mass"] and undecided[0]["depth"] == depth
        assert "max_depth" in out["stopped"]
        uppers.append(float(out["upper"]))
    assert uppers[0] > uppers[1] > uppers[2] > 0


def test_a_one_sided_failure_is_cut_toward_its_end_and_the_boxes_still_tile_p(monkeypatch):
    """Where the failing item's image leaves the band from one half only, the box is cut nearest
    the failing end that keeps the other side clean (CUTS): a planted failure in the top 3% of a3
    is left in a box of 1/32 of P after two cuts and three fixpoints, where halving leaves 1/4."""
    sc = sj.paper_scenario("deadzone")
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    k = names.index("a3")
    t = lo[k] + 0.97 * (hi[k] - lo[k])  # the failure: a3 >= t, every other coordinate
    hit_lo = lo.copy()
    hit_lo[k] = t
    calls = _planted(monkeypatch, sc, (hit_lo, hi + 1.0))
    excess = lambda sts, sc_, full, a, b, *rest: float(b[k] - t)  # > 0: the box reaches the failure
    monkeypatch.setattr(R, "_excess", excess)
    monkeypatch.setattr(R, "_split", lambda sts, sc_, full, a, b, w, *r: (k, tuple(excess(0, 0, 0, *h) for h in R._halves(a, b, k))))
    uppers, cuts_now = {}, R.CUTS
    for cuts in (cuts_now, ()):
        monkeypatch.setattr(R, "CUTS", cuts)
        del calls[:]
        out = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=2)
        assert sum(b["mass"] for b in out["boxes"]) == 1
        undecided = [b for b in out["boxes"] if b["status"] != "certified"]
        assert len(undecided) == 1 and undecided[0]["lo"][k] <= t and undecided[0]["hi"][k] == hi[k]
        assert all(b["hi"][k] < t for b in out["boxes"] if b["status"] == "certified")
        uppers[cuts] = (pytest.approx(float(out["upper"]), rel=1e-12), len(calls))  # cut ends are rounded
    assert uppers[cuts_now] == (1 / 32, 3)  # cut at 15/16 of a3, then at the midpoint (3/4 would reach t)
    assert uppers[()] == (1 / 4, 3)  # halved: the failing half has no fixpoint of its own
    monkeypatch.setattr(R, "_cut", lambda sts, sc_, full, a, b, k_, e, *r: (b[k_] + 1.0, e))  # a mutant: a cut outside the box
    with pytest.raises(RuntimeError, match="do not cover"):
        R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=2)


def test_the_branch_and_bound_stops_at_its_target_and_every_state_is_a_bound(monkeypatch):
    sc = sj.paper_scenario("deadzone")
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    calls = _planted(monkeypatch, sc, (lo + 0.3 * (hi - lo),) * 2)
    lines = []
    out = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, target=0.1, progress=lines.append)
    assert float(out["upper"]) <= 0.1 < 2 * float(out["upper"]) and "target" in out["stopped"]
    assert out["fixpoints"] == len(calls) == 1 + 2 * (len(lines) - 1)  # P, then two halves per split
    masses = [float(line.split("undecided mass ")[1].split(" ")[0]) for line in lines]
    assert masses == sorted(masses, reverse=True)


def test_mutant_a_half_reported_certified_without_its_own_fixpoint_is_caught(monkeypatch):
    sc = sj.paper_scenario("deadzone")
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    _planted(monkeypatch, sc, (lo + 0.3 * (hi - lo),) * 2, excess=(1.0, 1.0))
    clean = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=3)
    assert clean["fixpoints"] == 1 and all(b["status"] == "undecided" for b in clean["boxes"]) and clean["upper"] == 1
    bad = mutant(R.uncertified_boxes, '"status": "undecided",\n', '"status": "certified",\n')
    with pytest.raises(RuntimeError, match="certified without a certified fixpoint"):
        bad(sc, dt=1e-3, spread=1.3, max_depth=3)


def test_an_interrupted_branch_and_bound_resumes_the_boxes_it_decided(monkeypatch):
    sc = sj.paper_scenario("deadzone")
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    calls = _planted(monkeypatch, sc, (lo + 0.3 * (hi - lo),) * 2)
    whole = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=5)
    states = []

    def keep(state):
        states.append(state)
        if len(states) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=5, keep=keep)
    before = len(calls)
    again = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=5, resume=states[-1])
    assert len(calls) - before == whole["fixpoints"] - states[-1]["spent"]["fixpoints"]  # only the rest is computed
    assert again["fixpoints"] == whole["fixpoints"] and again["upper"] == whole["upper"]
    key = lambda out: sorted((tuple(b["lo"]), tuple(b["hi"]), b["status"]) for b in out["boxes"])
    assert key(again) == key(whole)


def test_failure_probability_keeps_its_branch_and_bound_in_the_callers_mapping(monkeypatch):
    """``keep`` is a mapping, as sj.margin's: the state after each fixpoint is stored there, and a
    call with the same mapping after Ctrl-C does not decide those boxes again."""
    sc = sj.paper_scenario("deadzone")
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    calls = _planted(monkeypatch, sc, (lo - 1.0, lo - 1.0))  # outside P: the first fixpoint certifies it all

    class Interrupted(dict):
        def __setitem__(self, key, value):
            super().__setitem__(key, value)
            raise KeyboardInterrupt

    kept, lines = Interrupted(), []
    with pytest.raises(KeyboardInterrupt):
        sj.failure_probability(sc, 1.3, keep=kept)
    assert list(kept) == ["tiling_spread_1.3"] and len(calls) == 1
    res = sj.failure_probability(sc, 1.3, keep=dict(kept), progress=lines.append)
    assert len(calls) == 1 and res.upper == 0.0 and [b["status"] for b in res.boxes] == ["certified"]
    assert lines[0].startswith("resuming 1 boxes of P decided in ")
    with pytest.raises(ValueError, match=r"^keep=<function .*> is invalid: give a mapping"):
        sj.failure_probability(sc, 1.3, keep=lambda state: None)


# ------------------------------------------------------------------ the bound and the estimate


def test_the_estimate_counts_a_planted_failure_inside_the_bound(monkeypatch):
    """The loop fails where a3 lies in the top 0.5% of its range, and the fixpoints fail on the boxes
    that meet that region: the proven bound holds the region, and the stratified estimate finds
    its true mass inside its interval, below the bound."""
    sc = sj.paper_scenario("deadzone")
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    k = names.index("a3")
    exact = R.scaled_sets(sc, 1.3, ())["a3"]
    edge = float(exact.hi) - 0.005 * (float(exact.hi) - float(exact.lo))
    _planted(monkeypatch, sc, (np.where(np.arange(len(lo)) == k, edge, lo), hi), along=k)
    monkeypatch.setattr(Pr, "performance", lambda pt, flat, x0, horizon: np.where(flat[:, k] > edge, 2.0, 0.5))
    res = sj.failure_probability(sc, 1.3, budget_s=60, max_depth=6, draws=4000, seed=3, crude=8000)
    assert res.method == "stratified" and res.failures >= Pr.FEW and res.x0_missed == 0
    assert res.ci95[0] <= 0.005 <= res.ci95[1] and res.estimate <= res.upper
    assert res.upper == pytest.approx(2**-6, rel=1e-9)  # the top 1/64 of a3, six halvings deep
    # crude sampling over all of P sees the same region, with 8000 draws a far wider interval
    assert res.crude["n"] == 8000 and res.crude["ci95"][0] <= 0.005 <= res.crude["ci95"][1]
    assert res.crude["ci95"][1] - res.crude["ci95"][0] > 4 * (res.ci95[1] - res.ci95[0])
    assert sum(b["mass"] for b in res.boxes) == pytest.approx(1.0, abs=1e-12)
    assert "P(some x0 fails) <=" in res.summary() and "within 5 s" in res.summary()


@pytest.mark.parametrize(
    "scale, sus_cov, reached, why",
    [(1.0, 0.05, True, "it agrees"), (50.0, 0.05, True, "its estimate"), (1.0, math.nan, False, "1 of 4 replicas stalled")],
)
def test_subset_simulation_runs_beside_the_stratified_estimate_and_never_replaces_it(monkeypatch, scale, sus_cov, reached, why):
    """A few stratified failures (CoV about 1/sqrt(k)) run subset simulation beside the stratified
    sampling: its answer (``scale`` times the stratified fraction: inside the stratified interval,
    or far above it; more precise than the stratified one, or with a stalled replica) is reported
    in ``subset``, ``method`` says which reason set it aside, and the estimate stays the stratified
    one with its exact interval (on the real loop subset simulation's interval missed a
    million-draw crude one: docs/design.md section 12)."""
    sc = sj.paper_scenario("deadzone")
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    k = names.index("a3")
    edge = float(lo[k] + 0.998 * (hi[k] - lo[k]))
    _planted(monkeypatch, sc, (lo, hi), along=0)  # nothing certifies: U = P
    monkeypatch.setattr(Pr, "performance", lambda pt, flat, x0, horizon: np.where(flat[:, k] > edge, 2.0, 0.5))
    counted, count = [], Pr._Draws.count

    def counting(self, rng, n, say):  # the stratified failures, for the planted subset result below
        counted.append(count(self, rng, n, say))
        return counted[-1]

    monkeypatch.setattr(Pr._Draws, "count", counting)

    def subset(g, dim, n, replicas, seed, progress):
        p = scale * counted[-1] / 2000  # at the stratified fraction or above it (draws=2000 below)
        kw = {
            "replicas": (p,) * replicas,
            "levels": (),
            "thresholds": (),
            "reached": (reached,) + (True,) * (replicas - 1),
            "acceptance": 0.5,
        }
        return SubsetResult(estimate=p, cov=sus_cov, ci95=(p / 2, 2 * p), simulations=123, n=n, p0=0.1, **kw)

    monkeypatch.setattr(Pr, "subset_simulation", subset)
    res = sj.failure_probability(sc, 1.3, max_depth=1, draws=2000, seed=4)
    k_ = res.failures
    assert res.upper == 1.0 and 1 <= k_ < Pr.FEW and res.simulations == 2000 + 123  # subset simulation was asked
    assert res.method.startswith(f"stratified (subset simulation set aside: {why}")
    assert res.cov == pytest.approx(math.sqrt((1 - k_ / 2000) / k_)) and res.ci95 == clopper_pearson_interval(k_, 2000)
    assert res.estimate == pytest.approx(k_ / 2000, rel=1e-12)
    # the subset run's own answer, reported beside (here M_u = 1)
    p = scale * k_ / 2000
    assert res.subset["estimate"] == p and res.subset["ci95"] == [p / 2, 2 * p] and res.subset["simulations"] == 123
    assert res.subset["cov"] == (sus_cov if math.isfinite(sus_cov) else None) and res.subset["reached"] == [reached, True, True, True]
    assert json.loads(json.dumps(res.to_dict(), allow_nan=False))["subset"]["replicas"] == [p] * 4


def test_draws_counted_chunk_by_chunk_are_those_of_one_call(monkeypatch):
    """The stratified draws come CHUNK at a time from one generator, with a progress line: the
    same u, so the same failures, as one call of the generator for all of them."""
    sc = sj.paper_scenario("deadzone")
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    k = names.index("a3")
    edge = float(lo[k] + 0.9 * (hi[k] - lo[k]))
    seen = []  # the true parameters and starts of every simulated draw, in order
    monkeypatch.setattr(Pr, "performance", lambda pt, flat, x0, horizon: seen.append((flat, x0)) or np.where(flat[:, k] > edge, 2.0, 0.5))
    monkeypatch.setattr(Pr, "CHUNK", 7)
    monkeypatch.setattr(Pr, "PROGRESS_CHUNKS", 4)
    g = Pr._Draws(M.point(sc, "spread", 1.3, 1e-3), [{"lo": lo, "hi": hi, "mass": 1}], lo, hi, 5.0)
    lines = []
    counted = g.count(np.random.default_rng(5), 100, lines.append)
    chunked, seen[:] = [np.concatenate(v) for v in zip(*seen)], []
    whole = int((g(np.random.default_rng(5).uniform(size=(100, g.dim))) > 1).sum())
    assert all(np.array_equal(a, np.concatenate(b)) for a, b in zip(chunked, zip(*seen)))  # the same draws, in the same order
    assert counted == whole and 2 <= whole <= 25  # about a tenth of the draws lie above the edge
    assert len(lines) == 3 and lines[0].startswith("  28 of 100 draws, ") and lines[-1].startswith("  84 of 100 draws, ")


def test_a_certified_value_has_a_proven_zero():
    res = sj.failure_probability(sj.paper_scenario("deadzone"), 1.0)
    assert res.upper == 0.0 and res.estimate == 0.0 and res.simulations == 0 and res.fixpoints == 1
    assert res.method.startswith("proven") and res.boxes[0]["status"] == "certified" and res.subset is None


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"value": -1.0}, "value=-1.0 is invalid"),
        ({"value": 0.1, "knob": "dt"}, r"value=0.1 is invalid: give a dt value in \(0, 0.05\]"),
        ({"value": 1.0, "knob": "theta"}, r"value=1.0 is invalid: give a theta value in \(1, 20\]"),
        ({"grid": (1, 1)}, r"grid=\(1, 1\) is invalid: give \(cells along x1, cells along s\), two integers >= 2"),
        ({"max_items": 1e6}, r"max_items=1000000.0 is invalid: use an integer >= 1"),
        ({"budget_s": 0}, "budget_s=0 is invalid"),
        ({"draws": 0}, "draws=0 is invalid"),
        ({"replicas": 1}, "replicas=1 is invalid"),
        ({"value": 3.5, "rho": 0.3}, "value=3.5 is invalid for the knob spread: rho\\*spread=1.05 makes mu_r"),
        ({"knob": "speed"}, "knob='speed' is invalid"),
        ({"subset_n": 64}, r"subset_n=64 is invalid with p0=0.1: subset_n \* p0 must be a whole number"),
    ],
)
def test_failure_probability_refuses_bad_input_in_one_line(kw, words):
    """Before any fixpoint: nothing is reported before the error."""
    args = {"value": 1.3, "rho": 0.15, **kw}
    sc = sj.paper_scenario("deadzone", rho=args.pop("rho"))
    lines = []
    with pytest.raises(ValueError, match=words) as info:
        sj.failure_probability(sc, args.pop("value"), progress=lines.append, **args)
    assert "\n" not in str(info.value) and lines == []


def test_an_order_3_plant_is_told_what_it_can_have_instead():
    sc = sj.make_scenario(sj.jerk_duffing(), sj.DeadZone.paper(), c=(1.0, 2.0, 1.0), x0=(0.1, 0.0, 0.0), eta=0.01)
    with pytest.raises(ValueError, match="order=3 is invalid: .*sj.run_montecarlo"):
        sj.failure_probability(sc, 1.0)


def test_a_result_writes_as_json_with_its_unknowns_as_null(monkeypatch):
    import json

    sc = sj.paper_scenario("deadzone")
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    _planted(monkeypatch, sc, (lo, hi), along=0)  # nothing certifies
    monkeypatch.setattr(Pr, "performance", lambda pt, flat, x0, horizon: np.full(len(flat), 0.5))  # and nothing fails
    res = sj.failure_probability(sc, 1.3, max_depth=1, draws=200, subset_n=100, replicas=2)
    back = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    assert back["cov"] is None and back["estimate"] == 0.0 and back["upper"] == 1.0 and "set aside" in back["method"]


def test_the_performance_function_is_above_one_exactly_where_a_draw_leaves_the_band():
    """g > 1 on the draws whose max |s| after entering exceeds eps^max (the falsifier's own
    measure), g <= 1 elsewhere; and the layer's x0 of the uniform numbers lie in the layer."""
    from sandwich_jax import _margin as M
    from sandwich_jax._uncertain import flat_nominal_radius

    sc = sj.paper_scenario("deadzone")
    pt = M.point(sc, "spread", 1.6, 1e-3)
    nom, rad = flat_nominal_radius(pt.sc.uncertain_params())
    rng = np.random.default_rng(0)
    flat = nom + pt.scale() * rad * rng.uniform(-1, 1, (256, len(nom)))
    x0 = M.layer_starts(pt.sc, flat, rng.uniform(size=(256, Pr.X0_CANDIDATES, 2)))
    assert np.all(np.isfinite(x0))
    s0 = x0 @ np.asarray(sc.c)
    assert np.all(np.abs(s0) <= M._eps(pt.sc, x0, *M._breakpoints(pt.sc, flat))) and np.all(np.abs(x0[:, 0]) <= M._band(sc) / sc.c[0])
    g = M.performance(pt, flat, x0, 2.0)
    leaves = M.excursions(pt, flat, x0, 2.0) > 0
    assert 0 < leaves.sum() < len(leaves)  # both kinds of draw are there
    assert np.array_equal(g > 1, leaves) and np.all(g[~leaves] >= 0)


def test_a_parameter_known_exactly_is_never_halved(monkeypatch):
    """A set of one value (rho = 0) along which P would be halved gives two halves with all its
    mass each; the engine halves only the other coordinates, so the masses still sum to 1."""
    sc = dataclasses.replace(sj.paper_scenario("deadzone"), plant=sj.robot_arm(rho=0.0))
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    _planted(monkeypatch, sc, (lo + 0.3 * (hi - lo),) * 2, along=names.index("a3"))  # _split picks a3, a point
    out = R.uncertified_boxes(sc, dt=1e-3, spread=1.3, max_depth=4)
    assert out["upper"] == fractions.Fraction(1, 16) and sum(b["mass"] for b in out["boxes"]) == 1
    assert all(b["lo"][names.index("a3")] == lo[names.index("a3")] for b in out["boxes"])


def test_the_probability_along_the_period_knob_scales_the_period_not_the_sets(monkeypatch):
    """knob="dt": the branch and bound runs at the value's period on the design sets (spread 1)."""
    seen = []
    real = R.uncertified_boxes

    def spy(sc, *, dt, spread, spreads, **kw):
        seen.append((dt, spread, spreads))
        return real(sc, dt=dt, spread=spread, spreads=spreads, **kw)

    sc = sj.paper_scenario("deadzone")
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.0, ()))
    _planted(monkeypatch, sc, (lo + 0.3 * (hi - lo),) * 2)
    monkeypatch.setattr(Pr, "uncertified_boxes", spy)
    monkeypatch.setattr(Pr, "performance", lambda pt, flat, x0, horizon: np.full(len(flat), 0.5))
    res = sj.failure_probability(sc, 2e-3, knob="dt", max_depth=2, draws=100, subset_n=100, replicas=2)
    assert seen == [(2e-3, 1.0, None)] and res.knob == "dt" and res.dt == 2e-3 and res.upper == pytest.approx(0.25, rel=1e-12)
    assert "At dt = 0.002" in res.summary()


def test_the_margin_figure_draws_the_probability_on_a_second_log_axis(monkeypatch, tmp_path):
    import json

    from sandwich_jax import plotting

    summary = json.loads((ROOT / "results" / "margin" / "deadzone_spread" / "summary.json").read_text())
    rows = json.loads((ROOT / "results" / "probability" / "deadzone_spread" / "summary.json").read_text())["results"]
    figs = []
    monkeypatch.setattr(plotting, "save_figure", lambda fig, path: figs.append(fig) or path)
    plotting.figure_margin(summary, tmp_path / "a.png")
    plotting.figure_margin(summary, tmp_path / "b.png", rows)
    plain, with_p = (len(f.axes) for f in figs)
    right = figs[1].axes[-1]
    assert with_p == plain + 1 and right.get_yscale() == "log" and "probability of failure" in right.get_ylabel()
    assert [tuple(line.get_xdata()) for line in right.get_lines()][0] == tuple(r["value"] for r in rows)


def test_the_probability_figure_marks_the_margin_without_moving_it_past_the_proof(monkeypatch, tmp_path):
    from sandwich_jax import plotting

    figs = []
    monkeypatch.setattr(plotting, "save_figure", lambda fig, path: figs.append(fig) or path)
    rows = [{"value": 1.3, "upper": 0.01, "estimate": 0.0, "ci95": [0.0, 1e-6], "crude": {"n": 10, "fraction": 0.0, "ci95": [0.0, 0.3]}}]
    plotting.figure_probability(rows, {"lower": 1.24801, "upper": 1.31347}, "t", "k", tmp_path / "p.png")
    labels = figs[0].axes[0].get_legend_handles_labels()[1]
    assert "certified (margin's lower): <= 1.248" in labels and "falsified (margin's upper): >= 1.314" in labels
    assert figs[0].axes[0].get_yscale() == "log" and any("crude Monte Carlo, 10 draws" in w for w in labels)
