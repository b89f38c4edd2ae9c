"""The paper's experiments (section 5) as one report: ``isotrack reproduce``.

:func:`run` runs every experiment of section 5 of "Near-Isometric Level Set
Tracking" (or those named in ``only``) and writes to a directory

- ``report.md``: one table row per measurement, with the paper's figure
  where it gives one, ours, Stam & Schmidt's [SS11] for the rigid scenes,
  the grid, the frames and the time taken, then a note per experiment;
- one PNG per figure of the paper (2D with matplotlib; 3D with pyvista
  offscreen where it renders, else matplotlib 3D, see :mod:`isotrack.viz.plot`);
- ``metrics.json``: every number of the report, and more.

Parts that other modules provide (the Stam & Schmidt baseline, the
topology strategies, the mesh scenes, POT for the barycenters) are imported
when used: where one is missing, its experiment or column says "not
available" and the rest runs.

Errors are relative to the shape's size (its diameter at t = 0,
``Scene.size``) unless a row says otherwise. Table 1 uses the relative
mean square error of the field on the band (see :data:`TABLE1_METRIC`).
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path

import numpy as np

from .. import scenes
from ..core.tracker import Tracker
from ..io import atomic_write
from ..io.mesh import load_mesh
from ..scenes.advected import advected_scene, fast_marched_scene, surface_floor
from ..scenes.motions import mesh_scene
from ..scenes.paper import bar_far_from_joints, table1, volume
from ..viz.plot import plot_textured

__all__ = ["run", "EXPERIMENTS", "Row", "TABLE1_PAPER", "TABLE1_METRIC", "settings"]

#: Paper Table 1 (section 5.4): {("space", N) | ("time", dt): (rotation, rotation + translation)}.
TABLE1_PAPER = {
    ("space", 50): (1.99e-3, 4.18e-3), ("space", 60): (1.69e-3, 3.57e-3),
    ("space", 70): (1.49e-3, 3.15e-3), ("space", 80): (1.33e-3, 2.82e-3),
    ("space", 90): (1.21e-3, 2.57e-3),
    ("time", 0.1): (7.44e-3, 1.58e-2), ("time", 0.05): (3.31e-3, 7.05e-3),
    ("time", 0.03): (2.13e-3, 4.53e-3), ("time", 0.025): (1.57e-3, 3.34e-3),
    ("time", 0.02): (1.24e-3, 2.64e-3),
}

TABLE1_METRIC = (
    "relative mean square error of the field on the narrow band, "
    "sum_band |V - V_true|^2 / sum_band |V_true|^2 over the band vertices, averaged over "
    "frames (the paper's 'mean square relative error'; its square root, the relative RMS "
    "error, is in metrics.json as 'rms')")

PAPER_EPS = 3 / 64


@dataclass
class Row:
    """One line of the report's table."""

    experiment: str
    figure: str
    case: str
    metric: str
    paper: object = None
    ours: float | None = None
    baseline: float | None = None
    grid: str = ""
    frames: int = 0
    seconds: float = 0.0
    status: str = "ok"
    note: str = ""

    @property
    def compared(self) -> bool | None:
        """Whether ours is at most the paper's number (None where there is no number)."""
        if isinstance(self.paper, (int, float)) and self.ours is not None:
            return bool(self.ours <= self.paper)
        return None


def settings(quick: bool) -> dict:
    """Grids, frames and particle counts of a quick or a full run."""
    if quick:
        return dict(grid2=200, grid3=40, frames2=50, frames3=21, particles2=40,
                    particles3=150, spot_grid=48, spot_frames=17, blob_grid=60,
                    blob_frames=50, bar_grid=50, bar_frames=26, eps_grid=257, eps_frames=50,
                    fn_frames=25, square_frames=50, t1_space_frames=2, t1_time_grid=50,
                    t1_time_frames=3, bary_grid=100, bary_frames=26, mcf_grid=40,
                    mcf_frames=26, topo_frames=51, real_grid2=100, real_grid3=40,
                    real_frames=26)
    return dict(grid2=200, grid3=75, frames2=50, frames3=50, particles2=60, particles3=400,
                spot_grid=80, spot_frames=50, blob_grid=75, blob_frames=50, bar_grid=75,
                bar_frames=50, eps_grid=257, eps_frames=50, fn_frames=25, square_frames=50,
                t1_space_frames=10, t1_time_grid=75, t1_time_frames=None, bary_grid=200,
                bary_frames=50, mcf_grid=75, mcf_frames=50, topo_frames=51, real_grid2=200,
                real_grid3=64, real_frames=51)


# ------------------------------------------------------------------ context
class _Context:
    def __init__(self, out: Path, quick: bool, progress):
        self.out, self.quick, self.s = out, quick, settings(quick)
        self._progress = progress
        self.figures: list[str] = []
        self.details: dict = {}
        self.notes: dict = {}

    def say(self, msg: str) -> None:
        if self._progress is not None:
            self._progress(msg)

    def save(self, fig, name: str, note: str = "") -> None:
        with atomic_write(self.out / name, ".png") as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        self.figures.append(name + (f" ({note})" if note else ""))


def _grid_label(grid) -> str:
    n = grid.shape
    return f"{n[0]}^{len(n)}" if len(set(n)) == 1 else "x".join(map(str, n))


def _figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _track(sc, n, *, method="akvf", eps=PAPER_EPS, on_lost="keep", seeds=None):
    """Track ``n`` seeds of scene ``sc``: ``(tracker, result, seconds)``."""

    tr = Tracker(sc.levelset, sc.grid, eps=eps, method=method, on_lost=on_lost)
    x = sc.seeds(n) if seeds is None else seeds
    t0 = time.perf_counter()
    res = tr.track(x, sc.times)
    return tr, res, time.perf_counter() - t0


def _final_error(sc, res) -> np.ndarray:
    """Distance at the last frame to the exact motion, relative to the size, ``(P,)``."""
    truth = sc.truth(res.positions[0], float(sc.times[-1]))
    return np.linalg.norm(res.positions[-1] - truth, axis=1) / sc.size


def _baseline_available() -> str:
    """'' where the Stam & Schmidt baseline can be used, else why not."""
    try:
        from ..core import baselines  # noqa: F401
    except ImportError as e:
        return f"baseline not available ({e})"
    return ""


def _nn_ratio(x: np.ndarray) -> float:
    """Smallest over median nearest-neighbour distance of points ``(n, d)`` (1 = even)."""
    from scipy.spatial import cKDTree

    x = x[np.isfinite(x).all(axis=1)]
    if len(x) < 3:
        return float("nan")
    d, _ = cKDTree(x).query(x, k=2)
    return float(d[:, 1].min() / np.median(d[:, 1]))


def _surface_distance(ls, x, t) -> np.ndarray:
    """First-order distance |F| / |grad F| of points to F_t = 0, ``(n,)``."""
    x = x[np.isfinite(x).all(axis=1)]
    return np.abs(ls.values(x, t)) / np.maximum(np.linalg.norm(ls.gradient(x, t), axis=1),
                                               1e-300)


