"""`sitl-fleet` as a process on loopback UDP, flown by pymavlink clients.

Each test starts its own fleet on free ports (`--base-port 0`, or a random base port for the
layout test) and ends it by its pid. Waits are on conditions with deadlines; simulated time runs
faster than the wall clock (`--speedup`) where a test needs seconds of flight.
"""

from __future__ import annotations

import math
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from agent.mavlink.codec import Message, SigningConfig, dialect, passphrase_key
from sitl.process import FleetProcess
from tests.support.fleet import fleet_args
from tests.support.hostile import hostile_message
from tests.support.mavlink import UdpClient

pytestmark = pytest.mark.slow

GUIDED = 4
ACCEPTED = dialect.MAV_RESULT_ACCEPTED
FAILED = dialect.MAV_RESULT_FAILED


@pytest.fixture
def fleet3() -> Iterator[FleetProcess]:
    with FleetProcess(fleet_args(3, 4)) as fleet:
        yield fleet


def _fly_to(client: UdpClient, sysid: int, alt: float, timeout_s: float = 20.0) -> None:
    assert client.command(sysid, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) == ACCEPTED
    assert client.command(sysid, dialect.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == ACCEPTED
    takeoff = (0, 0, 0, 0, 0, 0, alt)
    assert client.command(sysid, dialect.MAV_CMD_NAV_TAKEOFF, takeoff) == ACCEPTED
    client.wait_type(
        "GLOBAL_POSITION_INT", timeout_s, lambda m: m.relative_alt > (alt - 0.2) * 1000
    )


def test_heartbeat_and_telemetry_from_every_vehicle(fleet3: FleetProcess) -> None:
    wanted = {
        "HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
        "ATTITUDE", "VFR_HUD", "EXTENDED_SYS_STATE", "HOME_POSITION", "BATTERY_STATUS",
    }  # fmt: skip
    assert sorted(fleet3.addresses) == [1, 2, 3]
    clients = {sysid: UdpClient(address) for sysid, address in fleet3.addresses.items()}
    try:
        for client in clients.values():  # all listen at once; HOME_POSITION is 0.2 Hz
            client.hello()
        for sysid, client in clients.items():
            seen: set[str] = set()

            def collect(m: Message, seen: set[str] = seen, sysid: int = sysid) -> bool | None:
                assert m.get_srcSystem() == sysid and m.get_srcComponent() == 1
                seen.add(m.get_type())
                return True if wanted <= seen else None

            client.wait_for(collect, timeout_s=10.0)
            hb = next(m for m in client.received if m.get_type() == "HEARTBEAT")
            assert hb.autopilot == dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb.type == dialect.MAV_TYPE_QUADROTOR
    finally:
        for client in clients.values():
            client.close()


def test_out_address_gets_the_whole_fleet() -> None:
    with UdpClient(("127.0.0.1", 9)) as gcs:  # a GCS listening on its own port, like 14550
        out = ["--out", f"udp:127.0.0.1:{gcs.port}"]
        with FleetProcess(fleet_args(3, None, *out)) as fleet:
            systems: set[int] = set()

            def heartbeats(m: Message) -> bool | None:
                if m.get_type() == "HEARTBEAT":
                    systems.add(m.get_srcSystem())
                return True if systems == {1, 2, 3} else None

            gcs.wait_for(heartbeats, timeout_s=10.0)
            # The ground station commands a vehicle by replying to the address it streams from.
            gcs.address = fleet.addresses[2]
            assert gcs.command(2, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) == ACCEPTED


def test_default_port_layout_and_clean_exit() -> None:
    rng = random.Random()
    for _ in range(5):  # a random base port can collide with something: try a few
        base = rng.randrange(20000, 60000, 10)
        fleet = FleetProcess(["--n", "2", "--base-port", str(base)])
        try:
            fleet.start()
        except RuntimeError:
            continue
        try:
            assert fleet.addresses == {1: ("127.0.0.1", base), 2: ("127.0.0.1", base + 10)}
            with UdpClient(fleet.addresses[2]) as client:
                client.hello()
                client.wait_type("HEARTBEAT", 5.0)
        finally:
            assert fleet.stop(signal.SIGINT) == 0  # Ctrl-C exits cleanly too
        assert "sitl-fleet: stopped" in "".join(fleet.output)
        return
    pytest.skip("no free random base port found")


def test_port_in_use_fails_clearly() -> None:
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "sitl.cli", "--n", "1", "--base-port", str(port)],
            capture_output=True,
            text=True,
            timeout=30,
        )
    finally:
        taken.close()
    assert proc.returncode == 1 and f"cannot bind udp:127.0.0.1:{port}" in proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--n", "0"], "--n"),
        (["--home", "1,2"], "--home"),
        (["--home", "95,0,0"], "latitude"),
        (["--out", "udp:nowhere"], "--out"),
        (["--speedup", "0"], "speedup"),
        (["--ready-after", "nan"], "--ready-after"),
        (["--positions", "/nonexistent/file"], "--positions"),
    ],
)
def test_bad_arguments_exit_with_a_message(args: list[str], message: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "--base-port", "0", *args],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2 and message in proc.stderr


