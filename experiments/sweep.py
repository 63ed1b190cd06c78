#!/usr/bin/env python
"""Sweeps: violation probability (Clopper-Pearson 95%) and width/eps quantiles against
(a) spread, the true deviation beyond the design set, (b) the design uncertainty rho (the
controller redesigned for each value), (c) the control period dt. Section 5 scenario, both
actuators. Writes results/sweeps/: sweep_<what>.png, sweeps.json and sweeps.md.

    python experiments/sweep.py                   # all three (a few minutes on 2 cores)
    python experiments/sweep.py --what dt --n 500
"""

from __future__ import annotations

import time

from _args import (
    UsageError,
    add_cluster_options,
    add_run_options,
    check_draws,
    check_horizon,
    check_run_options,
    check_writable,
    exit_process,
    figure,
    guarded,
    launch,
    parser,
    results_in,
)

PROG = "sweep.py"
NOTES = {"spread": ", rho = 0.15, dt = 1e-3 s", "rho": ", spread = 1, dt = 1e-3 s", "dt": ", rho = 0.15, spread = 1"}


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--what", choices=("spread", "rho", "dt", "all"), default="all")
    add_run_options(ap, "sweeps")
    add_cluster_options(ap)
    args = ap.parse_args(argv)
    whats = ("spread", "rho", "dt") if args.what == "all" else (args.what,)
    check_run_options(args)
    if "dt" in whats:  # every period of the dt sweep must divide --t-final too
        from sandwich_jax.sweeps import DEFAULT_VALUES

        try:
            for dt in DEFAULT_VALUES["dt"]:
                check_horizon(args.t_final, dt, dt_option=False)
        except UsageError as e:
            raise UsageError(f"the dt sweep (periods {', '.join(f'{v:g}' for v in DEFAULT_VALUES['dt'])} s): {e}") from None
    check_writable(args.out)
    return launch(PROG, args, lambda sj, writer: _run(args, whats, sj, writer), args.out, check=check_draws(args.n))


def _run(args, whats, sj, writer: bool) -> int:
    from sandwich_jax.plotting import figure_sweep
    from sandwich_jax.sweeps import run_sweep

    table = {}
    for what in whats:
        t0 = time.perf_counter()
        show = lambda r, what=what: print(
            f"  {r['actuator']:9s} {what}={r['value']:<8g} violations {r['violated']:5d}/{r['n']}  width/eps median {r['width_ratio_q50'] or float('nan'):.3f} max {r['width_ratio_max'] or float('nan'):.3f}",
            flush=True,
        )
        table[what] = run_sweep(what, n=args.n, seed=args.seed, t_final=args.t_final, progress=show if writer else None)
        if writer:
            print(f"{what}: {len(table[what])} points in {time.perf_counter() - t0:.0f} s", flush=True)
    if not writer:
        return 0
    sj.io.atomic_write_json(args.out / "sweeps.json", table)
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
    sj.io.atomic_write_text(args.out / "sweeps.md", "\n".join(md))
    results_in(args.out)
    for what, rows in table.items():
        figure(PROG, args.out / f"sweep_{what}.png", lambda path, rows=rows, what=what: figure_sweep(rows, what, path, NOTES[what]))
    return 0


if __name__ == "__main__":
    exit_process(main())
