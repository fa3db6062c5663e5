"""The pytest plugin of `tests/test_examples.py`'s inner run (`pytest --markdown-docs
-p _examples_plugin ...`): every code fence runs as a new user's script would.

pytest-markdown-docs already gives each fence a fresh module namespace, so a fence sees
only the names it imports or defines. What a namespace does not reset is the process's
state, which a new user's fresh interpreter would not have: JAX's global configuration
(a fence that turns on 64-bit mode or a compilation cache would change every later
fence), the working directory (fences write files) and `HOME` (`~/.cache`). Each fence
gets JAX's defaults back, runs in an empty temporary directory, and has its
configuration restored after it."""

import jax
import pytest

# The global settings that the README's fences change; each starts from JAX's default.
_DEFAULTS = {
    "jax_enable_x64": False,
    "jax_compilation_cache_dir": None,
    "jax_persistent_cache_min_compile_time_secs": 1.0,
}


@pytest.fixture(autouse=True)
def _as_a_new_user(tmp_path, monkeypatch):
    saved = {name: getattr(jax.config, name) for name in _DEFAULTS}
    for name, value in _DEFAULTS.items():
        jax.config.update(name, value)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path))
    yield
    for name, value in saved.items():
        jax.config.update(name, value)
