"""GPU backend of the per-frame solve: the reduced Killing system and its PCG on a device.

The code is written once against an *array module* ``xp`` with its sparse and
dense linear-algebra companions ``xsp`` and ``xla`` (:func:`array_modules`):
numpy, :mod:`scipy.sparse` and :mod:`scipy.linalg` on the CPU (which is how
the tests run it), CuPy, :mod:`cupyx.scipy.sparse` and
:mod:`cupyx.scipy.linalg` on an NVIDIA GPU. CuPy is imported only when
``backend="cupy"`` is asked for.

What runs on the device (``Tracker(backend="cupy")`` uses :func:`solve_xp`):

- the reduced system ``Z^T K Z a = -Z^T K w`` of paper eq. 12 can be
  assembled there from the stencil blocks of
  :func:`isotrack.core.killing.stencil_blocks` (:func:`reduced_system_xp`, the
  numpy reference :func:`isotrack.core.killing.reduced_system` run with
  ``xp``). The tracker does not: its host kernel
  (:func:`isotrack.core.killing.band_system`, 12 ms at 75^3) never forms the
  1 KB-per-vertex blocks that this path would have to build and ship, so it
  assembles on the host and ships the CSR matrix (14 MB at 75^3). Which is
  faster on a given GPU is still to be measured;
- the whole two-level preconditioned conjugate gradients of
  :func:`isotrack.core.solvers.solve` (``solver="auto"``): block-Jacobi smoothing,
  the Galerkin coarse matrix ``P^T A P`` and its dense Cholesky factorisation
  (the coarse space has a few thousand unknowns, which a GPU factorises in
  milliseconds), the triangular solves of every coarse correction, and the
  projection onto the complement of a known null space (:func:`solve_xp`).

What stays on the host: the level-set values, fast marching and the narrow
band (:mod:`isotrack.core.band`), the assembly, the tangent frames and the
normal part, the aggregation basis ``P``
(:func:`isotrack.core.killing.aggregate_killing_basis`) and the null space
(``Tracker._slow_modes``); they are transferred once per frame.

The results equal the CPU path (:func:`isotrack.core.killing.reduced_system` and
:func:`isotrack.core.solvers.solve`) to 1e-6 relative; the tests assert 1e-14 for
the matrix and 1e-8 for the solution with the numpy modules, and 1e-6 between
the CuPy and numpy modules where a GPU is present.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .solvers import SolveInfo, pcg_iterations

__all__ = ["array_modules", "reduced_system_xp", "solve_xp", "to_host"]

BACKENDS = ("numpy", "cupy")
_CUPY_NEEDS = "backend='cupy' needs CuPy (pip install cupy-cuda12x) and an NVIDIA GPU"


def array_modules(backend: str):
    """The array module, its sparse module and its dense linear algebra for ``backend``.

    ``"numpy"`` gives ``(numpy, scipy.sparse, scipy.linalg)``; ``"cupy"`` gives
    ``(cupy, cupyx.scipy.sparse, cupyx.scipy.linalg)``, imported here, and
    raises :class:`~isotrack.core.errors.InputError` (one line) when CuPy is not
    installed or no CUDA device can be used.
    """
    if backend == "numpy":
        import scipy.linalg
        import scipy.sparse

        return np, scipy.sparse, scipy.linalg
    if backend != "cupy":
        raise InputError(f"backend must be one of {BACKENDS}, got {backend!r}")
    try:
        import cupy
    except ImportError as e:
        if isinstance(e, ModuleNotFoundError) and e.name == "cupy":
            why = "cupy is not installed"
        else:
            why = f"cupy failed to import ({_one_line(e)})"
        raise InputError(f"{_CUPY_NEEDS}; {why}") from e
    try:
        count = int(cupy.cuda.runtime.getDeviceCount())
        why = "no CUDA device was found"
    except Exception as e:  # CUDARuntimeError without a driver, and the like
        count, why = 0, f"no CUDA device could be used ({_one_line(e)})"
    if count < 1:
        raise InputError(f"{_CUPY_NEEDS}; {why}")
    try:
        import cupyx.scipy.linalg
        import cupyx.scipy.sparse
    except ImportError as e:
        raise InputError(f"{_CUPY_NEEDS}; cupyx.scipy failed to import ({_one_line(e)})") from e
    return cupy, cupyx.scipy.sparse, cupyx.scipy.linalg


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def to_host(a) -> np.ndarray:
    """A device array as a host numpy array (numpy arrays pass through)."""
    return a.get() if hasattr(a, "get") and not isinstance(a, np.ndarray) else np.asarray(a)


def _backend_name(xp) -> str:
    return xp.__name__.split(".")[0]


def reduced_system_xp(blocks, nbr, present, Z, w, xp, xsp):
    """Reduced matrix ``Z^T K Z`` and right-hand side ``-Z^T K w`` (paper eq. 12) in ``xp``.

    :func:`isotrack.core.killing.reduced_system` itself (unknown ``i*(d-1) + s``),
    run with the array module ``xp`` on the host arrays of
    :func:`isotrack.core.killing.stencil_blocks`, the tangent frames ``Z``
    (nv, d, d-1) and the normal part ``w`` (nv, d), transferred.

    Returns
    -------
    A : (n, n) ``xsp.csr_matrix`` on the device
    rhs : (n,) ``xp`` array on the device
    """
    from .killing import reduced_system

    def dev(a, dtype):
        return xp.asarray(np.ascontiguousarray(a), dtype=dtype)

    return reduced_system(dev(blocks, np.float64), dev(nbr, nbr.dtype), dev(present, bool),
                          dev(Z, np.float64), dev(w, np.float64), xp=xp, xsp=xsp)


def _device_csr(M, xp, xsp):
    """``M`` (host scipy or device sparse) as a CSR matrix of ``xsp``."""
    if xsp.issparse(M):
        return M.tocsr()
    import scipy.sparse as sp

    if not sp.issparse(M):
        raise TypeError(f"expected a sparse matrix, got {type(M).__name__}")
    M = sp.csr_matrix(M)
    idx = np.int32 if max(M.nnz, *M.shape) < np.iinfo(np.int32).max else np.int64
    return xsp.csr_matrix((xp.asarray(M.data, dtype=np.float64),
                           xp.asarray(M.indices.astype(idx, copy=False)),
                           xp.asarray(M.indptr.astype(idx, copy=False))), shape=M.shape)


def _block_jacobi_xp(A, q: int, xp):
    """:func:`.solvers.block_jacobi` in ``xp``: ``r -> M r``, M the q x q block inverse.

    The block entries are read from the diagonals of A (``A.diagonal(k)``),
    which both scipy and cupyx provide; q = 2 uses the closed-form inverse.
    """
    n = A.shape[0] // q
    if q == 1:
        inv = 1.0 / A.diagonal()
        return lambda r: inv * r
    if q == 2:
        diag = A.diagonal()
        a, c = diag[0::2], diag[1::2]
        b = A.diagonal(1)[0::2]
        det = a * c - b * b
        ia, ib, ic = c / det, -b / det, a / det

        def apply(r):
            r0, r1 = r[0::2], r[1::2]
            return xp.stack([ia * r0 + ib * r1, ib * r0 + ic * r1], axis=1).ravel()

        return apply
    # general q: entry (s, t) of block m is diagonal(t - s)[m q + min(s, t)]
    diags = {k: A.diagonal(k) for k in range(-q + 1, q)}
    start = xp.arange(n) * q
    blocks = xp.stack([xp.stack([diags[t - s][start + min(s, t)] for t in range(q)], axis=1)
                       for s in range(q)], axis=1)  # (n, q, q)
    inv = xp.linalg.inv(blocks)
    return lambda r: xp.einsum("nst,nt->ns", inv, r.reshape(n, q)).ravel()


def _dense_coarse_solver(Ac, xp, xla, reg=1e-14):
    """``r -> Ac^-1 r`` by a dense Cholesky of the regularised Galerkin matrix on the device.

    Regularised like :class:`isotrack.core.solvers.TwoLevel` (``reg`` of the
    largest diagonal entry: 1e-10 where A has a null space, so coarse null
    modes of a symmetric shape stay harmless, round-off level otherwise).
    Should the factorisation still fail (it does not for a PSD matrix), an
    eigen-decomposition pseudo-inverse takes its place.
    """
    m = Ac.shape[0]
    if m == 0:
        return lambda r: xp.zeros(0)
    Ac = 0.5 * (Ac + Ac.T)  # the sparse triple product is symmetric only up to rounding
    reg = reg * max(float(xp.abs(xp.diagonal(Ac)).max()), 1e-300)
    i = xp.arange(m)
    Ac[i, i] += reg
    try:
        L = xp.linalg.cholesky(Ac)  # CuPy does not raise: it returns NaN
        ok = bool(xp.isfinite(L).all())
    except np.linalg.LinAlgError:
        ok = False
    if ok:
        def solve(r):
            y = xla.solve_triangular(L, r, lower=True, check_finite=False)
            return xla.solve_triangular(L, y, lower=True, trans="T", check_finite=False)

        return solve
    lam, V = xp.linalg.eigh(Ac)
    keep = lam > 1e-12 * max(float(lam.max()), 1e-300)
    inv = xp.where(keep, 1.0 / xp.where(keep, lam, 1.0), 0.0)
    return lambda r: V @ (inv * (V.T @ r))


def solve_xp(A, b, *, P, null_space, block, rtol, maxiter=None, xp, xsp, xla):
    """Two-level preconditioned CG of ``solvers.solve(solver="auto")`` on the device.

    Parameters
    ----------
    A : (n, n) ``xsp`` CSR matrix (a host scipy matrix is transferred)
        Symmetric positive semi-definite.
    b : (n,) ``xp`` or host array
    P : (n, m) host scipy CSR matrix, or None
        Prolongation of the two-level preconditioner
        (:func:`isotrack.core.killing.aggregate_killing_basis`); transferred. None
        leaves block-Jacobi PCG (method ``"pcg-<backend>"``).
    null_space : (n, k) host array with orthonormal columns, or None
        Known (near-)null space: the system is solved on its orthogonal
        complement, the least-norm solution for an exact null space.
    block : int
        Smoother block size: 2 in 3D (the closed-form 2 x 2 block-Jacobi
        inverse), 1 in 2D.
    rtol : float
        Stop when ``||b - A x|| <= rtol ||b||`` (on the complement).
    maxiter : int, optional
        Default ``max(1000, 2 n)``.

    The preconditioner is one V(1,1) cycle of :class:`isotrack.core.solvers.TwoLevel`
    (damped block Jacobi with weight 0.7 around the Galerkin coarse correction
    ``P (P^T A P)^-1 P^T``, the coarse matrix factorised by a dense Cholesky),
    and the iteration starts from the coarse solution, as in
    :func:`isotrack.core.solvers.solve`.

    Returns
    -------
    x : (n,) host numpy array
    info : SolveInfo
        Method ``"auto-<backend>"``, iterations, the true final relative
        residual, and ``converged = residual <= 10 rtol``.
    """
    name = _backend_name(xp)
    omega = 0.7
    A = _device_csr(A, xp, xsp)
    n = A.shape[0]
    maxiter = max(1000, 2 * n) if maxiter is None else int(maxiter)
    U = None
    if null_space is not None and null_space.shape[1]:
        U = xp.asarray(np.ascontiguousarray(null_space), dtype=np.float64)

    def perp(v):  # the orthogonal complement of the (near-)null space
        return v if U is None else v - U @ (U.T @ v)

    def matvec(v):  # perp A perp, symmetric on the complement
        return perp(A @ v)

    def dot(u, v) -> float:
        return float(xp.dot(u, v))

    b = perp(xp.asarray(b, dtype=np.float64))
    bnorm = float(xp.linalg.norm(b))
    method = ("auto-" if P is not None else "pcg-") + name
    if bnorm == 0.0:
        return np.zeros(n), SolveInfo(method, 0, 0.0, True)
    smooth = _block_jacobi_xp(A, int(block), xp)
    if P is not None:
        Pd = _device_csr(P, xp, xsp)
        PT = Pd.T.tocsr()
        coarse_solve = _dense_coarse_solver((PT @ (A @ Pd)).toarray(), xp, xla,
                                            reg=1e-14 if U is None else 1e-10)

        def coarse(r):  # the Galerkin coarse correction P (P^T A P)^-1 P^T r
            return Pd @ coarse_solve(PT @ r)

        def precond(r):  # one V(1,1) cycle, then onto the complement
            x = omega * smooth(r)
            x = x + coarse(r - A @ x)
            return perp(x + omega * smooth(r - A @ x))

        x = perp(coarse(b))
    else:
        def precond(r):
            return perp(smooth(r))

        x = xp.zeros(n)

    x, it = pcg_iterations(matvec, precond, b, x, bnorm=bnorm, rtol=rtol, maxiter=maxiter,
                           dot=dot)
    x = perp(x)
    # the true residual, not the recursively updated one
    res = float(xp.linalg.norm(b - matvec(x))) / bnorm
    return to_host(x), SolveInfo(method, it, res, res <= 10 * rtol)
