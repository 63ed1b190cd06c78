"""Command-line options shared by the experiment scripts that run many Monte Carlos."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def add_run_options(ap: argparse.ArgumentParser, out: str, n: int = 2000) -> None:
    ap.add_argument("--n", type=int, default=n, help=f"draws per Monte Carlo (default {n})")
    ap.add_argument("--t-final", type=float, default=10.0, help="simulated time in s (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="random seed: fixes every draw (default 0)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / out, help=f"output folder (default results/{out}/)")


def run_options_error(args, prog: str) -> int | None:
    """Exit code 2 with a one-line message for bad shared options, else None."""
    if args.n < 1 or not args.t_final > 0 or not 0 <= args.seed < 2**32:
        print(f"{prog}: error: --n must be >= 1, --t-final > 0 and --seed in 0..2**32-1", file=sys.stderr)
        return 2
    return None
