"""Uncertain sets, the sampling of true parameters, and the validation of scenarios."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sandwich_jax as sj
from sandwich_jax._uncertain import flatten


def test_uncertain_is_nominal_plus_minus_rho_times_its_magnitude():
    c_l = sj.Uncertain(-0.1, 0.15)
    assert c_l.nominal == -0.1
    assert float(c_l.lo) == pytest.approx(-0.115) and float(c_l.hi) == pytest.approx(-0.085)
    assert float(c_l.radius) == pytest.approx(0.015) and float(c_l.abs_max) == pytest.approx(0.115)
    b = sj.Uncertain([0.1, 0.2], 0.5)
    np.testing.assert_allclose(b.lo, [0.05, 0.1])
    np.testing.assert_allclose(b.hi, [0.15, 0.3])
    assert hash(b) == hash(sj.Uncertain((0.1, 0.2), 0.5))  # hashable: scenarios are static jit arguments
    with pytest.raises(ValueError, match=r"rho=-0.1 is invalid"):
        sj.Uncertain(1.0, -0.1)


SETS = sj.paper_scenario("backlash").uncertain_params()


@functools.partial(jax.jit, static_argnames="sampling")  # as in the engine: spread and the indices are traced
def _sample(indices, spread, sampling):
    return sj.maths.sample_true(jax.random.key(3), indices, SETS, spread=spread, sampling=sampling)


def _draw(indices, spread=1.0, sampling="uniform"):
    """Flat true values {b_r1, ...} of draws ``indices``; inside jit a vector set stays a vector."""
    p = _sample(jnp.asarray(indices), spread, sampling)
    assert p["b_r"].shape == (len(indices), 2) and p["a1"].shape == (len(indices),)
    return flatten(SETS, p), SETS


def _unit(p, sets):
    """Deviation of each draw from its nominal, in units of the set's radius."""
    out = {}
    for name, unc in sets.items():
        nom, rad = np.atleast_1d(unc.nominal), np.atleast_1d(unc.radius)
        keys = [name] if unc.size == 1 and isinstance(unc.nominal, float) else [f"{name}{i + 1}" for i in range(unc.size)]
        for j, k in enumerate(keys):
            out[k] = (np.asarray(p[k]) - nom[j]) / rad[j]
    return out


def test_uniform_draws_fill_the_box_and_vertices_sit_on_its_corners():
    p, sets = _draw(np.arange(4000))
    z = np.stack(list(_unit(p, sets).values()))
    assert np.all(np.abs(z) <= 1 + 1e-5)
    assert z.min() < -0.99 and z.max() > 0.99 and abs(z.mean()) < 0.02
    pv, _ = _draw(np.arange(4000), sampling="vertices")
    zv = np.stack(list(_unit(pv, sets).values()))
    np.testing.assert_allclose(np.abs(zv), 1.0, rtol=1e-4)
    assert 0.45 < (zv > 0).mean() < 0.55


def test_spread_scales_the_deviation_beyond_the_design_set():
    p1, sets = _draw(np.arange(2000), spread=1.0)
    p3, _ = _draw(np.arange(2000), spread=3.0)
    z1, z3 = np.stack(list(_unit(p1, sets).values())), np.stack(list(_unit(p3, sets).values()))
    np.testing.assert_allclose(z3, 3.0 * z1, rtol=1e-4, atol=1e-4)
    assert np.abs(z3).max() > 2.9


def test_draw_i_is_the_same_whatever_batch_it_is_drawn_in():
    full, _ = _draw(np.arange(100))
    part, _ = _draw(np.array([57, 3, 99, 3]))
    for k in full:
        np.testing.assert_array_equal(np.asarray(part[k]), np.asarray(full[k])[[57, 3, 99, 3]])


