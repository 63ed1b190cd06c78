"""More than one process and job arrays (docs/design.md section 9): the same per-draw results
whatever the split, process 0 alone writing, merged shards equal to one run, refusals, and a dead
process stopping the others instead of hanging them."""

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import sandwich_jax as sj
from sandwich_jax import cluster
from sandwich_jax._devices import _cpu_is_the_backend

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "experiments" / "montecarlo.py"
import merge  # noqa: E402
import montecarlo  # noqa: E402

# The settings (and so the compiled programs) of test_cli.py: t_final 0.5 s, chunks of 64 draws.
SETTINGS = ["--actuator", "deadzone", "--t-final", "0.5", "--chunk-size", "64", "--traces", "0", "--no-figures"]
SMALL = ["--n", "300", *SETTINGS]  # 5 chunks, the last of 44 draws


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(per_process: list[list], timeout: float) -> list[subprocess.Popen]:
    """Start one montecarlo.py per argument list, one CPU device each, killed after ``timeout``
    (they share the session's compilation cache, conftest.py)."""
    env = {
        **os.environ,
        "JAX_NUM_CPU_DEVICES": "1",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    procs = [
        subprocess.Popen(
            [sys.executable, str(CLI), *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
        )
        for args in per_process
    ]
    watchdog = threading.Timer(timeout, lambda: [p.kill() for p in procs])
    watchdog.daemon = True
    watchdog.start()
    return procs


def _cluster_args(port: int, i: int, out: Path, n: int = 2, timeout: int = 20) -> list:
    return ["--coordinator", f"127.0.0.1:{port}", "--num-processes", n, "--process-id", i, "--cluster-timeout", timeout, "--out", out]


def _ended(procs) -> list[tuple[int, str, float]]:
    """Each process's exit code, stderr and seconds from the launch."""
    t0, ends = time.monotonic(), []
    for p in procs:
        err = p.communicate()[1]
        ends.append((p.returncode, err.strip(), time.monotonic() - t0))
    return ends


def _draws(folder: Path) -> dict:
    """The per-draw arrays and parameters of a run's draws.npz (not its envelope or traced-draw keys)."""
    with np.load(folder / "draws.npz") as z:
        return {k: z[k] for k in z.files if "/" not in k}


def _as_written(report) -> dict:
    """The per-draw arrays as write_results stores them."""
    out = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in report.arrays().items()}
    return {**out, **{f"param_{k}": v for k, v in report.params.items()}}


def _assert_identical(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_two_processes_give_the_per_draw_results_of_one_and_only_process_0_writes(tmp_path):
    """Two processes on 127.0.0.1 (gloo), one device each, resuming two chunks that process 0 finds
    saved: per-draw arrays bit-identical to one process with two devices and to the default run."""
    sc = sj.paper_scenario("deadzone")
    kw = dict(
        t_final=0.5, chunk_size=64, recording=sj.Recording(traces=0, worst=0)
    )  # traces do not enter the chunks, nor their fingerprint
    partial = tmp_path / "p0" / "deadzone" / "partial"
    default = sj.run_montecarlo(sc, 300, checkpoint_dir=partial, **kw)  # an earlier, interrupted run of the same job
    for chunk in sorted(partial.glob("chunk_*.npz"))[2:]:
        chunk.unlink()
    port = _free_port()
    procs = _launch([[*SMALL, *_cluster_args(port, i, tmp_path / f"p{i}")] for i in (0, 1)], timeout=240)
    outs = [p.communicate() for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert not (tmp_path / "p1").exists()  # process 1 wrote nothing
    assert "violations" in outs[0][0] and "violations" not in outs[1][0]  # and printed no table
    folder = tmp_path / "p0" / "deadzone"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["environment"]["device_count"] == 2 and summary["timing"]["chunks_resumed"] == 2
    assert not partial.exists()
    two = _draws(folder)
    _assert_identical(two, _as_written(default))
    if len(jax.local_devices()) != 2:  # the default run above had another device count
        _assert_identical(two, _as_written(sj.run_montecarlo(sc, 300, devices=2, **kw)))


@pytest.mark.parametrize("victim", [1, pytest.param(0, marks=pytest.mark.slow)])  # 0: the coordinator dies
def test_a_process_that_dies_mid_run_stops_the_other_with_a_clear_message(tmp_path, victim):
    long = ["--n", 30000, *SETTINGS]  # 469 chunks
    port = _free_port()
    procs = _launch([[*long, *_cluster_args(port, i, tmp_path / f"p{i}")] for i in (0, 1)], timeout=180)
    for line in procs[0].stderr:  # process 0's progress: the first chunk is done
        if "draws" in line:
            break
    procs[victim].kill()
    t0 = time.monotonic()
    survivor = procs[1 - victim]
    _, err = survivor.communicate(timeout=120)
    procs[victim].wait()
    assert survivor.returncode == 1, err
    assert time.monotonic() - t0 < 25  # within the 20 s timeout given, not a hang
    assert f"process {victim} of 2 stopped" in err.splitlines()[-1] and "rerun the same command" in err, err


TIMEOUT = 3  # --cluster-timeout of the refusals below: each process ends within it, start-up aside


@pytest.mark.parametrize(
    "who, message",
    [
        ([1], f"no process 0 answered within {TIMEOUT} s"),  # a coordinator that never answers
        ([0], f"process 1 of 2 did not connect within {TIMEOUT} s"),  # a peer that never comes
    ],
)
def test_a_process_left_alone_stops_within_the_timeout_with_one_line(tmp_path, who, message):
    port = _free_port()
    procs = _launch([[*SMALL, *_cluster_args(port, i, tmp_path, timeout=TIMEOUT)] for i in who], timeout=60)
    [(code, err, seconds)] = _ended(procs)
    assert code == 2 and err == f"montecarlo.py: error: could not join the run at 127.0.0.1:{port}: {message}: " + (
        "start process 0 with the same coordinator, or check the host and port"
        if who == [1]
        else "start every process, or raise the timeout"
    ), err
    assert TIMEOUT <= seconds < TIMEOUT + 20, seconds  # it waited the timeout (plus start-up), no longer
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "extra, message",
    [
        ([[], ["--num-processes", 3]], "process 1 was started for 3 processes and process 0 for 2: give every process the same number"),
        pytest.param(  # the mirror of the case above: slow
            [["--num-processes", 3], []],
            "process 1 was started for 2 processes and process 0 for 3: give every process the same number",
            marks=pytest.mark.slow,
        ),
        ([[], ["--n", 400]], "process 1 runs other settings than process 0 (--n 400 vs 300)"),
    ],
)
def test_processes_that_disagree_both_stop_at_once_with_one_line(tmp_path, extra, message):
    port = _free_port()
    first = _launch([[*SMALL, *_cluster_args(port, 0, tmp_path / "p0"), *extra[0]]], timeout=60)
    time.sleep(1.0)  # process 0 listens first, as it would when the last one to start is a peer
    second = _launch([[*SMALL, *_cluster_args(port, 1, tmp_path / "p1"), *extra[1]]], timeout=60)
    for code, err, seconds in _ended([*second, *first]):
        assert code == 2 and len(err.splitlines()) == 1 and message in err, err
        assert seconds < 20  # at once, not after the 20 s timeout
    assert not (tmp_path / "p0").exists() and not (tmp_path / "p1").exists()


def test_of_two_processes_0_the_one_that_comes_second_finds_the_port_taken(tmp_path):
    port = _free_port()
    procs = _launch([[*SMALL, *_cluster_args(port, 0, tmp_path / f"p{i}")] for i in (0, 1)], timeout=60)
    while all(p.poll() is None for p in procs):  # the other one waits for its process 1
        time.sleep(0.1)
    second, first = sorted(procs, key=lambda p: p.poll() is None)
    first.kill()
    [(code, err, _)] = _ended([second])
    assert code == 2 and err == (
        f"montecarlo.py: error: could not join the run at 127.0.0.1:{port}: process 0 cannot listen on port {port} (Address already in use): choose a free port"
    ), err


_PEER = """
import os, signal, sys, time
import sandwich_jax as sj
i, how = int(sys.argv[2]), sys.argv[3]
sj.cluster.initialize(f"127.0.0.1:{sys.argv[1]}", 2, i, timeout_s=5, settings={"n": 300})
if i == 1:  # leaves at once, as the process that is not the writer does after the last collective
    if how == "finished":
        sj.cluster.leave(0)
    elif how == "sigterm":  # kill, scancel: JAX's preemption service used to swallow it
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10)
    os._exit({"finished": 0, "died": 9, "sigterm": 7}[how])
time.sleep(8)  # process 0 goes on (compiling, writing files) past the 5 s heartbeat timeout
print("process 0 went on")
os._exit(0)
"""


@pytest.mark.parametrize("how, code", [("died", 9), ("sigterm", -signal.SIGTERM), ("finished", 0)])
def test_a_process_that_ends_without_a_goodbye_stops_the_others_at_once(how, code):
    """Before the first collective (where JAX would wait out its heartbeat timeout and abort): a
    process that dies or is terminated makes process 0 stop at once, naming it. One that finished
    is not reported, and waits for process 0, which JAX would abort after the heartbeat timeout."""
    port = _free_port()
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "1", "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _PEER, str(port), str(i), how], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for i in (0, 1)
    ]
    t0 = time.monotonic()
    outs = [p.communicate(timeout=60) for p in procs]
    assert procs[1].returncode == code, outs[1]
    if how == "finished":
        assert procs[0].returncode == 0 and "process 0 went on" in outs[0][0], outs[0]
    else:
        assert procs[0].returncode == 1 and outs[0][0] == "", outs[0]
        assert outs[0][1].strip().splitlines()[-1] == "sandwich_jax: error: process 1 of 2 stopped (its connection to process 0 closed)"
        assert time.monotonic() - t0 < 15  # at once, not after process 0's 8 s


def _run(argv):
    code = montecarlo.main([str(a) for a in argv])
    assert code == 0


def test_three_shards_merged_equal_one_run_file_by_file(tmp_path, capsys):
    common = ["--actuator", "deadzone", "--n", 300, "--t-final", 0.5, "--chunk-size", 64, "--traces", 2, "--no-figures"]
    _run([*common, "--out", tmp_path / "one"])
    shards = [tmp_path / f"shard{i}" for i in range(3)]
    for i, folder in enumerate(shards):
        _run([*common, "--shard", f"{i}/3", "--out", folder])
    assert [len(list((f / "deadzone").glob("chunk_*.npz"))) for f in shards] == [2, 2, 1]  # chunks 0, 3 | 1, 4 (44 draws) | 2
    assert not (shards[0] / "deadzone" / "summary.json").exists()
    assert merge.main(["--out", str(tmp_path / "merged"), *map(str, reversed(shards)), "--no-figures"]) == 0
    one, merged = tmp_path / "one" / "deadzone", tmp_path / "merged" / "deadzone"
    assert sorted(p.name for p in merged.iterdir()) == sorted(p.name for p in one.iterdir())
    _assert_identical(_draws(one), _draws(merged))
    a, b = (json.loads((f / "summary.json").read_text()) for f in (one, merged))
    for s in (a, b):
        del s["timing"], s["environment"]
        s.pop("cli", None)  # how the CLI was called (argv, its reuse provenance): not a result
        del s["sha256"], s["summary_sha256"]  # of the files, whose zip entries carry their write time
    assert a == b  # counts, Clopper-Pearson bounds, quantiles, worst draws, settings
    run_section = lambda f: (f / "report.md").read_text().split("## Run")[0]
    assert run_section(one) == run_section(merged)

    capsys.readouterr()
    assert merge.main(["--out", str(tmp_path / "x"), str(shards[0]), str(shards[2])]) == 2
    assert "shard 1/3 missing" in capsys.readouterr().err
    _run([*common, "--shard", "1/3", "--seed", "1", "--out", tmp_path / "seed1"])
    capsys.readouterr()
    assert merge.main(["--out", str(tmp_path / "x"), str(shards[0]), str(tmp_path / "seed1"), str(shards[2])]) == 2
    err = capsys.readouterr().err
    assert "seed1/deadzone is not a shard of the same run" in err and "seed 1 vs 0" in err, err
    manifest = shards[1] / "deadzone" / "shard.json"
    original = manifest.read_text()
    manifest.write_text(original.replace(json.loads(original)["provenance"]["code"], "0" * 16))  # as if run by other code
    assert merge.main(["--out", str(tmp_path / "x"), *map(str, shards)]) == 2
    err = capsys.readouterr().err
    assert "shard1/deadzone is not a shard of the same run" in err and "other sandwich_jax code" in err, err
    manifest.write_text(original)
    (shards[2] / "deadzone" / "chunk_0000000128.npz").unlink()  # a task that was interrupted
    assert merge.main(["--out", str(tmp_path / "x"), *map(str, shards)]) == 2
    assert "shard 2/3 in" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
        (["--num-processes", "2"], "give all three"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "use 0..1"),
        (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "--num-processes must be > 0, got 0"),
        (["--cluster-timeout", "0"], "--cluster-timeout must be > 0, got 0"),
        (["--shard", "3/3"], "0 <= I < N"),
        (["--shard", "1-3"], "must be I/N"),
        (["--shard", "0/6"], "the run has 5 chunk(s)"),
    ],
)
def test_bad_cluster_and_shard_options_exit_2_with_one_line(tmp_path, capsys, args, message):
    try:
        code = montecarlo.main([*SMALL, "--out", str(tmp_path), *args])
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("script", ["sweep", "worstcase", "baselines", "bench"])
def test_every_experiment_script_takes_the_cluster_options(tmp_path, capsys, script):
    module = __import__(script)
    code = module.main(["--out" if script != "bench" else "--json", str(tmp_path / "x"), "--coordinator", "h:1", "--num-processes", "2"])
    err = capsys.readouterr().err.strip()
    assert (
        code == 2
        and err == f"{script}.py: error: coordinator, num_processes and process_id go together: give all three (or none, to detect Slurm)"
    )


