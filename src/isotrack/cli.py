"""The ``isotrack`` command line: a thin layer over the public API (docs/cli.md).

Every command exits 0 on success; bad input exits 2 with one line naming
the input and what is wrong, without a traceback and without writing output.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from .core.errors import InputError

DEMO_SCENE = "ellipsoid-rotate-translate"


def _positive_int(s):
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {s}")
    return v


def _non_negative_int(s):
    v = int(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {s}")
    return v


def _positive_float(s):
    v = float(s)
    if not np.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {s}")
    return v


def _fraction(s):
    v = float(s)
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"must be a number between 0 and 1, got {s}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="isotrack", description="Track points on moving implicit "
                                "surfaces with approximate Killing vector fields.")
    p.add_argument("--version", action="version", version=f"isotrack {__version__}",
                   help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="the main job on a built-in scene: track, plot, summarise")
    d.add_argument("scene", nargs="?", default=DEMO_SCENE, help=f"default {DEMO_SCENE}")
    d.add_argument("--out", default="demo-out", help="output directory (default demo-out)")
    d.add_argument("--grid", type=_positive_int, default=None,
                   help="vertices per axis (default 50 in 3D, 200 in 2D)")
    d.add_argument("--frames", type=_positive_int, default=51,
                   help="frames over t in [0, 1] (default 51)")
    d.add_argument("--particles", type=_positive_int, default=300,
                   help="particles spread over the first surface (default 300)")

    sub.add_parser("scenes", help="list the built-in scenes")

    m = sub.add_parser("make-scene", help="sample a built-in scene, a mesh under a motion or a "
                       "cell of a label time-lapse on a grid as a sequence file")
    m.add_argument("scene", nargs="?", default=None,
                   help="a built-in scene (see `isotrack scenes`); or give --mesh or --labels")
    m.add_argument("--mesh", default=None, metavar="FILE",
                   help="a closed triangle mesh (.obj/.ply/.off/.stl) to move by --motion")
    m.add_argument("--motion", default="rotate",
                   choices=("rotate", "translate", "shear", "dilate", "squash", "bend"),
                   help="the motion of --mesh over t in [0, 1] (default rotate, 1 radian)")
    m.add_argument("--labels", default=None, metavar="FILE",
                   help="a label time-lapse (T, H, W): a multi-page .tif/.tiff stack, a .zarr "
                        "array, .npz ('labels') or .npy; one cell's signed distance")
    m.add_argument("--through-divisions", default="stop", choices=("stop", "larger"),
                   help="with --labels, where the cell divides or merges: stop with an error "
                        "naming the frames and ids (default), or follow the larger part "
                        "with a warning")
    m.add_argument("--cell", type=_positive_int, default=None, metavar="ID",
                   help="the cell's label id in --frame (with --labels)")
    m.add_argument("--frame", type=int, default=0, help="the frame --cell refers to (default 0)")
    m.add_argument("--grid", type=_positive_int, default=None,
                   help="vertices per axis (default: the scene's; 64 for --mesh)")
    m.add_argument("--frames", type=_positive_int, default=51,
                   help="frames (default 51; --labels: the file's)")
    m.add_argument("--out", required=True, help="sequence .npz or .zarr store to write")
    m.add_argument("--exact-derivatives", action="store_true",
                   help="also store the exact gradients and time derivatives")

    t = sub.add_parser("track", help="track seeds through a sequence file")
    t.add_argument("sequence", help="sequence .npz (values, times, origin, spacing) or .zarr store")
    t.add_argument("--seeds", required=True,
                   help="points .npy/.txt/.csv of shape (P, d), a mesh .obj/.ply/.off/.stl "
                        "(its vertices), or a number of seeds to spread over the first surface")
    t.add_argument("--out", required=True, help="trajectories .npz to write")
    t.add_argument("--eps", type=_positive_float, default=None,
                   help="band half-width in domain units (default 3/64 of the box's longest "
                        "side, at least two grid cells and in 3D at most six)")
    t.add_argument("--mesh-out", default=None, metavar="DIR",
                   help="with mesh seeds: write the moving mesh to DIR, one file per frame "
                        "with the mesh's own faces and UVs plus an XDMF time series (arrays in "
                        "frame.h5), or one USD stage (--mesh-format usd)")
    t.add_argument("--mesh-format", default="ply", choices=("ply", "obj", "usd"),
                   help="file format of --mesh-out (default ply): ply or obj, one file per "
                        "frame plus frame.xdmf; usd, one stage DIR/frames.usd (needs "
                        "isotrack[usd]; seeds that are not a mesh go out as points)")
    t.add_argument("--napari-out", default=None, metavar="CSV",
                   help="also write the tracks as a CSV table napari's Tracks layer reads "
                        "(track_id, t, [z,] y, x; t is the frame index)")
    t.add_argument("--max-seed-distance", type=_positive_float, default=None, metavar="D",
                   help="refuse seeds farther than D (domain units) from the first surface "
                        "instead of projecting them onto it (default: project all, with a "
                        "warning for those more than a grid cell away)")
    t.add_argument("--resume", action="store_true",
                   help="continue the interrupted run whose frames are in OUT's .partial.npz")
    t.add_argument("--solver", default=None, choices=("auto", "deflated", "pcg", "cg"),
                   help="linear solver: auto (two-level preconditioned CG, the default), "
                        "deflated, pcg (block Jacobi) or cg (the paper's plain CG)")
    t.add_argument("--rtol", type=_positive_float, default=None,
                   help="relative residual of the linear solves (default 1e-10 when the "
                        "sequence stores grad and dt, else 1e-4: finite differences in the "
                        "data are far less accurate than that)")
    t.add_argument("--backend", default=None, choices=("numpy", "cupy"),
                   help="where the linear solve runs: this CPU or an NVIDIA GPU (needs CuPy)")
    t.add_argument("--normal-smoothing", type=_positive_float, default=None, metavar="L",
                   help="treat the normal speed as a least-squares fit smoothed over length L "
                        "(domain units) instead of exact: for re-distanced or segmented "
                        "sequences whose time derivative is noisy")
    t.add_argument("--symmetry-rtol", type=_positive_float, default=None, metavar="R",
                   help="treat Killing fields whose normal part is below R of their tangential "
                        "part as symmetries (no spin along them); e.g. 0.05 for near-round "
                        "re-distanced shapes (default 1e-3)")
    t.add_argument("--gradient-order", default=None, choices=("auto", "2", "4"),
                   help="finite-difference gradients of a values-only sequence: 2 (centred, "
                        "one-sided at kinks), 4 (fourth order), or auto (default: one for the "
                        "sequence, the one whose normals fit the motion better; with 2, normals "
                        "filtered over a cell where they fit better, as re-distanced frames do)")
    t.add_argument("--normal-speeds", default=None, choices=("auto", "values", "surface"),
                   help="normal speeds of a values-only sequence: values (differences of the "
                        "values in time), surface (the surface's own displacement along the "
                        "normals: for exact shapes turned into distances by fast marching every "
                        "frame, e.g. a procedural model; not for segmentations) or auto "
                        "(default: surface on re-distanced frames where it fits the motion "
                        "better, values elsewhere)")
    t.add_argument("--no-temporal-symmetry", dest="temporal_symmetry", action="store_false",
                   default=None,
                   help="take every frame's own least-norm field, with no spin along its "
                        "near-symmetries (by default their spin comes from the frames around)")
    t.add_argument("--weak-rtol", type=_fraction, default=None, metavar="R",
                   help="Killing fields whose normal part is below R of their tangential part "
                        "take their spin from the frames around (default 0.05); 0.3 for a "
                        "shape known to spin through its near-round frames, such as a thin "
                        "bar that spins before it bends (with --carry-ends)")
    t.add_argument("--carry-ends", action="store_true", default=None,
                   help="also give near-round frames at the start or end of the sequence "
                        "the spin of the frames on their one side (by default only frames "
                        "with spinning frames on both sides take one: a shape at rest that "
                        "starts to turn shows the same frames as one that was spinning)")
    t.add_argument("--quiet", action="store_true", help="print nothing on success")
    where = t.add_mutually_exclusive_group()
    where.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                       help="solve N frames' fields at once in threads of this process "
                            "(default: one per core for 3D sequences, fewer where they would "
                            "not fit in memory; in 2D the same from 2000 band vertices, "
                            "else 1: smaller frames gain nothing)")
    where.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                       help="solve the frames' fields in a local pool of N processes")
    where.add_argument("--scheduler", type=_scheduler_address, default=None,
                       metavar="tcp://HOST:PORT",
                       help="solve the frames' fields on an existing dask.distributed cluster "
                            "(needs isotrack[dask]; the workers read the sequence file)")

    c = sub.add_parser("convert", help="convert a sequence between .npz and a .zarr store")
    c.add_argument("input", help="sequence .npz or .zarr store")
    c.add_argument("output", help=".zarr store or .npz file to write (the other kind)")

    b = sub.add_parser("bench", help="speed and accuracy: the paper's configuration beside "
                       "isotrack's default")
    b.add_argument("--quick", action="store_true", help="small grids, under 2 minutes")
    b.add_argument("--json", action="store_true", help="print the report as JSON")
    b.add_argument("--grid", type=_grid_list, default=None, metavar="N[,N...]",
                   help="3D grid sizes (default 32,40,50 quick, 50,75,100,150,200 full; "
                        "0 for none)")
    b.add_argument("--grid-2d", type=_grid_list, default=None, metavar="N[,N...]",
                   help="2D grid sizes (default 100 quick, 200 full; 0 for none)")
    b.add_argument("--frames", type=_positive_int, default=None,
                   help="frames per case (default 3 quick, 10 full)")
    b.add_argument("--paper-frames", type=_positive_int, default=None, metavar="K",
                   help="run the slow paper configuration on the first K frames only "
                        "(default all quick, 2 full)")
    b.add_argument("--track-frames", type=_positive_int, default=None, metavar="T",
                   help="frames of the whole-sequence track run (default 3 quick, 50 full)")
    b.add_argument("--workers", type=int, default=None, metavar="N",
                   help="also track the sequence on N processes (default: one per CPU in "
                        "full mode, none in quick mode; 0: none)")
    b.add_argument("--backend", default="numpy", choices=("numpy", "cupy"),
                   help="backend of isotrack's default configuration (cupy: solve on a GPU)")
    b.add_argument("--scene-3d", default="ellipsoid-rotate", help="default ellipsoid-rotate")
    b.add_argument("--scene-2d", default="ellipse-rotate", help="default ellipse-rotate")
    b.add_argument("--out", default=None, help="also write the JSON report to this file")
    b.add_argument("--no-baselines", action="store_true", help="skip the baseline methods")
    b.add_argument("--no-peers", action="store_true", help="skip the peers (other tools)")
    b.add_argument("--user-runs", type=_user_runs, default=None,
                   metavar="SCENE:GRID:FRAMES:SEEDS[,...]|none",
                   help="runs as a user makes them (values-only sequence, then `isotrack "
                        "track` in a fresh process); default the targets' in full mode, "
                        "small ones in quick mode; none: skip them")
    b.add_argument("--user-repeat", type=_positive_int, default=None, metavar="N",
                   help="run each user run's `isotrack track` N times and report the median "
                        "wall time (default 1; a shared machine's runs differ by up to 40 %%)")
    b.add_argument("--user-paper-frames", type=_non_negative_int, default=None, metavar="K",
                   help="frames of the paper configuration timed beside each user run "
                        "(default 1; 0: none; never beside 3D runs finer than 128^3, where "
                        "its band and assembly take tens of GB)")

    pl = sub.add_parser("plot", help="draw trajectories on their sequence: a PNG of one frame, "
                        "a GIF or MP4 of all frames, or a page that plays them in a browser")
    pl.add_argument("trajectories", help="trajectories .npz written by `isotrack track`")
    pl.add_argument("--sequence", required=True, help="the sequence they were tracked on")
    pl.add_argument("--out", default=None, metavar="PNG|HTML",
                    help="picture to write (default: TRAJECTORIES with .png, unless --animate); "
                         "a .html file is one offline page that plays all frames (play/pause, "
                         "time slider, orbit and zoom)")
    pl.add_argument("--texture", default=None, metavar="IMAGE",
                    help="PNG/JPEG for a tracked mesh's UVs (default: the image found beside "
                         "the seed mesh when it was tracked): the textured mesh at t = 0 and at "
                         "the frame, or textured in the page")
    pl.add_argument("--frame", type=int, default=None, metavar="K",
                    help="the frame drawn (default the last; negative counts from the end)")
    pl.add_argument("--animate", default=None, metavar="OUT.gif|OUT.mp4",
                    help="also write an animation of all frames (MP4 needs ffmpeg)")
    pl.add_argument("--fps", type=_positive_float, default=10.0,
                    help="animation frames per second (default 10)")
    pl.add_argument("--no-field", action="store_true",
                    help="2D: skip the field arrows (they cost one solve)")
    pl.add_argument("--quiet", action="store_true", help="print nothing on success")

    r = sub.add_parser("reproduce", help="the paper's section-5 experiments: report.md, one "
                       "PNG per figure and metrics.json")
    r.add_argument("--out", required=True, help="output directory (created if missing)")
    r.add_argument("--quick", action="store_true",
                   help="coarse grids and fewer frames: minutes instead of an hour")
    r.add_argument("--only", default=None, metavar="KEY[,KEY...]",
                   help="run only these experiments (keys: rigid, linear, spot, blob, bar, eps, "
                        "levelset-function, square, table1-space, table1-time, barycenter, mcf, "
                        "topology, real-data)")
    return p


def _scheduler_address(s):
    if not s.startswith(("tcp://", "tls://")) or not s.split("://", 1)[1]:
        raise argparse.ArgumentTypeError(f"must look like tcp://HOST:PORT, got {s!r}")
    return s


def _grid_list(s):
    try:
        vals = [int(v) for v in s.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be grid sizes like 50,75, got {s!r}") from None
    if not vals or any(v < 0 for v in vals):
        raise argparse.ArgumentTypeError(f"must be grid sizes like 50,75, got {s!r}")
    return tuple(v for v in vals if v > 0)


# ------------------------------------------------------------------ commands
def _cmd_scenes(args) -> int:
    from . import scenes

    rows = scenes.describe()
    width = max(len(name) for name, _ in rows)
    for name, text in rows:
        print(f"{name:{width}s}  {text}")
    return 0


def _cmd_make_scene(args) -> int:
    from . import scenes

    given = [x for x in (args.scene, args.mesh, args.labels) if x is not None]
    if len(given) != 1:
        raise InputError("make-scene: give exactly one of a SCENE name, --mesh FILE or "
                         f"--labels FILE (got {len(given)})")
    _check_sequence_out(args.out)
    if args.exact_derivatives and args.scene is None:
        raise InputError("make-scene: --exact-derivatives applies to built-in scenes only "
                         "(a mesh's or a cell's sequence takes finite differences)")
    if args.mesh is not None:
        return _make_scene_mesh(args)
    if args.labels is not None:
        return _make_scene_labels(args)
    sc = scenes.get(args.scene, grid=args.grid, frames=max(args.frames, 2))
    if hasattr(sc.levelset, "sample"):
        seq = sc.levelset.sample(sc.grid, sc.times, exact_derivatives=args.exact_derivatives)
    else:  # scenes that are sampled already (e.g. square-rotate, barycenter, mcf)
        seq = sc.levelset
    seq.exact_motion, note = _scene_motion(sc)
    seq.save(args.out)
    print(f"wrote {args.out}: {sc.name}, {len(sc.times)} frames on a {sc.grid.shape} grid"
          f"{note}")
    return 0


def _scene_motion(sc):
    """``(affine maps or None, note for the 'wrote' line)`` of a scene's exact motion."""
    from .scenes.exact import affine_motion

    x = sc.seeds(4)
    known = [sc.truth(x, t) is not None for t in sc.times]
    if not any(known):
        return None, ""
    if not all(known):
        return None, " (its exact motion is known at some frames only and is not stored)"
    motion = affine_motion(sc)
    if motion is None:
        return None, " (its exact motion is not affine and is not stored)"
    return motion, ", with its exact motion"


