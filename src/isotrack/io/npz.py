"""Reading and writing the file formats of DESIGN.md.

Every loader checks what it reads and raises :class:`~isotrack.core.errors.InputError`
with one line naming the file, the array and what is wrong. Every writer
writes to a temporary file beside the target and renames it into place, so a
failed or interrupted run never leaves a partial output file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.grid import Grid

__all__ = ["load_sequence", "save_sequence", "save_trajectories", "load_trajectories",
           "load_seeds", "atomic_write", "output_parent"]


def output_parent(path, *, directory=False) -> Path:
    """The existing folder an output ``path`` will be written in; InputError if there is none.

    With ``directory``, ``path`` itself must be a folder if it exists.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: directory {parent} does not exist")
    if directory and path.exists() and not path.is_dir():
        raise InputError(f"{path}: exists and is not a directory")
    return parent


class atomic_write:
    """Context manager yielding a temporary path that replaces ``path`` on success."""

    def __init__(self, path, suffix=""):
        self.path = Path(path)
        self.suffix = suffix or self.path.suffix

    def __enter__(self) -> Path:
        parent = output_parent(self.path)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=self.suffix, dir=parent)
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            umask = os.umask(0)
            os.umask(umask)
            if self.tmp.is_file():  # mkstemp makes 0600 files; give the usual permissions
                os.chmod(self.tmp, 0o666 & ~umask)
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
        return False


