import numpy as np
import pytest

from isotrack import scenes


@pytest.mark.parametrize("name", [n for n in scenes.names() if n != "blob"
                                  and n.startswith(("ellipse", "ellipsoid"))])
def test_scene_truth_stays_on_the_surface_and_velocity_is_its_derivative(name):
    sc = scenes.get(name, grid=20, frames=5)
    x0 = sc.seeds(30)
    ls = sc.levelset
    assert np.abs(ls.values(x0, 0.0)).max() < 1e-12
    for t in (0.3, 1.0):
        x = sc.truth(x0, t)
        assert np.abs(ls.values(x, t)).max() < 1e-12
        h = 1e-6
        dxdt = (sc.truth(x0, t + h) - sc.truth(x0, t - h)) / (2 * h)
        np.testing.assert_allclose(sc.velocity(x, t), dxdt, atol=1e-7)
    # exact derivatives agree with finite differences
    pts = np.random.default_rng(0).uniform(0.2, 0.8, size=(20, sc.dim))
    h = 1e-6
    for k in range(sc.dim):
        e = np.zeros(sc.dim)
        e[k] = h
        fd = (ls.values(pts + e, 0.4) - ls.values(pts - e, 0.4)) / (2 * h)
        np.testing.assert_allclose(ls.gradient(pts, 0.4)[:, k], fd, atol=1e-6)
    fd = (ls.values(pts, 0.4 + h) - ls.values(pts, 0.4 - h)) / (2 * h)
    np.testing.assert_allclose(ls.time_derivative(pts, 0.4), fd, atol=1e-6)


def test_blob_returns_to_itself_turned_and_raised():
    sc = scenes.get("blob", grid=20, frames=3)
    x0 = sc.seeds(50)
    assert np.abs(sc.levelset.values(x0, 0.0)).max() < 1e-10
    assert np.abs(sc.levelset.values(sc.truth(x0, 1.0), 1.0)).max() < 1e-10
    pts = np.random.default_rng(1).uniform(0.3, 0.7, size=(20, 3))
    h = 1e-6
    fd = (sc.levelset.values(pts, 0.4 + h) - sc.levelset.values(pts, 0.4 - h)) / (2 * h)
    np.testing.assert_allclose(sc.levelset.time_derivative(pts, 0.4), fd, atol=1e-6)


def test_unknown_scene():
    with pytest.raises(ValueError, match="unknown scene 'nope'"):
        scenes.get("nope")


@pytest.mark.parametrize("name", ["maccormack-ellipse", "maccormack-zalesak-redistanced",
                                  "fast-marched-ellipse"])
def test_data_like_scenes_are_values_only_with_their_exact_motion(name, tmp_path):
    """``make-scene`` writes solver-like and re-distanced sequences as users bring them:
    values only, with the exact motion, whose moved seeds lie on the sequence's own
    surface to within a quarter of a cell for most of them (the scheme's error; Zalesak's
    slot corners, three cells apart at 60^2, round off by about a cell)."""
    from isotrack.cli import main
    from isotrack.io import load_sequence

    out = tmp_path / "seq.npz"
    assert main(["make-scene", name, "--grid", "60", "--frames", "4", "--out", str(out)]) == 0
    ls = load_sequence(out)
    assert ls.exact_grad is None and ls.exact_dt is None
    assert ls.exact_motion.shape == (4, 2, 3)
    sc = scenes.get(name, grid=60, frames=4)
    x0 = sc.seeds(20)
    A = ls.exact_motion[-1]
    moved = x0 @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(moved, sc.truth(x0, 1.0), atol=1e-12)
    off = np.abs(ls.values(moved, 1.0)) / ls.grid.spacing.max()
    assert np.median(off) < 0.25 and off.max() < 1.5, (np.median(off), off.max())
