"""Seed points spread over a zero level set."""

from __future__ import annotations

import numpy as np

from .errors import EmptyBandError, InputError
from .integrate import project_to_surface

__all__ = ["surface_points"]


def surface_points(ls, grid, t: float, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` points on F_t = 0, spread by farthest-point sampling, ``(n, d)``.

    Grid vertices next to a sign change of F are projected onto the surface;
    ``n`` of them are then chosen by farthest-point sampling from a random start (``seed``).
    """
    if n < 1:
        raise InputError(f"the number of seeds must be positive, got {n}")
    values = ls.grid_values(grid, t)
    # vertices with a sign change to an axis neighbour lie within a cell of the surface
    near = np.zeros(values.shape, dtype=bool)
    for k in range(grid.dim):
        lo = [slice(None)] * grid.dim
        hi = [slice(None)] * grid.dim
        lo[k], hi[k] = slice(0, -1), slice(1, None)
        change = (values[tuple(lo)] > 0) != (values[tuple(hi)] > 0)
        near[tuple(lo)] |= change
        near[tuple(hi)] |= change
    x = grid.points(np.flatnonzero(near))
    x, _ = project_to_surface(ls, x, t, iterations=10)
    x = x[np.isfinite(x).all(axis=1) & grid.contains(x)]
    if len(x) == 0:
        raise EmptyBandError("the surface F = 0 does not cross the grid: no seeds")
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(x)))]
    dist = np.linalg.norm(x - x[chosen[0]], axis=1)
    for _ in range(min(n, len(x)) - 1):  # n vectorised passes over the candidates
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(x - x[k], axis=1))
    return x[chosen]
