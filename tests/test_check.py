"""The certificate file and its independent checker (sandwich_check, docs/design.md section 12):
the checker holds where the prover certified, rejects deliberately broken files naming what
fails, runs where JAX cannot be imported, and its own arithmetic is sound (against exact
rationals and mpmath)."""

import dataclasses
import hashlib
import io
import itertools
import json
import math
import re
import shutil
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from cases import law_runs, mutant, random_gains, streak_misses

import sandwich_check
import sandwich_jax as sj
from sandwich_check import adaptive, arith, layer
from sandwich_check.layer import Box
from sandwich_check.model import GAIN_RTOL, Claim
from sandwich_jax import _reach as R
from sandwich_jax._certfile import digest, write_bound

ROOT = Path(__file__).resolve().parent.parent
MARGIN = ROOT / "results" / "margin" / "deadzone_spread" / "summary.json"
ADAPTIVE = ROOT / "results" / "margin" / "backlash_dt"  # the adaptive theta (4.5), checked in seconds


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A dead-zone layer certificate at spread 1.0 and its folder (the prover's own certificate)."""
    cert = sj.certify_layer(sj.paper_scenario("deadzone"), dt=1e-3, spread=1.0)
    assert cert.status == "certified"
    out = tmp_path_factory.mktemp("deadzone")
    cert.save(out)
    return out, cert


@pytest.fixture(scope="module")
def folder(made):
    if not _BOX:  # the valid certificate's Box, for the edits that pick cells (whichever test runs first)
        _BOX.append(_box(made[0]))
    return made[0]


def _edit(src: Path, dst: Path, doc_edit=None, arrays_edit=None, rehash=True) -> Path:
    """A copy of the certificate in src with its JSON and/or arrays edited; the sha256s recomputed
    (rehash) so that the mathematics, not the hash, has to catch the edit."""
    shutil.copytree(src, dst)
    doc = json.loads((dst / "certificate.json").read_text())
    if arrays_edit is not None:
        arrays = dict(np.load(dst / "certificate.npz"))
        arrays_edit(arrays, doc)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        (dst / "certificate.npz").write_bytes(buf.getvalue())
        if rehash:
            doc["files"]["certificate.npz"] = hashlib.sha256(buf.getvalue()).hexdigest()
    if doc_edit is not None:
        doc_edit(doc)
    if rehash:
        doc["sha256"] = digest(doc)
    (dst / "certificate.json").write_text(json.dumps(doc))
    return dst


def _box(folder):
    doc = json.loads((folder / "certificate.json").read_text())
    return Box(Claim(doc["inputs"]), doc["boxes"][0], dict(np.load(folder / "certificate.npz")), "box")


def test_the_checker_holds_on_the_provers_certificates(folder, monkeypatch):
    """The certificates made here check as holding (the dead zone), and so does the committed
    backlash margin over the period, whose adaptive theta (4.5) has its command bounds re-proven
    and whose counterexample replays with the backlash's memory."""
    v = sj.check_certificate(folder)
    assert v.holds and v.message.startswith("holds: ") and "1 box(es)" in v.message, v.message
    assert f"{int(np.load(folder / 'certificate.npz')['box0_kept'].sum())} kept cells" in v.message
    monkeypatch.setattr(layer, "PARALLEL_CELLS", 0)  # the cells in parts on every core, as for a large file
    assert sandwich_check.check(folder).message.split(" (")[0] == v.message.split(" (")[0]
    monkeypatch.undo()
    assert json.loads((ADAPTIVE / "certificate.json").read_text())["inputs"]["controller"]["theta_rule"] == "adaptive"
    v = sandwich_check.check(ADAPTIVE)
    assert v.holds and "the counterexample leaves the band" in v.message, v.message


@pytest.mark.slow  # fast twins: the test above (the backlash's equations through the committed adaptive file)
def test_the_checker_holds_on_a_backlash_certificate_with_a_constant_theta(tmp_path):
    sj.certify_layer(sj.paper_scenario("backlash", theta_rule="constant"), dt=1e-3, spread=1.0).save(tmp_path / "constant")
    v = sandwich_check.check(tmp_path / "constant")
    assert v.holds, v.message


def _commands_edited(tmp_path, name, f):
    """The committed adaptive backlash margin's file with its command bounds (4.5) edited by f."""
    if name == "v_down":
        return _edit(ADAPTIVE, tmp_path / name, arrays_edit=lambda arrays, doc: arrays.update(box0_v_down=f(arrays["box0_v_down"])))
    return _edit(ADAPTIVE, tmp_path / name, doc_edit=lambda doc: doc["boxes"][0].update(v_up=f(doc["boxes"][0]["v_up"])))


def test_a_down_command_bound_lowered_is_rejected_by_the_streak_lemma(tmp_path):
    """3% off every column's DOWN bound: some column's streaks (4.5) may command more."""
    v = sandwich_check.check(_commands_edited(tmp_path, "v_down", lambda a: 0.97 * a))
    assert not v.holds and re.search(r"column \d+'s DOWN command bound v_down = .* the streak lemma of \(4.5\) .*\(check 2\)", v.message), (
        v.message
    )


@pytest.mark.slow  # fast twins: the UP lemma on pieces below, the DOWN bound's edit above
def test_an_up_command_bound_below_the_layers_gains_is_rejected(tmp_path):
    """v_up 10% lower: below theta1 K_r of the kept UP cells. 1% lower still holds: the prover's
    v_up is the gains' sup over the whole region, the layer's are lower."""
    v = sandwich_check.check(_commands_edited(tmp_path, "v_up", lambda a: 0.9 * a))
    assert not v.holds and "the UP command's bound v_up" in v.message and "(check 2)" in v.message, v.message
    assert sandwich_check.check(_commands_edited(tmp_path, "v_up_1", lambda a: 0.99 * a)).holds


@pytest.mark.slow  # fast twin: the dead zone's file in one thread and on threads (test_the_checker_holds_on_the_provers_certificates)
def test_the_adaptive_check_is_the_same_in_one_thread(monkeypatch):
    """The committed adaptive file's 24,971 cells run on threads by default; in one thread the
    pieces of (4.5) are collected without joining parts, and the answer is the same."""
    threads = sandwich_check.check(ADAPTIVE).message.split(" (")[0]
    monkeypatch.setattr(layer, "PARALLEL_CELLS", 10**9)
    assert sandwich_check.check(ADAPTIVE).message.split(" (")[0] == threads


def _checker_streak(dt, pieces, drop, base, delta, n, width):
    return adaptive.down_bounds({"first": base, "delta": (delta, delta), "w0": 0.0}, pieces, n, width, dt, drop)


@pytest.mark.xdist_group("streak_cases")  # one process computes the definition's cases (tests/cases.py)
def test_the_checkers_streak_lemma_equals_its_definition(monkeypatch):
    """The checker's own DOWN bound per column (4.5) against the lemma's definition, streak length
    by streak length (tests/cases.py), on random pieces (the float32 allowance set to zero)."""
    monkeypatch.setattr(adaptive, "OBSERVER_ULPS", 0)
    assert streak_misses(_checker_streak) == 0


@pytest.mark.xdist_group("streak_cases")  # one process computes the definition's cases (tests/cases.py)
@pytest.mark.parametrize(
    "fn, old, new",
    [
        ("down_bounds", "math.floor(dn(dn(h * width) / reach))", "math.floor(dn(dn(2 * h * width) / reach))"),  # x1 moves half as far
        ("down_bounds", "up(gain_w + up(j * d_hi))", "up(gain + up(j * d_hi))"),  # the column's own gains only
        ("_longest", "fall <= drop], axis=1)", "fall <= 0.5 * drop], axis=1)"),  # s falls by half of what it can
    ],
)
def test_mutants_of_the_checkers_streak_lemma_disagree_with_its_definition(monkeypatch, fn, old, new):
    monkeypatch.setattr(adaptive, "OBSERVER_ULPS", 0)
    monkeypatch.setattr(adaptive, fn, mutant(getattr(adaptive, fn), old, new))
    assert streak_misses(_checker_streak, first=True) > 0


def test_the_float32_law_grows_each_down_streak_within_the_checkers_widening(monkeypatch):
    """The controller's own float32 law (4.5) on 512 random DOWN streaks of 400 samples, its gains
    drawn per sample (small ones too, where the observer sets the command): |v_m| >= |v_{m-1}| +
    d_lo and |v_j| <= max(first, theta2 K_l of the streak so far) + j d_hi, with the checker's
    widening of delta and first (``adaptive.growth``)."""
    sc = sj.paper_scenario("backlash")
    act, law = sc.actuator, sc.controller
    obs = adaptive.observer({k: (float(getattr(act, k).lo), float(getattr(act, k).hi)) for k in ("c_r", "c_l")})
    rng = np.random.default_rng(3)
    n, steps = 512, 400
    K = random_gains(rng, steps, n, 30.0)
    wlo = np.where(rng.random(n) < 0.5, np.float32(act.c_r.lo), rng.uniform(0.0, 0.2, n)).astype(np.float32)  # the start, or after a v >= 0
    mags = -law_runs(sc, K, wlo, np.full(n, act.c_r.hi), -1)[0]
    gains = np.maximum.accumulate(float(law.theta[1]) * K.astype(float) * (1 + GAIN_RTOL), axis=0)  # theta2 K_l of the streak so far
    within = lambda d_lo, d_hi, first: bool(
        np.all(mags[1:] >= mags[:-1] + d_lo) and np.all(mags <= np.maximum(first, gains) + np.arange(steps)[:, None] * d_hi)
    )
    assert within(*adaptive.growth(obs, float(mags.max())))
    assert (mags[1:] - mags[:-1]).min() < obs["delta"][0] + 1e-3  # the observer sets some commands: the growth is tight
    monkeypatch.setattr(adaptive, "OBSERVER_ULPS", 0)  # the real delta and first: the float32 law leaves them
    assert not within(*adaptive.growth(obs, float(mags.max())))


def test_the_up_bound_of_the_adaptive_law_needs_a_rising_s_where_the_drift_may_act():
    """(4.5) UP: with no item reaching the gains' top, the bound is that top; an item there whose
    s' may be <= 0 leaves the float32 drift of whi unbounded (inf); a slower rise, a larger bound."""
    obs = adaptive.observer({"c_r": (0.085, 0.115), "c_l": (-0.115, -0.085)})
    assert obs["w0"] == pytest.approx(0.23) and obs["first"] == pytest.approx(0.23) and obs["delta"][0] <= 0.06 <= obs["delta"][1]
    pieces = lambda rate, mag: {"gain": np.array([2.0, 1.0]), "mag": np.array(mag), "rate": np.array(rate), "s_hi": np.array([0.0, 0.0])}
    top = 2.0
    assert adaptive.up_bound(obs, 3e-5, pieces([-1.0, -1.0], [1.9, 1.0]), 0.37, 1e-3) == top
    assert adaptive.up_bound(obs, 3e-5, pieces([0.0, 5.0], [2.0, 1.0]), 0.37, 1e-3) == math.inf
    assert adaptive.up_bound(obs, 3e-5, pieces([1e-310, 5.0], [2.0, 1.0]), 0.37, 1e-3) == math.inf  # Ts r rounds to <= 0
    assert adaptive.up_bound(obs, 3e-5, pieces([1e-9, 5.0], [2.0, 1.0]), 0.37, 1e-3) == math.inf  # a run of 3.7e11 samples
    fast, slow = (adaptive.up_bound(obs, 3e-5, pieces([r, -1.0], [2.5, 1.0]), 0.37, 1e-3) for r in (5.0, 0.05))
    assert top < fast < slow < top * (1 + 7400 * 2.0**-22 * 1.01)  # 7,400 samples at most, each 2^-22 of drift


def test_the_file_holds_the_claims_inputs_and_only_a_certified_layer_certificate_has_one(made):
    folder, cert = made
    doc = json.loads((folder / "certificate.json").read_text())
    assert doc["format"] == "sandwich_jax layer certificate" and doc["version"] == 1
    assert doc["sha256"] == digest(doc)
    assert doc["files"]["certificate.npz"] == hashlib.sha256((folder / "certificate.npz").read_bytes()).hexdigest()
    inp = doc["inputs"]
    assert (
        inp["dt"] == 1e-3 and inp["spread"] == 1.0 and inp["band"] == pytest.approx((0.1 + 1.5) * 2 * 0.115, rel=1e-12)
    )  # eps^max of Section 5
    assert set(inp["sets"]) == set(sj.paper_scenario("deadzone").uncertain_params())
    assert "Proven for every parameter" in doc["claim"]
    one_step = dataclasses.replace(cert, cell_boxes={"proven": {}}, inputs={})  # what sj.certify returns
    with pytest.raises(ValueError, match="only a certify_layer certificate"):
        one_step.save(folder / "one_step")
    with pytest.raises(ValueError, match="an undecided certificate proves nothing"):
        dataclasses.replace(cert, status="undecided").save(folder / "undecided")


# Each broken file and what the checker must name. The edits keep the sha256s right (rehash), so
# the checks of the mathematics must catch them; the two hash rows edit without rehashing.
def _cell(box, which):
    x0 = box._x0_cells()
    pick = {"x0": x0 & box.kept, "image": box.kept & ~x0}[which]
    i, j = np.argwhere(pick)[len(np.argwhere(pick)) // 2]
    return int(i), int(j)


def _drop(which):
    def edit(a, doc, which=which):
        box = _BOX[0]
        i, j = _cell(box, which)
        a["box0_kept"][i, j] = False

    return edit


def _shift(a, doc):
    """The topmost kept cell of a column that holds no X0 cell above it, moved up by one."""
    box = _BOX[0]
    kept, x0 = box.kept, box._x0_cells()
    for i in range(kept.shape[0]):
        js = np.flatnonzero(kept[i])
        if len(js) and not x0[i, js[-1]] and js[-1] + 1 < kept.shape[1]:
            a["box0_kept"][i, js[-1]], a["box0_kept"][i, js[-1] + 1] = False, True
            return
    raise AssertionError("no column to shift")


def _set(path, f):
    def edit(doc):
        *head, last = path
        d = doc
        for k in head:
            d = d[k]
        d[last] = f(d[last])

    return edit


def _line(side, part, f):
    def edit(a, doc):
        k = a[f"box0_{side}_k"]
        cols = np.flatnonzero(np.isfinite(k) & (k > 0)) if part == "k" else np.flatnonzero(np.isfinite(k))
        a[f"box0_{side}_{part}"][cols] = f(a[f"box0_{side}_{part}"][cols], a)

    return edit


def _narrowed(name, by):
    """The design set of ``name`` narrowed by ``by`` on each side, consistently (nominal +- radius)."""

    def edit(doc):
        d = doc["inputs"]["design"][name]
        d["radius"] = [r - by for r in d["radius"]]
        d["lo"], d["hi"] = [x + by for x in d["lo"]], [x - by for x in d["hi"]]

    return edit


_BOX = []  # the valid certificate's Box, for the edits that pick cells
BROKEN = {
    "an X0 cell removed": (None, _drop("x0"), r"\(check 1\)"),
    "an image cell removed": (None, _drop("image"), r"\(check 4\)"),
    "an image cell shifted by one": (None, _shift, r"\(check [124]\)"),
    "every cell kept": (None, lambda a, doc: a["box0_kept"].fill(True), r"\(check [24]\)"),
    "the upper lines moved down": (None, _line("upper", "base", lambda v, a: v - 0.05), r"\(check 1\)"),
    "the lower lines moved up": (None, _line("lower", "base", lambda v, a: v + 0.05), r"\(check 1\)"),
    "the s edges narrowed": (None, lambda a, doc: a.__setitem__("box0_s_edges", a["box0_s_edges"] * 0.99), "does not hold X0"),
    "the x1 edges shifted": (
        None,
        lambda a, doc: a.__setitem__("box0_x1_edges", a["box0_x1_edges"] + 0.01),
        r"does not hold X0|\(check [1234]\)",
    ),
    "a box shrunk (a gap in P)": (_set(("boxes", 0, "hi", "a3"), lambda v: v - 1.0), None, r"\(check 5\)"),
    "the box removed": (_set(("boxes",), lambda v: []), None, "no box of P"),
    "a parameter set narrowed": (_set(("inputs", "sets", "a3", "hi"), lambda v: v - 1.0), None, "is not the design set scaled"),
    "a sensor set narrowed": (_set(("inputs", "sets", "b_r", "hi"), lambda v: [x - 0.01 for x in v]), None, "is not the design set scaled"),
    "the spread edited": (_set(("inputs", "spread"), lambda v: 1.1), None, "is not the design set scaled"),
    "the band narrowed": (_set(("inputs", "band"), lambda v: v * 0.95), None, r"is not eps\^max"),
    "the design's breakpoints narrowed": (_narrowed("b_r", 0.01), None, r"is not eps\^max"),
    "dt doubled": (_set(("inputs", "dt"), lambda v: 2 * v), None, r"\(check [234]\)"),
    "X0 shrunk": (_set(("inputs", "b1"), lambda v: 0.5 * v), None, "below the layer's eps"),
    "another plant": (_set(("inputs", "plant"), lambda v: "spring"), None, "cannot check: the plant 'spring'"),
    "another controller": (_set(("inputs", "controller", "name"), lambda v: "pd"), None, "cannot check: the controller 'pd'"),
    # a review's forgeries: values that would switch checks off
    "a line's base NaN": (None, _line("upper", "base", lambda v, a: v * np.nan), "has a base that is not a finite number"),
    "a line's anchor infinite": (None, _line("lower", "anchor", lambda v, a: np.full_like(v, np.inf)), "an anchor not below 1e6"),
    "the case tolerance NaN": (_set(("inputs", "model", "case_tol"), lambda v: float("nan")), None, "narrower than the measured"),
    "the case tolerance below -band": (_set(("inputs", "model", "case_tol"), lambda v: -1.0), None, "narrower than the measured"),
    "the gain tolerance 0": (_set(("inputs", "model", "gain_rtol"), lambda v: 0.0), None, "narrower than the measured"),
    "a design radius negative": (_set(("inputs", "design", "a3", "radius"), lambda v: -v), None, r"nominal \+- radius"),
    "a true slope <= 0": (_set(("boxes", 0, "lo", "mu_r"), lambda v: -0.1), None, r"a slope .* is not > 0"),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_certificate_is_rejected_naming_what_fails(folder, tmp_path, name):
    doc_edit, arrays_edit, expected = BROKEN[name]
    v = sandwich_check.check(_edit(folder, tmp_path / "broken", doc_edit, arrays_edit))
    assert not v.holds, name
    assert re.search(expected, v.message), (name, v.message)


# On this certificate the lines bind: without them the fixpoint would not close at spread 1.1.
# Each edit is a checker run of 5-10 s; the default suite runs one per side and one of the slope
BINDING = {
    "the lines removed": lambda a, doc: (a["box0_upper_k"].fill(np.inf), a["box0_lower_k"].fill(np.inf)),
    "the upper lines moved up": _line("upper", "base", lambda v, a: v + 0.08),
    "the lower lines turned round": _line("lower", "d", lambda v, a: -v),
}
BINDING_SLOW = {
    "the lower lines moved down": _line("lower", "base", lambda v, a: v - 0.08),
    "the upper lines flattened": _line("upper", "k", lambda v, a: 0 * v),
}


def _binding_edits_rejected(tmp_path, edits):
    """At spread 1.1 the barriers bind (at 1.0 the kept cells alone are closed)."""
    sj.certify_layer(sj.paper_scenario("deadzone"), dt=1e-3, spread=1.1).save(tmp_path / "tight")
    assert sandwich_check.check(tmp_path / "tight").holds
    for name, edit in edits.items():
        v = sandwich_check.check(_edit(tmp_path / "tight", tmp_path / name.replace(" ", "_"), None, edit))
        assert not v.holds and re.search(r"\(check [134]\)", v.message), (name, v.message)


def test_a_barrier_that_binds_moved_or_removed_is_rejected(tmp_path):
    _binding_edits_rejected(tmp_path, BINDING)


@pytest.mark.slow  # the fast twin above: the same certificate, one edit per side and one of the slope
def test_a_barrier_that_binds_moved_down_or_flattened_is_rejected(tmp_path):
    _binding_edits_rejected(tmp_path, BINDING_SLOW)


def test_an_image_entering_the_next_column_is_cut_by_its_line_over_that_part_only(folder):
    """Check 4's cut: a line of slope 5e-324 falling toward its column's right edge (as the prover
    writes a flat one) is exactly its base at that edge and beyond; over the part of an image left
    of the edge it may be one ulp above. The part in the next column gets the base, so a
    neighbour whose line is that same base holds it (the committed backlash bound at 1.3 has such
    columns); cut over the whole image, it would not."""
    box = _box(folder)
    e = box.e1
    for part, v in (("k", 5e-324), ("d", -1.0), ("base", 0.1)):
        box.lines[1][part][:2] = v
    box.lines[1]["anchor"][:2] = e[1], e[2]  # each column's right edge
    a, b = np.array([0.5 * (e[0] + e[1])]), np.array([e[1] + 0.25 * (e[2] - e[1])])  # the image straddles edge 1
    s_lo, s_hi = np.array([-1.0]), np.array([1.0])
    col0 = np.array([0])
    assert box.cut(col0, np.maximum(a, e[1]), b, s_lo, s_hi)[1][0] == 0.1  # the part in column 1: at most the base
    assert box.cut(col0, a, b, s_lo, s_hi)[1][0] > 0.1  # the whole image: one ulp above, beyond column 1's line
    assert box.line(1, np.array([1, 1]), np.array([e[1], e[2]]))[0].min() == 0.1  # column 1's line at its ends


def test_an_edit_without_a_new_hash_is_caught_by_the_hash(folder, tmp_path):
    v = sandwich_check.check(_edit(folder, tmp_path / "json", _set(("inputs", "eta"), lambda v: 2 * v), rehash=False))
    assert not v.holds and "certificate.json's sha256 does not match" in v.message
    v = sandwich_check.check(_edit(folder, tmp_path / "npz", None, _drop("image"), rehash=False))
    assert not v.holds and "certificate.npz's sha256" in v.message


def test_the_boxes_of_p_cover_it_and_a_missing_half_is_a_gap(folder, tmp_path):
    """P halved along a3 into two boxes with the same invariant (valid: each is inside P) holds;
    without one half, or with the halves pulled apart, P is not covered."""

    def halves(doc, gap=0.0, drop=False):
        box = doc["boxes"][0]
        mid = 0.5 * (box["lo"]["a3"] + box["hi"]["a3"])
        low = {**box, "hi": {**box["hi"], "a3": mid - gap}}
        high = {**box, "lo": {**box["lo"], "a3": mid}}
        doc["boxes"] = [low] if drop else [low, high]

    v = sandwich_check.check(_edit(folder, tmp_path / "two", halves))
    assert v.holds and "2 box(es)" in v.message, v.message
    for name, kw in (("one", {"drop": True}), ("apart", {"gap": 1e-9})):
        v = sandwich_check.check(_edit(folder, tmp_path / name, lambda d, kw=kw: halves(d, **kw)))
        assert not v.holds and "(check 5)" in v.message, v.message


@pytest.fixture(scope="module")
def bound(tmp_path_factory):
    """The proven bound of sj.failure_probability at spread 1.0 (every box certified: 0) and its file."""
    res = sj.failure_probability(sj.paper_scenario("deadzone"), 1.0)
    out = tmp_path_factory.mktemp("bound")
    res.save(out)
    return out, res


def test_a_probability_bound_is_checked_box_by_box_and_its_undecided_mass_recomputed(bound, tmp_path):
    """The bound's file (status "bound") holds: 0 where every box is certified. With P halved along
    a3 and its upper half undecided, the checker proves the certified half and recomputes the
    undecided half's mass (its share of the a3 set, exact); a bound stated below that mass, a
    missing half, or an undecided box in a layer certificate is rejected."""
    folder, res = bound
    assert res.upper == 0.0 and res.method == "proven: every box certified"
    v = sandwich_check.check(folder)
    assert v.holds and v.message.startswith("holds: P(some x0 fails) <= 0, the mass of the 0 undecided of 1 box(es)"), v.message
    lo, hi = (res.tiling["inputs"]["sets"]["a3"][k] for k in ("lo", "hi"))

    def halves(doc, upper=0.6, drop=False, status="bound"):
        box = doc["boxes"][0]
        mid = 0.5 * (box["lo"]["a3"] + box["hi"]["a3"])
        low, high = {**box, "hi": {**box["hi"], "a3": mid}}, {"lo": {**box["lo"], "a3": mid}, "hi": box["hi"], "status": "undecided"}
        doc["boxes"] = [low] if drop else [low, high]
        doc["status"], doc["upper"] = status, upper
        return (Fraction(hi) - Fraction(mid)) / (Fraction(hi) - Fraction(lo))  # the undecided share of P

    share = []
    v = sandwich_check.check(_edit(folder, tmp_path / "half", lambda d: share.append(halves(d))))
    assert v.holds and "the mass of the 1 undecided of 2 box(es)" in v.message, v.message
    stated = float(re.search(r"P\(some x0 fails\) <= ([0-9.e-]+),", v.message).group(1))
    assert abs(stated - float(share[0])) <= 1e-6 and 0.4 < stated < 0.6  # the message's 6 digits of the exact share
    for name, kw, words in (
        ("below", {"upper": 0.4}, "is below the undecided boxes' mass"),
        ("gap", {"drop": True}, r"\(check 5\)"),
        ("layer", {"status": "certified"}, "a box of P is not certified"),
    ):
        v = sandwich_check.check(_edit(folder, tmp_path / name, lambda d, kw=kw: halves(d, **kw)))
        assert not v.holds and re.search(words, v.message), (name, v.message)


def test_a_tiling_with_undecided_boxes_writes_a_bound_the_checker_proves(monkeypatch, tmp_path):
    """The prover's own tiling (real fixpoints, except a planted failure around one point of P,
    halved twice toward it) written as a bound: the checker re-proves the two certified boxes and
    finds the undecided box's mass, the tiling's own exact upper bound."""
    sc, real = sj.paper_scenario("deadzone"), R._one_box
    _, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.0, ()))
    hit = lo + 0.9 * (hi - lo)

    def one_box(sts, sets, region, b1, shape, refine, max_items, start=0):
        _, a, b = R._coordinates(sc, sets)
        if not np.all((a <= hit) & (hit <= b)):
            return real(sts, sets, region, b1, shape, refine, max_items, start)
        out = {"status": "undecided", "cells": 1, "lam1": 9.0, "lam2": 9.0, "reason": "planted", "v_bounds": (1.0, 2.0)}
        return out | {"diagnostic": {"_item": {}}, "cell_boxes": {"x1_edges": np.zeros(shape[0] + 1)}}

    monkeypatch.setattr(R, "_one_box", one_box)
    monkeypatch.setattr(R, "_split", lambda sts, sc, full, lo, hi, width, *a: (int(np.argmax((hi - lo) / width)), (0.0, 0.0)))
    tiling = R.uncertified_boxes(sc, dt=1e-3, spread=1.0, max_depth=2)
    assert [b["status"] for b in tiling["boxes"]].count("certified") == 2 and 0 < tiling["upper"] < 1
    upper = float(np.nextafter(float(tiling["upper"]), 1.0))
    write_bound(tiling, "a planted bound", upper, tmp_path)
    v = sandwich_check.check(tmp_path)
    assert v.holds and "the mass of the 1 undecided of 3 box(es)" in v.message, v.message
    stated = float(re.search(r"P\(some x0 fails\) <= ([0-9.e-]+),", v.message).group(1))
    assert abs(stated - float(tiling["upper"])) <= 1e-6 * float(tiling["upper"])
    # a certified box without its proof (a state saved by an older version): no file, one line that says why
    old = {**tiling, "boxes": [{k: v for k, v in b.items() if k != "invariant"} for b in tiling["boxes"]]}
    first = 1 + [b["status"] for b in tiling["boxes"]].index("certified")
    with pytest.raises(ValueError, match=rf"box\(es\) \[{first}, \d\] of 3 of P were certified without keeping their invariant"):
        write_bound(old, "a planted bound", upper, tmp_path / "old")
    assert not (tmp_path / "old").exists()


@pytest.mark.skipif(not MARGIN.exists(), reason="the committed dead-zone margin")
def test_a_margins_counterexample_replays_and_an_edited_one_is_rejected(folder, tmp_path):
    """The committed dead-zone margin's counterexample leaves the band in the checker's own
    replay at its recorded sample; moved out of P(upper), out of X0, or to the nominal plant
    (where it stays in the band), it is rejected."""
    margin = json.loads(MARGIN.read_text())

    def with_cex(name, f=None):
        dst = _edit(folder, tmp_path / name)
        m = json.loads(json.dumps(margin))
        if f:
            f(m if name in ("inside the certified set", "another dt") else m["counterexample"])
        (dst / "summary.json").write_text(json.dumps(m))
        return sandwich_check.check(dst)

    v = with_cex("cex")
    assert v.holds and f"leaves the band at sample {margin['counterexample']['sample']}" in v.message, v.message
    nominal = {k: float(np.ravel(u.nominal)[0]) for k, u in sj.paper_scenario("deadzone").uncertain_params().items()}
    rows = {
        "inside the certified set": (lambda m: m.__setitem__("upper", 0.9), "lies inside the certified spread"),
        "another dt": (lambda m: m["counterexample"].__setitem__("dt", 2e-3), "is not the certificate's"),
        "outside P": (lambda c: c["params"].__setitem__("a3", c["params"]["a3"] * 1.5), "lies outside its set"),
        "outside X0": (lambda c: c.__setitem__("x0", [0.0, 1.0]), "is not in X0"),
        "nominal": (
            lambda c: c["params"].update({k: nominal[k if k in nominal else k[:-1]] for k in c["params"]}),
            "does not leave the band",
        ),
    }
    for name, (f, words) in rows.items():
        v = with_cex(name, f)
        assert not v.holds and words in v.message and "(check 6)" in v.message, (name, v.message)
    # a kept cell of X0 dropped as well: the replay (check 6) runs first and names the counterexample;
    # a replay the checker cannot do (another knob) leaves the word to the cells (check 1)
    for name, edit, words in (
        ("outside P", rows["outside P"][0], "(check 6)"),
        ("knob", lambda m: m.__setitem__("knob", "rho"), "(check 1)"),
    ):
        dst = _edit(folder, tmp_path / f"both_{name.replace(' ', '_')}", None, _drop("x0"))
        m = json.loads(json.dumps(margin))
        edit(m if name == "knob" else m["counterexample"])
        (dst / "summary.json").write_text(json.dumps(m))
        v = sandwich_check.check(dst)
        assert v.message.startswith("fails: ") and words in v.message, (name, v.message)


def _run_blocked(*args):
    """experiments/check.py in a Python where jax and jaxlib cannot be imported."""
    code = (
        "import sys, runpy; sys.modules['jax'] = None; sys.modules['jaxlib'] = None; "
        f"sys.argv = ['check.py', *{list(map(str, args))!r}]; runpy.run_path({str(ROOT / 'experiments' / 'check.py')!r}, run_name='__main__')"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_the_script_runs_without_jax_and_bad_input_exits_2(folder, tmp_path):
    r = _run_blocked(folder)
    assert r.returncode == 0 and r.stdout.startswith("holds: "), r.stdout + r.stderr
    broken = _edit(folder, tmp_path / "b", _set(("inputs", "dt"), lambda v: 2 * v))
    r = _run_blocked(broken)
    assert r.returncode == 1 and r.stdout.startswith("fails: "), r.stdout + r.stderr
    (tmp_path / "trunc").mkdir()
    shutil.copy(folder / "certificate.npz", tmp_path / "trunc")
    (tmp_path / "trunc" / "certificate.json").write_text((folder / "certificate.json").read_text()[:500])
    (tmp_path / "short").mkdir()
    shutil.copy(folder / "certificate.json", tmp_path / "short")
    (tmp_path / "short" / "certificate.npz").write_bytes((folder / "certificate.npz").read_bytes()[:300])
    other = _edit(folder, tmp_path / "v2", _set(("version",), lambda v: 2))
    for path, words in (
        (tmp_path / "none", "is not a folder"),
        (tmp_path / "short" / "certificate.json", "is not a folder"),
        (tmp_path / "trunc", "is not JSON"),
        (tmp_path / "short", "cannot be read"),
        (other, "format version 2"),
    ):
        r = _run_blocked(path)
        assert r.returncode == 2 and words in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, (path, r.stderr)
    shutil.copytree(folder, tmp_path / "nonpz")
    (tmp_path / "nonpz" / "certificate.npz").unlink()
    r = _run_blocked(tmp_path / "nonpz")
    assert r.returncode == 2 and "certificate.npz is missing" in r.stderr


def test_the_checker_imports_no_code_of_sandwich_jax():
    """Every import of sandwich_check is the standard library, NumPy or its own modules."""
    import ast

    for path in (ROOT / "sandwich_check").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or "."]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            for name in names:
                top = name.split(".")[0]
                assert getattr(node, "level", 0) > 0 or top in sys.stdlib_module_names or top == "numpy", (path.name, name)


# ------------------------------------------------------------------ the checker's own arithmetic


def _floats(rng, n=4000):
    """Floats of every scale: normal, near powers of two, subnormal, zero, both signs."""
    v = np.concatenate(
        [
            rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n),
            2.0 ** rng.integers(-1074, 1023, n),
            [0.0, 5e-324, 2.2250738585072014e-308],
        ]
    )
    return v * rng.choice([-1.0, 1.0], len(v))


