"""Trajectories as a CSV table that napari's Tracks layer reads: ``track_id, t, [z,] y, x``.

napari draws tracks from an ``(N, D + 1)`` array whose columns are the track
id, the time point and the coordinates in the image's axis order; isotrack's
points are in that order already (grids are 'ij': for a label image,
``x = (row, column)`` is napari's ``(y, x)``). One row per particle and frame
while the particle is tracked (``alive``); ``t`` is the frame index, so the
tracks line up with the frames of the image or label stack they came from.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import InputError
from ._common import atomic_write

__all__ = ["napari_tracks", "save_napari_tracks", "load_napari_tracks"]

HEADER = {2: ("track_id", "t", "y", "x"), 3: ("track_id", "t", "z", "y", "x")}


def napari_tracks(result) -> np.ndarray:
    """The ``(N, d + 2)`` array napari's ``viewer.add_tracks`` takes, from a TrackResult.

    Rows ``(track_id, t, [z,] y, x)`` sorted by track then frame; a particle
    contributes the frames on which it is alive.

    Examples
    --------
    >>> import numpy as np
    >>> from isotrack import TrackResult
    >>> pos = np.arange(12.0).reshape(3, 2, 2)
    >>> alive = np.array([[True, True], [True, True], [True, False]])
    >>> napari_tracks(TrackResult(pos, alive, np.arange(3.0)))[:, :2].tolist()
    [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [1.0, 0.0], [1.0, 1.0]]
    """
    pos = np.asarray(result.positions, dtype=float)
    T, P, d = pos.shape
    keep = np.asarray(result.alive, dtype=bool) & np.isfinite(pos).all(axis=2)  # (T, P)
    p, t = np.nonzero(keep.T)  # track-major order
    return np.column_stack([p.astype(float), t.astype(float), pos[t, p]])


def save_napari_tracks(path, result) -> int:
    """Write :func:`napari_tracks` as CSV with the header ``track_id,t,[z,]y,x``, atomically.

    Returns the number of rows written. Open it with napari (File > Open, or
    ``viewer.add_tracks(np.loadtxt(path, delimiter=",", skiprows=1))``).
    """

    data = napari_tracks(result)
    d = data.shape[1] - 2
    if d not in HEADER:
        raise InputError(f"{path}: napari tracks need 2D or 3D positions, got {d}D")
    fmt = ["%d", "%d"] + ["%.10g"] * d
    with atomic_write(path, ".csv") as tmp:
        np.savetxt(tmp, data, fmt=fmt, delimiter=",", header=",".join(HEADER[d]), comments="")
    return len(data)


def load_napari_tracks(path) -> np.ndarray:
    """Read a tracks CSV written by :func:`save_napari_tracks` back as an ``(N, d + 2)`` array."""
    with open(path, encoding="ascii") as fh:
        head = fh.readline().strip().split(",")
    if tuple(head) not in HEADER.values():
        raise InputError(f"{path}: not a napari tracks table (header {','.join(head)!r}, "
                         f"expected track_id,t,[z,]y,x)")
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
