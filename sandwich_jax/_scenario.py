"""A validated closed-loop scenario: plant, sensors, actuator, sliding surface and law settings.

``make_scenario`` builds one for any plant; ``paper_scenario`` holds every number of Section 5
(docs/design.md section 6). A scenario is a frozen, hashable dataclass: the engine closes over it, so
its numbers are compile-time constants of the simulation.
"""

from __future__ import annotations

import dataclasses
import json
import traceback
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._actuators import BUILT_IN as BUILT_IN_ACTUATORS, Actuator
from ._bounds import plant_bounds
from ._controllers import BUILT_IN, PAPER_LAWS, PD, THEOREM4, NaiveSMC, _settings, is_controller, paper_law, resolve_controller
from ._laws import Design, measured_box
from ._measurement import Sensors
from ._plant import Plant, robot_arm
from ._uncertain import SetsError as SetsError, Uncertain, is_real

ACTUATORS = tuple(sorted(BUILT_IN_ACTUATORS))  # the shorthands: "backlash", "deadzone"


def _tuple(x, n=None, what="value"):
    try:
        arr = np.atleast_1d(np.asarray(x, dtype=float))
    except (TypeError, ValueError):
        arr = np.zeros((0, 0))  # not numbers: refused below
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        count = "a 1-d vector of numbers" if n is None else f"{n} numbers (one per state of the order-{n} plant)"
        shown = np.asarray(x).tolist() if hasattr(x, "shape") else x  # an array (NumPy's or JAX's) in one line
        raise ValueError(f"{what}={shown!r} is invalid: expected {count}")
    return tuple(float(a) for a in arr)


@dataclasses.dataclass(frozen=True)
class Scenario(Design):
    """Everything the closed loop needs: the design (plant, actuator, sensors, c, eta), the initial
    state and the controller; build it with :func:`make_scenario` or :func:`paper_scenario`."""

    x0: tuple
    controller: object = THEOREM4  # of the family (_controllers); make_scenario resolves a name ("paper", "pd", ...)
    name: str = ""

    @property
    def order(self) -> int:
        return self.plant.order

    def uncertain_params(self) -> dict[str, Uncertain]:
        """Every uncertain coefficient the Monte Carlo draws: plant, actuator, sensor breakpoints."""
        return {**self.plant.param_sets, **self.actuator.params(), "b_r": self.sensors.b_r, "b_l": self.sensors.b_l}

    def describe(self) -> dict:
        """Every number of the scenario, JSON-serialisable (for summaries)."""
        unc = {k: {"nominal": u.nominal, "rho": u.rho} for k, u in self.uncertain_params().items()}
        return {
            "name": self.name,
            "plant": self.plant.name,
            "order": self.order,
            "state_names": list(self.plant.state_names),
            "state_units": list(self.plant.state_units),
            "actuator": self.actuator.name,
            "controller": self.controller.name,
            "uncertain": unc,
            "m_r": list(self.sensors.m_r),
            "m_l": list(self.sensors.m_l),
            "c": list(self.c),
            "eta": self.eta,
            **_controller_settings(self.controller),
            "x0": list(self.x0),
        }

    def differences(self, other: dict) -> list[str]:
        """The keys of ``other`` (a ``describe()`` read back from JSON) whose values differ from
        this scenario's, its name aside: [] when it describes the same numbers."""
        mine = described(self)
        return sorted(k for k in {*mine, *other} - {"name"} if mine.get(k) != other.get(k))


def described(sc: Scenario) -> dict:
    """``sc.describe()`` as JSON reads it back (tuples are lists there): what a certificate records."""
    return json.loads(json.dumps(sc.describe()))


def _controller_settings(controller) -> dict:
    """The controller's parameters under the summary's keys (theta, theta_rule, gain, baseline_gains)."""
    settings = getattr(controller, "settings", None)
    return settings() if settings is not None else _settings()


