"""Offscreen 3D pictures of tracked particles with pyvista (``pip install isotrack[render]``).

The zero level set of a frame is VTK's contour of the frame's grid values
(an ``ImageData``), and the particles are spheres coloured by their initial
x coordinate, as the paper's Fig. 7 (right) and Fig. 12: the left panel shows
the first frame, the right panel the chosen frame with a few trajectories.

VTK renders without a display through EGL or OSMesa where the system has one
(Mesa's llvmpipe does). Whether it can is probed once per process in a child
process (:func:`can_render`), because a VTK that finds no OpenGL at all may
abort the process that asks; :mod:`isotrack.viz.plot` falls back to matplotlib 3D
when it cannot. Nothing here is imported by the core.
"""

from __future__ import annotations

import numpy as np

__all__ = ["can_render", "why_not", "surface", "surface_triangles", "Renderer", "CMAP",
           "textured_image", "split_corners", "vertex_normals", "lifted_paths"]

#: Colour map of "initial x" (shared with the matplotlib pictures).
CMAP = "turbo"

_PROBE = """
import pyvista as pv
import vtk
vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_ERROR)
p = pv.Plotter(off_screen=True, window_size=(32, 32))
p.add_mesh(pv.Sphere(), color="red")
img = p.screenshot(return_img=True)
p.close()
assert img.shape == (32, 32, 3) and img.std() > 0, "blank image"
print(type(p.ren_win).__name__ if p.ren_win is not None else "closed")
"""

_state: dict = {}


def can_render(*, timeout: float = 120.0) -> bool:
    """Whether pyvista is installed and VTK can render offscreen here (probed once, cached)."""
    if "ok" not in _state:
        import importlib.util

        if importlib.util.find_spec("pyvista") is None:
            _state.update(ok=False, why="pyvista is not installed (pip install 'isotrack[render]')")
        else:
            import subprocess
            import sys

            try:
                r = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                                   timeout=timeout)
                ok = r.returncode == 0
                tail = (r.stderr.strip().splitlines() or ["no message"])[-1]
                why = "" if ok else f"VTK cannot render offscreen here ({tail})"
            except subprocess.TimeoutExpired:
                ok, why = False, f"VTK's offscreen render test took over {timeout:.0f} s"
            _state.update(ok=ok, why=why)
    return _state["ok"]


def why_not() -> str:
    """Why :func:`can_render` is False ('' when it is True)."""
    can_render()
    return _state["why"]


def _pv():
    import pyvista as pv
    import vtk

    pv.OFF_SCREEN = True
    # VTK tries X before EGL and warns that there is no display: keep that out of the output
    vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_ERROR)
    return pv


def surface(levelset, grid, t: float):
    """The zero level set of ``levelset`` at ``t`` as a triangulated ``pyvista.PolyData``.

    Parameters
    ----------
    levelset : LevelSet
        3D; its values are taken at the vertices of ``grid``.
    grid : Grid
    t : float

    Returns
    -------
    pyvista.PolyData
        VTK's contour F = 0 of the grid values (no points where F does not change sign).
    """
    pv = _pv()
    values = np.asarray(levelset.grid_values(grid, t), dtype=float)
    img = pv.ImageData(dimensions=grid.shape, spacing=grid.spacing, origin=grid.lower)
    img.point_data["F"] = values.ravel(order="F")  # VTK: x varies fastest
    return img.contour([0.0], scalars="F")


def surface_triangles(levelset, grid, t: float):
    """Vertices ``(n, 3)`` and triangles ``(m, 3)`` of :func:`surface` (VTK, no display)."""
    surf = surface(levelset, grid, t).triangulate()
    faces = surf.faces.reshape(-1, 4)[:, 1:] if surf.n_cells else np.zeros((0, 3), int)
    return np.asarray(surf.points, dtype=float), np.asarray(faces, dtype=np.int64)


