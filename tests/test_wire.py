"""The bus wire schema: round trips at the wire's resolution, and refusal of everything that is
not a valid message (binary state and diag, JSON mission, command and vehicle)."""

from __future__ import annotations

import contextlib
import json
import math
import re
import struct
from dataclasses import replace
from typing import get_args

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.bus import wire
from agent.mavlink import modes
from tests.support.hostile import forge_state, schema3_diag, schema3_state
from tests.support.strategies import property_settings

STATE = wire.StateMessage(
    id=3, seq=42, time_boot_ms=123_456, x=512.25, y=-80.5, lat_deg=40.85, lon_deg=14.27,
    alt_m=20.0, speed=5.0, heading=1.2, vx=1.8, vy=4.66, status="guiding", mode="GUIDED",
    armed=True,
)  # fmt: skip
DIAG = wire.DiagMessage(
    id=1, seq=9, time_boot_ms=5, status="guiding", tick_ms=1.5, solver_ms=0.4,
    solver_status="solved", slack_used=True, fallback=False, active_constraints=2,
    visible_neighbours=(2, 3), predicted=((1.0, 2.0), (3.0, 4.5)), missed_deadlines=0,
    rejected={"replay": 3}, command=(0.5, -0.25), setpoint=(4.0, 1.5), safety_overrides=1,
    overridden=True, slack_ticks=4, fallback_ticks=1, inaccurate_ticks=2, interval_ms=1000,
)  # fmt: skip
MODE_TEXT = re.compile(r"[A-Z0-9_.?]{1,12}")
STATUSES: tuple[str, ...] = get_args(wire.AgentStatus)


def _doc(message: bytes) -> dict[str, object]:
    doc = json.loads(message)
    assert isinstance(doc, dict)
    return doc


def _raw(doc: dict[str, object]) -> bytes:
    return json.dumps(doc).encode()


def _command(action: str, target: int) -> bytes:
    return _raw({"v": wire.SCHEMA_VERSION, "kind": "command", "action": action, "target": target})


def _refused(decode: object, payload: bytes) -> wire.WireError:
    assert callable(decode)
    with pytest.raises(wire.WireError) as info:
        decode(payload)
    return info.value


def assert_valid_state(s: wire.StateMessage) -> None:
    """Everything a receiver relies on, whatever bytes the state came from."""
    assert wire.MIN_AGENT_ID <= s.id <= wire.MAX_AGENT_ID
    assert 0 <= s.seq <= wire.MAX_SEQ and 0 <= s.time_boot_ms <= wire.MAX_TIME_BOOT_MS
    for value, bound in (
        (s.x, wire.MAX_ABS_COORD_M), (s.y, wire.MAX_ABS_COORD_M), (s.lat_deg, 90.0),
        (s.lon_deg, 180.0), (s.alt_m, wire.MAX_ALT_M), (s.vx, wire.MAX_SPEED_MPS),
        (s.vy, wire.MAX_SPEED_MPS), (s.heading, math.pi + 1e-9),
    ):  # fmt: skip
        assert math.isfinite(value) and abs(value) <= bound
    assert 0.0 <= s.speed <= wire.MAX_SPEED_MPS
    assert s.status in STATUSES
    assert MODE_TEXT.fullmatch(s.mode) and isinstance(s.armed, bool)


# --- state: round trip and resolution ----------------------------------------------------------


def test_a_state_is_49_bytes_and_round_trips() -> None:
    payload = wire.encode_state(STATE)
    assert len(payload) == wire.STATE_SIZE == 49 <= 64
    assert payload[:2] == bytes((wire.STATE_TAG, wire.SCHEMA_VERSION))
    decoded = wire.decode_state(payload)
    assert decoded == wire.quantise_state(STATE)
    # Everything but the heading is a whole number of wire units here: it comes back as sent.
    assert replace(decoded, heading=STATE.heading) == STATE
    assert abs(decoded.heading - STATE.heading) <= 0.5 * math.pi / 32767
    assert len(wire.encode_state(replace(STATE, mode="GUIDED_NOGPS", armed=False))) == 49


