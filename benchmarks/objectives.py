"""Objectives as users write them: the library's default paths against vmapped
optimistix BFGS and Levenberg–Marquardt, chart gradient descent and the closed form.

    python benchmarks/objectives.py [--quick] [--readme] [--only wahba,pnp]

Every objective is written the plain way (Σ over the pairs, no hand reduction), in
float64, N independent problems per family (N = 1024, best of 3 repeats; Wahba with
n = 2000 pairs N/8), all methods of a family in one run with their timing repeats
interleaved (`_common.best_times`; a call over `LONG_CALL` = 1 s, chart gradient descent
on the harder families, is timed once). `--quick` is the smoke test: N = 128, 2 repeats,
and of each family only the library's default path, optimistix BFGS and the closed form
(`QUICK_METHODS`), since every method's first call (seconds of compilation) is most of
a run; its "× best peer" is therefore against BFGS alone.

| family | objective | start | closed form |
|---|---|---|---|
| Wahba n = 20, n = 2000 | Σ\\|u − R v\\|², unit v, noise 0.01 | identity | SVD of Σ u vᵀ |
| weighted Wahba | Σ w\\|u − R v\\|², w ~ U(0.5, 2), n = 20 | identity | SVD of Σ w u vᵀ |
| eq. 5 (maximise) | Σ (uᵀ R v)², the sign of each u random | identity | none |
| Geman–McClure / Huber | ½Σ ρ(\\|u − R v\\|²), a = 0.5 / 0.1, 20 % outliers | identity | none |
| SE(3) point-to-point | Σ\\|R p + t − q\\|², 20 points, noise 0.05 | identity | Kabsch |
| SE(3) point-to-plane | Σ (nᵀ(R p + t − q))², 30 points, noise 0.01 | 0.3 rad, 0.3 off | none |
| PnP | Σ\\|π(R X + t) − x\\|², 12 points, image noise 1e-3 | 0.2 rad, 0.3 off | none |
| Rayleigh quotient on S² | max sᵀ A s, eigen-gaps ≥ 0.5 | random | top eigenvector |
| line fit | Σ (distance to the line)², 30 points | random line | PCA |
| similarity | Σ\\|e^σ R p + t − q\\|² over (SO3, σ, t), 15 points | (I, 0, 0) | Umeyama |

Methods: `mj.batch_minimise(fn, y0, args)` as it comes (minimisation; on unweighted
Wahba also with `compress=True` and `compress=False`, where the keyword exists), `mj.maximise` vmapped (maximisation),
`mj.least_squares` vmapped (Levenberg–Marquardt) for residual objectives, with
`loss=mj.losses.GemanMcClure / Huber` on the robust ones and `graduated=True` (GNC)
for Geman–McClure; the peers, each vmapped on the same objective: optimistix BFGS and
LevenbergMarquardt on a flat parameterisation (rotation vector, translation, log-scale,
a vector in R³ for S², point and direction for a line; rtol = atol = 1e-7, the
loosest that reaches the closed form's 1e-6 rad on Wahba, see wahba.py), chart
gradient descent (`_common.gradient_descent`, 1000 steps); and the closed form in JAX
where one exists, from the same raw data.

Success of a problem: within the tolerance of the float64 NumPy closed form (rotation
angle, direction sine ≤ 1e-6; positions, log-scale ≤ 1e-6·(1 + |x*|)), and for the
library also `sol.result == successful`; where there is no closed form, the objective
within 1e-9·max(1, |best|) of the best value any method found on that problem *and*
the method's own success flag (optimistix's `result`, gradient descent stopping before
its cap). "flag %" is the rate of that own flag alone. "× best peer" is the time over
that of the best peer: the fastest of the peers whose success rate is within one point
of the best peer's. "first call" is the first call's wall time in this process:
tracing, compilation and one run.

Writes benchmarks/results/objectives[_quick].{json,png} (the JSON after every family,
`setup.complete` false until the end) and prints the table;
`--readme` prints the README's rows from the JSON already written, without running.
"""

