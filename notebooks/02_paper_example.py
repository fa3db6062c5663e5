# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 02 · The paper's example: derivatives at ω = 0, critical points, pure vs safeguarded Newton
#
# The objective of the paper's eq. 5,
#
# $$f(R) = \sum_i \left(u_i^\top R\, v_i\right)^2,$$
#
# is zero when every rotated vector $R v_i$ is perpendicular to its $u_i$: the kind of constraint
# a line seen by a camera gives (the rotated line direction must lie in the plane through the
# camera centre and the image line, whose normal is $u_i$). This notebook
#
# 1. derives the gradient and Hessian at $\omega = 0$ in closed form, with no trigonometry
#    (eqs. 8–9), and checks them against autodiff and finite differences;
# 2. finds all critical points of $f$ and classifies them;
# 3. compares the paper's pure Newton step with the library's safeguarded default from many
#    starts, and explains why the pure step finds saddles.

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
# ## Data
#
# Eight unit directions $v_i$ and, for each, a unit $u_i$ perpendicular to $R_\text{true} v_i$
# (noise-free, so $f(R_\text{true}) = 0$).

# %%
rng = np.random.default_rng(1)
n = 8
R_true = Rotation.random(None, rng)
v = rng.normal(size=(n, 3))
v /= np.linalg.norm(v, axis=1, keepdims=True)
w = R_true.apply(v)
u = rng.normal(size=(n, 3))
u -= np.sum(u * w, axis=1, keepdims=True) * w
u /= np.linalg.norm(u, axis=1, keepdims=True)
data = (jnp.asarray(u), jnp.asarray(v))
print("max |u_i · R_true v_i| =", np.abs(np.sum(u * w, axis=1)).max())


def objective(rotation, data):
    u, v = data
    return jnp.sum(jnp.sum(u * rotation.apply(v), axis=-1) ** 2)


# %% [markdown]
# ## g and H at ω = 0 in closed form (eqs. 8–9)
#
# The paper's remark: only the value, slope and curvature of $\omega \mapsto f(R_0 e^{J(\omega)})$
# at $\omega = 0$ enter a Newton step, so the exponential may be replaced by its second-order
# expansion $R(\omega) = R_0\left(I + J(\omega) + \tfrac12 J(\omega)^2\right)$, and the
# derivatives need no transcendental functions.
#
# Write $a_i = R_0^\top u_i$ (so that $u_i^\top R_0 = a_i^\top$). Since $J(\omega) v = \omega \times v$,
#
# - $a^\top J(\omega)\, v = a \cdot (\omega \times v) = \omega \cdot (v \times a)$,
# - $a^\top J(\omega)^2 v = a \cdot (\omega \times (\omega \times v)) = (a\cdot\omega)(v\cdot\omega) - (a\cdot v)\,|\omega|^2$.
#
# So each residual is, to second order,
#
# $$e_i(\omega) = u_i^\top R(\omega) v_i = c_i + d_i^\top \omega + \tfrac12 \omega^\top M_i\, \omega,
# \qquad c_i = a_i\cdot v_i, \quad d_i = v_i \times a_i, \quad
# M_i = \tfrac12\left(a_i v_i^\top + v_i a_i^\top\right) - c_i I,$$
#
# and $f = \sum_i e_i^2$ has, at $\omega = 0$,
#
# $$g = 2 \sum_i c_i\, d_i, \qquad H = 2 \sum_i \left(d_i d_i^\top + c_i M_i\right).$$


# %%
def closed_form(R0, u, v):
    """f, g, H of eq. 5 at ω = 0 in the chart at R0: products and sums only."""
    a = u @ R0  # row i is a_i = R0ᵀ u_i
    c = np.sum(a * v, axis=1)
    d = np.cross(v, a)
    M = 0.5 * (a[:, :, None] * v[:, None, :] + v[:, :, None] * a[:, None, :]) - c[:, None, None] * np.eye(3)
    g = 2 * np.sum(c[:, None] * d, axis=0)
    H = 2 * np.sum(d[:, :, None] * d[:, None, :] + c[:, None, None] * M, axis=0)
    return np.sum(c**2), g, H


