"""Running experiments/montecarlo.py in a subprocess. The subprocess inherits the session's JAX
compilation cache (conftest.py), so CLI runs compile a program once between them and the tests."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / "experiments" / "montecarlo.py"


def cli_env(drop=(), **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(extra)
    return env


def cli_command(*args, script=CLI) -> list[str]:
    return [sys.executable, str(script), *map(str, args)]


def run_cli(*args, env=None, timeout=300, script=CLI):
    return subprocess.run(
        cli_command(*args, script=script), capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env or cli_env()
    )


def run_main(main, *args, capsys) -> tuple[int, str, str]:
    """A script's ``main(argv)`` in this process: ``(exit code, stdout, stderr)``. The programs it
    compiles stay in memory for the next test of this process (a subprocess pays for the imports
    and the tracing again)."""
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:  # argparse
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err
