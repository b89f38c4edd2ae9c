"""Tracks as one USD stage: the moving mesh (or points) with time samples, for DCC tools.

Blender, Houdini, Maya and Omniverse open a single USD stage with
time-sampled points. :func:`write_usd` writes one:

- ``/Tracks`` (the default prim, an ``Xform``) holds
- ``/Tracks/Mesh``, a ``UsdGeom.Mesh`` with the seed mesh's triangles
  (``faceVertexCounts`` all 3, ``faceVertexIndices`` the welded faces, so
  its points are exactly the tracked points), ``subdivisionScheme`` "none",
  ``points`` and ``extent`` time-sampled once per frame, face-varying
  texture coordinates ``primvars:st`` (indexed, the file's own UVs, seams
  kept) where the mesh has UVs, and a vertex primvar ``primvars:alive``
  (bool, time-sampled: False once a vertex was lost);
- or ``/Tracks/Points``, a ``UsdGeom.Points`` where the seeds were not a
  mesh (2D tracks are put in the plane z = 0), with ``widths`` and the same
  ``alive`` primvar;
- with a texture, ``/Tracks/Looks/Texture``: a ``UsdPreviewSurface``
  material reading the image (copied beside the stage) through ``st``, bound
  to the mesh, so the texture follows the tracked surface on import.

Frame ``k`` is time code ``k``; ``startTimeCode``/``endTimeCode`` and the
frame rate (``timeCodesPerSecond`` = ``framesPerSecond``) are set. The
stage is Z-up with one metre per domain unit; the points keep the input's
coordinates, and where those are Y-up (a mesh: the convention of OBJ and
PLY files) ``/Tracks`` turns them upright by +90 degrees about x,
``(x, y, z) -> (x, -z, y)``, as Blender's OBJ importer does. The tracked
time ``t_k`` of each frame is the time-sampled attribute
``userProperties:isotrack:time``.

usd-core (``pip install 'isotrack[usd]'``) is imported only here.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ._common import atomic_write

__all__ = ["write_usd", "read_usd", "usd_available"]

#: Frames per second of the stage unless given.
FPS = 24.0


def usd_available() -> bool:
    """Whether usd-core (``pxr``) can be imported."""

    return importlib.util.find_spec("pxr") is not None


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt
    except ImportError:
        raise InputError("writing USD needs usd-core (pip install 'isotrack[usd]')") from None
    return Gf, Sdf, Usd, UsdGeom, UsdShade, Vt


def write_usd(path, positions, times, *, faces=None, uv=None, face_uv=None, alive=None,
              texture=None, fps: float = FPS, width=None, up_axis=None) -> Path:
    """Write tracked positions as one USD stage, one time sample per frame (atomically).

    Parameters
    ----------
    path : str or Path
        ``.usd`` (binary crate), ``.usdc`` or ``.usda`` (text).
    positions : (T, P, d) float array
        Tracked positions, ``d`` in {2, 3} (2D: z = 0).
    times : (T,) float array
        Tracked times, stored as ``userProperties:isotrack:time``.
    faces : (F, 3) int array, optional
        Triangles on the P points: a ``UsdGeom.Mesh``; without, ``UsdGeom.Points``.
    uv : (U, 2) float array, optional
        Texture coordinates (with ``faces``).
    face_uv : (F, 3) int array, optional
        Per-corner indices into ``uv``; default ``faces`` (``uv`` then has P rows).
    alive : (T, P) bool array, optional
        The ``alive`` primvar; all True if not given.
    texture : str or Path, optional
        An image (PNG/JPEG) for the mesh's ``st``: copied beside the stage and
        bound through a ``UsdPreviewSurface`` material.
    fps : float
        Frames per second of the stage (frame k is time code k).
    width : float, optional
        Points only: the points' diameter (default 1/100 of the box diagonal).
    up_axis : {"Y", "Z"}, optional
        The axis of ``positions`` that points up; default "Y" with ``faces``
        (the OBJ/PLY convention), else "Z". "Y": ``/Tracks`` has
        ``xformOp:rotateX`` = 90 so the stage (Z-up) shows it upright.

    Returns
    -------
    Path
        The stage written.

    Examples
    --------
    >>> import numpy as np
    >>> pos = np.random.default_rng(0).random((3, 10, 3))
    >>> write_usd("tracks.usda", pos, np.linspace(0, 1, 3))  # doctest: +SKIP
    PosixPath('tracks.usda')
    """
    path = Path(path)
    if path.suffix.lower() not in (".usd", ".usda", ".usdc"):
        raise InputError(f"{path}: a USD stage is a .usd, .usda or .usdc file")
    pos = np.asarray(positions, dtype=float)
    times = np.asarray(times, dtype=float)
    if pos.ndim != 3 or pos.shape[2] not in (2, 3) or len(times) != len(pos) or not len(pos):
        raise ValueError(f"positions must have shape (T, P, 2 or 3) with T = len(times) > 0, "
                         f"got {pos.shape} and {len(times)} times")
    T, P, d = pos.shape
    if d == 2:
        pos = np.concatenate([pos, np.zeros((T, P, 1))], axis=2)
    alive = np.ones((T, P), bool) if alive is None else np.asarray(alive, dtype=bool)
    if alive.shape != (T, P):
        raise ValueError(f"alive must have shape {(T, P)}, got {alive.shape}")
    if not np.isfinite(fps) or fps <= 0:
        raise InputError(f"fps must be positive, got {fps}")
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= P:
            raise ValueError(f"faces must be (F, 3) indices into {P} points")
        if uv is not None:
            uv = np.asarray(uv, dtype=float)
            face_uv = faces if face_uv is None else np.asarray(face_uv, dtype=np.int64)
            if face_uv.shape != faces.shape or face_uv.min() < 0 or face_uv.max() >= len(uv):
                raise ValueError(f"face_uv must be {faces.shape} indices into {len(uv)} UVs")
    up_axis = ("Y" if faces is not None else "Z") if up_axis is None else up_axis
    if up_axis not in ("Y", "Z"):
        raise InputError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    if texture is not None:
        texture = Path(texture)
        if not texture.is_file():
            raise InputError(f"{texture}: no such texture file")
    Gf, Sdf, Usd, UsdGeom, UsdShade, Vt = _pxr()
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: directory {parent} does not exist")

    with atomic_write(path, path.suffix.lower()) as tmp:
        os.unlink(tmp)  # usd-core creates the file itself
        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(T - 1)
        stage.SetTimeCodesPerSecond(float(fps))
        stage.SetFramesPerSecond(float(fps))
        root = UsdGeom.Xform.Define(stage, "/Tracks")
        stage.SetDefaultPrim(root.GetPrim())
        if up_axis == "Y":  # Y-up coordinates on a Z-up stage: (x, y, z) -> (x, -z, y)
            root.AddRotateXOp().Set(90.0)
        tattr = root.GetPrim().CreateAttribute("userProperties:isotrack:time",
                                               Sdf.ValueTypeNames.Double)
        if faces is not None:
            geom = UsdGeom.Mesh.Define(stage, "/Tracks/Mesh")
            geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            geom.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
            geom.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(
                np.full(len(faces), 3, dtype=np.int32)))
            geom.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(
                faces.ravel().astype(np.int32)))
            pv = UsdGeom.PrimvarsAPI(geom)
            if uv is not None:
                st = pv.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                      UsdGeom.Tokens.faceVarying)
                st.Set(Vt.Vec2fArray.FromNumpy(uv.astype(np.float32)))
                st.SetIndices(Vt.IntArray.FromNumpy(face_uv.ravel().astype(np.int32)))
        else:
            geom = UsdGeom.Points.Define(stage, "/Tracks/Points")
            if width is None:
                flat = pos.reshape(-1, 3)
                lo, hi = np.nanmin(flat, axis=0), np.nanmax(flat, axis=0)
                width = 0.01 * max(float(np.linalg.norm(hi - lo)), 1e-12)
            geom.CreateWidthsAttr(Vt.FloatArray([float(width)]))
            geom.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            pv = UsdGeom.PrimvarsAPI(geom)
        al = pv.CreatePrimvar("alive", Sdf.ValueTypeNames.BoolArray, UsdGeom.Tokens.vertex)
        points, extent = geom.CreatePointsAttr(), geom.CreateExtentAttr()
        for k in range(T):  # one time sample per frame (USD's API takes one at a time)
            p = pos[k]
            points.Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), k)
            extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([np.nanmin(p, axis=0),
                                                         np.nanmax(p, axis=0)])
                                                .astype(np.float32)), k)
            al.Set(Vt.BoolArray.FromNumpy(alive[k]), k)
            tattr.Set(float(times[k]), k)
        if texture is not None and faces is not None and uv is not None:
            _bind_texture(stage, geom, texture, Sdf, UsdShade)
        stage.GetRootLayer().Save()
        del stage
    if texture is not None and faces is not None and uv is not None:
        dest = parent / texture.name
        if not dest.exists() or not os.path.samefile(dest, texture):
            shutil.copyfile(texture, dest)
    return path


def _bind_texture(stage, geom, texture: Path, Sdf, UsdShade) -> None:
    """A UsdPreviewSurface reading ``texture`` (by its name, beside the stage) through st."""
    mat = UsdShade.Material.Define(stage, "/Tracks/Looks/Texture")
    surf = UsdShade.Shader.Define(stage, "/Tracks/Looks/Texture/Surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.8)
    reader = UsdShade.Shader.Define(stage, "/Tracks/Looks/Texture/st")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    tex = UsdShade.Shader.Define(stage, "/Tracks/Looks/Texture/Image")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./{texture.name}")
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        tex.ConnectableAPI(), "rgb")
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(geom.GetPrim()).Bind(mat)


def read_usd(path) -> dict:
    """Read back a stage written by :func:`write_usd` (for tests and checks).

    Returns
    -------
    dict
        ``positions`` (T, P, 3) float32 (one per time code), ``times`` (T,),
        ``time_codes`` (T,), ``fps``, ``alive`` (T, P) bool, ``faces`` (F, 3)
        or None, ``uv`` (U, 2) or None, ``face_uv`` (F, 3) or None,
        ``interpolation`` of st, ``texture`` (asset path) or None, ``kind``
        ("Mesh" or "Points"), ``up_axis`` (the stage's), ``to_world`` (4, 4):
        the transform of the points into the stage (USD's row-vector convention).
    """
    Gf, Sdf, Usd, UsdGeom, UsdShade, Vt = _pxr()
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise InputError(f"{path}: cannot open the USD stage")
    prim = stage.GetPrimAtPath("/Tracks/Mesh")
    kind = "Mesh"
    if not prim.IsValid():
        prim, kind = stage.GetPrimAtPath("/Tracks/Points"), "Points"
    geom = UsdGeom.Mesh(prim) if kind == "Mesh" else UsdGeom.Points(prim)
    codes = geom.GetPointsAttr().GetTimeSamples()
    pv = UsdGeom.PrimvarsAPI(geom)
    out = dict(kind=kind, time_codes=np.asarray(codes, dtype=float),
               fps=stage.GetTimeCodesPerSecond(),
               positions=np.stack([np.asarray(geom.GetPointsAttr().Get(c)) for c in codes]),
               alive=np.stack([np.asarray(pv.GetPrimvar("alive").Get(c), dtype=bool)
                               for c in codes]),
               times=np.array([stage.GetDefaultPrim().GetAttribute(
                   "userProperties:isotrack:time").Get(c) for c in codes]),
               faces=None, uv=None, face_uv=None, interpolation=None, texture=None,
               up_axis=str(UsdGeom.GetStageUpAxis(stage)),
               to_world=np.array(geom.ComputeLocalToWorldTransform(Usd.TimeCode.Default())))
    if kind == "Mesh":
        out["faces"] = np.asarray(geom.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
        st = pv.GetPrimvar("st")
        if st:
            out["uv"] = np.asarray(st.Get(), dtype=float)
            out["face_uv"] = np.asarray(st.GetIndices()).reshape(-1, 3)
            out["interpolation"] = st.GetInterpolation()
        mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if mat:
            img = UsdShade.Shader(stage.GetPrimAtPath(mat.GetPath().AppendChild("Image")))
            out["texture"] = img.GetInput("file").Get().path
    return out
