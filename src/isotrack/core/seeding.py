"""Seed points spread over a zero level set."""

from __future__ import annotations

import numpy as np

from .errors import EmptyBandError, InputError
from .integrate import project_to_surface

__all__ = ["surface_points", "near_vertices"]


#: Projection steps of every candidate before the farthest-point choice; the chosen then
#: take the rest of :data:`PROJECTION_STEPS`, so each seed is projected as far as before
#: while most candidates skip seven steps: at 256^3 the 64k candidates' projection took
#: 2.9 s of a 4.4 s seeding (the choice itself 1.5 s, now compiled). On sampled data the
#: steps converge linearly (the interpolated gradient is not the interpolant's): after
#: three the candidates are 3e-10 (200^2) to 2e-7 (75^3) from their ten-step positions,
#: and the choice, chaotic in round-off, picks other but equally spread seeds (tested).
CHOICE_STEPS = 3
PROJECTION_STEPS = 10


def near_vertices(values: np.ndarray, grid) -> np.ndarray:
    """Flat indices of the vertices with a sign change of ``values`` to an axis neighbour:
    each lies within a cell of the surface."""
    near = np.zeros(values.shape, dtype=bool)
    for k in range(grid.dim):
        lo = [slice(None)] * grid.dim
        hi = [slice(None)] * grid.dim
        lo[k], hi[k] = slice(0, -1), slice(1, None)
        change = (values[tuple(lo)] > 0) != (values[tuple(hi)] > 0)
        near[tuple(lo)] |= change
        near[tuple(hi)] |= change
    return np.flatnonzero(near)


def surface_points(ls, grid, t: float, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` points on F_t = 0, spread by farthest-point sampling, ``(n, d)``.

    Grid vertices next to a sign change of F are projected onto the surface;
    ``n`` of them are then chosen by farthest-point sampling from a random start (``seed``).
    """
    from ._kernels import farthest_points

    if n < 1:
        raise InputError(f"the number of seeds must be positive, got {n}")
    start = grid.points(near_vertices(ls.grid_values(grid, t), grid))

    def usable(x):  # on the grid, with F finite there
        return np.isfinite(x).all(axis=1) & grid.contains(x)

    def spread(x):
        return x[farthest_points(x, n, int(np.random.default_rng(seed).integers(len(x))))]

    x, _ = project_to_surface(ls, start, t, iterations=CHOICE_STEPS)
    if len(x) and usable(x).all():
        y = spread(x)
        if PROJECTION_STEPS > CHOICE_STEPS:
            y, _ = project_to_surface(ls, y, t, iterations=PROJECTION_STEPS - CHOICE_STEPS)
        if usable(y).all():
            return y
    # a candidate left the grid (or F is not finite there) on the way: every one projected
    # the whole way, then chosen
    x, _ = project_to_surface(ls, start, t, iterations=PROJECTION_STEPS)
    x = x[usable(x)]
    if len(x) == 0:
        raise EmptyBandError("the surface F = 0 does not cross the grid: no seeds")
    return spread(x)
