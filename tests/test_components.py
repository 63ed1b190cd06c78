"""The components of a scenario own their numbers: the actuator family (sj.DeadZone, sj.Backlash:
map, gains terms, input set, checks), sj.Sensors and the controllers that carry their parameters;
the string shorthands build the same objects and give the same results."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import sandwich_jax as sj

U = sj.Uncertain
SECTION5 = {
    "backlash": sj.Backlash(nu=U(1.0, 0.15), c_r=U(0.1, 0.15), c_l=U(-0.1, 0.15)),
    "deadzone": sj.DeadZone(mu_r=U(1.0, 0.15), mu_l=U(0.7, 0.15), beta_r=U(0.1, 0.15), beta_l=U(0.1, 0.15)),
}
QUIET = dict(recording=sj.Recording(0, 0, 0))  # no envelopes, no traces
ROBOT = dict(c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)


@pytest.mark.parametrize("name", ["backlash", "deadzone"])
def test_the_shorthand_and_the_object_give_identical_draws_and_certificates(name):
    """One scenario, two spellings: the same per-draw arrays bit for bit, the same certificate."""
    by_name, by_object = sj.paper_scenario(name), sj.paper_scenario(SECTION5[name])
    assert by_name == by_object and by_object.controller.name == ("theorem4" if name == "backlash" else "theorem3")
    runs = [sj.run_montecarlo(sc, 64, t_final=1.0, spread=1.5, **QUIET) for sc in (by_name, by_object)]
    for key, arr in runs[0].arrays().items():
        np.testing.assert_array_equal(runs[1].arrays()[key], arr, err_msg=key)
    certs = [sj.certify(sc, dt=2e-3, spread=0.8, region=([-1.2, -0.5], [1.2, 0.5]), max_cells=400_000) for sc in (by_name, by_object)]
    assert certs[0].status == "certified"
    assert (certs[0].lam1, certs[0].lam2, certs[0].cells, certs[0].v_bounds) == (
        certs[1].lam1,
        certs[1].lam2,
        certs[1].cells,
        certs[1].v_bounds,
    )


def test_an_actuator_names_its_parameters_and_the_scenario_draws_them():
    bl = SECTION5["backlash"]
    assert bl.param_names() == ("nu", "c_r", "c_l") and list(bl.params()) == ["nu", "c_r", "c_l"]
    sc = sj.make_scenario(sj.robot_arm(), bl, c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01)
    assert list(sc.uncertain_params()) == ["a1", "a2", "a3", "nu", "c_r", "c_l", "b_r", "b_l"]
    assert sc.describe()["actuator"] == "backlash" and sc.controller.theta_rule == "adaptive"
    assert bl.scaled(2.0).nu.rho == 0.3 and bl.scaled(2.0, {"c_r": 1.0}).c_r.rho == 0.15
    # Section 5's components, written out above and in (2.2): what make_scenario uses by default
    assert sj.Backlash.paper() == bl and sj.DeadZone.paper() == SECTION5["deadzone"] and sj.Backlash.paper(0.3) == bl.scaled(2.0)
    assert sc.sensors == sj.Sensors((1.0, 1.0), (0.7, 0.7), U((0.1, 0.1), 0.15), U((0.1, 0.1), 0.15)) == sj.Sensors.paper()
    assert sc.controller == sj.Theorem4() and sj.make_scenario(sj.robot_arm(), sj.DeadZone.paper(), **ROBOT).controller == sj.Theorem3()


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: sj.Backlash(nu=1.0, c_r=U(0.1, 0.1), c_l=U(-0.1, 0.1)), r"Backlash nu=1.0 is invalid: give a scalar sj.Uncertain"),
        (lambda: sj.DeadZone(mu_r=U((1.0, 2.0), 0.1), mu_l=U(1.0, 0.1), beta_r=U(0.1, 0.1), beta_l=U(0.1, 0.1)), r"DeadZone mu_r="),
        (lambda: sj.paper_scenario(dataclasses.replace(SECTION5["backlash"], nu=U(1.0, 1.5))), r"rho=1.5 makes nu\^min = -0.5 <= 0"),
        (lambda: sj.paper_scenario(dataclasses.replace(SECTION5["deadzone"], beta_l=U(-0.1, 0.1))), r"rho=0.1 makes beta_l\^min < 0"),
        (lambda: sj.Actuator.paper(), r"^Actuator has no Section 5 numbers: give its sets, Actuator\(...\)"),
        (lambda: sj.paper_scenario(SECTION5["deadzone"], controller=sj.Theorem4()), r"controller='theorem4' is invalid for the 'deadzone' actuator"),
        (lambda: sj.paper_scenario(object()), r"actuator=<object .*> is invalid: use one of \('backlash', 'deadzone'\) or an sj.Actuator"),
    ],
)  # fmt: skip
def test_invalid_actuators_raise_a_value_error_naming_the_value(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_sensors_are_one_object_the_scenario_reads_and_checks():
    sensors = sj.Sensors((1.0, 1.0), (0.7, 0.7), U((0.1, 0.1), 0.15), U((0.1, 0.1), 0.15))
    given = sj.paper_scenario("deadzone", sensors=sensors)
    assert given == sj.paper_scenario("deadzone") and given.sensors.m_l == (0.7, 0.7) and given.sensors.b_r is sensors.b_r
    y = np.array([0.3, -0.2])
    np.testing.assert_array_equal(sensors.box(y), sj.maths.state_box(y, 1.0, 0.7, 0.1, 0.1, 0.015, 0.015))
    wider = sj.paper_scenario("deadzone", sensors=sj.Sensors((1.0, 1.0), (0.7, 0.7), U((0.1, 0.1), 0.3), U((0.1, 0.1), 0.3)))
    assert wider.uncertain_params()["b_r"].rho == 0.3 and wider.uncertain_params()["mu_r"].rho == 0.15
    with pytest.raises(ValueError, match=r"m_r has 3 entries but the plant has order 2"):
        sj.paper_scenario("deadzone", sensors=sj.Sensors((1.0, 1.0, 1.0), (0.7, 0.7), sensors.b_r, sensors.b_l))
    with pytest.raises(ValueError, match=r"Sensors b_l=0.1 is invalid: give an sj.Uncertain"):
        sj.Sensors((1.0, 1.0), (0.7, 0.7), sensors.b_r, 0.1)
    # the map y = phi(x) (2.2) in a float dtype whatever x is; a 0-d array is a number (rho, spread)
    y = given.sensors.output(np.array([1, -1]), np.array([0.1, 0.1]), np.array([0.1, 0.1]))
    np.testing.assert_allclose(np.asarray(y), [0.9, -0.63], rtol=1e-6)
    assert U(1.0, np.array(0.05)).rho == 0.05 and U(1.0, 0.1).scaled(np.float32(2.0)).rho == pytest.approx(0.2)
    # breakpoints below zero leave the dead zone (2.2), in the design set or scaled by a spread
    negative = sj.Sensors((1.0, 1.0), (0.7, 0.7), U((-0.1, -0.1), 0.1), sensors.b_l)
    with pytest.raises(sj.SetsError, match=r"^rho=0.1 makes b_r1\^min = -0.11 < 0: sensor breakpoints \(2.2\) must stay >= 0"):
        sj.paper_scenario("deadzone", sensors=negative)
    wide = sj.paper_scenario("deadzone", sensors=sj.Sensors((1.0, 1.0), (0.7, 0.7), U((0.1, 0.2), 0.5), sensors.b_l))
    with pytest.raises(sj.SetsError, match=r"^rho\*spread=1.25 makes b_r1\^min = -0.025 < 0 at spread=2.5: sensor breakpoints"):
        sj.run_montecarlo(wide, 32, t_final=0.1, spread=2.5)
    with pytest.raises(sj.SetsError, match=r"makes b_l1\^min = -0.005 < 0 at spread=7.0"):
        sj.certify(wide, dt=1e-3, spreads={"b_l": 7.0})


def test_an_actuator_without_its_methods_cannot_be_made_and_the_error_names_them():
    """The family's interface is abstract: a subclass with only ``actuate`` fails when it is made,
    not deep inside a run."""

    @dataclasses.dataclass(frozen=True)
    class OnlyActuate(sj.Actuator):
        k: sj.Uncertain

        def actuate(self, u_prev, v, p):
            return p["k"] * v, jnp.int8(0)

    with pytest.raises(TypeError, match=r"abstract methods? .*allowances, check, engaged_input, engagement_reach, input_set, line"):
        OnlyActuate(U(1.0, 0.1))
    with pytest.raises(TypeError, match="abstract"):
        sj.Actuator()


def test_a_users_saturating_actuator_runs_through_the_library_and_the_certificate_uses_its_input_set():
    """experiments/saturation.py, public API only: every output of the saturated dead zone lies in
    its input set; a large u_max changes no draw; a small one breaks the certificate's lemma with
    the saturated command (u = -u_max at the diagnostic point) and the Monte Carlo's layer."""
    import jax
    from saturation import SaturatedDeadZone

    from sandwich_jax import _period as Pd

    base = SECTION5["deadzone"]
    small = sj.paper_scenario(SaturatedDeadZone(**base.params(), u_max=10.0))
    rng = np.random.default_rng(3)
    case = rng.choice([-1, 0, 1], 2000)
    mag = rng.uniform(0, 60, (2, 2000))
    va = np.where(case == 1, mag.min(0), np.where(case == -1, -mag.max(0), 0.0))
    vb = np.where(case == 1, mag.max(0), np.where(case == -1, -mag.min(0), 0.0))
    v = va + rng.random(2000) * (vb - va)
    true = {k: u.lo + rng.random(2000) * (u.hi - u.lo) for k, u in base.params().items()}
    u, _ = small.actuator.actuate(0.0, v, true)
    with jax.enable_x64(True):
        lo, hi = (np.asarray(z) for z in small.actuator.input_set(Pd.true_sets(small, 1.0).act, case, va, vb))
    assert np.all(lo <= np.asarray(u) + 1e-12) and np.all(np.asarray(u) <= hi + 1e-12) and np.all(np.abs(hi) <= 10.0)
    same = dict(t_final=1.0, spread=1.5, **QUIET)  # the base run is the program test_the_shorthand_and_the_object compiles
    runs = [sj.run_montecarlo(sj.paper_scenario(a), 64, **same) for a in (base, SaturatedDeadZone(**base.params(), u_max=1e6))]
    np.testing.assert_allclose(runs[1].width_ratio, runs[0].width_ratio, rtol=1e-6)
    assert sj.run_montecarlo(small, 64, t_final=2.0, **QUIET).counts()["violated"] > 0
    cert = sj.certify(small, dt=2e-3)
    assert cert.status == "undecided" and cert.diagnostic is not None and abs(cert.diagnostic["u"]) == 10.0


