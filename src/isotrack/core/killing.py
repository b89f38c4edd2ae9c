"""The discrete Killing system of one frame (paper sections 3.6-3.7 and 4.1).

Energy. For a piecewise-linear field V = sum_i v_i xi_i on a simplex T with
hat-function gradients g_i, DV = sum_i v_i g_i^T is constant and

    int_T ||DV + DV^T||_F^2 = 2 Vol(T) sum_ij [(v_i . v_j)(g_i . g_j) + (g_i . v_j)(g_j . v_i)],

so the d x d block of the stiffness K coupling vertices i and j of T is

    K_ij^T = 2 Vol(T) [(g_i . g_j) I + g_j g_i^T]            (replaces the garbled eq. 11)

and the energy is v^T K v. Affine Killing fields V = Ax + b (A antisymmetric)
are equal to their interpolants, so they lie in the null space of K.

Constraint (eqs. 8-10). At each band vertex v = Z a + w, with Z holding
d-1 orthonormal tangents and w = -F_t grad F / |grad F|^2 the normal part
(eq. 10; eq. 4 of the text lost the square). The tangential coefficients
solve the reduced system Z^T K Z a = -Z^T K w (eq. 12).

Assembly. Every Freudenthal simplex of one type has the same shape, so its
local blocks are constants. For band vertex i and stencil offset o (one of
15 in 3D, 7 in 2D), the block K[i, i+o] is a sum over the simplex slots
(type p, local vertex a) that i can occupy, of constant tables W[(p, a), o]
masked by whether that simplex is in the band: one dense product of the
band's (nv, S(d+1)) incidence matrix with the constant table
(:func:`stencil_blocks`). :func:`assemble_reference` is the plain COO
assembly kept beside it; tests assert they agree. For the same reason K's
off-diagonal blocks take few values (an offset, and which simplices around
the edge are in the band): :func:`band_stiffness` keeps each once, in a table
that its block rows index.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ._util import row_norms
from .band import Band
from .grid import Grid

__all__ = [
    "local_stiffness",
    "assemble_reference",
    "stencil_blocks",
    "blocks_to_csr",
    "tangent_basis",
    "normal_component",
    "reduced_system",
    "band_system",
    "killing_fields",
    "killing_frame_part",
    "lumped_mass",
    "soft_constraint_system",
    "band_stiffness",
    "forget_graph",
]


def local_stiffness(grid: Grid) -> np.ndarray:
    """Local stiffness blocks of each simplex type, ``(S, d+1, d+1, d, d)``.

    ``[p, a, b]`` is the d x d block coupling local vertices a and b.
    """
    g = grid.simplex_gradients  # (S, d+1, d)
    gg = np.einsum("pad,pbd->pab", g, g)
    eye = np.eye(grid.dim)
    outer = np.einsum("pbk,pal->pabkl", g, g)  # g_b g_a^T
    return 2.0 * grid.simplex_volume * (gg[..., None, None] * eye + outer)


@lru_cache(maxsize=16)
def _stencil(grid: Grid):
    """Offsets (n_off, d), their flat displacement, tables W and counts per slot."""
    O = grid.simplex_offsets  # (S, d+1, d)
    S, n1, d = O.shape
    diffs = (O[:, None, :, :] - O[:, :, None, :]).reshape(-1, d)  # [p, a, b] -> O_b - O_a
    offsets = np.unique(diffs, axis=0)
    flat = offsets @ grid.strides
    order = np.argsort(flat)
    offsets, flat = offsets[order], flat[order]
    Kloc = local_stiffness(grid)
    W = np.zeros((S * n1, len(offsets), d, d))
    C = np.zeros((S * n1, len(offsets)))
    for p in range(S):  # constant tables: (d!) (d+1)^2 entries, once per grid
        for a in range(n1):
            for b in range(n1):
                o = int(np.flatnonzero((offsets == O[p, b] - O[p, a]).all(axis=1))[0])
                W[p * n1 + a, o] += Kloc[p, a, b]
                C[p * n1 + a, o] += 1.0
    return offsets, flat, W, C


@lru_cache(maxsize=16)
def _stencil_slots(grid: Grid):
    """The tables of :func:`_stencil` by slot: ``Wo[s, b]`` offset index, ``Wb[s, b]`` block.

    Slot ``s = p (d+1) + a`` (vertex a of simplex type p) couples to local vertex
    b at stencil offset ``Wo[s, b]`` with the local block ``Wb[s, b] = K_loc[p, a, b]``:
    the d+1 non-zero entries of row s of W.
    """
    O = grid.simplex_offsets
    S, n1, d = O.shape
    offsets = _stencil(grid)[0]
    diffs = O[:, None, :, :] - O[:, :, None, :]  # [p, a, b] -> O_b - O_a
    match = np.all(diffs[:, :, :, None, :] == offsets[None, None, None, :, :], axis=-1)
    Wo = np.argmax(match, axis=-1).reshape(S * n1, n1)
    Wb = local_stiffness(grid).reshape(S * n1, n1, d, d)
    return Wo.astype(np.int64), Wb


def _incidence(band: Band) -> np.ndarray:
    """``M[i, p(d+1)+a]``: is vertex i local vertex a of a band simplex of type p? (nv, S(d+1))."""
    grid = band.grid
    O = grid.simplex_offsets
    S, n1, d = O.shape
    multi = np.stack(np.unravel_index(band.vertices, grid.shape), axis=1)  # (nv, d)
    cshape = np.asarray(grid.cell_shape)
    M = np.zeros((band.n_vertices, S * n1), dtype=bool)
    for p in range(S):
        for a in range(n1):
            c = multi - O[p, a]
            ok = np.all((c >= 0) & (c < cshape), axis=1)
            cell = np.ravel_multi_index(tuple(np.clip(c, 0, cshape - 1).T), grid.cell_shape)
            M[:, p * n1 + a] = ok & band.simplex_mask[cell, p]
    return M


def stencil_blocks(band: Band):
    """Stiffness blocks of the band by stencil (see module docstring).

    Returns
    -------
    blocks : (nv, n_off, d, d) float
        ``blocks[i, o]`` is the d x d block K[i, nbr[i, o]].
    nbr : (nv, n_off) int
        Band-local index of vertex i + offset o, or -1.
    present : (nv, n_off) bool
        Whether some band simplex contains both vertices.
    """
    grid = band.grid
    offsets, flat, W, C = _stencil(grid)
    d = grid.dim
    M = _incidence(band).astype(float)
    blocks = (M @ W.reshape(W.shape[0], -1)).reshape(band.n_vertices, len(offsets), d, d)
    present = (M @ C) > 0.5
    multi = np.stack(np.unravel_index(band.vertices, grid.shape), axis=1)
    tgt = multi[:, None, :] + offsets[None, :, :]
    inside = np.all((tgt >= 0) & (tgt < np.asarray(grid.shape)), axis=2)
    nbr = np.where(inside, band.local[np.where(inside, band.vertices[:, None] + flat, 0)], -1)
    present &= nbr >= 0
    return blocks, nbr, present


def blocks_to_csr(blocks, nbr, present, *, xp=np, xsp=sp):
    """CSR matrix from per-vertex stencil blocks ``(nv, n_off, q, q)``; unknown ``i*q + s``.

    Offsets are sorted by flat displacement, so column indices come out sorted.
    ``xp``, ``xsp``: the array module and its sparse module (CuPy's on a GPU,
    :mod:`isotrack.core.gpu`), of which the inputs are arrays.
    """
    nv, n_off, q, _ = blocks.shape
    mask = xp.ascontiguousarray(xp.broadcast_to(present[:, None, :, None], (nv, q, n_off, q)))
    vals = blocks.transpose(0, 2, 1, 3)[mask]  # (i, s, o, t) order
    cols = nbr[:, None, :, None] * q + xp.arange(q)[None, None, None, :]
    cols = xp.broadcast_to(cols, (nv, q, n_off, q))[mask]
    idx = np.int32 if max(int(vals.shape[0]), nv * q) < np.iinfo(np.int32).max else np.int64
    indptr = xp.zeros(nv * q + 1, dtype=idx)
    indptr[1:] = xp.cumsum(xp.repeat(present.sum(axis=1) * q, q))
    A = xsp.csr_matrix((vals, cols.astype(idx), indptr), shape=(nv * q, nv * q))
    A.has_sorted_indices = True
    return A


def assemble_reference(band: Band) -> sp.csr_matrix:
    """Plain COO assembly of the full stiffness K, ``(nv d, nv d)``; unknown ``i*d + s``."""
    grid = band.grid
    d = grid.dim
    cells, types, verts = band.simplices()
    Kloc = local_stiffness(grid)[types]  # (m, d+1, d+1, d, d)
    rows = verts[:, :, None, None, None] * d + np.arange(d)[None, None, None, :, None]
    cols = verts[:, None, :, None, None] * d + np.arange(d)[None, None, None, None, :]
    shape = Kloc.shape
    rows = np.broadcast_to(rows, shape).ravel()
    cols = np.broadcast_to(cols, shape).ravel()
    n = band.n_vertices * d
    return sp.coo_matrix((Kloc.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def tangent_basis(normals: np.ndarray) -> np.ndarray:
    """d-1 orthonormal tangents per unit normal, ``(n, d) -> (n, d, d-1)``."""
    n = np.asarray(normals, dtype=float)
    if n.shape[1] == 2:
        return np.stack([-n[:, 1], n[:, 0]], axis=1)[:, :, None]
    # Cross with the axis least aligned with n: never degenerate.
    axis = np.argmin(np.abs(n), axis=1)
    e = np.zeros_like(n)
    e[np.arange(len(n)), axis] = 1.0
    t1 = np.cross(n, e)
    t1 /= row_norms(t1)[:, None]
    t2 = np.cross(n, t1)
    return np.stack([t1, t2], axis=2)


def normal_component(grad: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Normal velocity w = -F_t grad F / |grad F|^2 (eq. 10), ``(n, d)``."""
    return -(dt / np.einsum("nd,nd->n", grad, grad))[:, None] * grad


