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
    modes : FrameModes or None
        Rigid part and weakly determined Killing fields, for the tracker's
        continuity in time (:mod:`isotrack.core.continuity`); None unless asked for.
    continuity : {None, "carried", "open"}
        What the continuity in time did with a frame that has weak directions:
        "carried", continued from the frames around it; "open", left as solved
        (its run of weak frames starts or ends the times tracked:
        :func:`isotrack.core.continuity.carry_stream`'s ``ends``). None: no weak
        direction, or no continuity.
    """

    modes = None
    continuity = None
    #: The finite-difference order of the gradients the field was solved with (2 or 4,
    #: ``Tracker(gradient_order=)``); the tracker projects onto that frame's surface with it.
    gradient_order = 2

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

    def _points(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"points must have shape (n, {self.dim}), got {x.shape}")
        return x

    def contains(self, x, *, located=None) -> np.ndarray:
        """Whether each point ``(n, d)`` lies on a band simplex.

        ``located``: ``grid.locate(x)``, where the caller has it already (the
        location on the grid is the same for every frame's field; only the
        band differs).
        """
        x = self._points(x)
        cells, types, _, inside = self.grid.locate(x) if located is None else located
        # (numpy's vectorised search: 0.02 ms for 500 points at 75^3, where the compiled
        # pass of evaluate, which sums V as well, takes 0.055)
        return inside & self.band.simplex_mask[cells, types]

    def __call__(self, x, *, extend: bool = False, located=None) -> np.ndarray:
        """Velocities at points ``x`` ``(n, d) -> (n, d)``; NaN off the band unless ``extend``."""
        return self.evaluate(x, extend=extend, jacobian=False, located=located)[0]

    def jacobian(self, x, *, extend: bool = False) -> np.ndarray:
        """DV at points ``x`` ``(n, d) -> (n, d, d)``, ``[n, k, l] = dV_k / dx_l``."""
        return self.evaluate(x, extend=extend, values=False)[1]

    def evaluate(self, x, *, extend: bool = False, values: bool = True, jacobian: bool = True,
                 located=None):
        """``(V, DV)`` at points ``x`` with one point location (either may be None if not asked).

        ``located``: ``grid.locate(x)`` if already known (see :meth:`contains`).
        """
        from ._kernels import band_point_values  # (numba: imported where first used)

        x = self._points(x)
        cells, types, bary, inside = self.grid.locate(x) if located is None else located
        # one compiled pass a point: its simplex looked up in the band, V and DV summed
        in_band, V, J = band_point_values(cells, types, bary, inside, self.grid,
                                          self._simplex_keys, self.band.vertices,
                                          self.vertex_values, jacobian=jacobian)
        off = None if (not extend or in_band.all()) else ~in_band
        if off is not None:  # first order from the nearest band vertex
            idx = self.nearest_vertex(x[off])
            Joff = self.vertex_jacobians(idx)
            y = self.band.points[idx]
            V[off] = self.vertex_values[idx] + np.einsum("nkl,nl->nk", Joff, x[off] - y)
            if jacobian:
                J[off] = Joff
        return (V if values else None), J

    @cached_property
    def _simplex_keys(self) -> np.ndarray:
        """The band's simplices as increasing ``cell * S + type`` (a compact band's own)."""
        return self.band.simplex_indices()

    # ----------------------------------------------------------- extension
    @cached_property
    def _tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.band.points)

    def nearest_vertex(self, x, *, reach: int = 2) -> np.ndarray:
        """Band-local index of the band vertex nearest to each point ``(n, d)``.

        Searched among the grid vertices within ``reach`` cells of the nearest
        one (a vertex found closer than ``reach - 1/2`` cells is the nearest of
        all); the few points farther from the band go to a k-d tree of the
        band, built only then.
        """
        x = np.asarray(x, dtype=float)
        grid = self.grid
        u = (x - grid.lower) / grid.spacing
        base = np.rint(u).astype(np.int64)  # (n, d)
        r = np.arange(-reach, reach + 1)
        offs = np.stack(np.meshgrid(*[r] * self.dim, indexing="ij"), axis=-1).reshape(-1, self.dim)
        cand = base[:, None, :] + offs[None, :, :]  # (n, c, d)
        inside = np.all((cand >= 0) & (cand < np.asarray(grid.shape)), axis=2)
        flat = np.where(inside, np.clip(cand, 0, None) @ grid.strides, 0)
        loc = np.where(inside, self.band.local[np.minimum(flat, grid.n_vertices - 1)], -1)
        dist = np.where(loc >= 0, np.linalg.norm((cand - u[:, None, :]) * grid.spacing, axis=2),
                        np.inf)
        k = np.argmin(dist, axis=1)
        best = dist[np.arange(len(x)), k]
        out = loc[np.arange(len(x)), k].astype(np.int64)
        far = ~(best <= (reach - 0.5) * grid.spacing.min())
        if far.any():
            out[far] = self._tree.query(x[far])[1]
        return out

    @cached_property
    def simplex_jacobians(self) -> np.ndarray:
        """DV on every band simplex, ``(m, d, d)`` (in ``band.simplices()`` order)."""
        _, types, verts = self.band.simplices()
        g = self.grid.simplex_gradients[types]
        return np.einsum("mai,mal->mil", self.vertex_values[verts], g)

    def vertex_jacobians(self, index) -> np.ndarray:
        """Mean DV over the band simplices around band vertices ``index``, ``(n, d, d)``.

        For each of the S(d+1) simplex slots a vertex can occupy, the simplex
        (if it is in the band) and its constant DV = sum_b v_b g_b^T; only the
        vertices asked for are visited.
        """
        grid = self.grid
        index = np.asarray(index, dtype=np.int64)
        O = grid.simplex_offsets  # (S, d+1, d)
        S, n1, d = O.shape
        multi = np.stack(np.unravel_index(self.band.vertices[index], grid.shape), axis=1)
        cshape = np.asarray(grid.cell_shape)
        acc = np.zeros((len(index), d, d))
        cnt = np.zeros(len(index))
        g_all = grid.simplex_gradients  # (S, d+1, d)
        for p in range(S):  # S (d+1) slots, vectorised over the vertices
            for a in range(n1):
                c = multi - O[p, a]
                ok = np.all((c >= 0) & (c < cshape), axis=1)
                cell = np.ravel_multi_index(tuple(np.clip(c, 0, cshape - 1).T), grid.cell_shape)
                ok &= self.band.simplex_mask[cell, p]
                if not ok.any():
                    continue
                verts = self.band.local[(c[ok][:, None, :] + O[p][None]) @ grid.strides]
                acc[ok] += np.einsum("mbi,bl->mil", self.vertex_values[verts], g_all[p])
                cnt[ok] += 1.0
        return acc / np.maximum(cnt, 1.0)[:, None, None]

    # --------------------------------------------------------- diagnostics
    def energy(self) -> float:
        """The Killing energy int ||DV + DV^T||^2 over the band."""
        J = self.simplex_jacobians
        P = J + J.transpose(0, 2, 1)
        return float(self.grid.simplex_volume * np.sum(P * P))
