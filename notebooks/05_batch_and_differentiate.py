# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 05 · Batch and differentiate
#
# A solve in `manifold_jax` is a JAX function like any other: it can be `vmap`ped over
# thousands of problems and differentiated with respect to its data. This notebook
#
# 1. fits $10^4$ rotations at once and times it against the closed form;
# 2. checks gradients *through* a solve against finite differences;
# 3. uses the solve as a layer: it recovers a sensor's unknown mounting rotation and bias by
#    gradient descent through many fits.

# %%
# %matplotlib inline
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optax
import optimistix as optx
from scipy.spatial.transform import Rotation

import manifold_jax as mj

jax.config.update("jax_enable_x64", True)


def cost(rotation, data):
    u, v = data
    return jnp.sum((u - rotation.apply(v)) ** 2)


# %% [markdown]
# ## 10⁴ fits at once
#
# `jax.vmap` of `mj.minimise` solves every problem with its own iterates, in one batched loop. `throw=False` reports a failure in `sol.result`
# instead of raising, so that one bad problem cannot stop the others. (`mj.batch_minimise` does
# the same, and also shards the batch over devices and solves it in chunks.)

# %%
batch, n = 10_000, 8
key_rotation, key_v, key_noise = jax.random.split(jax.random.PRNGKey(0), 3)
R_true = mj.SO3.random(key_rotation, (batch,))
v = jax.random.normal(key_v, (batch, n, 3))
u = jax.vmap(lambda r, v: r.apply(v))(R_true, v) + 0.05 * jax.random.normal(key_noise, (batch, n, 3))


@jax.jit
@jax.vmap
def fit(u, v):
    sol = mj.minimise(cost, mj.SO3.identity(), (u, v), throw=False)
    return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


start = time.perf_counter()
jax.block_until_ready(fit(u, v))
compile_and_run = time.perf_counter() - start
start = time.perf_counter()
fitted, num_steps, converged = jax.block_until_ready(fit(u, v))
run = time.perf_counter() - start

u_np, v_np = np.asarray(u), np.asarray(v)
start = time.perf_counter()
R_svd = mj.objectives.wahba_svd(u_np, v_np)  # NumPy in, NumPy out
svd_time = time.perf_counter() - start

angles = (Rotation.from_matrix(np.asarray(fitted.as_matrix())).inv() * Rotation.from_matrix(R_svd)).magnitude()
print(f"first call (compile + run): {compile_and_run:.2f} s")
print(f"10⁴ fits:                   {run * 1e3:.0f} ms = {run / batch * 1e6:.1f} µs per fit")
print(f"10⁴ SVD closed forms:       {svd_time * 1e3:.0f} ms = {svd_time / batch * 1e6:.1f} µs per fit")
print(f"converged: {np.mean(converged) * 100:.2f} %;  largest angle to the SVD answer: {angles.max():.1e} rad")
assert np.all(converged) and angles.max() < 1e-8

# %% [markdown]
# For Wahba's problem a closed form exists and wins; the solver is for the objectives that have
# none (the camera pose of notebook 04, robust losses, several rotations at once).
#
# A batched loop runs until its *slowest* problem is done; the finished ones are frozen, but
# their lanes are still computed at every iteration. So the maximum of the step counts matters
# more than their mean. Timed here: the batch, against 10⁴ copies of its slowest problem and
# 10⁴ copies of its fastest.

# %%
num_steps = np.asarray(num_steps)
print(f"steps: mean {num_steps.mean():.2f}, max {num_steps.max()}")


