"""Controllers and analysis: LQR and the thesis's Riccati, bounded-input regions of attraction,
swing-up, pulse trains, feedback linear approximation, minimal-gain design, circling orbits."""

from __future__ import annotations

from dmdl.control.base import Controller, LinearFeedback

__all__ = ["Controller", "LinearFeedback"]
