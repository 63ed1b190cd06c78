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
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from _args import add_cluster_options, start_cluster

ACTUATORS = ("backlash", "deadzone")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2, no usage dump
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _positive(kind, name):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} must be a {'positive integer' if kind is int else 'positive number'}, got {text!r}"
            ) from None
        if not value > 0 or value == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text}")
        return value

    return parse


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
    p = _Parser(
        prog="montecarlo.py",
        description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--n", type=_positive(int, "--n"), default=10000, help="number of parameter draws per actuator (default 10000)")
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
        type=_positive(float, "--spread"),
        default=1.0,
        help="draw true parameters spread x further from nominal than the design set (1 = inside; >1 = stress test)",
    )
    p.add_argument(
        "--sampling", choices=("uniform", "vertices"), default="uniform", help="uniform inside the box, or random vertices (corners) of it"
    )
    p.add_argument("--t-final", type=_positive(float, "--t-final"), default=10.0, help="simulated time in s (default 10)")
    p.add_argument(
        "--dt", type=_positive(float, "--dt"), default=1e-3, help="control period in s: sensors read, v computed and held (default 1e-3)"
    )
    p.add_argument("--substeps", type=_positive(int, "--substeps"), default=1, help="RK4 steps per control period (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed: fixes every draw (default 0)")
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
        type=float,
        nargs=2,
        metavar=("T1", "T2"),
        default=(1.1, 1.1),
        help="theta1 theta2 (the minimum of the adaptive rule); default 1.1 1.1",
    )
    p.add_argument(
        "--traces", type=int, default=8, help="random draws traced in full for the figures, besides the nominal and worst 3 (default 8)"
    )
    p.add_argument(
        "--devices",
        type=_positive(int, "--devices"),
        default=None,
        help="devices to shard the draws over (default: all; on a CPU one per core)",
    )
    p.add_argument(
        "--chunk-size",
        type=_positive(int, "--chunk-size"),
        default=None,
        help="draws per compiled call (default: balanced chunks of at most 4096)",
    )
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder; results go to OUT/<actuator>/ (default results/)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument(
        "--rerun", action="store_true", help="open the Rerun viewer on the run (with no display: save OUT/<actuator>/run.rrd instead)"
    )
    viewer.add_argument(
        "--rerun-save", type=Path, metavar="PATH", help="write the Rerun recording to PATH (.rrd; with both actuators PATH_<actuator>.rrd)"
    )
    viewer.add_argument("--rerun-connect", metavar="URL", help="stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    add_cluster_options(p, shard=True)
    return p


def _rerun_sink(args, act: str, folder: Path) -> dict | None:
    """Where this actuator's recording goes, or None when Rerun was not asked for."""
    if args.rerun_save is not None:
        path = args.rerun_save
        if args.actuator == "both":
            path = path.with_name(f"{path.stem}_{act}{path.suffix or '.rrd'}")
        return {"save": path}
    if args.rerun_connect:
        return {"connect": args.rerun_connect}
    if args.rerun:
        from sandwich_jax.rerun_log import has_display

        return {"spawn": True} if has_display() else {"save": folder / "run.rrd", "fallback": True}
    return None


def _unwritable(folder: Path) -> str | None:
    """Why ``folder`` cannot take the results, or None."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            return None
    except OSError as e:
        return f"--out {folder.parent} is not writable ({e.strerror or e}): choose a folder you can write to"


def _fail(message: str):
    print(f"montecarlo.py: error: {message}", file=sys.stderr)
    return 2


class _Progress:
    """A one-line progress bar over chunks on stderr."""

    def __init__(self, label: str):
        self.label, self.t0, self.tty = label, time.perf_counter(), sys.stderr.isatty()

    def __call__(self, done: int, total: int) -> None:
        frac = done / total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        line = f"{self.label:9s} [{bar}] {done}/{total} draws  {time.perf_counter() - self.t0:5.1f} s"
        print(("\r" + line) if self.tty else line, end="" if self.tty and done < total else "\n", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.traces < 0:
        return _fail(f"--traces must be >= 0, got {args.traces}")
    if args.dt > args.t_final:
        return _fail(f"--dt={args.dt} is invalid: the control period must not exceed --t-final={args.t_final}")
    if args.seed < 0:
        return _fail(f"--seed must be >= 0, got {args.seed}")
    actuators = ACTUATORS if args.actuator == "both" else (args.actuator,)

    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    if (code := start_cluster(args, "montecarlo.py")) is not None:
        return code
    import sandwich_jax as sj
    from sandwich_jax.results import write_results

    # Balanced chunks of at most 4096 draws by default, so that the progress bar moves.
    chunk = args.chunk_size or -(-args.n // -(-args.n // 4096))
    jobs = []
    try:  # every setting is validated before the first simulation
        for act in actuators:
            overrides = dict(theta=tuple(args.theta), gain=args.gain)
            if args.theta_rule and act == "backlash":
                overrides["theta_rule"] = args.theta_rule
            sc = sj.paper_scenario(act, rho=args.rho, **overrides)
            kw = dict(
                seed=args.seed,
                config=sj.SimConfig(t_final=args.t_final, dt=args.dt, substeps=args.substeps),
                recording=sj.Recording(traces=args.traces),
                spread=args.spread,
                sampling=args.sampling,
                chunk_size=chunk,
                devices=args.devices,
            )
            s = sj.plan_montecarlo(sc, args.n, **kw)
            if args.shard:
                sj.check_shard(s, args.shard)
            jobs.append((act, sc, kw))
    except ValueError as e:
        return _fail(str(e))
    # More than one process: process 0 alone writes files and prints (docs/design.md section 9).
    writer = sj.cluster.is_writer()
    for act in actuators if writer else ():
        if problem := _unwritable(args.out / act):
            return _fail(problem)

    rows = []
    t_all = time.perf_counter()
    for act, sc, kw in jobs:
        t0 = time.perf_counter()
        folder = args.out / act
        progress = _Progress(act) if writer else None
        try:
            if args.shard:  # one job-array task: resumable chunks in OUT/<actuator>/ for experiments/merge.py
                sj.run_shard(sc, args.n, args.shard, folder, progress=progress, **kw)
                continue
            report = sj.run_montecarlo(sc, args.n, progress=progress, checkpoint_dir=folder / "partial", **kw)
        except KeyboardInterrupt:
            kept = folder if args.shard else folder / "partial"
            print(f"\ninterrupted: finished chunks are kept in {kept}; rerun the same command to resume", file=sys.stderr)
            return 130
        if not writer:
            continue
        figures = []
        if not args.no_figures:
            from sandwich_jax.plotting import save_figures

            figures = [p.name for p in save_figures(report, folder)]
        written = write_results(report, folder, figures)
        sink = _rerun_sink(args, act, folder)
        if sink is not None:
            from sandwich_jax.rerun_log import log_report, open_recording

            fallback = sink.pop("fallback", False)
            rec = open_recording(report, **sink)
            log_report(report, rec, written["report"].read_text())
            rec.flush()
            rec.disconnect()
            if fallback:
                print(f"no display for the Rerun viewer: saved {sink['save']}; open it with: rerun {sink['save']}", file=sys.stderr)
            elif "save" in sink:
                print(f"Rerun recording: {sink['save']} (open it with: rerun {sink['save']})", file=sys.stderr)
        for old in (folder / "partial").glob("*"):
            old.unlink()
        (folder / "partial").rmdir()
        summary = report.summary()
        rows.append((act, summary, time.perf_counter() - t0))
    if args.shard and writer:
        print(
            f"shard {args.shard[0]}/{args.shard[1]} done in {time.perf_counter() - t_all:.1f} s: {args.out}; merge all shards with experiments/merge.py"
        )
    elif writer:
        print_table(rows, time.perf_counter() - t_all, args.out)
    return 0


def print_table(rows, total_s: float, out: Path) -> None:
    head = (
        f"{'actuator':9s} {'draws':>7s} {'violations':>10s} {'CP95 bound':>10s} {'worst w/eps':>11s} {'forbidden':>9s} "
        f"{'nonfinite':>9s} {'any failure':>11s} {'CP95':>8s} {'draw-steps/s':>12s} {'time':>7s}"
    )
    print(head)
    print("-" * len(head))
    for act, s, t in rows:
        c = s["counts"]
        rate = s["timing"].get("draw_steps_per_s")
        print(
            f"{act:9s} {c['draws']:7d} {c['violated']:10d} {s['violation_probability_upper95']:10.2e} "
            f"{s['width_ratio'].get('max', float('nan')):11.4f} {c['forbidden_steps']:9d} {c['nonfinite']:9d} "
            f"{c['failed_any']:11d} {s['failure_probability_upper95']:8.2e} {(rate or 0):12.3g} {t:6.1f}s"
        )
    print("violations: draws whose s left [-eps2_max, eps1_max] after reaching the layer; any failure: a violation, the layer never")
    print("reached, the forbidden region entered, or a NaN/divergence; CP95: exact 95% upper bounds on their probabilities")
    print(f"total {total_s:.1f} s; results in {out}/<actuator>/ (summary.json, draws.npz, report.md, figures)")


if __name__ == "__main__":
    sys.exit(main())
