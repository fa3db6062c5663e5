"""Throughput of batch_minimise on Wahba fits: early termination (while_loop) vs a fixed
number of steps (lax.scan), whole batch vs chunks, on two workloads:
uniform (random true rotations) and skewed (99 % near the start, 1 % far)."""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

# A benchmark is an application: it turns on 64-bit mode for its own process.
jax.config.update("jax_enable_x64", True)
from _common import random_rotations  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import manifold_jax as mj  # noqa: E402
from manifold_jax.objectives import wahba_cost, wahba_data  # noqa: E402

N = int(sys.argv[1]) if len(sys.argv) > 1 else 10000
rng = np.random.default_rng(0)


def rotations(n, max_angle=None):
    """Uniform (Haar) rotations (`_common.random_rotations`), or with `max_angle` rotations
    by an angle uniform in [0, max_angle] about a uniform axis."""
    if max_angle is None:
        return random_rotations(rng, n)
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, max_angle, n)
    return Rotation.from_rotvec(angle[:, None] * axis).as_matrix()


def problems(R):
    v = rng.standard_normal((len(R), 10, 3))
    u = np.einsum("nij,nkj->nki", R, v) + 0.01 * rng.standard_normal(v.shape)
    return jax.tree.map(jnp.asarray, wahba_data(u, v))


hard = N // 100
skewed_R = np.concatenate([rotations(N - hard, 0.1), rotations(hard, None)])
skewed_R = skewed_R[rng.permutation(N)]
workloads = {"uniform": problems(rotations(N)), "skewed": problems(skewed_R)}
y0 = mj.SO3.identity((N,))


def timed(data, **kw):
    f = jax.jit(lambda y, d: mj.batch_minimise(wahba_cost, y, d, **kw))
    t = time.perf_counter()
    c = f.lower(y0, data).compile()
    compile_s = time.perf_counter() - t
    sol = c(y0, data)
    jax.block_until_ready(sol.value)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(c(y0, data).value)
        best = min(best, time.perf_counter() - t)
    return sol, best, compile_s


print(f"{N} fits, 10 points, float64, {jax.devices()}")
for name, data in workloads.items():
    sol, base, cs = timed(data)
    steps = np.asarray(sol.stats["num_steps"])
    most = int(steps.max())
    print(f"\n{name}: steps mean {steps.mean():.2f}, max {most}")
    print(f"  {'while_loop, chunks of 1024 (CPU default)':44s} {1e6 * base / N:7.2f} us/fit  compile {cs:.1f} s")
    for c in (N, 100):
        s, t, cs = timed(data, chunk_size=c)
        ok = np.array_equal(s.result._value, sol.result._value)
        label = "while_loop, one batch" if c == N else f"while_loop, chunks of {c}"
        print(f"  {label:44s} {1e6 * t / N:7.2f} us/fit  compile {cs:.1f} s  same status {ok}")
    for k in (most, 2 * most, 32):
        s, t, cs = timed(data, fixed_steps=True, max_steps=k)
        okrate = float(np.mean(s.result._value == 0))
        print(
            f"  {f'fixed {k} steps (scan), chunks of 1024':44s} {1e6 * t / N:7.2f} us/fit  compile {cs:.1f} s  successful {100 * okrate:.1f} %"
        )
