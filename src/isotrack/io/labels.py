"""Label-image time-lapses (instance segmentations) read from files.

A segmentation such as napari's or Cellpose's gives, per frame, an integer
image whose pixels carry the id of the object they belong to (0 is
background). :func:`load_labels` reads and checks one (``.npy``, ``.npz``,
a multi-page TIFF stack or a Zarr array); the level-set
sequence of one cell is made by :mod:`isotrack.scenes.cells`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ._common import open_npz, short_error
from .zarrstore import _zarr

__all__ = ["LABEL_SUFFIXES", "load_labels", "check_labels"]


LABEL_SUFFIXES = (".npz", ".npy", ".tif", ".tiff", ".zarr")


def load_labels(path, *, key: str | None = None) -> np.ndarray:
    """Read a label time-lapse ``(T, H, W)`` of non-negative integer ids.

    Parameters
    ----------
    path : str or Path
        A ``.npy`` file; an ``.npz`` file with an array ``key`` (default
        ``labels``, or the only array of the file); a multi-page TIFF stack
        ``.tif``/``.tiff`` (one page per frame, as tifffile, Fiji and napari
        write them; needs ``isotrack[tiff]``); or a Zarr array ``.zarr`` (or a
        Zarr group holding an array ``key``, default ``labels``; needs
        ``isotrack[zarr]``).
    key : str, optional
        The array's name inside an ``.npz`` file or a Zarr group.

    Returns
    -------
    labels : (T, H, W) int64 array
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".zarr":
        return _load_zarr_labels(path, key)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if suffix == ".npz":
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
    elif suffix == ".npy":
        key = key or "labels"
        try:
            with open(path, "rb") as fh:
                arr = np.load(fh, allow_pickle=False)
        except Exception as e:  # numpy's format reader raises many kinds
            raise InputError(f"{path}: cannot read labels ({short_error(e)})") from None
        if not isinstance(arr, np.ndarray):
            raise InputError(f"{path}: not a .npy array file")
    elif suffix in (".tif", ".tiff"):
        return check_labels(_read_tiff(path), f"{path}: the TIFF stack")
    else:
        raise InputError(f"{path}: labels must be a .npy, .npz, .tif/.tiff file or a .zarr "
                         "store")
    return check_labels(arr, f"{path}: array '{key}'")


def _read_tiff(path: Path) -> np.ndarray:
    """All pages of a TIFF stack as one array; a single 2D page is one frame."""
    try:
        import tifffile
    except ImportError:
        raise InputError(f"{path}: TIFF label stacks need the tifffile package "
                         "(pip install 'isotrack[tiff]')") from None

    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.CRITICAL)  # damaged files are reported below, in one line
    try:
        with tifffile.TiffFile(path) as tif:
            if len(tif.pages) == 0:
                raise InputError(f"{path}: cannot read the TIFF stack (no image pages)")
            arr = np.asarray(tif.asarray())
    except InputError:
        raise
    except Exception as e:  # tifffile raises many kinds on damaged files
        raise InputError(f"{path}: cannot read the TIFF stack ({short_error(e)})") from None
    finally:
        log.setLevel(level)
    if arr.ndim > 3:  # ImageJ hyperstacks (T, Z, C, H, W): drop singleton planes, channels
        lead = [n for n in arr.shape[:-2] if n != 1] or [1]
        arr = arr.reshape(tuple(lead) + arr.shape[-2:])
    if arr.ndim == 2:
        arr = arr[None]
    return arr


def _load_zarr_labels(path: Path, key: str | None) -> np.ndarray:

    if not path.is_dir():
        raise InputError(f"{path}: no such Zarr store (a directory)")
    zarr = _zarr(path)
    try:
        node = zarr.open(str(path), mode="r")
    except Exception as e:  # not a store, damaged metadata, ...
        raise InputError(f"{path}: cannot open the Zarr store ({short_error(e)})") from None
    where = f"{path}"
    if not hasattr(node, "shape"):  # a group: the array ``key`` in it
        key = key or "labels"
        names = sorted(node.array_keys()) if hasattr(node, "array_keys") else []
        if key not in names:
            raise InputError(f"{path}: missing array '{key}' (arrays present: "
                             f"{', '.join(names) or 'none'})")
        node, where = node[key], f"{path}: array '{key}'"
    try:
        arr = np.asarray(node[...])
    except Exception as e:
        raise InputError(f"{where} cannot be read ({short_error(e)})") from None
    return check_labels(arr, where)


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
