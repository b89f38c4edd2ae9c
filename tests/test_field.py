"""Piecewise-linear fields on the band and their first-order extension off it."""

import numpy as np
import pytest

from isotrack import Tracker, scenes
from isotrack.core.field import VelocityField


@pytest.fixture(scope="module", params=["ellipse-rotate", "ellipsoid-rotate"])
def field(request):
    sc = scenes.get(request.param, grid=60 if "ellipse-" in request.param else 24, frames=3)
    return Tracker(sc.levelset, sc.grid, eps=0.1).field(0.3)


def test_nearest_vertex_equals_kd_tree(field, rng):
    from scipy.spatial import cKDTree

    pts = field.band.points
    # near the band (mostly found on the grid) and far from it (the tree's case)
    x = np.concatenate([pts[rng.integers(0, len(pts), 300)]
                        + rng.normal(scale=0.03, size=(300, field.dim)),
                        rng.uniform(0, 1, size=(100, field.dim))])
    got = field.nearest_vertex(x)
    d_got = np.linalg.norm(pts[got] - x, axis=1)
    d_ref, _ = cKDTree(pts).query(x)
    np.testing.assert_allclose(d_got, d_ref, rtol=1e-12, atol=1e-15)


def test_vertex_jacobians_are_the_mean_over_the_simplices_around(field):
    _, _, verts = field.band.simplices()
    J = field.simplex_jacobians
    acc = np.zeros((field.band.n_vertices, field.dim, field.dim))
    cnt = np.zeros(field.band.n_vertices)
    for a in range(verts.shape[1]):
        np.add.at(acc, verts[:, a], J)
        np.add.at(cnt, verts[:, a], 1.0)
    ref = acc / cnt[:, None, None]
    idx = np.arange(0, field.band.n_vertices, 7)
    np.testing.assert_allclose(field.vertex_jacobians(idx), ref[idx], rtol=1e-12,
                               atol=1e-12 * np.abs(ref).max())


def test_affine_field_is_extended_exactly(field, rng):
    d = field.dim
    A = rng.normal(size=(d, d))
    b = rng.normal(size=d)
    f = VelocityField(field.band, field.band.points @ A.T + b)
    x = rng.uniform(0, 1, size=(200, d))
    assert not f.contains(x).all()
    V, J = f.evaluate(x, extend=True)
    np.testing.assert_allclose(V, x @ A.T + b, atol=1e-11)
    np.testing.assert_allclose(J, np.broadcast_to(A, J.shape), atol=1e-11)
    assert np.isnan(f(x[~f.contains(x)])).all()  # off the band without extend: undefined


def test_evaluation_at_a_given_grid_location_is_the_same(rng):
    from isotrack import Tracker, scenes

    sc = scenes.get("ellipse-shear", grid=60, frames=3)
    tr = Tracker(sc.levelset, sc.grid)
    f, g = tr.field(0.3), tr.field(0.6)  # two bands on one grid
    x = f.points[rng.choice(f.band.n_vertices, 300)] + rng.normal(0, 0.02, (300, 2))
    loc = sc.grid.locate(x)
    for fld in (f, g):
        np.testing.assert_array_equal(fld.contains(x, located=loc), fld.contains(x))
        for a, b in zip(fld.evaluate(x, extend=True, located=loc), fld.evaluate(x, extend=True)):
            np.testing.assert_array_equal(a, b)
    assert not g.contains(x).all()  # some points lie off the second band: extension exercised
