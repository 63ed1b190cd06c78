"""Reliability of the main job: every bad input is refused with one line and exit code 2 before any
simulation; the table of bad inputs in docs/cli.md is this file's table."""

import importlib.util
import json
import platform
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sandwich_jax as sj

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "experiments" / "montecarlo.py"
_spec = importlib.util.spec_from_file_location("montecarlo_cli", CLI)
mc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mc)

# (command-line arguments, what the one-line message must say). {tmp} is a fresh folder and
# {file} a plain file in it. Every row exits 2 before any simulation.
EXIT_2 = [
    ("--n 0", "--n must be > 0, got 0"),
    ("--n ten", "--n must be an integer > 0, got 'ten'"),
    ("--shard 0/2 --rerun-save x.rrd", "--rerun-save is invalid with --shard: a shard holds only a part of the draws"),
    ("--shard 0/2 --certify", "--certify is invalid with --shard: a shard holds only a part of the draws"),
    ("--n 1.5", "--n must be an integer > 0, got '1.5'"),
    ("--n=-5", "--n must be > 0, got -5"),
    ("--n 1e12", "n=1000000000000 is too large: at most 2146435072 draws per Monte Carlo"),
    ("--dt 0", "--dt must be > 0, got 0"),
    ("--dt=-1e-3", "--dt must be > 0, got -1e-3"),
    ("--dt 20", "--dt=20 is invalid: the control period must not exceed --t-final=10"),
    ("--dt 0.3 --t-final 1", "--dt=0.3 does not divide --t-final=1 (3.333 periods): use --t-final 0.9 or 1.2, or --dt 0.25"),
    ("--t-final 1e9", "is 1e+12 integration steps: at most 2147483647"),
    ("--dt 1e-9", "is 1e+10 integration steps: at most 2147483647"),
    ("--t-final nan", "--t-final must be a finite number > 0, got nan"),
    ("--t-final inf", "--t-final must be a finite number > 0, got inf"),
    ("--substeps 0", "--substeps must be > 0, got 0"),
    ("--substeps 1e7", "x --substeps=10000000 is 1e+11 integration steps"),
    ("--rho 1.0", "--rho=1.0 is invalid: the relative uncertainty must be in [0, 1)"),
    ("--rho 1.5", "--rho=1.5 is invalid"),
    ("--rho=-0.1", "--rho=-0.1 is invalid"),
    ("--rho abc", "--rho must be a number in [0, 1), got 'abc'"),
    ("--spread 0", "--spread must be > 0, got 0"),
    ("--spread inf", "--spread must be a finite number > 0, got inf"),
    ("--spread 7", "rho*spread=1.05 makes nu^min = -0.05 <= 0 at spread=7.0"),
    ("--rho 0.9 --spread 1.2", "makes nu^min"),
    ("--theta 0.5 1.0", "theta=(0.5, 1.0) is invalid: (4.5) needs theta1 >= 1"),
    ("--theta nan 1.1", "--theta must be a finite number, got nan"),
    ("--theta 1.1", "argument --theta: expected 2 arguments"),
    ("--actuator deadzone --theta 1.0 1.2", "theta=(1.0, 1.2) is invalid: Theorem 3 needs theta1 > 1"),
    ("--actuator hysteresis", "invalid choice: 'hysteresis'"),
    ("--sampling sobol", "invalid choice: 'sobol'"),
    ("--theta-rule fixed", "invalid choice: 'fixed'"),
    ("--gain printed", "invalid choice: 'printed'"),
    ("--seed -1", "--seed must be >= 0 and < 4294967296, got -1"),
    ("--seed 4294967296", "--seed must be >= 0 and < 4294967296, got 4294967296"),
    ("--traces -1", "--traces must be >= 0, got -1"),
    ("--traces 1000", "--traces=1000 is too many: at most 256"),
    ("--devices 0", "--devices must be > 0, got 0"),
    ("--devices 99", "devices=99 is invalid: this process has"),
    ("--chunk-size 0", "--chunk-size must be > 0, got 0"),
    ("--n 2000000 --chunk-size 2000000", "n=2000000 needs about 41.5 GB of memory and"),
    ("--n 1e7 --t-final 100", "would take about"),
    ("--out {file}/results", "--out {file}/results/backlash is not writable"),
    ("--rerun-save {tmp}", "is a folder: give a file name such as"),
    ("--rerun-save {file}/run.rrd", "--rerun-save folder {file} is not writable"),
    ("--rerun-save run.txt", "--rerun-save run.txt is invalid: a Rerun recording is an .rrd file"),
    ("--rerun-connect http://127.0.0.1:9876", "--rerun-connect 'http://127.0.0.1:9876' is invalid: use rerun+http://HOST:PORT/proxy"),
    ("--rerun-connect rerun+http://127.0.0.1:port/proxy", "is invalid: use rerun+http://HOST:PORT/proxy"),
    ("--rerun-connect rerun+http://127.0.0.1:1/proxy", "no Rerun viewer answers at 127.0.0.1:1"),
    ("--rerun --rerun-save run.rrd", "argument --rerun-save: not allowed with argument --rerun"),
    ("--frobnicate", "unrecognized arguments: --frobnicate"),
    ("--out ''", "--out must name a folder, got '' (use --out . for the current folder)"),
]
# Rows run in a subprocess: they switch JAX to float64, which must not leak into this process.
SUBPROCESS_ONLY = {"--x64 --n 1e8": "n=100000000 needs about 70.8 GB of memory and"}
# Inputs that are not refused, and the test that checks what they get.
OTHER = {
    "--chunk-size 1e9 --n 64": "test_a_chunk_larger_than_n_is_clamped_and_a_diverging_run_writes_complete_results",
    "--theta 1000 1000": "test_a_chunk_larger_than_n_is_clamped_and_a_diverging_run_writes_complete_results",
    "--n 1e6": "test_a_long_run_is_announced_and_yes_overrides_a_refusal",
    "--n 1e7 --t-final 100 --yes": "test_a_long_run_is_announced_and_yes_overrides_a_refusal",
    "Ctrl-C during a simulation": "test_ctrl_c_at_any_stage_exits_130_and_a_rerun_resumes_with_identical_numbers",
    "Ctrl-C between the two actuators": "test_ctrl_c_at_any_stage_exits_130_and_a_rerun_resumes_with_identical_numbers",
    "the same command again": "test_ctrl_c_at_any_stage_exits_130_and_a_rerun_resumes_with_identical_numbers",
    "--rerun with no display": "test_display_problem_names_a_missing_display",
    "--rerun with a stale DISPLAY": "test_cli_rerun_with_a_stale_display_falls_back_to_a_file",
    "an earlier run's files in --out": "test_a_run_owns_its_folder",
}


