"""The command line: round trip and one-line errors."""

import subprocess
import sys

import numpy as np
import pytest

from isotrack import scenes
from isotrack.cli import main
from isotrack.io import load_trajectories


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    path = tmp_path_factory.mktemp("seq") / "seq.npz"
    assert main(["make-scene", "ellipse-rotate", "--grid", "80", "--frames", "6",
                 "--out", str(path), "--exact-derivatives"]) == 0
    return path


def test_make_scene_track_roundtrip(seq, tmp_path, capsys):
    seeds = scenes.get("ellipse-rotate", grid=80, frames=6).seeds(12)
    np.save(tmp_path / "seeds.npy", seeds)
    out = tmp_path / "out.npz"
    assert main(["track", str(seq), "--seeds", str(tmp_path / "seeds.npy"),
                 "--out", str(out)]) == 0
    res = load_trajectories(out)
    assert res.positions.shape == (6, 12, 2) and res.alive.all()
    sc = scenes.get("ellipse-rotate", grid=80, frames=6)
    # sampled values are interpolated multilinearly in the projection: small, not round-off
    err = np.abs(res.positions[-1] - sc.truth(res.positions[0], 1.0)).max() / sc.size
    assert err < 1e-3
    assert "frames: 6" in capsys.readouterr().out


def test_track_with_a_number_of_seeds(seq, tmp_path):
    out = tmp_path / "out.npz"
    assert main(["track", str(seq), "--seeds", "25", "--out", str(out), "--quiet"]) == 0
    assert load_trajectories(out).positions.shape == (6, 25, 2)


