"""The narrow band of one frame (paper sections 3.10 and 4.1).

The band U_eps is the union of Freudenthal simplices whose vertices all lie
within ``eps`` of the zero level set (distance by fast marching: scikit-fmm's
march, compiled, :func:`isotrack.core._kernels.narrow_distance`) and of the
simplices the zero level set passes through, minus the simplices with a vertex
within ``eps_bar`` of a discrete critical point of F, where grad F vanishes and
the constraint (eq. 8) degenerates.

A vertex is a discrete critical point when its gradient is not finite or
``|grad F| <= crit_rtol * median |grad F|`` over the candidate band
vertices: a scale-free test, so F and c * F give the same band.

Everything after F itself runs on the box of vertices around F = 0 grown by
the band width (:func:`_surface_box`): fast marching and the simplex masks
cost the box, not the grid, with the same floats as on the whole grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from ._util import row_norms
from .errors import EmptyBandError, InputError
from .grid import Grid

__all__ = ["Band", "narrow_band", "SimplexIndex", "VertexIndex"]


class SimplexIndex:
    """A band's simplex mask kept as the sorted flat indices ``cell * S + type`` of its simplices.

    It answers what the dense ``(n_cells, S)`` bool mask answers where a field is
    evaluated (``mask[cells, types]``, ``.sum()``, ``np.nonzero``) in memory of the
    band's size, not the grid's (at 256^3 the dense mask is 99 MB, the band's simplices
    20 MB); ``np.asarray(mask)`` gives the dense mask.
    """

    ndim = 2
    dtype = np.dtype(bool)

    def __init__(self, indices, shape):
        self.shape = (int(shape[0]), int(shape[1]))
        # 32-bit where every index fits (below 1290^3 cells): half the memory of each
        # field the tracker holds (10 MB a field at 256^3)
        small = self.shape[0] * self.shape[1] <= np.iinfo(np.int32).max
        self.indices = np.asarray(indices, dtype=np.int32 if small else np.int64)

    def __getitem__(self, key):
        cells, types = key
        k = np.asarray(cells, dtype=np.int64) * self.shape[1] + np.asarray(types, dtype=np.int64)
        if not len(self.indices):
            return np.zeros(k.shape, dtype=bool)
        inside = (k >= 0) & (k < self.shape[0] * self.shape[1])
        k = np.where(inside, k, 0).astype(self.indices.dtype)  # (no 64-bit copy of indices)
        pos = np.minimum(np.searchsorted(self.indices, k), len(self.indices) - 1)
        return (self.indices[pos] == k) & inside

    def sum(self) -> int:
        return len(self.indices)

    def nonzero(self):
        return np.divmod(self.indices.astype(np.int64), self.shape[1])

    def __array__(self, dtype=None, copy=None):
        out = np.zeros(self.shape[0] * self.shape[1], dtype=bool)
        out[self.indices] = True
        return out.reshape(self.shape) if dtype is None else out.reshape(self.shape).astype(dtype)


class VertexIndex:
    """A band's local index of the grid vertices, kept as its sorted vertices.

    ``local[flat]`` is the band-local index of grid vertices ``flat`` (any shape), -1
    off the band, as the dense ``(n_vertices,)`` int32 array answers it (67 MB at
    256^3); ``np.asarray(local)`` gives that array.
    """

    ndim = 1
    dtype = np.dtype(np.int32)

    def __init__(self, vertices, n_vertices: int):
        self.vertices = np.asarray(vertices, dtype=np.int64)
        self.shape = (int(n_vertices),)

    def __getitem__(self, idx):
        idx = np.asarray(idx, dtype=np.int64)
        if not len(self.vertices):
            return np.full(idx.shape, -1, dtype=np.int32)
        pos = np.minimum(np.searchsorted(self.vertices, idx), len(self.vertices) - 1)
        return np.where(self.vertices[pos] == idx, pos, -1).astype(np.int32)

    def __array__(self, dtype=None, copy=None):
        out = np.full(self.shape[0], -1, dtype=np.int32)
        out[self.vertices] = np.arange(len(self.vertices), dtype=np.int32)
        return out if dtype is None else out.astype(dtype)


@dataclass
class Band:
    """Simplices and vertices of a narrow band, with the level-set data at its vertices.

    Attributes
    ----------
    grid : Grid
    simplex_mask : (n_cells, S) bool
        Whether simplex type ``p`` of each cell is in the band (after
        :meth:`compact`, a :class:`SimplexIndex` that answers the same lookups).
    vertices : (nv,) int
        Flat grid indices of the band vertices, increasing.
    local : (n_vertices,) int32
        Band-local index of each grid vertex, -1 outside the band (after
        :meth:`compact`, a :class:`VertexIndex`).
    F, grad, dt : (nv,), (nv, d), (nv,) float
        F_t, grad F_t and dF_t/dt at the band vertices.
    critical : (c, d) float
        Discrete critical points that were cut out, in domain units.
    geometry : tuple or None
        What :func:`narrow_band` found before the derivatives (its sub-box,
        distances' simplices and candidate vertices), for another band of the
        same values (``narrow_band(..., geometry=)``); the tracker drops it.
    """

    grid: Grid
    simplex_mask: np.ndarray
    vertices: np.ndarray
    local: np.ndarray
    F: np.ndarray
    grad: np.ndarray
    dt: np.ndarray
    critical: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    geometry = None  # not a field: set by narrow_band

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_simplices(self) -> int:
        return int(self.simplex_mask.sum())

    @cached_property
    def points(self) -> np.ndarray:
        """Band vertex coordinates, ``(nv, d)``."""
        return self.grid.points(self.vertices)

    @property
    def is_compact(self) -> bool:
        return isinstance(self.simplex_mask, SimplexIndex)

    def compact(self, *, in_place: bool = False) -> Band:
        """The same band with its grid-sized arrays as index views (:class:`SimplexIndex`,
        :class:`VertexIndex`): what a field needs to be evaluated, in memory of the band's
        size. The tracker's fields carry compact bands; assembling a system needs the
        dense ones (``np.asarray`` of each). ``in_place``: this band itself becomes
        compact (with what it has cached, such as its vertex graph), so that every holder
        of it gives the grid-sized arrays back (the tracker, once a frame is assembled:
        167 MB a frame at 256^3 for the solve)."""
        if self.is_compact:
            return self
        n_cells, S = self.simplex_mask.shape
        mask = SimplexIndex(np.flatnonzero(self.simplex_mask), (n_cells, S))
        local = VertexIndex(self.vertices, len(self.local))
        if in_place:
            self.simplex_mask, self.local = mask, local
            return self
        out = replace(self, simplex_mask=mask, local=local)
        out.geometry = self.geometry
        return out

    def simplex_indices(self) -> np.ndarray:
        """Flat indices ``cell * S + type`` of the band simplices, increasing."""
        if self.is_compact:
            return self.simplex_mask.indices  # (32-bit where they fit)
        return np.flatnonzero(self.simplex_mask)

    def simplices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(cells, types, local vertex indices (m, d+1))`` of the band simplices."""
        cells, types = np.nonzero(self.simplex_mask)
        return cells, types, self.local[self.grid.simplex_vertices(cells, types)]


def _corner_views(grid: Grid, arr: np.ndarray, offs):
    """Views of a vertex array at each vertex of one simplex type, all of the cell shape."""
    return [arr[tuple(slice(int(k), n - 1 + int(k)) for k, n in zip(o, grid.shape))]
            for o in offs]


def _simplex_mask(grid: Grid, vertex_ok: np.ndarray) -> np.ndarray:
    """Simplices (cells x types) all of whose vertices satisfy ``vertex_ok`` (grid shape)."""
    masks = []
    for offs in grid.simplex_offsets:
        m = np.ones(grid.cell_shape, dtype=bool)
        for view in _corner_views(grid, vertex_ok, offs):
            m &= view
        masks.append(m.reshape(-1))
    return np.stack(masks, axis=1)


def _simplex_vertex_set(grid: Grid, mask: np.ndarray) -> np.ndarray:
    """Flat indices (increasing) of the vertices of the simplices in ``mask`` (cells x
    types): one compiled pass (:func:`isotrack.core._kernels.simplex_vertex_set`)."""
    from ._kernels import simplex_vertex_set

    return simplex_vertex_set(mask, grid.shape, grid.simplex_offsets)


def _crossing_mask(grid: Grid, values: np.ndarray) -> np.ndarray:
    """Simplices (cells x types) on which F changes sign: the surface passes through them."""
    inside = values <= 0
    masks = []
    for offs in grid.simplex_offsets:
        views = _corner_views(grid, inside, offs)
        some_in = np.logical_or.reduce(views)
        all_in = np.logical_and.reduce(views)
        masks.append((some_in & ~all_in).reshape(-1))
    return np.stack(masks, axis=1)


def _surface_box(grid: Grid, values: np.ndarray, eps: float):
    """The vertex box holding every vertex within ``eps`` (plus two cells) of F = 0.

    The surface crosses only cells with a sign change on an axis-aligned edge
    (a sign change on any simplex edge implies one along the cell's axis path),
    so the box of those edges, grown by the band width, holds the band. Fast
    marching within the box gives the same distances as on the whole grid:
    distances below the band width depend only on values closer than that.

    Returns ``(box, sub)``: a tuple of vertex slices and the sub-grid they span.
    """
    inside = values <= 0
    d = grid.dim
    lo, hi = np.zeros(d, dtype=int), np.zeros(d, dtype=int)
    for k in range(d):  # extent along axis k of the edges on which F changes sign
        other = tuple(j for j in range(d) if j != k)
        along = np.zeros(grid.shape[k], dtype=bool)
        for j in range(d):
            a = [slice(None)] * d
            b = [slice(None)] * d
            a[j], b[j] = slice(0, -1), slice(1, None)
            change = inside[tuple(a)] != inside[tuple(b)]
            hit = np.any(change, axis=other) if other else change
            if j == k:
                along[:-1] |= hit
                along[1:] |= hit
            else:
                along |= hit
        idx = np.flatnonzero(along)
        if len(idx) == 0:
            raise EmptyBandError("F does not change sign between any two grid vertices: "
                                 "the surface F = 0 does not cross the grid")
        lo[k], hi[k] = idx[0], idx[-1]
    grow = np.ceil((eps + 3 * grid.spacing.max()) / grid.spacing).astype(int) + 1
    lo = np.maximum(lo - grow, 0)
    hi = np.minimum(hi + grow, np.asarray(grid.shape) - 1)
    box = tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi))
    sub = Grid.from_spacing(tuple(int(b - a + 1) for a, b in zip(lo, hi)),
                            grid.lower + lo * grid.spacing, grid.spacing)
    return box, sub


