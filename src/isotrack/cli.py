"""The ``isotrack`` command line: a thin layer over the public API (DESIGN.md).

Every command exits 0 on success; bad input exits 2 with one line naming
the input and what is wrong, without a traceback and without writing output.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .errors import InputError

DEMO_SCENE = "ellipsoid-rotate-translate"


def _positive_int(s):
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {s}")
    return v


def _positive_float(s):
    v = float(s)
    if not np.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {s}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="isotrack", description="Track points on moving implicit "
                                "surfaces with approximate Killing vector fields.")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="the main job on a built-in scene: track, plot, summarise")
    d.add_argument("scene", nargs="?", default=DEMO_SCENE, help=f"default {DEMO_SCENE}")
    d.add_argument("--out", default="demo-out", help="output directory (default demo-out)")
    d.add_argument("--grid", type=_positive_int, default=None,
                   help="vertices per axis (default 50 in 3D, 200 in 2D)")
    d.add_argument("--frames", type=_positive_int, default=51)
    d.add_argument("--particles", type=_positive_int, default=300)

    sub.add_parser("scenes", help="list the built-in scenes")

    m = sub.add_parser("make-scene", help="sample a built-in scene on a grid as a sequence file")
    m.add_argument("scene")
    m.add_argument("--grid", type=_positive_int, default=None, help="vertices per axis")
    m.add_argument("--frames", type=_positive_int, default=51)
    m.add_argument("--out", required=True, help="sequence .npz to write")
    m.add_argument("--exact-derivatives", action="store_true",
                   help="also store the exact gradients and time derivatives")

    t = sub.add_parser("track", help="track seeds through a sequence file")
    t.add_argument("sequence", help="sequence .npz (values, times, origin, spacing)")
    t.add_argument("--seeds", required=True,
                   help="points .npy/.txt/.csv of shape (P, d), or a number of seeds to "
                        "spread over the first surface")
    t.add_argument("--out", required=True, help="trajectories .npz to write")
    t.add_argument("--eps", type=_positive_float, default=3 / 64,
                   help="band half-width in domain units (default 3/64)")
    t.add_argument("--solver", default="auto", choices=("auto", "pcg", "cg"))
    t.add_argument("--rtol", type=_positive_float, default=1e-10)
    t.add_argument("--quiet", action="store_true", help="print nothing on success")
    return p


# ------------------------------------------------------------------ commands
def _cmd_scenes(args) -> int:
    from . import scenes

    for name, text in scenes.describe():
        print(f"{name:28s} {text}")
    return 0


def _cmd_make_scene(args) -> int:
    from . import scenes

    sc = scenes.get(args.scene, grid=args.grid, frames=max(args.frames, 2))
    seq = sc.levelset.sample(sc.grid, sc.times, exact_derivatives=args.exact_derivatives)
    seq.save(args.out)
    print(f"wrote {args.out}: {sc.name}, {len(sc.times)} frames on a {sc.grid.shape} grid")
    return 0


def _seeds_arg(value, ls, seq_path):
    """Seeds from a file, or a number of seeds spread over the first surface of ``ls``."""
    from .io import load_seeds
    from .seeding import surface_points

    if value.isdigit():
        try:
            return surface_points(ls, ls.grid, ls.times[0], int(value))
        except InputError as e:
            raise InputError(f"{seq_path}: {e}") from None
    return load_seeds(value, ls.dim)


def _progress(quiet):
    if quiet or not sys.stderr.isatty():
        return None
    start = time.perf_counter()

    def show(k, n, alive):
        el = time.perf_counter() - start
        print(f"\rframe {k + 1}/{n}  {el / (k + 1):.2f} s/frame  alive {alive}", end="",
              file=sys.stderr, flush=True)
        if k + 1 == n:
            print(file=sys.stderr)

    return show


def _cmd_track(args) -> int:
    from .io import load_sequence
    from .tracker import Tracker

    ls = load_sequence(args.sequence)
    seeds = _seeds_arg(args.seeds, ls, args.sequence)
    try:
        tr = Tracker(ls, eps=args.eps, solver=args.solver, rtol=args.rtol)
        res = tr.track(seeds, progress=_progress(args.quiet))
    except InputError as e:
        raise InputError(f"{args.sequence}: {e}") from None
    res.save(args.out)
    if not args.quiet:
        print(res.summary())
        print(f"wrote {args.out}")
    return 0


def _cmd_demo(args) -> int:
    from . import scenes
    from .plot import plot_tracks
    from .tracker import Tracker

    dim = 2 if args.scene.startswith("ellipse-") else 3
    grid = args.grid or (200 if dim == 2 else 50)
    sc = scenes.get(args.scene, grid=grid, frames=max(args.frames, 2))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"scene {sc.name}: {sc.description}")
    print(f"grid {sc.grid.shape}, {len(sc.times)} frames, {args.particles} particles, "
          f"eps = 3/64")
    tr = Tracker(sc.levelset, sc.grid)
    t0 = time.perf_counter()
    res = tr.track(sc.seeds(args.particles), sc.times, progress=_progress(False))
    wall = time.perf_counter() - t0
    print(res.summary())
    print(f"wall time {wall:.1f} s ({wall / len(sc.times):.3f} s per frame)")
    x0 = res.positions[0]
    paths = [sc.truth(x0, t) for t in sc.times]
    truth = np.stack(paths) if all(p is not None for p in paths) else None
    if paths[-1] is not None:
        err = np.linalg.norm(res.positions[-1] - paths[-1], axis=1) / sc.size
        kind = "the exact rigid motion" if sc.rigid else "the reference motion"
        print(f"tracking error at the last frame vs {kind}: mean {err.mean():.2e}, "
              f"max {err.max():.2e} of the shape's diameter")
    res.save(out / "tracks.npz")
    plot_tracks(res, out / "tracks.png", levelset=sc.levelset, grid=sc.grid,
                field=tr.field(sc.times[0]) if dim == 2 else None, truth=truth,
                title=f"{sc.name}: {res.positions.shape[1]} particles")
    print(f"wrote {out / 'tracks.npz'} and {out / 'tracks.png'}")
    return 0


COMMANDS = {"demo": _cmd_demo, "scenes": _cmd_scenes, "make-scene": _cmd_make_scene,
            "track": _cmd_track}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except InputError as e:
        print(f"isotrack: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:
        print(f"isotrack: error: {type(e).__name__}: {e}" if isinstance(e, OSError)
              else f"isotrack: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("isotrack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
