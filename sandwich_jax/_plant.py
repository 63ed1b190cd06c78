"""Plants in the form (2.1): a chain of integrators with ``x_n' = h(x, p) + g(x, p) u``.

A plant is its order, two jnp functions ``h(x, p)`` and ``g(x, p)`` of the state (shape (n,)) and
the parameter dict ``p`` ({name: scalar}), and the uncertainty set P of its parameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import jax.numpy as jnp
import numpy as np

from ._uncertain import Uncertain


@dataclasses.dataclass(frozen=True)
class Plant:
    """``x_i' = x_{i+1}`` (i < n), ``x_n' = h(x, p) + g(x, p) u`` (2.1), with ``g > 0`` (2.6).

    Args:
      order: n >= 1.
      h, g: ``(x, p) -> scalar`` written with jnp; x has shape (n,), p is {name: scalar}.
      params: {name: Uncertain}, the set P. The controller knows the sets, the Monte Carlo draws
        the true values.
      bound: optional hand-written bound ``(lo, hi, p_lo, p_hi) -> (h_M, g_m, g_M)`` over the box
        [lo, hi] x P, used by the law instead of the interval inclusion of h and g (it must be
        sound). ``sj.certify`` still needs interval rules for every primitive of h and g.
      name: used in reports and file names.
      state_names, state_units: one per state, used by every figure, table and Rerun entity
        (default x1..xn, no unit); input_unit: the unit of v and u (default none).
    """

    order: int
    h: Callable
    g: Callable
    params: Mapping[str, Uncertain]
    bound: Callable | None = None
    name: str = "plant"
    state_names: tuple = ()
    state_units: tuple = ()
    input_unit: str = ""

    def __post_init__(self):
        if not isinstance(self.order, int) or self.order < 1:
            raise ValueError(f"order={self.order!r} is invalid: a plant (2.1) has an integer order n >= 1")
        if not callable(self.h) or not callable(self.g):
            raise ValueError("h and g must be callables (x, p) -> scalar written with jax.numpy")
        if self.bound is not None and not callable(self.bound):
            raise ValueError(f"bound={self.bound!r} is invalid: give a callable (lo, hi, p_lo, p_hi) -> (h_M, g_m, g_M), or None")
        try:
            params = dict(self.params)
        except (TypeError, ValueError):
            raise ValueError(f"params={self.params!r} is invalid: give a mapping {{name: sj.Uncertain}}") from None
        for key, unc in params.items():
            if not isinstance(key, str):
                raise ValueError(f"params key {key!r} is invalid: a parameter's name is a string")
            if not isinstance(unc, Uncertain) or unc.size != 1:
                raise ValueError(f"params[{key!r}]={unc!r} is invalid: each plant parameter is a scalar sj.Uncertain")
        # A tuple of items keeps the dataclass hashable (a static jit argument).
        object.__setattr__(self, "params", tuple(params.items()))
        n = self.order
        for field, default in (("state_names", tuple(f"x{i + 1}" for i in range(n))), ("state_units", ("",) * n)):
            value = tuple(getattr(self, field)) or default
            if len(value) != n or not all(isinstance(v, str) for v in value):
                raise ValueError(f"{field}={getattr(self, field)!r} is invalid: give {n} strings, one per state of the order-{n} plant")
            object.__setattr__(self, field, value)
        if len(set(self.state_names)) != n:
            raise ValueError(f"state_names={self.state_names!r} is invalid: the names must differ")

    def state_label(self, i: int) -> str:
        """``name [unit]`` of state i (0-based), e.g. "angle x1 [rad]"; the symbol x_i is kept."""
        name, unit = self.state_names[i], self.state_units[i]
        symbol = f"x{i + 1}"
        text = name if name == symbol else f"{name} {symbol}"
        return f"{text} [{unit}]" if unit else text

    @property
    def param_sets(self) -> dict[str, Uncertain]:
        return dict(self.params)

    def param_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(p_lo, p_hi)``: the box P of the plant parameters, in the order of ``params`` (float64)."""
        sets = self.param_sets.values()
        return np.array([float(u.lo) for u in sets]), np.array([float(u.hi) for u in sets])

    def xdot(self, x, u, p):
        """Right-hand side of (2.1) for a held input u."""
        xn_dot = self.h(x, p) + self.g(x, p) * u
        return jnp.concatenate([x[1:], jnp.reshape(xn_dot, (1,))])


# Plant functions live at module level, so two equal plants are equal objects: a scenario built
# twice hits the compilation caches instead of compiling again.


def _robot_h(x, p):
    return -p["a1"] * x[1] + p["a2"] * x[1] ** 2 * jnp.cos(x[0]) - p["a3"] * jnp.sin(x[0])


def _unit_gain(x, p):
    return jnp.ones_like(x[0])


def robot_arm(T: float = 1.0, m: float = 1.0, a: float = 3.5, grav: float = 9.81, rho: float = 0.15) -> Plant:
    """The one-link robot of Section 5 (Lewis et al. 1997, rotated by pi/2).

    ``x1' = x2``, ``x2' = -a1 x2 + a2 x2^2 cos(x1) - a3 sin(x1) + u`` with a1 = 1/T, a2 = m a,
    a3 = m grav a, each uncertain by ``rho`` (15% in the paper); g = 1.
    """
    params = {"a1": Uncertain(1.0 / T, rho), "a2": Uncertain(m * a, rho), "a3": Uncertain(m * grav * a, rho)}
    return Plant(
        order=2,
        h=_robot_h,
        g=_unit_gain,
        params=params,
        name="robot_arm",
        state_names=("angle", "velocity"),
        state_units=("rad", "rad/s"),
        input_unit="rad/s^2",
    )


def _jerk_h(x, p):
    return -p["a1"] * x[2] - p["a2"] * x[1] - p["a3"] * x[0] - p["a4"] * x[0] ** 3


def _jerk_g(x, p):
    return p["b"] * (1.0 + 0.5 * jnp.cos(x[0]) ** 2)


def jerk_duffing(rho: float = 0.15) -> Plant:
    """A third-order example: a Duffing spring behind an integrator, with a state-dependent gain.

    ``x1''' = -a1 x3 - a2 x2 - a3 x1 - a4 x1^3 + b (1 + 0.5 cos(x1)^2) u``. It exercises the
    n-dimensional code (n = 3) and a g that varies over Q (so g_m < g_M).
    """
    params = {
        "a1": Uncertain(1.0, rho),
        "a2": Uncertain(2.0, rho),
        "a3": Uncertain(1.0, rho),
        "a4": Uncertain(0.5, rho),
        "b": Uncertain(1.0, rho),
    }
    return Plant(order=3, h=_jerk_h, g=_jerk_g, params=params, name="jerk_duffing")
