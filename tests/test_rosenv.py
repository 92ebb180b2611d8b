"""The ROS environment is loopback-only whatever the user set, and user settings otherwise win."""

import os
import time
from pathlib import Path

import pytest

from fleet_contract import rosenv


def test_defaults_use_the_shipped_loopback_profile(tmp_path):
    env = {"XDG_STATE_HOME": str(tmp_path)}
    s = rosenv.prepare(env, domain_id=17)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(rosenv.PROFILE_PATH)
    assert "127.0.0.1" in rosenv.PROFILE_PATH.read_text()
    assert env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert s.domain_id == 17 and env["ROS_DOMAIN_ID"] == "17"
    assert Path(env["ROS_LOG_DIR"]).is_dir() and env["ROS_LOG_DIR"].startswith(str(tmp_path))
    assert s.notes == ()


def test_user_off_range_is_kept(tmp_path):
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "off", "ROS_LOG_DIR": str(tmp_path)}
    rosenv.prepare(env)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "OFF"
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in env


@pytest.mark.parametrize("value", ["LOCALHOST", "localhost"])
def test_localhost_gets_the_loopback_profile(value, tmp_path, capsys):
    """rmw_fastrtps's LOCALHOST mode binds every interface; the profile binds 127.0.0.1 only."""
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": value, "ROS_LOG_DIR": str(tmp_path)}
    s = rosenv.prepare(env)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(rosenv.PROFILE_PATH) == s.profile
    assert s.notes == () and capsys.readouterr().err == ""


def test_localhost_with_the_users_own_profile_is_kept(tmp_path):
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "FASTRTPS_DEFAULT_PROFILES_FILE": "/my/profile.xml",
           "ROS_LOG_DIR": str(tmp_path)}
    s = rosenv.prepare(env)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and s.profile == "/my/profile.xml"


def test_legacy_localhost_only_counts_as_localhost(tmp_path):
    env = {"ROS_LOCALHOST_ONLY": "1", "ROS_LOG_DIR": str(tmp_path)}
    rosenv.prepare(env)
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(rosenv.PROFILE_PATH)
    assert "ROS_LOCALHOST_ONLY" not in env  # nothing left for rmw_fastrtps to widen the sockets with


@pytest.mark.parametrize("value", ["SUBNET", "SYSTEM_DEFAULT", "bogus"])
def test_ranges_that_leave_loopback_are_replaced(value, tmp_path, capsys):
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": value, "ROS_LOG_DIR": str(tmp_path)}
    s = rosenv.prepare(env)
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(rosenv.PROFILE_PATH)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert s.notes and value.upper() in s.notes[0]
    assert "replaced" in capsys.readouterr().err


def test_user_profile_domain_and_log_dir_win(tmp_path):
    profile = tmp_path / "mine.xml"
    profile.write_text("<dds/>")
    env = {"FASTRTPS_DEFAULT_PROFILES_FILE": str(profile), "ROS_DOMAIN_ID": "5",
           "ROS_LOG_DIR": str(tmp_path / "logs")}
    s = rosenv.prepare(env, domain_id=99, log_dir=tmp_path / "other")
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(profile)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert s.domain_id == 5
    assert env["ROS_LOG_DIR"] == str(tmp_path / "logs")


@pytest.mark.parametrize("value, message", [("abc", "not an integer"), ("233", "outside"),
                                            ("-1", "outside")])
def test_bad_domain_id_is_refused(value, message, tmp_path):
    with pytest.raises(rosenv.RosEnvError, match=message):
        rosenv.prepare({"ROS_DOMAIN_ID": value, "ROS_LOG_DIR": str(tmp_path)})


