"""Shared helpers of the benchmark scripts: setup reporting, timing, problem
generation, closed-form yardsticks, baselines, and JSON/PNG output.

Every script measures its baselines in the same process and run as the solver it
benchmarks, and reports ratios, because the machines these run on are shared and
noisy. Times are the best of several repeats of a call that has already been
compiled, with `block_until_ready` on its outputs.
"""

import argparse
import gc
import json
import math
import os
import platform
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# JAX enables float64 only through the global flag. The benchmarks are applications,
# not the library, so they set it here (f32 runs cast their inputs explicitly).
import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import manifold_jax as mj  # noqa: E402

# The closed forms the tests check against (tests/wahba.py), imported as tests.wahba:
# `wahba` alone is benchmarks/wahba.py, which a script's own directory puts first.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.wahba import angle_between, umeyama as _umeyama  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


# -- command line and setup -----------------------------------------------------------


def parse_args(
    description: str, extra: Callable[[argparse.ArgumentParser], object] | None = None
) -> argparse.Namespace:
    """The common options (--quick, --repeats, --seed); `extra` adds a script's own (what it
    returns, such as add_argument's Action, is ignored)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help="small sizes, for development")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (best is kept)")
    parser.add_argument("--seed", type=int, default=0)
    if extra is not None:
        extra(parser)
    return parser.parse_args()


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def core_version() -> str:
    """git HEAD and a hash of the library's sources as they are now: the core changes
    under the benchmarks while it is being developed, and numbers belong to a version."""
    import hashlib
    import subprocess

    package = Path(mj.__file__).resolve().parent
    digest = hashlib.sha1()
    for path in sorted(package.glob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=package, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        head = "?"
    return f"HEAD {head}, sources {digest.hexdigest()[:12]}"


def setup(name: str, **extra) -> dict:
    """The machine and software a benchmark ran on; printed and stored in its JSON."""
    device = jax.devices()[0]
    info = {
        "benchmark": name,
        "command": "python " + " ".join([f"benchmarks/{Path(sys.argv[0]).name}"] + sys.argv[1:]),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": f"{cpu_model()}, {os.cpu_count()} cores" if device.platform == "cpu" else device.device_kind,
        "platform": device.platform,
        "device": str(getattr(device, "device_kind", device)),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "optimistix": optx.__version__,
        "equinox": eqx.__version__,
        "manifold_jax": f"{mj.__version__} ({core_version()})",
        "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        **extra,
    }
    print(f"# {name}")
    for key, value in info.items():
        if key != "benchmark":
            print(f"#   {key}: {value}")
    return info


# -- timing ---------------------------------------------------------------------------


def block(tree):
    return jax.tree.map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x, tree)


def best_time(fn: Callable, *args, repeats: int = 5, min_time: float = 0.05) -> float:
    """Best wall time of one call `fn(*args)` (already compiled), in seconds.

    Each repeat runs the call as many times as fit in `min_time` (at least once) and
    keeps the mean of that repeat; the best repeat is returned: the least disturbed
    by other processes on a shared machine.
    """
    block(fn(*args))
    start = time.perf_counter()
    block(fn(*args))
    single = time.perf_counter() - start
    number = max(1, int(min_time / max(single, 1e-9)))
    best = single
    for _ in range(repeats):
        out = None  # assigned below: number ≥ 1
        start = time.perf_counter()
        for _ in range(number):
            out = fn(*args)
        block(out)
        best = min(best, (time.perf_counter() - start) / number)
    return best


def best_times(
    calls: dict[str, tuple[Callable, tuple]],
    repeats: int = 5,
    min_time: float = 0.05,
    *,
    warm: bool = False,
    long_call: float = float("inf"),
) -> dict[str, float]:
    """`best_time` of several calls, their repeats interleaved, so that a burst of load
    on a shared machine hits them all alike and their ratios stay fair.

    `warm`: every call has already run once (compiled), so no untimed call is made
    first. `long_call`: a call whose first timed run takes longer than this many
    seconds is not repeated; repeats filter bursts of load out of short calls, and a
    call of seconds averages them over itself.
    """
    numbers, best = {}, {}
    for name, (fn, args) in calls.items():
        if not warm:
            block(fn(*args))
        start = time.perf_counter()
        block(fn(*args))
        best[name] = time.perf_counter() - start
        numbers[name] = max(1, int(min_time / max(best[name], 1e-9)))
    for _ in range(repeats):
        for name, (fn, args) in calls.items():
            if best[name] > long_call:
                continue
            out = None  # assigned below: numbers[name] ≥ 1
            start = time.perf_counter()
            for _ in range(numbers[name]):
                out = fn(*args)
            block(out)
            best[name] = min(best[name], (time.perf_counter() - start) / numbers[name])
    return best


def compile_times(make_fn: Callable[[], Callable], *args) -> dict:
    """The cost of a fresh `jax.jit` of `make_fn()` on `args`, with every JAX cache
    cleared first, as a new process would see it (after backend start-up):

    - `trace_lower_s`: tracing to a jaxpr and lowering to StableHLO;
    - `compile_s`: XLA compilation of the lowered module;
    - `first_call_s`: a second fresh jit called once: trace + lower + compile + run,
      what a user waits for at the first call.
    """
    jax.clear_caches()
    gc.collect()
    fn = jax.jit(make_fn())
    start = time.perf_counter()
    lowered = fn.lower(*args)
    lowered_at = time.perf_counter()
    lowered.compile()
    compiled_at = time.perf_counter()
    jax.clear_caches()
    gc.collect()
    fn = jax.jit(make_fn())
    start_call = time.perf_counter()
    block(fn(*args))
    first_call = time.perf_counter() - start_call
    return {
        "trace_lower_s": lowered_at - start,
        "compile_s": compiled_at - lowered_at,
        "first_call_s": first_call,
    }


def peak_rss_mb() -> float:
    """The process's peak resident memory so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# -- problems -------------------------------------------------------------------------


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform (Haar) rotation matrices, float64: the library's `mj.SO3.random`, keyed
    from `rng` so that a benchmark's problems follow from its --seed."""
    key = jax.random.PRNGKey(int(rng.integers(2**31)))
    return np.asarray(mj.SO3.random(key, (n,), dtype=jnp.float64).as_matrix())


