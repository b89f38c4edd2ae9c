"""Motion through symmetry: weak Killing fields continued in time (core/continuity.py)."""

import numpy as np
import pytest

from isotrack import Tracker, scenes
from isotrack.core.continuity import Component, FrameModes, carry, frame_modes
from isotrack.scenes.affine import AXIS, _affine_scene
from isotrack.scenes.spin import BAR_STRAIGHT_UNTIL, ROUND_AT, SPIN_RATE


def spin_angles(P, axis=None, centre=0.5):
    """Unwrapped angle of points ``(T, n, d)`` about ``axis`` through ``centre`` (2D: e_z)."""
    y = P - centre
    if axis is None:
        a = np.arctan2(y[..., 1], y[..., 0])
    else:
        ax = np.asarray(axis, float) / np.linalg.norm(axis)
        u = np.cross(ax, [1.0, 0.0, 0.0] if abs(ax[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(ax, u)
        a = np.arctan2(y @ v, y @ u)
    return np.unwrap(a, axis=0)


def rotation_figures(sc, res, axis=None):
    """Total rotation of the tracked points / the truth's, and the points' angular
    velocity over the two steps around the round frame / the truth's."""
    P = res.positions
    truth = np.stack([sc.truth(P[0], t) for t in sc.times])
    a, b = spin_angles(P, axis).mean(axis=1), spin_angles(truth, axis).mean(axis=1)
    k = int(np.argmin(np.abs(sc.times - ROUND_AT)))
    dt = np.diff(sc.times)
    rate, rate_true = np.diff(a) / dt, np.diff(b) / dt
    step = slice(k - 1, k + 1)  # the steps into and out of the round frame
    return (a[-1] - a[0]) / (b[-1] - b[0]), (rate[step] / rate_true[step]).min()


# ------------------------------------------------------------- the second pass
def _modes(theta, s=(), weak_rtol=0.1, centroid=(0.5, 0.5)):
    """A 2D one-component summary: unit metric, weak directions = the rotation."""
    r = 3
    theta = np.asarray(theta, float)
    C = np.zeros((r, len(s)))
    C[2, :] = 1.0
    return FrameModes(np.full(2, 0.5), weak_rtol,
                      [Component(np.asarray(centroid, float), 0.2, np.eye(r), theta, C,
                                 np.asarray(s, float), C.copy())])


def test_exact_symmetry_between_two_frames_is_interpolated_linearly():
    """h = 0 inside, spins 1 and 2 fixed at the ends: the discrete harmonic interpolant."""
    chain = [_modes([0, 0, 1.0])] + [_modes([0, 0, 0.0], s=[0.0]) for _ in range(3)]
    chain += [_modes([0, 0, 2.0])]
    beta = carry(chain)
    got = [b[0][0] for b in beta[1:-1]]
    assert np.allclose(got, [1.25, 1.5, 1.75], atol=1e-10), got
    assert [len(b[0]) for b in (beta[0], beta[-1])] == [0, 0]


def test_spin_is_held_from_one_side_and_never_invented():
    chain = [_modes([0, 0, 0.0], s=[0.0]) for _ in range(4)] + [_modes([0, 0, 1.2])]
    got = [b[0][0] for b in carry(chain)[:-1]]
    assert np.allclose(got, 1.2, atol=1e-10), got  # held backwards, not extrapolated
    alone = [_modes([0, 0, 0.0], s=[0.0]) for _ in range(5)]  # nothing fixes the spin
    assert all(np.all(b[0] == 0) for b in carry(alone))


def test_what_a_frame_sees_weighs_by_its_visibility():
    """A weak frame that sees spin 0 between two frames spinning at 1: nearly 1 when it sees
    little (s << weak_rtol), nearly its own 0 when it sees almost as well as weak_rtol."""
    def middle(s):
        chain = [_modes([0, 0, 1.0]), _modes([0, 0, 0.0], s=[s]), _modes([0, 0, 1.0])]
        return carry(chain)[1][0][0]

    lo, mid, hi = middle(1e-4), middle(0.05), middle(0.0999)
    assert lo > 0.999 and hi < 0.01 and lo > mid > hi, (lo, mid, hi)
    assert 0.0 <= min(lo, mid, hi) and max(lo, mid, hi) <= 1.0  # a weighted mean


def test_the_carry_does_not_depend_on_the_frame_count():
    """One motion at 26, 51 and 101 frames over [0, 1]: a frame spinning at 1 at t = 0, then
    frames that see spin 0 faintly (s = 0.01). With their times the spin carried to t = 0.2
    and 0.5 is the same at every frame count (the sums are integrals, the continuous limit
    a decaying exponential); per frame (no times) it decays faster the more frames there
    are. 26 frames over [0, 1] at the default time scale are the per-frame weights."""
    def carried(n, timed):
        t = np.linspace(0.0, 1.0, n)
        chain = [_modes([0, 0, 1.0])] + [_modes([0, 0, 0.0], s=[0.01]) for _ in t[1:]]
        beta = carry(chain, t, 1 / 25) if timed else carry(chain)
        got = np.array([0.0] + [b[0][0] for b in beta[1:]])
        return np.interp([0.2, 0.5], t, got)

    timed = np.array([carried(n, True) for n in (26, 51, 101)])
    assert np.all(timed > 0.1), timed
    assert np.abs(timed / timed[-1] - 1).max() < 0.01, timed
    per_frame = np.array([carried(n, False) for n in (26, 51, 101)])
    assert np.allclose(per_frame[0], timed[0], rtol=1e-9)  # tau is the spacing of 26 frames
    assert per_frame[2, 0] < 0.5 * per_frame[0, 0], per_frame  # the old frame-count bias


def test_carry_checks_its_times():
    chain = [_modes([0, 0, 1.0]), _modes([0, 0, 0.0], s=[0.0]), _modes([0, 0, 1.0])]
    with pytest.raises(ValueError, match="times must increase"):
        carry(chain, [0.0, 0.5, 0.5], 0.04)


def test_components_far_apart_do_not_share_spin():
    a = _modes([0, 0, 1.0], centroid=(0.2, 0.2))
    b = _modes([0, 0, 0.0], s=[0.0], centroid=(0.8, 0.8))
    assert carry([a, b])[1][0][0] == 0.0


def test_visibility_is_the_symmetry_test_of_the_solve():
    """Directions frame_modes calls weak below symmetry_rtol are the null space the solve
    projects out (the same measure), and a round frame's spin direction is the rotation."""
    from isotrack.core._util import row_norms
    from isotrack.core.killing import stencil_blocks, tangent_basis
    from isotrack.core.solvers import visibility
    from isotrack.core.tracker import _slow_modes

    sc = scenes.get("ellipse-spin-round", grid=96, frames=51)
    tr = Tracker(sc.levelset, sc.grid)
    for t, n_null in ((0.5, 1), (0.3, 0)):
        band = tr.band(t)
        nrm = band.grad / row_norms(band.grad)[:, None]
        Z = tangent_basis(nrm)
        _, nbr, present = stencil_blocks(band)
        _, null = _slow_modes(band.points, nrm, Z, nbr, present, 1e-3, deflation=False)
        m = frame_modes(band, nrm, Z, np.zeros_like(band.points), nbr, present,
                        origin=np.full(2, 0.5), weak_rtol=0.1)
        (c,) = m.components
        assert null.shape[1] == n_null == int((c.visibility < 1e-3).sum())
        # the graph's components given instead of the graph (the tracker drops the graph
        # before its solve): the same floats
        from isotrack.core._kernels import components

        comps = components(nbr, present)
        assert np.array_equal(_slow_modes(band.points, nrm, Z, None, None, 1e-3,
                                          deflation=False, components=comps)[1], null)
        given = frame_modes(band, nrm, Z, np.zeros_like(band.points), None, None,
                            origin=np.full(2, 0.5), weak_rtol=0.1, components=comps)
        assert np.array_equal(given.components[0].weak, c.weak)
        # the visibility measured once, as the tracker's solve set-up does: the same floats
        vis = visibility(band.points, nrm, Z, comps)
        assert np.array_equal(_slow_modes(band.points, nrm, Z, None, None, 1e-3,
                                          deflation=False, vis=vis)[1], null)
        shared = frame_modes(band, nrm, None, np.zeros_like(band.points), None, None,
                             origin=np.full(2, 0.5), weak_rtol=0.1, vis=vis)
        assert np.array_equal(shared.components[0].weak, c.weak)
        assert np.array_equal(shared.components[0].visibility, c.visibility)
        assert c.weak.shape[1] == 1  # also weak at t = 0.3 (aspect ratio 1.07)
        w = c.weak[:, 0] / c.weak[2, 0]
        assert np.abs(w[:2]).max() < 1e-2  # the spin about the centre, not a translation


@pytest.mark.parametrize("d", [2, 3])
def test_moment_formulas_agree_with_the_killing_fields(d, rng):
    """Gram matrix, projections and fields from moments equal the plain R-matrix sums."""
    from isotrack.core.continuity import _gram, _killing_at, _project
    from isotrack.core.killing import killing_fields

    y = rng.normal(size=(50, d)) + 0.3
    R = killing_fields(y, center=np.zeros(d))  # (n, d, r), the reference
    r = R.shape[2]
    v = rng.normal(size=(50, d, 2))
    C = rng.normal(size=(r, 2))
    assert np.allclose(_gram(y), np.einsum("ndr,nds->rs", R, R) / 50, atol=1e-13)
    assert np.allclose(_project(y, v), np.einsum("ndr,ndj->rj", R, v) / 50, atol=1e-13)
    assert np.allclose(_killing_at(y, C), np.einsum("ndr,rj->ndj", R, C), atol=1e-13)


# ------------------------------------------------------------------ scenes
def test_ellipse_spinning_through_round_keeps_its_spin():
    """128^2, 51 frames, round at t = 0.5: the least-norm fields lose 5.6% of the turn and
    half the spin next to the round frame; continued in time, within 2% and 90%."""
    sc = scenes.get("ellipse-spin-round", grid=128, frames=51)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(60))
    total, rate = rotation_figures(sc, res)
    assert abs(total - 1) < 0.02, total
    assert rate > 0.9, rate
    off = Tracker(sc.levelset, sc.grid, temporal_symmetry=False).track(sc.seeds(60))
    total0, rate0 = rotation_figures(sc, off)  # the paper's least norm: the flaw
    assert total0 < 0.96 and rate0 < 0.1, (total0, rate0)


def test_ellipse_spinning_through_round_keeps_its_spin_from_values_only_frames(tmp_path):
    """The same ellipse as a user's file holds it (``make-scene``: values only, every
    derivative a finite difference): 100.3% of the turn and 1.01 of the spin next to the
    round frame (least norm: 95.4%, 0)."""
    from isotrack.cli import main
    from isotrack.core.levelset import SampledLevelSet

    path = tmp_path / "spin.npz"
    assert main(["make-scene", "ellipse-spin-round", "--grid", "128", "--frames", "51",
                 "--out", str(path)]) == 0
    sc = scenes.get("ellipse-spin-round", grid=128, frames=51)
    ls = SampledLevelSet.load(path)
    assert not ls.exact_derivatives
    total, rate = rotation_figures(sc, Tracker(ls).track(sc.seeds(60)))
    assert abs(total - 1) < 0.02, total
    assert rate > 0.9, rate
    off = Tracker(ls, temporal_symmetry=False).track(sc.seeds(60))
    total0, rate0 = rotation_figures(sc, off)
    assert total0 < 0.97 and rate0 < 0.1, (total0, rate0)


def test_ellipsoid_spinning_through_a_spheroid_keeps_its_spin():
    sc = scenes.get("ellipsoid-spin-spheroid", grid=36, frames=26)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(60))
    total, rate = rotation_figures(sc, res, axis=AXIS)
    assert abs(total - 1) < 0.02, total
    assert rate > 0.9, rate


@pytest.mark.parametrize("name", ["circle-rest", "sphere-rest", "sphere-spin"])
def test_shapes_symmetric_in_every_frame_get_no_spin(name):
    """At rest, or spinning where no frame can see it: the points stay where they are."""
    sc = scenes.get(name, grid=64 if name == "circle-rest" else 32, frames=11)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(40))
    assert res.alive.all()
    assert np.abs(res.positions - res.positions[0]).max() <= 1e-6