def reduced_system(blocks, nbr, present, Z, w, *, xp=np, xsp=sp):
    """Reduced matrix Z^T K Z and right-hand side -Z^T K w (eq. 12), from stored blocks.

    Unknown ``i*(d-1) + s``: tangential coefficient s at band vertex i. The
    numpy reference of :func:`band_system`, which the tracker uses: the same
    sums in a compiled kernel that never stores the blocks. With CuPy's
    ``xp``, ``xsp`` (and device arrays) it runs on a GPU (:mod:`isotrack.core.gpu`).
    """
    j = xp.maximum(nbr, 0)
    KZ = xp.einsum("nokl,nolb->nokb", blocks, Z[j])  # K[i, nbr[i, o]] Z_nbr
    R = xp.einsum("nka,nokb->noab", Z, KZ)
    Kw = xp.einsum("nokl,nol->nok", blocks, w[j])
    Kw = xp.where(present[:, :, None], Kw, 0.0).sum(axis=1)  # (nv, d): (K w)_i
    rhs = -xp.einsum("nka,nk->na", Z, Kw).ravel()
    return blocks_to_csr(R, nbr, present, xp=xp, xsp=xsp), rhs


def band_system(band: Band, Z: np.ndarray, w: np.ndarray, *, compiled=None, blocks=True):
    """The reduced system of eq. 12 straight from the band, without stored stiffness blocks.

    The same matrix and right-hand side as ``reduced_system(*stencil_blocks(band), Z, w)``
    (to round-off: the blocks are summed in another order), with the stencil
    blocks ``inc @ W`` formed per vertex inside the compiled kernel, so the
    (nv, n_off, d, d) array of blocks never exists (1 KB per band vertex in 3D).
    ``compiled=False`` takes the numpy path (the stored blocks).

    Returns
    -------
    A : (nv q, nv q) scipy sparse matrix
        CSR for q = 1 or ``compiled=False``; else BSR of q x q blocks (with
        ``blocks=False``, CSR in block layout).
    rhs : (nv q,) float
    nbr, present : (nv, n_off)
        As from :func:`stencil_blocks` (the band's vertex graph).
    """
    from ._kernels import band_reduced_bsr, band_reduced_csr

    if compiled is False:
        blocks, nbr, present = stencil_blocks(band)
        A, rhs = reduced_system(blocks, nbr, present, Z, w)
        return A, rhs, nbr, present
    Wo, Wb = _stencil_slots(band.grid)
    inc, nbr, present = _band_graph(band)
    q = Z.shape[2]
    n = band.n_vertices * q
    if blocks and q >= 2:  # block rows: what the host solvers read, no conversion
        bptr, bind, bl, rhs = band_reduced_bsr(inc, Wo, Wb, nbr, present, Z, w)
        return _bsr(bl, bind, bptr, n), rhs, nbr, present
    data, indices, indptr, rhs = band_reduced_csr(inc, Wo, Wb, nbr, present, Z, w)
    A = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    A.has_sorted_indices = True
    return A, rhs, nbr, present


