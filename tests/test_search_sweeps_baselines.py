"""Worst-case search, sweeps and baseline controllers, all through the same engine and analyser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sandwich_jax as sj
from sandwich_jax._limitcycle import init_cycle_stats, is_limit_cycle, update_cycle_stats
from sandwich_jax._report import clopper_pearson_interval
from sandwich_jax.search import worst_case_search
from sandwich_jax.sweeps import sweep_point

QUIET = dict(recording=sj.Recording(0, 0, 0))  # no envelopes, no traces


def test_search_finds_a_failure_that_uniform_sampling_misses_at_equal_budget():
    """Section 5 backlash with true parameters 1.6x outside the design set: the violations sit in
    a narrow corner (strong gravity a3, weak actuator nu, high b_r1) that 20,000 uniform draws did
    not hit. At 1024 simulations each, CMA-ES finds a violation; uniform draws find a smaller
    width."""
    res = worst_case_search(sj.paper_scenario("backlash"), budget=1024, popsize=32, spread=1.6, t_final=4.0, seed=0)
    assert res.evaluations == 1024 and res.random_history[-1][0] == 1024
    assert res.best_value > res.random_best_value
    assert res.best_value > 1.0 > res.random_best_value
    # The worst case found is a genuine draw: replaying its parameters alone reproduces its width.
    metrics, signals, t = res.replay()
    ratio = max(metrics["width_upper"][0] / metrics["eps1_max"][0], metrics["width_lower"][0] / metrics["eps2_max"][0])
    assert ratio == pytest.approx(res.best_value, rel=1e-6)
    assert signals["s"].shape == (1, t.size)


def test_search_over_initial_states_maximises_the_reaching_time():
    box = ((-1.0, -1.0), (1.0, 1.0))
    res = worst_case_search(sj.paper_scenario("deadzone"), objective="reach_time", budget=256, popsize=32, x0_box=box, t_final=2.0)
    assert res.best_x0 is not None and all(lo <= x <= hi for x, lo, hi in zip(res.best_x0, *box))
    assert res.best_value >= res.random_best_value > 0
    with pytest.raises(ValueError, match="x0_box"):
        worst_case_search(sj.paper_scenario("deadzone"), objective="reach_time", budget=64, x0_box=((0.0,), (1.0,)))


@pytest.mark.parametrize("rho", [0.05, 0.5, 0.9])
def test_no_violation_at_spread_at_most_one_for_any_rho_at_a_small_enough_dt(rho):
    for spread in (0.5, 1.0):
        row = sweep_point("backlash", "rho", rho, n=64, t_final=1.0, dt=1e-4, spread=spread)
        assert row["violated"] == 0 and row["not_reached"] == 0 and row["forbidden_draws"] == 0, row


def test_large_rho_violates_only_through_sampling_and_the_violations_vanish_as_dt_shrinks():
    coarse = sweep_point("deadzone", "rho", 0.9, n=64, t_final=2.0, dt=1e-3)
    fine = sweep_point("deadzone", "rho", 0.9, n=64, t_final=2.0, dt=1e-4)
    assert coarse["violated"] > 0 and coarse["violated_beyond_sampling_allowance"] == 0
    assert fine["violated"] == 0


def test_violations_grow_with_spread_on_the_same_draws():
    p = [sweep_point("deadzone", "spread", s, n=300, t_final=4.0)["violated"] for s in (1.0, 2.0, 4.0)]
    assert p[0] == 0 and p[0] <= p[1] <= p[2] and p[2] > 0


def test_width_converges_as_dt_goes_to_zero_and_breaks_when_dt_is_long():
    rows = {dt: sweep_point("backlash", "dt", dt, n=64, t_final=3.0) for dt in (1e-4, 2e-4, 1e-3, 2e-2)}
    assert abs(rows[1e-4]["width_ratio_q50"] - rows[2e-4]["width_ratio_q50"]) < 0.01
    assert rows[1e-4]["allowance_over_eps_q50"] < rows[1e-3]["allowance_over_eps_q50"] < rows[2e-2]["allowance_over_eps_q50"]
    assert rows[1e-3]["violated"] == 0 and rows[2e-2]["violated"] == 64


def test_clopper_pearson_interval():
    lo, hi = clopper_pearson_interval(0, 1000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 1000))
    lo, hi = clopper_pearson_interval(50, 100)
    assert lo < 0.5 < hi and hi - lo == pytest.approx(0.2, abs=0.01)


@pytest.mark.parametrize("actuator", ["backlash", "deadzone"])
def test_baselines_run_through_the_same_engine_and_their_failures_are_reported(actuator):
    paper = sj.run_montecarlo(sj.paper_scenario(actuator), 64, t_final=3.0, **QUIET).counts()
    pd = sj.run_montecarlo(sj.paper_scenario(actuator, controller="pd", baseline_gains=(30.0, 15.0)), 64, t_final=3.0, **QUIET)
    naive = sj.run_montecarlo(sj.paper_scenario(actuator, controller="naive_smc"), 64, t_final=3.0, **QUIET)
    assert paper["violated"] == 0 and paper["forbidden_draws"] == 0
    for r in (pd, naive):
        c = r.counts()
        assert c["violated"] > 0 and c["forbidden_draws"] > 0 and c["nonfinite"] == 0, c
    with pytest.raises(ValueError, match="baseline_gains"):
        sj.paper_scenario(actuator, controller="pd")


def _detect(x1, x2):
    n = x1.shape[0]

    def step(st, kx):
        k, a, b = kx
        return update_cycle_stats(st, k, n, a, b), None

    st, _ = jax.lax.scan(
        step, init_cycle_stats(jnp.float32), (jnp.arange(n, dtype=jnp.int32), jnp.asarray(x1, jnp.float32), jnp.asarray(x2, jnp.float32))
    )
    return bool(is_limit_cycle(st.lo_a, st.hi_a, st.lo_b, st.hi_b, st.crossings))


def test_limit_cycle_detector_fires_on_a_persistent_oscillation_only():
    t = np.linspace(0, 10, 10001)
    w = 2 * np.pi * 1.3
    assert _detect(0.02 * np.sin(w * t), 0.02 * w * np.cos(w * t))  # a limit cycle
    square = 0.01 * np.sign(np.sin(w * t))  # a relay-like cycle with flat tops
    assert _detect(square, np.gradient(square, t) + 1e-3 * np.cos(w * t))
    decay = np.exp(-0.8 * t)
    assert not _detect(0.3 * decay * np.sin(w * t), 0.3 * decay * (w * np.cos(w * t) - 0.8 * np.sin(w * t)))  # converging
    assert not _detect(0.5 * np.exp(-t), -0.5 * np.exp(-t))  # monotone convergence
    assert not _detect(1e-4 * np.sin(w * t), 1e-4 * w * np.cos(w * t))  # below the amplitude tolerance
