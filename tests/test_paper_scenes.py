"""The scenes of the paper's section-5 experiments and the paper's claims about them."""

import numpy as np
import pytest

from isotrack import Tracker, scenes
from isotrack.experiments.reproduce import TABLE1_PAPER
from isotrack.scenes.paper import (
    BAR_JOINTS,
    BAR_RADIUS,
    SCENES,
    capsule_chain,
    table1,
    volume,
    volume_preserving_mcf,
)

SMALL = {"bar": 24, "mcf": 24, "barycenter": 40, "table1-rotate-space": 20,
         "table1-rotate-translate-space": 20, "table1-rotate-time": 20,
         "table1-rotate-translate-time": 20}


def test_registered_in_scenes():
    assert set(SCENES) <= set(scenes.names())
    described = dict(scenes.describe())
    for name, (text, _) in SCENES.items():
        assert described[name] == text


@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_scene_builds(name):
    if name == "barycenter":
        pytest.importorskip("ot")
    sc = scenes.get(name, grid=SMALL.get(name, 40), frames=3)
    assert sc.name == name
    assert len(sc.times) == 3 and sc.times[0] == 0.0 and sc.times[-1] == 1.0
    v = sc.levelset.grid_values(sc.grid, 0.5)
    assert v.shape == sc.grid.shape and v.min() < 0 < v.max()  # the surface crosses the grid


def _fd_check(ls, x, t, h=1e-6):
    d = x.shape[1]
    g = np.stack([(ls.values(x + h * e, t) - ls.values(x - h * e, t)) / (2 * h)
                  for e in np.eye(d)], axis=1)
    dt = (ls.values(x, t + h) - ls.values(x, t - h)) / (2 * h)
    return np.abs(g - ls.gradient(x, t)).max(), np.abs(dt - ls.time_derivative(x, t)).max()


@pytest.mark.parametrize("name", ["pinch", "pinch-cubic", "pinch-scaled", "pinch-rotate"])
def test_exact_derivatives_of_the_2d_scenes(name, rng):
    sc = scenes.get(name, grid=50, frames=3)
    x = rng.uniform(0.25, 0.75, (50, 2))
    for t in (0.0, 0.37, 0.9):
        eg, et = _fd_check(sc.levelset, x, t)
        assert eg < 1e-6 and et < 1e-6


def test_pinch_functions_share_the_zero_level_set(rng):
    """p(F) and (0.1 + |x|^2) F have the zero set of F (Fig. 14), not its other level sets."""
    F, P, G = (scenes.get(n, grid=50, frames=3).levelset
               for n in ("pinch", "pinch-cubic", "pinch-scaled"))
    x = rng.uniform(0, 1, (500, 2))
    f = F.values(x, 0.4)
    assert np.array_equal(np.sign(P.values(x, 0.4)), np.sign(f))
    assert np.array_equal(np.sign(G.values(x, 0.4)), np.sign(f))
    np.testing.assert_allclose(P.values(x, 0.4), f**3 + 1.5 * f, rtol=1e-12)
    np.testing.assert_allclose(G.values(x, 0.4), (0.1 + (x**2).sum(1)) * f, rtol=1e-12)


