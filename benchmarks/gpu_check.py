"""The GPU check: everything a machine with an NVIDIA GPU has to say, in one run.

    PYTHONPATH=src python3 benchmarks/gpu_check.py --out DIR     # on the GPU machine
    python benchmarks/gpu_check.py --dry-run --grids 32,48        # anywhere: the code path

It prints, and with ``--out`` writes to ``DIR/gpu_check.txt`` and ``DIR/gpu_check.json``:

1. the machine: the GPU, CuPy and CUDA, numpy, scipy, numba, the CPU cores;
2. the CUDA tests (``pytest tests/test_gpu.py``, which skip where no device is
   seen): their summary line, skips included;
3. per grid (default 128, 256 and 384 vertices a side), on a values-only
   sequence (the rotating ellipsoid sampled on the grid, as ``make-scene``
   writes it, ``--frames`` + 4 frames of its 51-frame time axis): the field
   of ``--frames`` frames with ``backend="numpy"`` and ``backend="cupy"`` in
   this process, alternated, after one field of each to warm up: seconds a
   field (min and median) and fields per second, the GPU run's band /
   assembly / solve split, the iterations of each, and the GPU field against
   the CPU one (max |V_gpu - V_cpu| / max |V_cpu|; the device smooths by
   block-Jacobi where the host takes Gauss-Seidel, so they agree to the
   solver's tolerance, 1e-4 on sampled data, not to round-off). One field at
   a time on either: ``isotrack track`` solves several frames at once in
   threads on a CPU of many cores, so a track's CPU fields a second are more.

4. per grid of ``--track-grids`` (default 128 and 256): a whole track of a
   ``--track-frames``-frame sequence (default 16) by each backend, as ``isotrack
   track`` runs it (``Tracker.track``: frames in threads, one per core, so that
   the host's bands and assemblies overlap the device's solves): seconds and
   frames a second.

The target it reports: 256^3 at 10 frames a second or more on the GPU, by
one field or by a whole track, whichever is faster. Only
the linear solve runs on the device (:mod:`isotrack.core.gpu`); the band and
the assembly stay on the host, and the split says how much of a field they
are.

``--dry-run`` runs the "cupy" column through the device code on the numpy
modules, for a machine without a GPU: its figures say nothing about a GPU.
Without a device and without ``--dry-run`` the script says so on one line
and runs the CPU column alone.

A backend that raises is reported with the last lines of its error and
dropped; the rest goes on, and the files are written after each grid, so a
run stopped at its time limit keeps the grids it finished. The exit code is
0 where the tests passed and no backend failed.

On a fresh machine numba compiles the kernels once (about 40 s), in the
CUDA tests or the first warm-up field; CuPy compiles its own on their first use.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGET_GRID, TARGET_FPS = 256, 10.0
TESTS_TIMEOUT = 300  # s: the CUDA tests, numba's first compilation included


def machine(device: bool) -> dict:
    """Versions and the GPU's name (None without a device)."""
    import numba
    import scipy

    out = {"python": platform.python_version(), "numpy": np.__version__,
           "scipy": scipy.__version__, "numba": numba.__version__,
           "cpu_cores": os.cpu_count(), "gpu": None, "cupy": None, "cuda_runtime": None}
    if device:
        import cupy

        props = cupy.cuda.runtime.getDeviceProperties(0)
        name = props["name"]
        out.update(gpu=name.decode() if isinstance(name, bytes) else str(name),
                   gpu_memory_gib=props["totalGlobalMem"] / 2**30, cupy=cupy.__version__,
                   cuda_runtime=cupy.cuda.runtime.runtimeGetVersion())
    return out


def has_device() -> bool:
    """Whether ``backend="cupy"`` can run here (:func:`isotrack.core.gpu.array_modules`)."""
    from isotrack.core.errors import InputError
    from isotrack.core.gpu import array_modules

    try:
        array_modules("cupy")
    except InputError:  # no CuPy, or no device it can use
        return False
    return True


