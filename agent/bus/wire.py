"""The bus wire schema: one versioned, validated definition shared by agents, the GCS and tools.

Every message is a compact JSON object with a schema version `v` and a `kind`. Decoders are pure
and total: any payload either becomes a frozen dataclass whose every field has been checked
(types, finiteness, ranges) or raises `WireError` with a short machine-readable `reason` that
the bus counts. JSON was chosen over a packed struct because the GCS, the recorder and a person
with `z_sub` can all read it, and at a few hundred bytes it costs tens of microseconds.

Key expressions (all under `meshswarm/<swarm>/`):
  uav/<id>/state   StateMessage, every tick of agent <id>
  uav/<id>/diag    DiagMessage, every tick of agent <id>
  mission          MissionMessage, republished by the GCS until the swarm flies
  command          CommandMessage from the GCS (go after ready; abort; hold at the end)
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal, get_args

SCHEMA_VERSION: Final = 3
"""2: diag carries the command (u_V, u_psi) and the velocity setpoint. 3: command "hold" (the
mission is over: hold where you are, whatever the abort action), status "holding", and the
vehicle's flight mode and armed state in the state."""
UNKNOWN_MODE: Final = "?"
MAX_PAYLOAD_BYTES: Final = 64 * 1024
"""Larger payloads are refused before parsing, so a flood of huge blobs costs little."""

MIN_AGENT_ID: Final = 1
MAX_AGENT_ID: Final = 250
MAX_ABS_COORD_M: Final = 1.0e6
"""Mission-frame coordinates beyond 1000 km are refused as absurd."""
MAX_SPEED_MPS: Final = 200.0
MAX_INPUT: Final = 1.0e3
"""Bound on a guidance input (u_V m/s^2, u_psi rad/s) accepted in a diag."""
MAX_ALT_M: Final = 1.0e5
MAX_SEQ: Final = 2**63 - 1
MAX_TIME_BOOT_MS: Final = 2**32 - 1
MAX_LIST: Final = 1024
"""Longest list (neighbours, predicted points, obstacles) accepted in one message."""

AgentStatus = Literal[
    "waiting_mission", "preflight", "ready", "guiding", "arrived", "holding", "overridden",
    "aborted", "failsafe_telemetry", "stopped", "blocked",
]  # fmt: skip
AbortAction = Literal["hold", "rtl", "land"]
CommandAction = Literal["go", "abort", "hold"]

_SWARM_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_MODE_NAME = re.compile(r"[A-Za-z0-9_.?-]{1,32}")
_PARAM_NAME = re.compile(r"[A-Z0-9_]{1,16}")  # MAVLink parameter ids: at most 16 characters
"""A flight mode's name: printed on the GCS's terminal, so no control characters."""
_STATE_KEY = re.compile(r"meshswarm/([A-Za-z0-9_-]{1,64})/uav/(\d{1,3})/state")


