"""Reliability of every experiment script besides montecarlo.py (test_reliability.py): each bad input
is refused with one line and exit code 2 before any work and without creating a folder; Ctrl-C
and SIGTERM end each one with one line (130, 143); a second run into a folder in use is refused;
a figure that fails after the work costs no results. The table of bad inputs in docs/cli.md holds
exactly the rows here (test_reliability.py keeps them equal)."""

import argparse
import importlib
import math
import shlex
import signal
import subprocess
import time

import pytest
from cli_helpers import ROOT, cli_command, cli_env, run_main

import sandwich_jax as sj
from sandwich_jax import search, sweeps

# (script and arguments, what the one-line message must say). {tmp} is a fresh folder (also an
# empty merge.py shard folder), {file} a plain file in it; every row runs with --out {tmp}/out
# (bench.py: --json {tmp}/out/b.json) unless it gives its own.
EXIT_2 = [
    ("baselines.py --n 0", "--n must be > 0, got 0"),
    ("baselines.py --n 1e12", "n=1000000000000 is too large: at most 2146435072 draws"),
    ("bench.py --n 2e9", "n=2000000000 needs about 801 GB of memory and"),
    (
        "baselines.py --n 1e3 --t-final 0.0015",
        "the control period dt=0.001 does not divide --t-final=0.0015 (1.5 periods): use --t-final 0.001 or 0.002",
    ),
    ("baselines.py --t-final inf", "--t-final must be a finite number > 0, got inf"),
    ("baselines.py --seed -1", "--seed must be >= 0 and < 4294967296, got -1"),
    ("baselines.py --seed 4294967296", "--seed must be >= 0 and < 4294967296, got 4294967296"),
    ("baselines.py --actuator hysteresis", "invalid choice: 'hysteresis'"),
    ("baselines.py --out {file}", "--out {file} is not writable (a file, not a folder): choose a folder you can write to"),
    ("baselines.py --out {file}/sub", "--out {file}/sub is not writable (Not a directory)"),
    ("baselines.py --out ''", "--out must name a folder, got '' (use --out . for the current folder)"),
    ("baselines.py --cluster-timeout 0", "--cluster-timeout must be > 0, got 0"),
    ("baselines.py --coordinator h:1 --num-processes 2", "coordinator, num_processes and process_id go together: give all three"),
    ("sweep.py --n ten", "--n must be an integer > 0, got 'ten'"),
    ("sweep.py --n 1e3 --t-final 0.0015", "the control period dt=0.001 does not divide --t-final=0.0015"),
    ("sweep.py --t-final inf", "--t-final must be a finite number > 0, got inf"),
    (
        "sweep.py --what dt --t-final 0.01",
        "the dt sweep (periods 0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02 s): the control period dt=0.02 is invalid",
    ),
    ("sweep.py --what speed", "invalid choice: 'speed'"),
    ("sweep.py --out {file}", "--out {file} is not writable (a file, not a folder)"),
    ("sweep.py --out ''", "--out must name a folder, got ''"),
    ("worstcase.py --dt 0.3 --t-final 1", "--dt=0.3 does not divide --t-final=1 (3.333 periods): use --t-final 0.9 or 1.2, or --dt 0.25"),
    ("worstcase.py --t-final inf", "--t-final must be a finite number > 0, got inf"),
    ("worstcase.py --dt 20", "--dt=20 is invalid: the control period must not exceed --t-final=10"),
    ("worstcase.py --budget 1e3 --popsize 2e3", "--budget=1000 is less than --popsize=2000: give a budget of at least one population"),
    ("worstcase.py --popsize 2", "--popsize must be >= 4, got 2"),
    ("worstcase.py --spread 0", "--spread must be > 0, got 0"),
    ("worstcase.py --spread 1 7", "rho*spread=1.05 makes nu^min = -0.05 <= 0 at spread=7.0"),
    ("worstcase.py --out {file}", "--out {file} is not writable (a file, not a folder)"),
    ("certify.py --dt=-1e-3", "--dt must be >= 0, got -1e-3"),
    ("certify.py --dt inf", "--dt must be a finite number >= 0, got inf"),
    ("certify.py --dt-sweep 0 nan", "--dt-sweep must be a finite number >= 0, got nan"),
    ("certify.py --max-cells 0", "--max-cells must be > 0, got 0"),
    ("certify.py --max-cells 2.5", "--max-cells must be an integer > 0, got '2.5'"),
    ("certify.py --sweep-cells ten", "--sweep-cells must be an integer > 0, got 'ten'"),
    ("certify.py --out {file}", "--out {file} is not writable (a file, not a folder)"),
    ("certify.py --out {file}/sub", "--out {file}/sub is not writable (Not a directory)"),
    ("certify.py --coordinator h:1", "unrecognized arguments: --coordinator h:1"),
    ("margin.py --dt 0", "--dt must be > 0, got 0"),
    ("margin.py --tol 1", "--tol must be > 0 and < 1, got 1"),
    ("margin.py --budget 100", "--budget must be >= 128, got 100"),
    ("margin.py --boxes 0", "--boxes must be >= 1, got 0"),
    ("margin.py --gap-goal 1", "--gap-goal must be > 0.001 and < 1, got 1"),
    ("margin.py --knob rho", "invalid choice: 'rho'"),
    ("margin.py --out {file}", "--out {file} is not writable (a file, not a folder)"),
    ("bench.py --reps 0", "--reps must be > 0, got 0"),
    ("bench.py --n 1e3 --t-final 0.0015", "the control period dt=0.001 does not divide --t-final=0.0015"),
    ("bench.py --t-final inf", "--t-final must be a finite number > 0, got inf"),
    ("bench.py --json {tmp}", "--json {tmp} is a folder: give a file name such as {tmp}/bench.json"),
    ("bench.py --json {file}/b.json", "--json folder {file} is not writable (a file, not a folder)"),
    ("bench.py --rows engine,proofs", "--rows 'engine,proofs' is invalid: give a comma-separated choice of engine, certificates, margins"),
    ("bench.py --rows certificates --baseline {tmp}", "--baseline {tmp} holds no sandwich_jax package"),
    ("bench.py --baseline {tmp}", "--baseline compares the proof rows: give --rows certificates, margins or both"),
    ("bench.py --rows checks --baseline {tmp}", "--rows checks times the checker against the prover in one process: leave out --baseline"),
    ("check.py {tmp}/none", "{tmp}/none is not a folder: give the folder that holds certificate.json and certificate.npz"),
    ("check.py {tmp}", "{tmp}/certificate.json is missing: Certificate.save(folder) writes certificate.json and certificate.npz"),
    ("check.py {tmp} {tmp}", "unrecognized arguments: {tmp} (see --help)"),  # one line, as every script's
    ("merge.py --out {file} {tmp}", "--out {file} is not writable (a file, not a folder)"),
    ("merge.py --out '' {tmp}", "--out must name a folder, got ''"),
    ("merge.py --out {tmp}/out {tmp}", "{tmp} holds no shard (no <actuator>/shard.json)"),
    ("merge.py --out {tmp}/out", "the following arguments are required: SHARD_DIR"),
    ("merge.py --coordinator h:1 {tmp}", "unrecognized arguments: --coordinator"),
    ("baselines.py --t-final 0", "--t-final must be > 0, got 0"),
    ("baselines.py --n 1.5", "--n must be an integer > 0, got '1.5'"),
    ("baselines.py --frobnicate", "unrecognized arguments: --frobnicate"),
    ("sweep.py --seed 1e10", "--seed must be >= 0 and < 4294967296, got 1e10"),
    ("sweep.py --out {file}/sub", "--out {file}/sub is not writable (Not a directory)"),
    ("sweep.py --cluster-timeout 0", "--cluster-timeout must be > 0, got 0"),
    ("sweep.py --num-processes 0", "--num-processes must be > 0, got 0"),
    ("worstcase.py --budget 0", "--budget must be > 0, got 0"),
    ("worstcase.py --popsize ten", "--popsize must be an integer >= 4, got 'ten'"),
    ("worstcase.py --seed -1", "--seed must be >= 0 and < 4294967296, got -1"),
    ("worstcase.py --spread nan", "--spread must be a finite number > 0, got nan"),
    ("worstcase.py --spread 1 1.6 1", "--spread gives 1 twice: give each value once"),
    ("worstcase.py --actuator deadzone --spread 1 2 7", "rho*spread=1.05 makes mu_r^min = -0.05 <= 0 at spread=7.0"),
    ("worstcase.py --out ''", "--out must name a folder, got ''"),
    ("worstcase.py --out {file}/sub", "--out {file}/sub is not writable (Not a directory)"),
    ("worstcase.py --process-id -1", "--process-id must be >= 0, got -1"),
    ("certify.py --dt-sweep=-1e-3", "--dt-sweep must be >= 0, got -1e-3"),
    ("certify.py --out ''", "--out must name a folder, got ''"),
    ("certify.py --actuator hysteresis", "invalid choice: 'hysteresis'"),
    ("margin.py --dt inf", "--dt must be a finite number > 0, got inf"),
    ("margin.py --tol 0", "--tol must be > 0 and < 1, got 0"),
    ("margin.py --budget 1e2", "--budget must be >= 128, got 1e2"),
    ("margin.py --seed -1", "--seed must be >= 0 and < 4294967296, got -1"),
    ("margin.py --out ''", "--out must name a folder, got ''"),
    ("margin.py --out {file}/sub", "--out {file}/sub is not writable (Not a directory)"),
    ("margin.py --x0-set box", "invalid choice: 'box'"),
    ("margin.py --coordinator h:1", "unrecognized arguments: --coordinator h:1"),
    ("probability.py --values 1.3 0", "--values must be > 0, got 0"),
    ("probability.py --budget 0", "--budget must be > 0, got 0"),
    ("probability.py --draws 0", "--draws must be >= 1, got 0"),
    ("probability.py --knob speed", "invalid choice: 'speed'"),
    ("probability.py --values 1.3 1.4 --budget 1 2 3", "--budget gives 3 values for 2 --values: give one, or one per value"),
    ("probability.py --out {file}", "--out {file} is not writable (a file, not a folder)"),
    ("probability.py --values 1.3 1.3", "--values gives 1.3 twice: give each value once"),
    ("probability.py --values 1.3 5", "--values=5.0 is invalid: give a spread value in (0, 4]"),  # every value before the first is computed
    ("probability.py --knob dt --values 1.3", "--values=1.3 is invalid: give a dt value in (0, 0.05]"),
    ("probability.py --knob theta --values 0.9", "--values=0.9 is invalid: give a theta value in (1, 20]"),
    ("margin.py --knob dt --dt 1", "--dt=1.0 is invalid: give a dt value in (0, 0.05]"),  # the design value, where the search starts
    ("bench.py --n 0", "--n must be > 0, got 0"),
    ("bench.py --reps 1.5", "--reps must be an integer > 0, got '1.5'"),
    ("bench.py --cluster-timeout 0", "--cluster-timeout must be > 0, got 0"),
    ("merge.py --out {file}/sub {tmp}", "--out {file}/sub is not writable (Not a directory)"),
    ("merge.py --out {tmp}/out {file}", "{file} holds no shard (no <actuator>/shard.json)"),
]
# Inputs that are not refused, and the test that checks what they get.
OTHER = {
    "Ctrl-C or SIGTERM in any script": "test_ctrl_c_and_sigterm_end_every_script_with_one_line",
    "certify.py, Ctrl-C during a certificate": "test_a_real_signal_ends_a_script_inside_its_work",
    "probability.py, Ctrl-C during the branch and bound": "test_probability_py_interrupted_keeps_the_boxes_decided_and_resumes_them",
    "a second run into a folder in use": "test_a_second_run_into_a_folder_in_use_is_refused_and_sigterm_ends_the_first",
    "montecarlo.py, SIGTERM during a simulation": "test_a_second_run_into_a_folder_in_use_is_refused_and_sigterm_ends_the_first",
    "a figure that fails after the work": "test_a_figure_that_fails_costs_no_results",
    "certify.py, an undecided certificate": "test_undecided_says_which_limit_stopped_it_where_and_what_to_try",
    "check.py, a folder it cannot read": "test_the_script_runs_without_jax_and_bad_input_exits_2",
    "check.py, a broken proof": "test_a_broken_certificate_is_rejected_naming_what_fails",
    "montecarlo.py --certify": "test_monte_carlo_widths_stay_inside_the_certified_layer",
    "sweep.py --n 1e3": "test_counts_may_be_written_like_1e3",
    "baselines.py --n 2_000": "test_counts_may_be_written_like_1e3",
    "certify.py --max-cells 1e4": "test_counts_may_be_written_like_1e3",
    "worstcase.py --budget 2e3": "test_counts_may_be_written_like_1e3",
}
WORK = {  # what each script computes: forbidden in the refusal rows
    "baselines": (sj, "run_montecarlo"),
    "bench": (sj, "run_montecarlo"),
    "sweep": (sweeps, "run_sweep"),
    "worstcase": (search, "worst_case_search"),
    "certify": (sj, "certify"),
    "margin": (sj, "margin"),
    "probability": (sj, "failure_probability"),
    "merge": (sj.cluster, "merge_shards"),
}


