"""A tiny ROS process that echoes every av_msgs type and answers the LoadPolicy service.

``avfleet doctor`` and the interface tests start it as a separate OS process to prove that
av_msgs really crosses a process boundary over DDS. Topics: ``<prefix>/in/<Type>`` is echoed
unchanged to ``<prefix>/out/<Type>``; the service ``<prefix>/load_policy`` answers success with
the path's SHA-256 as the policy hash. Run: ``python -m avfleet.ros_echo --prefix /x``.
"""

from __future__ import annotations

import argparse
import hashlib

from fleet_contract import rosenv
from fleet_contract.topics import reliable as echo_qos

MESSAGE_TYPES = ("Observation", "AccelCmd", "FleetRoster", "RosterEntry", "FleetState")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--prefix", default="/avfleet/echo")
    args = parser.parse_args(argv)

    context = rosenv.init()
    import av_msgs.msg
    import av_msgs.srv
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    node = rclpy.create_node("avfleet_echo", context=context)
    for name in MESSAGE_TYPES:
        msg_type = getattr(av_msgs.msg, name)
        pub = node.create_publisher(msg_type, f"{args.prefix}/out/{name}", echo_qos())
        node.create_subscription(msg_type, f"{args.prefix}/in/{name}", pub.publish, echo_qos())

    def load_policy(request, response):
        response.success = True
        response.message = f"echo: would load {request.path} at step {request.at_step}"
        response.policy_hash = hashlib.sha256(request.path.encode()).hexdigest()
        return response

    node.create_service(av_msgs.srv.LoadPolicy, f"{args.prefix}/load_policy", load_policy)
    node.get_logger().info(f"echoing av_msgs under {args.prefix}")
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        if context.ok():
            context.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
