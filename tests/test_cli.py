"""experiments/montecarlo.py: the files it promises, a diverging run, Ctrl-C and resume (the bad
inputs are in test_reliability.py).

Every run here uses the settings of SMALL (t_final 0.5 s, chunks of 64 draws), which test_rerun.py
and test_montecarlo.py use too: they all run the same compiled programs (conftest.py).
"""

import functools
import importlib
import json
import re
import signal
import subprocess

import _run
import montecarlo
import numpy as np
import pytest
from cli_helpers import ROOT, cli_command, cli_env, run_cli, run_main

SMALL = ["--t-final", 0.5, "--chunk-size", 64]


def test_a_small_run_writes_every_promised_file(tmp_path, capsys):
    code, stdout, stderr = run_main(montecarlo.main, "--n", 64, *SMALL, "--traces", 2, "--seed", 3, "--out", tmp_path, capsys=capsys)
    assert code == 0, stderr
    for act in ("backlash", "deadzone"):
        folder = tmp_path / act
        names = {p.name for p in folder.iterdir()}
        expected = {
            "summary.json",
            "draws.npz",
            "report.md",
            "fig_4_5_6_nominal_envelope.png",
            "sliding_band.png",
            "width_ratio_histogram.png",
            "phase_portrait.png",
        }
        assert expected <= names, expected - names
        assert "partial" not in names  # the resume chunks are gone once the results are written
        summary = json.loads((folder / "summary.json").read_text())
        assert sorted(summary["files"]) == sorted(names)  # the folder holds this run's files, all listed
        assert summary["settings"]["n"] == 64 and summary["settings"]["seed"] == 3 and summary["scenario"]["actuator"] == act
        with np.load(folder / "draws.npz") as z:
            assert z["width_ratio"].shape == (64,) and z["param_a1"].shape == (64,)
        assert "Worst draws" in (folder / "report.md").read_text()
        assert (folder / "phase_portrait.png").stat().st_size > 10_000
        assert act in stdout and str(folder.resolve()) in stdout
        assert re.search(
            rf"^{act}: compile [\d.]+ s, simulate [\d.e-]+ s, traces [\d.]+ s, figures [\d.e-]+ s, files [\d.e-]+ s -> ", stderr, re.M
        )
    assert "violations" in stdout and "CP95" in stdout and "forbidden" in stdout
    total = float(re.search(r"^total ([\d.]+) s", stdout, re.M).group(1))
    stages = re.search(r"^time by stage: (.*) \((compilation cache .*|no compilation cache)\)$", stdout, re.M).group(1)
    seconds = dict((name, float(t)) for name, t in re.findall(r"([a-z -]+?) ([\d.]+) s(?:, |$)", stages))
    assert list(seconds) == ["start-up and checks", "compile", "simulate", "traced draws", "figures", "writing", "other"]
    assert abs(sum(seconds.values()) - total) <= 0.1 * len(seconds)  # every second of the run in one stage (rounded to 0.1 s)


