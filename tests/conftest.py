"""Shared test setup. sandwich_jax is imported first so the CPU is split into one device per core.

Compiled programs are shared between tests: the first process (the xdist controller) makes one
XLA compilation cache for the session, which every worker and every CLI subprocess inherits through
JAX_COMPILATION_CACHE_DIR, so a program that two tests (or two scripts) compile alike is compiled
once. The cache holds executables only, so a hit runs the same program as a fresh compile. It is
removed at the end; a JAX_COMPILATION_CACHE_DIR set by the caller is used and kept.

The tests compile with LLVM's optimisation level 1 (XLA_FLAGS, inherited by the subprocesses too)
unless the caller chose a level: about a quarter less compile time, which is most of the suite's
CPU time. On the CPU it gives the same bits as the default level, and a test holds the code to
that: ``test_fingerprint.py``'s bit-for-bit test recomputes draws of the committed main job,
which ``experiments/montecarlo.py`` wrote at the default level.

SANDWICH_CHECK_EVERY=log.jsonl runs every certified layer certificate a test makes through the
independent checker (tests/check_every.py).

Hypothesis runs derandomized by default, so a CI run is reproducible; HYPOTHESIS_PROFILE=explore
draws new random examples (and more of them) on every run.
"""

import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# The experiment scripts import their sibling helpers (_args, montecarlo) as running them does.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="sandwich_jax_tests_xla_")
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
else:
    _OWN_CACHE = None

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1").strip()

import sandwich_jax  # noqa: F401  (device setup before any JAX computation)

if os.environ.get("SANDWICH_CHECK_EVERY"):  # every certified layer certificate through the checker (tests/check_every.py)
    import check_every

    check_every.install(Path(os.environ["SANDWICH_CHECK_EVERY"]).resolve())

settings.register_profile("default", max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the process that made the cache removes it
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook, which reads the groups in xdist < 3.9
def pytest_collection_modifyitems(config, items):
    """The tests of a module that share one of its module-scoped fixtures (a certificate, a run)
    go to one xdist worker (``--dist loadgroup``), so that the fixture is computed once, not once
    per worker that happens to draw one of its tests."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        shared = [n for n, defs in (info.name2fixturedefs.items() if info else ()) if defs and defs[-1].scope == "module"]
        if shared:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
