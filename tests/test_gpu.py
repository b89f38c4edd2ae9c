"""The array-module (GPU) backend: the same reduced system and solution as the CPU path.

Everything runs with the numpy modules here; the CuPy comparison runs only
where CuPy imports and sees a CUDA device.
"""

import sys
import types
from functools import cache

import numpy as np
import pytest

from isotrack import scenes
from isotrack.core.errors import InputError
from isotrack.core.gpu import _block_jacobi_xp, array_modules, reduced_system_xp, solve_xp
from isotrack.core.grid import Grid
from isotrack.core.killing import (
    lumped_mass,
    normal_component,
    reduced_system,
    soft_constraint_system,
    stencil_blocks,
    tangent_basis,
)
from isotrack.core.levelset import AnalyticLevelSet
from isotrack.core.solvers import block_jacobi, killing_coarse_space, solve
from isotrack.core.tracker import Tracker, _slow_modes, aggregate_size

NP = array_modules("numpy")


def _cupy_device():
    try:
        import cupy

        return cupy.cuda.runtime.getDeviceCount() > 0
    except Exception:
        return False


def _moving_ball(d, n):
    """A translating circle (2D) or sphere (3D): every rotation about its centre is a
    symmetry, so the reduced system has a null space (Theorem 3)."""
    v = np.array([0.3, -0.2, 0.1][:d])
    c0 = np.full(d, 0.5)

    def grad(x, t):
        y = x - c0 - t * v
        return y / np.linalg.norm(y, axis=1)[:, None]

    ls = AnalyticLevelSet(lambda x, t: np.linalg.norm(x - c0 - t * v, axis=1) - 0.25, d,
                          grad=grad, dt=lambda x, t: -grad(x, t) @ v)
    return ls, Grid((n,) * d, (0.0,) * d, (1.0,) * d)


@cache
def _frame(name, grid):
    """Host inputs of one frame, as Tracker.field computes them, at t = 0.3."""
    if name.startswith("ball"):
        ls, g = _moving_ball(int(name[-2]), grid)
    else:
        sc = scenes.get(name, grid=grid, frames=3)
        ls, g = sc.levelset, sc.grid
    band = Tracker(ls, g).band(0.3)
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    Z = tangent_basis(normals)
    w = normal_component(band.grad, band.dt)
    blocks, nbr, present = stencil_blocks(band)
    _, null = _slow_modes(band.points, normals, Z, nbr, present, 1e-3, deflation=False)
    P = killing_coarse_space(band, Z, size=aggregate_size(band.n_vertices, g.dim))
    return band, (blocks, nbr, present, Z, w), P, null


CASES = [("ellipse-rotate", 60), ("ellipsoid-rotate", 24), ("ellipse-shear", 80),
         ("ellipsoid-shear", 24)]


@pytest.mark.parametrize("name,grid", CASES)
def test_reduced_system_equals_the_numpy_reference(name, grid):
    _, args, _, _ = _frame(name, grid)
    A0, b0 = reduced_system(*args)
    A1, b1 = reduced_system_xp(*args, *NP[:2])
    assert A1.shape == A0.shape and A1.has_sorted_indices
    np.testing.assert_array_equal(A1.indptr, A0.indptr)
    np.testing.assert_array_equal(A1.indices, A0.indices)
    assert np.linalg.norm(A1.data - A0.data) <= 1e-14 * np.linalg.norm(A0.data)
    assert np.linalg.norm(b1 - b0) <= 1e-14 * np.linalg.norm(b0)
    assert np.linalg.norm(b0) > 0  # a moving shape: a non-trivial right-hand side


