"""Meshes in and out: reading, welding, closedness, PLY/OBJ/XDMF output, CLI with mesh seeds."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from importlib.resources import files

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from isotrack import InputError
from isotrack.cli import main
from isotrack.io.mesh import Mesh, load_mesh, save_obj, save_ply, weld, write_frames

SPOT = files("isotrack") / "data" / "spot_triangulated.obj"

CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
CUBE_QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
CUBE_F = np.array([t for a, b, c, d in CUBE_QUADS for t in ((a, b, c), (a, c, d))])


def seam_cube_obj(path, quads=CUBE_QUADS):
    """A cube OBJ as exporters write it: 4 vertices of its own per face, quads, UVs."""
    lines, k = [], 0
    for q in quads:
        for v in q:
            lines.append("v {} {} {}".format(*CUBE_V[v]))
        lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
        lines.append(f"f {k + 1}/{k + 1} {k + 2}/{k + 2} {k + 3}/{k + 3} {k + 4}/{k + 4}")
        k += 4
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------ reading
def test_spot_loads_with_its_seams_and_is_closed():
    m = load_mesh(SPOT)
    assert m.vertices.shape == (2930, 3) and m.faces.shape == (5856, 3)
    assert m.uv.shape == (3225, 2) and m.face_uv.shape == (5856, 3)
    assert m.welded_vertices.shape == (2930, 3)  # its positions are not repeated
    m.check_closed()
    src, uv, faces = m.split  # one output vertex per (position, uv) corner
    assert len(src) == 3225 and faces.shape == (5856, 3)
    np.testing.assert_array_equal(m.vertices[src][faces], m.vertices[m.faces])
    np.testing.assert_array_equal(uv[faces], m.uv[m.face_uv])
    assert m.extent == pytest.approx(1.717909, abs=1e-6)  # its longest side (z)


def test_weld_keeps_first_occurrence_order():
    V = np.array([[2.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0], [1, 0, 0]])
    w, idx = weld(V)
    np.testing.assert_array_equal(w, [[2, 0, 0], [1, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(idx, [0, 1, 0, 2, 1])


def test_seam_obj_welds_to_a_closed_cube(tmp_path):
    m = load_mesh(seam_cube_obj(tmp_path / "cube.obj"))
    assert m.vertices.shape == (24, 3) and m.faces.shape == (12, 3)  # quads split in two
    assert m.welded_vertices.shape == (8, 3)
    m.check_closed()
    assert m.uv.shape == (24, 2)


@pytest.mark.parametrize("suffix", [".off", ".stl", ".ply"])
def test_other_formats_through_trimesh(tmp_path, suffix):
    import trimesh

    path = tmp_path / f"cube{suffix}"
    trimesh.Trimesh(CUBE_V, CUBE_F, process=False).export(path)
    m = load_mesh(path)
    assert len(m.faces) == 12
    assert m.welded_vertices.shape == (8, 3)  # STL repeats every corner; welded back
    m.check_closed()


def test_closedness_errors_name_the_problem(tmp_path):
    with pytest.raises(InputError, match=r"not closed: 3 boundary edge"):
        Mesh(CUBE_V, CUBE_F[1:], path="open.obj").check_closed()
    flipped = CUBE_F.copy()
    flipped[0] = flipped[0, ::-1]
    with pytest.raises(InputError, match="not consistently oriented"):
        Mesh(CUBE_V, flipped, path="f.obj").check_closed()
    with pytest.raises(InputError, match="not manifold"):
        Mesh(CUBE_V, np.vstack([CUBE_F, CUBE_F[:2], CUBE_F[:2, ::-1]]), path="n.obj"
             ).check_closed()
    bad = CUBE_F.copy()
    bad[3] = [0, 0, 1]
    with pytest.raises(InputError, match="repeated vertex"):
        Mesh(CUBE_V, bad, path="d.obj").check_closed()


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "x.txt").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="not a mesh file"):
        load_mesh(tmp_path / "x.txt")
    (tmp_path / "a.obj").write_text("v 0 0 zero\nf 1 1 1\n")
    with pytest.raises(InputError, match=r"a.obj: malformed OBJ file, line 1"):
        load_mesh(tmp_path / "a.obj")
    (tmp_path / "b.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(InputError, match="refers to vertex 9 but the file has 3"):
        load_mesh(tmp_path / "b.obj")
    (tmp_path / "c.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(InputError, match="holds no triangles"):
        load_mesh(tmp_path / "c.obj")
    (tmp_path / "d.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="NaN or Inf"):
        load_mesh(tmp_path / "d.obj")
    (tmp_path / "e.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(InputError, match=r"e.ply: cannot read mesh"):
        load_mesh(tmp_path / "e.ply")


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.one_of(st.binary(max_size=300),
                      st.text(alphabet="vtf0123456789 ./-\n", max_size=300).map(str.encode)),
       suffix=st.sampled_from([".obj", ".ply", ".off", ".stl"]))
def test_malformed_mesh_files_give_one_line_input_errors(tmp_path, data, suffix):
    path = tmp_path / f"m{suffix}"
    path.write_bytes(data)
    try:
        m = load_mesh(path)
    except InputError as e:
        assert "\n" not in str(e) and str(path) in str(e)
    else:
        assert m.faces.ndim == 2 and len(m.faces) > 0


# ------------------------------------------------------------------ writing
def test_ply_and_obj_round_trip_positions_faces_and_uvs(tmp_path):
    import trimesh

    m = load_mesh(SPOT)
    src, uv, faces = m.split
    save_ply(tmp_path / "s.ply", m.vertices[src], faces, uv)
    r = trimesh.load(tmp_path / "s.ply", process=False)
    np.testing.assert_array_equal(r.vertices, m.vertices[src])
    np.testing.assert_array_equal(r.faces, faces)
    np.testing.assert_array_equal(r.visual.uv, uv)
    back = load_mesh(tmp_path / "s.ply")  # through our reader too
    np.testing.assert_array_equal(back.uv, uv)
    save_obj(tmp_path / "s.obj", m.vertices, m.faces, m.uv, m.face_uv)
    o = load_mesh(tmp_path / "s.obj")  # the file's own structure, exactly
    np.testing.assert_array_equal(o.vertices, m.vertices)
    np.testing.assert_array_equal(o.faces, m.faces)
    np.testing.assert_array_equal(o.face_uv, m.face_uv)
    np.testing.assert_array_equal(o.uv, m.uv)


def test_write_frames_ply_obj_and_xdmf(tmp_path):
    import meshio

    m = load_mesh(seam_cube_obj(tmp_path / "cube.obj"))
    W = len(m.welded_vertices)
    T = 3
    pos = np.stack([m.welded_vertices + [0.1 * k, 0, 0] for k in range(T)])
    out = write_frames(tmp_path / "frames", m, pos, np.array([0.0, 0.5, 1.0]),
                       alive=np.ones((T, W), bool))
    assert [p.name for p in out] == ["frame_0000.ply", "frame_0001.ply", "frame_0002.ply",
                                     "frame.xdmf", "frame.h5"]
    f2 = load_mesh(tmp_path / "frames" / "frame_0002.ply")
    src, uv, faces = m.split
    np.testing.assert_allclose(f2.vertices, m.vertices[src] + [0.2, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(f2.faces, faces)
    np.testing.assert_array_equal(f2.uv, uv)
    with meshio.xdmf.TimeSeriesReader(tmp_path / "frames" / "frame.xdmf") as r:
        points, cells = r.read_points_cells()
        assert r.num_steps == 3
        t, pdata, _ = r.read_data(2)
    assert t == 1.0 and set(pdata) == {"x0", "displacement", "uv", "alive"}
    np.testing.assert_allclose(points + pdata["displacement"], m.vertices[src] + [0.2, 0, 0])
    np.testing.assert_array_equal(cells[0].data, faces)
    np.testing.assert_array_equal(pdata["uv"], uv)


def test_xdmf_keeps_its_arrays_in_hdf5_and_inline_without_h5py(tmp_path, monkeypatch):
    import importlib.util

    import h5py

    m = load_mesh(seam_cube_obj(tmp_path / "cube.obj"))
    src, uv, faces = m.split
    pos = np.stack([m.welded_vertices + [0, 0.1 * k, 0] for k in range(2)])
    write_frames(tmp_path / "h", m, pos, np.arange(2.0), series=True)
    xml = (tmp_path / "h" / "frame.xdmf").read_text()
    items = [d for d in ET.fromstring(xml).iter("DataItem")]
    assert items and all(d.get("Format") == "HDF" for d in items)
    assert len(xml) < 6000  # pointers only: no numbers in the XML
    with h5py.File(tmp_path / "h" / "frame.h5") as h5:
        np.testing.assert_array_equal(h5["topology"][()], faces)
        np.testing.assert_array_equal(h5["geometry/1"][()], m.vertices[src] + [0, 0.1, 0])
        np.testing.assert_array_equal(h5["uv"][()], uv)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "h5py" else real(name, *a))
    write_frames(tmp_path / "x", m, pos, np.arange(2.0), series=True)
    assert not (tmp_path / "x" / "frame.h5").exists()
    grids = ET.parse(tmp_path / "x" / "frame.xdmf").getroot().iter("Grid")
    geo = [g.find("Geometry/DataItem").text for g in grids if g.get("GridType") == "Uniform"]
    np.testing.assert_allclose(np.loadtxt(geo[1].splitlines()), m.vertices[src] + [0, 0.1, 0])


def test_write_frames_obj_keeps_the_files_uv_indices(tmp_path):
    m = load_mesh(seam_cube_obj(tmp_path / "cube.obj"))
    pos = np.stack([m.welded_vertices + [0.1 * k, 0, 0] for k in range(3)])
    write_frames(tmp_path / "objs", m, pos, np.arange(3.0), fmt="obj", series=False)
    o = load_mesh(tmp_path / "objs" / "frame_0001.obj")
    np.testing.assert_array_equal(o.face_uv, m.face_uv)


def test_write_frames_writes_nothing_on_bad_input(tmp_path):
    m = load_mesh(seam_cube_obj(tmp_path / "cube.obj"))
    with pytest.raises(ValueError, match="positions must have shape"):
        write_frames(tmp_path / "frames", m, np.zeros((2, 5, 3)), np.arange(2.0))
    with pytest.raises(InputError, match="does not exist"):
        write_frames(tmp_path / "no" / "frames", m, np.zeros((2, 8, 3)), np.arange(2.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cube.obj"]


# -------------------------------------------------------------------- CLI
def test_cli_mesh_scene_track_and_mesh_out(tmp_path, capsys):
    """A user's own mesh, end to end: make-scene --mesh, track --seeds MESH --mesh-out."""
    mesh = seam_cube_obj(tmp_path / "cube.obj")
    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "--mesh", str(mesh), "--motion", "translate", "--grid", "24",
                 "--frames", "4", "--out", str(seq)]) == 0
    assert "track its vertices" in capsys.readouterr().out
    out = tmp_path / "tracks.npz"
    assert main(["track", str(seq), "--seeds", str(mesh), "--out", str(out),
                 "--mesh-out", str(tmp_path / "frames"), "--quiet"]) == 0
    res = np.load(out)
    assert res["positions"].shape == (4, 8, 3) and res["faces"].shape == (12, 3)
    # the cube (side 1, box [-0.5, 1.5]^3) translates by (0.25, 0.15, 0.1) in t in [0, 1]
    # (sharp corners at 12 cells per side: on average, not vertex by vertex)
    shift = (res["positions"][-1] - res["positions"][0]).mean(axis=0)
    np.testing.assert_allclose(shift, [0.25, 0.15, 0.1], atol=0.02)
    last = load_mesh(tmp_path / "frames" / "frame_0003.ply")
    m = load_mesh(mesh)
    src, uv, faces = m.split
    np.testing.assert_array_equal(last.faces, faces)
    np.testing.assert_array_equal(last.uv, uv)
    assert (tmp_path / "frames" / "frame.xdmf").is_file()
    assert not (tmp_path / "tracks.partial.npz").exists()


