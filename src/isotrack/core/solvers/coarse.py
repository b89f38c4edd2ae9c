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
solved by the first coarse correction.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["AGGREGATE", "AGGREGATE_UP_TO", "aggregate_size", "aggregate", "killing_candidates",
           "fit_candidates", "killing_coarse_space"]

# Aggregates of AGGREGATE[d] cells per side while the band has at most AGGREGATE_UP_TO[d]
# vertices; beyond that they grow so that the coarse system (and its sparse LU) stays the
# same size, trading a few more iterations for linear growth.
AGGREGATE = {2: 8, 3: 5}
AGGREGATE_UP_TO = {2: 60_000, 3: 25_000}


def aggregate_size(n_vertices: int, dim: int) -> int:
    """Aggregate size (grid cells per side) of the two-level solver for a band of ``n_vertices``."""
    grow = (max(n_vertices, 1) / AGGREGATE_UP_TO[dim]) ** (1.0 / dim)
    return max(AGGREGATE[dim], int(round(AGGREGATE[dim] * grow)))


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
    vals = aggregate_values(agg, candidates, C)  # (nv, q, r)
    col_id = (np.cumsum(keep.ravel()) - 1).reshape(na, r)  # kept (aggregate, k) -> column
    m = int(keep.sum())
    # CSR straight away: row (i, s) holds the kept columns of i's aggregate, increasing
    mask = np.broadcast_to(keep[agg][:, None, :], (nv, q, r))
    cols = np.broadcast_to(col_id[agg][:, None, :], (nv, q, r))[mask]
    indptr = np.zeros(nv * q + 1, dtype=np.int64)
    np.cumsum(np.repeat(keep.sum(axis=1)[agg], q), out=indptr[1:])
    P = sp.csr_matrix((vals[mask], cols.astype(np.int32), indptr), shape=(nv * q, m))
    P.has_sorted_indices = True
    return P


def killing_coarse_space(band, frames, *, size: int | None = None):
    """Prolongation of the two-level solver: Killing fields on aggregates (the three steps).

    Parameters
    ----------
    band : Band
    frames : (nv, d, q) float array
        Frames of the unknowns (q = d - 1 tangents, or d).
    size : int, optional
        Aggregate size in grid cells per side; default :func:`aggregate_size`.

    Returns
    -------
    P : (nv q, m) scipy CSR matrix, orthonormal columns
    """
    if size is None:
        size = aggregate_size(band.n_vertices, band.grid.dim)
    agg, na = aggregate(band, size=size)
    return fit_candidates(agg, killing_candidates(band, frames, agg, na, size=size), na)
