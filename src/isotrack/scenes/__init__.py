"""Built-in moving shapes with known ground truth, mesh motions and label-image cells."""

from .affine import Scene, describe, get, is_experiment, names

__all__ = ["Scene", "get", "names", "describe", "is_experiment"]
