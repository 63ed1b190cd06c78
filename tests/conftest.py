"""Shared test setup. sandwich_jax is imported first so the CPU is split into one device per core.

Hypothesis runs derandomized by default, so a CI run is reproducible; HYPOTHESIS_PROFILE=explore
draws new random examples (and more of them) on every run.
"""

import os
import sys
from pathlib import Path

from hypothesis import HealthCheck, settings

# The experiment scripts import their sibling helpers (_args, montecarlo) as running them does.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import sandwich_jax  # noqa: F401  (device setup before any JAX computation)

settings.register_profile("default", max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