def validate(sc: Scenario) -> None:
    """Raise ValueError naming the first invalid setting and what would be valid."""
    n = sc.plant.order
    if not isinstance(sc.actuator, Actuator):
        raise ValueError(f"actuator={sc.actuator!r} is invalid: use one of {ACTUATORS} or an sj.Actuator (sj.DeadZone, sj.Backlash)")
    if not is_controller(sc.controller):
        raise ValueError(f"controller={sc.controller!r} is invalid: use one of {BUILT_IN} or an sj.Controller(name, init, step)")
    if isinstance(sc.controller, PAPER_LAWS) and not isinstance(sc.controller, paper_law(sc.actuator)):
        raise ValueError(
            f"controller={sc.controller.name!r} is invalid for the {sc.actuator.name!r} actuator: use 'paper', which picks its law"
        )
    for what, vec in (("c", sc.c), ("x0", sc.x0)):
        if len(vec) != n:
            raise ValueError(f"{what} has {len(vec)} entries but the plant has order {n}: give one per state")
    if not isinstance(sc.sensors, Sensors):
        raise ValueError(f"sensors={sc.sensors!r} is invalid: give an sj.Sensors(m_r, m_l, b_r, b_l)")
    sc.sensors.check(n)
    if not all(np.isfinite(sc.x0)):
        raise ValueError(f"x0={sc.x0} is invalid: it must be finite")
    for i, ci in enumerate(sc.c):
        if not ci > 0:
            raise ValueError(f"c{i + 1}={ci} is invalid: the sliding surface (2.5) needs every c_i > 0")
    if not (np.isfinite(sc.eta) and sc.eta > 0):
        raise ValueError(f"eta={sc.eta} is invalid: the reaching condition needs a number eta > 0")
    if (check := getattr(sc.controller, "check", None)) is not None:
        check(n)
    check_plant(sc)
    check_controller(sc)
    check_positive_sets(sc, spread=1.0)
    _check_g_m(sc)


def check_positive_sets(sc: Scenario, spread: float, spreads: Mapping[str, float] | None = None) -> None:
    """The sets (scaled by ``spread``, or by ``spreads[name]`` for the names it holds) must keep
    the actuator inside its model (``Actuator.check``: slopes > 0, the backlash lines ordered) and
    the sensor breakpoints >= 0 (``Sensors.check_sets``)."""
    sc.actuator.scaled(spread, spreads).check(spread)
    sc.sensors.check_sets(spread, spreads)


class _Recorded(dict):
    """Nominal parameters that note which names h and g read, and name the valid ones on a typo."""

    def __init__(self, values: dict, fn: str, plant: str):
        super().__init__(values)
        self.used, self.fn, self.plant = set(), fn, plant

    def __getitem__(self, key):
        if key not in self:
            raise ValueError(
                f"plant {self.plant!r}: {self.fn} reads p[{key!r}], which is not in params: valid names are {', '.join(self) or 'none'}"
            )
        self.used.add(key)
        return super().__getitem__(key)

    def get(self, key, default=None):
        return self[key] if key in self else default


_TRACER_ERRORS = {
    jax.errors.TracerBoolConversionError: "a Python if, and, or or bool() on a traced value",
    jax.errors.TracerArrayConversionError: "a NumPy function (np.*) or np.asarray() on a traced value",
    jax.errors.TracerIntegerConversionError: "int() or a Python index computed from a traced value",
    jax.errors.ConcretizationTypeError: "float() or a value-dependent shape of a traced value",
}
_LIBRARIES = tuple(str(Path(m.__file__).parent) for m in (jax, np)) + (str(Path(__file__).parent),)


def traced(what: str, fn: Callable, *args):
    """``jax.eval_shape(fn, *args)``, where a function of the user's that JAX cannot trace raises a
    one-line ValueError naming ``what``, the line of the user's code and the jnp way to write it."""
    try:
        return jax.eval_shape(fn, *args)
    except tuple(_TRACER_ERRORS) as e:
        kind = next(words for cls, words in _TRACER_ERRORS.items() if isinstance(e, cls))
        frames = [f for f in traceback.extract_tb(e.__traceback__) if not f.filename.startswith(_LIBRARIES)]
        where = f" at {frames[-1].filename}:{frames[-1].lineno} ({(frames[-1].line or '').strip()})" if frames else ""
        raise ValueError(
            f"{what} cannot be traced by JAX{where}: {kind}; write it with jax.numpy only "
            "(jnp.where(cond, a, b) for an if, jnp.sin for np.sin, no float() or int() of its arguments)"
        ) from None


