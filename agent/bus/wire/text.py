"""The JSON codec of the rare messages: vehicle, mission and command (see `agent.bus.wire`)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, get_args

from agent.bus.wire.schema import (
    _PARAM_NAME,
    MAX_ABS_COORD_M,
    MAX_AGENT_ID,
    MAX_ALT_M,
    MAX_JSON_INT,
    MAX_LIST,
    MAX_PAYLOAD_BYTES,
    MAX_SPEED_MPS,
    MIN_AGENT_ID,
    SCHEMA_VERSION,
    CommandAction,
    CommandMessage,
    MissionMessage,
    VehicleMessage,
    WireError,
)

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
