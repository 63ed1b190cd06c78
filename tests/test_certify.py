"""The certificate of the sampled loop (docs/design.md section 8) against simulation, exact arithmetic
and the paper's own reaching condition.

Every check uses the TRUE plant and actuator with point values; nothing here is copied from the
certificate's output.
"""

import json

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from cases import unit_deviations

import sandwich_jax as sj
from sandwich_jax import _certify as C, _period as Pd
from sandwich_jax._laws import law_gains, law_v, measured_box
from sandwich_jax._measurement import sliding_bounds

COARSE_DT = 2e-3
SMALL_REGION = ([-1.2, -0.5], [1.2, 0.5])  # rad, rad/s: holds the Section 5 runs below (checked)
SPREAD = 0.8


@pytest.fixture(scope="module")
def certified():
    """Both actuators of Section 5 at a coarse dt and a spread below 1, on a user region."""
    out = {}
    for act in ("backlash", "deadzone"):
        sc = sj.paper_scenario(act)
        out[act] = (sc, sj.certify(sc, dt=COARSE_DT, spread=SPREAD, region=SMALL_REGION, max_cells=400_000))
    return out


@pytest.mark.parametrize("act", ["backlash", "deadzone"])
def test_monte_carlo_widths_stay_inside_the_certified_layer(certified, act, tmp_path):
    """Every draw inside the region stays in the certified layer; the run's report.md says what
    the certificate proved (montecarlo.py --certify)."""
    from sandwich_jax.results import write_run

    sc, cert = certified[act]
    assert cert.status == "certified", cert.summary()
    assert not cert.region_proven  # the region was given
    rep = sj.run_montecarlo(sc, 256, t_final=2.0, dt=COARSE_DT, spread=SPREAD, recording=sj.Recording(0, 0, 0), certificate=cert)
    report = write_run(rep, tmp_path)["report"].read_text()
    assert f"## Certificate (sj.certify)\n\n{cert.claim()}\n" in report and "Witness" not in report
    inside = np.all(rep.x_max <= np.asarray(SMALL_REGION[1]), axis=1) & ~rep.nonfinite
    assert inside.mean() > 0.9  # the claim is about states in the region: most draws must be there
    ok = inside & rep.reached
    tol = 1e-4  # float32 RK4 of the simulator against the exact solution
    assert np.all(rep.width_upper[ok] <= cert.lam1 + tol)
    assert np.all(rep.width_lower[ok] <= cert.lam2 + tol)
    other = "deadzone" if act == "backlash" else "backlash"  # the other actuator's certificate is refused before the run
    with pytest.raises(ValueError, match=r"^certificate for another scenario \(.*actuator.* differ from this run's"):
        sj.run_montecarlo(certified[other][0], 64, dt=COARSE_DT, spread=SPREAD, certificate=cert)


def _true_sample(rng, sets, shape):
    return {k: float(u.nominal) + float(u.radius) * unit_deviations(rng, shape) for k, u in sets.items()}


def _rk4(sc, x, u, p, dt, substeps=8):
    """Fixed-step RK4 of (2.1) over one period with u held, s(t) at every substep."""
    f = lambda z: sc.plant.xdot(z, u, p)
    h = dt / substeps
    s = [sum(ci * x[i] for i, ci in enumerate(sc.c))]
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        s.append(sum(ci * x[i] for i, ci in enumerate(sc.c)))
    return x, jnp.stack(s)


