"""The g2o and TORO/iSAM reader and the g2o writer of `manifold_jax.g2o` (whose docstring
states the formats and every decision on input)."""

import os
import warnings
from collections import Counter
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._manifolds._se3 import SE3
from .._manifolds._so3 import SO3
from .._numerics import floating
from .._problems._coupled import PoseGraph
from ._files import AtomicFile

_VERTEX, _EDGE = "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"
_VERTEX3, _EDGE3 = "VERTEX3", "EDGE3"
_QUATERNION = "x y z qx qy qz qw".split()
_EULER = "x y z roll pitch yaw".split()
_INFORMATION = [f"information entry {k + 1}" for k in range(21)]
_LARGEST_ID = 2**63 - 1  # ids are kept as int64
_UPPER = np.triu_indices(6)
# (t, R) ↔ (R, t): the permutation is its own inverse.
_SWAP = np.array([3, 4, 5, 0, 1, 2])


class _Tag(NamedTuple):
    vertices: int  # how many vertex ids follow the tag: 1 for a vertex, 2 for an edge
    names: Sequence[str]  # the number fields after the ids
    euler: bool  # roll pitch yaw (TORO) rather than a quaternion
    layout: str


_TAGS = {
    _VERTEX: _Tag(1, _QUATERNION, False, "id x y z qx qy qz qw"),
    _VERTEX3: _Tag(1, _EULER, True, "id x y z roll pitch yaw"),
    _EDGE: _Tag(2, _QUATERNION + _INFORMATION, False, "i j x y z qx qy qz qw and 21 information entries"),
    _EDGE3: _Tag(2, _EULER + _INFORMATION, True, "i j x y z roll pitch yaw and 21 information entries"),
}
_VERTEX_TAGS = f"{_VERTEX} or {_VERTEX3}"
_ALL_TAGS = f"{_VERTEX}, {_EDGE}, {_VERTEX3} or {_EDGE3}"


class G2OFile(eqx.Module):
    """The contents of a g2o file, from `read`.

    - `poses`: an `SE3` of batch shape (K,), the vertices' poses (the file's initial
        estimate), in the order of the vertex lines.
    - `graph`: the edges as a `mj.objectives.PoseGraph` over vertex indices 0..K−1,
        information in (rotation, translation) order.
    - `ids`: the file's vertex ids, a NumPy int64 array of shape (K,): vertex k is
        `ids[k]` in the file.

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    K = 8                                           # a chain of K poses and loop closures
    truth = mj.SE3.random(jax.random.key(0), (K,))
    i = jnp.concatenate([jnp.arange(K - 1), jnp.arange(K - 3)])
    j = jnp.concatenate([jnp.arange(1, K), jnp.arange(3, K)])
    relative = jax.tree.map(lambda x: x[i], truth).inverse() @ jax.tree.map(lambda x: x[j], truth)
    mj.g2o.write("sphere.g2o", truth, mj.objectives.PoseGraph(i, j, relative, num_nodes=K))

    data = mj.g2o.read("sphere.g2o")
    sol = mj.minimise(mj.objectives.pose_graph_cost, data.poses, data.graph)
    mj.g2o.write("solved.g2o", sol.value, data.graph, ids=data.ids)
    ```
    """

    poses: SE3
    graph: PoseGraph
    ids: np.ndarray


class _Error(Exception):
    def __init__(self, line: int, message: str):
        self.line, self.message = line, message


def _id(token: str, line: int, what: str) -> int:
    """An ASCII decimal integer in 0..2⁶³−1 (`int` alone would take '٣', '+3', '1_0')."""
    negative = token.startswith("-")
    digits = token[1:] if negative else token
    if not (digits.isascii() and digits.isdigit()):
        raise _Error(line, f"expected an integer vertex id for {what}, got {token!r}")
    if negative:
        raise _Error(line, f"expected a non-negative vertex id for {what}, got {token}")
    value = int(token)
    if value > _LARGEST_ID:
        raise _Error(line, f"expected a vertex id below 2**63 for {what}, got {token}")
    return value


def _text(text: str, line: int, comment: bool) -> None:
    """Refuse a line that is not UTF-8 (its undecodable bytes arrive as surrogate
    escapes), or, outside comments, not ASCII."""
    for column, char in enumerate(text, start=1):
        if "\udc80" <= char <= "\udcff":
            raise _Error(line, f"expected UTF-8 text, got the byte 0x{ord(char) - 0xDC00:02x} at column {column}")
    if not comment:
        column, char = next((c, char) for c, char in enumerate(text, start=1) if not char.isascii())
        raise _Error(line, f"expected ASCII characters outside comments, got {char!r} at column {column}")