def _states() -> st.SearchStrategy[wire.StateMessage]:
    def real(bound: float) -> st.SearchStrategy[float]:
        return st.floats(-bound, bound, allow_nan=False)

    return st.builds(
        wire.StateMessage,
        id=st.integers(wire.MIN_AGENT_ID, wire.MAX_AGENT_ID),
        seq=st.integers(0, wire.MAX_SEQ),
        time_boot_ms=st.integers(0, wire.MAX_TIME_BOOT_MS),
        x=real(wire.MAX_ABS_COORD_M),
        y=real(wire.MAX_ABS_COORD_M),
        lat_deg=real(90.0),
        lon_deg=real(180.0),
        alt_m=real(wire.MAX_ALT_M),
        speed=st.floats(0.0, wire.MAX_SPEED_MPS),
        heading=real(math.pi),
        vx=real(wire.MAX_SPEED_MPS),
        vy=real(wire.MAX_SPEED_MPS),
        status=st.sampled_from(STATUSES),
        mode=st.sampled_from(["GUIDED", "LOITER", "AUTO.LOITER", "?", "123456789", "x"]),
        armed=st.booleans(),
    )


@property_settings(max_examples=400)
@given(_states())
def test_a_state_comes_back_quantised_to_the_stated_resolution(m: wire.StateMessage) -> None:
    payload = wire.encode_state(m)
    decoded = wire.decode_state(payload)
    assert decoded == wire.quantise_state(m)
    assert wire.encode_state(decoded) == payload  # quantised once and for all
    half = 0.5 + 1e-9  # half a wire unit, with the float error of the scale
    for got, sent, unit in (
        (decoded.x, m.x, 0.01), (decoded.y, m.y, 0.01), (decoded.lat_deg, m.lat_deg, 1e-7),
        (decoded.lon_deg, m.lon_deg, 1e-7), (decoded.alt_m, m.alt_m, 1e-3),
        (decoded.speed, m.speed, 0.01), (decoded.vx, m.vx, 0.01), (decoded.vy, m.vy, 0.01),
        (decoded.heading, m.heading, math.pi / 32767),
    ):  # fmt: skip
        assert abs(got - sent) <= half * unit * (1 + 1e-9) + 1e-12 * abs(sent)
    assert (decoded.id, decoded.seq, decoded.time_boot_ms) == (m.id, m.seq, m.time_boot_ms)
    assert (decoded.status, decoded.armed) == (m.status, m.armed)
    assert decoded.mode == (m.mode if m.mode != "x" else wire.UNKNOWN_MODE)
    assert_valid_state(decoded)


def test_the_heading_spans_minus_pi_to_pi() -> None:
    for heading in (math.pi, -math.pi, math.pi + 1e-9, 0.0):
        decoded = wire.decode_state(wire.encode_state(replace(STATE, heading=heading)))
        assert abs(decoded.heading - heading) < 1e-4 and abs(decoded.heading) <= math.pi


def test_every_flight_mode_the_agent_names_crosses_the_wire() -> None:
    ardupilot, px4 = modes.Autopilot.ARDUPILOT, modes.Autopilot.PX4
    names = {modes.mode_label(ardupilot, number) for number in range(64)}  # names, or numbers
    names |= {modes.mode_label(px4, modes.custom_mode(px4, m)) for m in modes.FlightMode}
    names |= {wire.UNKNOWN_MODE, str(2**32 - 1), "AUTO.LOITER", "AUTO.RTL", "OFFBOARD", "POSCTL"}
    assert "GUIDED_NOGPS" in names and "BRAKE" in names and "HOLD" in names
    for name in sorted(names):
        assert wire.decode_state(wire.encode_state(replace(STATE, mode=name))).mode == name
    # The agent's label of a custom_mode no table knows is the number: it fits too.
    label = modes.mode_label(modes.Autopilot.PX4, 2**32 - 1)
    assert wire.decode_state(wire.encode_state(replace(STATE, mode=label))).mode == label


