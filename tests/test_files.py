"""The shared atomic writer (manifold_jax/_io/_files.py) through both its users, the
command line's OUT.npz and `g2o.write`: an output that exists and is not a regular
file is refused and left as it was (a rename would replace a device node or a FIFO by
a regular file); a symbolic link is followed; an interrupt that some code swallows
still stops the rename. The oracles are the file system's own (`os.lstat`, the
bytes on disk) and `g2o.read` / `np.load` of what was written."""

import os
import re
import signal
import stat
import subprocess
import sys
import time

import numpy as np
import pytest

import manifold_jax as mj
import manifold_jax._cli._fit_rotations as fit_rotations
import manifold_jax._cli._main as cli
from manifold_jax import g2o
from manifold_jax._problems._coupled import PoseGraph

# Chunks of 5 rows, as in tests/test_cli.py: the in-process solves share one compilation.
_CHUNK = ("--chunk-size", "5")


def _main(capsys, *arguments):
    status = cli.main(list(map(str, arguments)))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _inputs(tmp_path, rows=12):
    rng = np.random.default_rng(4)
    u = rng.standard_normal((rows, 4, 3))
    np.savez(tmp_path / "in.npz", u=u, v=u + 0.01 * rng.standard_normal(u.shape))
    return tmp_path / "in.npz"


def _graph():
    poses = mj.SE3.identity((3,))
    measurements = mj.SE3.identity((2,))
    return poses, PoseGraph(
        np.array([0, 1]), np.array([1, 2]), measurements, np.tile(np.eye(6), (2, 1, 1)), num_nodes=3
    )


def _special(tmp_path, kind):
    """A FIFO, a directory or a character device (a null device node of our own, made
    here: never the system's /dev/null or /dev/full) at tmp_path / kind."""
    path = tmp_path / kind
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
    else:
        try:
            os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(1, 3))
        except PermissionError:
            pytest.skip("making a device node needs root")
    return path, stat.S_IFMT(os.lstat(path).st_mode)


_KINDS = {"fifo": "a FIFO (named pipe)", "directory": "a directory", "device": "a character device"}


@pytest.mark.parametrize("kind", list(_KINDS))
def test_the_cli_refuses_an_output_that_is_not_a_regular_file(tmp_path, capsys, kind):
    source = _inputs(tmp_path)
    path, node = _special(tmp_path, kind)
    before = sorted(os.listdir(tmp_path))
    status, _, stderr = _main(capsys, "fit-rotations", source, "-o", path, *_CHUNK)
    lines = stderr.strip().splitlines()
    assert status == 2 and len(lines) == 1, stderr
    assert (
        lines[0] == f"manifold-jax fit-rotations: error: cannot write {path}: it is {_KINDS[kind]}, not a regular file"
    )
    assert stat.S_IFMT(os.lstat(path).st_mode) == node  # the node itself, untouched
    assert sorted(os.listdir(tmp_path)) == before  # no temporary left


@pytest.mark.parametrize("kind", list(_KINDS))
def test_g2o_write_refuses_an_output_that_is_not_a_regular_file(tmp_path, kind):
    path, node = _special(tmp_path, kind)
    before = sorted(os.listdir(tmp_path))
    message = f"g2o.write: cannot write {path}: it is {_KINDS[kind]}, not a regular file."
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        g2o.write(path, *_graph())
    assert stat.S_IFMT(os.lstat(path).st_mode) == node
    assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.slow
