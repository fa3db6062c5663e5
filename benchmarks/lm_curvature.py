"""LM with a non-convex robust loss: Ceres' curvature term, or the full one where it is
positive definite. Step counts and recovery rates, not timings (deterministic).

    python benchmarks/lm_curvature.py [--quick]

`mj.LevenbergMarquardt`'s model of ½Σρ(|rᵢ|²) is Ceres' corrected Gauss–Newton one,
ρ'JᵀJ + 2 max(ρ'', 0)(Jᵀr)(Jᵀr)ᵀ per block (`_least_squares._gauss_newton_model`): it
drops the negative ρ'' of inliers leaving the quadratic region, so near some minima it
overstates the curvature and LM converges linearly, up to `max_steps`. The variant
here keeps every ρ'' wherever that full term is positive definite (a Cholesky test),
and Ceres' term elsewhere. Both run on robust.py's problems (20 unit pairs, noise
0.01, the first 20 % / 50 % of the u replaced by random unit vectors, from the
identity, float64, N = 2000; `--quick` 300), with `loss=` alone and with
`graduated=True` (GNC on Geman–McClure and the truncated quadratic). Prints, per case:
within 1° of the truth, `successful`, steps mean / max (GNC: all stages), and how many
fits reached 256 steps.
"""

import jax
from _common import jnp, mj, np, optx, parse_args, rotation_angle
from _robust_losses import _problems, _residual

from manifold_jax._solver._chart import residual_jacobian_aux

L = mj.losses


class FullCurvatureLM(mj.LevenbergMarquardt):
    """LM whose model keeps the ρ'' < 0 term wherever the result is positive definite
    (for residuals of one array of blocks, as here)."""

    def model(self, fn, y, args):
        f, grad, hessian, aux = super().model(fn, y, args)
        if self.loss is None:
            return f, grad, hessian, aux
        # The model's own linearisation, again (XLA merges the two): this script counts
        # steps, not time, and a subclass keeps the variant out of the library.
        residual, jacobian, _ = residual_jacobian_aux(fn, y, args)
        r, jac = residual.reshape(-1, 3), jacobian.reshape(-1, 3, jacobian.shape[1])
        rho2 = self.loss.second_derivative(jnp.sum(r**2, axis=-1))
        jtr = jnp.einsum("bk,bkn->bn", r, jac)
        full = hessian + 2 * jnp.einsum("b,bn,bm->nm", jnp.minimum(rho2, 0), jtr, jtr)
        definite = jnp.all(jnp.isfinite(jnp.linalg.cholesky(full)))
        return f, grad, jnp.where(definite, full, hessian), aux


def run(data, loss, solver, graduated: bool) -> str:
    args = (jnp.asarray(data["u"]), jnp.asarray(data["v"]))

    def solve(a):
        sol = mj.least_squares(
            _residual, mj.SO3.identity(dtype=jnp.float64), a, solver=solver, loss=loss, graduated=graduated, throw=False
        )
        steps = sol.stats["num_steps"] + (sol.stats["gnc_steps"] if graduated else 0)
        return sol.value.as_matrix(), steps, sol.result == optx.RESULTS.successful

    rotations, steps, ok = jax.jit(jax.vmap(solve))(args)
    steps = np.asarray(steps)
    near = 100 * np.mean(rotation_angle(np.asarray(rotations), data["rotation"]) < np.pi / 180)
    return (
        f"{near:6.2f} | {100 * np.mean(np.asarray(ok)):6.2f} | {steps.mean():6.2f} / {steps.max():3d} "
        f"| {np.sum(steps >= 256)}"
    )


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    n = 300 if options.quick else 2000
    print("| case | model | within 1° % | successful % | steps mean / max | at 256 |")
    print("|---|---|---:|---:|---:|---:|")
    for scale, fraction in ((0.5, 0.2), (0.1, 0.2), (0.1, 0.5)):
        data = _problems(np.random.default_rng(options.seed), n, fraction)
        for label, loss, graduated in (
            ("LM + GM", L.GemanMcClure(scale), False),
            ("GNC-GM", L.GemanMcClure(scale), True),
            ("GNC-TLS", L.TruncatedQuadratic(scale), True),
        ):
            for model, solver in (("Ceres", mj.LevenbergMarquardt()), ("full where PD", FullCurvatureLM())):
                row = run(data, loss, solver, graduated)
                print(f"| {label}, a = {scale}, {fraction:.0%} outliers | {model} | {row} |", flush=True)


if __name__ == "__main__":
    main()
