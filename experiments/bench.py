#!/usr/bin/env python
"""Throughput of the Monte Carlo engine against a minimal hand-written kernel and the independent
NumPy reference, in one run.

Section 5 scenario (backlash, Theorem 4), RK4 one substep, float32 unless stated. Every row is
timed on a warm, already compiled program (compilation is reported separately), and the rows take
turns: each repetition runs every row once, so a change of load on a shared machine touches every
row alike; the median is reported, with the ratio to the engine without recording. The reference
rows: a minimal JAX kernel of the same loop (experiments/_kernel.py: the same plant, dead zones and
law, a hand-written bound, no observer, one metric) and the NumPy reference (tests/reference.py,
float64, vectorised over draws).

    python experiments/bench.py                 # the table (a few minutes on 2 cores)
    python experiments/bench.py --million       # also n = 1,000,000, chunked, with its peak memory

The proofs: ``--rows certificates`` times the layer certificate (``sj.certify_layer``, Ts = 1e-3)
at spread 1.0 and 1.2 for each actuator, ``--rows margins`` one spread margin per actuator
(``sj.margin`` with its default settings but no sensitivity rows), each in a fresh process after
a warm-up certificate that compiles the fixpoint's kernel (a margin's Monte Carlo and falsifier
compile inside its time). ``--baseline DIR`` (a checkout of other code, such as
``git worktree add /tmp/base HEAD~5``) runs every proof row under that code too, the two taking
turns, and prints the ratio; the throughput is in enclosures (the certificate's kept one-period
enclosures, its ``cells``) per wall-clock second and per CPU second. ``--rows probability`` times
``sj.failure_probability`` at spread 1.3 for each actuator (a 120 s branch and bound, then the
estimate from 20,000 stratified draws; its loop simulations are counted). ``--rows checks`` times the
independent checker (``sj.check_certificate``) on the file of the dead zone's certificate at
spread 1.2 and 1.248 (the margin's lower bound), with the prover's own time in the same process;
its enclosures per second count the prover's enclosures.

    python experiments/bench.py --rows certificates --baseline /tmp/base
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

from _args import (
    ACTUATORS,
    PAPER_DT,
    ROOT,
    UsageError,
    add_cluster_options,
    check_draws,
    check_file,
    check_horizon,
    exit_process,
    guarded,
    launch,
    number,
    parser,
)

PROG = "bench.py"
sys.path.insert(0, str(ROOT / "tests"))  # the NumPy reference lives with the tests


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _engine(sc, n, t_final, dtype="float32", envelope_points=0, **kw):
    """A timed call of the engine (``run_montecarlo``'s own simulation time and the CPU time of all
    its threads, the host's envelope statistics included when it records), warmed up:
    ``(call, compile seconds)``, ``call() -> (wall s, CPU s)``."""
    import jax

    import sandwich_jax as sj

    x64 = jax.enable_x64(True) if dtype == "float64" else contextlib.nullcontext()
    with x64:  # a float64 config is made (and checked) where float64 is on
        quiet = dict(config=sj.SimConfig(t_final=t_final, dtype=dtype), recording=sj.Recording(envelope_points, 0, 0), **kw)

    def call():
        with x64:
            timing = sj.run_montecarlo(sc, n, **quiet).timing
            return timing["simulate_s"], timing["simulate_cpu_s"]

    with x64:
        first = sj.run_montecarlo(sc, n, **quiet)  # compiles and warms up
    return call, first.timing["compile_s"]


def _kernel(sc, n, t_final):
    """A timed call of the minimal kernel on every device (experiments/_kernel.py)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from _kernel import compiled
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    import sandwich_jax as sj

    law = sj.paper_scenario("backlash", theta_rule="constant")  # no observer
    mesh = Mesh(np.asarray(jax.local_devices()), ("draws",))  # this process's devices: the kernel has no collectives
    spec = NamedSharding(mesh, P("draws"))
    n = -(-n // (16 * mesh.size)) * 16 * mesh.size  # as the engine's chunks
    p = jax.device_put(sj.maths.sample_true(jax.random.key(0), jnp.arange(n), law.uncertain_params()), spec)
    x0 = jax.device_put(jnp.tile(jnp.asarray(law.x0, jnp.float32), (n, 1)), spec)
    t = time.perf_counter()
    fn = compiled(law, int(round(t_final / PAPER_DT)), PAPER_DT, mesh, P("draws")).lower(p, x0).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(fn(p, x0))

    def call():
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(p, x0))
        return time.perf_counter() - t, time.process_time() - c

    return call, compile_s


def _reference_row(sc, n, t_final):
    import numpy as np
    from reference import simulate_reference

    import sandwich_jax as sj

    params = sj.run_montecarlo(sc, n, t_final=1e-3, recording=sj.Recording(0, 0, 0)).params
    t, c = time.perf_counter(), time.process_time()
    simulate_reference(sc, {k: v.astype(np.float64) for k, v in params.items()}, t_final=t_final, dt=1e-3)
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    work = n * int(round(t_final / 1e-3))
    return {
        "label": "NumPy reference (float64, vectorised)",
        "draws": n,
        "steps": work // n,
        "rate": work / dt,
        "rates": [work / dt],
        "cpu_rate": work / cpu,
    }


def _median(v):
    """The middle value (the upper one of an even count)."""
    return sorted(v)[len(v) // 2]


def _timed_rows(rows: dict, n: int, steps: int, reps: int) -> list[dict]:
    """Every row of ``rows`` ({label: (call, compile seconds)}) timed ``reps`` times, taking turns:
    the median rate per wall-clock second and per CPU second (of all threads: the work, which does
    not depend on the share of a loaded machine the row got)."""
    seconds = {label: [] for label in rows}
    for _ in range(reps):
        for label, (call, _) in rows.items():
            seconds[label].append(call())
    out = []
    for label, (_, compile_s) in rows.items():
        rates = sorted(n * steps / wall for wall, _ in seconds[label])
        cpu_rates = [n * steps / cpu for _, cpu in seconds[label]]
        out.append(
            {
                "label": label,
                "draws": n,
                "steps": steps,
                "rate": _median(rates),
                "rates": rates,
                "cpu_rate": _median(cpu_rates),
                "compile_s": compile_s,
            }
        )
    return out


PROOF_ROWS = {  # table: rows (label, "certificate" or "margin", actuator, spread or the margin's boxes: 0 its default)
    "certificates": [(f"certify_layer {act}, spread {k}", "certificate", act, k) for act in sorted(ACTUATORS) for k in (1.0, 1.2)],
    "margins": [(f"margin {act}, spread", "margin", act, 0) for act in sorted(ACTUATORS)],
    "checks": [(f"check deadzone, spread {k}", "check", "deadzone", k) for k in (1.2, 1.248)],
    "probability": [(f"failure_probability {act}, spread 1.3", "probability", act, 1.3) for act in sorted(ACTUATORS)],
}
_PROOF = """
import json, sys, time
import sandwich_jax as sj
what, act, arg = sys.argv[1], sys.argv[2], float(sys.argv[3])
sc = sj.paper_scenario(act)
sj.certify_layer(sc, dt=1e-3, spread=1.0)  # compiles the kernels
t, c = time.perf_counter(), time.process_time()
if what == "certificate":
    cert = sj.certify_layer(sc, dt=1e-3, spread=arg)
    out = {"status": cert.status, "cells": cert.cells}
elif what == "check":  # the prover's certificate, then the independent checker on its file
    import tempfile
    cert = sj.certify_layer(sc, dt=1e-3, spread=arg)
    prover = time.perf_counter() - t
    folder = tempfile.mkdtemp()
    cert.save(folder)
    t, c = time.perf_counter(), time.process_time()
    v = sj.check_certificate(folder)
    out = {"status": f"{'holds' if v.holds else 'fails'}, prover {prover:.1f} s", "cells": cert.cells}
elif what == "probability":  # the proven bound after a 120 s branch and bound, then the estimate
    res = sj.failure_probability(sc, arg, budget_s=120.0, draws=20_000)
    out = {"status": f"upper {res.upper:.2g}, estimate {res.estimate:.2g}", "cells": None, "simulations": res.simulations, "method": res.method}
else:
    if hasattr(sj, "MarginSettings"):  # boxes: the default ("auto"), or as given
        settings = {"settings": sj.MarginSettings(sensitivity=False, **({"boxes": int(arg)} if arg else {}))}
    else:  # a --baseline checkout from before the margin's settings object, whose default was 1 box
        settings = {"sensitivity": False, "boxes": int(arg) or 64}
    m = sj.margin(sc, knob="spread", **settings)
    out = {"status": f"{m.lower:.4g} .. {m.upper:.4g}", "cells": None}
print(json.dumps({**out, "wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c}))
"""


def _proof_run(code: Path, row) -> dict:
    """One proof row in a fresh process on the code of the checkout ``code``."""
    _, what, act, arg = row
    env = {**os.environ, "PYTHONPATH": str(code)}
    done = subprocess.run([sys.executable, "-c", _PROOF, what, act, str(arg)], cwd=code, env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"the proof row {row[0]!r} failed under {code}: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _proof_rows(kinds, reps: int, baseline: Path | None) -> list[dict]:
    """The proof rows, each run ``reps`` times on this code and on ``baseline``, taking turns:
    the median wall and CPU seconds; the status and enclosures of the first turn (a line whose
    baseline differs says so)."""
    codes = {"this code": ROOT, **({"baseline": baseline} if baseline else {})}
    rows = [row for kind in kinds for row in PROOF_ROWS[kind]]
    runs = {(row[0], name): [] for row in rows for name in codes}
    for rep in range(reps):
        for row in rows:
            for name, code in codes.items():
                runs[row[0], name].append(r := _proof_run(code, row))
                print(f"  turn {rep + 1}/{reps}: {row[0]} on {name}: {r['wall_s']:.1f} s, {r['status']}", flush=True)
    out = []
    for row in rows:
        entry = {"label": row[0]}
        for name in codes:
            got = runs[row[0], name]
            entry[name] = {**got[0], "wall_s": _median([g["wall_s"] for g in got]), "cpu_s": _median([g["cpu_s"] for g in got])}
        out.append(entry)
    return out


def _print_proofs(rows: list[dict]) -> None:
    base = "baseline" in rows[0]
    head = f"{'proof (Ts = 1e-3)':36s} {'status':>20s} {'enclosures':>11s} {'wall s':>7s} {'encl./s':>9s} {'encl./CPU s':>11s}"
    head += f" {'base s':>7s} {'x base':>6s}" if base else ""
    print(head)
    print("-" * len(head))
    for r in rows:
        new = r["this code"]
        cells = new["cells"]
        rate = f"{cells / new['wall_s']:9.3g} {cells / new['cpu_s']:11.3g}" if cells else f"{'':9s} {'':11s}"
        line = f"{r['label']:36s} {new['status']:>20s} {cells or '':>11} {new['wall_s']:7.1f} {rate}"
        if new.get("simulations"):
            line += f"  ({new['simulations']} loop simulations, {new['simulations'] / new['wall_s']:.3g} per s)"
        if base:
            old = r["baseline"]
            same = (
                "" if (old["status"], old["cells"]) == (new["status"], new["cells"]) else f"  (baseline: {old['status']}, {old['cells']})"
            )
            line += f" {old['wall_s']:7.1f} {old['wall_s'] / new['wall_s']:6.2f}{same}"
        print(line)


def _load() -> str:
    """The 1, 5 and 15 minute load averages: a shared machine's other work shows here."""
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def _million(n: int) -> dict:
    """n draws of the default run (envelopes on) in a fresh process: wall time and peak RSS."""
    code = (
        "import resource, time, sandwich_jax as sj\n"
        "t = time.perf_counter()\n"
        f"r = sj.run_montecarlo(sj.paper_scenario('backlash'), {n}, recording=sj.Recording(traces=0, worst=3))\n"
        "print(r.timing['draw_steps_per_s'], time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, r.counts()['violated'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return {"draws": n, "rate": float(out[0]), "wall_s": float(out[1]), "peak_rss_mb": float(out[2]), "violated": int(out[3])}


def main(argv=None) -> int:
    return guarded(PROG, lambda: _main(argv))


def _main(argv) -> int:
    ap = parser(PROG, __doc__)
    ap.add_argument("--n", type=number(int, "--n", 0), default=10000, help="draws per engine row, e.g. 1e4 (default 10000)")
    ap.add_argument(
        "--t-final", type=number(float, "--t-final", 0), default=10.0, help="simulated seconds per engine row (default 10, dt = 1e-3)"
    )
    ap.add_argument("--reps", type=number(int, "--reps", 0), default=3, help="timed turns of every row; the median is reported (default 3)")
    ap.add_argument("--million", action="store_true", help="also run 1,000,000 draws chunked and report the peak memory")
    ap.add_argument("--json", type=Path, help="also write the table as JSON")
    ap.add_argument(
        "--rows",
        type=_rows,
        default=("engine",),
        help="comma-separated tables: engine (the Monte Carlo rows), certificates, margins, checks, probability (default engine)",
    )
    ap.add_argument("--baseline", type=Path, help="a checkout of other code: every proof row also runs on it, taking turns")
    add_cluster_options(ap)
    args = ap.parse_args(argv)
    check_horizon(args.t_final, PAPER_DT, dt_option=False)
    if args.baseline is not None and args.rows == ("engine",):
        raise UsageError("--baseline compares the proof rows: give --rows certificates, margins or both")
    if args.baseline is not None and "checks" in args.rows:
        raise UsageError("--rows checks times the checker against the prover in one process: leave out --baseline")
    if args.baseline is not None and not (args.baseline / "sandwich_jax" / "__init__.py").is_file():
        raise UsageError(
            f"--baseline {args.baseline} holds no sandwich_jax package: give a checkout such as `git worktree add /tmp/base HEAD~1`"
        )
    if args.json is not None:
        check_file(args.json, "--json")
    return launch(PROG, args, lambda sj, writer: _run(args, sj, writer), args.json, check=check_draws(args.n))


BASELINE = "engine, no recording"
TABLES = ("engine", *PROOF_ROWS)


def _rows(text: str) -> tuple:
    kinds = tuple(k.strip() for k in text.split(","))
    bad = [k for k in kinds if k not in TABLES]
    if bad:
        raise argparse.ArgumentTypeError(f"--rows {text!r} is invalid: give a comma-separated choice of {', '.join(TABLES)}")
    return kinds


def _run(args, sj, writer: bool) -> int:
    import jax

    devices = sj.draw_devices()
    kinds = sorted({d.device_kind for d in devices})  # the engine assumes no CPU: say what it ran on
    result = {
        "machine": _cpu_model(),
        "cores": os.cpu_count(),
        "load_average": _load(),
        "jax": jax.__version__,
        "platform": devices[0].platform,
        "device_kinds": kinds,
        "processes": jax.process_count(),
        "devices": len(devices),
    }
    if writer:
        print(f"machine: {_cpu_model()}, {os.cpu_count()} cores; jax {jax.__version__}; load average {_load()}")
        print(f"platform: {devices[0].platform} ({', '.join(kinds)}), {len(devices)} device(s) in {jax.process_count()} process(es)")
    if "engine" in args.rows:
        result["rows"] = _engine_table(args, sj, devices, writer)
    proofs = [k for k in args.rows if k != "engine"]
    if proofs and writer:
        print(f"the proofs, median of {args.reps} turns{' against --baseline ' + str(args.baseline) if args.baseline else ''}:")
        result["proofs"] = _proof_rows(proofs, args.reps, args.baseline)
        _print_proofs(result["proofs"])
    if not writer:
        return 0
    print(f"peak resident memory of this benchmark process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    if args.million:
        m = _million(1_000_000)
        result["million"] = m
        print(
            f"n = 1,000,000 (chunked, envelopes on): {m['wall_s']:.0f} s wall, {m['rate']:.3g} draw-steps/s, "
            f"peak resident memory {m['peak_rss_mb']:.0f} MB, {m['violated']} violations"
        )
    if args.json:
        sj.io.atomic_write_json(args.json, result)
    return 0


def _engine_table(args, sj, devices, writer: bool) -> list[dict]:
    sc = sj.paper_scenario("backlash")
    n_dev = len(devices)
    n, t = args.n, args.t_final
    if writer:
        print(
            f"the engine rows: the NumPy reference, then 6 configurations compiled and warmed up, then {args.reps} timed turns ...",
            flush=True,
        )
    reference = _reference_row(sc, n, 1.0)
    rows = {
        BASELINE: _engine(sc, n, t),
        "engine, default recording (envelopes)": _engine(sc, n, t, envelope_points=250),
        "engine, float64": _engine(sc, n, t, "float64"),
        "engine, float64, default recording": _engine(sc, n, t, "float64", envelope_points=250),
        "engine, 1 device": _engine(sc, n, t, devices=1),
        "minimal kernel (hand bound, no observer, 1 metric)": _kernel(sc, n, t),
    }
    timed = [reference, *_timed_rows(rows, n, int(round(t / PAPER_DT)), args.reps)]
    if not writer:
        return timed
    base = next(r for r in timed if r["label"] == BASELINE)
    print(f"Section 5 backlash scenario, dt = 1e-3 s, {n} draws x {int(round(t / PAPER_DT))} steps, median of {args.reps} turns")
    print(f"(every row on all {n_dev} devices unless it says otherwise; the NumPy reference over 1,000 steps)")
    print("x no rec.: the rate over the engine's without recording, per wall-clock second and per CPU second")
    head = f"{'configuration':52s} {'draw-steps/s':>13s} {'x no rec.':>9s} {'(CPU)':>6s} {'x NumPy':>8s} {'compile s':>9s}"
    print(head)
    print("-" * len(head))
    for r in timed:
        compile_s = f"{r['compile_s']:9.2f}" if "compile_s" in r else f"{'':9s}"
        ratio, cpu_ratio = r["rate"] / base["rate"], r["cpu_rate"] / base["cpu_rate"]
        print(f"{r['label']:52s} {r['rate']:13.3g} {ratio:9.2f} {cpu_ratio:6.2f} {r['rate'] / reference['rate']:8.1f} {compile_s}")
    return timed


if __name__ == "__main__":
    exit_process(main())