def test_paper_scenario_holds_the_section5_numbers():
    sc = sj.paper_scenario("backlash")
    assert sc.c == (0.1, 1.5) and sc.x0 == (0.5, 0.0) and sc.eta == 0.01
    assert sc.controller.theta_rule == "adaptive" and sc.controller.gain == "derived"
    p = sc.plant.param_sets
    assert p["a1"].nominal == 1.0 and p["a2"].nominal == 3.5 and p["a3"].nominal == pytest.approx(3.5 * 9.81)
    assert all(u.rho == 0.15 for u in sc.uncertain_params().values())
    assert (
        sc.actuator.params()["nu"].nominal == 1.0
        and sc.actuator.params()["c_r"].nominal == 0.1
        and sc.actuator.params()["c_l"].nominal == -0.1
    )
    assert sc.sensors.m_r == (1.0, 1.0) and sc.sensors.m_l == (0.7, 0.7) and sc.sensors.b_r.nominal == (0.1, 0.1)
    dz = sj.paper_scenario("deadzone")
    assert dz.controller.theta_rule == "constant"
    assert {k: u.nominal for k, u in dz.actuator.params().items()} == {"mu_r": 1.0, "mu_l": 0.7, "beta_r": 0.1, "beta_l": 0.1}
    assert sj.paper_scenario("backlash", theta=(1.5, 2.0), gain="as_printed").controller.theta == (1.5, 2.0)


