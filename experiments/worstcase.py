#!/usr/bin/env python
"""Worst-case search: where inside (or just outside) the uncertainty set is the controller worst?

CMA-ES over the unit deviations of every uncertain coefficient (plant, actuator, sensors) maximises
width/eps, each population simulated in one batched call of the Monte Carlo engine, against the
same number of uniform random draws. A second search maximises the reaching time over the
uncertainty set and a box of initial states. Writes results/worstcase/: summary.json,
worstcase.md and one figure per search.

    python experiments/worstcase.py                      # both actuators, spread 1.0 and 1.6
    python experiments/worstcase.py --actuator backlash --spread 2.0 --budget 2048
"""

from __future__ import annotations

import time

from _args import (
    ACTUATORS,
    ROOT,
    UsageError,
    actuators,
    add_cluster_options,
    check_horizon,
    check_writable,
    distinct,
    exit_process,
    figure,
    folder,
    guarded,
    launch,
    number,
    parser,
    results_in,
)

PROG = "worstcase.py"
X0_BOX = ((-1.0, -1.0), (1.0, 1.0))  # rad, rad/s: initial states for the reaching-time search


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--actuator", choices=(*ACTUATORS, "both"), default="both")
    ap.add_argument(
        "--spread", type=number(float, "--spread", 0), nargs="+", default=[1.0, 1.6], help="spreads to search at (1 = the design set)"
    )
    ap.add_argument(
        "--budget", type=number(int, "--budget", 0), default=1024, help="simulations per search (and as many uniform draws for comparison)"
    )
    ap.add_argument(
        "--popsize", type=number(int, "--popsize", 4, exclusive=False), default=32, help="CMA-ES population, simulated in one batched call"
    )
    ap.add_argument("--t-final", type=number(float, "--t-final", 0), default=10.0, help="simulated time in s (default 10)")
    ap.add_argument(
        "--dt", type=number(float, "--dt", 0), default=1e-3, help="control period in s; it must divide --t-final (default 1e-3)"
    )
    ap.add_argument("--seed", type=number(int, "--seed", 0, exclusive=False, below=2**32), default=0, help="random seed (default 0)")
    ap.add_argument(
        "--out", type=folder("--out"), default=ROOT / "results" / "worstcase", help="output folder (default results/worstcase/)"
    )
    add_cluster_options(ap)
    args = ap.parse_args(argv)
    distinct(args.spread, "--spread")
    if args.budget < args.popsize:
        raise UsageError(f"--budget={args.budget} is less than --popsize={args.popsize}: give a budget of at least one population")
    check_horizon(args.t_final, args.dt)
    check_writable(args.out)
    return launch(PROG, args, lambda sj, writer: _run(args, sj, writer), args.out, check=lambda sj: _check_spreads(args, sj))


def _check_spreads(args, sj) -> None:
    """Every spread before the first search: a bad one (rho * spread >= 1) costs no work (the
    library's check of a run at that spread)."""
    for act in actuators(args.actuator):
        for spread in args.spread:
            sj.plan_montecarlo(sj.paper_scenario(act), 1, spread=spread)


def _run(args, sj, writer: bool) -> int:
    from sandwich_jax.plotting import figure_search
    from sandwich_jax.search import worst_case_search

    chosen = actuators(args.actuator)
    cases = [(act, sp, "width", None) for act in chosen for sp in args.spread]
    cases += [(act, 1.0, "reach_time", X0_BOX) for act in chosen]
    rows, out, figures = [], [], []
    for act, spread, objective, box in cases:
        sc = sj.paper_scenario(act)
        t0 = time.perf_counter()
        res = worst_case_search(
            sc,
            objective=objective,
            budget=args.budget,
            popsize=args.popsize,
            spread=spread,
            x0_box=box,
            seed=args.seed,
            t_final=args.t_final,
            dt=args.dt,
        )
        elapsed = time.perf_counter() - t0
        _, trace, t = res.replay()
        name = f"{act}_{objective}_spread{spread:g}"
        label = "width/eps" if objective == "width" else "reaching time [s]"
        title = f"{act}: worst {label} at spread {spread:g}, {res.evaluations} simulations"
        figures.append((f"{name}.png", lambda path, res=res, trace=trace, t=t, title=title: figure_search(res, trace, t, path, title)))
        rows.append((act, spread, objective, res.best_value, res.random_best_value, res.evaluations, elapsed))
        out.append({"case": name, **res.summary(), "seconds": elapsed, "figure": f"{name}.png"})
        if writer:
            print(
                f"{name:36s} search {res.best_value:8.4f}  uniform {res.random_best_value:8.4f}  ({res.evaluations} each, {elapsed:.1f} s)",
                flush=True,
            )
    if not writer:
        return 0
    sj.io.atomic_write_json(args.out / "summary.json", out)
    md = ["| actuator | spread | objective | CMA-ES best | uniform best (same budget) | simulations |", "|---|---|---|---|---|---|"]
    md += [f"| {a} | {sp:g} | {o} | {b:.4f} | {r:.4f} | {n} |" for a, sp, o, b, r, n, _ in rows]
    sj.io.atomic_write_text(args.out / "worstcase.md", "\n".join(md) + "\n")
    results_in(args.out)
    for name, draw in figures:
        figure(PROG, args.out / name, draw)
    return 0


if __name__ == "__main__":
    exit_process(main())
