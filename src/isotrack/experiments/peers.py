"""Peers: what a user might pick instead of isotrack, on the same seeds.

Coherent point drift (CPD; Myronenko and Song, "Point set registration:
coherent point drift", IEEE TPAMI 2010) through the ``pycpd`` package
(``pip install isotrack[peers]``): the zero level set of every frame is
extracted as a point cloud (grid vertices next to a sign change, projected
onto F = 0 and thinned by farthest-point sampling, as
:func:`isotrack.core.seeding.surface_points`), the cloud of frame k is registered
onto that of frame k + 1, and the seeds are carried through the composed
per-frame transforms:

- ``"rigid"``: pycpd's rigid registration (rotation, translation and a
  scale), ``x <- s x R + t``;
- ``"deformable"``: pycpd's Gaussian-kernel motion-coherence registration;
  its displacement ``v(z) = sum_m G(z, y_m) w_m`` (CPD paper eq. 20) is
  evaluated at the seeds, ``x <- x + v(x)``.

Each step works in coordinates normalised by the source cloud (zero mean,
unit RMS radius), as the CPD paper does, so that ``alpha`` and ``beta`` are
free of the domain's units. The surface points of two frames do not
correspond, so CPD sees only the shape: any tangential slip of the surface
into itself (here, a rotating ellipse's own shape) has to be inferred from
the shape's asymmetry, which isotrack's AKVF resolves through the level
set's time derivative instead.

:func:`peer_report` runs both variants and isotrack's :class:`~isotrack.Tracker`
on the same seeds of a built-in scene; :data:`BENCH_PEERS` holds callables
in the form of :data:`isotrack.experiments.bench.PEERS`.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from .. import scenes
from ..core.errors import InputError
from ..core.seeding import surface_points
from ..core.tracker import Tracker

__all__ = ["track_cpd", "peer_report", "surface_cloud", "cpd_displacement", "BENCH_PEERS"]

MODES = ("rigid", "deformable")


def _pycpd():
    """Import pycpd (lazily), hiding the SyntaxWarnings of its ``is not 2`` comparisons."""

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)
        try:
            import pycpd
        except ImportError as e:
            raise ImportError(f"the CPD peer needs pycpd: pip install 'isotrack[peers]' ({e})"
                              ) from None
    return pycpd


def surface_cloud(ls, grid, t: float, n: int, *, seed: int = 0) -> np.ndarray:
    """Points ``(m, d)``, m <= n, on F_t = 0: what a point-cloud method is given of frame ``t``.

    Grid vertices next to a sign change, projected onto F = 0 and thinned to
    ``n`` by farthest-point sampling (:func:`isotrack.core.seeding.surface_points`).
    """

    return surface_points(ls, grid, t, n, seed=seed)


def cpd_displacement(z, Y, W, beta: float) -> np.ndarray:
    """CPD's displacement at points ``z`` (n, d): ``sum_m exp(-|z - y_m|^2 / (2 beta^2)) w_m``.

    Parameters
    ----------
    z : (n, d) float
        Where to evaluate (normalised coordinates).
    Y : (m, d) float
        The source cloud of the registration.
    W : (m, d) float
        The registration's kernel weights.
    beta : float
        Kernel width, in the units of ``z`` and ``Y``.

    Returns
    -------
    (n, d) float
        The same as pycpd's ``G @ W`` where ``z`` is ``Y``.
    """
    d2 = (np.einsum("nd,nd->n", z, z)[:, None] + np.einsum("md,md->m", Y, Y)[None, :]
          - 2.0 * z @ Y.T)
    return np.exp(-np.maximum(d2, 0.0) / (2.0 * beta**2)) @ W


def _register(X, Y, seeds, mode, *, alpha, beta, w, max_iterations, tolerance):
    """Register cloud Y (frame k) onto X (frame k + 1); return the seeds carried along."""
    pycpd = _pycpd()
    mu = Y.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((Y - mu) ** 2, axis=1))))
    Xn, Yn, Sn = (X - mu) / scale, (Y - mu) / scale, (seeds - mu) / scale
    opts = dict(X=Xn, Y=Yn, w=w, max_iterations=max_iterations, tolerance=tolerance)
    if mode == "rigid":
        reg = pycpd.RigidRegistration(**opts)
        reg.register()
        s, R, t = reg.get_registration_parameters()
        moved = s * Sn @ R + np.reshape(t, (1, -1))
    else:
        reg = pycpd.DeformableRegistration(alpha=alpha, beta=beta, **opts)
        reg.register()
        _, W = reg.get_registration_parameters()
        moved = Sn + cpd_displacement(Sn, Yn, W, beta)
    return moved * scale + mu


def track_cpd(ls, grid, seeds, times, *, mode: str = "rigid", n_points: int = 300,
              alpha: float = 2.0, beta: float = 2.0, w: float = 0.0,
              max_iterations: int = 100, tolerance: float = 1e-3):
    """Track ``seeds`` by coherent point drift of the surface clouds, frame to frame.

    Parameters
    ----------
    ls : LevelSet
        The moving surface F_t = 0 (analytic or sampled).
    grid : Grid
        Where the surface clouds are extracted.
    seeds : (P, d) float
        Points on the surface at ``times[0]``.
    times : (T,) float, strictly increasing
    mode : {"rigid", "deformable"}
        pycpd's ``RigidRegistration`` (rotation, translation, scale) or
        ``DeformableRegistration`` (Gaussian motion coherence).
    n_points : int
        Surface points per frame given to CPD.
    alpha, beta : float
        Deformable only: regularisation weight and kernel width (in units of
        the cloud's RMS radius); pycpd's defaults.
    w : float
        Weight of the uniform outlier component, in [0, 1).
    max_iterations : int
    max_iterations, tolerance : int, float
        pycpd's stopping rule (its defaults).

    Returns
    -------
    positions : (T, P, d) float
        The seeds carried through the composed per-frame registrations
        (not projected onto the surface).
    seconds_per_frame : float
        Wall time per frame step (extraction of the next cloud and the
        registration), averaged over the T - 1 steps (0 when T = 1).

    Examples
    --------
    >>> from isotrack import scenes
    >>> sc = scenes.get("ellipse-rotate", grid=60, frames=3)
    >>> x0 = sc.seeds(10)
    >>> pos, s = track_cpd(sc.levelset, sc.grid, x0, sc.times, n_points=100)  # doctest: +SKIP
    >>> pos.shape  # doctest: +SKIP
    (3, 10, 2)
    """
    if mode not in MODES:
        raise InputError(f"CPD mode must be one of {', '.join(MODES)}, got {mode!r}")
    if n_points < 3:
        raise InputError(f"n_points must be at least 3, got {n_points}")
    if not 0.0 <= w < 1.0:
        raise InputError(f"the outlier weight w must be in [0, 1), got {w}")
    seeds = np.asarray(seeds, dtype=float)
    times = np.asarray(times, dtype=float)
    if seeds.ndim != 2 or seeds.shape[1] != grid.dim:
        raise InputError(f"seeds must have shape (P, {grid.dim}), got {seeds.shape}")
    if times.ndim != 1 or len(times) < 1 or np.any(np.diff(times) <= 0):
        raise InputError("times must be a strictly increasing 1D array")
    _pycpd()  # fail before any work if pycpd is missing
    T = len(times)
    pos = np.empty((T,) + seeds.shape)
    pos[0] = seeds
    if T == 1:
        return pos, 0.0
    start = time.perf_counter()
    Y = surface_cloud(ls, grid, times[0], n_points)
    for k in range(T - 1):
        X = surface_cloud(ls, grid, times[k + 1], n_points, seed=k + 1)
        pos[k + 1] = _register(X, Y, pos[k], mode, alpha=alpha, beta=beta, w=w,
                               max_iterations=max_iterations, tolerance=tolerance)
        Y = X
    return pos, (time.perf_counter() - start) / (T - 1)


def _errors(pos, truth, size):
    """Mean and max distance to the truth at the last frame, and mean over frames, / size."""
    e = np.linalg.norm(pos - truth, axis=-1) / size  # (T, P)
    return dict(error=float(e[-1].mean()), max_error=float(e[-1].max()),
                mean_error_over_frames=float(e.mean()))


def peer_report(scene_name: str, grid: int | None = None, frames: int = 11, n_seeds: int = 50, *,
                n_points: int = 300, modes=MODES, sampled: bool = False) -> dict:
    """Accuracy and time of CPD and isotrack on the same seeds of a built-in scene.

    Parameters
    ----------
    scene_name : str
        A built-in scene with a known motion (:func:`isotrack.scenes.get`).
    grid : int, optional
        Vertices per axis (the scene's default if None).
    frames : int
        Frames over t in [0, 1].
    n_seeds : int
        Seeds on the t = 0 surface (``scene.seeds``).
    n_points : int
        Surface points per frame given to CPD.
    modes : sequence of {"rigid", "deformable"}
    sampled : bool
        Give every method the scene sampled on the grid (finite-difference
        derivatives, as from a file) instead of the analytic level set.

    Returns
    -------
    dict
        ``{method: {"error", "max_error", "mean_error_over_frames", "s_per_frame"}}``
        for ``"isotrack"`` and ``"cpd-<mode>"``: distances to ``scene.truth``
        at the last frame (mean, max) and over all frames (mean), relative to
        the scene's diameter ``scene.size``; wall seconds per frame step.
        A method whose package is missing has ``{"skipped": reason}``.
    """

    sc = scenes.get(scene_name, grid=grid, frames=max(int(frames), 2))
    x0 = sc.seeds(int(n_seeds))
    truth = [sc.truth(x0, t) for t in sc.times]
    if any(p is None for p in truth):
        raise InputError(f"scene {scene_name!r} has no exact motion to compare with")
    truth = np.stack(truth)
    T = len(sc.times)
    ls = sc.levelset.sample(sc.grid, sc.times) if sampled else sc.levelset
    out = {}
    t0 = time.perf_counter()
    res = Tracker(ls, sc.grid).track(x0, sc.times)
    out["isotrack"] = dict(_errors(res.positions, truth, sc.size),
                           s_per_frame=(time.perf_counter() - t0) / (T - 1))
    for mode in modes:
        try:
            pos, spf = track_cpd(ls, sc.grid, x0, sc.times, mode=mode, n_points=n_points)
        except ImportError as e:
            out[f"cpd-{mode}"] = {"skipped": str(e)}
            continue
        out[f"cpd-{mode}"] = dict(_errors(pos, truth, sc.size), s_per_frame=spf)
    return out


def _bench_peer(mode):
    """A callable in the form of :data:`isotrack.experiments.bench.PEERS` for CPD ``mode``."""

    def run(case, *, n_seeds: int = 50, n_points: int = 300):
        sc = case["scene"]
        times = np.asarray(case.get("times", sc.times), dtype=float)
        x0 = sc.seeds(n_seeds)
        pos, spf = track_cpd(sc.levelset, sc.grid, x0, times, mode=mode, n_points=n_points)
        rep = {"per_frame_s": spf}
        truth = sc.truth(x0, times[-1])
        if truth is not None:
            e = np.linalg.norm(pos[-1] - truth, axis=1) / sc.size
            rep.update(error=float(e.mean()), max_error=float(e.max()))
        return rep

    run.__name__ = f"cpd_{mode}"
    return run


#: ``{"cpd-rigid": fn, "cpd-deformable": fn}``, each ``fn(case) -> {"per_frame_s", "error",
#: "max_error"}`` as :data:`isotrack.experiments.bench.PEERS` expects (ImportError if
#: pycpd is missing).
BENCH_PEERS = {f"cpd-{m}": _bench_peer(m) for m in MODES}
