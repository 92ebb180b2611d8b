"""`make test` runs two pytest-xdist workers with `--dist loadgroup`, and the suite relies on its
`xdist_group` marks: the tests that start a Ray head run on one worker (two heads would contend for
Ray's fixed ports), and tests that share an expensive module fixture run it once. Nothing fails when
the grouping stops working (it did, silently, on pytest 9.2), so this checks it on the installed
pytest and pytest-xdist."""

import os
import subprocess
import sys

GROUPED = """
import os
import pytest

@pytest.mark.xdist_group("one")
@pytest.mark.parametrize("i", range(6))
def test_grouped(i):
    with open(os.path.join(os.environ["GROUPS_OUT"], f"grouped{i}"), "w") as f:
        f.write(os.environ["PYTEST_XDIST_WORKER"])

@pytest.mark.parametrize("i", range(6))
def test_free(i):
    pass
"""


def test_a_group_runs_on_one_worker(tmp_path):
    (tmp_path / "test_groups.py").write_text(GROUPED)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    (tmp_path / "out").mkdir()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "2", "--dist", "loadgroup",
                        "test_groups.py"], cwd=tmp_path, env=os.environ | {"GROUPS_OUT": str(tmp_path / "out")},
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    workers = [(tmp_path / "out" / f"grouped{i}").read_text() for i in range(6)]
    assert len(set(workers)) == 1, f"the group ran on workers {workers}"