def test_directed_rounding_bounds_exact_results_even_when_flushed():
    """up/dn of a product or sum rounded to nearest bound the exact rational result; a result
    that reads 0 (an FPU that flushes subnormals) is bounded too: up(0) >= the smallest normal."""
    rng = np.random.default_rng(0)
    a, b = _floats(rng), _floats(rng)
    with np.errstate(over="ignore"):
        for op, exact in ((np.multiply, lambda x, y: x * y), (np.add, lambda x, y: x + y)):
            r = op(a, b)
            hi, lo = arith.up(r), arith.dn(r)
            for i in np.flatnonzero(np.isfinite(r)):
                e = exact(Fraction(a[i]), Fraction(b[i]))
                assert Fraction(lo[i]) <= e <= Fraction(hi[i]), (a[i], b[i])
    tiny = np.finfo(float).tiny
    assert arith.up(0.0) >= tiny and arith.dn(0.0) <= -tiny
    big = np.finfo(float).max  # a finite result that overflowed: bounded by the largest float, not past it
    assert arith.up(-np.inf) == -big and arith.dn(np.inf) == big and arith.up(np.inf) == np.inf and arith.dn(-np.inf) == -np.inf


@pytest.mark.parametrize("name", ["sin", "cos"])
def test_interval_sin_and_cos_enclose_outward_and_lie_inside_inward(name):
    """OUT contains the exact image of the interval (mpmath at the ends and every extremum in it);
    IN lies inside it."""
    rng = np.random.default_rng(1)
    lo = rng.uniform(-8, 8, 400)
    hi = lo + rng.choice([0.0, 1e-12, 1e-3, 0.5, 3.0, 7.0], 400)
    out = getattr(arith, name)((lo, hi), arith.OUT)
    inn = getattr(arith, name)((lo, hi), arith.IN)
    fn = getattr(mpmath, name)
    mpmath.mp.prec = 120
    phase = 0.5 if name == "sin" else 0.0
    for i in range(len(lo)):
        a, b = mpmath.mpf(lo[i]), mpmath.mpf(hi[i])
        vals = [fn(a), fn(b)]
        k0, k1 = math.ceil((lo[i] / math.pi - phase) - 1e-6), math.floor((hi[i] / math.pi - phase) + 1e-6)
        vals += [fn((phase + k) * mpmath.pi) for k in range(k0, k1 + 1) if a <= (phase + k) * mpmath.pi <= b]
        true_lo, true_hi = min(vals), max(vals)
        assert out[0][i] <= true_lo and true_hi <= out[1][i], (lo[i], hi[i])
        assert math.isnan(inn[0][i]) or (true_lo <= inn[0][i] <= inn[1][i] <= true_hi), (lo[i], hi[i])