@pytest.mark.parametrize("act", ["backlash", "deadzone"])
def test_random_points_of_proven_cells_satisfy_their_lemma_over_one_rk4_period(certified, act):
    sc, cert = certified[act]
    cells = cert.cell_boxes["proven"]
    rng = np.random.default_rng(3)
    m = 3000
    pick = rng.integers(0, len(cells["case"]), m)
    ylo, yhi, cls, case = cells["ylo"][pick], cells["yhi"][pick], cells["cls"][pick], cells["case"][pick]
    n = sc.order
    y = np.where(cls == 0, 0.0, ylo + rng.random((m, n)) * (yhi - ylo))
    br = np.asarray(sc.sensors.b_r.nominal) + SPREAD * np.asarray(sc.sensors.b_r.radius) * unit_deviations(rng, (m, n))
    bl = np.asarray(sc.sensors.b_l.nominal) + SPREAD * np.asarray(sc.sensors.b_l.radius) * unit_deviations(rng, (m, n))
    x = np.where(
        y > 0,
        y / np.asarray(sc.sensors.m_r) + br,
        np.where(y < 0, y / np.asarray(sc.sensors.m_l) - bl, -bl + rng.random((m, n)) * (br + bl)),
    )
    keep = np.all((x >= SMALL_REGION[0]) & (x <= SMALL_REGION[1]), axis=1)
    # |v| anywhere in the cell's command piece, the actuator output anywhere it can be for that v
    mag = cells["v_lo"][pick] + rng.random(m) * (cells["v_hi"][pick] - cells["v_lo"][pick])
    v = np.where(case == 1, mag, np.where(case == -1, -mag, 0.0))
    a = {k: u.scaled(SPREAD) for k, u in sc.actuator.params().items()}
    at = _true_sample(rng, a, (m,))
    if act == "backlash":
        lo, hi = at["nu"] * (v - at["c_r"]), at["nu"] * (v - at["c_l"])
        u = lo + rng.choice([0.0, 1.0, rng.random()], m) * (hi - lo)
    else:
        u = np.asarray(sj.maths.dead_zone(v, at["mu_r"], at["mu_l"], at["beta_r"], at["beta_l"]))
    p = _true_sample(rng, {k: s.scaled(SPREAD) for k, s in sc.plant.param_sets.items()}, (m,))
    with jax.enable_x64(True):
        _, s = jax.jit(jax.vmap(lambda xx, uu, pp: _rk4(sc, xx, uu, pp, COARSE_DT)))(jnp.asarray(x), jnp.asarray(u), p)
    s = np.asarray(s)[keep]
    case, lam1, lam2 = case[keep], cells["lam1"][pick][keep], cells["lam2"][pick][keep]
    assert keep.sum() > m // 2
    tol = 1e-9
    up, down = case == 1, case == -1
    assert np.all(np.diff(s[up], axis=1) >= -tol)  # (L-up): s rises over the period
    assert np.all(np.diff(s[down], axis=1) <= tol)  # (L-down)
    assert np.all(s[~down].max(axis=1) <= lam1[~down] + tol)  # the cell's bound on s after one period
    assert np.all(-s[~up].min(axis=1) <= lam2[~up] + tol)


def test_enclosure_contains_rk4_trajectories_from_random_points_of_its_cell():
    sc = sj.paper_scenario("backlash")
    dt = 5e-3
    rng = np.random.default_rng(4)
    m = 400
    centre = rng.uniform([-3.0, -1.0], [3.0, 1.0], (m, 2))
    half = rng.uniform(0.0, 0.05, (m, 2))
    u_c = rng.uniform(-60, 60, m)
    u_h = rng.uniform(0, 5, m)
    with jax.enable_x64(True):
        sts, sets = Pd.Setup(sc, dt), Pd.true_sets(sc, 1.0)
        enc = jax.jit(jax.vmap(lambda lo, hi, a, b: Pd.enclosure(sts, sets, lo, hi, a, b)))
        (r_lo, r_hi), found = enc(centre - half, centre + half, u_c - u_h, u_c + u_h)
        r_lo, r_hi, found = map(np.asarray, (r_lo, r_hi, found))
        x0 = centre + half * unit_deviations(rng, (m, 2))
        u = u_c + u_h * unit_deviations(rng, m)
        p = _true_sample(rng, sc.plant.param_sets, (m,))

        def traj(x, uu, pp):
            f = lambda z: sc.plant.xdot(z, uu, pp)
            h = dt / 20

            def stage(z, _):
                k1 = f(z)
                k2 = f(z + 0.5 * h * k1)
                k3 = f(z + 0.5 * h * k2)
                k4 = f(z + h * k3)
                z = z + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
                return z, z

            return jnp.concatenate([x[None], jax.lax.scan(stage, x, None, length=20)[1]])

        xs = np.asarray(jax.jit(jax.vmap(traj))(jnp.asarray(x0), jnp.asarray(u), p))
    assert found.mean() > 0.9
    tol = 1e-12
    ok = found[:, None, None]
    assert np.all(~ok | ((xs >= r_lo[:, None, :] - tol) & (xs <= r_hi[:, None, :] + tol)))


# ------------------------------------------------------------------ interval rules: isotonicity and rounding


