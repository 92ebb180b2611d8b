"""`pip install .` and av_msgs beside it (`pip install --no-build-isolation ./msgs_schema`) make a
working installation in a new virtualenv: pyproject.toml declares everything avfleet needs.

It installs from this machine's pip configuration (its index and wheel folders, no network needed)
with requirements.txt as constraints, so pip reuses the wheels its cache and the local index hold.
"""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# What the build does not read: the environment, logs, results, the checkpoints and the studies.
LEFT_OUT = {".venv", ".git", "runs", "build", "checkpoints", "studies", "docs", "tests", "scripts", "examples"}


def _source(dirname: str, names: list[str]) -> list[str]:
    top = Path(dirname) == ROOT
    return [n for n in names if n == "__pycache__" or n.endswith(".egg-info") or (top and n in LEFT_OUT)]


def _pip(python: Path, *args: str, env: dict) -> None:
    # --no-compile as scripts/setup_venv.sh: byte-compiling every installed module is a third of the time
    r = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-compile",
                        *args],
                       env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow
@pytest.mark.ros
@pytest.mark.timeout(1500)
def test_pip_install_into_a_new_virtualenv_gives_a_working_doctor(ros_env, tmp_path):
    src = tmp_path / "src"  # a copy, so that the build writes nothing into the checkout
    shutil.copytree(ROOT, src, ignore=_source)
    # A venv made from .venv's python must not inherit the ROS wheels' bootstrap state, nor this
    # checkout on its path (as scripts/setup_venv.sh).
    env = {k: v for k, v in ros_env.items() if k not in ("LD_LIBRARY_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE",
                                                         "PYTHONPATH", "VIRTUAL_ENV")}
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], env=env, check=True, timeout=120)
    python = venv / "bin" / "python"
    _pip(python, "-c", str(src / "requirements.txt"), str(src), env=env)
    _pip(python, "--no-build-isolation", "-c", str(src / "requirements.txt"), str(src / "msgs_schema"), env=env)
    r = subprocess.run([str(venv / "bin" / "avfleet"), "doctor", "--pings", "5"], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "doctor: ready" in r.stdout
    # the installed packages, not this checkout
    where = subprocess.run([str(python), "-c", "import avfleet, fleet_launch; print(fleet_launch.__file__)"],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert where.stdout.startswith(str(venv)), where.stdout + where.stderr
