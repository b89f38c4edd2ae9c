"""The known null space of the reduced system and its slowest modes (Theorem 3).

:func:`visibility` measures how well one frame's normal data see each Killing
field; :func:`slow_modes` takes the null space and the deflation space from
it; :class:`Complement` projects onto
the orthogonal complement of the null space, in any array module: the one
projection every solver applies to the right-hand side, the operator, the
preconditioner and the result, so that the solution is the least-norm one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._util import column_means, column_sums

__all__ = ["Complement", "Visibility", "visibility", "slow_modes"]


class Complement:
    """``v -> v - U (U^T v)``: the orthogonal complement of the columns of ``U``.

    Parameters
    ----------
    U : (n, k) host array with orthonormal columns, or None
        The (near-)null space; None or k = 0 gives the identity.
    xp : array module
        Where the vectors live (``U`` is transferred there once).
    """

    def __init__(self, U, *, xp=np):
        self.U = None
        if U is not None and U.shape[1]:
            self.U = U if xp is np else xp.asarray(np.ascontiguousarray(U), dtype=np.float64)

    @property
    def trivial(self) -> bool:
        return self.U is None

    def __call__(self, v):
        return v if self.U is None else v - self.U @ (self.U.T @ v)


@dataclass
class Visibility:
    """How well one frame's normal data see each Killing field, per connected component.

    The Killing fields R (about ``centre``) are scaled to unit RMS tangential
    part on a component, ``R / scale``; the singular values ``s`` of their
    normal parts (RMS over the component's vertices) say how much of each
    direction the normal data show: ``s = 0`` for an exact symmetry (Theorem 3).
    The null space (:func:`slow_modes`) and the continuity's weak directions
    (:func:`isotrack.core.continuity.frame_modes`) both read it: one frame
    measures it once.

    Attributes
    ----------
    centre : (d,) float
        Centroid of the band's vertices, the Killing fields' centre.
    n_comp : int
    label : (nv,) int
        Component of each vertex.
    s : list of (r,) float
        Per component, ascending.
    U : list of (r, r) float
        Per component, the directions of ``s`` (columns), in scaled coordinates:
        direction j is the Killing field with coefficients ``U[:, j] / scale``.
    scale : list of (r,) float
    frame_part : (nv, q, r) float or None
        ``Z^T R`` at the vertices, the tangential parts; the null space and the
        deflation vectors are made of it (drop it after: ``nv q r`` floats).
    """

    centre: np.ndarray
    n_comp: int
    label: np.ndarray
    s: list
    U: list
    scale: list
    frame_part: np.ndarray | None = None


def visibility(points, normals, Z, components) -> Visibility:
    """The :class:`Visibility` of the Killing fields at band vertices ``points`` (nv, d).

    ``normals`` (nv, d) unit normals, ``Z`` (nv, d, q) the frames of the
    unknowns, ``components`` ``(n_comp, label)`` of the band's vertex graph
    (:func:`isotrack.core._kernels.components`).
    """
    from ..killing import killing_frame_part

    n_comp, label = components
    centre = column_means(points)
    y = points - centre  # the Killing fields about the centroid
    ZR = killing_frame_part(Z, y)  # tangential part, reduced coordinates (nv, q, r)
    NR = killing_frame_part(normals[:, :, None], y)[:, 0, :]  # normal part (nv, r)
    r = ZR.shape[2]
    out = Visibility(centre, n_comp, label, [], [], [], ZR)
    for c in range(n_comp):  # components are few; each step is vectorised
        sel = slice(None) if n_comp == 1 else label == c  # one component: views, no copies
        # the singular values and right vectors of NR / (sqrt(n) scale), from its r x r
        # Gram matrix (symmetry_rtol, 1e-3, is far above the round-off it squares)
        Zc, Nc = ZR[sel].reshape(-1, r), NR[sel]
        n_c = len(Nc)
        scale = np.maximum(np.sqrt(column_sums(Zc * Zc) / n_c), 1e-300)
        lam, U = np.linalg.eigh((Nc.T @ Nc) / (n_c * np.outer(scale, scale)))
        out.s.append(np.sqrt(np.maximum(lam, 0.0)))
        out.U.append(U)
        out.scale.append(scale)
    return out


def slow_modes(points, normals, Z, nbr, present, symmetry_rtol, *, deflation=True,
               components=None, vis=None):
    """Deflation space and exact null space of the reduced system.

    Per connected component of the band, the Killing fields projected onto the
    tangent frames, ``Z^T R``, are the slowest modes of ``Z^T K Z``; those
    Killing fields that are tangent to the level sets at every vertex
    (``n . R c = 0``, a rotational symmetry: Theorem 3) are its null space.

    Parameters
    ----------
    points, normals : (nv, d) float arrays
        Band vertices and unit normals.
    Z : (nv, d, q) float array
        Frames of the unknowns (q = d - 1 tangents, or d: identity frames).
    nbr, present : (nv, n_off) arrays
        The band's vertex graph (:func:`isotrack.core.killing.band_system`).
    symmetry_rtol : float
        A Killing field whose normal part is below this fraction of its
        tangential part on a component is a symmetry.
    deflation : bool
        Also return the deflation vectors.
    components : (n_comp, label), optional
        The graph's connected components
        (:func:`isotrack.core._kernels.components`) where the caller has them;
        ``nbr`` and ``present`` are then not read (None will do).
    vis : Visibility, optional
        The frame's :func:`visibility`, where the caller has it (with its
        ``frame_part``); ``nbr``, ``present`` and ``components`` are then not read.

    Returns
    -------
    D : (nv q, k) float array or None
        Deflation vectors (None unless ``deflation``).
    null : (nv q, j) float array
        Orthonormal null-space vectors in reduced coordinates.
    """
    from .._kernels import components as graph_components

    if vis is None:
        comps = graph_components(nbr, present) if components is None else components
        vis = visibility(points, normals, Z, comps)
    nv, q = Z.shape[0], Z.shape[2]
    ZR, n_comp, label = vis.frame_part, vis.n_comp, vis.label
    r = ZR.shape[2]
    cols, nulls = [], []
    for c in range(n_comp):
        sel = slice(None) if n_comp == 1 else label == c
        if deflation:
            block = np.zeros((nv, q, r))
            block[sel] = ZR[sel]
            cols.append(block.reshape(-1, r))
        # Killing fields with vanishing normal part on this component (largest s first)
        s, vt = vis.s[c][::-1], vis.U[c][:, ::-1].T
        for cvec in vt[s < symmetry_rtol * max(1.0, s.max())]:
            u = np.zeros((nv, q))
            u[sel] = ZR[sel] @ (cvec / vis.scale[c])
            nulls.append(u.ravel())
    D = np.concatenate(cols, axis=1) if deflation else None
    if nulls:
        null, _ = np.linalg.qr(np.stack(nulls, axis=1))
    else:
        null = np.zeros((nv * q, 0))
    return D, null
