"""The command bounds of the adaptive law (4.5), re-proven from the kept cells (docs/design.md
section 13).

Under (4.5) the backlash's law raises theta with its engagement observer [wlo, whi] (the gap
d = c_r - c_l in [d_min, d_max] and w_0 in [c_r^min, c_r^max], all of the design sets):

    UP:   v = max(theta1 K_r, whi),              then whi <- max(whi, v)
    DOWN: |v| = max(theta2 K_l, d_max - wlo),    then wlo <- min(wlo, v + d_min)

(the clip of (4.5) with v on the side the law commands; after a ZERO or DOWN sample whi <= d_max,
after a ZERO or UP sample wlo >= 0). The file bounds |v| by ``v_up`` on every UP sample and by
``v_down[i]`` on every DOWN sample in column i of x1, and the kept cells' items are enclosed with
those ranges (``layer``). Both bounds are proven here from those enclosures, by induction over the
samples after entering (each sample lies in a kept item whose range holds its command):

- UP: a run of UP samples starts with whi <= W0 = max(c_r^max, d_max), and v <= max(G, whi), G
  the largest theta1 K_r of the kept UP items (with the law's float32 widening), so whi stays at
  most V = max(W0, G) but for the float32 rounding of whi / K_r times K_r (at most a factor
  1 + 2^-22 per sample, compounding over the run). Once whi passes V, every later command of the
  run is at least V (1 - 2^-23), so it lies in an item reaching that far; where their least s' is
  r > 0, s rises by Ts r per sample from above -band to at most the highest UP sample, which
  bounds the rest of the run to N samples and |v| to V (1 + 2^-22)^(N + 1).
- DOWN (the streak lemma): in a streak of DOWN samples 0..j, |v_m| >= |v_{m-1}| + delta >=
  m delta and |v_j| <= max(first, the streak's gains) + j delta (delta = d_max - d_min, first =
  d_max - min(0, c_r^min); delta and first widened by 3 OBSERVER_ULPS float32 ulps (2^-23 each)
  of the largest command, the controller's rounding per sample). Sample m lies in a kept DOWN item holding |v_m|, so s falls over its period by at
  least Ts psi(m), psi the least rate (-sup s') of the items that reach m delta; s falls by at
  most band - (the lowest DOWN item's s) in a streak, which bounds j. The streak's samples lie
  within j Ts sup|x2| of its last one in x1: a window of columns around i bounds the streaks
  ending in column i with the items and gains of the window alone.
"""

from __future__ import annotations

import math

import numpy as np

from .arith import dn, up

OBSERVER_ULPS = 8  # float32 roundings per DOWN sample (v + d_min, d_max - wlo, / K_l, * K_l), in ulps of the largest command, with room
LEVELS_MAX = 1_000_000  # multiples of delta, or samples of an UP run, followed at most (beyond: no bound proven)
F32_ULP = 2.0**-23  # the largest relative spacing of float32 numbers


def observer(design: dict) -> dict:
    """W0, first and [delta_lo, delta_hi] of (4.5) from the design sets of c_r and c_l, rounded outward."""
    (cr_lo, cr_hi), (cl_lo, cl_hi) = (tuple(float(v) for v in design[k]) for k in ("c_r", "c_l"))
    d_min, d_max = (dn(cr_lo - cl_hi), up(cr_lo - cl_hi)), (dn(cr_hi - cl_lo), up(cr_hi - cl_lo))
    return {
        "w0": max(cr_hi, float(d_max[1])),
        "first": float(up(d_max[1] - min(0.0, cr_lo))),
        "delta": (float(dn(d_max[0] - d_min[1])), float(up(d_max[1] - d_min[0]))),
    }


def growth(obs: dict, vmax: float) -> tuple[float, float, float]:
    """(d_lo, d_hi, first) of DOWN streaks whose commands stay below ``vmax``: |v_m| grows by at
    least d_lo per sample, at most d_hi, from at most max(first, the gains); delta and first
    widened by the controller's float32 rounding (ulps of any command the bound gives, <= 2 vmax,
    with room)."""
    err = OBSERVER_ULPS * F32_ULP * 3.0 * vmax
    return float(dn(obs["delta"][0] - err)), float(up(obs["delta"][1] + err)), float(up(obs["first"] + err))


