"""Interval inclusions and the sound bounds h_M, g_m, g_M, sigma_M, rho_M over Q x P (3.12)-(3.14)."""

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from cases import measure, unit_deviations
from hypothesis import given, strategies as st

import sandwich_jax as sj

FUNCTIONS = {
    "robot h": lambda x: -1.1 * x[1] + 3.5 * x[1] ** 2 * jnp.cos(x[0]) - 34.3 * jnp.sin(x[0]),
    "polynomial": lambda x: x[0] ** 3 - 2.0 * x[0] * x[1] + x[1] ** 2 - x[0] ** 4 / (1.0 + x[1] ** 2),
    "transcendental": lambda x: jnp.exp(-x[0]) * jnp.tanh(x[1]) + jnp.abs(x[0] - x[1]) + jnp.sqrt(1.0 + x[0] ** 2),
    "piecewise": lambda x: jnp.where(x[0] > 0, jnp.sin(3 * x[0]), jnp.cos(x[1])) + jnp.maximum(x[0], x[1]) - jnp.minimum(x[0], 0.2),
    "wide trig": lambda x: jnp.sin(x[0]) * jnp.cos(x[1]) + jnp.cos(2.0 * x[0] + x[1]),
    "powers and booleans": lambda x: x[0] ** 0 * x[1] + (x[0] > 0) * x[1] - x[1] ** 3 + 0.0 * x[0],
    # a user's plant: Coulomb friction, a pendulum on a cart's angle, special functions
    "friction and special": lambda x: (
        -0.4 * jnp.sign(x[1]) + jnp.sinh(0.5 * x[0]) - jax.scipy.special.erf(2 * x[1]) * jnp.arctan2(x[1], x[0])
    ),
    "tan": lambda x: jnp.tan(0.3 * x[0]) * x[1],  # a pole at |x0| = 5.24: most boxes hold none
}
# Compiled once per function, for every example hypothesis draws.
INCLUSIONS = {name: jax.jit(sj.maths.inclusion(f)) for name, f in FUNCTIONS.items()}
VALUES = {name: jax.jit(jax.vmap(f)) for name, f in FUNCTIONS.items()}


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
@given(centre=st.tuples(st.floats(-4, 4), st.floats(-4, 4)), half=st.tuples(st.floats(0, 3.5), st.floats(0, 3.5)))
def test_inclusion_contains_every_sampled_value(name, centre, half):
    lo = np.array(centre) - np.array(half)
    hi = np.array(centre) + np.array(half)
    u = np.random.default_rng(0).random((4000, 2))
    corners = np.array([[a, b] for a in (0, 1) for b in (0, 1)])
    pts = lo + np.vstack([u, corners]) * (hi - lo)
    with jax.enable_x64(True):
        box = INCLUSIONS[name](sj.maths.Interval(jnp.asarray(lo), jnp.asarray(hi)))
        vals = np.asarray(VALUES[name](jnp.asarray(pts)))
    tol = 1e-9 * (1 + np.abs(vals).max())
    assert np.all(vals >= float(box.lo) - tol) and np.all(vals <= float(box.hi) + tol)


def test_inclusion_matches_immrax_natural_inclusion():
    immrax = pytest.importorskip("immrax", reason="the cross-check needs the extra: pip install -e '.[test,crosscheck]'")
    f = FUNCTIONS["robot h"]
    rng = np.random.default_rng(5)
    lo = rng.uniform(-3, 3, (200, 2))
    hi = lo + rng.uniform(0, 2.5, (200, 2))
    ours = jax.jit(jax.vmap(lambda a, b: sj.maths.inclusion(f)(sj.maths.Interval(a, b))))(
        jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    )
    natif = immrax.natif(f)
    theirs = jax.jit(jax.vmap(lambda a, b: (lambda r: (r.lower, r.upper))(natif(immrax.interval(a, b)))))
    t_lo, t_hi = theirs(jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))
    np.testing.assert_allclose(np.asarray(ours.lo), np.asarray(t_lo), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ours.hi), np.asarray(t_hi), rtol=1e-5, atol=1e-5)


