"""sandwich_check: an independent checker of sandwich_jax's layer certificates (docs/design.md
section 13). It imports neither JAX nor any module of sandwich_jax; its arithmetic is its own
(``arith``: NumPy float64 with directed rounding, subnormals floored), its equations are the
paper's (``model``), and it re-derives every kept cell's one-period enclosure (``layer``).

``check(folder)`` reads ``certificate.json`` and ``certificate.npz`` (``Certificate.save``) and,
where the folder holds a margin's ``summary.json`` with a counterexample, that too. It checks:

0. the files: the format and version, the sha256 of the npz and of the JSON's own text; the band
   is eps^max (3.9)-(3.11) of the sensors' sets and each true set is the design set scaled by the
   spread (so a narrowed set or an edited band is caught even under a recomputed hash);
1-4. per box of P, the layer invariant (``layer``: X0 covered; s in the band over every kept
   cell's period, and for the adaptive theta (4.5) the file's command bounds, re-proven from the
   kept cells by ``adaptive``; the barrier lines' lemma; every image in kept cells, within the
   lines);
5. the boxes cover P(value) (each true parameter lies in some box);
6. the counterexample: its parameters lie in the sets at its knob value, its x0 in X0, and a
   float64 replay of the sampled loop with this package's own RK4 (``replay``: Theorem 3 or 4,
   the dead zone or the backlash) leaves the band after entering the layer;
7. for a bound on the probability of failure (status "bound", ``FailureProbability.save``):
   boxes 1-4 are checked for the certified boxes only, and the bound is at least the undecided
   boxes' exact mass under the uniform distribution on the true sets.

The checks run in the order 0, 5, 6, then 1-4 box by box, then 7 (the cheap ones before the
minutes of cell enclosures; a replay it cannot check is said only if nothing fails). It answers
with a ``Verdict`` (``holds`` True, or the first failure in words), raises ``BadInput`` for a
folder it cannot read, and says "cannot check" (``holds`` False) for a claim it has no equations
for: never "holds".
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import zipfile
from fractions import Fraction
from pathlib import Path

import numpy as np

from .arith import up
from .layer import Box
from .model import CannotCheck, Claim, Failed
from .replay import replay

FORMAT, VERSION = "sandwich_jax layer certificate", 1
__all__ = ["BadInput", "Verdict", "check"]


class BadInput(Exception):
    """No folder, no file, a file that is not a certificate, or another format version."""


@dataclasses.dataclass(frozen=True)
class Verdict:
    holds: bool
    message: str
    seconds: float


def _digest(doc: dict) -> str:
    body = {k: v for k, v in doc.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _read(folder):
    if not isinstance(folder, (str, os.PathLike)):
        raise BadInput(f"folder={folder!r} is invalid: give the path of the folder that holds certificate.json and certificate.npz")
    folder = Path(folder)
    if not folder.is_dir():
        raise BadInput(f"{folder} is not a folder: give the folder that holds certificate.json and certificate.npz")
    jpath, npath = folder / "certificate.json", folder / "certificate.npz"
    for p in (jpath, npath):
        if not p.is_file():
            raise BadInput(f"{p} is missing: Certificate.save(folder) writes certificate.json and certificate.npz")
    try:
        doc = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BadInput(f"{jpath} is not JSON ({e}): truncated or not a certificate") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BadInput(f"{jpath} is not a {FORMAT!r} file")
    if doc.get("version") != VERSION:
        raise BadInput(f"{jpath} has format version {doc.get('version')!r}; this checker reads version {VERSION}")
    data = npath.read_bytes()
    try:
        arrays = dict(np.load(npath, allow_pickle=False))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise BadInput(f"{npath} cannot be read ({e}): truncated or not a certificate") from None
    return folder, doc, data, arrays


def _flat(sets: dict) -> dict:
    """{flat name: (lo, hi)}: vector sets as name1, name2, ..."""
    out = {}
    for name, s in sets.items():
        lo, hi = np.atleast_1d(np.asarray(s["lo"], float)), np.atleast_1d(np.asarray(s["hi"], float))
        if np.ndim(s["lo"]) == 0:
            out[name] = (float(lo[0]), float(hi[0]))
        else:
            out.update({f"{name}{i + 1}": (float(a), float(b)) for i, (a, b) in enumerate(zip(lo, hi))})
    return out


def _outward(fr: Fraction, up: bool) -> float:
    """The float nearest the rational fr on its far side (at least fr for ``up``, at most otherwise)."""
    f = float(fr)
    if (Fraction(f) < fr) if up else (Fraction(f) > fr):
        f = float(np.nextafter(f, np.inf if up else -np.inf))
    return f


def _scaled(claim: Claim, spread: dict) -> dict:
    """P(value): each set nominal +- spread * radius, by flat name: (lo, hi) rounded outward from
    the exact rational ends (what the boxes must cover), and the window (lo, hi, lo_in, hi_in) of
    floats the file's own rounding of them may take (4 ulps)."""
    cover, window = {}, {}
    for name in claim.design:
        nom, rad, k = np.atleast_1d(claim.nominal[name]), np.atleast_1d(claim.radius[name]), spread.get(name, spread[""])
        names = [name] if np.ndim(claim.nominal[name]) == 0 else [f"{name}{i + 1}" for i in range(len(nom))]
        for i, n in enumerate(names):
            r = Fraction(float(rad[i])) * Fraction(k)
            a, b = Fraction(float(nom[i])) - r, Fraction(float(nom[i])) + r
            cover[n] = (_outward(a, False), _outward(b, True))
            err = 4 * float(np.spacing(abs(nom[i]) + abs(float(r))))
            window[n] = (float(a) - err, float(b) + err, float(a) + err, float(b) - err)
    return cover, window


