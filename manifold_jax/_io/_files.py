"""Writing a file all at once or not at all, for `g2o.write` and the command line.

The contents go to a temporary file in the output's directory, which is flushed,
fsync'ed and renamed over the output (`os.replace`, atomic on POSIX), and the
directory fsync'ed: a reader never sees half a file, and a failure or an interrupt
before the rename leaves the previous file as it was.

**Decisions.**

- An output that exists and is not a regular file (a directory, a device such as
    `/dev/full` or `/dev/null`, a FIFO, a socket) is refused with a `ValueError`: a
    rename would replace the device node or the pipe by a regular file, and writing
    into it is not atomic.
- A symbolic link is followed: the file it names is replaced (or created, for a
    link to a missing file), and the link stays a link, as a shell's `>` would leave
    it. Renaming over the link itself would silently turn it into a regular file.
- The new file gets the permissions of the file it replaces, else those `open` gives
    a new file under the process's umask (`mkstemp`'s own are 0600).

**Interrupts that are swallowed.** Ctrl-C raises `KeyboardInterrupt` wherever Python
happens to be, and some code drops it: XLA's garbage-collection callback (an exception
raised inside a `gc` callback is printed and discarded), a C extension's
initialisation during `import jax` (it becomes an `ImportError`, or is lost). Inside
`with INTERRUPTS:` the SIGINT handler records the signal before passing it on, and
`INTERRUPTS.check` raises for a recorded one, swallowed or not: the command line
checks it last before the rename, so that an interrupt never lets the output be
replaced.
"""

import os
import signal
import stat
import tempfile
from collections.abc import Callable
from typing import Any, BinaryIO

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISSOCK, "a socket"),
)


def output_target(path: str | os.PathLike) -> str:
    """The file that writing `path` replaces: `path` with its symbolic links resolved.

    **Arguments:**

    - `path`: the output named by the user.

    **Returns:** the resolved path (absolute).

    **Raises:** `ValueError` (one line, naming `path`) when it exists and is not a
    regular file.
    """
    path = os.fspath(path)
    target = os.path.realpath(path)
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return target
    except OSError:
        return target  # unreadable metadata: the write itself reports the error
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
        suffix = "" if kind == "not a regular file" else ", not a regular file"
        raise ValueError(f"cannot write {path}: it is {kind}{suffix}")
    return target


def _mode(target: str) -> int:
    try:
        return os.stat(target).st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


class AtomicFile:
    """A file written all at once (see the module): the temporary file is created at
    once, so that an unwritable output fails before any work; `commit` fills it and
    renames it over the output; leaving the `with` block without a commit removes it.

    ```python
    import numpy as np
    from manifold_jax._io._files import AtomicFile

    with AtomicFile("out.npz") as output:
        arrays = {"x": np.arange(3.0)}  # the work
        output.commit(lambda file: np.savez(file, **arrays))
    ```

    **Arguments:**

    - `path`: the output; checked by `output_target` (a `ValueError` for one that is
        not a regular file). `OSError`s (no such directory, no permission) propagate.
    - `suffix`: the temporary file's suffix.
    """

    def __init__(self, path: str | os.PathLike, *, suffix: str = ".partial"):
        self.path = os.fspath(path)
        self.target = output_target(self.path)
        self.directory = os.path.dirname(self.target)
        self.fd: int | None = None
        self.temporary: str | None = None
        self.fd, self.temporary = tempfile.mkstemp(
            dir=self.directory, prefix=f".{os.path.basename(self.target)}.", suffix=suffix
        )

    def __enter__(self) -> "AtomicFile":
        return self

    def commit(self, fill: Callable[[BinaryIO], Any], *, before_rename: Callable[[], None] | None = None) -> None:
        """Write the contents with `fill(file)` (a binary file), put them on disk and
        rename them over the output.

        **Arguments:**

        - `fill`: writes the contents into the open binary file it is given.
        - `before_rename`: called last before the rename, which it prevents by raising
            (the command line raises `KeyboardInterrupt` there for an interrupt that
            some library swallowed).
        """
        fd, temporary = self.fd, self.temporary
        assert fd is not None and temporary is not None, "AtomicFile.commit called twice"
        self.fd = None
        with os.fdopen(fd, "wb") as file:
            fill(file)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, _mode(self.target))
        # Again: the output may have become something else during the work.
        output_target(self.path)
        if before_rename is not None:
            before_rename()
        os.replace(temporary, self.target)
        self.temporary = None
        try:
            directory = os.open(self.directory, os.O_RDONLY)
        except OSError:
            return  # not every platform opens directories; the rename is done
        try:
            os.fsync(directory)
        except OSError:
            pass
        finally:
            os.close(directory)

    def __exit__(self, *exception) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        if self.temporary is not None:
            try:
                os.unlink(self.temporary)
            except OSError:
                pass
            self.temporary = None


class _Interrupts:
    """The record of SIGINT (see the module): `with INTERRUPTS:` installs a handler that
    sets `received` and then does what the previous handler did (Python's raises
    `KeyboardInterrupt`); leaving the block restores the previous handler. Nested
    blocks are fine; outside the main thread, where signals cannot be handled, the
    block does nothing. `received` stays set until whoever reports it clears it."""

    def __init__(self):
        self.received = False
        self._previous: list = []

    def _handler(self, signum, frame) -> None:
        self.received = True
        # The handler ours replaced (None entries: blocks nested in ours installed nothing).
        previous = next((p for p in reversed(self._previous) if p is not None), None)
        if callable(previous):
            previous(signum, frame)
        elif previous != signal.SIG_IGN:
            raise KeyboardInterrupt

    def __enter__(self) -> "_Interrupts":
        current = signal.getsignal(signal.SIGINT)
        if current == self._handler:
            self._previous.append(None)  # already ours
            return self
        try:
            signal.signal(signal.SIGINT, self._handler)
            self._previous.append(current)
        except ValueError:  # not the main thread
            self._previous.append(None)
        return self

    def check(self) -> None:
        """Raise `KeyboardInterrupt` if a SIGINT was received, even one swallowed since."""
        if self.received:
            raise KeyboardInterrupt

    def __exit__(self, *exception) -> None:
        previous = self._previous.pop()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


INTERRUPTS = _Interrupts()
