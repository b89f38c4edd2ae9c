"""The two-level preconditioner, written once over an array module ``xp``.

numpy with :mod:`scipy.sparse` on the host, CuPy with :mod:`cupyx.scipy.sparse`
on a GPU (:func:`isotrack.core.gpu.array_modules`); only the factorisation of
the small coarse matrix differs: a banded Cholesky in the reverse Cuthill-McKee
order on the host (a sparse LU where that band is wide), a dense Cholesky on a
device (a few thousand unknowns, milliseconds there).
"""

from __future__ import annotations

import numpy as np

from .blocks import BlockOperator, block_rows_of, host_operator

__all__ = ["TwoLevel", "block_jacobi", "to_csr", "GAUSS_SEIDEL_BLOCKS"]


def to_csr(M, xp, xsp):
    """``M`` (host scipy or ``xsp`` sparse) as a CSR matrix of ``xsp``."""
    if isinstance(M, BlockOperator):  # host block rows (shared blocks too): scipy's CSR
        M = M.tocsr()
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


def _host_diagonal_blocks(A, q: int) -> np.ndarray:
    """The q x q diagonal blocks ``(n / q, q, q)`` of a host matrix or :class:`BlockOperator`."""
    if getattr(A, "format", None) == "bsr":  # its own blocks, no pass over the rows
        A = BlockOperator(block_rows_of(A, q), A.shape)
    if isinstance(A, BlockOperator):
        return A.diagonal_blocks()
    from .._kernels import block_diagonal

    return block_diagonal(A.tocsr(), q)


def block_jacobi(A, q: int, *, xp=np, compiled=None):
    """Inverse of the q x q diagonal blocks of A, as a function ``r -> M r``.

    The block entries are read from the diagonals of A (``A.diagonal(k)``,
    which scipy and cupyx both provide), or on the host by one compiled pass
    over the rows (:func:`isotrack.core._kernels.block_diagonal`); q = 2 and
    q = 3 use closed-form inverses (the blocks are symmetric).

    Parameters
    ----------
    A : (n, n) sparse matrix of the array module ``xp``, n a multiple of q
        (on the host also a :class:`~isotrack.core.solvers.blocks.BlockOperator`,
        whose diagonal blocks are read as they are)
    q : int
    compiled : bool, optional
        Read the blocks with the compiled kernel (or from the block rows);
        default on the host only (False runs the device's code on host arrays).
    """
    compiled = (xp is np) if compiled is None else bool(compiled)
    n = A.shape[0] // q
    if q == 1:
        inv = 1.0 / A.diagonal()
        return lambda r: inv * r
    if q == 2:
        if compiled:  # one pass over the rows for the three entries (scipy: one per diagonal)
            blocks = _host_diagonal_blocks(A, 2)
            a, b, c = blocks[:, 0, 0], blocks[:, 0, 1], blocks[:, 1, 1]
        else:
            diag = A.diagonal()
            a, c = diag[0::2], diag[1::2]
            b = A.diagonal(1)[0::2]  # A[2j, 2j+1]
        ia, ib, ic = _inverse_2x2_entries(a, b, c)

        def apply(r):
            r0, r1 = r[0::2], r[1::2]
            out = xp.empty_like(r)
            out[0::2] = ia * r0 + ib * r1
            out[1::2] = ib * r0 + ic * r1
            return out

        return apply
    if compiled and q == 3:  # one compiled pass: 3x numpy's einsum over the blocks
        return _diagonal_product(_host_inverse_blocks(A, q))
    if compiled:  # one pass over the rows for every entry of the blocks
        blocks = _host_diagonal_blocks(A, q)
    else:  # entry (s, t) of block m is diagonal(t - s)[m q + min(s, t)]
        diags = {k: A.diagonal(k) for k in range(-q + 1, q)}
        start = xp.arange(n) * q
        blocks = xp.stack([xp.stack([diags[t - s][start + min(s, t)] for t in range(q)],
                                    axis=1) for s in range(q)], axis=1)  # (n, q, q)
    inv = _inverse_3x3(blocks, xp, compiled) if q == 3 else xp.linalg.inv(blocks)
    return lambda r: xp.einsum("nst,nt->ns", inv, r.reshape(n, q)).ravel()


