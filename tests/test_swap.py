"""Live checkpoint swaps on a running fleet (real processes): fleet-wide, refused, and per node; and
the swap protocol under attack and faults: replays across a controller's restart and across runs,
a stranger's swap server, a swap issued as the fleet starts, a restarted controller rejoining."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
from fleet_util import AVFLEET, avfleet, make_policy
from rosutil import ros_node, spin_until
from test_fleet import _wait_for

from fleet_contract import auth, topics
from fleet_launch import processes

pytestmark = pytest.mark.ros

POOL = 3


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    d = tmp_path_factory.mktemp("policies")
    return make_policy(d / "old", seed=1), make_policy(d / "new", seed=2)


@pytest.fixture
def key(fleet_key):
    return fleet_key


def _fleet(spawn, tmp_path, policy, key, horizon=130):
    """A small fleet in paced lockstep at 4x real time: the results of an unpaced lockstep, and an
    episode that lasts at least horizon / 4 s (32.5 s) on any machine, however fast.

    Returned once step 0 has run, so a swap issued then for step 120 has at least 30 s to arrive
    (an `avfleet swap` takes a few seconds to start, discover the fleet and ask), and one for the
    next step has the whole episode. Lockstep, not free-run: a free-run command that misses its tick
    counts as missing, and a machine busy with other work made the refused-swap test miss steps that
    had nothing to do with the swap; a lockstep step waits for every command (up to the deadline)."""
    for k in range(POOL):
        spawn("avfleet.cli", "agent", "--slot", str(k), "--pool", str(POOL), "--policy", str(policy),
              "--key-file", key.path, name=f"agent{k}")
    bridge = spawn("avfleet.cli", "bridge", "--scenario", "merge2", "--horizon", str(horizon),
                   "--pool", str(POOL), "--sync", "lockstep", "--real-time-factor", "4",
                   "--out", str(tmp_path / "bridge"), "--progress", "--key-file", key.path, name="bridge")
    _wait_for(bridge.log_path, "progress 0 0\n", 90, bridge)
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


def _fleet_state(node, executor, keys, ns: str = "") -> auth.RequestGate:
    """A gate that follows the newest fleet state the bridge signed (``gate.state``), as a late
    joiner gets it; returned once it has one."""
    from av_msgs.msg import FleetState

    gate = auth.RequestGate(keys)
    node.create_subscription(FleetState, f"{ns}/{topics.STATE}", gate.observe, topics.state())
    spin_until(executor, lambda: gate.state is not None, 60, "the fleet's state")
    return gate


def _call(node, executor, service: str, request):
    from av_msgs.srv import LoadPolicy

    client = node.create_client(LoadPolicy, service)
    futures = []

    def answered() -> bool:
        # A server discovered may not have matched this client's reply reader yet: the same request
        # again every second, as the fleet's own clients do, until an answer comes back.
        if not futures or time.monotonic() - futures[-1][0] > 1.0:
            futures.append((time.monotonic(), client.call_async(request)))
        return any(f.done() for _, f in futures)

    spin_until(executor, answered, 60, f"the answer of {service}")
    node.destroy_client(client)
    return next(f.result() for _, f in futures if f.done())


def test_one_controller_swaps_alone_through_its_service_and_its_parameter_is_read_only(spawn, tmp_path, policies, key):
    from av_msgs.srv import LoadPolicy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    old, new = policies
    bridge = _fleet(spawn, tmp_path, old, key, horizon=150)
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
        run_id = _fleet_state(node, executor, key.keys).run_id

        def signed(path):
            # At a fixed step, so the episode (which slots get which AVs, and when) does not depend on
            # how long the calls above took: every slot has been bound by step 120 on this seed.
            return auth.sign_request(key.keys, load.service_name, LoadPolicy.Request(path=path, at_step=120), run_id,
                                     auth.deadline_ns(30))

        missing = call(load, signed(str(tmp_path / "no")))
        assert not missing.success and "slot 1: refused" in missing.message
        request = signed(str(new))
        accepted = call(load, request)
        assert accepted.success and accepted.policy_hash == _hash(new)
        assert auth.reply_is_authentic(key.keys, load.service_name, request, accepted)
    ep = _finish(bridge, tmp_path)
    new_spans = [p for p in ep["policies"] if p["policy_hash"] == _hash(new)]
    assert new_spans and all(p["slots"] == [1] and p["first_step"] >= 120 for p in new_spans)
    old_slots = {s for p in ep["policies"] if p["policy_hash"] == _hash(old) for s in p["slots"]}
    assert {0, 2} <= old_slots


class Launch:
    """`avfleet run` in its own session, paced (free-run, 5x real time) with a horizon far beyond
    what a test waits for: the test waits on events, then stops it."""

    def __init__(self, env, out, policy, key, ns: str, pool: int = 3, horizon: int = 3000):
        self.out = out
        self.proc = subprocess.Popen([str(AVFLEET), "run", "--scenario", "merge2", "--horizon", str(horizon),
                                      "--pool", str(pool), "--sync", "free-run", "--real-time-factor", "5",
                                      "--policy", str(policy), "--key-file", key.path, "--namespace", ns,
                                      "--out", str(out)], env=env, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, start_new_session=True)

    def ready(self) -> dict:
        _wait_for(self.out / "bridge.log", "fleet ready", 120, self.proc)
        _wait_for(self.out / "pids.json", '"bridge"', 30, self.proc)
        return json.loads((self.out / "pids.json").read_text())

    def stop(self) -> str:
        if self.proc.poll() is None:
            processes.stop(self.proc, grace_s=20)
        return self.proc.stderr.read().decode()


def _swap(env, policy, key, ns: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([str(AVFLEET), "swap", "--policy", str(policy), "--key-file", key.path, "--namespace", ns,
                             "--timeout", "120", *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _capture(node, service: str, captured: list):
    """A stranger's server on ``service``: it keeps every request it hears and answers without a MAC,
    a little late, so that the fleet's own server usually answers first."""
    from av_msgs.srv import LoadPolicy

    def serve(request, response):
        captured.append(request)
        time.sleep(0.2)
        response.success, response.message = True, "swap accepted by a stranger"
        return response

    return node.create_service(LoadPolicy, service, serve)


