"""The paper's closed loop as the checker knows it, written from the paper, not from sandwich_jax:
the Section 5 robot (h of (2.1)) or a user's plant from its jaxpr text (``equations``), the
controller's box Q(y) (3.6) and its width eps(y) (3.9)-(3.11), the gains of Theorem 3
(3.12)-(3.15) and Theorem 4 (4.4) (theta constant, or the backlash's adaptive theta of (4.5):
``adaptive``), and the actuators' input sets (2.3) dead zone, (2.4) backlash.

A ``Claim`` is read from the certificate's inputs; anything else (a plant of another order or with
a hand-written bound, the as-printed gain (4.4b)) raises ``CannotCheck``.
"""

from __future__ import annotations

import math

import numpy as np

from .adaptive import observer
from .arith import OUT, add, cos, dn, mag, mul, neg, point, sin, sqr, sub, up
from .equations import Program
from .errors import CannotCheck, Failed

GAIN_RTOL, CASE_TOL = 3e-5, 1e-5  # the float32 law against the real one: measured (docs/design.md section 8)


def h_robot(x1, x2, p, mode=OUT):
    """h = -a1 x2 + a2 x2^2 cos(x1) - a3 sin(x1) (Section 5, g = 1), by interval operations in this
    order: the natural interval extension the law itself evaluates for h_M (3.12)."""
    t1 = mul(neg(p["a1"]), x2, mode)
    t2 = mul(mul(p["a2"], sqr(x2, mode), mode), cos(x1, mode), mode)
    return sub(add(t1, t2, mode), mul(p["a3"], sin(x1, mode), mode), mode)


class Plant:
    """h and g of (2.1) over boxes and at points: the Section 5 robot's (g = 1), or a user's order-2
    plant from the jaxpr text of h and g that its file carries (``equations``)."""

    def __init__(self, inputs: dict):
        name, eq = inputs["plant"], inputs.get("equations")
        if inputs["order"] != 2:
            raise CannotCheck(f"the plant {name!r} of order {inputs['order']}: the layer invariant is of order-2 plants")
        self.programs = None
        if eq is None:
            if name != "robot_arm":
                raise CannotCheck(
                    f"the plant {name!r}: its file carries no equations (h, g) and this checker has the Section 5 robot's only"
                )
            self.names = ("a1", "a2", "a3")
        elif "bound" in eq:
            raise CannotCheck(
                f"the plant {name!r} has a hand-written bound (Plant.bound): the law's h_M, g_m, g_M are its, not its equations'"
            )
        else:
            self.names = tuple(eq["params"])
            self.programs = {k: Program(eq[k]["jaxpr"], eq[k]["consts"]) for k in ("h", "g")}

    def interval(self, key: str, x1, x2, p: dict, mode=OUT):
        """h or g ("h", "g") over x1 x x2 (intervals of arrays) x p ({name: (lo, hi)}), an OUT or
        IN interval of the law's natural interval extension; the robot's g: None (exactly 1)."""
        if self.programs is None:
            return h_robot(x1, x2, p, mode) if key == "h" else None
        x = tuple(np.stack(np.broadcast_arrays(x1[e], x2[e]), -1) for e in (0, 1))
        pv = tuple(np.array([p[n][e] for n in self.names], float) for e in (0, 1))
        shape = x[0].shape[:-1]
        return tuple(np.broadcast_to(np.asarray(e, float), shape) for e in self.programs[key].interval(x, pv, mode))

    def x2_rate(self, x, p: dict, u: float) -> float:
        """x2' = h(x, p) + g(x, p) u at the point x (float64), p {name: value}."""
        if self.programs is None:
            return -p["a1"] * x[1] + p["a2"] * x[1] ** 2 * math.cos(x[0]) - p["a3"] * math.sin(x[0]) + u
        pv = np.array([p[n] for n in self.names], float)
        h, g = (float(self.programs[k].point(x, pv)) for k in ("h", "g"))
        return h + g * u