@pytest.mark.parametrize(
    "mode",
    ["\x1b[2J", "GUIDED\n", "", "X" * 13, "guided", "A-B"],
    ids=["ansi-escape", "newline", "empty", "long", "lower-case", "dash"],
)
def test_a_mode_the_wire_cannot_carry_goes_as_unknown_and_the_state_stands(mode: str) -> None:
    decoded = wire.decode_state(wire.encode_state(replace(STATE, mode=mode)))
    assert decoded == replace(wire.quantise_state(STATE), mode=wire.UNKNOWN_MODE)
    assert wire.sendable_mode(mode) == wire.UNKNOWN_MODE


@pytest.mark.parametrize(
    "words",
    [(64000, 0, 0, 0), (0, 0, 0, 0), (1600 * 7, 0, 1600 * 7, 0), (65535,) * 4],
    ids=["beyond-alphabet", "empty", "padding-inside", "all-ones"],
)
def test_a_mode_no_encoder_packs_is_unknown_but_the_state_stands(words: tuple[int, ...]) -> None:
    forged = forge_state(STATE, **{f"mode{i}": w for i, w in enumerate(words)})
    assert wire.decode_state(forged) == replace(wire.quantise_state(STATE), mode=wire.UNKNOWN_MODE)


# --- state: refusals ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"x": math.nan}, "non_finite"),
        ({"vy": math.inf}, "non_finite"),
        ({"x": 2e6}, "out_of_range"),
        ({"lat_deg": 91.0}, "out_of_range"),
        ({"speed": -0.1}, "out_of_range"),
        ({"speed": 201.0}, "out_of_range"),
        ({"heading": 4.0}, "out_of_range"),
        ({"id": 0}, "out_of_range"),
        ({"id": 251}, "out_of_range"),
        ({"seq": -1}, "out_of_range"),
        ({"seq": 2**32}, "out_of_range"),
        ({"time_boot_ms": 2**32}, "out_of_range"),
        ({"seq": 1.5}, "malformed"),
        ({"status": "flying"}, "out_of_range"),
    ],
)
def test_the_encoder_refuses_at_the_sender(change: dict[str, object], reason: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.encode_state(replace(STATE, **change))  # type: ignore[arg-type]
    assert info.value.reason == reason
    assert isinstance(info.value, ValueError)


def test_a_mismatched_agent_is_refused_naming_both_versions() -> None:
    old = _refused(wire.decode_state, schema3_state(STATE))
    assert old.reason == "version" and "JSON state of schema version 3" in str(old)
    assert f"binary state of schema version {wire.SCHEMA_VERSION}" in str(old)
    future = _refused(wire.decode_state, forge_state(STATE, version=wire.SCHEMA_VERSION + 1))
    assert future.reason == "version"
    assert str(future) == (
        f"version: schema version {wire.SCHEMA_VERSION + 1}, this build speaks "
        f"{wire.SCHEMA_VERSION}"
    )
    older_binary = forge_state(STATE, version=wire.SCHEMA_VERSION - 1)
    assert _refused(wire.decode_state, older_binary).reason == "version"
    assert _refused(wire.decode_state, b'{"kind":"state"}').reason == "version"  # no version
    diag = _refused(wire.decode_diag, schema3_diag(DIAG))
    assert diag.reason == "version" and "JSON diag of schema version 3" in str(diag)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "malformed"),
        (b"\xff\xfe\x00garbage", "malformed"),
        (b"[1, 2, 3]", "malformed"),
        (b"null", "malformed"),
        (bytes((wire.STATE_TAG,)), "malformed"),
        (bytes((wire.STATE_TAG, wire.SCHEMA_VERSION)), "malformed"),
        (wire.encode_state(STATE) + b"\x00", "malformed"),
        (b"\xa5" * (wire.MAX_PAYLOAD_BYTES + 1), "too_large"),
        (wire.encode_diag(DIAG), "wrong_kind"),
        (wire.encode_command(wire.CommandMessage("go")), "wrong_kind"),  # this schema's JSON
    ],
)
def test_state_refuses_garbage(payload: bytes, reason: str) -> None:
    assert _refused(wire.decode_state, payload).reason == reason


