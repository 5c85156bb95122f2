"""Scenarios: the mission geometry, the swarm's start and every parameter of one run, from TOML.

A scenario file is read on top of `configs/defaults.toml` (Table 1, the gains and the vehicle
limits): the defaults' `[params]` and `[vehicle]` first, then the scenario's own tables. Every
key is checked by `agent.guidance.params.build_dataclass`, and the geometry is checked as a
whole (counts, radii, target and start clear of the obstacles), so a bad file is refused at load
with a `ConfigError` naming the file and the key.

An `[agent]` table (`args`) carries extra swarm-agent arguments for the agents of a live run.

Metres, mission frame (ENU: x east, y north); headings in degrees counter-clockwise from east in
the file, radians in code.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from agent.faults import Fault, build_faults, check_fault_ids
from agent.guidance.geometry import wrap_angle
from agent.guidance.params import MAX_ACTUATION_DELAY_S, ConfigError, GuidanceParams, coerce_value
from agent.guidance.route import check_flyable
from agent.scenario_live import AgentOptions, GeoOptions
from agent.scenario_toml import build_table, check_key, read_toml, refuse_unknown, sub_table
from agent.vehicle import HEADING, SPEED, STATE_WIDTH, VehicleLimits, X, Y

FloatArray = NDArray[np.float64]
Point = tuple[float, float]

# Coverage = n discs of diameter min_separation_m over the disc they must fit in. Random
# sequential placement jams near 0.55; refusing start discs above 0.4 at load keeps the sampler
# fast and every seed successful (300 seeds each for n = 2..50 at 0.4).
_MAX_START_COVERAGE = 0.4
# The sampler's bounds: candidate draws per vehicle in one attempt, attempts before giving up.
_DRAWS_PER_VEHICLE = 50
_RESTARTS = 100

_REPO_ROOT = Path(__file__).resolve().parents[1]


def config_dir() -> Path:
    """The repository's `configs/` directory (the package is installed editable)."""
    return _REPO_ROOT / "configs"


def default_config_path() -> Path:
    """The shipped defaults file, `configs/defaults.toml`."""
    return config_dir() / "defaults.toml"


def scenario_dir() -> Path:
    """The shipped scenarios, `configs/scenarios/`."""
    return config_dir() / "scenarios"


def shipped_scenarios() -> list[Path]:
    """Every shipped scenario file, sorted by name."""
    return sorted(scenario_dir().glob("*.toml"))


def trap_dir() -> Path:
    """Layouts where the straight way is blocked (walls, traps, narrow and closed openings),
    `configs/traps/`: the obstacle safety layer's and the route's proving ground."""
    return config_dir() / "traps"