def _argv(row: str, tmp) -> tuple[str, list[str]]:
    script, *args = shlex.split(row.format(tmp=tmp, file=tmp / "a_file"))
    own = "--json" if script == "bench.py" else "--out"
    if own not in args and script != "check.py":  # the checker writes nothing
        args += [own, str(tmp / "out" / ("b.json" if script == "bench.py" else ""))]
    return script.removesuffix(".py"), args


@pytest.fixture
def tmp(tmp_path):
    (tmp_path / "a_file").write_text("not a folder")
    return tmp_path


def _forbid(monkeypatch, exc=None):
    def work(*args, **kwargs):
        raise exc or AssertionError("the work started")

    for module, name in WORK.values():
        monkeypatch.setattr(module, name, work)


@pytest.mark.parametrize("row, message", EXIT_2, ids=[r for r, _ in EXIT_2])
def test_each_bad_input_exits_2_with_one_line_before_any_work(tmp, capsys, monkeypatch, row, message):
    script, argv = _argv(row, tmp)
    if script not in ("merge", "check"):  # their work reads the input itself (a folder of shards, of a certificate)
        _forbid(monkeypatch)
    code, out, err = run_main(importlib.import_module(script).main, *argv, capsys=capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and out == "", err
    assert lines[0].startswith(f"{script}.py: error: ") and message.format(tmp=tmp, file=tmp / "a_file") in lines[0], lines[0]
    assert sorted(p.name for p in tmp.iterdir()) == ["a_file"]  # no folder made, nothing written


@pytest.mark.parametrize(
    "row, keyword, value",
    [
        ("sweep.py --n 1e3 --what rho", "n", 1000),
        ("baselines.py --n 2_000", "n", 2000),  # sj.run_montecarlo(sc, n, ...): the second argument
        ("certify.py --max-cells 1e4", "max_cells", 10_000),
        ("worstcase.py --budget 2e3", "budget", 2000),
    ],
)
def test_counts_may_be_written_like_1e3(tmp, capsys, monkeypatch, row, keyword, value):
    """As in montecarlo.py, a count may be written 1e3 or 2_000: the work gets the integer."""
    script, argv = _argv(row, tmp)
    calls = []
    module, name = WORK[script]

    def work(*args, **kwargs):
        calls.append(kwargs.get(keyword, args[1] if len(args) > 1 else None))
        raise KeyboardInterrupt  # enough: the run got that far

    monkeypatch.setattr(module, name, work)
    code, _, err = run_main(importlib.import_module(script).main, *argv, capsys=capsys)
    assert code == 130 and calls == [value] and type(calls[0]) is int, (calls, err)


@pytest.mark.parametrize("script", sorted(WORK))
def test_ctrl_c_and_sigterm_end_every_script_with_one_line(tmp, capsys, monkeypatch, script):
    """The KeyboardInterrupt a Ctrl-C raises, and SIGTERM's, inside the work: 130 and 143, one
    line, nothing written."""
    from _args import Terminated

    shard = tmp / "shard"  # merge.py gets a folder that looks like one task's
    (shard / "deadzone").mkdir(parents=True)
    (shard / "deadzone" / "shard.json").write_text("{}")
    for exc, want in ((KeyboardInterrupt(), 130), (Terminated(), 143)):
        with monkeypatch.context() as m:
            _forbid(m, exc)
            _, argv = _argv(f"{script}.py" + (f" {shard}" if script == "merge" else ""), tmp)
            code, _, err = run_main(importlib.import_module(script).main, *argv, capsys=capsys)
        assert code == want and err.splitlines() == [
            f"{script}.py: interrupted before its results were written: nothing written; rerun the same command"
        ], err
        assert not (tmp / "out").exists() or not any((tmp / "out").iterdir())


def _start(script: str, *args):
    """A script in a subprocess with the default SIGINT disposition, as in a terminal (see test_cli)."""
    restore = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
    cmd = cli_command(*args, script=ROOT / "experiments" / script)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=cli_env(), preexec_fn=restore)


