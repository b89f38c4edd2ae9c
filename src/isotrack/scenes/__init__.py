"""Built-in moving shapes with known ground truth, mesh motions and label-image cells.

>>> from isotrack import scenes
>>> "ellipsoid-rotate" in scenes.names()
True
"""

# each registers its scenes, in this order (`isotrack scenes` lists them so): exact
# motions first, the paper's, the symmetric ones, then data made as solvers make them
from . import affine, paper, spin, advected  # noqa: F401, I001
from .registry import Scene, describe, get, is_experiment, names, register

__all__ = ["Scene", "get", "names", "describe", "is_experiment", "register"]