def trap_scenarios() -> list[Path]:
    return sorted(trap_dir().glob("*.toml"))


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle (a `[[obstacles]]` table)."""

    center: Point
    """Centre (x, y) in the mission frame, metres."""
    radius: float
    """Radius, metres."""
    appears_at_s: float | None = None
    """Mission time from which the swarm knows of it (reported in flight, e.g. a new no-fly
    zone); None: known from the start, with the mission."""

    def __post_init__(self) -> None:
        check_key(self.radius > 0.0, "radius", f"must be positive, got {self.radius!r}")
        if self.appears_at_s is not None:
            check_key(self.appears_at_s >= 0.0, "appears_at_s", "must not be negative")


@dataclass(frozen=True)
class SwarmSpec:
    """The swarm and its initial condition (the `[swarm]` table).

    Either `start` with `start_radius_m` (positions drawn at random from the run's seed, so the
    swarm starts out of formation, as in the paper) or explicit `positions`.
    """

    n: int
    """Number of aircraft."""
    start: Point | None = None
    """Centre of the disc the random start positions are drawn in."""
    start_radius_m: float | None = None
    """Radius of that disc."""
    positions: tuple[Point, ...] | None = None
    """Explicit start positions, one per aircraft (instead of `start`)."""
    min_separation_m: float = 20.0
    """Smallest distance between any two start positions, random or explicit."""
    heading_deg: float | None = None
    """Initial heading of every aircraft, degrees CCW from east; None: each points at the target."""
    speed_mps: float | None = None
    """Initial speed of every aircraft; None: the cruise speed of `[params]`."""

    def __post_init__(self) -> None:
        check_key(self.n >= 1, "n", f"must be at least 1, got {self.n}")
        check_key(self.min_separation_m > 0.0, "min_separation_m", "must be positive")
        if self.positions is None:
            check_key(self.start is not None, "start", "is required unless 'positions' is given")
            check_key(
                self.start_radius_m is not None,
                "start_radius_m",
                "is required with 'start'",
            )
            assert self.start_radius_m is not None  # for mypy: checked just above
            check_key(self.start_radius_m > 0.0, "start_radius_m", "must be positive")
        else:
            check_key(
                self.start is None and self.start_radius_m is None,
                "positions",
                "excludes 'start' and 'start_radius_m'",
            )
            check_key(
                len(self.positions) == self.n,
                "positions",
                f"has {len(self.positions)} entries but n = {self.n}",
            )
        if self.speed_mps is not None:
            check_key(self.speed_mps >= 0.0, "speed_mps", "must not be negative")


VehicleModel = Literal["ideal", "sitl"]


PeerClock = Literal["shared", "own"]


@dataclass(frozen=True)
class LinkOptions:
    """One `[[sim.links]]` table: the links of some vehicles impaired unlike the rest, as the
    network lab impairs one host's link. A field left out keeps the `[sim]` value."""

    ids: tuple[int, ...]
    """The vehicles (1..n) whose links these are."""
    loss_probability: float | None = None
    """Share of the messages lost on each of these links, each way. A message between two
    listed vehicles crosses both links (the lab's rules on both bridge ports): the shares
    compound, 1 - (1 - p_a)(1 - p_b)."""
    latency_s: float | None = None
    """One-way delay of every message to or from these vehicles (the lab's relay in front of
    the host); between two listed vehicles, the larger."""
    jitter_s: float | None = None
    """Spread of that delay, +- uniform per message; between two listed vehicles, the larger."""
    bandwidth_bps: float | None = None
    """Cap on each of these links, each way, bits per second."""

    def __post_init__(self) -> None:
        check_key(len(self.ids) > 0, "ids", "must list at least one vehicle")
        check_key(all(i >= 1 for i in self.ids), "ids", "must be vehicle ids 1..n")
        check_key(len(set(self.ids)) == len(self.ids), "ids", "must not repeat a vehicle")
        check_key(
            any(v is not None for v in (self.loss_probability, self.latency_s, self.jitter_s,
                                        self.bandwidth_bps)),
            "ids", "has no loss_probability, latency_s, jitter_s or bandwidth_bps to set",
        )  # fmt: skip
        _check_link_values(self.loss_probability, self.latency_s, self.jitter_s,
                           self.bandwidth_bps)  # fmt: skip


def _check_link_values(
    loss: float | None, latency: float | None, jitter: float | None, bandwidth: float | None
) -> None:
    if loss is not None:
        check_key(0.0 <= loss <= 1.0, "loss_probability", "must lie within [0, 1]")
    if latency is not None:
        check_key(latency >= 0.0, "latency_s", "must not be negative")
    if jitter is not None:
        check_key(jitter >= 0.0, "jitter_s", "must not be negative")
    if bandwidth is not None:
        check_key(bandwidth > 0.0, "bandwidth_bps", "must be positive")


