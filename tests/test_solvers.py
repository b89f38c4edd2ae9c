"""Solvers of the reduced system: agreement, least norm, and convergence rates."""

import numpy as np
import pytest
import scipy.sparse as sp

from isotrack import Tracker, scenes
from isotrack.core.killing import (
    killing_fields,
    normal_component,
    reduced_system,
    stencil_blocks,
    tangent_basis,
)
from isotrack.core.solvers import killing_coarse_space, solve


def _system(name, grid):
    sc = scenes.get(name, grid=grid, frames=3)
    band = Tracker(sc.levelset, sc.grid).band(0.4)
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    Z = tangent_basis(normals)
    w = normal_component(band.grad, band.dt)
    A, b = reduced_system(*stencil_blocks(band), Z, w)
    return band, Z, A, b


@pytest.mark.parametrize("name,grid,size", [("ellipse-shear", 120, 4), ("ellipsoid-shear", 30, 4),
                                            ("ellipse-rotate", 400, 6)])
def test_coarse_space_is_orthonormal_and_holds_every_rigid_motion(name, grid, size):
    """Every rigid motion, to round-off: at 400^2 a 1e-8 cut of nearly dependent fields in
    small edge aggregates left 4.5e-7 of the rotation outside (15-25 more iterations)."""
    band, Z, A, b = _system(name, grid)
    P = killing_coarse_space(band, Z, size=size)
    G = (P.T @ P).toarray()
    np.testing.assert_allclose(G, np.eye(G.shape[0]), atol=1e-8)
    R = killing_fields(band.points)
    ZR = np.einsum("nda,ndr->nar", Z, R).reshape(-1, R.shape[2])
    resid = ZR - P @ (P.T @ ZR)
    assert np.abs(resid).max() < 1e-11 * np.abs(ZR).max()


def test_two_level_iterations_stay_flat_under_refinement():
    """Plain block-Jacobi CG needs ~2x the iterations when h halves; the two-level method
    does not (the property pyamg's tests assert as convergence factors)."""
    its = {"auto": [], "pcg": []}
    for grid in (100, 200):
        band, Z, A, b = _system("ellipse-shear", grid)
        P = killing_coarse_space(band, Z, size=6)
        for s in its:
            _, info = solve(A, b, solver=s, block=1, coarse=P, rtol=1e-10)
            assert info.converged
            its[s].append(info.iterations)
    assert its["pcg"][1] > 1.6 * its["pcg"][0], its
    assert its["auto"][1] < 1.25 * its["auto"][0], its
    assert its["auto"][1] < its["pcg"][1] / 5, its


def test_plain_cg_takes_the_iterations_of_scipys_cg():
    """The paper's plain CG (``solver="cg"``: no preconditioner, so its first search
    direction is the residual itself) converges as CG does: within a few iterations of
    scipy's. Before 53d6bcd its first direction was the residual array, which the loop then
    updated in place: 2306 iterations instead of 445 on the bench's 200^2 ellipse."""
    from scipy.sparse.linalg import cg

    _, _, A, b = _system("ellipse-shear", 120)
    A = A + sp.identity(A.shape[0]) * 1e-6 * abs(A.diagonal()).max()  # SPD
    x, info = solve(A, b, solver="cg", rtol=1e-8)
    count = []
    cg(A, b, rtol=1e-8, maxiter=100_000, callback=lambda xk: count.append(1))
    assert info.converged and abs(info.iterations - len(count)) <= 0.05 * len(count) + 2, (
        info.iterations, len(count))
    assert np.linalg.norm(A @ x - b) <= 1e-7 * np.linalg.norm(b)


def test_two_level_cycle_in_place_is_the_cycle_s_formula():
    """The block-Jacobi V(1,1) cycle updates its vectors in place: the floats of
    ``w S r + C (r - A x)`` then ``+ w S (r - A x)`` as new arrays, on the host's block rows
    and the scipy product of a device's code."""
    from isotrack.core.solvers import TwoLevel

    band, Z, A, b = _system("ellipsoid-shear", 24)
    P = killing_coarse_space(band, Z, size=4)
    r = np.random.default_rng(3).standard_normal(A.shape[0])
    for device in (False, True):
        two = TwoLevel(A, P, block=2, device=device, xla=__import__("scipy.linalg").linalg,
                       smoother="jacobi")
        w, S = two.omega, two.smooth
        x = w * S(r)
        x = x + two.coarse(r - two.A @ x)
        want = x + w * S(r - two.A @ x)
        assert np.array_equal(two(r), want)


