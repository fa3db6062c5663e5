"""Eigendecompositions of 3×3 symmetric matrices under vmap: speed and accuracy.

    python benchmarks/eigh.py [--quick]

The trust-region step needs one per solver step. Compared: LAPACK `syevd`
(`jnp.linalg.eigh`, one call per matrix on CPU), the library's closed form
(`manifold_jax._solver._eigh.symmetric_eigh`: Eberly 2014, written entry by entry), and cyclic
Jacobi with a fixed number of sweeps (`jacobi_eigh` below, also entry by entry).
Accuracy on random matrices plus hard ones: multiples of I, double and near-double
eigenvalues (gaps 1e-16…1e-4), zero, rank-1, and scales 1e±30; errors in units of the
dtype's eps, relative to max|A|. Writes benchmarks/results/eigh[_quick].{json,png}.

Measured here in isolation only: the solvers' step with another eigensolver would need
the core edited (the step diagonalises the model itself, not through a field), so it
is not measured.
"""

from _common import (
    best_times,
    figure,
    jax,
    jnp,
    np,
    parse_args,
    print_table,
    random_rotations,
    save_figure,
    setup,
    write_json,
)
from jaxtyping import Array, Float

from manifold_jax._solver._eigh import symmetric_eigh as library_eigh


def _sweeps_for(dtype) -> int:
    # Cyclic Jacobi converges quadratically once the off-diagonal is below the
    # eigenvalue gaps. Measured on 10⁴ random symmetric 3×3 matrices: 3 sweeps left
    # 7e-6 relative error, 4 reached rounding in float64; in float32 3 reach ~60 eps
    # (this script prints the check on hard matrices too).
    return 4 if jnp.finfo(dtype).bits >= 64 else 3


def jacobi_eigh(
    matrix: Float[Array, "n n"], sweeps: int | None = None, sort: bool = True
) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """The eigendecomposition of a small symmetric matrix by `sweeps` cyclic Jacobi
    sweeps, eigenvalues ascending as `jnp.linalg.eigh` returns them.

    Every operation acts on one matrix entry at a time, so a vmapped call is a flat,
    branch-free sequence of elementwise operations over the batch.
    """
    n = matrix.shape[-1]
    sweeps = _sweeps_for(matrix.dtype) if sweeps is None else sweeps
    a = [[matrix[i, j] for j in range(n)] for i in range(n)]
    one, zero = jnp.ones_like(matrix[0, 0]), jnp.zeros_like(matrix[0, 0])
    v = [[one if i == j else zero for j in range(n)] for i in range(n)]
    for _ in range(sweeps):
        for p in range(n - 1):
            for q in range(p + 1, n):
                # The rotation that zeroes a[p][q] (Golub & Van Loan, Algorithm 8.5.1),
                # with the smaller of the two angles for stability.
                off = a[p][q]
                nonzero = off != 0
                theta = (a[q][q] - a[p][p]) / (2 * jnp.where(nonzero, off, 1))
                t = jnp.where(theta >= 0, 1.0, -1.0) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1))
                t = jnp.where(nonzero, t, 0).astype(matrix.dtype)
                c = jax.lax.rsqrt(t * t + 1)
                s = t * c
                for k in range(n):
                    a[k][p], a[k][q] = c * a[k][p] - s * a[k][q], s * a[k][p] + c * a[k][q]
                for k in range(n):
                    a[p][k], a[q][k] = c * a[p][k] - s * a[q][k], s * a[p][k] + c * a[q][k]
                for k in range(n):
                    v[k][p], v[k][q] = c * v[k][p] - s * v[k][q], s * v[k][p] + c * v[k][q]
    eigenvalues = jnp.stack([a[i][i] for i in range(n)])
    eigenvectors = jnp.stack([jnp.stack(row) for row in v])
    # Sorted by a gather: a compare-exchange network of `jnp.where`s was measured 6×
    # slower (XLA recomputes the chained selects in every consumer fusion).
    if sort:
        order = jnp.argsort(eigenvalues)
        eigenvalues, eigenvectors = eigenvalues[order], eigenvectors[:, order]
    return eigenvalues, eigenvectors


