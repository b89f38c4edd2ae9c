import sys

import numpy as np
import pytest

from isotrack import AnalyticLevelSet, Grid, InputError, SampledLevelSet, Tracker, scenes
from isotrack.core.levelset import fd_gradient_at, filtered_gradient_at


def _quadratic(x, t):
    return (x**2).sum(axis=1) * (1 + t) + x[:, 0] * t**2 - 0.3


def test_analytic_finite_differences_match_exact(rng):
    ls = AnalyticLevelSet(_quadratic, 3)
    x = rng.uniform(-1, 1, size=(50, 3))
    exact_g = 2 * x * 1.5
    exact_g[:, 0] += 0.25
    np.testing.assert_allclose(ls.gradient(x, 0.5), exact_g, atol=1e-8)
    np.testing.assert_allclose(ls.time_derivative(x, 0.5), (x**2).sum(1) + x[:, 0], atol=1e-8)


def test_analytic_output_shape_is_checked():
    ls = AnalyticLevelSet(lambda x, t: x, 2)
    with pytest.raises(ValueError, match=r"must return shape \(4,\)"):
        ls.values(np.zeros((4, 2)), 0.0)


def test_sampled_fd_gradient_is_second_order_inside():
    errs = []
    for n in (21, 41, 81):
        g = Grid((n, n), (0, 0), (1, 1))
        X, Y = g.meshgrid()
        v = np.sin(3 * X) * np.cos(2 * Y)
        idx = np.flatnonzero(((X > 0.2) & (X < 0.8) & (Y > 0.2) & (Y < 0.8)).ravel())
        G = fd_gradient_at(v, idx, g)
        x = g.points(idx)
        ex = np.stack([3 * np.cos(3 * x[:, 0]) * np.cos(2 * x[:, 1]),
                       -2 * np.sin(3 * x[:, 0]) * np.sin(2 * x[:, 1])], 1)
        errs.append(np.abs(G - ex).max())
    order = np.log2(errs[0] / errs[1]), np.log2(errs[1] / errs[2])
    assert min(order) > 1.8, order  # first-order differences would give ~1


