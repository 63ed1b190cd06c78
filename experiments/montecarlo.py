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
import functools
import json
import shutil
import sys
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
    STAGE_NAMES,
    Progress,
    Stage,
    cache_words,
    check_resources,
    default_cache_folder,
    open_sinks,
    parse_viewer_url,
    print_table,
    tilde,
    timed,
    use_compile_cache,
)

MAX_TRACES = 256  # each traced draw is recorded in full
PROGRESS_CHUNK = 4096  # draws per chunk by default (balanced, as the library's), so that the progress bar moves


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


# ---- output -----------------------------------------------------------------------------------


# ---- the run ----------------------------------------------------------------------------------


def plan(args, sj) -> tuple[list, list]:
    """Validate every setting with the library's own checks; return (jobs to run, finished ones)."""
    chosen = actuators(args.actuator)
    try:
        devices = sj.draw_devices(args.devices)
        ndev = len(devices)
        args.chunk = (
            min(args.chunk_size, args.n) if args.chunk_size else sj.MonteCarloSettings.default_chunk(args.n, devices, PROGRESS_CHUNK)
        )
        config = sj.SimConfig(t_final=args.t_final, dt=args.dt, substeps=args.substeps)
        recording = sj.Recording(traces=args.traces)  # the library's envelope points and worst draws
        jobs = []
        for act in chosen:
            overrides = dict(theta=tuple(args.theta), gain=args.gain)
            if args.theta_rule and act == "backlash":
                overrides["theta_rule"] = args.theta_rule
            sc = sj.paper_scenario(act, rho=args.rho, **overrides)
            kw = dict(
                config=config,
                recording=recording,
                seed=args.seed,
                spread=args.spread,
                sampling=args.sampling,
                chunk_size=args.chunk,
                devices=args.devices,
            )
            s = sj.plan_montecarlo(sc, args.n, **kw)
            if args.shard:
                sj.cluster.check_shard(s, args.shard)
            elif problem := s.memory_problem(args.devices):  # a job-array task holds only its own chunks
                raise ValueError(problem)
            folder = (args.out / act).resolve()
            # traced only where a finished run may be reused, and to record it
            prov = functools.cache(functools.partial(sj.results.run_provenance, s, sc, figures=not args.no_figures))
            jobs.append(dict(act=act, sc=sc, kw=kw, folder=folder, prov=prov, dtype=config.dtype, ndev=ndev))
    except ValueError as e:
        raise UsageError(str(e)) from None
    todo, reused = [], []
    alone = sj.cluster.process_count() == 1  # with several processes all must take the same decision: no reuse
    for job in jobs:
        summary, why = None, ""
        try:
            if alone and not args.force:
                summary, why = sj.results.finished_run(job["folder"], job["prov"])
        except sj.results.DamagedRun as e:
            why = e.problem
        if why:
            _err(f"montecarlo.py: note: the run in {job['folder']} is not reused: {why}; it is simulated again")
        if summary is None:
            todo.append(job)
        else:
            reused.append((job, summary))
    return todo, reused


