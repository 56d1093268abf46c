"""Explicit, lazy re-exports for the package `__init__` files: each package names its public API once.

`lazy_exports(__name__, {"submodule": ("name", ...), ...})` returns the package's `__all__`, `__getattr__` and
`__dir__`; a public name is imported from its submodule on first use, so `import onepose_jax.<package>` stays
cheap (no JAX import for `onepose --help` or for the plain-Python `ops.files`) and each name has one home.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence


def lazy_exports(package: str, exports: Mapping[str, Sequence[str]]
                 ) -> tuple[list[str], Callable[[str], object], Callable[[], list[str]]]:
    """`(__all__, __getattr__, __dir__)` of `package` re-exporting `exports` = {submodule: names}."""
    home = {name: sub for sub, names in exports.items() for name in names}
    if len(home) != sum(len(names) for names in exports.values()):
        raise ValueError(f"{package}: a name is exported from two submodules")

    def __getattr__(name: str) -> object:
        if name not in home:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{home[name]}"), name)

    def __dir__() -> list[str]:
        return sorted(home)

    return sorted(home), __getattr__, __dir__
