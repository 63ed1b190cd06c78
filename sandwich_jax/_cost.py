"""What a Monte Carlo run will cost, projected before it starts: peak memory, disk (its chunk
checkpoints and its files) and time (docs/cli.md). ``run_montecarlo`` refuses a run whose
memory is not there (``MonteCarloSettings.memory_problem``), and so does every script first; the scripts also refuse or warn
on disk and time; a Python user can ask the same before a long run.

The constants were measured on the project's 2-core machine: draw-steps/s per device, resident
bytes per draw (results on the host) and per draw of a chunk (its recorded envelope signals and
their reduction), the fixed part; on disk, bytes per draw of a saved chunk (its per-draw arrays
and true parameters; draws.npz holds the same, compressed), bytes of the envelope statistics in
every chunk and in draws.npz, and of the figures, report and summary.
"""

from __future__ import annotations

from pathlib import Path

from ._config import check_int

RATE_PER_DEVICE = {"float32": 3.0e7, "float64": 1.5e7}
HOST_BYTES_PER_DRAW = {"float32": 400, "float64": 700}
CHUNK_BYTES_PER_DRAW = {"float32": 20_000, "float64": 30_000}
BASE_BYTES = 700e6
DISK_BYTES_PER_DRAW = {"float32": 120, "float64": 200}
ENVELOPE_DISK_BYTES = 64_000
FILES_DISK_BYTES = 1e6


def projected_cost(n: int, chunk: int, n_steps: int, substeps: int = 1, dtype: str = "float32", devices: int = 1, runs: int = 1) -> dict:
    """``{"memory", "disk", "time"}`` (bytes, bytes, seconds) of ``runs`` Monte Carlos of ``n``
    draws in chunks of ``chunk``, ``n_steps`` samples of ``substeps`` RK4 steps each, on
    ``devices`` devices: the peak memory of one, the disk of all (the chunks of the one running,
    the files of each) and the time of all."""
    if dtype not in RATE_PER_DEVICE:
        raise ValueError(f"dtype={dtype!r} is invalid: use one of {tuple(RATE_PER_DEVICE)}")
    for name, v in (("n", n), ("chunk", chunk), ("n_steps", n_steps), ("substeps", substeps), ("devices", devices), ("runs", runs)):
        check_int(name, v)
    # Each extra RK4 substep costs about 1.2 steps (measured: 4 substeps ran 4.6x slower than 1).
    rate = RATE_PER_DEVICE[dtype] * devices / (1 + 1.2 * (substeps - 1))
    return {
        "memory": BASE_BYTES + n * HOST_BYTES_PER_DRAW[dtype] + chunk * CHUNK_BYTES_PER_DRAW[dtype],
        "disk": n * DISK_BYTES_PER_DRAW[dtype]
        + -(-n // chunk) * ENVELOPE_DISK_BYTES
        + runs * (n * DISK_BYTES_PER_DRAW[dtype] + ENVELOPE_DISK_BYTES + FILES_DISK_BYTES),
        "time": runs * (n * n_steps / rate + 5.0),  # plus compilation, traces and figures
    }


MEMORY_SHARE = 0.8  # of the memory available now, the most a run may plan to hold


def memory_available() -> float | None:
    """Bytes of memory available now (Linux's MemAvailable), None where it is not known."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def fmt_bytes(b: float) -> str:
    return f"{b / 1e9:.3g} GB" if b >= 1e9 else f"{b / 1e6:.3g} MB"


def memory_problem(n: int, chunk: int, n_steps: int, substeps: int, dtype: str, devices: int) -> str | None:
    """Why a Monte Carlo of ``n`` draws in chunks of ``chunk`` cannot run in the memory available
    now (more than ``MEMORY_SHARE`` of it), or None."""
    need, avail = projected_cost(n, chunk, n_steps, substeps, dtype, devices)["memory"], memory_available()
    if avail is None or need <= MEMORY_SHARE * avail:
        return None
    return (
        f"n={n} needs about {fmt_bytes(need)} of memory and {fmt_bytes(avail)} is available (a run may plan "
        f"{MEMORY_SHARE:.0%} of it): lower n or chunk_size"
    )
