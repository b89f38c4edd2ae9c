"""Built-in moving shapes with known ground truth (paper sections 5.1-5.2).

Every scene lives in the unit box, runs over t in [0, 1], and gives an
analytic level set with exact derivatives, a default grid and frame times,
seeds on the initial surface and, where one exists, the exact motion of
points (``truth``).

Affine scenes move a reference ellipse (radii 0.3, 0.2) or ellipsoid (radii
0.3, 0.2, 0.15) centred at the origin by ``x = M(t) X + c(t)``, so
``F_t(x) = F_0(M(t)^-1 (x - c(t)))`` with F_0 the scaled radial function
``rbar (|X / r| - 1)``; the Eulerian velocity is
``V(x, t) = M' M^-1 (x - c) + c'`` and ``dF/dt = -grad F . V`` exactly.

- rigid (Fig. 5, 6): ``*-rotate``, ``*-translate``, ``*-rotate-translate``
  (rotation about the moving centre: the field varies in space and time),
  and in 3D ``ellipsoid-screw`` (rotation with coaxial translation);
- linear non-rigid (Fig. 7): ``*-shear``, ``*-dilate`` with M = exp(A t),
  A not antisymmetric; ``truth`` is the linear motion, which the AKVF is
  not expected to reproduce;
- ``blob`` (Fig. 10): three Gaussians rising, turning by 120 degrees and
  bulging out and in; at t = 1 it is the t = 0 shape turned by 120 degrees
  about the vertical axis and raised by 0.3, so ``truth`` is known at t = 0 and 1;
- ``blobs-merge`` (section 5.6, Fig. 18): two 2D blobs that approach, merge
  and separate again, a temporary change of topology (no ground truth).
"""

from __future__ import annotations

from functools import partial

import numpy as np
from scipy.linalg import expm

from ..core._util import row_norms
from ..core.grid import Grid
from ..core.integrate import project_to_surface
from ..core.levelset import AnalyticLevelSet
from .registry import Scene, register

__all__ = ["RADII"]


# ------------------------------------------------------------------ geometry
def _rotation(theta: float, axis=None) -> np.ndarray:
    if axis is None:
        c, s = np.cos(theta), np.sin(theta)
        return np.array([[c, -s], [s, c]])
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _generator(axis=None) -> np.ndarray:
    """Antisymmetric generator of unit-speed rotation (2D: about e_z; 3D: about ``axis``)."""
    if axis is None:
        return np.array([[0.0, -1.0], [1.0, 0.0]])
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def _fibonacci_sphere(n: int, d: int) -> np.ndarray:
    if d == 2:
        phi = 2 * np.pi * (np.arange(n) + 0.5) / n
        return np.stack([np.cos(phi), np.sin(phi)], axis=1)
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    r = np.sqrt(1 - z**2)
    phi = np.pi * (1 + 5**0.5) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _affine_scene(name, description, radii, M, Mdot, c, cdot, *, rigid, grid, frames):
    """Scene of the ellipse/ellipsoid with ``radii`` moved by x = M(t) X + c(t)."""
    r = np.asarray(radii, float)
    d = len(r)
    rbar = float(np.prod(r) ** (1 / d))

    def F0(X):
        return rbar * (row_norms(X / r) - 1.0)

    def gradF0(X):
        q = row_norms(X / r)
        return rbar * (X / r**2) / np.maximum(q, 1e-300)[:, None]

    maps = {}  # a dict, not lru_cache: closures must pickle (cloudpickle) for process workers

    def at(t):  # the affine map at t, once per frame (F, grad and dt all ask for it)
        out = maps.get(t)
        if out is None:
            Minv = np.linalg.inv(M(t))
            out = (Minv, c(t), Mdot(t) @ Minv, cdot(t))
            if len(maps) > 16:
                maps.clear()
            maps[t] = out
        return out

    def ref(x, t):
        Minv, ct, _, _ = at(float(t))
        return (x - ct) @ Minv.T

    def velocity(x, t):
        _, ct, L, cd = at(float(t))
        return (x - ct) @ L.T + cd

    def F(x, t):
        return F0(ref(x, t))

    def grad(x, t):
        return gradF0(ref(x, t)) @ at(float(t))[0]  # M^-T grad F0, row-wise

    def dt(x, t):
        return -np.einsum("nd,nd->n", grad(x, t), velocity(x, t))

    def truth(x0, t):
        X = ref(x0, 0.0)
        return X @ M(t).T + c(t)

    def seeds(n):
        X = _fibonacci_sphere(n, d) * r
        return X @ M(0.0).T + c(0.0)

    g = Grid((grid,) * d, (0.0,) * d, (1.0,) * d)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(F, d, grad=grad, dt=dt, times=times)
    return Scene(name, description, ls, g, times, size=2 * float(r.max()), rigid=rigid,
                 _truth=truth, _velocity=velocity, _seeds=seeds)


