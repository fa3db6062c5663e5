"""Reading and writing 3-D pose graphs in the g2o text format.

Two line types are understood, as g2o and GTSAM's `readG2o(path, is3D=True)` write
and read them (one record per line, whitespace-separated):

    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 … I16 I22 … I66

A vertex is a pose T = ⟨R, t⟩ (x ↦ R x + t, R the rotation of the quaternion, stored
scalar-last). An edge from vertex i to j measures T_ij ≈ T_i⁻¹ T_j and carries the
21 upper-triangular entries, row by row, of its symmetric information matrix **in
g2o's tangent order (translation, rotation)**. The library's order is (rotation,
translation), GTSAM's Pose3 order: `read` permutes the two 3×3 blocks, Ω = P Ω_g2o Pᵀ,
and `write` undoes it. This is what current GTSAM does (`dataset.cpp`, "g2o's
EDGE_SE3:QUAT stores information/precision of Pose3 in t,R order, unlike GTSAM"),
so the cost `mj.objectives.pose_graph_cost` of a file read here is GTSAM's
`graph.error(values)` for `readG2o` of the same file. (g2o itself measures the
rotation error by the quaternion's vector part, about half the rotation vector; as
GTSAM, this reader keeps the numbers and uses them with the logarithm.)

**Decisions on input.** Anything unexpected raises a `ValueError` naming the file,
the line number and what was expected, before anything is returned (nothing is
loaded partially):

- a line with the wrong number of fields, a field that is not a number (or not an
    integer id), or a number that is not finite;
- a vertex id defined twice, or an edge naming a vertex no line defines (vertices may
    come after the edges that use them), or an edge from a vertex to itself;
- a zero quaternion; other quaternions are normalised (files print them rounded),
    except that one already of unit norm within 8 eps is kept as written, so that
    `write` then `read` returns the very numbers written;
- an information matrix that is not positive definite (its Cholesky factorisation
    fails): a zero or singular information has no Gaussian meaning;
- a file with no vertex;
- any other tag (`FIX`, `VERTEX_SE2`, …), unless `unknown="skip"`, which skips those
    lines and warns once with the count of each skipped tag.

Blank lines and lines starting with `#` are ignored. Vertex ids are any non-negative
integers, in any order, not necessarily contiguous: they are mapped to 0..K−1 in
the order of their lines, and kept in `G2OFile.ids` for `write`.
"""

import os
import tempfile
import warnings
from collections import Counter
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._coupled import PoseGraph
from ._misc import floating
from ._se3 import SE3
from ._so3 import SO3

__all__ = ["G2OFile", "read", "write"]

_VERTEX = "VERTEX_SE3:QUAT"
_EDGE = "EDGE_SE3:QUAT"
_VERTEX_FIELDS = 9  # tag, id, 7 numbers
_EDGE_FIELDS = 31  # tag, two ids, 7 numbers, 21 information entries
_POSE_NAMES = "x y z qx qy qz qw".split()
_EDGE_NAMES = _POSE_NAMES + [f"information entry {k + 1}" for k in range(21)]
_UPPER = np.triu_indices(6)
# (t, R) ↔ (R, t): the permutation is its own inverse.
_SWAP = np.array([3, 4, 5, 0, 1, 2])


class G2OFile(eqx.Module):
    """The contents of a g2o file, from `read`.

    - `poses`: an `SE3` of batch shape (K,), the vertices' poses (the file's initial
        estimate), in the order of the vertex lines.
    - `graph`: the edges as a `mj.objectives.PoseGraph` over vertex indices 0..K−1,
        information in (rotation, translation) order.
    - `ids`: the file's vertex ids, a NumPy int64 array of shape (K,): vertex k is
        `ids[k]` in the file.

    ```python
    >>> data = mj.g2o.read("sphere.g2o")
    >>> sol = mj.minimise(mj.objectives.pose_graph_cost, data.poses, data.graph)
    >>> mj.g2o.write("solved.g2o", sol.value, data.graph, ids=data.ids)
    ```
    """

    poses: SE3
    graph: PoseGraph
    ids: np.ndarray


class _Error(Exception):
    def __init__(self, line: int, message: str):
        self.line, self.message = line, message


def _id(token: str, line: int, what: str) -> int:
    try:
        value = int(token)
    except ValueError:
        raise _Error(line, f"expected an integer vertex id for {what}, got {token!r}") from None
    if value < 0:
        raise _Error(line, f"expected a non-negative vertex id for {what}, got {value}")
    return value


def _fields(tokens: list[str], expected: int, tag: str, layout: str, line: int) -> None:
    if len(tokens) != expected:
        raise _Error(line, f"expected {expected} fields for {tag} ({layout}), got {len(tokens)}")


def _numbers(rows: list[list[str]], lines: list[int], names: Sequence[str]) -> np.ndarray:
    """The rows of number fields as a float64 array (n, len(names)), converted in bulk;
    the first field that is not a finite number is named with its line."""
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