def finite_differences(R0, u, v, h=1e-4):
    """g and H of ω ↦ f(R0 exp(J(ω))) by central differences, with the *exact* exponential."""

    def f(omega):
        R = R0 @ Rotation.from_rotvec(omega).as_matrix()
        return np.sum(np.einsum("ni,ij,nj->n", u, R, v) ** 2)

    E = h * np.eye(3)
    g = np.array([(f(E[i]) - f(-E[i])) / (2 * h) for i in range(3)])
    H = np.array(
        [
            [(f(E[i] + E[j]) - f(E[i] - E[j]) - f(-E[i] + E[j]) + f(-E[i] - E[j])) / (4 * h * h) for j in range(3)]
            for i in range(3)
        ]
    )
    return g, H


chart_derivatives = jax.jit(lambda y: mj.value_grad_hessian(objective, y, data))

for seed in range(3):
    R0 = Rotation.random(None, np.random.default_rng(seed)).as_matrix()
    f_auto, g_auto, H_auto = chart_derivatives(mj.SO3.from_matrix(R0))
    f_cf, g_cf, H_cf = closed_form(R0, u, v)
    g_fd, H_fd = finite_differences(R0, u, v)
    print(
        f"R0 #{seed}: |g_auto - g_closed| = {np.abs(g_auto - g_cf).max():.1e}, "
        f"|H_auto - H_closed| = {np.abs(H_auto - H_cf).max():.1e};  "
        f"closed vs finite differences: {np.abs(g_fd - g_cf).max():.1e}, {np.abs(H_fd - H_cf).max():.1e}"
    )
    assert np.allclose(f_auto, f_cf, atol=1e-13)
    assert np.allclose(g_auto, g_cf, atol=1e-12) and np.allclose(H_auto, H_cf, atol=1e-12)
    assert np.allclose(g_fd, g_cf, atol=1e-6) and np.allclose(H_fd, H_cf, atol=1e-5)


# %% [markdown]
# Autodiff agrees with the closed forms to rounding, and both with finite differences of the
# exact exponential. The library does what the remark suggests: its chart derivatives are
# taken through the second-order retraction. The primitives JAX traces for
# `mj.value_grad_hessian` contain no `sin`, `cos` or `sqrt`, while evaluating the objective
# through the exact retraction does:


# %%
def primitives(jaxpr, found=None):
    """The names of all primitives in a jaxpr, including those of nested jaxprs."""
    found = set() if found is None else found
    for equation in jaxpr.eqns:
        found.add(equation.primitive.name)
        for parameter in equation.params.values():
            for inner in parameter if isinstance(parameter, (tuple, list)) else [parameter]:
                if hasattr(inner, "eqns"):
                    primitives(inner, found)
                elif hasattr(inner, "jaxpr"):
                    primitives(inner.jaxpr, found)
    return found


y0 = mj.SO3.random(jax.random.PRNGKey(3))
transcendental = {"sin", "cos", "tan", "atan2", "acos", "asin", "sqrt", "rsqrt", "exp", "log"}
in_derivatives = primitives(jax.make_jaxpr(lambda y: mj.value_grad_hessian(objective, y, data))(y0).jaxpr)
in_exact = primitives(jax.make_jaxpr(lambda y, om: objective(y.retract(om), data))(y0, jnp.zeros(3)).jaxpr)
print("transcendental primitives in value_grad_hessian:   ", sorted(in_derivatives & transcendental))
print("transcendental primitives through the exact retract:", sorted(in_exact & transcendental))
assert not in_derivatives & transcendental

