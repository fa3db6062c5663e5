"""g2o.read beyond the g2o types: TORO/iSAM's VERTEX3 / EDGE3 against scipy's Euler
angles and against GTSAM's own reader (`gtsam.readG2o`: equal graphs, equal
`graph.error`), on generated files and on the 3-D files of GTSAM's `Data/`; and the
text itself: ids, encodings and characters, each bad line refused with its number."""

import os

import hypothesis.strategies as st
import jax
import numpy as np
import pytest
from hypothesis import given, settings
from scipy.spatial.transform import Rotation

import manifold_jax as mj
from manifold_jax import g2o

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True)
_cost = jax.jit(mj.objectives.pose_graph_cost)
_UPPER = np.triu_indices(6)


def _numbers(values):
    return " ".join(repr(float(x)) for x in values)


def _information(rng):
    root = rng.normal(size=(6, 6))
    return root @ root.T + 0.5 * np.eye(6)  # full, off-diagonal blocks included


def _random_file(rng, k=6, m=10, tags=("VERTEX3", "EDGE3")):
    """A file of k vertices and m edges, each line of one of `tags`' kinds (drawn),
    with angles far outside (−π, π] and full information; and what it says: ids,
    per-vertex (tag, numbers), per-edge (tag, i, j, numbers, information)."""
    vertex_tags = [t for t in tags if t.startswith("VERTEX")]
    edge_tags = [t for t in tags if t.startswith("EDGE")]
    ids = rng.choice(10**9, size=k, replace=False)
    lines, vertices, edges = ["# a comment"], [], []
    for v in ids:
        tag = vertex_tags[rng.integers(len(vertex_tags))]
        pose = _pose(rng, tag)
        vertices.append((tag, pose))
        lines.append(f"{tag} {v} {_numbers(pose)}")
    for _ in range(m):
        a, b = rng.choice(ids, size=2, replace=False)
        tag = edge_tags[rng.integers(len(edge_tags))]
        pose, information = _pose(rng, tag), _information(rng)
        edges.append((tag, a, b, pose, information))
        lines.append(f"{tag} {a} {b} {_numbers(pose)} {_numbers(information[_UPPER])}")
    return "\n".join(lines) + "\n", ids, vertices, edges


def _pose(rng, tag):
    t = rng.normal(size=3) * 5
    if tag.endswith("3"):
        return np.concatenate([t, rng.uniform(-10, 10, size=3)])  # roll pitch yaw
    return np.concatenate([t, Rotation.random(rng=rng).as_quat()])  # qx qy qz qw


def _matrix(tag, pose):
    """The rotation a line means, by scipy: TORO's R = Rz(yaw) Ry(pitch) Rx(roll) is
    scipy's intrinsic "ZYX" sequence of (yaw, pitch, roll)."""
    if tag.endswith("3"):
        roll, pitch, yaw = pose[3:]
        return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    return Rotation.from_quat(pose[3:]).as_matrix()


def _library_order(tag, information):
    """(rotation, translation) order: g2o's QUAT edges are (t, R); GTSAM reads EDGE3 as is."""
    if tag == "EDGE3":
        return information
    swap = [3, 4, 5, 0, 1, 2]
    return information[swap][:, swap]


def test_toro_lines_by_scipys_euler_angles(tmp_path):
    rng = np.random.default_rng(7)
    text, ids, vertices, edges = _random_file(rng, tags=("VERTEX3", "VERTEX_SE3:QUAT", "EDGE3", "EDGE_SE3:QUAT"))
    path = tmp_path / "mixed.graph"
    path.write_text(text)
    data = g2o.read(path)
    np.testing.assert_array_equal(data.ids, ids)
    rotations = np.asarray(data.poses.rotation.as_matrix())
    for k, (tag, pose) in enumerate(vertices):
        np.testing.assert_allclose(rotations[k], _matrix(tag, pose), rtol=0, atol=1e-14)
        np.testing.assert_array_equal(np.asarray(data.poses.translation[k]), pose[:3])
    measured = np.asarray(data.graph.measurements.rotation.as_matrix())
    index = {v: k for k, v in enumerate(ids)}
    for e, (tag, a, b, pose, information) in enumerate(edges):
        assert (int(data.graph.i[e]), int(data.graph.j[e])) == (index[a], index[b])
        np.testing.assert_allclose(measured[e], _matrix(tag, pose), rtol=0, atol=1e-14)
        np.testing.assert_array_equal(np.asarray(data.graph.measurements.translation[e]), pose[:3])
        np.testing.assert_array_equal(np.asarray(data.graph.information[e]), _library_order(tag, information))


