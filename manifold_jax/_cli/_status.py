"""What the command line tells its user: a one-line error for bad input
(`InputError`), and on a terminal a status line for each long phase (`phase`)."""

import contextlib
import sys
import time

from .._io._files import INTERRUPTS

PROGRAM = "manifold-jax"


class InputError(Exception):
    """A problem with the user's input: reported in one line, without a traceback."""


class StatusLine:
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
def phase(what: str):
    INTERRUPTS.check()  # stop at the next phase after an interrupt that was swallowed
    shown = sys.stderr.isatty()
    if shown:
        print(f"{PROGRAM}: {what}…", end="", file=sys.stderr, flush=True)
        StatusLine.open = True
    start = time.perf_counter()
    try:
        yield
    finally:
        if shown:
            seconds = f"{time.perf_counter() - start:.1f} s"
            # After a warning in between, the line is written again, whole.
            text = f" {seconds}" if StatusLine.open else f"{PROGRAM}: {what}: {seconds}"
            print(text, file=sys.stderr, flush=True)
            StatusLine.open = False
