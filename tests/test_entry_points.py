"""The entry points share one keyword list: each option means the same everywhere, with
the same default and type, is keyword-only, and is documented in each docstring, so
that adding an option to one entry point and not the others (as `multistart` once
lacked `compress`) fails here. Where an entry point leaves an option out, the reason
is written below."""

import inspect

import pytest

import manifold_jax as mj

SHARED = ("solver", "max_steps", "throw", "adjoint", "has_aux", "options", "compress")
ENTRY_POINTS = [mj.minimise, mj.maximise, mj.least_squares, mj.batch_minimise, mj.multistart]
LEFT_OUT = {
    # A batch never raises: each problem reports its own `sol.result`.
    ("batch_minimise", "throw"),
    # Residuals are not compressed: the Gauss–Newton model is built from their Jacobian.
    ("least_squares", "compress"),
}
# least_squares also takes optimistix's least-squares solvers.
WIDER_TYPE = {("least_squares", "solver")}
REFERENCE = inspect.signature(mj.minimise).parameters


@pytest.mark.parametrize("entry", ENTRY_POINTS, ids=lambda f: f.__name__)
def test_the_shared_options_agree(entry):
    parameters = inspect.signature(entry).parameters
    for name in SHARED:
        if (entry.__name__, name) in LEFT_OUT:
            assert name not in parameters, f"{entry.__name__} now takes {name}: remove it from LEFT_OUT"
            continue
        assert name in parameters, f"{entry.__name__} lacks the shared option `{name}`"
        got, want = parameters[name], REFERENCE[name]
        assert got.kind is inspect.Parameter.KEYWORD_ONLY, f"{entry.__name__}({name}) is not keyword-only"
        assert got.default == want.default, f"{entry.__name__}({name}={got.default!r}), minimise has {want.default!r}"
        if (entry.__name__, name) not in WIDER_TYPE:
            assert got.annotation == want.annotation, (
                f"{entry.__name__}({name}: {got.annotation}) differs from minimise"
            )
        doc = entry.__doc__ or ""
        # Documented by name, or by "as for `minimise`", whose docstring names it (checked there).
        deferred = entry is not mj.minimise and "as for `minimise`" in doc
        assert f"`{name}`" in doc or deferred, f"{entry.__name__}'s docstring does not document `{name}`"
