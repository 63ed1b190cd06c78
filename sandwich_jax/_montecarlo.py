"""The Monte Carlo driver: draws in chunks, each chunk sharded over the devices (of every process
under ``jax.distributed``), per-draw results assembled on the host into a frozen :class:`Report`.

Draw i's true parameters come from ``fold_in(key(seed), i)``, and every draw is simulated
independently, so per-draw results do not depend on the chunk size, the number of devices or of
processes, or how the chunks are split between job-array tasks (docs/design.md section 9).

Data path: settings (:func:`plan_montecarlo`) -> draws (``unit_draws``, one compiled program
-> ``true_from_unit`` inside the compiled chunk)
-> closed-loop scan (``_engine``) -> per-draw arrays and envelope statistics per chunk (saved as a
checkpoint when asked) -> traces of a few draws -> Report.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import os
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from . import _envelope
from ._config import Recording, SimConfig, check_int, check_positive, sim_config
from ._cost import memory_problem
from ._devices import DRAWS, draw_devices, draw_mesh, gather, gathered, is_writer, row_blocks, share_from_writer, to_global
from ._engine import run_batch
from ._fingerprint import differences, fingerprint, program_hash, provenance
from ._io import atomic_savez, atomic_write_json
from ._report import PER_DRAW, Report, Traces, environment, per_draw_arrays, trace_kinds
from ._scenario import Scenario, check_positive_sets
from ._uncertain import SAMPLINGS, flat_names, flat_nominal_radius, flatten, n_coefficients, structure, true_from_unit, unit_draws

DEFAULT_CHUNK = 16384  # draws per chunk on CPUs: large enough to amortise each scan step over the batch
GPU_CHUNK_PER_DEVICE = 262144  # an accelerator needs far more draws in flight to fill its cores
MAX_TRACE_POINTS = 20000
LANES = 16


@dataclasses.dataclass(frozen=True)
class MonteCarloSettings:
    """Every setting needed to rerun a Monte Carlo (recorded in the summary)."""

    n: int
    seed: int
    spread: float
    sampling: str
    chunk_size: int
    config: SimConfig
    recording: Recording

    @staticmethod
    def default_chunk(n: int, devices=None, cpu_cap: int = DEFAULT_CHUNK) -> int:
        """Draws per chunk by default for ``n`` draws on ``devices`` (``sj.draw_devices``): the
        fewest balanced chunks of at most ``cpu_cap`` draws on CPUs, or of the accelerators' cap."""
        return balanced_chunk(n, chunk_cap(draw_devices(devices), cpu_cap))

    def memory_problem(self, devices=None) -> str | None:
        """Why a run of these settings that holds all its n draws (``run_montecarlo``, not one
        job-array task) does not fit in the memory available now, or None."""
        c = self.config
        return memory_problem(self.n, min(self.n, self.chunk_size), c.n_steps, c.substeps, c.dtype, len(draw_devices(devices)))

    def as_dict(self) -> dict:
        """Flat and JSON-safe: n, seed, the SimConfig fields, spread, sampling, chunk size, recording."""
        c, r = self.config, self.recording
        return {
            "n": self.n,
            "seed": self.seed,
            "t_final": c.t_final,
            "dt": c.dt,
            "substeps": c.substeps,
            "spread": self.spread,
            "sampling": self.sampling,
            "dtype": c.dtype,
            "chunk_size": self.chunk_size,
            "envelope_points": r.envelope_points,
            "traces": r.traces,
            "worst": r.worst,
        }

    @classmethod
    def from_dict(cls, d: dict) -> MonteCarloSettings:
        """The settings of ``as_dict()`` (as read back from a summary.json)."""
        config = SimConfig(t_final=d["t_final"], dt=d["dt"], substeps=d["substeps"], dtype=d["dtype"])
        recording = Recording(envelope_points=d["envelope_points"], traces=d["traces"], worst=d["worst"])
        return cls(d["n"], d["seed"], d["spread"], d["sampling"], d["chunk_size"], config, recording)

    def provenance(self, sc: Scenario) -> dict:
        """What the per-chunk results depend on (see _fingerprint): the settings that enter the
        simulation (not traces or worst, which do not change a chunk), the scenario, the traced
        program of a chunk, the package's code and the JAX version."""
        settings = {k: v for k, v in self.as_dict().items() if k not in ("traces", "worst")}
        points = self.recording.envelope_points
        program = _program_hash(sc, self.config, "envelope" if points else None, _record_every(self.config, points), self.sampling)
        return provenance(settings, sc.describe(), program)

    def fingerprint(self, sc: Scenario) -> str:
        return fingerprint(self.provenance(sc))