def _assert_equals_gtsam(gtsam, path, data, rng):
    """GTSAM's readG2o of the same file: the same edges (keys, measurements to 1e-9,
    information to 1e-9 relative), the same vertices, and GTSAM's `graph.error` equal
    to the library's cost, at the file's poses and at random ones."""
    factors, values = gtsam.readG2o(str(path), True)
    assert factors.size() == data.graph.i.shape[0]
    edges = [factors.at(e) for e in range(factors.size())]
    keys = np.array([list(factor.keys()) for factor in edges]).reshape(-1, 2)
    np.testing.assert_array_equal(
        keys, np.stack([data.ids[np.asarray(data.graph.i)], data.ids[np.asarray(data.graph.j)]], 1)
    )
    gtsam_measured = np.array([factor.measured().matrix() for factor in edges]).reshape(-1, 4, 4)
    np.testing.assert_allclose(np.asarray(data.graph.measurements.as_matrix()), gtsam_measured, rtol=0, atol=1e-9)
    expected = np.array([factor.noiseModel().information() for factor in edges]).reshape(-1, 6, 6)
    scale = np.abs(expected).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(np.asarray(data.graph.information) / scale, expected / scale, rtol=0, atol=1e-9)
    poses = np.asarray(data.poses.as_matrix())
    if values.size():  # a file of edges only has no vertices for GTSAM
        assert sorted(values.keys()) == sorted(data.ids.tolist())
        for k, key in enumerate(data.ids):
            np.testing.assert_allclose(values.atPose3(key).matrix(), poses[k], rtol=0, atol=1e-9)
    n = len(data.ids)
    shuffled = mj.SE3(
        mj.SO3(Rotation.random(n, rng=rng).as_quat(scalar_first=True).reshape(n, 4)), rng.normal(size=(n, 3)) * 3
    )
    for trial in (data.poses, shuffled):
        at = gtsam.Values()
        for key, matrix in zip(data.ids.tolist(), np.asarray(trial.as_matrix())):
            at.insert(key, gtsam.Pose3(matrix))
        assert float(_cost(trial, data.graph)) == pytest.approx(factors.error(at), rel=1e-9)


def test_toro_and_g2o_lines_equal_gtsams_reader(tmp_path):
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(8)
    text, *_ = _random_file(rng, k=8, m=20, tags=("VERTEX3", "VERTEX_SE3:QUAT", "EDGE3", "EDGE_SE3:QUAT"))
    path = tmp_path / "mixed.graph"
    path.write_text(text)
    _assert_equals_gtsam(gtsam, path, g2o.read(path), rng)


def _gtsam_data(name):
    gtsam = pytest.importorskip("gtsam")
    path = os.path.join(os.path.dirname(gtsam.__file__), "Data", name)
    if not os.path.exists(path):
        pytest.skip(f"GTSAM's wheel ships no Data/{name}")
    return gtsam, path


def test_sphere2500_equals_gtsams_reader():
    # TORO's standard 3-D benchmark, as GTSAM ships it: 4949 EDGE3 lines, no vertex.
    gtsam, path = _gtsam_data("sphere2500.txt")
    data = g2o.read(path)
    np.testing.assert_array_equal(data.ids, np.arange(2500))  # the ids the edges name, increasing
    np.testing.assert_array_equal(np.asarray(data.poses.as_matrix()), np.broadcast_to(np.eye(4), (2500, 4, 4)))
    _assert_equals_gtsam(gtsam, path, data, np.random.default_rng(9))


def test_toro_edges_without_information_are_refused():
    # GTSAM's sphere_smallnoise.graph has EDGE3 lines of 8 numbers (no information):
    # GTSAM's reader keeps one factor of garbage; this one names the first such line.
    _, path = _gtsam_data("sphere_smallnoise.graph")
    with open(path) as file:
        first = next(n for n, line in enumerate(file, start=1) if line.startswith("EDGE3"))
    with pytest.raises(ValueError, match=rf"line {first}: expected 30 fields for EDGE3 \(i j x y z roll pitch yaw"):
        g2o.read(path)


def test_a_file_of_edges_only(tmp_path):
    info = " ".join("1" if a == b else "0" for a in range(6) for b in range(a, 6))
    path = tmp_path / "edges.graph"
    path.write_text(f"EDGE3 9 2 1 0 0 0 0 0 {info}\nEDGE3 2 5 1 0 0 0 0 0.5 {info}\n")
    data = g2o.read(path)
    np.testing.assert_array_equal(data.ids, [2, 5, 9])
    np.testing.assert_array_equal(np.asarray(data.graph.i), [2, 0])
    np.testing.assert_array_equal(np.asarray(data.graph.j), [0, 1])
    np.testing.assert_array_equal(np.asarray(data.poses.rotation.wxyz), np.tile([1.0, 0, 0, 0], (3, 1)))
    # But where vertices are given, an edge to an undefined one is still refused.
    path.write_text(f"VERTEX3 2 0 0 0 0 0 0\nEDGE3 2 5 1 0 0 0 0 0 {info}\n")
    with pytest.raises(ValueError, match="line 2: expected a vertex id defined by a VERTEX_SE3:QUAT or VERTEX3 line"):
        g2o.read(path)


