"""The command line: `python -m manifold_jax` (or `manifold-jax`).

- `fit-rotations IN.npz -o OUT.npz`: Wahba fits from a file of vector pairs.
- `demo`: synthetic fits, checked against the closed-form SVD solution.

Both solve with `mj.batch_minimise` on `objectives.wahba_cost`, from the identity.

**float64.** The library never changes `jax_enable_x64`, but this is an application:
with `--dtype float64` (the default) it turns JAX's 64-bit mode on for its own
process, at start-up, before any JAX computation.

**Errors** are one line on stderr and exit status 2 (an interrupt: 130), never a
traceback: bad arguments, unreadable or inconsistent input (including an .npy header
that declares more data than the file holds), an unwritable output, or one that exists
and is not a regular file (a device such as `/dev/full`, a FIFO: a rename would replace
it). The output is written to a temporary file in its directory and renamed over
OUT.npz only once it is complete and on disk (`_files.AtomicFile`, shared with
`g2o.write`; a symbolic link is followed), so a failed or interrupted write leaves the
previous file.

**Interrupts.** `main` installs its own SIGINT handler, which records the signal
before raising `KeyboardInterrupt`, and the rename checks that record: an interrupt
that some code swallows (XLA's garbage-collection callback drops exceptions raised in
it) still stops the rename, so that an interrupt at any moment of `main` leaves the
previous OUT.npz; the process then ends at once with 130 (`run_program`: XLA may
still be running work dispatched before it). (An interrupt before `main` runs, during
the `import jax` that the package's `__init__` does before this module is loaded, is
Python's own: a traceback, or lost where a C extension's initialisation or that
callback swallows it.)

**Status.** On a terminal, each phase that can take long before the progress bar
(reading the input, reducing it, compiling the solver, writing the output) prints a
status line, completed with its time; in a file or a pipe only the summary is written.
`--version` prints the package's version.
"""

import argparse
import contextlib
import difflib
import functools
import math
import os
import sys
import time
import zipfile
from collections import Counter
from typing import NoReturn

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._io._files import INTERRUPTS, AtomicFile
from .._manifolds._so3 import SO3
from .._problems._wahba import WahbaData, wahba_cost, wahba_data, wahba_svd, wahba_uniqueness
from .._solver._batch import batch_minimise
from .._version import __version__

_PROGRAM = "manifold-jax"
_KNOWN_ARRAYS = ("u", "v", "weights")
# The loop counters and shapes of the solve are int32.
_LARGEST_INT = 2**31 - 1
# Deflate expands by at most 1032:1, so a member that claims more is corrupt.
_MAX_DEFLATE_RATIO = 1032


class _InputError(Exception):
    """A problem with the user's input: reported in one line, without a traceback."""


class _StatusLine:
    """What the program is doing, on a terminal only (as the progress bar's redraw):
    "manifold-jax: compiling the solver…", completed with its time when done, so
    that loading and compiling a large file are not silent. Not written to a file or
    a pipe, whose readers get the summary line."""

    open = False  # a status line is on stderr, waiting for its time

    @classmethod
    def note(cls, text: str) -> None:
        """Print a line of its own on stderr (a warning), after an open status line."""
        if cls.open:
            print(file=sys.stderr)
            cls.open = False
        print(text, file=sys.stderr)


@contextlib.contextmanager
def _status(what: str):
    INTERRUPTS.check()  # stop at the next phase after an interrupt that was swallowed
    shown = sys.stderr.isatty()
    if shown:
        print(f"{_PROGRAM}: {what}…", end="", file=sys.stderr, flush=True)
        _StatusLine.open = True
    start = time.perf_counter()
    try:
        yield
    finally:
        if shown:
            seconds = f"{time.perf_counter() - start:.1f} s"
            # After a warning in between, the line is written again, whole.
            text = f" {seconds}" if _StatusLine.open else f"{_PROGRAM}: {what}: {seconds}"
            print(text, file=sys.stderr, flush=True)
            _StatusLine.open = False


# -- solving ----------------------------------------------------------------------------


# The outcomes a solve can report, by their public names in `optimistix.RESULTS`
# (equinox's enumerations have no public list of entries). A name that the installed
# optimistix lacks is skipped; a code matching none is written as "unknown".
_RESULT_NAMES = tuple(
    name
    for name in (
        "successful",
        "nonlinear_max_steps_reached",
        "nonlinear_divergence",
        "nonfinite",
        "max_steps_reached",
        "singular",
        "breakdown",
        "stagnation",
        "conlim",
        "nonfinite_input",
    )
    if hasattr(optx.RESULTS, name)
)