def test_filtered_gradient_keeps_linear_functions_and_averages_a_grid_pattern():
    """A Gaussian filter keeps a linear function (away from the faces) and damps a
    pattern of the grid's own period: what re-distanced frames carry in their normals."""
    g = Grid((60, 50), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    a = np.array([0.3, -0.7])
    lin = a[0] * X + a[1] * Y
    inner = np.flatnonzero(((X > 0.3) & (X < 0.7) & (Y > 0.3) & (Y < 0.7)).ravel())
    for cells in (1.0, 2.0):
        got = filtered_gradient_at(lin, inner, g, cells)
        np.testing.assert_allclose(got, np.broadcast_to(a, got.shape), atol=1e-12)
    wiggle = lin + 1e-3 * np.cos(np.pi * X / g.spacing[0] / 2)  # a period of 4 cells in x
    raw = fd_gradient_at(wiggle, inner, g, kinks=False)[:, 0] - a[0]
    smooth = filtered_gradient_at(wiggle, inner, g, 1.0)[:, 0] - a[0]
    # damped by the Gaussian's response at a period of 4 cells, exp(-pi^2 / 8) = 0.29
    assert np.abs(smooth).max() < 0.35 * np.abs(raw).max(), (smooth, raw)


def test_unbiased_filtered_gradient_has_no_filter_lean_on_quartics():
    """A Gaussian of ``s`` cells adds ``s^2 / 2 grad lap F`` to the gradient: on a
    distance function the change of curvature along the surface, which leans the filtered
    normals of re-distanced frames one way all round and turns a rigid fit too far (1 %
    on an ellipse at 80^2). ``unbiased=True`` takes that term off (estimated from a filter
    twice as wide): the gradient of a quartic is exact to the Gaussian's truncation, where
    the filter alone is off by the whole term."""
    from scipy.ndimage import gaussian_filter

    g = Grid((70, 60), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    F = X**4 - 2 * X**2 * Y**2 + 3 * Y**3 * X + X * Y
    exact = np.stack([4 * X**3 - 4 * X * Y**2 + 3 * Y**3 + Y,
                      -4 * X**2 * Y + 9 * Y**2 * X + X], -1).reshape(-1, 2)[inner := np.flatnonzero(
                          ((X > 0.3) & (X < 0.7) & (Y > 0.3) & (Y < 0.7)).ravel())]
    got = filtered_gradient_at(F, inner, g, 1.5, unbiased=True)
    lean = np.abs(filtered_gradient_at(F, inner, g, 1.5) - exact).max()
    assert lean > 1e-3 * np.abs(exact).max()  # the filter's term is there
    assert np.abs(got - exact).max() < 0.01 * lean
    # the same floats off a box as off the whole frame, and through the sequence
    ls = SampledLevelSet(F[None], np.zeros(1), g)
    wide = gaussian_filter(F, 3.0, mode="nearest")
    term = np.zeros_like(wide)  # second differences in cells: the grid's spacings differ
    term[1:-1, 1:-1] = (wide[2:, 1:-1] + wide[:-2, 1:-1] + wide[1:-1, 2:] + wide[1:-1, :-2]
                        - 4 * wide[1:-1, 1:-1])
    whole = (fd_gradient_at(gaussian_filter(F, 1.5, mode="nearest"), inner, g, kinks=False,
                            order=4)
             - 0.5 * 1.5**2 * fd_gradient_at(term, inner, g, kinks=False))
    np.testing.assert_allclose(got, whole, rtol=0, atol=1e-12)
    n = ls.vertex_filtered_normals(g, 0.0, inner, 1.5, unbiased=True)
    np.testing.assert_allclose(n, got / np.linalg.norm(got, axis=1)[:, None], atol=1e-12)



def test_filtered_normals_filter_only_the_box_they_read_and_give_the_same_floats():
    """The filter runs on the box of vertices the gradients read (plus the Gaussian's
    reach), not on the whole frame: the floats are those of the whole frame's filter, at
    vertices inside the grid and on its faces."""
    from scipy.ndimage import gaussian_filter

    g = Grid((30, 25), (0, 0), (1, 1))
    vals = np.random.default_rng(0).standard_normal((2,) + g.shape)
    ls = SampledLevelSet(vals, np.array([0.0, 1.0]), g)
    for index in (np.arange(g.n_vertices)[::7], np.array([40, 41, 65, 66, 90])):
        whole = [fd_gradient_at(gaussian_filter(v, 1.0, mode="nearest"), index, g, kinks=False)
                 for v in vals]
        np.testing.assert_array_equal(filtered_gradient_at(vals[0], index, g, 1.0), whole[0])
        G = 0.7 * whole[0] + 0.3 * whole[1]
        np.testing.assert_array_equal(ls.vertex_filtered_normals(g, 0.3, index, 1.0),
                                      G / np.linalg.norm(G, axis=1)[:, None])


def test_time_agreement_chooses_between_three_and_five_frames():
    """dF/dt of values exp(a t) sampled at a dt = 0.5: the three-frame difference is
    sinh(a dt) / (a dt) - 1 = 4.2 % too large, the five-frame one 0.2 % too small. The two
    disagree by more than the default 2 % (three frames are kept) and less than 20 %
    (``time_agreement=DT_SMOOTH_COARSE``: five frames)."""
    from isotrack.core.levelset import DT_SMOOTH_COARSE

    g = Grid((5, 5), (0, 0), (1, 1))
    X, _ = g.meshgrid()
    a, times = 2.0, np.linspace(0.0, 2.5, 11)
    ls = SampledLevelSet(np.stack([(X - 0.4) * np.exp(a * t) for t in times]), times, g)
    idx = np.arange(g.n_vertices)
    t = float(times[5])
    exact = a * (X.ravel() - 0.4) * np.exp(a * t)
    scale = np.abs(exact).max()
    default = ls.vertex_data(g, t, idx)[2]
    coarse = ls.vertex_data(g, t, idx, time_agreement=DT_SMOOTH_COARSE)[2]
    assert np.array_equal(coarse, ls.vertex_dt(g, t, idx, time_agreement=DT_SMOOTH_COARSE))
    np.testing.assert_allclose(np.abs(default - exact).max() / scale,
                               np.sinh(0.5) / 0.5 - 1, rtol=1e-6)  # three frames, 4.2 %
    assert np.abs(coarse - exact).max() / scale < 3e-3


def test_closest_point_normals_are_the_surfaces():
    """``vertex_filtered_normals(closest=True)``: the normal at each vertex's closest point
    on the surface. A plane's distance keeps its normal exactly; on a circle's distance
    whose values off the surface carry an error that grows with the distance (as fast
    marching's does, marching outward), the vertices' own normals turn with the error and
    the closest points' do not, since the surface and the values next to it are exact."""
    g = Grid((80, 80), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    a = np.array([0.6, -0.8])
    plane = SampledLevelSet((a[0] * X + a[1] * Y + 0.1)[None], np.zeros(1), g)
    near = np.flatnonzero((np.abs(plane.frame(0)) < 0.05).ravel() & (X > 0.2).ravel()
                          & (X < 0.8).ravel())
    n = plane.vertex_filtered_normals(g, 0.0, near, 1.0, closest=True)
    np.testing.assert_allclose(n, np.broadcast_to(a, n.shape), atol=1e-12)
    r = np.hypot(X - 0.5, Y - 0.5)
    d = r - 0.25
    noisy = d + 0.1 * d**2 * np.sin(40 * np.arctan2(Y - 0.5, X - 0.5))  # zero on the circle
    ls = SampledLevelSet(noisy[None], np.zeros(1), g)
    band = np.flatnonzero((np.abs(d) < 0.05).ravel())
    p = g.points(band) - 0.5
    exact = p / np.linalg.norm(p, axis=1)[:, None]

    def angle(n):
        return np.abs(n[:, 0] * exact[:, 1] - n[:, 1] * exact[:, 0]).max()

    at_vertex = angle(ls.vertex_filtered_normals(g, 0.0, band, 1.0))
    at_surface = angle(ls.vertex_filtered_normals(g, 0.0, band, 1.0, closest=True))
    assert at_surface < 0.25 * at_vertex, (at_surface, at_vertex)


def test_surface_speeds_are_the_surfaces_whatever_the_values_off_it():
    """``vertex_surface_speeds``: the displacement of each frame's zero set along the
    normal line, differentiated over five frames. A plane ``m . x = c(t)`` (c a quartic in
    time) whose values are scaled by a different factor every frame (as re-distancing
    changes the values off the surface, and not the surface): the surface's speed is
    ``c'(t)`` exactly, at every frame the ends included, while the values' own
    ``-F_t / |grad F|`` are off by the factors' change."""
    g = Grid((40, 40), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    m = np.array([0.6, 0.8])
    times = np.linspace(0.0, 1.0, 9)

    def c(t):
        return 0.3 + 0.2 * t - 0.1 * t**2 + 0.05 * t**3 + 0.02 * t**4

    def dc(t):
        return 0.2 - 0.2 * t + 0.15 * t**2 + 0.08 * t**3

    scale = 1.0 + 0.3 * np.random.default_rng(1).standard_normal(len(times))
    ls = SampledLevelSet(np.stack([a * (m[0] * X + m[1] * Y - c(t))
                                   for a, t in zip(scale, times)]), times, g)
    for t in times[[0, 1, 4, 7, 8]]:
        near = np.flatnonzero(((np.abs(m[0] * X + m[1] * Y - c(t)) < 0.08) & (X > 0.15)
                               & (X < 0.85) & (Y > 0.15) & (Y < 0.85)).ravel())
        n = np.broadcast_to(m, (len(near), 2))
        speed, found = ls.vertex_surface_speeds(g, t, near, n)
        assert found.all()
        np.testing.assert_allclose(speed, dc(t), rtol=0, atol=1e-10)
        F, G, D = ls.vertex_data(g, t, near)
        off = np.abs(-D / np.linalg.norm(G, axis=1) - dc(t)).max()
        assert off > 0.01, off  # the values' differences follow the scale factors
    # lines along the plane, off it, meet no surface: not found
    off = np.flatnonzero((np.abs(m[0] * X + m[1] * Y - c(0.5) - 0.1) < 0.03).ravel())
    along = np.broadcast_to([0.8, -0.6], (len(off), 2))
    _, found = ls.vertex_surface_speeds(g, 0.5, off, along)
    assert len(off) and not found.any()


def test_dense_sequences_fit_the_surface_speeds_over_nine_frames():
    """From DENSE_FROM frames the surface speeds come from a least-squares cubic over nine
    frames: exact for a cubic motion (ends included), and a zero set that jitters from frame
    to frame (as fast marching's) gives speeds several times less noisy than five frames'
    interpolating quartic, whose noise grows as the frames get denser."""
    import isotrack.core.levelset as LS
    from isotrack.core.levelset import _derivative_weights, _fitted_derivative_weights

    t9 = np.linspace(0.0, 0.8, 9)
    for at in (t9[4], t9[0], t9[2]):  # centred, at the end, shifted
        c = _fitted_derivative_weights(t9, at)
        assert c @ (1 - t9 + 2 * t9**2 - t9**3) == pytest.approx(-1 + 4 * at - 3 * at**2, abs=1e-9)
    # noise amplification (the sum of squared weights) against five frames' Fornberg weights
    assert np.sum(_fitted_derivative_weights(t9, t9[4]) ** 2) < 0.15 * np.sum(
        _derivative_weights(t9[2:7], t9[4]) ** 2)
    g = Grid((60, 60), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    m = np.array([0.6, 0.8])
    times = np.linspace(0.0, 1.0, LS.DENSE_FROM + 10)
    jitter = 2e-4 * np.random.default_rng(2).standard_normal(len(times))  # 1 % of a cell
    ls = SampledLevelSet(np.stack([m[0] * X + m[1] * Y - (0.3 + 0.2 * t + e)
                                   for t, e in zip(times, jitter)]), times, g)

    def errors():  # the speeds' error at the interior frames (RMS over the vertices)
        out = []
        for t in times[5:-5]:
            near = np.flatnonzero(((np.abs(m[0] * X + m[1] * Y - 0.3 - 0.2 * t) < 0.05)
                                   & (X > 0.15) & (X < 0.85) & (Y > 0.15) & (Y < 0.85)).ravel())
            speed, found = ls.vertex_surface_speeds(g, t, near, np.broadcast_to(m, (len(near), 2)))
            assert found.all()
            out.append(np.sqrt(np.mean((speed - 0.2) ** 2)))
        return np.sqrt(np.mean(np.square(out)))

    dense = errors()
    LS_DENSE, LS.DENSE_FROM = LS.DENSE_FROM, 10**6  # five frames, as sparser sequences take
    try:
        five = errors()
    finally:
        LS.DENSE_FROM = LS_DENSE
    assert dense < 0.5 * five, (dense, five)  # 0.36 expected: sqrt(0.114 / 0.90)


def test_fourth_order_gradient_is_exact_for_quartics_inside_and_second_order_at_the_faces():
    g = Grid((9, 8, 7), (0, -1, 0), (1, 1, 2))
    X, Y, Z = g.meshgrid()
    v = X**4 - 2 * X * Y**3 + Z**4 * Y + 0.5 * Z
    idx = np.arange(g.n_vertices)
    x = g.points(idx)
    exact = np.stack([4 * x[:, 0]**3 - 2 * x[:, 1]**3,
                      -6 * x[:, 0] * x[:, 1]**2 + x[:, 2]**4,
                      4 * x[:, 2]**3 * x[:, 1] + 0.5], 1)
    G4 = fd_gradient_at(v, idx, g, order=4)
    G2 = fd_gradient_at(v, idx, g)
    axis_inner = np.stack([(m >= 2) & (m <= n - 3)
                           for m, n in zip(np.unravel_index(idx, g.shape), g.shape)], 1)
    inner = axis_inner.all(axis=1)
    np.testing.assert_allclose(G4[inner], exact[inner], atol=1e-11)
    assert np.abs(G2[inner] - exact[inner]).max() > 1e-2  # second order is not exact
    np.testing.assert_array_equal(G4[~axis_inner], G2[~axis_inner])  # near the faces
    with pytest.raises(ValueError, match="order must be 2 or 4"):
        fd_gradient_at(v, idx, g, order=3)


def test_sampled_time_derivative_is_exact_for_quadratics_with_uneven_steps():
    g = Grid((5, 5), (0, 0), (1, 1))
    times = np.array([0.0, 0.1, 0.35, 0.5])
    X, Y = g.meshgrid()
    v = np.stack([X + 2 * t * Y + t**2 for t in times])
    ls = SampledLevelSet(v, times, g)
    idx = np.arange(25)
    _, _, D = ls.vertex_data(g, 0.35, idx)
    np.testing.assert_allclose(D, 2 * Y.ravel() + 2 * 0.35, atol=1e-12)
    _, G, _ = ls.vertex_data(g, 0.1, idx)
    np.testing.assert_allclose(G[:, 0], 1.0, atol=1e-12)


def test_sampled_interpolation_is_exact_for_linear_functions(rng):
    g = Grid((6, 7, 5), (0, -1, 0), (1, 1, 2))
    times = np.array([0.0, 1.0])
    pts = g.points()
    a = np.array([0.3, -1.2, 0.7])
    v = np.stack([(pts @ a + t).reshape(g.shape) for t in times])
    ls = SampledLevelSet(v, times, g)
    x = rng.uniform(g.lower, g.upper, size=(40, 3))
    np.testing.assert_allclose(ls.values(x, 0.25), x @ a + 0.25, atol=1e-12)
    np.testing.assert_allclose(ls.gradient(x, 0.25), np.broadcast_to(a, x.shape), atol=1e-12)
    np.testing.assert_allclose(ls.time_derivative(x, 0.7), 1.0, atol=1e-12)


def test_sampled_validation():
    g = Grid((4, 4), (0, 0), (1, 1))
    v = np.zeros((2, 4, 4))
    with pytest.raises(InputError, match="has shape"):
        SampledLevelSet(np.zeros((2, 4, 5)), [0.0, 1.0], g)
    with pytest.raises(InputError, match="3 dimensions"):
        SampledLevelSet(np.zeros((2, 16)), [0.0, 1.0], g)
    with pytest.raises(InputError, match="strictly increasing"):
        SampledLevelSet(v, [1.0, 1.0], g)
    bad = v.copy()
    bad[1, 2, 3] = np.nan
    with pytest.raises(InputError, match=r"NaN or Inf values \(first at index \(1, 2, 3\)\)"):
        SampledLevelSet(bad, [0.0, 1.0], g)
    with pytest.raises(InputError, match="'dt' has shape"):
        SampledLevelSet(v, [0.0, 1.0], g, dt=np.zeros((2, 4)))
    with pytest.raises(InputError, match="'grad' has shape"):
        SampledLevelSet(v, [0.0, 1.0], g, grad=np.zeros((2, 4, 4)))


def test_value_and_gradient_are_values_and_gradient_from_one_stencil(rng):
    from isotrack import scenes

    sc = scenes.get("ellipsoid-rotate", grid=20, frames=5)
    seq = sc.levelset.sample(sc.grid, sc.times)
    x = rng.uniform(sc.grid.lower, sc.grid.upper, size=(200, 3))
    for t in (sc.times[1], 0.5 * (sc.times[1] + sc.times[2])):  # a frame, between two
        F, g = seq.value_and_gradient(x, t)
        np.testing.assert_array_equal(F, seq.values(x, t))  # the same floats
        np.testing.assert_array_equal(g, seq.gradient(x, t))
    F, g = sc.levelset.value_and_gradient(x, 0.3)  # analytic: the two calls
    np.testing.assert_array_equal(g, sc.levelset.gradient(x, 0.3))


def _slab(n):
    """Signed distance of the slab |y - 0.5| <= 0.2: a kink (medial axis) at y = 0.5."""
    g = Grid((n, n), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    return g, np.abs(Y - 0.5) - 0.2 + 0.0 * X, Y


def test_fd_gradient_takes_the_smooth_side_at_a_kink():
    g, v, Y = _slab(40)  # h = 1/39: the kink y = 0.5 lies between two rows of vertices
    near = np.flatnonzero(np.abs(Y.ravel() - 0.5) < 1.5 / 39)  # their stencils straddle it
    exact = np.sign(Y.ravel()[near] - 0.5)
    central = fd_gradient_at(v, near, g, kinks=False)[:, 1]
    onesided = fd_gradient_at(v, near, g)[:, 1]
    assert np.abs(central - exact).max() > 0.4  # the centred stencil straddles the kink
    np.testing.assert_allclose(onesided, exact, atol=1e-12)


@pytest.mark.parametrize("rough", [False, True])
def test_fd_gradient_keeps_the_centred_difference_where_both_sides_are_rough(rough):
    """The kink test's third condition: the smoother side must pass as smooth itself.
    Along y at the middle vertex: first differences 1 and -0.3 (a kink: centred second
    difference 1.3, over four times the sides'), one-sided second differences 0.2 (smooth
    beside a slope of 1: the second-order one-sided difference is taken) or 0.3 (above
    KINK_SLOPE = 0.25 times the slope: both sides rough, the centred one stays)."""
    side = 0.3 if rough else 0.2
    column = np.zeros(9)
    # f_-2 ... f_2 about j = 4; the forward side a little rougher than the backward one
    column[2:7] = [-2.0 - side, -1.0, 0.0, -0.3, -0.55 + side]
    g = Grid((5, 9), (0, 0), (1, 1))
    h = g.spacing[1]
    v = np.broadcast_to(column, (5, 9)).copy()
    mid = np.ravel_multi_index((2, 4), g.shape)
    got = fd_gradient_at(v, np.array([mid]), g)[0, 1]
    centred = (-0.3 + 1.0) / (2 * h)
    backward = (3 * 0.0 + 4 * 1.0 - 2.0 - side) / (2 * h)  # (3 f_0 - 4 f_-1 + f_-2) / 2h
    assert got == pytest.approx(centred if rough else backward, rel=1e-12)
    assert abs(backward - centred) > 0.4 / h  # the two differ: the test can fail


def test_fd_gradient_is_centred_on_smooth_data():
    g = Grid((61, 61), (0, 0), (1, 1))
    X, Y = g.meshgrid()
    v = np.hypot(X - 0.5, Y - 0.45) - 0.3  # kink only at the centre
    far = np.flatnonzero(np.hypot(X - 0.5, Y - 0.45).ravel() > 4 / 60)
    np.testing.assert_array_equal(fd_gradient_at(v, far, g), fd_gradient_at(v, far, g,
                                                                             kinks=False))


def _mapped_rss(path) -> int:
    """Resident bytes of this process's mappings of ``path`` (Linux /proc/self/smaps)."""
    total, mine = 0, False
    with open("/proc/self/smaps") as fh:
        for line in fh:
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5:  # a mapping's first line
                mine = len(head) >= 6 and head[-1] == str(path)
            elif mine and head[:1] == ["Rss:"]:
                total += int(head[1]) * 1024
    return total


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps")
def test_frames_read_from_a_mapped_file_leave_no_pages_resident(tmp_path, monkeypatch):
    """A sequence file's frames are read through a memory map; the pages read (the check at
    load, each frame) are given back, so memory does not grow with the file (6 frames of
    64^3: 12.6 MB)."""
    import isotrack.core.levelset as L
    from isotrack.io import load_sequence, save_sequence

    sc = scenes.get("ellipsoid-rotate", grid=64, frames=6)
    save_sequence(tmp_path / "s.npz", sc.levelset.sample(sc.grid, sc.times))
    path = (tmp_path / "s.npz").resolve()
    ls = load_sequence(path)
    assert isinstance(ls._values, np.memmap)
    for k in range(6):
        ls.frame(k)
    assert _mapped_rss(path) <= 64 * 1024
    monkeypatch.setattr(L, "release_pages", lambda part: None)  # the test can fail
    kept = load_sequence(path)
    for k in range(6):
        kept.frame(k)
    assert _mapped_rss(path) > 10 * 2**20
    np.testing.assert_array_equal(kept.frame(3), ls.frame(3))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps")
def test_a_mapped_frame_is_read_a_part_at_a_time(tmp_path, monkeypatch):
    """While a frame is copied off the file, no more of the file is resident than a part of
    READ_CHUNK bytes (and the system's read-ahead, up to a 2 MiB page on either side): a
    16 MiB frame read 4 MiB at a time; read whole, the frame's 16 MiB were. The same
    floats either way."""
    import isotrack.core.levelset as L
    from isotrack.io import load_sequence, save_sequence

    sc = scenes.get("ellipsoid-rotate", grid=128, frames=3)
    save_sequence(tmp_path / "s.npz", sc.levelset.sample(sc.grid, sc.times))
    path = (tmp_path / "s.npz").resolve()
    release, seen = L.release_pages, []

    def watched(part):  # the file's resident pages just before each part is given back
        seen.append(_mapped_rss(path))
        release(part)

    monkeypatch.setattr(L, "release_pages", watched)
    monkeypatch.setattr(L, "READ_CHUNK", 4 * 2**20)
    ls = load_sequence(path)
    seen.clear()  # (the check at load reads frame by frame, as before)
    got = ls.frame(1)
    assert len(seen) == 4 and max(seen) <= 8 * 2**20, seen
    monkeypatch.setattr(L, "READ_CHUNK", 2**30)
    again = load_sequence(path)
    seen.clear()
    whole = again.frame(1)
    assert len(seen) == 1 and max(seen) >= 16 * 2**20, seen
    assert np.array_equal(got, whole)
    np.testing.assert_array_equal(got, sc.levelset.sample(sc.grid, sc.times).frame(1))


def test_frames_kept_in_memory_are_bounded_in_bytes(monkeypatch):
    """Large frames: two kept (not six); the fields are the same floats."""
    import isotrack.core.levelset as L

    sc = scenes.get("ellipse-rotate", grid=60, frames=8)
    full = sc.levelset.sample(sc.grid, sc.times)
    a = Tracker(full).track(sc.seeds(20))
    assert len(full._cache) == 6
    monkeypatch.setattr(L, "FRAME_CACHE_BYTES", 1)
    small = sc.levelset.sample(sc.grid, sc.times)
    b = Tracker(small).track(sc.seeds(20))
    assert len(small._cache) == 2
    assert np.array_equal(a.positions, b.positions)


def test_grid_values_on_a_frame_are_the_frame_read_only():
    """On a frame, grid values are that frame's array, not a copy (134 MB at 256^3), and
    cannot be written; between frames, the blend is a new array."""
    sc = scenes.get("ellipse-rotate", grid=40, frames=5)
    ls = sc.levelset.sample(sc.grid, sc.times)
    v = ls.grid_values(sc.grid, sc.times[2])
    assert np.shares_memory(v, ls.frame(2)) and not v.flags.writeable
    assert np.array_equal(v, ls.frame(2))
    with pytest.raises(ValueError):
        v[0, 0] = 1.0
    mid = ls.grid_values(sc.grid, 0.5 * (sc.times[2] + sc.times[3]))
    assert mid.flags.writeable and np.allclose(mid, 0.5 * (ls.frame(2) + ls.frame(3)))


def test_points_gather_the_vertices_of_large_mapped_frames(tmp_path, monkeypatch):
    """Frames too large for the cache to hold five: values and gradients at points (the
    points' steps) gather their vertices off the file, with no whole frame read, and give
    the same floats. Such frames are not cached; one still held (by a field) is found, not
    read again."""
    import isotrack.core.levelset as L
    from isotrack.io import load_sequence, save_sequence

    sc = scenes.get("ellipse-rotate", grid=60, frames=8)
    save_sequence(tmp_path / "s.npz", sc.levelset.sample(sc.grid, sc.times))
    ls = load_sequence(tmp_path / "s.npz")
    x = sc.seeds(30)
    t = 0.5 * (sc.times[3] + sc.times[4])

    def at_points(seq):
        (F, G), F2, G4 = seq.value_and_gradient(x, t), seq.values(x, t), seq.gradient(x, t,
                                                                                   order=4)
        return np.hstack([F[:, None], G, F2[:, None], G4])

    want = at_points(ls)
    monkeypatch.setattr(L, "FRAME_CACHE_BYTES", 1)
    big = load_sequence(tmp_path / "s.npz")
    reads = []
    read = L._read_released
    monkeypatch.setattr(L, "_read_released", lambda v: reads.append(1) or read(v))
    assert np.array_equal(at_points(big), want) and reads == []
    f3, f4 = big.frame(3), big.frame(4)  # such frames are not cached: found while held
    assert list(big._cache) == [] and big.frame(3) is f3 and len(reads) == 2
    assert np.array_equal(at_points(big), want) and len(reads) == 2
    del f3, f4
    big.frame(3)  # held nowhere now: read again
    assert len(reads) == 3
    v = big.grid_values(sc.grid, sc.times[5])  # a read-only view: it holds the frame
    assert big._gather_source(5)[1] is None and big.frame(5) is v.base and len(reads) == 4


def test_time_derivatives_of_large_mapped_frames_read_their_vertices_alone(tmp_path,
                                                                           monkeypatch):
    """Frames too large for the cache to hold five: a time derivative reads the other
    frames' values at its vertices from the file, not whole frames (the same floats; the
    tracks too)."""
    import isotrack.core.levelset as L
    from isotrack.io import load_sequence, save_sequence

    sc = scenes.get("ellipse-rotate", grid=60, frames=8)
    save_sequence(tmp_path / "s.npz", sc.levelset.sample(sc.grid, sc.times))
    ls = load_sequence(tmp_path / "s.npz")
    assert isinstance(ls._values, np.memmap)
    idx = np.flatnonzero(np.abs(ls.frame(3).reshape(-1)) < 0.05)
    want = {k: ls.vertex_dt(sc.grid, sc.times[k], idx) for k in (0, 3, 7)}
    a = Tracker(ls).track(sc.seeds(20))
    monkeypatch.setattr(L, "FRAME_CACHE_BYTES", 1)
    big = load_sequence(tmp_path / "s.npz")
    read = []
    frame = big.frame
    monkeypatch.setattr(big, "frame", lambda k: read.append(int(k)) or frame(k))
    for k, d in want.items():
        assert np.array_equal(big.vertex_dt(sc.grid, sc.times[k], idx), d)
    assert read == []  # five (or four) frames at each time, none read whole
    monkeypatch.setattr(big, "frame", frame)
    assert np.array_equal(Tracker(big).track(sc.seeds(20)).positions, a.positions)


def test_vertex_gradient_is_vertex_data_s_gradient():
    """grad F alone (the exact fallback's second band) is vertex_data's, float for float."""
    sc = scenes.get("ellipse-rotate", grid=50, frames=6)
    ls = sc.levelset.sample(sc.grid, sc.times)
    idx = np.arange(0, sc.grid.n_vertices, 7)
    for t in (sc.times[2], 0.5 * (sc.times[2] + sc.times[3])):
        for kinks in (None, False):
            _, G, _ = ls.vertex_data(sc.grid, t, idx, kinks=kinks)
            assert np.array_equal(ls.vertex_gradient(sc.grid, t, idx, kinks=kinks), G)