def cuda_tests() -> dict:
    """``pytest tests/test_gpu.py``: its exit code and summary line."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
           str(ROOT / "tests" / "test_gpu.py")]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "src"), env.get("PYTHONPATH"))
                                        if p)
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT,
                              timeout=TESTS_TIMEOUT)
    except subprocess.TimeoutExpired:
        return {"returncode": 1, "summary": f"stopped after {TESTS_TIMEOUT} s", "skipped": []}
    lines = [ln for ln in done.stdout.splitlines() if ln.strip()]
    skips = [ln for ln in lines if ln.startswith("SKIPPED")]
    return {"returncode": done.returncode, "summary": lines[-1] if lines else done.stderr[-300:],
            "skipped": skips}


def sequence(scene: str, grid: int, frames: int, sampled: int = 0):
    """A values-only sequence of ``max(frames + 4, sampled)`` frames of the scene's
    51-frame time axis, and the times of ``frames`` fields in it."""
    from isotrack import scenes

    sc = scenes.get(scene, grid=grid, frames=51)
    times = sc.times[: max(frames + 4, sampled)]
    return sc.levelset.sample(sc.grid, times), times[2: 2 + frames]


def track_rate(ls, backends, seeds: int, failed) -> dict:
    """A whole track of ``ls`` by each backend (``Tracker.track`` with its default
    scheduler: frames in threads, one per core), after the fields have warmed it up:
    its wall time and frames a second."""
    from isotrack.core.seeding import surface_points
    from isotrack.core.tracker import Tracker

    x0 = surface_points(ls, ls.grid, ls.times[0], seeds)
    out = {}
    for b in backends:
        if b in failed:
            continue
        try:
            t0 = time.perf_counter()
            res = Tracker(ls, backend=b).track(x0)
            wall = time.perf_counter() - t0
        except Exception:
            failed[b] = _last_lines()
            continue
        n = len(ls.times)
        out[b] = {"frames": n, "wall_s": wall, "s_per_frame": wall / n,
                  "frames_per_s": n / wall,
                  "iterations": float(np.mean(res.stats["iterations"]))}
    return out


def compare(ls, times, backends, failed) -> dict:
    """Fields of ``times`` by each backend, alternated, after one warm-up field each.

    A backend that raises is dropped (from this grid and the next: ``failed`` maps
    it to the error's last lines) and the others go on."""
    from isotrack.core.tracker import Tracker

    trackers = {}
    for b in backends:  # numba's (and CuPy's) first calls: not timed
        try:
            trackers[b] = Tracker(ls, backend=b)
            trackers[b].field(times[0])
        except Exception:
            failed[b] = _last_lines()
            trackers.pop(b, None)
    backends = [b for b in backends if b in trackers]
    rec = {b: {"wall": [], "split": [], "iterations": [], "method": None} for b in backends}
    worst = None
    for k, t in enumerate(times):
        order = backends if k % 2 == 0 else backends[::-1]
        got = {}
        for b in order:
            if b in failed:
                continue
            t0 = time.perf_counter()
            try:
                f = trackers[b].field(t)
            except Exception:
                failed[b] = _last_lines()
                continue
            rec[b]["wall"].append(time.perf_counter() - t0)
            rec[b]["split"].append(dict(f.timings))
            rec[b]["iterations"].append(int(f.info.iterations))
            rec[b]["method"] = f.info.method
            rec[b]["band_vertices"] = int(f.band.n_vertices)
            got[b] = f.vertex_values
        if len(got) == 2:
            V, W = got[backends[1]], got[backends[0]]
            worst = max(worst or 0.0, float(np.abs(V - W).max() / np.abs(W).max()))
    out = {}
    for b, r in rec.items():
        if not r["wall"]:
            continue
        w = np.array(r["wall"])
        split = {k: float(np.mean([s.get(k, 0.0) for s in r["split"]]))
                 for k in ("band", "assembly", "solve")}
        out[b] = {"s_per_field_min": float(w.min()), "s_per_field_median": float(np.median(w)),
                  "fields_per_s": float(1.0 / np.median(w)), "split": split,
                  "iterations": float(np.mean(r["iterations"])), "method": r["method"],
                  "band_vertices": r["band_vertices"]}
    if worst is not None:
        out["max_rel_difference"] = worst
    if "cupy" in out and "cupy" not in failed:
        try:  # what CuPy's pool holds after the grid's fields
            import cupy

            out["cupy"]["gpu_pool_gib"] = cupy.get_default_memory_pool().total_bytes() / 2**30
        except Exception:
            pass
    return out


def _last_lines(n: int = 4) -> list:
    """The last ``n`` lines of the exception being handled, without the carets."""
    lines = traceback.format_exc().strip().splitlines()
    return [ln.strip() for ln in lines if ln.strip(" ^~")][-n:]


def _num(v) -> str:
    return "-" if v is None else f"{v:.1e}"


def report(info: dict) -> str:
    m = info["machine"]
    what = ("dry run: the device code on the numpy modules" if info["dry_run"]
            else f"GPU: {m['gpu']}")
    lines = [f"isotrack GPU check ({what})",
             f"python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, numba {m['numba']}, "
             f"cupy {m['cupy']}, CUDA runtime {m['cuda_runtime']}, {m['cpu_cores']} CPU cores"]
    if info.get("tests"):
        lines.append(f"CUDA tests (tests/test_gpu.py): {info['tests']['summary']}")
        lines += [f"  {s}" for s in info["tests"]["skipped"]]
    if info.get("note"):
        lines.append(info["note"])
    for b, lines_ in info.get("failed", {}).items():
        lines.append(f"backend {b} failed: " + " | ".join(lines_))
    lines.append("")
    lines.append("grid   band vertices   CPU s/field (min, median)   fields/s   "
                 "GPU s/field (min, median)   fields/s   speed-up   GPU band / assembly / solve"
                 "   iterations CPU, GPU   max |V_gpu - V_cpu| / max |V_cpu|")
    for g, r in info["grids"].items():
        c, d = r.get("numpy"), r.get("cupy")
        if c is None:
            lines.append(f"{g:>4}^{info['dim']}  (the CPU column failed)")
            continue
        row = (f"{g:>4}^{info['dim']}  {c['band_vertices']:>12}   "
               f"{c['s_per_field_min']:9.3f} {c['s_per_field_median']:9.3f}   "
               f"{c['fields_per_s']:8.2f}")
        if d is not None:
            sp = d["split"]
            gain = c["s_per_field_median"] / d["s_per_field_median"]
            row += (f"   {d['s_per_field_min']:9.3f} {d['s_per_field_median']:9.3f}   "
                    f"{d['fields_per_s']:8.2f}   {gain:7.2f}x"
                    f"   {sp['band']:.3f} / {sp['assembly']:.3f} / {sp['solve']:.3f}"
                    f"   {c['iterations']:.1f}, {d['iterations']:.1f} ({d['method']})"
                    f"   {_num(r.get('max_rel_difference'))}")
        lines.append(row)
    tracks = {g: r["track"] for g, r in info["grids"].items() if r.get("track")}
    if tracks:
        lines.append("")
        lines.append(f"whole tracks (Tracker.track, frames in threads, one per core; "
                     f"{info['machine']['cpu_cores']} cores):")
        lines.append("grid   frames   CPU s a frame   frames/s   GPU s a frame   frames/s"
                     "   speed-up   iterations CPU, GPU")
        for g, t in tracks.items():
            c, d = t.get("numpy"), t.get("cupy")
            row = f"{g:>4}^{info['dim']}  {(c or d or {}).get('frames', 0):>6}"
            row += (f"   {c['s_per_frame']:13.3f}   {c['frames_per_s']:8.2f}" if c
                    else f"   {'-':>13}   {'-':>8}")
            if d is not None:
                gain = f"{c['s_per_frame'] / d['s_per_frame']:7.2f}x" if c else f"{'-':>8}"
                its = f"{c['iterations']:.1f}" if c else "-"
                row += (f"   {d['s_per_frame']:13.3f}   {d['frames_per_s']:8.2f}   {gain}"
                        f"   {its}, {d['iterations']:.1f}")
            lines.append(row)
    target = info["grids"].get(str(TARGET_GRID), {})
    if target.get("cupy") is not None and not info["dry_run"]:
        fps = target["cupy"]["fields_per_s"]
        whole = (target.get("track") or {}).get("cupy")
        both = f"one field {fps:.2f}"
        if whole is not None:
            both += f", a whole track's frames {whole['frames_per_s']:.2f}"
            fps = max(fps, whole["frames_per_s"])
        verdict = "met" if fps >= TARGET_FPS else "NOT MET"
        lines.append(f"\ntarget: {TARGET_GRID}^3 at {TARGET_FPS:g} frames a second or more on "
                     f"the GPU: {verdict} ({both} a second)")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="128,256,384", help="vertices a side, comma-separated")
    ap.add_argument("--frames", type=int, default=3, help="timed fields per grid and backend")
    ap.add_argument("--scene", default="ellipsoid-rotate", help="a built-in 3D scene")
    ap.add_argument("--out", type=Path, help="folder for gpu_check.txt and gpu_check.json")
    ap.add_argument("--dry-run", action="store_true",
                    help="run the cupy column on the numpy modules (no GPU needed)")
    ap.add_argument("--no-tests", action="store_true", help="skip pytest tests/test_gpu.py")
    ap.add_argument("--track-frames", type=int, default=16,
                    help="frames of the whole tracks (0: none)")
    ap.add_argument("--track-grids", default="128,256", help="grids of the whole tracks")
    ap.add_argument("--seeds", type=int, default=500, help="seeds of the whole tracks")
    args = ap.parse_args(argv)
    try:
        grids = [int(g) for g in args.grids.split(",") if g]
        track_grids = {int(g) for g in args.track_grids.split(",") if g}
    except ValueError:
        ap.error(f"--grids and --track-grids must be integers separated by commas, got "
                 f"{args.grids!r} and {args.track_grids!r}")
    if args.track_frames < 0 or args.seeds < 1:
        ap.error("--track-frames must be at least 0 and --seeds at least 1")
    if args.frames < 1:
        ap.error(f"--frames must be at least 1, got {args.frames}")
    sys.path.insert(0, str(ROOT / "src"))  # this checkout's isotrack, installed or not
    device = has_device()
    info = {"dry_run": bool(args.dry_run), "machine": machine(device), "grids": {}, "dim": 3}
    backends = ["numpy", "cupy"]
    if not args.dry_run and not device:
        info["note"] = "no CUDA device (or no CuPy) here: the CPU column alone"
        backends = ["numpy"]
    import isotrack.core.gpu as gpu

    real = gpu.array_modules
    if args.dry_run:  # the "cupy" column through the device code on the numpy modules
        gpu.array_modules = lambda b: real("numpy") if b == "cupy" else real(b)
    try:
        measure(info, args, grids, track_grids, backends)
    finally:
        gpu.array_modules = real
    print(report(info))
    tests_ok = args.no_tests or info["tests"]["returncode"] == 0
    return 0 if tests_ok and not info["failed"] else 1


