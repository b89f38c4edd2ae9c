"""Scenes of the paper's experiments (section 5), registered into :mod:`isotrack.scenes`.

``SCENES`` maps a scene name to ``(one-line description, factory)`` where
``factory(grid, frames)`` returns a :class:`isotrack.scenes.Scene`
(``grid`` may be None for the scene's default resolution). Every scene lives
in the unit box and runs over t in [0, 1]. All level sets are negative inside.
Default grids are the paper's (200^2 in 2D, 75^3 in 3D) except ``mcf`` (50^3).

- Table 1 (section 5.4): ``table1-rotate-space``, ``table1-rotate-translate-space``
  (the rigid ellipsoid with gradients by centered differences of the grid
  samples, exact time derivatives) and ``table1-rotate-time``,
  ``table1-rotate-translate-time`` (exact gradients, time derivatives by
  centered differences between frames); :func:`table1` builds them with an
  explicit time step;
- Fig. 11 (5.2): ``bar``, an articulated bar (a chain of three capsules)
  bending at two joints about skew axes, its signed distance function with
  finite-difference derivatives;
- Fig. 13 (5.3): ``pinch-rotate``, a 2D ellipse pinched at its waist by a
  smooth warp while it rotates (every level set carried by the same motion);
- Fig. 14 (5.3): ``pinch``, a 2D sum of two Gaussians pinching, and its two
  re-parametrisations ``pinch-cubic`` (p(F) = F^3 + 3/2 F) and
  ``pinch-scaled`` ((1/10 + |x|^2) F), which share its zero level set;
- Fig. 15 (5.3): ``square-rotate``, the sampled signed distance function of a
  square rotating through 45 degrees (finite-difference derivatives);
- Fig. 16 (5.5): ``barycenter``, convolutional Wasserstein barycenters of two
  2D shapes (the POT package) turned into signed distance functions by fast
  marching;
- Fig. 17 (5.5): ``mcf`` (3D) and ``mcf-2d``, volume-preserving mean
  curvature flow by Smereka's semi-implicit level set scheme
  (:func:`volume_preserving_mcf`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..core.grid import Grid
from ..core.levelset import AnalyticLevelSet, SampledLevelSet
from .registry import Scene, register

__all__ = ["SCENES", "table1", "volume_preserving_mcf", "volume", "capsule_chain",
           "wasserstein_sdfs", "BAR_JOINTS", "BAR_LENGTH", "BAR_RADIUS", "bar_far_from_joints"]


# ------------------------------------------------------------------ helpers
def _rotation2(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _rotation3(theta: float, axis) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _fd_gradient(F, spacing):
    """Centered differences of ``F`` with step ``spacing`` (d,) per axis.

    At grid vertices this equals the centered difference of the grid samples,
    i.e. the gradient a sampled sequence would give.
    """
    h = np.asarray(spacing, float)
    d = len(h)

    def grad(x, t):
        out = np.empty_like(x)
        for k in range(d):  # d pairs of evaluations, each vectorised over the points
            e = np.zeros(d)
            e[k] = h[k]
            out[:, k] = (F(x + e, t) - F(x - e, t)) / (2 * h[k])
        return out

    return grad


def _fd_time(F, step: float):
    """Centered difference in time with the frame step (what a sampled sequence gives)."""

    def dt(x, t):
        return (F(x, t + step) - F(x, t - step)) / (2 * step)

    return dt


def _unit_grid(n: int, d: int) -> Grid:
    return Grid((int(n),) * d, (0.0,) * d, (1.0,) * d)


# ------------------------------------------------------------------ Table 1
def table1(kind: str, derivatives: str, *, grid: int = 75, frames: int | None = None,
           dt: float | None = None) -> Scene:
    """The rigid ellipsoid of Table 1 (section 5.4) with discretised derivatives.

    Parameters
    ----------
    kind : {"rotate", "rotate-translate"}
        Rotation about an oblique axis, or rotation about the moving centre
        with translation (the ``ellipsoid-*`` scenes of :mod:`isotrack.scenes`).
    derivatives : {"space", "time"}
        "space": gradients by centered differences of the grid samples
        (spacing 1 / (grid - 1)), exact time derivatives (Table 1, left);
        "time": exact gradients, time derivatives by centered differences
        between frames ``dt`` apart (Table 1, right).
    grid : int
        Vertices per axis.
    frames : int, optional
        Frames over [0, 1] (default 51); ignored when ``dt`` is given.
    dt : float, optional
        Time step: the frames are ``0, dt, 2 dt, ... <= 1``.

    Returns
    -------
    Scene
        Rigid, with the exact ``velocity`` and ``truth``.

    Examples
    --------
    >>> sc = table1("rotate", "time", grid=30, dt=0.25)
    >>> sc.times.tolist()
    [0.0, 0.25, 0.5, 0.75, 1.0]
    """
    from .registry import get

    if kind not in ("rotate", "rotate-translate"):
        raise ValueError(f"kind must be 'rotate' or 'rotate-translate', got {kind!r}")
    if derivatives not in ("space", "time"):
        raise ValueError(f"derivatives must be 'space' or 'time', got {derivatives!r}")
    if dt is not None:
        if not 0 < dt <= 1:
            raise ValueError(f"dt must lie in (0, 1], got {dt}")
        times = np.arange(0.0, 1.0 + 1e-9, dt)
    else:
        times = np.linspace(0.0, 1.0, 51 if frames is None else int(frames))
    base = get(f"ellipsoid-{kind}", grid=grid, frames=max(len(times), 2))
    ls0 = base.levelset
    if derivatives == "space":
        ls = AnalyticLevelSet(ls0.values, 3, grad=_fd_gradient(ls0.values, base.grid.spacing),
                              dt=ls0.time_derivative, times=times)
        text = "finite-difference gradients, exact time derivatives"
    else:
        step = float(times[1] - times[0]) if len(times) > 1 else 1.0
        ls = AnalyticLevelSet(ls0.values, 3, grad=ls0.gradient, dt=_fd_time(ls0.values, step),
                              times=times)
        text = f"exact gradients, finite-difference time derivatives (dt = {step:.3g})"
    return replace(base, name=f"table1-{kind}-{derivatives}",
                   description=f"Table 1: {base.description}; {text}", levelset=ls,
                   times=times)


def _table1_factory(kind, derivatives):
    def make(grid, frames):
        return table1(kind, derivatives, grid=grid or 75, frames=frames)

    return make


# --------------------------------------------------------- articulated bar
def capsule_chain(x: np.ndarray, joints: np.ndarray, radius: float) -> tuple:
    """Signed distance to a chain of capsules (segments ``joints[i], joints[i+1]``).

    Parameters
    ----------
    x : (n, d) float
    joints : (m + 1, d) float
        End points of the m segments.
    radius : float

    Returns
    -------
    F : (n,) float
        ``min_i (dist(x, segment i) - radius)`` (exact outside the union).
    nearest : (n,) int
        The segment that attains the minimum.
    grad : (n, d) float
        Gradient of F: the unit vector from the nearest point of that segment.
    """
    a, b = joints[:-1], joints[1:]  # (m, d)
    ab = b - a
    rel = x[:, None, :] - a[None]  # (n, m, d)
    s = np.clip(np.einsum("nmd,md->nm", rel, ab) / np.einsum("md,md->m", ab, ab), 0.0, 1.0)
    diff = rel - s[..., None] * ab[None]
    dist = np.linalg.norm(diff, axis=2)
    k = np.argmin(dist, axis=1)
    n = np.arange(len(x))
    dk = np.maximum(dist[n, k], 1e-300)
    return dist[n, k] - radius, k, diff[n, k] / dk[:, None]


BAR_LENGTH, BAR_RADIUS = 0.66, 0.065
#: End points of the bar's three segments at t = 0 (along x through the box centre).
BAR_JOINTS = np.array([[0.5 - BAR_LENGTH / 2 + k * BAR_LENGTH / 3, 0.5, 0.5] for k in range(4)])


def bar_far_from_joints(x0) -> np.ndarray:
    """Which points ``x0`` (n, 3) of the t = 0 bar lie more than 1.5 radii (axially) from
    both of its joints: those that Fig. 11's error counts, away from the bends."""
    x = np.asarray(x0, dtype=float)[:, 0]
    return np.min(np.abs(x[:, None] - BAR_JOINTS[1:3, 0][None]), axis=1) > 1.5 * BAR_RADIUS


