#!/usr/bin/env python
"""A saturating actuator through the public API only: the Section 5 dead zone followed by
|u| <= u_max, as one class, run through the Monte Carlo, the worst-case search and sj.certify.

The Section 5 design does not know about the saturation (its gains are the dead zone's), so the
question is at which u_max it stops being certified and at which it stops holding. The
certificate needs every output for a held command: the class provides it (the dead zone's input
set, clipped). Prints one row per u_max.

    python experiments/saturation.py                          # u_max 40 20 10 5 3 2 1
    python experiments/saturation.py --u-max 8 6 4 --n 500 --budget 128
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
from _args import check_horizon, guarded, number, parser

import sandwich_jax as sj
from sandwich_jax.search import worst_case_search

PROG = "saturation.py"


@dataclasses.dataclass(frozen=True)
class SaturatedDeadZone(sj.DeadZone):
    """The dead zone (2.3) followed by a saturation: u = clip(N(v), -u_max, u_max). Its uncertain
    parameters are the dead zone's; u_max is exact. Its gains terms are the dead zone's (the
    Section 5 design does not know the saturation); its output, its input set for a held command
    (what the certificate needs) and its diagnostics' output are clipped."""

    u_max: float = math.inf
    name: ClassVar[str] = "saturated_deadzone"
    label: ClassVar[str] = "saturated dead-zone"

    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        return sj.DeadZone.param_names()

    def __post_init__(self):
        super().__post_init__()
        if not (isinstance(self.u_max, (int, float)) and self.u_max > 0):
            raise ValueError(f"u_max={self.u_max!r} is invalid: give a number > 0")

    def _clip(self, u):
        return jnp.clip(u, -self.u_max, self.u_max)

    def actuate(self, u_prev, v, p):
        u, mode = super().actuate(u_prev, v, p)
        return self._clip(u), mode

    def input_set(self, sets, case, va, vb):
        lo, hi = super().input_set(sets, case, va, vb)  # clip is non-decreasing: the clipped set is sound
        return self._clip(lo), self._clip(hi)

    def engaged_input(self, a1, a2, v, case):
        return self._clip(super().engaged_input(a1, a2, v, case))


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--u-max", type=number(float, "--u-max", 0), nargs="+", default=[40.0, 20.0, 10.0, 5.0, 3.0, 2.0, 1.0])
    ap.add_argument("--n", type=number(int, "--n", 0), default=1000, help="Monte Carlo draws per u_max (default 1000)")
    ap.add_argument("--budget", type=number(int, "--budget", 32, exclusive=False), default=256, help="worst-case simulations (default 256)")
    ap.add_argument("--t-final", type=number(float, "--t-final", 0), default=10.0, help="simulated time in s (default 10)")
    ap.add_argument("--dt", type=number(float, "--dt", 0), default=1e-3, help="control period in s, also certified (default 1e-3)")
    args = ap.parse_args(argv)
    check_horizon(args.t_final, args.dt)
    base = sj.paper_scenario("deadzone").actuator
    print(f"{'u_max':>6s} {'MC violated':>12s} {'MC width/eps':>13s} {'worst width/eps':>16s} {'certificate':>12s}  seconds")
    for u_max in args.u_max:
        t0 = time.perf_counter()
        sc = sj.paper_scenario(SaturatedDeadZone(**base.params(), u_max=u_max), name=f"saturated_{u_max:g}")
        r = sj.run_montecarlo(sc, args.n, t_final=args.t_final, dt=args.dt, recording=sj.Recording(0, 0, 0))
        c = r.counts()
        ws = worst_case_search(sc, budget=args.budget, popsize=32, t_final=args.t_final, dt=args.dt)
        cert = sj.certify(sc, dt=args.dt)
        print(
            f"{u_max:6g} {c['violated']:>7d}/{c['draws']:<4d} {float(np.nanmax(r.width_ratio)):13.3g} "
            f"{ws.best_value:16.3g} {cert.status:>12s}  {time.perf_counter() - t0:.0f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
