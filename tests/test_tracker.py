"""End to end: rigid motions are recovered exactly with analytic derivatives (5.1, Thm. 4-5)."""

import os

import numpy as np
import pytest

from isotrack import (
    AnalyticLevelSet,
    Grid,
    InputError,
    SampledLevelSet,
    Tracker,
    TrackResult,
    scenes,
)

RIGID_2D = ["ellipse-rotate", "ellipse-translate", "ellipse-rotate-translate"]
RIGID_3D = ["ellipsoid-rotate", "ellipsoid-translate", "ellipsoid-rotate-translate",
            "ellipsoid-screw"]
GRID = {2: 200, 3: 40}


def _scene(name, frames=51):
    d = 2 if name.startswith("ellipse-") else 3
    return scenes.get(name, grid=GRID[d], frames=frames)


@pytest.mark.parametrize("name", RIGID_2D + RIGID_3D)
def test_rigid_field_equals_eulerian_velocity(name):
    sc = _scene(name)
    f = Tracker(sc.levelset, sc.grid).field(0.37)
    V = sc.velocity(f.points, 0.37)
    err = np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V)
    assert err < 1e-6, err
    assert f.info.converged


@pytest.mark.parametrize("name", RIGID_2D + RIGID_3D)
def test_rigid_tracking_over_50_frames_is_exact(name):
    sc = _scene(name)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(40))
    assert res.positions.shape == (51, 40, sc.dim)
    assert res.alive.all()
    truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
    err = np.abs(res.positions - truth).max() / sc.size
    assert err < 1e-5, err


@pytest.mark.parametrize("name", ["ellipse-rotate-translate", "ellipsoid-screw",
                                  "ellipsoid-rotate-translate"])
def test_rigid_tracking_with_6_frames_is_exact(name):
    """Large steps (a 36 degree turn per frame): V-dot needs the extended next field."""
    sc = _scene(name, frames=6)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(40))
    truth = sc.truth(res.positions[0], sc.times[-1])
    err = np.abs(res.positions[-1] - truth).max() / sc.size
    assert res.alive.all()
    assert err < 1e-6, err


def test_nonrigid_scene_tracks_reasonably():
    """Shear is not rigid: the AKVF departs from the linear motion, but boundedly (Fig. 7)."""
    sc = scenes.get("ellipse-shear", grid=120, frames=26)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(30))
    assert res.alive.all()
    x = res.positions[-1]
    F = sc.levelset.values(x, sc.times[-1])
    assert np.abs(F).max() < 1e-6  # on the surface
    dev = np.linalg.norm(x - sc.truth(res.positions[0], 1.0), axis=1).max() / sc.size
    assert 1e-3 < dev < 0.5


def test_symmetric_shape_gives_least_norm_field():
    """A translating circle: rotations are a null space (Theorem 3): no exception, and the
    least-norm field is the translation (no spurious spin)."""
    v = np.array([0.2, 0.1])

    def F(x, t):
        return np.linalg.norm(x - 0.4 - v * t, axis=1) - 0.25

    def grad(x, t):
        y = x - 0.4 - v * t
        return y / np.linalg.norm(y, axis=1, keepdims=True)

    def dt(x, t):
        return -grad(x, t) @ v

    ls = AnalyticLevelSet(F, 2, grad=grad, dt=dt)
    grid = Grid((150, 150), (0, 0), (1, 1))
    f = Tracker(ls, grid).field(0.3)
    assert f.info.converged
    err = np.abs(f.vertex_values - v).max() / np.linalg.norm(v)
    assert err < 1e-2, err  # rotation about the band centroid vs the circle's centre


