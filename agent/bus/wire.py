"""The bus wire schema: one versioned, validated definition shared by agents, the GCS and tools.

Two encodings under one schema version (`SCHEMA_VERSION`):

- **State and diagnostics are packed binary** (`struct`, little-endian, fixed layouts below).
  They are the bulk of the traffic: every agent's state goes to every peer and the GCS at every
  tick (at N = 10 about 95 state messages a second through each agent), and the link between
  vehicles is a radio of a few hundred kbit/s shared by the whole swarm. Schema 3's JSON state
  was about 300 bytes; the binary one is `STATE_SIZE` = 49, at the resolution of the MAVLink
  telemetry it is made from (GLOBAL_POSITION_INT: 1e-7 deg, 1 mm, 1 cm/s), so guidance loses
  nothing. A diag carries every tick since the agent's previous one (it publishes at its
  `--diag-hz`), with running counts, so a lower rate or a diag lost loses no count. At N = 10
  an agent's traffic went from 35.6 to 7.1 kB/s sent and received (`benchmarks/bench_bus.py`,
  Zenoh's framing included: about 22 bytes a message).
- **The rare messages stay JSON** (mission, command, vehicle model: a few a second at most):
  compact objects with the version `v` and a `kind`, which a person with `z_sub` can read.

A binary payload opens with a tag byte naming its kind (0xA5 state, 0xA6 diag: UTF-8 continuation
bytes, which no text and so no JSON starts with) and the schema version byte. So a JSON state of
an older agent, a future version and garbage are each refused with their own reason ("version"
naming what was expected and what came, "malformed") before any field is read.

Decoders are pure and total: any payload either becomes a frozen dataclass whose every field has
been checked (exact length, ranges, enum codes, reserved bits zero, finite floats) or raises
`WireError` with a short machine-readable `reason` that the bus counts. Encoders check the same
bounds and raise `WireError` (a ValueError) at the sender, so a NaN or an absurd value fails where
the bug is, not at every receiver. What a receiver gets is the message quantised to the wire's
resolution: `quantise_state` and `quantise_diags` say exactly what, so decode(encode(m)) equals
quantise(m).

Key expressions (all under `meshswarm/<swarm>/`):
  uav/<id>/state   StateMessage (binary), every tick of agent <id>
  uav/<id>/diag    DiagMessage batch (binary), the ticks since the previous one, at --diag-hz
  uav/<id>/vehicle VehicleMessage (JSON), when agent <id> starts guiding and every 5 s
  mission          MissionMessage (JSON), republished by the GCS until the swarm flies
  command          CommandMessage (JSON) from the GCS (go after ready; abort; hold at the end)
"""

from __future__ import annotations

import json
import math
import operator
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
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


# --- binary: framing ---------------------------------------------------------------------------

STATE_TAG: Final = 0xA5
DIAG_TAG: Final = 0xA6
_KINDS: Final = {STATE_TAG: "state", DIAG_TAG: "diag"}


def _binary(payload: bytes | bytearray | memoryview, tag: int) -> bytes:
    """The payload, once its size, tag and version say it is a binary `tag` of this schema."""
    data = bytes(payload)
    kind = _KINDS[tag]
    if len(data) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    if not data:
        raise WireError("malformed", "empty payload")
    if data[0] == ord("{"):
        match = _JSON_VERSION.match(data)
        version = int(match[1]) if match else None
        if version == SCHEMA_VERSION:  # this schema's JSON: a mission or command, say
            raise WireError("wrong_kind", f"a JSON message; a {kind} of schema {version} is binary")
        raise WireError(
            "version",
            f"a JSON {kind} of schema version {'unknown' if version is None else version} "
            f"(an agent older than schema 4?); this build speaks the binary {kind} of schema "
            f"version {SCHEMA_VERSION}",
        )
    if data[0] not in _KINDS:
        raise WireError("malformed", f"not a meshswarm payload (first byte 0x{data[0]:02x})")
    if len(data) < 2:
        raise WireError("malformed", "truncated before the schema version")
    if data[1] != SCHEMA_VERSION:
        raise WireError("version", f"schema version {data[1]}, this build speaks {SCHEMA_VERSION}")
    if data[0] != tag:
        raise WireError("wrong_kind", f"kind {_KINDS[data[0]]!r}, expected {kind!r}")
    return data