def _expand(text: str, tmp: Path) -> str:
    return text.format(tmp=tmp, file=tmp / "a_file")


@pytest.fixture
def tmp(tmp_path):
    (tmp_path / "a_file").write_text("not a folder")
    return tmp_path


def _no_simulation(*args, **kwargs):
    raise AssertionError("a simulation started")


def run_main(argv, capsys, monkeypatch):
    """The CLI's main() in this process (JAX already imported), with the simulation forbidden."""
    monkeypatch.setattr(sj, "run_montecarlo", _no_simulation)
    try:
        code = mc.main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    return code, capsys.readouterr()


@pytest.mark.parametrize("args, message", EXIT_2, ids=[a for a, _ in EXIT_2])
def test_each_bad_input_exits_2_with_one_line_before_any_simulation(tmp, capsys, monkeypatch, args, message):
    argv = shlex.split(_expand(args, tmp))
    if "--out" not in argv:
        argv += ["--out", str(tmp / "out")]
    code, io = run_main(argv, capsys, monkeypatch)
    lines = io.err.strip().splitlines()
    assert code == 2 and len(lines) == 1, io.err
    assert _expand(message, tmp) in lines[0] and "error" in lines[0], lines[0]
    assert io.out == ""
    assert sorted(p.name for p in tmp.iterdir()) == ["a_file"]  # no folder made, nothing written


@pytest.mark.parametrize(
    "args, message",
    [
        ("--n ten", "--n must be an integer"),  # the parser
        ("--dt 0.3 --t-final 1", "does not divide"),  # the library's horizon rule, before the scenario
        ("--spread 7", "makes nu^min"),  # the scenario, with JAX
        *SUBPROCESS_ONLY.items(),  # the projected memory, in float64
    ],
)
def test_a_bad_input_is_refused_in_seconds_without_a_traceback(tmp, args, message):
    """At the default n = 10000 and t_final = 10 the simulation alone would take far longer than
    the limit here, so the message comes before compilation."""
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, str(CLI), *shlex.split(args), "--out", str(tmp / "out")], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    elapsed = time.perf_counter() - t0
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and message in lines[0], res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert elapsed < 15, f"took {elapsed:.1f} s"
    assert not (tmp / "out").exists() or not any((tmp / "out").rglob("partial"))