# ------------------------------------------------------------ 2D drawing
def _draw2d(ax, ls, grid, res=None, k=-1, *, field=None, truth=None, contours=(0, -1),
            title="", max_paths=40, path_colour=None):
    """Zero level sets, field arrows, paths and particles (coloured by initial x)."""
    import matplotlib

    X, Y = grid.meshgrid()
    times = res.times if res is not None else ls.times
    styles = [("tab:blue", "solid"), ("tab:purple", "dashed"), ("black", "solid")]
    for j, kk in enumerate(contours):
        v = ls.grid_values(grid, float(times[kk]))
        if v.min() < 0 < v.max():
            c, st = styles[min(j, 2)]
            ax.contour(X, Y, v, [0.0], colors=c, linestyles=st, linewidths=1.0)
    if field is not None and len(field.points):
        p = field.points[:: max(1, len(field.points) // 350)]
        v = field(p)
        ax.quiver(p[:, 0], p[:, 1], v[:, 0], v[:, 1], color="0.6", width=0.0025)
    if res is not None:
        pos = res.positions
        k = k % len(times)
        sel = np.linspace(0, pos.shape[1] - 1, min(pos.shape[1], max_paths)).astype(int)
        x0 = pos[0, :, 0]
        norm = matplotlib.colors.Normalize(np.nanmin(x0), np.nanmax(x0) + 1e-12)
        cmap = matplotlib.colormaps["turbo"]
        for i in sel:
            ax.plot(pos[: k + 1, i, 0], pos[: k + 1, i, 1], lw=0.8,
                    color=path_colour or cmap(norm(x0[i])))
            if truth is not None:
                ax.plot(truth[: k + 1, i, 0], truth[: k + 1, i, 1], "k--", lw=0.5)
        a = res.alive[k] & np.isfinite(pos[k]).all(axis=1)
        ax.scatter(pos[k, a, 0], pos[k, a, 1], c=x0[a], cmap=cmap, norm=norm, s=10,
                   edgecolors="black", linewidths=0.3, zorder=3)
        lost = ~res.alive[k] & np.isfinite(pos[k]).all(axis=1)
        if lost.any():
            ax.scatter(pos[k, lost, 0], pos[k, lost, 1], c="0.4", marker="x", s=16, zorder=3)
    ax.set_aspect("equal")
    ax.set_xlim(grid.lower[0], grid.upper[0])
    ax.set_ylim(grid.lower[1], grid.upper[1])
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def _zoom(ax, pts, pad=0.08):
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)


def _picture3d(ctx, res, sc, name, title) -> None:
    """A 3D figure through :func:`isotrack.viz.plot.plot_result`, else a matplotlib scatter."""
    try:
        from ..viz.plot import plot_result
    except ImportError:
        plot_result = None
    path = ctx.out / name
    if plot_result is not None:
        used = plot_result(res, sc.levelset, path, grid=sc.grid, title=title)
        ctx.figures.append(f"{name} ({used})")
        return
    fig = _figure(7, 6)  # pragma: no cover - only without isotrack.viz.plot.plot_result
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*res.positions[-1].T, c=res.positions[0, :, 0], cmap="turbo", s=5)
    ax.set_title(title, fontsize=9)
    ctx.save(fig, name, "matplotlib 3D")


def _picture_textured(ctx, res, texture, name, title) -> None:
    """The textured mesh at t = 0 and at the end (:func:`isotrack.viz.plot.plot_textured`)."""

    used = plot_textured(res, ctx.out / name, texture=texture, title=title)
    ctx.figures.append(f"{name} ({used})")


# ------------------------------------------------------------ experiments
def _exp_rigid(ctx) -> list[Row]:
    """Fig. 5 and 6: rigid motions are recovered exactly; Stam & Schmidt errs on rotation."""

    s = ctx.s
    rows, results = [], {}
    no_base = _baseline_available()
    cases = [("ellipse-rotate", 2), ("ellipse-translate", 2), ("ellipse-rotate-translate", 2),
             ("ellipsoid-rotate", 3), ("ellipsoid-translate", 3),
             ("ellipsoid-rotate-translate", 3), ("ellipsoid-screw", 3)]
    for name, d in cases:
        sc = scenes.get(name, grid=s[f"grid{d}"], frames=s[f"frames{d}"])
        n = s[f"particles{d}"]
        _, res, sec = _track(sc, n)
        ours = float(_final_error(sc, res).max())
        base, bres, note = None, None, no_base
        if not no_base:
            _, bres, bsec = _track(sc, n, method="stam-schmidt", seeds=res.positions[0])
            base = float(np.nanmax(_final_error(sc, bres)))
            sec += bsec
        results[name] = (sc, res, bres)
        rows.append(Row("rigid", "Fig. 5, 6", name, "max error at the last frame / size",
                        "exact (solver tolerance)", ours, base, _grid_label(sc.grid),
                        len(sc.times), sec, note=note))
        ctx.say(f"  {name}: ours {ours:.2e}, Stam & Schmidt "
                f"{'n/a' if base is None else f'{base:.2e}'}")
    # Fig. 5 (2D paths with the exact motion dashed) and Fig. 6 (ours vs [SS11])
    fig = _figure(12, 4.2)
    fig6 = _figure(12, 4.2)
    for j, name in enumerate(c for c, d in cases if d == 2):
        sc, res, bres = results[name]
        truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
        tr = _track_field(sc, 0.0)
        _draw2d(fig.add_subplot(1, 3, j + 1), sc.levelset, sc.grid, res, field=tr,
                truth=truth, title=f"{name}\nAKVF at t = 0, paths, exact (dashed)")
        ax = fig6.add_subplot(1, 3, j + 1)
        _draw2d(ax, sc.levelset, sc.grid, res, path_colour="red", max_paths=12,
                title=f"{name}\nours (red), [SS11] (green)")
        if bres is not None:
            sel = np.linspace(0, bres.positions.shape[1] - 1, 12).astype(int)
            for i in sel:
                ax.plot(bres.positions[:, i, 0], bres.positions[:, i, 1], color="tab:green",
                        lw=0.8)
            ax.scatter(*bres.positions[-1, sel].T, c="tab:green", s=14, marker="s", zorder=4)
    fig.suptitle("Fig. 5: rigid motions of an ellipse (blue: first, purple: last zero level "
                 "set)", fontsize=10)
    ctx.save(fig, "fig05_rigid_2d.png")
    fig6.suptitle("Fig. 6: comparison with Stam & Schmidt 2011" + (f" ({no_base})" if no_base
                                                                   else ""), fontsize=10)
    ctx.save(fig6, "fig06_stam_schmidt.png")
    sc, res, _ = results["ellipsoid-rotate-translate"]
    _picture3d(ctx, res, sc, "fig05_rigid_3d.png", "Fig. 5: ellipsoid, rotation about a moving "
               "centre with translation")
    sc, res, bres = results["ellipsoid-screw"]
    if bres is not None:
        _picture3d(ctx, bres, sc, "fig06_stam_schmidt_3d.png",
                   "Fig. 6: Stam & Schmidt on rotation with coaxial translation")
    ctx.notes["rigid"] = (
        "Paper: 'our algorithm reproduces the rigid motion exactly to within solver tolerance'; "
        "[SS11] 'suffers predictably on motions with a rotational component', most on rotation "
        "with coaxial translation (screw). Exact derivatives.")
    return rows


