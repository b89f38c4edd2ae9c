"""The discrete Killing system (section 4.1): energy, null space, constraint, optimality."""

import numpy as np
import pytest

from isotrack import Tracker, scenes
from isotrack.core.killing import (
    assemble_reference,
    band_system,
    blocks_to_csr,
    killing_fields,
    normal_component,
    reduced_system,
    stencil_blocks,
    tangent_basis,
)


def _band(name, grid, eps=3 / 64, t=0.3):
    sc = scenes.get(name, grid=grid, frames=3)
    return sc, Tracker(sc.levelset, sc.grid, eps=eps).band(t)


BANDS = {2: ("ellipse-rotate", 60, 3 / 64), 3: ("ellipsoid-rotate", 24, 0.1)}


@pytest.fixture(scope="module", params=[2, 3])
def band(request):
    name, grid, eps = BANDS[request.param]
    return _band(name, grid, eps)[1]


def test_stencil_assembly_matches_reference(band):
    K_ref = assemble_reference(band)
    blocks, nbr, present = stencil_blocks(band)
    K = blocks_to_csr(blocks, nbr, present)
    assert abs(K - K_ref).max() <= 1e-12 * abs(K_ref).max()
    assert abs(K - K.T).max() <= 1e-12 * abs(K_ref).max()


def test_affine_killing_fields_have_zero_energy(band, rng):
    K = assemble_reference(band)
    d = band.grid.dim
    x = band.points
    scale = np.linalg.norm(x, axis=1).max()
    for _ in range(5):
        A = rng.normal(size=(d, d))
        A = A - A.T
        V = x @ A.T + rng.normal(size=d)
        e = V.ravel() @ (K @ V.ravel())
        # round-off relative to the energy of a unit-size non-rigid field
        assert abs(e) < 1e-12 * K.diagonal().sum() * scale**2
    # shears and dilations are not Killing: positive energy
    for S in (np.eye(d), np.triu(np.ones((d, d)), 1)):  # dilation, shear
        V = x @ S.T
        assert V.ravel() @ (K @ V.ravel()) > 1e-3 * np.sum(V * V) / len(x) * K.diagonal().mean()


def test_null_space_is_exactly_the_killing_fields():
    """On a band, dim null(K) = 3 in 2D and 6 in 3D, spanned by the affine Killing fields."""
    for d, (name, grid, eps) in ((2, ("ellipse-rotate", 40, 3 / 64)),
                                 (3, ("ellipsoid-rotate", 10, 0.12))):
        band = _band(name, grid, eps)[1]
        K = assemble_reference(band).toarray()
        w = np.linalg.eigvalsh(K)
        r = 3 if d == 2 else 6
        assert np.all(np.abs(w[:r]) < 1e-10 * w[-1]), w[: r + 1]
        assert w[r] > 1e-6 * w[-1], f"extra null vectors: {w[: r + 2]}"
        R = killing_fields(band.points).reshape(-1, r)  # unknown i*d + s
        np.testing.assert_allclose(K @ R, 0, atol=1e-10 * w[-1])


def test_constraint_holds_at_every_band_vertex():
    """grad F . V + F_t = 0 at band vertices, to round-off (eq. 8)."""
    for name, grid in (("ellipse-shear", 100), ("ellipsoid-dilate", 30), ("blob", 30)):
        sc = scenes.get(name, grid=grid, frames=3)
        f = Tracker(sc.levelset, sc.grid, eps=max(3 / 64, 1.5 / (grid - 1))).field(0.4)
        b = f.band
        res = np.einsum("nd,nd->n", b.grad, f.vertex_values) + b.dt
        assert np.abs(res).max() < 1e-12 * np.abs(b.dt).max() + 1e-15


def test_solution_minimises_the_energy(rng):
    """Random tangential perturbations of the solution never lower the energy."""
    sc = scenes.get("ellipse-shear", grid=80, frames=3)
    f = Tracker(sc.levelset, sc.grid).field(0.5)
    band = f.band
    K = assemble_reference(band)
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    Z = tangent_basis(normals)
    V = f.vertex_values.ravel()
    e0 = V @ (K @ V)
    for scale in (1e-6, 1e-3, 1e-1):
        for _ in range(5):
            a = rng.normal(size=(band.n_vertices, 1)) * scale
            dV = np.einsum("nda,na->nd", Z, a).ravel()
            assert (V + dV) @ (K @ (V + dV)) >= e0 * (1 - 1e-12)