def test_a_real_signal_ends_a_script_inside_its_work(tmp_path):
    """Ctrl-C while certify.py computes its first certificate (the table's header is printed just
    before): exit 130 within a second, one line, no traceback, nothing written."""
    proc = _start("certify.py", "--actuator", "deadzone", "--dt-sweep", "--out", tmp_path / "out")
    assert proc.stdout.readline().startswith("actuator  status")
    time.sleep(1.0)  # inside sj.certify (compiling or evaluating cells)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.perf_counter() - t0 < 5, err
    assert err.splitlines() == ["certify.py: interrupted before its results were written: nothing written; rerun the same command"]
    assert not (tmp_path / "out" / "summary.json").exists()


def test_a_second_run_into_a_folder_in_use_is_refused_and_sigterm_ends_the_first(tmp_path, capsys):
    """montecarlo.py simulating into OUT: a second montecarlo.py and a sweep.py into the same folder
    are refused with one line; SIGTERM then ends the first like Ctrl-C (143), its chunks kept."""
    import montecarlo
    import sweep

    out = tmp_path / "out"
    proc = _start(
        "montecarlo.py", "--n", 10**6, "--t-final", 0.5, "--chunk-size", 64, "--actuator", "deadzone", "--no-figures", "--out", out
    )
    for line in proc.stderr:
        if line.startswith("deadzone  ["):  # the first chunk is saved
            break
    code, _, err = run_main(montecarlo.main, "--n", 64, "--t-final", 0.5, "--actuator", "deadzone", "--out", out, capsys=capsys)
    assert code == 2 and err.strip() == (
        f"montecarlo.py: error: --out {(out / 'deadzone').resolve()} is in use by another run right now: "
        "wait for it to finish, or choose another folder"
    ), err
    code, _, err = run_main(sweep.main, "--out", out / "deadzone", capsys=capsys)
    assert code == 2 and "is in use by another run right now" in err, err
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=60)
    last = rest.strip().splitlines()[-1]
    assert proc.returncode == 143 and "Traceback" not in rest, rest
    assert last.startswith("interrupted during deadzone: simulation; ") and last.endswith("rerun the same command to resume"), last
    assert any((out / "deadzone" / "partial").glob("chunk_*.npz"))