@pytest.mark.parametrize("name,grid", CASES)
def test_solution_equals_solvers_solve(name, grid, monkeypatch):
    """The device's code (run on the host) solves as the host's ``solve`` does, with the
    smoother they share (block-Jacobi: the host's Gauss-Seidel sweeps are sequential)."""
    from isotrack.core.solvers import twolevel

    monkeypatch.setattr(twolevel, "GAUSS_SEIDEL_BLOCKS", ())
    band, args, P, null = _frame(name, grid)
    q = args[3].shape[2]
    A, b = reduced_system(*args)
    x0, info0 = solve(A, b, solver="auto", coarse=P, null_space=null, block=q, rtol=1e-10)
    x1, info1 = solve_xp(*reduced_system_xp(*args, *NP[:2]), P=P, null_space=null, block=q,
                         rtol=1e-10, xp=NP[0], xsp=NP[1], xla=NP[2])
    assert isinstance(x1, np.ndarray) and x1.shape == (band.n_vertices * q,)
    assert info1.method == "auto-numpy" and info1.converged
    assert info1.residual < 1e-10
    assert np.linalg.norm(b - A @ x1) <= 1e-10 * np.linalg.norm(b)  # the true residual
    assert abs(info1.iterations - info0.iterations) <= 1
    assert np.linalg.norm(x1 - x0) <= 1e-8 * np.linalg.norm(x0)


@pytest.mark.parametrize("d,grid", [(2, 60), (3, 24)])
def test_null_space_is_projected_out(d, grid):
    band, args, P, null = _frame(f"ball{d}d", grid)
    q = d - 1
    assert null.shape[1] == (1 if d == 2 else 3)  # the rotations about the centre
    A, b = reduced_system_xp(*args, *NP[:2])
    assert np.linalg.norm(A @ null) <= 1e-8 * abs(A).max() * np.sqrt(null.size)
    kw = dict(P=P, block=q, rtol=1e-10, xp=NP[0], xsp=NP[1], xla=NP[2])
    x, info = solve_xp(A, b, null_space=null, **kw)
    assert info.converged
    assert np.abs(null.T @ x).max() <= 1e-12 * np.linalg.norm(x)
    # without the null space the iterate keeps a component along it; removing it gives
    # the same least-norm solution
    y, _ = solve_xp(A, b, null_space=None, **kw)
    assert np.abs(null.T @ y).max() > 1e-9 * np.linalg.norm(y)
    y -= null @ (null.T @ y)
    assert np.linalg.norm(y - x) <= 1e-6 * np.linalg.norm(x)
    x0, _ = solve(A, b, solver="auto", coarse=P, null_space=null, block=q, rtol=1e-10)
    assert np.linalg.norm(x - x0) <= 1e-8 * np.linalg.norm(x0)


@pytest.mark.parametrize("q", [1, 2, 3])
def test_block_jacobi_equals_the_host_smoother(q, rng):
    band, args, _, _ = _frame("ellipsoid-shear", 24)
    if q == 3:  # full fields: the soft-constraint system of 3 x 3 blocks
        normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
        A, _ = soft_constraint_system(*args[:3], normals, -band.dt, lumped_mass(band), 40.0)
    elif q == 2:
        A, _ = reduced_system(*args)
    else:
        A, _ = reduced_system(*_frame("ellipse-shear", 80)[1])
    r = rng.standard_normal(A.shape[0])
    want = block_jacobi(A, q)(r)
    got = _block_jacobi_xp(A, q, np)(r)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14 * np.abs(want).max())


def test_zero_right_hand_side_and_no_coarse_space():
    _, args, P, _ = _frame("ellipse-shear", 80)
    A, b = reduced_system_xp(*args, *NP[:2])
    x, info = solve_xp(A, np.zeros_like(b), P=P, null_space=None, block=1, rtol=1e-10,
                       xp=NP[0], xsp=NP[1], xla=NP[2])
    assert info.iterations == 0 and info.converged and not x.any()
    x, info = solve_xp(A, b, P=None, null_space=None, block=1, rtol=1e-8,
                       xp=NP[0], xsp=NP[1], xla=NP[2])
    assert info.method == "pcg-numpy" and info.converged
    assert np.linalg.norm(b - A @ x) <= 1e-7 * np.linalg.norm(b)


def test_cupy_missing_is_an_input_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "cupy", None)  # `import cupy` now fails
    with pytest.raises(InputError, match=r"backend='cupy' needs CuPy.*cupy is not installed"):
        array_modules("cupy")