def _covers(boxes, lo: dict, hi: dict, names) -> bool:
    """Whether the boxes (dicts lo/hi by flat name) cover the box [lo, hi]: split the box at a
    face of a box that cuts it, and recurse on each part with the boxes that meet it."""
    todo = [(dict(lo), dict(hi), list(boxes))]
    while todo:
        a, b, bs = todo.pop()
        bs = [x for x in bs if all(x["lo"][n] <= b[n] and x["hi"][n] >= a[n] for n in names)]
        if any(all(x["lo"][n] <= a[n] and x["hi"][n] >= b[n] for n in names) for x in bs):
            continue
        cut = next(((n, v) for x in bs for n in names for v in (x["lo"][n], x["hi"][n]) if a[n] < v < b[n]), None)
        if cut is None:
            return False
        n, v = cut
        todo += [(a, {**b, n: v}, bs), ({**a, n: v}, b, bs)]
    return True


def _mass(box: dict, sets: dict) -> Fraction:
    """The share of a box of P (lo, hi by flat name) under the uniform distribution on the true sets
    (independent coordinates), exact: a set of one value counts 1 where the box holds it."""
    m = Fraction(1)
    for n, (a, b) in sets.items():
        lo, hi = max(Fraction(box["lo"][n]), Fraction(a)), min(Fraction(box["hi"][n]), Fraction(b))
        m *= max(hi - lo, Fraction(0)) / (Fraction(b) - Fraction(a)) if b > a else Fraction(int(lo <= a <= hi))
    return m


