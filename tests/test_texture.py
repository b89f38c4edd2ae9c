"""The texture follows: found beside the mesh, kept in the trajectories, drawn as Fig. 8."""

from __future__ import annotations

import shutil
from importlib.resources import files

import matplotlib.image as mpimg
import numpy as np
import pytest

from isotrack import InputError
from isotrack.core.tracker import TrackResult
from isotrack.io.mesh import find_texture, load_mesh
from isotrack.io.npz import load_trajectories, save_trajectories
from isotrack.viz import render3d
from isotrack.viz.plot import plot_result, plot_textured, texture_of

DATA = files("isotrack") / "data"
TRAIL = np.array([0.9, 0.1, 0.45])


def _spot(T=4, *, texture=True):
    m = load_mesh(DATA / "spot_triangulated.obj")
    W = m.welded_vertices
    c = W.mean(axis=0)
    pos = []
    for k in range(T):  # an exact rigid motion: a turn about y and a shift in x
        a = 0.3 * k
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        pos.append((W - c) @ R.T + c + [0.1 * k, 0, 0])
    alive = np.ones((T, len(W)), bool)
    return TrackResult(np.stack(pos), alive, np.linspace(0, 1, T), faces=m.welded_faces,
                       uv=m.uv, face_uv=m.face_uv,
                       texture=str(DATA / "spot_texture.png") if texture else None)


def test_find_texture_mtl_same_stem_and_prefix(tmp_path):
    assert find_texture(DATA / "spot_triangulated.obj").name == "spot_texture.png"
    obj = tmp_path / "cow.obj"
    obj.write_text("mtllib cow.mtl\nv 0 0 0\n")
    assert find_texture(obj) is None
    shutil.copy(DATA / "spot_texture.png", tmp_path / "cow.png")
    assert find_texture(obj).name == "cow.png"
    shutil.copy(DATA / "spot_texture.png", tmp_path / "hide.png")
    (tmp_path / "cow.mtl").write_text("newmtl a\nmap_Kd -s 1 1 1 hide.png\n")
    assert find_texture(obj).name == "hide.png"  # the material library wins


def test_trajectories_keep_uvs_and_texture(tmp_path):
    res = _spot(T=2)
    save_trajectories(tmp_path / "t.npz", res)
    back = load_trajectories(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.uv, res.uv)
    np.testing.assert_array_equal(back.face_uv, res.face_uv)
    np.testing.assert_array_equal(back.faces, res.faces)
    assert back.texture == res.texture
    arrays = dict(np.load(tmp_path / "t.npz"))
    arrays["face_uv"] = arrays["face_uv"] + 10_000
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match=r"bad\.npz: arrays 'uv' and 'face_uv' do not match"):
        load_trajectories(tmp_path / "bad.npz")


def test_texture_of_checks_its_inputs(tmp_path):
    res = _spot(T=2)
    assert texture_of(res).name == "spot_texture.png"
    assert texture_of(_spot(T=2, texture=False)) is None
    with pytest.raises(InputError, match="nope.png: no such texture file"):
        texture_of(res, tmp_path / "nope.png")
    plain = TrackResult(res.positions, res.alive, res.times)
    with pytest.raises(InputError, match="a texture needs tracks of a mesh with texture"):
        texture_of(plain, DATA / "spot_texture.png")


def _near(img, rgb, tol=0.12):
    return (np.abs(img[..., :3] - rgb).max(axis=2) < tol).mean()


@pytest.mark.parametrize("backend", ["matplotlib", "pyvista"])
def test_textured_picture_shows_the_texture_and_the_trails(backend, tmp_path):
    if backend == "pyvista" and not render3d.can_render():
        pytest.skip(render3d.why_not())
    res = _spot()
    used = plot_textured(res, tmp_path / "f.png", texture=res.texture, backend=backend,
                         max_paths=40)
    assert used == backend
    img = mpimg.imread(tmp_path / "f.png")[..., :3]
    h, w = img.shape[:2]
    left, right = img[int(0.1 * h):, : w // 2], img[int(0.1 * h):, w // 2:]
    for half in (left, right):  # the cow's black patches, on white-ish skin
        assert _near(half, np.zeros(3), 0.3) > 0.005
    assert _near(left, TRAIL) < 1e-4  # no trails at t = 0
    assert _near(right, TRAIL, 0.2) > 1e-3  # trails on the last frame, seen


def test_plot_result_picks_the_textured_picture(tmp_path):
    from isotrack import SampledLevelSet
    from isotrack.core.grid import Grid

    res = _spot(T=2)
    lo, hi = res.positions.reshape(-1, 3).min(0) - 0.1, res.positions.reshape(-1, 3).max(0) + 0.1
    g = Grid(shape=(8, 8, 8), lower=tuple(lo), upper=tuple(hi))
    X = np.stack(g.meshgrid(), axis=-1)
    vals = np.stack([np.linalg.norm(X - (lo + hi) / 2, axis=-1) - 0.3] * 2)
    ls = SampledLevelSet(vals, res.times, g)
    used = plot_result(res, ls, tmp_path / "a.png", backend="matplotlib")
    img = mpimg.imread(tmp_path / "a.png")[..., :3]
    assert used == "matplotlib" and _near(img, TRAIL, 0.2) > 1e-3
    # without the image: the usual picture (no trail colour)
    plot_result(_spot(T=2, texture=False), ls, tmp_path / "b.png", backend="matplotlib")
    assert _near(mpimg.imread(tmp_path / "b.png")[..., :3], TRAIL, 0.05) < 1e-4