def _seeds_arg(value, ls, seq_path):
    """Seeds from a file, or a number of seeds spread over the first surface of ``ls``."""
    from .core.seeding import surface_points
    from .io import load_seeds

    if value.isdigit():
        try:
            return surface_points(ls, ls.grid, ls.times[0], int(value))
        except InputError as e:
            raise InputError(f"{seq_path}: {e}") from None
    return load_seeds(value, ls.dim)


#: Seconds between progress lines where stderr is not a terminal (a log file, a pipe).
PROGRESS_EVERY = 5.0


def _reporter(quiet, text):
    """``show(k, n, *extra)``: progress on stderr, or None when ``quiet``.

    On a terminal one line is rewritten in place; elsewhere (a log, a pipe)
    a line is printed at most every :data:`PROGRESS_EVERY` seconds, so a
    long run shows it is alive without flooding the log. ``text(k, n,
    elapsed, *extra)`` makes the line.
    """
    if quiet:
        return None
    tty = sys.stderr.isatty()
    start = time.perf_counter()
    last = [start]

    def show(k, n, *extra):
        now = time.perf_counter()
        line = text(k, n, now - start, *extra)
        if tty:
            print(f"\r{line}", end="\n" if k + 1 == n else "", file=sys.stderr, flush=True)
        elif now - last[0] >= PROGRESS_EVERY:
            last[0] = now
            print(line, file=sys.stderr, flush=True)

    return show


