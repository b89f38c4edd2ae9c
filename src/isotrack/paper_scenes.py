"""Scenes of the paper's experiments (section 5), registered into :mod:`isotrack.scenes`.

``SCENES`` maps a scene name to ``(one-line description, factory)`` where
``factory(grid, frames)`` returns a :class:`isotrack.scenes.Scene`
(``grid`` may be None for the scene's default resolution).
"""

from __future__ import annotations

SCENES: dict = {}
