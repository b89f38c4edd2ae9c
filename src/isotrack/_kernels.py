"""Compiled kernels (numba) for the per-frame hot path, with numpy references beside them.

numba is optional: :data:`HAVE_NUMBA` says whether it is installed; callers
fall back to the plain numpy path (and tests assert that both agree).
"""

from __future__ import annotations

import numpy as np

try:  # numba is an optional accelerator
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised where numba is absent
    HAVE_NUMBA = False

__all__ = ["HAVE_NUMBA", "reduced_csr"]


def _reduced_csr_py(blocks, nbr, present, Z, w, indptr, data, indices, rhs):
    """Z^T K Z in CSR order and -Z^T K w, one vertex (row block) at a time (see killing.py)."""
    nv, no, d, _ = blocks.shape
    q = d - 1
    kw = np.zeros(d)
    for i in range(nv):
        cnt = 0
        for o in range(no):
            if present[i, o]:
                cnt += 1
        base = indptr[i * q]
        kw[:] = 0.0
        col = 0
        for o in range(no):
            if not present[i, o]:
                continue
            j = nbr[i, o]
            for t in range(q):
                for k in range(d):
                    tmp = 0.0
                    for m in range(d):
                        tmp += blocks[i, o, k, m] * Z[j, m, t]
                    for s in range(q):
                        pos = base + s * cnt * q + col * q + t
                        if k == 0:
                            data[pos] = 0.0
                            indices[pos] = j * q + t
                        data[pos] += Z[i, k, s] * tmp
            for k in range(d):
                for m in range(d):
                    kw[k] += blocks[i, o, k, m] * w[j, m]
            col += 1
        for s in range(q):
            acc = 0.0
            for k in range(d):
                acc += Z[i, k, s] * kw[k]
            rhs[i * q + s] = -acc


if HAVE_NUMBA:
    _reduced_csr_jit = numba.njit(cache=True, nogil=True)(_reduced_csr_py)


def reduced_csr(blocks, nbr, present, Z, w):
    """CSR arrays ``(data, indices, indptr)`` of Z^T K Z and the right-hand side -Z^T K w.

    Compiled with numba; the caller keeps the numpy path for when numba is absent.
    """
    nv, no, d, _ = blocks.shape
    q = d - 1
    per_row = np.repeat(present.sum(axis=1) * q, q)
    indptr = np.zeros(nv * q + 1, dtype=np.int64)
    np.cumsum(per_row, out=indptr[1:])
    data = np.empty(int(indptr[-1]))
    indices = np.empty(int(indptr[-1]), dtype=np.int32)
    rhs = np.empty(nv * q)
    _reduced_csr_jit(np.ascontiguousarray(blocks), np.ascontiguousarray(nbr),
                     np.ascontiguousarray(present), np.ascontiguousarray(Z),
                     np.ascontiguousarray(w), indptr, data, indices, rhs)
    return data, indices, indptr, rhs
