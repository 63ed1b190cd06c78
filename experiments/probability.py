#!/usr/bin/env python
"""The probability of failure along a margin's knob (docs/design.md section 12): at each --values,
a PROVEN upper bound on P(some x0 in the layer fails) (the mass of the boxes of P that the layer
fixpoint did not certify in --budget seconds) and an estimate of P(p, x0 fails) with its 95%
interval (stratified sampling in the undecided boxes, subset simulation where that sees fewer than
10 failures). x0 uniform in the layer, p uniform in P; failure: |s| > eps^max after entering.

Writes results/probability/<actuator>_<knob>/: summary.json (every result, its boxes, the seed,
the versions), report.md, probability.png (log axis from 1e-9 to 1, the margin's certified and
falsified values marked where results/margin/<actuator>_<knob>/summary.json has them).

    python experiments/probability.py --actuator deadzone --values 1.25 1.3 1.35
    python experiments/probability.py --actuator backlash --values 1.3 --budget 600

Ctrl-C keeps every knob value already finished; the same command resumes them.
"""

from __future__ import annotations

import json
from pathlib import Path

from _args import ACTUATORS, KNOBS, ROOT, Steps, check_writable, exit_process, figure, folder, guarded, launch, number, parser, results_in

PROG = "probability.py"
_steps: list = []


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv), interrupted=lambda: _steps[-1].interrupted(PROG) if _steps else None)


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--actuator", choices=ACTUATORS, default="deadzone")
    ap.add_argument("--knob", choices=KNOBS, default="spread", help="the margin's knob (default spread)")
    ap.add_argument("--values", type=number(float, "--values", 0), nargs="+", default=[1.3], help="knob values (default 1.3)")
    ap.add_argument("--dt", type=number(float, "--dt", 0), default=1e-3, help="control period in s (default 1e-3)")
    ap.add_argument(
        "--budget", type=number(float, "--budget", 0), default=600.0, help="seconds of branch and bound per value (default 600)"
    )
    ap.add_argument("--draws", type=number(int, "--draws", 1, exclusive=False), default=20_000, help="stratified draws (default 20000)")
    ap.add_argument("--seed", type=number(int, "--seed", 0, exclusive=False), default=0, help="seed of every draw (default 0)")
    ap.add_argument("--out", type=folder("--out"), default=None, help="output folder (default results/probability/<actuator>_<knob>/)")
    args = ap.parse_args(argv)
    args.out = args.out or ROOT / "results" / "probability" / f"{args.actuator}_{args.knob}"
    check_writable(args.out)
    return launch(PROG, args, lambda sj, writer: _run(args, sj), args.out, cluster=False)


def _margin_marks(actuator: str, knob: str) -> dict:
    """The committed margin's certified and falsified values, where there are any."""
    path = ROOT / "results" / "margin" / f"{actuator}_{knob}" / "summary.json"
    if not path.exists():
        return {}
    s = json.loads(path.read_text())
    return {k: s[k] for k in ("lower", "upper") if isinstance(s.get(k), (int, float))}


def _figure(rows: list, marks: dict, title: str, label: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from sandwich_jax.plotting import save_figure

    floor = 1e-9  # a zero is drawn on the axis' floor
    at = lambda v: max(v, floor)
    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.subplots()
    k = [r["value"] for r in rows]
    ax.plot(k, [at(r["upper"]) for r in rows], "v-", color="tab:red", label="proven upper bound on P(some x0 in X0 fails)")
    est = [at(r["estimate"]) for r in rows]
    err = [[e - at(r["ci95"][0]) for e, r in zip(est, rows)], [at(r["ci95"][1]) - e for e, r in zip(est, rows)]]
    ax.errorbar(k, est, yerr=err, fmt="o", color="tab:blue", capsize=3, label="estimate of P(p, x0 fails), 95% interval (0: drawn at 1e-9)")
    for name, colour in (("lower", "tab:green"), ("upper", "k")):
        if name in marks:
            words = "certified (margin's lower)" if name == "lower" else "falsified (margin's upper)"
            ax.axvline(marks[name], color=colour, ls="--", lw=0.9, label=f"{words}: {marks[name]:.4g}")
    ax.set_yscale("log")
    ax.set_ylim(floor, 1.5)
    ax.set_xlabel(label)
    ax.set_ylabel("probability of leaving the band |s| <= eps^max [-]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)


def _report(rows: list, head: str) -> str:
    lines = [
        f"# {head}",
        "",
        "| value | proven upper | estimate | 95% interval | method | simulations | boxes (undecided) | fixpoints | s |",
    ]
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        undecided = sum(b["status"] != "certified" for b in r["boxes"])
        lines.append(
            f"| {r['value']:g} | {r['upper']:.3g} | {r['estimate']:.3g} | [{r['ci95'][0]:.3g}, {r['ci95'][1]:.3g}] | {r['method']} "
            f"| {r['simulations']} | {len(r['boxes'])} ({undecided}) | {r['fixpoints']} | {r['seconds']:.0f} |"
        )
    lines += ["", *(f"- {r['summary']}" for r in rows), ""]
    return "\n".join(lines)


def _run(args, sj) -> int:
    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    step = Steps(args.out, options, sj)
    _steps.append(step)
    sc = sj.paper_scenario(args.actuator)
    rows = []
    for v in args.values:
        print(f"{args.knob} {v:g}: branch and bound for up to {args.budget:g} s, then {args.draws} draws", flush=True)
        state, keep = step.part(f"value_{v!r}")  # the boxes decided before an interruption
        if state is not None:
            print(f"resuming {len(state['tiles'])} boxes of P decided in {state['spent']['seconds']:.0f} s", flush=True)
        res = step(
            f"value_{v!r}",
            lambda v=v, state=state, keep=keep: sj.failure_probability(
                sc,
                v,
                knob=args.knob,
                dt=args.dt,
                budget_s=args.budget,
                draws=args.draws,
                seed=args.seed,
                progress=lambda line: print(line, flush=True),
                keep=keep,
                resume=state,
            ),
        )
        print(res.summary(), flush=True)
        rows.append(res.to_dict())
    head = f"{args.actuator}: the probability of failure along {args.knob} (Ts = {args.dt:g} s, x0 uniform in the layer)"
    out = {"head": head, "scenario": sc.describe(), "options": options, "results": rows, "environment": sj.results.environment()}
    sj.io.atomic_write_json(args.out / "summary.json", out)
    sj.io.atomic_write_text(args.out / "report.md", _report(rows, head))
    step.finished()
    results_in(args.out)
    label = sj.knobs.KNOBS[args.knob].label
    figure(PROG, args.out / "probability.png", lambda path: _figure(rows, _margin_marks(args.actuator, args.knob), head, label, path))
    return 0


if __name__ == "__main__":
    exit_process(main())
