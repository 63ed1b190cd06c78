#!/usr/bin/env python
"""The probability of failure along a margin's knob (docs/design.md section 12): at each --values,
a PROVEN upper bound on P(some x0 in the layer fails) (the mass of the boxes of P that the layer
fixpoint did not certify in --budget seconds) and an estimate of P(p, x0 fails) with its 95%
interval (stratified sampling in the undecided boxes; subset simulation beside it, reported, where
that sees fewer than 10 failures). x0 uniform in the layer, p uniform in P; failure: |s| > eps^max
after entering.

Writes results/probability/<actuator>_<knob>/: summary.json (every result, its boxes, the seed,
the versions), report.md, probability.png (log axis from 1e-9 to 1, the margin's certified and
falsified values marked where results/margin/<actuator>_<knob>/summary.json, beside the output
folder, has them; that margin's one_scale.png is then redrawn with these rows on its right axis),
and per value bound_<value>/, the proven bound's certificate file (``experiments/check.py`` checks
it).

    python experiments/probability.py --actuator deadzone --values 1.25 1.3 1.35
    python experiments/probability.py --actuator backlash --values 1.3 --budget 600

Ctrl-C keeps every knob value already finished; the same command resumes them.
"""

from __future__ import annotations

import json
import math

from _args import (
    ACTUATORS,
    KNOBS,
    ROOT,
    Steps,
    UsageError,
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

PROG = "probability.py"


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--actuator", choices=ACTUATORS, default="deadzone")
    ap.add_argument("--knob", choices=KNOBS, default="spread", help="the margin's knob (default spread)")
    ap.add_argument("--values", type=number(float, "--values", 0), nargs="+", default=[1.3], help="knob values (default 1.3)")
    ap.add_argument("--dt", type=number(float, "--dt", 0), default=1e-3, help="control period in s (default 1e-3)")
    ap.add_argument(
        "--budget",
        type=number(float, "--budget", 0),
        nargs="+",
        default=[600.0],
        help="seconds of branch and bound per value: one for all, or one per --values (default 600)",
    )
    ap.add_argument(
        "--draws",
        type=number(int, "--draws", 1, exclusive=False),
        default=200_000,
        help="stratified draws in the undecided boxes (default 200000)",
    )
    ap.add_argument(
        "--crude", type=number(int, "--crude", 0, exclusive=False), default=20_000, help="crude draws over P for comparison (default 20000)"
    )
    ap.add_argument("--seed", type=number(int, "--seed", 0, exclusive=False), default=0, help="seed of every draw (default 0)")
    ap.add_argument("--out", type=folder("--out"), default=None, help="output folder (default results/probability/<actuator>_<knob>/)")
    args = ap.parse_args(argv)
    distinct(args.values, "--values")
    if len(args.budget) not in (1, len(args.values)):
        raise UsageError(f"--budget gives {len(args.budget)} values for {len(args.values)} --values: give one, or one per value")
    args.out = args.out or ROOT / "results" / "probability" / f"{args.actuator}_{args.knob}"
    check_writable(args.out)

    def check(sj):  # every value before the first is computed
        for v in args.values:
            sj.knobs.KNOBS[args.knob].check(v, "--values")

    return launch(PROG, args, lambda sj, writer: _run(args, sj), args.out, cluster=False, check=check)


def _margin_summary(out, actuator: str, knob: str) -> tuple:
    """The margin of the same results tree as ``out`` (``results/margin/<actuator>_<knob>/`` beside
    ``results/probability/``): its folder and its summary, or None where it has not run."""
    path = out.parent.parent / "margin" / f"{actuator}_{knob}"
    return path, json.loads((path / "summary.json").read_text()) if (path / "summary.json").exists() else None


def crossings(rows: list) -> dict:
    """The "probabilistic margins": where the estimate crosses 1e-6, 1e-4 and 1e-2 and where the
    proven bound crosses 1e-2 along the knob values, each as [last value below, first value at or
    above] (log-linear between them where both are > 0), or None where the values do not bracket it."""
    out = {}
    for key, levels in (("estimate", (1e-6, 1e-4, 1e-2)), ("upper", (1e-2,))):
        for level in levels:
            hit = None
            for a, b in zip(rows, rows[1:]):
                if a[key] < level <= b[key]:
                    x = None
                    if a[key] > 0:
                        w = (math.log(level) - math.log(a[key])) / (math.log(b[key]) - math.log(a[key]))
                        x = a["value"] + w * (b["value"] - a["value"])
                    hit = {"between": [a["value"], b["value"]], "log_linear": x}
                    break
            out[f"{key}_{level:g}"] = hit
    return out


def _report(rows: list, head: str) -> str:
    lines = [
        f"# {head}",
        "",
        "| value | proven upper | estimate | 95% interval | method | simulations | crude MC (CP95) | boxes (undecided) | fixpoints | s |",
    ]
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        undecided = sum(b["status"] != "certified" for b in r["boxes"])
        c = r.get("crude")
        crude = f"{c['failures']}/{c['n']} [{c['ci95'][0]:.3g}, {c['ci95'][1]:.3g}]" if c else "-"
        lines.append(
            f"| {r['value']:g} | {r['upper']:.3g} | {r['estimate']:.3g} | [{r['ci95'][0]:.3g}, {r['ci95'][1]:.3g}] | {r['method']} "
            f"| {r['simulations']} | {crude} | {len(r['boxes'])} ({undecided}) | {r['fixpoints']} | {r['seconds']:.0f} |"
        )
    lines += ["", *(f"- {r['summary']}" for r in rows), ""]
    for key, hit in crossings(rows).items():
        what, level = key.split("_")
        words = "the estimate of P(p, x0 fails)" if what == "estimate" else "the proven bound on P(some x0 fails)"
        where = "not bracketed by these values" if hit is None else f"between {hit['between'][0]:g} and {hit['between'][1]:g}"
        if hit and hit["log_linear"] is not None:
            where += f" (about {hit['log_linear']:.4g}, log-linear)"
        lines.append(f"- {words} crosses {level}: {where}")
    lines.append("")
    return "\n".join(lines)


def _run(args, sj) -> int:
    from sandwich_jax.plotting import figure_margin, figure_probability

    step = Steps(args, sj)  # the knob values finished and the boxes decided: Ctrl-C, then the same command resumes
    sc = sj.paper_scenario(args.actuator)
    rows = []
    for v, budget in zip(args.values, args.budget * len(args.values) if len(args.budget) == 1 else args.budget):
        print(f"{args.knob} {v:g}: branch and bound for up to {budget:g} s, then {args.draws} draws", flush=True)
        res = step(
            f"value_{v!r}",
            lambda v=v, budget=budget: sj.failure_probability(
                sc,
                v,
                knob=args.knob,
                dt=args.dt,
                budget_s=budget,
                draws=args.draws,
                crude=args.crude,
                seed=args.seed,
                progress=lambda line: print(line, flush=True),
                keep=step,  # the boxes decided before an interruption are not decided again
            ),
        )
        print(res.summary(), flush=True)
        res.save(args.out / f"bound_{v:g}")  # the proven bound's certificate file: python experiments/check.py FOLDER
        rows.append(res.to_dict())
    head = f"{args.actuator}: the probability of failure along {args.knob} (Ts = {args.dt:g} s, x0 uniform in the layer)"
    out = {"head": head, "scenario": sc.describe(), "options": step.options, "results": rows, "crossings": crossings(rows)}
    out["environment"] = sj.results.environment()
    sj.io.atomic_write_json(args.out / "summary.json", out)
    sj.io.atomic_write_text(args.out / "report.md", _report(rows, head))
    step.finished()
    results_in(args.out)
    label = sj.knobs.KNOBS[args.knob].label
    where, margin = _margin_summary(args.out, args.actuator, args.knob)
    marks = {k: margin[k] for k in ("lower", "upper") if isinstance(margin.get(k), (int, float))} if margin else {}
    figure(PROG, args.out / "probability.png", lambda path: figure_probability(rows, marks, head, label, path))
    if margin:  # the margin's one-scale figure draws these rows on its right axis: redrawn with them
        figure(PROG, where / "one_scale.png", lambda path: figure_margin(margin, path, rows))
    return 0


if __name__ == "__main__":
    exit_process(main())
