"""Soundness of the certificates and the margin (docs/design.md sections 8 and 11): the law's own
commands against the proven pieces, planted bugs that must be caught, the float32 controller
against the widening of its gains, the layer certificate against closed-loop runs, and the
falsifier's counterexamples against the independent NumPy reference of the closed loop.
"""

import concurrent.futures
import dataclasses
import functools
import json
import os
import pickle
import subprocess
import sys
import threading
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import law_runs, mutant, random_gains, streak_misses
from reference import simulate_reference

import sandwich_jax as sj
from sandwich_jax import _certify as C, _margin as M, _period as Pd, _reach as R
from sandwich_jax._interval import round_down as _rdn, round_up as _rup
from sandwich_jax._laws import law_gains, law_v, measured_box
from sandwich_jax._measurement import sliding_bounds
from sandwich_jax.knobs import KNOBS

DT = 2e-3  # a coarse period keeps the certificates of this file fast (both still certify)


def _dz_certificate():
    return sj.certify(sj.paper_scenario("deadzone"), dt=DT)


@pytest.fixture(scope="module")
def deadzone_cert():
    return _dz_certificate()


def _law_commands(sc, y):
    """The controller's own float32 law at measurements y (m, 2): (case, |v|)."""

    def one(yy):
        box = measured_box(sc, yy)
        s_min, s_max, _, _ = sliding_bounds(*box, sc.c)
        v, _ = law_v(s_min, s_max, law_gains(box, sc, sc.controller), (), sc, sc.controller)
        return v, s_min, s_max

    v, s_min, s_max = map(np.asarray, jax.jit(jax.vmap(one))(jnp.asarray(y, jnp.float32)))
    case = np.where(s_max < 0, 1, np.where(s_min > 0, -1, 0))
    return case, np.abs(v).astype(float)


def _uncovered(cert, y, case, mag) -> np.ndarray:
    """Which (y, case, |v|) lie in no proven piece of a proven cell of the same case and sign class.
    The pieces are sorted by their lower y1, so each probe looks only at those whose y1 range can
    hold its y1 (lower end within the widest piece below it)."""
    cells = cert.cell_boxes["proven"]
    cls = np.sign(y).astype(np.int8)
    order = np.argsort(cells["ylo"][:, 0], kind="stable")
    lo1 = cells["ylo"][order, 0]
    reach = np.max(cells["yhi"][:, 0] - cells["ylo"][:, 0])
    first = np.searchsorted(lo1, y[:, 0] - reach, "left")
    last = np.searchsorted(lo1, y[:, 0], "right")
    out = np.ones(len(y), bool)
    for j in range(len(y)):
        c = order[first[j] : last[j]]
        inside = (
            np.all(cells["cls"][c] == cls[j], axis=1)
            & np.all((cells["ylo"][c] <= y[j]) & (y[j] <= cells["yhi"][c]), axis=1)
            & (cells["case"][c] == case[j])
            & (cells["v_lo"][c] <= mag[j])
            & (mag[j] <= cells["v_hi"][c])
        )
        out[j] = not inside.any()
    return out


def _probe_measurements(sc, cert, rng, m):
    """Real measurements (float64) of random states of the region (random true breakpoints) and
    corners of the proven cells, with the case and |v| the float32 controller commands at their
    float32 roundings; only the samples where the law commands v != 0."""
    lo, hi = cert.region
    if np.isfinite(cert.region_s):  # the parallelogram
        x1 = rng.uniform(lo[0], hi[0], m)
        s = rng.uniform(-cert.region_s, cert.region_s, m)
        x = np.stack([x1, (s - sc.c[0] * x1) / sc.c[1]], 1)
    else:  # a user box
        x = rng.uniform(lo, hi, (m, 2))
    br = np.asarray(sc.sensors.b_r.nominal) + np.asarray(sc.sensors.b_r.radius) * rng.uniform(-1, 1, (m, 2))
    bl = np.asarray(sc.sensors.b_l.nominal) + np.asarray(sc.sensors.b_l.radius) * rng.uniform(-1, 1, (m, 2))
    m_r, m_l = np.asarray(sc.sensors.m_r), np.asarray(sc.sensors.m_l)
    y_states = np.where(x >= br, m_r * (x - br), np.where(x <= -bl, m_l * (x + bl), 0.0))  # (2.2)
    cells = cert.cell_boxes["proven"]
    pick = rng.integers(0, len(cells["case"]), m)
    corner = np.where(rng.random((m, 2)) < 0.5, cells["ylo"][pick], cells["yhi"][pick])
    y = np.concatenate([y_states, corner])
    case, mag = _law_commands(sc, y.astype(np.float32))
    active = case != 0
    return y[active], case[active], mag[active]


def test_every_command_the_law_applies_lies_in_a_proven_piece(deadzone_cert):
    sc = sj.paper_scenario("deadzone")
    assert deadzone_cert.status == "certified", deadzone_cert.reason
    y, case, mag = _probe_measurements(sc, deadzone_cert, np.random.default_rng(0), 3000)
    assert len(y) > 1000
    miss = _uncovered(deadzone_cert, y, case, mag)
    assert not miss.any(), (y[miss][:3], case[miss][:3], mag[miss][:3])


def test_mutant_fractional_pieces_leave_commands_no_proven_piece_covers(monkeypatch):
    """The audit's bug, planted again: the pieces re-mapped as fractions of each child's own
    command range. The certificate still says "certified"; the coverage check must catch it."""
    monkeypatch.setattr(C, "FULL_PIECE", (0.0, 1.0))
    monkeypatch.setattr(C, "carried_piece", lambda items, a, b: (items["v_a"], items["v_b"]))
    monkeypatch.setattr(
        Pd, "piece_ends", lambda lo, hi, t0, t1: (jnp.where(t0 <= 0, lo, lo + t0 * (hi - lo)), jnp.where(t1 >= 1, hi, lo + t1 * (hi - lo)))
    )

    def cut(a, b, n):  # fractions of [t0, t1] of the parent's piece
        rep = np.repeat(np.arange(len(n)), n)
        k = np.concatenate([np.arange(q) for q in n])
        return rep, a[rep] + (b[rep] - a[rep]) * k / n[rep], a[rep] + (b[rep] - a[rep]) * (k + 1) / n[rep]

    monkeypatch.setattr(C, "cut_pieces", cut)
    monkeypatch.setattr(C, "_batch_kernel", C._batch_kernel.__wrapped__)  # recompile with the mutant
    sc = sj.paper_scenario("deadzone")
    cert = _dz_certificate()
    y, case, mag = _probe_measurements(sc, cert, np.random.default_rng(0), 6000)
    assert cert.status == "certified"  # the bug is silent ...
    assert _uncovered(cert, y, case, mag).any()  # ... and the coverage check finds the commands it left out


