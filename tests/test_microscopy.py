"""Microscopy in and out: TIFF and Zarr label stacks, divisions, napari tracks, image axes."""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pytest

from isotrack import InputError, TrackResult
from isotrack.cli import main
from isotrack.io import load_sequence, load_trajectories
from isotrack.io.labels import load_labels
from isotrack.io.napari import load_napari_tracks, napari_tracks, save_napari_tracks
from isotrack.scenes.cells import DivisionWarning, label_scene, link_cell

CELLS = files("isotrack") / "data" / "data_small.npz"


@pytest.fixture(scope="module")
def cells():
    return load_labels(CELLS)


# ------------------------------------------------------------------- TIFF and Zarr
def test_tiff_stack_reads_as_its_npz(cells, tmp_path):
    tifffile = pytest.importorskip("tifffile")
    path = tmp_path / "cells.tif"
    tifffile.imwrite(path, cells.astype(np.uint16))  # one page per frame, as Fiji writes
    back = load_labels(path)
    assert back.shape == (10, 234, 234) and back.dtype == np.int64
    np.testing.assert_array_equal(back, cells)
    one = tmp_path / "one.tiff"
    tifffile.imwrite(one, cells[0].astype(np.uint16))  # a single image is one frame
    assert load_labels(one).shape == (1, 234, 234)
    hyper = tmp_path / "hyper.tif"  # an ImageJ hyperstack T x Z x C x H x W with Z = C = 1
    tifffile.imwrite(hyper, cells[:, None, None].astype(np.uint16), imagej=True,
                     metadata={"axes": "TZCYX"})
    np.testing.assert_array_equal(load_labels(hyper), cells)


def test_tiff_stack_tracks_like_its_npz(cells, tmp_path, capsys):
    tifffile = pytest.importorskip("tifffile")
    tif = tmp_path / "cells.tif"
    tifffile.imwrite(tif, cells.astype(np.uint16))
    out = {}
    for src in (str(CELLS), str(tif)):
        seq, tr = tmp_path / "s.npz", tmp_path / f"t{len(out)}.npz"
        assert main(["make-scene", "--labels", src, "--cell", "1", "--out", str(seq)]) == 0
        assert main(["track", str(seq), "--seeds", "16", "--out", str(tr), "--quiet"]) == 0
        out[src] = load_trajectories(tr).positions
    a, b = out.values()
    np.testing.assert_array_equal(a, b)  # the same labels: the same floats
    assert "ids per frame [1, 1, 4, 4, 1, 7, 3, 6, 9, 10]" in capsys.readouterr().out


def test_zarr_label_array_and_group(cells, tmp_path):
    zarr = pytest.importorskip("zarr")
    arr = zarr.open_array(str(tmp_path / "a.zarr"), mode="w", shape=cells.shape,
                          chunks=(1,) + cells.shape[1:], dtype="u2")
    arr[...] = cells
    np.testing.assert_array_equal(load_labels(tmp_path / "a.zarr"), cells)
    group = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    make = group.create_array if hasattr(group, "create_array") else group.create_dataset
    make("labels", shape=cells.shape, dtype="u2")[...] = cells
    np.testing.assert_array_equal(load_labels(tmp_path / "g.zarr"), cells)
    with pytest.raises(InputError, match=r"g\.zarr: missing array 'masks' \(arrays present: "
                                         r"labels\)"):
        load_labels(tmp_path / "g.zarr", key="masks")
    with pytest.raises(InputError, match="no such Zarr store"):
        load_labels(tmp_path / "none.zarr")


def test_tiff_errors_are_one_line(tmp_path):
    pytest.importorskip("tifffile")
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"II*\0garbage")
    with pytest.raises(InputError, match=r"bad\.tif: cannot read the TIFF stack") as e:
        load_labels(bad)
    assert "\n" not in str(e.value)
    import tifffile

    tifffile.imwrite(tmp_path / "f.tif", np.zeros((2, 8, 8), np.float32))
    with pytest.raises(InputError, match="f.tif: the TIFF stack must hold integer label ids"):
        load_labels(tmp_path / "f.tif")


