"""``isotrack bench``: speed and accuracy of the paper's configuration and isotrack's default.

Both run side by side in one process, frame by frame on the same frames:

- ``paper-cg``, the paper-faithful configuration (section 4.1 and 5.4): the
  band, a plain COO assembly of the full stiffness K
  (:func:`isotrack.core.killing.assemble_reference`), the reduced system as the
  explicit sparse products Z^T K Z and -Z^T K w (eq. 12), and plain
  conjugate gradients without preconditioner from a cold (zero) start;
- ``default``: ``Tracker(ls, grid, eps=eps)`` with its defaults, one
  :meth:`Tracker.field` per frame, and the whole sequence through
  :meth:`Tracker.track` (wall time per frame, as a user would run it);
- the baselines ``stam-schmidt`` and ``normal`` (:mod:`isotrack.core.baselines`),
  where that module exists;
- peers: other tools registered in :data:`PEERS`.

On the rotating ellipsoid (radii 0.3, 0.2, 0.15; ``ellipsoid-rotate``) and the
rotating ellipse (``ellipse-rotate``), eps = 3/64. Per configuration: time per
frame for band, assembly and solve (``VelocityField.timings``) after one
untimed warm-up frame (its time is ``warmup_s``; none for ``paper-cg``,
which has no compiled kernels or caches of its own), solver iterations, peak
memory of one frame (tracemalloc, in a separate untimed pass after the timed
ones, so tracing costs no time in them), the field error against the
exact velocity at the band vertices (the motions are rigid, so the AKVF is
exact up to the solver's tolerance), and the speed ratio paper / default. Over
the 3D grids, the fitted growth exponent of time per frame against band
vertices. A benchmark, never a timed test.
"""

from __future__ import annotations

import importlib.util
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from .. import scenes
from ..core.errors import InputError
from ..core.field import VelocityField
from ..core.killing import assemble_reference, normal_component, tangent_basis
from ..core.levelset import SampledLevelSet
from ..core.parallel import cpu_count
from ..core.seeding import surface_points
from ..core.solvers import solve
from ..core.tracker import Tracker
from ..io.npz import load_sequence

__all__ = ["run", "format_report", "paper_field", "machine_speed", "QUICK", "FULL", "PEERS",
           "TARGETS"]

#: The runs as a user makes them: ``(scene, grid, frames, seeds)``. Each scene is written
#: as a values-only sequence (``isotrack make-scene``), then tracked by ``isotrack track``
#: in a fresh process with every default: wall time of the whole run / frames, start-up
#: and reading the file included.
USER_QUICK = (("ellipse-rotate", 100, 11, 100), ("ellipsoid-rotate", 40, 11, 100))
USER_FULL = (("ellipse-rotate", 200, 51, 300), ("ellipsoid-rotate", 75, 51, 500),
             ("ellipsoid-shear", 75, 51, 500), ("ellipsoid-rotate", 256, 21, 500))
#: 3D user runs on grids finer than this get no paper configuration beside them: at 256^3
#: its band (the paper's 3/64, 12 cells) and COO assembly would take tens of GB.
USER_PAPER_UP_TO = 128
#: Frames of a user run's short twin: the same command on the sequence's first frames,
#: which splits the wall time into the run's start-up and what each frame adds.
SHORT_FRAMES = 3

#: ``--quick``: small grids, under 2 minutes on 2 cores.
QUICK = dict(grids3d=(32, 40, 50), grids2d=(100,), frames=3, track_frames=3, workers=0,
             user_runs=USER_QUICK)
#: full mode: the grids and the 50-frame sequences of the speed targets.
FULL = dict(grids3d=(50, 75, 100, 150, 200), grids2d=(200,), frames=10, paper_frames=2,
            track_frames=50, workers=None, user_runs=USER_FULL)

SCENES = {3: "ellipsoid-rotate", 2: "ellipse-rotate"}

#: Speed targets: (name, what is measured, limit).
TARGETS = (
    ("3D 75^3 user run (values only, 51 frames, 500 seeds): wall time per frame (s)",
     "user_ellipsoid-rotate_75", 0.06),
    ("2D 200^2 user run (values only, 51 frames, 300 seeds): wall time per frame (s)",
     "user_ellipse-rotate_200", 0.005),
    ("3D 75^3 user run, shearing frames against rigid ones (ratio of wall times)",
     "shear_ratio", 1.5),
    ("3D 256^3 user run (values only, 21 frames): wall time per frame (s)",
     "user_ellipsoid-rotate_256", 3.0),
    ("3D 256^3 user run (values only, 21 frames): peak memory of the process (GB)",
     "user_peak_ellipsoid-rotate_256", 1.5),
    ("3D 150^3 default wall time per frame of the sequence (s)", "time3d150", 1.5),
    ("growth exponent of default time vs band vertices (3D)", "growth", 1.1),
    ("peak memory of default per band vertex (bytes)", "bytes_per_vertex", 2048.0),
)