import inspect
import json
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from _common import (
    RESULTS,
    angle_tolerance,
    best_times,
    block,
    closed_form_jax,
    closed_form_numpy,
    figure,
    gradient_descent,
    jax,
    jnp,
    mj,
    np,
    optx,
    parse_args,
    print_table,
    random_rotations,
    rotation_angle,
    rotation_vector_bfgs,
    save_figure,
    setup,
    umeyama,
    wahba_problems,
    write_json,
)
from robust import eq5, problems as robust_problems

DTYPE = jnp.float64
ROTATION_TOL = angle_tolerance(DTYPE)  # also the sine for directions
POSITION_TOL = 1e-6  # relative: ≤ tol · (1 + |x*|)
VALUE_RTOL = 1e-9  # robust.py's "best value" criterion
PEER_TOL = 1e-7  # wahba.py's bfgs_tolerance in float64
GD_TOL, GD_MAX_STEPS, MAX_STEPS = 1e-10, 1000, 256
L = mj.losses
SUCCESSFUL = optx.RESULTS.successful


class Method(NamedTuple):
    kind: str  # "mj", "peer" or "closed form"
    call: Callable  # call(*inputs) -> (y, steps | None, flag | None), batched; timed
    inputs: tuple


class Family(NamedTuple):
    name: str
    cost: Callable  # the user's scalar objective fn(y, args)
    args: tuple  # batched data
    methods: dict[str, Method]
    headline: str  # the library's default path, for the README
    maximise: bool = False
    oracle: Any = None  # the NumPy closed form, or None
    close: Callable | None = None  # close(y, oracle) -> bool (N,)
    residual: Callable | None = None  # where cost = Σ residual² exactly (derivatives.py's Gauss–Newton)


# -- methods ---------------------------------------------------------------------------


def _unpack(sol, graduated: bool = False):
    steps = sol.stats["num_steps"] + (sol.stats["gnc_steps"] if graduated else 0)
    return sol.value, steps, sol.result == SUCCESSFUL


def _negated(cost: Callable) -> Callable:
    return lambda y, a: -cost(y, a)


def methods_for(
    cost: Callable,
    y0,
    args,
    *,
    flat: tuple[Callable, Any],
    residual: Callable | None = None,
    loss=None,
    closed: Callable | None = None,
    maximise: bool = False,
    compress: bool = False,
) -> dict[str, Method]:
    """The methods of one family: the library's paths, the peers on the same objective,
    and the closed form. `flat = (to_point, x0)`: the peers' parameterisation x ↦ y and
    their batched starts; `residual` (with `loss`, if robust) for the least-squares
    methods; `closed(args_one) -> y` the closed form of one problem in JAX."""
    to_point, x0 = flat
    minimised = _negated(cost) if maximise else cost
    methods = _minimisers(cost, y0, args, maximise=maximise, compress=compress)
    if residual is not None:
        methods |= _least_squares_methods(residual, loss, y0, args)
    methods["optimistix BFGS"] = Method("peer", jax.jit(jax.vmap(_bfgs(minimised, to_point))), (x0, args))
    if residual is not None:
        methods["optimistix LM" + ("" if loss is None else ", √ρ residuals")] = Method(
            "peer", jax.jit(jax.vmap(_lm(residual, loss, to_point))), (x0, args)
        )
    methods["chart gradient descent"] = Method("peer", jax.jit(jax.vmap(_descent(minimised))), (y0, args))
    if closed is not None:
        methods["closed form (JAX)"] = Method(
            "closed form", jax.jit(jax.vmap(lambda a: (closed(a), None, None))), (args,)
        )
    return methods


def _minimisers(cost: Callable, y0, args, *, maximise: bool, compress: bool) -> dict[str, Method]:
    """The library's entry point: `mj.maximise` vmapped, or `mj.batch_minimise` as it
    comes (with `compress`, also compress=True and compress=False, where the keyword exists)."""
    if maximise:
        return {
            "mj maximise (vmap)": Method(
                "mj", jax.jit(jax.vmap(lambda y, a: _unpack(mj.maximise(cost, y, a, throw=False)))), (y0, args)
            )
        }
    methods = {"mj batch_minimise": Method("mj", lambda y, a: _unpack(mj.batch_minimise(cost, y, a)), (y0, args))}
    if compress and "compress" in inspect.signature(mj.batch_minimise).parameters:
        for flag in (True, False):
            methods[f"mj batch_minimise, compress={flag}"] = Method(
                "mj", lambda y, a, flag=flag: _unpack(mj.batch_minimise(cost, y, a, compress=flag)), (y0, args)
            )
    return methods


