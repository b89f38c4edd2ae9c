"""Baseline velocity models, for comparison with the AKVF (paper sections 2 and 5.1, Fig. 6).

Both are per-point formulas evaluated at the band vertices of a frame; the
:class:`~isotrack.Tracker` (``method="stam-schmidt"`` or ``"normal"``) wraps
them in the same piecewise-linear :class:`~isotrack.VelocityField` and
integrates them with the same exponential integrator and projection, so a
comparison isolates the velocity model.

- ``"normal"``: the normal part alone (eq. 4/10), ``v = -F_t grad F / |grad F|^2``.
  It keeps F constant along trajectories (eq. 3) and has no tangential part.
- ``"stam-schmidt"``: Stam & Schmidt 2011, "On the velocity of an implicit
  surface" (ACM TOG 30(3)). Along a trajectory F stays constant *and* the
  unit normal stays constant: with ``g = grad F`` and ``H = D(grad F)``,

      d/dt g(x(t), t) = H v + grad F_t  parallel to g   and   g . v + F_t = 0,

  i.e. the bordered system ``[[H, -g], [g^T, 0]] [v; lambda] = [-grad F_t; -F_t]``.
  It recovers translations exactly but not rotations (the normal of a
  rotating shape does rotate). The closed form through ``H^-1`` fails for
  signed distance functions (``H g = 0``); the bordered system does not.
  Writing ``v = w + Z a`` with ``w`` the normal part and ``Z`` the tangent
  frame, the system is equivalent to the tangential block
  ``(Z^T H Z) a = -Z^T (grad F_t + H w)``, which :func:`stam_schmidt_velocity`
  solves for all vertices at once. Where that block is singular (flat
  pieces of the surface, where the normal does not pin down a tangential
  motion) it takes the least-squares minimum-norm ``a`` and reports the
  vertex as singular.

Second derivatives at grid vertices come from :func:`vertex_hessian` and
:func:`vertex_grad_dt`: centered differences of the gradient (and of
``F_t``) with a small step for analytic level sets, and centered differences
of the grid gradient field between neighbouring vertices for sampled ones.
"""

from __future__ import annotations

import numpy as np

from .killing import normal_component, tangent_basis
from .levelset import SampledLevelSet, central_differences

__all__ = [
    "BASELINES",
    "baseline_velocity",
    "normal_velocity",
    "stam_schmidt_velocity",
    "stam_schmidt_reference",
    "vertex_hessian",
    "vertex_grad_dt",
]

BASELINES = ("stam-schmidt", "normal")


# ------------------------------------------------------------------ kernels
def normal_velocity(grad, dt) -> np.ndarray:
    """The normal-only velocity ``-F_t grad F / |grad F|^2`` (eq. 10), ``(n, d)``.

    Parameters
    ----------
    grad : (n, d) float array
        grad F at the points (non-zero).
    dt : (n,) float array
        dF/dt at the points.

    Examples
    --------
    >>> normal_velocity(np.array([[2.0, 0.0]]), np.array([-1.0]))
    array([[0.5, 0. ]])
    """
    return normal_component(np.asarray(grad, float), np.asarray(dt, float))


