"""The checker: names, units, the stationary-point rule and physics, ending in a runnable plan.

``check_file("scripts/swingup.chor")`` returns a :class:`CheckResult` with every diagnostic and,
for a valid script, the :class:`~dmdl.automaton.plan.Plan` the executor runs.
"""

from typing import TYPE_CHECKING

from dmdl.lazy import lazy_getattr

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

# imported when first asked for: a kept verdict (dmdl.checker.verdicts) answers `dmdl check`
# without the checker, and `dmdl check`/`dmdl run` start without the REPL's fragment checker
_LAZY = {**{name: "dmdl.checker.check" for name in ("CheckResult", "ScriptFileError", "check_bytes", "check_file",
                                                      "check_script", "check_source")},
         "check_fragment": "dmdl.checker.fragment"}
__getattr__ = lazy_getattr(__name__, _LAZY, globals())


__all__ = [
    "CheckResult",
    "ScriptFileError",
    "check_bytes",
    "check_file",
    "check_fragment",
    "check_script",
    "check_source",
]
