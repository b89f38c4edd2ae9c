"""Meshes under known motions: the maps, the sequences, and Spot tracked against the truth."""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pytest

from isotrack import InputError, Tracker
from isotrack.io.mesh import Mesh, load_mesh, write_frames
from isotrack.scenes.motions import MOTIONS, mesh_scene, motion_map

SPOT = files("isotrack") / "data" / "spot_triangulated.obj"


def icosphere_mesh(level=2, r=0.3):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=level, radius=r)
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces), path="sphere")


# ------------------------------------------------------------------- maps
def test_rigid_maps_preserve_distances_and_others_do_what_they_say():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    c = np.array([0.1, -0.2, 0.3])
    D0 = np.linalg.norm(X[:, None] - X[None], axis=2)
    for name in ("rotate", "translate"):
        x = motion_map(name, c, 2.0)(X, 0.8)
        np.testing.assert_allclose(np.linalg.norm(x[:, None] - x[None], axis=2), D0,
                                   atol=1e-12)
    rot = motion_map("rotate", c, 2.0)
    ax = np.array([1.0, 2.0, 3.0]) / np.sqrt(14)
    y = rot(c + ax[None], 1.0)  # the axis stays put; a normal vector turns by 1 radian
    np.testing.assert_allclose(y, c + ax[None], atol=1e-14)
    n = np.cross(ax, [1.0, 0, 0])
    z = rot(c + n[None], 1.0)[0] - c
    assert np.arccos(z @ n / (n @ n)) == pytest.approx(1.0, abs=1e-12)
    dil = motion_map("dilate", c, 2.0)(X, 1.0)
    np.testing.assert_allclose(dil - c, 1.4 * (X - c), atol=1e-14)
    sq = motion_map("squash", c, 2.0)
    J = np.stack([sq(c + e[None], 0.7)[0] - c for e in np.eye(3)])
    assert np.linalg.det(J) == pytest.approx(1.0, abs=1e-12)  # volume preserving
    for name in MOTIONS:  # every motion starts at the identity
        np.testing.assert_allclose(motion_map(name, c, 2.0)(X, 0.0), X, atol=1e-14)


def test_bend_keeps_lengths_along_the_axis_and_turns_the_ends():
    c = np.zeros(3)
    bend = motion_map("bend", c, 2.0, axis=2)
    u = np.linspace(-1, 1, 2001)
    line = np.stack([0 * u, 0 * u, u], axis=1)
    y = bend(line, 1.0)
    length = np.linalg.norm(np.diff(y, axis=0), axis=1).sum()
    assert length == pytest.approx(2.0, rel=1e-6)  # the axis is bent, not stretched
    t0, t1 = y[1] - y[0], y[-1] - y[-2]
    angle = np.arccos(t0 @ t1 / np.linalg.norm(t0) / np.linalg.norm(t1))
    assert angle == pytest.approx(1.0, abs=1e-3)  # t radians in total
    small = bend(line, 1e-9)
    np.testing.assert_allclose(small, line, atol=1e-8)  # continuous at t = 0


# --------------------------------------------------------------- sequences
@pytest.mark.parametrize("motion", MOTIONS)
def test_sequence_vanishes_at_the_moved_vertices(motion):
    m = icosphere_mesh(level=2)
    sc = mesh_scene(m, motion, grid=24, frames=3)
    assert sc.levelset.n_frames == 3 and sc.grid.shape == (24, 24, 24)
    centre = (m.bounds[0] + m.bounds[1]) / 2  # a cube twice the mesh's longest side
    np.testing.assert_allclose(sc.grid.lower, centre - m.extent, atol=1e-12)
    np.testing.assert_allclose(sc.grid.upper, centre + m.extent, atol=1e-12)
    for t in sc.times:
        V = sc.vertices(t)
        assert sc.grid.contains(V).all()
        F = sc.levelset.values(V, t)  # multilinear interpolation of the SDF at the vertices
        assert np.abs(F).max() < 0.5 * sc.grid.spacing.max()
    np.testing.assert_allclose(sc.truth(m.welded_vertices, 1.0), sc.vertices(1.0))
    assert sc.rigid == (motion in ("rotate", "translate"))


def test_mesh_scene_errors():
    m = icosphere_mesh(level=1)
    with pytest.raises(InputError, match="motion must be one of"):
        mesh_scene(m, "wobble")
    with pytest.raises(InputError, match="not closed"):
        mesh_scene(Mesh(m.vertices, m.faces[1:], path="holey.obj"), grid=16, frames=2)
    with pytest.raises(InputError, match="frames must be at least 2"):
        mesh_scene(m, frames=1)


# ------------------------------------------------------- the key experiment
def spot_rotation_error(grid, frames):
    """Spot, longest side half the unit box, rotated by 1 radian: mean end error / size."""
    m = load_mesh(SPOT).normalized(size=0.5, centre=0.5)
    sc = mesh_scene(m, "rotate", grid=grid, frames=frames)
    np.testing.assert_allclose(sc.grid.lower, 0, atol=1e-12)
    np.testing.assert_allclose(sc.grid.upper, 1, atol=1e-12)
    assert sc.levelset._dt is None and sc.levelset._grad is None  # finite differences
    res = Tracker(sc.levelset, eps=3 / 64).track(m.welded_vertices, faces=m.welded_faces)
    exact = sc.truth(res.positions[0], sc.times[-1])
    err = np.linalg.norm(res.positions[-1] - exact, axis=1) / sc.size
    return m, sc, res, err


def test_spot_rotation_80_cubed_tracks_within_2_5_percent(tmp_path):
    m, sc, res, err = spot_rotation_error(80, 21)
    assert res.alive[-1].all()
    assert err.mean() < 0.025, f"mean error {err.mean():.4f} of the size"  # measured 0.0105
    assert np.median(err) < 0.015
    # the moving mesh, written and read back: same faces and texture coordinates
    write_frames(tmp_path / "frames", m, res.positions[[0, -1]], res.times[[0, -1]])
    last = load_mesh(tmp_path / "frames" / "frame_0001.ply")
    src, uv, faces = m.split
    np.testing.assert_array_equal(last.faces, faces)
    np.testing.assert_array_equal(last.uv, uv)
    np.testing.assert_array_equal(last.vertices, res.positions[-1][m.weld_index[src]])


@pytest.mark.slow
def test_spot_rotation_error_falls_with_refinement():
    """Spot's signed distance (values only), 41 frames: the error falls with the grid,
    with fourth-order gradients on every grid (the surface moves 0.16-0.235 cells a frame,
    below ``KINKED_MOTION``). Measured mean final error / size: 7.6e-4, 5.1e-4, 3.7e-4
    (second order: 1.43e-3, 7.7e-4, 5.3e-4)."""
    runs = {n: spot_rotation_error(n, 41) for n in (64, 80, 96)}
    errs = {n: r[3].mean() for n, r in runs.items()}
    print({n: round(float(e), 6) for n, e in errs.items()})
    assert errs[64] > errs[80] > errs[96], errs
    assert all(r[2].stats["gradient_order"] == 4 for r in runs.values())
    assert errs[80] < 0.025, errs
