"""Everything a controller process loads before its nodes run, loaded once by the fork server.

``avfleet run`` forks every controller from one server (``fleet_launch.processes.CliForkServer``).
What the server has imported, a forked child has for free; what it has not, each of twenty
children imports again while they share two cores at launch. Importing torch and the package
roots alone left each child about 140 modules to import (rclpy's node, executor and parameter
services, the message packages and their type-support libraries, safetensors, the policy
networks, the scenario's constants) and about 0.18 s of CPU to spend before its node existed;
with this module preloaded it is about 0.04 s (docs/fleet.md, "Fleet ready").
``tests/test_fork_preload.py`` fails if a controller imports something this leaves out.

Importing loads code and shared libraries only; it starts no thread, so forking stays safe.
"""


import numpy.ctypeslib  # noqa: F401  (safetensors.torch imports it lazily, when saving: the policy hash)
import rclpy.executors  # noqa: F401
import rclpy.experimental.events_executor  # noqa: F401
import rclpy.node  # noqa: F401
import rclpy.serialization  # noqa: F401  (raw subscriptions deserialize after their size bound)
import safetensors.torch  # noqa: F401
from av_msgs.msg import AccelCmd, FleetRoster, FleetState, Observation
from av_msgs.srv import LoadPolicy
from rcl_interfaces.msg import Log, ParameterEvent
from rcl_interfaces.srv import (
    DescribeParameters,
    GetParameters,
    GetParameterTypes,
    ListParameters,
    SetParameters,
    SetParametersAtomically,
)
from rclpy.type_support import check_for_type_support
from rosgraph_msgs.msg import Clock
from type_description_interfaces.srv import GetTypeDescription

import av_agent_node.node  # noqa: F401
import avfleet.cli  # noqa: F401  (and with it every subcommand's module: light, their heavy imports are lazy)
import experiments.alinea_grid  # noqa: F401  (avfleet tune-alinea's options take their defaults from it)
import fleet_contract.lifeline  # noqa: F401
import fleet_control.policy_loading  # noqa: F401
import fleet_policy.attention  # noqa: F401
import fleet_policy.mlp  # noqa: F401
import fleet_policy.numpy_forward  # noqa: F401
import merge_scenario  # noqa: F401
import training.config  # noqa: F401  (the CLI builds `avfleet train`'s options from it)

# The type-support library of each interface a controller's nodes create an endpoint for.
for _interface in (AccelCmd, FleetRoster, FleetState, Observation, LoadPolicy, Log, ParameterEvent, DescribeParameters,
                   GetParameters, GetParameterTypes, ListParameters, SetParameters, SetParametersAtomically,
                   Clock, GetTypeDescription):
    check_for_type_support(_interface)
