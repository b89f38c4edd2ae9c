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

__all__ = ["HAVE_NUMBA", "band_stencil", "band_reduced_csr", "components",
           "aggregate_gram", "aggregate_values", "frame_part", "aggregate_keys",
           "aggregate_centroids"]


def _band_stencil_py(mask, verts, local, shape, O, offsets, flat, C, inc, nbr, present):
    """Slot incidence, stencil neighbours and their presence per band vertex (killing.py).

    ``inc[i, p(d+1)+a]``: vertex i is local vertex a of band simplex type p;
    ``nbr[i, o]``: band-local index of vertex i + offset o, or -1;
    ``present[i, o]``: some band simplex holds both (``sum_s inc C > 0``).
    """
    nv = verts.shape[0]
    S, n1, d = O.shape
    no = offsets.shape[0]
    multi = np.empty(d, dtype=np.int64)
    cnt = np.empty(no)
    for i in range(nv):
        rem = verts[i]
        for k in range(d - 1, -1, -1):  # unravel the flat index ('ij' order)
            multi[k] = rem % shape[k]
            rem //= shape[k]
        for o in range(no):
            cnt[o] = 0.0
        for p in range(S):
            for a in range(n1):
                ok = True
                cell = 0
                for k in range(d):
                    c = multi[k] - O[p, a, k]
                    if c < 0 or c >= shape[k] - 1:
                        ok = False
                        break
                    cell = cell * (shape[k] - 1) + c
                s = p * n1 + a
                inc[i, s] = ok and mask[cell, p]
                if inc[i, s]:
                    for o in range(no):
                        cnt[o] += C[s, o]
        for o in range(no):
            ok = True
            for k in range(d):
                c = multi[k] + offsets[o, k]
                if c < 0 or c >= shape[k]:
                    ok = False
                    break
            j = local[verts[i] + flat[o]] if ok else -1
            nbr[i, o] = j
            present[i, o] = cnt[o] > 0.5 and j >= 0


def _make_band_reduced_csr(D: int, Q: int, NO: int, N1: int):
    """The kernel below for d = D, q = Q, NO stencil offsets and N1 = d + 1 slots per type.

    The sizes are closure constants, so numba unrolls the small d x d loops:
    2.6x faster than the same code with run-time sizes (28 ms -> 11 ms at 75^3).
    """

    def band_reduced_csr(inc, Wo, Wb, nbr, present, Z, w, indptr, data, indices, rhs):
        """Z^T K Z and -Z^T K w with the stiffness blocks formed on the fly from the slots.

        Slot s (simplex type p, local vertex a) adds the local block ``Wb[s, b]``
        to stencil offset ``Wo[s, b]`` for each local vertex b: the sums of
        :func:`isotrack.core.killing.reduced_system` without storing the
        (nv, n_off, d, d) blocks.
        """
        nv = nbr.shape[0]
        ns = inc.shape[1]
        blk = np.empty((NO, D, D))
        kw = np.zeros(D)
        for i in range(nv):
            cnt = 0
            for o in range(NO):
                if present[i, o]:
                    cnt += 1
            blk[:] = 0.0
            for s in range(ns):
                if inc[i, s]:
                    for b in range(N1):
                        o = Wo[s, b]
                        for k in range(D):
                            for m in range(D):
                                blk[o, k, m] += Wb[s, b, k, m]
            base = indptr[i * Q]
            kw[:] = 0.0
            col = 0
            for o in range(NO):
                if not present[i, o]:
                    continue
                j = nbr[i, o]
                for t in range(Q):
                    for s in range(Q):
                        acc = 0.0
                        for k in range(D):
                            tmp = 0.0
                            for m in range(D):
                                tmp += blk[o, k, m] * Z[j, m, t]
                            acc += Z[i, k, s] * tmp
                        pos = base + s * cnt * Q + col * Q + t
                        data[pos] = acc
                        indices[pos] = j * Q + t
                for k in range(D):
                    for m in range(D):
                        kw[k] += blk[o, k, m] * w[j, m]
                col += 1
            for s in range(Q):
                acc = 0.0
                for k in range(D):
                    acc += Z[i, k, s] * kw[k]
                rhs[i * Q + s] = -acc

    band_reduced_csr.__qualname__ = f"band_reduced_csr_d{D}_q{Q}"
    return band_reduced_csr


_BAND_REDUCED: dict = {}


def _band_reduced_kernel(D, Q, NO, N1):
    key = (D, Q, NO, N1)
    if key not in _BAND_REDUCED:  # numba keys its cache on the closure's constants too
        _BAND_REDUCED[key] = numba.njit(cache=True, nogil=True)(_make_band_reduced_csr(*key))
    return _BAND_REDUCED[key]


if HAVE_NUMBA:
    _band_stencil_jit = numba.njit(cache=True, nogil=True)(_band_stencil_py)


