"""`isotrack track` writes every frame as it goes; `--resume` ends as an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from isotrack import Tracker
from isotrack.cli import main


@pytest.fixture
def sequence(tmp_path):
    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "ellipsoid-rotate-translate", "--grid", "28", "--frames", "9",
                 "--out", str(seq)]) == 0
    return seq


def interrupt_after(monkeypatch, frame, seen):
    """Make Tracker.track stop (as Ctrl-C would) once ``frame`` is done; record the frames."""
    original = Tracker.track

    def track(self, seeds, times=None, **kw):
        on_frame = kw["on_frame"]

        def hook(k, positions, alive, offsets=None):  # the integrator's offsets pass on too
            on_frame(k, positions, alive, offsets=offsets)
            seen.append(k)
            if k == frame:
                raise KeyboardInterrupt

        kw["on_frame"] = hook
        return original(self, seeds, times, **kw)

    monkeypatch.setattr(Tracker, "track", track)


def test_interrupted_and_resumed_run_equals_the_uninterrupted_one(tmp_path, sequence,
                                                                  monkeypatch, capsys):
    full, out = tmp_path / "full.npz", tmp_path / "tracks.npz"
    partial = tmp_path / "tracks.partial.npz"
    args = ["track", str(sequence), "--seeds", "40", "--quiet"]
    assert main(args + ["--out", str(full)]) == 0
    assert not (tmp_path / "full.partial.npz").exists()  # removed once the run is done

    seen = []
    with monkeypatch.context() as m:
        interrupt_after(m, 4, seen)
        assert main(args + ["--out", str(out)]) == 130
    assert seen == [0, 1, 2, 3, 4]
    assert not out.exists()  # no partial output file ...
    with np.load(partial) as p:  # ... but every finished frame is on disk
        assert p["positions"].shape == (5, 40, 3)
        np.testing.assert_array_equal(p["times"], np.load(full)["times"][:5])

    assert main(args + ["--out", str(out), "--resume"]) == 0
    a, b = np.load(full), np.load(out)
    for name in ("positions", "alive", "times"):
        np.testing.assert_array_equal(a[name], b[name])  # exactly
    assert not partial.exists()


def test_resume_refuses_what_it_cannot_continue(tmp_path, sequence, monkeypatch, capsys):
    out = tmp_path / "t.npz"
    args = ["track", str(sequence), "--out", str(out), "--quiet"]
    assert main(args + ["--seeds", "30", "--resume"]) == 2
    assert "no interrupted run to resume" in capsys.readouterr().err
    with monkeypatch.context() as m:
        interrupt_after(m, 2, [])
        assert main(args + ["--seeds", "30"]) == 130
    capsys.readouterr()
    assert main(args + ["--seeds", "31", "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "t.partial.npz: the interrupted run tracked other seeds" in err and "\n" not in err
    assert main(args + ["--seeds", "30", "--eps", "0.06", "--resume"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert not out.exists()


def test_a_user_error_mid_run_leaves_nothing(tmp_path, sequence, capsys):
    out = tmp_path / "t.npz"
    assert main(["track", str(sequence), "--seeds", "20", "--eps", "0.001", "--out",
                 str(out)]) == 2
    assert "smaller than one grid cell" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "t.partial.npz").exists()


@pytest.mark.slow
def test_a_killed_process_resumes_to_the_same_result(tmp_path):
    seq = tmp_path / "seq.npz"
    assert main(["make-scene", "ellipsoid-rotate-translate", "--grid", "40", "--frames", "40",
                 "--out", str(seq)]) == 0
    base = [sys.executable, "-m", "isotrack", "track", str(seq), "--seeds", "50", "--quiet"]
    subprocess.run(base + ["--out", str(tmp_path / "full.npz")], check=True)
    partial = tmp_path / "t.partial.npz"
    # the run to be killed rewrites its checkpoint after every frame (not every second), so
    # that it is killed a few frames in however fast this machine is: with the default
    # interval a fast run could finish before its first checkpoint had five frames
    every_frame = [sys.executable, "-c",
                   "import sys; from isotrack.io.checkpoint import RunCheckpoint; "
                   "RunCheckpoint.EVERY_S = 0.0; from isotrack.cli import main; "
                   "sys.exit(main(sys.argv[1:]))"] + base[3:]
    proc = subprocess.Popen(every_frame + ["--out", str(tmp_path / "t.npz")])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if partial.exists():
            with np.load(partial) as p:
                if len(p["times"]) >= 5:
                    break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "t.npz").exists(), "the run finished before it could be killed"
    subprocess.run(base + ["--out", str(tmp_path / "t.npz"), "--resume"], check=True)
    a, b = np.load(tmp_path / "full.npz"), np.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(a["positions"], b["positions"])
    np.testing.assert_array_equal(a["alive"], b["alive"])


def test_checkpoint_rewrites_are_throttled_and_flushed_on_ctrl_c(tmp_path, sequence,
                                                                 monkeypatch):
    from isotrack.io.checkpoint import RunCheckpoint

    writes = []
    real = RunCheckpoint._write
    monkeypatch.setattr(RunCheckpoint, "EVERY_S", 1e9)  # never by time: only the flush
    monkeypatch.setattr(RunCheckpoint, "_write",
                        lambda self, k, *a: (writes.append(k), real(self, k, *a)))
    out = tmp_path / "t.npz"
    with monkeypatch.context() as m:
        interrupt_after(m, 4, [])
        assert main(["track", str(sequence), "--seeds", "20", "--quiet",
                     "--out", str(out)]) == 130
    assert writes == [4]  # one rewrite, at the interruption, with every finished frame
    with np.load(tmp_path / "t.partial.npz") as p:
        assert p["positions"].shape == (5, 20, 3)