def _progress(quiet):
    return _reporter(quiet, lambda k, n, el, alive: f"frame {k + 1}/{n}  "
                     f"{el / (k + 1):.2f} s/frame  alive {alive}")


def _gradient_order(text):
    """``--gradient-order``'s value as ``Tracker(gradient_order=)`` takes it (None: not set)."""
    return text if text in (None, "auto") else int(text)


def _choose_ahead(tr):
    """Start the tracker's one-time choice for the sequence (its gradients, time
    derivatives and normals: ``Tracker.sequence_gradient_order``) in a thread; the
    returned ``wait()`` joins it, raising what it raised. The choice is the same
    whenever it is made; made beside the seeds' projection, on a second core, it is off
    the run's critical path (3 s of a 256^3 run's 12 s before its first field)."""
    import threading

    if tr.method != "akvf":  # (the baselines make no choice)
        return lambda: None
    failed = []

    def choose():
        try:
            tr.sequence_gradient_order()
        except BaseException as e:  # re-raised by wait(), in the main thread
            failed.append(e)

    worker = threading.Thread(target=choose, name="isotrack-choice", daemon=True)
    worker.start()

    def wait():
        worker.join()
        if failed:
            raise failed[0]

    return wait


def _cmd_track(args) -> int:
    from .core.tracker import Tracker
    from .io import load_sequence
    from .io.checkpoint import RunCheckpoint

    ls = load_sequence(args.sequence)
    # the library owns the defaults: pass on only what the user set
    options = {k: v for k, v in dict(eps=args.eps, solver=args.solver, rtol=args.rtol,
                                     normal_smoothing=args.normal_smoothing,
                                     symmetry_rtol=args.symmetry_rtol,
                                     backend=args.backend,
                                     temporal_symmetry=args.temporal_symmetry,
                                     weak_rtol=args.weak_rtol,
                                     carry_ends=args.carry_ends,
                                     gradient_order=_gradient_order(args.gradient_order),
                                     normal_speeds=args.normal_speeds).items()
               if v is not None}
    try:
        tr = Tracker(ls, **options)
    except InputError as e:
        raise InputError(f"{args.sequence}: {e}") from None
    ahead = _choose_ahead(tr)  # on another core while the seeds are found
    mesh, seeds, faces = _track_seeds(args, ls)
    run = RunCheckpoint(args.out, seeds, ls.times, options, resume=args.resume)
    if args.threads is not None:
        scheduler = f"threads:{args.threads}" if args.threads > 1 else None
    else:
        scheduler = args.scheduler or args.workers or "auto"
    if args.napari_out is not None:
        _check_out_file(args.napari_out, ".csv", "--napari-out")
    saved = [0 if run.partial is None else len(run.partial.times)]

    def on_frame(k, positions, alive, offsets=None):
        run.write(k, positions, alive, offsets)
        saved[0] = k + 1

    try:
        ahead()
        res = tr.track(seeds, faces=faces, progress=_progress(args.quiet), scheduler=scheduler,
                       on_frame=on_frame, resume=run.partial,
                       max_seed_distance=args.max_seed_distance)
    except InputError as e:
        run.discard()  # a user error would recur on resuming: keep nothing
        raise InputError(f"{args.sequence}: {e}") from None
    except KeyboardInterrupt:
        run.flush()  # every finished frame on disk before stopping
        raise _Interrupted(_interrupted_note(run, saved[0])) from None
    exact = _exact_motion(seeds, ls, res)
    if mesh is not None:  # what a textured picture, page or stage of the result needs
        from .io.mesh import find_texture

        texture = find_texture(args.seeds)
        res.uv, res.face_uv = mesh.uv, mesh.face_uv
        res.texture = str(texture.resolve()) if texture is not None else None
    res.save(args.out)
    if args.napari_out is not None:
        from .io.napari import save_napari_tracks

        rows = save_napari_tracks(args.napari_out, res)
    written = ""
    if args.mesh_out:
        written = _write_mesh_out(args, mesh, res)
    run.discard()
    if args.quiet:
        from .core.tracker import seed_warning

        warn = seed_warning(res)
        if warn:
            print(f"isotrack: warning: {warn}", file=sys.stderr)
    else:
        print(res.summary())
        if exact is not None:
            print(exact)
        print(f"wrote {args.out}" + (f" and {written}" if written else ""))
        if args.napari_out is not None:
            print(f"wrote {args.napari_out}: {rows} rows (track_id, t, "
                  f"{'z, ' if ls.dim == 3 else ''}y, x) for napari's Tracks layer")
    return 0


