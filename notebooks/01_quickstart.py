# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 · Quickstart: fit a rotation
#
# `manifold_jax` minimises smooth functions of rotations (and of poses, directions and lines)
# by the method of Taylor & Kriegman, *Minimization on the Lie Group SO(3) and Related
# Manifolds* (1994). This notebook
#
# 1. fits a rotation to pairs of vectors with `mj.minimise`,
# 2. checks it against the closed-form answer (an SVD),
# 3. opens the solver up to show the method one step at a time, and its quadratic convergence.
#
# ## The method
#
# A rotation has three degrees of freedom, but no three coordinates describe all rotations
# without a singularity somewhere (Euler angles have gimbal lock, notebook 03). The method
# never uses global coordinates. At the current rotation $R_0$ it writes the rotations nearby as
#
# $$R(\omega) = R_0 \exp(J(\omega)), \qquad
# J(\omega) = \begin{pmatrix} 0 & -\omega_z & \omega_y \\ \omega_z & 0 & -\omega_x \\ -\omega_y & \omega_x & 0 \end{pmatrix}
# \qquad \text{(eq. 2)},$$
#
# a *chart* centred on $R_0$: $\omega = 0$ is $R_0$ itself, and around $\omega = 0$ the map is
# smooth and one-to-one. Then, for an objective $f$:
#
# 1. **Derivatives at the centre.** $g$ and $H$ are the gradient and Hessian of
#    $\omega \mapsto f(R_0 \exp(J(\omega)))$ at $\omega = 0$ (eq. 3). The centre is where the
#    chart is best behaved: its Jacobian there is the identity.
# 2. **Newton step.** $\omega_s = -H^{-1} g$ (eq. 4): the stationary point of the quadratic
#    model $f + g^\top\omega + \tfrac12 \omega^\top H \omega$.
# 3. **Re-centre.** $R_1 = R_0 \exp(J(\omega_s))$, computed as the quaternion product
#    $q_1 = q_0 \otimes q(\omega_s)$ (eqs. 16–17). The next step uses a fresh chart centred on
#    $R_1$, so $\omega$ stays small and no iterate ever meets a coordinate singularity.

# %%
# %matplotlib inline
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import scipy.linalg
from scipy.spatial.transform import Rotation

import manifold_jax as mj

# A notebook is an application: it may choose float64 for the whole session (the library
# itself never touches this setting).
jax.config.update("jax_enable_x64", True)

# %% [markdown]
# ## Fit a rotation to vector pairs
#
# Twenty directions $v_i$, rotated by an unknown $R_\text{true}$ and measured with noise:
# $u_i = R_\text{true} v_i + \varepsilon_i$. The least-squares rotation minimises
# $f(R) = \sum_i |u_i - R v_i|^2$ (Wahba's problem). The objective takes the point and the
# data, `fn(y, args)`, as in optimistix.

# %%
key_rotation, key_v, key_noise = jax.random.split(jax.random.PRNGKey(0), 3)
R_true = mj.SO3.random(key_rotation)
v = jax.random.normal(key_v, (20, 3))
u = R_true.apply(v) + 0.05 * jax.random.normal(key_noise, (20, 3))


def cost(rotation, data):
    u, v = data
    return jnp.sum((u - rotation.apply(v)) ** 2)


# Compiled once, at the first call; later calls with data of the same shapes reuse it.
solve = jax.jit(lambda data: mj.minimise(cost, mj.SO3.identity(), data))

start = time.perf_counter()
sol = jax.block_until_ready(solve((u, v)))
print(f"first call (compiles): {time.perf_counter() - start:.2f} s")
start = time.perf_counter()
sol = jax.block_until_ready(solve((u, v)))
print(f"second call:           {1e3 * (time.perf_counter() - start):.2f} ms")
for name in ["num_steps", "value", "grad_norm", "min_eigenvalue"]:
    print(f"{name:>15}: {sol.stats[name]}")

