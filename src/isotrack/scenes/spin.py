"""Shapes that spin through frames where they are (nearly) symmetric (Theorem 3).

Where a shape has a rotational symmetry, the spin about it leaves F_t
unchanged, so no single frame can see it; these scenes test how the tracker
carries a spin through such frames from the frames around them
(:mod:`isotrack.core.continuity`). All live in the unit box over t in [0, 1]
with exact derivatives unless stated, and carry their exact motion
(``truth``):

- ``ellipse-spin-round``: an ellipse turning at 1.2 rad per unit time while
  its aspect ratio passes through 1 (radii ``r e^{+-k (1 - 2t)^2}``, a circle
  at t = 1/2, elongated 1.5 : 1 at both ends; round to 1e-3 for |t - 1/2| < 0.03,
  so at three of 51 frames);
- ``ellipsoid-spin-spheroid``: the 3D counterpart, an ellipsoid whose two
  equatorial radii cross at t = 1/2 (a spheroid then) while it spins about
  its third axis (oblique to the grid);
- ``circle-rest``, ``sphere-rest``: symmetric in every frame and still;
- ``sphere-spin``: a sphere spinning, which no frame can see;
- ``bar-spin``: the paper's bar (Fig. 11) spinning about its own axis, straight
  until t = 0.3 (a capsule: the spin is invisible) and then bending at its two
  joints by the angles of ``bar`` (60 and 70 degrees), both in the plane through
  the axis; signed distance with finite-difference derivatives. The bend is
  planar because a bend out of that plane (``bar``'s second joint) couples with
  the spin in each frame's own field: the least-energy field of a skew bend
  twists the bar against its spin, so the frames during such a bend show a
  fraction of the spin (a fifth to a quarter at 60^3) whatever happens at the
  symmetric frames. A planar bend is mirror-symmetric about its plane, which the
  spin is not, so the per-frame field sees the spin without that bias. dF/dt is
  a central difference over ``BAR_DT_STEP``, not over the frame spacing as in
  ``bar``: the spin's faint normal part in the first bent frames is of the
  size of that difference's error at 26 frames (the frames 0.5-0.6 then show
  0.88 of the spin, against 0.98-1.09 with the fine step).

The affine scenes move a reference circle or sphere of radius ``r`` by
``x = M(t) X + c``, ``M = R(omega t) Q S(t)``, with ``S`` the diagonal stretch.
"""

from __future__ import annotations

import numpy as np

from ..core.grid import Grid
from ..core.levelset import AnalyticLevelSet
from .affine import AXIS, _affine_scene, _generator, _rotation
from .paper import (
    BAR_JOINTS,
    BAR_LENGTH,
    BAR_RADIUS,
    _fd_gradient,
    _fd_time,
    capsule_chain,
    piecewise_rigid_truth,
)
from .registry import Scene, register

__all__ = ["SPIN_RATE", "ROUND_AT", "BAR_STRAIGHT_UNTIL", "BAR_DT_STEP"]

#: Spin rate (rad per unit time) of the spinning scenes.
SPIN_RATE = 1.2
#: Time at which ``ellipse-spin-round`` and ``ellipsoid-spin-spheroid`` are round.
ROUND_AT = 0.5
#: ``bar-spin`` is straight (a capsule) until this time, then bends.
BAR_STRAIGHT_UNTIL = 0.3
#: Time step of ``bar-spin``'s central differences in time.
BAR_DT_STEP = 1e-4
_STRETCH = np.log(1.5) / 2  # aspect ratio e^{2k (1 - 2t)^2}: 1.5 at both ends
_CENTRE = {2: np.full(2, 0.5), 3: np.full(3, 0.5)}