@pytest.mark.parametrize(
    ("codes", "reason"),
    [
        ({"id": 0}, "out_of_range"),
        ({"id": 251}, "out_of_range"),
        ({"status": len(STATUSES)}, "out_of_range"),
        ({"flags": 0x02}, "malformed"),
        ({"x": 10**8 + 1}, "out_of_range"),
        ({"y": -(2**31)}, "out_of_range"),
        ({"lat": 900_000_001}, "out_of_range"),
        ({"lon": -1_800_000_001}, "out_of_range"),
        ({"alt": 10**8 + 1}, "out_of_range"),
        ({"speed": 20_001}, "out_of_range"),
        ({"heading": -(2**15)}, "out_of_range"),
        ({"vx": 20_001}, "out_of_range"),
        ({"vy": -20_001}, "out_of_range"),
        ({"tag": 0x41}, "malformed"),
    ],
)
def test_state_refuses_codes_out_of_range(codes: dict[str, int], reason: str) -> None:
    assert _refused(wire.decode_state, forge_state(STATE, **codes)).reason == reason


def test_the_extreme_codes_in_range_decode() -> None:
    edge = forge_state(
        STATE, x=10**8, y=-(10**8), lat=-900_000_000, lon=1_800_000_000, alt=-(10**8),
        speed=20_000, heading=-32767, vx=-20_000, vy=20_000, seq=2**32 - 1,
        time_boot_ms=2**32 - 1, id=250, status=len(STATUSES) - 1,
    )  # fmt: skip
    decoded = wire.decode_state(edge)
    assert_valid_state(decoded)
    assert decoded.x == wire.MAX_ABS_COORD_M and decoded.status == "blocked"


def test_every_truncation_is_refused() -> None:
    for payload, decode in (
        (wire.encode_state(STATE), wire.decode_state),
        (wire.encode_diags([replace(DIAG, seq=9 + i) for i in range(3)]), wire.decode_diags),
    ):
        for cut in range(len(payload)):
            with pytest.raises(wire.WireError):
                decode(payload[:cut])


