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
"""

from __future__ import annotations

import numpy as np

__all__ = ["BlockOperator", "host_operator", "block_rows_of"]


class BlockOperator:
    """A host matrix in block rows, for its products ``A @ x`` and its diagonal blocks.

    The block arrays are the matrix's own where it is scipy BSR (a change of
    the matrix's values is seen here).
    """

    def __init__(self, rows, shape):
        self.bptr, self.bind, self.blocks = rows
        self.rows = rows
        self.shape = shape
        self.q = self.blocks.shape[1]
        self._own = None

    def __matmul__(self, x):
        from .._kernels import block_matvec

        return block_matvec(self.bptr, self.bind, self.blocks, np.ascontiguousarray(x))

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
        return self.blocks[self.own]


def block_rows_of(A, q: int):
    """``(bptr, bind, blocks)`` of A, or None where A has no q x q block rows.

    A scipy BSR matrix of blocksize (q, q) (any square blocks for q None)
    gives its own arrays; a CSR matrix
    in the block layout of :func:`isotrack.core._kernels.band_reduced_csr` one
    compiled pass (:func:`isotrack.core._kernels.block_rows`); q = 1 and any
    other matrix None.
    """
    fmt = getattr(A, "format", None)
    if fmt == "bsr" and A.blocksize == (q, q) or fmt == "bsr" and q is None:
        if not A.has_canonical_format:
            A.sort_indices()
        return A.indptr, A.indices, A.data
    if fmt == "csr" and q >= 2:
        from .._kernels import block_rows

        return block_rows(A, q)
    return None


def host_operator(A, q: int):
    """``A`` for products: a :class:`BlockOperator` where it has q x q block rows, else ``A``.

    A scipy BSR matrix of square blocks is taken in its own blocks, whatever q.
    """
    square_bsr = getattr(A, "format", None) == "bsr" and A.blocksize[0] == A.blocksize[1] > 1
    rows = block_rows_of(A, None if square_bsr else q)
    return A if rows is None else BlockOperator(rows, A.shape)
