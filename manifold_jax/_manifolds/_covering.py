"""Deterministic, near-uniform point sets on SO(3), S² and the lines' directions, as
starting points for `multistart`.

A local solver converges to the optimum of the basin it starts in; a set of starts
whose *covering radius* (the largest distance from any point of the manifold to its
nearest start) is small puts a start in every basin wider than that radius. The
sets here are built in float64 NumPy, at trace time, in two stages:

1. a low-discrepancy spiral: Alexa's super-Fibonacci spiral on the unit quaternions
    (*Super-Fibonacci Spirals: Fast, Low-Discrepancy Sampling of SO(3)*, CVPR 2022)
    and the Fibonacci sphere on S²;
2. a fixed number of steps of repulsion (gradient descent on the Riesz energy Σ 1/d²
    of the chordal distances d, in the metric of the manifold: on SO(3) and for
    unoriented directions q and −q are one point). The spirals alone leave holes for
    small k (two super-Fibonacci quaternions of k = 2 are nearly antipodal, i.e.
    nearly the same rotation); repulsion closes them, e.g. k = 4 and k = 12 come
    close to the covering radii of the half-turn and the tetrahedral groups.
    Repulsion costs O(k²) per step, so it is applied only up to `_REFINE_UP_TO`
    points; larger sets are the spirals as they are.

Finally the set is turned rigidly (an isometry, so the covering radius is unchanged)
so that its first point is the identity rotation, resp. ẑ: a multistart from
`covering(k)` always includes the default start of a single solve.

The covering radii for k = 1..64 are measured by `python benchmarks/covering.py`.
"""

import numpy as np

# ψ with ψ⁴ = ψ + 4, and √2: Alexa's two irrational winding numbers.
_PSI = 1.533751168755204288118041
_PHI = np.sqrt(2.0)
_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
_REFINE_UP_TO = 1024
_REFINE_STEPS = 300


def _check_count(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"covering: k must be a positive integer (a static Python int); got {k!r}.")
    return int(k)


def _repel(points: np.ndarray, antipodal: bool) -> np.ndarray:
    """`_REFINE_STEPS` projected gradient steps on Σ_{i<j} 1/d²_ij for unit vectors,
    d² = 2 − 2c (the sphere) or 1 − c² (antipodal points identified), c = pᵢ·pⱼ.

    The exponent (Riesz s = 2) and the step count were chosen by the measured covering
    radius on SO(3) for k ≤ 64 (s = 2, 4, 8, 16 and 300 or 1000 steps tried; no other
    choice was clearly better; `python benchmarks/covering.py`). The step moves
    the point with the largest force by `rate` radians; the rate shrinks with k like
    the spacing."""
    k, dim = points.shape
    if k < 2 or k > _REFINE_UP_TO:
        return points
    rate = 0.05 / k ** (1.0 / (dim - 1))
    off_diagonal = ~np.eye(k, dtype=bool)
    for _ in range(_REFINE_STEPS):
        c = points @ points.T
        d2 = np.where(off_diagonal, (1 - c**2) if antipodal else (2 - 2 * c), 1.0)
        # -∂E/∂pᵢ = Σⱼ (1/d⁴) ∂(d²)/∂pᵢ·(−1), and ∂(d²)/∂pᵢ is −2c pⱼ resp. −2 pⱼ.
        weight = np.where(off_diagonal, 2 * (c if antipodal else 1.0) / np.maximum(d2, 1e-12) ** 2, 0.0)
        force = -(weight @ points)
        force -= np.sum(force * points, axis=1, keepdims=True) * points
        largest = np.max(np.linalg.norm(force, axis=1))
        if not largest > 0:
            break
        points = points + rate * force / largest
        points /= np.linalg.norm(points, axis=1, keepdims=True)
    return points


def rotations(k: int) -> np.ndarray:
    """k unit quaternions wxyz (float64, shape (k, 4), w ≥ 0), the first the identity:
    a super-Fibonacci spiral, repelled on SO(3) = S³/±1."""
    k = _check_count(k)
    s = np.arange(k) + 0.5
    r, big_r = np.sqrt(s / k), np.sqrt(1 - s / k)
    alpha, beta = 2 * np.pi * s / _PHI, 2 * np.pi * s / _PSI
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], axis=-1)
    q = _repel(q, antipodal=True)
    # q₀* ⊗ qᵢ: a left translation, an isometry of SO(3), taking q₀ to the identity.
    # (NumPy float64 whatever JAX's precision, so not `_quaternion.multiply`: the
    # Hamilton product by p = q₀* as the matrix of p ⊗ ·.)
    w, x, y, z = q[0] * np.array([1.0, -1.0, -1.0, -1.0])
    left = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    q = q @ left.T
    q[0] = (1.0, 0.0, 0.0, 0.0)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _turn_first_to_z(points: np.ndarray) -> np.ndarray:
    """The points turned rigidly so that the first is exactly ẑ (Rodrigues' formula
    for the shortest rotation; a half turn about x̂ when the first is −ẑ)."""
    p = points[0]
    axis = np.cross(p, [0.0, 0.0, 1.0])
    sine, cosine = np.linalg.norm(axis), p[2]
    if sine < 1e-12:
        turn = np.eye(3) if cosine > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        a = axis / sine
        cross = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        turn = np.eye(3) + sine * cross + (1 - cosine) * cross @ cross
    out = points @ turn.T
    out[0] = (0.0, 0.0, 1.0)
    return out


def _fibonacci_sphere(k: int, antipodal: bool) -> np.ndarray:
    # z evenly spaced in area: on all of S², or on the upper hemisphere when antipodal
    # points are one (a Fibonacci spiral on z ∈ (0, 1]).
    i = np.arange(k) + 0.5
    z = 1 - i / k if antipodal else 1 - 2 * i / k
    rho = np.sqrt(np.maximum(0.0, 1 - z**2))
    phi = _GOLDEN_ANGLE * np.arange(k)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=-1)


def directions(k: int) -> np.ndarray:
    """k unit vectors (float64, shape (k, 3)), the first ẑ: a Fibonacci sphere,
    repelled on S²."""
    k = _check_count(k)
    return _turn_first_to_z(_repel(_fibonacci_sphere(k, antipodal=False), antipodal=False))


def axes(k: int) -> np.ndarray:
    """k unit vectors (float64, shape (k, 3), z ≥ 0), the first ẑ, spread over the
    *unoriented* directions (v and −v one point): a Fibonacci spiral on the upper
    hemisphere, repelled with antipodes identified."""
    k = _check_count(k)
    v = _turn_first_to_z(_repel(_fibonacci_sphere(k, antipodal=True), antipodal=True))
    # The upper hemisphere (z = 0 exactly is left as it is: either sign is the same axis).
    return v * np.where(v[:, 2:] < 0, -1.0, 1.0)