def test_sampled_field_error_converges_under_refinement():
    """Finite differences only (space and time) on the rotating ellipsoid: the field error
    falls with the grid like h^p and the observed order is asserted (second-order
    gradients); the default takes fourth-order ones on these exact samples and is far
    closer at every grid, down to the solver's tolerance (rtol 1e-4: 1.6e-5, 8.5e-6,
    8.3e-6 against second order's 2.4e-3, 1.2e-3, 6.9e-4)."""
    t, delta = 0.3, 1e-3
    hs, errs, auto = [], [], []
    for n in (50, 70, 90):
        sc = scenes.get("ellipsoid-rotate", grid=n, frames=3)
        times = np.array([t - delta, t, t + delta])
        seq = sc.levelset.sample(sc.grid, times)  # values only: FD in space and time
        for order, out in ((2, errs), ("auto", auto)):
            f = Tracker(seq, sc.grid, gradient_order=order).field(t)
            V = sc.velocity(f.points, t)
            out.append(np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V))
        hs.append(sc.grid.spacing[0])
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert errs[0] > errs[1] > errs[2], errs
    assert order > 1.5, f"observed order {order:.2f}, errors {errs}"
    assert all(a < 0.1 * e for a, e in zip(auto, errs)), (auto, errs)


def test_sampled_matches_analytic_with_exact_derivatives():
    sc = scenes.get("ellipse-rotate", grid=120, frames=11)
    seq = sc.levelset.sample(sc.grid, sc.times, exact_derivatives=True)
    s = sc.seeds(20)
    a = Tracker(sc.levelset, sc.grid).track(s, sc.times)
    b = Tracker(seq).track(s)
    # sampled values are interpolated multilinearly between vertices for the projection
    assert np.abs(a.positions - b.positions).max() < 1e-3 * sc.size
    np.testing.assert_allclose(Tracker(seq).field(sc.times[3]).vertex_values,
                               Tracker(sc.levelset, sc.grid).field(sc.times[3]).vertex_values,
                               atol=1e-9)


def test_solvers_agree():
    sc = scenes.get("ellipse-dilate", grid=100, frames=3)
    fields = {s: Tracker(sc.levelset, sc.grid, solver=s).field(0.5)
              for s in ("auto", "deflated", "pcg", "cg")}
    ref = fields["cg"].vertex_values
    for s, f in fields.items():
        assert f.info.converged, s
        np.testing.assert_allclose(f.vertex_values, ref, atol=1e-7 * np.abs(ref).max())
    assert fields["auto"].info.iterations < fields["cg"].info.iterations


def test_lost_particles_are_marked_and_kept():
    """A particle whose surface region leaves the grid is marked not alive and frozen."""
    sc = scenes.get("ellipse-translate", grid=100, frames=21)
    ls = AnalyticLevelSet(lambda x, t: sc.levelset.values(x - [0.25 * t, 0], t), 2)
    res = Tracker(ls, sc.grid).track(sc.seeds(30), sc.times)
    lost = ~res.alive[-1]
    assert lost.any() and not lost.all()
    k = np.argmax(~res.alive, axis=0)[lost]
    for p, m in zip(np.flatnonzero(lost), k):
        assert (res.positions[m:, p] == res.positions[m, p]).all()
        assert not res.alive[m:, p].any()


def test_result_save_roundtrip(tmp_path):
    from isotrack.io import load_trajectories

    sc = scenes.get("ellipse-rotate", grid=80, frames=5)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(7))
    res.save(tmp_path / "out.npz")
    back = load_trajectories(tmp_path / "out.npz")
    np.testing.assert_array_equal(back.positions, res.positions)
    np.testing.assert_array_equal(back.alive, res.alive)
    np.testing.assert_array_equal(back.times, res.times)


def test_resume_equals_uninterrupted_run():
    sc = scenes.get("ellipse-rotate-translate", grid=80, frames=11)
    tr = Tracker(sc.levelset, sc.grid)
    s = sc.seeds(10)
    full = tr.track(s)
    for k in (1, 5, 11):
        part = TrackResult(full.positions[:k], full.alive[:k], full.times[:k],
                           offsets=full.offsets[:k])
        np.testing.assert_array_equal(tr.track(s, resume=part).positions, full.positions)
    part = TrackResult(full.positions[:5], full.alive[:5], full.times[:5],
                       offsets=full.offsets[:4])
    with pytest.raises(InputError, match="offsets of shape"):
        tr.track(s, resume=part)


