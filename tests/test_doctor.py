"""`avfleet doctor` reports a ready machine, and fails clearly when something is missing."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

AVFLEET = Path(sys.executable).with_name("avfleet")


def _doctor(env, *args):
    return subprocess.run([str(AVFLEET), "doctor", *args], env=env, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.ros
def test_doctor_reports_versions_and_a_round_trip(ros_env, tmp_path):
    out = tmp_path / "doctor.json"
    r = _doctor(ros_env, "--pings", "5", "--json", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    for word in ("python", "rclpy", "rmw_fastrtps_cpp", "sumo", "torch", "discovery", "round trip"):
        assert word in r.stdout
    report = json.loads(out.read_text())
    assert report["ok"] is True
    assert report["round_trip_ms"]["n"] == 5 and report["round_trip_ms"]["p50"] > 0
    assert report["discovery"]["domain_id"] == int(ros_env["ROS_DOMAIN_ID"])
    assert report["bound_addresses"] == ["127.0.0.1"] and "bound to 127.0.0.1" in r.stdout


def test_doctor_fails_when_sockets_leave_loopback_that_was_asked_for(ros_env, tmp_path):
    """The user's own profile (one without an interface whitelist) with LOCALHOST: rmw_fastrtps
    limits discovery to this host but binds every interface, and the doctor says so."""
    profile = tmp_path / "mine.xml"
    profile.write_text('<?xml version="1.0" encoding="UTF-8" ?>\n'
                       '<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><profiles>'
                       '<participant profile_name="mine" is_default_profile="true"><rtps/></participant>'
                       '</profiles></dds>\n')
    env = {**ros_env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "FASTRTPS_DEFAULT_PROFILES_FILE": str(profile)}
    r = _doctor(env, "--pings", "3")
    assert r.returncode == 1, r.stdout
    assert "NOT LOOPBACK" in r.stdout and "0.0.0.0" in r.stdout and "failing: sockets" in r.stdout


def test_doctor_fails_clearly_on_a_bad_domain(ros_env):
    r = _doctor({**ros_env, "ROS_DOMAIN_ID": "999"})
    assert r.returncode == 1
    assert "ROS_DOMAIN_ID=999 is outside" in r.stdout and "NOT ready" in r.stdout


def test_doctor_names_a_missing_package(ros_env, tmp_path):
    # Stand-in for an uninstalled torch: a module that fails to import, first on the path.
    (tmp_path / "torch.py").write_text("raise ImportError('No module named torch')\n")
    r = _doctor({**ros_env, "PYTHONPATH": str(tmp_path)})
    assert r.returncode == 1
    assert "torch      MISSING: ImportError" in r.stdout
    assert "failing: torch" in r.stdout


def test_concurrent_ros_tests_get_distinct_domains(ros_env):
    from conftest import _reserve_domain

    other, lock = _reserve_domain()
    try:
        assert other != int(ros_env["ROS_DOMAIN_ID"])
    finally:
        lock.close()
