"""Signed distance functions of closed triangle meshes, sampled on grids or at points.

A mesh becomes a level-set sequence through its signed distance function
(inside negative, as everywhere in isotrack). Three pieces, all vectorised:

- **Unsigned distance.** The exact point-triangle distance (Ericson, *Real-Time
  Collision Detection*, 5.1.5) to candidate triangles from a KD-tree of
  triangle centres (large triangles are split into smaller proxies). Every
  point of a proxy lies within its radius ``r_j <= R`` of its centre, so
  once a distance ``d`` is known, only proxies whose centre lies within
  ``d + R`` can hold a nearer point: the answer is *certified* exact.
- **Sign near the surface** from angle-weighted pseudo-normals (Baerentzen
  and Aanaes 2005): ``sign((p - q) . n)`` with ``q`` the closest point and
  ``n`` the pseudo-normal of the feature (face, edge or vertex) that ``q``
  lies on; exact for closed, consistently oriented meshes.
- **Sign far from the surface** (on grids): grid points farther than the band
  from the surface form connected regions that the surface does not cross,
  and one generalized winding number (Jacobson et al. 2013) per region gives
  its sign.

Accuracy: :func:`signed_distance` is exact at every point (to rounding).
:func:`sdf_grid` is exact for grid points within ``band`` of the surface
(default 6 cells, which covers the tracker's band and its finite
differences); beyond, the magnitude exceeds the true distance by at most
``R + sqrt(3) h`` and the sign is exact. :func:`sdf_reference` is the plain
brute-force version of both (every triangle, winding-number sign) that the
tests compare against.

Cost: Spot (5856 triangles) on an 80^3 grid takes about 0.3 s with the
compiled candidate loop (numba; once compiled, cached on disk) and about
1.5 s with the numpy path that is used without numba; both are certified
exact in the band and are tested against each other.
"""

from __future__ import annotations

import itertools
from functools import cached_property

import numpy as np

from ..core.errors import InputError

__all__ = ["signed_distance", "sdf_grid", "sdf_reference", "winding_number",
           "closest_point_on_triangles", "MeshDistance"]

# feature codes of closest_point_on_triangles: vertices, edges, face
_V0, _V1, _V2, _E01, _E12, _E02, _FACE = range(7)
_CHUNK = 1 << 20  # point-triangle pairs per vectorised batch


# ------------------------------------------------------------ the kernel
def closest_point_on_triangles(p, a, b, c):
    """Closest points on triangles ``(a, b, c)`` to points ``p``, pair by pair.

    Parameters
    ----------
    p, a, b, c : (n, 3) float arrays
        Query points and triangle corners (one triangle per point).

    Returns
    -------
    q : (n, 3) float
        The closest point on each triangle.
    feature : (n,) int
        Where ``q`` lies: 0, 1, 2 on vertex a, b, c; 3 on edge ab, 4 on bc,
        5 on ca; 6 inside the face.

    Examples
    --------
    >>> import numpy as np
    >>> a, b, c = np.eye(3)[None, 0], np.eye(3)[None, 1], np.eye(3)[None, 2]
    >>> q, f = closest_point_on_triangles(np.array([[1.0, 1.0, 1.0]]), a, b, c)
    >>> q.round(6).tolist(), int(f[0])
    ([[0.333333, 0.333333, 0.333333]], 6)
    """
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c

    def dot(u, v):
        return np.einsum("ij,ij->i", u, v)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    n = len(p)
    # barycentric weights of b and c (a's is 1 - v - w); face region by default
    with np.errstate(divide="ignore", invalid="ignore"):
        s = va + vb + vc
        v = np.where(s != 0, vb / s, 0.0)
        w = np.where(s != 0, vc / s, 0.0)
        feature = np.full(n, _FACE)
        # Ericson's tests in reverse order of priority, so earlier ones win
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        den = (d4 - d3) + (d5 - d6)
        t = np.where(den > 0, (d4 - d3) / den, 0.0)
        v, w, feature = np.where(m, 1 - t, v), np.where(m, t, w), np.where(m, _E12, feature)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        den = d2 - d6
        t = np.where(den > 0, d2 / den, 0.0)
        v, w, feature = np.where(m, 0.0, v), np.where(m, t, w), np.where(m, _E02, feature)
        m = (d6 >= 0) & (d5 <= d6)
        v, w, feature = np.where(m, 0.0, v), np.where(m, 1.0, w), np.where(m, _V2, feature)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        den = d1 - d3
        t = np.where(den > 0, d1 / den, 0.0)
        v, w, feature = np.where(m, t, v), np.where(m, 0.0, w), np.where(m, _E01, feature)
        m = (d3 >= 0) & (d4 <= d3)
        v, w, feature = np.where(m, 1.0, v), np.where(m, 0.0, w), np.where(m, _V1, feature)
        m = (d1 <= 0) & (d2 <= 0)
        v, w, feature = np.where(m, 0.0, v), np.where(m, 0.0, w), np.where(m, _V0, feature)
    q = a + v[:, None] * ab + w[:, None] * ac
    return q, feature


