"""Zarr sequence stores: lazy frames, same floats as npz, flat memory, convert; malformed inputs."""

from __future__ import annotations

import io
import tracemalloc
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from isotrack import Grid, InputError, SampledLevelSet, Tracker, scenes
from isotrack.cli import main
from isotrack.io import convert, load_sequence, save_sequence
from isotrack.io.zarrstore import load_zarr, save_zarr

zarr = pytest.importorskip("zarr")


def ellipse_sequence(n=40, frames=6, exact=False):
    sc = scenes.get("ellipse-rotate", grid=n, frames=frames)
    return sc, sc.levelset.sample(sc.grid, sc.times, exact_derivatives=exact)


def test_round_trip_npz_zarr_npz_is_exact(tmp_path):
    _, ls = ellipse_sequence(exact=True)
    save_sequence(tmp_path / "a.npz", ls)
    convert(tmp_path / "a.npz", tmp_path / "a.zarr")
    convert(tmp_path / "a.zarr", tmp_path / "b.npz")
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert sorted(a.files) == sorted(b.files) == ["dt", "grad", "origin", "spacing", "times",
                                                  "values"]
    for name in a.files:
        np.testing.assert_array_equal(a[name], b[name])
    g = zarr.open_group(str(tmp_path / "a.zarr"), mode="r")
    assert g["values"].chunks == (1,) + ls.grid.shape  # one chunk per frame
    assert g["grad"].chunks == (1,) + ls.grid.shape + (2,)


def test_store_is_read_lazily_frame_by_frame(tmp_path):
    _, ls = ellipse_sequence()
    save_zarr(tmp_path / "s.zarr", ls)
    z = load_sequence(tmp_path / "s.zarr")  # io's loader dispatches on the suffix
    assert isinstance(z, SampledLevelSet) and not isinstance(z._values, np.ndarray)
    assert z.source == ("zarr", str((tmp_path / "s.zarr").resolve()))
    assert z.grid == ls.grid
    np.testing.assert_array_equal(z.frame(3), ls.frame(3))
    assert len(z._cache) == 1  # only the frame asked for was read


def test_npz_values_are_memory_mapped_and_read_frame_by_frame(tmp_path):
    sc, ls = ellipse_sequence(n=50, frames=6)
    save_sequence(tmp_path / "s.npz", ls)
    m = load_sequence(tmp_path / "s.npz")
    assert isinstance(m._values, np.memmap) and m._values.dtype == np.float64
    np.testing.assert_array_equal(m.frame(2), ls.frame(2))
    assert len(m._cache) == 1 and not isinstance(m.frame(2), np.memmap)  # a copy in memory
    seeds = sc.seeds(12)
    a, b = Tracker(ls).track(seeds), Tracker(m).track(seeds)
    assert np.array_equal(a.positions, b.positions)
    # float32 values: frames read as float64; compressed: read whole, the same floats
    with np.load(tmp_path / "s.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "f32.npz", **{**arrays, "values": arrays["values"].astype(np.float32)})
    f = load_sequence(tmp_path / "f32.npz")
    np.testing.assert_array_equal(f.frame(1), arrays["values"][1].astype(np.float32))
    np.savez_compressed(tmp_path / "c.npz", **arrays)
    c = load_sequence(tmp_path / "c.npz")
    assert not isinstance(c._values, np.memmap)
    np.testing.assert_array_equal(c.frame(4), ls.frame(4))
    # a bad value in a later frame is found when the file is loaded, with its index
    bad = arrays["values"].copy()
    bad[4, 7, 9] = np.nan
    np.savez(tmp_path / "bad.npz", **{**arrays, "values": bad})
    with pytest.raises(InputError, match=r"1 NaN or Inf values \(first at index \(4, 7, 9\)\)"):
        load_sequence(tmp_path / "bad.npz")


def test_tracking_from_zarr_gives_the_same_floats_as_from_npz(tmp_path):
    sc, ls = ellipse_sequence(n=60, frames=8)
    save_sequence(tmp_path / "s.npz", ls)
    save_zarr(tmp_path / "s.zarr", ls)
    seeds = sc.seeds(16)
    a = Tracker(load_sequence(tmp_path / "s.npz")).track(seeds)
    b = Tracker(load_sequence(tmp_path / "s.zarr")).track(seeds)
    assert np.array_equal(a.positions, b.positions)
    assert np.array_equal(a.alive, b.alive)


def test_peak_memory_of_a_run_does_not_grow_with_frames(tmp_path):
    sc = scenes.get("ellipse-rotate", grid=120, frames=2)
    seeds = sc.seeds(8)

    def peak(frames, suffix):
        times = np.linspace(0, 1, frames)
        path = tmp_path / f"s{frames}{suffix}"
        sc.levelset.sample(sc.grid, times).save(path)
        tracemalloc.start()  # frames one after the other: the reader's memory, not the
        Tracker(load_sequence(path)).track(seeds, scheduler=None)  # threads' window
        p = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return p

    frame_bytes = 8 * 120 * 120
    peak(3, ".zarr")  # first use: imports and codec set-up are traced too
    z6, z24 = peak(6, ".zarr"), peak(24, ".zarr")
    n6, n24 = peak(6, ".npz"), peak(24, ".npz")
    # a store and a sequence npz (memory-mapped) are read a few frames at a time, whatever
    # their number (an npz read whole held every frame: n24 - n6 was 18 frames)
    assert z24 - z6 < 2 * frame_bytes, (z6, z24)
    assert n24 - n6 < 2 * frame_bytes, (n6, n24)


def test_cli_convert_and_track_a_store(tmp_path, capsys):
    seq = tmp_path / "s.npz"
    assert main(["make-scene", "ellipse-rotate", "--grid", "40", "--frames", "5", "--out",
                 str(seq)]) == 0
    assert main(["convert", str(seq), str(tmp_path / "s.zarr")]) == 0
    out_a, out_b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["track", str(seq), "--seeds", "10", "--out", str(out_a), "--quiet"]) == 0
    assert main(["track", str(tmp_path / "s.zarr"), "--seeds", "10", "--out", str(out_b),
                 "--quiet"]) == 0
    np.testing.assert_array_equal(np.load(out_a)["positions"], np.load(out_b)["positions"])
    assert main(["make-scene", "ellipse-rotate", "--grid", "30", "--frames", "3", "--out",
                 str(tmp_path / "m.zarr")]) == 0
    assert load_zarr(tmp_path / "m.zarr").n_frames == 3
    capsys.readouterr()
    assert main(["convert", str(seq), str(tmp_path / "c.npz")]) == 2
    err = capsys.readouterr().err
    assert "both are in the npz format; convert writes a sequence in another format" in err
    assert not (tmp_path / "c.npz").exists()


