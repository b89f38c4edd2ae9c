"""Field and tracking error of every rigid built-in scene with analytic derivatives.

    python benchmarks/rigid_accuracy.py [--grid3d 50] [--grid2d 200] [--frames 51]

Field error: RMS relative error ||V - V_true|| / ||V_true|| over the band
vertices at t = 0.37. Tracking error: max over particles and frames of
|x - x_true|, relative to the shape's diameter.
"""

import argparse
import time

import numpy as np

from isotrack import Tracker, scenes


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--grid3d", type=int, default=50)
    p.add_argument("--grid2d", type=int, default=200)
    p.add_argument("--frames", type=int, default=51)
    p.add_argument("--particles", type=int, default=200)
    a = p.parse_args()
    print(f"{'scene':28s} {'grid':>6s} {'field err':>10s} {'track err':>10s} {'alive':>7s} "
          f"{'s/frame':>8s}")
    for name in scenes.names():
        if not name.startswith(("ellipse-", "ellipsoid-")):
            continue
        d = 2 if name.startswith("ellipse-") else 3
        sc = scenes.get(name, grid=a.grid2d if d == 2 else a.grid3d, frames=a.frames)
        if not sc.rigid:
            continue
        tr = Tracker(sc.levelset, sc.grid)
        f = tr.field(0.37)
        V = sc.velocity(f.points, 0.37)
        ferr = np.linalg.norm(f.vertex_values - V) / np.linalg.norm(V)
        t0 = time.perf_counter()
        res = tr.track(sc.seeds(a.particles))
        wall = (time.perf_counter() - t0) / a.frames
        truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
        terr = np.abs(res.positions - truth).max() / sc.size
        print(f"{name:28s} {sc.grid.shape[0]:>6d} {ferr:10.1e} {terr:10.1e} "
              f"{res.alive[-1].mean():7.0%} {wall:8.3f}")


if __name__ == "__main__":
    main()