@dataclass(frozen=True)
class SimOptions:
    """How the in-process simulator degrades the links between agents (the `[sim]` table).

    Every state message from one vehicle to another (each receiver its own copy, as Zenoh's
    peer-to-peer links carry it) is lost with `loss_probability`, else arrives `latency_s`
    +- `jitter_s` later, never before the message sent before it on the same link (TCP keeps
    a link's order), at the first tick at or after that time; each vehicle's link carries at
    most `bandwidth_bps` each way, the excess dropped. `[[sim.links]]` tables set these for
    some vehicles' links (`LinkOptions`)."""

    comm_range_m: float = math.inf
    """Agents farther apart than this do not hear each other; inf: unlimited."""
    latency_s: float = 0.0
    """One-way delay of every state message between agents."""
    loss_probability: float = 0.0
    """Probability that one state message to one receiver is lost, in [0, 1]."""
    jitter_s: float = 0.0
    """Spread of the delay: each message's is latency_s + uniform(-jitter_s, +jitter_s), at
    least 0 (the network lab's relay)."""
    bandwidth_bps: float = math.inf
    """Cap on every vehicle's link, each way, in bits per second on the wire (the lab's tbf);
    inf: none."""
    links: tuple[LinkOptions, ...] = ()
    """Per-vehicle link settings (`[[sim.links]]`)."""
    peer_clock: PeerClock = "shared"
    """Whose clock a state's time is on: "shared" (the simulator's one clock, as a swarm with
    synchronised clocks has: each agent ages a state from when it was measured, latency
    included) or "own" (every vehicle booted at its own time, as one `sitl-fleet` per
    vehicle: the agents estimate each peer's clock offset, `agent.peers.PeerTable`)."""
    vehicle: VehicleModel = "ideal"
    """"ideal": eq. 1 flies the guidance inputs exactly (the paper); "sitl": the built-in SITL's
    closed loop follows the agent's velocity setpoints, as in a live run."""
    actuation_delay_s: float = 0.0
    """With vehicle = "sitl": delay from a state measured to its setpoint taking effect."""

    def __post_init__(self) -> None:
        check_key(self.comm_range_m > 0.0, "comm_range_m", "must be positive")
        _check_link_values(self.loss_probability, self.latency_s, self.jitter_s,
                           self.bandwidth_bps)  # fmt: skip
        listed = [i for link in self.links for i in link.ids]
        twice = sorted({i for i in listed if listed.count(i) > 1})
        check_key(not twice, "links", f"list vehicle(s) {twice} more than once")
        check_key(
            0.0 <= self.actuation_delay_s <= MAX_ACTUATION_DELAY_S,
            "actuation_delay_s",
            f"must lie within [0, {MAX_ACTUATION_DELAY_S:g}]",
        )


