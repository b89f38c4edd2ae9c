"""One table of built-in scenes, filled in by the scene modules with :func:`register`.

A scene factory is ``factory(grid, frames) -> Scene`` (``grid``: points per
axis, None for the scene's own default). Modules register theirs when
:mod:`isotrack.scenes` is imported; :func:`get`, :func:`names` and
:func:`describe` read the table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.grid import Grid
from ..core.levelset import AnalyticLevelSet
from ..core.seeding import surface_points

__all__ = ["Scene", "register", "get", "names", "describe", "is_experiment"]


@dataclass
class Scene:
    """A built-in moving shape.

    Attributes
    ----------
    name, description : str
    levelset : AnalyticLevelSet
    grid : Grid
    times : (T,) float
    size : float
        Diameter of the shape at t = 0, in domain units (the scale of errors).
    rigid : bool
        Whether the motion is rigid (the AKVF then equals ``velocity``).
    """

    name: str
    description: str
    levelset: AnalyticLevelSet
    grid: Grid
    times: np.ndarray
    size: float
    rigid: bool = False
    _truth: object = field(default=None, repr=False)
    _velocity: object = field(default=None, repr=False)
    _seeds: object = field(default=None, repr=False)

    @property
    def dim(self) -> int:
        return self.grid.dim

    def truth(self, x0, t):
        """Exact positions at time ``t`` of points ``x0`` (n, d) on the t = 0 surface, or None."""
        return None if self._truth is None else self._truth(np.asarray(x0, float), float(t))

    def velocity(self, x, t):
        """Exact Eulerian velocity (n, d) at points x (n, d), or None where unknown."""
        return None if self._velocity is None else self._velocity(np.asarray(x, float), float(t))

    def seeds(self, n: int, *, seed: int = 0) -> np.ndarray:
        """``n`` points spread over the t = 0 surface, ``(n, d)``."""
        if self._seeds is not None:
            return self._seeds(int(n))

        return surface_points(self.levelset, self.grid, self.times[0], n, seed=seed)


@dataclass(frozen=True)
class _Entry:
    description: str | None  # None: the one the scene itself carries
    factory: object
    experiment: bool


_SCENES: dict[str, _Entry] = {}


def register(name: str, description: str | None = None, *, experiment: bool = False):
    """Decorator: add ``factory(grid, frames) -> Scene`` to the table as ``name``.

    ``experiment`` marks the paper's section-5 experiments, which have their
    own default resolution.
    """
    def add(factory):
        if name in _SCENES:
            raise ValueError(f"scene {name!r} is registered twice")
        _SCENES[name] = _Entry(description, factory, experiment)
        return factory

    return add


def names() -> list[str]:
    """Names of the built-in scenes."""
    return list(_SCENES)


def is_experiment(name: str) -> bool:
    """Whether ``name`` is one of the section-5 experiment scenes (with its own resolution)."""
    entry = _SCENES.get(name)
    return entry is not None and entry.experiment


def get(name: str, *, grid: int | None = None, frames: int = 51) -> Scene:
    """The built-in scene ``name`` on a ``grid``^d grid with ``frames`` frames over [0, 1].

    Examples
    --------
    >>> from isotrack import scenes
    >>> sc = scenes.get("ellipsoid-rotate", grid=30, frames=6)
    >>> sc.grid.shape, len(sc.times)
    ((30, 30, 30), 6)
    """
    if name not in _SCENES:
        raise ValueError(f"unknown scene {name!r}; choose one of: {', '.join(_SCENES)}")
    if frames < 2:
        raise ValueError(f"a scene needs at least 2 frames, got {frames}")
    return _SCENES[name].factory(grid, frames)


def describe() -> list[tuple[str, str]]:
    """``(name, one-line description)`` of every built-in scene."""
    return [(n, e.description or get(n, grid=3, frames=2).description)
            for n, e in _SCENES.items()]
