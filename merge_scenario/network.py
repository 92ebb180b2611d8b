"""Network and traffic files for the merge, generated from a ScenarioConfig and cached.

The net file comes from SUMO's own netconvert (the eclipse-sumo wheel's binary, so the geometry
is exactly what SUMO 1.28 builds), with internal links on and turnarounds off as in Flow. Files
are cached under ``$AVFLEET_CACHE_DIR`` (default ``~/.cache/avfleet``) in a folder named by a hash
of every parameter they depend on plus the SUMO version, and are written to a temp folder and
renamed into place, so concurrent rollout workers never see half a file.

``NetworkInfo`` reads the generated net back (lane lengths, the lane chain of each route, link
priorities) so that positions along the road and the network length L come from what SUMO built,
not from what we asked for.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from .config import MIN_GAP, VEHICLE_LENGTH, ScenarioConfig

# Edge ids are Flow's, so Flow users recognise the network.
HIGHWAY_ROUTE = ("inflow_highway", "left", "center")
RAMP_ROUTE = ("inflow_merge", "bottom", "center")
EXIT_EDGE = "center"
MERGE_NODE = "center"
JUNCTION_RADIUS = 10.0
# Vehicle types: one set of car-following parameters, two ids so AVs are known by their type.
HUMAN_TYPE = "human"
AV_TYPE = "rl"
# Flow ids, so that a vehicle id tells where it came from: "rl_highway.12", "human_ramp.3".
FLOW_IDS = {"human_highway": HUMAN_TYPE, "rl_highway": AV_TYPE, "human_ramp": HUMAN_TYPE}
AV_FLOW_ID = "rl_highway"
FLOW_BEGIN = 1.0      # Flow's inflows start at t = 1 s
FLOW_END = 86400.0    # and run all day; the episode end stops the simulation
# SUMO lane-change mode for every vehicle (docs/scenario.md); single-lane network, kept for fidelity.
LANE_CHANGE_MODE = 512


class NetworkBuildError(RuntimeError):
    """netconvert failed; the message carries its stderr."""


def sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str = "sumo") -> Path:
    """A SUMO tool from the eclipse-sumo wheel (netconvert, sumo, ...)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise FileNotFoundError(f"{name} not found at {path}; is eclipse-sumo installed?")
    return path


def sumo_env() -> dict[str, str]:
    """Environment for SUMO child processes: SUMO_HOME set, so XML validation works."""
    env = dict(os.environ)
    env.setdefault("SUMO_HOME", str(sumo_home()))
    return env


def sumo_version() -> str:
    return importlib.metadata.version("eclipse-sumo")