# ---------------------------------------------------------------- peers hook
#: PEERS HOOK. Other tracking tools timed beside isotrack (e.g. pycpd).
#: ``name -> callable(case) -> dict``; ``case`` is a dict with ``scene``
#: (:class:`isotrack.scenes.Scene`), ``times`` (frames) and ``eps``. The dict
#: returned should hold ``per_frame_s`` and may hold ``error`` (relative) and
#: anything else; raising ImportError marks the peer as skipped (package missing).
#: :func:`run` times these and :data:`isotrack.experiments.peers.BENCH_PEERS`
#: (coherent point drift).
PEERS: dict = {}


def _registered_peers() -> dict:
    out = {}
    if importlib.util.find_spec("isotrack.experiments.peers") is not None:
        from .peers import BENCH_PEERS

        out.update(BENCH_PEERS)
    out.update(PEERS)
    return out


def _run_peers(case, peers) -> dict:
    out = {}
    for name, fn in peers.items():
        try:
            out[name] = fn(case)
        except ImportError as e:
            out[name] = {"skipped": f"{type(e).__name__}: {e}"}
    return out


# ------------------------------------------------------- the paper's config
def paper_field(tracker, t: float):
    """The field at ``t`` as the paper computes it (COO assembly, Z^T K Z, plain CG, cold start).

    Parameters
    ----------
    tracker : Tracker
        Gives the band (the same code as the default) and ``rtol``.
    t : float

    Returns
    -------
    VelocityField
        With ``timings`` ``band``, ``assembly`` and ``solve`` (s) and the CG ``info``.
    """
    import scipy.sparse as sp


    t0 = time.perf_counter()
    band = tracker.band(t)
    t1 = time.perf_counter()
    d = band.grid.dim
    nv = band.n_vertices
    g = band.grad
    Z = tangent_basis(g / np.linalg.norm(g, axis=1, keepdims=True))  # (nv, d, d-1)
    w = normal_component(g, band.dt)  # (nv, d)
    K = assemble_reference(band)  # (nv d, nv d)
    i = np.arange(nv)[:, None, None]
    rows = np.broadcast_to(i * d + np.arange(d)[None, :, None], Z.shape)
    cols = np.broadcast_to(i * (d - 1) + np.arange(d - 1)[None, None, :], Z.shape)
    Zs = sp.csr_matrix((Z.ravel(), (rows.ravel(), cols.ravel())), shape=(nv * d, nv * (d - 1)))
    A = (Zs.T @ K @ Zs).tocsr()  # eq. 12
    rhs = -(Zs.T @ (K @ w.ravel()))
    t2 = time.perf_counter()
    a, info = solve(A, rhs, solver="cg", rtol=tracker.rtol)
    V = (Zs @ a).reshape(nv, d) + w
    t3 = time.perf_counter()
    return VelocityField(band, V, time=t, info=info,
                         timings={"band": t1 - t0, "assembly": t2 - t1, "solve": t3 - t2})


# ------------------------------------------------------------------ running
def _configs(scene, eps, baselines, backend="numpy"):

    default = Tracker(scene.levelset, scene.grid, eps=eps, backend=backend)
    out = {"paper-cg": lambda t: paper_field(default, t), "default": default.field}
    if baselines and importlib.util.find_spec("isotrack.core.baselines") is not None:
        for m in ("stam-schmidt", "normal"):
            out[m] = Tracker(scene.levelset, scene.grid, eps=eps, method=m).field
    return default, out


def _peak_bytes(fn, t) -> int:
    """Peak traced memory (bytes) of one call ``fn(t)``."""
    was = tracemalloc.is_tracing()
    if not was:
        tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    try:
        fn(t)
        return int(tracemalloc.get_traced_memory()[1] - base)
    finally:
        if not was:
            tracemalloc.stop()


def _field_error(scene, f) -> float | None:
    """max |V - V_exact| / max |V_exact| over the band vertices (None: no exact velocity)."""
    exact = scene.velocity(f.points, f.time)
    if exact is None:
        return None
    scale = float(np.linalg.norm(exact, axis=1).max()) or 1.0
    return float(np.linalg.norm(f.vertex_values - exact, axis=1).max()) / scale