def _diagonal_product(inv):
    """``r -> inv_i r_i`` over q x q blocks ``inv`` (n, q, q), by the compiled block product
    (:func:`isotrack.core._kernels.block_matvec`) of the block diagonal: at 75^3 (21,840
    blocks) 0.15-0.18 ms where numpy's ``einsum("nst,nt->ns")`` takes 0.48, at 256^3
    3.2-3.7 against 10.1 ms, twice in every cycle of the two-level preconditioner (2 x 2
    blocks gain nothing over their closed form: 42 against 44 us at 200^2)."""
    from .._kernels import block_matvec

    n = len(inv)
    inv = np.ascontiguousarray(inv, dtype=float)
    bptr, bind = np.arange(n + 1, dtype=np.int64), np.arange(n, dtype=np.int32)
    return lambda r: block_matvec(bptr, bind, inv, np.ascontiguousarray(r, dtype=float))


def _inverse_2x2_entries(a, b, c):
    """``(ia, ib, ic)``: the closed-form inverse of the symmetric 2 x 2 blocks
    ``[[a, b], [b, c]]``, vectorised over the blocks."""
    det = a * c - b * b
    return c / det, -b / det, a / det


def _host_inverse_blocks(A, q: int) -> np.ndarray:
    """The inverses ``(n / q, q, q)`` of the q x q diagonal blocks (q 2 or 3, symmetric) of a
    host matrix or :class:`BlockOperator`, in closed form."""
    blocks = _host_diagonal_blocks(A, q)
    if q == 3:
        return _inverse_3x3(blocks, np, True)
    ia, ib, ic = _inverse_2x2_entries(blocks[:, 0, 0], blocks[:, 0, 1], blocks[:, 1, 1])
    out = np.empty_like(blocks)
    out[:, 0, 0], out[:, 1, 1] = ia, ic
    out[:, 0, 1] = out[:, 1, 0] = ib
    return out


def _inverse_3x3(M, xp, compiled):
    """Inverses of symmetric positive definite 3 x 3 blocks ``(n, 3, 3)`` by their adjugates:
    one compiled pass on the host (:func:`isotrack.core._kernels.inverse_3x3`), else
    vectorised cofactors (4x faster than LAPACK's batched ``inv`` on 20k blocks)."""
    from .._kernels import inverse_3x3, inverse_3x3_reference

    return inverse_3x3(M) if compiled else inverse_3x3_reference(M, xp)


#: Block sizes whose host matrices take the Gauss-Seidel smoother by default
#: (``TwoLevel(smoother="auto")``). Values-only frames, fields in one process with the two
#: smoothers alternated (8 rounds, min of the rounds' mins / their median): the robust
#: constraint's 3 x 3 blocks, 75^3 71.9 / 87.1 -> 62.2 / 68.0 ms (4.0 -> 2.2 iterations),
#: the sampled bar at 48^3 39.2 / 41.7 -> 34.2 / 38.2 ms (15.8 -> 10.8). The exact
#: constraint's 2 x 2 blocks (own blocks, not shared) gain since the backward sweep reads a
#: row's blocks in decreasing order (:func:`isotrack.core._kernels.block_gauss_seidel`):
#: its solves alone, the two smoothers alternated 6-8 rounds (min, ms a solve), a 75^3
#: shear 56.0 -> 47.2 (18.8 -> 13.4 iterations), mean curvature flow 40^3 11.7 -> 9.6,
#: Spot sheared 48^3 9.6 -> 7.8, the analytic shear 75^3 103.3 -> 95.8 (35.3 -> 25.7),
#: bar 48^3 10.5 -> 8.2, blob 48^3 20.5 -> 16.3. The robust constraint's 2 x 2 blocks in 2D
#: (shared, in the rows' order) gained at once: 200^2 10.6 / 11.9 -> 10.0 / 11.0 ms a field,
#: the rotating square 12.2 / 12.9 -> 10.5 / 11.7, 11.0 -> 8.1 iterations.
GAUSS_SEIDEL_BLOCKS = (2, 3)