def _flat_map(sub_strides, start, strides):
    """Function mapping flat indices of a sub-box (origin ``start``) to the full grid's."""
    base = int(np.dot(start, strides))

    def to_global(flat):
        out = np.full(len(flat), base, dtype=np.int64)
        rem = np.asarray(flat, dtype=np.int64)
        for k in range(len(sub_strides)):
            q, rem = np.divmod(rem, sub_strides[k])
            out += q * strides[k]
        return out

    return to_global

def narrow_band(grid: Grid, values: np.ndarray, vertex_data, *, eps: float,
                eps_bar: float | None = None, crit_rtol: float = 1e-2,
                geometry=None) -> Band:
    """The narrow band of the zero level set of ``values`` (paper 3.10, 4.1).

    Parameters
    ----------
    grid : Grid
    values : array of ``grid.shape``
        F_t at the grid vertices.
    vertex_data : callable ``index -> (F, grad, dt)``
        The level-set data at flat vertex indices (see ``LevelSet.vertex_data``).
    eps : float
        Band half-width, in domain units (at least one grid cell).
    eps_bar : float, optional
        Radius cut out around discrete critical points, in domain units;
        default ``eps / 4``.
    crit_rtol : float
        Relative gradient magnitude below which a vertex is a critical point.
    geometry : optional
        ``band.geometry`` of a band of the same ``values`` and ``eps``: its
        distances and simplices are taken as they are (no fast marching), and
        only ``vertex_data`` and the critical points are new (the same band
        with other derivatives).

    Returns
    -------
    Band
    """
    if not np.isfinite(eps) or eps <= 0:
        raise InputError(f"eps must be a positive band half-width, got {eps}")
    if eps < grid.spacing.max():
        raise InputError(f"eps = {eps:g} is smaller than one grid cell "
                         f"({grid.spacing.max():g}); the band would be empty or torn")
    eps_bar = eps / 4 if eps_bar is None else float(eps_bar)
    if eps_bar < 0:
        raise InputError(f"eps_bar must be non-negative, got {eps_bar}")
    if values.min() > 0 or values.max() < 0:
        raise EmptyBandError(f"the surface F = 0 does not cross the grid (F ranges over "
                             f"[{values.min():.3g}, {values.max():.3g}]): the band is empty")
    if geometry is None:
        geometry = _band_geometry(grid, values, eps)
    box, sub, mask, cand_sub, cand = geometry
    F, G, D = vertex_data(cand)
    gnorm = row_norms(G)
    finite = np.isfinite(gnorm) & np.isfinite(F) & np.isfinite(D)
    if not finite.any():
        raise InputError("the level-set data is NaN or Inf on the whole band")
    scale = np.median(gnorm[finite])
    if scale == 0:
        raise InputError("grad F vanishes on the whole surface: nothing can be tracked")
    crit = ~finite | (gnorm <= crit_rtol * scale)
    critical = grid.points(cand[crit])
    if crit.any():
        from scipy.spatial import cKDTree

        pts = grid.points(cand)
        d, _ = cKDTree(critical).query(pts, distance_upper_bound=max(eps_bar, 1e-300))
        excluded = crit | (d <= eps_bar)
        ok = np.ones(sub.n_vertices, dtype=bool)
        ok[cand_sub[excluded]] = False
        mask = mask & _simplex_mask(sub, ok.reshape(sub.shape))  # geometry's stays as it is
        keep_sub = _simplex_vertex_set(sub, mask)
        sel = np.searchsorted(cand_sub, keep_sub)
        cand, F, G, D = cand[sel], F[sel], G[sel], D[sel]
        if len(cand) == 0:
            raise EmptyBandError("every band simplex lies near a critical point of F "
                                 "(grad F ~ 0): the band is empty")
    full = np.zeros(grid.cell_shape + (grid.n_simplex_types,), dtype=bool)
    full[tuple(slice(b.start, b.stop - 1) for b in box)] = mask.reshape(
        sub.cell_shape + (grid.n_simplex_types,))
    mask = full.reshape(grid.n_cells, -1)
    local = np.full(grid.n_vertices, -1, dtype=np.int32)
    local[cand] = np.arange(len(cand), dtype=np.int32)
    band = Band(grid, mask, cand, local, F, G, D, critical)
    band.geometry = geometry
    return band


