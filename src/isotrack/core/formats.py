"""The table of file formats for level-set sequences and trajectories.

Each format module of :mod:`isotrack.io` declares its suffixes, readers and
writers once, with :func:`register`. Loading and saving (here, and so
``SampledLevelSet.load`` and ``TrackResult.save``), ``isotrack convert``,
the command line's checks of output names and the worker processes that
re-open a sequence file (``ls.source = (format name, path)``) all look
formats up in this one table. It lives in the core, which imports no format
module; ``import isotrack`` fills it.

>>> import isotrack
>>> [f.name for f in formats()]
['npz', 'zarr']
>>> lookup("run/seq.NPZ", "load_sequence").name
'npz'
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError

__all__ = ["FileFormat", "register", "formats", "by_name", "lookup", "suffix_of",
           "load_sequence", "save_sequence", "load_trajectories", "save_trajectories"]

ROLES = {"load_sequence": "a sequence to read", "save_sequence": "a sequence to write",
         "load_trajectories": "trajectories to read",
         "save_trajectories": "trajectories to write"}


@dataclass(frozen=True)
class FileFormat:
    """One file format: its name, suffixes and the readers and writers it has.

    ``load_sequence(path) -> SampledLevelSet``, ``save_sequence(path, ls)``,
    ``load_trajectories(path) -> TrackResult``, ``save_trajectories(path,
    result)``; None where the format has no such role. ``directory``: the
    format is a folder (a store), not a file.
    """

    name: str
    suffixes: tuple[str, ...]
    description: str
    load_sequence: Callable | None = None
    save_sequence: Callable | None = None
    load_trajectories: Callable | None = None
    save_trajectories: Callable | None = None
    directory: bool = False


_FORMATS: dict[str, FileFormat] = {}


def register(fmt: FileFormat) -> FileFormat:
    """Add ``fmt`` to the table (a format module calls this once, at import)."""
    for other in _FORMATS.values():
        shared = set(other.suffixes) & set(fmt.suffixes)
        if other.name != fmt.name and shared:
            raise ValueError(f"format {fmt.name!r} claims suffix {shared.pop()!r} of "
                             f"{other.name!r}")
    _FORMATS[fmt.name] = fmt
    return fmt


def formats() -> tuple[FileFormat, ...]:
    """The registered formats, in the order they were registered."""
    return tuple(_FORMATS.values())


def by_name(name: str) -> FileFormat:
    """The format called ``name`` (as in ``ls.source``); InputError if none is."""
    try:
        return _FORMATS[name]
    except KeyError:
        raise InputError(f"unknown file format {name!r} (known: "
                         f"{', '.join(_FORMATS) or 'none'})") from None


def suffix_of(path) -> str:
    """The lower-case suffix of ``path``, a trailing slash ignored (``seq.zarr/`` -> ``.zarr``)."""
    return Path(str(path).rstrip("/\\")).suffix.lower()


def lookup(path, role: str) -> FileFormat:
    """The format that can do ``role`` (a key of :data:`ROLES`) for ``path``, by its suffix.

    Raises InputError naming the path and the suffixes that would do.
    """
    suffix = suffix_of(path)
    able = [f for f in _FORMATS.values() if getattr(f, role) is not None]
    for f in able:
        if suffix in f.suffixes:
            return f
    known = ", ".join(s for f in able for s in f.suffixes)
    got = f"'{suffix}'" if suffix else "no suffix"
    raise InputError(f"{path}: {ROLES[role]} must be one of {known} (got {got})")


def load_sequence(path):
    """Read a sequence file in any registered format (by suffix) as a SampledLevelSet."""
    return lookup(path, "load_sequence").load_sequence(path)


def save_sequence(path, ls) -> None:
    """Write a SampledLevelSet in the format its suffix names, atomically."""
    lookup(path, "save_sequence").save_sequence(path, ls)


def load_trajectories(path):
    """Read a trajectories file as a TrackResult."""
    return lookup(path, "load_trajectories").load_trajectories(path)


def save_trajectories(path, result) -> None:
    """Write a TrackResult in the format its suffix names, atomically."""
    lookup(path, "save_trajectories").save_trajectories(path, result)
