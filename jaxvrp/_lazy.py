"""Public names loaded on first use, so that `import jaxvrp` (and `jaxvrp --help`) does
not import JAX, Flax or orbax until something needs them.

A package lists its public names once, as ordinary imports in an `if TYPE_CHECKING:`
block of its `__init__.py` (type checkers, IDEs and the API reference read them there);
`attach` reads that block and returns the module's `__getattr__` and `__dir__` (its
`__all__` stays a literal list, for the tools that read it): each name is imported from
its module when it is first used, and a subpackage or module of the package is imported
on first use of its name too.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path


def _exports(init_file: str) -> dict[str, str]:
    """{name: module} of the imports in the `if TYPE_CHECKING:` block of `init_file`."""
    tree = ast.parse(Path(init_file).read_text(encoding="utf-8"))
    out: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                if isinstance(imp, ast.ImportFrom) and imp.module is not None:
                    out |= {a.asname or a.name: imp.module for a in imp.names}
    return out


def attach(package: str, init_file: str) -> tuple[Callable, Callable]:
    """(`__getattr__`, `__dir__`) of the package `package` whose
    `__init__.py` is `init_file`."""
    where = _exports(init_file)

    def __getattr__(name: str):  # noqa: N807 (the module hook's name)
        if name in where:
            value = getattr(importlib.import_module(where[name]), name)
        elif not name.startswith("__") and importlib.util.find_spec(f"{package}.{name}"):
            value = importlib.import_module(f"{package}.{name}")
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        setattr(sys.modules[package], name, value)  # later uses skip this hook
        return value

    def __dir__() -> list[str]:  # noqa: N807
        return sorted(set(vars(sys.modules[package])) | set(where))

    return __getattr__, __dir__
