"""fleet_contract.report.write_json: atomic, readable as any file the user writes, nothing left behind."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import pytest

from fleet_contract import report


def test_write_json_writes_the_object_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "sub" / "r.json"
    report.write_json(path, {"a": [1, 2.5], "b": None})
    assert json.loads(path.read_text()) == {"a": [1, 2.5], "b": None}
    assert path.read_text().endswith("\n") and os.listdir(path.parent) == ["r.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "r.json"
    report.write_json(path, {"old": 1})
    with pytest.raises(TypeError):
        report.write_json(path, {"new": object()})
    assert json.loads(path.read_text()) == {"old": 1} and os.listdir(tmp_path) == ["r.json"]


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_the_file_gets_the_mode_the_umask_gives(tmp_path, umask):
    path = tmp_path / "r.json"
    code = ("import os, sys; os.umask(int(sys.argv[2], 8)); from fleet_contract import report; "
            "report.write_json(sys.argv[1], [1])")
    subprocess.run([sys.executable, "-c", code, str(path), oct(umask)[2:]], check=True)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