def test_spin_that_stops_is_not_carried_on():
    """An ellipse (3 : 1) spinning at 1.2 that stops between t = 0.1 and 0.2, while clearly
    elongated, and is round at t = 0.5: the frames after carry the rest the data show."""
    t0, width = 0.1, 0.1

    def angle(t):  # 1.2 t, then eased to a stop over [t0, t0 + width]
        s = np.clip((t - t0) / width, 0.0, 1.0)
        return 1.2 * (min(t, t0) + width * (s - s**3 + 0.5 * s**4))

    def omega(t):
        s = np.clip((t - t0) / width, 0.0, 1.0)
        return 1.2 * (1 - 3 * s**2 + 2 * s**3)

    k = np.log(3.0) / 2
    sgn = np.array([1.0, -1.0])
    J = np.array([[0.0, -1.0], [1.0, 0.0]])

    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    def S(t):
        return np.diag(np.exp(k * sgn * (1 - 2 * t) ** 2))

    def M(t):
        return rot(angle(t)) @ S(t)

    def Mdot(t):
        return omega(t) * J @ M(t) + rot(angle(t)) @ (S(t) * (k * sgn * (-4 * (1 - 2 * t))))

    sc = _affine_scene("stop", "", (0.2, 0.2), M, Mdot, lambda t: np.full(2, 0.5),
                       lambda t: np.zeros(2), rigid=False, grid=128, frames=51)
    h = 1e-6
    for t in (0.15, 0.4):
        assert np.allclose((M(t + h) - M(t - h)) / (2 * h), Mdot(t), atol=1e-6)
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(60))
    a = spin_angles(res.positions).mean(axis=1)
    rate = np.diff(a) / np.diff(sc.times)
    late = sc.times[:-1] >= t0 + width
    assert np.abs(rate[late]).max() < 0.05, rate[late]
    assert abs((a[-1] - a[0]) - angle(1.0)) < 0.02 * angle(1.0)