def stam_schmidt_velocity(grad, hessian, grad_dt, dt, *, rcond: float = 1e-6,
                          length: float = 1.0):
    """Stam & Schmidt's velocity at each point, batched (see the module docstring).

    Parameters
    ----------
    grad : (n, d) float array
        g = grad F (non-zero).
    hessian : (n, d, d) float array
        ``[n, i, k] = d g_i / d x_k``.
    grad_dt : (n, d) float array
        grad (dF/dt).
    dt : (n,) float array
        dF/dt.
    rcond : float
        Singular values of the tangential block ``Z^T H Z`` at or below
        ``rcond * max(||H||_F, |g| / length)`` are treated as zero.
    length : float
        Length scale of the domain (domain units), e.g. the grid diameter:
        a tangential curvature below ``rcond / length`` counts as flat.

    Returns
    -------
    v : (n, d) float array
        The velocity; exact solution of the bordered system where it is
        regular, minimum-norm tangential part where it is singular.
    singular : (n,) bool array
        Where the tangential block was (numerically) singular.
    """
    g = np.asarray(grad, float)
    H = np.asarray(hessian, float)
    gdt = np.asarray(grad_dt, float)
    w = normal_component(g, np.asarray(dt, float))
    gnorm = np.linalg.norm(g, axis=1)
    Z = tangent_basis(g / gnorm[:, None])  # (n, d, d-1)
    B = np.einsum("nka,nkl,nlb->nab", Z, H, Z)  # tangential block Z^T H Z
    r = -np.einsum("nka,nk->na", Z, gdt + np.einsum("nkl,nl->nk", H, w))
    U, s, Vt = np.linalg.svd(B)
    scale = np.maximum(np.linalg.norm(H, axis=(1, 2)), gnorm / float(length))
    keep = s > rcond * scale[:, None]
    sinv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    a = np.einsum("nba,nb,ncb,nc->na", Vt, sinv, U, r)  # V diag(1/s) U^T r
    return w + np.einsum("nka,na->nk", Z, a), ~keep.all(axis=1)


def stam_schmidt_reference(grad, hessian, grad_dt, dt) -> np.ndarray:
    """Plain reference: the bordered ``(d+1) x (d+1)`` systems solved one by one.

    Only for regular points (raises ``numpy.linalg.LinAlgError`` otherwise);
    tests assert that :func:`stam_schmidt_velocity` agrees with it.
    """
    g, H = np.asarray(grad, float), np.asarray(hessian, float)
    n, d = g.shape
    out = np.empty((n, d))
    for i in range(n):  # reference path: obviously right, slow
        M = np.zeros((d + 1, d + 1))
        M[:d, :d], M[:d, d], M[d, :d] = H[i], -g[i], g[i]
        rhs = np.concatenate([-np.asarray(grad_dt[i], float), [-float(dt[i])]])
        out[i] = np.linalg.solve(M, rhs)[:d]
    return out


# ------------------------------------------------- derivatives at vertices
def _default_step(ls, grid, exact: bool) -> float:
    """Finite-difference step for derivatives of ``ls.gradient`` / ``ls.time_derivative``.

    A small fraction of a cell where the differenced quantity is exact; a
    larger one where it is itself a finite difference (to keep rounding
    noise, ~ machine eps / step^2, below the truncation error).
    """
    h = float(np.min(grid.spacing))
    return (1e-3 if exact else 1e-1) * h


def _grid_difference(fn, grid, index):
    """Centered differences of ``fn(flat_index) -> (n, ...)`` between grid neighbours.

    Returns ``(n, ..., d)``: the derivative along each axis, one-sided (first
    order) on the grid's faces, as in :func:`isotrack.core.levelset.fd_gradient_at`.
    """
    index = np.asarray(index)
    multi = np.unravel_index(index, grid.shape)
    cols = []
    for k in range(grid.dim):  # d differences, each vectorised over all vertices
        i = multi[k]
        ip = np.minimum(i + 1, grid.shape[k] - 1)
        im = np.maximum(i - 1, 0)
        s = int(grid.strides[k])
        span = (ip - im) * grid.spacing[k]
        diff = fn(index + (ip - i) * s) - fn(index + (im - i) * s)
        cols.append(diff / span.reshape((-1,) + (1,) * (diff.ndim - 1)))
    return np.stack(cols, axis=-1)


def _sampled(ls, grid) -> bool:
    return isinstance(ls, SampledLevelSet) and grid == ls.grid


