"""ccisac-import-deepsense on the scenario-23 fixture (tests/camera/test_deepsense.py, built from the format
description): a CSV with a UTF-8 byte-order mark keeps the row index in its messages, and a ``--strict`` stop
leaves no MCAP that looks finished (nor replaces an earlier one)."""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path

from ccisac_camera import deepsense
from ccisac_msgs_py.mcap_io import read_messages


def make_fixture(root: Path) -> list[int]:
    """The fixture of test_deepsense.py: rows 1-4 good, 5 (image missing), 6 (bad GPS), 7 (NaN height) bad."""
    spec = importlib.util.spec_from_file_location("deepsense_fixture", Path(__file__).with_name("test_deepsense.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module._make_fixture(root)


def test_a_byte_order_mark_keeps_the_row_index(tmp_path, capsys):
    root = tmp_path / "s"
    make_fixture(root)
    csv = root / deepsense.CSV_NAME
    csv.write_bytes(b"\xef\xbb\xbf" + csv.read_bytes())
    assert csv.read_text(encoding="utf-8").startswith("\ufeffindex,")
    out = tmp_path / "ds.mcap"
    assert deepsense.main([str(root), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "4 of 7 rows written, 3 rows skipped" in cap.out
    skipped = [ln for ln in cap.err.splitlines() if "skipped" in ln]
    assert [ln.split(":")[0] for ln in skipped] == [f"scenario23.csv line {n} (index {n - 1})" for n in (6, 7, 8)]
    assert "index ?" not in cap.err


def test_strict_leaves_no_partial_file_and_keeps_an_earlier_one(tmp_path, capsys):
    root = tmp_path / "s"
    make_fixture(root)
    out = tmp_path / "ds.mcap"
    assert deepsense.main([str(root), "--out", str(out), "--strict"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("ccisac-import-deepsense: scenario23.csv line 6 (index 5): unit1_rgb")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["s"]  # no partial left over
    out.write_bytes(b"an earlier import")
    assert deepsense.main([str(root), "--out", str(out), "--strict"]) == 2
    assert out.read_bytes() == b"an earlier import"


def test_a_complete_import_appears_under_its_name_only(tmp_path):
    root = tmp_path / "s"
    make_fixture(root)
    out = tmp_path / "new" / "ds.mcap"  # the folder is created
    res = deepsense.import_scenario(root, out, log=io.StringIO())
    assert res["written"] == 4
    assert [p.name for p in out.parent.iterdir()] == ["ds.mcap"]
    assert not deepsense.partial_path(out).exists()
    assert sum(1 for _ in read_messages(out)) > 0
