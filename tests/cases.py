"""Random test cases and compiled helpers shared by the property tests."""

import inspect
import textwrap

import jax
import numpy as np

import sandwich_jax as sj


def unit_deviations(rng, shape, vertex_share=1 / 3):
    """Deviations z in [-1, 1]: uniform, with a share of them at the vertices +-1 (the worst cases)."""
    z = rng.uniform(-1.0, 1.0, shape)
    vertex = rng.random(shape) < vertex_share
    return np.where(vertex, rng.choice([-1.0, 1.0], shape), z)


@jax.jit  # one program per shape, instead of one per operation and shape when run op by op
def _measure(x, m_r, m_l, b_r, b_l, b_r_hat, b_l_hat, rho_br, rho_bl):
    y = sj.maths.dead_zone(x, m_r, m_l, b_r, b_l)
    return (y, *sj.maths.state_box(y, m_r, m_l, b_r_hat, b_l_hat, rho_br, rho_bl))


def measure(x, m_r, m_l, b_r, b_l, b_r_hat, b_l_hat, rho_br, rho_bl):
    """In float64: the sensor outputs y of true states x (dead zones (2.2) with true breakpoints
    b_r, b_l) and the box Q(y) = (lo, hi) the law computes from the known data (3.4)-(3.5)."""
    with jax.enable_x64(True):
        return tuple(np.asarray(a) for a in _measure(x, m_r, m_l, b_r, b_l, b_r_hat, b_l_hat, rho_br, rho_bl))


def mutant(fn, old: str, new: str):
    """``fn`` with one line of its source changed (a planted bug), in its own module's namespace."""
    src = textwrap.dedent(inspect.getsource(fn))
    assert old in src
    space = dict(vars(inspect.getmodule(fn)))
    exec(src.replace(old, new), space)
    return space[fn.__name__]
