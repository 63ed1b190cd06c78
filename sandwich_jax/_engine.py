"""The sampled-data closed loop (docs/design.md section 4) as pure JAX: one step, time by ``lax.scan``,
draws by ``vmap``. Every per-draw metric of docs/design.md section 5 is carried in the scan, so memory
grows with the number of draws, not with draws x steps.

At each control sample t_k = k dt: the sensors read y_k = phi(x_k) (2.2), the law computes v_k
from y_k alone, the actuator maps the held v_k to u_k (dead zone (2.3) or sampled backlash (2.4)),
and the plant (2.1) is integrated over [t_k, t_k + dt] by fixed-step RK4 with u_k held. The
switching law is never evaluated inside the RK stages.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ._bounds import plant_bounds
from ._config import SimConfig
from ._laws import measured_box, plant_set_arrays
from ._limitcycle import CycleStats, init_cycle_stats, update_cycle_stats
from ._measurement import sliding_bounds
from ._nonlinearities import LEFT, RIGHT
from ._scenario import Scenario

X_LIMIT = 1e6  # |x_i| above this counts as divergence: the draw is reported as failed (nonfinite)


class Metrics(NamedTuple):
    """Per-draw statistics carried in the scan (docs/design.md section 5), of the TRUE state and s."""

    reached: jnp.ndarray  # bool: some sample had |s| <= eps(t)
    k_reach: jnp.ndarray  # int32: first such sample (-1 if none)
    width_upper: jnp.ndarray  # max s(t_k) over k >= k_reach
    width_lower: jnp.ndarray  # max -s(t_k) over k >= k_reach
    eps1_max: jnp.ndarray
    eps2_max: jnp.ndarray
    forbidden_steps: jnp.ndarray  # int32: v != 0 and the actuator not on the commanded line
    active_steps: jnp.ndarray  # int32: samples with v != 0
    x_max: jnp.ndarray  # (n,) max |x_i|
    nonfinite: jnp.ndarray  # bool: NaN/inf or |x| > X_LIMIT at some sample
    g_fail_steps: jnp.ndarray  # int32: samples where g_m <= 0 over Q(y) x P (Assumption 2.1 fails)
    ds_max: jnp.ndarray  # max |s_k - s_{k-1}| after reaching: the measured sampling allowance
    v_max: jnp.ndarray  # max |v|
    u_abs_sum: jnp.ndarray  # sum |u_k| (control effort = u_abs_sum / n_steps)
    cycle: CycleStats  # limit-cycle statistics of x1, x2 over the last half of the run


class Signals(NamedTuple):
    """What one control sample shows (recorded for traces and envelopes): the TRUE state x and
    sliding variable s, the band the controller can compute from y, the command and the output."""

    x: jnp.ndarray
    s: jnp.ndarray
    eps1: jnp.ndarray
    eps2: jnp.ndarray
    s_min: jnp.ndarray
    s_max: jnp.ndarray
    v: jnp.ndarray
    u: jnp.ndarray
    mode: jnp.ndarray  # int8: RIGHT / LEFT / GAP (actuator engaged on which line)


ENVELOPE_SIGNALS = ("x", "s", "v", "u")


class Carry(NamedTuple):
    x: tuple  # the true state, packed (see pack_state)
    u: jnp.ndarray  # actuator output (the backlash remembers it)
    ctrl: object  # the controller's own state (a pytree)
    s_prev: jnp.ndarray  # the true s at the previous sample (for ds_max)
    metrics: Metrics


def init_metrics(n: int, dtype) -> Metrics:
    f = lambda v: jnp.full((), v, dtype)
    i = lambda v: jnp.full((), v, jnp.int32)
    return Metrics(
        reached=jnp.zeros((), bool),
        k_reach=i(-1),
        width_upper=f(-jnp.inf),
        width_lower=f(-jnp.inf),
        eps1_max=f(0.0),
        eps2_max=f(0.0),
        forbidden_steps=i(0),
        active_steps=i(0),
        x_max=jnp.zeros((n,), dtype),
        nonfinite=jnp.zeros((), bool),
        g_fail_steps=i(0),
        ds_max=f(0.0),
        v_max=f(0.0),
        u_abs_sum=f(0.0),
        cycle=init_cycle_stats(dtype),
    )


def sensor_outputs(sc: Scenario, x, p):
    """y = phi(x) (2.2) with the TRUE breakpoints of this draw."""
    return sc.sensors.output(x, p["b_r"], p["b_l"])


def actuate(sc: Scenario, u_prev, v, p):
    """The TRUE actuator: ``(u, mode)`` for the held command v."""
    return sc.actuator.actuate(u_prev, v, p)


def rk4(sc: Scenario, x: tuple, u, p, dt: float, substeps: int) -> tuple:
    """Fixed-step RK4 of (2.1) over one control period with u held (zero-order hold).

    The state is a tuple of n per-draw scalars (structure of arrays): batched, each component is its
    own contiguous array, which lets XLA vectorise every stage on the CPU (an (N, n) array made
    each stage evaluate h for every component, doubling the cost at n = 2).
    """
    h = dt / substeps

    def f(z):
        xv = jnp.stack(z)
        return (*z[1:], sc.plant.h(xv, p) + sc.plant.g(xv, p) * u)

    def axpy(a, z, dz):
        return tuple(zi + a * dzi for zi, dzi in zip(z, dz))

    for _ in range(substeps):
        k1 = f(x)
        k2 = f(axpy(0.5 * h, x, k1))
        k3 = f(axpy(0.5 * h, x, k2))
        k4 = f(axpy(h, x, k3))
        x = tuple(xi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))
    return x


def pack_state(x: tuple) -> tuple:
    """Pairs of state components as complex numbers (the last one alone if n is odd).

    XLA on the CPU has no multi-output fusion: with x_{n-1} and x_n carried as two arrays, each got
    its own fused RK4 kernel and the h evaluations they share (k1..k3) ran twice. A complex carry
    puts both components of a pair in one element of one output, so the shared stages are
    computed once (measured: the backlash loop ran about 25% faster; docs/architecture.md).
    """
    tail = len(x) % 2
    head = (x[0],) if tail else ()
    return head + tuple(lax.complex(a, b) for a, b in zip(x[tail::2], x[tail + 1 :: 2]))


def unpack_state(packed: tuple, n: int) -> tuple:
    tail = n % 2
    out = list(packed[:tail])
    for z in packed[tail:]:
        out += [jnp.real(z), jnp.imag(z)]
    return tuple(out)


def _update_metrics(m: Metrics, k, n_steps: int, x, s, s_prev, band, v, u, forbidden) -> Metrics:
    eps1, eps2 = band.eps1, band.eps2
    eps = jnp.minimum(eps1, eps2)
    was_reached = m.reached
    reached = was_reached | (jnp.abs(s) <= eps)  # widths count from the first sample in the layer on
    bad = ~jnp.all(jnp.isfinite(x) & (jnp.abs(x) <= X_LIMIT)) | ~jnp.isfinite(v)
    return Metrics(
        reached=reached,
        k_reach=jnp.where(reached & ~was_reached, k, m.k_reach),
        width_upper=jnp.where(reached, jnp.maximum(m.width_upper, s), m.width_upper),
        width_lower=jnp.where(reached, jnp.maximum(m.width_lower, -s), m.width_lower),
        eps1_max=jnp.maximum(m.eps1_max, eps1),
        eps2_max=jnp.maximum(m.eps2_max, eps2),
        forbidden_steps=m.forbidden_steps + forbidden.astype(jnp.int32),
        active_steps=m.active_steps + (v != 0).astype(jnp.int32),
        x_max=jnp.maximum(m.x_max, jnp.abs(x)),
        nonfinite=m.nonfinite | bad,
        g_fail_steps=m.g_fail_steps + (~(band.g_m > 0)).astype(jnp.int32),
        ds_max=jnp.where(was_reached, jnp.maximum(m.ds_max, jnp.abs(s - s_prev)), m.ds_max),
        v_max=jnp.maximum(m.v_max, jnp.abs(v)),
        u_abs_sum=m.u_abs_sum + jnp.abs(u),
        cycle=update_cycle_stats(m.cycle, k, n_steps, x[0], x[1] if x.shape[0] > 1 else x[0]),
    )


def _materialized(k, fn):
    """``fn()``, computed once per step.

    XLA on the CPU has no multi-output fusion: every consumer of the law's outputs (actuator,
    observer, metrics, the RK4 stages) got its own fused kernel that recomputed the interval bounds
    and sin/cos of the whole law, about 8 times per step. Optimisation barriers are removed before
    fusion there; a conditional is not, and its outputs are buffers. ``k >= 0`` always holds but is
    not known to the compiler. This made the closed loop 3x faster (docs/architecture.md).
    """
    return lax.cond(k >= 0, fn, fn)


class Band(NamedTuple):
    """What y alone tells at one sample: the band of Lemma 2 (3.9)-(3.11), against which the
    analyser measures every controller, and g_m over Q(y) x P, which Assumption 2.1 needs > 0."""

    s_min: jnp.ndarray
    s_max: jnp.ndarray
    eps1: jnp.ndarray
    eps2: jnp.ndarray
    g_m: jnp.ndarray


def _sample(ctrl, y, sc: Scenario):
    """What happens at a control sample: the controller's command and the band of Lemma 2."""
    v, ctrl = sc.controller.step(ctrl, y, sc)
    lo, hi = measured_box(sc, y)
    g_m = plant_bounds(sc.plant, lo, hi, sc.c, *plant_set_arrays(sc, y.dtype)).g_m  # shared with the law's gains (CSE)
    band = Band(*sliding_bounds(lo, hi, sc.c), g_m)
    return v, ctrl, band