def piecewise_rigid_truth(transforms, joints, radius):
    """``truth(x0, t)`` of a capsule chain whose segment i moves by ``transforms(t)[i]``.

    ``transforms(t)`` is a list of ``(M, c)``, one per segment (x -> M x + c);
    each point of the t = 0 chain follows the segment nearest to it.
    """
    def truth(x0, t):
        _, seg, _ = capsule_chain(x0, joints, radius)
        out = np.empty_like(x0)
        for i, (M, c) in enumerate(transforms(t)):  # 3 segments, vectorised over points
            m = seg == i
            out[m] = x0[m] @ M.T + c
        return out

    return truth


def _bar(grid, frames):
    """Three capsules: the first fixed, the second turning about the z axis through joint 1,
    the third also about the (moving) y axis through joint 2 (a line skew to the first)."""
    L, r, J0 = BAR_LENGTH, BAR_RADIUS, BAR_JOINTS
    a1 = np.array([0.0, 0.0, 1.0])
    a2 = np.array([0.0, 1.0, 0.0])
    th1, th2 = np.deg2rad(60.0), np.deg2rad(70.0)

    def ease(t):
        return 0.5 * (1 - np.cos(np.pi * t))

    def transforms(t):
        """Per segment the rigid map ``x = M X + c`` at time t, as ``[(M, c), ...]``."""
        R1 = _rotation3(th1 * ease(t), a1)
        R2 = _rotation3(th2 * ease(t), R1 @ a2)  # the axis moves with the middle segment
        p1 = J0[1]
        p2 = R1 @ (J0[2] - p1) + p1
        out = [(np.eye(3), np.zeros(3))]  # segment 0 stays put
        out.append((R1, p1 - R1 @ p1))  # x = R1 (X - p1) + p1
        M3 = R2 @ R1
        out.append((M3, p2 - M3 @ J0[2]))  # x = R1 R2_0 (X - J2) + p2
        return out

    def joints(t):
        tr = transforms(t)
        pts = [J0[0], J0[1]]
        pts.append(tr[1][0] @ J0[2] + tr[1][1])
        pts.append(tr[2][0] @ J0[3] + tr[2][1])
        return np.array(pts)

    def F(x, t):
        return capsule_chain(x, joints(t), r)[0]

    truth = piecewise_rigid_truth(transforms, J0, r)
    N = grid or 75
    g = _unit_grid(N, 3)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(F, 3, grad=_fd_gradient(F, g.spacing),
                          dt=_fd_time(F, float(times[1] - times[0])), times=times)
    return Scene("bar", "3D articulated bar bending at two joints about skew axes, signed "
                 "distance with finite-difference derivatives (Fig. 11)", ls, g, times,
                 size=L + 2 * r, rigid=False, _truth=truth)


