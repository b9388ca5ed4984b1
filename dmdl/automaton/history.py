"""In-memory record of a run (for plots and tests), as an :class:`Observer`."""

from __future__ import annotations

__all__ = ["History", "Tee"]

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.executor import Observer


class History(Observer):
    """Every sample and transition of a run; ``arrays()`` gives ``t, x, u`` as arrays."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.x: list[NDArray] = []
        self.u: list[NDArray] = []
        self.mode: list[str] = []
        self.atom: list[str] = []
        self.transitions: list[dict[str, Any]] = []

    def on_sample(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray) -> None:
        self.t.append(t)
        self.x.append(np.array(x, dtype=float))
        self.u.append(np.array(u, dtype=float))
        self.mode.append(mode)
        self.atom.append(atom)

    def on_transition(self, record: dict[str, Any]) -> None:
        self.transitions.append(record)

    def arrays(self) -> tuple[NDArray, NDArray, NDArray]:
        n = len(self.t)
        return (np.array(self.t), np.array(self.x).reshape(n, -1), np.array(self.u).reshape(n, -1))

    def segments(self) -> list[tuple[str, float, float]]:
        """Consecutive runs of one mode: ``(mode, t_start, t_end)``."""
        out: list[tuple[str, float, float]] = []
        for t, m in zip(self.t, self.mode):
            if out and out[-1][0] == m:
                out[-1] = (m, out[-1][1], t)
            else:
                if out:
                    out[-1] = (out[-1][0], out[-1][1], t)
                out.append((m, t, t))
        return out


class Tee(Observer):
    """Forward to several observers."""

    def __init__(self, *observers: Observer) -> None:
        self.observers = [o for o in observers if o is not None]

    def on_sample(self, *args: Any) -> None:
        for o in self.observers:
            o.on_sample(*args)

    def on_transition(self, record: dict[str, Any]) -> None:
        for o in self.observers:
            o.on_transition(record)
