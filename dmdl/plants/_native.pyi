"""Types of the compiled plant core (dmdl/plants/_native.c); mypy cannot read the C module.

Array arguments are C-contiguous float64 buffers (of n states, m inputs); ``out`` is written.
"""

from collections.abc import Sequence
from typing import final

import numpy as np
from numpy.typing import NDArray

#: a model key (module:qualname of the class defining its equations) -> (model_id, n, m, n_params,
#: the constants' names separated by spaces)
MODELS: dict[str, tuple[int, int, int, int, str]]
STATUS_OK: int
STATUS_ERROR_NOT_FINITE: int
STATUS_STEP_UNDERFLOW: int
STATUS_STATE_NOT_FINITE: int
STATUS_DIVERGED: int
STATUS_STEP_BUDGET: int

@final
class Integrator:
    """DOP853 over sample intervals with the input held, for one native plant model."""

    rtol: float
    atol: float
    max_step: float
    max_steps: int
    divergence: float
    #: the step size carried into the next interval (None before the first call)
    h: float | None
    n_evals: int
    #: sample_batch(): a catalogue model's rows DOP853_LANES at a time (1) or one by one (0);
    #: the same bits either way
    lanes: int

    def __new__(cls, model_id: int, params: Sequence[float], n: int, m: int, rtol: float = 1e-9,
                atol: float = 1e-11, max_step: float = ..., u_max: Sequence[float] | None = None,
                divergence: float = ..., max_steps: int = 5000, address: int = 0) -> Integrator: ...
    def rhs(self, x: NDArray[np.float64], u: NDArray[np.float64], out: NDArray[np.float64], /) -> None: ...
    @property
    def model_id(self) -> int: ...
    @property
    def n(self) -> int: ...
    @property
    def m(self) -> int: ...
    @property
    def calls(self) -> int: ...
    @property
    def fault_t(self) -> float: ...
    @property
    def last_u(self) -> tuple[float, ...]: ...
    @property
    def u_max(self) -> tuple[float, ...]: ...
    @u_max.setter
    def u_max(self, value: Sequence[float] | None) -> None: ...
    @property
    def params(self) -> tuple[float, ...]: ...
    def advance(self, t0: float, t1: float, y: NDArray[np.float64], u: NDArray[np.float64],
                out: NDArray[np.float64], keep: bool, /) -> int: ...
    def sample(self, t0: float, t1: float, y: NDArray[np.float64], u: NDArray[np.float64],
               out: NDArray[np.float64], /) -> int: ...
    def sample_batch(self, t0: float, t1: float, Y: NDArray[np.float64], U: NDArray[np.float64],
                     OUT: NDArray[np.float64], H: NDArray[np.float64], STATUS: NDArray[np.int64],
                     FAULT_T: NDArray[np.float64], PARAMS: NDArray[np.float64] | None, /) -> None:
        """sample() for k trajectories at once, each with its own carried step size H[i] and
        (with PARAMS) its own constants; this integrator's own step size is left as it was."""
    def kept(self) -> tuple[tuple[float, float, bytes, bytes, bytes], ...]:
        """The accepted steps of the last kept interval: (t_old, t, y_old, y, K), the arrays
        as bytes of n, n and 13 x n float64."""

def rhs(model_id: int, params: Sequence[float], x: NDArray[np.float64], u: NDArray[np.float64],
        out: NDArray[np.float64], /) -> None: ...
def quadratic(X: NDArray[np.float64], c: NDArray[np.float64], M: NDArray[np.float64], angles: Sequence[int],
              q: NDArray[np.float64], dx: NDArray[np.float64], /) -> None:
    """q, dx = the region guards' quadratic form dx' M dx and dx = X - c (angles wrapped) per row."""
def sincos(x: NDArray[np.float64], s: NDArray[np.float64], c: NDArray[np.float64], /) -> None:
    """s, c = sin x, cos x elementwise, as the compiled catalogue models compute them."""
