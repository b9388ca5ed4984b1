"""The checker's last pass: the checked string run once on the nominal simulated plant.

What the earlier passes prove is local: each hold on its linearisation, its sampled loop and
its certified region; each controller serves its move.  Whether a move's guard is ever met
(a swing-up reaching ``in roa(balance)``), or whether the string ends before the run's ``for``,
depends on the whole trajectory.  This pass simulates the plan from its start state on the
plant model (the same executor, integrator and saturation as ``dmdl run``), for at most
:data:`NOMINAL_BUDGET_S` seconds of simulated time, and reports:

* a fault of the nominal run (the run would fault on the model, with no disturbance at all);
* for each atom use that ended on its own guard, when: the run's limit for that use is then
  :data:`LIMIT_FACTOR` times that (at least :data:`LIMIT_FLOOR_S`), and past it ``dmdl run``
  faults ``never-ended`` naming the atom and its guard.  Uses the simulation did not reach get
  the documented default, :data:`~dmdl.automaton.plan.DEFAULT_ATOM_LIMIT_S`.

This is evidence on the nominal model from the nominal start, not a proof: docs/language.md,
"What `dmdl check` guarantees", says what it covers.
"""

from __future__ import annotations

__all__ = ["NominalOutcome", "simulate", "NOMINAL_BUDGET_S", "LIMIT_FACTOR", "LIMIT_FLOOR_S",
           "MAX_NOMINAL_SAMPLES"]

from dataclasses import dataclass, field
from typing import Any

from dmdl.automaton.plan import DEFAULT_ATOM_LIMIT_S, Plan

#: simulated seconds of the nominal run at most (a run line of `for 100000 s` is checked on
#: its first NOMINAL_BUDGET_S): past the default atom limit, so that a move whose guard is
#: never met faults ``never-ended`` inside the budget
NOMINAL_BUDGET_S = 1.25 * DEFAULT_ATOM_LIMIT_S
#: control samples of the nominal run at most (a 1 kHz script gets fewer simulated seconds)
MAX_NOMINAL_SAMPLES = 50_000
#: a use's limit is this many times its nominal duration ...
LIMIT_FACTOR = 5.0
#: ... and at least this long (seconds)
LIMIT_FLOOR_S = 10.0


@dataclass
class NominalOutcome:
    """What the nominal run did: its status, its fault record (or None), when it stopped,
    and for each atom use it began, ``(start_s, end_s or None, ended_by or None)``."""

    status: str
    fault: dict[str, Any] | None
    t_end: float
    uses: list[tuple[float, float | None, str | None]] = field(default_factory=list)
    simulated_to: float = 0.0
    #: the run's own ``for`` cut the string (not the checker's budget): where, as RunResult.cut
    cut: dict[str, Any] | None = None

    def fault_use(self) -> int | None:
        """The index of the atom use the fault happened in."""
        if self.fault is None or not self.uses:
            return None
        return len(self.uses) - 1


def _needs_limit(plan: Plan, i: int) -> bool:
    a = plan.atoms[i]
    return a.kind in ("move", "turn", "circle") and a.duration is None and a.make_until is not None


def simulate(plan: Plan) -> NominalOutcome:
    """Run ``plan`` once on the simulated plant (no log, no plot) and set every atom use's
    :attr:`~dmdl.automaton.plan.AtomPlan.limit` from what it did."""
    from dmdl.automaton.executor import Executor
    from dmdl.plants.sim import SimBackend

    for i, a in enumerate(plan.atoms):  # during the nominal run itself, the default applies
        if _needs_limit(plan, i) and a.limit is None:
            a.limit, a.limit_reason = DEFAULT_ATOM_LIMIT_S, f"the default limit of {DEFAULT_ATOM_LIMIT_S:g} s"
    budget = min(NOMINAL_BUDGET_S, MAX_NOMINAL_SAMPLES / plan.rate_hz)
    until = budget if plan.duration is None else min(plan.duration, budget)
    backend = SimBackend(plan.plant, plan.rate_hz, u_max=plan.u_max)
    budgeted = plan.duration is None or until < plan.duration
    ex = Executor(plan, backend, until=until if budgeted else None)
    res = ex.run()
    uses = [(float(r["start_s"]), None if r["end_s"] is None else float(r["end_s"]), r["ended_by"])
            for r in res.atoms]
    out = NominalOutcome(res.status, res.fault, float(res.duration_s), uses, simulated_to=until,
                         cut=None if budgeted else getattr(res, "cut", None))
    for i, (t0, t1, why) in enumerate(uses):
        if i >= len(plan.atoms) or not _needs_limit(plan, i):
            continue
        if t1 is not None and why not in (None, "fault", "interrupted") and not str(why).startswith("--until"):
            d = t1 - t0
            plan.atoms[i].limit = max(LIMIT_FLOOR_S, LIMIT_FACTOR * d)
            plan.atoms[i].limit_reason = (f"{LIMIT_FACTOR:g} x its {d:.3g} s in the nominal simulation "
                                          f"(at least {LIMIT_FLOOR_S:g} s)")
    return out