def _write_mesh_out(args, mesh, res) -> str:
    """Write ``--mesh-out``; return what was written, for the closing line."""
    from .io.mesh import write_frames

    if args.mesh_format == "usd" and mesh is None:  # particles: a UsdGeom.Points stage
        from .io import output_parent
        from .io.usd import write_usd

        d = Path(args.mesh_out)
        output_parent(d, directory=True)
        d.mkdir(exist_ok=True)
        write_usd(d / "frames.usd", res.positions, res.times, alive=res.alive)
        return f"{d / 'frames.usd'} (points)"
    files = write_frames(args.mesh_out, mesh, res.positions, res.times, alive=res.alive,
                         fmt=args.mesh_format, texture=res.texture)
    if args.mesh_format == "usd":
        return " and ".join(str(f) for f in files)
    return (f"{len(res.times)} {args.mesh_format.upper()} frames + "
            f"{' + '.join(f.name for f in files[len(res.times):])} in {args.mesh_out}")


def _exact_motion(seeds, ls, res):
    """Where the sequence stores its exact motion: fill ``res.exact_positions``, return the line.

    Affine maps (``ls.exact_motion``) apply to the tracked points of the
    first frame, whatever the seeds; known positions of points
    (``ls.exact_points``, a bent mesh's vertices) apply only where the seeds
    are those points.
    """
    from .scenes.exact import apply_affine

    motion = getattr(ls, "exact_motion", None)
    points = getattr(ls, "exact_points", None)
    x0 = res.positions[0]
    if motion is not None and len(motion) == len(res.times):
        res.exact_positions = apply_affine(motion, x0)
    elif points is not None and len(points[1]) == len(res.times):
        scale = float(np.max(np.abs(points[0]))) + 1.0
        if points[0].shape != seeds.shape or not np.allclose(points[0], seeds, rtol=0,
                                                             atol=1e-9 * scale):
            return (f"(the sequence knows the exact motion of {len(points[0])} points, its "
                    "mesh's vertices, only: track those to compare with it)")
        res.exact_positions = points[1]
    else:
        return None
    ok = res.alive & np.isfinite(res.positions).all(axis=2)
    err = np.linalg.norm(res.positions - res.exact_positions, axis=2)[ok]
    size = float(np.linalg.norm(np.ptp(x0, axis=0))) if len(x0) > 1 else 0.0
    if size <= 0 or len(err) == 0:
        return None
    return (f"error against the exact motion: mean {err.mean() / size:.2e}, max "
            f"{err.max() / size:.2e} of the size ({size:.4g}, the diagonal of the seeds' box)")


