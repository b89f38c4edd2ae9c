"""The narrow band (sections 3.10, 4.1): computed on the box around the surface."""

import numpy as np
import pytest

from isotrack.core.band import narrow_band
from isotrack.core.grid import Grid


def _ellipse(grid):
    x = grid.points()
    F = np.hypot((x[:, 0] - 0.45) / 0.25, (x[:, 1] - 0.5) / 0.15) - 1.0
    return F.reshape(grid.shape)


def _data(grid, values):
    def vertex_data(idx):
        F = values.reshape(-1)[idx]
        return F, np.ones((len(idx), grid.dim)), np.zeros(len(idx))

    return vertex_data


def test_band_does_not_depend_on_grid_far_from_the_surface():
    """The same surface on a grid with 40 more columns far away: the same band."""
    h = 1 / 80
    small = Grid.from_spacing((81, 81), (0.0, 0.0), h)
    big = Grid.from_spacing((121, 81), (0.0, 0.0), h)
    vs, vb = _ellipse(small), _ellipse(big)
    bs = narrow_band(small, vs, _data(small, vs), eps=3 / 64)
    bb = narrow_band(big, vb, _data(big, vb), eps=3 / 64)
    np.testing.assert_array_equal(bs.points, bb.points)
    np.testing.assert_array_equal(bs.F, bb.F)
    # the same simplices, cell by cell (cells of the small grid are the big one's first ones)
    ms = bs.simplex_mask.reshape(small.cell_shape + (2,))
    mb = bb.simplex_mask.reshape(big.cell_shape + (2,))
    np.testing.assert_array_equal(mb[: small.cell_shape[0]], ms)
    assert not mb[small.cell_shape[0]:].any()


def test_non_contiguous_values_give_the_same_band():
    """scikit-fmm reads strided arrays wrongly; the band must not care how values are laid out."""
    grid = Grid.from_spacing((81, 81), (0.0, 0.0), 1 / 80)
    v = _ellipse(grid)
    strided = np.zeros((81, 162))
    strided[:, ::2] = v
    view = strided[:, ::2]
    assert not view.flags["C_CONTIGUOUS"]
    b1 = narrow_band(grid, v, _data(grid, v), eps=3 / 64)
    b2 = narrow_band(grid, view, _data(grid, v), eps=3 / 64)
    np.testing.assert_array_equal(b1.vertices, b2.vertices)
    np.testing.assert_array_equal(b1.simplex_mask, b2.simplex_mask)


@pytest.mark.parametrize("dim", [2, 3])
def test_fast_marching_cut_short_of_the_box_gives_the_whole_march_band(monkeypatch, dim):
    """The march stops just past eps (narrow width), where every distance up to eps is final:
    the band is the one of a march over the whole box."""
    from isotrack.core import _kernels

    n = 81 if dim == 2 else 41
    grid = Grid.from_spacing((n,) * dim, (0.0,) * dim, 1 / (n - 1))
    x = grid.points()
    v = (np.linalg.norm((x - 0.48) / [0.3, 0.17, 0.22][:dim], axis=1) - 1.0).reshape(grid.shape)
    cut = narrow_band(grid, v, _data(grid, v), eps=3 / 64)
    whole = _kernels.narrow_distance

    def march_all(phi, dx, narrow=0.0):
        assert 3 / 64 < narrow < 3 / 64 + grid.spacing.max()  # the width cut short
        return whole(phi, dx)

    monkeypatch.setattr(_kernels, "narrow_distance", march_all)
    full = narrow_band(grid, v, _data(grid, v), eps=3 / 64)
    np.testing.assert_array_equal(cut.vertices, full.vertices)
    np.testing.assert_array_equal(cut.simplex_mask, full.simplex_mask)