def step(sc: Scenario, cfg: SimConfig, carry: Carry, k, p) -> tuple[Carry, Signals]:
    """One control period of the closed loop for one draw with true parameters ``p``."""
    xt = unpack_state(carry.x, sc.order)
    x = jnp.stack(xt)
    y = sensor_outputs(sc, x, p)
    v, ctrl, band = _materialized(k, lambda: _sample(carry.ctrl, y, sc))
    u, mode = actuate(sc, carry.u, v, p)
    forbidden = ((v > 0) & (mode != RIGHT)) | ((v < 0) & (mode != LEFT))
    s = sum(c_i * x_i for c_i, x_i in zip(sc.c, xt))  # (2.5), the TRUE sliding variable
    metrics = _update_metrics(carry.metrics, k, cfg.n_steps, x, s, carry.s_prev, band, v, u, forbidden)
    x_next = pack_state(rk4(sc, xt, u, p, cfg.dt, cfg.substeps))
    signals = Signals(x, s, band.eps1, band.eps2, band.s_min, band.s_max, v, u, mode)
    return Carry(x_next, u, ctrl, s, metrics), signals


def _recorded(record: str, signals: Signals) -> dict:
    if record == "envelope":
        return {name: getattr(signals, name) for name in ENVELOPE_SIGNALS}
    return signals._asdict()


