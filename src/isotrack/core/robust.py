"""A robust normal constraint: iteratively reweighted least squares against the Killing energy.

The paper imposes the normal part of the field, ``n . V = s`` with the data's
normal speed ``s = -F_t / |grad F|`` (eq. 10), exactly at every band vertex.
On sampled data (a mesh's signed distance, a solver's advected or
re-distanced frames) a few vertices carry wrong normal speeds (a gradient
across a kink of the distance function, a re-distancing that moved values
off the surface) and many carry small noise; the hard constraint passes the
error of each onto the tangential part of the whole field.

Here the constraint is a penalty weighed per vertex (Holland & Welsch 1977):

    min_V  V^T K V + mu sum_i m_i w_i (n_i . V_i - s_i)^2

with ``m_i`` the lumped mass, ``mu = 4 / L^2`` (smoothing length ``L``) and
weights ``w_i`` from Tukey's biweight of the residuals ``r_i = n_i . V_i - s_i``
scaled by a robust spread (1.4826 times their median absolute value, never
below ``NOISE_FLOOR`` of the RMS speed, so data exact to round-off keep weight
one): ``w = (1 - (r / (c sigma))^2)^2`` for ``|r| < c sigma``, else 0, with
``c = TUKEY_C``. The weights are updated ``iterations`` times, each solve
warm-started from the last; once the weights change by less than
``SETTLED`` the next solve is the last. A rigid motion satisfies every constraint and
has zero Killing energy whatever the weights, so exact rigid data are still
reproduced exactly; a rigid motion seen through a band where a tenth of the
vertices are wrong comes out rigid, since those vertices' residuals are
large and their weights fall to zero.

What is left of the error on rigid motions seen through sampled values (measured; mean
final error over the shape's size, ``benchmarks/real_data.py``): on the MacCormack-
advected ellipse (200^2, 26 frames) the field at the surface is 3-4e-3 of the speed off,
almost all tangentially, because the normal speeds said the shape turned 2.3e-3 too
slowly: the three-frame time difference of the values
(:class:`~isotrack.core.levelset.SampledLevelSet` now takes five frames where they are
smooth in time; 0.133 % -> 0.047 %). Re-distanced every frame, the data's own surface
lags: the rotation that best maps the first surface onto the last frame's falls 4.9e-3
rad short, so that following the data's surface exactly ends 0.19 % off on the ellipse,
which the surface floor (a normal distance) does not see. On the ellipsoid re-distanced
at 64^3 the normals are 8-10 % off in angle, and a rotation fitted to normal speeds
through noisy normals comes out short (errors in variables: 4 % a frame, 2 % with exact
normals). Averaging the constraint's normals over each vertex's stencil on its own side
of any kink (:func:`smoothed_normals`) helps there (1.69 % -> 1.26 %, the advected
ellipse 0.047 % -> 0.024 %) but not by default: the advected ellipsoid loses (0.14 % ->
0.24 %) and make-scene's values-only rotating ellipsoid at 75^3 ends three times farther
off (1.05e-3 -> 3.6e-3). Tried and left: Tukey's constant 2 or 1.5 (the advected cases
gain, Spot at 64^3 loses 0.12 % -> 0.16 % / 0.21 %; at 1.5 the Wasserstein barycenter
and the 2D curvature flow end 2.8 and 1.8 times farther off); 4.685 (the re-distanced
ellipse and ellipsoid end 2.2 % and 13 % off); a smoothing length of 32 cells (the re-
distanced ellipsoid 1.7 % -> 4.1 %); least-squares slopes over 5-9 frames (the
rotation's curvature error grows with the window, and one-sided fits at the ends are
noisy: 8-22 % on the re-distanced ellipse, 0.74 % with three frames); normal speeds
measured as the surface's displacement along the normal (root finding on each frame's
interpolant: a third less noise at 64^3, the same short rotation).

Where the re-distanced ellipse's rotation is lost (200^2, 26 frames; 0.987 of it
tracked, 0.9951 in the data's surfaces): in the normals' directions. Exact directions
with the data's |grad F| and speeds track 0.994 of it (0.25 % of the size), exact
gradients 0.996 (0.17 %). The directions' error (0.02-0.03 rad) is smooth and locked to
the grid, not noise: their fourth differences give a noise variance of 2e-6 rad^2, where
an errors-in-variables correction of the penalty (the noise covariance taken out of its
normal blocks) needs 5e-5 to 2e-4 to give the rotation back, so that correction would be
a fitted constant. Matching the frames instead of differencing them (Gauss-Newton on
``F_k+1(x+) = F_k-1(x-)``, ``x+-`` the field's rigid flow from x over a frame) sees
the data's own rotation in a rigid fit (0.9948, against 0.9906 for the fit to normal
speeds), but used as the field's data (one or two more solves a frame) or for its rigid
part it helps the re-distanced sequences (ellipse 0.49 % -> 0.37 % / 0.26 %,
ellipsoid 1.50 % -> 1.00 % / 0.80 %) and mostly hurts the advected ones (ellipsoid
0.13 % -> 0.21 % / 0.24 %, Zalesak 0.33 % -> 0.38 % / 0.42 %, the ellipse 0.034 % ->
0.046 % / 0.026 %; cubic interpolation does not change that).

:func:`penalty_matrix` is the block-diagonal penalty, :func:`tukey_weights`
the weights; :func:`robust_weights_reference` is the plain loop kept beside
the vectorised weights for the tests.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ._util import row_norms

__all__ = ["TUKEY_C", "NOISE_FLOOR", "penalty_matrix", "Penalised", "tukey_weights",
           "smoothed_normals",
           "robust_weights_reference", "robust_solve", "speed_noise", "DISCREPANCY",
           "HARD_ABOVE", "REL_HARD", "SETTLED", "EARLY_HARD", "SPEED_NOISE_FLOOR",
           "HIGHER_ORDER_GAIN", "rigid_consistency", "RigidFit"]

#: Tukey's constant, in robust standard deviations (4.685 gives 95 % efficiency under
#: Gaussian noise; 3 rejects more readily the medial-axis vertices, whose errors are
#: large but in a tenth of the band).
TUKEY_C = 3.0
#: The residuals' spread never counts as below this fraction of the RMS normal speed:
#: residuals at round-off never lose weight.
NOISE_FLOOR = 1e-3
#: The speeds' noise level (:func:`speed_noise`) never counts as below this fraction of
#: their RMS: piecewise-linear speeds (a polygon's or a mesh's flat sides turning) differ
#: from their neighbours' mean by zero at most vertices, and a median of zero called data
#: with a tenth of the vertices wrong (a square's diagonals, its corners) clean, so that the
#: exact constraint took them all (the sampled rotating square, Fig. 15, at 200^2: 11.5 %,
#: 0.57 % and 6.0 % of the size at 26, 51 and 101 frames; with this floor 0.021 %, 0.010 %,
#: 0.0054 %; the same at 1e-2, at 1e-3 still 11.5 % at 26 frames).
SPEED_NOISE_FLOOR = 3e-3
#: Discrepancy principle: the smoothing length halves while the weighted RMS normal residual
#: exceeds this multiple of the speeds' noise level.
DISCREPANCY = 3.0
#: Weights that change by at most this much from one solve to the next have settled:
#: the next solve is the last (a reweighting more would change the field by less than
#: the rough solves' tolerance).
SETTLED = 0.02
#: Residuals above this multiple of the noise (or above DISCREPANCY after every halving):
#: the data are clean and the motion far from rigid; the paper's exact constraint is right.
HARD_ABOVE = 10.0
#: The coarse solution's inlier residual (the two-level solver's first step, before any
#: iteration) above this multiple of ``HARD_ABOVE`` times the noise: the exact constraint
#: without a rough solve (a shear frame's coarse and converged residuals differ by at most
#: 1.5x; a rigid frame's are 0.1 times the noise).
EARLY_HARD = 2.0
#: An inlier residual above this fraction of the RMS normal speed after the last solve: the
#: motion is far from what a smoothed field can follow (a shear, a squash, a curvature flow,
#: measured 0.31-0.81; rigid motions seen through noisy or kinked data 0.002-0.10), and the
#: exact constraint is right.
REL_HARD = 0.15


def penalty_matrix(normals: np.ndarray, weights: np.ndarray) -> sp.csr_matrix:
    """Block-diagonal ``diag(weights_i n_i n_i^T)``, ``(nv d, nv d)``; unknown ``i*d + s``.

    Parameters
    ----------
    normals : (nv, d) unit normals
    weights : (nv,) non-negative weights (``mu m_i w_i``)
    """
    return _block_diagonal_matrix(weights[:, None, None] * np.einsum("nk,nl->nkl", normals,
                                                                     normals))


def _block_diagonal_matrix(blocks) -> sp.csr_matrix:
    """CSR of the block diagonal of ``blocks`` (nv, d, d)."""
    nv, d, _ = blocks.shape
    indptr = np.arange(0, nv * d * d + 1, d, dtype=np.int64)
    cols = (np.arange(nv)[:, None, None] * d + np.arange(d)[None, None, :])
    cols = np.broadcast_to(cols, (nv, d, d)).reshape(-1)
    P = sp.csr_matrix((blocks.reshape(-1), cols, indptr), shape=(nv * d, nv * d))
    P.has_sorted_indices = True
    return P


class Penalised:
    """``K + diag(weights_i n_i n_i^T)`` for many weights, written into K's own blocks.

    Where K has d x d block rows (scipy BSR, or CSR in the block layout of
    the Killing system: :func:`isotrack.core.solvers.block_rows_of`), the
    penalty goes into a copy of K's blocks made once: each reweighting
    rewrites the ``nv`` diagonal blocks only, and the matrix stays in block
    rows for the solver's compiled products, smoother and Galerkin product (a
    sparse sum would cost a pass over K and, in scipy, drop K's explicit
    zeros and with them the block layout).

    K with shared blocks (:class:`isotrack.core.solvers.blocks.SharedBlocks`, the
    tracker's) holds each vertex's diagonal block in a table row of its own: the
    penalty is written there, and the matrix returned has K's shared blocks.

    Each call returns *the same* matrix (scipy BSR, or shared blocks), rewritten:
    a matrix from an earlier call is not kept (a preconditioner built from it
    then applies the latest matrix in its residuals; built from larger weights,
    it stays symmetric positive definite). Where K has no block rows, each call
    returns a new matrix, scipy's sum. ``overwrite=True``: K's own blocks (or
    table) are rewritten instead of a copy (K is then the penalised matrix:
    460 MB saved at 256^3 for a BSR K, 32 MB for shared blocks).
    """

    def __init__(self, K, normals, *, overwrite=False):
        from .solvers.blocks import BlockOperator, SharedBlocks, block_rows_of

        self.K = K
        self.normals = np.ascontiguousarray(normals, dtype=float)
        nv, d = normals.shape
        self.A = None
        self._blocks = None  # K's own blocks, where the penalty is written into them
        if isinstance(K, SharedBlocks):  # the diagonal blocks are the table's own rows
            self.A = K if overwrite else K.with_table(K.blocks.copy())
            self._target = self.A.blocks  # where each reweighting writes
            self.own = K.diagonal_index
            self.kblocks = K.blocks[self.own]
            self._blocks = K.blocks if overwrite else None
            return
        rows = block_rows_of(K, d)
        if rows is None:  # a sparse sum each call, of these outer products
            self.nn = np.einsum("nk,nl->nkl", self.normals, self.normals)
            return
        bptr, bind, blocks = rows
        own_blocks = overwrite and getattr(K, "format", None) == "bsr"  # K's own, rewritten
        self.A = sp.bsr_matrix((blocks if own_blocks else blocks.copy(), bind, bptr),
                               shape=K.shape)
        self._target = self.A.data
        self.own = BlockOperator(rows, K.shape).own
        self.kblocks = blocks[self.own]
        self._blocks = blocks if own_blocks else None  # K's own, to be put back

    def restore(self):
        """Put K's own diagonal blocks back where ``overwrite=True`` wrote the penalty in."""
        if self._blocks is not None:
            self._blocks[self.own] = self.kblocks

    def __call__(self, weights):
        """The penalised matrix for weights ``(nv,)`` (``mu m_i w_i``)."""
        if self.A is None:
            return (self.K + _block_diagonal_matrix(weights[:, None, None] * self.nn)).tocsr()
        from ._kernels import penalised_diagonal

        penalised_diagonal(self._target, self.own, self.kblocks, self.normals, weights)
        return self.A


def tukey_weights(residual: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Tukey biweights ``(nv,)`` of the normal residuals (see module docstring)."""
    r = np.asarray(residual, dtype=float)
    rms = np.sqrt(np.mean(np.asarray(speed, dtype=float) ** 2))
    sigma = max(1.4826 * float(np.median(np.abs(r))), NOISE_FLOOR * rms, 1e-300)
    u = r / (TUKEY_C * sigma)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


def robust_weights_reference(residual, speed) -> np.ndarray:
    """Plain-Python reference of :func:`tukey_weights` (one vertex at a time)."""
    r = [float(v) for v in residual]
    rms = (sum(float(s) ** 2 for s in speed) / len(r)) ** 0.5
    med = sorted(abs(v) for v in r)
    n = len(med)
    m = med[n // 2] if n % 2 else 0.5 * (med[n // 2 - 1] + med[n // 2])
    sigma = max(1.4826 * m, NOISE_FLOOR * rms, 1e-300)
    out = []
    for v in r:
        u = v / (TUKEY_C * sigma)
        out.append((1.0 - u * u) ** 2 if abs(u) < 1.0 else 0.0)
    return np.array(out)


#: Neighbours whose unit normals' dot product with a vertex's is below this lie across a
#: kink and stay out of its smoothed normal (noise turns normals by 0.1 rad at most).
SAME_SHEET = 0.9


def smoothed_normals(normals: np.ndarray, nbr: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Unit normals ``(nv, d)`` averaged over each vertex's stencil in the band (itself included).

    Finite-difference normals of re-distanced values are 8-10 % off in angle at 64^3,
    and a motion fitted to normal speeds through noisy normals comes out short (errors
    in variables: the fitted rotation of the re-distanced ellipsoid is 4 % slow a frame
    with its own normals, 2 % with exact ones). The mean over a symmetric stencil keeps
    a smooth normal field to O(h^2 kappa^2); across the band (the missing neighbours at
    its edges) an SDF's normals do not change.

    Not used by default (measured, the robust constraint with these normals against the
    data's own): the re-distanced ellipsoid gains (1.69 % -> 1.26 % of the size at 64^3)
    and the re-distanced ellipse (0.53 % -> 0.39 %), but the advected ellipsoid loses
    (0.14 % -> 0.24 %) and make-scene's rotating ellipsoid, values only, ends three
    times farther off (75^3, 51 frames: 1.05e-3 -> 3.6e-3): the averaged normals of a
    curved level set that is not a distance are biased. A default would need a test
    that tells noise from curvature (the deviation from the stencil mean falls as h^2
    for a smooth field, not for noise).
    """
    other = normals[np.maximum(nbr, 0)]  # (nv, n_off, d)
    # only neighbours on the same sheet: across a kink (a medial axis) normals disagree
    same = present & (np.einsum("nkd,nd->nk", other, normals) > SAME_SHEET)
    total = np.where(same[:, :, None], other, 0.0).sum(axis=1)
    size = np.linalg.norm(total, axis=1)
    return np.where(size[:, None] > 1e-12, total / np.maximum(size, 1e-300)[:, None], normals)


#: A sequence's gradients are of fourth order (:func:`isotrack.core.levelset.fd_gradient_at`)
#: where the median over a few frames of their normals' misfit to the best rigid motion of
#: the normal speeds (:func:`rigid_consistency`), over the centred gradient's, is below this
#: (``Tracker.sequence_gradient_order``). Measured medians (five frames): 0.77-0.85 on a
#: mesh's exact signed distance (Spot at 64^3), 0.85-0.90 on the bunny's at 64^3 and 96^3;
#: 0.05-0.13 on make-scene's rotating ellipsoid and ellipse with 51 frames, 0.71-0.93 with
#: 26 (at 48^3-75^3 the time differences' error dominates both misfits, and fourth order
#: still ends 2-5 times closer); 1.0 where nothing tells the two apart: a shear (no rigid
#: motion), frames 0.31 rad apart (11 frames; the two orders end 6.3 % and 6.7 % off at
#: 40^3); 1.07-5.2 on solver output (advected, re-distanced), whose values carry the
#: scheme's own second-order error, which its centred normals match.
HIGHER_ORDER_GAIN = 0.97


def rigid_consistency(points: np.ndarray, grad: np.ndarray, dt: np.ndarray, *,
                      rms: bool = False) -> float:
    """Median misfit of the normal speeds ``-F_t / |grad F|`` to the best rigid motion.

    ``points`` (nv, d) (centred, for conditioning), ``grad`` (nv, d), ``dt`` (nv,).
    The rigid motion ``V = omega x + u`` (d (d + 1) / 2 parameters) is fitted to
    ``n_i . V(x_i) = s_i`` by least squares over the band; returns the median
    ``|n_i . V(x_i) - s_i|`` over the RMS speed. Two gradients of the same values
    compare by it: the time differences see the motion exactly, the gradient the
    shape only to its truncation error, and the one whose normals agree better
    with a rigid motion is the truer (rigid motions are what the data most often
    hold; on a far from rigid motion the two misfits come out alike). ``rms``: the
    RMS misfit instead of the median, as the least-squares penalty of the solve
    weighs it (a grid-locked error of the directions is spread over every vertex;
    the median sees it less).
    """
    return RigidFit(points, grad).misfit(dt, rms=rms)


class RigidFit:
    """:func:`rigid_consistency`'s least-squares problem for one set of points and
    gradients, built once and fitted to several time derivatives (the same floats).

    ``Tracker.sequence_gradient_order`` fits the speeds of three and five frames to the
    same normals: at 256^3 (450k vertices) building the problem (the normals, ``x cross
    n``) is most of a fit's 70 ms.
    """

    def __init__(self, points: np.ndarray, grad: np.ndarray):
        gnorm = row_norms(grad)
        ok = gnorm > 0
        self.valid = int(ok.sum()) >= 8
        if not self.valid:
            return
        self.ok = None if ok.all() else ok  # every gradient non-zero: no copies
        if self.ok is not None:
            grad, points, gnorm = grad[ok], points[ok], gnorm[ok]
        n = grad / gnorm[:, None]
        self.gnorm = gnorm
        A = np.empty((len(n), 6 if n.shape[1] == 3 else 3))
        if n.shape[1] == 3:
            A[:, :3] = np.cross(points, n)  # omega . (x cross n) + u . n
        else:
            A[:, 0] = points[:, 0] * n[:, 1] - points[:, 1] * n[:, 0]
        A[:, -n.shape[1]:] = n
        self.A, self.normal_matrix = A, A.T @ A

    def misfit(self, dt: np.ndarray, *, rms: bool = False) -> float:
        """:func:`rigid_consistency` of the time derivatives ``dt`` (nv,)."""
        if not self.valid:
            return np.inf
        s = -(dt if self.ok is None else dt[self.ok]) / self.gnorm
        A = self.A
        p = np.linalg.lstsq(self.normal_matrix, A.T @ s, rcond=1e-12)[0]
        scale = float(np.sqrt(np.mean(s**2)))
        if scale == 0:
            return 0.0
        r = A @ p - s
        return float(np.sqrt(np.mean(r**2)) if rms else np.median(np.abs(r))) / scale


def speed_noise(speed: np.ndarray, nbr: np.ndarray, present: np.ndarray) -> float:
    """Robust noise level of the normal speeds: their spread about their neighbours' mean.

    ``speed`` (nv,), ``nbr``/``present`` (nv, n_off) the band's vertex graph
    (offset 0 included, skipped). A smooth speed differs from the mean of a
    symmetric stencil by O(h^2); noise by its own size. Returns
    ``1.4826 median |s_i - mean_j s_j| sqrt(k / (k + 1))``, and never less than
    ``SPEED_NOISE_FLOOR`` times the RMS speed.
    """
    from ._kernels import neighbour_sums

    k, total = neighbour_sums(speed, nbr, present)  # one compiled pass, numpy's floats
    ok = k > 0
    dev = speed[ok] - total[ok] / k[ok]
    floor = SPEED_NOISE_FLOOR * float(np.sqrt(np.mean(speed**2))) if len(speed) else 0.0
    if not len(dev):
        return floor
    kk = k[ok]
    return max(float(1.4826 * np.median(np.abs(dev) * np.sqrt(kk / (kk + 1.0)))), floor)


def _gave_up(penalised, info, w):
    """robust_solve's None: K as it was (:meth:`Penalised.restore`)."""
    penalised.restore()
    return None, info, w


def robust_solve(K, normals, speed, mass, mu, solve_one, *, iterations=3, rough_rtol=None,
                 noise=None, halvings=4, first=None, overwrite=False, shortened=None):
    """Minimise the weighted energy of the module docstring by iteratively reweighted solves.

    Parameters
    ----------
    K : (nv d, nv d) sparse stiffness (unknown ``i*d + s``)
    normals : (nv, d) unit normals
    speed : (nv,) normal speeds ``s = -F_t / |grad F|``
    mass : (nv,) lumped masses
    mu : float
        Penalty, ``4 / L^2`` for a smoothing length ``L``.
    solve_one : callable ``(A, rhs, x0, rtol) -> (x, info)``; ``rtol`` None: the caller's
    rough_rtol : float, optional
        Tolerance of the solves before the last (the weights need only rough
        residuals); default None, every solve at the caller's tolerance.
    noise : float, optional
        Noise level of the speeds (:func:`speed_noise`). Given, the smoothing
        length is halved (``mu`` times 4, at most ``halvings`` times) while
        the weighted RMS residual exceeds ``DISCREPANCY`` times it: the field
        follows what the data resolve beyond their noise (Morozov's
        discrepancy principle), so smooth non-rigid motions keep their normal
        speeds while noisy rigid ones are smoothed. Residuals above
        ``HARD_ABOVE`` times the noise give up at once (None), and so does a
        last residual above ``REL_HARD`` times the RMS speed.
    iterations : int
        Reweighting steps after the first (unweighted) solve; 0 gives the plain
        least-squares penalty.
    overwrite : bool
        Write the penalty into K itself (:class:`Penalised`): K is not kept where a
        field is returned, and is put back as it was where None is (for the exact
        constraint, which reads its reduced system from K).
    first : callable ``(A, rhs) -> x``, optional
        A cheap first solution (the two-level solver's coarse one). Given with
        ``noise``, its inlier residual above ``EARLY_HARD * HARD_ABOVE`` times
        the noise gives up before any solve (None), and it starts the first.
    shortened : callable ``() -> None``, optional
        Called where the smoothing length is halved, before the next solve: its
        matrix's penalty is then 4 times that of the solves before, and a
        preconditioner built for them is far from it (the caller's ``solve_one``
        may build its own again).

    Returns
    -------
    V : (nv, d) the field at the band vertices, or None where the residual stays
        above ``HARD_ABOVE`` (or ``DISCREPANCY`` after every halving) times the
        noise: clean data, for the exact constraint
    info : the last solve's info
    weights : (nv,) the final Tukey weights
    """
    nv, d = normals.shape
    w = np.ones(nv)
    x = None
    penalised = Penalised(K, normals, overwrite=overwrite)
    it, left = 0, int(halvings) if noise is not None else 0

    def inliers(x):  # residuals, next weights, the inliers' RMS residual (None: no noise)
        r = np.einsum("nd,nd->n", x.reshape(nv, d), normals) - speed
        w = tukey_weights(r, speed)
        if noise is None:
            return r, w, None
        wm = w * mass  # the inliers' residual: outliers do not count against L
        return r, w, np.sqrt(np.sum(wm * r * r) / max(np.sum(wm), 1e-300))

    info = None
    if left and first is not None:  # a cheap first solution: far beyond the noise, the
        rhs = ((mu * mass * speed)[:, None] * normals).ravel()  # exact constraint at once
        x = first(penalised(mu * mass), rhs)
        if inliers(x)[2] > EARLY_HARD * HARD_ABOVE * noise:
            return _gave_up(penalised, info, w)
    while True:
        rhs = ((mu * mass * w * speed)[:, None] * normals).ravel()
        A = penalised(mu * mass * w)
        last = it >= iterations
        x, info = solve_one(A, rhs, x, None if last else rough_rtol)
        used = w
        r, w, rho = inliers(x)  # w: the next solve's weights
        if left and rho is not None:
            if rho > HARD_ABOVE * noise or (rho > DISCREPANCY * noise and not left - 1):
                # clean data, resolved far beyond their noise: the exact constraint
                return _gave_up(penalised, info, w)
            if rho > DISCREPANCY * noise:  # smoothing more than the noise: shorten L
                mu *= 4.0
                left -= 1
                if shortened is not None:
                    shortened()
                it = min(it, iterations - 1) + 1  # at least one more (reweighted) solve
                continue
        if last:  # the inliers' residual against the speeds themselves
            if rho is not None and rho > REL_HARD * np.sqrt(np.mean(speed**2)):
                return _gave_up(penalised, info, w)  # no near-rigid field fits: non-rigid
            break
        it += 1
        if it < iterations and np.max(np.abs(w - used)) <= SETTLED:
            it = iterations  # the weights have settled: the next solve is the last
    return x.reshape(nv, d), info, w
