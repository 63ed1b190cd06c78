"""The shape of the package: import tiers without cycles, the public pure core, one settings object,
and controllers as a family that a user extends."""

import ast
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sandwich_jax as sj
from sandwich_jax.knobs import KNOBS
from sandwich_jax.search import worst_case_search
from sandwich_jax.sweeps import sweep_point

PACKAGE = Path(sj.__file__).parent
ROOT = PACKAGE.parent
QUIET = dict(recording=sj.Recording(0, 0, 0))  # no envelopes, no traces


def _imports() -> dict[str, set[str]]:
    """{module: package modules it imports}, from every import statement (function-level ones and
    the annotation-only ones under ``if TYPE_CHECKING:`` too: no cycle even through type hints)."""
    modules = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    graph = {}
    for name in modules:
        found = set()
        tree = ast.parse((PACKAGE / f"{name}.py").read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level >= 1:
                target = node.module.split(".")[0] if node.module else None
                found.update([target] if target else [a.name for a in node.names])
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("sandwich_jax."):
                found.add(node.module.split(".")[1])
        graph[name] = found & modules
    return graph


def test_no_module_imports_a_higher_tier_and_there_is_no_cycle():
    graph = _imports()
    tier = {m: i for i, mods in enumerate(sj.TIERS) for m in mods}
    assert set(tier) == set(graph), f"modules missing from sj.TIERS: {set(graph) ^ set(tier)}"
    for module, targets in graph.items():
        for target in targets:
            assert tier[target] <= tier[module], f"{module} (tier {tier[module] + 1}) imports {target} (tier {tier[target] + 1})"
    state = {}  # depth-first search: 1 = on the stack, 2 = done

    def visit(m, path):
        assert state.get(m) != 1, f"import cycle: {' -> '.join([*path, m])}"
        if state.get(m) is None:
            state[m] = 1
            for t in graph[m]:
                visit(t, [*path, m])
            state[m] = 2

    for m in graph:
        visit(m, [])


def test_the_drivers_and_outputs_use_only_public_functions_of_other_modules():
    """And the layer certificate uses only the public seam of the one-step one (``_period``)."""
    modules = {p.stem for p in PACKAGE.glob("*.py")}
    for name in (*(m for tier in sj.TIERS[5:] for m in tier), "_reach"):
        for node in ast.walk(ast.parse((PACKAGE / f"{name}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and node.level >= 1:
                private = [a.name for a in node.names if a.name.startswith("_") and a.name not in modules]
                assert not private, f"{name} imports {private} from {node.module}"


def test_the_public_face_is_all_and_docs_python_md_names_every_name_of_it():
    """``sj.__all__`` (and the faces' own) is what the top level offers besides the tiers and the
    version; docs/python.md names each as sj.<name> (sj.maths.<name>, ...), and every sj.<name>
    it names exists."""
    import re

    faces = {"": sj, "maths.": sj.maths, "io.": sj.io}
    public = {n for n in dir(sj) if not n.startswith("_")} - {"TIERS", "results", "plotting", "search", "sweeps", "rerun_log", "knobs"}
    assert public == set(sj.__all__), public ^ set(sj.__all__)
    text = (ROOT / "docs" / "python.md").read_text()
    for prefix, face in faces.items():
        assert len(face.__all__) == len(set(face.__all__))
        missing = [n for n in face.__all__ if not re.search(rf"\bsj\.{re.escape(prefix)}{n}\b", text)]
        assert not missing, f"docs/python.md does not name sj.{prefix}{missing}"
    for face_name, name in re.findall(r"\bsj\.(?:(maths|io|cluster)\.)?([A-Za-z_]\w*)", text):
        owner = getattr(sj, face_name) if face_name else sj
        assert hasattr(owner, name), f"docs/python.md names sj.{face_name + '.' if face_name else ''}{name}, which does not exist"


def test_no_script_uses_a_private_name_of_the_package_and_the_actuator_choices_are_the_librarys():
    """The scripts are thin clients of the public API; their one actuator list (parsed before
    JAX is imported) is the library's built-ins."""
    import _args

    for path in sorted((ROOT / "experiments").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            used = []
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "sandwich_jax":
                used = [p for p in node.module.split(".")[1:] if p.startswith("_")] + [a.name for a in node.names if a.name.startswith("_")]
            elif isinstance(node, ast.Import):
                used = [a.name for a in node.names if a.name.startswith("sandwich_jax.") and "._" in a.name]
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in ("sj", "sandwich_jax"):
                used = [node.attr] if node.attr.startswith("_") and node.attr != "__version__" else []
            assert not used, f"{path.name}:{node.lineno} uses the private {used}"
    assert _args.ACTUATORS == sj.ACTUATORS and _args.KNOBS == tuple(KNOBS)


@dataclasses.dataclass(frozen=True)
class MyPD:
    """A user's controller that carries its own parameters: v = -(k1 y1 + k2 y2)."""

    gains: tuple
    name: str = "my_pd"

    def init(self, design, dtype):
        return ()

    def step(self, state, y, design):
        k1, k2 = self.gains
        return -(k1 * y[0] + k2 * y[1]), state


@pytest.mark.parametrize("actuator", ["backlash", "deadzone"])
def test_a_user_defined_pd_gives_exactly_the_built_in_baseline(actuator):
    run = lambda controller: sj.run_montecarlo(  # the built-in program is the one of the baselines test
        sj.paper_scenario(actuator, controller=controller), 64, t_final=3.0, spread=2.0, **QUIET
    )
    built_in, mine = run(sj.PD((30.0, 15.0))), run(MyPD((30.0, 15.0)))
    assert mine.scenario.controller.name == "my_pd" and built_in.scenario.controller == sj.PD((30.0, 15.0))
    for name, arr in built_in.arrays().items():
        np.testing.assert_array_equal(mine.arrays()[name], arr, err_msg=name)
    assert mine.summary()["scenario"]["controller"] == "my_pd"


def _bang_bang(state, y, scenario):
    """A user's law with memory: v = -20 sign(c.y), and a count of the samples with v != 0."""
    s_hat = scenario.c[0] * y[0] + scenario.c[1] * y[1]
    v = -20.0 * jnp.sign(s_hat)
    return v, state + (v != 0).astype(state.dtype)


BANG_BANG = sj.Controller("bang_bang", lambda scenario, dtype: jnp.zeros((), dtype), _bang_bang)


def test_a_user_controller_runs_through_the_monte_carlo_the_search_and_the_sweeps():
    sc = sj.paper_scenario("backlash", controller=BANG_BANG)
    r = sj.run_montecarlo(sc, 64, t_final=1.0, recording=sj.Recording(traces=1, worst=1))  # with the default envelopes
    assert r.n == 64 and r.traces is not None and r.envelope is not None and np.all(r.active_steps > 0)
    assert r.summary()["scenario"]["controller"] == "bang_bang"
    res = worst_case_search(sc, budget=64, popsize=64, t_final=1.0)  # one batch of 64, as the random baseline
    assert res.evaluations == 64 and np.isfinite(res.best_value)
    row = sweep_point(sc, "spread", 2.0, n=64, t_final=1.0)
    assert row["controller"] == "bang_bang" and row["n"] == 64 and row["actuator"] == "backlash"
    with pytest.raises(ValueError, match="rho sweep"):
        sweep_point(sc, "rho", 0.2, n=32, t_final=1.0)


def test_simulate_is_the_engine_one_draw_at_a_time_and_is_jit_vmap_and_grad_safe():
    sc = sj.paper_scenario("backlash")
    config = sj.SimConfig(t_final=0.1, dt=1e-3)
    sets = sc.uncertain_params()
    p = jax.jit(lambda i: sj.maths.sample_true(jax.random.key(0), i, sets, spread=2.0))(jnp.arange(16))
    assert p["b_r"].shape == (16, 2)  # a vector set stays a vector inside jit
    one = jax.jit(jax.vmap(lambda q: sj.simulate(sc, config, q)))(p)
    batch = sj.maths.simulate_draws(sc, config, {k: np.asarray(v) for k, v in p.items()})
    for name in ("width_upper", "eps1_max", "ds_max", "forbidden_steps", "x_max"):
        np.testing.assert_array_equal(np.asarray(getattr(one, name)), getattr(batch, name), err_msg=name)
    q0 = jax.tree.map(lambda a: a[0], p)
    short = sj.SimConfig(t_final=0.01, dt=1e-3)  # reverse mode through 10 samples: the property, not the length
    grad = jax.jit(jax.grad(lambda x0: sj.simulate(sc, short, q0, x0).x_max[0]))(jnp.asarray(sc.x0, jnp.float32))  # one program
    assert grad.shape == (2,) and np.all(np.isfinite(np.asarray(grad)))


_DZ = sj.paper_scenario("deadzone")


def _plotting():
    import sandwich_jax.plotting

    return sandwich_jax.plotting


@pytest.mark.parametrize(
    "call, words",
    [
        (lambda: sj.run_montecarlo(_DZ, 8, recording=5), r"^recording=5 is invalid: give an sj.Recording"),
        (lambda: sj.run_montecarlo(_DZ, 8, config={"t_final": 1}), r"^config=\{'t_final': 1\} is invalid: give an sj.SimConfig"),
        (lambda: sj.replay(_DZ, 1), r"^report=<Scenario> is invalid: give the sj.Report"),
        (lambda: sj.simulate(_DZ, {"t_final": 1}, {}), r"^config=<dict> is invalid: give an sj.SimConfig"),
        (lambda: sj.simulate(_DZ, sj.SimConfig(t_final=0.01), {}), r"^params has no a1, a2, a3, .*: give every true parameter"),
        (lambda: sj.projected_cost(-5, 64, 100), r"^n=-5 is invalid: use an integer >= 1"),
        (lambda: sj.projected_cost(64, 0, 100), r"^chunk=0 is invalid"),
        (lambda: sj.Uncertain("a", 0.1), r"^nominal='a' is invalid: give a number or a 1-d vector"),
        (lambda: sj.Sensors.paper(2.5, 0.15), r"^n=2.5 is invalid: give the number of sensor channels, an integer >= 1$"),
        (lambda: sj.PD(5), r"^baseline_gains=5 is invalid for the PD baseline"),
        (lambda: sj.draw_devices(1.5), r"^devices=1.5 is invalid: give a count of local devices"),
        (lambda: sj.paper_scenario("deadzone", x0=np.zeros((2, 1))), r"^x0=\[\[0.0\], \[0.0\]\] is invalid: expected a 1-d vector"),
        (lambda: sj.subset_simulation(lambda u: u.sum(-1), 2, threshold=float("nan")), r"^threshold=nan is invalid: give a finite"),
        (lambda: sj.subset_simulation(lambda u: 3.0, 2, n=100), r"^g returned shape \(\) for 400 points u of shape \(400, 2\)"),
        # the third trial's
        (
            lambda: sj.make_scenario("robot_arm", sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01),
            r"^plant='robot_arm' is invalid",
        ),
        (lambda: sj.make_scenario(sj.robot_arm(), sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta="1"), r"^eta='1' is invalid"),
        (
            lambda: sj.make_scenario(sj.robot_arm(), sj.Backlash.paper(), c=(0.1, 1.5), x0=(0.5, 0.0), eta=0.01, name=5),
            r"^name=5 is invalid",
        ),
        (lambda: sj.Plant(2, sj.robot_arm().h, sj.robot_arm().g, [sj.Uncertain(1.0, 0.1)]), r"^params=\[.*\] is invalid: give a mapping"),
        (lambda: sj.Plant(2, sj.robot_arm().h, sj.robot_arm().g, {1: sj.Uncertain(1.0, 0.1)}), r"^params key 1 is invalid"),
        (lambda: sj.Plant(2, sj.robot_arm().h, sj.robot_arm().g, {"a": sj.Uncertain(1.0, 0.1)}, bound=5), r"^bound=5 is invalid"),
        (lambda: sj.Uncertain((), 0.1), r"^nominal=\(\) is invalid: an uncertain coefficient is a number or a non-empty"),
        (lambda: sj.certify(sj.paper_scenario("backlash"), dt=1e-3, spreads=[1.0]), r"^spreads=\[1.0\] is invalid: give a mapping"),
        (lambda: worst_case_search(_DZ, sigma0=0.0, budget=8, popsize=8, t_final=0.2), r"^sigma0=0.0 is invalid"),
        (lambda: sj.sweeps.run_sweep("nope", n=8), r"^what='nope' is invalid: use one of"),
        (lambda: sj.sweeps.run_sweep("spread", designs="backlash", n=8), r"^designs='backlash' is invalid"),
        (
            lambda: sj.sweeps.run_sweep("spread", values=[0.5, -1.0], n=8),
            r"^values=\[0.5, -1.0\] is invalid",
        ),  # before the first point runs
        (lambda: sj.cluster.merge_shards("/tmp/nope"), r"^folders='/tmp/nope' is invalid: give a list of shard folders"),
        (lambda: sj.cluster.run_shard(_DZ, 16, 1, "unused"), r"^shard=1 is invalid: give \(I, N\)"),
        (lambda: sj.results.write_run("report", "unused"), r"^report=<str> is invalid"),
        (lambda: _plotting().save_figures("report", "unused"), r"^report=<str> is invalid"),
        (lambda: sj.maths.clopper_pearson_upper(5, 3), r"^k=5, n=3 is invalid: give integer counts 0 <= k <= n"),
        (lambda: sj.maths.clopper_pearson_upper(1.5, 10), r"^k=1.5, n=10 is invalid"),
        (lambda: sj.maths.clopper_pearson_upper(1, 10, confidence=1.5), r"^confidence=1.5 is invalid: give a number in \(0, 1\)"),
    ],
)
def test_the_api_names_a_wrong_argument_in_one_line(call, words):
    """A wrong type or value at the top of the API is named, with what would be valid, before any
    computation: never an AttributeError, KeyError or NumPy error from deep inside."""
    with pytest.raises(ValueError, match=words) as info:
        call()
    assert "\n" not in str(info.value)


def test_numpy_integers_are_counts_and_arrays_are_named_in_one_line():
    assert sj.draw_devices(np.int64(1)) == sj.draw_devices(1)
    with pytest.raises(ValueError, match=r"^grid=\[\[8, 4\], \[2, 2\]\] is invalid"):
        sj.certify_layer(_DZ, dt=1e-3, grid=np.array([[8, 4], [2, 2]]))
    with pytest.raises(ValueError, match=r"^x0=\[\[0.0\], \[0.0\]\] is invalid"):
        sj.paper_scenario("deadzone", x0=jnp.zeros((2, 1)))  # a JAX array too


def test_the_checker_names_a_folder_that_is_not_a_path():
    import sandwich_check

    with pytest.raises(sandwich_check.BadInput, match=r"^folder=5 is invalid: give the path"):
        sj.check_certificate(5)


def test_the_report_is_frozen_and_replay_is_a_function_of_it():
    r = sj.run_montecarlo(sj.paper_scenario("deadzone"), 32, t_final=0.5, **QUIET)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.traces = None
    per_draw, signals, t = sj.replay(r, 5)
    assert np.ndim(per_draw["width_upper"]) == 0 and per_draw["width_upper"] == r.width_upper[5]  # scalars
    assert signals["s"].shape == (t.size,) and signals["x"].shape == (t.size, 2)  # the signals of that draw
    with pytest.raises(ValueError, match="draw=32 is invalid"):
        sj.replay(r, 32)
    for points in (-5, 2.5):
        with pytest.raises(ValueError, match=f"^points={points} is invalid: use an integer >= 1"):
            sj.replay(r, 5, points=points)


def test_settings_objects_validate_themselves_and_each_setting_is_said_one_way():
    for kwargs, message in [
        (dict(t_final=-1.0), "t_final=-1.0 is invalid"),
        (dict(dt=0.0), "dt=0.0 is invalid"),
        (dict(t_final=1.0, dt=0.3), r"dt=0.3 does not divide t_final=1 \(3.333 periods\): use t_final=0.9 or 1.2, or dt=0.25"),
        (dict(t_final=10.0, dt=1e-3, substeps=10**6), "is 1e\\+10 integration steps: at most 2147483647"),
        (dict(substeps=0), "substeps=0 is invalid"),
        (dict(dtype="int8"), "dtype='int8' is invalid"),
        (dict(dtype="float16"), "dtype='float16' is invalid"),
        (dict(dt=2.0, t_final=1.0), "must not exceed t_final"),
    ]:
        with pytest.raises(ValueError, match=message):
            sj.SimConfig(**kwargs)
    with pytest.raises(ValueError, match=r"^dt=0.0010000000474974513 does not divide t_final=1 \(999.9999525 periods\): .*, or dt=0.001$"):
        sj.SimConfig(t_final=1.0, dt=np.float32(1e-3))  # a float32 period is not 1e-3: said in full, not as the 0.001 it suggests
    with pytest.raises(ValueError, match=r"^dt=0.001 does not divide t_final=1000.0005 "):
        sj.SimConfig(t_final=1000.0005, dt=1e-3)  # a long horizon that dt does not divide (1,000,000.5 periods)
    with pytest.raises(ValueError, match="traces=-1 is invalid"):
        sj.Recording(traces=-1)
    sc = sj.paper_scenario("deadzone")
    base = sj.SimConfig(t_final=5.0, dt=1e-3)
    with pytest.raises(ValueError, match=r"^t_final=0.5, dt=None and config=SimConfig\(.*\) are two spellings of one setting"):
        sj.run_montecarlo(sc, 32, config=base, t_final=0.5, **QUIET)  # one way to say each thing: refused before any work
    a = sj.run_montecarlo(sc, 32, t_final=0.5, **QUIET)
    b = sj.run_montecarlo(sc, 32, config=sj.SimConfig(t_final=0.5), **QUIET)
    assert a.settings.config == b.settings.config and a.summary()["settings"]["t_final"] == 0.5
    np.testing.assert_array_equal(a.width_ratio, b.width_ratio)


def _certificate(lam: float, status: str = "certified", dt: float = 1e-3, scenario=None):
    return sj.Certificate(
        status=status, lam1=lam, lam2=lam, eps1_max=0.368, eps2_max=0.368, eta_up=0.1, eta_down=0.1,
        region=(np.array([-10.0, -10.0]), np.array([10.0, 10.0])), region_proven=True, cells=1,
        undecided_cells=0, diagnostic=None, seconds=0.0, dt=dt, spread=1.0,
        scenario=json.loads(json.dumps((scenario or sj.paper_scenario("deadzone")).describe())),
    )  # fmt: skip


def test_a_draw_wider_than_a_certified_layer_is_flagged_and_a_mismatched_certificate_refused():
    """A planted certificate whose layer is narrower than the widest draw must be flagged (it would
    mean the certificate or the engine is wrong); an undecided one proves nothing, so nothing is
    flagged; a certificate for another dt or a smaller spread is refused before the run."""
    sc = sj.paper_scenario("deadzone")
    wide = sj.run_montecarlo(sc, 32, t_final=0.5, certificate=_certificate(1e3), **QUIET)
    assert wide.counts()["wider_than_certified"] == 0 and wide.summary()["certificate"]["lam1"] == 1e3
    tight = float(np.nanmax(wide.width_upper)) / 2
    planted = sj.run_montecarlo(sc, 32, t_final=0.5, certificate=_certificate(tight), **QUIET)
    assert planted.counts()["wider_than_certified"] == int(np.sum(planted.width_upper > tight)) > 0
    undecided = sj.run_montecarlo(sc, 32, t_final=0.5, certificate=_certificate(tight, "undecided"), **QUIET)
    assert undecided.counts()["wider_than_certified"] == 0
    with pytest.raises(ValueError, match="certify with the same dt"):
        sj.run_montecarlo(sc, 32, t_final=0.5, certificate=_certificate(1.0, dt=1e-2), **QUIET)
    with pytest.raises(ValueError, match="does not cover this run's spread=2"):
        sj.run_montecarlo(sc, 32, t_final=0.5, spread=2.0, certificate=_certificate(1.0), **QUIET)
    # another plant's, another set's or another law's certificate (the same name or not), or one naming none
    spring = sj.make_scenario(sj.jerk_duffing(), sj.DeadZone.paper(), c=(1.0, 2.0, 1.0), x0=(0.1, 0.0, 0.0), eta=0.01, name="deadzone")
    for other, differ in (
        (spring, "c, m_l, m_r, order, plant, state_names, state_units, uncertain, x0"),
        (sj.paper_scenario("deadzone", rho=0.1), "uncertain"),
        (sj.paper_scenario("deadzone", theta=(1.2, 1.2)), "theta"),
    ):
        with pytest.raises(ValueError, match=rf"^certificate for another scenario \({differ} differ from this run's 'deadzone'\)"):
            sj.run_montecarlo(other, 32, t_final=0.5, certificate=_certificate(1e3), **QUIET)
    with pytest.raises(ValueError, match="certificate names no scenario"):
        sj.run_montecarlo(sc, 32, t_final=0.5, certificate=dataclasses.replace(_certificate(1e3), scenario={}), **QUIET)
    renamed = sj.paper_scenario("deadzone", name="mine")  # the same numbers under another name: the certificate holds
    assert sj.run_montecarlo(renamed, 32, t_final=0.5, certificate=_certificate(1e3), **QUIET).counts()["wider_than_certified"] == 0


def test_no_module_branches_on_an_actuator_name():
    """The actuator family owns its behaviour: outside the registry of built-ins (_actuators,
    _scenario's Section 5 numbers) no module compares anything with "backlash" or "deadzone"."""
    found = []
    for path in PACKAGE.glob("*.py"):
        if path.stem in ("_actuators", "_scenario"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                names = [c.value for c in ast.walk(node) if isinstance(c, ast.Constant) and c.value in ("backlash", "deadzone")]
                found += [f"{path.name}:{node.lineno} {n!r}" for n in names]
    assert not found, found
