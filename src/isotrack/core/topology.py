"""Strategies for particles at a change of topology (paper sections 3.2, 4.3 and 5.6).

When the topology of F_t = 0 changes, grad F_t vanishes somewhere on the
surface (section 3.2). The narrow band cuts a hole of radius ``eps_bar``
around such critical points (section 4.1), and a particle that lands in the
hole, or whose projection fails there (section 4.3), can no longer be
followed: it is *lost* (``alive`` False). :class:`~isotrack.Tracker` offers
three things to do with lost particles (``on_lost=``):

- ``"keep"``: freeze them at their last position (Fig. 18, left: the
  stranded particle "simply stops moving");
- ``"delete"``: remove them (positions NaN from then on), appropriate when
  two surfaces merge and surface area is permanently removed (5.6);
- ``"spring"`` (this module, :class:`SpringStrategy`): "maintain a simple
  mass-spring system, similar to [SS11], so that particles naturally
  gravitate back to their original surfaces" when the topology change is
  undone, and re-establish the original particle density, since particles
  clump under the far-from-rigid motion of a topology change (5.6, Fig. 18
  right).

The spring system. Springs are the edges of the seed mesh (``faces``) or,
without one, of the k-nearest-neighbour graph of the seeds; rest lengths are
the edge lengths among the seeds. After every integrator step the tracker
calls :meth:`SpringStrategy.apply`, which

1. relaxes positions toward the rest lengths by a few Jacobi sweeps of
   position-based springs (each spring's length error is split between its
   ends: all of it to a lost end when the other end is followed, half each
   otherwise; each particle moves by the mean over its springs). Lost
   particles move by ``stiffness`` of that. Followed particles move only if
   ``smoothing > 0`` (default 0), by that fraction, tangentially, and only
   apart along compressed springs between two followed particles: this
   evens out clumping without pulling against the AKVF (rigid motions keep
   every spring at rest, so nothing moves). On ``blobs-merge`` the AKVF
   keeps 64 seeds spread well (nearest-neighbour spacing min/median
   ~0.88 while merged), and smoothing did not improve it, hence the default;
2. projects the moved particles onto F_t = 0 (the projection of section
   4.3, with every step capped at ``max_step`` so that a particle near a
   critical point is not thrown away by a tiny gradient);
3. marks a lost particle as followed again where its projection is *good*:
   on a band simplex of the new frame, within a cell of the surface, with
   ``|grad F| > crit_rtol * median |grad F|`` over the band (away from
   critical points). A lost particle that is not yet good keeps its
   projection only where that halved its distance |F|/|grad F| at a regular
   point, and otherwise stays where the springs put it: near a critical
   point the projection only throws it about, while its neighbours carry it
   along, so that it returns to its own component when the topology change
   is undone. A followed particle keeps its smoothed position only where it
   is good, else its integrated one.

On ``blobs-merge`` (200^2, 51 frames, 40 seeds) the two particles stranded
at the merge are followed again from t = 0.74, just after the blobs separate,
each on its own blob, within 1e-10 of the surface at t = 1.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .integrate import project_to_surface

__all__ = ["SpringStrategy", "spring_edges"]


def spring_edges(seeds, *, faces=None, k: int = 8) -> np.ndarray:
    """Undirected springs ``(E, 2)`` int, ``i < j``, each once.

    From the edges of ``faces`` ``(F, m)`` (triangles m = 3, segments m = 2,
    any polygon: consecutive corners and the closing edge), else from the
    ``k`` nearest neighbours of every seed (symmetrised).

    Examples
    --------
    >>> spring_edges(np.zeros((3, 2)), faces=[[0, 1, 2]]).tolist()
    [[0, 1], [0, 2], [1, 2]]
    """
    seeds = np.asarray(seeds, dtype=float)
    P = len(seeds)
    if faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] < 2 or not np.issubdtype(f.dtype, np.integer):
            raise InputError(f"faces must be an (F, m) integer array with m >= 2, got "
                             f"shape {f.shape} of {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= P):
            raise InputError(f"faces refer to vertex {int(f.max() if f.max() >= P else f.min())}"
                             f" but there are {P} seeds")
        m = f.shape[1]
        pairs = [f[:, [a, (a + 1) % m]] for a in range(m if m > 2 else 1)]
        e = np.concatenate(pairs, axis=0)
    else:
        if P < 2:
            return np.zeros((0, 2), dtype=np.int64)
        from scipy.spatial import cKDTree

        kk = min(int(k), P - 1)
        _, nb = cKDTree(seeds).query(seeds, k=kk + 1)
        e = np.stack([np.repeat(np.arange(P), kk), nb[:, 1:].ravel()], axis=1)
    e = np.sort(e.astype(np.int64), axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


class SpringStrategy:
    """Mass-spring recovery of lost particles (``on_lost="spring"``, section 5.6).

    Parameters
    ----------
    seeds : (P, d) float array
        The particles' initial positions; they set the rest lengths.
    faces : (F, m) int array, optional
        The seed mesh; its edges are the springs. Default: a k-nearest-neighbour graph.
    k : int
        Neighbours per seed of the graph when there are no ``faces``.
    stiffness : float in (0, 1]
        Fraction of the spring correction applied to lost particles per sweep.
    smoothing : float in [0, 1]
        Fraction applied (tangentially) to followed particles per sweep, by
        springs between two followed particles only where they are
        compressed (clumping). The default 0 leaves followed particles exactly
        where the integrator put them, so the strategy changes nothing until
        a particle is lost.
    iterations : int
        Jacobi sweeps per call.
    crit_rtol : float
        A lost particle is followed again only where
        ``|grad F| > crit_rtol * median |grad F|`` over the band (the
        tracker's critical-point threshold).
    max_step : float, optional
        Longest projection step, in domain units; default two grid cells.

    Attributes
    ----------
    edges : (E, 2) int
    rest : (E,) float
        Rest lengths, in domain units.
    recovered : int
        How many times a lost particle was marked as followed again.

    Examples
    --------
    >>> from isotrack import Tracker, scenes
    >>> sc = scenes.get("blobs-merge", grid=120, frames=11)
    >>> res = Tracker(sc.levelset, sc.grid, on_lost="spring").track(sc.seeds(20))
    >>> bool(res.alive[-1].all())
    True
    """

    def __init__(self, seeds, *, faces=None, k: int = 8, stiffness: float = 1.0,
                 smoothing: float = 0.0, iterations: int = 10, crit_rtol: float = 1e-2,
                 max_step: float | None = None):
        seeds = np.asarray(seeds, dtype=float)
        if seeds.ndim != 2 or seeds.shape[1] not in (2, 3) or len(seeds) == 0:
            raise InputError(f"seeds must have shape (P, 2) or (P, 3) with P >= 1, "
                             f"got {seeds.shape}")
        if not np.all(np.isfinite(seeds)):
            raise InputError("seeds contain NaN or Inf")
        if int(k) < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        if not 0 < stiffness <= 1:
            raise ValueError(f"stiffness must lie in (0, 1], got {stiffness}")
        if not 0 <= smoothing <= 1:
            raise ValueError(f"smoothing must lie in [0, 1], got {smoothing}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be at least 1, got {iterations}")
        if max_step is not None and not max_step > 0:
            raise ValueError(f"max_step must be positive, got {max_step}")
        self.seeds = seeds
        self.edges = spring_edges(seeds, faces=faces, k=k)
        self.rest = np.linalg.norm(seeds[self.edges[:, 1]] - seeds[self.edges[:, 0]], axis=1)
        self.stiffness, self.smoothing = float(stiffness), float(smoothing)
        self.iterations, self.crit_rtol = int(iterations), float(crit_rtol)
        self.max_step = max_step
        P = len(seeds)
        self._degree = np.maximum(np.bincount(self.edges.ravel(), minlength=P), 1)
        self.recovered = 0

    # ------------------------------------------------------------ relaxation
    def relax(self, x, lost, normals=None) -> np.ndarray:
        """Jacobi sweeps of the springs (step 1 of the module docstring), ``(P, d)``.

        ``lost`` (P,) bool; ``normals`` (P, d) unit normals for the
        tangential motion of followed particles (None: unconstrained).
        """
        x = np.array(x, dtype=float)
        P, d = x.shape
        i, j = self.edges[:, 0], self.edges[:, 1]
        li, lj = lost[i].astype(float), lost[j].astype(float)
        share_i = 0.5 * (1.0 + li - lj)  # 1 to a lost end opposite a followed one
        share_j = 1.0 - share_i
        both_followed = ~lost[i] & ~lost[j]
        mobility = np.where(lost, self.stiffness, self.smoothing)[:, None] / self._degree[:, None]
        for _ in range(self.iterations):  # each sweep vectorised over all springs
            dx = x[j] - x[i]
            length = np.linalg.norm(dx, axis=1)
            c = (length - self.rest) / np.maximum(length, 1e-300)
            c = np.where(both_followed, np.minimum(c, 0.0), c)  # followed pairs: only push
            corr = c[:, None] * dx  # moves i toward j when stretched
            delta = np.zeros((P, d))
            np.add.at(delta, i, share_i[:, None] * corr)
            np.add.at(delta, j, -share_j[:, None] * corr)
            delta *= mobility
            if normals is not None:
                tang = ~lost
                dn = np.einsum("pd,pd->p", delta[tang], normals[tang])
                delta[tang] -= dn[:, None] * normals[tang]
            x += delta
        return x

    def _project(self, ls, x, t, max_step):
        """Projection onto F_t = 0 with capped steps; returns ``(x, |grad F|, |F|/|grad F|)``."""
        x = x.copy()
        for _ in range(4):
            xp, _ = project_to_surface(ls, x, t)
            step = xp - x
            n = np.linalg.norm(step, axis=1)
            scale = np.where(n > max_step, max_step / np.maximum(n, 1e-300), 1.0)
            ok = np.isfinite(step).all(axis=1)
            x[ok] += scale[ok, None] * step[ok]
        return self._distance(ls, x, t)

    @staticmethod
    def _distance(ls, x, t):
        """``(x, |grad F|, |F| / |grad F|)`` at points ``x``."""
        F = ls.values(x, t)
        gn = np.linalg.norm(ls.gradient(x, t), axis=1)
        dist = np.where(gn > 0, np.abs(F) / np.maximum(gn, 1e-300), np.inf)
        return x, gn, dist

    # ----------------------------------------------------------------- apply
    def apply(self, x, ok, ls, t: float, field):
        """Relax, project, and revive lost particles; returns ``(x (P, d), ok (P,) bool)``.

        Parameters
        ----------
        x : (P, d) float array
            Positions after the integrator step (lost particles where they were lost).
        ok : (P,) bool array
            Which particles are followed.
        ls : level-set sequence
        t : float
            Time of the new frame.
        field : VelocityField
            The new frame's field (its band decides who can be followed).
        """
        x = np.asarray(x, dtype=float)
        ok = np.asarray(ok, dtype=bool)
        lost = ~ok & np.isfinite(x).all(axis=1)
        if len(self.edges) == 0 or (not lost.any() and self.smoothing == 0):
            return x, ok
        grid = field.grid
        max_step = 2 * float(grid.spacing.max()) if self.max_step is None else self.max_step
        normals = None
        if self.smoothing > 0:
            g = ls.gradient(np.where(np.isfinite(x), x, 0.0), t)
            normals = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
        y = self.relax(np.where(np.isfinite(x), x, 0.0), lost, normals)
        moved = lost | (ok & np.any(y != x, axis=1))  # lost ones are always re-tried
        out_x, out_ok = x.copy(), ok.copy()
        if not moved.any():
            return out_x, out_ok
        idx = np.flatnonzero(moved)
        yi = y[idx]
        _, _, dist0 = self._distance(ls, yi, t)
        yp, gn, dist = self._project(ls, yi, t, max_step)
        inside = np.isfinite(yp).all(axis=1) & grid.contains(yp)
        in_band = np.zeros(len(idx), dtype=bool)
        in_band[inside] = field.contains(yp[inside])
        regular = inside & (gn > self.crit_rtol * np.median(np.linalg.norm(field.band.grad,
                                                                            axis=1)))
        good = regular & in_band & (dist <= float(grid.spacing.max()))
        was_lost = lost[idx]
        # lost: keep the projection where it made progress at a regular point (near a
        # critical point it only throws the particle about), else the springs' place;
        # followed: keep the smoothed position only where it is good
        take = np.where(was_lost, good | (regular & (dist < 0.5 * dist0)), good)
        stay = was_lost & ~take & grid.contains(yi)
        out_x[idx[take]] = yp[take]
        out_x[idx[stay]] = yi[stay]
        revive = was_lost & good
        out_ok[idx[revive]] = True
        self.recovered += int(revive.sum())
        return out_x, out_ok
