"""The 3×3 symmetric eigendecomposition under vmap: closed form against LAPACK.

    python benchmarks/eigh.py [--quick]

Prints µs per matrix (best of 9) and the relative reconstruction error
|VΛVᵀ − A|/|A| on random symmetric matrices plus degenerate ones.
"""

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from manifold_jax._eigh import _eigh_3x3

jax.config.update("jax_enable_x64", True)


def _matrices(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(n, 3, 3))
    a = a + np.swapaxes(a, 1, 2)
    q = np.linalg.qr(rng.normal(size=(4, 3, 3)))[0]
    special = [
        np.diag([1.0, 1.0, 2.0]),
        np.eye(3),
        np.zeros((3, 3)),
        np.ones((3, 3)),
        np.diag([1.0, 1 + 1e-9, 3.0]),
        q[0] @ np.diag([-1.0, 5.0, 5.0]) @ q[0].T,
        q[1] @ np.diag([1e-8, 1.0, 1e8]) @ q[1].T,
        q[2] @ np.diag([0.0, 0.0, 1.0]) @ q[2].T,
    ]
    a[: len(special)] = special
    return a


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    n = 2_000 if parser.parse_args().quick else 10_000
    a = jnp.asarray(_matrices(n))
    print(f"# {platform.processor() or platform.machine()}, {jax.device_count()} device(s), jax {jax.__version__}, float64, N={n}")
    print(f"{'method':10s} {'µs/matrix':>10s} {'max rel. error':>15s}")
    for name, fn in [("closed", _eigh_3x3), ("lapack", jnp.linalg.eigh)]:
        f = jax.jit(jax.vmap(fn))
        values, vectors = jax.block_until_ready(f(a))
        times = []
        for _ in range(9):
            start = time.perf_counter()
            jax.block_until_ready(f(a))
            times.append(time.perf_counter() - start)
        rebuilt = np.einsum("nij,nj,nkj->nik", vectors, values, vectors)
        scale = np.abs(np.asarray(a)).max(axis=(1, 2)) + np.finfo(float).tiny
        error = (np.abs(rebuilt - np.asarray(a)).max(axis=(1, 2)) / scale).max()
        print(f"{name:10s} {min(times) * 1e6 / n:10.3f} {error:15.1e}")


if __name__ == "__main__":
    main()
