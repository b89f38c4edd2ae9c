"""Level-set sequences F_t: analytic functions or samples on a grid.

Both kinds answer the same questions, which is all the rest of the pipeline
asks (paper section 3.1, inside negative: Omega_t = {F_t <= 0}):

- :meth:`grid_values` - F_t at every grid vertex (for fast marching);
- :meth:`vertex_data` - F_t, grad F_t and dF_t/dt at chosen grid vertices
  (the per-frame data of the Killing system, section 4.1);
- :meth:`values`, :meth:`gradient`, :meth:`time_derivative` - the same at
  arbitrary points (for the integrator and its projection, section 4.3);
- sampled ones also :meth:`SampledLevelSet.vertex_surface_speeds` - the
  surface's own normal speeds, from its displacement along the normals
  (``Tracker(normal_speeds="surface")``).

Missing derivatives come from centered finite differences in space and in
time (in time of fourth order on five frames, second order on three next to
the ends, one-sided on three where a kink of F passes a vertex between two
frames), one-sided at the ends of the grid and of the sequence (in time of
second order on three frames, where the values are smooth in time).
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict

import numpy as np

from . import formats
from ._util import kinked, release_pages, row_norms
from .errors import InputError
from .grid import Grid, multilinear_stencil

__all__ = ["AnalyticLevelSet", "SampledLevelSet", "LevelSet", "DT_SMOOTH", "DT_SMOOTH_COARSE",
           "FRAME_CACHE_BYTES"]

#: The frames a sampled sequence keeps in memory (:meth:`SampledLevelSet.frame`): at most
#: six (the five of a time derivative, and the next), and no more than fit in this many
#: bytes, but always two. A 256^3 frame is 134 MB: six of them were 0.8 GB of a run's peak;
#: a frame read again from the operating system's file cache costs about 30 ms there,
#: against 10 s for its field. Where five frames do not fit, a time derivative reads the
#: other frames at its vertices alone (``SampledLevelSet._frame_values_at``): 0.13 s
#: against 0.76 s for the five-frame dF/dt of a 256^3 band, cold; so do the points' steps
#: (values and gradients at a few thousand vertices: 0.10 -> 0.04 s a frame at 256^3, where
#: they read two frames whole). Off a memory-mapped file, such frames are then not kept at
#: all: a frame that a field still holds (its band's values) is found there (a weak
#: reference), and nothing else reads one whole again. At 256^3 the two frames kept were
#: the largest items at the peak, two frames in their solves (tracemalloc: 134 MB of a
#: solve's 654 MB each). Up to 180^3 six frames are kept; a Zarr store's or an array's
#: frames are kept as before (two at 256^3), since their points' values read whole frames.
FRAME_CACHE_BYTES = 256 * 2**20
#: A frame is read off a memory-mapped file this many bytes at a time, each part's pages
#: given back before the next is read: the pages of the file resident while a frame is
#: read stay this small, where a whole frame's (134 MB at 256^3, two at once in threads)
#: counted in the process's memory until its copy was made.
READ_CHUNK = 16 * 2**20

#: The five-frame time derivative replaces the three-frame one at a vertex where the two
#: differ by at most this fraction of their size (:meth:`SampledLevelSet._frame_dt_at`):
#: the three-frame error of a rotation is 2e-3 of the speed at 0.04 rad a frame, a kink
#: passing or re-distancing noise make far larger differences. Measured (mean final
#: error / size): the MacCormack-advected ellipse at 200^2, 26 frames, 0.133 % with three
#: frames, 0.036 % with five everywhere, 0.047 % at 0.02, 0.062 % at 0.01; the rotating
#: square (kinks; section 5.3, quick settings) 0.31 % with three, 0.36 % at 0.02, 0.32 %
#: at 0.01, 4.0 % with five everywhere (101^2, 26 frames; before the speeds' noise floor,
#: robust.SPEED_NOISE_FLOOR, with which it ends at 0.017 %); the re-distanced ellipsoid at
#: 64^3 1.69 % with three and at 0.02, 1.74 % at 0.05, 2.28 % with five everywhere.
DT_SMOOTH = 0.02
#: The same agreement for frames far apart (``time_agreement`` of
#: :meth:`SampledLevelSet.vertex_data`, where a tracker's sequence takes it:
#: :meth:`Tracker.sequence_time_agreement`). A surface that moves several cells a frame
#: makes the three-frame difference's own error, ``dt^2 f3 / 6``, larger than DT_SMOOTH:
#: at 0.1 rad a frame about 1.4 % of a rotating ellipse's speed at its tips, so that the
#: test took three frames exactly where five are needed. Measured (mean final error /
#: size, ``benchmarks/real_data.py``): the MacCormack-advected ellipse at 200^2 with 11
#: frames 0.198 % -> 0.034 % (0.027 % at 0.1, 0.035 % at 0.35), with 26 frames 0.034 %
#: -> 0.023 %; an exactly moved ellipse fast-marched every frame, 200^2, 11 frames,
#: 0.59 % -> 0.028 % (0.042 % at 0.1, 0.029 % at 0.35, 0.047 % with five everywhere);
#: but the same at 21 frames 0.018 % -> 0.108 % and at 80^2 0.42 % -> 0.49 %, where
#: re-distancing noise, not the curvature, is the larger error.
DT_SMOOTH_COARSE = 0.2
#: Frames of the surface's own normal speeds (:meth:`SampledLevelSet.vertex_surface_speeds`):
#: the displacement of the surface along each normal line, differentiated over this many
#: frames centred on the field's (shifted at the ends of the sequence; fourth order).
#: Three frames leave a rotation's curvature along the line: an ellipse turning 3 degrees a
#: frame at 80^2 gets 0.996 of its angular velocity from them, 1.000-1.002 from five.
SURFACE_FRAMES = 5
#: Sequences of at least DENSE_FROM frames take the surface speeds' derivative from a
#: least-squares cubic over SURFACE_FRAMES_DENSE frames instead. Five frames span less time
#: as the frames get denser while the zero sets' own noise stays, so the speeds' noise grew
#: with the frame count and the tracks drifted by a share per frame: an ellipsoid moved
#: exactly and fast-marched every frame (64^3, mean final error / size; `real_data.py`'s
#: fast-marched-ellipsoid-64-F) ended 0.082 / 0.118 / 0.275 % off at 21 / 41 / 81 frames
#: (target 0.134 %), with the cubic over nine 0.082 / 0.112 % at 41 / 81. The fit over a
#: fixed share of the sequence instead (9 / 17 / 21 frames at 41 / 81 / 101) took the
#: re-distanced MacCormack ellipse at 300^2 and 101 frames above its target (0.269 % with
#: a quartic against 0.259 %); nine frames keep it at 0.213 % (0.215 % before), at 51
#: frames 0.185 -> 0.214 % (target 0.231 %), at 200^2 / 51 0.208 -> 0.195 %; the
#: fast-marched ellipse at 120^2 / 41 frames 0.0129 -> 0.0117 %.
DENSE_FROM = 31
SURFACE_FRAMES_DENSE = 9
#: Newton steps along a normal line, at most; each moves at most four cells, and a root
#: farther than SURFACE_REACH cells is not taken.
SURFACE_STEPS = 12
SURFACE_REACH = 16


class LevelSet:
    """Common interface of level-set sequences (see module docstring)."""

    dim: int
    times: np.ndarray | None = None

    @property
    def exact_derivatives(self) -> bool:
        """Whether grad F and dF/dt are given, not finite differences of F."""
        return getattr(self, "_grad", None) is not None and getattr(self, "_dt", None) is not None

    def grid_values(self, grid: Grid, t: float) -> np.ndarray:
        raise NotImplementedError

    def vertex_data(self, grid: Grid, t: float, index: np.ndarray):
        """``(F, grad F, dF/dt)`` at flat vertex ``index`` of ``grid``: (n,), (n, d), (n,)."""
        x = grid.points(index)
        return self.values(x, t), self.gradient(x, t), self.time_derivative(x, t)

    def values(self, x, t: float) -> np.ndarray:
        raise NotImplementedError

    def gradient(self, x, t: float) -> np.ndarray:
        raise NotImplementedError

    def time_derivative(self, x, t: float) -> np.ndarray:
        raise NotImplementedError

    def value_and_gradient(self, x, t: float):
        """``(F, grad F)`` at points ``x`` (n, d): (n,), (n, d), as :meth:`values` and
        :meth:`gradient` give them (one interpolation stencil for both where sampled)."""
        return self.values(x, t), self.gradient(x, t)


# --------------------------------------------------------------------- analytic
class AnalyticLevelSet(LevelSet):
    """A level-set function given in closed form.

    Parameters
    ----------
    F : callable ``F(x, t) -> (n,)`` for points ``x`` of shape ``(n, d)``
    dim : int, 2 or 3
    grad : callable ``grad(x, t) -> (n, d)``, optional
        Exact spatial gradient; centered differences with step ``fd_step`` if omitted.
    dt : callable ``dt(x, t) -> (n,)``, optional
        Exact time derivative; centered differences with step ``fd_step`` if omitted.
    times : (T,) float array, optional
        Default frame times for :meth:`Tracker.track`.
    fd_step : float
        Step of the finite differences, in domain (and time) units.

    Examples
    --------
    >>> import numpy as np
    >>> circle = AnalyticLevelSet(lambda x, t: np.linalg.norm(x, axis=1) - 1.0, dim=2)
    >>> circle.gradient(np.array([[2.0, 0.0]]), 0.0).round(6)
    array([[1., 0.]])
    """

    def __init__(self, F, dim, grad=None, dt=None, *, times=None, fd_step=1e-6):
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        if not callable(F):
            raise TypeError("F must be callable as F(x, t) with x of shape (n, d)")
        self._F, self._grad, self._dt = F, grad, dt
        self.dim = int(dim)
        self.fd_step = float(fd_step)
        self.times = None if times is None else _check_times(np.asarray(times, float), "times")

    #: Grid vertices per call of F in :meth:`grid_values`: F's temporaries stay a few MB
    #: whatever the grid (the whole 75^3 grid at once peaked at 45 MB, more than the frame).
    CHUNK = 1 << 16

    def grid_values(self, grid, t):
        if grid.dim != self.dim:
            raise ValueError(f"grid is {grid.dim}D but the level set is {self.dim}D")
        out = np.empty(grid.n_vertices)
        row = grid.n_vertices // grid.shape[0]  # vertices per index of the first axis
        slab = max(1, self.CHUNK // row)
        for i in range(0, grid.shape[0], slab):  # slabs along the first axis
            j = min(i + slab, grid.shape[0])
            out[i * row: j * row] = self.values(grid.slab_points(i, j), t)
        return out.reshape(grid.shape)

    def values(self, x, t):
        x = np.asarray(x, dtype=float)
        out = np.asarray(self._F(x, t), dtype=float)
        if out.shape != (len(x),):
            raise ValueError(f"F(x, t) must return shape ({len(x)},) for x of shape {x.shape}, "
                             f"got {out.shape}")
        return out

    def gradient(self, x, t):
        x = np.asarray(x, dtype=float)
        if self._grad is not None:
            out = np.asarray(self._grad(x, t), dtype=float)
            if out.shape != x.shape:
                raise ValueError(f"grad(x, t) must return shape {x.shape}, got {out.shape}")
            return out
        return central_differences(self.values, x, t, self.fd_step)

    def time_derivative(self, x, t):
        x = np.asarray(x, dtype=float)
        if self._dt is not None:
            out = np.asarray(self._dt(x, t), dtype=float)
            if out.shape != (len(x),):
                raise ValueError(f"dt(x, t) must return shape ({len(x)},), got {out.shape}")
            return out
        h = self.fd_step
        return (self.values(x, t + h) - self.values(x, t - h)) / (2 * h)

    def sample(self, grid: Grid, times, *, exact_derivatives=False) -> SampledLevelSet:
        """Sample on ``grid`` at ``times``; with ``exact_derivatives`` keep grad and dt too."""
        times = _check_times(np.asarray(times, float), "times")
        pts = grid.points()
        values = np.stack([self.values(pts, t).reshape(grid.shape) for t in times])
        grad = dt = None
        if exact_derivatives:
            grad = np.stack([self.gradient(pts, t).reshape(grid.shape + (self.dim,))
                             for t in times])
            dt = np.stack([self.time_derivative(pts, t).reshape(grid.shape) for t in times])
        return SampledLevelSet(values, times, grid, dt=dt, grad=grad)


# ---------------------------------------------------------------------- sampled
def _read_released(view: np.ndarray) -> np.ndarray:
    """A float copy of ``view`` (of a memory map), read :data:`READ_CHUNK` bytes at a time,
    each part's pages given back once copied (the same floats as ``np.array(view, float)``)."""
    if not view.flags.c_contiguous:
        arr = np.array(view, dtype=float)
        release_pages(view)
        return arr
    flat = view.reshape(-1)
    out = np.empty(view.shape, dtype=float)  # the array that owns the copy (what a weak
    into = out.reshape(-1)  # reference to the frame must hold: a view's base is its owner)
    step = max(READ_CHUNK // max(flat.itemsize, 1), 1)
    for a in range(0, len(flat), step):  # a few parts a frame: not a per-vertex loop
        part = flat[a:a + step]
        into[a:a + step] = part
        release_pages(part)
    return out


class SampledLevelSet(LevelSet):
    """A level-set sequence sampled on a regular grid.

    Parameters
    ----------
    values : (T, n1, n2[, n3]) float array
        ``values[k, i, j, l] = F(times[k], grid.lower + (i, j, l) * grid.spacing)``.
        Any array-like that supports ``values[k]`` works (e.g. a Zarr array or
        a memory map, as :func:`isotrack.io.load_sequence` gives for ``.npz``
        files): frames are read one at a time, and checked for NaN when read.
    times : (T,) float array, strictly increasing
    grid : Grid
    dt : (T, n1, n2[, n3]) float array, optional
        Exact time derivatives; centered differences in time if omitted (fourth
        order on five frames, second order on three next to the ends).
    grad : (T, n1, n2[, n3], d) float array, optional
        Exact gradients; centered differences in space if omitted.

    Attributes
    ----------
    exact_motion : (T, d, d + 1) float array or None
        The exact motion where it is known (set by ``isotrack make-scene`` and
        stored with the sequence): frame ``k`` maps a point ``X`` of the first
        surface to ``exact_motion[k, :, :d] @ X + exact_motion[k, :, d]``.
    exact_points : ((P, d), (T, P, d)) float arrays or None
        Where the motion is known but not affine (a mesh bent by
        ``make-scene --mesh ... --motion bend``): points of the first surface
        (the mesh's vertices) and their exact positions in every frame.
    image_convention : bool
        The grid is the pixels of an image, ``x = (row, column)``: pictures
        draw rows down, as the image is shown.

    Examples
    --------
    >>> import numpy as np
    >>> g = Grid((21, 21), (-1, -1), (1, 1))
    >>> X, Y = g.meshgrid()
    >>> v = np.stack([np.hypot(X - 0.1 * t, Y) - 0.5 for t in range(3)])
    >>> ls = SampledLevelSet(v, np.arange(3.0), g)
    >>> float(ls.values(np.array([[0.6, 0.0]]), 1.0)[0])
    0.0
    """

    #: Finite-difference gradients one-sided where the centred stencil straddles a kink
    #: (:func:`fd_gradient_at`); False: centred everywhere, as before.
    kink_gradients = True

    def __init__(self, values, times, grid: Grid, dt=None, grad=None, *, name="values"):
        self.grid = grid
        self.dim = grid.dim
        self.times = _check_times(np.asarray(times, dtype=float), "times")
        T = len(self.times)
        if values.ndim != grid.dim + 1:
            raise InputError(f"array 'values' must have {grid.dim + 1} dimensions "
                             f"(frames, {'n1, n2, n3' if grid.dim == 3 else 'n1, n2'}), "
                             f"got shape {values.shape}")
        if tuple(values.shape) != (T,) + grid.shape:
            raise InputError(f"array 'values' has shape {tuple(values.shape)}, expected "
                             f"{(T,) + grid.shape} from {T} times and the grid")
        if dt is not None and tuple(dt.shape) != tuple(values.shape):
            raise InputError(f"array 'dt' has shape {tuple(dt.shape)}, expected "
                             f"{tuple(values.shape)} like 'values'")
        if grad is not None and tuple(grad.shape) != tuple(values.shape) + (grid.dim,):
            raise InputError(f"array 'grad' has shape {tuple(grad.shape)}, expected "
                             f"{tuple(values.shape) + (grid.dim,)}")
        self._values, self._dt, self._grad = values, dt, grad
        self.exact_motion = None
        self.exact_points = None
        self.image_convention = False
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        if isinstance(values, np.memmap):  # a frame at a time: memory stays flat
            _check_finite(values, "values", by_frame=True)
        elif isinstance(values, np.ndarray):  # (a Zarr array: each frame when it is read)
            _check_finite(values, "values")
            if dt is not None:
                _check_finite(dt, "dt")
            if grad is not None:
                _check_finite(grad, "grad")

    # ------------------------------------------------------------------- io
    @classmethod
    def load(cls, path) -> SampledLevelSet:
        """Read a sequence file: ``.npz`` or a ``.zarr`` store (docs/formats.md), by suffix."""
        return formats.load_sequence(path)

    def save(self, path) -> None:
        """Write the sequence as ``.npz`` or a ``.zarr`` store (by suffix), atomically."""
        formats.save_sequence(path, self)

    @property
    def exact_dt(self):
        """The exact time derivatives given with the sequence, ``(T, n1, n2[, n3])``, or None."""
        return self._dt

    @property
    def exact_grad(self):
        """The exact gradients given with the sequence, ``(T, n1, n2[, n3], d)``, or None."""
        return self._grad

    @property
    def n_frames(self) -> int:
        return len(self.times)

    # --------------------------------------------------------------- frames
    def frame(self, k: int) -> np.ndarray:
        """Values of frame ``k`` as a float array of the grid's shape (cached)."""
        k = int(k)
        with self._lock:  # frames may be asked for from several threads at once
            arr = self._held(k)
            if arr is not None:
                return arr
        view = self._values[k]
        if isinstance(self._values, np.memmap):  # off the file: this frame in memory, and
            arr = _read_released(view)  # the map's pages out of this process's memory
        else:
            arr = np.asarray(view, dtype=float)
        if not isinstance(self._values, np.ndarray):  # (a Zarr array: checked when read)
            _check_finite(arr, f"values[{k}]")
        with self._lock:
            self._alive[k] = arr
            self._keep(k, arr)
        return arr

    def _keep(self, k: int, arr: np.ndarray) -> None:
        """Cache frame ``k``, as the last to be evicted, where frames of its size are cached
        (:meth:`_gathers_off_file`: none; else the five frames of a time derivative, if they
        fit); under the lock."""
        keep = 0 if self._gathers_off_file(arr.nbytes) else _frames_kept(arr.nbytes)
        if keep:
            self._cache[k] = arr
        while len(self._cache) > keep:
            self._cache.popitem(last=False)

    def _gathers_off_file(self, nbytes: int) -> bool:
        """Whether frames of ``nbytes`` are read off a memory-mapped file too large for the
        cache to hold five: what a frame is read for again (a time derivative's and the
        points' few vertices) is then gathered off the file, such frames are not cached,
        and a frame a field still holds is found through :attr:`_alive`."""
        return isinstance(self._values, np.memmap) and _frames_kept(nbytes) < 5

    def _frame_values_at(self, k: int, index: np.ndarray) -> np.ndarray:
        """Frame ``k``'s values at flat vertex ``index`` (the floats of ``frame(k)[index]``).

        A frame held in memory gives them; a frame on a memory-mapped file too large for
        the cache to hold the five frames of a time derivative gives them from the file
        for these vertices alone, without reading (and copying) the whole frame: at 256^3
        the four other frames of each field's time derivative were 134 MB copies each,
        evicted again before the next field could use them (a cache of three frames).
        """
        arr, view = self._gather_source(k, float)
        out = np.asarray(arr.reshape(-1)[index], dtype=float)
        if view is not None:
            release_pages(view)
        return out

    def _gather_source(self, k: int, dtype=None):
        """``(array, view)``: where to gather a few of frame ``k``'s vertices from.

        The frame in memory where it is (:meth:`_held`); else,
        on a memory-mapped file too large for the cache to hold the five frames of a
        time derivative, the map itself (``view``, whose pages the caller gives back with
        :func:`release_pages`), where its values gather as the frame's floats (``dtype``
        None: float64 on the file, for arithmetic on the gathered values; ``float``: any,
        converted once gathered); else :meth:`frame`.
        """
        k = int(k)
        with self._lock:
            arr = self._held(k)
        if arr is not None:
            return arr, None
        if isinstance(self._values, np.memmap):
            view = self._values[k]
            if (self._gathers_off_file(view.nbytes) and view.flags.c_contiguous
                    and (dtype is not None or view.dtype == np.float64)):
                return view, view
        return self.frame(k), None

    def _held(self, k: int):
        """Frame ``k`` where it is in memory (the cache, or still held by a field that read
        it), else None; under the lock."""
        arr = self._cache.get(k)
        if arr is not None:
            self._cache.move_to_end(k)  # used: the last to be evicted
            return arr
        arr = self._alive.get(k)
        if arr is not None:  # evicted but held: cached again, where such frames are
            self._keep(k, arr)
        return arr

    @property
    def _alive(self):
        """The frames read whole, while anything holds them (weak references)."""
        alive = self.__dict__.get("_frames_alive")
        if alive is None:  # created on first use, as the lock: not pickled
            alive = self.__dict__.setdefault("_frames_alive", weakref.WeakValueDictionary())
        return alive

    @property
    def _lock(self):
        lock = self.__dict__.get("_frame_lock")
        if lock is None:  # created on first use: a lock cannot be pickled to workers
            lock = self.__dict__.setdefault("_frame_lock", threading.Lock())
        return lock

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_frame_lock", None)
        state.pop("_frames_alive", None)
        return state

    def _bracket(self, t: float):
        """Frames and weights for linear interpolation in time: [(k, w), ...]."""
        times = self.times
        if t <= times[0]:
            return [(0, 1.0)]
        if t >= times[-1]:
            return [(len(times) - 1, 1.0)]
        k = int(np.searchsorted(times, t, side="right") - 1)
        span = times[k + 1] - times[k]
        w = (t - times[k]) / span
        if w < 1e-12:
            return [(k, 1.0)]
        if w > 1 - 1e-12:
            return [(k + 1, 1.0)]
        return [(k, 1.0 - w), (k + 1, w)]

    def grid_values(self, grid, t):
        """F at the grid's vertices at time ``t``: on a frame, that frame itself, read-only (no
        copy: 134 MB at 256^3, and while it is held a field's other reads of it find it);
        between frames, the linear blend of the two (a new array)."""
        self._check_grid(grid)
        bracket = self._bracket(t)
        if len(bracket) == 1:
            view = self.frame(bracket[0][0]).view()
            view.flags.writeable = False
            return view
        return sum(w * self.frame(k) for k, w in bracket)

    def _check_grid(self, grid):
        if grid != self.grid:
            raise ValueError(f"the sequence is sampled on {self.grid}, not on {grid}")

    def _frame_gradient_at(self, k: int, index: np.ndarray, kinks=None, order=2) -> np.ndarray:
        if self._grad is not None:
            g = np.asarray(self._grad[k], dtype=float).reshape(-1, self.dim)
            return g[index]
        kinks = self.kink_gradients if kinks is None else kinks
        values, view = self._gather_source(k)
        out = fd_gradient_at(values, index, self.grid, kinks=kinks, order=order)
        if view is not None:
            release_pages(view)
        return out

    def _frame_dt_at(self, k: int, index: np.ndarray, agreement=None) -> np.ndarray:
        """dF/dt at frame ``k``'s flat vertices ``index``; ``agreement``: the relative
        difference up to which the longer stencil is taken (default :data:`DT_SMOOTH`)."""
        if self._dt is not None:
            return np.asarray(self._dt[k], dtype=float).reshape(-1)[index]
        t, T = self.times, len(self.times)
        tol = DT_SMOOTH if agreement is None else float(agreement)
        if T == 1:
            return np.zeros(len(index))
        if k == 0 or k == T - 1:  # one-sided at the ends of the sequence
            return self._end_dt_at(k, index, tol)
        five = 2 <= k <= T - 3
        f = {j: self._frame_values_at(j, index) for j in range(k - 1 - five, k + 2 + five)}
        d2 = _time_difference(t, f, range(k - 1, k + 2), k)  # centred, second order
        if not five:
            return d2
        d4 = _time_difference(t, f, range(k - 2, k + 3), k)  # fourth order on five frames
        # where the two differ by more than a rotation's curvature error, the values are not
        # smooth in time over five frames (a kink passing, re-distancing noise): three frames
        out = np.where(_agree(d2, d4, tol), d4, d2)
        # a kink of F passing the vertex between two of the three frames (a medial axis
        # swept over it): the centred difference mixes the slopes before and after it; the
        # one-sided three-frame difference from the smoother side, with fd_gradient_at's
        # kink test (_kinked), which asks that side to pass the test itself (re-distanced
        # values, noisy on both sides, keep the centred one: Zalesak's disk re-distanced at
        # 100^2, 11 frames, lost 6 of 100 particles and ended 23 % off without this, 1.0 %
        # with it, 0.9 % with the centred difference everywhere)
        h = 0.25 * (t[k + 2] - t[k - 2])
        dc, db, df = (_second_difference(t, f, j) * h * h for j in (k, k - 1, k + 1))
        slope = h * np.maximum(np.abs(f[k + 1] - f[k]) / (t[k + 1] - t[k]),
                               np.abs(f[k] - f[k - 1]) / (t[k] - t[k - 1]))
        kink = _kinked(dc, db, df, slope)
        if not kink.any():
            return out
        back = _time_difference(t, f, range(k - 2, k + 1), k)
        fwd = _time_difference(t, f, range(k, k + 3), k)
        return np.where(kink, np.where(db <= df, back, fwd), out)

    def _end_dt_at(self, k: int, index: np.ndarray, tol: float = DT_SMOOTH) -> np.ndarray:
        """dF/dt at the first or last frame ``k``: one-sided, of second order on three frames
        where the values are smooth in time, else of first order on two.

        The two-frame difference's error ``dt f'' / 2`` is first order, and on exact samples
        it was most of the tracks' error wherever the rest is accurate (make-scene's ellipse
        at 200^2, 51 frames: 1.8e-4 of the size, 1.5e-5 with this end). Smooth in time: the
        three-frame and the four-frame (third-order) differences agree to ``DT_SMOOTH``, as
        in the interior; where they do not (re-distancing noise, a kink passing), two frames.
        """
        t, T = self.times, len(self.times)
        js = [0, 1, 2, 3] if k == 0 else [T - 1, T - 2, T - 3, T - 4]  # nearest first
        f = {j: self._frame_values_at(j, index) for j in js[:min(T, 4)]}
        d1 = (f[js[1]] - f[js[0]]) / (t[js[1]] - t[js[0]])  # first order on two frames
        if T < 4:
            return d1
        d2, d3 = _time_difference(t, f, js[:3], k), _time_difference(t, f, js, k)
        return np.where(_agree(d2, d3, tol), d2, d1)

    def vertex_data(self, grid, t, index, *, kinks=None, time_agreement=None):
        """``(F, grad F, dF/dt)`` at flat vertex ``index``; ``kinks`` overrides
        :attr:`kink_gradients` for this call; ``time_agreement`` the relative
        difference up to which dF/dt takes five frames instead of three (default
        :data:`DT_SMOOTH`; :data:`DT_SMOOTH_COARSE` for frames far apart)."""
        self._check_grid(grid)
        index = np.asarray(index)
        return (self._vertex_values(t, index),
                self.vertex_gradient(grid, t, index, kinks=kinks),
                self.vertex_dt(grid, t, index, time_agreement=time_agreement))

    def vertex_dt(self, grid, t, index, *, time_agreement=None):
        """``dF/dt`` at flat vertex ``index`` alone (:meth:`vertex_data`'s, the same floats)."""
        self._check_grid(grid)
        index = np.asarray(index)
        D = np.zeros(len(index))
        for k, w in self._bracket(t):
            D += w * self._frame_dt_at(k, index, time_agreement)
        return D

    def _vertex_values(self, t, index) -> np.ndarray:
        """F at flat vertex ``index``, linear in time between the bracketing frames."""
        F = np.zeros(len(index))
        for k, w in self._bracket(t):
            F += w * self._frame_values_at(k, index)
        return F

    def vertex_gradient(self, grid, t, index, *, kinks=None, order=2):
        """``grad F`` at flat vertex ``index`` alone (:meth:`vertex_data`'s, the same floats);
        ``order=4``: fourth-order centred differences (:func:`fd_gradient_at`)."""
        self._check_grid(grid)
        index = np.asarray(index)
        return self._in_time(t, len(index),
                             lambda k: self._frame_gradient_at(k, index, kinks, order))

    def vertex_filtered_normals(self, grid, t, index, cells: float, *,
                                closest: bool = False, values=None,
                                unbiased: bool = False) -> np.ndarray:
        """Unit normals at flat vertex ``index`` from the frames Gaussian-filtered over
        ``cells`` grid cells (:func:`filtered_gradient_at`), interpolated in time as
        :meth:`vertex_gradient` is.

        ``closest``: the normals of the same filtered frames at each vertex's closest
        point on the surface, ``x - F(x) n(x)`` (one step along the filtered normal
        ``n``), from the multilinear interpolant of their vertex gradients. On a
        distance function every level set's normal at ``x`` is the surface's normal
        there; re-distanced frames build the values off the surface by marching from
        it, so that their directions near the surface are the truer ones
        (:meth:`Tracker.sequence_normal_filter` says where a sequence takes them).
        ``values``: F at ``index`` (:meth:`vertex_data`'s), where the caller has it.
        ``unbiased``: without the filter's own lean (``filtered_gradient_at``).

        Each frame is filtered once a call, and only on the box of vertices that the
        gradients read (the Gaussian's reach beyond them included): the same floats
        as filtering the whole frame.
        """
        self._check_grid(grid)
        index = np.asarray(index)
        if closest and values is None:
            values = self._vertex_values(t, index)
        # the closest points lie within |F| of their vertices
        reach = 0.0 if not closest else float(np.abs(values).max(initial=0.0))
        box = _filter_box(self.grid, index, _filter_reach(cells, unbiased), reach)
        smooth = {k: _filtered_frames(self.frame(k), self.grid, cells, box, unbiased)
                  for k, _ in self._bracket(t)}

        def gradient_at(k, flat):  # the filtered frame's gradient at flat vertices
            return _filtered_gradient(smooth[k], box.local(flat), box.grid, cells, unbiased)

        G = self._in_time(t, len(index), lambda k: gradient_at(k, index))
        n = G / np.maximum(row_norms(G), 1e-300)[:, None]
        if not closest:
            return n
        idx, wts = multilinear_stencil(self.grid, self.grid.points(index)
                                       - values[:, None] * n)
        corners, inverse = np.unique(idx, return_inverse=True)  # neighbours share corners
        G = self._interpolated_gradient(
            idx, wts, t, lambda k, _: gradient_at(k, corners)[inverse.reshape(-1)])
        return G / np.maximum(row_norms(G), 1e-300)[:, None]

    def vertex_surface_speeds(self, grid, t, index, normals, *, values=None):
        """The surface's own normal speeds at flat vertex ``index``'s closest points,
        ``(speed (n,), found (n,) bool)``: how far the zero set of each frame's multilinear
        interpolant lies along the normal line ``p + s n`` through the closest point ``p``,
        differentiated in time over :data:`SURFACE_FRAMES` frames (Fornberg's weights), or in
        sequences of :data:`DENSE_FROM` frames or more by a least-squares cubic over
        :data:`SURFACE_FRAMES_DENSE` frames.

        A difference of values ``-F_t / |grad F|`` is the surface's normal speed only
        where the values off the surface are a distance that moves with it. Re-distanced
        frames rebuild those values in every frame (fast marching leaves them off by about
        0.05 cells, differently each time), and their time differences carry that noise
        divided by the frame spacing; the surface itself (the frames' zero sets) is where
        it should be to a few thousandths of a cell. Measured on an ellipse moved exactly
        and fast-marched every frame (80^2, 21 frames; relative RMS error of the normal
        speeds at the vertices within ``eps`` of the surface): 5.8-6.9 % from the values,
        1.3 % from the surface; at 200^2 2.8-3.5 % against 0.5 %. On the exact distance
        of the same ellipse they agree (0.4 %; at 200^2 0.07 % against 0.33 %).

        ``normals`` (n, d): the unit normals at the vertices, whose lines are followed;
        ``p = x - F n``, moved onto the frame's own zero set first. ``values``: F at
        ``index`` at time ``t`` (:meth:`vertex_data`'s), where the caller has it (on a
        frame, its values: not read again). Where a root is not found
        (Newton's steps on the interpolant do not settle within :data:`SURFACE_STEPS`, the
        line leaves the grid or meets no surface within a few cells) ``found`` is False.
        Between frames, the bracketing frames' speeds blended linearly (as
        :meth:`vertex_dt`).
        """
        self._check_grid(grid)
        index = np.asarray(index)
        normals = np.asarray(normals, dtype=float)
        x = self.grid.points(index)
        T = len(self.times)
        dense = T >= DENSE_FROM
        m = min(SURFACE_FRAMES_DENSE if dense else SURFACE_FRAMES, T)
        weights = _fitted_derivative_weights if dense else _derivative_weights
        speed, found = np.zeros(len(index)), np.ones(len(index), dtype=bool)
        bracket = self._bracket(t)
        for k, w in bracket:
            F = (values if values is not None and len(bracket) == 1
                 else self._frame_values_at(k, index))
            s0, ok = self._line_roots(k, x - F[:, None] * normals, normals)
            p = x + (s0 - F)[:, None] * normals
            lo = min(max(k - m // 2, 0), T - m)
            frames = list(range(lo, lo + m))
            c = weights(self.times[frames], self.times[k])
            at_k = np.zeros(len(index))
            for ci, j in zip(c, frames):
                if j != k:
                    sj, okj = self._line_roots(j, p, normals)
                    at_k += ci * sj
                    ok &= okj
            speed += w * at_k
            found &= ok
        return speed, found

    def _line_roots(self, k: int, p: np.ndarray, n: np.ndarray):
        """``(s, found)``: the root nearest 0 of frame ``k``'s multilinear interpolant along
        the lines ``p + s n`` (Newton's method, steps of at most four cells, compiled:
        :func:`isotrack.core._kernels.line_roots`; the frame read at the cells visited)."""
        from ._kernels import line_roots

        grid = self.grid
        h = float(grid.spacing.max())
        arr, view = self._gather_source(k, float)
        try:
            s, step = line_roots(arr, p, n, grid.lower, grid.spacing, grid.cell_shape,
                                 grid.strides, SURFACE_STEPS)
        finally:
            if view is not None:
                release_pages(view)
        y = p + s[:, None] * n
        inside = np.all((y >= grid.lower) & (y <= grid.upper), axis=1)
        found = inside & (np.abs(step) <= 1e-6 * h) & (np.abs(s) <= SURFACE_REACH * h)
        return s, found

    def _in_time(self, t, n: int, at_frame) -> np.ndarray:
        """``sum_k w_k at_frame(k)`` over the frames bracketing t, ``(n, d)``."""
        G = np.zeros((n, self.dim))
        for k, w in self._bracket(t):
            G += w * at_frame(k)
        return G

    # ------------------------------------------------------- arbitrary points
    def values(self, x, t):
        idx, wts = multilinear_stencil(self.grid, x)
        return sum(w * (self._frame_values_at(k, idx) * wts).sum(axis=1)
                   for k, w in self._bracket(t))

    def gradient(self, x, t, *, order=2):
        """The multilinear interpolant of the vertices' gradients (``order``: fd_gradient_at)."""
        idx, wts = multilinear_stencil(self.grid, x)
        return self._interpolated_gradient(idx, wts, t, self._order_gradients(order))

    def value_and_gradient(self, x, t, *, order=2):
        idx, wts = multilinear_stencil(self.grid, x)  # once for both
        F = sum(w * (self._frame_values_at(k, idx) * wts).sum(axis=1)
                for k, w in self._bracket(t))
        return F, self._interpolated_gradient(idx, wts, t, self._order_gradients(order))

    def _order_gradients(self, order):
        """``(k, flat) -> `` frame k's gradient of ``order`` at flat vertices."""
        return lambda k, flat: self._frame_gradient_at(k, flat, None, order)

    def _interpolated_gradient(self, idx, wts, t, gradient_at):
        """The multilinear interpolant, with stencils ``idx`` and weights ``wts``, of the
        vertex gradients ``gradient_at(k, flat)`` of the frames bracketing t, ``(n, d)``."""
        def at_frame(k):
            g = gradient_at(k, idx.reshape(-1)).reshape(idx.shape + (self.dim,))
            return np.einsum("nc,ncd->nd", wts, g)

        return self._in_time(t, len(idx), at_frame)

    def time_derivative(self, x, t):
        idx, wts = multilinear_stencil(self.grid, x)
        out = np.zeros(len(idx))
        for k, w in self._bracket(t):
            out += w * (self._frame_dt_at(k, idx.reshape(-1)).reshape(idx.shape) * wts).sum(1)
        return out


# ------------------------------------------------------------------- helpers
def _frames_kept(nbytes: int) -> int:
    """How many frames of ``nbytes`` the cache keeps (:data:`FRAME_CACHE_BYTES`)."""
    return min(6, max(2, FRAME_CACHE_BYTES // max(int(nbytes), 1)))


def _agree(a, b, tol=DT_SMOOTH):
    """Where two time differences of the same values agree to ``tol`` of their size: the
    values are smooth in time over both stencils."""
    return np.abs(b - a) <= tol * 0.5 * (np.abs(a) + np.abs(b))


def _kinked(dc, db, df, slope):
    """The kink test, in space (:func:`fd_gradient_at`) and in time
    (:meth:`SampledLevelSet._frame_dt_at`): the centred second difference ``dc`` exceeds
    ``KINK_SLOPE`` times the larger one-sided first difference ``slope`` and ``KINK_RATIO``
    times the smaller of the one-sided second differences ``db``, ``df``, and that smaller
    one passes as smooth itself (at most ``KINK_SLOPE`` times ``slope``): where both sides
    are rough (noise, a corner), the one-sided difference is no better than the centred one
    (:func:`isotrack.core._util.kinked`, which the compiled gradient's reference reads too).
    """
    return kinked(dc, db, df, slope, KINK_SLOPE, KINK_RATIO)


def _time_difference(t, f, frames, at: int):
    """dF/dt at frame ``at`` from the values ``f[j]`` of ``frames`` (the derivative of their
    interpolating polynomial in time: :func:`_derivative_weights`)."""
    frames = list(frames)
    c = _derivative_weights(t[frames], t[at])
    return sum(c[i] * f[j] for i, j in enumerate(frames))


def _second_difference(t, f, j):
    """|f''| at frame ``j`` from frames ``j - 1, j, j + 1`` (divided differences; ``f`` maps
    a frame to its values)."""
    a = (f[j + 1] - f[j]) / (t[j + 1] - t[j])
    b = (f[j] - f[j - 1]) / (t[j] - t[j - 1])
    return np.abs(2 * (a - b) / (t[j + 1] - t[j - 1]))


def _derivative_weights(nodes, at: float) -> np.ndarray:
    """Weights ``c`` with ``sum c_j f(nodes_j) = f'(at)`` for every polynomial of degree
    ``len(nodes) - 1`` (the derivative of the interpolating polynomial; Fornberg 1988).

    Five equally spaced frames give ``(1, -8, 0, 8, -1) / (12 dt)``, error
    ``dt^4 f5 / 30`` against the three frames' ``dt^2 f3 / 6`` (``fk`` the k-th
    time derivative). A rotation seen at a fixed point has ``f3 ~ (r / rho)^2 f'``
    (``r`` the distance from the axis, ``rho`` the level sets' radius of
    curvature): at 0.04 rad per frame the three-frame normal speeds of a rotating
    ellipse are 2e-3 too slow, a rotation rate biased by as much.
    """
    x = np.asarray(nodes, dtype=float) - float(at)
    scale = float(np.abs(x).max()) or 1.0
    u = x / scale
    n = len(u)
    V = u[None, :] ** np.arange(n)[:, None]  # V[p, j] = u_j^p
    e = np.zeros(n)
    e[1] = 1.0  # d/du of u^p at 0
    return np.linalg.solve(V, e) / scale


def _fitted_derivative_weights(nodes, at: float, degree: int = 3) -> np.ndarray:
    """Weights ``c`` with ``sum c_j f(nodes_j)`` the derivative at ``at`` of the least-squares
    polynomial of ``degree`` through ``(nodes, f)``: exact for polynomials of that degree,
    and for more nodes than ``degree + 1`` smaller (less noise) than the interpolating
    polynomial's (:func:`_derivative_weights`). Nine equally spaced frames, centred: the
    sum of squared weights 0.114 / dt^2 against five frames' Fornberg weights' 0.90 / dt^2."""
    x = np.asarray(nodes, dtype=float) - float(at)
    if len(x) <= degree + 1:
        return _derivative_weights(nodes, at)
    scale = float(np.abs(x).max()) or 1.0
    V = (x / scale)[:, None] ** np.arange(degree + 1)[None, :]  # V[j, p] = u_j^p
    return np.linalg.pinv(V)[1] / scale  # the fit's coefficient of u, per unit of time


def central_differences(f, x, t: float, h: float) -> np.ndarray:
    """Spatial derivatives of ``f(x, t)`` by centered differences with step ``h``.

    ``f`` maps ``(n, d)`` points to ``(n, ...)``; the result has one more
    trailing axis of length d: ``[..., k] = d f / d x_k``. d evaluation pairs,
    each vectorised over all points.
    """
    x = np.asarray(x, dtype=float)
    cols = []
    for k in range(x.shape[1]):
        e = np.zeros(x.shape[1])
        e[k] = h
        cols.append((f(x + e, t) - f(x - e, t)) / (2 * h))
    return np.stack(cols, axis=-1)


#: Kink test (:func:`_kinked`, in space and in time): the centred second difference is a
#: kink's when it exceeds KINK_SLOPE times the larger one-sided first difference (a smooth F
#: with radius of curvature R gives h / R: only R below 4 cells counts) and KINK_RATIO times
#: the smaller of the one-sided second differences, which itself is below KINK_SLOPE times
#: that slope.
KINK_SLOPE = 0.25
KINK_RATIO = 4.0


def fd_gradient_at(values: np.ndarray, index: np.ndarray, grid: Grid, *,
                   kinks: bool = True, order: int = 2) -> np.ndarray:
    """Finite-difference gradient of grid ``values`` at flat vertex ``index``, ``(n, d)``.

    Centred differences, one-sided (first order) on the grid's faces. With
    ``kinks`` (the default), along each axis where the centred stencil
    straddles a kink of F (the medial axis of a distance function, where the
    slope jumps; see ``KINK_SLOPE``, ``KINK_RATIO``), the second-order
    one-sided difference from the smoother side instead,
    ``(3 f_0 - 4 f_-1 + f_-2) / 2h`` or ``(-3 f_0 + 4 f_1 - f_2) / 2h``: the
    centred difference there mixes the slopes of two sheets and is wrong by
    up to |grad F|. Only where the smoother side passes the test itself
    (:func:`_kinked`): where both sides are rough, the centred one stays, and so
    it does where the one-sided gradient comes out shorter than the centred one
    (next to a corner of the surface, kinked on every side). Smooth data keep the
    centred difference everywhere.

    ``order=4``: the fourth-order centred difference
    ``(f_-2 - 8 f_-1 + 8 f_1 - f_2) / 12h`` along every axis where the vertex is
    two or more vertices from the grid's faces, with no kink test (the
    second-order result elsewhere). Its error is ``h^4 f5 / 30`` against
    ``h^2 f3 / 6``: on exact samples of a curved surface (a mesh's signed
    distance, whose level sets curve on a few cells at ears and legs) the
    centred difference's directions are off by the curvature, coherently over
    the band; on a solver's output, whose values carry the scheme's own
    second-order error, it is the rougher of the two (the tracker chooses one for a
    sequence: ``Tracker.sequence_gradient_order``).
    """
    if order not in (2, 4):
        raise ValueError(f"order must be 2 or 4, got {order}")
    from ._kernels import fd_gradient, fd_gradient_reference

    # compiled for float data (one pass over the vertices), else numpy: the same floats
    fast = np.asarray(values).dtype in (np.float32, np.float64)
    return (fd_gradient if fast else fd_gradient_reference)(
        values, index, grid.shape, grid.strides, grid.spacing, kinks, KINK_SLOPE, KINK_RATIO,
        order)


def filtered_gradient_at(values: np.ndarray, index: np.ndarray, grid: Grid,
                         cells: float, *, unbiased: bool = False) -> np.ndarray:
    """Centred-difference gradient at flat vertex ``index`` of ``values`` Gaussian-filtered
    with a standard deviation of ``cells`` grid cells along each axis, ``(n, d)``;
    ``unbiased``: without the filter's own lean (:func:`_unbiased_gradient`).

    What it is for: the directions of a re-distanced frame. Fast marching
    rebuilds the values off the surface from a first-order upwind scheme,
    whose normals are off by a few hundredths of a radian in a pattern locked
    to the grid (the frame as a whole is where it should be); a filter over a
    cell or two averages that pattern out, and on a smooth surface moves the
    directions only by the change of curvature over the filter. It rounds
    corners and thin parts, so the tracker takes it only where its normals fit
    the sequence's motion better (``Tracker.sequence_normal_filter``).
    """
    box = _filter_box(grid, index, _filter_reach(cells, unbiased), 0.0)
    smooth = _filtered_frames(values, grid, cells, box, unbiased)
    return _filtered_gradient(smooth, box.local(index), box.grid, cells, unbiased)


#: The wider filter of :func:`_unbiased_gradient`, in multiples of the narrow one.
UNBIASED_WIDE = 2.0


def _filter_reach(cells: float, unbiased: bool) -> float:
    """The widest filter (cells) that a filtered gradient reads."""
    return cells * UNBIASED_WIDE if unbiased else cells


def _filtered_frames(values, grid, cells, box, unbiased):
    """The filtered values on ``box`` that :func:`_filtered_gradient` reads."""
    narrow = _gaussian_filtered(values, grid, cells, box)
    if not unbiased:
        return (narrow,)
    return narrow, _gaussian_filtered(values, grid, cells * UNBIASED_WIDE, box)


def _filtered_gradient(smooth, local, grid, cells, unbiased) -> np.ndarray:
    if not unbiased:
        return fd_gradient_at(smooth[0], local, grid, kinks=False)
    return _unbiased_gradient(*smooth, local, grid, cells)


def _unbiased_gradient(narrow, wide, local, grid, cells) -> np.ndarray:
    """``grad F_s - s^2 / 2 grad lap F_2s``: the gradient of the frame filtered over
    ``s = cells`` cells, less the filter's own term, estimated from a filter twice as wide
    (fourth-order differences for the first, centred ones for the term; on a grid of
    unequal spacings the Laplacian weighs each axis by its filter's width).

    A Gaussian of standard deviation ``s`` adds ``s^2 / 2`` times the Laplacian to the
    values (plus ``O(s^4)``), so its gradient adds ``s^2 / 2 grad lap F``. On a distance
    function the Laplacian is the surface's curvature, and where that changes along the
    surface (an ellipse's flanks) the filtered normals lean towards the flatter side: not
    noise, a lean of the same sign all round, which turns a rigid fit, and the tracks, too
    far. Measured on an ellipse turning at 80^2 (radii 20 and 12 cells), normals at the
    vertices' closest points, RMS angle to the exact normals and the angular velocity that
    the exact normal speeds fit with them (fraction of the true one): on its exact signed
    distance 4.7 mrad and 1.011 filtered, 1.3 mrad and 1.001 unbiased; on the frames fast-
    marched from its implicit function 5.5-5.8 mrad and 1.012 filtered, 2.9-3.4 mrad and 1.003
    unbiased (what is left is the frames' noise; 22-26 mrad unfiltered). The term taken
    from the wider filter keeps the narrow one's noise (two frames extrapolated to no
    filter, ``2 grad F_s - grad F_s sqrt2``, gave 3.6 mrad). The residual lean is
    ``O(s^4)``: exact for quartics.
    """
    # the filter is s cells along every axis, s h_a in its units: the term is
    # grad sum_a (s h_a)^2 / 2 d_a^2 F, the second differences in cells
    term = np.zeros_like(wide)
    inner = (slice(1, -1),) * wide.ndim
    for a in range(wide.ndim):
        up, down = list(inner), list(inner)
        up[a], down[a] = slice(2, None), slice(None, -2)
        term[inner] += wide[tuple(up)] - 2 * wide[inner] + wide[tuple(down)]
    return (fd_gradient_at(narrow, local, grid, kinks=False, order=4)
            - 0.5 * float(cells) ** 2 * fd_gradient_at(term, local, grid, kinks=False))


#: scipy.ndimage.gaussian_filter's reach, in standard deviations (its ``truncate``).
_GAUSSIAN_TRUNCATE = 4.0


class _Box:
    """A sub-box ``[lo, hi)`` of ``grid``'s vertices: its own grid (the same spacing, to the
    bit) and the map of flat indices into it."""

    def __init__(self, grid: Grid, lo, hi):
        self.parent, self.lo, self.hi = grid, np.asarray(lo), np.asarray(hi)
        shape = tuple(int(v) for v in self.hi - self.lo)
        self.grid = Grid(shape, grid.lower + self.lo * grid.spacing,
                         grid.lower + (self.hi - 1) * grid.spacing)
        self.grid.spacing = grid.spacing  # not (upper - lower) / (n - 1), rounded anew
        self.slices = tuple(slice(int(a), int(b)) for a, b in zip(self.lo, self.hi))

    def local(self, flat) -> np.ndarray:
        multi = np.unravel_index(np.asarray(flat), self.parent.shape)
        return np.ravel_multi_index(tuple(m - a for m, a in zip(multi, self.lo)),
                                    self.grid.shape)


def _filter_box(grid: Grid, index, cells: float, reach: float) -> _Box:
    """The box of vertices whose filtered values the gradients at ``index``, and at points
    within ``reach`` (domain units) of them, read: their range, one cell for the
    interpolation and two for the differences (fourth-order ones, or a centred difference
    of a Laplacian), and the Gaussian's own reach beyond."""
    index = np.asarray(index)
    if not len(index):
        return _Box(grid, np.zeros(grid.dim, int), np.asarray(grid.shape))
    multi = np.stack(np.unravel_index(index, grid.shape), axis=1)
    pad = (int(_GAUSSIAN_TRUNCATE * float(cells) + 0.5) + 3
           + np.ceil(reach / grid.spacing).astype(int))
    lo = np.maximum(multi.min(axis=0) - pad, 0)
    hi = np.minimum(multi.max(axis=0) + pad + 1, grid.shape)
    return _Box(grid, lo, hi)


def _gaussian_filtered(values: np.ndarray, grid: Grid, cells: float, box: _Box) -> np.ndarray:
    """``values`` on ``grid`` after a Gaussian filter of ``cells`` cells' standard deviation,
    on ``box`` only: where the box is inside the grid its faces lie beyond the Gaussian's
    reach of the vertices it serves, so those get the floats of the whole frame's filter."""
    from scipy.ndimage import gaussian_filter

    sub = np.asarray(values, dtype=float).reshape(grid.shape)[box.slices]
    return gaussian_filter(sub, float(cells), mode="nearest", truncate=_GAUSSIAN_TRUNCATE)


def _check_times(times: np.ndarray, name: str) -> np.ndarray:
    if times.ndim != 1 or len(times) == 0:
        raise InputError(f"array '{name}' must be one-dimensional and non-empty, "
                         f"got shape {times.shape}")
    if not np.all(np.isfinite(times)):
        raise InputError(f"array '{name}' contains NaN or Inf")
    if np.any(np.diff(times) <= 0):
        k = int(np.argmax(np.diff(times) <= 0))
        raise InputError(f"array '{name}' is not strictly increasing "
                         f"({name}[{k}] = {times[k]:g}, {name}[{k + 1}] = {times[k + 1]:g})")
    return times


def _check_finite(arr: np.ndarray, name: str, *, by_frame: bool = False) -> None:
    """InputError naming ``name`` where ``arr`` holds NaN or Inf (``by_frame``: scan arr[k],
    each frame's pages of a memory map given back once checked)."""
    count, first = 0, None
    for k, part in enumerate(arr if by_frame else [arr]):
        bad = ~np.isfinite(part)
        release_pages(part)  # nothing for an array in memory
        if bad.any():
            count += int(bad.sum())
            if first is None:
                where = np.unravel_index(int(np.argmax(bad)), part.shape)
                first = ((k,) if by_frame else ()) + tuple(int(i) for i in where)
    if count:
        raise InputError(f"array '{name}' contains {count} NaN or Inf values "
                         f"(first at index {first})")
