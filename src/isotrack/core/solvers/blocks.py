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
        self.shape = shape
        self._own = None

    @property
    def rows(self):
        """``(bptr, bind, blocks)``."""
        return self.bptr, self.bind, self.blocks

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


def block_rows_of(A, q=None):
    """``(bptr, bind, blocks)`` of A, or None where A has no q x q block rows.

    A scipy BSR matrix of blocksize (q, q) (of any square blocks for q None)
    gives its own arrays; a CSR matrix its 1 x 1 blocks for q = 1, or for
    q >= 2, in the block layout of :func:`isotrack.core._kernels.band_reduced_csr`,
    one compiled pass (:func:`isotrack.core._kernels.block_rows`); any other
    matrix None.
    """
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
    bsr = getattr(A, "format", None) == "bsr"
    rows = block_rows_of(A, None if bsr else q) if bsr or q >= 2 else None
    if rows is None or rows[2].shape[1] == 1:
        return A
    return BlockOperator(rows, A.shape)
