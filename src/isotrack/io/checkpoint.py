"""The checkpoint behind ``isotrack track --resume``: the frames of a run as it goes.

``OUT.partial.npz`` holds ``positions`` (k, P, d), ``alive`` (k, P), ``times``
(k,), the ``seeds`` (P, d), the run's ``settings`` (JSON) and the integrator's
``offsets`` (k, P, d) from the positions (``TrackResult.offsets``); it is rewritten
atomically and durably as the run goes (at most once every
:attr:`RunCheckpoint.EVERY_S` seconds, and on :meth:`RunCheckpoint.flush`)
and removed when the run ends.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.tracker import TrackResult
from ._common import atomic_write, get_array, open_npz

__all__ = ["RunCheckpoint"]


class RunCheckpoint:
    """The frames of a run as it goes: ``OUT.partial.npz``, rewritten atomically as it goes.

    ``write`` is the tracker's ``on_frame``: it rewrites the file at most once
    every :attr:`EVERY_S` seconds (each rewrite is two fsyncs, 9 ms a frame at
    75^3 when done every frame), and ``flush`` writes what is pending (the
    command line calls it on Ctrl-C); a killed process loses at most that
    much work. With ``resume`` an existing checkpoint of the same seeds and
    settings becomes ``partial`` (the run goes on from its last frame and
    ends exactly as an uninterrupted run).
    """

    EVERY_S = 1.0

    def __init__(self, out, seeds, times, settings, *, resume):
        out = Path(out)
        if out.suffix != ".npz":
            raise InputError(f"{out}: trajectories are written as an .npz file")
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"{out}: directory {parent} does not exist")
        self.path = out.with_name(out.stem + ".partial.npz")
        self.seeds = np.asarray(seeds, dtype=float)
        self.times = np.asarray(times, dtype=float)
        self.settings = json.dumps(settings, sort_keys=True)
        self.partial = self._load() if resume else None
        self._pending, self._last = None, time.perf_counter()

    def _load(self):
        if not self.path.is_file():
            raise InputError(f"{self.path}: no interrupted run to resume (run without --resume)")
        with open_npz(self.path) as npz:
            pos = get_array(npz, self.path, "positions", ndim=3)
            alive = get_array(npz, self.path, "alive", ndim=2)
            times = get_array(npz, self.path, "times", ndim=1)
            seeds = get_array(npz, self.path, "seeds", ndim=2)
            settings = str(npz["settings"]) if "settings" in npz.files else ""
            offsets = (get_array(npz, self.path, "offsets", ndim=3)
                       if "offsets" in npz.files else None)
        if seeds.shape != self.seeds.shape or not np.array_equal(seeds, self.seeds):
            raise InputError(f"{self.path}: the interrupted run tracked other seeds; run "
                             "without --resume to start again")
        if settings != self.settings:
            raise InputError(f"{self.path}: the interrupted run used other settings "
                             f"({settings}, now {self.settings}); run without --resume")
        if len(times) != len(pos) or alive.shape != pos.shape[:2]:
            raise InputError(f"{self.path}: arrays 'positions', 'alive' and 'times' disagree "
                             "in shape")
        if offsets is not None and offsets.shape != pos.shape:
            raise InputError(f"{self.path}: array 'offsets' has shape {offsets.shape}, "
                             f"not that of 'positions' {pos.shape}")
        return TrackResult(pos.astype(float), alive.astype(bool), times.astype(float),
                           offsets=None if offsets is None else offsets.astype(float))

    def write(self, k, positions, alive, offsets=None):
        self._pending = (k, positions, alive, offsets)
        if time.perf_counter() - self._last >= self.EVERY_S:
            self.flush()

    def flush(self):
        """Write the latest frames given to :meth:`write`, if not written yet."""
        if self._pending is None:
            return
        self._write(*self._pending)
        self._pending, self._last = None, time.perf_counter()

    def _write(self, k, positions, alive, offsets=None):
        extra = {} if offsets is None else {"offsets": offsets}
        with atomic_write(self.path, ".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, positions=positions, alive=alive, times=self.times[: k + 1],
                         seeds=self.seeds, settings=np.array(self.settings), **extra)
                fh.flush()
                os.fsync(fh.fileno())  # durable before the rename makes it current
        try:
            fd = os.open(self.path.parent if str(self.path.parent) else ".", os.O_RDONLY)
            try:
                os.fsync(fd)  # and the rename itself
            finally:
                os.close(fd)
        except OSError:  # directories cannot be opened or synced on some systems
            pass

    def discard(self):
        self.path.unlink(missing_ok=True)