# ----------------------------------------------------- per-mesh set-up
class MeshDistance:
    """Set-up for signed distances to one closed triangle mesh (computed once, queried often).

    Parameters
    ----------
    vertices : (V, 3) float array
        Vertex positions (welded: one vertex per position).
    faces : (F, 3) int array
        Triangles, consistently oriented (either way: a mesh whose normals
        point inwards is flipped).
    radius : float, optional
        Triangles whose bounding sphere (about the centroid) is larger are
        split into sub-triangle proxies of at most this radius for the
        candidate search, in domain units. Default: twice the median radius.

    Notes
    -----
    A KD-tree holds the proxies' centres ``c``; every point of a proxy lies
    within ``R`` (the largest proxy radius) of its centre. For a query
    point ``p`` whose ``k`` nearest centres give the least exact distance
    ``d``, any triangle not among them is farther than ``s_k - R`` (``s_k``
    the k-th centre distance): if ``s_k > d + R``, ``d`` is exact.
    """

    def __init__(self, vertices, faces, *, radius=None):
        from scipy.spatial import cKDTree

        V = np.ascontiguousarray(vertices, dtype=float)
        Fc = np.ascontiguousarray(faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
            raise InputError(f"vertices must have shape (V >= 4, 3), got {V.shape}")
        if Fc.ndim != 2 or Fc.shape[1] != 3 or len(Fc) < 4:
            raise InputError(f"faces must have shape (F >= 4, 3), got {Fc.shape}")
        if Fc.min() < 0 or Fc.max() >= len(V):
            raise InputError(f"faces refer to vertex {int(Fc.max())} but there are {len(V)}")
        if not np.all(np.isfinite(V)):
            raise InputError("vertices contain NaN or Inf")
        tri = V[Fc]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        volume = np.einsum("ij,ij->", tri[:, 0], cross) / 6.0
        if volume < 0:  # inward normals: flip so that inside is negative
            Fc = Fc[:, [0, 2, 1]]
            tri = V[Fc]
            cross = -cross
        self.vertices, self.faces, self.volume = V, Fc, abs(volume)
        self.consts = _face_constants(tri)
        area2 = np.linalg.norm(cross, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.face_normals = np.where(area2[:, None] > 0, cross / area2[:, None], 0.0)
        self._pseudo_normals(tri)
        centre = tri.mean(axis=1)
        R = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
        radius = 2 * float(np.median(R)) if radius is None else float(radius)
        if not np.isfinite(radius) or radius <= 0:
            raise InputError(f"radius must be a positive length, got {radius}")
        nsub = np.maximum(1, np.ceil(R / radius)).astype(np.int64)
        self.proxy_centre, self.proxy_face = _proxies(tri, nsub)
        self.proxy_radius = (R / nsub)[self.proxy_face]
        self.radius = float(np.max(R / nsub))
        self.tree = cKDTree(self.proxy_centre)

    def _pseudo_normals(self, tri):
        """Angle-weighted vertex normals and edge normals (sum of the two face normals)."""
        V, Fc, N = self.vertices, self.faces, self.face_normals
        e = [tri[:, (k + 1) % 3] - tri[:, k] for k in range(3)]  # edge k from corner k
        ang = np.empty((len(Fc), 3))
        for k in range(3):  # three corners, each vectorised over all faces
            u, v = e[k], -e[(k + 2) % 3]
            nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                cos = np.einsum("ij,ij->i", u, v) / (nu * nv)
            ang[:, k] = np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0))
        vn = np.zeros_like(V)
        for k in range(3):
            np.add.at(vn, Fc[:, k], ang[:, k, None] * N)
        self.vertex_normals = vn
        # edges (sorted vertex pairs) -> id; local edges 01, 12, 20 of every face
        pairs = np.stack([Fc[:, [0, 1]], Fc[:, [1, 2]], Fc[:, [2, 0]]], axis=1)  # (F, 3, 2)
        key = np.sort(pairs, axis=2).reshape(-1, 2)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        self.face_edges = inv.reshape(-1, 3)
        en = np.zeros((len(uniq), 3))
        np.add.at(en, self.face_edges.ravel(), np.repeat(N, 3, axis=0))
        self.edge_normals = en

    # ------------------------------------------------------------ queries
    def unsigned(self, points, *, band=np.inf, k=8, compiled=True):
        """Distances of ``points`` (n, 3) to the surface, certified exact up to ``band``.

        Returns ``(dist (n,), face (n,), closest (n, 3), feature (n,), exact (n,) bool)``.
        Points are left uncertified (``exact`` False) only where the true
        distance exceeds ``band``; their ``dist`` is an upper bound, at most
        ``radius`` above the true distance.
        """
        points = np.ascontiguousarray(points, dtype=float)
        n = len(points)
        M = len(self.proxy_centre)
        R = self.radius
        jit = _nearest_jit() if compiled else None
        if jit is not None:
            return self._unsigned_compiled(points, band, jit)
        k = min(int(k), M)
        # 1. the k nearest proxies: an upper bound on the distance, often exact
        sd, si = self.tree.query(points, k=k, workers=-1)
        sd, si = sd.reshape(n, k), si.reshape(n, k)
        pi = np.repeat(np.arange(n), k)
        fi = self.proxy_face[si.ravel()]
        d2 = _sqdist_pairs(points, pi, fi, self.consts)
        dist2 = np.full(n, np.inf)
        face = np.zeros(n, dtype=np.int64)
        _min_per_point(dist2, face, pi, fi, d2)
        d = np.sqrt(dist2)
        exact = (k >= M) | (sd[:, -1] > d + R)
        # 2. the others: every proxy within d + R (any triangle farther than
        # that from the point is farther than d); skip those that are farther
        # than nearest-centre - R >= band, which are left uncertified
        todo = np.flatnonzero(~exact & (sd[:, 0] - R <= band))
        if len(todo):
            lists = self.tree.query_ball_point(points[todo], r=d[todo] + R,
                                               return_sorted=False, workers=-1)
            counts = np.fromiter(map(len, lists), dtype=np.int64, count=len(todo))
            pj = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64,
                             count=int(counts.sum()))
            pi = np.repeat(todo, counts)
            # per-proxy bound: a proxy of radius r_j at distance s_j is >= s_j - r_j away
            lb = np.linalg.norm(points[pi] - self.proxy_centre[pj], axis=1) - self.proxy_radius[pj]
            keep = lb <= d[pi]
            pi, fi = pi[keep], self.proxy_face[pj[keep]]
            d2 = _sqdist_pairs(points, pi, fi, self.consts)
            _min_per_point(dist2, face, pi, fi, d2)
            exact[todo] = True
        tri = self.vertices[self.faces[face]]
        q, feat = closest_point_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
        dist = np.linalg.norm(points - q, axis=1)
        return dist, face, q, feat, exact

    def _unsigned_compiled(self, points, band, jit):
        """:meth:`unsigned` with the candidate loop compiled: every proxy whose centre lies
        within d + R (d the distance to the nearest centre's face), found in a hash grid and
        pruned by bounding spheres as the best improves."""
        n = len(points)
        R = self.radius
        sd, si = self.tree.query(points, k=1, workers=-1)
        face = self.proxy_face[si]
        best2 = _sqdist_pairs(points, np.arange(n), face, self.consts)
        # any face is at least sd - R away: beyond band + R nothing needs certifying
        exact = sd - R <= band
        todo = np.flatnonzero(exact)
        if len(todo):
            lo, inv_cell, dims, start, items = self._hash
            b2, f = best2[todo], face[todo]
            jit(points[todo], b2, f, R, lo, inv_cell, dims, start, items, self.proxy_centre,
                self.proxy_radius, self.proxy_face, self.consts)
            best2[todo], face[todo] = b2, f
        tri = self.vertices[self.faces[face]]
        q, feat = closest_point_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
        dist = np.linalg.norm(points - q, axis=1)
        return dist, face, q, feat, exact

    @cached_property
    def _hash(self):
        """A uniform grid of cell size 2 R over the proxy centres: ``(lo, 1 / cell, dims,
        start, items)`` with the proxies of cell ``c`` at ``items[start[c]:start[c + 1]]``."""
        c = self.proxy_centre
        cell = 2 * self.radius
        lo = c.min(axis=0)
        dims = np.maximum(1, np.ceil((c.max(axis=0) - lo) / cell).astype(np.int64) + 1)
        ijk = np.minimum(np.floor((c - lo) / cell).astype(np.int64), dims - 1)
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        items = np.argsort(key, kind="stable")
        start = np.searchsorted(key[items], np.arange(int(np.prod(dims)) + 1))
        return lo, 1.0 / cell, dims, start.astype(np.int64), items.astype(np.int64)

    def sign_near(self, points, face, closest, feature) -> np.ndarray:
        """Sign (+1 outside, -1 inside, 0 on it) from the closest feature's pseudo-normal."""
        local = self.faces[face]  # (n, 3)
        normal = self.face_normals[face].copy()
        for code, corner in ((_V0, 0), (_V1, 1), (_V2, 2)):
            m = feature == code
            normal[m] = self.vertex_normals[local[m, corner]]
        for code, le in ((_E01, 0), (_E12, 1), (_E02, 2)):
            m = feature == code
            normal[m] = self.edge_normals[self.face_edges[face[m], le]]
        return np.sign(np.einsum("ij,ij->i", points - closest, normal))

    def winding_number(self, points) -> np.ndarray:
        """Generalized winding number at ``points`` (n, 3): ~1 inside, ~0 outside."""
        return winding_number(self.vertices, self.faces, points)