# ------------------------------------------------------------ 2D pinching
PINCH_SIGMA = 0.1
_PINCH_AMPS = np.array([1.0, 0.85])
_PINCH_LEVEL = 0.5
PINCH_AMPLITUDE = 0.5  # the centres' half distance is sigma (0.9 + amplitude sin(pi t))
PINCH_WARP = 0.6  # pinch-rotate: the waist narrows to 1 / (1 + PINCH_WARP) at t = 1/2


def _pinch(grid, frames, *, variant: str = "F"):
    """Two Gaussians moving apart and back along a fixed axis: the waist pinches (Fig. 14)."""
    sigma, amps, level = PINCH_SIGMA, _PINCH_AMPS, _PINCH_LEVEL
    sgn = np.array([1.0, -1.0])
    u = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])

    def geometry(t):
        half = sigma * (0.9 + PINCH_AMPLITUDE * np.sin(np.pi * t))  # centres' half distance
        half_dot = sigma * PINCH_AMPLITUDE * np.pi * np.cos(np.pi * t)
        c = 0.5 + sgn[:, None] * half * u[None]  # (2, 2)
        c_dot = sgn[:, None] * (half_dot * u)[None]
        return c, c_dot

    def parts(x, t):
        c, c_dot = geometry(t)
        diff = x[:, None, :] - c[None]  # (n, 2, 2)
        e = amps * np.exp(-np.einsum("nkd,nkd->nk", diff, diff) / (2 * sigma**2))
        F = level - e.sum(axis=1)
        grad = np.einsum("nk,nkd->nd", e, diff) / sigma**2
        dt = -np.einsum("nk,nkd,kd->n", e, diff, c_dot) / sigma**2
        return F, grad, dt

    if variant == "F":
        def values(x, t):
            return parts(x, t)[0]

        def grad(x, t):
            return parts(x, t)[1]

        def dt(x, t):
            return parts(x, t)[2]
        text = "sum of Gaussians"
    elif variant == "cubic":  # p(F) = F^3 + 3/2 F, p' = 3 F^2 + 3/2 > 0
        def values(x, t):
            F = parts(x, t)[0]
            return F**3 + 1.5 * F

        def grad(x, t):
            F, G, _ = parts(x, t)
            return (3 * F**2 + 1.5)[:, None] * G

        def dt(x, t):
            F, _, D = parts(x, t)
            return (3 * F**2 + 1.5) * D
        text = "p(F) = F^3 + 3/2 F"
    else:  # (1/10 + |x|^2) F
        def values(x, t):
            return (0.1 + np.einsum("nd,nd->n", x, x)) * parts(x, t)[0]

        def grad(x, t):
            F, G, _ = parts(x, t)
            return (0.1 + np.einsum("nd,nd->n", x, x))[:, None] * G + 2 * x * F[:, None]

        def dt(x, t):
            return (0.1 + np.einsum("nd,nd->n", x, x)) * parts(x, t)[2]
        text = "(1/10 + |x|^2) F"

    g = _unit_grid(grid or 200, 2)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(values, 2, grad=grad, dt=dt, times=times)
    name = {"F": "pinch", "cubic": "pinch-cubic", "scaled": "pinch-scaled"}[variant]
    return Scene(name, f"2D two-Gaussian shape pinching, F = {text} (Fig. 14)", ls, g, times,
                 size=0.5, rigid=False)