def test_other_rmw_is_refused(tmp_path):
    with pytest.raises(rosenv.RosEnvError, match="rmw_cyclonedds_cpp"):
        rosenv.prepare({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp", "ROS_LOG_DIR": str(tmp_path)})


@pytest.mark.ros
@pytest.mark.parametrize("user_range", [None, "LOCALHOST"])
def test_a_ros_process_binds_only_loopback(spawn, ros_env, user_range):
    """With avfleet's defaults, and with the user's own LOCALHOST setting (which rmw_fastrtps alone
    honours with sockets on every interface), a running node binds 127.0.0.1 only."""
    env = dict(ros_env)
    if user_range:
        for var in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE"):
            env.pop(var)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = user_range
    echo = spawn("avfleet.ros_echo", "--prefix", "/sockets", env=env)
    deadline = time.monotonic() + 20
    socks = []
    while time.monotonic() < deadline and not socks:
        time.sleep(0.3)
        assert echo.poll() is None, echo.log_path.read_text()
        if "echoing" in echo.log_path.read_text():
            socks = rosenv.udp_sockets(echo.pid)
    assert socks, "the echo process opened no UDP socket"
    assert {addr for addr, _ in socks} == {rosenv.LOOPBACK_HEX}, f"non-loopback sockets: {socks}"


def test_clean_shm_removes_only_unlocked_unmapped_old_port_files(tmp_path):
    old = time.time() - 60
    files = {n: tmp_path / n for n in ("fastrtps_port999", "sem.fastrtps_port999_mutex",
                                       "fastrtps_port998", "fastrtps_port998_el", "fastrtps_port997")}
    for name, f in files.items():
        f.write_bytes(b"x")
        if name != "fastrtps_port997":  # 997 was just created: maybe a participant starting up
            os.utime(f, (old, old))
    rosenv.clean_shm(str(tmp_path))
    assert {f.name for f in tmp_path.iterdir()} == {"fastrtps_port998", "fastrtps_port998_el", "fastrtps_port997"}


def test_peers_are_checked_addresses():
    assert rosenv.parse_peers(" 10.0.0.1, 10.0.0.2 ") == ("10.0.0.1", "10.0.0.2")
    for text, message in [("10.0.0.1", "at least two"), ("10.0.0.1,10.0.0.1", "once"),
                          ("10.0.0.1,host-b", "'host-b' is not an IPv4 address"),
                          ("10.0.0.1,127.0.0.1", "not a host's unicast address"),
                          ("10.0.0.1,239.255.0.1", "not a host's unicast address"),
                          ("10.0.0.1,0.0.0.0", "not a host's unicast address")]:
        with pytest.raises(rosenv.RosEnvError, match=message):
            rosenv.parse_peers(text)


def test_the_private_profile_binds_this_hosts_address_and_lists_every_peer(tmp_path):
    import xml.etree.ElementTree as ET

    # 127.0.0.1 stands for this host's private address: the only one of the two a socket can bind
    path, own = rosenv.private_profile(("10.255.255.1", "127.0.0.1"), tmp_path)
    assert own == "127.0.0.1"
    ns = {"d": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(path).getroot()
    assert [t.text for t in root.findall(".//d:transport_descriptor/d:type", ns)] == ["UDPv4"]  # no SHM
    assert [a.text for a in root.findall(".//d:interfaceWhiteList/d:address", ns)] == ["127.0.0.1"]
    assert [a.text for a in root.findall(".//d:initialPeersList//d:address", ns)] == ["10.255.255.1", "127.0.0.1"]
    assert [a.text for a in root.findall(".//d:metatrafficUnicastLocatorList//d:address", ns)] == ["127.0.0.1"]
    assert root.find(".//d:metatrafficMulticastLocatorList", ns) is None
    assert [t.text for t in root.findall(".//d:userTransports/d:transport_id", ns)] == ["udp_private"]
    # the same peers give the same file; prepare points rmw_fastrtps at it and keeps its settings
    env = {"ROS_LOG_DIR": str(tmp_path), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    settings = rosenv.prepare(env, peers=("10.255.255.1", "127.0.0.1"))
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).read_text() == path.read_text()
    assert settings.discovery.startswith("private network: UDP on 127.0.0.1")
    Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).unlink()


def test_peers_without_an_address_of_this_host_are_refused(tmp_path):
    with pytest.raises(rosenv.RosEnvError, match="exactly one address of this host; it holds none"):
        rosenv.private_profile(("10.255.255.1", "10.255.255.2"), tmp_path)
    assert not list(tmp_path.iterdir())