def _result_codes(result) -> jax.Array:
    """Each problem's `sol.result` as an index into `_RESULT_NAMES` (−1: none), by the
    enumeration's public comparison."""
    matches = jnp.stack([result == getattr(optx.RESULTS, name) for name in _RESULT_NAMES])
    return jnp.where(jnp.any(matches, axis=0), jnp.argmax(matches, axis=0), -1)


def _result_names(codes: np.ndarray) -> np.ndarray:
    """The indices of `_result_codes` as names."""
    return np.array([_RESULT_NAMES[c] if c >= 0 else "unknown" for c in codes.tolist()], dtype=str)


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


@functools.lru_cache(maxsize=4)
def _compiled_solve(chunk: int, dtype, max_steps: int, x64: bool):
    """The compiled solve of one chunk (`x64` is part of the key: it changes what is
    compiled)."""

    def solve(chunk_data):
        y0 = SO3.identity((chunk,), dtype=dtype)
        sol = batch_minimise(wahba_cost, y0, chunk_data, max_steps=max_steps)
        wxyz = sol.value.wxyz
        wxyz = jnp.where(wxyz[:, :1] < 0, -wxyz, wxyz)  # q and −q: report w ≥ 0
        stats = sol.stats
        return (
            wxyz,
            SO3(wxyz).as_matrix(),
            stats["num_steps"],
            _result_codes(sol.result),
            stats["grad_norm"],
            stats["min_eigenvalue"],
        )

    # The shapes of a chunk, without making one.
    shapes = jax.eval_shape(
        lambda: WahbaData(
            u=jnp.zeros((chunk, 3, 3), dtype), v=jnp.zeros((chunk, 3, 3), dtype), offset=jnp.zeros((chunk,), dtype)
        )
    )
    return jax.jit(solve).lower(shapes).compile()