def _parse(path: str, unknown: str):
    vertex_ids: dict[int, int] = {}  # id -> line
    vertex_lines, vertex_rows = [], []
    edge_lines, edge_ids, edge_rows = [], [], []
    skipped: Counter = Counter()
    with open(path, encoding="utf-8") as file:
        for number, text in enumerate(file, start=1):
            tokens = text.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            tag = tokens[0]
            if tag == _VERTEX:
                _fields(tokens, _VERTEX_FIELDS, tag, "id x y z qx qy qz qw", number)
                vertex = _id(tokens[1], number, "the vertex")
                if vertex in vertex_ids:
                    raise _Error(number, f"vertex id {vertex} is defined twice (first on line {vertex_ids[vertex]})")
                vertex_ids[vertex] = number
                vertex_lines.append(number)
                vertex_rows.append(tokens[2:])
            elif tag == _EDGE:
                _fields(tokens, _EDGE_FIELDS, tag, "i j x y z qx qy qz qw and 21 information entries", number)
                a = _id(tokens[1], number, "the edge's first vertex")
                b = _id(tokens[2], number, "the edge's second vertex")
                if a == b:
                    raise _Error(number, f"expected an edge between two vertices, got vertex {a} to itself")
                edge_lines.append(number)
                edge_ids.append((a, b))
                edge_rows.append(tokens[3:])
            elif unknown == "skip":
                skipped[tag] += 1
            else:
                raise _Error(
                    number,
                    f"expected a {_VERTEX} or {_EDGE} line, got tag {tag!r} "
                    "(pass unknown='skip' to skip lines with other tags)",
                )
    vertices = _numbers(vertex_rows, vertex_lines, _POSE_NAMES)
    edges = _numbers(edge_rows, edge_lines, _EDGE_NAMES)
    vertex_wxyz = _quaternions(vertices[:, 3:], vertex_lines)
    edge_wxyz = _quaternions(edges[:, 3:7], edge_lines)
    return (
        (list(vertex_ids), vertices[:, :3], vertex_wxyz),
        (edge_lines, edge_ids, edges[:, :3], edge_wxyz, edges[:, 7:]),
        skipped,
    )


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
    """Read a 3-D pose graph from a g2o file (see the module for the format and the
    decisions on malformed input).

    **Arguments:**

    - `path`: the file.
    - `dtype`: the floating dtype of the arrays; default JAX's (float32 unless x64 is
        enabled). The file is parsed in float64 either way.
    - `unknown`: `"error"` (default) refuses a line with any tag other than
        `VERTEX_SE3:QUAT` and `EDGE_SE3:QUAT`; `"skip"` skips such lines (`FIX`, 2-D
        types, …) and warns with their counts.

    **Returns:** a `G2OFile` (poses, graph, ids).

    **Raises:** `ValueError` naming the file, the line and what was expected.
    """
    if unknown not in ("error", "skip"):
        raise ValueError(f"g2o.read: unknown must be 'error' or 'skip'; got {unknown!r}.")
    path = os.fspath(path)
    try:
        (ids, translation, wxyz), (lines, pairs, t_edge, q_edge, upper), skipped = _parse(path, unknown)
        if not ids:
            raise _Error(0, f"expected at least one {_VERTEX} line, found none")
        index = {vertex: k for k, vertex in enumerate(ids)}
        for number, pair in zip(lines, pairs):
            for vertex in pair:
                if vertex not in index:
                    raise _Error(number, f"expected a vertex id defined by a {_VERTEX} line, got {vertex}")
        m = len(lines)
        information = np.zeros((m, 6, 6))
        information[:, _UPPER[0], _UPPER[1]] = upper
        information[:, _UPPER[1], _UPPER[0]] = upper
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
    poses = SE3(SO3(jnp.asarray(wxyz, dtype)), jnp.asarray(translation, dtype))
    i = np.array([index[a] for a, _ in pairs], dtype=np.int32).reshape(m)
    j = np.array([index[b] for _, b in pairs], dtype=np.int32).reshape(m)
    information = information[:, _SWAP][:, :, _SWAP]
    measurements = SE3(SO3(jnp.asarray(q_edge, dtype)), jnp.asarray(t_edge, dtype))
    graph = PoseGraph(jnp.asarray(i), jnp.asarray(j), measurements, jnp.asarray(information, dtype), num_nodes=len(ids))
    ids = np.array(ids, dtype=np.int64)
    return G2OFile(poses=poses, graph=graph, ids=ids)


def _format(rows: np.ndarray) -> list[str]:
    """Each row's numbers, shortest round-trip repr, space-separated."""
    return [" ".join(map(repr, row)) for row in rows.tolist()]


def _mode(path: str) -> int:
    """The permissions the file should get: those of the file it replaces, else the
    default of a new file under the process's umask (mkstemp's are 0600)."""
    try:
        return os.stat(path).st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def write(path: str | os.PathLike, poses: SE3, graph: PoseGraph, *, ids=None) -> None:
    """Write poses and a pose graph as a g2o file, atomically.

    Every number is written as the shortest decimal that reads back as the same
    float64 (Python's `repr`), so `read` of the file returns the same arrays (in
    float64; a float32 input is written exactly too). The information is written in
    g2o's (translation, rotation) order, the upper triangle of P Ω Pᵀ (Ω is taken to
    be symmetric, as `PoseGraph` checks). The file is written to a temporary file in the
    same directory and moved over `path` (`os.replace`): a reader never sees half a
    file, and an error leaves any earlier file untouched.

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
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    descriptor, temporary = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=".g2o")
    try:
        os.chmod(temporary, _mode(path))
        with os.fdopen(descriptor, "w", encoding="utf-8") as file:
            file.write("\n".join(lines) + "\n")
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
