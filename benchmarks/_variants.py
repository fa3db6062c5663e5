"""Prototype variants of the core solver, measured by benchmarks/variants.py,
compile.py, eigh.py and chart_order.py and proposed in benchmarks/NOTES.md.

Nothing here edits the library: each variant is a context manager that swaps one
name inside a `manifold_jax` module while a solve is *traced*, and restores it
afterwards. A traced program keeps what it saw, so callers clear JAX's caches
before tracing a variant (equinox's `filter_jit` inside `optx.minimise` would
otherwise reuse an earlier trace) and compile it inside the context.

- `closed_form_eigh3`: Eberly's closed-form 3×3 eigendecomposition written entry by
  entry, so that under `vmap` it is one flat elementwise computation.
- `jacobi_eigh`: cyclic Jacobi with a fixed number of sweeps, also entry by entry.
- `patched_eigh(eigh)`, `lapack_eigh()`, `eberly_eigh()`: the eigendecomposition
  used by the trust-region step and the Gauss–Newton pseudo-inverse.
- `exact_chart()`: chart derivatives through the exact exponential instead of the
  second-order one.
- `no_step_cap()`: no `step_limit` (π/2 for SO3); the trust radius alone bounds steps.
- `secular_iterations(k)`: k Newton iterations on the secular equation instead of 8.
"""

import contextlib
import types
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

import manifold_jax._chart as _chart
import manifold_jax._least_squares as _least_squares
import manifold_jax._manifold as _manifold
import manifold_jax._solver as _solver
import manifold_jax._trust_region as _trust_region