def vertex_hessian(ls, grid, t: float, index, *, step: float | None = None) -> np.ndarray:
    """Derivative of grad F_t at flat grid vertices ``index``, ``(n, d, d)``.

    ``[n, i, k] = d (grad F)_i / d x_k``. Sampled sequences (on ``grid``):
    centered differences between neighbouring vertices of the gradient field
    the tracker uses (exact gradients where stored, else finite differences),
    interpolated linearly in time. Analytic ones: centered differences of
    ``ls.gradient`` with ``step`` (domain units; default: 1e-3 of a cell for
    an exact gradient, 1e-1 of a cell for a finite-difference one).

    Examples
    --------
    >>> from isotrack import AnalyticLevelSet, Grid
    >>> ls = AnalyticLevelSet(lambda x, t: (x**2).sum(1), 2, grad=lambda x, t: 2 * x)
    >>> vertex_hessian(ls, Grid((3, 3)), 0.0, [4]).round(8)
    array([[[2., 0.],
            [0., 2.]]])
    """
    return _vertex_difference(ls, grid, t, index, step, "_frame_gradient_at", "gradient",
                              "_grad")


def vertex_grad_dt(ls, grid, t: float, index, *, step: float | None = None) -> np.ndarray:
    """grad (dF_t/dt) at flat grid vertices ``index``, ``(n, d)``.

    Sampled sequences: centered differences between neighbouring vertices of
    the time derivative the tracker uses; analytic ones: centered
    differences of ``ls.time_derivative`` with ``step`` (as in :func:`vertex_hessian`).
    """
    return _vertex_difference(ls, grid, t, index, step, "_frame_dt_at", "time_derivative", "_dt")


def _vertex_difference(ls, grid, t, index, step, frame_method, method, exact_attr):
    """Spatial derivative at vertices of the quantity ``ls.<method>`` (see the two above).

    Sampled sequences difference the per-frame ``ls.<frame_method>`` between
    neighbouring vertices, interpolated in time; analytic ones difference
    ``ls.<method>`` with ``step`` (finer where ``ls.<exact_attr>`` is given).
    """
    index = np.asarray(index)
    if _sampled(ls, grid):
        at = getattr(ls, frame_method)

        def value(idx):
            return sum(w * at(k, idx) for k, w in ls._bracket(t))

        return _grid_difference(value, grid, index)
    h = step if step is not None else _default_step(ls, grid,
                                                    getattr(ls, exact_attr, None) is not None)
    return central_differences(getattr(ls, method), grid.points(index), t, h)


# -------------------------------------------------------------- the model
def baseline_velocity(method: str, ls, grid, t: float, band, *, rcond: float = 1e-6,
                      return_info: bool = False):
    """A baseline's velocities at the band vertices ``band.points``, ``(nv, d)``.

    Parameters
    ----------
    method : {"stam-schmidt", "normal"}
    ls : AnalyticLevelSet or SampledLevelSet
    grid : Grid
    t : float
    band : Band
        ``band.grad`` and ``band.dt`` are grad F and F_t at its vertices.
    rcond : float
        Relative cutoff of the tangential block (see :func:`stam_schmidt_velocity`).
    return_info : bool
        Also return a dict ``{"method", "vertices", "singular"}``: the number
        of band vertices and of those where Stam & Schmidt's tangential block
        was singular (always 0 for "normal").

    Examples
    --------
    >>> from isotrack import scenes, Tracker
    >>> sc = scenes.get("ellipse-translate", grid=40, frames=3)
    >>> band = Tracker(sc.levelset, sc.grid, eps=0.1).band(0.0)
    >>> V, info = baseline_velocity("stam-schmidt", sc.levelset, sc.grid, 0.0, band,
    ...                             return_info=True)
    >>> bool(np.allclose(V, [0.12, 0.08], atol=1e-6)), info["singular"]
    (True, 0)
    """
    if method not in BASELINES:
        raise ValueError(f"method must be one of {BASELINES}, got {method!r}")
    singular = 0
    if method == "normal":
        V = normal_velocity(band.grad, band.dt)
    else:
        H = vertex_hessian(ls, grid, t, band.vertices)
        gdt = vertex_grad_dt(ls, grid, t, band.vertices)
        V, sing = stam_schmidt_velocity(band.grad, H, gdt, band.dt, rcond=rcond,
                                        length=grid.diameter)
        singular = int(sing.sum())
    if return_info:
        return V, {"method": method, "vertices": int(len(V)), "singular": singular}
    return V