def test_float32_gains_stay_within_the_certificates_widening():
    """The controller computes its gains in float32; the certificate widens the float64 gains by
    GAIN_RTOL. Measured worst case (near x1 = +-pi): 1.5e-5."""
    rng = np.random.default_rng(1)
    m = 200_000
    x1 = np.concatenate([rng.uniform(-4.2, 4.2, m // 2), np.pi * rng.choice([-1, 1], m // 2) + rng.normal(0, 0.1, m // 2)])
    x = np.stack([x1, rng.uniform(-0.7, 0.7, m)], 1)  # the layer grid reaches |x1| = 4.14
    for act in ("deadzone", "backlash"):
        sc = sj.paper_scenario(act)
        y = np.asarray(sj.maths.dead_zone(jnp.asarray(x, jnp.float32), 1.0, 0.7, 0.1, 0.1))
        gains = jax.jit(jax.vmap(lambda yy, sc=sc: law_gains(measured_box(sc, yy), sc, sc.controller)))
        g32 = gains(jnp.asarray(y))
        with jax.enable_x64(True):
            g64 = jax.jit(jax.vmap(lambda yy, sc=sc: law_gains(measured_box(sc, yy), sc, sc.controller)))(jnp.asarray(y, jnp.float64))
            for k in ("K_r", "K_l"):
                a, b = np.asarray(getattr(g32, k), float), np.asarray(getattr(g64, k))
                rel = np.abs(a - b) / b
                assert rel.max() <= Pd.GAIN_RTOL, (act, k, rel.max())
                assert rel.max() > Pd.GAIN_RTOL / 20  # the probe reaches the hard cases near +-pi


@pytest.mark.slow  # fast twin: test_certify's printed gain at dt = 0, undecided with a diagnostic point
def test_printed_gain_does_not_certify_the_sampled_loop():
    """Negative control: the printed (4.4b) gain, theta 1.1, Ts 1e-3 (its DOWN lemma is false near
    x1 = -pi, docs/design.md section 8)."""
    cert = sj.certify(sj.paper_scenario("backlash", gain="as_printed"), dt=1e-3, max_cells=300_000)
    assert cert.status == "undecided"
    assert cert.lam1 == np.inf


def test_a_start_in_a_corner_of_the_regions_box_leaves_the_box(deadzone_cert):
    """The region is the parallelogram |x1| <= B1, |s| <= S, not its bounding box: from the box's
    corner (B1, x2_max), where s = 2 c1 B1 + S > S, the loop carries x1 past B1."""
    sc = sj.paper_scenario("deadzone")
    assert deadzone_cert.summary()["region_shape"].startswith("parallelogram")
    lo, hi = deadzone_cert.region
    nominal = {k: np.array([u.nominal]) for k, u in sc.uncertain_params().items()}
    m = sj.maths.simulate_draws(sc, sj.SimConfig(t_final=2.0, dt=1e-3), nominal, np.array([[hi[0], hi[1]]]))
    assert m.x_max[0, 0] > hi[0]


def test_coverage_holds_when_the_first_cells_are_wider_than_the_sensors_accuracy():
    """First cells of 0.05, wider than 2 m rho_b = 0.021, so their inner boxes are empty: the
    children of such a cell must start from every |v| again (an audit's finding)."""
    sc = sj.paper_scenario("deadzone")
    cert = sj.certify(sc, dt=DT, cell_width=0.05, region=([-1.2, -0.5], [1.2, 0.5]))
    assert cert.status == "certified", cert.reason
    y, case, mag = _probe_measurements(sc, cert, np.random.default_rng(5), 3000)
    assert not _uncovered(cert, y, case, mag).any()


# ------------------------------------------------------------------ the layer certificate (reachable set)


@pytest.fixture(scope="module")
def layer_cert():
    return sj.certify_layer(sj.paper_scenario("deadzone"), dt=1e-3, refine=0)


def _layer_draws(sc, spread, n, seed):
    falsifier = M._Falsifier("layer", seed, 256, 3.0)
    pt = M.point(sc, "spread", spread, 1e-3, None)
    sets = sc.uncertain_params()
    nom, rad = M.flat_nominal_radius(sets)
    rng = np.random.default_rng(seed)
    z = np.where(rng.random((n, len(nom))) < 0.5, rng.choice([-1.0, 1.0], (n, len(nom))), rng.uniform(-1, 1, (n, len(nom))))
    flat = nom + pt.scale() * rad * z
    x0 = falsifier.initial(pt, flat, rng)
    keep = np.all(np.isfinite(x0), axis=1)
    return flat[keep], x0[keep], falsifier


@pytest.mark.slow  # fast twin: test_every_sample_after_entering_lies_in_a_visited_cell_where_s_rises (runs from the layer, sample by sample, in float64)
def test_runs_from_the_layer_stay_inside_the_layer_certificates_bound(layer_cert):
    sc = sj.paper_scenario("deadzone")
    assert layer_cert.status == "certified", layer_cert.reason
    assert layer_cert.lam1 <= layer_cert.eps1_max and layer_cert.lam2 <= layer_cert.eps2_max
    flat, x0, falsifier = _layer_draws(sc, 1.0, 512, 2)
    cfg = falsifier.config(1e-3)
    m = sj.maths.simulate_draws(sc, cfg, M.structure(sc.uncertain_params(), flat), x0)
    arrays = M.per_draw_arrays(m, cfg.n_steps, cfg.dt)
    assert arrays["reached"].all() and not arrays["nonfinite"].any()
    tol = 1e-4  # float32 simulation against the real loop
    assert np.all(arrays["width_upper"] <= layer_cert.lam1 + tol)
    assert np.all(arrays["width_lower"] <= layer_cert.lam2 + tol)
    # the fixpoint holds every sampled state: each run's largest |x1| lies in the visited columns
    reach = layer_cert.cell_boxes["reach"]
    e1 = layer_cert.cell_boxes["x1_edges"]
    cols = np.flatnonzero(reach.any(axis=1))
    assert np.all(arrays["x_max"][:, 0] <= max(abs(e1[cols[0]]), abs(e1[cols[-1] + 1])))


def _outside_visited(cert, sc, spread, n, seed, seconds=4.0):
    """Samples, after entering the layer, of float64 reference runs from the layer (vertices and
    uniform parameters of the scaled sets) that lie in no visited cell of the layer fixpoint."""
    flat, x0, _ = _layer_draws(sc, spread, n, seed)
    return _samples_outside(cert.cell_boxes, sc, flat, x0, 1e-3, seconds)


def _samples_outside(grid: dict, sc, flat, x0, dt, seconds):
    """Samples, after entering the layer, of float64 reference runs at the parameters ``flat``
    from ``x0`` that lie in no visited cell of a fixpoint's grid (``reach``, ``x1_edges``,
    ``s_edges``)."""
    params = {k: flat[:, j] for j, k in enumerate(M.flat_names(sc.uncertain_params()))}
    reach, e1, es = (grid[k] for k in ("reach", "x1_edges", "s_edges"))
    tol = 1e-9  # a sample on a cell's edge is in both cells
    misses = []

    def check(x1, x2, reached, v):
        s = sc.c[0] * x1 + sc.c[1] * x2
        i0 = np.clip(np.searchsorted(e1, x1 - tol) - 1, 0, len(e1) - 2)
        i1 = np.clip(np.searchsorted(e1, x1 + tol) - 1, 0, len(e1) - 2)
        j0 = np.clip(np.searchsorted(es, s - tol) - 1, 0, len(es) - 2)
        j1 = np.clip(np.searchsorted(es, s + tol) - 1, 0, len(es) - 2)
        inside = reach[i0, j0] | reach[i0, j1] | reach[i1, j0] | reach[i1, j1]
        inside &= (np.abs(x1) <= e1[-1] + tol) & (np.abs(s) <= es[-1] + tol)
        misses.extend(zip(x1[reached & ~inside], s[reached & ~inside]))

    simulate_reference(sc, params, seconds, dt, substeps=4, x0=x0, on_sample=check)
    return misses


def _barrier_violations(seed: int, cases: int = 300) -> tuple[int, int]:
    """The barrier lemma by sampling: random columns (per cell, bounds of s' and x2 over the
    period of either sign), a barrier from ``_reach._barrier`` on a random side, then random and
    extreme samples of the column on the barrier's side and successors s + Ts s', x1 + Ts x2 with
    s' and x2 anywhere in their cell's bounds. Returns (barriers found, successors across)."""
    rng = np.random.default_rng(seed)
    dt, es, e1 = 1e-3, np.linspace(-0.4, 0.4, 25), (-1.0, -0.95)
    found = crossed = 0
    for _ in range(cases):
        n = len(es) - 1
        S = np.sort(rng.normal(0, 1, (2, n)), axis=0) * rng.choice([0.1, 1.0, 10.0])
        r2 = np.sort(rng.normal(rng.choice([-0.5, 0.5]), 0.3, (2, n)), axis=0)
        col = {"S_lo": S[0], "S_hi": S[1], "r2_lo": r2[0], "r2_hi": r2[1]}
        cells = rng.random(n) < 0.7
        side, base = int(rng.choice([1, -1])), float(rng.uniform(-0.3, 0.3))
        one_col = {n: v[None] for n, v in col.items()}
        k, d = (v[0] for v in R._barrier(dt, np.array([e1[1] - e1[0]]), es, one_col, cells[None], np.array([base]), side))
        if not np.isfinite(k):
            continue
        found += 1
        one = {side: {"k": np.array([k]), "d": np.array([d]), "base": np.array([base]), "anchor": np.array([e1[0] if d > 0 else e1[1]])}}
        line_at = functools.partial(lambda bars, sd, x: R._line(bars, np.zeros(len(x), int), sd, x), one, side)
        j = rng.choice(np.flatnonzero(cells), 4000)
        x1 = np.where(rng.random(4000) < 0.3, rng.choice(e1, 4000), rng.uniform(*e1, 4000))
        line = line_at(x1)
        s = np.where(rng.random(4000) < 0.5, line, rng.uniform(es[j], es[j + 1]))  # on the line or anywhere
        keep = (s >= es[j]) & (s <= es[j + 1]) & (side * (line - s) >= 0)
        pick = lambda lo, hi: np.where(rng.random(4000) < 0.5, rng.choice([0.0, 1.0], 4000), rng.random(4000)) * (hi - lo) + lo
        s_next = s + dt * pick(col["S_lo"][j], col["S_hi"][j])
        x1_next = x1 + dt * pick(col["r2_lo"][j], col["r2_hi"][j])
        crossed += int(np.sum(keep & (side * (line_at(x1_next) - s_next) < 0)))
    return found, crossed


def test_no_successor_crosses_a_barrier():
    found, crossed = _barrier_violations(0)
    assert found > 100 and crossed == 0


def _one_column_barrier(dt, w, es, col, cells, base, side):
    """The barrier of one column, written from the lemma of ``_reach._slope`` cell by cell in
    plain Python (a reference for the vectorised ``_barrier``): for d = +1 and -1, steepen the
    line from k = 0 until the cells it meets need no steeper one; (k, d) with the least k (d = -1
    on a tie), or (inf, 1) if neither direction holds."""
    up, dn = (lambda v: float(np.nextafter(v, np.inf))), (lambda v: float(np.nextafter(v, -np.inf)))
    found = []
    for d in (1, -1):
        k = 0.0
        while True:
            edge = up(base + up(k * w)) if side > 0 else dn(base - up(k * w))
            met = [j for j in range(len(cells)) if cells[j] and ((es[j] <= edge) if side > 0 else (es[j + 1] >= edge))]
            need, prog = {}, {}
            for j in met:
                gap = min(0.0, up(side * ((es[j + 1] if side > 0 else es[j]) - base)))
                need[j] = up(gap + up(dt * (col["S_hi"][j] if side > 0 else -col["S_lo"][j])))
                prog[j] = col["r2_lo"][j] if d > 0 else -col["r2_hi"][j]
            sigma = up(max([up(need[j] / dn(dt * prog[j])) for j in met if prog[j] > 0] + [0.0]) * (1 + 1e-9))
            gain = lambda p, sigma=sigma: dn(dn(dt * sigma) * p) if p > 0 else dn(up(dt * sigma) * p)
            k_new = (sigma if all(up(need[j] - gain(prog[j])) <= 0 for j in met) else None) if met else 0.0
            if k_new is None or k_new <= k:
                break
            k = k_new
        if k_new is not None:
            found.append((k_new, d))
    return min(found) if found else (np.inf, 1)


def test_the_barriers_of_many_columns_at_once_are_those_of_the_lemma_column_by_column():
    """``_barrier`` runs the columns of a round side by side: each row's (k, d) is the one the
    plain column-by-column reference gives, whatever the other rows need (more steepening rounds,
    no barrier at all), with unvisited cells' empty hulls (+-inf) among the rows as in a round."""
    rng = np.random.default_rng(3)
    dt, es, n, m = 1e-3, np.linspace(-0.4, 0.4, 25), 24, 60
    S = np.sort(rng.normal(0, 1, (2, m, n)), axis=0) * rng.choice([0.1, 1.0, 10.0], (m, 1))
    r2 = np.sort(rng.normal(rng.choice([-0.5, 0.5], (m, 1)), 0.3, (2, m, n)), axis=0)
    cells = rng.random((m, n)) < 0.7
    empty = ~cells & (rng.random((m, n)) < 0.5)  # never visited: the hull's empty values
    S[0][empty], S[1][empty], r2[0][empty], r2[1][empty] = np.inf, -np.inf, np.inf, -np.inf
    col = {"S_lo": S[0], "S_hi": S[1], "r2_lo": r2[0], "r2_hi": r2[1]}
    base, w = rng.uniform(-0.3, 0.3, m), rng.uniform(0.01, 0.1, m)
    base[:4] = es[[3, 8, 12, 20]]  # bases on cell edges
    for side in (1, -1):
        k, d = R._barrier(dt, w, es, col, cells, base, side)
        ref = [_one_column_barrier(dt, w[i], es, {q: v[i] for q, v in col.items()}, cells[i], base[i], side) for i in range(m)]
        assert np.array_equal(k, [r[0] for r in ref]) and np.array_equal(d, [r[1] for r in ref])
        assert np.isfinite(k).any() and not np.isfinite(k).all()  # both outcomes occur


def test_mutant_barrier_without_the_rise_is_caught(monkeypatch):
    """A planted bug: the barriers ignore the rise of s towards them (flat lines at the entry range)."""
    real = R._slope
    monkeypatch.setattr(R, "_slope", lambda dt, gap, rise, progress, met: real(dt, gap, np.minimum(rise, 0.0), progress, met))
    found, crossed = _barrier_violations(0)
    assert crossed > 0


def test_every_sample_after_entering_lies_in_a_visited_cell_where_s_rises():
    """The fixpoint's claim itself, sample by sample, at a spread where the barriers decide (s
    rises near x1 = -3.09; at spread 1 they never cut a cell): every state of float64 reference
    runs after entering the layer lies in a visited cell (on the grid 384 x 96, the first that
    certifies 1.2)."""
    sc = sj.paper_scenario("deadzone")
    cert = sj.certify_layer(sc, dt=1e-3, spread=1.2, grid=(384, 96), refine=0)
    assert cert.status == "certified", cert.reason
    assert not _outside_visited(cert, sc, 1.2, 400, 6)


def _layer_piece_misses(seed: int, cells: int = 150, probes: int = 3000) -> tuple[int, int]:
    """Coverage of the layer fixpoint's items (``_reach._images``), as for the one-step pieces:
    random cells of the adaptive backlash (wide command ranges, so the held command is cut in
    pieces and pieces are refined along y), then random points y of the cells' first items and
    |v| anywhere in the range the law may command at y (the kernel on the point); each must lie
    in a kept item of its cell, case and sign class. Returns (items kept, probes uncovered)."""
    sc = sj.paper_scenario("backlash")
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        sts, sets = Pd.Setup(sc, 1e-3), Pd.true_sets(sc, 1.2, ())
        band = sts.eps_max
        grid = R._Grid(1.1 * band / sc.c[0], band, (96, 24))
        idx = rng.choice(grid.shape[0] * grid.shape[1], cells, replace=False)
        items = R._items(sc, sets, grid, idx)
        items["vdn"] = np.full(len(items["case"]), 120.0)
        kept = []
        wanted = (("cell", "case", "cls", "ylo", "yhi"), ("mag_lo", "mag_hi"))
        R._images(sts, sets, items, 60.0, band, grid.e1[-1], 10**7, lambda it, out: kept.append((it, out)), wanted)
        k = {key: np.concatenate([it[key] for it, _ in kept]) for key in ("cell", "case", "cls", "ylo", "yhi")}
        a, b = (np.concatenate([out[key] for _, out in kept]) for key in ("mag_lo", "mag_hi"))
        pick = rng.integers(0, len(items["case"]), probes)
        probe = {key: v[pick] for key, v in items.items()}
        u = np.where(rng.random(probe["ylo"].shape) < 0.2, rng.integers(0, 2, probe["ylo"].shape), rng.random(probe["ylo"].shape))
        y = probe["ylo"] + u * (probe["yhi"] - probe["ylo"])
        probe["ylo"], probe["yhi"] = y, y.copy()
        at = R._evaluate(sts, sets, probe, 60.0)
    ok = at["valid"] & at["gains_ok"] & (probe["case"] != Pd.ZERO)
    t = np.where(rng.random(probes) < 0.2, rng.integers(0, 2, probes), rng.random(probes))
    v = at["mag_lo"] + t * (at["mag_hi"] - at["mag_lo"])
    miss = 0
    for j in np.flatnonzero(ok):
        same = (k["cell"] == probe["cell"][j]) & (k["case"] == probe["case"][j]) & np.all(k["cls"] == probe["cls"][j], axis=1)
        inside = same & np.all((k["ylo"] <= y[j]) & (y[j] <= k["yhi"]), axis=1) & (a <= v[j]) & (v[j] <= b)
        miss += int(not inside.any())
    assert ok.sum() > probes // 4 and len(a) > len(items["case"])  # pieces and halves were made
    return len(a), miss


def test_every_command_the_law_may_hold_lies_in_a_kept_item_of_the_layer_fixpoint():
    _, miss = _layer_piece_misses(0)
    assert miss == 0


def test_mutant_halves_that_drop_part_of_their_piece_are_caught(monkeypatch):
    """A planted bug: the halves of a refined item keep only the lower half of its command piece."""
    real = R._halve_y

    def halve(items, m):
        out = real(items, m)
        finite = np.isfinite(out["v_b"])
        out["v_b"] = np.where(finite, 0.5 * (out["v_a"] + out["v_b"]), out["v_b"])
        return out

    monkeypatch.setattr(R, "_halve_y", halve)
    _, miss = _layer_piece_misses(0)
    assert miss > 0


def _step_bound_misses(seed: int, n: int = 4000) -> int:
    """``_reach._step_bounds`` against exact rational arithmetic: for random enclosures (s, x1,
    S = s', x2 = x1' over the period, at the scales of the fixpoint's cells and of a wider
    grid), the bounds of s over the period and of (x1, s) at the next sample must contain
    s + Ts S and x1 + Ts x2 for every value in the enclosure (the sums are rounded, so without
    outward rounding about half of them fall on the wrong side). Returns how many bounds miss."""
    from fractions import Fraction as F

    rng = np.random.default_rng(seed)
    scale = rng.choice([1e-3, 0.05, 1.0, 30.0], (n, 1))
    out = {}
    for lo, hi, size in (("s_lo", "s_hi", 0.5), ("S_lo", "S_hi", 40.0), ("x1_lo", "x1_hi", 2.0), ("r2_lo", "r2_hi", 5.0)):
        v = np.sort(rng.normal(0.0, size, (n, 2)) * scale, axis=1)
        out[lo], out[hi] = v[:, 0], v[:, 1]
    dt = float(rng.choice([1e-3, 2e-3, 7e-4]))
    b = R._step_bounds(dt, out)
    misses = 0
    for i in range(n):
        x = {k: F(float(v[i])) for k, v in out.items()}
        got = {k: F(float(v[i])) for k, v in b.items()}
        s_lo, s_hi = x["s_lo"] + F(dt) * x["S_lo"], x["s_hi"] + F(dt) * x["S_hi"]  # the extreme successors
        misses += got["s_next_lo"] > s_lo or got["s_next_hi"] < s_hi
        misses += got["x1_next_lo"] > x["x1_lo"] + F(dt) * x["r2_lo"] or got["x1_next_hi"] < x["x1_hi"] + F(dt) * x["r2_hi"]
        # s over the period: between the sample's own s and the successor (s moves monotonically in the bound)
        misses += got["t_lo"] > min(x["s_lo"], s_lo) or got["t_hi"] < max(x["s_hi"], s_hi)
    return misses


def test_the_step_bounds_are_rounded_outward():
    assert _step_bound_misses(0) == 0


def test_mutant_step_bounds_without_outward_rounding_is_caught(monkeypatch):
    """A planted bug (the audit's): every ``_up``/``_dn`` of ``_step_bounds`` removed, so each
    bound moves by about one ulp; the exact comparison must see it."""
    monkeypatch.setattr(R, "_up", lambda v: v)
    monkeypatch.setattr(R, "_dn", lambda v: v)
    assert _step_bound_misses(0) > 100


def test_mutant_image_without_the_motion_is_caught_by_the_margins_consistency_check(monkeypatch):
    """A planted bug (the image of a cell is the cell itself: no Ts S term) closes the fixpoint at
    once and 'certifies' a spread at which the falsifier finds a replayed trajectory that leaves the
    band: the margin's consistency check must refuse to report it."""
    sc = sj.paper_scenario("deadzone")
    cex = M._Falsifier("layer", 0, 1024, 5.0).search(M.point(sc, "spread", 1.6, 1e-3, None))
    assert cex is not None and cex["width"] > cex["band"]
    real = R._step_bounds

    def frozen(dt, out):
        b = real(dt, out)
        return {**b, "t_lo": out["s_lo"], "t_hi": out["s_hi"], "s_next_lo": out["s_lo"], "s_next_hi": out["s_hi"]}

    monkeypatch.setattr(R, "_step_bounds", frozen)
    monkeypatch.setattr(R, "REFINE_DEPTH", 0)
    cert_of = lambda k: M._certified(M.point(sc, "spread", k, 1e-3, None), "layer")
    with pytest.raises(M.InconsistentMargin, match="certified .* and falsified"):
        M.check_consistent(cert_of, 1.6, cex)


@pytest.mark.slow  # the fast twin above checks the same search with a planted certificate
def test_the_real_layer_certificate_does_not_certify_where_a_trajectory_leaves():
    sc = sj.paper_scenario("deadzone")
    assert sj.certify_layer(sc, dt=1e-3, spread=1.6, refine=0).status == "undecided"


@pytest.mark.slow  # 25 s: the adaptive backlash through the layer fixpoint (the dead zone is the fast twin)
def test_adaptive_backlash_layer_certificate_and_runs_from_the_layer():
    sc = sj.paper_scenario("backlash")
    cert = sj.certify_layer(sc, dt=1e-3, refine=0)
    assert cert.status == "certified", cert.reason
    flat, x0, falsifier = _layer_draws(sc, 1.0, 512, 3)
    cfg = falsifier.config(1e-3)
    arrays = M.per_draw_arrays(sj.maths.simulate_draws(sc, cfg, M.structure(sc.uncertain_params(), flat), x0), cfg.n_steps, cfg.dt)
    assert np.all(np.maximum(arrays["width_upper"], arrays["width_lower"]) <= max(cert.lam1, cert.lam2) + 1e-4)


# ------------------------------------------------------------------ the branch and bound over P

SPLIT = dict(dt=2e-3, spread=1.07, grid=(96, 24), refine=0)  # the dead zone: P at once fails here, three boxes certify
DRIFT = dict(dt=1e-3, grid=(96, 24), refine=0)  # the backlash: a coarse layer certificate that certifies


@pytest.fixture(scope="module")
def split_run():
    """(the certificate, its progress lines)."""
    lines = []
    return sj.certify_layer(sj.paper_scenario("deadzone"), **SPLIT, boxes=8, progress=lines.append), lines


@pytest.fixture(scope="module")
def split_cert(split_run):
    return split_run[0]


def _design_box(sc, spread):
    """P scaled by ``spread`` in flat coordinates, from the scenario's own sets: (names, lo, hi)."""
    sets = Pd.scaled_sets(sc, spread)
    lo = np.concatenate([np.atleast_1d(np.asarray(u.lo, float)) for u in sets.values()])
    hi = np.concatenate([np.atleast_1d(np.asarray(u.hi, float)) for u in sets.values()])
    return list(M.flat_names(sets)), lo, hi


def _leaf_arrays(cert, names):
    leaves = cert.cell_boxes["boxes"]
    return (np.array([[leaf["box"][k][i] for k in names] for leaf in leaves]) for i in (0, 1))


def test_a_branch_and_bound_over_p_certifies_where_p_at_once_does_not(split_run):
    sc = sj.paper_scenario("deadzone")
    split_cert, lines = split_run
    assert split_cert.status == "certified", split_cert.reason
    assert split_cert.boxes == sum(line.startswith("box ") for line in lines) and lines[-1].endswith("100.0% of P proven")
    assert split_cert.lam1 <= split_cert.eps1_max and split_cert.lam2 <= split_cert.eps2_max
    names, lo, hi = _design_box(sc, SPLIT["spread"])
    a, b = _leaf_arrays(split_cert, names)
    assert len(a) > 1 and "boxes cover it" in split_cert.claim()  # more than one box: P at once was undecided
    # the certified boxes cover P: random points and the corners of P each lie in one of them
    rng = np.random.default_rng(0)
    u = np.concatenate([rng.random((4000, len(lo))), rng.integers(0, 2, (200, len(lo)))])
    points = lo + u * (hi - lo)
    assert np.all(np.any(np.all((a[None] <= points[:, None]) & (points[:, None] <= b[None]), axis=2), axis=1))


def test_runs_at_each_boxs_parameters_stay_in_that_boxs_visited_cells(split_cert):
    """Each box's own fixpoint against float64 reference runs from the layer at vertices and
    uniform parameters of that box."""
    sc = sj.paper_scenario("deadzone")
    names, _, _ = _design_box(sc, SPLIT["spread"])
    a, b = _leaf_arrays(split_cert, names)
    rng = np.random.default_rng(1)
    for leaf, lo, hi in zip(split_cert.cell_boxes["boxes"], a, b):
        u = np.where(rng.random((96, len(lo))) < 0.5, rng.integers(0, 2, (96, len(lo))), rng.random((96, len(lo))))
        flat = lo + u * (hi - lo)
        x0 = M._layer_x0(sc, flat, rng, split_cert.eps1_max)
        keep = np.all(np.isfinite(x0), axis=1)
        assert keep.sum() > 48
        assert not _samples_outside(leaf, sc, flat[keep], x0[keep], SPLIT["dt"], 3.0)


def _coordinate_misses(box_sets) -> int:
    """``_coordinates`` must name and read every uncertain set as ``flat_names`` does (outward by
    one ulp at most), and ``box_sets`` write a box back where ``_coordinates`` reads it (both
    actuators, random sub-boxes). Returns the sub-boxes that do not come back."""
    rng = np.random.default_rng(2)
    misses = 0
    for act in ("deadzone", "backlash"):
        sc = sj.paper_scenario(act)
        full = Pd.true_sets(sc, 1.3, ())
        names, lo, hi = R._coordinates(sc, full)
        want_names, want_lo, want_hi = _design_box(sc, 1.3)
        assert names == want_names
        assert np.all((lo <= want_lo) & (np.nextafter(lo, np.inf) >= want_lo))
        assert np.all((hi >= want_hi) & (np.nextafter(hi, -np.inf) <= want_hi))
        same = box_sets(sc, full, lo, hi)  # P itself: every field as it was
        misses += not all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(full)))
        for _ in range(20):
            u = np.sort(rng.random((2, len(lo))), axis=0)
            sub = (lo + u[0] * (hi - lo), lo + u[1] * (hi - lo))
            sets = box_sets(sc, full, *sub)
            back = R._coordinates(sc, sets)
            misses += not (np.array_equal(back[1], sub[0]) and np.array_equal(back[2], sub[1]))
            ends = Pd.state_ends(sc, sets.b_r, sets.b_l)  # the state boxes of y (3.1)-(3.5) from the box's own breakpoints
            misses += not all(np.array_equal(a, b) for a, b in zip(sets.ends, ends))
    return misses


def test_the_flat_coordinates_of_p_are_the_scenarios_own_sets():
    assert _coordinate_misses(R._box_sets) == 0


@pytest.mark.parametrize(
    "old, new",
    [
        (
            "p_lo[i], p_hi[i] = lo[j], hi[j]",
            "p_lo[i], p_hi[i] = lo[j - (j > 0)], hi[j - (j > 0)]",
        ),  # a plant parameter gets its neighbour's range
        ("act[name] = box", "act[name] = (box[0], box[0])"),  # an actuator set shrunk to its lower end
        ("ends=state_ends(sc, b_r, b_l)", "ends=state_ends(sc, (b_r[1], b_r[1]), (b_l[1], b_l[1]))"),  # the breakpoints' upper ends only
    ],
)
def test_mutants_of_the_box_sets_are_caught(old, new):
    """Planted bugs: a box of P certified with the sets of another box."""
    assert _coordinate_misses(mutant(R._box_sets, old, new)) > 0


def test_the_halves_of_a_box_cover_it():
    rng = np.random.default_rng(3)
    for _ in range(200):
        lo = rng.normal(0, 10, 5)
        hi = lo + rng.exponential(1, 5)
        k = int(rng.integers(0, 5))
        (a1, b1), (a2, b2) = R._halves(lo, hi, k)
        for a, b in ((a1, b1), (a2, b2)):
            assert np.all((lo <= a) & (a <= b) & (b <= hi))
        x = lo + rng.random((500, 5)) * (hi - lo)
        x[:50, k] = rng.choice([lo[k], hi[k], 0.5 * (lo[k] + hi[k])], 50)
        inside = lambda a, b, x=x: np.all((a <= x) & (x <= b), axis=1)
        assert np.all(inside(a1, b1) | inside(a2, b2))


def _planted_boxes(monkeypatch, hard: float, excess=(0.0, 0.0), starts=None):
    """The branch and bound's bookkeeping with planted fixpoints: a box certifies when its a3
    range is at most ``hard`` of P's, else its image leaves the band (halved along a3, the
    failing item's image leaving its low and high half by ``excess``) on the grid refined once
    more than it started on (appended to ``starts``)."""
    sc = sj.paper_scenario("deadzone")
    full = Pd.true_sets(sc, 1.0, ())
    names, lo, hi = R._coordinates(sc, full)
    k = names.index("a3")

    def one_box(sts, sets, region, b1, shape, refine, max_items, start):
        (starts if starts is not None else []).append(start)
        _, a, b = R._coordinates(sc, sets)
        ok = (b[k] - a[k]) <= hard * (hi[k] - lo[k]) * (1 + 1e-12)
        out = {"status": "certified" if ok else "undecided", "cells": 1, "lam1": 0.3, "lam2": 0.3, "reason": "" if ok else "leaves"}
        edges = np.zeros(shape[0] * 2 ** min(start + 1, refine) + 1)
        out |= {"v_bounds": (1.0, 2.0), "diagnostic": None if ok else {"_item": {}}, "cell_boxes": {"x1_edges": edges}}
        out |= {"eps1_max": 0.37, "eps2_max": 0.37, "eta_up": np.nan, "eta_down": np.nan, "region": (np.zeros(2), np.ones(2))}
        return out | {"region_proven": ok, "undecided_cells": int(not ok), "seconds": 0.0, "dt": 1e-3, "region_s": 0.37}

    monkeypatch.setattr(R, "_one_box", one_box)
    monkeypatch.setattr(R, "_split", lambda *args: (k, excess))
    return lambda boxes: sj.certify_layer(sc, dt=1e-3, boxes=boxes)


def test_the_branch_and_bound_tiles_p_or_says_how_much_it_proved(monkeypatch):
    run = _planted_boxes(monkeypatch, 0.25)
    cert = run(7)  # P, two halves, four quarters
    assert cert.status == "certified" and cert.boxes == 7 and len(cert.cell_boxes["boxes"]) == 4
    a3 = sorted(tuple(b["box"]["a3"]) for b in cert.cell_boxes["boxes"])
    assert all(a[1] == b[0] for a, b in zip(a3, a3[1:]))  # they meet face to face
    short = run(6)  # the upper half fails with one box left: it cannot be split
    assert short.status == "undecided" and "proved 50.0% of its volume in 5 of at most 6 boxes" in short.reason
    assert short.diagnostic["box"]["a3"][0] == 0.5 * (a3[0][0] + a3[-1][1])  # the upper half is the box left


@pytest.mark.parametrize(
    "act", ["deadzone", pytest.param("backlash", marks=pytest.mark.slow)]
)  # the same outputs dropped: one actuator by default
def test_the_fixpoints_kernel_gives_the_full_cells_outputs_bit_for_bit(monkeypatch, act):
    """The kernel returns only the outputs the fixpoint reads (XLA drops the rest): each must be
    the one of the full ``one_period``, bit for bit, on the items of random cells that the law can
    take, over several batches (the last one padded) read back while the next ones are in flight,
    whether their enclosure is found in the kernel's first pass of FIRST_ROUNDS rounds or in its
    second with all rounds (one compiled program: the rounds are an argument). The items
    ``may_take`` sends nowhere are not valid for ``one_period`` either."""
    monkeypatch.setattr(R, "IN_FLIGHT", 1)
    rng = np.random.default_rng(4)
    sc = sj.paper_scenario(act)
    with jax.enable_x64(True):
        sts, sets = Pd.Setup(sc, 1e-3), Pd.true_sets(sc, 1.2, ())
        grid = R._Grid(1.1 * sts.eps_max / sc.c[0], sts.eps_max, (96, 24))
        items = R._items(sc, sets, grid, rng.choice(96 * 24, 200, replace=False))
        items["vdn"] = rng.uniform(30.0, 60.0, len(items["case"]))
        part = {k: v[: 3 * R.BATCH + 17] for k, v in items.items()}
        assert len(part["case"]) == 3 * R.BATCH + 17
        full = jax.jit(jax.vmap(functools.partial(Pd.one_period, sts), in_axes=(None, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, None, 0)))
        want = full(sets, *(part[k] for k in R.INPUTS[:-1]), 40.0, part["vdn"])
        valid = np.asarray(want["valid"])
        assert 0 < valid.sum() < len(valid)
        kernel, again = R._kernel, []

        def first_misses(sts):  # the first pass (FIRST_ROUNDS) "finds no bounds" on every third item
            k = kernel(sts)

            def run(sets, rounds, *a):
                out = dict(k(sets, rounds, *a))
                if rounds == R.ENCLOSURE_ROUNDS:
                    return out
                miss = np.arange(len(out["valid"])) % 3 == 0
                again.append(int((np.asarray(out["valid"]) & miss).sum()))
                return {**out, "bounds_ok": np.asarray(out["bounds_ok"]) & ~miss}

            return run

        for patched in (False, True):  # True: a third of the valid items through the second pass, with all rounds
            if patched:
                monkeypatch.setattr(R, "_kernel", first_misses)
            got = R._evaluate(sts, sets, part, 40.0)
            assert set(got) == set(R.OUTPUTS) and np.array_equal(got["valid"], valid)
            for k in R.OUTPUTS:
                assert np.array_equal(got[k][valid], np.asarray(want[k])[valid], equal_nan=True), (patched, k)
        assert 0 < sum(again) < valid.sum()


def _boundary_rows(rng, ce, c, n: int) -> tuple:
    """Random rows (y-boxes, sign classes, cases) of ``case_possible``, half of them placed within
    a few ulps of one of its thresholds: the last channel's end of the box solved for s_max's
    inner end = CASE_TOL (UP), s_min's inner end = -CASE_TOL (DOWN), or for ZERO s_min's outer end
    = CASE_TOL or s_max's outer end = -CASE_TOL, then moved by -64 ... 64 ulps."""
    cls = rng.integers(-1, 2, (n, 2)).astype(np.int8)
    cls[:, 1] = rng.choice([-1, 1], n)  # the solved channel has a slope
    y = np.sort(rng.uniform(-3.0, 3.0, (n, 2, 2)), axis=2)
    ylo, yhi = np.where(cls != 0, y[..., 0], 0.0), np.where(cls != 0, y[..., 1], 0.0)
    case = rng.choice([Pd.UP, Pd.ZERO, Pd.DOWN], n).astype(np.int8)
    k = np.where(cls > 0, 1.0 / ce.m_r, np.where(cls < 0, 1.0 / ce.m_l, 0.0))
    off_lo, off_hi = np.where(cls > 0, ce.lo_pos[0], ce.lo_neg[0]), np.where(cls < 0, ce.hi_neg[1], ce.hi_pos[1])
    other = rng.random(n) < 0.5  # ZERO: the threshold of s_max's outer end, else of s_min's
    at_lo = (case == Pd.UP) | ((case == Pd.ZERO) & ~other)  # the end solved: ylo (hi(ylo) or lo(ylo)), else yhi
    use_hi = (case == Pd.UP) | ((case == Pd.ZERO) & other)  # through Ends.hi, else Ends.lo
    off = np.where(use_hi[:, None], off_hi, off_lo)
    target = np.where(at_lo, Pd.CASE_TOL, -Pd.CASE_TOL)
    first = (np.where(at_lo, ylo[:, 0], yhi[:, 0]) * k[:, 0] + off[:, 0]) * c[0]
    solved = ((target - first) / c[1] - off[:, 1]) / k[:, 1]
    solved = solved + rng.integers(-64, 65, n) * np.spacing(solved)
    near = rng.random(n) < 0.5
    lo_end, hi_end = near & at_lo, near & ~at_lo
    ylo[:, 1], yhi[:, 1] = np.where(lo_end, solved, ylo[:, 1]), np.where(lo_end, np.maximum(yhi[:, 1], solved), yhi[:, 1])
    yhi[:, 1], ylo[:, 1] = np.where(hi_end, solved, yhi[:, 1]), np.where(hi_end, np.minimum(ylo[:, 1], solved), ylo[:, 1])
    return ylo, yhi, cls, case, near


def test_rows_the_host_sends_nowhere_are_rows_the_kernel_finds_impossible(monkeypatch):
    """``may_take`` (NumPy, before the kernel) against ``case_possible`` (the kernel's sign test,
    directed rounding, under jit) on 20,000 rows, half of them within 64 ulps of a threshold:
    every row the kernel finds possible is taken, and away from the thresholds every impossible
    row is left out. A planted bug,
    the host's slack removed, sends rows the kernel would take nowhere."""
    sc = sj.paper_scenario("deadzone")
    sts = Pd.Setup(sc, 1e-3)
    ce, c = sts.ctrl_ends, np.asarray(sc.c, float)
    ylo, yhi, cls, case, near = _boundary_rows(np.random.default_rng(11), ce, c, 20_000)
    boxes = lambda lo, hi, cl: ((ce.lo(lo, cl, _rdn), ce.hi(hi, cl, _rup)), (ce.lo(hi, cl, _rup), ce.hi(lo, cl, _rdn)))
    with jax.enable_x64(True):  # q_out = [lo(ylo), hi(yhi)], q_in = [lo(yhi), hi(ylo)] (Ends)
        test = jax.jit(jax.vmap(lambda lo, hi, cl, k: Pd.case_possible(c, *boxes(lo, hi, cl)[::-1], k)))
        possible = np.asarray(test(ylo, yhi, cls, case))
    taken = Pd.may_take(sts, ylo, yhi, cls, case)
    assert not (possible & ~taken).any()
    assert np.array_equal(taken[~near], possible[~near]) and (~possible[~near]).sum() > 1000  # away from a threshold: exact
    for k in (Pd.UP, Pd.ZERO, Pd.DOWN):  # the rows near a threshold lie on both of its sides
        assert 0.2 < possible[near & (case == k)].mean() < 0.95
    monkeypatch.setattr(Pd, "HOST_SLACK", 0.0)
    assert (possible & ~Pd.may_take(sts, ylo, yhi, cls, case)).any()


def _quotient_misses(rng) -> int:
    """How many of 2,000 quotients y / m (``_period._quotient`` rounded down and up, under jit and
    vmap, m = 1.95 the same for every item, as a sensor slope or c2 is) miss the exact one."""
    scale = np.where(rng.random(2000) < 0.5, rng.integers(-5, 5, 2000), rng.integers(-1015, -995, 2000))  # and near 1e-300
    y = rng.uniform(1.9, 2.0, 2000) * 2.0**scale  # near the top of a binade
    with jax.enable_x64(True):
        lo, hi = (np.asarray(jax.jit(jax.vmap(lambda v, r=r: Pd._quotient(v, np.float64(1.95), r)))(y)) for r in (_rdn, _rup))
    exact = [Fraction(float(v)) / Fraction(1.95) for v in y]
    return sum(not (Fraction(float(a)) <= q <= Fraction(float(b))) for a, b, q in zip(lo, hi, exact))


def test_a_quotient_by_a_divisor_shared_by_the_batch_is_rounded_outward(monkeypatch):
    """XLA divides by a value shared by the whole batch (c2 of s = c . x (2.5), a sensor slope of
    the controller's boxes) as a product with its reciprocal: two roundings, up to 2 ulps from the
    quotient. ``_quotient``'s bounds still hold the exact quotient, near 1 and near 1e-300 (where
    the widening's product is flushed to zero); with one ulp of rounding (a planted bug) some miss
    it."""
    assert _quotient_misses(np.random.default_rng(3)) == 0
    monkeypatch.setattr(Pd, "_quotient", mutant(Pd._quotient, "return r(q + wide) if r is _up else r(q - wide)", "return r(q)"))
    assert _quotient_misses(np.random.default_rng(3)) > 0


def test_the_goal_is_not_tried_at_or_below_the_design_value_and_a_failed_check_process_falls_back():
    at = lambda k: M.point(sj.paper_scenario("deadzone"), "spread", k, 1e-3, None)
    never = lambda *a: pytest.fail("no certificate")
    assert M._at_goal(at, "layer", 1.0, 1.05, (0.05, 64), never, never) is None  # 1.05 x 0.95 < 1

    class Unpicklable:
        def result(self):
            raise pickle.PicklingError("a lambda in the scenario")

    assert M._result(Unpicklable(), lambda: "here") == "here"


def test_a_half_starts_on_the_grid_its_parent_failed_on(monkeypatch):
    starts = []
    assert _planted_boxes(monkeypatch, 0.25, starts=starts)(7).status == "certified"
    assert starts == [0, 1, 2, 2, 1, 2, 2]  # P, its low half and quarters, its high half and quarters


def test_a_half_predicted_to_fail_runs_its_own_fixpoint_where_the_budget_cannot_split_it(monkeypatch):
    """P fails; its low half would be halved unseen, but a budget of 3 fixpoints has no room for
    its halves: the half runs its fixpoint, fails, and the answer is undecided with that box."""
    cert = _planted_boxes(monkeypatch, 0.25, excess=(1.0, -1.0))(3)
    assert cert.status == "undecided" and cert.boxes == 2
    assert "proved 0.0% of its volume in 2 of at most 3 boxes" in cert.reason and "1 others not tried" in cert.reason


def test_a_box_halved_six_times_that_still_fails_ends_the_branch_and_bound(monkeypatch):
    """A box of 1/64 of P is not halved again (a corner chase): undecided, depth first, after the
    seven fixpoints down to it, whatever the budget."""
    cert = _planted_boxes(monkeypatch, 1 / 128)(1000)
    assert cert.status == "undecided" and cert.boxes == R.SPLITS + 1
    assert f"{R.SPLITS} halvings of P deep" in cert.reason and "proved 0.0% of its volume" in cert.reason


def test_a_half_where_the_failing_image_still_leaves_is_halved_without_a_fixpoint(monkeypatch):
    """The low half of each failing box is predicted to fail too: it is halved at once, and its
    halves run their fixpoints; the leaves still tile P."""
    cert = _planted_boxes(monkeypatch, 0.25, excess=(1.0, -1.0))(8)
    # P fails; its low half is halved unseen (two quarters certify); the high half fails, and its
    # low quarter is halved unseen (two eighths) while its high quarter certifies
    assert cert.status == "certified" and cert.boxes == 7
    a3 = sorted(tuple(b["box"]["a3"]) for b in cert.cell_boxes["boxes"])
    assert len(a3) == 5 and all(a[1] == b[0] for a, b in zip(a3, a3[1:]))
    names, lo, hi = R._coordinates(sj.paper_scenario("deadzone"), Pd.true_sets(sj.paper_scenario("deadzone"), 1.0, ()))
    k = names.index("a3")
    assert a3[0][0] == lo[k] and a3[-1][1] == hi[k]


def _gap(low, high, k):  # the upper half starts a quarter of the way past the midpoint
    h_lo = high[0].copy()
    h_lo[k] += 0.25 * (high[1][k] - h_lo[k])
    return low, (h_lo, high[1])


@pytest.mark.parametrize("bug", [_gap, lambda low, high, k: (low, low)], ids=["a gap", "the lower half twice"])
def test_mutant_halves_that_do_not_cover_their_box_stop_certifying(monkeypatch, bug):
    """Planted bugs in the halving: the boxes no longer cover P (one of them keeps P's volume);
    the branch and bound's own check must refuse to certify."""
    real = R._halves
    run = _planted_boxes(monkeypatch, 0.5)
    assert run(3).status == "certified"
    monkeypatch.setattr(R, "_halves", lambda lo, hi, k: bug(*real(lo, hi, k), k))
    cert = run(3)
    assert cert.status == "undecided" and "do not cover" in cert.reason


def test_an_undecided_layer_certificate_says_where_its_image_leaves():
    """The diagnostic of certify_layer is a cell, not a lemma's point: witness, str and summary."""
    cert = sj.certify_layer(sj.paper_scenario("deadzone"), **{**SPLIT, "spread": 1.085})
    assert cert.status == "undecided"
    w = cert.witness()
    assert "cell x1 in" in w and "outside the band" in w
    assert w in str(cert)
    summary = json.loads(json.dumps(cert.summary(), allow_nan=False))
    assert summary["witness"] == w and summary["boxes"] == 1


# ------------------------------------------------------------------ the adaptive DOWN command (4.5) per column


def _streak_misses(monkeypatch, bounds, first=False):
    """Random pieces on 8 columns of width 1 (Ts 0.01, delta 0.05): how many cases ``bounds``
    differs from the definition (the controller's float32 allowance set to zero)."""
    monkeypatch.setattr(C, "OBSERVER_ULPS", 0)
    return streak_misses(bounds, first=first)


@pytest.mark.xdist_group("streak_cases")  # one process computes the definition's cases (tests/cases.py)
def test_the_down_streak_bound_per_column_equals_its_definition(monkeypatch):
    assert _streak_misses(monkeypatch, C.streak_bounds) == 0


@pytest.mark.xdist_group("streak_cases")  # one process computes the definition's cases (tests/cases.py)
@pytest.mark.parametrize(
    "old, new",
    [
        ("int(h * width / reach", "int(2 * h * width / reach"),  # the window grows too fast: x1 moves half as far
        ("np.where(new, gain_h, top)", "np.where(new, gain, top)"),  # the column's own gains only
        ("fall > drop], axis=1)", "fall >= 0.5 * drop], axis=1)"),  # s falls by half of what it can
    ],
)
def test_mutants_of_the_down_streak_bound_disagree_with_its_definition(monkeypatch, old, new):
    assert _streak_misses(monkeypatch, mutant(C.streak_bounds, old, new), first=True) > 0


def test_the_float32_law_drifts_past_its_gains_on_up_samples_by_at_most_2_22_per_sample():
    """The controller's own float32 law (4.5) on 512 random runs of 400 UP samples, its gains drawn
    per sample (small ones too, where the observer sets the command): each command is at most
    max(theta1 K_r, whi) (1 + 2^-22) and whi follows it (whi' <= max(whi, v)), so whi stays within
    max(whi_0, the run's theta1 K_r) (1 + 2^-22)^k (``_certify.up_drift_bound``); and the product
    (whi / K_r) K_r does pass whi, so the drift the lemma bounds is real."""
    sc = sj.paper_scenario("backlash")
    act, law = sc.actuator, sc.controller
    K = random_gains(np.random.default_rng(4), 400, 512, 40.0)
    v, w = law_runs(sc, K, np.full(512, act.c_r.lo), np.full(512, act.c_r.hi), +1)
    steps = len(K)
    gain = float(law.theta[0]) * K.astype(float)
    assert np.all(v <= np.maximum(gain, w[:-1]) * (1 + 2.0**-22)) and np.all(w[1:] <= np.maximum(w[:-1], v))
    top = np.maximum.accumulate(np.maximum(gain, w[0]), axis=0)
    assert np.all(w[1:] <= top * (1 + 2.0**-22) ** np.arange(1, steps + 1)[:, None])
    assert np.any(v > np.maximum(gain * (1 + 1e-6), w[:-1]))  # the observer's product passes whi: the drift exists


def test_the_up_drift_bound_needs_a_rising_s_where_the_drift_may_act():
    """No piece reaching the top: the bound is the top; a piece there whose s' may be <= 0 (or
    whose Ts r rounds to 0) leaves the drift unbounded; a slower rise, a larger bound."""
    up = lambda rate, mag, s_hi=0.0: {"mag": np.array(mag), "rate": np.array(rate), "s_hi": s_hi}
    top = 2.0
    assert C.up_drift_bound(1e-3, up([-1.0, -1.0], [1.9, 1.0]), top, 0.37) == top
    assert C.up_drift_bound(1e-3, up([0.0, 5.0], [2.0, 1.0]), top, 0.37) == np.inf
    assert C.up_drift_bound(1e-3, up([1e-310, 5.0], [2.0, 1.0]), top, 0.37) == np.inf
    fast, slow = (C.up_drift_bound(1e-3, up([r, -1.0], [2.0, 1.0]), top, 0.37) for r in (5.0, 0.5))
    assert top < fast < slow < top * (1 + 1e-3)
    assert C.up_drift_bound(1e-3, up([5.0], [2.0], s_hi=0.3), top, 0.37) > fast  # a higher UP sample: a longer run


def test_a_layer_certificate_without_room_for_the_up_drift_is_undecided(monkeypatch):
    """A planted bug: v_up set to the engagement point's bound alone, below the law's own UP gains
    and their float32 drift (4.5). The fixpoint still closes (an UP item's command reaches its
    gains anyway); the drift check refuses it, and without the check it would certify."""
    sc = sj.paper_scenario("backlash")
    real = R.command_bounds
    monkeypatch.setattr(R, "command_bounds", lambda *a: (C.engagement_top(sc), *real(*a)[1:]))
    cert = sj.certify_layer(sc, **DRIFT)
    assert cert.status == "undecided" and "may drift past v_up" in cert.reason, cert.reason
    monkeypatch.setattr(R, "up_drift_bound", lambda dt, up, top, drop: 0.0)  # the check removed
    assert sj.certify_layer(sc, **DRIFT).status == "certified"


def _down_commands_over_bound(cert, sc, dt, n, seed):
    """The largest |v| / (the certificate's bound of its column) over the DOWN samples of float64
    reference runs from the layer (vertices and uniform parameters)."""
    vd, e1 = cert.cell_boxes["v_down"], cert.cell_boxes["x1_edges"]
    flat, x0, _ = _layer_draws(sc, 1.0, n, seed)
    params = {k: flat[:, j] for j, k in enumerate(M.flat_names(sc.uncertain_params()))}
    worst = [0.0]

    def check(x1, x2, reached, v):
        i0 = np.clip(np.searchsorted(e1, x1 - 1e-9) - 1, 0, len(vd) - 1)  # a sample on an edge: either column
        i1 = np.clip(np.searchsorted(e1, x1 + 1e-9) - 1, 0, len(vd) - 1)
        dn = v < 0
        worst.append(float(np.max(-v[dn] / np.maximum(vd[i0], vd[i1])[dn], initial=0.0)))

    simulate_reference(sc, params, 2.0, dt, substeps=2, x0=x0, on_sample=check)
    return max(worst)


@pytest.mark.slow  # fast twins: the bound equals its definition (above), and the independent checker re-proves the
# committed adaptive backlash file's DOWN bounds per column (test_check.py)
def test_down_commands_of_runs_from_the_layer_stay_under_their_columns_bound(monkeypatch):
    """At Ts 2.2 ms (where one bound for all columns does not certify), every DOWN command of the
    reference runs stays under its column's bound; the column's gains alone (no drift of the
    observer during a streak) do not bound them."""
    sc, dt = sj.paper_scenario("backlash"), 2.2e-3
    cert = sj.certify_layer(sc, dt=dt, refine=0)
    assert cert.status == "certified", cert.reason
    assert 0.9 < _down_commands_over_bound(cert, sc, dt, 128, 5) <= 1.0
    no_drift = mutant(C.streak_bounds, "return top + longest_j * d_hi", "return gain")  # the column's gains alone
    monkeypatch.setattr(R, "streak_bounds", no_drift)
    planted = sj.certify_layer(sc, dt=dt, refine=0)
    assert planted.status == "certified" and _down_commands_over_bound(planted, sc, dt, 128, 5) > 1.0


# ------------------------------------------------------------------ the falsifier against the NumPy reference


def test_counterexample_replays_in_the_independent_numpy_loop():
    sc = sj.paper_scenario("deadzone")
    pt = M.point(sc, "spread", 1.5, 1e-3, None)
    cex = M._Falsifier("layer", 0, 1024, 5.0).search(pt)
    assert cex is not None
    steps = cex["sample"] + 1
    ref = simulate_reference(
        dataclasses.replace(sc, x0=tuple(cex["x0"])), {k: np.array([v]) for k, v in cex["params"].items()}, steps * 1e-3, 1e-3, substeps=8
    )
    assert ref["reached"][0]
    width = max(ref["width_upper"][0], ref["width_lower"][0])
    assert width > cex["band"]  # leaves the band [-eps^max, eps^max] after entering the layer
    sets = {k: u.scaled(1.5) for k, u in sc.uncertain_params().items()}
    nom, rad = M.flat_nominal_radius(sets)
    value = np.array([cex["params"][k] for k in M.flat_names(sets)])
    assert np.all(value >= nom - rad - 1e-12) and np.all(value <= nom + rad + 1e-12)  # p in P(1.5)


def test_no_trajectory_leaves_where_the_layer_is_certified(layer_cert):
    sc = sj.paper_scenario("deadzone")
    assert layer_cert.status == "certified"
    assert M._Falsifier("layer", 1, 1024, 5.0).search(M.point(sc, "spread", 1.0, 1e-3, None)) is None


# ------------------------------------------------------------------ the search along the knob


@pytest.mark.parametrize("certified_to, falsified_from", [(1.2, 1.5), (0.8, 1.5), (1.2, np.inf)])
def test_search_brackets_the_thresholds_within_tol(monkeypatch, certified_to, falsified_from):
    """With a certificate that holds up to ``certified_to`` and trajectories that leave from
    ``falsified_from`` on, the search returns lower in (certified_to (1 - tol), certified_to] and
    upper in [falsified_from, falsified_from (1 + tol)) (inf if none up to the limit)."""

    class Falsifier:
        def search(self, pt, previous=None):
            return {"k": pt.spread} if pt.spread >= falsified_from else None

    monkeypatch.setattr(M, "_certified", lambda pt, x0_set, *effort: "cert" if pt.spread <= certified_to else None)
    tol = 0.02
    lower, cert, upper, cex = M._search(sj.paper_scenario("deadzone"), "spread", "layer", 1e-3, tol, None, Falsifier(), lambda line: None)
    assert cert == "cert"
    assert certified_to * (1 - tol) <= lower <= certified_to
    if np.isfinite(falsified_from):
        assert cex["k"] == upper and falsified_from <= upper <= falsified_from * (1 + tol)
    else:
        assert upper == np.inf and cex is None


def test_each_certificate_of_a_search_starts_on_the_finest_grid_an_earlier_one_needed(monkeypatch):
    """The level passed to every certificate of a search is the largest refinement of the
    certificates found before it (any level is sound; the coarser ones failed there)."""

    class Cert:
        def __init__(self, level):
            self.cell_boxes = {"x1_edges": np.zeros(R.GRID[0] * 2**level + 1)}

    calls, finest = [], [0]

    def certified(pt, x0_set, effort, level, progress=None):
        calls.append((level, finest[0]))
        if pt.spread > 1.2:
            return None
        cert = Cert(max(level, 2 if pt.spread > 1.15 else 1 if pt.spread > 1.05 else 0))
        finest[0] = max(finest[0], M._grid_level(cert))
        return cert

    class Falsifier:
        def search(self, pt, previous=None):
            return {"k": pt.spread} if pt.spread >= 1.5 else None

    monkeypatch.setattr(M, "_certified", certified)
    lower, *_ = M._search(sj.paper_scenario("deadzone"), "spread", "layer", 1e-3, 0.02, None, Falsifier(), lambda line: None)
    assert 1.15 < lower <= 1.2 and len(calls) > 4
    assert all(level == before for level, before in calls) and calls[-1][0] == 2


@pytest.mark.parametrize(
    "plain_to, boxes_to",
    [(1.2, 1.26), (1.27, 1.27), (1.1, 1.2)],
    ids=["boxes certify the goal", "P at once certifies the goal", "the goal fails"],
)
def test_a_search_with_a_gap_goal_tries_the_goal_first(monkeypatch, plain_to, boxes_to):
    """With ``goal`` (gap_goal, boxes) the first certificate is tried at the knob value whose gap
    is the goal, rounded up to 4 digits, with the branch and bound's budget from the coarsest
    grid. Where boxes of P certify it the search stops there (the gap at most the goal); where P
    at once does, the bisection goes on above it; where it fails, the plain search follows. The
    consistency check then walks the boxes toward the counterexample (the plain search's: one
    certificate at the falsified value)."""
    calls = []

    class Cert:
        def __init__(self, n):
            self.boxes, self.cell_boxes = 2 * n - 1, {"x1_edges": np.zeros(R.GRID[0] + 1), "boxes": [{}] * n if n > 1 else ()}

    def certified(pt, x0_set, effort, level, progress=None):
        calls.append((pt.spread, effort.boxes) if effort.boxes == 1 else (pt.spread, effort.boxes, level))
        if pt.spread <= plain_to:
            return Cert(1)
        return Cert(3) if effort.boxes > 1 and pt.spread <= boxes_to else None

    class Falsifier:
        def search(self, pt, previous=None):
            return {"k": pt.spread, "x0": [0.0], "sample": 1, "width": 1.0, "band": 0.5} if pt.spread >= 1.3 else None

    monkeypatch.setattr(M, "_certified", certified)
    monkeypatch.setattr(M, "_boxes_check", lambda pt, x0_set, cex, effort=M.MAIN, progress=None: calls.append((pt.spread, "walk")) or None)
    tol, lines = 0.02, []
    search = lambda goal: M._search(sj.paper_scenario("deadzone"), "spread", "layer", 1e-3, tol, None, Falsifier(), lines.append, goal=goal)
    lower, cert, upper, cex = search((0.05, 64))
    goal, checked = calls[0][0], calls[-1][0]  # the falsified value before the tightening from the last exit
    assert 1.3 <= upper <= checked <= 1.3 * (1 + tol) and calls[0] == (goal, 64, R.REFINE) and goal == float(M.outward(checked * 0.95, 1))
    assert all(b == 1 for _, b in calls[1:-1]) and calls[-1] == (checked, "walk")  # then plain ones; the last: the consistency check
    said = [i for i, line in enumerate(lines) if line.startswith(f"check {checked:.4g}: ")]  # the check says it runs, and its end
    assert len(said) == 2 and "no certificate may hold" in lines[said[0]] and lines[said[1]].endswith("none holds, as it must be")
    if boxes_to >= goal > plain_to:
        assert lower == goal and len(calls) == 2 and any("yes, 3 boxes cover P (5 fixpoints)" in line for line in lines)
    elif plain_to >= goal:
        assert plain_to * (1 - tol) <= lower <= plain_to and "yes, P at once" in " ".join(lines)
    else:
        after = calls[1:-1]
        calls.clear()
        assert search(None)[0] == lower and calls[:-1] == after and calls[-1] == (checked, 1)  # the plain search, call for call


@pytest.mark.parametrize("bug", [False, True], ids=["sound", "a certificate at the falsified value"])
def test_the_consistency_check_beside_the_goal_guards_the_search(monkeypatch, bug):
    """With an executor ``side`` the consistency check (the walk of the boxes toward the
    counterexample) runs there while the goal's branch and bound runs here (a thread pool stands
    in for the second process): its answer still decides, and a box certified at the falsified
    value stops the search."""
    checks = []

    class Cert:
        boxes, status, lam1 = 5, "certified", 0.3
        cell_boxes = {"x1_edges": np.zeros(R.GRID[0] + 1), "boxes": [{}] * 3}

    def certified(pt, x0_set, effort, level, progress=None):
        assert effort.boxes > 1, "the check walks boxes: no plain certificate at the falsified value"
        return Cert() if pt.spread <= 1.26 else None

    def walk(pt, x0_set, cex, effort=M.MAIN, progress=None):
        checks.append((pt.spread, 0, threading.current_thread() is threading.main_thread()))
        return {"depth": 1, "status": "certified", "lam1": 0.3} if bug else None

    class Falsifier:
        def search(self, pt, previous=None):
            return {"k": pt.spread, "x0": [0.0], "sample": 1, "width": 1.0, "band": 0.5} if pt.spread >= 1.3 else None

    monkeypatch.setattr(M, "_certified", certified)
    monkeypatch.setattr(M, "_boxes_check", walk)
    search = lambda side: M._search(
        sj.paper_scenario("deadzone"), "spread", "layer", 1e-3, 0.02, None, Falsifier(), lambda line: None, goal=(0.05, 64), side=side
    )
    with concurrent.futures.ThreadPoolExecutor(1) as side:
        if bug:
            with pytest.raises(M.InconsistentMargin, match="certified \\(a box of P 1 halvings deep .* and falsified"):
                search(side)
        else:
            lower, _, upper, _ = search(side)
            assert lower == float(M.outward(checks[0][0] * 0.95, 1)) and upper <= checks[0][0]
    assert len(checks) == 1 and checks[0][1] == 0 and not checks[0][2]  # one check, in the side thread
    assert 1.3 <= checks[0][0] <= 1.3 * 1.02


def test_the_walk_toward_a_point_halves_boxes_that_hold_it_with_the_branch_and_bounds_own_pieces():
    """boxes_toward on a coarse grid where every fixpoint fails: P, then halves, each inside its
    parent, half its volume along one coordinate, holding the point; a point outside P is refused."""
    sc = sj.paper_scenario("deadzone")
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    point = lo + 0.3 * (hi - lo)
    lines = []
    walk = R.boxes_toward(sc, point, dt=1e-3, spread=1.3, depth=2, grid=(48, 12), refine=0, progress=lines.append)
    assert [b["depth"] for b in walk] == [0, 1, 2] and all(b["status"] == "undecided" for b in walk)
    assert lines == [f"{box} that holds the point: undecided" for box in ("P", "the box of 1/2 of P", "the box of 1/4 of P")]
    assert np.array_equal(walk[0]["lo"], lo) and np.array_equal(walk[0]["hi"], hi)
    for parent, child in zip(walk, walk[1:]):
        cut = np.flatnonzero((child["lo"] != parent["lo"]) | (child["hi"] != parent["hi"]))
        assert len(cut) == 1 and np.all(child["lo"] <= point) and np.all(point <= child["hi"])
        k = cut[0]
        assert (child["hi"][k] - child["lo"][k]) == pytest.approx(0.5 * (parent["hi"][k] - parent["lo"][k]))
    with pytest.raises(ValueError, match=r"^point=\[.*\] is invalid: give the flat parameters"):
        R.boxes_toward(sc, hi + 1.0, dt=1e-3, spread=1.3, depth=0, grid=(48, 12), refine=0)


def test_a_box_that_holds_the_counterexample_and_certifies_is_an_inconsistent_margin(monkeypatch):
    """A planted bug specific to the branch and bound (a box smaller than P certifies where P
    fails): the walk of the boxes that hold the counterexample's parameters (from P on the
    finest grid) finds it and the margin stops; the plain check (P at once) would not have met it."""
    sc = sj.paper_scenario("deadzone")
    pt = M.point(sc, "spread", 1.3, 1e-3, None)
    names, lo, hi = R._coordinates(sc, R.true_sets(sc, 1.3, ()))
    cex = {"params": dict(zip(names, lo + 0.3 * (hi - lo))), "x0": [0.0, 0.0], "sample": 9, "width": 0.5, "band": 0.368}
    real, starts, runs = R._one_box, [], {}

    def one_box(sts, sets, region, b1, shape, refine, max_items, start=0):
        starts.append(start)
        _, a, b = R._coordinates(sc, sets)
        key = (a.tobytes(), b.tobytes())  # the walks meet P three times: its fixpoint runs once
        out = runs[key] = runs.get(key) or real(sts, sets, region, b1, (48, 12), 0, max_items, 0)
        if np.any((b - a) < 0.99 * (hi - lo)):  # the bug: any box smaller than P certifies
            out = {**out, "status": "certified", "lam1": 0.3, "lam2": 0.3}
        return out

    monkeypatch.setattr(R, "_one_box", one_box)
    found = M._boxes_check(pt, "layer", cex)
    assert found is not None and found["depth"] == 1 and found["status"] == "certified"
    assert starts[0] == R.REFINE  # P, too, on the finest grid, as the goal's branch and bound runs every box
    with pytest.raises(M.InconsistentMargin, match=r"certified \(a box of P 1 halvings deep that holds its parameters"):
        M.check_consistent(lambda k: M._boxes_check(M.point(sc, "spread", k, 1e-3, None), "layer", cex), 1.3, cex)
    assert R.boxes_toward(sc, lo + 0.3 * (hi - lo), dt=1e-3, spread=1.3, depth=0)[-1]["status"] == "undecided"  # P itself


def test_the_falsified_bound_is_tightened_last_each_search_continuing_from_the_last_exit(monkeypatch):
    """The walk up and the first bisection search plainly (no previous exit), so the certificates'
    bisection is the plain search's; then the falsified bound comes down, every falsification
    handed the latest exit found, to a bound no higher than the first."""
    seen = []

    class Falsifier:
        def search(self, pt, previous=None):
            seen.append((pt.spread, None if previous is None else previous["k"]))
            return {"k": pt.spread, "x0": [0.0], "sample": 1, "width": 1.0, "band": 0.5} if pt.spread >= 1.3 else None

    monkeypatch.setattr(M, "_certified", lambda pt, x0_set, *effort: "cert" if pt.spread <= 1.2 else None)
    lower, _, upper, cex = M._search(sj.paper_scenario("deadzone"), "spread", "layer", 1e-3, 0.02, None, Falsifier(), lambda line: None)
    first = next(i for i, (_, prev) in enumerate(seen) if prev is not None)
    plain = [k for k, _ in seen[:first] if k >= 1.3]
    assert plain and len(seen) > first + 2 and upper <= min(plain) and cex["k"] == upper and upper >= 1.3
    last = min(plain)
    for k, prev in seen[first:]:
        assert prev == last and lower < k  # the latest exit; above the certified bound
        last = k if k >= 1.3 else last


# The backlash margin's counterexample at spread 1.3135 before the falsifier continued from its
# previous exits (a vertex of P(1.3135), its start on the layer): the input of the test below.
EXIT_1_3135 = {
    "x0": [2.5840667567927618, -0.04429850639691746],
    "params": {
        "a1": 0.802978515625, "a2": 4.1895751953125, "a3": 41.099732666015626, "nu": 0.802978515625, "c_r": 0.1197021484375,
        "c_l": -0.1197021484375, "b_r1": 0.0802978515625, "b_r2": 0.1197021484375, "b_l1": 0.0802978515625, "b_l2": 0.1197021484375,
    },
}  # fmt: skip


def test_the_continuation_finds_the_backlash_exit_the_plain_search_missed():
    """That exit projected onto P(1.31): a search of 256 runs near it finds a trajectory that
    leaves the band at 1.31, replayed in float64 with its parameters inside P(1.31) and its start
    in the layer (the audit's miss: 4,096 runs without the continuation said no at 1.309)."""
    sc = sj.paper_scenario("backlash")
    pt = M.point(sc, "spread", 1.31, 1e-3)
    cex = M._Falsifier("layer", 0, 256, M.HORIZON).search(pt, EXIT_1_3135)
    assert cex is not None and cex["width"] > cex["band"] * (1 + M.EXCESS_RTOL)
    nom, rad = M.flat_nominal_radius(sc.uncertain_params())
    flat = np.array([cex["params"][k] for k in M.flat_names(sc.uncertain_params())])
    assert np.all(np.abs(flat - nom) <= 1.31 * rad * (1 + 1e-12))
    assert M._Falsifier("layer", 0, 256, M.HORIZON).in_x0(pt, np.asarray(cex["x0"]), flat)


@pytest.mark.parametrize("stop_at", [1, 3, 6])
def test_a_search_interrupted_resumes_from_its_kept_steps_and_ends_as_an_uninterrupted_one(monkeypatch, stop_at):
    """Ctrl-C after ``stop_at`` certificates: every falsification and certificate finished is in
    ``keep``; the same search with that ``keep`` computes only the rest (no step twice) and returns
    the same bounds, certificate and log lines, the branch and bound's progress lines included."""
    calls, falsified = [], []

    class Cert:
        boxes, status, lam1 = 5, "certified", 0.3
        cell_boxes = {"x1_edges": np.zeros(R.GRID[0] + 1), "boxes": [{}] * 3}

    def certified(pt, x0_set, effort, level, progress=None):
        calls.append((pt.spread, effort.boxes, level))
        if stop_at is not None and len(calls) == stop_at:
            raise KeyboardInterrupt
        if progress is not None:
            progress(f"box of mass 0.5 at {pt.spread:.4g}: certified")
        return Cert() if pt.spread <= (1.26 if effort.boxes > 1 else 1.2) else None

    class Falsifier:
        def search(self, pt, previous=None):
            falsified.append(pt.spread)
            return {"k": pt.spread, "x0": [0.0], "sample": 1, "width": 1.0, "band": 0.5} if pt.spread >= 1.37 else None

    monkeypatch.setattr(M, "_certified", certified)
    monkeypatch.setattr(
        M, "_boxes_check", lambda pt, x0_set, cex, effort=M.MAIN, progress=None: calls.append((pt.spread, "walk", 0)) or None
    )
    search = lambda keep, log: M._search(
        sj.paper_scenario("deadzone"), "spread", "layer", 1e-3, 0.02, None, Falsifier(), log, goal=(0.01, 64), steps=M._Steps(keep)
    )
    keep, first, resumed, plain = {}, [], [], []
    with pytest.raises(KeyboardInterrupt):
        search(keep, first.append)
    assert len(keep) == stop_at - 1 + len(falsified) and all("/" not in k and " " not in k for k in keep)  # file-name safe
    done = set(calls[: stop_at - 1])
    calls.clear(), falsified.clear()
    stop_at_was, stop_at = stop_at, None
    result = search(keep, resumed.append)
    assert not done & set(calls)  # nothing finished is computed again
    again = calls.copy()
    calls.clear(), falsified.clear()
    expected = search({}, plain.append)
    assert result[0] == expected[0] and result[2:] == expected[2:] and result[1] is not None
    assert resumed == plain and any(line.startswith("  box of mass") for line in plain)
    assert len(again) == len(calls) - (stop_at_was - 1)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: the check runs after the search")
def test_a_certificate_in_the_second_process_is_the_one_computed_here():
    """The consistency check's process (spawned: its own JAX) gets the knob value by pickle and
    returns the same certificate as this process."""
    pt = M.point(sj.paper_scenario("deadzone"), "spread", 1.0, DT, None)
    with M._beside(64, True) as side:
        there = side.submit(M._certified, pt, "layer", M.MAIN, 0).result()
    here = M._certified(pt, "layer", M.MAIN, 0)
    assert there.status == here.status == "certified"
    assert (there.cells, there.lam1, there.lam2) == (here.cells, here.lam1, here.lam2)
    assert np.array_equal(there.cell_boxes["reach"], here.cell_boxes["reach"])
    for boxes, wanted in ((1, True), (64, False)):
        with M._beside(boxes, wanted) as side:
            assert side is None


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"knob": "rho"}, "knob="),
        ({"x0_set": "box"}, "x0_set="),
        ({"tol": 0}, "tol="),
        ({"dt": -1.0}, "dt="),
        ({"dt": "1e-3"}, "dt="),
        ({"dt": True}, "dt="),
        ({"settings": {"budget": 512}}, r"^settings=\{'budget': 512\} is invalid: give an sj.MarginSettings"),
        ({"keep": [1]}, r"^keep=\[1\] is invalid: give a mapping"),
        # NumPy scalars are numbers (as sj.certify takes them): the first bad input named is the next one
        ({"dt": np.float32(1e-3), "tol": np.float64(0.01), "x0_set": "box"}, "^x0_set='box' is invalid"),
        (
            {"dt": np.float32(2e-3), "settings": sj.MarginSettings(horizon=np.float32(1e-3))},
            r"^horizon=0.001 is invalid: give the simulated time in s, at least dt = 0.002",
        ),
        ({"knob": "dt", "dt": 1.0}, r"^dt=1.0 is invalid: give a dt value in \(0, 0.05\]$"),  # the design value, where the walk starts
    ],
)
def test_margin_refuses_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.margin(sj.paper_scenario("deadzone"), **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"grid": (8,)}, r"^grid=\(8,\) is invalid: give \(cells along x1, cells along s\), two integers >= 2$"),
        ({"grid": (8.5, 4)}, r"^grid=\(8.5, 4\) is invalid"),  # not truncated to 8
        ({"grid": (8, 4, 2)}, r"^grid=\(8, 4, 2\) is invalid"),
        ({"grid": "8x4"}, r"^grid='8x4' is invalid"),
        ({"grid": (8, 1)}, r"^grid=\(8, 1\) is invalid"),
        ({"max_items": 0}, r"^max_items=0 is invalid: use an integer >= 1$"),
        ({"refine": 1.0}, r"^refine=1.0 is invalid: use an integer >= 0$"),
        ({"boxes": 0}, r"^boxes=0 is invalid: use an integer >= 1$"),
    ],
)
def test_certify_layer_refuses_bad_settings_in_one_line(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.certify_layer(sj.paper_scenario("deadzone"), dt=1e-3, **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"budget": 10}, "^budget=10 is invalid: give an integer >= 128"),
        ({"boxes": 0}, "^boxes=0 is invalid"),
        ({"boxes": 2.0}, "^boxes=2.0 is invalid"),
        ({"boxes": "many"}, r"^boxes='many' is invalid: give an integer >= 1 or \"auto\""),
        ({"gap_goal": 0.0}, "^gap_goal=0.0 is invalid"),
        ({"sensitivity_tol": 1}, "^sensitivity_tol=1 is invalid"),
        ({"seed": -1}, "^seed=-1 is invalid"),
        ({"sensitivity": 1}, "^sensitivity=1 is invalid: give True or False"),
        ({"check_process": "yes"}, "^check_process='yes' is invalid"),
        ({"horizon": np.inf}, "^horizon=inf is invalid"),
        ({"probability_draws": 0}, "^probability_draws=0 is invalid"),
    ],
)
def test_margin_settings_refuse_bad_values_when_made(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.MarginSettings(**kwargs)
    ok = sj.MarginSettings(budget=np.int64(512), horizon=np.float32(2.0))  # NumPy numbers, stored as Python's
    assert (type(ok.budget), type(ok.horizon), ok.budget) == (int, float, 512)
    dz, bl = sj.paper_scenario("deadzone"), sj.paper_scenario("backlash")
    assert (ok.boxes, ok.fixpoints(bl), ok.fixpoints(dz), sj.MarginSettings(boxes=np.int64(8)).fixpoints(dz)) == (
        "auto",
        M.AUTO_BOXES,
        1,
        8,
    )
    assert ok.fixpoints(sj.paper_scenario("backlash", theta_rule="constant")) == 1  # constant theta: no adaptive DOWN bound


def test_a_knob_is_one_class_and_the_margin_reads_its_words_label_and_limit():
    """A user's knob (here the eta of the reaching condition) gives the closed loop at each value
    and names itself in the headline and the summary; a subclass without ``at`` cannot be made."""
    from sandwich_jax.knobs import Knob, knob_of

    class Eta(Knob):
        name, words, label, limit = "eta", "for the reaching rate eta", "eta [1/s]", 1.0

        def start(self, sc, dt):
            return sc.eta

        def at(self, sc, k, dt, only=None):
            return dataclasses.replace(sc, eta=k), dt, 1.0, ()

    sc = sj.paper_scenario("deadzone")
    pt = M.point(sc, Eta(), 0.5, 1e-3, None)
    assert pt.sc.eta == 0.5 and pt.dt == 1e-3 and pt.spread == 1.0 and Eta().start(sc, 1e-3) == sc.eta == 0.01
    assert knob_of("dt").at(sc, 2e-3, 1e-3) == (sc, 2e-3, 1.0, ()) and knob_of("spread").at(sc, 1.3, 1e-3, "a1")[3] == (("a1", 1.3),)
    m = sj.Margin(
        knob=Eta(), x0_set="layer", lower=0.025, upper=float("inf"), lower_certificate=None, counterexample=None,
        sensitivity={}, probability=[], band=0.368, dt=1e-3, tol=0.01, seconds=0.0, settings={},
    )  # fmt: skip
    assert m.headline() == "certified up to 0.025 for the reaching rate eta; no trajectory left the layer up to 1"
    assert (m.summary()["knob"], m.summary()["knob_label"]) == ("eta", "eta [1/s]")

    class NoAt(Knob):
        name, words, label, limit = "none", "", "", 1.0

        def start(self, sc, dt):
            return 1.0

    with pytest.raises(TypeError, match="abstract"):
        NoAt()
    with pytest.raises(ValueError, match=r"knob='rho' is invalid: use one of \('spread', 'dt', 'theta'\) or an instance of a Knob"):
        knob_of("rho")


def test_margin_summary_is_strict_json_when_nothing_was_certified_or_falsified():
    m = sj.Margin(
        knob="spread", x0_set="layer", lower=float("nan"), upper=float("inf"), lower_certificate=None, counterexample=None,
        sensitivity={"a1": (float("nan"), float("inf"))}, probability=[], band=0.368, dt=1e-3, tol=0.01, seconds=0.0, settings={},
    )  # fmt: skip
    s = json.loads(json.dumps(m.summary(), allow_nan=False))
    assert s["lower"] is None and s["upper"] is None and s["gap"] is None
    assert "not certified" in m.headline() and "no trajectory left" in m.headline()


@pytest.mark.slow  # about 2 min: the whole margin along dt (its parts have fast tests above)
def test_margin_along_dt_brackets_a_certified_and_a_falsified_period():
    sc = sj.paper_scenario("deadzone")
    settings = sj.MarginSettings(budget=512, sensitivity=False, probability_points=2, probability_draws=200)
    m = sj.margin(sc, knob="dt", tol=0.05, settings=settings)
    assert m.lower < m.upper and m.gap <= 0.1
    assert m.lower_certificate["status"] == "certified" and m.lower_certificate["dt"] == pytest.approx(m.lower)
    assert m.counterexample["dt"] == pytest.approx(m.upper) and m.counterexample["width"] > m.band
    json.dumps(m.summary(), allow_nan=False)


def test_a_search_not_certified_at_the_design_value_looks_below_it_only_at_knob_values(monkeypatch):
    """theta at a long period: the design value fails, the certificates' bisection goes below it,
    and every value it tries is one the laws take ((3.15), (4.5): theta > 1), never theta <= 1."""
    tried = []

    class Falsifier:
        def search(self, pt, previous=None):
            return {"k": 1.0, "x0": [0.0], "sample": 1, "width": 1.0, "band": 0.5}  # every value fails

    def certified(pt, x0_set, *effort):
        tried.append(pt.sc.controller.theta[0])  # at(k) made the law: it refuses theta <= 1
        return None

    monkeypatch.setattr(M, "_certified", certified)
    sc = sj.paper_scenario("backlash")
    lower, cert, upper, _ = M._search(sc, "theta", "layer", 0.5, 0.02, None, Falsifier(), lambda line: None)
    assert cert is None and np.isnan(lower) and upper == sc.controller.theta[0]
    assert len(tried) > 3 and all(1.0 < t <= upper for t in tried) and min(tried) < 1.01


def test_each_knob_moves_only_its_own_setting():
    sc = sj.paper_scenario("backlash")
    spread, dt, theta = (M.point(sc, knob, 1.5 if knob != "dt" else 2e-3, 1e-3, None) for knob in KNOBS)
    assert (spread.spread, spread.dt, spread.sc.controller.theta) == (1.5, 1e-3, sc.controller.theta)
    assert (dt.spread, dt.dt, dt.sc.controller.theta) == (1.0, 2e-3, sc.controller.theta)
    assert (theta.spread, theta.dt, theta.sc.controller.theta) == (1.0, 1e-3, (1.5, 1.5))
    single = M.point(sc, "spread", 2.0, 1e-3, "b_r")
    nom, rad = M.flat_nominal_radius(sc.uncertain_params())
    scale = single.scale()
    names = M.flat_names(sc.uncertain_params())
    assert all(scale[i] == (2.0 if n.startswith("b_r") else 1.0) for i, n in enumerate(names))


def test_the_headline_rounds_the_proven_bound_down_and_the_falsified_value_up():
    m = sj.Margin(
        knob="spread", x0_set="layer", lower=1.2999, upper=1.30001, lower_certificate=None,
        counterexample={"x0": [0.1, 0.2], "sample": 7, "width": 0.4, "band": 0.368}, sensitivity={}, probability=[],
        band=0.368, dt=1e-3, tol=0.01, seconds=0.0, settings={},
    )  # fmt: skip
    assert "certified up to 1.299 times" in m.headline() and "leaves the layer at 1.301 " in m.headline()


_ON_DEVICES = """
import hashlib, json
import jax
import sandwich_jax as sj
cert = sj.certify_layer(sj.paper_scenario("deadzone"), dt=2e-3, grid=(48, 12), refine=0)
reach = hashlib.sha256(cert.cell_boxes["reach"].tobytes()).hexdigest()
print(json.dumps([jax.device_count(), cert.status, cert.lam1, cert.lam2, cert.cells, reach]))
"""


@pytest.mark.slow  # fast twins: test_identity's run on one device and on all; the fixpoint's kernel runs on one device (_reach._kernel)
def test_a_layer_certificate_is_the_same_on_one_and_on_two_devices():
    """The fixpoint's answer does not depend on how many devices JAX splits the host into: the
    same script in this process (one device per core) and in a fresh one with a single device."""
    import contextlib
    import io

    if jax.device_count() < 2:
        pytest.skip("one device here: the two-device side needs two cores")
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "1", "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", _ON_DEVICES], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        exec(_ON_DEVICES, {})
    one, here = (json.loads(text.strip().splitlines()[-1]) for text in (done.stdout, printed.getvalue()))
    assert one[0] == 1 and here[0] >= 2
    assert one[1:] == here[1:] and one[1] == "certified"