def test_every_bit_flip_of_a_state_is_refused_or_decodes_valid() -> None:
    payload = wire.encode_state(STATE)
    refused = 0
    for bit in range(8 * len(payload)):
        flipped = bytearray(payload)
        flipped[bit // 8] ^= 1 << (bit % 8)
        try:
            assert_valid_state(wire.decode_state(bytes(flipped)))
        except wire.WireError:
            refused += 1
    assert refused >= 16  # at least the tag and version bits


def test_random_bytes_never_raise_anything_but_wire_error() -> None:
    rng = np.random.default_rng(1)
    payload = bytearray(wire.encode_state(STATE))
    decoded = 0
    for _ in range(3000):
        mutated = bytearray(payload)
        for _ in range(int(rng.integers(1, 6))):
            mutated[int(rng.integers(0, len(mutated)))] = int(rng.integers(0, 256))
        try:
            assert_valid_state(wire.decode_state(bytes(mutated)))
            decoded += 1
        except wire.WireError:
            continue
    assert decoded > 0  # mutations of the values mostly stay valid states: none may crash
    for size in range(0, 120):
        for _ in range(5):
            with contextlib.suppress(wire.WireError):
                assert_valid_state(wire.decode_state(rng.bytes(size)))


# --- diag ---------------------------------------------------------------------------------------


def test_a_diag_of_one_tick_round_trips() -> None:
    payload = wire.encode_diag(DIAG)
    assert payload[:2] == bytes((wire.DIAG_TAG, wire.SCHEMA_VERSION))
    assert wire.decode_diag(payload) == DIAG
    assert wire.decode_diags(payload) == (DIAG,)
    assert len(payload) < len(schema3_diag(DIAG)) / 3


def _batch(ticks: int) -> list[wire.DiagMessage]:
    rng = np.random.default_rng(ticks)
    return [
        replace(
            DIAG,
            seq=100 + i,
            time_boot_ms=200 * i,
            status="guiding" if i % 3 else "blocked",
            tick_ms=float(rng.uniform(0, 50)),
            solver_ms=float(rng.uniform(0, 5)),
            solver_status=wire.SOLVER_STATUSES[i % 4],
            slack_used=bool(i % 2),
            fallback=i % 4 == 3,
            overridden=i % 5 == 0,
            active_constraints=i % 7,
            visible_neighbours=tuple(range(2, 2 + i % 9)),
            predicted=tuple(
                (float(rng.uniform(-1e3, 1e3)), float(rng.uniform(-1e3, 1e3))) for _ in range(10)
            ),
            missed_deadlines=i // 3,
            rejected={"replay": i, "malformed": 2 * i} if i % 2 else {},
            command=(float(rng.uniform(-3, 3)), float(rng.uniform(-1, 1))),
            setpoint=(float(rng.uniform(-10, 10)), float(rng.uniform(-10, 10))),
            safety_overrides=i // 5 + 1,
            slack_ticks=i,
            fallback_ticks=i // 4,
            inaccurate_ticks=i // 2,
        )
        for i in range(ticks)
    ]


@pytest.mark.parametrize("ticks", [1, 2, 5, 25, wire.MAX_DIAG_TICKS])
def test_a_batch_of_ticks_comes_back_as_quantise_diags_says(ticks: int) -> None:
    batch = _batch(ticks)
    payload = wire.encode_diags(batch)
    decoded = wire.decode_diags(payload)
    expected = wire.quantise_diags(batch)
    assert decoded == expected
    assert wire.encode_diags(decoded) == payload  # quantised once and for all
    newest = batch[-1]
    for got, sent in zip(decoded, batch, strict=True):
        assert abs(got.tick_ms - sent.tick_ms) <= 0.5e-3 + 1e-12
        assert abs(got.command[0] - sent.command[0]) <= 1e-6 * max(1.0, abs(sent.command[0]))
        assert (got.seq, got.time_boot_ms, got.status, got.visible_neighbours) == (
            sent.seq, sent.time_boot_ms, sent.status, sent.visible_neighbours,
        )  # fmt: skip
        assert (got.slack_used, got.fallback, got.overridden) == (
            sent.slack_used, sent.fallback, sent.overridden,
        )  # fmt: skip
        # What the payload carries once comes as of the newest tick.
        assert got.rejected == newest.rejected and got.slack_ticks == newest.slack_ticks
        assert got.predicted == (expected[-1].predicted if got is decoded[-1] else ())


def test_at_one_hertz_a_diag_is_far_smaller_than_schema_3s_five() -> None:
    batch = [replace(b, visible_neighbours=(2, 3, 4, 5, 6, 7)) for b in _batch(5)]
    binary = len(wire.encode_diags(batch))
    json_size = sum(len(schema3_diag(b)) for b in batch)
    assert binary < 400 and binary * 8 < json_size


@pytest.mark.parametrize(
    ("batch", "reason"),
    [
        ([], "out_of_range"),
        ([DIAG] * (wire.MAX_DIAG_TICKS + 1), "out_of_range"),
        ([DIAG, replace(DIAG, id=2)], "malformed"),
        ([replace(DIAG, solver_status="x")], "out_of_range"),
        ([replace(DIAG, command=(math.nan, 0.0))], "non_finite"),
        ([replace(DIAG, command=(0.0, 5e9))], "out_of_range"),
        ([replace(DIAG, setpoint=(0.0, 300.0))], "out_of_range"),
        ([replace(DIAG, tick_ms=-1.0)], "out_of_range"),
        ([replace(DIAG, active_constraints=256)], "out_of_range"),
        ([replace(DIAG, visible_neighbours=(0,))], "out_of_range"),
        ([replace(DIAG, rejected={"Bad Reason": 1})], "malformed"),
        ([replace(DIAG, predicted=((2e6, 0.0),))], "out_of_range"),
        ([replace(DIAG, predicted=((0.0, 0.0),) * 256)], "out_of_range"),
    ],
)
def test_the_diag_encoder_refuses_at_the_sender(batch: list[wire.DiagMessage], reason: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.encode_diags(batch)
    assert info.value.reason == reason


def _diag_payload(**head: int) -> bytearray:
    """DIAG's payload with header fields replaced (names of the header's layout)."""
    payload = bytearray(wire.encode_diag(DIAG))
    names = ("tag", "version", "id", "ticks", "interval_ms", "safety_overrides", "slack_ticks",
             "fallback_ticks", "inaccurate_ticks", "points", "reasons")  # fmt: skip
    fields = dict(zip(names, wire.DIAG_HEAD.unpack_from(payload), strict=True))
    fields.update(head)
    wire.DIAG_HEAD.pack_into(payload, 0, *fields.values())
    return payload


def _tick_offset() -> int:
    """Where DIAG's one tick record starts."""
    reasons = sum(1 + len(k) + 4 for k in DIAG.rejected)
    return wire.DIAG_HEAD.size + 8 * len(DIAG.predicted) + reasons


def _patched_tick(fmt: str, at: int, value: object) -> bytes:
    payload = bytearray(wire.encode_diag(DIAG))
    struct.pack_into(fmt, payload, _tick_offset() + at, value)
    return bytes(payload)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (bytes(_diag_payload(version=wire.SCHEMA_VERSION + 1)), "version"),
        (bytes(_diag_payload(id=0)), "out_of_range"),
        (bytes(_diag_payload(ticks=0)), "malformed"),
        (bytes(_diag_payload(ticks=2)), "malformed"),  # a tick promised, not there
        (bytes(_diag_payload(points=0)), "malformed"),  # its points read as reasons
        (bytes(_diag_payload(reasons=65)), "out_of_range"),
        (wire.encode_diag(DIAG) + b"\x00", "malformed"),
        (wire.encode_state(STATE), "wrong_kind"),
        (_patched_tick("<B", 8, len(STATUSES)), "out_of_range"),  # status
        (_patched_tick("<B", 9, 0x08), "malformed"),  # a reserved flag
        (_patched_tick("<B", 10, 4), "out_of_range"),  # solver status
        (_patched_tick("<f", 24, math.nan), "non_finite"),  # u_V
        (_patched_tick("<f", 28, -math.inf), "non_finite"),  # u_psi
        (_patched_tick("<f", 24, 2e3), "out_of_range"),
        (_patched_tick("<h", 32, 20_001), "out_of_range"),  # setpoint east
        (_patched_tick("<B", 37, 251), "out_of_range"),  # a neighbour id
        (_patched_tick("<B", 36, 3), "malformed"),  # more neighbours than bytes
    ],
)
def test_diag_refuses_what_no_encoder_sends(payload: bytes, reason: str) -> None:
    assert _refused(wire.decode_diags, payload).reason == reason


