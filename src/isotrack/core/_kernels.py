"""Compiled kernels (numba) of the per-frame hot path, each beside its numpy reference.

One convention for every kernel ``name``:

- ``name(...)``: the public wrapper, which allocates the outputs and runs the
  compiled loop (numba is a required dependency; there is no fallback);
- ``name_reference(...)``: the same inputs and outputs in plain, vectorised
  numpy, written to be obviously right rather than fast;
- :data:`KERNELS` lists the pairs; ``tests/test_kernels.py`` runs each pair on
  the same inputs and asserts they agree (exactly for integers and masks, to
  round-off for floats).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["KERNELS", "band_stencil", "band_reduced_csr", "band_reduced_bsr",
           "band_stiffness_bsr", "band_stiffness_shared", "components",
           "aggregate_gram", "aggregate_values", "frame_part", "aggregate_keys",
           "aggregate_centroids", "block_diagonal", "penalised_diagonal", "block_rows",
           "block_matvec", "block_gauss_seidel", "aggregate_galerkin", "project_block_rows",
           "aggregate_restrict", "aggregate_prolong", "neighbour_sums", "simplex_vertex_set",
           "narrow_distance", "line_roots", "farthest_points", "inverse_3x3", "fd_gradient",
           "band_point_values"]


def _unravel_py(i, shape, coord):
    """``coord[:] =`` the multi-index of flat (C order) index ``i``."""
    for k in range(shape.shape[0] - 1, -1, -1):
        coord[k] = i % shape[k]
        i //= shape[k]


_unravel = numba.njit(cache=True, nogil=True, inline="always")(_unravel_py)


def _make_band_stencil(D: int, S: int, N1: int, NO: int):
    """The kernel below for d = D, S simplex types of N1 = d + 1 slots and NO stencil
    offsets, closure constants that numba unrolls: a 75^3 band's call 2.65-2.72 ->
    1.84-1.99 ms, 200^2 0.21-0.22 -> 0.16-0.18 ms (min of 20 calls, five rounds), the
    same arrays."""

    def band_stencil_kernel(mask, verts, local, shape, O, offsets, flat, Cbits, inc, nbr,
                            present):
        """Slot incidence, stencil neighbours and their presence per band vertex (killing.py).

        ``inc[i, p(d+1)+a]``: vertex i is local vertex a of band simplex type p;
        ``nbr[i, o]``: band-local index of vertex i + offset o, or -1;
        ``present[i, o]``: some band simplex holds both (``sum_s inc C > 0``), read from
        ``Cbits[s]``, the offsets that slot s couples (bit o set where ``C[s, o] > 0``):
        one OR a slot, where summing C's row took one addition an offset (15 in 3D; a
        75^3 band's call 3.7-3.9 -> 2.4-2.7 ms, the same arrays).
        """
        multi = np.empty(D, dtype=np.int64)
        for i in range(verts.shape[0]):
            _unravel(verts[i], shape, multi)  # the multi-index ('ij' order)
            held = np.uint64(0)
            for p in range(S):
                for a in range(N1):
                    ok = True
                    cell = 0
                    for k in range(D):
                        c = multi[k] - O[p, a, k]
                        if c < 0 or c >= shape[k] - 1:
                            ok = False
                            break
                        cell = cell * (shape[k] - 1) + c
                    s = p * N1 + a
                    hit = ok and mask[cell, p]
                    inc[i, s] = hit
                    if hit:
                        held |= Cbits[s]
            for o in range(NO):
                ok = True
                for k in range(D):
                    c = multi[k] + offsets[o, k]
                    if c < 0 or c >= shape[k]:
                        ok = False
                        break
                j = local[verts[i] + flat[o]] if ok else -1
                nbr[i, o] = j
                present[i, o] = (held >> np.uint64(o)) & np.uint64(1) and j >= 0

    band_stencil_kernel.__qualname__ = f"band_stencil_d{D}_s{S}_n{N1}_o{NO}"
    return band_stencil_kernel


_BAND_STENCIL: dict = {}


def _make_band_reduced_csr(D: int, Q: int, NO: int, N1: int, BSR: bool = False,
                           IDENT: bool = False):
    """The kernel below for d = D, q = Q, NO stencil offsets and N1 = d + 1 slots per type.

    The sizes are closure constants, so numba unrolls the small d x d loops:
    2.6x faster than the same code with run-time sizes (28 ms -> 11 ms at 75^3).
    ``BSR``: the same numbers written as block rows (``indices`` then holds one
    column per q x q block; see :func:`band_reduced_bsr`). ``IDENT``: identity
    frames (q = d, full fields), so Z is not read and no frame products are
    taken (:func:`band_stiffness_bsr`).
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
                        if IDENT:
                            acc = blk[o, s, t]
                        else:
                            acc = 0.0
                            for k in range(D):
                                tmp = 0.0
                                for m in range(D):
                                    tmp += blk[o, k, m] * Z[j, m, t]
                                acc += Z[i, k, s] * tmp
                        if BSR:  # block (i, col): entries (s, t) in row-major order
                            data[base + col * Q * Q + s * Q + t] = acc
                        else:  # row (i, s): column (j, t) after col earlier neighbours
                            pos = base + s * cnt * Q + col * Q + t
                            data[pos] = acc
                            indices[pos] = j * Q + t
                if BSR:
                    indices[base // (Q * Q) + col] = j
                for k in range(D):
                    for m in range(D):
                        kw[k] += blk[o, k, m] * w[j, m]
                col += 1
            for s in range(Q):
                if IDENT:
                    rhs[i * Q + s] = -kw[s]
                else:
                    acc = 0.0
                    for k in range(D):
                        acc += Z[i, k, s] * kw[k]
                    rhs[i * Q + s] = -acc

    band_reduced_csr.__qualname__ = (f"band_reduced_{'bsr' if BSR else 'csr'}_d{D}_q{Q}"
                                     f"{'_identity' if IDENT else ''}")
    return band_reduced_csr


_BAND_REDUCED: dict = {}


def _band_reduced_kernel(D, Q, NO, N1, BSR=False, IDENT=False):
    key = (D, Q, NO, N1, bool(BSR), bool(IDENT))
    if key not in _BAND_REDUCED:  # numba keys its cache on the closure's constants too
        _BAND_REDUCED[key] = numba.njit(cache=True, nogil=True)(_make_band_reduced_csr(*key))
    return _BAND_REDUCED[key]


def _band_stencil_kernel(d, S, n1, no):
    key = (int(d), int(S), int(n1), int(no))
    if key not in _BAND_STENCIL:
        _BAND_STENCIL[key] = numba.njit(cache=True, nogil=True)(_make_band_stencil(*key))
    return _BAND_STENCIL[key]


def band_stencil(mask, verts, local, shape, O, offsets, flat, C):
    """``(inc, nbr, present)`` of a band (see :func:`_make_band_stencil`); compiled with numba."""
    nv, (S, n1, d), no = len(verts), O.shape, len(offsets)
    if no > 64:  # (a grid of dimension d has at most 3^d offsets: 27)
        raise ValueError(f"band_stencil takes at most 64 stencil offsets, got {no}")
    C = np.asarray(C)
    Cbits = ((C > 0).astype(np.uint64) << np.arange(no, dtype=np.uint64)).sum(
        axis=1, dtype=np.uint64)
    inc = np.empty((nv, S * n1), dtype=np.bool_)
    nbr = np.empty((nv, no), dtype=np.int32)
    present = np.empty((nv, no), dtype=np.bool_)
    kernel = _band_stencil_kernel(d, S, n1, no)
    kernel(np.ascontiguousarray(mask), np.ascontiguousarray(verts, dtype=np.int64),
           np.ascontiguousarray(local), np.asarray(shape, dtype=np.int64),
           np.ascontiguousarray(O, dtype=np.int64), np.ascontiguousarray(offsets, dtype=np.int64),
           np.ascontiguousarray(flat, dtype=np.int64), Cbits, inc, nbr, present)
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


def band_stiffness_bsr(inc, Wo, Wb, nbr, present, d: int):
    """``(bptr, bind, blocks)``: the full stiffness K of the band in block rows (d x d blocks).

    :func:`band_reduced_bsr`'s kernel with identity frames, which it never reads
    (no frame products); blocks in the order of the stencil offsets, which sorts
    the columns.
    """
    nv = nbr.shape[0]
    return _reduced_block_rows(inc, Wo, Wb, nbr, present, np.empty((0, d, d)),
                               np.zeros((nv, d)), d, d, True)[:3]


def band_stiffness_bsr_reference(inc, Wo, Wb, nbr, present, d: int):
    """:func:`band_stiffness_bsr` from :func:`band_reduced_csr_reference` with identity frames."""
    nv = nbr.shape[0]
    Z = np.broadcast_to(np.eye(d), (nv, d, d))
    data, indices, indptr, _ = band_reduced_csr_reference(inc, Wo, Wb, nbr, present, Z,
                                                          np.zeros((nv, d)))
    import scipy.sparse as sp

    A = sp.csr_matrix((data, indices, indptr), shape=(nv * d, nv * d))
    return block_rows_reference(A, d)


def _shared_tables(Wo, Wb):
    """The off-diagonal stiffness blocks that a band can hold, by offset and simplices present.

    For stencil offset o (not the vertex's own), the slots ``slots[o, :nslots[o]]``
    (in increasing order) are those whose simplex holds the edge from the vertex to
    its neighbour at o; the block is the sum of their local blocks ``Wb[s, b]`` over
    the slots whose simplex is in the band. With bit t of ``mask`` set where slot
    ``slots[o, t]``'s simplex is, ``table[base[o] + mask]`` is that sum, added slot
    after slot in increasing order as :func:`band_stiffness_bsr`'s kernel adds them
    (the same floats). Returns ``(slots, nslots, base, table, self_o)``; ``self_o``
    is the vertex's own offset. Kept per grid's tables (a few ms to build).
    """
    key = (Wo.shape, Wo.tobytes(), Wb.tobytes())
    got = _SHARED_TABLES.get(key)
    if got is None:
        got = _SHARED_TABLES[key] = _build_shared_tables(Wo, Wb)
    return got


_SHARED_TABLES: dict = {}


def _build_shared_tables(Wo, Wb):
    ns, n1 = Wo.shape
    no = int(Wo.max()) + 1
    d = Wb.shape[-1]
    self_o = int(Wo[0, 0])  # slot 0 is local vertex 0 of its type: b = a, offset 0
    lists = [[(s, int(np.flatnonzero(Wo[s] == o)[0])) for s in range(ns) if o in Wo[s]]
             for o in range(no)]
    nslots = np.array([0 if o == self_o else len(lists[o]) for o in range(no)], dtype=np.int64)
    mmax = max(int(nslots.max()), 1)
    slots = np.full((no, mmax), -1, dtype=np.int64)
    base = np.zeros(no, dtype=np.int64)
    tables = []
    start = 0
    for o in range(no):
        base[o] = start
        if o == self_o:
            continue
        for t, (s, _) in enumerate(lists[o]):
            slots[o, t] = s
        m = len(lists[o])
        T = np.zeros((2**m, d, d))
        masks = np.arange(2**m)
        for t, (s, b) in enumerate(lists[o]):  # slot after slot, in increasing order
            T[(masks >> t & 1).astype(bool)] += Wb[s, b]
        tables.append(T)
        start += 2**m
    return slots, nslots, base, np.concatenate(tables), self_o


def _make_band_stiffness_shared(D: int):
    """The kernel below for d = D, a closure constant: the vertex's own block is summed
    in a D x D buffer that numba keeps in registers, from each slot's own local vertex
    found once (summed into ``table`` entry by entry with a run-time d, after a test of
    every local vertex, the own blocks took 4.4 of the kernel's 5.7 ms at 75^3; the
    whole call now takes 2.6-2.7 ms against 5.9-6.6, the same floats)."""

    def band_stiffness_shared_kernel(inc, Wo, Wb, nbr, present, slots, nslots, base, self_o,
                                     n_table, bptr, bind, kind, table):
        """Block rows of K whose blocks are table rows: block k is ``table[kind[k]]``."""
        nv, no = nbr.shape
        ns, n1 = Wo.shape
        own = np.full(ns, -1, dtype=np.int64)  # the local vertex of slot s at offset 0: its
        for s in range(ns):  # own (the wrapper checks that a slot has at most one)
            for b in range(n1):
                if Wo[s, b] == self_o:
                    own[s] = b
        acc = np.empty((D, D))
        for i in range(nv):
            e = bptr[i]
            for o in range(no):
                if not present[i, o]:
                    continue
                bind[e] = nbr[i, o]
                if o == self_o:
                    kind[e] = n_table + i
                else:
                    m = 0
                    for t in range(nslots[o]):
                        if inc[i, slots[o, t]]:
                            m |= 1 << t
                    kind[e] = base[o] + m
                e += 1
            # the vertex's own block: every slot of it in the band, in increasing order
            for k in range(D):
                for m in range(D):
                    acc[k, m] = 0.0
            for s in range(ns):
                if inc[i, s] and own[s] >= 0:
                    b = own[s]
                    for k in range(D):
                        for m in range(D):
                            acc[k, m] += Wb[s, b, k, m]
            r = n_table + i
            for k in range(D):
                for m in range(D):
                    table[r, k, m] = acc[k, m]

    band_stiffness_shared_kernel.__qualname__ = f"band_stiffness_shared_d{D}"
    return band_stiffness_shared_kernel


_STIFFNESS_SHARED: dict = {}


def band_stiffness_shared(inc, Wo, Wb, nbr, present, d: int):
    """``(bptr, bind, table, kind)``: :func:`band_stiffness_bsr`'s K with shared blocks.

    Block k of the block rows is ``table[kind[k]]``. Every simplex of a type has the
    same local blocks (paper section 4.1 on a grid), so an off-diagonal block depends
    only on its offset and on which simplices around its edge are in the band: the
    first rows of ``table`` (:func:`_shared_tables`, a few hundred blocks); the row
    ``len(those) + i`` is vertex i's own block, where the robust penalty is written.
    The same floats as :func:`band_stiffness_bsr`'s blocks, in 1/12 of the memory in
    3D (the block indices and a kind per block instead of 72 bytes a block).
    """
    slots, nslots, base, off, self_o = _shared_tables(np.asarray(Wo), np.asarray(Wb))
    nv = nbr.shape[0]
    bptr = np.zeros(nv + 1, dtype=np.int64)
    np.cumsum(present.sum(axis=1), out=bptr[1:])
    nb = int(bptr[-1])
    bind = np.empty(nb, dtype=np.int32)
    kind = np.empty(nb, dtype=np.int32)
    table = np.empty((len(off) + nv, d, d))
    table[:len(off)] = off
    Wo = np.ascontiguousarray(Wo)
    if ((Wo == self_o).sum(axis=1) > 1).any():  # (a simplex's vertices are distinct)
        raise ValueError("a slot couples to its own vertex more than once")
    kernel = _STIFFNESS_SHARED.get(d)
    if kernel is None:
        kernel = _STIFFNESS_SHARED[d] = numba.njit(cache=True, nogil=True)(
            _make_band_stiffness_shared(d))
    kernel(inc, Wo, np.ascontiguousarray(Wb), nbr, present, slots, nslots, base, self_o,
           len(off), bptr, bind, kind, table)
    return bptr, bind, table, kind


def band_stiffness_shared_reference(inc, Wo, Wb, nbr, present, d: int):
    """:func:`band_stiffness_shared` in numpy: kinds from the slot masks, blocks from the
    reference stiffness."""
    slots, nslots, base, off, self_o = _shared_tables(np.asarray(Wo), np.asarray(Wb))
    bptr, bind, blocks = band_stiffness_bsr_reference(inc, Wo, Wb, nbr, present, d)
    nv, no = nbr.shape
    bits = np.zeros((nv, no), dtype=np.int64)
    for t in range(slots.shape[1]):
        use = t < nslots
        bits[:, use] |= inc[:, np.maximum(slots[use, t], 0)].astype(np.int64) << t
    kinds = np.where(np.arange(no)[None, :] == self_o, len(off) + np.arange(nv)[:, None],
                     base[None, :] + bits)
    kind = kinds[present].astype(np.int32)
    rows = np.repeat(np.arange(nv), np.diff(bptr))
    table = np.concatenate([off, blocks[bind == rows]])
    return bptr.astype(np.int64), bind.astype(np.int32), table, kind


def band_reduced_bsr(inc, Wo, Wb, nbr, present, Z, w):
    """:func:`band_reduced_csr`'s system as block rows ``(bptr, bind, blocks)`` and rhs.

    The same sums, written as q x q blocks (one column index per block): what
    the solvers' compiled products, smoother and Galerkin product read, with
    no conversion.
    """
    return _reduced_block_rows(inc, Wo, Wb, nbr, present, np.ascontiguousarray(Z),
                               np.ascontiguousarray(w), Z.shape[1], Z.shape[2], False)


def _reduced_block_rows(inc, Wo, Wb, nbr, present, Z, w, d: int, q: int, identity: bool):
    """Run the block-rows kernel (``BSR``) for q x q blocks: ``(bptr, bind, blocks, rhs)``."""
    nv = nbr.shape[0]
    indptr = np.zeros(nv * q + 1, dtype=np.int64)
    np.cumsum(np.repeat(present.sum(axis=1) * q, q), out=indptr[1:])
    data = np.empty(int(indptr[-1]))
    bind = np.empty(int(indptr[-1]) // (q * q), dtype=np.int32)
    rhs = np.empty(nv * q)
    kernel = _band_reduced_kernel(int(d), int(q), nbr.shape[1], Wo.shape[1], True, identity)
    kernel(inc, np.ascontiguousarray(Wo), np.ascontiguousarray(Wb), nbr, present, Z, w,
           indptr, data, bind, rhs)
    return indptr[0::q] // (q * q), bind, data.reshape(-1, q, q), rhs


def band_reduced_bsr_reference(inc, Wo, Wb, nbr, present, Z, w):
    """:func:`band_reduced_bsr` from :func:`band_reduced_csr_reference`'s CSR."""
    import scipy.sparse as sp

    data, indices, indptr, rhs = band_reduced_csr_reference(inc, Wo, Wb, nbr, present, Z, w)
    n = len(indptr) - 1
    return block_rows_reference(sp.csr_matrix((data, indices, indptr), shape=(n, n)),
                                Z.shape[2]) + (rhs,)


def _components_py(nbr, present, label):
    """Connected components of the band's vertex graph by union-find; labels 0, 1, ... in order."""
    nv, no = nbr.shape
    parent = np.arange(nv)
    for i in range(nv):
        a = i  # i's root, found once (a union leaves it the smaller of the two roots, and
        while parent[a] != a:  # a root is its set's smallest vertex): 75^3 1.3-1.6 ->
            parent[a] = parent[parent[a]]  # 0.9 ms, 256^3 36 -> 21 ms, the same labels
            a = parent[a]  # (find, halving the path)
        for o in range(no):
            if present[i, o]:
                b = nbr[i, o]
                while parent[b] != b:
                    parent[b] = parent[parent[b]]
                    b = parent[b]
                if a != b:
                    if a < b:
                        parent[b] = a
                    else:
                        parent[a] = b
                        a = b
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


_components_jit = numba.njit(cache=True, nogil=True)(_components_py)


def components(nbr, present):
    """``(n_components, label)`` of the graph ``i -- nbr[i, o]`` where ``present[i, o]``.

    Components are numbered by their smallest vertex, as scipy's
    ``connected_components`` numbers them.
    """
    label = np.empty(len(nbr), dtype=np.int64)
    n = _components_jit(np.ascontiguousarray(nbr), np.ascontiguousarray(present), label)
    return n, label


def _make_aggregate_gram(Q: int, R: int):
    """``G[a] += sum_s ZR[i, s]^T ZR[i, s]`` over the vertices i of each aggregate a, in
    order, each entry's q terms in order of s; for q = Q and r = R, closure constants that
    numba unrolls. A vertex's q x r entries are read once into a buffer and each entry of
    G is read and written once a vertex (numba must assume that ``G`` shares memory with
    ``ZR``, so a loop adding term by term into G read both again after every write); G's
    lower triangle is its upper one (the same terms: ``z_k z_m = z_m z_k``). The same
    floats: 22k vertices (a 75^3 band, q = 3, r = 6) 0.83-1.54 -> 0.54-0.67 ms, 448k (256^3)
    17-34 -> 11.5 ms (min of 15, alternated twice)."""

    def aggregate_gram_kernel(agg, ZR, G):
        z = np.empty((Q, R))
        for i in range(ZR.shape[0]):
            a = agg[i]
            for s in range(Q):
                for k in range(R):
                    z[s, k] = ZR[i, s, k]
            for k in range(R):
                for m in range(k, R):
                    acc = G[a, k, m]
                    for s in range(Q):
                        acc += z[s, k] * z[s, m]
                    G[a, k, m] = acc
                    G[a, m, k] = acc

    aggregate_gram_kernel.__qualname__ = f"aggregate_gram_q{Q}_r{R}"
    return aggregate_gram_kernel


_AGGREGATE_GRAM: dict = {}


def _make_aggregate_values(Q: int, R: int):
    """``out[i] = ZR[i] @ C[agg[i]]`` for q = Q and r = R, closure constants that numba
    unrolls; vertex i's entries read once into a buffer, C's at unsigned indices. Each entry
    summed from 0.0 over m in order, as with run-time sizes: the same floats. 22k vertices
    (a 75^3 band, r = 6), old and new alternated 30 times, min: q = 3 1.46-1.78 -> 0.92-1.18
    ms in 6 of 11 processes, 0.77-0.85 ms both in the other 5; q = 2 (the exact
    constraint's) 0.51-1.01 -> 0.47-0.60; 2D (200^2) 0.056 -> 0.043 (q = 2), 0.053 -> 0.022
    (q = 1)."""

    def aggregate_values_kernel(agg, ZR, C, out):
        z = np.empty((Q, R))
        for i in range(ZR.shape[0]):
            a = np.uint64(agg[i])
            for s in range(Q):
                for m in range(R):
                    z[s, m] = ZR[i, s, m]
            for s in range(Q):
                for k in range(R):
                    acc = 0.0
                    for m in range(R):
                        acc += z[s, m] * C[a, m, k]
                    out[i, s, k] = acc

    aggregate_values_kernel.__qualname__ = f"aggregate_values_q{Q}_r{R}"
    return aggregate_values_kernel


_AGGREGATE_VALUES: dict = {}


def aggregate_gram(agg, ZR, na):
    """Gram matrices ``(na, r, r)`` of the coarse functions per aggregate, no (nv, r, r) array."""
    ZR = np.ascontiguousarray(ZR)
    q, r = ZR.shape[1], ZR.shape[2]
    G = np.zeros((na, r, r))
    kernel = _AGGREGATE_GRAM.get((q, r))
    if kernel is None:
        kernel = _AGGREGATE_GRAM[q, r] = numba.njit(cache=True, nogil=True)(
            _make_aggregate_gram(q, r))
    kernel(np.ascontiguousarray(agg, dtype=np.int64), ZR, G)
    return G


def aggregate_values(agg, ZR, C):
    """``ZR[i] @ C[agg[i]]`` for every vertex i, ``(nv, q, r)``."""
    ZR = np.ascontiguousarray(ZR)
    q, r = ZR.shape[1], ZR.shape[2]
    out = np.empty(ZR.shape)
    kernel = _AGGREGATE_VALUES.get((q, r))
    if kernel is None:
        kernel = _AGGREGATE_VALUES[q, r] = numba.njit(cache=True, nogil=True)(
            _make_aggregate_values(q, r))
    kernel(np.ascontiguousarray(agg, dtype=np.int64), ZR, np.ascontiguousarray(C), out)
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
    key = np.empty(len(vertices), dtype=np.int64)
    _aggregate_keys_jit(np.ascontiguousarray(vertices, dtype=np.int64), shape, int(size),
                        coarse_shape, key, used)
    return key, used


def aggregate_centroids(agg, x, na):
    """Centroid ``(na, d)`` of the points ``x`` of each aggregate."""
    cent = np.zeros((na, x.shape[1]))
    _aggregate_centroids_jit(np.ascontiguousarray(agg, dtype=np.int64), np.ascontiguousarray(x),
                             cent, np.zeros(na))
    return cent


# ------------------------------------------------------------ block diagonal
def _block_diagonal_py(indptr, indices, data, q, out):
    """``out[m, s, t] = A[m q + s, m q + t]`` from the CSR arrays of A (sorted or not)."""
    nb = out.shape[0]
    for m in range(nb):
        for s in range(q):
            row = m * q + s
            for k in range(indptr[row], indptr[row + 1]):
                t = indices[k] - m * q
                if 0 <= t < q:
                    out[m, s, t] += data[k]


_block_diagonal_jit = numba.njit(cache=True, nogil=True)(_block_diagonal_py)


def block_diagonal(A, q: int) -> np.ndarray:
    """The q x q diagonal blocks ``(n / q, q, q)`` of the CSR matrix ``A`` (n, n), one pass.

    Where scipy's ``A.diagonal(k)`` walks every row once per diagonal (5 ms a
    diagonal at 75^3), this reads each row once for all of them.
    """
    n = A.shape[0]
    out = np.zeros((n // q, q, q))
    _block_diagonal_jit(A.indptr, A.indices, A.data, int(q), out)
    return out


# -------------------------------------------------- inverses of 3 x 3 blocks
def _inverse_3x3_py(M, out):
    """``out[m] = adj(M[m]) / det(M[m])`` for symmetric 3 x 3 blocks (their upper triangle
    read), in :func:`inverse_3x3_reference`'s order of operations: the same floats."""
    for m in range(M.shape[0]):
        a, b, c = M[m, 0, 0], M[m, 0, 1], M[m, 0, 2]
        e, f, i = M[m, 1, 1], M[m, 1, 2], M[m, 2, 2]
        A00, A01, A02 = e * i - f * f, c * f - b * i, b * f - c * e
        A11, A12, A22 = a * i - c * c, b * c - a * f, a * e - b * b
        det = a * A00 + b * A01 + c * A02
        out[m, 0, 0], out[m, 0, 1], out[m, 0, 2] = A00 / det, A01 / det, A02 / det
        out[m, 1, 0], out[m, 1, 1], out[m, 1, 2] = A01 / det, A11 / det, A12 / det
        out[m, 2, 0], out[m, 2, 1], out[m, 2, 2] = A02 / det, A12 / det, A22 / det


_inverse_3x3_jit = numba.njit(cache=True, nogil=True)(_inverse_3x3_py)


def inverse_3x3(M) -> np.ndarray:
    """Inverses ``(n, 3, 3)`` of symmetric positive definite blocks ``M`` (n, 3, 3), one pass.

    numpy's cofactors gather each entry across the blocks and stack nine columns back:
    3.3 ms for a 75^3 band's 21.8k blocks, 120 ms at 256^3 (448k).
    """
    M = np.ascontiguousarray(M, dtype=float)
    out = np.empty_like(M)
    _inverse_3x3_jit(M, out)
    return out


# -------------------------------------------------- finite-difference gradients
def _fd_gradient_py(flat, index, shape, strides, spacing, kinks, c, out, central, fourth):
    """:func:`fd_gradient_reference` vertex by vertex, in its order of operations: the
    differences in the values' own type ``c.dtype`` (``c``: 2, 3, 4, -3, the two kink
    factors and 8 in that type, as numpy computes a Python number times an array of it).
    ``fourth``: the fourth-order difference along each axis with its five-point stencil
    in the grid, at a vertex with it along every axis alone (no kink test)."""
    d = shape.shape[0]
    two, three, four, mthree, slope_k, ratio_k = c[0], c[1], c[2], c[3], c[4], c[5]
    eight = c[6]
    every = (1 << d) - 1
    for v in range(index.shape[0]):
        b = index[v]
        inner = 0  # bit k: axis k has the five-point stencil (fourth order only)
        if fourth:
            for k in range(d):
                i = (b // strides[k]) % shape[k]
                if i >= 2 and i <= shape[k] - 3:
                    inner |= 1 << k
        if inner != every:  # the second order (then the fourth along the inner axes)
            for k in range(d):
                n, s, h = shape[k], strides[k], spacing[k]
                i = (b // s) % n
                ip = min(i + 1, n - 1)
                im = max(i - 1, 0)
                f0, fp, fm = flat[b], flat[b + (ip - i) * s], flat[b + (im - i) * s]
                g = (fp - fm) / ((ip - im) * h)
                out[v, k] = g
                central[v, k] = g
                if not kinks or n < 5 or i < 2 or i > n - 3:
                    continue
                fp2, fm2 = flat[b + 2 * s], flat[b - 2 * s]
                dc = abs(fp - two * f0 + fm)
                db = abs(f0 - two * fm + fm2)
                df = abs(fp2 - two * fp + f0)
                slope = max(abs(fp - f0), abs(f0 - fm))
                side = min(db, df)
                if dc > slope_k * slope and dc > ratio_k * side and side <= slope_k * slope:
                    if db <= df:
                        out[v, k] = (three * f0 - four * fm + fm2) / (2 * h)
                    else:
                        out[v, k] = (mthree * f0 + four * fp - fp2) / (2 * h)
            if kinks:  # the one-sided gradient only where it is not the shorter one
                a = 0.0
                e = 0.0
                for k in range(d):
                    a += out[v, k] * out[v, k]
                    e += central[v, k] * central[v, k]
                if a < e:
                    for k in range(d):
                        out[v, k] = central[v, k]
        for k in range(d):
            if (inner >> k) & 1:
                s = strides[k]
                out[v, k] = ((flat[b - 2 * s] - eight * flat[b - s]) + eight * flat[b + s]
                             - flat[b + 2 * s]) / (12 * spacing[k])


_fd_gradient_jit = numba.njit(cache=True, nogil=True)(_fd_gradient_py)


def fd_gradient(values, index, shape, strides, spacing, kinks: bool, slope_k: float,
                ratio_k: float, order: int = 2) -> np.ndarray:
    """Centred differences of grid ``values`` (flat, float32 or float64) at flat vertices
    ``index``, ``(n, d)``; with ``kinks``, the one-sided second-order difference where the
    centred stencil straddles a kink (the test of :func:`isotrack.core._util.kinked`
    with factors ``slope_k`` and ``ratio_k``). One pass over the vertices, where numpy
    gathers each difference across all of them: 4.1 -> 1.2 ms for a 75^3 band's 21.9k
    vertices, 139 -> 18 ms for a 256^3 band's 448k (best of five). The same floats as
    :func:`fd_gradient_reference` (numpy), float32 data included.

    ``order=4``: the fourth-order centred difference along each axis where the vertex is
    two or more vertices from the grid's faces, with no kink test where it is so along
    every axis (:func:`isotrack.core.levelset.fd_gradient_at`)."""
    flat = np.asarray(values).reshape(-1)
    index = np.ascontiguousarray(index, dtype=np.int64)
    out = np.empty((len(index), len(shape)))
    central = np.empty_like(out) if kinks else out  # without the kink test: one array
    c = np.array([2, 3, 4, -3, slope_k, ratio_k, 8], dtype=flat.dtype)
    _fd_gradient_jit(flat, index, np.asarray(shape, dtype=np.int64),
                     np.asarray(strides, dtype=np.int64), np.asarray(spacing, dtype=float),
                     bool(kinks), c, out, central, order == 4)
    return out


# -------------------------------------------------- penalised diagonal blocks
def _penalised_diagonal_py(blocks, own, kblocks, normals, weights):
    """``blocks[own[i]] = kblocks[i] + weights[i] n_i n_i^T`` for each vertex i (in place)."""
    nv, d = normals.shape
    for i in range(nv):
        k = own[i]
        w = weights[i]
        for s in range(d):
            for t in range(d):
                blocks[k, s, t] = kblocks[i, s, t] + w * (normals[i, s] * normals[i, t])


_penalised_diagonal_jit = numba.njit(cache=True, nogil=True)(_penalised_diagonal_py)


def penalised_diagonal(blocks, own, kblocks, normals, weights):
    """Write the normal penalty into a block-row matrix's diagonal blocks, in place.

    ``blocks`` (nb, d, d) the matrix's blocks, ``own`` (nv,) the index of each vertex's
    diagonal block among them, ``kblocks`` (nv, d, d) the stiffness's own diagonal
    blocks, ``normals`` (nv, d) and ``weights`` (nv,): ``blocks[own] = kblocks + w n n^T``
    (robust.Penalised, once per reweighting). One pass without temporaries or the
    (nv, d, d) outer products kept: 0.85 against 3.5 ms at 75^3, 10 against 45-100 ms
    at 256^3; the same floats as numpy's ``kblocks + w[:, None, None] * (n n^T)``.
    Returns ``blocks``.
    """
    _penalised_diagonal_jit(blocks, np.ascontiguousarray(own, dtype=np.int64),
                            np.ascontiguousarray(kblocks, dtype=float),
                            np.ascontiguousarray(normals, dtype=float),
                            np.ascontiguousarray(weights, dtype=float))
    return blocks


def penalised_diagonal_reference(blocks, own, kblocks, normals, weights):
    """:func:`penalised_diagonal` by numpy (on a copy of ``blocks``)."""
    out = np.array(blocks, dtype=float)
    nn = np.einsum("nk,nl->nkl", normals, normals)
    out[own] = kblocks + np.asarray(weights, dtype=float)[:, None, None] * nn
    return out


# ------------------------------------------------------------ band cells
# The vertices of band.py's simplices, from their cells: each simplex type's corners at
# flat offsets from the cell's first vertex. (Its masks stay numpy's: their strided
# views of the box are vectorised, and a compiled pass that reads each cell's corners
# into a bit mask was no faster: 0.69-0.94 against 0.65-0.91 ms at 75^3, slower at 256^3.)
def _cube_corners(shape, offsets):
    """``(flat, types)``: the flat offset of each of a cell's 2^d corners from its first
    vertex (corner c has bit d-1-k of c as its step along axis k), and each simplex
    type's corners as a bit mask over them."""
    shape = tuple(int(n) for n in shape)
    d = len(shape)
    strides = np.cumprod((shape[1:] + (1,))[::-1])[::-1]
    steps = (np.arange(1 << d)[:, None] >> np.arange(d - 1, -1, -1)) & 1  # (2^d, d)
    offsets = np.asarray(offsets, dtype=np.int64)
    corner = offsets @ (1 << np.arange(d - 1, -1, -1))  # (S, d+1): each corner's index
    types = np.bitwise_or.reduce(np.int64(1) << corner, axis=1)
    return np.ascontiguousarray(steps @ strides, dtype=np.int64), types.astype(np.int64)


def _make_simplex_vertex_set(D: int, S: int):
    """The pass below for d = D and S simplex types, closure constants that numba
    unrolls."""
    NC = 1 << D

    def simplex_vertex_set_kernel(mask, shape, corners, types, hit):
        """``hit[v] = True`` for every corner v of the simplices set in ``mask`` (flat,
        cells x types): per cell, its set types' corners as one bit mask over the
        cell's 2^d corners (``types``), then each corner marked once."""
        cshape = shape - 1
        vstride = np.ones(D, dtype=np.int64)
        for k in range(D - 2, -1, -1):
            vstride[k] = vstride[k + 1] * shape[k + 1]
        c = np.zeros(D, dtype=np.int64)  # the cell's multi-index: an odometer
        base = 0  # its first vertex's flat index
        n_cells = 1
        for k in range(D):
            n_cells *= cshape[k]
        for cell in range(n_cells):
            bits = 0
            for p in range(S):
                if mask[cell * S + p]:
                    bits |= types[p]
            if bits:
                for q in range(NC):
                    if (bits >> q) & 1:
                        hit[base + corners[q]] = True
            k = D - 1  # the next cell
            c[k] += 1
            base += 1
            while c[k] == cshape[k] and k > 0:
                c[k] = 0
                k -= 1
                c[k] += 1
                base = 0
                for m in range(D):
                    base += c[m] * vstride[m]

    simplex_vertex_set_kernel.__qualname__ = f"simplex_vertex_set_d{D}_s{S}"
    return simplex_vertex_set_kernel


_VERTEX_SET: dict = {}


def simplex_vertex_set(mask, shape, offsets):
    """Flat indices (increasing) of the vertices of the simplices set in ``mask`` (cells x
    types) of a grid of vertex ``shape`` (``offsets`` (S, d+1, d):
    :attr:`Grid.simplex_offsets`). One compiled pass where numpy ORed the mask into a
    strided view of the grid per corner and type (24 in 3D): 0.42-0.77 against 1.96-2.96
    ms on a 75^3 frame's box, 8.2-8.5 against 33-34 ms at 256^3 (min of 10)."""
    shape = tuple(int(n) for n in shape)
    key = (len(shape), len(offsets))
    if key not in _VERTEX_SET:
        _VERTEX_SET[key] = numba.njit(cache=True, nogil=True)(_make_simplex_vertex_set(*key))
    corners, types = _cube_corners(shape, offsets)
    hit = np.zeros(int(np.prod(shape)), dtype=np.bool_)
    _VERTEX_SET[key](np.ascontiguousarray(mask, dtype=np.bool_).reshape(-1),
                     np.asarray(shape, dtype=np.int64), corners, types, hit)
    return np.flatnonzero(hit)


def simplex_vertex_set_reference(mask, shape, offsets):
    """:func:`simplex_vertex_set` by numpy: the mask ORed into each corner's view."""
    shape = tuple(int(n) for n in shape)
    hit = np.zeros(shape, dtype=bool)
    cmask = mask.reshape(tuple(n - 1 for n in shape) + (mask.shape[1],))
    for p, offs in enumerate(offsets):
        for o in offs:  # corner o of type p: the cells' view of the grid shifted by o
            hit[tuple(slice(int(k), n - 1 + int(k)) for k, n in zip(o, shape))] |= cmask[..., p]
    return np.flatnonzero(hit)


# ------------------------------------------------------ neighbours' speeds
def _row_sum(a, start, n):
    """``a[start:start + n].sum()`` as numpy adds a contiguous row: one by one from
    0.0 below eight terms, else eight running sums, combined pairwise, then the rest
    (its pairwise summation, for rows of at most 128)."""
    if n < 8:
        res = 0.0
        for t in range(n):
            res += a[start + t]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    m = n - n % 8
    for t in range(start + 8, start + m, 8):
        r0 += a[t]
        r1 += a[t + 1]
        r2 += a[t + 2]
        r3 += a[t + 3]
        r4 += a[t + 4]
        r5 += a[t + 5]
        r6 += a[t + 6]
        r7 += a[t + 7]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for t in range(start + m, start + n):
        res += a[t]
    return res


_row_sum_jit = numba.njit(cache=True, nogil=True, inline="always")(_row_sum)


def _neighbour_sums_py(speed, nbr, present, k, total):
    """``k[i]``: vertex i's present neighbours but itself; ``total[i]``: their speeds'
    sum, a row of the speeds at present neighbours and zeros elsewhere summed as numpy
    sums it (:func:`_row_sum`)."""
    nv, n_off = nbr.shape
    row = np.empty(n_off)  # one row's terms
    for i in range(nv):
        c = 0
        for o in range(n_off):
            j = nbr[i, o]
            if present[i, o] and j != i:
                row[o] = speed[max(j, 0)]
                c += 1
            else:
                row[o] = 0.0
        k[i] = c
        total[i] = _row_sum_jit(row, 0, n_off)


_neighbour_sums_jit = numba.njit(cache=True, nogil=True)(_neighbour_sums_py)


def neighbour_sums(speed, nbr, present):
    """``(k, total)``: per band vertex, its present neighbours in the vertex graph but
    itself (``nbr``/``present`` (nv, n_off), robust.py's :func:`speed_noise`), and the
    sum of their ``speed``. One pass where numpy built (rows, n_off) temporaries: 0.31
    against 5.5 ms at 75^3 (min of 20 calls); the same floats as numpy's row sums."""
    nv = len(nbr)
    k = np.empty(nv, dtype=np.int64)
    total = np.empty(nv)
    _neighbour_sums_jit(np.ascontiguousarray(speed, dtype=float), np.ascontiguousarray(nbr),
                        np.ascontiguousarray(present), k, total)
    return k, total


def neighbour_sums_reference(speed, nbr, present, rows=1 << 16):
    """:func:`neighbour_sums` by numpy, ``rows`` rows at a time."""
    nv = len(nbr)
    k = np.empty(nv, dtype=np.int64)
    total = np.empty(nv)
    for a in range(0, nv, rows):  # row blocks: (rows, n_off) temporaries, not (nv, ...)
        b = min(a + rows, nv)
        use = present[a:b] & (nbr[a:b] != np.arange(a, b)[:, None])  # the own offset skipped
        k[a:b] = use.sum(axis=1)
        total[a:b] = np.where(use, speed[np.maximum(nbr[a:b], 0)], 0.0).sum(axis=1)
    return k, total


# ------------------------------------------------------- block rows (BSR)
def _block_rows_py(indptr, indices, data, q, bptr, bind, blocks):
    """Fill the q x q blocks of a block-layout CSR matrix (see :func:`block_rows`).

    Returns False (and stops) where the rows of a vertex differ in their
    columns or a row does not hold q consecutive columns per neighbour.
    """
    nb = bptr.shape[0] - 1
    for i in range(nb):
        r0 = indptr[i * q]
        width = indptr[i * q + 1] - r0
        if width != (bptr[i + 1] - bptr[i]) * q:
            return False
        for s in range(q):
            base = indptr[i * q + s]
            if indptr[i * q + s + 1] - base != width:
                return False
            for kk in range(bptr[i + 1] - bptr[i]):
                k = bptr[i] + kk
                j = indices[base + kk * q]
                if j % q != 0:
                    return False
                if s == 0:
                    bind[k] = j // q
                elif bind[k] != j // q:
                    return False
                for t in range(q):
                    if indices[base + kk * q + t] != j + t:
                        return False
                    blocks[k, s, t] = data[base + kk * q + t]
    return True


_block_rows_jit = numba.njit(cache=True, nogil=True)(_block_rows_py)


def block_rows(A, q: int):
    """The block-CSR (BSR) form ``(bptr, bind, blocks)`` of a q-block-layout CSR matrix, or None.

    The layout of the Killing systems (:func:`band_reduced_csr`): the q rows
    of vertex i hold the same columns, q consecutive ones per neighbour j.
    Then ``blocks[k]`` (q, q) is A's block (i, ``bind[k]``) for k in
    ``bptr[i]:bptr[i+1]``: one column index per q x q block instead of one
    per entry, which :func:`block_matvec` reads. None for any other layout.
    """
    n = A.shape[0]
    if n % q or A.shape[1] != n:
        return None
    nb = n // q
    widths = A.indptr[1::q][:nb] - A.indptr[0:-1:q][:nb]
    if np.any(widths % q):
        return None
    bptr = np.zeros(nb + 1, dtype=np.int64)
    np.cumsum(widths // q, out=bptr[1:])
    bind = np.empty(int(bptr[-1]), dtype=np.int32)
    blocks = np.empty((int(bptr[-1]), q, q))
    ok = _block_rows_jit(A.indptr, A.indices, A.data, int(q), bptr, bind, blocks)
    return (bptr, bind, blocks) if ok else None


def block_rows_reference(A, q: int):
    """:func:`block_rows` by scipy's BSR conversion (None where the layout differs)."""
    import scipy.sparse as sp

    n = A.shape[0]
    if n % q or A.shape[1] != n:
        return None
    B = sp.bsr_matrix(A, blocksize=(q, q))
    B.sort_indices()
    # the layout stores every entry of a block that it touches: count the stored entries
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    touched = np.unique((rows // q).astype(np.int64) * (n // q) + A.indices // q)
    if len(touched) * q * q != A.nnz or len(touched) != len(B.indices):
        return None
    return B.indptr.astype(np.int64), B.indices.astype(np.int32), B.data


def _make_block_matvec(Q: int, SHARED: bool = False):
    """The kernel below for q = Q, a closure constant that numba unrolls; q = 2 and 3 keep
    each row's sums in scalars (the same floats: each sum still adds its terms one by one
    in the same order; at 256^3 44.4-45.4 -> 36.4-41.6 ms a product, at 75^3 1.8-2.2 ms
    either way, min and median of five rounds). ``SHARED``: block k is
    ``blocks[kind[k]]`` (:func:`band_stiffness_shared`), else ``blocks[k]``.

    The blocks and the entries of x are read at unsigned indices (``np.uint64``): numba
    adds the length to a negative signed index before it reads, a compare and a select
    for every read, which unsigned ones skip. The same floats, 22 % faster at 75^3
    (0.876-0.879 -> 0.683-0.697 ms, 3 x 3 shared blocks) and 17 % at 256^3 (24.1-24.3
    -> 19.6-20.3 ms), the min of 30 and 10 calls, three rounds."""
    U = np.uint64(Q)

    def block_matvec_kernel(bptr, bind, blocks, kind, x, y):
        """``y = A x`` for A in block-CSR form (:func:`block_rows`)."""
        q = Q
        acc = np.empty(q, dtype=y.dtype)
        for i in range(bptr.shape[0] - 1):
            for s in range(q):
                acc[s] = 0.0
            for k in range(np.uint64(bptr[i]), np.uint64(bptr[i + 1])):
                j = np.uint64(bind[k]) * U
                b = np.uint64(kind[k]) if SHARED else k
                for s in range(q):
                    v = acc[s]
                    for t in range(q):
                        v += blocks[b, s, t] * x[j + np.uint64(t)]
                    acc[s] = v
            for s in range(q):
                y[i * q + s] = acc[s]

    def block_matvec_kernel_2(bptr, bind, blocks, kind, x, y):
        """``y = A x`` for 2 x 2 blocks."""
        zero = y.dtype.type(0)
        one, two = np.uint64(1), np.uint64(2)
        for i in range(bptr.shape[0] - 1):
            a0 = a1 = zero
            for k in range(np.uint64(bptr[i]), np.uint64(bptr[i + 1])):
                j = np.uint64(bind[k]) * two
                b = np.uint64(kind[k]) if SHARED else k
                x0, x1 = x[j], x[j + one]
                a0 = (a0 + blocks[b, 0, 0] * x0) + blocks[b, 0, 1] * x1
                a1 = (a1 + blocks[b, 1, 0] * x0) + blocks[b, 1, 1] * x1
            y[2 * i], y[2 * i + 1] = a0, a1

    def block_matvec_kernel_3(bptr, bind, blocks, kind, x, y):
        """``y = A x`` for 3 x 3 blocks."""
        zero = y.dtype.type(0)
        one, two, three = np.uint64(1), np.uint64(2), np.uint64(3)
        for i in range(bptr.shape[0] - 1):
            a0 = a1 = a2 = zero
            for k in range(np.uint64(bptr[i]), np.uint64(bptr[i + 1])):
                j = np.uint64(bind[k]) * three
                b = np.uint64(kind[k]) if SHARED else k
                x0, x1, x2 = x[j], x[j + one], x[j + two]
                a0 = ((a0 + blocks[b, 0, 0] * x0) + blocks[b, 0, 1] * x1) + blocks[b, 0, 2] * x2
                a1 = ((a1 + blocks[b, 1, 0] * x0) + blocks[b, 1, 1] * x1) + blocks[b, 1, 2] * x2
                a2 = ((a2 + blocks[b, 2, 0] * x0) + blocks[b, 2, 1] * x1) + blocks[b, 2, 2] * x2
            y[3 * i], y[3 * i + 1], y[3 * i + 2] = a0, a1, a2

    return {2: block_matvec_kernel_2, 3: block_matvec_kernel_3}.get(Q, block_matvec_kernel)


_BLOCK_MATVEC = {}
_NO_KIND = np.zeros(0, dtype=np.int32)


def block_matvec(bptr, bind, blocks, x, out=None, kind=None):
    """``A x`` for A in block-CSR form ``(bptr, bind, blocks)`` (:func:`block_rows`).

    One column index per block and the q x q products unrolled: 1.4x faster
    than scipy's CSR product at 75^3 (3.2 against 4.6 ms, q = 3), and in
    float32 blocks (with a float32 ``x``) 2x. ``kind`` given: block k is
    ``blocks[kind[k]]`` (shared blocks, :func:`band_stiffness_shared`).
    """
    q = blocks.shape[1]
    shared = kind is not None
    kernel = _BLOCK_MATVEC.get((q, shared))
    if kernel is None:
        kernel = _BLOCK_MATVEC[q, shared] = numba.njit(cache=True, nogil=True)(
            _make_block_matvec(q, shared))
    y = np.empty(len(x), dtype=np.result_type(blocks.dtype, x.dtype)) if out is None else out
    kernel(bptr, bind, blocks, kind if shared else _NO_KIND, x, y)
    return y


def _make_block_gauss_seidel(Q: int, SHARED: bool, FORWARD: bool, RESIDUAL: bool = False):
    """The sweep below for q = Q (2 or 3, unrolled), shared blocks or not, its direction,
    and (forward only) whether it writes the residual too (closure constants). Unsigned
    indices, as in :func:`_make_block_matvec`."""
    U = np.uint64(Q)

    def block_gauss_seidel_kernel(bptr, bind, blocks, kind, inv, r, x, t):
        """One block Gauss-Seidel sweep (see :func:`block_gauss_seidel`)."""
        n = bptr.shape[0] - 1
        one, two = np.uint64(1), np.uint64(2)
        for step in range(n):
            i = step if FORWARD else n - 1 - step
            ui = np.uint64(i) * U
            a0 = r[ui]
            a1 = r[ui + one]
            a2 = r[ui + two] if Q == 3 else 0.0
            kd = np.int64(-1)  # the diagonal block (the residual's own row)
            start, stop = np.uint64(bptr[i]), np.uint64(bptr[i + 1])
            for step_k in range(stop - start):
                # backward with a row's own blocks: the row's blocks in decreasing order
                # too, so that the sweep reads them in one decreasing run (rows down and
                # blocks up defeat the prefetch: the exact constraint's 2 x 2 blocks at
                # 75^3, 0.67 / 1.01 -> 0.48 / 0.53 ms min / median; shared blocks, read
                # from a small table, lose 2-4 % by it and keep the rows' order)
                k = (start + np.uint64(step_k) if FORWARD or SHARED
                     else stop - one - np.uint64(step_k))
                jj = bind[k]
                if FORWARD:  # from x = 0: x is still zero from row i on
                    if jj >= i:
                        if RESIDUAL and jj == i:
                            kd = np.int64(k)
                        continue
                elif jj == i:
                    continue
                j = np.uint64(jj) * U
                b = np.uint64(kind[k]) if SHARED else k
                if Q == 3:
                    x0, x1, x2 = x[j], x[j + one], x[j + two]
                    a0 -= (blocks[b, 0, 0] * x0 + blocks[b, 0, 1] * x1) + blocks[b, 0, 2] * x2
                    a1 -= (blocks[b, 1, 0] * x0 + blocks[b, 1, 1] * x1) + blocks[b, 1, 2] * x2
                    a2 -= (blocks[b, 2, 0] * x0 + blocks[b, 2, 1] * x1) + blocks[b, 2, 2] * x2
                else:
                    x0, x1 = x[j], x[j + one]
                    a0 -= blocks[b, 0, 0] * x0 + blocks[b, 0, 1] * x1
                    a1 -= blocks[b, 1, 0] * x0 + blocks[b, 1, 1] * x1
            m = np.uint64(i)
            if Q == 3:
                y0 = (inv[m, 0, 0] * a0 + inv[m, 0, 1] * a1) + inv[m, 0, 2] * a2
                y1 = (inv[m, 1, 0] * a0 + inv[m, 1, 1] * a1) + inv[m, 1, 2] * a2
                y2 = (inv[m, 2, 0] * a0 + inv[m, 2, 1] * a1) + inv[m, 2, 2] * a2
                x[ui], x[ui + one], x[ui + two] = y0, y1, y2
            else:
                y0 = inv[m, 0, 0] * a0 + inv[m, 0, 1] * a1
                y1 = inv[m, 1, 0] * a0 + inv[m, 1, 1] * a1
                y2 = 0.0
                x[ui], x[ui + one] = y0, y1
            if RESIDUAL:  # row i's own part, a_i - A_ii x_i; rows after it take theirs off
                if kd >= 0:
                    b = np.uint64(kind[kd]) if SHARED else np.uint64(kd)
                    if Q == 3:
                        a0 -= (blocks[b, 0, 0] * y0 + blocks[b, 0, 1] * y1) + blocks[b, 0, 2] * y2
                        a1 -= (blocks[b, 1, 0] * y0 + blocks[b, 1, 1] * y1) + blocks[b, 1, 2] * y2
                        a2 -= (blocks[b, 2, 0] * y0 + blocks[b, 2, 1] * y1) + blocks[b, 2, 2] * y2
                    else:
                        a0 -= blocks[b, 0, 0] * y0 + blocks[b, 0, 1] * y1
                        a1 -= blocks[b, 1, 0] * y0 + blocks[b, 1, 1] * y1
                t[ui] = a0
                t[ui + one] = a1
                if Q == 3:
                    t[ui + two] = a2
                # the rows before i, by symmetry (A_ji = A_ij^T): t_j -= A_ij^T x_i, from the
                # blocks this row has just read
                for k in range(np.uint64(bptr[i]), np.uint64(bptr[i + 1])):
                    jj = bind[k]
                    if jj >= i:
                        continue
                    j = np.uint64(jj) * U
                    b = np.uint64(kind[k]) if SHARED else k
                    if Q == 3:
                        t[j] -= (blocks[b, 0, 0] * y0 + blocks[b, 1, 0] * y1) + blocks[b, 2, 0] * y2
                        t[j + one] -= ((blocks[b, 0, 1] * y0 + blocks[b, 1, 1] * y1)
                                       + blocks[b, 2, 1] * y2)
                        t[j + two] -= ((blocks[b, 0, 2] * y0 + blocks[b, 1, 2] * y1)
                                       + blocks[b, 2, 2] * y2)
                    else:
                        t[j] -= blocks[b, 0, 0] * y0 + blocks[b, 1, 0] * y1
                        t[j + one] -= blocks[b, 0, 1] * y0 + blocks[b, 1, 1] * y1

    block_gauss_seidel_kernel.__qualname__ = (f"block_gauss_seidel_q{Q}"
                                              f"{'_shared' if SHARED else ''}"
                                              f"_{'forward' if FORWARD else 'backward'}"
                                              f"{'_residual' if RESIDUAL else ''}")
    return block_gauss_seidel_kernel


_GAUSS_SEIDEL: dict = {}
_NO_RESIDUAL = np.zeros(0)


def block_gauss_seidel(bptr, bind, blocks, inv, r, x, kind=None, forward=True, residual=None):
    """One block Gauss-Seidel sweep for ``A x = r``, A in block-CSR form (:func:`block_rows`),
    written into ``x``; ``inv`` (n, q, q) the inverses of A's diagonal blocks, q 2 or 3.

    ``forward``: rows in increasing order, from ``x = 0`` (x's entries are overwritten
    before they are read: the blocks right of the diagonal are skipped); else rows in
    decreasing order, from ``x`` as it is. Row i sets ``x_i = inv_i (r_i - sum_j A_ij
    x_j)`` over its blocks j != i in their order, each block's product summed before it
    is taken off. The two make the two-level cycle's symmetric smoothing
    (:class:`isotrack.core.solvers.TwoLevel`). ``kind`` given: block k is
    ``blocks[kind[k]]`` (shared blocks, :func:`band_stiffness_shared`).

    ``residual`` (forward only; A symmetric): an array that receives ``r - A x`` as well,
    without a product of its own. Row i's part left of the diagonal is the sweep's own
    sum; its diagonal block is applied once more; the part right of it comes from the
    rows after i, which take ``A_ji^T x_j`` off it from the blocks they read anyway.
    Returns ``x``, or ``(x, residual)`` with ``residual`` given.
    """
    q = blocks.shape[1]
    if q not in (2, 3):
        raise ValueError(f"block_gauss_seidel takes 2 x 2 or 3 x 3 blocks, got {q} x {q}")
    with_residual = residual is not None
    if with_residual and not forward:
        raise ValueError("block_gauss_seidel writes a residual in the forward sweep only")
    shared = kind is not None
    key = (q, shared, bool(forward), with_residual)
    kernel = _GAUSS_SEIDEL.get(key)
    if kernel is None:
        kernel = _GAUSS_SEIDEL[key] = numba.njit(cache=True, nogil=True)(
            _make_block_gauss_seidel(*key))
    kernel(bptr, bind, blocks, kind if shared else _NO_KIND, np.ascontiguousarray(inv), r, x,
           residual if with_residual else _NO_RESIDUAL)
    return (x, residual) if with_residual else x


def block_gauss_seidel_reference(bptr, bind, blocks, inv, r, x, kind=None, forward=True,
                                 residual=None):
    """:func:`block_gauss_seidel` row by row in numpy (each row's sum by one ``einsum``), its
    residual by scipy's BSR product."""
    blocks = blocks if kind is None else blocks[kind]
    q = blocks.shape[1]
    n = len(bptr) - 1
    x = x.reshape(n, q)
    if forward:
        x[:] = 0.0
    for i in (range(n) if forward else range(n - 1, -1, -1)):
        ks = np.arange(bptr[i], bptr[i + 1])
        ks = ks[bind[ks] != i]
        acc = r[i * q:(i + 1) * q] - np.einsum("kst,kt->s", blocks[ks], x[bind[ks]])
        x[i] = inv[i] @ acc
    x = x.reshape(-1)
    if residual is None:
        return x
    import scipy.sparse as sp

    residual[:] = r - sp.bsr_matrix((blocks, bind, bptr), shape=(n * q, n * q)) @ x
    return x, residual


def block_matvec_reference(bptr, bind, blocks, x, out=None, kind=None):
    """:func:`block_matvec` by scipy's BSR product (of the blocks ``blocks[kind]``)."""
    import scipy.sparse as sp

    blocks = blocks if kind is None else blocks[kind]
    q = blocks.shape[1]
    n = (len(bptr) - 1) * q
    return sp.bsr_matrix((blocks, bind, bptr), shape=(n, n)) @ x


# --------------------------------------------------------- Galerkin product
def _make_aggregate_products(Q: int, R: int):
    """``(restrict, prolong)`` below for q = Q and R candidates, closure constants that
    numba unrolls; an aggregate's entries are read at unsigned indices (no check for a
    negative one). The same floats as with run-time sizes and signed indices, a third
    faster: at 75^3 (q = 3, R = 6) 0.235 -> 0.151 ms a restriction, 0.215 -> 0.136 ms a
    prolongation, at 256^3 4.9 -> 3.3 and 4.6 -> 3.1 ms (min of 30 and 10 calls), each
    once in every cycle of the two-level preconditioner."""

    def aggregate_restrict_kernel(agg, vals, keep, col_id, r, out):
        """``out = P^T r`` for P of an aggregation: vertex i's rows over its aggregate's
        columns."""
        for i in range(vals.shape[0]):
            a = np.uint64(agg[i])
            for k in range(R):
                if keep[a, k]:
                    c = np.uint64(col_id[a, k])
                    acc = out[c]  # the terms of column c one by one, in the order of P's rows
                    for s in range(Q):
                        acc += vals[i, s, k] * r[i * Q + s]
                    out[c] = acc

    def aggregate_prolong_kernel(agg, vals, fill, y, out):
        """``out = P y`` for P of an aggregation: row (i, s) over its aggregate's R columns."""
        for i in range(vals.shape[0]):
            a = np.uint64(agg[i])
            for s in range(Q):
                acc = 0.0  # the terms of the row one by one, in the order of P's CSR row
                for k in range(R):
                    acc += vals[i, s, k] * y[np.uint64(fill[a, k])]
                out[i * Q + s] = acc

    aggregate_restrict_kernel.__qualname__ = f"aggregate_restrict_q{Q}_r{R}"
    aggregate_prolong_kernel.__qualname__ = f"aggregate_prolong_q{Q}_r{R}"
    return aggregate_restrict_kernel, aggregate_prolong_kernel


_AGGREGATE_PRODUCTS: dict = {}


def _aggregate_products(q: int, r: int):
    """The compiled ``(restrict, prolong)`` of :func:`_make_aggregate_products`."""
    key = (int(q), int(r))
    if key not in _AGGREGATE_PRODUCTS:
        _AGGREGATE_PRODUCTS[key] = tuple(numba.njit(cache=True, nogil=True)(f)
                                         for f in _make_aggregate_products(*key))
    return _AGGREGATE_PRODUCTS[key]


def aggregate_restrict(agg, vals, keep, col_id, r, m: int):
    """``P^T r``, ``(m,)``, for the prolongation ``P`` of an aggregation (solvers/coarse.py).

    ``vals`` (nv, q, R) are P's rows at each vertex over its aggregate's R candidates,
    ``keep`` (na, R) the candidates kept and ``col_id`` (na, R) their columns. Each
    column's terms are added in the order of P's rows, as the product with P's
    transpose in CSR adds them: the same floats, without that transpose (a copy of P,
    107 MB at 256^3).
    """
    out = np.zeros(m)
    restrict = _aggregate_products(*vals.shape[1:])[0]
    restrict(np.ascontiguousarray(agg, dtype=np.int64), np.ascontiguousarray(vals),
             np.ascontiguousarray(keep), np.ascontiguousarray(col_id, dtype=np.int64),
             np.ascontiguousarray(r, dtype=float), out)
    return out


def aggregate_prolong(agg, vals, fill, y):
    """``P y``, ``(nv q,)``, for the prolongation ``P`` of an aggregation (solvers/coarse.py).

    ``fill`` (na, R) are the columns of P's CSR rows over each aggregate's R entries (a
    dropped candidate's zero at the column of the last kept one before it): each row's
    terms are added in the order scipy's CSR product adds them, so the floats are P's
    product, without P's column indices (32 MB at 256^3).
    """
    nv, q, r = vals.shape
    out = np.empty(nv * q)
    prolong = _aggregate_products(q, r)[1]
    prolong(np.ascontiguousarray(agg, dtype=np.int64), np.ascontiguousarray(vals),
            np.ascontiguousarray(fill, dtype=np.int64), np.ascontiguousarray(y, dtype=float), out)
    return out


def aggregate_prolong_reference(agg, vals, fill, y):
    """:func:`aggregate_prolong` by scipy: the CSR matrix of those rows, times ``y``."""
    import scipy.sparse as sp

    nv, q, R = vals.shape
    indices = np.repeat(np.asarray(fill)[agg], q, axis=0).reshape(-1)
    P = sp.csr_matrix((vals.reshape(-1), indices, np.arange(0, nv * q * R + 1, R)),
                      shape=(nv * q, len(y)))
    return P @ np.asarray(y, dtype=float)


def aggregate_restrict_reference(agg, vals, keep, col_id, r, m: int):
    """:func:`aggregate_restrict` by numpy: every kept term, summed per column."""
    nv, q, R = vals.shape
    mask = np.broadcast_to(keep[agg][:, None, :], (nv, q, R))
    cols = np.broadcast_to(col_id[agg][:, None, :], (nv, q, R))[mask]
    terms = (vals * np.asarray(r, dtype=float).reshape(nv, q)[:, :, None])[mask]
    return np.bincount(cols, weights=terms, minlength=m).astype(float)


def _make_project_blocks(D: int, Q: int, SHARED: bool = False):
    """The kernel below for d = D and q = Q, closure constants that numba unrolls
    (``SHARED``: block k is ``blocks[kind[k]]``)."""

    def project_blocks_kernel(bptr, bind, blocks, kind, Z, w, out, rhs):
        """``out[k] = Z_i^T K_k Z_j`` and ``rhs_i = -sum_k Z_i^T K_k w_j`` over row i's blocks."""
        T = np.empty((D, Q))
        Kw = np.empty(D)
        for i in range(bptr.shape[0] - 1):
            for s in range(Q):
                rhs[i * Q + s] = 0.0
            for k in range(bptr[i], bptr[i + 1]):
                j = bind[k]
                kk = kind[k] if SHARED else k
                for a in range(D):
                    v = 0.0
                    for c in range(D):
                        v += blocks[kk, a, c] * w[j, c]
                    Kw[a] = v
                    for b in range(Q):
                        v = 0.0
                        for c in range(D):
                            v += blocks[kk, a, c] * Z[j, c, b]
                        T[a, b] = v
                for s in range(Q):
                    v = 0.0
                    for a in range(D):
                        v += Z[i, a, s] * Kw[a]
                    rhs[i * Q + s] -= v
                    for b in range(Q):
                        v = 0.0
                        for a in range(D):
                            v += Z[i, a, s] * T[a, b]
                        out[k, s, b] = v

    def project_blocks_kernel_32(bptr, bind, blocks, kind, Z, w, out, rhs):
        """The kernel above for d = 3 and q = 2, its sums in scalars: each block's entries
        and each vertex's frame read once, no scratch array (which numba must assume
        shares memory with the arguments, so that it read every entry again for each
        use). The same sums in the same order, the same floats: at 75^3 (a sheared
        ellipsoid's 300k blocks) 7.2-7.9 -> 3.5-3.7 ms, the min of 20 calls, four
        rounds."""
        for i in range(bptr.shape[0] - 1):
            z00, z01 = Z[i, 0, 0], Z[i, 0, 1]
            z10, z11 = Z[i, 1, 0], Z[i, 1, 1]
            z20, z21 = Z[i, 2, 0], Z[i, 2, 1]
            r0 = 0.0
            r1 = 0.0
            for k in range(np.uint64(bptr[i]), np.uint64(bptr[i + 1])):
                j = np.uint64(bind[k])
                kk = np.uint64(kind[k]) if SHARED else k
                b00, b01, b02 = blocks[kk, 0, 0], blocks[kk, 0, 1], blocks[kk, 0, 2]
                b10, b11, b12 = blocks[kk, 1, 0], blocks[kk, 1, 1], blocks[kk, 1, 2]
                b20, b21, b22 = blocks[kk, 2, 0], blocks[kk, 2, 1], blocks[kk, 2, 2]
                w0, w1, w2 = w[j, 0], w[j, 1], w[j, 2]
                y00, y01 = Z[j, 0, 0], Z[j, 0, 1]
                y10, y11 = Z[j, 1, 0], Z[j, 1, 1]
                y20, y21 = Z[j, 2, 0], Z[j, 2, 1]
                k0 = ((0.0 + b00 * w0) + b01 * w1) + b02 * w2  # (K w_j)_a
                k1 = ((0.0 + b10 * w0) + b11 * w1) + b12 * w2
                k2 = ((0.0 + b20 * w0) + b21 * w1) + b22 * w2
                t00 = ((0.0 + b00 * y00) + b01 * y10) + b02 * y20  # (K Z_j)_ab
                t01 = ((0.0 + b00 * y01) + b01 * y11) + b02 * y21
                t10 = ((0.0 + b10 * y00) + b11 * y10) + b12 * y20
                t11 = ((0.0 + b10 * y01) + b11 * y11) + b12 * y21
                t20 = ((0.0 + b20 * y00) + b21 * y10) + b22 * y20
                t21 = ((0.0 + b20 * y01) + b21 * y11) + b22 * y21
                r0 -= ((0.0 + z00 * k0) + z10 * k1) + z20 * k2
                r1 -= ((0.0 + z01 * k0) + z11 * k1) + z21 * k2
                out[k, 0, 0] = ((0.0 + z00 * t00) + z10 * t10) + z20 * t20
                out[k, 0, 1] = ((0.0 + z00 * t01) + z10 * t11) + z20 * t21
                out[k, 1, 0] = ((0.0 + z01 * t00) + z11 * t10) + z21 * t20
                out[k, 1, 1] = ((0.0 + z01 * t01) + z11 * t11) + z21 * t21
            rhs[2 * i] = r0
            rhs[2 * i + 1] = r1

    return project_blocks_kernel_32 if (D, Q) == (3, 2) else project_blocks_kernel


_PROJECT = {}


def project_block_rows(bptr, bind, blocks, Z, w, kind=None):
    """The reduced system of eq. 12 from the stiffness K in block rows: ``(blocks, rhs)``.

    ``K`` as ``(bptr, bind, blocks)`` with d x d blocks (:func:`band_stiffness_bsr`),
    ``Z`` (nv, d, q) the tangent frames and ``w`` (nv, d) the normal part: the
    blocks ``Z_i^T K_ij Z_j`` of ``Z^T K Z`` in K's own layout and ``-Z^T K w``.
    What :func:`band_reduced_bsr` sums from the simplices, to round-off (another
    order of the same sums): where the robust constraint has assembled K and gives
    way to the exact one, the reduced system is read from K, not assembled again.
    ``kind`` given: K's block k is ``blocks[kind[k]]`` (:func:`band_stiffness_shared`).
    """
    d, q = Z.shape[1], Z.shape[2]
    shared = kind is not None
    kernel = _PROJECT.get((d, q, shared))
    if kernel is None:
        kernel = _PROJECT[d, q, shared] = numba.njit(cache=True, nogil=True)(
            _make_project_blocks(d, q, shared))
    out = np.empty((len(bind), q, q))
    rhs = np.empty((len(bptr) - 1) * q)
    kernel(bptr, bind, np.ascontiguousarray(blocks, dtype=float),
           kind if shared else _NO_KIND, np.ascontiguousarray(Z),
           np.ascontiguousarray(w, dtype=float), out, rhs)
    return out, rhs


def project_block_rows_reference(bptr, bind, blocks, Z, w, kind=None):
    """:func:`project_block_rows` by numpy products over all blocks at once."""
    blocks = blocks if kind is None else blocks[kind]
    rows = np.repeat(np.arange(len(bptr) - 1), np.diff(bptr))
    out = np.einsum("kas,kac,kcb->ksb", Z[rows], blocks, Z[bind])
    Kw = np.einsum("kac,kc->ka", blocks, w[bind])
    rhs = np.zeros((len(bptr) - 1, Z.shape[2]))
    np.add.at(rhs, rows, -np.einsum("kas,ka->ks", Z[rows], Kw))
    return out, rhs.reshape(-1)


def _block_rows_product_py(T, sl, A, kk, vals, j):
    """``T[sl] += A[kk] @ vals[j]``, each entry's q terms added one by one in order."""
    q, r = vals.shape[1], vals.shape[2]
    for s in range(q):
        for t in range(q):
            v = A[kk, s, t]
            for m in range(r):
                T[sl, s, m] += v * vals[j, t, m]


def _block_rows_product_3_py(T, sl, A, kk, vals, j):
    """:func:`_block_rows_product_py` for 3 x 3 blocks: the block's entries and each
    column of ``vals[j]`` read once, each entry of T read and written once (the same
    sums in the same order)."""
    b00, b01, b02 = A[kk, 0, 0], A[kk, 0, 1], A[kk, 0, 2]
    b10, b11, b12 = A[kk, 1, 0], A[kk, 1, 1], A[kk, 1, 2]
    b20, b21, b22 = A[kk, 2, 0], A[kk, 2, 1], A[kk, 2, 2]
    for m in range(vals.shape[2]):
        v0, v1, v2 = vals[j, 0, m], vals[j, 1, m], vals[j, 2, m]
        T[sl, 0, m] = ((T[sl, 0, m] + b00 * v0) + b01 * v1) + b02 * v2
        T[sl, 1, m] = ((T[sl, 1, m] + b10 * v0) + b11 * v1) + b12 * v2
        T[sl, 2, m] = ((T[sl, 2, m] + b20 * v0) + b21 * v1) + b22 * v2


def _block_rows_product_2_py(T, sl, A, kk, vals, j):
    """:func:`_block_rows_product_3_py` for 2 x 2 blocks."""
    b00, b01, b10, b11 = A[kk, 0, 0], A[kk, 0, 1], A[kk, 1, 0], A[kk, 1, 1]
    for m in range(vals.shape[2]):
        v0, v1 = vals[j, 0, m], vals[j, 1, m]
        T[sl, 0, m] = (T[sl, 0, m] + b00 * v0) + b01 * v1
        T[sl, 1, m] = (T[sl, 1, m] + b10 * v0) + b11 * v1


_block_rows_product = numba.njit(cache=True, nogil=True, inline="always")(
    _block_rows_product_py)
_block_rows_product_3 = numba.njit(cache=True, nogil=True, inline="always")(
    _block_rows_product_3_py)
_block_rows_product_2 = numba.njit(cache=True, nogil=True, inline="always")(
    _block_rows_product_2_py)


def _rows_times_block_3_py(blocks, a, sl, vals, i, T):
    """``blocks[a, sl] += vals[i]^T T[sl]`` for q = 3, each entry's sum from 0.0 in order,
    vertex i's entries read once a column."""
    for k1 in range(vals.shape[2]):
        p0, p1, p2 = vals[i, 0, k1], vals[i, 1, k1], vals[i, 2, k1]
        for m in range(vals.shape[2]):
            blocks[a, sl, k1, m] += (((0.0 + p0 * T[sl, 0, m]) + p1 * T[sl, 1, m])
                                     + p2 * T[sl, 2, m])


_rows_times_block_3 = numba.njit(cache=True, nogil=True, inline="always")(
    _rows_times_block_3_py)


def _make_aggregate_galerkin(Q: int, R: int, SHARED: bool = False):
    """The kernel below for q = Q and r = R, closure constants that numba unrolls
    (``SHARED``: A's block k is ``bblocks[kind[k]]``)."""

    def aggregate_galerkin_kernel(bptr, bind, bblocks, kind, agg, mem_ptr, members, vals, bcol,
                                  nb, blocks):
        """``P^T A P`` by aggregate blocks, for A in q x q block rows (see the wrapper).

        Aggregate a couples to ``nb[a]`` aggregates ``bcol[a, :nb[a]]`` (increasing)
        with the r x r blocks ``blocks[a, k]``. Per vertex i, ``T_b = sum_j
        A_ij P_j`` over its neighbours j in aggregate b first, then ``P_i^T T_b``:
        r q (q + r) products per q x q block of A. Returns False (and stops) if an
        aggregate meets more than ``bcol.shape[1]``. For q = 3 and 2 each block's
        entries and each column of P_j are read once and each entry of T_b read and
        written once (:func:`_block_rows_product_3_py`), which numba cannot do itself as
        T might share memory with A or P: at 75^3 10.2-10.4 -> 5.9-7.0 ms (q = 3, the
        robust constraint's) and 7.1-7.5 -> 5.1 ms (q = 2, the exact constraint's), the
        min of 15 calls, three rounds; the same floats.
        """
        na, maxb = bcol.shape
        q, r = Q, R
        mark = np.full(na, -1, dtype=np.int64)
        slot = np.zeros(na, dtype=np.int64)
        T = np.zeros((maxb, q, r))
        seen = np.full(maxb, -1, dtype=np.int64)
        touched = np.empty(maxb, dtype=np.int64)
        for a in range(na):
            cnt = 0
            for mi in range(mem_ptr[a], mem_ptr[a + 1]):
                i = members[mi]
                nt = 0
                for k in range(bptr[i], bptr[i + 1]):
                    j = bind[k]
                    b = agg[j]
                    if mark[b] != a:
                        if cnt == maxb:
                            return False
                        mark[b] = a
                        slot[b] = cnt
                        bcol[a, cnt] = b
                        cnt += 1
                    sl = slot[b]
                    if seen[sl] != i:  # the first block of aggregate b at vertex i
                        seen[sl] = i
                        touched[nt] = sl
                        nt += 1
                    kk = np.uint64(kind[k] if SHARED else k)  # (unsigned: no check)
                    if q == 3:  # (q is a closure constant: numba keeps one branch)
                        _block_rows_product_3(T, sl, bblocks, kk, vals, np.uint64(j))
                    elif q == 2:
                        _block_rows_product_2(T, sl, bblocks, kk, vals, np.uint64(j))
                    else:
                        _block_rows_product(T, sl, bblocks, kk, vals, np.uint64(j))
                for u in range(nt):
                    sl = touched[u]
                    if q == 3:
                        _rows_times_block_3(blocks, a, sl, vals, i, T)
                    else:
                        for k1 in range(r):
                            for m in range(r):
                                acc = 0.0
                                for s in range(q):
                                    acc += vals[i, s, k1] * T[sl, s, m]
                                blocks[a, sl, k1, m] += acc
                    for s in range(q):
                        for m in range(r):
                            T[sl, s, m] = 0.0
            for x in range(1, cnt):  # the few coupled aggregates in increasing order
                y = x
                while y > 0 and bcol[a, y - 1] > bcol[a, y]:
                    tmp = bcol[a, y - 1]
                    bcol[a, y - 1] = bcol[a, y]
                    bcol[a, y] = tmp
                    for k1 in range(r):
                        for m in range(r):
                            v = blocks[a, y - 1, k1, m]
                            blocks[a, y - 1, k1, m] = blocks[a, y, k1, m]
                            blocks[a, y, k1, m] = v
                    y -= 1
            nb[a] = cnt
        return True

    aggregate_galerkin_kernel.__qualname__ = (f"aggregate_galerkin_q{Q}_r{R}"
                                              f"{'_shared' if SHARED else ''}")
    return aggregate_galerkin_kernel


_GALERKIN: dict = {}


def _galerkin_kernel(Q, R, shared=False):
    key = (Q, R, bool(shared))
    if key not in _GALERKIN:
        _GALERKIN[key] = numba.njit(cache=True, nogil=True)(_make_aggregate_galerkin(*key))
    return _GALERKIN[key]


def aggregate_galerkin(rows, agg, vals, na):
    """The Galerkin blocks of ``P^T A P`` for an aggregation prolongation, compiled.

    Parameters
    ----------
    rows : (bptr, bind, blocks) or (bptr, bind, blocks, kind)
        A (nv q, nv q) in block rows (:func:`block_rows`; with ``kind``, block k
        is ``blocks[kind[k]]``: :func:`band_stiffness_shared`), unknown ``i*q + s``,
        with neighbours at most one aggregate apart on each axis (stencil
        offsets of one cell: at most 3^d aggregates meet).
    agg : (nv,) int array
        Aggregate of each vertex.
    vals : (nv, q, r) float array
        P's rows at each vertex over its aggregate's r columns (zero where dropped).
    na : int
        Number of aggregates.

    Returns
    -------
    (arow, bcol, blocks) or None
        Aggregate a = ``arow[k]`` couples to ``bcol[k]`` by the r x r block
        ``blocks[k] = P_a^T A P_b`` (k in increasing a, then increasing b); None
        where more aggregates meet than that.
    """
    bptr, bind, bblocks = rows[:3]
    kind = rows[3] if len(rows) > 3 else None
    agg = np.ascontiguousarray(agg, dtype=np.int64)
    members = np.argsort(agg, kind="stable")
    mem_ptr = np.zeros(na + 1, dtype=np.int64)
    np.cumsum(np.bincount(agg, minlength=na), out=mem_ptr[1:])
    nv, q, r = vals.shape
    maxb = 3 ** (2 if q == 1 else 3)  # a 2D band has q = 1, a 3D one q = 2 (or 3: full fields)
    bcol = np.full((na, maxb), -1, dtype=np.int64)
    nb = np.zeros(na, dtype=np.int64)
    blocks = np.zeros((na, maxb, r, r))
    kernel = _galerkin_kernel(int(q), int(r), kind is not None)
    if not kernel(bptr, bind, bblocks, _NO_KIND if kind is None else kind, agg, mem_ptr,
                  members, np.ascontiguousarray(vals), bcol, nb, blocks):
        return None
    valid = np.arange(maxb)[None, :] < nb[:, None]  # sorted by b within each a already
    arow = np.broadcast_to(np.arange(na)[:, None], valid.shape)[valid]
    return arow, bcol[valid], blocks[valid]


# ------------------------------------------------------------ numpy references
def band_stencil_reference(mask, verts, local, shape, O, offsets, flat, C):
    """:func:`band_stencil` in numpy: one vectorised pass per simplex slot and offset."""
    shape = np.asarray(shape, dtype=np.int64)
    S, n1, d = O.shape
    multi = np.stack(np.unravel_index(verts, tuple(shape)), axis=1)  # (nv, d)
    cshape = shape - 1
    inc = np.zeros((len(verts), S * n1), dtype=bool)
    for p in range(S):
        for a in range(n1):
            c = multi - O[p, a]
            ok = np.all((c >= 0) & (c < cshape), axis=1)
            cell = np.ravel_multi_index(tuple(np.clip(c, 0, cshape - 1).T), tuple(cshape))
            inc[:, p * n1 + a] = ok & mask[cell, p]
    tgt = multi[:, None, :] + offsets[None, :, :]
    inside = np.all((tgt >= 0) & (tgt < shape), axis=2)
    nbr = np.where(inside, local[np.where(inside, verts[:, None] + flat, 0)], -1)
    present = ((inc.astype(float) @ C) > 0.5) & (nbr >= 0)
    return inc, nbr.astype(np.int32), present


def band_reduced_csr_reference(inc, Wo, Wb, nbr, present, Z, w):
    """:func:`band_reduced_csr` in numpy: the stencil blocks stored, then eq. 12 by einsum."""
    nv, d, q = Z.shape
    n_off = nbr.shape[1]
    ns, n1 = Wo.shape
    W = np.zeros((ns, n_off, d, d))  # W[s, o]: the local blocks slot s adds at offset o
    for b in range(n1):
        np.add.at(W, (np.arange(ns), Wo[:, b]), Wb[:, b])
    blocks = (inc.astype(float) @ W.reshape(ns, -1)).reshape(nv, n_off, d, d)
    j = np.maximum(nbr, 0)
    R = np.einsum("nka,nokl,nolb->noab", Z, blocks, Z[j])  # Z_i^T K_ij Z_j
    Kw = np.where(present[:, :, None], np.einsum("nokl,nol->nok", blocks, w[j]), 0.0).sum(1)
    rhs = -np.einsum("nka,nk->na", Z, Kw).ravel()
    # CSR rows (i, s): the present offsets o in order, each with t = 0..q-1
    mask = np.broadcast_to(present[:, None, :, None], (nv, q, n_off, q))
    data = R.transpose(0, 2, 1, 3)[mask]
    indices = np.broadcast_to((nbr[:, None, :, None] * q + np.arange(q)), mask.shape)[mask]
    indptr = np.zeros(nv * q + 1, dtype=np.int64)
    np.cumsum(np.repeat(present.sum(axis=1) * q, q), out=indptr[1:])
    return data, indices.astype(np.int32), indptr, rhs


def components_reference(nbr, present):
    """:func:`components` by scipy's connected components (numbered by smallest vertex)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nv = len(nbr)
    rows = np.repeat(np.arange(nv), nbr.shape[1])[present.ravel()]
    graph = coo_matrix((np.ones(len(rows)), (rows, nbr[present])), shape=(nv, nv))
    return connected_components(graph, directed=False)


def aggregate_gram_reference(agg, ZR, na):
    """:func:`aggregate_gram` by a membership matrix times the per-vertex Gram matrices."""
    import scipy.sparse as sp

    nv, _, r = ZR.shape
    member = sp.csr_matrix((np.ones(nv), agg, np.arange(nv + 1)), shape=(nv, na)).T
    return (member @ np.einsum("nsk,nsm->nkm", ZR, ZR).reshape(nv, r * r)).reshape(na, r, r)


def aggregate_values_reference(agg, ZR, C):
    """:func:`aggregate_values` as a batched matrix product."""
    return np.matmul(ZR, C[agg])


def frame_part_reference(frames, y):
    """:func:`frame_part` in numpy: translations are the frames, rotations ``y x t_a``."""
    f = np.asarray(frames, dtype=float).transpose(0, 2, 1)  # (n, q, d)
    y = np.asarray(y, dtype=float)
    if y.shape[1] == 2:
        rot = (-y[:, 1, None] * f[:, :, 0] + y[:, 0, None] * f[:, :, 1])[:, :, None]
    else:
        y0, y1, y2 = (y[:, k, None] for k in range(3))
        rot = np.stack([y1 * f[:, :, 2] - y2 * f[:, :, 1], y2 * f[:, :, 0] - y0 * f[:, :, 2],
                        y0 * f[:, :, 1] - y1 * f[:, :, 0]], axis=2)
    return np.concatenate([f, rot], axis=2)


def aggregate_keys_reference(vertices, shape, size):
    """:func:`aggregate_keys` by unravel, integer division and ravel."""
    shape = np.asarray(shape, dtype=np.int64)
    coarse_shape = shape // size + 1
    multi = np.stack(np.unravel_index(vertices, tuple(shape)), axis=1) // size
    key = np.ravel_multi_index(tuple(multi.T), tuple(coarse_shape))
    used = np.zeros(int(np.prod(coarse_shape)), dtype=bool)
    used[key] = True
    return key, used


def aggregate_centroids_reference(agg, x, na):
    """:func:`aggregate_centroids` by ``np.add.at`` and a count."""
    cent = np.zeros((na, x.shape[1]))
    np.add.at(cent, agg, x)
    return cent / np.bincount(agg, minlength=na)[:, None]


def block_diagonal_reference(A, q: int) -> np.ndarray:
    """:func:`block_diagonal` from the diagonals of A: entry (s, t) is ``diagonal(t - s)``."""
    n = A.shape[0] // q
    start = np.arange(n) * q
    out = np.empty((n, q, q))
    for s in range(q):
        for t in range(q):
            out[:, s, t] = A.diagonal(t - s)[start + min(s, t)]
    return out


def inverse_3x3_reference(M, xp=np):
    """:func:`inverse_3x3` by vectorised cofactors, in any array module ``xp`` (also the
    device's code: :func:`isotrack.core.solvers.twolevel.block_jacobi`)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    e, f, i = M[:, 1, 1], M[:, 1, 2], M[:, 2, 2]
    A00, A01, A02 = e * i - f * f, c * f - b * i, b * f - c * e
    A11, A12, A22 = a * i - c * c, b * c - a * f, a * e - b * b
    det = a * A00 + b * A01 + c * A02
    adj = xp.stack([A00, A01, A02, A01, A11, A12, A02, A12, A22], axis=1).reshape(-1, 3, 3)
    return adj / det[:, None, None]


def fd_gradient_reference(values, index, shape, strides, spacing, kinks: bool,
                          slope_k: float, ratio_k: float, order: int = 2) -> np.ndarray:
    """:func:`fd_gradient` in numpy: each axis's differences gathered across all vertices
    (any dtype; see :func:`isotrack.core.levelset.fd_gradient_at`)."""
    from ._util import kinked  # the kink test in numpy, levelset's in time too

    flat = np.asarray(values).reshape(-1)
    index = np.asarray(index)
    multi = np.unravel_index(index, tuple(int(n) for n in shape))
    if order == 4:  # the second order only at the vertices that lack the five-point
        inner = np.stack([(i >= 2) & (i <= int(n) - 3) for i, n in zip(multi, shape)],
                         axis=1)  # stencil along some axis
        out = np.empty((len(index), len(shape)))
        edge = np.flatnonzero(~inner.all(axis=1))
        if len(edge):
            out[edge] = fd_gradient_reference(values, index[edge], shape, strides, spacing,
                                              kinks, slope_k, ratio_k)
        for k in range(len(shape)):
            j = np.flatnonzero(inner[:, k])
            b = index[j]
            s, h = int(strides[k]), np.float64(spacing[k])
            out[j, k] = (flat[b - 2 * s] - 8 * flat[b - s] + 8 * flat[b + s]
                         - flat[b + 2 * s]) / (12 * h)
        return out
    out = np.empty((len(index), len(shape)))
    central = out if not kinks else np.empty_like(out)
    for k in range(len(shape)):  # d slices, each vectorised over all vertices
        i = multi[k]
        n, s, h = int(shape[k]), int(strides[k]), np.float64(spacing[k])
        ip = np.minimum(i + 1, n - 1)
        im = np.maximum(i - 1, 0)
        f0 = flat[index]
        fp, fm = flat[index + (ip - i) * s], flat[index + (im - i) * s]
        central[:, k] = out[:, k] = (fp - fm) / ((ip - im) * h)
        if not kinks or n < 5:
            continue
        j = np.flatnonzero((i >= 2) & (i <= n - 3))
        if len(j) == 0:
            continue
        b = index[j]
        f0, fp, fm = f0[j], fp[j], fm[j]
        fp2, fm2 = flat[b + 2 * s], flat[b - 2 * s]
        dc = np.abs(fp - 2 * f0 + fm)
        db = np.abs(f0 - 2 * fm + fm2)
        df = np.abs(fp2 - 2 * fp + f0)
        slope = np.maximum(np.abs(fp - f0), np.abs(f0 - fm))
        kink = kinked(dc, db, df, slope, slope_k, ratio_k)
        if not kink.any():
            continue
        back = (3 * f0 - 4 * fm + fm2) / (2 * h)
        fwd = (-3 * f0 + 4 * fp - fp2) / (2 * h)
        out[j, k] = np.where(kink, np.where(db <= df, back, fwd), out[j, k])
    if kinks:  # a stencil across a kink averages two sheets' slopes: it shortens the
        # gradient; where the one-sided one comes out shorter (next to a corner of the
        # surface, where every side is kinked) the centred one stays
        shorter = np.einsum("nd,nd->n", out, out) < np.einsum("nd,nd->n", central, central)
        out[shorter] = central[shorter]
    return out


def aggregate_galerkin_reference(rows, agg, vals, na):
    """:func:`aggregate_galerkin` by scipy's products with the full prolongation."""
    import scipy.sparse as sp

    bptr, bind, bblocks = rows[:3]
    if len(rows) > 3:  # shared blocks: block k is bblocks[kind[k]]
        bblocks = bblocks[rows[3]]
    q = bblocks.shape[1]
    A = sp.bsr_matrix((bblocks, bind, bptr), shape=((len(bptr) - 1) * q,) * 2).tocsr()
    nv, q, r = vals.shape
    rows = np.repeat(np.arange(nv * q), r)
    cols = (agg[:, None, None] * r + np.arange(r)[None, None, :]).repeat(q, 1).ravel()
    P = sp.csr_matrix((vals.ravel(), (rows, cols)), shape=(nv * q, na * r))
    dense = (P.T @ (A @ P)).toarray().reshape(na, r, na, r)
    # the aggregates coupled by A's vertex graph: its blocks
    graph = sp.csr_matrix((np.ones(len(bind)), bind, bptr), shape=(nv, nv))
    member = sp.csr_matrix((np.ones(nv), (agg, np.arange(nv))), shape=(na, nv))
    coupled = (member @ graph @ member.T).tocoo()
    order = np.lexsort((coupled.col, coupled.row))
    arow, bcol = coupled.row[order].astype(np.int64), coupled.col[order].astype(np.int64)
    return arow, bcol, dense[arow, :, bcol, :]


# ----------------------------------------------------------- fast marching
# The distance of band.py's narrow band (paper 3.10): the fast marching method
# (Sethian 1996) with second-order upwind updates, the march scikit-fmm runs
# (``skfmm.distance(phi, dx, narrow=...)``) step for step, so that the floats are
# its own, but compiled without the GIL: scikit-fmm holds it through the whole
# march, which left the other frames' threads waiting (24 ms a frame at 75^3).
# The march is also twice as fast as scikit-fmm's (a 75^3 box, 4 cells wide: 27
# against 54 ms). The update and the heap's moves are inlined into the march (numba's
# inline="always"): a 75^3 frame's march 19.7-21.0 -> 17.5-18.2 ms (min of five, six
# frames), of which the start, a pass over the box, takes 4 ms. Each update is given its
# vertex's multi-index, stepped from the vertex it came from, where it divided the flat
# index (d divisions and d moduli an update, 2d updates a known vertex): a 75^3 frame's
# box 19.6-21.6 -> 14.6-15.6 ms, 200^2 3.1-3.3 -> 2.2-2.3 ms, 256^3 626-750 -> 496-586 ms
# (the min of 15 calls, the two alternated five times), the same floats. The heap's
# positions and the update's neighbours are unsigned (numba checks every signed index
# for a negative one, and a signed ``// 2`` rounds down): 75^3 14.5 -> 12.8 ms, 200^2
# 2.15 -> 1.99 ms, 256^3 476-510 -> 417-461 ms (mins of four rounds). Each loop writes the
# step to a neighbour out (``c = coord[dim] + step`` checked, then the flat index): a
# helper returning -1 off the array made such a pass ten times slower (32 against 2.9 ms
# at 75^3, numba 0.68), as numba could then not tell the index from a negative one.
_FAR, _TRIAL, _KNOWN = 0, 1, 2
# The march's arrays keep their length through the march: numba takes and drops a
# reference to an array that a loop may assign again (a heap that doubled in place, the
# known and tied vertices appended to) at every pass, which cost half of it. The start
# counts its known vertices and the march pushes into a heap of a fixed length, starting
# again with one four times as long should the front outgrow it: a 75^3 frame's box
# 13.7-13.9 -> 6.9-7.1 ms, 200^2 2.1-2.2 -> 0.85-0.92 ms, 256^3 446-492 -> 286-316 ms
# (min of 15 calls, the two alternated twice), the same floats.
#: The heap's first length: this many times the known vertices at the start (the front
#: held 1-4 times as many on 75^3, 200^2 and 256^3 frames' boxes: none started again),
#: at least _HEAP_START.
_HEAP_FRONT = 4
_HEAP_START = 4096


def _fmm_root(a, b, c, positive):
    """The upwind root of ``a u^2 + b u + c - 1 = 0`` (NaN: no real root)."""
    c -= 1.0
    det = b * b - 4.0 * a * c
    if det < 0.0:
        return np.nan
    if positive:
        return (-b + np.sqrt(det)) / 2.0 / a
    return (-b - np.sqrt(det)) / 2.0 / a


_fmm_root_jit = numba.njit(cache=True, nogil=True, inline="always")(_fmm_root)


def _fmm_update_py(i, phi, dist, flag, shape, shift, idx2, coord, nearest):
    """Vertex ``i``'s distance from its known neighbours: the second-order upwind update
    (a second known vertex beyond the first, no farther from the surface: one-sided second
    differences along that axis), else first order, else the first-order quadratic's
    minimum. The floats of scikit-fmm's ``updatePointOrderTwo``, its choices included (the
    second vertex of an earlier direction stays where a later one is nearer but has none).
    ``coord``: i's multi-index, which the caller has (the march steps it from the vertex
    it came from: no division); ``nearest``: scratch for the nearest known neighbour's
    distance along each axis (the first-order update's data)."""
    a = b = c = 0.0
    for dim in range(len(shape)):
        v1 = np.inf
        v2 = np.inf
        for s in range(2):
            step = 2 * s - 1
            cc = coord[dim] + step
            if cc < 0 or cc >= shape[dim]:
                continue
            n = np.uint64(i + step * shift[dim])  # (unsigned: reads without a check)
            if flag[n] == _KNOWN and abs(dist[n]) < abs(v1):
                v1 = dist[n]
                cc += step
                if cc >= 0 and cc < shape[dim]:
                    n2 = np.uint64(i + 2 * step * shift[dim])
                    if flag[n2] == _KNOWN and ((dist[n2] <= v1 and v1 >= 0.0)
                                               or (dist[n2] >= v1 and v1 <= 0.0)):
                        v2 = dist[n2]
        nearest[dim] = v1
        if v2 < np.inf:
            tp = (1.0 / 3.0) * (4.0 * v1 - v2)
            a += idx2[dim] * 2.25
            b -= idx2[dim] * 2.0 * 2.25 * tp
            c += idx2[dim] * 2.25 * (tp * tp)
        elif v1 < np.inf:
            a += idx2[dim]
            b -= idx2[dim] * 2.0 * v1
            c += idx2[dim] * (v1 * v1)
    positive = phi[i] > 2.220446049250313e-16
    u = _fmm_root_jit(a, b, c, positive)
    if not np.isnan(u):
        return u
    a = b = c = 0.0  # first order, from the same nearest neighbours
    for dim in range(len(shape)):
        v1 = nearest[dim]
        if v1 < np.inf:
            a += idx2[dim]
            b -= idx2[dim] * 2.0 * v1
            c += idx2[dim] * (v1 * v1)
    u = _fmm_root_jit(a, b, c, positive)
    return -b / (2.0 * a) if np.isnan(u) else u


_fmm_update = numba.njit(cache=True, nogil=True, inline="always")(_fmm_update_py)


def _heap_up(key, node, where, k):
    """Move heap entry ``k`` towards the root while its key is smaller than its parent's.
    (The heap's arithmetic is unsigned, as in :func:`_heap_down`.)"""
    one = np.uint64(1)
    u = np.uint64(k)
    while u > 0:
        p = (u - one) >> one
        if key[p] <= key[u]:
            break
        key[p], key[u] = key[u], key[p]
        node[p], node[u] = node[u], node[p]
        where[np.uint64(node[p])] = p
        where[np.uint64(node[u])] = u
        u = p


def _heap_down(key, node, where, k, size):
    """Move heap entry ``k`` away from the root while a child's key is smaller.

    Its positions are unsigned (``np.uint64``): a signed one makes numba add the
    length to it before every read should it be negative, and ``// 2`` round towards
    minus infinity; an unsigned shift and reads without that check are the same moves."""
    one, two = np.uint64(1), np.uint64(2)
    u, n = np.uint64(k), np.uint64(size)
    while True:
        m = u
        ch = two * u + one
        if ch < n and key[ch] < key[m]:
            m = ch
        ch += one
        if ch < n and key[ch] < key[m]:
            m = ch
        if m == u:
            break
        key[m], key[u] = key[u], key[m]
        node[m], node[u] = node[u], node[m]
        where[np.uint64(node[m])] = m
        where[np.uint64(node[u])] = u
        u = m


_heap_up_jit = numba.njit(cache=True, nogil=True, inline="always")(_heap_up)
_heap_down_jit = numba.njit(cache=True, nogil=True, inline="always")(_heap_down)


def _heap_set(key, node, where, k, value, size):
    """Entry ``k``'s key becomes ``value``; the heap is mended."""
    old = key[k]
    key[k] = value
    if value > old:
        _heap_down_jit(key, node, where, k, size)
    else:
        _heap_up_jit(key, node, where, k)


_heap_set_jit = numba.njit(cache=True, nogil=True, inline="always")(_heap_set)


def _heap_pop(key, node, where, size):
    """Remove the root (the smallest key) from a heap of ``size`` entries."""
    size -= 1
    key[0], node[0] = key[size], node[size]
    where[node[0]] = 0
    _heap_down_jit(key, node, where, 0, size)


_heap_pop_jit = numba.njit(cache=True, nogil=True, inline="always")(_heap_pop)


def _heap_push(key, node, where, size, j, value):
    """Vertex ``j`` into a heap of ``size`` entries with key ``value`` (the caller has
    checked that the arrays have room)."""
    key[size], node[size], where[j] = value, j, size
    _heap_up_jit(key, node, where, size)


_heap_push_jit = numba.njit(cache=True, nogil=True, inline="always")(_heap_push)


def _fmm_start(phi, shape, shift, dx, flag, dist):
    """The march's known vertices at the start, marked in ``flag`` and ``dist``; their
    count. The zeros (distance 0) and every vertex with a sign change to a neighbour, at
    the distance that the linear interpolations along the axes give (scikit-fmm's).

    Row by row along the last axis: a row whose neighbours on the other axes all lie in
    the box first tests its inner vertices for a zero or a sign change with the border
    test's own products and no branch (most vertices have neither); only those that pass,
    the row's two ends and the rows on the box's faces take the border test. The same
    vertices and floats as the border test at every vertex."""
    n, D = phi.shape[0], shape.shape[0]
    nk = 0
    if n == 0:
        return nk
    last = shape[D - 1]
    coord = np.zeros(D, dtype=np.int64)  # the row's multi-index; its last entry per vertex
    cand = np.empty(last, dtype=np.bool_)
    s0 = shift[0] if D == 3 else 0
    s1 = shift[D - 2] if D >= 2 else 0
    row_test = last >= 3 and (D == 2 or D == 3)  # rows long enough, a 2D or 3D box
    for row in range(n // last):
        if row:  # the next row's multi-index, an odometer over the axes before the last
            k = D - 2
            coord[k] += 1
            while coord[k] == shape[k] and k > 0:
                coord[k] = 0
                k -= 1
                coord[k] += 1
        base = row * last
        inner = row_test
        for k in range(D - 1):
            if coord[k] == 0 or coord[k] == shape[k] - 1:
                inner = False
        if inner:
            for c in range(1, last - 1):
                i = base + c
                p = phi[i]
                hit = ((p == 0.0) | (p * phi[i - 1] < 0.0) | (p * phi[i + 1] < 0.0)
                       | (p * phi[i - s1] < 0.0) | (p * phi[i + s1] < 0.0))
                if D == 3:
                    hit = hit | (p * phi[i - s0] < 0.0) | (p * phi[i + s0] < 0.0)
                cand[c] = hit
            cand[0] = True
            cand[last - 1] = True
        else:
            cand[:] = True
        for c in range(last):
            if not cand[c]:
                continue
            coord[D - 1] = c
            i = base + c
            if phi[i] == 0.0:
                flag[i] = _KNOWN
                dist[i] = 0.0
                nk += 1
                continue
            dsum = 0.0
            borders = False
            for dim in range(D):
                ld = 0.0
                for s in range(2):
                    step = 2 * s - 1
                    k = coord[dim] + step
                    if k < 0 or k >= shape[dim]:
                        continue
                    j = i + step * shift[dim]
                    if phi[i] * phi[j] < 0.0:
                        borders = True
                        d = dx[dim] * phi[i] / (phi[i] - phi[j])
                        if ld == 0.0 or ld > d:
                            ld = d
                if ld > 0.0:
                    dsum += 1.0 / ld / ld
            if borders:
                dist[i] = -np.sqrt(1.0 / dsum) if phi[i] < 0.0 else np.sqrt(1.0 / dsum)
                flag[i] = _KNOWN
                nk += 1
    return nk


_fmm_start_jit = numba.njit(cache=True, nogil=True)(_fmm_start)


def _fmm_march(phi, shape, shift, idx2, narrow, dist, flag, where, known, key, node, ready):
    """The march from the known vertices ``known`` (ascending) up to ``narrow``, its heap
    in ``key`` and ``node`` and the ties of one distance in ``ready``, all of one length:
    False (given up) where the front would not fit it.

    No array of this loop is assigned again (the comment above ``_HEAP_FRONT`` says why)."""
    D = shape.shape[0]
    cap = key.shape[0]
    nearest = np.empty(D)
    # the trial vertices (a known neighbour) in a binary heap of |distance|; a trial
    # vertex's first distance is from the known set above whichever neighbour finds it
    size = 0
    nc = np.zeros(D, dtype=np.int64)
    for r in range(known.shape[0]):
        _unravel(known[r], shape, nc)
        for dim in range(D):
            for s in range(2):
                step = 2 * s - 1
                c = nc[dim] + step
                if c < 0 or c >= shape[dim]:
                    continue
                j = known[r] + step * shift[dim]
                if flag[j] == _FAR:
                    if size == cap:
                        return False
                    flag[j] = _TRIAL
                    nc[dim] = c  # j's multi-index, for its update
                    d = _fmm_update(j, phi, dist, flag, shape, shift, idx2, nc, nearest)
                    nc[dim] = c - step
                    dist[j] = d
                    _heap_push_jit(key, node, where, size, j, abs(d))
                    size += 1
    while size > 0:
        value, i = key[0], node[0]
        _heap_pop_jit(key, node, where, size)
        size -= 1
        if narrow != 0.0 and value > narrow:
            break
        flag[i] = _KNOWN
        ready[0] = i  # the vertices of one distance, known together (no more than the heap)
        nr = 1
        while size > 0 and key[0] == value:  # ties: known at once, then their neighbours
            j = node[0]
            _heap_pop_jit(key, node, where, size)
            size -= 1
            flag[j] = _KNOWN
            ready[nr] = j
            nr += 1
        for r in range(nr):
            i = ready[r]
            _unravel(i, shape, nc)
            for dim in range(D):
                for s in range(2):
                    step = 2 * s - 1
                    c = nc[dim] + step
                    if c < 0 or c >= shape[dim]:
                        continue
                    j = i + step * shift[dim]
                    if flag[j] != _KNOWN:
                        nc[dim] = c
                        d = _fmm_update(j, phi, dist, flag, shape, shift, idx2, nc, nearest)
                        nc[dim] = c - step
                        if d != 0.0:
                            dist[j] = d
                            if flag[j] == _TRIAL:
                                _heap_set_jit(key, node, where, where[j], abs(d), size)
                            else:
                                if size == cap:
                                    return False
                                flag[j] = _TRIAL
                                _heap_push_jit(key, node, where, size, j, abs(d))
                                size += 1
                    else:  # the vertex two steps on, past a known one: its second order
                        c += step
                        j2 = j + step * shift[dim]
                        if c >= 0 and c < shape[dim] and flag[j2] == _TRIAL:
                            nc[dim] = c
                            d = _fmm_update(j2, phi, dist, flag, shape, shift, idx2, nc,
                                            nearest)
                            nc[dim] = c - 2 * step
                            if d != 0.0:
                                dist[j2] = d
                                _heap_set_jit(key, node, where, where[j2], abs(d), size)
    return True


_fmm_march_jit = numba.njit(cache=True, nogil=True)(_fmm_march)


def _narrow_distance_py(phi, shape, dx, narrow, dist, where, capacity, front):
    """Unsigned distance from the zero set of ``phi`` (flat, C order) into ``dist``: the
    fast marching method up to ``narrow`` (0: everywhere); ``inf`` beyond. ``where``
    (as long as phi, int32 where that indexes it): scratch, a trial vertex's place in
    the heap. The heap's first length: ``front`` times the known vertices at the start,
    at least ``capacity``; where the front outgrows it, the march starts again with four
    times the length (the same floats: it is the same march)."""
    n, D = phi.shape[0], shape.shape[0]
    shift = np.ones(D, dtype=np.int64)
    for k in range(D - 2, -1, -1):
        shift[k] = shift[k + 1] * shape[k + 1]
    idx2 = 1.0 / dx / dx
    flag = np.zeros(n, dtype=np.int8)
    nk = _fmm_start_jit(phi, shape, shift, dx, flag, dist)
    known = np.empty(nk, dtype=np.int64)  # ascending, as the march pushes their neighbours
    r = 0
    for i in range(n):
        if flag[i] == _KNOWN:
            known[r] = i
            r += 1
    cap = max(min(n, max(capacity, front * nk)), 1)
    while True:
        key = np.empty(cap)
        node = np.empty(cap, dtype=where.dtype)
        ready = np.empty(cap, dtype=np.int64)
        if _fmm_march_jit(phi, shape, shift, idx2, narrow, dist, flag, where, known, key,
                          node, ready):
            break
        cap = min(n, 4 * cap)  # again from the known vertices of the start, whose
        flag[:] = _FAR  # distances are as they were (the march writes no known vertex's)
        for r in range(nk):
            flag[known[r]] = _KNOWN
    for i in range(n):
        dist[i] = abs(dist[i]) if flag[i] == _KNOWN else np.inf


_narrow_distance_jit = numba.njit(cache=True, nogil=True)(_narrow_distance_py)


def narrow_distance(phi, dx, narrow: float = 0.0):
    """Unsigned distance from the zero set of ``phi`` (an array of any dimension, grid
    spacings ``dx``) by fast marching, ``inf`` beyond ``narrow`` (0: no limit).

    The floats of ``abs(skfmm.distance(phi, dx, narrow=narrow))`` with its masked
    entries as ``inf`` (:func:`narrow_distance_reference`), compiled without the GIL.
    """
    phi = np.asarray(phi, dtype=float)
    dx = np.broadcast_to(np.asarray(dx, dtype=float), (phi.ndim,))
    out = np.empty(phi.size)
    where = np.empty(phi.size, dtype=np.int32 if phi.size < 2**31 else np.int64)
    _narrow_distance_jit(np.ascontiguousarray(phi).reshape(-1),
                         np.asarray(phi.shape, dtype=np.int64),
                         np.ascontiguousarray(dx), float(narrow), out, where, _HEAP_START,
                         _HEAP_FRONT)
    return out.reshape(phi.shape)


def narrow_distance_reference(phi, dx, narrow: float = 0.0):
    """:func:`narrow_distance` by scikit-fmm."""
    import skfmm

    d = skfmm.distance(np.asarray(phi, dtype=float), dx=dx, narrow=narrow)
    return np.abs(np.ma.filled(d, np.inf))


def _make_line_roots(D: int):
    """The kernel below for d = D (a closure constant, so that numba unrolls the loops over
    axes and corners: 2.4 times faster at 64^3 than with run-time sizes, 11.7 against 27.5
    ms for the 9.5k lines of a band)."""
    NC = 1 << D

    def line_roots_d(values, p, n, lower, spacing, cshape, strides, steps, s_out, step_out):
        """Newton's method for the root of a frame's multilinear interpolant along each
        line ``p_i + s n_i`` (levelset.py, the surface's own normal speeds): per line, at
        most ``steps`` steps of at most four cells, a unit slope where the slope along the
        line is under 0.25; it stops once a step is under 1e-9 cells."""
        m = p.shape[0]
        h = 0.0
        for a in range(D):
            h = max(h, spacing[a])
        lim, tol = 4.0 * h, 1e-9 * h
        f = np.empty(D)
        for i in range(m):
            s, dx = 0.0, np.inf
            for _ in range(steps):
                base = 0
                for a in range(D):
                    u = (p[i, a] + s * n[i, a] - lower[a]) / spacing[a]
                    c = min(max(np.floor(u), 0.0), cshape[a] - 1.0)
                    f[a] = min(max(u - c, 0.0), 1.0)
                    base += int(c) * strides[a]
                value, slope = 0.0, 0.0
                for c in range(NC):
                    idx, w = base, 1.0
                    for a in range(D):
                        if (c >> (D - 1 - a)) & 1:
                            idx += strides[a]
                            w *= f[a]
                        else:
                            w *= 1.0 - f[a]
                    v = float(values[idx])
                    value += w * v
                    for a in range(D):  # the weight's derivative along axis a
                        dw = 1.0 / spacing[a] if (c >> (D - 1 - a)) & 1 else -1.0 / spacing[a]
                        for b in range(D):
                            if b != a:
                                dw *= f[b] if (c >> (D - 1 - b)) & 1 else 1.0 - f[b]
                        slope += n[i, a] * dw * v
                dx = -value / (slope if slope > 0.25 else 1.0)
                dx = min(max(dx, -lim), lim)
                s += dx
                if abs(dx) <= tol:
                    break
            s_out[i] = s
            step_out[i] = dx

    return line_roots_d


_LINE_ROOTS = {}


def _line_roots_kernel(d: int):
    if d not in _LINE_ROOTS:
        _LINE_ROOTS[d] = numba.njit(cache=True, nogil=True)(_make_line_roots(d))
    return _LINE_ROOTS[d]


def line_roots(values, p, n, lower, spacing, cell_shape, strides, steps: int):
    """``(s, step)``: the root nearest 0 of the multilinear interpolant of a frame's
    ``values`` (flat, any float type; a memory map is read at the cells visited only)
    along the lines ``p + s n`` (``(m, d)`` each) on a grid of origin ``lower``,
    ``spacing``, ``cell_shape`` cells and flat ``strides``, by at most ``steps`` Newton
    steps of at most four cells; ``step`` is each line's last step (the caller's test
    that it settled). :func:`line_roots_reference` in numpy."""
    p = np.ascontiguousarray(p, dtype=float)
    s, step = np.empty(len(p)), np.empty(len(p))
    values = np.asarray(values).reshape(-1)
    if len(p):
        kernel = _line_roots_kernel(p.shape[1])
        kernel(values, p, np.ascontiguousarray(n, dtype=float), np.asarray(lower, dtype=float),
               np.asarray(spacing, dtype=float), np.asarray(cell_shape, dtype=np.int64),
               np.asarray(strides, dtype=np.int64), int(steps), s, step)
    return s, step


def line_roots_reference(values, p, n, lower, spacing, cell_shape, strides, steps: int):
    """:func:`line_roots` in numpy: every step on the lines still moving, the interpolant
    and its slope along the line axis by axis over each cell's corners."""
    from types import SimpleNamespace

    from .grid import multilinear_cells

    values = np.asarray(values).reshape(-1)
    p, n = np.asarray(p, dtype=float), np.asarray(n, dtype=float)
    d = p.shape[1]
    grid = SimpleNamespace(lower=np.asarray(lower, dtype=float),
                           spacing=np.asarray(spacing, dtype=float),
                           cell_shape=tuple(cell_shape), strides=np.asarray(strides), dim=d)
    h = float(grid.spacing.max())

    def lerp(c, f, axes):  # c (m, 2, ..., 2) over ``axes``, the first one first
        for a in axes:
            c = c[:, 0] + f[:, a].reshape((-1,) + (1,) * (c.ndim - 2)) * (c[:, 1] - c[:, 0])
        return c

    s, step = np.zeros(len(p)), np.full(len(p), np.inf)
    moving = np.arange(len(p))
    for _ in range(steps):
        idx, f, _ = multilinear_cells(grid, p[moving] + s[moving, None] * n[moving])
        v = values[idx.reshape(-1)].astype(float).reshape((len(idx),) + (2,) * d)
        F = lerp(v, f, range(d))
        slope = np.zeros(len(idx))
        for a in range(d):
            diff = np.take(v, 1, axis=a + 1) - np.take(v, 0, axis=a + 1)
            slope += n[moving, a] / grid.spacing[a] * lerp(diff, f, [b for b in range(d)
                                                                   if b != a])
        # a distance's slope along its normal is 1: far less, the line runs along the
        # surface (or across a kink), and a unit slope keeps the step bounded
        dx = np.clip(-F / np.where(slope > 0.25, slope, 1.0), -4 * h, 4 * h)
        s[moving] += dx
        step[moving] = dx
        moving = moving[np.abs(dx) > 1e-9 * h]
        if not len(moving):
            break
    return s, step


# ------------------------------------------------------- farthest points
def _farthest_points_py(x, first, out):
    """Farthest-point sampling (seeding.py): ``out[0] = first``, then each next point the
    candidate farthest from those chosen (the first such, as ``np.argmax``). Distances
    are ``np.linalg.norm(x - x[k], axis=1)``'s floats: the squares summed axis by axis
    from the first, then the root; the nearest so far kept as ``np.minimum`` does."""
    m, d = x.shape
    dist = np.full(m, np.inf)
    k = first
    for c in range(out.shape[0]):
        if c:  # the farthest from those chosen so far
            k = 0
            for i in range(1, m):
                if dist[i] > dist[k]:
                    k = i
        out[c] = k
        for i in range(m):  # the nearest chosen point's distance, k's now among them
            v = x[i, 0] - x[k, 0]
            acc = v * v
            for a in range(1, d):
                v = x[i, a] - x[k, a]
                acc += v * v
            r = np.sqrt(acc)
            if r < dist[i]:
                dist[i] = r


_farthest_points_jit = numba.njit(cache=True, nogil=True)(_farthest_points_py)


def farthest_points(x, n: int, first: int):
    """Indices of ``min(n, len(x))`` points of ``x`` (m, d) by farthest-point sampling from
    ``first``: each next one the farthest from those chosen. One compiled pass over the
    candidates per point (:func:`farthest_points_reference`'s numpy passes took 1.5 s for
    500 of the 64k candidates of a 256^3 ellipsoid); the same indices."""
    x = np.ascontiguousarray(x, dtype=float)
    out = np.empty(min(int(n), len(x)), dtype=np.int64)
    if len(out):
        _farthest_points_jit(x, int(first), out)
    return out


def farthest_points_reference(x, n: int, first: int):
    """:func:`farthest_points` by numpy: a vectorised pass over the candidates per point."""
    x = np.asarray(x, dtype=float)
    chosen = [int(first)]
    dist = np.linalg.norm(x - x[chosen[0]], axis=1)
    for _ in range(min(int(n), len(x)) - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(x - x[k], axis=1))
    return np.asarray(chosen[:min(int(n), len(x))], dtype=np.int64)


# ------------------------------------------------------ point values on a band
def _band_point_values_py(cells, types, bary, inside, cshape, vstrides, offsets, grads, keys,
                          vertices, values, in_band, V, J):
    """See :func:`band_point_values` (``J`` of length 0: no Jacobians)."""
    n = cells.shape[0]
    d = values.shape[1]
    S = offsets.shape[0]
    n1 = d + 1
    nk, nv = keys.shape[0], vertices.shape[0]
    jac = J.shape[0] > 0
    cm = np.empty(d, dtype=np.int64)
    loc = np.empty(n1, dtype=np.int64)
    for k in range(n):
        ok = False
        if inside[k] and nk > 0:
            key = cells[k] * S + types[k]
            pos = np.searchsorted(keys, key)
            ok = pos < nk and keys[pos] == key
        in_band[k] = ok
        if not ok:
            for i in range(d):
                V[k, i] = np.nan
                if jac:
                    for m in range(d):
                        J[k, i, m] = np.nan
            continue
        _unravel(cells[k], cshape, cm)  # the cell's multi-index
        t = types[k]
        for a in range(n1):
            flat = 0
            for ax in range(d):
                flat += (cm[ax] + offsets[t, a, ax]) * vstrides[ax]
            loc[a] = min(np.searchsorted(vertices, flat), nv - 1)
        for i in range(d):  # sum_a bary_a v_a, in the vertices' order (einsum's)
            acc = bary[k, 0] * values[loc[0], i]
            for a in range(1, n1):
                acc += bary[k, a] * values[loc[a], i]
            V[k, i] = acc
        if jac:  # DV = sum_a v_a g_a^T, the simplex's constant Jacobian
            for i in range(d):
                for m in range(d):
                    acc = values[loc[0], i] * grads[t, 0, m]
                    for a in range(1, n1):
                        acc += values[loc[a], i] * grads[t, a, m]
                    J[k, i, m] = acc


_band_point_values_jit = numba.njit(cache=True, nogil=True)(_band_point_values_py)


def band_point_values(cells, types, bary, inside, grid, keys, vertices, values, jacobian=True):
    """A band's piecewise-linear field at located points, compiled: one pass a point.

    Parameters
    ----------
    cells, types, bary, inside : the points' :meth:`isotrack.core.grid.Grid.locate`
    grid : Grid
    keys : (m,) int, increasing
        The band's simplices as ``cell * S + type``.
    vertices : (nv,) int, increasing
        The band's vertices (flat grid indices).
    values : (nv, d) float
        The field at them.
    jacobian : bool
        Also the Jacobians.

    Returns
    -------
    in_band (n,) bool, V (n, d), J (n, d, d) or None: NaN off the band (outside the grid,
    or on a simplex that is not the band's). Each value is summed over the simplex's
    vertices in their order, as ``einsum`` does: the same floats as
    :func:`band_point_values_reference`.
    """
    n, d = len(cells), grid.dim
    in_band = np.empty(n, dtype=bool)
    V = np.empty((n, d))
    J = np.empty((n, d, d) if jacobian else (0, d, d))
    if n:
        _band_point_values_jit(np.ascontiguousarray(cells, dtype=np.int64),
                               np.ascontiguousarray(types, dtype=np.int64),
                               np.ascontiguousarray(bary, dtype=float),
                               np.ascontiguousarray(inside, dtype=bool),
                               np.asarray(grid.cell_shape, dtype=np.int64),
                               np.asarray(grid.strides, dtype=np.int64),
                               np.ascontiguousarray(grid.simplex_offsets, dtype=np.int64),
                               np.ascontiguousarray(grid.simplex_gradients, dtype=float),
                               np.ascontiguousarray(keys), np.ascontiguousarray(vertices),
                               np.ascontiguousarray(values, dtype=float), in_band, V, J)
    return in_band, V, (J if jacobian else None)


def band_point_values_reference(cells, types, bary, inside, grid, keys, vertices, values,
                                jacobian=True):
    """:func:`band_point_values` by numpy: searches and ``einsum`` over every point."""
    cells, types = np.asarray(cells, dtype=np.int64), np.asarray(types, dtype=np.int64)
    n, d = len(cells), grid.dim
    S = grid.simplex_offsets.shape[0]
    key = cells * S + types
    pos = np.minimum(np.searchsorted(keys, key), max(len(keys) - 1, 0))
    in_band = np.asarray(inside, dtype=bool) & (len(keys) > 0)
    if len(keys):
        in_band &= np.asarray(keys)[pos] == key
    flat = grid.simplex_vertices(cells[in_band], types[in_band])
    loc = np.minimum(np.searchsorted(vertices, flat), len(vertices) - 1)
    vb = np.asarray(values, dtype=float)[loc]  # (k, d+1, d)
    V = np.full((n, d), np.nan)
    V[in_band] = np.einsum("ka,kad->kd", np.asarray(bary)[in_band], vb)
    J = None
    if jacobian:
        J = np.full((n, d, d), np.nan)
        J[in_band] = np.einsum("kai,kal->kil", vb, grid.simplex_gradients[types[in_band]])
    return in_band, V, J


#: Every kernel beside its numpy reference: ``name -> (compiled, reference)``.
KERNELS = {
    "band_stencil": (band_stencil, band_stencil_reference),
    "band_reduced_csr": (band_reduced_csr, band_reduced_csr_reference),
    "band_reduced_bsr": (band_reduced_bsr, band_reduced_bsr_reference),
    "band_stiffness_bsr": (band_stiffness_bsr, band_stiffness_bsr_reference),
    "band_stiffness_shared": (band_stiffness_shared, band_stiffness_shared_reference),
    "components": (components, components_reference),
    "aggregate_gram": (aggregate_gram, aggregate_gram_reference),
    "aggregate_values": (aggregate_values, aggregate_values_reference),
    "frame_part": (frame_part, frame_part_reference),
    "aggregate_keys": (aggregate_keys, aggregate_keys_reference),
    "aggregate_centroids": (aggregate_centroids, aggregate_centroids_reference),
    "block_diagonal": (block_diagonal, block_diagonal_reference),
    "penalised_diagonal": (penalised_diagonal, penalised_diagonal_reference),
    "neighbour_sums": (neighbour_sums, neighbour_sums_reference),
    "simplex_vertex_set": (simplex_vertex_set, simplex_vertex_set_reference),
    "block_rows": (block_rows, block_rows_reference),
    "block_matvec": (block_matvec, block_matvec_reference),
    "block_gauss_seidel": (block_gauss_seidel, block_gauss_seidel_reference),
    "aggregate_galerkin": (aggregate_galerkin, aggregate_galerkin_reference),
    "project_block_rows": (project_block_rows, project_block_rows_reference),
    "aggregate_restrict": (aggregate_restrict, aggregate_restrict_reference),
    "aggregate_prolong": (aggregate_prolong, aggregate_prolong_reference),
    "narrow_distance": (narrow_distance, narrow_distance_reference),
    "line_roots": (line_roots, line_roots_reference),
    "farthest_points": (farthest_points, farthest_points_reference),
    "inverse_3x3": (inverse_3x3, inverse_3x3_reference),
    "fd_gradient": (fd_gradient, fd_gradient_reference),
    "band_point_values": (band_point_values, band_point_values_reference),
}
