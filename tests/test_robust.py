"""The robust normal constraint (isotrack.core.robust): exact on rigid data, deaf to outliers."""

import numpy as np
import pytest

from isotrack import Grid, SampledLevelSet, Tracker
from isotrack.core.robust import (
    Penalised,
    penalty_matrix,
    robust_weights_reference,
    tukey_weights,
)


def test_tukey_weights_match_the_reference(rng):
    r = rng.normal(size=200)
    r[:20] *= 50
    s = rng.uniform(0.5, 1.0, size=200)
    np.testing.assert_allclose(tukey_weights(r, s), robust_weights_reference(r, s), atol=1e-15)
    w = tukey_weights(r, s)
    assert (w[:20] < 0.5).mean() > 0.8 and (w[20:] > 0.3).mean() > 0.9


def test_round_off_residuals_keep_full_weight():
    r = np.array([1e-15, -3e-16, 2e-15, 0.0])
    np.testing.assert_allclose(tukey_weights(r, np.ones(4)), 1.0, atol=1e-12)


def test_penalty_matrix_is_the_block_diagonal_of_n_n_transposed(rng):
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    w = rng.uniform(size=5)
    dense = np.zeros((15, 15))
    for i in range(5):
        dense[3 * i: 3 * i + 3, 3 * i: 3 * i + 3] = w[i] * np.outer(n[i], n[i])
    np.testing.assert_allclose(penalty_matrix(n, w).toarray(), dense, atol=1e-15)


def test_penalised_matrix_is_k_plus_the_penalty_in_k_s_own_blocks(rng):
    import scipy.sparse as sp

    from isotrack import scenes
    from isotrack.core.killing import band_stiffness, band_system

    sc = scenes.get("ellipsoid-shear", grid=20)
    band = Tracker(sc.levelset, sc.grid).band(0.3)
    nv, d = band.n_vertices, 3
    frames = np.ascontiguousarray(np.broadcast_to(np.eye(d), (nv, d, d)))
    K, _, _, _ = band_system(band, frames, np.zeros((nv, d)), blocks=False)  # CSR, block layout
    Kb, _, _ = band_stiffness(band, shared=False)  # the same matrix in block rows
    Ks, _, _ = band_stiffness(band)  # ... and with shared blocks (the tracker's)
    assert Kb.format == "bsr" and Ks.format == "shared"
    np.testing.assert_allclose(Kb.toarray(), K.toarray(), rtol=0, atol=1e-13 * abs(K).max())
    assert np.array_equal(Ks.toarray(), Kb.toarray())
    n = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    for M in (K, Kb, Ks):
        pen = Penalised(M, n)
        for _ in range(2):  # each call rewrites the same matrix
            w = rng.uniform(size=nv)
            want = (K + penalty_matrix(n, w)).toarray()
            A = pen(w)
            assert A is pen.A and A.format == ("shared" if M is Ks else "bsr")
            np.testing.assert_allclose(A.toarray(), want, rtol=0,
                                       atol=1e-14 * np.abs(want).max())
        assert np.array_equal(M.toarray(), K.toarray() if M is K else Kb.toarray())  # kept
    for shared in (True, False):  # overwrite: K's own blocks become the penalised matrix
        own = band_stiffness(band, shared=shared)[0]
        pen = Penalised(own, n, overwrite=True)
        A = pen(w)
        assert np.shares_memory(*((A.blocks, own.blocks) if shared else (A.data, own.data)))
        np.testing.assert_allclose(A.toarray(), want, rtol=0, atol=1e-14 * np.abs(want).max())
        pen.restore()
        assert np.array_equal(own.toarray(), Kb.toarray())
    # a matrix without block rows: scipy's sum, the same matrix
    K2 = sp.csr_matrix(K.multiply(abs(K) > 0))
    K2.eliminate_zeros()
    pen2 = Penalised(K2, n)
    assert pen2.A is None
    np.testing.assert_allclose(pen2(w).toarray(), want, rtol=0, atol=1e-14 * np.abs(want).max())


def _rotating_ellipse(n=80, frames=3):
    """An ellipse turning at unit speed about (0.5, 0.5), with exact grad and dt."""
    return _rotating_ellipse_at(np.linspace(0.0, 0.2, frames), n)


