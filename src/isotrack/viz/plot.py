"""Pictures and animations of tracked particles (imported lazily; the core never imports this).

- 2D (matplotlib): the zero level sets of the first, chosen and last frames,
  the arrows of the frame's AKVF, the paths so far and the particles
  coloured by their initial x coordinate (lost particles as grey crosses).
- A tracked mesh with texture coordinates and an image (the trajectories'
  ``uv``, ``face_uv`` and ``texture``, or ``texture=``): the mesh with its
  texture at t = 0 and at the chosen frame, as the paper's Fig. 8, with the
  paths of a few vertices lifted off the surface and a legend
  (:func:`plot_textured`; pyvista, else matplotlib 3D with one texture
  colour per triangle).
- 3D (pyvista offscreen, :mod:`isotrack.viz.render3d`): the zero level set
  surface of the first and of the chosen frame with the particles on it,
  coloured by their initial x, as the paper's Fig. 7 (right) and Fig. 12.
  Where pyvista is missing or VTK cannot render offscreen, matplotlib 3D
  draws the same two panels, and the title says so.

:func:`plot_result` writes one picture (PNG), :func:`animate` a GIF (Pillow)
or MP4 (ffmpeg) of all frames; both write atomically and check their inputs
first (:func:`check_inputs`), raising :class:`~isotrack.core.errors.InputError`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..io import atomic_write
from . import render3d
from .render3d import lifted_paths, vertex_normals

__all__ = ["plot_tracks", "plot_result", "plot_textured", "animate", "check_inputs",
           "check_output", "ffmpeg_available", "texture_of", "CMAP"]

#: Colour map of "initial x".
CMAP = "turbo"
BACKENDS = ("auto", "pyvista", "matplotlib")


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


# ------------------------------------------------------------------ checks
def check_inputs(result, levelset, *, frame=None, grid=None, names=("trajectories", "sequence")):
    """Check that ``result`` and ``levelset`` belong together; return the frame index.

    Parameters
    ----------
    result : TrackResult
        Positions ``(T, P, d)``.
    levelset : LevelSet
    frame : int, optional
        Frame to draw: 0 to T - 1, or negative from the end; None for the last.
    grid : Grid, optional
        Where the level set is drawn (default ``levelset.grid``).
    names : (str, str)
        How errors name the trajectories and the sequence (e.g. their files).

    Returns
    -------
    k : int
        The frame, in 0 to T - 1.

    Raises
    ------
    InputError
        Different dimensions, a frame out of range, trajectory times outside
        the sequence's times, no grid to draw on.
    """
    traj, seq = names
    T, P, d = result.positions.shape
    if d != levelset.dim:
        raise InputError(f"{traj}: the trajectories are {d}D but the sequence {seq} is "
                         f"{levelset.dim}D")
    if T == 0 or P == 0:
        raise InputError(f"{traj}: the trajectories hold no particles or no frames "
                         f"(positions of shape {result.positions.shape})")
    if len(result.times) != T or result.alive.shape != (T, P):
        raise InputError(f"{traj}: 'times' {np.shape(result.times)} and 'alive' "
                         f"{result.alive.shape} do not match 'positions' {(T, P, d)}")
    if grid is None and getattr(levelset, "grid", None) is None:
        raise InputError(f"{seq}: an analytic level set needs a grid to be drawn on")
    ts = getattr(levelset, "times", None)
    if ts is not None and len(ts):
        tol = 1e-9 * max(1.0, float(np.ptp(ts)))
        lo, hi = float(np.min(result.times)), float(np.max(result.times))
        if lo < ts[0] - tol or hi > ts[-1] + tol:
            raise InputError(f"{traj}: the trajectories' times [{lo:g}, {hi:g}] lie outside "
                             f"the times of the sequence {seq} [{ts[0]:g}, {ts[-1]:g}]")
    k = T - 1 if frame is None else int(frame)
    if not -T <= k < T:
        raise InputError(f"{traj}: frame {k} is out of range: the trajectories have {T} "
                         f"frame(s), 0 to {T - 1} (or -1 for the last)")
    return k % T


def ffmpeg_available() -> bool:
    """Whether matplotlib finds ffmpeg (``rcParams['animation.ffmpeg_path']``, on PATH)."""
    import matplotlib.animation as manimation

    return manimation.writers.is_available("ffmpeg")


def check_output(path, kind: str = "picture"):
    """Check an output path before any work: suffix, directory, (MP4) ffmpeg.

    ``kind`` is ``"picture"`` (.png) or ``"animation"`` (.gif or .mp4).
    """

    path = Path(path)
    suffixes = (".png",) if kind == "picture" else (".gif", ".mp4")
    if path.suffix.lower() not in suffixes:
        raise InputError(f"{path}: the {kind} must be a {' or '.join(suffixes)} file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: directory {parent} does not exist")
    if path.suffix.lower() == ".mp4" and not ffmpeg_available():
        raise InputError(f"{path}: writing MP4 needs ffmpeg, which was not found on PATH; "
                         "install ffmpeg or write a .gif")
    return path


# ----------------------------------------------------------------- drawing
def _figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _norm(result):
    from matplotlib.colors import Normalize

    x0 = result.positions[0, :, 0]
    return Normalize(float(x0.min()), float(x0.max()) + 1e-12)


def _paths(P, max_paths):
    return np.linspace(0, P - 1, min(P, max_paths)).astype(int) if max_paths else np.zeros(0, int)


def _contour(ax, grid, values, *, image=False, **kw):
    """Zero contour of ``values`` on ``grid``, or nothing where F has no sign change."""
    if values.min() < 0 < values.max():
        X, Y = grid.meshgrid()
        if image:  # rows down the picture, columns across
            ax.contour(Y, X, values, [0.0], **kw)
        else:
            ax.contour(X, Y, values, [0.0], **kw)


def _draw_2d(ax, result, ls, grid, k, *, field, max_paths, norm, other_sets=True, image=False):
    """The picture of 2D frame ``k`` in ``ax``.

    ``image``: image convention, as imshow and napari draw a picture: the
    first coordinate (row) runs down, the second (column) across.
    """
    pos, alive, times = result.positions, result.alive, result.times
    if image:  # (row, column) -> (across, down) = (column, row), y axis inverted below
        pos = pos[..., ::-1]
    T = len(times)
    if other_sets and k != 0:
        _contour(ax, grid, ls.grid_values(grid, times[0]), image=image, colors="tab:blue",
                 linewidths=0.8, alpha=0.6)
    if other_sets and T > 1 and k != T - 1:
        _contour(ax, grid, ls.grid_values(grid, times[-1]), image=image, colors="tab:purple",
                 linewidths=0.8, linestyles="dashed", alpha=0.6)
    _contour(ax, grid, ls.grid_values(grid, times[k]), image=image, colors="black",
             linewidths=1.5)
    if field is not None and len(field.points):
        pts = field.points[:: max(1, len(field.points) // 400)]
        v = field(pts)
        if image:
            pts, v = pts[:, ::-1], v[:, ::-1]
        # angles="xy": arrows in data coordinates, right on an inverted axis too
        ax.quiver(pts[:, 0], pts[:, 1], v[:, 0], v[:, 1], color="0.55", width=0.0025,
                  angles="xy")
    x0 = result.positions[0, :, 0]
    cmap = _cmap()
    if k > 0:
        from matplotlib.collections import LineCollection

        sel = _paths(pos.shape[1], max_paths)
        segs = np.swapaxes(pos[: k + 1, sel], 0, 1)  # (n, k+1, 2)
        ax.add_collection(LineCollection(segs, colors=cmap(norm(x0[sel])), linewidths=0.8,
                                         alpha=0.8))
    a = alive[k]
    ax.scatter(pos[k, a, 0], pos[k, a, 1], c=x0[a], cmap=cmap, norm=norm, s=12,
               edgecolors="black", linewidths=0.3, zorder=3)
    if (~a).any():
        ax.scatter(pos[k, ~a, 0], pos[k, ~a, 1], c="0.5", marker="x", s=14, zorder=3,
                   label=f"lost ({int((~a).sum())})")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    if image:
        ax.set_xlim(grid.lower[1], grid.upper[1])
        ax.set_ylim(grid.upper[0], grid.lower[0])  # rows down
        ax.set_xlabel("column")
        ax.set_ylabel("row")
    else:
        ax.set_xlim(grid.lower[0], grid.upper[0])
        ax.set_ylim(grid.lower[1], grid.upper[1])
        ax.set_xlabel("x")
        ax.set_ylabel("y")


def _cmap():
    import matplotlib

    return matplotlib.colormaps[CMAP]


def _surface_mpl(ax, ls, grid, t):
    """Grey surface in a matplotlib 3D axes: VTK's contour where pyvista is installed."""
    try:
        from .render3d import surface_triangles

        verts, faces = surface_triangles(ls, grid, t)
    except ImportError:
        verts, faces = None, None
    if faces is not None and len(faces):
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        ax.add_collection3d(Poly3DCollection(verts[faces], facecolor=(0.6, 0.6, 0.6, 0.3),
                                             edgecolor="none"))
    elif faces is None:  # no VTK: the grid vertices next to the surface, as faint points
        from ..core.seeding import surface_points

        try:
            pts = surface_points(ls, grid, t, 1500)
        except InputError:
            return
        ax.scatter(*pts.T, c="0.75", s=1, alpha=0.4)


