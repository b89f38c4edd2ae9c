"""Every compiled kernel of core/_kernels.py against its numpy reference, on the same inputs."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from isotrack import Tracker, scenes
from isotrack.core import _kernels as K
from isotrack.core.killing import _stencil, _stencil_slots, normal_component, tangent_basis


@cache
def _band(name, grid):
    sc = scenes.get(name, grid=grid, frames=3)
    band = Tracker(sc.levelset, sc.grid).band(0.3)
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    return band, tangent_basis(normals), normal_component(band.grad, band.dt)


def _stencil_args(band):
    g = band.grid
    offsets, flat, _, C = _stencil(g)
    return (band.simplex_mask, band.vertices, band.local, np.asarray(g.shape), g.simplex_offsets,
            offsets, flat, C)


def _reduced_args(band, Z, w):
    inc, nbr, present = K.band_stencil(*_stencil_args(band))
    Wo, Wb = _stencil_slots(band.grid)
    return inc, Wo, Wb, nbr, present, Z, w


def _shared_args(band):
    """:func:`band_stiffness_shared`'s inputs for a band."""
    inc, Wo, Wb, nbr, present, _, _ = _reduced_args(band, None, None)
    return inc, Wo, Wb, nbr, present, band.grid.dim


def _two_bands():
    """Two separate shapes: a band of two components (components' labels)."""
    from isotrack.core.band import narrow_band
    from isotrack.core.grid import Grid

    g = Grid((60, 60), (0.0, 0.0), (1.0, 1.0))
    X, Y = g.meshgrid()
    F = np.minimum(np.hypot(X - 0.25, Y - 0.3) - 0.15, np.hypot(X - 0.7, Y - 0.65) - 0.2)
    pts = g.points()

    def data(idx):
        x = pts[idx]
        return F.reshape(-1)[idx], np.ones_like(x), np.zeros(len(idx))

    return narrow_band(g, F, data, eps=0.05)


def _penalised_args(rng, d, nv=50, per_row=4):
    """Random block rows with each vertex's diagonal block among ``per_row`` blocks."""
    blocks = rng.standard_normal((nv * per_row, d, d))
    own = np.arange(nv) * per_row + rng.integers(0, per_row, nv)
    normals = rng.standard_normal((nv, d))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return blocks, own, blocks[own].copy(), normals, rng.random(nv)


