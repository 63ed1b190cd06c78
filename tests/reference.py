"""An independent NumPy implementation of the Section 5 closed loop (robot arm, both actuators).

Used by the tests and the benchmark, never by the package. It shares no code with sandwich_jax:
only the scenario's numbers are read. Written from the paper and docs/design.md, vectorised over draws
with plain NumPy, float64 throughout.
"""

from __future__ import annotations

import numpy as np


def _robot_h(x1, x2, a1, a2, a3):
    return -a1 * x2 + a2 * x2**2 * np.cos(x1) - a3 * np.sin(x1)


def _imul(alo, ahi, blo, bhi):
    p = np.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    return p.min(0), p.max(0)


def _isin(lo, hi):
    """sin over [lo, hi]: endpoint values, 1 if a peak pi/2 + 2k pi is inside, -1 for a trough."""
    a, b = np.sin(lo), np.sin(hi)
    k_peak = np.ceil((lo - np.pi / 2) / (2 * np.pi))
    k_trough = np.ceil((lo + np.pi / 2) / (2 * np.pi))
    top = np.where(np.pi / 2 + 2 * np.pi * k_peak <= hi, 1.0, np.maximum(a, b))
    bottom = np.where(-np.pi / 2 + 2 * np.pi * k_trough <= hi, -1.0, np.minimum(a, b))
    return bottom, top


def _icos(lo, hi):
    return _isin(lo + np.pi / 2, hi + np.pi / 2)


def _robot_h_bound(lo, hi, p_lo, p_hi):
    """Natural interval extension of the robot's h, term by term: max |h| over the box and P."""
    (x1l, x2l), (x1h, x2h) = lo, hi
    t1 = _imul(-p_hi[0], -p_lo[0], x2l, x2h)  # -a1 x2
    sq_lo = np.where((x2l <= 0) & (x2h >= 0), 0.0, np.minimum(x2l**2, x2h**2))
    sq_hi = np.maximum(x2l**2, x2h**2)
    t2 = _imul(*_imul(p_lo[1], p_hi[1], sq_lo, sq_hi), *_icos(x1l, x1h))  # a2 x2^2 cos x1
    t3 = _imul(p_lo[2], p_hi[2], *_isin(x1l, x1h))  # a3 sin x1
    h_lo = t1[0] + t2[0] - t3[1]
    h_hi = t1[1] + t2[1] - t3[0]
    return np.maximum(np.abs(h_lo), np.abs(h_hi))


def _dead_zone(x, m_r, m_l, b_r, b_l):
    return np.where(x >= b_r, m_r * (x - b_r), np.where(x <= -b_l, m_l * (x + b_l), 0.0))