def band_stiffness(band: Band, *, shared=True):
    """The stiffness K of full fields (d unknowns per vertex) in block rows, compiled.

    ``band_system(band, identity frames, 0)``'s matrix with d x d blocks, for the
    robust constraint. Every simplex of a type has the same local blocks
    (section 4.1 on a grid), so an off-diagonal block of K depends only on its
    stencil offset and on which simplices around its edge are in the band: with
    ``shared`` (default) the blocks are rows of one table
    (:class:`isotrack.core.solvers.blocks.SharedBlocks`,
    :func:`isotrack.core._kernels.band_stiffness_shared`: at 256^3 a frame's K
    takes 85 MB instead of 484), else scipy BSR with a copy of each block
    (:func:`isotrack.core._kernels.band_stiffness_bsr`: the reduced system's
    kernel with no frame products). The same floats either way.

    Returns
    -------
    K : (nv d, nv d) SharedBlocks, or scipy BSR
    nbr, present : (nv, n_off)
        The band's vertex graph, as from :func:`band_system`.
    """
    from ._kernels import band_stiffness_bsr, band_stiffness_shared

    d = band.grid.dim
    n = band.n_vertices * d
    Wo, Wb = _stencil_slots(band.grid)
    inc, nbr, present = _band_graph(band)
    if shared:
        from .solvers.blocks import SharedBlocks

        bptr, bind, table, kind = band_stiffness_shared(inc, Wo, Wb, nbr, present, d)
        diagonal = np.arange(len(table) - band.n_vertices, len(table))
        return SharedBlocks(bptr, bind, table, kind, (n, n), diagonal), nbr, present
    bptr, bind, blocks = band_stiffness_bsr(inc, Wo, Wb, nbr, present, d)
    return _bsr(blocks, bind, bptr, n), nbr, present


