"""The certificate file of a layer certificate (docs/design.md section 13): what is claimed, with
every input of the claim, and the invariant that proves it, and nothing about how it was found.

``certificate.json`` holds the claim in words, its inputs (the plant, for a user's plant with
its h and g as jaxpr text, every set at the knob value
and as the controller knows it, the law's settings, dt, the band, X0 and the region) and per box
of P its status and the names of its arrays; ``certificate.npz`` holds the arrays: per box the grid
(edges along x1 and s), the kept cells, the barrier lines per column (``_reach._line``: per side k,
d, base, anchor) and, for the adaptive law (4.5), the command's bounds (on UP samples; on DOWN
samples per column). The JSON records the sha256 of the npz and of its own canonical text. A
proven bound on the probability of failure (``write_bound``) is the same file with status
"bound": its certified boxes as above, its undecided boxes by their ends alone, and the bound, at
least their mass. ``sandwich_check`` (a separate package: no JAX, no code of this one) checks the
pair.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._bounds import flat_params
from ._io import atomic_write_bytes, atomic_write_json
from ._period import CASE_TOL, GAIN_RTOL, Setup, is_adaptive, scaled_sets
from ._plant import Plant, _robot_h, _unit_gain
from ._version import __version__

FORMAT = "sandwich_jax layer certificate"
VERSION = 1
JSON, NPZ = "certificate.json", "certificate.npz"


def _num(v):
    a = np.asarray(v, float)
    return a.tolist() if a.ndim else float(a)


def equations(plant: Plant) -> dict | None:
    """h and g as the checker reads them: the text of their jaxprs ((x, pv) in float64, as the
    certificate evaluates the plant, pv the parameters in the order ``params``; the float32 law
    differs by its ``model``'s widening) with their constants' values; a
    hand-written ``Plant.bound`` by that fact alone (the law's h_M, g_m, g_M are then its own); None
    for the Section 5 robot's own functions, whose equations the checker has."""
    if plant.h is _robot_h and plant.g is _unit_gain:
        return None
    if plant.bound is not None:
        return {"bound": "hand-written"}
    names = [name for name, _ in plant.params]
    out = {"params": names}
    with jax.enable_x64(True):
        args = (jnp.zeros(plant.order, jnp.float64), jnp.zeros(len(names), jnp.float64))
        for key, fn in (("h", plant.h), ("g", plant.g)):
            closed = jax.make_jaxpr(flat_params(plant, fn))(*args)
            out[key] = {"jaxpr": str(closed), "consts": [np.asarray(c, float).tolist() for c in closed.consts]}
    return out


def claim_inputs(sts: Setup, region, b1: float, names, p_lo, p_hi, spread: float, spreads) -> dict:
    """Every input of a layer certificate's claim, JSON-ready: the controller's (design) sets, the
    true sets at the knob value, the law, the sensors' slopes, dt, the band eps^max, X0's |x1|
    bound b1, the grid's region and the flat coordinates of P (``_reach._coordinates``, rounded
    outward), with the law's float32 model (gains within ``gain_rtol``, cases within ``case_tol``)."""
    sc, law = sts.sc, sts.sc.controller
    unc = sc.uncertain_params()
    eq = equations(sc.plant)
    return {
        "plant": sc.plant.name,
        **({"equations": eq} if eq else {}),  # a user's plant: its h and g (the robot's files stay as they were)
        "order": sc.order,
        "actuator": sc.actuator.name,
        "controller": {"name": law.name, "theta": _num(law.theta), "theta_rule": law.theta_rule, "gain": law.gain},
        "c": _num(sc.c),
        "eta": float(sc.eta),
        "dt": float(sts.dt),
        "band": float(sts.eps_max),
        "b1": float(b1),
        "region": {"x1": [float(region.lo[0]), float(region.hi[0])], "x2": [float(region.lo[1]), float(region.hi[1])]},
        "m_r": _num(sc.sensors.m_r),
        "m_l": _num(sc.sensors.m_l),
        "design": {k: {"nominal": _num(u.nominal), "radius": _num(u.radius), "lo": _num(u.lo), "hi": _num(u.hi)} for k, u in unc.items()},
        "sets": {k: {"lo": _num(u.lo), "hi": _num(u.hi)} for k, u in scaled_sets(sc, spread, dict(spreads)).items()},
        "spread": float(spread),
        "spreads": dict(spreads),
        "coordinates": {"names": list(names), "lo": _num(p_lo), "hi": _num(p_hi)},
        "adaptive": is_adaptive(sc),  # the command bounds per column (v_down, v_up) are part of the invariant
        "model": {"gain_rtol": GAIN_RTOL, "case_tol": CASE_TOL},
    }


def digest(doc: dict) -> str:
    """The sha256 of the JSON document without its own ``sha256`` key (sorted keys, no spaces)."""
    body = {k: v for k, v in doc.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write(cert, folder) -> tuple[Path, Path]:
    """Write ``certificate.npz`` and then ``certificate.json`` of a certified layer certificate
    into ``folder`` (created; each file atomically): returns their paths."""
    if not cert.inputs or "reach" not in cert.cell_boxes:
        raise ValueError("only a certify_layer certificate has an invariant to write: sj.certify's one-step certificate has no file")
    if cert.status != "certified":
        raise ValueError(f"status={cert.status!r}: an undecided certificate proves nothing, so it has no file ({cert.reason})")
    coords = cert.inputs["coordinates"]
    leaves = cert.cell_boxes.get("boxes") or [
        {"box": {n: [a, b] for n, a, b in zip(coords["names"], coords["lo"], coords["hi"])}, **cert.cell_boxes}
    ]
    return _write(folder, {"claim": cert.claim(), "status": "certified"}, cert.inputs, leaves, [])


def write_bound(tiling: dict, claim: str, upper: float, folder) -> tuple[Path, Path]:
    """The same two files for a proven bound on the probability of failure (``_reach.uncertified_boxes``'
    tiling of P): the certified boxes with their invariants, the undecided ones by their ends
    alone, and ``upper`` (at least the undecided boxes' mass)."""
    names = tiling["inputs"]["coordinates"]["names"]
    ends = lambda t: {n: [float(a), float(b)] for n, a, b in zip(names, t["lo"], t["hi"])}
    lost = [i + 1 for i, t in enumerate(tiling["boxes"]) if t["status"] == "certified" and "invariant" not in t]
    if lost:  # certified in a run resumed from a state saved before the states kept their proofs
        raise ValueError(
            f"box(es) {lost} of {len(tiling['boxes'])} of P were certified without keeping their invariant (a state saved by an "
            "older sandwich_jax): rerun sj.failure_probability without that saved state to write a checkable file"
        )
    leaves = [{"box": ends(t), **t["invariant"]} for t in tiling["boxes"] if t["status"] == "certified"]
    undecided = [ends(t) for t in tiling["boxes"] if t["status"] != "certified"]
    return _write(folder, {"claim": claim, "status": "bound", "upper": float(upper)}, tiling["inputs"], leaves, undecided)


def _write(folder, head: dict, inputs: dict, leaves: list, undecided: list) -> tuple[Path, Path]:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays, boxes = {}, []
    for i, leaf in enumerate(leaves):
        key = f"box{i}"
        arrays[f"{key}_x1_edges"], arrays[f"{key}_s_edges"] = np.asarray(leaf["x1_edges"], float), np.asarray(leaf["s_edges"], float)
        arrays[f"{key}_kept"] = np.asarray(leaf["reach"], bool)
        if inputs["adaptive"]:  # (4.5): the command's bound on DOWN samples per column; a constant theta needs none
            arrays[f"{key}_v_down"] = np.asarray(leaf["v_down"], float)
        for side, name in ((1, "upper"), (-1, "lower")):
            for part in ("k", "d", "base", "anchor"):
                arrays[f"{key}_{name}_{part}"] = np.asarray(leaf["barriers"][side][part], float)
        boxes.append(
            {
                "lo": {n: float(v[0]) for n, v in leaf["box"].items()},
                "hi": {n: float(v[1]) for n, v in leaf["box"].items()},
                "status": "certified",
                **({"v_up": float(leaf["v_up"])} if inputs["adaptive"] else {}),
                "arrays": key,
            }
        )
    boxes += [
        {"lo": {n: v[0] for n, v in box.items()}, "hi": {n: v[1] for n, v in box.items()}, "status": "undecided"} for box in undecided
    ]
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "package": __version__,
        **head,
        "inputs": inputs,
        "boxes": boxes,
        "files": {NPZ: hashlib.sha256(data).hexdigest()},
    }
    doc["sha256"] = digest(doc)
    atomic_write_bytes(folder / NPZ, data)
    atomic_write_json(folder / JSON, doc)
    return folder / JSON, folder / NPZ