def _pinch_warp(grid, frames):
    """An ellipse pinched at its waist by a smooth warp and rotated (Fig. 13).

    In the rotating frame ``(u, v)`` the shape is ``{(u, v / m(u, t))}`` for
    the ellipse ``(u / 0.25)^2 + (v / 0.12)^2 <= 1`` with
    ``m = 1 + PINCH_WARP sin(pi t) exp(-u^2 / 0.12^2)``: at t = 1/2 the waist
    is squeezed to 1 / (1 + PINCH_WARP) of its width. F is the scaled radial
    function of the ellipse pulled back through the warp, so every level set
    is carried by the same motion (the assumption of section 3.4); a sum of
    Gaussians (``pinch``) does not have this property, and its AKVF depends
    more on the band width.
    """
    r = np.array([0.25, 0.12])
    rbar = float(np.sqrt(r.prod()))
    w, a, omega = 0.12, PINCH_WARP, np.pi / 2

    def parts(x, t):
        th = np.pi / 6 + omega * t
        c, s = np.cos(th), np.sin(th)
        d = x - 0.5
        u = c * d[:, 0] + s * d[:, 1]
        v = -s * d[:, 0] + c * d[:, 1]
        g = np.exp(-(u**2) / w**2)
        m = 1 + a * np.sin(np.pi * t) * g
        V = v * m
        q = np.maximum(np.sqrt((u / r[0]) ** 2 + (V / r[1]) ** 2), 1e-300)
        F = rbar * (q - 1)
        Fu0, FV = rbar * u / r[0] ** 2 / q, rbar * V / r[1] ** 2 / q
        Fu = Fu0 + FV * v * a * np.sin(np.pi * t) * g * (-2 * u / w**2)
        Fv = FV * m
        grad = np.stack([Fu * c - Fv * s, Fu * s + Fv * c], axis=1)
        dt = omega * (Fu * v - Fv * u) + FV * v * a * np.pi * np.cos(np.pi * t) * g
        return F, grad, dt

    g = _unit_grid(grid or 200, 2)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(lambda x, t: parts(x, t)[0], 2, grad=lambda x, t: parts(x, t)[1],
                          dt=lambda x, t: parts(x, t)[2], times=times)
    return Scene("pinch-rotate", "2D ellipse pinched at the waist by a smooth warp while "
                 "rotating by 90 degrees (Fig. 13)", ls, g, times, size=2 * float(r[0]),
                 rigid=False)


