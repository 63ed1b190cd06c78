"""experiments/montecarlo.py: the files it promises, and one-line errors (exit 2) for bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "experiments" / "montecarlo.py"


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_a_small_run_writes_every_promised_file(tmp_path):
    res = run_cli("--n", 64, "--t-final", 0.5, "--traces", 2, "--seed", 3, "--out", tmp_path)
    assert res.returncode == 0, res.stderr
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
        assert summary["settings"]["n"] == 64 and summary["settings"]["seed"] == 3 and summary["scenario"]["actuator"] == act
        with np.load(folder / "draws.npz") as z:
            assert z["width_ratio"].shape == (64,) and z["param_a1"].shape == (64,)
        assert "Worst draws" in (folder / "report.md").read_text()
        assert (folder / "phase_portrait.png").stat().st_size > 10_000
        assert act in res.stdout
    assert "violations" in res.stdout and "CP95" in res.stdout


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
    ):
        assert flag in res.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--n", "0"], "--n must be > 0"),
        (["--n", "ten"], "--n must be a positive integer"),
        (["--dt", "0"], "--dt must be > 0"),
        (["--dt=-1e-3"], "--dt must be > 0"),
        (["--dt", "20"], "--dt=20 is invalid: the control period must not exceed --t-final"),
        (["--rho", "1.0"], "--rho=1.0 is invalid"),
        (["--rho", "1.5"], "--rho=1.5 is invalid"),
        (["--spread", "7"], "makes nu^min"),
        (["--theta", "0.5", "1.0"], "theta=(0.5, 1.0) is invalid"),
        (["--actuator", "hysteresis"], "invalid choice: 'hysteresis'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line_before_any_simulation(tmp_path, args, message):
    out = tmp_path / "out"
    res = run_cli(*args, "--out", out)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert not any(out.rglob("*.json")) and not any(out.rglob("*.npz"))


def test_an_unwritable_out_folder_exits_2(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    res = run_cli("--n", 10, "--out", blocker / "results")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not writable" in lines[0] and "Traceback" not in res.stderr


@pytest.mark.parametrize(
    "script, args, files",
    [
        (
            "worstcase.py",
            ["--actuator", "deadzone", "--budget", "32", "--spread", "1.0", "--t-final", "0.3"],
            ["summary.json", "worstcase.md", "deadzone_width_spread1.png"],
        ),
        ("sweep.py", ["--what", "spread", "--n", "16", "--t-final", "0.3"], ["sweeps.json", "sweeps.md", "sweep_spread.png"]),
        (
            "baselines.py",
            ["--actuator", "deadzone", "--n", "16", "--t-final", "0.3"],
            ["baselines.json", "baselines.md", "nominal_trajectories.png"],
        ),
    ],
)
def test_the_experiment_scripts_write_their_results(tmp_path, script, args, files):
    res = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / script), *args, "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr
    for name in files:
        assert (tmp_path / name).stat().st_size > 0, name