@pytest.mark.parametrize("dangling", [False, True])
def test_a_symbolic_link_is_followed(tmp_path, capsys, dangling):
    # The file the link names is replaced (or created) and the link stays a link.
    target, link = tmp_path / "target.g2o", tmp_path / "link.g2o"
    if not dangling:
        target.write_text("old\n")
        os.chmod(target, 0o640)
    os.symlink(target.name, link)  # relative, as people make them
    poses, graph = _graph()
    g2o.write(link, poses, graph)
    assert os.path.islink(link) and os.readlink(link) == target.name
    np.testing.assert_array_equal(g2o.read(target).ids, [0, 1, 2])
    if not dangling:
        assert os.stat(target).st_mode & 0o777 == 0o640
    # The command line the same way.
    out, out_link = tmp_path / "out.npz", tmp_path / "out-link.npz"
    if not dangling:
        out.write_bytes(b"previous")
    os.symlink(out.name, out_link)
    status, _, stderr = _main(capsys, "fit-rotations", _inputs(tmp_path), "-o", out_link, *_CHUNK)
    assert status == 0, stderr
    assert os.path.islink(out_link) and len(np.load(out).files) == 9
    assert sorted(p for p in os.listdir(tmp_path) if p.startswith(".")) == []


def test_a_swallowed_interrupt_still_stops_the_rename(tmp_path, capsys, monkeypatch):
    # Ctrl-C while some code catches the KeyboardInterrupt it raises (as XLA's gc
    # callback does): the signal is real (raise_signal runs the installed handler),
    # the exception dropped; the previous OUT.npz must stay, with status 130.
    source = _inputs(tmp_path)
    previous = b"the previous OUT.npz"
    (tmp_path / "out.npz").write_bytes(previous)
    saved = fit_rotations._save

    def swallowing(file, arrays):
        saved(file, arrays)  # the whole new file, ready to be renamed
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass

    monkeypatch.setattr(fit_rotations, "_save", swallowing)
    handler = signal.getsignal(signal.SIGINT)
    status, _, stderr = _main(capsys, "fit-rotations", source, "-o", tmp_path / "out.npz", *_CHUNK)
    assert status == 130 and stderr.strip().splitlines()[-1] == "manifold-jax: interrupted", stderr
    assert (tmp_path / "out.npz").read_bytes() == previous
    assert sorted(os.listdir(tmp_path)) == ["in.npz", "out.npz"]
    # Reported once: the next run in this process writes, and the handler is restored.
    assert signal.getsignal(signal.SIGINT) is handler
    monkeypatch.undo()
    assert _main(capsys, "fit-rotations", source, "-o", tmp_path / "out.npz", *_CHUNK)[0] == 0
    assert len(np.load(tmp_path / "out.npz").files) == 9


def _partial(directory):
    return [name for name in os.listdir(directory) if name.endswith(".partial")]


@pytest.mark.slow
def test_a_real_interrupt_at_any_moment_of_main_leaves_the_previous_output(tmp_path):
    # SIGINT sent from here at several moments once main runs (its temporary file
    # exists): while reading, compiling, solving. Each must end with status 130, the
    # one line, the previous OUT.npz and no temporary file. (Before main, during the
    # package's own `import jax`, the interrupt is outside the CLI's reach: see
    # manifold_jax/_cli/_main.py.)
    source = _inputs(tmp_path, rows=2000)
    previous = b"the previous OUT.npz"
    environment = dict(os.environ, JAX_PLATFORMS="cpu", MANIFOLD_JAX_COMPILE_CACHE="off")
    # Several moments in the compile: there an interrupt left XLA work running, and
    # finalising the interpreter under it ended the process with SIGSEGV about half
    # the time (see `run_program`).
    for delay in (0.0, 0.5, 1.0, 1.5, 2.0, 2.5):
        (tmp_path / "out.npz").write_bytes(previous)
        process = subprocess.Popen(
            [sys.executable, "-m", "manifold_jax", "fit-rotations", source, "-o", tmp_path / "out.npz"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=environment,
        )
        try:
            deadline = time.monotonic() + 120
            while not _partial(tmp_path) and process.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(delay)
            assert process.poll() is None, f"the run ended before the interrupt at {delay} s: a larger input is needed"
            process.send_signal(signal.SIGINT)
            _, stderr = process.communicate(timeout=180)
        finally:
            process.kill()
        assert process.returncode == 130, (delay, stderr)
        assert stderr.strip().splitlines()[-1] == "manifold-jax: interrupted", (delay, stderr)
        assert (tmp_path / "out.npz").read_bytes() == previous, delay
        assert _partial(tmp_path) == [], delay