def test_diag_refuses_bad_refusal_reasons() -> None:
    payload = bytearray(wire.encode_diag(replace(DIAG, rejected={"replay": 3, "replaz": 1})))
    start = wire.DIAG_HEAD.size + 8 * len(DIAG.predicted)
    twice = bytes(payload).replace(b"replaz", b"replay", 1)
    assert _refused(wire.decode_diags, twice).reason == "malformed"
    payload[start + 1] = ord("R")  # upper case: not a reason this schema names
    assert _refused(wire.decode_diags, bytes(payload)).reason == "malformed"


def test_every_bit_flip_of_a_diag_is_refused_or_decodes_valid() -> None:
    payload = wire.encode_diags(_batch(3))
    for bit in range(8 * len(payload)):
        flipped = bytearray(payload)
        flipped[bit // 8] ^= 1 << (bit % 8)
        try:
            ticks = wire.decode_diags(bytes(flipped))
        except wire.WireError:
            continue
        for d in ticks:
            assert all(math.isfinite(v) and abs(v) <= wire.MAX_INPUT for v in d.command)
            assert 0.0 <= d.tick_ms <= wire.MAX_DIAG_MS and d.solver_status in wire.SOLVER_STATUSES
            assert all(wire.MIN_AGENT_ID <= k <= wire.MAX_AGENT_ID for k in d.visible_neighbours)
    rng = np.random.default_rng(2)
    for _ in range(2000):
        mutated = bytearray(payload)
        for _ in range(int(rng.integers(1, 6))):
            mutated[int(rng.integers(0, len(mutated)))] = int(rng.integers(0, 256))
        with contextlib.suppress(wire.WireError):
            wire.decode_diags(bytes(mutated))


# --- JSON: mission, command, vehicle -----------------------------------------------------------


def test_mission_and_command_round_trip() -> None:
    mission = wire.MissionMessage(
        mission_id="s1_n3", target=(500.0, 900.0), obstacles=((480.0, 350.0, 40.0),),
        arrival_radius_m=30.0, origin=(40.85, 14.27, 0.0), altitude_m=20.0,
        params={"k_target": 0.1}, members=(1, 2, 3),
    )  # fmt: skip
    assert wire.decode_mission(wire.encode_mission(mission)) == mission
    assert _doc(wire.encode_mission(mission))["v"] == wire.SCHEMA_VERSION
    actions: tuple[wire.CommandAction, ...] = ("go", "abort", "hold")
    for action in actions:
        command = wire.CommandMessage(action, 2)
        assert wire.decode_command(wire.encode_command(command)) == command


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
        (b'{"kind": "command"}', "malformed"),
        (b'{"v": "1", "kind": "command"}', "malformed"),
        (b'{"v": 3, "kind": "command", "action": "go", "target": 0}', "version"),
        (f'{{"v": {wire.SCHEMA_VERSION}, "kind": "mission"}}'.encode(), "wrong_kind"),
        (b'{"v": %d, "kind": "command", "target": NaN}' % wire.SCHEMA_VERSION, "non_finite"),
        (wire.encode_state(STATE), "malformed"),  # binary: not JSON
    ],
)
def test_command_refuses_garbage(payload: bytes, reason: str) -> None:
    assert _refused(wire.decode_command, payload).reason == reason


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
        {**good, "extra": 1},
        {**good, "members": [1, 1]},
        {**good, "members": [0]},
        {**good, "members": [251]},
        {**good, "members": ["1"]},
        {**good, "members": 3},
    ):
        with pytest.raises(wire.WireError):
            wire.decode_mission(_raw(bad))
    # A mission of a GCS from before the members were told waits for no one.
    del good["members"]
    assert wire.decode_mission(_raw(good)).members == ()
    with pytest.raises(wire.WireError):
        wire.decode_command(_command("selfdestruct", 0))
    with pytest.raises(wire.WireError):
        wire.decode_command(_command("abort", 999))