def _robot_rate(x1, x2, p, u):
    """x2' of the Section 5 robot at points (Section 5: g = 1), written here from the paper."""
    return -p["a1"] * x2 + p["a2"] * x2**2 * np.cos(x1) - p["a3"] * np.sin(x1) + u


def _enclosures(box, n, seed):
    """``box.enclose`` on n random state boxes and held-input ranges near the robot's layer."""
    rng = np.random.default_rng(seed)
    mid = np.stack([rng.uniform(-3.6, 3.6, n), rng.uniform(-1.5, 1.5, n)])
    half = rng.uniform(0.0, 0.03, (2, n))
    u_mid, u_half = rng.uniform(-60.0, 60.0, n), rng.choice([0.0, 0.5, 3.0], n)
    lo, hi, u = tuple(mid - half), tuple(mid + half), (u_mid - u_half, u_mid + u_half)
    return (lo, hi, u), box.enclose(lo, hi, u)


def test_the_checkers_one_period_enclosure_holds_rk4_trajectories_and_a_found_r_stays(monkeypatch):
    """R of the checker's ``Box.enclose`` (X + [0, Ts] F(R) inside R): every RK4 trajectory (64
    substeps) from a corner or a random point of X, with parameters at random in the box of P and a
    held input in U, stays in R over the period wherever R is found. Each round evaluates only the
    items still without R: that gives bit for bit the R of every round on every item, the
    definition (a found R stays). A mutant without the motion of x2 (F_2 = 0) is caught."""
    box = _box(ROOT / "results" / "margin" / "deadzone_dt")
    dt = box.claim.dt
    (lo, hi, u), ((r_lo, r_hi), found) = _enclosures(box, 300, 0)
    assert found.mean() > 0.9

    def escapes(r_lo, r_hi, found, seed):
        rng = np.random.default_rng(seed)
        rows = np.repeat(np.flatnonzero(found), 6)
        t = lambda: np.where(rng.random(len(rows)) < 0.5, rng.integers(0, 2, len(rows)), rng.random(len(rows)))  # a corner's end or any
        pick = lambda a, b, k: a[k][rows] + t() * (b[k][rows] - a[k][rows])
        x1, x2 = pick(lo, hi, 0), pick(lo, hi, 1)
        p = {k: rng.uniform(*box.p[k], len(rows)) for k in box.p}
        v = rng.uniform(u[0][rows], u[1][rows])
        f = lambda a, b: (b, _robot_rate(a, b, p, v))
        h, out = dt / 64, np.zeros(len(rows), bool)
        for _ in range(64):
            k1 = f(x1, x2)
            k2 = f(x1 + h / 2 * k1[0], x2 + h / 2 * k1[1])
            k3 = f(x1 + h / 2 * k2[0], x2 + h / 2 * k2[1])
            k4 = f(x1 + h * k3[0], x2 + h * k3[1])
            x1 = x1 + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            x2 = x2 + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            for i, x in enumerate((x1, x2)):
                out |= (x < r_lo[i][rows] - 1e-12) | (x > r_hi[i][rows] + 1e-12)
        return int(out.sum())

    assert escapes(r_lo, r_hi, found, 1) == 0
    # the definition: every round on every item, a found R kept as it was found
    image = lambda r: tuple(
        zip(
            *(
                (arith.dn(lo[i] + arith.dn(dt * np.minimum(f[0], 0.0))), arith.up(hi[i] + arith.up(dt * np.maximum(f[1], 0.0))))
                for i, f in ((0, (r[0][1], r[1][1])), (1, box.x2_rate((r[0][0], r[1][0]), (r[0][1], r[1][1]), u)))
            )
        )
    )
    widen = lambda a, b: (
        tuple(x - (0.1 * (y - x) + 1e-12 * (1.0 + abs(x) + abs(y))) for x, y in zip(a, b)),
        tuple(y + (0.1 * (y - x) + 1e-12 * (1.0 + abs(x) + abs(y))) for x, y in zip(a, b)),
    )
    r = widen(*image((lo, hi)))
    best, done = r, np.zeros(len(lo[0]), bool)
    for _ in range(layer.ROUNDS):
        n = image(r)
        inside = np.all([(n[0][i] >= r[0][i]) & (n[1][i] <= r[1][i]) for i in (0, 1)], axis=0) & ~done
        best = tuple(tuple(np.where(inside, n[e][i], best[e][i]) for i in (0, 1)) for e in (0, 1))
        done |= inside
        g = widen(tuple(np.minimum(n[0][i], r[0][i]) for i in (0, 1)), tuple(np.maximum(n[1][i], r[1][i]) for i in (0, 1)))
        r = tuple(tuple(np.where(done, r[e][i], g[e][i]) for i in (0, 1)) for e in (0, 1))
    assert np.array_equal(done, found)
    for e, mine in ((0, r_lo), (1, r_hi)):
        for i in (0, 1):
            assert np.array_equal(best[e][i][done], mine[i][done])
    monkeypatch.setattr(Box, "x2_rate", lambda self, x1, x2, u: (np.zeros_like(x1[0]), np.zeros_like(x1[0])))
    _, ((m_lo, m_hi), m_found) = _enclosures(box, 300, 0)
    assert escapes(m_lo, m_hi, m_found, 1) > 0


