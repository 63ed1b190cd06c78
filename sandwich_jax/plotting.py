"""Figures of a Monte Carlo report (matplotlib; the core never imports this module).

States are labelled with the plant's ``state_names`` and ``state_units``; s = c.x carries the unit
of x_n, v and u the plant's ``input_unit``. Traced draws that diverged (NaN, inf or |x| > 1e6)
are not drawn, and every figure says how many were left out, so a diverging run still gets all
of its figures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ._controllers import law_title
from ._io import atomic_write_with
from ._margin import outward
from ._report import Report
from .knobs import knob_of
from .results import diverged_note, drawable


def _subplots(*grid, figsize, **kw):
    """A figure not registered with pyplot (no backend chosen, nothing global), and its axes."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **kw)


def _margins(fig, rows: int = 1, *, top: float, left: float = 0.8, right: float = 0.2, bottom: float = 0.6, gap: float = 0.0):
    """Margins in inches around a column of ``rows`` axes, ``gap`` between them: a fixed layout
    for the figures of every Monte Carlo run (tight_layout measures every tick label in an extra
    drawing pass, 40% of the figures' time; the labels of these figures are short)."""
    w, h = fig.get_size_inches()
    height = (h - top - bottom - (rows - 1) * gap) / rows
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h, hspace=gap / height)


NOMINAL_COLOR = "black"
WORST_COLOR = "tab:red"
RANDOM_COLORS = ("tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def _unit(unit: str) -> str:
    return f" [{unit}]" if unit else ""


def is_paper_run(report: Report) -> bool:
    """The Section 5 scenario, whose figures are the paper's Figs. 4-6."""
    from ._scenario import is_paper_scenario

    return is_paper_scenario(report.scenario)


def _title(report: Report) -> str:
    s = report.settings
    return (
        f"{report.scenario.name}: {report.n} draws, rho={next(iter(report.scenario.uncertain_params().values())).rho:g}, "
        f"spread={s.spread:g}, {s.sampling}, dt={s.config.dt:g} s"
    )


def _note(fig, report: Report) -> None:
    if note := diverged_note(report):
        fig.text(0.01, 0.005, note, color=WORST_COLOR, fontsize=8, ha="left", va="bottom")


def _trace_style(kind: str, j: int):
    if kind == "nominal":
        return dict(color=NOMINAL_COLOR, lw=1.4, zorder=5)
    if kind == "worst":
        return dict(color=WORST_COLOR, lw=1.0, zorder=4, alpha=0.9)
    return dict(color=RANDOM_COLORS[j % len(RANDOM_COLORS)], lw=0.8, alpha=0.7, zorder=3)


def _band(ax, t, band, idx=None, label="Monte Carlo"):
    pick = (lambda a: a[:, idx]) if idx is not None else (lambda a: a)
    ax.fill_between(t, pick(band["min"]), pick(band["max"]), color="tab:blue", alpha=0.15, lw=0, label=f"{label} min-max")
    ax.fill_between(t, pick(band["q05"]), pick(band["q95"]), color="tab:blue", alpha=0.35, lw=0, label=f"{label} 5-95%")


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=9, color=WORST_COLOR)


def figure_paper(report: Report, path) -> Path:
    """x1, x2 and v against time for the nominal draw, inside the envelope (Figs. 4, 5, 6 of the
    paper on its own scenario)."""
    tr, env, plant = report.traces, report.envelope, report.scenario.plant
    n = report.scenario.order
    paper = is_paper_run(report)
    panels = [("x", i, plant.state_label(i), f"Fig. {4 + i}" if paper and i < 2 else "") for i in range(min(n, 2))]
    panels.append(("v", None, f"v{_unit(plant.input_unit)}", "Fig. 6" if paper else ""))
    nominal_ok = bool(drawable(report)[0])
    fig, axes = _subplots(len(panels), 1, figsize=(8, 2.6 * len(panels)), sharex=True)
    for ax, (name, idx, ylabel, paper_fig) in zip(axes, panels):
        if env is not None:
            _band(ax, env.t, env.bands[name], idx)
        if nominal_ok:
            nominal = tr.signals[name][0] if idx is None else tr.signals[name][0][:, idx]
            ax.plot(tr.t, nominal, color=NOMINAL_COLOR, lw=1.0, label="nominal draw")
        if env is None and not nominal_ok:
            _empty(ax, "every draw diverged: nothing to draw")
        ax.set_ylabel(ylabel)
        what = ylabel.split(" [")[0] + (" (controller output, actuator input)" if name == "v" else "")
        ax.set_title(f"{paper_fig}: {what} against time" if paper_fig else f"{what} against time", fontsize=10, loc="left")
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{law_title(report.scenario.controller)}, {_title(report)}", fontsize=10)
    _margins(fig, len(panels), top=0.7, gap=0.4)
    _note(fig, report)
    return save_figure(fig, path)