def test_check_horizon_accepts_periods_that_divide_the_horizon():
    assert mc.check_horizon(10.0, 1e-3, 1) == 10000
    assert mc.check_horizon(1.0, 0.1, 1) == 10  # 1.0 / 0.1 = 9.999999999999998 in floats
    assert mc.check_horizon(0.3, 0.1, 4) == 3


def _readme_rows() -> list[str]:
    section = (ROOT / "docs" / "cli.md").read_text()
    rows = [m.group(1) for m in re.finditer(r"^\| `([^`]+)`", section, re.M)]
    return [row.replace("DIR", "{tmp}").replace("FILE", "{file}") for row in rows]


def test_the_readme_table_lists_exactly_the_inputs_tested_here():
    """docs/cli.md's tables, of montecarlo.py and of the other scripts, hold exactly the rows
    tested here and in test_scripts.py, and every other row names a test that exists."""
    import test_scripts

    readme = _readme_rows()
    tested = [a for a, _ in EXIT_2 + test_scripts.EXIT_2] + list(SUBPROCESS_ONLY) + list(OTHER) + list(test_scripts.OTHER)
    assert len(readme) >= 150
    assert sorted(readme) == sorted(tested), set(readme) ^ set(tested)
    names = set(OTHER.values()) | set(test_scripts.OTHER.values())
    here = set(globals()) | {
        n for m in ("test_cli.py", "test_rerun.py", "test_scripts.py", "test_certify.py", "test_check.py") for n in _names_in(m)
    }
    assert names <= here, names - here


def _names_in(module: str) -> set:
    return set(re.findall(r"^def (test_\w+)", (ROOT / "tests" / module).read_text(), re.M))


# ---- what a run writes -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def diverged():
    """theta = 150: a quarter of the draws diverge within 0.3 s (the 3 worst traced ones), the
    nominal one does not."""
    return sj.run_montecarlo(sj.paper_scenario("backlash", theta=(150.0, 150.0)), 64, t_final=0.3, recording=sj.Recording(traces=2))


def test_a_diverging_report_gets_every_file_figure_and_rerun_note(diverged, tmp_path):
    from rerun.chunk import RrdReader

    from sandwich_jax import rerun_log
    from sandwich_jax.plotting import figures_for
    from sandwich_jax.results import write_run

    assert 0 < diverged.counts()["nonfinite"] < 64 and diverged.envelope is not None
    out = write_run(diverged, tmp_path, figures=figures_for(diverged))
    assert [p.name for p in out["figures"]] == [
        "fig_4_5_6_nominal_envelope.png",
        "sliding_band.png",
        "width_ratio_histogram.png",
        "phase_portrait.png",
    ]
    assert all(p.stat().st_size > 10_000 for p in out["figures"])
    summary = json.loads(out["summary"].read_text())
    k = int(diverged.traces.per_draw["nonfinite"].sum())
    assert 0 < k < 6 and summary["traces_diverged"].startswith(f"{k} of 6 traced draws diverged, not drawn (worst #1")
    assert "figure_errors" not in summary
    finite = int((diverged.reached & ~diverged.nonfinite).sum())
    assert f"violations among the {finite} draws that reached the layer and stayed finite" in out["report"].read_text()
    rec = rerun_log.send_report(diverged, save=tmp_path / "run.rrd")
    rec.disconnect()
    values = {}
    for ch in RrdReader(tmp_path / "run.rrd").stream():
        batch = ch.to_record_batch()
        if not ch.is_static and "Scalars:scalars" in batch.schema.names:
            values.setdefault(ch.entity_path, []).extend(batch.column("Scalars:scalars").to_pylist())
    assert "/backlash/notes" in {ch.entity_path for ch in RrdReader(tmp_path / "run.rrd").stream()}
    s = np.array(values["/backlash/traces/s"])
    assert s.shape[1] == 6 - k and np.isfinite(s).all()  # the finite traced draws only, no NaN series


