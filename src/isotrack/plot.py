"""Figures with matplotlib (imported lazily; the core never imports this module)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_tracks"]


def plot_tracks(result, path, *, levelset=None, grid=None, field=None, truth=None,
                max_paths=200, title=None):
    """Draw tracked paths to ``path`` (PNG).

    2D: the zero level sets of the first and last frame (if ``levelset`` and
    ``grid`` are given), the field arrows of ``field`` and the paths; 3D:
    the paths in a 3D axes, coloured by the particles' initial x. ``truth``
    (T, P, d), if given, is drawn dashed.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = result.positions
    T, P, d = pos.shape
    sel = np.linspace(0, P - 1, min(P, max_paths)).astype(int)
    colours = plt.cm.viridis((pos[0, sel, 0] - pos[0, :, 0].min())
                             / max(np.ptp(pos[0, :, 0]), 1e-300))
    if d == 2:
        fig, ax = plt.subplots(figsize=(6, 6))
        if levelset is not None and grid is not None:
            X, Y = grid.meshgrid()
            for k, c in ((0, "tab:blue"), (T - 1, "tab:purple")):
                ax.contour(X, Y, levelset.grid_values(grid, result.times[k]), [0.0], colors=c)
        if field is not None:
            pts = field.points[:: max(1, len(field.points) // 400)]
            v = field(pts)
            ax.quiver(pts[:, 0], pts[:, 1], v[:, 0], v[:, 1], color="0.6", width=0.002)
        for i, c in zip(sel, colours):
            ax.plot(pos[:, i, 0], pos[:, i, 1], color=c, lw=1)
            if truth is not None:
                ax.plot(truth[:, i, 0], truth[:, i, 1], "k--", lw=0.5)
        ax.plot(pos[-1, sel, 0], pos[-1, sel, 1], "r.", ms=3)
        ax.set_aspect("equal")
    else:
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
        for i, c in zip(sel, colours):
            ax.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], color=c, lw=0.8)
            if truth is not None:
                ax.plot(truth[:, i, 0], truth[:, i, 1], truth[:, i, 2], "k--", lw=0.4)
        ax.scatter(*pos[0, sel].T, c=colours, s=6)
        ax.scatter(*pos[-1, sel].T, c=colours, s=6, marker="^")
        ax.set_box_aspect(np.ptp(pos.reshape(-1, 3), axis=0) + 1e-9)
    ax.set_title(title or f"{P} particles, {T} frames")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
