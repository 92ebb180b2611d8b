"""A real fleet with the roadside unit (`avfleet run --roadside`), and a stranger on its domain and
namespace who forges, tampers with and replays roadside views: the controller process accepts every
real view, whose vehicles are SUMO's own ramp vehicles (its fcd output), and refuses and counts
every forgery; the run's bag (`--record`) holds every real view. The rules by hand are in test_roadside_messages.py."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections import Counter

import pytest
import rosutil

from fleet_contract import auth
from merge_scenario import get_scenario
from merge_scenario.network import network_info, scenario_files
from merge_scenario.roadside import DEFAULT_RANGE_M

HORIZON = 120
LAST_STEP = HORIZON - 10  # the stranger answers the views before it
# A busy ramp (six times Flow's inflow): its vehicles queue there, so most views hold some. At most 20x
# real time (6 s): the stranger's writers are matched by the fleet's new process within a second or two.
FLEET = ("--scenario", "merge2", "--set", "ramp_inflow=600", "--horizon", str(HORIZON), "--pool", "4",
         "--mode", "threads", "--seed", "3", "--real-time-factor", "20", "--roadside")


class Stranger(rosutil.Stranger):
    """A process on the fleet's domain and namespace without its key: for every real view it hears
    it sends a view of a step past the episode's end under a key of its own, one without a MAC, the
    real view with its step so changed (were one of them kept, every later real view would be
    refused as replayed), the real view of the step before, and a view larger than any the fleet sends
    (from a participant of its own). ``sent``: how many of each, by the reason a receiver gives.
    What it sends before the fleet's new process has matched its writers is lost in DDS, so a
    receiver counts at most that many."""

    def __init__(self, namespace: str):
        import av_msgs.msg as m
        from rclpy.serialization import deserialize_message, serialize_message

        from fleet_contract import topics

        super().__init__("stranger", namespace)
        self.m = m
        deep = topics.reliable()
        deep.depth = 1000
        self.pub = self.node.create_publisher(m.RoadsideView, topics.ROADSIDE, deep)
        self.flood_pub = self.flood_node.create_publisher(m.RoadsideView, topics.ROADSIDE, deep)
        # 24 KB: more vehicles than merge2's road holds (fleet_control.message_bounds)
        self.huge = serialize_message(m.RoadsideView(vehicles=[m.RampVehicle(vehicle_id="v" * 32)] * 320))
        self.key = auth.FleetKeys(auth.new_key())
        self.sent = Counter()
        self.last_real = None
        self.real_macs: set[bytes] = set()
        # Raw, so that its own oversized views cost it no deserialization.
        self.node.create_subscription(m.RoadsideView, topics.ROADSIDE, lambda raw: len(raw) < 65536 and self.on_view(
            deserialize_message(raw, m.RoadsideView)), topics.reader(), raw=True)

    def on_view(self, v):
        tag = bytes(v.mac)
        if not tag or tag in self.real_macs or auth.verify(self.key.roadside, auth.roadside_bytes(v), tag):
            return  # one of its own: unsigned, a copy of a real MAC, or under its own key
        self.real_macs.add(tag)
        if v.step >= LAST_STEP:
            return  # too late to be counted before the fleet stops
        ahead = {"episode": v.episode, "step": v.step + HORIZON}
        forged = self.m.RoadsideView(header=v.header, range_m=v.range_m, vehicles=list(v.vehicles), **ahead)
        forged.mac = auth.mac(self.key.roadside, auth.roadside_bytes(forged))
        unsigned = self.m.RoadsideView(header=v.header, range_m=v.range_m, vehicles=list(v.vehicles), **ahead)
        tampered = self.m.RoadsideView(header=v.header, range_m=v.range_m, vehicles=list(v.vehicles), mac=v.mac,
                                       **ahead)
        out = [("forged", forged), ("unauthenticated", unsigned), ("forged", tampered)]
        if self.last_real is not None:
            out.append(("replayed", self.last_real))
        for reason, msg in out:
            self.pub.publish(msg)
            self.sent[reason] += 1
        self.flood_pub.publish(self.huge)
        self.sent["oversized"] += 1
        self.last_real = v

    def run(self, until):
        while not until():
            self.executor.spin_once(timeout_sec=0.02)


def fcd_ramp_vehicles(fcd, net, time):
    """SUMO's own ramp vehicles within the default range at ``time`` (its fcd output): id ->
    (position to the exit, speed), from each vehicle's lane and position on it."""
    lanes = {lane for chain, m in zip(net.ramp_chains, net.merges) for lane in chain[:chain.index(f"{m.post}_0")]}
    point = net.exit_distance[f"{net.merges[0].post}_0"]
    out = {}
    for v in fcd[time]:
        if v.get("lane") in lanes:
            position = net.exit_distance[v.get("lane")] - float(v.get("pos"))
            if position - point <= DEFAULT_RANGE_M:
                out[v.get("id")] = (position, float(v.get("speed")))
    return out


