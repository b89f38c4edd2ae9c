"""Piecewise-linear velocity fields on a narrow band (paper section 4.1).

A :class:`VelocityField` holds one vector per band vertex and evaluates the
piecewise-linear interpolant on the band's Freudenthal simplices: values by
barycentric interpolation, the Jacobian DV as the (per-simplex constant)
``sum_a v_a g_a^T``.

Off the band a field is undefined (NaN) unless ``extend=True``: then it is
continued to first order from the nearest band vertex ``y``,
``V(x) ~ V(y) + DV(y) (x - y)``, with ``DV(y)`` the mean of DV over the
simplices around ``y``. The integrator needs this for V-dot with large time
steps (section 4.2), where the particle lies outside the next frame's band.
An affine field is continued exactly.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from .band import Band

__all__ = ["VelocityField"]


class VelocityField:
    """The AKVF of one frame.

    Attributes
    ----------
    band : Band
    time : float
    vertex_values : (nv, d) float
        The field at the band vertices (``band.points``).
    info : SolveInfo or None
        What the linear solve did.
    timings : dict
        Seconds spent in ``band``, ``assembly`` and ``solve``.
    """

    def __init__(self, band: Band, vertex_values: np.ndarray, *, time: float = 0.0,
                 info=None, timings=None):
        self.band = band
        self.grid = band.grid
        self.time = float(time)
        self.vertex_values = np.asarray(vertex_values, dtype=float)
        self.info = info
        self.timings = dict(timings or {})

    def __repr__(self) -> str:
        return (f"VelocityField(t={self.time:g}, {self.band.n_vertices} band vertices, "
                f"{self.band.n_simplices} simplices)")

    @property
    def dim(self) -> int:
        return self.grid.dim

    @property
    def points(self) -> np.ndarray:
        return self.band.points

    def _locate(self, x):
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"points must have shape (n, {self.dim}), got {x.shape}")
        cells, types, bary, inside = self.grid.locate(x)
        in_band = inside & self.band.simplex_mask[cells, types]
        verts = self.band.local[self.grid.simplex_vertices(cells, types)]
        return x, types, bary, in_band, verts

    def contains(self, x) -> np.ndarray:
        """Whether each point ``(n, d)`` lies on a band simplex."""
        return self._locate(x)[3]

    def __call__(self, x, *, extend: bool = False) -> np.ndarray:
        """Velocities at points ``x`` ``(n, d) -> (n, d)``; NaN off the band unless ``extend``."""
        return self.evaluate(x, extend=extend, jacobian=False)[0]

    def jacobian(self, x, *, extend: bool = False) -> np.ndarray:
        """DV at points ``x`` ``(n, d) -> (n, d, d)``, ``[n, k, l] = dV_k / dx_l``."""
        return self.evaluate(x, extend=extend, values=False)[1]

    def evaluate(self, x, *, extend: bool = False, values: bool = True, jacobian: bool = True):
        """``(V, DV)`` at points ``x`` with one point location (either may be None if not asked)."""
        x, types, bary, in_band, verts = self._locate(x)
        vb = self.vertex_values[verts[in_band]]  # (k, d+1, d)
        off = None if (not extend or in_band.all()) else ~in_band
        idx = None if off is None else self._tree.query(x[off])[1]
        V = J = None
        if values:
            V = np.full(x.shape, np.nan)
            V[in_band] = np.einsum("ka,kad->kd", bary[in_band], vb)
            if off is not None:  # first order from the nearest band vertex
                y = self.band.points[idx]
                V[off] = self.vertex_values[idx] + np.einsum(
                    "nkl,nl->nk", self.vertex_jacobians[idx], x[off] - y)
        if jacobian:
            J = np.full(x.shape + (self.dim,), np.nan)
            g = self.grid.simplex_gradients[types[in_band]]  # (k, d+1, d)
            J[in_band] = np.einsum("kai,kal->kil", vb, g)
            if off is not None:
                J[off] = self.vertex_jacobians[idx]
        return V, J

    # ----------------------------------------------------------- extension
    @cached_property
    def _tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.band.points)

    @cached_property
    def simplex_jacobians(self) -> np.ndarray:
        """DV on every band simplex, ``(m, d, d)`` (in ``band.simplices()`` order)."""
        _, types, verts = self.band.simplices()
        g = self.grid.simplex_gradients[types]
        return np.einsum("mai,mal->mil", self.vertex_values[verts], g)

    @cached_property
    def vertex_jacobians(self) -> np.ndarray:
        """Mean DV over the band simplices around each band vertex, ``(nv, d, d)``."""
        _, _, verts = self.band.simplices()
        J = self.simplex_jacobians
        acc = np.zeros((self.band.n_vertices, self.dim, self.dim))
        cnt = np.zeros(self.band.n_vertices)
        for a in range(verts.shape[1]):  # d+1 scatters, vectorised over simplices
            np.add.at(acc, verts[:, a], J)
            np.add.at(cnt, verts[:, a], 1.0)
        return acc / cnt[:, None, None]

    # --------------------------------------------------------- diagnostics
    def energy(self) -> float:
        """The Killing energy int ||DV + DV^T||^2 over the band."""
        J = self.simplex_jacobians
        P = J + J.transpose(0, 2, 1)
        return float(self.grid.simplex_volume * np.sum(P * P))