def _initial_carry(sc: Scenario, cfg: SimConfig, x0) -> Carry:
    dtype = jnp.dtype(cfg.dtype)
    n = sc.order
    x0 = jnp.asarray(sc.x0 if x0 is None else x0, dtype)
    return Carry(
        x=pack_state(tuple(x0[i] for i in range(n))),
        u=jnp.zeros((), dtype),
        ctrl=sc.controller.init(sc, dtype),
        s_prev=jnp.zeros((), dtype),
        metrics=init_metrics(n, dtype),
    )


def _loop(cfg: SimConfig, one, carry: Carry, record: str | None, every: int) -> tuple[Metrics, dict | None]:
    """``cfg.n_steps`` samples of ``one(carry, k) -> (carry, signals)`` from ``carry``."""

    def run(c, ks):  # steps without recording; none traced when there are none (tracing is slow)
        return lax.scan(lambda c, k: (one(c, k)[0], None), c, ks)[0] if ks.shape[0] else c

    n_steps = cfg.n_steps
    steps = lambda first, count: first + jnp.arange(count, dtype=jnp.int32)
    if record is None:
        return run(carry, steps(0, n_steps)).metrics, None

    n_blocks = n_steps // every

    def block(c, k0):
        c, signals = one(c, k0)
        c = run(c, steps(k0 + 1, every - 1))
        return c, _recorded(record, signals)

    carry, rec = lax.scan(block, carry, steps(0, n_blocks) * every)
    carry = run(carry, steps(n_blocks * every, n_steps - n_blocks * every))
    return carry.metrics, rec


def run_loop(sc: Scenario, cfg: SimConfig, p: dict, x0=None, record: str | None = None, every: int = 1) -> tuple[Metrics, dict | None]:
    """Run one draw over ``cfg.n_steps`` samples: final metrics and, if asked, recorded signals.

    ``record``: None, "envelope" (x, s, v, u) or "trace" (every field of :class:`Signals`), kept
    every ``every`` samples, shape (T, ...).
    """
    return _loop(cfg, lambda c, k: step(sc, cfg, c, k, p), _initial_carry(sc, cfg, x0), record, every)


def run_batch(sc: Scenario, cfg: SimConfig, p: dict, x0=None, record: str | None = None, every: int = 1) -> tuple[Metrics, dict | None]:
    """:func:`run_loop` of a batch of draws (leading axis of ``p`` and of ``x0``, shape (N, n), or
    None): ``vmap(run_loop)`` element for element, but the scan runs over the batched step, so
    JAX batches the step once instead of batching each scan to a fixpoint (tracing took 2-3x as
    long). Recorded signals have shape (N, T, ...).
    """
    size = len(next(iter(p.values())))
    x0 = jnp.broadcast_to(jnp.asarray(sc.x0, cfg.dtype), (size, sc.order)) if x0 is None else x0
    carry = jax.vmap(lambda x: _initial_carry(sc, cfg, x))(x0)
    one = jax.vmap(lambda c, q, k: step(sc, cfg, c, k, q), in_axes=(0, 0, None))
    metrics, rec = _loop(cfg, lambda c, k: one(c, p, k), carry, record, every)
    return metrics, None if rec is None else jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), rec)


def simulate(scenario: Scenario, config: SimConfig, params: dict, x0=None) -> Metrics:
    """One draw of the sampled-data closed loop: its :class:`Metrics` (docs/design.md section 5).

    ``params``: the TRUE parameters {name: value} as :func:`sj.maths.sample_true` gives them (a vector
    coefficient such as ``b_r`` stays a vector of shape (n,)); ``x0`` (shape (n,)) overrides the
    scenario's initial state. Pure: safe under ``jit``, ``vmap`` and ``grad``.
    """
    for name, v, kind in (("scenario", scenario, Scenario), ("config", config, SimConfig)):  # checked while tracing: nothing under jit
        if not isinstance(v, kind):
            raise ValueError(f"{name}=<{type(v).__name__}> is invalid: give an sj.{kind.__name__}")
    if missing := sorted(set(scenario.uncertain_params()) - set(params)):
        raise ValueError(f"params has no {', '.join(missing)}: give every true parameter of the scenario (sj.maths.sample_true)")
    return run_loop(scenario, config, params, x0)[0]
