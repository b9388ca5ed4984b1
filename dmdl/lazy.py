"""Package attributes imported on first use (the fast start): one ``__getattr__`` for them all."""

from __future__ import annotations

__all__ = ["lazy_getattr"]

from collections.abc import Callable, Mapping
from typing import Any


def lazy_getattr(package: str, names: Mapping[str, str], namespace: dict[str, Any]) -> Callable[[str], Any]:
    """A module ``__getattr__`` (PEP 562) for ``package``: ``names`` maps an attribute to the
    module that defines it, imported when the attribute is first asked for and then kept in the
    package's ``namespace`` (its ``globals()``), so later lookups cost nothing."""

    def __getattr__(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        # __import__, not importlib.import_module: the interpreter's own import path, which
        # `python -X importtime` reports like any import statement
        value = getattr(__import__(module, fromlist=(name,)), name)
        namespace[name] = value
        return value

    return __getattr__
