"""The laws of Theorems 3 and 4 against the paper's own claims, on many random and worst cases.

The reaching condition s' sign(s) <= -eta is checked with s' computed from the TRUE plant and the
TRUE actuator output, for states anywhere in the box Q the law sees (its corners included) and
true parameters anywhere in their sets (vertices included).
"""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import measure, unit_deviations

import sandwich_jax as sj
from sandwich_jax._laws import observe_engagement

N = 4000


def _scenario(plant_name, actuator, **kw):
    if plant_name == "robot_arm":
        return sj.paper_scenario(actuator, **kw)
    c, x0 = (1.0, 2.0, 1.0), (0.5, 0.0, 0.0)
    return sj.make_scenario(sj.jerk_duffing(), sj.paper_scenario(actuator).actuator, c=c, x0=x0, eta=0.05, **kw)


def _true_values(rng, sets, shape):
    """{name: array} true values of scalar Uncertain sets, a third of them at vertices."""
    return {k: float(u.nominal) + float(u.radius) * unit_deviations(rng, shape) for k, u in sets.items()}


def _states_consistent_with_y(rng, sc):
    """Random outputs y and, for each, states anywhere in Q(y): corners of Q and random points."""
    n = sc.order
    x_meas = rng.uniform(-1.2, 1.2, (N, n)) * rng.choice([0.08, 0.4, 1.0], (N, n))
    b_r = np.asarray(sc.sensors.b_r.nominal) + np.asarray(sc.sensors.b_r.radius) * unit_deviations(rng, (N, n))
    b_l = np.asarray(sc.sensors.b_l.nominal) + np.asarray(sc.sensors.b_l.radius) * unit_deviations(rng, (N, n))
    y, lo, hi = measure(
        x_meas,
        np.array(sc.sensors.m_r),
        np.array(sc.sensors.m_l),
        b_r,
        b_l,
        *(np.asarray(u.nominal) for u in (sc.sensors.b_r, sc.sensors.b_l)),
        sc.sensors.b_r.radius,
        sc.sensors.b_l.radius,
    )
    # Any x in Q is produced by some breakpoints in the sets: the true state may be anywhere in Q.
    x = lo + (0.5 + 0.5 * unit_deviations(rng, (N, n), vertex_share=0.5)) * (hi - lo)
    return y, x


@functools.partial(jax.jit, static_argnums=0)
def _commands(sc, y, state):
    return jax.vmap(lambda yy, st: sc.controller.step(st, yy, sc)[0])(y, state)


def _law(sc, y, state):
    """The commands v of the law for outputs y and observer states, in float64."""
    with jax.enable_x64(True):
        return np.asarray(_commands(sc, y, state))


def _controller_states(rng, sc):
    wlo = rng.uniform(-30, 30, N)
    return sj.maths.EngagementInterval(jnp.asarray(wlo), jnp.asarray(wlo + rng.uniform(0, 1, N)))


def _engaged_output(sc, v, a):
    """The true actuator output on the line the law commands (the engagement Theorem 4 requires)."""
    if sc.actuator.name == "deadzone":
        return np.asarray(sj.maths.dead_zone(jnp.asarray(v), a["mu_r"], a["mu_l"], a["beta_r"], a["beta_l"]))
    return np.where(v > 0, a["nu"] * (v - a["c_r"]), np.where(v < 0, a["nu"] * (v - a["c_l"]), 0.0))


@functools.partial(jax.jit, static_argnums=0)
def _h_and_g(plant, x, p):
    return jax.vmap(plant.h)(x, p), jax.vmap(plant.g)(x, p)


def _s_dot(sc, x, p, u):
    """s' = sum_{i<n} c_i x_{i+1} + c_n (h(x, p) + g(x, p) u), from (2.1) and (2.5)."""
    c = np.asarray(sc.c)
    with jax.enable_x64(True):
        h, g = map(np.asarray, _h_and_g(sc.plant, x, p))
    return (c[:-1] * x[:, 1:]).sum(1) + c[-1] * (h + g * u)


def _reaching_margin(sc, seed):
    """max over random cases with v != 0 of s' sign(s) + eta (must be <= 0), and how many were checked."""
    rng = np.random.default_rng(seed)
    y, x = _states_consistent_with_y(rng, sc)
    state = _controller_states(rng, sc)
    v = _law(sc, y, state)
    p = _true_values(rng, sc.plant.param_sets, (N,))
    a = _true_values(rng, sc.actuator.params(), (N,))
    u = _engaged_output(sc, v, a)
    s = x @ np.asarray(sc.c)
    ds = _s_dot(sc, x, {k: jnp.asarray(val) for k, val in p.items()}, u)
    active = v != 0
    assert np.all(np.sign(s[active]) == -np.sign(v[active])), "v != 0 only where the sign of s is known (Lemma 2)"
    return (ds[active] * np.sign(s[active]) + sc.eta).max(initial=-np.inf), int(active.sum())


@pytest.mark.parametrize("plant_name", ["robot_arm", "jerk_duffing"])
@pytest.mark.parametrize("actuator", ["deadzone", "backlash"])
def test_reaching_condition_holds_wherever_the_law_acts(plant_name, actuator):
    sc = _scenario(plant_name, actuator)
    worst, checked = _reaching_margin(sc, seed=11)
    assert checked > N // 4
    assert worst <= 1e-9, f"s' sign(s) exceeded -eta by {worst:g}"


