"""The Monte Carlo engine and analyser: the paper's claims on many draws, the analyser seeing
failures, agreement with an independent NumPy implementation, determinism, failed draws."""

import json
import os
import platform
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import simulate_reference

import sandwich_jax as sj

QUIET = dict(recording=sj.Recording(0, 0, 0))  # no envelopes, no traces

# Runs share compiled programs where the property allows (conftest.py): 300 draws at t_final 3 or
# 5 s without recording; t_final 0.5 s in chunks of 64 with the default recording, the programs of
# the CLI tests (a program depends on the chunk size, not on n).


@pytest.mark.parametrize("actuator", ["backlash", "deadzone"])
# vertices: slow twin of test_from_outside_the_layer_every_draw_reaches_it_and_stays (vertices, no violation)
@pytest.mark.parametrize("sampling", ["uniform", pytest.param("vertices", marks=pytest.mark.slow)])
def test_theorems_3_and_4_hold_on_1000_draws_inside_the_sets(actuator, sampling):
    """Section 5, t_final 10 s, dt 1e-3: every draw reaches the layer and stays inside it, the
    actuator never enters its forbidden region, no draw fails."""
    r = sj.run_montecarlo(sj.paper_scenario(actuator), 1000, sampling=sampling, **QUIET)
    c = r.counts()
    assert c["reached"] == 1000 and c["violated"] == 0 and c["forbidden_steps"] == 0 and c["nonfinite"] == 0
    assert np.nanmax(r.width_ratio) < 1.0
    assert r.summary()["violation_probability_upper95"] == pytest.approx(1 - 0.05 ** (1 / 1000), rel=1e-6)


def test_the_analyser_reports_violations_when_true_parameters_leave_the_sets():
    r = sj.run_montecarlo(sj.paper_scenario("backlash"), 300, spread=3.0, t_final=5.0, **QUIET)
    c = r.counts()
    assert c["violated"] > 15, c
    assert np.nanmax(r.width_ratio) > 2.0
    assert r.summary()["violation_probability_upper95"] > c["violated"] / 300


@pytest.mark.parametrize(
    "overrides, t_final, diverged",
    [(dict(theta=(1000.0, 1000.0)), 0.5, "all"), (dict(rho=0.99), 1.0, "most")],
    ids=["all-draws-diverge", "most-draws-diverge"],
)
def test_the_violation_bound_is_over_the_draws_that_reached_the_layer_and_stayed_finite(overrides, t_final, diverged):
    """The table shows k/m over the m finite draws that reached the layer: the CP95 beside it bounds
    the probability of a violation among such draws, so it is at least k/m (1 when m = 0), and
    the probability of k or fewer violations in m draws at that bound is 5%."""
    from scipy.stats import binom

    r = sj.run_montecarlo(sj.paper_scenario("backlash", **overrides), 64, t_final=t_final, **QUIET)
    c, s = r.counts(), r.summary()
    k, m, bound = c["violated"], c["finite_reached"], s["violation_probability_upper95"]
    assert m == int((r.reached & ~r.nonfinite).sum()) and "finite_reached" in s["violation_probability_of"]
    if diverged == "all":
        assert c["nonfinite"] == 64 and m == 0 and bound == 1.0  # nothing was observed: no bound below 1
    else:
        assert c["nonfinite"] > 32 and 0 < k < m, c
        assert bound >= k / m and binom.cdf(k, m, bound) == pytest.approx(0.05, rel=1e-6)
    assert s["failure_probability_upper95"] >= c["failed_any"] / 64


def test_the_analyser_reports_forbidden_steps_with_constant_theta():
    r = sj.run_montecarlo(sj.paper_scenario("backlash", theta_rule="constant"), 300, t_final=5.0, **QUIET)
    c = r.counts()
    assert c["forbidden_draws"] > 100 and c["forbidden_steps"] > 10000, c
    adaptive = sj.run_montecarlo(sj.paper_scenario("backlash"), 300, t_final=5.0, **QUIET).counts()
    assert adaptive["forbidden_steps"] == 0


def test_the_analyser_reports_violations_when_the_control_period_is_far_too_long():
    r = sj.run_montecarlo(sj.paper_scenario("deadzone"), 300, dt=2e-2, **QUIET)
    c = r.counts()
    assert c["violated"] == 300, c
    # The measured sampling allowance explains it: the chatter per sample is larger than eps.
    assert np.median(r.ds_max) > np.median(r.eps1_max)


