"""Live checkpoint swaps on a running fleet (real processes): fleet-wide, refused, and per node."""

from __future__ import annotations

import json

import pytest
from fleet_util import avfleet, make_policy
from test_fleet import _wait_for

pytestmark = pytest.mark.ros

POOL = 3


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    d = tmp_path_factory.mktemp("policies")
    return make_policy(d / "old", seed=1), make_policy(d / "new", seed=2)


@pytest.fixture
def key(fleet_key):
    return fleet_key


def _fleet(spawn, tmp_path, policy, key, horizon=150):
    """A small fleet paced at 5x real time, so that it is still running while the test swaps.

    Free-run counts a command that misses its 200 ms tick as missing: at 10x (100 ms ticks) a
    machine busy with other work made the refused-swap test miss a few steps that had nothing to
    do with the swap."""
    for k in range(POOL):
        spawn("avfleet.cli", "agent", "--slot", str(k), "--pool", str(POOL), "--policy", str(policy),
              "--key-file", key.path, name=f"agent{k}")
    bridge = spawn("avfleet.cli", "bridge", "--scenario", "merge2", "--horizon", str(horizon),
                   "--pool", str(POOL), "--sync", "free-run", "--real-time-factor", "5",
                   "--out", str(tmp_path / "bridge"), "--progress", "--key-file", key.path, name="bridge")
    _wait_for(bridge.log_path, "progress 0 20\n", 90, bridge)
    return bridge


def _finish(bridge, tmp_path):
    assert bridge.wait(timeout=180) == 0, bridge.log_path.read_text()[-2000:]
    (ep,) = json.loads((tmp_path / "bridge" / "bridge.json").read_text())["episodes"]
    return ep


def _hash(policy_dir):
    return json.loads((policy_dir / "policy.json").read_text())["content_hash"][:16]


def test_fleet_wide_swap_at_step_k(spawn, ros_env, tmp_path, policies, key):
    old, new = policies
    bridge = _fleet(spawn, tmp_path, old, key)
    r = avfleet(ros_env, "swap", "--policy", str(new), "--at-step", "120", "--json", str(tmp_path / "swap.json"),
                "--key-file", key.path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "every controller swaps to" in r.stdout and r.stdout.count("drives from step 120") == POOL
    ep = _finish(bridge, tmp_path)
    spans = [(p["policy_hash"], p["first_step"], p["last_step"]) for p in ep["policies"]]
    assert [h for h, _, _ in spans] == [_hash(old), _hash(new)]
    assert spans[0][2] == 119 and spans[1][1] == 120  # no step mixes two policies
    assert ep["commands_missing"] == 0


@pytest.mark.parametrize("kind", ["corrupt", "wrong_spec"])
def test_bad_checkpoint_is_refused_and_driving_continues(spawn, ros_env, tmp_path, policies, kind, key):
    old, _ = policies
    bad = tmp_path / kind
    if kind == "corrupt":
        make_policy(bad, seed=4)
        w = bad / "weights.safetensors"
        w.write_bytes(w.read_bytes()[: len(w.read_bytes()) // 2])
        reason = "corrupt"
    else:
        from fleet_policy import Policy, PolicyConfig, save_checkpoint

        save_checkpoint(bad, Policy.create(PolicyConfig(), ["a", "b", "c", "d", "e"], seed=4))
        reason = "observation"
    bridge = _fleet(spawn, tmp_path, old, key)
    r = avfleet(ros_env, "swap", "--policy", str(bad), "--key-file", key.path)
    assert r.returncode == 1
    assert "no controller swapped" in r.stdout and reason in r.stdout.lower()
    ep = _finish(bridge, tmp_path)
    assert [p["policy_hash"] for p in ep["policies"]] == [_hash(old)]
    assert ep["commands_missing"] == 0  # not a step was missed


def test_one_controller_swaps_alone_through_its_service_and_its_parameter_is_read_only(spawn, tmp_path, policies, key):
    from av_msgs.srv import LoadPolicy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rosutil import ros_node, spin_until

    from fleet_contract import auth

    old, new = policies
    bridge = _fleet(spawn, tmp_path, old, key)
    with ros_node("swap_client") as (node, executor):
        params = node.create_client(SetParameters, "/av_controller_1/set_parameters")
        load = node.create_client(LoadPolicy, "/av/slot_1/load_policy")
        spin_until(executor, lambda: params.service_is_ready() and load.service_is_ready(), 30,
                   "the controller's services")

        def call(client, request):
            future = client.call_async(request)
            spin_until(executor, future.done, 30, "the answer")
            return future.result()

        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(new))
        refused = call(params, SetParameters.Request(parameters=[Parameter(name="policy_path", value=value)]))
        assert not refused.results[0].successful and "read-only" in refused.results[0].reason
        missing = call(load, auth.sign_request(key.keys, load.service_name, LoadPolicy.Request(path=str(tmp_path / "no"))))
        assert not missing.success and "slot 1: refused" in missing.message
        accepted = call(load, auth.sign_request(key.keys, load.service_name, LoadPolicy.Request(path=str(new))))
        assert accepted.success and accepted.policy_hash == _hash(new)
    ep = _finish(bridge, tmp_path)
    new_spans = [p for p in ep["policies"] if p["policy_hash"] == _hash(new)]
    assert new_spans and all(p["slots"] == [1] for p in new_spans)
    old_slots = {s for p in ep["policies"] if p["policy_hash"] == _hash(old) for s in p["slots"]}
    assert {0, 2} <= old_slots


def test_a_swap_asked_while_the_fleet_starts_waits_for_it_and_lands_at_step_k(ros_env, tmp_path, policies, key):
    import subprocess

    from fleet_util import AVFLEET

    old, new = policies
    ns = "/swap_at_start"
    run = subprocess.Popen([str(AVFLEET), "run", "--scenario", "merge2", "--horizon", "120", "--pool", "4",
                            "--policy", str(old), "--key-file", key.path, "--namespace", ns,
                            "--out", str(tmp_path / "run")], env=ros_env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE)
    try:
        swap = avfleet(ros_env, "swap", "--policy", str(new), "--at-step", "60", "--key-file", key.path,
                       "--namespace", ns)
        empty = avfleet(ros_env, "swap", "--policy", " ", "--key-file", key.path, "--namespace", ns)
        _, err = run.communicate(timeout=240)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err.decode()[-2000:]
    assert swap.returncode == 0, swap.stdout + swap.stderr
    assert swap.stdout.count("drives from step 60") == 4
    assert empty.returncode == 2 and "--policy: empty" in empty.stderr
    (ep,) = json.loads((tmp_path / "run" / "results.json").read_text())["episodes"]
    spans = [(p["policy_hash"], p["first_step"], p["last_step"]) for p in ep["policies"]]
    assert [h for h, _, _ in spans] == [_hash(old), _hash(new)] and spans[1][1] == 60
