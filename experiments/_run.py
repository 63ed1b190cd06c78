"""The run machinery of experiments/montecarlo.py: the persistent compilation cache, the Rerun
sink's checks and connection, the projected resources against this machine, the progress line,
the stages an interruption names, the plan (what to simulate, what finished runs to reuse), one
actuator's run and its files, and the final table."""

from __future__ import annotations

import errno
import functools
import json
import os
import shutil
import socket
import sys
import time
import urllib.parse
from pathlib import Path

from _args import ACTUATORS, UsageError, actuators, check_writable, err as _err, shown

PROGRESS_CHUNK = 4096  # draws per chunk by default (balanced, as the library's), so that the progress bar moves
LONG_RUN_S = 60.0  # warn with an estimate beyond this
REFUSE_RUN_S = 3600.0  # refuse without --yes beyond this
STAGE_NAMES = {
    "certificate": "certificate",
    "compile": "compile",
    "simulate": "simulate",
    "traces": "traced draws",
    "rerun": "Rerun recording",
    "figures": "figures",
    "files": "writing",
}


def default_cache_folder() -> Path:
    """Where the compiled programs are kept between runs: $XDG_CACHE_HOME/sandwich_jax/xla, by
    default ~/.cache/sandwich_jax/xla (outside the repository; delete it at any time)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sandwich_jax" / "xla"


def tilde(path: Path) -> str:
    home = str(Path.home())
    return "~" + str(path)[len(home) :] if str(path).startswith(home + os.sep) else str(path)


def use_compile_cache(args, jax) -> None:
    """XLA's persistent compilation cache, before anything is compiled: a rerun (another --n, seed,
    spread or output folder) loads the compiled programs instead of compiling them again. It holds
    executables only, keyed on the program, the XLA version and its flags, so a hit runs the same
    program as a fresh compile and gives the same results. $JAX_COMPILATION_CACHE_DIR, when set, is
    used as it is; a folder that cannot be made only costs the cache (a note says so)."""
    if args.no_compile_cache:
        jax.config.update("jax_enable_compilation_cache", False)
        args.cache = None
        return
    args.cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if args.cache:
        return
    folder = default_cache_folder()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _err(f"montecarlo.py: note: no compilation cache ({folder}: {e.strerror or e}); every program is compiled afresh")
        return
    args.cache = str(folder)
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the small programs of the tracing too


def cache_words(args) -> str:
    return f"compilation cache {tilde(Path(args.cache))}" if getattr(args, "cache", None) else "no compilation cache"


def parse_viewer_url(url: str) -> tuple[str, int]:
    """(host, port) of a Rerun viewer URL such as rerun+http://127.0.0.1:9876/proxy."""
    bad = f"--rerun-connect {url!r} is invalid: use rerun+http://HOST:PORT/proxy, e.g. rerun+http://127.0.0.1:9876/proxy"
    try:
        parts = urllib.parse.urlsplit(url)
        port = parts.port
    except ValueError:
        raise UsageError(bad) from None
    if parts.scheme not in ("rerun+http", "rerun+https", "rerun") or not parts.hostname or port is None or parts.path != "/proxy":
        raise UsageError(bad)
    return parts.hostname, port


def _reachable(host: str, port: int, timeout: float = 2.0) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def display_problem() -> str | None:
    """Why no viewer window can open here (no display, a stale one, no viewer program), or None."""
    wayland, x11 = os.environ.get("WAYLAND_DISPLAY"), os.environ.get("DISPLAY")
    if not (wayland or x11):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    if shutil.which("rerun") is None and not (Path(sys.executable).parent / "rerun").exists():
        return "the rerun viewer program is not installed"
    if wayland:
        sock = Path(wayland if wayland.startswith("/") else Path(os.environ.get("XDG_RUNTIME_DIR", "/run/user/0")) / wayland)
        if sock.exists():
            return None
    if x11:
        host, _, rest = x11.rpartition(":")
        number = rest.split(".")[0]
        if number.isdigit():
            if host in ("", "unix"):
                path = f"/tmp/.X11-unix/X{number}"
                try:
                    with socket.socket(socket.AF_UNIX) as s:
                        s.settimeout(2.0)
                        s.connect(path)
                        return None
                except OSError:
                    pass
            elif _reachable(host, 6000 + int(number)):
                return None
    return f"the display {x11 or wayland!r} does not answer (a stale DISPLAY?)"