def figure_sliding_band(report: Report, path, max_panels: int = 4) -> Path:
    """s(t) against its band [-eps2(t), eps1(t)] (3.9)-(3.11) for the nominal, worst and random
    draws that stayed finite."""
    tr = report.traces
    ok = drawable(report)
    finite = [j for j in range(len(tr.kinds)) if ok[j]]
    order = [j for j in finite if tr.kinds[j] == "nominal"] + [j for j in finite if tr.kinds[j] == "worst"][:1]
    order += [j for j in finite if tr.kinds[j] == "random"][: max(0, max_panels - len(order))]
    s_unit = _unit(report.scenario.plant.state_units[-1])
    fig, axes = _subplots(max(1, len(order)), 1, figsize=(8, 2.4 * max(1, len(order))), sharex=True, squeeze=False)
    for ax, j in zip(axes[:, 0], order):
        s, e1, e2 = tr.signals["s"][j], tr.signals["eps1"][j], tr.signals["eps2"][j]
        ax.fill_between(tr.t, -e2, e1, step="post", color="0.85", lw=0, label=r"band $[-\epsilon_2(t), \epsilon_1(t)]$ of Lemma 2")
        e1m, e2m = tr.per_draw["eps1_max"][j], tr.per_draw["eps2_max"][j]
        ax.axhline(e1m, color="0.4", ls="--", lw=0.8, label=r"$\epsilon_1^{max}$, $-\epsilon_2^{max}$")
        ax.axhline(-e2m, color="0.4", ls="--", lw=0.8)
        ax.plot(tr.t, s, lw=0.8, **{k: v for k, v in _trace_style(tr.kinds[j], j).items() if k != "lw"})
        ratio = max(tr.per_draw["width_upper"][j] / e1m, tr.per_draw["width_lower"][j] / e2m)
        ax.set_title(f"{tr.labels[j]}: width/eps = {ratio:.3f}", fontsize=9, loc="left")
        ax.set_ylabel(f"s{s_unit}")
        ax.grid(alpha=0.3)
    if order:
        axes[0, 0].legend(loc="upper right", fontsize=8)
    else:
        _empty(axes[0, 0], "every traced draw diverged: nothing to draw")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(
        f"Sliding variable s = c.x (2.5) against the layer (3.9)-(3.11); the band is wide while a sensor reads 0\n{_title(report)}",
        fontsize=9,
    )
    _margins(fig, max(1, len(order)), top=0.6, gap=0.35)
    _note(fig, report)
    return save_figure(fig, path)