def _numbers(rows: list[list[str]], lines: list[int], names: Sequence[str]) -> np.ndarray:
    """The rows of number fields as a float64 array (n, len(names)), converted in bulk;
    the first field that is not a finite number is named with its line. (NumPy, as
    Python, would read '1_0' as 10: `_parse` refuses underscores first.)"""
    try:
        values = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    except ValueError:
        for row, line in zip(rows, lines):
            for token, name in zip(row, names):
                try:
                    float(token)
                except ValueError:
                    raise _Error(line, f"expected a number for {name}, got {token!r}") from None
        raise
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise _Error(lines[r], f"expected a finite number for {names[c]}, got {rows[r][c]!r}")
    return values


def _quaternions(xyzw: np.ndarray, lines: list[int]) -> np.ndarray:
    """wxyz from the file's qx qy qz qw, normalised unless already unit within 8 eps."""
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    norm = np.sqrt(np.sum(q**2, axis=1, keepdims=True))
    if (norm == 0).any():
        raise _Error(lines[int(np.flatnonzero(norm[:, 0] == 0)[0])], "expected a nonzero quaternion qx qy qz qw")
    unit = np.abs(norm - 1) <= 8 * np.finfo(np.float64).eps
    return np.where(unit, q, q / norm)


def _from_euler(roll_pitch_yaw: np.ndarray) -> np.ndarray:
    """wxyz of R = Rz(yaw) Ry(pitch) Rx(roll), GTSAM's `Rot3::Ypr(yaw, pitch, roll)`
    for TORO's `roll pitch yaw`: the product of the three half-angle quaternions."""
    half = roll_pitch_yaw / 2
    (cr, cp, cy), (sr, sp, sy) = np.cos(half).T, np.sin(half).T
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class _Lines:
    """The lines of one tag: their numbers, vertex ids, number fields, and positions
    among the vertices (or edges) of the file."""

    def __init__(self):
        self.lines, self.ids, self.rows, self.positions = [], [], [], []

    def poses(self, tag: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The translations (n, 3), rotations wxyz (n, 4) and the remaining numbers."""
        spec = _TAGS[tag]
        values = _numbers(self.rows, self.lines, spec.names).reshape(-1, len(spec.names))
        if spec.euler:
            return values[:, :3], _from_euler(values[:, 3:6]), values[:, 6:]
        return values[:, :3], _quaternions(values[:, 3:7], self.lines), values[:, 7:]


def _symmetric(upper: np.ndarray) -> np.ndarray:
    """The symmetric 6×6 matrices of 21 upper-triangular entries, row by row."""
    matrices = np.zeros((len(upper), 6, 6))
    matrices[:, _UPPER[0], _UPPER[1]] = upper
    matrices[:, _UPPER[1], _UPPER[0]] = upper
    return matrices


def _parse(path: str, unknown: str):
    by_tag = {tag: _Lines() for tag in _TAGS}
    vertex_lines: dict[int, int] = {}  # id -> line
    edge_count = 0
    skipped: Counter = Counter()
    # utf-8-sig: a leading byte-order mark is not part of the first tag.
    with open(path, encoding="utf-8-sig", errors="surrogateescape") as file:
        for number, text in enumerate(file, start=1):
            tokens = text.split()
            comment = not tokens or tokens[0].startswith("#")
            if not text.isascii():
                _text(text, number, comment)
            if comment:
                continue
            tag = tokens[0]
            spec = _TAGS.get(tag)
            if spec is None:
                if unknown == "skip":
                    skipped[tag] += 1
                    continue
                raise _Error(
                    number,
                    f"expected a {_ALL_TAGS} line, got tag {tag!r} (pass unknown='skip' to skip lines with other tags)",
                )
            expected = 1 + spec.vertices + len(spec.names)
            if len(tokens) != expected:
                raise _Error(number, f"expected {expected} fields for {tag} ({spec.layout}), got {len(tokens)}")
            if text.count("_") != tag.count("_"):
                k, token = next((k, token) for k, token in enumerate(tokens[1:]) if "_" in token)
                if k >= spec.vertices:  # an id's own check names it below
                    raise _Error(number, f"expected a number for {spec.names[k - spec.vertices]}, got {token!r}")
            lines = by_tag[tag]
            if spec.vertices == 1:
                vertex = _id(tokens[1], number, "the vertex")
                if vertex in vertex_lines:
                    raise _Error(number, f"vertex id {vertex} is defined twice (first on line {vertex_lines[vertex]})")
                lines.positions.append(len(vertex_lines))
                vertex_lines[vertex] = number
                lines.ids.append(vertex)
            else:
                a = _id(tokens[1], number, "the edge's first vertex")
                b = _id(tokens[2], number, "the edge's second vertex")
                if a == b:
                    raise _Error(number, f"expected an edge between two vertices, got vertex {a} to itself")
                lines.positions.append(edge_count)
                edge_count += 1
                lines.ids.append((a, b))
            lines.lines.append(number)
            lines.rows.append(tokens[1 + spec.vertices :])

    k = len(vertex_lines)
    vertex_t, vertex_q = np.zeros((k, 3)), np.tile([1.0, 0, 0, 0], (k, 1))
    edge_lines, pairs = np.zeros(edge_count, int), [(0, 0)] * edge_count
    edge_t, edge_q, information = np.zeros((edge_count, 3)), np.zeros((edge_count, 4)), np.zeros((edge_count, 6, 6))
    for tag, spec in _TAGS.items():
        lines = by_tag[tag]
        if not lines.lines:
            continue
        where = np.array(lines.positions)
        t, q, rest = lines.poses(tag)
        if spec.vertices == 1:
            vertex_t[where], vertex_q[where] = t, q
            continue
        edge_t[where], edge_q[where], edge_lines[where] = t, q, lines.lines
        for position, pair in zip(lines.positions, lines.ids):
            pairs[position] = pair
        matrices = _symmetric(rest)
        # g2o's EDGE_SE3:QUAT is in (t, R) order; GTSAM reads TORO's EDGE3 as it stands.
        information[where] = matrices if spec.euler else matrices[:, _SWAP][:, :, _SWAP]
    ids = list(vertex_lines)
    if not ids:
        # A file of edges only (TORO's sphere2500.txt) has no initial estimate.
        ids = sorted({vertex for pair in pairs for vertex in pair})
        vertex_t, vertex_q = np.zeros((len(ids), 3)), np.tile([1.0, 0, 0, 0], (len(ids), 1))
    return (ids, vertex_t, vertex_q), (edge_lines.tolist(), pairs, edge_t, edge_q, information), skipped


def _positive_definite(matrices: np.ndarray) -> np.ndarray:
    """Whether each symmetric matrix has a Cholesky factorisation (batched; one at a
    time only where the batch fails)."""
    try:
        np.linalg.cholesky(matrices)
        return np.ones(len(matrices), bool)
    except np.linalg.LinAlgError:
        pass
    good = np.ones(len(matrices), bool)
    for k, matrix in enumerate(matrices):
        try:
            np.linalg.cholesky(matrix)
        except np.linalg.LinAlgError:
            good[k] = False
    return good


def read(path: str | os.PathLike, *, dtype=None, unknown: str = "error") -> G2OFile:
    """Read a 3-D pose graph from a g2o or TORO file (see the module for the formats
    and the decisions on malformed input).

    **Arguments:**

    - `path`: the file.
    - `dtype`: the floating dtype of the arrays; default JAX's (float32 unless x64 is
        enabled). The file is parsed in float64 either way.
    - `unknown`: `"error"` (default) refuses a line with any tag other than
        `VERTEX_SE3:QUAT`, `EDGE_SE3:QUAT`, `VERTEX3` and `EDGE3`; `"skip"` skips such
        lines (`FIX`, 2-D types, …) and warns with their counts.

    **Returns:** a `G2OFile` (poses, graph, ids).

    **Raises:** `ValueError` naming the file, the line and what was expected.
    """
    if unknown not in ("error", "skip"):
        raise ValueError(f"g2o.read: unknown must be 'error' or 'skip'; got {unknown!r}.")
    path = os.fspath(path)
    try:
        (ids, translation, wxyz), (lines, pairs, t_edge, q_edge, information), skipped = _parse(path, unknown)
        if not ids:
            raise _Error(0, f"expected at least one {_ALL_TAGS} line, found none")
        index = {vertex: k for k, vertex in enumerate(ids)}
        for number, pair in zip(lines, pairs):
            for vertex in pair:
                if vertex not in index:
                    raise _Error(number, f"expected a vertex id defined by a {_VERTEX_TAGS} line, got {vertex}")
        good = _positive_definite(information)
        if not good.all():
            raise _Error(lines[int(np.flatnonzero(~good)[0])], "expected a positive-definite information matrix")
    except _Error as error:
        where = f"line {error.line}" if error.line else "the file"
        raise ValueError(f"g2o.read: {path}, {where}: {error.message}.") from None
    if skipped:
        summary = ", ".join(f"{count} {tag}" for tag, count in skipped.items())
        warnings.warn(f"g2o.read: {path}: skipped lines with unsupported tags: {summary}.", stacklevel=2)
    dtype = floating(0.0, dtype).dtype
    m = len(lines)
    poses = SE3(SO3(jnp.asarray(wxyz, dtype)), jnp.asarray(translation, dtype))
    i = np.array([index[a] for a, _ in pairs], dtype=np.int32).reshape(m)
    j = np.array([index[b] for _, b in pairs], dtype=np.int32).reshape(m)
    measurements = SE3(SO3(jnp.asarray(q_edge, dtype)), jnp.asarray(t_edge, dtype))
    graph = PoseGraph(jnp.asarray(i), jnp.asarray(j), measurements, jnp.asarray(information, dtype), num_nodes=len(ids))
    return G2OFile(poses=poses, graph=graph, ids=np.array(ids, dtype=np.int64))


def _format(rows: np.ndarray) -> list[str]:
    """Each row's numbers, shortest round-trip repr, space-separated."""
    return [" ".join(map(repr, row)) for row in rows.tolist()]


