"""The actuator family: the dead zone (2.3) and the sampled backlash (2.4) as frozen dataclasses
whose fields are their uncertain parameters (``sj.Uncertain``); a user's actuator is one more.

An actuator owns everything the rest of the package needs to know about it:

- ``params()``: its uncertain parameters by name (the Monte Carlo draws them; ``param_names()``);
- ``actuate(u_prev, v, p)``: the sampled map, ``(u, mode)`` for the command v held after the
  output u_prev, with the TRUE values ``p[name]`` of this draw;
- ``allowances(c_n)``: its terms in the gains of (3.15)/(4.4), from the sets only;
- ``input_set(sets, case, va, vb)``: every output for a held command in [va, vb] (the certificate);
- ``check(spread)``: its sets, scaled, must stay inside the model (a ``SetsError`` otherwise);
- ``line(up)``, ``engaged_input(...)``, ``engagement_reach()``: what the certificate's diagnostics
  and command bounds need.

``memory``: the output depends on the history (the backlash): the paper's law for it is Theorem 4,
whose observer needs ``gap()`` and ``engagement()``; a memoryless actuator gets Theorem 3.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import jax.numpy as jnp

from ._interval import round_down, round_up, times_range
from ._nonlinearities import GAP, LEFT, RIGHT, backlash_mode, dead_zone
from ._uncertain import SetsError, Uncertain, spread_words


@dataclasses.dataclass(frozen=True)
class Actuator(abc.ABC):
    """Base of the actuator family: subclasses declare their parameters as ``Uncertain`` fields
    (scalars) and implement the abstract methods below (see the module docstring); a subclass that
    lacks one cannot be made (a TypeError naming the missing methods)."""

    name: ClassVar[str] = "actuator"  # in summaries, and the shorthand of a built-in
    label: ClassVar[str] = ""  # in words, "the {label} actuator" (default: the name)
    memory: ClassVar[bool] = False
    section5: ClassVar[dict | None] = None  # the nominals of Section 5, for a built-in

    @classmethod
    def paper(cls, rho: float = 0.15) -> Actuator:
        """The actuator of Section 5: its nominals, each with relative uncertainty ``rho``."""
        if cls.section5 is None:
            raise ValueError(f"{cls.__name__} has no Section 5 numbers: give its sets, {cls.__name__}(...)")
        return cls(**{k: Uncertain(v, rho) for k, v in cls.section5.items()})

    def __post_init__(self):
        for k in self.param_names():
            value = getattr(self, k)
            if not (isinstance(value, Uncertain) and value.size == 1):
                raise ValueError(f"{type(self).__name__} {k}={value!r} is invalid: give a scalar sj.Uncertain(nominal, rho)")

    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        """The uncertain parameters' names: every field (override it for exact fields)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def params(self) -> dict[str, Uncertain]:
        """The uncertain parameters, in ``param_names()`` order."""
        return {k: getattr(self, k) for k in self.param_names()}

    def scaled(self, spread: float, spreads=None) -> Actuator:
        """The actuator with every set ``spread`` times wider (``spreads[name]`` for the names it holds)."""
        spreads = spreads or {}
        return dataclasses.replace(self, **{k: u.scaled(spreads.get(k, spread)) for k, u in self.params().items()})

    @abc.abstractmethod
    def actuate(self, u_prev, v, p):
        """``(u, mode)``: the output for the command v held after u_prev, true values ``p[name]``."""

    @abc.abstractmethod
    def allowances(self, c_n: float) -> tuple[float, float, float, float]:
        """(A_r, A_l, D_r, D_l): the actuator's terms in the gains of (3.15)/(4.4), from the sets."""

    @abc.abstractmethod
    def input_set(self, sets: dict, case, va, vb):
        """(lo, hi): every output for a held command in [va, vb] over the boxes ``sets[name] = (lo, hi)``."""

    @abc.abstractmethod
    def check(self, spread: float = 1.0) -> None:
        """A ``SetsError`` unless the sets (already scaled by ``spread``) stay inside the model."""

    @abc.abstractmethod
    def line(self, up: bool) -> tuple[str, str]:
        """The (slope, breakpoint) names of the line a positive (``up``) or negative command engages."""

    @abc.abstractmethod
    def engaged_input(self, a1, a2, v, case):
        """The output on the commanded line with slope a1 and breakpoint a2 (diagnostics)."""

    @abc.abstractmethod
    def engagement_reach(self) -> tuple[float, float, float]:
        """What the command may reach beyond theta K: (right, left, growth per DOWN sample)."""

    def printed_left_allowance(self, c_n: float) -> float:
        """A_l as printed in (4.4b), which only the backlash has (Theorem 4's ``gain="as_printed"``)."""
        raise ValueError(
            f"gain='as_printed' is invalid for the {self.label or self.name} actuator: (4.4b) as printed is the backlash's; use gain='derived'"
        )

    def _check_slopes(self, slopes, spread: float) -> None:
        for slope in slopes:
            u = getattr(self, slope)
            if not u.lo > 0:
                rho, where = spread_words(u, spread)
                raise SetsError(
                    f"{rho} makes {slope}^min = {float(u.lo):g} <= 0{where}: the actuator slope must stay positive (rho*spread < 1)"
                )


