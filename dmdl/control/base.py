"""The controller interface the executor samples.

A controller is a (possibly stateful) feedback law ``u = k(t, x)``.  The executor calls
:meth:`Controller.reset` when its mode starts and then :meth:`Controller.__call__` once per
control sample, holding the result until the next sample (as on the rig).  The executor
always saturates what it sends; a controller that knows the bound (swing-up pulses, energy
control) respects it itself as well.

A controller with internal phases (the swing-up's pump, coast and brake) names them in
``phases`` and reports the current one in ``phase``; the automaton shows phase changes as
mode transitions, with ``phase_reason`` as the guard's description.
"""

from __future__ import annotations

__all__ = ["Controller", "LinearFeedback", "wrapped_error"]

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


_PI, _TAU = math.pi, 2.0 * math.pi


def wrapped_error(x: NDArray, point: NDArray, angle_index: tuple[int, ...]) -> NDArray[np.float64]:
    """``x - point`` with the coordinates in ``angle_index`` wrapped to ``[-pi, pi)``.

    The hot path of every hold, evaluated at each control sample by the law and by its
    region's guard: the few angles are wrapped as Python floats, which for the thesis's
    small states costs a third of numpy's boolean-mask assignment.
    """
    e = (x - point).tolist()
    for i in angle_index:
        e[i] = (e[i] + _PI) % _TAU - _PI
    return np.array(e)


class Controller:
    """Base of every controller.

    Subclasses implement ``_u(t, x) -> (m,) array``; ``t`` is the time since the mode's start.
    """

    #: the names of the internal phases, the first being the initial one
    phases: tuple[str, ...] = ("run",)
    #: an open-loop train's natural length in seconds (pulse trains), or None
    duration: float | None = None

    def __init__(self, n_inputs: int = 1) -> None:
        self.n_inputs = n_inputs
        self.phase = self.phases[0]
        self.phase_reason = ""
        self._t0 = 0.0

    def reset(self, t: float, x: ArrayLike) -> None:
        """Start the law at absolute time ``t`` in state ``x``."""
        self._t0 = float(t)
        self.phase = self.phases[0]
        self.phase_reason = ""
        self._reset(np.asarray(x, dtype=float))

    def _reset(self, x: NDArray) -> None:
        """Subclass hook for :meth:`reset`."""

    def __call__(self, t: float, x: ArrayLike) -> NDArray[np.float64]:
        """The input at absolute time ``t`` and state ``x``, shape ``(m,)``."""
        u = np.asarray(self._u(float(t) - self._t0, np.asarray(x, dtype=float)), dtype=float)
        return u.reshape(self.n_inputs)

    def _u(self, t: float, x: NDArray) -> ArrayLike:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement _u")

    def finished(self, t: float, x: ArrayLike) -> bool:
        """True when an open-loop train has run its natural length."""
        return self.duration is not None and float(t) - self._t0 >= self.duration - 1e-12


class LinearFeedback(Controller):
    """``u = u0 - K (x - x0)`` with angle errors wrapped (a hold at a point, MDL's affine atom).

    ``wrap`` is a boolean mask of the coordinates compared modulo 2 pi.
    """

    def __init__(self, K: ArrayLike, x0: ArrayLike, u0: ArrayLike | float = 0.0, wrap: ArrayLike | None = None):
        K = np.atleast_2d(np.asarray(K, dtype=float))
        super().__init__(K.shape[0])
        self.K = K
        self.x0 = np.asarray(x0, dtype=float)
        self.u0 = np.broadcast_to(np.asarray(u0, dtype=float), (K.shape[0],)).copy()
        self.wrap = np.zeros(self.x0.shape, bool) if wrap is None else np.asarray(wrap, bool)
        self._wrap_index = tuple(int(i) for i in np.flatnonzero(self.wrap))

    def _u(self, t: float, x: NDArray) -> NDArray:
        return self.u0 - self.K.dot(wrapped_error(x, self.x0, self._wrap_index))
