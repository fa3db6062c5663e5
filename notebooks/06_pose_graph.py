# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 06 · A pose graph from a g2o file
#
# A pose graph couples many poses in one objective: a robot's trajectory $T_0, \dots, T_{K-1}$
# in SE(3), known only through noisy relative measurements $T_{ij} \approx T_i^{-1} T_j$ between
# some pairs: odometry between consecutive poses, and *loop closures* where the robot
# recognises a place it has seen before. The estimate minimises (GTSAM's `BetweenFactor` error)
#
# $$f(T) = \tfrac12 \sum_{(i,j)} e_{ij}^\top \Omega_{ij}\, e_{ij}, \qquad
# e_{ij} = \operatorname{Log}\!\big(T_{ij}^{-1}\, T_i^{-1} T_j\big) \in \mathbb{R}^6,$$
#
# with $\Omega_{ij}$ the information (inverse covariance) of the measurement and Log the
# logarithm of SE(3) in the order $(\omega, \rho)$, rotation first. The unknown is one batched
# `mj.SE3` of K poses, a product of K manifolds: `mj.minimise` takes Newton steps in the
# product of their charts. This notebook
#
# 1. makes a small noisy pose graph (poses on a sphere, as in g2o's and GTSAM's examples),
#    writes it as a g2o file and reads it back with `mj.g2o`;
# 2. initialises it rotations first, then translations (`pose_graph_initialisation`);
# 3. solves it with `mj.minimise`, records the cost at every step, and plots the trajectory
#    before and after;
# 4. checks the answer against oracles that share no code with the library: the cost written
#    in NumPy, its finite-difference gradient, noise-free data, and GTSAM where it is installed.

# %%
# %matplotlib inline
import pathlib
import tempfile
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optimistix as optx
import scipy.linalg
from scipy.spatial.transform import Rotation

import manifold_jax as mj

jax.config.update("jax_enable_x64", True)

# %% [markdown]
# ## A noisy pose graph
#
# K = 50 poses on five rings of a sphere of radius 10, each looking along its ring (x east,
# z outwards), visited ring after ring. The edges: odometry from each pose to the next, and a
# loop closure from each pose to the one above it on the next ring. Each measurement is the
# true relative pose perturbed by $\operatorname{Exp}(\xi)$, $\xi \sim N(0, \Sigma)$ with
# $\sigma_\omega = 0.02$ rad and $\sigma_\rho = 0.05$, and carries its exact information
# $\Omega = \Sigma^{-1}$: the cost is the negative log-likelihood. The initial estimate is the
# odometry chained from the first pose, *dead reckoning*: what a robot knows before it uses
# its loop closures.


