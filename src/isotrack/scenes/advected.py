"""Level sets as a fluid solver writes them: an SDF advected by MacCormack steps (re-distanced).

A signed distance function is carried by a rigid rotation with the
semi-Lagrangian MacCormack scheme of Selle et al. (2008) - a forward
semi-Lagrangian step, a backward one, half the round-trip error added back,
clamped to the values of the interpolation stencil - on the grid, with as
many steps between frames as the CFL number 0.5 asks for. Optionally every
frame is re-distanced by fast marching (scikit-fmm), as a level-set solver's
reinitialisation does. The exact motion of the initial surface is known, and
the data's own surface differs from it by the scheme's error: the *surface
floor* (:func:`surface_floor`) that no tracker can beat.

Shapes (unit box, rotation by ``angle`` radians over t in [0, 1] about the
box centre; in 3D about the axis (1, 2, 3)):

- ``ellipse``: radii 0.25, 0.15 centred at (0.5, 0.55);
- ``zalesak``: Zalesak's slotted disk, radius 0.15 at (0.5, 0.7), slot 0.05
  wide reaching 0.1 above the disk's bottom (corners and a thin bridge);
- ``ellipsoid``: radii 0.25, 0.18, 0.12 centred at (0.5, 0.5, 0.52).
"""

from __future__ import annotations

import numpy as np

from ..core.grid import Grid
from ..core.integrate import project_to_surface
from ..core.levelset import SampledLevelSet
from ..core.seeding import surface_points
from .registry import Scene, register

__all__ = ["SHAPES", "advected_scene", "fast_marched_scene", "maccormack_step",
           "motion_floor", "surface_floor"]

SHAPES = ("ellipse", "zalesak", "ellipsoid")


def _rotation(theta: float, dim: int) -> np.ndarray:
    if dim == 2:
        c, s = np.cos(theta), np.sin(theta)
        return np.array([[c, -s], [s, c]])
    a = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _initial(shape: str, x: np.ndarray) -> np.ndarray:
    """A level-set function of ``shape`` at points ``x`` (n, d), negative inside."""
    if shape == "ellipse":
        y = (x - [0.5, 0.55]) / [0.25, 0.15]
        return 0.15 * (np.linalg.norm(y, axis=1) - 1.0)
    if shape == "ellipsoid":
        y = (x - [0.5, 0.5, 0.52]) / [0.25, 0.18, 0.12]
        return 0.12 * (np.linalg.norm(y, axis=1) - 1.0)
    # Zalesak: disk minus slot, as max(disk, -slot) (exact distance after re-distancing)
    disk = np.linalg.norm(x - [0.5, 0.7], axis=1) - 0.15
    half = np.array([0.025, 0.125])
    q = np.abs(x - [0.5, 0.625]) - half  # the slot: x in 0.475..0.525, y in 0.5..0.75
    slot = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    return np.maximum(disk, -slot)


def _interp(values: np.ndarray, u: np.ndarray, *, clamp: bool):
    """Multilinear interpolation of grid ``values`` at index coordinates ``u`` (n, d).

    With ``clamp`` also the min and max of the 2^d stencil values (for the limiter).
    """
    d = values.ndim
    shape = np.array(values.shape)
    u = np.clip(u, 0, shape - 1)
    i0 = np.minimum(np.floor(u).astype(np.int64), shape - 2)
    f = u - i0
    flat = values.reshape(-1)
    strides = np.array([int(np.prod(shape[k + 1:])) for k in range(d)])
    out = np.zeros(len(u))
    lo = np.full(len(u), np.inf)
    hi = np.full(len(u), -np.inf)
    for corner in range(2**d):
        bits = [(corner >> (d - 1 - k)) & 1 for k in range(d)]
        w = np.ones(len(u))
        for k in range(d):
            w *= f[:, k] if bits[k] else 1.0 - f[:, k]
        v = flat[(i0 + bits) @ strides]
        out += w * v
        if clamp:
            lo, hi = np.minimum(lo, v), np.maximum(hi, v)
    return out, lo, hi