def check(folder) -> Verdict:
    """Check the certificate in ``folder`` (and its margin's counterexample, if any)."""
    t0 = time.perf_counter()
    folder, doc, data, arrays = _read(folder)
    say = lambda ok, text: Verdict(ok, text, time.perf_counter() - t0)
    try:
        if doc.get("sha256") != _digest(doc):
            raise Failed("certificate.json's sha256 does not match its text: the file was edited")
        if doc.get("files", {}).get("certificate.npz") != hashlib.sha256(data).hexdigest():
            raise Failed("certificate.npz's sha256 is not the one certificate.json records: the arrays were edited")
        inputs = doc["inputs"]
        claim = Claim(inputs)
        lo, hi = claim.eps_max()
        if not (hi <= claim.band <= hi * (1 + 1e-12)):  # at least eps^max, and no wider than its rounding
            raise Failed(
                f"the band {claim.band!r} is not eps^max = sum c_i (b_r^max + b_l^max)_i (3.9)-(3.11) = [{lo!r}, {hi!r}] of the sensors' sets (check 0)"
            )
        if not claim.b1 >= float(up(hi / claim.c[0])):
            raise Failed(f"X0's |x1| bound b1 = {claim.b1!r} is below the layer's eps^max / c1 = {hi / claim.c[0]!r} (check 0)")
        spread = {"": float(inputs["spread"]), **{k: float(v) for k, v in inputs["spreads"].items()}}
        (target, window), sets = _scaled(claim, spread), _flat(inputs["sets"])
        for n, (a, b, a_in, b_in) in window.items():
            if n not in sets or not (a <= sets[n][0] <= a_in and b_in <= sets[n][1] <= b):
                raise Failed(
                    f"the set of {n}, {list(sets.get(n, ()))}, is not the design set scaled by {spread.get(n.rstrip('12'), spread[''])} (check 0)"
                )
        names = list(target)
        boxes = doc["boxes"]
        if not boxes:
            raise Failed("the certificate has no box of P (check 5)")
        bound = doc.get("status") == "bound"  # a probability bound: undecided boxes allowed, their mass is the bound
        proven = [b for b in boxes if b.get("status") == "certified"]
        undecided = [b for b in boxes if b.get("status") == "undecided"] if bound else []
        if len(proven) + len(undecided) < len(boxes):
            raise Failed("a box of P is not certified: the claim needs every box")
        if not _covers(boxes, {n: v[0] for n, v in target.items()}, {n: v[1] for n, v in target.items()}, names):
            raise Failed("the boxes do not cover P(value): some true parameter lies in no box (check 5)")
        summary = folder / "summary.json"
        margin = json.loads(summary.read_text()) if summary.is_file() else {}
        cex, unknown = "", None  # check 6 first: seconds, where checks 1-4 take minutes
        if margin.get("counterexample"):
            try:
                cex = replay(claim, margin)
            except CannotCheck as e:  # said only if checks 1-4 and 7 find no failure
                unknown = e
        cells = 0
        for i, box in enumerate(boxes):  # numbered as in the file
            if box.get("status") == "certified":
                cells += Box(claim, box, arrays, f"box {i + 1} of {len(boxes)}").check()
        levels = len({len(arrays[f"{b['arrays']}_x1_edges"]) for b in proven})
        scale = f"scaled by {spread['']:g}" + "".join(f", {k}'s by {v:g}" for k, v in inputs["spreads"].items())
        layer = (
            f"and every x0 with |x1| <= {claim.b1:.6g} and |s(x0)| <= eps(y(x0)), s stays in [-{claim.band:.6g}, {claim.band:.6g}] "
            f"at every later sample and between samples (dt = {claim.dt:g} s)"
        )
        if bound:
            mass = _outward(sum((_mass(b, sets) for b in undecided), Fraction(0)), True)
            if not mass <= float(doc["upper"]):
                raise Failed(f"the file's bound {doc['upper']!r} is below the undecided boxes' mass {mass!r} (check 7)")
            text = (
                f"holds: P(some x0 fails) <= {mass:.6g}, the mass of the {len(undecided)} undecided of {len(boxes)} box(es) "
                f"of P (p uniform in the design sets {scale}); {cells} kept cells on {levels} grid level(s) prove the other "
                f"{len(proven)}: for every parameter in them {layer}"
            )
        else:
            text = f"holds: {cells} kept cells on {levels} grid level(s), {len(boxes)} box(es) of P: for every parameter in the design sets {scale} {layer}"
        if unknown:
            raise unknown
        if cex:
            text += ", " + cex
    except CannotCheck as e:
        return say(False, f"cannot check: {e}")
    except Failed as e:
        return say(False, f"fails: {e}")
    except (KeyError, TypeError, ValueError, IndexError, ZeroDivisionError) as e:
        return say(False, f"fails: the certificate's inputs are malformed ({type(e).__name__}: {e})")
    return say(True, f"{text} ({time.perf_counter() - t0:.1f} s)")
