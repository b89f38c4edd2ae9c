"""Baselines: Stam & Schmidt 2011 and the normal-only model (isotrack.core.baselines)."""

import numpy as np
import pytest

from isotrack import AnalyticLevelSet, Grid, SampledLevelSet, Tracker, scenes
from isotrack.core.baselines import (
    baseline_velocity,
    normal_velocity,
    stam_schmidt_reference,
    stam_schmidt_velocity,
    vertex_grad_dt,
    vertex_hessian,
)

# 2D at 80^2 and 3D at 30^3 (with a band of 0.1 so that it is 3 cells wide)
CASES = {2: dict(grid=80, frames=11, eps=3 / 64), 3: dict(grid=30, frames=11, eps=0.1)}
SHAPE = {2: "ellipse", 3: "ellipsoid"}


def _final_error(name, d, method):
    c = CASES[d]
    sc = scenes.get(f"{SHAPE[d]}-{name}", grid=c["grid"], frames=c["frames"])
    res = Tracker(sc.levelset, sc.grid, eps=c["eps"], method=method).track(sc.seeds(24))
    assert res.alive[-1].all()
    return np.abs(res.positions[-1] - sc.truth(res.positions[0], sc.times[-1])).max() / sc.size


@pytest.mark.parametrize("d", [2, 3])
def test_stam_schmidt_recovers_translation(d):
    # exact derivatives; the Hessian and grad F_t are centered differences (step 1e-3 cell)
    assert _final_error("translate", d, "stam-schmidt") < 1e-7


@pytest.mark.parametrize("d", [2, 3])
def test_rotation_akvf_exact_stam_schmidt_not(d):
    akvf = _final_error("rotate", d, "akvf")
    ss = _final_error("rotate", d, "stam-schmidt")
    assert akvf < 1e-9, akvf
    assert ss > 1e-2, ss  # it keeps the normal fixed, so particles slide along the shape
    assert ss / max(akvf, 1e-300) >= 1e3, (ss, akvf)


def test_normal_model_recovers_motion_along_the_normal_only():
    # a straight front moving along its normal: the normal velocity is the motion
    speed = 0.2
    ls = AnalyticLevelSet(lambda x, t: x[:, 0] - 0.3 - speed * t, 2,
                          grad=lambda x, t: np.tile([1.0, 0.0], (len(x), 1)),
                          dt=lambda x, t: np.full(len(x), -speed))
    grid = Grid((60, 60))
    seeds = np.stack([np.full(9, 0.3), np.linspace(0.1, 0.9, 9)], axis=1)
    res = Tracker(ls, grid, method="normal").track(seeds, np.linspace(0, 1, 6))
    assert res.alive[-1].all()
    assert np.abs(res.positions[-1] - (seeds + [speed, 0.0])).max() < 1e-12
    # ... but a translating ellipse slides: no tangential part
    err = _final_error("translate", 2, "normal")
    assert err > 1e-2, err


@pytest.mark.parametrize("name", ["ellipse-shear", "ellipsoid-rotate-translate"])
def test_normal_model_keeps_F_constant(name):
    sc = scenes.get(name, grid=40 if "ellipsoid" in name else 80, frames=3)
    band = Tracker(sc.levelset, sc.grid, eps=0.1).band(0.5)
    V = baseline_velocity("normal", sc.levelset, sc.grid, 0.5, band)
    g = band.grad
    resid = np.einsum("nd,nd->n", g, V) + band.dt
    assert np.abs(resid).max() < 1e-12 * np.abs(band.dt).max()
    tang = V - np.einsum("nd,nd->n", V, g)[:, None] * g / np.einsum("nd,nd->n", g, g)[:, None]
    assert np.abs(tang).max() < 1e-14


@pytest.mark.parametrize("name", ["ellipse-shear", "ellipsoid-dilate", "blob"])
def test_stam_schmidt_satisfies_its_two_conditions(name):
    # F constant (g . v + F_t = 0) and the normal constant (H v + grad F_t parallel to g)
    sc = scenes.get(name, grid=30 if name != "ellipse-shear" else 80, frames=3)
    ls, grid = sc.levelset, sc.grid
    band = Tracker(ls, grid, eps=0.1).band(0.5)
    V, info = baseline_velocity("stam-schmidt", ls, grid, 0.5, band, return_info=True)
    assert info["singular"] == 0 and info["vertices"] == band.n_vertices
    H = vertex_hessian(ls, grid, 0.5, band.vertices)
    gdt = vertex_grad_dt(ls, grid, 0.5, band.vertices)
    g = band.grad
    assert np.abs(np.einsum("nd,nd->n", g, V) + band.dt).max() < 1e-10 * np.abs(g).max()
    w = np.einsum("nkl,nl->nk", H, V) + gdt
    n = g / np.linalg.norm(g, axis=1, keepdims=True)
    perp = w - np.einsum("nd,nd->n", w, n)[:, None] * n
    assert np.abs(perp).max() < 1e-8 * np.abs(w).max()


