"""The tracking pipeline: band -> Killing system -> solve -> integrate (docs/architecture.md).

Per frame (independent of every other frame):

1. F_t on the grid, distance by fast marching, the narrow band (``band.py``);
2. tangent frames Z, normal part w, the reduced system straight from the band's
   stencil (``killing.band_system``);
3. conjugate gradients preconditioned by a two-level method on aggregated
   Killing fields (``solvers/``; on a GPU with CuPy's modules) -> :class:`VelocityField`.

Frames can be solved several at once (threads, processes, a dask cluster:
``parallel.py``); the floats are the same.

Then, sequentially and cheaply, the exponential integrator with V-dot by a
forward difference between frames and the projection onto F = 0
(``integrate.py``).
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np

from . import formats, gpu
from ._util import release_free_memory, row_norms
from .band import narrow_band
from .baselines import baseline_velocity
from .continuity import CARRY_TIME, carry_stream, frame_modes, run_start
from .errors import InputError
from .field import VelocityField
from .integrate import antisymmetric_part, exponential_step, project_to_surface
from .killing import (
    band_stiffness,
    band_system,
    forget_graph,
    lumped_mass,
    normal_component,
    soft_constraint_system,
    stencil_blocks,
    stiffness_system,
    tangent_basis,
)
from .levelset import DT_SMOOTH_COARSE, FRAME_CACHE_BYTES, _check_times
from .parallel import (
    FRAME_BYTES_PER_VERTEX,
    MEMORY_SHARE,
    available_memory,
    cpu_count,
    default_scheduler,
    field_stream,
    frames_that_fit,
    parse_scheduler,
)
from .robust import HIGHER_ORDER_GAIN, RigidFit, rigid_consistency, robust_solve, speed_noise
from .solvers import SolveInfo, TwoLevel, check_solver, killing_coarse_space, solve
from .solvers import aggregate_size as aggregate_size  # kept importable here
from .solvers import slow_modes as _slow_modes
from .solvers import visibility as _visibility
from .topology import SpringStrategy

__all__ = ["Tracker", "TrackResult", "default_eps", "seed_warning"]

METHODS = ("akvf", "stam-schmidt", "normal")
ON_LOST = ("keep", "delete", "spring")
CONSTRAINTS = ("auto", "hard", "robust")
GRADIENT_ORDERS = ("auto", 2, 4)
#: ``Tracker(normal_speeds=)``. "surface" measures the surface's displacement along the normals
#: (root finding on each frame's multilinear interpolant) instead of differencing the values
#: in time, with the filtered normals at the closest points, less the filter's lean, and a
#: penalty that starts smoother (SURFACE_ROBUST_CELLS). Both parts are needed (at 80^2 /
#: 200^2 the surface's speeds with the plain filter end 0.370 / 0.072 %, the unbiased
#: normals with the values' speeds 0.057 / 0.062 %, both 0.041 / 0.0095 %). "auto" (the
#: default) takes it on the sequences that take the filter (re-distanced frames) where the
#: choice's frames say it fits (:meth:`Tracker._choose_surface_speeds`), "values" elsewhere.
#: Measured, mean final error / size
#: (``benchmarks/real_data.py``, "values" -> "auto", which takes "surface" on these, with
#: SURFACE_FILTER; the target 2.5 times the surface floor plus 2e-4 in brackets): an
#: ellipse moved exactly and fast-marched every frame, 21 frames, at 80^2 0.423 -> 0.036 %
#: (0.088 %), 120^2 0.137 -> 0.013 % (0.061 %), 160^2 0.072 -> 0.010 % (0.039 %), 200^2
#: 0.018 -> 0.0088 % (0.032 %); 41 frames at 120^2 0.118 -> 0.013 % (11 frames at 200^2,
#: far apart, keep "values": 0.027 %, 0.026 % forced); the same with an ellipsoid (21
#: frames) 0.870 -> 0.188 %
#: at 48^3 (0.229 %), 0.471 -> 0.082 % at 64^3 (0.134 %), 0.044 % at 80^3 (0.105 %;
#: 0.488 % while the kink test kept it from the filter: KINKED_MOTION). The MacCormack
#: ellipse
#: re-distanced every frame stays within its targets on every grid and frame count, and
#: gains on the finest: at 300^2 0.153 -> 0.136 % (26 frames), 0.201 -> 0.185 % (51),
#: 0.275 -> 0.215 % (101; 0.259 %, which "values" misses); on the coarser ones it ends
#: farther from the exact motion (200^2 0.116 -> 0.153 %, 51 frames 0.164 -> 0.208 %,
#: 100^2 0.210 -> 0.297 %) but nearer the data's own (0.115 -> 0.070 % at 200^2, with one
#: cell's filter): its
#: surface lags (it turns 0.9953 of the way, by the second
#: moments of its frames; the rigid motion that best carries its first surface onto its
#: last takes the points 0.194 % of the size from the exact one at 200^2:
#: ``isotrack.scenes.advected.motion_floor``), and the values' filtered normals lean so
#: that its data turn 1.003 of the frames' own rotation (1.006 at 100^2), which makes up
#: for part of the lag. "auto" leaves frames far apart with "values" (those that take the
#: five-frame differences of DT_SMOOTH_COARSE: MacCormack's ellipse at 200^2 with 11
#: frames, 0.034 %, would go to 0.046 %), and segmentations (their surfaces move 7
#: cells a frame, and the speeds are found at a quarter of the vertices: a disc of 10 px
#: moving 2.5 px a frame, tests/test_labels.py's, ends 2.4 px off its translation with
#: "surface" against 3.9 px with "values" at 6 frames, but 4.4 against 3.5 with 11 and 7.7
#: against 6.1 with 21), and solver output that is not re-distanced (no filter: the
#: MacCormack ellipsoid would go 0.131 -> 0.313 %). Cost:
#: the roots along the normal lines of four frames a field, and the longer length's extra
#: halvings: 1.1 to 1.2 times the time per frame of "values" (docs/choices.md).
NORMAL_SPEEDS = ("auto", "values", "surface")
#: ... "auto" takes them where they are found at at least this share of the vertices near
#: the surface (median over the choice's frames): 0.98-1.0 on re-distanced frames,
#: 0.23-0.25 on the segmented disc, whose surface moves 7.4 cells a frame.
SURFACE_FOUND = 0.9
#: The robust normal constraint (sampled data): smoothing length in grid cells, and
#: reweighting steps (isotrack.core.robust).
ROBUST_CELLS = 16.0
ROBUST_ITERATIONS = 3
#: ... and how often a smoothing length the user gives may be halved (the default lengths are
#: halved down to one cell: ``Tracker._robust``).
ROBUST_HALVINGS = 4
#: ... and the smoothing length the surface's own normal speeds start from
#: (the surface's own normal speeds), halved as far as ROBUST_CELLS's (to one cell) while the
#: residual exceeds the speeds' noise. Those speeds are clean (1 % RMS on the fast-marched
#: ellipse at 80^2, 6 % from the values), and what a shorter length follows of them is the
#: data's own change of shape, whose Killing completion slips the points along the
#: surface. Measured (mean final error / size, 16 -> 64 cells): the re-distanced
#: MacCormack ellipse at 200^2 0.192 -> 0.160 % (26 frames; target 0.191 %), 0.298 ->
#: 0.215 % (51; 0.222 %), at 300^2 0.348 -> 0.224 % (101; 0.259 %), at 100^2 0.349 ->
#: 0.299 % (26); the fast-marched ellipse 0.059 -> 0.041 % (80^2), 0.007 -> 0.0095 %
#: (200^2). 32 cells: 0.168 / 0.237 / 0.312 / 0.045 / 0.011 %; 128: 0.154 / 0.206 / 0.212 /
#: 0.294 / 0.040 / 0.0097 % (as 64's, the 100^2 ellipse and the 300^2 one in between).
SURFACE_ROBUST_CELLS = 64.0
ROBUST_ROUGH_RTOL = 1e-2
#: How far (in grid cells) the integrator's own point may sit off the projected one
#: (``Tracker(slack=...)``): each step projects onto F = 0 (section 4.3) for the
#: positions, but the next step starts from the stepped point moved back only to within
#: this distance of the surface. Projecting the integrator's point itself every step
#: moves it along the surface wherever the sampled gradient is wrong (thin parts,
#: creases), and that walk grows with the number of frames (the sampled rotating square
#: at 100^2: mean final error 0.31 / 0.17 / 0.40 % of the size at 26 / 51 / 101 frames;
#: with 0.1 cells 0.30 / 0.099 / 0.105 %). Larger slacks gain little more (0.25: 0.29 /
#: 0.10 / 0.10 %) and cost non-rigid flows, whose fields change across the band (the
#: Wasserstein barycenter's particles end less evenly spread: smallest over median
#: neighbour distance 0.68 at 0 and 0.66 at 0.1, 0.61 at 0.25). 0 is the paper's
#: projection of the integrator's point, and the default where gradients are exact (the
#: analytic bar of Fig. 11 moved by +0.6 % at 0.1, for nothing to gain).
SLACK_CELLS = 0.1
#: The filter (standard deviation in grid cells) whose normals ``gradient_order="auto"``
#: tries on values-only sequences that keep the centred gradient
#: (:meth:`Tracker.sequence_normal_filter`, :func:`isotrack.core.levelset.filtered_gradient_at`).
#: Measured (mean final error / size; RMS misfit ratio in brackets): re-distanced frames
#: gain, the ellipse of ``benchmarks/real_data.py`` at 200^2 0.495 -> 0.242 % (0.80), its
#: ellipsoid at 64^3 1.495 -> 0.821 % (0.94), the test suite's rotating and translating
#: ellipse at 120^2 0.280 -> 0.022 %. Wider filters help some and cost others (over 1.25
#: / 1.5 / 2 cells: the first 0.179 / 0.118 / 0.116 %, the ellipsoid 0.831 / 0.899 / 1.253 %,
#: the last 0.121 / 0.262 / 0.575 %), and the misfit does not rank the widths (two cells fit
#: the first and the last better than one), so one is tried. Where it is not taken its
#: ratio is 1.00 or more and it would cost: Zalesak's disk re-distanced (1.00) 0.466 ->
#: 1.41 %, the MacCormack ellipse (1.78) 0.034 -> 0.056 %, the MacCormack ellipsoid 0.130 ->
#: 0.285 %, Spot's SDF at 64^3 (which takes fourth order) 0.079 -> 0.275 %; a shear (no
#: rigid motion to fit) 1.000. Where it is taken, the filtered frames' normals at the
#: band vertices' closest points on the surface are tried next
#: (:meth:`Tracker.sequence_closest_normals`).
NORMAL_FILTER = 1.0
#: ... and the filter (grid cells) of the unbiased normals that go with the surface's own
#: normal speeds (:meth:`Tracker.sequence_surface_speeds`): their lean is taken off, so a
#: narrower filter loses less of the shape's curvature to what is left of it. Measured
#: (mean final error / size, 1 -> 0.75 cells): an ellipsoid moved exactly and fast-marched
#: every frame (21 frames) 0.347 -> 0.188 % at 48^3, 0.136 -> 0.082 % at 64^3, 0.064 ->
#: 0.044 % at 80^3 (targets 0.229 / 0.134 / 0.105 %, 2.5 times the surface floor plus
#: 2e-4); the ellipse 0.041 -> 0.036 % (80^2), 0.0095 -> 0.0088 % (200^2); the re-distanced
#: MacCormack ellipse 0.160 -> 0.153 % (200^2), 0.224 -> 0.215 % (300^2, 101 frames),
#: 0.299 -> 0.297 % and 0.183 -> 0.187 % (100^2, 26 and 11 frames), its ellipsoid 0.709 ->
#: 0.722 % (64^3). Half a cell: 0.029 / 0.0096 / 0.157 / 0.205 / 0.305 / 0.199 / 0.756 %
#: on the 2D and 64^3 rows.
SURFACE_FILTER = 0.75
#: ``gradient_order="auto"`` compares the two gradients on at most this many frames
#: spread over the sequence (:meth:`Tracker.sequence_gradient_order`).
ORDER_FRAMES = 5
#: ... and reads at most this many of each frame's vertices near the surface: every k-th
#: of them, in the grid's order, where there are more (an evenly spread sample: the
#: choice's statistics are a rigid fit of six unknowns and medians of RMS ratios). At
#: 256^3 the band holds 426k such vertices, and the whole choice took 8.3 s before the
#: first field, on one core (0.4 s a frame of a 21-frame run); grids up to about 128^3
#: (106k) read all of theirs, as before.
CHOICE_VERTICES = 120_000
#: ... and keeps the centred one on data with kinks in the band (more than ``KINKED_BAND``
#: of the vertices near the surface where the kink test takes one-sided differences: a
#: mesh's signed distance, 20-24 % on Spot and the bunny; none on smooth values) whose
#: surface moves more than ``KINKED_MOTION`` cells a frame (the RMS normal speed times the
#: frame step over the cell): there the rigid misfit is mostly the time differences', and
#: says little about the gradients. Measured (mean final error / size, second / fourth
#: order): Spot at 80^3 and 96^3 with 26 frames (0.31 and 0.37 cells a frame) 0.059 /
#: 0.081 % and 0.050 / 0.068 %; Zalesak's disk re-distanced at 100^2 with 11 frames (2.0
#: cells a frame, misfit ratio 0.9) 1.0 / 23 %, 6 of 100 particles lost. Below it fourth
#: order wins: Spot at 64^3 / 26 frames (0.25) 0.134 / 0.080 %, at 96^3 / 41 (0.235)
#: 5.3e-4 / 3.6e-4, the bunny at 64^3 / 51 (0.12) 0.163 / 0.105 %; the bunny at 64^3 / 26
#: (0.233) is the exception, 0.145 / 0.169 %. Smooth values take fourth order at any
#: speed (make-scene's ellipsoid at 64^3, 26 frames, 0.47 cells a frame: 1.7e-3 / 3.7e-4).
#: The filter is still tried on such data: fast marching's noise sets off the kink test
#: too (6.6-13 % on an ellipsoid moved exactly and fast-marched, 48^3-80^3), and at 80^3
#: (0.30 cells a frame) that took it back to the values' speeds, 0.064 -> 0.488 %. Spot
#: at 80^3 and 96^3 (26 frames) and Zalesak's disk above do not take the filter.
KINKED_BAND = 0.05
KINKED_MOTION = 0.28


#: The default band's half-width in 3D is at most this many grid cells (:func:`default_eps`).
#: The paper's 3/64 of the box is 6 cells at 128^3 and 12 at 256^3, where the band's
#: vertices then grow like the grid's volume, not its surface. Measured on make-scene's
#: rotating ellipsoid, values only: at 128^3 (51 frames) 6, 4 and 3 cells end 2.66e-4,
#: 2.91e-4 and 3.06e-4 of the size off (40, 27, 18 s); at 256^3 (11 frames) 6 cells end
#: 5.48e-2 off against 5.58e-2 with 12, in 113 s against 186 s and 5.6 against 7.8 GB.
EPS_CELLS_3D = 6.0
#: From bands of this many vertices (about 128^3) each field gives the C heap's free
#: memory back to the system once it is made (:func:`isotrack.core._util.release_free_memory`):
#: at 256^3 (448k vertices, two frames at once) the run's peak went from 2.10 to 1.68 GB.
#: Smaller bands keep it for the next frame, which would fault it in again (at 75^3 the
#: call takes 2-3 ms of a 0.15 s frame).
RELEASE_FROM_VERTICES = 100_000


def default_eps(grid) -> float:
    """The default band half-width on ``grid``: 3/64 of its longest side, at least 2 cells.

    In 3D at most ``EPS_CELLS_3D`` cells (6; the two agree up to 128^3).

    Examples
    --------
    >>> from isotrack import Grid
    >>> default_eps(Grid((75, 75), (0, 0), (1, 1))) == 3 / 64
    True
    >>> round(default_eps(Grid((16, 16), (0, 0), (1, 1))), 4)  # two cells of 1/15
    0.1333
    >>> round(default_eps(Grid((256,) * 3, (0,) * 3, (1,) * 3)) * 255, 6)  # six cells
    6.0
    """
    h = float(grid.spacing.max())
    eps = 3 / 64 * float(np.max(grid.upper - grid.lower))
    if grid.dim == 3:
        eps = min(eps, EPS_CELLS_3D * h)
    return max(eps, 2.0 * h)


@dataclass
class TrackResult:
    """Trajectories of tracked particles.

    Attributes
    ----------
    positions : (T, P, d) float
    alive : (T, P) bool
        False from the frame on which a particle could no longer be followed
        (it left the band, or sits where grad F vanishes); it keeps its last position.
    times : (T,) float
    faces : (F, 3) int or None
        Triangles of the seed mesh, where the seeds came from one.
    uv : (U, 2) float or None
        The seed mesh's texture coordinates, where it has them.
    face_uv : (F, 3) int or None
        Per-corner indices into ``uv`` (corner j of ``faces[f]`` has ``uv[face_uv[f, j]]``).
    texture : str or None
        The image file of the seed mesh's texture, where one was found.
    exact_positions : (T, P, d) float or None
        Where the sequence carries its exact motion: the positions the
        particles should have (the motion applied to ``positions[0]``).
    offsets : (T, P, d) float or None
        Where the integrator carries each particle on from, less its position
        (within ``Tracker.slack`` grid cells, :data:`SLACK_CELLS`): what a run
        resumed from these frames needs to continue exactly (without them it
        starts from the positions, the same within the slack).
    stats : dict
        Per-frame band sizes, timings (s: ``band``, ``assembly``, ``solve`` of each
        field, ``stepping`` of each step of the particles), solver iterations and residuals,
        and ``gradient_order``, the order of the fields' gradients (2 or 4), and
        ``normal_filter``, the filter of their normals in grid cells (0: none;
        :meth:`Tracker.sequence_normal_filter`), and ``closest_normals``, whether those
        normals are taken at each band vertex's closest point on the surface
        (:meth:`Tracker.sequence_closest_normals`), and ``surface_speeds``, whether their
        normal speeds are the surface's own (:meth:`Tracker.sequence_surface_speeds`), and
        ``time_agreement``, up to which relative difference their time derivatives take
        five frames (None: the default; :meth:`Tracker.sequence_time_agreement`), and
        ``continuity``, how many frames with weak directions took their spin from the
        frames around (``"carried"``) or kept their own fields (``"open"``: at the start
        or end of the times, without ``carry_ends``; :attr:`VelocityField.continuity`).
    """

    positions: np.ndarray
    alive: np.ndarray
    times: np.ndarray
    faces: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    texture: str | None = None
    exact_positions: np.ndarray | None = None
    offsets: np.ndarray | None = None

    def save(self, path) -> None:
        """Write the trajectories file (``.npz``, docs/formats.md), atomically."""
        formats.save_trajectories(path, self)

    def summary(self) -> str:
        """A few lines for people: frames, band size, time per frame, particles lost."""
        s = self.stats
        T, P = self.alive.shape
        lines = [f"frames: {T}   particles: {P}   alive at the end: {int(self.alive[-1].sum())}"]
        if s.get("band_vertices"):
            bv = np.asarray(s["band_vertices"])
            lines.append(f"band: {int(bv.mean())} vertices on average ({int(bv.min())}-"
                         f"{int(bv.max())})")
        if s.get("timings"):
            t = {k: np.mean(v) for k, v in s["timings"].items()}
            total = sum(t.values())
            lines.append("time per frame: {:.3f} s (band {:.3f}, assembly {:.3f}, solve {:.3f}, "
                         "stepping {:.3f})".format(total, t.get("band", 0), t.get("assembly", 0),
                                                   t.get("solve", 0), t.get("stepping", 0)))
        if s.get("gradient_order") == 4:
            lines.append("gradients: fourth-order differences (they fit this sequence's motion "
                         "better than centred ones)")
        if s.get("normal_filter"):
            where = (", at each vertex's closest point on the surface"
                     if s.get("closest_normals") else "")
            lines.append(f"normals: from the frames filtered over {s['normal_filter']:g} cell(s)"
                         f"{where} (they fit this sequence's motion better, as re-distanced "
                         "frames do)")
        if s.get("surface_speeds"):
            lines.append("normal speeds: from the surface's own displacement along the normals, "
                         "with unbiased filtered normals (they fit this sequence's motion "
                         "better; --normal-speeds values for the differences of the values)")
        if s.get("time_agreement"):
            lines.append(f"time derivatives: from five frames wherever they agree with three "
                         f"to {100 * s['time_agreement']:g} % (that fits this sequence's motion "
                         "better than the default 2 %)")
        if s.get("iterations"):
            it = np.asarray(s["iterations"])
            lines.append(f"solver iterations per frame: {it.mean():.0f} (max {it.max()})")
        cont = s.get("continuity") or {}
        if cont.get("carried"):
            lines.append(f"near-symmetric frames: {cont['carried']} took the spin that they "
                         "barely see from the frames around them")
        if cont.get("open"):
            lines.append(f"near-symmetric frames: {cont['open']} at the start or end kept their "
                         "own fields, with no spin about their symmetry (only the frames on one "
                         "side see it; --carry-ends gives them that side's spin)")
        warn = seed_warning(self)
        if warn:
            lines.append(f"WARNING: {warn}")
        if s.get("memory_note"):
            lines.append(f"memory: {s['memory_note']}")
        bad = s.get("not_converged", 0)
        if bad:
            lines.append(f"WARNING: the solver did not converge on {bad} frame(s)")
        return "\n".join(lines)


def seed_warning(result) -> str | None:
    """One line if the first projection moved seeds by more than a grid cell, else None."""
    moved, cell = result.stats.get("seed_distance"), result.stats.get("cell")
    if moved is None or cell is None:
        return None
    far = np.asarray(moved) > cell
    if not far.any():
        return None
    return (f"{int(far.sum())} of {len(far)} seeds were more than a grid cell ({cell:.3g}) "
            f"off the surface and were projected onto it (largest move {np.max(moved):.3g})")


class Tracker:
    """Track points on the zero level set of a level-set sequence.

    Parameters
    ----------
    ls : AnalyticLevelSet or SampledLevelSet
    grid : Grid, optional
        The background grid; default ``ls.grid`` for sampled sequences.
    eps : float, optional
        Narrow-band half-width, in domain units. Default: 3/64 of the grid
        box's longest side (the paper's 3/64 of the unit box), never less
        than two grid cells, so that coarse grids work too, and in 3D never
        more than six (finer grids than 128^3 then pay for their surface, not
        their volume; :func:`default_eps`).
    eps_bar : float, optional
        Radius cut out around critical points of F, in domain units; default ``eps / 4``.
    crit_rtol : float
        A vertex is critical where ``|grad F| <= crit_rtol * median |grad F|``.
    solver : {"auto", "deflated", "pcg", "cg"}, LinearOperator or callable
        Linear solver (see :mod:`isotrack.core.solvers`); "cg" is the paper's
        plain CG. A callable ``solver(A, b, rtol=rtol)`` returning ``x`` or
        ``(x, SolveInfo)`` replaces the solve of every frame.
    rtol : float, optional
        Relative residual at which the solve stops. Default: tied to the
        accuracy of the data, 1e-10 where grad F and dF/dt are exact
        (``ls.exact_derivatives``), 1e-4 where they are finite differences:
        there the field's discretisation error (3.2e-3 of the largest speed
        on the rotating ellipsoid sampled at 75^3, 3.1e-3 on the ellipse at
        200^2) dwarfs the solver's: 1e-4 moves the field by 1.7e-5 of its
        norm from a 1e-12 solve (6e-7 in 2D), leaves the field error as it
        is and the 2D tracks within 1e-6 of the size (4.951e-3 against
        4.950e-3 at 1e-6), in half the iterations (13 -> 6 at 75^3).
    method : {"akvf", "stam-schmidt", "normal"}
        Velocity model: the AKVF (the paper), or a baseline for comparison
        (:mod:`isotrack.core.baselines`) evaluated at the same band vertices and
        integrated by the same integrator.
    normal_smoothing : float, optional
        None (default): as ``constraint`` says (the paper's exact normal
        part ``-F_t grad F / |grad F|^2`` at every band vertex, eq. 10, or
        the robust penalty). A length (domain units): the normal constraint becomes a
        least-squares penalty weighed against the Killing energy, which
        smooths noise in the normal speeds over about that length
        (:func:`isotrack.core.killing.soft_constraint_system`); rigid
        motions stay exact. Sampled data get a reweighted penalty by default
        (``constraint``), which this length then replaces by a plain one.
    constraint : {"auto", "hard", "robust"}
        How the normal part is imposed. "hard": exactly at every band vertex
        (the paper, eq. 10). "robust": as a penalty against the Killing energy
        with smoothing length ``normal_smoothing`` (default ``ROBUST_CELLS``
        grid cells), each vertex weighed by Tukey's biweight of its residual,
        reweighted ``ROBUST_ITERATIONS`` times (:mod:`isotrack.core.robust`):
        vertices whose data disagree with the rest (a gradient across a kink,
        re-distancing noise) lose their say, and exact rigid data stay exact.
        "auto" (default): "robust" for sampled sequences whose derivatives
        are finite differences, "hard" for analytic level sets and data with
        exact derivatives; with ``normal_smoothing`` given, the plain
        penalty of that length (no reweighting).
    gradient_order : {"auto", 2, 4}
        Finite-difference gradients of sampled values (values only): 2, centred
        (one-sided at kinks, :attr:`SampledLevelSet.kink_gradients`); 4,
        fourth-order centred, the same everywhere; "auto" (default): one order
        for the whole sequence, chosen before the first field
        (:meth:`sequence_gradient_order`): the fourth-order one where its normals
        fit the normal speeds of a few frames better under the best rigid motion
        (:func:`isotrack.core.robust.rigid_consistency`, ``HIGHER_ORDER_GAIN``):
        exact samples of curved shapes (a mesh's signed distance, analytic
        values) take it, and their error then falls with more frames; solver
        output, whose values carry the scheme's own second-order error, keeps
        the second-order one. Data with stored gradients use those.
    normal_speeds : {"auto", "values", "surface"}
        The normal speeds of values-only data (finite differences): "values",
        ``-F_t / |grad F|`` from differences of the values in time;
        "surface", the surface's own displacement along each band vertex's
        normal line over five frames (:meth:`SampledLevelSet.vertex_surface_speeds`),
        with the normals of frames filtered over 3/4 cell at the vertices'
        closest points, less the filter's lean (:meth:`sequence_surface_speeds`),
        and a penalty that starts smoother (:data:`SURFACE_ROBUST_CELLS`).
        For frames whose surfaces are exact and whose values off them are
        rebuilt every frame (an exactly moved shape, a procedural model,
        fast-marched into distances), where it ends up to 10 times closer; see
        :data:`NORMAL_SPEEDS` for where it pays less (a solver's re-distanced
        output on coarse grids) or not at all (segmentations). "auto" (default):
        "surface" on sequences that take filtered normals (re-distanced frames,
        :meth:`sequence_normal_filter`) where, on the same few frames, its
        speeds are found at nearly every vertex and fit the best rigid motion
        better (:meth:`sequence_surface_speeds`); "values" elsewhere.
    symmetry_rtol : float
        A Killing field whose normal part on a band component is below this
        fraction of its tangential part is treated as a symmetry of the shape
        (Theorem 3): the field gets no component along it (least norm). The
        default 1e-3 also catches shapes that are symmetric up to sampling
        error (a re-distanced circle), whose spin the data cannot determine.
    temporal_symmetry : bool
        Continue the Killing fields that a frame barely determines (near
        symmetries, Theorem 3) from the frames around it, both ways in time,
        so that a spin is kept through the frames where the shape is
        (nearly) round (:mod:`isotrack.core.continuity`; the paper's future
        work, section 6). Applies to :meth:`fields` and :meth:`track`, not to
        a single :meth:`field`. False: every frame's own least-norm field.
    weak_rtol : float
        Killing fields whose normal part is below this fraction of their
        tangential part are weakly determined (unless the field is nearly
        rigid): ``temporal_symmetry`` weighs what the frame shows of them
        against its neighbours, the less the weaker; a frame without any is
        left as solved. Larger values carry spins through more of the frames
        that see them poorly: a thin bar's frames show 0.9 of its spin at
        0.2 and 0.4 at 0.075 (60^3), and ``weak_rtol=0.3`` with ``carry_ends``
        gives its straight phase 97% of the spin (21% at the default). A run of
        weak frames must not take up the whole sequence (the ellipsoid's
        spheroid phase sees its spin at s = 0.20 at most: 0.2 and more leave it
        without).
    carry_ends : bool
        Also continue a run of weak frames that starts or ends the times
        tracked (frames that see a spin on one side only): the spin of that side
        is held into it. Default False: such frames keep their own least-norm
        fields, since the data cannot tell a shape that spun before it came
        into view from one at rest that starts to turn with a twist (the
        paper's bar, Fig. 11, which starts from rest, ends 3% closer with it
        at 50^3 but 10% farther off at ``weak_rtol=0.3``, and as values-only
        frames at 75^3 4% farther off at the default threshold). Runs between
        two determined frames are continued either way.
    backend : {"numpy", "cupy"}
        Where the linear solve runs: this CPU, or an NVIDIA GPU with CuPy
        (:mod:`isotrack.core.gpu`; solvers "auto" and "pcg"). The band and the
        assembly stay on the CPU's compiled kernels; the fields agree to 1e-6.
    slack : float, optional
        How far (grid cells) the point the integrator carries on from may lie
        off the projected position: the positions are always projected onto
        F = 0; 0 projects the integrator's point too, every step (the paper,
        section 4.3). Default: ``SLACK_CELLS`` on sampled data whose gradients
        are finite differences (whose projections walk points along the
        surface at kinks), 0 where the gradient is exact (analytic level
        sets, sequences with stored derivatives), whose projections do not.
    on_lost : {"keep", "delete", "spring"}
        Particles that can no longer be followed (they left the band, or sit
        where grad F vanishes, section 5.6): "keep" freezes them at their last
        position, "delete" removes them (positions NaN from then on), "spring"
        pulls them back to the surface with a mass-spring system on the seeds
        (:mod:`isotrack.core.topology`).

    Examples
    --------
    >>> from isotrack import scenes
    >>> sc = scenes.get("ellipse-rotate", grid=60, frames=11)
    >>> tr = Tracker(sc.levelset, sc.grid)
    >>> res = tr.track(sc.seeds(8), sc.times)
    >>> bool(np.abs(res.positions[-1] - sc.truth(res.positions[0], sc.times[-1])).max() < 1e-6)
    True
    """

    def __init__(self, ls, grid=None, *, eps=None, eps_bar=None, crit_rtol=1e-2,
                 solver="auto", rtol=None, method="akvf", backend="numpy", on_lost="keep",
                 normal_smoothing=None, symmetry_rtol=1e-3, constraint="auto",
                 temporal_symmetry=True, weak_rtol=0.05, carry_ends=False, slack=None,
                 gradient_order="auto", normal_speeds="auto"):
        if grid is None:
            grid = getattr(ls, "grid", None)
            if grid is None:
                raise ValueError("an analytic level set needs a grid: Tracker(ls, grid)")
        if grid.dim != ls.dim:
            raise ValueError(f"the grid is {grid.dim}D but the level set is {ls.dim}D")
        check_solver(solver)
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if on_lost not in ON_LOST:
            raise ValueError(f"on_lost must be one of {ON_LOST}, got {on_lost!r}")
        if backend not in ("numpy", "cupy"):
            raise ValueError(f"backend must be 'numpy' or 'cupy', got {backend!r}")
        if backend == "cupy":
            if not (isinstance(solver, str) and solver in ("auto", "pcg")):
                raise ValueError(f"backend='cupy' solves with solver 'auto' or 'pcg', "
                                 f"not {solver!r}")
            gpu.array_modules("cupy")  # a clear error now, not at the first frame
        self.ls, self.grid = ls, grid
        eps = default_eps(grid) if eps is None else eps
        self.eps, self.eps_bar, self.crit_rtol = float(eps), eps_bar, float(crit_rtol)
        if rtol is None:
            rtol = 1e-10 if ls.exact_derivatives else 1e-4
        if not (np.isfinite(rtol) and 0 < rtol < 1):
            raise ValueError(f"rtol must be in (0, 1), got {rtol}")
        self.solver, self.rtol = solver, float(rtol)
        self.method, self.on_lost, self.backend = method, on_lost, backend
        if normal_smoothing is not None and not (np.isfinite(normal_smoothing)
                                                 and normal_smoothing > 0):
            raise ValueError(f"normal_smoothing must be a positive length, got {normal_smoothing}")
        self.normal_smoothing = None if normal_smoothing is None else float(normal_smoothing)
        self.symmetry_rtol = float(symmetry_rtol)
        if constraint not in CONSTRAINTS:
            raise ValueError(f"constraint must be one of {CONSTRAINTS}, got {constraint!r}")
        self.constraint = constraint
        if gradient_order not in GRADIENT_ORDERS:
            raise ValueError(f"gradient_order must be one of {GRADIENT_ORDERS}, "
                             f"got {gradient_order!r}")
        self.gradient_order = gradient_order
        if normal_speeds not in NORMAL_SPEEDS:
            raise ValueError(f"normal_speeds must be one of {NORMAL_SPEEDS}, "
                             f"got {normal_speeds!r}")
        self.normal_speeds = normal_speeds
        self._sequence_order = None  # sequence_gradient_order(), chosen at its first call
        self._sequence_filter = 0.0  # sequence_normal_filter(), chosen with the order
        self._sequence_closest = False  # sequence_closest_normals(), chosen with the filter
        self._sequence_surface = False  # sequence_surface_speeds(): the surface's own speeds
        self._sequence_time_agreement = None  # sequence_time_agreement(), chosen with them
        self.memory_note = None  # why scheduler="auto" ran fewer frames at once (fields())
        self._first_band = None  # (t, band, seen, seconds) that _auto_scheduler measured
        if not (np.isfinite(weak_rtol) and 0 < weak_rtol < 1):
            raise ValueError(f"weak_rtol must be in (0, 1), got {weak_rtol}")
        self.temporal_symmetry, self.weak_rtol = bool(temporal_symmetry), float(weak_rtol)
        self.carry_ends = bool(carry_ends)
        if slack is None:  # finite-difference gradients: their projections walk points
            slack = SLACK_CELLS if _finite_differences(ls) else 0.0
        if not (np.isfinite(slack) and slack >= 0):
            raise ValueError(f"slack must be a non-negative number of grid cells, got {slack}")
        self.slack = float(slack)

    # ------------------------------------------------------------- one frame
    def band(self, t: float, *, kinks=None, geometry=None):
        """The narrow band at time ``t`` (with F, grad F, dF/dt at its vertices).

        ``kinks``: for sampled sequences, whether gradients go one-sided at kinks
        (default: the sequence's ``kink_gradients``). ``geometry``: the
        ``geometry`` of a band at the same time, whose distances and simplices
        are taken as they are (only the derivatives and critical points are new).
        """
        return self._band(t, kinks=kinks, geometry=geometry)

    def _band(self, t, *, kinks=None, geometry=None, seen=None):
        """:meth:`band`; ``seen`` (a dict) keeps the grid values and the candidates' F and
        dF/dt, and where it holds them already (a band of the same geometry) only grad F is
        computed anew: the same floats, without reading five frames again."""
        opts = {} if kinks is None else {"kinks": kinks}
        data_opts = dict(opts)
        agreement = self.sequence_time_agreement() if self.method == "akvf" else None
        if agreement is not None:  # chosen before any band
            data_opts["time_agreement"] = agreement
        again = seen is not None and "F" in seen and hasattr(self.ls, "vertex_gradient")
        values = seen.get("values") if again else None
        if values is None:  # (given back during the first band's solves: read again)
            values = self.ls.grid_values(self.grid, t)

        def data(idx):
            if again and idx is seen["index"]:
                return seen["F"], self.ls.vertex_gradient(self.grid, t, idx, **opts), seen["dt"]
            F, G, D = self.ls.vertex_data(self.grid, t, idx, **data_opts)
            if seen is not None:
                seen.update(values=values, index=idx, F=F, dt=D)
            return F, G, D

        return narrow_band(self.grid, values, data, eps=self.eps, eps_bar=self.eps_bar,
                           crit_rtol=self.crit_rtol, geometry=geometry)

    def field(self, t: float) -> VelocityField:
        """The AKVF at time ``t`` (sections 3.6-4.1): one sparse solve on the band.

        The field's band is compact (:meth:`Band.compact`): the fields held while
        points are stepped and frames are solved ahead cost the band's memory, not
        the grid's (167 MB a field at 256^3 otherwise), and it no longer holds the
        vertex graph its system was assembled from (44 MB a field at 256^3; built
        again if asked for).
        """
        out = self._field(t)
        out.band = out.band.compact()
        forget_graph(out.band)
        if out.band.n_vertices >= RELEASE_FROM_VERTICES:
            release_free_memory()
        return out

    def _field(self, t: float) -> VelocityField:
        t0 = _time.perf_counter()
        first = self._first_band  # the band _auto_scheduler measured, if this is its time
        if first is not None and first[0] == t:
            self._first_band = None
            _, band, seen, spent = first
            t0 -= spent
        else:
            seen = {}  # F and dF/dt of the candidates, for a second band with other gradients
            band = self._band(t, seen=seen)
        geometry, band.geometry = band.geometry, None  # for a second band only: not shipped
        t1 = _time.perf_counter()
        if self.method != "akvf":
            V = baseline_velocity(self.method, self.ls, self.grid, t, band)
            t2 = _time.perf_counter()
            return VelocityField(band, V, time=t, info=SolveInfo(self.method, 0, 0.0, True),
                                 timings={"band": t1 - t0, "assembly": t2 - t1, "solve": 0.0})
        d = self.grid.dim
        order = self._gradient_order(band, t, seen)
        gnorm, normals = _unit_normals(band)
        robust = self._robust()
        stiffness = None
        if robust is not None:  # sampled data: a reweighted penalty (isotrack.core.robust)
            out = self._robust_field(band, t, normals, gnorm, robust, t0, t1, seen)
            if isinstance(out, VelocityField):
                out.gradient_order = order
                return out
            stiffness = out  # (K, components) of this band: the exact constraint's too
            # clean data, resolved beyond their noise: the exact constraint, with centred
            # differences (one-sided ones are rougher, which only the penalty forgives)
            # (and the critical points that go with them)
            if getattr(self.ls, "kink_gradients", False) and order == 2:
                critical = band.critical
                band = self._band(t, kinks=False, geometry=geometry, seen=seen)
                band.geometry = None
                self._filter_normals(band, t, seen)
                gnorm, normals = _unit_normals(band)
                if not np.array_equal(band.critical, critical):  # other simplices
                    stiffness = None
        hard = robust is not None or self.normal_smoothing is None
        if hard:  # the paper: exact normal part, tangential unknowns
            w = normal_component(band.grad, band.dt)
            frames = tangent_basis(normals)
            if stiffness is not None:  # K is geometry only: Z^T K Z from its blocks
                K, comps = stiffness
                A, rhs = stiffness_system(K, frames, w)
                stiffness = K = None  # not held through the solve
            else:
                A, rhs, nbr, present = band_system(band, frames, w)
                comps = _components(nbr, present)
        else:  # normal part as a penalty: all d components unknown
            blocks, nbr, present = stencil_blocks(band)
            mu = 4.0 / self.normal_smoothing**2
            speed = -band.dt / gnorm
            A, rhs = soft_constraint_system(blocks, nbr, present, normals, speed,
                                            lumped_mass(band), mu)
            comps = _components(nbr, present)
            frames = np.broadcast_to(np.eye(d), (band.n_vertices, d, d))
        q = frames.shape[2]
        _assembled(band, seen)
        nbr = present = None  # the rest reads the graph's components alone: the graph goes
        forget_graph(band)  # before the solve, as in _robust_field
        D, null, P, modules, vis = self._solve_setup(band, normals, frames, comps)
        t2 = _time.perf_counter()
        a, info = solve(A, rhs, solver=self.solver, rtol=self.rtol, block=q,
                        deflation=D, coarse=P, null_space=null, modules=modules)
        V = np.einsum("nda,na->nd", frames, a.reshape(-1, q))
        if hard:
            V += w
        A = P = D = blocks = None  # the solve's matrices are not held through the modes
        modes = self._modes(band, normals, V, vis)
        t3 = _time.perf_counter()
        out = VelocityField(band, V, time=t, info=info,
                            timings={"band": t1 - t0, "assembly": t2 - t1, "solve": t3 - t2})
        out.modes = modes
        out.gradient_order = order
        return out

    def _gradient_order(self, band, t, seen=None) -> int:
        """The order (2 or 4) of the gradients this frame's field is solved with: the
        sequence's (:meth:`sequence_gradient_order`). With 4, ``band.grad`` becomes the
        fourth-order gradient; the band's vertices and critical points stay those of the
        second-order one."""
        order = self.sequence_gradient_order()
        if order == 4:
            band.grad = self.ls.vertex_gradient(self.grid, t, band.vertices, order=4)
        self._filter_normals(band, t, seen)
        return order

    def _filter_normals(self, band, t, seen=None) -> None:
        """``band.grad`` in the directions of the filtered frames, where the sequence takes
        them (:meth:`sequence_normal_filter`); its lengths stay the data's own. Where the
        sequence takes the surface's own normal speeds (:meth:`sequence_surface_speeds`),
        ``band.dt`` becomes ``-|grad F|`` times them (so that ``-F_t / |grad F|`` is the
        surface's speed), wherever they are found. ``seen`` keeps both for a second band of
        the same vertices (the frames are filtered once a field)."""
        cells = self._sequence_filter
        if not cells:
            return
        kept = None if seen is None else seen.get("filtered")
        if kept is not None and np.array_equal(kept[0], band.vertices):
            n, speeds = kept[1:]
        else:
            n = self.ls.vertex_filtered_normals(self.grid, t, band.vertices, cells,
                                                closest=self._sequence_closest, values=band.F,
                                                unbiased=self._sequence_surface)
            speeds = (self.ls.vertex_surface_speeds(self.grid, t, band.vertices, n,
                                                    values=band.F)
                      if self._sequence_surface else None)
            if seen is not None:
                seen["filtered"] = (band.vertices, n, speeds)
        gnorm = row_norms(band.grad)
        band.grad = n * gnorm[:, None]
        if speeds is not None:  # -F_t = |grad F| times the normal speed
            band.dt = np.where(speeds[1], -speeds[0] * gnorm, band.dt)

    def sequence_gradient_order(self) -> int:
        """The order (2 or 4) of the finite-difference gradients of this sequence's fields.

        ``gradient_order`` 2 or 4: that one (2 where the data have exact gradients or
        are analytic). "auto": chosen once for the whole sequence, before any field, from
        up to ``ORDER_FRAMES`` frames spread over it (the ends left out, whose time
        differences are of lower order): the fourth-order gradient where the median over
        those frames of its normals' misfit to the best rigid motion of the frame's normal
        speeds, over the centred gradient's (:func:`isotrack.core.robust.rigid_consistency`
        at the vertices within ``eps`` of the surface), is below ``HIGHER_ORDER_GAIN``,
        unless the band holds kinks and the surface moves fast across the grid
        (``KINKED_BAND``, ``KINKED_MOTION``). One order for all frames: frames that mixed
        the two orders (chosen per frame, where the ratio hovers about the threshold)
        ended farther off than either (make-scene's rotating ellipsoid at 64^3, 26 frames:
        9.6e-4 of the size, against 1.7e-3 with the centred gradient and 3.7e-4 with fourth
        order on every frame). The choice depends on the data alone, so every scheduler's
        fields take the same.
        """
        if self._sequence_order is None:
            self._sequence_order = self._choose_gradient_order()
        return self._sequence_order

    def sequence_normal_filter(self) -> float:
        """The filter (grid cells; 0: none) of the frames whose directions this sequence's
        fields take for their normals (:func:`isotrack.core.levelset.filtered_gradient_at`).

        Chosen with the order (:meth:`sequence_gradient_order`, ``gradient_order="auto"``
        only), on the same frames: where the centred gradient is kept, the filter of
        :data:`NORMAL_FILTER` cells where its normals' RMS misfit to the best rigid motion
        of the normal speeds, over the centred gradient's (median over the frames), is
        below ``HIGHER_ORDER_GAIN``. Re-distanced frames take one: their
        directions carry fast marching's grid-locked error, which the misfit shows and the
        filter averages out; solver output, a mesh's exact distance and analytic samples
        fit worse filtered (corners and thin parts round off, and smooth values lose
        curvature), and a motion far from rigid fits alike (ratio 1).
        """
        self.sequence_gradient_order()
        return self._sequence_filter

    def sequence_closest_normals(self) -> bool:
        """Whether this sequence's filtered normals (:meth:`sequence_normal_filter`) are
        taken at each band vertex's closest point on the surface
        (``SampledLevelSet.vertex_filtered_normals(closest=True)``) instead of at the
        vertex itself.

        Chosen with the filter, on the same frames: where the filter is taken and the
        closest points' normals fit the best rigid motion of the normal speeds better
        (median RMS misfit ratio below ``HIGHER_ORDER_GAIN``). Frames re-distanced by
        fast marching from a solver's output take them: their values off the surface are
        marched outward from it, and their level sets' directions there drift from the
        surface's. Measured (mean final error / size): the re-distanced ellipse of
        ``benchmarks/real_data.py`` at 200^2, 26 frames, 0.242 -> 0.116 %; at 300^2
        0.519 -> 0.153 %, so that its error no longer grows with the grid.
        """
        self.sequence_gradient_order()
        return self._sequence_closest

    def sequence_surface_speeds(self) -> bool:
        """Whether this sequence's fields take the surface's own normal speeds
        (``SampledLevelSet.vertex_surface_speeds``: the displacement of the frames' zero sets
        along each band vertex's normal line, over five frames) instead of the differences
        of values ``-F_t / |grad F|``, with the filtered frames' normals at the closest
        points, less the filter's lean (``filtered_gradient_at(unbiased=True)``).

        ``normal_speeds="surface"`` on values-only data (finite differences), ``"values"``
        never; ``"auto"`` (default) where the filter is taken, the frames are not far apart
        (:meth:`sequence_time_agreement` keeps the default), and the speeds are found at
        ``SURFACE_FOUND`` of the vertices near the surface and fit the best rigid motion
        better than the values' (:meth:`_choose_surface_speeds`). See
        :data:`NORMAL_SPEEDS` for what it gains and costs.
        """
        self.sequence_gradient_order()
        return self._sequence_surface

    def sequence_time_agreement(self) -> float | None:
        """The relative difference up to which this sequence's time derivatives take five
        frames instead of three (``SampledLevelSet.vertex_data(time_agreement=)``), or
        None for the default (:data:`isotrack.core.levelset.DT_SMOOTH`, 2 %).

        Chosen with the gradients (``gradient_order="auto"``), on the same frames and
        before them (so that the normals are chosen with the speeds the fields will
        use), with the centred normals: :data:`~isotrack.core.levelset.DT_SMOOTH_COARSE`
        (20 %) where the normal speeds it gives fit the best rigid motion better (median
        RMS misfit ratio below ``HIGHER_ORDER_GAIN``). Frames far apart take it: their
        three-frame differences carry a rotation's curvature error larger than 2 %, so
        that the default took three frames where five are needed. Measured (mean final
        error / size): the MacCormack-advected ellipse at 200^2, 11 frames, 0.198 % ->
        0.034 %; an exactly moved ellipse fast-marched every frame (200^2, 11 frames)
        0.59 % -> 0.028 %. Re-distanced frames close together keep the default: there
        noise, not curvature, is what the two stencils disagree by.
        """
        self.sequence_gradient_order()
        return self._sequence_time_agreement

    def _choose_gradient_order(self) -> int:
        choice, ls = self.gradient_order, self.ls
        if (self.normal_speeds == "surface" and _finite_differences(ls)
                and hasattr(ls, "vertex_surface_speeds")):
            self._take_surface_speeds()
            return 4 if choice == 4 else 2
        if choice == 2 or not _finite_differences(ls) or not hasattr(ls, "vertex_gradient"):
            return 2
        if choice == 4:
            return 4
        T = 0 if getattr(ls, "times", None) is None else len(ls.times)
        if T == 0:
            return 2
        first, last = (2, T - 3) if T >= 5 else (1, T - 2) if T >= 3 else (0, T - 1)
        frames = np.unique(np.round(np.linspace(first, last, min(ORDER_FRAMES,
                                                                  last - first + 1))))
        centre = 0.5 * (self.grid.lower + self.grid.upper)
        h = float(self.grid.spacing.max())
        # (k, t, near, F, x, G2, D) of the frames whose misfit is finite, and each one's
        # fit to the centred normals (RigidFit: built once for every speed it meets)
        data, second, fits = [], [], []
        for k in frames.astype(int):
            t = float(ls.times[k])
            near = np.flatnonzero(np.abs(ls.grid_values(self.grid, t).reshape(-1)) <= self.eps)
            near = near[::-(-len(near) // CHOICE_VERTICES) or 1]  # (CHOICE_VERTICES)
            F, G2, D = ls.vertex_data(self.grid, t, near, kinks=False)
            x = self.grid.points(near) - centre
            fit = RigidFit(x, G2)
            misfit = fit.misfit(D)
            if np.isfinite(misfit) and misfit > 0:
                data.append((k, t, near, F, x, G2, D))
                second.append(misfit)
                fits.append(fit)
        if not data:
            return 2
        plain = [fit.misfit(D, rms=True) for (*_, D), fit in zip(data, fits)]
        if hasattr(ls, "vertex_dt"):  # frames far apart: five-frame time differences
            # first, so that the normals below are chosen with the speeds they will meet
            coarse = [ls.vertex_dt(self.grid, t, near, time_agreement=DT_SMOOTH_COARSE)
                      for _, t, near, *_ in data]
            with_coarse = [fit.misfit(Dc, rms=True) for fit, Dc in zip(fits, coarse)]
            if np.median(np.divide(with_coarse, plain)) < HIGHER_ORDER_GAIN:
                self._sequence_time_agreement = DT_SMOOTH_COARSE
                data = [(*d[:6], Dc) for d, Dc in zip(data, coarse)]
                plain = with_coarse
                second = [fit.misfit(D) for (*_, D), fit in zip(data, fits)]
        ratios, kinked, cells = [], [], []
        for (k, t, near, _, x, G2, D), misfit in zip(data, second):
            ratios.append(rigid_consistency(x, ls.vertex_gradient(self.grid, t, near, order=4),
                                            D) / misfit)
            one_sided = ls.vertex_gradient(self.grid, t, near, kinks=True)
            kinked.append(float(np.mean(np.any(one_sided != G2, axis=1))))
            step = np.diff(ls.times[max(k - 1, 0):k + 2]).mean()
            speed = D / np.maximum(row_norms(G2), 1e-300)
            cells.append(float(np.sqrt(np.mean(speed**2))) * step / h)
        # kinks and fast motion keep the centred gradient; the filter is still tried (fast
        # marching's noise sets off the kink test: 6.6-9.3 % of the vertices near an exactly
        # moved ellipsoid fast-marched at 64^3-80^3)
        fourth = not (np.median(kinked) > KINKED_BAND and np.median(cells) > KINKED_MOTION)
        if fourth and np.median(ratios) < HIGHER_ORDER_GAIN:
            return 4
        if hasattr(ls, "vertex_filtered_normals"):  # the filter only where second order stays
            def misfit_filtered(t, near, F, x, G2, D, closest):  # RMS, as `plain`
                n = ls.vertex_filtered_normals(self.grid, t, near, NORMAL_FILTER,
                                               closest=closest, values=F)
                return rigid_consistency(x, n * row_norms(G2)[:, None], D, rms=True)

            filtered = [misfit_filtered(*d[1:], False) for d in data]
            if np.median(np.divide(filtered, plain)) < HIGHER_ORDER_GAIN:
                self._sequence_filter = NORMAL_FILTER
                closest = [misfit_filtered(*d[1:], True) for d in data]
                if np.median(np.divide(closest, filtered)) < HIGHER_ORDER_GAIN:
                    self._sequence_closest = True
                    filtered = closest
                # frames far apart keep the values' (five-frame) differences: there the
                # surface's displacement along a normal line over five frames spans many
                # cells of a turning surface (MacCormack's ellipse at 200^2, 11 frames:
                # 0.034 % with the values', 0.046 % with the surface's)
                if (self.normal_speeds == "auto" and hasattr(ls, "vertex_surface_speeds")
                        and self._sequence_time_agreement is None):
                    self._choose_surface_speeds(data, filtered)
        return 2

    def _choose_surface_speeds(self, data, filtered) -> None:
        """``normal_speeds="auto"`` on filtered frames: the surface's own speeds
        (:meth:`sequence_surface_speeds`) where, on the choice's frames, they are found
        at nearly every vertex (median share at least ``SURFACE_FOUND``) and, with the
        unbiased normals at the closest points, fit the best rigid motion better than the
        chosen normals with the values' speeds (median RMS misfit ratio below
        ``HIGHER_ORDER_GAIN``). ``data``, ``filtered``: the frames' data and those
        misfits (:meth:`_choose_gradient_order`)."""
        ls, ratios, found = self.ls, [], []
        for (_, t, near, F, x, G2, D), before in zip(data, filtered):
            n = ls.vertex_filtered_normals(self.grid, t, near, SURFACE_FILTER, closest=True,
                                           values=F, unbiased=True)
            speed, ok = ls.vertex_surface_speeds(self.grid, t, near, n, values=F)
            g = row_norms(G2)
            surface = rigid_consistency(x, n * g[:, None], np.where(ok, -speed * g, D),
                                        rms=True)
            ratios.append(surface / before)
            found.append(float(np.mean(ok)))
        if np.median(found) >= SURFACE_FOUND and np.median(ratios) < HIGHER_ORDER_GAIN:
            self._take_surface_speeds()

    def _take_surface_speeds(self) -> None:
        """The sequence takes the surface's own speeds, with the unbiased normals at the
        closest points of the frames filtered over ``SURFACE_FILTER`` cells."""
        self._sequence_filter, self._sequence_closest = SURFACE_FILTER, True
        self._sequence_surface = True

    def _robust(self):
        """``(length, iterations, halvings)`` of the robust normal constraint, or None for the
        hard one.

        ``constraint="auto"``: robust on sampled data whose derivatives are finite
        differences (``not ls.exact_derivatives`` and a grid of samples), with the
        smoothing length ``ROBUST_CELLS`` cells (``SURFACE_ROBUST_CELLS`` with the
        surface's own speeds), which the solve may halve down to one cell; the paper's
        hard constraint on analytic data and on data with exact derivatives.
        ``normal_smoothing`` given: that length, halved at most ``ROBUST_HALVINGS`` times,
        and no reweighting unless ``constraint="robust"``.
        """
        mode = self.constraint
        if mode == "hard":
            return None
        sampled = _finite_differences(self.ls)
        if mode == "auto" and self.normal_smoothing is not None:
            return self.normal_smoothing, 0, ROBUST_HALVINGS
        if mode == "auto" and not sampled:
            return None
        if self.normal_smoothing is not None:
            return self.normal_smoothing, ROBUST_ITERATIONS, ROBUST_HALVINGS
        cells = SURFACE_ROBUST_CELLS if self._sequence_surface else ROBUST_CELLS
        # halved down to one cell from either start (16 cells: 4 times, 64: 6)
        return (cells * float(self.grid.spacing.max()), ROBUST_ITERATIONS,
                int(round(np.log2(cells))))

    def _robust_field(self, band, t, normals, gnorm, robust, t0, t1, seen):
        """The field with the reweighted normal penalty (:func:`.robust.robust_solve`), or,
        where it gives way to the exact constraint, ``(K, components)``: the band's stiffness
        as it was assembled (geometry only, for the exact constraint's reduced system).
        ``seen``: what :meth:`_band` kept for a second band (its grid values are given back
        during the solves)."""

        length, iterations, halvings = robust
        d = self.grid.dim
        nv = band.n_vertices
        frames = np.broadcast_to(np.eye(d), (nv, d, d))  # identity: a view (32 MB at 256^3)
        mass = lumped_mass(band)  # the band's vertex graph, which the stiffness reads too:
        _assembled(band, seen)  # the grid-sized arrays go back before K is built (300 MB
        K, nbr, present = band_stiffness(band)  # at 256^3: the frame's peak was here)
        comps = _components(nbr, present)
        speed = -band.dt / gnorm
        noise = speed_noise(speed, nbr, present) if iterations else None
        # the rest reads the components of the graph alone: the graph goes before the solve
        nbr = present = None  # (45 MB a frame at 256^3, two frames in their solves at once)
        forget_graph(band)
        D, null, P, modules, vis = self._solve_setup(band, normals, frames, comps)
        t2 = _time.perf_counter()
        # the two-level preconditioner of the first matrix serves every reweighting, and is
        # built again (the same prolongation) where the penalty grows 4 times: a shorter
        # smoothing length (the solves after a halving took 27-29 iterations with the
        # first one's, 14-15 with their own, on the last of a 75^3 shear's early frames)
        pre, stale = [], []  # [(the preconditioner, the device's matrix or None)]
        two_levels = P is not None  # (K, the shared stiffness, is in block rows)
        if two_levels:  # the preconditioner keeps what it needs of P (its aggregates):
            coarse, P = [P], None  # P's CSR is not held through the solve (37 MB at 256^3)
        reg = 1e-10 if null.shape[1] else 1e-14

        def two_level(A):
            """``(preconditioner, the matrix the solves take)``: built at the first solve
            (on a device, A's pattern sent once; its rewritten diagonal at each solve
            after), built again where stale."""
            if not pre:
                if modules is None:  # (block rows, SharedBlocks: Gauss-Seidel smoothing)
                    pre.append((TwoLevel(A, coarse.pop(), block=d, reg=reg), None))
                else:
                    xp, xsp, xla = modules
                    dev = gpu.DeviceBlockMatrix(A, modules)
                    pre.append((TwoLevel(dev.matrix, coarse.pop(), block=d, reg=reg, xp=xp,
                                         xsp=xsp, xla=xla, device=True), dev))
            elif pre[0][1] is not None:
                pre[0][1].update(A)  # A: the same block rows, their diagonal rewritten
            two, dev = pre[0]
            M = A if dev is None else dev.matrix
            if stale:  # A (the same matrix, rewritten) has the shorter length's penalty
                stale.clear()
                two.refresh(M)
            return two, M

        def solve_one(A, rhs, x0, rtol):
            rtol = self.rtol if rtol is None else max(rtol, self.rtol)
            if not two_levels:
                return solve(A, rhs, solver=self.solver, rtol=rtol, block=d, deflation=D,
                             coarse=P, null_space=null, x0=x0, modules=modules)
            two, M = two_level(A)  # built once (or refreshed), not at each solve
            if x0 is None and modules is None:  # the coarse solution, as "auto" starts
                x0 = two.coarse(rhs)
            return solve(M, rhs, solver="auto", rtol=rtol, null_space=null, x0=x0,
                         modules=modules, preconditioner=two)

        def first(A, rhs):  # the coarse solution: no iteration (solve_one starts from it)
            two = two_level(A)[0]
            if modules is None:
                return two.coarse(rhs)
            return gpu.to_host(two.coarse(modules[0].asarray(rhs)))

        V, info, _ = robust_solve(K, normals, speed, mass, 4.0 / length**2,
                                  solve_one, iterations=iterations, noise=noise,
                                  halvings=halvings, rough_rtol=ROBUST_ROUGH_RTOL,
                                  first=first if two_levels else None, overwrite=True,
                                  shortened=lambda: stale.append(True))
        if V is None:  # K as it was (robust_solve puts it back): for the exact constraint
            return K, comps
        pre.clear()  # the solve's matrices are not held through the modes (230 MB at 256^3)
        K = P = D = None
        out = VelocityField(band, V, time=t, info=info, timings={})
        out.modes = self._modes(band, normals, V, vis)
        t3 = _time.perf_counter()
        out.timings.update(band=t1 - t0, assembly=t2 - t1, solve=t3 - t2)
        return out

    def _solve_setup(self, band, normals, frames, comps):
        """``(deflation, null space, coarse space, array modules, visibility)`` of one frame's
        solve.

        The exact null space holds the shape's symmetries (Theorem 3); the coarse
        space the Killing fields of aggregates (``solver="auto"``); the array
        modules are CuPy's with ``backend="cupy"`` (isotrack.core.gpu), else None;
        the visibility (:func:`isotrack.core.solvers.visibility`, its tangential
        parts dropped) is what the null space was taken from, and what the
        continuity's summary of the frame reads.
        """
        vis = _visibility(band.points, normals, frames, comps)
        D, null = _slow_modes(band.points, normals, frames, None, None, self.symmetry_rtol,
                              deflation=self.solver == "deflated", vis=vis)
        vis.frame_part = None  # (nv, q, r) floats, not held through the solve
        P = (killing_coarse_space(band, frames, exact=self.ls.exact_derivatives)
             if self.solver == "auto" else None)
        modules = gpu.array_modules("cupy") if self.backend == "cupy" else None
        return D, null, P, modules, vis

    def _modes(self, band, normals, V, vis):
        """What the continuity pass needs of a frame (:mod:`isotrack.core.continuity`), or None."""
        if not self.temporal_symmetry:
            return None
        return frame_modes(band, normals, None, V, None, None, vis=vis,
                           origin=0.5 * (self.grid.lower + self.grid.upper),
                           weak_rtol=self.weak_rtol)

    # --------------------------------------------------------------- tracking
    def fields(self, times, *, scheduler=None, carry_time=None):
        """The fields at ``times``, in order (an iterator).

        ``scheduler`` says where the independent per-frame solves run: None
        (in this process, one after the other), ``"auto"`` (threads, one per
        core, for 3D grids and 2D bands of at least
        :data:`~isotrack.core.parallel.THREADS_2D_FROM` vertices; else None),
        ``"threads"`` (several at once in this process), ``"processes"`` or N
        (a local pool), or a dask
        scheduler address: see :func:`isotrack.core.parallel.field_stream`. The
        fields are the same floats whichever runs them.

        ``carry_time``: the time scale of the continuity through symmetric
        frames (:func:`isotrack.core.continuity.carry`); default
        :data:`~isotrack.core.continuity.CARRY_TIME` times the duration of ``times``.
        """
        times = np.asarray(list(times), dtype=float)
        if carry_time is None:
            carry_time = _carry_time(times)
        if scheduler == "auto":
            scheduler = self._auto_scheduler(times)
        else:
            self.memory_note = None  # a chosen scheduler: nothing was cut for memory
        try:
            if self.method == "akvf":
                self.sequence_gradient_order()  # once, here, not by every worker
            if scheduler is None:
                stream = (self.field(t) for t in times)
            else:
                stream = field_stream(self, times, scheduler)
            if self.temporal_symmetry and self.method == "akvf":
                stream = carry_stream(stream, self.grid, tau=carry_time, ends=self.carry_ends)
            yield from stream
        finally:
            self._first_band = None  # not held (nor shipped to workers) past this run

    def _auto_scheduler(self, times):
        """``scheduler="auto"``: :func:`.parallel.default_scheduler`, with no more frames at
        once than fit in memory.

        Each frame in flight takes about :data:`.parallel.FRAME_BYTES_PER_VERTEX` per band
        vertex (1.4 GB at 256^3); one per core would exhaust a laptop's memory on large
        grids. Where even bands of the whole grid would fit in :data:`.parallel.MEMORY_SHARE`
        of the available memory (beside the frame cache) nothing is computed; otherwise
        the first time's band is measured (the first field then takes it as its own) and
        the threads are as many as its frames fit (one: in this thread). The reason is
        kept in ``self.memory_note`` (the summary of :meth:`track` says it). Fields are the
        same floats however many run at once.
        """
        self.memory_note = None
        if len(times) == 0:
            return None
        if self.grid.dim == 2 and cpu_count() > 1:  # threads for bands large enough
            band = self._measured_first_band(times)
            return default_scheduler(2, band.n_vertices)  # (2D bands fit in memory)
        scheduler = default_scheduler(self.grid.dim)
        if scheduler is None:
            return scheduler
        _, n = parse_scheduler(scheduler)
        available = available_memory()
        if available is None or n < 2:
            return scheduler
        budget = MEMORY_SHARE * max(available - FRAME_CACHE_BYTES, 0)
        if n * FRAME_BYTES_PER_VERTEX * self.grid.n_vertices <= budget:
            return scheduler
        band = self._measured_first_band(times)
        frame = FRAME_BYTES_PER_VERTEX * band.n_vertices
        m = frames_that_fit(n, frame, budget)
        if m == n:
            return scheduler
        self.memory_note = (f"frames solved {m} at a time, not {n} (one per core): each "
                            f"takes about {frame / 1e9:.1f} GB and {available / 1e9:.1f} GB "
                            "is available (--threads N chooses)")
        return f"threads:{m}" if m > 1 else None

    def _measured_first_band(self, times):
        """The band of ``times[0]``, kept so that the first field takes it as its own (the
        same floats, not computed twice)."""
        t0, seen = _time.perf_counter(), {}
        band = self._band(float(times[0]), seen=seen)
        self._first_band = (float(times[0]), band, seen, _time.perf_counter() - t0)
        return band

    def track(self, seeds, times=None, *, faces=None, scheduler="auto", progress=None,
              on_frame=None, resume=None, max_seed_distance=None) -> TrackResult:
        """Track ``seeds`` (P, d) through ``times`` (default: the sequence's frames).

        Seeds off the surface are first projected onto F = 0 at the first time.
        How far each moved is ``result.stats["seed_distance"]`` (P,); seeds
        moved by more than a grid cell are counted in the summary's warning.
        ``max_seed_distance`` (domain units), if given, refuses seeds that
        lie farther than that from the surface (InputError naming how many
        and the farthest) instead of projecting them.
        ``faces`` (F, 3), the triangles of a seed mesh, are kept in the result
        (and used by ``on_lost="spring"``). ``progress``, if given, is called
        as ``progress(k, n_frames, alive_count)``. ``scheduler`` (default
        ``"auto"``) says where the per-frame fields are solved (:meth:`fields`);
        the result is the same floats whichever it is.

        ``on_frame(k, positions[:k+1], alive[:k+1])`` is called once each frame
        is done (to write partial results as the run goes); where ``on_frame``
        takes an ``offsets`` keyword it also gets ``offsets=offsets[:k+1]``
        (:attr:`TrackResult.offsets`, what ``resume`` continues from). ``resume``, a
        partial :class:`TrackResult` of the same seeds and times (its first
        frames), continues that run from its last frame; the result equals
        the uninterrupted run's exactly, since every frame is recomputed from
        the same data in the same order.
        """
        seeds = np.asarray(seeds, dtype=float)
        d = self.grid.dim
        if seeds.ndim != 2 or seeds.shape[1] != d or len(seeds) == 0:
            raise InputError(f"seeds must have shape (P, {d}) with P >= 1, got {seeds.shape}")
        if not np.all(np.isfinite(seeds)):
            raise InputError("seeds contain NaN or Inf")
        inside = self.grid.contains(seeds)
        if not inside.all():
            k = int(np.argmin(inside))
            raise InputError(f"seed {k} at {seeds[k].tolist()} lies outside the grid "
                             f"[{self.grid.lower.tolist()}, {self.grid.upper.tolist()}]")
        if times is None:
            times = self.ls.times
            if times is None:
                times = np.linspace(0.0, 1.0, 51)
        times = _check_times(np.asarray(times, dtype=float), "times")
        T, P = len(times), len(seeds)
        pos = np.empty((T, P, d))
        alive = np.zeros((T, P), dtype=bool)
        x, gnorm = project_to_surface(self.ls, seeds, times[0], iterations=10)
        ok = np.isfinite(x).all(axis=1) & self.grid.contains(x) & (gnorm > 0)
        x = np.where(ok[:, None], x, seeds)
        moved = row_norms(x - seeds)
        if max_seed_distance is not None:
            if not float(max_seed_distance) > 0:
                raise ValueError(f"max_seed_distance must be positive, got {max_seed_distance}")
            far = moved > float(max_seed_distance)
            if far.any():
                k = int(np.argmax(moved))
                raise InputError(f"{int(far.sum())} of {P} seeds lie farther than "
                                 f"{float(max_seed_distance):g} from the surface (largest "
                                 f"{moved[k]:.3g}: seed {k} at {np.round(seeds[k], 6).tolist()})")
        stats = {"band_vertices": [], "iterations": [], "residuals": [], "not_converged": 0,
                 "continuity": {"carried": 0, "open": 0},
                 "timings": {"band": [], "assembly": [], "solve": [], "stepping": []},
                 "seed_distance": moved, "cell": float(np.max(self.grid.spacing))}

        def record(f):
            stats["band_vertices"].append(f.band.n_vertices)
            stats["iterations"].append(f.info.iterations)
            stats["residuals"].append(f.info.residual)
            stats["not_converged"] += int(not f.info.converged)
            stats["gradient_order"] = f.gradient_order
            if f.continuity is not None:
                stats["continuity"][f.continuity] += 1
            for k, v in f.timings.items():
                stats["timings"][k].append(v)

        start = 0
        offsets = np.zeros((T, P, d))  # the integrator's points less the positions
        if resume is not None:
            start = self._check_resume(resume, times, P)
            pos[: start + 1] = resume.positions[: start + 1]
            alive[: start + 1] = resume.alive[: start + 1]
            # deleted particles (NaN) stay deleted; they are never stepped again
            x = np.where(np.isfinite(pos[start]), pos[start], resume.positions[0])
            ok = alive[start].copy()
            if resume.offsets is not None:
                offsets[: start + 1] = resume.offsets[: start + 1]
                offsets[start] = np.where(np.isfinite(offsets[start]), offsets[start], 0.0)
        slack = self.slack * float(np.max(self.grid.spacing))
        with_offsets = on_frame is not None and _takes_offsets(on_frame)
        spring = None
        if self.on_lost == "spring":
            spring = SpringStrategy(pos[0] if start else x, faces=faces, crit_rtol=self.crit_rtol)
        back = start
        if start and self.temporal_symmetry and self.method == "akvf":
            back = run_start(self.field, times, start)  # the weak run reaching frame start
        # the whole run's time scale, so that a resumed run carries as the whole one does
        stream = self.fields(times[back:], scheduler=scheduler, carry_time=_carry_time(times))
        for _ in range(start - back):
            next(stream)
        cur = next(stream)
        record(cur)
        for m in range(start, T):
            # the integrator's points: within the slack of the positions (SLACK_CELLS)
            off = offsets[m]
            y = x + off
            # one location on the grid per particle and step: it serves this frame's band
            # test and both fields' evaluations (the grid is the same, only the band differs)
            located = self.grid.locate(y)
            ok &= cur.contains(y, located=located)
            if np.any(off[ok]):  # and the positions themselves (out of a critical point's hole)
                ok[ok] = cur.contains(x[ok])
            pos[m], alive[m] = x, ok
            if self.on_lost == "delete":
                pos[m, ~ok] = np.nan
            if progress is not None:
                progress(m, T, int(ok.sum()))
            if with_offsets:
                on_frame(m, pos[: m + 1], alive[: m + 1], offsets=offsets[: m + 1])
            elif on_frame is not None:
                on_frame(m, pos[: m + 1], alive[: m + 1])
            if m == T - 1:
                break
            dt = times[m + 1] - times[m]
            nxt = next(stream)
            record(nxt)
            t_step = _time.perf_counter()
            p = y[ok]
            at_p = tuple(a[ok] for a in located)
            V, J = cur.evaluate(p, located=at_p)
            A = antisymmetric_part(J)
            # forward difference (exact for affine-in-t V)
            Vdot = (nxt(p, extend=True, located=at_p) - V) / dt
            stepped = exponential_step(p, V, Vdot, A, dt)
            # two Newton steps: from up to the slack off the surface onto it to round-off
            xn, gn = project_to_surface(self.ls, stepped, times[m + 1], iterations=2,
                                        order=nxt.gradient_order)
            good = np.isfinite(xn).all(axis=1) & self.grid.contains(xn) & (gn > 0)
            idx = np.flatnonzero(ok)
            x = x.copy()
            x[idx[good]] = xn[good]
            offsets[m + 1] = off  # the particles not stepped keep theirs
            offsets[m + 1, idx[good]] = _within(stepped[good] - xn[good], slack)
            ok[idx[~good]] = False
            if spring is not None:
                before = x
                x, ok = spring.apply(x, ok, self.ls, times[m + 1], nxt)
                offsets[m + 1, np.any(x != before, axis=1)] = 0.0  # moved by the springs
            stats["timings"]["stepping"].append(_time.perf_counter() - t_step)
            cur = nxt
        stats["normal_filter"] = self._sequence_filter  # the sequence's, chosen in fields()
        stats["closest_normals"] = self._sequence_closest
        stats["surface_speeds"] = self._sequence_surface
        stats["time_agreement"] = self._sequence_time_agreement
        if self.memory_note:
            stats["memory_note"] = self.memory_note
        return TrackResult(pos, alive, times, faces=faces, stats=stats, offsets=offsets)

    @staticmethod
    def _check_resume(resume, times, P) -> int:
        """Index of the frame a partial run continues from (its last frame)."""
        n = len(resume.times)
        if resume.positions.shape[1] != P:
            raise InputError(f"the run to resume tracks {resume.positions.shape[1]} particles, "
                             f"not {P}")
        if n == 0 or n > len(times) or not np.allclose(resume.times, times[:n], rtol=0,
                                                          atol=1e-12):
            raise InputError("the run to resume has other frame times than this sequence")
        offsets = getattr(resume, "offsets", None)
        if offsets is not None and np.shape(offsets) != np.shape(resume.positions):
            raise InputError(f"the run to resume has offsets of shape {np.shape(offsets)}, "
                             f"not that of its positions {np.shape(resume.positions)}")
        return n - 1


def _carry_time(times):
    """The continuity's time scale for a run at ``times``: CARRY_TIME of its duration."""
    span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    return CARRY_TIME * span if span > 0 else None


def _assembled(band, seen) -> None:
    """Give back a frame's grid-sized arrays once its system is assembled: the band's (made
    compact in place) and the grid values kept for a second band (read again if one is
    built). At 256^3 that is 300 MB less for each frame in its solve."""
    band.compact(in_place=True)
    if seen is not None:
        seen.pop("values", None)


def _components(nbr, present):
    """``(n_comp, label)``: the connected components of a band's vertex graph, which the
    null space and the continuity's modes read of it (numba loads with the first frame)."""
    from ._kernels import components

    return components(nbr, present)


def _finite_differences(ls) -> bool:
    """Whether ``ls`` is sampled on a grid with finite-difference derivatives (values only)."""
    return getattr(ls, "grid", None) is not None and not ls.exact_derivatives


def _within(d, radius: float):
    """Displacements ``d`` (n, dim) shortened to at most ``radius`` (their directions kept)."""
    n = row_norms(d)
    scale = np.where(n > radius, radius / np.maximum(n, 1e-300), 1.0)
    return d * scale[:, None]


def _takes_offsets(fn) -> bool:
    """Whether the callable ``fn`` accepts an ``offsets`` keyword."""
    import inspect

    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(q.name == "offsets" or q.kind is q.VAR_KEYWORD for q in params)


def _unit_normals(band):
    """``(|grad F|, grad F / |grad F|)`` at the band's vertices: (nv,), (nv, d)."""
    gnorm = row_norms(band.grad)
    return gnorm, band.grad / gnorm[:, None]