def stiffness_system(K, Z: np.ndarray, w: np.ndarray):
    """The reduced system of eq. 12 read from the stiffness of full fields, ``(A, rhs)``.

    ``K`` as from :func:`band_stiffness` (shared blocks or scipy BSR, d x d blocks);
    ``Z`` (nv, d, q) tangent frames, ``w`` (nv, d) the normal part. The blocks ``Z_i^T K_ij Z_j``
    in K's layout (:func:`isotrack.core._kernels.project_block_rows`):
    :func:`band_system`'s matrix and right-hand side to round-off, without a
    second pass over the simplices (where the robust constraint assembled K and
    gives way to the exact one). BSR for q >= 2, CSR for q = 1, as there.
    """
    from ._kernels import project_block_rows
    from .solvers.blocks import host_operator

    q = Z.shape[2]
    n = Z.shape[0] * q
    K = host_operator(K, Z.shape[1])  # block rows (shared blocks: read through their kinds)
    bptr, bind = K.bptr, K.bind
    blocks, rhs = project_block_rows(bptr, bind, K.blocks, Z, w, kind=K.kind)
    if q == 1:
        A = sp.csr_matrix((blocks.reshape(-1), bind, bptr), shape=(n, n))
        A.has_sorted_indices = True
        return A, rhs
    return _bsr(blocks, bind, bptr, n), rhs


def _bsr(blocks, bind, bptr, n):
    """scipy BSR of the kernels' block rows, whose columns come out sorted (stencil order)."""
    A = sp.bsr_matrix((blocks, bind, bptr), shape=(n, n))
    A.has_sorted_indices = True
    return A