def test_cupy_without_a_device_is_an_input_error(monkeypatch):
    fake = types.ModuleType("cupy")
    fake.cuda = types.SimpleNamespace(runtime=types.SimpleNamespace(getDeviceCount=lambda: 0))
    monkeypatch.setitem(sys.modules, "cupy", fake)
    with pytest.raises(InputError, match=r"backend='cupy'.*no CUDA device") as e:
        array_modules("cupy")
    assert "\n" not in str(e.value)

    def no_driver():
        raise RuntimeError("cudaErrorNoDevice: no CUDA-capable device is detected")

    fake.cuda.runtime.getDeviceCount = no_driver
    with pytest.raises(InputError, match=r"no CUDA device could be used \(cudaErrorNoDevice"):
        array_modules("cupy")


def test_unknown_backend():
    with pytest.raises(InputError, match="backend must be one of"):
        array_modules("torch")


@pytest.mark.skipif(not _cupy_device(), reason="needs CuPy and a CUDA device")
@pytest.mark.parametrize("name,grid", [("ellipse-shear", 80), ("ellipsoid-shear", 24),
                                       ("ball3d", 24)])
def test_cupy_equals_numpy(name, grid):
    _, args, P, null = _frame(name, grid)
    q = args[3].shape[2]
    xp, xsp, xla = array_modules("cupy")
    A, b = reduced_system_xp(*args, xp, xsp)
    A0, b0 = reduced_system_xp(*args, *NP[:2])
    assert np.linalg.norm(A.data.get() - A0.data) <= 1e-12 * np.linalg.norm(A0.data)
    np.testing.assert_array_equal(A.indices.get(), A0.indices)
    assert np.linalg.norm(b.get() - b0) <= 1e-12 * np.linalg.norm(b0)
    x, info = solve_xp(A, b, P=P, null_space=null, block=q, rtol=1e-10, xp=xp, xsp=xsp, xla=xla)
    x0, info0 = solve_xp(A0, b0, P=P, null_space=null, block=q, rtol=1e-10,
                         xp=NP[0], xsp=NP[1], xla=NP[2])
    assert isinstance(x, np.ndarray)
    assert info.method == "auto-cupy" and info.converged
    assert np.linalg.norm(x - x0) <= 1e-6 * np.linalg.norm(x0)


# ------------------------------------------------------ Tracker(backend="cupy")
def _numpy_as_cupy(monkeypatch):
    """Let backend='cupy' run through its code path on the numpy modules."""
    import isotrack.core.gpu as gpu

    real = gpu.array_modules
    monkeypatch.setattr(gpu, "array_modules",
                        lambda backend: real("numpy") if backend == "cupy" else real(backend))


@pytest.mark.parametrize("name,grid", [("ellipse-shear", 80), ("ellipsoid-rotate", 24)])
def test_tracker_backend_wiring_gives_the_cpu_field(monkeypatch, name, grid):
    _numpy_as_cupy(monkeypatch)
    sc = scenes.get(name, grid=grid, frames=3)
    eps = 0.1 if sc.dim == 3 else 3 / 64
    f_gpu = Tracker(sc.levelset, sc.grid, eps=eps, backend="cupy").field(0.3)
    f_cpu = Tracker(sc.levelset, sc.grid, eps=eps).field(0.3)
    assert f_gpu.info.method == "auto-numpy" and f_gpu.info.converged
    V, W = f_gpu.vertex_values, f_cpu.vertex_values
    assert np.linalg.norm(V - W) <= 1e-8 * np.linalg.norm(W)


@pytest.mark.parametrize("name,grid", [("ellipse-rotate", 80), ("ellipsoid-rotate", 24)])
def test_tracker_backend_wiring_on_values_only_data(monkeypatch, name, grid):
    """Sampled data take the robust constraint (penalised solves in shared blocks)
    through the device's code too, and give the host's field to within a tenth of
    its own error against the exact motion (measured 0.04 and 0.01). Not to
    round-off: the device smooths by block-Jacobi where the host takes Gauss-Seidel,
    and each stops at the solver's tolerance (1e-4 on sampled data)."""
    _numpy_as_cupy(monkeypatch)
    sc = scenes.get(name, grid=grid, frames=9)
    ls = sc.levelset.sample(sc.grid, sc.times)
    t = sc.times[4]
    f_gpu = Tracker(ls, backend="cupy").field(t)
    f_cpu = Tracker(ls).field(t)
    assert f_gpu.info.method == "auto-numpy" and f_gpu.info.converged
    V, W = f_gpu.vertex_values, f_cpu.vertex_values
    exact = sc.velocity(f_cpu.band.points, t)
    assert np.abs(V - W).max() <= 0.1 * np.abs(W - exact).max()


