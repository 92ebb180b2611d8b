"""The centralised upper bound (``--view global``): the attention policy with the whole road in view.

The same policy class as the deployed one, each AV's own 5 features and the attention among the
AVs unchanged, plus a global context: the step's global state (merge_scenario.global_state: every
vehicle's row, the queues at the entrances) through the centralised critic's ``GlobalEncoder``,
one vector per step, joined to every AV's trunk output before the action head. The actor thus sees
everything the centralised critic sees (``--critic global``) and more, which is what makes it an
honest upper bound of the policy class: what it gets is what a controller with the whole road in
view could get.

No vehicle can hear the global state, so the fleet can never run such a policy: its checkpoint's
architecture records ``view: global`` (fleet_policy.config.VIEWS), which fleet_policy's own
builder refuses (``IN_PROCESS_ONLY``), so ``avfleet run``, the controller nodes and a swap refuse
the checkpoint before anything drives. Only training builds it: ``build_policy_net`` wherever the
trainer makes or loads a network, ``load_policy`` for the in-process evaluations (``avfleet eval``,
``compare``, ``headroom``).

Rollouts run its forward pass in torch (``global_view_actor``), not in a numpy copy. Measured here
on one thread (15 AVs, 100 vehicle rows, a loaded machine): 1.09 ms per step, against 1.00 ms for
torch's forward of the local policy and 0.31 ms for its numpy forward; torch's per-call overhead is
the cost, the encoder adds 0.1 ms. A rollout step of merge2 (1.5-1.8 ms of simulation, 0.4 ms to
read the global state) so takes about a third longer than with numpy, which is fast enough for a
bound trained once, while a numpy variant would be a second copy of the encoder and the head to
keep equal to this one.
"""

from __future__ import annotations

import numpy as np
import torch

from fleet_policy import ActionSpec, ObservationSpec, PolicyConfig, PolicyOutput, build_net, load_checkpoint
from fleet_policy.attention import AttentionActorCritic
from fleet_policy.base import Graph
from merge_scenario.global_state import GlobalState

from .global_critic import GlobalEncoder

# (vehicles (B, M, C), mask (B, M), scalars (B, K)): a padded batch of global states
GlobalInput = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class GlobalViewActorCritic(AttentionActorCritic):
    """The attention actor-critic whose action head also reads the step's global state.

    The trunk ``pi`` and the value network are the attention network's; ``pi_global`` encodes the
    global state to ``hidden`` units, and ``pi_head`` maps [trunk, global context] to each AV's mean
    and log-variance. The value network stays the local one (``--critic global`` replaces it in the
    update, as for a local-view policy)."""

    def __init__(self, config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None):
        if config.view != "global":
            raise ValueError(f"GlobalViewActorCritic needs view 'global', got {config.view!r}")
        super().__init__(config, obs_spec, action_spec)
        self.pi_global = GlobalEncoder(config.hidden)
        self.pi_head = torch.nn.Linear(2 * config.hidden, 2)  # (mean, log-variance) from [trunk, context]
        torch.nn.init.orthogonal_(self.pi_head.weight, gain=0.01)
        torch.nn.init.zeros_(self.pi_head.bias)

    def forward(self, obs: torch.Tensor, positions: torch.Tensor, agent_mask: torch.Tensor | None = None,
                edge_mask: torch.Tensor | None = None, graph: Graph | None = None,
                global_state: GlobalInput | None = None) -> PolicyOutput:
        if global_state is None:
            raise ValueError("a global-view policy needs each step's global state (global_state=)")
        self.check_inputs(obs, positions)
        agent_mask = self.default_mask(obs, agent_mask)
        classes, ctx = self.graph(positions, agent_mask, edge_mask) if graph is None else graph
        x = self.normalise(obs)
        feats = self.pi(x, x, classes, ctx)  # B,N,hidden
        context = self.pi_global(*global_state)  # B,hidden
        feats = torch.cat([feats, context[:, None].expand(-1, feats.shape[1], -1)], -1)
        return self._head(feats, agent_mask, obs)

    def forward_one(self, obs: torch.Tensor, positions: torch.Tensor) -> PolicyOutput:
        raise ValueError("a global-view policy decides from the whole road, not from one vehicle's context")


def build_policy_net(config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None):
    """The network a config describes, a global-view one included (fleet_policy.build_net refuses it)."""
    if config.view == "global":
        return GlobalViewActorCritic(config, obs_spec, action_spec)
    return build_net(config, obs_spec, action_spec)


def load_policy(path, expected_spec=None, expected_action=None):
    """``fleet_policy.load_checkpoint`` for in-process use: a global-view policy loads too."""
    return load_checkpoint(path, expected_spec, expected_action, build=build_policy_net)


def global_input(g: GlobalState) -> GlobalInput:
    """One step's global state as a batch of one."""
    n = len(g.vehicles)
    return torch.from_numpy(g.vehicles)[None], torch.ones(1, n, dtype=torch.bool), torch.from_numpy(g.scalars)[None]


def batch_global_input(mb: dict) -> GlobalInput:
    """A minibatch's global states (training.batch.Batch.global_minibatch's names)."""
    return mb["global_vehicles"], mb["global_mask"], mb["global_scalars"]


def global_view_actor(net: GlobalViewActorCritic):
    """A rollout actor, ``act(features, positions, kept_edges, global_state) -> (mean, log_var,
    controlled)``, calling the torch network (see the module's note on why not numpy)."""

    def act(f: np.ndarray, p: np.ndarray, keep: np.ndarray | None, g: GlobalState):
        with torch.inference_mode():
            out = net(torch.from_numpy(f)[None], torch.from_numpy(p)[None], None,
                      None if keep is None else torch.from_numpy(keep)[None], global_state=global_input(g))
        return out.mean[0].numpy(), out.log_var[0].numpy(), out.controlled[0].numpy()

    return act
