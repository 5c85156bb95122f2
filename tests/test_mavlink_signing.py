"""MAVLink 2 signing between agent, autopilot and ground station: the codec's verdicts and replay
rules (pure), the per-vehicle keys and their files, the agent's link and the GCS's watch over
real UDP sockets, and real `sitl-fleet` and `swarm-agent` processes: unsigned, wrongly signed,
tampered and replayed commands refused (and counted by the fleet), a signed agent flying a
signed vehicle through its preflight."""

from __future__ import annotations

import contextlib
import re
import socket
import stat
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from agent.cli import CliError as AgentCliError
from agent.cli import build_parser as agent_parser
from agent.cli import config_from_args as agent_config
from agent.mavlink.codec import (
    NEW_STREAM_WINDOW,
    MavCodec,
    Message,
    ReplayGuard,
    SigningConfig,
    check_frame,
    dialect,
    key_from_arg,
    read_key_file,
    signing_timestamp,
)
from agent.mavlink.link import LinkError, MavlinkLink
from agent.mavlink.modes import CopterMode as Mode
from agent.scenario import Scenario
from gcs.certs import make_vehicle_keys
from gcs.cli import main as gcs_main
from gcs.launch import free_port
from gcs.live import MavlinkWatch
from sitl import cli as sitl_cli
from sitl.process import FleetProcess
from tests.support.fleet import fleet_args
from tests.support.fleet_sim import Sim
from tests.support.mavlink import UdpClient
from tests.support.scenarios import ORIGIN, S1_N3, s1_n3_of
from tests.support.swarm import SwarmRun

KEY_A = bytes(range(32))
KEY_B = bytes(range(1, 33))
ACCEPTED = dialect.MAV_RESULT_ACCEPTED
ARM = dialect.MAV_CMD_COMPONENT_ARM_DISARM
GUIDED, LAND = int(Mode.GUIDED), int(Mode.LAND)
NOW = 1.7e9  # a fixed wall clock (Unix seconds) for the pure tests


def heartbeat(custom_mode: int = 0, armed: bool = False) -> Message:
    base = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom_mode, 4, 3
    )


def attitude() -> Message:
    return dialect.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)


def command(target: int, cmd: int, *params: float) -> Message:
    p = [*params, *[0.0] * (7 - len(params))]
    return dialect.MAVLink_command_long_message(target, 1, cmd, 0, *p)


def tampered(frame: bytes, crc_extra: int, at: int = 12) -> bytes:
    """The frame with one payload byte changed and its CRC made right again, the signature
    kept: what someone without the key could make of a captured packet."""
    body = bytearray(frame)
    body[at] ^= 0x40
    crc = dialect.x25crc(bytes(body[1:-15]) + bytes([crc_extra])).crc
    body[-15:-13] = crc.to_bytes(2, "little")
    return bytes(body)