def _check_out_file(path, suffix, flag):
    from .io import output_parent

    if Path(path).suffix.lower() != suffix:
        raise InputError(f"{flag} {path}: must be a {suffix} file")
    try:
        output_parent(path)
    except InputError as e:
        raise InputError(f"{flag} {e}") from None


def _track_seeds(args, ls):
    """``(mesh or None, seeds (P, d), faces or None)`` from ``--seeds``; checks --mesh-out."""
    from .io.mesh import MESH_SUFFIXES, load_mesh

    if args.mesh_out and args.mesh_format == "usd":
        from .io.usd import usd_available

        if not usd_available():
            raise InputError(f"--mesh-out {args.mesh_out}: --mesh-format usd needs usd-core "
                             "(pip install 'isotrack[usd]')")
    if Path(args.seeds).suffix.lower() not in MESH_SUFFIXES:
        if args.mesh_out and args.mesh_format != "usd":
            raise InputError(f"--mesh-out {args.mesh_out}: needs --seeds to be a mesh file "
                             f"({', '.join(MESH_SUFFIXES)}), got {args.seeds} (or write the "
                             "points with --mesh-format usd)")
        _check_mesh_out(args.mesh_out)
        return None, _seeds_arg(args.seeds, ls, args.sequence), None
    mesh = load_mesh(args.seeds)
    if ls.dim != 3:
        raise InputError(f"{args.seeds}: mesh seeds need a 3D sequence, but {args.sequence} "
                         f"is {ls.dim}D")
    seeds = mesh.welded_vertices
    inside = ls.grid.contains(seeds)
    if not inside.all():
        k = int(np.argmin(inside))
        raise InputError(f"{args.seeds}: {int((~inside).sum())} vertices lie outside the grid "
                         f"of {args.sequence} (first: vertex {k} at "
                         f"{np.round(seeds[k], 6).tolist()}; the grid spans "
                         f"{ls.grid.lower.tolist()} to {ls.grid.upper.tolist()})")
    _check_mesh_out(args.mesh_out)
    return mesh, seeds, mesh.welded_faces


