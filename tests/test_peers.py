"""Coherent point drift beside isotrack on the same seeds."""

import sys

import numpy as np
import pytest

from isotrack import scenes
from isotrack.core.errors import InputError
from isotrack.experiments import peers

pytest.importorskip("pycpd")


@pytest.fixture(scope="module")
def report():
    # 5 steps of 36 degrees of a rotating ellipse; small so the deformable solve stays quick
    return peers.peer_report("ellipse-rotate", 60, 6, 20, n_points=100)


def test_report_shape(report):
    assert set(report) == {"isotrack", "cpd-rigid", "cpd-deformable"}
    for rep in report.values():
        assert set(rep) == {"error", "max_error", "mean_error_over_frames", "s_per_frame"}
        assert rep["s_per_frame"] > 0 and 0 <= rep["error"] <= rep["max_error"]
    print({k: (f"{v['error']:.2e}", f"{v['s_per_frame']:.3f} s") for k, v in report.items()})


def test_rigid_cpd_is_accurate_to_a_few_percent(report):
    # measured 2.0% of the diameter after half a turn (0.3% per 36-degree step)
    assert report["cpd-rigid"]["error"] < 0.05


def test_deformable_cpd_misses_the_tangential_slip(report):
    # deformable CPD matches the shape but hardly turns along it (measured 83%): a point
    # that did not move at all would be 1.0 * (2 r1 / size) = 100% off on the major axis
    assert report["cpd-deformable"]["error"] > 0.3
    assert report["cpd-deformable"]["error"] > 10 * report["cpd-rigid"]["error"]


def test_isotrack_is_far_more_accurate(report):
    # exact derivatives of a rigid motion: the AKVF and the exponential step are exact
    assert report["isotrack"]["error"] < 1e-8
    assert report["isotrack"]["error"] < 1e-4 * report["cpd-rigid"]["error"]


def test_rigid_cpd_follows_a_translation():
    sc = scenes.get("ellipse-translate", grid=60, frames=3)
    x0 = sc.seeds(10)
    pos, spf = peers.track_cpd(sc.levelset, sc.grid, x0, sc.times, n_points=100)
    assert pos.shape == (3, 10, 2) and spf > 0
    np.testing.assert_array_equal(pos[0], x0)
    err = np.linalg.norm(pos[-1] - sc.truth(x0, sc.times[-1]), axis=1) / sc.size
    # measured 2.7% mean, 3.3% max: the two clouds sample the ellipse at different points,
    # and CPD reads part of that as a turn
    assert err.mean() < 0.05 and err.max() < 0.06


def test_displacement_matches_pycpd_at_the_source_cloud():
    from pycpd.deformable_registration import gaussian_kernel

    rng = np.random.default_rng(0)
    Y, W = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    np.testing.assert_allclose(peers.cpd_displacement(Y, Y, W, 0.7),
                               gaussian_kernel(Y, 0.7) @ W, rtol=1e-12, atol=1e-12)


def test_bench_hook():
    sc = scenes.get("ellipse-rotate", grid=40, frames=6)
    rep = peers.BENCH_PEERS["cpd-rigid"]({"scene": sc, "times": sc.times, "eps": 3 / 64})
    assert set(rep) == {"per_frame_s", "error", "max_error"} and rep["error"] < 0.05


def test_single_frame():
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    pos, spf = peers.track_cpd(sc.levelset, sc.grid, sc.seeds(4), sc.times[:1])
    assert pos.shape == (1, 4, 2) and spf == 0.0


@pytest.mark.parametrize("kw, match", [
    (dict(mode="affine"), "CPD mode must be one of rigid, deformable, got 'affine'"),
    (dict(n_points=2), "n_points must be at least 3, got 2"),
    (dict(w=1.0), r"outlier weight w must be in \[0, 1\), got 1.0"),
])
def test_bad_options(kw, match):
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    with pytest.raises(InputError, match=match):
        peers.track_cpd(sc.levelset, sc.grid, sc.seeds(4), sc.times, **kw)


def test_bad_seeds_and_times():
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    with pytest.raises(InputError, match=r"seeds must have shape \(P, 2\), got \(4, 3\)"):
        peers.track_cpd(sc.levelset, sc.grid, np.zeros((4, 3)), sc.times)
    with pytest.raises(InputError, match="times must be a strictly increasing"):
        peers.track_cpd(sc.levelset, sc.grid, sc.seeds(4), sc.times[::-1])


def test_scene_without_truth():
    with pytest.raises(InputError, match="scene 'blobs-merge' has no exact motion"):
        peers.peer_report("blobs-merge", 40, 3, 5)


def test_missing_pycpd(monkeypatch):
    monkeypatch.setitem(sys.modules, "pycpd", None)  # import pycpd now raises ImportError
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    with pytest.raises(ImportError, match=r"pip install 'isotrack\[peers\]'"):
        peers.track_cpd(sc.levelset, sc.grid, sc.seeds(4), sc.times)
    rep = peers.peer_report("ellipse-rotate", 40, 3, 5, modes=("rigid",))
    assert "pycpd" in rep["cpd-rigid"]["skipped"] and rep["isotrack"]["error"] < 1e-8
