"""dmdl: choreograph dynamical systems with a Dynamical Motion Description Language.

The pipeline is the layout: ``grammar`` -> :mod:`dmdl.parser` -> checker -> :mod:`dmdl.automaton`
-> :mod:`dmdl.plants`, with :mod:`dmdl.io` (serial, framing, logs) and :mod:`dmdl.control`
(LQR, regions of attraction, swing-up, pulses, FLA) beside it.
"""

from dmdl.errors import DmdlError

__all__ = ["DmdlError", "__version__"]
__version__ = "0.1.0"
