"""Every Python code fence of README.md, docs/*.md and the library's docstrings runs as
written (issue 27), as a new user would run it: in a fresh namespace, with only the
imports the fence has, from JAX's default configuration, in an empty directory.

The tool is pytest-markdown-docs (`pytest --markdown-docs`): it collects the ```python
fences of Markdown files and of the docstrings of modules, classes and functions, and
runs each as its own test in a new module namespace. `tests/_examples_plugin.py` resets
what a namespace does not (JAX's global settings, the working directory, `HOME`). It
runs in a subprocess, since its collection needs the `--markdown-docs` option and paths
outside `tests/`; the same command by hand:

    PYTHONPATH=tests pytest --markdown-docs -p _examples_plugin README.md docs/*.md manifold_jax

Fences are plain code, not `>>>` sessions (pytest-markdown-docs runs a fence as a
script); a fence that should not run is marked ```python notest. Each run also checks
that every fence in its files was collected, so a fence the tool would skip (in a
property's docstring, say) fails here rather than going untested."""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Docstring fences known to fail, as node-id prefixes for --deselect (none today). An
# entry is a known defect to remove, not an exemption.
KNOWN_FAILING: tuple[str, ...] = ()

_FENCE = re.compile(r"^\s*```(?:python|python3|py)\s*$", re.MULTILINE)


def _fences(paths: list[Path]) -> int:
    return sum(len(_FENCE.findall(path.read_text(encoding="utf8"))) for path in paths)


def _known_failing(paths: list[Path]) -> list[str]:
    names = {path.relative_to(ROOT).as_posix() for path in paths}
    return [prefix for prefix in KNOWN_FAILING if prefix.split("::")[0] in names]


def _run(paths: list[Path], collect: list[Path] | None = None) -> None:
    """Run the fences of `paths` (collected from `collect`, default `paths`: a directory
    rather than its .py files, which pytest would also import as test modules)."""
    assert importlib.util.find_spec("pytest_markdown_docs") is not None, (
        "tests/test_examples.py needs pytest-markdown-docs: pip install -e '.[dev]'"
    )
    skipped = _known_failing(paths)
    expected = _fences(paths) - len(skipped)
    assert expected > 0
    command = [
        sys.executable, "-m", "pytest", "--markdown-docs", "-p", "_examples_plugin",
        "-p", "no:xdist", "-p", "no:cacheprovider", "-o", "addopts=", "-q", "-rfE",
        "--rootdir", str(ROOT),
        *[str(path.relative_to(ROOT)) for path in (paths if collect is None else collect)],
        *[f"--deselect={prefix}" for prefix in skipped],
    ]  # fmt: skip
    env = dict(os.environ)
    env.pop("PYTEST_ADDOPTS", None)  # the outer run's options (-n, say) are not the inner run's
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "tests"), env.get("PYTHONPATH")) if p)
    proc = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-20000:]
    passed = re.search(r"(\d+) passed", output)
    assert passed is not None and int(passed.group(1)) == expected, (
        f"{expected} fences in {[str(p.relative_to(ROOT)) for p in paths]}, but:\n{output[-5000:]}"
    )


@pytest.mark.slow
def test_markdown_examples():
    _run([ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])


@pytest.mark.slow
def test_docstring_examples():
    _run(sorted((ROOT / "manifold_jax").rglob("*.py")), collect=[ROOT / "manifold_jax"])


def test_known_failing_are_still_there():
    """Each KNOWN_FAILING entry names a docstring that still has a fence, so that a
    renamed or removed one is noticed and the entry dropped."""
    for prefix in KNOWN_FAILING:
        path, name = prefix.split("::")
        text = (ROOT / path).read_text(encoding="utf8")
        assert re.search(rf"^\s*(?:class|def) {re.escape(name)}\b", text, re.MULTILINE), prefix
