"""Known motions stored with a sequence and reported by `track` (affine maps per frame)."""

from __future__ import annotations

import numpy as np
import pytest

from isotrack import InputError, scenes
from isotrack.cli import main
from isotrack.io import convert, load_sequence, load_trajectories
from isotrack.io.mesh import Mesh, save_obj
from isotrack.scenes.exact import affine_motion, apply_affine
from isotrack.scenes.motions import MOTIONS, mesh_scene


def octahedron_sphere(r=0.3, level=2):
    """A closed sphere mesh (subdivided octahedron), vertices on the sphere of radius r."""
    V = [np.array(v, float) for v in
         ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]
    F = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    for _ in range(level):
        mid, out = {}, []

        def m(a, b, mid=mid):
            key = (min(a, b), max(a, b))
            if key not in mid:
                V.append((V[a] + V[b]) / 2)
                mid[key] = len(V) - 1
            return mid[key]

        for a, b, c in F:
            ab, bc, ca = m(a, b), m(b, c), m(c, a)
            out += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        F = out
    V = np.array(V)
    V = r * V / np.linalg.norm(V, axis=1, keepdims=True)
    return Mesh(V, np.array(F), path="sphere")


def test_affine_scenes_are_their_maps_and_others_are_not():
    for name in ("ellipse-rotate-translate", "ellipse-shear", "ellipsoid-screw",
                 "ellipsoid-dilate", "square-rotate"):
        sc = scenes.get(name, grid=20, frames=4)
        m = affine_motion(sc)
        assert m is not None and m.shape == (4, sc.dim, sc.dim + 1), name
        x0 = np.random.default_rng(1).normal(size=(9, sc.dim)) * 0.1 + 0.5
        exact = apply_affine(m, x0)
        for k, t in enumerate(sc.times):  # any points, not only the probes
            np.testing.assert_allclose(exact[k], sc.truth(x0, t), atol=1e-13)
    assert affine_motion(scenes.get("bar", grid=12, frames=3)) is None  # piecewise rigid


def test_mesh_motions_affine_except_bend():
    mesh = octahedron_sphere(level=1)
    for motion in MOTIONS:
        sc = mesh_scene(mesh, motion, grid=10, frames=3)
        m = affine_motion(sc)
        if motion == "bend":
            assert m is None
            continue
        assert m is not None, motion
        X = mesh.welded_vertices
        np.testing.assert_allclose(apply_affine(m, X)[-1], sc.vertices(1.0), atol=1e-13)


def test_track_reports_the_error_against_the_exact_motion(tmp_path, capsys):
    seq, tr = tmp_path / "s.npz", tmp_path / "t.npz"
    assert main(["make-scene", "ellipse-rotate-translate", "--grid", "80", "--frames", "6",
                 "--exact-derivatives", "--out", str(seq)]) == 0
    assert "with its exact motion" in capsys.readouterr().out
    assert load_sequence(seq).exact_motion.shape == (6, 2, 3)
    assert main(["track", str(seq), "--seeds", "20", "--out", str(tr)]) == 0
    out = capsys.readouterr().out
    line = next(s for s in out.splitlines() if s.startswith("error against the exact motion"))
    assert "mean " in line and ", max " in line and "of the size" in line
    res = load_trajectories(tr)
    sc = scenes.get("ellipse-rotate-translate", grid=80, frames=6)
    truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
    np.testing.assert_allclose(res.exact_positions, truth, atol=1e-12)
    size = np.linalg.norm(np.ptp(res.positions[0], axis=0))
    err = np.linalg.norm(res.positions - truth, axis=2)
    mean = float(line.split("mean ")[1].split(",")[0])
    assert mean == pytest.approx(err.mean() / size, rel=1e-2)
    assert err.max() / size < 1e-2  # a rigid motion, exact derivatives: tracked closely