def _figures(report, monkeypatch):
    """{file name: matplotlib figure} of the report, kept open."""
    from sandwich_jax import plotting

    figs = {}
    monkeypatch.setattr(plotting, "save_figure", lambda fig, path: figs.setdefault(Path(path).name, fig))
    plotting.save_figures(report, "unused")
    return figs


def test_figures_use_the_plants_state_names_and_the_papers_numbers_only_on_its_scenario(diverged, monkeypatch):
    import dataclasses

    figs = _figures(diverged, monkeypatch)
    assert figs["phase_portrait.png"].axes[0].get_xlabel() == "angle x1 [rad]"
    assert figs["fig_4_5_6_nominal_envelope.png"].axes[0].get_title(loc="left").startswith("Fig. 4: angle x1")
    robot = sj.robot_arm()
    plant = sj.Plant(2, robot.h, robot.g, robot.param_sets, name="cart", state_names=("pos", "vel"), state_units=("m", "m/s"))
    mine = sj.make_scenario(plant, sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01, controller=sj.Theorem4((150.0, 150.0)))
    figs = _figures(dataclasses.replace(diverged, scenario=mine), monkeypatch)
    assert set(figs) == {"nominal_envelope.png", "sliding_band.png", "width_ratio_histogram.png", "phase_portrait.png"}
    titles = [ax.get_title(loc=loc) for fig in figs.values() for ax in fig.axes for loc in ("left", "center")]
    assert not any("Fig." in t for t in titles)
    assert figs["phase_portrait.png"].axes[0].get_ylabel() == "vel x2 [m/s]"
    note = f"{int(diverged.traces.per_draw['nonfinite'].sum())} of 6 traced draws diverged, not drawn"
    assert all(any(note in t.get_text() for t in figs[name].texts) for name in ("sliding_band.png", "phase_portrait.png"))


