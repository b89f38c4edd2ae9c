"""Regular grids and their Freudenthal (Kuhn) simplicial subdivision.

Paper section 4.1, Figure 4: every cell of the cubical grid is cut into
``d!`` simplices (2 triangles per square, 6 tetrahedra per cube). Simplex
``p`` of a cell with lowest corner ``c`` has the vertices

    c, c + e_{pi(0)}, c + e_{pi(0)} + e_{pi(1)}, ..., c + (1, ..., 1)

for the ``p``-th permutation ``pi`` of the axes. The subdivision is the same
in every cell, so neighbouring cells share faces, and every simplex of one
type has the same shape: its hat-function gradients and volume are constants
computed once per grid (:meth:`Grid.simplex_gradients`).

Arrays follow numpy's ``'ij'`` order: vertex ``(i, j[, k])`` sits at
``lower + (i, j[, k]) * spacing`` and has the flat index
``np.ravel_multi_index((i, j[, k]), shape)``.
"""

from __future__ import annotations

import itertools
import math
from functools import cached_property

import numpy as np

__all__ = ["Grid"]


class Grid:
    """A regular grid of vertices with its Freudenthal subdivision.

    Parameters
    ----------
    shape : tuple of int, length d in {2, 3}
        Number of vertices along each axis (at least 2).
    lower, upper : tuple of float, length d
        Coordinates of the first and last vertex along each axis, in domain
        units; ``upper > lower`` on every axis.

    Examples
    --------
    >>> g = Grid((5, 5), (0.0, 0.0), (1.0, 1.0))
    >>> g.spacing
    array([0.25, 0.25])
    >>> g.simplex_offsets.shape    # 2 triangles of 3 vertices in 2D
    (2, 3, 2)
    """

    def __init__(self, shape, lower=None, upper=None):
        shape = tuple(int(n) for n in np.atleast_1d(shape))
        d = len(shape)
        if d not in (2, 3):
            raise ValueError(f"Grid shape must have 2 or 3 entries, got {shape}")
        if min(shape) < 2:
            raise ValueError(f"Grid shape needs at least 2 vertices per axis, got {shape}")
        lower = np.zeros(d) if lower is None else np.asarray(lower, dtype=float)
        upper = np.ones(d) if upper is None else np.asarray(upper, dtype=float)
        if lower.shape != (d,) or upper.shape != (d,):
            raise ValueError(f"Grid lower and upper must have {d} entries each, like shape {shape}")
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError("Grid lower and upper must be finite")
        if np.any(upper <= lower):
            raise ValueError(f"Grid upper {upper.tolist()} must exceed lower {lower.tolist()}")
        self.shape = shape
        self.dim = d
        self.lower = lower
        self.upper = upper
        self.spacing = (upper - lower) / (np.asarray(shape) - 1)

    @classmethod
    def from_spacing(cls, shape, origin, spacing) -> Grid:
        """The grid with ``shape`` vertices starting at ``origin`` with ``spacing``.

        ``spacing`` is a scalar or one value per axis, in domain units.
        """
        shape = tuple(int(n) for n in np.atleast_1d(shape))
        origin = np.asarray(origin, dtype=float)
        spacing = np.broadcast_to(np.asarray(spacing, dtype=float), origin.shape)
        if np.any(~np.isfinite(spacing)) or np.any(spacing <= 0):
            raise ValueError(f"spacing must be positive, got {spacing.tolist()}")
        return cls(shape, origin, origin + spacing * (np.asarray(shape) - 1))

    def __repr__(self) -> str:
        return f"Grid(shape={self.shape}, lower={self.lower.tolist()}, upper={self.upper.tolist()})"

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, Grid)
            and self.shape == other.shape
            and np.array_equal(self.lower, other.lower)
            and np.array_equal(self.upper, other.upper)
        )

    def __hash__(self) -> int:
        return hash((self.shape, tuple(self.lower), tuple(self.upper)))

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return math.prod(self.shape)

    @property
    def cell_shape(self) -> tuple[int, ...]:
        return tuple(n - 1 for n in self.shape)

    @property
    def n_cells(self) -> int:
        return math.prod(self.cell_shape)

    @property
    def diameter(self) -> float:
        """Length of the domain's diagonal, in domain units."""
        return float(np.linalg.norm(self.upper - self.lower))

    @cached_property
    def strides(self) -> np.ndarray:
        """Flat-index step along each axis, ``(d,)`` int."""
        return np.array([math.prod(self.shape[k + 1 :]) for k in range(self.dim)], dtype=np.int64)

    # --------------------------------------------------------------- vertices
    def points(self, index=None) -> np.ndarray:
        """Coordinates of vertices with flat ``index`` (all if None), ``(n, d)``."""
        if index is None:
            return self.slab_points(0, self.shape[0])
        multi = np.unravel_index(np.asarray(index), self.shape)
        return self.lower + np.stack(multi, axis=-1) * self.spacing

    def slab_points(self, start: int, stop: int) -> np.ndarray:
        """Coordinates of the vertices with first index in ``[start, stop)``, ``(n, d)``.

        In flat-index order; the same floats as :meth:`points` (by broadcasting).
        """
        shape = (stop - start,) + self.shape[1:]
        out = np.empty(shape + (self.dim,))
        for k, n in enumerate(shape):
            view = [1] * self.dim
            view[k] = n
            idx = np.arange(start, stop) if k == 0 else np.arange(n)
            out[..., k] = self.lower[k] + idx.reshape(view) * self.spacing[k]
        return out.reshape(-1, self.dim)

    def meshgrid(self) -> list[np.ndarray]:
        """Vertex coordinates as d arrays of the grid's shape ('ij' indexing)."""
        axes = [np.linspace(lo, hi, n) for lo, hi, n in zip(self.lower, self.upper, self.shape)]
        return np.meshgrid(*axes, indexing="ij")

    # ----------------------------------------------------- Freudenthal simplices
    @cached_property
    def simplex_offsets(self) -> np.ndarray:
        """Vertex offsets of the ``d!`` simplex types in a cell, ``(S, d+1, d)`` int.

        Simplex type ``p`` follows the ``p``-th permutation of the axes (in
        ``itertools.permutations`` order) from corner 0 to corner (1, ..., 1).
        """
        types = []
        for perm in itertools.permutations(range(self.dim)):
            corner = np.zeros(self.dim, dtype=np.int64)
            verts = [corner.copy()]
            for axis in perm:
                corner[axis] = 1
                verts.append(corner.copy())
            types.append(verts)
        return np.array(types, dtype=np.int64)

    @property
    def n_simplex_types(self) -> int:
        return math.factorial(self.dim)

    @cached_property
    def simplex_gradients(self) -> np.ndarray:
        """Gradients of the hat functions on each simplex type, ``(S, d+1, d)``.

        Row ``a`` of type ``p`` is the (constant) gradient of the barycentric
        coordinate of local vertex ``a``, in inverse domain units.
        """
        out = np.empty(self.simplex_offsets.shape, dtype=float)
        for p, offs in enumerate(self.simplex_offsets):
            edges = ((offs[1:] - offs[0]) * self.spacing).T  # (d, d): columns are edges
            inv = np.linalg.inv(edges)  # rows: gradients of lambda_1..lambda_d
            out[p, 1:] = inv
            out[p, 0] = -inv.sum(axis=0)
        return out

    @property
    def simplex_volume(self) -> float:
        """Volume (area in 2D) of every Freudenthal simplex, in domain units."""
        return float(np.prod(self.spacing)) / math.factorial(self.dim)

    def simplex_vertices(self, cells, types) -> np.ndarray:
        """Flat vertex indices of simplices ``(cells, types)``, ``(n, d+1)`` int.

        ``cells`` are flat cell indices (in ``cell_shape``), ``types`` in ``[0, S)``.
        """
        cmulti = np.stack(np.unravel_index(np.asarray(cells), self.cell_shape), axis=-1)
        vmulti = cmulti[:, None, :] + self.simplex_offsets[np.asarray(types)]
        return vmulti @ self.strides

    def cell_corner_vertex(self, cells) -> np.ndarray:
        """Flat index of the lowest vertex of each flat cell index."""
        cmulti = np.unravel_index(np.asarray(cells), self.cell_shape)
        return np.ravel_multi_index(cmulti, self.shape)

    @cached_property
    def type_of_permutation(self) -> dict[tuple[int, ...], int]:
        return {perm: p for p, perm in enumerate(itertools.permutations(range(self.dim)))}

    @cached_property
    def _type_of_code(self) -> np.ndarray:
        """Simplex type of each permutation, indexed by its base-d code."""
        d = self.dim
        table = np.full(d**d, -1, dtype=np.int64)
        for p_tuple, p in self.type_of_permutation.items():
            table[int(np.dot(p_tuple, d ** np.arange(d - 1, -1, -1)))] = p
        return table

    def locate(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The Freudenthal simplex containing each point.

        Parameters
        ----------
        x : (n, d) float array
            Points in domain units.

        Returns
        -------
        cells : (n,) int
            Flat cell index (points outside the grid are clamped to the nearest cell).
        types : (n,) int
            Simplex type in ``[0, S)``.
        bary : (n, d+1) float
            Barycentric coordinates of the point in the simplex's local vertex order.
        inside : (n,) bool
            Whether the point lies in the grid's box.
        """
        x = np.asarray(x, dtype=float)
        u = (x - self.lower) / self.spacing
        cshape = np.asarray(self.cell_shape)
        inside = np.all((u >= -1e-12) & (u <= cshape + 1e-12), axis=1)
        cell = np.clip(np.floor(u), 0, cshape - 1).astype(np.int64)
        f = np.clip(u - cell, 0.0, 1.0)
        # Kuhn simplex: axes visited in decreasing order of the fractional coordinate.
        perm = np.argsort(-f, axis=1, kind="stable")
        # Encode each permutation as an integer and look its type up.
        d = self.dim
        code = perm @ (d ** np.arange(d - 1, -1, -1))
        types = self._type_of_code[code]
        fs = np.take_along_axis(f, perm, axis=1)  # decreasing
        bary = np.empty((len(x), d + 1))
        bary[:, 0] = 1.0 - fs[:, 0]
        bary[:, 1:d] = fs[:, :-1] - fs[:, 1:]
        bary[:, d] = fs[:, -1]
        cells = np.ravel_multi_index(tuple(cell.T), self.cell_shape)
        return cells, types, bary, inside

    def contains(self, x) -> np.ndarray:
        """Whether each point of ``x`` (n, d) lies in the grid's box."""
        x = np.asarray(x, dtype=float)
        return np.all((x >= self.lower - 1e-12 * self.spacing) &
                      (x <= self.upper + 1e-12 * self.spacing), axis=1)


def multilinear_cells(grid: Grid, x):
    """The cells of points ``x``: their corner vertices (n, 2^d) int, the points' fractions
    of a cell along each axis (n, d), and each corner's side along each axis (2^d, d), the
    first axis the slowest."""
    x = np.asarray(x, dtype=float)
    u = (x - grid.lower) / grid.spacing
    cshape = np.asarray(grid.cell_shape)
    cell = np.clip(np.floor(u), 0, cshape - 1).astype(np.int64)
    f = np.clip(u - cell, 0.0, 1.0)
    d = grid.dim
    bits = (np.arange(2**d)[:, None] >> np.arange(d)[::-1][None, :]) & 1  # (2^d, d)
    return (cell @ grid.strides)[:, None] + bits @ grid.strides, f, bits


def multilinear_stencil(grid: Grid, x):
    """Corner vertices and weights of multilinear interpolation: (n, 2^d) int, (n, 2^d)."""
    idx, f, bits = multilinear_cells(grid, x)
    wts = np.prod(np.where(bits[None, :, :] == 1, f[:, None, :], 1.0 - f[:, None, :]), axis=2)
    return idx, wts
