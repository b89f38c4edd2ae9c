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
  :func:`isotrack.core.solvers.solve` (``solver="auto"``), the very code the
  host runs, given the device's modules (``modules=array_modules("cupy")``):
  block-Jacobi smoothing, the Galerkin coarse matrix ``P^T A P`` and its
  dense Cholesky factorisation (the coarse space has a few thousand
  unknowns, which a GPU factorises in milliseconds), the triangular solves of
  every coarse correction, and the projection onto the complement of a
  known null space. :func:`solve_xp` is that call;
- on sampled data, the robust constraint's reweighted solves
  (:mod:`isotrack.core.robust`): the penalised stiffness is converted and
  sent once a frame (:class:`DeviceBlockMatrix`), each reweighting rewrites
  its diagonal blocks there, and one two-level preconditioner, built for the
  first solve, serves them all (built again where the smoothing length
  shortens), as on the host.

What stays on the host: the level-set values, fast marching and the narrow
band (:mod:`isotrack.core.band`), the assembly, the tangent frames and the
normal part, the coarse space ``P``
(:func:`isotrack.core.solvers.killing_coarse_space`) and the null space
(:func:`isotrack.core.solvers.slow_modes`); they are transferred once per frame.

The results equal the CPU path (:func:`isotrack.core.killing.reduced_system` and
:func:`isotrack.core.solvers.solve`) to 1e-6 relative; the tests assert 1e-14 for
the matrix and 1e-8 for the solution with the numpy modules, and 1e-6 between
the CuPy and numpy modules where a GPU is present.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .killing import reduced_system
from .solvers import _host, block_jacobi, solve

__all__ = ["DeviceBlockMatrix", "array_modules", "reduced_system_xp", "solve_xp", "to_host"]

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

    return _host(a)


class DeviceBlockMatrix:
    """A host matrix in block rows as a CSR matrix of the device, whose diagonal blocks
    are rewritten in place.

    The robust constraint's reweightings change the stiffness's diagonal blocks
    alone (:class:`isotrack.core.robust.Penalised` writes its penalty there):
    the pattern and every other entry are converted and sent once a frame,
    each reweighting the ``nv q^2`` entries of the diagonal blocks. Each solve
    converted and sent the whole matrix before (3 a frame: 7 ms of conversion
    each on the host at 64^3 and 44 ms at 128^3, and a transfer of ``12 nnz``
    bytes, 163 MB there).

    Parameters
    ----------
    A : :class:`isotrack.core.solvers.blocks.BlockOperator`
        Host block rows (shared blocks too), q x q blocks.
    modules : (xp, xsp, xla)
        The device's (:func:`array_modules`; the numpy modules run it on the host).

    Attributes
    ----------
    matrix : (n, n) ``xsp`` CSR matrix
        A as it was at the last :meth:`update`.
    """

    def __init__(self, A, modules):
        from .solvers.twolevel import to_csr

        xp, xsp, _ = modules
        q = A.blocks.shape[1]
        nv = len(A.bptr) - 1
        csr = A.tocsr()
        # scipy's BSR -> CSR keeps every stored entry: row (i, s) holds its block row's
        # blocks in their order, q entries each, so the diagonal block's entries are at
        # a fixed offset in each of its q rows
        if not np.array_equal(np.diff(csr.indptr), np.repeat(np.diff(A.bptr) * q, q)):
            raise ValueError("DeviceBlockMatrix: the CSR form lost the block layout")
        own = A.own - A.bptr[:-1]  # the diagonal block's place in its block row
        start = csr.indptr[:-1].reshape(nv, q) + (own * q)[:, None]  # (nv, q): row (i, s)
        pos = (start[:, :, None] + np.arange(q)).reshape(-1)  # entry (i, s, t), C order
        self.xp = xp
        self.matrix = to_csr(csr, xp, xsp)
        self._pos = xp.asarray(pos.astype(self.matrix.indices.dtype, copy=False))

    def update(self, A):
        """``matrix`` with A's diagonal blocks as they are now (A: the block rows given at
        construction, rewritten); returns it."""
        blocks = np.ascontiguousarray(A.diagonal_blocks(), dtype=np.float64).reshape(-1)
        self.matrix.data[self._pos] = self.xp.asarray(blocks)
        return self.matrix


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

    def dev(a, dtype):
        return xp.asarray(np.ascontiguousarray(a), dtype=dtype)

    return reduced_system(dev(blocks, np.float64), dev(nbr, nbr.dtype), dev(present, bool),
                          dev(Z, np.float64), dev(w, np.float64), xp=xp, xsp=xsp)


def solve_xp(A, b, *, P, null_space, block, rtol, maxiter=None, xp, xsp, xla):
    """The two-level CG of :func:`isotrack.core.solvers.solve` with the modules ``xp, xsp, xla``.

    ``solve(A, b, solver="auto" if P is not None else "pcg", coarse=P, ...,
    modules=(xp, xsp, xla))``: the same preconditioner, CG loop and
    null-space projection as on the host, its coarse matrix factorised by a
    dense Cholesky on a device.

    Parameters
    ----------
    A : (n, n) ``xsp`` CSR matrix (a host scipy matrix is transferred)
    b : (n,) ``xp`` or host array
    P : (n, m) host scipy CSR matrix, or None (block-Jacobi PCG)
    null_space : (n, k) host array with orthonormal columns, or None
    block : int
        Smoother block size (2 in 3D, 1 in 2D).
    rtol : float
    maxiter : int, optional

    Returns
    -------
    x : (n,) host numpy array
    info : SolveInfo
        Method ``"auto-<module>"`` (or ``"pcg-<module>"``).
    """

    return solve(A, b, solver="auto" if P is not None else "pcg", coarse=P,
                 null_space=null_space, block=int(block), rtol=rtol, maxiter=maxiter,
                 modules=(xp, xsp, xla))


def _block_jacobi_xp(A, q: int, xp):
    """:func:`isotrack.core.solvers.block_jacobi` with the array module ``xp``."""

    return block_jacobi(A, q, xp=xp, compiled=False)  # the device's code, in any module
