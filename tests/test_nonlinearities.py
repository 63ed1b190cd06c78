"""Dead zone (2.2)/(2.3) and sampled backlash (2.4)/(4.1)-(4.2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

import sandwich_jax as sj

pos = st.floats(0.05, 3.0)
x_any = st.floats(-5.0, 5.0)


@given(x=x_any, m_r=pos, m_l=pos, b_r=pos, b_l=pos)
def test_dead_zone_piecewise_values(x, m_r, m_l, b_r, b_l):
    with jax.enable_x64(True):  # exact comparison with the Python float pieces
        y = float(sj.maths.dead_zone(jnp.float64(x), m_r, m_l, b_r, b_l))
    if x >= b_r:
        assert y == pytest.approx(m_r * (x - b_r), rel=1e-12, abs=1e-12)
        assert y >= 0
    elif x <= -b_l:
        assert y == pytest.approx(m_l * (x + b_l), rel=1e-12, abs=1e-12)
        assert y <= 0
    else:
        assert y == 0.0


@given(m_r=pos, m_l=pos, b_r=pos, b_l=pos)
def test_dead_zone_continuous_at_breakpoints_and_zero_inside(m_r, m_l, b_r, b_l):
    f = lambda x: np.asarray(sj.maths.dead_zone(jnp.asarray(x, jnp.float32), m_r, m_l, b_r, b_l))
    h = 1e-4
    for b in (b_r, -b_l):
        left, at, right = f([b - h, b, b + h])
        assert abs(at) < 1e-6
        assert abs(left - at) <= 3.0 * h * max(m_r, m_l) + 1e-6
        assert abs(right - at) <= 3.0 * h * max(m_r, m_l) + 1e-6
    inside = np.linspace(-b_l, b_r, 101)[1:-1]
    assert np.all(f(inside) == 0.0)


def test_dead_zone_and_backlash_are_grad_and_vmap_safe():
    g = jax.grad(lambda x: sj.maths.dead_zone(x, 1.0, 0.7, 0.1, 0.1))
    assert float(g(0.5)) == pytest.approx(1.0)
    assert float(g(-0.5)) == pytest.approx(0.7)
    assert float(g(0.0)) == 0.0
    gb = jax.grad(lambda v: sj.maths.backlash(0.0, v, 2.0, 0.1, -0.1))
    assert float(gb(1.0)) == pytest.approx(2.0)  # engaged right: du/dv = nu
    assert float(gb(0.05)) == 0.0  # in the gap: the output is held
    batched = jax.jit(jax.vmap(sj.maths.backlash))(
        jnp.zeros(4), jnp.array([-1.0, 0.0, 0.05, 1.0]), jnp.ones(4), jnp.full(4, 0.1), jnp.full(4, -0.1)
    )
    np.testing.assert_allclose(batched, [-0.9, 0.0, 0.0, 0.9], rtol=1e-6)


backlash_params = dict(nu=st.floats(0.2, 3.0), c_r=st.floats(0.01, 0.5), gap=st.floats(0.01, 0.8))


@given(u_prev=st.floats(-5, 5), v=st.floats(-5, 5), **backlash_params)
def test_backlash_stays_between_its_lines_and_flags_the_mode(u_prev, v, nu, c_r, gap):
    c_l = c_r - gap
    u, mode = sj.maths.backlash_mode(jnp.float32(u_prev), jnp.float32(v), nu, c_r, c_l)
    u, mode = float(u), int(mode)
    lo, hi = nu * (v - c_r), nu * (v - c_l)
    tol = 1e-5 * (1 + abs(lo) + abs(hi) + abs(u_prev))
    assert lo - tol <= u <= hi + tol
    if mode == sj.maths.RIGHT:
        assert u == pytest.approx(lo, abs=tol) and u_prev <= lo + tol
    elif mode == sj.maths.LEFT:
        assert u == pytest.approx(hi, abs=tol) and u_prev >= hi - tol
    else:  # held in the gap
        assert mode == sj.maths.GAP
        assert u == pytest.approx(u_prev, abs=tol) and lo < u_prev < hi


def test_backlash_mode_counts_a_command_held_at_the_engagement_point_as_engaged():
    nu, c_r, c_l = 1.15, 0.0853, -0.1149
    v = jnp.linspace(0.3, 50.0, 1001, dtype=jnp.float32)
    u = nu * (v - c_r)  # output already on the right line at this very command
    _, mode = jax.jit(jax.vmap(sj.maths.backlash_mode, in_axes=(0, 0, None, None, None)))(u, v, nu, c_r, c_l)
    assert np.all(np.asarray(mode) == sj.maths.RIGHT)


def _play_operator_continuous(v_path, u0, nu, c_r, c_l):
    """(4.1)-(4.2) written out for a monotone input path, independent of sj.maths.backlash."""
    v0 = v_path[0]
    out = []
    increasing = v_path[-1] >= v0
    for v in v_path:
        if increasing:  # F_i: held until v reaches u0/nu + c_r, then on the right line
            out.append(u0 if v < u0 / nu + c_r else nu * (v - c_r))
        else:  # F_d: held until v falls to u0/nu + c_l, then on the left line
            out.append(u0 if v > u0 / nu + c_l else nu * (v - c_l))
    return np.array(out)


@jax.jit  # the parameters are arguments: one program for every example
def _sampled_backlash(u0, path, nu, c_r, c_l):
    """The sampled backlash (2.4) applied along ``path``: the outputs u_k."""
    return jax.lax.scan(lambda u, v: (sj.maths.backlash(u, v, nu, c_r, c_l),) * 2, u0, path)[1]


@given(u0=st.floats(-1, 1), v_end=st.floats(-3, 3), **backlash_params)
def test_sampled_backlash_equals_the_continuous_play_operator_on_monotone_inputs(u0, v_end, nu, c_r, gap):
    c_l = c_r - gap
    # Start from a point of Sigma_B (between the lines): v0 with nu(v0 - c_r) <= u0 <= nu(v0 - c_l).
    v0 = u0 / nu + 0.5 * (c_r + c_l)
    path = np.linspace(v0, v_end, 400)
    expected = _play_operator_continuous(path, u0, nu, c_r, c_l)
    with jax.enable_x64(True):
        got = _sampled_backlash(jnp.float64(u0), jnp.asarray(path), nu, c_r, c_l)
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-9)


def test_sine_input_traces_the_parallelogram_of_fig3():
    nu, c_r, c_l, A = 1.3, 0.2, -0.15, 1.0
    t = np.linspace(0, 6 * np.pi, 6001)
    v = A * np.sin(t)

    def scan(u, vk):
        u, mode = sj.maths.backlash_mode(u, vk, nu, c_r, c_l)
        return u, (u, mode)

    with jax.enable_x64(True):
        _, (u, mode) = jax.lax.scan(scan, jnp.float64(0.0), jnp.asarray(v))
    u, mode = np.asarray(u), np.asarray(mode)
    steady = t > 2 * np.pi  # after the first period the cycle is periodic
    u_top, u_bottom = nu * (A - c_r), nu * (-A - c_l)
    vs, us, ms = v[steady], u[steady], mode[steady]
    on_right = np.isclose(us, nu * (vs - c_r), atol=1e-9)
    on_left = np.isclose(us, nu * (vs - c_l), atol=1e-9)
    on_top = np.isclose(us, u_top, atol=1e-6)
    on_bottom = np.isclose(us, u_bottom, atol=1e-6)
    assert np.all(on_right | on_left | on_top | on_bottom), "every point lies on the parallelogram's boundary"
    assert us.max() == pytest.approx(u_top, abs=1e-6) and us.min() == pytest.approx(u_bottom, abs=1e-6)
    # Both lines are travelled, and the flags agree with the geometry.
    assert (ms == sj.maths.RIGHT).any() and (ms == sj.maths.LEFT).any() and (ms == sj.maths.GAP).any()
    assert np.all(on_right[ms == sj.maths.RIGHT]) and np.all(on_left[ms == sj.maths.LEFT])
    # Rising input engages the right line, falling input the left one.
    dv = np.gradient(vs)
    assert np.all(dv[ms == sj.maths.RIGHT] > -1e-12) and np.all(dv[ms == sj.maths.LEFT] < 1e-12)