def wahba_problems(rng: np.random.Generator, num: int, pairs: int = 20, noise: float = 0.01) -> dict:
    """`num` Wahba problems: unit vectors v, u = R_true v + noise·N(0, I), weights 1.

    Returns float64 numpy arrays: `u`, `v` (num, pairs, 3), `rotation` (num, 3, 3),
    and the precomputed `B` = Σ u vᵀ and `c` = Σ (|u|² + |v|²), with which
    Σ|u − R v|² = c − 2 tr(Rᵀ B).
    """
    rotation = random_rotations(rng, num)
    v = rng.standard_normal((num, pairs, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    u = np.einsum("nij,npj->npi", rotation, v) + noise * rng.standard_normal((num, pairs, 3))
    return {
        "u": u,
        "v": v,
        "rotation": rotation,
        "B": np.einsum("npi,npj->nij", u, v),
        "c": np.sum(u**2, axis=(1, 2)) + np.sum(v**2, axis=(1, 2)),
    }


def closed_form_numpy(B: np.ndarray) -> np.ndarray:
    """argmax_R tr(Rᵀ B) over SO(3) in float64, the oracle against which every
    iterative solution is checked: the library's closed form `wahba_svd` of the pairs
    (B eₖ, eₖ), whose Σ u vᵀ is B."""
    B = np.asarray(B, np.float64)
    # NumPy in, NumPy out (np.asarray narrows wahba_svd's NumPy-or-JAX return type).
    return np.asarray(mj.objectives.wahba_svd(np.swapaxes(B, -1, -2), np.broadcast_to(np.eye(3), B.shape)))


def closed_form_jax(B: jax.Array) -> jax.Array:
    """The same closed form in JAX (batched; vmapped by some callers)."""
    # JAX in, JAX out (jnp.asarray narrows the return type; a no-op on a JAX array).
    return jnp.asarray(
        mj.objectives.wahba_svd(jnp.swapaxes(B, -1, -2), jnp.broadcast_to(jnp.eye(3, dtype=B.dtype), B.shape))
    )


def umeyama(p, q, *, scale: bool = False, closed_form: Callable = closed_form_numpy, xp=np):
    """argmin Σ|q − (s R p + t)|² over rotations R and translations t (and s > 0 with
    `scale`; else s = 1): Umeyama (1991), tests/wahba.py's `umeyama` (the one copy) with
    R = `closed_form`(B) of the centred cross-covariance B. Returns `(R, s, t)`. NumPy
    float64 by default, the oracle, for stacks (..., n, 3); `closed_form=closed_form_jax,
    xp=jnp` for one problem in JAX (vmapped by the caller).
    """
    return _umeyama(xp.asarray(p), xp.asarray(q), scale=scale, closed_form=closed_form)


def rotation_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """The angle of R1ᵀR2, in float64, accurate near 0 and π, NaN for a NaN fit: the
    tests' `angle_between` (tests/wahba.py), the one copy of the formula."""
    return angle_between(R1, R2)


def angle_tolerance(dtype) -> float:
    """The angle below which a fit counts as the global minimum."""
    return 1e-6 if jnp.dtype(dtype) == jnp.float64 else 1e-3


# -- objectives -----------------------------------------------------------------------


def wahba_b_form(r: mj.SO3, args) -> jax.Array:
    """Σ|u − R v|² as c − 2 tr(Rᵀ B): one 3×3 matrix per problem, whatever n."""
    B, c = args
    return c - 2 * jnp.sum(r.as_matrix() * B)


def wahba_direct(r: mj.SO3, args) -> jax.Array:
    """Σ|u − R v|², written as a user would, over the n pairs."""
    u, v = args
    return jnp.sum((u - r.apply(v)) ** 2)


def wahba_residuals(r: mj.SO3, args) -> jax.Array:
    """The residuals u − R v, for Gauss–Newton / Levenberg–Marquardt."""
    u, v = args
    return u - r.apply(v)


# -- baselines ------------------------------------------------------------------------


def rotation_vector_bfgs(cost: Callable, y0_omega, args, *, rtol: float, atol: float, max_steps: int = 256):
    """optimistix.BFGS on the global rotation-vector parameterisation R = exp(φ),
    φ ∈ R³, from φ = 0: the unconstrained baseline a JAX user would reach for."""
    solver = optx.BFGS(rtol=rtol, atol=atol)
    sol = optx.minimise(
        lambda phi, a: cost(mj.SO3.exp(phi), a), solver, y0_omega, args, max_steps=max_steps, throw=False
    )
    return mj.SO3.exp(sol.value), sol.stats["num_steps"], sol.result


class GradientDescentState(eqx.Module):
    y: Any
    f: jax.Array
    grad: jax.Array
    alpha: jax.Array
    step: jax.Array
    done: jax.Array


def chart_value_and_grad(cost: Callable, y, args):
    """f and the chart gradient g at ω = 0 (the exact retraction; g is the same with
    any retraction that agrees with it to first order)."""
    zero = jnp.zeros((mj.tangent_dim(y),), jnp.result_type(*jax.tree.leaves(y)))
    return jax.value_and_grad(lambda omega: cost(mj.retract(y, omega), args))(zero)


def gradient_descent(
    cost: Callable,
    y0,
    args,
    *,
    tol: float,
    max_steps: int = 256,
    initial_step: float = 1.0,
    sufficient_decrease: float = 0.5,
    max_backtracks: int = 30,
    record: bool = False,
):
    """First-order Riemannian gradient descent in the chart: ω = −α g, y ← retract(y, ω),
    with Armijo backtracking (halving), the next trial step doubled after a step
    accepted without backtracking. The sufficient-decrease constant is 0.5, not the
    usual 1e-4: on a quadratic it accepts only α ≤ 1/λ, while with 1e-4 steps near
    2/λ pass and converge arbitrarily slowly (measured on Wahba, α₀ = 1: 5 % of
    problems at a 1000-step cap). Stops when |α g|∞ ≤ tol, or after
    `max_steps` steps.

    Returns `(y, num_steps, grad_norms)`; `grad_norms` (max_steps,) is recorded only
    with `record=True` (NaN after termination).
    """
    f0, g0 = chart_value_and_grad(cost, y0, args)
    dtype = g0.dtype

    def trial(y, grad, alpha):
        y_new = mj.retract(y, -alpha * grad)
        return y_new, cost(y_new, args)

    def body(k, carry):
        state, history = carry
        g2 = state.grad @ state.grad

        def not_enough(c):
            alpha, _, f_try, j = c
            return ~(f_try <= state.f - sufficient_decrease * alpha * g2) & (j < max_backtracks)

        def halve(c):
            alpha, _, _, j = c
            return (0.5 * alpha, *trial(state.y, state.grad, 0.5 * alpha), j + 1)

        start = (state.alpha, *trial(state.y, state.grad, state.alpha), 0)
        alpha, y_new, _, halvings = jax.lax.while_loop(not_enough, halve, start)
        f_next, g_next = chart_value_and_grad(cost, y_new, args)
        # Grow the step only after a first trial that was accepted as it was; doubling
        # after every step makes the step size oscillate (measured: 6× more steps).
        grown = jnp.where(halvings == 0, 2 * alpha, alpha)
        new = GradientDescentState(
            y=y_new,
            f=f_next,
            grad=g_next,
            alpha=jnp.minimum(grown, 1e6).astype(dtype),
            step=state.step + 1,
            done=jnp.max(jnp.abs(alpha * state.grad)) <= tol,
        )
        new = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state, new)
        if record:
            history = history.at[k].set(jnp.where(state.done, jnp.nan, jnp.linalg.norm(state.grad)))
        return new, history

    state = GradientDescentState(
        y=y0, f=f0, grad=g0, alpha=jnp.asarray(initial_step, dtype), step=jnp.array(0), done=jnp.array(False)
    )
    history = jnp.full((max_steps if record else 1,), jnp.nan, dtype)
    if record:
        # A fixed-length loop, so that every problem records max_steps entries.
        state, history = jax.lax.fori_loop(0, max_steps, body, (state, history))
    else:
        state, history = jax.lax.while_loop(
            lambda c: ~c[0].done & (c[0].step < max_steps), lambda c: body(0, c), (state, history)
        )
    return state.y, state.step, history


# -- solver variants ------------------------------------------------------------------
# A variant is a solver of its own (a small subclass) or a field value (`mj.Newton(pure=True)`),
# never an edit of the library: what cannot be said that way is not measured.


class ExactChartNewton(mj.Newton):
    """`mj.Newton` with the chart derivatives taken through the exact exponential
    (`mj.retract`) instead of the library's second-order one (`_chart.pullback`), in
    the library's single forward-over-reverse pass: same g and H at ω = 0 (the paper's
    remark after eq. 9), so same steps; chart_order.py and compile.py measure the cost."""

    def model(self, fn, y, args):
        chart = lambda omega: fn(mj.retract(y, omega), args)

        def gradient(omega):
            (value, aux), grad = jax.value_and_grad(chart, has_aux=True)(omega)
            return grad, (value, grad, aux)

        zero = jnp.zeros((mj.tangent_dim(y),), jnp.result_type(*jax.tree.leaves(y)))
        hessian, (value, grad, aux) = jax.jacfwd(gradient, has_aux=True)(zero)
        return value, grad, 0.5 * (hessian + hessian.T), aux


# -- output ---------------------------------------------------------------------------


def print_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> None:
    """Print `rows` with `columns` = [(key, header, format)]."""
    cells = [[header for _, header, _ in columns]]
    for row in rows:
        line = []
        for key, _, fmt in columns:
            value = row.get(key)
            line.append("—" if value is None else (fmt.format(value) if fmt else str(value)))
        cells.append(line)
    widths = [max(len(r[i]) for r in cells) for i in range(len(columns))]
    for i, line in enumerate(cells):
        print("  ".join(c.rjust(w) if i else c.ljust(w) for c, w in zip(line, widths)))
        if i == 0:
            print("  ".join("-" * w for w in widths))


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.generic, jax.Array)):
        x = np.asarray(x)
        return x.item() if x.ndim == 0 else x.tolist()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(name: str, quick: bool, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}{'_quick' if quick else ''}.json"
    partial = path.with_name(path.name + ".partial")  # then renamed: never half a file
    partial.write_text(json.dumps(_jsonable(payload), indent=1) + "\n")
    os.replace(partial, path)
    print(f"wrote {path.relative_to(RESULTS.parent.parent)}")
    return path


def figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, name: str, quick: bool) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}{'_quick' if quick else ''}.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    print(f"wrote {path.relative_to(RESULTS.parent.parent)}")
    return path
