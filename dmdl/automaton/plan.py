"""The executable form of a checked script: a flat string of atom uses with their laws.

The checker (:mod:`dmdl.checker`) resolves names, expands ``repeat`` and sub-choreographies,
designs each controller on the plant model and produces a :class:`Plan`; the automaton and the
executor need nothing else.  Factories rather than instances, because guards and controllers
carry memory and each use of an atom starts fresh; the guards come as specifications (plain data,
:mod:`dmdl.automaton.guards`) from which the factories are derived by :func:`~dmdl.automaton.guards.lower`.
"""

from __future__ import annotations

__all__ = ["AtomPlan", "Plan", "DEFAULT_ATOM_LIMIT_S", "DEFAULT_CATCH_DWELL_S"]

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.guards import Guard, GuardSpec, lower
from dmdl.control.base import Controller
from dmdl.plants.base import Plant

#: A default for :attr:`AtomPlan.limit` that the checker may give a move, turn or circle whose
#: end it cannot predict (an ``until`` guard that may never fire).  The executor applies only
#: the ``limit`` a plan carries; this constant is not applied behind the checker's back.
DEFAULT_ATOM_LIMIT_S = 120.0

#: The default :attr:`AtomPlan.catch_dwell`: how long a hold may run without its state ever
#: entering its region (its invariant) before the run faults ``never-caught``.
DEFAULT_CATCH_DWELL_S = 5.0


@dataclass
class AtomPlan:
    """One use of an atom in the string.

    ``kind`` is hold, move, turn, circle or affine.  The atom ends at the first of: its
    ``duration`` elapsed, its ``until`` guard firing (an MDLe interrupt or a move's ending
    guard), its controller's natural end (a pulse train's last pulse).  ``invariant`` is a
    guard whose value must stay >= 0 once it has been (a hold's region of attraction);
    leaving it is a fault when ``on_exit`` is "fault".

    A hold with an invariant must also be caught: if its state has not entered the region after
    ``catch_dwell`` seconds of the atom's own time, or when the hold ends by its duration or by
    the run's ``for`` (whichever comes first), the run faults ``never-caught``.  ``limit`` (seconds
    of the atom's own time, None: none) bounds an atom whose end may never come; past it the
    run faults ``never-ended``, and ``limit_reason`` (e.g. "default limit of 120 s for a move")
    is quoted in the message.  Neither applies in the REPL's live mode.
    """

    name: str
    kind: str
    make_controller: Callable[[], Controller]
    source: str
    target: str
    duration: float | None = None
    make_until: Callable[[], Guard] | None = None
    make_invariant: Callable[[], Guard] | None = None
    on_exit: str = "fault"
    controller_name: str = ""
    region: Any = None  # the hold's bounded-input region of attraction, for plots
    point: NDArray | None = None  # the hold's point, for plots
    description: str = ""
    limit: float | None = None  # seconds of the atom's own time; past it: fault never-ended
    limit_reason: str = ""  # why the limit is what it is, for the fault message
    catch_dwell: float = DEFAULT_CATCH_DWELL_S  # seconds a hold may run outside its region, never entered
    until: GuardSpec | None = None  # the ``until`` guard as data; make_until is derived from it
    invariant: GuardSpec | None = None  # the invariant as data; make_invariant is derived from it
    plant: Plant | None = None  # what a spec is lowered on (a ``near`` guard's distance)

    def __post_init__(self) -> None:
        # a factory given explicitly wins; one derived from a spec follows the spec (replace())
        if self.until is not None and (self.make_until is None or isinstance(self.make_until, _Lowered)):
            self.make_until = _Lowered(self.until, self.plant)
        if self.invariant is not None and (self.make_invariant is None or isinstance(self.make_invariant, _Lowered)):
            self.make_invariant = _Lowered(self.invariant, self.plant)


@dataclass(frozen=True)
class _Lowered:
    """A factory of fresh guards lowered from one specification."""

    spec: GuardSpec
    plant: Plant | None

    def __call__(self) -> Guard:
        return lower(self.spec, self.plant)


@dataclass
class Plan:
    """A checked, designed choreography ready to run."""

    plant: Plant
    rate_hz: float
    u_max: NDArray
    x0: NDArray
    atoms: list[AtomPlan]
    duration: float | None = None  # ``run ... for T``: the string's total time
    start: str = ""  # the start point's name
    filename: str = "<string>"
    energy: Callable[[NDArray], float] | None = None
    points: dict[str, NDArray] = field(default_factory=dict)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def nominal_duration(self) -> float | None:
        """The run's planned length when it is known in advance (for progress bars)."""
        if self.duration is not None:
            return self.duration
        if all(a.duration is not None for a in self.atoms):
            return float(sum(a.duration for a in self.atoms))  # type: ignore[misc]
        return None

    def __post_init__(self) -> None:
        self.x0 = np.asarray(self.x0, dtype=float)
        self.u_max = np.asarray(self.u_max, dtype=float)