@pytest.mark.parametrize(
    ("number", "reason"),
    [
        ("1" + "0" * 400, "out_of_range"),  # was OverflowError out of the decoder
        ("-" + "9" * 17, "out_of_range"),
        (str(wire.MAX_JSON_INT + 1), "out_of_range"),
        ("9" * 5000, "out_of_range"),  # beyond Python's own 4300-digit limit
        ("1e400", "non_finite"),  # json reads it as inf
        ("-1e309", "non_finite"),
    ],
)
def test_a_json_number_beyond_a_float_is_refused_where_it_stands(number: str, reason: str) -> None:
    """Found by the fuzz campaign (benchmarks/bench_fuzz.py): a 400-digit integer in a vehicle
    model's field raised OverflowError out of `decode_vehicle`, through the GCS's vehicle ring
    into its live loop; in a mission's parameters it passed the decoder and raised OverflowError
    in `MissionSpec.from_wire`, which the agent waiting for its mission does not catch; 1e400
    became inf inside the parameters. Now any such number is refused, in any field."""
    vehicle = _doc(
        wire.encode_vehicle(wire.VehicleMessage(1, "autopilot", {}, 2.5, 5.0, 30.0, 10.0, 0.5))
    )
    text = json.dumps({**vehicle, "jerk": "N"}).replace('"N"', number).encode()
    assert _refused(wire.decode_vehicle, text).reason == reason
    mission = _doc(
        wire.encode_mission(
            wire.MissionMessage("m", (1.0, 2.0), (), 30.0, (40.0, 14.0, 0.0), 20.0, {"k": 1.0})
        )
    )
    for where in ("params", "target"):
        body = {**mission, where: {"k": "N"} if where == "params" else [1.0, "N"]}
        text = json.dumps(body).replace('"N"', number).encode()
        assert _refused(wire.decode_mission, text).reason == reason
    assert wire.decode_command(_command("go", 0)).target_id == 0  # small integers still pass
    edge = json.dumps({**mission, "params": {"k": wire.MAX_JSON_INT, "j": 1e308}}).encode()
    assert wire.decode_mission(edge).params == {"k": wire.MAX_JSON_INT, "j": 1e308}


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
