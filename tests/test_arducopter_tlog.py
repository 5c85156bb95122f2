"""The agent's telemetry parsing and state estimation over MAVLink recorded from the real firmware.

`/work/shared/arducopter/swarm_s1n3_stock/ap1.tlog` .. `ap3.tlog` (in CI: `shared/` beside the
repository) are each vehicle's raw MAVLink 2 telemetry from ArduCopter 4.7 SITL during a
three-vehicle s1_n3 flight (system ids 1-3): preflight, arming, take-off in GUIDED, the guided
flight and the hold, at the firmware's default stream rates, with its own STATUSTEXTs.

Each stream is replayed byte for byte, one packet per datagram, over a real loopback UDP socket
to a real `MavlinkLink`, and what the link makes of it (heartbeat, modes, arming, fixes, counters,
the STATUSTEXT log) is checked against what the file itself says, decoded independently here with
pymavlink's generated dialect (not mavutil, whose file reader switches module globals and the
MAVLINK20 environment variable on the first MAVLink 2 packet). A pure test runs `position_fix` and
`own_state` over every GLOBAL_POSITION_INT of the three files: the track agrees with the reported
velocities, and the vehicles never came closer than the run's summary says.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import socket
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from agent import frames
from agent.mavlink.codec import Message, dialect
from agent.mavlink.link import Heartbeat, MavlinkLink
from agent.mavlink.messages import AUTOPILOT_COMPONENT_ID, OwnState, own_state, position_fix
from agent.mavlink.modes import Autopilot, mode_label
from agent.scenario import Scenario, initial_states

DATA = Path(__file__).resolve().parents[2] / "shared" / "arducopter" / "swarm_s1n3_stock"
VEHICLES = (1, 2, 3)
AGENT_SYSTEM = 240
BATCH_MAX = 40
"""Packets sent before the link must have consumed them (a batch also ends at every fix)."""
BATCH_DEADLINE_S = 5.0
"""Wall time one batch may take to arrive through the loopback socket."""
SPEED_LIMIT_MPS = 10.0
"""Horizontal speed no fix may exceed (the vehicle model's top speed; the flight cruises at 5)."""
CLIMB_LIMIT_MPS = 5.0
"""Vertical speed no fix may exceed (ArduCopter's stock climb rate is 2.5 m/s)."""
ALTITUDE_TOLERANCE_M = 1.0
"""Height error allowed about the mission altitude once the take-off reached it."""
GROUND_TOLERANCE_M = 0.5
"""Height above the (sea-level) mission origin allowed while disarmed on the ground."""
START_TOLERANCE_M = 1.0
"""Distance allowed between a vehicle's preflight fix and its sampled start position."""
DISPLACEMENT_TOLERANCE_M = 0.25
"""Error allowed between a step of the track and the mean reported velocity times the step."""
SEPARATION_TOLERANCE_M = 0.5
"""How much closer than the summary's minimum the recorded tracks may come: their boot clocks
differ by tens of milliseconds, and the summary sampled other instants."""
GRID_MS = 20
"""Common vehicle-time grid the three tracks are interpolated onto for their separations."""


# --- the recording, decoded independently of the link ---------------------------------------


@dataclass(frozen=True)
class Packet:
    raw: bytes
    msg: Message


@dataclass(frozen=True)
class Recording:
    vehicle: int
    packets: tuple[Packet, ...]
    truncated_tail: int
    """Bytes of a last packet cut short by the end of the recording (not replayed)."""

    def of(self, kind: str, component: int | None = AUTOPILOT_COMPONENT_ID) -> list[Message]:
        return [
            p.msg
            for p in self.packets
            if p.msg.get_type() == kind
            and (component is None or p.msg.get_srcComponent() == component)
        ]


def _data_dir() -> Path:
    if not (DATA / "summary.json").is_file():
        pytest.skip(f"the recorded ArduCopter data is not at {DATA} (shared/ beside the repo)")
    return DATA


def _v2_packet_size(head: bytes) -> int:
    """Bytes of the MAVLink 2 packet a header starts (10 header, payload, 2 CRC, 13 signature);
    a header cut before its flags counts as unsigned."""
    signed = len(head) > 2 and head[2] & 0x01
    return 10 + (head[1] if len(head) > 1 else 0) + 2 + (13 if signed else 0)


_RECORDINGS: dict[int, Recording] = {}


def recording(vehicle: int) -> Recording:
    """Every packet of `ap<vehicle>.tlog`, framed and decoded with the generated MAVLink 2
    dialect; the packets must tile the file exactly and all decode."""
    if vehicle not in _RECORDINGS:
        raw = (_data_dir() / f"ap{vehicle}.tlog").read_bytes()
        parser = dialect.MAVLink(None)
        msgs = parser.parse_buffer(raw) or []
        bad = [m for m in msgs if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNK")]
        assert not bad, f"ap{vehicle}.tlog: {len(bad)} undecodable packets, e.g. {bad[0]}"
        packets = tuple(Packet(bytes(m.get_msgbuf()), m) for m in msgs)
        framed = b"".join(p.raw for p in packets)
        assert raw.startswith(framed), f"ap{vehicle}.tlog: bytes between packets"
        # The recording was stopped mid-packet in two of the files: what is left must be the
        # start of one MAVLink 2 packet (STX, then a length the rest falls short of).
        tail = raw[len(framed) :]
        assert not tail or (tail[0] == 0xFD and len(tail) < _v2_packet_size(tail)), tail.hex()
        _RECORDINGS[vehicle] = Recording(vehicle, packets, len(tail))
    return _RECORDINGS[vehicle]


def summary() -> dict[str, Any]:
    runs = json.loads((_data_dir() / "summary.json").read_text(encoding="utf-8"))["runs"]
    assert runs and runs[0]["scenario"] == "s1_n3", "summary.json is not of the s1_n3 run"
    run: dict[str, Any] = runs[0]
    return run


def origin_of(scenario: Scenario) -> frames.GeoPoint:
    return frames.GeoPoint(*scenario.geo.origin)


def rate_hz(times_ms: Sequence[int]) -> float:
    """Messages per vehicle second over a run of time_boot_ms stamps."""
    assert len(times_ms) >= 2
    return (len(times_ms) - 1) / ((times_ms[-1] - times_ms[0]) * 1e-3)


def dedup(values: Sequence[Any]) -> list[Any]:
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


def autopilot_heartbeats(rec: Recording) -> list[Message]:
    return [m for m in rec.of("HEARTBEAT") if m.type != dialect.MAV_TYPE_GCS]


def statustexts(rec: Recording) -> list[str]:
    return [str(m.text).strip() for m in rec.of("STATUSTEXT")]


def mission_region(scenario: Scenario) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max): the box around the start disc, the target's arrival disc
    and the obstacles, grown by the swarm's desired spacing."""
    swarm = scenario.swarm
    assert swarm.start is not None and swarm.start_radius_m is not None
    discs = [
        (*swarm.start, swarm.start_radius_m),
        (*scenario.target, scenario.arrival_radius_m),
        *((*o.center, o.radius) for o in scenario.obstacles),
    ]
    grow = scenario.params.desired_distance_m
    return (
        min(x - r for x, _, r in discs) - grow,
        max(x + r for x, _, r in discs) + grow,
        min(y - r for _, y, r in discs) - grow,
        max(y + r for _, y, r in discs) + grow,
    )


# --- the replay through a real link ----------------------------------------------------------


@dataclass
class Observed:
    """What the link showed after each batch."""

    heartbeats: list[Heartbeat]
    fixes: list[OwnState]
    fix_points: list[frames.GeoPoint]
    fix_armed: list[bool]
    """The link's armed state when each fix was seen."""
    returned: int


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


@contextlib.contextmanager
def opened_link(vehicle: int) -> Iterator[tuple[MavlinkLink, socket.socket, tuple[str, int]]]:
    port = _free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", vehicle, AGENT_SYSTEM)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        yield link, sender, ("127.0.0.1", port)
    finally:
        sender.close()
        link.close()


def batches(packets: Sequence[Packet]) -> Iterator[Sequence[Packet]]:
    """Runs of packets ending at each GLOBAL_POSITION_INT (or at BATCH_MAX packets)."""
    start = 0
    for i, p in enumerate(packets):
        if p.msg.get_type() == "GLOBAL_POSITION_INT" or i + 1 - start == BATCH_MAX:
            yield packets[start : i + 1]
            start = i + 1
    if start < len(packets):
        yield packets[start:]


def consumed(link: MavlinkLink) -> int:
    c = link.counters
    return c["messages"] + c["bad"] + c["other_system"]


def replay(
    link: MavlinkLink,
    sender: socket.socket,
    address: tuple[str, int],
    rec: Recording,
    origin: frames.GeoPoint,
) -> Observed:
    seen = Observed([], [], [], [], 0)
    sent = 0
    for batch in batches(rec.packets):
        for p in batch:
            sender.sendto(p.raw, address)
        sent += len(batch)
        deadline = time.monotonic() + BATCH_DEADLINE_S
        while consumed(link) < sent:
            assert time.monotonic() < deadline, (
                f"vehicle {rec.vehicle}: the link consumed {consumed(link)} of {sent} packets "
                f"within {BATCH_DEADLINE_S} s"
            )
            seen.returned += len(link.poll(0.05))
        if link.heartbeat is not None:
            seen.heartbeats.append(link.heartbeat)
        fix = link.fix
        if fix is not None and (not seen.fixes or fix.time_boot_ms != seen.fixes[-1].time_boot_ms):
            seen.fixes.append(own_state(fix, link.yaw, origin))
            seen.fix_points.append(fix.point)
            seen.fix_armed.append(link.heartbeat is not None and link.heartbeat.armed)
    return seen


@pytest.mark.parametrize("vehicle", VEHICLES)
def test_link_over_recorded_arducopter_stream(
    vehicle: int, s1_n3: Scenario, caplog: pytest.LogCaptureFixture
) -> None:
    rec = recording(vehicle)
    run = summary()
    origin = origin_of(s1_n3)
    caplog.set_level(logging.INFO, logger="agent.mavlink.link")
    with opened_link(vehicle) as (link, sender, address):
        seen = replay(link, sender, address, rec, origin)
        counters = Counter(link.counters)
        yaw = link.yaw

    # Counters: every packet is this vehicle's, none bad, all returned by poll.
    assert counters["bad"] == 0, counters
    assert counters["other_system"] == 0, counters
    assert counters["messages"] == len(rec.packets) == seen.returned, counters
    assert yaw is not None and math.isfinite(yaw)

    # Heartbeat: ArduPilot; the modes and the arming the autopilot's heartbeats report.
    beats = autopilot_heartbeats(rec)
    assert beats, "the recording holds no autopilot heartbeat"
    assert all(hb.autopilot is Autopilot.ARDUPILOT for hb in seen.heartbeats)
    assert all(int(m.autopilot) == dialect.MAV_AUTOPILOT_ARDUPILOTMEGA for m in beats)
    file_modes = dedup([int(m.custom_mode) for m in beats])
    link_modes = dedup([hb.custom_mode for hb in seen.heartbeats])
    assert link_modes == file_modes
    labels = [mode_label(Autopilot.ARDUPILOT, m) for m in link_modes]
    assert labels == [mavutil.mode_mapping_acm[m] for m in file_modes]
    assert "GUIDED" in labels, labels
    file_armed = dedup([bool(m.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED) for m in beats])
    assert file_armed == [False, True]
    assert dedup([hb.armed for hb in seen.heartbeats]) == file_armed
    first_armed = next(hb for hb in seen.heartbeats if hb.armed)
    assert mode_label(Autopilot.ARDUPILOT, first_armed.custom_mode) == "GUIDED"

    # Fixes: every usable GLOBAL_POSITION_INT of the file, in order, in the mission region.
    gpis = rec.of("GLOBAL_POSITION_INT")
    usable = [m for m in gpis if (m.lat, m.lon) != (0, 0)]
    assert [s.time_boot_ms for s in seen.fixes] == [int(m.time_boot_ms) for m in usable]
    for point, m in zip(seen.fix_points, usable, strict=True):
        assert point.lat_deg == pytest.approx(m.lat * 1e-7, abs=1e-9)
        assert point.lon_deg == pytest.approx(m.lon * 1e-7, abs=1e-9)
    times = [s.time_boot_ms for s in seen.fixes]
    assert all(b > a for a, b in itertools.pairwise(times)), "time_boot_ms not increasing"
    x_min, x_max, y_min, y_max = mission_region(s1_n3)
    outside = [s for s in seen.fixes if not (x_min <= s.x <= x_max and y_min <= s.y <= y_max)]
    assert not outside, f"{len(outside)} fixes outside the mission region, e.g. {outside[0]}"
    start = initial_states(s1_n3, int(run["seed"]))[vehicle - 1]
    first = seen.fixes[0]
    assert math.dist((first.x, first.y), (start[0], start[1])) < START_TOLERANCE_M, first
    last = seen.fixes[-1]
    reach = s1_n3.arrival_radius_m + s1_n3.params.desired_distance_m
    assert math.dist((last.x, last.y), s1_n3.target) < reach, last
    assert max(s.speed for s in seen.fixes) <= SPEED_LIMIT_MPS
    assert max(abs(m.vz) * 0.01 for m in usable) <= CLIMB_LIMIT_MPS

    # Heights: on the ground while disarmed, about the mission altitude once climbed to it.
    ground = [s for s, armed in zip(seen.fixes, seen.fix_armed, strict=True) if not armed]
    assert ground, "no fix before arming"
    assert all(abs(s.up) < GROUND_TOLERANCE_M for s in ground), max(s.up for s in ground)
    altitude = s1_n3.geo.altitude_m
    climbed = next(i for i, s in enumerate(seen.fixes) if s.up >= altitude - ALTITUDE_TOLERANCE_M)
    guiding = seen.fixes[climbed:]
    assert len(guiding) > len(seen.fixes) // 2, "less than half the flight at altitude"
    assert all(abs(s.up - altitude) <= ALTITUDE_TOLERANCE_M for s in guiding)

    # Rate: the link's fixes per vehicle second are the file's own GLOBAL_POSITION_INT rate.
    file_rate = rate_hz([int(m.time_boot_ms) for m in gpis])
    assert rate_hz(times) == pytest.approx(file_rate, rel=0.01)

    # STATUSTEXT: every one of the autopilot's texts is in the link's log, as often as sent.
    texts = statustexts(rec)
    assert "Arming motors" in texts and any(t.startswith("EKF3") for t in texts), texts
    logged = Counter(
        r.getMessage()
        for r in caplog.records
        if r.name == "agent.mavlink.link" and r.levelno >= logging.INFO
    )
    prefix = f"vehicle {vehicle}: "
    missing = Counter(prefix + t for t in texts) - logged
    assert not missing, f"STATUSTEXTs not in the link's log: {dict(missing)}"
    assert logged[prefix + "Arming motors"] == 1


# --- state estimation over the three tracks (pure) -------------------------------------------


def track(vehicle: int, origin: frames.GeoPoint) -> list[OwnState]:
    fixes = [position_fix(m) for m in recording(vehicle).of("GLOBAL_POSITION_INT")]
    return [own_state(f, None, origin) for f in fixes if f is not None]


def test_recorded_tracks_agree_with_velocities_and_separation(s1_n3: Scenario) -> None:
    origin = origin_of(s1_n3)
    run = summary()
    tracks = {v: track(v, origin) for v in VEHICLES}
    for v, states in tracks.items():
        assert len(states) > 100, f"vehicle {v}: only {len(states)} fixes"
        t = np.array([s.time_boot_ms for s in states], dtype=np.float64) * 1e-3
        xy = np.array([(s.x, s.y) for s in states])
        vel = np.array([(s.vx, s.vy) for s in states])
        dt = np.diff(t)
        assert np.all(dt > 0.0), f"vehicle {v}: time_boot_ms not increasing"
        predicted = 0.5 * (vel[1:] + vel[:-1]) * dt[:, None]
        error = np.hypot(*(np.diff(xy, axis=0) - predicted).T)
        worst = int(error.argmax())
        assert error[worst] <= DISPLACEMENT_TOLERANCE_M, (
            f"vehicle {v}: step at t = {t[worst]:.2f} s moved {np.diff(xy, axis=0)[worst]} m, "
            f"the reported velocity says {predicted[worst]} m"
        )
        moved = np.hypot(*np.diff(xy, axis=0).T)
        assert moved.max() > 10.0 * DISPLACEMENT_TOLERANCE_M, "the track barely moves"

    # Separation: on a common vehicle-time grid, never closer than the run's summary says.
    start = max(states[0].time_boot_ms for states in tracks.values())
    stop = min(states[-1].time_boot_ms for states in tracks.values())
    grid = np.arange(start, stop, GRID_MS, dtype=np.float64)
    positions = {}
    for v, states in tracks.items():
        t = np.array([s.time_boot_ms for s in states], dtype=np.float64)
        positions[v] = np.stack(
            [np.interp(grid, t, [s.x for s in states]), np.interp(grid, t, [s.y for s in states])],
            axis=1,
        )
    closest = min(
        float(np.hypot(*(positions[a] - positions[b]).T).min())
        for a, b in itertools.combinations(VEHICLES, 2)
    )
    reported = float(run["min_separation_m"])
    assert closest >= reported - SEPARATION_TOLERANCE_M, (closest, reported)
    assert closest <= reported + 2.0, f"the tracks never came as close as reported: {closest}"
    assert run["collisions_uav"] == 0
    assert closest > 2.0 * s1_n3.params.aircraft_radius_m