def test_a_refreshed_two_level_preconditioner_is_a_fresh_one_of_the_new_matrix():
    """``TwoLevel.refresh`` (the robust constraint's, where its penalty grows 4 times):
    the smoother and the coarse factor of the rewritten matrix, the same floats as a
    preconditioner built for it afresh, on the host's compiled products (which drop P's
    CSR) and on a device's code; before it, the cycle is another matrix's."""
    import scipy.linalg

    from isotrack.core.killing import band_stiffness, lumped_mass
    from isotrack.core.robust import Penalised
    from isotrack.core.solvers import TwoLevel
    from isotrack.core.solvers.coarse import COMPILED_GALERKIN_FROM

    sc = scenes.get("ellipsoid-shear", grid=30, frames=3)
    band = Tracker(sc.levelset.sample(sc.grid, sc.times)).band(0.4)
    K, _, _ = band_stiffness(band)
    assert K.nnz >= COMPILED_GALERKIN_FROM  # the compiled Galerkin product's case
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    P = killing_coarse_space(band, np.broadcast_to(np.eye(3), (band.n_vertices, 3, 3)), size=4)
    weights = 50.0 * lumped_mass(band)
    r = np.random.default_rng(7).standard_normal(K.shape[0])
    for device in (False, True):
        penalised = Penalised(K, normals)  # each call rewrites the same matrix (host)
        matrix = (lambda w, p=penalised: p(w).tocsr()) if device else penalised
        A = matrix(weights)
        two = TwoLevel(A, P, block=3, device=device, xla=scipy.linalg)
        before = two(r)
        A = matrix(4.0 * weights)
        fresh = TwoLevel(A, P, block=3, device=device, xla=scipy.linalg)
        assert not np.allclose(two(r), fresh(r), rtol=1e-3)  # stale: the first matrix's
        two.refresh(A)
        assert device or two.P is None  # (the host's products by aggregates)
        assert np.array_equal(two(r), fresh(r))
        assert not np.array_equal(two(r), before)


def _smoothers_iterations(A, P, b, q, rng):
    """CG's iterations to 1e-8 with each smoother's two-level cycle (checked symmetric,
    u.Mv = v.Mu to round-off, and converged to the true residual)."""
    from isotrack.core.solvers import TwoLevel

    its = {}
    for smoother in ("gauss-seidel", "jacobi"):
        pre = TwoLevel(A, P, block=q, smoother=smoother)
        u, v = rng.standard_normal((2, A.shape[0]))
        assert abs(u @ pre(v) - v @ pre(u)) <= 1e-10 * abs(u @ pre(u))
        op = sp.linalg.LinearOperator(A.shape, matvec=pre, dtype=float)
        x, info = solve(A, b, solver=op, rtol=1e-8)
        assert info.converged and np.linalg.norm(A @ x - b) <= 1e-8 * np.linalg.norm(b)
        its[smoother] = info.iterations
    return its


def test_gauss_seidel_cycle_is_symmetric_and_takes_fewer_iterations_than_jacobi():
    """The host's 3 x 3 block rows (the robust constraint's penalised K) take the
    Gauss-Seidel cycle by default: forward sweep, coarse correction, backward sweep, a
    symmetric preconditioner (u.Mv = v.Mu to round-off), so CG converges with it, in
    fewer iterations than with damped block-Jacobi; 2 x 2 blocks (the exact constraint's)
    take it too, a device's code keeps block-Jacobi, and Gauss-Seidel without block rows
    is refused."""
    import scipy.linalg

    from isotrack.core.killing import band_stiffness, lumped_mass
    from isotrack.core.robust import Penalised
    from isotrack.core.solvers import TwoLevel

    sc = scenes.get("ellipsoid-shear", grid=30, frames=3)
    band = Tracker(sc.levelset.sample(sc.grid, sc.times)).band(0.4)
    K, _, _ = band_stiffness(band)
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    P = killing_coarse_space(band, np.broadcast_to(np.eye(3), (band.n_vertices, 3, 3)), size=4)
    A = Penalised(K, normals)(50.0 * lumped_mass(band))
    assert TwoLevel(A, P, block=3).smoother == "gauss-seidel"
    rng = np.random.default_rng(11)
    its = _smoothers_iterations(A, P, A @ rng.standard_normal(A.shape[0]), 3, rng)
    assert its["gauss-seidel"] < 0.85 * its["jacobi"], its  # (measured: 18 against 24)
    assert TwoLevel(A.tocsr(), P, block=3, device=True, xla=scipy.linalg).smoother == "jacobi"
    band2, Z, A2, b2 = _system("ellipsoid-shear", 24)  # the exact constraint's 2 x 2 blocks
    P2 = killing_coarse_space(band2, Z, size=4)
    assert TwoLevel(A2, P2, block=2).smoother == "gauss-seidel"  # (and the robust one's, 2D)
    its2 = _smoothers_iterations(A2, P2, b2, 2, rng)
    assert its2["gauss-seidel"] < 0.85 * its2["jacobi"], its2  # (measured: 16 against 22)
    with pytest.raises(ValueError, match="Gauss-Seidel smoother takes a host matrix"):
        TwoLevel(A.tocsr(), P, block=3, device=True, xla=scipy.linalg, smoother="gauss-seidel")


