"""The command line: `python -m manifold_jax` (or `manifold-jax`).

- `fit-rotations IN.npz -o OUT.npz`: Wahba fits from a file of vector pairs.
- `demo`: synthetic fits, checked against the closed-form SVD solution.

Both solve with `mj.batch_minimise` on `objectives.wahba_cost`, from the identity.

**float64.** The library never changes `jax_enable_x64`, but this is an application:
with `--dtype float64` (the default) it turns JAX's 64-bit mode on for its own
process, at start-up, before any JAX computation.
"""

import argparse
import sys
import time
import zipfile
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._batch import batch_minimise
from ._so3 import SO3
from .objectives import WahbaData, wahba_cost, wahba_data


_PROGRAM = "manifold-jax"


class _InputError(Exception):
    """A problem with the user's input: reported in one line, without a traceback."""


# -- solving ----------------------------------------------------------------------------


def _result_names(codes: np.ndarray) -> np.ndarray:
    """`optimistix.RESULTS` codes as their names ("successful", "nonfinite", ...)."""
    # equinox's Enumeration keeps its names only in this registry.
    names = {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}
    return np.array([names[int(c)] for c in codes], dtype=str) if codes.size else np.array([], dtype=str)


def _padding_problem(rows: int) -> WahbaData:
    """Harmless problems to fill a short last chunk: three axes mapped onto themselves,
    solved at the identity (the start) in one step, so they never lengthen the loop."""
    eye = np.broadcast_to(np.eye(3), (rows, 3, 3))
    return WahbaData(u=eye, v=eye, offset=np.zeros(rows))


class _Progress:
    """A bar over chunks on stderr: redrawn in place on a terminal, else a line at every
    tenth of the work. Silent for a single chunk."""

    def __init__(self, num_chunks: int, num_fits: int, enabled: bool = True):
        self.num_chunks, self.num_fits = num_chunks, num_fits
        self.enabled = enabled and num_chunks > 1
        self.tty = sys.stderr.isatty()
        self.last_tenth = -1

    def update(self, chunks_done: int, fits_done: int, seconds: float) -> None:
        if not self.enabled:
            return
        tenth = 10 * chunks_done // self.num_chunks
        if not self.tty and tenth == self.last_tenth:
            return
        self.last_tenth = tenth
        width = 30
        filled = width * chunks_done // self.num_chunks
        text = (
            f"[{'#' * filled}{'-' * (width - filled)}] {chunks_done}/{self.num_chunks} chunks, "
            f"{fits_done}/{self.num_fits} fits, {seconds:.1f} s"
        )
        print("\r" + text if self.tty else text, end="" if self.tty else "\n", file=sys.stderr, flush=True)
        if self.tty and chunks_done == self.num_chunks:
            print(file=sys.stderr)


def _solve_wahba(
    data: WahbaData, dtype, *, max_steps: int, chunk_size: int, progress: bool = True, repeats: int = 1
) -> dict:
    """Fit every problem of `data` (NumPy, float64, batch axis first) from the identity.

    The rows go to the devices a chunk at a time (a host loop, so that the file need
    not fit on the device, and progress can be shown); every chunk has the same shape,
    the last one padded, so there is one compilation, timed on its own. With
    `repeats` > 1 the whole solve is run that many times, and the fastest is timed.

    **Returns:** a dict of `wxyz` (w ≥ 0), `matrix`, `status` (names), `num_steps`,
    and the timings `compile_seconds`, `solve_seconds`.
    """
    num_fits = len(data.offset)
    chunk = max(1, min(chunk_size, num_fits))
    num_chunks = -(-num_fits // chunk)

    def solve(chunk_data):
        y0 = SO3.identity((chunk,), dtype=dtype)
        sol = batch_minimise(wahba_cost, y0, chunk_data, max_steps=max_steps)
        wxyz = sol.value.wxyz
        wxyz = jnp.where(wxyz[:, :1] < 0, -wxyz, wxyz)  # q and −q: report w ≥ 0
        return wxyz, SO3(wxyz).as_matrix(), sol.stats["num_steps"], sol.result._value

    as_device = lambda d: jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype), d)
    shapes = jax.eval_shape(as_device, jax.tree.map(lambda x: x[:chunk], data))
    start = time.perf_counter()
    compiled = jax.jit(solve).lower(shapes).compile()
    compile_seconds = time.perf_counter() - start

    fastest = np.inf
    for _ in range(repeats):
        bar = _Progress(num_chunks, num_fits, enabled=progress)
        outputs = []
        start = time.perf_counter()
        for index in range(num_chunks):
            rows = slice(index * chunk, min((index + 1) * chunk, num_fits))
            piece = jax.tree.map(lambda x: x[rows], data)
            short = chunk - len(piece.offset)
            if short:
                piece = jax.tree.map(lambda a, b: np.concatenate([a, b]), piece, _padding_problem(short))
            solved = jax.device_get(compiled(as_device(piece)))
            outputs.append([x[: chunk - short] for x in solved])
            bar.update(index + 1, rows.stop, time.perf_counter() - start)
        fastest = min(fastest, time.perf_counter() - start)
        progress = False  # one progress bar is enough

    wxyz, matrix, num_steps, codes = (np.concatenate(x) for x in zip(*outputs))
    return dict(
        wxyz=wxyz,
        matrix=matrix,
        num_steps=num_steps,
        status=_result_names(codes),
        compile_seconds=compile_seconds,
        solve_seconds=fastest,
    )


