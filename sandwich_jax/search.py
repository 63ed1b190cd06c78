"""Worst-case search over the uncertainty set (and optionally a box of initial states).

CMA-ES (the ``cma`` package, Hansen's reference implementation) proposes a population of unit
deviations z in [-1, 1]^P; the true parameters are ``nominal + spread * radius * z``; the whole
population is simulated in ONE batched, sharded call of the Monte Carlo engine; CMA-ES is told the
objective (width/eps, or the reaching time). CMA-ES fits: the objective is a black box that is
not differentiable (the law switches), the dimension is small (10-20), the domain is a box, and a
population maps to one batched call. The same budget of plain uniform draws is run alongside, so
the result says how much the search found beyond random sampling.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._config import SimConfig, check_int, check_positive, sim_config
from ._montecarlo import simulate_draws, trace_draws
from ._report import finite_reached, per_draw_arrays
from ._scenario import Scenario, check_positive_sets
from ._uncertain import flat_names, flat_nominal_radius, structure

OBJECTIVES = ("width", "reach_time")
FAILED = 1e3  # objective of a draw that never reached the layer or went non-finite: the worst


def objective_values(draws: dict, objective: str) -> np.ndarray:
    """width: max(width_upper/eps1_max, width_lower/eps2_max); reach_time: t_reach in s, from the
    per-draw arrays. Draws that never reached the layer, or failed, score FAILED (they break the
    guarantee outright)."""
    ok = finite_reached(draws["reached"], draws["nonfinite"])
    if objective == "width":
        value = draws["width_ratio"]
    elif objective == "reach_time":
        value = draws["t_reach"]
    else:
        raise ValueError(f"objective={objective!r} is invalid: use one of {OBJECTIVES}")
    return np.where(ok, value, FAILED).astype(np.float64)


@dataclasses.dataclass
class SearchResult:
    objective: str
    best_value: float
    best_params: dict  # {name: float}
    best_x0: list | None
    best_z: np.ndarray
    evaluations: int
    history: list  # [(evaluations so far, best so far)]
    random_best_value: float
    random_best_params: dict
    random_history: list
    settings: dict
    scenario: Scenario
    config: SimConfig  # how the population was simulated

    def replay(self):
        """The worst draw found, simulated alone with every signal recorded: (per-draw arrays, signals, t)."""
        params = structure(self.scenario.uncertain_params(), {k: np.array([v]) for k, v in self.best_params.items()})
        x0 = None if self.best_x0 is None else np.array([self.best_x0])
        return trace_draws(self.scenario, self.config, params, x0)

    def summary(self) -> dict:
        return {
            "objective": self.objective,
            "search_best": self.best_value,
            "random_best": self.random_best_value,
            "evaluations": self.evaluations,
            "best_params": self.best_params,
            "best_x0": self.best_x0,
            "random_best_params": self.random_best_params,
            "history": self.history,
            "random_history": self.random_history,
            "settings": self.settings,
        }


class _Problem:
    """Unit deviations -> true parameters (and x0) -> objective, one batched engine call."""

    def __init__(self, sc: Scenario, config: SimConfig, objective: str, spread: float, x0_box, devices):
        sets = sc.uncertain_params()
        self.sc, self.config, self.objective, self.devices = sc, config, objective, devices
        self.names = flat_names(sets)
        self.nominal, radius = flat_nominal_radius(sets)
        self.scale = spread * radius
        self.x0_box = None if x0_box is None else (np.asarray(x0_box[0], float), np.asarray(x0_box[1], float))
        self.dim = len(self.names) + (sc.order if x0_box is not None else 0)

    def decode(self, z: np.ndarray):
        """Flat true parameters {name: (k,)} and initial states (k, n) or None."""
        P = len(self.names)
        params = {name: self.nominal[j] + self.scale[j] * z[:, j] for j, name in enumerate(self.names)}
        x0 = None
        if self.x0_box is not None:
            lo, hi = self.x0_box
            x0 = lo + (z[:, P:] + 1.0) / 2.0 * (hi - lo)
        return params, x0

    def __call__(self, z: np.ndarray) -> np.ndarray:
        params, x0 = self.decode(z)
        metrics = simulate_draws(self.sc, self.config, structure(self.sc.uncertain_params(), params), x0, devices=self.devices)
        return objective_values(per_draw_arrays(metrics, self.config.n_steps, self.config.dt), self.objective)


def worst_case_search(
    scenario: Scenario,
    *,
    objective: str = "width",
    budget: int = 1024,
    popsize: int = 32,
    spread: float = 1.0,
    x0_box=None,
    seed: int = 0,
    config: SimConfig | None = None,
    t_final: float | None = None,
    dt: float | None = None,
    sigma0: float = 1.0,
    devices=None,
    progress=None,
) -> SearchResult:
    """Maximise ``objective`` over the uncertainty set scaled by ``spread`` (and over ``x0_box``,
    a pair (lo, hi) of initial states, if given) with CMA-ES, ``budget`` simulations in all; run
    the same number of uniform random draws for comparison.

    ``popsize`` members are simulated per call (a multiple of 16 x the device count wastes no
    padding); ``sigma0`` is the initial step in units of the box half-width (1.0: the first
    population is spread over the whole box). Measured on the Section 5 robot at spread 1.6, where
    20,000 uniform draws show no violation, budget 1024 found violations (width/eps 1.1-1.2) on
    every seed tried while the same budget of uniform draws did not.
    """
    import cma

    if objective not in OBJECTIVES:
        raise ValueError(f"objective={objective!r} is invalid: use one of {OBJECTIVES}")
    if not (isinstance(popsize, int) and popsize >= 4):
        raise ValueError(f"popsize={popsize!r} is invalid: CMA-ES needs an integer >= 4")
    if not (isinstance(budget, int) and budget >= popsize):
        raise ValueError(f"budget={budget!r} is invalid: give at least one population ({popsize}) of simulations")
    if x0_box is not None and (np.shape(x0_box) != (2, scenario.order) or np.any(np.asarray(x0_box[0]) > np.asarray(x0_box[1]))):
        raise ValueError(f"x0_box={x0_box!r} is invalid: give (lo, hi), each with {scenario.order} entries, lo <= hi")
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario={scenario!r} is invalid: build one with sj.paper_scenario or sj.make_scenario")
    config = sim_config(config, t_final, dt)
    check_positive("spread", spread)
    check_positive("sigma0", sigma0)
    check_int("seed", seed, minimum=0, maximum=2**32 - 2)
    check_positive_sets(scenario, spread)
    problem = _Problem(scenario, config, objective, spread, x0_box, devices)
    es = cma.CMAEvolutionStrategy(
        np.zeros(problem.dim), sigma0, {"bounds": [-1.0, 1.0], "popsize": popsize, "seed": seed + 1, "verbose": -9}
    )
    best_value, best_z, history, used = -np.inf, None, [], 0
    while used + popsize <= budget:
        z = np.clip(np.asarray(es.ask()), -1.0, 1.0)
        values = problem(z)
        es.tell(list(z), list(-values))  # CMA-ES minimises
        used += popsize
        j = int(np.argmax(values))
        if values[j] > best_value:
            best_value, best_z = float(values[j]), z[j].copy()
        history.append((used, best_value))
        if progress:
            progress(used, budget)

    rng = np.random.default_rng(seed)
    z_rand = rng.uniform(-1.0, 1.0, (used, problem.dim))
    values = problem(z_rand)  # the same budget of uniform draws, in one batched call
    running = np.maximum.accumulate(values)
    rand_history = [(int(m), float(running[m - 1])) for m in range(popsize, used + 1, popsize)]
    rand_best, rand_z = float(running[-1]), z_rand[int(np.argmax(values))]

    decode_one = lambda z: problem.decode(z[None, :])
    params, x0 = decode_one(best_z)
    rparams, _ = decode_one(rand_z)
    return SearchResult(
        objective=objective,
        best_value=best_value,
        best_params={k: float(v[0]) for k, v in params.items()},
        best_x0=None if x0 is None else [float(a) for a in x0[0]],
        best_z=best_z,
        evaluations=used,
        history=history,
        random_best_value=rand_best,
        random_best_params={k: float(v[0]) for k, v in rparams.items()},
        random_history=rand_history,
        scenario=scenario,
        config=config,
        settings={
            **dataclasses.asdict(config),
            "seed": seed,
            "spread": spread,
            "budget": budget,
            "popsize": popsize,
            "x0_box": None if x0_box is None else np.asarray(x0_box).tolist(),
            "sigma0": sigma0,
        },
    )