def test_cli_mesh_errors_exit_2_with_one_line_and_no_output(tmp_path, capsys):
    mesh = seam_cube_obj(tmp_path / "cube.obj")
    open_mesh = seam_cube_obj(tmp_path / "open.obj", quads=CUBE_QUADS[1:])
    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "--mesh", str(open_mesh), "--grid", "16", "--frames", "2",
                 "--out", str(seq)]) == 2
    err = capsys.readouterr().err.strip()
    assert "open.obj: the mesh is not closed" in err and "\n" not in err
    assert not seq.exists()
    assert main(["make-scene", "ellipsoid-rotate", "--mesh", str(mesh), "--out",
                 str(seq)]) == 2
    assert "exactly one of" in capsys.readouterr().err
    # seeds outside the grid: a unit-box sequence and the cube moved far away
    far = tmp_path / "far.obj"
    far.write_text(mesh.read_text().replace("v 1", "v 9"))
    assert main(["make-scene", "ellipsoid-rotate", "--grid", "16", "--frames", "2", "--out",
                 str(seq)]) == 0
    capsys.readouterr()
    out = tmp_path / "t.npz"
    assert main(["track", str(seq), "--seeds", str(far), "--out", str(out),
                 "--mesh-out", str(tmp_path / "fr")]) == 2
    err = capsys.readouterr().err.strip()
    assert "far.obj:" in err and "outside the grid" in err and "\n" not in err
    assert main(["track", str(seq), "--seeds", "10", "--out", str(out), "--mesh-out",
                 str(tmp_path / "fr")]) == 2
    assert "--mesh-out" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "fr").exists()