def test_tan_is_the_whole_line_exactly_over_boxes_that_hold_a_pole():
    """Against poles located in 50-digit arithmetic: a box holding one gives (-inf, inf) (tan takes
    every value there); one that holds none a finite enclosure, tight to the sampled range."""
    rng = np.random.default_rng(3)
    lo = rng.uniform(-10, 10, 3000)
    hi = lo + rng.choice([1e-3, 0.3, 2.0, 4.0], 3000) * rng.random(3000)
    with jax.enable_x64(True):
        box = jax.jit(jax.vmap(sj.maths.inclusion(jnp.tan)))(sj.maths.Interval(jnp.asarray(lo), jnp.asarray(hi)))
    whole = np.isinf(np.asarray(box.lo)) & np.isinf(np.asarray(box.hi))
    mpmath.mp.dps = 50
    poles = np.array(
        [mpmath.floor(mpmath.mpf(b) / mpmath.pi - 0.5) >= mpmath.ceil(mpmath.mpf(a) / mpmath.pi - 0.5) for a, b in zip(lo, hi)]
    )
    assert 0.1 < poles.mean() < 0.9
    np.testing.assert_array_equal(whole, poles)
    t = np.linspace(0, 1, 200)
    vals = np.tan(lo[~poles, None] + t * (hi - lo)[~poles, None])
    np.testing.assert_allclose(np.asarray(box.lo)[~poles], vals.min(1), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(box.hi)[~poles], vals.max(1), rtol=1e-12, atol=1e-12)