def test_every_band_vertex_is_near_the_surface_and_crossings_are_in():
    grid = Grid.from_spacing((81, 81), (0.0, 0.0), 1 / 80)
    v = _ellipse(grid)
    band = narrow_band(grid, v, _data(grid, v), eps=3 / 64)
    # |F| / |grad F| bounds the distance to the ellipse from above by about its radii ratio
    assert np.abs(band.F).max() < 3 / 64 / 0.15 + 2 / 80 / 0.15
    cells, types, verts = band.simplices()
    assert (verts >= 0).all()
    # a cell with a sign change on its corners holds a band simplex
    inside = v <= 0
    corners = [inside[:-1, :-1], inside[1:, :-1], inside[:-1, 1:], inside[1:, 1:]]
    mixed = (np.logical_or.reduce(corners) & ~np.logical_and.reduce(corners)).reshape(-1)
    assert band.simplex_mask[mixed].any(axis=1).all()


def test_no_sign_change_is_reported():
    from isotrack.core.errors import EmptyBandError

    grid = Grid((20, 20))
    v = np.zeros(grid.shape) - 1.0
    v[0, 0] = 0.0  # touches zero but never crosses it
    with pytest.raises(EmptyBandError, match="does not"):
        narrow_band(grid, v, _data(grid, v), eps=0.1)


def test_compact_band_answers_every_lookup_as_the_dense_one(rng):
    """SimplexIndex / VertexIndex against the dense mask and local index, on every cell
    and simplex type and on random vertices (off the band -1), and np.asarray of each."""
    g = Grid.from_spacing((81, 81), (0.0, 0.0), 1 / 80)
    v = _ellipse(g)
    band = narrow_band(g, v, _data(g, v), eps=3 / 64)
    c = band.compact()
    assert c.is_compact and not band.is_compact and c.compact() is c
    cells = np.repeat(np.arange(g.n_cells), g.n_simplex_types)
    types = np.tile(np.arange(g.n_simplex_types), g.n_cells)
    np.testing.assert_array_equal(c.simplex_mask[cells, types], band.simplex_mask[cells, types])
    np.testing.assert_array_equal(c.simplex_mask[cells[:50], 1], band.simplex_mask[cells[:50], 1])
    idx = rng.integers(0, g.n_vertices, size=(300, 3))
    np.testing.assert_array_equal(c.local[idx], band.local[idx])
    np.testing.assert_array_equal(np.asarray(c.simplex_mask), band.simplex_mask)
    np.testing.assert_array_equal(np.asarray(c.local), band.local)
    assert c.n_simplices == band.n_simplices
    for a, b in zip(c.simplices(), band.simplices()):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c.simplex_indices(), np.flatnonzero(band.simplex_mask))
    assert c.simplex_mask.indices.dtype == np.int32  # (32-bit where every index fits)
    assert not c.simplex_mask[[-1, g.n_cells, 2**40], [0, 0, 1]].any()  # off the grid


def test_fields_on_compact_bands_are_the_same_floats():
    """The tracker's fields carry compact bands; evaluated anywhere (on the band, off it
    with extension, their Jacobians) they are the dense band's field."""
    from isotrack import Tracker, scenes
    from isotrack.core.field import VelocityField

    sc = scenes.get("ellipsoid-rotate", grid=30, frames=3)
    tr = Tracker(sc.levelset, sc.grid)
    dense = tr.band(0.5)  # the field's band as assembled (the tracker compacts it then)
    f = tr.field(0.5)
    assert f.band.is_compact and not dense.is_compact
    np.testing.assert_array_equal(f.band.vertices, dense.vertices)
    g = VelocityField(dense, f.vertex_values)
    x = np.random.default_rng(1).uniform(0.1, 0.9, size=(400, 3))
    np.testing.assert_array_equal(f.contains(x), g.contains(x))
    for a, b in zip(f.evaluate(x, extend=True), g.evaluate(x, extend=True)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(f.vertex_jacobians(np.arange(50)),
                                  g.vertex_jacobians(np.arange(50)))
    assert f.energy() == g.energy()
    # the band's memory, not the grid's: 78 KB against 254 KB here (30^3), 0.49 against
    # 2.1 MB at 60^3, 23 against 167 MB at 256^3
    compact = f.band.simplex_mask.indices.nbytes + f.band.local.vertices.nbytes
    assert compact < (dense.simplex_mask.nbytes + dense.local.nbytes) / 3