COMMITTED = sorted((ROOT / "results").glob("margin/*/certificate.json")) + sorted(
    (ROOT / "results").glob("probability/*/bound_*/certificate.json")
)
COMMITTED_IDS = [f"{p.parent.parent.name}/{p.parent.name}" for p in COMMITTED]


@pytest.mark.parametrize("path", COMMITTED, ids=COMMITTED_IDS)
def test_the_committed_certificate_files_are_whole_and_their_boxes_cover_p(path):
    """Every committed certificate file (margins and probability bounds): its hashes match, its
    boxes cover P (check 5 alone, fast); the full checks are the slow test below."""
    doc = json.loads(path.read_text())
    assert doc["sha256"] == digest(doc)
    assert doc["files"]["certificate.npz"] == hashlib.sha256((path.parent / "certificate.npz").read_bytes()).hexdigest()
    sets = sandwich_check._flat(doc["inputs"]["sets"])
    lo, hi = {n: v[0] for n, v in sets.items()}, {n: v[1] for n, v in sets.items()}
    assert sandwich_check._covers(doc["boxes"], lo, hi, list(sets))
    if len(doc["boxes"]) > 1:  # without its largest box P is not covered
        biggest = max(range(len(doc["boxes"])), key=lambda i: math.prod(doc["boxes"][i]["hi"][n] - doc["boxes"][i]["lo"][n] for n in sets))
        assert not sandwich_check._covers(doc["boxes"][:biggest] + doc["boxes"][biggest + 1 :], lo, hi, list(sets))