def _refusal(answer) -> str:
    assert not answer.success, answer.message
    return answer.message.rsplit("request refused: ", 1)[-1]


def test_a_restarted_controller_rejoins_the_swapped_policy_and_refuses_replays_as_a_new_run_does(
        ros_env, tmp_path, policies, key):
    """The owner swaps twice (first with its own client, then with `avfleet swap`, while a stranger's
    server on slot 0's service captures the bridge's request); slot 0's controller is killed and
    restarted: it drives the swapped policy and refuses the replays; a new run with the same key and
    namespace refuses them too."""
    from av_msgs.msg import AccelCmd
    from av_msgs.srv import LoadPolicy

    old, new = policies
    ns = "/swap_replays"
    run = Launch(ros_env, tmp_path / "run1", old, key, ns)
    with ros_node("stranger") as (node, executor):
        try:
            pids = run.ready()
            state = _fleet_state(node, executor, key.keys, ns)
            bridge = f"{ns}/{topics.LOAD_POLICY}"
            owners = auth.sign_request(key.keys, bridge, LoadPolicy.Request(path=str(old)), state.run_id,
                                       auth.deadline_ns(60))
            first = _call(node, executor, bridge, owners)
            assert first.success and auth.reply_is_authentic(key.keys, bridge, owners, first), first.message
            # the bridge's client of slot 0 exists now: give discovery time to match it with the stranger's server
            to_slot0 = []
            server = _capture(node, f"{ns}/{topics.controller_load_policy(0)}", to_slot0)
            spin_until(executor, lambda: node.count_clients(f"{ns}/{topics.controller_load_policy(0)}") >= 1, 30,
                       "the bridge's client")
            settled = time.monotonic() + 2.0
            spin_until(executor, lambda: time.monotonic() > settled, 10, "discovery to settle")
            swap = _swap(ros_env, new, key, ns)
            spin_until(executor, lambda: swap.poll() is not None, 240, "avfleet swap")
            out, err = swap.communicate()
            assert swap.returncode == 0 and "every controller swaps to" in out, out + err
            spin_until(executor, lambda: state.state.swaps == 2, 30, "the state after the swap")
            assert state.state.policy_hash == _hash(new)
            # once it has taken effect, a controller restarted in any later step or episode drives it at once
            spin_until(executor, lambda: state.state.policy_from_step == -1, 30, "the state once the swap drives")
            node.destroy_service(server)
            staged = [r for r in to_slot0 if r.path == str(new)]
            assert staged, "the stranger's server heard no request of the bridge"

            commands = []
            node.create_subscription(AccelCmd, f"{ns}/{topics.accel_cmd(0)}", commands.append, topics.reliable())
            killed_us = time.time_ns() // 1000
            os.kill(pids["agents"]["0"], signal.SIGKILL)
            # the restarted controller's sequence numbers start above the time it started
            spin_until(executor, lambda: any(c.seq > killed_us for c in commands), 180,
                       "a command of the restarted controller")
            assert {c.policy_hash for c in commands if c.seq > killed_us} == {_hash(new)}
            replayed = _call(node, executor, f"{ns}/{topics.controller_load_policy(0)}", staged[0])
            assert _refusal(replayed) == "replayed"
            assert _refusal(_call(node, executor, bridge, owners)) == "replayed"
        finally:
            err = run.stop()
        assert "controller 0 restarted" in err, err[-2000:]

        run = Launch(ros_env, tmp_path / "run2", old, key, ns)
        try:
            run.ready()
            spin_until(executor, lambda: state.state.swaps == 0, 60, "the new run's state")
            assert _refusal(_call(node, executor, bridge, owners)) == "other_run"
            answer = None
            while answer is None or _refusal(answer) == "no_run":  # until slot 0 has heard the new run
                answer = _call(node, executor, f"{ns}/{topics.controller_load_policy(0)}", staged[0])
            assert _refusal(answer) == "other_run"
            assert state.state.swaps == 0 and state.state.policy_hash == ""
        finally:
            run.stop()


