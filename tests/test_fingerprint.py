"""What a checkpoint's chunks and a finished run are reused for: the fingerprint hashes what
determines the results (the traced program, the scenario, the settings, the package's code)."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import sandwich_jax as sj
from sandwich_jax import _fingerprint

KW = dict(t_final=0.2, chunk_size=32, recording=sj.Recording(0, 0, 0))


def _plant(h):
    return sj.Plant(2, h, lambda x, p: jnp.ones_like(x[0]), {"a": sj.Uncertain(1.0, 0.1)}, name="linear")


def _scenario(plant, controller=None):
    return sj.make_scenario(plant, sj.DeadZone.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01, controller=controller)


def _pd(gains):
    """A factory: the two controllers share their functions' code and differ in a closure value."""

    def step(state, y, sc):
        return -(gains[0] * y[0] + gains[1] * y[1]), state

    return sj.Controller("my_pd", lambda sc, dtype: (), step)


def _run_both(tmp_path, first, second):
    """Run ``first`` then ``second`` with one checkpoint_dir: (second's report, its warnings)."""
    sj.run_montecarlo(first, 64, checkpoint_dir=tmp_path, **KW)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = sj.run_montecarlo(second, 64, checkpoint_dir=tmp_path, **KW)
    return again, [str(w.message) for w in caught]


@pytest.mark.parametrize(
    "first, second",
    [
        (_scenario(_plant(lambda x, p: -2.0 * x[0] * p["a"])), _scenario(_plant(lambda x, p: -9.0 * x[0] * p["a"]))),
        (_scenario(sj.robot_arm(), _pd((4.0, 2.0))), _scenario(sj.robot_arm(), _pd((40.0, 20.0)))),
    ],
    ids=["plants-differing-in-a-literal", "pd-controllers-differing-in-a-closure"],
)
def test_scenarios_that_differ_only_in_their_functions_do_not_share_chunks(tmp_path, first, second):
    assert first.describe() == second.describe()  # the old fingerprint saw nothing else
    again, messages = _run_both(tmp_path, first, second)
    assert again.timing["chunks_resumed"] == 0
    assert any("2 saved chunk(s)" in m and "not resumed: the plant's, actuator's or controller's program differs" in m for m in messages), (
        messages
    )
    fresh = sj.run_montecarlo(second, 64, **KW)
    for name, arr in fresh.arrays().items():
        np.testing.assert_array_equal(getattr(again, name), arr, err_msg=name)
    assert not np.array_equal(again.x_max, sj.run_montecarlo(first, 64, **KW).x_max)  # the two really differ


def test_the_same_scenario_built_twice_resumes_and_another_setting_says_why_not(tmp_path):
    again, messages = _run_both(tmp_path, sj.paper_scenario("deadzone"), sj.paper_scenario("deadzone"))
    assert again.timing["chunks_resumed"] == 2 and not messages
    with pytest.warns(UserWarning, match=r"not resumed: another scenario \(uncertain differ\)"):
        sj.run_montecarlo(sj.paper_scenario("deadzone", rho=0.2), 64, checkpoint_dir=tmp_path, **KW)
    with pytest.warns(UserWarning, match=r"not resumed: other settings: seed 0 vs 4"):
        sj.run_montecarlo(sj.paper_scenario("deadzone", rho=0.2), 64, checkpoint_dir=tmp_path, **{**KW, "seed": 4})


def test_a_change_to_the_package_code_invalidates_the_saved_chunks(tmp_path, monkeypatch):
    sc = sj.paper_scenario("deadzone")
    sj.run_montecarlo(sc, 64, checkpoint_dir=tmp_path, **KW)
    monkeypatch.setattr(_fingerprint, "code_version", lambda: "0" * 16)  # as if a source file had changed
    with pytest.warns(UserWarning, match=r"2 saved chunk\(s\) in \S+ deleted, not resumed: other sandwich_jax code"):
        again = sj.run_montecarlo(sc, 64, checkpoint_dir=tmp_path, **KW)
    assert again.timing["chunks_resumed"] == 0


def test_chunks_without_a_fingerprint_are_not_trusted(tmp_path):
    sc = sj.paper_scenario("deadzone")
    sj.run_montecarlo(sc, 64, checkpoint_dir=tmp_path, **KW)
    (tmp_path / "fingerprint.json").unlink()  # as an earlier version left them (fingerprint.txt)
    with pytest.warns(UserWarning, match=r"not resumed: no readable fingerprint.json beside them"):
        assert sj.run_montecarlo(sc, 64, checkpoint_dir=tmp_path, **KW).timing["chunks_resumed"] == 0