# Integer units on the wire (what one count of the code is worth).
_CM: Final = 100.0
"""Positions and velocities: 1 cm, 1 cm/s."""
_DEG_E7: Final = 1.0e7
"""Latitude and longitude: 1e-7 deg (about 1.1 cm), as MAVLink's GLOBAL_POSITION_INT."""
_MM: Final = 1000.0
"""Altitude: 1 mm, as MAVLink."""
_HEADING: Final = 32767.0 / math.pi
"""Heading: pi / 32767 rad, about 9.6e-5 rad (0.0055 deg: 1 cm sideways at 100 m)."""
_US: Final = 1000.0
"""Tick and solve times: 1 microsecond."""
_HEADING_CODE: Final = 32767
_HEADING_BOUND: Final = math.pi + 1e-9


def _code(value: float, key: str, scale: float, bound: float, low: float | None = None) -> int:
    """A value checked finite and within [low (default -bound), bound], in wire units."""
    number = float(value)
    if not math.isfinite(number):
        raise WireError("non_finite", f"{key!r} is not finite")
    lowest = -bound if low is None else low
    if not lowest <= number <= bound:
        raise WireError("out_of_range", f"{key!r} = {number} outside [{lowest}, {bound}]")
    return round(number * scale)


def _quantum(value: float, scale: float) -> float:
    """What a receiver reads of `value` sent in units of 1/scale."""
    return round(float(value) * scale) / scale


def _heading_code(value: float) -> int:
    # round(pi * 32767 / pi) can come out one above 32767 by float error: clip within the range.
    code = _code(value, "heading", _HEADING, _HEADING_BOUND)
    return min(max(code, -_HEADING_CODE), _HEADING_CODE)


def _value(code: int, key: str, scale: float, bound: float, low: float | None = None) -> float:
    """The value of a wire code, refused outside [low (default -bound), bound]."""
    number = code / scale
    lowest = -bound if low is None else low
    if not lowest <= number <= bound:
        raise WireError("out_of_range", f"{key!r} = {number} outside [{lowest}, {bound}]")
    return number


def _agent_id(value: int, key: str = "id") -> int:
    if not MIN_AGENT_ID <= value <= MAX_AGENT_ID:
        raise WireError(
            "out_of_range", f"{key!r} = {value} outside [{MIN_AGENT_ID}, {MAX_AGENT_ID}]"
        )
    return value


def _uint(value: int, key: str, high: int) -> int:
    """An integer the sender puts in an unsigned field of at most `high`."""
    try:
        number = operator.index(value)  # ints and numpy's; no floats
    except TypeError:
        raise WireError("malformed", f"{key!r} must be an integer") from None
    if not 0 <= number <= high:
        raise WireError("out_of_range", f"{key!r} = {number} outside [0, {high}]")
    return number


def _enum(options: tuple[str, ...], value: str, key: str) -> int:
    try:
        return options.index(value)
    except ValueError:
        raise WireError("out_of_range", f"{key!r} = {value!r} is not one of {options}") from None


def _enum_value(options: tuple[str, ...], code: int, key: str) -> Any:
    if code >= len(options):
        raise WireError("out_of_range", f"{key!r} code {code} (there are {len(options)})")
    return options[code]


def _flags(value: int, known: int, key: str) -> int:
    if value & ~known:
        raise WireError("malformed", f"{key!r} has reserved bits set (0x{value:02x})")
    return value


# --- binary: the flight mode -------------------------------------------------------------------

_MODE_ALPHABET: Final = "\0ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.?"
"""40 symbols, the first padding: three of them fit a uint16 (40**3 = 64000 <= 65536), so 12
characters take 8 bytes (DEC's RADIX-50, narrowed to what mode names use)."""
_MODE_CODE: Final = {c: i for i, c in enumerate(_MODE_ALPHABET)}
_SENDABLE_MODE = re.compile(rf"[A-Z0-9_.?]{{1,{MODE_CHARS}}}")


def sendable_mode(mode: str) -> str:
    """The mode name as the state carries it: `agent.mavlink.modes.mode_label`'s names (upper
    case, digits, '_', '.'; a custom_mode number) and UNKNOWN_MODE pass; anything else (longer
    than MODE_CHARS, lower case, control characters) is UNKNOWN_MODE, as decoders have always
    shown a mode unfit to print: it is cosmetic."""
    return mode if _SENDABLE_MODE.fullmatch(mode) else UNKNOWN_MODE


