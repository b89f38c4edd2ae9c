"""isotrack: track points on moving implicit surfaces with approximate Killing vector fields.

The method is "Near-Isometric Level Set Tracking" (sections 3-4): per frame,
one sparse linear solve for an approximate Killing vector field on a narrow
band of a tetrahedralised grid, then an exponential integrator that
reproduces rigid motion exactly.

>>> from isotrack import Grid, AnalyticLevelSet, SampledLevelSet, Tracker
"""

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
]
__version__ = "0.1.0"
