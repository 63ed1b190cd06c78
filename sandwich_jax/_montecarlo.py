"""The Monte Carlo driver: draws in chunks, each chunk sharded over the local devices, results
merged on the host into a :class:`Report`.

Draw i's true parameters come from ``fold_in(key(seed), i)``, and every draw is simulated
independently, so per-draw results do not depend on the chunk size or the number of devices.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from ._devices import DRAWS, draw_devices, draw_mesh
from ._engine import SimConfig, simulate
from ._envelope import EnvelopeAccumulator
from ._io import atomic_savez
from ._report import Report, Traces
from ._scenario import Scenario, check_positive_sets
from ._uncertain import SAMPLINGS, flat_names, flat_nominal_radius, sample_true

DEFAULT_CHUNK = 16384  # draws per chunk: large enough to amortise each scan step over the batch
MAX_TRACE_POINTS = 20000
LANES = 16


@dataclasses.dataclass(frozen=True)
class MonteCarloSettings:
    """Every setting needed to rerun a Monte Carlo (recorded in the summary)."""

    n: int
    seed: int
    t_final: float
    dt: float
    substeps: int
    spread: float
    sampling: str
    dtype: str
    chunk_size: int
    envelope_points: int
    traces: int
    worst: int

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))

    def fingerprint(self, sc: Scenario) -> str:
        """What the per-chunk results depend on: the scenario with its plant's code, the settings
        that enter the simulation (not traces or worst, which do not change a chunk)."""
        settings = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("traces", "worst")}
        code = [getattr(getattr(f, "__code__", None), "co_code", repr(f)) for f in (sc.plant.h, sc.plant.g, sc.plant.bound)]
        blob = json.dumps(
            {
                "scenario": sc.describe(),
                "settings": settings,
                "plant_code": [hashlib.sha256(c if isinstance(c, bytes) else c.encode()).hexdigest() for c in code],
            },
            sort_keys=True,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _check_int(name, value, minimum=1, maximum=None):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum or (maximum is not None and value > maximum):
        valid = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise ValueError(f"{name}={value!r} is invalid: use an integer {valid}")


def _check_positive_float(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is invalid: use a finite number > 0")


def resolve_dtype(dtype) -> str:
    """float32, or float64 when asked for or when jax_enable_x64 is on and nothing was asked."""
    x64 = bool(jax.config.jax_enable_x64)
    name = jnp.dtype(dtype).name if dtype is not None else ("float64" if x64 else "float32")
    if name not in ("float32", "float64"):
        raise ValueError(f"dtype={dtype!r} is invalid: use float32 or float64")
    if name == "float64" and not x64:
        raise ValueError("dtype=float64 needs jax.config.update('jax_enable_x64', True) before any JAX computation")
    return name


def validate_settings(
    sc: Scenario, n, *, seed, t_final, dt, substeps, spread, sampling, chunk_size, envelope_points, traces, worst, ndev, dtype
):
    """Check every setting before any compilation; return the resolved MonteCarloSettings."""
    if not isinstance(sc, Scenario):
        raise ValueError(f"scenario={sc!r} is invalid: build one with sj.paper_scenario or sj.make_scenario")
    _check_int("n", n)
    _check_int("seed", seed, minimum=0, maximum=2**32 - 1)
    _check_positive_float("t_final", t_final)
    _check_positive_float("dt", dt)
    if dt > t_final:
        raise ValueError(f"dt={dt} is invalid: the control period must not exceed t_final={t_final}")
    _check_int("substeps", substeps)
    _check_positive_float("spread", spread)
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling={sampling!r} is invalid: use one of {SAMPLINGS}")
    check_positive_sets(sc, spread)
    _check_int("envelope_points", envelope_points, minimum=0)
    _check_int("traces", traces, minimum=0)
    _check_int("worst", worst, minimum=0)
    if chunk_size is None:  # balanced chunks of at most DEFAULT_CHUNK draws
        n_chunks = -(-n // DEFAULT_CHUNK)
        chunk_size = -(-n // n_chunks)
    _check_int("chunk_size", chunk_size)
    # A multiple of LANES draws per device: an odd per-device batch ran the loop 2x slower on the
    # CPU (measured; the vectorised kernels need aligned, full vectors).
    chunk_size = -(-chunk_size // (LANES * ndev)) * (LANES * ndev)
    return MonteCarloSettings(
        n=int(n),
        seed=int(seed),
        t_final=float(t_final),
        dt=float(dt),
        substeps=int(substeps),
        spread=float(spread),
        sampling=sampling,
        dtype=resolve_dtype(dtype),
        chunk_size=int(chunk_size),
        envelope_points=int(envelope_points),
        traces=int(traces),
        worst=int(worst),
    )


def _sim_config(s: MonteCarloSettings, record: str | None, points: int) -> SimConfig:
    every = max(1, s.n_steps // points) if points else 1
    return SimConfig(t_final=s.t_final, dt=s.dt, substeps=s.substeps, record=record, record_every=every, dtype=s.dtype)


@functools.lru_cache(maxsize=32)
def _chunk_fn(sc: Scenario, cfg: SimConfig, sampling: str, devices: tuple):
    """Compiled: (seed, spread, draw indices) -> (true params, metrics, recorded signals)."""
    mesh = draw_mesh(list(devices))
    dtype = jnp.dtype(cfg.dtype)
    sets = sc.uncertain_params()

    def chunk(seed, spread, indices):
        p = sample_true(jax.random.key(seed), indices, sets, spread=spread, sampling=sampling, dtype=dtype)
        metrics, rec = jax.vmap(lambda q: simulate(sc, cfg, q))(p)
        return p, metrics, rec

    sharded = jax.shard_map(chunk, mesh=mesh, in_specs=(P(), P(), P(DRAWS)), out_specs=P(DRAWS), check_vma=False)
    return jax.jit(sharded), NamedSharding(mesh, P(DRAWS))


@functools.lru_cache(maxsize=32)
def _explicit_fn(sc: Scenario, cfg: SimConfig, devices: tuple):
    """Compiled: explicit true params and initial states -> (metrics, recorded signals), sharded."""
    mesh = draw_mesh(list(devices))
    run = lambda p, x0: jax.vmap(lambda q, x: simulate(sc, cfg, q, x))(p, x0)
    sharded = jax.shard_map(run, mesh=mesh, in_specs=P(DRAWS), out_specs=P(DRAWS), check_vma=False)
    return jax.jit(sharded), NamedSharding(mesh, P(DRAWS))


def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _metric_arrays(metrics) -> dict[str, np.ndarray]:
    """Flat {name: array} of the carried metrics (nested statistics become prefix_field)."""
    out = {}
    for k, v in metrics._asdict().items():
        if hasattr(v, "_asdict"):
            out.update({f"{k}_{f}": np.asarray(w) for f, w in v._asdict().items()})
        elif k != "s_prev":
            out[k] = np.asarray(v)
    return out


def evaluate(
    sc: Scenario,
    settings: MonteCarloSettings,
    params: dict[str, np.ndarray],
    x0=None,
    *,
    record=None,
    points=MAX_TRACE_POINTS,
    devices=None,
):
    """Simulate k draws with given true parameters (and initial states, (k, n)) in one batched,
    sharded call: ({metric: (k,)}, recorded signals or None). The batch is padded to a multiple
    of 16 x the device count with copies of the first draw, which are dropped again."""
    devs = tuple(draw_devices(devices))
    cfg = _sim_config(settings, record, points)
    dtype = jnp.dtype(settings.dtype)
    k = len(next(iter(params.values())))
    x0 = np.broadcast_to(np.asarray(sc.x0 if x0 is None else x0, float), (k, sc.order))
    m = -(-k // (LANES * len(devs))) * LANES * len(devs)
    pad = lambda a: np.concatenate([a, np.repeat(a[:1], m - k, axis=0)]) if m > k else a
    fn, sharding = _explicit_fn(sc, cfg, devs)
    p = jax.device_put({name: jnp.asarray(pad(np.asarray(v)), dtype) for name, v in params.items()}, sharding)
    metrics, rec = _to_numpy(fn(p, jax.device_put(jnp.asarray(pad(x0), dtype), sharding)))
    rec = None if rec is None else {name: v[:k] for name, v in rec.items()}
    return {name: v[:k] for name, v in _metric_arrays(metrics).items()}, rec


def replay(sc: Scenario, settings: MonteCarloSettings, params: dict[str, np.ndarray], x0=None, *, points: int = MAX_TRACE_POINTS):
    """Re-simulate draws with given true parameters (and initial states), recording every signal:
    (metrics, signals, t)."""
    metrics, rec = evaluate(sc, settings, params, x0, record="trace", points=points)
    cfg = _sim_config(settings, "trace", points)
    t = np.arange(rec["s"].shape[1]) * cfg.record_every * cfg.dt
    return metrics, rec, t


def nominal_params(sc: Scenario) -> dict[str, np.ndarray]:
    nom, _ = flat_nominal_radius(sc.uncertain_params())
    return {k: np.array([v]) for k, v in zip(flat_names(sc.uncertain_params()), nom)}


def _select_traced(report_arrays: dict, params: dict, settings: MonteCarloSettings, sc: Scenario):
    """Which draws to trace: the nominal one, the worst ones, and k random ones."""
    ratio = report_arrays["width_ratio"]
    order = np.argsort(-np.where(np.isfinite(ratio), ratio, -np.inf), kind="stable")
    failed = np.flatnonzero(report_arrays["nonfinite"] | ~report_arrays["reached"])
    worst = list(dict.fromkeys([*failed[: settings.worst].tolist(), *order[: settings.worst].tolist()]))[: settings.worst]
    rng = np.random.default_rng(settings.seed)
    rest = np.setdiff1d(np.arange(settings.n), worst)
    rand = rng.choice(rest, size=min(settings.traces, rest.size), replace=False).tolist() if rest.size else []
    labels = ["nominal"] + [f"worst #{j + 1} (draw {i})" for j, i in enumerate(worst)] + [f"random (draw {i})" for i in rand]
    indices = np.array([-1] + worst + rand, dtype=np.int64)
    nom = nominal_params(sc)
    sel = {k: np.concatenate([nom[k], params[k][indices[1:]]]) for k in params}
    return labels, indices, sel


def run_montecarlo(
    scenario: Scenario,
    n: int,
    *,
    seed: int = 0,
    t_final: float = 10.0,
    dt: float = 1e-3,
    spread: float = 1.0,
    sampling: str = "uniform",
    substeps: int = 1,
    devices=None,
    chunk_size: int | None = None,
    envelope_points: int = 250,
    traces: int = 0,
    worst: int = 3,
    dtype=None,
    progress: Callable[[int, int], None] | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
) -> Report:
    """Simulate ``n`` draws of the true parameters inside the uncertainty sets (scaled by ``spread``).

    Args:
      scenario: from ``sj.paper_scenario`` or ``sj.make_scenario``.
      n: number of draws. seed: fixes every draw (draw i uses ``fold_in(key(seed), i)``).
      t_final, dt: simulated time and control period (s); substeps: RK4 steps per period.
      spread: 1.0 draws inside the design sets, > 1 further out (stress test).
      sampling: "uniform" inside the box, or "vertices" (random corners).
      devices: None (all local devices; on a CPU one per core), an int (the first k) or a list.
      chunk_size: draws per compiled call (default: balanced chunks of at most 16384), rounded up
        to a multiple of 16 x the device count.
      envelope_points: time points of the ensemble envelopes (0: none).
      traces: number of random draws to trace in full, besides the nominal and the ``worst`` ones.
      dtype: float32 or float64 (needs jax_enable_x64); default float32, float64 under x64.
      progress: called as ``progress(draws_done, n)`` after each chunk.
      checkpoint_dir: if given, each finished chunk is saved there atomically and a rerun with the
        same settings resumes from the saved chunks (an interrupted run loses only the chunk in
        flight).

    Returns a :class:`Report` with per-draw arrays of shape (n,), the true parameters, envelopes,
    traces, and ``summary()``.
    """
    devs = draw_devices(devices)
    s = validate_settings(
        scenario, n, seed=seed, t_final=t_final, dt=dt, substeps=substeps, spread=spread, sampling=sampling,
        chunk_size=chunk_size, envelope_points=envelope_points, traces=traces, worst=worst, ndev=len(devs), dtype=dtype,
    )  # fmt: skip
    cfg = _sim_config(s, "envelope" if s.envelope_points else None, s.envelope_points)
    wall0 = time.perf_counter()
    fn, sharding = _chunk_fn(scenario, cfg, s.sampling, tuple(devs))
    seed_arr = jnp.asarray(s.seed, jnp.uint32)
    spread_arr = jnp.asarray(s.spread, jnp.dtype(s.dtype))
    ckpt = _Checkpoint(checkpoint_dir, s.fingerprint(scenario)) if checkpoint_dir is not None else None
    starts = list(range(0, s.n, s.chunk_size))
    arrays: dict[str, np.ndarray] = {}
    env = EnvelopeAccumulator(cfg.record_every * cfg.dt) if s.envelope_points else None
    resumed, done = 0, 0

    def launch(start):
        idx = jax.device_put(jnp.arange(start, start + s.chunk_size, dtype=jnp.int32), sharding)
        return compiled(seed_arr, spread_arr, idx)  # asynchronous: returns before the chunk is done

    def absorb(start, chunk: dict, env_stats):
        m = min(s.chunk_size, s.n - start)
        for k, v in chunk.items():
            if k not in arrays:
                arrays[k] = np.empty((s.n, *v.shape[1:]), v.dtype)
            arrays[k][start : start + m] = v[:m]
        if env is not None:
            env.add(env_stats)
        return m

    todo = []
    for start in starts:
        saved = ckpt.load(start) if ckpt else None
        if saved is None:
            todo.append(start)
        else:
            done += absorb(start, *saved)
            resumed += 1
    done_before = done
    if progress and done:
        progress(done, s.n)
    t0 = time.perf_counter()
    if todo:  # compile once, outside the timed loop (nothing to compile if every chunk was saved)
        idx0 = jax.device_put(jnp.arange(s.chunk_size, dtype=jnp.int32), sharding)
        compiled = fn.lower(seed_arr, spread_arr, idx0).compile()
    compile_s = time.perf_counter() - t0
    t_sim = time.perf_counter()
    pending = launch(todo[0]) if todo else None
    for j, start in enumerate(todo):
        out = pending
        pending = launch(todo[j + 1]) if j + 1 < len(todo) else None  # the next chunk runs while we merge
        p, metrics, rec = _to_numpy(out)
        m = min(s.chunk_size, s.n - start)
        chunk = {**_metric_arrays(metrics), **{f"param:{k}": v for k, v in p.items()}}
        env_stats = EnvelopeAccumulator.chunk_stats(rec, ~chunk["nonfinite"][:m], m) if env is not None else None
        if ckpt:
            ckpt.save(start, chunk, env_stats)
        done += absorb(start, chunk, env_stats)
        if progress:
            progress(done, s.n)
    sim_s = time.perf_counter() - t_sim

    params = {k.split(":", 1)[1]: arrays.pop(k) for k in list(arrays) if k.startswith("param:")}
    report = Report.from_arrays(scenario, s, arrays, params, envelope=env.result() if env else None)
    t_trace = time.perf_counter()
    if s.traces or s.worst:
        labels, indices, sel = _select_traced(report.arrays(), params, s, scenario)
        metrics, rec, t = replay(scenario, s, sel)
        report.traces = Traces(t=t, labels=labels, indices=indices, params=sel, signals=rec, metrics=metrics)
    report.timing = {
        "compile_s": compile_s,
        "simulate_s": sim_s,
        "traces_s": time.perf_counter() - t_trace,
        "wall_s": time.perf_counter() - wall0,
        "draw_steps_per_s": (s.n - done_before) * cfg.n_steps / sim_s if todo and sim_s > 0 else None,
        "chunks": len(starts),
        "chunks_resumed": resumed,
    }
    report.devices = [f"{d.platform}:{d.id}" for d in devs]
    return report


class _Checkpoint:
    """Per-chunk results on disk, keyed by the settings fingerprint (for interrupted runs)."""

    def __init__(self, folder, fingerprint: str):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        stamp = self.folder / "fingerprint.txt"
        if stamp.exists() and stamp.read_text().strip() != fingerprint:
            for old in self.folder.glob("chunk_*.npz"):
                old.unlink()
        stamp.write_text(fingerprint)

    def _path(self, start: int) -> Path:
        return self.folder / f"chunk_{start:010d}.npz"

    def save(self, start: int, chunk: dict, env_stats) -> None:
        extra = {f"env:{k}": v for k, v in (env_stats or {}).items()}
        atomic_savez(self._path(start), {**chunk, **extra}, compress=False)

    def load(self, start: int):
        path = self._path(start)
        if not path.exists():
            return None
        with np.load(path) as z:
            chunk = {k: z[k] for k in z.files if not k.startswith("env:")}
            env = {k[4:]: z[k] for k in z.files if k.startswith("env:")} or None
        return chunk, env