def _draw_3d_mpl(fig, result, ls, grid, k, *, max_paths, norm):
    """The two panels of 3D frame ``k`` (first frame, frame k) as matplotlib 3D axes."""
    pos, alive, times = result.positions, result.alive, result.times
    x0 = pos[0, :, 0]
    cmap = _cmap()
    lo, hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)
    for col, j in enumerate((0, k)):
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        _surface_mpl(ax, ls, grid, times[j])
        a = alive[j]
        ax.scatter(*pos[j, a].T, c=x0[a], cmap=cmap, norm=norm, s=10, depthshade=False)
        if (~a).any():
            ax.scatter(*pos[j, ~a].T, c="0.4", s=8, marker="x")
        if col == 1 and j > 0:
            for i in _paths(pos.shape[1], min(max_paths, 30)):
                ax.plot(*pos[: j + 1, i].T, color="tab:red", lw=0.8)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo + 1e-9)
        lost = int((~a).sum())
        ax.set_title(f"t = {times[j]:.3g} (frame {j})" + (f", {lost} lost" if lost else ""),
                     fontsize=9)
    return ax


def _choose_backend(backend, dim):
    """('pyvista' | 'matplotlib', note for the title)."""
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if dim == 2 or backend == "matplotlib":
        return "matplotlib", ""

    if render3d.can_render():
        return "pyvista", ""
    if backend == "pyvista":
        raise ImportError(render3d.why_not())
    return "matplotlib", f"matplotlib 3D: {render3d.why_not()}"