def _sweeps_for(dtype) -> int:
    # Cyclic Jacobi converges quadratically once the off-diagonal is below the
    # eigenvalue gaps. Measured on 10⁴ random symmetric 3×3 matrices: 3 sweeps left
    # 7e-6 relative error, 4 reached rounding in float64; in float32 3 reach ~60 eps
    # (`python benchmarks/eigh.py` prints the check on hard matrices too).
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


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def closed_form_eigh3(matrix: Float[Array, "3 3"]) -> tuple[Float[Array, " 3"], Float[Array, "3 3"]]:
    """The eigendecomposition of a symmetric 3×3 matrix in closed form, eigenvalues
    ascending: Eberly's robust method (*A Robust Eigensolver for 3×3 Symmetric
    Matrices*, 2014), with its last step done by one exact 2×2 Jacobi rotation.

    1. The eigenvalues by the trigonometric (Cardano) formula, after scaling by the
       largest entry. The extreme one that is farther from the middle one is
       accurate; the other two may not be when they nearly coincide (the arccos is
       ill-conditioned there), so they are not used.
    2. That extreme eigenvalue's eigenvector, as the longest cross product of two
       rows of A − λI (which has rank 2 there unless A is a multiple of I).
    3. A basis U, V of its orthogonal complement; the 2×2 matrix of A in it is
       diagonalised exactly by one Jacobi rotation, giving the other two pairs.

    Every step is a fixed sequence of elementwise operations (no loop, no sort), and
    the three vectors are orthonormal by construction whatever the input.
    """
    dtype = matrix.dtype
    scale = jnp.max(jnp.abs(matrix))
    safe_scale = jnp.where(scale > 0, scale, 1)
    a = matrix / safe_scale
    a00, a01, a02, a11, a12, a22 = a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]
    mean = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    p = jnp.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    safe_p = jnp.where(p > 0, p, 1)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half_det = jnp.clip(det / (2 * safe_p**3), -1, 1)
    angle = jnp.arccos(half_det) / 3
    # half_det ≥ 0: the largest eigenvalue is the isolated one; else the smallest.
    largest_isolated = half_det >= 0
    beta = jnp.where(largest_isolated, 2 * jnp.cos(angle), 2 * jnp.cos(angle + 2 * jnp.pi / 3))
    isolated = mean + p * beta

    rows = [[a00 - isolated, a01, a02], [a01, a11 - isolated, a12], [a02, a12, a22 - isolated]]
    crosses = [_cross(rows[0], rows[1]), _cross(rows[0], rows[2]), _cross(rows[1], rows[2])]
    norms = [_dot(c, c) for c in crosses]
    pick_0 = (norms[0] >= norms[1]) & (norms[0] >= norms[2])
    pick_1 = ~pick_0 & (norms[1] >= norms[2])
    w = [jnp.where(pick_0, x, jnp.where(pick_1, y, z)) for x, y, z in zip(*crosses)]
    # Near a multiple of I the cross products are tiny, their squares subnormal (in
    # float32): divide by the largest component before normalising.
    largest = jnp.maximum(jnp.maximum(jnp.abs(w[0]), jnp.abs(w[1])), jnp.abs(w[2]))
    # A multiple of I (p = 0), or rounding to a rank-1 A − λI: any unit vector will do.
    degenerate = ~(largest > 0) | (p == 0)
    one, zero = jnp.ones_like(a00), jnp.zeros_like(a00)
    w = [x / jnp.where(degenerate, 1, largest) for x in w]
    inv = jax.lax.rsqrt(jnp.where(degenerate, 1, _dot(w, w)))
    w = [jnp.where(degenerate, e, x * inv) for x, e in zip(w, [one, zero, zero])]

    # An orthonormal basis (U, V) of w⊥, from w's two largest components.
    use_02 = jnp.abs(w[0]) > jnp.abs(w[1])
    u_a = [-w[2], zero, w[0]]
    u_b = [zero, w[2], -w[1]]
    u = [jnp.where(use_02, x, y) for x, y in zip(u_a, u_b)]
    u_inv = jax.lax.rsqrt(_dot(u, u))
    u = [x * u_inv for x in u]
    v = _cross(w, u)

    def apply(x):
        return [a00 * x[0] + a01 * x[1] + a02 * x[2], a01 * x[0] + a11 * x[1] + a12 * x[2], a02 * x[0] + a12 * x[1] + a22 * x[2]]

    au, av = apply(u), apply(v)
    m00, m01, m11 = _dot(u, au), _dot(u, av), _dot(v, av)
    nonzero = m01 != 0
    theta = (m11 - m00) / (2 * jnp.where(nonzero, m01, 1))
    t = jnp.where(nonzero, jnp.where(theta >= 0, 1.0, -1.0) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1)), 0)
    t = t.astype(dtype)
    c = jax.lax.rsqrt(t * t + 1)
    s = t * c
    mu_p, mu_q = m00 - t * m01, m11 + t * m01
    x_p = [c * x - s * y for x, y in zip(u, v)]
    x_q = [s * x + c * y for x, y in zip(u, v)]
    swap = mu_p > mu_q
    mu_lo, mu_hi = jnp.where(swap, mu_q, mu_p), jnp.where(swap, mu_p, mu_q)
    x_lo = [jnp.where(swap, y, x) for x, y in zip(x_p, x_q)]
    x_hi = [jnp.where(swap, x, y) for x, y in zip(x_p, x_q)]
    lam = _dot(w, apply(w))

    values_low = [mu_lo, mu_hi, lam]  # the isolated eigenvalue is the largest
    values_high = [lam, mu_lo, mu_hi]  # ... or the smallest
    vectors_low = [x_lo, x_hi, w]
    vectors_high = [w, x_lo, x_hi]
    values = [jnp.where(largest_isolated, x, y) for x, y in zip(values_low, values_high)]
    vectors = [[jnp.where(largest_isolated, x, y) for x, y in zip(col_l, col_h)] for col_l, col_h in zip(vectors_low, vectors_high)]
    eigenvalues = jnp.stack(values) * safe_scale
    eigenvectors = jnp.stack([jnp.stack(col) for col in vectors], axis=-1)
    return eigenvalues, eigenvectors


def small_eigh(matrix):
    """`closed_form_eigh3` for 3×3 matrices, LAPACK's `eigh` otherwise."""
    if matrix.shape == (3, 3):
        return closed_form_eigh3(matrix)
    return jnp.linalg.eigh(matrix)


class _Namespace(types.SimpleNamespace):
    """A stand-in for a module (`jnp`, `jnp.linalg`) with some names replaced."""

    def __init__(self, base, **replaced):
        super().__init__(**replaced)
        self._base = base

    def __getattr__(self, name):
        return getattr(self._base, name)


@contextlib.contextmanager
def _swap(module, name, value):
    old = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, old)


@contextlib.contextmanager
def patched_eigh(eigh: Callable = jacobi_eigh):
    """Trace with `eigh` as the solvers' eigendecomposition: in place of
    `symmetric_eigh` in the modules that import it (the trust-region step, the
    Gauss–Newton pseudo-inverse), or of `jnp.linalg.eigh` where they call that."""
    with contextlib.ExitStack() as stack:
        for module in (_trust_region, _least_squares):
            if hasattr(module, "symmetric_eigh"):
                stack.enter_context(_swap(module, "symmetric_eigh", eigh))
            else:
                fake_jnp = _Namespace(jnp, linalg=_Namespace(jnp.linalg, eigh=eigh))
                stack.enter_context(_swap(module, "jnp", fake_jnp))
        yield