def _rotating_ellipse_at(times, n):
    g = Grid((n, n), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    vals, grads, dts = [], [], []
    for t in times:
        c, s = np.cos(t), np.sin(t)
        x, y = X - 0.5, Y - 0.5
        xr, yr = c * x + s * y, -s * x + c * y  # body coordinates
        F = (xr / 0.3) ** 2 + (yr / 0.2) ** 2 - 1
        gx_b, gy_b = 2 * xr / 0.09, 2 * yr / 0.04
        gx, gy = c * gx_b - s * gy_b, s * gx_b + c * gy_b
        # dF/dt = -grad F . V with V = (-y, x)
        vals.append(F)
        grads.append(np.stack([gx, gy], -1))
        dts.append(-(gx * -y + gy * x))
    return g, times, np.stack(vals), np.stack(grads), np.stack(dts)


def _field_error(f):
    x = f.band.points
    v = np.stack([-(x[:, 1] - 0.5), x[:, 0] - 0.5], 1)
    return np.linalg.norm(f.vertex_values - v) / np.linalg.norm(v)


def test_robust_constraint_is_exact_on_exact_rigid_data():
    g, times, v, gr, dt = _rotating_ellipse()
    ls = SampledLevelSet(v, times, g, grad=gr, dt=dt)
    f = Tracker(ls, constraint="robust", rtol=1e-12).field(0.1)
    assert _field_error(f) < 1e-8


@pytest.mark.parametrize("constraint", ["hard", "robust"])
def test_a_tenth_of_wrong_normal_speeds(constraint):
    g, times, v, gr, dt = _rotating_ellipse()
    rng = np.random.default_rng(3)
    bad = dt.copy()
    near = np.abs(v[1]) < 0.6  # about the band of the middle frame
    hit = near & (rng.uniform(size=near.shape) < 0.1)
    bad[1][hit] += rng.normal(scale=3.0, size=hit.sum())  # a tenth of the vertices wrong
    ls = SampledLevelSet(v, times, g, grad=gr, dt=bad)
    err = _field_error(Tracker(ls, constraint=constraint).field(0.1))
    if constraint == "hard":
        assert err > 0.05, err  # the paper's constraint spreads the outliers
    else:
        assert err < 2e-3, err  # the reweighted one drops them: still rigid


def test_constraint_is_checked():
    g, times, v, gr, dt = _rotating_ellipse()
    with pytest.raises(ValueError, match="constraint must be one of"):
        Tracker(SampledLevelSet(v, times, g), constraint="soft")


def _final_error(sc, constraint, seeds, **opts):
    eps = 3 / 64 * float((sc.grid.upper - sc.grid.lower).max())
    r = Tracker(sc.levelset, sc.grid, eps=eps, constraint=constraint, **opts).track(seeds)
    assert r.alive.all()
    return np.linalg.norm(r.positions[-1] - sc.truth(r.positions[0], 1.0), axis=1).mean()


@pytest.mark.parametrize("redistance", [False, True])
def test_solver_output_is_tracked_to_the_surface_floor(redistance):
    """Zalesak's disk advected by MacCormack steps (and re-distanced): the default ends
    within 2.5 times the data's own surface error plus 2e-4 of the size; the paper's hard
    constraint ends more than five times farther (advected: 8.5 % against 0.98 %,
    measured; 11.2 % against 1.07 % before the time differences went one-sided where a
    kink passes a vertex between frames, which helps the hard constraint most)."""
    from isotrack.scenes.advected import advected_scene, surface_floor

    sc = advected_scene("zalesak", grid=100, frames=11, redistance=redistance)
    seeds = sc.seeds(100)
    floor = surface_floor(sc, seeds, 1.0).mean()
    assert 1e-3 * sc.size < floor < 0.02 * sc.size  # the scheme's own error, measured
    auto = _final_error(sc, "auto", seeds)
    hard = _final_error(sc, "hard", seeds)
    assert auto <= 2.5 * floor + 2e-4 * sc.size, (auto / sc.size, floor / sc.size)
    assert hard > 5 * auto, (hard / sc.size, auto / sc.size)


def test_maccormack_step_moves_a_linear_function_exactly():
    from isotrack.scenes.advected import _rotation, maccormack_step

    g = Grid((30, 30), (0, 0), (1, 1))
    x = g.points()
    a = np.array([0.3, -0.7])
    R = _rotation(0.02, 2)
    new = maccormack_step((x @ a).reshape(g.shape), g, R, (0.5, 0.5))
    pre = (x - 0.5) @ R + 0.5  # where each vertex came from
    inner = np.all((pre > 0.05) & (pre < 0.95), axis=1)
    np.testing.assert_allclose(new.ravel()[inner], (pre @ a)[inner], atol=1e-12)


def test_mesh_sdf_under_rigid_rotation():
    """Spot's signed distance at 40^3, 11 frames: 0.23% of the diagonal by default, 1.25%
    with the paper's hard constraint and centred differences (measured)."""
    from importlib.resources import files

    from isotrack.io.mesh import load_mesh
    from isotrack.scenes.motions import mesh_scene

    mesh = load_mesh(files("isotrack") / "data" / "spot_triangulated.obj")
    sc = mesh_scene(mesh, "rotate", grid=40, frames=11)
    seeds = sc.seeds(0)[::10]
    auto = _final_error(sc, "auto", seeds) / sc.size
    assert auto < 0.005, auto
    sc.levelset.kink_gradients = False
    hard = _final_error(sc, "hard", seeds) / sc.size
    assert hard > 0.008 and hard > 4 * auto, (hard, auto)


def test_five_frame_time_derivative_weights():
    from isotrack.core.levelset import _derivative_weights

    c = _derivative_weights(0.1 * np.arange(-2, 3), 0.0)
    np.testing.assert_allclose(c * 0.1 * 12, [1, -8, 0, 8, -1], atol=1e-12)
    t = np.array([0.0, 0.1, 0.3, 0.35, 0.6])  # uneven steps: exact on quartics
    f = lambda s: 2 - s + 3 * s**2 - s**3 + 0.5 * s**4  # noqa: E731
    np.testing.assert_allclose(_derivative_weights(t, 0.3) @ f(t),
                               -1 + 6 * 0.3 - 3 * 0.09 + 2 * 0.027, atol=1e-10)


def test_rotation_speeds_lose_the_three_frame_bias():
    """Values only, 0.04 rad a frame: the three-frame dF/dt of a rotating ellipse is 1.1e-3
    wrong in RMS about its surface (measured), the five-frame one 1.4e-6."""
    times = 0.04 * np.arange(7)
    g, _, v, gr, d = _rotating_ellipse_at(times, 80)
    ls = SampledLevelSet(v, times, g)
    near = np.flatnonzero(np.abs(v[3]).ravel() < 0.3)
    got = ls.vertex_data(g, times[3], near)[2]
    want = d[3].ravel()[near]
    err = np.sqrt(np.mean((got - want) ** 2) / np.mean(want**2))
    assert err < 2e-4, err
    three = ls.vertex_data(g, times[1], near)[2]  # next to the first frame: three frames
    want1 = d[1].ravel()[near]
    assert np.sqrt(np.mean((three - want1) ** 2) / np.mean(want1**2)) > 5e-4


def test_a_kink_in_time_keeps_three_frames():
    """Where five frames straddle a kink in time, the three-frame derivative stays."""
    g = Grid((3, 3), (0, 0), (1, 1))
    times = np.arange(7.0)
    kink = np.abs(times - 1.5)[:, None, None] * np.ones((7, 3, 3))  # kink between frames 1, 2
    smooth = (0.3 * times**3 + 100 * times)[:, None, None] * np.ones((7, 3, 3))
    for vals in (kink, smooth):
        ls = SampledLevelSet(vals, times, g)
        got = ls.vertex_data(g, 3.0, np.array([4]))[2][0]
        f = vals[:, 1, 1]
        if vals is kink:
            assert got == pytest.approx(0.5 * (f[4] - f[2]))  # not (f1 - 8 f2 + 8 f4 - f5) / 12
        else:
            assert got == pytest.approx(0.9 * 9.0 + 100)  # exact (three frames: 108.4)


def test_a_kink_between_two_frames_takes_the_one_sided_difference():
    """A kink of F passing a vertex between two of the three frames (a medial axis swept
    over it): dF/dt from the smoother side, exact for the slope before it, where the centred
    difference mixes the slopes before and after (here 2 instead of 1); uneven steps too."""
    g = Grid((3, 3), (0, 0), (1, 1))
    for times in (np.arange(7.0), np.array([0.0, 0.7, 1.5, 2.0, 3.1, 4.0, 5.2])):
        tk = 0.5 * (times[3] + times[4])  # the kink, between frames 3 and 4
        f = np.where(times < tk, times, tk + 5 * (times - tk))
        ls = SampledLevelSet(f[:, None, None] * np.ones((7, 3, 3)), times, g)
        assert ls.vertex_data(g, times[3], np.array([4]))[2][0] == pytest.approx(1.0)
        assert ls.vertex_data(g, times[4], np.array([4]))[2][0] == pytest.approx(5.0)


def test_the_ends_time_derivative_is_second_order_where_smooth_else_two_frames():
    """At the first and last frames dF/dt is one-sided on three frames (exact on quadratics
    in time, uneven steps too) where it agrees with the four-frame one, else on two: a
    kink in time next to the end keeps the two-frame difference. Values only, 0.04 rad a
    frame: the rotating ellipse's dF/dt about its surface at the first and last frames is
    5.0e-2 and 4.9e-2 wrong in RMS with two frames (first order), 2.1e-3 and 6.3e-3 with
    this rule (measured)."""
    g = Grid((3, 3), (0, 0), (1, 1))
    times = np.array([0.0, 0.1, 0.35, 0.5, 0.9])
    f = 1.0 + 2 * times - 3 * times**2
    ls = SampledLevelSet(f[:, None, None] * np.ones((5, 3, 3)), times, g)
    ends = [ls.vertex_data(g, times[k], np.array([4]))[2][0] for k in (0, 4)]
    np.testing.assert_allclose(ends, [2.0, 2 - 6 * 0.9], atol=1e-12)
    kink = np.abs(times - 0.2)  # a kink between frames 1 and 2: two frames at the start
    ls = SampledLevelSet(kink[:, None, None] * np.ones((5, 3, 3)), times, g)
    got = ls.vertex_data(g, 0.0, np.array([4]))[2][0]
    assert got == pytest.approx((kink[1] - kink[0]) / 0.1)
    times = 0.04 * np.arange(5)
    g, _, v, _, d = _rotating_ellipse_at(times, 80)
    ls = SampledLevelSet(v, times, g)
    for k, j in ((0, 1), (4, 3)):
        near = np.flatnonzero(np.abs(v[k]).ravel() < 0.3)
        want = d[k].ravel()[near]
        got = ls.vertex_data(g, times[k], near)[2]
        two = (v[j] - v[k]).ravel()[near] / (times[j] - times[k])
        err, err2 = (np.sqrt(np.mean((e - want) ** 2) / np.mean(want**2)) for e in (got, two))
        assert err < 0.25 * err2, (err, err2)


def test_advected_ellipse_reaches_the_surface_floor():
    """The MacCormack-advected ellipse at 120^2, 26 frames (0.04 rad a frame): the
    three-frame normal speeds made the rotation lag, 0.101 % of the size against a target
    of 0.088 % (2.5 x floor + 2e-4); five frames: 0.035 % (measured)."""
    from isotrack.scenes.advected import advected_scene, surface_floor

    sc = advected_scene("ellipse", grid=120, frames=26)
    seeds = sc.seeds(60)
    floor = surface_floor(sc, seeds, 1.0).mean() / sc.size
    err = _final_error(sc, "auto", seeds) / sc.size
    assert err <= 2.5 * floor + 2e-4, (err, floor)
    assert err < 6e-4, err


def test_motion_floor_sees_a_surface_that_lags_along_itself():
    """Frames of an ellipse's exact distance turning 0.99 of the way that the scene's
    truth says: the motion floor is where the frames' own rotation takes the points (1 %
    of the angle at each point's radius, to the sampling's error), which the surface floor
    sees only in part (its normal part)."""
    from isotrack.scenes.advected import motion_floor, surface_floor
    from isotrack.scenes.registry import Scene

    g = Grid((120, 120), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    c, a, b = np.array([0.5, 0.5]), 0.3, 0.15

    def rot(th):
        return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def ellipse(th):  # its implicit function, near a distance close to the surface
        p = np.stack([X - c[0], Y - c[1]], -1) @ rot(th)
        return 0.15 * (np.hypot(p[..., 0] / a, p[..., 1] / b) - 1)

    times = np.linspace(0.0, 1.0, 3)
    ls = SampledLevelSet(np.stack([ellipse(0.99 * t) for t in times]), times, g)
    sc = Scene(name="lagging", description="", levelset=ls, grid=g, times=times, size=0.6,
               rigid=True, _truth=lambda x0, t: (np.asarray(x0) - c) @ rot(t).T + c)
    th = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    x0 = c + np.stack([a * np.cos(th), b * np.sin(th)], 1)
    want = np.linalg.norm((x0 - c) @ (rot(0.99) - rot(1.0)).T, axis=1)
    got = motion_floor(sc, x0, 1.0)
    np.testing.assert_allclose(got, want, atol=2e-2 * want.max())
    assert surface_floor(sc, x0, 1.0).mean() < 0.7 * got.mean()
    with pytest.raises(ValueError, match="rigidly"):
        motion_floor(Scene(name="shear", description="", levelset=ls, grid=g, times=times,
                           size=0.6), x0, 1.0)


def test_values_only_rotating_ellipsoid_keeps_its_accuracy():
    """make-scene's rotating ellipsoid, values only (48^3, 26 frames): the default ends at
    2.3e-3 of the size (measured; 3.1e-3 with the hard constraint). The constraint's normals
    averaged over each stencil (:func:`~isotrack.core.robust.smoothed_normals`) made it
    1.2e-2, which is why the default leaves them as they are."""
    from isotrack import scenes

    sc = scenes.get("ellipsoid-rotate", grid=48, frames=26)
    ls = sc.levelset.sample(sc.grid, sc.times)
    seeds = sc.seeds(60)
    res = Tracker(ls).track(seeds)
    err = np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], 1.0), axis=1).mean()
    assert err < 4e-3 * sc.size, err / sc.size


