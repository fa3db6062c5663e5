"""The solvers and the problems of the fit grid (tests/test_grid.py), as optimistix's
tests/test_minimise.py lists its optimisers and problems: every solver and entry point
meets every problem it can solve, on every manifold (SO3, SE3, S2, Line3, tuples and
dicts of them, a batched point).

A `Solver` solves one problem (or, `batched`, the whole batch) and says what it needs:
residuals (`least_squares`), a start near the answer (`local`), or starts over the
whole manifold (`needs_covering`, multistart). A `Problem` builds seeded data for a
batch of instances with its starts, and an oracle for the answer that owes nothing to
the library: NumPy closed forms (tests/wahba.py's SVD forms for Wahba, Kabsch and
Umeyama, `numpy.linalg.eigh`, PCA, a normalised mean). The library builds the starts,
never the answers.
"""

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from scipy.spatial.transform import Rotation
from wahba import angle_between, pca_line, umeyama, wahba_closed_form, wahba_problems

import manifold_jax as mj

# -- problems ---------------------------------------------------------------------------

# How far the local solvers' starts are from the answer: radians for a rotation or a
# direction, units for a translation or an offset.
NEAR = 0.2


@dataclasses.dataclass(frozen=True)
class Instances:
    """A batch of instances of a problem: `args` (NumPy, leading axis the batch), the
    `start` of most solvers and the `near` one of the local solvers (batched points),
    and the oracle's `answer` (NumPy)."""

    args: Any
    start: Any
    near: Any
    answer: Any