@pytest.mark.slow
@pytest.mark.parametrize("frames", [26, 51])
def test_bar_spin_before_the_bend_is_recovered_from_later_frames(frames):
    """The straight phase starts the sequence, so its spin comes from one side: carry_ends.
    Frames with s < 0.3 count as weak here (weak_rtol, default 0.05): the bar's first
    bent frames show a fraction of its spin (0.4 at s = 0.075, 0.9 at s = 0.2). At 51
    frames as at 26 (97% both; 70% at 51 frames with weights per frame)."""
    sc = scenes.get("bar-spin", grid=60, frames=frames)
    P = Tracker(sc.levelset, sc.grid, weak_rtol=0.3,
                carry_ends=True).track(sc.seeds(200)).positions
    truth = np.stack([sc.truth(P[0], t) for t in sc.times])
    k = int(np.searchsorted(sc.times, BAR_STRAIGHT_UNTIL + 1e-9)) - 1
    a = spin_angles(P, axis=[1.0, 0.0, 0.0])
    b = spin_angles(truth, axis=[1.0, 0.0, 0.0])
    turn, turn_true = (a[k] - a[0]).mean(), (b[k] - b[0]).mean()
    assert abs(turn_true - SPIN_RATE * sc.times[k]) < 1e-9
    assert abs(turn / turn_true - 1) < 0.1, (turn, turn_true)


