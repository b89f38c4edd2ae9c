"""A triangle mesh under a known motion, as a level-set sequence: a user's model becomes a scene.

:func:`mesh_scene` moves the vertices of a closed mesh by one of
:data:`MOTIONS` and samples the signed distance function of the moved mesh
on a grid for every frame (:func:`isotrack.scenes.meshsdf.sdf_grid`). The grid box
is the mesh's own coordinates: a cube centred on the mesh's bounding box,
twice its longest side across, so the tracked mesh and the files written
stay in the user's units.

Every motion is a map ``x = phi(X, t)`` of the t = 0 positions, applied to
all points of space, so ``truth`` is exact for any point of the initial
surface, the mesh vertices included. With ``c`` the box centre, ``L`` the
mesh's longest side, ``r = X - c`` and t in [0, 1]:

- ``rotate``: rigid rotation by ``t`` radians about the axis (1, 2, 3) through ``c``;
- ``translate``: rigid translation by ``t (0.25, 0.15, 0.1) L``;
- ``shear``: ``x = X + 0.5 t r_z e_x`` (linear, area changing);
- ``dilate``: ``x = c + (1 + 0.4 t) r``;
- ``squash``: volume-preserving ``diag(s^-1/2, s^-1/2, s)`` about ``c``, ``s = 1 - 0.3 t``;
- ``bend``: the longest axis bent into a circular arc of ``t`` radians in
  total (Barr's bend, curvature ``t / L``), nearly isometric for slender shapes.

The first two are rigid: the AKVF then reproduces them up to discretisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.errors import InputError
from ..core.grid import Grid
from ..core.levelset import SampledLevelSet
from .meshsdf import MeshDistance, sdf_grid
from .registry import Scene

__all__ = ["MOTIONS", "MeshScene", "mesh_scene", "motion_map"]

MOTIONS = ("rotate", "translate", "shear", "dilate", "squash", "bend")
RIGID = ("rotate", "translate")


def _rotation(theta, axis) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def motion_map(name: str, centre, extent: float, *, axis: int = 2):
    """The motion ``phi(X, t)`` (``(n, 3), float -> (n, 3)``) of :data:`MOTIONS` ``name``.

    ``centre`` (3,) and ``extent`` (the longest side) set its scale;
    ``axis`` is the long axis used by ``shear``, ``squash`` and ``bend``.

    Examples
    --------
    >>> import numpy as np
    >>> phi = motion_map("rotate", np.zeros(3), 1.0)
    >>> X = np.array([[0.3, -0.2, 0.5]])
    >>> bool(np.isclose(np.linalg.norm(phi(X, 0.7)), np.linalg.norm(X)))
    True
    """
    if name not in MOTIONS:
        raise InputError(f"motion must be one of {', '.join(MOTIONS)}, got {name!r}")
    c = np.asarray(centre, dtype=float)
    L = float(extent)
    ax = int(axis)
    other = [a for a in range(3) if a != ax]

    def phi(X, t):
        X = np.asarray(X, dtype=float)
        r = X - c
        if name == "rotate":
            return c + r @ _rotation(t, (1.0, 2.0, 3.0)).T
        if name == "translate":
            return X + t * L * np.array([0.25, 0.15, 0.1])
        if name == "shear":
            out = X.copy()
            out[:, other[0]] += 0.5 * t * r[:, ax]
            return out
        if name == "dilate":
            return c + (1 + 0.4 * t) * r
        if name == "squash":
            s = 1 - 0.3 * t
            scale = np.full(3, s**-0.5)
            scale[ax] = s
            return c + r * scale
        # bend (Barr 1984): the long axis becomes an arc of curvature k
        k = t / L
        u, v = r[:, ax], r[:, other[0]]
        theta = k * u
        sin_k = u * np.sinc(theta / np.pi)  # sin(k u) / k, fine at k = 0
        omc_k = 0.5 * k * u**2 * np.sinc(theta / (2 * np.pi)) ** 2  # (1 - cos(k u)) / k
        out = r.copy()
        out[:, other[0]] = v * np.cos(theta) + omc_k
        out[:, ax] = sin_k - v * np.sin(theta)
        return c + out

    return phi


@dataclass
class MeshScene(Scene):
    """A :class:`~isotrack.scenes.Scene` made from a mesh: also the mesh and its motion.

    Attributes
    ----------
    mesh : Mesh
        The mesh at t = 0 (file order, faces and texture coordinates intact).
    motion : str
    """

    mesh: object = None
    motion: str = ""
    _phi: object = field(default=None, repr=False)

    def vertices(self, t: float) -> np.ndarray:
        """Exact positions ``(W, 3)`` of the welded vertices at time ``t``."""
        return self._phi(self.mesh.welded_vertices, float(t))


def mesh_scene(mesh, motion: str = "rotate", *, grid: int = 64, frames: int = 21,
               band: float | None = None, progress=None) -> MeshScene:
    """Sample the signed distance function of ``mesh`` under ``motion`` on a grid, frame by frame.

    Parameters
    ----------
    mesh : Mesh
        A closed, consistently oriented triangle mesh (checked).
    motion : str
        One of :data:`MOTIONS`.
    grid : int
        Vertices per axis of the cubic grid around the mesh (its longest
        side is half the box).
    frames : int
        Frames over t in [0, 1] (at least 2).
    band : float, optional
        Width (domain units) within which the SDF is exact; default 6 cells
        (see :func:`isotrack.scenes.meshsdf.sdf_grid`).
    progress : callable, optional
        ``progress(k, frames)`` after each frame.

    Returns
    -------
    MeshScene
        ``levelset`` a SampledLevelSet without stored derivatives (the
        tracker takes finite differences), ``truth(x0, t)`` the motion,
        ``size`` the mesh's bounding-box diagonal, ``seeds(n)`` ignored in
        favour of the mesh's vertices (``mesh.welded_vertices``).
    """

    if motion not in MOTIONS:
        raise InputError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
    if int(grid) < 8:
        raise InputError(f"grid must have at least 8 vertices per axis, got {grid}")
    if int(frames) < 2:
        raise InputError(f"frames must be at least 2, got {frames}")
    mesh.check_closed()
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2
    L = mesh.extent
    if not L > 0:
        raise InputError(f"{mesh.name}: the mesh is flat or a single point")
    g = Grid((int(grid),) * 3, centre - L, centre + L)
    times = np.linspace(0.0, 1.0, int(frames))
    # the long axis of shear/squash/bend: the longest side of the box
    phi = motion_map(motion, centre, L, axis=int(np.argmax(hi - lo)))
    X, F = mesh.welded_vertices, mesh.welded_faces
    values = np.empty((len(times),) + g.shape)
    for k, t in enumerate(times):  # one SDF per frame, each vectorised
        V = phi(X, t)
        values[k] = sdf_grid(V, F, g, band=band, setup=MeshDistance(V, F))
        if progress is not None:
            progress(k, len(times))
    ls = SampledLevelSet(values, times, g)
    name = getattr(mesh, "path", None) or "mesh"
    return MeshScene(name=f"{name}:{motion}",
                     description=f"{name} under '{motion}' ({len(X)} vertices, "
                                 f"{len(F)} triangles)",
                     levelset=ls, grid=g, times=times, size=mesh.diameter,
                     rigid=motion in RIGID, _truth=lambda x0, t: phi(x0, t),
                     _seeds=lambda n: X, mesh=mesh, motion=motion, _phi=phi)