def test_smoothed_normals_stay_on_their_side_of_a_kink():
    from isotrack.core.robust import smoothed_normals

    a = 0.1
    n = np.array([[1.0, 0.0], [np.cos(a), np.sin(a)], [0.0, 1.0]])  # 2 across a kink from 1
    nbr = np.array([[0, 1, -1], [1, 0, 2], [2, 1, -1]])
    present = nbr >= 0
    got = smoothed_normals(n, nbr, present)
    np.testing.assert_allclose(got[0], [np.cos(a / 2), np.sin(a / 2)], atol=1e-12)
    np.testing.assert_allclose(got[1], [np.cos(a / 2), np.sin(a / 2)], atol=1e-12)
    np.testing.assert_allclose(got[2], [0.0, 1.0], atol=1e-12)


def _square_errors(grid, frames, seeds=40, **options):
    from isotrack import scenes

    sc = scenes.get("square-rotate", grid=grid, frames=frames)
    res = Tracker(sc.levelset, sc.grid, **options).track(sc.seeds(seeds), sc.times)
    assert res.alive[-1].all()
    return np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], 1.0),
                          axis=1) / sc.size


def test_piecewise_linear_speeds_are_not_taken_for_clean_data():
    """The rotating square's sampled distance (Fig. 15): on its sides the normal speeds are
    linear, so that the neighbour test finds no noise at most vertices; the noise floor
    (``SPEED_NOISE_FLOOR``) keeps the robust constraint for the tenth that the diagonals and
    corners spoil. Measured at 100^2: 6.2 % of the size at 51 frames without the floor (the
    exact constraint took every vertex, and the square turned 16 % too fast), 0.10 % with."""
    err = _square_errors(100, 51)
    assert err.mean() < 3e-3, err.mean()


