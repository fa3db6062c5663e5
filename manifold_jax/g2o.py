"""Reading and writing 3-D pose graphs in the g2o text format, and reading TORO's.

Four line types are understood, as g2o, TORO/iSAM and GTSAM's
`readG2o(path, is3D=True)` write and read them (one record per line,
whitespace-separated):

    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 … I16 I22 … I66
    VERTEX3 id x y z roll pitch yaw
    EDGE3 i j x y z roll pitch yaw I11 I12 … I16 I22 … I66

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

**TORO/iSAM lines** (`VERTEX3`, `EDGE3`: the 3-D benchmarks such as `sphere2500.txt`
shipped in GTSAM's `Data/`) are read exactly as GTSAM's `readG2o` reads them, so that
the costs agree: the rotation is R = Rz(yaw) Ry(pitch) Rx(roll) (GTSAM's
`Rot3::Ypr(yaw, pitch, roll)`), and the 21 information entries are taken in GTSAM's
own (rotation, translation) order, unpermuted. The formats may be mixed in one file;
`write` writes the g2o types. A file of edges only (as `sphere2500.txt`) carries no
initial estimate: its vertices are the ids its edges name, in increasing order, all
at the identity pose; start from `mj.objectives.pose_graph_initialisation(graph)`.

**Decisions on input.** Anything unexpected raises a `ValueError` naming the file,
the line number and what was expected, before anything is returned (nothing is
loaded partially):

- text that is not UTF-8 (the offending byte and its column are named), or, outside
    comments, a character that is not ASCII (non-ASCII digits such as '٣' or
    non-ASCII spaces); a byte-order mark at the start of the file is skipped;
- a line with the wrong number of fields, a field that is not a number (decimal, as
    C's `strtod` reads it: Python's digit-group underscores, '1_0', are refused), an id
    that is not ASCII decimal digits or not below 2⁶³ (ids are kept as int64), or a
    number that is not finite;
- a vertex id defined twice, or an edge naming a vertex no line defines (vertices may
    come after the edges that use them), or an edge from a vertex to itself;
- a zero quaternion; other quaternions are normalised (files print them rounded),
    except that one already of unit norm within 8 eps is kept as written, so that
    `write` then `read` returns the very numbers written;
- an information matrix that is not positive definite (its Cholesky factorisation
    fails): a zero or singular information has no Gaussian meaning;
- a file with neither vertices nor edges;
- any other tag (`FIX`, `VERTEX_SE2`, …), unless `unknown="skip"`, which skips those
    lines and warns once with the count of each skipped tag.

Blank lines and lines starting with `#` are ignored. Vertex ids are any non-negative
integers, in any order, not necessarily contiguous: they are mapped to 0..K−1 in
the order of their lines, and kept in `G2OFile.ids` for `write`.
"""

from ._io._g2o import G2OFile as G2OFile, read as read, write as write

__all__ = ["G2OFile", "read", "write"]
