"""`fit-rotations IN.npz -o OUT.npz`: reading the vector pairs (refusing what is
inconsistent), solving, checking uniqueness and sensitivity, and writing OUT.npz
atomically."""

import difflib
import math
import os
import time
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from .._io._files import INTERRUPTS, AtomicFile
from .._problems._wahba import wahba_data, wahba_uniqueness
from ._solve import solve_wahba, status_summary
from ._status import PROGRAM, InputError, StatusLine, phase

_KNOWN_ARRAYS = ("u", "v", "weights")
# Deflate expands by at most 1032:1, so a member that claims more is corrupt.
_MAX_DEFLATE_RATIO = 1032


def _as_real(name: str, array: np.ndarray) -> np.ndarray:
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise InputError(f"array '{name}' has dtype {array.dtype}; expected real numbers")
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
    corrupt = InputError(f"cannot read array '{name}' of {path}: a corrupt archive member")
    if not plausible:
        raise corrupt
    try:
        with archive.open(info) as member:
            version = np.lib.format.read_magic(member)
            readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in readers:
                raise InputError(f"array '{name}' of {path} has .npy format version {version}; expected 1.0 or 2.0")
            shape, _, dtype = readers[version](member)
            header_bytes = member.tell()
    except (ValueError, OSError, EOFError, zipfile.BadZipFile):
        raise corrupt from None
    declared = math.prod(shape) * dtype.itemsize
    if declared > info.file_size - header_bytes:
        raise InputError(
            f"array '{name}' of {path} declares shape {shape} of {dtype} ({declared} bytes), but its file holds "
            f"{info.file_size - header_bytes} bytes of data: a corrupt or truncated archive"
        )


def _load_problems(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """u, v (N, n, 3) and the optional weights (N, n) from an .npz file, as float64,
    or an `InputError` that names what is wrong. Other arrays are ignored, with a
    warning on stderr."""
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"cannot read {path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"cannot read {path}: it is a directory") from None
    except OSError as error:
        raise InputError(f"cannot read {path}: {error.strerror or error}") from None
    except (ValueError, EOFError, zipfile.BadZipFile):
        # numpy's own message here guesses at pickles; the honest one is shorter.
        raise InputError(f"cannot read {path}: not an .npz archive, or a corrupt one") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise InputError(f"{path} holds a single array; expected an .npz archive with arrays 'u' and 'v'")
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
            StatusLine.note(
                f"{PROGRAM} fit-rotations: warning: ignoring array{'s' if len(unknown) > 1 else ''} "
                f"{', '.join(hints)} of {path}; only u, v and weights are read"
            )
        arrays = {}
        for name in _KNOWN_ARRAYS:
            if name not in present:
                if name == "weights":
                    continue
                raise InputError(f"{path} has no array '{name}' (it holds: {', '.join(present) or 'nothing'})")
            _check_declared_size(path, archive.zip, name)  # pyright: ignore[reportArgumentType]  # open: not None
            try:
                arrays[name] = archive[name]
            except MemoryError:
                raise InputError(f"not enough memory to read array '{name}' of {path}") from None
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
                raise InputError(f"cannot read array '{name}' of {path} ({error})") from None
    u, v = _as_real("u", arrays["u"]), _as_real("v", arrays["v"])
    if u.ndim != 3 or u.shape[2] != 3 or u.shape[1] == 0:
        raise InputError(f"array 'u' has shape {u.shape}; expected (N, n, 3) with n ≥ 1")
    if v.shape != u.shape:
        raise InputError(f"array 'v' has shape {v.shape}; expected the shape of 'u', {u.shape}")
    weights = None
    if "weights" in arrays:
        weights = _as_real("weights", arrays["weights"])
        if weights.shape != u.shape[:2]:
            raise InputError(f"array 'weights' has shape {weights.shape}; expected (N, n) = {u.shape[:2]}")
        negative = np.flatnonzero(np.any(weights < 0, axis=1))
        if negative.size:
            raise InputError(f"array 'weights' has negative entries (first in row {negative[0]}); weights must be ≥ 0")
        several = np.flatnonzero(np.sum(np.isposinf(weights), axis=1) > 1)
        if several.size:
            raise InputError(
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
        raise InputError(str(error)) from None
    except OSError as error:
        raise InputError(f"cannot write {path} ({error.strerror or error})") from None


def _commit(output: AtomicFile, path: str, arrays: dict) -> None:
    """Fill the temporary file with the arrays and rename it over OUT.npz, unless an
    interrupt was received, even one swallowed on the way."""
    try:
        output.commit(lambda file: _save(file, arrays), before_rename=INTERRUPTS.check)
    except OSError as error:
        raise InputError(f"cannot write {path} ({error.strerror or error}); it was left as it was") from None
    except ValueError as error:  # it became something other than a regular file meanwhile
        raise InputError(f"{error}; it was left as it was") from None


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


def fit_rotations(options) -> int:
    start = time.perf_counter()
    if (
        os.path.exists(options.input)
        and os.path.exists(options.output)
        and os.path.samefile(options.input, options.output)
    ):
        raise InputError(f"-o {options.output} is the input file itself; write the results to another file")
    with _output(options.output) as output:
        with phase(f"reading {options.input}"):
            u, v, weights = _load_problems(options.input)
        num_fits, num_pairs = u.shape[:2]
        dtype = jnp.dtype(options.dtype)
        if num_fits:
            # NaN or inf rows stay NaN here and come back as "nonfinite" from the solver.
            with phase(f"reducing {num_fits} fits"), np.errstate(invalid="ignore", over="ignore", divide="ignore"):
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
                    raise InputError(str(error).replace("wahba_data: ", "").replace("problem (", "row (")) from None
                uniqueness = wahba_uniqueness(u_unit, v_unit, weights_unit)
            solved = solve_wahba(data, dtype, max_steps=options.max_steps, chunk_size=options.chunk_size)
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
        with phase(f"writing {options.output}"):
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
        f"{status_summary(status, rows=True)}{uniqueness_text}. The solve took {solved['solve_seconds']:.2f} s "
        f"({per_fit:.1f} µs per fit; {steps}) after {solved['compile_seconds']:.2f} s of compilation. "
        f"Wrote {', '.join(outputs)} to {options.output}."
    )
    return 0