def test_coarse_matrix_takes_a_banded_cholesky_and_the_lu_where_its_band_is_wide(monkeypatch):
    """The host's coarse solve: LAPACK's banded Cholesky in the reverse Cuthill-McKee order
    solves the shifted Galerkin matrix to round-off, as the sparse LU did; a band that
    costs more than BANDED_WORK, and a matrix that is not positive definite, take the LU
    (which solves it as well)."""
    from isotrack.core.solvers import twolevel as TL

    band, Z, A, b = _system("ellipsoid-shear", 24)
    P = killing_coarse_space(band, Z, size=4)
    Ac = (P.T @ (A @ P)).tocsc()
    Ac = 0.5 * (Ac + Ac.T)
    r = np.random.default_rng(5).standard_normal(Ac.shape[0])
    shifted = Ac + 1e-14 * abs(Ac.diagonal()).max() * sp.eye(Ac.shape[0])
    banded = TL._banded_coarse_solver(shifted.tocsc())
    assert banded is not None
    x = TL._host_coarse_solver(Ac, 1e-14)(r)
    assert np.linalg.norm(shifted @ x - r) <= 1e-10 * np.linalg.norm(r)
    assert np.allclose(x, banded(r), rtol=0, atol=1e-12 * np.abs(x).max())
    monkeypatch.setattr(TL, "BANDED_WORK", 0.0)  # every band too wide: the LU
    assert TL._banded_coarse_solver(shifted.tocsc()) is None
    lu = TL._host_coarse_solver(Ac, 1e-14)(r)
    assert np.allclose(lu, x, rtol=0, atol=1e-9 * np.abs(x).max())
    monkeypatch.undo()
    indefinite = sp.diags([1.0, -1.0, 2.0]).tocsc()  # no Cholesky: the LU solves it
    assert TL._banded_coarse_solver(indefinite) is None
    assert np.allclose(TL._host_coarse_solver(indefinite, 0.0)(np.ones(3)), [1.0, -1.0, 0.5])


def test_rigid_frame_is_solved_by_the_coarse_correction():
    sc = scenes.get("ellipsoid-rotate-translate", grid=40, frames=3)
    f = Tracker(sc.levelset, sc.grid).field(0.4)
    # the coarse space holds every rigid motion and its factorisation is not shifted
    # (no symmetry): the starting guess is already the solution
    assert f.info.iterations == 0
    V = sc.velocity(f.points, 0.4)
    assert np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V) < 1e-9


def test_exact_frames_keep_the_small_coarse_space(monkeypatch):
    """Where derivatives are exact a rigid frame is solved by the coarse correction alone, so
    the aggregates grow from 25k band vertices (3D), not from the 80k of sampled data, and
    start at 5 cells, not the 7 of sampled data (solved to 1e-4)."""
    from isotrack.core import tracker as tracker_module
    from isotrack.core.solvers import aggregate_size

    assert aggregate_size(50_000, 3, exact=True) == 6 < aggregate_size(50_000, 3) == 7
    assert aggregate_size(20_000, 3, exact=True) == 5 < aggregate_size(20_000, 3) == 7
    assert aggregate_size(400_000, 3) == 9 < aggregate_size(400_000, 3, exact=True) == 13
    assert aggregate_size(50_000, 2) == aggregate_size(50_000, 2, exact=True) == 8
    seen = []

    def spy(band, frames, **kw):
        seen.append(kw.get("exact"))
        return killing_coarse_space(band, frames, **kw)

    monkeypatch.setattr(tracker_module, "killing_coarse_space", spy)
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    Tracker(sc.levelset, sc.grid).field(0.4)
    Tracker(sc.levelset.sample(sc.grid, sc.times), sc.grid).field(0.5)
    assert seen == [True, False]