def write(path: str | os.PathLike, poses: SE3, graph: PoseGraph, *, ids=None) -> None:
    """Write poses and a pose graph as a g2o file, atomically.

    Every number is written as the shortest decimal that reads back as the same
    float64 (Python's `repr`), so `read` of the file returns the same arrays (in
    float64; a float32 input is written exactly too). The information is written in
    g2o's (translation, rotation) order, the upper triangle of P Ω Pᵀ (Ω is taken to
    be symmetric, as `PoseGraph` checks). The file is written to a temporary file in the
    same directory and moved over `path` (`os.replace`): a reader never sees half a
    file, and an error leaves any earlier file untouched. A `path` that exists and is
    not a regular file (a directory, a device, a FIFO) is refused with a `ValueError`;
    a symbolic link is followed, and the file it names replaced.

    **Arguments:**

    - `path`: the file to write.
    - `poses`: an `SE3` of batch shape (K,), K = `graph.num_nodes`.
    - `graph`: a `PoseGraph`.
    - `ids`: the vertex ids to write, shape (K,), distinct non-negative integers
        (`G2OFile.ids`); default 0..K−1.
    """
    if not isinstance(poses, SE3) or not isinstance(graph, PoseGraph):
        raise TypeError("g2o.write needs an mj.SE3 of poses and a PoseGraph.")
    k = graph.num_nodes
    if poses.batch_shape != (k,):
        raise ValueError(f"g2o.write: poses have batch shape {poses.batch_shape}; the graph has {k} vertices.")
    ids = np.arange(k, dtype=np.int64) if ids is None else np.asarray(ids)
    if ids.shape != (k,) or not np.issubdtype(ids.dtype, np.integer) or (ids < 0).any():
        raise ValueError(f"g2o.write: ids must be {k} non-negative integers; got {ids.dtype}{ids.shape}.")
    if len(np.unique(ids)) != k:
        raise ValueError("g2o.write: ids must be distinct.")
    as64 = lambda x: np.asarray(x, dtype=np.float64)
    wxyz = as64(poses.rotation.wxyz)
    vertex_rows = np.concatenate([as64(poses.translation), wxyz[:, 1:], wxyz[:, :1]], axis=1)
    q = as64(graph.measurements.rotation.wxyz)
    info = as64(graph.information)[:, _SWAP][:, :, _SWAP]
    edge_rows = np.concatenate(
        [as64(graph.measurements.translation), q[:, 1:], q[:, :1], info[:, _UPPER[0], _UPPER[1]]], axis=1
    )
    i, j = ids[np.asarray(graph.i)], ids[np.asarray(graph.j)]
    lines = [f"{_VERTEX} {v} {row}" for v, row in zip(ids.tolist(), _format(vertex_rows))]
    lines += [f"{_EDGE} {a} {b} {row}" for a, b, row in zip(i.tolist(), j.tolist(), _format(edge_rows))]
    text = ("\n".join(lines) + "\n").encode("utf-8")
    try:
        with AtomicFile(path, suffix=".g2o") as output:
            output.commit(lambda file: file.write(text))
    except ValueError as error:
        raise ValueError(f"g2o.write: {error}.") from None