# ---------------------------------------------------------- rotating square
def _square_sdf(x, theta, half=0.2, centre=(0.5, 0.5)):
    X = (x - np.asarray(centre)) @ _rotation2(theta)  # R(-theta) (x - c), row-wise
    q = np.abs(X) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def _square(grid, frames):
    omega = np.pi / 4  # 45 degrees over the sequence
    g = _unit_grid(grid or 200, 2)
    times = np.linspace(0.0, 1.0, frames)
    pts = g.points()
    values = np.stack([_square_sdf(pts, omega * t).reshape(g.shape) for t in times])
    ls = SampledLevelSet(values, times, g)
    c = np.array([0.5, 0.5])

    def truth(x0, t):
        return (x0 - c) @ _rotation2(omega * t).T + c

    def velocity(x, t):
        return omega * (x - c) @ np.array([[0.0, -1.0], [1.0, 0.0]]).T

    return Scene("square-rotate", "2D square's sampled signed distance function rotating "
                 "through 45 degrees, finite-difference derivatives (Fig. 15)", ls, g, times,
                 size=0.4 * np.sqrt(2), rigid=True, _truth=truth, _velocity=velocity)


# ------------------------------------------------ Wasserstein interpolation
def _shape_indicators(g: Grid):
    X, Y = g.meshgrid()
    A = ((X - 0.3) / 0.17) ** 2 + ((Y - 0.33) / 0.1) ** 2 < 1.0  # an ellipse
    th = np.arctan2(Y - 0.66, X - 0.68)
    B = np.hypot(X - 0.68, Y - 0.66) < 0.13 * (1 + 0.3 * np.cos(5 * th))  # a five-point star
    return A.astype(float), B.astype(float)


def wasserstein_sdfs(grid: Grid, times, *, reg: float = 1.8e-3,
                     resolution: int = 100) -> np.ndarray:
    """Signed distance functions of the displacement interpolation of two 2D shapes.

    For each time s the entropic Wasserstein barycenter with weights
    ``(1 - s, s)`` of an ellipse and a five-point star (POT's
    ``ot.bregman.convolutional_barycenter2d``, [SDGP*15]) is computed on a
    ``resolution``^2 grid of the unit square, interpolated (bilinearly) to
    ``grid``, cut at the level whose region has the linearly interpolated
    area, and turned into a signed distance function by fast marching
    (section 5.5, Fig. 16). Every frame, the two ends included, goes through
    the same steps, so the blur of the entropic kernel is the same throughout.

    Parameters
    ----------
    grid : Grid
        A 2D grid on the unit square.
    times : (T,) float in [0, 1]
        Interpolation weights.
    reg : float
        Entropic regularisation: the kernel is ``exp(-|x - y|^2 / reg)``
        (blur ``sqrt(reg / 2)`` in domain units).
    resolution : int
        Vertices per axis of the grid the barycenters are computed on.

    Returns
    -------
    (T, n1, n2) float
    """
    import skfmm
    from scipy.ndimage import map_coordinates

    try:
        import ot
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("the 'barycenter' scene needs the POT package: "
                          "pip install 'isotrack[paper]'") from None
    coarse = _unit_grid(resolution, 2)
    A, B = _shape_indicators(coarse)
    fine_a, fine_b = (m.mean() for m in _shape_indicators(grid))  # area fractions
    hist = np.stack([A / A.sum(), B / B.sum()])
    X, Y = grid.meshgrid()
    coords = np.stack([X / coarse.spacing[0], Y / coarse.spacing[1]])
    h = grid.spacing
    out = []
    for s in np.asarray(times, float):
        # stabThr: the default 1e-30 clips the kernel's tails and splits the barycenter in two
        bar = ot.bregman.convolutional_barycenter2d(hist, reg, np.array([1 - s, s]),
                                                    numItermax=5000, stopThr=1e-7,
                                                    stabThr=1e-300, warn=False)
        bar = map_coordinates(np.asarray(bar, float), coords, order=1)
        level = np.quantile(bar, 1 - ((1 - s) * fine_a + s * fine_b))
        phi = (level - bar) / max(float(bar.max()), 1e-300)
        out.append(np.asarray(skfmm.distance(phi, dx=h), float))
    return np.stack(out)


def _barycenter(grid, frames):
    g = _unit_grid(grid or 200, 2)
    times = np.linspace(0.0, 1.0, frames)
    ls = SampledLevelSet(wasserstein_sdfs(g, times), times, g)
    return Scene("barycenter", "2D shape interpolation by convolutional Wasserstein "
                 "barycenters (POT), signed distance by fast marching (Fig. 16)", ls, g,
                 times, size=0.35, rigid=False)