def _track_field(sc, t, eps=PAPER_EPS):

    return Tracker(sc.levelset, sc.grid, eps=eps).field(float(t))


def _exp_linear(ctx) -> list[Row]:
    """Fig. 7: linear non-rigid motions (shear, dilation): bounded departures; [SS11] alike."""

    s = ctx.s
    rows, results = [], {}
    no_base = _baseline_available()
    for name, d in [("ellipse-shear", 2), ("ellipse-dilate", 2), ("ellipsoid-shear", 3),
                    ("ellipsoid-dilate", 3)]:
        sc = scenes.get(name, grid=s[f"grid{d}"], frames=s[f"frames{d}"])
        n = s[f"particles{d}"]
        _, res, sec = _track(sc, n)
        ours = float(_final_error(sc, res).mean())
        base = None
        if not no_base:
            _, bres, bsec = _track(sc, n, method="stam-schmidt", seeds=res.positions[0])
            base = float(np.nanmean(_final_error(sc, bres)))
            sec += bsec
        results[name] = (sc, res)
        rows.append(Row("linear", "Fig. 7", name,
                        "mean distance to the linear motion at the last frame / size",
                        "bounded departure; [SS11] equivalent", ours, base,
                        _grid_label(sc.grid), len(sc.times), sec, note=no_base))
        ctx.say(f"  {name}: ours {ours:.2e}")
    fig = _figure(8, 4.2)
    for j, name in enumerate(["ellipse-shear", "ellipse-dilate"]):
        sc, res = results[name]
        truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
        _draw2d(fig.add_subplot(1, 2, j + 1), sc.levelset, sc.grid, res,
                field=_track_field(sc, 0.0), truth=truth, path_colour="red",
                title=f"{name}: tracked (red), linear motion (dashed)")
    fig.suptitle("Fig. 7: linear non-rigid motions", fontsize=10)
    ctx.save(fig, "fig07_linear_2d.png")
    sc, res = results["ellipsoid-shear"]
    _picture3d(ctx, res, sc, "fig07_linear_3d.png", "Fig. 7: ellipsoid under shear, particles "
               "coloured by initial x")
    closer = [r.case for r in rows if r.baseline is not None and r.baseline < r.ours]
    ctx.notes["linear"] = (
        "Paper: 'simple departures from the linear motions', 'well-bounded discrepancies', and "
        "'[SS11] has equivalent behavior in these cases'. The linear motion is a reference, not "
        "the answer: the AKVF is the most nearly rigid motion with the same normal velocity. "
        + (f"[SS11] stays closer to the linear motion on {', '.join(closer)}: its model "
           "keeps each normal fixed along a path, which a uniform dilation does exactly, while "
           "the AKVF fits the most nearly rigid motion." if closer else ""))
    return rows


def _exp_spot(ctx) -> list[Row]:
    """Fig. 8: the Spot mesh's signed distance under rotation, dilation, shear and squash."""


    s = ctx.s
    mesh = load_mesh(files("isotrack") / "data" / "spot_triangulated.obj")
    rows, results = [], {}
    for motion in ("rotate", "dilate", "shear", "squash"):
        t0 = time.perf_counter()
        sc = mesh_scene(mesh, motion, grid=s["spot_grid"], frames=s["spot_frames"])
        make = time.perf_counter() - t0
        eps = PAPER_EPS * float((sc.grid.upper - sc.grid.lower).max())  # 3/64 of the box
        seeds = sc.seeds(0)
        _, res, sec = _track(sc, len(seeds), eps=eps, seeds=seeds)
        err = np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0],
                                                         float(sc.times[-1])), axis=1)
        ours = float(err.mean() / sc.size)
        results[motion] = (sc, res)
        rows.append(Row("spot", "Fig. 8", f"spot-{motion}", "mean vertex distance to the "
                        "motion at the last frame / mesh diagonal",
                        "accurate (rotate); reasonable (others)", ours, None,
                        _grid_label(sc.grid), len(sc.times), sec + make,
                        note=f"{int(res.alive[-1].sum())} of {len(seeds)} vertices followed "
                             f"to the end; median {np.median(err) / sc.size:.1e}; SDF sampling "
                             f"{make:.0f} s; FD derivatives; no [SS11] comparison (as in the "
                             "paper)"))
        ctx.say(f"  spot-{motion}: ours {ours:.2e}")
    texture = files("isotrack") / "data" / "spot_texture.png"
    for motion in ("rotate", "squash"):  # Fig. 8: the texture follows the tracked vertices
        sc, res = results[motion]
        res.faces, res.uv, res.face_uv = mesh.welded_faces, mesh.uv, mesh.face_uv
        _picture_textured(ctx, res, texture, f"fig08_spot_{motion}.png",
                          f"Fig. 8: Spot's texture carried by its tracked vertices under "
                          f"'{motion}'")
    ctx.notes["spot"] = (
        "Paper: 'tracks the rotating model accurately and produces reasonable tracking results "
        "for dilation and shearing'; the squash shows artifacts where the grid cannot resolve "
        "the legs and horns. The errors are against the motion applied to the mesh, which only "
        "the rigid rotation must reproduce.")
    return rows


def _exp_blob(ctx) -> list[Row]:
    """Fig. 9, 10, 12: the three-Gaussian blob returns to its start turned by 120 degrees."""

    s = ctx.s
    sc = scenes.get("blob", grid=s["blob_grid"], frames=s["blob_frames"])
    _, res, sec = _track(sc, s["particles3"])
    err = _final_error(sc, res)
    ours = float(err.mean())
    row = Row("blob", "Fig. 9, 10", "blob pullback", "mean pullback error / size", 0.005,
              ours, None, _grid_label(sc.grid), len(sc.times), sec,
              note=f"max {err.max():.2e}; size = {sc.size} (the box is 1)")
    ctx.details["blob"] = {"mean": ours, "max": float(err.max()),
                           "mean_box_units": ours * sc.size}
    ctx.say(f"  blob: mean pullback error {ours:.2e} of the size")
    # Fig. 9: the last positions pulled back to the first frame
    R = _rot_z(-2 * np.pi / 3)
    axis = np.array([0.5, 0.5, 0.0])
    back = (res.positions[-1] - axis - [0, 0, 0.3]) @ R.T + axis
    fig = _figure(6, 5.5)
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*res.positions[0].T, c="0.2", s=6, label="initial")
    ax.scatter(*back.T, c="tab:green", s=6, label="tracked, pulled back")
    ax.legend(fontsize=8)
    ax.set_title(f"Fig. 9: pullback, mean error {ours:.2%} of the size", fontsize=9)
    ctx.save(fig, "fig09_pullback.png", "matplotlib 3D")
    _picture3d(ctx, res, sc, "fig10_blob.png", "Fig. 10/12: the blob's particles, coloured by "
               "initial x")
    ctx.notes["blob"] = (
        "Paper: 'the tracked points exhibit 0.5% error on average from their expected "
        "positions' (the start turned by 120 degrees and raised). Ours is the mean distance "
        "relative to the blob's diameter (0.5); relative to the unit box it is half that.")
    return [row]