def check_plant(sc: Scenario) -> None:
    """h and g at x0 with nominal parameters: a finite scalar each, g > 0, every name read is a
    parameter; warn about parameters never read and about sets of zero width."""
    plant = sc.plant
    nominal = {k: jnp.asarray(u.nominal, jnp.float32) for k, u in plant.param_sets.items()}
    x0 = jnp.asarray(sc.x0, jnp.float32)
    used = set()
    values = {}
    for fn_name in ("h", "g"):
        p = _Recorded(nominal, fn_name, plant.name)
        out = getattr(plant, fn_name)(x0, p)
        used |= p.used
        shape = jnp.shape(out)
        if shape != ():
            raise ValueError(
                f"plant {plant.name!r}: {fn_name}(x, p) returned shape {shape}: it must return a scalar (x_n' = h + g u), e.g. index the last entry"
            )
        values[fn_name] = float(out)
        if not np.isfinite(values[fn_name]):
            raise ValueError(f"plant {plant.name!r}: {fn_name}(x0, nominal p) = {values[fn_name]}: it must be finite at x0 = {sc.x0}")
        fn = getattr(plant, fn_name)
        traced(f"plant {plant.name!r}: {fn_name}(x, p) ({getattr(fn, '__qualname__', fn)})", fn, x0, nominal)
    if not values["g"] > 0:
        raise ValueError(f"plant {plant.name!r}: g(x0, nominal p) = {values['g']:g} <= 0 at x0 = {sc.x0}: Assumption 2.1 needs g > 0")
    unused = sorted(set(nominal) - used)
    if unused:
        warnings.warn(f"plant {plant.name!r}: params {unused} are never read by h or g: they are drawn but change nothing", stacklevel=4)
    fixed = [k for k, u in sc.uncertain_params().items() if not np.all(u.radius > 0)]
    if fixed:
        warnings.warn(
            f"{fixed} have zero width (rho = 0 or nominal = 0): they are not uncertain, every draw uses the nominal", stacklevel=4
        )


def check_controller(sc: Scenario) -> None:
    """A user's controller, traced once in float32: ``step`` returns ``(v, state)`` with a scalar v
    and the state ``init`` gave (same structure, shapes and dtypes), or a one-line ValueError."""
    ctrl = sc.controller
    if isinstance(ctrl, (*PAPER_LAWS, PD, NaiveSMC)):  # the built-in ones are checked by the tests
        return
    who = lambda fn: f"controller {ctrl.name!r}: {getattr(fn, '__qualname__', fn)}"
    state = traced(f"{who(ctrl.init)} (init)", lambda: ctrl.init(sc, jnp.float32))
    y = jax.ShapeDtypeStruct((sc.order,), jnp.float32)
    out = traced(f"{who(ctrl.step)} (step)", lambda st, y: ctrl.step(st, y, sc), state, y)
    if not (isinstance(out, tuple) and len(out) == 2):
        raise ValueError(f"{who(ctrl.step)} (step) returned {_shapes(out)}: it must return a pair (v, state)")
    v, after = out
    if not isinstance(v, jax.ShapeDtypeStruct) or v.shape != ():
        raise ValueError(f"{who(ctrl.step)} (step) returned v = {_shapes(v)}: v must be a scalar (the plant has one input), e.g. v[0]")
    if _shapes(after) != _shapes(state):
        raise ValueError(
            f"{who(ctrl.step)} (step) changed its state from {_shapes(state)} (init) to {_shapes(after)}: "
            "return the state with the structure, shapes and dtypes init gave it (e.g. .astype(y.dtype))"
        )


def _shapes(tree) -> str:
    """A traced tree in words: its structure, each array as dtype[shape], e.g. (float32[2], int32[])."""
    return repr(jax.tree.map(lambda a: _Shape(f"{a.dtype}{list(a.shape)}"), tree))


class _Shape(str):
    __repr__ = str.__str__


def _check_g_m(sc: Scenario) -> None:
    """g_m > 0 over P and the box of the first measurement (Assumption 2.1 as the law sees it)."""
    y0 = sc.sensors.output(np.asarray(sc.x0), np.asarray(sc.sensors.b_r.nominal), np.asarray(sc.sensors.b_l.nominal))
    lo, hi = measured_box(sc, y0)
    p_lo, p_hi = sc.plant.param_box()
    g_m = float(plant_bounds(sc.plant, lo, hi, sc.c, p_lo, p_hi).g_m)
    if not g_m > 0:
        raise ValueError(f"g_m = {g_m:g} <= 0 over Q x P at x0: the uncertainty on the plant (rho) is too large for Assumption 2.1")


def built_in_actuator(spec: str | Actuator, rho: float) -> Actuator:
    """The actuator of a name ("deadzone" | "backlash"): Section 5's, its sets ``nominal +/- rho``;
    an ``sj.Actuator`` is returned as it is."""
    if isinstance(spec, Actuator):
        return spec
    if spec not in BUILT_IN_ACTUATORS:
        raise ValueError(f"actuator={spec!r} is invalid: use one of {ACTUATORS} or an sj.Actuator (sj.DeadZone, sj.Backlash)")
    return BUILT_IN_ACTUATORS[spec].paper(rho)


