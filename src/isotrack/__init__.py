"""isotrack: track points on moving implicit surfaces with approximate Killing vector fields.

The method is "Near-Isometric Level Set Tracking" (sections 3-4): per frame,
one sparse linear solve for an approximate Killing vector field on a narrow
band of a tetrahedralised grid, then an exponential integrator that
reproduces rigid motion exactly.

The package is layered (docs/architecture.md): :mod:`isotrack.core` (the
numerics) below :mod:`isotrack.io` (files), :mod:`isotrack.scenes` (built-in
moving shapes), :mod:`isotrack.viz` (pictures), :mod:`isotrack.experiments`
(the paper's experiments, the benchmark) and the command line. The names
below are the public API; ``scenes``, ``viz`` and ``experiments`` are
imported when first used.

>>> from isotrack import Grid, AnalyticLevelSet, SampledLevelSet, Tracker
"""

import importlib

from . import io
from .core.errors import EmptyBandError, InputError
from .core.field import VelocityField
from .core.grid import Grid
from .core.levelset import AnalyticLevelSet, SampledLevelSet
from .core.tracker import Tracker, TrackResult

__all__ = [
    "Grid",
    "AnalyticLevelSet",
    "SampledLevelSet",
    "Tracker",
    "TrackResult",
    "VelocityField",
    "InputError",
    "EmptyBandError",
    "io",
    "scenes",
    "__version__",
]
__version__ = "0.1.0"

_LAZY = ("scenes", "viz", "experiments")


def __getattr__(name):
    if name in _LAZY:  # the upper layers load only when used: `import isotrack` stays light
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'isotrack' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