def best_time(u, v, repeats=2):
    """The fastest of a few runs: timings on a shared machine are noisy."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fit(u, v))
        times.append(time.perf_counter() - start)
    return min(times)


print(f"the batch (steps {num_steps.min()} to {num_steps.max()}):  {best_time(u, v) * 1e3:5.0f} ms")
for name, i in [("slowest", np.argmax(num_steps)), ("fastest", np.argmin(num_steps))]:
    copies = best_time(jnp.broadcast_to(u[i], u.shape), jnp.broadcast_to(v[i], v.shape))
    print(f"10⁴ copies of the {name} problem ({num_steps[i]} steps): {copies * 1e3:5.0f} ms")

fig, ax = plt.subplots(figsize=(5, 3))
ax.hist(num_steps, bins=np.arange(num_steps.min(), num_steps.max() + 2) - 0.5, rwidth=0.85)
ax.axvline(num_steps.max(), color="C3", ls="--", label="the batched loop runs this many")
ax.set_yscale("log")
ax.set_xlabel("Newton steps to converge")
ax.set_ylabel("problems (log scale)")
ax.legend()
plt.show()

# %% [markdown]
# ## Gradients through the solve
#
# The fitted rotation $R^\star(u)$ is a function of the data. `mj.minimise` differentiates it by
# the implicit function theorem in the chart (`mj.ImplicitAdjoint`, the default): at the
# solution the chart gradient vanishes, $g(\omega{=}0; R^\star, u) = 0$, so
# $\delta\omega = -H^{-1}\,\partial g/\partial u\; \delta u$, and the solution moves as
# $R^\star e^{J(\delta\omega)}$. No iteration is differentiated.
#
# Check: a scalar read-out of $R^\star$, $\phi(u) = \sum_{jk} C_{jk} R^\star_{jk}(u)$ for a fixed
# random $C$, differentiated with respect to all 24 entries of $u$; against central differences
# of the whole solve, and against autodiff of the SVD closed form.

# %%
rng = np.random.default_rng(0)
v1 = jnp.asarray(rng.normal(size=(n, 3)))
u1 = jnp.asarray(np.asarray(v1) @ Rotation.random(None, rng).as_matrix().T + 0.1 * rng.normal(size=(n, 3)))
C = jnp.asarray(rng.normal(size=(3, 3)))


@jax.jit
def readout(u):
    sol = mj.minimise(cost, mj.SO3.identity(), (u, v1))
    return jnp.sum(C * sol.value.as_matrix())


def svd_readout(u):
    return jnp.sum(C * mj.objectives.wahba_svd(u, v1))  # JAX in: differentiable


gradient = np.asarray(jax.jit(jax.grad(readout))(u1))
h = 1e-6
finite = np.zeros((n, 3))
for i in range(n):
    for j in range(3):
        e = jnp.zeros((n, 3)).at[i, j].set(h)
        finite[i, j] = (readout(u1 + e) - readout(u1 - e)) / (2 * h)
scale = np.abs(finite).max()
print(f"reverse mode vs finite differences: {np.abs(gradient - finite).max() / scale:.1e} (relative)")
svd_gradient = np.asarray(jax.jit(jax.grad(svd_readout))(u1))
print(f"reverse mode vs SVD autodiff:       {np.abs(gradient - svd_gradient).max() / scale:.1e}")
assert np.abs(gradient - finite).max() < 1e-6 * scale
assert np.abs(svd_gradient - gradient).max() < 1e-9 * scale

# %% [markdown]
# optimistix's own `ImplicitAdjoint` would differentiate the *ambient* condition
# $\nabla_q f = 0$, which does not hold at an optimum on a manifold (there the gradient is
# normal to the manifold, not zero). `mj.minimise` refuses it rather than return wrong
# derivatives:

# %%
try:
    mj.minimise(cost, mj.SO3.identity(), (u1, v1), adjoint=optx.ImplicitAdjoint())
except ValueError as error:
    print("ValueError:", error)

# %% [markdown]
# ## The solve as a layer: calibrating a sensor
#
# A direction sensor (a star tracker, a sun sensor, a magnetometer) is bolted to a vehicle with
# an unknown **mounting rotation** $M$ (sensor to body) and reads with an unknown **bias** $b$.
# In frame $k$ the vehicle's attitude is $A_k$ (body to world) and the sensor reads the known
# world directions $w_i$ as $s_{ki} = M^\top A_k^\top w_i + b + \varepsilon$.
#
# For a guess $(\hat M, \hat b)$, the attitude of each frame is *estimated* by a fit, the layer:
#
# $$\hat A_k(\hat M, \hat b) = \arg\min_{A \in SO(3)} \sum_i \left|w_i - A \hat M (s_{ki} - \hat b)\right|^2 .$$
#
# A reference system (motion capture, say) gives the true attitudes $A_k$ during calibration;
# the loss is $L(\hat M, \hat b) = \frac1K \sum_k |\hat A_k - A_k|_F^2$, and its gradient flows
# through all $K$ fits. The parameters live on $SO(3) \times \mathbb{R}^3$, so gradient descent
# takes its steps in the chart too: $(\hat M, \hat b) \leftarrow \operatorname{retract}(-\eta\, \nabla_\omega L)$,
# with `mj.retract` acting on the pytree `(mount, bias)`.

# %%
K, m = 128, 6
w = rng.normal(size=(m, 3))
w /= np.linalg.norm(w, axis=1, keepdims=True)
attitudes = Rotation.random(K, rng)
mount_true = Rotation.from_rotvec([0.3, -0.5, 0.2])
bias_true = np.array([0.05, -0.1, 0.08])
readings = np.stack([(attitudes[k] * mount_true).inv().apply(w) for k in range(K)])
readings += bias_true + 0.01 * rng.normal(size=(K, m, 3))
w_j, readings_j, attitudes_j = jnp.asarray(w), jnp.asarray(readings), jnp.asarray(attitudes.as_matrix())


def fit_attitudes(params):
    mount, bias = params
    body = mount.apply(readings_j - bias)  # each reading in the body frame
    solve = lambda body_k: mj.minimise(cost, mj.SO3.identity(), (w_j, body_k), throw=False).value
    return jax.vmap(solve)(body).as_matrix()


def loss(params):
    return jnp.mean(jnp.sum((fit_attitudes(params) - attitudes_j) ** 2, axis=(-1, -2)))


@jax.jit
def descend(params, learning_rate):
    value, gradient = jax.value_and_grad(lambda omega: loss(mj.retract(params, omega)))(jnp.zeros(6))
    return mj.retract(params, -learning_rate * gradient), value


params = (mj.SO3.identity(), jnp.zeros(3))
history = []
start = time.perf_counter()
for _ in range(40):
    params, value = descend(params, 0.1)
    history.append(float(value))
print(f"40 gradient steps through {K} fits each: {time.perf_counter() - start:.1f} s (including compilation)")

mount, bias = params
mount_error = (Rotation.from_matrix(np.asarray(mount.as_matrix())).inv() * mount_true).magnitude()
print(f"loss: {history[0]:.3f} → {history[-1]:.2e}")
print(f"mounting rotation error: {mount_error:.1e} rad  (started {mount_true.magnitude():.2f} rad away)")
print(f"bias: {np.asarray(bias)}  true {bias_true}  error {np.linalg.norm(np.asarray(bias) - bias_true):.1e}")
assert mount_error < 5e-3 and np.linalg.norm(np.asarray(bias) - bias_true) < 5e-3
# The loss at the true parameters, by the compiled step (a step of length 0 returns the loss where it is).
_, truth_loss = descend((mj.SO3.from_matrix(mount_true.as_matrix()), jnp.asarray(bias_true)), 0.0)
truth_loss = float(truth_loss)
print(f"loss at the learned parameters {history[-1]:.4e}, at the true ones {truth_loss:.4e}")
assert history[-1] <= truth_loss

# %%
fig, ax = plt.subplots(figsize=(5, 3))
ax.semilogy(history)
ax.set_xlabel("gradient step")
ax.set_ylabel("loss L (mean |Â − A|²)")
ax.set_title("calibration by gradient descent through 128 fits")
ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# The learned parameters fit the reference attitudes at least as well as the true ones do
# (printed above): the loss that remains, and the small differences from the true mounting and
# bias, come from the sensor noise, not from the optimisation.

# %% [markdown]
# ## Training with optax
#
# Any optax optimiser can train manifold parameters. It sees only arrays, so each manifold leaf
# is represented by its tangent vector: `mj.zero_tangent(params)` gives that structure (a
# 3-vector for a rotation), `mj.tangent_grad(loss)` the chart gradient in it (eq. 3, first
# order), and `mj.apply_updates` retracts each rotation by optax's update, $R \leftarrow R\exp(J(\Delta\omega))$,
# and adds the rest. Here Adam fits a rigid motion $q \approx R p + t$ to noisy points from the
# identity, 2.4 rad away, against the closed form (Kabsch: an SVD of the centred
# cross-covariance).

# %%
p = rng.normal(size=(30, 3))
motion_true = Rotation.from_rotvec([1.2, -2.0, 0.7])
q = motion_true.apply(p) + np.array([1.0, -2.0, 0.5]) + 0.05 * rng.normal(size=p.shape)
points = (jnp.asarray(p), jnp.asarray(q))


def rigid_loss(params, points):
    rotation, translation = params
    p, q = points
    return jnp.mean(jnp.sum((rotation.apply(p) + translation - q) ** 2, axis=-1))


tx = optax.adam(optax.exponential_decay(0.1, 2000, 1e-5))  # 0.1 decaying to 1e-6


@jax.jit
def train(params):
    def step(carry, _):
        params, state = carry
        grads = mj.tangent_grad(rigid_loss)(params, points)
        updates, state = tx.update(grads, state, mj.zero_tangent(params))
        return (mj.apply_updates(params, updates), state), rigid_loss(params, points)

    (params, _), losses = jax.lax.scan(step, (params, tx.init(mj.zero_tangent(params))), None, length=2000)
    return params, losses


(rotation, translation), losses = train((mj.SO3.identity(), jnp.zeros(3)))

p_mean, q_mean = p.mean(axis=0), q.mean(axis=0)
kabsch = mj.objectives.wahba_svd(q - q_mean, p - p_mean)
kabsch_translation = q_mean - kabsch @ p_mean
angle = (Rotation.from_matrix(np.asarray(rotation.as_matrix())).inv() * Rotation.from_matrix(kabsch)).magnitude()
print(f"loss {float(losses[0]):.2f} → {float(losses[-1]):.6f}")
print(
    f"angle to Kabsch: {angle:.1e} rad, translation error: {np.abs(np.asarray(translation) - kabsch_translation).max():.1e}"
)
assert angle < 1e-8 and np.abs(np.asarray(translation) - kabsch_translation).max() < 1e-8
