"""Pictures and animations: `isotrack plot`, isotrack.viz.plot, isotrack.viz.render3d."""

import numpy as np
import pytest
from matplotlib import image as mimage
from PIL import Image

from isotrack import Tracker, TrackResult, scenes
from isotrack.cli import main
from isotrack.core.errors import InputError
from isotrack.core.grid import Grid
from isotrack.core.levelset import AnalyticLevelSet
from isotrack.io import load_sequence, load_trajectories, save_trajectories
from isotrack.viz import plot, render3d


def _case(tmp_path_factory, name, grid, frames, n):
    d = tmp_path_factory.mktemp(name)
    seq, tr = d / "seq.npz", d / "tr.npz"
    assert main(["make-scene", name, "--grid", str(grid), "--frames", str(frames),
                 "--out", str(seq)]) == 0
    assert main(["track", str(seq), "--seeds", str(n), "--out", str(tr), "--quiet"]) == 0
    return seq, tr


@pytest.fixture(scope="module")
def case2d(tmp_path_factory):
    return _case(tmp_path_factory, "ellipse-rotate", 40, 4, 20)


@pytest.fixture(scope="module")
def case3d(tmp_path_factory):
    return _case(tmp_path_factory, "ellipsoid-rotate", 24, 3, 30)


def _check_picture(img, shape):
    """``img`` (H, W, 3|4) of ``shape`` shows a drawing: neither blank nor noise."""
    assert img.shape[:2] == shape
    rgb = np.asarray(img[..., :3], dtype=float)
    rgb = rgb / 255.0 if rgb.max() > 1 else rgb
    ink = (rgb < 0.9).any(axis=-1).mean()  # fraction of pixels that are not (near) white
    assert 0.01 < ink < 0.7, ink
    colours = len(np.unique((rgb * 255).astype(np.uint8).reshape(-1, 3), axis=0))
    assert colours > 50  # lines, colour map, text: not a flat picture
    # the turbo colours of the particles are there: saturated pixels
    sat = rgb.max(axis=-1) - rgb.min(axis=-1)
    assert (sat > 0.5).sum() > 30


def _files(path):
    return sorted(p.name for p in path.iterdir())


