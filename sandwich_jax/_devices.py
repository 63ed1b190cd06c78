"""Devices for the draw axis, in one process or many (docs/design.md section 9).

On a CPU host XLA shows all cores as ONE device, and a vmapped scan then runs on about one core.
Splitting the host into one device per core and sharding the draws over them uses every core. That
split must happen before JAX initialises its backends, so ``import sandwich_jax`` requests it
(unless the user already chose a device count, or JAX will run on an accelerator); if JAX was
already initialised, the devices it has are used.

When ``jax.distributed`` is initialised (``sandwich_jax.cluster``), the draw axis spans the
devices of every process: each process feeds only the rows its own devices hold
(``make_array_from_process_local_data``), the per-draw results are all-gathered to every
process inside the compiled call, and process 0 alone writes files.
"""

from __future__ import annotations

import importlib.metadata
import os
import pkgutil
import warnings

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DRAWS = "draws"


def _user_chose_cpu_devices() -> bool:
    flags = os.environ.get("XLA_FLAGS", "")
    return "xla_force_host_platform_device_count" in flags or "JAX_NUM_CPU_DEVICES" in os.environ or jax.config.jax_num_cpu_devices != -1


def _cpu_is_the_backend() -> bool:
    """Whether JAX will compute on the CPU, decided without initialising it: JAX_PLATFORMS if set,
    else no accelerator plugin (CUDA, ROCm, TPU wheels register one under ``jax_plugins``)."""
    platforms = os.environ.get("JAX_PLATFORMS") or jax.config.jax_platforms
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    try:
        import jax_plugins

        if any(True for _ in pkgutil.iter_modules(jax_plugins.__path__)):
            return False
    except ImportError:
        pass
    return not importlib.metadata.entry_points(group="jax_plugins")


def request_cpu_devices(n: int | None = None) -> None:
    """Ask for ``n`` CPU devices (default: one per core, only when JAX computes on the CPU).
    A no-op once JAX is initialised."""
    if n is None and (_user_chose_cpu_devices() or not _cpu_is_the_backend()):
        return
    try:
        jax.config.update("jax_num_cpu_devices", int(n or os.cpu_count() or 1))
    except RuntimeError:  # backends already initialised: keep what exists
        pass


def _by_process() -> list[list]:
    """Every process's devices, process 0 first (a process's rows are then contiguous)."""
    groups = [[] for _ in range(jax.process_count())]
    for d in sorted(jax.devices(), key=lambda d: (d.process_index, d.id)):
        groups[d.process_index].append(d)
    return groups


def draw_devices(devices=None) -> list:
    """The devices the draw axis is sharded over: every device of every process, the first
    ``devices`` of each process, or an explicit list."""
    local = jax.local_devices()
    if devices is None:
        cores = os.cpu_count() or 1
        if len(local) == 1 and local[0].platform == "cpu" and cores > 1 and not _user_chose_cpu_devices():
            warnings.warn(
                f"JAX has one CPU device on this {cores}-core machine, so the draws run on about one core: "
                "import sandwich_jax before any other JAX computation to get one device per core",
                stacklevel=3,
            )
        return [d for group in _by_process() for d in group]
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= devices <= len(local):
            raise ValueError(
                f"devices={devices} is invalid: this process has {len(local)} local device(s); use 1..{len(local)}"
                " (on a CPU, import sandwich_jax before any JAX computation to get one device per core)"
            )
        return [d for group in _by_process() for d in group[:devices]]
    if isinstance(devices, (str, bytes)) or not hasattr(devices, "__iter__"):
        raise ValueError(f"devices={devices!r} is invalid: give a count of local devices, a list of JAX devices, or None (all)")
    return list(devices)


def draw_mesh(devices: list) -> Mesh:
    """A 1-d mesh over ``devices`` with the draw axis."""
    return Mesh(np.asarray(devices), (DRAWS,), axis_types=(jax.sharding.AxisType.Auto,))


def is_writer() -> bool:
    """True in the process that writes files: process 0 (the only one without jax.distributed)."""
    return jax.process_index() == 0


def to_global(sharding, host):
    """A global array of ``host`` (the same numpy array in every process) with ``sharding`` on its
    leading axis, each process feeding only the rows its own devices hold."""
    rows = [idx[0] for idx in sharding.addressable_devices_indices_map(host.shape).values()]
    lo = min(r.start or 0 for r in rows)
    hi = max(host.shape[0] if r.stop is None else r.stop for r in rows)
    return jax.make_array_from_process_local_data(sharding, host[lo:hi], host.shape)


def gathered(mesh: Mesh) -> NamedSharding | None:
    """The ``out_shardings`` of a compiled call over ``mesh``: when it spans several processes,
    replicated, so that XLA all-gathers every output inside the call (one collective launch, where
    ``process_allgather`` per output array took about 0.5 s per chunk on 2 CPU processes); else None
    (outputs stay where they were computed)."""
    spans = {d.process_index for d in mesh.devices.flat}
    return NamedSharding(mesh, P()) if len(spans) > 1 else None


def gather(tree):
    """Numpy copies of a tree of outputs of a call compiled with :func:`gathered`, complete in every process."""
    return jax.tree.map(np.asarray, tree)


def row_blocks(arr, m: int) -> list:
    """The first ``m`` rows of an output of a call compiled with :func:`gathered`, as numpy arrays of
    its distinct shards in row order. On the CPU they are views of XLA's buffers, not copies: a
    large output is read where it was computed instead of copied into fresh host memory."""
    blocks, rows = [], 0
    for shard in sorted(arr.addressable_shards, key=lambda sh: sh.index[0].start or 0):
        start = shard.index[0].start or 0
        if start == rows < m:  # the next rows (a replicated output's other copies start at 0 again)
            block = np.asarray(shard.data)[: m - rows]
            blocks.append(block)
            rows += len(block)
    if rows != m:
        raise RuntimeError(f"the shards of this process hold {rows} of the first {m} rows: gather the output instead")
    return blocks


def share_from_writer(blobs: list[bytes]) -> list[bytes]:
    """``blobs`` as process 0 has them, in every process (the other processes pass as many
    placeholders): how process 0 hands out what it alone read from disk, in two broadcasts."""
    if jax.process_count() == 1:
        return blobs
    sizes = multihost_utils.broadcast_one_to_all(np.array([len(b) if is_writer() else 0 for b in blobs], np.int32))
    if not sizes.sum():
        return [b""] * len(blobs)
    data = np.frombuffer(b"".join(blobs), np.uint8) if is_writer() else np.zeros(int(sizes.sum()), np.uint8)
    data = multihost_utils.broadcast_one_to_all(data).tobytes()
    ends = np.cumsum(sizes)
    return [data[end - size : end] for size, end in zip(sizes, ends)]