def test_the_compilation_cache_is_outside_the_repository_and_can_be_turned_off(tmp_path, monkeypatch):
    class Config:
        def __init__(self):
            self.values = {}

        def update(self, name, value):
            self.values[name] = value

    def use(*argv, env=None):
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
        for k, v in (env or {}).items():
            monkeypatch.setenv(k, v)
        args = montecarlo.build_parser().parse_args(list(argv))
        jax = type("jax", (), {"config": Config()})()
        _run.use_compile_cache(args, jax)
        return args, jax.config.values

    args, values = use(env={"XDG_CACHE_HOME": str(tmp_path / "xdg")})
    folder = tmp_path / "xdg" / "sandwich_jax" / "xla"
    assert folder.is_dir() and values["jax_compilation_cache_dir"] == str(folder) == args.cache
    assert not str(folder.resolve()).startswith(str(ROOT.resolve()))
    args, values = use("--no-compile-cache", env={"XDG_CACHE_HOME": str(tmp_path / "other")})
    assert values == {"jax_enable_compilation_cache": False} and args.cache is None and not (tmp_path / "other").exists()
    args, values = use(env={"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "mine")})
    assert values == {} and args.cache == str(tmp_path / "mine")  # the caller's own cache, as JAX reads it
    (tmp_path / "file").write_text("")
    args, values = use(env={"XDG_CACHE_HOME": str(tmp_path / "file")})  # a folder that cannot be made
    assert values == {} and args.cache is None


def test_the_table_names_folders_in_the_repository_relative_to_its_root(tmp_path, capsys):
    """The committed sample table must not carry the machine's own paths: the default folders are
    absolute, the line prints them from the repository root; a folder elsewhere stays as given."""
    _run.print_table([], 1.0, 0.5, [ROOT / "results" / "backlash", ROOT / "experiments" / ".." / "results" / "deadzone", tmp_path])
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.endswith(f"results in results/backlash, results/deadzone, {tmp_path}"), last


def test_help_explains_the_options():
    res = run_cli("--help")
    assert res.returncode == 0
    for flag in (
        "--n",
        "--actuator",
        "--rho",
        "--spread",
        "--sampling",
        "--t-final",
        "--dt",
        "--substeps",
        "--seed",
        "--x64",
        "--theta-rule",
        "--gain",
        "--traces",
        "--devices",
        "--out",
        "--yes",
        "--rerun-connect",
        "--no-compile-cache",
    ):
        assert flag in res.stdout


@pytest.mark.slow  # twins: test_reliability's chunk row and its diverging report with every file, in-process
def test_a_chunk_larger_than_n_is_clamped_and_a_diverging_run_writes_complete_results(tmp_path):
    """theta = 1000 makes every draw diverge: the run still writes every file, and says so."""
    args = ["--chunk-size", "1e9", "--n", 64, "--theta", 1000, 1000, "--t-final", 0.3, "--traces", 2, "--actuator", "backlash"]
    res = run_cli(*args, "--out", tmp_path)
    assert res.returncode == 0, res.stderr
    assert "--chunk-size=1000000000 is more than --n=64: using chunks of 64" in res.stderr and "Traceback" not in res.stderr
    folder = tmp_path / "backlash"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["settings"]["chunk_size"] == 64 and summary["counts"]["nonfinite"] == 64
    assert summary["traces_diverged"].startswith("6 of 6 traced draws diverged, not drawn")
    for name in summary["files"]:
        assert (folder / name).stat().st_size > 0, name
    assert {"draws.npz", "report.md", "phase_portrait.png", "sliding_band.png"} <= set(summary["files"])
    assert "6 of 6 traced draws diverged" in (folder / "report.md").read_text()
    row = next(line for line in res.stdout.splitlines() if line.startswith("backlash"))
    assert row.split()[1:3] == ["64", "0/0"] and row.split()[6] == "64"  # no finite reached draw, 64 diverged
    assert "g_m<=0" in res.stdout


def _interrupt(args, pattern: str):
    """Start the CLI, send SIGINT once a stderr line matches ``pattern``: (exit code, stderr lines).
    The child gets the default SIGINT disposition, as in a terminal: a suite started in the
    background of a non-interactive shell ignores SIGINT, and a child would inherit that."""
    restore = functools.partial(signal.signal, signal.SIGINT, signal.SIG_DFL)
    proc = subprocess.Popen(
        cli_command(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=cli_env(), preexec_fn=restore
    )
    lines = []
    for line in proc.stderr:
        lines.append(line.rstrip("\n"))
        if re.search(pattern, line):
            proc.send_signal(signal.SIGINT)
            break
    _, rest = proc.communicate(timeout=300)
    return proc.returncode, lines + rest.splitlines()


def _interrupt_in_process(monkeypatch, act: str):
    """The KeyboardInterrupt a Ctrl-C raises, once ``act`` has saved its first chunk (in order,
    with no race against the run's end)."""
    report_progress = _run.Progress.__call__

    def progress(self, done, total):
        report_progress(self, done, total)
        if self.label == act:
            raise KeyboardInterrupt

    monkeypatch.setattr(_run.Progress, "__call__", progress)


def test_ctrl_c_at_any_stage_exits_130_and_a_rerun_resumes_with_identical_numbers(tmp_path, capsys, monkeypatch):
    """A real SIGINT during a simulation (a million draws, so the run cannot end first): exit 130
    with one line, the finished chunks kept. Then, in this process, Ctrl-C during the first
    actuator's simulation and during the second's: each time 130 with one line; each rerun resumes
    the kept chunks and reuses the finished actuator, and the numbers match an uninterrupted run
    draw for draw."""
    import sandwich_jax as sj

    common = [*SMALL, "--traces", 1, "--no-figures"]
    code, lines = _interrupt(["--n", 10**6, *common, "--out", tmp_path / "long"], r"^backlash +\[.*\] \d+/1000000 draws")
    assert code == 130 and not any("Traceback" in line for line in lines), lines
    assert lines[-1].startswith("interrupted during backlash: simulation; ") and "rerun the same command to resume" in lines[-1], lines
    assert any((tmp_path / "long" / "backlash" / "partial").glob("chunk_*.npz"))

    n = 1024  # 16 chunks
    args = ["--n", n, *common, "--out", tmp_path]
    for act in ("backlash", "deadzone"):
        with monkeypatch.context() as m:
            _interrupt_in_process(m, act)
            code, _, stderr = run_main(montecarlo.main, *args, capsys=capsys)
        kept = tmp_path / act / "partial"
        assert code == 130 and stderr.splitlines()[-1] == (
            f"interrupted during {act}: simulation; 1 finished chunks kept in {kept}; rerun the same command to resume"
        ), stderr
    assert "(1 of 16 chunks resumed)" in stderr.split("backlash: compile")[1].splitlines()[0]  # the second run's backlash
    backlash = tmp_path / "backlash" / "summary.json"
    before = backlash.stat().st_mtime_ns
    code, _, stderr = run_main(montecarlo.main, *args, capsys=capsys)
    assert code == 0, stderr
    assert "backlash: finished earlier with the same settings, not simulated again" in stderr
    assert "(1 of 16 chunks resumed)" in stderr.split("deadzone: compile")[1].splitlines()[0]
    assert backlash.stat().st_mtime_ns == before and not (tmp_path / "deadzone" / "partial").exists()
    for act in ("backlash", "deadzone"):
        ref = sj.run_montecarlo(sj.paper_scenario(act), n, t_final=0.5, chunk_size=64, recording=sj.Recording(traces=0, worst=0))
        with np.load(tmp_path / act / "draws.npz") as z:
            for name, arr in ref.arrays().items():
                np.testing.assert_array_equal(z[name], arr.astype(np.float32) if arr.dtype.kind == "f" else arr, err_msg=name)


@pytest.mark.parametrize(
    "script, args, files",
    [
        (
            "worstcase.py",
            ["--actuator", "deadzone", "--budget", "32", "--spread", "1.0", "--t-final", "0.5"],
            ["summary.json", "worstcase.md", "deadzone_width_spread1.png"],
        ),
        ("sweep.py", ["--what", "spread", "--n", "32", "--t-final", "0.5"], ["sweeps.json", "sweeps.md", "sweep_spread.png"]),
        pytest.param(  # slow twin: the baselines run through the library in test_search_sweeps_baselines.py
            "baselines.py",
            ["--actuator", "deadzone", "--n", "16", "--t-final", "0.3"],
            ["baselines.json", "baselines.md", "nominal_trajectories.png"],
            marks=pytest.mark.slow,
        ),
    ],
)
def test_the_experiment_scripts_write_their_results(tmp_path, capsys, script, args, files):
    code, _, stderr = run_main(importlib.import_module(script.removesuffix(".py")).main, *args, "--out", tmp_path, capsys=capsys)
    assert code == 0, stderr
    for name in files:
        assert (tmp_path / name).stat().st_size > 0, name