def test_projection_slack_keeps_more_frames_from_walking_points_along_the_surface():
    """The integrator carries on from within SLACK_CELLS of the projected point, not from
    the projected point itself: projecting it every step walks it along the surface where
    the sampled gradient is wrong (the square's corners), more with more frames. Measured
    at 100^2 with second-order gradients, mean final error: 0.17 % / 0.40 % at 51 / 101
    frames projecting every step, 0.099 % / 0.105 % with the slack."""
    e51, e101 = (_square_errors(100, n, gradient_order=2) for n in (51, 101))
    assert e101.mean() <= 1.25 * e51.mean(), (e51.mean(), e101.mean())
    paper = _square_errors(100, 101, slack=0.0, gradient_order=2)
    assert paper.mean() > 2 * e101.mean(), (paper.mean(), e101.mean())


def test_fourth_order_gradients_where_they_fit_the_motion_better():
    """The square's exact samples (Fig. 15): the fourth-order gradients' normals fit the
    rigid motion better than the centred ones on most frames, ``gradient_order="auto"``
    takes them there, and their directions walk points along the sides far less.
    Measured at 100^2, 101 frames, mean final error: projecting every step (slack 0)
    0.080 % with second-order gradients, 0.029 % by default; with the slack 0.027 % and
    0.024 %."""
    walk2 = _square_errors(100, 101, slack=0.0, gradient_order=2).mean()
    walk = _square_errors(100, 101, slack=0.0).mean()
    assert walk < 0.5 * walk2, (walk, walk2)
    second = _square_errors(100, 101, gradient_order=2).mean()
    auto = _square_errors(100, 101).mean()
    assert auto < second, (auto, second)