def test_controllers_carry_their_parameters_and_the_shorthands_build_the_same_ones():
    assert sj.paper_scenario("backlash", theta=(1.5, 2.0), gain="as_printed").controller == sj.Theorem4(
        (1.5, 2.0), "adaptive", "as_printed"
    )
    assert sj.paper_scenario("deadzone", theta=(1.2, 1.3)).controller == sj.Theorem3((1.2, 1.3))
    assert sj.paper_scenario("backlash", controller="pd", baseline_gains=(30, 15)).controller == sj.PD((30.0, 15.0))
    assert sj.paper_scenario("backlash").controller == sj.Theorem4() and sj.paper_scenario("deadzone").controller == sj.Theorem3()
    assert sj.paper_scenario("deadzone", theta_rule="constant", gain="as_printed").controller == sj.Theorem3()  # one dead-zone law
    # reports and figures name the law, not the actuator's usual one: a PD loop on the backlash is no Theorem 4
    from sandwich_jax._controllers import law_title

    pd = sj.paper_scenario("backlash", controller="pd", baseline_gains=(30, 15)).controller
    titles = [law_title(c) for c in (sj.paper_scenario("deadzone").controller, sj.paper_scenario("backlash").controller, pd)]
    assert titles == ["Theorem 3", "Theorem 4", "pd"]
    sc = sj.paper_scenario("backlash", controller=sj.Theorem4(theta_rule="constant"))
    assert (sc.controller.theta, sc.controller.theta_rule, sc.controller.gain) == ((1.1, 1.1), "constant", "derived")
    assert sc.describe()["theta_rule"] == "constant" and sc.describe()["baseline_gains"] == []
    q = dict(t_final=1.0, spread=1.5, **QUIET)
    a = sj.run_montecarlo(sj.paper_scenario("backlash", theta_rule="constant"), 64, **q)
    b = sj.run_montecarlo(sc, 64, **q)
    np.testing.assert_array_equal(a.width_ratio, b.width_ratio)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: sj.Theorem3((1.0, 1.2)), r"theta=\(1.0, 1.2\) is invalid: Theorem 3 needs theta1 > 1"),
        (lambda: sj.Theorem4((0.9, 1.0)), r"theta=\(0.9, 1.0\) is invalid: \(4.5\) needs theta1 >= 1"),
        (lambda: sj.Theorem4(theta=(1.1,)), r"theta=\(1.1,\) is invalid: give \(theta1, theta2\)"),
        (lambda: sj.Theorem3((1.2, float("nan"))), r"theta=\(1.2, nan\) is invalid: give \(theta1, theta2\), two finite numbers"),
        (lambda: sj.paper_scenario("backlash", theta=(np.inf, 1.2)), r"theta=\(inf, 1.2\) is invalid: give \(theta1, theta2\), two"),
        (lambda: sj.Theorem4(gain="printed"), r"gain='printed' is invalid: use one of"),
        (lambda: sj.paper_scenario("deadzone", gain="printed"), r"gain='printed' is invalid: use one of"),
        (lambda: sj.paper_scenario("deadzone", theta_rule="fixed"), r"theta_rule='fixed' is invalid: use one of"),
        (lambda: sj.PD((30.0, -1.0)), r"baseline_gains=\(30.0, -1.0\) is invalid for the PD baseline"),
        (lambda: sj.paper_scenario("backlash", controller=sj.PD((1.0, 2.0, 3.0))), r"give 2 gains > 0"),
        (
            lambda: sj.paper_scenario("backlash", controller=sj.Theorem4(), theta=(2.0, 2.0)),
            r"theta is invalid with the controller 'theorem4'",
        ),
        (lambda: sj.paper_scenario("backlash", controller=sj.Theorem3()), r"controller='theorem3' is invalid for the 'backlash' actuator"),
    ],
)
def test_invalid_controllers_raise_a_value_error_naming_the_value(make, message):
    with pytest.raises(ValueError, match=message):
        make()