def cache_root() -> Path:
    root = os.environ.get("AVFLEET_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "avfleet"


# ---------------------------------------------------------------------------------------------
# XML generation


def _fmt(x: float) -> str:
    # Short, stable text for floats: 1334.0000000000002 -> "1334", 358.5786437626905 -> "358.5786".
    return f"{x:.4f}".rstrip("0").rstrip(".")


def nodes_xml(cfg: ScenarioConfig) -> str:
    # Flow's MergeNetwork.specify_nodes: the ramp joins at 45 degrees.
    a = math.pi / 4
    pre, post, merge, inflow = (cfg.pre_merge_length, cfg.post_merge_length, cfg.merge_length,
                                cfg.inflow_edge_length)
    nodes = [
        ("inflow_highway", -inflow, 0.0, None),
        ("left", 0.0, 0.0, None),
        ("center", pre, 0.0, JUNCTION_RADIUS),
        ("right", pre + post, 0.0, None),
        ("inflow_merge", pre - (merge + inflow) * math.cos(a), -(merge + inflow) * math.sin(a), None),
        ("bottom", pre - merge * math.cos(a), -merge * math.sin(a), None),
    ]
    lines = ["<nodes>"]
    for nid, x, y, r in nodes:
        radius = f' radius="{_fmt(r)}"' if r is not None else ""
        lines.append(f'    <node id="{nid}" x="{_fmt(x)}" y="{_fmt(y)}"{radius}/>')
    lines.append("</nodes>")
    return "\n".join(lines) + "\n"


def edges_xml(cfg: ScenarioConfig) -> str:
    # Lengths are given explicitly (as Flow does), so lanes keep them whatever the geometry.
    edges = [
        ("inflow_highway", "highwayType", "inflow_highway", "left", cfg.inflow_edge_length),
        ("left", "highwayType", "left", "center", cfg.pre_merge_length),
        ("inflow_merge", "mergeType", "inflow_merge", "bottom", cfg.inflow_edge_length),
        ("bottom", "mergeType", "bottom", "center", cfg.merge_length),
        ("center", "highwayType", "center", "right", cfg.post_merge_length),
    ]
    lines = ["<edges>"]
    for eid, typ, frm, to, length in edges:
        lines.append(f'    <edge id="{eid}" type="{typ}" from="{frm}" to="{to}" length="{_fmt(length)}"/>')
    lines.append("</edges>")
    return "\n".join(lines) + "\n"


def types_xml(cfg: ScenarioConfig) -> str:
    v = _fmt(cfg.speed_limit)
    return ("<types>\n"
            f'    <type id="highwayType" numLanes="1" speed="{v}"/>\n'
            f'    <type id="mergeType" numLanes="1" speed="{v}"/>\n'
            "</types>\n")


def vtypes_xml(cfg: ScenarioConfig) -> str:
    """The additional file: the two vehicle types (identical driving, different ids/colours)."""
    common = (f'vClass="passenger" carFollowModel="IDM" accel="2.6" decel="4.5" tau="1.0" '
              f'minGap="{_fmt(MIN_GAP)}" maxSpeed="30" speedFactor="normc(1,0.1,0.2,2)" '
              f'length="{_fmt(VEHICLE_LENGTH)}"')
    return ("<additional>\n"
            "    <!-- One driver model for humans and AVs (docs/scenario.md); AVs are told apart by type id.\n"
            "         The benchmark also sets speed mode "
            f"{cfg.speed_mode} and lane-change mode {LANE_CHANGE_MODE} on every vehicle at\n"
            "         departure through libsumo, which a config file cannot express: see README.md. -->\n"
            f'    <vType id="{HUMAN_TYPE}" {common} color="1,1,1"/>\n'
            f'    <vType id="{AV_TYPE}" {common} color="1,0,0"/>\n'
            "</additional>\n")


def routes_xml(cfg: ScenarioConfig, info: NetworkInfo) -> str:
    lines = ["<routes>",
             f'    <route id="highway" edges="{" ".join(HIGHWAY_ROUTE)}"/>',
             f'    <route id="ramp" edges="{" ".join(RAMP_ROUTE)}"/>']
    # Routes for the initial vehicles, named by their first edge (as Flow's specify_routes).
    starts = initial_positions(cfg, info)
    for edge in sorted({e for e, _ in starts} - {"inflow_highway", "inflow_merge"}):
        rest = HIGHWAY_ROUTE if edge in HIGHWAY_ROUTE else RAMP_ROUTE
        lines.append(f'    <route id="from_{edge}" edges="{" ".join(rest[rest.index(edge):])}"/>')
    for i, (edge, pos) in enumerate(starts):
        route = {"inflow_highway": "highway", "inflow_merge": "ramp"}.get(edge, f"from_{edge}")
        lines.append(f'    <vehicle id="init_{i}" type="{HUMAN_TYPE}" route="{route}" depart="0" '
                     f'departLane="0" departPos="{_fmt(pos)}" departSpeed="0"/>')
    flows = [("human_highway", "highway", cfg.human_highway_inflow, cfg.depart_speed_highway),
             ("rl_highway", "highway", cfg.av_inflow, cfg.depart_speed_highway),
             ("human_ramp", "ramp", cfg.ramp_inflow, cfg.depart_speed_ramp)]
    for fid, route, vph, speed in flows:
        if vph <= 0:
            continue  # SUMO rejects a flow of 0 veh/h
        lines.append(f'    <flow id="{fid}" type="{FLOW_IDS[fid]}" route="{route}" '
                     f'begin="{_fmt(FLOW_BEGIN)}" end="{_fmt(FLOW_END)}" vehsPerHour="{_fmt(vph)}" '
                     f'departLane="free" departSpeed="{_fmt(speed)}"/>')
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def sumocfg_xml(name: str, cfg: ScenarioConfig, *, run_settings: bool) -> str:
    """The SUMO config. With ``run_settings`` the episode end and the seed are written in (the
    exported copy); the cached copy omits them because MergeSimulation passes them per episode."""
    end = f'        <end value="{_fmt(cfg.episode_seconds)}"/>\n' if run_settings else ""
    seed = (f'    <random_number>\n        <seed value="{cfg.seed}"/>\n    </random_number>\n'
            if run_settings else "")
    return ("<configuration>\n"
            "    <input>\n"
            f'        <net-file value="{name}.net.xml"/>\n'
            f'        <route-files value="{name}.rou.xml"/>\n'
            f'        <additional-files value="{name}.add.xml"/>\n'
            "    </input>\n"
            "    <time>\n"
            '        <begin value="0"/>\n'
            f"{end}"
            f'        <step-length value="{_fmt(cfg.sim_step)}"/>\n'
            "    </time>\n"
            "    <processing>\n"
            "        <!-- no teleporting; collisions checked, junctions included. -->\n"
            '        <time-to-teleport value="-1"/>\n'
            '        <collision.check-junctions value="true"/>\n'
            '        <collision.action value="warn"/>\n'
            "    </processing>\n"
            f"{seed}"
            "    <report>\n"
            '        <no-step-log value="true"/>\n'
            "    </report>\n"
            "</configuration>\n")


def run_netconvert(cfg: ScenarioConfig, out_dir: Path, name: str) -> Path:
    """Write node/edge/type files into out_dir and build ``<name>.net.xml`` from them."""
    (out_dir / f"{name}.nod.xml").write_text(nodes_xml(cfg))
    (out_dir / f"{name}.edg.xml").write_text(edges_xml(cfg))
    (out_dir / f"{name}.typ.xml").write_text(types_xml(cfg))
    net = out_dir / f"{name}.net.xml"
    cmd = [str(sumo_binary("netconvert")),
           "--node-files", f"{name}.nod.xml", "--edge-files", f"{name}.edg.xml",
           "--type-files", f"{name}.typ.xml", "--output-file", net.name,
           "--no-internal-links", "false", "--no-turnarounds", "true",
           "--no-warnings", "true"]
    proc = subprocess.run(cmd, cwd=out_dir, env=sumo_env(), capture_output=True, text=True)
    if proc.returncode != 0 or not net.exists():
        raise NetworkBuildError(f"netconvert failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    return net


# ---------------------------------------------------------------------------------------------
# Reading the generated network back


@dataclass(frozen=True)
class NetworkInfo:
    """What SUMO built: lane lengths and the lane chains of the two routes."""

    lane_length: dict[str, float]
    lane_speed: dict[str, float]
    # Distance from the START of each lane to the network exit (end of `center`) along the route.
    exit_distance: dict[str, float]
    highway_lanes: tuple[str, ...]   # inflow_highway_0 ... center_0, internal lanes included
    ramp_lanes: tuple[str, ...]      # inflow_merge_0 ... center_0
    link_state: dict[str, str]       # "left"/"bottom" -> state of its link into `center`
    total_length: float              # L: all lanes, internal ones included

    @property
    def merge_priority(self) -> str:
        """Which approach has the right of way at the merge node ('ramp' or 'highway')."""
        ramp, highway = self.link_state["bottom"], self.link_state["left"]
        if ramp == "M" and highway != "M":
            return "ramp"
        if highway == "M" and ramp != "M":
            return "highway"
        return f"neither (ramp {ramp}, highway {highway})"

    @property
    def highway_route_length(self) -> float:
        return self.exit_distance[self.highway_lanes[0]]

    @property
    def ramp_route_length(self) -> float:
        return self.exit_distance[self.ramp_lanes[0]]

    def internal_lane(self, route: str) -> str:
        """The internal lane a route takes through the merge node."""
        lanes = self.highway_lanes if route == "highway" else self.ramp_lanes
        return next(lane for lane in lanes if lane.startswith(f":{MERGE_NODE}_"))

    @classmethod
    def from_net(cls, net_file: str | os.PathLike) -> NetworkInfo:
        root = ET.parse(net_file).getroot()
        length, speed = {}, {}
        for edge in root.iter("edge"):
            for lane in edge.iter("lane"):
                length[lane.get("id")] = float(lane.get("length"))
                speed[lane.get("id")] = float(lane.get("speed"))
        succ: dict[str, str] = {}
        link_state: dict[str, str] = {}
        for c in root.iter("connection"):
            src = f"{c.get('from')}_{c.get('fromLane')}"
            succ[src] = c.get("via") or f"{c.get('to')}_{c.get('toLane')}"
            if c.get("to") == EXIT_EDGE and not c.get("from").startswith(":"):
                link_state[c.get("from")] = c.get("state")

        def chain(first: str) -> tuple[str, ...]:
            lanes = [first]
            while lanes[-1] in succ:
                lanes.append(succ[lanes[-1]])
                if len(lanes) > 100:
                    raise NetworkBuildError(f"lane chain from {first} does not end")
            return tuple(lanes)

        highway = chain(f"{HIGHWAY_ROUTE[0]}_0")
        ramp = chain(f"{RAMP_ROUTE[0]}_0")
        exit_distance: dict[str, float] = {}
        for lanes in (highway, ramp):
            acc = 0.0
            for lane in reversed(lanes):
                acc += length[lane]
                exit_distance[lane] = acc
        return cls(lane_length=length, lane_speed=speed, exit_distance=exit_distance,
                   highway_lanes=highway, ramp_lanes=ramp, link_state=link_state,
                   total_length=sum(length.values()))


def initial_positions(cfg: ScenarioConfig, info: NetworkInfo) -> list[tuple[str, float]]:
    """Flow's even start positions (base_network.gen_even_start_pos) for the initial humans.

    Flow spreads n vehicles at increments of L/n from x = 0 along its edge order (highway, then
    ramp), moving a vehicle that lands on an internal lane to the start of the next edge."""
    n = cfg.initial_vehicles
    if n == 0:
        return []
    # Highway lanes, then the ramp up to (not into) the merge node, as Flow's total_edgestarts.
    order = list(info.highway_lanes) + [lane for lane in info.ramp_lanes
                                        if lane not in info.highway_lanes and not lane.startswith(f":{MERGE_NODE}_")]
    starts, acc = [], 0.0
    for lane in order:
        starts.append((lane, acc))
        acc += info.lane_length[lane]
    chain_length = acc
    increment = max(info.total_length / n, VEHICLE_LENGTH)
    out: list[tuple[str, float]] = []
    x = 0.0
    for _ in range(n):
        x %= chain_length
        k = max(i for i, (_, s) in enumerate(starts) if s <= x)
        lane, start = starts[k]
        while lane.startswith(":"):
            k = (k + 1) % len(starts)
            lane, start = starts[k]
            x = start
        edge = lane.rsplit("_", 1)[0]
        out.append((edge, round(x - start, 4)))
        x += increment
    return out


# ---------------------------------------------------------------------------------------------
# The cache


@dataclass(frozen=True)
class ScenarioFiles:
    directory: Path
    name: str

    def path(self, suffix: str) -> Path:
        return self.directory / f"{self.name}.{suffix}"

    @property
    def net(self) -> Path:
        return self.path("net.xml")

    @property
    def routes(self) -> Path:
        return self.path("rou.xml")

    @property
    def additional(self) -> Path:
        return self.path("add.xml")

    @property
    def sumocfg(self) -> Path:
        return self.path("sumocfg")


def _digest(obj: object) -> str:
    text = json.dumps(obj, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def network_key(cfg: ScenarioConfig) -> str:
    return _digest({"sumo": sumo_version(), "net": cfg.network_params(), "format": 1})


def files_key(cfg: ScenarioConfig) -> str:
    return _digest({"sumo": sumo_version(), "net": cfg.network_params(),
                    "traffic": cfg.traffic_params(), "format": 1})


def write_files(cfg: ScenarioConfig, out_dir: Path, name: str, *, run_settings: bool,
                net_source: Path | None = None) -> ScenarioFiles:
    """Write the full file set for cfg into out_dir (net copied from net_source if given)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = ScenarioFiles(out_dir, name)
    if net_source is not None:
        for suffix in ("net.xml", "nod.xml", "edg.xml", "typ.xml"):
            src = net_source.with_name(net_source.name.replace("net.xml", suffix))
            shutil.copyfile(src, files.path(suffix))
    else:
        run_netconvert(cfg, out_dir, name)
    info = NetworkInfo.from_net(files.net)
    files.routes.write_text(routes_xml(cfg, info))
    files.additional.write_text(vtypes_xml(cfg))
    files.sumocfg.write_text(sumocfg_xml(name, cfg, run_settings=run_settings))
    return files


def _publish(tmp: Path, final: Path) -> None:
    try:
        os.rename(tmp, final)
    except OSError:
        # Another process published the same key first; its files are identical.
        shutil.rmtree(tmp, ignore_errors=True)


def cached_net(cfg: ScenarioConfig, cache_dir: Path | None = None) -> Path:
    """The net file for cfg's network parameters, built once per parameter hash."""
    root = Path(cache_dir) if cache_dir else cache_root()
    final = root / "nets" / network_key(cfg)
    net = final / "merge.net.xml"
    if not net.exists():
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=".tmp-"))
        try:
            run_netconvert(cfg, tmp, "merge")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _publish(tmp, final)
    return net


def scenario_files(cfg: ScenarioConfig, cache_dir: Path | None = None) -> ScenarioFiles:
    """Cached files for cfg (without the per-run end/seed, which the simulation passes itself)."""
    root = Path(cache_dir) if cache_dir else cache_root()
    final = root / "scenarios" / files_key(cfg)
    files = ScenarioFiles(final, "merge")
    if not files.sumocfg.exists():
        net = cached_net(cfg, root)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=".tmp-"))
        try:
            write_files(cfg, tmp, "merge", run_settings=False, net_source=net)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _publish(tmp, final)
    return files


@lru_cache(maxsize=32)
def network_info(net_file: str) -> NetworkInfo:
    return NetworkInfo.from_net(net_file)
