"""The measurement box Q (3.1)-(3.6) and the sliding bounds of Lemma 2 (3.9)-(3.11)."""

import jax
import jax.numpy as jnp
import numpy as np
from cases import measure, unit_deviations

import sandwich_jax as sj

N_CASES = 20000


def _random_sensor_case(rng, n):
    """Random states, known sensor data, and true breakpoints inside their sets (vertices included)."""
    m_r = rng.uniform(0.3, 2.0, n)
    m_l = rng.uniform(0.3, 2.0, n)
    b_r_hat = rng.uniform(0.01, 0.5, n)
    b_l_hat = rng.uniform(0.01, 0.5, n)
    rho_br = b_r_hat * rng.uniform(0.0, 0.9, n)
    rho_bl = b_l_hat * rng.uniform(0.0, 0.9, n)
    z = unit_deviations(rng, (N_CASES, 2, n))
    b_r = b_r_hat + z[:, 0] * rho_br
    b_l = b_l_hat + z[:, 1] * rho_bl
    x = rng.uniform(-2, 2, (N_CASES, n)) * rng.choice([0.05, 1.0], size=(N_CASES, n))
    return x, m_r, m_l, b_r_hat, b_l_hat, rho_br, rho_bl, b_r, b_l


def _box(x, m_r, m_l, b_r_hat, b_l_hat, rho_br, rho_bl, b_r, b_l):
    return measure(x, m_r, m_l, b_r, b_l, b_r_hat, b_l_hat, rho_br, rho_bl)


def test_true_state_always_lies_in_Q():
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 5):
        case = _random_sensor_case(rng, n)
        y, lo, hi = _box(*case)
        x = case[0]
        assert np.all(lo <= x + 1e-12) and np.all(x <= hi + 1e-12), f"state outside Q for n={n}"
        assert (y == 0).any() and (y > 0).any() and (y < 0).any()  # all three cases of (3.4)-(3.5) occur


def test_box_width_is_2rho_when_measured_and_the_whole_zone_when_y_is_zero():
    rng = np.random.default_rng(2)
    case = _random_sensor_case(rng, 2)
    y, lo, hi = _box(*case)
    _, m_r, m_l, b_r_hat, b_l_hat, rho_br, rho_bl, *_ = case
    width = hi - lo
    expected = np.where(y > 0, 2 * rho_br, np.where(y < 0, 2 * rho_bl, b_r_hat + rho_br + b_l_hat + rho_bl))
    np.testing.assert_allclose(width, expected, rtol=1e-12, atol=1e-12)


def test_eps1_and_eps2_equal_the_width_of_Q_along_c():
    rng = np.random.default_rng(3)
    for n in (1, 2, 4):
        case = _random_sensor_case(rng, n)
        _, lo, hi = _box(*case)
        c = rng.uniform(0.05, 3.0, n)
        with jax.enable_x64(True):
            s_min, s_max, eps1, eps2 = map(np.asarray, sj.maths.sliding_bounds(jnp.asarray(lo), jnp.asarray(hi), c))
        np.testing.assert_allclose(eps1, ((hi - lo) * c).sum(-1), rtol=1e-12)
        np.testing.assert_allclose(eps2, ((hi - lo) * c).sum(-1), rtol=1e-12)
        np.testing.assert_allclose(s_min, (lo * c).sum(-1), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s_max, (hi * c).sum(-1), rtol=1e-12, atol=1e-12)


def test_lemma2_outside_the_band_the_sign_of_s_is_known_from_y():
    rng = np.random.default_rng(4)
    checked = 0
    for n in (1, 2, 3):
        case = _random_sensor_case(rng, n)
        x = case[0]
        _, lo, hi = _box(*case)
        c = rng.uniform(0.05, 3.0, n)
        with jax.enable_x64(True):
            s_min, s_max, eps1, eps2 = map(np.asarray, sj.maths.sliding_bounds(jnp.asarray(lo), jnp.asarray(hi), c))
        s = (c * x).sum(-1)
        assert np.all((s_min <= s + 1e-12) & (s <= s_max + 1e-12))
        above, below = s > eps1, s < -eps2
        assert np.all(np.sign(s_min[above]) == 1) and np.all(np.sign(s_max[above]) == 1)
        assert np.all(np.sign(s_min[below]) == -1) and np.all(np.sign(s_max[below]) == -1)
        checked += above.sum() + below.sum()
    assert checked > 1000  # the property was exercised, not vacuous