def test_resume_from_sampled_data_needs_the_offsets_to_be_exact():
    """Sampled data: the integrator carries on from within the slack of the positions, so a
    partial result with its offsets resumes exactly, and one without them from the positions
    (within the slack: 0.1 cells)."""
    sc = scenes.get("ellipse-rotate", grid=80, frames=11)
    ls = sc.levelset.sample(sc.grid, sc.times)
    tr = Tracker(ls)
    s = sc.seeds(10)
    full = tr.track(s)
    assert np.abs(full.offsets).max() > 0  # the slack is used
    k = 5
    part = TrackResult(full.positions[:k], full.alive[:k], full.times[:k],
                       offsets=full.offsets[:k])
    np.testing.assert_array_equal(tr.track(s, resume=part).positions, full.positions)
    bare = TrackResult(full.positions[:k], full.alive[:k], full.times[:k])
    moved = np.abs(tr.track(s, resume=bare).positions - full.positions).max()
    assert 0 < moved < 0.1 * float(sc.grid.spacing.max()) * len(sc.times)


def test_track_validates_seeds():
    from isotrack import InputError

    sc = scenes.get("ellipse-rotate", grid=60, frames=3)
    tr = Tracker(sc.levelset, sc.grid)
    with pytest.raises(InputError, match=r"shape \(P, 2\)"):
        tr.track(np.zeros((3, 3)))
    with pytest.raises(InputError, match="outside the grid"):
        tr.track(np.array([[2.0, 0.5]]))
    with pytest.raises(InputError, match="NaN"):
        tr.track(np.array([[np.nan, 0.5]]))


def test_tracker_option_validation():
    sc = scenes.get("ellipse-rotate", grid=60, frames=3)
    for kw, msg in (({"solver": "lu"}, "solver must be"), ({"method": "x"}, "method must be"),
                    ({"on_lost": "x"}, "on_lost must be"), ({"backend": "x"}, "backend must be")):
        with pytest.raises(ValueError, match=msg):
            Tracker(sc.levelset, sc.grid, **kw)
    with pytest.raises(ValueError, match="needs a grid"):
        Tracker(sc.levelset)


def test_empty_band_and_thin_eps_are_reported():
    from isotrack import EmptyBandError, InputError

    grid = Grid((50, 50), (0, 0), (1, 1))
    ls = SampledLevelSet(np.ones((2, 50, 50)), np.array([0.0, 1.0]), grid)
    with pytest.raises(EmptyBandError, match="does not cross the grid"):
        Tracker(ls).field(0.0)
    sc = scenes.get("ellipse-rotate", grid=50, frames=3)
    with pytest.raises(InputError, match="smaller than one grid cell"):
        Tracker(sc.levelset, sc.grid, eps=0.01).field(0.0)


def test_coarse_grid_loses_no_particle():
    """eps = 3/64 is under a cell diagonal at 32^3: without the simplices the surface
    crosses, 35 of 200 particles fell out of the band; with them none does."""
    sc = scenes.get("ellipsoid-rotate", grid=32, frames=21)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(200))
    assert res.alive.all()
    err = np.abs(res.positions[-1] - sc.truth(res.positions[0], 1.0)).max() / sc.size
    assert err < 1e-6


def _redistanced_ellipse_sequence(n=120, frames=21):
    """A rotating, translating ellipse given as fast-marching distances of each frame
    (``fast_marched_scene``): the finite-difference F_t of independently re-distanced
    frames is noisy."""
    from isotrack.scenes.advected import fast_marched_scene

    sc = fast_marched_scene(grid=n, frames=frames)
    return sc.levelset, sc.seeds(30), sc.truth


