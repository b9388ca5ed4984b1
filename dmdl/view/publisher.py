"""The bridge between the control loop and the live view: a bounded queue that never blocks.

The executor calls :class:`Publisher` as its observer at every sample (1 kHz and more), on the
control thread.  ``on_sample`` appends one tuple to a bounded :class:`collections.deque`; when
the queue is full the *oldest* sample falls out and ``dropped_samples`` counts it.  There is no
lock, no condition variable and no I/O on that path: the GIL makes a deque's ``append`` and
``popleft`` atomic, so the loop can never wait for the view, whatever the view does (a browser
that reads slowly, none at all, one that closes its tab).

Transitions go to a second bounded queue (they are few, and the page's mode label is built
from them, so they are not coalesced with the samples); an overflow there is counted too
(``dropped_transitions``).

The server thread (:mod:`dmdl.view.server`) calls :meth:`Publisher.drain` at its frame rate and
turns what it takes into one frame per client, coalescing the samples.
"""

from __future__ import annotations

__all__ = ["Publisher", "Sample"]

import threading
from collections import deque
from typing import Any

from numpy.typing import NDArray

from dmdl.automaton.executor import Observer

#: one sample as the view sees it: ``(t, j, mode, atom, x, u)`` with ``x`` and ``u`` as lists
Sample = tuple[float, int, str, str, list[float], list[float]]


class Publisher(Observer):
    """The executor's observer for the live view: bounded, non-blocking, counting its drops.

    Parameters
    ----------
    max_samples : the queue's bound; at 1 kHz and a 30 Hz consumer a frame takes about 33
        samples, so the default (4096) rides out a consumer that stalls for 4 s.
    max_transitions : the bound of the transitions' queue.
    """

    def __init__(self, max_samples: int = 4096, max_transitions: int = 1024) -> None:
        if max_samples < 1 or max_transitions < 1:
            raise ValueError("Publisher: max_samples and max_transitions must be >= 1")
        self.max_samples, self.max_transitions = int(max_samples), int(max_transitions)
        self._samples: deque[Sample] = deque(maxlen=self.max_samples)
        self._transitions: deque[dict[str, Any]] = deque(maxlen=self.max_transitions)
        #: samples offered by the loop, and those that fell out of the full queue unread
        self.published = 0
        self.dropped_samples = 0
        self.transitions_published = 0
        self.dropped_transitions = 0
        #: set by the run's end (:meth:`finish`): the summary the page shows last
        self.end: dict[str, Any] | None = None
        self.finished = threading.Event()

    # -- the control thread (never blocks) ------------------------------------------------------

    def on_sample(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray) -> None:
        q = self._samples
        if len(q) >= self.max_samples:
            self.dropped_samples += 1  # deque(maxlen) drops the oldest on this append
        q.append((t, j, mode, atom, x.tolist(), u.tolist()))
        self.published += 1

    def on_transition(self, record: dict[str, Any]) -> None:
        q = self._transitions
        if len(q) >= self.max_transitions:
            self.dropped_transitions += 1
        q.append(dict(record))
        self.transitions_published += 1

    def finish(self, summary: dict[str, Any]) -> None:
        """The run has ended: ``summary`` (status, duration, ...) is the page's last word."""
        self.end = dict(summary)
        self.finished.set()

    # -- the server thread -------------------------------------------------------------------

    def drain(self) -> tuple[list[Sample], list[dict[str, Any]]]:
        """Take what the loop published since the last call (the samples oldest first), and
        every queued transition."""
        out: list[Sample] = []
        q = self._samples
        n = len(q)
        try:
            for _ in range(n):
                out.append(q.popleft())
        except IndexError:  # pragma: no cover - only this thread pops
            pass
        trs: list[dict[str, Any]] = []
        tq = self._transitions
        while tq:
            try:
                trs.append(tq.popleft())
            except IndexError:  # pragma: no cover
                break
        return out, trs

    def pending(self) -> int:
        """Samples queued and not yet drained."""
        return len(self._samples)

    def counters(self) -> dict[str, int]:
        return {"published": self.published, "dropped_samples": self.dropped_samples,
                "transitions": self.transitions_published, "dropped_transitions": self.dropped_transitions}