@pytest.mark.slow
@pytest.mark.parametrize("path", COMMITTED, ids=COMMITTED_IDS)
def test_the_committed_certificates_check_in_full(path):
    """Every committed margin and probability bound (the backlash's bound at 1.3: 8 min). The fast
    twins: test_the_checker_holds_on_the_provers_certificates (the same checks on certificates
    made in the test and on the committed backlash margin over dt) and the probability bound's
    test above."""
    v = sandwich_check.check(path.parent)
    assert v.holds and ("the counterexample leaves the band" in v.message or "P(some x0 fails) <=" in v.message), v.message


@pytest.mark.slow
def test_the_checker_agrees_with_the_prover_on_random_settings(tmp_path):
    """Random spreads and periods, both actuators with a constant theta: every certificate the
    prover certifies, the checker holds (0 disagreements). Fast twin: the dead zone and the
    constant-theta backlash at spread 1 in test_the_checker_holds_on_the_provers_certificates."""
    rng = np.random.default_rng(7)
    done = 0
    for i in range(6):
        act = ("deadzone", "backlash")[i % 2]
        spread, dt = float(rng.uniform(0.8, 1.2)), float(rng.choice([5e-4, 1e-3, 1.5e-3]))
        cert = sj.certify_layer(
            sj.paper_scenario(act, theta_rule="constant") if act == "backlash" else sj.paper_scenario(act), dt=dt, spread=spread
        )
        if cert.status != "certified":
            continue
        cert.save(tmp_path / str(i))
        v = sandwich_check.check(tmp_path / str(i))
        assert v.holds, (act, spread, dt, v.message)
        done += 1
    assert done >= 3


