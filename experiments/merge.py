#!/usr/bin/env python
"""Merge the job-array tasks of a Monte Carlo (montecarlo.py --shard I/N) into the files one run
with the same settings writes: OUT/<actuator>/summary.json, draws.npz, report.md and the figures.

Each SHARD_DIR is the --out folder of one task. Shards of other settings, seeds or code, and a
missing, repeated or unfinished shard are refused with a message naming it (exit 2), before
anything is written. Example (a Slurm array of 4 tasks, see docs/cluster.md):

    python experiments/merge.py --out results results/shards/0 results/shards/1 results/shards/2 results/shards/3
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from pathlib import Path

from _args import UsageError, check_writable, exit_process, folder, guarded, hold, launch, parser
from _run import print_table

PROG = "merge.py"


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--out", type=folder("--out"), required=True, help="where the merged results go: OUT/<actuator>/")
    ap.add_argument("shards", nargs="+", type=Path, metavar="SHARD_DIR", help="the --out folder of every task")
    ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    args = ap.parse_args(argv)
    check_writable(args.out)
    groups = defaultdict(list)  # actuator -> its shard folders, in the order given
    for shard_dir in args.shards:
        names = sorted(p.parent.name for p in shard_dir.glob("*/shard.json"))
        if not names:
            raise UsageError(f"{shard_dir} holds no shard (no <actuator>/shard.json): give the --out folders of montecarlo.py --shard runs")
        for name in names:
            groups[name].append(shard_dir / name)
    for name, folders in groups.items():
        if len(folders) != len(args.shards):
            lacking = [str(d) for d in args.shards if d / name not in folders]
            raise UsageError(f"{', '.join(lacking)} holds no {name} shard while {folders[0].parent} does: give tasks of the same run")
    if args.out.resolve() in {d.resolve() for d in args.shards}:  # OUT/<actuator>/ would be a shard's own folder
        raise UsageError(f"--out {args.out} is a shard folder: give a folder of its own for the merged run")
    for name in groups:
        check_writable(args.out / name)
    return launch(PROG, args, lambda sj, writer: _merge(args, groups, sj), None, cluster=False)


def _merge(args, groups: dict, sj) -> int:
    from sandwich_jax.results import write_run

    t0 = time.perf_counter()
    try:  # every shard is checked before anything is written
        reports = {name: sj.cluster.merge_shards(folders) for name, folders in groups.items()}
    except ValueError as e:
        raise UsageError(str(e)) from None
    for name in reports:
        hold(args.out / name)
    rows = []
    for name, report in reports.items():
        figures = {}
        if not args.no_figures:
            from sandwich_jax.plotting import figures_for

            figures = figures_for(report)
        written = write_run(report, args.out / name, figures=figures)
        rows.append((name, json.loads(written["summary"].read_text()), f"{report.timing['wall_s']:.1f}s"))
    print_table(rows, time.perf_counter() - t0, 0.0, [(args.out / name).resolve() for name in reports])
    return 0


if __name__ == "__main__":
    exit_process(main())