def _frame_to(axis) -> np.ndarray:
    """A fixed rotation Q taking e_z to ``axis`` (3D)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    e = np.array([0.0, 0.0, 1.0])
    v = np.cross(e, a)
    s, c = np.linalg.norm(v), float(e @ a)
    if s < 1e-12:
        return np.eye(3)
    return _rotation(np.arctan2(s, c), v)


def _spin_stretch(d, omega, stretch):
    """``M(t) = R(omega t) Q S(t)``, ``S = diag(e^{k u}, e^{-k u}[, 1])``, ``u = (1 - 2t)^2``."""
    axis = None if d == 2 else AXIS
    Q = np.eye(2) if d == 2 else _frame_to(AXIS)
    G = _generator(axis)
    sgn = np.zeros(d)
    sgn[:2] = (1.0, -1.0)

    def S(t):
        return np.diag(np.exp(stretch * sgn * (1 - t / ROUND_AT) ** 2))

    def Sdot(t):
        u = 1 - t / ROUND_AT
        return S(t) * (stretch * sgn * (-2 * u / ROUND_AT))

    def M(t):
        return _rotation(omega * t, axis) @ Q @ S(t)

    def Mdot(t):
        R = _rotation(omega * t, axis)
        return omega * G @ R @ Q @ S(t) + R @ Q @ Sdot(t)

    c0 = _CENTRE[d]
    return M, Mdot, (lambda t: c0), (lambda t: np.zeros(d))


def _affine(name, text, radii, *, omega, stretch, grid, frames):
    d = len(radii)
    return _affine_scene(name, text, radii, *_spin_stretch(d, omega, stretch),
                         rigid=stretch == 0.0, grid=grid or (128 if d == 2 else 48),
                         frames=frames)


_R = 0.25
_AFFINE = {  # name: (description, radii, spin rate, stretch rate)
    "ellipse-spin-round": ("2D ellipse turning at 1.2 rad per unit time while its aspect ratio "
                           "passes through 1 (1.5 -> round at t = 0.5 -> 1/1.5)",
                           (_R, _R), SPIN_RATE, _STRETCH),
    "ellipsoid-spin-spheroid": ("3D ellipsoid spinning at 1.2 rad per unit time about its "
                                "short axis, its other two radii crossing (a spheroid at "
                                "t = 0.5)", (_R, _R, 0.6 * _R), SPIN_RATE, _STRETCH),
    "circle-rest": ("2D circle at rest", (_R, _R), 0.0, 0.0),
    "sphere-rest": ("3D sphere at rest", (_R,) * 3, 0.0, 0.0),
    "sphere-spin": ("3D sphere spinning at 1.2 rad per unit time about an oblique axis (a spin "
                    "no frame shows)", (_R,) * 3, SPIN_RATE, 0.0),
}


def _affine_factory(name):
    text, radii, omega, stretch = _AFFINE[name]

    def make(grid, frames):
        return _affine(name, text, radii, omega=omega, stretch=stretch, grid=grid,
                       frames=frames)

    return make


for _name, _entry in _AFFINE.items():
    register(_name, _entry[0])(_affine_factory(_name))


# ------------------------------------------------------------ spinning bar
def _bar_spin(grid, frames):
    """The bar of ``bar`` spun about its own (initial) axis, bending from ``BAR_STRAIGHT_UNTIL``.

    Body motion: the two-joint bend of ``bar`` (60 and 70 degrees), in one plane
    through the axis, eased over [BAR_STRAIGHT_UNTIL, 1]; on top, a rotation by
    ``SPIN_RATE t`` about the line through the box centre along x (the
    straight bar's axis), so ``x = R_x(omega t) (bend_t(X) - p) + p``.
    """
    L, r, J0 = BAR_LENGTH, BAR_RADIUS, BAR_JOINTS
    a1 = a2 = np.array([0.0, 0.0, 1.0])  # a planar bend (see the module docstring)
    th1, th2 = np.deg2rad(60.0), np.deg2rad(70.0)
    ex, p = np.array([1.0, 0.0, 0.0]), np.full(3, 0.5)
    t0 = BAR_STRAIGHT_UNTIL

    def ease(t):
        s = np.clip((t - t0) / (1 - t0), 0.0, 1.0)
        return 0.5 * (1 - np.cos(np.pi * s))

    def transforms(t):
        """Per segment the rigid map ``x = M X + c`` at time t, spin included."""
        R1 = _rotation(th1 * ease(t), a1)
        R2 = _rotation(th2 * ease(t), R1 @ a2)
        p1 = J0[1]
        p2 = R1 @ (J0[2] - p1) + p1
        M3 = R2 @ R1
        body = [(np.eye(3), np.zeros(3)), (R1, p1 - R1 @ p1), (M3, p2 - M3 @ J0[2])]
        S = _rotation(SPIN_RATE * t, ex)
        return [(S @ M, S @ (c - p) + p) for M, c in body]

    def joints(t):
        tr = transforms(t)
        return np.array([tr[0][0] @ J0[0] + tr[0][1], tr[0][0] @ J0[1] + tr[0][1],
                         tr[1][0] @ J0[2] + tr[1][1], tr[2][0] @ J0[3] + tr[2][1]])

    def F(x, t):
        return capsule_chain(x, joints(t), r)[0]

    truth = piecewise_rigid_truth(transforms, J0, r)
    N = grid or 60
    g = Grid((N,) * 3, (0.0,) * 3, (1.0,) * 3)
    times = np.linspace(0.0, 1.0, frames)
    ls = AnalyticLevelSet(F, 3, grad=_fd_gradient(F, g.spacing), dt=_fd_time(F, BAR_DT_STEP),
                          times=times)
    return Scene("bar-spin", "3D bar spinning about its axis, straight (a capsule) until "
                 f"t = {t0:g}, then bending in a plane as in Fig. 11", ls, g, times, size=L + 2 * r,
                 rigid=False, _truth=truth)


register("bar-spin", "3D bar spinning about its axis, straight until t = 0.3, then bending "
         "(Fig. 11)")(_bar_spin)