def _default_title(result, k):
    T, P, _ = result.positions.shape
    return f"{P} particles, frame {k} of 0-{T - 1}"


def plot_result(result, levelset, path, *, grid=None, frame=None, field=None, backend="auto",
                max_paths=200, title=None, names=("trajectories", "sequence"),
                texture=None, image=None) -> str:
    """Write the picture of one frame of ``result`` on ``levelset`` to ``path`` (PNG).

    Parameters
    ----------
    result : TrackResult
        Trajectories ``(T, P, d)``.
    levelset : LevelSet
        The sequence they were tracked on (2D or 3D, as ``result``).
    path : str or Path
        A ``.png`` file, written atomically.
    grid : Grid, optional
        Where the level set is drawn (default ``levelset.grid``).
    frame : int, optional
        The frame drawn (negative from the end); the last if None.
    field : VelocityField, optional
        2D: drawn as arrows (e.g. ``Tracker(ls).field(result.times[frame])``).
    backend : {"auto", "pyvista", "matplotlib"}
        3D only: "auto" uses pyvista where it renders offscreen, else
        matplotlib 3D (saying so in the title); "pyvista" raises ImportError
        where it cannot render.
    max_paths : int
        At most this many paths are drawn (30 in 3D).
    title : str, optional
    names : (str, str)
        How errors name the trajectories and the sequence.
    texture : str or Path, optional
        An image for the tracked mesh's UVs: the picture is then
        :func:`plot_textured`'s. Default: ``result.texture`` where that file
        exists (the image found beside the seed mesh when it was tracked).
    image : bool, optional
        2D: draw in image convention (rows down, columns across, axes named
        row and column, as imshow and napari show a picture). Default: where
        the sequence says it is image data (``levelset.image_convention``,
        set for label sequences by ``make-scene --labels``).

    Returns
    -------
    str
        The backend used: "matplotlib", "pyvista" or "matplotlib 3D: <why not pyvista>".

    Examples
    --------
    >>> from isotrack import scenes, Tracker
    >>> sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    >>> res = Tracker(sc.levelset, sc.grid).track(sc.seeds(20), sc.times)
    >>> plot_result(res, sc.levelset, "frame.png", grid=sc.grid)  # doctest: +SKIP
    'matplotlib'
    """

    k = check_inputs(result, levelset, frame=frame, grid=grid, names=names)
    path = check_output(path, "picture")
    tex = texture_of(result, texture, name=names[0])
    if tex is not None:
        return plot_textured(result, path, texture=tex, frame=k, backend=backend,
                             max_paths=min(max_paths, 40), title=title)
    grid = grid if grid is not None else levelset.grid
    used, note = _choose_backend(backend, result.positions.shape[2])
    title = title or _default_title(result, k)
    if note:
        title = f"{title}\n({note})"
    norm = _norm(result)
    if used == "pyvista":
        from .render3d import Renderer

        with Renderer(result, levelset, grid, max_paths=min(max_paths, 30)) as r:
            fig, _ = _image_figure(r.image(k), title)
    elif result.positions.shape[2] == 2:
        fig = _figure(6.6, 6)
        ax = fig.add_subplot(1, 1, 1)
        _draw_2d(ax, result, levelset, grid, k, field=field, max_paths=max_paths, norm=norm,
                 image=_image(levelset, image))
        ax.set_title(title, fontsize=10)
        _colourbar(fig, [ax], norm, "initial row" if _image(levelset, image) else "initial x")
    else:
        fig = _figure(11, 5.5)
        ax = _draw_3d_mpl(fig, result, levelset, grid, k, max_paths=max_paths, norm=norm)
        fig.suptitle(title, fontsize=10)
        _colourbar(fig, fig.axes, norm)
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100 if used == "pyvista" else 110)
    return note or used