def _paper_bar_far_error(sc, **opts):
    """Fig. 11 as ``reproduce`` measures it: the mean final distance to the truth, over the
    size, of the particles more than 1.5 radii (axially) from both joints."""
    from isotrack.experiments.reproduce import PAPER_EPS
    from isotrack.scenes.paper import bar_far_from_joints

    P = Tracker(sc.levelset, sc.grid, eps=PAPER_EPS, on_lost="keep",
                **opts).track(sc.seeds(150 if sc.grid.shape[0] <= 50 else 400)).positions
    err = np.linalg.norm(P[-1] - sc.truth(P[0], sc.times[-1]), axis=1) / sc.size
    return err[bar_far_from_joints(P[0])].mean()


@pytest.mark.parametrize("grid, frames", [(50, 26), pytest.param(75, 50, marks=pytest.mark.slow)])
def test_paper_bar_is_no_farther_off_with_the_default_continuity(grid, frames):
    """The paper's bar starts from rest: its nearly straight frames must not take the faint
    spin its first bent frames show about its axis. Its weak frames start the sequence, so
    by default they keep their own fields, at any weak_rtol. Carried from one side
    (carry_ends, without / 0.05 / 0.1 / 0.3): 1.306e-2 / 1.266e-2 / 1.290e-2 / 1.440e-2 at
    50^3 and 26 frames, 1.205e-2 / 1.197e-2 / 1.271e-2 / 1.464e-2 at 75^3 and 50 frames
    (reproduce's quick and full runs); as values-only frames at 75^3, 1.229e-2 without and
    1.278e-2 / 1.326e-2 / 1.486e-2."""
    sc = scenes.get("bar", grid=grid, frames=frames)
    off = _paper_bar_far_error(sc, temporal_symmetry=False)
    assert _paper_bar_far_error(sc) == off
    if grid == 50:
        assert _paper_bar_far_error(sc, weak_rtol=0.3) == off
        assert _paper_bar_far_error(sc, weak_rtol=0.3, carry_ends=True) > 1.05 * off