def test_defaults_and_normal_smoothing_rescue_redistanced_sequences():
    ls, seeds, truth = _redistanced_ellipse_sequence()
    errs = {}
    for key, opts in (("hard", {"constraint": "hard"}), ("default", {}),
                      ("smoothing", {"normal_smoothing": 0.4})):
        r = Tracker(ls, **opts).track(seeds)
        assert r.alive.all()
        errs[key] = np.linalg.norm(r.positions[-1] - truth(r.positions[0], 1.0), axis=1).mean()
    # the paper's exact constraint follows the noise (measured 2.5 % of the diameter, 19
    # times the default's; 5 % or more before the closest points' normals)
    assert errs["hard"] > 10 * errs["default"], errs
    assert errs["default"] < 0.02 * 0.5, errs  # robust by default: under 2% of the diameter
    assert errs["smoothing"] < 0.02 * 0.5, errs  # the explicit smoothing as before


def test_redistanced_frames_take_filtered_normals():
    """Fast-marching distances: their normals carry the scheme's grid-locked error, which
    the filter of ``sequence_normal_filter`` averages out. The default takes it (the RMS
    misfit to the best rigid motion says so) and ends closer than the centred normals
    (``gradient_order=2``: no filter; measured 0.137 % against 0.28 % of the size, with the
    closest points' normals, which it takes too). MacCormack output at 26 frames, which
    filtered normals would take from 0.040 % to 0.216 % (measured), and exact samples of an
    ellipse do not take it."""
    from isotrack.core.tracker import SURFACE_FILTER
    from isotrack.scenes.advected import advected_scene

    ls, seeds, truth = _redistanced_ellipse_sequence()
    # the values' speeds (the default takes the surface's here, with a narrower filter)
    auto, plain = Tracker(ls, normal_speeds="values"), Tracker(ls, gradient_order=2)
    assert Tracker(ls).sequence_normal_filter() == SURFACE_FILTER
    assert auto.sequence_normal_filter() == 1.0 and plain.sequence_normal_filter() == 0
    assert not plain.sequence_closest_normals()
    errs = {}
    for key, tr in (("auto", auto), ("plain", plain)):
        r = tr.track(seeds)
        assert r.alive.all()
        errs[key] = np.linalg.norm(r.positions[-1] - truth(r.positions[0], 1.0), axis=1).mean()
        assert ("filtered over 1 cell" in r.summary()) == (key == "auto")
    assert errs["auto"] < 0.6 * errs["plain"], errs
    serial = Tracker(ls, normal_speeds="values").track(seeds[:5], ls.times[:8])
    pooled = Tracker(ls, normal_speeds="values").track(seeds[:5], ls.times[:8],
                                                        scheduler=2)  # the choice travels
    assert pooled.stats["normal_filter"] == 1.0 and pooled.stats["closest_normals"]
    assert np.array_equal(serial.positions, pooled.positions)
    adv = advected_scene("ellipse", grid=100, frames=26)
    assert Tracker(adv.levelset).sequence_normal_filter() == 0
    sc = scenes.get("ellipse-rotate", grid=100, frames=11)
    assert Tracker(sc.levelset.sample(sc.grid, sc.times)).sequence_normal_filter() == 0