def _band_geometry(grid: Grid, values: np.ndarray, eps: float):
    """``(box, sub-grid, simplex mask, candidate vertices in the box and on the grid)``."""
    from ._kernels import narrow_distance

    # everything below runs on the box around the surface: the band lies within eps of it
    box, sub = _surface_box(grid, values, eps)
    v = np.ascontiguousarray(values[box])
    # marching stops past the narrow width; every value up to it is final, so only dist <=
    # eps needs a margin (half a cell: the same mask and distances as two cells, the march
    # 15-25 % shorter: 0.73 against 0.86 s at 256^3, 18 against 24 ms at 75^3). The march
    # is scikit-fmm's, float for float, compiled without the GIL (scikit-fmm holds it, so
    # that frames solved in threads waited for each other's marches)
    dist = narrow_distance(v, grid.spacing, eps + 0.5 * grid.spacing.max())
    # the paper's band, plus every simplex the surface passes through: with eps close to
    # the cell size a surface point could otherwise fall in a simplex with a vertex
    # farther than eps (a cell diagonal is sqrt(d) cells) and be lost
    mask = _simplex_mask(sub, dist <= eps) | _crossing_mask(sub, v)
    cand_sub = _simplex_vertex_set(sub, mask)
    if len(cand_sub) == 0:
        raise EmptyBandError(f"no simplex lies within eps = {eps:g} of the surface: "
                             "the band is empty (is the grid too coarse?)")
    start = np.array([b.start for b in box])
    cand = _flat_map(sub.strides, start, grid.strides)(cand_sub)
    return box, sub, mask, cand_sub, cand
