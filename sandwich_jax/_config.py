"""Run settings shared by every entry point (the Monte Carlo, the worst-case search, the sweeps, the
CLI): ``SimConfig``, how one draw is simulated, and ``Recording``, what a Monte Carlo keeps besides
the per-draw metrics. Both validate themselves on construction, so a bad value fails before any
compilation, with a message that names it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

MAX_STEPS = 2**31 - 1  # the sample counter of the scan is an int32


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_int(name: str, value, minimum: int = 1, maximum: int | None = None) -> None:
    """ValueError unless ``value`` is an integer in [minimum, maximum]."""
    if not _is_int(value) or value < minimum or (maximum is not None and value > maximum):
        valid = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise ValueError(f"{name}={value!r} is invalid: use an integer {valid}")


def check_positive(name: str, value) -> None:
    """ValueError unless ``value`` is a finite number > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is invalid: use a finite number > 0")


def resolve_dtype(dtype) -> str:
    """float32, or float64 when asked for or when jax_enable_x64 is on and nothing was asked."""
    x64 = bool(jax.config.jax_enable_x64)
    try:
        name = jnp.dtype(dtype).name if dtype is not None else ("float64" if x64 else "float32")
    except TypeError:
        name = repr(dtype)
    if name not in ("float32", "float64"):
        raise ValueError(f"dtype={dtype!r} is invalid: use float32 or float64")
    if name == "float64" and not x64:
        raise ValueError("dtype=float64 needs jax.config.update('jax_enable_x64', True) before any JAX computation")
    return name


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """How one draw is simulated (docs/design.md section 4): ``t_final`` seconds sampled every
    ``dt`` seconds (the control period), ``substeps`` RK4 steps per period, in ``dtype``.

    ``dt`` must divide ``t_final`` (the run has ``n_steps = t_final / dt`` samples). ``dtype=None``
    means float64 under ``jax_enable_x64`` and float32 otherwise. Hashable: it is part of the
    compiled program.
    """

    t_final: float = 10.0
    dt: float = 1e-3
    substeps: int = 1
    dtype: str | None = None

    def __post_init__(self):
        check_positive("t_final", self.t_final)
        check_positive("dt", self.dt)
        if self.dt > self.t_final:
            raise ValueError(f"dt={self.dt} is invalid: the control period must not exceed t_final={self.t_final}")
        steps = self.t_final / self.dt
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            lo, hi = math.floor(steps) * self.dt, math.ceil(steps) * self.dt
            raise ValueError(
                f"t_final={self.t_final} is not a multiple of dt={self.dt}: use t_final={lo:.6g} or {hi:.6g}, or a dt that divides it"
            )
        if round(steps) > MAX_STEPS:
            raise ValueError(f"t_final/dt = {steps:.3g} samples is invalid: at most {MAX_STEPS} samples per run")
        check_int("substeps", self.substeps)
        object.__setattr__(self, "t_final", float(self.t_final))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "substeps", int(self.substeps))
        object.__setattr__(self, "dtype", resolve_dtype(self.dtype))

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))


@dataclasses.dataclass(frozen=True)
class Recording:
    """What a Monte Carlo keeps besides the per-draw metrics: ensemble envelopes of x, s, v, u on
    ``envelope_points`` time points (0: none), full traces of the nominal draw, the ``worst`` draws
    and ``traces`` random ones."""

    envelope_points: int = 250
    traces: int = 0
    worst: int = 3

    def __post_init__(self):
        for name in ("envelope_points", "traces", "worst"):
            check_int(name, getattr(self, name), minimum=0)
            object.__setattr__(self, name, int(getattr(self, name)))


def with_overrides(base, **overrides):
    """``base`` with every override that is not None (the keyword forms of the run functions)."""
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(base, **given) if given else base
