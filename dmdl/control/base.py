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

__all__ = ["Controller", "LinearFeedback", "BatchController", "wrap_pi", "wrapped_error"]

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


_PI, _TAU = math.pi, 2.0 * math.pi


def wrap_pi(v: NDArray) -> NDArray[np.float64]:
    """``(v + pi) % (2 pi) - pi`` elementwise (a new array), with the bits of numpy's and
    Python's ``%``, which every single run's wrap uses, at about half of ``np.remainder``'s cost.

    ``%`` is C's ``fmod`` (exact) plus the divisor when the signs differ.  For ``w = v + pi`` in
    ``[-2 pi, 4 pi)`` that is ``w`` itself (``0 <= w < 2 pi``), ``w - 2 pi`` (``2 pi <= w``: exact
    by Sterbenz's lemma, as fmod's result is) or the rounded ``w + 2 pi`` (``w < 0``: fmod gives
    ``w``, and ``%`` adds the divisor); ``w = -2 pi`` gives ``+0`` both ways.  Other values (and
    NaN, the infinities) go through ``np.remainder``.
    """
    w = np.asarray(v, dtype=float) + _PI
    r = np.where(w >= _TAU, w - _TAU, np.where(w < 0.0, w + _TAU, w))
    odd = ~((w >= -_TAU) & (w < 2.0 * _TAU))
    if odd.any():
        r[odd] = np.remainder(w[odd], _TAU)
    r -= _PI
    return r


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

    def batch(self, size: int) -> BatchController | None:
        """This law for ``size`` trajectories at once (the batch engine, ``dmdl verify``), or
        None when it has no vectorised form: the engine then runs one copy per trajectory.

        An override returns its vectorised form only for its own class (``type(self) is ...``):
        a subclass that changes the law must not inherit a batch form of its parent's law.
        """
        return None


class BatchController:
    """``size`` copies of one controller, each with its own memory, evaluated together.

    ``rows`` (an int array) says which copies a call is about, ``X`` their states ``(k, n)``
    and ``t`` the absolute time (one sample instant for all).  :attr:`phase` is each copy's
    phase as an index into :attr:`phases`; :meth:`phase_reason` the text of its last change.
    Each implementation mirrors its scalar controller operation for operation.
    """

    phases: tuple[str, ...] = ("run",)
    duration: float | None = None

    def __init__(self, size: int, n_inputs: int = 1) -> None:
        self.size, self.n_inputs = size, n_inputs
        self.phase = np.zeros(size, dtype=np.int64)
        self.t0 = np.zeros(size)

    def reset(self, rows: NDArray, t: float, X: NDArray) -> None:
        """Start the copies ``rows`` at time ``t`` in states ``X``."""
        self.t0[rows] = t
        self.phase[rows] = 0
        self._reset(rows, X)

    def _reset(self, rows: NDArray, X: NDArray) -> None:
        """Subclass hook for :meth:`reset`."""

    def __call__(self, rows: NDArray, t: float, X: NDArray) -> NDArray:  # pragma: no cover - abstract
        """The inputs ``(k, m)`` of the copies ``rows``."""
        raise NotImplementedError

    def finished(self, rows: NDArray, t: float, X: NDArray) -> NDArray[np.bool_]:
        """Which copies have run their natural length (open-loop trains)."""
        if self.duration is None:
            return np.zeros(len(rows), bool)
        return t - self.t0[rows] >= self.duration - 1e-12

    def phase_reason(self, row: int) -> str:
        """Why copy ``row`` is in its phase (the transition's guard text)."""
        return ""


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

    def batch(self, size: int) -> BatchController | None:
        return _BatchLinear(self, size) if type(self) is LinearFeedback else None


class _BatchLinear(BatchController):
    """:class:`LinearFeedback` on a batch: ``u = u0 - K wrap(x - x0)``, memoryless."""

    def __init__(self, law: LinearFeedback, size: int) -> None:
        super().__init__(size, law.n_inputs)
        self.KT, self.x0, self.u0 = law.K.T.copy(), law.x0, law.u0
        self.wrap = list(law._wrap_index)

    def __call__(self, rows: NDArray, t: float, X: NDArray) -> NDArray:
        e = X - self.x0
        if self.wrap:
            e[:, self.wrap] = wrap_pi(e[:, self.wrap])
        return self.u0 - e @ self.KT