# ------------------------------------------------------------------ a user's plant: h and g as jaxpr text


def _user_plant(name="arm_with_gain", **kw):
    """The Section 5 robot with tanh friction and an uncertain, state-dependent gain g = b (1 + 0.1 cos^2 x1)."""
    params = {**dict(sj.paper_scenario("deadzone").plant.params), "b": sj.Uncertain(1.0, 0.1)}
    h = lambda x, p: -p["a1"] * x[1] + p["a2"] * np.tanh(1.0) * jnp.tanh(x[1]) * jnp.cos(x[0]) - p["a3"] * jnp.sin(x[0])
    return sj.Plant(2, h, lambda x, p: p["b"] * (1.0 + 0.1 * jnp.cos(x[0]) ** 2), params, name=name, **kw)


@pytest.fixture(scope="module")
def user_made(tmp_path_factory):
    sc = sj.make_scenario(_user_plant(), sj.DeadZone.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
    cert = sj.certify_layer(sc, dt=1e-3)
    assert cert.status == "certified"
    out = tmp_path_factory.mktemp("user_plant")
    cert.save(out)
    return out


def _equation_edit(key, old, new):
    def edit(doc):
        eq = doc["inputs"]["equations"][key]
        assert old in eq["jaxpr"]
        eq["jaxpr"] = eq["jaxpr"].replace(old, new)

    return edit


def test_a_users_plant_is_checked_from_the_jaxpr_text_of_its_h_and_g(user_made, tmp_path):
    """The file of a user's plant carries h and g as jaxpr text, and the checker re-derives the
    invariant from them: it holds. The same file with sin(x1) in h edited to cos(x1) (hashes
    recomputed) is another plant, and its invariant fails; a primitive the checker has no rule
    for, or a hand-written bound, is "cannot check"."""
    doc = json.loads((user_made / "certificate.json").read_text())
    eq = doc["inputs"]["equations"]
    assert eq["params"] == ["a1", "a2", "a3", "b"] and " tanh " in eq["h"]["jaxpr"] and " cos " in eq["g"]["jaxpr"]
    v = sandwich_check.check(user_made)
    assert v.holds, v.message
    import jax

    plant, mine = sandwich_check.model.Plant(doc["inputs"]), _user_plant()  # x2' at a point, for the replay
    p, x, u = {"a1": 1.1, "a2": 3.4, "a3": 33.0, "b": 0.95}, np.array([0.3, -0.7]), 2.5
    with jax.enable_x64(True):
        want = float(mine.h(jnp.asarray(x), p) + mine.g(jnp.asarray(x), p) * u)
    assert plant.x2_rate(x, p, u) == pytest.approx(want, rel=1e-12)
    edits = {
        "sin edited to cos": (_equation_edit("h", " sin ", " cos "), r"^fails: .*\(check [1234]\)"),
        "g doubled": (_equation_edit("g", "add 1.0:f64[]", "add 2.0:f64[]"), r"^fails: .*\(check [1234]\)"),
        "a primitive without a rule": (_equation_edit("h", " tanh ", " erf_inv "), r"^cannot check: .*erf_inv: this checker has no rule"),
        "text it cannot read": (_equation_edit("g", "let", "lett"), r"^cannot check: the plant's equations are not jaxpr text"),
        "a hand-written bound": (
            _set(("inputs", "equations"), lambda v: {"bound": "hand-written"}),
            r"^cannot check: .*hand-written bound",
        ),
    }
    for name, (edit, expected) in edits.items():
        v = sandwich_check.check(_edit(user_made, tmp_path / name.replace(" ", "_"), edit))
        assert not v.holds and re.search(expected, v.message), (name, v.message)


@pytest.mark.slow  # fast twin: test_a_users_plant_is_checked_from_the_jaxpr_text_of_its_h_and_g (the dead zone at spread 1)
def test_the_checker_agrees_with_the_prover_on_a_users_plant(tmp_path):
    """The user's plant with both actuators (the backlash's adaptive theta) at two spreads and
    periods: every certificate the prover certifies, the checker holds."""
    done = 0
    for act, (spread, dt) in itertools.product((sj.DeadZone, sj.Backlash), ((1.0, 1e-3), (1.1, 5e-4))):
        sc = sj.make_scenario(_user_plant(), act.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
        cert = sj.certify_layer(sc, dt=dt, spread=spread)
        if cert.status != "certified":
            continue
        folder = tmp_path / f"{act.__name__}_{spread}"
        cert.save(folder)
        v = sandwich_check.check(folder)
        assert v.holds, (act.__name__, spread, dt, v.message)
        done += 1
    assert done >= 3


def test_only_the_section_5_robots_own_functions_go_without_equations():
    """The robot's file names it (the checker has its equations); any other plant carries its own,
    even one that calls itself "robot_arm", and a hand-written bound is written as such."""
    from sandwich_jax._certfile import equations

    assert equations(sj.paper_scenario("deadzone").plant) is None
    assert equations(_user_plant(name="robot_arm"))["params"] == ["a1", "a2", "a3", "b"]
    assert equations(_user_plant(bound=lambda lo, hi, p_lo, p_hi: (50.0, 0.8, 1.3))) == {"bound": "hand-written"}


def _program(fn, n_params):
    import jax

    with jax.enable_x64(True):
        closed = jax.make_jaxpr(fn)(jnp.zeros(2), jnp.zeros(n_params))
    return sandwich_check.equations.Program(str(closed), [np.asarray(c, float) for c in closed.consts])


PROGRAMS = {  # (jnp form, NumPy form of the same function of x (2,) and pv (2,))
    "powers and quotients": (
        lambda x, pv: pv[0] * x[0] ** 3 - x[1] ** 2 / (1.5 + x[0] ** 2) + x[1] ** -2 + jnp.abs(x[0] - pv[1]),
        lambda x, pv: pv[0] * x[0] ** 3 - x[1] ** 2 / (1.5 + x[0] ** 2) + x[1] ** -2.0 + np.abs(x[0] - pv[1]),
    ),
    "transcendental": (
        lambda x, pv: (
            jnp.exp(-pv[0] * x[1] ** 2) * jnp.sin(x[0]) + jnp.log(2.0 + jnp.cos(x[1])) - jnp.tanh(pv[1] * x[0]) + jnp.sqrt(x[0] ** 2 + 1)
        ),
        lambda x, pv: (
            np.exp(-pv[0] * x[1] ** 2) * np.sin(x[0]) + np.log(2.0 + np.cos(x[1])) - np.tanh(pv[1] * x[0]) + np.sqrt(x[0] ** 2 + 1)
        ),
    ),
    "where, clip and constants": (
        lambda x, pv: (
            jnp.where(x[1] > 0, 1.0, -0.5) * jnp.clip(x[0], -1.0, 1.0) + jnp.maximum(pv[0], x[1]) + jnp.asarray([0.3, 0.7])[1] * x[0]
        ),
        lambda x, pv: np.where(x[1] > 0, 1.0, -0.5) * np.clip(x[0], -1.0, 1.0) + np.maximum(pv[0], x[1]) + 0.7 * x[0],
    ),
}


@pytest.mark.parametrize("name", sorted(PROGRAMS))
def test_the_checkers_jaxpr_reader_encloses_the_function_and_evaluates_it_at_points(name):
    """On random boxes: every float64 value of the function at points of the box lies in the OUT
    interval, the IN interval lies inside the OUT one, and a degenerate box or a point gives the
    function's value."""
    fn, ref = PROGRAMS[name]
    prog = _program(fn, 2)
    rng = np.random.default_rng(1)
    for _ in range(40):
        c, w = rng.uniform(-2, 2, (1, 2)), rng.uniform(0, 1, (1, 2)) * rng.choice([1e-9, 0.1, 1.0])
        pv = rng.uniform(0.5, 1.5, 2)
        x = (c - w, c + w)
        out = prog.interval(x, (pv, pv), arith.OUT)
        inn = prog.interval(x, (pv, pv), arith.IN)
        pts = c + w * rng.uniform(-1, 1, (200, 2))
        vals = np.array([ref(p, pv) for p in pts])
        finite = np.isfinite(vals)
        assert np.all(out[0] <= vals[finite]) and np.all(vals[finite] <= out[1]), (name, c, w)
        assert np.isnan(inn[0]).all() or (out[0] <= inn[0] <= inn[1] <= out[1]), (name, c, w)
        assert prog.point(c[0], pv) == pytest.approx(ref(c[0], pv), rel=1e-12, abs=1e-12)