def test_the_cli_reuses_a_finished_run_only_with_the_same_code_and_says_how_to_force_one(tmp_path, capsys, monkeypatch):
    import montecarlo
    from cli_helpers import run_main

    args = ["--actuator", "deadzone", "--n", 64, "--t-final", 0.5, "--chunk-size", 64, "--traces", 0, "--no-figures", "--out", tmp_path]
    simulated = lambda err: "deadzone: compile" in err
    code, _, err = run_main(montecarlo.main, *args, capsys=capsys)
    assert code == 0 and simulated(err), err
    code, out, err = run_main(montecarlo.main, *args, capsys=capsys)
    assert code == 0 and not simulated(err) and "reused" in out
    assert "deadzone: finished earlier with the same settings, not simulated again" in err and "--force simulates it again" in err, err
    code, _, err = run_main(montecarlo.main, *args, "--force", capsys=capsys)
    assert code == 0 and simulated(err), err
    monkeypatch.setattr(_fingerprint, "code_version", lambda: "0" * 16)  # as if a source file had changed
    code, _, err = run_main(montecarlo.main, *args, capsys=capsys)
    assert code == 0 and simulated(err) and "finished earlier" not in err, err
    folder = tmp_path / "deadzone"
    note = (
        f"montecarlo.py: note: the run in {folder} is not reused: other sandwich_jax code (its source files changed); it is simulated again"
    )
    assert note in err, err
    code, _, err = run_main(montecarlo.main, *args, "--traces", 2, capsys=capsys)  # another recording: said so too
    assert code == 0 and simulated(err) and f"the run in {folder} is not reused: other settings: traces 0 vs 2" in err, err


def test_the_committed_main_job_results_are_what_this_code_writes():
    """results/deadzone and results/backlash are the README's main job (montecarlo.py --n 10000)
    as this code writes them: a change of anything they depend on (the package's code included)
    must regenerate and commit them, or a fresh clone's first command rewrites them."""
    import json

    import jax
    import montecarlo
    from _args import ROOT

    env = json.loads((ROOT / "results" / "deadzone" / "summary.json").read_text())["environment"]
    if len(sj.draw_devices()) != env["device_count"] or jax.__version__ != env["jax"]:
        pytest.skip(f"the committed results were made on {env['device_count']} devices with jax {env['jax']}: another run's numbers")
    args = montecarlo.build_parser().parse_args(["--n", "10000", "--out", str(ROOT / "results")])
    montecarlo.check_arguments(args)
    todo, reused = montecarlo.plan(args, sj)
    stale = {job["act"]: sj.results.finished_run(job["folder"], job["prov"])[1] or "no finished run there" for job in todo}
    assert not stale and len(reused) == 2, f"{stale}: run `python experiments/montecarlo.py --n 10000` and commit results/"


@pytest.mark.parametrize("actuator", ["deadzone", "backlash"])
def test_the_committed_per_draw_results_are_what_this_code_computes_bit_for_bit(actuator):
    """The first 64 draws of the committed main job (seed 0, the same draws at any n: they are
    drawn by index) recomputed here equal results/<actuator>/draws.npz bit for bit. The suite
    compiles at another optimisation level than the main job (tests/conftest.py), so this also
    holds the two levels to the same bits."""
    import json

    import jax
    from _args import ROOT

    folder = ROOT / "results" / actuator
    summary = json.loads((folder / "summary.json").read_text())
    if jax.__version__ != summary["environment"]["jax"]:
        pytest.skip(f"the committed results were made with jax {summary['environment']['jax']}")
    report = sj.run_montecarlo(sj.paper_scenario(actuator), 64, seed=summary["settings"]["seed"], recording=sj.Recording(0, 0, 0))
    mine_all = sj.results._draw_arrays(report)  # as the main job writes them
    with np.load(folder / "draws.npz") as committed:
        fields = [k for k in committed.files if "/" not in k]
        assert len(fields) > 20, fields
        for key in fields:
            mine, theirs = mine_all[key], committed[key][:64]
            assert mine.dtype == theirs.dtype and mine.shape == theirs.shape, key
            assert mine.tobytes() == theirs.tobytes(), f"{key} differs from the committed main job"
