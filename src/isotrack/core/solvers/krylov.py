"""One preconditioned conjugate-gradient loop for every solver and array module."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SolveInfo", "pcg_iterations", "host_dot"]


@dataclass
class SolveInfo:
    """What a solve did: method, iterations, final relative residual, convergence."""

    method: str
    iterations: int
    residual: float
    converged: bool


def host_dot(u, v) -> float:
    """Inner product of two host vectors without BLAS threads (which only contend here)."""
    return float(np.einsum("i,i->", u, v))


def pcg_iterations(matvec, precond, b, x, *, bnorm, rtol, maxiter, dot, project=None, r0=None):
    """Preconditioned conjugate gradients from ``x`` until ``||r|| <= rtol * bnorm``.

    Written against the operators given, so that host (numpy) and device
    (CuPy) vectors run the same loop.

    Parameters
    ----------
    matvec, precond : callables ``(n,) -> (n,)``
        The operator A and the preconditioner M ~ A^-1 (both symmetric).
    b, x : (n,) arrays
        Right-hand side and starting guess; ``x`` is updated in place.
    bnorm : float
        The norm the residual is measured against.
    rtol : float
    maxiter : int
    dot : callable ``(u, v) -> float``
    project : callable, optional
        Maps each search direction (deflation); default none.
    r0 : (n,) array, optional
        ``b - A x`` where the caller has it already (it is not written to).

    Returns
    -------
    x : (n,) array
    iterations : int
    """
    project = project or (lambda v: v)
    r = b - matvec(x) if r0 is None else r0.copy()
    it = 0
    res = np.sqrt(dot(r, r)) / bnorm
    if res > rtol:
        z = precond(r)
        p = project(z)
        if p is z:  # p is updated in place below: not the preconditioner's own array
            p = p.copy()
        rz = dot(r, z)
        step = r.copy()  # one work vector for the updates (the same floats as new arrays)
    while res > rtol and it < maxiter:
        Ap = matvec(p)
        pAp = dot(p, Ap)
        if pAp <= 0:
            break
        alpha = rz / pAp
        x += _scaled(p, alpha, step)
        r -= _scaled(Ap, alpha, step)
        it += 1
        res = np.sqrt(dot(r, r)) / bnorm
        if res <= rtol:
            break
        z = precond(r)
        rz_new = dot(r, z)
        p *= rz_new / rz  # p = project(z) + beta p, in place
        p += project(z)
        rz = rz_new
    return x, it


def _scaled(v, a, out):
    """``a * v`` written into ``out`` (a work vector: no new array at each iteration)."""
    return np.multiply(v, a, out=out)  # (CuPy's arrays take numpy's ufuncs too)
