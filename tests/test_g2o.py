"""The g2o reader and writer (manifold_jax/_io/_g2o.py): the format's field order and
GTSAM's block permutation of the information, exact round trips, and a clear error
for every kind of malformed file."""

import os

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from scipy.spatial.transform import Rotation

import manifold_jax as mj
from manifold_jax import g2o
from manifold_jax._problems._coupled import PoseGraph

SETTINGS = settings(max_examples=15, deadline=None, derandomize=True)

VERTEX = "VERTEX_SE3:QUAT"
EDGE = "EDGE_SE3:QUAT"
IDENTITY_UPPER = " ".join("1" if a == b else "0" for a in range(6) for b in range(a, 6))


def vertex(v, numbers="0 0 0 0 0 0 1"):
    return f"{VERTEX} {v} {numbers}"


def edge(a, b, numbers="1 0 0 0 0 0 1", info=IDENTITY_UPPER):
    return f"{EDGE} {a} {b} {numbers} {info}"


def write_text(tmp_path, lines, name="graph.g2o"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fields_and_gtsam_information_convention(tmp_path):
    rng = np.random.default_rng(0)
    root = rng.normal(size=(6, 6))
    m = root @ root.T + 6 * np.eye(6)  # an information matrix in g2o's (t, R) order
    upper = " ".join(repr(float(x)) for x in m[np.triu_indices(6)])
    q = Rotation.random(random_state=3).as_quat()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits; xyzw, as g2o writes
    t = rng.normal(size=3)
    numbers = " ".join(repr(float(x)) for x in [*t, *q])
    path = write_text(tmp_path, [vertex(10, numbers), vertex(3), edge(10, 3, numbers, upper)])
    data = g2o.read(path)
    np.testing.assert_array_equal(data.ids, [10, 3])
    np.testing.assert_allclose(np.asarray(data.poses.rotation.as_matrix()[0]), Rotation.from_quat(q).as_matrix())
    np.testing.assert_array_equal(np.asarray(data.poses.translation[0]), t)
    np.testing.assert_array_equal(np.asarray(data.graph.i), [0])
    np.testing.assert_array_equal(np.asarray(data.graph.j), [1])
    np.testing.assert_array_equal(np.asarray(data.graph.measurements.translation[0]), t)
    # GTSAM (dataset.cpp): rotation block from g2o's (3:6, 3:6), translation from
    # (0:3, 0:3), and the off-diagonal g2o (t, R) block becomes GTSAM's (R, t)ᵀ.
    expected = np.zeros((6, 6))
    expected[:3, :3] = m[3:, 3:]
    expected[3:, 3:] = m[:3, :3]
    expected[3:, :3] = m[:3, 3:]
    expected[:3, 3:] = m[3:, :3]
    np.testing.assert_array_equal(np.asarray(data.graph.information[0]), expected)


def random_problem(rng, k, m):
    ids = rng.choice(10**6, size=k, replace=False)
    i = rng.integers(0, k, m)
    j = (i + rng.integers(1, k, m)) % k  # never i
    quaternion = lambda n: jnp.asarray(Rotation.random(n, rng=rng).as_quat(scalar_first=True).reshape(n, 4))
    poses = mj.SE3(mj.SO3(quaternion(k)), jnp.asarray(rng.normal(size=(k, 3)) * 10))
    measurements = mj.SE3(mj.SO3(quaternion(m)), jnp.asarray(rng.normal(size=(m, 3)).reshape(m, 3)))
    roots = rng.normal(size=(m, 6, 6))
    information = roots @ np.swapaxes(roots, -1, -2) + np.eye(6)
    return ids, poses, PoseGraph(i, j, measurements, information, num_nodes=k)


def assert_same(data, ids, poses, graph):
    np.testing.assert_array_equal(data.ids, ids)
    for got, want in [
        (data.poses.rotation.wxyz, poses.rotation.wxyz),
        (data.poses.translation, poses.translation),
        (data.graph.measurements.rotation.wxyz, graph.measurements.rotation.wxyz),
        (data.graph.measurements.translation, graph.measurements.translation),
        (data.graph.information, graph.information),
        (data.graph.i, graph.i),
        (data.graph.j, graph.j),
    ]:
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert data.graph.num_nodes == graph.num_nodes


@SETTINGS
@given(seed=st.integers(0, 2**31), k=st.integers(2, 8), m=st.integers(0, 12))
def test_round_trip_is_exact(tmp_path_factory, seed, k, m):
    rng = np.random.default_rng(seed)
    ids, poses, graph = random_problem(rng, k, m)
    path = tmp_path_factory.mktemp("g2o") / "graph.g2o"
    g2o.write(path, poses, graph, ids=ids)
    data = g2o.read(path)
    assert_same(data, ids, poses, graph)
    # And the file written back is the same text.
    again = path.with_name("again.g2o")
    g2o.write(again, data.poses, data.graph, ids=data.ids)
    assert again.read_text() == path.read_text()


def test_default_ids_and_float32(tmp_path):
    rng = np.random.default_rng(1)
    _, poses, graph = random_problem(rng, 5, 7)
    path = tmp_path / "graph.g2o"
    g2o.write(path, poses, graph)
    data = g2o.read(path)
    np.testing.assert_array_equal(data.ids, np.arange(5))
    small = g2o.read(path, dtype=jnp.float32)
    assert small.poses.translation.dtype == jnp.float32 and small.graph.information.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(small.poses.translation), np.asarray(poses.translation), rtol=1e-6)


