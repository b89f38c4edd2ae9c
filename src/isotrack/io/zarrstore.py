"""Level-set sequences in Zarr stores: larger than memory, read frame by frame.

A store (a directory ``SEQ.zarr``) holds the arrays of the sequence ``.npz``
format (docs/formats.md): ``values`` (T, n1, n2[, n3]) chunked one frame per
chunk, ``times``, ``origin``, ``spacing`` and optional ``dt`` and ``grad``
(chunked by frame too). :func:`load_zarr` returns a
:class:`~isotrack.core.levelset.SampledLevelSet` over the Zarr arrays themselves:
a frame is read when the tracker asks for it, and only a few are cached, so
memory does not grow with the number of frames.

Works with zarr 2.x and 3.x (the ``zarr`` extra).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..core import formats
from ..core.errors import InputError
from ..core.levelset import SampledLevelSet
from ._common import FloatFrames, output_parent, short_error
from .npz import check_motion, check_points, sequence_grid

__all__ = ["load_zarr", "save_zarr", "is_zarr_path"]

FORMAT = "isotrack-sequence"


def is_zarr_path(path) -> bool:
    """Whether ``path`` names a Zarr store (by its ``.zarr`` suffix)."""
    return str(path).rstrip("/\\").lower().endswith(".zarr")


def _zarr(path):
    try:
        import zarr
    except ImportError:
        raise InputError(f"{path}: Zarr stores need the zarr package "
                         "(pip install 'isotrack[zarr]')") from None
    return zarr


def load_zarr(path):
    """Open a sequence store lazily as a :class:`~isotrack.core.levelset.SampledLevelSet`.

    Frames of ``values`` (and ``dt``, ``grad``) are read on demand. Raises
    :class:`InputError` naming the store and the array for anything missing
    or malformed; NaN or Inf in a frame is reported when that frame is read.
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: no such Zarr store (a directory)")
    zarr = _zarr(path)
    try:
        group = zarr.open_group(str(path), mode="r")
        names = set(group.array_keys())
    except Exception as e:  # zarr raises many kinds for a malformed store
        raise InputError(f"{path}: not a Zarr store ({short_error(e)})") from None

    def get(name, *, required=True, small=False):
        if name not in names:
            if required:
                raise InputError(f"{path}: missing array '{name}' (arrays present: "
                                 f"{', '.join(sorted(names)) or 'none'})")
            return None
        try:
            arr = group[name]
            kind = np.dtype(arr.dtype).kind
        except Exception as e:
            raise InputError(f"{path}: array '{name}' cannot be opened "
                             f"({short_error(e)})") from None
        if kind not in "fiub":
            raise InputError(f"{path}: array '{name}' must be numeric, got dtype {arr.dtype}")
        if small:
            try:
                return np.asarray(arr[...], dtype=float)
            except Exception as e:
                raise InputError(f"{path}: array '{name}' cannot be read "
                                 f"({short_error(e)})") from None
        return FloatFrames(arr, path, name)

    values = get("values")
    times = get("times", small=True)
    origin = get("origin", small=True)
    spacing = get("spacing", small=True)
    dt = get("dt", required=False)
    grad = get("grad", required=False)
    grid = sequence_grid(path, values.shape, times, origin, spacing)
    try:
        ls = SampledLevelSet(values, times, grid, dt=dt, grad=grad)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    # (format, absolute path): other processes re-open the store (isotrack.core.parallel)
    ls.source = ("zarr", str(path.resolve()))
    motion = get("motion_affine", required=False, small=True)
    if motion is not None:
        ls.exact_motion = check_motion(motion, ls, f"{path}: array 'motion_affine'")
    mpoints = get("motion_points", required=False, small=True)
    mpos = get("motion_positions", required=False, small=True)
    if mpoints is not None or mpos is not None:
        ls.exact_points = check_points(mpoints, mpos, ls, path)
    image = get("image_convention", required=False, small=True)
    ls.image_convention = bool(image is not None and image.size == 1 and image.item())
    return ls


def save_zarr(path, ls, *, compressor="default") -> None:
    """Write a sampled sequence as a Zarr store chunked by frame, atomically.

    ``motion_affine``, ``motion_points``, ``motion_positions`` and
    ``image_convention`` are stored as in the ``.npz``
    format (:func:`isotrack.io.npz.save_sequence`) where ``ls`` has them.

    The store is written beside ``path`` under a temporary name and renamed
    into place when complete (an existing store at ``path`` is replaced).
    Frames are copied one at a time, so ``ls`` may itself be lazy.
    """
    path = Path(path)
    zarr = _zarr(path)
    parent = output_parent(path, directory=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".zarr", dir=parent))
    try:
        group = zarr.open_group(str(tmp), mode="w")
        group.attrs["format"] = FORMAT
        T, shape, d = ls.n_frames, ls.grid.shape, ls.grid.dim
        _put(group, "times", np.asarray(ls.times, float))
        _put(group, "origin", np.asarray(ls.grid.lower, float))
        _put(group, "spacing", np.asarray(ls.grid.spacing, float))
        values = _create(group, "values", (T,) + shape, (1,) + shape)
        for k in range(T):  # one frame in memory at a time
            values[k] = ls.frame(k)
        for name, extra, src in (("dt", (), ls.exact_dt), ("grad", (d,), ls.exact_grad)):
            if src is not None:
                arr = _create(group, name, (T,) + shape + extra, (1,) + shape + extra)
                for k in range(T):
                    arr[k] = np.asarray(src[k], dtype=float)
        if getattr(ls, "exact_motion", None) is not None:
            _put(group, "motion_affine", check_motion(ls.exact_motion, ls))
        if getattr(ls, "exact_points", None) is not None:
            points, positions = check_points(*ls.exact_points, ls)
            _put(group, "motion_points", points)
            _put(group, "motion_positions", positions)
        if getattr(ls, "image_convention", False):
            _put(group, "image_convention", np.ones(1))
        old = None
        if path.exists():  # replace: move the old store aside first
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=parent))
            os.replace(path, old / "store")
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _create(group, name, shape, chunks):
    if hasattr(group, "create_array"):  # zarr 3
        return group.create_array(name, shape=shape, chunks=chunks, dtype="f8")
    return group.create_dataset(name, shape=shape, chunks=chunks, dtype="f8")  # zarr 2


def _put(group, name, data):
    arr = _create(group, name, data.shape, data.shape or None)
    arr[...] = data


formats.register(formats.FileFormat(
    "zarr", (".zarr",), "Zarr store (a folder), read one frame at a time",
    load_sequence=load_zarr, save_sequence=save_zarr, directory=True))
