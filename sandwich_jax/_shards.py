"""Job arrays (docs/design.md section 9): task i of k runs chunks i, i + k, ... of a Monte Carlo into
its own folder, resumable; :func:`merge_shards` rebuilds from k such folders the Report one run
with the same settings gives, per-draw arrays, envelopes and traced draws included.

A shard folder is a Checkpoint (``fingerprint.txt``, ``chunk_<start>.npz``) plus ``shard.json``:
which shard of how many, the settings fingerprint, a hash of the package's source code, the
settings and scenario as the summary writes them, the chunk starts, whether the shard is complete,
its timing, and the pickled (scenario, settings) the merge rebuilds the Report from (so merge only
folders you trust, as with any pickle).
"""

from __future__ import annotations

import base64
import hashlib
import json
import pickle
import time
from pathlib import Path

from ._devices import draw_devices, is_writer
from ._io import atomic_write_json
from ._montecarlo import Checkpoint, MonteCarloSettings, _collect, _plan, assemble_report, chunk_starts, new_timing
from ._report import Report
from ._scenario import Scenario

MANIFEST = "shard.json"
FORMAT = 1


def code_version() -> str:
    """A hash of every source file of the package: shards of other code are not merged."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def check_shard(s: MonteCarloSettings, shard) -> list[int]:
    """The chunk starts of job-array task ``shard = (i, k)`` of the run ``s``; ValueError if it has none."""
    n_chunks = len(chunk_starts(s))
    i, k = shard
    if not (isinstance(i, int) and isinstance(k, int) and 0 <= i < k <= n_chunks):
        raise ValueError(
            f"shard={i}/{k} is invalid: the run has {n_chunks} chunk(s) of {s.chunk_size} draws; "
            f"use I/N with 0 <= I < N <= {n_chunks} (or a smaller chunk size)"
        )
    return chunk_starts(s, shard)


def run_shard(scenario: Scenario, n: int, shard: tuple[int, int], folder, *, devices=None, progress=None, **settings) -> dict:
    """Job-array task ``shard = (i, k)`` of :func:`run_montecarlo` (same ``settings`` keywords):
    simulate chunks i, i + k, ... and keep them in ``folder`` (process 0 writes it). Rerunning it
    resumes from the chunks already there. Returns the shard's manifest.

    Every task must resolve the same chunk size: give ``chunk_size`` a multiple of 16 x the device
    count of every machine (it is rounded up otherwise), and at least k chunks in all."""
    s, devs = _plan(scenario, n, devices, **settings)
    starts = check_shard(s, shard)
    folder = Path(folder)
    fingerprint = s.fingerprint(scenario)
    manifest = {
        "format": FORMAT,
        "shard": list(shard),
        "fingerprint": fingerprint,
        "code": code_version(),
        "settings": s.as_dict(),
        "scenario": scenario.describe(),
        "chunks": starts,
        "complete": False,
        "timing": None,
        "plan": base64.b64encode(pickle.dumps((scenario, s))).decode(),
    }
    ckpt = Checkpoint(folder, fingerprint)
    if is_writer():
        atomic_write_json(folder / MANIFEST, manifest)
    timing = new_timing(s)
    _collect(scenario, s, devs, ckpt, timing, starts, progress)
    manifest.update(complete=True, timing=timing)
    if is_writer():
        atomic_write_json(folder / MANIFEST, manifest)
    return manifest


def _manifest(folder: Path) -> dict:
    try:
        m = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError):
        raise ValueError(f"{folder} is not a shard folder (no readable {MANIFEST}): give the folders the --shard runs wrote") from None
    if m.get("format") != FORMAT:
        raise ValueError(f"{folder} holds a shard of format {m.get('format')!r}; this merge reads format {FORMAT}")
    return m


def _differs(a: dict, b: dict) -> str:
    """What makes two shards' runs differ, in words."""
    keys = [k for k in a["settings"] if a["settings"][k] != b["settings"].get(k)]
    if keys:
        return ", ".join(f"{k} {b['settings'].get(k)!r} vs {a['settings'][k]!r}" for k in keys)
    if a["scenario"] != b["scenario"]:
        return "another scenario"
    if a["code"] != b["code"]:
        return "other sandwich_jax code"
    return "the plant's or controller's code"


def merge_shards(folders, *, devices=None) -> Report:
    """The Report of one run from the k folders of its job-array tasks (any order). Refuses, naming
    the folder, shards of other settings, seeds, scenario or code, a missing, repeated or unfinished
    shard. Counts, Clopper-Pearson bounds, per-draw arrays, envelopes and traced draws are those of
    one run with the same settings (chunk size included); only the timing and the devices differ."""
    wall0 = time.perf_counter()
    folders = [Path(f) for f in folders]
    if not folders:
        raise ValueError("no shard folders given")
    manifests = [_manifest(f) for f in folders]
    first, k = manifests[0], manifests[0]["shard"][1]
    seen: dict[int, Path] = {}
    for folder, m in zip(folders, manifests):
        if (m["fingerprint"], m["settings"], m["code"], m["shard"][1]) != (first["fingerprint"], first["settings"], first["code"], k):
            why = _differs(first, m) if m["shard"][1] == k else f"{m['shard'][1]} shards vs {k}"
            raise ValueError(f"{folder} is not a shard of the same run as {folders[0]}: {why}")
        i = m["shard"][0]
        if i in seen:
            raise ValueError(f"shard {i}/{k} is given twice: {seen[i]} and {folder}")
        seen[i] = folder
    missing = [f"{i}/{k}" for i in range(k) if i not in seen]
    if missing:
        raise ValueError(f"shard {', '.join(missing)} missing: give all {k} shard folders (have {', '.join(map(str, folders))})")
    scenario, s = pickle.loads(base64.b64decode(first["plan"]))
    if s.fingerprint(scenario) != first["fingerprint"] or code_version() != first["code"]:
        raise ValueError(f"{folders[0]} was written by other sandwich_jax code than this merge: merge with the code that ran the shards")
    by_start, timing = {}, new_timing(s)
    for folder, m in zip(folders, manifests):
        chunks = Checkpoint(folder, m["fingerprint"], create=False).load_all(m["chunks"])
        absent = [start for start in m["chunks"] if start not in chunks]
        if not m["complete"] or absent:
            raise ValueError(
                f"shard {m['shard'][0]}/{k} in {folder} is unfinished ({len(absent)} of {len(m['chunks'])} chunks missing): rerun its command to resume"
            )
        by_start.update(chunks)
        for key in ("compile_s", "simulate_s", "draws_simulated", "chunks_resumed"):
            timing[key] += m["timing"][key]
    return assemble_report(scenario, s, by_start, tuple(draw_devices(devices)), timing, wall0)
