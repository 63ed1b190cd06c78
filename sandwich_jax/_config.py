"""Run settings shared by every entry point (the Monte Carlo, the worst-case search, the sweeps, the
CLI): ``SimConfig``, how one draw is simulated, and ``Recording``, what a Monte Carlo keeps besides
the per-draw metrics. Both validate themselves on construction, so a bad value fails before any
compilation, with a message that names it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._uncertain import is_int

MAX_STEPS = 2**31 - 1  # the sample counter of the scan is an int32
HORIZON_RTOL = 1e-9  # t_final / dt may miss an integer by this much (relative): the float rounding of a true multiple


def check_int(name: str, value, minimum: int = 1, maximum: int | None = None) -> None:
    """ValueError unless ``value`` is an integer in [minimum, maximum]."""
    if not is_int(value) or value < minimum or (maximum is not None and value > maximum):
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


def _shown(v: float) -> str:
    """``v`` in 6 digits, or in full where those would read as another number (a float32 period
    such as np.float32(1e-3) = 0.0010000000474974513 is not 0.001)."""
    v = float(v)
    return f"{v:g}" if float(f"{v:g}") == v else repr(v)


def horizon_steps(t_final: float, dt: float, substeps: int = 1, *, names=("t_final", "dt", "substeps"), sep="=", suggest_dt=True) -> int:
    """The number of control samples t_final / dt. ValueError unless dt <= t_final, dt divides
    t_final (to HORIZON_RTOL) and the integration steps fit MAX_STEPS. The one rule of the library
    and the scripts: ``names`` spell t_final, dt and substeps in the message (the scripts give
    their options, with ``sep`` " " before a suggested value); ``suggest_dt``: also suggest a dt."""
    t_final, dt = float(t_final), float(dt)  # a NumPy scalar (a float32 period) in float64, as the run takes it
    t_name, dt_name, sub_name = names
    if dt > t_final:
        raise ValueError(f"{dt_name}={dt:g} is invalid: the control period must not exceed {t_name}={t_final:g}")
    steps = t_final / dt
    n_steps = round(steps)
    if abs(n_steps - steps) > HORIZON_RTOL * max(1.0, steps):
        fits = n_steps * dt if n_steps * dt <= t_final else (n_steps - 1) * dt
        other = f", or {dt_name}{sep}{t_final / -(-t_final // dt):g}" if suggest_dt else ""
        periods = f"{steps:.4g}" if float(f"{steps:.4g}") != n_steps else f"{steps:.10g}"  # never a whole number that it is not
        raise ValueError(
            f"{dt_name}={_shown(dt)} does not divide {t_name}={_shown(t_final)} ({periods} periods): "
            f"use {t_name}{sep}{fits:g} or {fits + dt:g}{other}"
        )
    if n_steps * substeps > MAX_STEPS:
        raise ValueError(
            f"{t_name}={t_final:g} / {dt_name}={dt:g} x {sub_name}={substeps} is {n_steps * substeps:.3g} integration steps: "
            f"at most {MAX_STEPS} (the step counter is int32); shorten {t_name} or lengthen {dt_name}"
        )
    return n_steps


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
    horizon_steps = staticmethod(horizon_steps)  # the rule it checks, for entry points that name the settings their own way

    def __post_init__(self):
        check_positive("t_final", self.t_final)
        check_positive("dt", self.dt)
        check_int("substeps", self.substeps)
        horizon_steps(self.t_final, self.dt, self.substeps)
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


def sim_config(config: SimConfig | None, t_final=None, dt=None) -> SimConfig:
    """The run functions' one way to say how a draw is simulated: ``config`` (an ``SimConfig``),
    or ``t_final`` and ``dt`` (s), the short form for the other fields at their defaults; both
    at once are refused."""
    if config is not None and (t_final is not None or dt is not None):
        raise ValueError(
            f"t_final={t_final!r}, dt={dt!r} and config={config!r} are two spellings of one setting: "
            "give t_final and dt in config (sj.SimConfig(t_final=..., dt=...)) or as keywords, not both"
        )
    if config is not None:
        return config
    given = {k: v for k, v in (("t_final", t_final), ("dt", dt)) if v is not None}
    return SimConfig(**given)
