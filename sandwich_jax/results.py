"""Write a Monte Carlo report to a folder: summary.json, draws.npz, report.md, figures (atomically);
read a finished run back (:func:`load_report`).

A run owns its folder (:func:`write_run`): the previous run's summary.json goes first, then every
other file that run wrote. The new draws.npz follows, then a first summary.json (marked
``incomplete``: the results, loadable, before any figure), the figures and report.md, and last the
final summary.json listing every file with its sha256 and the sha256 of its own content. So a
folder with a summary.json holds one run that :func:`load_report` loads (complete, or marked
incomplete when a later file did not fit), a folder without one holds no stale results next to
new ones, and a damaged or edited file is found when the run is read back (:func:`read_summary`,
:func:`check_files`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._actuators import BUILT_IN as BUILT_IN_ACTUATORS, Actuator
from ._controllers import Controller, from_settings, law_title
from ._envelope import Envelope
from ._fingerprint import differences
from ._io import atomic_savez, atomic_write_json, atomic_write_text, remove_stale
from ._measurement import Sensors
from ._montecarlo import MonteCarloSettings, trace_draws, traced_params, worst_traced
from ._plant import Plant, jerk_duffing, robot_arm
from ._report import PER_DRAW, Report, Traces, environment as environment, trace_kinds
from ._scenario import Scenario, validate
from ._shards import MANIFEST
from ._uncertain import Uncertain, structure

SUMMARY = "summary.json"
INCOMPLETE = "incomplete"  # a first summary.json: the results are there, a later file is not
# Every name a run writes, this version or an earlier one (removed when a new run takes the folder).
RUN_FILES = (
    "draws.npz",
    "report.md",
    "run.rrd",
    "fig_4_5_6_nominal_envelope.png",
    "nominal_envelope.png",
    "sliding_band.png",
    "width_ratio_histogram.png",
    "phase_portrait.png",
)


class DamagedRun(ValueError):
    """A finished run's file is missing, damaged or edited; ``problem`` says which and how."""

    def __init__(self, problem: str):
        self.problem = problem
        super().__init__(f"{problem}: run the command that wrote the folder again")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _summary_hash(summary: dict) -> str:
    """The sha256 of a summary's content, without its own entry (as JSON reads it back)."""
    rest = {k: v for k, v in summary.items() if k != "summary_sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, allow_nan=False).encode()).hexdigest()


def read_summary(folder) -> dict:
    """The summary.json of the finished run in ``folder``, checked against the sha256 it records.
    ValueError: there is none; :class:`DamagedRun`: it is truncated, damaged or edited."""
    path = Path(folder) / SUMMARY
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{folder} holds no finished run: {SUMMARY} is missing (an interrupted run? run it again to finish)") from None
    try:
        summary = json.loads(text)
    except ValueError as e:
        raise DamagedRun(f"{path} is damaged (not valid JSON: {e})") from None
    if not isinstance(summary, dict):
        raise DamagedRun(f"{path} is damaged (not a run's summary)")
    if "summary_sha256" in summary and summary["summary_sha256"] != _summary_hash(summary):
        raise DamagedRun(f"{path} was edited or damaged (its content does not match the sha256 it records)")
    return summary


def check_files(folder, summary: dict, names=None) -> None:
    """Each file the summary records a sha256 of (or those of ``names``) is there and unchanged;
    :class:`DamagedRun` naming the first that is not."""
    for name, digest in summary.get("sha256", {}).items():
        path = Path(folder) / name
        if names is not None and name not in names:
            continue
        if not path.is_file():
            raise DamagedRun(f"{path} is missing")
        if _sha256(path) != digest:
            raise DamagedRun(f"{path} is damaged or edited (its sha256 differs from the one {SUMMARY} records)")


def run_provenance(settings: MonteCarloSettings, scenario: Scenario, *, figures: bool = True) -> dict:
    """What the files of one run folder depend on: the simulation's provenance (settings,
    scenario, traced program, package code, JAX), with what is recorded besides the chunks (the
    traces and worst draws) and whether figures are drawn among its settings."""
    prov, rec = settings.provenance(scenario), settings.recording
    return {**prov, "settings": {**prov["settings"], "traces": rec.traces, "worst": rec.worst, "figures": bool(figures)}}


def finished_run(folder, provenance) -> tuple[dict | None, str]:
    """``(summary, "")`` of the complete, intact run in ``folder`` that ``provenance()`` (a
    :func:`run_provenance`, called only when the run is otherwise reusable) describes, which its
    summary records under ``cli.provenance``; else ``(None, why not in words)``, the reason "" when
    the folder holds no summary. Raises DamagedRun when the summary or a file it lists is damaged,
    so that the caller can say why the run is not reused."""
    folder = Path(folder)
    try:
        summary = read_summary(folder)
    except DamagedRun:
        raise
    except (OSError, ValueError):
        return None, ""
    if {"figure_errors", INCOMPLETE} & summary.keys():
        return None, "it is incomplete (a file did not fit)"
    if missing := [f for f in summary.get("files", ["-"]) if not (folder / f).exists()]:
        return None, f"{missing[0]} is missing"
    old = summary.get("cli", {}).get("provenance")
    if not isinstance(old, dict):
        return None, "its summary.json records no provenance of a montecarlo.py run (merge.py, or an earlier version, wrote it)"
    if old != (new := provenance()):
        return None, differences(old, new) or "another provenance"
    check_files(folder, summary)
    return summary, ""


def _fmt(x, digits=4):
    return "n/a" if x is None else f"{x:.{digits}g}"


def drawable(report: Report) -> np.ndarray:
    """(k,) bool: the traced draws whose signals are finite (the others diverged)."""
    tr = report.traces
    ok = ~np.asarray(tr.per_draw["nonfinite"], bool)
    for v in tr.signals.values():
        ok &= np.isfinite(np.asarray(v, float)).reshape(v.shape[0], -1).all(axis=1)
    return ok


def diverged_note(report: Report) -> str:
    """ "k of m traced draws diverged, not drawn" (empty when every traced draw is finite)."""
    if report.traces is None:
        return ""
    ok = drawable(report)
    if ok.all():
        return ""
    labels = [lab for lab, good in zip(report.traces.labels, ok) if not good]
    return f"{len(labels)} of {ok.size} traced draws diverged, not drawn ({', '.join(labels[:3])}{', ...' if len(labels) > 3 else ''})"


def render_markdown(report: Report, summary: dict, figures: list[str]) -> str:
    """A readable report of one run: what was run, what held, what broke, and the worst draws."""
    c, s, sc = summary["counts"], summary["settings"], summary["scenario"]
    act = report.scenario.actuator
    theorem = f"{law_title(report.scenario.controller)} ({act.label or act.name} actuator)"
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
        f"| violations among the {c['finite_reached']} draws that reached the layer and stayed finite | {c['violated']} (upper {c['violated_upper']}, lower {c['violated_lower']}) |",
        f"| violations beyond the sampling allowance | {c['violated_beyond_sampling_allowance']} |",
        f"| 95% upper bound on the probability that a draw that reached the layer and stayed finite violates it (Clopper-Pearson over those {c['finite_reached']} draws; 1 if none) | {_fmt(summary['violation_probability_upper95'], 3)} |",
        f"| draws that entered the forbidden region / samples | {c['forbidden_draws']} / {c['forbidden_steps']} |",
        f"| diverged draws (NaN, inf, or abs(x) > 1e6) | {c['nonfinite']} of {c['draws']} |",
        f"| draws where Assumption 2.1 failed (g_m <= 0 over Q x P at some sample) | {c['g_assumption_failed']} |",
        f"| draws with a limit cycle at the end of the run | {c['limit_cycles']} |",
        f"| 95% upper bound on the probability that a draw fails in any way (over all {c['draws']} draws) | {_fmt(summary['failure_probability_upper95'], 3)} |",
        f"| width/eps: median, 99%, max | {_fmt(wr.get('q50'))}, {_fmt(wr.get('q99'))}, {_fmt(wr.get('max'))} |",
        f"| largest eps1_max | {_fmt(summary['eps1_max'].get('max'))} |",
        f"| sampling allowance max &#124;s_k - s_(k-1)&#124;: median, max | {_fmt(summary['sampling_allowance_ds_max'].get('q50'))}, {_fmt(summary['sampling_allowance_ds_max'].get('max'))} |",
        f"| reaching time [s]: median, max | {_fmt(summary['t_reach_s'].get('q50'))}, {_fmt(summary['t_reach_s'].get('max'))} |",
        f"| share of samples with v != 0: median | {_fmt(summary['active_fraction'].get('q50'))} |",
        *(
            f"| largest abs({report.scenario.plant.state_label(i)}) over the run: median, max | {_fmt(q.get('q50'))}, {_fmt(q.get('max'))} |"
            for i, q in enumerate(summary["x_max"])
        ),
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
    if not summary["worst"]:
        lines.append("| - | no draw reached the layer and stayed finite | | | | | |")
    lines += [
        "",
        "Reproduce one draw alone: `sj.replay(report, draw)` with `report = sandwich_jax.results.load_report(folder)` (this run, "
        "loaded back from its files), or rerun with the same seed and settings.",
        "",
    ]
    if cert := summary.get("certificate"):  # montecarlo.py --certify: what the certificate proved
        claim = cert.get("claim") or f"{cert['status']}: {cert.get('reason') or 'see summary.json'}"  # older summaries have no claim
        lines += ["## Certificate (sj.certify)", "", claim, ""]
        if cert.get("witness"):
            lines += [f"Witness: {cert['witness']}.", ""]
    if figures:
        lines += ["## Figures", ""]
        if note := diverged_note(report):
            lines += [f"{note}.", ""]
        lines += [f"![{name}]({name})" for name in figures] + [""]
    t = summary["timing"]
    lines += [
        "## Run",
        "",
        f"{summary['environment']['device_count']} device(s), compile {_fmt(t.get('compile_s'), 3)} s, simulate "
        f"{_fmt(t.get('simulate_s'), 3)} s ({_fmt(t.get('draw_steps_per_s'), 3)} draw-steps/s), jax {summary['environment']['jax']}.",
        "",
    ]
    return "\n".join(lines)


def _draw_arrays(report: Report) -> dict:
    """Per-draw results (float32) and the true parameters in the run's own dtype, so that any draw
    can be replayed exactly; the envelope and which draws were traced, so that
    :func:`load_report` rebuilds the figures."""
    draws = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in report.arrays().items()}
    draws.update({f"param_{k}": v for k, v in report.params.items()})
    if (env := report.envelope) is not None:
        draws.update({"envelope/t": env.t, "envelope/draws": np.asarray(env.draws)})
        draws.update({f"envelope/{name}/{stat}": v for name, band in env.bands.items() for stat, v in band.items()})
    if (tr := report.traces) is not None:
        draws.update({"traced/indices": tr.indices, "traced/labels": np.asarray(tr.labels, dtype=str)})
    return draws


