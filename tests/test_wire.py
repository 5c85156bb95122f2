"""The bus wire schema: round trips, and refusal of everything that is not a valid message."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from agent.bus import wire

STATE = wire.StateMessage(
    id=3, seq=42, time_boot_ms=123_456, x=512.25, y=-80.5, lat_deg=40.85, lon_deg=14.27,
    alt_m=20.0, speed=5.0, heading=1.2, vx=1.8, vy=4.66, status="guiding", mode="GUIDED",
    armed=True,
)  # fmt: skip


def _doc(message: bytes) -> dict[str, object]:
    doc = json.loads(message)
    assert isinstance(doc, dict)
    return doc


def _raw(doc: dict[str, object]) -> bytes:
    return json.dumps(doc).encode()


def _command(action: str, target: int) -> bytes:
    return _raw({"v": wire.SCHEMA_VERSION, "kind": "command", "action": action, "target": target})


def test_state_round_trip() -> None:
    assert wire.decode_state(wire.encode_state(STATE)) == STATE


def test_state_round_trip_random_values() -> None:
    rng = np.random.default_rng(7)
    for seq in range(200):
        state = replace(
            STATE,
            seq=seq,
            x=float(rng.uniform(-1e5, 1e5)),
            y=float(rng.uniform(-1e5, 1e5)),
            heading=float(rng.uniform(-math.pi, math.pi)),
            speed=float(rng.uniform(0, 20)),
        )
        assert wire.decode_state(wire.encode_state(state)) == state


def test_diag_mission_command_round_trip() -> None:
    diag = wire.DiagMessage(
        id=1, seq=9, time_boot_ms=5, status="guiding", tick_ms=1.5, solver_ms=0.4,
        solver_status="solved", slack_used=True, fallback=False, active_constraints=2,
        visible_neighbours=(2, 3), predicted=((1.0, 2.0), (3.0, 4.5)), missed_deadlines=0,
        rejected={"replay": 3}, command=(0.5, -0.25), setpoint=(4.0, 1.5),
    )  # fmt: skip
    assert wire.decode_diag(wire.encode_diag(diag)) == diag
    wild = wire.encode_diag(diag).replace(b'"u":[0.5,-0.25]', b'"u":[5e9,0]')
    with pytest.raises(wire.WireError, match="out_of_range"):
        wire.decode_diag(wild)
    mission = wire.MissionMessage(
        mission_id="s1_n3", target=(500.0, 900.0), obstacles=((480.0, 350.0, 40.0),),
        arrival_radius_m=30.0, origin=(40.85, 14.27, 0.0), altitude_m=20.0,
        params={"k_target": 0.1},
    )  # fmt: skip
    assert wire.decode_mission(wire.encode_mission(mission)) == mission
    actions: tuple[wire.CommandAction, ...] = ("go", "abort", "hold")
    for action in actions:
        command = wire.CommandMessage(action, 2)
        assert wire.decode_command(wire.encode_command(command)) == command


@pytest.mark.parametrize(
    "mode", ["\x1b[2J", "GUIDED\n", "", "X" * 33], ids=["ansi-escape", "newline", "empty", "long"]
)
def test_a_mode_the_terminal_should_not_print_is_unknown_but_the_state_stands(mode: str) -> None:
    doc = _doc(wire.encode_state(STATE))
    doc["mode"] = mode
    decoded = wire.decode_state(_raw(doc))
    assert decoded.mode == wire.UNKNOWN_MODE
    assert decoded == replace(STATE, mode=wire.UNKNOWN_MODE)  # position and the rest kept


def test_state_refuses_mode_and_armed_of_the_wrong_type() -> None:
    for field, value in (("armed", 1), ("armed", "yes"), ("mode", 4), ("mode", "x" * 5000)):
        doc = _doc(wire.encode_state(STATE))
        doc[field] = value
        with pytest.raises(wire.WireError, match="malformed"):
            wire.decode_state(_raw(doc))


def test_encoder_refuses_nan_at_the_sender() -> None:
    with pytest.raises(ValueError):
        wire.encode_state(replace(STATE, x=math.nan))


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "malformed"),
        (b"\xff\xfe\x00garbage", "malformed"),
        (b"{", "malformed"),
        (b"[1, 2, 3]", "malformed"),
        (b"null", "malformed"),
        (b"[" * 100_000 + b"]" * 100_000, "too_large"),
        (b"[" * 20_000 + b"]" * 20_000, "malformed"),
        (b'{"kind": "state"}', "malformed"),
        (b'{"v": "1", "kind": "state"}', "malformed"),
        (b'{"v": 99, "kind": "state"}', "version"),
        (f'{{"v": {wire.SCHEMA_VERSION}, "kind": "diag"}}'.encode(), "wrong_kind"),
    ],
)
def test_state_refuses_garbage(payload: bytes, reason: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.decode_state(payload)
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("x", "NaN", "non_finite"),
        ("y", "Infinity", "non_finite"),
        ("V", "-Infinity", "non_finite"),
        ("x", "1e999", "non_finite"),
        ("x", "2e6", "out_of_range"),
        ("id", "0", "out_of_range"),
        ("id", "251", "out_of_range"),
        ("id", "3.0", "malformed"),
        ("id", "true", "malformed"),
        ("seq", "-1", "out_of_range"),
        ("lat", "91", "out_of_range"),
        ("lon", "-181", "out_of_range"),
        ("psi", "4", "out_of_range"),
        ("V", "-1", "out_of_range"),
        ("x", '"12"', "malformed"),
        ("status", '"flying"', "out_of_range"),
        ("t", "4294967296", "out_of_range"),
    ],
)
def test_state_refuses_bad_fields(field: str, value: str, reason: str) -> None:
    text = wire.encode_state(STATE).decode()
    doc = _doc(wire.encode_state(STATE))
    old = json.dumps(doc[field], separators=(",", ":"))
    mutated = text.replace(f'"{field}":{old}', f'"{field}":{value}', 1)
    assert mutated != text
    with pytest.raises(wire.WireError) as info:
        wire.decode_state(mutated.encode())
    assert info.value.reason == reason


def test_state_refuses_missing_and_unknown_fields() -> None:
    doc = _doc(wire.encode_state(STATE))
    for key in list(doc):
        if key in ("v", "kind"):
            continue
        partial = {k: v for k, v in doc.items() if k != key}
        with pytest.raises(wire.WireError):
            wire.decode_state(_raw(partial))
    with pytest.raises(wire.WireError) as info:
        wire.decode_state(_raw({**doc, "extra": 1}))
    assert info.value.reason == "malformed"


def test_truncated_payloads_never_decode() -> None:
    payload = wire.encode_state(STATE)
    for cut in range(len(payload)):
        with pytest.raises(wire.WireError):
            wire.decode_state(payload[:cut])


def test_random_bytes_never_raise_anything_but_wire_error() -> None:
    rng = np.random.default_rng(1)
    payload = bytearray(wire.encode_state(STATE))
    for _ in range(2000):
        mutated = bytearray(payload)
        for _ in range(int(rng.integers(1, 4))):
            mutated[int(rng.integers(0, len(mutated)))] = int(rng.integers(0, 256))
        try:
            state = wire.decode_state(bytes(mutated))
        except wire.WireError:
            continue
        assert math.isfinite(state.x) and math.isfinite(state.y)


def test_mission_and_command_refusals() -> None:
    good = _doc(
        wire.encode_mission(
            wire.MissionMessage("m", (1.0, 2.0), ((0.0, 0.0, 5.0),), 30.0, (40.0, 14.0, 0.0), 20.0)
        )
    )
    for bad in (
        {**good, "obstacles": [[0.0, 0.0, -1.0]]},
        {**good, "origin": [95.0, 0.0, 0.0]},
        {**good, "target": [1.0]},
        {**good, "params": []},
        {**good, "altitude_m": 0.0},
    ):
        with pytest.raises(wire.WireError):
            wire.decode_mission(_raw(bad))
    with pytest.raises(wire.WireError):
        wire.decode_command(_command("selfdestruct", 0))
    with pytest.raises(wire.WireError):
        wire.decode_command(_command("abort", 999))


def test_keys() -> None:
    assert wire.state_key("alpha", 7) == "meshswarm/alpha/uav/7/state"
    assert wire.agent_id_of_state_key("meshswarm/alpha/uav/7/state") == 7
    assert wire.agent_id_of_state_key("meshswarm/alpha/uav/x/state") is None
    assert wire.agent_id_of_state_key("meshswarm/alpha/uav/7/diag") is None
    with pytest.raises(ValueError):
        wire.check_swarm_name("a/b")
    with pytest.raises(ValueError):
        wire.check_swarm_name("*")
    with pytest.raises(ValueError):  # "$" alone would let a trailing newline through
        wire.check_swarm_name("alpha\n")
    assert wire.agent_id_of_state_key("meshswarm/alpha/uav/7/state\n") is None


VEHICLE = wire.VehicleMessage(
    3, "ArduCopter parameters", {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0}, 2.5, 5.0, 30.0, 10.0,
    0.7,
)


def test_vehicle_round_trip_and_refusals() -> None:
    assert wire.decode_vehicle(wire.encode_vehicle(VEHICLE)) == VEHICLE
    good = json.loads(wire.encode_vehicle(VEHICLE))
    for field, value, reason in (
        ("read", {"bad name!": 1.0}, "malformed"),
        ("read", {f"P{k}": 1.0 for k in range(17)}, "malformed"),
        ("read", {"WPNAV_ACCEL": "fast"}, None),
        ("accel", -1.0, None),
        ("lean_deg", 95.0, None),
        ("lag", float("inf"), None),
        ("id", 0, None),
    ):
        doc = {**good, field: value}
        payload = json.dumps(doc).encode()
        with pytest.raises(wire.WireError) as err:
            wire.decode_vehicle(payload)
        if reason is not None:
            assert err.value.reason == reason
    with pytest.raises(wire.WireError):
        wire.decode_vehicle(json.dumps({**good, "extra": 1}).encode())
    assert wire.vehicle_key("s", 3) == "meshswarm/s/uav/3/vehicle"