def test_a_strangers_swap_server_is_detected_and_never_believed(ros_env, tmp_path, policies, key):
    """The fleet's signed state is there (a stranger can replay it: it is public), but the only
    servers of fleet/load_policy are strangers': one answers without a MAC, one with its own key."""
    from av_msgs.msg import FleetState
    from av_msgs.srv import LoadPolicy

    _, new = policies
    ns = "/swap_stranger"
    with ros_node("stranger") as (node, executor):
        state = FleetState(run_id="d" * 32, started_ns=time.time_ns(), policy_from_step=-1)
        state.mac = auth.mac(key.keys.bridge, auth.state_bytes(state))
        node.create_publisher(FleetState, f"{ns}/{topics.STATE}", topics.state()).publish(state)
        own_key = auth.FleetKeys(auth.new_key())

        def fake(request, response):
            response.success, response.message, response.policy_hash = True, "every controller swaps", "x"
            if len(request.path) % 2:
                auth.sign_reply(own_key, f"{ns}/{topics.LOAD_POLICY}", request, response)
            return response

        node.create_service(LoadPolicy, f"{ns}/{topics.LOAD_POLICY}", fake)
        swap = subprocess.Popen([str(AVFLEET), "swap", "--policy", str(new), "--key-file", key.path, "--namespace", ns,
                                 "--timeout", "6"], env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        spin_until(executor, lambda: swap.poll() is not None, 60, "avfleet swap")
        out, err = swap.communicate()
    assert swap.returncode == 2 and "accepted" not in out, out + err
    assert f"an answer not signed by the fleet was ignored: a stranger's server on {ns}/fleet/load_policy" in err
    assert "the fleet did not answer within 6 s" in err and "Traceback" not in err


def test_a_swap_without_a_fleet_says_so_and_a_stopped_swap_exits_cleanly(ros_env, tmp_path, policies, key):
    _, new = policies
    r = avfleet(ros_env, "swap", "--policy", str(new), "--key-file", key.path, "--namespace", "/nobody",
                "--timeout", "3")
    assert r.returncode == 2 and "no fleet answers on /nobody/fleet/state" in r.stderr, r.stderr
    empty = avfleet(ros_env, "swap", "--policy", " ", "--key-file", key.path, "--namespace", "/nobody")
    assert empty.returncode == 2 and "--policy: empty" in empty.stderr
    with ros_node("watcher") as (node, executor):
        def readers() -> set[bytes]:
            return {bytes(i.endpoint_gid) for i in node.get_subscriptions_info_by_topic(f"/nobody/{topics.STATE}")}

        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            before = readers()
            swap = _swap(ros_env, new, key, "/nobody")
            # In its wait for the fleet: its reader of the fleet's state is made after its stop signals
            # are deferred. A fixed sleep instead could signal a process still importing on a slow
            # machine, whose default handlers end it without a word.
            spin_until(executor, lambda before=before, swap=swap: readers() - before or swap.poll() is not None, 60,
                       "avfleet swap's reader of the fleet's state")
            swap.send_signal(sig)
            _, err = swap.communicate(timeout=30)
            assert swap.returncode == 130 and "interrupted" in err and "Traceback" not in err, (sig, err)


# How many launches the swap-at-launch test makes: the issue asks 20 of 20 (recorded in
# docs/fleet.md with AVFLEET_SWAP_LAUNCHES=20); a test run makes a few.
LAUNCHES = int(os.environ.get("AVFLEET_SWAP_LAUNCHES", "3"))


def test_a_swap_issued_as_the_fleet_starts_is_accepted_every_time(ros_env, tmp_path, policies, key):
    """`avfleet swap` started with `avfleet run`: it waits for the fleet's state, and its request,
    and the bridge's to each controller, are sent again until authentically answered."""
    old, new = policies
    accepted = 0
    for k in range(LAUNCHES):
        ns = f"/swap_at_launch_{k}"
        run = Launch(ros_env, tmp_path / f"run{k}", old, key, ns, pool=4)
        swap = _swap(ros_env, new, key, ns, "--at-step", "2000")
        try:
            out, err = swap.communicate(timeout=240)
        finally:
            run.stop()
        assert swap.returncode == 0, f"launch {k}: {out}{err}"
        assert out.count("drives from step 2000") == 4, out
        accepted += 1
    print(f"swap issued at launch: {accepted} of {LAUNCHES} accepted")
