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
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

QUANTILES = (0.05, 0.5, 0.95)
STATS = ("min", "max", "q05", "q50", "q95")


@dataclasses.dataclass(frozen=True, eq=False)
class Envelope:
    t: np.ndarray  # (T,) seconds
    bands: dict  # {signal: {stat: (T,) or (T, n) for x}}
    draws: int  # finite draws that entered the envelope


def _quantile(ordered: np.ndarray, q: float) -> np.ndarray:
    """``np.quantile(ordered, q, axis=-1)`` in float64 of data sorted along its last axis, the same
    values (a zero's sign may differ among tied -0 and +0): the default ("linear") method
    interpolates the two order statistics around the virtual index (n - 1) q at its fractional
    part, which is what np.quantile of that pair alone computes at that fraction. A row with a NaN
    (sorted last) gives NaN, as np.quantile does."""
    n = ordered.shape[-1]
    index = (n - 1) * q
    j = int(np.floor(index))
    pair = np.asarray(ordered[..., [j, min(j + 1, n - 1)]], dtype=np.float64)
    return np.where(np.isnan(ordered[..., -1]), np.nan, np.quantile(pair, index - j, axis=-1))


KEEP_BYTES = 1 << 28  # scratch buffers up to this size are kept between chunks (a CPU chunk's: 33 MB)
_LOCK = threading.Lock()  # one chunk at a time owns the scratch buffers
_SCRATCH: dict = {}  # (signal, dtype) -> the (rows, draws) buffer its draws are sorted in, kept between chunks


def _draws_last(name: str, blocks: list, finite: np.ndarray) -> np.ndarray:
    """The finite draws of one signal's blocks (m_i, T, ...) as the columns of a (T x ..., draws)
    array: one transposing copy into a buffer kept from an earlier chunk with as many rows and at
    least as many draws (fresh memory was the slowest part of taking in a chunk on a VM that
    returns freed pages to its host: 0.4 s for 50 MB; docs/performance.md)."""
    rows, count = int(np.prod(blocks[0].shape[1:], dtype=int)), int(finite.sum())
    key = (name, blocks[0].dtype)
    buf = _SCRATCH.get(key)
    if buf is None or buf.shape[0] != rows or buf.shape[1] < count:
        buf = np.empty((rows, count), blocks[0].dtype)
        if buf.nbytes <= KEEP_BYTES:
            _SCRATCH[key] = buf
    col = start = 0
    for block in blocks:
        keep = finite[start : start + len(block)]
        start += len(block)
        block = block if keep.all() else block[keep]
        buf[:, col : col + len(block)] = block.reshape(len(block), rows).T
        col += len(block)
    return buf[:, :count]  # a shorter chunk sorts in the same memory


def _sort_rows(arrays: list, parts: int) -> None:
    """Sort every row of ``arrays`` in place, in about ``parts`` equal pieces on the envelope's
    threads (NumPy's sort releases the GIL)."""
    total = sum(len(a) for a in arrays)
    step = max(1, -(-total // parts))
    pieces = [a[i : i + step] for a in arrays for i in range(0, len(a), step)]
    for job in [_pool().submit(piece.sort, axis=-1) for piece in pieces]:
        job.result()


@functools.lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1), thread_name_prefix="envelope")


def chunk_stats(rec: dict, finite: np.ndarray) -> dict:
    """Stats of one chunk's recorded signals over its draws that stayed finite: ``rec`` holds each
    signal as blocks of draws in draw order ({signal: [(m_i, T, ...)]}, as
    ``_devices.row_blocks`` gives them), ``finite`` (sum m_i,) says which draws enter. Returns
    ``{"count": k, "<signal>/<stat>": (T, ...)}``, min and max exactly as np.min and np.max, the
    quantiles as np.quantile, of the finite draws (NaN where there are none)."""
    count = int(finite.sum())
    out = {"count": np.array(count)}
    with _LOCK:
        cols = {name: _draws_last(name, blocks, finite) for name, blocks in rec.items()}
        if count:
            ends = {name: (c.min(axis=-1), c.max(axis=-1)) for name, c in cols.items()}
            _sort_rows(list(cols.values()), os.cpu_count() or 1)
        for name, c in cols.items():
            shape = rec[name][0].shape[1:]
            stats = (*ends[name], *(_quantile(c, q) for q in QUANTILES)) if count else [np.full(len(c), np.nan) for _ in STATS]
            for stat, value in zip(STATS, stats):
                out[f"{name}/{stat}"] = np.asarray(value, dtype=np.float64).reshape(shape)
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