class WireError(ValueError):
    """A payload was refused; `reason` is a short code for counters, the message says more."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


# --- key expressions ---------------------------------------------------------------------------


def check_swarm_name(name: str) -> str:
    """A swarm name is one key-expression chunk: letters, digits, '_' and '-' (1..64)."""
    if not _SWARM_NAME.fullmatch(name):
        raise ValueError(f"swarm name {name!r} must be 1-64 of [A-Za-z0-9_-]")
    return name


def _uav_key(swarm: str, who: int | str, kind: str) -> str:
    """meshswarm/<swarm>/uav/<id or *>/<kind>: one agent's messages of a kind, or everyone's."""
    return f"meshswarm/{swarm}/uav/{who}/{kind}"


def state_key(swarm: str, agent_id: int) -> str:
    return _uav_key(swarm, agent_id, "state")


def diag_key(swarm: str, agent_id: int) -> str:
    return _uav_key(swarm, agent_id, "diag")


def vehicle_key(swarm: str, agent_id: int) -> str:
    return _uav_key(swarm, agent_id, "vehicle")


def all_states_key(swarm: str) -> str:
    return _uav_key(swarm, "*", "state")


def all_diags_key(swarm: str) -> str:
    return _uav_key(swarm, "*", "diag")


def all_vehicles_key(swarm: str) -> str:
    return _uav_key(swarm, "*", "vehicle")


def mission_key(swarm: str) -> str:
    return f"meshswarm/{swarm}/mission"


def command_key(swarm: str) -> str:
    return f"meshswarm/{swarm}/command"


def agent_id_of_state_key(key: str) -> int | None:
    """The <id> of a `meshswarm/<swarm>/uav/<id>/state` key, or None if it is not one."""
    match = _STATE_KEY.fullmatch(key)
    return int(match[2]) if match else None


# --- messages ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StateMessage:
    """What one agent tells the swarm about its vehicle each tick (the ADS-B surrogate)."""

    id: int
    """Agent id = MAVLink system id, 1..250."""
    seq: int
    """Increases by one per message from this agent; receivers refuse replays."""
    time_boot_ms: int
    """The vehicle's own clock at the telemetry this state comes from."""
    x: float
    """Mission-frame position east, m."""
    y: float
    """Mission-frame position north, m."""
    lat_deg: float
    lon_deg: float
    alt_m: float
    """Geodetic position (altitude above the ellipsoid, m)."""
    speed: float
    """Horizontal speed V, m/s."""
    heading: float
    """Heading psi, rad, counter-clockwise from east, in [-pi, pi]."""
    vx: float
    vy: float
    """Mission-frame horizontal velocity, m/s."""
    status: AgentStatus
    mode: str = UNKNOWN_MODE
    """The vehicle's flight mode as its heartbeat names it (GUIDED, LOITER, ...; PX4's by
    meaning), UNKNOWN_MODE before one was heard: a GCS without its own link sees it here."""
    armed: bool = False


@dataclass(frozen=True)
class DiagMessage:
    """One agent's per-tick diagnostics, for the GCS to record."""

    id: int
    seq: int
    time_boot_ms: int
    status: AgentStatus
    tick_ms: float
    """Wall time from telemetry received to setpoint sent."""
    solver_ms: float
    solver_status: str
    slack_used: bool
    fallback: bool
    active_constraints: int
    """Threats constrained in the MPC this tick."""
    visible_neighbours: tuple[int, ...]
    """Agent ids of the visible neighbours used by the SGA."""
    predicted: tuple[tuple[float, float], ...]
    """The MPC's predicted positions, mission frame."""
    missed_deadlines: int
    rejected: Mapping[str, int] = field(default_factory=dict)
    """Bus payloads refused so far, by reason."""
    command: tuple[float, float] = (0.0, 0.0)
    """The guidance inputs (u_V, u_psi) of the tick (eq. 22); zeros when none was computed."""
    setpoint: tuple[float, float] = (0.0, 0.0)
    """The velocity setpoint sent (east, north, m/s); zeros when none was sent."""
    safety_overrides: int = 0
    """Setpoints the obstacle safety layer has replaced since guidance began."""
    overridden: bool = False
    """It replaced this tick's."""


@dataclass(frozen=True)
class VehicleMessage:
    """What one agent read of its vehicle's velocity loop and the model its guidance flies by
    (`agent.vehicle.VelocityResponse`), published when it starts guiding and now and then."""

    id: int
    source: str
    """The autopilot's parameters, or the defaults when they could not be read."""
    read: Mapping[str, float]
    """The parameters read, as the autopilot gives them."""
    accel_max_mps2: float
    jerk_max_mps3: float
    lean_max_deg: float
    speed_max_mps: float
    lag_s: float
    """The first-order lag the MPC predicts."""


@dataclass(frozen=True)
class MissionMessage:
    """The mission the GCS publishes: geometry, placement and guidance parameter overrides."""

    mission_id: str
    target: tuple[float, float]
    obstacles: tuple[tuple[float, float, float], ...]
    """Rows (x, y, radius)."""
    arrival_radius_m: float
    origin: tuple[float, float, float]
    """Geodetic origin of the mission frame (lat deg, lon deg, alt m)."""
    altitude_m: float
    """Flight altitude above the origin."""
    params: Mapping[str, Any] = field(default_factory=dict)
    """GuidanceParams fields (checked by `agent.guidance.params.build_dataclass` on use)."""


@dataclass(frozen=True)
class CommandMessage:
    """A GCS command to one agent (target_id) or to all (target_id 0)."""

    action: CommandAction
    target_id: int = 0


# --- encoding ----------------------------------------------------------------------------------