# ------------------------------------------------ mean curvature flow
def _smooth_heaviside(z, width):
    z = np.clip(z / width, -1.0, 1.0)
    return 0.5 * (1 + z + np.sin(np.pi * z) / np.pi)


def _smooth_delta(z, width):
    inside = np.abs(z) < width
    return np.where(inside, 0.5 * (1 + np.cos(np.pi * z / width)) / width, 0.0)


def volume(phi: np.ndarray, spacing) -> float:
    """Volume (area in 2D) of ``{phi <= 0}`` for a signed distance ``phi`` on a grid.

    Integrates a smoothed Heaviside of width 1.5 cells: second-order
    accurate for signed distance functions.
    """
    h = np.broadcast_to(np.asarray(spacing, float), (phi.ndim,))
    return float(_smooth_heaviside(-phi, 1.5 * h.max()).sum() * np.prod(h))


def _laplacian_symbol(shape, h):
    """Eigenvalues of the Neumann 5/7-point Laplacian in the DCT-II basis, grid shape."""
    lam = 0.0
    for k, (n, hk) in enumerate(zip(shape, h)):
        sh = [1] * len(shape)
        sh[k] = n
        lam = lam + ((2 * np.cos(np.pi * np.arange(n) / n) - 2) / hk**2).reshape(sh)
    return lam


def _curvature(phi, h):
    """Mean curvature div(grad phi / |grad phi|) by centered differences (d * curvature in 3D)."""
    g = np.gradient(phi, *h)
    norm = np.sqrt(sum(gk**2 for gk in g)) + 1e-12
    kappa = sum(np.gradient(gk / norm, hk, axis=k) for k, (gk, hk) in enumerate(zip(g, h)))
    return kappa, norm


def volume_preserving_mcf(phi0: np.ndarray, spacing, n_frames: int, *, duration: float,
                          max_step: float, beta: float = 1.0) -> np.ndarray:
    """Frames of volume-preserving mean curvature flow, phi_t = |grad phi| (kappa - mean kappa).

    The semi-implicit level set scheme of Smereka (2003): the curvature term
    is explicit and a stabilising Laplacian is added implicitly and removed
    explicitly,

        (I - beta dt L) phi^{n+1} = (I - beta dt L) phi^n + dt |grad phi^n| (kappa^n - kbar^n),

    solved exactly by a discrete cosine transform (Neumann boundary). After
    every step phi is shifted by the constant that restores the initial
    :func:`volume` (the discrete counterpart of the mean curvature kbar, the
    Lagrange multiplier of the volume constraint); once a frame it is
    reinitialised to a signed distance by fast marching (each pass moves the
    zero set by a fraction of a cell, so not after every step).

    Parameters
    ----------
    phi0 : (n1, n2[, n3]) float
        Signed distance of the initial shape, inside negative.
    spacing : float or (d,) float
        Grid spacing, in domain units.
    n_frames : int
        Frames to return (the first is ``phi0`` reinitialised).
    duration : float
        Flow time between the first and last frame.
    max_step : float
        Largest time step of the scheme.
    beta : float
        Weight of the stabilising Laplacian.

    Returns
    -------
    (n_frames, n1, n2[, n3]) float
    """
    import skfmm
    from scipy.fft import dctn, idctn

    d = phi0.ndim
    h = np.broadcast_to(np.asarray(spacing, float), (d,))
    width = 1.5 * h.max()
    per_frame = duration / max(n_frames - 1, 1)
    sub = max(1, int(np.ceil(per_frame / max_step)))
    step = per_frame / sub
    lam = _laplacian_symbol(phi0.shape, h)
    phi = np.asarray(skfmm.distance(phi0, dx=h), float)
    target = volume(phi, h)

    def fix_volume(p):
        for _ in range(8):  # Newton on the constant shift c: volume(p - c) = target
            err = volume(p, h) - target
            dv = float(_smooth_delta(p, width).sum() * np.prod(h))
            if dv <= 0 or abs(err) <= 1e-12 * target:
                break
            p = p + err / dv
        return p

    frames = [phi.copy()]
    for _ in range(n_frames - 1):
        for _ in range(sub):
            kappa, gnorm = _curvature(phi, h)
            w = _smooth_delta(phi, width) * gnorm
            kbar = float((kappa * w).sum() / max(w.sum(), 1e-300))
            lap = idctn(lam * dctn(phi, type=2, norm="ortho"), type=2, norm="ortho")
            rhs = phi - beta * step * lap + step * gnorm * (kappa - kbar)
            phi = fix_volume(idctn(dctn(rhs, type=2, norm="ortho") / (1 - beta * step * lam),
                                   type=2, norm="ortho"))
        # reinitialise once a frame: each fast-marching pass moves the zero set a little
        phi = fix_volume(np.asarray(skfmm.distance(phi, dx=h), float))
        frames.append(phi.copy())
    return np.stack(frames)