def test_a_figure_that_fails_costs_no_results(tmp_path, capsys, monkeypatch):
    """sweep.py with its figure failing (a full disk, say): the tables are written, one note says
    which figure is missing, exit 0."""
    import sweep

    from sandwich_jax import plotting

    def full(rows, what, path, note):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plotting, "figure_sweep", full)
    monkeypatch.setitem(sweeps.DEFAULT_VALUES, "spread", (1.0,))
    code, out, err = run_main(sweep.main, "--what", "spread", "--n", 32, "--t-final", 0.5, "--out", tmp_path, capsys=capsys)
    assert code == 0, err
    assert err.strip() == (
        f"sweep.py: note: {tmp_path / 'sweep_spread.png'} was not written (OSError: [Errno 28] No space left on device); "
        "the results are complete without it"
    )
    assert {p.name for p in tmp_path.iterdir()} == {"sweeps.json", "sweeps.md"} and "spread: 2 points" in out


def test_ctrl_c_in_certify_py_keeps_the_finished_certificates_and_the_same_command_resumes_them(tmp, capsys, monkeypatch):
    """The first certificate is finished when Ctrl-C comes in the second: exit 130, one line that
    says what is kept; the same command then computes only the second, and writes what an
    uninterrupted run writes."""
    import json

    import certify

    argv = ["--actuator", "deadzone", "--max-cells", "20000", "--dt-sweep", "0.002", "--out", str(tmp / "out")]
    real, calls = sj.certify, []

    def interrupted_second(*args, **kwargs):
        calls.append(kwargs.get("dt"))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(sj, "certify", interrupted_second)
        code, _, err = run_main(certify.main, *argv, capsys=capsys)
    partial = tmp / "out" / "partial"
    assert code == 130 and err.strip().splitlines()[-1].startswith("certify.py: interrupted: 1 finished step(s) kept in "), err
    assert sorted(p.name for p in partial.iterdir()) == ["stamp.pkl", "step_certificate_deadzone.pkl"]
    calls.clear()
    with monkeypatch.context() as m:
        m.setattr(sj, "certify", lambda *a, **k: calls.append(k.get("dt")) or real(*a, **k))
        code, out, err = run_main(certify.main, *argv, capsys=capsys)
    assert code == 0 and calls == [0.002] and "1 finished step(s) resumed" in out, (out, err)
    resumed = json.loads((tmp / "out" / "summary.json").read_text())
    assert not partial.exists() and resumed["resumed_steps"] == 1
    code, _, _ = run_main(certify.main, *argv[:-1], str(tmp / "again"), capsys=capsys)  # uninterrupted, elsewhere
    again = json.loads((tmp / "again" / "summary.json").read_text())
    for key in ("status", "lam1", "cells", "reason"):
        assert resumed["cases"]["deadzone"]["certificate"][key] == again["cases"]["deadzone"]["certificate"][key]
    assert [r["cells"] for r in resumed["sweep_dt"]["deadzone"]] == [r["cells"] for r in again["sweep_dt"]["deadzone"]]


