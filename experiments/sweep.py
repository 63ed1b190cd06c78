#!/usr/bin/env python
"""Sweeps: violation probability (Clopper-Pearson 95%) and width/eps quantiles against
(a) spread, the true deviation beyond the design set, (b) the design uncertainty rho (the
controller redesigned for each value), (c) the control period dt. Section 5 scenario, both
actuators. Writes results/sweeps/: sweep_<what>.png, sweeps.json and sweeps.md.

    python experiments/sweep.py                   # all three (a few minutes on 2 cores)
    python experiments/sweep.py --what dt --n 500
"""

from __future__ import annotations

import argparse
import sys
import time

from _args import add_run_options, run_options_error

NOTES = {"spread": ", rho = 0.15, dt = 1e-3 s", "rho": ", spread = 1, dt = 1e-3 s", "dt": ", rho = 0.15, spread = 1"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--what", choices=("spread", "rho", "dt", "all"), default="all")
    add_run_options(ap, "sweeps")
    args = ap.parse_args(argv)
    if (code := run_options_error(args, "sweep.py")) is not None:
        return code

    import sandwich_jax as sj
    from sandwich_jax.plotting import figure_sweep
    from sandwich_jax.sweeps import run_sweep

    whats = ("spread", "rho", "dt") if args.what == "all" else (args.what,)
    table = {}
    for what in whats:
        t0 = time.perf_counter()
        show = lambda r, what=what: print(
            f"  {r['actuator']:9s} {what}={r['value']:<8g} violations {r['violated']:5d}/{r['n']}  width/eps median {r['width_ratio_q50'] or float('nan'):.3f} max {r['width_ratio_max'] or float('nan'):.3f}",
            flush=True,
        )
        rows = run_sweep(what, n=args.n, seed=args.seed, t_final=args.t_final, progress=show)
        figure_sweep(rows, what, args.out / f"sweep_{what}.png", NOTES[what])
        table[what] = rows
        print(f"{what}: {len(rows)} points in {time.perf_counter() - t0:.0f} s", flush=True)
    sj.atomic_write_json(args.out / "sweeps.json", table)
    md = []
    for what, rows in table.items():
        md += [
            f"## {what}",
            "",
            "| actuator | value | violations | P 95% CP | width/eps median | 90% | max | sampling allowance/eps |",
            "|---|---|---|---|---|---|---|---|",
        ]
        fmt = lambda v: "n/a" if v is None else f"{v:.3f}"
        md += [
            f"| {r['actuator']} | {r['value']:g} | {r['violated']}/{r['n']} | [{r['p_violation_lo95']:.2g}, {r['p_violation_hi95']:.2g}] | {fmt(r['width_ratio_q50'])} | {fmt(r['width_ratio_q90'])} | {fmt(r['width_ratio_max'])} | {fmt(r['allowance_over_eps_q50'])} |"
            for r in rows
        ]
        md.append("")
    sj.atomic_write_text(args.out / "sweeps.md", "\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
