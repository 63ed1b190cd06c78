"""More than one process: multi-controller JAX (docs/design.md section 9).

Every process runs the same program; :func:`initialize` connects them through
``jax.distributed.initialize`` before any JAX computation. The Monte Carlo, the sweeps and the
worst-case search then run unchanged: the draw axis spans the devices of every process, per-draw
results reach every process, and only process 0 (:func:`is_writer`) writes files. On a CPU the
collectives are gloo, so two processes on 127.0.0.1 work on one machine. Before that, processes
given a coordinator meet there on their own and then watch each other (``_peers``), so that a
missing or disagreeing process, or one that dies, ends the run with a one-line message.

Slurm: under ``srun`` with several tasks JAX reads the job's variables itself; a partial set of
``SLURM_*`` variables (an ``salloc`` shell, a one-task step) is not taken for a cluster, and
``detect=False`` turns detection off altogether.

Job arrays without jax.distributed: :func:`run_shard` runs one task's share of a Monte Carlo,
:func:`check_shard` checks a task's settings first, and :func:`merge_shards` merges the tasks'
folders into the one run's Report (docs/cluster.md).
"""

from __future__ import annotations

import atexit
import os
import sys

import jax

from ._devices import is_writer as is_writer
from ._peers import JoinError as JoinError, Watch, meet
from ._shards import check_shard as check_shard, merge_shards as merge_shards, run_shard as run_shard


def process_count() -> int:
    """How many processes run this program (1 unless jax.distributed is initialised)."""
    return jax.process_count()


SLURM = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
DEFAULT_TIMEOUT_S = 120


def under_slurm_step() -> bool:
    """True inside an ``srun`` step of more than one task (every variable JAX's detection reads)."""
    return all(v in os.environ for v in SLURM) and os.environ["SLURM_NTASKS"].isdigit() and int(os.environ["SLURM_NTASKS"]) > 1


def check_coordinator(coordinator: str) -> None:
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator={coordinator!r} is invalid: give HOST:PORT, e.g. 127.0.0.1:12355 or node001:12355")


_watch: Watch | None = None


def _stop(message: str) -> None:
    print(f"sandwich_jax: error: {message}", file=sys.stderr, flush=True)
    os._exit(1)


def leave(code: int) -> None:
    """Tell the other processes that this one ends with exit code ``code`` (0: finished, so not
    lost). Called with 0 at interpreter exit; call it before an ``os._exit``. A no-op in a single
    process."""
    if _watch is not None:
        _watch.leave(code)


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    detect: bool = True,
    timeout_s: int | None = None,
    settings: dict | None = None,
    on_lost=None,
) -> bool:
    """Join a multi-process run; True if one was joined, False to run as a single process.

    Explicit: ``coordinator`` "HOST:PORT" (process 0 listens there), ``num_processes`` N and this
    process's ``process_id`` in 0..N-1, all three or none. The processes first meet there on their
    own (``_peers``): JoinError, within about ``timeout_s``, if process 0 does not answer, a process
    does not come, or they disagree on N, on their ids or on ``settings`` (a dict of what must be
    equal in every process). While the run goes on, a process that dies makes the others call
    ``on_lost(message)`` at once (default: print the message and exit with code 1).

    Without the three, a Slurm step of several tasks is detected unless ``detect`` is False; its
    processes meet at the address JAX derives from the step (the first node, a port from the job id). ``timeout_s``: how long a process waits for
    the others to join, and how long a silent process is waited for before the run stops with an
    error (the heartbeat timeout); None: DEFAULT_TIMEOUT_S. Must be called before any JAX
    computation."""
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ValueError("coordinator, num_processes and process_id go together: give all three (or none, to detect Slurm)")
    timeout_s = DEFAULT_TIMEOUT_S if timeout_s is None else timeout_s
    if not (isinstance(timeout_s, int) and timeout_s >= 1):
        raise ValueError(f"timeout_s={timeout_s!r} is invalid: give whole seconds >= 1")
    timeouts = dict(initialization_timeout=timeout_s, heartbeat_timeout_seconds=timeout_s)
    # JAX's preemption service takes SIGTERM for a notice to checkpoint at a sync point, which this
    # package never reaches: the run went on as if nothing happened. Without it SIGTERM stops it.
    jax.config.update("jax_enable_preemption_service", False)
    if all(given):
        check_coordinator(coordinator)
        if not (isinstance(num_processes, int) and num_processes >= 1):
            raise ValueError(f"num_processes={num_processes!r} is invalid: give an integer >= 1")
        if not (isinstance(process_id, int) and 0 <= process_id < num_processes):
            raise ValueError(f"process_id={process_id!r} is invalid: use 0..{num_processes - 1} for {num_processes} processes")
        if num_processes == 1:
            return False
        _meet(coordinator, num_processes, process_id, settings, timeout_s, on_lost)
        jax.distributed.initialize(coordinator, num_processes, process_id, cluster_detection_method="deactivate", **timeouts)
        return True
    if detect and under_slurm_step():
        from jax._src.clusters import SlurmCluster  # JAX's own derivation: the first node, a port from the job id

        coordinator = SlurmCluster.get_coordinator_address(None, None)
        _meet(coordinator, int(os.environ["SLURM_NTASKS"]), int(os.environ["SLURM_PROCID"]), settings, timeout_s, on_lost)
        jax.distributed.initialize(cluster_detection_method="slurm", **timeouts)
        return True
    return False


def _meet(coordinator, num_processes, process_id, settings, timeout_s, on_lost) -> None:
    global _watch
    _watch = meet(coordinator, num_processes, process_id, settings or {}, timeout_s, on_lost or _stop)
    atexit.register(leave, 0)  # runs before JAX's own exit (atexit is last in, first out)