# %%
def hat(w):
    """Cross-product matrices of vectors (..., 3)."""
    z = np.zeros(w.shape[:-1])
    x, y, v = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([np.stack([z, -v, y], -1), np.stack([v, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def homogeneous(R, t):
    T = np.tile(np.eye(4), (*R.shape[:-2], 1, 1))
    T[..., :3, :3], T[..., :3, 3] = R, t
    return T


def twist(xi):
    """The 4×4 matrix of ξ = (ω, ρ): its matrix exponential is Exp(ξ)."""
    out = np.zeros((4, 4))
    out[:3, :3], out[:3, 3] = hat(xi[:3]), xi[3:]
    return out


rings, per_ring, radius = 5, 10, 10.0
K = rings * per_ring
ring, index = np.divmod(np.arange(K), per_ring)
azimuth, elevation = 2 * np.pi * index / per_ring, -np.pi / 2 + np.pi * (ring + 0.5) / rings
outward = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1)
east = np.stack([-np.sin(azimuth), np.cos(azimuth), np.zeros(K)], -1)
truth = homogeneous(np.stack([east, np.cross(outward, east), outward], -1), radius * outward)

i = np.r_[np.arange(K - 1), np.arange(K - per_ring)]  # odometry k → k+1, then loop closures k → k + per_ring
j = np.r_[np.arange(1, K), np.arange(per_ring, K)]
sigma = np.array([0.02] * 3 + [0.05] * 3)
information = np.broadcast_to(np.diag(1 / sigma**2), (len(i), 6, 6))
rng = np.random.default_rng(0)
exact = np.linalg.inv(truth[i]) @ truth[j]
measured = np.array([T @ scipy.linalg.expm(twist(sigma * rng.normal(size=6))) for T in exact])

dead_reckoning = [truth[0]]
for step in measured[: K - 1]:  # the odometry edges, in order
    dead_reckoning.append(dead_reckoning[-1] @ step)
dead_reckoning = np.array(dead_reckoning)
print(f"{K} poses, {len(i)} edges ({K - 1} odometry, {len(i) - K + 1} loop closures)")

# %% [markdown]
# ## The objective in NumPy, an oracle
#
# The checks below need the cost written independently of the library. The logarithm of
# SE(3) in closed form: $\omega = \operatorname{Log} R$ (scipy's rotation vector) and
# $\rho = V(\omega)^{-1} t$ with
# $V^{-1} = I - \tfrac12 W + \big(1 - \tfrac\theta2 \cot\tfrac\theta2\big) W^2 / \theta^2$,
# $W = \hat\omega$, $\theta = |\omega|$ (its Taylor series $1/12 + \theta^2/720$ for tiny
# $\theta$); checked here against scipy's matrix logarithm on a quarter of the edges.


# %%
def se3_log(T):
    """(ω, ρ) of 4×4 matrices (m, 4, 4)."""
    omega = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    theta = np.linalg.norm(omega, axis=-1)[:, None, None]
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    c = np.where(small, 1 / 12 + theta**2 / 720, (1 - safe / 2 / np.tan(safe / 2)) / safe**2)
    W = hat(omega)
    V_inverse = np.eye(3) - W / 2 + c * W @ W
    return np.concatenate([omega, np.einsum("mab,mb->ma", V_inverse, T[:, :3, 3])], axis=-1)


def numpy_cost(T, measured=measured):
    e = se3_log(np.linalg.inv(measured) @ np.linalg.inv(T[i]) @ T[j])
    return 0.5 * np.einsum("ma,mab,mb->", e, information, e)


relative = (np.linalg.inv(measured) @ np.linalg.inv(dead_reckoning[i]) @ dead_reckoning[j])[::4]
by_logm = np.array([np.real(scipy.linalg.logm(r)) for r in relative])
by_logm = np.concatenate([by_logm[:, [2, 0, 1], [1, 2, 0]], by_logm[:, :3, 3]], axis=-1)
print(f"|se3_log − logm| = {np.abs(se3_log(relative) - by_logm).max():.1e}")
assert np.allclose(se3_log(relative), by_logm, atol=1e-10)

# %% [markdown]
# ## Into a g2o file and back
#
# `mj.g2o.write` writes `VERTEX_SE3:QUAT` and `EDGE_SE3:QUAT` lines (the translation, the
# quaternion scalar-last, then the upper triangle of the information in g2o's
# (translation, rotation) order); `mj.g2o.read` returns the poses, the edges as a
# `mj.objectives.PoseGraph` and the file's vertex ids.


# %%
def se3(T):
    """A batched mj.SE3 of 4×4 matrices (quaternions by scipy, scalar first)."""
    wxyz = Rotation.from_matrix(T[:, :3, :3]).as_quat(scalar_first=True)
    return mj.SE3(mj.SO3(jnp.asarray(wxyz)), jnp.asarray(T[:, :3, 3]))


def matrices(poses):
    """4×4 matrices of a batched mj.SE3."""
    R = Rotation.from_quat(np.asarray(poses.rotation.wxyz), scalar_first=True).as_matrix()
    return homogeneous(R, np.asarray(poses.translation))


directory = pathlib.Path(tempfile.mkdtemp())
path = directory / "sphere.g2o"
mj.g2o.write(path, se3(dead_reckoning), mj.objectives.PoseGraph(i, j, se3(measured), information, num_nodes=K))
lines = path.read_text().splitlines()
print(lines[0][:96], "…")
print(lines[K][:96], "…")

data = mj.g2o.read(path)
graph = data.graph
assert graph.num_nodes == K and np.array_equal(graph.i, i) and np.array_equal(graph.j, j)
assert np.allclose(matrices(data.poses), dead_reckoning, atol=1e-12)
assert np.allclose(matrices(graph.measurements), measured, atol=1e-12)
assert np.allclose(graph.information, information, rtol=1e-12)

# %% [markdown]
# ## Initialisation: rotations first, then translations
#
# Dead reckoning accumulates every odometry error, so it is far from the answer, and a local
# method started there may need many steps or, on larger graphs, find another minimum. The
# rotation-then-translation initialisation (Carlone et al., ICRA 2015) uses every edge instead:
#
# 1. the rotations by the chordal relaxation: the matrices $X_k \in \mathbb{R}^{3\times3}$
#    minimising $\sum w_{ij} \|X_j - X_i R_{ij}\|_F^2$ with $X_0 = I$, a linear least-squares
#    problem, each then projected onto SO(3) (`chordal_initialisation`);
# 2. given those, the translations minimising $\sum w_{ij} |t_j - t_i - R_i t_{ij}|^2$ with
#    $t_0 = 0$, linear again.
#
# Both are solved matrix-free by conjugate gradients. The result has pose 0 at the identity:
# the gauge (a common motion of all poses, which leaves $f$ unchanged) is fixed there.

# %%
start = mj.objectives.pose_graph_initialisation(graph)
print(f"cost at dead reckoning:    {numpy_cost(dead_reckoning):9.2f}")
print(f"cost at the initial guess: {numpy_cost(matrices(start)):9.2f}")

# %% [markdown]
# ## Solve, and watch the cost
#
# `mj.Newton` works with a dense chart Hessian H for small tangent spaces and, from
# `manifold_jax._solver._newton.OPERATOR_THRESHOLD` = 60 dimensions on, with products $Hv$ only
# (truncated conjugate gradients, never forming H): the path for graphs of thousands of
# poses. Here $6K = 300$; the dense H is cheap at that size, its solver compiles faster, and it
# gives the whole spectrum at the solution, so the notebook asks for it with
# `hessian="dense"`. (Leave the argument out for the default.)
#
# To see the cost at every step of the solve itself, the solver is `mj.Newton` with one
# addition: after each step, `jax.debug.callback` hands the cost and gradient norm at the
# accepted point back to Python. It runs inside the compiled loop: no second compilation, and
# the record is of this very solve.

# %%
history = []


class RecordingNewton(mj.Newton):
    """mj.Newton that appends (f, |g|) at each step's accepted point to `history`."""

    def step(self, fn, y, args, options, state, tags):
        y, state, aux = super().step(fn, y, args, options, state, tags)
        jax.debug.callback(lambda f, g: history.append((float(f), float(g))), state.f, jnp.linalg.norm(state.grad))
        return y, state, aux


solver = RecordingNewton(hessian="dense")
solve = jax.jit(lambda y0, graph: mj.minimise(mj.objectives.pose_graph_cost, y0, graph, solver=solver))

clock = time.perf_counter()
sol = jax.block_until_ready(solve(start, graph))
print(f"compile and solve: {time.perf_counter() - clock:.1f} s")
print(
    f"{int(sol.stats['num_steps'])} steps, f = {float(sol.stats['value']):.10f}, |g| = {float(sol.stats['grad_norm']):.1e}"
)
print("successful:", bool(sol.result == optx.RESULTS.successful))
assert sol.result == optx.RESULTS.successful
f_min = float(sol.stats["value"])
recorded = np.array(history)
# One record per step, the first at the start, the last at the solution. A step is accepted
# where it decreases f, or, once the decrease is below what f's rounding can register,
# where the gradient shrank: f may then rise by its rounding, no more.
assert len(recorded) == int(sol.stats["num_steps"]) and recorded[-1, 0] == f_min
assert np.isclose(recorded[0, 0], numpy_cost(matrices(start)), rtol=1e-12)
assert np.all(np.diff(recorded[:, 0]) <= 100 * np.finfo(np.float64).eps * f_min)
# Faster than linear: each ratio |g_k+1| / |g_k| far below the one before, until |g|
# reaches the rounding level of f's gradient (f's rounding, eps·f, over √n coordinates,
# with room to spare): a last step there only confirms the floor.
floor = 1e3 * np.finfo(np.float64).eps * f_min * np.sqrt(6 * K)
ratios = (recorded[1:, 1] / recorded[:-1, 1])[recorded[1:, 1] > floor]
assert len(ratios) >= 3 and np.all(ratios[1:] < 0.1 * ratios[:-1])

# %% [markdown]
# Each record is the cost and gradient norm at the point the solver holds after that step (a
# rejected trial would leave them unchanged). From the initialisation a few Newton steps
# suffice, and near the minimum the convergence is quadratic: the gap to the final cost and the
# gradient norm each roughly square from one step to the next.

# %%
steps = np.arange(len(recorded))
gap = recorded[:, 0] - f_min
above = gap > 1e-12 * f_min  # the last record is the solution itself
for k, (f, g) in enumerate(recorded):
    print(f"step {k}: f = {f:.10f}   f − f(solution) = {f - f_min:.1e}   |g| = {g:.1e}")
fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
axes[0].semilogy(steps[above], gap[above], "o-")
axes[0].set_ylabel("f − f(solution)")
axes[1].semilogy(steps, recorded[:, 1], "o-", color="C2")
axes[1].set_ylabel("|g| (chart gradient norm)")
for ax in axes:
    ax.set_xlabel("step")
    ax.grid(True, which="both", alpha=0.3)
fig.suptitle(f"mj.minimise on the pose graph, cost {recorded[0, 0]:.1f} → {f_min:.4f}")
plt.tight_layout()
plt.show()


# %% [markdown]
# ## Before and after
#
# Each estimate is drawn in the world frame of the truth through its first pose,
# $T_\text{true,0}\, \hat T_0^{-1} \hat T_k$: the gauge is free, so an estimate is defined
# only up to a common motion. Grey: the true trajectory; blue: the estimate's odometry chain;
# dotted: its loop closures.


# %%
def in_world(T):
    return truth[0] @ np.linalg.inv(T[0]) @ T


estimates = {
    "dead reckoning (the file)": in_world(dead_reckoning),
    "initialisation": in_world(matrices(start)),
    "solution": in_world(matrices(sol.value)),
}
fig = plt.figure(figsize=(13, 4.4))
for k, (name, T) in enumerate(estimates.items()):
    ax = fig.add_subplot(1, 3, k + 1, projection="3d")
    ax.plot(*truth[:, :3, 3].T, color="0.7", lw=1)
    ax.plot(*T[:, :3, 3].T, "o-", ms=2.5, lw=1, color="C0")
    for a, b in zip(i[K - 1 :], j[K - 1 :]):
        ax.plot(*T[[a, b], :3, 3].T, ":", color="C1", lw=0.8)
    error = np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=-1)
    ax.set_title(f"{name}\nmean position error {error.mean():.2f}", fontsize=10)
    ax.set_box_aspect((1, 1, 1))
    ax.set(xlim=(-13, 13), ylim=(-13, 13), zlim=(-13, 13))
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Checks against independent oracles
#
# **The cost.** The NumPy cost at the solution is the solver's. **A stationary point**, by
# central differences of the NumPy cost along each of the $6K$ coordinates of the chart
# $T_k \mapsto \langle R_k \operatorname{Exp}(\omega), t_k + \rho\rangle$: at the solution the
# gradient vanishes to the differences' accuracy; at the initialisation it does not.


# %%
def fd_gradient(T, h=1e-6):
    gradient = np.zeros((K, 6))
    for k in range(K):
        for d in range(6):
            plus, minus = T.copy(), T.copy()
            if d < 3:
                turn = Rotation.from_rotvec(h * np.eye(3)[d]).as_matrix()
                plus[k, :3, :3], minus[k, :3, :3] = T[k, :3, :3] @ turn, T[k, :3, :3] @ turn.T
            else:
                plus[k, d - 3, 3] += h
                minus[k, d - 3, 3] -= h
            gradient[k, d] = (numpy_cost(plus) - numpy_cost(minus)) / (2 * h)
    return gradient


T_start, T_sol = matrices(start), matrices(sol.value)
print(f"cost at the solution: mj {f_min:.12f}, NumPy {numpy_cost(T_sol):.12f}")
assert np.isclose(numpy_cost(T_sol), f_min, rtol=1e-12)

g_start, g_sol = np.abs(fd_gradient(T_start)).max(), np.abs(fd_gradient(T_sol)).max()
print(f"largest gradient entry: {g_start:.1e} at the initialisation, {g_sol:.1e} at the solution")
assert g_sol < 1e-6 * g_start

# %% [markdown]
# **A minimum, and the gauge.** The dense chart Hessian at the solution (`sol.stats["hessian"]`)
# has six eigenvalues at zero, up to rounding: the six directions of a common motion of all
# poses, along which $f$ is constant. Every other eigenvalue is positive.

# %%
eigenvalues = np.linalg.eigvalsh(np.asarray(sol.stats["hessian"]))
print("smallest eigenvalues:", np.array2string(eigenvalues[:8], precision=2), " largest:", f"{eigenvalues[-1]:.2e}")
assert np.all(np.abs(eigenvalues[:6]) < 1e-8 * eigenvalues[-1]) and eigenvalues[6] > 1e-4 * eigenvalues[-1]

# %% [markdown]
# **Noise-free data.** With exact measurements the truth has cost 0, and the initialisation
# alone recovers it, in its gauge with pose 0 at the identity: $T_\text{true,0}^{-1} T_{\text{true},k}$.

# %%
exact_graph = mj.objectives.PoseGraph(graph.i, graph.j, se3(exact), graph.information, num_nodes=K)
exact_start = matrices(mj.objectives.pose_graph_initialisation(exact_graph))
in_gauge = np.linalg.inv(truth[0]) @ truth
print(
    f"cost at the truth: {numpy_cost(truth, exact):.1e};  |initialisation − truth| = {np.abs(exact_start - in_gauge).max():.1e}"
)
assert numpy_cost(truth, exact) < 1e-20
assert np.abs(exact_start - in_gauge).max() < 1e-8

# %% [markdown]
# **GTSAM**, where it is installed (`pip install gtsam`; not a dependency of the library): its
# `readG2o` of the same file, with its own information convention and Pose3 logarithm, gives
# the same cost at the solution, and its Levenberg–Marquardt from the same initialisation
# reaches the same minimum (a prior on pose 0 fixes its gauge; its error is not counted).

# %%
try:
    import gtsam
except ImportError:
    gtsam = None
    print("gtsam is not installed: skipped")

if gtsam is not None:
    factors, _ = gtsam.readG2o(str(path), True)

    def values(T):
        out = gtsam.Values()
        for k in range(K):
            out.insert(k, gtsam.Pose3(T[k]))
        return out

    at_solution = factors.error(values(T_sol))
    prior = gtsam.PriorFactorPose3(0, gtsam.Pose3(T_start[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
    factors.add(prior)
    result = gtsam.LevenbergMarquardtOptimizer(factors, values(T_start), gtsam.LevenbergMarquardtParams()).optimize()
    gtsam_minimum = factors.error(result) - prior.error(result)
    print(f"GTSAM's graph.error at the solution: {at_solution:.12f} (mj: {f_min:.12f})")
    print(f"GTSAM's Levenberg–Marquardt minimum: {gtsam_minimum:.12f}")
    assert np.isclose(at_solution, f_min, rtol=1e-12)
    assert np.isclose(gtsam_minimum, f_min, rtol=1e-9)

# %% [markdown]
# Last, the solution goes back into a g2o file, with the file's vertex ids, for any other tool.

# %%
mj.g2o.write(directory / "solved.g2o", sol.value, graph, ids=data.ids)
assert np.allclose(matrices(mj.g2o.read(directory / "solved.g2o").poses), T_sol, atol=1e-12)
