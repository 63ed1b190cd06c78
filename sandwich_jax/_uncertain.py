"""Uncertain coefficients ("nominal +/- rho") and the sampling of true values from them.

Every uncertain coefficient of the paper is written ``a = a^ + da, |da| <= rho_a`` ((2.7), (2.8)).
Here ``rho`` is RELATIVE (like MATLAB's ``ureal('a', 1, 'Percentage', 15)``): the absolute bound
of the paper is ``radius = rho * |nominal|``.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

SAMPLINGS = ("uniform", "vertices")


class SetsError(ValueError):
    """The uncertainty sets, scaled by a spread, leave the model (a slope <= 0, lines out of order)."""


def spread_words(u: Uncertain, spread: float) -> tuple[str, str]:
    """How a message names the set's width and, off the design set, the spread."""
    return (f"rho*spread={u.rho:g}" if spread != 1.0 else f"rho={u.rho:g}"), ("" if spread == 1.0 else f" at spread={spread}")


def is_int(value) -> bool:
    """An integer (Python's or NumPy's), not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_real(value) -> bool:
    """A real number: a Python or NumPy int or float, or a 0-d int or float array (NumPy or JAX);
    not a bool, a string or a larger array."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, numbers.Real):
        return True
    dtype = getattr(value, "dtype", None)
    return (
        getattr(value, "shape", None) == ()
        and dtype is not None
        and np.issubdtype(dtype, np.number)
        and not np.issubdtype(dtype, np.complexfloating)
    )


def _as_tuple(value) -> float | tuple[float, ...]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"nominal={value!r} is invalid: give a number or a 1-d vector of numbers") from None
    if arr.ndim == 0:
        return float(arr)
    if arr.ndim == 1 and arr.size:
        return tuple(float(a) for a in arr)
    raise ValueError(f"nominal={value!r} is invalid: an uncertain coefficient is a number or a non-empty 1-d vector, got shape {arr.shape}")


@dataclasses.dataclass(frozen=True)
class Uncertain:
    """A coefficient known to lie in ``nominal +/- rho * |nominal|`` (relative ``rho >= 0``).

    ``nominal`` may be a scalar or a vector (one entry per sensor channel). Hashable, so a scenario
    that holds it can be a static argument of ``jax.jit``.
    """

    nominal: float | tuple[float, ...]
    rho: float

    def __post_init__(self):
        object.__setattr__(self, "nominal", _as_tuple(self.nominal))
        if not (is_real(self.rho) and np.isfinite(self.rho) and self.rho >= 0):
            raise ValueError(f"rho={self.rho!r} is invalid: the relative uncertainty must be a finite number >= 0")
        if not np.all(np.isfinite(self.nominal)):
            raise ValueError(f"nominal={self.nominal!r} is invalid: it must be finite")
        object.__setattr__(self, "rho", float(self.rho))

    @property
    def size(self) -> int:
        """Number of scalar coefficients (1 for a scalar)."""
        return 1 if isinstance(self.nominal, float) else len(self.nominal)

    @property
    def radius(self) -> np.ndarray:
        """The paper's absolute bound ``rho_a = rho * |a^|`` ((2.7), (2.8))."""
        return self.rho * np.abs(np.asarray(self.nominal))

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.nominal) - self.radius

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.nominal) + self.radius

    @property
    def abs_max(self) -> np.ndarray:
        """``|a|^max = |a^| + rho_a``, the largest magnitude in the set."""
        return np.abs(np.asarray(self.nominal)) + self.radius

    def scaled(self, spread: float) -> Uncertain:
        """The set ``spread`` times wider (the one the Monte Carlo draws from)."""
        return Uncertain(self.nominal, self.rho * spread)


def _is_vector(unc: Uncertain) -> bool:
    return not isinstance(unc.nominal, float)


def flat_names(params: Mapping[str, Uncertain]) -> tuple[str, ...]:
    """Scalar names in a fixed order, for reports and files: a vector coefficient ``b_r`` of size n
    becomes b_r1..b_rn. Inside the simulation parameters stay structured (see :func:`sample_true`)."""
    names = []
    for name, unc in params.items():
        names += [f"{name}{i + 1}" for i in range(unc.size)] if _is_vector(unc) else [name]
    return tuple(names)


