"""Signed distances of closed meshes: exact kernels, certified candidate search, signs."""

from __future__ import annotations

import time
from importlib.resources import files

import numpy as np
import pytest

from isotrack import Grid, InputError
from isotrack.io.mesh import load_mesh
from isotrack.scenes.meshsdf import (
    MeshDistance,
    _face_constants,
    _sqdist_pairs,
    closest_point_on_triangles,
    sdf_grid,
    sdf_reference,
    signed_distance,
    winding_number,
)

SPOT = files("isotrack") / "data" / "spot_triangulated.obj"


def cube_mesh(half=0.25, centre=0.5):
    """The 12-triangle cube [c - half, c + half]^3, outward oriented."""
    V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    V = centre + half * (2 * V - 1)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return V, F


def box_sdf(x, half=0.25, centre=0.5):
    """Exact signed distance of an axis-aligned cube."""
    q = np.abs(x - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0)


def icosphere(level=2, r=0.3, c=0.5):
    t = (1 + 5**0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    for _ in range(level):  # each level splits every triangle into 4
        e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = len(V) + inv.reshape(3, -1).T
        V = np.vstack([V, (V[uniq[:, 0]] + V[uniq[:, 1]]) / 2])
        a, b, cc = F.T
        ab, bc, ca = mid.T
        F = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (b, bc, ab), (cc, ca, bc),
                                                      (ab, bc, ca))])
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    return c + r * V, F


# ------------------------------------------------------------------ kernels
def test_closest_point_beats_dense_samples_of_the_triangle():
    rng = np.random.default_rng(0)
    n = 400
    a, b, c = (rng.normal(size=(n, 3)) for _ in range(3))
    p = 2 * rng.normal(size=(n, 3))
    q, feat = closest_point_on_triangles(p, a, b, c)
    d = np.linalg.norm(p - q, axis=1)
    m = 60  # a barycentric lattice of samples on each triangle
    i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
    keep = i + j <= m
    w = np.stack([i[keep], j[keep], m - i[keep] - j[keep]], 1) / m
    samples = (w[None, :, 0, None] * a[:, None] + w[None, :, 1, None] * b[:, None]
               + w[None, :, 2, None] * c[:, None])
    ds = np.linalg.norm(samples - p[:, None], axis=2).min(axis=1)
    edge = np.max([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                   np.linalg.norm(a - c, axis=1)], axis=0)
    assert np.all(d <= ds + 1e-12)  # no sample is nearer than the closest point
    assert np.all(ds - d <= edge / m)  # and the samples come within the lattice spacing
    assert set(np.unique(feat)) == set(range(7))  # all seven regions were exercised


def test_fast_pair_kernel_agrees_with_the_exact_kernel():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(30, 3))
    F = rng.integers(0, 30, size=(50, 3))
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    p = rng.normal(size=(500, 3)) * 1.5
    pi = rng.integers(0, len(p), 4000)
    fi = rng.integers(0, len(F), 4000)
    tri = V[F]
    d2 = _sqdist_pairs(p, pi, fi, _face_constants(tri), chunk=1000)
    q, _ = closest_point_on_triangles(p[pi], tri[fi, 0], tri[fi, 1], tri[fi, 2])
    np.testing.assert_allclose(d2, ((p[pi] - q) ** 2).sum(1), rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------- known answers
def test_cube_sdf_is_exact_everywhere_on_a_grid():
    V, F = cube_mesh()
    g = Grid((21, 21, 21), (0, 0, 0), (1, 1, 1))
    S = sdf_grid(V, F, g, band=10.0)  # every vertex in the band
    np.testing.assert_allclose(S.ravel(), box_sdf(g.points()), atol=1e-12)


def test_inward_oriented_mesh_gives_the_same_sdf():
    V, F = cube_mesh()
    x = np.random.default_rng(2).uniform(0, 1, (300, 3))
    np.testing.assert_allclose(signed_distance(V, F[:, ::-1], x), box_sdf(x), atol=1e-12)


def test_sphere_sdf_within_the_chord_error():
    V, F = icosphere(level=3, r=0.3)
    g = Grid((33, 33, 33), (0, 0, 0), (1, 1, 1))
    S = sdf_grid(V, F, g)
    exact = np.linalg.norm(g.points() - 0.5, axis=1) - 0.3
    edge = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).max()
    sag = 0.3 - np.sqrt(0.3**2 - (edge / np.sqrt(3)) ** 2)  # inscribed vs circumscribed
    near = np.abs(exact) <= 6 * g.spacing[0]
    assert np.abs(S.ravel() - exact)[near].max() <= sag + 1e-12
    assert np.all(np.sign(S.ravel()) == np.sign(exact)[...])