def _check_mesh_out(mesh_out):
    if mesh_out:
        d = Path(mesh_out)
        parent = d.parent if str(d.parent) else Path(".")
        if not parent.is_dir() or (d.exists() and not d.is_dir()):
            raise InputError(f"--mesh-out {d}: " + ("is not a directory" if d.exists() else
                                                    f"directory {parent} does not exist"))


class _Interrupted(Exception):
    """Ctrl-C, with what the command saved and how to go on."""


_ARGV: list[str] = []  # the command line of this run (for the resume command)


def _interrupted_note(run, saved) -> str:
    """What an interrupted ``track`` left (``saved`` frames in ``run.path``) and how to go on."""
    if not saved or not run.path.is_file():
        return "interrupted before the first frame was saved; nothing was written"
    argv = [a for a in _ARGV if a != "--resume"] + ["--resume"]
    return (f"interrupted: {saved} of {len(run.times)} frames are saved in {run.path}; "
            f"continue with: isotrack {shlex.join(argv)}")


def _check_sequence_out(out):
    from .core.formats import lookup

    lookup(out, "save_sequence")  # InputError naming the suffixes that can be written


def _make_scene_mesh(args) -> int:
    from .io.mesh import load_mesh
    from .scenes.motions import mesh_scene

    mesh = load_mesh(args.mesh)
    grid = args.grid or 64
    show = _reporter(False, lambda k, n, el: f"signed distance: frame {k + 1}/{n} "
                     f"({el:.0f} s)")
    t0 = time.perf_counter()
    sc = mesh_scene(mesh, args.motion, grid=grid, frames=max(args.frames, 2), progress=show)
    wall = time.perf_counter() - t0
    sc.levelset.exact_motion, note = _scene_motion(sc)
    if sc.levelset.exact_motion is None:  # bend: the exact positions of the vertices
        X = mesh.welded_vertices
        sc.levelset.exact_points = (X, np.stack([sc.vertices(t) for t in sc.times]))
        note = ", with the exact positions of its vertices (the motion is not affine)"
    sc.levelset.save(args.out)
    g = sc.grid
    print(f"wrote {args.out}: {args.mesh} ({len(mesh.welded_vertices)} vertices, "
          f"{len(mesh.faces)} triangles) under '{args.motion}', {len(sc.times)} frames on a "
          f"{g.shape} grid from {np.round(g.lower, 6).tolist()} to "
          f"{np.round(g.upper, 6).tolist()} ({wall / len(sc.times):.2f} s per frame){note}")
    print(f"track its vertices: isotrack track {args.out} --seeds {args.mesh} "
          "--out tracks.npz --mesh-out frames")
    return 0