# ---------------------------------------------------------------- public
def signed_distance(vertices, faces, points, *, setup=None) -> np.ndarray:
    """Exact signed distance of a closed mesh at arbitrary ``points`` (n, 3) -> (n,).

    Inside is negative. ``setup``, a :class:`MeshDistance` of the same mesh,
    skips the set-up.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    >>> F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    >>> signed_distance(V, F, np.array([[0.1, 0.1, 0.1], [-1.0, 0.0, 0.0]])).round(6).tolist()
    [-0.1, 1.0]
    """
    md = setup if setup is not None else MeshDistance(vertices, faces)
    points = _check_points(points)
    dist, face, q, feat, _ = md.unsigned(points)
    return md.sign_near(points, face, q, feat) * dist


def sdf_grid(vertices, faces, grid, *, band=None, setup=None) -> np.ndarray:
    """Signed distance of a closed mesh at every vertex of a 3D ``grid``.

    Parameters
    ----------
    vertices : (V, 3) float array
    faces : (F, 3) int array
    grid : Grid (3D)
    band : float, optional
        Distances up to ``band`` (domain units) are exact; default 6 grid
        cells. Beyond, they may exceed the true distance by at most
        ``R + sqrt(3) h`` (``R`` the set-up's ``radius``, about the size of
        a triangle; ``h`` the largest spacing). Signs are exact everywhere.
    setup : MeshDistance, optional
        The set-up of this mesh (vertices and faces are then not read).

    Returns
    -------
    (n1, n2, n3) float array, inside negative.

    Notes
    -----
    The grid vertices nearest the proxy centres are marked and a Euclidean
    distance transform gives ``e`` with ``e <= d + R + sqrt(3) h / 2`` (``d``
    the true distance): only vertices with ``e <= band + R + sqrt(3) h / 2``
    go to the KD-tree (queries far from a surface are slow); the others take
    the distance to the proxy centre of their nearest marked vertex. Regions
    of face-connected vertices farther than ``band >= h / 2`` from the
    surface are not crossed by it, so one winding number each gives their
    sign.
    """
    from scipy import ndimage

    if grid.dim != 3:
        raise InputError(f"a mesh's signed distance needs a 3D grid, got {grid.dim}D")
    h = float(grid.spacing.max())
    if setup is None:
        setup = MeshDistance(vertices, faces)
    band = 6 * h if band is None else float(band)
    if not band >= h / 2:
        raise InputError(f"band = {band:g} must be at least half a grid cell ({h / 2:g})")
    pts = grid.points()
    n = len(pts)
    dist = np.zeros(n)
    face = np.zeros(n, dtype=np.int64)
    q = np.zeros((n, 3))
    feat = np.zeros(n, dtype=np.int64)
    exact = np.zeros(n, dtype=bool)
    u = np.rint((setup.proxy_centre - grid.lower) / grid.spacing).astype(np.int64)
    half_diag = 0.5 * float(np.linalg.norm(grid.spacing))
    if np.all((u >= 0) & (u < np.asarray(grid.shape))):
        owner = np.full(n, -1)
        owner[u @ grid.strides] = np.arange(len(u))  # one proxy per marked vertex
        edt, nearest = ndimage.distance_transform_edt(
            owner.reshape(grid.shape) < 0, sampling=grid.spacing, return_indices=True)
        near = (edt <= band + setup.radius + half_diag).ravel()
        far = np.flatnonzero(~near)
        c = owner[np.ravel_multi_index(tuple(ix.ravel()[far] for ix in nearest), grid.shape)]
        dist[far] = np.linalg.norm(pts[far] - setup.proxy_centre[c], axis=1)
        near = np.flatnonzero(near)
    else:  # the mesh leaves the grid: ask the KD-tree about every vertex
        near = np.arange(n)
    dist[near], face[near], q[near], feat[near], exact[near] = setup.unsigned(
        pts[near], band=band)
    sign = np.ones(n)
    sign[exact] = setup.sign_near(pts[exact], face[exact], q[exact], feat[exact])
    # the others lie farther than band >= h / 2 from the surface: regions of
    # face-connected such vertices are not crossed by it (a crossing between
    # neighbours puts one of them within h / 2 of it)
    lab, nlab = ndimage.label(~exact.reshape(grid.shape))
    if nlab:
        lab = lab.ravel()
        first = np.full(nlab + 1, -1)
        first[lab[::-1]] = np.arange(n)[::-1]  # the first vertex of each region
        inside = setup.winding_number(pts[first[1:]]) > 0.5
        sign[~exact] = np.where(inside, -1.0, 1.0)[lab[~exact] - 1]
    return (sign * dist).reshape(grid.shape)