def test_unknown_solver():
    band, Z, A, b = _system("ellipse-shear", 60)
    with pytest.raises(ValueError, match="solver must be one of"):
        solve(A, b, solver="lu")


# ------------------------------------------------ the coarse space, step by step
def test_aggregation_groups_vertices_by_coarse_cell():
    from isotrack.core.solvers import aggregate

    band, Z, A, b = _system("ellipsoid-shear", 30)
    agg, na = aggregate(band, size=4)
    multi = np.stack(np.unravel_index(band.vertices, band.grid.shape), axis=1) // 4
    assert agg.shape == (band.n_vertices,) and set(np.unique(agg)) == set(range(na))
    # one aggregate per coarse cell, and no two coarse cells share one
    keys = {tuple(m): a for m, a in zip(multi.tolist(), agg.tolist())}
    assert len(set(keys.values())) == na == len(keys)


def test_candidates_are_the_projected_killing_fields_of_each_aggregate():
    from isotrack.core.solvers import aggregate, killing_candidates

    band, Z, A, b = _system("ellipse-shear", 60)
    size = 5
    agg, na = aggregate(band, size=size)
    cand = killing_candidates(band, Z, agg, na, size=size)
    a = int(np.bincount(agg).argmax())  # a full aggregate
    sel = agg == a
    x = band.points[sel]
    c = x.mean(axis=0)
    R = killing_fields((x - c) / (size * band.grid.spacing.max()), center=np.zeros(2))
    np.testing.assert_allclose(cand[sel], np.einsum("nda,ndr->nar", Z[sel], R), atol=1e-14)


def test_fit_candidates_spans_them_with_orthonormal_columns(rng):
    from isotrack.core.solvers import fit_candidates

    agg = np.repeat(np.arange(4), 6)  # 4 aggregates of 6 vertices, q = 2, r = 3
    cand = rng.standard_normal((24, 2, 3))
    cand[18:, :, 2] = cand[18:, :, 0]  # the last aggregate's third candidate is dependent
    P = fit_candidates(agg, cand, 4)
    assert P.shape == (48, 4 * 3 - 1)
    np.testing.assert_allclose((P.T @ P).toarray(), np.eye(P.shape[1]), atol=1e-12)
    for k in range(3):  # each candidate, aggregate by aggregate, is in the range of P
        for a in range(4):
            v = np.zeros((24, 2))
            v[agg == a] = cand[agg == a, :, k]
            v = v.ravel()
            assert np.linalg.norm(v - P @ (P.T @ v)) < 1e-12 * np.linalg.norm(v)


@pytest.mark.parametrize("name,grid,size", [("ellipse-rotate", 400, 6), ("ellipsoid-shear", 30, 4)])
def test_prolongation_shares_its_values_and_is_p_without_the_dropped_candidates(name, grid,
                                                                                size, rng):
    """P's data are the aggregation's values themselves; a dropped candidate's zero sits at
    a column its row already has, so P is the matrix of the kept candidates alone: the same
    dense matrix, the same pattern, and products equal float for float."""
    band, Z, _, _ = _system(name, grid)
    P = killing_coarse_space(band, Z, size=size)
    ag = P.aggregation
    assert (~ag.keep).any()  # edge aggregates drop dependent fields: the case is exercised
    assert np.shares_memory(P.data, ag.vals)
    nv, q, r = ag.vals.shape
    keep = np.broadcast_to(ag.keep[ag.agg][:, None, :], (nv, q, r))
    rows = np.broadcast_to(np.arange(nv * q).reshape(nv, q)[:, :, None], (nv, q, r))[keep]
    cols = np.broadcast_to(ag.col_id[ag.agg][:, None, :], (nv, q, r))[keep]
    kept = sp.csr_matrix((ag.vals[keep], (rows, cols)), shape=P.shape)  # one entry each
    assert P.has_sorted_indices and np.all(np.diff(P.indices.reshape(-1, r), axis=1) >= 0)
    assert np.array_equal(P.toarray(), kept.toarray())
    same = sp.csr_matrix((np.ones(P.nnz), P.indices.copy(), P.indptr.copy()), shape=P.shape)
    same.sum_duplicates()
    assert np.array_equal(same.indices, kept.indices) and np.array_equal(same.indptr, kept.indptr)
    x, y = rng.standard_normal(P.shape[1]), rng.standard_normal(P.shape[0])
    assert np.array_equal(P @ x, kept @ x)
    assert np.array_equal(P.T @ y, kept.T @ y)