def test_quaternions_are_normalised_unless_unit(tmp_path):
    path = write_text(tmp_path, [vertex(0, "0 0 0 0 0 0 2"), vertex(1, "0 0 0 0.5 0.5 0.5 0.5"), edge(0, 1)])
    data = g2o.read(path)
    np.testing.assert_array_equal(np.asarray(data.poses.rotation.wxyz), [[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]])


def test_cost_of_a_read_file(tmp_path):
    # Two vertices, one edge whose measurement equals their relative pose: zero cost;
    # moving the second vertex by δ along x costs ½ δ² Ω_xx, Ω_xx the g2o entry (0, 0).
    path = write_text(
        tmp_path,
        [vertex(0), vertex(1, "1.5 0 0 0 0 0 1"), edge(0, 1, "1 0 0 0 0 0 1", IDENTITY_UPPER.replace("1", "4", 1))],
    )
    data = g2o.read(path)
    assert float(jax.jit(mj.objectives.pose_graph_cost)(data.poses, data.graph)) == pytest.approx(0.5 * 0.5**2 * 4)


MALFORMED = [
    ([vertex(0), vertex(1), edge(0, 1), f"{VERTEX} 2 0 0 0 0 0 1"], r"line 4: expected 9 fields for VERTEX_SE3:QUAT"),
    ([vertex(0), vertex(1), f"{EDGE} 0 1 1 0 0 0 0 0 1 1 0"], r"line 3: expected 31 fields"),
    ([vertex(0), vertex("a")], r"line 2: expected an integer vertex id for the vertex, got 'a'"),
    ([vertex(0), vertex(1.0)], r"line 2: expected an integer vertex id"),
    ([vertex(-1)], r"line 1: expected a non-negative vertex id"),
    ([vertex(0, "0 0 x 0 0 0 1")], r"line 1: expected a number for z, got 'x'"),
    ([vertex(0, "0 0 nan 0 0 0 1")], r"line 1: expected a finite number for z"),
    (
        [vertex(0), vertex(1), edge(0, 1, info=IDENTITY_UPPER[:-1] + "inf")],
        r"line 3: expected a finite number for information entry 21",
    ),
    ([vertex(0), vertex(0)], r"line 2: vertex id 0 is defined twice \(first on line 1\)"),
    (
        [vertex(0), vertex(1), edge(0, 7)],
        r"line 3: expected a vertex id defined by a VERTEX_SE3:QUAT or VERTEX3 line, got 7",
    ),
    ([vertex(0), edge(0, 0)], r"line 2: expected an edge between two vertices, got vertex 0 to itself"),
    ([vertex(0, "0 0 0 0 0 0 0")], r"line 1: expected a nonzero quaternion"),
    (
        [vertex(0), vertex(1), edge(0, 1, info=IDENTITY_UPPER.replace("1", "-1", 1))],
        r"line 3: expected a positive-definite",
    ),
    ([vertex(0), vertex(1), edge(0, 1, info=" ".join(["0"] * 21))], r"line 3: expected a positive-definite"),
    (
        ["# only a comment", ""],
        r"the file: expected at least one VERTEX_SE3:QUAT, EDGE_SE3:QUAT, VERTEX3 or EDGE3 line",
    ),
    ([vertex(0), "FIX 0"], r"line 2: expected a VERTEX_SE3:QUAT, EDGE_SE3:QUAT, VERTEX3 or EDGE3 line, got tag 'FIX'"),
    ([vertex(0), "VERTEX_SE2 1 0 0 0"], r"line 2: .*got tag 'VERTEX_SE2'"),
]


