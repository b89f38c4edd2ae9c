"""One self-contained page that plays the tracks in a browser (WebGL through three.js).

:func:`write_html` writes a single ``.html`` file that needs nothing else:
the vendored three.js build (``viz/vendor/three.min.js``, MIT, with its
notice) and the data (float32 positions, base64) are inlined, and so is the
texture image. The page shows

- the moving mesh, where the tracks came from a mesh (``result.faces``):
  with its texture where it has UVs and an image, else coloured by the
  vertices' initial x; lost vertices keep their last position;
- or the particles, coloured by initial x (lost ones grey), with the zero
  level set of each frame (2D: its contour lines; 3D: its surface, where
  pyvista is installed) when a sequence is given;
- trails: the paths so far of up to ``max_trails`` points, drawn in front;
- a play/pause button, a time slider, the time and frame, a legend, and
  orbit (drag), zoom (wheel) and pan (right drag) with OrbitControls.

The URL's fragment chooses what is shown at load: ``view.html#frame=K``
opens paused at frame K (negative: from the end); ``#frame=K&trails=0``
hides the trails. Nothing here is imported by the core.
"""

from __future__ import annotations

import base64
import importlib.util
import json
from importlib.resources import files
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..io import atomic_write
from . import render3d
from .plot import CMAP

__all__ = ["write_html", "page_data", "texture_data_uri"]

VENDOR = files("isotrack") / "viz" / "vendor"


