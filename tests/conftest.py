"""Test configuration: float64 on, as the library itself never does; the command
line's persistent compilation cache off, since it is a process-wide setting that
in-process CLI tests would otherwise turn on for the rest of the suite; and
hypothesis derandomised, so that a run is reproducible: the property tests draw the
same examples on every machine (set `HYPOTHESIS_PROFILE=explore` to hunt with fresh
random examples instead)."""

import gc
import os

# The suite is dominated by XLA's compilation of many small solves, not by running
# them: LLVM's cheaper optimisation level compiles a quarter faster here and changes
# nothing the tests check (the code generated computes the same operations). Set
# before the backend starts; subprocesses (the CLI, the sharding test) inherit it.
# Tests that measure a user's process (its peak memory: unoptimised code holds more)
# start it with `USER_ENVIRONMENT`, the environment as it was before.
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
USER_ENVIRONMENT = dict(os.environ)
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("MANIFOLD_JAX_COMPILE_CACHE", "off")

# No deadline: the first example of a property test includes JAX's compilation.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config):
    # Two tiers. `pytest` runs the default one (pyproject's addopts carry
    # `-m "not slow"`), within the few minutes a suite on 2 cores should take; `pytest
    # -m slow` runs the rest, and CI (`.ci/run`) runs both, so nothing goes untested.
    # `pytest -m ""` runs everything at once. A test is marked slow when it took 3 s or
    # more, its compilation included, in a full run on 2 cores (`pytest -m "" --durations=0`);
    # the times of both tiers are in benchmarks/NOTES.md, "The test tiers". Whole
    # processes (the CLI's real SIGINTs, the notebooks, the distributed and sharded
    # solves) are all slow.
    config.addinivalue_line(
        "markers",
        "slow: a test that takes 3 s or more (compilation included): run by `pytest -m slow` and CI, not by default",
    )


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Each compiled XLA:CPU program keeps a few memory mappings of its code for as long as
    JAX caches it. A worker that runs half the suite compiles thousands of programs (one
    file with a property test alone holds about 10⁴ mappings), and at Linux's
    `vm.max_map_count` (65530 by default) the next compile dies with a segmentation fault
    inside XLA: twice in CI, in whichever test compiled next. A file's tests share its
    compiled functions; between files they are released."""
    yield
    jax.clear_caches()
    gc.collect()
