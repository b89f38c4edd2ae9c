"""Linear solvers for the reduced Killing system (eq. 12), on the host or a GPU.

The system is symmetric positive semi-definite. Its null space is non-trivial
only for shapes with a rotational symmetry represented by a symmetric F
(Theorem 3); the right-hand side is always in the range, so conjugate
gradients converge, and the least-norm solution is obtained by solving on the
orthogonal complement of the known null space.

One package, one of each part, whatever the array module:

- :mod:`.krylov`: the conjugate-gradient loop (:func:`pcg_iterations`) and
  :class:`SolveInfo`;
- :mod:`.twolevel`: block-Jacobi smoothing and the two-level preconditioner
  :class:`TwoLevel`;
- :mod:`.coarse`: its coarse space in pyamg's steps: aggregation,
  candidates (the Killing fields of each aggregate), fit; and the Galerkin
  product ``P^T A P``;
- :mod:`.blocks`: matrices in block rows (block-CSR): the compiled products
  and diagonal blocks the loop and the preconditioner take from them;
- :mod:`.nullspace`: what the normal data see of each Killing field
  (:func:`visibility`), the null space and slow modes (:func:`slow_modes`) and
  the projection onto the complement (:class:`Complement`).

Named solvers (``solver=`` of :func:`solve` and :class:`~isotrack.Tracker`):

- ``"cg"``: the paper's plain conjugate gradients, no preconditioner.
- ``"pcg"``: conjugate gradients with a block-Jacobi preconditioner.
- ``"deflated"``: block-Jacobi CG deflated by the global Killing fields
  projected onto the tangent frames, the slowest modes of the reduced system
  (Saad, Yeung, Erhel & Guyomarc'h 2000).
- ``"auto"`` (default): CG preconditioned by the two-level method, started
  from the coarse solution. The coarse space contains every rigid motion, so
  a rigid frame is solved by the first coarse correction; the iteration count
  stays nearly flat under refinement where plain CG grows like 1/h.

``solver=`` also takes a :class:`scipy.sparse.linalg.LinearOperator`, used as
the preconditioner of the same CG loop, or any other callable
``solver(A, b, rtol=rtol)`` returning ``x`` or ``(x, SolveInfo)``, which
replaces the solve (the null space is still projected out of its answer).

Non-convergence is not silent: :class:`SolveInfo` says so and the tracker
counts it in its summary.
"""

from __future__ import annotations

import numpy as np

from .blocks import BlockOperator, block_rows_of, host_operator
from .coarse import (
    aggregate,
    aggregate_size,
    fit_candidates,
    galerkin_product,
    killing_candidates,
    killing_coarse_space,
)
from .krylov import SolveInfo, host_dot, pcg_iterations
from .nullspace import Complement, Visibility, slow_modes, visibility
from .twolevel import TwoLevel, block_jacobi, to_csr

__all__ = ["SolveInfo", "solve", "SOLVERS", "TwoLevel", "pcg_iterations", "block_jacobi",
           "Complement", "Visibility", "visibility", "slow_modes", "aggregate_size", "aggregate",
           "killing_candidates", "fit_candidates", "killing_coarse_space", "galerkin_product",
           "check_solver", "host_operator", "BlockOperator", "block_rows_of"]

SOLVERS = ("auto", "deflated", "pcg", "cg")


def _is_linear_operator(obj) -> bool:
    from scipy.sparse.linalg import LinearOperator

    return isinstance(obj, LinearOperator)


def check_solver(solver):
    """``solver`` if it is a named solver, a LinearOperator or a callable; else ValueError."""
    if isinstance(solver, str):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, a LinearOperator or a "
                             f"callable, got {solver!r}")
        return solver
    if callable(solver) or _is_linear_operator(solver):
        return solver
    raise ValueError(f"solver must be one of {SOLVERS}, a LinearOperator or a callable, "
                     f"got {type(solver).__name__}")