def _b64(a, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _turbo(values) -> np.ndarray:
    """``(n,)`` -> ``(n, 3)`` uint8 colours of the 'initial x' colour map."""
    import matplotlib


    v = np.asarray(values, dtype=float)
    lo, hi = float(v.min()), float(v.max())
    rgba = matplotlib.colormaps[CMAP]((v - lo) / max(hi - lo, 1e-300))
    return (rgba[:, :3] * 255 + 0.5).astype(np.uint8)


def texture_data_uri(path) -> str:
    """The image at ``path`` (PNG or JPEG) as a ``data:`` URI; InputError if it is neither."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such texture file")
    head = path.read_bytes()
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        mime = "image/png"
    elif head[:3] == b"\xff\xd8\xff":
        mime = "image/jpeg"
    else:
        raise InputError(f"{path}: a texture must be a PNG or JPEG image")
    return f"data:{mime};base64," + base64.b64encode(head).decode("ascii")


def _level_sets(levelset, grid, times, dim, max_triangles):
    """Per frame: 2D contour segments ``(n, 2, 2)``, 3D surface ``(verts, faces)``; or None."""
    if levelset is None:
        return None
    grid = grid if grid is not None else getattr(levelset, "grid", None)
    if grid is None:
        return None
    out = []
    if dim == 2:
        from contourpy import contour_generator

        X, Y = grid.meshgrid()
        for t in times:  # one contour per frame
            gen = contour_generator(X, Y, levelset.grid_values(grid, float(t)))
            segs = [np.stack([ln[:-1], ln[1:]], axis=1) for ln in gen.lines(0.0) if len(ln) > 1]
            out.append(np.concatenate(segs) if segs else np.zeros((0, 2, 2)))
        return out

    if importlib.util.find_spec("pyvista") is None:  # VTK's contour (no rendering needed)
        return None

    total = 0
    for t in times:  # one surface per frame
        v, f = render3d.surface_triangles(levelset, grid, float(t))
        total += len(f)
        if total > max_triangles:
            return None
        out.append((v, f))
    return out


def page_data(result, *, levelset=None, grid=None, texture=None, max_trails=None,
              max_surface_triangles=1_500_000, up=None) -> dict:
    """The JSON object the page reads (arrays base64-encoded, little-endian).

    Parameters
    ----------
    result : TrackResult
        ``positions`` (T, P, d), ``alive`` (T, P), ``times`` (T,); with
        ``faces`` (F, 3) the page shows the mesh, with ``uv`` (U, 2) and
        ``face_uv`` (F, 3) as well as ``texture`` it is textured.
    levelset, grid : optional
        The sequence the particles were tracked on (drawn for particles only).
    texture : str or Path, optional
        PNG/JPEG image for the mesh's UVs (default ``result.texture``).
    max_trails : int, optional
        Trails drawn, evenly chosen among the points (default 50 on a mesh, 200 particles).
    max_surface_triangles : int
        3D level sets are left out where all frames together have more.
    up : {"x", "y", "z"}, optional
        The axis shown upwards: default "y" for a mesh (the convention of
        OBJ and PLY files), "z" for 3D particles; 2D is seen from above.
    """
    pos = np.asarray(result.positions, dtype=float)
    T, P, d = pos.shape
    if d == 2:
        pos = np.concatenate([pos, np.zeros((T, P, 1))], axis=2)
    alive = np.asarray(result.alive, dtype=bool)
    flat = pos.reshape(-1, 3)
    lo, hi = np.nanmin(flat, axis=0), np.nanmax(flat, axis=0)  # NaN: deleted particles
    x0 = pos[0, :, 0]
    faces = getattr(result, "faces", None)
    if max_trails is None:
        max_trails = 50 if faces is not None else 200
    sel = np.linspace(0, P - 1, min(P, max_trails)).astype(np.int64) if max_trails else []
    data = dict(T=T, P=P, dim=d, times=[float(t) for t in result.times],
                lower=lo.tolist(), upper=hi.tolist(),
                positions=_b64(pos, "<f4"), alive=_b64(alive, "u1"),
                colours=_b64(_turbo(x0), "u1"), x0=[float(x0.min()), float(x0.max())],
                trails=_b64(sel, "<u4"), n_trails=len(sel), mesh=None, level_sets=None,
                lost=int((~alive).any(axis=0).sum()))
    if up is None:
        up = "y" if faces is not None else "z"
    if up not in ("x", "y", "z"):
        raise InputError(f"up must be 'x', 'y' or 'z', got {up!r}")
    data["up"] = up
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64)
        uv, face_uv = getattr(result, "uv", None), getattr(result, "face_uv", None)
        texture = texture if texture is not None else getattr(result, "texture", None)
        mesh = dict(textured=False)
        if uv is not None and face_uv is not None and texture is not None:
            from .render3d import split_corners

            src, uvi, split = split_corners(faces, face_uv)
            mesh.update(textured=True, texture=texture_data_uri(texture),
                        uv=_b64(np.asarray(uv)[uvi], "<f4"))
        else:
            src, split = np.arange(P), faces
        mesh.update(source=_b64(src, "<u4"), n_vertices=len(src), faces=_b64(split, "<u4"),
                    n_faces=len(split))
        data["mesh"] = mesh
    else:
        sets = _level_sets(levelset, grid, result.times, d, max_surface_triangles)
        if sets is not None and d == 2:
            data["level_sets"] = dict(kind="lines", counts=[len(s) for s in sets],
                                      segments=_b64(np.concatenate(sets), "<f4"))
        elif sets is not None:
            data["level_sets"] = dict(kind="surface",
                                      n_vertices=[len(v) for v, _ in sets],
                                      n_faces=[len(f) for _, f in sets],
                                      vertices=_b64(np.concatenate([v for v, _ in sets]), "<f4"),
                                      faces=_b64(np.concatenate([f for _, f in sets]), "<u4"))
    return data


def write_html(result, path, *, levelset=None, grid=None, texture=None, title=None,
               fps: float = 10.0, max_trails=None, up=None) -> Path:
    """Write the page that plays ``result`` to ``path`` (atomically).

    Parameters
    ----------
    result : TrackResult
        Trajectories (2D or 3D); see :func:`page_data` for what is drawn.
    path : str or Path
        A ``.html`` file.
    levelset, grid, texture, max_trails, up
        As :func:`page_data`.
    title : str, optional
        Shown at the top of the page.
    fps : float
        Frames per second when playing.

    Returns
    -------
    Path

    Examples
    --------
    >>> from isotrack import scenes, Tracker
    >>> sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    >>> res = Tracker(sc.levelset, sc.grid).track(sc.seeds(20), sc.times)
    >>> write_html(res, "view.html", levelset=sc.levelset)  # doctest: +SKIP
    PosixPath('view.html')
    """

    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        raise InputError(f"{path}: the page must be an .html file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: directory {parent} does not exist")
    if not np.isfinite(fps) or fps <= 0:
        raise InputError(f"fps must be positive, got {fps}")
    T, P, _ = np.shape(result.positions)
    data = page_data(result, levelset=levelset, grid=grid, texture=texture,
                     max_trails=max_trails, up=up)
    data["fps"] = float(fps)
    data["title"] = title or (f"{P} tracked {'vertices' if data['mesh'] else 'particles'}, "
                              f"{T} frames")
    three = (VENDOR / "three.min.js").read_text(encoding="utf-8")
    licence = (VENDOR / "LICENSE-three.txt").read_text(encoding="utf-8").replace("*/", "* /")
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    page = (_PAGE.replace("@TITLE@", _escape(data["title"]))
            .replace("@LICENCE@", licence).replace("@THREE@", three)
            .replace("@DATA@", blob)
            .replace("@VIEWER@", (files("isotrack") / "viz" / "viewer.js").read_text("utf-8")))
    with atomic_write(path, path.suffix.lower()) as tmp:
        Path(tmp).write_text(page, encoding="utf-8")
    return path


def _escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>@TITLE@</title>
<style>
html, body { margin: 0; height: 100%; overflow: hidden; background: #fff;
  font: 13px system-ui, sans-serif; color: #222; }
#view { position: absolute; inset: 0; }
#bar { position: absolute; left: 0; right: 0; bottom: 0; display: flex; gap: 10px;
  align-items: center; padding: 8px 12px; background: rgba(255,255,255,.85); }
#bar input[type=range] { flex: 1; }
#head { position: absolute; left: 12px; top: 8px; font-weight: 600; }
#legend { position: absolute; right: 12px; top: 34px; background: rgba(255,255,255,.85);
  padding: 6px 10px; border: 1px solid #ccc; border-radius: 4px; line-height: 1.5; }
.sw { display: inline-block; width: 14px; height: 10px; margin-right: 6px;
  vertical-align: middle; }
#msg { position: absolute; left: 0; right: 0; top: 40%; text-align: center; font-size: 16px; }
</style></head>
<body>
<div id="view"></div>
<div id="head">@TITLE@</div>
<div id="legend"></div>
<div id="msg"></div>
<div id="bar">
  <button id="play" type="button">Play</button>
  <input id="slider" type="range" min="0" value="0" step="1" aria-label="frame">
  <span id="label"></span>
  <label><input id="trails" type="checkbox" checked> trails</label>
</div>
<script>/*
three.js, bundled for isotrack:
@LICENCE@*/
@THREE@</script>
<script id="data" type="application/json">@DATA@</script>
<script>
@VIEWER@
</script>
</body></html>
"""