def test_rigid_consistency_is_zero_for_a_rigid_motion_and_grows_with_wrong_normals(rng):
    from isotrack.core.robust import rigid_consistency

    x = rng.normal(size=(500, 3))
    n = rng.normal(size=(500, 3))
    w, u = np.array([0.3, -1.0, 0.5]), np.array([0.1, 0.2, -0.4])
    v = np.cross(w, x) + u
    dt = -np.einsum("nd,nd->n", v, n)  # -F_t = grad F . v with grad F = n (any length)
    assert rigid_consistency(x, n, dt) < 1e-12
    tilted = n + 0.05 * rng.normal(size=n.shape)
    assert rigid_consistency(x, tilted, dt) > 1e-3


def test_rigid_fit_serves_several_speeds_and_is_a_rigid_motion_in_2d(rng):
    """One RigidFit per gradient, fitted to several dF/dt (the sequence's choice): the
    misfits of rigid_consistency for each, to the last bit; a 2D rotation fits exactly,
    and vanishing gradients are left out (fewer than eight left: no fit)."""
    from isotrack.core.robust import RigidFit, rigid_consistency

    x = rng.normal(size=(400, 2))
    n = rng.normal(size=(400, 2))
    n[::9] = 0.0
    v = 0.7 * np.column_stack([-x[:, 1], x[:, 0]]) + np.array([0.2, -0.1])
    exact = -np.einsum("nd,nd->n", v, n)
    fit = RigidFit(x, n)
    assert fit.misfit(exact) < 1e-12 and fit.misfit(exact, rms=True) < 1e-12
    for dt in (exact + 0.01 * rng.normal(size=400), rng.normal(size=400)):
        for rms in (False, True):
            assert fit.misfit(dt, rms=rms) == rigid_consistency(x, n, dt, rms=rms) > 1e-4
    assert RigidFit(x[:7], n[:7] + 1.0).misfit(exact[:7]) == np.inf


