import math
from collections import Counter

import numpy as np
import pytest

from isotrack import Grid


@pytest.mark.parametrize("shape", [(4, 5), (3, 4, 5)])
def test_freudenthal_counts_and_volumes(shape):
    g = Grid(shape, np.zeros(len(shape)), np.arange(1, len(shape) + 1, dtype=float))
    d = g.dim
    assert g.simplex_offsets.shape == (math.factorial(d), d + 1, d)
    # the d! simplices of a cell fill it exactly
    assert g.simplex_volume * math.factorial(d) == pytest.approx(np.prod(g.spacing))
    # hat gradients sum to zero and reproduce linear functions: sum_a g_a x_a^T = I
    for p, offs in enumerate(g.simplex_offsets):
        grads = g.simplex_gradients[p]
        np.testing.assert_allclose(grads.sum(axis=0), 0, atol=1e-12)
        np.testing.assert_allclose((offs * g.spacing).T @ grads, np.eye(d), atol=1e-12)


@pytest.mark.parametrize("shape", [(4, 4), (3, 4, 3)])
def test_subdivision_is_conforming(shape):
    """Every interior facet is shared by exactly two simplices, boundary facets by one."""
    g = Grid(shape)
    S = g.n_simplex_types
    cells = np.repeat(np.arange(g.n_cells), S)
    types = np.tile(np.arange(S), g.n_cells)
    verts = np.sort(g.simplex_vertices(cells, types), axis=1)
    facets = Counter()
    for drop in range(g.dim + 1):
        for f in map(tuple, np.delete(verts, drop, axis=1)):
            facets[f] += 1
    assert set(facets.values()) <= {1, 2}
    # boundary facets lie in a face of the box
    pts = g.points()
    for f, c in facets.items():
        on_face = np.any(np.all(np.isclose(pts[list(f)], g.lower), axis=0)
                         | np.all(np.isclose(pts[list(f)], g.upper), axis=0))
        assert (c == 1) == on_face


@pytest.mark.parametrize("d", [2, 3])
def test_locate_barycentric(d, rng):
    g = Grid((5,) * d, -np.ones(d), 2 * np.ones(d))
    x = rng.uniform(-1, 2, size=(200, d))
    cells, types, bary, inside = g.locate(x)
    assert inside.all()
    assert (bary >= -1e-12).all()
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    verts = g.points(g.simplex_vertices(cells, types))
    np.testing.assert_allclose(np.einsum("na,nad->nd", bary, verts), x, atol=1e-12)


def test_grid_validation():
    with pytest.raises(ValueError, match="2 or 3 entries"):
        Grid((4,))
    with pytest.raises(ValueError, match="at least 2 vertices"):
        Grid((1, 4))
    with pytest.raises(ValueError, match="must exceed lower"):
        Grid((3, 3), (0, 0), (1, 0))
    with pytest.raises(ValueError, match="spacing must be positive"):
        Grid.from_spacing((3, 3), (0, 0), (0.1, -0.1))


@pytest.mark.parametrize("shape", [(7, 5), (7, 5, 4)])
def test_all_points_equal_indexed_points(shape):
    d = len(shape)
    g = Grid(shape, np.linspace(0.1, -1, d), np.linspace(1.3, 2, d))
    np.testing.assert_array_equal(g.points(), g.points(np.arange(g.n_vertices)))
