"""In-memory record of a run (for plots and tests), as an :class:`Observer`, in bounded memory."""

from __future__ import annotations

__all__ = ["History", "Tee"]

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.executor import Observer


class History(Observer):
    """The samples and transitions of a run, in bounded memory; ``arrays()`` gives ``t, x, u``.

    At most ``max_samples`` samples are kept: when the record is full, every other sample is
    dropped and from then on only every second (then fourth, ...) sample is recorded, so a run
    of any length is kept at an even resolution of at least ``max_samples / 2`` samples.  The
    first sample of each mode and the latest sample are always kept (a plot shows every mode
    and where the run ended).  Of the transitions, the first and last ``max_transitions / 2``
    are kept; ``dropped_transitions`` counts the others.
    """

    def __init__(self, max_samples: int = 200_000, max_transitions: int = 20_000) -> None:
        if max_samples < 4 or max_transitions < 2:
            raise ValueError("History: max_samples must be >= 4 and max_transitions >= 2")
        self.max_samples, self.max_transitions = int(max_samples), int(max_transitions)
        self.t: list[float] = []
        self.x: list[NDArray] = []
        self.u: list[NDArray] = []
        self.mode: list[str] = []
        self.atom: list[str] = []
        self.transitions: list[dict[str, Any]] = []
        self.stride = 1  # record every stride-th sample
        self.seen = 0  # samples offered
        self.dropped_transitions = 0
        self._pending: tuple[float, NDArray, NDArray, str, str] | None = None  # the latest, if skipped

    def on_sample(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray) -> None:
        self.seen += 1
        rec = (t, np.array(x, dtype=float), np.array(u, dtype=float), mode, atom)
        if (self.seen - 1) % self.stride and self.mode and mode == self.mode[-1]:
            self._pending = rec  # not on the grid: kept only while it is the latest
            return
        self._pending = None
        self._append(rec)
        if len(self.t) >= self.max_samples:
            self._halve()

    def _append(self, rec: tuple[float, NDArray, NDArray, str, str]) -> None:
        t, x, u, mode, atom = rec
        self.t.append(t)
        self.x.append(x)
        self.u.append(u)
        self.mode.append(mode)
        self.atom.append(atom)

    def _halve(self) -> None:
        # keep every other sample, and every sample that starts a mode
        keep = [i for i in range(len(self.t)) if i % 2 == 0 or self.mode[i] != self.mode[i - 1]]
        for name in ("t", "x", "u", "mode", "atom"):
            col = getattr(self, name)
            setattr(self, name, [col[i] for i in keep])
        self.stride *= 2

    def on_transition(self, record: dict[str, Any]) -> None:
        if len(self.transitions) >= self.max_transitions:
            # keep the first half as it was, and the latest ones after it
            del self.transitions[self.max_transitions // 2]
            self.dropped_transitions += 1
        self.transitions.append(record)

    def flush(self) -> None:
        """Record the latest sample if the stride skipped it (``arrays`` and ``segments`` do)."""
        if self._pending is not None:
            self._append(self._pending)
            self._pending = None

    def arrays(self) -> tuple[NDArray, NDArray, NDArray]:
        self.flush()
        n = len(self.t)
        return (np.array(self.t), np.array(self.x).reshape(n, -1), np.array(self.u).reshape(n, -1))

    def segments(self) -> list[tuple[str, float, float]]:
        """Consecutive runs of one mode: ``(mode, t_start, t_end)``."""
        self.flush()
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