def maccormack_step(values: np.ndarray, grid: Grid, R: np.ndarray, centre) -> np.ndarray:
    """One MacCormack step (Selle et al. 2008) of ``values`` under ``x -> R (x - c) + c``.

    The semi-Lagrangian step reads the old values at the pre-image
    ``R^T (x - c) + c`` of each vertex (exact characteristics of a rotation);
    the backward step uses ``R``; the corrected value is clamped to the
    forward step's stencil (the limiter that keeps the scheme stable).
    """
    x = grid.points()
    c = np.asarray(centre, float)
    back = (x - c) @ R + c  # R^T (x - c) + c, row-wise
    fwd = (x - c) @ R.T + c

    def to_u(p):  # grid index coordinates
        return (p - grid.lower) / grid.spacing

    flat = values.reshape(-1)
    hat, lo, hi = _interp(values, to_u(back), clamp=True)
    hat_back, _, _ = _interp(hat.reshape(values.shape), to_u(fwd), clamp=False)
    new = hat + 0.5 * (flat - hat_back)
    new = np.clip(new, lo, hi)
    return new.reshape(values.shape)


def advected_scene(shape: str, *, grid: int = 200, frames: int = 26, angle: float = 1.0,
                   redistance: bool = False, cfl: float = 0.5, mesh=None) -> Scene:
    """The sequence of an SDF of ``shape`` advected by a rigid rotation (see module docstring).

    Parameters
    ----------
    shape : {"ellipse", "zalesak", "ellipsoid", "mesh"}
        "mesh": the signed distance of ``mesh`` (a closed :class:`isotrack.io.mesh.Mesh`),
        scaled so that its longest side is 0.5 and centred in the unit box; its seeds
        are the mesh's (welded) vertices, so moved.
    grid : int
        Vertices per axis of the unit box.
    frames : int
        Frames over t in [0, 1].
    angle : float
        Total rotation, radians.
    redistance : bool
        Re-distance every frame by fast marching (scikit-fmm).
    cfl : float
        Largest displacement per step, in cells.

    Returns
    -------
    Scene
        ``levelset`` a SampledLevelSet (values only), ``truth`` the exact rotation,
        ``size`` the shape's diameter.
    """
    import skfmm

    if shape not in SHAPES + ("mesh",) or (shape == "mesh") != (mesh is not None):
        raise ValueError(f"shape must be one of {SHAPES}, or 'mesh' with a mesh; got "
                         f"{shape!r}{' and a mesh' if mesh is not None else ''}")
    dim = 3 if shape in ("ellipsoid", "mesh") else 2
    g = Grid((int(grid),) * dim, (0.0,) * dim, (1.0,) * dim)
    centre = np.full(dim, 0.5)
    times = np.linspace(0.0, 1.0, int(frames))
    if shape == "mesh":
        from .meshsdf import sdf_grid

        lo, hi = mesh.bounds
        scale = 0.5 / float(np.max(hi - lo))
        V = (mesh.welded_vertices - (lo + hi) / 2) * scale + centre
        phi = sdf_grid(V, mesh.welded_faces, g)
        size = float(mesh.diameter) * scale
    else:
        phi = skfmm.distance(_initial(shape, g.points()).reshape(g.shape), dx=g.spacing)
        size = {"ellipse": 0.5, "zalesak": 0.3, "ellipsoid": 0.5}[shape]
    reach = np.sqrt(dim) * 0.5  # largest distance of a vertex from the centre
    values = np.empty((len(times),) + g.shape)
    values[0] = phi
    for k in range(1, len(times)):
        dth = angle * (times[k] - times[k - 1])
        n_sub = max(1, int(np.ceil(abs(dth) * reach / (cfl * g.spacing.min()))))
        R = _rotation(dth / n_sub, dim)
        for _ in range(n_sub):
            phi = maccormack_step(phi, g, R, centre)
        if redistance:
            phi = np.asarray(skfmm.distance(phi, dx=g.spacing))
        values[k] = phi
    ls = SampledLevelSet(values, times, g)

    def truth(x0, t):
        return (x0 - centre) @ _rotation(angle * t, dim).T + centre

    def seeds(n):
        if shape == "mesh":  # the mesh's own vertices: every n-th of them (n 0: all)
            return V[::max(1, len(V) // n) if n else 1]
        return surface_points(SampledLevelSet(values[:1], times[:1], g), g, 0.0, n)

    kind = "re-distanced" if redistance else "advected"
    return Scene(name=f"maccormack-{shape}{'-redistanced' if redistance else ''}",
                 description=f"{shape}: SDF {kind} by MacCormack steps under a rigid rotation",
                 levelset=ls, grid=g, times=times, size=size, rigid=True, _truth=truth,
                 _seeds=seeds)


def fast_marched_scene(*, grid: int = 120, frames: int = 21, dim: int = 2) -> Scene:
    """An ellipse (``dim`` 3: an ellipsoid) moved exactly, each frame re-distanced by fast
    marching from its analytic values.

    The other kind of re-distanced data: a shape whose every frame is exact
    (a procedural model, a segmentation of a rigid object) turned into a
    distance by fast marching. Its surface is within a few thousandths of a
    cell of the exact one; its values off the surface are not (fast marching
    from values that are not a distance leaves them off by about 0.05 cells,
    differently in every frame). 2D: radii 0.25 and 0.15, centred at (0.4, 0.45)
    at t = 0, turning by pi/3 and translating by (0.15, 0.1) over t in [0, 1];
    ``size`` 0.5; seeds: points on the exact ellipse at t = 0. 3D: radii 0.25, 0.18,
    0.12 centred at (0.45, 0.45, 0.48), turning by 1 rad about (1, 2, 3) and
    translating by (0.1, 0.05, 0.04); seeds spread on its first frame's surface.
    """
    import skfmm

    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    g = Grid((int(grid),) * dim, (0.0,) * dim, (1.0,) * dim)
    x = g.points()
    times = np.linspace(0.0, 1.0, int(frames))
    if dim == 2:
        c0, v, om, radii = np.array([0.4, 0.45]), np.array([0.15, 0.1]), np.pi / 3, (0.25, 0.15)
    else:
        c0, v, om = np.array([0.45, 0.45, 0.48]), np.array([0.1, 0.05, 0.04]), 1.0
        radii = (0.25, 0.18, 0.12)

    def frame(t):  # the body frame's coordinates of every vertex: R(t)^T (x - c(t))
        y = (x - c0 - v * t) @ _rotation(om * t, dim) / radii
        return skfmm.distance((np.linalg.norm(y, axis=1) - 1).reshape(g.shape), dx=g.spacing)

    ls = SampledLevelSet(np.stack([frame(t) for t in times]), times, g)

    def truth(x0, t):
        return (np.asarray(x0, float) - c0) @ _rotation(om * t, dim).T + c0 + v * t

    def seeds(n=30):
        if dim == 3:
            return surface_points(ls, g, 0.0, n)
        th = np.linspace(0, 2 * np.pi, int(n), endpoint=False)
        return c0 + np.stack([0.25 * np.cos(th), 0.15 * np.sin(th)], 1)

    shape = "ellipse" if dim == 2 else "ellipsoid"
    return Scene(name=f"fast-marched-{shape}", description=f"{shape} moved exactly, each frame "
                 "re-distanced by fast marching", levelset=ls, grid=g, times=times, size=0.5,
                 rigid=True, _truth=truth, _seeds=seeds)


#: Built-in scenes of this module (``isotrack make-scene NAME``): data as users bring them,
#: values only. ``grid`` None: the scene's default (200^2, 64^3; fast-marched 120^2, 64^3).
_DEFAULT_GRID = {"ellipse": 200, "zalesak": 200, "ellipsoid": 64}
for _shape, _what in (("ellipse", "2D ellipse"), ("zalesak", "2D Zalesak's slotted disk"),
                      ("ellipsoid", "3D ellipsoid")):
    register(f"maccormack-{_shape}",
             f"{_what} rotated 1 rad by MacCormack advection, as a fluid solver writes it "
             f"(values only)")(
        lambda grid, frames, shape=_shape: advected_scene(
            shape, grid=grid or _DEFAULT_GRID[shape], frames=frames))
    register(f"maccormack-{_shape}-redistanced",
             f"{_what} rotated 1 rad by MacCormack advection, re-distanced every frame by "
             f"fast marching (values only)")(
        lambda grid, frames, shape=_shape: advected_scene(
            shape, grid=grid or _DEFAULT_GRID[shape], frames=frames, redistance=True))
register("fast-marched-ellipse", "2D ellipse moved exactly (turning pi/3 and translating), "
         "re-distanced every frame by fast marching (values only)")(
    lambda grid, frames: fast_marched_scene(grid=grid or 120, frames=frames))
register("fast-marched-ellipsoid", "3D ellipsoid moved exactly (turning 1 rad and "
         "translating), re-distanced every frame by fast marching (values only)")(
    lambda grid, frames: fast_marched_scene(grid=grid or 64, frames=frames, dim=3))


def surface_floor(sc: Scene, x0: np.ndarray, t: float) -> np.ndarray:
    """Distance ``(n,)`` from the exactly moved points to the sequence's own surface at ``t``."""

    x = sc.truth(x0, t)
    p, _ = project_to_surface(sc.levelset, x, t, iterations=10)
    return np.linalg.norm(p - x, axis=1)


def motion_floor(sc: Scene, x0: np.ndarray, t: float, *, moved: bool = False) -> np.ndarray:
    """Distance ``(n,)`` from the exactly moved points to where the sequence's own rigid
    motion takes them: the rigid motion that best carries the initial surface onto the
    sequence's surface at ``t`` (least squares of the values there, Gauss-Newton from the
    exact motion), applied to ``x0``.

    :func:`surface_floor` sees only the normal part of the data's departure from the exact
    motion. A solver's surface that lags in its turn (an ellipse advected by MacCormack
    steps and re-distanced every frame turns 0.9953 of the way, by the second moments of its
    frames) moves the points along the surface too, which no surface floor shows: where
    the sequence's own rigid motion takes them is this floor (a fit, not a bound: a tracker
    may end nearer the exact motion). ``x0`` are the points of the initial surface fitted.
    ``moved``: the points ``(n, d)`` where the sequence's rigid motion takes ``x0`` instead.
    """
    if not sc.rigid:
        raise ValueError(f"scene {sc.name!r} does not move rigidly: it has no motion floor")
    from scipy.spatial.transform import Rotation

    x0 = np.asarray(x0, float)
    d = x0.shape[1]
    m = x0.mean(axis=0)
    # the exact motion as a rotation about m and a translation: start there
    Q = sc.truth(np.vstack([m, m + np.eye(d)]), t)
    R, c = (Q[1:] - Q[0]).T, Q[0] - m
    for _ in range(20):
        y = (x0 - m) @ R.T + m + c
        F, G = sc.levelset.value_and_gradient(y, t)
        r = y - m - c  # the lever arms
        if d == 2:
            J = np.column_stack([G[:, 1] * r[:, 0] - G[:, 0] * r[:, 1], G])
        else:
            J = np.column_stack([np.cross(r, G), G])
        step = np.linalg.lstsq(J, -F, rcond=None)[0]
        dR = (_rotation(float(step[0]), 2) if d == 2
              else Rotation.from_rotvec(step[:3]).as_matrix())
        R, c = dR @ R, c + step[-d:]
        if np.abs(step).max() < 1e-12:
            break
    y = (x0 - m) @ R.T + m + c
    return y if moved else np.linalg.norm(y - sc.truth(x0, t), axis=1)