def _solve_wahba(
    data: WahbaData, dtype, *, max_steps: int, chunk_size: int, progress: bool = True, repeats: int = 1
) -> dict:
    """Fit every problem of `data` (NumPy, float64, batch axis first) from the identity.

    The rows go to the devices a chunk at a time (a host loop, so that the file need
    not fit on the device, and progress can be shown); every chunk has the same shape,
    the last one padded, so there is one compilation, timed on its own (and reused by
    later calls in the same process with the same chunk shape). With `repeats` > 1 the
    whole solve is run that many times, and the fastest is timed.

    **Returns:** a dict of `wxyz` (w ≥ 0), `matrix`, `status` (names), `num_steps`,
    `grad_norm` and `min_eigenvalue` (from `sol.stats`), and the timings
    `compile_seconds`, `solve_seconds`.
    """
    num_fits = np.shape(data.offset)[0]
    chunk = max(1, min(chunk_size, num_fits))
    num_chunks = -(-num_fits // chunk)
    as_device = lambda d: jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype), d)
    start = time.perf_counter()
    with _status("compiling the solver"):
        compiled = _compiled_solve(chunk, jnp.dtype(dtype), max_steps, jax.config.read("jax_enable_x64"))
    compile_seconds = time.perf_counter() - start

    fastest, outputs = np.inf, []
    for _ in range(max(repeats, 1)):
        bar = _Progress(num_chunks, num_fits, enabled=progress)
        outputs = []
        start = time.perf_counter()
        for index in range(num_chunks):
            rows = slice(index * chunk, min((index + 1) * chunk, num_fits))
            piece = jax.tree.map(lambda x: x[rows], data)
            short = chunk - len(piece.offset)
            if short:
                piece = jax.tree.map(lambda a, b: np.concatenate([a, b]), piece, _padding_problem(short))
            INTERRUPTS.check()
            solved = jax.device_get(compiled(as_device(piece)))
            outputs.append([x[: chunk - short] for x in solved])
            bar.update(index + 1, rows.stop, time.perf_counter() - start)
        fastest = min(fastest, time.perf_counter() - start)
        progress = False  # one progress bar is enough

    wxyz, matrix, num_steps, codes, grad_norm, min_eigenvalue = (np.concatenate(x) for x in zip(*outputs))
    return dict(
        wxyz=wxyz,
        matrix=matrix,
        num_steps=num_steps,
        status=_result_names(codes),
        grad_norm=grad_norm,
        min_eigenvalue=min_eigenvalue,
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


def _check_declared_size(path: str, archive: zipfile.ZipFile, name: str) -> None:
    """Refuse an array whose .npy header declares more data than its archive member
    holds, before NumPy allocates the declared shape (a crafted header of shape
    (10¹¹, 10, 3) would otherwise ask for terabytes)."""
    info = archive.getinfo(f"{name}.npy")
    if info.compress_type == zipfile.ZIP_STORED:
        plausible = info.file_size <= os.path.getsize(path)
    else:
        plausible = info.file_size <= _MAX_DEFLATE_RATIO * max(info.compress_size, 1)
    corrupt = _InputError(f"cannot read array '{name}' of {path}: a corrupt archive member")
    if not plausible:
        raise corrupt
    try:
        with archive.open(info) as member:
            version = np.lib.format.read_magic(member)
            readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in readers:
                raise _InputError(f"array '{name}' of {path} has .npy format version {version}; expected 1.0 or 2.0")
            shape, _, dtype = readers[version](member)
            header_bytes = member.tell()
    except (ValueError, OSError, EOFError, zipfile.BadZipFile):
        raise corrupt from None
    declared = math.prod(shape) * dtype.itemsize
    if declared > info.file_size - header_bytes:
        raise _InputError(
            f"array '{name}' of {path} declares shape {shape} of {dtype} ({declared} bytes), but its file holds "
            f"{info.file_size - header_bytes} bytes of data: a corrupt or truncated archive"
        )


def _load_problems(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """u, v (N, n, 3) and the optional weights (N, n) from an .npz file, as float64,
    or an `_InputError` that names what is wrong. Other arrays are ignored, with a
    warning on stderr."""
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise _InputError(f"cannot read {path}: no such file") from None
    except IsADirectoryError:
        raise _InputError(f"cannot read {path}: it is a directory") from None
    except OSError as error:
        raise _InputError(f"cannot read {path}: {error.strerror or error}") from None
    except (ValueError, EOFError, zipfile.BadZipFile):
        # numpy's own message here guesses at pickles; the honest one is shorter.
        raise _InputError(f"cannot read {path}: not an .npz archive, or a corrupt one") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise _InputError(f"{path} holds a single array; expected an .npz archive with arrays 'u' and 'v'")
    with archive:
        present = list(archive.files)
        unknown = [name for name in present if name not in _KNOWN_ARRAYS]
        if unknown:
            hints = [
                f"'{name}' (did you mean '{close[0]}'?)"
                if (close := difflib.get_close_matches(name.lower(), _KNOWN_ARRAYS, 1))
                else f"'{name}'"
                for name in unknown
            ]
            _StatusLine.note(
                f"{_PROGRAM} fit-rotations: warning: ignoring array{'s' if len(unknown) > 1 else ''} "
                f"{', '.join(hints)} of {path}; only u, v and weights are read"
            )
        arrays = {}
        for name in _KNOWN_ARRAYS:
            if name not in present:
                if name == "weights":
                    continue
                raise _InputError(f"{path} has no array '{name}' (it holds: {', '.join(present) or 'nothing'})")
            _check_declared_size(path, archive.zip, name)  # pyright: ignore[reportArgumentType]  # open: not None
            try:
                arrays[name] = archive[name]
            except MemoryError:
                raise _InputError(f"not enough memory to read array '{name}' of {path}") from None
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
            raise _InputError(f"array 'weights' has negative entries (first in row {negative[0]}); weights must be ≥ 0")
        several = np.flatnonzero(np.sum(np.isposinf(weights), axis=1) > 1)
        if several.size:
            raise _InputError(
                f"array 'weights' has several infinite entries in row {several[0]}; at most one per row "
                "(as in scipy's align_vectors)"
            )
    return u, v, weights


def _output(path: str) -> AtomicFile:
    """OUT.npz written all at once or not at all (`AtomicFile`: a temporary file in
    its directory, created now, so that an unwritable output fails before the solve;
    one that is not a regular file is refused)."""
    try:
        return AtomicFile(path)
    except ValueError as error:
        raise _InputError(str(error)) from None
    except OSError as error:
        raise _InputError(f"cannot write {path} ({error.strerror or error})") from None


def _commit(output: AtomicFile, path: str, arrays: dict) -> None:
    """Fill the temporary file with the arrays and rename it over OUT.npz, unless an
    interrupt was received, even one swallowed on the way."""
    try:
        output.commit(lambda file: _save(file, arrays), before_rename=INTERRUPTS.check)
    except OSError as error:
        raise _InputError(f"cannot write {path} ({error.strerror or error}); it was left as it was") from None
    except ValueError as error:  # it became something other than a regular file meanwhile
        raise _InputError(f"{error}; it was left as it was") from None


def _save(file, arrays: dict) -> None:
    np.savez(file, **arrays)


def _sensitivity(u, v, weights, matrix, usable) -> np.ndarray:
    """scipy's `Rotation.align_vectors(u, v, weights, return_sensitivity=True)`
    sensitivity matrix, at the fitted rotation R: mean(w) · (tr(M) I − M)⁻¹, with
    M = sym(B Rᵀ) and B = Σ w u vᵀ. That is mean(w) · (½ ∇²f)⁻¹ for the Hessian of
    f = Σ w|u − R v|² with respect to a rotation vector δ of the *world* frame,
    exp(δ)·R (scipy's "small rotation vector of frame A"); in the body chart of this
    library, R·exp(ω), it is 2·mean(w) · R H⁻¹ Rᵀ with H = `sol.stats["hessian"]`. At
    the minimum it equals scipy's formula from the SVD of B. NaN where not `usable`.
    """
    w = np.ones(u.shape[:2]) if weights is None else weights
    with np.errstate(invalid="ignore", over="ignore"):
        b = np.einsum("nk,nki,nkj->nij", w, u, v)
        m = b @ np.swapaxes(matrix, -1, -2)
        m = 0.5 * (m + np.swapaxes(m, -1, -2))
        curvature = np.trace(m, axis1=-2, axis2=-1)[:, None, None] * np.eye(3) - m
    out = np.full(matrix.shape, np.nan)
    if usable.any():
        out[usable] = w[usable].mean(axis=1)[:, None, None] * np.linalg.inv(curvature[usable])
    return out


def _power_of_two(largest: np.ndarray) -> np.ndarray:
    """2⁻ᵉ with 2ᵉ⁻¹ ≤ `largest` < 2ᵉ where that is positive and finite, else 1: a
    factor that scales exactly (no rounding) and brings `largest` into [½, 1)."""
    usable = (largest > 0) & np.isfinite(largest)
    _, exponent = np.frexp(np.where(usable, largest, 1.0))
    return np.where(usable, np.ldexp(1.0, -exponent), 1.0)


def _row_factors(x: np.ndarray) -> np.ndarray:
    """The power of two that brings each row of (N, n, 3) to a largest entry in [½, 1)."""
    with np.errstate(invalid="ignore"):
        return _power_of_two(np.max(np.abs(x), axis=(1, 2), initial=0.0))


def _weight_factors(weights: np.ndarray | None, num_fits: int) -> np.ndarray:
    """The power of two that brings each row's largest finite weight into [½, 1)
    (infinite weights stay infinite); 1 without weights."""
    if weights is None:
        return np.ones(num_fits)
    with np.errstate(invalid="ignore"):
        return _power_of_two(np.max(np.where(np.isfinite(weights), np.abs(weights), 0.0), axis=1, initial=0.0))


def _fit_rotations(options) -> int:
    start = time.perf_counter()
    if (
        os.path.exists(options.input)
        and os.path.exists(options.output)
        and os.path.samefile(options.input, options.output)
    ):
        raise _InputError(f"-o {options.output} is the input file itself; write the results to another file")
    with _output(options.output) as output:
        with _status(f"reading {options.input}"):
            u, v, weights = _load_problems(options.input)
        num_fits, num_pairs = u.shape[:2]
        dtype = jnp.dtype(options.dtype)
        if num_fits:
            # NaN or inf rows stay NaN here and come back as "nonfinite" from the solver.
            with _status(f"reducing {num_fits} fits"), np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                # The rotation does not depend on a positive factor on u, v or w, and the
                # solve's arithmetic needs them near 1 (data × 1e-160 has a cost below the
                # smallest normal float, which XLA flushes to 0; in float32 far sooner).
                # Exact (powers of two); the chart gradient and Hessian of the scaled row
                # are its own times su·sv·sw, divided out of grad_norm and min_eigenvalue.
                su, sv, sw = _row_factors(u), _row_factors(v), _weight_factors(weights, num_fits)
                u_unit, v_unit = u * su[:, None, None], v * sv[:, None, None]
                weights_unit = None if weights is None else weights * sw[:, None]
                try:
                    data = wahba_data(u_unit, v_unit, weights_unit)
                except ValueError as error:
                    raise _InputError(str(error).replace("wahba_data: ", "").replace("problem (", "row (")) from None
                uniqueness = wahba_uniqueness(u_unit, v_unit, weights_unit)
            solved = _solve_wahba(data, dtype, max_steps=options.max_steps, chunk_size=options.chunk_size)
            failed = solved["status"] == "nonfinite"
            matrix = solved["matrix"].astype(np.float64)
            residual = u - np.einsum("nij,nkj->nki", matrix, v)
            # The cost of scipy's rssd²: a pair with an infinite weight is aligned exactly
            # and left out.
            finite_weights = 1 if weights is None else np.where(np.isposinf(weights), 0, weights)
            with np.errstate(invalid="ignore", over="ignore"):
                cost = np.sum((residual**2).sum(-1) * finite_weights, axis=1)
            wxyz = np.where(failed[:, None], np.nan, solved["wxyz"])
            matrix_out = np.where(failed[:, None, None], np.nan, solved["matrix"])
            cost = np.where(failed, np.nan, cost)
            status, num_steps = solved["status"], solved["num_steps"]
            # Unique to the solve's precision: rounding of relative size eps moves the
            # minimiser by about eps / uniqueness rad; below √eps that is more than √eps.
            unique = np.nan_to_num(uniqueness, nan=0.0) > np.sqrt(np.finfo(dtype).eps)
            # scipy refuses the sensitivity of a constrained fit (one pair, or an infinite weight).
            constrained = np.full(num_fits, num_pairs == 1)
            if weights is not None:
                constrained |= np.any(np.isposinf(weights), axis=1)
            usable = unique & ~constrained & (status == "successful")
            sensitivity = _sensitivity(u, v, weights, matrix, usable)
            # In float64 (a factor 2^±1000 has no float32), one factor at a time: their
            # product may overflow where the quotient is merely small.
            with np.errstate(over="ignore", under="ignore"):
                grad_norm, min_eigenvalue = (
                    (solved[name] / su / sv / sw).astype(solved[name].dtype) for name in ("grad_norm", "min_eigenvalue")
                )
        else:
            solved = dict(compile_seconds=0.0, solve_seconds=0.0)
            wxyz, matrix_out, cost = np.zeros((0, 4), dtype), np.zeros((0, 3, 3), dtype), np.zeros((0,))
            status, num_steps = np.array([], dtype=str), np.zeros((0,), int)
            unique, sensitivity = np.zeros((0,), bool), np.zeros((0, 3, 3))
            grad_norm, min_eigenvalue = np.zeros((0,), dtype), np.zeros((0,), dtype)
        outputs = dict(
            wxyz=wxyz,
            matrix=matrix_out,
            cost=cost,
            status=status,
            num_steps=num_steps,
            unique=unique,
            grad_norm=grad_norm,
            min_eigenvalue=min_eigenvalue,
            sensitivity=sensitivity,
        )
        with _status(f"writing {options.output}"):
            _commit(output, options.output, outputs)

    seconds = time.perf_counter() - start
    per_fit = 1e6 * solved["solve_seconds"] / max(num_fits, 1)
    steps = f"steps mean {num_steps.mean():.2f}, max {num_steps.max()}" if num_fits else "no steps"
    not_unique = np.flatnonzero(~unique)
    uniqueness_text = (
        f"; {len(not_unique)} row{'s' if len(not_unique) != 1 else ''} without a unique rotation "
        f"(row{'s' if len(not_unique) != 1 else ''} {', '.join(map(str, not_unique[:10]))}{', ...' if len(not_unique) > 10 else ''}: "
        "see 'unique')"
        if len(not_unique)
        else ""
    )
    print(
        f"Fitted {num_fits} rotations ({num_pairs} vector pairs each, {options.dtype}, "
        f"{len(jax.devices())} {jax.default_backend()} device(s)) from {options.input} in {seconds:.2f} s: "
        f"{_status_summary(status, rows=True)}{uniqueness_text}. The solve took {solved['solve_seconds']:.2f} s "
        f"({per_fit:.1f} µs per fit; {steps}) after {solved['compile_seconds']:.2f} s of compilation. "
        f"Wrote {', '.join(outputs)} to {options.output}."
    )
    return 0


# -- demo -----------------------------------------------------------------------------------


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # |A − B|_F = 2√2 sin(θ/2) for rotations: accurate for small θ, unlike arccos.
    return 2 * np.arcsin(np.minimum(1.0, np.linalg.norm(a - b, axis=(-1, -2)) / (2 * np.sqrt(2))))


def _demo(options) -> int:
    if options.n < 1 or options.points < 2:
        raise _InputError("demo needs --n ≥ 1 and --points ≥ 2 (one vector pair does not fix a rotation)")
    rng = np.random.default_rng(options.seed)
    # Uniform (Haar) true rotations, keyed from the seed.
    key = jax.random.PRNGKey(int(rng.integers(2**31)))
    rotation = np.asarray(SO3.random(key, (options.n,)).as_matrix(), np.float64)
    v = rng.standard_normal((options.n, options.points, 3))
    u = np.einsum("nij,nkj->nki", rotation, v) + options.noise * rng.standard_normal(v.shape)

    start = time.perf_counter()
    oracle = wahba_svd(u, v)
    svd_seconds = time.perf_counter() - start
    start = time.perf_counter()
    data = wahba_data(u, v)
    reduce_seconds = time.perf_counter() - start

    solved = _solve_wahba(
        data, jnp.dtype(options.dtype), max_steps=options.max_steps, chunk_size=options.n, progress=False, repeats=3
    )
    angle = _angle(solved["matrix"].astype(np.float64), np.asarray(oracle))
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


def _integer(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not least <= value <= _LARGEST_INT:
        raise argparse.ArgumentTypeError(f"{text} is not an integer from {least} to {_LARGEST_INT}")
    return value


def _positive_int(text: str) -> int:
    return _integer(text, 1)


def _seed(text: str) -> int:
    return _integer(text, 0)


def _noise(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number ≥ 0")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2, as argparse's own): the usage
    is one `--help` away."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=_PROGRAM,
        description="Rotation fits on SO(3) by Newton's method in a chart (Taylor & Kriegman, 1994), in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    cache_help = (
        "do not use JAX's persistent compilation cache (default: on, in $MANIFOLD_JAX_COMPILE_CACHE or "
        "$XDG_CACHE_HOME/manifold_jax/jax, so that a second run skips the compile; "
        "MANIFOLD_JAX_COMPILE_CACHE=off disables it too)"
    )
    dtype_help = (
        "the solve's precision (default float64; it turns on JAX's 64-bit mode for this process, "
        "which the library itself never does)"
    )

    fit = commands.add_parser(
        "fit-rotations",
        help="fit one rotation per row of an .npz file of vector pairs",
        description=(
            "For every row i, the rotation R minimising sum_k w[i,k] |u[i,k] - R v[i,k]|^2 (the convention of "
            "scipy's Rotation.align_vectors(u, v, weights)), by Newton's method from the identity. Input arrays: "
            "u (N, n, 3), v (N, n, 3), optional weights (N, n), non-negative; as in scipy, one infinite weight "
            "per row aligns that pair's directions exactly and fits the other pairs by the twist about it, and "
            "a single pair (n = 1) gets the shortest rotation. Other arrays are ignored, with a warning. Output "
            "arrays, one row per input row: wxyz (N, 4, w >= 0), matrix (N, 3, 3), cost (N,: the sum above, "
            "an infinite-weight pair left out, = scipy's rssd^2), status (N,: 'successful' or the solver's "
            "result, e.g. 'nonfinite' for a row with NaN or inf, whose wxyz, matrix and cost are NaN), "
            "num_steps (N,), grad_norm and min_eigenvalue (N,: the chart gradient's norm and the chart "
            "Hessian's smallest eigenvalue at the answer, the evidence behind status), unique (N,: whether the "
            "data fix the rotation to the solve's precision, s2 + d s3 > sqrt(eps) s1 for the singular values s "
            "of B = sum w u v^T = U S V^T and d = det U det V, or its constrained form with an infinite weight: "
            "manifold_jax.objectives.wahba_uniqueness; False for zero weights, a single pair, parallel pairs, "
            "where a twist is free), "
            "and sensitivity (N, 3, 3: scipy's align_vectors(..., return_sensitivity=True) matrix, in its "
            "frame and scale: mean(w) (tr(M) I - M)^-1 with M = B R^T, i.e. 2 mean(w) R H^-1 R^T for the "
            "chart Hessian H of the cost at R; NaN where scipy refuses it, for a row that is not unique, "
            "constrained or not successful). OUT.npz is replaced only once complete. Exit status 0 once it "
            "is written (failed rows are flagged in status and unique), 2 on an error, 130 on an interrupt."
        ),
    )
    fit.add_argument("input", metavar="IN.npz")
    fit.add_argument("-o", "--output", metavar="OUT.npz", required=True)
    fit.add_argument("--dtype", choices=("float32", "float64"), default="float64", help=dtype_help)
    fit.add_argument("--max-steps", type=_positive_int, default=256, help="most Newton steps per fit (default 256)")
    fit.add_argument(
        "--chunk-size",
        type=_positive_int,
        default=65536,
        help="rows sent to the device(s) at a time; memory and progress granularity (default 65536)",
    )
    fit.add_argument("--no-compile-cache", action="store_true", help=cache_help)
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
    demo.add_argument("--noise", type=_noise, default=0.01, help="standard deviation of the noise on u (default 0.01)")
    demo.add_argument("--dtype", choices=("float32", "float64"), default="float64", help=dtype_help)
    demo.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    demo.add_argument("--max-steps", type=_positive_int, default=256, help="most Newton steps per fit (default 256)")
    demo.add_argument("--no-compile-cache", action="store_true", help=cache_help)
    demo.set_defaults(run=_demo)
    return parser


def _compile_cache_dir(options) -> str | None:
    """Where JAX's persistent compilation cache lives for this program: the
    environment's MANIFOLD_JAX_COMPILE_CACHE (a directory, or "off"), else
    $XDG_CACHE_HOME/manifold_jax/jax (~/.cache/... by default); None when disabled."""
    if options.no_compile_cache:
        return None
    configured = os.environ.get("MANIFOLD_JAX_COMPILE_CACHE")
    if configured is not None:
        return None if configured.lower() in ("", "0", "off", "false", "no") else configured
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(home, "manifold_jax", "jax")


def _enable_compile_cache(options) -> None:
    """A second run compiles nothing: the solve is read from the cache. An unwritable
    cache directory only costs the compile, never the run."""
    directory = _compile_cache_dir(options)
    if directory is None:
        return
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as error:
        print(f"{_PROGRAM}: warning: no compilation cache ({error}); compiling afresh", file=sys.stderr)
        return
    jax.config.update("jax_compilation_cache_dir", directory)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (argparse's own errors, and
    `--help`, exit through `SystemExit` with 2 and 0)."""
    try:
        with INTERRUPTS:
            INTERRUPTS.check()  # one received, and swallowed, while the package was imported
            return _run(argv)
    except KeyboardInterrupt:
        print(f"{_PROGRAM}: interrupted", file=sys.stderr)
        return 130
    finally:
        INTERRUPTS.received = False  # reported: the next call in this process starts afresh


def _run(argv: list[str] | None) -> int:
    options = None
    try:
        options = _parser().parse_args(argv)
        if options.dtype == "float64":
            # Before any JAX computation: arrays made earlier would keep 32 bits.
            jax.config.update("jax_enable_x64", True)
        _enable_compile_cache(options)
        return options.run(options)
    except _InputError as error:
        command = "" if options is None else f" {options.command}"
        print(f"{_PROGRAM}{command}: error: {error}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"{_PROGRAM}: error: out of memory (try a smaller --chunk-size, or fewer rows)", file=sys.stderr)
        return 2


def run_program() -> NoReturn:
    """The program's entry (`python -m manifold_jax`, the `manifold-jax` script):
    `main`, then exit with its status. After an interrupt the process ends at once,
    without finalising the interpreter: work that XLA dispatched before the interrupt
    may still be running on its threads, and tearing the runtime down under it can end
    the process with SIGSEGV instead of 130. Nothing is left to clean up by then:
    `main` has removed its temporary file and printed its line."""
    status = main()
    if status == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)