def _least_squares_methods(residual: Callable, loss, y0, args) -> dict[str, Method]:
    """`mj.least_squares` (Levenberg–Marquardt) vmapped, with `loss` if robust, and
    graduated (GNC) for Geman–McClure."""
    name = "mj least_squares (LM)" if loss is None else f"mj least_squares + {type(loss).__name__}"
    methods = {
        name: Method(
            "mj",
            jax.jit(jax.vmap(lambda y, a: _unpack(mj.least_squares(residual, y, a, loss=loss, throw=False)))),
            (y0, args),
        )
    }
    if isinstance(loss, L.GemanMcClure):
        methods["mj GNC-GM (graduated)"] = Method(
            "mj",
            jax.jit(
                jax.vmap(
                    lambda y, a: _unpack(
                        mj.least_squares(residual, y, a, loss=loss, graduated=True, throw=False), graduated=True
                    )
                )
            ),
            (y0, args),
        )
    return methods


def _bfgs(minimised: Callable, to_point: Callable) -> Callable:
    """optimistix BFGS on the flat parameterisation x ↦ to_point(x), for one problem."""

    def bfgs(x, a):
        if to_point is mj.SO3.exp:  # wahba.py's baseline, as it is
            y, steps, result = rotation_vector_bfgs(minimised, x, a, rtol=PEER_TOL, atol=PEER_TOL, max_steps=MAX_STEPS)
            return y, steps, result == SUCCESSFUL
        solver = optx.BFGS(rtol=PEER_TOL, atol=PEER_TOL)
        sol = optx.minimise(lambda x, a: minimised(to_point(x), a), solver, x, a, max_steps=MAX_STEPS, throw=False)
        return to_point(sol.value), sol.stats["num_steps"], sol.result == SUCCESSFUL

    return bfgs


def _lm(residual: Callable, loss, to_point: Callable) -> Callable:
    """optimistix LevenbergMarquardt on the flat parameterisation, for one problem."""
    # With a robust loss, LM on the blocks' √ρ(|rᵢ|²): the same cost ½Σρ as a sum of squares.
    flat_residual = (
        (lambda y, a: residual(y, a))
        if loss is None
        else (lambda y, a: jnp.sqrt(loss(L.squared_norms(residual(y, a)))))
    )

    def lm(x, a):
        solver = optx.LevenbergMarquardt(rtol=PEER_TOL, atol=PEER_TOL)
        sol = optx.least_squares(
            lambda x, a: flat_residual(to_point(x), a), solver, x, a, max_steps=MAX_STEPS, throw=False
        )
        return to_point(sol.value), sol.stats["num_steps"], sol.result == SUCCESSFUL

    return lm


def _descent(minimised: Callable) -> Callable:
    """Chart gradient descent (`_common.gradient_descent`), for one problem; its flag:
    stopped before its cap."""

    def descent(y, a):
        y, steps, _ = gradient_descent(minimised, y, a, tol=GD_TOL, max_steps=GD_MAX_STEPS)
        return y, steps, steps < GD_MAX_STEPS

    return descent


def sum_of_squares(residual: Callable) -> Callable:
    """The scalar objective Σ r² of a residual function, as a user writes it for a minimiser."""
    return lambda y, args: jnp.sum(residual(y, args) ** 2)


def se3_from_flat(x):
    return mj.SE3(mj.SO3.exp(x[:3]), x[3:])


def similarity_from_flat(x):
    return (mj.SO3.exp(x[:3]), x[3], x[4:])


def line_from_flat(x):
    return mj.Line3.from_point_direction(x[:3], x[3:])


# -- closeness to the closed form -------------------------------------------------------


def _angle_ok(rotation: mj.SO3, oracle_matrix) -> np.ndarray:
    return rotation_angle(np.asarray(rotation.as_matrix()), oracle_matrix) <= ROTATION_TOL


