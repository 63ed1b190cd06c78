"""Job arrays (docs/design.md section 9): task i of k runs chunks i, i + k, ... of a Monte Carlo into
its own folder, resumable; :func:`merge_shards` rebuilds from k such folders the Report one run
with the same settings gives, per-draw arrays, envelopes and traced draws included.

A shard folder is a Checkpoint (``fingerprint.json``, ``chunk_<start>.npz``) plus ``shard.json``:
which shard of how many, the fingerprint and its provenance (settings, scenario, program and code
hashes, see _fingerprint), the settings as the summary writes them, the chunk starts, whether the
shard is complete, its timing, and the pickled (scenario, settings) the merge rebuilds the Report
from (so merge only folders you trust, as with any pickle).
"""

from __future__ import annotations

import base64
import errno
import json
import pickle
import time
from pathlib import Path

from ._devices import draw_devices, is_writer
from ._fingerprint import differences, fingerprint
from ._io import atomic_write_json
from ._montecarlo import Checkpoint, MonteCarloSettings, assemble_report, chunk_starts, new_timing, resolve_run, simulate_chunks
from ._report import Report
from ._scenario import Scenario

MANIFEST = "shard.json"
FORMAT = 2


def check_shard(s: MonteCarloSettings, shard) -> list[int]:
    """The chunk starts of job-array task ``shard = (i, k)`` of the run ``s``; ValueError if it has none."""
    n_chunks = len(chunk_starts(s))
    if not (isinstance(shard, (tuple, list)) and len(shard) == 2):
        raise ValueError(f"shard={shard!r} is invalid: give (I, N), task I of N, with 0 <= I < N <= {n_chunks}")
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
    s, devs = resolve_run(scenario, n, devices, **settings)
    starts = check_shard(s, shard)
    folder = Path(folder)
    provenance = s.provenance(scenario)
    manifest = {
        "format": FORMAT,
        "shard": list(shard),
        "fingerprint": fingerprint(provenance),
        "provenance": provenance,
        "settings": s.as_dict(),
        "chunks": starts,
        "complete": False,
        "timing": None,
        "plan": base64.b64encode(pickle.dumps((scenario, s))).decode(),
    }
    ckpt = Checkpoint(folder, provenance)
    if is_writer():
        atomic_write_json(folder / MANIFEST, manifest)
    timing = new_timing(s)
    simulate_chunks(scenario, s, devs, ckpt, timing, starts, progress)
    if is_writer() and (gone := ckpt.missing(starts)):  # the folder was deleted or emptied while the shard ran
        raise FileNotFoundError(
            errno.ENOENT, f"{len(gone)} of its {len(starts)} chunks vanished from the folder while the shard ran", str(gone[0])
        )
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
    """What makes shard ``b``'s run differ from shard ``a``'s, in words (the settings in full:
    traces and worst too)."""
    return differences({**b["provenance"], "settings": b["settings"]}, {**a["provenance"], "settings": a["settings"]})


def merge_shards(folders, *, devices=None) -> Report:
    """The Report of one run from the k folders of its job-array tasks (any order). Refuses, naming
    the folder, shards of other settings, seeds, scenario or code, a missing, repeated or unfinished
    shard, and a damaged chunk (naming its file). Counts, Clopper-Pearson bounds, per-draw arrays, envelopes and traced draws are those of
    one run with the same settings (chunk size included); only the timing and the devices differ."""
    wall0 = time.perf_counter()
    if isinstance(folders, (str, bytes, Path)):
        raise ValueError(f"folders={str(folders)!r} is invalid: give a list of shard folders (every task's), not one path")
    folders = [Path(f) for f in folders]
    if not folders:
        raise ValueError("no shard folders given")
    manifests = [_manifest(f) for f in folders]
    first, k = manifests[0], manifests[0]["shard"][1]
    seen: dict[int, Path] = {}
    for folder, m in zip(folders, manifests):
        if why := (f"{m['shard'][1]} shards vs {k}" if m["shard"][1] != k else _differs(first, m)):
            raise ValueError(f"{folder} is not a shard of the same run as {folders[0]}: {why}")
        i = m["shard"][0]
        if i in seen:
            raise ValueError(f"shard {i}/{k} is given twice: {seen[i]} and {folder}")
        seen[i] = folder
    missing = [f"{i}/{k}" for i in range(k) if i not in seen]
    if missing:
        raise ValueError(f"shard {', '.join(missing)} missing: give all {k} shard folders (have {', '.join(map(str, folders))})")
    scenario, s = pickle.loads(base64.b64decode(first["plan"]))
    if why := differences(first["provenance"], s.provenance(scenario)):
        raise ValueError(f"{folders[0]} was written by other code than this merge ({why}): merge with the code that ran the shards")
    by_start, timing = {}, new_timing(s)
    for folder, m in zip(folders, manifests):
        ckpt = Checkpoint(folder, m["provenance"], create=False)
        chunks = ckpt.load_all(m["chunks"])
        if ckpt.damaged:
            raise ValueError(
                f"{ckpt.damaged[0]} is damaged ({len(ckpt.damaged)} chunk(s) of shard {m['shard'][0]}/{k}): "
                "rerun that shard's command to simulate them again, then merge"
            )
        absent = [start for start in m["chunks"] if start not in chunks]
        if not m["complete"] or absent:
            raise ValueError(
                f"shard {m['shard'][0]}/{k} in {folder} is unfinished ({len(absent)} of {len(m['chunks'])} chunks missing): rerun its command to resume"
            )
        by_start.update(chunks)
        for key in ("compile_s", "simulate_s", "simulate_cpu_s", "draws_simulated", "chunks_resumed"):
            timing[key] += m["timing"][key]
    return assemble_report(scenario, s, by_start, tuple(draw_devices(devices)), timing, wall0)
