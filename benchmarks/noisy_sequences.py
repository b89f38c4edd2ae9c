"""Re-distanced sequences: the paper's exact normal constraint against normal_smoothing.

    python benchmarks/noisy_sequences.py

1. A rotating, translating ellipse given as fast-marching distances of each
   frame (150^2, 21 frames): mean end error / diameter per normal_smoothing.
2. A translating circle as fast-marching distances (100^2): RMS relative
   field error, with and without treating its rotation as a symmetry.
"""

import numpy as np
import skfmm

from isotrack import Grid, SampledLevelSet, Tracker
from isotrack.scenes.advected import fast_marched_scene


def ellipse(n=150, frames=21):
    sc = fast_marched_scene(grid=n, frames=frames)
    seeds = sc.seeds(40)
    print(f"rotating ellipse, fast-marching frames, {n}^2, {frames} frames")
    for ns in (None, 0.1, 0.2, 0.4):
        r = Tracker(sc.levelset, normal_smoothing=ns).track(seeds)
        e = np.linalg.norm(r.positions[-1] - sc.truth(r.positions[0], 1.0), axis=1) / sc.size
        print(f"  normal_smoothing={ns}: mean end error {e.mean():.4f}, max {e.max():.4f}")


def circle(n=100):
    grid = Grid((n, n), (0, 0), (1, 1))
    X, Y = grid.meshgrid()
    times = np.arange(11.0)
    v = np.array([0.01, 0.005])
    vals = np.stack([skfmm.distance(np.hypot(X - 0.4 - v[0] * t, Y - 0.45 - v[1] * t) - 0.2,
                                    dx=grid.spacing) for t in times])
    ls = SampledLevelSet(vals, times, grid)
    print("translating circle, fast-marching frames, 100^2")
    for ns, rt in ((None, 1e-3), (0.3, 1e-3), (0.3, 0.05)):
        f = Tracker(ls, normal_smoothing=ns, symmetry_rtol=rt).field(5.0)
        e = np.sqrt(np.mean(np.sum((f.vertex_values - v) ** 2, axis=1))) / np.linalg.norm(v)
        print(f"  normal_smoothing={ns}, symmetry_rtol={rt}: RMS field error {e:.3f}")


if __name__ == "__main__":
    ellipse()
    circle()