def _case(scene, dim, n, frames, *, eps, paper_frames, baselines, peers, seeds, progress,
          track_frames=None, workers=0, backend="numpy"):

    sc = scenes.get(scene, grid=n, frames=max(frames, 2))
    if sc.dim != dim:
        raise ValueError(f"scene {scene!r} is {sc.dim}D, not {dim}D")
    times = sc.times[:frames] if frames > 1 else sc.times[:1]
    tracker, configs = _configs(sc, eps, baselines, backend)
    runs = {}
    for name, fn in configs.items():  # warm-up (one-time set-up: caches, compiled kernels)
        if name == "paper-cg":  # nothing of its own to warm (its band code is the default's),
            runs[name] = {"warmup_s": 0.0, "frames": []}  # and one frame of it is minutes
            continue
        try:
            t0 = time.perf_counter()
            fn(times[0])
            runs[name] = {"warmup_s": time.perf_counter() - t0, "frames": []}
        except ImportError as e:
            runs[name] = {"skipped": f"{type(e).__name__}: {e}"}
    diff = 0.0
    for k, t in enumerate(times):  # interleaved, so load changes hit all alike
        cur = {}
        for name, fn in configs.items():
            r = runs[name]
            if "skipped" in r or (name == "paper-cg" and paper_frames and k >= paper_frames):
                continue
            f = fn(t)
            r["frames"].append(dict(timings={key: float(v) for key, v in f.timings.items()},
                                    iterations=int(getattr(f.info, "iterations", 0)),
                                    converged=bool(getattr(f.info, "converged", True)),
                                    error=_field_error(sc, f), band_vertices=f.band.n_vertices))
            cur[name] = f
        if "paper-cg" in cur:  # the default's field against the paper's, same frame
            fp, fq = cur["paper-cg"].vertex_values, cur["default"].vertex_values
            diff = max(diff, float(np.linalg.norm(fq - fp) / np.linalg.norm(fp)))
        if progress is not None:
            progress(f"{sc.name} {n}^{dim}: frame {k + 1}/{len(times)}")
    for name, r in runs.items():
        if "skipped" not in r:  # peak memory of one frame, warm, in an untimed pass
            r["peak_bytes"] = _peak_bytes(configs[name], times[-1])
            _summarise(r)
    out = {"scene": sc.name, "dim": dim, "grid": n, "frames": len(times),
           "band_vertices": runs["default"]["band_vertices"], "runs": runs}
    p, q = runs["paper-cg"], runs["default"]
    out["ratio"] = p["time_per_frame"] / q["time_per_frame"]
    out["default_vs_paper"] = diff
    if seeds:
        _track_runs(sc, scene, n, eps, seeds, track_frames or len(times), workers, q, progress,
                    backend)
    if peers:
        out["peers"] = _run_peers({"scene": sc, "times": times, "eps": eps}, peers)
    return out


def _track_runs(sc, scene, n, eps, seeds, track_frames, workers, q, progress, backend="numpy"):
    """The whole sequence through ``Tracker.track``: serial, then on ``workers`` processes.

    Wall time per frame includes everything a user waits for (the pool's start-up too).
    """

    if track_frames != len(sc.times):
        sc = scenes.get(scene, grid=n, frames=max(int(track_frames), 2))
    times = sc.times[: max(int(track_frames), 1)]
    tracker = Tracker(sc.levelset, sc.grid, eps=eps, backend=backend)
    x0 = sc.seeds(seeds)
    if progress is not None:
        progress(f"{sc.name} {n}: {len(times)} frames, serial")
    t0 = time.perf_counter()
    res = tracker.track(x0, times)
    q["track_frames"] = len(times)
    q["track_s_per_frame"] = (time.perf_counter() - t0) / len(times)
    truth = sc.truth(res.positions[0], times[-1])
    alive = res.alive[-1]
    q["track_alive"] = float(alive.mean())
    if truth is not None and alive.any():  # max over the particles still followed
        q["track_error"] = float(np.linalg.norm(res.positions[-1][alive] - truth[alive],
                                                axis=1).max() / sc.size)
    n_workers = (cpu_count() if cpu_count() > 1 else 0) if workers is None else int(workers)
    if n_workers > 0 and len(times) > 1:
        for kind, sched in (("threads", f"threads:{n_workers}"), ("parallel", n_workers)):
            if progress is not None:
                progress(f"{sc.name} {n}: {len(times)} frames, {n_workers} {kind}")
            t0 = time.perf_counter()
            par = tracker.track(x0, times, scheduler=sched)
            q[f"track_{kind}_s_per_frame"] = (time.perf_counter() - t0) / len(times)
            # the same floats as the serial run, or the parallel run is wrong
            q[f"track_{kind}_identical"] = bool(np.array_equal(par.positions, res.positions,
                                                               equal_nan=True))
        q["track_workers"] = n_workers