def _cases(name, rng):
    """Inputs of kernel ``name`` on 2D and 3D bands (and random ones where that is enough)."""
    bands = [_band("ellipse-shear", 60), _band("ellipsoid-shear", 26)]
    if name == "band_stencil":
        return [_stencil_args(b) for b, _, _ in bands]
    if name in ("band_reduced_csr", "band_reduced_bsr"):
        return [_reduced_args(*b) for b in bands]
    if name in ("band_stiffness_bsr", "band_stiffness_shared"):
        return [_reduced_args(b, Z, w)[:5] + (b.grid.dim,) for b, Z, w in bands]
    if name == "components":
        out = []
        for band in [b for b, _, _ in bands] + [_two_bands()]:
            _, nbr, present = K.band_stencil(*_stencil_args(band))
            out.append((nbr, present))
        return out
    if name in ("aggregate_gram", "aggregate_values", "aggregate_centroids"):
        out = []
        for nv, q, r, na in ((500, 1, 3, 37), (400, 2, 6, 20)):
            agg = rng.permutation(np.arange(nv) % na)
            ZR = rng.standard_normal((nv, q, r))
            if name == "aggregate_gram":
                out.append((agg, ZR, na))
            elif name == "aggregate_values":
                out.append((agg, ZR, rng.standard_normal((na, r, r))))
            else:
                out.append((agg, rng.standard_normal((nv, q + 1)), na))
        return out
    if name == "frame_part":
        return [(Z, rng.standard_normal((len(Z), Z.shape[1]))) for _, Z, _ in bands]
    if name == "aggregate_keys":
        return [(b.vertices, b.grid.shape, size) for (b, _, _), size in zip(bands, (8, 5))]
    if name == "block_diagonal":
        out = []
        for (b, Z, w), q in zip(bands, (1, 2)):
            data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, Z, w))
            import scipy.sparse as sp

            A = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2)
            out.append((A, q))
            if q == 2:
                out.append((A, 1))
        A = sp.random(90, 90, density=0.2, random_state=np.random.default_rng(3), format="csr")
        out.append((A + A.T, 3))  # unsorted, general blocks
        return out
    if name == "penalised_diagonal":
        return [_penalised_args(rng, d) for d in (2, 3)]
    if name == "simplex_vertex_set":
        from isotrack.core.grid import Grid

        out = []  # 2D and 3D boxes, one of a single cell's width
        for shape in ((9, 7), (6, 5, 4), (2, 3, 5)):
            g = Grid(shape, (0.0,) * len(shape), (1.0,) * len(shape))
            mask = rng.random((g.n_cells, g.n_simplex_types)) < 0.2
            out.append((mask, np.asarray(shape), g.simplex_offsets))
        return out
    if name == "neighbour_sums":  # 2D rows are shorter than numpy's 8-way sums, 3D longer
        out = []
        for b, _, _ in bands:
            _, nbr, present = K.band_stencil(*_stencil_args(b))
            speed = rng.standard_normal(b.n_vertices) * (rng.random(b.n_vertices) < 0.8)
            out.append((speed, nbr, present))
        return out
    if name in ("block_rows", "block_matvec"):
        import scipy.sparse as sp

        mats = []
        for (b, Z, w), q in zip(bands, (1, 2)):
            data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, Z, w))
            mats.append((sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2), q))
        b, Z, w = bands[1]  # full fields in 3D: 3 x 3 blocks
        nv = b.n_vertices
        eye = np.ascontiguousarray(np.broadcast_to(np.eye(3), (nv, 3, 3)))
        data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, eye, np.zeros((nv, 3))))
        mats.append((sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2), 3))
        if name == "block_rows":
            A = sp.random(90, 90, density=0.2, random_state=np.random.default_rng(3),
                          format="csr")
            return mats + [(A + A.T, 3)]  # not in block layout: None
        out = []
        for A, q in mats:
            bptr, bind, blocks = K.block_rows(A, q)
            x = rng.standard_normal(A.shape[0])
            out.append((bptr, bind, blocks, x))
            out.append((bptr, bind, blocks.astype(np.float32), x.astype(np.float32)))
        for b, _, _ in bands:  # shared blocks: block k is table[kind[k]]
            bptr, bind, table, kind = K.band_stiffness_shared(*_shared_args(b))
            x = rng.standard_normal((len(bptr) - 1) * b.grid.dim)
            out.append((bptr, bind, table, x, None, kind))
        return out
    if name == "block_gauss_seidel":  # forward from zero and backward, own and shared blocks
        import scipy.sparse as sp

        out = []
        b, Z, w = bands[1]
        data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, Z, w))
        A = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2)
        rows = [K.block_rows(A, 2)]  # the exact constraint's 2 x 2 blocks
        for bb, _, _ in bands:  # shared blocks of full fields, 2 x 2 and 3 x 3
            bptr, bind, table, kind = K.band_stiffness_shared(*_shared_args(bb))
            rows.append((bptr, bind, table, kind))
        for rw in rows:
            bptr, bind, blocks = rw[:3]
            kind = rw[3] if len(rw) > 3 else None
            full = blocks if kind is None else blocks[kind]
            n, q = len(bptr) - 1, blocks.shape[1]
            diag = full[bind == np.repeat(np.arange(n), np.diff(bptr))]
            inv = np.linalg.inv(diag + 1e-3 * np.eye(q))  # (as a test: any inverses do)
            r = rng.standard_normal(n * q)
            for forward in (True, False):
                x = rng.standard_normal(n * q)
                out.append((bptr, bind, blocks, inv, r, x, kind, forward))
            # forward with its residual r - A x (A symmetric: each is)
            out.append((bptr, bind, blocks, inv, r, np.empty(n * q), kind, True,
                        np.full(n * q, np.nan)))
        return out
    if name == "aggregate_galerkin":
        import scipy.sparse as sp

        from isotrack.core.solvers import aggregate, killing_candidates

        out = []
        for (b, Z, w), size in zip(bands, (6, 4)):
            data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, Z, w))
            A = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2)
            agg, na = aggregate(b, size=size)
            rows = K.block_rows(A, Z.shape[2])
            out.append((rows, agg, killing_candidates(b, Z, agg, na, size=size), na))
            d = b.grid.dim  # full fields with shared blocks (the robust constraint's K)
            eye = np.ascontiguousarray(np.broadcast_to(np.eye(d), (b.n_vertices, d, d)))
            out.append((K.band_stiffness_shared(*_shared_args(b)), agg,
                        killing_candidates(b, eye, agg, na, size=size), na))
        return out
    if name == "aggregate_restrict":
        from isotrack.core.solvers import killing_coarse_space

        out = []
        for b, Z, _ in bands:
            ag = killing_coarse_space(b, Z).aggregation
            r = rng.standard_normal(b.n_vertices * Z.shape[2])
            out.append((ag.agg, ag.vals, ag.keep, ag.col_id, r, int(ag.keep.sum())))
        return out
    if name == "aggregate_prolong":
        from isotrack.core.solvers import killing_coarse_space

        out = []
        for b, Z, _ in bands:
            P = killing_coarse_space(b, Z)
            ag = P.aggregation
            assert not ag.keep.all()  # (dropped candidates: zeros at repeated columns)
            out.append((ag.agg, ag.vals, ag.fill, rng.standard_normal(P.shape[1])))
        return out
    if name == "project_block_rows":
        out = []
        for b, Z, w in bands:
            bptr, bind, blocks = K.band_stiffness_bsr(*_reduced_args(b, Z, w)[:5], b.grid.dim)
            out.append((bptr, bind, blocks, np.ascontiguousarray(Z), w))
            bptr, bind, table, kind = K.band_stiffness_shared(*_shared_args(b))
            out.append((bptr, bind, table, np.ascontiguousarray(Z), w, kind))
        return out
    if name == "narrow_distance":
        return [args for args, _ in _distance_cases(rng)]
    if name == "line_roots":
        return _line_cases(rng)
    if name == "farthest_points":  # 2D and 3D; with ties (a lattice) and more asked than there are
        lattice = np.stack(np.meshgrid(np.arange(6.0), np.arange(5.0), indexing="ij"), -1)
        return [(rng.standard_normal((400, 3)), 60, 7), (rng.uniform(size=(300, 2)), 300, 0),
                (lattice.reshape(-1, 2), 12, 3), (rng.standard_normal((5, 3)), 9, 4)]
    if name == "fd_gradient":
        return [args for args, _ in _gradient_cases(rng)]
    if name == "inverse_3x3":  # symmetric positive definite blocks, some badly conditioned
        B = rng.standard_normal((500, 3, 3))
        M = B @ B.transpose(0, 2, 1) + 1e-3 * np.eye(3)
        return [(M,), (M[:1] * 1e6,), (M[:0],)]
    if name == "band_point_values":  # points on and off the band and the grid, both forms
        out = []
        for b, _, _ in bands:
            g = b.grid
            near = b.points[rng.integers(0, b.n_vertices, 300)]
            x = np.concatenate([near + rng.standard_normal(near.shape) * g.spacing,
                                g.lower - 0.5 * g.spacing[None] + rng.uniform(
                                    size=(40, g.dim)) * (g.upper - g.lower + g.spacing)])
            values = rng.standard_normal((b.n_vertices, g.dim))
            located = g.locate(x)
            for keys in (b.simplex_indices(), b.compact().simplex_indices()):
                out.append((*located, g, keys, b.vertices, values))
            out.append((*located, g, b.simplex_indices(), b.vertices, values, False))
            out.append((*(a[:0] for a in located), g, b.simplex_indices(), b.vertices, values))
        return out
    raise AssertionError(f"no test inputs for kernel {name!r}")


