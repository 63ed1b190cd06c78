#!/usr/bin/env python
"""Certificate of the sampled Section 5 loop for EVERY parameter in the set (docs/design.md section 8).

For each actuator: sj.certify at the control period --dt (status, the certified layer [-Lam2, Lam1]
against eps^max, the certified sampling allowance Lam - eps^max, the proven reaching margins
eta_up/eta_down, cells, time) and the certified layer against the control period over --dt-sweep.
How far the uncertainty may grow is margin.py's question (sj.margin: the layer fixpoint over the
states reached from the layer, with a falsified bound beside it). Writes results/certificate/:
summary.json, cells_<actuator>.png (the measurement plane, every cell coloured by case and by
proven / undecided), lam_vs_dt.png.

    python experiments/certify.py                          # both actuators, dt = 1e-3
    python experiments/certify.py --actuator backlash --dt 2e-3 --dt-sweep

Also certifies the backlash law with the gain as printed in (4.4b) (theta = 1.1) at --dt.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

from _args import (
    ACTUATORS,
    ROOT,
    Steps,
    actuators,
    check_writable,
    exit_process,
    figure,
    folder,
    guarded,
    launch,
    number,
    parser,
    results_in,
)

PROG = "certify.py"
SWEEP_DT = (0.0, 1e-3, 2e-3, 5e-3)


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--actuator", choices=(*ACTUATORS, "both"), default="both")
    period = number(float, "--dt", 0, exclusive=False)
    ap.add_argument("--dt", type=period, default=1e-3, help="control period in s (0: the continuous-time theorem; default 1e-3)")
    ap.add_argument(
        "--dt-sweep",
        type=number(float, "--dt-sweep", 0, exclusive=False),
        nargs="*",
        default=list(SWEEP_DT),
        help="periods for the Lam-vs-dt figure (none: skip)",
    )
    cells = lambda name: number(int, name, 0)
    ap.add_argument("--max-cells", type=cells("--max-cells"), default=2_000_000, help="cell budget of the main certificate (default 2e6)")
    ap.add_argument("--sweep-cells", type=cells("--sweep-cells"), default=800_000, help="cell budget per period of the sweep (default 8e5)")
    ap.add_argument(
        "--out", type=folder("--out"), default=ROOT / "results" / "certificate", help="output folder (default results/certificate/)"
    )
    args = ap.parse_args(argv)
    check_writable(args.out)
    return launch(PROG, args, lambda sj, writer: _run(args, sj), args.out, cluster=False)


def _cells_figure(cert, actuator: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    from sandwich_jax.plotting import save_figure

    fig = Figure(figsize=(13, 5.5))
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    case_colour = {1: "tab:blue", 0: "0.75", -1: "tab:red"}

    def polys(cells, pad):
        lo, hi = cells["ylo"].copy(), cells["yhi"].copy()
        thin = (hi - lo) < pad  # the y = 0 cells are points along that channel: draw them as thin strips
        lo, hi = np.where(thin, lo - pad / 2, lo), np.where(thin, hi + pad / 2, hi)
        return [[(a, b), (c, b), (c, d), (a, d)] for a, b, c, d in zip(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])]

    groups = [(k, cert.cell_boxes.get(k)) for k in ("proven", "undecided")]
    for kind, cells in groups:
        if cells is None:
            continue
        uniq = np.unique(np.column_stack([cells["ylo"], cells["yhi"], cells["case"]]), axis=0)
        cells = {"ylo": uniq[:, :2], "yhi": uniq[:, 2:4], "case": uniq[:, 4].astype(int)}
        for case, colour in case_colour.items():
            sel = cells["case"] == case
            if sel.any():
                sub = {k: v[sel] for k, v in cells.items()}
                axes[0].add_collection(PolyCollection(polys(sub, 0.004), facecolors=colour, edgecolors="none", alpha=0.35))
        status_colour = "tab:green" if kind == "proven" else "tab:orange"
        axes[1].add_collection(PolyCollection(polys(cells, 0.004), facecolors=status_colour, edgecolors="none", alpha=0.5))
    if cert.diagnostic is not None:
        for ax in axes:
            ax.plot(*cert.diagnostic["y"], "k*", ms=14, label=f"a {cert.diagnostic['case']} lemma is false here (diagnostic)")
    for ax in axes:
        ax.autoscale()
        ax.set_xlabel("y1: measured angle (sensor dead zone (2.2)) [rad]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y2: measured angular velocity (2.2) [rad/s]")
    for case, colour in case_colour.items():
        axes[0].plot([], [], "s", color=colour, alpha=0.6, label={1: "UP: s_max < 0", 0: "ZERO", -1: "DOWN: s_min > 0"}[case])
    axes[1].plot([], [], "s", color="tab:green", label="proven")
    axes[1].plot([], [], "s", color="tab:orange", label="undecided")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].legend(loc="upper right", fontsize=8)
    axes[0].set_title("cells by case of the law (3.15)/(4.4)")
    axes[1].set_title(f"cells by status: {cert.status}, {cert.cells} evaluations")
    fig.suptitle(f"{actuator}: certificate of the sampled loop, dt = {cert.dt:g} s (docs/design.md section 8)")
    fig.tight_layout()
    save_figure(fig, path)


def _lam_figure(sweep: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from sandwich_jax.plotting import save_figure

    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.subplots()
    for (actuator, rows), marker in zip(sweep.items(), ("o", "s")):
        ok = [r for r in rows if r["status"] == "certified"]
        no = [r for r in rows if r["status"] != "certified"]
        if ok:
            ax.plot([r["dt"] * 1e3 for r in ok], [r["lam1"] for r in ok], marker + "-", label=f"{actuator}: Lam1 (certified)")
            ax.plot([r["dt"] * 1e3 for r in ok], [r["lam2"] for r in ok], marker + "--", label=f"{actuator}: Lam2 (certified)")
        if no:  # no Lam was proven there: marked on the dt axis, at no height
            ax.plot(
                [r["dt"] * 1e3 for r in no],
                [0.0] * len(no),
                marker,
                mfc="none",
                ms=10,
                clip_on=False,
                transform=ax.get_xaxis_transform(),
                label=f"{actuator}: undecided, no Lam proven (marked on the dt axis)",
            )
        eps = rows[0]["eps1_max"]
    ax.axhline(eps, color="k", lw=0.8, label="eps^max, the layer of Theorems 3/4 ((3.9)-(3.11))")
    ax.set_xlabel("control period dt [ms] (0: the continuous-time theorem)")
    ax.set_ylabel("certified bound on s after reaching [-]")
    ax.set_title("Certified layer [-Lam2, Lam1] of the sampled loop against dt")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def _run(args, sj) -> int:
    chosen = actuators(args.actuator)
    step = Steps(args, sj)  # finished certificates are kept: Ctrl-C, then the same command resumes
    out = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "processor": platform.processor()},
        "dt": args.dt,
        "cases": {},
        "sweep_dt": {},
    }
    header = f"{'actuator':9s} {'status':10s} {'Lam1':>7s} {'Lam2':>7s} {'eps^max':>7s} {'allow.':>7s} {'eta_up':>9s} {'eta_down':>9s} {'cells':>9s} {'time':>7s}"
    print(header)
    figures = []
    for act in chosen:
        sc = sj.paper_scenario(act)
        cert = step(f"certificate_{act}", lambda sc=sc: sj.certify(sc, dt=args.dt, max_cells=args.max_cells))
        proven = cert.status == "certified"  # nothing below is printed as proven otherwise
        fmt = lambda v, f="7.4f", proven=proven: f"{v:{f}}" if proven else f"{'-':>{f.split('.')[0]}}"
        print(
            f"{act:9s} {cert.status:10s} {fmt(cert.lam1)} {fmt(cert.lam2)} {cert.eps1_max:7.4f} {fmt(max(cert.allowance))} "
            f"{fmt(cert.eta_up, '9.2e')} {fmt(cert.eta_down, '9.2e')} {cert.cells:9d} {cert.seconds:6.1f}s",
            flush=True,
        )
        print(f"{act:9s} {cert.claim()}", flush=True)
        if (w := cert.witness()) is not None:
            print(f"{act:9s} witness: {w}", flush=True)
        figures.append((f"cells_{act}.png", lambda path, cert=cert, act=act: _cells_figure(cert, act, path)))
        entry = {"scenario": sc.describe(), "certificate": cert.summary(), "figure": f"cells_{act}.png"}
        out["cases"][act] = entry
        rows = []
        for dt in args.dt_sweep:
            c = (
                cert
                if dt == args.dt
                else step(f"sweep_{act}_{dt!r}", lambda sc=sc, dt=dt: sj.certify(sc, dt=dt, max_cells=args.sweep_cells))
            )
            s = c.summary()
            rows.append({k: s[k] for k in ("dt", "status", "lam1", "lam2", "eps1_max", "eta_up", "eta_down", "cells", "seconds", "reason")})
            lam = f"Lam1={s['lam1']:.4g} Lam2={s['lam2']:.4g}" if c.status == "certified" else f"({c.reason})"
            print(f"{act:9s} dt={dt:<8g} {c.status:10s} {lam} cells={c.cells} {c.seconds:.1f}s", flush=True)
        out["sweep_dt"][act] = rows
    if "backlash" in chosen:  # the gain as printed in (4.4b), with the paper's theta = 1.1
        sc = sj.paper_scenario("backlash", gain="as_printed")
        cert = step("printed_gain_backlash", lambda sc=sc: sj.certify(sc, dt=args.dt, max_cells=args.max_cells))
        out["printed_gain_backlash"] = cert.summary()
        print(f"backlash, gain as printed (4.4b): {cert.claim()}", flush=True)
        if (w := cert.witness()) is not None:
            print(f"backlash, gain as printed (4.4b): witness: {w}", flush=True)
    if step.resumed:
        out["resumed_steps"] = step.resumed
        print(f"{step.resumed} finished step(s) resumed from {step.dir}", flush=True)
    sj.io.atomic_write_json(args.out / "summary.json", out)
    step.finished()
    results_in(args.out)
    if args.dt_sweep:
        figures.append(("lam_vs_dt.png", lambda path: _lam_figure(out["sweep_dt"], path)))
    for name, draw in figures:
        figure(PROG, args.out / name, draw)
    return 0


if __name__ == "__main__":
    exit_process(main())