class _FakeCertificate:  # margin.py's test: what a certificate is to the margin (module level, so that it pickles)
    status, lam1, lam2, cells, seconds, boxes, inputs, cell_boxes = "certified", 0.3, 0.3, 10, 0.0, 1, None, None

    def __init__(self, spread):
        self.spread = spread

    def summary(self):
        return {"status": self.status, "lam1": self.lam1, "lam2": self.lam2, "cells": self.cells, "seconds": 0.0, "spread": self.spread}


def test_ctrl_c_in_margin_py_keeps_the_finished_steps_and_the_same_command_resumes_them(tmp, capsys, monkeypatch):
    """Ctrl-C in the search's fourth certificate: exit 130, one line that says what is kept; the
    same command computes only what was not finished and writes the summary an uninterrupted run
    writes (the certificates and falsifications stand in for the real ones, which take minutes)."""
    import json

    import margin

    from sandwich_jax import _margin as M

    calls = []

    def certified(pt, x0_set, effort, level, progress=None):
        calls.append(pt.spread)
        if interrupt and sum(not isinstance(c, tuple) for c in calls) == 4:
            raise KeyboardInterrupt
        return _FakeCertificate(pt.spread) if pt.spread <= 1.2 else None

    def search(self, pt, previous=None):
        calls.append(("falsify", pt.spread))
        if pt.spread < 1.3:
            return None
        return {"x0": [0.1, 0.0], "sample": 7, "t": 0.007, "width": 0.5, "band": 0.368, "t_final": 0.01, "s": [0.0] * 10}

    monkeypatch.setattr(M, "_certified", certified)
    monkeypatch.setattr(M._Falsifier, "search", search)
    monkeypatch.setattr(M, "_probability_row", lambda sc, knob, dt, k, n, seed, f: calls.append(("mc", k)) or None)
    # --boxes 1: no branch and bound, whose consistency check runs in a spawned process the fakes do not reach
    argv = ["--actuator", "deadzone", "--no-sensitivity", "--tol", "0.05", "--boxes", "1", "--out", str(tmp / "out")]
    interrupt = True
    code, _, err = run_main(margin.main, *argv, capsys=capsys)
    partial = tmp / "out" / "partial"
    assert code == 130 and err.strip().splitlines()[-1].startswith("margin.py: interrupted: "), err
    kept = len(list(partial.glob("step_*.pkl")))
    assert f"interrupted: {kept} finished step(s) kept in " in err and kept == len(calls) - 1
    finished = calls[:-1]
    interrupt, calls[:] = False, []
    code, out, err = run_main(margin.main, *argv, capsys=capsys)
    assert code == 0 and f"{kept} finished step(s) resumed" in out, (out, err)
    assert not set(map(str, finished)) & set(map(str, calls)) and not partial.exists()
    resumed = json.loads((tmp / "out" / "summary.json").read_text())
    code, _, _ = run_main(margin.main, *argv[:-1], str(tmp / "again"), capsys=capsys)  # uninterrupted, elsewhere
    again = json.loads((tmp / "again" / "summary.json").read_text())
    assert resumed.pop("resumed_steps") == kept and "resumed_steps" not in again
    for s in (resumed, again):
        s.pop("seconds"), s.pop("environment")
    assert resumed == again and again["lower"] is not None and again["upper"] is not None