def claim_folder(folder, keep=()) -> list[str]:
    """Take ``folder`` for a new run: the old summary.json first (a folder without one holds no
    complete run), then every file the earlier run listed or a run may write, except ``keep``."""
    folder = Path(folder)
    listed: list[str] = []
    try:
        listed = [f for f in json.loads((folder / SUMMARY).read_text()).get("files", []) if "/" not in f and f != SUMMARY]
    except (OSError, ValueError, AttributeError):
        pass
    removed = remove_stale(folder, [SUMMARY])
    return removed + remove_stale(folder, [n for n in dict.fromkeys([*listed, *RUN_FILES]) if n not in keep])


def write_run(report: Report, folder, *, figures: Mapping | None = None, keep=(), extra: dict | None = None) -> dict:
    """Write one run to ``folder``, which it owns: stale files of an earlier run are removed
    first, then draws.npz, a first summary.json marked ``incomplete`` (the results, loadable), the
    figures, report.md, and last the final summary.json listing every file.

    ``figures``: {file name: fn(report, path)}, e.g. ``sandwich_jax.plotting.figures_for(report)``;
    a figure that fails is reported and skipped, never the results. ``keep``: files this run
    already wrote there itself (its Rerun recording); ``extra``: more summary entries.
    Returns {"summary", "draws", "report", "figures": [paths], "removed": [names]}."""
    if not isinstance(report, Report):
        raise ValueError(f"report=<{type(report).__name__}> is invalid: give the sj.Report of sj.run_montecarlo")
    if figures is not None and not isinstance(figures, Mapping):
        raise ValueError(
            f"figures={figures!r} is invalid: give {{file name: fn(report, path)}}, e.g. sandwich_jax.plotting.figures_for(report)"
        )
    if not isinstance(folder, (str, os.PathLike)) or Path(folder).is_file():
        raise ValueError(f"folder={folder!r} is invalid: give a folder (made if missing) for the run's files, not a file")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    removed = claim_folder(folder, keep)
    summary = report.summary()
    notes = {"traces_diverged": note} if (note := diverged_note(report)) else {}
    draws = atomic_savez(folder / "draws.npz", _draw_arrays(report))
    first, digests = {**summary, **(extra or {})}, {draws.name: _sha256(draws)}
    _write_summary(folder, first, digests, notes={**notes, INCOMPLETE: "the figures and report.md were not written"})
    paths, failed = [], {}
    for name, fn in (figures or {}).items():
        try:
            paths.append(fn(report, folder / name))
        except Exception as e:  # a figure must never cost the results
            failed[name] = e
    errors = {name: f"{type(e).__name__}: {e}" for name, e in failed.items()}
    if failed:  # one warning for all: a full disk fails every figure the same way
        why = sorted({getattr(e, "strerror", None) or type(e).__name__ for e in failed.values()})
        warnings.warn(
            f"{len(errors)} of {len(figures)} figures not written in {folder} ({'; '.join(why)}): {', '.join(errors)}; "
            "the results are complete without them (summary.json: figure_errors)",
            stacklevel=2,
        )
    md = atomic_write_text(folder / "report.md", render_markdown(report, summary, [p.name for p in paths]))
    notes = {"figure_errors": errors, **notes} if errors else notes
    digests.update({p.name: _sha256(p) for p in (*paths, md)})
    kept = [k for k in keep if (folder / k).exists()]
    return {
        "draws": draws,
        "figures": paths,
        "report": md,
        "summary": _write_summary(folder, first, digests, kept, notes),
        "removed": removed,
    }