# %% [markdown]
# `sol.value` is an `mj.SO3`. A positive `min_eigenvalue` of the chart Hessian says the
# solver stopped at a minimum, not at a saddle.
#
# ## Against the closed form
#
# Wahba's problem has a closed-form answer: with $B = \sum_i u_i v_i^\top = U S V^\top$ (an SVD),
# $R^\star = U \,\mathrm{diag}(1, 1, \det UV^\top)\, V^\top$: `mj.objectives.wahba_svd(u, v)`.

# %%
R_svd = mj.objectives.wahba_svd(np.asarray(u), np.asarray(v))  # the formula above

R_fit = np.asarray(sol.value.as_matrix())
angle_to_svd = Rotation.from_matrix(R_fit.T @ R_svd).magnitude()
angle_to_truth = Rotation.from_matrix(R_fit.T @ np.asarray(R_true.as_matrix())).magnitude()
print(f"angle between the fit and the SVD answer: {angle_to_svd:.1e} rad")
print(f"angle between the fit and R_true:         {angle_to_truth:.1e} rad (the noise)")
assert angle_to_svd < 1e-9
assert sol.stats["min_eigenvalue"] > 0


# %% [markdown]
# ## The chart and the re-centring, checked
#
# `y.retract(ω)` is $R_0 \exp(J(\omega))$ (eq. 2). Below it is compared with the matrix
# exponential of $J(\omega)$ (scipy), and with the quaternion product written out by hand:
# for $q = (w, \mathbf{x})$, $q(\omega) = (\cos\frac{\theta}{2}, \sin\frac{\theta}{2}\,\omega/\theta)$
# with $\theta = |\omega|$ (eq. 17), and
# $(w_1, \mathbf{x}_1) \otimes (w_2, \mathbf{x}_2) = (w_1 w_2 - \mathbf{x}_1\cdot\mathbf{x}_2,\;
# w_1 \mathbf{x}_2 + w_2 \mathbf{x}_1 + \mathbf{x}_1 \times \mathbf{x}_2)$ (eq. 16).
# Quaternions here are `wxyz`.


# %%
def J(omega):
    x, y, z = omega
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def quaternion_product(q1, q2):
    w1, x1 = q1[0], q1[1:]
    w2, x2 = q2[0], q2[1:]
    return np.concatenate([[w1 * w2 - x1 @ x2], w1 * x2 + w2 * x1 + np.cross(x1, x2)])


def quaternion_of(omega):
    theta = np.linalg.norm(omega)
    return np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * omega / theta])


R0 = mj.SO3.random(jax.random.PRNGKey(1))
omega = np.array([0.3, -0.2, 0.5])
moved = R0.retract(jnp.asarray(omega))

by_expm = np.asarray(R0.as_matrix()) @ scipy.linalg.expm(J(omega))
by_product = quaternion_product(np.asarray(R0.wxyz), quaternion_of(omega))
print("|retract - R0 expm(J(ω))| =", np.abs(np.asarray(moved.as_matrix()) - by_expm).max())
print("|retract - q0 ⊗ q(ω)|     =", np.abs(np.asarray(moved.wxyz) - by_product).max())
print("local inverts retract:    ", np.asarray(R0.local(moved)))
assert np.allclose(moved.as_matrix(), by_expm, atol=1e-12)
assert np.allclose(moved.wxyz, by_product, atol=1e-12)
assert np.allclose(R0.local(moved), omega, atol=1e-12)


# %% [markdown]
# ## The method by hand
#
# `mj.value_grad_hessian(fn, y, args)` returns $f$, $g$ and $H$ in the chart at `y` (eq. 3),
# so the paper's iteration is four lines. Started from a rotation 0.4 rad from the answer it
# converges to the SVD answer:


# %%
@jax.jit
def newton_step(y, data):
    f, g, H = mj.value_grad_hessian(cost, y, data)
    return y.retract(-jnp.linalg.solve(H, g)), f, g, H  # eq. 4, then eqs. 16-17


y = mj.SO3.from_matrix(R_svd).retract(jnp.array([0.4, 0.0, 0.0]))
for k in range(6):
    y, f, g, H = newton_step(y, (u, v))
    print(f"step {k}: f = {float(f):.12f}   |g| = {float(jnp.linalg.norm(g)):.2e}")