# ------------------------------------------- solver= a LinearOperator or a callable
def test_linear_operator_preconditions_the_same_cg_loop():
    from scipy.sparse.linalg import LinearOperator

    band, Z, A, b = _system("ellipse-shear", 80)
    inv = 1.0 / A.diagonal()
    M = LinearOperator(A.shape, matvec=lambda r: inv * r.ravel())
    x, info = solve(A, b, solver=M, rtol=1e-10)
    y, info_pcg = solve(A, b, solver="pcg", block=1, rtol=1e-10)
    assert info.method == "preconditioned" and info.converged
    assert info.iterations == info_pcg.iterations  # the same iteration, through M
    assert np.linalg.norm(x - y) <= 1e-8 * np.linalg.norm(y)


def test_callable_solver_replaces_the_solve_and_keeps_the_least_norm_answer():
    from scipy.sparse.linalg import spsolve

    band, Z, A, b = _system("ellipse-shear", 60)
    calls = []

    def direct(M, rhs, *, rtol):
        calls.append(rtol)
        return spsolve((M + 1e-12 * abs(M).max() * sp.eye(M.shape[0])).tocsc(), rhs)

    x, info = solve(A, b, solver=direct, rtol=1e-8)
    assert calls == [1e-8] and info.method == "direct" and info.converged
    y, _ = solve(A, b, coarse=killing_coarse_space(band, Z, size=6), rtol=1e-12)
    assert np.linalg.norm(x - y) <= 1e-6 * np.linalg.norm(y)
    # the null space of a symmetric shape is projected out of the callable's answer
    U = np.linalg.qr(np.random.default_rng(1).standard_normal((len(b), 2)))[0]
    x, _ = solve(A, b, solver=lambda M, rhs, rtol: x + U @ [1.0, 2.0], null_space=U)
    assert np.abs(U.T @ x).max() < 1e-12 * np.linalg.norm(x)


def test_tracker_takes_a_callable_solver():
    from scipy.sparse.linalg import cg

    sc = scenes.get("ellipse-shear", grid=60, frames=3)

    def scipy_cg(A, b, *, rtol):
        x, _ = cg(A, b, rtol=rtol, maxiter=5000)
        return x

    f = Tracker(sc.levelset, sc.grid, solver=scipy_cg).field(0.3)
    g = Tracker(sc.levelset, sc.grid).field(0.3)
    assert f.info.method == "scipy_cg" and f.info.converged
    assert np.linalg.norm(f.vertex_values - g.vertex_values) <= 1e-6 * np.linalg.norm(
        g.vertex_values)
    with pytest.raises(ValueError, match="a LinearOperator or a callable"):
        Tracker(sc.levelset, sc.grid, solver=3)


def test_compiled_galerkin_product_equals_the_sparse_products(monkeypatch):
    from isotrack.core.solvers import coarse, galerkin_product

    monkeypatch.setattr(coarse, "COMPILED_GALERKIN_FROM", 0)  # the small systems too

    for name, grid in (("ellipse-shear", 80), ("ellipsoid-shear", 26)):
        band, Z, A, b = _system(name, grid)
        P = killing_coarse_space(band, Z, size=5)  # small aggregates: a sparse coarse matrix
        assert P.aggregation is not None  # the compiled path is taken
        want = (P.T @ (A @ P)).toarray()
        got = galerkin_product(A, P)
        assert got.shape == want.shape and got.nnz < want.size / 4  # sparse, not dense
        assert np.abs(got.toarray() - want).max() <= 1e-12 * np.abs(want).max()
        plain = P.copy()  # no aggregation attached: the two sparse products themselves
        assert getattr(plain, "aggregation", None) is None
        np.testing.assert_array_equal(galerkin_product(A, plain).toarray(), want)
        scrambled = A.tocoo().tocsr()[np.arange(A.shape[0])[::-1]][:, ::-1]  # not block layout
        assert np.abs(galerkin_product(scrambled, P).toarray()
                      - (P.T @ (scrambled @ P)).toarray()).max() <= 1e-12 * np.abs(want).max()