def _robot_h(x, pv):
    return -pv[0] * x[1] + pv[1] * x[1] ** 2 * jnp.cos(x[0]) - pv[2] * jnp.sin(x[0])


def _jerk_h(x, pv):
    return sj.jerk_duffing().h(x, {"a1": pv[0], "a2": pv[1], "a3": pv[2], "a4": pv[3], "b": pv[4]})


def _jerk_g(x, pv):
    return sj.jerk_duffing().g(x, {"a1": pv[0], "a2": pv[1], "a3": pv[2], "a4": pv[3], "b": pv[4]})


def _robot_sdot(x, pv, u):
    return 0.1 * x[1] + 1.5 * (_robot_h(x, pv) + u)


FUNCTIONS = {
    "robot h": (_robot_h, 2, 3, False),
    "robot S": (_robot_sdot, 2, 3, True),
    "jerk h": (_jerk_h, 3, 5, False),
    "jerk g": (_jerk_g, 3, 5, False),
    "rhs": (lambda x, pv, u: jnp.concatenate([x[1:], jnp.reshape(_robot_h(x, pv) + u / (1.0 + x[0] ** 2), (1,))]), 2, 3, True),
}


def _nested_boxes(rng, m, k, scale):
    c = rng.uniform(-scale, scale, (m, k))
    h = rng.uniform(0, 0.5, (m, k)) * rng.choice([0.01, 1.0], (m, k))
    inner_lo = c - h * rng.random((m, k))
    inner_hi = c + h * rng.random((m, k))
    return (inner_lo, inner_hi), (c - h, c + h)


def _apply(F, boxes, uses_u):
    (xl, xh), (pl, ph), (ul, uh) = boxes
    args = lambda a, b, c, d, e, f: (sj.maths.Interval(a, b), sj.maths.Interval(c, d)) + ((sj.maths.Interval(e, f),) if uses_u else ())
    return jax.vmap(lambda *z: F(*args(*z)))(xl, xh, pl, ph, ul, uh)


@pytest.mark.parametrize("rounding", [None, "outward", "inward"])
@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_inclusion_rules_are_isotone(name, rounding):
    f, n, k, uses_u = FUNCTIONS[name]
    rng = np.random.default_rng(7)
    m = 2000
    xi, xo = _nested_boxes(rng, m, n, 3.0)
    p_c = rng.uniform(0.5, 40, (m, k))
    pi, po = _nested_boxes(rng, m, k, 1.0)
    pi, po = (pi[0] + p_c, pi[1] + p_c), (po[0] + p_c, po[1] + p_c)
    ui, uo = _nested_boxes(rng, m, 1, 50.0)
    ui, uo = (ui[0][:, 0], ui[1][:, 0]), (uo[0][:, 0], uo[1][:, 0])
    F = sj.maths.inclusion(f if uses_u else (lambda x, pv: f(x, pv)), rounding=rounding)
    with jax.enable_x64(True):
        a = _apply(F, (xi, pi, ui), uses_u)
        b = _apply(F, (xo, po, uo), uses_u)
        a_lo, a_hi, b_lo, b_hi = map(np.asarray, (a.lo, a.hi, b.lo, b.hi))
    valid = ~np.isnan(a_lo)  # inward intervals are NaN where they would be empty
    assert valid.mean() > 0.9
    assert np.all(b_lo[valid] <= a_lo[valid]) and np.all(a_hi[valid] <= b_hi[valid])


def _mp_robot_h(x, p):
    """The robot's h over boxes in 60-digit interval arithmetic (mpmath.iv): the real natural inclusion, enclosed."""
    iv = mpmath.iv
    return -p[0] * x[1] + p[1] * x[1] ** 2 * iv.cos(x[0]) - p[2] * iv.sin(x[0])


