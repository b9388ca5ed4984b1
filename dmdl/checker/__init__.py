"""The checker: names, units, the stationary-point rule and physics, ending in a runnable plan.

``check_file("scripts/swingup.chor")`` returns a :class:`CheckResult` with every diagnostic and,
for a valid script, the :class:`~dmdl.automaton.plan.Plan` the executor runs.
"""

from dmdl.checker.check import (
    CheckResult,
    ScriptFileError,
    check_bytes,
    check_file,
    check_script,
    check_source,
)
from dmdl.checker.fragment import check_fragment

__all__ = [
    "CheckResult",
    "ScriptFileError",
    "check_bytes",
    "check_file",
    "check_fragment",
    "check_script",
    "check_source",
]