def band_stencil(mask, verts, local, shape, O, offsets, flat, C):
    """``(inc, nbr, present)`` of a band (see :func:`_band_stencil_py`); compiled with numba."""
    nv, (S, n1, _), no = len(verts), O.shape, len(offsets)
    inc = np.empty((nv, S * n1), dtype=np.bool_)
    nbr = np.empty((nv, no), dtype=np.int32)
    present = np.empty((nv, no), dtype=np.bool_)
    _band_stencil_jit(np.ascontiguousarray(mask), np.ascontiguousarray(verts, dtype=np.int64),
                      np.ascontiguousarray(local), np.asarray(shape, dtype=np.int64),
                      np.ascontiguousarray(O, dtype=np.int64),
                      np.ascontiguousarray(offsets, dtype=np.int64),
                      np.ascontiguousarray(flat, dtype=np.int64), np.ascontiguousarray(C),
                      inc, nbr, present)
    return inc, nbr, present


def band_reduced_csr(inc, Wo, Wb, nbr, present, Z, w):
    """CSR arrays of Z^T K Z and -Z^T K w from the slot incidence (no stored blocks)."""
    nv, q = Z.shape[0], Z.shape[2]
    per_row = np.repeat(present.sum(axis=1) * q, q)
    indptr = np.zeros(nv * q + 1, dtype=np.int64)
    np.cumsum(per_row, out=indptr[1:])
    data = np.empty(int(indptr[-1]))
    indices = np.empty(int(indptr[-1]), dtype=np.int32)
    rhs = np.empty(nv * q)
    kernel = _band_reduced_kernel(Z.shape[1], q, nbr.shape[1], Wo.shape[1])
    kernel(inc, np.ascontiguousarray(Wo), np.ascontiguousarray(Wb), nbr, present,
           np.ascontiguousarray(Z), np.ascontiguousarray(w), indptr, data, indices, rhs)
    return data, indices, indptr, rhs


def _components_py(nbr, present, label):
    """Connected components of the band's vertex graph by union-find; labels 0, 1, ... in order."""
    nv, no = nbr.shape
    parent = np.arange(nv)
    for i in range(nv):
        for o in range(no):
            if present[i, o]:
                a = i
                while parent[a] != a:  # find, halving the path
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                b = nbr[i, o]
                while parent[b] != b:
                    parent[b] = parent[parent[b]]
                    b = parent[b]
                if a != b:
                    if a < b:
                        parent[b] = a
                    else:
                        parent[a] = b
    n = 0
    for i in range(nv):  # roots are the smallest vertex of their component
        r = i
        while parent[r] != r:
            r = parent[r]
        if r == i:
            label[i] = n
            n += 1
        else:
            label[i] = label[r]
    return n


if HAVE_NUMBA:
    _components_jit = numba.njit(cache=True, nogil=True)(_components_py)


def components(nbr, present):
    """``(n_components, label)`` of the graph ``i -- nbr[i, o]`` where ``present[i, o]``.

    Components are numbered by their smallest vertex, as scipy's
    ``connected_components`` numbers them.
    """
    label = np.empty(len(nbr), dtype=np.int64)
    fn = _components_jit if HAVE_NUMBA else None
    if fn is None:  # pragma: no cover - without numba
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        rows = np.repeat(np.arange(len(nbr)), nbr.shape[1])[present.ravel()]
        graph = coo_matrix((np.ones(len(rows)), (rows, nbr[present])),
                           shape=(len(nbr), len(nbr)))
        return connected_components(graph, directed=False)
    n = fn(np.ascontiguousarray(nbr), np.ascontiguousarray(present), label)
    return n, label


def _aggregate_gram_py(agg, ZR, G):
    """``G[a] += sum_s ZR[i, s]^T ZR[i, s]`` over the vertices i of each aggregate a."""
    nv, q, r = ZR.shape
    for i in range(nv):
        a = agg[i]
        for s in range(q):
            for k in range(r):
                z = ZR[i, s, k]
                for m in range(r):
                    G[a, k, m] += z * ZR[i, s, m]


def _aggregate_values_py(agg, ZR, C, out):
    """``out[i] = ZR[i] @ C[agg[i]]``: the orthonormalised coarse functions at vertex i."""
    nv, q, r = ZR.shape
    for i in range(nv):
        a = agg[i]
        for s in range(q):
            for k in range(r):
                acc = 0.0
                for m in range(r):
                    acc += ZR[i, s, m] * C[a, m, k]
                out[i, s, k] = acc


if HAVE_NUMBA:
    _aggregate_gram_jit = numba.njit(cache=True, nogil=True)(_aggregate_gram_py)
    _aggregate_values_jit = numba.njit(cache=True, nogil=True)(_aggregate_values_py)