REFERENCE_CASES = {
    "backlash, vertices": ("backlash", {}, dict(sampling="vertices")),
    "deadzone, vertices": ("deadzone", {}, dict(sampling="vertices")),
    "backlash, spread 3": ("backlash", {}, dict(spread=3.0)),
    "deadzone, spread 3": ("deadzone", {}, dict(spread=3.0)),
    "backlash, x0 outside the layer": ("backlash", dict(x0=(1.0, 0.8)), {}),
    "deadzone, x0 outside the layer": ("deadzone", dict(x0=(-1.0, -0.8)), {}),
    "backlash, constant theta": ("backlash", dict(theta_rule="constant"), {}),
    "backlash, printed gain": ("backlash", dict(gain="as_printed", theta=(1.0, 1.0)), dict(spread=2.0)),
}


# The default run keeps one case per actuator, theta rule and gain and one from outside the layer;
# the other cases are their slow twins.
SLOW_REFERENCE_CASES = {"backlash, vertices", "deadzone, vertices", "deadzone, spread 3", "backlash, x0 outside the layer"}


@pytest.mark.parametrize(
    "case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW_REFERENCE_CASES else c for c in sorted(REFERENCE_CASES)]
)
def test_jax_engine_matches_the_numpy_reference(case):
    """Same draws, float64: every metric the reference computes agrees to 1e-9 (an independent
    implementation of the whole loop: sensors, box, bounds, law, actuator, RK4, metrics)."""
    actuator, overrides, kw = REFERENCE_CASES[case]
    sc = sj.paper_scenario(actuator, **overrides)
    with jax.enable_x64(True):
        r = sj.run_montecarlo(sc, 300, config=sj.SimConfig(t_final=3.0, dtype="float64"), **kw, **QUIET)
    ref = simulate_reference(sc, {k: v.astype(np.float64) for k, v in r.params.items()}, t_final=3.0, dt=1e-3)
    np.testing.assert_array_equal(r.reached, ref["reached"])
    np.testing.assert_array_equal(np.round(np.nan_to_num(r.t_reach, nan=-1e-3) / 1e-3).astype(int), ref["k_reach"])
    np.testing.assert_array_equal(r.forbidden_steps, ref["forbidden_steps"])
    np.testing.assert_array_equal(r.active_steps, ref["active_steps"])
    ok = r.reached & ~r.nonfinite
    for name in ("width_upper", "width_lower"):
        np.testing.assert_allclose(getattr(r, name)[ok], ref[name][ok], rtol=0, atol=1e-9, err_msg=name)
    for name in ("eps1_max", "eps2_max", "ds_max", "x_max", "v_max", "u_mean_abs"):
        np.testing.assert_allclose(getattr(r, name), ref[name], rtol=1e-9, atol=1e-9, err_msg=name)
    if "x0" in overrides:  # the reaching phase itself was compared
        assert np.all(r.t_reach >= 0.005)
    if "spread" in kw:
        assert r.violated.any()  # violating draws were compared too
    if "theta_rule" in overrides:
        assert r.forbidden_steps.sum() > 0


def test_the_third_order_plant_runs_through_the_engine():
    sc = sj.make_scenario(sj.jerk_duffing(), sj.Backlash.paper(), c=(1.0, 2.0, 1.0), x0=(1.5, 1.0, -0.5), eta=0.05)
    r = sj.run_montecarlo(sc, 200, t_final=5.0, **QUIET)
    c = r.counts()
    assert r.x_max.shape == (200, 3)
    assert c["reached"] == 200 and c["violated"] == 0 and c["forbidden_steps"] == 0 and c["nonfinite"] == 0


def _per_draw(r):
    return {**r.arrays(), **{f"param_{k}": v for k, v in r.params.items()}}