def _dumps(kind: str, body: Mapping[str, Any]) -> bytes:
    # allow_nan=False: a bug that produced NaN fails here, at the sender, not at every receiver.
    return json.dumps(
        {"v": SCHEMA_VERSION, "kind": kind, **body}, separators=(",", ":"), allow_nan=False
    ).encode()


def encode_state(m: StateMessage) -> bytes:
    return _dumps(
        "state",
        {
            "id": m.id, "seq": m.seq, "t": m.time_boot_ms, "x": m.x, "y": m.y,
            "lat": m.lat_deg, "lon": m.lon_deg, "alt": m.alt_m, "V": m.speed,
            "psi": m.heading, "vx": m.vx, "vy": m.vy, "status": m.status, "mode": m.mode,
            "armed": m.armed,
        },
    )  # fmt: skip


def encode_diag(m: DiagMessage) -> bytes:
    return _dumps(
        "diag",
        {
            "id": m.id, "seq": m.seq, "t": m.time_boot_ms, "status": m.status,
            "tick_ms": m.tick_ms, "solver_ms": m.solver_ms, "solver_status": m.solver_status,
            "slack": m.slack_used, "fallback": m.fallback, "active": m.active_constraints,
            "neighbours": list(m.visible_neighbours), "predicted": [list(p) for p in m.predicted],
            "missed": m.missed_deadlines, "rejected": dict(m.rejected),
            "u": list(m.command), "sp": list(m.setpoint), "so": m.safety_overrides,
            "sx": m.overridden,
        },
    )  # fmt: skip


def encode_vehicle(m: VehicleMessage) -> bytes:
    return _dumps(
        "vehicle",
        {
            "id": m.id, "source": m.source, "read": dict(m.read), "accel": m.accel_max_mps2,
            "jerk": m.jerk_max_mps3, "lean_deg": m.lean_max_deg, "speed": m.speed_max_mps,
            "lag": m.lag_s,
        },
    )  # fmt: skip


def encode_mission(m: MissionMessage) -> bytes:
    return _dumps(
        "mission",
        {
            "mission_id": m.mission_id, "target": list(m.target),
            "obstacles": [list(o) for o in m.obstacles], "arrival_radius_m": m.arrival_radius_m,
            "origin": list(m.origin), "altitude_m": m.altitude_m, "params": dict(m.params),
        },
    )  # fmt: skip


def encode_command(m: CommandMessage) -> bytes:
    return _dumps("command", {"action": m.action, "target": m.target_id})


# --- decoding ----------------------------------------------------------------------------------


def _reject_constant(name: str) -> Any:
    raise WireError("non_finite", f"JSON constant {name} is not allowed")


