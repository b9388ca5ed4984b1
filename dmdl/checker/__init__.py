"""The checker: names, units, the stationary-point rule and physics, ending in a runnable plan.

``check_file("scripts/swingup.chor")`` returns a :class:`CheckResult` with every diagnostic and,
for a valid script, the :class:`~dmdl.automaton.plan.Plan` the executor runs.
"""

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dmdl.checker.check import (
        CheckResult,
        ScriptFileError,
        check_bytes,
        check_file,
        check_script,
        check_source,
    )
    from dmdl.checker.fragment import check_fragment

_FROM_CHECK = frozenset({"CheckResult", "ScriptFileError", "check_bytes", "check_file", "check_script", "check_source"})


def __getattr__(name: str) -> Any:
    # imported when first asked for: a kept verdict (dmdl.checker.verdicts) answers `dmdl check`
    # without the checker, and `dmdl check`/`dmdl run` start without the REPL's fragment checker
    if name in _FROM_CHECK:
        from dmdl.checker import check

        value = getattr(check, name)
    elif name == "check_fragment":
        from dmdl.checker.fragment import check_fragment as value
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


__all__ = [
    "CheckResult",
    "ScriptFileError",
    "check_bytes",
    "check_file",
    "check_fragment",
    "check_script",
    "check_source",
]
