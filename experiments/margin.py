#!/usr/bin/env python
"""Robustness margin of the Section 5 design on one scale (docs/design.md section 11).

For one actuator and one knob (the parameter spread, the control period dt, or theta1 = theta2):
the largest value CERTIFIED (sj.certify_layer / sj.certify), the smallest FALSIFIED (a closed-loop
trajectory from X0 that leaves the band after entering the layer, replayed in float64), the gap
between them, the Monte Carlo violation probability along the knob, and (knob spread) the same
for each uncertain parameter alone. Writes results/margin/<actuator>_<knob>/: summary.json,
report.md, one_scale.png and, for a layer certificate, its file certificate.json and
certificate.npz (check it with python experiments/check.py FOLDER).

    python experiments/margin.py --actuator backlash --knob spread
    python experiments/margin.py --actuator backlash --knob spread --boxes 1   # no branch and bound over P
    python experiments/margin.py --actuator deadzone --knob dt --no-sensitivity
"""

from __future__ import annotations

import json
import time

from _args import (
    ACTUATORS,
    KNOBS,
    ROOT,
    Steps,
    check_writable,
    exit_process,
    figure,
    folder,
    guarded,
    launch,
    number,
    parser,
    results_in,
    shown,
)

PROG = "margin.py"


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--actuator", choices=ACTUATORS, default="backlash")
    ap.add_argument("--knob", choices=KNOBS, default="spread")
    ap.add_argument("--x0-set", choices=("layer", "paper"), default="layer", help="X0: anywhere in the layer (default) or the paper's x(0)")
    ap.add_argument(
        "--dt", type=number(float, "--dt", 0), default=1e-3, help="control period in s (default 1e-3; the knob's start when --knob dt)"
    )
    ap.add_argument(
        "--tol", type=number(float, "--tol", 0, below=1), default=0.01, help="relative width of the bisection brackets (default 0.01)"
    )
    ap.add_argument(
        "--budget", type=number(int, "--budget", 128, exclusive=False), default=4096, help="simulations per falsification (default 4096)"
    )
    ap.add_argument(
        "--seed",
        type=number(int, "--seed", 0, exclusive=False, below=2**32),
        default=0,
        help="random seed of the falsification and the Monte Carlo (default 0)",
    )
    ap.add_argument("--no-sensitivity", action="store_true", help="skip the per-parameter margins")
    count = number(int, "--boxes", 1, exclusive=False)
    ap.add_argument(
        "--boxes",
        type=lambda text: "auto" if text == "auto" else count(text),
        default="auto",
        help="first certify the knob value where the gap is --gap-goal by a branch and bound over the parameter box, "
        "of at most this many layer fixpoints; where it holds, the search stops there (default auto: at most 64; "
        "1: none, the bisection from the design value; a fixpoint takes up to about 1.5 minutes)",
    )
    ap.add_argument(
        "--gap-goal",
        type=number(float, "--gap-goal", 0.001, below=1),
        default=0.05,
        help="the gap (upper - lower) / upper that --boxes tries first (default 0.05)",
    )
    ap.add_argument("--out", type=folder("--out"), help="output folder (default results/margin/<actuator>_<knob>/)")
    args = ap.parse_args(argv)
    args.out = args.out or ROOT / "results" / "margin" / f"{args.actuator}_{args.knob}"
    check_writable(args.out)

    def check(sj):  # the design value, where the search starts, is a knob value (for the dt knob, --dt)
        kn = sj.knobs.KNOBS[args.knob]
        kn.check(kn.start(sj.paper_scenario(args.actuator), args.dt), "--dt" if args.knob == "dt" else None)

    return launch(PROG, args, lambda sj, writer: _run(args, sj), args.out, cluster=False, check=check)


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
    lines += [
        "## Monte Carlo along the knob",
        "",
        f"Uniform draws of p in P(k) and x0 in X0. *Leave the band*: the draws whose s leaves [-{summary['band']:.4g}, "
        f"{summary['band']:.4g}] after entering the layer (the property above, the one certified); *CP95*: the Clopper-Pearson "
        "95% upper bound on that probability. *Per-run criterion*: the Monte Carlo's own count (montecarlo.py's "
        "violations), |s| beyond the largest eps1, eps2 of that run's measurements, a narrower bound than the band: "
        "it is not what the certificate proves, so it may be nonzero below the certified value.",
        "",
        "| k | draws | leave the band | CP95 | per-run criterion |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['knob_value']:.4g} | {r['n']} | {r['violations']} | {r['cp95']:.3g} | {r['per_run_violations']} |"
        for r in summary["probability"]
    ]
    cert = summary["lower_certificate"]
    if cert:
        lines += [
            "",
            f"Certificate at the lower bound: {cert['status']}, Lam = ({cert['lam1']:.4g}, {cert['lam2']:.4g}), {cert['cells']} enclosures, "
            + (f"a branch and bound over P of {cert['boxes']} fixpoints, " if cert.get("boxes", 1) > 1 else "")
            + f"{cert['seconds']:.1f} s.",
        ]
    return "\n".join(lines) + "\n"


def _run(args, sj) -> int:
    from sandwich_jax.plotting import figure_margin

    t0 = time.perf_counter()
    progress = lambda line: print(f"[{time.perf_counter() - t0:6.0f} s] {line}", flush=True)
    step = Steps(args, sj)  # every finished step of the search is kept: Ctrl-C, then the same command resumes
    settings = sj.MarginSettings(
        seed=args.seed,
        budget=args.budget,
        sensitivity=not args.no_sensitivity,
        boxes=args.boxes,
        gap_goal=args.gap_goal,
        check_process=True,  # with --boxes, the consistency check on the other core (this script has the __main__ guard)
    )
    m = sj.margin(
        sj.paper_scenario(args.actuator),
        knob=args.knob,
        dt=args.dt,
        x0_set=args.x0_set,
        tol=args.tol,
        settings=settings,
        progress=progress,
        keep=step,
    )
    summary = {**m.summary(), "actuator": args.actuator, "environment": sj.results.environment()}
    if step.resumed:
        summary["resumed_steps"] = step.resumed
        print(f"{step.resumed} finished step(s) resumed from {shown(step.dir)}", flush=True)
    if m.certificate is not None and m.certificate.inputs:  # the layer certificate's file, for experiments/check.py
        m.certificate.save(args.out)
        summary["certificate_file"] = "certificate.json"
    sj.io.atomic_write_json(args.out / "summary.json", summary)
    sj.io.atomic_write_text(args.out / "report.md", _report_md(summary, args.actuator))
    step.finished()
    results_in(args.out)
    prob = args.out.parent.parent / "probability" / f"{args.actuator}_{args.knob}" / "summary.json"  # probability.py's in this results tree
    rows = json.loads(prob.read_text())["results"] if prob.exists() else None
    figure(PROG, args.out / "one_scale.png", lambda path: figure_margin(summary, path, rows))
    print(m.headline())
    print(f"results in {shown(args.out)}")
    return 0


if __name__ == "__main__":
    exit_process(main())