def _assert_identical(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_same_seed_same_results_whatever_the_chunk_size_and_device_count():
    sc = sj.paper_scenario("backlash")
    kw = dict(t_final=3.0, **QUIET)
    base = _per_draw(sj.run_montecarlo(sc, 300, **kw))
    _assert_identical(base, _per_draw(sj.run_montecarlo(sc, 300, **kw)))
    _assert_identical(base, _per_draw(sj.run_montecarlo(sc, 300, chunk_size=64, **kw)))
    _assert_identical(base, _per_draw(sj.run_montecarlo(sc, 300, chunk_size=100, devices=1, **kw)))
    other = _per_draw(sj.run_montecarlo(sc, 300, seed=1, **kw))
    assert not np.array_equal(other["param_a1"], base["param_a1"])


def test_default_chunks_are_sized_per_backend():
    """CPUs get chunks of at most 16,384 draws, accelerators 262,144 per device (a GPU needs far
    more draws in flight); balanced chunks never pass the cap and cover n in the fewest chunks."""
    from types import SimpleNamespace

    from sandwich_jax._montecarlo import balanced_chunk, chunk_cap, plan_montecarlo

    cpu = SimpleNamespace(platform="cpu", process_index=0)
    gpu, remote = SimpleNamespace(platform="gpu", process_index=0), SimpleNamespace(platform="gpu", process_index=1)
    assert chunk_cap([cpu, cpu]) == 16384 and chunk_cap([cpu], cpu=4096) == 4096
    assert chunk_cap([gpu]) == 262144 and chunk_cap([gpu] * 4, cpu=4096) == 4 * 262144
    assert chunk_cap([gpu, gpu, remote, remote]) == 2 * 262144  # per accelerator of this process
    for n in (1, 999, 16384, 16385, 1_000_000):
        for cap in (4096, 16384, 1 << 20):
            size = balanced_chunk(n, cap)
            assert size <= cap and -(-n // size) == -(-n // cap)
    # this machine's devices are CPUs: the library's default is the CPU cap, balanced (10,000),
    # rounded up to a multiple of 16 x the device count
    lanes = 16 * len(sj.draw_devices())
    assert plan_montecarlo(sj.paper_scenario("backlash"), 20000).chunk_size == -(-10000 // lanes) * lanes


def test_row_blocks_read_the_first_rows_of_a_sharded_or_replicated_output_in_place():
    """The envelope reads a chunk's recorded signals from the devices' buffers: the blocks must be
    the output's first m rows in order (sharded: one block per shard; replicated: one copy), views
    rather than fresh copies, and asking for more rows than there are is an error."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    from sandwich_jax._devices import DRAWS, draw_mesh, row_blocks

    mesh = draw_mesh(jax.local_devices())
    x = np.arange(32 * 3, dtype=np.float32).reshape(32, 3)
    for spec, per_shard in ((P(DRAWS), 32 // mesh.size), (P(), 32)):
        arr = jax.device_put(x, NamedSharding(mesh, spec))
        for m in sorted({1, per_shard - 1, per_shard, per_shard + 1, 32} & set(range(1, 33))):
            blocks = row_blocks(arr, m)
            np.testing.assert_array_equal(np.concatenate(blocks), x[:m])
            assert not any(b.flags.writeable for b in blocks)  # XLA's buffers, read where they are
        with pytest.raises(RuntimeError, match="32 of the first 33 rows"):
            row_blocks(arr, 33)


@pytest.mark.slow  # twin of test_same_seed_same_results_whatever_the_chunk_size_and_device_count (1 vs 2 devices in-process)
def test_one_cpu_device_in_a_fresh_process_gives_identical_per_draw_results(tmp_path):
    """A process that only ever had one CPU device (JAX_NUM_CPU_DEVICES=1) against this one."""
    script = (
        "import numpy as np, sandwich_jax as sj, jax\n"
        "assert len(jax.devices()) == 1\n"
        "r = sj.run_montecarlo(sj.paper_scenario('deadzone'), 300, t_final=2.0, recording=sj.Recording(0, 0, 0))\n"
        f"np.savez({str(tmp_path / 'one.npz')!r}, **r.arrays(), **{{'param_' + k: v for k, v in r.params.items()}})\n"
    )
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "1"}
    subprocess.run([sys.executable, "-c", script], check=True, env=env, timeout=300)
    here = sj.run_montecarlo(sj.paper_scenario("deadzone"), 300, t_final=2.0, **QUIET)
    assert len(jax.devices()) > 1 or os.cpu_count() == 1
    with np.load(tmp_path / "one.npz") as z:
        _assert_identical({k: z[k] for k in z.files}, _per_draw(here))


def test_float32_and_float64_agree_on_the_summary():
    """At spread 3, where about 10% of the draws violate, so the counts are not trivially zero."""
    sc = sj.paper_scenario("backlash")
    r32 = sj.run_montecarlo(sc, 300, t_final=3.0, spread=3.0, **QUIET)
    with jax.enable_x64(True):
        r64 = sj.run_montecarlo(sc, 300, config=sj.SimConfig(t_final=3.0, dtype="float64"), spread=3.0, **QUIET)
    s32, s64 = r32.summary(), r64.summary()
    assert 0 < s64["counts"]["violated"] < 300
    for key, value in s64["counts"].items():
        assert abs(s32["counts"][key] - value) <= max(2, 0.02 * value), key
    for q in ("q50", "q90", "max"):
        assert s32["width_ratio"][q] == pytest.approx(s64["width_ratio"][q], abs=2e-3)
    np.testing.assert_allclose(r32.params["a1"], r64.params["a1"], rtol=1e-6)  # the same draws


def _nan_plant(with_nan: bool):
    """The robot with an extra parameter q: h gains 0 * sqrt(q - 1), NaN for the draws with q < 1."""
    robot = sj.robot_arm()

    def h(x, p):
        extra = 0.0 * jnp.sqrt(p["q"] - 1.0) if with_nan else 0.0
        return robot.h(x, p) + extra

    def bound(lo, hi, p_lo, p_hi):  # the robot's own bound; q does not enter it
        sets = robot.param_sets
        x2 = jnp.maximum(jnp.abs(lo[1]), jnp.abs(hi[1]))
        return sets["a1"].hi * x2 + sets["a2"].hi * x2**2 + sets["a3"].hi, 1.0, 1.0

    params = {**robot.param_sets, "q": sj.Uncertain(1.5, 0.6)}
    return sj.Plant(2, h, robot.g, params, bound=bound, name="robot_with_nan")


def test_a_failed_draw_is_reported_as_nonfinite_and_the_others_are_unaffected():
    mk = lambda nan: sj.make_scenario(_nan_plant(nan), sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
    bad = sj.run_montecarlo(mk(True), 300, t_final=2.0, **QUIET)
    good = sj.run_montecarlo(mk(False), 300, t_final=2.0, **QUIET)
    expected_nan = bad.params["q"] < 1.0
    assert expected_nan.sum() > 10
    np.testing.assert_array_equal(bad.nonfinite, expected_nan)
    assert bad.counts()["nonfinite"] == expected_nan.sum() and bad.failed[expected_nan].all()
    ok = ~expected_nan
    for name, arr in bad.arrays().items():
        np.testing.assert_array_equal(arr[ok], good.arrays()[name][ok], err_msg=name)
    assert np.isnan(bad.width_ratio[expected_nan]).all()  # reported as failed, not as a width


def test_an_interrupted_run_resumes_from_its_saved_chunks(tmp_path):
    sc = sj.paper_scenario("deadzone")
    kw = dict(t_final=0.5, chunk_size=64, recording=sj.Recording(traces=0, worst=0), checkpoint_dir=tmp_path)
    full = sj.run_montecarlo(sc, 300, **kw)
    chunks = sorted(tmp_path.glob("chunk_*.npz"))
    assert len(chunks) == 5  # the last one holds 44 draws
    chunks[2].unlink()  # the chunk that was in flight when the run was killed
    resumed = sj.run_montecarlo(sc, 300, **kw)
    assert resumed.timing["chunks_resumed"] == 4
    _assert_identical(_per_draw(full), _per_draw(resumed))
    np.testing.assert_allclose(resumed.envelope.bands["s"]["q50"], full.envelope.bands["s"]["q50"])
    other = sj.run_montecarlo(sc, 300, **{**kw, "seed": 5})  # other settings: nothing reused
    assert other.timing["chunks_resumed"] == 0


def test_envelopes_contain_the_traced_draws_and_replay_reproduces_a_draw():
    r = sj.run_montecarlo(sj.paper_scenario("backlash"), 64, t_final=0.5, recording=sj.Recording(traces=2))  # worst 3: six traced draws
    env, tr = r.envelope, r.traces
    assert tr.kinds == ("nominal", "worst", "worst", "worst", "random", "random") and tr.indices[0] == -1
    worst = [int(i) for kind, i in zip(tr.kinds, tr.indices) if kind == "worst"]
    assert not r.counts()["failed_any"] and sorted(r.width_ratio[worst]) == sorted(np.sort(r.width_ratio)[-3:])
    assert tr.labels[:2] == ("nominal", f"worst #1 (draw {worst[0]})") and tr.labels[-1] == f"random (draw {tr.indices[-1]})"
    every = int(round(env.t[1] / (tr.t[1] - tr.t[0])))
    for j in range(1, len(tr.labels)):  # every traced draw lies inside the min-max envelope
        s_on_grid = tr.signals["s"][j][::every][: env.t.size]
        assert np.all(s_on_grid >= env.bands["s"]["min"] - 1e-6) and np.all(s_on_grid <= env.bands["s"]["max"] + 1e-6)
    b = env.bands["x"]
    assert np.all(b["min"] <= b["q05"]) and np.all(b["q05"] <= b["q50"]) and np.all(b["q95"] <= b["max"])
    i = int(tr.indices[1])
    metrics, signals, _ = sj.replay(r, i)  # the worst draw, alone, from its recorded parameters
    for name in ("width_upper", "width_lower", "ds_max", "eps1_max", "forbidden_steps", "active_steps"):
        assert float(metrics[name]) == float(getattr(r, name)[i]), name
    np.testing.assert_array_equal(signals["s"], tr.signals["s"][1])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n=0), r"n=0 is invalid: use an integer >= 1"),
        (dict(dt=0.0), r"dt=0.0 is invalid: use a finite number > 0"),
        (dict(dt=20.0), r"dt=20 is invalid: the control period must not exceed t_final=10"),
        (dict(spread=-1.0), r"spread=-1.0 is invalid"),
        (dict(spread=7.0), r"rho\*spread=1.05 makes nu\^min = -0.05 <= 0 at spread=7"),
        (dict(sampling="sobol"), r"sampling='sobol' is invalid"),
        (dict(devices=99), r"devices=99 is invalid: this process has"),
    ],
)
def test_invalid_monte_carlo_settings_raise_before_any_simulation(kwargs, message):
    kw = {"n": 10, **kwargs}
    with pytest.raises(ValueError, match=message):
        sj.run_montecarlo(sj.paper_scenario("backlash"), kw.pop("n"), **kw)


def test_summary_is_json_and_records_what_is_needed_to_rerun(monkeypatch):
    r = sj.run_montecarlo(sj.paper_scenario("backlash"), 64, t_final=0.5, seed=7, recording=sj.Recording(traces=1))
    python = platform.python_version()
    monkeypatch.setattr(platform, "python_version", lambda: "0.0.0")  # the environment reading the report is not the run's
    s = json.loads(json.dumps(r.summary(), allow_nan=False))
    assert s["settings"]["seed"] == 7 and s["settings"]["n"] == 64 and s["settings"]["dt"] == 1e-3
    assert s["environment"]["device_count"] == len(jax.devices()) and s["environment"]["jax"] == jax.__version__
    assert s["environment"]["python"] == python and len(s["environment"]["devices"]) == len(jax.devices())
    assert s["scenario"]["uncertain"]["c_l"] == {"nominal": -0.1, "rho": 0.15}
    assert s["timing"]["draw_steps_per_s"] > 0


@pytest.mark.parametrize("actuator", ["backlash", "deadzone"])
def test_from_outside_the_layer_every_draw_reaches_it_and_stays(actuator):
    """x(0) = (1.0, 0.8): s(0) = 1.3, well outside the layer, so the reaching phase is exercised."""
    r = sj.run_montecarlo(sj.paper_scenario(actuator, x0=(1.0, 0.8)), 500, t_final=5.0, sampling="vertices", **QUIET)
    c = r.counts()
    assert c["reached"] == 500 and c["violated"] == 0 and c["forbidden_steps"] == 0 and c["nonfinite"] == 0
    assert np.all(r.t_reach > 0)


def _vanishing_gain(x, p):
    return x[0] + 0.1  # > 0 around x(0) = (0.5, 0); g_m <= 0 once Q reaches x1 <= -0.1


def test_a_gain_that_vanishes_along_the_run_is_named_as_the_failed_assumption():
    """Assumption 2.1 (g > 0 on the whole set) holds over Q x P at x(0) but not once x1 enters its
    sensor's dead zone: every such draw is counted under g_assumption_failed, and only those."""
    robot = sj.robot_arm()
    plant = sj.Plant(2, robot.h, _vanishing_gain, dict(robot.param_sets), name="robot_g_vanishes")
    sc = sj.make_scenario(plant, sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
    early = sj.run_montecarlo(sc, 32, t_final=1.0, **QUIET)
    late = sj.run_montecarlo(sc, 32, t_final=5.0, **QUIET)
    assert early.counts()["g_assumption_failed"] == 0 and not early.failed.any()
    c = late.counts()
    assert c["g_assumption_failed"] == 32 and np.all(late.g_fail_steps > 0) and late.failed.all()
    assert late.summary()["counts"]["g_assumption_failed"] == 32


@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(config=sj.SimConfig(t_final=2.5, dt=5e-4, substeps=3), seed=9, spread=1.3, sampling="vertices"),
        dict(recording=sj.Recording(envelope_points=0, traces=4, worst=1), chunk_size=100),
    ],
)
def test_the_settings_come_back_from_their_dict_as_a_summary_stores_it(kw):
    from sandwich_jax._montecarlo import MonteCarloSettings, plan_montecarlo

    s = plan_montecarlo(sj.paper_scenario("deadzone"), 777, **kw)
    assert MonteCarloSettings.from_dict(json.loads(json.dumps(s.as_dict()))) == s
