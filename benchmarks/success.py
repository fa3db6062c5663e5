"""Does `successful` mean the answer is right? Wahba fits where it once did not.

    python benchmarks/success.py

300 problems per row (10 pairs, noise 0.01, from the identity, `mj.batch_minimise` on
the user-written Σ w|u − R v|²): data scaled by 10^k (u and v together, so the cost
scales by 10^2k and the minimiser does not change), weights scaled by 1e-8 in float32,
nearly parallel pairs in float32, a float32 point with float64 data; and one objective
that is NaN beyond 0.45 rad of the identity, where the trust radius collapses. Each
row: solves reported successful, successful ones farther than the tolerance from the
float64 SVD, or, where the data leave a twist free to the working precision, above
the optimal cost by more than its rounding (wrong and successful: must be 0), and the
largest error among the successful. Ill-conditioned weights are in benchmarks/conditioning.py (they need a
40-digit oracle).
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from scipy.spatial.transform import Rotation

jax.config.update("jax_enable_x64", True)
# tests/wahba.py as tests.wahba: `wahba` alone is also benchmarks/wahba.py, which a type
# checker (and benchmarks/compile.py) finds first.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import manifold_jax as mj  # noqa: E402
from manifold_jax.objectives import wahba_uniqueness  # noqa: E402
from tests.wahba import angle_between, wahba_closed_form, wahba_cost, wahba_problems  # noqa: E402


def row(label, u, v, w, dtype, point_dtype=None):
    """A successful answer is wrong when it is farther than the tolerance from the SVD
    solution, or, where the data do not fix the rotation to the working precision
    (`wahba_uniqueness` below 100 eps: a twist is free), when its cost is above the
    optimum by more than the cost's rounding."""
    point_dtype = point_dtype or dtype
    y0 = mj.SO3.identity((u.shape[0],), dtype=point_dtype)
    sol = mj.batch_minimise(wahba_cost, y0, tuple(jnp.asarray(x, dtype) for x in (u, v, w)))
    optimum = wahba_closed_form(u, v, w)
    found = np.asarray(sol.value.as_matrix(), np.float64)
    error = angle_between(found, optimum)
    ok = np.asarray(sol.result == optx.RESULTS.successful)
    eps = max(np.finfo(dtype).eps, np.finfo(point_dtype).eps)
    # The promise (README, "What successful means"): within the step tolerance, or at
    # the rounding floor eps·cond(H), capped at √tolerance; doubled for the angle.
    step_tolerance = 1e-5 if eps > 1e-10 else 1e-10
    eigenvalues = np.linalg.eigvalsh(np.asarray(sol.stats["hessian"], np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(eigenvalues[:, 0] > 0, eigenvalues[:, -1] / eigenvalues[:, 0], np.inf)
    tolerance = 4 * (step_tolerance + np.minimum(eps * condition, np.sqrt(step_tolerance)))
    determined = np.asarray(wahba_uniqueness(u, v, w)) > 100 * eps
    cost = lambda r: np.sum(w * np.sum((u - np.einsum("nij,nkj->nki", r, v)) ** 2, axis=-1), axis=-1)
    excess = cost(found) - cost(optimum)
    wrong = np.where(determined, error > tolerance, excess > 100 * eps * np.sum(w * np.sum(u**2, -1), -1))
    worst = f"{error[ok & determined].max():.1e}" if (ok & determined).any() else "—"
    print(
        f"| {label} | {ok.sum()}/{len(ok)} | {(~determined).sum()} | {(ok & wrong).sum()} | {worst} |"
        f" {int(sol.stats['num_steps'].max())} |"
    )


def main():
    print(
        "| case | successful | twist free | wrong and successful | largest error (successful, determined) | most steps |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    u, v, w = wahba_problems(300, 10, seed=1)
    for scale, dtype in [
        (1e-4, jnp.float32),
        (1e-8, jnp.float32),
        (1e4, jnp.float32),
        (1e-100, jnp.float64),
        (1e100, jnp.float64),
        (1e150, jnp.float64),
    ]:
        row(f"u, v × {scale:g}, {jnp.dtype(dtype).name}", u * scale, v * scale, w, dtype)
    row("weights × 1e-8, float32", u, v, w * 1e-8, jnp.float32)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 1, 3))
    parallel = np.concatenate([a, a + 1e-2 * rng.normal(size=a.shape)], axis=1)
    turned = np.einsum("nij,nkj->nki", Rotation.random(300, random_state=4).as_matrix(), parallel)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    row("two pairs 1e-2 rad apart, float32", turned, parallel, np.ones((300, 2)), jnp.float32)
    row("float32 point, float64 data", u, v, w, jnp.float64, jnp.float32)
    nan_beyond = lambda r, d: jnp.where(r.wxyz[0] > 0.975, wahba_cost(r, d), jnp.nan)
    data = tuple(jnp.asarray(x[:50]) for x in (u, v, w))
    sol = jax.vmap(lambda d: mj.minimise(nan_beyond, mj.SO3.identity(), d, throw=False))(data)
    far = angle_between(wahba_closed_form(u[:50], v[:50], w[:50]), np.eye(3)) > 0.6
    ok = np.asarray(sol.result == optx.RESULTS.successful)
    print(
        f"| NaN beyond 0.45 rad, optimum farther (of 50) | {ok[far].sum()}/{far.sum()} | 0 | {ok[far].sum()} | — | {int(sol.stats['num_steps'].max())} |"
    )


if __name__ == "__main__":
    main()