def test_reaching_condition_holds_at_the_worst_corner_for_the_derived_gain_and_fails_as_printed():
    """Adversarial case: s_min > 0 (v < 0 on the left line) with h pushing s up (x1 < 0), the true
    state at every corner of Q, the plant parameters at every vertex of P, the backlash slope at
    both ends of its set and the most negative c_l, theta2 at its minimum 1. The printed gain
    (4.4b) has (c^_l + rho_cl) < 0 where |c_l|^max belongs, and misses by about 2 c_n nu |c_l|."""
    results = {}
    for gain in ("derived", "as_printed"):
        sc = sj.paper_scenario("backlash", gain=gain, theta=(1.0, 1.0))
        x_meas = np.array([-0.9, 0.4])  # both sensors out of their dead zones, s_min > 0, h > 0
        with jax.enable_x64(True):
            y = np.asarray(sj.maths.dead_zone(jnp.asarray(x_meas), 1.0, 0.7, 0.1, 0.1))
            state = sc.controller.init(sc, jnp.float64)
            v, _ = sc.controller.step(state, jnp.asarray(y), sc)
            s_min = sj.maths.sliding_bounds(*sj.maths.measured_box(sc, jnp.asarray(y)), sc.c)[0]
            lo, hi = map(np.asarray, sj.maths.state_box(jnp.asarray(y), 1.0, 0.7, 0.1, 0.1, 0.015, 0.015))
        v = float(v)
        assert v < 0 and float(s_min) > 0
        best = -np.inf
        sets = sc.plant.param_sets
        for corner in itertools.product(*zip(lo, hi)):
            for vertex in itertools.product(*[(float(u.lo), float(u.hi)) for u in sets.values()]):
                for nu in (float(sc.actuator.params()["nu"].lo), float(sc.actuator.params()["nu"].hi)):
                    x = np.array([corner])
                    p = {k: jnp.asarray([val]) for k, val in zip(sets, vertex)}
                    a = {"nu": nu, "c_r": 0.1, "c_l": float(sc.actuator.params()["c_l"].lo)}
                    ds = _s_dot(sc, x, p, _engaged_output(sc, np.array([v]), a))
                    best = max(best, float(ds[0]) + sc.eta)  # s > 0 here: need s' <= -eta
        results[gain] = best
    assert results["derived"] <= 1e-9
    assert results["as_printed"] > 0.05, f"the printed gain should violate the reaching condition, margin {results['as_printed']}"


def test_dead_zone_law_never_commands_inside_the_forbidden_region():
    sc = sj.paper_scenario("deadzone")
    rng = np.random.default_rng(12)
    y, _ = _states_consistent_with_y(rng, sc)
    v = _law(sc, y, _controller_states(rng, sc))
    lo_f, hi_f = -float(sc.actuator.params()["beta_l"].hi), float(sc.actuator.params()["beta_r"].hi)
    nonzero = v != 0
    assert nonzero.sum() > N // 4
    assert np.all((v[nonzero] > hi_f) | (v[nonzero] < lo_f)), "a nonzero command inside [-beta_l^max, beta_r^max]"


@pytest.mark.parametrize("seed", range(4))
def test_engagement_observer_contains_the_true_engagement_point(seed):
    sc = sj.paper_scenario("backlash")
    rng = np.random.default_rng(seed)
    d_min, d_max = sc.actuator.gap()
    n_seq, n_steps = 500, 300
    a = _true_values(rng, sc.actuator.params(), (n_seq,))
    kind = rng.integers(0, 4, (n_steps, n_seq))
    v_seq = np.select(
        [kind == 0, kind == 1, kind == 2],
        [0.0, rng.uniform(-0.3, 0.3, (n_steps, n_seq)), rng.uniform(-60, 60, (n_steps, n_seq))],
        np.cumsum(rng.normal(0, 0.05, (n_steps, n_seq)), 0),
    )

    def step(carry, v):
        u, state = carry
        w_true = u / a["nu"] + a["c_r"]  # (4.3): v_r, the right engagement point
        inside = (state.wlo <= w_true + 1e-9) & (w_true <= state.whi + 1e-9)
        u = sj.maths.backlash(u, v, a["nu"], a["c_r"], a["c_l"])
        return (u, observe_engagement(state, v, d_min, d_max)), inside

    with jax.enable_x64(True):
        st0 = sc.controller.init(sc, jnp.float64)
        st0 = sj.maths.EngagementInterval(jnp.full(n_seq, st0.wlo), jnp.full(n_seq, st0.whi))
        _, inside = jax.lax.scan(step, (jnp.zeros(n_seq), st0), jnp.asarray(v_seq))
    assert bool(np.all(np.asarray(inside)))


def test_adaptive_theta_reaches_the_engagement_point_and_constant_theta_does_not_always():
    """With the observer, a positive command is at least the largest possible engagement point."""
    sc = sj.paper_scenario("backlash")
    sc_const = sj.paper_scenario("backlash", theta_rule="constant")
    with jax.enable_x64(True):
        y = jnp.asarray([-0.5, -0.4])  # s_max < 0: the right branch
        state = sj.maths.EngagementInterval(jnp.float64(80.0), jnp.float64(80.5))  # the backlash was driven far right
        v_adapt, _ = sc.controller.step(state, y, sc)
        v_const, _ = sc_const.controller.step(state, y, sc_const)
    assert float(v_adapt) >= 80.5
    assert 0 < float(v_const) < 80.0