def _image(levelset, image) -> bool:
    return bool(getattr(levelset, "image_convention", False) if image is None else image)


def texture_of(result, texture=None, *, name="trajectories"):
    """The texture image to draw ``result`` with, or None (no mesh, no UVs or no image).

    ``texture`` given: it must exist and the result must be a mesh with UVs
    (InputError otherwise). Not given: ``result.texture`` where that file exists.
    """

    has_uv = (getattr(result, "faces", None) is not None
              and getattr(result, "uv", None) is not None
              and getattr(result, "face_uv", None) is not None)
    if texture is not None:
        texture = Path(texture)
        if not texture.is_file():
            raise InputError(f"{texture}: no such texture file")
        if not has_uv:
            raise InputError(f"{name}: a texture needs tracks of a mesh with texture "
                             "coordinates (seeds from an OBJ with 'vt' lines, or a PLY with s, t)")
        return texture
    stored = getattr(result, "texture", None)
    if has_uv and stored and Path(stored).is_file():
        return Path(stored)
    return None


def _texture_colours(image, uv, face_uv):
    """``(F, 4)`` RGBA: the texture at the centre of each triangle's corner UVs (nearest pixel)."""
    img = np.asarray(image, dtype=float)
    if img.max() > 1.0:
        img = img / 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    h, w = img.shape[:2]
    c = np.asarray(uv, dtype=float)[face_uv].mean(axis=1) % 1.0  # (F, 2), wrapped
    col = np.clip(np.rint(c[:, 0] * (w - 1)), 0, w - 1).astype(int)
    row = np.clip(np.rint((1 - c[:, 1]) * (h - 1)), 0, h - 1).astype(int)
    rgb = img[row, col, :3]
    return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1)


_VIEWS = {"x": (0.0, 0.0), "y": (25.0, -60.0), "z": (25.0, -60.0)}