def test_atan2_covers_the_branch_cut_and_is_tight_away_from_it():
    """Boxes x + iy around the origin: [-pi, pi] where the box touches x <= 0, y = 0; elsewhere the
    enclosure is the sampled range of angles (at most 1e-9 wider)."""
    rng = np.random.default_rng(4)
    lo = rng.uniform(-2, 2, (3000, 2))
    hi = lo + rng.uniform(0, 1.5, (3000, 2))
    with jax.enable_x64(True):
        box = jax.jit(jax.vmap(sj.maths.inclusion(lambda y, x: jnp.arctan2(y, x))))(
            *(sj.maths.Interval(jnp.asarray(lo[:, k]), jnp.asarray(hi[:, k])) for k in (0, 1))
        )
    b_lo, b_hi = np.asarray(box.lo), np.asarray(box.hi)
    u = np.linspace(0, 1, 60)
    y = lo[:, 0, None, None] + u[None, :, None] * (hi - lo)[:, 0, None, None]
    x = lo[:, 1, None, None] + u[None, None, :] * (hi - lo)[:, 1, None, None]
    angles = np.arctan2(y, x).reshape(3000, -1)
    assert np.all(angles >= b_lo[:, None] - 1e-12) and np.all(angles <= b_hi[:, None] + 1e-12)  # float rounding aside
    cut = (lo[:, 1] <= 0) & (lo[:, 0] <= 0) & (hi[:, 0] >= 0)
    assert 0.05 < cut.mean() < 0.9
    assert np.all(b_lo[cut] == -np.pi) and np.all(b_hi[cut] == np.pi)
    assert np.all(angles[cut].max(1) - angles[cut].min(1) > np.pi)  # the samples jump across the cut there
    np.testing.assert_allclose(b_lo[~cut], angles[~cut].min(1), atol=1e-9)
    np.testing.assert_allclose(b_hi[~cut], angles[~cut].max(1), atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_outward_rounding_of_the_user_plant_rules_contains_the_exact_value(dtype):
    """At points, where an enclosure is only its rounding: outward contains the 50-digit value."""
    rules = {
        "tan": (jnp.tan, mpmath.tan, 20),
        "sinh": (jnp.sinh, mpmath.sinh, 30),
        "erf": (jax.scipy.special.erf, mpmath.erf, 5),
        "arctan2": (lambda x: jnp.arctan2(x, 0.7), lambda x: mpmath.atan2(x, mpmath.mpf(float(dtype(0.7)))), 5),
    }
    mpmath.mp.dps = 50
    for name, (f, exact, scale) in rules.items():
        x = np.random.default_rng(1).uniform(-scale, scale, 400).astype(dtype)
        with jax.enable_x64(True):
            box = jax.jit(jax.vmap(sj.maths.inclusion(f, rounding="outward")))(sj.maths.Interval(jnp.asarray(x), jnp.asarray(x)))
        for xi, a, b in zip(x, np.asarray(box.lo), np.asarray(box.hi)):
            e = exact(mpmath.mpf(float(xi)))
            assert mpmath.mpf(float(a)) <= e <= mpmath.mpf(float(b)), (name, xi)


def test_inclusion_refuses_unknown_primitives_with_a_clear_message():
    with pytest.raises(NotImplementedError, match="bound="):
        sj.maths.inclusion(lambda x: jax.lax.erf_inv(x))(sj.maths.Interval(jnp.float32(0.1), jnp.float32(0.2)))


def _random_boxes(rng, n, count, scale):
    centre = rng.uniform(-1, 1, (count, n)) * scale
    half = rng.uniform(0, 0.3, (count, n)) * rng.choice([0.1, 1.0], (count, n))
    return centre - half, centre + half


@pytest.mark.parametrize("plant", [sj.robot_arm(), sj.jerk_duffing()], ids=lambda p: p.name)
def test_plant_bounds_are_sound_over_Q_and_P(plant):
    rng = np.random.default_rng(6)
    n, names = plant.order, [k for k, _ in plant.params]
    sets = plant.param_sets
    p_lo = np.array([float(sets[k].lo) for k in names])
    p_hi = np.array([float(sets[k].hi) for k in names])
    c = rng.uniform(0.1, 2.0, n)
    lo, hi = _random_boxes(rng, n, 300, scale=2.0)
    with jax.enable_x64(True):
        b = jax.jit(jax.vmap(lambda a, z: sj.maths.plant_bounds(plant, a, z, c, p_lo, p_hi)))(lo, hi)
        m = 400
        xs = lo[:, None, :] + (0.5 + 0.5 * unit_deviations(rng, (300, m, n))) * (hi - lo)[:, None, :]
        ps = p_lo + (0.5 + 0.5 * unit_deviations(rng, (300, m, len(names)))) * (p_hi - p_lo)
        as_dict = lambda pv: {k: pv[j] for j, k in enumerate(names)}
        ev = jax.jit(jax.vmap(jax.vmap(lambda x, pv: (plant.h(x, as_dict(pv)), plant.g(x, as_dict(pv))))))
        h, g = map(np.asarray, ev(jnp.asarray(xs), jnp.asarray(ps)))
    tol = 1e-9
    assert np.all(np.abs(h).max(1) <= np.asarray(b.h_M) + tol)
    assert np.all(g.max(1) <= np.asarray(b.g_M) + tol) and np.all(g.min(1) >= np.asarray(b.g_m) - tol)
    sigma = (np.abs(xs[..., 1:]) * c[:-1]).sum(-1).max(1)
    assert np.all(sigma <= np.asarray(b.sigma_M) + tol)


ROBOT_TIGHTNESS = 1.05  # stated factor: interval h_M <= 1.05 x the sampled maximum of |h| over Q x P


def test_robot_interval_bound_is_not_absurdly_loose():
    """Over the boxes the Section 5 sensors produce, the natural inclusion is close to the truth."""
    plant = sj.robot_arm()
    sc = sj.paper_scenario("backlash")
    names = [k for k, _ in plant.params]
    p_lo = np.array([float(plant.param_sets[k].lo) for k in names])
    p_hi = np.array([float(plant.param_sets[k].hi) for k in names])
    rng = np.random.default_rng(7)
    x = np.stack([rng.uniform(-1.5, 1.5, 400), rng.uniform(-1.0, 1.0, 400)], 1)
    _, lo, hi = measure(x, 1.0, 0.7, 0.1, 0.1, 0.1, 0.1, 0.015, 0.015)
    with jax.enable_x64(True):
        h_M = np.asarray(jax.jit(jax.vmap(lambda a, z: sj.maths.plant_bounds(plant, a, z, sc.c, p_lo, p_hi).h_M))(lo, hi))
        g1 = np.linspace(0, 1, 25)
        grid = np.stack(np.meshgrid(g1, g1, indexing="ij"), -1).reshape(-1, 2)
        corners = np.array(np.meshgrid(*[[0, 1]] * 3, indexing="ij")).reshape(3, -1).T
        xs = lo[:, None, :] + grid[None] * (hi - lo)[:, None, :]
        ps = p_lo + corners * (p_hi - p_lo)  # |h| is linear in p: its maximum is at a vertex of P
        hv = jax.jit(jax.vmap(jax.vmap(jax.vmap(lambda xx, pv: plant.h(xx, dict(zip(names, pv))), (None, 0)), (0, None)), (0, None)))
        sampled = np.abs(np.asarray(hv(jnp.asarray(xs), jnp.asarray(ps)))).max(axis=(1, 2))
    ratio = h_M / sampled
    assert np.all(ratio >= 1 - 1e-12), "the bound must not be below the sampled maximum"
    assert ratio.max() <= ROBOT_TIGHTNESS, f"interval bound is {ratio.max():.2f}x the sampled maximum"


def _floorless(x, up: bool, k: int = 1):
    """The mutant: ``_interval.toward`` without its floor at the smallest normal number."""
    for _ in range(k):
        x = jnp.nextafter(x, jnp.asarray(jnp.inf if up else -jnp.inf, jnp.result_type(x)))
    return x


def _flush_probes() -> list[bool]:
    """Bounds of products whose true value is subnormal, computed under jit (where XLA flushes it
    to zero): round_up/round_down, the interval rule of a product outward and inward, and
    ``_bounds.directed``, in float32 and float64. Each entry: whether the bound holds against the
    exact product."""
    from fractions import Fraction

    from sandwich_jax import _bounds, _interval

    held = []
    for dtype, a, b in ((np.float32, 1e-30, 1e-10), (np.float64, 1e-200, 1e-120)):
        with jax.enable_x64(dtype == np.float64):
            a, b = dtype(a), dtype(b)
            exact = Fraction(float(a)) * Fraction(float(b))  # 1e-40, 1e-320: below the smallest normal
            up, down = jax.jit(lambda x, y: (_interval.round_up(x * y), _interval.round_down(-(x * y))))(a, b)
            box = jax.jit(_interval.inclusion(lambda x, y: x * y, "outward"))(_interval.Interval(a, a), _interval.Interval(b, b))
            g = jax.jit(lambda x, y: (_bounds.directed(x * y, "outward", True), _bounds.directed(-(x * y), "outward", False)))(a, b)
            held += [Fraction(float(up)) >= exact, Fraction(float(down)) <= -exact]
            held += [Fraction(float(box.lo)) <= exact <= Fraction(float(box.hi))]
            # inward: inside the exact value's range, or empty (NaN) where no float interval is
            inner = jax.jit(_interval.inclusion(lambda x, y: x * y, "inward"))(_interval.Interval(a, a), _interval.Interval(b, b))
            held += [bool(np.isnan(inner.lo)) or exact <= Fraction(float(inner.lo)) <= Fraction(float(inner.hi)) <= exact]
            held += [Fraction(float(g[0])) >= exact, Fraction(float(g[1])) <= -exact]
    return held


def test_outward_rounding_survives_flush_to_zero_under_jit():
    assert all(_flush_probes())


def test_mutant_outward_rounding_without_the_floor_is_caught(monkeypatch):
    from sandwich_jax import _interval

    flushed = [jax.jit(lambda x, y: x * y)(np.float32(1e-30), np.float32(1e-10))]
    with jax.enable_x64(True):
        flushed.append(jax.jit(lambda x, y: x * y)(1e-200, 1e-120))
    if any(float(f) != 0.0 for f in flushed):
        pytest.skip("this backend keeps subnormal products: the mutant is harmless here")
    monkeypatch.setattr(_interval, "toward", _floorless)  # the probes jit fresh functions: they trace the mutant
    assert not any(_flush_probes())  # every probe, in float32 and float64
