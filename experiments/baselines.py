#!/usr/bin/env python
"""The paper's controllers against the ones it argues against, on the same plant, sensors and
actuators, through the same engine and analyser: a PD loop and a textbook sliding-mode law that
ignores the nonlinearities (y taken as x, no dead-zone or backlash allowance).
Writes results/baselines/: baselines.md, baselines.json and nominal_trajectories.png.

    python experiments/baselines.py            # 2000 draws per controller and actuator
"""

from __future__ import annotations

import time

import numpy as np
from _args import (
    ACTUATORS,
    actuators,
    add_cluster_options,
    add_run_options,
    check_draws,
    check_run_options,
    check_writable,
    exit_process,
    figure,
    guarded,
    launch,
    parser,
    results_in,
)

PROG = "baselines.py"

CONTROLLERS = {
    "paper": {},  # Theorem 3 (dead zone) / Theorem 4 (backlash)
    "pd": {"baseline_gains": (30.0, 15.0)},  # critically damped for the nominal linearisation
    "naive_smc": {},
}


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--actuator", choices=(*ACTUATORS, "both"), default="both")
    add_run_options(ap, "baselines")
    add_cluster_options(ap)
    args = ap.parse_args(argv)
    check_run_options(args)
    check_writable(args.out)
    return launch(PROG, args, lambda sj, writer: _run(args, sj, writer), args.out, check=check_draws(args.n))


def _run(args, sj, writer: bool) -> int:
    chosen = actuators(args.actuator)
    rows, traces = [], {}
    for act in chosen:
        for ctrl, extra in CONTROLLERS.items():
            t0 = time.perf_counter()
            sc = sj.paper_scenario(act, controller=ctrl, name=f"{act}-{ctrl}", **extra)
            r = sj.run_montecarlo(sc, args.n, seed=args.seed, t_final=args.t_final, recording=sj.Recording(0, 0, 0))
            s, c = r.summary(), r.counts()
            n_steps = int(round(args.t_final / 1e-3))
            rows.append(
                {
                    "actuator": act,
                    "controller": ctrl,
                    "gains": list(extra.get("baseline_gains", ())),
                    "draws": c["draws"],
                    "violated": c["violated"],
                    "width_ratio_q50": s["width_ratio"].get("q50"),
                    "width_ratio_max": s["width_ratio"].get("max"),
                    "limit_cycles": c["limit_cycles"],
                    "final_x1_range_q50": float(np.nanmedian(r.cycle_amplitude)),
                    "forbidden_draws": c["forbidden_draws"],
                    "forbidden_fraction_q50": float(np.median(r.forbidden_steps / n_steps)),
                    "u_mean_abs_q50": s["u_mean_abs"]["q50"],
                    "v_max_q50": s["v_max"]["q50"],
                    "x1_max_q50": s["x_max"][0]["q50"],
                    "nonfinite": c["nonfinite"],
                    "seconds": time.perf_counter() - t0,
                }
            )
            metrics, rec, t = sj.replay(r, 0)
            traces[(act, ctrl)] = (t, rec)
            if writer:
                print(
                    f"{act:9s} {ctrl:10s} violations {c['violated']:5d}/{c['draws']}  limit cycles {c['limit_cycles']:4d}  forbidden draws {c['forbidden_draws']:5d}",
                    flush=True,
                )
    if not writer:
        return 0
    sj.io.atomic_write_json(args.out / "baselines.json", rows)
    head = "| actuator | controller | violations | width/eps median | width/eps max | limit cycles | x1 range, last quarter (median, rad) | forbidden draws | forbidden share of samples (median) | mean abs(u) (median) | max abs(v) (median) |"
    md = [head, "|---" * 11 + "|"]
    fmt = lambda v, f=".3f": "n/a" if v is None else format(v, f)
    for r_ in rows:
        name = r_["controller"] + (f" (kp, kd) = {tuple(r_['gains'])}" if r_["gains"] else "")
        md.append(
            f"| {r_['actuator']} | {name} | {r_['violated']}/{r_['draws']} | {fmt(r_['width_ratio_q50'])} | {fmt(r_['width_ratio_max'])} | {r_['limit_cycles']} | "
            f"{fmt(r_['final_x1_range_q50'], '.2g')} | {r_['forbidden_draws']} | {fmt(r_['forbidden_fraction_q50'])} | {fmt(r_['u_mean_abs_q50'])} | {fmt(r_['v_max_q50'], '.3g')} |"
        )
    sj.io.atomic_write_text(args.out / "baselines.md", "\n".join(md) + "\n")
    results_in(args.out)
    figure(PROG, args.out / "nominal_trajectories.png", lambda path: _trajectories(traces, chosen, path))
    return 0


def _trajectories(traces: dict, actuators, path) -> None:
    from matplotlib.figure import Figure

    from sandwich_jax.plotting import save_figure

    fig = Figure(figsize=(5.5 * len(actuators), 7))
    axes = fig.subplots(3, len(actuators), sharex=True, squeeze=False)
    for j, act in enumerate(actuators):
        for ctrl in CONTROLLERS:
            t, rec = traces[(act, ctrl)]
            axes[0, j].plot(t, rec["x"][:, 0], lw=0.9, label=ctrl)
            axes[1, j].plot(t, rec["s"], lw=0.7, label=ctrl)
            axes[2, j].plot(t, rec["v"], lw=0.5, label=ctrl)
        e = traces[(act, "paper")][1]["eps1"].max()
        axes[1, j].axhspan(-e, e, color="0.9", label="[-eps_max, eps_max]")
        axes[0, j].set_title(f"{act}: draw 0 under each controller", fontsize=9, loc="left")
        axes[0, j].set_ylabel("$x_1$ [rad]")
        axes[1, j].set_ylabel("s [rad/s]")
        axes[2, j].set_ylabel("v [rad/s$^2$]")
        axes[2, j].set_xlabel("t [s]")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
        axes[1, j].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


if __name__ == "__main__":
    exit_process(main())
