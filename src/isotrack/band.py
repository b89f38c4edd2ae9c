"""The narrow band of one frame (paper sections 3.10 and 4.1).

The band U_eps is the union of Freudenthal simplices whose vertices all lie
within ``eps`` of the zero level set (distance by fast marching, scikit-fmm)
and of the simplices the zero level set passes through, minus the simplices
with a vertex within ``eps_bar`` of a discrete critical point of F, where
grad F vanishes and the constraint (eq. 8) degenerates.

A vertex is a discrete critical point when its gradient is not finite or
``|grad F| <= crit_rtol * median |grad F|`` over the candidate band
vertices: a scale-free test, so F and c * F give the same band.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import EmptyBandError, InputError
from .grid import Grid

__all__ = ["Band", "narrow_band"]


@dataclass
class Band:
    """Simplices and vertices of a narrow band, with the level-set data at its vertices.

    Attributes
    ----------
    grid : Grid
    simplex_mask : (n_cells, S) bool
        Whether simplex type ``p`` of each cell is in the band.
    vertices : (nv,) int
        Flat grid indices of the band vertices, increasing.
    local : (n_vertices,) int32
        Band-local index of each grid vertex, -1 outside the band.
    F, grad, dt : (nv,), (nv, d), (nv,) float
        F_t, grad F_t and dF_t/dt at the band vertices.
    critical : (c, d) float
        Discrete critical points that were cut out, in domain units.
    """

    grid: Grid
    simplex_mask: np.ndarray
    vertices: np.ndarray
    local: np.ndarray
    F: np.ndarray
    grad: np.ndarray
    dt: np.ndarray
    critical: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_simplices(self) -> int:
        return int(self.simplex_mask.sum())

    @property
    def points(self) -> np.ndarray:
        """Band vertex coordinates, ``(nv, d)``."""
        return self.grid.points(self.vertices)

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


def narrow_band(grid: Grid, values: np.ndarray, vertex_data, *, eps: float,
                eps_bar: float | None = None, crit_rtol: float = 1e-2) -> Band:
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

    Returns
    -------
    Band
    """
    import skfmm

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
    dist = skfmm.distance(values, dx=grid.spacing, narrow=eps + 2 * grid.spacing.max())
    dist = np.abs(np.ma.filled(dist, np.inf))
    # the paper's band, plus every simplex the surface passes through: with eps close to
    # the cell size a surface point could otherwise fall in a simplex with a vertex
    # farther than eps (a cell diagonal is sqrt(d) cells) and be lost
    mask = _simplex_mask(grid, dist <= eps) | _crossing_mask(grid, values)
    cells, types = np.nonzero(mask)
    cand = np.unique(grid.simplex_vertices(cells, types))
    if len(cand) == 0:
        raise EmptyBandError(f"no simplex lies within eps = {eps:g} of the surface: "
                             "the band is empty (is the grid too coarse?)")
    F, G, D = vertex_data(cand)
    gnorm = np.linalg.norm(G, axis=1)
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
        ok = np.ones(grid.n_vertices, dtype=bool)
        ok[cand[excluded]] = False
        mask &= _simplex_mask(grid, ok.reshape(grid.shape))
        cells, types = np.nonzero(mask)
        keep_flat = np.unique(grid.simplex_vertices(cells, types))
        sel = np.searchsorted(cand, keep_flat)
        cand, F, G, D = keep_flat, F[sel], G[sel], D[sel]
        if len(cand) == 0:
            raise EmptyBandError("every band simplex lies near a critical point of F "
                                 "(grad F ~ 0): the band is empty")
    local = np.full(grid.n_vertices, -1, dtype=np.int32)
    local[cand] = np.arange(len(cand), dtype=np.int32)
    return Band(grid, mask, cand, local, F, G, D, critical)