def _pack_mode(mode: str) -> tuple[int, ...]:
    codes = [_MODE_CODE[c] for c in sendable_mode(mode)]
    codes += [0] * (MODE_CHARS - len(codes))
    return tuple(
        codes[i] * 1600 + codes[i + 1] * 40 + codes[i + 2] for i in range(0, MODE_CHARS, 3)
    )


def _unpack_mode(words: Sequence[int]) -> str:
    """The mode name of the state's words; UNKNOWN_MODE for a packing no encoder makes (a word
    beyond the alphabet, padding inside, nothing): the state still stands, as the position in it
    is what its peers' collision avoidance needs."""
    if any(w >= 64000 for w in words):
        return UNKNOWN_MODE
    text = "".join(_MODE_ALPHABET[c] for w in words for c in (w // 1600, w // 40 % 40, w % 40))
    return sendable_mode(text.rstrip("\0"))


# --- binary: state -----------------------------------------------------------------------------

# offset field          type  unit (resolution)
#   0    tag 0xA5        u8
#   1    schema version  u8    SCHEMA_VERSION
#   2    id              u8    1..250
#   3    status          u8    position in AgentStatus
#   4    flags           u8    bit 0 armed; the rest reserved (zero)
#   5    seq             u32
#   9    time_boot_ms    u32   ms
#  13    x               i32   cm (+-1000 km)
#  17    y               i32   cm
#  21    lat             i32   1e-7 deg
#  25    lon             i32   1e-7 deg
#  29    alt             i32   mm (+-100 km)
#  33    speed           u16   cm/s (<= 200 m/s)
#  35    heading         i16   pi/32767 rad (9.6e-5 rad), [-32767, 32767]
#  37    vx              i16   cm/s
#  39    vy              i16   cm/s
#  41    mode            4 x u16, three characters of _MODE_ALPHABET each (12, NUL-padded)
#  49    (end)
STATE_STRUCT: Final = struct.Struct("<BBBBBIIiiiiiHhhh4H")
STATE_FIELDS: Final = (
    "tag", "version", "id", "status", "flags", "seq", "time_boot_ms", "x", "y", "lat", "lon",
    "alt", "speed", "heading", "vx", "vy", "mode0", "mode1", "mode2", "mode3",
)  # fmt: skip
"""STATE_STRUCT's fields in order (tools that forge or dissect a state use them)."""
STATE_SIZE: Final = STATE_STRUCT.size
_ARMED: Final = 0x01


def quantise_state(m: StateMessage) -> StateMessage:
    """The state as every receiver decodes it: each quantity at its wire resolution (see the
    layout), the mode as `sendable_mode` says. Guidance reads x, y, vx, vy, speed and heading,
    all to 1 cm, 1 cm/s and 1e-4 rad: far below the GPS's own noise."""
    return replace(
        m,
        x=_quantum(m.x, _CM),
        y=_quantum(m.y, _CM),
        lat_deg=_quantum(m.lat_deg, _DEG_E7),
        lon_deg=_quantum(m.lon_deg, _DEG_E7),
        alt_m=_quantum(m.alt_m, _MM),
        speed=_quantum(m.speed, _CM),
        heading=min(max(round(m.heading * _HEADING), -_HEADING_CODE), _HEADING_CODE) / _HEADING,
        vx=_quantum(m.vx, _CM),
        vy=_quantum(m.vy, _CM),
        mode=sendable_mode(m.mode),
        armed=bool(m.armed),
    )


def encode_state(m: StateMessage) -> bytes:
    """STATE_SIZE bytes; WireError (a ValueError) on a value out of the schema's bounds."""
    return STATE_STRUCT.pack(
        STATE_TAG,
        SCHEMA_VERSION,
        _agent_id(m.id),
        _enum(_STATUSES, m.status, "status"),
        _ARMED if m.armed else 0,
        _uint(m.seq, "seq", MAX_SEQ),
        _uint(m.time_boot_ms, "time_boot_ms", MAX_TIME_BOOT_MS),
        _code(m.x, "x", _CM, MAX_ABS_COORD_M),
        _code(m.y, "y", _CM, MAX_ABS_COORD_M),
        _code(m.lat_deg, "lat", _DEG_E7, 90.0),
        _code(m.lon_deg, "lon", _DEG_E7, 180.0),
        _code(m.alt_m, "alt", _MM, MAX_ALT_M),
        _code(m.speed, "speed", _CM, MAX_SPEED_MPS, 0.0),
        _heading_code(m.heading),
        _code(m.vx, "vx", _CM, MAX_SPEED_MPS),
        _code(m.vy, "vy", _CM, MAX_SPEED_MPS),
        *_pack_mode(m.mode),
    )


def decode_state(payload: bytes | bytearray | memoryview) -> StateMessage:
    """Bytes -> StateMessage; raises WireError(reason) on anything not a valid state."""
    data = _binary(payload, STATE_TAG)
    if len(data) != STATE_SIZE:
        raise WireError("malformed", f"a state is {STATE_SIZE} bytes, got {len(data)}")
    (
        _, _, agent_id, status, flags, seq, boot_ms, x, y, lat, lon, alt, speed, heading, vx, vy,
        *mode,
    ) = STATE_STRUCT.unpack(data)  # fmt: skip
    _flags(flags, _ARMED, "flags")
    return StateMessage(
        id=_agent_id(agent_id),
        seq=seq,
        time_boot_ms=boot_ms,
        x=_value(x, "x", _CM, MAX_ABS_COORD_M),
        y=_value(y, "y", _CM, MAX_ABS_COORD_M),
        lat_deg=_value(lat, "lat", _DEG_E7, 90.0),
        lon_deg=_value(lon, "lon", _DEG_E7, 180.0),
        alt_m=_value(alt, "alt", _MM, MAX_ALT_M),
        speed=_value(speed, "speed", _CM, MAX_SPEED_MPS, 0.0),
        heading=_value(heading, "heading", _HEADING, _HEADING_BOUND),
        vx=_value(vx, "vx", _CM, MAX_SPEED_MPS),
        vy=_value(vy, "vy", _CM, MAX_SPEED_MPS),
        status=_enum_value(_STATUSES, status, "status"),
        mode=_unpack_mode(mode),
        armed=bool(flags & _ARMED),
    )


# --- binary: diag ------------------------------------------------------------------------------

# A diag payload: a header, the newest tick's predicted points and refusal counts, then one
# record per tick (oldest first).
#
# header (24 bytes)
#   0    tag 0xA6              u8
#   1    schema version        u8
#   2    id                    u8    1..250
#   3    ticks                 u8    records that follow, 1..255
#   4    interval_ms           u16   ms between this agent's diags
#   6    safety_overrides      u32   running count (as of the newest tick, like the three below)
#  10    slack_ticks           u32   running count
#  14    fallback_ticks        u32   running count
#  18    inaccurate_ticks      u32   running count
#  22    predicted points      u8    P
#  23    refusal reasons       u8    R (<= 64)
# then P x (i32 x, i32 y) cm; R x (u8 length, that many bytes of [a-z0-9_], u32 count);
# then per tick (37 bytes, then its neighbours)
#   0    time_boot_ms          u32   ms
#   4    seq                   u32
#   8    status                u8    position in AgentStatus
#   9    flags                 u8    bit 0 slack used, 1 fallback, 2 safety override; rest zero
#  10    solver_status         u8    position in SOLVER_STATUSES
#  11    active_constraints    u8
#  12    tick                  u32   us
#  16    solve                 u32   us
#  20    missed_deadlines      u32   running count
#  24    u_V, u_psi            2 x f32  m/s^2, rad/s (float32: 7 digits)
#  32    setpoint east, north  2 x i16  cm/s
#  36    visible neighbours    u8    K, then K x u8 agent ids
DIAG_HEAD: Final = struct.Struct("<BBBBHIIIIBB")
DIAG_TICK: Final = struct.Struct("<IIBBBBIIIffhhB")
_POINT: Final = struct.Struct("<ii")
_COUNT: Final = struct.Struct("<I")
_SLACK, _FALLBACK, _OVERRIDE = 0x01, 0x02, 0x04
_MAX_REASONS: Final = 64
_F32: Final = struct.Struct("<f")


def _f32(value: float) -> float:
    """What a receiver reads of a float32 field."""
    out: float = _F32.unpack(_F32.pack(value))[0]
    return out


def quantise_diags(batch: Sequence[DiagMessage]) -> tuple[DiagMessage, ...]:
    """A batch as every receiver decodes it (`decode_diags`): times to the microsecond, the
    command to float32, setpoints and predicted points to the centimetre; and what the payload
    carries once, as of the newest tick (its predicted points, refusal counts, running counts
    and interval), on every tick, the predicted points on the newest alone."""
    newest, last = batch[-1], len(batch) - 1
    return tuple(
        replace(
            m,
            tick_ms=_quantum(m.tick_ms, _US),
            solver_ms=_quantum(m.solver_ms, _US),
            predicted=tuple((_quantum(a, _CM), _quantum(b, _CM)) for a, b in newest.predicted)
            if i == last
            else (),
            rejected=dict(newest.rejected),
            command=(_f32(m.command[0]), _f32(m.command[1])),
            setpoint=(_quantum(m.setpoint[0], _CM), _quantum(m.setpoint[1], _CM)),
            safety_overrides=newest.safety_overrides,
            slack_ticks=newest.slack_ticks,
            fallback_ticks=newest.fallback_ticks,
            inaccurate_ticks=newest.inaccurate_ticks,
            interval_ms=newest.interval_ms,
            slack_used=bool(m.slack_used),
            fallback=bool(m.fallback),
            overridden=bool(m.overridden),
        )
        for i, m in enumerate(batch)
    )


def encode_diags(batch: Sequence[DiagMessage]) -> bytes:
    """One payload of one agent's ticks (oldest first, 1..MAX_DIAG_TICKS); what it carries once
    is taken from the newest (see `quantise_diags`). WireError on a value out of bounds."""
    if not 1 <= len(batch) <= MAX_DIAG_TICKS:
        raise WireError(
            "out_of_range", f"a diag carries 1..{MAX_DIAG_TICKS} ticks, not {len(batch)}"
        )
    newest = batch[-1]
    agent_id = _agent_id(newest.id)
    if any(m.id != agent_id for m in batch):
        raise WireError("malformed", "a diag carries the ticks of one agent")
    if len(newest.predicted) > MAX_PREDICTED:
        raise WireError("out_of_range", f"more than {MAX_PREDICTED} predicted points")
    if len(newest.rejected) > _MAX_REASONS:
        raise WireError("out_of_range", f"more than {_MAX_REASONS} refusal reasons")
    head = DIAG_HEAD.pack(
        DIAG_TAG, SCHEMA_VERSION, agent_id, len(batch),
        _uint(newest.interval_ms, "interval_ms", 0xFFFF),
        _uint(newest.safety_overrides, "safety_overrides", MAX_SEQ),
        _uint(newest.slack_ticks, "slack_ticks", MAX_SEQ),
        _uint(newest.fallback_ticks, "fallback_ticks", MAX_SEQ),
        _uint(newest.inaccurate_ticks, "inaccurate_ticks", MAX_SEQ),
        len(newest.predicted), len(newest.rejected),
    )  # fmt: skip
    parts = [head]
    for px, py in newest.predicted:
        parts.append(
            _POINT.pack(
                _code(px, "predicted", _CM, MAX_ABS_COORD_M),
                _code(py, "predicted", _CM, MAX_ABS_COORD_M),
            )
        )
    for reason, count in newest.rejected.items():
        name = reason.encode("ascii", "replace")
        if not _REASON_NAME.fullmatch(name):
            raise WireError("malformed", f"refusal reason {reason[:40]!r}")
        parts.append(bytes((len(name),)) + name + _COUNT.pack(_uint(count, "rejected", MAX_SEQ)))
    for m in batch:
        parts.append(_encode_tick(m))
    payload = b"".join(parts)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    return payload


def _encode_tick(m: DiagMessage) -> bytes:
    if len(m.visible_neighbours) > MAX_AGENT_ID:
        raise WireError("out_of_range", f"more than {MAX_AGENT_ID} neighbours")
    flags = (
        (_SLACK if m.slack_used else 0)
        | (_FALLBACK if m.fallback else 0)
        | (_OVERRIDE if m.overridden else 0)
    )
    return DIAG_TICK.pack(
        _uint(m.time_boot_ms, "time_boot_ms", MAX_TIME_BOOT_MS),
        _uint(m.seq, "seq", MAX_SEQ),
        _enum(_STATUSES, m.status, "status"),
        flags,
        _enum(SOLVER_STATUSES, m.solver_status, "solver_status"),
        _uint(m.active_constraints, "active_constraints", 0xFF),
        _code(m.tick_ms, "tick_ms", _US, MAX_DIAG_MS, 0.0),
        _code(m.solver_ms, "solver_ms", _US, MAX_DIAG_MS, 0.0),
        _uint(m.missed_deadlines, "missed_deadlines", MAX_SEQ),
        _finite(m.command[0], "u", MAX_INPUT),
        _finite(m.command[1], "u", MAX_INPUT),
        _code(m.setpoint[0], "sp", _CM, MAX_SPEED_MPS),
        _code(m.setpoint[1], "sp", _CM, MAX_SPEED_MPS),
        len(m.visible_neighbours),
    ) + bytes(_agent_id(k, "neighbours") for k in m.visible_neighbours)


def encode_diag(m: DiagMessage) -> bytes:
    """A diag payload of one tick (an agent sending every tick)."""
    return encode_diags((m,))


class _Reader:
    """Sequential reads of a payload; running out is "malformed", never struct.error."""

    def __init__(self, data: bytes, offset: int) -> None:
        self.data, self.offset = data, offset

    def take(self, layout: struct.Struct) -> tuple[Any, ...]:
        end = self.offset + layout.size
        if end > len(self.data):
            raise WireError("malformed", f"truncated at byte {self.offset} of {len(self.data)}")
        out = layout.unpack_from(self.data, self.offset)
        self.offset = end
        return out

    def raw(self, n: int) -> bytes:
        end = self.offset + n
        if end > len(self.data):
            raise WireError("malformed", f"truncated at byte {self.offset} of {len(self.data)}")
        out = self.data[self.offset : end]
        self.offset = end
        return out


def decode_diags(payload: bytes | bytearray | memoryview) -> tuple[DiagMessage, ...]:
    """Bytes -> the ticks of one diag payload, oldest first; WireError(reason) on anything not
    a valid diag."""
    r = _Reader(_binary(payload, DIAG_TAG), 0)
    (
        _, _, agent_id, ticks, interval_ms, overrides, slack, fallback, inaccurate, n_points,
        n_reasons,
    ) = r.take(DIAG_HEAD)  # fmt: skip
    _agent_id(agent_id)
    if ticks == 0:
        raise WireError("malformed", "a diag carries at least one tick")
    if n_reasons > _MAX_REASONS:
        raise WireError("out_of_range", f"{n_reasons} refusal reasons > {_MAX_REASONS}")
    predicted = tuple(
        (_value(x, "predicted", _CM, MAX_ABS_COORD_M), _value(y, "predicted", _CM, MAX_ABS_COORD_M))
        for x, y in (r.take(_POINT) for _ in range(n_points))
    )
    rejected: dict[str, int] = {}
    for _ in range(n_reasons):
        name = r.raw(r.raw(1)[0])
        if not _REASON_NAME.fullmatch(name):
            raise WireError("malformed", f"refusal reason {name[:40]!r}")
        if name.decode() in rejected:
            raise WireError("malformed", f"refusal reason {name.decode()!r} twice")
        rejected[name.decode()] = r.take(_COUNT)[0]
    out = []
    for i in range(ticks):
        (
            boot_ms, seq, status, flags, solver, active, tick_us, solve_us, missed, u_speed,
            u_heading, sp_east, sp_north, n_neighbours,
        ) = r.take(DIAG_TICK)  # fmt: skip
        _flags(flags, _SLACK | _FALLBACK | _OVERRIDE, "flags")
        neighbours = tuple(_agent_id(k, "neighbours") for k in r.raw(n_neighbours))
        out.append(
            DiagMessage(
                id=agent_id,
                seq=seq,
                time_boot_ms=boot_ms,
                status=_enum_value(_STATUSES, status, "status"),
                tick_ms=_value(tick_us, "tick_ms", _US, MAX_DIAG_MS, 0.0),
                solver_ms=_value(solve_us, "solver_ms", _US, MAX_DIAG_MS, 0.0),
                solver_status=_enum_value(SOLVER_STATUSES, solver, "solver_status"),
                slack_used=bool(flags & _SLACK),
                fallback=bool(flags & _FALLBACK),
                active_constraints=active,
                visible_neighbours=neighbours,
                predicted=predicted if i == ticks - 1 else (),
                missed_deadlines=missed,
                rejected=dict(rejected),
                command=(_finite(u_speed, "u", MAX_INPUT), _finite(u_heading, "u", MAX_INPUT)),
                setpoint=(
                    _value(sp_east, "sp", _CM, MAX_SPEED_MPS),
                    _value(sp_north, "sp", _CM, MAX_SPEED_MPS),
                ),
                safety_overrides=overrides,
                overridden=bool(flags & _OVERRIDE),
                slack_ticks=slack,
                fallback_ticks=fallback,
                inaccurate_ticks=inaccurate,
                interval_ms=interval_ms,
            )
        )
    if r.offset != len(r.data):
        raise WireError("malformed", f"{len(r.data) - r.offset} bytes after the last tick")
    return tuple(out)


def _finite(value: float, key: str, bound: float) -> float:
    """A float (sent, or read off the wire), refused if not finite or beyond +-bound."""
    value = float(value)
    if not math.isfinite(value):
        raise WireError("non_finite", f"{key!r} is not finite")
    if not -bound <= value <= bound:
        raise WireError("out_of_range", f"{key!r} = {value} outside [{-bound}, {bound}]")
    return value


def decode_diag(payload: bytes | bytearray | memoryview) -> DiagMessage:
    """The newest tick of a diag payload (the one with the predicted points)."""
    return decode_diags(payload)[-1]


# --- JSON: vehicle, mission, command -----------------------------------------------------------


def _dumps(kind: str, body: Mapping[str, Any]) -> bytes:
    # allow_nan=False: a bug that produced NaN fails here, at the sender, not at every receiver.
    return json.dumps(
        {"v": SCHEMA_VERSION, "kind": kind, **body}, separators=(",", ":"), allow_nan=False
    ).encode()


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
            "members": list(m.members),
        },
    )  # fmt: skip