@dataclasses.dataclass(frozen=True)
class DeadZone(Actuator):
    """The dead zone (2.3): u = mu_r (v - beta_r) for v >= beta_r, 0 inside, mu_l (v + beta_l) for
    v <= -beta_l. Memoryless: the paper's law is Theorem 3."""

    mu_r: Uncertain
    mu_l: Uncertain
    beta_r: Uncertain
    beta_l: Uncertain
    name: ClassVar[str] = "deadzone"
    label: ClassVar[str] = "dead-zone"
    section5: ClassVar[dict] = {"mu_r": 1.0, "mu_l": 0.7, "beta_r": 0.1, "beta_l": 0.1}

    def actuate(self, u_prev, v, p):
        u = dead_zone(v, p["mu_r"], p["mu_l"], p["beta_r"], p["beta_l"])
        mode = jnp.where(v >= p["beta_r"], RIGHT, jnp.where(v <= -p["beta_l"], LEFT, GAP)).astype(jnp.int8)
        return u, mode

    def allowances(self, c_n: float) -> tuple[float, float, float, float]:
        """(3.15): A = c_n mu^max beta^max, D = c_n mu^min on each side."""
        A_r = c_n * float(self.mu_r.hi) * float(self.beta_r.hi)
        A_l = c_n * float(self.mu_l.hi) * float(self.beta_l.hi)
        return A_r, A_l, c_n * float(self.mu_r.lo), c_n * float(self.mu_l.lo)

    def input_set(self, sets: dict, case, va, vb):
        """u = max(0, mu_r (v - beta_r)) for v >= 0 (case RIGHT), min(0, mu_l (v + beta_l)) for
        v <= 0 (LEFT), 0 for v = 0 (GAP), over the float64 boxes ``sets[name] = (lo, hi)``."""
        (mr_lo, mr_hi), (ml_lo, ml_hi) = sets["mu_r"], sets["mu_l"]
        (br_lo, br_hi), (bl_lo, bl_hi) = sets["beta_r"], sets["beta_l"]
        up_lo = jnp.maximum(0.0, times_range(round_down(va - br_hi), mr_lo, mr_hi)[0])
        up_hi = jnp.maximum(0.0, times_range(round_up(vb - br_lo), mr_lo, mr_hi)[1])
        dn_lo = jnp.minimum(0.0, times_range(round_down(va + bl_lo), ml_lo, ml_hi)[0])
        dn_hi = jnp.minimum(0.0, times_range(round_up(vb + bl_hi), ml_lo, ml_hi)[1])
        zero = jnp.zeros_like(va)
        return jnp.where(case == RIGHT, up_lo, jnp.where(case == LEFT, dn_lo, zero)), jnp.where(
            case == RIGHT, up_hi, jnp.where(case == LEFT, dn_hi, zero)
        )

    def check(self, spread: float = 1.0) -> None:
        """Slopes > 0 and breakpoints >= 0 over the sets (these already scaled by ``spread``)."""
        self._check_slopes(("mu_r", "mu_l"), spread)
        for brk in ("beta_r", "beta_l"):
            if not getattr(self, brk).lo >= 0:
                rho, where = spread_words(getattr(self, brk), spread)
                raise SetsError(f"{rho} makes {brk}^min < 0{where}: dead-zone breakpoints must stay >= 0")

    def line(self, up: bool) -> tuple[str, str]:
        """The (slope, breakpoint) of the line a positive (``up``) or negative command engages."""
        return ("mu_r", "beta_r") if up else ("mu_l", "beta_l")

    def engaged_input(self, a1, a2, v, case):
        """The output on the commanded line with slope a1 and breakpoint a2 (diagnostics)."""
        return jnp.where(case == RIGHT, jnp.maximum(0.0, a1 * (v - a2)), jnp.minimum(0.0, a1 * (v + a2)))

    def engagement_reach(self) -> tuple[float, float, float]:
        """No engagement point to reach: the command is theta K alone."""
        return 0.0, 0.0, 0.0


