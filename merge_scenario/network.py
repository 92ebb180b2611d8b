"""Network and traffic files for the merge (or several along one highway), from a ScenarioConfig, cached.

The net file comes from SUMO's own netconvert (the eclipse-sumo wheel's binary, so the geometry
is exactly what SUMO 1.28 builds), with internal links on and turnarounds off as in Flow. Files
are cached under ``$AVFLEET_CACHE_DIR`` (default ``~/.cache/avfleet``) in a folder named by a hash
of every parameter they depend on plus the SUMO version, and are written to a temp folder and
renamed into place, so concurrent rollout workers never see half a file.

``NetworkInfo`` reads the generated net back (lane lengths, the lane chain of each route, link
priorities at every merge) so that positions along the road and the network length L come from what SUMO built,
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
from typing import NamedTuple

from .config import IDM_ACCEL, IDM_DECEL, IDM_TAU, MAX_RAMPS, MIN_GAP, VEHICLE_LENGTH, ScenarioConfig

# The first merge's ids are Flow's, so Flow users recognise the network. Merge k >= 2 repeats them
# with k appended: edges left2, center2, inflow_merge2, bottom2, node right2 at the end of center2.
# No separator, because SUMO names internal lanes ":<node>_<index>_<lane>": ":center_" then
# picks out the first merge's node and no other.
HIGHWAY_ENTRANCE = "inflow_highway"
HIGHWAY_ROUTE_ID = "highway"
JUNCTION_RADIUS = 10.0
# Vehicle types: one set of car-following parameters, two ids so AVs are known by their type.
HUMAN_TYPE = "human"
AV_TYPE = "rl"
# Flow ids, so that a vehicle id tells where it came from: "rl_highway.12", "human_ramp.3"
# (and "human_ramp2.3" from the second ramp).
HUMAN_HIGHWAY_FLOW_ID = "human_highway"
AV_FLOW_ID = "rl_highway"
FLOW_BEGIN = 1.0      # Flow's inflows start at t = 1 s
FLOW_END = 86400.0    # and run all day; the episode end stops the simulation
# SUMO lane-change mode for every vehicle (docs/scenario.md); single-lane network, kept for fidelity.
LANE_CHANGE_MODE = 512
# Where a ramp meter's induction loop lies on the merge's `post` edge (m from its start): midway
# along Flow's 100 m `center`, past the junction where the ramp's vehicles have joined.
METER_LOOP_POS = 50.0


def meter_loop_id(m: Merge) -> str:
    """The induction loop downstream of merge m, read by its ramp meter."""
    return f"alinea_{m.post}"


def meter_light_id(m: Merge) -> str:
    """The traffic light of merge m's ramp meter: netconvert names it after its node, the ramp's
    entrance node (between the ramp's entrance edge and the ramp)."""
    return m.ramp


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
# The ids of the merges


class Merge(NamedTuple):
    """The ids of one merge (Flow's for the first): highway edge `pre` from node `start` into the
    merge node, edge `post` out of it to node `end`; the ramp's entrance edge and the ramp edge
    into the merge node (each starting at a node of its own id); the ramp's route and flow."""

    pre: str
    start: str
    node: str
    post: str
    end: str
    ramp_entrance: str
    ramp: str
    route: str
    flow: str


def merges(ramps: int) -> tuple[Merge, ...]:
    """The merges of a highway with ``ramps`` on-ramps, upstream first; each begins where the last ends."""
    out: list[Merge] = []
    start = "left"
    for k in range(1, ramps + 1):
        s = "" if k == 1 else str(k)
        out.append(Merge(pre=f"left{s}", start=start, node=f"center{s}", post=f"center{s}", end=f"right{s}",
                         ramp_entrance=f"inflow_merge{s}", ramp=f"bottom{s}", route=f"ramp{s}",
                         flow=f"human_ramp{s}"))
        start = out[-1].end
    return tuple(out)


def highway_route(ms: tuple[Merge, ...]) -> tuple[str, ...]:
    """Entrance to exit: inflow_highway, left, center, left2, center2, ..."""
    return (HIGHWAY_ENTRANCE,) + tuple(e for m in ms for e in (m.pre, m.post))


def ramp_route(ms: tuple[Merge, ...], k: int) -> tuple[str, ...]:
    """Ramp k's (1-based) entrance to the exit: onto the highway at merge k, then down the highway."""
    m = ms[k - 1]
    return (m.ramp_entrance, m.ramp, m.post) + tuple(e for later in ms[k:] for e in (later.pre, later.post))


def routes(ms: tuple[Merge, ...]) -> list[tuple[str, tuple[str, ...]]]:
    """(route id, edges) of every entrance, the highway's first."""
    return [(HIGHWAY_ROUTE_ID, highway_route(ms))] + [(m.route, ramp_route(ms, k)) for k, m in enumerate(ms, 1)]


# ---------------------------------------------------------------------------------------------
# XML generation


def _fmt(x: float) -> str:
    # Short, stable text for floats: 1334.0000000000002 -> "1334", 358.5786437626905 -> "358.5786".
    return f"{x:.4f}".rstrip("0").rstrip(".")


def nodes_xml(cfg: ScenarioConfig) -> str:
    # Flow's MergeNetwork.specify_nodes, shifted one merge (pre + post) along for each next merge:
    # the ramps join at 45 degrees.
    a = math.pi / 4
    pre, post, merge, inflow = (cfg.pre_merge_length, cfg.post_merge_length, cfg.merge_length,
                                cfg.inflow_edge_length)
    nodes = [(HIGHWAY_ENTRANCE, -inflow, 0.0, None), ("left", 0.0, 0.0, None)]
    for k, m in enumerate(merges(cfg.ramps)):
        x = k * (pre + post) + pre
        nodes += [
            (m.node, x, 0.0, JUNCTION_RADIUS),
            (m.end, x + post, 0.0, None),
            (m.ramp_entrance, x - (merge + inflow) * math.cos(a), -(merge + inflow) * math.sin(a), None),
            (m.ramp, x - merge * math.cos(a), -merge * math.sin(a), None),
        ]
    lights = {meter_light_id(m) for m in merges(cfg.ramps)} if cfg.ramp_metering != "off" else set()
    lines = ["<nodes>"]
    for nid, x, y, r in nodes:
        radius = f' radius="{_fmt(r)}"' if r is not None else ""
        light = ' type="traffic_light"' if nid in lights else ""
        lines.append(f'    <node id="{nid}" x="{_fmt(x)}" y="{_fmt(y)}"{radius}{light}/>')
    lines.append("</nodes>")
    return "\n".join(lines) + "\n"


def edges_xml(cfg: ScenarioConfig) -> str:
    # Lengths are given explicitly (as Flow does), so lanes keep them whatever the geometry.
    edges = [(HIGHWAY_ENTRANCE, "highwayType", HIGHWAY_ENTRANCE, "left", cfg.inflow_edge_length)]
    for m in merges(cfg.ramps):
        edges += [
            (m.pre, "highwayType", m.start, m.node, cfg.pre_merge_length),
            (m.ramp_entrance, "mergeType", m.ramp_entrance, m.ramp, cfg.inflow_edge_length),
            (m.ramp, "mergeType", m.ramp, m.node, cfg.merge_length),
            (m.post, "highwayType", m.node, m.end, cfg.post_merge_length),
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
    # str() of the IDM constants, not _fmt: the file stays Flow's byte for byte (tau="1.0").
    common = (f'vClass="passenger" carFollowModel="IDM" accel="{IDM_ACCEL}" decel="{IDM_DECEL}" tau="{IDM_TAU}" '
              f'minGap="{_fmt(MIN_GAP)}" maxSpeed="30" speedFactor="normc(1,0.1,0.2,2)" '
              f'length="{_fmt(VEHICLE_LENGTH)}"')
    return ("<additional>\n"
            "    <!-- One driver model for humans and AVs (docs/scenario.md); AVs are told apart by type id.\n"
            "         The benchmark also sets speed mode "
            f"{cfg.speed_mode} and lane-change mode {LANE_CHANGE_MODE} on every vehicle at\n"
            "         departure through libsumo, which a config file cannot express: see README.md. -->\n"
            f'    <vType id="{HUMAN_TYPE}" {common} color="1,1,1"/>\n'
            f'    <vType id="{AV_TYPE}" {common} color="1,0,0"/>\n'
            f"{meter_loops_xml(cfg)}"
            "</additional>\n")


def meter_loops_xml(cfg: ScenarioConfig) -> str:
    """The ramp meters' induction loops (none without metering). The controller sums their vehicle
    data every SUMO step over its own period, so their own aggregation goes nowhere (file NUL)."""
    if cfg.ramp_metering == "off":
        return ""
    return "".join(f'    <inductionLoop id="{meter_loop_id(m)}" lane="{m.post}_0" pos="{_fmt(METER_LOOP_POS)}" '
                   f'period="3600" file="NUL"/>\n' for m in merges(cfg.ramps))


def routes_xml(cfg: ScenarioConfig, info: NetworkInfo) -> str:
    ms = merges(cfg.ramps)
    entrance_routes = routes(ms)
    lines = ["<routes>"] + [f'    <route id="{rid}" edges="{" ".join(edges)}"/>' for rid, edges in entrance_routes]
    # Routes for the initial vehicles, named by their first edge (as Flow's specify_routes).
    starts = initial_positions(cfg, info)
    from_entrance = {edges[0]: rid for rid, edges in entrance_routes}
    for edge in sorted({e for e, _ in starts} - set(from_entrance)):
        rest = next(edges for _, edges in entrance_routes if edge in edges)  # the highway's first
        lines.append(f'    <route id="from_{edge}" edges="{" ".join(rest[rest.index(edge):])}"/>')
    for i, (edge, pos) in enumerate(starts):
        route = from_entrance.get(edge, f"from_{edge}")
        lines.append(f'    <vehicle id="init_{i}" type="{HUMAN_TYPE}" route="{route}" depart="0" '
                     f'departLane="0" departPos="{_fmt(pos)}" departSpeed="0"/>')
    flows = [(HUMAN_HIGHWAY_FLOW_ID, HUMAN_TYPE, HIGHWAY_ROUTE_ID, cfg.human_highway_inflow, cfg.depart_speed_highway),
             (AV_FLOW_ID, AV_TYPE, HIGHWAY_ROUTE_ID, cfg.av_inflow, cfg.depart_speed_highway)]
    flows += [(m.flow, HUMAN_TYPE, m.route, cfg.ramp_inflow, cfg.depart_speed_ramp) for m in ms]
    for fid, vtype, route, vph, speed in flows:
        if vph <= 0:
            continue  # SUMO rejects a flow of 0 veh/h
        # SUMO's period="exp(r)": exponential gaps of mean 1/r s, from the simulation's seed
        rate = (f'vehsPerHour="{_fmt(vph)}"' if cfg.inflow_process == "periodic"
                else f'period="exp({vph / 3600.0:.9g})"')
        lines.append(f'    <flow id="{fid}" type="{vtype}" route="{route}" '
                     f'begin="{_fmt(FLOW_BEGIN)}" end="{_fmt(FLOW_END)}" {rate} '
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
    """What SUMO built: lane lengths and the lane chains of the routes, at every merge."""

    lane_length: dict[str, float]
    lane_speed: dict[str, float]
    # Distance from the START of each lane to the network exit (end of the last `center`) along the route.
    exit_distance: dict[str, float]
    highway_lanes: tuple[str, ...]   # inflow_highway_0 ... center_0, internal lanes included
    ramp_chains: tuple[tuple[str, ...], ...]  # per ramp, upstream first: inflow_merge_0 ... the exit lane
    link_state: dict[str, str]       # edge into a merge node ("left", "bottom", "left2", ...) -> its link's state
    total_length: float              # all lanes, internal ones included
    merges: tuple[Merge, ...]

    @property
    def ramps(self) -> int:
        return len(self.merges)

    @property
    def ramp_lanes(self) -> tuple[str, ...]:
        """The first (Flow's) ramp's chain: inflow_merge_0 ... the exit lane."""
        return self.ramp_chains[0]

    @property
    def feature_length(self) -> float:
        """L of the observations: the length of Flow's network, i.e. the highway's entrance and the
        first merge, internal lanes included. For one merge that is the whole network; on a longer
        highway it is the same 947.68 m (with Flow's lengths), so a gap reads the same to a policy
        on one merge or on many. (Summed in the order of total_length, so for one merge the two
        are the same float.)"""
        first = self.merges[0]
        edges = {HIGHWAY_ENTRANCE, first.pre, first.post, first.ramp_entrance, first.ramp}
        nodes = {first.start, first.node, first.ramp}  # the internal lanes of Flow's junctions

        def in_flows_network(lane: str) -> bool:  # ":<node>_<link>_<lane>" or "<edge>_<lane>"
            return lane[1:].rsplit("_", 2)[0] in nodes if lane.startswith(":") else lane.rsplit("_", 1)[0] in edges

        return sum(v for lane, v in self.lane_length.items() if in_flows_network(lane))

    def priority(self, k: int = 1) -> str:
        """Which approach has the right of way at merge k ('ramp' or 'highway')."""
        m = self.merges[k - 1]
        ramp, highway = self.link_state[m.ramp], self.link_state[m.pre]
        if ramp == "M" and highway != "M":
            return "ramp"
        if highway == "M" and ramp != "M":
            return "highway"
        return f"neither (ramp {ramp}, highway {highway})"

    @property
    def merge_priority(self) -> str:
        """The right of way at the merges ('ramp' or 'highway'), or each merge's if they differ."""
        each = [self.priority(k) for k in range(1, self.ramps + 1)]
        if len(set(each)) == 1:
            return each[0]
        return "differs by merge: " + ", ".join(f"{m.node} {p}" for m, p in zip(self.merges, each))

    @property
    def highway_route_length(self) -> float:
        return self.exit_distance[self.highway_lanes[0]]

    @property
    def ramp_route_length(self) -> float:
        return self.exit_distance[self.ramp_lanes[0]]

    def internal_lane(self, route: str, k: int = 1) -> str:
        """The internal lane a route ('highway' or 'ramp') takes through merge k's node (of ramp k
        for 'ramp')."""
        lanes = self.highway_lanes if route == "highway" else self.ramp_chains[k - 1]
        return next(lane for lane in lanes if lane.startswith(f":{self.merges[k - 1].node}_"))

    def merge_position(self, k: int = 1) -> float:
        """Metres along the highway route from its start to where it enters merge k's node."""
        m = self.merges[k - 1]
        return (self.highway_route_length - self.exit_distance[f"{m.post}_0"]
                - self.lane_length[self.internal_lane("highway", k)])

    @classmethod
    def from_net(cls, net_file: str | os.PathLike) -> NetworkInfo:
        root = ET.parse(net_file).getroot()
        length, speed = {}, {}
        for edge in root.iter("edge"):
            for lane in edge.iter("lane"):
                length[lane.get("id")] = float(lane.get("length"))
                speed[lane.get("id")] = float(lane.get("speed"))
        # The ramps are those whose entrance lane SUMO built.
        ms = tuple(m for m in merges(MAX_RAMPS) if f"{m.ramp_entrance}_0" in length)
        post_edges = {m.post for m in ms}
        succ: dict[str, str] = {}
        link_state: dict[str, str] = {}
        for c in root.iter("connection"):
            src = f"{c.get('from')}_{c.get('fromLane')}"
            succ[src] = c.get("via") or f"{c.get('to')}_{c.get('toLane')}"
            if c.get("to") in post_edges and not c.get("from").startswith(":"):
                link_state[c.get("from")] = c.get("state")

        def chain(first: str) -> tuple[str, ...]:
            lanes = [first]
            while lanes[-1] in succ:
                lanes.append(succ[lanes[-1]])
                if len(lanes) > len(length):  # single lanes: a chain visits each lane once at most
                    raise NetworkBuildError(f"lane chain from {first} does not end")
            return tuple(lanes)

        highway = chain(f"{HIGHWAY_ENTRANCE}_0")
        ramps = tuple(chain(f"{m.ramp_entrance}_0") for m in ms)
        exit_distance: dict[str, float] = {}
        for lanes in (highway, *ramps):
            acc = 0.0
            for lane in reversed(lanes):
                acc += length[lane]
                exit_distance[lane] = acc
        return cls(lane_length=length, lane_speed=speed, exit_distance=exit_distance,
                   highway_lanes=highway, ramp_chains=ramps, link_state=link_state,
                   total_length=sum(length.values()), merges=ms)


def initial_positions(cfg: ScenarioConfig, info: NetworkInfo) -> list[tuple[str, float]]:
    """Flow's even start positions (base_network.gen_even_start_pos) for the initial humans.

    Flow spreads n vehicles at increments of L/n from x = 0 along its edge order (highway, then
    ramp), moving a vehicle that lands on an internal lane to the start of the next edge. With
    several ramps the order is the highway, then each ramp in turn; L is the whole network."""
    n = cfg.initial_vehicles
    if n == 0:
        return []
    # Highway lanes, then each ramp up to (not into) its merge node, as Flow's total_edgestarts.
    order = list(info.highway_lanes)
    for m, lanes in zip(info.merges, info.ramp_chains):
        order += [lane for lane in lanes if lane not in info.highway_lanes and not lane.startswith(f":{m.node}_")]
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
    """Cached files for cfg (without the per-run end/seed, which the simulation passes itself). A
    config with sampled fields gets the files of its own seed's draw (``cfg.for_episode(cfg.seed)``):
    the network and the additional file are every draw's; MergeSimulation writes each episode's
    routes itself."""
    if cfg.sampled_fields:
        cfg = cfg.for_episode(cfg.seed)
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