def _gradient_cases(rng):
    """:func:`fd_gradient`'s inputs: a sphere's distance and its absolute value (a kink on
    the surface) in float64 and float32, on 2D and 3D grids of unequal spacings, at
    vertices near the surface and at random ones (the faces included, where the fourth
    order falls back to the second), both orders."""
    from isotrack.core.grid import Grid
    from isotrack.core.levelset import KINK_RATIO, KINK_SLOPE

    cases = []
    for shape in ((23, 19), (14, 12, 11)):
        g = Grid(shape, (0.0,) * len(shape), (1.0, 1.3, 0.9)[:len(shape)])
        x = g.points(np.arange(g.n_vertices))
        f = np.linalg.norm(x - 0.5, axis=1) - 0.3
        idx = np.concatenate([np.flatnonzero(np.abs(f) < 0.15),
                              rng.integers(0, g.n_vertices, 50), [0, g.n_vertices - 1]])
        for values in (f, np.abs(f) - 0.05, f.astype(np.float32),
                       np.abs(f).astype(np.float32) - np.float32(0.05)):
            for kinks in (True, False):
                for order in (2, 4):
                    cases.append(((values, idx, g.shape, g.strides, g.spacing, kinks,
                                   KINK_SLOPE, KINK_RATIO, order), None))
    return cases


