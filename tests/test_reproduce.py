"""`isotrack reproduce`: the report, the metrics and the figures of section 5."""

import json

import pytest

from isotrack.cli import main
from isotrack.experiments import reproduce


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    lines = []
    metrics = reproduce.run(out, quick=True, only=["levelset-function", "square"],
                            progress=lines.append)
    return out, metrics, lines


def test_report_and_metrics_have_a_row_per_measurement(quick_run):
    out, metrics, lines = quick_run
    rows = metrics["rows"]
    assert [r["case"] for r in rows] == ["pinch-cubic", "pinch-scaled", "square-rotate"]
    assert all(r["status"] == "ok" for r in rows)
    cubic, scaled, square = rows
    assert cubic["ours"] < 1e-6 < 1e-3 < scaled["ours"]  # p(F) tracks like F, g F less so
    assert square["ours"] < 0.02 and square["grid"] == "200^2" and square["frames"] == 50
    assert square["seconds"] > 0
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(rows))
    assert saved["quick"] is True and saved["settings"]["grid2"] == 200
    report = (out / "report.md").read_text()
    assert "| Experiment | Paper | Case | Metric | Paper's figure | Ours | Stam & Schmidt" in report
    assert "| levelset-function | Fig. 14 | pinch-cubic |" in report
    assert "| square | Fig. 15 | square-rotate |" in report
    assert "Table 1 metric:" in report and "## Notes" in report
    assert any("Choice of level set function" in x for x in lines)


def test_one_png_per_figure(quick_run):
    out, metrics, _ = quick_run
    names = [f.split()[0] for f in metrics["figures"]]
    assert names == ["fig14_levelset_function.png", "fig15_square.png"]
    for n in names:
        assert (out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*"))  # no temporary files left behind


def test_table1_rows_compare_with_the_paper(tmp_path, monkeypatch):
    """A Table-1 row holds the paper's number, ours (below it) and the comparison."""
    monkeypatch.setitem(reproduce.TABLE1_PAPER, ("space", 50), (1.99e-3, 4.18e-3))
    for key in [k for k in reproduce.TABLE1_PAPER if k != ("space", 50)]:
        monkeypatch.delitem(reproduce.TABLE1_PAPER, key)
    m = reproduce.run(tmp_path, quick=True, only=["table1-space"], progress=None,
                      overrides={"t1_space_frames": 1})
    rot, rt = m["rows"]
    assert rot["case"] == "Rot. 50^3" and rt["case"] == "Rot.+Trans. 50^3"
    assert rot["paper"] == 1.99e-3 and rt["paper"] == 4.18e-3
    assert rot["ours"] < rot["paper"] and rot["at_most_paper"] is True
    assert m["details"]["table1-space"]["Rot. 50^3"]["rms"] == pytest.approx(rot["ours"] ** 0.5)
    assert "table1.png" in m["figures"]


def test_missing_parts_are_reported_not_fatal(tmp_path, monkeypatch):
    def needs_missing(ctx):
        raise ImportError("No module named 'isotrack.nothing'")

    def broken(ctx):
        raise RuntimeError("boom")

    monkeypatch.setitem(reproduce.EXPERIMENTS, "missing", ("A missing part", needs_missing))
    monkeypatch.setitem(reproduce.EXPERIMENTS, "broken", ("A broken part", broken))
    m = reproduce.run(tmp_path, quick=True, only=["missing", "broken"], progress=None)
    assert m["rows"][0]["status"] == "not available: No module named 'isotrack.nothing'"
    assert m["rows"][1]["status"] == "failed: RuntimeError: boom"
    report = (tmp_path / "report.md").read_text()
    assert "not available: No module named 'isotrack.nothing'" in report
    assert "failed: RuntimeError: boom" in report


def test_unknown_experiment_or_setting(tmp_path):
    with pytest.raises(ValueError, match="unknown experiment.*'nope'.*choose from: rigid"):
        reproduce.run(tmp_path, only=["nope"])
    with pytest.raises(ValueError, match="unknown setting.*'grid4'.*choose from: grid2"):
        reproduce.run(tmp_path, only=["rigid"], overrides={"grid4": 3})
    assert not list(tmp_path.iterdir())  # nothing written


def test_cli_reproduce(tmp_path, capsys):
    rc = main(["reproduce", "--quick", "--out", str(tmp_path / "r"), "--only",
               "levelset-function"])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    assert (tmp_path / "r" / "report.md").is_file()
    assert (tmp_path / "r" / "fig14_levelset_function.png").is_file()


def test_cli_reproduce_rejects_bad_input(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--only", "rigid,nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("isotrack: error: --only: unknown experiment(s) nope; choose from")
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "--out", str(f)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err


def test_cli_reproduce_exits_1_when_an_experiment_fails(tmp_path, monkeypatch, capsys):
    def broken(ctx):
        raise RuntimeError("boom")

    monkeypatch.setitem(reproduce.EXPERIMENTS, "broken", ("A broken part", broken))
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--only", "broken"]) == 1
    assert "experiment broken failed: RuntimeError: boom" in capsys.readouterr().err


def test_cli_help_names_every_experiment(capsys):
    """``reproduce --help`` lists the keys by hand (the command line does not import the
    experiments to start): every key of EXPERIMENTS is there."""
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for key in reproduce.EXPERIMENTS:
        assert key in text, key
