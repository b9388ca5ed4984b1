"""In-memory record of a run (for plots and tests), as an :class:`Observer`, in bounded memory."""

from __future__ import annotations

__all__ = ["History", "Tee", "mode_segments"]

from collections.abc import Sequence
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
    and where the run ended), as long as the first samples of modes do not fill three quarters
    of the record; past that a halving keeps every other sample whatever its mode, so the
    record never holds more than ``max_samples`` samples.  Of the transitions, the first and
    last ``max_transitions / 2`` are kept; ``dropped_transitions`` counts the others.

    The samples live in float64 column buffers (``t``, the states, the inputs) that grow by
    doubling up to ``max_samples`` rows: ``8 (1 + n + m) + 16`` bytes a sample, not a Python
    object per value.  ``t``, ``x``, ``u``, ``mode`` and ``atom`` read as lists (``x`` and ``u``
    of row arrays) and can be assigned lists of equal length.
    """

    def __init__(self, max_samples: int = 200_000, max_transitions: int = 20_000) -> None:
        if max_samples < 4 or max_transitions < 2:
            raise ValueError("History: max_samples must be >= 4 and max_transitions >= 2")
        self.max_samples, self.max_transitions = int(max_samples), int(max_transitions)
        self._n = 0  # samples kept
        self._cap = 0  # rows of the buffers
        self._t = np.empty(0)
        self._x: NDArray = np.empty((0, 0))
        self._u: NDArray = np.empty((0, 0))
        self._mode: list[str] = []
        self._atom: list[str] = []
        self.transitions: list[dict[str, Any]] = []
        self.stride = 1  # record every stride-th sample
        self.seen = 0  # samples offered
        self.dropped_transitions = 0
        self._pending: tuple[float, NDArray, NDArray, str, str] | None = None  # the latest, if skipped

    # -- the columns, as lists ---------------------------------------------------------------

    @property
    def t(self) -> list[float]:
        return self._t[:self._n].tolist()

    @t.setter
    def t(self, value: list[float]) -> None:
        self._set_column("t", value)

    @property
    def x(self) -> list[NDArray]:
        return list(self._x[:self._n].copy())

    @x.setter
    def x(self, value: list[NDArray]) -> None:
        self._set_column("x", value)

    @property
    def u(self) -> list[NDArray]:
        return list(self._u[:self._n].copy())

    @u.setter
    def u(self, value: list[NDArray]) -> None:
        self._set_column("u", value)

    @property
    def mode(self) -> list[str]:
        return list(self._mode)

    @mode.setter
    def mode(self, value: list[str]) -> None:
        self._mode = [str(v) for v in value]
        self._n = len(self._mode)

    @property
    def atom(self) -> list[str]:
        return list(self._atom)

    @atom.setter
    def atom(self, value: list[str]) -> None:
        self._atom = [str(v) for v in value]
        self._n = len(self._atom)

    @property
    def kept(self) -> int:
        """The number of samples kept (not ``__len__``: an empty History is still an observer)."""
        return self._n

    def _set_column(self, name: str, value: list[Any]) -> None:
        n = len(value)
        if name == "t":
            self._t = np.array(value, dtype=float).reshape(n)
        else:
            setattr(self, "_" + name, np.array(value, dtype=float).reshape(n, -1) if n else np.empty((0, 0)))
        self._n = n
        self._cap = min(len(self._t), len(self._x), len(self._u))

    # -- recording ---------------------------------------------------------------------------

    def on_sample(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray) -> None:
        self.seen += 1
        if (self.seen - 1) % self.stride and self._n and mode == self._mode[-1]:
            # not on the grid: kept (copied) only while it is the latest
            self._pending = (t, np.array(x, dtype=float), np.array(u, dtype=float), mode, atom)
            return
        self._pending = None
        self._append(t, x, u, mode, atom)
        if self._n >= self.max_samples:
            self._halve()

    def _append(self, t: float, x: Any, u: Any, mode: str, atom: str) -> None:
        k = self._n
        if k >= self._cap or not k:
            self._grow(int(np.size(x)), int(np.size(u)))
        self._t[k] = t
        self._x[k] = x
        self._u[k] = u
        self._mode.append(mode)
        self._atom.append(atom)
        self._n = k + 1

    def _grow(self, nx: int, nu: int) -> None:
        k = self._n
        if k and (self._x.shape[1] != nx or self._u.shape[1] != nu):
            raise ValueError(f"History: a sample of {nx} states and {nu} inputs after "
                             f"{self._x.shape[1]} states and {self._u.shape[1]} inputs")
        cap = max(k + 1, self._cap, min(self.max_samples, max(1024, 2 * self._cap)))
        t, x, u = np.empty(cap), np.empty((cap, nx)), np.empty((cap, nu))
        if k:
            t[:k], x[:k], u[:k] = self._t[:k], self._x[:k], self._u[:k]
        self._t, self._x, self._u = t, x, u
        self._cap = cap

    def _halve(self) -> None:
        # keep every other sample, and every sample that starts a mode, unless the mode starts
        # alone fill most of the record (modes that change every few samples for hours): then
        # plain halving, so that the record always shrinks and its bound holds by count
        n, mode = self._n, self._mode
        keep = [i for i in range(n) if i % 2 == 0 or mode[i] != mode[i - 1]]
        if len(keep) > (3 * self.max_samples) // 4:
            keep = list(range(0, n, 2))
            if keep[-1] != n - 1:
                keep.append(n - 1)  # the latest sample stays
        k = len(keep)
        idx = np.asarray(keep)
        self._t[:k] = self._t[idx]
        self._x[:k] = self._x[idx]
        self._u[:k] = self._u[idx]
        self._mode = [mode[i] for i in keep]
        self._atom = [self._atom[i] for i in keep]
        self._n = k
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
            self._append(*self._pending)
            self._pending = None
            if self._n >= self.max_samples:
                self._halve()

    def arrays(self) -> tuple[NDArray, NDArray, NDArray]:
        self.flush()
        n = self._n
        return self._t[:n].copy(), self._x[:n].copy(), self._u[:n].copy()

    def segments(self) -> list[tuple[str, float, float]]:
        """Consecutive runs of one mode: ``(mode, t_start, t_end)``."""
        self.flush()
        return mode_segments(self._t[:self._n].tolist(), self._mode)


def mode_segments(times: Sequence[float], modes: Sequence[str]) -> list[tuple[str, float, float]]:
    """Consecutive runs of one mode in a trace: ``(mode, t_start, t_end)``, each ending where
    the next begins."""
    out: list[tuple[str, float, float]] = []
    for t, m in zip(times, modes):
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
