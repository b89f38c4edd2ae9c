"""Triangle meshes in and out: OBJ, PLY, OFF and STL files, welded for geometry, intact for output.

Many OBJ files repeat a vertex wherever its texture coordinate (or normal)
changes, at UV seams; STL files repeat every vertex of every triangle. A
signed distance function needs one vertex per position, so :class:`Mesh`
*welds* vertices by position for geometry (:attr:`Mesh.welded_vertices`,
:attr:`Mesh.welded_faces`, the points that are tracked) and keeps the file's
own vertex order, faces and texture coordinates for output, so a texture
follows the tracked surface (:func:`write_frames`).

The time series is XDMF 3 with its arrays in an HDF5 file beside it (h5py,
the ``mesh`` extra; inline XML without h5py); meshio's XDMF reader and
ParaView read it. One USD stage instead of per-frame files is
:mod:`isotrack.io.usd`. OBJ files are read by a small
parser of this module (vertices ``v``, texture coordinates ``vt`` and
polygons ``f``, fan-triangulated), which keeps per-corner texture
coordinates exactly; PLY, OFF and STL files are read with
trimesh (the ``mesh`` extra). Every failure is an
:class:`~isotrack.core.errors.InputError` naming the file.
"""

from __future__ import annotations

import importlib.util
import io as _io
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ._common import atomic_write, output_parent
from .usd import FPS, write_usd

__all__ = ["Mesh", "load_mesh", "weld", "save_ply", "save_obj", "write_frames",
           "MESH_SUFFIXES", "MESH_FORMATS", "find_texture"]

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
#: Formats of :func:`write_frames`.
MESH_FORMATS = ("ply", "obj", "usd")


