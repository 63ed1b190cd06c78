#!/usr/bin/env python
"""Robustness margin of the Section 5 design on one scale (docs/design.md section 11).

For one actuator and one knob (the parameter spread, the control period dt, or theta1 = theta2):
the largest value CERTIFIED (sj.certify_layer / sj.certify), the smallest FALSIFIED (a closed-loop
trajectory from X0 that leaves the band after entering the layer, replayed in float64), the gap
between them, the Monte Carlo violation probability along the knob, and (knob spread) the same
for each uncertain parameter alone. Writes results/margin/<actuator>_<knob>/: summary.json,
report.md and one_scale.png.

    python experiments/margin.py --actuator backlash --knob spread
    python experiments/margin.py --actuator deadzone --knob dt --no-sensitivity
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuator", choices=("backlash", "deadzone"), default="backlash")
    ap.add_argument("--knob", choices=("spread", "dt", "theta"), default="spread")
    ap.add_argument("--x0-set", choices=("layer", "paper"), default="layer", help="X0: anywhere in the layer (default) or the paper's x(0)")
    ap.add_argument("--dt", type=float, default=1e-3, help="control period in s (default 1e-3; the knob's start when --knob dt)")
    ap.add_argument("--tol", type=float, default=0.01, help="relative width of the bisection brackets (default 0.01)")
    ap.add_argument("--budget", type=int, default=4096, help="simulations per falsification (default 4096)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the falsification and the Monte Carlo (default 0)")
    ap.add_argument("--no-sensitivity", action="store_true", help="skip the per-parameter margins")
    ap.add_argument("--out", type=Path, help="output folder (default results/margin/<actuator>_<knob>/)")
    args = ap.parse_args(argv)
    bad = None
    if not (math.isfinite(args.dt) and args.dt > 0):
        bad = f"--dt={args.dt} is invalid: give a control period > 0 in s"
    elif not 0 < args.tol < 1:
        bad = f"--tol={args.tol} is invalid: give a number in (0, 1)"
    elif args.budget < 128:
        bad = f"--budget={args.budget} is invalid: give at least 128 simulations"
    elif not 0 <= args.seed < 2**32:
        bad = f"--seed={args.seed} is invalid: give an integer in 0..2**32-1"
    if bad:
        print(f"margin.py: error: {bad}", file=sys.stderr)
        return None
    args.out = args.out or ROOT / "results" / "margin" / f"{args.actuator}_{args.knob}"
    return args


def _report_md(summary: dict, actuator: str) -> str:
    num = lambda v: "-" if v is None else f"{v:.4g}"
    lines = [
        f"# Margin of the Section 5 design, {actuator}, knob {summary['knob']}",
        "",
        summary["headline"],
        "",
        f"Property: for every x0 in X0 ({summary['x0_set']}) and every p in P(k), once |s_k| <= eps(y_k), "
        f"s stays in the band [-{summary['band']:.4g}, {summary['band']:.4g}] at every later sample (docs/design.md section 11).",
        "",
        "| | value |",
        "|---|---|",
        f"| lower (certified) | {num(summary['lower'])} |",
        f"| upper (falsified) | {num(summary['upper'])} |",
        f"| gap (upper - lower) / upper | {num(summary['gap'])} |",
        f"| seconds | {summary['seconds']:.0f} |",
        "",
    ]
    if summary["sensitivity"]:
        lines += ["## Sensitivity (only that parameter's set scaled)", "", "| parameter | lower | upper |", "|---|---|---|"]
        lines += [f"| {k} | {num(a)} | {num(b)} |" for k, (a, b) in summary["sensitivity"].items()]
        lines.append("")
    lines += ["## Monte Carlo along the knob", "", "| k | draws | violations | CP95 | per-run criterion |", "|---|---|---|---|---|"]
    lines += [
        f"| {r['knob_value']:.4g} | {r['n']} | {r['violations']} | {r['cp95']:.3g} | {r['per_run_violations']} |"
        for r in summary["probability"]
    ]
    cert = summary["lower_certificate"]
    if cert:
        lines += [
            "",
            f"Certificate at the lower bound: {cert['status']}, Lam = ({cert['lam1']:.4g}, {cert['lam2']:.4g}), {cert['cells']} enclosures, {cert['seconds']:.1f} s.",
        ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = _parse(argv)
    if args is None:
        return 2
    import sandwich_jax as sj
    from sandwich_jax._report import environment
    from sandwich_jax.plotting import figure_margin

    t0 = time.perf_counter()
    progress = lambda line: print(f"[{time.perf_counter() - t0:6.0f} s] {line}", flush=True)
    try:
        m = sj.margin(
            sj.paper_scenario(args.actuator),
            knob=args.knob,
            dt=args.dt,
            x0_set=args.x0_set,
            tol=args.tol,
            seed=args.seed,
            budget=args.budget,
            sensitivity=not args.no_sensitivity,
            progress=progress,
        )
    except KeyboardInterrupt:
        print("margin.py: interrupted; nothing written", file=sys.stderr)
        return 130
    summary = {**m.summary(), "actuator": args.actuator, "environment": environment()}
    args.out.mkdir(parents=True, exist_ok=True)
    sj.atomic_write_json(args.out / "summary.json", summary)
    sj.atomic_write_text(args.out / "report.md", _report_md(summary, args.actuator))
    figure_margin(summary, args.out / "one_scale.png")
    print(m.headline())
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