def _fmt_bytes(b: float) -> str:
    return f"{b / 1e9:.3g} GB" if b >= 1e9 else f"{b / 1e6:.3g} MB"


def _fmt_time(s: float) -> str:
    return f"{s / 3600:.3g} h" if s >= 3600 else f"{s / 60:.3g} min" if s >= 60 else f"{s:.2g} s"


def check_resources(proj: dict, args, out: Path) -> list[str]:
    """Refuse (UsageError) what would not fit on the disk or take over an hour, unless --yes; the
    warnings to print (the memory is the library's check, MonteCarloSettings.memory_problem)."""
    problems, warnings = [], []
    free = shutil.disk_usage(out if out.exists() else next(p for p in out.resolve().parents if p.exists())).free
    if proj["disk"] > 0.9 * free:
        problems.append(f"needs about {_fmt_bytes(proj['disk'])} of disk under {out} and {_fmt_bytes(free)} is free: lower --n")
    if proj["time"] > REFUSE_RUN_S:
        problems.append(f"would take about {_fmt_time(proj['time'])} (estimate): lower --n or --t-final")
    elif proj["time"] > LONG_RUN_S:
        warnings.append(f"this run will take about {_fmt_time(proj['time'])} (estimate; the progress line refines it)")
    if problems and not args.yes:
        raise UsageError(f"--n={args.n} {'; '.join(problems)}; or pass --yes to run it anyway")
    return warnings + [f"going ahead (--yes): {p}" for p in problems]


class Progress:
    """Progress over chunks on stderr with the time left: the first chunk calibrates it (before
    that, the projection's estimate). On a terminal one line redrawn; otherwise a line every 5 s."""

    def __init__(self, label: str, projected_s: float):
        self.label, self.projected_s, self.tty = label, projected_s, sys.stderr.isatty()
        self.first: tuple[float, int] | None = None
        self.last_line = 0.0
        self.open = False

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, done)
            left = f"about {_fmt_time(self.projected_s * (total - done) / total)} left (estimate)" if done < total else "done"
        else:
            t0, d0 = self.first
            rate = (done - d0) / max(now - t0, 1e-9)
            left = f"about {_fmt_time((total - done) / rate)} left" if done < total and rate > 0 else "done"
        if not self.tty and done < total and now - self.last_line < 5.0 and self.last_line:
            return
        self.last_line = now
        frac = done / total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        line = f"{self.label:9s} [{bar}] {done}/{total} draws, {left}"
        self.open = self.tty and done < total
        print(("\r" + line.ljust(90)) if self.tty else line, end="" if self.open else "\n", file=sys.stderr, flush=True)


def print_table(rows, total_s: float, setup_s: float, folders) -> None:
    head = (
        f"{'actuator':9s} {'draws':>7s} {'violations':>13s} {'CP95 bound':>10s} {'worst w/eps':>11s} {'forbidden':>9s} "
        f"{'diverged':>8s} {'g_m<=0':>6s} {'not reached':>11s} {'any failure':>11s} {'CP95':>8s} {'draw-steps/s':>12s} {'time':>8s}"
    )
    print(head)
    print("-" * len(head))
    for act, s, t in rows:
        c = s["counts"]
        rate = s["timing"].get("draw_steps_per_s")
        worst = s["width_ratio"].get("max")
        violations = f"{c['violated']}/{c['finite_reached']}"
        print(
            f"{act:9s} {c['draws']:7d} {violations:>13s} {s['violation_probability_upper95']:10.2e} "
            f"{'n/a' if worst is None else f'{worst:.4f}':>11s} {c['forbidden_draws']:9d} {c['nonfinite']:8d} "
            f"{c.get('g_assumption_failed', 0):6d} {c['not_reached']:11d} "
            f"{c['failed_any']:11d} {s['failure_probability_upper95']:8.2e} {(rate or 0):12.3g} {t:>8s}"
        )
    print("violations: k/m, k of the m draws that reached the layer and stayed finite left [-eps2_max, eps1_max]; forbidden:")
    print("draws that entered the forbidden region; diverged: NaN, inf or |x| > 1e6; g_m<=0: draws where Assumption 2.1 failed")
    print("(g_m <= 0 over Q x P at some sample); any failure: any of these or the layer never reached; CP95 bound: exact 95%")
    print("upper bound on the probability that a draw that reached the layer and stayed finite violates it (over those m")
    print("draws; 1 if m = 0); CP95: the same on the probability that a draw fails in any way (over all draws)")
    for act, s, _ in rows:
        if cert := s.get("certificate"):
            widest = max((w for w in (s["width_upper"].get("max"), s["width_lower"].get("max")) if w is not None), default=None)
            lam = f"[-{cert['lam2']:.4g}, {cert['lam1']:.4g}]" if cert["lam1"] is not None else "none"
            print(
                f"{act:9s} certificate {cert['status']}: Lam = {lam} for every p (eps^max {cert['eps1_max']:.4g}); "
                f"widest draw {'n/a' if widest is None else f'{widest:.4g}'}; "
                f"draws wider than Lam: {s['counts'].get('wider_than_certified', 0)}"
            )
    print(f"total {total_s:.1f} s (setup {setup_s:.1f} s); results in {', '.join(shown(f) for f in folders)}")