#: The coarse matrix takes a banded Cholesky (:func:`_banded_coarse_solver`) where its
#: band after the reverse Cuthill-McKee ordering costs at most ``BANDED_WORK`` (m b^2 for
#: m unknowns and half-bandwidth b) and its storage ``BANDED_BYTES``; else the sparse LU.
BANDED_WORK = 4e9
BANDED_BYTES = 64 << 20


def _host_coarse_solver(Ac, reg):
    """``r -> (Ac + shift)^-1 r`` on the host: the banded Cholesky of the Galerkin matrix
    where its band is narrow (:func:`_banded_coarse_solver`), else its sparse LU."""
    from scipy.sparse.linalg import splu

    Ac = Ac.tocsr(copy=True)  # (the Galerkin product's own format: no conversion)
    diag = Ac.diagonal()
    Ac.setdiag(diag + reg * max(float(abs(diag).max(initial=0.0)), 1e-300))
    if Ac.shape[0] == 0:
        return lambda r: np.zeros(0)
    solve = _banded_coarse_solver(Ac)
    if solve is not None:
        return solve
    # Ac + reg I is symmetric positive definite: symmetric mode without pivoting
    # (a Cholesky in LU's clothes) keeps the ordering's sparsity, 3x faster than pivoting
    lu = splu(Ac.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options=dict(SymmetricMode=True))
    return lu.solve


def _banded_coarse_solver(Ac):
    """``r -> Ac^-1 r`` by LAPACK's banded Cholesky (``dpbtrf``) of Ac's lower triangle in
    the reverse Cuthill-McKee order, or None where that band costs more than
    ``BANDED_WORK`` or ``BANDED_BYTES``, or the factorisation fails (Ac not positive
    definite to round-off).

    A values-only 75^3 frame's coarse matrix (910 unknowns, 52k entries, half-bandwidth
    160-250 in that order) factorises in 2.4 ms where SuperLU took 5.3 (a shear frame's two
    in 3.6 against 8.3), its solves 0.11-0.16 against 0.25-0.29 ms; at 256^3 (7355
    unknowns, half-bandwidth 477, 28 MB) 44-45 against 125-164 ms, its solves 2.6 against
    3.2 ms (one BLAS thread; the ordering and the band's copy included). The band is read
    from the matrix's entries through the inverse permutation, on the Galerkin product's
    own CSR (permuting the matrix's rows and columns, after a round trip through CSC, took
    2 ms more at 75^3 and 20 ms more at 256^3). The coarse operator is then exactly
    symmetric (the lower triangle is read; the Galerkin product is symmetric to round-off).
    """
    from scipy.linalg.lapack import dpbtrf, dpbtrs
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    m = Ac.shape[0]
    A = Ac.tocsr()
    A.sum_duplicates()  # sorted, one entry a position: the ordering's ties are broken by
    p = reverse_cuthill_mckee(A, symmetric_mode=True)  # the index order, the band takes one
    inv = np.empty_like(p)  # entry (i, j) of A is entry (inv[i], inv[j]) of A[p][:, p]
    inv[p] = np.arange(m, dtype=p.dtype)
    A = A.tocoo()
    rows, cols = inv[A.row], inv[A.col]
    low = rows >= cols
    rows, cols = rows[low], cols[low]
    bw = int((rows - cols).max(initial=0))
    if m * float(bw) ** 2 > BANDED_WORK or 8 * (bw + 1) * m > BANDED_BYTES:
        return None
    # LAPACK's lower band storage, ab[i - j, j] = A[i, j], in Fortran order: factorised in
    # place (a C-ordered one is copied first: twice the band's memory)
    ab = np.zeros((bw + 1, m), order="F")
    ab[rows - cols, cols] = A.data[low]
    A = low = rows = cols = None
    c, info = dpbtrf(ab, lower=1, overwrite_ab=1)
    if info != 0:
        return None

    def solve(r):
        x, _ = dpbtrs(c, np.asarray(r, dtype=float)[p], lower=1)
        return x[inv]

    return solve