def test_winding_number_is_one_inside_zero_outside():
    V, F = cube_mesh()
    w = winding_number(V, F, np.array([[0.5, 0.5, 0.5], [0.3, 0.6, 0.7], [0.0, 0.0, 0.0],
                                       [0.9, 0.5, 0.5]]))
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-12)


# ------------------------------------------------- fast path vs reference
@pytest.fixture(scope="module")
def spot():
    m = load_mesh(SPOT).normalized(size=0.5, centre=0.5)
    return m.welded_vertices, m.welded_faces


def test_spot_points_agree_with_brute_force(spot):
    V, F = spot
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(0, 1, (150, 3)),  # anywhere
                        V[rng.integers(0, len(V), 150)] + 0.02 * rng.normal(size=(150, 3))])
    np.testing.assert_allclose(signed_distance(V, F, x), sdf_reference(V, F, x),
                               rtol=0, atol=1e-12)


def test_spot_grid_exact_in_band_bounded_beyond_signs_exact(spot):
    V, F = spot
    g = Grid((40, 40, 40), (0, 0, 0), (1, 1, 1))
    md = MeshDistance(V, F)
    S = sdf_grid(V, F, g, setup=md).ravel()
    rng = np.random.default_rng(4)
    near = np.flatnonzero(np.abs(S) <= 8 * g.spacing[0])
    idx = np.union1d(rng.choice(g.n_vertices, 300, replace=False),
                     rng.choice(near, 400, replace=False))
    ref = sdf_reference(V, F, g.points(idx))
    h = g.spacing[0]
    band = np.abs(ref) <= 6 * h
    assert band.sum() > 250
    np.testing.assert_allclose(S[idx][band], ref[band], rtol=0, atol=1e-12)
    excess = np.abs(S[idx]) - np.abs(ref)
    assert excess.min() >= -1e-12  # beyond the band: upper bounds ...
    assert excess.max() <= md.radius + np.sqrt(3) * h  # ... within the stated bound
    assert np.array_equal(np.sign(S[idx]), np.sign(ref))  # signs exact everywhere


def test_compiled_and_numpy_candidate_searches_agree(spot):
    V, F = spot
    md = MeshDistance(V, F)
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(0, 1, (500, 3)),
                        V[rng.integers(0, len(V), 1500)] + 0.03 * rng.normal(size=(1500, 3))])
    a = md.unsigned(x, band=0.05, compiled=False)
    b = md.unsigned(x, band=0.05, compiled=True)
    ok = a[4] & b[4]  # both certified (all within the band are)
    assert ok.sum() > 1400
    np.testing.assert_allclose(a[0][ok], b[0][ok], rtol=0, atol=1e-15)
    assert np.all(np.abs(a[0] - b[0]) <= md.radius)  # uncertified: upper bounds within R


def test_spot_80_cubed_takes_seconds(spot):
    V, F = spot
    g = Grid((80, 80, 80), (0, 0, 0), (1, 1, 1))
    t0 = time.process_time()
    S = sdf_grid(V, F, g)
    cpu = time.process_time() - t0
    assert cpu < 15, f"{cpu:.1f} s of CPU for Spot at 80^3"
    inside = (S < 0).sum() * np.prod(g.spacing)
    vol = MeshDistance(V, F).volume
    assert abs(inside - vol) / vol < 0.05  # the inside is the mesh's volume


# ------------------------------------------------------------------ errors
def test_errors_name_the_problem():
    V, F = cube_mesh()
    with pytest.raises(InputError, match="3D grid"):
        sdf_grid(V, F, Grid((5, 5), (0, 0), (1, 1)))
    with pytest.raises(InputError, match="band"):
        sdf_grid(V, F, Grid((5, 5, 5), (0, 0, 0), (1, 1, 1)), band=0.01)
    with pytest.raises(InputError, match="vertices must have shape"):
        MeshDistance(V[:, :2], F)
    with pytest.raises(InputError, match="refer to vertex"):
        MeshDistance(V, F + 5)
    with pytest.raises(InputError, match="NaN"):
        MeshDistance(np.where(V == V.max(), np.nan, V), F)
    with pytest.raises(InputError, match=r"points must have shape \(n, 3\)"):
        signed_distance(V, F, np.zeros((3, 2)))