def _write_summary(folder: Path, summary: dict, digests: dict, kept=(), notes=None) -> Path:
    """summary.json: ``summary``, the files (those of ``digests``, ``kept``, itself), ``notes``,
    the sha256 of each file of ``digests`` ({name: sha256}) and of its own content."""
    summary = {**summary, "files": [*digests, *kept, SUMMARY], **(notes or {})}
    summary["sha256"] = digests
    summary["summary_sha256"] = _summary_hash(summary)
    return atomic_write_json(folder / SUMMARY, summary)


BUILT_IN_PLANTS = {"robot_arm": robot_arm, "jerk_duffing": jerk_duffing}


def _rebuild_actuator(d: dict, unc: dict, actuator: Actuator | None) -> Actuator:
    """The run's actuator with the sets of the summary: a built-in by name, a user's one as given."""
    act = actuator if actuator is not None else BUILT_IN_ACTUATORS.get(d["actuator"])
    if act is None:
        raise ValueError(
            f"actuator {d['actuator']!r} is not built in ({', '.join(BUILT_IN_ACTUATORS)}): pass actuator=, the sj.Actuator the run used"
        )
    if missing := [k for k in act.param_names() if k not in unc]:
        raise ValueError(f"actuator {d['actuator']!r} has params {missing} that the run did not draw: pass the sj.Actuator the run used")
    sets = {k: unc[k] for k in act.param_names()}
    return dataclasses.replace(act, **sets) if isinstance(act, Actuator) else act(**sets)


