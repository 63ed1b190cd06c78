"""Sweeps of the Monte Carlo analyser over one setting: where does each guarantee stop holding?

(a) ``spread``: true parameters further and further outside the design set (same controller);
(b) ``rho``: the design uncertainty itself, the controller redesigned for each value, up to where
    the law stops being defined (rho -> 1 makes mu^min, nu^min -> 0);
(c) ``dt``: the control period, to see the measured width approach its limit as dt -> 0.
Every point is one ``run_montecarlo`` call with the same seed, so the same unit draws are reused.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._config import Recording, SimConfig, sim_config
from ._montecarlo import run_montecarlo
from ._report import clopper_pearson_interval
from ._scenario import Scenario, paper_scenario

SWEEPS = ("spread", "rho", "dt")
DEFAULT_VALUES = {
    "spread": (1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0),
    "rho": (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95),
    "dt": (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2),
}


def _scenario_for(design, rho: float, what: str) -> Scenario:
    """The scenario of one sweep point: ``design`` is an actuator name (the Section 5 scenario with
    that actuator), a Scenario (its own rho is kept: not for the rho sweep), or a function
    ``rho -> Scenario`` (any plant and controller, redesigned for each rho)."""
    if isinstance(design, str):
        return paper_scenario(design, rho=rho)
    if isinstance(design, Scenario):
        if what == "rho":
            raise ValueError(
                "the rho sweep redesigns the controller for each rho: give design as an actuator name or a function rho -> Scenario"
            )
        return design
    if callable(design):
        return design(rho)
    raise ValueError(f"design={design!r} is invalid: give an actuator name, an sj.Scenario, or a function rho -> Scenario")


def sweep_point(
    design,
    what: str,
    value: float,
    *,
    n: int,
    seed: int = 0,
    config: SimConfig | None = None,
    t_final: float | None = None,
    dt: float | None = None,
    spread: float = 1.0,
    rho: float = 0.15,
) -> dict:
    """One Monte Carlo at ``what = value`` (the other settings as given); a row of the sweep table.

    ``design``: "backlash" | "deadzone" (Section 5), an ``sj.Scenario``, or a function
    ``rho -> Scenario`` (a user's plant or controller; needed for the rho sweep).
    """
    if what not in SWEEPS:
        raise ValueError(f"what={what!r} is invalid: use one of {SWEEPS}")
    config = sim_config(config, t_final, dt)
    settings = {"spread": spread, "rho": rho, "dt": config.dt, what: value}
    sc = _scenario_for(design, settings["rho"], what)
    config = dataclasses.replace(config, dt=settings["dt"])
    r = run_montecarlo(sc, n, seed=seed, config=config, spread=settings["spread"], recording=Recording(0, 0, 0))
    c = r.counts()
    lo, hi = clopper_pearson_interval(c["violated"], n)
    ratio = r.width_ratio[np.isfinite(r.width_ratio)]
    q = lambda p: float(np.quantile(ratio, p)) if ratio.size else None
    with np.errstate(invalid="ignore", divide="ignore"):
        allowance = np.nanmedian(np.where(r.reached, r.ds_max / r.eps1_max, np.nan))
    return {
        "actuator": sc.actuator.name,
        "controller": sc.controller.name,
        "what": what,
        "value": value,
        **settings,
        "n": n,
        **{
            k: c[k]
            for k in ("violated", "violated_beyond_sampling_allowance", "not_reached", "forbidden_draws", "nonfinite", "limit_cycles")
        },
        "p_violation": c["violated"] / n,
        "p_violation_lo95": lo,
        "p_violation_hi95": hi,
        "width_ratio_q50": q(0.5),
        "width_ratio_q90": q(0.9),
        "width_ratio_max": q(1.0),
        "allowance_over_eps_q50": float(allowance),
        "eps1_max": float(np.max(r.eps1_max)),
    }


def run_sweep(what: str, values=None, designs=("backlash", "deadzone"), *, n: int = 2000, progress=None, **kw) -> list[dict]:
    """Rows of a sweep of ``what`` over ``values`` (default: DEFAULT_VALUES) for each design (see
    :func:`sweep_point`; default: the Section 5 scenario with each actuator)."""
    if what not in SWEEPS:
        raise ValueError(f"what={what!r} is invalid: use one of {SWEEPS}")
    values = DEFAULT_VALUES[what] if values is None else values
    if isinstance(designs, str) or not designs:
        raise ValueError(f"designs={designs!r} is invalid: give a non-empty sequence of designs, e.g. ('backlash', 'deadzone')")
    try:
        values = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"values={values!r} is invalid: give a non-empty sequence of numbers") from None
    ok, words = ((lambda v: v >= 0), ">= 0") if what == "rho" else ((lambda v: v > 0), "> 0")
    if not values or not all(math.isfinite(v) and ok(v) for v in values):  # every value before the first run
        raise ValueError(f"values={values!r} is invalid: give a non-empty sequence of finite numbers {words} for {what}")
    rows = []
    for design in designs:
        for v in values:
            rows.append(sweep_point(design, what, float(v), n=n, **kw))
            if progress:
                progress(rows[-1])
    return rows