def _dense_coarse_solver(Ac, xp, xla, reg):
    """``r -> Ac^-1 r`` by a dense Cholesky of the regularised Galerkin matrix (device).

    Should the factorisation fail (it does not for a PSD matrix), an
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


class TwoLevel:
    """Symmetric two-level preconditioner (one V(1,1) cycle) for PSD ``A``, in any ``xp``.

    Smoother: damped block-Jacobi with weight ``omega``, or on the host a block
    Gauss-Seidel sweep forward before the coarse correction and backward after it
    (:func:`isotrack.core._kernels.block_gauss_seidel`; the cycle stays symmetric);
    coarse correction: the Galerkin matrix ``P^T A P`` factorised once (regularised by ``reg``
    times its largest diagonal entry). Where A has a null space (a symmetric
    shape, Theorem 3) the caller passes ``reg=1e-10`` so that the coarse null
    modes stay harmless; otherwise ``P^T A P`` is positive definite and
    ``reg`` only guards against round-off: a larger shift would cost the
    exact coarse solve of a rigid motion (a shift of 1e-10 left a 1.5e-7
    residual on the 50^3 ellipsoid, 10 extra iterations).

    Parameters
    ----------
    A : (n, n) sparse matrix of ``xsp``
    P : (n, m) sparse matrix (host scipy, transferred, or of ``xsp``)
    block : int
        Size of the smoother's diagonal blocks.
    omega : float
        Block-Jacobi's damping.
    smoother : {"auto", "jacobi", "gauss-seidel"}
        "auto" (default): Gauss-Seidel on the host for 2 x 2 and 3 x 3 blocks in block
        rows (:data:`GAUSS_SEIDEL_BLOCKS`), else block-Jacobi. Gauss-Seidel takes
        the host's block rows.
    reg : float
        Relative diagonal shift of the coarse matrix.
    xp, xsp, xla : modules
        The array module and its sparse and dense linear algebra; default the host's.
    device : bool, optional
        The device's strategy: the Galerkin matrix by two sparse products and
        a dense Cholesky; default for any module but numpy. ``device=True``
        with the numpy modules runs that code on the host (the tests do).
    operator : optional
        What ``A @ x`` the residuals take (an equal operator, e.g. the
        :func:`host_operator` the caller has built already); default A's own.
    """

    def __init__(self, A, P, *, block=1, omega=0.7, reg=1e-14, xp=np, xsp=None, xla=None,
                 device=None, operator=None, smoother="auto"):
        if xsp is None:
            import scipy.sparse as xsp
        device = (xp is not np) if device is None else bool(device)
        self.xp, self.omega = xp, float(omega)
        # the residuals' products: A's block rows on the host (host_operator)
        self.A = operator if operator is not None else (A if device else host_operator(A, block))
        self.P = P if xsp.issparse(P) else to_csr(P, xp, xsp)
        # restriction: on the host by P's aggregates where it has them (the same floats as
        # P's transpose, which is not built: 107 MB at 256^3), else P^T once (a transposed
        # view makes each product slow)
        self._aggregation = None if device else getattr(P, "aggregation", None)
        self.PT = self.P.T.tocsr() if self._aggregation is None else None
        if device and xla is None:
            raise ValueError("TwoLevel on a device needs its dense linear algebra (xla)")
        self._block, self._device, self._xla, self._reg = block, device, xla, reg
        self._own_operator = operator is None
        self._columns = self.P.shape[1]
        rows = not device and isinstance(self.A, BlockOperator) and block in (2, 3)
        if smoother == "auto":
            smoother = "gauss-seidel" if rows and block in GAUSS_SEIDEL_BLOCKS else "jacobi"
        if smoother not in ("jacobi", "gauss-seidel"):
            raise ValueError(f"smoother must be 'auto', 'jacobi' or 'gauss-seidel', got "
                             f"{smoother!r}")
        if smoother == "gauss-seidel" and not rows:
            raise ValueError("the Gauss-Seidel smoother takes a host matrix in 2 x 2 or "
                             "3 x 3 block rows")
        self.smoother = smoother
        self._factorise(A)

    def refresh(self, A):
        """Build the smoother and the coarse factor again for ``A``, the same prolongation.

        For a matrix that has changed much since this preconditioner was built (the
        robust constraint's penalty times 4 where it shortens its smoothing length:
        :func:`isotrack.core.robust.robust_solve`); ``A`` has the pattern of the first.
        The residuals take ``A`` too, unless an ``operator`` was given (which must then
        apply it).
        """
        if self._own_operator:
            self.A = A if self._device else host_operator(A, self._block)
        self.smooth = self._inverse = self._coarse_solve = None  # the old ones go first
        self._factorise(A)

    def _factorise(self, A):
        """The smoother's inverse blocks and the factorised Galerkin matrix of ``A``."""
        xp, device = self.xp, self._device
        blockwise = isinstance(self.A, BlockOperator)  # the smoother's and Galerkin's rows
        if self.smoother == "gauss-seidel":  # the sweeps read the diagonal blocks' inverses
            self.smooth, self._inverse = None, _host_inverse_blocks(self.A, self._block)
        else:
            self._inverse = None
            self.smooth = block_jacobi(self.A if blockwise else A, self._block, xp=xp,
                                       compiled=not device)
        if device:
            self._coarse_solve = _dense_coarse_solver((self.PT @ (A @ self.P)).toarray(), xp,
                                                      self._xla, self._reg)
            return
        from .coarse import aggregation_galerkin, sparse_galerkin

        # compiled by aggregates for our own prolongations (galerkin_product's two ways)
        rows = self.A.rows if blockwise else None
        Ac = aggregation_galerkin(A, self._aggregation, self._columns, rows=rows)
        if Ac is None:  # (P is kept where the compiled product does not apply)
            Ac = sparse_galerkin(A, self.P)
        else:  # products by aggregates: P's CSR (its column indices, 32 MB at 256^3) is
            self.P = None  # not held through the solve
        self._coarse_solve = _host_coarse_solver(Ac, self._reg)

    def restrict(self, r):
        """``P^T r``."""
        ag = self._aggregation
        return self.PT @ r if ag is None else ag.restrict(r)

    def coarse(self, r):
        """The Galerkin coarse correction ``P (P^T A P)^-1 P^T r``."""
        ag = self._aggregation
        y = self._coarse_solve(self.restrict(r))
        return self.P @ y if ag is None else ag.prolong(y)

    def __call__(self, r):
        if self.smoother == "gauss-seidel":
            return self._gauss_seidel_cycle(r)
        w = self.omega
        x = self.smooth(r)
        x *= w
        t = self._residual(r, x)
        x += self.coarse(t)
        t = self._residual(r, x, out=t)
        t = self.smooth(t)
        t *= w
        x += t
        return x  # the floats of w S r, + C (r - A x), + w S (r - A x), without their copies

    def _gauss_seidel_cycle(self, r):
        """A forward sweep from zero, the coarse correction of its residual, a backward
        sweep: symmetric, as the backward sweep is the forward one's transpose."""
        from .._kernels import block_gauss_seidel

        A = self.A
        r = np.ascontiguousarray(r, dtype=float)
        x, t = np.empty_like(r), np.empty_like(r)
        # the forward sweep writes its residual r - A x as well (A is symmetric), without
        # a product of A of its own: it reads each block once for both
        block_gauss_seidel(A.bptr, A.bind, A.blocks, self._inverse, r, x, kind=A.kind,
                           residual=t)
        x += self.coarse(t)
        return block_gauss_seidel(A.bptr, A.bind, A.blocks, self._inverse, r, x, kind=A.kind,
                                  forward=False)

    def _residual(self, r, x, out=None):
        """``r - A x``, in ``out`` where given (and on the host, A's product too)."""
        if isinstance(self.A, BlockOperator):
            out = self.A.matvec(x, out=out)
        else:
            out = self.A @ x
        return self.xp.subtract(r, out, out=out)