def user_run(scene, grid, frames, seeds, *, eps=3 / 64, paper_frames=1, backend="numpy",
             workdir=None, progress=None, repeat=1) -> dict:
    """One run as a user makes it: ``make-scene`` (values only), then ``isotrack track``.

    Parameters
    ----------
    scene : str
        A built-in scene (:mod:`isotrack.scenes`).
    grid, frames, seeds : int
        Vertices per axis, frames of the sequence, seeds spread over the first surface.
    eps : float
        Band half-width of the paper runs, as a fraction of the box's longest
        side (the paper's 3/64). The split runs as ``isotrack track`` does,
        with the default band (:func:`isotrack.core.tracker.default_eps`).
    paper_frames : int
        Frames of the paper configuration (:func:`paper_field`) on the same sequence
        (none on 3D grids finer than :data:`USER_PAPER_UP_TO`).
    backend : {"numpy", "cupy"}
    workdir : path, optional
        Where the sequence and the tracks are written (default a temporary folder).
    repeat : int
        Runs of ``isotrack track``; the wall time is their median (a shared machine's runs
        of the same command differ by up to 40 %), ``wall_s_runs`` each one's, and
        ``speed_runs`` the machine's speed as each started (:func:`machine_speed`).

    Returns
    -------
    dict
        ``wall_s`` and ``wall_s_per_frame``: the ``isotrack track`` process,
        start-up, reading and writing included; ``startup_s`` and
        ``after_startup_s_per_frame``: that wall time split into what one run
        costs whatever its length and what each frame adds, from the same
        command on the sequence's first :data:`SHORT_FRAMES` frames (its wall
        ``short_wall_s``; each frame adds ``(wall_s - short_wall_s) / (frames -
        SHORT_FRAMES)``; None for shorter sequences); ``peak_rss_bytes``: its largest
        resident memory (None where the platform does not say); ``split``: per-frame means (s) of
        ``band``, ``assembly``, ``solve`` and ``stepping`` from the same run in
        this process (in 3D frames run in threads, so these overlap and add up
        to more than the wall time), with its ``in_process_s_per_frame`` and
        ``iterations``; ``error``: the largest distance of a track's end from
        the true position, in units of the scene's size; ``paper``: the paper
        configuration's per-frame timings and iterations on the first frames.
    """


    with tempfile.TemporaryDirectory() as tmp:
        where = Path(workdir or tmp)
        seq, out = where / f"{scene}-{grid}.npz", where / f"{scene}-{grid}-tracks.npz"
        sc = scenes.get(scene, grid=grid, frames=frames)
        ls = sc.levelset  # what make-scene writes: values only
        sampled = hasattr(ls, "sample")
        ls = ls.sample(sc.grid, sc.times) if sampled else ls
        ls.save(seq)
        short = None  # the first frames alone: what a run costs whatever its length
        if sampled and frames > SHORT_FRAMES:  # (their values, not sampled again)
            short = where / f"{scene}-{grid}-short.npz"
            short_out = where / f"{scene}-{grid}-short-tracks.npz"
            first = np.stack([ls.frame(k) for k in range(SHORT_FRAMES)])
            SampledLevelSet(first, ls.times[:SHORT_FRAMES], ls.grid).save(short)
        del ls
        env = dict(os.environ)  # the same isotrack in the child, wherever it was imported from
        pkg_root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH")) if p)

        def command(sequence, tracks):
            return [sys.executable, "-m", "isotrack", "track", str(sequence), "--seeds",
                    str(seeds), "--out", str(tracks), "--quiet", "--backend", backend]

        def timed(cmd):
            t0 = time.perf_counter()
            code, stderr, peak = _run_measured(cmd, env)
            if code != 0:
                raise RuntimeError(f"isotrack track failed: {stderr.strip()[-500:]}")
            return time.perf_counter() - t0, peak

        if progress is not None:
            progress(f"{scene} {grid}: isotrack track ({frames} frames)")
        walls, peaks, speeds, shorts = [], [], [], []
        for _ in range(max(int(repeat), 1)):
            speeds.append(machine_speed())  # the machine's phase as this run starts
            w, peak = timed(command(seq, out))
            walls.append(w)
            peaks.append(peak)
            if short is not None:  # its short twin right after it, in the same phase
                shorts.append(timed(command(short, short_out))[0])
        wall = float(np.median(walls))
        peak = None if None in peaks else max(peaks)
        short_wall = startup = after = None
        if shorts:
            short_wall = float(np.median(shorts))
            after = (wall - short_wall) / (frames - SHORT_FRAMES)
            startup = short_wall - SHORT_FRAMES * after
        ls = load_sequence(seq)
        tracker = Tracker(ls, backend=backend)  # every default, as isotrack track
        x0 = surface_points(ls, ls.grid, ls.times[0], seeds)
        if progress is not None:
            progress(f"{scene} {grid}: the split, in this process")
        t0 = time.perf_counter()
        res = tracker.track(x0, scheduler="auto")  # as isotrack track: threads where they gain
        inproc = (time.perf_counter() - t0) / frames
        split = {k: float(np.mean(v)) for k, v in res.stats["timings"].items() if v}
        truth = sc.truth(res.positions[0], ls.times[-1])
        alive = res.alive[-1]
        error = None
        if truth is not None and alive.any():
            error = float(np.linalg.norm(res.positions[-1][alive] - truth[alive], axis=1).max()
                          / sc.size)
        paper = []
        paper_tracker = Tracker(ls, eps=eps * float(np.max(ls.grid.upper - ls.grid.lower)),
                                backend=backend)
        for t in ls.times[: _user_paper_frames(sc.dim, int(grid), paper_frames)]:
            if progress is not None:
                progress(f"{scene} {grid}: paper configuration")
            f = paper_field(paper_tracker, t)
            paper.append(dict(timings={k: float(v) for k, v in f.timings.items()},
                              iterations=int(f.info.iterations)))
    out = {"scene": scene, "dim": sc.dim, "grid": int(grid), "frames": int(frames),
           "seeds": int(seeds), "wall_s": wall, "wall_s_per_frame": wall / frames,
           "wall_s_runs": walls, "speed_runs": speeds, "short_wall_s": short_wall,
           "startup_s": startup, "after_startup_s_per_frame": after,
           "peak_rss_bytes": peak,
           "split": split, "in_process_s_per_frame": inproc,
           "iterations": float(np.mean(res.stats["iterations"])),
           "band_vertices": float(np.mean(res.stats["band_vertices"])),
           "alive": float(alive.mean()), "error": error, "paper": None}
    if paper:
        mean = {k: float(np.mean([p["timings"][k] for p in paper])) for k in paper[0]["timings"]}
        out["paper"] = {"frames": len(paper), "mean": mean,
                        "time_per_frame": float(sum(mean.values())),
                        "iterations": float(np.mean([p["iterations"] for p in paper]))}
    return out