def test_slurm_is_detected_only_in_a_step_of_several_tasks_and_can_be_turned_off(monkeypatch):
    step = dict(SLURM_JOB_ID="7", SLURM_STEP_NODELIST="node[001-002]", SLURM_NTASKS="2", SLURM_PROCID="0", SLURM_LOCALID="0")
    for name in step:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("SLURM_JOB_ID", "7")  # an salloc shell: not a multi-process run
    assert not cluster.under_slurm_step() and cluster.initialize() is False
    for name, value in step.items():
        monkeypatch.setenv(name, value)
    assert cluster.under_slurm_step()
    assert cluster.initialize(detect=False) is False  # --no-cluster-detect
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert not cluster.under_slurm_step()


def _slurm_task(i: int) -> dict:
    """The environment srun gives task i of a step of two on localhost; the coordinator port JAX
    derives from the job id (61440 + id % 4096) is a free one."""
    for port in random.sample(range(61440, 65536), 4096):
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port))
            break
        except OSError:
            continue
    step = dict(
        SLURM_JOB_ID=str(port - 61440), SLURM_STEP_NODELIST="localhost", SLURM_NTASKS="2", SLURM_PROCID=str(i), SLURM_LOCALID=str(i)
    )
    return {**os.environ, "JAX_NUM_CPU_DEVICES": "1", "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), **step}


def test_a_slurm_step_of_two_tasks_joins_one_run_without_flags():
    """Two processes with the variables srun sets (node list localhost): they meet where JAX's own
    Slurm detection puts the coordinator, and JAX connects them."""
    code = "import jax, sandwich_jax as sj; ok = sj.cluster.initialize(timeout_s=30); print(ok, jax.process_count(), len(jax.devices()))"
    first = _slurm_task(0)
    envs = [first, {**first, "SLURM_PROCID": "1", "SLURM_LOCALID": "1"}]
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True) for env in envs]
    outs = [p.communicate(timeout=90)[0] for p in procs]
    assert all(out.strip().splitlines()[-1] == "True 2 2" for out in outs), outs


def test_a_slurm_task_whose_first_task_never_starts_stops_within_the_timeout():
    code = "import sandwich_jax as sj\ntry:\n    sj.cluster.initialize(timeout_s=3)\nexcept sj.cluster.JoinError as e:\n    print(e)"
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], env=_slurm_task(1), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("no process 0 answered within 3 s"), out
    assert time.monotonic() - t0 < 20


def test_the_cpu_is_split_into_devices_only_when_jax_computes_on_it(monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    assert not _cpu_is_the_backend()
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert _cpu_is_the_backend()
