"""Subset simulation (Au & Beck 2001) of a small probability P(g(u) > threshold), u uniform in the
unit hypercube (docs/design.md section 12), for any batched performance function g.

The rare event is reached through nested events F_0 ⊃ F_1 ⊃ ... with F_i = {g >= b_i}: level 0
draws n points; each level keeps the n p0 points of largest g as seeds (b_i: the smallest of
them), and grows from every seed a Markov chain of 1/p0 states that stays in F_i, by the modified
Metropolis algorithm in the standard normal space xi (u = Phi(xi)): each coordinate moves to
xi_j + sigma N(0, 1) with probability min(1, phi(candidate) / phi(xi_j)), and the whole move is
taken when g of it stays >= b_i. The estimate is the product of the levels' fractions
P(F_i | F_{i-1}) = #{g >= b_i} / n and the last level's #{g > threshold} / n, taken when that
count is at least n p0.

R independent replicas run side by side: every call of g evaluates all their chains at once (so g
should batch, as the Monte Carlo engine does over its devices). Their spread gives the
coefficient of variation of the mean; a single run has no such estimate. The random moves are
jit-compiled JAX; g is any function of an (m, d) array of u in (0, 1) to m values, on the host.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._uncertain import is_real

STALL = 1e-3  # a level that rises by less than this, relative, ends the replica


@dataclasses.dataclass(frozen=True)
class SubsetResult:
    """The estimate of P(g > threshold): ``estimate`` (the replicas' mean), ``replicas`` (each one's
    estimate), ``cov`` (the coefficient of variation of the mean, from the replicas' spread; NaN for
    one replica or a zero mean), ``ci95`` (approximate: the mean +- Student's t_{0.975, R-1} standard
    errors of the R replicas, clipped to [0, 1]),
    ``simulations`` (calls of g, summed over the rows), ``levels`` (per replica, the conditional
    levels above level 0), ``thresholds`` (per replica, b_1, b_2, ...), ``reached`` (per replica:
    n p0 samples passed the threshold within ``max_levels``; where not, the levels stopped rising
    (STALL) or ran out, and the replica's estimate is its last level's fraction, from fewer
    failures, perhaps none: then g's levels do not lead to the failures, and the estimate may be
    far too low), ``acceptance`` (the fraction of proposed moves taken)."""

    estimate: float
    replicas: tuple
    cov: float
    ci95: tuple
    simulations: int
    levels: tuple
    thresholds: tuple
    reached: tuple
    acceptance: float
    n: int
    p0: float


@functools.partial(jax.jit, static_argnames=("sigma",))
def _propose(key, xi, sigma: float):
    """The modified Metropolis candidate of every chain: each coordinate moved alone, kept where
    the standard normal density's ratio refuses it."""
    k1, k2 = jax.random.split(key)
    zeta = xi + sigma * jax.random.normal(k1, xi.shape, xi.dtype)
    ratio = jnp.exp(0.5 * (xi * xi - zeta * zeta))
    return jnp.where(jax.random.uniform(k2, xi.shape, xi.dtype) < ratio, zeta, xi)


P0, MAX_LEVELS, SIGMA = 0.1, 12, 1.0  # the defaults of subset_simulation


def check_settings(n: int, p0: float, replicas: int, max_levels: int, sigma: float, n_name: str = "n") -> int:
    """The number of seeds per level, n p0, once every setting is valid (else one ValueError line;
    ``n_name``: how the caller spells n)."""
    for name, v in ((n_name, n), ("replicas", replicas), ("max_levels", max_levels)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"{name}={v!r} is invalid: give an integer >= 1")
    if not (isinstance(p0, float) and 0 < p0 < 1 and abs(1 / p0 - round(1 / p0)) < 1e-9):
        raise ValueError(f"p0={p0!r} is invalid: give a level probability 1/L with L an integer >= 2, such as 0.1")
    seeds = round(n * p0)
    if abs(n * p0 - seeds) > 1e-9 or seeds < 1:
        raise ValueError(f"{n_name}={n} is invalid with p0={p0}: {n_name} * p0 must be a whole number of seeds >= 1")
    if not (isinstance(sigma, float) and sigma > 0 and math.isfinite(sigma)):
        raise ValueError(f"sigma={sigma!r} is invalid: give the proposal's standard deviation, a number > 0")
    return seeds


