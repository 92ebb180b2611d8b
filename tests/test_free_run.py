"""Free-run: a bridge that runs late slips its clock instead of counting the controllers late.

The bridge and a controller that answers every observation at once run in this process on one
executor, over real DDS and a real SUMO episode; the fault is a stall injected into one step's
publishing (seen on this machine for real when a new participant joined the domain).
"""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.ros

PERIOD_S = 0.5  # real-time factor 2: half a tick (250 ms) after a slip holds on a busy machine (two xdist workers)
STALL_S = 1.2    # more than two ticks


def _bridge_with_stall(stall_at: int | None):
    import av_msgs.msg
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor

    from fleet_contract import auth, rosenv, topics
    from merge_scenario import MergeSimulation, get_scenario
    from sumo_bridge_node.node import Bridge, BridgeOptions

    class StallingBridge(Bridge):
        def _publish_step(self, episode, step):
            if step == stall_at:
                time.sleep(STALL_S)
            super()._publish_step(episode, step)

    cfg = get_scenario("merge2", seed=0, horizon=24)
    context = rosenv.init()
    node = rclpy.create_node("sumo_bridge", context=context)
    controller = rclpy.create_node("controller_0", context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    executor.add_node(controller)
    sim = MergeSimulation(cfg)
    try:
        options = BridgeOptions(pool=1, sync="free-run", real_time_factor=cfg.control_dt / PERIOD_S,
                                wait_for_agents=False)
        keys = auth.FleetKeys(auth.new_key())
        bridge = StallingBridge(node, executor, sim, options, keys)
        cmd_pub = controller.create_publisher(av_msgs.msg.AccelCmd, topics.accel_cmd(0), topics.reliable())

        def answer(m):
            cmd = av_msgs.msg.AccelCmd(episode=m.episode, step=m.step, vehicle_id=m.vehicle_id, slot=0, accel=0.5,
                                       policy_hash="test", neighbours_used=0, seq=m.step + 1)
            cmd.mac = auth.mac(keys.slot(0), auth.command_bytes(cmd))
            cmd_pub.publish(cmd)

        controller.create_subscription(av_msgs.msg.Observation, topics.observation(0), answer, topics.reliable())
        deadline = time.monotonic() + 30
        while not (bridge.obs_pubs[0].get_subscription_count() and cmd_pub.get_subscription_count()):
            assert time.monotonic() < deadline, "the two nodes did not match"
            executor.spin_once(timeout_sec=0.05)
        t0 = time.perf_counter()
        ep = bridge.run_episode(0, 0)
        return ep, time.perf_counter() - t0
    finally:
        sim.close()
        executor.shutdown()
        controller.destroy_node()
        node.destroy_node()
        context.try_shutdown()


@pytest.mark.parametrize("stall_at", [None, 12])
def test_a_late_step_slips_the_clock_and_misses_no_command(ros_env, stall_at):
    ep, wall = _bridge_with_stall(stall_at)
    assert ep["commands_applied"] >= 10  # slot 0 is bound for most of the 24 steps
    assert ep["commands_missing"] == 0
    # The stall slips the clock once; a busy machine may slip it more (a step published late),
    # never less, and never costs a command.
    injected = 0 if stall_at is None else 1
    assert ep["clock_slips"] >= injected
    # The clock keeps its rate around the slip: 24 ticks; with the stall, the stalled step's tick
    # becomes the stall plus half a tick. It never runs fast; it runs late only by its slips.
    expected = 24 * PERIOD_S if stall_at is None else 23.5 * PERIOD_S + STALL_S
    assert wall > expected - 0.1
    if ep["clock_slips"] == injected:
        assert wall < expected + 0.4