def encode_command(m: CommandMessage) -> bytes:
    return _dumps("command", {"action": m.action, "target": m.target_id})


# --- JSON decoding -----------------------------------------------------------------------------


def _reject_constant(name: str) -> Any:
    raise WireError("non_finite", f"JSON constant {name} is not allowed")


def _json_float(text: str) -> float:
    # json reads 1e400 as inf: refused here, so no decoded field (params included) holds one.
    value = float(text)
    if not math.isfinite(value):
        raise WireError("non_finite", f"JSON number {text[:40]} is beyond a float")
    return value


def _json_int(text: str) -> int:
    # A 400-digit integer would pass json and then raise OverflowError, not WireError, wherever
    # it meets float() (a decoder's range check, the mission's parameters); the digits are
    # counted first, so a long one costs no conversion either.
    if len(text.lstrip("-")) > len(str(MAX_JSON_INT)) or abs(int(text)) > MAX_JSON_INT:
        raise WireError("out_of_range", f"JSON integer {text[:40]} beyond +-{MAX_JSON_INT}")
    return int(text)


def _load(payload: bytes | bytearray | memoryview, kind: str) -> dict[str, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        doc = json.loads(
            bytes(payload),
            parse_constant=_reject_constant,
            parse_float=_json_float,
            parse_int=_json_int,
        )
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
        {"mission_id", "target", "obstacles", "arrival_radius_m", "origin", "altitude_m", "params",
         "members"},
    )  # fmt: skip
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
    members = tuple(_int(k, "members", MIN_AGENT_ID, MAX_AGENT_ID)
                    for k in (f.array("members") if "members" in f.doc else ()))  # fmt: skip
    if len(set(members)) != len(members):
        raise WireError("malformed", "'members' lists an agent twice")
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
        members=members,
    )


def decode_command(payload: bytes | bytearray | memoryview) -> CommandMessage:
    f = _Fields(_load(payload, "command"), {"action", "target"})
    return CommandMessage(
        action=f.literal("action", get_args(CommandAction)),
        target_id=f.integer("target", 0, MAX_AGENT_ID),
    )
