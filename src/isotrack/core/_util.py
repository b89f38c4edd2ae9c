"""Small array helpers shared by the pipeline's modules."""

from __future__ import annotations

import functools
import mmap

import numpy as np


def row_norms(a: np.ndarray) -> np.ndarray:
    """Euclidean norm of each row of ``a`` (n, d), for the small d of points and gradients.

    ``np.linalg.norm(a, axis=1)`` reduces along the short axis element by
    element; squaring and one matrix-vector product is ~10x faster on
    (40000, 2) arrays (0.11 ms against 1.2 ms).
    """
    a = np.asarray(a, dtype=float)
    return np.sqrt((a * a) @ np.ones(a.shape[1]))


def column_sums(a: np.ndarray) -> np.ndarray:
    """Sum of ``a`` (n, ...) over its first axis, shape ``a.shape[1:]``, as one matrix product.

    ``a.sum(axis=0)`` of a tall array with a few columns runs a column at a time:
    0.41 ms against 0.02 ms for (21846, 3), 8.3 ms against 0.18 ms for (448000, 3).
    The order of the additions differs, so the result differs from numpy's by round-off.
    """
    a = np.asarray(a, dtype=float)
    if a.ndim < 2:
        return a.sum()
    return (np.ones(len(a)) @ a.reshape(len(a), int(np.prod(a.shape[1:])))).reshape(a.shape[1:])


def column_means(a: np.ndarray) -> np.ndarray:
    """Mean of ``a`` (n, ...) over its first axis (:func:`column_sums` / n)."""
    return column_sums(a) / len(a)


def kinked(dc, db, df, slope, slope_k: float, ratio_k: float):
    """Where a centred stencil straddles a kink: its second difference ``dc`` exceeds
    ``slope_k`` times the larger one-sided first difference ``slope`` and ``ratio_k`` times
    the smaller one-sided second difference (of ``db``, ``df``), which passes as smooth
    itself (at most ``slope_k`` times ``slope``). The numbers are
    :mod:`isotrack.core.levelset`'s ``KINK_SLOPE`` and ``KINK_RATIO`` (``_kinked``)."""
    side = np.minimum(db, df)
    return (dc > slope_k * slope) & (dc > ratio_k * side) & (side <= slope_k * slope)


def release_pages(part: np.ndarray) -> None:
    """Drop the pages of ``part``, a view of a read-only memory map, from this process's memory.

    Pages of a file mapping that have been read count in the process's resident
    memory until the system needs them back: reading every frame of a 21-frame
    256^3 file (its check at load, each frame as it is used) would make 2.8 GB of
    it. The file's pages stay in the system's cache, and are read again from
    there (the map is read-only, so nothing is lost). Nothing happens where the
    platform or the array does not allow it.
    """
    raw = getattr(part, "_mmap", None)
    if (raw is None or getattr(part, "mode", None) not in ("r", "readonly")  # not a copy-on-
            or not hasattr(raw, "madvise") or not hasattr(mmap, "MADV_DONTNEED")):  # write map
        return
    try:
        start = np.frombuffer(raw, dtype=np.uint8).__array_interface__["data"][0]
        lo = part.__array_interface__["data"][0] - start
        hi = lo + part.nbytes if part.flags.c_contiguous else len(raw)
        lo = 0 if not part.flags.c_contiguous else lo // mmap.PAGESIZE * mmap.PAGESIZE
        hi = min(len(raw), -(-hi // mmap.PAGESIZE) * mmap.PAGESIZE)
        if hi > lo:
            raw.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
    except (ValueError, OSError, TypeError):  # a closed map, an unaligned one: keep the pages
        pass


def release_free_memory() -> None:
    """Give the C heap's free pages back to the operating system (glibc's ``malloc_trim``).

    glibc keeps the arrays of up to 32 MB that a frame frees in its heaps for
    the next allocations, and the arrays of concurrent frames fragment them:
    at 256^3, with two frames solved at once, a run's memory stood about
    400 MB above what its frames held (2.10 against 1.68 GB, sampled every
    50 ms, with this call after each field). Nothing happens on other C
    libraries.
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none."""
    import ctypes
    import ctypes.util

    try:
        name = ctypes.util.find_library("c")
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None