def open_sinks(args, jobs, sj) -> dict:
    """One Rerun recording per actuator to run, opened now so that a bad sink fails before any work."""
    if not (args.rerun or args.rerun_save or args.rerun_connect):
        return {}
    from sandwich_jax.rerun_log import open_recording

    sinks = {}
    for job in jobs:
        act, sc, folder = job["act"], job["sc"], job["folder"]
        if args.rerun_save is not None:
            path = args.rerun_save if args.rerun_save.suffix else args.rerun_save.with_suffix(".rrd")
            if args.actuator == "both":
                path = path.with_name(f"{path.stem}_{act}.rrd")
            check_writable(path.parent, "--rerun-save folder")
            sink, note = {"save": path}, f"Rerun recording: {path} (open it with: rerun {path})"
        elif args.rerun_connect:
            host, port = parse_viewer_url(args.rerun_connect)
            if not _reachable(host, port):
                raise UsageError(
                    f"--rerun-connect {args.rerun_connect}: no Rerun viewer answers at {host}:{port}; start one with `rerun`, or use --rerun-save"
                )
            sink, note = {"connect": args.rerun_connect}, None
        elif problem := display_problem():
            path = folder / "run.rrd"
            sink, note = {"save": path}, f"{problem}: saved {path} instead; open it with: rerun {path}"
        else:
            sink, note = {"spawn": True}, None
        try:
            rec = open_recording(sc, seed=args.seed, **sink)
        except Exception as e:  # rerun raises RuntimeError on a file it cannot create or a viewer it cannot start
            raise UsageError(f"Rerun sink {next(iter(sink.values()))}: {e}") from None
        sinks[act] = (rec, note, sink)
    return sinks


def timed(fn, total: list):
    """``fn``, adding the seconds each call takes to ``total[0]``."""

    def call(*args, **kw):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kw)
        finally:
            total[0] += time.perf_counter() - t0

    return call


class Stage:
    """What the run is doing now, for the line an interruption prints."""

    def __init__(self):
        self.text, self.partial = "", None

    def kept(self) -> str:
        if self.partial is None:
            return ""
        kept = len(list(self.partial.glob("chunk_*.npz"))) if self.partial.exists() else 0
        return f"; {kept} finished chunks kept in {self.partial}"

    def interrupted(self) -> str:
        if not self.text:
            return "interrupted before any simulation: nothing was simulated"
        return f"interrupted during {self.text}{self.kept()}; rerun the same command to resume"

    def write_failed(self, e: OSError) -> str:
        """A file that could not be written (a full disk, a folder gone read-only), in one line."""
        todo = "free some space there or choose another --out" if e.errno in (errno.ENOSPC, errno.EDQUOT) else "check that folder"
        return f"could not write {e.filename} ({e.strerror or e}) during {self.text}: {todo}, then rerun the same command{self.kept()}"


# ---- the run: plan it, simulate each actuator, report ------------------------------------------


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


def report_run(rows: dict, stages: dict, args, total_s: float, setup_s: float) -> int:
    """The final table, the time by stage, and a BUG line per actuator with a draw wider than its
    certified layer; the exit code (1 for such a draw, else 0)."""
    order = [a for a in ACTUATORS if a in rows]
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
