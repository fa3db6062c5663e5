"""The command line's solve: `batch_minimise` on Wahba problems in chunks of one
compiled shape, with a progress bar, and the status names written to OUT.npz."""

import functools
import sys
import time
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._io._files import INTERRUPTS
from .._manifolds._so3 import SO3
from .._problems._wahba import WahbaData, wahba_cost
from .._solver._batch import batch_minimise
from ._status import phase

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


def result_codes(result) -> jax.Array:
    """Each problem's `sol.result` as an index into `_RESULT_NAMES` (−1: none), by the
    enumeration's public comparison."""
    matches = jnp.stack([result == getattr(optx.RESULTS, name) for name in _RESULT_NAMES])
    return jnp.where(jnp.any(matches, axis=0), jnp.argmax(matches, axis=0), -1)


def result_names(codes: np.ndarray) -> np.ndarray:
    """The indices of `result_codes` as names."""
    return np.array([_RESULT_NAMES[c] if c >= 0 else "unknown" for c in codes.tolist()], dtype=str)


def _padding_problem(rows: int) -> WahbaData:
    """Harmless problems to fill a short last chunk: three axes mapped onto themselves,
    solved at the identity (the start) in one step, so they never lengthen the loop."""
    eye = np.broadcast_to(np.eye(3), (rows, 3, 3))
    return WahbaData(u=eye, v=eye, offset=np.zeros(rows))


class Progress:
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
def compiled_solve(chunk: int, dtype, max_steps: int, x64: bool):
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
            result_codes(sol.result),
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


def solve_wahba(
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
    with phase("compiling the solver"):
        compiled = compiled_solve(chunk, jnp.dtype(dtype), max_steps, jax.config.read("jax_enable_x64"))
    compile_seconds = time.perf_counter() - start

    fastest, outputs = np.inf, []
    for _ in range(max(repeats, 1)):
        bar = Progress(num_chunks, num_fits, enabled=progress)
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
        status=result_names(codes),
        grad_norm=grad_norm,
        min_eigenvalue=min_eigenvalue,
        compile_seconds=compile_seconds,
        solve_seconds=fastest,
    )


def status_summary(status: np.ndarray, rows: bool) -> str:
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
