"""Accuracy on sampled data as users bring it: mesh SDFs, solver output, re-distanced frames.

    python benchmarks/real_data.py [--quick] [--case NAME ...] [--json OUT]

Cases (errors: mean final distance to the exactly moved point / the shape's size):

- ``spot-<grid>-<frames>``: the signed distance of the Spot mesh under a rigid
  rotation (1 rad about (1, 2, 3)), values only;
- ``ellipse-mac``, ``zalesak-mac``, ``ellipsoid-mac``: an SDF advected by
  MacCormack steps under a rigid rotation, as a fluid solver writes it;
- the same with ``-fmm``: each frame re-distanced by fast marching (scikit-fmm);
- ``ellipse-fmm-<grid>-<frames>``: the re-distanced ellipse on other grids and frame
  counts (only when named: ``--case ellipse-fmm-300-26``);
- ``spot-mac-<grid>``, ``spot-fmm-<grid>``: Spot's signed distance advected by MacCormack
  steps (1 rad about (1, 2, 3)), and re-distanced, 26 frames; its mesh vertices tracked
  (only when named);
- ``ellipse-mac-200-11``, ``ellipse-mac-100-11``, ``zalesak-mac-200-11``: solver output
  with 11 frames, 0.1 rad apart (only when named);
- ``fast-marched-<grid>-<frames>``: an ellipse moved exactly, each frame re-distanced
  by fast marching from its analytic values (only when named);
  ``fast-marched-ellipsoid-<grid>-<frames>`` the same in 3D;
- ``spot-field``: the relative RMS error, at Spot's vertices, of the field at t = 0.5
  from the three frames t - dt, t, t + dt (Spot's SDF at 80^3), for each dt of
  ``FIELD_DTS``.

For the advected cases the *surface floor* is the mean distance from the
exactly moved point to the sequence's own surface at the last time: no
tracker can do better than the data's surface. The *motion floor* is the mean
distance from the exactly moved point to where the sequence's own rigid motion
takes it (the rigid motion that best carries the first surface onto the last:
``isotrack.scenes.advected.motion_floor``); it also sees a surface that lags
along itself, as a solver's output re-distanced every frame does.

``--options '{"normal_speeds": "values"}'`` runs the cases with the differences of
the values for the normal speeds, ``"surface"`` with the surface's own everywhere
(``Tracker(normal_speeds=)``; the default ``"auto"`` takes the surface's on the
re-distanced frames where they fit the motion better).
"""

import argparse
import json
import time
from importlib.resources import files

import numpy as np

from isotrack import SampledLevelSet, Tracker
from isotrack.io.mesh import load_mesh
from isotrack.scenes.advected import advected_scene, fast_marched_scene, motion_floor, surface_floor
from isotrack.scenes.meshsdf import MeshDistance, sdf_grid
from isotrack.scenes.motions import MeshScene, mesh_scene, motion_map

PAPER_EPS = 3 / 64


_SCENES = {}


def spot(grid, frames):
    """Spot's SDF under the rigid 'rotate' motion (kept for the next run in this process)."""
    key = ("spot", grid, frames)
    if key not in _SCENES:
        mesh = load_mesh(files("isotrack") / "data" / "spot_triangulated.obj")
        _SCENES[key] = mesh_scene(mesh, "rotate", grid=grid, frames=frames)
    return _SCENES[key], None


def advected(shape, grid, frames, redistance):
    key = (shape, grid, frames, redistance)
    if key not in _SCENES:
        mesh = None
        if shape == "spot":  # the mesh's signed distance as a solver carries it
            shape, mesh = "mesh", load_mesh(files("isotrack") / "data" / "spot_triangulated.obj")
        _SCENES[key] = advected_scene(shape, grid=grid, frames=frames, redistance=redistance,
                                      mesh=mesh)
    return _SCENES[key]


def run_case(sc, seeds, **options):
    eps = PAPER_EPS * float((sc.grid.upper - sc.grid.lower).max())
    tr = Tracker(sc.levelset, sc.grid, eps=eps, **options)
    t0 = time.perf_counter()
    res = tr.track(seeds, sc.times)
    sec = time.perf_counter() - t0
    err = np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], sc.times[-1]), axis=1)
    per_frame = float(np.median([sum(v) for v in zip(*res.stats["timings"].values())]))
    return {"mean": float(err.mean() / sc.size), "max": float(err.max() / sc.size),
            "alive": float(res.alive[-1].mean()), "seconds": sec, "per_frame": per_frame}


def field_rms(sc, t, **options):
    """Relative RMS of the field at the mesh vertices at time t against the exact velocity."""
    eps = PAPER_EPS * float((sc.grid.upper - sc.grid.lower).max())
    f = Tracker(sc.levelset, sc.grid, eps=eps, **options).field(t)
    h = 1e-6
    x = sc.vertices(t)
    v = (sc.vertices(t + h) - sc.vertices(t - h)) / (2 * h)
    got = f(x, extend=True)
    return float(np.sqrt(np.mean(np.sum((got - v) ** 2, 1)) / np.mean(np.sum(v**2, 1))))


