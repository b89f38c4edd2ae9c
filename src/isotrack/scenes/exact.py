"""The exact motion of a scene as per-frame affine maps, stored with its sequence.

A scene whose ``truth`` is affine at every frame (the rigid and linear
scenes, the mesh motions ``rotate``, ``translate``, ``shear``, ``dilate`` and
``squash``) is written down as ``(T, d, d + 1)`` maps ``[M_k | c_k]`` with
``truth(X, t_k) = X @ M_k.T + c_k`` for every point ``X`` of the first
surface: any seeds, not only the ones tracked when the sequence was made.
Motions that are not affine are not maps: for the mesh motion ``bend``,
``make-scene`` stores the exact positions of the mesh's own vertices
instead (the seeds ``track --seeds MESH`` uses: ``SampledLevelSet.exact_points``);
the articulated ``bar`` and scenes whose truth is known at a few times only
store nothing.
"""

from __future__ import annotations

import numpy as np

__all__ = ["affine_motion", "apply_affine"]


def affine_motion(scene, *, probes: int = 64, rtol: float = 1e-9):
    """The scene's exact motion as affine maps ``(T, d, d + 1)``, or None where it is not affine.

    Parameters
    ----------
    scene : Scene
        A scene with ``truth``.
    probes : int
        Points of the first surface (``scene.seeds``) the maps are fitted to
        and checked on.
    rtol : float
        Largest misfit, relative to the scene's size, for the motion to count as affine.

    Returns
    -------
    motion : (T, d, d + 1) float array or None

    Examples
    --------
    >>> from isotrack import scenes
    >>> sc = scenes.get("ellipse-rotate", grid=20, frames=3)
    >>> m = affine_motion(sc)
    >>> m.shape, bool(np.allclose(m[0], np.eye(2, 3)))
    ((3, 2, 3), True)
    """
    X = np.asarray(scene.seeds(probes), dtype=float)
    d = scene.dim
    if len(X) < d + 1:
        return None
    Xh = np.hstack([X, np.ones((len(X), 1))])
    if np.linalg.matrix_rank(Xh) < d + 1:  # the probes do not span the space
        return None
    tol = rtol * max(float(scene.size), 1e-300)
    maps = np.empty((len(scene.times), d, d + 1))
    for k, t in enumerate(scene.times):  # one least-squares fit per frame
        Y = scene.truth(X, t)
        if Y is None:
            return None
        sol, *_ = np.linalg.lstsq(Xh, np.asarray(Y, dtype=float), rcond=None)
        if np.abs(Xh @ sol - Y).max() > tol:
            return None
        maps[k] = sol.T
    return maps


def apply_affine(motion, x0) -> np.ndarray:
    """Positions ``(T, P, d)`` of points ``x0`` (P, d) under affine maps ``motion`` (T, d, d+1).

    Examples
    --------
    >>> m = np.array([[[1.0, 0.0, 0.5], [0.0, 1.0, 0.0]]])
    >>> apply_affine(m, np.array([[1.0, 2.0]])).tolist()
    [[[1.5, 2.0]]]
    """
    motion = np.asarray(motion, dtype=float)
    d = motion.shape[1]
    return np.einsum("tij,pj->tpi", motion[:, :, :d], np.asarray(x0, float)) + \
        motion[:, None, :, d]
