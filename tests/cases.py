"""Random test cases shared by the property tests."""

import numpy as np


def unit_deviations(rng, shape, vertex_share=1 / 3):
    """Deviations z in [-1, 1]: uniform, with a share of them at the vertices +-1 (the worst cases)."""
    z = rng.uniform(-1.0, 1.0, shape)
    vertex = rng.random(shape) < vertex_share
    return np.where(vertex, rng.choice([-1.0, 1.0], shape), z)
