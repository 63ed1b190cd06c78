"""Write a Monte Carlo report to a folder: summary.json, draws.npz, report.md (atomically)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._io import atomic_savez, atomic_write_json, atomic_write_text
from ._report import Report


def _fmt(x, digits=4):
    return "n/a" if x is None else f"{x:.{digits}g}"


def render_markdown(report: Report, summary: dict, figures: list[str]) -> str:
    """A readable report of one run: what was run, what held, what broke, and the worst draws."""
    c, s, sc = summary["counts"], summary["settings"], summary["scenario"]
    theorem = "Theorem 4 (backlash actuator)" if sc["actuator"] == "backlash" else "Theorem 3 (dead-zone actuator)"
    wr = summary["width_ratio"]
    lines = [
        f"# {sc['name']}: {theorem}",
        "",
        f"Plant `{sc['plant']}`, controller `{sc['controller']}`, gain `{sc['gain']}`, theta rule `{sc['theta_rule']}`, "
        f"theta = {sc['theta']}, eta = {sc['eta']}, c = {sc['c']}, x0 = {sc['x0']}.",
        f"{s['n']} draws ({s['sampling']}, spread {s['spread']}), seed {s['seed']}, t_final {s['t_final']} s, "
        f"dt {s['dt']} s, {s['substeps']} RK4 substep(s), {s['dtype']}.",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| draws that reached the layer | {c['reached']} of {c['draws']} |",
        f"| draws whose width exceeded eps1/eps2 (violations) | {c['violated']} (upper {c['violated_upper']}, lower {c['violated_lower']}) |",
        f"| violations beyond the sampling allowance | {c['violated_beyond_sampling_allowance']} |",
        f"| 95% upper bound on the violation probability (Clopper-Pearson) | {_fmt(summary['violation_probability_upper95'], 3)} |",
        f"| draws that entered the forbidden region / samples | {c['forbidden_draws']} / {c['forbidden_steps']} |",
        f"| failed draws (NaN, inf, divergence) | {c['nonfinite']} |",
        f"| draws with a limit cycle at the end of the run | {c['limit_cycles']} |",
        f"| 95% upper bound on the probability of any failure | {_fmt(summary['failure_probability_upper95'], 3)} |",
        f"| width/eps: median, 99%, max | {_fmt(wr.get('q50'))}, {_fmt(wr.get('q99'))}, {_fmt(wr.get('max'))} |",
        f"| largest eps1_max | {_fmt(summary['eps1_max'].get('max'))} |",
        f"| sampling allowance max &#124;s_k - s_(k-1)&#124;: median, max | {_fmt(summary['sampling_allowance_ds_max'].get('q50'))}, {_fmt(summary['sampling_allowance_ds_max'].get('max'))} |",
        f"| reaching time [s]: median, max | {_fmt(summary['t_reach_s'].get('q50'))}, {_fmt(summary['t_reach_s'].get('max'))} |",
        f"| share of samples with v != 0: median | {_fmt(summary['active_fraction'].get('q50'))} |",
        "",
        "width/eps is max(width_upper/eps1_max, width_lower/eps2_max) per draw: the theorems claim it stays <= 1.",
        "",
        "## Worst draws",
        "",
        "| draw | width/eps | width_upper | width_lower | eps1_max | sampling allowance | true parameters |",
        "|---|---|---|---|---|---|---|",
    ]
    for w in summary["worst"]:
        params = ", ".join(f"{k}={v:.4g}" for k, v in w["params"].items())
        lines.append(
            f"| {w['draw']} | {w['width_ratio']:.4f} | {w['width_upper']:.4g} | {w['width_lower']:.4g} | {w['eps1_max']:.4g} | {w['ds_max']:.3g} | {params} |"
        )
    lines += ["", "Reproduce one draw alone: `sj.replay(report, draw)`, or rerun with the same seed and settings.", ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{name}]({name})" for name in figures] + [""]
    t = summary["timing"]
    lines += [
        "## Run",
        "",
        f"{summary['environment']['device_count']} device(s), compile {_fmt(t.get('compile_s'), 3)} s, simulate "
        f"{_fmt(t.get('simulate_s'), 3)} s ({_fmt(t.get('draw_steps_per_s'), 3)} draw-steps/s), jax {summary['environment']['jax']}.",
        "",
    ]
    return "\n".join(lines)


def write_results(report: Report, folder, figures: list[str] = ()) -> dict:
    """summary.json, draws.npz and report.md. draws.npz holds the per-draw results (float32) and
    the true parameters in the run's own dtype, so that any draw can be replayed exactly."""
    folder = Path(folder)
    summary = report.summary()
    draws = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in report.arrays().items()}
    draws.update({f"param_{k}": v for k, v in report.params.items()})
    return {
        "summary": atomic_write_json(folder / "summary.json", summary),
        "draws": atomic_savez(folder / "draws.npz", draws),
        "report": atomic_write_text(folder / "report.md", render_markdown(report, summary, list(figures))),
    }
