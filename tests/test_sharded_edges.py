"""Coupled problems with their edges sharded over 4 simulated CPU devices (in a
subprocess, as `XLA_FLAGS=--xla_force_host_platform_device_count=4` must be set
before the backend starts).

The edge arrays of a `RotationGraph` / `PoseGraph` are placed with
`NamedSharding(Mesh(devices, ("edges",)), PartitionSpec("edges"))`, the starting
point is replicated, and `jax.jit(lambda g: mj.minimise(cost, start, g))` is left to
XLA's SPMD partitioner. What is checked:

- the compiled program keeps the edges sharded: its parameters are the per-device
  blocks (m/4 edges), no array the size of all m edges appears anywhere in it (no
  device ever gathers the graph), and the devices combine their contributions with
  all-reduces of vertex-sized arrays;
- a rotation-averaging solve (K = 200, m = 2000) equals the single-device solve of
  the same graph: the same rotations to 1e-10, the same number of steps, the same
  result. The two programs sum the edges in different orders, so they agree to
  rounding, not bitwise;
- edges that do not divide among the devices are padded with edges of weight zero
  (`jax.device_put` refuses an uneven split): the padded cost has the unpadded cost's
  value and gradient, and the padded solve, sharded, equals it on one device;
- independently of the library, each sharded answer is a local minimum of the cost
  evaluated in SciPy (no small random move lowers it);
- for a pose graph (42 edges padded to 44) the cost, its gradient and a
  Hessian-vector product, all the solver asks of the edges, sharded equal the
  unpadded single-device ones, in a program of the same shape (sharded parameters,
  one all-reduce). A whole sharded pose-graph solve is not run here: its compilation
  alone costs about twice the rotation solve's.
"""

import os
import subprocess
import sys
import textwrap

import pytest

