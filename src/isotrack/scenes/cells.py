"""One cell of a label-image time-lapse as a level-set sequence.

Ids are often per frame and not linked across frames, and cells divide.
:func:`link_cell` follows one cell from a chosen frame forwards and
backwards by greatest overlap (a dividing cell is followed into its larger
part); :func:`label_levelset` turns its masks into a signed distance
sequence (inside negative) by fast marching (scikit-fmm) on a cropped,
upsampled grid, so points on its outline can be tracked
(:func:`label_scene`). Label files are read by :func:`isotrack.io.labels.load_labels`.

Coordinates are in pixels: ``x = (row, column)``, pixel centres at integers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.grid import Grid
from ..core.levelset import SampledLevelSet
from ..io.labels import check_labels
from .registry import Scene

__all__ = ["link_cell", "label_levelset", "label_scene"]


def link_cell(labels, cell: int, *, frame: int = 0, name: str = "labels"):
    """Follow the cell with id ``cell`` in ``frame`` through all frames by greatest overlap.

    Parameters
    ----------
    labels : (T, H, W) int array
    cell : int
        Its id in ``frame``.
    frame : int
        The frame where ``cell`` names it.
    name : str
        Named in error messages (e.g. the file).

    Returns
    -------
    masks : (T, H, W) bool
    ids : (T,) int
        The cell's id in each frame.

    Examples
    --------
    >>> import numpy as np
    >>> lab = np.zeros((2, 5, 5), int); lab[0, 1:3, 1:3] = 4; lab[1, 2:4, 1:3] = 7
    >>> link_cell(lab, 4)[1].tolist()
    [4, 7]
    """
    labels = check_labels(labels, f"{name}")
    T = len(labels)
    if not 0 <= frame < T:
        raise InputError(f"{name}: frame {frame} does not exist (there are {T} frames)")
    if cell <= 0 or not np.any(labels[frame] == cell):
        present = np.unique(labels[frame])
        present = present[present > 0]
        raise InputError(f"{name}: no cell with id {cell} in frame {frame} "
                         f"(ids there: {', '.join(map(str, present.tolist())) or 'none'})")
    masks = np.zeros(labels.shape, dtype=bool)
    ids = np.zeros(T, dtype=np.int64)
    masks[frame], ids[frame] = labels[frame] == cell, cell
    for step in (1, -1):  # forwards, then backwards (a loop over frames)
        k = frame
        while 0 <= k + step < T:
            under = labels[k + step][masks[k]]
            under = under[under > 0]
            if len(under) == 0:
                raise InputError(f"{name}: cell {cell} (of frame {frame}) is lost at frame "
                                 f"{k + step}: no label there overlaps it in frame {k}")
            nxt = int(np.argmax(np.bincount(under)))
            masks[k + step], ids[k + step] = labels[k + step] == nxt, nxt
            k += step
    return masks, ids


def label_levelset(labels, cell: int, *, frame: int = 0, times=None, margin: int = 6,
                   upsample: int = 4, smooth: float = 1.0, name: str = "labels"):
    """The signed distance sequence of one cell of a label time-lapse.

    Parameters
    ----------
    labels : (T, H, W) int array
    cell, frame : int
        The cell's id in ``frame`` (see :func:`link_cell`).
    times : (T,) float array, optional
        Frame times; default ``0, 1, ..., T - 1``.
    margin : int
        Pixels kept around the box of all the cell's masks (the grid is cropped to it).
    upsample : int
        Grid vertices per pixel along each axis.
    smooth : float
        Standard deviation (pixels) of the Gaussian that smooths each mask
        before its boundary (the 0.5 level) is taken; 0 for none.
    name : str
        Named in error messages.

    Returns
    -------
    ls : SampledLevelSet
        In pixel units, on the grid of the crop; inside negative.
    ids : (T,) int
        The cell's id in each frame.
    """
    import skfmm
    from scipy import ndimage

    masks, ids = link_cell(labels, cell, frame=frame, name=name)
    T, H, W = masks.shape
    if int(upsample) < 1 or margin < 0 or smooth < 0:
        raise InputError(f"upsample must be >= 1, margin and smooth >= 0 (got {upsample}, "
                         f"{margin}, {smooth})")
    upsample = int(upsample)
    rows, cols = np.nonzero(masks.any(axis=0))
    lo = np.maximum([rows.min() - margin, cols.min() - margin], 0)
    hi = np.minimum([rows.max() + margin, cols.max() + margin], [H - 1, W - 1])
    hi = np.maximum(hi, lo + 2)
    n = (hi - lo) * upsample + 1
    fine = [lo[a] + np.arange(n[a]) / upsample for a in range(2)]
    coords = np.stack(np.meshgrid(*fine, indexing="ij"))
    h = 1.0 / upsample
    values = np.empty((T, n[0], n[1]))
    for k in range(T):  # one fast march per frame
        ind = masks[k].astype(float)
        if smooth > 0:
            ind = ndimage.gaussian_filter(ind, smooth, mode="nearest")
        phi = 0.5 - ndimage.map_coordinates(ind, coords, order=1, mode="nearest")
        if phi.min() >= 0 or phi.max() <= 0:
            raise InputError(f"{name}: the cell (id {ids[k]}) in frame {k} is too small for "
                             f"its outline to survive smoothing by {smooth} pixels")
        values[k] = skfmm.distance(phi, dx=h)
    times = np.arange(T, dtype=float) if times is None else np.asarray(times, dtype=float)
    grid = Grid.from_spacing(tuple(n), lo.astype(float), h)
    try:
        return SampledLevelSet(values, times, grid), ids
    except InputError as e:
        raise InputError(f"{name}: {e}") from None


def label_scene(labels, cell: int, *, frame: int = 0, name: str = "labels", **options):
    """A :class:`~isotrack.scenes.Scene` of one cell: its sequence, grid, times and outline seeds.

    ``options`` go to :func:`label_levelset`. There is no ground truth
    (``truth`` returns None); ``seeds(n)`` spreads ``n`` points over the
    outline in the first frame.
    """
    ls, ids = label_levelset(labels, cell, frame=frame, name=name, **options)
    g = ls.grid
    inside = ls.frame(0) <= 0
    pts = g.points(np.flatnonzero(inside.ravel()))
    size = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) if len(pts) else 0.0
    return Scene(name=f"{Path(str(name)).name} cell {cell}",
                 description=f"cell {cell} of frame {frame}, ids per frame "
                             f"{ids.tolist()}", levelset=ls, grid=g, times=ls.times,
                 size=size, rigid=False)