def floors(sc, x0):
    """The surface floor and the motion floor of seeds ``x0`` at the last time, / size."""
    t = sc.times[-1]
    return {"floor": float(surface_floor(sc, x0, t).mean() / sc.size),
            "motion_floor": float(motion_floor(sc, x0, t).mean() / sc.size)}


CASES = {}


def case(name):
    def add(fn):
        CASES[name] = fn
        return fn
    return add


def _spot_case(grid, frames):
    def fn(opts):
        sc, _ = spot(grid, frames)
        return run_case(sc, sc.seeds(0), **opts)
    return fn


for _g, _f in ((64, 26), (64, 51), (64, 101), (80, 51), (96, 51)):
    CASES[f"spot-{_g}-{_f}"] = _spot_case(_g, _f)


def _floor_case(make, seeds):
    """A case of a scene ``make()`` with its floors, from ``seeds`` seeds."""
    def fn(opts):
        sc = make()
        x0 = sc.seeds(seeds)
        return {**run_case(sc, x0, **opts), **floors(sc, x0)}
    return fn


def _adv_case(shape, grid, frames, redistance):
    return _floor_case(lambda: advected(shape, grid, frames, redistance), 200)


for _s, _g in (("ellipse", 200), ("zalesak", 200), ("ellipsoid", 64)):
    CASES[f"{_s}-mac"] = _adv_case(_s, _g, 26, False)
    CASES[f"{_s}-fmm"] = _adv_case(_s, _g, 26, True)
# the re-distanced ellipse under refinement in space and in time (not in the default run)
SWEEP = {f"ellipse-fmm-{_g}-{_f}": _adv_case("ellipse", _g, _f, True)
         for _g, _f in ((100, 11), (100, 26), (150, 26), (300, 26), (200, 51), (300, 51),
                        (300, 101))}
# Spot's signed distance as a solver carries it, and re-distanced (its mesh vertices tracked)
SWEEP.update({f"spot-{'fmm' if _r else 'mac'}-{_g}": _adv_case("spot", _g, 26, _r)
              for _g in (64, 80) for _r in (False, True)})
# solver output with frames far apart (0.1 rad a frame)
SWEEP.update({f"{_s}-mac-{_g}-11": _adv_case(_s, _g, 11, False)
              for _s, _g in (("ellipse", 200), ("ellipse", 100), ("zalesak", 200))})


def _fast_marched_case(grid, frames, dim=2):
    return _floor_case(lambda: fast_marched_scene(grid=grid, frames=frames, dim=dim),
                       30 if dim == 2 else 200)


# an ellipse moved exactly and fast-marched every frame (not in the default run)
SWEEP.update({f"fast-marched-{_g}-{_f}": _fast_marched_case(_g, _f)
              for _g, _f in ((80, 21), (120, 21), (160, 21), (200, 21), (120, 41), (200, 11))})
# ... and an ellipsoid (not in the default run)
SWEEP.update({f"fast-marched-ellipsoid-{_g}-{_f}": _fast_marched_case(_g, _f, 3)
              for _g, _f in ((48, 21), (64, 11), (64, 21), (80, 21), (64, 41), (64, 81))})


#: Frame spacings of ``spot-field``: the field must not grow as dt shrinks (the time
#: difference converges; what is left is the spatial gradient's error, fixed by the grid).
FIELD_DTS = (0.05, 0.02, 0.01, 0.005, 0.0025, 0.001, 0.0005)


def spot_field(opts):
    """Relative RMS of the field at t = 0.5 at Spot's vertices from frames t - dt, t, t + dt."""
    mesh = load_mesh(files("isotrack") / "data" / "spot_triangulated.obj")
    lo, hi = mesh.bounds
    phi = motion_map("rotate", (lo + hi) / 2, mesh.extent)
    sc, _ = spot(80, 2)
    X, F = mesh.welded_vertices, mesh.welded_faces
    out = {}
    for dt in FIELD_DTS:
        times = np.array([0.5 - dt, 0.5, 0.5 + dt])
        vals = np.stack([sdf_grid(phi(X, t), F, sc.grid, setup=MeshDistance(phi(X, t), F))
                         for t in times])
        sc3 = MeshScene(name="spot", description="", levelset=SampledLevelSet(vals, times,
                                                                            sc.grid),
                        grid=sc.grid, times=times, size=sc.size, mesh=mesh, motion="rotate",
                        _phi=phi)
        out[f"dt={dt}"] = field_rms(sc3, 0.5, **opts)
    return out


CASES["spot-field"] = spot_field


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", nargs="*", default=None)
    ap.add_argument("--options", default="{}", help="Tracker options as JSON")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    opts = json.loads(a.options)
    out = {}
    cases = {**CASES, **SWEEP}
    for name in a.case or list(CASES):
        if name not in cases:
            raise SystemExit(f"--case {name!r}: no such case; known: {', '.join(cases)}")
        t0 = time.perf_counter()
        out[name] = cases[name](opts)
        print(name, json.dumps(out[name]), f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
