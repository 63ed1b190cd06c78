"""sandwich_jax: does a sliding-mode controller keep an uncertain nonlinear plant bounded when its
actuator has a dead zone or backlash and its sensors have dead zones ("sandwich systems")?

Implements the controllers of Theorems 3 and 4 of "Practical stabilization of a class of nonlinear
plants with uncertain input and output nonlinearities" and a Monte Carlo analyser of the closed loop.
Equation numbers in the code are the paper's.
"""

from ._devices import request_cpu_devices as _request_cpu_devices

# One XLA device per CPU core, before JAX initialises (see _devices.py): the draw axis is sharded
# over them, so a notebook user gets every core as the CLI does.
_request_cpu_devices()

__version__ = "0.1.0"

from ._bounds import Bounds as Bounds, plant_bounds as plant_bounds  # noqa: E402
from ._certify import Certificate as Certificate, certified_spread as certified_spread, certify as certify  # noqa: E402
from ._controllers import NAIVE_SMC as NAIVE_SMC, PD as PD, THEOREM3 as THEOREM3, THEOREM4 as THEOREM4, Controller as Controller  # noqa: E402
from ._interval import Interval as Interval, inclusion as inclusion  # noqa: E402
from ._laws import (  # noqa: E402
    EngagementInterval as EngagementInterval,
    Gains as Gains,
    allowances as allowances,
    law_gains as law_gains,
    law_v as law_v,
    measured_box as measured_box,
)
from ._measurement import sliding_bounds as sliding_bounds, state_box as state_box  # noqa: E402
from ._montecarlo import run_montecarlo as run_montecarlo  # noqa: E402
from ._nonlinearities import (  # noqa: E402
    GAP as GAP,
    LEFT as LEFT,
    RIGHT as RIGHT,
    backlash as backlash,
    backlash_mode as backlash_mode,
    dead_zone as dead_zone,
)
from ._plant import Plant as Plant, jerk_duffing as jerk_duffing, robot_arm as robot_arm  # noqa: E402
from ._report import Report as Report, clopper_pearson_upper as clopper_pearson_upper  # noqa: E402
from ._scenario import Scenario as Scenario, make_scenario as make_scenario, paper_scenario as paper_scenario  # noqa: E402
from ._uncertain import Uncertain as Uncertain, sample_true as sample_true  # noqa: E402
