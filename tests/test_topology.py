"""Topology change (paper 3.2, 5.6): keep / delete / spring on the merging blobs."""

import numpy as np
import pytest

from isotrack import InputError, Tracker, VelocityField, scenes
from isotrack.core.topology import SpringStrategy, spring_edges

N_SEEDS = 40


@pytest.fixture(scope="module")
def merge():
    """The default blobs-merge scene (200^2, 51 frames) tracked with each strategy."""
    sc = scenes.get("blobs-merge")
    seeds = sc.seeds(N_SEEDS)
    runs = {mode: Tracker(sc.levelset, sc.grid, on_lost=mode).track(seeds, sc.times)
            for mode in ("keep", "delete", "spring")}
    tr = Tracker(sc.levelset, sc.grid)
    bands = [tr.band(t) for t in sc.times]
    return sc, seeds, runs, tr, bands


def _distance_to_surface(sc, x, t):
    F = sc.levelset.values(x, t)
    return np.abs(F) / np.linalg.norm(sc.levelset.gradient(x, t), axis=1)


def _blob_side(sc, x):
    m = ((sc.grid.shape[0] - 1) // 2) / (sc.grid.shape[0] - 1)
    return x[:, 0] > m


def test_critical_point_exclusion_fires(merge):
    sc, _, _, tr, bands = merge
    critical = [b.critical for b in bands]
    counts = np.array([len(c) for c in critical])
    m = ((sc.grid.shape[0] - 1) // 2) / (sc.grid.shape[0] - 1)
    fired = sc.times[counts > 0]
    # while the neck forms (t ~ 0.289) and breaks (t ~ 0.711), never while apart
    assert len(fired) >= 4
    assert np.all((np.abs(fired - 0.289) < 0.1) | (np.abs(fired - 0.711) < 0.1)), fired
    assert counts[0] == 0 and counts[-1] == 0 and counts[25] == 0
    for c in critical:
        if len(c):  # the saddle of F, a grid vertex by construction
            np.testing.assert_allclose(c, [[m, m]], atol=1e-12)
    band = bands[int(np.argmax(counts))]
    dist = np.linalg.norm(band.points - [m, m], axis=1)
    assert dist.min() > tr.eps / 4  # the hole of radius eps_bar around it


def test_stranded_particles_are_lost(merge):
    sc, seeds, runs, tr, _ = merge
    keep = runs["keep"]
    lost = np.flatnonzero(~keep.alive[-1])
    # the two facing poles (seeds 0 and N/2) run into the hole at the merge, t = 0.28
    assert lost.tolist() == [0, N_SEEDS // 2]
    assert (np.argmin(keep.alive[:, lost], axis=0) == 14).all()


def test_delete_removes_the_stranded_particles_and_no_others(merge):
    sc, seeds, runs, tr, bands = merge
    keep, delete = runs["keep"], runs["delete"]
    h = sc.grid.spacing.max()
    reach = tr.eps / 4 + h * np.sqrt(2)  # eps_bar, plus the excluded simplices around it
    # stranded: came within reach of a critical point, or left the band (independently of
    # `alive`: from the positions and the bands)
    stranded = np.zeros(N_SEEDS, dtype=bool)
    for m, band in enumerate(bands):
        x, c = keep.positions[m], band.critical
        if len(c):
            stranded |= np.linalg.norm(x[:, None] - c[None], axis=2).min(axis=1) <= reach
        stranded |= ~VelocityField(band, np.zeros((band.n_vertices, 2))).contains(x)
    deleted = ~delete.alive[-1]
    assert deleted.any()
    assert np.array_equal(deleted, stranded)
    first = np.argmin(delete.alive, axis=0)
    for p in np.flatnonzero(deleted):
        assert np.isnan(delete.positions[first[p]:, p]).all()
        assert np.isfinite(delete.positions[: first[p], p]).all()
    # the others are untouched: the same trajectories as with "keep", on the surface
    assert delete.alive[:, ~deleted].all()
    np.testing.assert_array_equal(delete.positions[:, ~deleted], keep.positions[:, ~deleted])
    assert _distance_to_surface(sc, delete.positions[-1, ~deleted], 1.0).max() < 1e-8


def test_keep_freezes_lost_particles(merge):
    sc, _, runs, _, _ = merge
    keep = runs["keep"]
    for p in np.flatnonzero(~keep.alive[-1]):
        k = int(np.argmin(keep.alive[:, p]))
        assert not keep.alive[k:, p].any()
        assert (keep.positions[k:, p] == keep.positions[k, p]).all()
    # frozen in the merged blob, far from the separated surface at the end
    lost = ~keep.alive[-1]
    assert _distance_to_surface(sc, keep.positions[-1, lost], 1.0).min() > 0.05


def test_spring_brings_every_particle_back(merge):
    sc, seeds, runs, _, _ = merge
    spring = runs["spring"]
    lost_once = np.flatnonzero((~spring.alive).any(axis=0))
    assert lost_once.tolist() == [0, N_SEEDS // 2]  # it did have something to do
    after = sc.times >= 0.75  # the blobs separate at t ~ 0.711
    assert spring.alive[after].all()
    h = sc.grid.spacing.max()
    for m in np.flatnonzero(after):
        assert _distance_to_surface(sc, spring.positions[m], sc.times[m]).max() < h
    assert _distance_to_surface(sc, spring.positions[-1], 1.0).max() < 1e-8
    # each particle is back on its own blob
    np.testing.assert_array_equal(_blob_side(sc, spring.positions[-1]), _blob_side(sc, seeds))
    # followed particles were never moved by the springs (smoothing 0)
    never = np.setdiff1d(np.arange(N_SEEDS), lost_once)
    np.testing.assert_array_equal(spring.positions[:, never], runs["keep"].positions[:, never])


def test_spring_changes_nothing_on_a_rigid_motion():
    sc = scenes.get("ellipse-rotate-translate", grid=80, frames=11)
    seeds = sc.seeds(16)
    a = Tracker(sc.levelset, sc.grid, on_lost="spring").track(seeds)
    b = Tracker(sc.levelset, sc.grid, on_lost="keep").track(seeds)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert np.abs(a.positions[-1] - sc.truth(a.positions[0], 1.0)).max() < 1e-9


# ------------------------------------------------------------- the springs
def test_spring_edges_from_faces_and_neighbours():
    seeds = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    assert spring_edges(seeds, faces=tri).tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]]
    assert spring_edges(seeds, faces=np.array([[0, 1], [1, 2]])).tolist() == [[0, 1], [1, 2]]
    # k nearest neighbours, symmetrised, each spring once
    phi = 2 * np.pi * np.arange(12) / 12
    ring = np.stack([np.cos(phi), np.sin(phi)], 1)
    e = spring_edges(ring, k=2)
    assert len(e) == 12 and np.all(np.isin((e[:, 1] - e[:, 0]) % 12, [1, 11]))


def test_relax_restores_rest_lengths():
    seeds = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    s = SpringStrategy(seeds, faces=np.array([[0, 1, 2], [0, 2, 3]]), iterations=200)
    x = seeds.copy()
    x[2] = [1.4, 1.3]  # lost particle displaced; its neighbours are followed
    lost = np.array([False, False, True, False])
    y = s.relax(x, lost)
    np.testing.assert_array_equal(y[~lost], x[~lost])  # followed ones stay (smoothing 0)
    np.testing.assert_allclose(y[2], [1.0, 1.0], atol=1e-8)


def test_spring_rejects_bad_input():
    seeds = np.zeros((4, 2))
    with pytest.raises(InputError, match="faces refer to vertex 7 but there are 4 seeds"):
        SpringStrategy(seeds, faces=np.array([[0, 1, 7]]))
    with pytest.raises(InputError, match="faces must be an"):
        SpringStrategy(seeds, faces=np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(InputError, match="seeds must have shape"):
        SpringStrategy(np.zeros((4, 4)))
    with pytest.raises(InputError, match="seeds contain NaN"):
        SpringStrategy(np.full((4, 2), np.nan))
    for kw, msg in [({"k": 0}, "k must be"), ({"stiffness": 0.0}, "stiffness must"),
                    ({"smoothing": 2.0}, "smoothing must"), ({"iterations": 0}, "iterations"),
                    ({"max_step": -1.0}, "max_step must")]:
        with pytest.raises(ValueError, match=msg):
            SpringStrategy(seeds, **kw)


def test_blobs_merge_derivatives_are_exact():
    sc = scenes.get("blobs-merge", grid=50, frames=5)
    ls = sc.levelset
    x = np.random.default_rng(0).uniform(0.2, 0.8, size=(200, 2))
    h = 1e-6
    for t in (0.1, 0.5, 0.8):
        fd = np.stack([(ls.values(x + e, t) - ls.values(x - e, t)) / (2 * h)
                       for e in np.eye(2) * h], axis=1)
        np.testing.assert_allclose(ls.gradient(x, t), fd, atol=1e-7)
        fdt = (ls.values(x, t + h) - ls.values(x, t - h)) / (2 * h)
        np.testing.assert_allclose(ls.time_derivative(x, t), fdt, atol=1e-7)
    assert sc.seeds(10).shape == (10, 2)
    assert np.abs(ls.values(sc.seeds(10), 0.0)).max() < 1e-12
