"""Frames in parallel: a local process pool and a real dask.distributed cluster on 127.0.0.1.

Known answer: the parallel runs give the same floats as the serial run.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from isotrack import InputError, Tracker, scenes
from isotrack.core import parallel
from isotrack.core.parallel import field_stream, pack_field, parse_scheduler, unpack_field
from isotrack.io import load_sequence


@pytest.fixture(scope="module")
def scene():
    return scenes.get("ellipse-rotate-translate", grid=50, frames=20)


@pytest.fixture(scope="module")
def seq_file(scene, tmp_path_factory):
    path = tmp_path_factory.mktemp("seq") / "seq.npz"
    scene.levelset.sample(scene.grid, scene.times).save(path)
    return path


@pytest.fixture(scope="module")
def serial(scene, seq_file):
    tr = Tracker(load_sequence(seq_file))
    return tr.track(scene.seeds(12))


def _same_fields(a, b):
    assert a.time == b.time
    np.testing.assert_array_equal(a.vertex_values, b.vertex_values)
    np.testing.assert_array_equal(a.band.vertices, b.band.vertices)
    np.testing.assert_array_equal(a.band.simplex_mask, b.band.simplex_mask)
    np.testing.assert_array_equal(a.band.local, b.band.local)
    np.testing.assert_array_equal(a.band.grad, b.band.grad)
    assert a.info == b.info


# ------------------------------------------------------------------ units
def test_parse_scheduler():
    assert parse_scheduler(3) == ("processes", 3)
    assert parse_scheduler("processes")[0] == "processes"
    assert parse_scheduler("tcp://127.0.0.1:8786") == ("dask", "tcp://127.0.0.1:8786")
    assert parse_scheduler("threads")[0] == "threads"
    assert parse_scheduler("threads:3") == ("threads", 3)
    for bad, msg in [(0, "at least 1"), (True, "scheduler must be"), ("thread", "scheduler must"),
                     ("threads:0", "N >= 1"), ("threads:x", "N >= 1"),
                     ("tcp://", "scheduler must"), (2.5, "scheduler must")]:
        with pytest.raises(ValueError, match=msg):
            parse_scheduler(bad)


def test_pack_round_trip(scene):
    tr = Tracker(scene.levelset, scene.grid)
    f = tr.field(0.3)
    g = unpack_field(pack_field(f), scene.grid)
    _same_fields(f, g)
    x = scene.seeds(5)
    np.testing.assert_array_equal(f(x), g(x))
    np.testing.assert_array_equal(f.jacobian(x), g.jacobian(x))


def test_source_recorded(seq_file):
    ls = load_sequence(seq_file)
    assert ls.source == ("npz", str(Path(seq_file).resolve()))


# ---------------------------------------------------------------- threads
def test_threads_same_floats_as_serial(scene, seq_file, serial):
    """Frames computed at once in threads (sharing the sequence's frame cache)."""
    tr = Tracker(load_sequence(seq_file))
    res = tr.track(scene.seeds(12), scheduler="threads:3")
    np.testing.assert_array_equal(res.positions, serial.positions)
    np.testing.assert_array_equal(res.alive, serial.alive)
    assert res.stats["iterations"] == serial.stats["iterations"]


def test_threads_3d_analytic_same_fields():
    sc = scenes.get("ellipsoid-shear", grid=24, frames=5)
    tr = Tracker(sc.levelset, sc.grid, eps=0.1)
    for a, b in zip(tr.fields(sc.times, scheduler="threads:2"), tr.fields(sc.times)):
        _same_fields(a, b)


# ----------------------------------------------------------- process pool
def test_frames_that_fit():
    assert parallel.frames_that_fit(8, 2.7e9, 6e9) == 2
    assert parallel.frames_that_fit(8, 2.7e9, 1e9) == 1  # never none
    assert parallel.frames_that_fit(2, 1e6, 1e12) == 2  # never more than asked
    assert parallel.available_memory() is None or parallel.available_memory() > 0


def test_auto_runs_as_many_frames_as_fit_in_memory(monkeypatch):
    """With little memory free, scheduler="auto" runs fewer frames at once (measured from
    the first band), says so in the summary, and gives the same floats; with plenty it
    computes nothing and keeps one frame per core."""
    from isotrack.core import tracker as tracker_module

    sc = scenes.get("ellipsoid-rotate", grid=30, frames=4)
    tr = Tracker(sc.levelset, sc.grid)
    frame = parallel.FRAME_BYTES_PER_VERTEX * tr.band(0.0).n_vertices
    monkeypatch.setattr(parallel, "cpu_count", lambda: 4)
    free = tracker_module.FRAME_CACHE_BYTES + 2.5 * frame / parallel.MEMORY_SHARE
    monkeypatch.setattr(tracker_module, "available_memory", lambda: free)
    assert tr._auto_scheduler(sc.times) == "threads:2"
    assert "2 at a time, not 4" in tr.memory_note
    monkeypatch.setattr(tracker_module, "available_memory", lambda: free - 1.5 * frame)
    assert tr._auto_scheduler(sc.times) is None  # one: in this thread
    auto = [f.vertex_values for f in tr.fields(sc.times, scheduler="auto")]
    serial = [f.vertex_values for f in tr.fields(sc.times, scheduler=None)]
    for a, b in zip(auto, serial):
        np.testing.assert_array_equal(a, b)
    assert tr._first_band is None  # the measured band was the first field's, then let go
    bands = []
    real = Tracker._band
    monkeypatch.setattr(Tracker, "_band",
                        lambda self, t, **k: bands.append(t) or real(self, t, **k))
    res = tr.track(sc.seeds(5), sc.times)
    assert "memory: frames solved 1 at a time, not 4" in res.summary()
    assert sorted(bands) == sorted(sc.times)  # one band a frame: the first one not twice
    assert "memory" not in tr.track(sc.seeds(5), sc.times, scheduler=None).summary()
    monkeypatch.setattr(tracker_module, "available_memory", lambda: 1e15)
    monkeypatch.setattr(Tracker, "_band", lambda *a, **k: pytest.fail("no band needed"))
    assert tr._auto_scheduler(sc.times) == "threads:4" and tr.memory_note is None
    monkeypatch.setattr(Tracker, "_band", real)
    assert "memory" not in tr.track(sc.seeds(5), sc.times).summary()


def test_auto_runs_2d_frames_in_threads_from_a_large_enough_band(monkeypatch):
    """In 2D, scheduler="auto" measures the first band (which the first field then takes,
    not built twice) and runs threads from THREADS_2D_FROM vertices; the same floats."""
    monkeypatch.setattr(parallel, "cpu_count", lambda: 2)
    from isotrack.core import tracker as tracker_module

    monkeypatch.setattr(tracker_module, "cpu_count", lambda: 2)
    sc = scenes.get("ellipse-rotate", grid=60, frames=4)
    seq = sc.levelset.sample(sc.grid, sc.times)  # values only, as a user's file
    tr = Tracker(seq)
    n = tr.band(0.0).n_vertices
    assert parallel.default_scheduler(2) is None  # an unknown band: this thread
    monkeypatch.setattr(parallel, "THREADS_2D_FROM", n)
    assert tr._auto_scheduler(sc.times) == "threads:2"
    monkeypatch.setattr(parallel, "THREADS_2D_FROM", n + 1)
    assert tr._auto_scheduler(sc.times) is None
    monkeypatch.setattr(parallel, "THREADS_2D_FROM", 1)
    bands = []
    real = Tracker._band
    monkeypatch.setattr(Tracker, "_band",
                        lambda self, t, **k: bands.append(t) or real(self, t, **k))
    auto = tr.track(sc.seeds(8), sc.times)  # "auto": two threads
    built, bands[:] = sorted(bands), []
    serial = tr.track(sc.seeds(8), sc.times, scheduler=None)
    assert built == sorted(bands)  # the measured band is the first field's: none more
    np.testing.assert_array_equal(auto.positions, serial.positions)


def test_pool_same_floats_as_serial(scene, seq_file, serial):
    tr = Tracker(load_sequence(seq_file))
    res = tr.track(scene.seeds(12), scheduler=2)
    np.testing.assert_array_equal(res.positions, serial.positions)
    np.testing.assert_array_equal(res.alive, serial.alive)
    assert res.stats["iterations"] == serial.stats["iterations"]


def test_pool_analytic_level_set(scene):
    """An analytic level set (closures) travels with cloudpickle; window 1 still streams."""
    tr = Tracker(scene.levelset, scene.grid)
    times = scene.times[:4]
    par = list(field_stream(tr, times, 1, window=1))
    assert [f.time for f in par] == list(times)
    for a, b in zip(par, tr.fields(times)):
        _same_fields(a, b)


def test_pool_in_memory_sequence(scene, seq_file):
    """A sampled sequence without a file is shipped whole, without its cached frames."""
    ls = load_sequence(seq_file)
    del ls.source
    tr = Tracker(ls)
    tr.field(0.0)  # fills the frame cache
    times = ls.times[5:8]
    for a, b in zip(tr.fields(times, scheduler=2), tr.fields(times)):
        _same_fields(a, b)


def test_pool_error_reaches_caller(scene, seq_file, tmp_path):
    """A worker that cannot read the file says so; the message names the file."""
    copy = tmp_path / "gone.npz"
    shutil.copy(seq_file, copy)
    tr = Tracker(load_sequence(copy))
    copy.unlink()
    with pytest.raises(InputError, match="gone.npz: no such file"):
        tr.track(scene.seeds(4), scheduler=1)


def test_pool_changed_file_detected(scene, seq_file, tmp_path):
    path = tmp_path / "seq.npz"
    shutil.copy(seq_file, path)
    tr = Tracker(load_sequence(path))
    short = scenes.get("ellipse-rotate-translate", grid=50, frames=5)
    short.levelset.sample(short.grid, short.times).save(path)
    with pytest.raises(InputError, match="not the sequence being tracked"):
        list(field_stream(tr, tr.ls.times[:2], 1))


def test_pool_other_code_detected(scene, monkeypatch):
    """Workers running other isotrack code would not give the same floats: refused."""
    monkeypatch.setattr(parallel, "_FINGERPRINT", "0" * 16)
    tr = Tracker(scene.levelset, scene.grid)
    with pytest.raises(InputError, match="the worker runs other isotrack code"):
        list(field_stream(tr, [0.0], 1))


# ------------------------------------------------------------------- dask
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1."""
    distributed = pytest.importorskip("distributed")
    exe = Path(sys.executable).with_name("dask")
    if not exe.exists():
        pytest.skip("the dask command line is not installed")
    work = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    log = open(work / "log.txt", "w")  # closed at teardown
    procs = [subprocess.Popen([str(exe), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], cwd=work, env=env, stdout=log, stderr=log)]
    try:
        for k in range(2):
            procs.append(subprocess.Popen(
                [str(exe), "worker", address, "--host", "127.0.0.1", "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--name", f"w{k}",
                 "--local-directory", str(work / f"w{k}"), "--death-timeout", "60"],
                cwd=work, env=env, stdout=log, stderr=log))
        deadline = time.monotonic() + 60
        while True:
            try:
                client = distributed.Client(address, timeout="5s", set_as_default=False)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or procs[0].poll() is not None:
                    raise
                time.sleep(0.3)
        try:
            client.wait_for_workers(2, timeout=60)
        finally:
            client.close()
        yield address
    finally:
        try:  # the cluster closes itself: workers, then the scheduler
            with distributed.Client(address, timeout="5s", set_as_default=False) as client:
                client.shutdown()
        except (OSError, TimeoutError):
            pass
        for p in reversed(procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        log.close()


def test_dask_same_floats_as_serial(scene, seq_file, serial, dask_cluster):
    tr = Tracker(load_sequence(seq_file))
    res = tr.track(scene.seeds(12), scheduler=dask_cluster)
    np.testing.assert_array_equal(res.positions, serial.positions)
    np.testing.assert_array_equal(res.alive, serial.alive)
    assert res.stats["band_vertices"] == serial.stats["band_vertices"]


def test_dask_analytic_and_window(scene, dask_cluster):
    tr = Tracker(scene.levelset, scene.grid)
    times = scene.times[:5]
    par = list(field_stream(tr, times, dask_cluster, window=2))
    for a, b in zip(par, tr.fields(times)):
        _same_fields(a, b)


def test_dask_with_client_object(scene, seq_file, dask_cluster):
    distributed = pytest.importorskip("distributed")
    tr = Tracker(load_sequence(seq_file))
    with distributed.Client(dask_cluster, set_as_default=False) as client:
        f = next(iter(tr.fields([0.5], scheduler=client)))
    _same_fields(f, tr.field(0.5))


def test_dask_unreachable_scheduler(scene, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT", "1s")
    tr = Tracker(scene.levelset, scene.grid)
    with pytest.raises(InputError, match="cannot reach the dask scheduler at tcp://127.0.0.1"):
        list(field_stream(tr, [0.0], f"tcp://127.0.0.1:{_free_port()}"))


# -------------------------------------------------------------------- CLI
def test_cli_track_workers_and_scheduler(seq_file, tmp_path, dask_cluster):
    from isotrack.cli import main
    from isotrack.io import load_trajectories

    outs = {}
    for name, extra in [("serial", []), ("pool", ["--workers", "2"]),
                        ("threads", ["--threads", "2"]), ("dask", ["--scheduler", dask_cluster])]:
        out = tmp_path / f"{name}.npz"
        assert main(["track", str(seq_file), "--seeds", "10", "--out", str(out), "--quiet",
                     *extra]) == 0
        outs[name] = load_trajectories(out)
    for name in ("pool", "threads", "dask"):
        np.testing.assert_array_equal(outs[name].positions, outs["serial"].positions)


def test_cli_track_bad_scheduler(seq_file, tmp_path, capsys):
    from isotrack.cli import main

    out = tmp_path / "o.npz"
    for extra, msg in [(["--workers", "0"], "must be a positive integer"),
                       (["--scheduler", "localhost:8786"], "must look like tcp://HOST:PORT"),
                       (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
                        "not allowed with argument")]:
        with pytest.raises(SystemExit):
            main(["track", str(seq_file), "--seeds", "4", "--out", str(out), *extra])
        assert msg in capsys.readouterr().err
    assert not out.exists()