def test_fd_gradient_is_numpys_float_for_float(rng):
    """The compiled gradient keeps numpy's order of operations and float32 arithmetic, and
    some of these vertices straddle the kink (the one-sided differences are taken)."""
    kinked = 0
    for args, _ in _gradient_cases(rng):
        got, want = K.fd_gradient(*args), K.fd_gradient_reference(*args)
        assert np.array_equal(got, want)
        if args[5]:
            plain = K.fd_gradient_reference(*args[:5], False, *args[6:])
            kinked += int((got != plain).any(axis=1).sum())
    assert kinked > 0


def _line_cases(rng):
    """:func:`line_roots`'s inputs: lines through points near a wavy ellipse (2D) and
    ellipsoid (3D, float32 values) along random directions (some along the surface, some
    leaving the grid), on grids of unequal spacings."""
    from isotrack.core.grid import Grid

    out = []
    for shape, lower, upper in (((41, 33), (-1.0, -1.0), (1.0, 1.0)),
                                ((26, 22, 19), (-1.0, -0.9, -0.8), (1.0, 0.9, 0.8))):
        g = Grid(shape, lower, upper)
        x = g.meshgrid()
        r = np.sqrt(sum((xi / (0.7 - 0.15 * i)) ** 2 for i, xi in enumerate(x)))
        F = (r - 1.0) * 0.5 + 0.03 * np.sin(7 * x[0]) * x[1]
        if g.dim == 3:
            F = F.astype(np.float32)
        p = rng.uniform(0.8 * g.lower, 0.8 * g.upper, (300, g.dim))
        n = rng.standard_normal((300, g.dim))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        out.append((F.reshape(-1), p, n, g.lower, g.spacing, g.cell_shape, g.strides, 12))
    return out


def _distance_cases(rng):
    """``((phi, dx, narrow), what)``: fast marching's inputs, in 1D to 3D."""
    out = []
    x = np.linspace(-1.0, 1.0, 41)  # a vertex at 0: exact zeros on the plane and the circle
    X, Y = np.meshgrid(x, np.linspace(-1.0, 1.0, 33), indexing="ij")
    for narrow in (0.0, 0.15):
        out.append(((np.hypot(X / 0.7, Y / 0.4) - 1.0, (0.05, 0.0625), narrow), "ellipse"))
        out.append(((X - 0.5, (0.05, 0.0625), narrow), "a plane through vertices"))
        out.append(((np.hypot(X, Y) - 0.5, 0.05, narrow), "a circle: ties"))
    out.append(((rng.standard_normal((23, 19)), (0.1, 0.07), 0.0), "noise"))
    out.append(((rng.standard_normal(30), 0.1, 0.25), "1D noise"))
    g = np.linspace(-1.0, 1.0, 26)
    X, Y, Z = np.meshgrid(g, g[:22], g[3:], indexing="ij")
    wavy = np.sqrt(X**2 + (Y / 0.7) ** 2 + (Z / 0.5) ** 2) - 0.7 + 0.05 * np.sin(7 * X) * Y
    for narrow in (0.0, 0.1, 1e-12):
        out.append(((wavy, 0.08, narrow), "wavy ellipsoid"))
    return out


def test_narrow_distance_is_scikit_fmms_march_float_for_float(rng):
    """The compiled march is scikit-fmm's (the band's distances, core/band.py): the same
    floats, and the same vertices past the narrow width, on every case (zeros on
    vertices, ties, noise, anisotropic spacing, 1D to 3D)."""
    for (phi, dx, narrow), what in _distance_cases(rng):
        got, want = K.narrow_distance(phi, dx, narrow), K.narrow_distance_reference(phi, dx, narrow)
        assert np.array_equal(got, want), (what, narrow)
        assert np.isinf(want).any() == (narrow > 0), (what, narrow)  # the cut is exercised