def test_redistanced_solver_output_takes_the_closest_points_normals():
    """A solver's output re-distanced every frame (MacCormack steps, then fast marching):
    the level sets off the surface are marched outward from it, and their normals drift
    from the surface's; the surface's own normals, at each band vertex's closest point,
    fit the motion better and the default takes them. It ends within the floor target
    (2.5 times the distance of the exactly moved points from the sequence's own surface,
    plus 2e-4 of the size; measured with these 100 seeds 0.163 % against 0.242 %), where
    the filtered normals at the vertices end 0.384 % and the centred ones 0.772 % off.
    Exact positions of the frames' surfaces are the data's best; the floor is what they
    allow. With the values' speeds (the default takes the surface's own here)."""
    from isotrack.scenes.advected import advected_scene, surface_floor

    sc = advected_scene("ellipse", grid=100, frames=11, redistance=True)
    seeds = sc.seeds(100)
    tr = Tracker(sc.levelset, sc.grid, eps=3 / 64, normal_speeds="values")
    assert tr.sequence_normal_filter() == 1.0 and tr.sequence_closest_normals()
    r = tr.track(seeds, sc.times)
    assert r.alive.all() and r.stats["closest_normals"]
    assert "closest point on the surface" in r.summary()
    err = np.linalg.norm(r.positions[-1] - sc.truth(r.positions[0], 1.0), axis=1).mean()
    floor = surface_floor(sc, seeds, 1.0).mean()
    assert err < 2.5 * floor + 2e-4 * sc.size, (err / sc.size, floor / sc.size)


@pytest.mark.parametrize("n", [80, 120])
def test_surface_normal_speeds_reach_the_floor_of_exact_surfaces_re_distanced(n):
    """An ellipse moved exactly and fast-marched every frame (21 frames): the values off
    the surface are rebuilt each frame, and their time differences are 6-7 % off the
    normal speeds at 80^2, the surface's displacement along the normals 1.1-1.3 %.
    The default (``normal_speeds="auto"``) takes the surface's speeds here, the same
    floats as ``"surface"``, and ends within the floor target (2.5 times the distance of
    the exactly moved points from the sequence's own surface, plus 2e-4 of the size),
    which ``"values"`` misses (measured 0.42 % / 0.14 % of the size at 80^2 / 120^2
    against targets of 0.088 % / 0.061 %)."""
    from isotrack.scenes.advected import fast_marched_scene, surface_floor

    sc = fast_marched_scene(grid=n, frames=21)
    seeds = sc.seeds(30)
    floor = surface_floor(sc, seeds, 1.0).mean()
    errs, runs = {}, {}
    for speeds in ("values", "auto", "surface"):
        tr = Tracker(sc.levelset, sc.grid, eps=3 / 64, normal_speeds=speeds)
        assert tr.sequence_surface_speeds() == (speeds != "values")
        r = runs[speeds] = tr.track(seeds)
        assert r.alive.all() and r.stats["surface_speeds"] == (speeds != "values")
        assert ("surface's own displacement" in r.summary()) == (speeds != "values")
        errs[speeds] = np.linalg.norm(r.positions[-1] - sc.truth(r.positions[0], 1.0),
                                      axis=1).mean()
        if speeds == "surface":
            break
        assert tr.sequence_time_agreement() is None  # nothing else differs from "surface"
    assert np.array_equal(runs["auto"].positions, runs["surface"].positions)
    assert errs["auto"] < 2.5 * floor + 2e-4 * sc.size < errs["values"], (errs, floor)
    if n == 80:  # the choice travels to the workers: the same floats in processes
        serial = Tracker(sc.levelset).track(seeds[:5], sc.times[:8])
        pooled = Tracker(sc.levelset).track(seeds[:5], sc.times[:8], scheduler=2)
        assert pooled.stats["surface_speeds"]
        assert np.array_equal(serial.positions, pooled.positions)
        # analytic data have exact speeds: nothing to take
        ex = scenes.get("ellipse-rotate", grid=40, frames=5)
        assert not Tracker(ex.levelset, ex.grid, normal_speeds="surface").sequence_surface_speeds()
        assert not Tracker(ex.levelset, ex.grid).sequence_surface_speeds()
        with pytest.raises(ValueError, match="normal_speeds"):
            Tracker(ex.levelset, ex.grid, normal_speeds="fast")


