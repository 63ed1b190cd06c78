"""Running experiments/montecarlo.py in a subprocess, sharing one JAX compilation cache per test
session: the CLI tests compile the same programs, and the cache halves each run after the first."""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "experiments" / "montecarlo.py"
_CACHE = tempfile.mkdtemp(prefix="sandwich-jax-test-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)


def cli_env(drop=(), **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(JAX_COMPILATION_CACHE_DIR=_CACHE, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **extra)
    return env


def cli_command(*args, script=CLI) -> list[str]:
    return [sys.executable, str(script), *map(str, args)]


def run_cli(*args, env=None, timeout=300, script=CLI):
    return subprocess.run(
        cli_command(*args, script=script), capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env or cli_env()
    )