# %% [markdown]
# ## The critical points of f
#
# $f$ is smooth on SO(3), which is compact, so it has a minimum, a maximum, and in general
# saddles in between. The pure Newton step converges to whichever critical point is nearest,
# which makes it a convenient way to *find* them all: run it from 2000 uniformly random starts,
# keep the distinct end points, and classify each by the number of negative eigenvalues of $H$
# (its Morse index: 0 a minimum, 1 or 2 a saddle, 3 a maximum).

# %%
starts = mj.SO3.random(jax.random.PRNGKey(0), (2000,))


def solve_all(solver):
    @jax.jit
    @jax.vmap
    def solve(y0):
        sol = mj.minimise(objective, y0, data, solver=solver, max_steps=100, throw=False)
        # A run stops at a critical point either `successful` (the solver has the
        # evidence of a minimum there) or `nonlinear_divergence` (it has converged to a
        # critical point that is not a minimum, and says so).
        successful = sol.result == optx.RESULTS.successful
        stopped = successful | (sol.result == optx.RESULTS.nonlinear_divergence)
        return sol.value, sol.stats, stopped, successful

    return solve(starts)


pure_end, pure_stats, pure_converged, pure_successful = solve_all(mj.Newton(pure=True))
pure_converged = np.asarray(pure_converged)

critical = []  # distinct end points, q and -q being the same rotation
for q in np.asarray(pure_end.wxyz)[pure_converged]:
    if not any(abs(q @ p) > 1 - 1e-10 for p in critical):
        critical.append(q)
critical = np.array(critical)
values, indices = [], []
for q in critical:
    f, g, H = chart_derivatives(mj.SO3(jnp.asarray(q)))
    assert np.linalg.norm(g) < 1e-8
    values.append(float(f))
    indices.append(int(np.sum(np.linalg.eigvalsh(np.asarray(H)) < 0)))
values, indices = np.array(values), np.array(indices)
counts = np.bincount(indices, minlength=4)
print(f"{len(critical)} distinct critical points; by index 0..3: {counts}")
print("alternating sum  #min - #index1 + #index2 - #max =", counts @ [1, -1, 1, -1])

# %% [markdown]
# The alternating sum is the Euler characteristic of SO(3), which is 0, as Morse theory requires
# when all critical points are found and nondegenerate; this is a consistency check on the
# search, not a proof that it is complete. More than one critical point is a local minimum:

# %%
minima = np.flatnonzero(indices == 0)
angles_to_truth = Rotation.from_quat(critical[minima][:, [1, 2, 3, 0]]).inv() * R_true
for i, angle in zip(minima, angles_to_truth.magnitude()):
    print(f"local minimum: f = {values[i]:.4f}, angle to R_true = {angle:.2e} rad")
assert np.isclose(np.min(values), 0, atol=1e-12) and len(minima) > 1

# %% [markdown]
# ## Pure vs safeguarded Newton from the same starts
#
# Both solvers start at each of the 2000 rotations. Each end point is classified by its angle to
# $R_\text{true}$ and the eigenvalues of $H$ there. The solver's own report agrees: a run is
# `successful` exactly when it ends at a minimum; a pure run that converges to a saddle or the
# maximum ends `nonlinear_divergence`.

# %%
safe_end, safe_stats, safe_converged, safe_successful = solve_all(mj.Newton())

classes = ["true rotation", "other minimum", "saddle", "maximum", "not converged"]


def classify(end, stats, converged):
    R = np.asarray(end.as_matrix())
    angle = (Rotation.from_matrix(R).inv() * R_true).magnitude()
    lowest, highest = np.asarray(stats["min_eigenvalue"]), np.asarray(stats["max_eigenvalue"])
    label = np.where(lowest > 0, np.where(angle < 1e-6, 0, 1), np.where(highest < 0, 3, 2))
    return np.where(np.asarray(converged), label, 4)


