"""Spin kept through (nearly) symmetric frames: before (least norm) and after (continuity).

    python benchmarks/spin_through_symmetry.py [--repeat 3] [--only ellipse,spheroid,bar]
    python benchmarks/spin_through_symmetry.py --cost
    python benchmarks/spin_through_symmetry.py --frames [--grid 60 --n-frames 26]

``--frames``: where ``bar-spin``'s spin goes, frame by frame (hard constraint, the
scene's default): the visibility ``s`` of its least visible Killing direction K (unit
RMS velocity), its cosine with the true spin (in the Killing fields' metric), the
coefficient along K of the frame's rigid part relative to the true spin's ("seen", a
fraction of the spin where the cosine is near 1), the same from a rigid fit of the
field's normal part alone ("normal": the data's own, least squares over the six
Killing fields' normal parts), and the frame's response to a unit
spin along K in two forms: with data ``n . K`` (a Killing field's own normal part:
the solve returns K, response 1 to the solver's tolerance) and with the data that F
itself gives for that spin, the directional derivative of F along K by a central
difference (step 1e-5) against the finite-difference gradient (what the frame sees
of a spin: at the joints' creases the two disagree, and the least-energy field gives
up part of the spin).

``--cost``: what the continuity costs, per frame: ``Tracker.field`` with and
without the per-frame summary, timed in pairs frame by frame (two passes over
the frames; the median of the paired differences), and the second pass
(:func:`isotrack.core.continuity.carry_stream` over the fields; median of three).

For each spin scene, tracks seeds with ``temporal_symmetry=False`` (the
paper's least-norm fields) and ``True`` and prints: the tracked points' total
rotation about the spin axis relative to the truth's, their angular velocity
over the two steps around the round frame relative to the truth's (bar: the
rotation over the straight phase), the largest distance to the truth over the
sequence (/ shape size), and the time per frame (median of ``--repeat`` runs,
each a whole ``track``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from isotrack import Tracker, scenes
from isotrack.scenes.affine import AXIS
from isotrack.scenes.spin import BAR_STRAIGHT_UNTIL, ROUND_AT

X = np.array([1.0, 0.0, 0.0])
CASES = {  # key: (scene, grid, frames, spin axis (None: 2D), seeds, Tracker options)
    "ellipse": ("ellipse-spin-round", 128, 51, None, 60, {}),
    "spheroid": ("ellipsoid-spin-spheroid", 48, 51, AXIS, 60, {}),
    "spheroid-36": ("ellipsoid-spin-spheroid", 36, 26, AXIS, 60, {}),
    "bar": ("bar-spin", 60, 26, X, 200, {}),
    "bar-ends": ("bar-spin", 60, 26, X, 200, {"carry_ends": True}),
    "bar-0.3": ("bar-spin", 60, 26, X, 200, {"weak_rtol": 0.3, "carry_ends": True}),
    "bar-51": ("bar-spin", 60, 51, X, 200, {}),
    "bar-0.3-51": ("bar-spin", 60, 51, X, 200, {"weak_rtol": 0.3, "carry_ends": True}),
    "sphere-spin": ("sphere-spin", 32, 11, AXIS, 40, {}),
}


def angles(P, axis):
    y = P - 0.5
    if axis is None:
        a = np.arctan2(y[..., 1], y[..., 0])
    else:
        ax = axis / np.linalg.norm(axis)
        u = np.cross(ax, [1.0, 0.0, 0.0] if abs(ax[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        a = np.arctan2(y @ np.cross(ax, u), y @ u)
    return np.unwrap(a, axis=0)


def figures(sc, res, axis):
    P = res.positions
    truth = np.stack([sc.truth(P[0], t) for t in sc.times])
    a, b = angles(P, axis), angles(truth, axis)
    total = (a[-1] - a[0]).mean() / (b[-1] - b[0]).mean()
    if sc.name == "bar-spin":
        k = int(np.searchsorted(sc.times, BAR_STRAIGHT_UNTIL + 1e-9)) - 1
        local = (a[k] - a[0]).mean() / (b[k] - b[0]).mean()
    else:
        k = int(np.argmin(np.abs(sc.times - ROUND_AT)))
        ra = np.diff(a.mean(axis=1)) / np.diff(sc.times)
        rb = np.diff(b.mean(axis=1)) / np.diff(sc.times)
        local = float((ra[k - 1:k + 1] / rb[k - 1:k + 1]).min()) if abs(rb[k]) > 0 else np.nan
    err = np.linalg.norm(P - truth, axis=2).max() / sc.size
    return total, local, err


COST = [("ellipse-spin-round", 128, 51), ("ellipsoid-spin-spheroid", 48, 26),
        ("ellipse-rotate", 200, 21), ("ellipsoid-rotate", 75, 11), ("bar-spin", 60, 11)]


def cost():
    from isotrack.core.continuity import carry_stream

    for name, grid, frames in COST:
        sc = scenes.get(name, grid=grid, frames=frames)
        on = Tracker(sc.levelset, sc.grid)
        off = Tracker(sc.levelset, sc.grid, temporal_symmetry=False)
        on.field(sc.times[0])
        off.field(sc.times[0])
        t_on, t_off, raw = [], [], []
        for rep in range(2):
            for t in sc.times:
                a = time.perf_counter()
                f = on.field(t)
                b = time.perf_counter()
                off.field(t)
                t_on.append(b - a)
                t_off.append(time.perf_counter() - b)
                if rep == 0:
                    raw.append(f)
        passes = []
        for _ in range(3):
            a = time.perf_counter()
            list(carry_stream(iter(raw), sc.grid))
            passes.append(time.perf_counter() - a)
        weak = sum(f.modes.has_weak for f in raw)
        diff = np.median(np.array(t_on) - np.array(t_off))
        print(f"{name} {grid} ({frames} frames, {weak} weak): field {np.median(t_off):.4f} s, "
              f"summary +{diff * 1e3:.1f} ms, pass {np.median(passes) / frames * 1e3:.2f} ms "
              "per frame", flush=True)


def frames_report(grid, n_frames):
    """Per frame of ``bar-spin``: s, the spin seen, the response to a unit spin (two data)."""
    from isotrack.core._kernels import components
    from isotrack.core._util import row_norms
    from isotrack.core.continuity import _killing_at, _project, _recentre
    from isotrack.core.killing import band_system, killing_frame_part, tangent_basis
    from isotrack.core.solvers import solve
    from isotrack.scenes.spin import SPIN_RATE

    sc = scenes.get("bar-spin", grid=grid, frames=n_frames)
    tr = Tracker(sc.levelset, sc.grid, weak_rtol=0.5)  # summaries of directions up to s = 0.5
    spin = np.array([0.0, 0.0, 0.0, SPIN_RATE, 0.0, 0.0])  # about x through the centre
    print(f"{'t':>5s} {'s':>6s} {'cos':>6s} {'seen':>7s} {'normal':>7s} {'resp n.K':>9s} "
          f"{'resp dF':>8s}")
    for t in sc.times:
        f = tr.field(t)
        (c,) = f.modes.components
        if not c.weak.shape[1]:
            print(f"{t:5.2f}  (no weak direction)")
            continue
        band, G = f.band, c.gram
        nrm = band.grad / row_norms(band.grad)[:, None]
        Z = tangent_basis(nrm)
        y = band.points - f.modes.origin
        C = c.weak[:, 0]  # the least visible direction
        K = _killing_at(y, C[:, None])[:, :, 0]
        h = 1e-5
        dF = (sc.levelset.values(band.points + h * K, t)
              - sc.levelset.values(band.points - h * K, t)) / (2 * h)
        resp, setup = [], None
        for w in (np.einsum("nd,nd->n", nrm, K)[:, None] * nrm,
                  (dF / np.einsum("nd,nd->n", band.grad, band.grad))[:, None] * band.grad):
            A, rhs, nbr, present = band_system(band, Z, w)  # the same A, the data's rhs
            if setup is None:  # the band's, whatever the data
                setup = tr._solve_setup(band, nrm, Z, components(nbr, present))
            D, null, P, _, _ = setup
            a, _ = solve(A, rhs, solver=tr.solver, rtol=tr.rtol, block=Z.shape[2],
                         deflation=D, coarse=P, null_space=null)
            V = np.einsum("nda,na->nd", Z, a.reshape(len(y), -1)) + w
            resp.append(C @ G @ np.linalg.solve(G, _project(y, V[:, :, None])[:, 0]))
        seen = (C @ G @ c.theta) / (C @ G @ spin)
        m0 = band.points.mean(axis=0)
        NR = killing_frame_part(nrm[:, :, None], band.points - m0)[:, 0, :]
        fit = np.linalg.lstsq(NR, np.einsum("nd,nd->n", nrm, f.vertex_values), rcond=None)[0]
        normal = (C @ G @ _recentre(fit[:, None], m0, f.modes.origin)[:, 0]) / (C @ G @ spin)
        cos = abs(C @ G @ spin) / np.sqrt(spin @ G @ spin)  # "seen" holds where it is near 1
        print(f"{t:5.2f} {c.visibility[0]:6.3f} {cos:6.3f} {seen:7.3f} {normal:7.3f} "
              f"{resp[0]:9.3f} {resp[1]:8.3f}",
              flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", default="ellipse,spheroid,bar,bar-0.3,bar-51,bar-0.3-51,"
                    "sphere-spin")
    ap.add_argument("--cost", action="store_true", help="time the continuity per frame")
    ap.add_argument("--frames", action="store_true",
                    help="bar-spin frame by frame: visibility, spin seen, response to a spin")
    ap.add_argument("--grid", type=int, default=60)
    ap.add_argument("--n-frames", type=int, default=26)
    args = ap.parse_args(argv)
    if args.cost:
        return cost()
    if args.frames:
        return frames_report(args.grid, args.n_frames)
    print(f"{'case':12s} {'continuity':10s} {'rotation':>9s} {'at round':>9s} "
          f"{'max err':>8s} {'s/frame':>8s}")
    for key in args.only.split(","):
        name, grid, frames, axis, n, opts = CASES[key]
        sc = scenes.get(name, grid=grid, frames=frames)
        seeds = sc.seeds(n)
        for on in (False, True):
            tr = Tracker(sc.levelset, sc.grid, temporal_symmetry=on, **opts)
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                res = tr.track(seeds)
                times.append((time.perf_counter() - t0) / frames)
            total, local, err = figures(sc, res, axis)
            print(f"{key:12s} {str(on):10s} {total:9.4f} {local:9.3f} {err:8.4f} "
                  f"{np.median(times):8.4f}", flush=True)


if __name__ == "__main__":
    main()
