"""The analyser's result: per-draw arrays (docs/design.md section 5), their true parameters, and the
summary over all draws (counts, quantiles of width/eps, worst draws, Clopper-Pearson bounds)."""

from __future__ import annotations

import dataclasses
import platform
from typing import Any

import numpy as np

from ._envelope import Envelope
from ._limitcycle import is_limit_cycle
from ._uncertain import is_int

PER_DRAW = (
    "reached",
    "t_reach",
    "width_upper",
    "width_lower",
    "eps1_max",
    "eps2_max",
    "violated",
    "forbidden_steps",
    "x_max",
    "nonfinite",
    "g_fail_steps",
    "width_ratio",
    "ds_max",
    "active_steps",
    "v_max",
    "u_mean_abs",
    "limit_cycle",
    "cycle_amplitude",
)
QUANTILE_LEVELS = (0.0, 0.5, 0.9, 0.99, 0.999, 1.0)
VIOLATION_OF = "a draw that reached the layer and stayed finite (counts: violated of finite_reached)"


def environment(devices: list | None = None) -> dict:
    """The versions and the machine a result is computed with, taken now: call it when the result
    is computed (the Report keeps it), not when it is read. ``devices``: the devices it ran on
    (all of this process's JAX devices if not given)."""
    import jax
    import jaxlib

    from ._version import __version__

    return {
        "sandwich_jax": __version__,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "device_count": jax.device_count() if devices is None else len(devices),
        **({} if devices is None else {"devices": [f"{d.platform}:{d.id}" for d in devices]}),
    }


def _check_counts(k, n, confidence) -> None:
    """ValueError (one line) unless k and n are integer counts 0 <= k <= n and confidence in (0, 1)."""
    if not (is_int(k) and is_int(n) and 0 <= k <= n):
        raise ValueError(f"k={k!r}, n={n!r} is invalid: give integer counts 0 <= k <= n (k events in n trials)")
    if isinstance(confidence, bool) or not (isinstance(confidence, (int, float, np.floating)) and 0 < confidence < 1):
        raise ValueError(f"confidence={confidence!r} is invalid: give a number in (0, 1)")


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """Exact one-sided upper confidence bound on a probability from k events in n trials."""
    from scipy.special import betaincinv  # the Beta quantile; imported here, not with the package (0.3 s)

    _check_counts(k, n, confidence)
    if n <= 0 or k >= n:
        return 1.0
    return float(betaincinv(k + 1, n - k, confidence))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided confidence interval for a probability from k events in n trials."""
    from scipy.special import betaincinv

    _check_counts(k, n, confidence)
    a = (1 - confidence) / 2
    lo = 0.0 if k <= 0 else float(betaincinv(k, n - k + 1, a))
    return lo, clopper_pearson_upper(k, n, 1 - a)


def finite_reached(reached, nonfinite):
    """The draws the layer's metrics describe: those that reached the layer and stayed finite."""
    return reached & ~nonfinite


