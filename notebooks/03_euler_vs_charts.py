# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 · Euler angles vs charts: Newton near gimbal lock
#
# This is the paper's motivation. A common way to optimise over rotations is to pick three
# global coordinates, such as Euler angles, and run an unconstrained method on $\mathbb{R}^3$.
# Every such parametrisation is singular somewhere. This notebook puts the answer of a
# rotation fit near the singularity of Euler angles and runs the *same* Newton iteration in
# two coordinate systems: Euler angles, and the paper's chart re-centred at every step.

# %%
# %matplotlib inline
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optimistix as optx
from scipy.spatial.transform import Rotation

import manifold_jax as mj

jax.config.update("jax_enable_x64", True)


# %% [markdown]
# ## Gimbal lock
#
# Yaw–pitch–roll angles (intrinsic z–y–x): $R(\psi, \theta, \phi) = R_z(\psi)\, R_y(\theta)\, R_x(\phi)$.
# At pitch $\theta = 90°$, $R_y(\theta)$ maps the x axis onto the z axis, so a roll $\phi$ and a
# yaw $\psi$ turn about the same axis and only $\psi - \phi$ matters: the map from angles to
# rotations loses a dimension. Its Jacobian shows it. The three angles turn about the axes
# $\hat z$, $R_z\hat y$ and $R_z R_y \hat x$; the first is perpendicular to the other two, and
# the cosine between the first and the last is $-\sin\theta$. So the rates map to angular
# velocity with singular values $1$ and $\sqrt{1 \pm \sin\theta}$, and (a rotation rate
# $\omega$ moving $R$ by $\sqrt2|\omega|$ in the Frobenius norm) the Jacobian of the map to
# $3\times3$ matrices has smallest singular value $\sqrt{2(1 - |\sin\theta|)}$: zero at the lock,
# and proportional to the distance from it near the lock.


# %%
def euler_matrix(angles):
    psi, theta, phi = angles
    cz, sz, cy, sy, cx, sx = jnp.cos(psi), jnp.sin(psi), jnp.cos(theta), jnp.sin(theta), jnp.cos(phi), jnp.sin(phi)
    Rz = jnp.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    Ry = jnp.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rx = jnp.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return Rz @ Ry @ Rx


angles = np.array([0.7, 1.1, -0.4])
assert np.allclose(euler_matrix(jnp.asarray(angles)), Rotation.from_euler("ZYX", angles).as_matrix(), atol=1e-14)

for theta in np.deg2rad([0, 60, 89, 89.9, 90]):
    jacobian = jax.jacfwd(lambda a: euler_matrix(a).ravel())(jnp.array([0.7, theta, -0.4]))
    smallest = np.linalg.svd(np.asarray(jacobian), compute_uv=False)[-1]
    predicted = np.sqrt(2 * (1 - abs(np.sin(theta))))
    print(
        f"pitch {np.rad2deg(theta):6.2f}°: smallest singular value {smallest:.2e}   √(2(1 − |sin θ|)) = {predicted:.2e}"
    )
    assert np.isclose(smallest, predicted, atol=1e-7)

# %% [markdown]
# ## A rotation fit whose answer is near the lock
#
# Wahba's problem again, $f(R) = \sum_i |u_i - R v_i|^2$, with the true rotation at pitch
# $89.9°$ and a little noise. The reference answer is the SVD closed form. In Euler angles the
# objective is $f(R(\psi, \theta, \phi))$; in the chart, $f(R_0 e^{J(\omega)})$.
#
# Near the lock the data barely determine yaw and roll *separately*: with noise 0.01, the
# answer's yaw and roll move far from the truth's, while $\psi - \phi$ does not.

# %%
rng = np.random.default_rng(3)
v = rng.normal(size=(10, 3))
noise = 0.01 * rng.normal(size=(10, 3))


def make_problem(pitch_deg):
    truth = np.array([0.7, np.deg2rad(pitch_deg), -0.4])
    u = v @ Rotation.from_euler("ZYX", truth).as_matrix().T + noise
    return truth, (jnp.asarray(u), jnp.asarray(v)), mj.objectives.wahba_svd(u, v)


def wahba(R, data):
    u, v = data
    return jnp.sum((u - v @ R.T) ** 2)


euler_cost = lambda angles, data: wahba(euler_matrix(angles), data)
chart_cost = lambda rotation, data: wahba(rotation.as_matrix(), data)