@dataclass(frozen=True)
class Scenario:
    """One mission: geometry, swarm, guidance parameters, vehicle limits and run options."""

    name: str
    """Scenario name; the shipped files use their file stem."""
    duration_s: float
    """A run stops here if the swarm has not arrived."""
    target: Point
    """Target point P^f (x, y)."""
    arrival_radius_m: float
    """The swarm has arrived when its centroid is this close to the target."""
    swarm: SwarmSpec
    """Size and initial condition of the swarm."""
    obstacles: tuple[Obstacle, ...] = ()
    """Circular obstacles."""
    params: GuidanceParams = field(default_factory=GuidanceParams)
    """Guidance parameters (defaults file, then the scenario's `[params]`)."""
    vehicle: VehicleLimits = field(default_factory=VehicleLimits)
    """Vehicle model limits (defaults file, then the scenario's `[vehicle]`)."""
    sim: SimOptions = field(default_factory=SimOptions)
    """In-process simulator link options."""
    geo: GeoOptions = field(default_factory=GeoOptions)
    """Geodetic placement for live runs."""
    agent: AgentOptions = field(default_factory=AgentOptions)
    """Options of the swarm-agent processes of live runs."""
    faults: tuple[Fault, ...] = ()
    """Faults injected in every run of it (`[[faults]]`, `agent.faults`), by start time."""

    def __post_init__(self) -> None:
        check_key(bool(self.name), "name", "must not be empty")
        check_key(self.duration_s > 0.0, "duration_s", "must be positive")
        check_key(self.arrival_radius_m > 0.0, "arrival_radius_m", "must be positive")
        body = self.params.aircraft_radius_m
        for i, obstacle in enumerate(self.obstacles):
            check_key(
                math.dist(self.target, obstacle.center) >= obstacle.radius + body,
                "target",
                f"lies inside obstacles[{i}] (grown by the aircraft radius)",
            )
        swarm = self.swarm
        check_key(
            swarm.min_separation_m >= 2.0 * body,
            "min_separation_m",
            f"must be at least twice the aircraft radius ({2.0 * body} m)",
        )
        if swarm.positions is None:
            self._check_start_disc()
        else:
            self._check_positions(swarm.positions)
        self._check_flyable()
        for i, link in enumerate(self.sim.links):
            beyond = [k for k in link.ids if k > swarm.n]
            check_key(
                not beyond,
                "ids",
                f"of sim links[{i}] name vehicle(s) {beyond} beyond n = {swarm.n}",
            )
        check_fault_ids(self.faults, swarm.n, "scenario")
        speed = self.initial_speed_mps
        check_key(
            self.vehicle.speed_min_mps <= speed <= self.vehicle.speed_max_mps,
            "speed_mps" if swarm.speed_mps is not None else "cruise_speed_mps",
            f"= {speed} m/s lies outside the vehicle's speed limits "
            f"[{self.vehicle.speed_min_mps}, {self.vehicle.speed_max_mps}]",
        )

    def _check_start_disc(self) -> None:
        assert self.swarm.start is not None and self.swarm.start_radius_m is not None
        start, radius = self.swarm.start, self.swarm.start_radius_m
        body = self.params.aircraft_radius_m
        for i, obstacle in enumerate(self.obstacles):
            check_key(
                math.dist(start, obstacle.center) >= radius + obstacle.radius + body,
                "start",
                f"and 'start_radius_m' = {radius} m make a disc that overlaps obstacles[{i}]",
            )
        half = 0.5 * self.swarm.min_separation_m
        coverage = self.swarm.n * half**2 / (radius + half) ** 2
        check_key(
            self.swarm.n == 1 or coverage <= _MAX_START_COVERAGE,
            "start_radius_m",
            f"= {radius} m is too small for n = {self.swarm.n} aircraft "
            f"{self.swarm.min_separation_m} m apart (min_separation_m)",
        )

    def _check_positions(self, positions: tuple[Point, ...]) -> None:
        body = self.params.aircraft_radius_m
        for k, point in enumerate(positions):
            for i, obstacle in enumerate(self.obstacles):
                check_key(
                    math.dist(point, obstacle.center) >= obstacle.radius + body,
                    "positions",
                    f"[{k}] lies inside obstacles[{i}] (grown by the aircraft radius)",
                )
        separation = self.swarm.min_separation_m
        for (a, p), (b, q) in itertools.combinations(enumerate(positions), 2):
            check_key(
                math.dist(p, q) >= separation,
                "positions",
                f"[{a}] and [{b}] are closer than min_separation_m = {separation} m",
            )

    def _check_flyable(self) -> None:
        """Refuse a mission with no way from the start to the target round the obstacles known
        at the start, grown by the aircraft and its margin (UnflyableMissionError names them)."""
        starts = self.swarm.positions if self.swarm.positions is not None else (self.swarm.start,)
        check_flyable(
            self.obstacles_at(0.0), self.target_array, np.array(starts, dtype=np.float64),
            self.params.inflated_aircraft_radius_m,
        )  # fmt: skip

    @property
    def initial_speed_mps(self) -> float:
        """The speed every aircraft starts at."""
        speed = self.swarm.speed_mps
        return self.params.cruise_speed_mps if speed is None else speed

    @property
    def obstacle_array(self) -> FloatArray:
        """(K, 3) the obstacles known with the mission, as rows (x, y, radius)."""
        return self.obstacles_at(0.0)

    def obstacles_at(self, time_s: float) -> FloatArray:
        """(K, 3) the obstacles the swarm knows of at mission time `time_s`."""
        rows = [
            (*o.center, o.radius)
            for o in self.obstacles
            if o.appears_at_s is None or o.appears_at_s <= time_s
        ]
        return np.array(rows, dtype=np.float64).reshape(len(rows), 3)

    @property
    def obstacle_changes_s(self) -> tuple[float, ...]:
        """Mission times at which obstacles appear, sorted."""
        return tuple(sorted({o.appears_at_s for o in self.obstacles if o.appears_at_s is not None}))

    @property
    def target_array(self) -> FloatArray:
        """(2,) target point."""
        return np.array(self.target, dtype=np.float64)