def test_velocity_and_yaw_rate_setpoints_then_stop_after_3_s(fleet3: FleetProcess) -> None:
    with UdpClient(fleet3.addresses[1]) as client:
        client.hello()
        _fly_to(client, 1, 5.0)
        start = client.wait_type("LOCAL_POSITION_NED")
        yaw0 = client.wait_type("ATTITUDE").yaw
        last_sent_ms = 0
        for _ in range(10):  # one setpoint per LOCAL_POSITION_NED: 5 Hz of simulated time
            lp = client.wait_type("LOCAL_POSITION_NED")
            client.send(
                dialect.MAVLink_set_position_target_local_ned_message(
                    lp.time_boot_ms, 1, 1, dialect.MAV_FRAME_LOCAL_NED, 0x05C7,
                    0, 0, 0, 3.0, 2.0, 0.0, 0, 0, 0, 0, 0.4,
                )
            )  # fmt: skip
            last_sent_ms = lp.time_boot_ms
        moving = client.wait_type(
            "LOCAL_POSITION_NED", 10.0, lambda m: m.time_boot_ms >= last_sent_ms + 2000
        )
        assert moving.x - start.x > 3.0 and moving.y - start.y > 2.0  # north and east
        assert math.hypot(moving.vx, moving.vy) > 3.0  # still flying 2 s after the last one
        att = client.wait_type("ATTITUDE")
        # turned clockwise, and keeps turning while the last setpoint holds (0.4 rad/s, ~4 s)
        assert 0.8 < (att.yaw - yaw0) % (2 * math.pi) < 2.5
        stopped = client.wait_type(
            "LOCAL_POSITION_NED", 10.0, lambda m: m.time_boot_ms >= last_sent_ms + 5500
        )
        assert math.hypot(stopped.vx, stopped.vy) < 0.3
        assert stopped.z == pytest.approx(-5.0, abs=0.2)
        hb = client.wait_type("HEARTBEAT")
        assert hb.custom_mode == GUIDED and hb.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED


def test_ready_after_refuses_then_accepts() -> None:
    with (
        FleetProcess(fleet_args(1, 4, "--ready-after", "3")) as f,
        UdpClient(f.addresses[1]) as client,
    ):
        client.hello()
        assert client.command(1, dialect.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == FAILED
        assert client.command(1, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) == FAILED
        text = client.wait_type("STATUSTEXT", 5.0)
        assert "EKF" in text.text or "PreArm" in text.text
        deadline = time.monotonic() + 10.0
        while client.command(1, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) != ACCEPTED:
            assert time.monotonic() < deadline, "GUIDED never accepted"
            client.wait_type("HEARTBEAT", 5.0)  # retry once per heartbeat, as a GCS would
        assert client.command(1, dialect.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == ACCEPTED
        lp = client.wait_type("LOCAL_POSITION_NED")
        assert lp.time_boot_ms >= 3000


def test_parameter_protocol_over_udp(fleet3: FleetProcess) -> None:
    with UdpClient(fleet3.addresses[3]) as client:
        client.send(dialect.MAVLink_param_request_list_message(3, 1))
        first = client.wait_type("PARAM_VALUE")
        names = {first.param_id}

        def all_values(m: Message) -> bool | None:
            if m.get_type() == "PARAM_VALUE":
                names.add(m.param_id)
            return True if len(names) == first.param_count else None

        client.wait_for(all_values, 5.0)
        assert {"WPNAV_SPEED", "GUID_TIMEOUT", "SYSID_THISMAV"} <= names
        client.send(dialect.MAVLink_param_set_message(3, 1, b"WPNAV_SPEED", 650.0, 9))
        value = client.wait_type("PARAM_VALUE", 5.0, lambda m: m.param_id == "WPNAV_SPEED")
        assert value.param_value == 650.0
        client.send(dialect.MAVLink_param_request_read_message(3, 1, b"SYSID_THISMAV", -1))
        value = client.wait_type("PARAM_VALUE", 5.0, lambda m: m.param_id == "SYSID_THISMAV")
        assert value.param_value == 3.0


def test_signing_accepts_signed_and_refuses_unsigned() -> None:
    args = fleet_args(1, None, "--signing-key", "meshswarm test key")
    key = passphrase_key("meshswarm test key")
    with FleetProcess(args) as fleet:
        with UdpClient(fleet.addresses[1]) as plain:
            plain.hello()  # unsigned: refused (we may read the telemetry, not command)
            plain.send(dialect.MAVLink_command_long_message(1, 1, 176, 0, 1, GUIDED, 0, 0, 0, 0, 0))
            with pytest.raises(TimeoutError):
                plain.wait_type("COMMAND_ACK", 1.5)
        with UdpClient(fleet.addresses[1], signing=SigningConfig(key, link_id=2)) as signed:
            signed.hello()
            assert signed.command(1, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) == ACCEPTED
            hb = signed.wait_type("HEARTBEAT")
            assert hb._signed and hb.custom_mode == GUIDED


def test_two_clients_both_get_telemetry_and_their_own_acks(fleet3: FleetProcess) -> None:
    address = fleet3.addresses[2]
    with UdpClient(address, system_id=255) as a, UdpClient(address, system_id=254) as b:
        a.hello()
        b.hello()
        a.wait_type("GLOBAL_POSITION_INT", 5.0)
        b.wait_type("GLOBAL_POSITION_INT", 5.0)
        assert a.command(2, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) == ACCEPTED
        b.wait_type("HEARTBEAT", 5.0, lambda m: m.custom_mode == GUIDED)
        acks_to_b = [m for m in b.received if m.get_type() == "COMMAND_ACK"]
        assert acks_to_b == []  # an ACK goes to whoever sent the command
        a.send(dialect.MAVLink_param_set_message(2, 1, b"RTL_ALT", 2500.0, 9))
        b.wait_type("PARAM_VALUE", 5.0, lambda m: m.param_id == "RTL_ALT")  # sets are broadcast


def test_speedup_scales_simulated_time() -> None:
    with (
        FleetProcess(fleet_args(2, 5)) as fleet,
        UdpClient(fleet.addresses[1]) as client,
    ):
        client.hello()
        first = client.wait_type("ATTITUDE")
        wall0 = time.monotonic()
        last = client.wait_type(
            "ATTITUDE", 10.0, lambda m: m.time_boot_ms >= first.time_boot_ms + 7500
        )
        wall = time.monotonic() - wall0
        ratio = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / wall
        assert ratio == pytest.approx(5.0, rel=0.2)


def test_mavutil_sees_mode_names_and_arms(fleet3: FleetProcess) -> None:
    from pymavlink import mavutil  # a real client's entry point, with its own globals

    host, port = fleet3.addresses[1]
    conn = mavutil.mavlink_connection(
        f"udpout:{host}:{port}", source_system=255, dialect="ardupilotmega"
    )
    try:
        conn.mav.heartbeat_send(dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert conn.wait_heartbeat(timeout=5) is not None
        assert conn.flightmode == "STABILIZE" and conn.mavlink20()
        conn.set_mode("GUIDED")
        conn.arducopter_arm()
        deadline = time.monotonic() + 10
        while not (conn.flightmode == "GUIDED" and conn.motors_armed()):
            assert time.monotonic() < deadline
            conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
    finally:
        conn.close()


def test_fuzz_then_still_flies() -> None:
    rng = np.random.default_rng(20201)
    with FleetProcess(fleet_args(2, 4)) as fleet:
        with UdpClient(fleet.addresses[1]) as client:
            client.hello()
            client.wait_type("HEARTBEAT", 5.0)
            templates = [
                dialect.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
                dialect.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, 1, 0x05C7, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0.1
                ),
                dialect.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 500, 9),
                dialect.MAVLink_set_mode_message(1, 1, GUIDED),
                dialect.MAVLink_command_int_message(1, 1, 5, 22, 0, 0, 0, 0, 0, 0, 0, 0, 10),
            ]
            for i in range(4000):
                choice = i % 4
                if choice == 0:
                    data = rng.bytes(int(rng.integers(1, 300)))
                elif choice == 1:  # a valid frame with random payload bytes and a bad CRC
                    pkt = bytearray(client.codec.encode(templates[i % len(templates)]))
                    for _ in range(int(rng.integers(1, 6))):
                        pkt[int(rng.integers(0, len(pkt)))] = int(rng.integers(0, 256))
                    data = bytes(pkt)
                elif choice == 2:  # truncated
                    whole = client.codec.encode(templates[i % len(templates)])
                    data = whole[: int(rng.integers(1, len(whole)))]
                else:  # well-formed messages with hostile field values
                    data = client.codec.encode(hostile_message(rng, 1))
                client.send_raw(data)
                if i % 100 == 99:  # a round trip, so the vehicle keeps up and nothing is dropped
                    marker = 40000 + i // 100  # a command id no fuzz message uses
                    assert (
                        client.command(1, marker, timeout_s=10.0) == dialect.MAV_RESULT_UNSUPPORTED
                    )
        # Both vehicles still answer, fly, and the process is alive.
        assert fleet.proc is not None and fleet.proc.poll() is None
        for sysid in (1, 2):
            with UdpClient(fleet.addresses[sysid]) as client:
                client.hello()
                # Undo whatever the fuzz managed to set: streams, mode, arming, speed.
                for mid in (
                    dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                    dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                ):
                    client.command(sysid, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, (mid, 0))
                client.command(sysid, dialect.MAV_CMD_DO_SET_MODE, (1, 0))  # STABILIZE
                client.command(sysid, dialect.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196))
                defaults = {b"WPNAV_SPEED": 1000, b"GUID_TIMEOUT": 3, b"PSC_JERK_XY": 5.0}
                for name, value in {**defaults, b"SIM_TAU_ATT": 0.2}.items():
                    client.send(dialect.MAVLink_param_set_message(sysid, 1, name, value, 9))
                client.wait_type("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt <= 0)
                _fly_to(client, sysid, 4.0)
                client.send(
                    dialect.MAVLink_set_position_target_local_ned_message(
                        0, sysid, 1, 1, 0x09C7, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
                    )
                )
                client.wait_type("LOCAL_POSITION_NED", 10.0, lambda m: m.vx > 1.5)