_SCRIPT = textwrap.dedent(
    """
    import re
    import jax, jax.numpy as jnp, numpy as np, optimistix as optx, scipy.linalg
    jax.config.update("jax_enable_x64", True)
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    from scipy.spatial.transform import Rotation
    import manifold_jax as mj
    from manifold_jax.objectives import PoseGraph, RotationGraph, pose_graph_cost, rotation_averaging_cost

    assert len(jax.devices()) == 4, jax.devices()
    edges = NamedSharding(Mesh(np.array(jax.devices()), ("edges",)), PartitionSpec("edges"))
    shard = lambda graph: jax.tree.map(lambda x: jax.device_put(x, edges), graph)

    def random_edges(rng, k, m):
        # A spanning chain (the graph is connected) plus random edges, no self-loops.
        i, j = list(range(k - 1)), list(range(1, k))
        while len(i) < m:
            a, b = rng.integers(0, k, 2)
            if a != b:
                i.append(int(a))
                j.append(int(b))
        return np.array(i), np.array(j)

    def check_program(compiled, m, shards):
        # The edge arrays enter as per-device blocks, nothing of the full edge count
        # exists anywhere in the partitioned program, and the devices all-reduce.
        text = compiled.as_text()
        entry = next(line for line in text.splitlines() if line.startswith("ENTRY"))
        assert f"[{m // shards}]" in entry and f"[{m // shards},4]" in entry, entry
        assert not re.search(rf"\\[{m}[,\\]]", text), "an array of all the edges appears"
        assert "all-reduce(" in text
        reductions = re.findall(r"= ([^\\n]*?) all-reduce\\(", text)
        assert reductions and all(f"[{m}" not in shapes for shapes in reductions), reductions

    # -- rotation averaging: K = 200 rotations, m = 2000 edges (500 per device) -------
    K, M = 200, 2000
    rng = np.random.default_rng(0)
    truth = Rotation.random(K, random_state=1)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    i, j = random_edges(rng, K, M)
    measured = truth[i].inv() * truth[j] * Rotation.from_rotvec(0.05 * rng.normal(size=(M, 3)))
    weights = rng.uniform(0.5, 2.0, M)
    graph = RotationGraph(i, j, mj.SO3.from_scipy(measured), weights)
    start = mj.SO3.from_scipy(truth * Rotation.from_rotvec(0.1 * rng.normal(size=(K, 3))))

    solve = jax.jit(lambda g: mj.minimise(rotation_averaging_cost, start, g, throw=False))
    compiled = solve.lower(shard(graph)).compile()
    check_program(compiled, M, 4)

    def compare(graph):
        one, many = solve(graph), compiled(shard(graph))
        assert one.result == optx.RESULTS.successful, one.result
        np.testing.assert_array_equal(many.result._value, one.result._value)
        assert int(many.stats["num_steps"]) == int(one.stats["num_steps"]) >= 2, (many.stats, one.stats)
        assert many.value.wxyz.shape == (K, 4)
        np.testing.assert_allclose(many.value.wxyz, one.value.wxyz, rtol=0, atol=1e-10)
        return many.value

    # The oracle: ½ Σ w |Log(R_ij⁻¹ R_i⁻¹ R_j)|² in SciPy, at the sharded answer and
    # at small random moves of it (a local minimum: none is lower).
    def check_minimum(solution, graph, i, j, measured, weights):
        def cost(r):
            return 0.5 * np.sum(weights * (measured.inv() * r[i].inv() * r[j]).magnitude() ** 2)

        found = Rotation.from_quat(np.asarray(solution.wxyz), scalar_first=True)
        best = cost(found)
        np.testing.assert_allclose(float(rotation_averaging_cost(solution, graph)), best, rtol=1e-12)
        for _ in range(4):
            assert cost(found * Rotation.from_rotvec(1e-4 * rng.normal(size=(K, 3)))) > best

    check_minimum(compare(graph), graph, i, j, measured, weights)

    # 1998 edges do not divide by 4 (`jax.device_put` refuses an uneven split): two
    # edges of weight zero (any i ≠ j) pad them to 2000, which also reuses both programs.
    M = 1998
    fewer = RotationGraph(i[:M], j[:M], mj.SO3.from_scipy(measured[:M]), weights[:M])
    padded = RotationGraph(
        np.concatenate([i[:M], [0, 0]]),
        np.concatenate([j[:M], [1, 1]]),
        mj.SO3.from_scipy(Rotation.concatenate([measured[:M], Rotation.identity(2)])),
        np.concatenate([weights[:M], [0.0, 0.0]]),
    )
    gradient = jax.grad(lambda q, g: rotation_averaging_cost(mj.SO3(q), g))
    np.testing.assert_allclose(
        rotation_averaging_cost(start, padded), rotation_averaging_cost(start, fewer), rtol=1e-13
    )
    np.testing.assert_allclose(gradient(start.wxyz, padded), gradient(start.wxyz, fewer), rtol=0, atol=1e-12)
    check_minimum(compare(padded), fewer, i[:M], j[:M], measured[:M], weights[:M])

    # -- a pose graph whose 42 edges are padded to 44: the cost, its gradient and a
    # Hessian-vector product (all the solver asks of the edges) sharded equal one
    # device's, unpadded. (A whole sharded pose-graph solve compiles for ~2× as long as
    # the rotation one, too long for the suite; it shards the same way.)
    K, M = 16, 42
    rng = np.random.default_rng(2)
    rotations = Rotation.random(K, random_state=3)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    translations = 2 * rng.normal(size=(K, 3))
    i, j = random_edges(rng, K, M)
    relative = Rotation.from_rotvec(0.05 * rng.normal(size=(M, 3)))
    measurements = mj.SE3(
        mj.SO3.from_scipy(rotations[i].inv() * rotations[j] * relative),
        jnp.asarray(rotations[i].inv().apply(translations[j] - translations[i]) + 0.05 * rng.normal(size=(M, 3))),
    )
    root = 0.3 * rng.normal(size=(M, 6, 6))
    information = root @ np.swapaxes(root, 1, 2) + np.eye(6) * rng.uniform(1, 3, (M, 6, 1))
    graph = PoseGraph(i, j, measurements, information)
    pad = 4 - M % 4
    padded = PoseGraph(
        np.concatenate([i, np.zeros(pad, int)]),
        np.concatenate([j, np.ones(pad, int)]),
        mj.SE3(
            mj.SO3(jnp.concatenate([measurements.rotation.wxyz, jnp.tile(jnp.array([1.0, 0, 0, 0]), (pad, 1))])),
            jnp.concatenate([measurements.translation, jnp.zeros((pad, 3))]),
        ),
        np.concatenate([information, np.zeros((pad, 6, 6))]),
        num_nodes=K,
    )
    point = (jnp.asarray(rotations.as_quat(scalar_first=True)), jnp.asarray(translations))
    direction = (jnp.asarray(rng.normal(size=(K, 4))), jnp.asarray(rng.normal(size=(K, 3))))

    @jax.jit
    def derivatives(graph):
        cost = lambda p: pose_graph_cost(mj.SE3(mj.SO3(p[0]), p[1]), graph)
        value, gradient = jax.value_and_grad(cost)(point)
        return value, gradient, jax.jvp(jax.grad(cost), (point,), (direction,))[1]

    alone = derivatives(graph)
    compiled = derivatives.lower(shard(padded)).compile()
    check_program(compiled, M + pad, 4)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12), compiled(shard(padded)), alone
    )
    print("sharded edges ok")
    """
)


@pytest.mark.slow
def test_edges_sharded_over_four_devices_equal_one_device():
    environment = dict(os.environ)
    environment["XLA_FLAGS"] = (environment.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    environment["JAX_PLATFORMS"] = "cpu"
    result = subprocess.run(
        [sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=environment, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sharded edges ok" in result.stdout