def _position_ok(x, oracle) -> np.ndarray:
    x, oracle = np.asarray(x, np.float64), np.asarray(oracle, np.float64)
    if oracle.ndim == 1:
        x, oracle = x[:, None], oracle[:, None]
    return np.max(np.abs(x - oracle), axis=-1) <= POSITION_TOL * (1 + np.max(np.abs(oracle), axis=-1))


def _sine_ok(direction, oracle) -> np.ndarray:
    # |sin| of the angle, sign-blind: 1 − |cos| would hide errors of √tol.
    return np.linalg.norm(np.cross(np.asarray(direction, np.float64), oracle), axis=-1) <= ROTATION_TOL


# -- families ---------------------------------------------------------------------------


def _residual_wahba(r, args):
    u, v = args[:2]
    return u - r.apply(v)


def _identity(n: int):
    return mj.SO3.identity((n,), dtype=DTYPE)


def wahba_family(rng, n: int, pairs: int, weighted: bool = False, fraction: float = 1) -> Family:
    n = max(1, int(n * fraction))
    data = wahba_problems(rng, n, pairs)
    u, v = jnp.asarray(data["u"]), jnp.asarray(data["v"])
    if weighted:
        w = rng.uniform(0.5, 2.0, (n, pairs))
        args = (u, v, jnp.asarray(w))
        oracle = closed_form_numpy(np.einsum("np,npi,npj->nij", w, data["u"], data["v"]))

        def cost(r, args):
            u, v, w = args
            return jnp.sum(w * jnp.sum((u - r.apply(v)) ** 2, axis=-1))

        def residual(r, args):
            u, v, w = args
            return jnp.sqrt(w)[:, None] * (u - r.apply(v))

        def closed(args):
            u, v, w = args
            return mj.SO3.from_matrix(closed_form_jax(jnp.einsum("p,pi,pj->ij", w, u, v)))

        name = f"weighted Wahba, n = {pairs}"
    else:
        args = (u, v)
        oracle = closed_form_numpy(data["B"])

        def cost(r, args):
            u, v = args
            return jnp.sum((u - r.apply(v)) ** 2)

        residual = _residual_wahba

        def closed(args):
            u, v = args
            return mj.SO3.from_matrix(closed_form_jax(jnp.einsum("pi,pj->ij", u, v)))

        name = f"Wahba, n = {pairs}"
    methods = methods_for(
        cost,
        _identity(n),
        args,
        flat=(mj.SO3.exp, jnp.zeros((n, 3), DTYPE)),
        residual=residual,
        closed=closed,
        compress=not weighted,
    )
    return Family(name, cost, args, methods, "mj batch_minimise", oracle=oracle, close=_angle_ok, residual=residual)


def eq5_family(rng, n: int) -> Family:
    data = robust_problems(rng, n, "signs")
    args = (jnp.asarray(data["u"]), jnp.asarray(data["v"]))
    methods = methods_for(eq5, _identity(n), args, flat=(mj.SO3.exp, jnp.zeros((n, 3), DTYPE)), maximise=True)
    return Family("eq. 5 (maximise), random signs", eq5, args, methods, "mj maximise (vmap)", maximise=True)


def robust_family(rng, n: int, loss, label: str) -> Family:
    data = robust_problems(rng, n, "outliers")
    args = (jnp.asarray(data["u"]), jnp.asarray(data["v"]))

    def cost(r, args):  # ½Σρ(|u − R v|²), the cost mj.least_squares minimises with `loss`
        return L.robust_cost(loss, _residual_wahba(r, args))

    methods = methods_for(
        cost, _identity(n), args, flat=(mj.SO3.exp, jnp.zeros((n, 3), DTYPE)), residual=_residual_wahba, loss=loss
    )
    headline = (
        "mj GNC-GM (graduated)" if isinstance(loss, L.GemanMcClure) else f"mj least_squares + {type(loss).__name__}"
    )
    return Family(f"{label} Wahba, 20 % outliers", cost, args, methods, headline)