def test_fast_marched_ellipsoid_takes_the_surface_speeds_through_the_kink_test():
    """An ellipsoid moved exactly and fast-marched every frame (48^3, 11 frames): fast
    marching's noise sets off the kink test (13 % of the vertices near the surface) and
    the surface moves 0.36 cells a frame, which keeps the centred gradient as for a mesh's
    signed distance; the filter and the surface's own speeds are still tried, and taken,
    and the tracks end 2.5 times closer than with the values' speeds (measured 0.27 %
    against 0.67 % of the size; the floor is 0.09 %)."""
    from isotrack.scenes.advected import fast_marched_scene

    sc = fast_marched_scene(grid=48, frames=11, dim=3)
    seeds = sc.seeds(100)
    errs = {}
    for speeds in ("values", "auto"):
        tr = Tracker(sc.levelset, sc.grid, eps=3 / 64, normal_speeds=speeds)
        assert tr.sequence_gradient_order() == 2
        assert tr.sequence_surface_speeds() == (speeds == "auto")
        r = tr.track(seeds)
        errs[speeds] = np.linalg.norm(r.positions[-1] - sc.truth(r.positions[0], 1.0),
                                      axis=1).mean() / sc.size
    assert errs["auto"] < 0.5 * errs["values"], errs


def test_frames_far_apart_take_five_frame_time_differences():
    """An ellipse turning 0.1 rad and moving about 4 cells a frame (exactly moved, fast-
    marched every frame, 200^2, 11 frames): the three-frame difference's curvature error
    (about 1.4 % of the speed at the tips) exceeds the default agreement of the two
    stencils (2 %, so three frames were taken where five are needed: 0.59 % of the size
    off); the five-frame differences fit the rigid motion better, the sequence takes them
    up to 20 %, and ends within the floor target (measured 0.027 % against 0.032 %; frames
    this far apart keep the values' speeds, not the surface's).
    Frames close together (the same ellipse at 21 frames) keep the default."""
    from isotrack.core.levelset import DT_SMOOTH_COARSE
    from isotrack.scenes.advected import fast_marched_scene, surface_floor

    sc = fast_marched_scene(grid=200, frames=11)
    seeds = sc.seeds(30)
    tr = Tracker(sc.levelset, sc.grid)
    assert tr.sequence_time_agreement() == DT_SMOOTH_COARSE
    r = tr.track(seeds)
    assert r.alive.all() and r.stats["time_agreement"] == DT_SMOOTH_COARSE
    assert "five frames" in r.summary() and not tr.sequence_surface_speeds()
    err = np.linalg.norm(r.positions[-1] - sc.truth(r.positions[0], 1.0), axis=1).mean()
    floor = surface_floor(sc, seeds, 1.0).mean()
    assert err < 2.5 * floor + 2e-4 * sc.size, (err / sc.size, floor / sc.size)
    pooled = Tracker(sc.levelset, sc.grid).track(seeds[:5], sc.times[:6], scheduler=2)
    serial = Tracker(sc.levelset, sc.grid).track(seeds[:5], sc.times[:6])
    assert pooled.stats["time_agreement"] == DT_SMOOTH_COARSE  # the choice travels
    assert np.array_equal(serial.positions, pooled.positions)
    ls, _, _ = _redistanced_ellipse_sequence()
    assert Tracker(ls).sequence_time_agreement() is None


@pytest.mark.parametrize("name", ["ellipse-rotate-translate", "ellipsoid-screw"])
def test_normal_smoothing_keeps_rigid_motion_exact(name):
    sc = _scene(name, frames=11)
    tr = Tracker(sc.levelset, sc.grid, normal_smoothing=0.1)
    f = tr.field(0.37)
    V = sc.velocity(f.points, 0.37)
    assert np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V) < 1e-8
    res = tr.track(sc.seeds(20))
    assert np.abs(res.positions[-1] - sc.truth(res.positions[0], 1.0)).max() < 1e-6 * sc.size