def test_table1_derivatives_are_the_discretised_ones(rng):
    sp = table1("rotate", "space", grid=21, frames=5)
    ex = scenes.get("ellipsoid-rotate", grid=21, frames=5).levelset
    x = sp.grid.points(rng.integers(0, sp.grid.n_vertices, 30))
    x = x[np.abs(ex.values(x, 0.3)) < 0.2]
    h = sp.grid.spacing[0]
    fd = np.stack([(ex.values(x + h * e, 0.3) - ex.values(x - h * e, 0.3)) / (2 * h)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(sp.levelset.gradient(x, 0.3), fd, atol=1e-14)
    np.testing.assert_allclose(sp.levelset.time_derivative(x, 0.3),
                               ex.time_derivative(x, 0.3), atol=1e-14)
    tm = table1("rotate", "time", grid=21, dt=0.25)
    assert tm.times.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    fdt = (ex.values(x, 0.55) - ex.values(x, 0.05)) / 0.5
    np.testing.assert_allclose(tm.levelset.time_derivative(x, 0.3), fdt, atol=1e-14)
    np.testing.assert_allclose(tm.levelset.gradient(x, 0.3), ex.gradient(x, 0.3), atol=1e-14)


def test_table1_rejects_bad_options():
    with pytest.raises(ValueError, match="kind must be"):
        table1("screw", "space")
    with pytest.raises(ValueError, match="derivatives must be"):
        table1("rotate", "both")
    with pytest.raises(ValueError, match="dt must lie in"):
        table1("rotate", "time", dt=0.0)


def _field_error(sc, t):
    f = Tracker(sc.levelset, sc.grid).field(t)
    V = sc.velocity(f.points, t)
    return float(np.sum((f.vertex_values - V) ** 2) / np.sum(V**2))


@pytest.mark.parametrize("kind,j", [("rotate", 0), ("rotate-translate", 1)])
def test_table1_space_errors_fall_and_beat_the_paper(kind, j):
    """Table 1, left: finite-difference gradients; the error falls as h^4 (h^2 in RMS)."""
    errs = {N: _field_error(table1(kind, "space", grid=N, frames=10), 0.3) for N in (50, 60)}
    assert errs[60] < errs[50]
    for N, e in errs.items():
        assert e < TABLE1_PAPER[("space", N)][j], (N, e)
    order = np.log(errs[50] / errs[60]) / np.log(59 / 49)
    assert order > 3, order  # squared error of a second-order difference


@pytest.mark.parametrize("kind,j", [("rotate", 0), ("rotate-translate", 1)])
def test_table1_time_errors_fall_and_beat_the_paper(kind, j):
    """Table 1, right: finite-difference time derivatives at dt = 0.1 and 0.05."""
    errs = {dt: _field_error(table1(kind, "time", grid=40, dt=dt), 0.3) for dt in (0.1, 0.05)}
    assert errs[0.05] < errs[0.1] / 8  # dt^4 for the mean square error: a factor 16
    for dt, e in errs.items():
        assert e < TABLE1_PAPER[("time", dt)][j], (dt, e)


def test_band_width_does_not_change_the_tracks():
    """Fig. 13: eps from 1/128 (two cells of a 257^2 grid) to 1/16 agree within 1e-3 of the size."""
    sc = scenes.get("pinch-rotate", grid=257, frames=25)
    seeds = sc.seeds(24)
    runs = {eps: Tracker(sc.levelset, sc.grid, eps=eps).track(seeds, sc.times)
            for eps in (1 / 128, 1 / 64, 1 / 32, 3 / 64, 1 / 16)}
    ref = runs[1 / 16].positions
    for eps, r in runs.items():
        assert r.alive.all(), eps
        err = np.linalg.norm(r.positions - ref, axis=2) / sc.size
        assert err.mean() < 1e-3, (eps, err.mean())
        assert err[-1].mean() < 1e-3, (eps, err[-1].mean())


def test_cubic_reparametrisation_tracks_like_F():
    """Fig. 14: p(F) = F^3 + 3/2 F tracks as F does; (0.1 + |x|^2) F measurably differs."""
    base = scenes.get("pinch", grid=160, frames=25)
    seeds = base.seeds(30)
    ref = Tracker(base.levelset, base.grid).track(seeds, base.times).positions
    out = {}
    for name in ("pinch-cubic", "pinch-scaled"):
        sc = scenes.get(name, grid=160, frames=25)
        pos = Tracker(sc.levelset, sc.grid).track(seeds, sc.times).positions
        out[name] = np.linalg.norm(pos - ref, axis=2).mean() / sc.size
    assert out["pinch-cubic"] < 1e-4, out  # the band edges differ by a vertex here and there
    assert out["pinch-scaled"] > 1e-3, out  # the test can tell the two apart
    assert out["pinch-scaled"] < 0.05, out  # but stays reasonable, as the paper says


def test_square_is_a_sampled_signed_distance_and_tracks():
    sc = scenes.get("square-rotate", grid=101, frames=26)
    assert sc.rigid
    x = np.array([[0.5, 0.5], [0.9, 0.5], [0.5, 0.7], [0.9, 0.9]])
    want = np.array([-0.2, 0.2, 0.0, np.hypot(0.2, 0.2)])
    np.testing.assert_allclose(sc.levelset.values(x, 0.0), want, atol=1e-12)
    # at 45 degrees the corner points along +x
    np.testing.assert_allclose(sc.levelset.values(np.array([[0.5 + 0.2 * 2**0.5, 0.5]]), 1.0),
                               [0.0], atol=1e-2)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(30), sc.times)
    err = np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], 1.0), axis=1) / sc.size
    assert res.alive[-1].all()
    assert err.mean() < 0.02, err.mean()