RADII = {2: (0.3, 0.2), 3: (0.3, 0.2, 0.15)}
AXIS = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)  # oblique: no grid-aligned symmetry
CENTER = {2: np.full(2, 0.5), 3: np.full(3, 0.5)}


def _rigid(d, kind):
    omega = np.pi  # half a turn over the sequence
    axis = None if d == 2 else AXIS
    G = _generator(axis)
    c0 = CENTER[d]
    v = {2: np.array([0.12, 0.08]), 3: np.array([0.10, 0.08, 0.05])}[d]
    if kind == "translate":
        rot = 0.0
    else:
        rot = omega
    if kind == "screw":
        v = 0.15 * AXIS
    if kind == "rotate":
        v = np.zeros(d)

    def M(t):
        return _rotation(rot * t, axis)

    def Mdot(t):
        return rot * G @ _rotation(rot * t, axis)

    return M, Mdot, (lambda t: c0 + v * t), (lambda t: v)


def _linear(d, kind):
    A = np.zeros((d, d))
    if kind == "shear":
        A[0, 1] = 0.6
    else:
        A[np.diag_indices(d)] = 0.25
    c0 = CENTER[d]
    return (lambda t: expm(A * t)), (lambda t: A @ expm(A * t)), (lambda t: c0), (
        lambda t: np.zeros(d))


def _make_affine(d, kind, grid, frames):
    shape = "ellipse" if d == 2 else "ellipsoid"
    texts = {
        "rotate": "rigid rotation by half a turn",
        "translate": "rigid translation",
        "rotate-translate": "rotation about the moving centre with translation (non-coaxial)",
        "screw": "rotation with translation along the axis (coaxial)",
        "shear": "linear shear exp(At) (non-rigid)",
        "dilate": "uniform dilation exp(At), 28% larger (non-rigid)",
    }
    rigid = kind not in ("shear", "dilate")
    parts = _rigid(d, kind) if rigid else _linear(d, kind)
    return _affine_scene(f"{shape}-{kind}", f"{d}D {shape}: {texts[kind]}", RADII[d], *parts,
                         rigid=rigid, grid=grid, frames=frames)


def _blob(grid, frames):
    sigma, level = 0.08, 0.3
    up = 0.3

    def centers(t):
        phi = 2 * np.pi * np.arange(3) / 3 + (2 * np.pi / 3) * t
        rho = 0.12 + 0.05 * np.sin(np.pi * t)
        z = 0.35 + up * t
        return np.stack([0.5 + rho * np.cos(phi), 0.5 + rho * np.sin(phi), np.full(3, z)], 1)

    def centers_dot(t):
        phi = 2 * np.pi * np.arange(3) / 3 + (2 * np.pi / 3) * t
        rho = 0.12 + 0.05 * np.sin(np.pi * t)
        rdot = 0.05 * np.pi * np.cos(np.pi * t)
        w = 2 * np.pi / 3
        return np.stack([rdot * np.cos(phi) - rho * w * np.sin(phi),
                         rdot * np.sin(phi) + rho * w * np.cos(phi), np.full(3, up)], 1)

    def gauss(x, t):
        diff = x[:, None, :] - centers(t)[None]  # (n, 3, 3)
        return diff, np.exp(-np.einsum("nkd,nkd->nk", diff, diff) / (2 * sigma**2))

    def F(x, t):
        return level - gauss(x, t)[1].sum(axis=1)

    def grad(x, t):
        diff, e = gauss(x, t)
        return np.einsum("nk,nkd->nd", e, diff) / sigma**2

    def dt(x, t):
        diff, e = gauss(x, t)
        return -np.einsum("nk,nkd,kd->n", e, diff, centers_dot(t)) / sigma**2

    R = _rotation(2 * np.pi / 3, [0.0, 0.0, 1.0])
    axis_pt = np.array([0.5, 0.5, 0.0])

    def truth(x0, t):
        if t == 0.0:
            return x0.copy()
        if abs(t - 1.0) < 1e-12:
            return (x0 - axis_pt) @ R.T + axis_pt + np.array([0.0, 0.0, up])
        return None

    g = Grid((grid,) * 3, (0.0,) * 3, (1.0,) * 3)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(F, 3, grad=grad, dt=dt, times=times)
    return Scene("blob", "3D three-Gaussian blob rising, turning 120 degrees, bulging (Fig. 10)",
                 ls, g, times, size=0.5, rigid=False, _truth=truth)


