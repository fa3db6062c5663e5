"""The package's layers: each subpackage imports only from the layers below it.

    _numerics  <  _manifolds  <  _solver  <  _problems  <  _io  <  _cli

and the public faces (`__init__`, `manifold`, `losses`, `objectives`, `g2o`,
`__main__`) only re-export: they hold no function or class of their own, and no
module inside a layer imports a face. Read from the source with `ast`, so a lazy
import inside a function counts as much as one at the top.
"""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "manifold_jax"
LAYERS = ["_version", "_numerics", "_manifolds", "_solver", "_problems", "_io", "_cli"]
FACES = ["__init__", "__main__", "manifold", "losses", "objectives", "g2o"]


def _layer(module: str) -> str:
    """The layer of a module given by its path inside the package ("_solver._newton")."""
    return module.split(".")[0]


def _imports(path: pathlib.Path) -> list[tuple[int, str]]:
    """(line, imported module inside the package) for every import in `path`."""
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    package = list(parts[:-1])  # the subpackage the file is in; [] at the top
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            base = package[: len(package) - (node.level - 1)]
            target = [*base, *(node.module.split(".") if node.module else [])]
            if target:
                found.append((node.lineno, ".".join(target)))
            else:  # `from . import x`: each name is a module of the package itself
                found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [(node.lineno, n.removeprefix("manifold_jax.")) for n in names if n.startswith("manifold_jax.")]
    return found


def _layer_files() -> list[pathlib.Path]:
    return [p for p in sorted(PACKAGE.rglob("*.py")) if p.parent != PACKAGE or p.stem not in FACES]


@pytest.mark.parametrize("path", _layer_files(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_import_points_back_up(path):
    own = _layer(".".join(path.relative_to(PACKAGE).with_suffix("").parts))
    assert own in LAYERS, f"{path.relative_to(PACKAGE)} is in no layer of {LAYERS}: add it to the drawing"
    for line, module in _imports(path):
        layer = _layer(module)
        assert layer not in FACES, f"{path.name}:{line} imports the public face {module}; import its layer instead"
        assert layer in LAYERS, f"{path.name}:{line} imports {module}, which is in no layer"
        assert LAYERS.index(layer) <= LAYERS.index(own), (
            f"{path.relative_to(PACKAGE)}:{line} imports {module}: {layer} is above {own}"
        )


@pytest.mark.parametrize("face", FACES)
def test_public_faces_only_reexport(face):
    tree = ast.parse((PACKAGE / f"{face}.py").read_text())
    defined = [n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))]
    assert not defined, f"manifold_jax/{face}.py defines {defined}: move them into a layer and re-export"