def test_narrow_distance_heap_grows_without_changing_a_float(rng, monkeypatch):
    """The march's heap has a fixed length, and the march starts again with one four
    times as long where the front outgrows it: from a length of 1 (started again at
    every power of four) the distances are the same floats."""
    for (phi, dx, narrow), what in _distance_cases(rng):
        want = K.narrow_distance(phi, dx, narrow)
        monkeypatch.setattr(K, "_HEAP_START", 1)
        monkeypatch.setattr(K, "_HEAP_FRONT", 0)
        got = K.narrow_distance(phi, dx, narrow)
        monkeypatch.undo()
        assert np.array_equal(got, want), what


def _agree(got, want, where):
    if want is None or got is None:  # a kernel that declines its input: both must
        assert got is None and want is None, where
        return
    if isinstance(want, tuple):
        assert isinstance(got, tuple) and len(got) == len(want), where
        for k, (g, w) in enumerate(zip(got, want)):
            _agree(g, w, f"{where}[{k}]")
        return
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, (where, got.shape, want.shape)
    if want.dtype.kind in "biu":
        np.testing.assert_array_equal(got, want, err_msg=where)
    else:
        finite = np.isfinite(want)  # inf where a distance is not marched: equal there too
        np.testing.assert_array_equal(np.isfinite(got), finite, err_msg=where)
        np.testing.assert_array_equal(got[~finite], want[~finite], err_msg=where)
        got, want = got[finite], want[finite]
        scale = max(float(np.abs(want).max(initial=0.0)), 1e-300)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * scale, err_msg=where)


@pytest.mark.parametrize("name", sorted(K.KERNELS))
def test_kernel_equals_its_numpy_reference(name, rng):
    compiled, reference = K.KERNELS[name]
    cases = _cases(name, rng)
    assert cases
    for k, args in enumerate(cases):  # each on its own copies (some write in place)
        got = compiled(*_copies(args))
        _agree(got, reference(*_copies(args)), f"{name} case {k}")


def _copies(args):
    """``args`` with each array copied (tuples of arrays too)."""
    return tuple(a.copy() if isinstance(a, np.ndarray)
                 else tuple(b.copy() if isinstance(b, np.ndarray) else b for b in a)
                 if isinstance(a, tuple) else a for a in args)


def test_every_kernel_has_a_reference():
    public = [n for n in K.__all__ if n != "KERNELS"]
    assert sorted(public) == sorted(K.KERNELS)
    for name, (compiled, reference) in K.KERNELS.items():
        assert compiled.__name__ == name and reference.__name__ == name + "_reference"


def test_shared_stiffness_is_the_block_rows_float_for_float_in_far_less_memory():
    """Every simplex of a type has the same local blocks, so K's off-diagonal blocks take
    a few hundred values: the shared table through its kinds gives band_stiffness_bsr's
    blocks bit for bit, and each vertex's diagonal block is a table row of its own."""
    for band, _, _ in (_band("ellipse-shear", 60), _band("ellipsoid-shear", 26)):
        args = _shared_args(band)
        bptr, bind, table, kind = K.band_stiffness_shared(*args)
        bptr0, bind0, blocks = K.band_stiffness_bsr(*args)
        assert np.array_equal(bptr, bptr0) and np.array_equal(bind, bind0)
        assert np.array_equal(table[kind], blocks)
        nv = band.n_vertices
        rows = np.repeat(np.arange(nv), np.diff(bptr))
        own = kind[bind == rows]
        assert np.array_equal(own, np.arange(len(table) - nv, len(table)))  # one row each
        assert not np.isin(kind[bind != rows], own).any()
        d = band.grid.dim
        assert len(table) - nv <= (15 * 2**6 if d == 3 else 7 * 2**2)
        assert table.nbytes + kind.nbytes < blocks.nbytes / (3 if d == 2 else 4)


