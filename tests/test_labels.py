"""Label-image time-lapses: linking a cell by overlap, its signed distance, tracking its outline."""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from isotrack import InputError, Tracker
from isotrack.cli import main
from isotrack.io.labels import load_labels
from isotrack.scenes.cells import DivisionWarning, label_levelset, label_scene, link_cell

CELLS = files("isotrack") / "data" / "data_small.npz"


def disc_labels(T=6, shape=(60, 80), r=9.0, shift=(1.5, 2.0), other=True, aspect=1.0):
    """A disc (an ellipse of radii r, r / aspect) moving by ``shift`` pixels per frame, its id
    changing every frame, plus a still square."""
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    lab = np.zeros((T,) + shape, dtype=np.uint16)
    for k in range(T):
        c = (20 + shift[0] * k, 20 + shift[1] * k)
        lab[k][(i - c[0]) ** 2 + (aspect * (j - c[1])) ** 2 <= r**2] = 3 + k
        if other:
            lab[k, 45:55, 60:70] = 1
    return lab


def test_cells_are_linked_by_greatest_overlap():
    labels = load_labels(CELLS)
    assert labels.shape == (10, 234, 234)
    masks, ids = link_cell(labels, 1)
    assert ids.tolist() == [1, 1, 4, 4, 1, 7, 3, 6, 9, 10]
    assert all(np.array_equal(masks[k], labels[k] == ids[k]) for k in range(10))
    # linking backwards from a later frame finds the same cell
    assert link_cell(labels, 7, frame=5)[1].tolist() == ids.tolist()


def test_a_cell_that_disappears_is_reported():
    labels = load_labels(CELLS)
    with pytest.raises(InputError, match="cell 8 .* is lost at frame 9"), \
            pytest.warns(DivisionWarning, match="cell 8 .* divides between frames 3 and 4"):
        link_cell(labels, 8, name="cells.npz", through_divisions="larger")
    with pytest.raises(InputError, match=r"no cell with id 99 in frame 0 \(ids there: 1, 2"):
        link_cell(labels, 99)
    with pytest.raises(InputError, match="frame 12 does not exist"):
        link_cell(labels, 1, frame=12)


def test_disc_sdf_is_the_distance_to_its_circle():
    lab = disc_labels()
    ls, ids = label_levelset(lab, 3, upsample=4, smooth=0.0)
    assert ids.tolist() == [3, 4, 5, 6, 7, 8]
    g = ls.grid
    assert np.allclose(g.spacing, 0.25)
    for k in (0, 3):
        c = np.array([20 + 1.5 * k, 20 + 2.0 * k])
        x = g.points()
        exact = np.linalg.norm(x - c, axis=1) - 9.0
        near = np.abs(exact) < 3
        # a pixel mask's boundary lies within about half a pixel of the circle
        assert np.abs(ls.frame(k).ravel()[near] - exact[near]).max() < 0.75
        inside = ls.frame(k).ravel() <= 0
        assert np.array_equal(inside[np.abs(exact) > 1], (exact <= 0)[np.abs(exact) > 1])


def test_outline_points_stay_on_the_moving_outline():
    lab = disc_labels(T=6, other=False, r=10.0, aspect=10 / 6)
    sc = label_scene(lab, 3, smooth=1.0, name="cell")
    assert sc.size == pytest.approx(2 * np.hypot(10, 6), abs=1.5)  # its box diagonal
    res = Tracker(sc.levelset, eps=2.0).track(sc.seeds(24))
    assert res.alive[-1].all()
    for k, t in enumerate(res.times):  # on F_t = 0 to a tenth of a pixel
        assert np.abs(sc.levelset.values(res.positions[k], t)).max() < 0.1


def test_outline_points_of_a_translating_cell_move_with_it():
    """Fast-marching distances of each frame make F_t noisy: the paper's exact normal
    constraint follows the noise (6.6 px off), the smoothed normal speed does not."""
    lab = disc_labels(T=6, other=False, r=10.0, aspect=10 / 6)
    sc = label_scene(lab, 3, smooth=1.0, name="cell")
    seeds = sc.seeds(24)
    exact = Tracker(sc.levelset, eps=2.0).track(seeds)
    shift = exact.positions[-1] - exact.positions[0]
    assert np.linalg.norm(shift - [7.5, 10.0], axis=1).max() > 3.0
    res = Tracker(sc.levelset, eps=2.0, normal_smoothing=5.0).track(seeds)
    shift = res.positions[-1] - res.positions[0]
    # a rigid translation by (7.5, 10) pixels: the AKVF reproduces it
    np.testing.assert_allclose(shift.mean(axis=0), [7.5, 10.0], atol=0.5)
    assert np.linalg.norm(shift - [7.5, 10.0], axis=1).max() < 1.0


def test_cells_file_tracks_end_to_end_through_the_cli(tmp_path, capsys):
    seq = tmp_path / "cell.npz"
    assert main(["make-scene", "--labels", str(CELLS), "--cell", "1", "--out", str(seq)]) == 0
    assert "ids per frame [1, 1, 4, 4, 1, 7, 3, 6, 9, 10]" in capsys.readouterr().out
    out = tmp_path / "t.npz"
    assert main(["track", str(seq), "--seeds", "20", "--out", str(out), "--quiet"]) == 0
    res = np.load(out)
    assert res["positions"].shape == (10, 20, 2)
    assert res["alive"][-1].sum() >= 18


def test_cli_label_errors(tmp_path, capsys):
    seq = tmp_path / "cell.npz"
    assert main(["make-scene", "--labels", str(CELLS), "--out", str(seq)]) == 2
    assert "--labels needs --cell" in capsys.readouterr().err
    assert main(["make-scene", "--labels", str(CELLS), "--cell", "8", "--through-divisions",
                 "larger", "--out", str(seq)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "data_small.npz: cell 8" in err[-1] and "lost at frame 9" in err[-1]
    assert not seq.exists()


def test_load_labels_errors(tmp_path):
    np.save(tmp_path / "f.npy", np.zeros((2, 5, 5), float))
    with pytest.raises(InputError, match="integer label ids"):
        load_labels(tmp_path / "f.npy")
    np.save(tmp_path / "d.npy", np.zeros((5, 5), int))
    with pytest.raises(InputError, match=r"shape \(T, H, W\)"):
        load_labels(tmp_path / "d.npy")
    np.save(tmp_path / "n.npy", -np.ones((1, 5, 5), int))
    with pytest.raises(InputError, match="negative label ids"):
        load_labels(tmp_path / "n.npy")
    np.savez(tmp_path / "m.npz", a=np.zeros((1, 5, 5), int), b=np.zeros(3))
    with pytest.raises(InputError, match="missing array 'labels'"):
        load_labels(tmp_path / "m.npz")
    with pytest.raises(InputError, match="no such file"):
        load_labels(tmp_path / "none.npz")
    (tmp_path / "x.tif").write_bytes(b"II*\0")
    with pytest.raises(InputError, match=r"x\.tif: cannot read the TIFF stack"):
        load_labels(tmp_path / "x.tif")
    (tmp_path / "x.png").write_bytes(b"")
    with pytest.raises(InputError, match=r"\.npy, \.npz, \.tif/\.tiff file or a \.zarr"):
        load_labels(tmp_path / "x.png")


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".npy", ".npz"]))
def test_malformed_label_files_give_one_line_input_errors(tmp_path, data, suffix):
    path = tmp_path / f"l{suffix}"
    path.write_bytes((b"PK\x03\x04" if suffix == ".npz" else b"\x93NUMPY") + data)
    with pytest.raises(InputError) as e:
        load_labels(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)
