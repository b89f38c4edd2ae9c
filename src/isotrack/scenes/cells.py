"""One cell of a label-image time-lapse as a level-set sequence.

Ids are often per frame and not linked across frames, and cells divide.
:func:`link_cell` follows one cell from a chosen frame forwards and
backwards by greatest overlap; where it divides or merges it stops with an
error naming the frames and ids, or follows the larger part with a
warning (``through_divisions="larger"``); :func:`label_levelset` turns its
masks into a signed distance sequence (inside negative) by fast marching (scikit-fmm) on a cropped,
upsampled grid, so points on its outline can be tracked
(:func:`label_scene`). Label files are read by :func:`isotrack.io.labels.load_labels`.

Coordinates are in pixels: ``x = (row, column)``, pixel centres at integers.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.grid import Grid
from ..core.levelset import SampledLevelSet
from ..io.labels import check_labels
from .registry import Scene

__all__ = ["DIVISIONS", "DivisionWarning", "area_jumps", "link_cell", "label_levelset",
           "label_scene"]


DIVISIONS = ("stop", "larger")


class DivisionWarning(UserWarning):
    """A linked cell divided or merged and was followed on (``through_divisions="larger"``)."""


def _split(overlaps, own_area):
    """Ids among ``overlaps`` ({id: pixels}) that share the overlap: two or more parts.

    A part counts when it has at least half the largest part's pixels and a
    tenth of ``own_area`` (the mask they overlap), so a neighbour touching the
    cell's edge is not taken for a daughter.
    """
    if not overlaps:
        return []
    top = max(overlaps.values())
    parts = [i for i, o in overlaps.items() if o >= 0.5 * top and o >= 0.1 * own_area]
    return sorted(parts, key=lambda i: -overlaps[i])


def _overlaps(labels_frame, mask):
    under = labels_frame[mask]
    under = under[under > 0]
    if len(under) == 0:
        return {}
    counts = np.bincount(under)
    ids = np.flatnonzero(counts)
    return dict(zip(ids.tolist(), counts[ids].tolist()))


def link_cell(labels, cell: int, *, frame: int = 0, name: str = "labels",
              through_divisions: str = "stop"):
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
    through_divisions : {"stop", "larger"}
        What happens where the cell divides (its mask overlaps two or more
        labels of the next frame about equally) or merges (another cell's
        mask overlaps the label it goes to as much as its own does): "stop"
        raises InputError naming the frames and the ids; "larger" follows the
        larger part (the daughter with more pixels; through a merge, the
        merged cell) and warns with a :class:`DivisionWarning`.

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

    if through_divisions not in DIVISIONS:
        raise InputError(f"through_divisions must be one of {', '.join(DIVISIONS)}, got "
                         f"{through_divisions!r}")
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
    who = f"{name}: cell {cell} (of frame {frame})"
    for step in (1, -1):  # forwards, then backwards (a loop over frames)
        k = frame
        while 0 <= k + step < T:
            j = k + step
            over = _overlaps(labels[j], masks[k])
            if not over:
                raise InputError(f"{who} is lost at frame {j}: no label there overlaps it in "
                                 f"frame {k}")
            area = {i: int(np.count_nonzero(labels[j] == i)) for i in over}
            parts = _split(over, int(masks[k].sum()))
            # forwards, parts in frame j are daughters; backwards they are cells that merged
            event = "divides" if step == 1 else "merges"
            if len(parts) < 2:
                nxt, parts = max(over, key=over.get), []
            else:
                nxt = max(parts, key=lambda i: area[i])  # the larger part
            if not parts:  # the other way round: other labels of frame k in the one chosen
                back = _overlaps(labels[k], labels[j] == nxt)
                both = _split(back, int(area[nxt]))
                if len(both) >= 2 and ids[k] in both:
                    parts, event = both, "merges" if step == 1 else "divides"
            if parts:
                a, b = sorted((k, j))
                where = j if (event == "divides") == (step == 1) else k
                sizes = {i: int(np.count_nonzero(labels[where] == i)) for i in parts}
                listed = " and ".join(f"{i} ({sizes[i]} px)" for i in sorted(parts))
                text = (f"{who} {event} between frames {a} and {b}: ids {listed} of frame "
                        f"{where}")
                if through_divisions == "stop":
                    raise InputError(text)
                warnings.warn(DivisionWarning(f"{text}; followed id {nxt} of frame {j} "
                                              f"({area[nxt]} px)"), stacklevel=2)
            masks[j], ids[j] = labels[j] == nxt, nxt
            k = j
    return masks, ids


def area_jumps(labels, ids, *, factor: float = 3.0):
    """Frames where a linked cell's area changes by more than ``factor``: ``[(k, a_k, a_k+1)]``.

    A segmentation that loses most of a cell for a frame (or a cell leaving
    the image) shows up as such a jump; the linking goes on, but the outline
    tracked there is not the cell's.

    Examples
    --------
    >>> import numpy as np
    >>> lab = np.zeros((3, 20, 20), int)
    >>> lab[0, 2:12, 2:12] = 1; lab[1, 2:5, 2:5] = 1; lab[2, 2:12, 2:12] = 1
    >>> area_jumps(lab, [1, 1, 1])
    [(0, 100, 9), (1, 9, 100)]
    """
    ids = np.asarray(ids)
    areas = np.array([int(np.count_nonzero(labels[k] == ids[k])) for k in range(len(ids))])
    a0, a1 = np.maximum(areas[:-1], 1), np.maximum(areas[1:], 1)
    jumps = (a1 > factor * a0) | (a0 > factor * a1)
    return [(int(k), int(areas[k]), int(areas[k + 1])) for k in np.flatnonzero(jumps)]


def label_levelset(labels, cell: int, *, frame: int = 0, times=None, margin: int = 6,
                   upsample: int = 4, smooth: float = 1.0, name: str = "labels",
                   through_divisions: str = "stop"):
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
    through_divisions : {"stop", "larger"}
        At a division or merge: raise, or follow the larger part (see :func:`link_cell`).

    Returns
    -------
    ls : SampledLevelSet
        In pixel units, on the grid of the crop; inside negative;
        ``ls.image_convention`` is True (plots draw rows down).
    ids : (T,) int
        The cell's id in each frame.
    """
    import skfmm
    from scipy import ndimage

    masks, ids = link_cell(labels, cell, frame=frame, name=name,
                           through_divisions=through_divisions)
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
        ls = SampledLevelSet(values, times, grid)
    except InputError as e:
        raise InputError(f"{name}: {e}") from None
    ls.image_convention = True  # pixels (row, column): drawn as the image is
    return ls, ids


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