@dataclasses.dataclass(frozen=True)
class Backlash(Actuator):
    """The sampled backlash (2.4): u = clip(u_prev, nu (v - c_r), nu (v - c_l)). Its output
    remembers the history: the paper's law is Theorem 4 with the engagement observer (4.5)."""

    nu: Uncertain
    c_r: Uncertain
    c_l: Uncertain
    name: ClassVar[str] = "backlash"
    label: ClassVar[str] = "backlash"
    memory: ClassVar[bool] = True
    section5: ClassVar[dict] = {"nu": 1.0, "c_r": 0.1, "c_l": -0.1}

    def actuate(self, u_prev, v, p):
        return backlash_mode(u_prev, v, p["nu"], p["c_r"], p["c_l"])

    def allowances(self, c_n: float) -> tuple[float, float, float, float]:
        """(4.4): A_r = c_n nu^max |c_r|^max; A_l = c_n nu^max |c_l|^max (derived from the reaching
        condition on the left line, docs/design.md section 3); D = c_n nu^min. |c_r|^max equals
        the printed c^_r + rho_cr whenever c^_r > 0 (Section 5)."""
        nu_max, nu_min = float(self.nu.hi), float(self.nu.lo)
        A_r = c_n * nu_max * float(self.c_r.abs_max)
        A_l = c_n * nu_max * float(self.c_l.abs_max)
        return A_r, A_l, c_n * nu_min, c_n * nu_min

    def printed_left_allowance(self, c_n: float) -> float:
        """A_l as printed in (4.4b): c_n nu^max (c^_l + rho_cl), too small for a negative c^_l
        (Theorem 4's ``gain="as_printed"`` reads it)."""
        return c_n * float(self.nu.hi) * (self.c_l.nominal + float(self.c_l.radius))

    def input_set(self, sets: dict, case, va, vb):
        """nu (v - c_r) <= u <= nu (v - c_l) whatever the history, over the boxes ``sets``."""
        (nu_lo, nu_hi), (_cr_lo, cr_hi), (cl_lo, _cl_hi) = sets["nu"], sets["c_r"], sets["c_l"]
        lo = times_range(round_down(va - cr_hi), nu_lo, nu_hi)[0]
        hi = times_range(round_up(vb - cl_lo), nu_lo, nu_hi)[1]
        return lo, hi

    def check(self, spread: float = 1.0) -> None:
        """nu > 0 and c_l < c_r over the sets (these already scaled by ``spread``)."""
        self._check_slopes(("nu",), spread)
        if not self.c_l.hi < self.c_r.lo:
            where = "" if spread == 1.0 else f" at spread={spread}"
            raise SetsError(
                f"c_l^max = {float(self.c_l.hi):g} >= c_r^min = {float(self.c_r.lo):g}{where}: "
                "the backlash needs c_l < c_r for every value in the sets"
            )

    def line(self, up: bool) -> tuple[str, str]:
        return ("nu", "c_r") if up else ("nu", "c_l")

    def engaged_input(self, a1, a2, v, case):
        """Engaged on the commanded line, the least favourable input."""
        return a1 * (v - a2)

    def gap(self) -> tuple[float, float]:
        """``(d_min, d_max)`` of the gap d = c_r - c_l over the sets."""
        return float(self.c_r.lo - self.c_l.hi), float(self.c_r.hi - self.c_l.lo)

    def engagement(self) -> tuple:
        """[c_r^min, c_r^max]: the right engagement point w_0 = u_0/nu + c_r at u_0 = 0."""
        return self.c_r.lo, self.c_r.hi

    def engagement_reach(self) -> tuple[float, float, float]:
        """What the adaptive rule (4.5) may command beyond theta K: up to whi <= max(d_max, c_r^max)
        on the right, |v_0| <= d_max - wlo_0 on the left, and delta = d_max - d_min, the growth of
        the left command per DOWN sample."""
        d_min, d_max = self.gap()
        return max(d_max, float(self.c_r.hi)), d_max - min(0.0, float(self.c_r.lo)), d_max - d_min


BUILT_IN = {"deadzone": DeadZone, "backlash": Backlash}