def test_mesh_sequence_stores_its_motion_and_track_compares(tmp_path, capsys):
    obj, seq, tr = tmp_path / "sphere.obj", tmp_path / "m.npz", tmp_path / "t.npz"
    mesh = octahedron_sphere()
    save_obj(obj, mesh.vertices, mesh.faces)
    assert main(["make-scene", "--mesh", str(obj), "--motion", "dilate", "--grid", "24",
                 "--frames", "4", "--out", str(seq)]) == 0
    assert "with its exact motion" in capsys.readouterr().out
    assert main(["track", str(seq), "--seeds", str(obj), "--out", str(tr)]) == 0
    assert "error against the exact motion: mean " in capsys.readouterr().out
    res = load_trajectories(tr)
    phi = mesh_scene(mesh, "dilate", grid=8, frames=4)._phi
    for k, t in enumerate(res.times):
        np.testing.assert_allclose(res.exact_positions[k], phi(res.positions[0], t),
                                   atol=1e-12)
    # bend is not affine: the exact positions of the mesh's vertices are stored instead
    assert main(["make-scene", "--mesh", str(obj), "--motion", "bend", "--grid", "16",
                 "--frames", "3", "--out", str(seq)]) == 0
    assert "with the exact positions of its vertices (the motion is not affine)" in \
        capsys.readouterr().out
    ls = load_sequence(seq)
    assert ls.exact_motion is None and ls.exact_points[1].shape == (3, len(mesh.vertices), 3)
    assert main(["track", str(seq), "--seeds", str(obj), "--out", str(tr)]) == 0
    assert "error against the exact motion: mean " in capsys.readouterr().out
    bend = mesh_scene(mesh, "bend", grid=8, frames=3)
    exact = load_trajectories(tr).exact_positions
    np.testing.assert_allclose(exact[-1], bend.vertices(1.0), atol=1e-12)
    # other seeds: nothing to compare with, and the user is told why
    assert main(["track", str(seq), "--seeds", "10", "--out", str(tr)]) == 0
    n = len(mesh.welded_vertices)
    assert f"knows the exact motion of {n} points, its mesh's vertices, only" in \
        capsys.readouterr().out
    assert load_trajectories(tr).exact_positions is None


def test_motion_survives_zarr_and_bad_motion_is_one_line(tmp_path):
    pytest.importorskip("zarr")
    sc = scenes.get("ellipse-rotate", grid=20, frames=3)
    ls = sc.levelset.sample(sc.grid, sc.times)
    ls.exact_motion = affine_motion(sc)
    pts = sc.seeds(5)
    ls.exact_points = (pts, np.stack([sc.truth(pts, t) for t in sc.times]))
    ls.save(tmp_path / "a.npz")
    convert(tmp_path / "a.npz", tmp_path / "a.zarr")
    back = load_sequence(tmp_path / "a.zarr")
    np.testing.assert_array_equal(back.exact_motion, ls.exact_motion)
    np.testing.assert_array_equal(back.exact_points[1], ls.exact_points[1])
    arrays = dict(np.load(tmp_path / "a.npz"))
    arrays["motion_affine"] = np.zeros((2, 2, 3))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match=r"bad\.npz: array 'motion_affine' must have shape "
                                         r"\(3, 2, 3\)"):
        load_sequence(tmp_path / "bad.npz")
    arrays = dict(np.load(tmp_path / "a.npz"))
    del arrays["motion_positions"]
    np.savez(tmp_path / "half.npz", **arrays)
    with pytest.raises(InputError, match=r"half\.npz: arrays 'motion_points' and "
                                         r"'motion_positions' come together"):
        load_sequence(tmp_path / "half.npz")


def test_demo_stores_the_exact_positions(tmp_path, capsys):
    assert main(["demo", "ellipse-rotate", "--grid", "60", "--frames", "5", "--particles", "8",
                 "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    res = load_trajectories(tmp_path / "tracks.npz")
    sc = scenes.get("ellipse-rotate", grid=60, frames=5)
    truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
    np.testing.assert_allclose(res.exact_positions, truth, atol=1e-14)