def test_track_makes_the_sequence_choice_beside_the_seeds(seq, tmp_path, monkeypatch, capsys):
    """The one-time choice runs on another thread while the seeds are found (the same
    choice, off the run's critical path), and what it raises reaches the user as a
    one-line error."""
    import threading

    from isotrack import InputError
    from isotrack.core.tracker import Tracker

    names, choose = [], Tracker._choose_gradient_order
    monkeypatch.setattr(Tracker, "_choose_gradient_order", lambda self: names.append(
        threading.current_thread().name) or choose(self))
    out = tmp_path / "out.npz"
    assert main(["track", str(seq), "--seeds", "25", "--out", str(out), "--quiet"]) == 0
    assert names == ["isotrack-choice"]

    def fails(self):
        raise InputError("no choice")

    monkeypatch.setattr(Tracker, "_choose_gradient_order", fails)
    capsys.readouterr()
    assert main(["track", str(seq), "--seeds", "25", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no choice" in err[0], err


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def _good(n=40, T=3):
    sc = scenes.get("ellipse-rotate", grid=n, frames=T)
    s = sc.levelset.sample(sc.grid, sc.times)
    return dict(values=np.stack([s.frame(k) for k in range(T)]), times=sc.times,
                origin=sc.grid.lower, spacing=sc.grid.spacing)


def _bad_inputs(tmp_path):
    g = _good()
    cases = {}
    p = tmp_path / "text.npz"
    p.write_text("hello")
    cases["not an npz file"] = p
    cases["missing array 'times'"] = _write(tmp_path / "m.npz", **{k: v for k, v in g.items()
                                                                    if k != "times"})
    cases["'times' has 2 entries"] = _write(tmp_path / "s.npz", **{**g, "times": g["times"][:2]})
    cases["array 'values' must have shape"] = _write(tmp_path / "s1.npz",
                                                     **{**g, "values": np.zeros((3, 5))})
    v = g["values"].copy()
    v[1, 3, 4] = np.inf
    cases["NaN or Inf"] = _write(tmp_path / "n.npz", **{**g, "values": v})
    cases["not strictly increasing"] = _write(tmp_path / "t.npz",
                                              **{**g, "times": np.array([0.0, 0.5, 0.5])})
    cases["'spacing' must be positive"] = _write(tmp_path / "sp.npz",
                                                 **{**g, "spacing": np.array([0.1, 0.0])})
    cases["does not cross the grid"] = _write(tmp_path / "e.npz",
                                              **{**g, "values": np.abs(g["values"]) + 1})
    return cases


@pytest.mark.parametrize("speeds", ["values", "surface"])
def test_normal_speeds_reach_the_tracker(tmp_path, capsys, speeds):
    """``--normal-speeds`` on a values-only sequence (a fast-marched ellipse): the run takes
    the speeds asked for and says which, and the trajectories are those of
    ``Tracker(normal_speeds=...)``."""
    from isotrack import Tracker
    from isotrack.core.levelset import SampledLevelSet
    from isotrack.scenes.advected import fast_marched_scene

    sc = fast_marched_scene(grid=60, frames=7)
    path = tmp_path / "fm.npz"
    sc.levelset.save(path)
    np.save(tmp_path / "seeds.npy", sc.seeds(8))
    out = tmp_path / "out.npz"
    assert main(["track", str(path), "--seeds", str(tmp_path / "seeds.npy"), "--out", str(out),
                 "--normal-speeds", speeds]) == 0
    assert ("surface's own displacement" in capsys.readouterr().out) == (speeds == "surface")
    res = load_trajectories(out)
    ls = SampledLevelSet.load(path)
    want = Tracker(ls, normal_speeds=speeds).track(res.positions[0], ls.times)
    np.testing.assert_allclose(res.positions, want.positions, rtol=0, atol=1e-12)


def test_weak_rtol_reaches_the_tracker(tmp_path, capsys):
    """``--weak-rtol`` on a spin through a round frame (values only): the trajectories are
    those of ``Tracker(weak_rtol=...)``, not the default's; a value outside (0, 1) is a
    one-line usage error."""
    from isotrack import Tracker
    from isotrack.core.levelset import SampledLevelSet

    path, out = tmp_path / "spin.npz", tmp_path / "out.npz"
    assert main(["make-scene", "ellipse-spin-round", "--grid", "64", "--frames", "11",
                 "--out", str(path)]) == 0
    np.save(tmp_path / "seeds.npy", scenes.get("ellipse-spin-round", grid=64, frames=11).seeds(8))
    assert main(["track", str(path), "--seeds", str(tmp_path / "seeds.npy"), "--out", str(out),
                 "--weak-rtol", "0.3", "--quiet"]) == 0
    res = load_trajectories(out)
    ls = SampledLevelSet.load(path)
    want = Tracker(ls, weak_rtol=0.3).track(res.positions[0], ls.times).positions
    np.testing.assert_allclose(res.positions, want, rtol=0, atol=1e-12)
    default = Tracker(ls).track(res.positions[0], ls.times).positions
    assert np.abs(default - want).max() > 1e-6
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["track", str(path), "--seeds", "4", "--out", str(out), "--weak-rtol", "1.5"])
    err = capsys.readouterr().err
    assert "must be a number between 0 and 1, got 1.5" in err and "Traceback" not in err


def test_carry_ends_reaches_the_tracker(tmp_path):
    """``--carry-ends`` on a spin tracked from its round frame on (values only, the file cut
    there): the trajectories are those of ``Tracker(carry_ends=True)``, which differ from
    the default's (the first frames' least-norm fields)."""
    from isotrack import Tracker
    from isotrack.core.levelset import SampledLevelSet
    from isotrack.scenes.spin import ROUND_AT

    full, path, out = tmp_path / "full.npz", tmp_path / "spin.npz", tmp_path / "out.npz"
    assert main(["make-scene", "ellipse-spin-round", "--grid", "64", "--frames", "21",
                 "--out", str(full)]) == 0
    with np.load(full) as z:
        k = int(np.argmin(np.abs(z["times"] - ROUND_AT)))
        n = len(z["times"])  # every per-frame array cut at the round frame
        np.savez(path, **{name: (z[name][k:] if z[name].ndim and len(z[name]) == n else z[name])
                          for name in z.files})
    assert main(["track", str(path), "--seeds", "8", "--out", str(out), "--carry-ends",
                 "--quiet"]) == 0
    res, ls = load_trajectories(out), SampledLevelSet.load(path)
    want = Tracker(ls, carry_ends=True).track(res.positions[0], ls.times).positions
    np.testing.assert_allclose(res.positions, want, rtol=0, atol=1e-12)
    default = Tracker(ls).track(res.positions[0], ls.times).positions
    assert np.abs(default - want).max() > 1e-3


def test_bad_input_gives_one_line_and_no_output(tmp_path, capsys):
    for expected, path in _bad_inputs(tmp_path).items():
        out = tmp_path / "never.npz"
        code = main(["track", str(path), "--seeds", "5", "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert code == 2, expected
        assert len(err.splitlines()) == 1, err
        assert expected in err and path.name in err, err
        assert "Traceback" not in err
        assert not out.exists()
        assert not list(tmp_path.glob(".never.npz*"))  # no temporary left behind


def test_seeds_of_the_wrong_dimension(seq, tmp_path, capsys):
    np.save(tmp_path / "s3.npy", np.zeros((4, 3)))
    out = tmp_path / "o.npz"
    assert main(["track", str(seq), "--seeds", str(tmp_path / "s3.npy"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "s3.npy" in err and "shape (P, 2)" in err and not out.exists()


def test_console_script_reports_errors_without_traceback(tmp_path):
    p = tmp_path / "x.npz"
    p.write_text("nope")
    r = subprocess.run([sys.executable, "-m", "isotrack", "track", str(p), "--seeds", "3",
                        "--out", str(tmp_path / "o.npz")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "x.npz: not an npz file" in r.stderr
    assert "Traceback" not in r.stderr


def test_console_command_ends_without_teardown_but_loses_no_output(capsys, tmp_path):
    """The command's process skips the interpreter's teardown (cli.run): its exit code is
    main's, the whole of stdout reaches a pipe, and the exit handlers still run."""
    assert main(["scenes"]) == 0
    want = capsys.readouterr().out
    r = subprocess.run([sys.executable, "-m", "isotrack", "scenes"], capture_output=True,
                       text=True)
    assert r.returncode == 0 and r.stdout == want and len(want) > 200
    flag = tmp_path / "handler-ran"
    code = ("import atexit, pathlib, sys; from isotrack import cli; "
            f"atexit.register(pathlib.Path({str(flag)!r}).write_text, 'yes'); "
            "sys.argv = ['isotrack', 'track', '--no-such-option']; cli.run()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 2 and "--no-such-option" in r.stderr
    assert flag.read_text() == "yes"


def test_scenes_lists_every_scene(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    for name in scenes.names():
        assert name in out


def test_demo_runs_and_reports_the_error(tmp_path, capsys):
    assert main(["demo", "ellipse-rotate", "--grid", "80", "--frames", "11", "--particles",
                 "20", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "tracks.png").stat().st_size > 1000
    assert load_trajectories(tmp_path / "tracks.npz").positions.shape == (11, 20, 2)
    line = [s for s in out.splitlines() if s.startswith("tracking error")][0]
    assert float(line.split("mean ")[1].split(",")[0]) < 1e-6


def test_backend_cupy_without_cupy_is_one_line(seq, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "cupy", None)
    out = tmp_path / "o.npz"
    assert main(["track", str(seq), "--seeds", "4", "--out", str(out), "--backend", "cupy"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "backend='cupy' needs CuPy" in err, err
    assert not out.exists()