def timestamp_of(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


# --- the codec, pure --------------------------------------------------------------------------


def test_verdicts_on_signed_wrongly_signed_tampered_unsigned_and_replayed_frames() -> None:
    signing = SigningConfig(KEY_A)
    guard, local = ReplayGuard(), signing_timestamp(NOW)
    vehicle = MavCodec(1, 1, SigningConfig(KEY_A, link_id=3), lambda: NOW)
    first, second = vehicle.encode(heartbeat()), vehicle.encode(heartbeat())
    assert first[2] & 0x01 and first[-13] == 3  # signed, on link 3
    assert timestamp_of(second) > timestamp_of(first)
    assert check_frame(second, signing, guard, local) == "signed"
    assert check_frame(second, signing, guard, local) == "replayed"  # the same bytes again
    assert check_frame(first, signing, guard, local) == "replayed"  # older than the last
    assert guard.last == {(1, 1, 3): timestamp_of(second)}
    wrong = MavCodec(1, 1, SigningConfig(KEY_B, link_id=3), lambda: NOW).encode(heartbeat())
    assert check_frame(wrong, signing, guard, local) == "bad_signature"
    arm = MavCodec(255, 190, SigningConfig(KEY_A), lambda: NOW).encode(command(1, ARM, 1))
    crc_extra = dialect.MAVLink_command_long_message.crc_extra
    assert check_frame(tampered(arm, crc_extra), signing, guard, local) == "bad_signature"
    assert check_frame(arm, signing, guard, local) == "signed"  # the original still passes
    unsigned = MavCodec(255, 190).encode(command(1, ARM, 1))
    assert check_frame(unsigned, signing, guard, local) == "unsigned"
    v1 = bytes([0xFE, 3, 42, 9, 1, 33]) + b"abc" + b"\0\0"
    assert check_frame(v1, signing, guard, local) == "unsigned"
    assert check_frame(b"\xfd", signing, guard, local) == "unsigned"
    radio = MavCodec(51, 68).encode(dialect.MAVLink_radio_status_message(1, 2, 3, 4, 5, 6, 7))
    assert check_frame(radio, signing, guard, local) == "allowed"  # ArduPilot's exception


def test_a_new_stream_may_start_at_most_a_minute_old() -> None:
    signing, local = SigningConfig(KEY_A), signing_timestamp(NOW)
    guard = ReplayGuard()
    recent = MavCodec(7, 1, signing, lambda: NOW - 50.0).encode(attitude())
    assert check_frame(recent, signing, guard, local) == "signed"
    old = MavCodec(8, 1, signing, lambda: NOW - 70.0).encode(attitude())  # recorded, replayed
    assert check_frame(old, signing, guard, local) == "replayed"
    # "Newest" is also any stream's: a peer ahead of our clock makes the window follow it.
    ahead = MavCodec(9, 1, signing, lambda: NOW + 600.0).encode(attitude())
    assert check_frame(ahead, signing, guard, local) == "signed"
    late = MavCodec(10, 1, signing, lambda: NOW + 600.0 - 61.0).encode(attitude())
    assert check_frame(late, signing, guard, local) == "replayed"
    assert NEW_STREAM_WINDOW == 6_000_000  # the spec's minute, in 10 us units


def test_a_forged_future_timestamp_cannot_lock_the_real_stream_out() -> None:
    """pymavlink records a stream's timestamp before checking the signature; we do not, so a
    forged packet stamped at the end of time leaves the genuine stream flowing."""
    receiver = MavCodec(255, 190, SigningConfig(KEY_A), lambda: NOW)
    genuine = MavCodec(1, 1, SigningConfig(KEY_A), lambda: NOW)
    forged = bytearray(genuine.encode(heartbeat()))
    forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")  # signature no longer matches
    result = receiver.decode(bytes(forged))
    assert result.refused == Counter(bad_signature=1) and not result.messages
    good = receiver.decode(genuine.encode(heartbeat(GUIDED)))
    assert [m.custom_mode for m in good.messages] == [GUIDED] and good.messages[0]._signed


def test_outgoing_timestamps_rise_with_the_wall_clock_and_across_a_restart() -> None:
    wall = [NOW]
    codec = MavCodec(1, 191, SigningConfig(KEY_A), lambda: wall[0])
    stamps = [timestamp_of(codec.encode(heartbeat())) for _ in range(5)]
    assert stamps == sorted(set(stamps)) and stamps[0] == signing_timestamp(NOW)
    wall[0] += 2.0
    assert timestamp_of(codec.encode(heartbeat())) == signing_timestamp(NOW + 2.0)
    # A peer's timestamps far ahead are not adopted: ours stay on our clock.
    peer = MavCodec(9, 1, SigningConfig(KEY_A), lambda: NOW + 3600.0)
    assert codec.decode(peer.encode(heartbeat())).messages
    after = timestamp_of(codec.encode(heartbeat()))
    assert after < signing_timestamp(NOW + 3.0)
    # Restarted a second later (a new codec, nothing stored): still above what it sent.
    restarted = MavCodec(1, 191, SigningConfig(KEY_A), lambda: NOW + 3.0)
    assert timestamp_of(restarted.encode(heartbeat())) > after
    guard = ReplayGuard()
    for frame in (codec.encode(heartbeat()), restarted.encode(heartbeat())):
        assert check_frame(frame, SigningConfig(KEY_A), guard, 0) == "signed"


def test_a_byte_stream_is_decoded_across_reads_and_checked_alike() -> None:
    sender = MavCodec(1, 1, SigningConfig(KEY_A), lambda: NOW)
    receiver = MavCodec(255, 190, SigningConfig(KEY_A), lambda: NOW)
    a, b = sender.encode(heartbeat(GUIDED)), sender.encode(attitude())
    data = a + b + MavCodec(1, 1).encode(attitude()) + a  # then unsigned, then a replay
    first = receiver.feed(data[:7])
    assert not first.messages and not first.refused  # half a header: waits for the rest
    rest = receiver.feed(data[7:])
    assert [m.get_type() for m in rest.messages] == ["HEARTBEAT", "ATTITUDE"]
    assert rest.refused == Counter(unsigned=1, replayed=1)
    garbage = receiver.feed(b"\xfd\xff\x00" + bytes(300))
    assert not garbage.messages  # never raises, resynchronises
    assert receiver.feed(sender.encode(attitude())).messages


def test_an_unsigned_endpoint_reads_signed_traffic() -> None:
    signed = MavCodec(1, 1, SigningConfig(KEY_A), lambda: NOW)
    result = MavCodec(255, 190).decode(signed.encode(heartbeat(GUIDED)))
    assert [m.custom_mode for m in result.messages] == [GUIDED] and not result.refused


# --- key files --------------------------------------------------------------------------------


def test_vehicle_keys_are_fresh_private_hex_files(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    paths = make_vehicle_keys(out, 3)
    assert sorted(paths) == [1, 2, 3]
    assert paths[2] == out.resolve() / "vehicle-2.key"
    texts = [p.read_text() for p in paths.values()]
    assert all(re.fullmatch(r"[0-9a-f]{64}\n", t) for t in texts) and len(set(texts)) == 3
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in paths.values())
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    assert [read_key_file(p) for p in paths.values()] == [bytes.fromhex(t) for t in texts]
    assert not list(out.glob(".*"))  # no temporary file left behind
    with pytest.raises(ValueError, match="would overwrite"):
        make_vehicle_keys(out, [2, 7])
    assert not (out / "vehicle-7.key").exists()  # refused: nothing written
    again = make_vehicle_keys(out, [2, 7], overwrite=True)
    assert again[2].read_text() != texts[1] and again[7].exists()
    for bad in (0, [0], [256], [3, 3], True):
        with pytest.raises(ValueError):
            make_vehicle_keys(tmp_path / "bad", bad)


def test_swarm_gcs_makes_the_keys_and_takes_them_only_for_attached_vehicles(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pki = tmp_path / "pki"
    assert gcs_main(["certs", str(pki), "--agents", "2", "--mavlink-keys"]) == 0
    printed = capsys.readouterr().out
    for k in (1, 2):
        key = pki / f"vehicle-{k}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        assert re.fullmatch(r"[0-9a-f]{64}\n", key.read_text())
        assert f"vehicle {k} MAVLink signing key: {key.resolve()}" in printed
    assert (pki / "vehicle-1.key").read_text() != (pki / "vehicle-2.key").read_text()
    assert not (pki / "vehicle-3.key").exists()
    out = str(tmp_path / "run")
    assert gcs_main(["run", str(S1_N3), "--out", out, "--mavlink-keys", str(pki)]) == 2
    assert "--mavlink-keys is for --attach" in capsys.readouterr().err
    attach = ["--attach", "udpout:127.0.0.1:1", "udpout:127.0.0.1:2", "udpout:127.0.0.1:3"]
    missing = str(tmp_path / "none")
    assert gcs_main(["run", str(S1_N3), "--out", out, *attach, "--mavlink-keys", missing]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_key_arguments_and_files(tmp_path: Path) -> None:
    assert key_from_arg("ab" * 32) == bytes.fromhex("ab" * 32)
    key_file = tmp_path / "k.key"
    key_file.write_text("# vehicle 3\n\n" + "cd" * 32 + "\n")
    assert key_from_arg(str(key_file)) == bytes.fromhex("cd" * 32)
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse\n")  # MAVProxy's `signing setup PASSPHRASE` key
    assert len(read_key_file(phrase)) == 32
    with pytest.raises(ValueError, match="neither 64 hex digits"):
        key_from_arg(str(tmp_path / "missing.key"))  # never taken as a passphrase
    with pytest.raises(ValueError, match="neither 64 hex digits"):
        key_from_arg("ab" * 31)
    (tmp_path / "empty.key").write_text("# nothing\n")
    with pytest.raises(ValueError, match="holds no key"):
        read_key_file(tmp_path / "empty.key")


def test_agent_signing_key_flag(tmp_path: Path) -> None:
    base = ["--id", "2", "--mavlink", "udpout:127.0.0.1:5770"]
    assert agent_config(agent_parser().parse_args(base)).signing is None
    (key_dir := tmp_path / "keys").mkdir()
    path = make_vehicle_keys(key_dir, [2])[2]
    config = agent_config(agent_parser().parse_args([*base, "--signing-key", str(path)]))
    assert config.signing is not None and config.signing.secret_key == read_key_file(path)
    config = agent_config(agent_parser().parse_args([*base, "--signing-key", "ef" * 32]))
    assert config.signing is not None and config.signing.secret_key == bytes.fromhex("ef" * 32)
    with pytest.raises(AgentCliError, match="--signing-key"):
        agent_config(agent_parser().parse_args([*base, "--signing-key", "no such file"]))


def test_sitl_fleet_key_per_vehicle_flags(tmp_path: Path) -> None:
    def config(*args: str) -> object:
        return sitl_cli.config_from_args(sitl_cli.build_parser().parse_args(list(args)))

    keys = make_vehicle_keys(tmp_path / "keys", [4, 5])
    fleet = config("--n", "2", "--first-id", "4", "--signing-key-dir", str(tmp_path / "keys"))
    assert isinstance(fleet, sitl_cli.FleetConfig)
    assert [fleet.signing_of(i) for i in (0, 1)] == [
        SigningConfig(read_key_file(keys[4])), SigningConfig(read_key_file(keys[5]))
    ]  # fmt: skip
    with pytest.raises(sitl_cli.CliError, match=r"vehicle-3\.key"):
        config("--n", "3", "--first-id", "3", "--signing-key-dir", str(tmp_path / "keys"))
    with pytest.raises(sitl_cli.CliError, match="not a directory"):
        config("--signing-key-dir", str(tmp_path / "none"))
    with pytest.raises(SystemExit):  # one key for all, or one each: not both
        config("--signing-key", "k", "--signing-key-dir", str(tmp_path / "keys"))


# --- the fleet core and the GCS's watch, in process -----------------------------------------


def test_fleet_core_keys_each_vehicle_and_lets_a_refused_sender_only_read() -> None:
    sim = Sim(n=2, vehicle_signing=(SigningConfig(KEY_A), SigningConfig(KEY_B)))
    gcs_a = MavCodec(255, 190, SigningConfig(KEY_A), lambda: NOW)
    gcs_b = MavCodec(255, 190, SigningConfig(KEY_B), lambda: NOW)
    mode = command(2, dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    packets, client = sim.core.receive(1, gcs_a.encode(mode))  # vehicle 1's key on vehicle 2
    assert packets.to_sender == [] and client  # refused, but its sender may still read
    packets, _ = sim.core.receive(1, gcs_b.encode(mode))
    (ack,) = [m for p in packets.to_sender for m in gcs_b.decode(p).messages]
    assert ack.result == ACCEPTED and ack._signed
    _, client = sim.core.receive(1, b"\xfd garbage")
    assert not client  # no MAVLink at all: no client
    counters = sim.core.link_counters[1]
    assert (counters["bad_signature"], counters["unsigned_rejected"], counters["messages"]) == (
        1, 1, 1
    )  # fmt: skip
    assert sim.core.signing_summary(1) == (
        "vehicle sysid=2 signing: messages=1 unsigned=0 bad_signature=1 replayed=0"
    )
    assert sim.core.refusals[1].due(0.0) == Counter(bad_signature=1)
    assert sim.core.refusals[1].due(1.0) is None  # told once, then quiet


def test_signed_watch_refuses_forged_vehicles_and_link_activity() -> None:
    watch = MavlinkWatch({1: ("127.0.0.1", 9)}, ORIGIN, signing={1: SigningConfig(KEY_A)})
    try:
        vehicle = MavCodec(7, 1, SigningConfig(KEY_A), time.time)
        forger = MavCodec(7, 1)
        v = watch.vehicles[1]
        watch.receive(1, forger.encode(heartbeat(GUIDED)), now=1.0)
        assert v.system_id is None  # an unsigned heartbeat names no vehicle
        watch.receive(1, vehicle.encode(heartbeat(GUIDED)), now=2.0)
        assert (v.system_id, v.mode, v.heard_at) == (7, "GUIDED", 2.0)
        captured = vehicle.encode(attitude())
        watch.receive(1, captured, now=3.0)
        assert v.heard_at == 3.0
        watch.receive(1, forger.encode(attitude()), now=4.0)  # not decoded, still checked
        watch.receive(1, captured, now=5.0)  # replayed
        assert v.heard_at == 3.0
        assert watch.refusals[1].total == Counter(unsigned=2, replayed=1)
    finally:
        watch.close()


# --- the agent's link over real UDP ----------------------------------------------------------


class FakeAutopilot:
    """A vehicle (system 1) on a loopback UDP socket, answering whoever last wrote to it."""

    def __init__(self, signing: SigningConfig | None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.codec = MavCodec(1, 1, signing, time.time)
        self.peer: tuple[str, int] | None = None

    @property
    def connection(self) -> str:
        return f"udpout:127.0.0.1:{self.sock.getsockname()[1]}"

    def receive(self) -> list[Message]:
        data, self.peer = self.sock.recvfrom(4096)
        return list(self.codec.decode(data).messages)

    def send_raw(self, frame: bytes) -> None:
        assert self.peer is not None
        self.sock.sendto(frame, self.peer)

    def send(self, msg: Message) -> bytes:
        frame = self.codec.encode(msg)
        self.send_raw(frame)
        return frame


def test_agent_link_signs_and_refuses_unsigned_wrong_and_replayed_vehicle_traffic() -> None:
    vehicle = FakeAutopilot(SigningConfig(KEY_A))
    link = MavlinkLink(vehicle.connection, 1, 1, signing=SigningConfig(KEY_A))
    try:
        link.poll(0.0)  # the agent's companion heartbeat: signed, from system 1 component 191
        (hello,) = vehicle.receive()
        assert hello.get_type() == "HEARTBEAT" and hello._signed
        assert hello.get_srcComponent() == dialect.MAV_COMP_ID_ONBOARD_COMPUTER

        def deliver(frame: bytes) -> None:
            vehicle.send_raw(frame)
            link.poll(0.5)

        deliver(MavCodec(1, 1).encode(heartbeat(GUIDED, armed=True)))
        deliver(MavCodec(1, 1, SigningConfig(KEY_B), time.time).encode(heartbeat(GUIDED)))
        assert link.heartbeat is None and link.fix is None
        guided = vehicle.send(heartbeat(GUIDED, armed=True))
        link.poll(0.5)
        assert link.heartbeat is not None and link.heartbeat.custom_mode == GUIDED
        vehicle.send(heartbeat(LAND, armed=True))
        link.poll(0.5)
        deliver(guided)  # captured, replayed: the vehicle would seem back in GUIDED
        assert link.heartbeat.custom_mode == LAND
        assert (link.counters["unsigned"], link.counters["bad_signature"]) == (1, 1)
        assert link.counters["replayed"] == 1 and link.refusals.total.total() == 3

        # An unsigned COMMAND_ACK cannot make the agent believe a command was taken.
        forged_ack = MavCodec(1, 1).encode(
            dialect.MAVLink_command_ack_message(ARM, ACCEPTED, 0, 0, 1, 191)
        )
        with pytest.raises(LinkError, match="not accepted"):
            link.command(ARM, (1,), timeout_s=1.0, retry_s=0.3,
                         idle=lambda: vehicle.send_raw(forged_ack))  # fmt: skip
        signed_ack = dialect.MAVLink_command_ack_message(ARM, ACCEPTED, 0, 0, 1, 191)
        assert link.command(ARM, (1,), timeout_s=2.0, idle=lambda: vehicle.send(signed_ack)) == 0
        assert link.counters["unsigned"] >= 2
    finally:
        link.close()
        vehicle.sock.close()


@pytest.mark.slow
def test_agent_process_refuses_its_vehicle_until_it_signs(tmp_path: Path) -> None:
    """A real swarm-agent with its key, on a vehicle played by the test: its packets are
    signed; unsigned and wrongly signed heartbeats do not count as its vehicle (it asks for
    nothing), a signed one does (it goes on to ask for the telemetry streams)."""
    key_file = make_vehicle_keys(tmp_path / "keys", [1])[1]
    vehicle = FakeAutopilot(SigningConfig(read_key_file(key_file)))
    argv = [
        sys.executable, "-m", "agent.cli", "--id", "1", "--mavlink", vehicle.connection,
        "--signing-key", str(key_file), "--mission", str(S1_N3),
        "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--log-level", "INFO",
    ]  # fmt: skip
    log_path = tmp_path / "agent.log"
    with log_path.open("wb") as log_file:
        agent = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        (hello,) = vehicle.receive()  # within 5 s of its start
        assert hello.get_type() == "HEARTBEAT" and hello._signed

        def asked_for_within(seconds: float, send: Callable[[], object]) -> list[str]:
            kinds: list[str] = []
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                send()
                vehicle.sock.settimeout(0.1)
                with contextlib.suppress(TimeoutError):
                    kinds += [m.get_type() for m in vehicle.receive()]
            return [k for k in kinds if k != "HEARTBEAT"]

        forged = MavCodec(1, 1)
        assert asked_for_within(2.0, lambda: vehicle.send_raw(forged.encode(heartbeat()))) == []
        wrong = MavCodec(1, 1, SigningConfig(KEY_B), time.time)
        assert asked_for_within(1.0, lambda: vehicle.send_raw(wrong.encode(heartbeat()))) == []
        assert "COMMAND_LONG" in asked_for_within(2.0, lambda: vehicle.send(heartbeat()))
    finally:
        agent.terminate()
        agent.wait(timeout=15)
        vehicle.sock.close()
    log = log_path.read_text(errors="replace")
    print(log[-2000:])
    assert re.search(r"vehicle 1: signing refused \d+ unsigned", log)
    assert re.search(r"in all on this link", log)


# --- real sitl-fleet processes ------------------------------------------------------------------


def heartbeats_for(client: UdpClient, seconds: float, system: int) -> list[Message]:
    """The vehicle's heartbeats arriving within the next `seconds`."""
    out: list[Message] = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        out += [
            m for m in client.poll(left)
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == system
        ]  # fmt: skip
    return out


def no_ack(client: UdpClient, cmd: int, seconds: float = 1.0) -> bool:
    try:
        client.wait_type("COMMAND_ACK", seconds, lambda m: m.command == cmd)
    except TimeoutError:
        return True
    return False


def signing_summaries(fleet: FleetProcess) -> dict[int, dict[str, int]]:
    """The per-vehicle counts sitl-fleet prints when it stops."""
    deadline = time.monotonic() + 5.0
    while not any("stopped" in line for line in fleet.output) and time.monotonic() < deadline:
        time.sleep(0.05)  # the reader thread may still be on the last lines
    out: dict[int, dict[str, int]] = {}
    for line in fleet.output:
        match = re.match(r"vehicle sysid=(\d+) signing: (.*)$", line.strip())
        if match:
            pairs = (item.split("=") for item in match[2].split())
            out[int(match[1])] = {name: int(value) for name, value in pairs}
    return out


@pytest.mark.slow
def test_signed_fleet_refuses_unsigned_wrong_tampered_and_replayed_commands(
    tmp_path: Path,
) -> None:
    keys = make_vehicle_keys(tmp_path / "keys", 2)
    key = {k: SigningConfig(read_key_file(path)) for k, path in keys.items()}
    args = fleet_args(2, None, "--signing-key-dir", str(tmp_path / "keys"))
    with FleetProcess(args) as fleet:
        address = fleet.addresses[1]
        with (
            UdpClient(address, signing=key[1], system_id=255) as gcs,
            UdpClient(address, system_id=254) as plain,
            UdpClient(address, signing=key[2], system_id=253) as wrong_key,
            UdpClient(address, system_id=252) as attacker,
        ):
            gcs.hello()
            # Without the key a ground station still reads the vehicle, signed, but its
            # commands are refused.
            plain.hello()
            hb = plain.wait_type("HEARTBEAT", 5.0)
            assert hb.get_msgbuf()[2] & 0x01 and not hb.base_mode & 128
            plain.send(command(1, ARM, 1))
            plain.send(command(1, dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED))
            assert no_ack(plain, ARM) and no_ack(plain, dialect.MAV_CMD_DO_SET_MODE, 0.2)
            wrong_key.send(command(1, ARM, 1))  # vehicle 2's key on vehicle 1
            assert no_ack(wrong_key, ARM)
            arm = gcs.codec.encode(command(1, ARM, 1))
            crc_extra = dialect.MAVLink_command_long_message.crc_extra
            attacker.send_raw(tampered(arm, crc_extra, at=10))  # param1 changed, CRC fixed
            assert no_ack(attacker, ARM)
            assert all(not m.base_mode & 128 for m in heartbeats_for(gcs, 0.5, 1))
            # The key holder commands; what it sent, captured and replayed, is refused.
            gcs.send_raw(arm)
            assert gcs.wait_type("COMMAND_ACK", 5.0, lambda m: m.command == ARM).result == 0
            gcs.wait_type("HEARTBEAT", 5.0, lambda m: bool(m.base_mode & 128))
            assert gcs.command(1, ARM, (0,)) == ACCEPTED  # disarmed again
            gcs.wait_type("HEARTBEAT", 5.0, lambda m: not m.base_mode & 128)
            attacker.send_raw(arm)
            gcs.send_raw(arm)  # replayed from the key holder's own address too
            assert no_ack(attacker, ARM) and no_ack(gcs, ARM)
            assert all(not m.base_mode & 128 for m in heartbeats_for(gcs, 1.0, 1))
            # Vehicle 2 has its own key: it takes it, and refuses vehicle 1's.
            with (
                UdpClient(fleet.addresses[2], signing=key[2]) as gcs2,
                UdpClient(fleet.addresses[2], signing=key[1], system_id=250) as other,
            ):
                other.send(command(2, ARM, 1))
                assert no_ack(other, ARM)
                gcs2.hello()
                assert gcs2.command(2, dialect.MAV_CMD_DO_SET_MODE, (1, GUIDED)) == ACCEPTED
        assert fleet.stop() == 0
    counts = signing_summaries(fleet)
    print("sitl-fleet signing counts:", counts)
    # vehicle 1: the GCS's hello, arm and disarm handled; refused: the unsigned hello, arm and
    # mode; the wrong key's arm and the tampered arm; the two replays.
    assert counts[1] == {"messages": 3, "unsigned": 3, "bad_signature": 2, "replayed": 2}
    assert counts[2] == {"messages": 2, "unsigned": 0, "bad_signature": 1, "replayed": 0}


@pytest.mark.slow
def test_the_gcs_watch_reads_a_signed_fleet_with_its_keys_or_read_only(tmp_path: Path) -> None:
    keys = make_vehicle_keys(tmp_path / "keys", 2)
    signing = {k: SigningConfig(read_key_file(path)) for k, path in keys.items()}
    with FleetProcess(fleet_args(2, 5.0, "--signing-key-dir", str(tmp_path / "keys"))) as fleet:
        signed = MavlinkWatch(fleet.addresses, ORIGIN, signing=signing)
        unsigned = MavlinkWatch(fleet.addresses, ORIGIN)  # as `swarm-gcs run` has it today
        try:
            deadline = time.monotonic() + 10.0
            watches = (signed, unsigned)
            while not all(
                v.xyz is not None for w in watches for v in w.vehicles.values()
            ) and time.monotonic() < deadline:  # fmt: skip
                for watch in watches:
                    watch.hello(time.monotonic())
                    watch.poll(0.05, time.monotonic)
            for watch in watches:
                assert watch.system_ids() == {1: 1, 2: 2}
                assert all(v.xyz is not None and v.mode != "?" for v in watch.vehicles.values())
            assert signed.refusals[1].total == Counter() == signed.refusals[2].total
        finally:
            signed.close()
            unsigned.close()
        assert fleet.stop() == 0
    counts = signing_summaries(fleet)
    assert all(c["bad_signature"] == c["replayed"] == 0 for c in counts.values())
    assert all(c["messages"] >= 1 and c["unsigned"] >= 1 for c in counts.values())


# --- a signed swarm-agent process and a signed sitl-fleet, through the launcher ----------------


@pytest.mark.slow
def test_signed_agent_flies_its_signed_vehicle_through_preflight(
    tmp_path: Path, s1_n3: Scenario
) -> None:
    """The launcher signs by default: a fresh key per vehicle, given to the fleet and the
    agent; the agent arms and takes off over the signed link, and a ground station without the
    key, watching, cannot take the vehicle from it."""
    alone = replace(s1_n3, swarm=replace(s1_n3.swarm, n=1))
    run = SwarmRun(tmp_path, "signed", alone, s1_n3_of(tmp_path, 1), 3.0, agent_args=("--wait-go",))
    with run:
        key_file = run.launcher.key_files[1]
        assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
        assert "--signing-key-dir" in run.fleet.args
        argv = run.launcher.agent_command(1)
        assert argv[argv.index("--signing-key") + 1] == str(key_file)
        run.until(lambda: run.all_status("ready"), 60.0, "signed preflight")
        up = run.watch.positions[1][2]
        assert up == pytest.approx(alone.geo.altitude_m, abs=1.0)
        with UdpClient(run.fleet.addresses[1], system_id=254) as intruder:
            intruder.hello()
            assert intruder.wait_type("HEARTBEAT", 5.0).custom_mode == GUIDED  # it can watch
            intruder.send(command(1, dialect.MAV_CMD_DO_SET_MODE, 1, LAND))
            intruder.send(command(1, dialect.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))
            assert no_ack(intruder, dialect.MAV_CMD_DO_SET_MODE, 1.5)
        run.pump_for(3.0)
        truth = [m for m in run.truth[1].received if m.get_type() == "HEARTBEAT"][-1]
        assert truth.custom_mode == GUIDED and truth.base_mode & 128 and truth._signed
        assert run.all_status("ready") and run.watch.positions[1][2] > up - 0.5
        run.stop_agents()
        assert run.agents[1].returncode == 0
        agent_log = run.log(1)
    assert not key_file.exists()  # the run's keys end with it
    assert "signing refused" not in agent_log  # everything the vehicle sent was signed
    counts = signing_summaries(run.fleet)
    print("sitl-fleet signing counts:", counts)
    assert counts[1]["unsigned"] == 3 and counts[1]["bad_signature"] == 0
    # handled, all signed: the agent's heartbeats, stream requests, parameter reads, mode, arm
    # and take-off, and the observer's hellos
    assert counts[1]["replayed"] == 0 and counts[1]["messages"] >= 10
