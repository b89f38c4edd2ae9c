"""Spin kept through (nearly) symmetric frames: before (least norm) and after (continuity).

    python benchmarks/spin_through_symmetry.py [--repeat 3] [--only ellipse,spheroid,bar]
    python benchmarks/spin_through_symmetry.py --cost

``--cost``: what the continuity costs, per frame: ``Tracker.field`` with and
without the per-frame summary, timed in pairs frame by frame (two passes over
the frames; the median of the paired differences), and the second pass
(:func:`isotrack.core.continuity.carry_stream` over the fields; median of three).

For each spin scene, tracks seeds with ``temporal_symmetry=False`` (the
paper's least-norm fields) and ``True`` and prints: the tracked points' total
rotation about the spin axis relative to the truth's, their angular velocity
over the two steps around the round frame relative to the truth's (bar: the
rotation over the straight phase), the largest distance to the truth over the
sequence (/ shape size), and the time per frame (median of ``--repeat`` runs,
each a whole ``track``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from isotrack import Tracker, scenes
from isotrack.scenes.affine import AXIS
from isotrack.scenes.spin import BAR_STRAIGHT_UNTIL, ROUND_AT

X = np.array([1.0, 0.0, 0.0])
CASES = {  # key: (scene, grid, frames, spin axis (None: 2D), seeds, Tracker options)
    "ellipse": ("ellipse-spin-round", 128, 51, None, 60, {}),
    "spheroid": ("ellipsoid-spin-spheroid", 48, 51, AXIS, 60, {}),
    "spheroid-36": ("ellipsoid-spin-spheroid", 36, 26, AXIS, 60, {}),
    "bar": ("bar-spin", 60, 26, X, 200, {}),
    "bar-0.3": ("bar-spin", 60, 26, X, 200, {"weak_rtol": 0.3}),
    "sphere-spin": ("sphere-spin", 32, 11, AXIS, 40, {}),
}


def angles(P, axis):
    y = P - 0.5
    if axis is None:
        a = np.arctan2(y[..., 1], y[..., 0])
    else:
        ax = axis / np.linalg.norm(axis)
        u = np.cross(ax, [1.0, 0.0, 0.0] if abs(ax[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        a = np.arctan2(y @ np.cross(ax, u), y @ u)
    return np.unwrap(a, axis=0)


def figures(sc, res, axis):
    P = res.positions
    truth = np.stack([sc.truth(P[0], t) for t in sc.times])
    a, b = angles(P, axis), angles(truth, axis)
    total = (a[-1] - a[0]).mean() / (b[-1] - b[0]).mean()
    if sc.name == "bar-spin":
        k = int(np.searchsorted(sc.times, BAR_STRAIGHT_UNTIL + 1e-9)) - 1
        local = (a[k] - a[0]).mean() / (b[k] - b[0]).mean()
    else:
        k = int(np.argmin(np.abs(sc.times - ROUND_AT)))
        ra = np.diff(a.mean(axis=1)) / np.diff(sc.times)
        rb = np.diff(b.mean(axis=1)) / np.diff(sc.times)
        local = float((ra[k - 1:k + 1] / rb[k - 1:k + 1]).min()) if abs(rb[k]) > 0 else np.nan
    err = np.linalg.norm(P - truth, axis=2).max() / sc.size
    return total, local, err


COST = [("ellipse-spin-round", 128, 51), ("ellipsoid-spin-spheroid", 48, 26),
        ("ellipse-rotate", 200, 21), ("ellipsoid-rotate", 75, 11), ("bar-spin", 60, 11)]


def cost():
    from isotrack.core.continuity import carry_stream

    for name, grid, frames in COST:
        sc = scenes.get(name, grid=grid, frames=frames)
        on = Tracker(sc.levelset, sc.grid)
        off = Tracker(sc.levelset, sc.grid, temporal_symmetry=False)
        on.field(sc.times[0])
        off.field(sc.times[0])
        t_on, t_off, raw = [], [], []
        for rep in range(2):
            for t in sc.times:
                a = time.perf_counter()
                f = on.field(t)
                b = time.perf_counter()
                off.field(t)
                t_on.append(b - a)
                t_off.append(time.perf_counter() - b)
                if rep == 0:
                    raw.append(f)
        passes = []
        for _ in range(3):
            a = time.perf_counter()
            list(carry_stream(iter(raw), sc.grid))
            passes.append(time.perf_counter() - a)
        weak = sum(f.modes.has_weak for f in raw)
        diff = np.median(np.array(t_on) - np.array(t_off))
        print(f"{name} {grid} ({frames} frames, {weak} weak): field {np.median(t_off):.4f} s, "
              f"summary +{diff * 1e3:.1f} ms, pass {np.median(passes) / frames * 1e3:.2f} ms "
              "per frame", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", default="ellipse,spheroid,bar,bar-0.3,sphere-spin")
    ap.add_argument("--cost", action="store_true", help="time the continuity per frame")
    args = ap.parse_args(argv)
    if args.cost:
        return cost()
    print(f"{'case':12s} {'continuity':10s} {'rotation':>9s} {'at round':>9s} "
          f"{'max err':>8s} {'s/frame':>8s}")
    for key in args.only.split(","):
        name, grid, frames, axis, n, opts = CASES[key]
        sc = scenes.get(name, grid=grid, frames=frames)
        seeds = sc.seeds(n)
        for on in (False, True):
            tr = Tracker(sc.levelset, sc.grid, temporal_symmetry=on, **opts)
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                res = tr.track(seeds)
                times.append((time.perf_counter() - t0) / frames)
            total, local, err = figures(sc, res, axis)
            print(f"{key:12s} {str(on):10s} {total:9.4f} {local:9.3f} {err:8.4f} "
                  f"{np.median(times):8.4f}", flush=True)


if __name__ == "__main__":
    main()
