"""clothjax.output_folder: checked and locked output folders, staged result sets swapped in whole."""

import json
import os

import pytest

from clothjax import output_folder as of
from clothjax.errors import OutputError

OWNED = ("result.txt", "frames")


def _run(out, text, *, seed=(), commit=True, **kw):
    with of.ResultSet(out, owned=OWNED, seed=seed, what="test", **kw) as rs:
        (rs.stage / "result.txt").write_text(text)
        (rs.stage / "frames").mkdir(exist_ok=True)
        (rs.stage / "frames" / f"{text}.txt").write_text(text)
        if commit:
            rs.commit()
    return rs


def test_commit_replaces_the_whole_set_and_keeps_foreign_files(tmp_path):
    out = tmp_path / "out"
    _run(out, "one")
    assert (out / "result.txt").read_text() == "one"
    (out / "evaluation.json").write_text("{}")            # written by another tool
    _run(out, "two")
    assert (out / "result.txt").read_text() == "two"
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["two.txt"]   # nothing of run one
    assert (out / "evaluation.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith((".lock",))) == ["out"]
    marker = json.loads((out / of.MARKER).read_text())
    assert marker["written_by"] == "test" and marker["previous"]


def test_uncommitted_staging_is_resumed_and_seeded(tmp_path):
    out = tmp_path / "out"
    _run(out, "one")
    rs = _run(out, "two", seed=("frames",), commit=False)         # a run that failed before its end
    assert (out / "result.txt").read_text() == "one"                # the previous set untouched
    assert sorted(p.name for p in (rs.stage / "frames").iterdir()) == ["one.txt", "two.txt"]
    with of.ResultSet(out, owned=OWNED) as again:
        assert again.resumed_staging and (again.stage / "frames" / "two.txt").is_file()
    with of.ResultSet(out, owned=OWNED, resume=False) as fresh:
        assert not fresh.resumed_staging and not (fresh.stage / "frames").exists()


def test_second_run_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "out"
    with of.ResultSet(out, owned=OWNED, what="python -m first"):
        with pytest.raises(OutputError, match=rf"{out}: in use by run pid {os.getpid()} \(python -m first\)"):
            of.ResultSet(out, owned=OWNED).__enter__()
        with pytest.raises(OutputError, match="in use"):
            of.check_output_folder(out)
    of.check_output_folder(out)                                     # released


def test_output_under_a_file_or_a_file_is_refused(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputError, match=rf"output folder {tmp_path}/afile/out: .*{tmp_path}/afile is a file; expected a folder"):
        of.check_output_folder(tmp_path / "afile" / "out")
    with pytest.raises(OutputError, match="is a file; expected a folder"):
        of.ResultSet(tmp_path / "afile", owned=OWNED).__enter__()


def test_recover_finishes_or_undoes_a_half_done_swap(tmp_path):
    out = tmp_path / "out"
    _run(out, "one")
    # killed after the new set was complete and renamed to .ready, before the exchange
    rs = _run(out, "two", commit=False)
    (rs.stage / of.MARKER).write_text(json.dumps({"id": "new", "previous": json.loads(
        (out / of.MARKER).read_text())["id"]}))
    os.rename(rs.stage, rs.ready)
    assert "put in place" in of.recover(out, OWNED)
    assert (out / "result.txt").read_text() == "two" and not rs.ready.exists()
    # killed after the exchange, before the retired set was removed: .ready is the old set
    os.makedirs(rs.ready)
    (rs.ready / of.MARKER).write_text(json.dumps({"id": "older"}))
    (rs.ready / "notes.txt").write_text("mine")
    marker = json.loads((out / of.MARKER).read_text())
    (out / of.MARKER).write_text(json.dumps(dict(marker, previous="older")))
    assert "retired" in of.recover(out, OWNED)
    assert (out / "result.txt").read_text() == "two" and (out / "notes.txt").read_text() == "mine"
    # killed between the fallback's two renames: no out, the old set under .old-*, the new one ready
    os.rename(out, tmp_path / ".out.old-1234")
    _run(tmp_path / "elsewhere", "three")
    os.rename(tmp_path / "elsewhere", rs.ready)
    of.recover(out, OWNED)
    assert (out / "result.txt").read_text() == "three" and not list(tmp_path.glob(".out.old-*"))


def test_the_current_folder_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(OutputError, match="holds the current folder"):
        of.check_output_folder(".")
    with pytest.raises(OutputError, match="holds the current folder"):
        of.check_output_folder(tmp_path.parent)
    of.check_output_folder("results")
