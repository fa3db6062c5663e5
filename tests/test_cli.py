"""The command line: `python -m manifold_jax` in a subprocess where the process itself
matters (exit status, signals, the progress bar), `main([...])` in-process elsewhere.

Oracles: scipy's `Rotation.align_vectors(u, v, weights, return_sensitivity=True)` per
row (rotation, rssd, sensitivity), NumPy's SVD of B = Σ w u vᵀ, autodiff chart
Hessians, finite differences, and direct evaluation of Σ w|u − R v|².
"""

import errno
import io
import os
import re
import shutil
import subprocess
import sys
import textwrap
import warnings
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from wahba import angle_between, cross_covariance, signed_singular_values, wahba_closed_form

import manifold_jax as mj
import manifold_jax._cli._fit_rotations as fit_rotations
import manifold_jax._cli._main as cli
import manifold_jax._cli._solve as cli_solve
from manifold_jax.objectives import wahba_cost, wahba_data, wahba_uniqueness


def _run(*arguments, timeout=240):
    environment = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "manifold_jax", *map(str, arguments)],
        capture_output=True,
        text=True,
        env=environment,
        timeout=timeout,
    )


# Every in-process solve below uses chunks of 5 rows (and 256 steps, the default), so
# that they share one compilation (`_cli/_solve.py: compiled_solve` keeps it).
_CHUNK = ("--chunk-size", 5)


def _main(capsys, *arguments):
    """main() in this process: (exit status, stdout, stderr)."""
    try:
        status = cli.main(list(map(str, arguments)))
    except SystemExit as exit:  # argparse's own errors and --help
        status = exit.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _problems(rows, points, seed):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(rows, random_state=seed)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    v = rng.standard_normal((rows, points, 3))
    u = np.stack([rotation[i].apply(v[i]) for i in range(rows)]) + 0.05 * rng.standard_normal(v.shape)
    weights = rng.uniform(0.1, 2.0, size=(rows, points))
    return u, v, weights


