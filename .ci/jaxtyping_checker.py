"""jaxtyping's run-time checks of the library's annotations, over a subset of the tests.

    python .ci/jaxtyping_checker.py                 # the subset below
    python .ci/jaxtyping_checker.py tests/test_so3.py -x

runs pytest with `--jaxtyping-packages=manifold_jax,jaxtyping_checker.typechecker`, as
optimistix runs its tests with `--jaxtyping-packages=optimistix,beartype.beartype(...)`:
every function and `eqx.Module` of `manifold_jax` is checked, at each call, against its
shape and dtype annotations (`Float[Array, "*batch 4"]` and the like; `*#batch` where
arrays broadcast), with the axis names bound consistently across one call.

The checker is beartype, checking every element of containers (`BeartypeStrategy.On`,
as optimistix does, so a run is deterministic), with `typing.Self` checked as `Any`:
plain beartype refuses `Self` on a method unless the whole class is decorated
(`AbstractManifold.retract -> Self`), and jaxtyping's import hook decorates methods one
by one. And optimistix's `implicit_jvp` is let see through jaxtyping's wrappers
(`_allow_checked_global_functions`).

The subset (`_TESTS`) exercises the annotated code directly: SO(3) and the quaternion
algebra with broadcasting batches, every manifold's chart under the invariant harness
(tests/invariants.py, which builds points from JAX arrays as the fields' `Float[Array,
...]` require) and SE3, S2 and Line3 against NumPy, the 3×3 eigensolver, the robust
losses and the robust and graduated solves through the implicit adjoint; small enough
for CI (the checks make every call slower; test_manifolds, with its many compilations,
is the longest). Tests that pass malformed input on purpose, to check the library's
own error message, are deselected (`_DESELECT`): the annotation refuses such input
first, which is the point of it; so are the two slowest.
"""

import pathlib
import sys
import typing

from beartype import BeartypeConf, BeartypeStrategy, FrozenDict, beartype

typechecker = beartype(
    conf=BeartypeConf(strategy=BeartypeStrategy.On, hint_overrides=FrozenDict({typing.Self: typing.Any}))
)


def _allow_checked_global_functions() -> None:
    """optimistix's `implicit_jvp` asserts that the functions it is given are global
    (`types.FunctionType` without a closure), so that they close over no traced array.
    The import hook wraps every function of `manifold_jax` (`_adjoint._solve_in_chart`
    among them) in a closure over the original and the checker, and no solve would run;
    the assertion is applied to the function inside the wrapper instead."""
    import optimistix._ad as ad

    is_global = getattr(ad, "_is_global_function", None)
    if is_global is None:  # a later optimistix: nothing to adapt
        return

    def is_global_function(x) -> bool:
        while hasattr(x, "__wrapped__"):
            x = x.__wrapped__
        return is_global(x)

    ad._is_global_function = is_global_function


if __name__ != "__main__":  # imported by the hook; the script itself must not import jax before pytest
    _allow_checked_global_functions()

_ROOT = pathlib.Path(__file__).resolve().parent.parent
_TESTS = [
    "tests/test_so3.py",
    "tests/test_manifolds.py",
    "tests/test_eigh.py",
    "tests/test_losses.py",
]
_DESELECT = [
    # Wrong shapes on purpose: the annotations refuse them before the library's message.
    "tests/test_so3.py::test_from_quaternion_refuses_bad_input",
    "tests/test_so3.py::test_from_matrix_refuses_or_projects_non_rotations",
    "tests/test_manifolds.py::test_se3_from_matrix_refuses_and_projects",
    "tests/test_manifolds.py::test_s2_refuses",
    # Many solves each (graduated stages, derivatives under jit and vmap): the slowest
    # under the checks, while the robust solves through the adjoint stay in.
    "tests/test_losses.py::test_graduated_recovers_the_truth_under_vmap_and_jit",
    "tests/test_losses.py::test_derivative_through_a_robust_solve",
]


def main(argv: list[str]) -> int:
    import pytest

    # The import hook names this module; make it importable however the script is run.
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    # Test paths (and pytest options) on the command line replace the subset; the
    # deselected tests stay deselected.
    tests = argv if any(not arg.startswith("-") for arg in argv) else [*_TESTS, *argv]
    args = [*tests, *(f"--deselect={test}" for test in _DESELECT)]
    # In this process (no xdist workers): the import hook and the path above are its own.
    return pytest.main(
        [
            "-q",
            "-p",
            "no:cacheprovider",
            "-n",
            "0",
            # The whole subset, its slow tests too (not the default tier's `-m "not slow"`).
            "-m",
            "",
            "--jaxtyping-packages=manifold_jax,jaxtyping_checker.typechecker",
            *args,
        ],
    )


if __name__ == "__main__":
    import os

    os.chdir(_ROOT)
    sys.exit(main(sys.argv[1:]))
