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
OUT.npz only once it is complete and on disk (`_io/_files.py: AtomicFile`, shared with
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
import math
import os
import sys
from typing import NoReturn

import jax

from .._io._files import INTERRUPTS
from .._version import __version__
from ._demo import run_demo
from ._fit_rotations import fit_rotations
from ._status import PROGRAM, InputError

# The loop counters and shapes of the solve are int32.
_LARGEST_INT = 2**31 - 1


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
        prog=PROGRAM,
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
    fit.set_defaults(run=fit_rotations)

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
    demo.set_defaults(run=run_demo)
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
        print(f"{PROGRAM}: warning: no compilation cache ({error}); compiling afresh", file=sys.stderr)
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
        print(f"{PROGRAM}: interrupted", file=sys.stderr)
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
    except InputError as error:
        command = "" if options is None else f" {options.command}"
        print(f"{PROGRAM}{command}: error: {error}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"{PROGRAM}: error: out of memory (try a smaller --chunk-size, or fewer rows)", file=sys.stderr)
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
