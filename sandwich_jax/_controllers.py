"""Controllers as a family: the paper's two laws and two baselines are frozen dataclasses that
carry their own parameters (``Theorem3(theta)``, ``Theorem4(theta, theta_rule, gain)``,
``PD(gains)``, ``NaiveSMC()``), and a user's own controller is one more: an
``sj.Controller(name, init, step)`` of two functions, or any frozen object with a ``name`` and
these two methods:

- ``init(design, dtype) -> state``: the controller's memory before the first sample (a pytree;
  ``()`` when it has none);
- ``step(state, y, design) -> (v, state)``: the command v for the sensor outputs y (shape (n,)).

Optional: ``settings()`` (its parameters as a summary records them) and ``check(order)`` (raise
ValueError if it does not fit a plant of that order). It never sees the true plant, actuator or
sensor parameters: only y and the design (``_laws.Design``: nominals, uncertainty bounds, c, eta;
a scenario is one). The engine calls ``step`` once per control sample and holds v over the period.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import ClassVar

import jax.numpy as jnp

from ._actuators import Actuator
from ._bounds import plant_bounds
from ._laws import Design, init_engagement, paper_step, plant_set_arrays

GAINS = ("derived", "as_printed")
THETA_RULES = ("adaptive", "constant")


@dataclasses.dataclass(frozen=True)
class Controller:
    """A sampled-data controller: ``init(scenario, dtype) -> state`` and
    ``step(state, y, scenario) -> (v, state)``, both pure jnp functions of the measurement only.

    Hashable (by its functions), so a scenario holding it is a compile-time constant of the engine:
    define the functions once (at module level) and a scenario built twice reuses the compiled loop.
    """

    name: str
    init: Callable
    step: Callable

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Controller name={self.name!r} is invalid: give a non-empty string")
        for what in ("init", "step"):
            if not callable(getattr(self, what)):
                raise ValueError(f"Controller {what}={getattr(self, what)!r} is invalid: give a function (see sj.Controller)")

    def settings(self) -> dict:
        """A function controller's parameters are in its functions: none to record."""
        return _settings()


def _theta(theta, law: str, strict: bool) -> tuple[float, float]:
    """(theta1, theta2) as floats: > 1 for Theorem 3 (``strict``), >= 1 for the rule (4.5)."""
    try:
        theta = tuple(float(t) for t in theta)
    except (TypeError, ValueError):
        raise ValueError(f"theta={theta!r} is invalid: give (theta1, theta2)") from None
    if len(theta) != 2 or not all(math.isfinite(t) for t in theta):
        raise ValueError(f"theta={theta} is invalid: give (theta1, theta2), two finite numbers")
    if strict and not min(theta) > 1:
        raise ValueError(f"theta={theta} is invalid: {law} needs theta1 > 1 and theta2 > 1")
    if not strict and not min(theta) >= 1:
        raise ValueError(f"theta={theta} is invalid: {law} needs theta1 >= 1 and theta2 >= 1")
    return theta


def _choice(name: str, value, valid: tuple):
    if value not in valid:
        raise ValueError(f"{name}={value!r} is invalid: use one of {valid}")
    return value


def _settings(theta=(), theta_rule="", gain="", baseline_gains=()) -> dict:
    """A controller's parameters as a scenario's summary records them."""
    return {"theta": list(theta), "theta_rule": theta_rule, "gain": gain, "baseline_gains": list(baseline_gains)}


class _PaperLaw:
    """What the laws of Theorems 3 and 4 share: the step (the gains of (3.15)/(4.4) over Q(y), the
    switching rule) and their settings."""

    def step(self, state, y, sc: Design):
        return paper_step(state, y, sc, self)

    def settings(self) -> dict:
        return _settings(self.theta, self.theta_rule, self.gain)


@dataclasses.dataclass(frozen=True)
class Theorem3(_PaperLaw):
    """The law of Theorem 3 (3.15), for a memoryless actuator (the dead zone): v = theta1 K_r,
    -theta2 K_l or 0 from the sign of the band, with constant theta1, theta2 > 1."""

    theta: tuple = (1.1, 1.1)
    name: ClassVar[str] = "theorem3"
    title: ClassVar[str] = "Theorem 3"
    theta_rule: ClassVar[str] = "constant"
    gain: ClassVar[str] = "derived"  # the dead zone's allowances have one form

    def __post_init__(self):
        object.__setattr__(self, "theta", _theta(self.theta, "Theorem 3", strict=True))

    def init(self, sc: Design, dtype):
        return ()


@dataclasses.dataclass(frozen=True)
class Theorem4(_PaperLaw):
    """The law of Theorem 4 (4.4)-(4.5), for an actuator with memory (the backlash), with the
    engagement observer: ``theta_rule`` "adaptive" (4.5) raises theta so that v reaches the
    engagement point, "constant" keeps it; ``gain`` "derived" or "as_printed" (4.4b)."""

    theta: tuple = (1.1, 1.1)
    theta_rule: str = "adaptive"
    gain: str = "derived"
    name: ClassVar[str] = "theorem4"
    title: ClassVar[str] = "Theorem 4"

    def __post_init__(self):
        _choice("gain", self.gain, GAINS)
        _choice("theta_rule", self.theta_rule, THETA_RULES)
        object.__setattr__(self, "theta", _theta(self.theta, "(4.5)", strict=False))

    def init(self, sc: Design, dtype):
        return init_engagement(sc, dtype)