def test_fourth_order_gradients_are_taken_for_exact_samples_not_for_solver_output():
    """``gradient_order="auto"``: make-scene's rotating ellipsoid sampled exactly (values
    only) takes the fourth-order gradients, on every frame, and its field comes out closer
    to the motion (40^3, 26 frames: 2.2e-4 against 6.9e-3 relative; with 11 frames, 0.31
    rad apart, the time differences' 7 % error hides the gradients' and the centred ones
    stay: median ratio of the misfits 0.997 against 0.34); MacCormack's advected ellipse, whose
    values carry the scheme's own second-order error, keeps the centred ones (measured at
    200^2: 0.036 % of the size with them, 0.088 % with the fourth-order ones)."""
    from isotrack import scenes
    from isotrack.core.parallel import pack_field, unpack_field
    from isotrack.scenes.advected import advected_scene

    sc = scenes.get("ellipsoid-rotate", grid=40, frames=26)
    ls = sc.levelset.sample(sc.grid, sc.times)
    errs = {}
    for order in ("auto", 2):
        f = Tracker(ls, gradient_order=order).field(0.5)
        V = sc.velocity(f.points, 0.5)
        errs[order] = np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V)
        assert f.gradient_order == (4 if order == "auto" else 2)
    assert errs["auto"] < 0.1 * errs[2], errs
    assert unpack_field(pack_field(f), sc.grid).gradient_order == 2
    f = Tracker(ls).field(0.5)
    assert unpack_field(pack_field(f), sc.grid).gradient_order == 4
    tr = Tracker(ls)
    assert tr.sequence_gradient_order() == 4
    res = tr.track(sc.seeds(10), sc.times[::5], scheduler="threads")
    assert res.stats["gradient_order"] == 4
    assert "fourth-order" in res.summary()
    assert Tracker(ls, gradient_order=2).sequence_gradient_order() == 2
    sc = scenes.get("ellipsoid-rotate", grid=40, frames=11)
    assert Tracker(sc.levelset.sample(sc.grid, sc.times)).sequence_gradient_order() == 2
    adv = advected_scene("ellipse", grid=100, frames=11)
    tr = Tracker(adv.levelset)
    assert tr.sequence_gradient_order() == 2
    assert tr.field(float(adv.times[5])).gradient_order == 2