truth, data, R_svd = make_problem(89.9)
answer = Rotation.from_matrix(R_svd).as_euler("ZYX")
print("truth  (ψ, θ, φ):", truth, "  ψ − φ =", truth[0] - truth[2])
print("answer (ψ, θ, φ):", answer, "  ψ − φ =", answer[0] - answer[2])


# %% [markdown]
# That ill-determination is a Hessian with a tiny eigenvalue. At the answer, the condition
# number of the Euler-angle Hessian grows like $1/\cos^2\theta$ (the square of the Jacobian's
# smallest singular value), while the chart Hessian's is the same wherever the answer lies (it
# depends only on the data):


# %%
@jax.jit
def hessians(angles, data):
    H_euler = jax.hessian(euler_cost)(angles, data)
    _, _, H_chart = mj.value_grad_hessian(chart_cost, mj.SO3.from_matrix(euler_matrix(angles)), data)
    return H_euler, H_chart


for pitch in [45, 80, 89, 89.9, 89.99]:
    truth_p, _, _ = make_problem(pitch)
    exact = (jnp.asarray(v @ Rotation.from_euler("ZYX", truth_p).as_matrix().T), jnp.asarray(v))  # noise-free
    H_euler, H_chart = hessians(jnp.asarray(truth_p), exact)
    cond_euler = np.linalg.cond(np.asarray(H_euler))
    print(
        f"pitch {pitch:6.2f}°: cond(H) Euler {cond_euler:9.2e} (× cos²θ: {cond_euler * np.cos(truth_p[1]) ** 2:.2f})"
        f"   chart {np.linalg.cond(np.asarray(H_chart)):.3f}"
    )

# %% [markdown]
# ## The same Newton iteration in two coordinate systems
#
# - **Euler angles**: $x \leftarrow x - H^{-1}g$ with $g, H$ the gradient and Hessian of
#   $f(R(x))$ in $\mathbb{R}^3$ (`jax.grad`, `jax.hessian`).
# - **Chart**: $R \leftarrow R\, e^{J(-H^{-1}g)}$ with $g, H$ from `mj.value_grad_hessian` at
#   $\omega = 0$ (the paper's pure step).
#
# Both run 50 iterations from each start of a grid: yaw and pitch offset from the truth by
# $-40°\dots40°$ (21 × 21 starts, 4° apart; roll at the truth's). A run succeeds when its rotation is
# within $10^{-8}$ rad of the SVD answer at the end; its step count is the first iteration
# within $10^{-8}$. The library's safeguarded `mj.minimise` runs from the same starts, with its
# `num_steps`.

# %%
MAX_ITERATIONS = 50
TOLERANCE = 1e-8


def rotation_error(R, R_reference):
    """The angle of R_referenceᵀR, by atan2(sin, cos): arccos would lose half the digits near 0."""
    M = R_reference.T @ R
    sine = jnp.linalg.norm(jnp.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])) / 2
    return jnp.arctan2(sine, (jnp.trace(M) - 1) / 2)


@jax.jit
def euler_newton(start, data, R_reference):
    def body(x, _):
        g = jax.grad(euler_cost)(x, data)
        H = jax.hessian(euler_cost)(x, data)
        x = x - jnp.linalg.solve(H, g)
        return x, rotation_error(euler_matrix(x), R_reference)

    return jax.lax.scan(body, start, None, length=MAX_ITERATIONS)[1]


@jax.jit
def chart_newton(start, data, R_reference):
    def body(y, _):
        _, g, H = mj.value_grad_hessian(chart_cost, y, data)
        y = y.retract(-jnp.linalg.solve(H, g))
        return y, rotation_error(y.as_matrix(), R_reference)

    return jax.lax.scan(body, mj.SO3.from_matrix(euler_matrix(start)), None, length=MAX_ITERATIONS)[1]


@jax.jit
def library_newton(start, data, R_reference):
    sol = mj.minimise(chart_cost, mj.SO3.from_matrix(euler_matrix(start)), data, max_steps=MAX_ITERATIONS, throw=False)
    ok = (sol.result == optx.RESULTS.successful) & (rotation_error(sol.value.as_matrix(), R_reference) < TOLERANCE)
    return ok, sol.stats["num_steps"]