class Claim:
    """The claim's numbers: the law's (design) sets, the sensors, c, eta, theta, dt, the band."""

    def __init__(self, inputs: dict):
        self.inputs = inputs
        ctrl = inputs["controller"]
        self.plant = Plant(inputs)
        if inputs["actuator"] not in ("deadzone", "backlash"):
            raise CannotCheck(f"the actuator {inputs['actuator']!r}: this checker has the dead zone (2.3) and the backlash (2.4)")
        self.adaptive = ctrl["theta_rule"] == "adaptive"
        if not (ctrl["theta_rule"] == "constant" or (self.adaptive and inputs["actuator"] == "backlash")):
            raise CannotCheck(
                f"the theta rule {ctrl['theta_rule']!r} of the {inputs['actuator']}: this checker has a constant theta and the backlash's adaptive (4.5)"
            )
        if ctrl["gain"] != "derived":
            raise CannotCheck(f"the gain rule {ctrl['gain']!r}: this checker has the derived gains of (3.15)/(4.4) only")
        self.c = [float(v) for v in inputs["c"]]
        self.eta, self.dt = float(inputs["eta"]), float(inputs["dt"])
        self.theta = [float(v) for v in ctrl["theta"]]
        self.band, self.b1 = float(inputs["band"]), float(inputs["b1"])
        self.m_r, self.m_l = np.asarray(inputs["m_r"], float), np.asarray(inputs["m_l"], float)
        self.gain_rtol, self.case_tol = float(inputs["model"]["gain_rtol"]), float(inputs["model"]["case_tol"])
        if not (self.gain_rtol >= GAIN_RTOL and self.case_tol >= CASE_TOL):  # NaN fails too
            raise Failed(
                f"the law's float32 model (gain_rtol {self.gain_rtol!r}, case_tol {self.case_tol!r}) is narrower than the measured "
                f"{GAIN_RTOL:g} and {CASE_TOL:g} (check 0)"
            )
        law = {"deadzone": "theorem3", "backlash": "theorem4"}[inputs["actuator"]]
        if ctrl["name"] != law:
            raise CannotCheck(f"the controller {ctrl['name']!r}: this checker has the law of the {inputs['actuator']}, {law}")
        d = inputs["design"]
        self.design = {k: (np.asarray(v["lo"], float), np.asarray(v["hi"], float)) for k, v in d.items()}
        self.radius = {k: np.asarray(v["radius"], float) for k, v in d.items()}
        self.nominal = {k: np.asarray(v["nominal"], float) for k, v in d.items()}
        for k, (lo, hi) in self.design.items():  # the controller's sets are nominal +- radius (to rounding)
            nom, rad = self.nominal[k], self.radius[k]
            err = 4 * np.spacing(np.abs(nom) + rad)
            if not (np.all(rad >= 0) and np.all(np.abs(lo - (nom - rad)) <= err) and np.all(np.abs(hi - (nom + rad)) <= err)):
                raise Failed(f"the design set of {k} is not nominal +- radius with radius >= 0 (check 0)")
        check_signs(inputs["actuator"], {k: v for k, v in self.design.items()}, "the design")
        self.observer = observer(self.design) if self.adaptive else None
        if not (self.dt > 0 and all(v > 0 for v in self.c) and self.eta > 0 and np.all(self.m_r > 0) and np.all(self.m_l > 0)):
            raise ValueError("dt, c, eta and the sensor slopes must be > 0")
        self.allow = self._allowances()

    def eps_max(self):
        """eps^max = sum_i c_i (b_r^max + b_l^max)_i, the widest Q_i (the y = 0 box) (3.9)-(3.11),
        as an interval of the real number."""
        (_, br), (_, bl) = self.design["b_r"], self.design["b_l"]
        lo = hi = 0.0
        for i, ci in enumerate(self.c):
            lo, hi = add((lo, hi), mul(point(ci), add(point(br[i]), point(bl[i]))))
        return float(lo), float(hi)

    def _allowances(self):
        """(A_r, A_l, D_r, D_l) as intervals: (3.15) A = c_n mu^max beta^max, D = c_n mu^min; (4.4)
        A = c_n nu^max |c|^max, D = c_n nu^min."""
        cn, d = point(self.c[-1]), self.design
        hi = lambda k: point(d[k][1])
        if self.inputs["actuator"] == "deadzone":
            A_r, A_l = mul(mul(cn, hi("mu_r")), hi("beta_r")), mul(mul(cn, hi("mu_l")), hi("beta_l"))
            return A_r, A_l, mul(cn, point(d["mu_r"][0])), mul(cn, point(d["mu_l"][0]))
        absmax = lambda k: add(point(np.abs(self.nominal[k])), point(self.radius[k]))
        A_r, A_l = mul(mul(cn, hi("nu")), absmax("c_r")), mul(mul(cn, hi("nu")), absmax("c_l"))
        D = mul(cn, point(d["nu"][0]))
        return A_r, A_l, D, D

    def x_end(self, y, cls, end, mode, ch, b_r=None, b_l=None):
        """One end (``end`` 0: lower, 1: upper) on channel ch of the box of states consistent with y
        for breakpoints in b_r, b_l, by default the sets the controller knows (b^ +- rho): then the
        box is Q(y) (3.6). y > 0: y/m_r + b_r; y < 0: y/m_l - b_l; y = 0: [-b_l^max, b_r^max].
        Rounded so that OUT makes the box larger and IN smaller."""
        b_r, b_l = (self.design["b_r"] if b_r is None else b_r), (self.design["b_l"] if b_l is None else b_l)
        pick = lambda b: (b[0][ch], b[1][ch])
        return state_end(y, cls, end, mode, self.m_r[ch], self.m_l[ch], pick(b_r), pick(b_l))

    def gains(self, lo, hi, mode):
        """K_r, K_l of (3.15)/(4.4) over Q = [lo, hi] (arrays (N, 2)) and P: upper bounds (OUT) or
        lower bounds (IN) of their real values. (3.12) h_M = max |h|, g_m, g_M by ``Plant.interval``;
        (3.13) sigma_M = c1 max |x2|; (3.14) rho_M = sigma_M + c2 h_M; K = (eta + rho_M + g_M A)/(g_m D)."""
        r, other = (up, dn) if mode == OUT else (dn, up)
        p = {k: self.design[k] for k in self.plant.names}
        x1, x2 = (lo[:, 0], hi[:, 0]), (lo[:, 1], hi[:, 1])
        H, G = self.plant.interval("h", x1, x2, p, mode), self.plant.interval("g", x1, x2, p, mode)
        h_M = mag(H)
        sigma = r(self.c[0] * np.maximum(np.abs(lo[:, 1]), np.abs(hi[:, 1])))
        rho = r(sigma + r(self.c[1] * h_M))
        end = 1 if mode == OUT else 0
        out = []
        for A, D in ((self.allow[0], self.allow[2]), (self.allow[1], self.allow[3])):
            if G is None:  # g = 1 (Section 5): g_M A and g_m D are A and D exactly
                out.append(r(r(r(self.eta + rho) + A[end]) / D[1 - end]))
            else:  # g_M, g_m: the ends of g's extension (upper and lower bounds OUT, inside them IN); NaN where g_m may be <= 0
                out.append(np.where(G[0] > 0, r(r(r(self.eta + rho) + r(G[1] * A[end])) / other(G[0] * D[1 - end])), np.nan))
        return out