def test_round_noisy_shape_gets_no_spurious_spin():
    """A translating circle as fast-marching distances: its rotations are a symmetry the
    sampled normals break by ~2%, so the data cannot fix the spin. With symmetry_rtol
    above that, the field is the translation (least norm); below it, a spin remains."""
    import skfmm

    grid = Grid((100, 100), (0, 0), (1, 1))
    X, Y = grid.meshgrid()
    times = np.arange(11.0)
    v = np.array([0.01, 0.005])
    vals = np.stack([skfmm.distance(np.hypot(X - 0.4 - v[0] * t, Y - 0.45 - v[1] * t) - 0.2,
                                    dx=grid.spacing) for t in times])
    ls = SampledLevelSet(vals, times, grid)
    errs = {}
    for rt in (1e-3, 0.05):
        f = Tracker(ls, normal_smoothing=0.3, symmetry_rtol=rt).field(5.0)
        errs[rt] = np.sqrt(np.mean(np.sum((f.vertex_values - v) ** 2, axis=1))) / np.linalg.norm(v)
    assert errs[1e-3] > 0.05, errs
    assert errs[0.05] < 0.01, errs


def test_default_tolerance_follows_the_data_and_costs_no_accuracy():
    """1e-10 with exact derivatives; 1e-4 with finite differences, within 1e-4 of a tight solve
    and far inside the finite differences' own error."""
    sc = scenes.get("ellipsoid-rotate", grid=30, frames=11)
    assert Tracker(sc.levelset, sc.grid, eps=0.1).rtol == 1e-10
    seq = sc.levelset.sample(sc.grid, sc.times)  # values only: derivatives by differences
    assert not seq.exact_derivatives
    tr = Tracker(seq, eps=0.1)
    assert tr.rtol == 1e-4
    f = tr.field(0.5)
    g = Tracker(seq, eps=0.1, rtol=1e-13).field(0.5)
    V, W = f.vertex_values, g.vertex_values
    assert np.linalg.norm(V - W) <= 1e-4 * np.linalg.norm(W)
    exact = sc.velocity(f.points, 0.5)  # the finite differences' error is far larger
    assert np.linalg.norm(W - exact) > 100 * np.linalg.norm(V - W)
    with pytest.raises(ValueError, match="rtol must be in"):
        Tracker(seq, rtol=0.0)


def test_a_field_does_not_keep_the_graph_its_system_was_assembled_from():
    """The fields held while points step and frames are solved ahead carry their band, not
    its vertex graph (44 MB a field at 256^3): built again, if asked for, the same."""
    from isotrack.core.killing import _band_graph, lumped_mass

    sc = scenes.get("ellipsoid-rotate", grid=30, frames=3)
    ls = sc.levelset.sample(sc.grid, sc.times)
    tr = Tracker(ls)
    f = tr.field(sc.times[1])
    assert "_graph" not in f.band.__dict__
    band = tr.band(sc.times[1])
    want = lumped_mass(band)
    assert np.array_equal(lumped_mass(f.band), want)  # rebuilt from the compact band
    for a, b in zip(_band_graph(f.band), _band_graph(band)):
        assert np.array_equal(a, b)
    x = sc.seeds(20)
    assert np.isfinite(f(x, extend=True)).all()