def test_reduced_system_matches_explicit_products(band):
    import scipy.sparse as sp

    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    Z = tangent_basis(normals)
    w = normal_component(band.grad, band.dt)
    blocks, nbr, present = stencil_blocks(band)
    A, rhs = reduced_system(blocks, nbr, present, Z, w)
    K = assemble_reference(band)
    nv, d, q = Z.shape
    rows = np.repeat(np.arange(nv * d), q)
    cols = (np.arange(nv)[:, None, None] * q + np.arange(q)[None, None, :]).repeat(d, 1).ravel()
    Zm = sp.csr_matrix((Z.ravel(), (rows, cols)), shape=(nv * d, nv * q))
    A_ref = (Zm.T @ K @ Zm).tocsr()
    assert abs(A - A_ref).max() < 1e-12 * abs(A_ref).max()
    np.testing.assert_allclose(rhs, -(Zm.T @ (K @ w.ravel())), atol=1e-12 * np.abs(rhs).max())


def test_tangent_basis_is_orthonormal(rng):
    for d in (2, 3):
        n = rng.normal(size=(500, d))
        n[:5] = np.eye(d)[np.arange(5) % d]  # axis-aligned normals too
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        Z = tangent_basis(n)
        assert Z.shape == (500, d, d - 1)
        np.testing.assert_allclose(np.einsum("nd,nda->na", n, Z), 0, atol=1e-14)
        np.testing.assert_allclose(np.einsum("nda,ndb->nab", Z, Z),
                                   np.broadcast_to(np.eye(d - 1), (500, d - 1, d - 1)), atol=1e-14)


def test_normal_component_has_the_square():
    """w = -F_t grad F / |grad F|^2 (eq. 10; eq. 4 lost the square): scale-invariant in F."""
    g = np.array([[3.0, 4.0]])
    Ft = np.array([10.0])
    w = normal_component(g, Ft)
    assert g[0] @ w[0] == pytest.approx(-Ft[0])
    np.testing.assert_allclose(normal_component(2 * g, 2 * Ft), w)


@pytest.mark.parametrize("compiled", [True, False])
def test_band_system_equals_stored_block_path(band, compiled):
    """The fused kernel (blocks formed per vertex, never stored) gives the same system."""
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    Z = tangent_basis(normals)
    w = normal_component(band.grad, band.dt)
    blocks, nbr, present = stencil_blocks(band)
    A2, b2 = reduced_system(blocks, nbr, present, Z, w)
    A1, b1, nbr1, present1 = band_system(band, Z, w, compiled=compiled)
    np.testing.assert_array_equal(nbr1, nbr)
    np.testing.assert_array_equal(present1, present)
    assert A1.nnz == A2.nnz
    assert abs(A1 - A2).max() <= 1e-14 * abs(A2).max()
    np.testing.assert_allclose(b1, b2, rtol=0, atol=1e-14 * np.abs(b2).max())


def test_row_norms_equal_numpy_norms(rng):
    from isotrack.core._util import row_norms

    for d in (2, 3):
        a = rng.normal(size=(1000, d)) * 10.0 ** rng.integers(-5, 5, size=(1000, 1))
        np.testing.assert_allclose(row_norms(a), np.linalg.norm(a, axis=1), rtol=1e-15)


def test_column_sums_equal_numpy_sums(rng):
    from isotrack.core._util import column_means, column_sums

    for shape in ((1000, 3), (1000, 3, 2), (1000,), (0, 3)):
        a = rng.normal(size=shape)
        np.testing.assert_allclose(column_sums(a), a.sum(axis=0), rtol=0,
                                   atol=1e-13 * max(1.0, np.abs(a).sum()))
        assert np.shape(column_sums(a)) == a.shape[1:]
    a = rng.normal(size=(500, 2, 3))
    np.testing.assert_allclose(column_means(a), a.mean(axis=0), rtol=0, atol=1e-15)