def check_signs(actuator: str, sets: dict, where: str) -> None:
    """The signs the equations assume, over every value of the sets ({name: (lo, hi)}): slopes > 0,
    breakpoints >= 0 (dead zones), c_l < c_r (backlash), lo <= hi."""
    lo = lambda k: np.min(sets[k][0])
    for k, (a, b) in sets.items():
        if not np.all(np.asarray(a) <= np.asarray(b)):
            raise Failed(f"{where}: the set of {k} has lo > hi (check 0)")
    slopes, gaps = (("mu_r", "mu_l"), ("beta_r", "beta_l", "b_r", "b_l")) if actuator == "deadzone" else (("nu",), ("b_r", "b_l"))
    if not (all(lo(k) > 0 for k in slopes) and all(lo(k) >= 0 for k in gaps)):
        raise Failed(f"{where}: a slope {slopes} is not > 0 or a breakpoint {gaps} not >= 0 over its set (check 0)")
    if actuator == "backlash" and not np.max(sets["c_l"][1]) < np.min(sets["c_r"][0]):
        raise Failed(f"{where}: c_l^max >= c_r^min (the backlash needs c_l < c_r) (check 0)")


def state_end(y, cls, end, mode, m_r, m_l, b_r, b_l):
    """An end of the box of x consistent with y for breakpoints in the boxes b_r, b_l (2.2),
    increasing in y on each class: rounded down for a lower end with OUT or an upper end with IN,
    else up."""
    down = (end == 0) == (mode == OUT)
    r = dn if down else up
    (br_lo, br_hi), (bl_lo, bl_hi) = b_r, b_l
    pos = r(r(y / m_r) + (br_lo if end == 0 else br_hi))
    neg_ = r(r(y / m_l) - (bl_hi if end == 0 else bl_lo))
    zero = -bl_hi if end == 0 else br_hi  # floats: exact
    return np.where(cls > 0, pos, np.where(cls < 0, neg_, zero))


def input_set(actuator: str, act: dict, case, va, vb):
    """Every actuator output for a held command v in [va, vb], over the true sets ``act``:
    dead zone (2.3) u = mu_r (v - beta_r) beyond beta_r, mu_l (v + beta_l) below -beta_l, else 0;
    backlash (2.4), whatever its history: nu (v - c_r) <= u <= nu (v - c_l)."""

    def times(z_lo, z_hi, k):  # [min, max] of a z over a in the set k and z in [z_lo, z_hi]
        return mul(act[k], (z_lo, z_hi))

    if actuator == "backlash":
        lo = times(dn(va - act["c_r"][1]), dn(va - act["c_r"][1]), "nu")[0]
        hi = times(up(vb - act["c_l"][0]), up(vb - act["c_l"][0]), "nu")[1]
        return lo, hi
    up_lo = np.maximum(0.0, times(dn(va - act["beta_r"][1]), dn(va - act["beta_r"][1]), "mu_r")[0])
    up_hi = np.maximum(0.0, times(up(vb - act["beta_r"][0]), up(vb - act["beta_r"][0]), "mu_r")[1])
    dn_lo = np.minimum(0.0, times(dn(va + act["beta_l"][0]), dn(va + act["beta_l"][0]), "mu_l")[0])
    dn_hi = np.minimum(0.0, times(up(vb + act["beta_l"][1]), up(vb + act["beta_l"][1]), "mu_l")[1])
    zero = np.zeros_like(va)
    return np.where(case > 0, up_lo, np.where(case < 0, dn_lo, zero)), np.where(case > 0, up_hi, np.where(case < 0, dn_hi, zero))