def _open_npz(path):
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        fh = open(path, "rb")
    except OSError as e:
        raise InputError(f"{path}: cannot open ({e.strerror})") from None
    try:  # numpy leaks the file it opened when the zip is bad: give it ours
        npz = np.load(fh, allow_pickle=False)
    except Exception as e:  # zipfile and numpy's format reader raise many kinds
        fh.close()
        raise InputError(f"{path}: not an npz file ({_short(e)})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        fh.close()
        raise InputError(f"{path}: not an npz file (it holds a single array)")
    npz.fid = fh  # closed with the NpzFile
    return npz


def _short(e: Exception) -> str:
    """``Type: message`` on one line, at most 200 characters."""
    return f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"


def _get(npz, path, name, *, ndim=None, required=True):
    if name not in npz.files:
        if required:
            have = ", ".join(npz.files) or "none"
            raise InputError(f"{path}: missing array '{name}' (arrays present: {have})")
        return None
    try:
        arr = npz[name]
    except Exception as e:  # object arrays (pickle), bad CRC, truncated or bad headers, ...
        raise InputError(f"{path}: array '{name}' cannot be read ({_short(e)})") from None
    if not isinstance(arr, np.ndarray):  # a zip member that is not in .npy format
        raise InputError(f"{path}: array '{name}' cannot be read (not in .npy format)")
    if arr.dtype.kind not in "fiub":
        raise InputError(f"{path}: array '{name}' must be numeric, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise InputError(f"{path}: array '{name}' must have {ndim} dimension(s), "
                         f"got shape {arr.shape}")
    return arr


def load_sequence(path):
    """Read a sequence ``.npz`` (values, times, origin, spacing[, dt, grad]) as SampledLevelSet.

    A path ending in ``.zarr`` is opened lazily as a Zarr store (:mod:`isotrack.io.zarrstore`).
    """
    from ..core.levelset import SampledLevelSet

    if str(path).rstrip("/\\").lower().endswith(".zarr"):
        from .zarrstore import load_zarr

        return load_zarr(path)

    with _open_npz(path) as npz:
        values = _get(npz, path, "values")
        times = _get(npz, path, "times", ndim=1)
        origin = _get(npz, path, "origin", ndim=1)
        spacing = _get(npz, path, "spacing")
        dt = _get(npz, path, "dt", required=False)
        grad = _get(npz, path, "grad", required=False)
    grid = sequence_grid(path, values.shape, times, origin, spacing)
    try:
        ls = SampledLevelSet(values.astype(float, copy=False), times.astype(float), grid,
                             dt=None if dt is None else dt.astype(float, copy=False),
                             grad=None if grad is None else grad.astype(float, copy=False))
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    # (format, absolute path): lets other processes re-open the file (isotrack.core.parallel)
    ls.source = ("npz", str(Path(path).resolve()))
    return ls


def sequence_grid(path, values_shape, times, origin, spacing) -> Grid:
    """Check the small arrays of a sequence (npz or Zarr) and return its grid.

    Raises InputError naming ``path``, the array and what is wrong.
    """
    shape = tuple(int(n) for n in values_shape)
    d = len(shape) - 1
    if d not in (2, 3):
        raise InputError(f"{path}: array 'values' must have shape (T, n1, n2) or "
                         f"(T, n1, n2, n3), got {shape}")
    times = np.asarray(times)
    if times.ndim != 1:
        raise InputError(f"{path}: array 'times' must have 1 dimension(s), got shape "
                         f"{times.shape}")
    origin = np.asarray(origin, dtype=float)
    if origin.shape != (d,):
        raise InputError(f"{path}: array 'origin' must have {d} entries for "
                         f"{d}D values, got shape {origin.shape}")
    spacing = np.asarray(spacing, dtype=float)
    if spacing.size not in (1, d):
        raise InputError(f"{path}: array 'spacing' must have 1 or {d} entries")
    spacing = np.broadcast_to(spacing.reshape(-1), (d,))
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise InputError(f"{path}: array 'spacing' must be positive, got {spacing.tolist()}")
    if not np.all(np.isfinite(origin)):
        raise InputError(f"{path}: array 'origin' contains NaN or Inf")
    if min(shape[1:]) < 2:
        raise InputError(f"{path}: array 'values' needs at least 2 samples per axis, "
                         f"got shape {shape}")
    if len(times) != shape[0]:
        raise InputError(f"{path}: array 'times' has {len(times)} entries but 'values' has "
                         f"{shape[0]} frames")
    with np.errstate(over="ignore", invalid="ignore"):
        upper = origin + spacing * (np.asarray(shape[1:]) - 1)
    if not np.all(np.isfinite(upper)) or np.any(upper <= origin):
        raise InputError(f"{path}: arrays 'origin' and 'spacing' give a grid whose far corner "
                         f"{upper.tolist()} is not finite or not beyond the origin")
    return Grid.from_spacing(shape[1:], origin, spacing)


def save_sequence(path, ls) -> None:
    """Write a SampledLevelSet as a sequence ``.npz`` (or ``.zarr`` store), atomically."""
    if str(path).rstrip("/\\").lower().endswith(".zarr"):
        from .zarrstore import save_zarr

        return save_zarr(path, ls)
    arrays = dict(values=np.stack([ls.frame(k) for k in range(ls.n_frames)]), times=ls.times,
                  origin=ls.grid.lower, spacing=ls.grid.spacing)
    if ls._dt is not None:
        arrays["dt"] = np.asarray(ls._dt)
    if ls._grad is not None:
        arrays["grad"] = np.asarray(ls._grad)
    with atomic_write(path, ".npz") as tmp:
        # uncompressed: zlib gains 7% on smooth float fields (75^3, 51 frames: 172 -> 160 MB)
        # and costs every run 1.2 s of decompression, a sixth of a whole track at 75^3
        np.savez(tmp, **arrays)


def save_trajectories(path, result) -> None:
    """Write positions, alive, times[, faces] (atomically)."""
    arrays = dict(positions=result.positions, alive=result.alive, times=result.times)
    if result.faces is not None:
        arrays["faces"] = np.asarray(result.faces)
    with atomic_write(path, ".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def load_trajectories(path):
    """Read a trajectories ``.npz`` back as a TrackResult."""
    from ..core.tracker import TrackResult

    with _open_npz(path) as npz:
        pos = _get(npz, path, "positions", ndim=3)
        alive = _get(npz, path, "alive", ndim=2).astype(bool)
        times = _get(npz, path, "times", ndim=1)
        faces = _get(npz, path, "faces", ndim=2, required=False)
    return TrackResult(pos, alive, times, faces=faces)


def load_seeds(path, dim: int) -> np.ndarray:
    """Seed points ``(P, dim)`` from a ``.npy`` file (or ``.txt``/``.csv``, one point a line)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        if path.suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif path.suffix in (".txt", ".csv", ".xyz"):
            arr = np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, ndmin=2)
        else:
            raise InputError(f"{path}: seeds must be a .npy, .txt or .csv file of points")
    except (ValueError, OSError, EOFError) as e:
        raise InputError(f"{path}: cannot read seeds ({e})") from None
    if arr.dtype.kind not in "fiu":
        raise InputError(f"{path}: seeds must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != dim or len(arr) == 0:
        raise InputError(f"{path}: seeds must have shape (P, {dim}) for a {dim}D sequence, "
                         f"got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: seeds contain NaN or Inf")
    return arr.astype(float)