def test_a_run_owns_its_folder(diverged, tmp_path, monkeypatch):
    """An earlier run's files go (its summary first), a user's own file stays, the new summary
    lists exactly the run's files; a write that fails half-way leaves no summary behind."""
    from sandwich_jax import results

    (tmp_path / "summary.json").write_text(json.dumps({"files": ["draws.npz", "old_extra.png", "summary.json"]}))
    for name in ("old_extra.png", "phase_portrait.png", "report.md", ".draws.npz.x1y2.tmp", "notes.txt"):
        (tmp_path / name).write_text("from an earlier run")
    out = results.write_run(diverged, tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    summary = json.loads(out["summary"].read_text())
    assert names == set(summary["files"]) | {"notes.txt"} and set(summary["files"]) == {"draws.npz", "report.md", "summary.json"}
    assert {"summary.json", "old_extra.png", "phase_portrait.png", ".draws.npz.x1y2.tmp"} <= set(out["removed"])
    assert out["summary"].stat().st_mtime_ns >= max((tmp_path / f).stat().st_mtime_ns for f in summary["files"])

    def broken(*args):
        raise OSError("disk full")

    monkeypatch.setattr(results, "render_markdown", broken)
    with pytest.raises(OSError, match="disk full"):
        results.write_run(diverged, tmp_path)
    # the summary left vouches for the new draws alone, marked incomplete, and no file of the earlier run is left
    first = json.loads((tmp_path / "summary.json").read_text())
    assert first["files"] == ["draws.npz", "summary.json"] and list(first["sha256"]) == ["draws.npz"] and first["incomplete"]
    assert {p.name for p in tmp_path.iterdir()} == {"draws.npz", "summary.json", "notes.txt"}
    assert results.finished_run(tmp_path, lambda: {}) == (None, "it is incomplete (a file did not fit)")


# ---- projected cost ----------------------------------------------------------------------------


def test_a_long_run_is_announced_and_yes_overrides_a_refusal(tmp, capsys, monkeypatch):
    """--n 1e6 runs with an estimate; --n 1e7 --t-final 100 is refused, and with --yes it runs."""
    cases = {
        "--n 1e6": "montecarlo.py: this run will take about",
        "--n 1e7 --t-final 100 --yes": "montecarlo.py: going ahead (--yes): would take",
    }
    for args, line in cases.items():
        with pytest.raises(AssertionError, match="a simulation started"):  # it went ahead to the simulation
            run_main([*shlex.split(args), "--out", str(tmp / "out"), "--no-figures"], capsys, monkeypatch)
        assert line in capsys.readouterr().err
    proj = sj.projected_cost(10**6, 4096, 10_000, 1, "float32", 2, 2)
    assert 100 < proj["time"] < 1000 and proj["memory"] < 2e9
    assert sj.projected_cost(10**8, 4096, 10_000, 1, "float64", 2, 1)["disk"] > 2e10  # the 22 GB of checkpoints the issue saw


# ---- a finished run loaded back --------------------------------------------------------------


def test_load_report_round_trips_every_per_draw_array_and_replays(diverged, tmp_path, monkeypatch):
    from sandwich_jax._report import PER_DRAW
    from sandwich_jax.plotting import figures_for, save_figures
    from sandwich_jax.results import load_report, write_run

    write_run(diverged, tmp_path, figures=figures_for(diverged))
    monkeypatch.setattr(platform, "python_version", lambda: "0.0.0")  # a later reader's environment is not the run's
    loaded = load_report(tmp_path)
    assert loaded.summary()["environment"] == diverged.environment and diverged.environment["python"] != "0.0.0"
    assert loaded.scenario == diverged.scenario and loaded.settings == diverged.settings
    for name in PER_DRAW:  # as written: floats in float32, the rest exactly
        want = getattr(diverged, name)
        np.testing.assert_array_equal(getattr(loaded, name), want.astype(np.float32) if want.dtype.kind == "f" else want, err_msg=name)
    assert loaded.params.keys() == diverged.params.keys()
    for name, v in diverged.params.items():  # exactly, in the run's dtype: any draw replays as in the run
        assert loaded.params[name].dtype == v.dtype and np.array_equal(loaded.params[name], v), name
    for name, band in diverged.envelope.bands.items():
        for stat, v in band.items():
            np.testing.assert_array_equal(loaded.envelope.bands[name][stat], v)
    assert (
        loaded.traces.kinds == diverged.traces.kinds
        and loaded.traces.labels == diverged.traces.labels
        and np.array_equal(loaded.traces.indices, diverged.traces.indices)
    )
    np.testing.assert_array_equal(loaded.traces.signals["s"], diverged.traces.signals["s"])
    assert loaded.counts() == diverged.counts()
    again, mine = sj.replay(loaded, 7), sj.replay(diverged, 7)
    for name in PER_DRAW:
        np.testing.assert_array_equal(again[0][name], mine[0][name], err_msg=name)
    assert len(save_figures(loaded, tmp_path / "figures")) == 4


def test_load_report_needs_a_users_plant_and_names_a_missing_run(diverged, tmp_path):
    import dataclasses

    from sandwich_jax.results import load_report, write_run

    robot = sj.robot_arm()
    plant = sj.Plant(2, robot.h, robot.g, robot.param_sets, name="cart", state_names=("pos", "vel"), state_units=("m", "m/s"))
    mine = sj.make_scenario(plant, sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01, controller=sj.Theorem4((150.0, 150.0)))
    write_run(dataclasses.replace(diverged, scenario=mine, traces=None), tmp_path)
    with pytest.raises(ValueError, match=r"plant 'cart' is not built in \(robot_arm, jerk_duffing\): pass plant="):
        load_report(tmp_path)
    loaded = load_report(tmp_path, plant=plant)
    assert loaded.scenario == mine and loaded.scenario.plant.state_names == ("pos", "vel")
    with pytest.raises(ValueError, match=rf"^{tmp_path / 'nothing'} does not exist: give the folder of a finished run"):
        load_report(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"holds no finished run: summary.json is missing"):
        load_report(tmp_path / "empty")
    (tmp_path / "shard").mkdir()
    (tmp_path / "shard" / "shard.json").write_text("{}")
    with pytest.raises(ValueError, match=r"shard holds one shard of a job array, not a finished run: merge the shards with"):
        load_report(tmp_path / "shard")
    (tmp_path / "shard.json").write_text("{}")  # a finished run where a shard once ran (both write results/<actuator>/) loads
    assert load_report(tmp_path, plant=plant).scenario == mine
    with pytest.raises(
        ValueError, match=rf"^{tmp_path / 'summary.json'} is a file: give the folder of a finished run, such as '{tmp_path}'"
    ):
        load_report(tmp_path / "summary.json")
    with pytest.raises(ValueError, match=r"^folder=5 is invalid: give the folder of a finished run, a path such as"):
        load_report(5)