@pytest.mark.parametrize("degenerate", [True, False], ids=["points", "boxes"])
def test_outward_rounding_contains_the_exact_value_and_inward_lies_inside(degenerate):
    rng = np.random.default_rng(8)
    m = 300
    xc = rng.uniform(-3.5, 3.5, (m, 2))
    xh = np.zeros((m, 2)) if degenerate else rng.uniform(0, 0.3, (m, 2))
    pc = np.array([1.0, 3.5, 34.335]) * rng.uniform(0.85, 1.15, (m, 3))
    ph = np.zeros((m, 3)) if degenerate else pc * 0.15 * rng.random((m, 3))
    out = sj.maths.inclusion(_robot_h, rounding="outward")
    inw = sj.maths.inclusion(_robot_h, rounding="inward")
    with jax.enable_x64(True):
        box = lambda F: jax.vmap(lambda a, b, c, d: F(sj.maths.Interval(a, b), sj.maths.Interval(c, d)))(xc - xh, xc + xh, pc - ph, pc + ph)
        o, i = box(out), box(inw)
        o_lo, o_hi, i_lo, i_hi = map(np.asarray, (o.lo, o.hi, i.lo, i.hi))
    mpmath.iv.dps = 60
    for j in range(m):
        x = [mpmath.iv.mpf([float(xc[j, q] - xh[j, q]), float(xc[j, q] + xh[j, q])]) for q in range(2)]
        p = [mpmath.iv.mpf([float(pc[j, q] - ph[j, q]), float(pc[j, q] + ph[j, q])]) for q in range(3)]
        exact = _mp_robot_h(x, p)
        lo, hi = mpmath.mpf(exact.a), mpmath.mpf(exact.b)
        assert mpmath.mpf(float(o_lo[j])) <= lo and hi <= mpmath.mpf(float(o_hi[j]))
        if not np.isnan(i_lo[j]):
            # inside the real natural inclusion (mpmath's encloses it within 1e-55)
            assert mpmath.mpf(float(i_lo[j])) >= lo - mpmath.mpf("1e-50") and mpmath.mpf(float(i_hi[j])) <= hi + mpmath.mpf("1e-50")
    if degenerate:
        assert np.isnan(i_lo).all()  # a point has no inner interval after rounding
    else:
        assert (~np.isnan(i_lo)).mean() > 0.9


@pytest.mark.parametrize("act", ["backlash", "deadzone"])
def test_gains_inner_box_below_outer_box_and_the_law_at_every_y(act):
    """K(Q_in) <= K(Q(y)) <= K(Q_out) for y in a cell, with the certificate's directed rounding."""
    sc = sj.paper_scenario(act)
    rng = np.random.default_rng(9)
    m = 1000
    cls = rng.choice([-1, 0, 1], (m, 2))
    ylo = np.where(cls > 0, rng.uniform(0, 2, (m, 2)), np.where(cls < 0, rng.uniform(-2, -0.02, (m, 2)), 0.0))
    w = np.where(cls != 0, rng.uniform(0, 0.02, (m, 2)), 0.0)
    yhi = np.where(cls < 0, np.minimum(ylo + w, 0.0), ylo + w)
    y = ylo + rng.random((m, 2)) * (yhi - ylo)
    y = np.where((cls > 0) & (y == 0), 1e-9, y)
    with jax.enable_x64(True):
        sts = Pd.Setup(sc, 1e-3)
        ce = sts.ctrl_ends

        def three(a, b, k, yy):
            q_out = (ce.lo(a, k, Pd._dn), ce.hi(b, k, Pd._up))
            q_in = (ce.lo(b, k, Pd._up), ce.hi(a, k, Pd._dn))
            box = measured_box(sc, yy)
            law = sc.controller
            return (
                law_gains(q_in, sc, law, "inward").K_r,
                law_gains(box, sc, law).K_r,
                law_gains(q_out, sc, law, "outward").K_r,
                q_in,
                box,
                q_out,
            )

        k_in, k_y, k_out, q_in, box, q_out = jax.jit(jax.vmap(three))(ylo, yhi, cls, y)
        k_in, k_y, k_out = map(np.asarray, (k_in, k_y, k_out))
        q_ok = np.all(np.asarray(q_in[0]) <= np.asarray(q_in[1]), axis=1)
    assert np.all(np.asarray(q_out[0]) <= np.asarray(box[0])) and np.all(np.asarray(box[1]) <= np.asarray(q_out[1]))
    assert np.all(k_y <= k_out)
    ok = q_ok & ~np.isnan(k_in)
    assert ok.mean() > 0.5
    assert np.all(k_in[ok] <= k_y[ok])


