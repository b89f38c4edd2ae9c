"""Field error with finite differences only, under refinement, and the reduced-system kernel.

    python benchmarks/fd_convergence.py

Rotating ellipsoid sampled on 50^3, 70^3, 90^3 with three frames 1e-3 apart
(FD in space and time): RMS relative field error and the fitted order.
Then the time to build Z^T K Z at 75^3: the compiled kernel that forms the stencil
blocks itself (band_system) against the numpy path through stored blocks.
"""

import time

import numpy as np

from isotrack import Tracker, scenes
from isotrack.core.killing import (
    band_system,
    normal_component,
    reduced_system,
    stencil_blocks,
    tangent_basis,
)

t, delta = 0.3, 1e-3
hs, errs = [], []
for n in (50, 70, 90):
    sc = scenes.get("ellipsoid-rotate", grid=n, frames=3)
    seq = sc.levelset.sample(sc.grid, np.array([t - delta, t, t + delta]))
    f = Tracker(seq, sc.grid).field(t)
    V = sc.velocity(f.points, t)
    errs.append(np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V))
    hs.append(sc.grid.spacing[0])
    print(f"{n}^3: field error {errs[-1]:.3e}")
print(f"observed order {np.polyfit(np.log(hs), np.log(errs), 1)[0]:.2f}")

sc = scenes.get("ellipsoid-shear", grid=75, frames=3)
band = Tracker(sc.levelset, sc.grid).band(0.3)
normals = band.grad / np.linalg.norm(band.grad, axis=1, keepdims=True)
Z, w = tangent_basis(normals), normal_component(band.grad, band.dt)
band_system(band, Z, w)  # compile (or load) the kernels once
t0 = time.perf_counter()
band_system(band, Z, w)
t1 = time.perf_counter()
reduced_system(*stencil_blocks(band), Z, w)
t2 = time.perf_counter()
print(f"Z^T K Z at 75^3 ({band.n_vertices} vertices): numba, blocks formed in the kernel "
      f"{t1 - t0:.3f} s; numpy, stored blocks {t2 - t1:.3f} s")