def _default_tables(
    defaults_path: Path | None,
) -> tuple[Path, Mapping[str, Any], Mapping[str, Any]]:
    defaults_path = default_config_path() if defaults_path is None else Path(defaults_path)
    defaults = read_toml(defaults_path)
    refuse_unknown(defaults, {"params", "vehicle"}, str(defaults_path))
    return (
        defaults_path,
        sub_table(defaults, "params", str(defaults_path)),
        sub_table(defaults, "vehicle", str(defaults_path)),
    )


def load_defaults(defaults_path: Path | None = None) -> tuple[GuidanceParams, VehicleLimits]:
    """The configured defaults (default: the shipped configs/defaults.toml)."""
    where, base_params, base_vehicle = _default_tables(defaults_path)
    return (
        build_table(GuidanceParams, base_params, f"{where} [params]"),
        build_table(VehicleLimits, base_vehicle, f"{where} [vehicle]"),
    )


def load_scenario(path: Path, defaults_path: Path | None = None) -> Scenario:
    """Read a scenario file on top of the defaults file (default: the shipped defaults)."""
    path = Path(path)
    # Build the defaults alone first, so a fault in them is blamed on the defaults file.
    load_defaults(defaults_path)
    _, base_params, base_vehicle = _default_tables(defaults_path)

    doc = read_toml(path)
    where = str(path)
    header = ("name", "duration_s", "target", "arrival_radius_m")
    sections = ("swarm", "obstacles", "params", "vehicle", "sim", "geo", "agent", "faults")
    refuse_unknown(doc, {*header, *sections}, where)
    for key in (*header, "swarm"):
        if key not in doc:
            raise ConfigError(f"{where}: missing required key '{key}'")
    hints = typing.get_type_hints(Scenario)
    values: dict[str, Any] = {
        key: coerce_value(hints[key], doc[key], f"{where} key '{key}'") for key in header
    }
    obstacles = doc.get("obstacles", [])
    if not isinstance(obstacles, list):
        raise ConfigError(f"{where}: 'obstacles' must be an array of tables ([[obstacles]])")
    values["obstacles"] = tuple(
        build_table(Obstacle, table, f"{where} obstacles[{i}]") for i, table in enumerate(obstacles)
    )
    values["swarm"] = build_table(SwarmSpec, sub_table(doc, "swarm", where), f"{where} [swarm]")
    values["params"] = build_table(
        GuidanceParams, {**base_params, **sub_table(doc, "params", where)}, f"{where} [params]"
    )
    values["vehicle"] = build_table(
        VehicleLimits, {**base_vehicle, **sub_table(doc, "vehicle", where)}, f"{where} [vehicle]"
    )
    values["sim"] = _sim_options(sub_table(doc, "sim", where), f"{where} [sim]")
    values["geo"] = build_table(GeoOptions, sub_table(doc, "geo", where), f"{where} [geo]")
    values["agent"] = build_table(AgentOptions, sub_table(doc, "agent", where), f"{where} [agent]")
    values["faults"] = build_faults(doc.get("faults", []), where)
    try:
        return Scenario(**values)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None