def hard_matrices(rng, count: int) -> np.ndarray:
    """Symmetric matrices on which eigensolvers break: near-repeated spectra and more."""
    q = random_rotations(rng, count)
    sets = []
    for gap in (0, 1e-16, 1e-12, 1e-8, 1e-4):
        for base in ([2, 2, 2], [-1, 3, 3], [-3, -3, 5]):
            d = np.array(base, float) + gap * rng.standard_normal((count, 3)) * (np.array(base) == base[1])
            sets.append(np.einsum("nij,nj,nkj->nik", q, d, q))
    a = rng.standard_normal((count, 3, 3))
    a = a + np.swapaxes(a, 1, 2)
    r = rng.standard_normal((count, 3))
    sets += [np.zeros((10, 3, 3)), np.tile(7 * np.eye(3), (10, 1, 1)), np.tile(np.diag([1.0, 2, 3]), (10, 1, 1))]
    sets += [1e30 * a, 1e-30 * a, np.einsum("ni,nj->nij", r, r)]
    hard = np.concatenate(sets)
    return 0.5 * (hard + np.swapaxes(hard, 1, 2))


def errors(eigh, matrices: np.ndarray, dtype) -> dict:
    a = jnp.asarray(matrices, dtype)
    values, vectors = jax.jit(jax.vmap(eigh))(a)
    values, vectors, a = (np.asarray(x, np.float64) for x in (values, vectors, a))
    eps = float(jnp.finfo(dtype).eps)
    scale = np.maximum(np.abs(a).max(axis=(1, 2)), np.finfo(np.float64).tiny)
    reconstruction = np.abs(np.einsum("nij,nj,nkj->nik", vectors, values, vectors) - a).max(axis=(1, 2)) / scale
    orthogonality = np.abs(np.einsum("nji,njk->nik", vectors, vectors) - np.eye(3)).max(axis=(1, 2))
    value_error = np.abs(values - np.linalg.eigvalsh(a)).max(axis=1) / scale
    return {
        "finite": bool(np.isfinite(values).all() and np.isfinite(vectors).all()),
        "reconstruction_eps": float(np.nanmax(reconstruction) / eps),
        "orthogonality_eps": float(np.nanmax(orthogonality) / eps),
        "eigenvalue_eps": float(np.nanmax(value_error) / eps),
        "ascending": bool(np.all(np.diff(values, axis=1) >= -8 * eps * scale[:, None])),
    }


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    n = 10_000
    info = setup("eigh", N=n)
    rng = np.random.default_rng(options.seed)
    a = rng.standard_normal((n, 3, 3))
    a = a + np.swapaxes(a, 1, 2)
    hard = hard_matrices(rng, 200 if options.quick else 2000)
    methods = {
        "LAPACK syevd (jnp.linalg.eigh)": jnp.linalg.eigh,
        "manifold_jax._solver._eigh (closed form)": library_eigh,
        "cyclic Jacobi": jacobi_eigh,
    }
    rows = []
    for dtype in (jnp.float64, jnp.float32):
        matrices = jnp.asarray(a, dtype)
        times = best_times(
            {name: (jax.jit(jax.vmap(fn)), (matrices,)) for name, fn in methods.items()}, repeats=options.repeats or 9
        )
        for name, fn in methods.items():
            random_errors = errors(fn, a, dtype)
            hard_errors = errors(fn, hard, dtype)
            rows.append(
                {
                    "method": name,
                    "dtype": dtype.__name__,
                    "us_per_matrix": times[name] / n * 1e6,
                    "x_lapack": times[name] / times["LAPACK syevd (jnp.linalg.eigh)"],
                    **{f"random_{k}": v for k, v in random_errors.items()},
                    **{f"hard_{k}": v for k, v in hard_errors.items()},
                }
            )
    print()
    print_table(
        rows,
        [
            ("method", "method", ""),
            ("dtype", "dtype", ""),
            ("us_per_matrix", "µs/matrix", "{:.3f}"),
            ("x_lapack", "×LAPACK", "{:.2f}"),
            ("random_reconstruction_eps", "rand |VΛVᵀ−A|/eps", "{:.1f}"),
            ("hard_reconstruction_eps", "hard |VΛVᵀ−A|/eps", "{:.1f}"),
            ("hard_orthogonality_eps", "hard |VᵀV−I|/eps", "{:.1f}"),
            ("hard_eigenvalue_eps", "hard λ err/eps", "{:.1f}"),
            ("hard_finite", "finite", ""),
            ("hard_ascending", "sorted", ""),
        ],
    )
    write_json("eigh", options.quick, {"setup": info, "rows": rows})

    plt = figure()
    fig, ax = plt.subplots(figsize=(7, 3))
    labels = [f"{r['method']} {r['dtype']}" for r in rows][::-1]
    ax.barh(labels, [r["us_per_matrix"] for r in rows][::-1])
    ax.set_xlabel("µs per 3×3 matrix, vmapped over 10⁴ (best of repeats)")
    ax.set_title(info["machine"], fontsize=8)
    save_figure(fig, "eigh", options.quick)


if __name__ == "__main__":
    main()