def _perturbed(rng, rotation: np.ndarray, translation: np.ndarray, angle: float, offset: float):
    """Starts `angle` rad (about a random axis) and `offset` (in a random direction) off."""
    axes = rng.standard_normal((len(rotation), 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    turn = np.asarray(mj.SO3.exp(jnp.asarray(angle * axes)).as_matrix())
    shift = rng.standard_normal((len(rotation), 3))
    shift /= np.linalg.norm(shift, axis=-1, keepdims=True)
    return rotation @ turn, translation + offset * shift


def _se3_starts(rotation: np.ndarray, translation: np.ndarray):
    start = mj.SE3(mj.SO3.from_matrix(jnp.asarray(rotation)), jnp.asarray(translation))
    return start, jnp.concatenate([start.rotation.log(), start.translation], axis=-1)


def point_to_point_family(rng, n: int) -> Family:
    rotation = random_rotations(rng, n)
    p = rng.standard_normal((n, 20, 3))
    q = np.einsum("nij,nkj->nki", rotation, p) + 5 * rng.standard_normal((n, 1, 3))
    q += 0.05 * rng.standard_normal(q.shape)
    args = (jnp.asarray(p), jnp.asarray(q))
    R, _, t = umeyama(p, q)

    def residual(pose, args):
        p, q = args
        return pose.apply(p) - q

    cost = sum_of_squares(residual)

    def closed(args):
        R, _, t = umeyama(*args, closed_form=closed_form_jax, xp=jnp)
        return mj.SE3(mj.SO3.from_matrix(R), t)

    def close(pose, oracle):
        return _angle_ok(pose.rotation, oracle[0]) & _position_ok(pose.translation, oracle[1])

    y0 = mj.SE3.identity((n,), dtype=DTYPE)
    methods = methods_for(
        cost, y0, args, flat=(se3_from_flat, jnp.zeros((n, 6), DTYPE)), residual=residual, closed=closed
    )
    return Family(
        "SE(3) point-to-point", cost, args, methods, "mj batch_minimise", oracle=(R, t), close=close, residual=residual
    )


def point_to_plane_family(rng, n: int) -> Family:
    rotation, translation = random_rotations(rng, n), rng.standard_normal((n, 3))
    p = rng.standard_normal((n, 30, 3))
    normals = rng.standard_normal((n, 30, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    q = np.einsum("nij,nkj->nki", rotation, p) + translation[:, None] + 0.01 * rng.standard_normal((n, 30, 3))
    args = (jnp.asarray(p), jnp.asarray(q), jnp.asarray(normals))

    def residual(pose, args):
        p, q, normals = args
        return jnp.sum(normals * (pose.apply(p) - q), axis=-1)

    cost = sum_of_squares(residual)

    y0, x0 = _se3_starts(*_perturbed(rng, rotation, translation, 0.3, 0.3))
    methods = methods_for(cost, y0, args, flat=(se3_from_flat, x0), residual=residual)
    return Family("SE(3) point-to-plane", cost, args, methods, "mj batch_minimise", residual=residual)


def pnp_family(rng, n: int) -> Family:
    rotation, translation = random_rotations(rng, n), rng.standard_normal((n, 3))
    in_camera = np.concatenate([rng.uniform(-2, 2, (n, 12, 2)), rng.uniform(4, 8, (n, 12, 1))], axis=-1)
    world = np.einsum("nji,nkj->nki", rotation, in_camera - translation[:, None])  # Rᵀ(X − t)
    images = in_camera[..., :2] / in_camera[..., 2:] + 1e-3 * rng.standard_normal((n, 12, 2))
    args = (jnp.asarray(world), jnp.asarray(images))

    def residual(pose, args):
        points, observed = args
        camera = pose.apply(points)
        return camera[:, :2] / camera[:, 2:] - observed

    cost = sum_of_squares(residual)

    y0, x0 = _se3_starts(*_perturbed(rng, rotation, translation, 0.2, 0.3))
    methods = methods_for(cost, y0, args, flat=(se3_from_flat, x0), residual=residual)
    return Family("PnP, reprojection error", cost, args, methods, "mj least_squares (LM)", residual=residual)


def rayleigh_family(rng, n: int) -> Family:
    eigenvalues = np.sort(rng.standard_normal((n, 3)), axis=-1) + np.array([0.0, 0.5, 1.0])
    basis = random_rotations(rng, n)
    matrices = np.einsum("nij,nj,nkj->nik", basis, eigenvalues, basis)
    starts = rng.standard_normal((n, 3))
    args = (jnp.asarray(matrices),)

    def cost(s, args):
        (a,) = args
        return s.vector @ a @ s.vector

    def closed(args):
        return mj.S2.from_vector(jnp.linalg.eigh(args[0])[1][:, -1])

    methods = methods_for(
        cost,
        mj.S2.from_vector(jnp.asarray(starts)),
        args,
        flat=(mj.S2.from_vector, jnp.asarray(starts)),
        closed=closed,
        maximise=True,
    )
    oracle = np.linalg.eigh(matrices)[1][..., -1]
    return Family(
        "Rayleigh quotient on S² (maximise)", cost, args, methods, "mj maximise (vmap)", maximise=True,
        oracle=oracle, close=lambda s, oracle: _sine_ok(s.vector, oracle),
    )  # fmt: skip


def _pca(points, xp):
    """The least-squares line: the centroid and the top eigenvector of the scatter."""
    centroid = points.mean(axis=-2)
    centred = points - centroid[..., None, :]
    return centroid, xp.linalg.eigh(xp.einsum("...ki,...kj->...ij", centred, centred))[1][..., -1]


def line_family(rng, n: int) -> Family:
    centre, direction = 3 * rng.standard_normal((n, 1, 3)), rng.standard_normal((n, 1, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    points = centre + 3 * rng.standard_normal((n, 30, 1)) * direction + 0.1 * rng.standard_normal((n, 30, 3))
    start_point, start_direction = rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
    args = (jnp.asarray(points),)

    def residual(line, args):
        return line.displacement(args[0])

    cost = sum_of_squares(residual)

    def closed(args):
        return mj.Line3.from_point_direction(*_pca(args[0], jnp))

    def close(line, oracle):
        centroid, principal = oracle
        on_line = np.asarray(jax.vmap(lambda one, c: one.distance(c))(line, jnp.asarray(centroid)))
        return _sine_ok(line.direction, principal) & (on_line <= POSITION_TOL * (1 + np.max(np.abs(centroid), axis=-1)))

    y0 = mj.Line3.from_point_direction(jnp.asarray(start_point), jnp.asarray(start_direction))
    x0 = jnp.asarray(np.concatenate([start_point, start_direction], axis=-1))
    methods = methods_for(cost, y0, args, flat=(line_from_flat, x0), residual=residual, closed=closed)
    return Family(
        "line fit (Line3)",
        cost,
        args,
        methods,
        "mj least_squares (LM)",
        oracle=_pca(points, np),
        close=close,
        residual=residual,
    )


def similarity_family(rng, n: int) -> Family:
    rotation, scale = random_rotations(rng, n), np.exp(rng.uniform(-1, 1, n))
    p = rng.standard_normal((n, 15, 3))
    q = scale[:, None, None] * np.einsum("nij,nkj->nki", rotation, p) + rng.standard_normal((n, 1, 3))
    q += 0.05 * rng.standard_normal(q.shape)
    args = (jnp.asarray(p), jnp.asarray(q))

    def residual(y, args):
        rotation, log_scale, translation = y
        p, q = args
        return jnp.exp(log_scale) * rotation.apply(p) + translation - q

    cost = sum_of_squares(residual)

    def closed(args):
        R, s, t = umeyama(*args, scale=True, closed_form=closed_form_jax, xp=jnp)
        return (mj.SO3.from_matrix(R), jnp.log(s), t)

    def close(y, oracle):
        R, s, t = oracle
        return _angle_ok(y[0], R) & _position_ok(y[1], np.log(s)) & _position_ok(y[2], t)

    y0 = (_identity(n), jnp.zeros(n, DTYPE), jnp.zeros((n, 3), DTYPE))
    methods = methods_for(
        cost, y0, args, flat=(similarity_from_flat, jnp.zeros((n, 7), DTYPE)), residual=residual, closed=closed
    )
    return Family(
        "similarity (SO3, log-scale, t)", cost, args, methods, "mj least_squares (LM)",
        oracle=umeyama(p, q, scale=True), close=close, residual=residual,
    )  # fmt: skip


# (make, keyword arguments, N as a fraction of the suite's N): n = 2000 pairs make every
# evaluation 100× dearer, so that family has N/8 problems.
FAMILIES: list[tuple[Callable, dict]] = [
    (wahba_family, {"pairs": 20}),
    (wahba_family, {"pairs": 2000, "fraction": 1 / 8}),
    (wahba_family, {"pairs": 20, "weighted": True}),
    (eq5_family, {}),
    (robust_family, {"loss": L.GemanMcClure(0.5), "label": "Geman–McClure a=0.5"}),
    (robust_family, {"loss": L.Huber(0.1), "label": "Huber a=0.1"}),
    (point_to_point_family, {}),
    (point_to_plane_family, {}),
    (pnp_family, {}),
    (rayleigh_family, {}),
    (line_family, {}),
    (similarity_family, {}),
]


# -- running ---------------------------------------------------------------------------


# `--quick` runs these methods of each family only (with the family's headline): the
# first calls (tracing and compilation, seconds each) are most of a run's time.
QUICK_METHODS = ("optimistix BFGS", "closed form (JAX)")
# A method whose timed call takes longer than this (s) is timed once, not repeated
# (`best_times`' `long_call`): chart gradient descent's 1000-step loops are most of the
# suite's run time otherwise.
LONG_CALL = 1.0


def run_family(family: Family, repeats: int, quick: bool = False) -> list[dict]:
    """Every method of the family (with `quick`, the headline and `QUICK_METHODS`): its
    first call, then the interleaved timing repeats, then success against the closed
    form or the best value found."""
    if quick:
        kept = {name: m for name, m in family.methods.items() if name == family.headline or name in QUICK_METHODS}
        family = family._replace(methods=kept)
    outputs, calls = {}, {}
    for name, method in family.methods.items():
        start = time.perf_counter()
        out = block(method.call(*method.inputs))
        outputs[name] = (out, time.perf_counter() - start)
        calls[name] = (method.call, method.inputs)
    times = best_times(calls, repeats=repeats, warm=True, long_call=LONG_CALL)
    value = jax.jit(jax.vmap(family.cost))
    values = {name: np.asarray(value(out[0], family.args)) for name, (out, _) in outputs.items()}
    stacked = np.stack(list(values.values()))
    stacked = np.where(np.isfinite(stacked), stacked, -np.inf if family.maximise else np.inf)
    best = stacked.max(0) if family.maximise else stacked.min(0)
    n = len(best)
    rows = []
    for name, ((y, steps, flag), first) in outputs.items():
        kind = family.methods[name].kind
        flag = None if flag is None else np.asarray(flag)
        if family.oracle is not None:
            assert family.close is not None, f"{family.name}: an oracle needs its test, close"
            success = np.asarray(family.close(y, family.oracle))
            if kind == "mj":
                success = success & flag
        else:
            gap = (best - values[name]) if family.maximise else (values[name] - best)
            success = (gap <= VALUE_RTOL * np.maximum(1, np.abs(best))) & flag
        rows.append(
            {
                "problem": family.name,
                "method": name,
                "kind": kind,
                "headline": name == family.headline,
                "N": n,
                "us_per_fit": times[name] / n * 1e6,
                "first_call_s": first,
                "success_pct": 100 * float(np.mean(success)),
                "flag_pct": None if flag is None else 100 * float(np.mean(flag)),
                "steps_mean": None if steps is None else float(np.mean(steps)),
                "steps_max": None if steps is None else int(np.max(steps)),
                "criterion": "closed form" if family.oracle is not None else "best value found",
            }
        )
    peers = [r for r in rows if r["kind"] == "peer"]
    best_success = max(r["success_pct"] for r in peers)
    best_peer = min((r for r in peers if r["success_pct"] >= best_success - 1), key=lambda r: r["us_per_fit"])
    for r in rows:
        r["x_best_peer"] = r["us_per_fit"] / best_peer["us_per_fit"]
        r["best_peer"] = best_peer["method"]
    return rows


COLUMNS = [
    ("problem", "problem", ""),
    ("method", "method", ""),
    ("us_per_fit", "µs/fit", "{:.2f}"),
    ("x_best_peer", "×best peer", "{:.2f}"),
    ("success_pct", "success %", "{:.1f}"),
    ("flag_pct", "flag %", "{:.1f}"),
    ("steps_mean", "steps", "{:.2f}"),
    ("steps_max", "max", "{}"),
    ("first_call_s", "1st call s", "{:.2f}"),
]


def readme_rows(rows: list[dict]) -> str:
    """The README's table: per problem, the library's default path, the best peer and the
    closed form (µs/fit, success, steps; ratios to the best peer)."""

    def cell(r):
        if r is None:
            return "—"
        return f"{r['us_per_fit']:.1f} ({r['success_pct']:.1f} %)"

    lines = [
        "| objective | N | manifold_jax default | µs/fit (success) | × best peer | steps mean / max "
        "| best peer | µs/fit (success) | closed form µs/fit (success) |",
        "|---|---:|---|---:|---:|---:|---|---:|---:|",
    ]
    for problem in dict.fromkeys(r["problem"] for r in rows):
        group = [r for r in rows if r["problem"] == problem]
        mine = next(r for r in group if r["headline"])
        peer = next(r for r in group if r["method"] == mine["best_peer"])
        closed = next((r for r in group if r["kind"] == "closed form"), None)
        lines.append(
            f"| {problem} | {mine['N']:,} | {mine['method']} | {cell(mine)} | {mine['x_best_peer']:.2f} "
            f"| {mine['steps_mean']:.2f} / {mine['steps_max']} | {peer['method']} | {cell(peer)} | {cell(closed)} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], info: dict, quick: bool) -> None:
    plt = figure()
    problems = list(dict.fromkeys(r["problem"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(2, 1, figsize=(16, 9), sharex=True)
    width = 0.85 / len(methods)
    colours = plt.get_cmap("tab20")
    for i, method in enumerate(methods):
        picked = {r["problem"]: r for r in rows if r["method"] == method}
        x = np.arange(len(problems)) + i * width
        for ax, key in zip(axes, ("us_per_fit", "success_pct")):
            ax.bar(
                x, [picked[p][key] if p in picked else 0 for p in problems], width, label=method, color=colours(i % 20)
            )
    axes[0].set_yscale("log")
    axes[0].set_ylabel("µs per fit (best of repeats)")
    axes[1].set_ylabel("success %")
    axes[1].set_xticks(np.arange(len(problems)) + 0.425 - width / 2)
    axes[1].set_xticklabels(problems, rotation=25, ha="right", fontsize=8)
    axes[0].legend(fontsize=7, ncol=5, loc="lower center", bbox_to_anchor=(0.5, 1.02))
    fig.suptitle(
        f"objectives as users write them, float64 — {info['machine']}, load {info['load_average']:.1f}", fontsize=9
    )
    save_figure(fig, "objectives", quick)


def extra_options(parser) -> None:
    parser.add_argument("--readme", action="store_true", help="print the README rows from the JSON and exit")
    parser.add_argument("--only", default="", help="comma-separated substrings: run only the families they name")


def main():
    options = parse_args(
        (__doc__ or "").partition("\n")[0],
        extra_options,
    )
    if options.readme:
        path = RESULTS / f"objectives{'_quick' if options.quick else ''}.json"
        print(readme_rows(json.loads(path.read_text())["rows"]))
        return
    n = 128 if options.quick else 1024
    repeats = options.repeats or (2 if options.quick else 3)
    info = setup("objectives", N=n, dtype="float64", repeats=repeats, peer_tol=PEER_TOL, gd_tol=GD_TOL)
    rows = []
    start = time.perf_counter()
    only = [word.strip().lower() for word in options.only.split(",") if word.strip()]
    for index, (make, kwargs) in enumerate(FAMILIES):
        family = make(np.random.default_rng(options.seed + index), n, **kwargs)
        if only and not any(word in family.name.lower() for word in only):
            continue
        rows += run_family(family, repeats, quick=options.quick)
        print(f"  done {family.name} ({time.perf_counter() - start:.0f} s)", flush=True)
        # After every family, so that a run cut short keeps what it measured.
        write_json("objectives", options.quick, {"setup": {**info, "complete": False}, "rows": rows})
    info["wall_s"] = time.perf_counter() - start
    info["complete"] = True
    print()
    print_table(rows, COLUMNS)
    print()
    print(readme_rows(rows))
    write_json("objectives", options.quick, {"setup": info, "rows": rows})
    plot(rows, info, options.quick)


if __name__ == "__main__":
    main()