#: Runs a command and prints its peak resident memory (bytes) on its own line: a small
#: process between the bench and the measured one, since Linux counts in a child's
#: ``ru_maxrss`` the memory of the process it was started from (the bench's, a GB and
#: more after its in-process runs).
_MEASURE = """import resource, subprocess, sys
code = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL)
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(peak * (1 if sys.platform == "darwin" else 1024))
sys.exit(code)
"""


def _wall_range(u) -> str:
    """``"  (runs 0.118-0.131 s a frame; Python reference 4.9-5.1 ms)"`` where a user run
    was repeated, else nothing: the runs' range, and that of the machine's speed as each
    started (:func:`machine_speed`)."""
    runs = u.get("wall_s_runs") or []
    if len(runs) < 2:
        return ""
    ref = [sp_["interpreter_ms"] for sp_ in u.get("speed_runs") or []]
    phase = f"; Python reference {min(ref):.1f}-{max(ref):.1f} ms" if ref else ""
    return (f"  (runs {min(runs) / u['frames']:.3f}-{max(runs) / u['frames']:.3f} s a frame"
            f"{phase})")


def _user_paper_frames(dim: int, grid: int, frames: int) -> int:
    """Frames of the paper configuration beside a user run: none on 3D grids finer than
    :data:`USER_PAPER_UP_TO`."""
    return 0 if dim == 3 and grid > USER_PAPER_UP_TO else max(int(frames), 0)


def _run_measured(cmd, env):
    """Run ``cmd``: ``(exit code, its stderr, its peak resident memory in bytes or None)``.

    The peak is the command's own, as ``/usr/bin/time`` reports it, measured by a
    small process that starts it (:data:`_MEASURE`); None where the platform has
    no ``resource`` module.
    """
    try:
        import resource  # noqa: F401  (Unix only)
    except ImportError:
        proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
        return proc.returncode, proc.stderr, None
    proc = subprocess.run([sys.executable, "-c", _MEASURE, *cmd], env=env,
                          capture_output=True, text=True)
    lines = proc.stdout.split()
    peak = int(lines[-1]) if lines and lines[-1].isdigit() else None
    return proc.returncode, proc.stderr, peak


def _summarise(r):
    fr = r["frames"]
    r["mean"] = {k: float(np.mean([f["timings"][k] for f in fr])) for k in fr[0]["timings"]}
    r["time_per_frame"] = float(sum(r["mean"].values()))
    r["iterations"] = float(np.mean([f["iterations"] for f in fr]))
    r["converged"] = all(f["converged"] for f in fr)
    errs = [f["error"] for f in fr if f["error"] is not None]
    r["error"] = float(max(errs)) if errs else None
    r["band_vertices"] = float(np.mean([f["band_vertices"] for f in fr]))
    r["bytes_per_vertex"] = r["peak_bytes"] / r["band_vertices"]


def _growth(cases, name) -> float | None:
    pts = [(c["runs"][name]["band_vertices"], c["runs"][name]["time_per_frame"])
           for c in cases if c["dim"] == 3 and "time_per_frame" in c["runs"].get(name, {})]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    x, y = np.log(np.array(pts)).T
    return float(np.polyfit(x, y, 1)[0])


