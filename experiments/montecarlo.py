#!/usr/bin/env python
"""Monte Carlo robustness check of the sliding-mode controllers of Theorems 3 and 4.

Draws the true plant, actuator and sensor parameters inside their uncertainty sets (Section 5:
15% on everything but the sensor slopes), simulates the sampled-data closed loop for every draw,
and reports whether the sliding variable s stayed inside the boundary layer [-eps2, eps1] the
paper guarantees, whether the actuator's forbidden region was entered, and the worst draws.

Writes results/<actuator>/: summary.json, draws.npz (per-draw results and true parameters),
report.md and figures (PNG). Example:

    python experiments/montecarlo.py --n 10000
    python experiments/montecarlo.py --n 2000 --actuator backlash --spread 3 --out /tmp/stress

Every setting, the output folder, the Rerun sink and the projected memory, disk and time are
checked before anything is compiled: a bad one stops the run with one line and exit code 2.
Ctrl-C stops it with exit code 130 and keeps every finished chunk; the same command resumes.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

from _args import (
    ACTUATORS,
    Parser,
    UsageError,
    actuators,
    add_cluster_options,
    check_horizon,
    check_writable,
    err as _err,
    exit_process,
    folder,
    guarded,
    hold,
    in_worker,
    newline,
    number as _number,
    start_cluster,
)
from _run import (
    PROGRESS_CHUNK,
    Stage,
    check_resources,
    default_cache_folder,
    open_sinks,
    parse_viewer_url,
    plan,
    report_run,
    run_job,
    tilde,
    use_compile_cache,
)

MAX_TRACES = 256  # each traced draw is recorded in full


def _rho(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rho must be a number in [0, 1), got {text!r}") from None
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(
            f"--rho={text} is invalid: the relative uncertainty must be in [0, 1) (mu^min, nu^min must stay > 0)"
        )
    return value


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="montecarlo.py",
        description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--n", type=_number(int, "--n", 0), default=10000, help="number of parameter draws per actuator, e.g. 10000 or 1e6 (default 10000)"
    )
    p.add_argument(
        "--actuator", choices=(*ACTUATORS, "both"), default="both", help="backlash (Theorem 4), deadzone (Theorem 3) or both (default)"
    )
    p.add_argument(
        "--rho",
        type=_rho,
        default=0.15,
        help="relative uncertainty of every coefficient the controller is designed for (default 0.15, Section 5)",
    )
    p.add_argument(
        "--spread",
        type=_number(float, "--spread", 0),
        default=1.0,
        help="draw true parameters spread x further from nominal than the design set (1 = inside; >1 = stress test)",
    )
    p.add_argument(
        "--sampling", choices=("uniform", "vertices"), default="uniform", help="uniform inside the box, or random vertices (corners) of it"
    )
    p.add_argument("--t-final", type=_number(float, "--t-final", 0), default=10.0, help="simulated time in s (default 10)")
    p.add_argument(
        "--dt",
        type=_number(float, "--dt", 0),
        default=1e-3,
        help="control period in s: sensors read, v computed and held; it must divide --t-final (default 1e-3)",
    )
    p.add_argument("--substeps", type=_number(int, "--substeps", 0), default=1, help="RK4 steps per control period (default 1)")
    p.add_argument(
        "--seed", type=_number(int, "--seed", 0, exclusive=False, below=2**32), default=0, help="random seed: fixes every draw (default 0)"
    )
    p.add_argument("--x64", action="store_true", help="simulate in float64 (2-3x slower)")
    p.add_argument(
        "--theta-rule",
        choices=("adaptive", "constant"),
        default=None,
        help="backlash only, theta of (4.5): adaptive engagement observer (default) or constant; the dead-zone law of Theorem 3 has constant theta",
    )
    p.add_argument(
        "--gain",
        choices=("derived", "as_printed"),
        default="derived",
        help="backlash left gain (4.4b): derived |c_l|^max (default) or as printed (c^_l + rho_cl)",
    )
    p.add_argument(
        "--theta",
        type=_number(float, "--theta"),
        nargs=2,
        metavar=("T1", "T2"),
        default=(1.1, 1.1),
        help="theta1 theta2 (the minimum of the adaptive rule); default 1.1 1.1",
    )
    p.add_argument(
        "--traces",
        type=_number(int, "--traces", 0, exclusive=False),
        default=8,
        help=f"random draws traced in full for the figures, besides the nominal and worst 3 (default 8, at most {MAX_TRACES})",
    )
    p.add_argument(
        "--devices",
        type=_number(int, "--devices", 0),
        default=None,
        help="devices to shard the draws over (default: all; on a CPU one per core)",
    )
    p.add_argument(
        "--chunk-size",
        type=_number(int, "--chunk-size", 0),
        default=None,
        help=f"draws per compiled call (default: balanced chunks of at most {PROGRESS_CHUNK} on CPUs, 262144 per accelerator; at most --n)",
    )
    p.add_argument(
        "--out", type=folder("--out"), default=Path("results"), help="output folder; results go to OUT/<actuator>/ (default results/)"
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help=f"compile every program afresh instead of reusing XLA's compiled programs from {tilde(default_cache_folder())} "
        "(or $JAX_COMPILATION_CACHE_DIR)",
    )
    p.add_argument(
        "--yes",
        action="store_true",
        help="run even when the projected time or disk is over the limits (a run that does not fit in memory is refused)",
    )
    p.add_argument(
        "--force", action="store_true", help="simulate even an actuator whose folder holds a finished run with the same settings and code"
    )
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument(
        "--rerun",
        action="store_true",
        help="open the Rerun viewer on the run (with no reachable display: save OUT/<actuator>/run.rrd instead)",
    )
    viewer.add_argument(
        "--rerun-save", type=Path, metavar="PATH", help="write the Rerun recording to PATH (.rrd; with both actuators PATH_<actuator>.rrd)"
    )
    viewer.add_argument("--rerun-connect", metavar="URL", help="stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument(
        "--certify",
        action="store_true",
        help="first certify the layer for every parameter in the set (sj.certify, same dt and spread); the table shows Lam "
        "beside the widest draw, and a draw wider than a certified Lam is reported as a bug (exit 1)",
    )
    add_cluster_options(p, shard=True)
    return p


# ---- checks that need no JAX ------------------------------------------------------------------


def check_arguments(args) -> None:
    """Everything that needs no JAX, so that these errors come in a fraction of a second."""
    if args.traces > MAX_TRACES:
        raise UsageError(f"--traces={args.traces} is too many: at most {MAX_TRACES} (each traced draw is recorded in full)")
    args.n_steps = check_horizon(args.t_final, args.dt, args.substeps)
    if args.rerun_save is not None and args.rerun_save.is_dir():
        raise UsageError(f"--rerun-save {args.rerun_save} is a folder: give a file name such as {args.rerun_save / 'run.rrd'}")
    if args.rerun_save is not None and args.rerun_save.suffix not in ("", ".rrd"):
        raise UsageError(f"--rerun-save {args.rerun_save} is invalid: a Rerun recording is an .rrd file (e.g. run.rrd)")
    if args.rerun_connect is not None:
        parse_viewer_url(args.rerun_connect)
    if args.shard:  # a shard holds a part of the draws; merge.py writes the run (docs/design.md section 9)
        for option, given in (
            ("--certify", args.certify),
            ("--rerun", args.rerun),
            ("--rerun-save", args.rerun_save),
            ("--rerun-connect", args.rerun_connect),
        ):
            if given:
                raise UsageError(
                    f"{option} is invalid with --shard: a shard holds only a part of the draws; use it on a run without --shard"
                )


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    _err(newline() + f"montecarlo.py: warning: {message}")


def main(argv=None) -> int:
    """Exit code 0, 1 (a draw wider than the certified layer, or a file that could not be written:
    one line), 2 (a bad input, one line), 130 (Ctrl-C at any moment, one line) or 143 (SIGTERM,
    the same line)."""
    stage = Stage()
    shown, warnings.showwarning = warnings.showwarning, _warning_line  # a warning is one line too
    try:
        return guarded("montecarlo.py", lambda: _written(argv, stage), stage.interrupted)
    finally:
        warnings.showwarning = shown


def _written(argv, stage: Stage) -> int:
    """``_main``, with a file that could not be written as one line and exit code 1."""
    try:
        return _main(argv, stage)
    except OSError as e:
        if e.filename is None:
            raise
        _err(newline() + f"montecarlo.py: error: {stage.write_failed(e)}")
        return 1


def _main(argv, stage: Stage) -> int:
    t_start = time.perf_counter()
    args = build_parser().parse_args(argv)
    check_arguments(args)
    if args.chunk_size is not None and args.chunk_size > args.n:
        _err(f"montecarlo.py: note: --chunk-size={args.chunk_size} is more than --n={args.n}: using chunks of {args.n}")
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    use_compile_cache(args, jax)
    if (code := start_cluster(args, "montecarlo.py")) is not None:
        return code
    import sandwich_jax as sj

    todo, reused = plan(args, sj)  # also sets args.chunk: the default chunk size depends on the devices
    writer = sj.cluster.is_writer()  # process 0 alone writes: the folders it checks and holds
    mine = [args.out / act for act in actuators(args.actuator)] if writer else []
    for out in mine:
        check_writable(out, "--out")
    projected_s = 0.0
    if todo:
        j = todo[0]
        proj = sj.projected_cost(args.n, args.chunk, args.n_steps, args.substeps, j["dtype"], j["ndev"], len(todo))
        projected_s = proj["time"] / len(todo)
        for line in check_resources(proj, args, args.out):
            _err(f"montecarlo.py: {line}")
    for out in mine:
        hold(out)  # a second run into the same folder now is refused
    sinks = open_sinks(args, todo, sj)
    setup_s = time.perf_counter() - t_start
    rows = {}
    for job, summary in reused:
        _err(
            f"{job['act']}: finished earlier with the same settings, not simulated again -> {job['folder']} "
            "(the table shows that run; --force simulates it again)"
        )
        rows[job["act"]] = (summary, "reused")

    stages: dict[str, float] = {}

    def work():
        for job in todo:
            summary, times = run_job(job, args, sj, sinks.get(job["act"]), stage, projected_s)
            rows[job["act"]] = (summary, f"{sum(times.values()):.1f}s")
            for k, v in times.items():
                stages[k] = stages.get(k, 0.0) + v

    stage.text = "the simulation's start"
    in_worker(work)  # the main thread waits, so Ctrl-C is seen at once at any stage
    if args.shard and writer:
        _err(
            f"shard {args.shard[0]}/{args.shard[1]} done in {time.perf_counter() - t_start:.1f} s: {args.out}; merge all shards with experiments/merge.py"
        )
    if args.shard or not writer:
        return 0
    return report_run(rows, stages, args, time.perf_counter() - t_start, setup_s)


if __name__ == "__main__":
    exit_process(main())  # os._exit: also ends a worker thread still inside a simulation after Ctrl-C