def _status_summary(status: np.ndarray, rows: bool) -> str:
    counts = Counter(status.tolist())
    parts = []
    for name, count in sorted(counts.items(), key=lambda item: (item[0] != "successful", item[0])):
        text = f"{count} {name}"
        if rows and name != "successful":
            where = np.flatnonzero(status == name)
            shown = ", ".join(map(str, where[:10])) + (", ..." if len(where) > 10 else "")
            text += f" (row{'s' if len(where) > 1 else ''} {shown})"
        parts.append(text)
    return ", ".join(parts) if parts else "none"


# -- fit-rotations ------------------------------------------------------------------------


def _as_real(name: str, array: np.ndarray) -> np.ndarray:
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise _InputError(f"array '{name}' has dtype {array.dtype}; expected real numbers")
    return array.astype(np.float64)


def _load_problems(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """u, v (N, n, 3) and the optional weights (N, n) from an .npz file, as float64,
    or an `_InputError` that names what is wrong."""
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise _InputError(f"cannot read {path}: no such file") from None
    except OSError as error:
        raise _InputError(f"cannot read {path}: {error.strerror or error}") from None
    except (ValueError, EOFError, zipfile.BadZipFile):
        # numpy's own message here guesses at pickles; the honest one is shorter.
        raise _InputError(f"cannot read {path}: not an .npz archive, or a corrupt one") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise _InputError(f"{path} holds a single array; expected an .npz archive with arrays 'u' and 'v'")
    with archive:
        present = list(archive.files)
        arrays = {}
        for name in ("u", "v", "weights"):
            if name not in present:
                if name == "weights":
                    continue
                raise _InputError(f"{path} has no array '{name}' (it holds: {', '.join(present) or 'nothing'})")
            try:
                arrays[name] = archive[name]
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
                raise _InputError(f"cannot read array '{name}' of {path} ({error})") from None
    u, v = _as_real("u", arrays["u"]), _as_real("v", arrays["v"])
    if u.ndim != 3 or u.shape[2] != 3 or u.shape[1] == 0:
        raise _InputError(f"array 'u' has shape {u.shape}; expected (N, n, 3) with n ≥ 1")
    if v.shape != u.shape:
        raise _InputError(f"array 'v' has shape {v.shape}; expected the shape of 'u', {u.shape}")
    weights = None
    if "weights" in arrays:
        weights = _as_real("weights", arrays["weights"])
        if weights.shape != u.shape[:2]:
            raise _InputError(f"array 'weights' has shape {weights.shape}; expected (N, n) = {u.shape[:2]}")
        negative = np.flatnonzero(np.any(weights < 0, axis=1))
        if negative.size:
            raise _InputError(
                f"array 'weights' has negative entries (first in row {negative[0]}); weights must be ≥ 0"
            )
    return u, v, weights


def _fit_rotations(options) -> int:
    start = time.perf_counter()
    u, v, weights = _load_problems(options.input)
    num_fits = len(u)
    dtype = jnp.dtype(options.dtype)
    if num_fits:
        # NaN or inf rows stay NaN here and come back as "nonfinite" from the solver.
        with np.errstate(invalid="ignore", over="ignore"):
            data = wahba_data(u, v, weights)
        solved = _solve_wahba(data, dtype, max_steps=options.max_steps, chunk_size=options.chunk_size)
        failed = solved["status"] == "nonfinite"
        matrix = solved["matrix"].astype(np.float64)
        residual = u - np.einsum("nij,nkj->nki", matrix, v)
        with np.errstate(invalid="ignore", over="ignore"):
            cost = np.sum((residual**2).sum(-1) * (1 if weights is None else weights), axis=1)
        wxyz = np.where(failed[:, None], np.nan, solved["wxyz"])
        matrix = np.where(failed[:, None, None], np.nan, solved["matrix"])
        cost = np.where(failed, np.nan, cost)
        status, num_steps = solved["status"], solved["num_steps"]
    else:
        solved = dict(compile_seconds=0.0, solve_seconds=0.0)
        wxyz, matrix, cost = np.zeros((0, 4), dtype), np.zeros((0, 3, 3), dtype), np.zeros((0,))
        status, num_steps = np.array([], dtype=str), np.zeros((0,), int)
    try:
        with open(options.output, "wb") as file:
            np.savez(file, wxyz=wxyz, matrix=matrix, cost=cost, status=status, num_steps=num_steps)
    except OSError as error:
        raise _InputError(f"cannot write {options.output} ({error.strerror or error})") from None

    seconds = time.perf_counter() - start
    per_fit = 1e6 * solved["solve_seconds"] / max(num_fits, 1)
    steps = f"steps mean {num_steps.mean():.2f}, max {num_steps.max()}" if num_fits else "no steps"
    print(
        f"Fitted {num_fits} rotations ({u.shape[1]} vector pairs each, {options.dtype}, "
        f"{len(jax.devices())} {jax.default_backend()} device(s)) from {options.input} in {seconds:.2f} s: "
        f"{_status_summary(status, rows=True)}. The solve took {solved['solve_seconds']:.2f} s "
        f"({per_fit:.1f} µs per fit; {steps}) after {solved['compile_seconds']:.2f} s of compilation. "
        f"Wrote wxyz, matrix, cost, status and num_steps to {options.output}."
    )
    return 0


# -- demo -----------------------------------------------------------------------------------


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform (Haar) random rotation matrices: the QR of a Gaussian matrix with the
    signs of R's diagonal moved into Q is Haar on O(3) (Mezzadri 2007), and −Q maps
    the reflections onto SO(3) measure-preservingly, as −I has determinant −1."""
    q, r = np.linalg.qr(rng.standard_normal((n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[:, None, :]
    return q * np.sign(np.linalg.det(q))[:, None, None]


def _svd_solution(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The closed form: R = U diag(1, 1, det UVᵀ) Vᵀ from the SVD of B = Σ u vᵀ."""
    left, _, right = np.linalg.svd(np.einsum("nki,nkj->nij", u, v))
    sign = np.ones((len(u), 3))
    sign[:, 2] = np.linalg.det(left @ right)
    return (left * sign[:, None, :]) @ right


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # |A − B|_F = 2√2 sin(θ/2) for rotations: accurate for small θ, unlike arccos.
    return 2 * np.arcsin(np.minimum(1.0, np.linalg.norm(a - b, axis=(-1, -2)) / (2 * np.sqrt(2))))


def _demo(options) -> int:
    if options.n < 1 or options.points < 2:
        raise _InputError("demo needs --n ≥ 1 and --points ≥ 2 (one vector pair does not fix a rotation)")
    rng = np.random.default_rng(options.seed)
    rotation = _random_rotations(rng, options.n)
    v = rng.standard_normal((options.n, options.points, 3))
    u = np.einsum("nij,nkj->nki", rotation, v) + options.noise * rng.standard_normal(v.shape)

    start = time.perf_counter()
    oracle = _svd_solution(u, v)
    svd_seconds = time.perf_counter() - start
    start = time.perf_counter()
    data = wahba_data(u, v)
    reduce_seconds = time.perf_counter() - start

    solved = _solve_wahba(
        data, jnp.dtype(options.dtype), max_steps=options.max_steps, chunk_size=options.n, progress=False, repeats=3
    )
    angle = _angle(solved["matrix"].astype(np.float64), oracle)
    # Wahba's other critical points are half-turns away from the minimum; these bounds
    # sit well above each precision's solver accuracy and far below that.
    tolerance = 1e-6 if options.dtype == "float64" else 1e-3
    hits = int(np.sum(angle < tolerance))
    steps = solved["num_steps"]
    per_fit = lambda seconds: f"{1e6 * seconds / options.n:.2f} µs"
    rows = [
        (
            f"global minimum (within {tolerance:g} rad of the SVD solution)",
            f"{hits} / {options.n}  ({100 * hits / options.n:.2f} %)",
        ),
        ("angle to the SVD solution", f"median {np.median(angle):.1e} rad, max {np.max(angle):.1e} rad"),
        ("status", _status_summary(solved["status"], rows=False)),
        ("steps", f"mean {steps.mean():.2f}, max {steps.max()}"),
        ("time per fit (solve, after compilation, best of 3)", per_fit(solved["solve_seconds"])),
        ("compile time", f"{solved['compile_seconds']:.2f} s"),
        ("reducing the data to 3 pairs (NumPy, before the solve)", per_fit(reduce_seconds)),
        ("closed form for comparison: SVD (NumPy)", per_fit(svd_seconds)),
    ]
    print(
        f"manifold_jax demo: {options.n} rotation fits (Wahba's problem), {options.points} vector pairs each, "
        f"noise {options.noise:g}, uniform random true rotations (seed {options.seed}); Newton's method from the "
        f"identity, {options.dtype}, {len(jax.devices())} {jax.default_backend()} device(s).\n"
    )
    width = max(len(label) for label, _ in rows)
    for label, value in rows:
        print(f"  {label:<{width}}  {value}")
    return 0


# -- the parser -------------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not a positive integer")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=_PROGRAM,
        description="Rotation fits on SO(3) by Newton's method in a chart (Taylor & Kriegman, 1994), in JAX.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    dtype_help = (
        "the solve's precision (default float64; it turns on JAX's 64-bit mode for this process, "
        "which the library itself never does)"
    )

    fit = commands.add_parser(
        "fit-rotations",
        help="fit one rotation per row of an .npz file of vector pairs",
        description=(
            "For every row i, the rotation R minimising sum_k w[i,k] |u[i,k] - R v[i,k]|^2 (the convention of "
            "scipy's Rotation.align_vectors(u, v)), by Newton's method from the identity. Input arrays: "
            "u (N, n, 3), v (N, n, 3), optional weights (N, n), non-negative. Output arrays, one row per input "
            "row: wxyz (N, 4, w >= 0), matrix (N, 3, 3), cost (N,), status (N,: 'successful' or the "
            "optimistix.RESULTS reason, e.g. 'nonfinite' for a row with NaN or inf, whose wxyz, matrix and "
            "cost are NaN), num_steps (N,). Exit status 0 once OUT.npz is written (failed rows are flagged in "
            "status), 2 on an input error."
        ),
    )
    fit.add_argument("input", metavar="IN.npz")
    fit.add_argument("-o", "--output", metavar="OUT.npz", required=True)
    fit.add_argument("--dtype", choices=("float32", "float64"), default="float64", help=dtype_help)
    fit.add_argument("--max-steps", type=_positive_int, default=256, help="most Newton steps per fit (default 256)")
    fit.add_argument(
        "--chunk-size", type=_positive_int, default=65536,
        help="rows sent to the device(s) at a time; memory and progress granularity (default 65536)",
    )
    fit.set_defaults(run=_fit_rotations)

    demo = commands.add_parser(
        "demo",
        help="solve synthetic fits and check them against the closed-form SVD solution",
        description=(
            "Generates N Wahba problems (K Gaussian vectors v, u = R v + noise, uniform random R), solves them "
            "from the identity with manifold_jax.batch_minimise, and prints how many reached the global minimum "
            "(the SVD solution, computed with NumPy), the steps taken, the time per fit and the compile time."
        ),
    )
    demo.add_argument("--n", type=_positive_int, default=10_000, help="number of fits (default 10000)")
    demo.add_argument("--points", type=_positive_int, default=10, help="vector pairs per fit (default 10)")
    demo.add_argument("--noise", type=float, default=0.01, help="standard deviation of the noise on u (default 0.01)")
    demo.add_argument("--dtype", choices=("float32", "float64"), default="float64", help=dtype_help)
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument("--max-steps", type=_positive_int, default=256, help="most Newton steps per fit (default 256)")
    demo.set_defaults(run=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    options = _parser().parse_args(argv)
    if options.dtype == "float64":
        # Before any JAX computation: arrays made earlier would keep 32 bits.
        jax.config.update("jax_enable_x64", True)
    try:
        return options.run(options)
    except _InputError as error:
        print(f"{_PROGRAM} {options.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{_PROGRAM}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
