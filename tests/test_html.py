"""The browser page: self-contained, and in headless Chromium it renders and changes as it plays."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from importlib.resources import files

import numpy as np
import pytest

from isotrack import InputError
from isotrack.core.tracker import TrackResult
from isotrack.io.mesh import load_mesh
from isotrack.viz.html import page_data, write_html

DATA = files("isotrack") / "data"
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _browser():
    exe = os.environ.get("ISOTRACK_BROWSER") or next(
        (shutil.which(b) for b in BROWSERS if shutil.which(b)), None)
    if exe is None:
        pytest.skip("no Chromium found (apt-get install chromium, or set ISOTRACK_BROWSER): "
                    "the page is not rendered")
    return exe


def _screenshot(exe, page, png, tmp_path, *, fragment="", budget_ms=4000):
    """A 640 x 480 screenshot of ``page`` in headless Chromium, read back as (H, W, 3) uint8."""
    import matplotlib.image as mpimg

    profile = tmp_path / f"profile-{png.stem}"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
           "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--hide-scrollbars",
           f"--user-data-dir={profile}", "--window-size=640,480",
           f"--virtual-time-budget={budget_ms}", f"--screenshot={png}",
           page.resolve().as_uri() + fragment]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                       stdin=subprocess.DEVNULL)
    if not png.is_file():
        pytest.fail(f"Chromium wrote no screenshot (exit {r.returncode}): {r.stderr[-800:]}")
    img = mpimg.imread(png)[..., :3]
    return (img * 255).round().astype(np.uint8) if img.dtype != np.uint8 else img


def _spin(points, T, turn=0.25):
    """An exact rigid motion: a turn about the y axis through the centroid."""
    c = points.mean(axis=0)
    out = []
    for k in range(T):
        a = turn * k
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        out.append((points - c) @ R.T + c)
    return np.stack(out)


def _spot_result(T=8):
    m = load_mesh(DATA / "spot_triangulated.obj")
    pos = _spin(m.welded_vertices, T)
    return TrackResult(pos, np.ones(pos.shape[:2], bool), np.linspace(0, 1, T),
                       faces=m.welded_faces, uv=m.uv, face_uv=m.face_uv,
                       texture=str(DATA / "spot_texture.png"))


def _scene_region(img):
    """The picture without the title, legend and control bar (the WebGL canvas only)."""
    h, w = img.shape[:2]
    return img[int(0.2 * h): int(0.85 * h), : int(0.7 * w)]


def _coloured_fraction(img):
    return float((np.abs(img.astype(int) - 255).max(axis=2) > 30).mean())


def test_page_is_one_offline_file_with_the_data_and_the_licence(tmp_path):
    res = _spot_result()
    page = write_html(res, tmp_path / "view.html", title="Spot <turning>")
    text = page.read_text()
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=|<img[^>]+src=\"?http", text)
    assert "The MIT License" in text and "three.js authors" in text
    assert "Spot &lt;turning&gt;" in text
    d = page_data(res)
    assert d["mesh"]["textured"] and d["up"] == "y" and d["T"] == 8
    # corners split at UV seams: every (vertex, uv) pair once, as many faces as the mesh
    assert d["mesh"]["n_faces"] == 5856 and d["mesh"]["n_vertices"] >= 3225
    import base64

    pos = np.frombuffer(base64.b64decode(d["positions"]), "<f4").reshape(8, -1, 3)
    np.testing.assert_allclose(pos, res.positions, atol=1e-6)
    assert d["mesh"]["texture"].startswith("data:image/png;base64,")


def test_page_errors_name_the_input(tmp_path):
    res = _spot_result(T=2)
    with pytest.raises(InputError, match=r"view\.png: the page must be an \.html file"):
        write_html(res, tmp_path / "view.png")
    with pytest.raises(InputError, match="does not exist"):
        write_html(res, tmp_path / "no" / "view.html")
    bad = tmp_path / "t.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(InputError, match=r"t\.png: a texture must be a PNG or JPEG"):
        write_html(res, tmp_path / "view.html", texture=bad)
    with pytest.raises(InputError, match="up must be"):
        write_html(res, tmp_path / "view.html", up="w")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.png"]


def test_textured_mesh_page_renders_and_changes_as_it_plays(tmp_path):
    exe = _browser()
    page = write_html(_spot_result(), tmp_path / "spot.html")
    first = _screenshot(exe, page, tmp_path / "first.png", tmp_path, fragment="#frame=0")
    last = _screenshot(exe, page, tmp_path / "last.png", tmp_path, fragment="#frame=-1")
    a, b = _scene_region(first), _scene_region(last)
    assert _coloured_fraction(a) > 0.03, "the first frame is blank"
    assert _coloured_fraction(b) > 0.03, "the last frame is blank"
    # the texture shows: black patches and the cow's white, not only shading of one colour
    grey = a.astype(int).mean(axis=2)[np.abs(a.astype(int) - 255).max(axis=2) > 30]
    assert (grey < 80).mean() > 0.02 and (grey > 180).mean() > 0.1
    assert np.abs(a.astype(int) - b).mean() > 2.0, "the page did not change between frames"
    # playing (no fragment) moves on from frame 0 by itself
    played = _screenshot(exe, page, tmp_path / "played.png", tmp_path, budget_ms=1500)
    assert np.abs(_scene_region(played).astype(int) - a).mean() > 1.0


def test_particle_page_with_level_set_lines_renders_and_changes(tmp_path):
    from isotrack import scenes
    from isotrack.core.tracker import Tracker

    exe = _browser()
    sc = scenes.get("ellipse-rotate", grid=40, frames=6)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(60), sc.times)
    page = write_html(res, tmp_path / "p.html", levelset=sc.levelset, grid=sc.grid)
    d = page_data(res, levelset=sc.levelset, grid=sc.grid)
    assert d["mesh"] is None and d["level_sets"]["kind"] == "lines"
    assert len(d["level_sets"]["counts"]) == 6 and min(d["level_sets"]["counts"]) > 20
    first = _screenshot(exe, page, tmp_path / "p0.png", tmp_path, fragment="#frame=0")
    last = _screenshot(exe, page, tmp_path / "p5.png", tmp_path, fragment="#frame=5")
    a, b = _scene_region(first), _scene_region(last)
    assert _coloured_fraction(a) > 0.005 and _coloured_fraction(b) > 0.005
    assert np.abs(a.astype(int) - b).mean() > 0.5


def test_3d_particle_page_carries_each_frames_surface(tmp_path):
    pytest.importorskip("pyvista", reason="the 3D level sets come from VTK's contour (pyvista)")
    from isotrack import scenes
    from isotrack.core.tracker import Tracker

    sc = scenes.get("ellipsoid-rotate", grid=20, frames=3)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(30), sc.times)
    d = page_data(res, levelset=sc.levelset, grid=sc.grid)
    L = d["level_sets"]
    assert L["kind"] == "surface" and len(L["n_faces"]) == 3 and min(L["n_faces"]) > 100
    assert d["up"] == "z" and d["mesh"] is None and d["n_trails"] == 30
    # too many triangles for one page: the surfaces are left out, the particles stay
    assert page_data(res, levelset=sc.levelset, grid=sc.grid,
                     max_surface_triangles=10)["level_sets"] is None
    text = write_html(res, tmp_path / "e.html", levelset=sc.levelset).read_text()
    assert "OrbitControls" in text and 'id="play"' in text and 'id="slider"' in text
