"""Seed points spread over a zero level set."""

from __future__ import annotations

import numpy as np

from .errors import EmptyBandError, InputError
from .integrate import project_to_surface

__all__ = ["surface_points"]


#: Projection steps of every candidate before the farthest-point choice; the chosen then
#: take the rest of :data:`PROJECTION_STEPS`. Newton's steps converge quadratically, so
#: after three a vertex within a cell of the surface is on it to round-off and the choice
#: is the one the fully projected candidates give (the same seeds, checked on the test
#: suite's scenes), while most candidates skip seven steps: at 256^3 the 64k candidates'
#: projection took 2.9 s of a 4.4 s seeding (the choice itself 1.5 s, now compiled).
CHOICE_STEPS = 3
PROJECTION_STEPS = 10


def surface_points(ls, grid, t: float, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` points on F_t = 0, spread by farthest-point sampling, ``(n, d)``.

    Grid vertices next to a sign change of F are projected onto the surface;
    ``n`` of them are then chosen by farthest-point sampling from a random start (``seed``).
    """
    from ._kernels import farthest_points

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
    start = grid.points(np.flatnonzero(near))

    def candidates(x):
        ok = np.isfinite(x).all(axis=1) & grid.contains(x)
        return x[ok], ok.all()

    x, _ = project_to_surface(ls, start, t, iterations=CHOICE_STEPS)
    x, every = candidates(x)
    if len(x):
        first = int(np.random.default_rng(seed).integers(len(x)))
        y, rest = x[farthest_points(x, n, first)], PROJECTION_STEPS - CHOICE_STEPS
        if rest > 0:
            y, _ = project_to_surface(ls, y, t, iterations=rest)
        if every and candidates(y)[1]:
            return y
    # a candidate left the grid (or F is not finite there) on the way: every one projected
    # the whole way, then chosen
    x, _ = candidates(project_to_surface(ls, start, t, iterations=PROJECTION_STEPS)[0])
    if len(x) == 0:
        raise EmptyBandError("the surface F = 0 does not cross the grid: no seeds")
    first = int(np.random.default_rng(seed).integers(len(x)))
    return x[farthest_points(x, n, first)]