def killing_fields(points: np.ndarray, center=None) -> np.ndarray:
    """Basis of the affine Killing fields at ``points``, ``(n, d) -> (n, d, r)``.

    r = 3 in 2D (two translations, one rotation), 6 in 3D; rotations are
    taken about ``center`` (default: the centroid of the points).
    """
    x = np.asarray(points, dtype=float)
    n, d = x.shape
    c = x.mean(axis=0) if center is None else np.asarray(center, float)
    y = x - c
    if d == 2:
        out = np.zeros((n, 2, 3))
        out[:, 0, 0] = 1.0
        out[:, 1, 1] = 1.0
        out[:, 0, 2], out[:, 1, 2] = -y[:, 1], y[:, 0]
        return out
    out = np.zeros((n, 3, 6))
    out[:, :, :3] = np.eye(3)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        out[:, :, 3 + k] = np.cross(e, y)
    return out


def killing_frame_part(frames: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``frames^T R`` for the affine Killing fields R at ``y`` (rotations about 0), ``(n, q, r)``.

    The same numbers as ``einsum("nda,ndr->nar", frames, killing_fields(y, center=0))``
    without forming R: translation k gives ``frames[:, k, a]``, rotation k
    (3D) gives ``t_a . (e_k x y) = (y x t_a)_k``, the 2D rotation
    ``-y_1 t_0 + y_0 t_1``. ``frames`` is ``(n, d, q)``: q tangents (or normals) per point.
    """
    from ._kernels import frame_part

    return frame_part(frames, y)


def _band_graph(band: Band):
    """``(slot incidence, nbr, present)`` of a band by the compiled kernel, once per band.

    Kept on the band: the system, the lumped mass and the robust constraint of
    one frame all read it.
    """
    got = band.__dict__.get("_graph")
    if got is None:
        from ._kernels import band_stencil

        grid = band.grid
        offsets, flat, _, C = _stencil(grid)
        got = band_stencil(np.asarray(band.simplex_mask), band.vertices,  # dense (compact
                           np.asarray(band.local), grid.shape,  # bands: densified here)
                           grid.simplex_offsets, offsets, flat, C)
        band.__dict__["_graph"] = got
    return got


def forget_graph(band: Band) -> None:
    """Drop the vertex graph :func:`_band_graph` keeps on ``band`` (once its system is
    assembled: a field that is only evaluated does not read it; 44 MB at 256^3)."""
    band.__dict__.pop("_graph", None)


def lumped_mass(band: Band) -> np.ndarray:
    """Lumped mass of each band vertex: its share Vol(T) / (d+1) of every band simplex, (nv,)."""
    return _band_graph(band)[0].sum(axis=1) * (band.grid.simplex_volume / (band.grid.dim + 1))


def soft_constraint_system(blocks, nbr, present, normals, speed, mass, mu):
    """The Killing system with the normal constraint as a penalty (robust to noisy F_t).

    Minimises ``v^T K v + mu sum_i m_i (n_i . v_i - s_i)^2`` over all ``d``
    components at every band vertex, with ``s = -F_t / |grad F|`` the normal
    speed from the data and ``m_i`` the lumped mass: the constraint of eq. 8
    holds in the least-squares sense, weighed against the Killing energy. An
    exact rigid motion satisfies both terms exactly, so it is still recovered
    exactly; normal speeds that are noisy (finite differences in time of
    independently re-distanced frames) are smoothed over a length of about
    ``2 / sqrt(mu)``. ``mu -> inf`` gives the hard constraint of the paper.

    Returns the ``(nv d, nv d)`` matrix (unknown ``i*d + s``) and right-hand side.
    """
    d = normals.shape[1]
    K = blocks_to_csr(blocks, nbr, present)
    nv = len(normals)
    pen = (mu * mass)[:, None, None] * np.einsum("nk,nl->nkl", normals, normals)
    rows = np.repeat(np.arange(nv * d), d)
    cols = (np.arange(nv)[:, None, None] * d + np.arange(d)[None, None, :]).repeat(d, 1).ravel()
    A = (K + sp.csr_matrix((pen.ravel(), (rows, cols)), shape=K.shape)).tocsr()
    rhs = ((mu * mass * speed)[:, None] * normals).ravel()
    return A, rhs