def flat_nominal_radius(params: Mapping[str, Uncertain]) -> tuple[np.ndarray, np.ndarray]:
    """Nominals and absolute radii, in the order of :func:`flat_names`."""
    nom = np.concatenate([np.atleast_1d(np.asarray(u.nominal, float)) for u in params.values()])
    rad = np.concatenate([np.atleast_1d(u.radius) for u in params.values()])
    return nom, rad


def structure(params: Mapping[str, Uncertain], flat):
    """``{name: value}`` from the flat vector (last axis, in :func:`flat_names` order) or from a
    dict of flat names: a vector coefficient gets its own last axis of size ``unc.size``."""
    if isinstance(flat, Mapping):
        names = flat_names(params)
        flat = np.stack([np.asarray(flat[k]) for k in names], axis=-1) if names else flat
    out, j = {}, 0
    for name, unc in params.items():
        out[name] = flat[..., j : j + unc.size] if _is_vector(unc) else flat[..., j]
        j += unc.size
    return out


def flatten(params: Mapping[str, Uncertain], structured: Mapping) -> dict:
    """The inverse of :func:`structure`: ``{flat name: value}`` for reports and files."""
    out = {}
    for name, unc in params.items():
        value = structured[name]
        if _is_vector(unc):
            out.update({f"{name}{i + 1}": value[..., i] for i in range(unc.size)})
        else:
            out[name] = value
    return out


def draw_unit(key: jax.Array, index, n_params: int, sampling: str) -> jax.Array:
    """Unit deviation z in [-1, 1]^P of draw ``index``: uniform inside the box or a random vertex.

    The key of draw i is ``fold_in(key, i)``, so draw i is the same whatever batch, chunk or device
    it is drawn in. z is always drawn in float32, so float32 and float64 runs share their draws.
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling={sampling!r} is invalid: use one of {SAMPLINGS}")
    k = jax.random.fold_in(key, index)
    if sampling == "uniform":
        return jax.random.uniform(k, (n_params,), dtype=jnp.float32, minval=-1.0, maxval=1.0)
    return jax.random.rademacher(k, (n_params,), dtype=jnp.float32)


def sample_true(
    key: jax.Array,
    indices: jax.Array,
    params: Mapping[str, Uncertain],
    *,
    spread: float = 1.0,
    sampling: str = "uniform",
    dtype=jnp.float32,
) -> dict[str, jax.Array]:
    """True values of every coefficient for the draws ``indices``: ``nominal + spread*radius*z``.

    Returns ``{name: array}`` of shape ``indices.shape`` for a scalar coefficient and
    ``indices.shape + (size,)`` for a vector one (one entry per sensor channel). ``spread = 1``
    stays inside the sets the controller was designed for (docs/design.md section 7);
    ``spread > 1`` draws outside them.
    """
    return true_from_unit(params, unit_draws(key, indices, n_coefficients(params), sampling), spread=spread, dtype=dtype)


def n_coefficients(params: Mapping[str, Uncertain]) -> int:
    """The number of scalar coefficients (the length of :func:`flat_names`)."""
    return sum(u.size for u in params.values())


def unit_draws(key: jax.Array, indices: jax.Array, n_params: int, sampling: str) -> jax.Array:
    """:func:`draw_unit` of every draw in ``indices``: float32, shape ``indices.shape + (n_params,)``.
    It depends on no scenario, so one compiled program draws for every scenario of P coefficients."""
    return jax.vmap(lambda i: draw_unit(key, i, n_params, sampling))(indices)


def true_from_unit(params: Mapping[str, Uncertain], z: jax.Array, *, spread: float = 1.0, dtype=jnp.float32) -> dict[str, jax.Array]:
    """The true values ``nominal + spread*radius*z`` of unit deviations z (:func:`unit_draws`)."""
    nom, rad = flat_nominal_radius(params)
    return structure(params, jnp.asarray(nom, dtype) + jnp.asarray(spread * rad, dtype) * z.astype(dtype))