def _rebuild_scenario(d: dict, plant: Plant | None, controller, actuator: Actuator | None = None) -> Scenario:
    """The scenario of a summary's ``scenario`` entry; a user's plant, actuator or controller must
    be given (their functions are not in the files)."""
    unc = {k: Uncertain(v["nominal"], v["rho"]) for k, v in d["uncertain"].items()}
    base = plant or (BUILT_IN_PLANTS[d["plant"]]() if d["plant"] in BUILT_IN_PLANTS else None)
    if base is None:
        raise ValueError(f"plant {d['plant']!r} is not built in ({', '.join(BUILT_IN_PLANTS)}): pass plant=, the sj.Plant the run used")
    names = [k for k, _ in base.params]
    if missing := [k for k in names if k not in unc]:
        raise ValueError(f"plant {base.name!r} has params {missing} that the run did not draw: pass the sj.Plant the run used")
    ctrl = controller or from_settings(d["controller"], d)
    if ctrl is None:
        raise ValueError(f"controller {d['controller']!r} is not built in: pass controller=, the sj.Controller the run used")
    sc = Scenario(
        plant=dataclasses.replace(base, params={k: unc[k] for k in names}),
        actuator=_rebuild_actuator(d, unc, actuator),
        sensors=Sensors(tuple(d["m_r"]), tuple(d["m_l"]), unc["b_r"], unc["b_l"]),
        c=tuple(d["c"]),
        eta=d["eta"],
        x0=tuple(d["x0"]),
        controller=ctrl,
        name=d["name"],
    )
    validate(sc)
    if diff := sc.differences(d):
        raise ValueError(f"the plant or controller given does not rebuild the run's scenario: {diff} differ")
    return sc