def _load(payload: bytes | bytearray | memoryview, kind: str) -> dict[str, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        doc = json.loads(bytes(payload), parse_constant=_reject_constant)
    except WireError:
        raise
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise WireError("malformed", f"not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise WireError("malformed", "payload is not a JSON object")
    version = doc.get("v")
    if type(version) is not int:
        raise WireError("malformed", "missing integer schema version 'v'")
    if version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {version}, this build speaks {SCHEMA_VERSION}")
    if doc.get("kind") != kind:
        raise WireError("wrong_kind", f"kind {doc.get('kind')!r}, expected {kind!r}")
    return doc


class _Fields:
    """Typed, range-checked access to the fields of one decoded object."""

    def __init__(self, doc: Mapping[str, Any], allowed: set[str]) -> None:
        unknown = set(doc) - allowed - {"v", "kind"}
        if unknown:
            # Same version, different fields: a sender bug or a forgery, not forward compatibility
            # (that is what `v` is for).
            raise WireError("malformed", f"unknown field(s) {sorted(unknown)}")
        self.doc = doc

    def get(self, key: str) -> Any:
        if key not in self.doc:
            raise WireError("malformed", f"missing field {key!r}")
        return self.doc[key]

    def integer(self, key: str, low: int, high: int) -> int:
        return _int(self.get(key), key, low, high)

    def number(self, key: str, low: float, high: float) -> float:
        return _float(self.get(key), key, low, high)

    def boolean(self, key: str) -> bool:
        value = self.get(key)
        if type(value) is not bool:
            raise WireError("malformed", f"{key!r} must be true or false")
        return value

    def string(self, key: str, max_len: int = 64) -> str:
        value = self.get(key)
        if not isinstance(value, str) or len(value) > max_len:
            raise WireError("malformed", f"{key!r} must be a string of at most {max_len}")
        return value

    def literal(self, key: str, options: tuple[str, ...]) -> Any:
        value = self.get(key)
        if value not in options:
            raise WireError("out_of_range", f"{key!r} = {value!r} is not one of {options}")
        return value

    def array(self, key: str) -> Sequence[Any]:
        value = self.get(key)
        if not isinstance(value, list) or len(value) > MAX_LIST:
            raise WireError("malformed", f"{key!r} must be a list of at most {MAX_LIST}")
        return value


def _int(value: Any, key: str, low: int, high: int) -> int:
    if type(value) is not int:
        raise WireError("malformed", f"{key!r} must be an integer")
    if not low <= value <= high:
        raise WireError("out_of_range", f"{key!r} = {value} outside [{low}, {high}]")
    return value


def _float(value: Any, key: str, low: float, high: float) -> float:
    if type(value) not in (int, float):
        raise WireError("malformed", f"{key!r} must be a number")
    number = float(value)
    if not math.isfinite(number):
        raise WireError("non_finite", f"{key!r} is not finite")
    if not low <= number <= high:
        raise WireError("out_of_range", f"{key!r} = {number} outside [{low}, {high}]")
    return number


def _point(value: Any, key: str, width: int, bound: float) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != width:
        raise WireError("malformed", f"{key!r} must be a list of {width} numbers")
    return tuple(_float(v, key, -bound, bound) for v in value)


def decode_state(payload: bytes | bytearray | memoryview) -> StateMessage:
    """Bytes -> StateMessage; raises WireError(reason) on anything not a valid state."""
    f = _Fields(
        _load(payload, "state"),
        {
            "id",
            "seq",
            "t",
            "x",
            "y",
            "lat",
            "lon",
            "alt",
            "V",
            "psi",
            "vx",
            "vy",
            "status",
            "mode",
            "armed",
        },
    )
    speed = f.number("V", 0.0, MAX_SPEED_MPS)
    vx = f.number("vx", -MAX_SPEED_MPS, MAX_SPEED_MPS)
    vy = f.number("vy", -MAX_SPEED_MPS, MAX_SPEED_MPS)
    return StateMessage(
        id=f.integer("id", MIN_AGENT_ID, MAX_AGENT_ID),
        seq=f.integer("seq", 0, MAX_SEQ),
        time_boot_ms=f.integer("t", 0, MAX_TIME_BOOT_MS),
        x=f.number("x", -MAX_ABS_COORD_M, MAX_ABS_COORD_M),
        y=f.number("y", -MAX_ABS_COORD_M, MAX_ABS_COORD_M),
        lat_deg=f.number("lat", -90.0, 90.0),
        lon_deg=f.number("lon", -180.0, 180.0),
        alt_m=f.number("alt", -MAX_ALT_M, MAX_ALT_M),
        speed=speed,
        heading=f.number("psi", -math.pi - 1e-9, math.pi + 1e-9),
        vx=vx,
        vy=vy,
        status=f.literal("status", get_args(AgentStatus)),
        mode=_mode_name(f.string("mode")),
        armed=f.boolean("armed"),
    )


def _mode_name(value: str) -> str:
    """A mode name fit to print, else UNKNOWN_MODE: it is cosmetic, and refusing the whole
    state for it would take the sender's position from its peers' collision avoidance."""
    return value if _MODE_NAME.fullmatch(value) else UNKNOWN_MODE


def decode_diag(payload: bytes | bytearray | memoryview) -> DiagMessage:
    f = _Fields(
        _load(payload, "diag"),
        {
            "id", "seq", "t", "status", "tick_ms", "solver_ms", "solver_status", "slack",
            "fallback", "active", "neighbours", "predicted", "missed", "rejected", "u", "sp",
            "so", "sx",
        },
    )  # fmt: skip
    u_speed, u_heading = _point(f.get("u"), "u", 2, MAX_INPUT)
    v_east, v_north = _point(f.get("sp"), "sp", 2, MAX_SPEED_MPS)
    rejected = f.get("rejected")
    if not isinstance(rejected, dict) or len(rejected) > 64:
        raise WireError("malformed", "'rejected' must be an object of counters")
    counts = {str(k)[:64]: _int(v, "rejected", 0, MAX_SEQ) for k, v in rejected.items()}
    return DiagMessage(
        id=f.integer("id", MIN_AGENT_ID, MAX_AGENT_ID),
        seq=f.integer("seq", 0, MAX_SEQ),
        time_boot_ms=f.integer("t", 0, MAX_TIME_BOOT_MS),
        status=f.literal("status", get_args(AgentStatus)),
        tick_ms=f.number("tick_ms", 0.0, 1e7),
        solver_ms=f.number("solver_ms", 0.0, 1e7),
        solver_status=f.string("solver_status"),
        slack_used=f.boolean("slack"),
        fallback=f.boolean("fallback"),
        active_constraints=f.integer("active", 0, MAX_LIST),
        visible_neighbours=tuple(
            _int(v, "neighbours", MIN_AGENT_ID, MAX_AGENT_ID) for v in f.array("neighbours")
        ),
        predicted=tuple(
            (p[0], p[1])
            for p in (_point(v, "predicted", 2, MAX_ABS_COORD_M) for v in f.array("predicted"))
        ),
        missed_deadlines=f.integer("missed", 0, MAX_SEQ),
        rejected=counts,
        command=(u_speed, u_heading),
        setpoint=(v_east, v_north),
        safety_overrides=f.integer("so", 0, MAX_SEQ),
        overridden=f.boolean("sx"),
    )


def decode_vehicle(payload: bytes | bytearray | memoryview) -> VehicleMessage:
    f = _Fields(
        _load(payload, "vehicle"),
        {"id", "source", "read", "accel", "jerk", "lean_deg", "speed", "lag"},
    )
    read = f.get("read")
    if not isinstance(read, dict) or len(read) > 16:
        raise WireError("malformed", "'read' must be an object of at most 16 parameters")
    values = {}
    for name, value in read.items():
        if not isinstance(name, str) or _PARAM_NAME.fullmatch(name) is None:
            raise WireError("malformed", f"parameter name {str(name)[:40]!r}")
        values[name] = _float(value, "read", -1e9, 1e9)
    return VehicleMessage(
        id=f.integer("id", MIN_AGENT_ID, MAX_AGENT_ID),
        source=f.string("source"),
        read=values,
        accel_max_mps2=f.number("accel", 1e-3, 1e3),
        jerk_max_mps3=f.number("jerk", 1e-3, 1e4),
        lean_max_deg=f.number("lean_deg", 1e-3, 90.0),
        speed_max_mps=f.number("speed", 1e-3, MAX_SPEED_MPS),
        lag_s=f.number("lag", 0.0, 60.0),
    )


def decode_mission(payload: bytes | bytearray | memoryview) -> MissionMessage:
    f = _Fields(
        _load(payload, "mission"),
        {"mission_id", "target", "obstacles", "arrival_radius_m", "origin", "altitude_m", "params"},
    )
    target = _point(f.get("target"), "target", 2, MAX_ABS_COORD_M)
    obstacles = []
    for row in f.array("obstacles"):
        x, y, r = _point(row, "obstacles", 3, MAX_ABS_COORD_M)
        if r <= 0.0:
            raise WireError("out_of_range", "obstacle radius must be positive")
        obstacles.append((x, y, r))
    origin = f.get("origin")
    if not isinstance(origin, list) or len(origin) != 3:
        raise WireError("malformed", "'origin' must be [lat, lon, alt]")
    params = f.get("params")
    if not isinstance(params, dict) or len(params) > 128:
        raise WireError("malformed", "'params' must be an object")
    return MissionMessage(
        mission_id=f.string("mission_id"),
        target=(target[0], target[1]),
        obstacles=tuple(obstacles),
        arrival_radius_m=f.number("arrival_radius_m", 1e-3, MAX_ABS_COORD_M),
        origin=(
            _float(origin[0], "origin", -90.0, 90.0),
            _float(origin[1], "origin", -180.0, 180.0),
            _float(origin[2], "origin", -MAX_ALT_M, MAX_ALT_M),
        ),
        altitude_m=f.number("altitude_m", 1e-3, MAX_ALT_M),
        params=params,
    )


def decode_command(payload: bytes | bytearray | memoryview) -> CommandMessage:
    f = _Fields(_load(payload, "command"), {"action", "target"})
    return CommandMessage(
        action=f.literal("action", get_args(CommandAction)),
        target_id=f.integer("target", 0, MAX_AGENT_ID),
    )