@pytest.mark.parametrize("act", ["backlash", "deadzone"])
def test_input_set_contains_every_actuator_output_and_is_isotone(act):
    """[u_lo, u_hi] for v in [va, vb]: every true actuator output, whatever the backlash history."""
    sc = sj.paper_scenario(act)
    rng = np.random.default_rng(10)
    m = 4000
    case = rng.choice([-1, 0, 1], m)
    mag_a = rng.uniform(0, 40, m)
    mag_b = mag_a + rng.uniform(0, 10, m)
    va, vb = np.where(case == 1, mag_a, np.where(case == -1, -mag_b, 0.0)), np.where(case == 1, mag_b, np.where(case == -1, -mag_a, 0.0))
    shrink = rng.random((2, m))
    va_in, vb_in = va + shrink[0] * (vb - va) / 2, vb - shrink[1] * (vb - va) / 2
    v = va_in + rng.random(m) * (vb_in - va_in)
    at = _true_sample(rng, sc.actuator.params(), (m,))
    if act == "backlash":
        u = np.asarray(sj.maths.backlash(rng.uniform(-60, 60, m), v, at["nu"], at["c_r"], at["c_l"]))
    else:
        u = np.asarray(sj.maths.dead_zone(v, at["mu_r"], at["mu_l"], at["beta_r"], at["beta_l"]))
    with jax.enable_x64(True):
        sets = Pd.true_sets(sc, 1.0)
        f = jax.jit(jax.vmap(lambda c, a, b: sc.actuator.input_set(sets.act, c, a, b)))
        outer = [np.asarray(z) for z in f(case, va, vb)]
        inner = [np.asarray(z) for z in f(case, va_in, vb_in)]
    assert np.all(outer[0] <= inner[0]) and np.all(inner[1] <= outer[1])
    assert np.all(inner[0] <= u + 1e-12) and np.all(u <= inner[1] + 1e-12)


# ------------------------------------------------------------------ the theorem itself (dt = 0)


def test_printed_gain_undecided_at_theta_one_with_a_real_diagnostic_point():
    sc = sj.paper_scenario("backlash", theta=(1.0, 1.0), gain="as_printed")
    assert not jax.config.jax_enable_x64  # the certificate switches float64 on for itself only
    cert = sj.certify(sc, dt=0.0, max_cells=200_000)
    assert not jax.config.jax_enable_x64
    assert cert.status == "undecided"  # a lemma false at a point is a diagnostic, not a counterexample
    assert "not a trajectory" in cert.reason
    w = cert.diagnostic
    assert w is not None and w["case"] in ("UP", "DOWN")
    json.dumps(cert.summary())
    # recheck the witness from scratch with the true point values
    with jax.enable_x64(True):
        y, x = jnp.asarray(w["y"]), jnp.asarray(w["x"])
        p = {k: jnp.asarray(w["p"][k]) for k, _ in sc.plant.params}
        box = measured_box(sc, y)
        assert np.all(np.asarray(box[0]) <= np.asarray(x)) and np.all(np.asarray(x) <= np.asarray(box[1]))  # consistent with y
        s_min, s_max, _, _ = sliding_bounds(*box, sc.c)
        gains = law_gains(box, sc, sc.controller)
        v = float(gains.K_r) * sc.controller.theta[0] if w["case"] == "UP" else -float(gains.K_l) * sc.controller.theta[1]
        line = "c_r" if w["case"] == "UP" else "c_l"
        u = w["p"]["nu"] * (v - w["p"][line])  # engaged on the commanded line
        s_dot = float(sum(sc.c[i] * x[i + 1] for i in range(sc.order - 1)) + sc.c[-1] * (sc.plant.h(x, p) + sc.plant.g(x, p) * u))
    assert abs(u - w["u"]) <= 1e-9 * (1 + abs(u))
    for k, u_set in {**sc.plant.param_sets, **sc.actuator.params()}.items():
        if k in w["p"]:
            assert float(u_set.lo) <= w["p"][k] <= float(u_set.hi)
    if w["case"] == "DOWN":
        assert float(s_min) > 0 and s_dot > -sc.eta  # the reaching condition s' <= -eta fails
    else:
        assert float(s_max) < 0 and s_dot < sc.eta
    words = cert.witness()  # the same point in words, in what is printed and in the summary
    assert f"one-step {w['case']} lemma" in words and f"s' = {w['s_dot']:+.4g}" in words and f"u = {w['u']:.4g}" in words
    assert all(f"{k} = {v:.4g}" in words for k, v in w["p"].items()) and "not a trajectory that leaves the layer" in words
    assert cert.summary()["witness"] == words and f"Witness: {words}." in str(cert)
    assert cert.claim().startswith("Not proven (undecided) for every parameter in the design set: ") and cert.reason in cert.claim()
    assert "eta_up" not in str(cert)  # nothing was proven: no reaching margins printed


