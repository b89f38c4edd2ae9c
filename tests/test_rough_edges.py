"""The rough edges a new user hits, each with a test of its message."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
import pytest

from isotrack import InputError, Tracker, scenes
from isotrack.cli import build_parser, main
from isotrack.io import load_trajectories
from isotrack.io.mesh import Mesh, write_frames

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    path = tmp_path_factory.mktemp("seq") / "seq.npz"
    assert main(["make-scene", "ellipse-rotate", "--grid", "60", "--frames", "5",
                 "--out", str(path)]) == 0
    return path


# ------------------------------------------------------------ seeds far off the surface
def test_far_seeds_are_counted_in_a_warning_or_refused():
    sc = scenes.get("ellipse-rotate", grid=40, frames=3)
    seeds = sc.seeds(10)
    seeds[:3] += [0.2, 0.0]  # three seeds 0.2 off in a unit box (cells of 1/39)
    tr = Tracker(sc.levelset, sc.grid)
    res = tr.track(seeds, sc.times)
    moved = res.stats["seed_distance"]
    assert (moved > 1 / 39).sum() == 3
    warn = next(s for s in res.summary().splitlines() if s.startswith("WARNING"))
    assert re.search(r"3 of 10 seeds were more than a grid cell \(0\.0256\) off the surface "
                     r"and were projected onto it \(largest move 0\.\d+\)", warn), warn
    assert "WARNING" not in tr.track(sc.seeds(10), sc.times).summary()
    far = int((moved > 0.05).sum())
    assert far >= 1
    with pytest.raises(InputError, match=rf"{far} of 10 seeds lie farther than 0\.05 from the "
                                         r"surface \(largest 0\.\d+: seed \d at "):
        tr.track(seeds, sc.times, max_seed_distance=0.05)


def test_cli_seed_warning_and_max_seed_distance(seq, tmp_path, capsys):
    pts = scenes.get("ellipse-rotate", grid=60, frames=5).seeds(8)
    pts[0] += [0.0, 0.3]
    np.save(tmp_path / "s.npy", pts)
    out = tmp_path / "t.npz"
    assert main(["track", str(seq), "--seeds", str(tmp_path / "s.npy"), "--out", str(out),
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.startswith("isotrack: warning: 1 of 8 seeds were more than a grid cell")
    assert main(["track", str(seq), "--seeds", str(tmp_path / "s.npy"), "--out", str(out),
                 "--max-seed-distance", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "1 of 8 seeds lie farther than 0.1 from the surface" in err and "\n" not in err


# ------------------------------------------------------------ lost vertices in mesh files
def _read_ply(path):
    data = Path(path).read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    n = int(next(s for s in lines if s.startswith("element vertex")).split()[-1])
    props = [s.split()[1:] for s in lines if s.startswith("property") and "list" not in s]
    dt = np.dtype([(name, "<f8" if kind == "double" else "u1") for kind, name in props])
    return np.frombuffer(body[: n * dt.itemsize], dtype=dt), [p[1] for p in props]


def test_lost_vertices_are_flagged_in_ply_and_obj(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    mesh = Mesh(V, F, path="tet")
    pos = np.stack([V, V + 0.1])
    alive = np.array([[True] * 4, [True, False, True, True]])
    write_frames(tmp_path / "ply", mesh, pos, np.arange(2.0), alive=alive)
    rec, names = _read_ply(tmp_path / "ply" / "frame_0001.ply")
    assert names == ["x", "y", "z", "alive"]
    assert rec["alive"].tolist() == [1, 0, 1, 1]
    np.testing.assert_allclose(rec["x"], pos[1, :, 0])
    assert _read_ply(tmp_path / "ply" / "frame_0000.ply")[0]["alive"].tolist() == [1] * 4
    trimesh = pytest.importorskip("trimesh")
    back = trimesh.load(tmp_path / "ply" / "frame_0001.ply", process=False)
    assert back.metadata["_ply_raw"]["vertex"]["data"]["alive"].tolist() == [1, 0, 1, 1]
    write_frames(tmp_path / "obj", mesh, pos, np.arange(2.0), alive=alive, fmt="obj")
    text = (tmp_path / "obj" / "frame_0001.obj").read_text().splitlines()
    assert "# lost vertices (1-based): 2" in text
    assert not any("lost" in s for s in (tmp_path / "obj" / "frame_0000.obj").read_text()
                   .splitlines())


# ------------------------------------------------------------ make demo / make test
def test_make_demo_installs_the_package_and_make_test_the_test_tools():
    text = (ROOT / "Makefile").read_text()
    rules = dict(re.findall(r"^([$()\w.-]+):[^\n]*\n((?:\t[^\n]*\n)*)", text, flags=re.M))
    deps = dict(re.findall(r"^([\w-]+): ([^\n]*)$", text, flags=re.M))
    plain, tested = rules["$(STAMP)"], rules["$(TEST_STAMP)"]
    assert 'install --quiet -e .\n' in plain and "[test]" not in plain
    assert '-e ".[test]"' in tested
    assert deps["demo"] == "$(STAMP)"
    assert deps["test"] == "$(TEST_STAMP)" and "$(STAMP)" in text.split("$(TEST_STAMP):")[1]


# ------------------------------------------------------------ the command line
def test_version(capsys):
    from isotrack import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"isotrack {__version__}"


def test_progress_lines_when_not_a_terminal(seq, tmp_path, capsys, monkeypatch):
    import isotrack.cli as cli

    monkeypatch.setattr(cli, "PROGRESS_EVERY", 0.0)
    assert main(["track", str(seq), "--seeds", "10", "--out", str(tmp_path / "t.npz"),
                 "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: nothing
    assert main(["track", str(seq), "--seeds", "10", "--out", str(tmp_path / "t.npz")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert [s.split()[1] for s in lines] == [f"{k}/5" for k in range(1, 6)]
    assert all(re.fullmatch(r"frame \d/5  \d+\.\d\d s/frame  alive 10", s) for s in lines)
    monkeypatch.setattr(cli, "PROGRESS_EVERY", 1e9)  # a short run in a log: no lines
    assert main(["track", str(seq), "--seeds", "10", "--out", str(tmp_path / "t.npz")]) == 0
    assert capsys.readouterr().err == ""


def test_ctrl_c_says_what_is_saved_and_how_to_resume(seq, tmp_path, capsys, monkeypatch):
    out = tmp_path / "t.npz"
    real = Tracker.track

    def interrupted(self, seeds, times=None, *, on_frame=None, **kw):
        def stop(k, pos, alive):
            on_frame(k, pos, alive)
            if k == 1:
                raise KeyboardInterrupt
        return real(self, seeds, times, on_frame=stop, **kw)

    monkeypatch.setattr(Tracker, "track", interrupted)
    argv = ["track", str(seq), "--seeds", "10", "--out", str(out)]
    assert main(argv) == 130
    err = capsys.readouterr().err.strip()
    partial = tmp_path / "t.partial.npz"
    assert err == (f"isotrack: interrupted: 2 of 5 frames are saved in {partial}; continue "
                   f"with: isotrack track {seq} --seeds 10 --out {out} --resume")
    monkeypatch.setattr(Tracker, "track", real)
    assert main(argv + ["--resume", "--quiet"]) == 0  # the printed command goes on
    assert load_trajectories(out).positions.shape == (5, 10, 2) and not partial.exists()


def test_an_unknown_flag_is_named(seq, tmp_path, capsys):
    assert main(["track", str(seq), "--seeds", "5", "--output", "c.npz"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("isotrack track: error: unknown option --output (did you mean --out?); "
                   "see isotrack track --help")
    assert main(["make-scene", "ellipse-rotate", "--grdi", "20", "--out", "x.npz"]) == 2
    assert "unknown option --grdi (did you mean --grid?)" in capsys.readouterr().err
    # prefixes argparse accepts stay accepted
    assert main(["track", str(seq), "--seeds", "5", "--out", str(tmp_path / "t.npz"),
                 "--qui"]) == 0


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def test_every_command_and_option_has_help():
    parser = build_parser()
    sub = _subparsers(parser)
    helped = {a.dest for a in sub._choices_actions}
    assert helped == set(sub.choices), set(sub.choices) - helped
    missing = [f"{name} {a.option_strings or a.dest}" for name, p in sub.choices.items()
               for a in p._actions
               if not isinstance(a, argparse._HelpAction) and not a.help]
    assert not missing, missing


def test_no_internal_words_in_help():
    parser = build_parser()
    texts = [parser.format_help()] + [p.format_help() for p in _subparsers(parser).choices
                                      .values()]
    for text in texts:
        for word in ("issue", "DESIGN", "shared/", "TODO"):
            assert word not in text, (word, text[:80])