def solve(A, b, *, solver="auto", rtol=1e-10, maxiter=None, block=1, deflation=None,
          coarse=None, null_space=None, x0=None, modules=None, preconditioner=None):
    """Solve the symmetric positive semi-definite system ``A x = b``.

    Parameters
    ----------
    A : (n, n) sparse matrix
        Host scipy (transferred where ``modules`` is a device's) or of ``modules``,
        or a host :class:`~isotrack.core.solvers.blocks.BlockOperator`.
    b : (n,) float array
    solver : {"auto", "deflated", "pcg", "cg"}, LinearOperator or callable
        See the module docstring.
    rtol : float
        Stop when ``||b - A x|| <= rtol ||b||`` (on the complement of the null space).
    maxiter : int, optional
        Default ``max(1000, 2 n)``.
    block : int
        Size of the diagonal blocks of the block-Jacobi smoother.
    deflation : (n, k) float array, optional
        Slow modes to deflate (``"deflated"``).
    coarse : (n, m) sparse matrix, optional
        Prolongation of the two-level preconditioner (``"auto"``,
        :func:`killing_coarse_space`); without it ``"auto"`` falls back to ``"deflated"``.
    null_space : (n, k) float array with orthonormal columns, optional
        Known (near-)null space: the system is solved on its orthogonal
        complement, which for an exact null space is the least-norm solution.
    x0 : (n,) float array, optional
        Initial guess (default: the coarse solution for ``"auto"``, else zero).
    modules : (xp, xsp, xla), optional
        Array module, sparse module and dense linear algebra to solve with
        (:func:`isotrack.core.gpu.array_modules`: CuPy's for a GPU); default
        the host's. Given, the device's code runs (the numpy modules run it on
        the host) and the method is named ``"<solver>-<module>"``.
    preconditioner : TwoLevel, optional
        For ``"auto"``: a two-level preconditioner the caller has built (of A, or
        of a matrix with A's pattern that A's entries were rewritten from, as
        the robust constraint's reweightings do), used instead of building one;
        ``coarse`` is then not read.

    Returns
    -------
    x : (n,) host float array
    info : SolveInfo
    """
    solver = check_solver(solver)
    if modules is None:
        import scipy.sparse as xsp

        xp, xla, suffix, dot = np, None, "", host_dot
    else:
        xp, xsp, xla = modules
        suffix = "-" + xp.__name__.split(".")[0]

        def dot(u, v) -> float:
            return float(xp.dot(u, v))

    host_blocks = isinstance(A, BlockOperator) and modules is None  # products as they are
    A = A if host_blocks or (xp is np and xsp.issparse(A)) else to_csr(A, xp, xsp)
    n = A.shape[0]
    if np.shape(b) != (n,):
        raise ValueError(f"b must have shape ({n},) for A of shape {A.shape}, got {np.shape(b)}")
    maxiter = max(1000, 2 * n) if maxiter is None else int(maxiter)
    perp = Complement(null_space, xp=xp)
    Aop = A if modules is not None else host_operator(A, block)  # block rows: faster products

    def matvec(v):  # perp A perp, symmetric on the complement
        return perp(Aop @ v)

    def norm(v) -> float:  # through dot: numpy's norm calls BLAS, whose threads contend
        return float(np.sqrt(dot(v, v)))

    def finish(x, it, method, r=None):
        """The answer and its info; ``r``: x's true residual where it is known already."""
        if r is None:
            x = perp(x)
            r = b - matvec(x)
        res = norm(r) / bnorm  # the true residual
        return _host(x), SolveInfo(method + suffix, it, res, res <= 10 * rtol)

    b = perp(xp.asarray(b, dtype=np.float64))
    bnorm = norm(b)
    name = solver if isinstance(solver, str) else (
        "preconditioned" if _is_linear_operator(solver) else getattr(solver, "__name__",
                                                                        "callable"))
    if bnorm == 0.0:
        return np.zeros(n), SolveInfo(name + suffix, 0, 0.0, True)
    if callable(solver) and not _is_linear_operator(solver):  # the caller's own solve
        out = solver(A, b, rtol=rtol)
        x, info = out if isinstance(out, tuple) else (out, None)
        x, mine = finish(xp.asarray(x, dtype=np.float64), 0, name)
        return x, (info if info is not None else mine)
    x = xp.zeros(n) if x0 is None else perp(xp.array(x0, dtype=np.float64))
    if solver == "auto" and coarse is None and preconditioner is None:
        solver = name = "deflated"
    project = None
    if solver == "cg":
        def precond(r):
            return r
    elif _is_linear_operator(solver):
        def precond(r):
            return perp(xp.asarray(solver.matvec(r)).ravel())
    elif solver == "auto":
        two = preconditioner
        if two is None:
            two = TwoLevel(A, coarse, block=block, reg=1e-14 if perp.trivial else 1e-10,
                           xp=xp, xsp=xsp, xla=xla, device=modules is not None, operator=Aop)

        def precond(r):
            return perp(two(r))

        if x0 is None:
            x = perp(two.coarse(b))
    else:
        smooth = block_jacobi(A, block, xp=xp, compiled=modules is None)

        def precond(r):
            return perp(smooth(r))

    if solver == "deflated" and deflation is not None and deflation.shape[1]:
        D = xp.asarray(deflation, dtype=np.float64)
        D = D if perp.trivial else D - perp.U @ (perp.U.T @ D)
        AD = A @ D if perp.trivial else perp(A @ D)
        w_, U_ = xp.linalg.eigh(D.T @ AD)
        keep = w_ > 1e-12 * max(float(w_.max()), 1e-300)  # columns of D in null(A) drop out
        Einv = (U_[:, keep] / w_[keep]) @ U_[:, keep].T

        def project(v):  # v - D E^+ (AD)^T v : A-orthogonal to span(D)
            return v - D @ (Einv @ (AD.T @ v))

        x = x + D @ (Einv @ (D.T @ (b - matvec(x))))

    r0 = b - matvec(x)
    x, it = pcg_iterations(matvec, precond, b, x, bnorm=bnorm, rtol=rtol, maxiter=maxiter,
                           dot=dot, project=project, r0=r0)
    # x as it came (the robust constraint's rough solves mostly stop there): its residual
    # is r0, one product fewer
    return finish(x, it, name, r=r0 if it == 0 and perp.trivial else None)


def _host(a) -> np.ndarray:
    """A device array as a host numpy array (numpy arrays pass through)."""
    return a.get() if hasattr(a, "get") and not isinstance(a, np.ndarray) else np.asarray(a)