def test_derived_gain_at_theta_one_is_certified():
    sc = sj.paper_scenario("backlash", theta=(1.0, 1.0))
    cert = sj.certify(sc, dt=0.0, region=([-0.5, -0.2], [0.5, 0.2]), max_cells=400_000, min_width=1e-4)
    assert cert.status == "certified", cert.summary()
    assert cert.eta_up >= sc.eta and cert.eta_down >= sc.eta
    assert cert.claim() == (
        f"Proven for every parameter in the design set: once |s_k| <= eps(y_k), s stays in [-{cert.lam2:.4g}, {cert.lam1:.4g}] "
        "for all later t (the continuous-time theorem, dt = 0), for states in the box [-0.5, 0.5] x [-0.2, 0.2] (given)."
    )
    assert f"eta_up = {cert.eta_up:.4g}" in str(cert) and cert.witness() is None
    assert cert.lam1 == cert.eps1_max and cert.lam2 == cert.eps2_max  # continuous time: no sampling allowance


@pytest.mark.slow
def test_derived_gain_at_theta_one_is_certified_on_the_derived_region():
    sc = sj.paper_scenario("backlash", theta=(1.0, 1.0))
    cert = sj.certify(sc, dt=0.0, max_cells=4_000_000, min_width=1e-4)
    assert cert.status == "certified" and cert.region_proven


def test_law_v_never_commands_less_than_theta_K_whatever_the_observer_state():
    """The certificate's command bounds hold for the law's own law_v: v >= theta1 K_r(Q(y)) on UP
    samples, whatever the observer state (adaptive theta (4.5) only raises v)."""
    sc = sj.paper_scenario("backlash")
    rng = np.random.default_rng(11)
    m = 500
    y = rng.uniform(-2, 2, (m, 2)) * rng.choice([0.0, 1.0], (m, 2))
    wlo = rng.uniform(-5, 5, m)
    whi = wlo + rng.uniform(0, 5, m)
    with jax.enable_x64(True):

        def one(yy, a, b):
            box = measured_box(sc, yy)
            s_min, s_max, _, _ = sliding_bounds(*box, sc.c)
            g = law_gains(box, sc, sc.controller)
            v, _ = law_v(s_min, s_max, g, sj.maths.EngagementInterval(a, b), sc, sc.controller)
            return v, s_min, s_max, g.K_r, g.K_l

        v, s_min, s_max, K_r, K_l = map(np.asarray, jax.jit(jax.vmap(one))(jnp.asarray(y), jnp.asarray(wlo), jnp.asarray(whi)))
    up, down = s_max < 0, s_min > 0
    assert np.all(v[up] >= sc.controller.theta[0] * K_r[up] * (1 - 1e-12))
    assert np.all(-v[down] >= sc.controller.theta[1] * K_l[down] * (1 - 1e-12))


# ------------------------------------------------------------------ unsound bounds, n = 3, bad input


def _understated_bound(lo, hi, p_lo, p_hi):
    b = sj.maths.plant_bounds(sj.robot_arm(), lo, hi, (0.1, 1.5), p_lo, p_hi)
    return 0.3 * b.h_M, b.g_m, b.g_M  # h_M too small: the law's gains are too small


