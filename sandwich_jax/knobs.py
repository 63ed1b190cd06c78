"""The margin's knobs (docs/design.md section 11): what a margin varies, one class each. A knob
k is a number whose design value is ``start``; ``at(k)`` gives the closed loop there (scenario,
control period, spread of the sets); "larger is worse" is the contract the search relies on: it
walks up from the start until a trajectory leaves the band, and certifies below that. A new knob
is one more subclass; the margin's summary, headline and figure read its ``name``, ``words``,
``label`` and ``limit``.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import ClassVar

from ._scenario import Scenario
from ._uncertain import is_real


class Knob(abc.ABC):
    """Base of the knob family (see the module docstring)."""

    name: ClassVar[str]  # in summaries and on the command line
    words: ClassVar[str]  # after a value in a sentence: "certified up to 1.25 {words}"
    label: ClassVar[str]  # the figure's axis, with its unit
    limit: ClassVar[float]  # the search stops here: no failure up to it gives upper = inf
    least: ClassVar[float] = 0.0  # the knob's values lie in (least, limit]; the closed loop is not defined at least or below
    per_parameter: ClassVar[bool] = False  # a sensitivity row per uncertain parameter makes sense

    @abc.abstractmethod
    def start(self, sc: Scenario, dt: float) -> float:
        """The design value: where the search starts."""

    @abc.abstractmethod
    def at(self, sc: Scenario, k: float, dt: float, only: str | None = None) -> tuple[Scenario, float, float, tuple]:
        """(scenario, dt, spread, spreads) of the closed loop at knob value ``k``; ``only``: one
        parameter's set alone (``per_parameter`` knobs)."""

    def check(self, k, name: str | None = None) -> float:
        """``k`` as a float, or a one-line ValueError unless ``least < k <= limit`` (``name``: what
        the message calls k, by default the knob's name)."""
        if not (is_real(k) and math.isfinite(float(k)) and self.least < float(k) <= self.limit):
            raise ValueError(f"{name or self.name}={k!r} is invalid: give a {self.name} value in ({self.least:g}, {self.limit:g}]")
        return float(k)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Spread(Knob):
    """The parameter sets scaled by k (1: the design sets); ``only``: one parameter's set alone."""

    name, words, label, limit, per_parameter = (
        "spread",
        "times the modelled uncertainty",
        "parameter spread k (1 = the design sets)",
        4.0,
        True,
    )

    def start(self, sc, dt):
        return 1.0

    def at(self, sc, k, dt, only=None):
        return (sc, dt, 1.0, ((only, k),)) if only else (sc, dt, k, ())


class Period(Knob):
    """The control period Ts = k seconds."""

    name, words, label, limit = "dt", "s control period", "control period Ts [s]", 0.05

    def start(self, sc, dt):
        return dt

    def at(self, sc, k, dt, only=None):
        return sc, k, 1.0, ()


class Theta(Knob):
    """The paper's law with theta1 = theta2 = k ((3.15), (4.4))."""

    name, words, label, limit, least = "theta", "for theta1 = theta2", "theta1 = theta2", 20.0, 1.0  # (3.15) and (4.5) need theta > 1, >= 1

    def start(self, sc, dt):
        return float(sc.controller.theta[0])

    def at(self, sc, k, dt, only=None):
        return dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, theta=(k, k))), dt, 1.0, ()


KNOBS = {k.name: k for k in (Spread(), Period(), Theta())}


def knob_of(knob: str | Knob) -> Knob:
    """The knob of a name ("spread", "dt", "theta") or a Knob itself; ValueError otherwise."""
    if isinstance(knob, Knob):
        return knob
    if isinstance(knob, str) and knob in KNOBS:
        return KNOBS[knob]
    raise ValueError(f"knob={knob!r} is invalid: use one of {tuple(KNOBS)} or an instance of a Knob subclass")