@pytest.mark.parametrize("d", [2, 3])
def test_batched_solve_matches_bordered_reference(d):
    rng = np.random.default_rng(0)
    n = 200
    g = rng.normal(size=(n, d))
    A = rng.normal(size=(n, d, d))
    H = A + np.swapaxes(A, 1, 2) + 3 * np.eye(d)  # symmetric, regular tangential blocks
    gdt = rng.normal(size=(n, d))
    dt = rng.normal(size=n)
    V, singular = stam_schmidt_velocity(g, H, gdt, dt)
    assert not singular.any()
    np.testing.assert_allclose(V, stam_schmidt_reference(g, H, gdt, dt), rtol=1e-9,
                               atol=1e-9)


def _capsule(a, b, r, c):
    """Signed distance of a capsule (segment a-b, radius r) translating with velocity c."""
    a, b, c = (np.asarray(v, float) for v in (a, b, c))
    u = b - a

    def closest(x, t):
        y = x - c * t
        s = np.clip((y - a) @ u / (u @ u), 0.0, 1.0)
        return y, a + s[:, None] * u

    def F(x, t):
        y, p = closest(x, t)
        return np.linalg.norm(y - p, axis=1) - r

    def grad(x, t):
        y, p = closest(x, t)
        return (y - p) / np.linalg.norm(y - p, axis=1, keepdims=True)

    return AnalyticLevelSet(F, 2, grad=grad, dt=lambda x, t: -grad(x, t) @ c)


def test_signed_distance_does_not_blow_up():
    # caps: circle SDF with H g = 0 (H^-1 does not exist); sides: flat, H = 0 (singular
    # tangential block). The bordered system gives the translation on the caps and the
    # minimum-norm (normal-only) velocity on the sides.
    c = np.array([0.1, 0.05])
    a, b = np.array([0.35, 0.5]), np.array([0.65, 0.5])
    ls = _capsule(a, b, 0.15, c)
    grid = Grid((100, 100))
    t = 0.2
    band = Tracker(ls, grid).band(t)
    V, info = baseline_velocity("stam-schmidt", ls, grid, t, band, return_info=True)
    H = vertex_hessian(ls, grid, t, band.vertices)
    smin = np.linalg.svd(H, compute_uv=False)[:, -1]
    assert smin.max() < 1e-6  # (|H| ~ 1/r ~ 7): the closed form through H^-1 is undefined
    assert np.isfinite(V).all() and np.linalg.norm(V, axis=1).max() <= np.linalg.norm(c) + 1e-9
    s = (band.points - c * t - a) @ (b - a) / ((b - a) @ (b - a))
    margin = 2 * grid.spacing.max() / np.linalg.norm(b - a)
    caps, sides = (s < -margin) | (s > 1 + margin), (s > margin) & (s < 1 - margin)
    assert caps.sum() > 100 and sides.sum() > 100
    _, singular = stam_schmidt_velocity(band.grad, H, vertex_grad_dt(ls, grid, t, band.vertices),
                                        band.dt, length=grid.diameter)
    assert info["singular"] == singular.sum()
    assert singular[sides].all() and not singular[caps].any()
    assert np.abs(V[caps] - c).max() < 1e-7
    np.testing.assert_allclose(V[sides], normal_velocity(band.grad, band.dt)[sides], atol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_vertex_derivatives_exact_on_quadratics(d):
    # F = x^T A x + b . x + t (c . x): Hessian A + A^T, grad F_t = c. Centered differences
    # of the (centered-difference) gradient are exact at vertices two cells inside.
    rng = np.random.default_rng(1)
    A, b, c = rng.normal(size=(d, d)), rng.normal(size=d), rng.normal(size=d)
    n = 9 if d == 2 else 7
    grid = Grid((n,) * d, (-1.0,) * d, (1.0,) * d)
    times = np.array([0.0, 0.4, 1.0])
    pts = grid.points()

    def F(x, t):
        return np.einsum("ni,ij,nj->n", x, A, x) + x @ b + t * (x @ c)

    values = np.stack([F(pts, t).reshape(grid.shape) for t in times])
    sampled = SampledLevelSet(values, times, grid)
    analytic = AnalyticLevelSet(F, d, grad=lambda x, t: x @ (A + A.T) + b + t * c,
                                dt=lambda x, t: x @ c)
    multi = np.stack(np.unravel_index(np.arange(grid.n_vertices), grid.shape), 1)
    inner = np.flatnonzero(((multi >= 2) & (multi <= n - 3)).all(axis=1))
    for ls in (sampled, analytic):
        for t in (0.4, 0.7):
            H = vertex_hessian(ls, grid, t, inner)
            np.testing.assert_allclose(H, np.broadcast_to(A + A.T, H.shape), atol=1e-8)
            np.testing.assert_allclose(vertex_grad_dt(ls, grid, t, inner),
                                       np.broadcast_to(c, (len(inner), d)), atol=1e-8)


def test_unknown_baseline_is_rejected():
    sc = scenes.get("ellipse-rotate", grid=40, frames=2)
    band = Tracker(sc.levelset, sc.grid).band(0.0)
    with pytest.raises(ValueError, match="method must be one of"):
        baseline_velocity("akvf", sc.levelset, sc.grid, 0.0, band)
