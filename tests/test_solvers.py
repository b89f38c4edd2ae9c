"""Solvers of the reduced system: agreement, least norm, and convergence rates."""

import numpy as np
import pytest

from isotrack import Tracker, scenes
from isotrack.core.killing import (
    aggregate_killing_basis,
    killing_fields,
    normal_component,
    reduced_system,
    stencil_blocks,
    tangent_basis,
)
from isotrack.core.solvers import solve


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
    P = aggregate_killing_basis(band, Z, size=size)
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
        P = aggregate_killing_basis(band, Z, size=6)
        for s in its:
            _, info = solve(A, b, solver=s, block=1, coarse=P, rtol=1e-10)
            assert info.converged
            its[s].append(info.iterations)
    assert its["pcg"][1] > 1.6 * its["pcg"][0], its
    assert its["auto"][1] < 1.25 * its["auto"][0], its
    assert its["auto"][1] < its["pcg"][1] / 5, its


def test_rigid_frame_is_solved_by_the_coarse_correction():
    sc = scenes.get("ellipsoid-rotate-translate", grid=40, frames=3)
    f = Tracker(sc.levelset, sc.grid).field(0.4)
    # the coarse space holds every rigid motion and its factorisation is not shifted
    # (no symmetry): the starting guess is already the solution
    assert f.info.iterations == 0
    V = sc.velocity(f.points, 0.4)
    assert np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V) < 1e-9


def test_unknown_solver():
    band, Z, A, b = _system("ellipse-shear", 60)
    with pytest.raises(ValueError, match="solver must be one of"):
        solve(A, b, solver="lu")