def _rot_z(theta):
    c, s_ = np.cos(theta), np.sin(theta)
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def _exp_bar(ctx) -> list[Row]:
    """Fig. 11, 12: the articulated bar; rigid segments away from the joints stay rigid."""

    s = ctx.s
    sc = scenes.get("bar", grid=s["bar_grid"], frames=s["bar_frames"])
    _, res, sec = _track(sc, s["particles3"])
    err = _final_error(sc, res)
    far = bar_far_from_joints(res.positions[0])
    ours = float(err[far].mean())
    ctx.details["bar"] = {"mean_far_from_joints": ours, "median_all": float(np.median(err)),
                          "particles_far": int(far.sum()), "alive": int(res.alive[-1].sum())}
    ctx.say(f"  bar: mean error away from the joints {ours:.2e}")
    _picture3d(ctx, res, sc, "fig11_bar.png", "Fig. 11/12: the articulated bar")
    ctx.notes["bar"] = (
        "Paper: 'points remain at the expected locations even as it bends'. Ours: distance to "
        "the rigid motion of the particle's segment for the particles more than 1.5 radii "
        "(axially) from both joints; the t = 0 bar is a cylinder (a symmetry: the least-norm "
        "field is taken, as the paper notes).")
    return [Row("bar", "Fig. 11", "bar", "mean error away from the joints / size",
                "expected locations", ours, None, _grid_label(sc.grid), len(sc.times), sec,
                note=f"{int(far.sum())} of {len(err)} particles; median over all "
                     f"{np.median(err):.2e}")]


EPS_SWEEP = (1 / 128, 1 / 64, 1 / 32, 3 / 64, 1 / 16)


