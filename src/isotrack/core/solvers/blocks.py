"""Host matrices in block rows (block-CSR): the products and parts the solvers take from them.

The Killing systems have q x q blocks (q unknowns per band vertex): the
reduced system (q = d - 1, written as CSR in block layout by the assembly)
and the full-field system of the robust constraint (q = d, written as
scipy BSR). Kept as block rows ``(bptr, bind, blocks)`` they give

- :class:`BlockOperator`: ``A @ x`` by the compiled block product
  (:func:`isotrack.core._kernels.block_matvec`: one column index per block,
  1.4x scipy's CSR product at 75^3);
- :meth:`BlockOperator.diagonal_blocks`: the smoother's blocks;
- the rows the compiled Galerkin product reads
  (:func:`isotrack.core._kernels.aggregate_galerkin`).

:class:`SharedBlocks` is the same with blocks shared through a table: the
stiffness of full fields, whose off-diagonal blocks on a grid take a few
hundred values (:func:`isotrack.core._kernels.band_stiffness_shared`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["BlockOperator", "SharedBlocks", "host_operator", "block_rows_of"]


class BlockOperator:
    """A host matrix in block rows, for its products ``A @ x`` and its diagonal blocks.

    The block arrays are the matrix's own where it is scipy BSR (a change of
    the matrix's values is seen here).
    """

    def __init__(self, rows, shape):
        self.bptr, self.bind, self.blocks = rows
        self.shape = shape
        self._own = None

    @property
    def rows(self):
        """``(bptr, bind, blocks)``."""
        return self.bptr, self.bind, self.blocks

    #: Block k of the rows is ``blocks[kind[k]]`` where ``kind`` is not None.
    kind = None

    def __matmul__(self, x):
        x = np.asarray(x)
        if x.ndim == 2:  # a few columns (the deflated solver's slow modes)
            return np.stack([self @ c for c in x.T], axis=1)
        return self.matvec(x)

    def matvec(self, x, out=None):
        """``A x`` for a vector ``x``, written into ``out`` where given."""
        from .._kernels import block_matvec

        return block_matvec(self.bptr, self.bind, self.blocks, np.ascontiguousarray(x),
                            out=out, kind=self.kind)

    @property
    def diagonal_index(self) -> np.ndarray:
        """Where each vertex's diagonal block is in ``blocks``, ``(nv,)``."""
        return self.own

    @property
    def nnz(self) -> int:
        """Stored entries, as a sparse matrix of these blocks counts them."""
        q = self.blocks.shape[1]
        return len(self.bind) * q * q

    def tobsr(self):
        """The same matrix as scipy BSR (its own copy of every block)."""
        import scipy.sparse as sp

        blocks = self.blocks if self.kind is None else self.blocks[self.kind]
        A = sp.bsr_matrix((blocks, self.bind, self.bptr), shape=self.shape)
        A.has_sorted_indices = True
        return A

    def tocsr(self):
        """The same matrix as scipy CSR."""
        return self.tobsr().tocsr()

    def toarray(self):
        """The same matrix, dense."""
        return self.tobsr().toarray()

    @property
    def own(self) -> np.ndarray:
        """Index of each vertex's diagonal block among the blocks, ``(nv,)``."""
        if self._own is None:
            nv = len(self.bptr) - 1
            own = np.flatnonzero(self.bind == np.repeat(np.arange(nv), np.diff(self.bptr)))
            if len(own) != nv:
                raise ValueError("a vertex's diagonal block is not stored")
            self._own = own
        return self._own

    def diagonal_blocks(self) -> np.ndarray:
        """The q x q diagonal blocks, ``(nv, q, q)`` (a copy)."""
        return self.blocks[self.diagonal_index]


class SharedBlocks(BlockOperator):
    """Block rows whose block k is the row ``kind[k]`` of one table of blocks.

    Rows ``diagonal`` (nv,) of the table are the vertices' own diagonal blocks,
    each a row of its own (the robust constraint writes its penalty there:
    :class:`isotrack.core.robust.Penalised`); the other rows are shared. The
    stiffness of full fields (:func:`isotrack.core.killing.band_stiffness`):
    at 256^3 28 MB of indices and kinds and 32 MB of table where scipy BSR
    holds 458 MB of blocks. Products, diagonal blocks, the Galerkin product and
    the reduced system read the table through ``kind``; :meth:`tobsr` gives
    scipy's matrix (for a device, and the tests).
    """

    format = "shared"

    def __init__(self, bptr, bind, table, kind, shape, diagonal):
        super().__init__((bptr, bind, table), shape)
        self.kind = kind
        self.diagonal = diagonal

    @property
    def rows(self):
        """``(bptr, bind, table, kind)``."""
        return self.bptr, self.bind, self.blocks, self.kind

    @property
    def diagonal_index(self) -> np.ndarray:
        return self.diagonal

    def with_table(self, table) -> SharedBlocks:
        """The same rows over another table (a penalised copy)."""
        return SharedBlocks(self.bptr, self.bind, table, self.kind, self.shape, self.diagonal)


def block_rows_of(A, q=None):
    """``(bptr, bind, blocks)`` of A, or None where A has no q x q block rows.

    A :class:`BlockOperator` gives its :attr:`~BlockOperator.rows` (with ``kind``
    for :class:`SharedBlocks`, which the compiled Galerkin product reads too).
    A scipy BSR matrix of blocksize (q, q) (of any square blocks for q None)
    gives its own arrays; a CSR matrix its 1 x 1 blocks for q = 1, or for
    q >= 2, in the block layout of :func:`isotrack.core._kernels.band_reduced_csr`,
    one compiled pass (:func:`isotrack.core._kernels.block_rows`); any other
    matrix None.
    """
    if isinstance(A, BlockOperator):
        return A.rows if q is None or A.blocks.shape[1] == q else None
    fmt = getattr(A, "format", None)
    if fmt == "bsr":
        r, c = A.blocksize
        if r != c or (q is not None and r != q):
            return None
        if not A.has_sorted_indices:
            A.sort_indices()
        return A.indptr, A.indices, A.data
    if fmt == "csr" and q == 1:
        return A.indptr, A.indices, A.data[:, None, None]
    if fmt == "csr" and q is not None and q >= 2:
        from .._kernels import block_rows

        return block_rows(A, q)
    return None


def host_operator(A, q: int):
    """``A`` for products: a :class:`BlockOperator` where it has q x q blocks, q >= 2, else ``A``.

    A scipy BSR matrix of square blocks is taken in its own blocks, whatever q
    (scalar unknowns keep scipy's CSR product, as fast).
    """
    if isinstance(A, BlockOperator):
        return A
    bsr = getattr(A, "format", None) == "bsr"
    rows = block_rows_of(A, None if bsr else q) if bsr or q >= 2 else None
    if rows is None or rows[2].shape[1] == 1:
        return A
    return BlockOperator(rows, A.shape)