ROBOT = dict(c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
ROBOT_H, ROBOT_G = sj.robot_arm().h, sj.robot_arm().g


def _sensors(m_r=(1.0, 1.0), m_l=(0.7, 0.7)):
    return sj.Sensors(m_r, m_l, sj.Uncertain((0.1, 0.1), 0.15), sj.Uncertain((0.1, 0.1), 0.15))


def _user(h=ROBOT_H, g=ROBOT_G, params=None, rho=0.15):
    """The robot's numbers as a user's plant with other h, g or params."""
    plant = sj.Plant(2, h, g, params or sj.robot_arm(rho=rho).param_sets, name="user")
    return sj.make_scenario(plant, sj.DeadZone.paper(), **ROBOT)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: sj.paper_scenario("deadzone", rho=1.0), r"rho=1 makes mu_r\^min = 0 <= 0"),
        (lambda: sj.paper_scenario("deadzone", rho="0.1"), r"^rho='0.1' is invalid: the relative uncertainty must be a finite number >= 0"),
        (lambda: sj.paper_scenario("deadzone", rho=None), r"^rho=None is invalid"),
        (lambda: sj.Uncertain(1.0, True), r"^rho=True is invalid"),
        (lambda: sj.Uncertain(1.0, np.array([0.1])), r"^rho=array\(\[0.1\]\) is invalid"),
        (lambda: sj.paper_scenario("backlash", rho=1.2), r"rho=1.2 makes nu\^min = -0.2 <= 0"),
        (lambda: sj.make_scenario(sj.jerk_duffing(rho=1.0), sj.DeadZone.paper(), c=(1, 2, 1), x0=(0, 0, 0), eta=0.1), r"g_m = 0 <= 0"),
        (lambda: sj.paper_scenario("backlash", c=(0.1, -1.5)), r"c2=-1.5 is invalid: .* every c_i > 0"),
        (lambda: sj.paper_scenario("backlash", eta=0.0), r"eta=0.0 is invalid: .* eta > 0"),
        (lambda: sj.paper_scenario("deadzone", theta=(1.0, 1.2)), r"theta=\(1.0, 1.2\) is invalid: Theorem 3 needs theta1 > 1"),
        (lambda: sj.paper_scenario("backlash", theta=(0.9, 1.0)), r"theta=\(0.9, 1.0\) is invalid: \(4.5\) needs theta1 >= 1"),
        (
            lambda: sj.make_scenario(
                sj.robot_arm(), sj.Backlash(sj.Uncertain(1.0, 0.15), sj.Uncertain(0.1, 0.15), sj.Uncertain(0.12, 0.15)), **ROBOT
            ),
            r"c_l\^max = 0.138 >= c_r\^min = 0.085: the backlash needs c_l < c_r",
        ),
        (
            lambda: sj.make_scenario(sj.robot_arm(), sj.DeadZone.paper(), sensors=_sensors(m_r=(0.0, 1.0)), **ROBOT),
            r"m_r1=0.0 is invalid: sensor slopes",
        ),
        (
            lambda: sj.make_scenario(sj.robot_arm(), sj.DeadZone.paper(), sensors=_sensors(m_l=(0.7, -1.0)), **ROBOT),
            r"m_l2=-1.0 is invalid",
        ),
        (
            lambda: sj.make_scenario(sj.robot_arm(), "deadzone", **ROBOT),
            r"^actuator='deadzone' is invalid: give an sj.Actuator .* the names are sj.paper_scenario's",
        ),
        (
            lambda: sj.make_scenario(sj.robot_arm(), sj.DeadZone.paper(), controller="pd", **ROBOT),
            r"^controller='pd' is invalid: give a controller",
        ),
        (lambda: sj.paper_scenario("backlash", x0=(0.5, 0.0, 0.0)), r"x0 has 3 entries but the plant has order 2"),
        (lambda: sj.paper_scenario("backlash", c=(0.1, 1.5, 1.0)), r"c has 3 entries but the plant has order 2"),
        (lambda: sj.paper_scenario("backlash", gain="printed"), r"gain='printed' is invalid: use one of"),
        (lambda: sj.paper_scenario("backlash", theta_rule="fixed"), r"theta_rule='fixed' is invalid"),
        (lambda: sj.paper_scenario("deadzone", theta_rule="adaptive"), r"theta_rule='adaptive' is invalid for the dead-zone"),
        (lambda: sj.paper_scenario("hysteresis"), r"actuator='hysteresis' is invalid: use one of"),
        (lambda: sj.paper_scenario("backlash", mu=1.0), r"unknown override 'mu': valid overrides are"),
        (lambda: sj.Plant(0, lambda x, p: x[0], lambda x, p: 1.0, {}), r"order=0 is invalid"),
        (
            lambda: _user(h=lambda x, p: -p["a11"] * x[1]),
            r"plant 'user': h reads p\['a11'\], which is not in params: valid names are a1, a2, a3",
        ),
        (
            lambda: _user(g=lambda x, p: p.get("gain", 1.0) * p["b"]),
            r"g reads p\['b'\], which is not in params: valid names are a1, a2, a3",
        ),
        (lambda: _user(h=lambda x, p: -p["a1"] * x), r"h\(x, p\) returned shape \(2,\): it must return a scalar"),
        (lambda: _user(g=lambda x, p: jnp.ones(1)), r"g\(x, p\) returned shape \(1,\): it must return a scalar"),
        (lambda: _user(h=lambda x, p: jnp.log(x[1]) * p["a1"]), r"h\(x0, nominal p\) = -inf: it must be finite at x0"),
        (
            lambda: _user(g=lambda x, p: jnp.cos(x[0]) - 1.0),
            r"g\(x0, nominal p\) = -0.122417 <= 0 at x0 = \(0.5, 0.0\): Assumption 2.1 needs g > 0",
        ),
        (lambda: _user(g=lambda x, p: 0.3 - x[0] ** 2 * p["a1"], rho=0.9), r"g_m = .* <= 0 over Q x P at x0"),
        (lambda: sj.Plant(2, ROBOT_H, ROBOT_G, {}, state_names=("angle",)), r"state_names=\('angle',\) is invalid: give 2 strings"),
        (lambda: sj.Plant(2, ROBOT_H, ROBOT_G, {}, state_units=("m", 1)), r"state_units=\('m', 1\) is invalid: give 2 strings"),
        (lambda: sj.Plant(2, ROBOT_H, ROBOT_G, {}, state_names=("q", "q")), r"state_names=\('q', 'q'\) is invalid: the names must differ"),
        (lambda: _controlled(lambda st, y, sc: (-3.0 * y, st)), r"controller 'mine': .* returned v = float32\[2\]: v must be a scalar"),
        (lambda: _controlled(lambda st, y, sc: -3.0 * y[0]), r"returned float32\[\]: it must return a pair \(v, state\)"),
        (
            lambda: _controlled(lambda st, y, sc: (-3.0 * y[0], st.astype(jnp.int32))),
            r"changed its state from float32\[\] \(init\) to int32\[\]: return the state with the structure",
        ),
        (
            lambda: _controlled(lambda st, y, sc: (-3.0 * y[0], (st, st))),
            r"changed its state from float32\[\] \(init\) to \(float32\[\], float32\[\]\)",
        ),
    ],
)
def test_invalid_settings_raise_a_value_error_naming_the_value(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def _controlled(step):
    return sj.paper_scenario("deadzone", controller=sj.Controller("mine", lambda sc, dtype: jnp.zeros((), dtype), step))


def _h_with_if(x, p):
    if x[1] > 0:  # a Python if on the state
        return -p["a1"] * x[1]
    return p["a1"] * x[1]


def _h_with_numpy(x, p):
    return -p["a1"] * x[1] - p["a3"] * np.sin(x[0])


def _step_with_float(state, y, sc):
    return -float(y[0]), state


@pytest.mark.parametrize(
    "fn, make, where, kind",
    [
        (_h_with_if, lambda: _user(h=_h_with_if), "plant 'user': h(x, p) (_h_with_if)", "a Python if"),
        (_h_with_numpy, lambda: _user(h=_h_with_numpy), "plant 'user': h(x, p) (_h_with_numpy)", "a NumPy function"),
        (_step_with_float, lambda: _controlled(_step_with_float), "controller 'mine': _step_with_float (step)", "float()"),
    ],
)
def test_a_user_function_jax_cannot_trace_is_named_with_its_line(fn, make, where, kind):
    """Eager calls at x0 work (so the plant check passes them); the one-line message replaces the
    tracer traceback and points at the user's line."""
    with pytest.raises(ValueError) as e:
        make()
    message = str(e.value)
    assert len(message.splitlines()) == 1 and e.value.__suppress_context__
    assert message.startswith(f"{where} cannot be traced by JAX at {__file__}:") and kind in message, message
    line = int(message.split(f"{__file__}:")[1].split(" ")[0])
    assert fn.__code__.co_firstlineno < line <= fn.__code__.co_firstlineno + 2, message


def test_a_parameter_never_read_and_a_set_of_zero_width_are_allowed_but_reported():
    params = {**sj.robot_arm().param_sets, "spare": sj.Uncertain(2.0, 0.1), "a3": sj.Uncertain(3.5 * 9.81, 0.0)}
    with pytest.warns(UserWarning) as seen:
        sc = _user(params=params)
    messages = [str(w.message) for w in seen]
    assert any("params ['spare'] are never read by h or g" in m for m in messages), messages
    assert any("['a3'] have zero width" in m for m in messages), messages
    assert sc.plant.param_sets["a3"].rho == 0.0


def test_plants_carry_state_names_and_units():
    robot = sj.robot_arm()
    assert robot.state_names == ("angle", "velocity") and robot.state_units == ("rad", "rad/s")
    assert [robot.state_label(i) for i in range(2)] == ["angle x1 [rad]", "velocity x2 [rad/s]"]
    jerk = sj.jerk_duffing()
    assert jerk.state_names == ("x1", "x2", "x3") and [jerk.state_label(i) for i in range(3)] == ["x1", "x2", "x3"]
    sc = sj.paper_scenario("backlash")
    assert sc.describe()["state_names"] == ["angle", "velocity"]
    from sandwich_jax._scenario import is_paper_scenario

    assert is_paper_scenario(sc) and not is_paper_scenario(sj.paper_scenario("backlash", x0=(1.0, 0.0)))
    assert not is_paper_scenario(_user())