def test_probability_py_interrupted_keeps_the_boxes_decided_and_resumes_them(tmp, capsys, monkeypatch):
    """Ctrl-C during the branch and bound: one line naming what is kept; the same command hands the
    kept state back to the library and writes the results."""
    import probability

    seen = []

    def failure_probability(sc, value, *, keep, **kw):
        seen.append(keep.get("tiling_spread_1.3"))
        if seen[-1] is None:
            keep["tiling_spread_1.3"] = {"tiles": ["a box"], "spent": {"fixpoints": 1, "cells": 10, "seconds": 5.0}}
            raise KeyboardInterrupt
        box = {"lo": {"a3": 0.0}, "hi": {"a3": 1.0}, "mass": 1.0, "status": "undecided", "depth": 0}
        fields = dict(knob="spread", value=value, dt=1e-3, horizon=5.0, upper=1.0, boxes=[box], estimate=0.0, ci95=(0.0, 1e-4))
        fields |= dict(method="stratified", simulations=100, cov=float("nan"), seconds=6.0, fixpoints=1, stopped="budget")
        return sj.FailureProbability(**fields, seed=0, failures=0, x0_missed=0)

    saved = []
    monkeypatch.setattr(sj, "failure_probability", failure_probability)
    monkeypatch.setattr(sj.FailureProbability, "save", lambda self, folder: saved.append(folder))  # a fake result has no proof
    out = tmp / "out"
    code, _, err = run_main(probability.main, "--values", "1.3", "--out", out, capsys=capsys)
    assert code == 130 and "interrupted: 1 finished step(s) kept in " in err, err
    code, stdout, err = run_main(probability.main, "--values", "1.3", "--out", out, capsys=capsys)
    assert code == 0, err
    assert seen == [None, {"tiles": ["a box"], "spent": {"fixpoints": 1, "cells": 10, "seconds": 5.0}}]
    assert (out / "summary.json").exists() and (out / "report.md").exists() and not (out / "partial").exists()
    assert saved == [out / "bound_1.3"]  # the proven bound's certificate file, once the value is finished