def measure(info, args, grids, track_grids, backends) -> None:
    """The tests, then each grid's fields and tracks, into ``info`` (and ``args.out``)."""
    if info.get("note"):
        print(info["note"], flush=True)
    if not args.no_tests:
        info["tests"] = cuda_tests()
        print(f"CUDA tests: {info['tests']['summary']}", flush=True)
    failed = info["failed"] = {}  # backend -> the last lines of its error
    for g in grids:
        t0 = time.perf_counter()
        tracked = args.track_frames if g in track_grids else 0
        ls, times = sequence(args.scene, g, args.frames, tracked)
        t1 = time.perf_counter()
        info["dim"] = ls.grid.dim
        r = compare(ls, times, [b for b in backends if b not in failed], failed)
        r["sampling_s"] = t1 - t0
        if tracked:  # (the fields above loaded every kernel: the tracks time the frames)
            r["track"] = track_rate(ls, [b for b in backends if b not in failed],
                                    args.seeds, failed)
        info["grids"][str(g)] = r
        print(f"{g}: sampled in {t1 - t0:.1f} s, fields in {time.perf_counter() - t1:.1f} s",
              flush=True)
        del ls
        write(info, args.out)  # after each grid: a run stopped at its limit keeps these


def write(info, out):
    """The report and its JSON into ``out`` (None: nowhere)."""
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_check.txt").write_text(report(info) + "\n")
    (out / "gpu_check.json").write_text(json.dumps(info, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
