"""The entry points share one list of solve keywords, so that none drifts from
`mj.minimise` (issue 26: `multistart` had no `compress`)."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import manifold_jax as mj

# Keywords of mj.minimise that an entry point legitimately lacks, and why.
_NOT_SHARED = {
    mj.batch_minimise: {"throw"},  # a batch never raises: one bad problem must not lose the others
}


def test_every_solve_keyword_of_minimise_is_taken_by_each_entry_point():
    shared = {name for name, p in inspect.signature(mj.minimise).parameters.items() if p.kind is p.KEYWORD_ONLY}
    for entry in (mj.maximise, mj.multistart, mj.batch_minimise):
        taken = set(inspect.signature(entry).parameters)
        missing = shared - taken - _NOT_SHARED.get(entry, set())
        assert not missing, f"{entry.__name__} lacks {sorted(missing)} of mj.minimise"


def _eq5(r, data):
    u, v = data
    return jnp.sum(jnp.sum(u * r.apply(v), axis=-1) ** 2)


@pytest.mark.slow
def test_multistart_compress_is_the_plain_answer():
    """compress=True reaches multistart (eq. 5 is a quartic of the quaternion): the
    maximum found is compress=False's, and the user's objective at the returned
    rotation is that value (eq. 5 has several maximisers, so values are compared)."""
    data = tuple(jax.random.normal(jax.random.key(0), (2, 20, 3)))
    plain = mj.multistart(_eq5, mj.SO3.covering(24), data, maximise=True, compress=False)
    compressed = mj.multistart(_eq5, mj.SO3.covering(24), data, maximise=True, compress=True)
    np.testing.assert_allclose(float(compressed.stats["value"]), float(plain.stats["value"]), rtol=1e-10)
    np.testing.assert_allclose(float(_eq5(compressed.value, data)), float(plain.stats["value"]), rtol=1e-10)
