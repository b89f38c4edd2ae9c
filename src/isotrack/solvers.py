"""Linear solvers for the reduced Killing system (eq. 12).

The system is symmetric positive semi-definite. Its null space is non-trivial
only for shapes with a rotational symmetry represented by a symmetric F
(Theorem 3); the right-hand side is always in the range, so conjugate
gradients started from zero converge, and the least-norm solution is
obtained by projecting out the known null space afterwards.

Named solvers (``solver=`` of :class:`~isotrack.Tracker`):

- ``"cg"``: the paper's plain conjugate gradients, no preconditioner.
- ``"pcg"``: conjugate gradients with a block-Jacobi preconditioner.
- ``"auto"`` (default): block-Jacobi conjugate gradients deflated by the
  Killing fields projected onto the tangent frames, the slowest modes of the
  reduced system (Saad, Yeung, Erhel & Guyomarc'h 2000, "A deflated version
  of the conjugate gradient algorithm").

Non-convergence is not silent: :class:`SolveInfo` says so and the tracker
counts it in its summary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SolveInfo", "solve", "SOLVERS"]

SOLVERS = ("auto", "pcg", "cg")


@dataclass
class SolveInfo:
    """What a solve did: method, iterations, final relative residual, convergence."""

    method: str
    iterations: int
    residual: float
    converged: bool


def _block_jacobi(A, q: int):
    """Inverse of the q x q diagonal blocks of A, as a function r -> M r."""
    n = A.shape[0] // q
    if q == 1:
        inv = 1.0 / A.diagonal()
        return lambda r: inv * r
    rows = np.arange(n * q).reshape(n, q)
    blocks = np.empty((n, q, q))
    for s in range(q):
        for t in range(q):  # q^2 <= 4 vectorised extractions
            blocks[:, s, t] = np.asarray(A[rows[:, s], rows[:, t]]).ravel()
    inv = np.linalg.inv(blocks)
    return lambda r: np.einsum("nst,nt->ns", inv, r.reshape(n, q)).ravel()


def solve(A, b, *, solver="auto", rtol=1e-10, maxiter=None, block=1, deflation=None,
          null_space=None, x0=None):
    """Solve the symmetric positive semi-definite system ``A x = b``.

    Parameters
    ----------
    A : (n, n) sparse matrix
    b : (n,) float array
    solver : {"auto", "pcg", "cg"}
    rtol : float
        Stop when ``||b - A x|| <= rtol ||b||``.
    maxiter : int, optional
        Default ``max(1000, 2 n)``.
    block : int
        Size of the diagonal blocks of the block-Jacobi preconditioner.
    deflation : (n, k) float array, optional
        Slow modes to deflate (``"auto"`` only).
    null_space : (n, k) float array with orthonormal columns, optional
        Known null space: projected out of the result (least-norm solution).
    x0 : (n,) float array, optional
        Initial guess.

    Returns
    -------
    x : (n,) float array
    info : SolveInfo
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    n = A.shape[0]
    maxiter = max(1000, 2 * n) if maxiter is None else int(maxiter)
    bnorm = float(np.linalg.norm(b))
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    if bnorm == 0.0:
        return np.zeros(n), SolveInfo(solver, 0, 0.0, True)
    precond = (lambda r: r) if solver == "cg" else _block_jacobi(A, block)

    D = deflation if (solver == "auto" and deflation is not None and deflation.shape[1]) else None
    if D is not None:
        AD = A @ D
        E = D.T @ AD
        # pseudo-inverse: columns of D that are null modes of A drop out
        w_, U_ = np.linalg.eigh(E)
        keep = w_ > 1e-12 * max(w_.max(), 1e-300)
        Einv = (U_[:, keep] / w_[keep]) @ U_[:, keep].T

        def project(v):  # v - D E^+ (AD)^T v : A-orthogonal to span(D)
            return v - D @ (Einv @ (AD.T @ v))

        r = b - A @ x
        x = x + D @ (Einv @ (D.T @ r))
    else:
        def project(v):
            return v

    r = b - A @ x
    z = precond(r)
    p = project(z)
    rz = float(r @ z)
    it = 0
    res = float(np.linalg.norm(r)) / bnorm
    while res > rtol and it < maxiter:
        Ap = A @ p
        pAp = float(p @ Ap)
        if pAp <= 0:
            break
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * Ap
        it += 1
        res = float(np.linalg.norm(r)) / bnorm
        if res <= rtol:
            break
        z = precond(r)
        rz_new = float(r @ z)
        p = project(z) + (rz_new / rz) * p
        rz = rz_new
    if null_space is not None and null_space.shape[1]:
        x -= null_space @ (null_space.T @ x)
    # the true residual, not the recursively updated one
    res = float(np.linalg.norm(b - A @ x)) / bnorm
    return x, SolveInfo(solver, it, res, res <= 10 * rtol)