def _width_ratio(width_upper, width_lower, eps1_max, eps2_max, ok) -> np.ndarray:
    """max(width_upper / eps1_max, width_lower / eps2_max) per draw; NaN where the draw never
    reached the layer or failed (its widths mean nothing then)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(width_upper / eps1_max, width_lower / eps2_max)
    return np.where(ok, ratio, np.nan).astype(np.float64)


def per_draw_arrays(metrics, n_steps: int, dt: float) -> dict[str, np.ndarray]:
    """The per-draw results of :data:`PER_DRAW` from the metrics carried in the scan (numpy arrays)."""
    m = metrics
    ok = finite_reached(m.reached, m.nonfinite)
    ratio = _width_ratio(m.width_upper, m.width_lower, m.eps1_max, m.eps2_max, ok)
    violated = ok & ((m.width_upper > m.eps1_max) | (m.width_lower > m.eps2_max))
    c = m.cycle
    amplitude = c.hi_b - c.lo_b
    return {
        "reached": m.reached,
        "t_reach": np.where(m.reached, m.k_reach * dt, np.nan),
        "width_upper": np.where(ok, m.width_upper, np.nan),
        "width_lower": np.where(ok, m.width_lower, np.nan),
        "eps1_max": m.eps1_max,
        "eps2_max": m.eps2_max,
        "violated": violated,
        "forbidden_steps": m.forbidden_steps,
        "x_max": m.x_max,
        "nonfinite": m.nonfinite,
        "g_fail_steps": m.g_fail_steps,
        "width_ratio": ratio,
        "ds_max": m.ds_max,
        "active_steps": m.active_steps,
        "v_max": m.v_max,
        "u_mean_abs": m.u_abs_sum / n_steps,
        "limit_cycle": is_limit_cycle(c.lo_a, c.hi_a, c.lo_b, c.hi_b, c.crossings) & ~m.nonfinite,
        "cycle_amplitude": np.where(np.isfinite(amplitude), amplitude, np.nan),
    }


def trace_kinds(worst: int, random: int) -> tuple:
    """What each traced draw is, in the order they are traced: the nominal one, the worst ones, random ones."""
    return ("nominal",) + ("worst",) * worst + ("random",) * random


@dataclasses.dataclass(frozen=True, eq=False)
class Traces:
    """Full trajectories of a few draws (the nominal one, the worst ones, random ones)."""

    t: np.ndarray  # (T,) s
    kinds: tuple  # per traced draw: "nominal", "worst" or "random" (trace_kinds)
    indices: np.ndarray  # draw index, -1 for the nominal draw
    params: dict  # {flat name: (k,)}
    signals: dict  # {"x": (k, T, n), "s", "eps1", "eps2", "s_min", "s_max", "v", "u", "mode": (k, T)}: TRUE x and s
    per_draw: dict  # per traced draw, the arrays of PER_DRAW

    @property
    def labels(self) -> tuple:
        """For legends and titles: "nominal", "worst #1 (draw 17)", "random (draw 4)"."""
        out, worst = [], 0
        for kind, i in zip(self.kinds, self.indices.tolist()):
            worst += kind == "worst"
            out.append({"nominal": "nominal", "worst": f"worst #{worst} (draw {i})"}.get(kind, f"random (draw {i})"))
        return tuple(out)


def _finite_or_none(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _quantiles(values: np.ndarray) -> dict:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {}
    q = np.quantile(values, QUANTILE_LEVELS)
    names = ["min", "q50", "q90", "q99", "q999", "max"]
    return {name: float(v) for name, v in zip(names, q)}


@dataclasses.dataclass(frozen=True, eq=False)
class Report:
    """Result of :func:`run_montecarlo`, built once and frozen. Per-draw numpy arrays of shape (n,)
    (x_max: (n, order)):

    reached, t_reach (s, NaN if never), width_upper = max s(t) and width_lower = max -s(t) after
    reaching (the TRUE s), eps1_max, eps2_max, violated, forbidden_steps, x_max, nonfinite,
    g_fail_steps (samples where g_m <= 0 over Q x P: Assumption 2.1 failed), and
    derived: width_ratio = max(width_upper/eps1_max, width_lower/eps2_max), ds_max (the measured
    sampling allowance max |s_k - s_{k-1}|), active_steps (samples with v != 0), v_max, u_mean_abs,
    limit_cycle (a persistent oscillation of x1 over the last quarter, see _limitcycle) and
    cycle_amplitude (the range of x1 over the last quarter).
    ``params``: {flat name: (n,)} true parameters of each draw (b_r1, b_r2, ... for vectors).
    ``sj.replay(report, i)`` re-simulates draw i alone.
    """

    scenario: Any
    settings: Any  # the MonteCarloSettings of the run
    reached: np.ndarray
    t_reach: np.ndarray
    width_upper: np.ndarray
    width_lower: np.ndarray
    eps1_max: np.ndarray
    eps2_max: np.ndarray
    violated: np.ndarray
    forbidden_steps: np.ndarray
    x_max: np.ndarray
    nonfinite: np.ndarray
    g_fail_steps: np.ndarray
    width_ratio: np.ndarray
    ds_max: np.ndarray
    active_steps: np.ndarray
    v_max: np.ndarray
    u_mean_abs: np.ndarray
    limit_cycle: np.ndarray
    cycle_amplitude: np.ndarray
    params: dict
    envelope: Envelope | None = None
    traces: Traces | None = None
    timing: dict = dataclasses.field(default_factory=dict)
    environment: dict = dataclasses.field(default_factory=dict)  # environment() when the run was simulated
    certificate: dict | None = None  # Certificate.summary() of the same scenario and dt, if one was given

    def wider_than_certified(self) -> np.ndarray:
        """Per draw: a certified layer [-lam2, lam1] exceeded by a finite draw that reached the layer
        and stayed inside the certified region. Always all False unless the certificate or the
        engine is wrong: the certificate is a proof for every parameter in its set."""
        cert = self.certificate
        if not cert or cert["status"] != "certified":
            return np.zeros(self.n, bool)
        lo, hi = (np.asarray(b, float) for b in cert["region"])
        inside = np.all(self.x_max <= np.minimum(-lo, hi), axis=1)
        with np.errstate(invalid="ignore"):
            wider = (self.width_upper > cert["lam1"]) | (self.width_lower > cert["lam2"])
        return wider & inside & finite_reached(self.reached, self.nonfinite)

    @property
    def n(self) -> int:
        return int(self.reached.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """Every per-draw array, by name."""
        return {k: getattr(self, k) for k in PER_DRAW}

    @property
    def failed(self) -> np.ndarray:
        """Any guarantee broken: not reached, layer width exceeded, forbidden region, non-finite, or
        Assumption 2.1 (g_m > 0 over Q x P) failed at some sample."""
        return ~self.reached | self.violated | (self.forbidden_steps > 0) | self.nonfinite | (self.g_fail_steps > 0)

    def worst(self, k: int = 5) -> list[dict]:
        """The k draws with the largest width/eps, with their true parameters."""
        ratio = np.where(np.isfinite(self.width_ratio), self.width_ratio, -np.inf)
        idx = np.argsort(-ratio, kind="stable")[:k]
        out = []
        for i in idx:
            if not np.isfinite(self.width_ratio[i]):
                break
            out.append(
                {
                    "draw": int(i),
                    "width_ratio": float(self.width_ratio[i]),
                    "width_upper": float(self.width_upper[i]),
                    "width_lower": float(self.width_lower[i]),
                    "eps1_max": float(self.eps1_max[i]),
                    "eps2_max": float(self.eps2_max[i]),
                    "ds_max": float(self.ds_max[i]),
                    "forbidden_steps": int(self.forbidden_steps[i]),
                    "params": {name: float(v[i]) for name, v in self.params.items()},
                }
            )
        return out

    def counts(self) -> dict:
        """How many draws reached the layer, violated it, entered the forbidden region, failed.

        The failure classes do not mix: ``violated`` counts finite draws that reached the layer
        (``finite_reached`` of them);
        ``nonfinite`` (diverged) counts NaN/inf/|x| > 1e6; ``g_assumption_failed`` counts draws where
        g_m <= 0 over Q x P at some sample (Assumption 2.1; the law is undefined there, so such a
        draw usually diverges too); ``not_reached`` counts draws that never entered the layer."""
        ok = finite_reached(self.reached, self.nonfinite)
        beyond = ok & ((self.width_upper > self.eps1_max + self.ds_max) | (self.width_lower > self.eps2_max + self.ds_max))
        return {
            "draws": self.n,
            "reached": int(self.reached.sum()),
            "finite_reached": int(ok.sum()),
            "not_reached": int((~self.reached).sum()),
            "violated": int(self.violated.sum()),
            "violated_upper": int((ok & (self.width_upper > self.eps1_max)).sum()),
            "violated_lower": int((ok & (self.width_lower > self.eps2_max)).sum()),
            "violated_beyond_sampling_allowance": int(beyond.sum()),
            "forbidden_draws": int((self.forbidden_steps > 0).sum()),
            "forbidden_steps": int(self.forbidden_steps.sum()),
            "nonfinite": int(self.nonfinite.sum()),
            "g_assumption_failed": int((self.g_fail_steps > 0).sum()),
            "limit_cycles": int(self.limit_cycle.sum()),
            "failed_any": int(self.failed.sum()),
            "wider_than_certified": int(self.wider_than_certified().sum()),
        }

    def summary(self) -> dict:
        """Everything a reader needs to judge the run and to rerun it; JSON-serialisable."""
        ok = finite_reached(self.reached, self.nonfinite)
        counts = self.counts()
        n_steps = self.settings.config.n_steps
        timing = {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in self.timing.items()}
        return {
            "scenario": self.scenario.describe(),
            "settings": self.settings.as_dict(),
            "counts": counts,
            # Each bound is over the draws it describes: a violation is only defined for a draw that
            # reached the layer and stayed finite (1 when there is none), a failure for any draw.
            "violation_probability_upper95": clopper_pearson_upper(counts["violated"], counts["finite_reached"]),
            "violation_probability_of": VIOLATION_OF,
            "failure_probability_upper95": clopper_pearson_upper(counts["failed_any"], self.n),
            "failure_probability_of": "any draw (counts: failed_any of draws)",
            "width_ratio": _quantiles(self.width_ratio),
            "width_upper": _quantiles(self.width_upper.astype(float)),
            "width_lower": _quantiles(self.width_lower.astype(float)),
            "width_upper_over_eps1": _quantiles(np.where(ok, self.width_upper / self.eps1_max, np.nan)),
            "width_lower_over_eps2": _quantiles(np.where(ok, self.width_lower / self.eps2_max, np.nan)),
            "eps1_max": _quantiles(self.eps1_max.astype(float)),
            "sampling_allowance_ds_max": _quantiles(np.where(ok, self.ds_max, np.nan).astype(float)),
            "t_reach_s": _quantiles(self.t_reach.astype(float)),
            "active_fraction": _quantiles(self.active_steps / n_steps),
            "forbidden_fraction": _quantiles(self.forbidden_steps / n_steps),
            "v_max": _quantiles(self.v_max.astype(float)),
            "u_mean_abs": _quantiles(self.u_mean_abs.astype(float)),
            "x_max": [_quantiles(self.x_max[:, i].astype(float)) for i in range(self.x_max.shape[1])],
            "worst": self.worst(5),
            "certificate": self.certificate,
            "timing": timing,
            "environment": self.environment,
        }