def subset_simulation(
    g,
    dim: int,
    *,
    threshold: float = 1.0,
    n: int = 1000,
    p0: float = P0,
    replicas: int = 4,
    max_levels: int = MAX_LEVELS,
    sigma: float = SIGMA,
    seed: int = 0,
    progress=None,
) -> SubsetResult:
    """Estimate P(g(u) > ``threshold``) for u uniform in (0, 1)^``dim`` by subset simulation: ``n``
    points per level, level probability ``p0``, ``replicas`` independent runs evaluated together,
    at most ``max_levels`` conditional levels (the smallest probability reachable is about
    p0^max_levels), proposal spread ``sigma`` in the standard normal space; ``seed`` fixes every
    draw. ``progress``: called with a line per level."""
    from scipy.special import ndtr  # imported here, not with the package: 0.3 s of every script's start

    seeds = check_settings(n, p0, replicas, max_levels, float(sigma))
    if not (isinstance(dim, int) and dim >= 1):
        raise ValueError(f"dim={dim!r} is invalid: give the number of coordinates, an integer >= 1")
    if not (is_real(threshold) and math.isfinite(float(threshold))):
        raise ValueError(f"threshold={threshold!r} is invalid: give a finite number (the event is g(u) > threshold)")
    chain = round(1 / p0)
    key = jax.random.PRNGKey(seed)
    ties = jax.random.fold_in(key, 2**31 - 1)

    def evaluate(xi):
        u = ndtr(xi).reshape(-1, dim)
        values = np.asarray(g(u), np.float64)
        if values.shape != (len(u),):
            raise ValueError(f"g returned shape {values.shape} for {len(u)} points u of shape {u.shape}: give one value per row of u")
        return values

    with jax.enable_x64(True):
        key, k0 = jax.random.split(key)
        xi = np.array(jax.random.normal(k0, (replicas, n, dim), jnp.float64))
        values = evaluate(xi).reshape(replicas, n)
        sims, moves, taken = replicas * n, 0, 0
        factor = np.ones(replicas)
        estimate = np.zeros(replicas)
        thresholds = [[] for _ in range(replicas)]
        active = np.ones(replicas, bool)
        reached = np.zeros(replicas, bool)
        last = np.full(replicas, np.nan)  # each replica's previous level (none yet)
        for level in range(max_levels + 1):
            top = np.sort(values, axis=1)[:, ::-1]
            over = (values > threshold).sum(1)
            b = top[:, seeds - 1]  # F_{level+1} = {g >= b}: the seeds' smallest value
            done = active & (over >= seeds)
            # a replica whose level rises by less than STALL (relative: its chains are held on a
            # plateau or a local maximum of g) or that ran out of levels ends here: the last
            # level's fraction is its estimate (fewer than n p0 samples over the threshold)
            stalled = active & ~done & ((b <= last + STALL * np.abs(last)) | (level == max_levels))
            estimate[done | stalled] = factor[done | stalled] * over[done | stalled] / n
            reached |= done
            active &= ~(done | stalled)
            if progress:
                progress(
                    f"subset simulation level {level}: {int(reached.sum())} replicas reached the threshold, "
                    f"{int(active.sum())} go on; levels at g >= {', '.join(f'{v:.4g}' for v in b)}"
                )
            if not active.any():
                break
            rows = np.flatnonzero(active)
            last[rows], b = b[rows], b[rows]
            for r, v in zip(rows, b):
                thresholds[r].append(float(v))
            factor[rows] *= (values[rows] >= b[:, None]).sum(1) / n
            # ties at b broken at random, not by index (a key of their own: the moves' keys stay as they are)
            tie = np.asarray(jax.random.uniform(jax.random.fold_in(ties, level), values[rows].shape))
            order = np.lexsort((tie, -values[rows]), axis=1)[:, :seeds]
            state = np.take_along_axis(xi[rows], order[..., None], axis=1)
            state_g = np.take_along_axis(values[rows], order, axis=1)
            grown, grown_g = [state], [state_g]
            for _ in range(chain - 1):
                key, k = jax.random.split(key)
                # every replica's chains are moved (one shape, one compilation); the active ones are kept
                cand = np.asarray(_propose(k, jnp.asarray(np.resize(state, (replicas, seeds, dim))), float(sigma)))[: len(rows)]
                cand_g = evaluate(cand).reshape(len(rows), seeds)
                sims += cand_g.size
                ok = cand_g >= b[:, None]
                moves, taken = moves + ok.size, taken + int(ok.sum())
                state = np.where(ok[..., None], cand, state)
                state_g = np.where(ok, cand_g, state_g)
                grown.append(state)
                grown_g.append(state_g)
            xi[rows] = np.concatenate(grown, axis=1)
            values[rows] = np.concatenate(grown_g, axis=1)
    mean = float(estimate.mean())
    half = student_t_quantile(0.975, replicas - 1) if replicas > 1 else math.nan  # the replicas' mean: Student's t
    se = float(estimate.std(ddof=1) / math.sqrt(replicas)) if replicas > 1 else math.nan
    return SubsetResult(
        estimate=mean,
        replicas=tuple(float(v) for v in estimate),
        cov=se / mean if mean > 0 and replicas > 1 else math.nan,
        ci95=(max(0.0, mean - half * se), min(1.0, mean + half * se)) if replicas > 1 else (math.nan, math.nan),
        simulations=int(sims),
        levels=tuple(len(t) for t in thresholds),
        thresholds=tuple(tuple(t) for t in thresholds),
        reached=tuple(bool(v) for v in reached),
        acceptance=taken / moves if moves else math.nan,
        n=n,
        p0=p0,
    )


def student_t_quantile(q: float, df: int) -> float:
    """Student's t quantile for q > 1/2: P(|T| > t) = I_x(df/2, 1/2) with x = df / (df + t^2)
    (scipy.stats.t would add 0.6 s to the import)."""
    from scipy.special import betaincinv

    x = float(betaincinv(0.5 * df, 0.5, 2.0 * (1.0 - q)))
    return math.sqrt(df * (1.0 - x) / x)
