"""The coarse space of the two-level solver, in pyamg's three steps.

1. :func:`aggregate`: band vertices grouped by the cells of a grid ``size``
   times coarser (``size`` from :func:`aggregate_size`);
2. :func:`killing_candidates`: on each aggregate, the affine Killing fields
   about its centroid projected onto the frames of the unknowns (the
   near-null space of the reduced Killing system, eq. 12);
3. :func:`fit_candidates`: the candidates orthonormalised per aggregate
   (batched eigen-decompositions of the r x r Gram matrices, dependent ones
   dropped), as the columns of the prolongation P.

:func:`killing_coarse_space` runs the three. The range of P holds every
rigid motion projected onto the frames, to round-off, so a rigid frame is
solved by the first coarse correction. :func:`galerkin_product` forms the
coarse matrix ``P^T A P`` aggregate by aggregate.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .blocks import BlockOperator, block_rows_of

__all__ = ["AGGREGATE", "AGGREGATE_SAMPLED", "AGGREGATE_UP_TO", "AGGREGATE_UP_TO_EXACT",
           "aggregate_size", "aggregate", "killing_candidates", "fit_candidates",
           "killing_coarse_space", "galerkin_product", "aggregation_galerkin", "Aggregation"]

# Aggregates of AGGREGATE[d] cells per side while the band has at most AGGREGATE_UP_TO[d]
# vertices; beyond that they grow as the d-th root of the band, so that the coarse system
# (and its sparse LU) grows slowly while the iterations grow a little. In 3D the growth
# starts at 80k vertices (about 115^3 with the default band): from 25k, as before, the
# coarse system stayed at 2.3k-3.1k unknowns and values-only ellipsoid frames took 20 / 22 /
# 26 iterations at 160^3 / 200^3 / 256^3; from 80k it has 6k-8k (its LU 0.2-0.3 s) and they
# take 12 / 16 / 19, each field 6-10 % faster (3.70 -> 3.35 s, 5.67 -> 5.35 s, 12.5 ->
# 11.6 s, the fastest of three runs), the same at 100^3 and 128^3 (0.89 -> 0.85 s,
# 1.59 -> 1.65 s: within the machine's noise); from 200k the LU costs more than it saves
# (1.2 s at 160^3, 12.6k unknowns). A whole values-only `isotrack track` with two threads,
# whose iterations share the memory bandwidth, gains more: 8.3 -> 6.7 s a frame at 256^3,
# 3.6 -> 2.4 s at 160^3 (`isotrack bench --user-runs`). Exact rigid frames (analytic data),
# which the coarse correction solves alone, only pay for the larger LU: 0.62 -> 0.73 s at
# 128^3, 0.94 -> 1.32 s at 160^3, the same at 200^3; an analytic shear gains (3.2 -> 2.8 s
# at 160^3). So where the derivatives are exact (``exact=True``: the tracker's analytic
# level sets, solved to 1e-10) the growth starts at 25k, as it did before: rigid frames
# 0.67 / 1.04 / 1.64 / 3.32 s at 128 / 160 / 200 / 256^3 against 0.78 / 1.33 / 1.94 /
# 3.64 s from 80k; an analytic shear pays 4 % (2.95 against 2.83 s at 160^3, 1.89 against
# 1.81 s at 128^3; the fastest of three rounds in one process, the fields the same to
# 1e-11 of max |V|).
#
# Sampled data (``exact=False``) take at least AGGREGATE_SAMPLED[d] cells per side: in 3D
# aggregates of 7, not 5, while the growth from 80k stays below 7 (up to about 220k band
# vertices). Their values-only frames are solved to 1e-4, which one more iteration reaches
# (3 -> 4 at 75^3, 7 -> 9 at 100^3, 8 -> 10 at 128^3), while the coarse system has
# half the unknowns and its sparse LU a quarter of the time (2014 -> 919 unknowns, 23 -> 6
# ms at 75^3). Fields of make-scene's rotating ellipsoid, serial, the median of 12 in
# one process with the two sizes alternating: 0.168 -> 0.148 s at 75^3, 0.521 -> 0.435 s
# at 100^3, 1.04 -> 0.99 s at 128^3 (6 cells: 0.152, 0.451, 0.985 s); a whole 51-frame
# track at 75^3 with two threads 0.123 -> 0.109 s a frame, its positions 8e-7 apart (6e-5
# cells). Exact data keep 5: a rigid frame is solved by the coarse correction alone, whose
# smaller aggregates cost only a larger LU.
AGGREGATE = {2: 8, 3: 5}
AGGREGATE_SAMPLED = {2: 8, 3: 7}
AGGREGATE_UP_TO = {2: 60_000, 3: 80_000}
AGGREGATE_UP_TO_EXACT = {**AGGREGATE_UP_TO, 3: 25_000}  # only 3D differs


def aggregate_size(n_vertices: int, dim: int, *, exact: bool = False) -> int:
    """Aggregate size (grid cells per side) of the two-level solver for a band of ``n_vertices``.

    ``exact``: the frame's derivatives are exact (an analytic level set), so
    that a rigid frame is solved by the coarse correction alone and a larger
    coarse system only costs its factorisation (:data:`AGGREGATE_UP_TO_EXACT`).
    """
    up_to = (AGGREGATE_UP_TO_EXACT if exact else AGGREGATE_UP_TO)[dim]
    grow = (max(n_vertices, 1) / up_to) ** (1.0 / dim)
    least = AGGREGATE[dim] if exact else AGGREGATE_SAMPLED[dim]
    return max(least, int(round(AGGREGATE[dim] * grow)))


def aggregate(band, *, size: int):
    """Aggregate of every band vertex: the cell of the ``size`` times coarser grid it lies in.

    Returns
    -------
    agg : (nv,) int array
        Aggregate index per band vertex, numbered by increasing coarse cell.
    n_aggregates : int
    """
    from .._kernels import aggregate_keys

    key, used = aggregate_keys(band.vertices, band.grid.shape, int(size))
    return (np.cumsum(used) - 1)[key], int(used.sum())


def killing_candidates(band, frames, agg, n_aggregates: int, *, size: int):
    """The affine Killing fields of each aggregate projected onto the frames, ``(nv, q, r)``.

    ``frames`` (nv, d, q): the tangent frames (or identity frames for full
    fields). Rotations are about each aggregate's centroid, lengths scaled
    by the aggregate's width so that the candidates are of one size.
    """
    from .._kernels import aggregate_centroids
    from ..killing import killing_frame_part

    x = band.points
    cent = aggregate_centroids(agg, x, n_aggregates)
    return killing_frame_part(frames, (x - cent[agg]) / (size * band.grid.spacing.max()))


def fit_candidates(agg, candidates, n_aggregates: int):
    """Prolongation with orthonormal columns spanning the candidates of each aggregate.

    Parameters
    ----------
    agg : (nv,) int array
    candidates : (nv, q, r) float array
    n_aggregates : int

    Returns
    -------
    P : (nv q, m) scipy CSR matrix with orthonormal columns; unknown ``i*q + s``.
    """
    from .._kernels import aggregate_gram, aggregate_values

    nv, q, r = candidates.shape
    na = n_aggregates
    lam, U = np.linalg.eigh(aggregate_gram(agg, candidates, na))  # ascending
    # drop only fields dependent to round-off: a 1e-8 cut also dropped nearly dependent
    # ones in small edge aggregates and lost up to 4.5e-7 of a rigid motion (400^2 ellipse)
    keep = lam > 1e-12 * lam[:, -1:]
    scale = np.where(keep, 1.0 / np.sqrt(np.where(keep, lam, 1.0)), 0.0)
    C = U * scale[:, None, :]  # (na, r, r): columns orthonormalise the aggregate's fields
    vals = aggregate_values(agg, candidates, C)  # (nv, q, r), zero where dropped
    kept = np.cumsum(keep.ravel()).reshape(na, r)
    col_id = kept - 1  # kept (aggregate, k) -> column
    m = int(keep.sum())
    data, indices, indptr, fill = _prolongation_rows(agg, vals, keep, kept)
    P = sp.csr_matrix((data, indices, indptr), shape=(nv * q, m))
    P.has_sorted_indices = True
    # how P was built, for the compiled Galerkin product (aggregation_galerkin) and the
    # two-level cycle's products by aggregates
    P.aggregation = Aggregation(agg, vals, keep, col_id, fill)
    return P


def _prolongation_rows(agg, vals, keep, kept):
    """CSR arrays ``(data, indices, indptr)`` of P whose data are ``vals`` itself, and
    ``fill`` (na, r), the column of each aggregate's r entries in its rows.

    Row (i, s) holds the r entries ``vals[i, s, :]`` of i's aggregate a: a kept
    candidate k at its column, a dropped one (its value is zero) at the column of
    the last kept candidate before it in a (or a's first kept one), so that the
    columns stay in increasing order and no row meets a column it did not have. The
    pattern and every product are those of P without the dropped entries (an added
    zero changes no sum), and P shares its values with :class:`Aggregation` instead
    of a second copy (64.5 MB a frame at 256^3).
    """
    nv, q, r = vals.shape
    first = kept[:, :1] - keep[:, :1]  # column of a's first kept candidate
    fill = np.maximum(kept - 1, first)  # (na, r): last kept <= k, else a's first kept
    fill = np.minimum(fill, max(int(kept[-1, -1]) - 1, 0))  # (an aggregate keeping none)
    idx = np.int32 if max(nv * q * r, int(kept[-1, -1])) < np.iinfo(np.int32).max else np.int64
    indices = np.repeat(fill.astype(idx)[agg], q, axis=0).reshape(-1)  # row (i, s): i's
    indptr = np.arange(0, nv * q * r + 1, r, dtype=idx)
    return vals.reshape(-1), indices, indptr, fill


#: Non-zeros of A from which :func:`aggregation_galerkin` takes the compiled aggregate product.
COMPILED_GALERKIN_FROM = 100_000


class Aggregation:
    """How a prolongation of :func:`fit_candidates` was built, for :func:`aggregation_galerkin`.

    ``agg`` (nv,): aggregate of each vertex; ``vals`` (nv, q, r): the rows of P
    at each vertex over its aggregate's r candidates (zero where dropped);
    ``keep`` (na, r): the candidates kept; ``col_id`` (na, r): their columns in P;
    ``fill`` (na, r): the column of each of the aggregate's r entries in P's rows.
    Its products :meth:`prolong` and :meth:`restrict` are P's and P^T's floats,
    without P's CSR (the two-level cycle's on the host).
    """

    def __init__(self, agg, vals, keep, col_id, fill):
        self.agg, self.vals, self.keep, self.col_id = agg, vals, keep, col_id
        self.fill = fill

    def prolong(self, y):
        """``P y`` (:func:`isotrack.core._kernels.aggregate_prolong`)."""
        from .._kernels import aggregate_prolong

        return aggregate_prolong(self.agg, self.vals, self.fill, y)

    def restrict(self, r):
        """``P^T r`` (:func:`isotrack.core._kernels.aggregate_restrict`)."""
        from .._kernels import aggregate_restrict

        return aggregate_restrict(self.agg, self.vals, self.keep, self.col_id, r,
                                  int(self.keep.sum()))


def galerkin_product(A, P, *, rows=None):
    """The coarse matrix ``P^T A P``, ``(m, m)`` scipy CSR.

    For a prolongation of :func:`fit_candidates` and A in block rows (``rows``
    given, or A scipy BSR, or CSR in the block layout of the reduced system:
    :func:`.blocks.block_rows_of`), the compiled aggregate product
    (:func:`isotrack.core._kernels.aggregate_galerkin`: 5.9-7.0 ms at 75^3
    where scipy's two general products take 23.7 ms); otherwise, and for systems of
    fewer than :data:`COMPILED_GALERKIN_FROM` non-zeros (200^2: 0.84 ms
    against scipy's 0.65), those two products.
    """
    Ac = aggregation_galerkin(A, getattr(P, "aggregation", None), P.shape[1], rows=rows)
    return sparse_galerkin(A, P) if Ac is None else Ac


def sparse_galerkin(A, P):
    """``P^T A P`` by two scipy sparse products (A host block rows, scipy sparse or dense)."""
    return P.T.tocsr() @ ((A.tocsr() if isinstance(A, BlockOperator) else A) @ P)


def aggregation_galerkin(A, ag, m: int, *, rows=None):
    """``P^T A P`` from P's :class:`Aggregation` ``ag`` alone (P of ``m`` columns), by the
    compiled aggregate product, or None where that product does not apply (no
    aggregation, A not in block rows, fewer than :data:`COMPILED_GALERKIN_FROM` non-zeros,
    or more aggregates meeting than it holds): :func:`sparse_galerkin` then takes the
    sparse products, which need P itself."""
    supported = isinstance(A, BlockOperator) or sp.issparse(A)
    if ag is None or not supported or A.nnz < COMPILED_GALERKIN_FROM:
        return None
    from .._kernels import aggregate_galerkin

    rows = block_rows_of(A, ag.vals.shape[1]) if rows is None else rows
    out = None if rows is None else aggregate_galerkin(rows, ag.agg, ag.vals, ag.keep.shape[0])
    return None if out is None else _blocks_to_csr(*out, ag.keep, ag.col_id, m)


def _blocks_to_csr(arow, bcol, blocks, keep, col_id, m):
    """CSR of the kept rows and columns of aggregate blocks sorted by (a, b), without a sort.

    Row (a, k) holds, block after block of a, the kept columns of b: entry
    (block, k, k') goes to ``indptr[row] + (kept columns of a's earlier
    blocks) + (rank of k' among b's kept)``.
    """
    na = keep.shape[0]
    nk = keep.sum(axis=1)  # kept columns per aggregate
    nkb = nk[bcol]  # per block: kept columns of b
    start = np.zeros(na + 1, dtype=np.int64)
    np.cumsum(np.bincount(arow, minlength=na), out=start[1:])
    csum = np.cumsum(nkb) - nkb  # exclusive prefix over all blocks
    before = csum - csum[start[arow]]  # ... restarted at each aggregate
    length = np.bincount(arow, weights=nkb, minlength=na).astype(np.int64)  # row length of a
    indptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.repeat(length, nk), out=indptr[1:])
    rank = np.cumsum(keep, axis=1) - 1  # (na, r): rank of each kept column of an aggregate
    mask = keep[arow][:, :, None] & keep[bcol][:, None, :]  # (nb, r, r)
    pos = (indptr[:-1][np.where(keep, col_id, 0)][arow][:, :, None] + before[:, None, None]
           + rank[bcol][:, None, :])
    data = np.empty(int(indptr[-1]))
    indices = np.empty(int(indptr[-1]), dtype=np.int32)
    data[pos[mask]] = blocks[mask]
    indices[pos[mask]] = np.broadcast_to(col_id[bcol][:, None, :], mask.shape)[mask]
    A = sp.csr_matrix((data, indices, indptr), shape=(m, m))
    A.has_sorted_indices = True
    return A


def killing_coarse_space(band, frames, *, size: int | None = None, exact: bool = False):
    """Prolongation of the two-level solver: Killing fields on aggregates (the three steps).

    Parameters
    ----------
    band : Band
    frames : (nv, d, q) float array
        Frames of the unknowns (q = d - 1 tangents, or d).
    size : int, optional
        Aggregate size in grid cells per side; default :func:`aggregate_size`.
    exact : bool
        The frame's derivatives are exact: the default size's rule for them.

    Returns
    -------
    P : (nv q, m) scipy CSR matrix, orthonormal columns
    """
    if size is None:
        size = aggregate_size(band.n_vertices, band.grid.dim, exact=exact)
    agg, na = aggregate(band, size=size)
    return fit_candidates(agg, killing_candidates(band, frames, agg, na, size=size), na)