def _mcf(grid, frames, *, dim):
    g = _unit_grid(grid or (200 if dim == 2 else 50), dim)
    P = g.meshgrid()
    c = 0.5
    if dim == 2:
        X, Y = P[0] - c, P[1] - c
        r, th = np.hypot(X, Y), np.arctan2(Y, X)
        radius = 0.24 * (1 + 0.3 * np.cos(5 * th))  # a five-petal flower
        duration, max_step = 0.006, 4e-5
    else:
        X, Y, Z = P[0] - c, P[1] - c, P[2] - c
        r = np.sqrt(X**2 + Y**2 + Z**2)
        th, ph = np.arccos(np.clip(Z / np.maximum(r, 1e-12), -1, 1)), np.arctan2(Y, X)
        radius = 0.25 * (1 + 0.3 * np.sin(th) ** 3 * np.cos(3 * ph)
                         + 0.1 * (3 * np.cos(th) ** 2 - 1))
        duration, max_step = 0.012, 2.5e-4
    phi0 = r - radius
    times = np.linspace(0.0, 1.0, frames)
    values = volume_preserving_mcf(phi0, g.spacing, frames, duration=duration,
                                   max_step=max_step)
    ls = SampledLevelSet(values, times, g)
    name = "mcf" if dim == 3 else "mcf-2d"
    shape = "bumpy surface" if dim == 3 else "five-petal curve"
    return Scene(name, f"{dim}D {shape} under volume-preserving mean curvature flow "
                 "(Smereka's semi-implicit scheme, Fig. 17)", ls, g, times, size=0.6,
                 rigid=False)


# ------------------------------------------------------------------ registry
SCENES: dict = {
    "table1-rotate-space": ("Table 1: rotating ellipsoid, finite-difference gradients, "
                            "exact time derivatives", _table1_factory("rotate", "space")),
    "table1-rotate-translate-space": ("Table 1: rotating and translating ellipsoid, "
                                      "finite-difference gradients, exact time derivatives",
                                      _table1_factory("rotate-translate", "space")),
    "table1-rotate-time": ("Table 1: rotating ellipsoid, exact gradients, finite-difference "
                           "time derivatives", _table1_factory("rotate", "time")),
    "table1-rotate-translate-time": ("Table 1: rotating and translating ellipsoid, exact "
                                     "gradients, finite-difference time derivatives",
                                     _table1_factory("rotate-translate", "time")),
    "bar": ("3D articulated bar bending at two joints about skew axes (Fig. 11)", _bar),
    "pinch-rotate": ("2D ellipse pinched at the waist while rotating (Fig. 13)", _pinch_warp),
    "pinch": ("2D two-Gaussian shape pinching, F = sum of Gaussians (Fig. 14)",
              lambda grid, frames: _pinch(grid, frames)),
    "pinch-cubic": ("2D pinching shape, p(F) = F^3 + 3/2 F (Fig. 14)",
                    lambda grid, frames: _pinch(grid, frames, variant="cubic")),
    "pinch-scaled": ("2D pinching shape, (1/10 + |x|^2) F (Fig. 14)",
                     lambda grid, frames: _pinch(grid, frames, variant="scaled")),
    "square-rotate": ("2D square's signed distance rotating through 45 degrees (Fig. 15)",
                      _square),
    "barycenter": ("2D Wasserstein shape interpolation (POT), signed distance (Fig. 16)",
                   _barycenter),
    "mcf": ("3D volume-preserving mean curvature flow, Smereka's scheme (Fig. 17)",
            lambda grid, frames: _mcf(grid, frames, dim=3)),
    "mcf-2d": ("2D volume-preserving mean curvature flow, Smereka's scheme (Fig. 17)",
               lambda grid, frames: _mcf(grid, frames, dim=2)),
}
for _name, (_text, _factory) in SCENES.items():
    register(_name, _text, experiment=True)(_factory)
