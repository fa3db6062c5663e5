"""jaxlie's and scipy's objects, recognised without importing either library.

Neither library is a dependency. A jaxlie group element is recognised by the module
its class comes from (`jaxlie.…`), so that recognising one never imports jaxlie, and
each library is imported only inside the method that builds one of its objects
(`SO3.as_scipy`, `SO3.as_jaxlie`, `SE3.as_jaxlie`): a user without it pays nothing.
The conversions are the points' own methods; `_interop.py`, above the points, uses
them to let the solvers start from jaxlie objects.
"""

from types import ModuleType
from typing import Any

_GROUPS = ("SO3", "SE3", "SO2", "SE2")


def jaxlie_group(x: Any) -> str | None:
    """`"SO3"`, `"SE3"`, `"SO2"` or `"SE2"` when `x` is an instance of that jaxlie group
    (or of a subclass), otherwise `None`; by class module, without importing jaxlie."""
    for cls in type(x).__mro__:
        if cls.__name__ in _GROUPS and cls.__module__.partition(".")[0] == "jaxlie":
            return cls.__name__
    return None


def is_jaxlie(x: Any) -> bool:
    """Whether `x` is a jaxlie group element: a leaf when converting a pytree."""
    return jaxlie_group(x) is not None


def refuse_unless_jaxlie(name: str, group: str, x: Any) -> None:
    """A `TypeError` naming `name` unless `x` is a jaxlie element of `group`."""
    if jaxlie_group(x) != group:
        raise TypeError(f"{name} needs a jaxlie.{group}; got {type(x).__name__}.")


def import_jaxlie() -> ModuleType:
    """jaxlie, or an `ImportError` that says how to install it."""
    try:
        import jaxlie
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError("as_jaxlie needs jaxlie: pip install jaxlie") from error
    return jaxlie