def chunk_cap(devices, cpu: int = DEFAULT_CHUNK) -> int:
    """The most draws per chunk by default on ``devices``: ``cpu`` on CPUs (whose devices share
    one machine's caches and memory), otherwise GPU_CHUNK_PER_DEVICE per accelerator of this
    process (a run over several processes gathers each chunk's outputs onto every device, and a
    262,144-draw chunk records 1.3 GB of envelope signals)."""
    if all(d.platform == "cpu" for d in devices):
        return cpu
    return GPU_CHUNK_PER_DEVICE * max(1, sum(d.process_index == jax.process_index() for d in devices))


def balanced_chunk(n: int, cap: int = DEFAULT_CHUNK) -> int:
    """Draws per chunk by default: the fewest chunks of at most ``cap`` draws, balanced."""
    return -(-n // -(-n // cap))


MAX_DRAWS = 2**31 - 2**20  # draw indices are int32 (a padded chunk must still fit)


def plan_montecarlo(
    scenario: Scenario,
    n: int,
    *,
    config: SimConfig | None = None,
    recording: Recording | None = None,
    seed: int = 0,
    spread: float = 1.0,
    sampling: str = "uniform",
    chunk_size: int | None = None,
    devices=None,
) -> MonteCarloSettings:
    """Check every setting of a Monte Carlo before any compilation; return the resolved settings.

    The chunk size defaults to balanced chunks of at most ``chunk_cap(devices)`` draws (16,384 on
    CPUs, 262,144 per accelerator) and is rounded up to a multiple of 16 x the device count (an
    odd per-device batch ran the loop 2x slower on the CPU).
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario={scenario!r} is invalid: build one with sj.paper_scenario or sj.make_scenario")
    for name, v, kind in (("config", config, SimConfig), ("recording", recording, Recording)):
        if v is not None and not isinstance(v, kind):
            raise ValueError(f"{name}={v!r} is invalid: give an sj.{kind.__name__} (or None for its defaults)")
    if isinstance(n, (int, np.integer)) and n > MAX_DRAWS:
        raise ValueError(f"n={n} is too large: at most {MAX_DRAWS} draws per Monte Carlo (draw indices are int32)")
    check_int("n", n)
    check_int("seed", seed, minimum=0, maximum=2**32 - 1)
    check_positive("spread", spread)
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling={sampling!r} is invalid: use one of {SAMPLINGS}")
    check_positive_sets(scenario, spread)
    devs = draw_devices(devices)
    if chunk_size is None:
        chunk_size = MonteCarloSettings.default_chunk(n, devs)
    check_int("chunk_size", chunk_size)
    ndev = len(devs)
    chunk_size = -(-chunk_size // (LANES * ndev)) * (LANES * ndev)
    return MonteCarloSettings(
        n=int(n),
        seed=int(seed),
        spread=float(spread),
        sampling=sampling,
        chunk_size=int(chunk_size),
        config=config or SimConfig(),
        recording=recording or Recording(),
    )


def _record_every(config: SimConfig, points: int) -> int:
    return max(1, config.n_steps // points) if points else 1


def _chunk_program(sc: Scenario, cfg: SimConfig, record: str | None, every: int):
    """(unit deviations z, spread) -> (true params, metrics, recorded signals), on one device."""
    dtype = jnp.dtype(cfg.dtype)
    sets = sc.uncertain_params()

    def chunk(z, spread):
        p = true_from_unit(sets, z, spread=spread, dtype=dtype)
        metrics, rec = run_batch(sc, cfg, p, None, record, every)
        return p, metrics, rec

    return chunk


def _unit_program(n_params: int, sampling: str):
    """(seed, draw indices) -> unit deviations z of the draws (``unit_draws``), on one device."""
    return lambda seed, indices: unit_draws(jax.random.key(seed), indices, n_params, sampling)


@functools.lru_cache(maxsize=32)
def _program_hash(sc: Scenario, cfg: SimConfig, record: str | None, every: int, sampling: str) -> str:
    """The hash of the jaxpr of one chunk of LANES draws, its draws included (the same program at
    every chunk size)."""
    dtype = jnp.dtype(cfg.dtype)
    args = (jnp.uint32(0), jnp.asarray(1.0, dtype), jnp.arange(LANES, dtype=jnp.int32))
    unit, chunk = _unit_program(n_coefficients(sc.uncertain_params()), sampling), _chunk_program(sc, cfg, record, every)
    return program_hash(lambda seed, spread, indices: chunk(unit(seed, indices), spread), *args)


@functools.lru_cache(maxsize=32)
def _unit_fn(n_params: int, sampling: str, devices: tuple):
    """Compiled and sharded over ``devices``: :func:`_unit_program`. It is a program of its own
    (the draws stay on their devices) because it depends on no scenario: threefry took half the
    compile time of a chunk, and one compiled draw now serves every scenario with as many
    coefficients, at every setting."""
    mesh = draw_mesh(list(devices))
    sharded = jax.shard_map(_unit_program(n_params, sampling), mesh=mesh, in_specs=(P(), P(DRAWS)), out_specs=P(DRAWS), check_vma=False)
    return jax.jit(sharded)


@functools.lru_cache(maxsize=32)
def _chunk_fn(sc: Scenario, cfg: SimConfig, record: str | None, every: int, devices: tuple):
    """Compiled and sharded over ``devices``: :func:`_chunk_program`."""
    mesh = draw_mesh(list(devices))
    sharded = jax.shard_map(
        _chunk_program(sc, cfg, record, every), mesh=mesh, in_specs=(P(DRAWS), P()), out_specs=P(DRAWS), check_vma=False
    )
    return jax.jit(sharded, out_shardings=gathered(mesh)), NamedSharding(mesh, P(DRAWS))


@functools.lru_cache(maxsize=32)
def _explicit_fn(sc: Scenario, cfg: SimConfig, record: str | None, every: int, devices: tuple):
    """Compiled: explicit true params and initial states -> (metrics, recorded signals), sharded."""
    mesh = draw_mesh(list(devices))
    run = lambda p, x0: run_batch(sc, cfg, p, x0, record, every)
    sharded = jax.shard_map(run, mesh=mesh, in_specs=P(DRAWS), out_specs=P(DRAWS), check_vma=False)
    return jax.jit(sharded, out_shardings=gathered(mesh)), NamedSharding(mesh, P(DRAWS))


def _simulate_explicit(sc: Scenario, config: SimConfig, params: dict, x0, record, every, devices):
    """k draws with given structured true parameters and initial states, one batched sharded call.
    The batch is padded to a multiple of 16 x the device count with copies of the first draw,
    which are dropped again."""
    devs = tuple(draw_devices(devices))
    dtype = jnp.dtype(config.dtype)
    k = len(np.asarray(next(iter(params.values()))))
    x0 = np.broadcast_to(np.asarray(sc.x0 if x0 is None else x0, float), (k, sc.order))
    m = -(-k // (LANES * len(devs))) * LANES * len(devs)
    pad = lambda a: np.concatenate([a, np.repeat(a[:1], m - k, axis=0)]) if m > k else a
    fn, sharding = _explicit_fn(sc, config, record, every, devs)
    p = {name: to_global(sharding, pad(np.asarray(v, dtype))) for name, v in params.items()}
    metrics, rec = gather(fn(p, to_global(sharding, pad(x0).astype(dtype))))
    cut = lambda tree: jax.tree.map(lambda a: a[:k], tree)
    return cut(metrics), None if rec is None else cut(rec)


def simulate_draws(scenario: Scenario, config: SimConfig, params: dict, x0=None, *, devices=None):
    """A batch of explicit draws, sharded over the devices: their :class:`sj.Metrics` (numpy arrays,
    leading axis k).

    ``params``: structured true parameters {name: (k,) or (k, size)}, as :func:`sj.maths.sample_true`
    returns them; ``x0``: (k, n) initial states or None (the scenario's).
    """
    return _simulate_explicit(scenario, config, params, x0, None, 1, devices)[0]


def trace_draws(sc: Scenario, config: SimConfig, params: dict, x0=None, *, points: int = MAX_TRACE_POINTS, devices=None):
    """Re-simulate draws with given structured true parameters (and initial states), recording every
    signal: ``(per-draw arrays, signals {name: (k, T, ...)}, t (T,))``."""
    every = _record_every(config, points)
    metrics, rec = _simulate_explicit(sc, config, params, x0, "trace", every, devices)
    t = np.arange(rec["s"].shape[1]) * every * config.dt
    return per_draw_arrays(metrics, config.n_steps, config.dt), rec, t


def replay(report: Report, draw: int, *, points: int = MAX_TRACE_POINTS):
    """Draw ``draw`` of a finished run, re-simulated alone from its recorded true parameters with
    every signal recorded: ``(per-draw values, signals, t)``, the values scalars (``values["ds_max"]``
    equals ``report.ds_max[draw]``) and the signals of that draw, ``{name: (T, ...)}``."""
    if not isinstance(report, Report):
        raise ValueError(f"report=<{type(report).__name__}> is invalid: give the sj.Report of sj.run_montecarlo (or of sj.load_report)")
    check_int("draw", draw, minimum=0, maximum=report.n - 1)
    check_int("points", points)
    sets = report.scenario.uncertain_params()
    params = structure(sets, {k: v[[draw]] for k, v in report.params.items()})
    per_draw, signals, t = trace_draws(report.scenario, report.settings.config, params, points=points)
    alone = lambda arrays: {k: v[0] for k, v in arrays.items()}
    return alone(per_draw), alone(signals), t


class ChunkResult(NamedTuple):
    """One chunk's results on the host: per-draw arrays (PER_DRAW), the true parameters by flat
    name, and the envelope statistics of its recorded signals (or None)."""

    draws: dict
    params: dict
    envelope: dict | None


def _chunk_result(sc: Scenario, s: MonteCarloSettings, out, m: int) -> ChunkResult:
    p, metrics, rec = out
    first = lambda tree: jax.tree.map(lambda a: a[:m], gather(tree))
    draws = per_draw_arrays(first(metrics), s.config.n_steps, s.config.dt)
    params = flatten(sc.uncertain_params(), first(p))
    env = None
    if rec is not None:  # the recorded signals read in place, not gathered
        env = _envelope.chunk_stats({name: row_blocks(a, m) for name, a in rec.items()}, ~draws["nonfinite"])
    return ChunkResult(draws, params, env)


def _chunks(
    sc: Scenario, s: MonteCarloSettings, devices: tuple, ckpt, timing: dict, starts: list[int]
) -> Iterator[tuple[int, ChunkResult]]:
    """The (start, result) of the chunks that begin at ``starts``, saved ones from the checkpoint
    first, the others simulated, the next chunk running on the devices while the host takes in the
    last one."""
    saved = ckpt.load_all(starts) if ckpt else {}
    for start, result in saved.items():
        timing["chunks_resumed"] += 1
        yield start, result
    todo = [start for start in starts if start not in saved]
    if not todo:
        return
    points = s.recording.envelope_points
    fn, sharding = _chunk_fn(sc, s.config, "envelope" if points else None, _record_every(s.config, points), devices)
    n_p = n_coefficients(sc.uncertain_params())
    seed = jnp.asarray(s.seed, jnp.uint32)
    spread = jnp.asarray(s.spread, jnp.dtype(s.config.dtype))
    indices = lambda start: to_global(sharding, np.arange(start, start + s.chunk_size, dtype=np.int32))
    t0 = time.perf_counter()
    unit = _unit_fn(n_p, s.sampling, devices).lower(seed, indices(0)).compile()  # once, outside the timed loop
    compiled = fn.lower(jax.ShapeDtypeStruct((s.chunk_size, n_p), jnp.float32, sharding=sharding), spread).compile()
    timing["compile_s"] = time.perf_counter() - t0
    run = lambda start: compiled(unit(seed, indices(start)), spread)  # asynchronous: returns before the chunk is done
    t0, c0 = time.perf_counter(), time.process_time()
    pending = run(todo[0])
    for j, start in enumerate(todo):
        out = pending
        if j + 1 < len(todo):
            pending = run(todo[j + 1])
        result = _chunk_result(sc, s, out, min(s.chunk_size, s.n - start))
        if ckpt:
            ckpt.save(start, result)
        timing["simulate_s"] = time.perf_counter() - t0
        timing["simulate_cpu_s"] = time.process_time() - c0  # every thread's CPU time over the same span
        timing["draws_simulated"] += len(result.draws["reached"])
        yield start, result


def chunk_starts(s: MonteCarloSettings, shard: tuple[int, int] = (0, 1)) -> list[int]:
    """The first draw of every chunk of job-array task ``shard = (i, k)``: chunks i, i + k, ..."""
    i, k = shard
    return list(range(0, s.n, s.chunk_size))[i::k]


def worst_traced(s: MonteCarloSettings) -> int:
    """How many worst draws a run traces (the failed ones first, then the widest): Recording.worst,
    at most n."""
    return min(s.recording.worst, s.n)


def _select_traced(draws: dict, params: dict, s: MonteCarloSettings, sc: Scenario):
    """Which draws to trace: the nominal one, the worst ones, and k random ones:
    (their kinds, draw indices with -1 for the nominal draw, flat params of the selection)."""
    ratio = draws["width_ratio"]
    order = np.argsort(-np.where(np.isfinite(ratio), ratio, -np.inf), kind="stable")
    failed = np.flatnonzero(draws["nonfinite"] | ~draws["reached"])
    k_worst, k_random = worst_traced(s), s.recording.traces
    worst = list(dict.fromkeys([*failed[:k_worst].tolist(), *order[:k_worst].tolist()]))[:k_worst]
    rng = np.random.default_rng(s.seed)
    rest = np.setdiff1d(np.arange(s.n), worst)
    rand = rng.choice(rest, size=min(k_random, rest.size), replace=False).tolist() if rest.size else []
    indices = np.array([-1] + worst + rand, dtype=np.int64)
    return trace_kinds(len(worst), len(rand)), indices, traced_params(sc, params, indices)


def traced_params(sc: Scenario, params: dict, indices: np.ndarray) -> dict:
    """The flat true parameters of the traced draws: the nominal ones for index -1 (first)."""
    sets = sc.uncertain_params()
    nominal = dict(zip(flat_names(sets), flat_nominal_radius(sets)[0]))
    return {k: np.concatenate([[nominal[k]], params[k][indices[1:]]]) for k in params}


def run_montecarlo(
    scenario: Scenario,
    n: int,
    *,
    config: SimConfig | None = None,
    recording: Recording | None = None,
    seed: int = 0,
    t_final: float | None = None,
    dt: float | None = None,
    spread: float = 1.0,
    sampling: str = "uniform",
    devices=None,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    certificate=None,
) -> Report:
    """Simulate ``n`` draws of the true parameters inside the uncertainty sets (scaled by ``spread``).

    Args:
      scenario: from ``sj.paper_scenario`` or ``sj.make_scenario``.
      n: number of draws. seed: fixes every draw (draw i uses ``fold_in(key(seed), i)``).
      config: an ``sj.SimConfig`` (t_final, dt, substeps, dtype). Default: 10 s at dt = 1e-3, RK4
        one substep, float32 (float64 under jax_enable_x64).
      t_final, dt: seconds simulated and the control period, the short form of
        ``config=sj.SimConfig(t_final, dt)`` for the other fields at their defaults (give them
        here or in ``config``, not both).
      recording: an ``sj.Recording`` (envelope_points, traces, worst). Default: envelopes on 250
        points, the nominal and 3 worst draws traced.
      spread: 1.0 draws inside the design sets, > 1 further out (stress test).
      sampling: "uniform" inside the box, or "vertices" (random corners).
      devices: None (every device of every process; on a CPU one per core), an int (the first k
        of each process) or a list.
      chunk_size: draws per compiled call (default: balanced chunks of at most 16,384 on CPUs,
        262,144 per accelerator), rounded up to a multiple of 16 x the device count.
      progress: called as ``progress(draws_done, n)`` after each chunk.
      checkpoint_dir: if given, each finished chunk is saved there atomically and a rerun with the
        same settings, scenario, plant, actuator and controller program, package code and JAX resumes from the
        saved chunks (an interrupted run loses only the chunk in flight); saved chunks of anything
        else are deleted with a warning saying what differs, damaged ones are simulated again.
        Under jax.distributed, process 0 alone reads and writes it.
      certificate: an ``sj.certify(scenario, dt=dt, spread=...)`` result for THIS scenario, the
        same dt and a spread at least this run's: the Report then holds it and counts the draws
        wider than the certified layer (``counts()["wider_than_certified"]``, always 0 unless the
        certificate or the engine is wrong).

    Returns a frozen :class:`Report` with per-draw arrays of shape (n,), the true parameters,
    envelopes, traces, and ``summary()``.
    """
    s, devs = resolve_run(
        scenario,
        n,
        devices,
        config=config,
        recording=recording,
        seed=seed,
        spread=spread,
        sampling=sampling,
        chunk_size=chunk_size,
        t_final=t_final,
        dt=dt,
    )
    _check_certificate(certificate, scenario, s.config, s.spread)
    if problem := s.memory_problem(devs):
        raise ValueError(problem)
    wall0 = time.perf_counter()
    ckpt = Checkpoint(checkpoint_dir, s.provenance(scenario)) if checkpoint_dir is not None else None
    timing = new_timing(s)
    by_start = simulate_chunks(scenario, s, devs, ckpt, timing, chunk_starts(s), progress)
    return assemble_report(scenario, s, by_start, devs, timing, wall0, certificate)


def resolve_run(
    scenario,
    n,
    devices=None,
    *,
    config=None,
    recording=None,
    t_final=None,
    dt=None,
    **kw,
):
    """The keywords of :func:`run_montecarlo` resolved and checked: (settings, devices). The
    drivers that run part of a Monte Carlo (job-array shards) start from it too."""
    config = sim_config(config, t_final, dt)
    recording = recording or Recording()
    devs = tuple(draw_devices(devices))
    return plan_montecarlo(scenario, n, config=config, recording=recording, devices=devs, **kw), devs


def new_timing(s: MonteCarloSettings) -> dict:
    return {
        "compile_s": 0.0,
        "simulate_s": 0.0,
        "simulate_cpu_s": 0.0,
        "chunks": -(-s.n // s.chunk_size),
        "chunks_resumed": 0,
        "draws_simulated": 0,
    }


def simulate_chunks(sc, s, devs, ckpt, timing, starts, progress) -> dict[int, ChunkResult]:
    """Every chunk of ``starts`` of the run ``s``, simulated or loaded from ``ckpt`` (may be None),
    by start, reporting progress in draws; ``timing`` (from new_timing) is updated in place."""
    by_start, done, total = {}, 0, sum(min(s.chunk_size, s.n - start) for start in starts)
    for start, result in _chunks(sc, s, devs, ckpt, timing, starts):
        by_start[start] = result
        done += len(result.draws["reached"])
        if progress:
            progress(done, total)
    return by_start


def assemble_report(
    scenario: Scenario, s: MonteCarloSettings, by_start: dict, devs: tuple, timing: dict, wall0: float, certificate=None
) -> Report:
    """The frozen Report of all chunks {start: ChunkResult} of a run (from one process, many, or
    merged job-array shards): per-draw arrays in draw order, merged envelopes, traced draws, and
    the certificate the run was checked against."""
    config, recording = s.config, s.recording
    results = [by_start[start] for start in sorted(by_start)]  # draw order
    draws = {k: np.concatenate([r.draws[k] for r in results]) for k in PER_DRAW}
    params = {k: np.concatenate([r.params[k] for r in results]) for k in results[0].params}
    envelope = None
    if recording.envelope_points:
        envelope = _envelope.merge([r.envelope for r in results], _record_every(config, recording.envelope_points) * config.dt)
    t_trace = time.perf_counter()
    trace = None
    if recording.traces or recording.worst:
        kinds, indices, sel = _select_traced(draws, params, s, scenario)
        per_draw, signals, t = trace_draws(scenario, config, structure(scenario.uncertain_params(), sel), devices=devs)
        trace = Traces(t=t, kinds=kinds, indices=indices, params=sel, signals=signals, per_draw=per_draw)
    sim_s, simulated = timing.pop("simulate_s"), timing.pop("draws_simulated")
    timing.update(
        simulate_s=sim_s,
        traces_s=time.perf_counter() - t_trace,
        wall_s=time.perf_counter() - wall0,
        draw_steps_per_s=simulated * config.n_steps / sim_s if simulated and sim_s > 0 else None,
    )
    timing = {
        k: timing[k]
        for k in ("compile_s", "simulate_s", "simulate_cpu_s", "traces_s", "wall_s", "draw_steps_per_s", "chunks", "chunks_resumed")
    }
    return Report(
        scenario=scenario,
        settings=s,
        **draws,
        params=params,
        envelope=envelope,
        traces=trace,
        timing=timing,
        environment=environment(devs),
        certificate=None if certificate is None else certificate.summary(),
    )


def _check_certificate(certificate, scenario: Scenario, config: SimConfig, spread: float) -> None:
    if certificate is None:
        return
    if not hasattr(certificate, "summary") or not hasattr(certificate, "lam1"):
        raise ValueError(f"certificate={certificate!r} is invalid: give the result of sj.certify(scenario, dt=...)")
    if not certificate.scenario:
        raise ValueError("certificate names no scenario: give the result of sj.certify(scenario, dt=...) for this run's scenario")
    if differ := scenario.differences(certificate.scenario):
        raise ValueError(
            f"certificate for another scenario ({', '.join(differ)} differ from this run's {scenario.name!r}): "
            "certify this run's scenario, sj.certify(scenario, dt=...)"
        )
    if certificate.dt != config.dt:
        raise ValueError(f"certificate for dt={certificate.dt:g} is invalid for this run's dt={config.dt:g}: certify with the same dt")
    if certificate.spread < spread:
        raise ValueError(
            f"certificate for spread={certificate.spread:g} does not cover this run's spread={spread:g}: certify at a spread >= the run's"
        )


class Checkpoint:
    """Per-chunk results on disk, valid for one provenance (for interrupted runs). One file per
    chunk, its arrays named ``draws/<name>``, ``params/<flat name>``, ``envelope/<signal>/<stat>``,
    and ``fingerprint.json``: the provenance they were computed with. Saved chunks of another
    provenance are deleted with a warning that says what differs; a damaged chunk (truncated, or
    not the arrays of its draws) is reported and simulated again. Under jax.distributed process 0
    alone reads and writes the folder and hands the saved chunks to the other processes
    (docs/design.md section 9). ``create=False``: read the chunks, touch nothing."""

    GROUPS = ("draws", "params", "envelope")
    STAMP = "fingerprint.json"

    def __init__(self, folder, provenance: dict, *, create: bool = True):
        self.folder = Path(folder)
        self.settings = provenance["settings"]
        self.damaged: list[Path] = []  # the damaged chunk files the last load_all found
        self.writes = create and is_writer()
        if not self.writes:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        stamp, fp = self.folder / self.STAMP, fingerprint(provenance)
        try:
            old = json.loads(stamp.read_text())
        except (OSError, ValueError):
            old = {}
        old = old if isinstance(old, dict) else {}
        saved = sorted(self.folder.glob("chunk_*.npz"))
        if saved and old.get("fingerprint") != fp:
            why = differences(old.get("provenance", {}), provenance) if old else f"no readable {self.STAMP} beside them"
            warnings.warn(
                f"{len(saved)} saved chunk(s) in {self.folder} deleted, not resumed: {why or 'another fingerprint'}", stacklevel=3
            )
            for old_chunk in saved:
                old_chunk.unlink()
        (self.folder / "fingerprint.txt").unlink(missing_ok=True)  # the stamp of earlier versions
        atomic_write_json(stamp, {"fingerprint": fp, "provenance": provenance})

    def _path(self, start: int) -> Path:
        return self.folder / f"chunk_{start:010d}.npz"

    def save(self, start: int, result: ChunkResult) -> None:
        if is_writer():
            arrays = {f"{group}/{k}": v for group, part in zip(self.GROUPS, result) for k, v in (part or {}).items()}
            atomic_savez(self._path(start), arrays, compress=False)

    def missing(self, starts) -> list[Path]:
        """The chunk files among ``starts`` that are not in the folder."""
        return [p for p in map(self._path, starts) if not p.exists()]

    def load_all(self, starts) -> dict[int, ChunkResult]:
        """The saved chunks among ``starts`` that are intact, by start, in every process."""
        paths = [self._path(start) for start in starts]
        blobs = share_from_writer([p.read_bytes() if is_writer() and p.exists() else b"" for p in paths])
        chunks, self.damaged = {}, []
        for start, path, blob in zip(starts, paths, blobs):
            if not blob:
                continue
            try:
                chunks[start] = self._parse(blob, min(self.settings["chunk_size"], self.settings["n"] - start))
            except (zipfile.BadZipFile, ValueError, KeyError, EOFError, OSError) as e:
                self.damaged.append(path)
                if self.writes:
                    warnings.warn(f"{path} is damaged ({type(e).__name__}: {e}): its draws are simulated again", stacklevel=3)
        return chunks

    def _parse(self, blob: bytes, m: int) -> ChunkResult:
        parts = {group: {} for group in self.GROUPS}
        with np.load(io.BytesIO(blob)) as z:
            for key in z.files:
                group, name = key.split("/", 1)
                parts[group][name] = z[key]
        lengths = {len(parts["draws"][k]) for k in PER_DRAW} | {len(v) for v in parts["params"].values()}
        if lengths != {m} or bool(parts["envelope"]) != bool(self.settings["envelope_points"]):
            raise ValueError(f"not the arrays of a chunk of {m} draws")
        return ChunkResult(parts["draws"], parts["params"], parts["envelope"] or None)
