"""fleet_contract.report: write_json is atomic and leaves nothing behind; the two-sample tests every table uses."""

from __future__ import annotations

import json
import math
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


def test_two_sample_tests_by_hand():
    # means 10 and 5, variances 4 and 1, n 3 each: t = 5 / sqrt(4/3 + 1/3) = 3.873,
    # Welch-Satterthwaite df = (5/3)^2 / ((4/3)^2/2 + (1/3)^2/2) = 2.94
    t, welch_p, mw_p = report.two_sample_tests([8, 10, 12], [4, 5, 6])
    assert abs(t - 3.873) < 1e-3
    from scipy import stats

    assert abs(welch_p - 2 * stats.t.sf(3.873, 2.941)) < 1e-3
    assert abs(mw_p - 0.1) < 1e-9  # every one of three above every one of three: the exact U p is 2/20
    t_rev, p_rev, _ = report.two_sample_tests([4, 5, 6], [8, 10, 12])
    assert t_rev == -t and p_rev == welch_p


def test_two_sample_tests_of_equal_constants_find_no_difference():
    assert report.two_sample_tests([3.0, 3.0, 3.0], [3.0, 3.0]) == (0.0, 1.0, 1.0)
    t, p, _ = report.two_sample_tests([3.0, 3.0], [4.0, 4.0])  # constant but different: certain
    assert t == -math.inf and p == 0.0
