"""What drives a fleet's vehicles: a checkpoint's policy or a rule-based controller spec, validated
before anything starts (a refusal is a one-line CommandError), and loaded by each controller node."""

from __future__ import annotations

import argparse

from fleet_launch import fleet_options


def add_controller(p: argparse._ActionsContainer) -> None:
    """--controller, wherever a policy can drive (run, agent, eval, swap, sweep-loss, compare's entries)."""
    p.add_argument("--controller", metavar="SPEC",
                   help="drive with a rule-based controller instead of a policy: follower-stopper[:v_des=12,...], "
                        "pi-saturation[:...], bounded-idm[:...] or a .toml/.json spec file, e.g. "
                        "checkpoints/classical/merge2_follower_stopper.toml (docs/controllers.md)")


def load_for_node(path: str):
    """The validated policy at ``path`` for this scenario's observation and action (CheckpointError)."""
    from fleet_control.policy_loading import load_for_controller
    from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES

    return load_for_controller(path, FEATURE_NAMES, ACCEL_BOUNDS)


def load_policy(path: str):
    """Load and validate a checkpoint; a refusal becomes a one-line CommandError."""
    from fleet_launch.commandline import CommandError
    from fleet_policy import CheckpointError

    try:
        return load_for_node(path)
    except (CheckpointError, OSError) as e:
        raise CommandError(f"cannot use policy {path}: {e}") from None


def driver_source(args: argparse.Namespace) -> str:
    """What drives: ``--controller`` when given, else ``--policy`` (not both)."""
    from fleet_launch.commandline import CommandError

    if args.controller is None:
        return args.policy
    if args.policy != str(fleet_options.DEFAULT_POLICY):
        raise CommandError("give --policy or --controller, not both")
    if not args.controller.strip():
        raise CommandError("--controller: empty; e.g. follower-stopper:v_des=12 or pi-saturation")
    return args.controller


def parse_controller(text: str):
    """A validated ControllerSpec; a refusal becomes a one-line CommandError."""
    from fleet_control.classical import ControllerSpecError, parse_spec
    from fleet_launch.commandline import CommandError

    try:
        return parse_spec(text)
    except ControllerSpecError as e:
        raise CommandError(f"cannot use controller {text}: {e}") from None


def check_driver(args: argparse.Namespace):
    """Refuse a bad --policy or --controller before anything starts; returns the Policy or the
    ControllerSpec (both have ``policy_hash``)."""
    text = driver_source(args)
    return parse_controller(text) if args.controller is not None else load_policy(text)


def refuse_unheard(args: argparse.Namespace, driver) -> None:
    """A policy that hears the roadside unit drives only a fleet that runs with the unit (``--roadside``),
    and one whose unit sees as far as the unit it trained with: a part that runs the unit (it takes
    --roadside-range) gets that range when none is given. Otherwise a one-line CommandError before
    anything starts."""
    from fleet_control.roadside_view import NOT_HEARD, hears_roadside, trained_range
    from fleet_launch.commandline import CommandError

    if not hears_roadside(driver):
        return
    if not args.roadside:
        raise CommandError(f"cannot use {driver_source(args)}: {NOT_HEARD}")
    if not hasattr(args, "roadside_range"):
        return  # a controller: the views say their range
    trained = trained_range(driver)
    if args.roadside_range is None:
        args.roadside_range = trained
    elif args.roadside_range != trained:
        raise CommandError(f"--roadside-range {args.roadside_range:g}: {driver_source(args)} trained with a roadside "
                           f"unit of {trained:g} m and would decide on views it never saw; give --roadside-range "
                           f"{trained:g} or leave it out")


class DriverLoader:
    """What a controller node loads, at start-up and for every swap: a checkpoint, or a rule-based
    controller spec on the scenario's road (computed on first use). Raises CheckpointError,
    ControllerSpecError or OSError with the reason."""

    def __init__(self, cfg):
        self.cfg = cfg
        self._road = None

    def __call__(self, text: str):
        from fleet_control.classical import RuleController, is_spec, parse_spec, road_for

        if not is_spec(text):
            return load_for_node(text)
        spec = parse_spec(text)
        if self._road is None:
            self._road = road_for(self.cfg)
        return RuleController(spec, self._road)

    def load(self, text: str):
        """The same, with a refusal as a one-line CommandError."""
        from fleet_control.classical import ControllerSpecError
        from fleet_launch.commandline import CommandError
        from fleet_policy import CheckpointError

        try:
            return self(text)
        except (CheckpointError, ControllerSpecError, OSError) as e:
            raise CommandError(f"cannot use {text}: {e}") from None