def run(*, grids3d=QUICK["grids3d"], grids2d=QUICK["grids2d"], frames=QUICK["frames"],
        paper_frames=None, eps=3 / 64, scene3d=SCENES[3], scene2d=SCENES[2], baselines=True,
        peers=True, seeds=100, track_frames=None, workers=0, backend="numpy", progress=None,
        mode="custom", user_runs=(), user_paper_frames=1, user_repeat=1) -> dict:
    """Run the benchmark; returns the report as a JSON-ready dict.

    Parameters
    ----------
    grids3d, grids2d : sequence of int
        Vertices per axis of the 3D and 2D cases (each needs ``1/(n-1) <= eps``).
    frames : int
        Frames per case (times ``linspace(0, 1, frames)``).
    paper_frames : int, optional
        Run the (slow) paper configuration on only the first ``paper_frames`` frames.
    eps : float
        Band half-width, in domain units.
    scene3d, scene2d : str
        Built-in scenes of the cases (default the rotating ellipsoid and ellipse; the
        errors are against ``scene.velocity``, exact for the AKVF on rigid scenes only).
    baselines : bool
        Also time the baselines (where :mod:`isotrack.core.baselines` exists).
    peers : bool or dict
        Also time the peers: True, those of :data:`PEERS` and
        :data:`isotrack.experiments.peers.BENCH_PEERS`; or a dict in the form of :data:`PEERS`.
    seeds : int
        Particles of the whole-sequence ``Tracker.track`` run of the default (0: none).
    track_frames : int, optional
        Frames of that run (default ``frames``), over the same time span.
    backend : {"numpy", "cupy"}
        The default configuration's backend (``"cupy"``: the solve on a GPU).
    user_runs : sequence of (scene, grid, frames, seeds)
        Runs as a user makes them (:func:`user_run`): values-only sequences
        through ``isotrack track`` in a fresh process (:data:`USER_FULL`).
    user_paper_frames : int
        Frames of the paper configuration beside each user run (none beside 3D runs
        finer than :data:`USER_PAPER_UP_TO`).
    user_repeat : int
        Runs of each user run's ``isotrack track``; its wall time is their median.
    workers : int or None
        Also run that sequence on ``workers`` threads and on as many processes,
        as a user with that many cores would (None: one per CPU when there are
        several; 0: not). The time targets take the fastest of the serial and
        parallel runs: wall time for the whole sequence divided by its frames.
    progress : callable ``progress(str)``, optional

    Returns
    -------
    dict
        ``cases`` (one per grid: ``runs`` per configuration with ``mean``
        timings (s), ``time_per_frame``, ``iterations``, ``peak_bytes``,
        ``bytes_per_vertex``, ``error``; ``ratio`` paper / default;
        ``default_vs_paper``, the largest ``|V_default - V_paper| / |V_paper|``
        over the frames both ran), ``growth``
        exponents, ``targets``, ``peers``, ``machine``.

    Examples
    --------
    >>> rep = run(grids3d=(), grids2d=(40,), frames=2, seeds=0)   # doctest: +SKIP
    >>> rep["cases"][0]["ratio"] > 0                              # doctest: +SKIP
    True
    """

    if frames < 1:
        raise InputError(f"bench needs at least 1 frame, got {frames}")
    if workers is not None and workers < 0:
        raise InputError(f"bench workers must be 0 (none) or more, got {workers}")
    for n in list(grids3d) + list(grids2d):
        if n < 2 or 1.0 / (n - 1) > eps:
            raise InputError(f"bench grid {n} is too coarse for eps = {eps:g}: one cell "
                             f"(1/{n - 1}) must not exceed eps; use at least "
                             f"{math.ceil(1 / eps) + 1}")
    if peers is True:
        peers = _registered_peers()
    t0 = time.perf_counter()
    speed_start = machine_speed()
    cases = []
    for dim, grids, scene in ((2, grids2d, scene2d), (3, grids3d, scene3d)):
        for n in grids:
            cases.append(_case(scene, dim, int(n), int(frames), eps=eps, paper_frames=paper_frames,
                               baselines=baselines, peers=peers, seeds=seeds,
                               track_frames=track_frames, workers=workers,
                               backend=backend, progress=progress))
    growth = {name: _growth(cases, name) for name in ("default", "paper-cg")}
    users = [user_run(sc_, int(n), int(fr), int(sd), eps=eps, paper_frames=user_paper_frames,
                      backend=backend, progress=progress, repeat=user_repeat)
             for sc_, n, fr, sd in user_runs]
    return {
        "mode": mode,
        "backend": backend,
        "eps": eps,
        "frames": int(frames),
        "rtol": _default_rtol(),
        "machine": {"cpus": cpu_count(), "python": platform.python_version(),
                    "numpy": np.__version__, "platform": platform.platform(),
                    "speed": {"start": speed_start, "end": machine_speed()}},
        "cases": cases,
        "growth": growth,
        "user_runs": users,
        "targets": _targets(cases, growth, users),
        "peers": {f"{c['scene']} {c['grid']}": c["peers"] for c in cases if c.get("peers")},
        "wall_s": time.perf_counter() - t0,
    }


#: The machine's speed now, by two fixed workloads that do not depend on isotrack's code:
#: a pass over memory (numpy's add of two arrays of ``SPEED_WORDS`` doubles into a third)
#: and Python's interpreter (``SPEED_STEPS`` additions in a loop), each the min of
#: ``SPEED_REPEAT`` runs. A shared machine has slow phases (this project's two-core one
#: ran at half speed for tens of minutes): two reports' times compare where these do.
SPEED_WORDS = 1 << 23
SPEED_STEPS = 200_000
SPEED_REPEAT = 5