# -- the text: ids, encodings, characters -------------------------------------------------

_NON_ASCII_DIGITS = st.text(st.characters(categories=["Nd"]), min_size=1, max_size=4).filter(
    lambda text: not text.isascii()
)
_INVALID_UTF8 = st.one_of(
    st.sampled_from([b"\x80", b"\xff", b"\xc3", b"\xed\xa0\x80", b"\xc0\xaf", b"\xf8\x88\x80\x80\x80"]),
    st.binary(min_size=1, max_size=6).filter(lambda b: _invalid(b) and b"\n" not in b and b"\r" not in b),
)


def _invalid(data: bytes) -> bool:
    try:
        data.decode("utf-8")
        return False
    except UnicodeDecodeError:
        return True


@st.composite
def _corrupted(draw):
    """A valid file of mixed lines (comments included), one line of it made bad: the
    file's bytes, the bad line's number, and the words its error must contain."""
    seed = draw(st.integers(0, 2**32 - 1))
    text, *_ = _random_file(
        np.random.default_rng(seed), k=3, m=3, tags=("VERTEX3", "VERTEX_SE3:QUAT", "EDGE3", "EDGE_SE3:QUAT")
    )
    lines = [line.encode() for line in text.splitlines()]
    n = draw(st.integers(0, len(lines) - 1))
    comment = lines[n].startswith(b"#")
    kinds = ["utf-8"] if comment else ["utf-8", "non-ascii id", "huge id", "id syntax", "non-ascii number", "space"]
    kind = draw(st.sampled_from(kinds))
    tokens = lines[n].decode().split(" ")
    if kind == "utf-8":
        at = draw(st.integers(0, len(lines[n])))
        lines[n] = lines[n][:at] + draw(_INVALID_UTF8) + lines[n][at:]
        expected = "expected UTF-8 text, got the byte 0x"
    else:
        field = draw(st.integers(1, 2 if tokens[0].startswith("EDGE") else 1))  # an id
        if kind == "non-ascii id":
            tokens[field], expected = draw(_NON_ASCII_DIGITS), "expected ASCII characters outside comments"
        elif kind == "huge id":
            tokens[field], expected = str(draw(st.integers(2**63, 2**80))), "expected a vertex id below 2\\*\\*63"
        elif kind == "id syntax":
            tokens[field] = draw(st.sampled_from(["+3", "1_0", "3.0", "0x3", "3e0", "-0", "-7"]))
            expected = "vertex id"
        elif kind == "non-ascii number":
            field = draw(st.integers(len(tokens) - 6, len(tokens) - 1))
            tokens[field], expected = draw(_NON_ASCII_DIGITS), "expected ASCII characters outside comments"
        else:  # a no-break space, an em space, an ideographic space between two fields
            at = draw(st.integers(1, len(tokens) - 1))
            tokens[at] = draw(st.sampled_from(["\u00a0", "\u2003", "\u3000"])) + tokens[at]
            expected = "expected ASCII characters outside comments"
        lines[n] = " ".join(tokens).encode()
    return b"\n".join(lines) + b"\n", n + 1, expected


@SETTINGS
@given(case=_corrupted())
def test_a_bad_line_is_refused_with_its_number(tmp_path_factory, case):
    data, number, expected = case
    path = tmp_path_factory.mktemp("g2o") / "bad.g2o"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=rf"^g2o.read: .*bad\.g2o, line {number}: .*{expected}") as info:
        g2o.read(path)
    assert "\n" not in str(info.value)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), comment=st.text(max_size=20).filter(lambda t: "\r" not in t and "\n" not in t))
def test_a_byte_order_mark_and_unicode_comments_change_nothing(tmp_path_factory, seed, comment):
    text, ids, _, _ = _random_file(np.random.default_rng(seed), k=3, m=2)
    directory = tmp_path_factory.mktemp("g2o")
    plain, marked = directory / "plain.graph", directory / "marked.graph"
    plain.write_text(text)
    marked.write_bytes(b"\xef\xbb\xbf" + f"# {comment}\n{text}".encode())
    a, b = g2o.read(plain), g2o.read(marked)
    np.testing.assert_array_equal(b.ids, ids)
    for x, y in zip(jax.tree.leaves((a.poses, a.graph)), jax.tree.leaves((b.poses, b.graph))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