# --------------------------------------------------------------------- 2D
def test_plot_2d_png(case2d, tmp_path, capsys):
    seq, tr = case2d
    out = tmp_path / "f.png"
    assert main(["plot", str(tr), "--sequence", str(seq), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out} (matplotlib)"
    _check_picture(mimage.imread(out), (660, 726))
    assert _files(tmp_path) == ["f.png"]  # no temporary file left


def test_plot_2d_default_path_frame_and_quiet(case2d, tmp_path, capsys):
    seq, tr = case2d
    dst = tmp_path / "tr.npz"
    dst.write_bytes(tr.read_bytes())
    assert main(["plot", str(dst), "--sequence", str(seq), "--frame", "-3", "--no-field",
                 "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    _check_picture(mimage.imread(tmp_path / "tr.png"), (660, 726))


def test_field_arrows_change_the_picture(case2d, tmp_path):
    seq, tr = case2d
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    assert main(["plot", str(tr), "--sequence", str(seq), "--out", str(a), "--quiet"]) == 0
    assert main(["plot", str(tr), "--sequence", str(seq), "--out", str(b), "--quiet",
                 "--no-field"]) == 0
    ia, ib = mimage.imread(a)[..., :3], mimage.imread(b)[..., :3]
    # grey arrows: pixels that are grey in a and white in b
    grey = (np.ptp(ia, axis=-1) < 0.05) & (ia.mean(axis=-1) < 0.8) & (ib.min(axis=-1) > 0.95)
    assert grey.sum() > 200


def test_plot_2d_gif(case2d, tmp_path, capsys):
    seq, tr = case2d
    out = tmp_path / "a.gif"
    assert main(["plot", str(tr), "--sequence", str(seq), "--animate", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out} (matplotlib)"
    assert _files(tmp_path) == ["a.gif"]  # --animate alone writes no PNG
    with Image.open(out) as im:
        assert im.format == "GIF" and im.n_frames == 4
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")))
    for f in frames:
        _check_picture(f, (600, 660))
    assert np.abs(frames[0].astype(int) - frames[2]).max() > 100  # the particles move


def test_mp4(case2d, tmp_path, monkeypatch, capsys):
    seq, tr = case2d
    out = tmp_path / "a.mp4"
    if plot.ffmpeg_available():
        assert main(["plot", str(tr), "--sequence", str(seq), "--animate", str(out),
                     "--quiet"]) == 0
        assert out.read_bytes()[4:8] == b"ftyp" and out.stat().st_size > 1000
        out.unlink()
    monkeypatch.setattr(plot, "ffmpeg_available", lambda: False)
    png = tmp_path / "f.png"
    assert main(["plot", str(tr), "--sequence", str(seq), "--out", str(png), "--animate",
                 str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{out}: writing MP4 needs ffmpeg" in err
    assert _files(tmp_path) == []  # not even the PNG


# --------------------------------------------------------------------- 3D
def test_plot_3d_png(case3d, tmp_path, capsys):
    seq, tr = case3d
    out = tmp_path / "f.png"
    assert main(["plot", str(tr), "--sequence", str(seq), "--out", str(out)]) == 0
    said = capsys.readouterr().out.strip()
    img = mimage.imread(out)
    if render3d.can_render():
        assert said == f"wrote {out} (pyvista)"
        assert img.shape[:2] == (625, 1200)
    else:  # the fallback says why in the title and on the command line
        assert said.startswith(f"wrote {out} (matplotlib 3D: ")
    _check_picture(img, img.shape[:2])


def test_plot_3d_pyvista_gif(case3d, tmp_path):
    if not render3d.can_render():
        pytest.skip(render3d.why_not())
    seq, tr = case3d
    res, ls = load_trajectories(tr), load_sequence(seq)
    out = tmp_path / "a.gif"
    seen = []
    assert plot.animate(res, ls, out, backend="pyvista", progress=lambda k, n: seen.append(k)
                        ) == "pyvista"
    assert set(seen) == {0, 1, 2}
    with Image.open(out) as im:
        assert im.n_frames == 3 and im.size == (1200, 625)
        im.seek(2)
        _check_picture(np.asarray(im.convert("RGB")), (625, 1200))


def test_matplotlib_3d_fallback(case3d, tmp_path, monkeypatch):
    seq, tr = case3d
    res, ls = load_trajectories(tr), load_sequence(seq)
    assert plot.plot_result(res, ls, tmp_path / "m.png", backend="matplotlib") == "matplotlib"
    _check_picture(mimage.imread(tmp_path / "m.png"), (605, 1210))
    # where VTK cannot render, "auto" falls back and says why
    monkeypatch.setattr(render3d, "_state", {"ok": False, "why": "VTK cannot render (test)"})
    used = plot.plot_result(res, ls, tmp_path / "f.png", frame=1)
    assert used == "matplotlib 3D: VTK cannot render (test)"
    _check_picture(mimage.imread(tmp_path / "f.png"), (605, 1210))
    with pytest.raises(ImportError, match=r"VTK cannot render \(test\)"):
        plot.plot_result(res, ls, tmp_path / "g.png", backend="pyvista")
    assert plot.animate(res, ls, tmp_path / "a.gif", fps=5).startswith("matplotlib 3D")
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 3


def test_surface_of_a_sphere():
    pytest.importorskip("pyvista")
    # VTK's contour of a sampled sphere SDF: points on the sphere, area close to 4 pi r^2
    g = Grid((33, 33, 33), (-1, -1, -1), (1, 1, 1))
    ls = AnalyticLevelSet(lambda x, t: np.linalg.norm(x, axis=1) - 0.6, 3)
    verts, faces = render3d.surface_triangles(ls, g, 0.0)
    assert faces.shape[1] == 3 and faces.max() < len(verts)
    assert np.abs(np.linalg.norm(verts, axis=1) - 0.6).max() < 0.01
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                axis=1).sum()
    assert abs(area / (4 * np.pi * 0.36) - 1) < 0.02
    # and nothing where the surface does not cross the grid
    far = AnalyticLevelSet(lambda x, t: np.linalg.norm(x, axis=1) + 1.0, 3)
    assert render3d.surface_triangles(far, g, 0.0)[1].shape == (0, 3)


# ------------------------------------------------------------------ errors
def _fails(args, capsys, *needles):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("isotrack: error: ") and err.count("\n") == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_errors_write_nothing(case2d, case3d, tmp_path, capsys):
    seq, tr = case2d
    seq3, tr3 = case3d
    png, gif = str(tmp_path / "f.png"), str(tmp_path / "a.gif")
    _fails(["plot", str(tmp_path / "none.npz"), "--sequence", str(seq), "--out", png],
           capsys, f"{tmp_path / 'none.npz'}: no such file")
    _fails(["plot", str(tr), "--sequence", str(tmp_path / "none.npz"), "--out", png],
           capsys, f"{tmp_path / 'none.npz'}: no such file")
    _fails(["plot", str(tr), "--sequence", str(seq3), "--out", png], capsys,
           f"{tr}: the trajectories are 2D but the sequence {seq3} is 3D")
    _fails(["plot", str(tr3), "--sequence", str(seq), "--animate", gif], capsys,
           f"{tr3}: the trajectories are 3D but the sequence {seq} is 2D")
    for k in ("4", "-5"):
        _fails(["plot", str(tr), "--sequence", str(seq), "--frame", k, "--out", png], capsys,
               f"{tr}: frame {k} is out of range: the trajectories have 4 frame(s), 0 to 3")
    _fails(["plot", str(tr), "--sequence", str(seq), "--out", str(tmp_path / "f.jpg")], capsys,
           "f.jpg: the picture must be a .png file")
    _fails(["plot", str(tr), "--sequence", str(seq), "--out", png, "--animate",
            str(tmp_path / "a.avi")], capsys, "a.avi: the animation must be a .gif or .mp4 file")
    _fails(["plot", str(tr), "--sequence", str(seq), "--out", str(tmp_path / "no" / "f.png")],
           capsys, "directory", "does not exist")
    res = load_trajectories(tr)
    late = tmp_path / "late.npz"
    save_trajectories(late, TrackResult(res.positions, res.alive, res.times + 0.5))
    _fails(["plot", str(late), "--sequence", str(seq), "--out", png], capsys,
           f"{late}: the trajectories' times [0.5, 1.5] lie outside the times of the "
           f"sequence {seq} [0, 1]")
    assert _files(tmp_path) == ["late.npz"]


def test_api_checks(case2d, tmp_path):
    seq, tr = case2d
    res, ls = load_trajectories(tr), load_sequence(seq)
    assert plot.check_inputs(res, ls) == 3 and plot.check_inputs(res, ls, frame=-4) == 0
    with pytest.raises(InputError, match="backend must be one of auto, pyvista, matplotlib"):
        plot.plot_result(res, ls, tmp_path / "f.png", backend="vtk")
    with pytest.raises(InputError, match="fps must be positive"):
        plot.animate(res, ls, tmp_path / "a.gif", fps=0)
    sc = scenes.get("ellipse-rotate", grid=30, frames=3)
    with pytest.raises(InputError, match="an analytic level set needs a grid"):
        plot.check_inputs(res, AnalyticLevelSet(lambda x, t: x[:, 0], 2))
    # an analytic level set with a grid, and a field from the API
    r2 = Tracker(sc.levelset, sc.grid).track(sc.seeds(10), sc.times)
    assert plot.plot_result(r2, sc.levelset, tmp_path / "f.png", grid=sc.grid, frame=1,
                            field=Tracker(sc.levelset, sc.grid).field(0.5)) == "matplotlib"
    assert _files(tmp_path) == ["f.png"]