print("angle to the SVD answer:", Rotation.from_matrix(np.asarray(y.as_matrix()).T @ R_svd).magnitude())
assert Rotation.from_matrix(np.asarray(y.as_matrix()).T @ R_svd).magnitude() < 1e-9

# %% [markdown]
# Started from the identity instead, the same iteration also converges (its gradient goes to
# zero), but look at where:

# %%
y = mj.SO3.identity()
for _ in range(12):
    y, f, g, H = newton_step(y, (u, v))
_, f, g, H = newton_step(y, (u, v))  # f, g and H at the final y
eigenvalues = np.linalg.eigvalsh(np.asarray(H))
print(f"f = {float(f):.3f} (the minimum is {float(sol.stats['value']):.3f}),  |g| = {float(jnp.linalg.norm(g)):.1e}")
print("eigenvalues of H:", eigenvalues)
assert float(jnp.linalg.norm(g)) < 1e-8 and eigenvalues[0] < 0 < eigenvalues[-1]

# %% [markdown]
# A zero gradient and a Hessian with eigenvalues of both signs: a **saddle**. The step
# $-H^{-1}g$ heads for the nearest critical point of any kind. That is why `mj.Newton()` by
# default takes a safeguarded step (an exact trust-region step, which follows negative
# curvature downhill and rejects steps that increase $f$) and keeps the paper's step for
# `mj.Newton(pure=True)`. Notebook 02 counts where each one ends from many starts.
#
# ## Watching the solver converge
#
# `mj.Newton` is an optimistix solver: `optimistix.minimise` calls its `init` once and its
# `step` until `terminate`. Running that loop by hand shows the gradient norm at each accepted
# point of the same solve as above.

# %%
solver = mj.Newton()
with_aux = lambda y, data: (cost(y, data), None)  # optimistix passes solvers fn -> (value, aux)
y = mj.SO3.identity()
state = solver.init(with_aux, y, (u, v), {}, jax.ShapeDtypeStruct((), jnp.float64), None, frozenset())
step = jax.jit(lambda y, state: solver.step(with_aux, y, (u, v), {}, state, frozenset())[:2])

grad_norms = []
for _ in range(50):
    y, state = step(y, state)
    grad_norms.append(float(jnp.linalg.norm(state.grad)))
    if bool(state.terminate):
        break
grad_norms = np.array(grad_norms)
print("gradient norm per step:", np.array2string(grad_norms, precision=2))
assert Rotation.from_matrix(np.asarray(y.as_matrix()).T @ R_svd).magnitude() < 1e-9

# %% [markdown]
# Quadratic convergence means $|g_{k+1}| \le C |g_k|^2$ near the minimum: the number of correct
# digits roughly doubles per step. The ratio $|g_{k+1}|/|g_k|$ falls to zero (faster than
# linear) while $|g_{k+1}|/|g_k|^2$ stays bounded, until rounding error (about $10^{-14}$ here)
# is reached:

# %%
above_rounding = grad_norms > 1e-12
linear_ratio = grad_norms[1:] / grad_norms[:-1]
quadratic_ratio = grad_norms[1:] / grad_norms[:-1] ** 2
for k in np.flatnonzero(above_rounding[1:]):
    print(
        f"step {k + 1}: |g| = {grad_norms[k + 1]:.2e}   |g'|/|g| = {linear_ratio[k]:.1e}   |g'|/|g|² = {quadratic_ratio[k]:.1e}"
    )
# The last three ratios above rounding level: each |g'|/|g| far below the one before.
last = linear_ratio[np.flatnonzero(above_rounding[1:])][-3:]
assert np.all(last[1:] < 0.1 * last[:-1])

fig, ax = plt.subplots(figsize=(5, 3.2))
ax.semilogy(np.arange(len(grad_norms)), grad_norms, "o-")
ax.set_xlabel("step")
ax.set_ylabel("|g| (gradient norm in the chart)")
ax.set_title("Newton in the chart: quadratic convergence")
ax.grid(True, which="both", alpha=0.3)
plt.show()