def machine_speed() -> dict:
    """``{"memory_ms", "interpreter_ms"}``: the two reference workloads (:data:`SPEED_WORDS`,
    :data:`SPEED_STEPS`), the min of :data:`SPEED_REPEAT` runs each, in milliseconds.

    On this project's two-core machine the interpreter's figure is 4.9-5.3 ms in its
    normal phases and 9-11 ms in its slow ones, when a 75^3 values-only field takes
    100-150 ms instead of 70-76 (140 pairs over 90 s: correlation 0.84)."""
    a = np.ones(SPEED_WORDS)
    b = np.ones(SPEED_WORDS)
    c = np.empty(SPEED_WORDS)
    memory, interp = [], []
    for _ in range(SPEED_REPEAT):
        t0 = time.perf_counter()
        np.add(a, b, out=c)
        t1 = time.perf_counter()
        acc = 0
        for k in range(SPEED_STEPS):
            acc += k
        t2 = time.perf_counter()
        memory.append(t1 - t0)
        interp.append(t2 - t1)
    return {"memory_ms": 1e3 * min(memory), "interpreter_ms": 1e3 * min(interp)}


def _default_rtol() -> float:
    """The default tolerance on the bench's scenes (analytic, exact derivatives)."""

    sc = scenes.get(SCENES[2], grid=8, frames=2)
    return Tracker(sc.levelset, sc.grid).rtol


def _targets(cases, growth, users=()) -> list:
    found = {}
    for u in users:
        found[f"user_{u['scene']}_{u['grid']}"] = u["wall_s_per_frame"]
        if u.get("peak_rss_bytes") is not None:
            found[f"user_peak_{u['scene']}_{u['grid']}"] = _gb(u["peak_rss_bytes"])
    rigid = {u["grid"]: u["wall_s_per_frame"] for u in users if u["scene"] == "ellipsoid-rotate"}
    for u in users:
        if u["scene"] == "ellipsoid-shear" and u["grid"] == 75 and 75 in rigid:
            found["shear_ratio"] = u["wall_s_per_frame"] / rigid[75]
    for c in cases:
        r = c["runs"]["default"]
        # as a user runs it: the whole sequence's wall time per frame, serial or on all
        # cores, whichever is faster; the per-frame sum where no sequence was tracked
        user = [r[k] for k in ("track_s_per_frame", "track_threads_s_per_frame",
                               "track_parallel_s_per_frame") if k in r]
        found[f"time{c['dim']}d{c['grid']}"] = min(user) if user else r["time_per_frame"]
        found["bytes_per_vertex"] = max(found.get("bytes_per_vertex", 0.0), r["bytes_per_vertex"])
    if growth.get("default") is not None and sum(c["dim"] == 3 for c in cases) >= 3:
        found["growth"] = growth["default"]
    return [{"target": text, "value": found[key], "limit": limit, "met": found[key] <= limit}
            for text, key, limit in TARGETS if key in found]


# ------------------------------------------------------------------ report
def _gb(nbytes):
    return None if nbytes is None else nbytes / 1e9


def _num(v, fmt) -> str:
    return format(v, fmt) if v is not None else format("-", ">" + fmt.split(".")[0])


def _speed_line(machine) -> str:
    """The machine's speed at the start and the end of the bench (:func:`machine_speed`)."""
    sp_ = machine.get("speed")
    if not sp_:
        return "machine speed: not measured"
    a, b = sp_["start"], sp_["end"]
    mb = 8 * SPEED_WORDS >> 20
    return (f"machine speed (compare two reports' times where these agree): a {mb} MB "
            f"numpy add {a['memory_ms']:.1f} ms, {SPEED_STEPS:,} Python additions "
            f"{a['interpreter_ms']:.1f} ms at the start; {b['memory_ms']:.1f} and "
            f"{b['interpreter_ms']:.1f} ms at the end")