def winding_number(vertices, faces, points) -> np.ndarray:
    """Generalized winding number of a triangle mesh at ``points`` (n, 3) -> (n,).

    The sum of the triangles' signed solid angles over 4 pi (Van Oosterom and
    Strackee's formula); 1 inside a closed outward-oriented mesh, 0 outside.
    """
    V = np.asarray(vertices, dtype=float)
    tri = V[np.asarray(faces)]  # (F, 3, 3)
    points = np.asarray(points, dtype=float)
    out = np.zeros(len(points))
    rows = max(1, _CHUNK // len(tri))
    for s in range(0, len(points), rows):  # batches of ~1e6 point-triangle pairs
        p = points[s:s + rows, None, None, :]
        r = tri[None] - p  # (m, F, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("mfi,mfi->mf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("mfi,mfi->mf", a, b) * lc
               + np.einsum("mfi,mfi->mf", a, c) * lb + np.einsum("mfi,mfi->mf", b, c) * la)
        out[s:s + rows] = 2 * np.arctan2(det, den).sum(axis=1) / (4 * np.pi)
    return out


def sdf_reference(vertices, faces, points) -> np.ndarray:
    """Plain brute-force signed distance: every triangle for every point, winding-number sign.

    Slow (n x F pairs); the reference the fast paths are tested against.
    """
    V = np.asarray(vertices, dtype=float)
    Fc = np.asarray(faces, dtype=np.int64)
    points = _check_points(points)
    tri = V[Fc]
    dist = np.empty(len(points))
    rows = max(1, _CHUNK // len(Fc))
    for s in range(0, len(points), rows):
        p = points[s:s + rows]
        m = len(p)
        pp = np.repeat(p, len(Fc), axis=0)
        t = np.tile(tri, (m, 1, 1))
        q, _ = closest_point_on_triangles(pp, t[:, 0], t[:, 1], t[:, 2])
        dist[s:s + rows] = np.linalg.norm(pp - q, axis=1).reshape(m, -1).min(axis=1)
    w = winding_number(V, Fc, points)
    if np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1] - tri[:, 0],
                                                 tri[:, 2] - tri[:, 0])) < 0:
        w = -w
    return np.where(w > 0.5, -dist, dist)