def _sim_options(table: Mapping[str, Any], where: str) -> SimOptions:
    """The `[sim]` table with its `[[sim.links]]` array of tables."""
    sim = dict(table)
    # coerce_value refuses non-finite numbers; an unlimited range or bandwidth is the
    # default, so drop it.
    for key in ("comm_range_m", "bandwidth_bps"):
        if sim.get(key) == math.inf:
            del sim[key]
    links = sim.pop("links", [])
    if not isinstance(links, list) or not all(isinstance(t, Mapping) for t in links):
        raise ConfigError(f"{where}: 'links' must be an array of tables ([[sim.links]])")
    built = []
    for i, link in enumerate(links):
        link = dict(link)
        if link.get("bandwidth_bps") == math.inf:
            del link["bandwidth_bps"]
        built.append(build_table(LinkOptions, link, f"{where} links[{i}]"))
    options = build_table(SimOptions, sim, where)
    try:
        return dataclasses.replace(options, links=tuple(built))
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None


def on_sitl_vehicle(
    scenario: Scenario, actuation_delay_s: float = 0.0, *, compensate_delay: bool = False
) -> Scenario:
    """The scenario as a live run flies it: the built-in SITL's vehicle (whose velocity loop the
    agents read from its parameters, as on board) and the live chain's actuation delay (tick
    latency times the speed-up), which the guidance predicts ahead over (`actuation_delay_s`
    of the params) if compensate_delay."""
    params = dataclasses.replace(
        scenario.params, actuation_delay_s=actuation_delay_s if compensate_delay else 0.0
    )
    return dataclasses.replace(
        scenario,
        params=params,
        sim=dataclasses.replace(scenario.sim, vehicle="sitl", actuation_delay_s=actuation_delay_s),
    )


def initial_states(scenario: Scenario, seed: int) -> FloatArray:
    """(n, 4) initial fleet states (x, y, V, psi), columns as in `agent.vehicle`.

    Random start positions are drawn uniformly in the start disc with `np.random.default_rng(seed)`
    and rejected while closer than `min_separation_m` to one already placed; explicit positions
    ignore the seed.
    """
    swarm = scenario.swarm
    if swarm.positions is None:
        positions = _sample_disc(scenario, np.random.default_rng(seed))
    else:
        positions = np.array(swarm.positions, dtype=np.float64).reshape(swarm.n, 2)
    states = np.zeros((swarm.n, STATE_WIDTH), dtype=np.float64)
    states[:, X] = positions[:, 0]
    states[:, Y] = positions[:, 1]
    states[:, SPEED] = scenario.initial_speed_mps
    if swarm.heading_deg is None:
        to_target = scenario.target_array - positions
        states[:, HEADING] = np.arctan2(to_target[:, 1], to_target[:, 0])
    else:
        states[:, HEADING] = wrap_angle(math.radians(swarm.heading_deg))
    return states


def _sample_disc(scenario: Scenario, rng: np.random.Generator) -> FloatArray:
    swarm = scenario.swarm
    assert swarm.start is not None and swarm.start_radius_m is not None
    centre = np.array(swarm.start, dtype=np.float64)
    placed = np.empty((swarm.n, 2), dtype=np.float64)
    # Early points placed badly can leave no room for the rest, so a stuck draw starts over
    # rather than trying forever.
    for _ in range(_RESTARTS):
        count = 0
        for _ in range(_DRAWS_PER_VEHICLE * swarm.n):
            # sqrt of a uniform fraction: uniform over the disc's area, not bunched at the centre.
            r = swarm.start_radius_m * math.sqrt(rng.random())
            theta = 2.0 * math.pi * rng.random()
            candidate = centre + r * np.array((math.cos(theta), math.sin(theta)))
            gaps = np.hypot(placed[:count, 0] - candidate[0], placed[:count, 1] - candidate[1])
            if np.all(gaps >= swarm.min_separation_m):
                placed[count] = candidate
                count += 1
                if count == swarm.n:
                    return placed
    raise ConfigError(
        f"scenario '{scenario.name}': could not place n = {swarm.n} aircraft "
        f"{swarm.min_separation_m} m apart in the start disc in {_RESTARTS} attempts; "
        f"raise [swarm] 'start_radius_m' or lower 'min_separation_m'"
    )