def lapack_eigh():
    """The solvers with LAPACK's `syevd` (`jnp.linalg.eigh`), one call per matrix."""
    return patched_eigh(jnp.linalg.eigh)


def eberly_eigh():
    """The solvers with `closed_form_eigh3` for 3×3 Hessians."""
    return patched_eigh(small_eigh)


@contextlib.contextmanager
def secular_iterations(count: int):
    """Trace the trust-region step with `count` Newton iterations on the secular
    equation (each is unrolled into the compiled loop body)."""
    with _swap(_trust_region, "_SECULAR_ITERATIONS", count):
        yield


@contextlib.contextmanager
def no_step_cap():
    """Trace the solvers without `step_limit` (SO3.max_step = π/2): the trust radius
    alone bounds the step."""
    with _swap(_solver, "step_limit", lambda y, step: jnp.ones((), step.dtype)):
        yield


@contextlib.contextmanager
def exact_chart():
    """Trace with the chart derivatives taken through the exact retraction."""
    with _swap(_chart, "retract_second_order", _manifold.retract):
        yield


# Edits to `AbstractChartSolver.step`, applied to its *current* source text: if the
# core has moved on and a line is no longer there, the variant refuses to run
# instead of measuring a stale copy.
_CUT_STEP_FIX = (
    "        newton_step = safe_norm(state.step) < 0.99 * state.radius\n",
    "        # Inside the trust region *and* not cut back by step_limit: a cut step is\n"
    "        # not the Newton step, and f can rise along it while the gradient shrinks.\n"
    "        newton_step = (safe_norm(state.step) < 0.99 * state.radius) & (step_limit(y, 1.01 * state.step) >= 1)\n",
)
_GRADIENT_DECREASE_GUARD = (
    "        ratio = jnp.where(newton_step & gradient_shrank, jnp.maximum(ratio, 0.5), ratio)\n",
    "        # f(y) − f(y_eval) from the gradients at both ends (the trapezoid rule: exact\n"
    "        # on a quadratic, and free of the cancellation that blurs the f difference).\n"
    "        gradient_decrease = -0.5 * (state.grad + grad_eval) @ state.step\n"
    "        ratio = jnp.where(\n"
    "            newton_step & gradient_shrank & (gradient_decrease >= 0), jnp.maximum(ratio, 0.5), ratio\n"
    "        )\n",
)
ACCEPTANCE_FIXES = {"cut-step fix": [_CUT_STEP_FIX], "gradient-decrease guard": [_GRADIENT_DECREASE_GUARD]}
ACCEPTANCE_FIXES["both acceptance fixes"] = [_CUT_STEP_FIX, _GRADIENT_DECREASE_GUARD]


def _outdent(text: str) -> str:
    # The edits are written at method-body depth (8 spaces); the dedented source of
    # the method has its body at 4.
    return "".join(line[4:] if line.startswith("    ") else line for line in text.splitlines(keepends=True))


def edited_step(edits: list[tuple[str, str]]) -> Callable:
    """`AbstractChartSolver.step` with `edits` (old line, new lines) applied, compiled
    in the namespace of `manifold_jax._solver`."""
    import inspect
    import textwrap

    source = textwrap.dedent(inspect.getsource(_solver.AbstractChartSolver.step))
    for old, new in edits:
        if _outdent(old) not in source:
            raise LookupError(f"the core's step() no longer contains {old.strip()!r}: update _variants.py")
        source = source.replace(_outdent(old), _outdent(new))
    namespace = dict(vars(_solver))
    exec(compile(source, "<edited AbstractChartSolver.step>", "exec"), namespace)
    return namespace["step"]


@contextlib.contextmanager
def acceptance_fix(name: str):
    """Trace the chart solvers with the step() edits `ACCEPTANCE_FIXES[name]`."""
    with _swap(_solver.AbstractChartSolver, "step", edited_step(ACCEPTANCE_FIXES[name])):
        yield


@contextlib.contextmanager
def combined(*factories: Callable[[], contextlib.AbstractContextManager]):
    """Several of the variants above at once."""
    with contextlib.ExitStack() as stack:
        for factory in factories:
            stack.enter_context(factory())
        yield


@contextlib.contextmanager
def nothing():
    yield


def traced_with(context: Callable[[], contextlib.AbstractContextManager], fn: Callable) -> Callable:
    """`fn`, whose tracing (hence everything jitted from it) happens inside `context()`."""

    def wrapped(*args, **kwargs):
        with context():
            return fn(*args, **kwargs)

    return wrapped
