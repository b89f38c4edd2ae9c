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