def _make_scene_labels(args) -> int:
    from .io.labels import load_labels
    from .scenes.cells import label_levelset

    if args.cell is None:
        raise InputError(f"{args.labels}: --labels needs --cell ID (a label id in frame "
                         f"{args.frame})")
    import warnings

    from .scenes.cells import DivisionWarning, area_jumps

    labels = load_labels(args.labels)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DivisionWarning)
        try:
            ls, ids = label_levelset(labels, args.cell, frame=args.frame, name=args.labels,
                                     through_divisions=args.through_divisions)
        except InputError as e:
            if " divides between " in str(e) or " merges between " in str(e):
                raise InputError(f"{e} (--through-divisions larger follows the larger "
                                 "part)") from None
            raise
        finally:
            for w in caught:
                if issubclass(w.category, DivisionWarning):
                    print(f"isotrack: warning: {w.message}", file=sys.stderr)
    for k, a0, a1 in area_jumps(labels, ids):
        print(f"isotrack: warning: {args.labels}: cell {args.cell}'s area changes {a0} -> {a1} "
              f"px between frames {k} and {k + 1} (did the segmentation lose part of it?)",
              file=sys.stderr)
    ls.save(args.out)
    print(f"wrote {args.out}: cell {args.cell} of frame {args.frame}, ids per frame "
          f"{ids.tolist()}; {len(ls.times)} frames on a {ls.grid.shape} grid (pixel units)")
    print(f"track points on its outline: isotrack track {args.out} --seeds 100 "
          "--out tracks.npz")
    return 0


def _cmd_convert(args) -> int:
    from .io import convert

    convert(args.input, args.output)
    print(f"wrote {args.output}")
    return 0


def _cmd_demo(args) -> int:
    from . import scenes
    from .core.tracker import Tracker
    from .viz.plot import plot_result, plot_tracks

    if scenes.is_experiment(args.scene):  # the experiment's own default resolution
        sc = scenes.get(args.scene, grid=args.grid, frames=max(args.frames, 2))
    else:
        dim = 2 if args.scene.startswith("ellipse-") or args.scene == "blobs-merge" else 3
        sc = scenes.get(args.scene, grid=args.grid or (200 if dim == 2 else 50),
                        frames=max(args.frames, 2))
    dim = sc.dim
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"scene {sc.name}: {sc.description}")
    tr = Tracker(sc.levelset, sc.grid)
    print(f"grid {sc.grid.shape}, {len(sc.times)} frames, {args.particles} particles, "
          f"eps = {tr.eps:.4g}")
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
    res.exact_positions = truth  # stored beside the positions where the motion is known
    res.save(out / "tracks.npz")
    title = f"{sc.name}: {res.positions.shape[1]} particles"
    how = "matplotlib"
    if dim == 2:
        plot_tracks(res, out / "tracks.png", levelset=sc.levelset, grid=sc.grid,
                    field=tr.field(sc.times[0]), truth=truth, title=title)
    else:  # the surface and particles coloured by their initial x (pyvista where it renders)
        how = plot_result(res, sc.levelset, out / "tracks.png", grid=sc.grid, title=title)
    print(f"wrote {out / 'tracks.npz'} and {out / 'tracks.png'} ({how})")
    return 0


def _user_runs(value):
    """``none`` or ``SCENE:GRID:FRAMES:SEEDS[,...]`` for bench --user-runs."""
    if value.strip().lower() == "none":
        return ()
    runs = []
    for item in value.split(","):
        parts = item.strip().split(":")
        if len(parts) != 4 or not all(p.isdigit() and int(p) > 0 for p in parts[1:]):
            raise argparse.ArgumentTypeError(f"expected SCENE:GRID:FRAMES:SEEDS, got {item!r}")
        runs.append((parts[0], int(parts[1]), int(parts[2]), int(parts[3])))
    return tuple(runs)


def _cmd_bench(args) -> int:
    import json

    from .experiments import bench

    cfg = dict(bench.QUICK if args.quick else bench.FULL)
    for key, val in (("grids3d", args.grid), ("grids2d", args.grid_2d), ("frames", args.frames),
                     ("paper_frames", args.paper_frames), ("track_frames", args.track_frames),
                     ("workers", args.workers), ("user_runs", args.user_runs),
                     ("user_paper_frames", args.user_paper_frames),
                     ("user_repeat", args.user_repeat)):
        if val is not None:
            cfg[key] = val
    quiet = args.json or not sys.stderr.isatty()
    rep = bench.run(**cfg, scene3d=args.scene_3d, scene2d=args.scene_2d, backend=args.backend,
                    baselines=not args.no_baselines, peers=not args.no_peers,
                    mode="quick" if args.quick else "full",
                    progress=None if quiet else lambda s: print(f"\r{s:60s}", end="",
                                                                file=sys.stderr, flush=True))
    if not quiet:
        print(file=sys.stderr)
    text = json.dumps(rep, indent=1, allow_nan=False)
    if args.out:
        from .io import atomic_write

        with atomic_write(args.out, ".json") as tmp:
            tmp.write_text(text + "\n")
    print(text if args.json else bench.format_report(rep))
    return 0


