"""The library owns the defaults: the command line and Python give the same tracks.

A sequence in a box that is not the unit box, tracked once by ``isotrack
track`` with every default and once by ``Tracker(SampledLevelSet.load(f))``,
gives equal positions; coarse grids (16^2, 16^3) track with the default band.
"""

import numpy as np
import pytest

from isotrack import AnalyticLevelSet, Grid, SampledLevelSet, Tracker
from isotrack.cli import main
from isotrack.core.tracker import default_eps


def _turning_ellipse(dim, lower, upper):
    """An ellipse (ellipsoid) turning a quarter turn about the box centre, as an analytic F."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    c, L = (lower + upper) / 2, float(np.max(upper - lower))
    r = L * np.array([0.3, 0.2, 0.15][:dim])

    def F(x, t):
        th = 0.5 * np.pi * t
        y = x - c
        u = np.cos(th) * y[:, 0] + np.sin(th) * y[:, 1]
        v = -np.sin(th) * y[:, 0] + np.cos(th) * y[:, 1]
        q = np.stack([u, v] + ([y[:, 2]] if dim == 3 else []), axis=1) / r
        return L * 0.2 * (np.linalg.norm(q, axis=1) - 1.0)

    return AnalyticLevelSet(F, dim)


def test_cli_and_python_give_the_same_floats_in_a_box_of_side_4(tmp_path, capsys):
    grid = Grid((48, 48), (-2.0, -1.0), (2.0, 3.0))
    seq = _turning_ellipse(2, grid.lower, grid.upper).sample(grid, np.linspace(0, 1, 6))
    f = tmp_path / "seq.npz"
    seq.save(f)
    seeds = np.array([[1.2, 1.0], [0.0, 1.8], [-1.2, 1.0], [0.0, 0.2]])
    np.save(tmp_path / "seeds.npy", seeds)
    assert main(["track", str(f), "--seeds", str(tmp_path / "seeds.npy"),
                 "--out", str(tmp_path / "t.npz"), "--quiet"]) == 0
    res = Tracker(SampledLevelSet.load(f)).track(seeds)
    np.testing.assert_array_equal(np.load(tmp_path / "t.npz")["positions"], res.positions)
    # the default band is relative to the box: 3/64 of its side 4, not an absolute 3/64
    assert Tracker(SampledLevelSet.load(f)).eps == pytest.approx(4 * 3 / 64)
    assert res.alive.all()


@pytest.mark.parametrize("dim", [2, 3])
def test_a_16_grid_tracks_with_the_defaults(dim):
    grid = Grid((16,) * dim, (0.0,) * dim, (1.0,) * dim)
    ls = _turning_ellipse(dim, grid.lower, grid.upper)
    seq = ls.sample(grid, np.linspace(0, 1, 5))
    tr = Tracker(seq)
    assert tr.eps == pytest.approx(2 / 15)  # two cells: 3/64 is less than one
    x0 = np.array([[0.8, 0.5] + [0.5] * (dim - 2), [0.5, 0.7] + [0.5] * (dim - 2)])
    res = tr.track(x0)
    assert res.alive.all()
    # a quarter turn about the centre: the exact end points, within a cell of the 16-point grid
    c = np.full(dim, 0.5)
    R = np.eye(dim)
    R[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    exact = (res.positions[0] - c) @ R.T + c
    assert np.abs(res.positions[-1] - exact).max() < 1 / 15


def test_default_eps_is_relative_and_never_below_two_cells():
    assert default_eps(Grid((75, 75, 75), (0, 0, 0), (1, 1, 1))) == 3 / 64
    assert default_eps(Grid((200, 200), (-3, 0), (5, 2))) == pytest.approx(8 * 3 / 64)
    assert default_eps(Grid((10, 10), (0, 0), (1, 1))) == pytest.approx(2 / 9)
    # in 3D at most six cells: 3/64 of the box up to 128^3, then the band's surface only
    assert default_eps(Grid((128,) * 3, (0,) * 3, (1,) * 3)) == 3 / 64
    assert default_eps(Grid((256,) * 3, (0,) * 3, (1,) * 3)) == pytest.approx(6 / 255)
    assert default_eps(Grid((400, 400), (0, 0), (1, 1))) == 3 / 64  # 2D: the paper's


def test_slack_only_where_gradients_are_finite_differences():
    """The integrator's slack (SLACK_CELLS) is for gradients that can be wrong at kinks:
    analytic level sets keep the paper's projection of the integrator's point."""
    from isotrack import Tracker, scenes
    from isotrack.core.tracker import SLACK_CELLS

    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    assert Tracker(sc.levelset, sc.grid).slack == 0.0
    assert Tracker(sc.levelset.sample(sc.grid, sc.times)).slack == SLACK_CELLS
    assert Tracker(sc.levelset, sc.grid, slack=0.3).slack == 0.3
    with pytest.raises(ValueError, match="slack"):
        Tracker(sc.levelset, sc.grid, slack=-1)
