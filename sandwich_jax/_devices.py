"""Local devices for the draw axis: on a CPU host, one XLA device per core.

XLA shows all CPU cores as ONE device, and a vmapped scan then runs on about one core. Splitting the
host into one device per core and sharding the draws over them uses every core (measured: 2.35x on 2 cores; README, design section).
That split must happen before JAX initialises its backends, so ``import sandwich_jax`` requests it
(unless the user already chose a device count); if JAX was already initialised, the devices it
has are used.
"""

from __future__ import annotations

import os
import warnings

import jax
import numpy as np
from jax.sharding import Mesh

DRAWS = "draws"


def _user_chose_cpu_devices() -> bool:
    flags = os.environ.get("XLA_FLAGS", "")
    return "xla_force_host_platform_device_count" in flags or "JAX_NUM_CPU_DEVICES" in os.environ or jax.config.jax_num_cpu_devices != -1


def request_cpu_devices(n: int | None = None) -> None:
    """Ask for ``n`` CPU devices (default: one per core). A no-op once JAX is initialised."""
    if _user_chose_cpu_devices() and n is None:
        return
    try:
        jax.config.update("jax_num_cpu_devices", int(n or os.cpu_count() or 1))
    except RuntimeError:  # backends already initialised: keep what exists
        pass


def draw_devices(devices=None) -> list:
    """The devices the draw axis is sharded over: all local ones, the first ``devices`` of them, or
    an explicit list."""
    local = jax.local_devices()
    if devices is None:
        cores = os.cpu_count() or 1
        if len(local) == 1 and local[0].platform == "cpu" and cores > 1 and not _user_chose_cpu_devices():
            warnings.warn(
                f"JAX has one CPU device on this {cores}-core machine, so the draws run on about one core: "
                "import sandwich_jax before any other JAX computation to get one device per core",
                stacklevel=3,
            )
        return local
    if isinstance(devices, int):
        if not 1 <= devices <= len(local):
            raise ValueError(
                f"devices={devices} is invalid: this process has {len(local)} local device(s); use 1..{len(local)}"
                " (on a CPU, import sandwich_jax before any JAX computation to get one device per core)"
            )
        return local[:devices]
    return list(devices)


def draw_mesh(devices: list) -> Mesh:
    """A 1-d mesh over ``devices`` with the draw axis."""
    return Mesh(np.asarray(devices), (DRAWS,), axis_types=(jax.sharding.AxisType.Auto,))