@pytest.mark.ros
def test_a_fleet_with_the_roadside_accepts_its_views_and_refuses_a_strangers(spawn, tmp_path):
    ns = "/fleet_roadside"
    stranger = Stranger(ns)  # in place before the fleet starts
    out = tmp_path / "run"
    proc = spawn("avfleet.cli", "run", "--out", str(out), "--sumo-output", str(tmp_path / "sumo"), *FLEET,
                 "--namespace", ns, "--record", str(tmp_path / "bag"), name="fleet")
    try:
        stranger.run(until=lambda: proc.poll() is not None)
    finally:
        stranger.close()
    assert proc.returncode == 0, proc.log_path.read_text()[-3000:]
    res = json.loads((out / "results.json").read_text())
    (stats,) = [json.loads(f.read_text()) for f in out.glob("agent_*_links.json")]
    first = stats["0"]

    # Every real view reached the controller process and was accepted: none was lost to a forgery.
    side = res["roadside"]
    assert side["views_published"] == side["views_accepted"] == first["roadside_accepted"] == HORIZON
    assert side["vehicles_accepted"] == side["vehicles_published"] == first["roadside_vehicles"]

    # What it accepted is what SUMO had on the ramp: every step's count, and the last view's rows.
    cfg = get_scenario("merge2", ramp_inflow=600, horizon=HORIZON, seed=3)
    net = network_info(str(scenario_files(cfg).net))
    (episode_dir,) = (tmp_path / "sumo").iterdir()
    fcd = {float(t.get("time")): list(t) for t in ET.parse(episode_dir / "fcd.xml").getroot().iter("timestep")}
    # SUMO labels a step's output with the time it began: the state at the start of control step k
    # (sim time k s) is fcd's at k s less a SUMO step. Step 0 comes before SUMO's first step, and
    # its view is empty, as its observations are.
    per_step = [{}] + [fcd_ramp_vehicles(fcd, net, k * cfg.control_dt - cfg.sim_step) for k in range(1, HORIZON)]
    assert side["vehicles_accepted"] == sum(map(len, per_step)) > HORIZON  # a busy ramp: the check is not empty
    last = first["roadside_view"]
    assert (last["episode"], last["step"]) == (0, HORIZON - 1) and last["stamp_s"] == (HORIZON - 1) * cfg.control_dt
    sumo = per_step[-1]
    assert {v["vehicle_id"] for v in last["vehicles"]} == set(sumo) and sumo
    for v in last["vehicles"]:
        position, speed = sumo[v["vehicle_id"]]
        assert v["position"] == pytest.approx(position, abs=1e-5) and v["speed"] == pytest.approx(speed, abs=1e-5)

    # Every forgery that reached it was refused (none was accepted: the counts above are exact), and
    # counted by its reason; most of what the stranger sent reached it.
    dropped = {k.removeprefix("roadside_"): n for k, n in res["messages_dropped"].items() if k.startswith("roadside_")}
    assert set(dropped) == {"forged", "unauthenticated", "replayed", "oversized"}, res["messages_dropped"]
    for reason, n in dropped.items():
        assert stranger.sent[reason] / 4 < n <= stranger.sent[reason], (reason, dropped, stranger.sent)
    assert res["commands_missing"] == 0 and res["gather_timeouts"] == 0

    # The bag holds the views as they were on the wire: every real one (each step's, under its real
    # MAC), and the stranger's beside them; the last real one is the view the controller accepted.
    from fleet_bags import read_messages

    topic = f"{ns}/roadside/view"
    recorded = [m for _, _, m in read_messages(tmp_path / "bag", {topic})]
    real = {(v.episode, v.step, bytes(v.mac)): v for v in recorded if v.step < HORIZON and len(v.mac)}
    assert sorted(k[1] for k in real) == list(range(HORIZON))  # one real view a step: forgeries step past it
    assert len(recorded) > HORIZON
    (final,) = [v for k, v in real.items() if k[1] == HORIZON - 1]
    assert [r.vehicle_id for r in final.vehicles] == [v["vehicle_id"] for v in last["vehicles"]]


@pytest.mark.parametrize("options, says", [({"roadside_range": 50.0}, "give --roadside as well"),
                                           ({"roadside": True, "roadside_range": 0.0}, "roadside-range")])
def test_a_bad_roadside_option_is_refused_by_name_before_anything_starts(options, says):
    from fleet_launch import Fleet
    from fleet_launch.commandline import CommandError

    with pytest.raises(CommandError, match=says):
        Fleet(horizon=10, **options).start()  # the options are checked before the reaper or any process starts
