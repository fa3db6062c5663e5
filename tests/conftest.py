"""Test configuration: float64 on, as the library itself never does; the command
line's persistent compilation cache off, since it is a process-wide setting that
in-process CLI tests would otherwise turn on for the rest of the suite; and
hypothesis derandomised, so that a run is reproducible: the property tests draw the
same examples on every machine (set `HYPOTHESIS_PROFILE=explore` to hunt with fresh
random examples instead)."""

import os

import jax
from hypothesis import settings

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("MANIFOLD_JAX_COMPILE_CACHE", "off")

# No deadline: the first example of a property test includes JAX's compilation.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