def test_fields_of_large_bands_give_the_heaps_free_memory_back(monkeypatch):
    """From ``RELEASE_FROM_VERTICES`` band vertices each field returns the C heap's free
    pages to the system (glibc's malloc_trim), once it is made; below it none. And the call
    does what it says: interior free chunks of glibc's heap, which no ``free`` returns
    while a later chunk is held, leave the process's resident memory."""
    import isotrack.core.tracker as T
    from isotrack.core import _util

    sc = scenes.get("ellipsoid-rotate", grid=30, frames=3)
    ls = sc.levelset.sample(sc.grid, sc.times)
    calls = []
    monkeypatch.setattr(T, "release_free_memory", lambda: calls.append(1))
    nv = Tracker(ls).field(sc.times[1]).band.n_vertices
    assert calls == [] and nv < T.RELEASE_FROM_VERTICES
    monkeypatch.setattr(T, "RELEASE_FROM_VERTICES", nv)
    Tracker(ls).field(sc.times[1])
    assert calls == [1]
    monkeypatch.undo()
    _util.release_free_memory()
    if _util._malloc_trim() is None or not os.path.exists("/proc/self/status"):
        return  # (not glibc: nothing to measure)

    def resident_anon_mb():
        with open("/proc/self/status") as fh:
            return next(int(ln.split()[1]) for ln in fh if ln.startswith("RssAnon")) / 1024

    np.ones(1 << 17).sum()  # a 1 MiB block freed: glibc now keeps blocks this size in its heap
    held = [np.ones(1 << 17) for _ in range(160)]  # 160 MiB, written (resident)
    held = held[-1:]  # all but the last freed: interior chunks, below a held one
    before = resident_anon_mb()
    _util.release_free_memory()
    assert before - resident_anon_mb() > 80, before
    del held


def test_a_robust_frame_drops_its_graph_before_its_solve(monkeypatch):
    """The vertex graph (45 MB a frame at 256^3) is dropped once the stiffness, the speeds'
    noise and the graph's components are taken from it: the solve, the null space and the
    continuity's modes read the components alone (the same fields: the other tests)."""
    import isotrack.core.tracker as T

    sc = scenes.get("ellipsoid-rotate", grid=30, frames=5)
    ls = sc.levelset.sample(sc.grid, sc.times)
    events, forget, solve = [], T.forget_graph, T.robust_solve
    monkeypatch.setattr(T, "forget_graph", lambda band: events.append("forget") or forget(band))
    monkeypatch.setattr(T, "robust_solve", lambda *a, **k: events.append("solve")
                        or solve(*a, **k))
    f = Tracker(ls).field(sc.times[2])
    assert events[:2] == ["forget", "solve"], events
    assert f.modes is not None and f.info.converged


def test_the_sequence_choice_reads_an_even_sample_of_large_bands(monkeypatch):
    """The one-time choice of gradients, time derivatives and normals reads at most
    ``CHOICE_VERTICES`` of each frame's vertices near the surface (every k-th), and
    chooses as it does from all of them: a re-distanced ellipse (filter and closest
    points' normals), exact samples of a rotating ellipsoid (fourth order, five-frame
    time derivatives) and a MacCormack ellipse (neither filter), here from 500 of their
    1.2k-3.4k vertices (measured: the same down to 300)."""
    import isotrack.core.tracker as T
    from isotrack.scenes.advected import advected_scene

    sc = scenes.get("ellipsoid-rotate", grid=40, frames=26)
    cases = (_redistanced_ellipse_sequence()[0], sc.levelset.sample(sc.grid, sc.times),
             advected_scene("ellipse", grid=100, frames=11).levelset)
    expected = ((2, None, T.SURFACE_FILTER, True), (4, 0.2, 0.0, False), (2, 0.2, 0.0, False))
    for ls, want in zip(cases, expected):
        chosen = []
        for most in (T.CHOICE_VERTICES, 500):
            monkeypatch.setattr(T, "CHOICE_VERTICES", most)
            sizes, data = [], ls.vertex_data
            monkeypatch.setattr(ls, "vertex_data", lambda g, t, i, sizes=sizes, data=data, **kw:
                                sizes.append(len(i)) or data(g, t, i, **kw))
            tr = Tracker(ls)
            chosen.append((tr.sequence_gradient_order(), tr.sequence_time_agreement(),
                           tr.sequence_normal_filter(), tr.sequence_closest_normals()))
            monkeypatch.undo()
            assert len(sizes) == 5 and max(sizes) <= most, sizes
        assert max(sizes) > 250 and chosen == [want, want], (sizes, chosen)