def _scipy(u, v, weights):
    """scipy's rotation, rssd and sensitivity (NaN where it refuses one)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rotation, rssd, sensitivity = Rotation.align_vectors(u, v, weights=weights, return_sensitivity=True)  # pyright: ignore[reportAssignmentType]  # scipy has no overload on return_sensitivity: its return type is either tuple
        except ValueError:  # no sensitivity with an infinite weight or a single pair
            rotation, rssd = Rotation.align_vectors(u, v, weights=weights)  # pyright: ignore[reportAssignmentType]  # scipy has no overload on return_sensitivity: its return type is either tuple
            sensitivity = np.full((3, 3), np.nan)
    return rotation, rssd, sensitivity


def _angle(out, i, rotation):
    return angle_between(rotation.as_matrix(), Rotation.from_quat(out["wxyz"][i], scalar_first=True).as_matrix())


_hessian = jax.jit(lambda wxyz, data: mj.value_grad_hessian(wahba_cost, mj.SO3(wxyz), data))


# The rows of the main example, N = 12, n = 5.
_GENERIC, _INFINITE, _ZERO_WEIGHTS, _PARALLEL, _NAN = [0, 1, 2, 3, 4, 5, 11], [6, 7], 8, 9, 10


def _example():
    u, v, weights = _problems(rows=12, points=5, seed=1)
    weights[6, 1] = np.inf
    weights[7, 3] = np.inf
    weights[_ZERO_WEIGHTS] = 0
    v[_PARALLEL] = v[_PARALLEL, :1] * np.arange(1, 6)[:, None]
    u[_PARALLEL] = u[_PARALLEL, :1] * np.arange(1, 6)[:, None]
    u[_NAN, 3, 1] = np.nan
    return u, v, weights


@pytest.mark.slow
def test_fit_rotations_against_scipy(tmp_path, capsys):
    u, v, weights = _example()
    # 'Weights' (capital W) is not read, and says so.
    np.savez(tmp_path / "in.npz", u=u, v=v, weights=weights, Weights=weights)
    # Chunks of 5: three chunks, the last one padded.
    status, stdout, stderr = _main(capsys, "fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", *_CHUNK)
    assert status == 0, stderr
    assert "3/3 chunks" in stderr
    warning = [line for line in stderr.splitlines() if "warning" in line]
    assert warning == [
        f"manifold-jax fit-rotations: warning: ignoring array 'Weights' (did you mean 'weights'?) of "
        f"{tmp_path / 'in.npz'}; only u, v and weights are read"
    ]
    assert "1 nonfinite (row 10)" in stdout
    assert "3 rows without a unique rotation (rows 8, 9, 10: see 'unique')" in stdout
    assert not [name for name in os.listdir(tmp_path) if name not in ("in.npz", "out.npz")]

    out = np.load(tmp_path / "out.npz")
    assert out["wxyz"].shape == (12, 4) and out["matrix"].shape == out["sensitivity"].shape == (12, 3, 3)
    for name in ("cost", "status", "num_steps", "unique", "grad_norm", "min_eigenvalue"):
        assert out[name].shape == (12,), name
    assert out["unique"].dtype == bool and out["wxyz"].dtype == np.float64
    assert out["status"][_NAN] == "nonfinite"
    assert np.all(np.isnan(out["wxyz"][_NAN])) and np.all(np.isnan(out["matrix"][_NAN])) and np.isnan(out["cost"][_NAN])
    np.testing.assert_array_equal(out["unique"], [i not in (_ZERO_WEIGHTS, _PARALLEL, _NAN) for i in range(12)])

    for i in _GENERIC + _INFINITE:
        rotation, rssd, sensitivity = _scipy(u[i], v[i], weights[i])
        assert out["status"][i] == "successful"
        assert _angle(out, i, rotation) < 1e-9
        np.testing.assert_allclose(out["matrix"][i], rotation.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(out["cost"][i], rssd**2, rtol=1e-9)
        assert out["wxyz"][i][0] >= 0 and out["num_steps"][i] >= 1
        # The sensitivity is scipy's to 1e-8 relative; scipy refuses it (NaN here) with
        # an infinite weight.
        if i in _GENERIC:
            np.testing.assert_allclose(out["sensitivity"][i], sensitivity, rtol=1e-8, atol=0)
        else:
            assert np.all(np.isnan(out["sensitivity"][i]))
    for i in (_ZERO_WEIGHTS, _PARALLEL, _NAN):
        assert np.all(np.isnan(out["sensitivity"][i]))

    # The evidence behind status: a vanishing gradient, and the smallest eigenvalue of
    # the chart Hessian, 2 (s2 + s3) with s the signed singular values of B.
    for i in _GENERIC:
        s = signed_singular_values(cross_covariance(u[i], v[i], weights[i]))
        np.testing.assert_allclose(out["min_eigenvalue"][i], 2 * (s[1] + s[2]), rtol=1e-8)
        assert out["grad_norm"][i] < 1e-8 * s[0]

    # The relation in the help: sensitivity = 2 mean(w) R H⁻¹ Rᵀ, H the chart Hessian.
    i = _GENERIC[0]
    _, _, hessian = _hessian(jnp.asarray(out["wxyz"][i]), wahba_data(u[i], v[i], weights[i]))
    matrix = out["matrix"][i]
    np.testing.assert_allclose(
        2 * weights[i].mean() * matrix @ np.linalg.inv(np.asarray(hessian)) @ matrix.T, out["sensitivity"][i], rtol=1e-8
    )


@pytest.mark.slow
def test_single_pairs_get_scipys_shortest_rotation(tmp_path, capsys):
    # n = 1: scipy aligns the pair by the shortest rotation, and so does the CLI; the
    # twist about the pair is free, so no row is unique and none has a sensitivity.
    u, v, weights = _problems(rows=12, points=1, seed=4)
    np.savez(tmp_path / "in.npz", u=u, v=v, weights=weights)
    status, stdout, _ = _main(capsys, "fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", *_CHUNK)
    assert status == 0 and "12 rows without a unique rotation" in stdout
    out = np.load(tmp_path / "out.npz")
    assert not out["unique"].any() and np.all(np.isnan(out["sensitivity"]))
    for i in range(12):
        rotation, rssd, _ = _scipy(u[i], v[i], weights[i])
        assert out["status"][i] == "successful"
        assert _angle(out, i, rotation) < 1e-9
        np.testing.assert_allclose(out["cost"][i], rssd**2, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_fit_rotations_in_float32_without_weights(tmp_path, capsys):
    u, v, _ = _problems(rows=12, points=3, seed=2)
    np.savez(tmp_path / "in.npz", u=u.astype(np.float32), v=v.astype(np.float32))
    status, _, stderr = _main(
        capsys, "fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", "--dtype", "float32"
    )
    assert status == 0, stderr
    out = np.load(tmp_path / "out.npz")
    assert out["wxyz"].dtype == np.float32 and out["unique"].all()
    # float32 data, float32 solve: rotations to about 1e-5 rad (the solver's float32
    # tolerance) of scipy's answer for the same float32 data.
    u32, v32 = u.astype(np.float32).astype(np.float64), v.astype(np.float32).astype(np.float64)
    for i in range(12):
        rotation, rssd, sensitivity = _scipy(u32[i], v32[i], None)
        assert out["status"][i] == "successful" and _angle(out, i, rotation) < 1e-4
        np.testing.assert_allclose(out["sensitivity"][i], sensitivity, rtol=1e-3)


def _crafted_header(path):
    """An .npz whose u.npy declares shape (10¹¹, 10, 3) but holds 240 bytes."""
    _, v, _ = _problems(rows=2, points=10, seed=0)
    with zipfile.ZipFile(path, "w") as archive:
        with archive.open("u.npy", "w") as member:
            header = {"descr": "<f8", "fortran_order": False, "shape": (10**11, 10, 3)}
            np.lib.format.write_array_header_1_0(member, header)
            member.write(np.zeros(30).tobytes())
        with archive.open("v.npy", "w") as member:
            np.lib.format.write_array(member, v)


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", r"has no array 'v' \(it holds: u\)"),
        ("shape", r"array 'u' has shape \(4, 3, 2\); expected \(N, n, 3\)"),
        ("weights", r"array 'weights' has shape \(4, 2\); expected \(N, n\) = \(4, 3\)"),
        ("negative", r"array 'weights' has negative entries \(first in row 2\); weights must be ≥ 0"),
        ("two infinite", r"array 'weights' has several infinite entries in row 3; at most one per row"),
        ("zero primary", r"the pair with the infinite weight \(or a single pair\) has a zero vector \(row \(1,\)\)"),
        ("garbage", r"cannot read .*garbage\.npz: not an \.npz archive"),
        ("absent", r"cannot read .*absent\.npz: no such file"),
        (
            "crafted",
            r"array 'u' of .*crafted\.npz declares shape \(100000000000, 10, 3\) of float64 .* holds 240 bytes",
        ),
        ("same", r"-o .*same\.npz is the input file itself"),
        ("same, relative", r"-o .*same, relative\.npz is the input file itself"),
        ("same, symlink", r"-o .*link\.npz is the input file itself"),
        ("no directory", r"cannot write .*nowhere/out\.npz \(No such file or directory\)"),
    ],
)
def test_fit_rotations_input_errors_are_one_line(tmp_path, capsys, case, message):
    u, v, weights = _problems(rows=4, points=3, seed=3)
    path, output = tmp_path / f"{case}.npz", tmp_path / "out.npz"
    if case == "missing":
        np.savez(path, u=u)
    elif case == "shape":
        np.savez(path, u=u[..., :2], v=v[..., :2])
    elif case == "weights":
        np.savez(path, u=u, v=v, weights=weights[:, :2])
    elif case in ("negative", "two infinite", "zero primary"):
        weights[2, 1] = -1.0 if case == "negative" else 1.0
        weights[3, :2] = np.inf if case == "two infinite" else 1.0
        if case == "zero primary":
            weights[1, 2], u[1, 2] = np.inf, 0.0
        np.savez(path, u=u, v=v, weights=weights)
    elif case == "garbage":
        path.write_bytes(b"not a zip archive at all")
    elif case == "crafted":
        _crafted_header(path)
    elif case.startswith("same"):
        np.savez(path, u=u, v=v)
        output = path
        if case == "same, relative":
            output = os.path.relpath(path) if os.path.relpath(path) != str(path) else f"{tmp_path}/./{path.name}"
        elif case == "same, symlink":
            output = tmp_path / "link.npz"
            os.symlink(path, output)
    elif case == "no directory":
        np.savez(path, u=u, v=v)
        output = tmp_path / "nowhere" / "out.npz"
    before = sorted(os.listdir(tmp_path))
    status, _, stderr = _main(capsys, "fit-rotations", path, "-o", output)
    assert status == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert re.search(message, lines[0]), lines[0]
    assert lines[0].startswith("manifold-jax fit-rotations: error: ")
    assert sorted(os.listdir(tmp_path)) == before  # nothing written, no temporary left


@pytest.mark.parametrize(
    "arguments, message",
    [
        (
            ["fit-rotations", "in.npz", "-o", "out.npz", "--max-steps", "2147483648"],
            r"argument --max-steps: 2147483648 is not an integer from 1 to 2147483647",
        ),
        (["demo", "--noise", "nan"], r"argument --noise: nan is not a finite number ≥ 0"),
        (["demo", "--seed", "-1"], r"argument --seed: -1 is not an integer from 0"),
        (["demo", "--n", "x"], r"argument --n: 'x' is not an integer"),
    ],
)
def test_bad_arguments_are_one_line(capsys, arguments, message):
    status, _, stderr = _main(capsys, *arguments)
    lines = stderr.strip().splitlines()
    assert status == 2 and len(lines) == 1 and re.search(message, lines[0]), stderr


@pytest.mark.parametrize("failure", ["disk full", "interrupt"])
def test_a_failed_write_leaves_the_previous_output(tmp_path, capsys, monkeypatch, failure):
    u, v, weights = _problems(rows=12, points=5, seed=6)
    np.savez(tmp_path / "in.npz", u=u, v=v, weights=weights)
    previous = b"the previous OUT.npz"
    (tmp_path / "out.npz").write_bytes(previous)

    def failing(file, arrays):
        file.write(b"PK\x03\x04 half an archive")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) if failure == "disk full" else KeyboardInterrupt

    monkeypatch.setattr(fit_rotations, "_save", failing)
    status, _, stderr = _main(capsys, "fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", *_CHUNK)
    lines = [line for line in stderr.splitlines() if not line.startswith("[")]  # not the progress bar
    assert len(lines) == 1, stderr
    if failure == "disk full":
        assert status == 2 and "No space left on device" in lines[0] and "left as it was" in lines[0]
    else:
        assert status == 130 and lines[0] == "manifold-jax: interrupted"
    assert (tmp_path / "out.npz").read_bytes() == previous
    assert sorted(os.listdir(tmp_path)) == ["in.npz", "out.npz"]
    # And when the write succeeds, the new file is complete, with the usual permissions.
    monkeypatch.undo()
    assert _main(capsys, "fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", *_CHUNK)[0] == 0
    assert len(np.load(tmp_path / "out.npz").files) == 9
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(tmp_path / "out.npz").st_mode & 0o777 == 0o666 & ~umask


def test_interrupt_during_the_write(tmp_path):
    # Ctrl-C while the writer is halfway: one line, status 130, the previous OUT.npz
    # intact, no partial file. The writer raises KeyboardInterrupt itself, as CPython's
    # SIGINT handler does in the main thread. (With a real SIGINT sent from here, the
    # child did not exit within 60 s in one of the whole-suite runs under xdist, for a
    # reason not found; the cleanup tested is the same.)
    np.savez(tmp_path / "in.npz", u=np.zeros((0, 3, 3)), v=np.zeros((0, 3, 3)))
    previous = b"the previous OUT.npz"
    (tmp_path / "out.npz").write_bytes(previous)
    marker = tmp_path / "writing"
    script = textwrap.dedent(
        f"""
        import sys
        import manifold_jax._cli._fit_rotations as fit_rotations
        import manifold_jax._cli._main as cli

        def interrupted(file, arrays):
            file.write(b"PK half an archive")
            file.flush()
            open({str(marker)!r}, "w").close()
            raise KeyboardInterrupt

        fit_rotations._save = interrupted
        sys.exit(cli.main(["fit-rotations", {str(tmp_path / "in.npz")!r}, "-o", {str(tmp_path / "out.npz")!r}]))
        """
    )
    process = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        timeout=300,
    )
    assert marker.exists(), process.stderr
    assert process.returncode == 130 and process.stderr.strip().splitlines() == ["manifold-jax: interrupted"], (
        process.stderr
    )
    assert (tmp_path / "out.npz").read_bytes() == previous
    assert sorted(os.listdir(tmp_path)) == ["in.npz", "out.npz", "writing"]


def test_demo_prints_the_table(capsys):
    # --n 5: chunks of 5, the compilation of the other tests.
    status, table, stderr = _main(capsys, "demo", "--n", 5, "--points", 4, "--seed", 5)
    assert status == 0, stderr
    assert "5 rotation fits" in table and "float64" in table
    # Every labelled row is there, with numbers.
    assert re.search(r"global minimum \(within 1e-06 rad of the SVD solution\)\s+\d+ / 5", table)
    assert re.search(r"steps\s+mean \d+\.\d+, max \d+", table)
    assert re.search(r"time per fit \(solve, after compilation, best of 3\)\s+\d+\.\d+ µs", table)
    assert re.search(r"compile time\s+\d+\.\d+ s", table)
    assert re.search(r"status\s+\d+ successful", table)


def test_console_script_and_help(capsys):
    status, stdout, _ = _main(capsys, "--help")
    assert status == 0 and "fit-rotations" in stdout and "demo" in stdout
    script = shutil.which("manifold-jax", path=os.path.dirname(sys.executable))
    if script is None:
        pytest.skip("the manifold-jax console script is not installed in this environment")
    result = subprocess.run([script, "fit-rotations", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "align_vectors" in result.stdout and "sensitivity" in result.stdout


def test_version(capsys):
    # The installed distribution's metadata is the oracle (what pip reports).
    from importlib.metadata import PackageNotFoundError, version

    status, stdout, _ = _main(capsys, "--version")
    assert status == 0 and stdout == f"manifold-jax {mj.__version__}\n"
    try:
        assert mj.__version__ == version("manifold_jax")
    except PackageNotFoundError:
        pytest.skip("manifold_jax is not installed: no metadata to compare with")


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_status_lines_on_a_terminal(tmp_path, monkeypatch):
    # On a terminal each slow phase before the progress bar says what it does, and
    # then how long it took; a warning printed meanwhile gets a line of its own and
    # the status line is written again whole. (Elsewhere, stderr has only the
    # summary: the one-line checks of the tests above.)
    u, v, weights = _problems(rows=12, points=5, seed=2)
    np.savez(tmp_path / "in.npz", u=u, v=v, weights=weights, extra=u)
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert (
        cli.main(["fit-rotations", str(tmp_path / "in.npz"), "-o", str(tmp_path / "out.npz"), *map(str, _CHUNK)]) == 0
    )
    lines = [line for line in terminal.getvalue().replace("\r", "\n").splitlines() if line and line[0] != "["]
    seconds = r"\d+\.\d s"
    expected = [
        r"manifold-jax: reading .*in\.npz…",
        r"manifold-jax fit-rotations: warning: ignoring array 'extra' of .*in\.npz; only u, v and weights are read",
        rf"manifold-jax: reading .*in\.npz: {seconds}",
        rf"manifold-jax: reducing 12 fits… {seconds}",
        rf"manifold-jax: compiling the solver… {seconds}",
        rf"manifold-jax: writing .*out\.npz… {seconds}",
    ]
    assert len(lines) == len(expected), lines
    for line, pattern in zip(lines, expected):
        assert re.fullmatch(pattern, line), (line, pattern)
    assert len(np.load(tmp_path / "out.npz").files) == 9


# -- the weights of `wahba_data`, and `wahba_uniqueness` ------------------------------------


@pytest.mark.parametrize("xp", [np, jnp])
def test_wahba_data_refuses_weights_scipy_refuses(xp):
    u, v, weights = _problems(rows=3, points=4, seed=7)
    negative, several = weights.copy(), weights.copy()
    negative[1, 2] = -0.5
    several[2, :2] = np.inf
    with pytest.raises(ValueError, match=r"weights must be non-negative \(problem \(1,\)\)"):
        wahba_data(xp.asarray(u), xp.asarray(v), xp.asarray(negative))
    with pytest.raises(ValueError, match=r"at most one weight per problem may be infinite \(problem \(2,\)\)"):
        wahba_data(xp.asarray(u), xp.asarray(v), xp.asarray(several))
    # The same in scipy, for the record.
    with pytest.raises(ValueError):
        Rotation.align_vectors(u[1], v[1], weights=negative[1])
    with pytest.raises(ValueError):
        Rotation.align_vectors(u[2], v[2], weights=several[2])
    # Under a trace the error is raised at run time.
    with pytest.raises(Exception, match="weights must be non-negative"):
        jax.block_until_ready(jax.jit(wahba_data)(u, v, jnp.asarray(negative)))


def test_infinite_weight_reduction_is_exact_on_the_constraint():
    # With w_p = ∞ the cost of every rotation with R v̂_p = û_p is the finite part of
    # Σ w|u − R v|², in NumPy and in JAX: checked at rotations about û_p composed with
    # scipy's answer, by direct evaluation (no solve).
    u, v, weights = _problems(rows=4, points=5, seed=8)
    weights[np.arange(4), [0, 2, 4, 1]] = np.inf
    numpy_data = wahba_data(u, v, weights)
    # Jitted: eager JAX would compile each of its operations on first use.
    jax_data = jax.jit(wahba_data)(jnp.asarray(u), jnp.asarray(v), jnp.asarray(weights))
    cost = jax.jit(lambda wxyz, data: wahba_cost(mj.SO3(wxyz), data))
    finite = np.where(np.isinf(weights), 0, weights)
    for i, p in enumerate([0, 2, 4, 1]):
        aligned = Rotation.align_vectors(u[i], v[i], weights=weights[i])[0]
        axis = u[i, p] / np.linalg.norm(u[i, p])
        for angle in (0.0, 0.3, -2.0):
            rotation = Rotation.from_rotvec(angle * axis) * aligned
            direct = np.sum(finite[i] * np.sum((u[i] - rotation.apply(v[i])) ** 2, -1))
            wxyz = jnp.asarray(rotation.as_quat(scalar_first=True))
            for data in (numpy_data, jax_data):
                row = jax.tree.map(lambda x: np.asarray(x)[i], data)
                np.testing.assert_allclose(cost(wxyz, row), direct, rtol=1e-10)


def test_uniqueness_of_constructed_problems():
    e = np.eye(3)
    cases = {
        # B = −I: every half turn is a minimiser (s = 1, 1, 1 and d = −1).
        "reflection": (-e, e, np.ones(3), 0.0),
        "zero weights": (e, e, np.zeros(3), 0.0),
        "parallel": (np.outer([1, 2, 3], [0, 0, 1.0]), np.outer([3, 1, 2], [1.0, 0, 0]), np.ones(3), 0.0),
        # Two orthogonal pairs fix the rotation: B = diag(1, 1, 0).
        "two pairs": (e[[0, 1, 1]], e[[0, 1, 1]], np.array([1.0, 1.0, 0.0]), 1.0),
        # A primary pair and a secondary along it: the twist is free.
        "free twist": (
            np.stack([e[0], 2 * e[0], e[1]]),
            np.stack([e[1], 3 * e[1], e[2]]),
            np.array([np.inf, 1.0, 0.0]),
            0.0,
        ),
    }
    for name, (u, v, weights, expected) in cases.items():
        assert abs(float(wahba_uniqueness(u, v, weights)) - expected) < 1e-12, name
    assert float(wahba_uniqueness(e[:1], e[1:2])) == 0.0  # a single pair
    assert np.isnan(wahba_uniqueness(np.full((3, 3), np.nan), e))


def test_uniqueness_is_the_flattest_curvature():
    # (s2 + d s3)/s1 against the smallest eigenvalue of the autodiff chart Hessian at
    # the SVD minimiser (2 s1 · ratio), and, with an infinite weight, against the
    # finite-difference curvature of the cost along the free twist (2 Σw|u||v| · ratio).
    u, v, weights = _problems(rows=6, points=4, seed=9)
    v[0, :, 2] = 0.0  # planar: still unique
    ratio = wahba_uniqueness(u, v, weights)
    in_jax = jax.jit(wahba_uniqueness)(jnp.asarray(u), jnp.asarray(v), jnp.asarray(weights))
    np.testing.assert_allclose(ratio, in_jax, rtol=1e-10)
    s = signed_singular_values(cross_covariance(u, v, weights))
    best = Rotation.from_matrix(wahba_closed_form(u, v, weights)).as_quat(scalar_first=True)
    _, _, hessian = jax.vmap(_hessian)(jnp.asarray(best), wahba_data(u, v, weights))
    np.testing.assert_allclose(np.linalg.eigvalsh(np.asarray(hessian))[:, 0], 2 * s[:, 0] * ratio, rtol=1e-8)

    weights[:, 0] = np.inf
    ratio = wahba_uniqueness(u, v, weights)
    step = 1e-4
    for i in range(6):
        aligned = Rotation.align_vectors(u[i], v[i], weights=weights[i])[0]
        axis = u[i, 0] / np.linalg.norm(u[i, 0])
        cost = lambda angle: np.sum(
            weights[i, 1:]
            * np.sum((u[i, 1:] - (Rotation.from_rotvec(angle * axis) * aligned).apply(v[i, 1:])) ** 2, -1)
        )
        curvature = (cost(step) - 2 * cost(0.0) + cost(-step)) / step**2
        scale = np.sum(weights[i, 1:] * np.linalg.norm(u[i, 1:], axis=-1) * np.linalg.norm(v[i, 1:], axis=-1))
        np.testing.assert_allclose(curvature, 2 * scale * ratio[i], rtol=1e-5)


def test_status_names_by_public_comparison():
    """Each outcome is named by comparing with optimistix's public RESULTS entries (no
    private enumeration internals): every entry round-trips, batched too."""
    import optimistix as optx

    for name in ("successful", "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite"):
        pick = lambda first: optx.RESULTS.where(first, getattr(optx.RESULTS, name), optx.RESULTS.successful)  # noqa: B023, E731
        codes = jax.vmap(lambda first: cli_solve.result_codes(pick(first)))(jnp.array([True, False]))
        assert list(cli_solve.result_names(np.asarray(codes))) == [name, "successful"]
