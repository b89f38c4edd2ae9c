"""The exponential integrator and the projection (paper sections 4.2-4.3).

One step solves the linearised ODE (eq. 13)

    dx/dt = V + V' s + A (x - p),   x(0) = p,   s in [0, dt],

with A the antisymmetric part of DV at p, in closed form (eq. 14):

    x = p + E1(dt) V + E2(dt) V',
    E1(t) = t I + c1 A + c2 A^2,   E2(t) = t^2/2 I + c2 A + c3 A^2,
    c1 = (1 - cos wt)/w^2,  c2 = (wt - sin wt)/w^3,  c3 = (w^2 t^2/2 - 1 + cos wt)/w^4.

The closed form needs A^3 = -w^2 A, which holds for w = ||A||_F / sqrt(2)
(the text's w = ||A||_F / 2 is a misprint). Near w = 0 the coefficients are
evaluated by their Taylor series, so there is no cancellation and no branch
in the result. For V affine in x and t (uniform rigid motion) the step is
exact (Theorem 5).
"""

from __future__ import annotations

import numpy as np

__all__ = ["exponential_step", "antisymmetric_part", "project_to_surface", "rodrigues_coefficients"]

_SERIES_BELOW = 0.5  # |w t| below this: Taylor series (terms to theta^16)


def rodrigues_coefficients(theta: np.ndarray):
    """``(1-cos x)/x^2, (x-sin x)/x^3, (x^2/2-1+cos x)/x^4`` for x = theta, without cancellation."""
    th = np.asarray(theta, dtype=float)
    small = np.abs(th) < _SERIES_BELOW
    t2 = np.where(small, th, 1.0) ** 2
    # series: f_j = sum_k (-1)^k x^{2k} / (2k + j)!  with j = 2, 3, 4
    s1 = np.zeros_like(th)
    s2 = np.zeros_like(th)
    s3 = np.zeros_like(th)
    term = np.ones_like(th)
    fact = [1.0]
    for k in range(1, 22):
        fact.append(fact[-1] * k)
    for k in range(9):
        s1 += term / fact[2 * k + 2]
        s2 += term / fact[2 * k + 3]
        s3 += term / fact[2 * k + 4]
        term = -term * t2
    x = np.where(small, 1.0, th)
    c1 = (1.0 - np.cos(x)) / x**2
    c2 = (x - np.sin(x)) / x**3
    c3 = (0.5 * x**2 - 1.0 + np.cos(x)) / x**4
    return np.where(small, s1, c1), np.where(small, s2, c2), np.where(small, s3, c3)


def antisymmetric_part(J: np.ndarray) -> np.ndarray:
    """``(J - J^T) / 2`` for a stack of square matrices ``(n, d, d)``."""
    return 0.5 * (J - np.swapaxes(J, -1, -2))


def exponential_step(p, V, Vdot, A, dt: float) -> np.ndarray:
    """One step of the first-order exponential integrator (eq. 14).

    Parameters
    ----------
    p, V, Vdot : (n, d) float arrays
        Positions, velocities V(p) and time derivatives dV/dt(p).
    A : (n, d, d) float array
        Antisymmetric matrices (the antisymmetric part of DV at p).
    dt : float
        Time step.

    Returns
    -------
    (n, d) float array: positions after the step.

    Examples
    --------
    A quarter turn about the origin in one step is exact:

    >>> import numpy as np
    >>> A = np.array([[[0.0, -1.0], [1.0, 0.0]]])
    >>> p = np.array([[1.0, 0.0]])
    >>> exponential_step(p, p @ A[0].T, np.zeros((1, 2)), A, np.pi / 2).round(12)
    array([[0., 1.]])
    """
    p, V, Vdot, A = (np.asarray(a, dtype=float) for a in (p, V, Vdot, A))
    w = np.sqrt(0.5 * np.einsum("nij,nij->n", A, A))  # ||A||_F / sqrt(2)
    c1, c2, c3 = rodrigues_coefficients(w * dt)
    c1, c2, c3 = c1 * dt**2, c2 * dt**3, c3 * dt**4
    AV = np.einsum("nij,nj->ni", A, V)
    AAV = np.einsum("nij,nj->ni", A, AV)
    AW = np.einsum("nij,nj->ni", A, Vdot)
    AAW = np.einsum("nij,nj->ni", A, AW)
    return (p + dt * V + c1[:, None] * AV + c2[:, None] * AAV
            + 0.5 * dt**2 * Vdot + c2[:, None] * AW + c3[:, None] * AAW)


def project_to_surface(ls, x, t: float, *, iterations: int = 1, order: int = 2):
    """Project points onto F_t = 0 by ``x <- x - F grad F / |grad F|^2`` (section 4.3).

    Returns the projected points ``(n, d)`` and ``|grad F|`` at them ``(n,)``
    (zero where the gradient vanishes; those points are left in place).
    ``order=4``: a sampled sequence's fourth-order gradients
    (:func:`isotrack.core.levelset.fd_gradient_at`), as the field of that frame took.
    """
    if iterations < 1:
        raise ValueError(f"project_to_surface takes at least one step, got {iterations}")
    x = np.array(x, dtype=float)
    both = getattr(ls, "value_and_gradient", None)  # one stencil where ls has it
    opts = {} if order == 2 else {"order": order}
    for _ in range(iterations):
        F, g = (both(x, t, **opts) if both is not None
                else (ls.values(x, t), ls.gradient(x, t, **opts)))
        g2 = np.einsum("nd,nd->n", g, g)
        ok = g2 > 0
        step = np.zeros_like(F)
        step[ok] = F[ok] / g2[ok]
        x -= step[:, None] * g
    return x, np.sqrt(g2)
