# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 · Related manifolds: S², lines, SE(3) and a camera pose
#
# The paper builds charts for other manifolds from the SO(3) chart, so that the same Newton
# method runs on each; `mj.minimise` works on all of them unchanged.
#
# | manifold | chart at the current point | tangent | eq. |
# |---|---|---|---|
# | `mj.S2`, directions $v = R\hat z$ | $R_0 e^{J(\omega_x, \omega_y, 0)} \hat z$ | $(\omega_x, \omega_y)$ | 11 |
# | `mj.Line3`, lines $\langle R\hat z,\ R(a\hat x + b\hat y)\rangle$ | $\langle R_0 e^{J(\omega_x, \omega_y, 0)},\ a_0 + \alpha,\ b_0 + \beta\rangle$ | $(\omega_x, \omega_y, \alpha, \beta)$ | 12 |
# | `mj.SE3`, motions $x \mapsto Rx + T$ | $\langle R_0 e^{J(\omega)},\ T_0 + t\rangle$ | $(\omega, t)$ | 10 |
#
# Each section fits one of them and checks it against a closed form (eigenvectors, PCA, the
# Kabsch SVD) or the known truth, with a 3-D plot. Each solve is wrapped in `jax.jit`, as in
# a program: traced and compiled once, at its first call.

# %%
# %matplotlib inline
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial.transform import Rotation

import manifold_jax as mj

jax.config.update("jax_enable_x64", True)
rng = np.random.default_rng(4)

# %% [markdown]
# ## A direction on S²: maximise $v^\top A v$
#
# Over unit vectors, $v^\top A v$ is largest at the eigenvector of the symmetric $A$ with the
# largest eigenvalue (and its negative). A point of `mj.S2` is stored as a rotation $R_0$ with
# $v = R_0\hat z$; the chart turns $\hat z$ only about axes in the xy-plane, two dimensions.

# %%
X = rng.normal(size=(3, 3))
A = jnp.asarray(X @ X.T)


def rayleigh(direction, A):
    v = direction.vector
    return v @ A @ v


start = mj.S2.from_vector(jnp.array([1.0, 1.0, 1.0]))
sol = jax.jit(lambda A: mj.maximise(rayleigh, start, A))(A)
eigenvalues, eigenvectors = np.linalg.eigh(np.asarray(A))
v_fit, v_top = np.asarray(sol.value.vector), eigenvectors[:, -1]
print("maximum found:", float(sol.stats["value"]), "  largest eigenvalue:", eigenvalues[-1])
print("|v_fit × v_top| =", np.linalg.norm(np.cross(v_fit, v_top)), "  steps:", int(sol.stats["num_steps"]))
assert np.isclose(sol.stats["value"], eigenvalues[-1], rtol=1e-12)
assert np.linalg.norm(np.cross(v_fit, v_top)) < 1e-8

# %% [markdown]
# The solver's path from the same start: its accepted points, by running the optimistix
# `init`/`step` loop by hand as in notebook 01 (`maximise` minimises $-f$):

# %%
solver = mj.Newton()
negated = lambda direction, A: (-rayleigh(direction, A), None)
state = solver.init(negated, start, A, {}, jax.ShapeDtypeStruct((), jnp.float64), None, frozenset())
step = jax.jit(lambda y, state: solver.step(negated, y, A, {}, state, frozenset())[:2])
y, iterates = start, [np.asarray(start.vector)]
while not bool(state.terminate):
    y, state = step(y, state)
    if not np.allclose(y.vector, iterates[-1]):  # a rejected step leaves y where it was
        iterates.append(np.asarray(y.vector))
iterates = np.array(iterates)
assert np.linalg.norm(np.cross(iterates[-1], v_top)) < 1e-8

# Each step drawn as the great-circle arc between successive iterates.
t = np.linspace(0, 1, 20)[:, None]
arcs = np.concatenate([(1 - t) * a + t * b for a, b in zip(iterates[:-1], iterates[1:])])
arcs /= np.linalg.norm(arcs, axis=1, keepdims=True)

fig = plt.figure(figsize=(5, 5))
ax = fig.add_subplot(projection="3d")
s, t = np.meshgrid(np.linspace(0, np.pi, 30), np.linspace(0, 2 * np.pi, 60))
ax.plot_surface(np.sin(s) * np.cos(t), np.sin(s) * np.sin(t), np.cos(s), alpha=0.08, color="grey")
ax.plot(*arcs.T, color="C0")
ax.plot(*iterates.T, "o", color="C0", label=f"Newton iterates ({len(iterates) - 1} steps)")
for k, (value, vector) in enumerate(zip(eigenvalues, eigenvectors.T)):
    ax.plot(*np.stack([-vector, vector]).T, "--", color=f"C{k + 1}", label=f"eigenvector, λ = {value:.2f}")