def _draw_textured_mpl(fig, result, image, frames, *, paths, trail_colour, up="y"):
    """Panels of the textured mesh at ``frames`` in matplotlib 3D (one colour per triangle)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection


    pos, faces = result.positions, np.asarray(result.faces)
    colours = _texture_colours(image, result.uv, result.face_uv)
    perm = {"x": [1, 2, 0], "y": [2, 0, 1], "z": [0, 1, 2]}[up]  # shown axis order: up last
    lo, hi = pos.reshape(-1, 3).min(axis=0)[perm], pos.reshape(-1, 3).max(axis=0)[perm]
    diag = float(np.linalg.norm(hi - lo))
    light = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
    for col, k in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), col + 1, projection="3d")
        ax.computed_zorder = False  # draw order = zorder: trails over the surface
        p = pos[k][:, perm]
        n = vertex_normals(p, faces)[faces].mean(axis=1)
        shade = 0.45 + 0.55 * np.abs(n @ light)[:, None]
        fc = colours.copy()
        fc[:, :3] *= shade
        ax.add_collection3d(Poly3DCollection(p[faces], facecolors=fc, edgecolors="none",
                                             zorder=1))
        lost = ~result.alive[k]
        if lost.any():
            ax.scatter(*p[lost].T, c="0.35", s=10, marker="x", zorder=3)
        if col == len(frames) - 1 and len(paths) and k > 0:
            segs = lifted_paths(result, paths, k, 0.01 * diag)[..., perm]
            for s in segs:  # at most max_paths short lines
                ax.plot(*s.T, color=trail_colour, lw=1.4, zorder=2)
            ax.scatter(*segs[:, -1].T, color=trail_colour, s=8, zorder=2)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo + 1e-9)
        ax.view_init(*_VIEWS[up])
        ax.set_axis_off()
    return fig.axes


def plot_textured(result, path, *, texture, frame=None, backend="auto", max_paths=40,
                  title=None, up="y") -> str:
    """The tracked mesh with its texture at t = 0 and at ``frame``, trails on the second (PNG).

    The paper's Fig. 8: the texture follows the surface because the mesh's
    vertices are the tracked points. The trails are the paths of
    ``max_paths`` evenly chosen vertices up to ``frame``, lifted off the
    surface by 1% of the box diagonal so they show over it, with a legend.

    Parameters
    ----------
    result : TrackResult
        3D, with ``faces`` (F, 3), ``uv`` (U, 2) and ``face_uv`` (F, 3).
    path : str or Path
        A ``.png`` file, written atomically.
    texture : str or Path
        The image (PNG or JPEG) mapped through the UVs.
    frame : int, optional
        The second panel's frame (negative from the end); the last if None.
    backend : {"auto", "pyvista", "matplotlib"}
        "matplotlib" colours each triangle by the texture at its centre.
    max_paths : int
    title : str, optional
    up : {"x", "y", "z"}
        The axis drawn upwards (default y: OBJ files are Y-up).

    Returns
    -------
    str
        The backend used, as :func:`plot_result`.
    """
    import matplotlib.image as mpimg
    from matplotlib.lines import Line2D


    path = check_output(path, "picture")
    T, P, d = result.positions.shape
    if d != 3 or texture_of(result, texture) is None:
        raise InputError("a textured picture needs 3D tracks of a mesh with texture "
                         "coordinates and an image")
    k = (T - 1 if frame is None else int(frame)) % T
    used, note = _choose_backend(backend, 3)
    try:
        image = mpimg.imread(str(texture))
    except Exception as e:  # Pillow's and PNG readers raise many kinds
        raise InputError(f"{texture}: cannot read the texture image ({e})") from None
    paths = np.linspace(0, P - 1, min(P, max_paths)).astype(int) if max_paths else []
    trail = (0.9, 0.1, 0.45)
    title = title or f"the texture follows {P} tracked vertices"
    if note:
        title = f"{title}\n({note})"
    if used == "pyvista":
        from .render3d import textured_image

        img = textured_image(result, texture, (0, k), max_paths=len(paths), up=up,
                             trail_colour=trail)
        fig, _ = _image_figure(img, title)
        fig.text(0.25, 0.04, f"t = {result.times[0]:.3g} (frame 0)", ha="center", fontsize=10)
        fig.text(0.75, 0.04, f"t = {result.times[k]:.3g} (frame {k})", ha="center", fontsize=10)
    else:
        fig = _figure(11, 5.5)
        axes = _draw_textured_mpl(fig, result, image, (0, k), paths=paths, trail_colour=trail,
                                  up=up)
        for ax, j in zip(axes, (0, k)):
            ax.set_title(f"t = {result.times[j]:.3g} (frame {j})", fontsize=10)
        fig.suptitle(title, fontsize=10)
    handles = []
    if len(paths) and k > 0:
        handles.append(Line2D([], [], color=trail, lw=2.5, marker="o", ms=4,
                              label=f"paths of {len(paths)} tracked vertices, frames 0-{k} "
                                    "(dot: now)"))
    lost = int((~result.alive[k]).sum())
    if lost:
        handles.append(Line2D([], [], color="0.35", ls="", marker="x",
                              label=f"{lost} lost vertices (at their last position)"))
    if handles:
        fig.legend(handles=handles, loc="upper right", bbox_to_anchor=(0.99, 0.94), fontsize=9,
                   frameon=True)
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100 if used == "pyvista" else 110)
    return note or used


def _image_figure(img, title):
    """A figure showing the rendered ``img`` (H, W, 3) at 100 dpi under ``title``."""
    h, w = img.shape[:2]
    top = 0.25 * (title.count("\n") + 1)  # inches of title
    fig = _figure(w / 100, h / 100 + top)
    ax = fig.add_axes((0, 0, 1, (h / 100) / (h / 100 + top)))
    ax.set_axis_off()
    im = ax.imshow(img)
    fig.suptitle(title, fontsize=10, y=1 - 0.05 * top / (h / 100 + top))
    return fig, im


def _colourbar(fig, axes, norm, label="initial x"):
    from matplotlib.cm import ScalarMappable

    fig.colorbar(ScalarMappable(norm=norm, cmap=_cmap()), ax=axes, shrink=0.7, label=label)


def animate(result, levelset, path, *, grid=None, backend="auto", fps: float = 10,
            max_paths=100, title=None, names=("trajectories", "sequence"),
            progress=None, image=None) -> str:
    """Write an animation of all frames of ``result`` to ``path`` (GIF or MP4).

    Each frame is drawn as by :func:`plot_result` (without field arrows,
    which would cost a solve per frame). A GIF is written by matplotlib's
    Pillow writer, an MP4 by its ffmpeg writer (InputError, before any
    work, where ffmpeg is missing); the file appears only when complete.

    Parameters
    ----------
    result, levelset, grid, backend, max_paths, title, names, image
        As :func:`plot_result`.
    path : str or Path
        ``.gif`` or ``.mp4``.
    fps : float
        Frames per second.
    progress : callable, optional
        ``progress(k, T)`` after frame k is drawn.

    Returns
    -------
    str
        The backend used, as :func:`plot_result`.
    """
    import matplotlib.animation as manimation


    check_inputs(result, levelset, frame=0, grid=grid, names=names)
    path = check_output(path, "animation")
    if not np.isfinite(fps) or fps <= 0:
        raise InputError(f"fps must be positive, got {fps}")
    grid = grid if grid is not None else levelset.grid
    T, P, d = result.positions.shape
    used, note = _choose_backend(backend, d)
    base = title or f"{P} particles"
    norm = _norm(result)
    renderer = None
    if used == "pyvista":
        from .render3d import Renderer

        renderer = Renderer(result, levelset, grid, max_paths=min(max_paths, 30))
        first = renderer.image(0)
        fig, im = _image_figure(first, base)

        def draw(k):
            im.set_data(first if k == 0 else renderer.image(k))
            if progress is not None:
                progress(k, T)
            return (im,)
    elif d == 2:
        fig = _figure(6.6, 6)
        ax = fig.add_subplot(1, 1, 1)
        _colourbar(fig, [ax], norm, "initial row" if _image(levelset, image) else "initial x")

        def draw(k):
            ax.clear()
            _draw_2d(ax, result, levelset, grid, k, field=None, max_paths=max_paths, norm=norm,
                     other_sets=False, image=_image(levelset, image))
            ax.set_title(f"{base}: t = {result.times[k]:.3g} (frame {k})", fontsize=10)
            if progress is not None:
                progress(k, T)
            return ()
    else:
        fig = _figure(11, 5.5)
        head = f"{base}\n({note})" if note else base

        def draw(k):
            fig.clear()
            _draw_3d_mpl(fig, result, levelset, grid, k, max_paths=max_paths, norm=norm)
            fig.suptitle(head, fontsize=10)
            _colourbar(fig, fig.axes, norm)
            if progress is not None:
                progress(k, T)
            return ()
    writer = (manimation.FFMpegWriter(fps=fps) if path.suffix.lower() == ".mp4"
              else manimation.PillowWriter(fps=fps))
    anim = manimation.FuncAnimation(fig, draw, frames=T, blit=False, repeat=False,
                                    cache_frame_data=False)
    try:
        with atomic_write(path, path.suffix.lower()) as tmp:
            anim.save(str(tmp), writer=writer, dpi=100)
    finally:
        if renderer is not None:
            renderer.close()
    return note or used