@pytest.mark.parametrize("lines, message", MALFORMED)
def test_malformed_files_are_refused(tmp_path, lines, message):
    path = write_text(tmp_path, lines)
    with pytest.raises(ValueError, match=message) as info:
        g2o.read(path)
    assert str(path) in str(info.value)


def test_unknown_tags_can_be_skipped(tmp_path):
    path = write_text(tmp_path, ["# header", vertex(5), "FIX 5", vertex(9), "", edge(5, 9), "FIX 9", "VERTEX_XY 1 0 0"])
    with pytest.warns(UserWarning, match="2 FIX, 1 VERTEX_XY"):
        data = g2o.read(path, unknown="skip")
    np.testing.assert_array_equal(data.ids, [5, 9])
    assert data.graph.i.shape == (1,)
    with pytest.raises(ValueError, match="unknown"):
        g2o.read(path, unknown="ignore")


def test_vertices_may_follow_their_edges(tmp_path):
    data = g2o.read(write_text(tmp_path, [edge(4, 2), vertex(2), vertex(4)]))
    np.testing.assert_array_equal(data.ids, [2, 4])
    np.testing.assert_array_equal(np.asarray(data.graph.i), [1])
    np.testing.assert_array_equal(np.asarray(data.graph.j), [0])


def test_write_is_atomic(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    ids, poses, graph = random_problem(rng, 4, 5)
    path = tmp_path / "graph.g2o"
    path.write_text("old contents\n")
    os.chmod(path, 0o640)

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        g2o.write(path, poses, graph, ids=ids)
    assert path.read_text() == "old contents\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["graph.g2o"]  # no temporary left
    monkeypatch.undo()
    g2o.write(path, poses, graph, ids=ids)
    assert os.stat(path).st_mode & 0o777 == 0o640  # the replaced file's permissions
    assert_same(g2o.read(path), ids, poses, graph)
    with pytest.raises(ValueError, match="distinct"):
        g2o.write(path, poses, graph, ids=[1, 1, 2, 3])
    with pytest.raises(ValueError, match="batch shape"):
        g2o.write(path, mj.SE3.identity((3,)), graph)


def test_cost_equals_gtsam_graph_error(tmp_path):
    # GTSAM (not a dependency: skipped without it) reads the same file with its own
    # information convention and Pose3 logarithm: its ½ Σ eᵀΩe must be ours, with full
    # information matrices (off-diagonal blocks) and large errors.
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(5)
    ids, poses, graph = random_problem(rng, 6, 10)
    path = tmp_path / "graph.g2o"
    g2o.write(path, poses, graph, ids=ids)
    factors, values = gtsam.readG2o(str(path), True)
    assert factors.size() == 10 and values.size() == 6
    ours = float(jax.jit(mj.objectives.pose_graph_cost)(poses, graph))
    assert ours == pytest.approx(factors.error(values), rel=1e-12)