def run_job(job, args, sj, sink, stage: Stage, projected_s: float):
    """Simulate one actuator and write its folder; return (summary, stage durations)."""
    from sandwich_jax.results import claim_folder, remove_stale, render_markdown, write_run

    act, folder = job["act"], job["folder"]
    certificate = None
    if args.certify:
        stage.text = f"{act}: certificate"
        certificate = sj.certify(job["sc"], dt=args.dt, spread=args.spread)
        _err(f"{act}: certificate ({certificate.seconds:.1f} s): {certificate.claim()}")
    if args.shard:  # one job-array task: resumable chunks in OUT/<actuator>/ for experiments/merge.py (docs/design.md section 9)
        stage.text, stage.partial = f"{act}: shard {args.shard[0]}/{args.shard[1]}", folder
        sj.cluster.run_shard(
            job["sc"], args.n, args.shard, folder, progress=Progress(act, projected_s) if sj.cluster.is_writer() else None, **job["kw"]
        )
        return None, {}
    if not sj.cluster.is_writer():  # more than one process: process 0 alone writes files and prints,
        # and owns the checkpoints; it shares the saved chunks with the others (docs/design.md section 9)
        sj.run_montecarlo(job["sc"], args.n, checkpoint_dir=job["folder"] / "partial", certificate=certificate, **job["kw"])
        return None, {}
    partial = folder / "partial"
    keep = ("run.rrd",) if sink and sink[2].get("save") == folder / "run.rrd" else ()
    claim_folder(folder, keep)  # the earlier run's results go before this run writes anything
    partial.mkdir(parents=True, exist_ok=True)
    remove_stale(partial, [])  # temporary files of a write that was interrupted
    stage.text, stage.partial = f"{act}: simulation", partial
    report = sj.run_montecarlo(
        job["sc"], args.n, progress=Progress(act, projected_s), checkpoint_dir=partial, certificate=certificate, **job["kw"]
    )
    t = report.timing
    times = {"certificate": certificate.seconds} if certificate else {}
    times.update(compile=t["compile_s"], simulate=t["simulate_s"], traces=t["traces_s"])
    if sink is not None:
        stage.text = f"{act}: Rerun recording"
        t0 = time.perf_counter()
        from sandwich_jax.rerun_log import log_report

        rec, note, _ = sink
        try:
            log_report(report, rec, render_markdown(report, report.summary(), []))
            rec.flush()
            rec.disconnect()
            if note:
                _err(note)
        except Exception as e:  # a viewer that went away must not cost the results
            _err(f"{act}: the Rerun recording failed ({type(e).__name__}: {e}); the results are written anyway")
        times["rerun"] = time.perf_counter() - t0
    stage.text = f"{act}: writing results"
    t0 = time.perf_counter()
    extra = {"cli": {"argv": sys.argv[1:], "chunks_resumed": t["chunks_resumed"], "provenance": job["prov"]()}}
    figures, drawing = {}, [0.0]
    if not args.no_figures:
        from sandwich_jax.plotting import figures_for

        figures = {name: timed(fn, drawing) for name, fn in figures_for(report).items()}
    written = write_run(report, folder, figures=figures, keep=keep, extra=extra)
    if figures:
        times["figures"] = drawing[0]
    times["files"] = time.perf_counter() - t0 - drawing[0]
    shutil.rmtree(partial)  # the summary is written: the chunks are no longer needed to resume
    stage.partial = None
    resumed = f" ({t['chunks_resumed']} of {t['chunks']} chunks resumed)" if t["chunks_resumed"] else ""
    _err(f"{act}: " + ", ".join(f"{k} {v:.2g} s" for k, v in times.items()) + f"{resumed} -> {folder}")
    return json.loads(written["summary"].read_text()), times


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
    order = [a for a in ACTUATORS if a in rows]
    total_s = time.perf_counter() - t_start
    print_table([(a, *rows[a]) for a in order], total_s, setup_s, [args.out.resolve() / a for a in order])
    if stages:
        other = max(0.0, total_s - setup_s - sum(stages.values()))
        parts = [
            f"start-up and checks {setup_s:.1f} s",
            *(f"{STAGE_NAMES[k]} {v:.1f} s" for k, v in stages.items()),
            f"other {other:.1f} s",
        ]
        print(f"time by stage: {', '.join(parts)} ({cache_words(args)})")
    wider = {a: rows[a][0]["counts"].get("wider_than_certified", 0) for a in order}
    for act, k in wider.items():
        if k:
            _err(
                f"BUG: {act}: {k} draw(s) wider than the certified layer: the certificate or the engine is wrong; report it with {args.out / act}"
            )
    return 1 if any(wider.values()) else 0


if __name__ == "__main__":
    exit_process(main())  # os._exit: also ends a worker thread still inside a simulation after Ctrl-C
