"""What every reader and writer shares: output checks, atomic writes, checked npz arrays.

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

from ..core._util import release_pages
from ..core.errors import InputError

__all__ = ["output_parent", "atomic_write", "open_npz", "short_error", "get_array",
           "FloatFrames", "npz_member_map"]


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


def open_npz(path):
    """``path`` opened as an NpzFile (a context manager); InputError if it is not one."""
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
        raise InputError(f"{path}: not an npz file ({short_error(e)})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        fh.close()
        raise InputError(f"{path}: not an npz file (it holds a single array)")
    npz.fid = fh  # closed with the NpzFile
    return npz


def short_error(e: Exception) -> str:
    """``Type: message`` on one line, at most 200 characters."""
    return f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"


def get_array(npz, path, name, *, ndim=None, required=True):
    """Array ``name`` of an open npz, checked numeric (and of ``ndim``); None if optional."""
    if name not in npz.files:
        if required:
            have = ", ".join(npz.files) or "none"
            raise InputError(f"{path}: missing array '{name}' (arrays present: {have})")
        return None
    try:
        arr = npz[name]
    except Exception as e:  # object arrays (pickle), bad CRC, truncated or bad headers, ...
        raise InputError(f"{path}: array '{name}' cannot be read ({short_error(e)})") from None
    if not isinstance(arr, np.ndarray):  # a zip member that is not in .npy format
        raise InputError(f"{path}: array '{name}' cannot be read (not in .npy format)")
    if arr.dtype.kind not in "fiub":
        raise InputError(f"{path}: array '{name}' must be numeric, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise InputError(f"{path}: array '{name}' must have {ndim} dimension(s), "
                         f"got shape {arr.shape}")
    return arr


class FloatFrames:
    """An on-disk array (a Zarr array, a memory map) seen as float frames: ``a[k]`` reads
    one frame as float64.

    Read errors (a missing or corrupt chunk) become :class:`InputError` naming the file.
    """

    def __init__(self, arr, path, name):
        self._arr, self._path, self._name = arr, path, name
        self.shape = tuple(arr.shape)
        self.ndim = len(self.shape)
        self.dtype = np.dtype(float)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        try:
            part = self._arr[key]
            out = np.asarray(part, dtype=float)
            release_pages(part)  # converted: a memory map's pages are not needed (else nothing)
            return out
        except Exception as e:  # zarr, its codecs and the OS raise many kinds
            raise InputError(f"{self._path}: array '{self._name}'[{key}] cannot be read "
                             f"({short_error(e)})") from None

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self[...], dtype=dtype)


def npz_member_map(path, name):
    """Array ``name`` of the npz at ``path`` as a read-only memory map, or None.

    Only for a member stored without compression (``np.savez``, which the
    sequence files use) in ``.npy`` format: the map starts at the member's
    data, found from its local zip header and its ``.npy`` header. Frames are
    then read as they are used, so a sequence larger than the memory can be
    tracked. None where the member is compressed, missing or not a plain
    numeric array (the caller reads it whole instead).
    """
    import struct
    import tokenize
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            info = zf.getinfo(name + ".npy")
        if info.compress_type != zipfile.ZIP_STORED:
            return None
        with open(path, "rb") as fh:
            fh.seek(info.header_offset)
            local = fh.read(30)
            if local[:4] != b"PK\x03\x04":
                return None
            n_name, n_extra = struct.unpack("<HH", local[26:30])
            fh.seek(info.header_offset + 30 + n_name + n_extra)
            version = np.lib.format.read_magic(fh)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read_header is None:
                return None
            shape, fortran, dtype = read_header(fh)
            offset = fh.tell()
    # numpy's header reader tokenizes the header's dict: a flipped byte there raises
    # SyntaxError or tokenize.TokenError, and the plain read below reports it
    except (KeyError, OSError, ValueError, SyntaxError, tokenize.TokenError,
            zipfile.BadZipFile, struct.error):
        return None
    if dtype.kind not in "fiu" or dtype.hasobject or not shape or np.prod(shape) == 0:
        return None
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                     order="F" if fortran else "C")
