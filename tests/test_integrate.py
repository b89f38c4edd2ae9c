"""The exponential integrator (eqs. 13-14, Theorem 5) and the projection (section 4.3)."""

import numpy as np
import pytest
from scipy.linalg import expm

from isotrack.core.integrate import (
    antisymmetric_part,
    exponential_step,
    project_to_surface,
    rodrigues_coefficients,
)
from isotrack.core.levelset import AnalyticLevelSet


def _skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def test_omega_is_frobenius_over_sqrt2(rng):
    """A^3 = -w^2 A holds for w = ||A||_F / sqrt(2), not ||A||_F / 2 (eq. 14's misprint)."""
    A = _skew(rng.normal(size=3))
    w = np.linalg.norm(A) / np.sqrt(2)
    np.testing.assert_allclose(A @ A @ A, -(w**2) * A, atol=1e-12)
    assert not np.allclose(A @ A @ A, -((np.linalg.norm(A) / 2) ** 2) * A)


def test_coefficients_match_extended_precision_on_both_sides_of_the_switch():
    """Series below |x| = 0.5 and closed form above agree with a long-double reference."""
    x = np.array([0.05, 0.1, 0.3, 0.4999999, 0.5, 0.5000001, 0.8, 2.0, 10.0])
    c1, c2, c3 = rodrigues_coefficients(x)
    y = x.astype(np.longdouble)
    e1 = (1 - np.cos(y)) / y**2
    e2 = (y - np.sin(y)) / y**3
    e3 = (y**2 / 2 - 1 + np.cos(y)) / y**4
    np.testing.assert_allclose(c1, e1.astype(float), rtol=1e-13)
    np.testing.assert_allclose(c2, e2.astype(float), rtol=1e-12)
    np.testing.assert_allclose(c3, e3.astype(float), rtol=1e-9)
    # the w -> 0 limit: a plain Euler step with the V' term, no cancellation
    c1, c2, c3 = rodrigues_coefficients(np.array([0.0, 1e-9]))
    np.testing.assert_allclose(c1, 1 / 2, rtol=1e-15)
    np.testing.assert_allclose(c2, 1 / 6, rtol=1e-15)
    np.testing.assert_allclose(c3, 1 / 24, rtol=1e-15)


def test_step_solves_the_linearised_ode(rng):
    """x(t) = p + E1 V + E2 V' against the matrix exponential of the augmented system."""
    for d in (2, 3):
        for scale in (1e-7, 1e-2, 1.0, 5.0):
            W = rng.normal(size=d * (d - 1) // 2) * scale
            A = _skew(W) if d == 3 else np.array([[0, -W[0]], [W[0], 0]])
            p, V, Vd = rng.normal(size=(3, d))
            dt = 0.7
            # y' = A y + V + s Vd, s' = 1: exact flow of the augmented linear system
            M = np.zeros((d + 2, d + 2))
            M[:d, :d], M[:d, d], M[:d, d + 1], M[d, d + 1] = A, Vd, V, 1.0
            z = expm(M * dt) @ np.r_[np.zeros(d), 0.0, 1.0]
            x = exponential_step(p[None], V[None], Vd[None], A[None], dt)[0]
            np.testing.assert_allclose(x, p + z[:d], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("steps", [5, 50])
def test_theorem5_uniform_rigid_motion_is_exact(steps, rng):
    """Driven by the exact field of a uniform rigid motion, half a turn in 5 steps is exact."""
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    Om = np.pi * _skew(axis)  # half a turn over t in [0, 1]
    c = np.array([0.3, -0.2, 0.5])  # non-coaxial translation velocity
    x0c = np.array([0.5, 0.5, 0.5])

    def R(t):  # x(t) = exp(t Om)(x0 - x0c) + x0c + c t
        return lambda x0: (x0 - x0c) @ expm(t * Om).T + x0c + c * t

    def V(x, t):  # Eulerian velocity: Om (x - x0c - c t) + c, affine in x and t
        return (x - x0c - c * t) @ Om.T + c

    x0 = rng.uniform(0, 1, size=(20, 3))
    x = x0.copy()
    ts = np.linspace(0, 1, steps + 1)
    for t0, t1 in zip(ts[:-1], ts[1:]):
        dt = t1 - t0
        v = V(x, t0)
        vdot = (V(x, t1) - v) / dt
        A = antisymmetric_part(np.broadcast_to(Om, (len(x), 3, 3)))
        x = exponential_step(x, v, vdot, A, dt)
    np.testing.assert_allclose(x, R(1.0)(x0), atol=1e-13)


def test_projection_lands_on_the_surface():
    circle = AnalyticLevelSet(lambda x, t: np.linalg.norm(x, axis=1) - 1.0, dim=2,
                              grad=lambda x, t: x / np.linalg.norm(x, axis=1, keepdims=True))
    x = np.array([[1.01, 0.0], [0.0, 0.98], [0.6, 0.81]])
    y, g = project_to_surface(circle, x, 0.0)
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(g, 1.0)
