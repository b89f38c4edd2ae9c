"""Files in and out: sequences (npz, Zarr), trajectories, seeds, meshes, label images.

Importing this package registers its formats in :mod:`isotrack.core.formats`;
:func:`load_sequence`, :func:`save_sequence`, :func:`load_trajectories` and
:func:`save_trajectories` pick the format by the path's suffix.
"""

from ..core.errors import InputError
from ..core.formats import (
    formats,
    load_sequence,
    load_trajectories,
    lookup,
    save_sequence,
    save_trajectories,
)
from . import npz, zarrstore  # noqa: F401  (each registers its format)
from ._common import atomic_write, output_parent
from .npz import load_seeds

__all__ = ["load_sequence", "save_sequence", "load_trajectories", "save_trajectories",
           "load_seeds", "convert", "formats", "atomic_write", "output_parent"]


def convert(src, dst) -> None:
    """Convert a sequence from one registered format to another (by suffix), atomically.

    Frames are copied one at a time where the source is lazy (a Zarr store).

    Examples
    --------
    ``convert("seq.npz", "seq.zarr")`` and back.
    """
    a, b = lookup(src, "load_sequence"), lookup(dst, "save_sequence")
    if a is b:
        raise InputError(f"{src} -> {dst}: both are in the {a.name} format; convert writes a "
                         f"sequence in another format ({', '.join(f.name for f in formats())})")
    b.save_sequence(dst, a.load_sequence(src))
