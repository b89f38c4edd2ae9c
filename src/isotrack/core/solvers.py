"""Linear solvers for the reduced Killing system (eq. 12).

The system is symmetric positive semi-definite. Its null space is non-trivial
only for shapes with a rotational symmetry represented by a symmetric F
(Theorem 3); the right-hand side is always in the range, so conjugate
gradients converge, and the least-norm solution is obtained by projecting
out the known null space afterwards.

Named solvers (``solver=`` of :class:`~isotrack.Tracker`):

- ``"cg"``: the paper's plain conjugate gradients, no preconditioner.
- ``"pcg"``: conjugate gradients with a block-Jacobi preconditioner.
- ``"deflated"``: block-Jacobi CG deflated by the global Killing fields
  projected onto the tangent frames, the slowest modes of the reduced system
  (Saad, Yeung, Erhel & Guyomarc'h 2000).
- ``"auto"`` (default): CG preconditioned by a two-level method: damped
  block-Jacobi smoothing around a Galerkin coarse correction on aggregated
  Killing fields (:func:`isotrack.core.killing.aggregate_killing_basis`),
  started from the coarse solution. The coarse space contains every rigid
  motion, so a rigid frame is solved by the first coarse correction; the
  iteration count stays nearly flat under refinement where plain CG grows
  like 1/h.

Non-convergence is not silent: :class:`SolveInfo` says so and the tracker
counts it in its summary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SolveInfo", "solve", "SOLVERS", "TwoLevel", "pcg_iterations"]

SOLVERS = ("auto", "deflated", "pcg", "cg")


@dataclass
class SolveInfo:
    """What a solve did: method, iterations, final relative residual, convergence."""

    method: str
    iterations: int
    residual: float
    converged: bool


def _dot(u, v) -> float:
    """Inner product without BLAS threads (which only contend at these sizes)."""
    return float(np.einsum("i,i->", u, v))


def pcg_iterations(matvec, precond, b, x, *, bnorm, rtol, maxiter, dot, project=None):
    """Preconditioned conjugate gradients from ``x`` until ``||r|| <= rtol * bnorm``.

    Written against the operators given, so that host (numpy) and device
    (CuPy, :mod:`isotrack.core.gpu`) vectors run the same loop. ``project``
    (default none) maps each search direction, for deflation. ``x`` is
    updated in place. Returns ``(x, iterations)``.
    """
    project = project or (lambda v: v)
    r = b - matvec(x)
    it = 0
    res = np.sqrt(dot(r, r)) / bnorm
    if res > rtol:
        z = precond(r)
        p = project(z)
        rz = dot(r, z)
    while res > rtol and it < maxiter:
        Ap = matvec(p)
        pAp = dot(p, Ap)
        if pAp <= 0:
            break
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * Ap
        it += 1
        res = np.sqrt(dot(r, r)) / bnorm
        if res <= rtol:
            break
        z = precond(r)
        rz_new = dot(r, z)
        p = project(z) + (rz_new / rz) * p
        rz = rz_new
    return x, it


def block_jacobi(A, q: int):
    """Inverse of the q x q diagonal blocks of A, as a function r -> M r."""
    n = A.shape[0] // q
    if q == 1:
        inv = 1.0 / A.diagonal()
        return lambda r: inv * r
    if q != 2:  # general blocks: batched inverses
        # entry (s, t) of block j is A[jq + s, jq + t], on the (t - s)-th diagonal
        diags = {k: A.diagonal(k) for k in range(1 - q, q)}
        blocks = np.empty((n, q, q))
        for s in range(q):
            for t in range(q):
                blocks[:, s, t] = diags[t - s][np.arange(n) * q + min(s, t)]
        inv = np.linalg.inv(blocks)
        return lambda r: np.einsum("nst,nt->ns", inv, r.reshape(n, q)).ravel()
    diag = A.diagonal()
    a, c = diag[0::2], diag[1::2]
    b = A.diagonal(1)[0::2]  # A[2j, 2j+1]
    det = a * c - b * b
    ia, ib, ic = c / det, -b / det, a / det  # closed-form 2 x 2 inverse, vectorised

    def apply(r):
        r0, r1 = r[0::2], r[1::2]
        out = np.empty_like(r)
        out[0::2] = ia * r0 + ib * r1
        out[1::2] = ib * r0 + ic * r1
        return out

    return apply


class TwoLevel:
    """Symmetric two-level preconditioner (one V(1,1) cycle) for PSD ``A``.

    Smoother: damped block-Jacobi with weight ``omega``; coarse correction:
    the Galerkin matrix ``P^T A P`` factorised once (sparse LU, regularised
    by ``reg`` times its largest diagonal entry). Where A has a null space (a
    symmetric shape, Theorem 3) the caller passes ``reg=1e-10`` so that the
    coarse null modes stay harmless; otherwise ``P^T A P`` is positive
    definite and ``reg`` only guards against round-off: a larger shift would
    cost the exact coarse solve of a rigid motion (a shift of 1e-10 left a
    1.5e-7 residual on the 50^3 ellipsoid, 10 extra iterations).

    Parameters
    ----------
    A : (n, n) sparse matrix
    P : (n, m) sparse matrix
    block : int
        Size of the smoother's diagonal blocks.
    omega : float
        Smoother damping.
    reg : float
        Relative diagonal shift of the coarse matrix.
    """

    def __init__(self, A, P, *, block=1, omega=0.7, reg=1e-14):
        from scipy.sparse.linalg import splu

        self.A, self.P, self.omega = A, P, float(omega)
        self.PT = P.T.tocsr()  # restriction, once (a transposed view makes each product slow)
        self.smooth = block_jacobi(A, block)
        Ac = (self.PT @ (A @ P)).tocsc()
        diag = Ac.diagonal()
        Ac.setdiag(diag + reg * max(float(abs(diag).max()), 1e-300))  # every diagonal entry exists
        # Ac + reg I is symmetric positive definite: symmetric mode without pivoting
        # (a Cholesky in LU's clothes) keeps the ordering's sparsity, 3x faster than pivoting
        self.lu = splu(Ac, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))

    def coarse(self, r):
        """The Galerkin coarse correction ``P (P^T A P)^-1 P^T r``."""
        return self.P @ self.lu.solve(self.PT @ r)

    def __call__(self, r):
        A, w = self.A, self.omega
        x = w * self.smooth(r)
        x += self.coarse(r - A @ x)
        return x + w * self.smooth(r - A @ x)


def solve(A, b, *, solver="auto", rtol=1e-10, maxiter=None, block=1, deflation=None,
          coarse=None, null_space=None, x0=None, two_level=None):
    """Solve the symmetric positive semi-definite system ``A x = b``.

    Parameters
    ----------
    A : (n, n) sparse matrix
    b : (n,) float array
    solver : {"auto", "deflated", "pcg", "cg"}
    rtol : float
        Stop when ``||b - A x|| <= rtol ||b||``.
    maxiter : int, optional
        Default ``max(1000, 2 n)``.
    block : int
        Size of the diagonal blocks of the block-Jacobi preconditioner.
    deflation : (n, k) float array, optional
        Slow modes to deflate (``"deflated"``).
    coarse : (n, m) sparse matrix, optional
        Prolongation of the two-level preconditioner (``"auto"``); without it
        ``"auto"`` falls back to ``"deflated"``.
    null_space : (n, k) float array with orthonormal columns, optional
        Known (near-)null space: the system is solved on its orthogonal
        complement, which for an exact null space is the least-norm solution.
    x0 : (n,) float array, optional
        Initial guess.
    two_level : TwoLevel, optional
        A preconditioner built before (``"auto"``), e.g. for a nearby matrix
        in a sequence of reweighted solves; default: built from ``A``.

    Returns
    -------
    x : (n,) float array
    info : SolveInfo
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    n = A.shape[0]
    maxiter = max(1000, 2 * n) if maxiter is None else int(maxiter)
    U = null_space if (null_space is not None and null_space.shape[1]) else None

    def perp(v):  # the orthogonal complement of the (near-)null space
        return v if U is None else v - U @ (U.T @ v)

    def matvec(v):  # perp A perp, symmetric on the complement
        return perp(A @ v)

    b = perp(np.asarray(b, dtype=float))
    bnorm = float(np.linalg.norm(b))
    x = np.zeros(n) if x0 is None else perp(np.array(x0, dtype=float))
    if bnorm == 0.0:
        return np.zeros(n), SolveInfo(solver, 0, 0.0, True)
    if solver == "auto" and coarse is None:
        solver = "deflated"

    def project(v):
        return v

    if solver == "cg":
        precond = project
    elif solver == "auto":
        if two_level is None:
            two_level = TwoLevel(A, coarse, block=block, reg=1e-14 if U is None else 1e-10)

        def precond(r):
            return perp(two_level(r))

        if x0 is None:
            x = perp(two_level.coarse(b))
    else:
        jacobi = block_jacobi(A, block)

        def precond(r):
            return perp(jacobi(r))

    D = deflation if (solver == "deflated" and deflation is not None
                      and deflation.shape[1]) else None
    if D is not None:
        D = D if U is None else D - U @ (U.T @ D)
        AD = A @ D if U is None else np.column_stack([matvec(c) for c in D.T])
        w_, U_ = np.linalg.eigh(D.T @ AD)
        keep = w_ > 1e-12 * max(w_.max(), 1e-300)  # columns of D in null(A) drop out
        Einv = (U_[:, keep] / w_[keep]) @ U_[:, keep].T

        def project(v):  # v - D E^+ (AD)^T v : A-orthogonal to span(D)
            return v - D @ (Einv @ (AD.T @ v))

        x = x + D @ (Einv @ (D.T @ (b - matvec(x))))

    x, it = pcg_iterations(matvec, precond, b, x, bnorm=bnorm, rtol=rtol, maxiter=maxiter,
                           dot=_dot, project=project)
    x = perp(x)
    # the true residual, not the recursively updated one
    res = float(np.linalg.norm(b - matvec(x))) / bnorm
    return x, SolveInfo(solver, it, res, res <= 10 * rtol)