# ---------------------------------------------------------------- helpers
def _check_points(points) -> np.ndarray:
    points = np.ascontiguousarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {points.shape}")
    return points


def _nearest_py(points, best2, face, reach, lo, inv_cell, dims, cell_start, cell_items,
                centres, radii, owner, consts):
    """Per point ``i``: the least squared distance to the faces of every proxy whose centre
    lies within ``sqrt(best2[i]) + reach`` of it, found in a uniform hash grid of the centres
    (``cell_start``/``cell_items``: CSR of proxies per cell), starting from ``best2[i]`` (face
    ``face[i]``) and skipping proxies whose bounding sphere lies beyond the best so far.
    Plain loops, compiled with numba (see :func:`_nearest_jit`)."""
    n1, n2, n3 = dims[0], dims[1], dims[2]
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        b2 = best2[i]
        b = np.sqrt(b2)
        r = b + reach
        i0 = max(0, int(np.floor((px - r - lo[0]) * inv_cell)))
        i1 = min(n1 - 1, int(np.floor((px + r - lo[0]) * inv_cell)))
        j0 = max(0, int(np.floor((py - r - lo[1]) * inv_cell)))
        j1 = min(n2 - 1, int(np.floor((py + r - lo[1]) * inv_cell)))
        k0 = max(0, int(np.floor((pz - r - lo[2]) * inv_cell)))
        k1 = min(n3 - 1, int(np.floor((pz + r - lo[2]) * inv_cell)))
        for ci in range(i0, i1 + 1):
            for cj in range(j0, j1 + 1):
                for ck in range(k0, k1 + 1):
                    c = (ci * n2 + cj) * n3 + ck
                    for m in range(cell_start[c], cell_start[c + 1]):
                        j = cell_items[m]
                        dx = px - centres[j, 0]
                        dy = py - centres[j, 1]
                        dz = pz - centres[j, 2]
                        if np.sqrt(dx * dx + dy * dy + dz * dz) - radii[j] >= b:
                            continue
                        f = owner[j]
                        r2 = _sqdist_one(px, py, pz, consts, f)
                        if r2 < b2:
                            b2 = r2
                            b = np.sqrt(b2)
                            face[i] = f
        best2[i] = b2