def test_zarr_errors_name_the_store_and_array(tmp_path):
    with pytest.raises(InputError, match="no such Zarr store"):
        load_zarr(tmp_path / "none.zarr")
    (tmp_path / "junk.zarr").mkdir()
    (tmp_path / "junk.zarr" / "zarr.json").write_text("{not json")
    with pytest.raises(InputError, match="junk.zarr: not a Zarr store"):
        load_zarr(tmp_path / "junk.zarr")
    _, ls = ellipse_sequence(n=20, frames=3)

    def store(name, **arrays):
        p = tmp_path / name
        g = zarr.open_group(str(p), mode="w")
        base = dict(values=np.stack([ls.frame(k) for k in range(3)]), times=ls.times,
                    origin=ls.grid.lower, spacing=ls.grid.spacing)
        base.update(arrays)
        for k, v in base.items():
            if v is not None:
                a = g.create_array(k, shape=v.shape, dtype=v.dtype)
                a[...] = v
        return p

    with pytest.raises(InputError, match="missing array 'times'"):
        load_zarr(store("a.zarr", times=None))
    with pytest.raises(InputError, match="'times' is not strictly increasing"):
        load_zarr(store("b.zarr", times=np.array([0.0, 0.5, 0.5])))
    with pytest.raises(InputError, match="'spacing' must be positive"):
        load_zarr(store("c.zarr", spacing=np.array([0.1, -0.1])))
    with pytest.raises(InputError, match="'values' must have shape"):
        load_zarr(store("d.zarr", values=np.zeros((3, 4))))
    with pytest.raises(InputError, match="'times' has 2 entries but 'values' has 3"):
        load_zarr(store("e.zarr", times=np.array([0.0, 1.0])))
    bad = np.stack([ls.frame(k) for k in range(3)])
    bad[2, 3, 4] = np.nan
    z = load_zarr(store("f.zarr", values=bad))  # NaN shows when its frame is read
    with pytest.raises(InputError, match=r"values\[2\]' contains 1 NaN"):
        z.frame(2)
    p = store("g.zarr")
    for chunk in (p / "values" / "c").rglob("*"):
        if chunk.is_file():
            chunk.write_bytes(b"garbage")
    with pytest.raises(InputError, match=r"g.zarr: array 'values'\[0\] cannot be read"):
        load_zarr(p).frame(0)


# ------------------------------------------- malformed files at every loader
def npz_bytes(arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


arrays_st = st.dictionaries(
    st.sampled_from(["values", "times", "origin", "spacing", "dt", "grad", "other"]),
    hnp.arrays(dtype=st.sampled_from([np.float64, np.float32, np.int32, np.bool_,
                                      np.complex64, np.dtype("U3")]),
               shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4),
               elements=None),
    max_size=7)


