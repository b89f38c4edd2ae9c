"""Motion through symmetry: weakly determined Killing fields continued in time.

Where a shape has a rotational symmetry, the spin about it leaves F_t
unchanged (Theorem 3) and one frame cannot see it: the solve takes the
least-norm field, with no spin. Near such a frame the spin is seen only
faintly. The paper leaves the fix as future work (section 6, "Symmetries":
consider the AKVFs of several time steps so that temporal continuity is
kept). This module does that in two steps.

Per frame, beside the solve (in parallel with the other frames),
:func:`frame_modes` summarises the field of each connected component of the
band: its rigid part (the least-squares affine Killing field, about a fixed
origin) and the Killing fields that the data barely determine, with their
visibility ``s`` (normal part relative to tangential part; ``s = 0`` for an
exact symmetry; the measure that ``symmetry_rtol`` thresholds). A direction
is *weak* where ``s < weak_rtol``, unless the field is so nearly rigid that
its energy pins the direction anyway (:data:`DETERMINED`): a rigid frame is
never touched.

Then, once over the sequence (:func:`carry_stream`, cheap: a least-squares
problem with a few unknowns per weak frame), the coefficients ``beta`` of the
weak directions in a run of consecutive frames that have any are chosen to
minimise

    sum_k (a_k / tau) sum_j h(s_kj) beta_kj^2 + sum_k (tau / dt_k) || theta_k+1 - theta_k ||_G^2,
    theta_k = theta*_k + D_k beta_k,    h(s) = rho^2 / (1 - rho^2),  rho = s / weak_rtol,

with ``theta*`` the rigid parts of the per-frame fields, ``D`` the rigid
parts of the weak directions' fields and ``G`` the mean of the Killing
fields' Gram matrices over the two frames' points (so that both terms are
mean squared velocities). The time weights make both sums integrals over
time: ``dt_k`` is the spacing of frames k and k + 1, ``a_k`` a frame's share of
time (the mean of the spacings beside it) and ``tau`` the time scale that trades
the two, :data:`CARRY_TIME` of the run's duration, so that the same motion gets
the same coefficients at 26, 51 or 101 frames. The frames just before and after a run have no
weak direction: their rigid parts are fixed and join the run's ends, so a
spin seen on either side (later frames included) is carried into the run. A
run that starts or ends the times tracked has such a frame on one side only:
by default it keeps its least-norm fields, and only with ``ends``
(``Tracker(carry_ends=True)``) is that one side's spin held into it (below).
The first term keeps what a frame sees in proportion to how well it sees it:
an exact symmetry (``h = 0``) takes its spin from the neighbours only, and as
``s -> weak_rtol`` the frame's own value is kept.

``weak_rtol`` trades two cases that the data cannot tell apart (the figures of
this paragraph and the next carry spins into runs open on one side, as ``ends``
does). The bar of
``bar-spin`` at 60^3 (26 frames) shows 0.39 of its true spin at s = 0.075, 0.72
at s = 0.11, 0.91 at s = 0.2: carried from frames with s up to 0.3
(``weak_rtol=0.3``) its straight phase gets 97% of the spin, with 0.1 47%, with
the default 0.05 21% (51 frames: 97%, 47%, 25%). The paper's bar (``bar``,
Fig. 11) starts from rest, and its frames with s = 0.05-0.25 show a spin about
its axis that the truth has only in part (the truth's grows with the skew bend,
from 0): carried back to t = 0 from them, its error away from the joints is, as
``reproduce`` measures it (without continuity / 0.05 / 0.1 / 0.3):

- 50^3, 26 frames (``--quick``): 1.306e-2 / 1.266e-2 / 1.290e-2 / 1.440e-2;
- 75^3, 50 frames (the full run): 1.205e-2 / 1.197e-2 / 1.271e-2 / 1.464e-2.

With ``ends``, of these thresholds 0.05 is the one with which the continuity wins
(or ties) on every analytic case against the least-norm fields: the ellipse and the spheroid
through their round frames, both bars, mean curvature flow (which only 0.1 moves,
by 5e-4 of its figure) and the real-data rows (the same floats at 0.05 and 0.1).
On values-only frames of the paper's bar (``make-scene bar``) none wins at 75^3
and 50 frames: 1.229e-2 without continuity, 1.253e-2 / 1.320e-2 / 1.278e-2 /
1.326e-2 / 1.486e-2 with 0.02 / 0.03 / 0.05 / 0.1 / 0.3 (at 50^3 and 26 frames
all within 0.1 % of 2.939e-2 but 0.3's 2.989e-2); the same values-only
``bar-spin`` keeps 56% / 85% / 108% of its straight phase's spin at 0.05 / 0.1 /
0.3. Where a shape is known to spin through its symmetric frames,
``weak_rtol=0.3`` carries the spin from frames that see it better (with ``ends``
where those frames start or end the sequence).

Runs open on one side. Both bars' weak frames start their sequences, and no
frame before them says whether the shape was spinning. So a run that a
determined frame bounds on one side only is continued only with ``ends``
(:func:`carry_stream`); by default its frames keep their own fields, while runs
between two determined frames (the ellipse's and the spheroid's round frames,
elongated before and after) are continued as above. Then the paper's bar is
solved as without continuity at every threshold, the same floats, analytic and
values-only (1.306e-2 at 50^3, 1.205e-2 at 75^3; values-only 2.939e-2 and
1.229e-2); the ellipse and the spheroid keep 1.0019 and 1.0162 of their
rotation (values-only 1.0034 and 1.0168); ``bar-spin`` keeps its least-norm
0.57 unless told (``weak_rtol=0.3`` with ``ends``: 0.995, its straight phase
97%; values-only 1.014 and 108%). With ``ends`` the figures are those above.

Where the bar's spin goes (``benchmarks/spin_through_symmetry.py --frames``):
not into the solve, which returns a Killing field K exactly from data ``n . K``,
but into the data: at the joints' creases the finite-difference gradient
disagrees with F_t, and a unit spin as F itself shows it (F's derivative along
K) comes back at 0.58 (s = 0.076), 0.80 (0.11), 0.96 (0.17); with the capsules'
exact gradient ``weak_rtol=0.1`` gives the straight phase 90%. Weights alone do not
separate the two scenes: of some 60 choices of h and of the threshold, each
that gives the straight phase 90% gives the bar 1.47e-2 or more. Dividing each
frame's value by that response (one more solve per weak direction) reaches
0.92 at 1.32e-2 for one tuning at 26 frames, but 0.83 at 51 frames. One-sided
differences at the creases (the kink test of sampled data, applied to the scenes'
analytic F) do not mend the data: the straight phase gets 41% and the paper's bar
1.58e-2 (50^3, 26 frames) instead of 1.33e-2. The same scene sampled (values only, so
with the sampled data's derivatives and robust constraint) gets 84% at 26 frames and
53% at 51. The
normal data themselves hold the spin: a rigid fit of the field's normal part
alone sees 0.95 of it at s = 0.041 and 1.0 from s = 0.076. Taken as each weak
frame's value (``weak_rtol=0.2``), it gives the straight phase 107% (26
frames) and 94% (51), and the paper's bar 1.39e-2 (50^3, 26 frames; 1.34e-2
without continuity) and 1.22e-2 (75^3, 50 frames; 1.20e-2 without, 1.23e-2
with 0.1): the bar's error does not follow the whole body's rigid
part, which for the bar moves its fixed first segment too.

Two more rules that do not separate them (``bar`` at 50^3, ``bar-spin`` at 60^3, 26
frames each). The spin as most of the body shows it (the median over 12 slabs across
the weak axis of each slab's coefficient, where the whole body's is a mean): the
paper's bar's own fields already spin its fixed first segment, 0.01-0.02 (in RMS
velocity of a unit direction) in each of its slabs at s = 0.1-0.2, so the median is
the mean (0.013-0.024 against 0.012-0.030). Carrying only into runs that a determined
frame bounds (so that a sequence weak throughout keeps its least-norm fields): at
``weak_rtol=0.3`` that leaves the paper's bar as solved without continuity (its s
never exceeds 0.245; 1.306e-2) and ``bar-spin`` at 97%, but also leaves the ellipse
and the spheroid through their round frames without spin, since theirs peak at 0.29
and 0.20.

Before, the weights were per frame (as ``carry`` without times still does):
the frames' own terms added up with their number while first differences
shrank with the spacing, so finer frames leaned more on what each frame
shows, and the spin carried fell with the frame count. ``bar-spin``'s
straight phase at 60^3 got 47% / 27% of its spin at 26 / 51 frames (0.1),
97% / 70% with ``weak_rtol=0.3``, 84% / 53% sampled (values only), and with
the capsules' exact gradients 90% / 80% / 69% at 26 / 51 / 101 frames. With
the time weights: 47% / 47%, 97% / 97%, 84% / 76% and 90% / 89% / 88%. ``tau``
is the spacing of 26 frames, at which the weights were chosen, so 26-frame runs
are unchanged. The paper's bar at 75^3 and 50 frames (the full ``reproduce``)
moves from 1.23e-2 to 1.27e-2 (1.20e-2 without continuity): at 50 frames it
had leaned on its own frames. ``tau`` at the spacing of 50 frames instead
keeps that figure and improves ``reproduce --quick``'s (1.33e-2 -> 1.31e-2), but
takes ``bar-spin`` with ``weak_rtol=0.3`` to 70% at both frame counts.

The field of a weak frame gets ``sum_j beta_j (K_j - (n . K_j) n)`` at its
band vertices, K_j the Killing field of direction j: its normal part, the
data's, is unchanged.

What it does not do. A frame without weak directions is not touched (rigid
analytic scenes stay exact). The first-difference penalty is a discrete
Laplacian: the carried coefficients are weighted means of what the frames
show (a maximum principle), so no spin larger than any seen is invented; at
the ends of the sequence the spin is held (with ``ends``; by default not at
all), not extrapolated; a spin that no
frame shows (a spinning sphere) stays zero: where nothing fixes a direction,
the minimum-norm solution is taken. A single :meth:`Tracker.field` is the
frame's own least-norm field; :meth:`Tracker.fields` and :meth:`Tracker.track`
continue it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ._util import column_means, row_norms
from .field import VelocityField
from .killing import killing_fields
from .parallel import pack_field, unpack_field
from .solvers.nullspace import visibility

__all__ = ["FrameModes", "frame_modes", "carry", "carry_stream", "apply_correction",
           "run_start", "MAX_RUN", "CARRY_TIME"]

#: Longest run of weak frames held back before its correction is released (memory bound:
#: each held frame is kept packed, its band only); a longer run is solved in pieces, each
#: continuing from the last piece's corrected rigid part.
MAX_RUN = 64
#: Time scale of the carry (:func:`carry`'s ``tau``) as a fraction of the run's duration:
#: the spacing of 26 frames, at which the weights were chosen.
CARRY_TIME = 1.0 / 25
#: A direction is determined, whatever its visibility ``s``, where ``s`` exceeds this many
#: times the field's departure from rigid ``e`` (RMS of V minus its rigid part, relative
#: to the RMS of V; what a frame shows of a direction is off by about ``e / s``): a rigid
#: frame (``e`` ~ 1e-11) is never touched, nor one whose only departure is the error of
#: finite differences (the rigid ellipsoid of Table 1: ``e`` = 0.002-0.012, s >= 0.17).
DETERMINED = 10.0


@dataclass
class Component:
    """One connected component of the band at one frame (all arrays in Killing coordinates
    ``theta = (b, w)``: ``V(x) = b + W (x - origin)``, translations first).

    Attributes
    ----------
    centroid : (d,) float
    radius : float
        RMS distance of the component's vertices from their centroid.
    gram : (r, r) float
        ``mean_i R_i^T R_i`` over the component's vertices (r = 3 in 2D, 6 in 3D).
    theta : (r,) float
        Rigid part of the field: the least-squares Killing field.
    weak : (r, j) float
        The weak directions, unit RMS velocity (``c^T gram c = 1``).
    visibility : (j,) float
        Their ``s`` (normal part / tangential part).
    shift : (r, j) float
        Rigid part of each weak direction's correction field ``K - (n . K) n``.
    """

    centroid: np.ndarray
    radius: float
    gram: np.ndarray
    theta: np.ndarray
    weak: np.ndarray
    visibility: np.ndarray
    shift: np.ndarray


@dataclass
class FrameModes:
    """The per-frame summary that the continuity pass needs (small; it travels with the field).

    Attributes
    ----------
    origin : (d,) float
        Centre of the Killing coordinates (the same for every frame: the grid's centre).
    weak_rtol : float
    components : list of Component
    label : (nv,) int32 or None
        Component of each band vertex; only where some component has weak directions.
    """

    origin: np.ndarray
    weak_rtol: float
    components: list = field(default_factory=list)
    label: np.ndarray | None = None

    @property
    def has_weak(self) -> bool:
        return any(c.weak.shape[1] for c in self.components)


def _recentre(c, centre, origin):
    """Killing coefficients about ``centre`` -> about ``origin`` (columns of ``c`` (r, j))."""
    d = len(origin)
    R = killing_fields(np.asarray(origin, float)[None], center=centre)[0]  # (d, r)
    return np.concatenate([R @ c, c[d:]], axis=0)


def _gram(y):
    """``mean_i R_i^T R_i`` of the affine Killing fields about 0 at points ``y`` (n, d), (r, r).

    From the first and second moments of ``y``, without forming R
    (:func:`isotrack.core.killing.killing_fields` is the reference; a test checks).
    """
    n, d = y.shape
    m = column_means(y)
    M = (y.T @ y) / n
    if d == 2:
        return np.array([[1.0, 0.0, -m[1]], [0.0, 1.0, m[0]], [-m[1], m[0], M[0, 0] + M[1, 1]]])
    G = np.eye(6)
    G[:3, 3:] = np.cross(np.eye(3), m).T  # column k: e_k x m
    G[3:, :3] = G[:3, 3:].T
    G[3:, 3:] = np.trace(M) * np.eye(3) - M
    return G


def _project(y, v):
    """``mean_i R_i^T v_i`` for fields ``v`` (n, d, j) at points ``y`` (n, d): (r, j)."""
    if y.shape[1] == 2:
        rot = -y[:, 1, None] * v[:, 0] + y[:, 0, None] * v[:, 1]
        return np.concatenate([column_means(v), column_means(rot)[None]], axis=0)
    y0, y1, y2 = (y[:, k, None] for k in range(3))
    rot = np.stack([y1 * v[:, 2] - y2 * v[:, 1], y2 * v[:, 0] - y0 * v[:, 2],
                    y0 * v[:, 1] - y1 * v[:, 0]], axis=1)  # y x v
    return np.concatenate([column_means(v), column_means(rot)], axis=0)


def _killing_at(y, C):
    """The Killing fields ``R C`` at points ``y`` (n, d), coefficients ``C`` (r, j): (n, d, j)."""
    d = y.shape[1]
    if d == 2:
        Jy = np.stack([-y[:, 1], y[:, 0]], axis=1)
        return C[None, :2] + Jy[:, :, None] * C[None, 2:3]
    w0, w1, w2 = C[3], C[4], C[5]
    y0, y1, y2 = (y[:, k, None] for k in range(3))
    rot = np.stack([w1 * y2 - w2 * y1, w2 * y0 - w0 * y2, w0 * y1 - w1 * y0], axis=1)  # w x y
    return C[None, :3] + rot


def frame_modes(band, normals, frames, values, nbr, present, *, origin,
                weak_rtol, components=None, vis=None) -> FrameModes:
    """Rigid parts and weakly determined Killing fields of one frame's field, per component.

    A Killing direction K (unit RMS velocity) is weak where its visibility ``s``,
    the RMS of its normal part relative to that of its part in ``frames`` (the
    tracker's symmetry test, the same numbers), is below ``weak_rtol`` times the
    largest (or 1), unless the field is so nearly rigid that it fixes K anyway
    (:data:`DETERMINED`).

    Parameters
    ----------
    band : Band
    normals : (nv, d) float
        Unit normals ``grad F / |grad F|`` at the band vertices.
    frames : (nv, d, q) float
        The solve's frames (``q = d - 1`` tangents, or the identity).
    values : (nv, d) float
        The field at the band vertices.
    nbr, present : (nv, n_off)
        The band's vertex graph (:func:`isotrack.core.killing.stencil_blocks`).
    origin : (d,) float
        Centre of the Killing coordinates, the same for every frame.
    weak_rtol : float
        Visibility below which a direction is weak.
    components : (n_comp, label), optional
        The graph's connected components where the caller has them (``nbr`` and
        ``present`` are then not read).
    vis : Visibility, optional
        The frame's :func:`isotrack.core.solvers.visibility`, where the solve's
        set-up measured it (``nbr``, ``present``, ``components`` and ``frames``
        are then not read).

    Returns
    -------
    FrameModes
    """
    from ._kernels import components as graph_components  # (numba loads with the first frame)

    points = band.points
    origin = np.asarray(origin, float)
    if vis is None:
        graph = graph_components(nbr, present) if components is None else components
        vis = visibility(points, normals, frames, graph)  # as the tracker's symmetry test
    n_comp, label, m0 = vis.n_comp, vis.label, vis.centre
    comps = []
    for c in range(n_comp):
        sel = slice(None) if n_comp == 1 else label == c
        x = points[sel]
        n_c = len(x)
        s, U, scale = vis.s[c], vis.U[c], vis.scale[c]  # s ascending
        yo = x - origin
        G = _gram(yo)
        V = values[sel]
        theta = np.linalg.solve(G, _project(yo, V[:, :, None])[:, 0])
        res = V - _killing_at(yo, theta[:, None])[:, :, 0]
        speed = float(np.einsum("nd,nd->", V, V))
        nonrigid = np.sqrt(float(np.einsum("nd,nd->", res, res)) / speed) if speed > 0 else np.inf
        keep = (s < weak_rtol * max(1.0, float(s.max()))) & (s <= DETERMINED * nonrigid)
        C = _recentre(U[:, keep] / scale[:, None], m0, origin)
        C = C / np.sqrt(np.einsum("rj,rs,sj->j", C, G, C))
        K = _killing_at(yo, C)  # the weak Killing fields at the vertices
        nrm = normals[sel]
        u = K - nrm[:, :, None] * np.einsum("nd,ndj->nj", nrm, K)[:, None, :]
        D = np.linalg.solve(G, _project(yo, u))
        cen = column_means(x)
        rad = float(np.sqrt(np.einsum("nd,nd->", x - cen, x - cen) / n_c))
        comps.append(Component(cen, rad, G, theta, C, s[keep], D))
    out = FrameModes(origin, float(weak_rtol), comps)
    if out.has_weak:
        out.label = np.asarray(label, dtype=np.int32)
    return out


# ------------------------------------------------------------ second pass
def _match(a: FrameModes, b: FrameModes):
    """Pairs ``(i, k)`` of components of consecutive frames that are the same body.

    Mutual nearest centroids, closer than the larger of the two RMS radii.
    """
    if not a.components or not b.components:
        return []
    ca = np.array([c.centroid for c in a.components])
    cb = np.array([c.centroid for c in b.components])
    dist = np.linalg.norm(ca[:, None] - cb[None], axis=2)
    pairs = []
    for i in range(len(ca)):
        k = int(np.argmin(dist[i]))
        if int(np.argmin(dist[:, k])) == i and dist[i, k] < max(a.components[i].radius,
                                                                 b.components[k].radius):
            pairs.append((i, k))
    return pairs


def _sqrt_psd(G):
    """``L^T`` with ``L L^T = G`` for a symmetric positive semi-definite G (eigenvalues >= 0)."""
    lam, U = np.linalg.eigh(0.5 * (G + G.T))
    return (U * np.sqrt(np.maximum(lam, 0.0))).T


def _time_weights(n: int, times, tau):
    """Per frame the factor of its own term, per difference that of its rows (see carry).

    A time may be None (a missing boundary): the frame beside it takes its share of
    time from its other side, and the difference to it, which :func:`carry` skips
    anyway, gets 1."""
    if times is None or tau is None or n < 2:
        return np.ones(n), np.ones(max(n - 1, 0))
    t = np.array([np.nan if x is None else float(x) for x in times])
    gap = np.diff(t)
    if not (len(t) == n and np.all(np.isnan(gap) | (gap > 0)) and tau > 0):
        raise ValueError("carry: times must increase, one per frame, and tau be positive")
    left, right = np.r_[np.nan, gap], np.r_[gap, np.nan]
    share = np.where(np.isnan(left), right,
                     np.where(np.isnan(right), left, 0.5 * (left + right)))
    share = np.where(np.isnan(share), tau, share)  # no neighbour: nothing to trade against
    return share / tau, np.sqrt(tau / np.where(np.isnan(gap), tau, gap))


def carry(modes: list, times=None, tau=None) -> list:
    """The coefficients of the weak directions of consecutive frames (the least squares above).

    Parameters
    ----------
    modes : list of FrameModes or None
        Consecutive frames; None breaks the chain (a frame without a summary).
    times : (len(modes),) float, optional
        The frames' times (None where a frame is missing). With ``tau``, the two
        sums become integrals in time: a frame's own term is weighted by its share
        of time ``a_k`` (the mean of the spacings beside it, the one spacing next to
        a missing time) over ``tau``, a first difference by ``tau`` over its
        spacing, so the same motion gives the same coefficients whatever the frame
        count. Without them every frame and every difference counts once (as if
        ``tau`` were the spacing).
    tau : float, optional
        The time scale that trades the two terms (:data:`CARRY_TIME`).

    Returns
    -------
    list of list of (j,) float arrays
        ``beta[k][c]``: the coefficients of component c's weak directions at frame k
        (empty arrays where there are none).
    """
    offs, n = [], 0
    for m in modes:
        row = []
        for c in (m.components if m is not None else []):
            row.append(n)
            n += c.weak.shape[1]
        offs.append(row)
    beta = [[np.zeros(c.weak.shape[1]) for c in (m.components if m is not None else [])]
            for m in modes]
    if n == 0:
        return beta
    own, step = _time_weights(len(modes), times, tau)
    rows, rhs = [], []
    for k, m in enumerate(modes):  # data: what each frame sees, as well as it sees it
        if m is None:
            continue
        for ci, c in enumerate(m.components):
            rho = np.minimum(c.visibility / m.weak_rtol, 1.0 - 1e-12)
            h = own[k] * rho**2 / (1.0 - rho**2)  # 0 for a symmetry, fixed as s -> weak_rtol
            for j in range(len(h)):
                row = np.zeros(n)
                row[offs[k][ci] + j] = np.sqrt(h[j])
                rows.append(row)
                rhs.append(0.0)
    for k in range(len(modes) - 1):  # smoothness: rigid parts of consecutive frames
        a, b = modes[k], modes[k + 1]
        if a is None or b is None:
            continue
        for ia, ib in _match(a, b):
            ca, cb = a.components[ia], b.components[ib]
            if not (ca.weak.shape[1] or cb.weak.shape[1]):
                continue
            L = step[k] * _sqrt_psd(0.5 * (ca.gram + cb.gram))  # (r, r)
            block = np.zeros((L.shape[0], n))
            block[:, offs[k + 1][ib]: offs[k + 1][ib] + cb.weak.shape[1]] = L @ cb.shift
            block[:, offs[k][ia]: offs[k][ia] + ca.weak.shape[1]] = -(L @ ca.shift)
            rows.extend(block)
            rhs.extend(L @ (ca.theta - cb.theta))
    A, y = np.array(rows), np.array(rhs)
    x = np.linalg.lstsq(A, y, rcond=1e-12)[0]  # minimum norm where nothing fixes a direction
    for k, m in enumerate(modes):
        for ci, c in enumerate(m.components if m is not None else []):
            beta[k][ci] = x[offs[k][ci]: offs[k][ci] + c.weak.shape[1]]
    return beta


def apply_correction(field, beta):
    """The field with ``sum_j beta_j (K_j - (n . K_j) n)`` added on each weak component.

    Returns a new :class:`~isotrack.core.field.VelocityField` (same band, info and
    timings, ``modes`` kept) or ``field`` itself where every coefficient is zero.
    """

    m = field.modes
    if not any(np.any(b != 0) for b in beta):
        return field
    band = field.band
    V = field.vertex_values.copy()
    g = band.grad
    normals = g / row_norms(g)[:, None]
    many = len(m.components) > 1
    for ci, (c, b) in enumerate(zip(m.components, beta)):
        if not len(b) or not np.any(b != 0):
            continue
        sel = m.label == ci if many else slice(None)
        K = _killing_at(band.points[sel] - m.origin, (c.weak @ b)[:, None])[:, :, 0]
        nrm = normals[sel]
        V[sel] += K - nrm * np.einsum("nd,nd->n", nrm, K)[:, None]
    out = VelocityField(band, V, time=field.time, info=field.info, timings=field.timings)
    out.modes, out.gradient_order = m, field.gradient_order
    return out


def _fixed(m: FrameModes, beta) -> FrameModes:
    """``m`` with its weak directions fixed at ``beta`` (a boundary for the next piece)."""
    comps = []
    for c, b in zip(m.components, beta):
        r = len(c.theta)
        comps.append(replace(c, theta=c.theta + c.shift @ b, weak=np.zeros((r, 0)),
                             visibility=np.zeros(0), shift=np.zeros((r, 0))))
    return FrameModes(m.origin, m.weak_rtol, comps)


def _solve_run(before, run, after, grid, tau=None):
    """Correct the held frames ``run`` (packed) between boundaries ``(modes, time)``; the
    corrected fields in order and their coefficients."""

    chain = [before[0]] + [p["modes"] for p in run] + [after[0]]
    times = [before[1]] + [float(p["time"]) for p in run] + [after[1]]
    beta = carry(chain, times, tau)[1:-1]
    fields = []
    for p, b in zip(run, beta):
        fields.append(_marked(apply_correction(unpack_field(p, grid), b), "carried"))
    return fields, beta


def _release(before, run, after, grid, tau, ends):
    """The held frames ``run`` (packed) and their coefficients: continued where a summary
    bounds the run on the right too (its left one always does, where it was held without
    ``ends``) or with ``ends``; else as solved, marked open (coefficients None)."""
    if ends or after[0] is not None:
        return _solve_run(before, run, after, grid, tau)
    return [_marked(unpack_field(p, grid), "open") for p in run], None


def _marked(field, what):
    """``field``, marked: ``field.continuity = what`` (what the pass did with it)."""
    field.continuity = what
    return field


def carry_stream(fields, grid, *, max_run: int = MAX_RUN, tau=None, ends: bool = False):
    """Fields in time order -> the same fields with weak directions continued in time.

    Frames without weak directions pass at once; a run of frames with weak
    directions is held (packed: its band arrays only) until the next frame
    without, then corrected together (:func:`carry`) and released in order.
    Each field must carry ``modes`` (:func:`frame_modes`; None: passed as is,
    and it breaks the chain). ``tau``: the carry's time scale (:func:`carry`;
    None: per frame).

    ``ends``: what becomes of a run that a frame without weak directions bounds on
    one side only (it starts the sequence, ends it, or meets a frame without a
    summary). False (default): it passes as solved, its frames' own least-norm
    fields, since one side's spin held into it is a guess the data cannot check (a
    bar at rest that starts to bend with a twist shows the same frames as one that
    spun before it bent). True: the spin seen on its one side is held into it. A
    run bounded on both sides is continued either way. A run longer than
    ``max_run`` is solved in pieces, each continuing from the last one's
    corrected rigid part, with ``ends``; without, the whole run passes as solved
    (its right side comes too late to be seen).
    """

    none = (None, None)
    before, run = none, []
    for f in fields:
        m = getattr(f, "modes", None)
        if m is None or not m.has_weak:
            if run:
                yield from _release(before, run, (m, f.time), grid, tau, ends)[0]
                run = []
            before = (m, f.time)
            yield f
            continue
        if before[0] is None and not ends:  # a run open on its left passes as solved
            yield _marked(f, "open")
            continue
        p = pack_field(f)
        p["modes"] = m
        run.append(p)
        if len(run) >= max_run:  # the next piece goes on from this one's end (with ends)
            out, beta = _release(before, run, none, grid, tau, ends)
            before = none if beta is None else (_fixed(run[-1]["modes"], beta[-1]),
                                                run[-1]["time"])
            run = []
            yield from out
    if run:
        yield from _release(before, run, none, grid, tau, ends)[0]


def run_start(field_at, times, start: int) -> int:
    """The frame from which a resumed run must recompute its fields to give the same floats.

    The last frame at or before ``start`` that has no weak direction (frames before
    it do not reach ``start``'s correction), or 0. ``field_at(t)`` is the per-frame field.
    """
    k = start
    while k > 0:
        m = getattr(field_at(times[k]), "modes", None)
        if m is None or not m.has_weak:
            break
        k -= 1
    return k
