"""Wall time of a tracked sequence on a dask.distributed cluster with 1 and 2 workers.

    python benchmarks/dask_scaling.py [--grid 75] [--frames 50]

Starts a real ``dask scheduler`` and N ``dask worker`` processes (one thread
each) on 127.0.0.1, tracks a sampled sequence file through
``Tracker.track(scheduler="tcp://127.0.0.1:PORT")`` (the workers read the
file themselves; only the fields come back), stops the cluster, and compares
the wall time and the trajectories with the serial run in this process.
Cluster start-up is not counted; connecting the client is.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from isotrack import Tracker, scenes
from isotrack.io import load_sequence


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cluster(n_workers: int, work: Path):
    """Start a scheduler and ``n_workers`` workers on 127.0.0.1; returns (address, processes)."""
    import distributed

    exe = Path(sys.executable).with_name("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    log = open(work / f"log{n_workers}.txt", "w")
    procs = [subprocess.Popen([str(exe), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=env, stdout=log, stderr=log)]
    for k in range(n_workers):
        procs.append(subprocess.Popen(
            [str(exe), "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
             "--no-dashboard", "--local-directory", str(work / f"w{n_workers}-{k}")],
            env=env, stdout=log, stderr=log))
    deadline = time.monotonic() + 60
    while True:
        try:
            with distributed.Client(address, timeout="5s", set_as_default=False) as c:
                c.wait_for_workers(n_workers, timeout=60)
            return address, procs, log
        except (OSError, TimeoutError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _stop(address, procs, log):
    import distributed

    try:
        with distributed.Client(address, timeout="5s", set_as_default=False) as c:
            c.shutdown()
    except (OSError, TimeoutError):
        pass
    for p in reversed(procs):
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    log.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=75)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--seeds", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        sc = scenes.get("ellipsoid-rotate", grid=args.grid, frames=args.frames)
        path = work / "seq.npz"
        sc.levelset.sample(sc.grid, sc.times).save(path)
        x0 = sc.seeds(args.seeds)
        tr = Tracker(load_sequence(path))
        t0 = time.perf_counter()
        ref = tr.track(x0)
        serial = time.perf_counter() - t0
        print(f"{args.grid}^3, {args.frames} frames (values only, FD derivatives): "
              f"serial in this process {serial:.1f} s ({serial / args.frames:.3f} s per frame)")
        for n in (1, 2):
            address, procs, log = _cluster(n, work)
            try:
                t0 = time.perf_counter()
                res = Tracker(load_sequence(path)).track(x0, scheduler=address)
                wall = time.perf_counter() - t0
            finally:
                _stop(address, procs, log)
            same = np.array_equal(res.positions, ref.positions)
            print(f"dask, {n} worker(s) on 127.0.0.1: {wall:.1f} s ({wall / args.frames:.3f} s per "
                  f"frame), {'same floats as serial' if same else 'NOT THE SAME FLOATS'}")


if __name__ == "__main__":
    main()
