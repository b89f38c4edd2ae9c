"""Frames in parallel: the per-frame field solves on other processes or machines.

The field solves of different frames are independent (docs/architecture.md);
only the integrator is sequential. :func:`field_stream` computes
``tracker.field(t)`` for each ``t`` somewhere else and yields the fields in
time order, with a bounded number of frames in flight so that memory stays
bounded however long the sequence is. :meth:`Tracker.fields` (and so
:meth:`Tracker.track`) calls it when given a ``scheduler``:

- ``"threads"`` (or ``"threads:N"``): ``N`` threads of this process (default
  one per available core). No start-up and nothing shipped; the compiled
  kernels (fast marching among them: scikit-fmm's own march holds the GIL)
  and sparse products release the GIL, so in 3D two threads give 1.6-1.7x
  on two cores (a values-only 75^3 sequence, 51 frames: 0.21-0.22 -> 0.12-0.14
  s per frame); in 2D from :data:`THREADS_2D_FROM` band vertices (below, the frames are
  too small for threads to gain);
- ``"processes"`` or an int ``N``: a local pool of ``N`` processes
  (``"processes"``: one per available core), :mod:`concurrent.futures`;
- ``"tcp://HOST:PORT"`` (or a ``distributed.Client``): an existing
  dask.distributed cluster; every frame is one task (needs the ``dask`` extra,
  ``pip install 'isotrack[dask]'``, and isotrack installed on the workers).

What is shipped. The tracker goes to every worker once, as a small recipe:
its options and grid, and its level set, except that a sequence read from a
file (``ls.source = (format name, path)``, set by the format's reader)
travels as that reference and the worker re-opens the file itself (see
the table of :mod:`isotrack.core.formats`). Analytic level sets (closures) travel with cloudpickle.
What comes back per frame is only what the integrator needs: the band
vertices, the band simplices as flat indices, the vertex data and values,
the solve info and timings; the grid-sized arrays of the :class:`Band` are
rebuilt here. The worker runs the same code on the same data, so the fields
are the same floats as in the serial run; a worker whose isotrack code differs
from this process's (version and a hash of the pipeline's source) refuses the job.

Local pools start their processes with "forkserver" (or "spawn"), never
"fork", so a script that uses one must guard its entry point with
``if __name__ == "__main__":``, as always with multiprocessing.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import pickle
import threading
import uuid
from collections import OrderedDict, deque
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from . import formats
from .band import Band, SimplexIndex, VertexIndex
from .errors import InputError
from .field import VelocityField

__all__ = ["field_stream", "parse_scheduler", "default_scheduler", "cpu_count",
           "available_memory", "frames_that_fit", "FRAME_BYTES_PER_VERTEX", "MEMORY_SHARE",
           "pack_field", "unpack_field"]


try:
    __version__ = version("isotrack")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "unknown"

#: How long to try to reach a dask scheduler before giving up.
CONNECT_TIMEOUT = "20s"


# ------------------------------------------------------------ scheduler spec
def parse_scheduler(scheduler):
    """Normalise a scheduler spec: ``("processes", n)`` or ``("dask", address_or_client)``.

    Parameters
    ----------
    scheduler : "threads", "threads:N", "processes", int >= 1, "tcp://HOST:PORT" or a
        ``distributed.Client``

    Examples
    --------
    >>> parse_scheduler(2)
    ('processes', 2)
    >>> parse_scheduler("threads:3")
    ('threads', 3)
    >>> parse_scheduler("tcp://127.0.0.1:8786")
    ('dask', 'tcp://127.0.0.1:8786')
    """
    if isinstance(scheduler, bool):
        raise ValueError(f"scheduler must be 'threads', 'processes', a number of processes "
                         f"or 'tcp://HOST:PORT', got {scheduler!r}")
    if isinstance(scheduler, (int, np.integer)):
        if scheduler < 1:
            raise ValueError(f"the number of worker processes must be at least 1, "
                             f"got {scheduler}")
        return "processes", int(scheduler)
    if isinstance(scheduler, str):
        if scheduler == "processes":
            return "processes", cpu_count()
        if scheduler == "threads":
            return "threads", cpu_count()
        if scheduler.startswith("threads:"):
            n = scheduler.split(":", 1)[1]
            if not (n.isdigit() and int(n) >= 1):
                raise ValueError(f"scheduler 'threads:N' needs a number of threads N >= 1, "
                                 f"got {scheduler!r}")
            return "threads", int(n)
        if scheduler.startswith(("tcp://", "tls://")) and len(scheduler.split("://", 1)[1]):
            return "dask", scheduler
        raise ValueError(f"scheduler must be 'threads', 'processes', a number of processes "
                         f"or 'tcp://HOST:PORT', got {scheduler!r}")
    if hasattr(scheduler, "submit") and hasattr(scheduler, "scatter"):
        return "dask", scheduler
    raise ValueError(f"scheduler must be 'threads', 'processes', a number of processes or "
                     f"'tcp://HOST:PORT', got {scheduler!r}")


#: Band vertices from which 2D frames run in threads by default. Smaller 2D frames spend
#: too much of their time holding Python's lock for threads to gain. Whole tracks in one
#: process, two cores, the median of five with the two alternating, s a frame in this
#: thread -> two threads (the same floats): the rotating ellipse of make-scene at 100^2
#: (1440 vertices) 0.0113 -> 0.0155, 120^2 (2096) 0.0125 -> 0.0124, 200^2 (5860) 0.0253
#: -> 0.0207, 400^2 (23.6k) 0.105 -> 0.080; a cell of the bundled segmentation (2252)
#: 0.039 -> 0.032.
THREADS_2D_FROM = 2_000


def default_scheduler(dim: int, band_vertices: int | None = None):
    """Where frames run by default: threads, one per core, in 3D, and in 2D for bands of
    at least :data:`THREADS_2D_FROM` vertices (``band_vertices``: a frame's, None for
    unknown); otherwise in this thread.
    """
    n = cpu_count()
    big = dim == 3 or (band_vertices is not None and band_vertices >= THREADS_2D_FROM)
    return f"threads:{n}" if big and n > 1 else None


#: Memory one 3D frame takes in its solve, per band vertex, beyond the process and the frames
#: it reads, with a margin of half as much again (measured: a values-only 256^3 ellipsoid
#: frame, 448k band vertices, peaks 0.58 GB above them, 1.3 KB a vertex: the coarse space
#: 160 MB, the stiffness with shared blocks 85 MB, the two-level solver, the vectors; 0.92
#: GB with a copy of every stiffness block, when this was 3 KB).
FRAME_BYTES_PER_VERTEX = 2_000
#: Share of the memory available at the start that the frames in flight may take by default.
MEMORY_SHARE = 0.6


def available_memory() -> int | None:
    """Bytes of memory available for new allocations (Linux's MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def frames_that_fit(n: int, frame_bytes: float, budget: float) -> int:
    """How many of ``n`` frames of ``frame_bytes`` each fit in ``budget`` bytes at once (>= 1).

    >>> frames_that_fit(8, 2.7e9, 6e9)
    2
    """
    if frame_bytes <= 0:
        return int(n)
    return int(max(1, min(int(n), budget // frame_bytes)))


def cpu_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------ what is shipped
class _SourceRef:
    """A sequence file that a worker re-opens instead of receiving its frames."""

    def __init__(self, fmt, path, times, grid):
        self.fmt, self.path = str(fmt), str(path)
        self.times, self.grid = np.asarray(times, float), grid

    def open(self):
        ls = formats.by_name(self.fmt).load_sequence(self.path)
        if ls.grid != self.grid or not np.array_equal(ls.times, self.times):
            raise InputError(f"{self.path}: the file the worker read is not the sequence being "
                             "tracked (other grid or times)")
        return ls


#: Modules that never run in a worker's frame (command line, reports, scene makers, the
#: integrator's helpers): left out of the code fingerprint.
_NOT_IN_WORKERS = {"__init__", "__main__", "cli", "bench", "plot", "scenes", "paper_scenes",
                   "meshsdf", "seeding", "topology"}


def _code_fingerprint() -> str:
    """Hash of isotrack's version and the source of the per-frame pipeline.

    Workers must run the same code to give the same floats. Analytic level
    sets travel by value (cloudpickle), so the scene modules are not included.
    """

    h = hashlib.sha256(__version__.encode())
    for p in sorted(Path(__file__).parent.glob("*.py")):
        if p.stem not in _NOT_IN_WORKERS:
            h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()[:16]


_FINGERPRINT = _code_fingerprint()  # at import, as close as can be to the code in memory


def _dumps(obj) -> bytes:
    try:
        return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    except (pickle.PicklingError, AttributeError, TypeError) as e:
        try:
            import cloudpickle
        except ImportError:
            raise ValueError(f"this level set cannot be sent to worker processes ({e}); "
                             "install cloudpickle (pip install 'isotrack[dask]') or track a "
                             "sampled sequence") from None
        return cloudpickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _recipe(tracker) -> bytes:
    """The tracker as bytes that rebuild it on a worker (the file, not its frames)."""
    state = dict(tracker.__dict__)
    ls = state["ls"]
    src = getattr(ls, "source", None)
    if src is not None:
        fmt, path = src
        state["ls"] = _SourceRef(fmt, path, ls.times, ls.grid)
    elif hasattr(ls, "_cache"):  # a sampled sequence in memory: no cached frames
        ls = object.__new__(type(ls))
        ls.__dict__.update(state["ls"].__dict__, _cache=OrderedDict())
        state["ls"] = ls
    return _dumps((_FINGERPRINT, type(tracker), state))


_TRACKERS: OrderedDict[str, object] = OrderedDict()
_LOCK = threading.Lock()


def _worker_tracker(token: str, recipe: bytes):
    """The tracker of ``token`` in this worker process (built once, kept for a few jobs)."""
    with _LOCK:
        tr = _TRACKERS.get(token)
        if tr is None:
            code, cls, state = pickle.loads(recipe)
            if code != _FINGERPRINT:
                raise InputError(f"the worker runs other isotrack code (version {__version__}, "
                                 f"code {_FINGERPRINT}) than the tracking process (code {code}): "
                                 "install the same isotrack on the workers (or, if its files "
                                 "were edited during the run, start the run again)")
            if isinstance(state["ls"], _SourceRef):
                state["ls"] = state["ls"].open()
            tr = cls.__new__(cls)
            tr.__dict__.update(state)
            _TRACKERS[token] = tr
            while len(_TRACKERS) > 2:
                _TRACKERS.popitem(last=False)
        return tr


def pack_field(field) -> dict:
    """What the integrator needs of a :class:`VelocityField`, without grid-sized arrays.

    Returns a dict of small arrays (band vertices, band simplices as flat
    indices into ``band.simplex_mask``, vertex data, vertex values), the
    solve info and timings and the continuity summary ``modes`` (or None);
    :func:`unpack_field` rebuilds the same field.
    """
    b = field.band
    n = b.grid.n_cells * b.grid.n_simplex_types
    flat = b.simplex_indices()
    return dict(time=field.time, info=field.info, timings=dict(field.timings),
                vertex_values=field.vertex_values, vertices=b.vertices,
                simplices=flat.astype(np.int32 if n < 2**31 else np.int64),
                F=b.F, grad=b.grad, dt=b.dt, critical=b.critical,
                modes=getattr(field, "modes", None),
                gradient_order=getattr(field, "gradient_order", 2))


def unpack_field(payload: dict, grid):
    """The :class:`VelocityField` that :func:`pack_field` packed, on ``grid``."""

    verts = payload["vertices"]
    mask = SimplexIndex(payload["simplices"], (grid.n_cells, grid.n_simplex_types))
    band = Band(grid, mask, verts, VertexIndex(verts, grid.n_vertices),  # compact, as the
                payload["F"], payload["grad"], payload["dt"], payload["critical"])  # tracker's
    out = VelocityField(band, payload["vertex_values"], time=payload["time"],
                        info=payload["info"], timings=payload["timings"])
    out.modes = payload.get("modes")  # the continuity summary, where the tracker made one
    out.gradient_order = payload.get("gradient_order", 2)
    return out


def _frame_task(token: str, recipe: bytes, t: float) -> dict:
    """One frame on a worker: the field at ``t``, packed."""
    return pack_field(_worker_tracker(token, recipe).field(t))


# ------------------------------------------------------------------ streams
def field_stream(tracker, times, scheduler, *, window=None):
    """The fields ``tracker.field(t)`` for ``t`` in ``times``, computed by ``scheduler``, in order.

    Parameters
    ----------
    tracker : Tracker
    times : (T,) float array
    scheduler : "processes", int >= 1, "tcp://HOST:PORT" or a ``distributed.Client``
        See the module docstring.
    window : int, optional
        Most frames in flight (submitted, not yet yielded); default twice
        the number of workers. Memory holds at most ``window`` fields.

    Yields
    ------
    VelocityField
        The same floats as ``tracker.field(t)`` in this process.

    Examples
    --------
    >>> from isotrack import Tracker, scenes
    >>> sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    >>> tr = Tracker(sc.levelset, sc.grid)
    >>> fields = list(field_stream(tr, sc.times, 2))     # doctest: +SKIP
    """
    kind, target = parse_scheduler(scheduler)
    times = [float(t) for t in np.asarray(times, dtype=float).reshape(-1)]
    if kind == "threads":
        yield from _thread_stream(tracker, times, target, window)
    elif kind == "processes":
        yield from _pool_stream(tracker, times, target, window)
    else:
        yield from _dask_stream(tracker, times, target, window)


def _pool_init(token, recipe, blas_threads):
    global _POOL_JOB
    _POOL_JOB = (token, recipe)  # the tracker is built by the first task (errors reach it)
    try:  # the cores shared out: N processes x (cores / N) BLAS threads, not N x cores
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=blas_threads)


_POOL_JOB = None


def _pool_task(t):
    return _frame_task(*_POOL_JOB, t)


def _in_order(submit, times, window, fetch, grid, cancel, unpack=unpack_field):
    """Submit ``times`` with at most ``window`` in flight; yield unpacked fields in order."""
    pending = deque()
    it = iter(times)
    try:
        for t in it:
            pending.append(submit(t))
            if len(pending) >= window:
                break
        while pending:
            fut = pending.popleft()
            for t in it:  # keep the window full
                pending.append(submit(t))
                break
            yield unpack(fetch(fut), grid)
    finally:
        for fut in pending:
            cancel(fut)


def _thread_stream(tracker, times, n, window):

    from threadpoolctl import threadpool_limits

    # the frames share the cores out; BLAS threads on top of them only contend
    # (75^3 on two cores: 0.144 s per frame with BLAS's own threads, 0.110 without)
    limits = threadpool_limits(limits=1)
    ex = ThreadPoolExecutor(max_workers=n, thread_name_prefix="isotrack-frame")
    try:
        yield from _in_order(lambda t: ex.submit(tracker.field, t), times, window or n + 1,
                             lambda f: f.result(), tracker.grid, lambda f: f.cancel(),
                             unpack=lambda field, grid: field)
    finally:
        ex.shutdown(wait=True, cancel_futures=True)
        limits.restore_original_limits()


def _pool_stream(tracker, times, n, window):

    recipe = _recipe(tracker)
    token = uuid.uuid4().hex
    # never fork: forking a process that runs threads (BLAS, an event loop) can deadlock
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    ex = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context(method),
                             initializer=_pool_init,
                             initargs=(token, recipe, max(1, cpu_count() // n)))
    try:
        yield from _in_order(lambda t: ex.submit(_pool_task, t), times, window or 2 * n,
                             lambda f: f.result(), tracker.grid, lambda f: f.cancel())
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _dask_stream(tracker, times, target, window):
    try:
        import distributed
    except ImportError:
        raise InputError("a dask scheduler needs dask.distributed: "
                         "pip install 'isotrack[dask]'") from None
    own = isinstance(target, str)
    if own:
        try:
            client = distributed.Client(target, timeout=CONNECT_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise InputError(f"cannot reach the dask scheduler at {target}: {e}") from None
    else:
        client = target
    try:
        try:
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            raise InputError(f"the dask scheduler at {client.scheduler.address} has no "
                             "workers (waited 60 s)") from None
        n = max(1, sum(client.nthreads().values()))
        token = uuid.uuid4().hex
        recipe = client.scatter(_recipe(tracker), broadcast=True, hash=False)
        count = iter(range(len(times)))

        def submit(t):
            return client.submit(_frame_task, token, recipe, t, pure=False,
                                 key=f"isotrack-frame-{next(count)}-{token}")

        def fetch(fut):
            out = fut.result()
            fut.release()
            return out

        yield from _in_order(submit, times, window or 2 * n, fetch, tracker.grid,
                             lambda f: f.cancel())
    finally:
        if own:
            client.close()