def test_probability_py_redraws_the_margins_one_scale_figure_of_its_results_tree(tmp, capsys, monkeypatch):
    """The margin's one-scale figure draws the probability rows on its right axis, so probability.py
    redraws it with its new rows where a margin ran in the same results tree (and marks that
    margin's values on its own figure); with no margin there it draws only its own figure."""
    import json

    import probability

    from sandwich_jax import plotting

    box = {"lo": {"a3": 0.0}, "hi": {"a3": 1.0}, "mass": 1.0, "status": "undecided", "depth": 0}
    fields = dict(knob="spread", dt=1e-3, horizon=5.0, upper=1.0, boxes=[box], estimate=2e-5, ci95=(1e-5, 4e-5), method="stratified")
    fields |= dict(simulations=100, cov=0.3, seconds=6.0, fixpoints=1, stopped="budget", seed=0, failures=11, x0_missed=0)
    monkeypatch.setattr(sj, "failure_probability", lambda sc, value, **kw: sj.FailureProbability(value=value, **fields))
    monkeypatch.setattr(sj.FailureProbability, "save", lambda self, folder: None)  # a fake result has no proof
    drawn = []
    monkeypatch.setattr(plotting, "figure_margin", lambda summary, path, rows: drawn.append(("margin", summary, path, rows)))
    monkeypatch.setattr(plotting, "figure_probability", lambda rows, marks, *a: drawn.append(("probability", marks)))
    alone = tmp / "alone" / "probability" / "deadzone_spread"
    assert run_main(probability.main, "--values", "1.3", "--out", alone, capsys=capsys)[0] == 0
    assert drawn == [("probability", {})]
    margin = tmp / "tree" / "margin" / "deadzone_spread"
    margin.mkdir(parents=True)
    (margin / "summary.json").write_text(json.dumps({"lower": 1.248, "upper": 1.294, "knob": "spread"}))
    drawn.clear()
    assert (
        run_main(probability.main, "--values", "1.3", "1.35", "--out", tmp / "tree" / "probability" / "deadzone_spread", capsys=capsys)[0]
        == 0
    )
    (what, marks), (kind, summary, path, rows) = drawn
    assert what == "probability" and marks == {"lower": 1.248, "upper": 1.294}
    assert kind == "margin" and summary["lower"] == 1.248 and path == margin / "one_scale.png"
    assert [r["value"] for r in rows] == [1.3, 1.35] and rows[0]["estimate"] == 2e-5