@dataclasses.dataclass(frozen=True)
class PD:
    """The PD loop the paper's introduction argues against: v = -sum_i k_i y_i (y taken as x),
    ``gains`` = (k_1, .., k_n) > 0."""

    gains: tuple
    name: ClassVar[str] = "pd"

    def __post_init__(self):
        try:
            gains = tuple(float(k) for k in self.gains)
        except (TypeError, ValueError):
            raise ValueError(
                f"baseline_gains={self.gains!r} is invalid for the PD baseline: give one gain > 0 per state (kp, kd, ...)"
            ) from None
        if not (gains and all(k > 0 for k in gains)):
            raise ValueError(f"baseline_gains={gains} is invalid for the PD baseline: give one gain > 0 per state (kp, kd, ...)")
        object.__setattr__(self, "gains", gains)

    def init(self, sc: Design, dtype):
        return ()

    def step(self, state, y, sc: Design):
        return -sum(k * y[i] for i, k in enumerate(self.gains)), state

    def check(self, order: int) -> None:
        if len(self.gains) != order:
            raise ValueError(f"baseline_gains={self.gains} is invalid for the PD baseline: give {order} gains > 0 (kp, kd, ...)")

    def settings(self) -> dict:
        return _settings(baseline_gains=self.gains)


@dataclasses.dataclass(frozen=True)
class NaiveSMC:
    """A textbook sliding-mode law that ignores the nonlinearities: y is taken as the state, and
    the gain has no dead-zone or backlash allowance: v = -K sign(c.y) with
    K = (eta + rho_M) / (c_n g_m) evaluated at x = y."""

    name: ClassVar[str] = "naive_smc"

    def init(self, sc: Design, dtype):
        return ()

    def step(self, state, y, sc: Design):
        p_lo, p_hi = plant_set_arrays(sc, jnp.result_type(y))
        b = plant_bounds(sc.plant, y, y, sc.c, p_lo, p_hi)  # treats y as the state: Q = {y}
        s_hat = sum(c_i * y[i] for i, c_i in enumerate(sc.c))
        K = (sc.eta + b.rho_M) / (sc.c[-1] * b.g_m)
        return -K * jnp.sign(s_hat), state

    def settings(self) -> dict:
        return _settings()


THEOREM3, THEOREM4, NAIVE_SMC = Theorem3(), Theorem4(), NaiveSMC()  # with the Section 5 settings
BUILT_IN = ("paper", "pd", "naive_smc")
PAPER_LAWS = (Theorem3, Theorem4)


def from_settings(name: str, settings: dict):
    """The built-in controller of that name with its ``settings()`` (as a summary records them),
    or None for a name that is not built in."""
    build = {
        Theorem3.name: lambda s: Theorem3(s["theta"]),
        Theorem4.name: lambda s: Theorem4(s["theta"], s["theta_rule"], s["gain"]),
        PD.name: lambda s: PD(s["baseline_gains"]),
        NaiveSMC.name: lambda s: NAIVE_SMC,
    }
    return build[name](settings) if name in build else None


def is_controller(c) -> bool:
    """A controller of the family: a name, and ``init`` and ``step`` to call."""
    return isinstance(getattr(c, "name", None), str) and callable(getattr(c, "init", None)) and callable(getattr(c, "step", None))


def law_title(controller) -> str:
    """How reports and figures name a controller: "Theorem 3" or "Theorem 4" for the paper's laws, else its name."""
    return getattr(controller, "title", controller.name)


def paper_law(actuator: Actuator) -> type:
    """The paper's law for an actuator: Theorem 4 (with the engagement observer) for one with
    memory (the backlash), Theorem 3 for a memoryless one (the dead zone)."""
    return Theorem4 if actuator.memory else Theorem3


def resolve_controller(spec, actuator: Actuator, theta=None, theta_rule=None, gain=None, baseline_gains=None):
    """A controller from a name, with the shorthand settings: "paper" (the actuator's law,
    :func:`paper_law`, with ``theta``, ``theta_rule``, ``gain``), "pd" (with ``baseline_gains``),
    "naive_smc"; or a controller given as it is (its settings are its own)."""
    given = {k: v for k, v in dict(theta=theta, theta_rule=theta_rule, gain=gain, baseline_gains=baseline_gains).items() if v is not None}
    if is_controller(spec):
        if given:
            raise ValueError(f"{', '.join(given)} is invalid with the controller {spec.name!r}: its settings are its own fields")
        return spec
    if spec == "paper":  # the laws' own fields hold the defaults and the checks
        if paper_law(actuator) is Theorem4:
            return Theorem4(**{k: v for k, v in given.items() if k != "baseline_gains"})
        if gain is not None:
            _choice("gain", gain, GAINS)  # either: the dead zone's allowances have one form
        if theta_rule is not None and _choice("theta_rule", theta_rule, THETA_RULES) != Theorem3.theta_rule:
            raise ValueError("theta_rule='adaptive' is invalid for the dead-zone actuator: Theorem 3 has constant theta; use 'constant'")
        return Theorem3() if theta is None else Theorem3(theta)
    if spec == "pd":
        return PD(baseline_gains or ())
    if spec == "naive_smc":
        return NAIVE_SMC
    raise ValueError(f"controller={spec!r} is invalid: use one of {BUILT_IN} or an sj.Controller(name, init, step)")
