"""``isotrack bench``: the report's fields and known answers (no timed assertions)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from isotrack import InputError, Tracker, scenes
from isotrack.cli import main
from isotrack.experiments import bench


@pytest.fixture(scope="module")
def report():
    return bench.run(grids3d=(24, 26), grids2d=(40,), frames=2, seeds=20, peers=False)


def test_report_fields(report):
    assert report["frames"] == 2 and report["eps"] == 3 / 64
    assert [(c["dim"], c["grid"]) for c in report["cases"]] == [(2, 40), (3, 24), (3, 26)]
    for c in report["cases"]:
        assert c["scene"] == bench.SCENES[c["dim"]]
        assert c["ratio"] > 0
        assert c["band_vertices"] > 0
        for name in ("paper-cg", "default"):
            r = c["runs"][name]
            assert set(r["mean"]) >= {"band", "assembly", "solve"}
            assert r["time_per_frame"] == pytest.approx(sum(r["mean"].values()))
            assert len(r["frames"]) == 2
            assert r["peak_bytes"] > 0 and r["bytes_per_vertex"] > 0
            assert r["warmup_s"] > 0 or name == "paper-cg"
            assert r["converged"]
        assert c["runs"]["paper-cg"]["iterations"] > 0  # plain CG from zero iterates
    assert set(report["growth"]) == {"default", "paper-cg"}
    assert report["growth"]["default"] is not None  # two 3D grids
    assert report["peers"] == {}  # peers=False
    assert any("bytes" in t["target"] for t in report["targets"])
    speed = report["machine"]["speed"]  # the machine's speed at the start and the end
    assert all(speed[w][k] > 0 for w in ("start", "end") for k in ("memory_ms", "interpreter_ms"))
    assert "machine speed (compare" in bench.format_report(report)
    json.dumps(report, allow_nan=False)  # machine-readable as it is


def test_rigid_field_errors_small(report):
    """Rigid motions: both configurations give the exact velocity (up to the solver)."""
    for c in report["cases"]:
        for name in ("paper-cg", "default"):
            assert c["runs"][name]["error"] < 1e-6, (c["grid"], name)
        assert c["default_vs_paper"] < 1e-6
        assert c["runs"]["default"]["track_error"] < 1e-6  # over the particles followed
        assert c["runs"]["default"]["track_alive"] > 0.5


def test_paper_field_matches_tracker():
    """The paper's COO assembly and plain CG give the default's field (eq. 12 both ways)."""
    sc = scenes.get("ellipse-shear", grid=40, frames=2)
    tr = Tracker(sc.levelset, sc.grid)
    f, g = bench.paper_field(tr, 0.5), tr.field(0.5)
    assert f.info.method == "cg" and f.info.converged
    np.testing.assert_array_equal(f.band.vertices, g.band.vertices)
    err = np.linalg.norm(f.vertex_values - g.vertex_values) / np.linalg.norm(g.vertex_values)
    assert err < 1e-7
    assert set(f.timings) == {"band", "assembly", "solve"}


def test_peers_hook(monkeypatch):
    seen = []

    def fake(case):
        seen.append(case["scene"].name)
        return {"per_frame_s": 1.0}

    def missing(case):
        raise ImportError("no module named pycpd")

    monkeypatch.setitem(bench.PEERS, "fake", fake)
    monkeypatch.setitem(bench.PEERS, "pycpd", missing)
    assert {"fake", "pycpd"} <= set(bench._registered_peers())
    rep = bench.run(grids3d=(), grids2d=(30,), frames=1, seeds=0, baselines=False,
                    peers={"fake": fake, "pycpd": missing})
    assert seen == ["ellipse-rotate"]
    res = rep["peers"]["ellipse-rotate 30"]
    assert res["fake"] == {"per_frame_s": 1.0}
    assert "pycpd" in res["pycpd"]["skipped"]
    assert "peers:" in bench.format_report(rep)


def test_paper_frames_subset():
    rep = bench.run(grids3d=(), grids2d=(30,), frames=3, paper_frames=1, seeds=0,
                    baselines=False)
    runs = rep["cases"][0]["runs"]
    assert len(runs["paper-cg"]["frames"]) == 1 and len(runs["default"]["frames"]) == 3
    assert rep["cases"][0]["default_vs_paper"] < 1e-6


def test_growth_exponent_known_answer():
    """The fit recovers time = c * n^1.5 exactly."""
    cases = [{"dim": 3, "runs": {"default": {"band_vertices": n, "time_per_frame": 2e-6 * n**1.5}}}
             for n in (1e3, 4e3, 2e4)]
    assert bench._growth(cases, "default") == pytest.approx(1.5)
    assert bench._growth(cases[:1], "default") is None


def test_coarse_grid_rejected():
    with pytest.raises(InputError, match="bench grid 10 is too coarse"):
        bench.run(grids3d=(10,), grids2d=(), frames=1)
    with pytest.raises(InputError, match="at least 1 frame"):
        bench.run(grids3d=(), grids2d=(40,), frames=0)


def test_cli_json(capsys):
    assert main(["bench", "--json", "--user-runs", "none", "--grid", "0", "--grid-2d", "30",
                 "--frames", "2", "--no-peers"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["mode"] == "full" and rep["cases"][0]["grid"] == 30
    assert rep["cases"][0]["ratio"] > 0


def test_cli_table_and_out(capsys, tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "--user-runs", "none", "--grid", "0", "--grid-2d", "30", "--frames",
                 "1", "--out", str(out), "--no-peers", "--no-baselines"]) == 0
    text = capsys.readouterr().out
    assert "speed ratio paper/default" in text and "paper-cg" in text
    assert "stam-schmidt" not in text
    assert json.loads(out.read_text())["cases"][0]["scene"] == "ellipse-rotate"


def test_cli_errors(capsys):
    assert main(["bench", "--user-runs", "none", "--grid", "12", "--grid-2d", "0"]) == 2
    assert "bench grid 12 is too coarse" in capsys.readouterr().err
    assert main(["bench", "--user-runs", "none", "--grid", "0", "--grid-2d", "30",
                 "--scene-2d", "nope"]) == 2
    assert "unknown scene 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "--grid", "a,b"])
    assert "must be grid sizes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "--user-runs", "ellipse-rotate:40:x:3"])
    assert "expected SCENE:GRID:FRAMES:SEEDS" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "--user-paper-frames", "-1"])
    assert "must be a non-negative integer, got -1" in capsys.readouterr().err


def test_cli_user_run_without_the_paper_configuration(capsys):
    assert main(["bench", "--json", "--grid", "0", "--grid-2d", "0", "--no-peers",
                 "--user-runs", "ellipse-rotate:30:5:4", "--user-paper-frames", "0",
                 "--user-repeat", "3"]) == 0
    u = json.loads(capsys.readouterr().out)["user_runs"][0]
    assert u["paper"] is None and u["grid"] == 30 and u["frames"] == 5
    assert len(u["wall_s_runs"]) == 3 and u["wall_s"] == np.median(u["wall_s_runs"])
    assert "(runs " in bench._wall_range(u) and bench._wall_range(dict(u, wall_s_runs=[1])) == ""
    assert len(u["speed_runs"]) == 3 and all(sp["interpreter_ms"] > 0 for sp in u["speed_runs"])
    assert "; Python reference " in bench._wall_range(u)  # the machine's phase beside the runs


def test_sequence_on_two_processes_gives_the_same_floats(monkeypatch):
    """The parallel whole-sequence run is timed and must match the serial one exactly."""
    monkeypatch.setattr(bench, "TARGETS", (("2D 40^2 time", "time2d40", 1.0),))
    rep = bench.run(grids3d=(), grids2d=(40,), frames=2, seeds=10, peers=False,
                    baselines=False, track_frames=6, workers=2)
    d = rep["cases"][0]["runs"]["default"]
    assert d["track_frames"] == 6 and d["track_workers"] == 2
    assert d["track_parallel_identical"] and d["track_threads_identical"]
    assert d["track_parallel_s_per_frame"] > 0 and d["track_threads_s_per_frame"] > 0
    (t,) = [t for t in rep["targets"] if "2D" in t["target"]]
    assert t["value"] == min(d["track_s_per_frame"], d["track_parallel_s_per_frame"],
                             d["track_threads_s_per_frame"])
    text = bench.format_report(rep)
    assert "processes (same floats)" in text and "threads (same floats)" in text
    with pytest.raises(InputError, match="workers"):
        bench.run(grids3d=(), grids2d=(40,), frames=1, workers=-1)


def test_user_run_reports_the_whole_command_and_its_split():
    u = bench.user_run("ellipse-rotate", 40, 21, 12, paper_frames=1)
    assert (u["dim"], u["grid"], u["frames"], u["seeds"]) == (2, 40, 21, 12)
    assert u["wall_s"] > 0 and u["wall_s_per_frame"] == pytest.approx(u["wall_s"] / 21)
    assert set(u["split"]) == {"band", "assembly", "solve", "stepping"}
    assert all(v > 0 for v in u["split"].values())
    # the fresh process reads the file, starts up and writes: more than the frames alone
    assert u["wall_s_per_frame"] > u["split"]["solve"]
    # its short twin (the first SHORT_FRAMES frames) splits the wall time into the run's
    # start-up and what each frame adds, and both runs are that split's
    n = bench.SHORT_FRAMES
    start, after = u["startup_s"], u["after_startup_s_per_frame"]
    assert u["short_wall_s"] == pytest.approx(start + n * after)
    assert u["wall_s"] == pytest.approx(start + 21 * after)
    # values only: finite differences in time over 21 frames (3.2e-2 of the size)
    assert u["alive"] == 1.0 and u["error"] < 0.1
    assert u["paper"]["frames"] == 1 and u["paper"]["iterations"] > u["iterations"]
    if hasattr(os, "wait4"):  # the child's own peak: an interpreter with numpy, under 2 GB
        assert 30e6 < u["peak_rss_bytes"] < 2e9
    rep = {"mode": "custom", "eps": 3 / 64, "frames": 21, "rtol": 1e-4,
           "machine": {"cpus": 2, "numpy": np.__version__}, "cases": [], "growth": {},
           "targets": bench._targets([], {}, [u]), "peers": {}, "wall_s": 1.0,
           "user_runs": [u]}
    text = bench.format_report(rep)
    assert "runs as a user makes them" in text and "ellipse-rotate 40^2" in text
    assert f"{start:6.2f} {after:7.4f}" in text  # the start and after columns
    assert "peak GB" in text
    big = dict(u, grid=256, scene="ellipsoid-rotate", wall_s_per_frame=2.0,
               peak_rss_bytes=int(2e9))
    got = {t["target"].split(":")[1].strip(): t["met"] for t in bench._targets([], {}, [big])}
    assert got == {"wall time per frame (s)": True,
                   "peak memory of the process (GB)": False}
    assert "issue" not in text.lower()


@pytest.mark.skipif(not hasattr(os, "wait4"), reason="Unix: the resource module")
def test_a_user_run_s_peak_memory_is_its_own_not_the_bench_s():
    """A child that fills 120 MB: its peak is 120 MB and an interpreter's, whatever the bench
    itself holds (Linux counts the parent's memory in a direct child's ru_maxrss)."""
    import sys

    held = np.ones(400_000_000 // 8)  # the bench after its in-process runs
    child = "import numpy as np; a = np.ones(120_000_000 // 8); a[:] = 2"
    code, _, peak = bench._run_measured([sys.executable, "-c", child], dict(os.environ))
    assert code == 0 and 120e6 < peak < 120e6 + 150e6, peak
    assert held.sum() > 0


def test_fine_3d_user_runs_get_no_paper_configuration():
    """The full bench's 256^3 user run (its targets: 3 s a frame, 1.5 GB) runs without the
    paper configuration, whose band and assembly would take tens of GB there."""
    assert ("ellipsoid-rotate", 256, 21, 500) in bench.USER_FULL
    assert bench._user_paper_frames(3, 256, 1) == 0
    assert bench._user_paper_frames(3, 75, 1) == 1
    assert bench._user_paper_frames(2, 400, 2) == 2
    assert {t[1] for t in bench.TARGETS} >= {"user_ellipsoid-rotate_256",
                                              "user_peak_ellipsoid-rotate_256"}