def figure_width_histogram(report: Report, path) -> Path:
    """Histogram over all draws of the boundary-layer width relative to eps (1 = the paper's bound)."""
    ratio = report.width_ratio[np.isfinite(report.width_ratio)]
    fig, ax = _subplots(figsize=(7, 3.6))
    hi = max(1.1, float(ratio.max(initial=1.0)) * 1.05)
    ax.hist(ratio, bins=np.linspace(0, hi, 80), color="tab:blue", alpha=0.8)
    ax.axvline(1.0, color="tab:red", lw=1.5, label="bound: width = eps (Theorems 3, 4)")
    if ratio.size:
        ax.set_yscale("log")
        ax.set_ylim(bottom=0.8)
        ax.axvline(ratio.max(), color="0.3", ls=":", lw=1, label=f"largest: {ratio.max():.3f}")
    else:
        _empty(ax, "no draw reached the layer and stayed finite: no width to show")
    ax.set_xlabel(r"max$(w_{up}/\epsilon_1^{max},\ w_{low}/\epsilon_2^{max})$ per draw")
    ax.set_ylabel("draws")
    counts = report.counts()
    ax.set_title(
        f"{_title(report)}\nviolations: {counts['violated']} of {ratio.size} finite reached draws; not reached {counts['not_reached']}; "
        f"diverged {counts['nonfinite']} of {report.n}",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _margins(fig, top=0.5, bottom=0.6)
    return save_figure(fig, path)


def figure_phase_portrait(report: Report, path) -> Path:
    """(x1, x2) of the finite traced draws with the sliding line s = 0, the layer and the sensor
    dead zones."""
    tr, sc = report.traces, report.scenario
    ok = drawable(report)
    fig, ax = _subplots(figsize=(6.5, 5))
    x_all = tr.signals["x"][ok]
    lim1 = float(np.abs(x_all[..., 0]).max()) * 1.1 if x_all.size else max(2 * abs(sc.x0[0]), 1e-3)  # nothing drawn: around x0
    lim2 = max(float(np.abs(x_all[..., 1]).max(initial=0.0)) * 1.3, 1e-3)
    c1, c2 = sc.c[0], sc.c[1]
    eps = float(np.max(report.eps1_max, where=np.isfinite(report.eps1_max), initial=0.0))
    lim2 = max(lim2, 1.15 * (eps + c1 * lim1) / c2)
    bl, br = np.asarray(sc.sensors.b_l.hi), np.asarray(sc.sensors.b_r.hi)
    ax.axhspan(-bl[1], br[1], color="0.92", label="sensor dead zones (largest)")
    ax.axvspan(-bl[0], br[0], color="0.92")
    x1 = np.linspace(-lim1, lim1, 3)
    ax.plot(x1, -c1 / c2 * x1, color="0.3", lw=1, label="s = 0")
    ax.plot(x1, (eps - c1 * x1) / c2, color="0.3", lw=0.8, ls="--", label=r"$s = \pm\epsilon^{max}$")
    ax.plot(x1, (-eps - c1 * x1) / c2, color="0.3", lw=0.8, ls="--")
    shown = 0
    for j, (lab, kind) in enumerate(zip(tr.labels, tr.kinds)):
        if ok[j]:
            x = tr.signals["x"][j]
            ax.plot(x[:, 0], x[:, 1], label=lab if shown < 6 else None, **_trace_style(kind, j))
            shown += 1
    if not shown:
        _empty(ax, "every traced draw diverged: no trajectory to draw")
    ax.plot([sc.x0[0]], [sc.x0[1]], "ko", ms=4)
    ax.set_xlim(-lim1, lim1)
    ax.set_ylim(-lim2, lim2)
    ax.set_xlabel(sc.plant.state_label(0))
    ax.set_ylabel(sc.plant.state_label(1))
    ax.set_title(f"Phase portrait; {_title(report)}", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)
    _margins(fig, top=0.35, bottom=0.65)
    _note(fig, report)
    return save_figure(fig, path)


def figures_for(report: Report) -> dict:
    """{file name: figure function} of every figure the report has data for. The nominal figure is
    named after the paper's Figs. 4-6 only on the paper's scenario; the phase portrait needs a
    second state; the traced figures need traces."""
    traced = report.traces is not None
    names = {"fig_4_5_6_nominal_envelope.png" if is_paper_run(report) else "nominal_envelope.png": figure_paper} if traced else {}
    if traced:
        names["sliding_band.png"] = figure_sliding_band
    names["width_ratio_histogram.png"] = figure_width_histogram
    if traced and report.scenario.order >= 2:
        names["phase_portrait.png"] = figure_phase_portrait
    return names


def save_figures(report: Report, folder) -> list[Path]:
    """Every figure the report has data for, as PNG files in ``folder`` (written atomically)."""
    if not isinstance(report, Report):
        raise ValueError(f"report=<{type(report).__name__}> is invalid: give the sj.Report of sj.run_montecarlo")
    return [fn(report, Path(folder) / name) for name, fn in figures_for(report).items()]


def save_figure(fig, path) -> Path:
    """``fig`` (a matplotlib Figure) as a PNG file, written atomically."""
    return atomic_write_with(path, lambda f: fig.savefig(f, dpi=110, format="png"))


def figure_search(result, trace: dict, t: np.ndarray, path, title: str) -> Path:
    """Worst-case search: best value against simulations (search vs uniform draws), and s(t) of
    the worst draw found against its band."""
    fig, (ax1, ax2) = _subplots(1, 2, figsize=(11, 3.8))
    h, r = np.array(result.history), np.array(result.random_history)
    ax1.step(h[:, 0], h[:, 1], where="post", color=WORST_COLOR, label="CMA-ES search")
    ax1.step(r[:, 0], r[:, 1], where="post", color="tab:blue", label="uniform random draws")
    if result.objective == "width":
        ax1.axhline(1.0, color="0.3", ls="--", lw=1, label="bound (Theorems 3, 4)")
    ax1.set_xlabel("simulations")
    ax1.set_ylabel("width/eps" if result.objective == "width" else "reaching time [s]")
    ax1.set_title("best found so far", fontsize=9, loc="left")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    s, e1, e2 = trace["s"][0], trace["eps1"][0], trace["eps2"][0]
    ax2.fill_between(t, -e2, e1, step="post", color="0.85", lw=0, label=r"band $[-\epsilon_2(t), \epsilon_1(t)]$")
    ax2.plot(t, s, color=WORST_COLOR, lw=0.8, label="s of the worst draw found")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("s [rad/s]")
    ax2.set_title(f"worst draw: {result.best_value:.3f}", fontsize=9, loc="left")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


SWEEP_LABELS = {
    "spread": "spread: true deviation / design deviation",
    "rho": "design uncertainty rho (controller redesigned)",
    "dt": "control period dt [s]",
}
ACTUATOR_COLORS = {"backlash": "tab:blue", "deadzone": "tab:orange"}


def figure_sweep(rows: list, what: str, path, note: str = "") -> Path:
    """Violation probability (Clopper-Pearson 95%) and width/eps quantiles against one setting."""
    fig, (ax1, ax2) = _subplots(2, 1, figsize=(7.5, 6.2), sharex=True)
    for act in dict.fromkeys(r["actuator"] for r in rows):
        sel = [r for r in rows if r["actuator"] == act]
        x = np.array([r["value"] for r in sel])
        p = np.array([r["p_violation"] for r in sel])
        lo = np.array([r["p_violation_lo95"] for r in sel])
        hi = np.array([r["p_violation_hi95"] for r in sel])
        col = ACTUATOR_COLORS.get(act, "k")
        ax1.errorbar(x, p, yerr=[p - lo, hi - p], fmt="o-", color=col, ms=4, capsize=3, label=f"{act} (n = {sel[0]['n']} per point)")
        q = lambda key, sel=sel: np.array([np.nan if r[key] is None else r[key] for r in sel], float)
        ax2.plot(x, q("width_ratio_q50"), "o-", color=col, ms=3, label=f"{act}: median")
        ax2.plot(x, q("width_ratio_q90"), "s--", color=col, ms=3, lw=0.9, label=f"{act}: 90%")
        ax2.plot(x, q("width_ratio_max"), "^:", color=col, ms=3, lw=0.9, label=f"{act}: max")
        if what == "dt":
            ax2.plot(x, q("allowance_over_eps_q50"), "x-.", color=col, ms=4, lw=0.8, label=f"{act}: sampling allowance / eps (median)")
    ax2.axhline(1.0, color="tab:red", lw=1.2, label="bound: width = eps")
    ax1.set_ylabel("P(violation), 95% CP interval")
    ax1.set_ylim(-0.02, 1.02)
    ax2.set_ylabel("width/eps over the draws")
    ax2.set_xlabel(SWEEP_LABELS[what])
    if what == "dt":
        ax2.set_xscale("log")
    ax2.set_yscale("log")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"Sweep over {what}; Section 5 scenario{note}", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


PROBABILITY_FLOOR = 1e-9  # the log axis of the probabilities starts here; a zero is drawn on it


def _probability_points(ax, rows: list, words: str = "", crude: bool = True) -> None:
    """``sj.failure_probability`` results (``to_dict``) along a knob on a log axis from
    PROBABILITY_FLOOR to 1: the proven bound, the estimate with its 95% interval and, with
    ``crude``, the crude Monte Carlo points with their Clopper-Pearson 95% interval."""
    at = lambda v: max(v, PROBABILITY_FLOOR)

    def bars(k, mid, ci, **kw):
        mid = [at(m) for m in mid]
        ax.errorbar(k, mid, yerr=[[m - at(a) for m, (a, _) in zip(mid, ci)], [at(b) - m for m, (_, b) in zip(mid, ci)]], capsize=3, **kw)

    k = [r["value"] for r in rows]
    ax.plot(k, [at(r["upper"]) for r in rows], "v-", color="tab:red", label=f"proven upper bound on P(some x0 in X0 fails){words}")
    bars(
        k,
        [r["estimate"] for r in rows],
        [r["ci95"] for r in rows],
        fmt="o",
        color="tab:blue",
        label=f"estimate of P(p, x0 fails), 95% interval{words} (0: drawn at {PROBABILITY_FLOOR:g})",
    )
    seen = [r for r in rows if crude and r.get("crude")]
    if seen:
        n = seen[0]["crude"]["n"]
        bars(
            [r["value"] for r in seen],
            [r["crude"]["fraction"] for r in seen],
            [r["crude"]["ci95"] for r in seen],
            fmt="s",
            mfc="none",
            color="0.4",
            label=f"crude Monte Carlo, {n} draws over P, CP95{words}",
        )
    ax.set_yscale("log")
    ax.set_ylim(PROBABILITY_FLOOR, 1.5)


def figure_probability(rows: list, marks: dict, title: str, label: str, path) -> Path:
    """The probability of failure along a knob (docs/design.md section 12): the proven bound, the
    estimate and the crude points (``_probability_points``), with the margin's certified and
    falsified values ``marks`` ({"lower", "upper"}, where known); ``label``: the knob axis."""
    fig, ax = _subplots(1, 1, figsize=(7.5, 4.8))
    _probability_points(ax, rows)
    for name, colour in (("lower", "tab:green"), ("upper", "k")):
        if name in marks:
            words, way = ("certified (margin's lower): <=", -1) if name == "lower" else ("falsified (margin's upper): >=", 1)
            ax.axvline(marks[name], color=colour, ls="--", lw=0.9, label=f"{words} {outward(marks[name], way)}")  # never past the proof
    ax.set_xlabel(label)
    ax.set_ylabel("probability of leaving the band |s| <= eps^max [-]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path)


def figure_margin(summary: dict, path, probability: list | None = None) -> Path:
    """The margin on one scale (docs/design.md section 11): the knob axis with the certified range,
    the undecided band and the falsified range, the Monte Carlo violation probability with its
    Clopper-Pearson 95% bound; and the counterexample's s(t) against the band. ``probability``:
    the results of ``sj.failure_probability`` along the same knob (``FailureProbability.to_dict``),
    drawn on a second, logarithmic axis: the proven bound and the estimate with its 95% interval."""
    fig, (ax1, ax2) = _subplots(1, 2, figsize=(12, 4.2))
    knob, lo, up = summary["knob"], summary["lower"], summary["upper"]
    rows = summary["probability"]
    k = np.array([r["knob_value"] for r in rows])
    x_max = max([*(k.tolist() or [1.0]), up or 0.0, lo or 0.0]) * 1.05
    left = 0.9 * min([*k.tolist(), *(v for v in (lo, up) if v is not None)] or [1.0])  # the certified range runs off the axis
    if lo is not None:
        ax1.axvspan(left, lo, color="tab:green", alpha=0.25, label=f"certified (<= {outward(lo, -1)})")
    if up is not None:
        ax1.axvspan(lo if lo is not None else 0.0, up, color="0.7", alpha=0.4, label="undecided")
        ax1.axvspan(up, x_max, color="tab:red", alpha=0.2, label=f"falsified (>= {outward(up, 1)}, replayed trajectory)")
    if len(k):
        frac = np.array([r["fraction"] for r in rows])
        cp = np.array([r["cp95"] for r in rows])
        ax1.plot(k, frac, "o-", color="k", label="Monte Carlo violation fraction (X0 x P(k))")
        ax1.fill_between(k, frac, cp, color="k", alpha=0.15, label="up to its CP95 bound")
    ax1.set_xlim(left=left, right=x_max)
    ax1.set_ylim(-0.02, 1.02)
    ax1.set_xlabel(summary.get("knob_label") or knob_of(knob).label)
    ax1.set_ylabel("P(s leaves the band after entering) [-]")
    ax1.set_title(
        f"One scale: proven / undecided / falsified (gap {100 * summary['gap']:.3g}%)" if summary["gap"] is not None else "One scale"
    )
    ax1.legend(fontsize=7, loc="upper left")
    ax1.grid(alpha=0.3)
    if probability:
        ax3 = ax1.twinx()
        _probability_points(ax3, probability, " (right axis)", crude=False)
        ax3.set_ylabel("probability of failure, log [-]")
        ax3.legend(fontsize=7, loc="center left")
    cex = summary["counterexample"]
    band = summary["band"]
    if cex is not None:
        s = np.asarray(cex["s"])
        t = np.linspace(0.0, cex["t_final"], len(s), endpoint=False)
        ax2.plot(t, s, lw=0.6, color="tab:red", label=f"s(t), counterexample at {knob} = {outward(up, 1)}")
        ax2.axvline(cex["t"], color="k", lw=0.8, ls=":", label=f"leaves the band (sample {cex['sample']})")
        ax2.set_xlim(0.0, cex["t_final"])
    ax2.axhline(band, color="k", lw=0.8, ls="--", label=f"band +-eps^max = {band:.3g} ((3.9)-(3.11))")
    ax2.axhline(-band, color="k", lw=0.8, ls="--")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("s = c . x (2.5) [-]")
    ax2.set_title("The counterexample, replayed in float64" if cex else "no counterexample found")
    ax2.legend(fontsize=7, loc="lower right")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
