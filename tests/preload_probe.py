"""Child process of test_fork_preload: a controller started the way a forked one starts, after
the fork server's preload; it writes (to argv[1]) the modules its start-up imported beyond the
preload, then runs on until stopped."""

import importlib
import json
import os
import sys

from fleet_launch.processes import CliForkServer

for module in CliForkServer.PRELOAD:
    importlib.import_module(module)
import av_agent_node.node  # noqa: E402

preloaded = set(sys.modules)
real_spin = av_agent_node.node.spin


def spin_after_report(*args):
    with open(sys.argv[1] + ".part", "w") as f:
        json.dump(sorted(set(sys.modules) - preloaded), f)
    os.replace(sys.argv[1] + ".part", sys.argv[1])  # the test sees all of it or nothing
    real_spin(*args)


av_agent_node.node.spin = spin_after_report
from avfleet.cli import main  # noqa: E402  (preloaded: imports nothing new)

sys.exit(main(sys.argv[2:]))
