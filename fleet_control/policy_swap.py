"""Live policy swaps of one slot's controller: what drives, what is staged to drive from a step, and
the fleet's state, which a restarted controller follows to drive what the fleet drives.

A swap is asked for through the controller's load-policy service, whose requests pass the fleet's
``auth.RequestGate`` (signed under the swap key, for this run, fresh). ``loader(path)`` validates
and loads a checkpoint or a rule-based controller spec (raising CheckpointError or
ControllerSpecError with the reason); the staged policy drives from step ``at_step`` (-1: the next
step the controller answers).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from fleet_contract import auth

if TYPE_CHECKING:
    from fleet_control.classical import RuleController
    from fleet_policy.policy import Policy

    Driver = Policy | RuleController


class PolicySwap:
    """The policy one slot drives and the one staged to replace it; ``drop(kind, reason)`` counts a
    refused request or state, ``who`` names the slot in what it logs and answers."""

    def __init__(self, policy: Driver, keys: auth.FleetKeys, loader: Callable[[str], Driver] | None, logger: Any,
                 who: str, drop: Callable[[str, str], None]):
        self.policy = policy
        self.policy_hash = policy.policy_hash  # stamped on every command; computing it is not free
        self.requests = auth.RequestGate(keys)
        self.pending: tuple[Driver, int] | None = None  # (policy, the step it drives from)
        self._loader, self._logger, self._who, self._drop = loader, logger, who, drop

    @property
    def has_state(self) -> bool:
        """Whether the fleet's state has been heard (a rejoining controller waits for it)."""
        return self.requests.state is not None

    def stage(self, path: str, at_step: int = -1) -> tuple[bool, str]:
        """Validate and load ``path`` now; it drives from ``at_step``. Returns (ok, message)."""
        from fleet_control.classical import ControllerSpecError
        from fleet_policy import CheckpointError

        if self._loader is None:
            return False, f"{self._who}: this node cannot load policies"
        try:
            policy = self._loader(path)
        except (CheckpointError, ControllerSpecError, OSError) as e:
            msg = f"{self._who}: refused {path}: {e}"
            self._logger.warning(msg)
            return False, msg
        self.pending = (policy, at_step)
        when = "the next step" if at_step < 0 else f"step {at_step}"
        msg = f"{self._who}: policy {policy.policy_hash} from {path} drives from {when}"
        self._logger.info(msg)
        return True, msg

    def request(self, service: str, request: Any, response: Any, now_ns: int) -> Any:
        """Answer a load-policy request to ``service``: fill and (when the request is signed) sign
        ``response``. An empty path cancels the staged swap."""
        refused = self.requests.check(service, request, now_ns)
        if refused == auth.RESENT:
            return self.requests.resend(response)  # its answer was lost: the same answer, no new effect
        if refused:
            if refused not in auth.NOT_YET:  # not yet: the fleet's state is on its way, the bridge asks again
                self._drop("load_policy", refused)
            response.success, response.message = False, f"{self._who}: {auth.refusal(refused)}"
            # A request not signed with the key gets no signed answer: the MAC would vouch for nothing.
            return response if refused in auth.NOT_SIGNED else self.requests.answer(service, request, response)
        if request.path == "":
            self.pending = None  # a fleet-wide swap that another node refused: stand down
            response.success, response.message = True, f"{self._who}: pending swap cancelled"
        else:
            response.success, response.message = self.stage(request.path, request.at_step)
            response.policy_hash = self.pending[0].policy_hash if response.success else ""
        return self.requests.answer(service, request, response)

    def observe(self, state: Any) -> bool:
        """Adopt the fleet's ``state`` when it is authentic and newer than the one held, and follow
        its policy; returns whether it was adopted."""
        if not auth.state_is_authentic(self.requests.keys, state):
            self._drop("state", auth.FORGED if len(state.mac) else auth.UNAUTHENTICATED)
            return False
        if not self.requests.observe(state):
            return False
        if state.policy_hash:
            self._follow(state)
        return True

    def _follow(self, state: Any) -> None:
        """Drive the fleet's policy from the step it drives from, unless this slot already does (or
        has it staged): what a controller restarted after a swap needs to rejoin the fleet."""
        if self.pending is not None and self.pending[0].policy_hash == state.policy_hash:
            self.pending = (self.pending[0], state.policy_from_step)  # -1 once the swap has taken effect
            return
        if self.pending is None and self.policy_hash == state.policy_hash:
            return
        ok, _ = self.stage(state.policy_path, state.policy_from_step)
        if ok and self.pending[0].policy_hash != state.policy_hash:
            self._logger.error(f"{self._who}: {state.policy_path} now has hash {self.pending[0].policy_hash}, "
                               f"not the fleet's {state.policy_hash}; keeping the policy it drives")
            self.pending = None

    def due(self, step: int) -> Driver | None:
        """The staged policy if it drives from ``step`` (it drives from now on), else None."""
        if self.pending is None:
            return None
        policy, at_step = self.pending
        if not (at_step < 0 or step >= at_step):
            return None
        self.policy, self.policy_hash = policy, policy.policy_hash
        self.pending = None
        self._logger.info(f"{self._who}: policy {policy.policy_hash} drives from step {step}")
        return policy