pure_class = classify(pure_end, pure_stats, pure_converged)
safe_class = classify(safe_end, safe_stats, safe_converged)
pure_counts = np.bincount(pure_class, minlength=5)
safe_counts = np.bincount(safe_class, minlength=5)
print(f"{'':>15}  {'pure':>6}  {'safeguarded':>11}")
for name, a, b in zip(classes, pure_counts, safe_counts):
    print(f"{name:>15}  {a:>6}  {b:>11}")
print(
    "steps (mean, max): pure",
    float(np.mean(pure_stats["num_steps"])),
    int(np.max(pure_stats["num_steps"])),
    "  safeguarded",
    float(np.mean(safe_stats["num_steps"])),
    int(np.max(safe_stats["num_steps"])),
)
assert safe_counts[0] + safe_counts[1] == len(safe_class)  # every safeguarded run ends at a minimum
assert pure_counts[2] + pure_counts[3] > 0.5 * len(pure_class)  # most pure runs do not
# `successful` is reported exactly for the runs that end at a minimum.
assert np.array_equal(np.asarray(pure_successful), pure_class <= 1)
assert np.array_equal(np.asarray(safe_successful), safe_class <= 1)

# %%
fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8))
x = np.arange(len(classes))
left.bar(x - 0.2, pure_counts, 0.4, label="pure step  −H⁻¹g")
left.bar(x + 0.2, safe_counts, 0.4, label="safeguarded (default)")
left.set_xticks(x, classes, rotation=20)
left.set_ylabel("starts (of 2000)")
left.set_title("Where Newton ends")
left.legend()

jitter = np.random.default_rng(0).uniform(-0.15, 0.15, size=len(values))
right.scatter(indices + jitter, values, c=indices, cmap="viridis")
right.set_xticks(range(4), ["0\nminimum", "1\nsaddle", "2\nsaddle", "3\nmaximum"])
right.set_xlabel("Morse index (negative eigenvalues of H)")
right.set_ylabel("f at the critical point")
right.set_title(f"The {len(values)} critical points of eq. 5")
plt.tight_layout()
plt.show()


# %% [markdown]
# ## Why the pure step finds saddles
#
# The Newton step $-H^{-1}g$ solves $g + H\omega = 0$: it is the *stationary point* of the
# quadratic model, which is its minimum only when $H$ is positive definite. Newton's method is
# a root finder for $g = 0$, and it cannot tell a minimum from a maximum: replacing $f$ by $-f$
# negates $g$ and $H$ and leaves the step unchanged. At all 2000 starts, the step for $-f$ is
# the step for $f$:


# %%
@jax.jit
@jax.vmap
def pure_steps(y):
    _, g, H = mj.value_grad_hessian(objective, y, data)
    _, g_negated, H_negated = mj.value_grad_hessian(lambda r, d: -objective(r, d), y, data)
    return -jnp.linalg.solve(H, g), -jnp.linalg.solve(H_negated, g_negated)


step, step_negated = pure_steps(starts)
relative = np.linalg.norm(step - step_negated, axis=-1) / np.linalg.norm(step, axis=-1)
print(f"largest relative difference between the steps for f and -f: {relative.max():.1e}")
assert relative.max() < 1e-10

# %% [markdown]
# So the pure iteration on $f$ makes the same moves as on $-f$, and it lands on whichever
# critical point's basin the start lies in; most of this objective's critical points are
# saddles and maxima, and so are most end points.
#
# The default `mj.Newton()` solves the trust-region subproblem exactly instead: it minimises the
# quadratic model within a radius, so along a direction of negative curvature it goes downhill
# to the boundary instead of towards the model's saddle, and it rejects any step that does not
# decrease $f$. It therefore only stops where $H$ has no negative eigenvalue. Near a minimum its
# step *is* $-H^{-1}g$, so the convergence stays quadratic (notebook 01 plots it). What no local
# method can promise
# is the *global* minimum: from some starts the safeguarded solver ends at one of the other
# local minima above.