def test_device_block_matrix_rewrites_the_diagonal_in_place():
    """The penalised stiffness sent once: rewriting its diagonal blocks on the device
    gives the matrix of the next penalty, entry for entry."""
    from isotrack.core.gpu import DeviceBlockMatrix
    from isotrack.core.killing import band_stiffness
    from isotrack.core.robust import Penalised

    band = _frame("ellipsoid-rotate", 24)[0]
    normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
    K, _, _ = band_stiffness(band)
    pen = Penalised(K, normals)
    w = np.random.default_rng(1).uniform(0.5, 2.0, band.n_vertices)
    dev = DeviceBlockMatrix(pen(w), NP)
    first = dev.matrix.toarray()
    np.testing.assert_array_equal(first, pen(w).toarray())
    got = dev.update(pen(4.0 * w)).toarray()  # (the same block rows, rewritten)
    np.testing.assert_array_equal(got, pen(4.0 * w).toarray())
    assert np.abs(got - first).max() > 0


def test_values_only_field_sends_its_stiffness_once(monkeypatch):
    """The robust constraint's reweighted solves on the device share one transfer of
    the stiffness and one preconditioner: one conversion of its block rows a frame
    (three before, one a solve)."""
    from isotrack.core.solvers import blocks

    _numpy_as_cupy(monkeypatch)
    sc = scenes.get("ellipsoid-rotate", grid=24, frames=9)
    ls = sc.levelset.sample(sc.grid, sc.times)
    tracker = Tracker(ls, backend="cupy")
    calls, real = [], blocks.BlockOperator.tocsr
    monkeypatch.setattr(blocks.BlockOperator, "tocsr", lambda A: calls.append(1) or real(A))
    f = tracker.field(sc.times[4])
    assert f.info.method == "auto-numpy" and f.info.converged
    assert len(calls) == 1


def test_the_prepared_gpu_check_runs_here(tmp_path):
    """benchmarks/gpu_check.py, which a session lent a GPU runs in one call, kept
    working: its dry run (the device code on the numpy modules) on a small grid
    writes both reports, with fields and a whole track by each backend that agree
    to the solver's tolerance, and puts the module functions back."""
    import importlib.util
    import json
    from pathlib import Path

    import isotrack.core.gpu as gpu

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"
    spec = importlib.util.spec_from_file_location("gpu_check", path)
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    real = gpu.array_modules
    code = check.main(["--dry-run", "--grids", "16", "--frames", "1", "--track-grids", "16",
                       "--track-frames", "5", "--seeds", "20", "--no-tests",
                       "--out", str(tmp_path)])
    assert code == 0 and gpu.array_modules is real
    got = json.loads((tmp_path / "gpu_check.json").read_text())
    r = got["grids"]["16"]
    assert got["dry_run"] and not got["failed"]
    assert r["cupy"]["method"] == "auto-numpy" and r["numpy"]["method"] == "auto"
    assert r["max_rel_difference"] < 1e-3
    assert r["track"]["numpy"]["frames"] == r["track"]["cupy"]["frames"] == 5
    assert "whole tracks" in (tmp_path / "gpu_check.txt").read_text()


def test_tracker_backend_cupy_errors(monkeypatch):
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    monkeypatch.setitem(sys.modules, "cupy", None)
    with pytest.raises(InputError, match="backend='cupy' needs CuPy"):
        Tracker(sc.levelset, sc.grid, backend="cupy")
    with pytest.raises(ValueError, match="solver 'auto' or 'pcg'"):
        Tracker(sc.levelset, sc.grid, backend="cupy", solver="cg")
    with pytest.raises(ValueError, match="backend must be"):
        Tracker(sc.levelset, sc.grid, backend="torch")