def _sqdist_one(px, py, pz, consts, f):
    """:func:`_sqdist_pairs` for one point and one face (scalar code for the compiled loop)."""
    apx, apy, apz = px - consts[0, f], py - consts[1, f], pz - consts[2, f]
    abx, aby, abz = consts[3, f], consts[4, f], consts[5, f]
    acx, acy, acz = consts[6, f], consts[7, f], consts[8, f]
    l_ab, l_ac, ab_ac, l_bc = consts[9, f], consts[10, f], consts[11, f], consts[12, f]
    ap2 = apx * apx + apy * apy + apz * apz
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    det = l_ab * l_ac - ab_ac * ab_ac
    if det > 0:
        u = (l_ac * d1 - ab_ac * d2) / det
        v = (l_ab * d2 - ab_ac * d1) / det
        if u >= 0 and v >= 0 and u + v <= 1:
            return max(ap2 - (u * d1 + v * d2), 0.0)
    r2 = ap2  # the nearest of the three edges (or the corner a of a degenerate face)
    if l_ab > 0:
        t = min(max(d1 / l_ab, 0.0), 1.0)
        r2 = min(r2, ap2 - t * (2 * d1 - t * l_ab))
    if l_ac > 0:
        t = min(max(d2 / l_ac, 0.0), 1.0)
        r2 = min(r2, ap2 - t * (2 * d2 - t * l_ac))
    if l_bc > 0:
        bpbc = d2 - d1 - ab_ac + l_ab
        bp2 = ap2 - 2 * d1 + l_ab
        t = min(max(bpbc / l_bc, 0.0), 1.0)
        r2 = min(r2, bp2 - t * (2 * bpbc - t * l_bc))
    return max(r2, 0.0)


