"""Types of the compiled hold kernels (dmdl/control/_kernels.c); mypy cannot read the C module.

Array arguments are C-contiguous buffers: float64 for ``x``, ``c``, ``M``, ``k``; uint8 for
``mask`` (one flag per state: the coordinate is an angle, compared modulo 2 pi).
"""

import numpy as np
from numpy.typing import NDArray

def quad(x: NDArray[np.float64], c: NDArray[np.float64], mask: NDArray[np.uint8], M: NDArray[np.float64], /) -> float:
    """``dx' M dx`` with ``dx = x - c``, the masked coordinates wrapped to ``[-pi, pi)``."""

def affine(x: NDArray[np.float64], c: NDArray[np.float64], mask: NDArray[np.uint8], k: NDArray[np.float64],
           bias: float, /) -> float:
    """``bias - k . dx``, ``dx`` as in :func:`quad` (one input)."""
