"""Built-in moving shapes with known ground truth, mesh motions and label-image cells.

>>> from isotrack import scenes
>>> "ellipsoid-rotate" in scenes.names()
True
"""

from . import advected, affine, paper, spin  # noqa: F401  (each registers its scenes)
from .registry import Scene, describe, get, is_experiment, names, register

__all__ = ["Scene", "get", "names", "describe", "is_experiment", "register"]