def _exp_eps(ctx) -> list[Row]:
    """Fig. 13: tracking is insensitive to the band width eps."""

    s = ctx.s
    sc = scenes.get("pinch-rotate", grid=s["eps_grid"], frames=s["eps_frames"])
    seeds = sc.seeds(s["particles2"])
    out, secs = {}, {}
    for eps in EPS_SWEEP:
        _, res, secs[eps] = _track(sc, 0, eps=eps, seeds=seeds)
        out[eps] = res
    ref = out[EPS_SWEEP[-1]].positions
    rows = []
    fig = _figure(3.2 * len(EPS_SWEEP), 3.6)
    for j, eps in enumerate(EPS_SWEEP):
        e = np.linalg.norm(out[eps].positions - ref, axis=2) / sc.size
        ours = float(np.nanmean(e))
        frac = f"1/{round(1 / eps)}" if abs(1 / eps - round(1 / eps)) < 1e-9 else "3/64"
        rows.append(Row("eps", "Fig. 13", f"eps = {frac}", "mean distance to the eps = 1/16 "
                        "run over all frames / size", "several digits", ours, None,
                        _grid_label(sc.grid), len(sc.times), secs[eps],
                        note=f"last frame {np.nanmean(e[-1]):.1e}, max {np.nanmax(e):.1e}"))
        ax = fig.add_subplot(1, len(EPS_SWEEP), j + 1)
        _draw2d(ax, sc.levelset, sc.grid, out[eps],
                field=_track_field(sc, sc.times[len(sc.times) // 2], eps),
                contours=(len(sc.times) // 2,), k=len(sc.times) // 2,
                title=f"eps = {frac}: error {ours:.1e}")
        _zoom(ax, ref.reshape(-1, 2))
    fig.suptitle("Fig. 13: AKVF and particles at mid-sequence for each band width (error: "
                 "mean distance to the widest band's run / size)", fontsize=10)
    ctx.save(fig, "fig13_band_width.png")
    ctx.notes["eps"] = (
        "Paper: 'the positions of the tracked points agree up to several digits of precision', "
        "degrading only below eps = 1/128 or two grid cells. The grid is 257^2 so that "
        "eps = 1/128 is two cells. The shape is an ellipse pinched by a smooth warp, so that "
        "all level sets move together (the paper's assumption of section 3.4); with a sum of "
        "Gaussians, whose outer level sets deform differently, the spread grows several-fold.")
    return rows


def _exp_levelset_function(ctx) -> list[Row]:
    """Fig. 14: p(F) tracks like F; (0.1 + |x|^2) F less so."""

    s = ctx.s
    names = ("pinch", "pinch-cubic", "pinch-scaled")
    scs = {n: scenes.get(n, grid=s["grid2"], frames=s["fn_frames"]) for n in names}
    seeds = scs["pinch"].seeds(s["particles2"])
    out, secs = {}, {}
    for n in names:
        _, out[n], secs[n] = _track(scs[n], 0, seeds=seeds)
    ref = out["pinch"].positions
    rows = []
    claims = {"pinch-cubic": "extremely high accuracy", "pinch-scaled": "reduced, stable"}
    fig = _figure(12, 4.2)
    for j, n in enumerate(names):
        e = np.linalg.norm(out[n].positions - ref, axis=2) / scs[n].size
        if n != "pinch":
            rows.append(Row("levelset-function", "Fig. 14", n, "mean distance to the F run / "
                            "size", claims[n], float(np.nanmean(e)), None,
                            _grid_label(scs[n].grid), len(scs[n].times), secs[n],
                            note=f"max {np.nanmax(e):.1e}"))
        ax = fig.add_subplot(1, 3, j + 1)
        _draw2d(ax, scs[n].levelset, scs[n].grid, out[n],
                field=_track_field(scs[n], scs[n].times[-1]),
                title=scs[n].description.replace("2D two-Gaussian shape pinching, ", ""))
        X, Y = scs[n].grid.meshgrid()
        v = scs[n].levelset.grid_values(scs[n].grid, float(scs[n].times[-1]))
        ax.contour(X, Y, v, np.unique(np.quantile(v, [0.05, 0.1, 0.2, 0.3])), colors="0.75",
                   linewidths=0.6)
        _zoom(ax, ref.reshape(-1, 2))
    fig.suptitle("Fig. 14: the same geometry from three level set functions (grey: other "
                 "level sets at the last frame)", fontsize=10)
    ctx.save(fig, "fig14_levelset_function.png")
    ctx.notes["levelset-function"] = (
        "Paper: p(F) = F^3 + 3/2 F 'simply rescales the values': tracking accuracy relative to "
        "F 'extremely high'; (1/10 + |x|^2) F has the same zero set but different other level "
        "sets: 'accuracy correspondingly reduced, though stable'. For p(F) the constraint and "
        "tangent planes are those of F at every vertex, so only the band's fast-marching "
        "distance differs.")
    return rows


def _exp_square(ctx) -> list[Row]:
    """Fig. 15: the rotating square's signed distance (discontinuous derivatives)."""

    s = ctx.s
    sc = scenes.get("square-rotate", grid=s["grid2"], frames=s["square_frames"])
    _, res, sec = _track(sc, s["particles2"])
    ours = float(_final_error(sc, res).mean())
    no_base = _baseline_available()
    base = None
    if not no_base:
        _, bres, bsec = _track(sc, 0, method="stam-schmidt", seeds=res.positions[0])
        base = float(np.nanmean(_final_error(sc, bres)))
        sec += bsec
    ctx.say(f"  square: ours {ours:.2e}")
    fig = _figure(9, 4.4)
    ax = fig.add_subplot(1, 2, 1)
    X, Y = sc.grid.meshgrid()

    band = Tracker(sc.levelset, sc.grid).band(0.0)
    pts = band.points
    im = ax.scatter(pts[:, 0], pts[:, 1], c=band.dt, cmap="coolwarm", s=2)
    sub = slice(None, None, max(1, len(pts) // 300))
    ax.quiver(pts[sub, 0], pts[sub, 1], band.grad[sub, 0], band.grad[sub, 1], color="0.3",
              width=0.002)
    fig.colorbar(im, ax=ax, shrink=0.7, label="dF/dt")
    ax.set_aspect("equal")
    _zoom(ax, pts, pad=0.02)
    ax.set_title("dF/dt and grad F on the band at t = 0", fontsize=9)
    truth = np.stack([sc.truth(res.positions[0], t) for t in sc.times])
    ax = fig.add_subplot(1, 2, 2)
    _draw2d(ax, sc.levelset, sc.grid, res, field=_track_field(sc, sc.times[-1]), truth=truth,
            title=f"last frame (45 degrees): mean error {ours:.1e}")
    _zoom(ax, pts, pad=0.02)
    fig.suptitle("Fig. 15: a square's signed distance function rotating", fontsize=10)
    ctx.save(fig, "fig15_square.png")
    ctx.notes["square"] = (
        "Paper: 'the AKVF and tracking results are as we expect, though with less accuracy "
        "than for the smooth examples'. The SDF is sampled and differentiated by finite "
        "differences, so its kinks (medial axis, corners) reach the data.")
    return [Row("square", "Fig. 15", "square-rotate", "mean error at the last frame / size",
                "less accurate than smooth", ours, base, _grid_label(sc.grid), len(sc.times),
                sec, note=no_base)]


def _table1_rows(ctx, derivatives) -> list[Row]:

    s = ctx.s
    rows = []
    no_base = _baseline_available()
    keys = [k for k in TABLE1_PAPER if k[0] == derivatives]
    detail = ctx.details.setdefault(f"table1-{derivatives}", {})
    for _, value in keys:
        for j, kind in enumerate(("rotate", "rotate-translate")):
            if derivatives == "space":
                sc = table1(kind, "space", grid=value, frames=10)
                idx = np.arange(10) if s["t1_space_frames"] >= 10 else np.linspace(
                    1, 8, s["t1_space_frames"]).round().astype(int)
            else:
                sc = table1(kind, "time", grid=s["t1_time_grid"], dt=value)
                n = len(sc.times)
                m = s["t1_time_frames"]
                idx = np.arange(n) if m is None or m >= n else np.linspace(
                    0, n - 1, m).round().astype(int)
            t0 = time.perf_counter()
            tr = Tracker(sc.levelset, sc.grid)
            e2 = []
            for t in sc.times[idx]:
                f = tr.field(float(t))
                V = sc.velocity(f.points, float(t))
                e2.append(float(np.sum((f.vertex_values - V) ** 2) / np.sum(V**2)))
            sec = time.perf_counter() - t0
            base = None
            if not no_base:
                tb = Tracker(sc.levelset, sc.grid, method="stam-schmidt")
                b2 = []
                for t in sc.times[idx]:
                    f = tb.field(float(t))
                    V = sc.velocity(f.points, float(t))
                    b2.append(float(np.sum((f.vertex_values - V) ** 2) / np.sum(V**2)))
                base = float(np.mean(b2))
                sec = time.perf_counter() - t0
            ours = float(np.mean(e2))
            label = f"{value}^3" if derivatives == "space" else f"dt = {value:g}"
            case = f"{'Rot.' if kind == 'rotate' else 'Rot.+Trans.'} {label}"
            paper = TABLE1_PAPER[(derivatives, value)][j]
            rows.append(Row(f"table1-{derivatives}", "Table 1", case,
                            "relative mean square field error on the band", paper, ours, base,
                            _grid_label(sc.grid), len(idx), sec,
                            note=f"RMS {math.sqrt(ours):.2e}; " + (
                                f"{len(sc.times)} frames dt = {value:g}, fields at "
                                f"{len(idx)}" if derivatives == "time" else
                                f"fields at {len(idx)} of 10 frames")))
            detail[case] = {"ours": ours, "rms": math.sqrt(ours), "paper": paper,
                            "baseline": base, "frames_evaluated": len(idx)}
            ctx.say(f"  {case}: ours {ours:.2e} (paper {paper:.2e})")
    return rows


def _exp_table1_space(ctx) -> list[Row]:
    """Table 1, left: gradients by finite differences on 50^3 ... 90^3, exact time derivatives."""
    rows = _table1_rows(ctx, "space")
    ctx.notes["table1-space"] = (
        f"Metric: {TABLE1_METRIC}. Gradients are centered differences of the grid samples "
        "(the spacing 1/(N-1)), time derivatives exact; the paper averages over 10 frames. "
        + _rms_remark(rows))
    _table1_figure(ctx)
    return rows


def _exp_table1_time(ctx) -> list[Row]:
    """Table 1, right: time derivatives by centered differences with dt = 0.1 ... 0.02."""
    rows = _table1_rows(ctx, "time")
    ctx.notes["table1-time"] = (
        f"Metric: as Table 1, left. Time derivatives are centered differences between frames "
        f"dt apart (what a sampled sequence gives), gradients exact, on a "
        f"{ctx.s['t1_time_grid']}^3 grid. The error is that of the centered difference, "
        "(2 omega dt)^2 / 6 relative for the ellipsoid's second harmonic at angular speed "
        "omega = pi: it falls as dt^2 in the RMS and dt^4 in the mean square. Our ellipsoid "
        "turns by half a turn per unit time; the paper's speed is not given, so at dt = 0.1 the "
        "rotation row is closest to the paper's figure. " + _rms_remark(rows))
    _table1_figure(ctx)
    return rows


def _rms_remark(rows) -> str:
    """Which rows would be above the paper's figure if it were a relative RMS error."""
    above = [r.case for r in rows if r.ours is not None and isinstance(r.paper, float)
             and math.sqrt(r.ours) > r.paper]
    if not above:
        return ("Even read as a relative RMS error (the square root), every row is below the "
                "paper's.")
    return ("Read as a relative RMS error instead (the square root, in the notes column), "
            f"these rows would be above the paper's figure: {', '.join(above)}; the paper "
            "calls its entries mean square errors, and its time rows fall like dt, which no "
            "centered difference does, so the two tables need not measure alike.")


def _table1_figure(ctx) -> None:
    fig = _figure(10, 4)
    for j, der in enumerate(("space", "time")):
        det = ctx.details.get(f"table1-{der}")
        if not det:
            continue
        ax = fig.add_subplot(1, 2, j + 1)
        for k, kind in enumerate(("Rot.", "Rot.+Trans.")):
            keys = [key for key in TABLE1_PAPER if key[0] == der]
            xs = [v for _, v in keys]
            lab = [f"{kind} {v}^3" if der == "space" else f"{kind} dt = {v:g}" for v in xs]
            ours = [det[c]["ours"] if c in det else np.nan for c in lab]
            paper = [TABLE1_PAPER[key][k] for key in keys]
            col = ("tab:blue", "tab:orange")[k]
            ax.loglog(xs, ours, "o-", color=col, label=f"ours, {kind}")
            ax.loglog(xs, paper, "s--", color=col, alpha=0.6, label=f"paper, {kind}")
        ax.set_xlabel("grid vertices per axis" if der == "space" else "time step dt")
        ax.set_ylabel("relative mean square field error")
        ax.legend(fontsize=7)
        ax.set_title("Table 1, " + ("space" if der == "space" else "time"), fontsize=9)
    ctx.figures[:] = [f for f in ctx.figures if not f.startswith("table1.png")]
    ctx.save(fig, "table1.png")


def _exp_barycenter(ctx) -> list[Row]:
    """Fig. 16: shape interpolation by convolutional Wasserstein barycenters."""

    s = ctx.s
    t0 = time.perf_counter()
    sc = scenes.get("barycenter", grid=s["bary_grid"], frames=s["bary_frames"])
    make = time.perf_counter() - t0
    _, res, sec = _track(sc, s["particles2"])
    dist = _surface_distance(sc.levelset, res.positions[-1], 1.0) / sc.size
    r0, r1 = _nn_ratio(res.positions[0]), _nn_ratio(res.positions[-1])
    ctx.details["barycenter"] = {"max_surface_distance": float(dist.max()),
                                 "nn_ratio_start": r0, "nn_ratio_end": r1,
                                 "alive": int(res.alive[-1].sum()), "sequence_seconds": make}
    _flow_figure(ctx, sc, res, "fig16_barycenter.png",
                 "Fig. 16: Wasserstein shape interpolation (POT), signed distance by fast "
                 "marching")
    ctx.notes["barycenter"] = (
        "Paper: 'our method stably tracks particles while maintaining a smooth distribution'. "
        "Ours: particles' distance to the last surface, and the spread of the particles "
        "(smallest / median nearest-neighbour distance; 1 is perfectly even), first and last "
        "frame.")
    return [Row("barycenter", "Fig. 16", "barycenter", "max distance to the surface at the "
                "end / size", "stable, smooth distribution", float(dist.max()), None,
                _grid_label(sc.grid), len(sc.times), sec + make,
                note=f"spread {r0:.2f} -> {r1:.2f}; alive {int(res.alive[-1].sum())}/"
                     f"{res.alive.shape[1]}; sequence {make:.0f} s")]


def _flow_figure(ctx, sc, res, name, title):
    T = len(sc.times)
    ks = (0, T // 2, T - 1)
    fig = _figure(12, 4.2)
    for j, k in enumerate(ks):
        _draw2d(fig.add_subplot(1, 3, j + 1), sc.levelset, sc.grid, res, k=k,
                field=_track_field(sc, sc.times[k]), contours=(k,),
                title=f"t = {sc.times[k]:.2f}")
    fig.suptitle(title, fontsize=10)
    ctx.save(fig, name)


def _exp_mcf(ctx) -> list[Row]:
    """Fig. 17: volume-preserving mean curvature flow (Smereka's semi-implicit scheme)."""

    s = ctx.s
    rows = []
    for name, grid, particles in (("mcf-2d", s["grid2"], s["particles2"]),
                                  ("mcf", s["mcf_grid"], s["particles3"])):
        t0 = time.perf_counter()
        sc = scenes.get(name, grid=grid, frames=s["mcf_frames"])
        make = time.perf_counter() - t0
        vols = np.array([volume(sc.levelset.frame(k), sc.grid.spacing)
                         for k in range(len(sc.times))])
        drift = float(np.abs(vols / vols[0] - 1).max())
        _, res, sec = _track(sc, particles)
        dist = _surface_distance(sc.levelset, res.positions[-1], 1.0) / sc.size
        r0, r1 = _nn_ratio(res.positions[0]), _nn_ratio(res.positions[-1])
        ctx.details[name] = {"volume_drift": drift, "max_surface_distance": float(dist.max()),
                             "nn_ratio_start": r0, "nn_ratio_end": r1,
                             "alive": int(res.alive[-1].sum()), "sequence_seconds": make}
        rows.append(Row("mcf", "Fig. 17", name, "max distance to the surface at the end / "
                        "size", "smooth, keeps its distribution", float(dist.max()), None,
                        _grid_label(sc.grid), len(sc.times), sec + make,
                        note=f"volume drift {drift:.1e}; spread {r0:.2f} -> {r1:.2f}; alive "
                             f"{int(res.alive[-1].sum())}/{res.alive.shape[1]}"))
        ctx.say(f"  {name}: volume drift {drift:.1e}")
        if sc.dim == 2:
            _flow_figure(ctx, sc, res, "fig17_mcf_2d.png", "Fig. 17 (2D): volume-preserving "
                         "mean curvature flow")
        else:
            _picture3d(ctx, res, sc, "fig17_mcf.png", "Fig. 17: volume-preserving mean "
                       "curvature flow")
    ctx.notes["mcf"] = (
        "Paper: 'the tracked points smoothly move from one frame to the next and maintain "
        "their distribution'. The sequence comes from Smereka's semi-implicit scheme with a "
        "fast-marching reinitialisation and a constant shift that restores the volume each "
        "step; the volume drift is that of the sequence.")
    return rows


def _exp_topology(ctx) -> list[Row]:
    """Fig. 18: two blobs merging and separating, tracked with 'delete' and with 'spring'."""

    if "blobs-merge" not in scenes.names():
        raise ImportError("the 'blobs-merge' scene is not available")
    from ..core import topology  # noqa: F401

    s = ctx.s
    sc = scenes.get("blobs-merge", grid=s["grid2"], frames=s["topo_frames"])
    rows = []
    fig = _figure(12, 8)
    T = len(sc.times)
    for j, strategy in enumerate(("delete", "spring")):
        _, res, sec = _track(sc, s["particles2"], on_lost=strategy)
        lost = int((~res.alive[-1]).sum())
        end = res.positions[-1]
        dist = _surface_distance(sc.levelset, end[res.alive[-1]], 1.0) / sc.size
        metric = ("particles removed" if strategy == "delete" else
                  "particles not back on the surface at the end")
        rows.append(Row("topology", "Fig. 18", f"blobs-merge, {strategy}", metric,
                        "stranded ones removed" if strategy == "delete" else "all come back",
                        float(lost), None, _grid_label(sc.grid), T, sec,
                        note=f"{res.alive.shape[1]} particles, at most "
                             f"{int((~res.alive).sum(axis=1).max())} lost at once; max "
                             f"distance of the followed ones at the end "
                             f"{dist.max() if len(dist) else float('nan'):.1e}"))
        for i, k in enumerate((int(np.argmin(res.alive.sum(axis=1))), T // 2, T - 1)):
            ax = fig.add_subplot(2, 3, 3 * j + i + 1)
            _draw2d(ax, sc.levelset, sc.grid, res, k=k, contours=(k,),
                    title=f"on_lost='{strategy}', t = {sc.times[k]:.2f}: "
                          f"{int((~res.alive[k]).sum())} lost")
            _zoom(ax, res.positions[0], pad=0.1)
        ctx.say(f"  blobs-merge {strategy}: {lost} lost at the end")
    fig.suptitle("Fig. 18: merging blobs (grey crosses: lost particles)", fontsize=10)
    ctx.save(fig, "fig18_topology.png")
    ctx.notes["topology"] = (
        "Paper: with projection alone a particle is stranded in the hole around the critical "
        "point; 'delete' removes such particles, 'spring' (a mass-spring system on the seeds) "
        "brings them back when the topology change is undone.")
    return rows


#: Tracker options of the pipeline before the robust defaults, for the real-data comparison:
#: the paper's hard normal constraint, centred differences across kinks and the values' time
#: differences for the normal speeds.
BEFORE = {"constraint": "hard", "normal_speeds": "values"}


def _real_track(sc, seeds, before: bool, **options):
    """Track ``seeds`` with today's defaults (and ``options``), or as before them:
    ``(result, seconds)``."""

    ls = sc.levelset
    eps = PAPER_EPS * float((sc.grid.upper - sc.grid.lower).max())
    kinks = getattr(ls, "kink_gradients", None)
    if before and kinks is not None:
        ls.kink_gradients = False  # an instance attribute over the class default
    try:
        tr = Tracker(ls, sc.grid, eps=eps, **(BEFORE if before else options))
        t0 = time.perf_counter()
        res = tr.track(seeds, sc.times)
        return res, time.perf_counter() - t0
    finally:
        if before and kinks is not None:
            del ls.kink_gradients


def _real_error(sc, res) -> float:
    """Mean distance at the last frame from the exactly moved seeds, over the scene's size."""
    err = np.linalg.norm(res.positions[-1] - sc.truth(res.positions[0], float(sc.times[-1])),
                         axis=1)
    return float(err.mean() / sc.size)


def _exp_real_data(ctx) -> list[Row]:
    """Sampled data as users bring it: a mesh SDF, solver output, re-distanced frames."""


    s = ctx.s
    rows, detail, shown = [], ctx.details.setdefault("real-data", {}), {}
    mesh = load_mesh(files("isotrack") / "data" / "spot_triangulated.obj")
    cases = [("spot-rotate", lambda: mesh_scene(mesh, "rotate", grid=s["real_grid3"],
                                                frames=s["real_frames"]))]
    for shape in ("ellipse", "zalesak"):
        for red in (False, True):
            cases.append((f"{shape}-{'fmm' if red else 'mac'}",
                          lambda shape=shape, red=red: advected_scene(
                              shape, grid=s["real_grid2"], frames=s["real_frames"],
                              redistance=red)))
    # an exact shape fast-marched every frame: re-distanced frames whose surface's own normal
    # speeds the default takes (normal_speeds="auto"); the values' speeds reported beside
    cases.append(("ellipse-fast-marched", lambda: fast_marched_scene(
        grid=s["real_grid2"], frames=s["real_frames"])))
    for name, make in cases:
        t0 = time.perf_counter()
        sc = make()
        made = time.perf_counter() - t0
        seeds = sc.seeds(0 if name.startswith("spot") else s["particles2"] * 3)
        out = {}
        for before in (True, False):
            res, sec = _real_track(sc, seeds, before)
            out[before] = (_real_error(sc, res), sec, res)
        floor = None
        if not name.startswith("spot"):
            floor = float(surface_floor(sc, seeds, float(sc.times[-1])).mean() / sc.size)
        (b, bsec, _), (a, asec, res) = out[True], out[False]
        shown[name] = (sc, out)
        detail[name] = {"before": b, "after": a, "floor": floor,
                        "seconds_before": bsec, "seconds_after": asec}
        target = "" if floor is None else (f"; surface floor {floor:.1e}, target "
                                           f"2.5 floor + 2e-4 = {2.5 * floor + 2e-4:.1e}")
        detail[name]["surface_speeds"] = bool(res.stats.get("surface_speeds"))
        if res.stats.get("surface_speeds"):  # what the differences of the values give
            vres, vsec = _real_track(sc, seeds, False, normal_speeds="values")
            detail[name]["values_speeds"] = _real_error(sc, vres)
            target += (f"; the surface's own normal speeds (with normal_speeds='values' "
                       f"{detail[name]['values_speeds']:.2e} in {vsec:.1f} s)")
        rows.append(Row("real-data", "-", name, "mean error at the last frame / size", None,
                        a, None, _grid_label(sc.grid), len(sc.times), asec + bsec + made,
                        note="before (hard constraint, centred differences, values' speeds): "
                             f"{b:.2e}"
                             + target + f"; tracking {bsec:.1f} s before, {asec:.1f} s after"))
        ctx.say(f"  {name}: before {b:.2e}, after {a:.2e}"
                + ("" if floor is None else f", floor {floor:.1e}"))
    fig = _figure(10, 5)
    sc, out = shown["zalesak-fmm"]
    truth = np.stack([sc.truth(out[False][2].positions[0], t) for t in sc.times])
    for j, before in enumerate((True, False)):
        e, _, res = out[before]
        ax = fig.add_subplot(1, 2, j + 1)
        _draw2d(ax, sc.levelset, sc.grid, res, truth=truth, title=(
            f"{'before' if before else 'after'}: mean error {e:.1e}"))
        _zoom(ax, np.concatenate([res.positions[0], res.positions[-1]]), pad=0.03)
    fig.suptitle("Zalesak's disk, MacCormack-advected and re-distanced every frame", fontsize=10)
    ctx.save(fig, "real_data_zalesak.png")
    sc, out = shown["spot-rotate"]
    _picture3d(ctx, out[False][2], sc, "real_data_spot.png",
               "Spot's signed distance under a rigid rotation: vertices tracked")
    ctx.notes["real-data"] = (
        "Sampled level sets whose derivatives are finite differences: Spot's signed distance "
        "under a rigid rotation, and SDFs advected by MacCormack steps (as a fluid solver "
        "writes them), then also re-distanced every frame by fast marching. 'Before' is the "
        "paper's hard normal constraint with centred differences and the values' time "
        "differences; 'ours' today's defaults (a reweighted normal penalty, one-sided "
        "differences at kinks, the surface's own normal speeds on re-distanced frames). The "
        "surface floor is the mean distance from the exactly moved point to the sequence's "
        "own surface. Where the "
        "defaults take the surface's own normal speeds (re-distanced frames: the ellipse "
        "moved exactly and fast-marched every frame, the re-distanced MacCormack ellipse), "
        "the figure with the differences of the values (Tracker(normal_speeds='values')) "
        "is given beside.")
    return rows


#: key -> (title, function); the report follows this order (that of section 5).
EXPERIMENTS = {
    "rigid": ("Rigid motions and Stam & Schmidt (5.1)", _exp_rigid),
    "linear": ("Linear non-rigid motions (5.1)", _exp_linear),
    "spot": ("A mesh's signed distance: Spot (5.1)", _exp_spot),
    "blob": ("Three-Gaussian blob (5.2)", _exp_blob),
    "bar": ("Articulated bar (5.2)", _exp_bar),
    "eps": ("Narrow band width (5.3)", _exp_eps),
    "levelset-function": ("Choice of level set function (5.3)", _exp_levelset_function),
    "square": ("Discontinuous derivatives (5.3)", _exp_square),
    "table1-space": ("Table 1, space (5.4)", _exp_table1_space),
    "table1-time": ("Table 1, time (5.4)", _exp_table1_time),
    "barycenter": ("Wasserstein shape interpolation (5.5)", _exp_barycenter),
    "mcf": ("Mean curvature flow (5.5)", _exp_mcf),
    "topology": ("Changing topology (5.6)", _exp_topology),
    "real-data": ("Real data: mesh SDFs, solver output, re-distanced frames", _exp_real_data),
}


# ------------------------------------------------------------------ driver
def run(out_dir, *, quick: bool = False, progress=print, only=None,
        overrides: dict | None = None) -> dict:
    """Run the section-5 experiments and write ``report.md``, ``metrics.json`` and figures.

    Parameters
    ----------
    out_dir : str or Path
        Created if missing.
    quick : bool
        Coarse grids and fewer frames (see :func:`settings`): minutes on two cores.
    progress : callable or None
        Called with one line of text per step.
    only : iterable of str, optional
        Keys of :data:`EXPERIMENTS` to run (default all).
    overrides : dict, optional
        Replacements for entries of :func:`settings` (e.g. ``{"grid3": 50}``).

    Returns
    -------
    dict
        What ``metrics.json`` holds: ``rows`` (one dict per table row, with
        ``status`` "ok", "not available: ..." or "failed: ..."), ``details``,
        ``figures``, ``settings``, ``seconds``.

    Examples
    --------
    >>> m = run("out", quick=True, only=["levelset-function"], progress=None)  # doctest: +SKIP
    >>> m["rows"][0]["case"]  # doctest: +SKIP
    'pinch-cubic'
    """
    keys = list(EXPERIMENTS) if only is None else list(only)
    bad = [k for k in keys if k not in EXPERIMENTS]
    if bad:
        raise ValueError(f"unknown experiment(s) {', '.join(map(repr, bad))}; choose from: "
                         f"{', '.join(EXPERIMENTS)}")
    base = settings(quick)
    unknown = sorted(set(overrides or {}) - set(base))
    if unknown:
        raise ValueError(f"unknown setting(s) {', '.join(map(repr, unknown))}; choose from: "
                         f"{', '.join(base)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctx = _Context(out, quick, progress)
    ctx.s.update(overrides or {})
    rows: list[Row] = []
    start = time.perf_counter()
    for i, key in enumerate(keys):
        title, fn = EXPERIMENTS[key]
        ctx.say(f"[{i + 1}/{len(keys)}] {title}")
        t0 = time.perf_counter()
        try:
            got = fn(ctx)
        except ImportError as e:
            got = [Row(key, "", key, "", status=f"not available: {e}")]
        except Exception as e:  # noqa: BLE001 - one failed experiment must not lose the rest
            got = [Row(key, "", key, "", status=f"failed: {type(e).__name__}: {e}")]
        rows.extend(got)
        ctx.say(f"      {got[0].status} in {time.perf_counter() - t0:.0f} s")
    total = time.perf_counter() - start
    metrics = {
        "quick": quick, "seconds": total, "settings": ctx.s, "table1_metric": TABLE1_METRIC,
        "rows": [dict(asdict(r), at_most_paper=r.compared) for r in rows],
        "details": ctx.details, "figures": ctx.figures, "notes": ctx.notes,
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "numpy": np.__version__},
    }
    with atomic_write(out / "metrics.json", ".json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=1, default=_json_default))
    with atomic_write(out / "report.md", ".md") as tmp:
        tmp.write_text(_report(rows, ctx, quick, total, keys))
    return metrics


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e6:
        return f"{int(v)}"
    return f"{v:.2e}"


def _report(rows, ctx, quick, total, keys) -> str:
    lines = [
        "# isotrack: the experiments of section 5, reproduced",
        "",
        f"Mode: {'quick (coarse grids)' if quick else 'full (the paper resolutions)'}; "
        f"{len(keys)} experiment(s) in {total:.0f} s on {platform.machine()} "
        f"({platform.python_version()}). Band half-width eps = 3/64 of the box unless stated.",
        "",
        "Errors are distances relative to the shape's size (its diameter at t = 0) unless the "
        "metric says otherwise. 'Stam & Schmidt' is [SS11] through the same integrator "
        "(`method=\"stam-schmidt\"`), given for the rigid scenes. "
        "'<= paper' compares ours with the paper's number where it gives one. Time is the "
        "wall time of the row's runs (ours and the baseline's), without the figures.",
        "",
        f"Table 1 metric: {TABLE1_METRIC}.",
        "",
        "| Experiment | Paper | Case | Metric | Paper's figure | Ours | Stam & Schmidt | "
        "<= paper | Grid | Frames | Time (s) | Note |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.status != "ok":
            lines.append(f"| {r.experiment} | {r.figure} | {r.case} | | | {r.status} | | | | | "
                         "| |")
            continue
        cmp_ = {None: "", True: "yes", False: "**no**"}[r.compared]
        lines.append(f"| {r.experiment} | {r.figure} | {r.case} | {r.metric} | "
                     f"{_fmt(r.paper)} | {_fmt(r.ours)} | {_fmt(r.baseline)} | {cmp_} | "
                     f"{r.grid} | {r.frames} | {r.seconds:.1f} | {r.note} |")
    lines += ["", "## Notes", ""]
    for key in keys:
        if key in ctx.notes:
            lines.append(f"- **{EXPERIMENTS[key][0]}**: {ctx.notes[key]}")
    worse = [r for r in rows if r.compared is False]
    if worse:
        lines += ["", "Rows above the paper's figure: " + "; ".join(
            f"{r.case} ({_fmt(r.ours)} vs {_fmt(r.paper)})" for r in worse) + ". See the notes."]
    lines += ["", "## Figures", ""] + [f"- `{f}`" for f in ctx.figures] + [""]
    return "\n".join(lines)
