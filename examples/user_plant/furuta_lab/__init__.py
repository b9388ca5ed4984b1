"""furuta_lab: a Furuta pendulum driven by a DC motor in volts, for dmdl (a worked extension).

See dmdl's docs/extending.md for the walk-through.
"""

__all__ = ["DCFuruta"]

from furuta_lab.plant import DCFuruta
