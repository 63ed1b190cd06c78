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

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
X0_BOX = ((-1.0, -1.0), (1.0, 1.0))  # rad, rad/s: initial states for the reaching-time search


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuator", choices=("backlash", "deadzone", "both"), default="both")
    ap.add_argument("--spread", type=float, nargs="+", default=[1.0, 1.6], help="spreads to search at (1 = the design set)")
    ap.add_argument("--budget", type=int, default=1024, help="simulations per search (and as many uniform draws for comparison)")
    ap.add_argument("--popsize", type=int, default=32, help="CMA-ES population, simulated in one batched call")
    ap.add_argument("--t-final", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "worstcase")
    args = ap.parse_args(argv)
    if args.budget < args.popsize or args.popsize < 4 or min(args.spread) <= 0 or args.dt <= 0 or args.t_final < args.dt:
        print("worstcase.py: error: need popsize >= 4, budget >= popsize, spreads > 0 and 0 < dt <= t_final", file=sys.stderr)
        return 2

    import sandwich_jax as sj
    from sandwich_jax.plotting import figure_search
    from sandwich_jax.search import worst_case_search

    actuators = ("backlash", "deadzone") if args.actuator == "both" else (args.actuator,)
    cases = [(act, sp, "width", None) for act in actuators for sp in args.spread]
    cases += [(act, 1.0, "reach_time", X0_BOX) for act in actuators]
    rows, out = [], []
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
        figure_search(res, trace, t, args.out / f"{name}.png", f"{act}: worst {label} at spread {spread:g}, {res.evaluations} simulations")
        rows.append((act, spread, objective, res.best_value, res.random_best_value, res.evaluations, elapsed))
        out.append({"case": name, **res.summary(), "seconds": elapsed, "figure": f"{name}.png"})
        print(
            f"{name:36s} search {res.best_value:8.4f}  uniform {res.random_best_value:8.4f}  ({res.evaluations} each, {elapsed:.1f} s)",
            flush=True,
        )
    sj.atomic_write_json(args.out / "summary.json", out)
    md = ["| actuator | spread | objective | CMA-ES best | uniform best (same budget) | simulations |", "|---|---|---|---|---|---|"]
    md += [f"| {a} | {sp:g} | {o} | {b:.4f} | {r:.4f} | {n} |" for a, sp, o, b, r, n, _ in rows]
    sj.atomic_write_text(args.out / "worstcase.md", "\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