def _run_folder(folder) -> Path:
    """``folder`` as a Path, or ValueError unless it is a path that is not a file."""
    if not isinstance(folder, (str, os.PathLike)):
        raise ValueError(f"folder={folder!r} is invalid: give the folder of a finished run, a path such as 'results/deadzone'")
    folder = Path(folder)
    if folder.is_file():
        raise ValueError(f"{folder} is a file: give the folder of a finished run, such as {str(folder.parent)!r}")
    if not folder.exists():
        raise ValueError(f"{folder} does not exist: give the folder of a finished run, such as 'results/deadzone'")
    if (folder / MANIFEST).is_file() and not (folder / SUMMARY).is_file():  # a shard, and no run written there
        raise ValueError(f"{folder} holds one shard of a job array, not a finished run: merge the shards with experiments/merge.py")
    return folder


def load_report(
    folder, *, plant: Plant | None = None, controller: Controller | None = None, actuator: Actuator | None = None, traces: bool = True
) -> Report:
    """The :class:`Report` of a finished run, rebuilt from its summary.json and draws.npz, so that
    ``sj.replay(report, i)``, ``summary()`` and the figures work on it.

    Per-draw results come back as written (float32), the true parameters exactly (the run's
    dtype), the envelope exactly; the traced draws are re-simulated (``traces=False`` skips
    that). A user's own plant, actuator or controller must be passed (their functions are not in the files).
    A missing, damaged or edited summary.json or draws.npz raises :class:`DamagedRun` naming it;
    a folder without a summary.json (or not a folder) raises ValueError. A run whose last files
    did not fit (its summary.json says ``incomplete``) loads: its results are all there.
    """
    folder = _run_folder(folder)
    summary = read_summary(folder)
    check_files(folder, summary, ["draws.npz"])
    sc = _rebuild_scenario(summary["scenario"], plant, controller, actuator)
    settings = MonteCarloSettings.from_dict(summary["settings"])
    config = settings.config
    try:
        with np.load(folder / "draws.npz") as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DamagedRun(f"{folder / 'draws.npz'} is missing") from None
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as e:  # a run written before the sha256 were recorded
        raise DamagedRun(f"{folder / 'draws.npz'} is damaged ({type(e).__name__}: {e})") from None
    params = {k[len("param_") :]: v for k, v in arrays.items() if k.startswith("param_")}
    envelope = None
    if "envelope/t" in arrays:
        bands: dict = {}
        for key, v in arrays.items():
            if key.startswith("envelope/") and key.count("/") == 2:
                _, name, stat = key.split("/")
                bands.setdefault(name, {})[stat] = v
        envelope = Envelope(t=arrays["envelope/t"], bands=bands, draws=int(arrays["envelope/draws"]))
    trace = None
    if traces and "traced/indices" in arrays:
        indices = arrays["traced/indices"]
        sel = traced_params(sc, params, indices)
        per_draw, signals, t = trace_draws(sc, config, structure(sc.uncertain_params(), sel))
        worst = worst_traced(settings)
        kinds = trace_kinds(worst, indices.size - 1 - worst)
        trace = Traces(t=t, kinds=kinds, indices=indices, params=sel, signals=signals, per_draw=per_draw)
    return Report(
        scenario=sc,
        settings=settings,
        **{k: arrays[k] for k in PER_DRAW},
        params=params,
        envelope=envelope,
        traces=trace,
        timing=summary.get("timing", {}),
        environment=summary.get("environment", {}),
        certificate=summary.get("certificate"),
    )