def summarise(errors):
    """Success (final error within tolerance) and the first iteration within it."""
    errors = np.asarray(errors)
    success = errors[:, -1] < TOLERANCE
    steps = np.where(success, np.argmax(errors < TOLERANCE, axis=1) + 1, np.nan)
    return success, steps


offsets = np.deg2rad(np.linspace(-40, 40, 21))
d_yaw, d_pitch = np.meshgrid(offsets, offsets)


def run_grid(pitch_deg):
    truth, data, R_svd = make_problem(pitch_deg)
    starts = np.stack([truth[0] + d_yaw.ravel(), truth[1] + d_pitch.ravel(), np.full(d_yaw.size, truth[2])], axis=-1)
    starts, R_reference = jnp.asarray(starts), jnp.asarray(R_svd)
    results = {}
    for name, method in [("Euler angles", euler_newton), ("chart", chart_newton)]:
        results[name] = summarise(jax.vmap(method, in_axes=(0, None, None))(starts, data, R_reference))
    ok, num_steps = jax.vmap(library_newton, in_axes=(0, None, None))(starts, data, R_reference)
    results["mj.minimise (safeguarded)"] = np.asarray(ok), np.where(np.asarray(ok), np.asarray(num_steps), np.nan)
    return results


grid = run_grid(89.9)
for name, (success, steps) in grid.items():
    print(
        f"{name:>26}: success {100 * success.mean():5.1f} %   steps mean {np.nanmean(steps):4.1f}, max {np.nanmax(steps):3.0f}"
    )
assert grid["chart"][0].all() and grid["mj.minimise (safeguarded)"][0].all()
assert grid["Euler angles"][0].mean() < 0.9

# %%
fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
cmap = plt.get_cmap("viridis").copy()
cmap.set_bad("lightgrey")
extent = [-40, 40, -40, 40]
for ax, (name, (success, steps)) in zip(axes, grid.items()):
    image = ax.imshow(steps.reshape(d_yaw.shape), origin="lower", extent=extent, cmap=cmap, vmin=1, vmax=15)
    ax.set_title(f"{name}\n{100 * success.mean():.0f} % converge")
    ax.set_xlabel("start yaw offset (°)")
    ax.axhline(0.1, color="red", lw=0.8, ls="--")  # the pitch of the lock, 90°, relative to the truth's 89.9°
axes[0].set_ylabel("start pitch offset (°)")
fig.colorbar(image, ax=axes, label="steps to 1e-8 rad (grey: failed)")
plt.show()

# %% [markdown]
# The dashed line is pitch 90°, the lock itself. In Euler angles the starts that fail are
# grey, and the successful ones take more steps; the chart iteration converges from every start
# of the grid in a few steps, and the picture does not depend on where the lock is.
#
# ## Success rate against the distance to the lock
#
# The same grid of relative starts for answers at several pitches:

# %%
pitches = [0, 45, 80, 89, 89.9, 89.99]
rates = {name: [] for name in grid}
for pitch in pitches:
    for name, (success, _) in (grid if pitch == 89.9 else run_grid(pitch)).items():
        rates[name].append(100 * success.mean())
for name, r in rates.items():
    print(f"{name:>26}:", "  ".join(f"{x:5.1f}" for x in r))
assert min(rates["chart"]) == 100 and rates["Euler angles"][-1] < rates["Euler angles"][0]

fig, ax = plt.subplots(figsize=(6, 3.5))
for (name, r), style in zip(rates.items(), ["o-", "s--", "^:"]):
    ax.plot(range(len(pitches)), r, style, label=name, markersize=8)
ax.set_xticks(range(len(pitches)), [f"{p}°" for p in pitches])
ax.set_xlabel("pitch of the answer")
ax.set_ylabel("starts that converge (%)")
ax.legend()
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# Why the chart does not suffer: each of its Newton steps is taken in coordinates centred on the
# current rotation, where the exponential map's Jacobian is the identity. The conditioning of
# its $H$ is that of the problem itself, the same at every rotation (the table above), and
# because the chart is re-centred after each step (a quaternion product), its own singularity,
# at $|\omega| = \pi$, is half a turn away from every iterate. Euler angles are one fixed chart
# for all of SO(3): near its singular set the Newton step is computed from an ill-conditioned
# $H$, and the set of starts from which it converges is much smaller than away from the lock.