# ------------------------------------------------- what must not change
@pytest.mark.parametrize("name", ["ellipse-rotate-translate", "ellipsoid-screw"])
@pytest.mark.parametrize("weak_rtol", [0.1, 0.5])
def test_determined_frames_are_untouched(name, weak_rtol):
    """No weak direction: the fields are the per-frame solves, float for float. With
    weak_rtol = 0.5 the ellipsoid's least visible rotation (s ~ 0.18) would be weak, but
    the field is rigid (DETERMINED), so it is not."""
    sc = scenes.get(name, grid=60 if name.startswith("ellipse") else 30, frames=6)
    on = list(Tracker(sc.levelset, sc.grid, weak_rtol=weak_rtol).fields(sc.times))
    off = list(Tracker(sc.levelset, sc.grid, temporal_symmetry=False).fields(sc.times))
    for f, g in zip(on, off):
        assert not f.modes.has_weak
        assert np.array_equal(f.vertex_values, g.vertex_values)


def test_same_floats_in_threads_and_processes():
    sc = scenes.get("ellipse-spin-round", grid=64, frames=11)
    tr = Tracker(sc.levelset, sc.grid)
    seeds = sc.seeds(20)
    serial = tr.track(seeds)
    assert np.array_equal(serial.positions, tr.track(seeds, scheduler="threads:2").positions)
    assert np.array_equal(serial.positions, tr.track(seeds, scheduler=2).positions)


def test_resume_inside_a_weak_run_equals_the_uninterrupted_run():
    sc = scenes.get("ellipse-spin-round", grid=64, frames=21)
    tr = Tracker(sc.levelset, sc.grid)
    seeds = sc.seeds(20)
    full = tr.track(seeds)
    m = int(np.argmin(np.abs(sc.times - 0.5)))  # inside the weak run around the round frame
    part = type(full)(full.positions[: m + 1], full.alive[: m + 1], full.times[: m + 1],
                     offsets=full.offsets[: m + 1])
    again = tr.track(seeds, resume=part)
    assert np.array_equal(again.positions, full.positions)


def test_weak_rtol_is_checked():
    sc = scenes.get("circle-rest", grid=16, frames=2)
    with pytest.raises(ValueError, match="weak_rtol"):
        Tracker(sc.levelset, sc.grid, weak_rtol=1.5)


def test_command_line_switch(tmp_path):
    """`isotrack track --no-temporal-symmetry` gives the least-norm run, the default the other."""
    from isotrack.cli import main
    from isotrack.io import load_sequence

    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "ellipse-spin-round", "--grid", "48", "--frames", "11",
                 "--out", str(seq)]) == 0
    runs = {}
    for flag in ([], ["--no-temporal-symmetry"]):
        out = tmp_path / f"tracks{len(flag)}.npz"
        assert main(["track", str(seq), "--seeds", "20", "--quiet", "--out", str(out)] + flag) == 0
        with np.load(out) as z:
            runs[bool(flag)] = z["positions"]
    ls = load_sequence(seq)
    res = Tracker(ls, temporal_symmetry=False).track(runs[True][0])
    assert np.allclose(runs[True], res.positions, rtol=0, atol=1e-12)
    assert np.abs(runs[True] - runs[False]).max() > 1e-3  # the spin at the round frame


