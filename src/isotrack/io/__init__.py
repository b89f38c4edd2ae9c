"""Files in and out: sequences (npz, Zarr), trajectories, seeds, meshes, label images."""

from .npz import (
    atomic_write,
    load_seeds,
    load_sequence,
    load_trajectories,
    output_parent,
    save_sequence,
    save_trajectories,
)

__all__ = ["load_sequence", "save_sequence", "load_trajectories", "save_trajectories",
           "load_seeds", "atomic_write", "output_parent"]