def _ellipsoid_errors(grid, frames, **options):
    from isotrack import scenes

    sc = scenes.get("ellipsoid-rotate", grid=grid, frames=frames)
    res = Tracker(sc.levelset.sample(sc.grid, sc.times), **options).track(sc.seeds(60))
    return np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], 1.0),
                          axis=1).mean() / sc.size


def test_values_only_error_falls_as_the_grid_is_refined_and_with_more_frames():
    """make-scene's rotating ellipsoid, values only. With second-order gradients the mean
    final error falls with the grid at order 2.1 (measured 7.7e-3, 3.3e-3, 1.7e-3 of the
    size at 32^3, 48^3, 64^3 with 26 frames), but grows with the frames (2.2e-3 at 64^3
    with 51). The default takes fourth-order gradients on these exact samples
    (``gradient_order="auto"``, one order for the sequence): 7.5e-4, 4.0e-4, 3.7e-4 with
    26 frames, where the time differences' error is the floor, and 5.6e-4, 2.5e-4, 1.5e-4
    with 51. (Chosen frame by frame, the orders mixed at 64^3 with 26 frames, where the
    misfit ratios hover about 0.85, and it ended at 9.6e-4, above 48^3's.)"""
    hs = np.log([1 / 31, 1 / 47, 1 / 63])
    second = [_ellipsoid_errors(g, 26, gradient_order=2) for g in (32, 48, 64)]
    assert second[0] > second[1] > second[2], second
    assert np.polyfit(hs, np.log(second), 1)[0] > 1.5, second
    auto = [_ellipsoid_errors(g, 26) for g in (32, 48, 64)]
    assert auto[0] > auto[1] > auto[2], auto
    assert all(a < 0.8 * b for a, b in zip(auto, second)), (auto, second)
    assert _ellipsoid_errors(48, 51) < 0.75 * auto[1]


def test_speed_noise_of_linear_speeds_is_the_floor():
    """Linear speeds differ from their neighbours' mean by zero (a polygon's sides turning):
    the noise level is then the floor, SPEED_NOISE_FLOOR times the RMS speed, not zero."""
    from isotrack.core.robust import SPEED_NOISE_FLOOR, speed_noise

    s = np.linspace(-1.0, 1.0, 11)
    nbr = np.stack([np.arange(11) - 1, np.arange(11), np.arange(11) + 1], axis=1)
    present = (nbr >= 0) & (nbr < 11)
    nbr = np.where(present, nbr, -1)
    inner = speed_noise(s, nbr, present)
    assert inner == pytest.approx(SPEED_NOISE_FLOOR * np.sqrt(np.mean(s**2)))
    rng = np.random.default_rng(0)
    noisy = s + 0.1 * rng.standard_normal(11)
    assert speed_noise(noisy, nbr, present) > 10 * inner


def test_a_robust_solve_that_gives_way_leaves_k_as_it_was():
    """Written into K's own blocks (overwrite=True), the penalty is taken out again where the
    exact constraint takes over, which reads its reduced system from the same K."""
    from isotrack import scenes
    from isotrack.core.killing import band_stiffness, lumped_mass
    from isotrack.core.robust import robust_solve

    sc = scenes.get("ellipse-shear", grid=60, frames=5)
    ls = sc.levelset.sample(sc.grid, sc.times)
    band = Tracker(ls).band(sc.times[2])
    K, _, _ = band_stiffness(band)
    before = K.blocks.copy()
    normals = band.grad / np.linalg.norm(band.grad, axis=1)[:, None]
    speed = -band.dt / np.linalg.norm(band.grad, axis=1)
    calls = []

    def first(A, rhs):  # a first solution far from the speeds: give way at once
        calls.append(np.shares_memory(A.blocks, K.blocks))
        return np.zeros(len(rhs))

    V, _, _ = robust_solve(K, normals, speed, lumped_mass(band), 1e3, None, noise=1e-9,
                           first=first, overwrite=True)
    assert V is None and calls == [True]  # the penalty was written into K's blocks ...
    assert np.array_equal(K.blocks, before)  # ... and taken out


