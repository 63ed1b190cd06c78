"""Ensemble envelopes of x, s, v, u over all draws on a decimated time grid.

Each chunk's recorded signals (draws x time points, already decimated in the scan) are reduced on
the host to min, max and the 5/50/95% quantiles over the chunk's finite draws, then discarded: the
memory is one chunk's worth, whatever n. Min and max merge exactly across chunks; the quantiles are
the draw-weighted mean of the chunks' quantiles (exact when the run is one chunk, and within the
sampling error of the quantile estimate otherwise).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

QUANTILES = (0.05, 0.5, 0.95)
STATS = ("min", "max", "q05", "q50", "q95")


@dataclasses.dataclass(frozen=True, eq=False)
class Envelope:
    t: np.ndarray  # (T,) seconds
    bands: dict  # {signal: {stat: (T,) or (T, n) for x}}
    draws: int  # finite draws that entered the envelope


def _signal_stats(arr, finite: np.ndarray) -> tuple:
    """min, max and the QUANTILES of one signal (m, T, ...) over its finite draws, each (T, ...)."""
    vals = np.asarray(arr)[finite]
    if vals.shape[0] == 0:
        vals = np.full((1, *arr.shape[1:]), np.nan)
    # The draws sorted along a contiguous last axis first: np.quantile of sorted data takes the
    # same order statistics (the same numbers; of tied -0 and +0 either may come), about 2x faster
    # than partitioning along axis 0; it may reorder its own sorted copy.
    ordered = np.asarray(np.sort(np.moveaxis(vals, 0, -1), axis=-1), dtype=np.float64)
    qs = np.quantile(ordered, QUANTILES, axis=-1, overwrite_input=True)
    return (vals.min(0).astype(np.float64), vals.max(0).astype(np.float64), *qs)


@functools.lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1), thread_name_prefix="envelope")


def chunk_stats(rec: dict, finite: np.ndarray) -> dict:
    """Stats of one chunk's recorded signals ({signal: (m, T, ...)}) over its draws that stayed
    finite: ``{"count": k, "<signal>/<stat>": (T, ...)}``. The signals take turns on the host's
    cores (NumPy's sort and partition release the GIL); each signal's numbers are its own."""
    out = {"count": np.array(int(finite.sum()))}
    done = {name: _pool().submit(_signal_stats, arr, finite) for name, arr in rec.items()}
    for name, job in done.items():
        for stat, value in zip(STATS, job.result()):
            out[f"{name}/{stat}"] = value
    return out


def merge(chunks: list[dict], dt_record: float) -> Envelope | None:
    """The envelope over all chunks (in draw order): exact min and max, draw-weighted quantiles."""
    chunks = [c for c in chunks if int(c["count"])]
    if not chunks:
        return None
    count = sum(int(c["count"]) for c in chunks)
    bands: dict = {}
    for key in chunks[0]:
        if key == "count":
            continue
        name, stat = key.split("/")
        values = [c[key] for c in chunks]
        if stat == "min":
            merged = functools.reduce(np.minimum, values)
        elif stat == "max":
            merged = functools.reduce(np.maximum, values)
        else:
            merged = functools.reduce(np.add, [v * int(c["count"]) for v, c in zip(values, chunks)]) / count
        bands.setdefault(name, {})[stat] = merged
    n_t = next(iter(bands.values()))["min"].shape[0]
    return Envelope(t=np.arange(n_t) * dt_record, bands=bands, draws=count)