ax.set_box_aspect((1, 1, 1))
ax.set_title("maximise vᵀAv on S²")
ax.legend(loc="upper left", fontsize=8)
plt.show()

# %% [markdown]
# ## A 3-D line fitted to points (against PCA)
#
# `mj.Line3` is the 4-dof manifold of infinite lines: a direction on S² and an offset
# $(a, b)$ in the plane perpendicular to it. The orthogonal least-squares line minimises the
# sum of squared perpendicular distances, $\sum_i \operatorname{dist}(x_i, \ell)^2$. Its closed
# form is PCA: the line through the centroid along the principal axis of the points.

# %%
direction_true = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
along = rng.uniform(-3, 3, size=40)
points = np.array([1.0, -1.0, 2.0]) + along[:, None] * direction_true + 0.1 * rng.normal(size=(40, 3))


def line_cost(line, points):
    return jnp.sum(line.distance(points) ** 2)


start_line = mj.Line3.from_point_direction(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
sol = jax.jit(lambda points: mj.minimise(line_cost, start_line, points))(jnp.asarray(points))
line = sol.value

centroid = points.mean(axis=0)
_, _, Vt = np.linalg.svd(points - centroid)
pca_direction = Vt[0]
pca_line = mj.Line3.from_point_direction(jnp.asarray(centroid), jnp.asarray(pca_direction))
print("|direction × PCA direction| =", np.linalg.norm(np.cross(line.direction, pca_direction)))
print("|closest point − PCA's|     =", np.linalg.norm(line.point - pca_line.point))
print(
    "cost: fit",
    float(sol.stats["value"]),
    " PCA",
    float(line_cost(pca_line, points)),
    "  steps:",
    int(sol.stats["num_steps"]),
)
assert bool(line.same_line(pca_line, atol=1e-8))

# %%
fig = plt.figure(figsize=(5, 5))
ax = fig.add_subplot(projection="3d")
ax.scatter(*points.T, s=8, color="grey", label="points")
segment = np.asarray(line.point) + np.linspace(-4, 4, 2)[:, None] * np.asarray(line.direction)
ax.plot(*segment.T, color="C0", lw=2, label="mj.Line3 fit")
pca_segment = centroid + np.linspace(-4, 4, 2)[:, None] * pca_direction
ax.plot(*pca_segment.T, "--", color="C1", lw=2, label="PCA")
ax.scatter(*np.asarray(line.point), color="C0", marker="x", s=60, label="closest point to the origin")
ax.set_box_aspect(np.ptp(points, axis=0))
ax.set_title("orthogonal line fit")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## SE(3) point registration (against Kabsch)
#
# Find the motion $x \mapsto Rx + T$ that best maps points $x_i$ to their noisy images $y_i$:
# minimise $\sum_i |y_i - (R x_i + T)|^2$ over `mj.SE3`, whose chart is the paper's product
# chart (eq. 10), rotation and translation moving independently. The closed form is Kabsch's:
# centre both sets, take the SVD rotation, then $T = \bar y - R \bar x$.

# %%
x = rng.normal(size=(30, 3))
motion_true = mj.SE3(mj.SO3.from_matrix(Rotation.random(None, rng).as_matrix()), jnp.array([0.5, -1.0, 2.0]))
y = np.asarray(motion_true.apply(jnp.asarray(x))) + 0.02 * rng.normal(size=(30, 3))


def registration_cost(motion, data):
    x, y = data
    return jnp.sum((y - motion.apply(x)) ** 2)


sol = jax.jit(lambda data: mj.minimise(registration_cost, mj.SE3.identity(), data))((jnp.asarray(x), jnp.asarray(y)))
x_bar, y_bar = x.mean(axis=0), y.mean(axis=0)
R_kabsch = mj.objectives.wahba_svd(y - y_bar, x - x_bar)  # the rotation taking the centred x's onto the y's
T_kabsch = y_bar - R_kabsch @ x_bar
R_fit, T_fit = np.asarray(sol.value.rotation.as_matrix()), np.asarray(sol.value.translation)
print("rotation angle to Kabsch:", Rotation.from_matrix(R_fit.T @ R_kabsch).magnitude(), "rad")
print("|T − T_Kabsch| =", np.linalg.norm(T_fit - T_kabsch), "  steps:", int(sol.stats["num_steps"]))
assert Rotation.from_matrix(R_fit.T @ R_kabsch).magnitude() < 1e-9 and np.linalg.norm(T_fit - T_kabsch) < 1e-9

# %%
fig = plt.figure(figsize=(5, 5))
ax = fig.add_subplot(projection="3d")
moved = np.asarray(sol.value.apply(jnp.asarray(x)))
ax.scatter(*x.T, s=10, color="grey", label="x (model)")
ax.scatter(*y.T, s=10, color="C1", label="y (observed)")
ax.scatter(*moved.T, s=30, facecolors="none", edgecolors="C0", label="R x + T (fit)")
for a, b in zip(x[::3], moved[::3]):
    ax.plot(*np.stack([a, b]).T, color="C0", lw=0.5, alpha=0.5)
ax.set_box_aspect(np.ptp(np.concatenate([x, y]), axis=0))
ax.set_title("SE(3) registration")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## A camera pose from image points
#
# The paper opens with this problem: a camera sees known 3-D points $X_i$ at image points
# $p_i$; find its pose. With the camera at pose $\langle R, T\rangle$ (world to camera,
# $X \mapsto RX + T$) and unit focal length, $X_i$ projects to $\pi(RX_i + T)$, where
# $\pi(x, y, z) = (x/z, y/z)$. Minimise the reprojection error
# $\sum_i |p_i - \pi(R X_i + T)|^2$ over SE(3). It has no closed form; here the check is
# the true pose the images were made with. The images are noise-free, so the fit must recover
# it exactly.

# %%
corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
world = np.concatenate([corners, rng.uniform(-1, 1, size=(8, 3))])  # a cube and some points
camera_true = mj.SE3(mj.SO3.exp(jnp.array([0.2, -0.3, 0.1])), jnp.array([0.3, -0.2, 6.0]))


def project(pose, X):
    x = pose.apply(X)
    return x[..., :2] / x[..., 2:]


image = np.asarray(project(camera_true, jnp.asarray(world)))


def reprojection(pose, data):
    X, p = data
    return jnp.sum((p - project(pose, X)) ** 2)


start_pose = mj.SE3(mj.SO3.identity(), jnp.array([0.0, 0.0, 5.0]))  # facing the points, 5 units away
sol = jax.jit(lambda data: mj.minimise(reprojection, start_pose, data))((jnp.asarray(world), jnp.asarray(image)))
pose = sol.value
rotation_error = Rotation.from_matrix(
    np.asarray(pose.rotation.as_matrix()).T @ np.asarray(camera_true.rotation.as_matrix())
).magnitude()
print("reprojection error:", float(sol.stats["value"]), "  steps:", int(sol.stats["num_steps"]))
print(
    "rotation error:",
    rotation_error,
    "rad   translation error:",
    np.linalg.norm(pose.translation - camera_true.translation),
)
assert rotation_error < 1e-8 and np.linalg.norm(pose.translation - camera_true.translation) < 1e-8


# %%
def camera_outline(pose, scale=1.5):
    """The camera centre and the corners of its image plane at depth `scale`, in the world frame."""
    inverse = pose.inverse()
    corners = scale * np.array([[-0.5, -0.5, 1], [0.5, -0.5, 1], [0.5, 0.5, 1], [-0.5, 0.5, 1]])
    return np.asarray(inverse.apply(jnp.zeros(3))), np.asarray(inverse.apply(jnp.asarray(corners)))


fig = plt.figure(figsize=(11, 4.5))
ax = fig.add_subplot(1, 2, 1, projection="3d")
ax.scatter(*world.T, color="grey", s=12, label="3-D points")
drawn = [world]
for pose_, name, color in [(start_pose, "start", "C1"), (pose, "fitted", "C0")]:
    centre, frame = camera_outline(pose_)
    for corner in frame:
        ax.plot(*np.stack([centre, corner]).T, color=color, lw=1)
    ax.plot(*np.concatenate([frame, frame[:1]]).T, color=color, lw=1, label=f"{name} camera")
    drawn += [centre[None], frame]
ax.set_box_aspect(np.ptp(np.concatenate(drawn), axis=0))
ax.set_title("camera pose")
ax.legend(fontsize=8)

ax2 = fig.add_subplot(1, 2, 2)
ax2.scatter(*image.T, color="grey", s=40, label="observed image points")
ax2.scatter(*np.asarray(project(start_pose, jnp.asarray(world))).T, marker="x", color="C1", label="start")
ax2.scatter(*np.asarray(project(pose, jnp.asarray(world))).T, marker="+", color="C0", s=80, label="fitted")
ax2.set_aspect("equal")
ax2.set_title("image plane")
ax2.legend(fontsize=8)
plt.show()
