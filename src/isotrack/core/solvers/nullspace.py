"""The known null space of the reduced system and its slowest modes (Theorem 3).

:func:`slow_modes` finds them from the band; :class:`Complement` projects onto
the orthogonal complement of the null space, in any array module: the one
projection every solver applies to the right-hand side, the operator, the
preconditioner and the result, so that the solution is the least-norm one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Complement", "slow_modes"]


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


def slow_modes(points, normals, Z, nbr, present, symmetry_rtol, *, deflation=True,
               components=None):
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

    Returns
    -------
    D : (nv q, k) float array or None
        Deflation vectors (None unless ``deflation``).
    null : (nv q, j) float array
        Orthonormal null-space vectors in reduced coordinates.
    """
    from .._kernels import components as graph_components
    from ..killing import killing_frame_part

    nv, d = points.shape
    q = Z.shape[2]
    n_comp, label = graph_components(nbr, present) if components is None else components
    y = points - points.mean(axis=0)  # the Killing fields about the centroid
    ZR = killing_frame_part(Z, y)  # tangential part, reduced coordinates (nv, q, r)
    NR = killing_frame_part(normals[:, :, None], y)[:, 0, :]  # normal part (nv, r)
    r = ZR.shape[2]
    cols, nulls = [], []
    for c in range(n_comp):  # components are few; each step is vectorised
        sel = slice(None) if n_comp == 1 else label == c  # one component: views, no copies
        if deflation:
            block = np.zeros((nv, q, r))
            block[sel] = ZR[sel]
            cols.append(block.reshape(-1, r))
        # Killing fields with vanishing normal part on this component: the singular
        # values and right vectors of Ncomp = NR / (sqrt(n) scale), from its r x r Gram
        # matrix (the threshold symmetry_rtol, 1e-3, is far above the round-off it squares)
        Zc, Nc = ZR[sel].reshape(-1, r), NR[sel]
        n_c = len(Nc)
        scale = np.maximum(np.sqrt((Zc * Zc).sum(axis=0) / n_c), 1e-300)
        lam, V = np.linalg.eigh((Nc.T @ Nc) / (n_c * np.outer(scale, scale)))
        s, vt = np.sqrt(np.maximum(lam[::-1], 0.0)), V[:, ::-1].T
        s_full = np.zeros(r)
        s_full[: len(s)] = s
        null_c = vt[s_full < symmetry_rtol * max(1.0, s_full.max())]
        for cvec in null_c:
            u = np.zeros((nv, q))
            u[sel] = ZR[sel] @ (cvec / scale)
            nulls.append(u.ravel())
    D = np.concatenate(cols, axis=1) if deflation else None
    if nulls:
        null, _ = np.linalg.qr(np.stack(nulls, axis=1))
    else:
        null = np.zeros((nv * q, 0))
    return D, null