_NEAREST_JIT = []


def _nearest_jit():
    """The compiled :func:`_nearest_py`, or None without numba (compiled once, cached on disk)."""
    if not _NEAREST_JIT:
        try:
            import numba
        except ImportError:  # numba is optional: the numpy path is used instead
            _NEAREST_JIT.append(None)
        else:
            one = numba.njit(cache=True, nogil=True, inline="always")(_sqdist_one)
            # the loop calls the compiled scalar kernel: a copy of it that sees that one
            glb = dict(_nearest_py.__globals__, _sqdist_one=one)
            fn = type(_nearest_py)(_nearest_py.__code__, glb, "_nearest_py")
            _NEAREST_JIT.append(numba.njit(cache=True, nogil=True)(fn))
    return _NEAREST_JIT[0]


def _min_per_point(dist2, face, pi, fi, d2):
    """Lower ``dist2[pi]`` to ``d2`` pair by pair, recording the face ``fi`` that does it."""
    np.minimum.at(dist2, pi, d2)
    won = d2 == dist2[pi]
    face[pi[won]] = fi[won]


def _face_constants(tri) -> np.ndarray:
    """Per-face constants of :func:`_sqdist_pairs`, ``(13, F)``.

    Rows: a (3), ab (3), ac (3), |ab|^2, |ac|^2, ab.ac, |bc|^2.
    """
    a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    bc = ac - ab
    dot = np.einsum
    return np.ascontiguousarray(np.concatenate(
        [a.T, ab.T, ac.T, [dot("ij,ij->i", ab, ab), dot("ij,ij->i", ac, ac),
                           dot("ij,ij->i", ab, ac), dot("ij,ij->i", bc, bc)]]))