def test_capsule_chain_distance():
    J = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    x = np.array([[0.5, 0.3, 0.0], [2.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.9, 0.5, 0.0]])
    F, seg, grad = capsule_chain(x, J, 0.1)
    np.testing.assert_allclose(F, [0.2, 0.9, 0.9, 0.0], atol=1e-12)
    assert seg.tolist() == [0, 1, 0, 1]
    np.testing.assert_allclose(grad[0], [0.0, 1.0, 0.0])


def test_bar_truth_keeps_points_on_the_surface():
    """Away from the joints, the segments move rigidly: truth stays on F_t = 0."""
    sc = scenes.get("bar", grid=40, frames=5)
    x0 = sc.seeds(200)
    far = np.min(np.abs(x0[:, 0][:, None] - BAR_JOINTS[1:3, 0][None]), axis=1) > BAR_RADIUS
    for t in (0.5, 1.0):
        xt = sc.truth(x0[far], t)
        assert np.abs(sc.levelset.values(xt, t)).max() < 1e-9
        assert np.linalg.norm(xt - x0[far], axis=1).max() > 0.05  # and they do move
    np.testing.assert_allclose(sc.truth(x0, 0.0), x0, atol=1e-14)


def test_mcf_keeps_its_volume_and_rounds_the_shape():
    """Fig. 17: volume-preserving flow: the area stays, the perimeter shrinks."""
    from scipy.ndimage import zoom

    sc = scenes.get("mcf-2d", grid=120, frames=6)
    frames = np.stack([sc.levelset.frame(k) for k in range(len(sc.times))])
    h = sc.grid.spacing

    def area(phi):  # independent of the scheme's own measure: 4x bilinear supersampling
        return (zoom(phi, 4, order=1) < 0).mean()

    a = np.array([area(f) for f in frames])
    assert np.abs(a / a[0] - 1).max() < 2e-3, a
    v = np.array([volume(f, h) for f in frames])
    assert np.abs(v / v[0] - 1).max() < 1e-9

    def perimeter(phi):
        gx, gy = np.gradient(phi, *h)
        delta = np.where(np.abs(phi) < 1.5 * h[0],
                         (1 + np.cos(np.pi * phi / (1.5 * h[0]))) / (3 * h[0]), 0.0)
        return float((delta * np.hypot(gx, gy)).sum() * h.prod())

    p = [perimeter(f) for f in frames]
    assert p[-1] < 0.97 * p[0], p
    assert np.all(np.diff(p) < 0), p  # curve shortening, monotone


def test_mcf_scheme_on_a_circle_is_steady():
    """A circle is a steady state of the volume-preserving flow: its zero set stays put."""
    from scipy.ndimage import map_coordinates

    n = 81
    x = np.linspace(0, 1, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    phi0 = np.hypot(X - 0.5, Y - 0.5) - 0.25
    out = volume_preserving_mcf(phi0, 1 / (n - 1), 4, duration=0.003, max_step=1e-4)
    assert out.shape == (4, n, n)
    th = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([0.5 + 0.25 * np.cos(th), 0.5 + 0.25 * np.sin(th)]) * (n - 1)
    on_circle = map_coordinates(out[-1], circle, order=1)
    assert np.abs(on_circle).max() < 0.1 / (n - 1)  # a tenth of a cell


def test_barycenter_is_one_shape_moving_between_the_two():
    """Fig. 16: the interpolated shapes stay connected and their centroid moves along."""
    pytest.importorskip("ot")
    from scipy.ndimage import label

    sc = scenes.get("barycenter", grid=64, frames=5)
    cents = []
    for k in range(5):
        phi = sc.levelset.frame(k)
        inside = phi < 0
        assert label(inside)[1] == 1, k  # one component (the tails of the kernel kept)
        g = np.stack([np.gradient(phi, sc.grid.spacing[0], axis=a) for a in (0, 1)])
        near = np.abs(phi) < 0.05
        assert np.median(np.linalg.norm(g, axis=0)[near]) == pytest.approx(1.0, abs=0.05)
        X, Y = sc.grid.meshgrid()
        cents.append((X[inside].mean(), Y[inside].mean()))
    cents = np.array(cents)
    assert np.all(np.diff(cents[:, 0]) > 0) and np.all(np.diff(cents[:, 1]) > 0)


@pytest.mark.slow
def test_blob_pullback_error_is_at_most_the_papers():
    """Fig. 9/10: at the paper's 75^3 and 50 frames the mean pullback error is <= 0.5%."""
    sc = scenes.get("blob", grid=75, frames=50)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(150), sc.times)
    err = np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], 1.0), axis=1) / sc.size
    assert res.alive[-1].all()
    assert err.mean() <= 0.005, err.mean()