def up_bound(obs: dict, gain_rtol: float, pieces: dict, band: float, dt: float) -> float:
    """The proven bound of |v| on UP samples from the kept UP items ``pieces`` (gain: their
    theta1 K_r bound with the widening; mag: the largest |v| they hold; rate: inf s'; s_hi: the
    sample's s): W0 and the gains give V; whi passes V only by float32 drift, and from then on
    every command of the run is at least V (1 - 2^-23), held by the items reaching that far, whose
    least rate r > 0 bounds the rest of the run to N samples. inf where r is not > 0."""
    top = max(float(up(obs["w0"] * up(1.0 + gain_rtol))), float(np.max(pieces["gain"], initial=0.0)))
    high = pieces["mag"] >= dn(top * (1.0 - 2.0 * F32_ULP))  # V (1 - 2^-23), with room for the rounding of (whi / K_r) K_r
    if not high.any():
        return top
    per = float(dn(dt * float(np.min(pieces["rate"][high]))))  # the least rise of s per sample
    rise = float(up(max(0.0, float(np.max(pieces["s_hi"]))) + band))  # from above -band to the highest UP sample
    if not (per > 0 and rise / per < LEVELS_MAX):
        return math.inf
    n = math.floor(up(rise / per)) + 1
    return top * math.exp((n + 1) * 2.0 * F32_ULP) * (1.0 + 1e-12)  # (1 + 2^-22)^(n+1) <= exp((n+1) 2^-22); exp's rounding in the slack


def down_bounds(obs: dict, pieces: dict, n: int, width: float, dt: float, drop: float) -> np.ndarray:
    """Per column of x1 (``n`` columns, each at least ``width`` wide), the proven bound of |v| on
    a DOWN sample there, from the kept DOWN items ``pieces`` (col, mag: the largest |v| the item
    holds, rate: a lower bound of -s' over its period, r2: sup |x2| over it, gain: its theta2 K_l
    bound); inf where none is proven. ``drop``: the most s falls in a streak."""
    col, mag, rate = (np.asarray(pieces[k]) for k in ("col", "mag", "rate"))
    vmax = max(float(np.max(mag)), obs["first"])
    d_lo, d_hi, first = growth(obs, vmax)
    if not (d_lo > 0 and np.all(np.isfinite(mag)) and vmax / d_lo < LEVELS_MAX):
        return np.full(n, math.inf)
    level = np.floor(up(mag / d_lo)).astype(int)  # an item holds each m delta <= its mag (one level more is safe)
    at = np.full((n, int(level.max()) + 2), np.inf)
    np.minimum.at(at, (col, level), rate)
    psi = np.minimum.accumulate(at[:, ::-1], axis=1)[:, ::-1]  # psi[i, m]: the least rate in column i at m delta or beyond
    gain = np.full(n, first)
    np.maximum.at(gain, col, np.asarray(pieces["gain"], float))
    reach = float(up(dt * float(np.max(pieces["r2"]))))  # x1 moves at most this per period
    j_all = _longest(psi.min(axis=0, keepdims=True), dt, drop)[0]
    need, done = np.full(n, -math.inf), np.zeros(n, bool)
    psi_w, gain_w, held = psi.copy(), gain.copy(), -1  # the window's psi and gains; the longest streak an earlier window held
    for h in range(n):
        if h:  # the window i - h .. i + h
            for w, own, pick in ((psi_w, psi, np.minimum), (gain_w, gain, np.maximum)):
                w[h:] = pick(w[h:], own[:-h])  # column i - h
                w[:-h] = pick(w[:-h], own[h:])  # column i + h
        whole = (np.arange(n) - h <= 0) & (np.arange(n) + h >= n - 1)
        if reach == 0 or h == 0:  # a streak of j samples lies in its column (reach 0), or j = 0
            fits = math.inf if reach == 0 else 0
        else:
            fits = math.floor(dn(dn(h * width) / reach)) if math.isfinite(reach) else 0
        j = np.minimum(_longest(psi_w, dt, drop), np.where(whole, j_all, min(fits, j_all)))
        grow = ~done & (j > held)  # streaks longer than the earlier windows hold end in this one
        need = np.where(grow, np.maximum(need, up(gain_w + up(j * d_hi))), need)
        done |= whole
        held = min(fits, j_all)
        if done.all() or held >= j_all:
            break
    return need


def _longest(psi, dt: float, drop: float) -> np.ndarray:
    """Per row, the most samples j a streak can follow: the last j whose fall sum_{m<j} Ts psi(m),
    bounded below, is at most ``drop`` (psi = inf: no sample there, the fall ends the streak)."""
    t = np.where(np.isfinite(psi), dn(dt * np.where(np.isfinite(psi), psi, 0.0)), np.inf)
    t = np.minimum(t, 2.0 * drop + 1.0)  # a term past drop ends the streak anyway
    j = np.arange(1, t.shape[1] + 1)
    fall = dn(np.cumsum(t, axis=1) - j * 2.0**-52 * np.cumsum(np.abs(t), axis=1))  # the float sum's error bound
    fall = np.where(np.logical_or.accumulate(~np.isfinite(psi), axis=1), np.inf, fall)
    ok = np.concatenate([np.ones((t.shape[0], 1), bool), fall <= drop], axis=1)  # ok[:, j]: j samples may fall that little
    return t.shape[1] - np.argmax(ok[:, ::-1], axis=1)  # the last such j