def _sqdist_pairs(points, pi, fi, consts, *, chunk=1 << 15):
    """Squared distances from ``points[pi]`` to faces ``fi``, pair by pair, ``(len(pi),)``.

    The fast path of the candidate search: the distance to the plane where
    the projection falls inside the triangle, else the least distance to its
    three edges, all from three dot products per pair and per-face constants
    (``consts`` of :func:`_face_constants`). Its rounding error is about
    1e-8 of the triangle's size, enough to pick the nearest candidate; the
    winner's distance is then recomputed by :func:`closest_point_on_triangles`.
    """
    out = np.empty(len(pi))
    pts = np.ascontiguousarray(points.T)
    for s in range(0, len(pi), chunk):  # cache-sized chunks
        f = fi[s:s + chunk]
        c = consts[:, f]
        ap = pts[:, pi[s:s + chunk]] - c[0:3]
        ab, ac = c[3:6], c[6:9]
        l_ab, l_ac, ab_ac, l_bc = c[9], c[10], c[11], c[12]
        ap2 = (ap * ap).sum(0)
        d1 = (ab * ap).sum(0)
        d2 = (ac * ap).sum(0)
        with np.errstate(divide="ignore", invalid="ignore"):
            # edges ab and ac: clamp the projection parameter to [0, 1]
            t = np.clip(d1 / l_ab, 0.0, 1.0)
            best = ap2 - t * (2 * d1 - t * l_ab)
            t = np.clip(d2 / l_ac, 0.0, 1.0)
            np.minimum(best, ap2 - t * (2 * d2 - t * l_ac), out=best)
            # edge bc, from b: bp = ap - ab, bc = ac - ab
            bpbc = d2 - d1 - ab_ac + l_ab
            bp2 = ap2 - 2 * d1 + l_ab
            t = np.clip(bpbc / l_bc, 0.0, 1.0)
            np.minimum(best, bp2 - t * (2 * bpbc - t * l_bc), out=best)
            # the face: barycentric coordinates of the projection onto the plane
            det = l_ab * l_ac - ab_ac * ab_ac
            u = (l_ac * d1 - ab_ac * d2) / det
            v = (l_ab * d2 - ab_ac * d1) / det
            inside = (u >= 0) & (v >= 0) & (u + v <= 1) & (det > 0)
            plane = ap2 - (u * d1 + v * d2)
        best = np.where(inside, plane, np.nan_to_num(best, nan=np.inf))
        out[s:s + chunk] = np.maximum(best, 0.0)
    return out


def _proxies(tri, nsub):
    """Centres of the sub-triangles of each triangle cut into ``nsub**2``, and their face.

    ``tri`` (F, 3, 3), ``nsub`` (F,) int. Returns ``(M, 3)`` centres and ``(M,)`` faces.
    """
    pts, owner = [], []
    for n in np.unique(nsub):  # one vectorised pass per subdivision level (few)
        f = np.flatnonzero(nsub == n)
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        up = (i + j <= n - 1)
        dn = (i + j <= n - 2)
        # barycentric (of corners b, c) of the centres of "up" and "down" sub-triangles
        bc = np.concatenate([np.stack([i[up] + 1 / 3, j[up] + 1 / 3], 1),
                             np.stack([i[dn] + 2 / 3, j[dn] + 2 / 3], 1)]) / n
        w = np.column_stack([1 - bc.sum(1), bc])  # (m, 3)
        pts.append(np.einsum("mk,fkd->fmd", w, tri[f]).reshape(-1, 3))
        owner.append(np.repeat(f, len(w)))
    return np.concatenate(pts), np.concatenate(owner)


def _covering_radius(tri) -> np.ndarray:
    """Largest distance from a point of each triangle (F, 3, 3) to its nearest corner, (F,).

    The circumradius for non-obtuse triangles, half the longest edge otherwise.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    la = np.linalg.norm(b - c, axis=1)
    lb = np.linalg.norm(c - a, axis=1)
    lc = np.linalg.norm(a - b, axis=1)
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    lmax = np.maximum(np.maximum(la, lb), lc)
    s2 = la**2 + lb**2 + lc**2
    obtuse = 2 * lmax**2 >= s2
    with np.errstate(divide="ignore", invalid="ignore"):
        R = la * lb * lc / (2 * area2)
    return np.where(obtuse | ~np.isfinite(R), lmax / 2, R)


def _lattice_samples(tri, nsub):
    """Points ``i/n a + j/n b + k/n c`` (i + j + k = n) of every triangle, and their face.

    ``tri`` (F, 3, 3), ``nsub`` (F,) int. Returns ``(M, 3)`` points and ``(M,)`` face indices.
    """
    pts, owner = [], []
    for n in np.unique(nsub):  # one vectorised pass per subdivision level (few)
        f = np.flatnonzero(nsub == n)
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        w = np.stack([i[keep], j[keep], n - i[keep] - j[keep]], axis=1) / n  # (m, 3)
        p = np.einsum("mk,fkd->fmd", w, tri[f]).reshape(-1, 3)
        pts.append(p)
        owner.append(np.repeat(f, len(w)))
    return np.concatenate(pts), np.concatenate(owner)