# ------------------------------------------------------------------- divisions
def test_the_dividing_c2c12_cell_is_reported_not_swapped(cells, tmp_path, capsys):
    with pytest.raises(InputError, match=r"cell 4 \(of frame 0\) divides between frames 8 and "
                                         r"9: ids 7 \(203 px\) and 8 \(93 px\) of frame 9"):
        link_cell(cells, 4)
    seq = tmp_path / "c.npz"
    assert main(["make-scene", "--labels", str(CELLS), "--cell", "4", "--out", str(seq)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "divides between frames 8 and 9" in err
    assert "--through-divisions larger" in err and not seq.exists()
    # following the larger daughter is a choice the user makes, and is told about
    assert main(["make-scene", "--labels", str(CELLS), "--cell", "4", "--through-divisions",
                 "larger", "--out", str(seq)]) == 0
    cap = capsys.readouterr()
    assert "ids per frame [4, 4, 1, 3, 9, 4, 7, 5, 5, 7]" in cap.out
    err = cap.err.splitlines()
    assert len(err) == 2 and all(s.startswith("isotrack: warning: ") for s in err)
    assert "followed id 7 of frame 9 (203 px)" in err[0]
    # the segmentation's dropout before the division is pointed out too
    assert "cell 4's area changes 487 -> 89 px between frames 7 and 8" in err[1]


def test_area_jumps():
    from isotrack.scenes.cells import area_jumps

    lab = np.zeros((4, 20, 20), int)
    lab[:, 2:12, 2:12] = 5
    lab[2] = 0
    lab[2, 2:6, 2:6] = 6  # 100 -> 16 -> 100 px: two jumps
    assert area_jumps(lab, [5, 5, 6, 5]) == [(1, 100, 16), (2, 16, 100)]
    assert area_jumps(lab, [5, 5, 6, 5], factor=10.0) == []


def test_divisions_and_merges_of_two_discs():
    """A disc that splits into two halves (a division), and two discs that fuse (a merge)."""
    i, j = np.meshgrid(np.arange(40), np.arange(60), indexing="ij")
    lab = np.zeros((3, 40, 60), np.int32)
    lab[0][(i - 20) ** 2 + (j - 30) ** 2 <= 100] = 1
    lab[1][((i - 20) ** 2 + (j - 30) ** 2 <= 100) & (j < 31)] = 2  # the left daughter, larger
    lab[1][((i - 20) ** 2 + (j - 30) ** 2 <= 100) & (j > 32)] = 3
    lab[2] = lab[1]
    with pytest.raises(InputError, match="cell 1 .* divides between frames 0 and 1: ids 2 .* "
                                         "and 3 .* of frame 1"):
        link_cell(lab, 1)
    with pytest.warns(DivisionWarning, match="followed id 2 of frame 1"):
        assert link_cell(lab, 1, through_divisions="larger")[1].tolist() == [1, 2, 2]
    # backwards in time the same event is a merge of 2 and 3 into 1
    fused = lab[::-1].copy()
    with pytest.raises(InputError, match="cell 2 .* merges between frames 1 and 2: ids 2 .* "
                                         "and 3 .* of frame 1"):
        link_cell(fused, 2)
    with pytest.raises(InputError, match="through_divisions must be one of stop, larger"):
        link_cell(lab, 1, through_divisions="smaller")


def test_cells_that_neither_divide_nor_merge_link_as_before(cells):
    assert link_cell(cells, 2)[1].tolist() == [2, 2, 6, 5, 7, 5, 2, 9, 8, 2]
    assert link_cell(cells, 6)[1].tolist() == [6, 6, 3, 1, 11, 3, 8, 2, 2, 5]


# ------------------------------------------------------------------- napari
def test_napari_tracks_layout_and_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    pos = rng.normal(size=(4, 3, 2))
    alive = np.ones((4, 3), bool)
    alive[2:, 1] = False  # particle 1 lost at frame 2
    res = TrackResult(pos, alive, np.linspace(0, 1, 4))
    data = napari_tracks(res)
    assert data.shape == (10, 4)
    assert data[:, 0].tolist() == [0, 0, 0, 0, 1, 1, 2, 2, 2, 2]
    assert data[:, 1].tolist() == [0, 1, 2, 3, 0, 1, 0, 1, 2, 3]
    np.testing.assert_array_equal(data[5, 2:], pos[1, 1])  # (y, x) = (row, column)
    path = tmp_path / "tracks.csv"
    assert save_napari_tracks(path, res) == 10
    assert path.read_text().splitlines()[0] == "track_id,t,y,x"
    np.testing.assert_allclose(load_napari_tracks(path), data, rtol=1e-9)
    res3 = TrackResult(rng.normal(size=(2, 2, 3)), np.ones((2, 2), bool), np.arange(2.0))
    save_napari_tracks(tmp_path / "t3.csv", res3)
    assert (tmp_path / "t3.csv").read_text().splitlines()[0] == "track_id,t,z,y,x"


def test_track_napari_out(cells, tmp_path, capsys):
    seq, tr, csv = tmp_path / "c.npz", tmp_path / "t.npz", tmp_path / "tracks.csv"
    assert main(["make-scene", "--labels", str(CELLS), "--cell", "2", "--out", str(seq)]) == 0
    assert main(["track", str(seq), "--seeds", "12", "--out", str(tr), "--napari-out",
                 str(csv)]) == 0
    assert "wrote " + str(csv) + ": 120 rows (track_id, t, y, x)" in capsys.readouterr().out
    data = load_napari_tracks(csv)
    res = load_trajectories(tr)
    np.testing.assert_allclose(data[data[:, 0] == 3][:, 2:], res.positions[:, 3], rtol=1e-9)
    # the points sit on the cell's outline of their frame: the label image agrees
    k, p = 9, data[(data[:, 1] == 9)][:, 2:]
    ids = cells[k][np.round(p[:, 0]).astype(int), np.round(p[:, 1]).astype(int)]
    assert (ids == 2).mean() > 0.4  # on the outline: about half the nearest pixels inside
    assert main(["track", str(seq), "--seeds", "12", "--out", str(tr), "--napari-out",
                 str(tmp_path / "t.txt")]) == 2
    assert "--napari-out " in capsys.readouterr().err


# ------------------------------------------------------------------- image axes
def test_label_sequences_plot_in_image_convention(tmp_path):
    """Rows run down and columns across, as imshow and napari show the image."""
    from matplotlib import image as mimage

    from isotrack.viz import plot

    lab = np.zeros((2, 60, 100), np.int32)
    lab[:, 5:20, 10:90] = 1  # a wide bar near the top of the picture
    sc = label_scene(lab, 1, smooth=0.0)
    seq, tr, png = tmp_path / "bar.npz", tmp_path / "t.npz", tmp_path / "bar.png"
    sc.levelset.save(seq)
    assert load_sequence(seq).image_convention
    assert main(["track", str(seq), "--seeds", "30", "--out", str(tr), "--quiet"]) == 0
    assert main(["plot", str(tr), "--sequence", str(seq), "--out", str(png), "--no-field",
                 "--quiet"]) == 0
    img = mimage.imread(png)
    assert img.shape[0] > 100 and img.shape[1] > 100
    fig = plot._figure(4, 4)
    ax = fig.add_subplot(1, 1, 1)
    plot._draw_2d(ax, load_trajectories(tr), load_sequence(seq), sc.grid, 1, field=None,
                  max_paths=5, norm=plot._norm(load_trajectories(tr)), image=True)
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("column", "row")
    assert ax.get_ylim()[0] > ax.get_ylim()[1]  # rows down
    # the drawn outline spans the bar's columns across and its rows down
    from matplotlib.contour import ContourSet

    xy = np.concatenate([p.vertices for c in ax.collections if isinstance(c, ContourSet)
                         for p in c.get_paths() if len(p.vertices)])
    assert 8 < xy[:, 0].min() < 11 and 88 < xy[:, 0].max() < 91  # columns 10-89
    assert 3 < xy[:, 1].min() < 6 and 18 < xy[:, 1].max() < 21  # rows 5-19
