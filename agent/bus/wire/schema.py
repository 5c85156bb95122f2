"""The wire schema itself: its version and bounds, the error every decoder raises, the key
expressions and the message types (see `agent.bus.wire`)."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal, get_args

SCHEMA_VERSION: Final = 4
"""2: diag carries the command (u_V, u_psi) and the velocity setpoint. 3: command "hold" (the
mission is over: hold where you are, whatever the abort action), status "holding", and the
vehicle's flight mode and armed state in the state. 4: state and diag are packed binary (49-byte
state; a diag carries the ticks since the previous one and running counts of slack, fallback and
inaccurate ticks); mission, command and vehicle stay JSON."""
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
MAX_SEQ: Final = 2**32 - 1
"""Sequence numbers and running counts are uint32 on the wire (27 years of states at 5 Hz)."""
MAX_TIME_BOOT_MS: Final = 2**32 - 1
MAX_LIST: Final = 1024
"""Longest list (obstacles) accepted in one JSON message."""
MAX_JSON_INT: Final = 2**53
"""Largest integer magnitude in a JSON message (what a float holds exactly): beyond it, and any
number beyond a float (1e400), is refused before a field is read."""
MAX_DIAG_TICKS: Final = 255
"""Most ticks one diag carries (its count is a byte)."""
MAX_PREDICTED: Final = 255
"""Most predicted points one diag carries."""
MAX_DIAG_MS: Final = 4.0e6
"""Bound on a tick or solve time in a diag, ms (the wire's uint32 microseconds hold 71 min)."""
MODE_CHARS: Final = 12
"""Longest flight-mode name the state carries (ArduCopter's longest, GUIDED_NOGPS, is 12)."""

AgentStatus = Literal[
    "waiting_mission", "preflight", "ready", "guiding", "arrived", "holding", "overridden",
    "aborted", "failsafe_telemetry", "stopped", "blocked",
]  # fmt: skip
"""On the wire as its position in this list: append only, and bump SCHEMA_VERSION."""
AbortAction = Literal["hold", "rtl", "land"]
CommandAction = Literal["go", "abort", "hold"]
SOLVER_STATUSES: Final = ("none", "solved", "inaccurate", "failed")
"""A diag's solver_status, on the wire as its position: "none" when no MPC ran that tick, else
`agent.guidance.qp.SolveStatus`'s values."""

_STATUSES: Final[tuple[str, ...]] = get_args(AgentStatus)
_SWARM_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_PARAM_NAME = re.compile(r"[A-Z0-9_]{1,16}")  # MAVLink parameter ids: at most 16 characters
_REASON_NAME = re.compile(rb"[a-z0-9_]{1,40}")
"""A refusal reason counted in a diag (`WireError.reason`, the filter's, "<kind>_<reason>")."""
_UAV_KEY = re.compile(r"meshswarm/([A-Za-z0-9_-]{1,64})/uav/(\d{1,3})/([a-z]{1,16})")
_JSON_VERSION = re.compile(rb'\{\s*"v"\s*:\s*(\d{1,9})\b')
"""The version of a JSON payload, read from its start (every encoder of this schema writes `v`
first) without parsing the rest."""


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


def agent_id_of_key(key: str, kind: str) -> int | None:
    """The <id> of a `meshswarm/<swarm>/uav/<id>/<kind>` key, or None if it is not one."""
    match = _UAV_KEY.fullmatch(key)
    return int(match[2]) if match and match[3] == kind else None


def agent_id_of_state_key(key: str) -> int | None:
    """The <id> of a `meshswarm/<swarm>/uav/<id>/state` key, or None if it is not one."""
    return agent_id_of_key(key, "state")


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
    """One agent's diagnostics of one tick, for the GCS to record. On the bus a diag payload
    carries the ticks since the agent's previous one (`encode_diags`): per tick what changes
    every tick; the predicted points, the refusal counts and the running counts as of the
    newest tick (`quantise_diags`)."""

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
    slack_ticks: int = 0
    fallback_ticks: int = 0
    inaccurate_ticks: int = 0
    """Running counts since guidance began of the ticks with status "guiding" that used the
    QP's slack, flew the fallback, or took an inaccurate solve (what the GCS sums: a diag lost,
    or a lower diag rate, loses no count)."""
    interval_ms: int = 0
    """Vehicle milliseconds between this agent's diags on the bus (0: one per tick), so the GCS
    knows how long one stays current."""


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
    members: tuple[int, ...] = ()
    """The swarm's agent ids, in order: an agent is ready only once it hears every other one
    (empty: not said, as from a GCS before this field; such a mission waits for no one)."""


@dataclass(frozen=True)
class CommandMessage:
    """A GCS command to one agent (target_id) or to all (target_id 0)."""

    action: CommandAction
    target_id: int = 0
