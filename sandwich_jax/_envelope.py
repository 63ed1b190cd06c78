"""Ensemble envelopes of x, s, v, u over all draws on a decimated time grid.

Each chunk's recorded signals (draws x time points, already decimated in the scan) are reduced on
the host to min, max and the 5/50/95% quantiles over the chunk's finite draws, then discarded: the
memory is one chunk's worth, whatever n. Min and max merge exactly across chunks; the quantiles are
the draw-weighted mean of the chunks' quantiles (exact when the run is one chunk, and within the
sampling error of the quantile estimate otherwise).
"""

from __future__ import annotations

import dataclasses

import numpy as np

QUANTILES = (0.05, 0.5, 0.95)
STATS = ("min", "max", "q05", "q50", "q95")


@dataclasses.dataclass
class Envelope:
    t: np.ndarray  # (T,) seconds
    bands: dict  # {signal: {stat: (T,) or (T, n) for x}}
    draws: int  # finite draws that entered the envelope


class EnvelopeAccumulator:
    def __init__(self, dt_record: float):
        self.dt_record = dt_record
        self.count = 0
        self.sums: dict[str, np.ndarray] = {}

    @staticmethod
    def chunk_stats(rec: dict, finite: np.ndarray, m: int) -> dict:
        """Stats of one chunk's recorded signals over its first m draws that stayed finite."""
        out = {"count": np.array(int(finite.sum()))}
        for name, arr in rec.items():
            vals = np.asarray(arr[:m][finite], dtype=np.float64)
            if vals.shape[0] == 0:
                vals = np.full((1, *arr.shape[1:]), np.nan)
            qs = np.quantile(vals, QUANTILES, axis=0)
            for stat, value in zip(STATS, (vals.min(0), vals.max(0), *qs)):
                out[f"{name}/{stat}"] = value
        return out

    def add(self, stats: dict) -> None:
        c = int(stats["count"])
        if c == 0:
            return
        for key, value in stats.items():
            if key == "count":
                continue
            stat = key.split("/")[1]
            if key not in self.sums:
                self.sums[key] = value * c if stat.startswith("q") else value.copy()
            elif stat == "min":
                self.sums[key] = np.minimum(self.sums[key], value)
            elif stat == "max":
                self.sums[key] = np.maximum(self.sums[key], value)
            else:
                self.sums[key] = self.sums[key] + value * c
        self.count += c

    def result(self) -> Envelope | None:
        if not self.count:
            return None
        bands: dict = {}
        for key, value in self.sums.items():
            name, stat = key.split("/")
            bands.setdefault(name, {})[stat] = value / self.count if stat.startswith("q") else value
        n_t = next(iter(bands.values()))["min"].shape[0]
        return Envelope(t=np.arange(n_t) * self.dt_record, bands=bands, draws=self.count)
