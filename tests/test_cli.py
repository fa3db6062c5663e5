"""The command line, run as a user runs it: `python -m manifold_jax` in a subprocess.

Oracle: scipy's `Rotation.align_vectors(u, v, weights)` per row, and a direct NumPy
evaluation of Σ w|u − R v|².
"""

import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def _run(*arguments, timeout=240):
    environment = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "manifold_jax", *map(str, arguments)],
        capture_output=True, text=True, env=environment, timeout=timeout,
    )


def _problems(rows, points, seed):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(rows, random_state=seed)
    v = rng.standard_normal((rows, points, 3))
    u = np.stack([rotation[i].apply(v[i]) for i in range(rows)]) + 0.05 * rng.standard_normal(v.shape)
    weights = rng.uniform(0.1, 2.0, size=(rows, points))
    return u, v, weights


def _check_rows(u, v, weights, out, rows, angle_tolerance):
    for i in rows:
        assert out["status"][i] == "successful"
        expected, _ = Rotation.align_vectors(u[i], v[i], weights=weights[i])
        fitted = Rotation.from_quat(out["wxyz"][i], scalar_first=True)
        assert (expected.inv() * fitted).magnitude() < angle_tolerance
        np.testing.assert_allclose(out["matrix"][i], fitted.as_matrix(), atol=10 * angle_tolerance)
        direct = np.sum(weights[i] * np.sum((u[i] - v[i] @ out["matrix"][i].astype(np.float64).T) ** 2, -1))
        np.testing.assert_allclose(out["cost"][i], direct, rtol=1e-6)
        assert out["wxyz"][i][0] >= 0 and out["num_steps"][i] >= 1


def test_fit_rotations_flags_nan_rows_and_fits_the_rest(tmp_path):
    u, v, weights = _problems(rows=8, points=5, seed=1)
    u[2, 3, 1] = np.nan
    weights[5, 0] = np.inf
    np.savez(tmp_path / "in.npz", u=u, v=v, weights=weights)
    # Chunks of 3: three chunks, the last one padded.
    result = _run("fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", "--chunk-size", 3)
    assert result.returncode == 0, result.stderr
    out = np.load(tmp_path / "out.npz")
    assert out["wxyz"].shape == (8, 4) and out["matrix"].shape == (8, 3, 3)
    assert out["cost"].shape == out["status"].shape == out["num_steps"].shape == (8,)
    assert out["wxyz"].dtype == np.float64
    for bad in (2, 5):
        assert out["status"][bad] == "nonfinite"
        assert np.all(np.isnan(out["wxyz"][bad])) and np.all(np.isnan(out["matrix"][bad])) and np.isnan(out["cost"][bad])
    _check_rows(u, v, weights, out, [0, 1, 3, 4, 6, 7], angle_tolerance=1e-9)
    # The summary paragraph and the progress bar over the three chunks.
    assert "6 successful, 2 nonfinite (rows 2, 5)" in result.stdout
    assert "3/3 chunks" in result.stderr and "Traceback" not in result.stderr


def test_fit_rotations_in_float32_without_weights(tmp_path):
    u, v, _ = _problems(rows=4, points=3, seed=2)
    np.savez(tmp_path / "in.npz", u=u.astype(np.float32), v=v.astype(np.float32))
    result = _run("fit-rotations", tmp_path / "in.npz", "-o", tmp_path / "out.npz", "--dtype", "float32")
    assert result.returncode == 0, result.stderr
    out = np.load(tmp_path / "out.npz")
    assert out["wxyz"].dtype == np.float32
    # float32 data, float32 solve: rotations to about 1e-5 rad (the solver's float32
    # tolerance) of the float64 answer for the same float32 data.
    u32, v32 = u.astype(np.float32).astype(np.float64), v.astype(np.float32).astype(np.float64)
    _check_rows(u32, v32, np.ones(u.shape[:2]), out, range(4), angle_tolerance=1e-4)


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", r"has no array 'v' \(it holds: u\)"),
        ("shape", r"array 'u' has shape \(4, 3, 2\); expected \(N, n, 3\)"),
        ("weights", r"array 'weights' has shape \(4, 2\); expected \(N, n\) = \(4, 3\)"),
        ("garbage", r"cannot read .*garbage\.npz: not an \.npz archive"),
        ("absent", r"cannot read .*absent\.npz: no such file"),
    ],
)
def test_fit_rotations_input_errors_are_one_line(tmp_path, case, message):
    u, v, weights = _problems(rows=4, points=3, seed=3)
    path = tmp_path / f"{case}.npz"
    if case == "missing":
        np.savez(path, u=u)
    elif case == "shape":
        np.savez(path, u=u[..., :2], v=v[..., :2])
    elif case == "weights":
        np.savez(path, u=u, v=v, weights=weights[:, :2])
    elif case == "garbage":
        path.write_bytes(b"not a zip archive at all")
    result = _run("fit-rotations", path, "-o", tmp_path / "out.npz", timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert re.search(message, lines[0]), lines[0]
    assert lines[0].startswith("manifold-jax fit-rotations: error: ")
    assert not (tmp_path / "out.npz").exists()


def test_demo_prints_the_table():
    result = _run("demo", "--n", 40, "--points", 4, "--seed", 5)
    assert result.returncode == 0, result.stderr
    table = result.stdout
    assert "40 rotation fits" in table and "float64" in table
    # Every labelled row is there, with numbers.
    assert re.search(r"global minimum \(within 1e-06 rad of the SVD solution\)\s+\d+ / 40", table)
    assert re.search(r"steps\s+mean \d+\.\d+, max \d+", table)
    assert re.search(r"time per fit \(solve, after compilation, best of 3\)\s+\d+\.\d+ µs", table)
    assert re.search(r"compile time\s+\d+\.\d+ s", table)
    assert re.search(r"status\s+\d+ successful", table)


def test_console_script_and_help():
    result = _run("--help", timeout=60)
    assert result.returncode == 0 and "fit-rotations" in result.stdout and "demo" in result.stdout
    script = shutil.which("manifold-jax", path=os.path.dirname(sys.executable))
    if script is None:
        pytest.skip("the manifold-jax console script is not installed in this environment")
    result = subprocess.run([script, "fit-rotations", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "align_vectors" in result.stdout
