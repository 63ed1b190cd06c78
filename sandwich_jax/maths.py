"""The paper's maths as functions (docs/design.md): the nonlinearities (2.2)-(2.4), the measured
box and the sliding bounds (3.1)-(3.11), the laws' gains and commands of Theorems 3 and 4
((3.15), (4.4), (4.5)), the plant's bounds over Q x P, interval arithmetic, the uncertain sets'
sampling, the engine's batched draws and the Clopper-Pearson bound of the reports.

    import sandwich_jax as sj
    sj.maths.dead_zone(v, mu_r, mu_l, beta_r, beta_l)
"""

from ._bounds import Bounds as Bounds, plant_bounds as plant_bounds
from ._interval import Interval as Interval, inclusion as inclusion
from ._laws import (
    EngagementInterval as EngagementInterval,
    Gains as Gains,
    allowances as allowances,
    law_gains as law_gains,
    law_v as law_v,
    measured_box as measured_box,
)
from ._measurement import sliding_bounds as sliding_bounds, state_box as state_box
from ._montecarlo import simulate_draws as simulate_draws, trace_draws as trace_draws
from ._nonlinearities import (
    GAP as GAP,
    LEFT as LEFT,
    RIGHT as RIGHT,
    backlash as backlash,
    backlash_mode as backlash_mode,
    dead_zone as dead_zone,
)
from ._report import clopper_pearson_upper as clopper_pearson_upper
from ._uncertain import flat_names as flat_names, sample_true as sample_true

__all__ = [
    "Bounds", "EngagementInterval", "GAP", "Gains", "Interval", "LEFT", "RIGHT", "allowances", "backlash", "backlash_mode",
    "clopper_pearson_upper", "dead_zone", "flat_names", "inclusion", "law_gains", "law_v", "measured_box", "plant_bounds",
    "sample_true", "simulate_draws", "sliding_bounds", "state_box", "trace_draws",
]  # fmt: skip
