"""Stream a Monte Carlo report to the Rerun viewer (rerun-sdk 0.41); the core never imports this.

Entity tree, on the timeline ``time`` (seconds since t = 0), under ``/<scenario name>``:

    traces/x1 .. traces/xn   one entity per state, one series per traced draw, named after the
                             plant's state names and units (e.g. "angle x1 [rad]")
    traces/s                 the sliding variable (2.5), one series per traced draw
    traces/eps1, traces/minus_eps2   its band (3.9)-(3.11), per traced draw
    traces/v, traces/u       the command and the actuator output
    envelope/<signal>        min, 5%, median, 95%, max over all finite draws
    phase/trajectories       (x1, x2) of the traced draws (x2 drawn upwards)
    phase/now                a marker per traced draw that follows the time cursor
    summary                  the run's report (markdown)
    notes                    what was left out (traced draws that diverged), if anything

Whole series go in with ``send_columns`` (one call per entity), never per sample. Traced draws
that diverged are not logged (their NaN/inf would wreck the plots' scales); ``notes`` says so.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ._report import Report
from .results import diverged_note, drawable

NOMINAL = (240, 240, 240)
WORST = (230, 40, 40)
PALETTE = ((31, 119, 180), (44, 160, 44), (148, 103, 189), (255, 127, 14), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207))
ENVELOPE_SERIES = ("min", "q05", "q50", "q95", "max")
ENVELOPE_NAMES = ("min", "5%", "median", "95%", "max")
ENVELOPE_COLORS = ((90, 140, 200), (60, 110, 190), (30, 80, 170), (60, 110, 190), (90, 140, 200))
CURSOR_EVERY = 10  # phase-portrait marker every 10 samples


def _colors_widths(kinds):
    colors, widths = [], []
    for j, kind in enumerate(kinds):
        if kind == "nominal":
            colors.append(NOMINAL), widths.append(2.0)
        elif kind == "worst":
            colors.append(WORST), widths.append(2.5)
        else:
            colors.append(PALETTE[j % len(PALETTE)]), widths.append(1.0)
    return colors, widths


def _time(t: np.ndarray) -> rr.TimeColumn:
    return rr.TimeColumn("time", duration=np.round(np.asarray(t) * 1e9).astype("timedelta64[ns]"))


def _series(rec, path, t, values_t_by_k, names, colors, widths):
    rec.log(path, rr.SeriesLines(names=names, colors=colors, widths=widths), static=True)
    rec.send_columns(path, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values_t_by_k, dtype=np.float64)))


def entity_root(scenario) -> str:
    return "/" + (scenario.name or scenario.actuator.name)


def blueprint(scenario) -> rrb.Blueprint:
    """Time series of x, s with its band, v and u; the phase portrait; the summary."""
    root = entity_root(scenario)
    plant = scenario.plant
    x_views = [rrb.TimeSeriesView(name=plant.state_label(i), origin=f"{root}/traces/x{i + 1}") for i in range(plant.order)]
    s_view = rrb.TimeSeriesView(
        name="s and its band [-eps2, eps1]",
        origin=f"{root}/traces",
        contents=[f"{root}/traces/s", f"{root}/traces/eps1", f"{root}/traces/minus_eps2"],
    )
    vu_view = rrb.TimeSeriesView(
        name="v (command) and u (actuator)", origin=f"{root}/traces", contents=[f"{root}/traces/v", f"{root}/traces/u"]
    )
    env_view = rrb.TimeSeriesView(name="envelope over all draws: s", origin=f"{root}/envelope/s")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*x_views, s_view, vu_view),
            rrb.Vertical(
                rrb.Spatial2DView(name="phase portrait (x1, x2)", origin=f"{root}/phase"),
                env_view,
                rrb.TextDocumentView(name="summary", origin=f"{root}/summary"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def log_report(report: Report, rec: rr.RecordingStream, summary_markdown: str | None = None) -> None:
    """Log the traces, envelopes, phase portrait and summary of ``report`` to the recording ``rec``."""
    root = entity_root(report.scenario)
    plant = report.scenario.plant
    tr, env = report.traces, report.envelope
    if tr is not None and (ok := drawable(report)).any():
        names = [lab for lab, good in zip(tr.labels, ok) if good]
        colors, widths = _colors_widths([kind for kind, good in zip(tr.kinds, ok) if good])
        sig = {k: np.asarray(v)[ok] for k, v in tr.signals.items()}
        x = sig["x"]  # (k, T, n)
        for i in range(x.shape[2]):
            label = plant.state_label(i)
            _series(rec, f"{root}/traces/x{i + 1}", tr.t, x[:, :, i].T, [f"{label}: {n}" for n in names], colors, widths)
        for name in ("s", "v", "u"):
            _series(rec, f"{root}/traces/{name}", tr.t, sig[name].T, names, colors, widths)
        faint = [tuple(int(0.6 * ch) for ch in c) for c in colors]
        thin = [0.7] * len(names)
        _series(rec, f"{root}/traces/eps1", tr.t, sig["eps1"].T, [f"eps1: {n}" for n in names], faint, thin)
        _series(rec, f"{root}/traces/minus_eps2", tr.t, -sig["eps2"].T, [f"-eps2: {n}" for n in names], faint, thin)
        _phase(rec, root, tr.t, x, names, colors)
    if note := diverged_note(report):
        rec.log(f"{root}/notes", rr.TextLog(note, level=rr.TextLogLevel.WARN), static=True)
    if env is not None:
        for name, band in env.bands.items():
            stats = np.stack([band[s] for s in ENVELOPE_SERIES], axis=-1)  # (T, [n,] 5)
            parts = [(name, stats)] if stats.ndim == 2 else [(f"{name}{i + 1}", stats[:, i]) for i in range(stats.shape[1])]
            for label, values in parts:
                _series(
                    rec, f"{root}/envelope/{label}", env.t, values, list(ENVELOPE_NAMES), list(ENVELOPE_COLORS), [1.0, 1.0, 2.0, 1.0, 1.0]
                )
    rec.log(f"{root}/summary", rr.TextDocument(summary_markdown or _summary_text(report), media_type=rr.MediaType.MARKDOWN), static=True)


def _phase(rec, root, t, x, labels, colors):
    if x.shape[2] < 2:  # a first-order plant has no phase plane
        return
    strips = [np.stack([x[j, :, 0], -x[j, :, 1]], axis=1) for j in range(x.shape[0])]  # y axis points down
    rec.log(
        f"{root}/phase/trajectories",
        rr.LineStrips2D(strips, colors=colors, labels=list(labels), radii=rr.Radius.ui_points(1.0)),
        static=True,
    )
    idx = np.arange(0, t.size, CURSOR_EVERY)
    k = x.shape[0]
    pos = np.stack([x[:, idx, 0], -x[:, idx, 1]], axis=-1).transpose(1, 0, 2).reshape(-1, 2)  # (T' * k, 2)
    cols = np.tile(np.asarray(colors, np.uint8), (idx.size, 1))
    rec.send_columns(
        f"{root}/phase/now",
        indexes=[_time(t[idx])],
        columns=[*rr.Points2D.columns(positions=pos, colors=cols).partition([k] * idx.size)],
    )
    rec.log(f"{root}/phase/now", rr.Points2D.from_fields(radii=rr.Radius.ui_points(5.0)), static=True)


def _summary_text(report: Report) -> str:
    from .results import render_markdown

    return render_markdown(report, report.summary(), [])


def open_recording(
    scenario,
    *,
    seed: int = 0,
    spawn: bool = False,
    save: str | os.PathLike | None = None,
    connect: str | None = None,
    application_id: str = "sandwich_jax",
) -> rr.RecordingStream:
    """A recording for a run of ``scenario`` with its blueprint, sent to one sink: a spawned
    viewer, a file, or a running viewer at ``connect`` (e.g. ``rerun+http://127.0.0.1:9876/proxy``).
    Needs no results yet, so a sink can be opened (and fail) before the simulation."""
    rec = rr.RecordingStream(application_id, recording_id=f"{application_id}-{scenario.name}-seed{seed}")
    bp = blueprint(scenario)
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save), default_blueprint=bp)
    elif connect is not None:
        rec.connect_grpc(connect, default_blueprint=bp)
    elif spawn:
        rec.spawn(default_blueprint=bp)
    else:
        raise ValueError("open_recording needs a sink: spawn=True, save=PATH or connect=URL")
    return rec


def send_report(report: Report, **sink) -> rr.RecordingStream:
    """Open a recording (see :func:`open_recording`), log ``report`` to it, flush it."""
    rec = open_recording(report.scenario, seed=report.settings.seed, **sink)
    log_report(report, rec)
    rec.flush()
    return rec