def aggregate_gram(agg, ZR, na):
    """Gram matrices ``(na, r, r)`` of the coarse functions per aggregate, no (nv, r, r) array."""
    ZR = np.ascontiguousarray(ZR)
    if not HAVE_NUMBA:  # pragma: no cover - without numba
        import scipy.sparse as sp

        nv, _, r = ZR.shape
        member = sp.csr_matrix((np.ones(nv), agg, np.arange(nv + 1)), shape=(nv, na)).T
        return (member @ np.einsum("nsk,nsm->nkm", ZR, ZR).reshape(nv, r * r)).reshape(na, r, r)
    G = np.zeros((na, ZR.shape[2], ZR.shape[2]))
    _aggregate_gram_jit(np.ascontiguousarray(agg, dtype=np.int64), ZR, G)
    return G


def aggregate_values(agg, ZR, C):
    """``ZR[i] @ C[agg[i]]`` for every vertex i, ``(nv, q, r)``."""
    if not HAVE_NUMBA:  # pragma: no cover - without numba
        return np.matmul(ZR, C[agg])
    out = np.empty(ZR.shape)
    _aggregate_values_jit(np.ascontiguousarray(agg, dtype=np.int64), np.ascontiguousarray(ZR),
                          np.ascontiguousarray(C), out)
    return out


def _frame_part_py(f, y, out):
    """``out[i, a] = frames_i[:, a]^T R(y_i)``: see :func:`..killing.killing_frame_part`."""
    n, d, q = f.shape
    for i in range(n):
        for a in range(q):
            for k in range(d):
                out[i, a, k] = f[i, k, a]
            if d == 2:
                out[i, a, 2] = -y[i, 1] * f[i, 0, a] + y[i, 0] * f[i, 1, a]
            else:
                out[i, a, 3] = y[i, 1] * f[i, 2, a] - y[i, 2] * f[i, 1, a]
                out[i, a, 4] = y[i, 2] * f[i, 0, a] - y[i, 0] * f[i, 2, a]
                out[i, a, 5] = y[i, 0] * f[i, 1, a] - y[i, 1] * f[i, 0, a]


def _aggregate_keys_py(vertices, shape, size, coarse_shape, key, used):
    """Coarse-cell key of every band vertex; marks the coarse cells used."""
    nv = vertices.shape[0]
    d = shape.shape[0]
    for i in range(nv):
        rem = vertices[i]
        k_flat = 0
        stride = 1
        for k in range(d - 1, -1, -1):
            m = rem % shape[k]
            rem //= shape[k]
            k_flat += (m // size) * stride
            stride *= coarse_shape[k]
        key[i] = k_flat
        used[k_flat] = True


def _aggregate_centroids_py(agg, x, cent, count):
    """Sum and count of the coordinates per aggregate (then divided: the centroids)."""
    nv, d = x.shape
    for i in range(nv):
        a = agg[i]
        count[a] += 1.0
        for k in range(d):
            cent[a, k] += x[i, k]
    for a in range(cent.shape[0]):
        for k in range(d):
            cent[a, k] /= count[a]


if HAVE_NUMBA:
    _aggregate_centroids_jit = numba.njit(cache=True, nogil=True)(_aggregate_centroids_py)
    _frame_part_jit = numba.njit(cache=True, nogil=True)(_frame_part_py)
    _aggregate_keys_jit = numba.njit(cache=True, nogil=True)(_aggregate_keys_py)


def frame_part(frames, y):
    """Compiled :func:`isotrack.core.killing.killing_frame_part` (the same floats)."""
    n, d, q = frames.shape
    out = np.empty((n, q, 3 if d == 2 else 6))
    _frame_part_jit(np.ascontiguousarray(frames, dtype=float), np.ascontiguousarray(y, dtype=float),
                    out)
    return out


def aggregate_keys(vertices, shape, size):
    """``(key, used)``: the cell of the ``size`` times coarser grid of each flat vertex
    index, and which coarse cells hold one."""
    shape = np.asarray(shape, dtype=np.int64)
    coarse_shape = shape // size + 1
    used = np.zeros(int(np.prod(coarse_shape)), dtype=np.bool_)
    if not HAVE_NUMBA:  # pragma: no cover - without numba
        multi = np.stack(np.unravel_index(vertices, tuple(shape)), axis=1) // size
        key = np.ravel_multi_index(tuple(multi.T), tuple(coarse_shape))
        used[key] = True
        return key, used
    key = np.empty(len(vertices), dtype=np.int64)
    _aggregate_keys_jit(np.ascontiguousarray(vertices, dtype=np.int64), shape, int(size),
                        coarse_shape, key, used)
    return key, used


def aggregate_centroids(agg, x, na):
    """Centroid ``(na, d)`` of the points ``x`` of each aggregate."""
    cent = np.zeros((na, x.shape[1]))
    if not HAVE_NUMBA:  # pragma: no cover - without numba
        np.add.at(cent, agg, x)
        return cent / np.bincount(agg, minlength=na)[:, None]
    _aggregate_centroids_jit(np.ascontiguousarray(agg, dtype=np.int64), np.ascontiguousarray(x),
                             cent, np.zeros(na))
    return cent