def weld(vertices) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with equal positions, keeping first-occurrence order.

    Parameters
    ----------
    vertices : (V, 3) float array

    Returns
    -------
    welded : (W, 3) float
        One vertex per distinct position, in the order they first occur.
    index : (V,) int
        ``welded[index] == vertices``.

    Examples
    --------
    >>> import numpy as np
    >>> w, i = weld(np.array([[1.0, 0, 0], [0, 0, 0], [1.0, 0, 0]]))
    >>> w.tolist(), i.tolist()
    ([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0, 1, 0])
    """
    v = np.ascontiguousarray(vertices, dtype=float)
    _, first, inv = np.unique(v, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(first, kind="stable")  # unique rows by first occurrence
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[inv]


@dataclass
class Mesh:
    """A triangle mesh as its file holds it, with a welded copy for geometry.

    Attributes
    ----------
    vertices : (V, 3) float
        Positions in the file's order (with the file's repeats).
    faces : (F, 3) int
        Triangles, indices into ``vertices``.
    uv : (U, 2) float or None
        Texture coordinates.
    face_uv : (F, 3) int or None
        Per-corner indices into ``uv``.
    path : str or None
        The file it came from (named in error messages).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    path: str | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.path or "mesh"

    # -------------------------------------------------------------- welding
    @cached_property
    def _weld(self):
        return weld(self.vertices)

    @property
    def welded_vertices(self) -> np.ndarray:
        """One vertex per position, ``(W, 3)``: the points that are tracked."""
        return self._weld[0]

    @property
    def weld_index(self) -> np.ndarray:
        """``(V,)``: file vertex ``i`` is welded vertex ``weld_index[i]``."""
        return self._weld[1]

    @property
    def welded_faces(self) -> np.ndarray:
        """Triangles on the welded vertices, ``(F, 3)``."""
        return self.weld_index[self.faces]

    # ------------------------------------------------------------- geometry
    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)``: lowest and highest corner of the bounding box."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extent(self) -> float:
        """Longest side of the bounding box, in the mesh's units."""
        lo, hi = self.bounds
        return float((hi - lo).max())

    @property
    def diameter(self) -> float:
        """Diagonal of the bounding box, in the mesh's units (the scale of errors)."""
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    def with_vertices(self, vertices) -> Mesh:
        """The same mesh (faces, texture) with other positions ``(V, 3)`` in the file's order."""
        vertices = np.asarray(vertices, dtype=float)
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"vertices must have shape {self.vertices.shape}, "
                             f"got {vertices.shape}")
        return Mesh(vertices, self.faces, self.uv, self.face_uv, self.path)

    def normalized(self, *, size: float = 0.5, centre=0.5) -> Mesh:
        """Scaled so its box's longest side is ``size``, moved so the box centre is ``centre``."""
        lo, hi = self.bounds
        scale = size / self.extent
        c = np.broadcast_to(np.asarray(centre, dtype=float), (3,))
        return self.with_vertices((self.vertices - (lo + hi) / 2) * scale + c)

    def check_closed(self) -> None:
        """Raise :class:`InputError` unless the welded mesh is closed, manifold and oriented.

        Closed: every edge is shared by exactly two triangles; oriented: the
        two run along it in opposite directions (so inside and outside are defined).
        """
        F = self.welded_faces
        bad = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
        if bad.any():
            raise InputError(f"{self.name}: {int(bad.sum())} triangle(s) have a repeated vertex "
                             f"(first: face {int(np.argmax(bad))}); the mesh is not a closed "
                             "surface")
        directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        und, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
        if np.any(counts == 1):
            e = und[np.argmax(counts == 1)]
            raise InputError(f"{self.name}: the mesh is not closed: {int((counts == 1).sum())} "
                             f"boundary edge(s) (first between vertices {int(e[0])} and "
                             f"{int(e[1])}); a signed distance needs a closed surface")
        if np.any(counts > 2):
            raise InputError(f"{self.name}: the mesh is not manifold: "
                             f"{int((counts > 2).sum())} edge(s) are shared by more than two "
                             "triangles")
        _, dcounts = np.unique(directed, axis=0, return_counts=True)
        if np.any(dcounts > 1):
            raise InputError(f"{self.name}: the triangles are not consistently oriented: "
                             f"{int((dcounts > 1).sum())} edge(s) run the same way in both of "
                             "their triangles")

    # --------------------------------------------------------------- output
    @cached_property
    def split(self):
        """Vertices split wherever a vertex has several texture coordinates (for PLY/VTK).

        Returns ``(source (N,), uv (N, 2) or None, faces (F, 3))``: output
        vertex ``j`` sits at file vertex ``source[j]`` and has texture
        coordinate ``uv[j]``.
        """
        if self.face_uv is None:
            return np.arange(len(self.vertices)), None, self.faces
        corners = np.stack([self.faces.ravel(), self.face_uv.ravel()], axis=1)
        uniq, inv = np.unique(corners, axis=0, return_inverse=True)
        return uniq[:, 0], self.uv[uniq[:, 1]], inv.reshape(-1, 3)