def _arr(min_dims, max_dims, max_side=4):
    return hnp.arrays(dtype=st.sampled_from([np.float64, np.float32, np.int64, np.bool_]),
                      shape=hnp.array_shapes(min_dims=min_dims, max_dims=max_dims, min_side=0,
                                             max_side=max_side))


# all four arrays present, of about the right ranks: reaches the deeper checks
full_st = st.fixed_dictionaries(
    {"values": _arr(3, 4), "times": _arr(1, 1), "origin": _arr(1, 1), "spacing": _arr(0, 1)},
    optional={"dt": _arr(3, 4), "grad": _arr(4, 5)})


@st.composite
def mutated_st(draw):
    """A valid 2D or 3D sequence with one array replaced or one entry spoiled."""
    dim = draw(st.sampled_from([2, 3]))
    shape = (3,) + (4,) * dim
    arrays = dict(values=np.linspace(-1, 1, int(np.prod(shape))).reshape(shape),
                  times=np.array([0.0, 0.5, 1.0]), origin=np.zeros(dim),
                  spacing=np.full(dim, 0.25), dt=np.zeros(shape), grad=np.ones(shape + (dim,)))
    name = draw(st.sampled_from(sorted(arrays)))
    how = draw(st.sampled_from(["replace", "spoil", "drop"]))
    if how == "replace":
        arrays[name] = draw(_arr(0, 5))
    elif how == "drop":
        del arrays[name]
    else:
        a = arrays[name].copy()
        a.flat[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from(
            [np.nan, np.inf, -np.inf, -1.0, 0.0, 1e308, 5e-324]))
        arrays[name] = a
    return arrays


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(arrays=st.one_of(arrays_st, full_st, mutated_st()),
       mangle=st.sampled_from(["none", "truncate", "flip", "prefix"]),
       cut=st.integers(0, 10**6))
def test_malformed_npz_sequences_give_one_line_input_errors(tmp_path, arrays, mangle, cut):
    data = npz_bytes(arrays)
    if mangle == "truncate":
        data = data[: cut % max(len(data), 1)]
    elif mangle == "flip":
        i = cut % len(data)
        data = data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
    elif mangle == "prefix":
        data = b"\x93NUMPY" + data
    path = tmp_path / "seq.npz"
    path.write_bytes(data)
    try:
        ls = load_sequence(path)
    except InputError as e:
        assert "\n" not in str(e) and "seq.npz" in str(e)
    else:
        assert isinstance(ls, SampledLevelSet)


def test_well_formed_but_wrong_npz_sequences(tmp_path):
    g = Grid((5, 5), (0, 0), (1, 1))
    good = dict(values=np.ones((2, 5, 5)), times=np.array([0.0, 1.0]), origin=g.lower,
                spacing=g.spacing)
    cases = [(dict(values=None), "missing array 'values'"),
             (dict(times=np.array([1.0, 0.0])), "not strictly increasing"),
             (dict(spacing=np.array([0.0, 1.0])), "'spacing' must be positive"),
             (dict(spacing=np.array([1e308, 1.0])), "not finite"),
             (dict(values=np.full((2, 5, 5), np.inf)), "NaN or Inf"),
             (dict(values=np.ones((2, 5, 5), complex)), "must be numeric"),
             (dict(dt=np.ones((2, 5, 4))), "'dt' has shape"),
             (dict(origin=np.zeros(3)), "'origin' must have 2 entries")]
    for change, msg in cases:
        arrays = {k: v for k, v in {**good, **change}.items() if v is not None}
        path = tmp_path / "s.npz"
        path.write_bytes(npz_bytes(arrays))
        with pytest.raises(InputError, match=msg):
            load_sequence(path)
    np.save(tmp_path / "one.npy", np.ones(3))
    (tmp_path / "one.npz").write_bytes((tmp_path / "one.npy").read_bytes())
    with pytest.raises(InputError, match="not an npz file"):
        load_sequence(tmp_path / "one.npz")
    with zipfile.ZipFile(tmp_path / "z.npz", "w") as z:
        z.writestr("values.npy", b"not an array")
    with pytest.raises(InputError, match="array 'values' cannot be read"):
        load_sequence(tmp_path / "z.npz")


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(meta=st.binary(max_size=200), which=st.sampled_from(["zarr.json", "values/zarr.json",
                                                             ".zgroup", "times/c/0"]))
def test_malformed_zarr_stores_give_one_line_input_errors(tmp_path, meta, which):
    _, ls = ellipse_sequence(n=10, frames=3)
    path = tmp_path / "s.zarr"
    save_zarr(path, ls)
    target = path / which
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(meta)
    try:
        z = load_zarr(path)
        for k in range(z.n_frames):
            z.frame(k)
    except InputError as e:
        assert "\n" not in str(e) and "s.zarr" in str(e)