def test_penalised_diagonal_rewrites_the_diagonal_blocks_alone_float_for_float(rng):
    """robust.Penalised's reweighting: the same floats as numpy's sum, the other blocks as
    they were (the pair test above hands the compiled kernel's output to the reference)."""
    for d in (2, 3):
        blocks, own, kblocks, normals, w = _penalised_args(rng, d)
        before = blocks.copy()
        out = K.penalised_diagonal(blocks, own, kblocks, normals, w)
        assert out is blocks
        nn = np.einsum("nk,nl->nkl", normals, normals)
        want = before.copy()
        want[own] = kblocks + w[:, None, None] * nn
        assert np.array_equal(blocks, want)
        other = np.setdiff1d(np.arange(len(blocks)), own)
        assert np.array_equal(blocks[other], before[other])


def test_components_finds_two_shapes():
    _, nbr, present = K.band_stencil(*_stencil_args(_two_bands()))
    n, label = K.components(nbr, present)
    assert n == 2 and label[0] == 0 and set(label.tolist()) == {0, 1}


@pytest.mark.parametrize("case", [("ellipse-shear", 60), ("ellipsoid-shear", 26)])
def test_reduced_system_read_from_the_stiffness_is_the_assembled_one(case):
    """Z^T K Z and -Z^T K w from K's blocks (the robust constraint's K, where the exact one
    takes over) are band_reduced_bsr's sums from the simplices, to round-off."""
    b, Z, w = _band(*case)
    args = _reduced_args(b, Z, w)
    bptr, bind, blocks, rhs = K.band_reduced_bsr(*args)
    kptr, kind, kblocks = K.band_stiffness_bsr(*args[:5], b.grid.dim)
    assert np.array_equal(kptr, bptr) and np.array_equal(kind, bind)
    got, got_rhs = K.project_block_rows(kptr, kind, kblocks, np.ascontiguousarray(Z), w)
    scale = np.abs(blocks).max()
    np.testing.assert_allclose(got, blocks, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(got_rhs, rhs, rtol=0, atol=1e-13 * np.abs(rhs).max())


def test_restriction_by_aggregates_is_the_transposed_product_float_for_float(rng):
    """TwoLevel restricts by P's aggregates (no transpose of P stored): P^T r exactly."""
    from isotrack.core.solvers import killing_coarse_space
    from isotrack.core.solvers.twolevel import TwoLevel

    b, Z, w = _band("ellipsoid-shear", 26)
    data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, Z, w))
    import scipy.sparse as sp

    A = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2)
    P = killing_coarse_space(b, Z)
    two = TwoLevel(A, P, block=Z.shape[2])
    assert two.PT is None
    r = rng.standard_normal(A.shape[0])
    assert np.array_equal(two.restrict(r), P.T.tocsr() @ r)


def test_2x2_smoother_is_the_closed_form_float_for_float(rng):
    """In 2D the smoother applies the closed-form inverse of each 2 x 2 block, exactly."""
    import scipy.sparse as sp

    from isotrack.core.solvers.twolevel import block_jacobi

    b, Z, w = _band("ellipse-shear", 60)
    nv = b.n_vertices
    eye = np.ascontiguousarray(np.broadcast_to(np.eye(2), (nv, 2, 2)))
    data, indices, indptr, _ = K.band_reduced_csr(*_reduced_args(b, eye, np.zeros((nv, 2))))
    A = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1,) * 2)
    r = rng.standard_normal(A.shape[0])
    got = block_jacobi(A, 2)(r)
    blocks = K.block_diagonal(A, 2)
    a, c, o = blocks[:, 0, 0], blocks[:, 1, 1], blocks[:, 0, 1]
    det = a * c - o * o
    want = np.empty_like(r)
    want[0::2] = (c / det) * r[0::2] + (-o / det) * r[1::2]
    want[1::2] = (-o / det) * r[0::2] + (a / det) * r[1::2]
    assert np.array_equal(got, want)


def test_prolongation_by_aggregates_is_p_float_for_float(rng):
    """The two-level cycle's ``P y`` by aggregates (without P's CSR column indices) is
    scipy's CSR product bit for bit, dropped candidates' zeros included."""
    from isotrack.core.solvers import killing_coarse_space

    for band, Z, _ in (_band("ellipse-shear", 60), _band("ellipsoid-shear", 26)):
        P = killing_coarse_space(band, Z)
        ag = P.aggregation
        y = rng.standard_normal(P.shape[1])
        assert np.array_equal(K.aggregate_prolong(ag.agg, ag.vals, ag.fill, y), P @ y)