def simulate_reference(sc, params: dict, t_final: float, dt: float, substeps: int = 1, x0=None, on_sample=None) -> dict:
    """Simulate every draw of ``params`` ({name: (N,)}) and return the metrics of docs/design.md section 5.
    ``x0``: (N, 2) initial states (default: the scenario's); ``on_sample(x1, x2, reached, v)``, if
    given, sees every sample and the command the law holds over its period."""
    assert sc.plant.name == "robot_arm", "the reference implements the Section 5 robot only"
    N = len(params["a1"])
    c1, c2 = sc.c
    eta = sc.eta
    th1_min, th2_min = sc.controller.theta
    unc = sc.uncertain_params()
    p_lo = np.array([float(unc[k].nominal) - float(unc[k].radius) for k in ("a1", "a2", "a3")])
    p_hi = np.array([float(unc[k].nominal) + float(unc[k].radius) for k in ("a1", "a2", "a3")])
    m_r, m_l = np.array(sc.sensors.m_r), np.array(sc.sensors.m_l)
    br_hat, bl_hat = np.array(sc.sensors.b_r.nominal), np.array(sc.sensors.b_l.nominal)
    rbr, rbl = np.abs(br_hat) * sc.sensors.b_r.rho, np.abs(bl_hat) * sc.sensors.b_l.rho
    b_r = np.stack([params["b_r1"], params["b_r2"]])
    b_l = np.stack([params["b_l1"], params["b_l2"]])

    def bounds_of(name):
        u = unc[name]
        return float(u.nominal) - float(u.radius), float(u.nominal) + float(u.radius)

    if sc.actuator.name == "deadzone":
        mu_r, mu_l = bounds_of("mu_r"), bounds_of("mu_l")
        beta_r, beta_l = bounds_of("beta_r"), bounds_of("beta_l")
        A_r, A_l = c2 * mu_r[1] * beta_r[1], c2 * mu_l[1] * beta_l[1]  # (3.15)
        D_r, D_l = c2 * mu_r[0], c2 * mu_l[0]
    else:
        nu, cr, cl = bounds_of("nu"), bounds_of("c_r"), bounds_of("c_l")
        A_r = c2 * nu[1] * max(abs(cr[0]), abs(cr[1]))  # (4.4a)
        if sc.controller.gain == "derived":  # (4.4b) derived from the reaching condition: |c_l|^max
            A_l = c2 * nu[1] * max(abs(cl[0]), abs(cl[1]))
        else:  # (4.4b) as printed: (c^_l + rho_cl)
            A_l = c2 * nu[1] * cl[1]
        D_r = D_l = c2 * nu[0]
        d_min, d_max = cr[0] - cl[1], cr[1] - cl[0]

    x1, x2 = (np.full(N, sc.x0[0]), np.full(N, sc.x0[1])) if x0 is None else (np.array(x0[:, 0], float), np.array(x0[:, 1], float))
    u = np.zeros(N)
    wlo = np.full(N, cr[0] if sc.actuator.name == "backlash" else 0.0)
    whi = np.full(N, cr[1] if sc.actuator.name == "backlash" else 0.0)
    reached = np.zeros(N, bool)
    k_reach = np.full(N, -1)
    w_up = np.full(N, -np.inf)
    w_lo = np.full(N, -np.inf)
    eps_max = np.zeros(N)
    forbidden = np.zeros(N, int)
    active = np.zeros(N, int)
    s_prev = np.zeros(N)
    ds_max = np.zeros(N)
    x_max = np.zeros((N, 2))
    v_max = np.zeros(N)
    u_abs_sum = np.zeros(N)
    a1, a2, a3 = params["a1"], params["a2"], params["a3"]
    n_steps = int(round(t_final / dt))
    h = dt / substeps
    for k in range(n_steps):
        # sensors (2.2) with the true breakpoints, box (3.4)-(3.5) with the known ones
        lo, hi = [], []
        for i, xi in enumerate((x1, x2)):
            y = _dead_zone(xi, m_r[i], m_l[i], b_r[i], b_l[i])
            lo.append(
                np.where(y > 0, y / m_r[i] + br_hat[i] - rbr[i], np.where(y < 0, y / m_l[i] - bl_hat[i] - rbl[i], -(bl_hat[i] + rbl[i])))
            )
            hi.append(
                np.where(y > 0, y / m_r[i] + br_hat[i] + rbr[i], np.where(y < 0, y / m_l[i] - bl_hat[i] + rbl[i], br_hat[i] + rbr[i]))
            )
        s_min = c1 * lo[0] + c2 * lo[1]
        s_max = c1 * hi[0] + c2 * hi[1]
        eps = s_max - s_min
        h_M = _robot_h_bound(lo, hi, p_lo, p_hi)
        rho_M = c1 * np.maximum(np.abs(lo[1]), np.abs(hi[1])) + c2 * h_M  # (3.13)-(3.14), g = 1
        K_r = (eta + rho_M + A_r) / D_r
        K_l = (eta + rho_M + A_l) / D_l
        if sc.actuator.name == "backlash" and sc.controller.theta_rule == "adaptive":
            th1, th2 = np.maximum(th1_min, whi / K_r), np.maximum(th2_min, -(wlo - d_max) / K_l)
        else:
            th1, th2 = th1_min, th2_min
        v = np.where(s_max < 0, th1 * K_r, np.where(s_min > 0, -th2 * K_l, 0.0))
        if sc.actuator.name == "backlash":
            wlo, whi = np.clip(wlo, v, v + d_min), np.clip(whi, v, v + d_max)
            right, left = params["nu"] * (v - params["c_r"]), params["nu"] * (v - params["c_l"])
            tol = 64 * np.finfo(float).eps * (np.abs(u) + np.abs(right) + np.abs(left))
            on_right, on_left = right >= u - tol, left <= u + tol
            u = np.minimum(np.maximum(u, right), left)
        else:
            on_right, on_left = v >= params["beta_r"], v <= -params["beta_l"]
            u = _dead_zone(v, params["mu_r"], params["mu_l"], params["beta_r"], params["beta_l"])
        forbidden += ((v > 0) & ~on_right) | ((v < 0) & ~on_left)
        active += v != 0
        v_max = np.maximum(v_max, np.abs(v))
        u_abs_sum += np.abs(u)
        s = c1 * x1 + c2 * x2
        was = reached
        reached = reached | (np.abs(s) <= eps)
        k_reach = np.where(reached & ~was, k, k_reach)
        w_up = np.where(reached, np.maximum(w_up, s), w_up)
        w_lo = np.where(reached, np.maximum(w_lo, -s), w_lo)
        ds_max = np.where(was, np.maximum(ds_max, np.abs(s - s_prev)), ds_max)
        s_prev = s
        if on_sample is not None:
            on_sample(x1, x2, reached, v)
        eps_max = np.maximum(eps_max, eps)
        x_max = np.maximum(x_max, np.abs(np.stack([x1, x2], 1)))
        for _ in range(substeps):  # RK4 with u held
            f = lambda z1, z2, u=u: (z2, _robot_h(z1, z2, a1, a2, a3) + u)
            k1 = f(x1, x2)
            k2 = f(x1 + 0.5 * h * k1[0], x2 + 0.5 * h * k1[1])
            k3 = f(x1 + 0.5 * h * k2[0], x2 + 0.5 * h * k2[1])
            k4 = f(x1 + h * k3[0], x2 + h * k3[1])
            x1 = x1 + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            x2 = x2 + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return {
        "reached": reached,
        "k_reach": k_reach,
        "width_upper": w_up,
        "width_lower": w_lo,
        "eps1_max": eps_max,
        "eps2_max": eps_max,
        "forbidden_steps": forbidden,
        "v_max": v_max,
        "u_mean_abs": u_abs_sum / n_steps,
        "active_steps": active,
        "ds_max": ds_max,
        "x_max": x_max,
    }