@dataclasses.dataclass(frozen=True)
class Problem:
    """`make(seed, size)` gives `Instances`; `error(value, answer)` the distance, per
    instance, of a batched solution from the oracle's answer (radians, or a length
    relative to 1 + the answer's size). `residual(y, args)` where the cost is a sum of
    squares (`cost` is then Σ r² unless given), `maximise` for a maximum, and
    `covering(k, args)`: k starts over the manifold for one instance, for multistart."""

    name: str
    seed: int
    make: Callable[[int, int], Instances]
    error: Callable[[Any, Any], np.ndarray]
    residual: Callable | None = None
    cost: Callable | None = None
    maximise: bool = False
    covering: Callable[[int, Any], Any] | None = None

    def objective(self, y, args):
        if self.cost is not None:
            return self.cost(y, args)
        assert self.residual is not None
        return sum(jnp.sum(r**2) for r in jax.tree.leaves(self.residual(y, args)))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _turned(rotation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each rotation of a stack turned by NEAR about a random axis."""
    axes = _unit(rng.normal(size=(int(np.prod(rotation.shape[:-2])), 3)))
    turns = Rotation.from_rotvec(NEAR * axes).as_matrix().reshape(rotation.shape)
    return rotation @ turns


def _moved(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each vector of a stack moved by NEAR in a random direction."""
    return x + NEAR * _unit(rng.normal(size=x.shape))


def _relative(fitted, answer) -> np.ndarray:
    """max |fitted − answer| / (1 + max |answer|) per instance (the leading axis)."""
    fitted, answer = np.asarray(fitted), np.asarray(answer)
    size = lambda x: np.abs(x).reshape(len(x), -1).max(axis=-1)
    return size(fitted - answer) / (1 + size(answer))


def _sine(fitted, answer) -> np.ndarray:
    """|sin| of the angle between unit vectors (either sign: an axis, not a direction)."""
    return np.linalg.norm(np.cross(np.asarray(fitted), answer), axis=-1)


def _rotation_error(rotation: mj.SO3, answer: np.ndarray) -> np.ndarray:
    angles = angle_between(np.asarray(rotation.as_matrix()), answer)
    return angles.reshape(len(angles), -1).max(axis=-1)


# Wahba on SO3: Σ w|u − R v|², the closed form of B = Σ w u vᵀ.


def _wahba_residual(rotation: mj.SO3, data):
    u, v, w = data
    return jnp.sqrt(w)[..., None] * (u - jnp.einsum("...ij,...kj->...ki", rotation.as_matrix(), v))


def _make_wahba(seed: int, size: int, rotations: tuple[int, ...] = ()) -> Instances:
    """Uniform random true rotations, 10 noisy weighted pairs; `rotations` the shape of
    a batched point (several independent problems in one point of SO(3)ⁿ)."""
    count = int(np.prod(rotations, dtype=int))
    u, v, w = wahba_problems(size * count, n_points=10, noise=0.05, seed=seed)
    u, v, w = (x.reshape((size, *rotations, *x.shape[1:])) for x in (u, v, w))
    answer = wahba_closed_form(u, v, w)
    near = mj.SO3.from_matrix(_turned(answer, np.random.default_rng((seed, 1))))  # not wahba_problems' stream
    return Instances((u, v, w), mj.SO3.identity((size, *rotations)), near, answer)


WAHBA = Problem(
    "wahba-SO3",
    seed=0,
    make=_make_wahba,
    error=_rotation_error,
    residual=_wahba_residual,
    covering=lambda k, args: mj.SO3.covering(k),
)

ROTATIONS = Problem(
    "three-wahba-SO3x3",
    seed=1,
    make=lambda seed, size: _make_wahba(seed, size, (3,)),
    error=_rotation_error,
    residual=_wahba_residual,
    # k starts, each one rotation for all three: not a covering of SO(3)³, which is
    # enough where each rotation's own solve converges from anywhere.
    covering=lambda k, args: mj.SO3(jnp.broadcast_to(mj.SO3.covering(k).wxyz[:, None], (k, 3, 4))),
)


# Registration on SE3: Σ|T p − q|², Kabsch (Umeyama without the scale).


def _point_residual(pose: mj.SE3, data):
    p, q = data
    return pose.apply(p) - q


def _pose_error(pose: mj.SE3, answer) -> np.ndarray:
    rotation, translation = answer
    return np.maximum(_rotation_error(pose.rotation, rotation), _relative(pose.translation, translation))


def _near_pose(answer, rng: np.random.Generator) -> mj.SE3:
    rotation, translation = answer
    return mj.SE3(mj.SO3.from_matrix(_turned(rotation, rng)), jnp.asarray(_moved(translation, rng)))


def _make_registration(seed: int, size: int) -> Instances:
    rng = np.random.default_rng(seed)
    truth = Rotation.random(size, rng=rng).as_matrix()
    p = rng.normal(size=(size, 12, 3))
    q = np.einsum("nij,nkj->nki", truth, p) + 5 * rng.normal(size=(size, 1, 3))
    q += 0.05 * rng.normal(size=q.shape)
    rotation, _, translation = umeyama(p, q)
    answer = (rotation, translation)
    return Instances((p, q), mj.SE3.identity((size,)), _near_pose(answer, rng), answer)


REGISTRATION = Problem(
    "registration-SE3",
    seed=2,
    make=_make_registration,
    error=_pose_error,
    residual=_point_residual,
    covering=lambda k, args: mj.SE3(mj.SO3.covering(k), jnp.zeros((k, 3))),
)


# The Rayleigh quotient on S²: its maximum is the top eigenvector.


def _rayleigh(direction: mj.S2, a):
    return direction.vector @ a @ direction.vector


def _make_rayleigh(seed: int, size: int) -> Instances:
    """Random symmetric matrices; two starts exactly at the saddle (the middle
    eigenvector) and two at the minimum, where the gradient vanishes."""
    rng = np.random.default_rng(seed)
    eigenvalues = np.sort(rng.normal(size=(size, 3)), axis=-1) + np.array([0.0, 0.5, 1.0])
    basis = Rotation.random(size, rng=rng).as_matrix()
    a = np.einsum("nij,nj,nkj->nik", basis, eigenvalues, basis)
    start = rng.normal(size=(size, 3))
    start[:2], start[2:4] = basis[:2, :, 1], basis[2:4, :, 0]
    answer = np.linalg.eigh(a)[1][..., 2]
    near = mj.S2.from_vector(_unit(_moved(answer, rng)))
    return Instances(a, mj.S2.from_vector(start), near, answer)


RAYLEIGH = Problem(
    "rayleigh-S2",
    seed=4,
    make=_make_rayleigh,
    error=lambda direction, answer: _sine(direction.vector, answer),
    cost=_rayleigh,
    maximise=True,
    covering=lambda k, args: mj.S2.covering(k),
)


# The mean direction on S²: min Σ|x − v|² over unit v is x̄/|x̄| (for unit x, the von
# Mises–Fisher maximum-likelihood direction).


def _direction_residual(direction: mj.S2, x):
    return x - direction.vector


def _make_mean_direction(seed: int, size: int) -> Instances:
    rng = np.random.default_rng(seed)
    # Unit x within about 0.3 rad of a mean: |x̄| ≈ 0.95, so that the Gauss–Newton
    # model (curvature n, against the cost's n|x̄|) contracts the error by 1 − |x̄| a step.
    x = _unit(_unit(rng.normal(size=(size, 1, 3))) + 0.3 * rng.normal(size=(size, 10, 3)))
    answer = _unit(x.sum(axis=1))
    near = mj.S2.from_vector(_moved(answer, rng))
    return Instances(x, mj.S2.from_vector(rng.normal(size=(size, 3))), near, answer)


MEAN_DIRECTION = Problem(
    "mean-direction-S2",
    seed=5,
    make=_make_mean_direction,
    error=lambda direction, answer: _relative(direction.vector, answer),
    residual=_direction_residual,
    covering=lambda k, args: mj.S2.covering(k),
)


# Orthogonal regression on Line3: the line through the centroid along the top
# principal direction (PCA).


def _line_residual(line: mj.Line3, points):
    return line.displacement(points)


def _line_error(line: mj.Line3, answer) -> np.ndarray:
    centroid, principal = answer
    point, direction = np.asarray(line.point), np.asarray(line.direction)
    offset = centroid - point
    distance = np.linalg.norm(offset - np.sum(offset * direction, -1, keepdims=True) * direction, axis=-1)
    return np.maximum(_sine(direction, principal), distance / (1 + np.abs(centroid).max(axis=-1)))


def _make_line(seed: int, size: int) -> Instances:
    rng = np.random.default_rng(seed)
    centre, direction = 3 * rng.normal(size=(size, 1, 3)), _unit(rng.normal(size=(size, 1, 3)))
    points = centre + 3 * rng.normal(size=(size, 20, 1)) * direction + 0.1 * rng.normal(size=(size, 20, 3))
    centroid, principal = pca_line(points)
    start = mj.Line3.from_point_direction(rng.normal(size=(size, 3)), rng.normal(size=(size, 3)))
    near = mj.Line3.from_point_direction(_moved(centroid, rng), _moved(principal, rng))
    return Instances(points, start, near, (centroid, principal))


LINE = Problem(
    "line-fit-Line3",
    seed=6,
    make=_make_line,
    error=_line_error,
    residual=_line_residual,
    covering=lambda k, points: mj.Line3.covering(k, centre=jnp.mean(points, axis=0)),
)


# A similarity over the tuple (SO3, log-scale, translation): Umeyama with the scale.


def _similarity_residual(y, data):
    rotation, log_scale, translation = y
    p, q = data
    return jnp.exp(log_scale) * rotation.apply(p) + translation - q


def _similarity_error(y, answer) -> np.ndarray:
    rotation, log_scale, translation = y
    answer_rotation, answer_log_scale, answer_translation = answer
    errors = (
        _rotation_error(rotation, answer_rotation),
        np.abs(np.asarray(log_scale) - answer_log_scale),
        _relative(translation, answer_translation),
    )
    return np.max(errors, axis=0)


def _make_similarity(seed: int, size: int) -> Instances:
    rng = np.random.default_rng(seed)
    truth = Rotation.random(size, rng=rng).as_matrix()
    scale = np.exp(rng.uniform(-1, 1, size=size))
    p = rng.normal(size=(size, 15, 3))
    q = scale[:, None, None] * np.einsum("nij,nkj->nki", truth, p) + rng.normal(size=(size, 1, 3))
    q += 0.05 * rng.normal(size=q.shape)
    rotation, s, translation = umeyama(p, q, scale=True)
    answer = (rotation, np.log(s), translation)
    start = (mj.SO3.identity((size,)), jnp.zeros(size), jnp.zeros((size, 3)))
    near_log_scale = answer[1] + NEAR * rng.choice([-1.0, 1.0], size=size)
    near = (
        mj.SO3.from_matrix(_turned(rotation, rng)),
        jnp.asarray(near_log_scale),
        jnp.asarray(_moved(translation, rng)),
    )
    return Instances((p, q), start, near, answer)


SIMILARITY = Problem(
    "similarity-tuple",
    seed=7,
    make=_make_similarity,
    error=_similarity_error,
    residual=_similarity_residual,
    covering=lambda k, args: (mj.SO3.covering(k), jnp.zeros(k), jnp.zeros((k, 3))),
)


# A dict of points: three Wahba rotations as one batched SO3 and a mean direction,
# fitted together.


def _joint(name: str, seed: int, parts: dict[str, Problem]) -> Problem:
    """The problem of a dict of points whose cost is the sum of `parts`' costs: its
    residual is theirs, flattened and concatenated (a pytree of residuals is
    `test_grid.test_pytree_residual`'s). Its multistart starts pair the parts' i-th
    starts: k starts, not a covering of the product, which is enough where each part's
    own solve converges from anywhere."""

    def make(seed: int, size: int) -> Instances:
        made = {key: part.make(seed + i, size) for i, (key, part) in enumerate(parts.items())}
        fields = ("args", "start", "near", "answer")
        return Instances(*({key: getattr(m, field) for key, m in made.items()} for field in fields))

    residuals = {key: part.residual for key, part in parts.items() if part.residual is not None}
    coverings = {key: part.covering for key, part in parts.items() if part.covering is not None}
    assert len(residuals) == len(coverings) == len(parts), "the parts are sums of squares, with coverings"
    return Problem(
        name,
        seed=seed,
        make=make,
        error=lambda y, answer: np.max([part.error(y[key], answer[key]) for key, part in parts.items()], axis=0),
        residual=lambda y, args: jnp.concatenate([jnp.ravel(r(y[key], args[key])) for key, r in residuals.items()]),
        covering=lambda k, args: {key: c(k, args[key]) for key, c in coverings.items()},
    )


JOINT = _joint("rotations-and-direction-dict", 8, {"rotations": ROTATIONS, "direction": MEAN_DIRECTION})

# One problem per manifold: SO3, SE3, S2 (a maximum, no residuals), Line3, a tuple with
# arrays, and a dict holding a batched SO3 and an S2 (a least-squares S2 problem).
PROBLEMS = [WAHBA, REGISTRATION, RAYLEIGH, LINE, SIMILARITY, JOINT]


# -- solvers ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Solver:
    """`solve(problem, y0, args)` for one instance (for the whole batch if `batched`),
    with `throw=False`. `least_squares`: it needs residuals. `local`: it has no
    safeguard and converges to the critical point nearest its start, so it starts
    near the answer (from far, pure Newton ends on a saddle in most Wahba fits:
    docs/design.md, §1). `needs_covering`: it ignores y0 and starts from
    `problem.covering`. `sampled`: why the default grid gives it only the first
    problem (tests/test_grid.py runs the rest with MANIFOLD_JAX_FULL_GRID=1)."""

    name: str
    solve: Callable[[Problem, Any, Any], optx.Solution]
    least_squares: bool = False
    local: bool = False
    batched: bool = False
    needs_covering: bool = False
    sampled: str = ""


def _minimiser(solver: optx.AbstractMinimiser) -> Callable[[Problem, Any, Any], optx.Solution]:
    def solve(problem: Problem, y0, args) -> optx.Solution:
        entry = mj.maximise if problem.maximise else mj.minimise
        return entry(problem.objective, y0, args, solver=solver, throw=False)

    return solve


def _least_squares(solver: optx.AbstractLeastSquaresSolver) -> Callable[[Problem, Any, Any], optx.Solution]:
    def solve(problem: Problem, y0, args) -> optx.Solution:
        assert problem.residual is not None
        return mj.least_squares(problem.residual, y0, args, solver=solver, throw=False)

    return solve


# Enough starts to reach each problem's basin several times over; more only costs time.
STARTS = 4


def _multistart(problem: Problem, y0, args) -> optx.Solution:
    assert problem.covering is not None
    starts = problem.covering(STARTS, args)
    return mj.multistart(problem.objective, starts, args, maximise=problem.maximise, throw=False)


def _batch(problem: Problem, y0, args) -> optx.Solution:
    objective = problem.objective
    fn = (lambda y, a: -objective(y, a)) if problem.maximise else objective
    return mj.batch_minimise(fn, y0, args)


SOLVERS = [
    Solver("newton", _minimiser(mj.Newton())),
    Solver(
        "newton-operator",
        _minimiser(mj.Newton(hessian="operator")),
        sampled="the Hessian-free path (tests/test_steihaug.py) compiles about twice as long as the dense one",
    ),
    Solver(
        "newton-pure",
        _minimiser(mj.Newton(pure=True)),
        local=True,
        sampled="the unsafeguarded step is Newton's near the answer, which every problem checks",
    ),
    Solver(
        "gauss-newton",
        _least_squares(mj.GaussNewton()),
        least_squares=True,
        local=True,
        sampled="its model is Levenberg–Marquardt's, which every least-squares problem checks",
    ),
    Solver("levenberg-marquardt", _least_squares(mj.LevenbergMarquardt()), least_squares=True),
    Solver(
        "multistart",
        _multistart,
        needs_covering=True,
        sampled="K starts in one vmap of Newton (tests/test_multistart.py); it compiles about twice as long",
    ),
    Solver(
        "batch-minimise",
        _batch,
        batched=True,
        sampled="batch_minimise is the grid's jit of vmap of minimise, chunked (tests/test_batch.py)",
    ),
]


def skip_reason(solver: Solver, problem: Problem) -> str | None:
    """Why `solver` does not apply to `problem`, or None where it does."""
    if solver.least_squares and problem.residual is None:
        return f"{solver.name} needs residuals; {problem.name} is not a sum of squares"
    if solver.needs_covering and problem.covering is None:
        return f"{solver.name} needs starts over the manifold; {problem.name} has none"
    return None