class Renderer:
    """Two linked views: the first frame and frame ``k``, rendered offscreen to images.

    Parameters
    ----------
    result : TrackResult
        3D trajectories.
    levelset : LevelSet
    grid : Grid
    max_paths : int
        Trajectories drawn as lines in the right panel.
    window_size : (int, int)
        Width and height of the image in pixels.
    """

    def __init__(self, result, levelset, grid, *, max_paths: int = 30,
                 window_size=(1200, 600)):
        pv = _pv()
        self.result, self.levelset, self.grid = result, levelset, grid
        pos = result.positions
        self.x0 = pos[0, :, 0]
        self.clim = (float(self.x0.min()), float(self.x0.max()) + 1e-12)
        P = pos.shape[1]
        self.paths = np.linspace(0, P - 1, min(P, max_paths)).astype(int) if max_paths else []
        self.radius = 0.006 * grid.diameter
        self.p = pv.Plotter(shape=(1, 2), off_screen=True, window_size=tuple(window_size),
                            border=False)
        self.p.set_background("white")
        self._panel(0, 0, paths=False)
        self._lo, self._hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)

    def _panel(self, col, k, *, paths):
        pv = _pv()
        p, res = self.p, self.result
        p.subplot(0, col)
        t = float(res.times[k])
        surf = surface(self.levelset, self.grid, t)
        if surf.n_points:
            p.add_mesh(surf, color=(0.85, 0.85, 0.85), smooth_shading=True, name="surface")
        else:
            p.remove_actor("surface")
        alive = res.alive[k]
        pts = res.positions[k]
        for tag, mask in (("alive", alive), ("lost", ~alive)):
            if mask.any():
                cloud = pv.PolyData(pts[mask])
                if tag == "alive":
                    kw = dict(scalars=self.x0[mask], cmap=CMAP, clim=self.clim,
                              show_scalar_bar=col == 1,
                              scalar_bar_args=dict(title="initial x", color="black",
                                                   n_labels=3, fmt="%.2f"))
                else:
                    kw = dict(color=(0.4, 0.4, 0.4), show_scalar_bar=False)
                p.add_mesh(cloud, point_size=9, render_points_as_spheres=True, name=tag, **kw)
            else:
                p.remove_actor(tag)
        if paths and len(self.paths) and k > 0:
            segs = res.positions[: k + 1, self.paths]  # (k+1, n, 3)
            n = segs.shape[1]
            pts_l = np.swapaxes(segs, 0, 1).reshape(-1, 3)
            cells = np.hstack([np.full((n, 1), k + 1), np.arange(n * (k + 1)).reshape(n, k + 1)])
            lines = pv.PolyData(pts_l, lines=cells.ravel())
            p.add_mesh(lines, color="tab:red", line_width=2, name="paths")
        else:
            p.remove_actor("paths")
        lost = int((~alive).sum())
        label = f"t = {t:.3g} (frame {k})" + (f", {lost} lost (grey)" if lost else "")
        p.add_text(label, position="upper_edge", font_size=12,
                   color="black", name="label")

    def image(self, k: int) -> np.ndarray:
        """The picture of frame ``k``: ``(H, W, 3)`` uint8."""
        self._panel(1, int(k), paths=True)
        if not getattr(self, "_linked", False):
            self.p.link_views()
            self.p.subplot(0, 0)
            self.p.view_isometric()
            self.p.reset_camera(bounds=(self._lo[0], self._hi[0], self._lo[1], self._hi[1],
                                        self._lo[2], self._hi[2]))
            self._linked = True
        return np.asarray(self.p.screenshot(return_img=True))

    def close(self) -> None:
        self.p.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# ------------------------------------------------------------ textured mesh (Fig. 8)
def split_corners(faces, face_uv):
    """Corners with one (point, uv) pair each: ``(source (N,), uv_index (N,), faces (F, 3))``.

    A renderer keeps one texture coordinate per vertex, so a tracked point
    with several (at a UV seam) becomes several output vertices.
    """
    corners = np.stack([np.asarray(faces).ravel(), np.asarray(face_uv).ravel()], axis=1)
    uniq, inv = np.unique(corners, axis=0, return_inverse=True)
    return uniq[:, 0], uniq[:, 1], inv.reshape(-1, 3)