def _cmd_plot(args) -> int:
    from .io import load_sequence, load_trajectories
    from .viz import plot

    res = load_trajectories(args.trajectories)
    ls = load_sequence(args.sequence)
    names = (args.trajectories, args.sequence)
    k = plot.check_inputs(res, ls, frame=args.frame, names=names)
    out = args.out
    if out is None and args.animate is None:
        out = str(Path(args.trajectories).with_suffix(".png"))
    page = out is not None and Path(out).suffix.lower() in (".html", ".htm")
    for path, kind in ((None if page else out, "picture"), (args.animate, "animation")):
        if path is not None:  # every check before any work or write
            plot.check_output(path, kind)
    texture = plot.texture_of(res, args.texture, name=args.trajectories)
    done = []
    if page:
        from .viz.html import write_html

        write_html(res, out, levelset=ls, texture=texture, fps=args.fps)
        done.append((out, "three.js page" + (", textured" if texture else "")))
    elif out is not None:
        field = None
        if ls.dim == 2 and not args.no_field:
            from .core.tracker import Tracker

            try:
                field = Tracker(ls).field(float(res.times[k]))
            except InputError as e:
                raise InputError(f"{args.sequence}: {e}") from None
        done.append((out, plot.plot_result(res, ls, out, frame=k, field=field, names=names,
                                           texture=texture)))
    if args.animate is not None:
        show = _reporter(args.quiet, lambda j, n, el: f"drawing frame {j + 1}/{n}")
        done.append((args.animate, plot.animate(res, ls, args.animate, fps=args.fps,
                                                names=names, progress=show)))
    if not args.quiet:
        for path, used in done:
            print(f"wrote {path} ({used})")
    return 0


def _cmd_reproduce(args) -> int:
    from .experiments import reproduce

    only = None
    if args.only is not None:
        only = [k.strip() for k in args.only.split(",") if k.strip()]
        bad = [k for k in only if k not in reproduce.EXPERIMENTS]
        if bad or not only:
            raise InputError(f"--only: unknown experiment(s) {', '.join(bad) or '(none given)'}; "
                             f"choose from {', '.join(reproduce.EXPERIMENTS)}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    m = reproduce.run(out, quick=args.quick, only=only, progress=print)
    failed = [r for r in m["rows"] if r["status"].startswith("failed")]
    print(f"wrote {out / 'report.md'}, {out / 'metrics.json'} and {len(m['figures'])} "
          f"figure(s) in {m['seconds']:.0f} s")
    for r in failed:
        print(f"isotrack: experiment {r['experiment']} {r['status']}", file=sys.stderr)
    return 1 if failed else 0


COMMANDS = {"demo": _cmd_demo, "scenes": _cmd_scenes, "make-scene": _cmd_make_scene,
            "convert": _cmd_convert,
            "bench": _cmd_bench, "track": _cmd_track, "plot": _cmd_plot,
            "reproduce": _cmd_reproduce}


def _unknown_option(parser, argv):
    """The first ``--option`` of ``argv`` its command does not know, as an error line, or None.

    argparse reports a missing required option before an unknown one, so
    ``track ... --output c.npz`` would say "--out is required": this names
    the unknown flag (and the nearest known one) instead.
    """
    import difflib

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    cmd = next((a for a in argv if a in sub.choices), None)
    if cmd is None:
        return None
    known = [o for o in sub.choices[cmd]._option_string_actions if o.startswith("--")]
    after = argv[argv.index(cmd) + 1:]
    for tok in after:
        if tok == "--":
            break
        if not tok.startswith("--"):
            continue
        name = tok.split("=", 1)[0]
        if name in known or any(o.startswith(name) for o in known):  # argparse's prefixes
            continue  # (an ambiguous prefix is argparse's to report)
        near = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        return (f"isotrack {cmd}: error: unknown option {name}{hint}; "
                f"see isotrack {cmd} --help")
    return None


def main(argv=None) -> int:
    global _ARGV
    argv = list(sys.argv[1:] if argv is None else argv)
    _ARGV = argv
    parser = build_parser()
    bad = _unknown_option(parser, argv)
    if bad is not None:
        print(bad, file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except _Interrupted as e:
        print(f"isotrack: {e}", file=sys.stderr)
        return 130
    except InputError as e:
        print(f"isotrack: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:
        print(f"isotrack: error: {type(e).__name__}: {e}" if isinstance(e, OSError)
              else f"isotrack: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("isotrack: interrupted (files are written whole or not at all: none is left "
              "half-written)", file=sys.stderr)
        return 130


def run() -> None:
    """The ``isotrack`` command: :func:`main`, then the process ends without the
    interpreter's teardown.

    Once numba has compiled or loaded kernels, tearing the interpreter down frees its
    objects one by one: 0.15-0.2 s of every run (0.78 against 0.61 s for a process that
    marches one small frame), a tenth of a 200^2 run of 51 frames. The exit handlers
    run first and stdout and stderr are flushed, so nothing that a normal exit would
    finish is lost; the teardown is kept where a thread other than a daemon's is still
    running (a normal exit waits for it) and where :func:`main` raised.
    """
    import atexit
    import os
    import threading

    code = main()
    if any(t is not threading.main_thread() and t.is_alive() and not t.daemon
           for t in threading.enumerate()):
        sys.exit(code)
    atexit._run_exitfuncs()  # (CPython's own name for what a normal exit runs)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: what the normal exit would hit
            pass
    os._exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    run()