def _spin_2d(f):
    """Angular velocity of a 2D field about the box's centre (least squares)."""
    y, V = f.points - 0.5, f.vertex_values
    return np.mean(y[:, 0] * V[:, 1] - y[:, 1] * V[:, 0]) / np.mean((y**2).sum(axis=1))


def test_runs_longer_than_the_window_are_solved_in_pieces():
    """max_run bounds the frames held back; with ends each piece goes on from the last
    one's spin. Without, a run that outgrows the window has no right side in time: it
    passes as solved (its 21 frames here, the round one the 11th)."""
    from isotrack.core.continuity import carry_stream

    sc = scenes.get("ellipse-spin-round", grid=96, frames=51)
    tr = Tracker(sc.levelset, sc.grid)
    k = int(np.argmin(np.abs(sc.times - ROUND_AT)))
    raw = [tr.field(t) for t in sc.times]
    for max_run, ends, spins in ((64, False, True), (64, True, True), (5, True, True),
                                 (5, False, False)):
        fields = list(carry_stream(iter(raw), sc.grid, max_run=max_run, ends=ends))
        assert [f.time for f in fields] == list(sc.times)
        f = fields[k]
        assert f.modes.components[0].visibility[0] < 1e-3  # the round frame
        if spins:
            assert _spin_2d(f) > 0.9 * SPIN_RATE, (max_run, ends, _spin_2d(f))
        else:
            assert all(np.array_equal(a.vertex_values, b.vertex_values)
                       for a, b in zip(fields, raw))


@pytest.mark.parametrize("side", ["start", "end"])
def test_a_run_open_on_one_side_keeps_its_fields_unless_carry_ends(side):
    """Tracked from (or up to) the round frame, the weak run has a determined frame on one
    side only: by default its frames keep their least-norm fields (nothing is held into
    them that no second side confirms); with carry_ends the one side's spin is held."""
    sc = scenes.get("ellipse-spin-round", grid=64, frames=21)
    k = int(np.argmin(np.abs(sc.times - ROUND_AT)))
    times = sc.times[k:] if side == "start" else sc.times[: k + 1]
    off = list(Tracker(sc.levelset, sc.grid, temporal_symmetry=False).fields(times))
    on = list(Tracker(sc.levelset, sc.grid).fields(times))
    ends = list(Tracker(sc.levelset, sc.grid, carry_ends=True).fields(times))
    assert all(np.array_equal(a.vertex_values, b.vertex_values) for a, b in zip(on, off))
    r = 0 if side == "start" else -1  # the round frame
    assert abs(_spin_2d(off[r])) < 1e-6 * SPIN_RATE
    assert _spin_2d(ends[r]) > 0.9 * SPIN_RATE, _spin_2d(ends[r])
    weak = [f.modes.has_weak for f in on]
    assert [f.continuity for f in on] == ["open" if w else None for w in weak]
    assert [f.continuity for f in ends] == ["carried" if w else None for w in weak]
    assert {f.continuity for f in off} == {None}
    # what the run's summary says
    res = Tracker(sc.levelset, sc.grid).track(sc.seeds(8), times)
    assert res.stats["continuity"] == {"carried": 0, "open": sum(weak)}
    assert f"{sum(weak)} at the start or end kept their own fields" in res.summary()
    res = Tracker(sc.levelset, sc.grid, carry_ends=True).track(sc.seeds(8), times)
    assert res.stats["continuity"] == {"carried": sum(weak), "open": 0}
    assert f"{sum(weak)} took the spin" in res.summary()


def test_a_carried_frame_keeps_its_gradient_order():
    """The corrected field projects onto its frame's surface with the gradients it was
    solved with (values-only frames here take fourth-order ones)."""
    from isotrack.core.continuity import apply_correction

    sc = scenes.get("ellipse-spin-round", grid=64, frames=21)
    f = Tracker(sc.levelset, sc.grid).field(ROUND_AT)
    f.gradient_order = 4
    g = apply_correction(f, [np.ones(f.modes.components[0].weak.shape[1])])
    assert g is not f and g.gradient_order == 4