def make_scenario(
    plant: Plant,
    actuator: Actuator,
    *,
    c,
    x0,
    eta: float,
    sensors: Sensors | None = None,
    controller=None,
    name: str | None = None,
) -> Scenario:
    """A validated scenario of components: the ``plant`` (an ``sj.Plant``), its ``actuator`` (an
    ``sj.Actuator``: ``sj.DeadZone(...)``, ``sj.Backlash(...)``, Section 5's ``sj.DeadZone.paper()``,
    a user's own), its ``sensors`` (an ``sj.Sensors``; default Section 5's on every channel,
    ``sj.Sensors.paper(plant.order)``) and its ``controller`` (``sj.Theorem3(theta)``,
    ``sj.Theorem4(theta, theta_rule, gain)``, ``sj.PD(gains)``, ``sj.NaiveSMC()``, a user's
    ``sj.Controller(name, init, step)``; default the paper's law for the actuator with its
    defaults: Theorem 3 for a memoryless one, Theorem 4 for one with memory); the surface ``c``,
    the initial state ``x0`` and the reaching rate ``eta``. The names and shorthands ("deadzone",
    rho, theta=..., controller="pd") are :func:`paper_scenario`'s.
    """
    if not isinstance(plant, Plant):
        raise ValueError(
            f"plant={plant!r} is invalid: give an sj.Plant (sj.robot_arm(), sj.jerk_duffing(), a user's own); the names are sj.paper_scenario's"
        )
    if not isinstance(actuator, Actuator):
        raise ValueError(
            f"actuator={actuator!r} is invalid: give an sj.Actuator (sj.DeadZone.paper(), sj.Backlash(...), a user's own); "
            "the names are sj.paper_scenario's"
        )
    if not is_real(eta):  # a number: validate() checks its value
        raise ValueError(f"eta={eta!r} is invalid: the reaching condition needs a number eta > 0")
    if name is not None and not isinstance(name, str):
        raise ValueError(f"name={name!r} is invalid: give a string, or None for the actuator's name")
    if controller is not None and not is_controller(controller):
        raise ValueError(
            f"controller={controller!r} is invalid: give a controller (sj.Theorem3(...), sj.Theorem4(...), sj.PD(...), "
            "sj.NaiveSMC(), sj.Controller(name, init, step)); the names are sj.paper_scenario's"
        )
    sc = Scenario(
        plant=plant,
        actuator=actuator,
        sensors=Sensors.paper(plant.order) if sensors is None else sensors,
        c=_tuple(c, None, "c"),
        eta=float(eta),
        x0=_tuple(x0, None, "x0"),
        controller=resolve_controller("paper", actuator) if controller is None else controller,
        name=name or actuator.name,
    )
    validate(sc)
    return sc


SECTION5 = {"c": (0.1, 1.5), "x0": (0.5, 0.0), "eta": 0.01}  # and theta = (1.1, 1.1), the laws' default

_OVERRIDES = ("theta", "theta_rule", "gain", "x0", "eta", "c", "controller", "baseline_gains", "name", "sensors")


def is_paper_scenario(sc: Scenario) -> bool:
    """The robot of Section 5 with the paper's surface, initial state and eta (its Figs. 4-6)."""
    return sc.plant.name == "robot_arm" and all(
        np.array_equal(np.atleast_1d(getattr(sc, k)), np.atleast_1d(v)) for k, v in SECTION5.items()
    )


def paper_scenario(actuator: str | Actuator, rho: float = 0.15, **overrides) -> Scenario:
    """The Section 5 scenario: the one-link robot, 15% uncertainty, x(0) = (0.5, 0), eta = 0.01,
    c = (0.1, 1.5). The paper simulated the backlash case; the dead-zone case uses the same numbers.
    ``actuator``: "backlash" | "deadzone" (with ``rho``), or an ``sj.Actuator`` with its own sets.

    ``overrides``: theta=(t1, t2), theta_rule="adaptive"|"constant", gain="derived"|"as_printed",
    x0, eta, c, controller, baseline_gains, name, sensors (an ``sj.Sensors``).
    """
    bad = sorted(set(overrides) - set(_OVERRIDES))
    if bad:
        raise ValueError(f"unknown override {bad[0]!r}: valid overrides are {', '.join(_OVERRIDES)}")
    o = {**SECTION5, **overrides}
    plant = robot_arm(rho=rho)  # its sets check rho
    act = built_in_actuator(actuator, rho)
    law = {k: o.pop(k, None) for k in ("theta", "theta_rule", "gain", "baseline_gains")}
    controller = resolve_controller(o.pop("controller", "paper"), act, **law)
    sensors = o.pop("sensors", None) or Sensors.paper(plant.order, rho)
    return make_scenario(plant, act, sensors=sensors, controller=controller, **o)