def test_a_planted_unsound_bound_is_never_certified():
    arm = sj.robot_arm()
    plant = sj.Plant(order=2, h=arm.h, g=arm.g, params=dict(arm.params), bound=_understated_bound, name="unsound_arm")
    sc = sj.make_scenario(plant, sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
    cert = sj.certify(sc, dt=0.0, max_cells=50_000)
    assert cert.status == "undecided", cert.summary()


def test_third_order_plant_with_a_user_region():
    sc = sj.make_scenario(sj.jerk_duffing(), sj.Backlash.paper(), c=(1.0, 2.0, 1.0), x0=(0.5, 0.0, 0.0), eta=0.05)
    region = ([-0.6, -0.6, -0.6], [0.6, 0.6, 0.6])
    cert = sj.certify(sc, dt=0.0, region=region, max_cells=20_000, cell_width=0.1)
    assert cert.region_proven is False
    assert cert.status in C.STATUSES
    assert cert.cells > 0
    s = json.loads(json.dumps(cert.summary()))
    assert s["region"] == [list(region[0]), list(region[1])]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": -1e-3}, "dt="),
        ({"dt": 1e-3, "spread": 0.0}, "spread="),
        ({"dt": 1e-3, "max_cells": 0}, "max_cells="),
        ({"dt": 1e-3, "region": ([0.0], [1.0])}, "region="),
        ({"dt": 1e-3, "region": ([1.0, 1.0], [0.0, 0.0])}, "region="),
        ({"dt": 1e-3, "min_width": -1.0}, "min_width="),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.certify(sj.paper_scenario("backlash"), **kwargs)


def test_bad_scenario_type_and_controller_are_refused():
    with pytest.raises(ValueError, match="scenario="):
        sj.certify("backlash", dt=1e-3)
    with pytest.raises(ValueError, match="controller="):
        sj.certify(sj.paper_scenario("backlash", controller="pd", baseline_gains=(10.0, 5.0)), dt=1e-3)
    with pytest.raises(ValueError, match="region=None"):
        sj.certify(sj.make_scenario(sj.jerk_duffing(), sj.Backlash.paper(), c=(1.0, 2.0, 1.0), x0=(0.5, 0.0, 0.0), eta=0.05), dt=1e-3)


def test_undecided_says_which_limit_stopped_it_where_and_what_to_try(certified):
    """max_cells = 1 (an np.int64, with an np.float32 dt): the budget; cells no narrower than the
    first ones: the minimum width. Each names its limit, the knob to turn and the undecided y range."""
    sc = sj.paper_scenario("deadzone")
    budget = sj.certify(sc, dt=np.float32(COARSE_DT), spread=SPREAD, region=SMALL_REGION, max_cells=np.int64(1))
    width = sj.certify(sc, dt=COARSE_DT, spread=SPREAD, region=SMALL_REGION, min_width=0.1, cell_width=0.1)
    for cert, limit in (
        (budget, "the cell budget ran out with"),
        (width, "cells unproven at the minimum width 0.1 (try a smaller min_width)"),
    ):
        assert cert.status == "undecided" and limit in cert.reason and limit not in (budget, width)[cert is budget].reason
        box = cert.cell_boxes["undecided"]
        lo, hi = box["ylo"].min(axis=0), box["yhi"].max(axis=0)
        assert f"undecided y in y1 [{lo[0]:.4g}, {hi[0]:.4g}], y2 [{lo[1]:.4g}, {hi[1]:.4g}]" in cert.reason
        assert cert.claim().startswith("Not proven (undecided)") and cert.claim().endswith(f"Why: {cert.reason}.")
        assert "scaled by 0.8" in cert.claim() and "(given)" in cert.claim()
    assert "(try a larger max_cells)" in budget.reason and budget.cells == 1
    assert certified["deadzone"][1].claim().startswith("Proven for every parameter in the design set scaled by 0.8: once")


def _erf_inv_h(x, p):
    return -p["a1"] * x[1] - p["a3"] * jax.lax.erf_inv(0.5 * jnp.tanh(x[0]))


def _erf_inv_bound(lo, hi, p_lo, p_hi):  # |erf_inv(t)| <= 0.48 for |t| <= 0.5
    return p_hi[0] * jnp.maximum(jnp.abs(lo[1]), jnp.abs(hi[1])) + p_hi[2] * 0.48, 1.0, 1.0


def test_a_plant_with_only_a_hand_written_bound_runs_its_monte_carlo_and_the_certificate_says_what_it_needs():
    plant = sj.Plant(2, _erf_inv_h, sj.robot_arm().g, sj.robot_arm().param_sets, bound=_erf_inv_bound, name="mine")
    sc = sj.make_scenario(plant, sj.DeadZone.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
    assert sj.run_montecarlo(sc, 16, t_final=0.05, recording=sj.Recording(0, 0, 0)).n == 16
    with pytest.raises(ValueError) as e:
        sj.certify(sc, dt=1e-3)
    assert str(e.value).startswith(
        "plant 'mine': h(x, p) uses the primitive 'erf_inv', which has no interval rule, and the certificate needs one"
    )
    assert "bound= serves the Monte Carlo's law only" in str(e.value)