def vertex_normals(points, faces) -> np.ndarray:
    """Unit area-weighted vertex normals ``(P, 3)`` of triangles ``faces`` on ``points`` (P, 3)."""
    p = np.asarray(points, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])  # (F, 3), twice the area
    out = np.zeros_like(p)
    for j in range(3):
        np.add.at(out, f[:, j], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def lifted_paths(result, paths, k: int, lift: float) -> np.ndarray:
    """``(n, k + 1, 3)``: the paths of points ``paths`` up to frame ``k``, off the surface.

    Each position is moved by ``lift`` along the mesh's vertex normal at its
    frame, so a trail on the visible side is drawn over the surface it lies
    on rather than half inside it.
    """
    pos, faces = result.positions, result.faces
    out = np.empty((len(paths), k + 1, 3))
    for j in range(k + 1):  # one normal field per frame
        out[:, j] = pos[j, paths] + lift * vertex_normals(pos[j], faces)[paths]
    return out


def textured_image(result, texture, frames, *, max_paths: int = 40, window_size=(1200, 600),
                   up="y", trail_colour=(0.9, 0.1, 0.45)) -> np.ndarray:
    """The tracked mesh with its texture at ``frames`` (one panel each), trails on the last.

    Parameters
    ----------
    result : TrackResult
        With ``faces`` (F, 3), ``uv`` (U, 2) and ``face_uv`` (F, 3).
    texture : str or Path
        The image mapped through the UVs.
    frames : sequence of int
        One panel per frame, side by side, with linked cameras.
    max_paths : int
        Trails drawn on the last panel (evenly chosen vertices), lifted off
        the surface by 1% of the box diagonal and drawn as tubes.
    window_size : (int, int)
    up : {"x", "y", "z"}
        The axis shown upwards (OBJ files are Y-up).
    trail_colour : RGB

    Returns
    -------
    (H, W, 3) uint8
    """
    pv = _pv()
    pos, alive = result.positions, result.alive
    src, uvi, split = split_corners(result.faces, result.face_uv)
    cells = np.hstack([np.full((len(split), 1), 3), split]).ravel()
    tex = pv.read_texture(str(texture))
    lo, hi = pos.reshape(-1, 3).min(axis=0), pos.reshape(-1, 3).max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    P = pos.shape[1]
    paths = np.linspace(0, P - 1, min(P, max_paths)).astype(int) if max_paths else []
    p = pv.Plotter(shape=(1, len(frames)), off_screen=True, window_size=tuple(window_size),
                   border=False)
    try:
        p.set_background("white")
        for col, k in enumerate(frames):
            p.subplot(0, col)
            surf = pv.PolyData(pos[k][src], faces=cells)
            surf.active_texture_coordinates = np.asarray(result.uv, dtype=float)[uvi]
            p.add_mesh(surf, texture=tex, smooth_shading=True, ambient=0.25, diffuse=0.8)
            lost = ~alive[k]
            if lost.any():
                p.add_mesh(pv.PolyData(pos[k][lost]), color=(0.35, 0.35, 0.35), point_size=8,
                           render_points_as_spheres=True)
            if col == len(frames) - 1 and len(paths) and k > 0:
                segs = lifted_paths(result, paths, k, 0.01 * diag)
                n = len(paths)
                lines = np.hstack([np.full((n, 1), k + 1),
                                   np.arange(n * (k + 1)).reshape(n, k + 1)]).ravel()
                p.add_mesh(pv.PolyData(segs.reshape(-1, 3), lines=lines), color=trail_colour,
                           line_width=3, render_lines_as_tubes=True)
                p.add_mesh(pv.PolyData(segs[:, -1]), color=trail_colour, point_size=9,
                           render_points_as_spheres=True)
        p.link_views()
        p.subplot(0, 0)
        centre = (lo + hi) / 2
        view = {"x": ((1, 0, 0), (0.9, 1.1, -1.5)), "y": ((0, 1, 0), (1.6, 0.6, -0.8)),
                "z": ((0, 0, 1), (1.1, -1.5, 0.9))}[up]
        p.camera_position = [tuple(centre + np.asarray(view[1]) * diag), tuple(centre), view[0]]
        p.reset_camera(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]))
        return np.asarray(p.screenshot(return_img=True))
    finally:
        p.close()
