"""USD out: one stage, time-sampled points, the mesh's faces and UVs, read back with usd-core."""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pytest

from isotrack import InputError
from isotrack.io.mesh import load_mesh, write_frames

pytest.importorskip("pxr", reason="usd-core is not installed (pip install 'isotrack[usd]')")

from isotrack.io.usd import read_usd, write_usd  # noqa: E402

DATA = files("isotrack") / "data"


def _spin(points, T):
    """Exact rigid motion: a turn by 0.3 rad per frame about z through the centroid."""
    c = points.mean(axis=0)
    out = []
    for k in range(T):
        a = 0.3 * k
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        out.append((points - c) @ R.T + c + [0, 0, 0.05 * k])
    return np.stack(out)


def test_spot_stage_has_one_sample_per_frame_the_faces_and_the_uvs(tmp_path):
    m = load_mesh(DATA / "spot_triangulated.obj")
    T = 5
    pos = _spin(m.welded_vertices, T)
    alive = np.ones((T, len(pos[0])), bool)
    alive[3:, 17] = False
    out = write_frames(tmp_path / "frames", m, pos, np.linspace(0, 2, T), alive=alive,
                       fmt="usd", texture=DATA / "spot_texture.png", fps=12)
    assert [p.name for p in out] == ["frames.usd", "spot_texture.png"]
    r = read_usd(tmp_path / "frames" / "frames.usd")
    assert r["kind"] == "Mesh"
    np.testing.assert_array_equal(r["time_codes"], np.arange(T))
    assert r["fps"] == 12
    np.testing.assert_allclose(r["times"], np.linspace(0, 2, T))
    scale = np.abs(pos).max()
    np.testing.assert_allclose(r["positions"], pos, rtol=0, atol=1e-6 * scale)  # float32
    np.testing.assert_array_equal(r["alive"], alive)
    assert r["faces"].shape == (5856, 3) == m.faces.shape
    np.testing.assert_array_equal(r["faces"], m.welded_faces)
    assert r["interpolation"] == "faceVarying"
    # the UV of every corner is the file's own (seams kept: 3225 UVs on 2930 points)
    np.testing.assert_allclose(r["uv"][r["face_uv"]], m.uv[m.face_uv], atol=1e-7)
    assert len(r["uv"]) == 3225
    assert r["texture"] == "./spot_texture.png"
    assert (tmp_path / "frames" / "spot_texture.png").read_bytes() == \
        (DATA / "spot_texture.png").read_bytes()


def test_points_stage_for_seeds_that_are_not_a_mesh_2d_in_the_plane(tmp_path):
    rng = np.random.default_rng(3)
    pos = rng.random((4, 30, 2))
    path = write_usd(tmp_path / "p.usda", pos, np.arange(4.0))
    r = read_usd(path)
    assert r["kind"] == "Points" and r["faces"] is None and r["uv"] is None
    np.testing.assert_allclose(r["positions"][..., :2], pos, atol=1e-7)
    np.testing.assert_array_equal(r["positions"][..., 2], 0.0)
    assert r["alive"].all()
    text = path.read_text()
    assert "startTimeCode = 0" in text and "endTimeCode = 3" in text and 'upAxis = "Z"' in text


def test_usd_errors_name_the_input(tmp_path):
    pos = np.zeros((2, 3, 3))
    with pytest.raises(InputError, match=r"p\.txt: a USD stage is a \.usd"):
        write_usd(tmp_path / "p.txt", pos, np.arange(2.0))
    with pytest.raises(InputError, match="no such texture"):
        write_usd(tmp_path / "p.usd", pos, np.arange(2.0), faces=[[0, 1, 2]],
                  uv=np.zeros((3, 2)), texture=tmp_path / "none.png")
    with pytest.raises(ValueError, match="faces must be"):
        write_usd(tmp_path / "p.usd", pos, np.arange(2.0), faces=[[0, 1, 3]])
    with pytest.raises(InputError, match="does not exist"):
        write_usd(tmp_path / "no" / "p.usd", pos, np.arange(2.0))
    assert list(tmp_path.iterdir()) == []
