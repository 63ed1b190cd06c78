"""sandwich_jax: does a sliding-mode controller keep an uncertain nonlinear plant bounded when its
actuator has a dead zone or backlash and its sensors have dead zones ("sandwich systems")?

Implements the controllers of Theorems 3 and 4 of "Practical stabilization of a class of nonlinear
plants with uncertain input and output nonlinearities" and a Monte Carlo analyser of the closed loop.
Equation numbers in the code are the paper's; docs/design.md holds the maths as implemented.

The modules form tiers, and a module imports only from its own tier or lower ones (a test checks
this and that there is no import cycle). The data path reads down the list:

1. maths       _version, _uncertain, _nonlinearities, _interval, _actuators (the Actuator family), _measurement,
               _plant, _bounds
2. control     _laws (Theorems 3 and 4, split into gains and v; Design, what a controller may know),
               _controllers (the controller family: Theorem3, Theorem4, PD, NaiveSMC, Controller)
3. scenario    _scenario (plant + sensors + actuator + controller, validated)
4. closed loop _config (SimConfig, Recording), _limitcycle, _engine (one draw: step, scan, Metrics)
5. analysis    _envelope, _report (per-draw arrays, frozen Report, summary), _period (the one-period
               enclosure of a cell, shared by both certificates), _certify (the certificate of the
               one-step lemmas), _reach (the certificate of the layer by a reachable-set fixpoint,
               and its branch and bound over P), _subset (subset simulation of a rare event)
6. drivers     _devices, _io, _fingerprint (what determines a run's results), _cost (the projected
               memory, disk and time of a run), _montecarlo (draws ->
               sharded chunks -> Report, replay), _shards (job
               arrays: shard runs and their merge), cluster (jax.distributed), search, sweeps,
               knobs (what a margin varies), _margin (certified, falsified and sampled on one scale),
               _probability (the probability of failure there: a proven bound and an estimate)
7. outputs     results (files), plotting (figures), rerun_log (Rerun), and the two faces of the
               package besides this one: maths (the paper's functions), io (files)

The names below (``__all__``) are the user's: build a scenario, run it, prove it. The paper's
maths are under ``sj.maths``, files under ``sj.io``, job arrays and jax.distributed under
``sj.cluster``.
"""

from ._devices import request_cpu_devices as _request_cpu_devices

# One XLA device per CPU core, before JAX initialises (see _devices.py): the draw axis is sharded
# over them, so a notebook user gets every core as the CLI does.
_request_cpu_devices()

TIERS = (
    ("_version", "_io", "_uncertain", "_nonlinearities", "_interval", "_actuators", "_measurement", "_plant", "_bounds"),
    ("_laws", "_controllers"),
    ("_scenario",),
    ("_config", "_limitcycle", "_engine"),
    ("_envelope", "_report", "_period", "_certfile", "_certify", "_reach", "_subset"),
    (
        "_devices",
        "_fingerprint",
        "_cost",
        "_montecarlo",
        "_shards",
        "_peers",
        "cluster",
        "search",
        "sweeps",
        "knobs",
        "_margin",
        "_probability",
    ),
    ("results", "plotting", "rerun_log", "maths", "io"),
)

from sandwich_check import Verdict as Verdict, check as check_certificate  # the independent checker: no code of this package

from . import cluster as cluster, io as io, maths as maths
from ._actuators import Actuator as Actuator, Backlash as Backlash, DeadZone as DeadZone
from ._certify import Certificate as Certificate, certify as certify
from ._config import Recording as Recording, SimConfig as SimConfig
from ._controllers import PD as PD, Controller as Controller, NaiveSMC as NaiveSMC, Theorem3 as Theorem3, Theorem4 as Theorem4
from ._cost import projected_cost as projected_cost
from ._devices import draw_devices as draw_devices
from ._engine import Metrics as Metrics, Signals as Signals, simulate as simulate
from ._margin import Margin as Margin, MarginSettings as MarginSettings, margin as margin
from ._measurement import Sensors as Sensors
from ._montecarlo import (
    MonteCarloSettings as MonteCarloSettings,
    plan_montecarlo as plan_montecarlo,
    replay as replay,
    run_montecarlo as run_montecarlo,
)
from ._plant import Plant as Plant, jerk_duffing as jerk_duffing, robot_arm as robot_arm
from ._probability import FailureProbability as FailureProbability, failure_probability as failure_probability
from ._reach import certify_layer as certify_layer
from ._report import Report as Report
from ._scenario import ACTUATORS as ACTUATORS, Scenario as Scenario, make_scenario as make_scenario, paper_scenario as paper_scenario
from ._subset import SubsetResult as SubsetResult, subset_simulation as subset_simulation
from ._uncertain import SetsError as SetsError, Uncertain as Uncertain
from ._version import __version__ as __version__
from .results import load_report as load_report

__all__ = [
    # a scenario: the plant, its sensors and actuator, the controller
    "Scenario", "make_scenario", "paper_scenario", "Plant", "robot_arm", "jerk_duffing", "Uncertain", "SetsError", "Sensors",
    "Actuator", "DeadZone", "Backlash", "ACTUATORS", "Controller", "Theorem3", "Theorem4", "PD", "NaiveSMC",
    # running it: one draw, a Monte Carlo, its report
    "SimConfig", "Recording", "MonteCarloSettings", "plan_montecarlo", "run_montecarlo", "projected_cost", "draw_devices",
    "simulate", "Metrics", "Signals", "replay", "Report", "load_report",
    # proving it
    "certify", "certify_layer", "Certificate", "margin", "MarginSettings", "Margin", "check_certificate", "Verdict",
    # how likely failure is beyond the margin
    "failure_probability", "FailureProbability", "subset_simulation", "SubsetResult",
    # the other faces
    "maths", "io", "cluster",
]  # fmt: skip
