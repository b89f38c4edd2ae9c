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


def _seam_cube_obj(path):
    """A unit cube OBJ as exporters write it: 4 vertices and 4 UVs of its own per quad face."""
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = []
    for i, q in enumerate(quads):
        lines += ["v {} {} {}".format(*corners[v]) for v in q]
        lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
        lines.append("f " + " ".join(f"{4 * i + j}/{4 * i + j}" for j in range(1, 5)))
    path.write_text("\n".join(lines) + "\n")
    return path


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
    assert r["kind"] == "Mesh" and r["up_axis"] == "Z"
    # the mesh's Y-up coordinates are turned upright on the Z-up stage: (x, y, z) -> (x, -z, y)
    p = pos[2]
    world = np.c_[p, np.ones(len(p))] @ r["to_world"]  # row vectors, as USD
    np.testing.assert_allclose(world[:, :3], np.c_[p[:, 0], -p[:, 2], p[:, 1]], atol=1e-12)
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
    assert r["up_axis"] == "Z"
    np.testing.assert_array_equal(r["to_world"], np.eye(4))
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
    with pytest.raises(InputError, match="up_axis must be"):
        write_usd(tmp_path / "p.usd", pos, np.arange(2.0), up_axis="X")
    assert list(tmp_path.iterdir()) == []


# -------------------------------------------------------------------- CLI
def test_cli_track_mesh_format_usd_then_plot_page_and_textured_picture(tmp_path, capsys):
    """A user's textured mesh, end to end: make-scene, track --mesh-format usd, plot."""
    import shutil

    from isotrack.cli import main

    mesh = _seam_cube_obj(tmp_path / "cube.obj")
    shutil.copy(DATA / "spot_texture.png", tmp_path / "cube.png")  # found by its stem
    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "--mesh", str(mesh), "--motion", "translate", "--grid", "24",
                 "--frames", "4", "--out", str(seq)]) == 0
    out = tmp_path / "tracks.npz"
    capsys.readouterr()
    assert main(["track", str(seq), "--seeds", str(mesh), "--out", str(out),
                 "--mesh-out", str(tmp_path / "usd"), "--mesh-format", "usd"]) == 0
    said = capsys.readouterr().out
    assert "frames.usd" in said and "cube.png" in said
    res = np.load(out)
    assert res["texture"].item() == str((tmp_path / "cube.png").resolve())
    r = read_usd(tmp_path / "usd" / "frames.usd")
    np.testing.assert_allclose(r["positions"], res["positions"], atol=1e-6)
    np.testing.assert_array_equal(r["faces"], res["faces"])
    m = load_mesh(mesh)
    np.testing.assert_allclose(r["uv"][r["face_uv"]], m.uv[m.face_uv])
    assert r["texture"] == "./cube.png" and (tmp_path / "usd" / "cube.png").is_file()
    # the page and the Fig. 8 picture find the texture through the trajectories
    assert main(["plot", str(out), "--sequence", str(seq), "--out",
                 str(tmp_path / "view.html")]) == 0
    assert "three.js page, textured" in capsys.readouterr().out
    assert "data:image/png;base64," in (tmp_path / "view.html").read_text()
    assert main(["plot", str(out), "--sequence", str(seq), "--out", str(tmp_path / "f.png"),
                 "--texture", str(DATA / "spot_texture.png"), "--quiet"]) == 0
    assert (tmp_path / "f.png").is_file()


def test_cli_usd_points_and_errors(tmp_path, capsys):
    from isotrack.cli import main

    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "ellipse-rotate", "--grid", "40", "--frames", "3", "--out",
                 str(seq)]) == 0
    out = tmp_path / "t.npz"
    assert main(["track", str(seq), "--seeds", "12", "--out", str(out), "--mesh-out",
                 str(tmp_path / "pts"), "--mesh-format", "usd", "--quiet"]) == 0
    r = read_usd(tmp_path / "pts" / "frames.usd")
    assert r["kind"] == "Points"
    np.testing.assert_allclose(r["positions"][..., :2], np.load(out)["positions"], atol=1e-6)
    capsys.readouterr()
    # a texture for tracks that are not a mesh; a missing texture file
    assert main(["plot", str(out), "--sequence", str(seq), "--out", str(tmp_path / "v.html"),
                 "--texture", str(DATA / "spot_texture.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "a texture needs tracks of a mesh" in err and "\n" not in err
    assert main(["plot", str(out), "--sequence", str(seq), "--out", str(tmp_path / "v.html"),
                 "--texture", str(tmp_path / "none.png")]) == 2
    assert "none.png: no such texture file" in capsys.readouterr().err
    assert not (tmp_path / "v.html").exists()
    # the particles' page, with the level sets drawn
    assert main(["plot", str(out), "--sequence", str(seq), "--out", str(tmp_path / "v.html"),
                 "--quiet"]) == 0
    assert '"kind":"lines"' in (tmp_path / "v.html").read_text()


def test_stage_passes_usd_cores_validators(tmp_path):
    try:
        from pxr import Usd, UsdValidation
    except ImportError:
        pytest.skip("this usd-core has no UsdValidation (added in OpenUSD 24.11)")
    m = load_mesh(DATA / "spot_triangulated.obj")
    write_frames(tmp_path / "f", m, _spin(m.welded_vertices, 3), np.arange(3.0), fmt="usd",
                 texture=DATA / "spot_texture.png")
    ctx = UsdValidation.ValidationContext(
        UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    errors = ctx.Validate(Usd.Stage.Open(str(tmp_path / "f" / "frames.usd")))
    assert [e.GetMessage() for e in errors] == []