def format_report(rep: dict) -> str:
    """The report as a table for people."""
    m = rep["machine"]
    lines = [f"isotrack bench ({rep['mode']}): eps = {rep['eps']:.6g}, {rep['frames']} frames "
             f"per case, rtol {rep['rtol']:g}; {m['cpus']} CPUs, numpy {m['numpy']}",
             "times are seconds per frame; error = max |V - V_exact| / max |V_exact| "
             "at the band vertices",
             _speed_line(m),
             "",
             f"{'case':22s} {'config':13s} {'band':>7s} {'assem':>7s} {'solve':>7s} "
             f"{'total':>8s} {'iters':>6s} {'MiB':>7s} {'B/vert':>7s} {'error':>8s}"]
    for c in rep["cases"]:
        label = f"{c['scene']} {c['grid']}^{c['dim']}"
        lines.append(f"{label:22s} band vertices: {c['band_vertices']:,.0f}")
        for name, r in c["runs"].items():
            if "skipped" in r:
                lines.append(f"{'':22s} {name:13s} skipped ({r['skipped']})")
                continue
            mm = r["mean"]
            flag = "" if r["converged"] else "  NOT CONVERGED"
            lines.append(f"{'':22s} {name:13s} {mm.get('band', 0):7.4f} "
                         f"{mm.get('assembly', 0):7.4f} {mm.get('solve', 0):7.4f} "
                         f"{r['time_per_frame']:8.4f} {r['iterations']:6.0f} "
                         f"{r['peak_bytes'] / 2**20:7.1f} {r['bytes_per_vertex']:7.0f} "
                         f"{_num(r['error'], '8.1e')}{flag}")
        d = c["runs"]["default"]
        extra = ""
        if "track_s_per_frame" in d:
            extra = (f"\n{'':22s} whole sequence of {d['track_frames']} frames (track): "
                     f"{d['track_s_per_frame']:.4f} s per frame serial")
            for kind, what in (("threads", "threads"), ("parallel", "processes")):
                if f"track_{kind}_s_per_frame" in d:
                    same = ("same floats" if d[f"track_{kind}_identical"]
                            else "NOT THE SAME FLOATS")
                    extra += (f", {d[f'track_{kind}_s_per_frame']:.4f} on {d['track_workers']} "
                              f"{what} ({same})")
            extra += f"; {100 * d['track_alive']:.0f}% of particles followed to the end"
            if "track_error" in d:
                extra += f" (error {d['track_error']:.1e} of the size)"
        lines.append(f"{'':22s} speed ratio paper/default {c['ratio']:.1f}x; default vs paper "
                     f"field {c['default_vs_paper']:.1e} relative{extra}")
    if rep.get("user_runs"):
        lines.append("")
        lines.append("runs as a user makes them: a values-only sequence (make-scene), then "
                     "`isotrack track` with every default in a fresh process")
        lines.append("  wall = that process / frames (start-up and file reading included; "
                     "of several runs, their median, the range after it); split = per-frame "
                     "means of the same run in this process")
        lines.append(f"  start = what the run costs whatever its length and after = what each "
                     f"frame adds (s), from the same command on its first {SHORT_FRAMES} frames")
        lines.append("  peak GB = that process's largest resident memory (as /usr/bin/time "
                     "reports it)")
        labels = [f"{u['scene']} {u['grid']}^{u['dim']}" for u in rep["user_runs"]]
        width = max([24] + [len(x) for x in labels])  # the case column fits every name
        lines.append(f"  {'case':{width}s} {'wall':>7s} {'start':>6s} {'after':>7s} "
                     f"{'band':>7s} {'assem':>7s} {'solve':>7s} "
                     f"{'step':>7s} {'iters':>6s} {'error':>8s} {'peak GB':>8s}   "
                     "paper config per frame")
        for u, label in zip(rep["user_runs"], labels):
            sp_ = u["split"]
            paper = "-"
            if u["paper"]:
                pm = u["paper"]["mean"]
                paper = (f"{u['paper']['time_per_frame']:.3f} s (band {pm['band']:.3f}, "
                         f"assembly {pm['assembly']:.3f}, solve {pm['solve']:.3f}; "
                         f"{u['paper']['iterations']:.0f} CG iterations; "
                         f"{u['paper']['time_per_frame'] / u['wall_s_per_frame']:.0f}x)")
            lines.append(f"  {label:{width}s} {u['wall_s_per_frame']:7.4f} "
                         f"{_num(u.get('startup_s'), '6.2f')} "
                         f"{_num(u.get('after_startup_s_per_frame'), '7.4f')} "
                         f"{sp_.get('band', 0):7.4f} "
                         f"{sp_.get('assembly', 0):7.4f} {sp_.get('solve', 0):7.4f} "
                         f"{sp_.get('stepping', 0):7.4f} {u['iterations']:6.1f} "
                         f"{_num(u['error'], '8.1e')} "
                         f"{_num(_gb(u.get('peak_rss_bytes')), '8.2f')}   {paper}"
                         + _wall_range(u))
    g = rep["growth"]
    if any(v is not None for v in g.values()):
        lines.append("")
        lines.append("growth exponent of time per frame vs band vertices (3D): " + ", ".join(
            f"{k} {v:.2f}" for k, v in g.items() if v is not None))
    if rep["targets"]:
        lines.append("")
        lines.append("targets:")
        for tg in rep["targets"]:
            lines.append(f"  {'met    ' if tg['met'] else 'NOT MET'} {tg['target']}: "
                         f"{tg['value']:.4g} (limit {tg['limit']:g})")
    if rep["peers"]:
        lines.append("")
        lines.append("peers:")
        for case, res in rep["peers"].items():
            for name, r in res.items():
                if "per_frame_s" in r:
                    err = f", error {r['error']:.1e} of the size" if "error" in r else ""
                    lines.append(f"  {case:22s} {name:16s} {r['per_frame_s']:.4f} s per frame"
                                 f"{err}")
                else:
                    lines.append(f"  {case:22s} {name:16s} {r}")
    lines.append("")
    lines.append(f"bench wall time {rep['wall_s']:.1f} s")
    return "\n".join(lines)