def test_probability_py_finds_where_the_probability_crosses_each_level():
    from probability import crossings

    rows = [{"value": v, "estimate": e, "upper": u} for v, e, u in ((1.3, 0.0, 0.016), (1.35, 2e-5, 0.05), (1.4, 4e-4, 0.3))]
    hits = crossings(rows)
    assert hits["estimate_1e-06"] == {"between": [1.3, 1.35], "log_linear": None}  # from a zero: no interpolation
    x = hits["estimate_0.0001"]["log_linear"]
    assert hits["estimate_0.0001"]["between"] == [1.35, 1.4] and 1.35 < x < 1.4
    assert abs(math.log(1e-4 / 2e-5) / math.log(4e-4 / 2e-5) - (x - 1.35) / 0.05) < 1e-12
    assert hits["estimate_0.01"] is None and hits["upper_0.01"] is None  # the bound starts above 1e-2


def test_probability_py_report_rows_have_the_columns_of_its_header():
    import json

    from probability import _report

    rows = json.loads((ROOT / "results" / "probability" / "deadzone_spread" / "summary.json").read_text())["results"]
    table = [line for line in _report(rows, "head").splitlines() if line.startswith("|")]
    assert len(table) == 2 + len(rows) and len({line.count(" | ") for line in table if "---" not in line}) == 1


def test_steps_are_a_mapping_kept_on_disk_for_one_stamp(tmp):
    """Steps is the ``keep`` mapping of sj.margin and sj.failure_probability: what is stored is read
    back by a new Steps of the same options (the next run), counted when resumed, and dropped
    for other options."""
    from _args import Steps

    steps = Steps(argparse.Namespace(out=tmp / "out", a=1), sj)
    assert "v" not in steps and steps.get("v") is None and len(steps) == 0
    steps["v"] = {"tiles": [1]}
    assert steps("w", lambda: 42) == 42 and steps("w", lambda: 0) == 42  # computed once
    again = Steps(argparse.Namespace(out=tmp / "out", a=1), sj)
    assert "v" in again and again["v"] == {"tiles": [1]} and sorted(again) == ["v", "w"] and again.resumed == 1
    del again["v"]
    assert len(again) == again.kept() == 1 and "v" not in Steps(argparse.Namespace(out=tmp / "out", a=1), sj)
    assert Steps(argparse.Namespace(out=tmp / "out", a=2), sj).kept() == 0  # other options: nothing kept
    assert steps.options == {"out": str(tmp / "out"), "a": 1}  # paths as text: the stamp pickles the same on any machine


def test_bench_proof_rows_report_the_median_of_their_turns(monkeypatch):
    """A proof row of bench.py gives the median wall and CPU time of its turns (the status and
    enclosures of the first), whichever turn was first."""
    bench = importlib.import_module("bench")
    turns = iter([(3.0, 30.0), (1.0, 10.0), (2.0, 20.0)])
    monkeypatch.setattr(bench, "_proof_run", lambda code, row: dict(zip(("wall_s", "cpu_s"), next(turns)), status="certified", cells=5))
    monkeypatch.setitem(bench.PROOF_ROWS, "certificates", bench.PROOF_ROWS["certificates"][:1])
    (row,) = bench._proof_rows(["certificates"], 3, None)
    assert row["this code"] == {"wall_s": 2.0, "cpu_s": 20.0, "status": "certified", "cells": 5}


def test_bench_times_the_engine_in_float64():
    """bench.py's float64 engine rows: their config is made where float64 is on (it was refused
    outside, and the default engine table stopped there)."""
    import bench

    call, compile_s = bench._engine(sj.paper_scenario("deadzone"), 32, 0.01, dtype="float64")
    wall, cpu = call()
    assert compile_s > 0 and wall > 0 and cpu > 0


def test_merge_py_refuses_to_write_into_a_shard_folder(tmp_path, capsys):
    import merge

    (tmp_path / "task0" / "deadzone").mkdir(parents=True)
    (tmp_path / "task0" / "deadzone" / "shard.json").write_text("{}")  # read only after the options are checked
    out = tmp_path / "task0"
    code, out_text, err = run_main(merge.main, "--out", out, out, capsys=capsys)
    assert (
        code == 2
        and out_text == ""
        and err.strip() == f"merge.py: error: --out {out} is a shard folder: give a folder of its own for the merged run"
    )
