"""Label-image time-lapses (instance segmentations) read from files.

A segmentation such as napari's or Cellpose's gives, per frame, an integer
image whose pixels carry the id of the object they belong to (0 is
background). :func:`load_labels` reads and checks one; the level-set
sequence of one cell is made by :mod:`isotrack.scenes.cells`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ._common import open_npz, short_error

__all__ = ["load_labels", "check_labels"]


def load_labels(path, *, key: str | None = None) -> np.ndarray:
    """Read a label time-lapse ``(T, H, W)`` of non-negative integer ids.

    ``path`` is a ``.npy`` file or an ``.npz`` file with an array ``key``
    (default ``labels``, or the only array of the file).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix == ".npz":
        with open_npz(path) as npz:
            names = npz.files
            if key is None:
                key = "labels" if "labels" in names or len(names) != 1 else names[0]
            if key not in names:
                raise InputError(f"{path}: missing array '{key}' (arrays present: "
                                 f"{', '.join(names) or 'none'})")
            try:
                arr = npz[key]
            except Exception as e:  # bad CRC, truncated member, pickled objects, ...
                raise InputError(f"{path}: array '{key}' cannot be read "
                                 f"({short_error(e)})") from None
            if not isinstance(arr, np.ndarray):  # a zip member not in .npy format
                raise InputError(f"{path}: array '{key}' cannot be read (not in .npy format)")
    elif path.suffix == ".npy":
        key = key or "labels"
        try:
            with open(path, "rb") as fh:
                arr = np.load(fh, allow_pickle=False)
        except Exception as e:  # numpy's format reader raises many kinds
            raise InputError(f"{path}: cannot read labels ({short_error(e)})") from None
        if not isinstance(arr, np.ndarray):
            raise InputError(f"{path}: not a .npy array file")
    else:
        raise InputError(f"{path}: labels must be a .npy or .npz file")
    return check_labels(arr, f"{path}: array '{key}'")


def check_labels(arr, where: str) -> np.ndarray:
    """``arr`` as a (T, H, W) int64 label array; InputError naming ``where`` if it is not one."""
    arr = np.asarray(arr)
    if arr.dtype.kind not in "iub":
        raise InputError(f"{where} must hold integer label ids, got dtype {arr.dtype}")
    if arr.ndim != 3:
        raise InputError(f"{where} must have shape (T, H, W), got {arr.shape}")
    if min(arr.shape[1:]) < 3 or arr.shape[0] < 1:
        raise InputError(f"{where} needs at least 1 frame of 3 x 3 pixels, got {arr.shape}")
    if arr.dtype.kind == "i" and arr.min() < 0:
        raise InputError(f"{where} has negative label ids (min {int(arr.min())})")
    return arr.astype(np.int64)