def test_exact_constraint_after_the_robust_one_reads_k_to_round_off(monkeypatch):
    """Non-rigid sampled frames (a shear): the robust constraint gives way, and the exact
    one's reduced system is read from its K; the fields are those assembled afresh."""
    from isotrack import scenes

    sc = scenes.get("ellipsoid-shear", grid=30, frames=5)
    ls = sc.levelset.sample(sc.grid, sc.times)
    new = [Tracker(ls).field(t) for t in sc.times[1:4]]
    orig, gave_way = Tracker._robust_field, []

    def afresh(self, *args):  # the stiffness dropped: the exact system from the simplices
        out = orig(self, *args)
        if isinstance(out, tuple):
            gave_way.append(True)
            return None
        return out

    monkeypatch.setattr(Tracker, "_robust_field", afresh)
    old = [Tracker(ls).field(t) for t in sc.times[1:4]]
    assert gave_way  # the case is the one meant
    for f, g in zip(new, old):
        scale = np.abs(g.vertex_values).max()
        np.testing.assert_allclose(f.vertex_values, g.vertex_values, rtol=0, atol=1e-10 * scale)


def test_speed_noise_sums_are_numpys_float_for_float():
    """speed_noise's neighbour sums come from one compiled pass
    (:func:`isotrack.core._kernels.neighbour_sums`): numpy's row sums of the same terms,
    taken in row blocks of any size (the reference keeps its temporaries small at
    256^3), bit for bit, so the noise level is the float it was."""
    import isotrack.core.robust as R
    from isotrack import scenes
    from isotrack.core import _kernels as K
    from isotrack.core.killing import _band_graph

    sc = scenes.get("ellipsoid-shear", grid=40, frames=3)
    band = Tracker(sc.levelset, sc.grid).band(0.3)
    _, nbr, present = _band_graph(band)
    speed = np.random.default_rng(5).standard_normal(band.n_vertices)
    k, total = K.neighbour_sums(speed, nbr, present)
    for rows in (7, 1000, 10**9):
        k0, total0 = K.neighbour_sums_reference(speed, nbr, present, rows=rows)
        assert np.array_equal(k, k0) and np.array_equal(total, total0)
    whole = R.speed_noise(speed, nbr, present)
    assert whole > R.SPEED_NOISE_FLOOR * np.sqrt(np.mean(speed**2))  # not the floor


def test_a_shortened_smoothing_length_takes_a_preconditioner_of_its_own(monkeypatch):
    """Where the robust solve halves its smoothing length (the penalty 4 times larger), the
    two-level preconditioner is built again for the new matrix (``TwoLevel.refresh``):
    the sampled bar at 32^3 takes a third fewer cycles than with the first matrix's, and its
    fields are within the solver's tolerance of a solve to 1e-10 (rtol 1e-4: 1.4e-5 to
    4.4e-5 of the largest speed, measured; the stale preconditioner's 2.4e-4 to 2.6e-3)."""
    from isotrack import scenes
    from isotrack.core.solvers import twolevel as TL

    sc = scenes.get("bar", grid=32, frames=6)
    ls = sc.levelset.sample(sc.grid, sc.times)
    cycles, fields = {}, {}
    cycle, refresh = TL.TwoLevel.__call__, TL.TwoLevel.refresh
    for mode in ("refreshed", "stale"):
        count = {"cycles": 0, "refreshed": 0}

        def counted(self, r, count=count):
            count["cycles"] += 1
            return cycle(self, r)

        def refreshed(self, A, count=count, mode=mode):
            count["refreshed"] += 1
            if mode == "refreshed":
                refresh(self, A)

        monkeypatch.setattr(TL.TwoLevel, "__call__", counted)
        monkeypatch.setattr(TL.TwoLevel, "refresh", refreshed)
        tracker = Tracker(ls)
        fields[mode] = [tracker.field(t).vertex_values for t in sc.times[1:-1]]
        cycles[mode] = count
    assert cycles["refreshed"]["refreshed"] > 0  # the case is the one meant
    assert cycles["refreshed"]["cycles"] < 0.8 * cycles["stale"]["cycles"], cycles
    assert tracker.rtol == 1e-4
    monkeypatch.setattr(TL.TwoLevel, "refresh", refresh)
    tight = Tracker(ls, rtol=1e-10)
    for f, t in zip(fields["refreshed"], sc.times[1:-1]):
        g = tight.field(t).vertex_values
        assert np.abs(f - g).max() <= 3 * tracker.rtol * np.abs(g).max()
