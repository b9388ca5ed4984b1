"""The checker: names, units, the stationary-point rule and physics, ending in a runnable plan.

``check_file("scripts/swingup.chor")`` returns a :class:`CheckResult` with every diagnostic and,
for a valid script, the :class:`~dmdl.automaton.plan.Plan` the executor runs.
"""

from typing import TYPE_CHECKING, Any

from dmdl.checker.check import (
    CheckResult,
    ScriptFileError,
    check_bytes,
    check_file,
    check_script,
    check_source,
)

if TYPE_CHECKING:
    from dmdl.checker.fragment import check_fragment


def __getattr__(name: str) -> Any:
    # the REPL's fragment checker is imported when first asked for: `dmdl check` and
    # `dmdl run` start without it
    if name == "check_fragment":
        from dmdl.checker.fragment import check_fragment

        return check_fragment
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "CheckResult",
    "ScriptFileError",
    "check_bytes",
    "check_file",
    "check_fragment",
    "check_script",
    "check_source",
]