# ------------------------------------------------------------------- reading
def load_mesh(path) -> Mesh:
    """Read a triangle mesh from an ``.obj``, ``.ply``, ``.off`` or ``.stl`` file.

    Polygons are fan-triangulated. Raises :class:`InputError` (naming the
    file) if it cannot be read or holds no triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{path}: not a mesh file (expected one of {', '.join(MESH_SUFFIXES)})")
    if suffix == ".obj":
        mesh = _read_obj(path)
    else:
        mesh = _read_trimesh(path)
    V, F = mesh.vertices, mesh.faces
    if len(F) == 0:
        raise InputError(f"{path}: the file holds no triangles")
    if not np.all(np.isfinite(V)):
        raise InputError(f"{path}: vertex coordinates contain NaN or Inf")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"{path}: a face refers to vertex {int(F.max()) + 1} but the file has "
                         f"{len(V)} vertices")
    if mesh.face_uv is not None and (mesh.face_uv.min() < 0 or mesh.face_uv.max() >= len(mesh.uv)):
        raise InputError(f"{path}: a face refers to texture coordinate "
                         f"{int(mesh.face_uv.max()) + 1} but the file has {len(mesh.uv)}")
    if mesh.uv is not None and not np.all(np.isfinite(mesh.uv)):
        raise InputError(f"{path}: texture coordinates contain NaN or Inf")
    return mesh


TEXTURE_SUFFIXES = (".png", ".jpg", ".jpeg")


def find_texture(mesh_path) -> Path | None:
    """The texture image of a mesh file, or None: where artists' files keep it.

    Looked for, in order: the ``map_Kd`` image of the material library an
    OBJ names (``mtllib``); an image with the mesh's stem (``cow.obj`` ->
    ``cow.png``); ``STEM_texture`` or ``STEM_diffuse``; and the same with the
    stem cut at its first underscore (``spot_triangulated.obj`` ->
    ``spot_texture.png``). Images are PNG or JPEG files beside the mesh.
    """
    path = Path(mesh_path)
    folder = path.parent
    if path.suffix.lower() == ".obj" and path.is_file():
        with open(path, encoding="utf-8", errors="replace") as fh:
            libs = [line.split(None, 1)[1].strip() for line in fh
                    if line.startswith("mtllib ") and len(line.split(None, 1)) > 1]
        for lib in libs:
            mtl = folder / lib
            if not mtl.is_file():
                continue
            for line in mtl.read_text(encoding="utf-8", errors="replace").splitlines():
                parts = line.split()
                if len(parts) > 1 and parts[0] == "map_Kd":
                    img = folder / parts[-1]  # options such as -s come before the file
                    if img.is_file():
                        return img
    stems = [path.stem]
    if "_" in path.stem:
        stems.append(path.stem.split("_", 1)[0])
    for name in [s + tail for s in stems for tail in ("", "_texture", "_diffuse")]:
        for suffix in TEXTURE_SUFFIXES:
            img = folder / (name + suffix)
            if img.is_file():
                return img
    return None


def _obj_index(tok: str, n: int) -> int:
    i = int(tok)
    return i - 1 if i > 0 else n + i  # 1-based; negative counts back from the end


def _read_obj(path: Path) -> Mesh:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    verts, uvs, faces, fuv = [], [], [], []
    has_uv = True
    try:
        for lineno, line in enumerate(text.splitlines(), 1):  # parsing, not a hot path
            parts = line.split()
            if not parts:
                continue
            key = parts[0]
            if key == "v":
                if len(parts) < 4:
                    raise ValueError(f"line {lineno}: a vertex needs 3 coordinates")
                verts.append([float(x) for x in parts[1:4]])
            elif key == "vt":
                if len(parts) < 3:
                    raise ValueError(f"line {lineno}: a texture coordinate needs 2 values")
                uvs.append([float(x) for x in parts[1:3]])
            elif key == "f":
                if len(parts) < 4:
                    raise ValueError(f"line {lineno}: a face needs at least 3 vertices")
                corners = [p.split("/") for p in parts[1:]]
                vi = [_obj_index(c[0], len(verts)) for c in corners]
                if has_uv and all(len(c) > 1 and c[1] for c in corners):
                    ti = [_obj_index(c[1], len(uvs)) for c in corners]
                else:
                    has_uv, ti = False, [0] * len(vi)
                for j in range(1, len(vi) - 1):  # fan triangulation of polygons
                    faces.append((vi[0], vi[j], vi[j + 1]))
                    fuv.append((ti[0], ti[j], ti[j + 1]))
    except ValueError as e:
        msg = str(e) if str(e).startswith("line ") else f"line {lineno}: {e}"
        raise InputError(f"{path}: malformed OBJ file, {msg}") from None
    if not verts:
        raise InputError(f"{path}: the file holds no vertices ('v' lines)")
    V = np.array(verts, dtype=float)
    F = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if has_uv and uvs and len(F):
        return Mesh(V, F, np.array(uvs, dtype=float), np.array(fuv, dtype=np.int64), str(path))
    return Mesh(V, F, None, None, str(path))


def _read_trimesh(path: Path) -> Mesh:
    try:
        import trimesh
    except ImportError:
        raise InputError(f"{path}: reading {path.suffix} files needs trimesh "
                         "(pip install 'isotrack[mesh]')") from None
    try:
        m = trimesh.load(str(path), force="mesh", process=False)
        V = np.asarray(m.vertices, dtype=float)
        F = np.asarray(m.faces, dtype=np.int64)
        uv = getattr(getattr(m, "visual", None), "uv", None)
    except Exception as e:  # a third-party parser: any failure means a bad file
        raise InputError(f"{path}: cannot read mesh ({type(e).__name__}: "
                         f"{' '.join(str(e).split())[:200]})") from None
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"{path}: the file holds no triangle mesh")
    if uv is not None and np.shape(uv) == (len(V), 2):
        uv = np.asarray(uv, dtype=float)
        return Mesh(V, F, uv, F.copy(), str(path))
    return Mesh(V, F, None, None, str(path))


# ------------------------------------------------------------------- writing
def save_ply(path, vertices, faces, uv=None, *, alive=None) -> None:
    """Write a binary PLY file (double x, y, z; double s, t texture coordinates), atomically.

    Parameters
    ----------
    vertices : (N, 3) float array
    faces : (F, 3) int array
    uv : (N, 2) float array, optional
        Per-vertex texture coordinates (``s``, ``t``: read by Blender, MeshLab,
        ParaView and trimesh).
    alive : (N,) bool array, optional
        Written as the vertex property ``uchar alive`` (1 tracked, 0 lost: the
        vertex keeps its last position), which ParaView, MeshLab and trimesh read.
    """
    V = np.asarray(vertices, dtype="<f8")
    F = np.asarray(faces)
    props = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if uv is not None:
        props += [("s", "<f8"), ("t", "<f8")]
    if alive is not None:
        props += [("alive", "u1")]
    vrec = np.empty(len(V), dtype=props)
    vrec["x"], vrec["y"], vrec["z"] = V[:, 0], V[:, 1], V[:, 2]
    if uv is not None:
        vrec["s"], vrec["t"] = uv[:, 0], uv[:, 1]
    if alive is not None:
        vrec["alive"] = np.asarray(alive, dtype=bool)
    frec = np.empty(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    frec["n"], frec["i"] = 3, F
    header = ["ply", "format binary_little_endian 1.0", "comment written by isotrack",
              f"element vertex {len(V)}"]
    header += [f"property {'uchar' if dt == 'u1' else 'double'} {name}" for name, dt in props]
    header += [f"element face {len(F)}", "property list uchar int vertex_indices",
               "end_header"]
    with atomic_write(path, ".ply") as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vrec.tobytes())
        fh.write(frec.tobytes())


def save_obj(path, vertices, faces, uv=None, face_uv=None, *, alive=None) -> None:
    """Write a Wavefront OBJ file (``v``, ``vt``, ``f v/vt``), atomically.

    ``uv`` (U, 2) with ``face_uv`` (F, 3) indices; ``face_uv`` defaults to
    ``faces`` (per-vertex texture coordinates). ``alive`` (N,) bool: OBJ has
    no vertex properties, so lost vertices are listed in a comment line
    ``# lost vertices (1-based): i j ...`` when there are any.
    """
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64) + 1
    lines = ["# written by isotrack"]
    if alive is not None and not np.all(alive):
        lost = np.flatnonzero(~np.asarray(alive, dtype=bool)) + 1
        lines.append("# lost vertices (1-based): " + " ".join(map(str, lost.tolist())))
    body = [np.char.add("v ", _rows(V))]
    if uv is not None:
        T = (F - 1 if face_uv is None else np.asarray(face_uv, dtype=np.int64)) + 1
        body.append(np.char.add("vt ", _rows(np.asarray(uv, dtype=float))))
        corner = np.char.add(np.char.add(F.astype(str), "/"), T.astype(str))
    else:
        corner = F.astype(str)
    faces_txt = np.char.add(np.char.add(np.char.add(np.char.add(np.char.add(
        "f ", corner[:, 0]), " "), corner[:, 1]), " "), corner[:, 2])
    body.append(faces_txt)
    text = "\n".join(lines + [s for b in body for s in b.tolist()]) + "\n"
    with atomic_write(path, ".obj") as tmp:
        Path(tmp).write_text(text, encoding="ascii")


def _rows(a: np.ndarray) -> np.ndarray:
    """Rows of floats as strings with 17 significant digits (round-trip exact)."""
    s = np.char.mod("%.17g", a)
    out = s[:, 0]
    for k in range(1, a.shape[1]):
        out = np.char.add(np.char.add(out, " "), s[:, k])
    return out


def write_frames(directory, mesh: Mesh, positions, times, *, alive=None, fmt="ply",
                 series=True, prefix="frame", texture=None, fps=None) -> list[Path]:
    """Write the moving mesh: one PLY or OBJ per frame plus an XDMF time series, or one USD stage.

    Parameters
    ----------
    directory : path
        Created if missing. Files are written to a temporary directory
        beside it and moved in only when all are written.
    mesh : Mesh
        The seed mesh (its file order, faces and texture coordinates are kept).
    positions : (T, W, 3) float array
        Tracked positions of ``mesh.welded_vertices``.
    times : (T,) float array
    alive : (T, W) bool array, optional
        Stored as the PLY vertex property ``alive``, an OBJ comment listing
        lost vertices, point data ``alive`` in the time series and the USD
        primvar ``alive``.
    fmt : {"ply", "obj", "usd"}
        "usd": one stage ``frames.usd`` (:func:`isotrack.io.usd.write_usd`:
        the welded mesh, points time-sampled per frame, face-varying ``st``,
        ``alive``), and no per-frame files.
    series : bool
        PLY/OBJ: also write ``{prefix}.xdmf``, an XDMF 3 time series that
        ParaView and VisIt open (one triangle grid per frame), with point
        data ``uv`` (where the mesh has texture coordinates), ``x0`` (initial
        x, for colouring), ``displacement`` (from frame 0) and ``alive``. Its
        arrays are in ``{prefix}.h5`` (HDF5) where h5py is installed (the
        ``mesh`` extra), else inline in the XML.
    texture : path, optional
        USD: an image bound to the mesh's ``st`` (copied into ``directory``).
    fps : float, optional
        USD: frames per second of the stage (default 24).

    Returns
    -------
    list of Path
        The files written.
    """
    positions = np.asarray(positions, dtype=float)
    times = np.asarray(times, dtype=float)
    W = len(mesh.welded_vertices)
    if positions.ndim != 3 or positions.shape[1:] != (W, 3) or len(times) != len(positions):
        raise ValueError(f"positions must have shape (T, {W}, 3) with T = len(times), got "
                         f"{positions.shape}")
    if fmt not in MESH_FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(MESH_FORMATS)}, got {fmt!r}")
    directory = Path(directory)
    parent = output_parent(directory, directory=True)
    names = []
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=parent))
    try:
        if fmt == "usd":
            names += _write_usd_frames(tmpdir, mesh, positions, times, alive, texture, fps)
        else:
            src, uv_split, faces_split = mesh.split
            digits = max(4, len(str(len(times) - 1)))
            for k in range(len(times)):  # one file per frame
                full = positions[k][mesh.weld_index]  # (V, 3) in the file's order
                ok = (None if alive is None
                      else np.asarray(alive[k], dtype=bool)[mesh.weld_index])
                name = f"{prefix}_{k:0{digits}d}.{fmt}"
                if fmt == "ply":
                    save_ply(tmpdir / name, full[src], faces_split, uv_split,
                             alive=None if ok is None else ok[src])
                else:
                    save_obj(tmpdir / name, full, mesh.faces, mesh.uv, mesh.face_uv, alive=ok)
                names.append(name)
        if series and fmt != "usd":
            names += _write_xdmf(tmpdir / f"{prefix}.xdmf", mesh, positions, times, alive)
        directory.mkdir(exist_ok=True)
        for name in names:  # each move is atomic
            os.replace(tmpdir / name, directory / name)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return [directory / n for n in names]


def _write_usd_frames(tmpdir: Path, mesh: Mesh, positions, times, alive, texture, fps):

    uv = mesh.uv if mesh.face_uv is not None else None
    write_usd(tmpdir / "frames.usd", positions, times, faces=mesh.welded_faces, uv=uv,
              face_uv=mesh.face_uv, alive=alive, texture=texture if uv is not None else None,
              fps=FPS if fps is None else fps)
    return ["frames.usd"] + ([Path(texture).name] if texture is not None and uv is not None
                             else [])


def _write_xdmf(path, mesh: Mesh, positions, times, alive) -> list[str]:
    """An XDMF 3 temporal collection, one grid per frame; arrays in HDF5 (or inline).

    With h5py the file beside ``path`` with suffix ``.h5`` holds ``topology``
    (F, 3), ``x0`` (N, 1), ``uv`` (N, 2) once and ``geometry/K``,
    ``displacement/K``, ``alive/K`` per frame K; the XML only points at them.
    Returns the names of the files written.
    """

    path = Path(path)
    src, uv_split, faces_split = mesh.split
    wsrc = mesh.weld_index[src]  # output vertex -> tracked point
    F = len(faces_split)
    x0 = positions[0][wsrc, 0][:, None]
    hdf = importlib.util.find_spec("h5py") is not None
    h5name = path.with_suffix(".h5").name
    arrays = {}  # HDF5 dataset -> array

    def item(name, a, kind):
        a = np.asarray(a)
        dims = " ".join(str(n) for n in a.shape)
        num = 'NumberType="Int"' if kind == "int" else 'NumberType="Float" Precision="8"'
        if hdf:
            arrays[name] = a
            return [f'<DataItem Dimensions="{dims}" {num} Format="HDF">{h5name}:/{name}'
                    "</DataItem>"]
        return [f'<DataItem Dimensions="{dims}" {num} Format="XML">',
                _xml_array(a, "%d" if kind == "int" else "%.17g"), "</DataItem>"]

    topo = item("topology", faces_split.astype(np.int64), "int")
    shared = {"x0": item("x0", x0, "float")}
    if uv_split is not None:
        shared["uv"] = item("uv", uv_split, "float")
    parts = ['<?xml version="1.0"?>', '<Xdmf Version="3.0">', "<Domain>",
             '<Grid Name="isotrack" GridType="Collection" CollectionType="Temporal">']
    for k, t in enumerate(times):  # one grid per frame: the mesh moves
        attrs = [("x0", 1, shared["x0"]),
                 ("displacement", 3, item(f"displacement/{k}",
                                          positions[k][wsrc] - positions[0][wsrc], "float"))]
        if uv_split is not None:
            attrs.append(("uv", 2, shared["uv"]))
        if alive is not None:
            attrs.append(("alive", 1, item(f"alive/{k}",
                                           np.asarray(alive[k], dtype=float)[wsrc][:, None],
                                           "float")))
        parts += [f'<Grid Name="frame_{k}" GridType="Uniform">', f'<Time Value="{float(t)!r}"/>',
                  f'<Topology TopologyType="Triangle" NumberOfElements="{F}">', *topo,
                  "</Topology>", '<Geometry GeometryType="XYZ">',
                  *item(f"geometry/{k}", positions[k][wsrc], "float"), "</Geometry>"]
        for name, width, data in attrs:
            kind = "Scalar" if width == 1 else "Vector"
            parts += [f'<Attribute Name="{name}" AttributeType="{kind}" Center="Node">', *data,
                      "</Attribute>"]
        parts.append("</Grid>")
    parts += ["</Grid>", "</Domain>", "</Xdmf>"]
    names = [path.name]
    if hdf:
        import h5py

        with atomic_write(path.with_suffix(".h5"), ".h5") as tmp, h5py.File(tmp, "w") as h5:
            for name, a in arrays.items():
                h5.create_dataset(name, data=a)
        names.append(h5name)
    with atomic_write(path, ".xdmf") as tmp:
        Path(tmp).write_text("\n".join(parts) + "\n", encoding="ascii")
    return names


def _xml_array(a, fmt) -> str:

    buf = _io.StringIO()
    np.savetxt(buf, np.asarray(a), fmt=fmt)
    return buf.getvalue().rstrip("\n")
