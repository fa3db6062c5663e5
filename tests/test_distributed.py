"""A coupled solve with its edges sharded over two processes (`jax.distributed`, a
coordinator on 127.0.0.1, one CPU device per process, gloo collectives) equals the
solve of the same graph in one process.

Each process builds the global edge arrays from its own half of the edges
(`jax.make_array_from_process_local_data`, as the docstring of
`rotation_averaging_cost` tells a user on several hosts), keeps the start
replicated, and calls the same jitted `mj.minimise`; each then solves the whole graph
alone on its own device, unsharded, and compares: the same result, the same number of
steps, the same rotations to rounding (the two programs sum the edges in different
orders). Independently of the library, the answer is a local minimum of the cost in
SciPy (no small random move lowers it)."""

import os
import socket
import subprocess
import sys
import textwrap

import pytest

_WORKER = textwrap.dedent(
    """
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    process, port = int(sys.argv[1]), sys.argv[2]
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=process)

    import numpy as np, optimistix as optx
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    from scipy.spatial.transform import Rotation
    import manifold_jax as mj
    from manifold_jax.objectives import RotationGraph, rotation_averaging_cost

    assert jax.process_count() == 2 and len(jax.devices()) == 2 and len(jax.local_devices()) == 1

    # The same graph in both processes (one seed): a spanning chain plus random edges.
    K, M = 40, 160
    rng = np.random.default_rng(0)
    truth = Rotation.random(K, random_state=1)
    i, j = list(range(K - 1)), list(range(1, K))
    while len(i) < M:
        a, b = rng.integers(0, K, 2)
        if a != b:
            i.append(int(a))
            j.append(int(b))
    i, j = np.array(i), np.array(j)
    measured = truth[i].inv() * truth[j] * Rotation.from_rotvec(0.05 * rng.normal(size=(M, 3)))
    weights = rng.uniform(0.5, 2.0, M)
    start_wxyz = mj.SO3.from_scipy(truth * Rotation.from_rotvec(0.1 * rng.normal(size=(K, 3)))).wxyz

    mesh = Mesh(np.array(jax.devices()), ("edges",))
    edges, replicated = NamedSharding(mesh, PartitionSpec("edges")), NamedSharding(mesh, PartitionSpec())
    mine = slice(process * M // 2, (process + 1) * M // 2)  # this process's edges only

    def global_edges(x):
        return jax.make_array_from_process_local_data(edges, np.asarray(x)[mine], (M,) + np.shape(x)[1:])

    graph = RotationGraph(
        global_edges(i), global_edges(j), mj.SO3(global_edges(mj.SO3.from_scipy(measured).wxyz)), global_edges(weights),
        num_nodes=K,
    )
    start = mj.SO3(jax.make_array_from_process_local_data(replicated, np.asarray(start_wxyz), (K, 4)))
    solve = jax.jit(lambda s, g: mj.minimise(rotation_averaging_cost, s, g, throw=False))
    sharded = solve(start, graph)
    sharded_wxyz = np.asarray(sharded.value.wxyz.addressable_data(0))
    sharded_steps = int(np.asarray(sharded.stats["num_steps"].addressable_data(0)))
    sharded_ok = bool(np.asarray((sharded.result == optx.RESULTS.successful).addressable_data(0)))

    # The whole graph on this process's own device, nothing sharded.
    local = RotationGraph(i, j, mj.SO3.from_scipy(measured), weights, num_nodes=K)
    one = jax.jit(lambda s, g: mj.minimise(rotation_averaging_cost, s, g, throw=False))(mj.SO3(start_wxyz), local)
    assert one.result == optx.RESULTS.successful, one.result
    assert sharded_ok and sharded_steps == int(one.stats["num_steps"]) >= 2, (sharded_steps, one.stats["num_steps"])
    np.testing.assert_allclose(sharded_wxyz, np.asarray(one.value.wxyz), rtol=0, atol=1e-10)

    def cost(r):
        return 0.5 * np.sum(weights * (measured.inv() * r[i].inv() * r[j]).magnitude() ** 2)

    found = Rotation.from_quat(sharded_wxyz, scalar_first=True)
    best = cost(found)
    for _ in range(4):
        assert cost(found * Rotation.from_rotvec(1e-4 * rng.normal(size=(K, 3)))) > best
    print(f"process {process}: {sharded_steps} steps, cost {best:.12g}, equal to one process")
    jax.distributed.shutdown()
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one():
    pytest.importorskip("scipy")
    port = str(_free_port())
    env = {key: value for key, value in os.environ.items() if key != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu")
    workers = [
        subprocess.Popen(
            [sys.executable, "-c", _WORKER, str(process), port],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for process in range(2)
    ]
    outputs = []
    try:
        for worker in workers:
            outputs.append(worker.communicate(timeout=400))
    finally:
        for worker in workers:
            worker.kill()
    for process, (worker, (stdout, stderr)) in enumerate(zip(workers, outputs)):
        assert worker.returncode == 0, f"process {process} failed:\n{stderr[-4000:]}"
        assert f"process {process}:" in stdout and "equal to one process" in stdout, stdout
