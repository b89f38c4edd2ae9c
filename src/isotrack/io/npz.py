"""The ``.npz`` formats: sequences and trajectories (docs/formats.md), and seed files.

Registered in :mod:`isotrack.core.formats` as ``"npz"``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core import formats
from ..core.errors import InputError
from ..core.grid import Grid
from ..core.levelset import SampledLevelSet
from ..core.tracker import TrackResult
from ._common import FloatFrames, atomic_write, get_array, npz_member_map, open_npz

__all__ = ["load_sequence", "save_sequence", "save_trajectories", "load_trajectories",
           "load_seeds", "sequence_grid", "check_motion",
           "check_points"]


def load_sequence(path):
    """Read a sequence ``.npz`` (values, times, origin, spacing[, dt, grad]) as SampledLevelSet.

    Any registered format (a ``.zarr`` store too) is read by
    :func:`isotrack.io.load_sequence`, which dispatches on the suffix.
    """
    with open_npz(path) as npz:
        values = _frames(npz, path)
        times = get_array(npz, path, "times", ndim=1)
        origin = get_array(npz, path, "origin", ndim=1)
        spacing = get_array(npz, path, "spacing")
        dt = get_array(npz, path, "dt", required=False)
        grad = get_array(npz, path, "grad", required=False)
        motion = get_array(npz, path, "motion_affine", ndim=3, required=False)
        mpoints = get_array(npz, path, "motion_points", ndim=2, required=False)
        mpos = get_array(npz, path, "motion_positions", ndim=3, required=False)
        image = get_array(npz, path, "image_convention", required=False)
    grid = sequence_grid(path, values.shape, times, origin, spacing)
    try:
        ls = SampledLevelSet(values, times.astype(float), grid,
                             dt=None if dt is None else dt.astype(float, copy=False),
                             grad=None if grad is None else grad.astype(float, copy=False))
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    # (format, absolute path): lets other processes re-open the file (isotrack.core.parallel)
    ls.source = ("npz", str(Path(path).resolve()))
    if motion is not None:
        ls.exact_motion = check_motion(motion, ls, f"{path}: array 'motion_affine'")
    if mpoints is not None or mpos is not None:
        ls.exact_points = check_points(mpoints, mpos, ls, path)
    ls.image_convention = bool(image is not None and image.size == 1 and image.item())
    return ls


def _frames(npz, path):
    """The ``values`` of a sequence npz as float frames, read as they are used.

    Stored without compression (as :func:`save_sequence` writes), the member
    is memory-mapped (:func:`~isotrack.io._common.npz_member_map`): a frame
    is read from the file when the tracker asks for it, so the sequence need
    not fit in memory. Otherwise it is read whole.
    """
    if "values" in npz.files:
        mapped = npz_member_map(path, "values")
        if mapped is not None and mapped.ndim >= 3:
            return mapped if mapped.dtype == np.float64 else FloatFrames(mapped, path, "values")
    return get_array(npz, path, "values").astype(float, copy=False)


def check_points(points, positions, ls, path="sequence"):
    """``(points (P, d), positions (T, P, d))`` of a sequence's ``exact_points``, checked.

    Raises InputError naming ``path`` when one is missing, the shapes do not
    fit the sequence, or an entry is NaN or Inf.
    """
    if points is None or positions is None:
        raise InputError(f"{path}: arrays 'motion_points' and 'motion_positions' come "
                         "together (one is missing)")
    points = np.asarray(points, dtype=float)
    positions = np.asarray(positions, dtype=float)
    T, d = ls.n_frames, ls.dim
    P = len(points)
    if points.shape != (P, d) or positions.shape != (T, P, d):
        raise InputError(f"{path}: arrays 'motion_points' {points.shape} and "
                         f"'motion_positions' {positions.shape} must have shapes (P, {d}) and "
                         f"({T}, P, {d})")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(positions))):
        raise InputError(f"{path}: arrays 'motion_points' or 'motion_positions' contain NaN "
                         "or Inf")
    return points, positions


def check_motion(motion, ls, where="motion_affine") -> np.ndarray:
    """``motion`` as float ``(T, d, d + 1)`` affine maps for the frames of ``ls``, checked.

    Raises InputError naming ``where`` when the shape does not fit the
    sequence or an entry is NaN or Inf.
    """
    motion = np.asarray(motion, dtype=float)
    T, d = ls.n_frames, ls.dim
    if motion.shape != (T, d, d + 1):
        raise InputError(f"{where} must have shape ({T}, {d}, {d + 1}) (one affine map per "
                         f"frame), got {motion.shape}")
    if not np.all(np.isfinite(motion)):
        raise InputError(f"{where} contains NaN or Inf")
    return motion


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
    """Write a SampledLevelSet as a sequence ``.npz``, atomically.

    Beside the frames: ``motion_affine`` where ``ls.exact_motion`` is set
    (the exact motion, ``(T, d, d + 1)`` affine maps), ``motion_points`` and
    ``motion_positions`` where ``ls.exact_points`` is, and ``image_convention``
    where ``ls.image_convention`` is (pixels of an image, drawn rows down).
    """
    arrays = dict(values=np.stack([ls.frame(k) for k in range(ls.n_frames)]), times=ls.times,
                  origin=ls.grid.lower, spacing=ls.grid.spacing)
    if ls.exact_dt is not None:
        arrays["dt"] = np.asarray(ls.exact_dt)
    if ls.exact_grad is not None:
        arrays["grad"] = np.asarray(ls.exact_grad)
    if getattr(ls, "exact_motion", None) is not None:
        arrays["motion_affine"] = check_motion(ls.exact_motion, ls)
    if getattr(ls, "exact_points", None) is not None:
        arrays["motion_points"], arrays["motion_positions"] = check_points(*ls.exact_points, ls)
    if getattr(ls, "image_convention", False):
        arrays["image_convention"] = np.array(1, dtype=np.uint8)
    with atomic_write(path, ".npz") as tmp:
        # uncompressed: zlib gains 7% on smooth float fields (75^3, 51 frames: 172 -> 160 MB)
        # and costs every run 1.2 s of decompression, a sixth of a whole track at 75^3
        np.savez(tmp, **arrays)


def save_trajectories(path, result) -> None:
    """Write positions, alive, times[, faces, uv, face_uv, texture][, exact_positions] (atomically).

    ``uv`` (U, 2) and ``face_uv`` (F, 3) are the seed mesh's texture
    coordinates and their per-corner indices, ``texture`` (a string) the
    path of its image: what a textured picture or page of the result needs.
    """
    arrays = dict(positions=result.positions, alive=result.alive, times=result.times)
    if result.faces is not None:
        arrays["faces"] = np.asarray(result.faces)
        if getattr(result, "uv", None) is not None and result.face_uv is not None:
            arrays["uv"] = np.asarray(result.uv, dtype=float)
            arrays["face_uv"] = np.asarray(result.face_uv)
        if getattr(result, "texture", None):
            arrays["texture"] = np.array(str(result.texture))
    if getattr(result, "exact_positions", None) is not None:
        arrays["exact_positions"] = np.asarray(result.exact_positions, dtype=float)
    with atomic_write(path, ".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def load_trajectories(path):
    """Read a trajectories ``.npz`` back as a TrackResult."""

    with open_npz(path) as npz:
        pos = get_array(npz, path, "positions", ndim=3)
        alive = get_array(npz, path, "alive", ndim=2).astype(bool)
        times = get_array(npz, path, "times", ndim=1)
        faces = get_array(npz, path, "faces", ndim=2, required=False)
        uv = get_array(npz, path, "uv", ndim=2, required=False)
        face_uv = get_array(npz, path, "face_uv", ndim=2, required=False)
        texture = str(npz["texture"]) if "texture" in npz.files else None
        exact = get_array(npz, path, "exact_positions", ndim=3, required=False)
    if exact is not None and exact.shape != pos.shape:
        raise InputError(f"{path}: array 'exact_positions' has shape {exact.shape}, but "
                         f"'positions' has {pos.shape}")
    if faces is not None and (faces.min(initial=0) < 0 or faces.max(initial=0) >= pos.shape[1]):
        raise InputError(f"{path}: array 'faces' refers to points beyond the {pos.shape[1]} "
                         "tracked")
    if face_uv is not None and (uv is None or faces is None or face_uv.shape != faces.shape
                                or face_uv.min(initial=0) < 0
                                or face_uv.max(initial=0) >= len(uv)):
        raise InputError(f"{path}: arrays 'uv' and 'face_uv' do not match 'faces'")
    return TrackResult(pos, alive, times, faces=faces, uv=uv, face_uv=face_uv, texture=texture,
                       exact_positions=None if exact is None else exact.astype(float))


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


formats.register(formats.FileFormat(
    "npz", (".npz",), "numpy .npz archive: the whole sequence in memory",
    load_sequence=load_sequence, save_sequence=save_sequence,
    load_trajectories=load_trajectories, save_trajectories=save_trajectories))