def _blobs_merge(grid, frames):
    """Two 2D Gaussian blobs that approach, merge and separate again (paper 5.6, Fig. 18).

    ``F_t(x) = level - sum_k exp(-sum_i (x_i - c_ki(t))^2 / (2 sigma_i^2))`` with centres
    ``(m -+ s(t), m)``, ``s(t) = 0.22 - 0.131 sin(pi t)`` and anisotropic widths
    ``sigma = (0.06, 0.10)`` (so the blobs are not near-circles, whose rotation
    the AKVF could not pin down): each blob starts as a near-ellipse with radii
    ~(0.093, 0.155), they merge at t ~ 0.289 (when ``2 exp(-s^2 / (2 sigma_x^2))
    = level``), are joined by a neck until t ~ 0.711 and end where they started.
    The saddle of F_t stays at ``(m, m)``, the grid vertex nearest the centre of
    the box, so the discrete critical point is a grid vertex and the band's
    critical-point exclusion (sections 3.2, 4.3) fires while the neck forms and
    breaks. ``seeds(n)`` puts n/2 points evenly by angle on each blob, starting
    at the facing poles: with the default grid (200) and 51 frames those two are
    stranded in the excluded hole at the merge, as in Fig. 18 (left); whether a
    particle lands in the hole depends on where the frames fall relative to the
    merge. There is no ground truth across the topology change.
    """
    sigma, level = np.array([0.06, 0.10]), 0.3
    n = grid
    m = ((n - 1) // 2) / (n - 1)

    def half(t):
        return 0.22 - 0.131 * np.sin(np.pi * t)

    def centers(t):
        s = half(t)
        return np.array([[m - s, m], [m + s, m]])

    def centers_dot(t):
        sd = -0.131 * np.pi * np.cos(np.pi * t)
        return np.array([[-sd, 0.0], [sd, 0.0]])

    def gauss(x, t):
        diff = x[:, None, :] - centers(t)[None]  # (n, 2, 2)
        return diff, np.exp(-0.5 * np.einsum("nkd,nkd->nk", diff / sigma, diff / sigma))

    def F(x, t):
        return level - gauss(x, t)[1].sum(axis=1)

    def grad(x, t):
        diff, e = gauss(x, t)
        return np.einsum("nk,nkd->nd", e, diff / sigma**2)

    def dt(x, t):
        diff, e = gauss(x, t)
        return -np.einsum("nk,nkd,kd->n", e, diff / sigma**2, centers_dot(t))

    r0 = sigma * np.sqrt(2 * np.log(1 / level))  # radii of one isolated blob

    def seeds(k):
        # evenly by angle on each blob, starting at the facing poles: those on the
        # line between the centres are the ones stranded at the merge

        nl, nr = k - k // 2, k // 2
        phi = np.concatenate([2 * np.pi * np.arange(nl) / nl,
                              np.pi + 2 * np.pi * np.arange(nr) / max(nr, 1)])
        c = centers(0.0)[np.repeat([0, 1], [nl, nr])]
        x = c + r0 * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        return project_to_surface(ls, x, 0.0, iterations=3)[0]

    g = Grid((grid,) * 2, (0.0,) * 2, (1.0,) * 2)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(F, 2, grad=grad, dt=dt, times=times)
    return Scene("blobs-merge", "2D two Gaussian blobs approaching, merging and separating "
                 "(Fig. 18)", ls, g, times, size=float(2 * (half(0.0) + r0[0])), rigid=False,
                 _seeds=seeds)


_KINDS = {2: ("rotate", "translate", "rotate-translate", "shear", "dilate"),
          3: ("rotate", "translate", "rotate-translate", "screw", "shear", "dilate")}
_DEFAULT_GRID = {2: 200, 3: 75}


for _d, _kinds in _KINDS.items():
    for _kind in _kinds:
        register(f"{'ellipse' if _d == 2 else 'ellipsoid'}-{_kind}")(
            partial(lambda d, kind, grid, frames: _make_affine(d, kind, grid or _DEFAULT_GRID[d],
                                                               frames), _d, _kind))
register("blob")(lambda grid, frames: _blob(grid or 75, frames))
register("blobs-merge")(lambda grid, frames: _blobs_merge(grid or 200, frames))
