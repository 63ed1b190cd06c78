"""Command-line code shared by the experiment scripts: one-line errors with exit code 2 before any
work, clean exits on Ctrl-C and SIGTERM, the output folder checked and held, the run options of
those that run many Monte Carlos, and the multi-process and job-array options of all of them."""

from __future__ import annotations

import argparse
import collections.abc
import functools
import os
import pickle
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The library's built-in actuators (sj.ACTUATORS, a test keeps the two equal), here so that
# the options are parsed before JAX is imported.
ACTUATORS = ("backlash", "deadzone")

KNOBS = ("spread", "dt", "theta")  # the margin's built-in knobs (sandwich_jax.knobs.KNOBS, tested equal)


def actuators(choice: str) -> tuple[str, ...]:
    """The actuators of an --actuator choice: one of ACTUATORS, or "both"."""
    return ACTUATORS if choice == "both" else (choice,)


PAPER_DT = 1e-3  # the control period of Section 5, for the scripts without --dt


class UsageError(Exception):
    """A bad input: one line on stderr, exit code 2."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, ended like Ctrl-C (exit code 143 instead of 130)."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2, no usage dump
        message = re.sub(r"^argument (\S+): (?=\1)", "", message)  # "argument --n: --n must be ..." says --n once
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def parser(prog: str, doc: str) -> Parser:
    return Parser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def distinct(values: list, option: str) -> None:
    """A UsageError naming the first of ``values`` (an option with nargs) given twice."""
    seen = set()
    for v in values:
        if v in seen:
            raise UsageError(f"{option} gives {v:g} twice: give each value once")
        seen.add(v)


def number(kind, name, minimum=None, exclusive=True, below=None):
    """A finite number (an int may be written 1e6 or 10_000) above ``minimum`` (and below ``below``)."""
    what = "an integer" if kind is int else "a number"
    bound = "" if minimum is None else f" {'>' if exclusive else '>='} {minimum:g}"
    bound += "" if below is None else f"{' and' if bound else ''} < {below}"

    def parse(text):
        try:
            value = float(text.replace("_", ""))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {what}{bound}, got {text!r}") from None
        if kind is int:
            if not value.is_integer():
                raise argparse.ArgumentTypeError(f"{name} must be {what}{bound}, got {text!r}")
            value = int(value)
        elif value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number{bound}, got {text}")
        low = minimum is not None and (value <= minimum if exclusive else value < minimum)
        if low or (below is not None and value >= below):
            raise argparse.ArgumentTypeError(f"{name} must be{bound}, got {text}")
        return value

    return parse


def folder(name: str):
    """An output path: a name, not the empty string (which would mean the current folder)."""

    def parse(text):
        if not text.strip():
            raise argparse.ArgumentTypeError(f"{name} must name a folder, got {text!r} (use {name} . for the current folder)")
        return Path(text)

    return parse


def check_horizon(t_final: float, dt: float, substeps: int = 1, dt_option: bool = True) -> int:
    """The number of control steps, by the library's rule (``horizon_steps``: dt divides t_final,
    the steps fit the int32 counter) in the options' words. ``dt_option``: the script takes --dt
    (else dt is fixed and only --t-final is suggested)."""
    import sandwich_jax as sj

    period = "--dt" if dt_option else "the control period dt"
    try:
        return sj.SimConfig.horizon_steps(t_final, dt, substeps, names=("--t-final", period, "--substeps"), sep=" ", suggest_dt=dt_option)
    except ValueError as e:
        raise UsageError(str(e)) from None


def shown(path: Path) -> str:
    """``path`` as a line prints it: relative to the repository root when inside it (the default
    folders are absolute), else as given."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def check_writable(path: Path, what: str = "--out") -> None:
    """Refuse a folder this run could not create or write into, creating nothing (a refused run
    leaves no empty folders behind): the nearest existing folder above it takes a test file."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{what} {path} is not writable (a file, not a folder): choose a folder you can write to")
    above = path
    while not above.exists():
        above = above.parent
    try:
        if not above.is_dir():
            raise NotADirectoryError(20, "Not a directory")
        with tempfile.NamedTemporaryFile(dir=above, prefix=".write-test-"):
            pass
    except OSError as e:
        raise UsageError(f"{what} {path} is not writable ({e.strerror or e}): choose a folder you can write to") from None


def check_file(path: Path, what: str) -> None:
    """Refuse an output file this run could not write (a folder, or in a folder it cannot write)."""
    if path.is_dir():
        raise UsageError(f"{what} {path} is a folder: give a file name such as {path / 'bench.json'}")
    check_writable(path.parent, f"{what} folder")


_held: list = []  # the lock files of the folders this process writes, released by guarded()
_made: list = []  # the folders hold() created, removed again by guarded() if a bad input stops the run
_results: list = []  # where the complete results are, once written (for the line an interruption prints)


def hold(path: Path, what: str = "--out") -> None:
    """Take ``path`` for this run: a second run into the same folder at the same time is refused
    with one line instead of failing half-way through. The lock (flock on .NAME.lock beside the
    folder) goes with the process, also when it is killed; guarded() removes the file."""
    import fcntl  # here, not at the top: check.py imports this module and runs on any Python with NumPy

    path = path.resolve()
    _made.extend(reversed([p for p in path.parents if not p.exists()]))
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.parent / f".{path.name}.lock"
    while True:
        f = open(lock, "a")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise UsageError(f"{what} {path} is in use by another run right now: wait for it to finish, or choose another folder") from None
        try:
            if os.stat(lock).st_ino == os.fstat(f.fileno()).st_ino:  # not a file the run before removed on release
                break
        except FileNotFoundError:
            pass
        f.close()
    _held.append((lock, f))


def results_in(path: Path) -> None:
    """The results are complete in ``path`` from here on (only figures may follow)."""
    _results.append(path)


def figure(prog: str, path: Path, draw) -> None:
    """``draw(path)`` writes one figure; one that fails is reported on one line and never costs
    the results written before it."""
    try:
        draw(path)
    except Exception as e:
        err(f"{prog}: note: {path} was not written ({type(e).__name__}: {e}); the results are complete without it")


def _raise_terminated(signum, frame):
    raise Terminated


def in_worker(fn):
    """``fn()`` in a worker thread while the main thread waits, so that Ctrl-C or SIGTERM is seen at
    once at any stage, even inside a long XLA call (the main thread only sees signals)."""
    result, failure = [], []

    def work():
        try:
            result.append(fn())
        except BaseException as e:  # handed to the main thread
            failure.append(e)

    worker = threading.Thread(target=work, name="work", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.1)
    if failure:
        raise failure[0]
    return result[0]


_steps: list = []  # the Steps made by the script guarded() runs: what an interruption names as kept


class Steps(collections.abc.MutableMapping):
    """The finished steps of a long script, kept in ``OUT/partial/`` (one pickle each, written
    atomically) for one stamp (the options of ``args``, whose ``out`` is OUT; the package's code;
    JAX): an interrupted run keeps them and the same command resumes them; another stamp starts
    over. ``step(key, compute)`` returns the kept value of ``key`` or computes and keeps it; as a
    mapping (``key in step``, ``step[key]``, ``step[key] = value``) it is the ``keep`` of
    ``sj.margin`` and ``sj.failure_probability``; ``finished()`` removes the folder once the
    results are written. ``guarded`` names the steps kept when Ctrl-C comes."""

    def __init__(self, args: argparse.Namespace, sj):
        import jax

        self.options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        self.dir, self.sj, self.resumed = Path(args.out) / "partial", sj, 0
        self.stamp = {"options": self.options, "code": sj.io.code_version(), "jax": jax.__version__}
        _steps.append(self)
        stamp = self.dir / "stamp.pkl"
        try:
            same = pickle.loads(stamp.read_bytes()) == self.stamp
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ValueError):
            same = False
        if not same:
            shutil.rmtree(self.dir, ignore_errors=True)

    def kept(self) -> int:
        """The finished steps kept."""
        return len(list(self.dir.glob("step_*.pkl"))) if self.dir.is_dir() else 0

    def __contains__(self, key: str) -> bool:
        return (self.dir / f"step_{key}.pkl").is_file()

    def __getitem__(self, key: str):
        try:
            value = pickle.loads((self.dir / f"step_{key}.pkl").read_bytes())
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ValueError):
            raise KeyError(key) from None
        self.resumed += 1
        return value

    def __setitem__(self, key: str, value) -> None:
        if not (self.dir / "stamp.pkl").exists():
            self._write("stamp", self.stamp)
        self._write(f"step_{key}", value)

    def __delitem__(self, key: str) -> None:
        if key not in self:
            raise KeyError(key)
        (self.dir / f"step_{key}.pkl").unlink()

    def __iter__(self):
        return (p.stem.removeprefix("step_") for p in sorted(self.dir.glob("step_*.pkl")))

    def __len__(self) -> int:
        return self.kept()

    def __call__(self, key: str, compute):
        try:
            return self[key]
        except KeyError:
            pass
        self[key] = value = compute()
        return value

    def _write(self, name: str, value) -> None:
        self.sj.io.atomic_write_bytes(self.dir / f"{name}.pkl", pickle.dumps(value))

    def interrupted(self, prog: str) -> str | None:
        """The line an interruption prints, None when nothing was kept (``guarded``'s default)."""
        if not (done := self.kept()):
            return None
        return f"{prog}: interrupted: {done} finished step(s) kept in {shown(self.dir)}; rerun the same command to resume them"

    def finished(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def guarded(prog: str, body, interrupted=None) -> int:
    """Run ``body()`` (its exit code) with the exits every script shares: a UsageError is one line
    and exit code 2; Ctrl-C exits 130 and SIGTERM 143, each with one line (``interrupted()``, by
    default the finished steps kept by the body's ``Steps``; where it gives None: what was
    written); the folders held are released, and those made for a refused run removed."""
    _steps.clear()
    interrupted = interrupted or (lambda: _steps[-1].interrupted(prog) if _steps else None)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    refused = False
    try:
        return body()
    except UsageError as e:
        err(f"{prog}: error: {e}")
        refused = True
        return 2
    except KeyboardInterrupt as e:
        line = interrupted()
        if line is None:
            line = (
                f"{prog}: interrupted after its results were written to {shown(_results[-1])} (a figure may be missing)"
                if _results
                else f"{prog}: interrupted before its results were written: nothing written; rerun the same command"
            )
        err(newline() + line)
        return 143 if isinstance(e, Terminated) else 130
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        while _held:
            lock, f = _held.pop()
            lock.unlink(missing_ok=True)  # while still holding it: a run that opened it too sees another file and retries
            f.close()
        for path in reversed(_made) if refused else ():  # a refused run leaves no empty folders behind
            try:
                path.rmdir()
            except OSError:  # not empty: another run's, or this one's work
                pass
        _made.clear()
        _results.clear()


def newline() -> str:
    """A newline that ends a progress line redrawn on a terminal (none in a log)."""
    return "\n" if sys.stderr.isatty() else ""


def err(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def add_run_options(ap: argparse.ArgumentParser, out: str, n: int = 2000) -> None:
    ap.add_argument("--n", type=number(int, "--n", 0), default=n, help=f"draws per Monte Carlo, e.g. 2000 or 1e4 (default {n})")
    ap.add_argument("--t-final", type=number(float, "--t-final", 0), default=10.0, help="simulated time in s (default 10)")
    ap.add_argument(
        "--seed", type=number(int, "--seed", 0, exclusive=False, below=2**32), default=0, help="random seed: fixes every draw (default 0)"
    )
    ap.add_argument("--out", type=folder("--out"), default=ROOT / "results" / out, help=f"output folder (default results/{out}/)")


def check_run_options(args) -> None:
    """The shared run options against each other: --t-final a whole number of periods of PAPER_DT."""
    check_horizon(args.t_final, PAPER_DT, dt_option=False)


def check_draws(n: int):
    """``launch(check=...)`` of a script that runs Monte Carlos of ``n`` draws: the library's own
    limits (``sj.plan_montecarlo``: the int32 draw index; the memory of the run), before anything
    is compiled."""

    def check(sj):
        if problem := sj.plan_montecarlo(sj.paper_scenario("backlash"), n).memory_problem():
            raise ValueError(problem)

    return check


def _shard(text: str) -> tuple[int, int]:
    try:
        i, k = (int(part) for part in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard must be I/N (task I of N job-array tasks, e.g. 0/4), got {text!r}") from None
    if not 0 <= i < k:
        raise argparse.ArgumentTypeError(f"--shard={text} is invalid: give I/N with 0 <= I < N, e.g. 0/4 .. 3/4")
    return i, k


def add_cluster_options(ap: argparse.ArgumentParser, shard: bool = False) -> None:
    """The options of every experiment script for more than one process (docs/design.md section 9)
    and, with ``shard``, for one task of a job array."""
    from sandwich_jax.cluster import DEFAULT_TIMEOUT_S

    g = ap.add_argument_group("more than one process (docs/cluster.md)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="join a multi-process run whose process 0 listens at HOST:PORT")
    g.add_argument(
        "--num-processes", type=number(int, "--num-processes", 0), metavar="N", help="number of processes of the run (with --coordinator)"
    )
    g.add_argument(
        "--process-id",
        type=number(int, "--process-id", 0, exclusive=False),
        metavar="I",
        help="this process, 0..N-1 (with --coordinator); process 0 writes the files",
    )
    g.add_argument("--no-cluster-detect", action="store_true", help="run as one process even inside a Slurm step (srun)")
    g.add_argument(
        "--cluster-timeout",
        type=number(int, "--cluster-timeout", 0),
        metavar="S",
        help=f"seconds to wait for the other processes to join, or for a silent one before stopping (default {DEFAULT_TIMEOUT_S})",
    )
    if shard:
        g.add_argument(
            "--shard",
            type=_shard,
            metavar="I/N",
            help="job-array task I of N: run chunks I, I+N, ... into OUT as resumable partial results; combine with experiments/merge.py",
        )


def start_cluster(args, prog: str) -> int | None:
    """Join the multi-process run the options ask for (or a detected Slurm step), before any JAX
    computation. Returns 2 after a one-line message for bad options or a run that cannot be
    joined, else None. Every option but --process-id, --out and the spelling of --coordinator must
    be the same in every process."""
    from sandwich_jax import cluster

    own = ("process_id", "num_processes", "coordinator", "out")  # compared apart, or this process's own
    settings = {"script": prog, **{f"--{k.replace('_', '-')}": v for k, v in vars(args).items() if k not in own}}
    try:
        joined = cluster.initialize(
            args.coordinator,
            args.num_processes,
            args.process_id,
            detect=not args.no_cluster_detect,
            timeout_s=args.cluster_timeout,
            settings=settings,
            on_lost=functools.partial(_stop_once, prog),
        )
    except ValueError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # JoinError, or JaxRuntimeError: the coordinator did not answer within the timeout
        first = str(e).strip().splitlines()[0]
        print(f"{prog}: error: could not join the run at {args.coordinator or 'the Slurm step'}: {first}", file=sys.stderr)
        return 2
    if joined:
        sys.excepthook = _stop_without_barrier(prog)
    return None


_stopping = threading.Lock()


def _stop_once(prog: str, message: str) -> None:
    """The one line, once, that ends a process of a multi-process run which lost another: exit 1."""
    _stopping.acquire()  # a second caller waits here for the exit
    print(f"{prog}: error: {message}: rerun the same command in every process to resume from the saved chunks", file=sys.stderr)
    exit_process(1)


def _stop_without_barrier(prog: str):
    """An uncaught error in a multi-process run ends this process at once with a one-line message
    for a lost peer, instead of waiting out jax.distributed's shutdown barrier (which aborts after
    the heartbeat timeout) while the other processes wait for this one."""
    import jax

    def hook(kind, value, tb):
        if issubclass(kind, jax.errors.JaxRuntimeError):
            time.sleep(1.0)  # a collective failed: first let the watch name the process that stopped
            first = str(value).strip().splitlines()[0]
            _stop_once(prog, f"process {jax.process_index()} of {jax.process_count()} lost the others ({first})")
        sys.__excepthook__(kind, value, tb)
        exit_process(1)

    return hook


def launch(prog: str, args, run, out: Path | None = None, cluster: bool = True, check=None) -> int:
    """What every script does once its own options are checked: join the processes (``cluster``:
    the script takes the cluster options; a bad one or a run that cannot be joined exits 2), the
    checks that need the library (``check(sj)``: a ValueError is a bad input), hold ``out`` in the
    process that writes, then ``run(sj, writer)`` in a worker thread (its exit code)."""
    if cluster and (code := start_cluster(args, prog)) is not None:
        return code
    import sandwich_jax as sj

    try:
        if check is not None:
            check(sj)
    except ValueError as e:
        raise UsageError(str(e)) from None
    writer = sj.cluster.is_writer()  # more than one process: process 0 alone writes and prints
    if writer and out is not None:
        hold(out)
    return in_worker(lambda: run(sj, writer))


def exit_process(code: int) -> None:
    """End the process now with ``code`` (os._exit: also a worker thread still inside a simulation),
    first telling the other processes of a multi-process run whether this one finished (code 0)."""
    if (cluster := sys.modules.get("sandwich_jax.cluster")) is not None:
        cluster.leave(code)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
