"""`swarm-gcs run` end to end on loopback: the ground station starts sitl-fleet and one
swarm-agent per vehicle (or attaches to a fleet it did not start), flies s1_n3 sped up, records
it, and ends every child by its pid. The fast tests at the top check the watch and the command
line without flying."""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun_cli  # type: ignore[import-untyped]  # the rerun binary rerun-sdk ships

from agent import frames
from agent.bus import wire
from agent.mavlink.codec import MavCodec, SigningConfig, dialect
from agent.scenario import initial_states, load_scenario
from gcs.cli import (
    EXIT_ABORTED,
    EXIT_BAD_INPUT,
    EXIT_LOST_VEHICLE,
    EXIT_OK,
    EXIT_START_FAILED,
    EXIT_TIMEOUT,
    main,
)
from gcs.launch import JoinedSwarm, free_port, udp_client_address
from gcs.live import CONTACT_CHECK_MS, DiagLog, LiveRun, MavlinkWatch, packet_header
from gcs.metrics import RunMetrics, obstacle_clearances
from gcs.record import DIAG_SERIES, RunRecorder, load_run, verify_recording
from gcs.sim import mission_geometry
from sitl.process import FleetProcess
from tests.support.fleet import placed_fleet_args
from tests.support.mavlink import UdpClient
from tests.support.scenarios import ORIGIN, S1_N3, scenario_toml

HEADER = re.compile(r"^t=\s*(-?\d+\.\d)s\s+guiding (\d+)/(\d+)")
"""The first line of each status block in flight."""


# --- fast: the watch and the command line ------------------------------------------------------


def test_udp_client_address_only_for_udpout() -> None:
    assert udp_client_address("udpout:127.0.0.1:5760") == ("127.0.0.1", 5760)
    others = ("udp:127.0.0.1:14550", "udpin:0.0.0.0:14550", "tcp:127.0.0.1:5760",
              "/dev/ttyACM0", "udpout:127.0.0.1:0", "udpout:127.0.0.1:x", "udpout:")  # fmt: skip
    for conn in others:
        assert udp_client_address(conn) is None, conn


def test_watch_learns_the_vehicle_from_its_heartbeat_and_ignores_other_systems() -> None:
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(5.0)
    watch = MavlinkWatch({1: vehicle.getsockname()}, ORIGIN)
    try:
        watch.hello(time.monotonic())
        gcs_hello, gcs_address = vehicle.recvfrom(4096)
        assert MavCodec(7, 1).decode(gcs_hello).messages[0].get_type() == "HEARTBEAT"
        point = frames.enu_to_geodetic(30.0, 40.0, 20.0, ORIGIN)
        lat, lon = round(point.lat_deg * 1e7), round(point.lon_deg * 1e7)

        def position(ms: int) -> object:
            return dialect.MAVLink_global_position_int_message(
                ms, lat, lon, round(point.alt_m * 1e3), 20000, 300, 400, 0, 9000
            )

        quad, ardupilot = dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
        armed = dialect.MAV_MODE_FLAG_SAFETY_ARMED | dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        sends = [
            (200, dialect.MAVLink_heartbeat_message(  # another ground station on the link
                dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)),
            (7, position(1000)),  # before any heartbeat: not known to be the vehicle yet
            (7, dialect.MAVLink_heartbeat_message(quad, ardupilot, armed, 4, 4, 3)),
            (7, position(2000)),
            (9, position(3000)),  # a second system on the same link
        ]  # fmt: skip
        for system, msg in sends:
            vehicle.sendto(MavCodec(system, 1).encode(msg), gcs_address)
        deadline = time.monotonic() + 5.0
        v = watch.vehicles[1]
        while v.time_boot_ms == 0 and time.monotonic() < deadline:
            watch.poll(0.1, time.monotonic)
        watch.poll(0.2, time.monotonic)  # whatever else was sent has arrived
    finally:
        watch.close()
        vehicle.close()
    assert watch.system_ids() == {1: 7}
    assert (v.mode, v.armed, v.time_boot_ms) == ("GUIDED", True, 2000)
    assert v.xyz is not None
    np.testing.assert_allclose(v.xyz, (30.0, 40.0, 20.0), atol=0.05)
    assert v.speed == pytest.approx(5.0)
    assert watch.take_events() == [(1, "mode ? -> GUIDED"), (1, "armed")]


def test_a_bus_watched_vehicle_follows_its_agents_state_until_its_link_fails() -> None:
    watch = MavlinkWatch({}, ORIGIN, bus_watched=[2])
    state = wire.StateMessage(
        id=2, seq=1, time_boot_ms=5000, x=10.0, y=-4.0, lat_deg=40.85, lon_deg=14.27,
        alt_m=25.0, speed=3.0, heading=0.5, vx=2.6, vy=1.4, status="guiding",
    )  # fmt: skip
    assert watch.apply_state(state, now=1.0)
    v = watch.vehicles[2]
    assert (v.xyz, v.speed, v.heading, v.time_boot_ms, v.heard_at) == (
        (10.0, -4.0, 25.0),
        3.0,
        0.5,
        5000,
        1.0,
    )
    # The agent's own link is down: its position is stale, the vehicle is not heard.
    failed = wire.StateMessage(
        **{**state.__dict__, "seq": 2, "x": 99.0, "status": "failsafe_telemetry"}
    )
    assert not watch.apply_state(failed, now=2.0)
    assert v.heard_at == 1.0 and v.xyz[0] == 10.0
    assert not watch.apply_state(wire.StateMessage(**{**state.__dict__, "id": 3}), now=2.0)
    # Mode and arming come from the agent's state, with the same events as over MAVLink; an
    # agent that has not heard its vehicle yet ("?") changes neither.
    assert watch.take_events() == []
    flying = wire.StateMessage(**{**state.__dict__, "seq": 3, "mode": "GUIDED", "armed": True})
    assert watch.apply_state(flying, now=3.0)
    assert (v.mode, v.armed) == ("GUIDED", True)
    assert watch.take_events() == [(2, "mode ? -> GUIDED"), (2, "armed")]
    unknown = wire.StateMessage(**{**state.__dict__, "seq": 4, "mode": "?", "armed": False})
    assert watch.apply_state(unknown, now=4.0)
    assert (v.mode, v.armed) == ("GUIDED", True) and watch.take_events() == []
    watch.close()


def _attitude() -> object:
    return dialect.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)


def test_packet_header_reads_v1_and_v2_framing() -> None:
    data = MavCodec(7, 1).encode(_attitude())
    header = packet_header(data)
    assert header is not None
    assert (header.msg_id, header.system, header.size) == (
        dialect.MAVLINK_MSG_ID_ATTITUDE, 7, len(data)
    )  # fmt: skip
    signed = MavCodec(7, 1, SigningConfig(b"k" * 32), time.time).encode(_attitude())
    header = packet_header(signed)
    assert header is not None and header.size == len(signed)  # the signature counted
    # MAVLink 1: STX LEN SEQ SYS COMP MSGID payload CRC (checksum not checked here).
    v1 = bytes([0xFE, 3, 42, 9, 1, 33]) + b"abc" + b"\0\0"
    assert packet_header(v1) == (33, 42, 9, len(v1))
    assert packet_header(b"") is None and packet_header(b"\xfd\x01") is None
    assert packet_header(b"hello world, no mavlink") is None


def test_watch_decodes_only_what_it_reads_and_counts_the_rest_as_link_activity() -> None:
    watch = MavlinkWatch({1: ("127.0.0.1", 9)}, ORIGIN)
    try:
        vehicle, other = MavCodec(7, 1), MavCodec(9, 1)
        quad, ardupilot = dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
        heartbeat = dialect.MAVLink_heartbeat_message(quad, ardupilot, 0, 4, 4, 3)
        v = watch.vehicles[1]
        assert not watch.receive(1, vehicle.encode(_attitude()), now=1.0)
        assert v.heard_at == -math.inf  # not known to be the vehicle before its heartbeat
        assert not watch.receive(1, vehicle.encode(heartbeat), now=2.0)
        assert (v.system_id, v.mode, v.heard_at) == (7, "GUIDED", 2.0)
        assert not watch.receive(1, vehicle.encode(_attitude()), now=3.0)
        assert v.heard_at == 3.0
        assert not watch.receive(1, other.encode(_attitude()), now=4.0)
        assert v.heard_at == 3.0  # another system on the link
        # Two packets in one datagram (an autopilot may pack them): decoded in full.
        point = frames.enu_to_geodetic(30.0, 40.0, 20.0, ORIGIN)
        position = dialect.MAVLink_global_position_int_message(
            5000, round(point.lat_deg * 1e7), round(point.lon_deg * 1e7),
            round(point.alt_m * 1e3), 20000, 300, 400, 0, 9000,
        )  # fmt: skip
        assert watch.receive(1, vehicle.encode(_attitude()) + vehicle.encode(position), now=5.0)
        assert v.time_boot_ms == 5000 and v.xyz is not None
        np.testing.assert_allclose(v.xyz, (30.0, 40.0, 20.0), atol=0.05)
    finally:
        watch.close()


def test_contact_checks_come_every_physics_step_of_vehicle_time_and_at_each_tick(
    tmp_path: Path,
) -> None:
    scenario = load_scenario(S1_N3)
    watch = MavlinkWatch({}, ORIGIN, bus_watched=[1, 2, 3])
    checked: list[int] = []
    metrics = RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m)
    observe = metrics.observe_positions

    def counted(positions: Any, obstacles: Any) -> None:
        checked.append(max(v.time_boot_ms for v in watch.vehicles.values()))
        observe(positions, obstacles)

    metrics.observe_positions = counted  # type: ignore[method-assign]
    with RunRecorder(tmp_path / "run.rrd", recording_id="c") as recorder:
        recorder.log_mission(mission_geometry(scenario))
        bus: Any = None  # not used by the checks
        run = LiveRun(scenario, JoinedSwarm("test"), bus, watch, DiagLog(), recorder, None, metrics)
        run.t0_ms = 1000
        apart = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]])
        touching = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 30.0]])
        step = CONTACT_CHECK_MS
        for ms, positions, moved, tick in (
            (1000, apart, True, False),  # the first: checked
            (1000 + step // 2, touching, True, False),  # too soon after it...
            (1000 + step // 2 + 1, touching, False, True),  # ...but a tick checks it
            (1000 + step // 2 + 2, touching, False, True),  # nothing new since
            (1000 + step, apart, True, False),  # too soon after the tick's check
            (1000 + 2 * step, apart, True, False),
        ):
            for v in watch.vehicles.values():
                v.time_boot_ms = ms
            run.observe(positions, moved, tick=tick)
    assert checked == [1000, 1000 + step // 2 + 1, 1000 + 2 * step]
    assert metrics.collided_pairs == {(0, 1)}
    assert any("low separation" in text for _, _, text in load_run(tmp_path / "run.rrd").events)


def test_bad_run_input_exits_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def refused(*args: str) -> str:
        assert main(["run", *args, "--out", str(tmp_path)]) == EXIT_BAD_INPUT
        return capsys.readouterr().err

    assert "cannot read" in refused(str(tmp_path / "missing.toml"))
    assert "--speedup" in refused(str(S1_N3), "--speedup", "0")
    assert "n = 3" in refused(str(S1_N3), "--attach", "udpout:127.0.0.1:5760")
    assert "scheme" in refused(str(S1_N3), "--connect", "http://127.0.0.1:9876/proxy")
    big = tmp_path / "big.toml"
    big.write_text(
        scenario_toml("big", 10.0, (0.0, 3000.0), 20.0, n=251, start=(0, 0), start_radius_m=800)
    )
    assert f"at most {wire.MAX_AGENT_ID}" in refused(str(big))
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.slow
def test_a_fleet_that_cannot_start_ends_the_run_as_failed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = child_pids()
    # sitl-fleet itself refuses this speed-up: the GCS reports why and leaves nothing behind.
    argv = ["run", str(S1_N3), "--speedup", "2000", "--out", str(tmp_path)]
    assert main(argv) == EXIT_START_FAILED
    assert child_pids() <= before
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "failed" and "speedup must be in" in summary["reason"]
    assert "MISSION FAILED" in capsys.readouterr().out.splitlines()[-1]
    (event,) = load_run(tmp_path / "run.rrd").events
    assert event[1] == "WARN" and "could not start the swarm" in event[2]


# --- slow: live flights ------------------------------------------------------------------------


def child_pids(parent: int | None = None) -> set[int]:
    """Live children of `parent` (default: this process), from Linux /proc."""
    parent = os.getpid() if parent is None else parent
    out: set[int] = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # exited while we looked
        if int(fields[1]) == parent and fields[0] != "Z":
            out.add(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def position_of(msg: object) -> frames.GeoPoint:
    m: Any = msg
    return frames.GeoPoint(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)


def status_times(events: list[tuple[float, str, str]], k: int, status: str) -> list[float]:
    return [t for t, _, text in events if text == f"[{k}] agent status {status}"]


@contextlib.contextmanager
def rerun_server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A real rerun gRPC server, headless (no viewer window), saving what it is sent; yields
    its URL and the file. Ended by its pid."""
    port = free_port()
    saved = tmp_path / "viewer.rrd"
    binary = Path(rerun_cli.__file__).parent / "rerun"
    proc = subprocess.Popen(
        [str(binary), "--serve-grpc", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30.0
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert proc.poll() is None and time.monotonic() < deadline, "rerun server down"
            time.sleep(0.1)
        yield f"rerun+http://127.0.0.1:{port}/proxy", saved
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server's copy, cut at its end
def test_live_run_arrives_after_the_handshake_and_its_recording_agrees_with_its_summary(
    tmp_path: Path,
) -> None:
    scenario = load_scenario(S1_N3)
    before = child_pids()
    out = tmp_path / "run"
    with rerun_server(tmp_path) as (url, viewer_copy):
        argv = ["run", str(S1_N3), "--seed", "1", "--speedup", "3", "--out", str(out),
                "--connect", url]  # fmt: skip
        code = main(argv)
    assert child_pids() <= before, "a child process was left running"
    result = json.loads((out / "summary.json").read_text())
    summary = result["runs"][0]
    assert code == EXIT_OK, summary
    assert summary["outcome"] == "arrived" and summary["arrived"]
    assert result["aggregate"]["runs"] == 1 and result["aggregate"]["all_arrived"]
    # Every agent read its vehicle (the SITL's stock ArduCopter) and flew its MPC by it.
    models = summary["vehicle_models"]
    assert sorted(models) == ["1", "2", "3"]
    for model in models.values():
        assert model["source"] == "ArduCopter parameters"
        assert model["read"] == {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0,
                                 "WPNAV_SPEED": 1000.0}  # fmt: skip
        assert model["accel_max_mps2"] == 2.5 and model["lag_s"] == pytest.approx(0.7)

    run = load_run(out / "run.rrd")
    verify_recording(out / "run.rrd")  # the viewer's own loader takes all of it, blueprint too
    assert list(run.ids) == [1, 2, 3]
    assert run.times.shape[0] > 100
    assert np.isfinite(run.positions).all()  # every vehicle's track, at every tick
    final = run.positions[-1].mean(axis=0)
    assert np.linalg.norm(final - scenario.target_array) <= scenario.arrival_radius_m

    # The agents' commands (from their diags) are the recording's controls, within limits.
    flown = np.isfinite(run.u_speed)
    assert flown.mean() > 0.9
    p = scenario.params
    assert (np.abs(run.u_speed[flown]) <= p.accel_tangential_max_mps2 + 1e-6).all()
    assert np.abs(run.u_heading[np.isfinite(run.u_heading)]).max() > 0.0

    # Ready / go: every agent was ready before the go (t = 0) and none guided before it.
    events = run.events
    assert any(t == 0.0 and text.startswith("go:") for t, _, text in events), events
    for k in (1, 2, 3):
        ready, guiding = status_times(events, k, "ready"), status_times(events, k, "guiding")
        assert ready and guiding, events
        assert max(ready) <= 0.0 <= min(guiding), (k, ready, guiding)
    assert not [text for _, _, text in events if "before the go" in text]
    # The mission over, every agent was told to hold (not aborted) and said so.
    for k in (1, 2, 3):
        assert status_times(events, k, "holding") and not status_times(events, k, "aborted")

    # Each agent's diagnostics are their own series, one sample per tick of that agent.
    dt = scenario.params.sample_period_s
    end = float(run.times[-1])
    for k in (1, 2, 3):
        times, solve = run.diag_series("solve_ms", k)
        in_flight = times[times <= end]
        assert 0.8 * end / dt <= in_flight.size <= end / dt + 2
        assert times[0] >= 0.0 and np.all(np.diff(times) > 0.0)
        assert np.isfinite(solve).all() and (solve >= 0.0).all()
        for series in DIAG_SERIES:
            assert run.diag_series(series, k)[0].size == times.size, series
        _, neighbours = run.diag_series("visible_neighbours", k)
        assert neighbours.max() == 2.0 and neighbours.min() >= 0.0  # saw both others
        assert (run.diag_series("tick_ms", k)[1] > 0.0).all()

    # The viewer got the same run, live.
    viewed = load_run(viewer_copy)
    np.testing.assert_array_equal(viewed.positions, run.positions)
    assert viewed.diag_series("tick_ms", 2)[0].size == run.diag_series("tick_ms", 2)[0].size

    # The summary samples every telemetry update, the recording every tick: the summary's
    # minimum is never above the recording's, and not far below it (one tick of closing).
    radius = scenario.params.aircraft_radius_m
    pairs = list(itertools.combinations(range(run.n), 2))
    recorded = min(
        float(np.linalg.norm(run.positions[:, a] - run.positions[:, b], axis=1).min())
        for a, b in pairs
    )
    closing = 2.0 * float(np.nanmax(run.speeds)) * dt
    assert summary["min_separation_m"] <= recorded + 1e-6
    assert recorded - summary["min_separation_m"] <= closing
    recorded_contacts = recorded < 2.0 * radius
    assert recorded_contacts <= (summary["collisions_uav"] > 0)
    assert summary["collisions_uav"] == 0
    clearance = float(obstacle_clearances(run.positions, scenario.obstacle_array, radius).min())
    assert summary["min_obstacle_clearance_m"] <= clearance + 1e-6
    assert (clearance < 0.0) <= (summary["collisions_obstacle"] > 0)
    assert summary["collisions_obstacle"] == 0


class LiveGcs:
    """`swarm-gcs run` as a child process, read through its status output."""

    def __init__(self, scenario_path: Path, out: Path) -> None:
        argv = [sys.executable, "-m", "gcs.cli", "run", str(scenario_path), "--seed", "1",
                "--speedup", "5", "--out", str(out)]  # fmt: skip
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        self.children: set[int] = set()
        self.lines: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        stdout = self.proc.stdout

        def read() -> None:
            for line in stdout:
                self._queue.put(line)

        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()

    def wait_line(self, text: str, timeout_s: float) -> str:
        """The first line (seen so far or arriving within timeout_s) containing `text`."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        while True:
            for line in self.lines[seen:]:
                if text in line:
                    return line
            seen = len(self.lines)
            try:
                self.lines.append(self._queue.get(timeout=max(deadline - time.monotonic(), 0.1)))
            except queue.Empty:
                tail = "".join(self.lines[-40:])
                raise AssertionError(f"no line with {text!r}:\n{tail}") from None

    def wait_flying(self, flight_s: float, timeout_s: float = 90.0) -> set[int]:
        """Until every agent has guided for flight_s of run time; returns the GCS's children."""
        deadline = time.monotonic() + timeout_s
        while True:
            line = self.wait_line("guiding 3/3", max(deadline - time.monotonic(), 0.1))
            self.lines.remove(line)  # the next call looks at later blocks
            header = HEADER.match(line)
            if header is not None and float(header[1]) >= flight_s:
                self.children = child_pids(self.proc.pid)
                return self.children

    def end(self) -> None:
        """Kill the GCS if it is still running, and then any child it left (by pid)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for pid in self.children:
            if alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)

    def read_rest(self) -> str:
        """Every line printed, once the process has exited."""
        self.proc.wait(timeout=10)
        self._reader.join(timeout=10)  # the pipe is at its end
        while not self._queue.empty():
            self.lines.append(self._queue.get_nowait())
        return "".join(self.lines)


@pytest.mark.slow
@pytest.mark.parametrize(
    "sig, why", [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")], ids=["ctrl-c", "sigterm"]
)
def test_a_stop_signal_mid_run_holds_every_vehicle_and_leaves_no_child(
    tmp_path: Path, sig: int, why: str
) -> None:
    gcs = LiveGcs(S1_N3, tmp_path)
    try:
        children = gcs.wait_flying(10.0)
        assert len(children) == 4  # the fleet and three agents
        gcs.proc.send_signal(sig)
        assert gcs.proc.wait(timeout=40) == EXIT_ABORTED
    finally:
        gcs.end()
    assert not [pid for pid in children if alive(pid)], "a child process was left running"
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "aborted" and not summary["arrived"]
    assert why in summary["reason"]
    assert "MISSION ABORTED" in gcs.read_rest().splitlines()[-1]
    # Every agent confirmed the abort (hold) before it was ended.
    events = [text for _, _, text in load_run(tmp_path / "run.rrd").events]
    for k in (1, 2, 3):
        assert f"[{k}] agent status aborted" in events, events


@pytest.mark.slow
def test_a_frozen_then_killed_agent_is_warned_once_and_ends_the_run_as_lost_vehicle(
    tmp_path: Path,
) -> None:
    gcs = LiveGcs(S1_N3, tmp_path)
    try:
        children = gcs.wait_flying(10.0)
        (agent1,) = [pid for pid in children if re.search(r"agent\.cli --id 1 ", cmdline(pid))]
        os.kill(agent1, signal.SIGSTOP)  # alive, but silent on the bus
        gcs.wait_line("vehicle 1: agent stale", 20.0)
        os.kill(agent1, signal.SIGKILL)
        assert gcs.proc.wait(timeout=40) == EXIT_LOST_VEHICLE
    finally:
        gcs.end()
    assert not [pid for pid in children if alive(pid)], "a child process was left running"
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "lost_vehicle" and "agent 1 exited" in summary["reason"]
    output = gcs.read_rest()
    warnings = [line for line in output.splitlines() if "vehicle 1: agent stale" in line]
    assert len(warnings) == 1 and warnings[0].startswith("WARN t="), (
        warnings
    )  # once, not a line a second
    assert "MISSION LOST VEHICLE" in output.splitlines()[-1]
    events = load_run(tmp_path / "run.rrd").events
    assert any(level == "WARN" and text.startswith("[1] agent stale") for _, level, text in events)


@pytest.mark.slow
def test_a_frozen_fleet_warns_every_lost_link_and_ends_the_run_as_lost_vehicle(
    tmp_path: Path,
) -> None:
    gcs = LiveGcs(S1_N3, tmp_path)
    try:
        children = gcs.wait_flying(5.0)
        (fleet,) = [pid for pid in children if "sitl.cli" in cmdline(pid)]
        os.kill(fleet, signal.SIGSTOP)  # every vehicle silent at once
        try:
            for k in (1, 2, 3):
                assert gcs.wait_line(f"vehicle {k}: link lost", 20.0).startswith("WARN")
            gcs.wait_line("mission ended: lost_vehicle", 20.0)
        finally:
            os.kill(fleet, signal.SIGCONT)  # so the GCS's SIGTERM can end it
        assert gcs.proc.wait(timeout=40) == EXIT_LOST_VEHICLE
    finally:
        gcs.end()
    assert not [pid for pid in children if alive(pid)], "a child process was left running"
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "lost_vehicle" and "no MAVLink" in summary["reason"]
    events = load_run(tmp_path / "run.rrd").events
    for k in (1, 2, 3):
        assert any(lvl == "WARN" and text.startswith(f"[{k}] link lost") for _, lvl, text in events)


@pytest.mark.slow
def test_attached_vehicles_fly_to_arrival_and_are_left_holding(tmp_path: Path) -> None:
    # s1_n3 with the target short of the second obstacle: still one avoidance, half the flight.
    short = tmp_path / "s1_n3_short.toml"
    short.write_text(
        S1_N3.read_text().replace("target = [500.0, 900.0]", "target = [500.0, 430.0]")
    )
    scenario = load_scenario(short)
    starts = initial_states(scenario, 1)[:, :2]
    origin = frames.GeoPoint(*scenario.geo.origin)
    out = tmp_path / "run"
    args = placed_fleet_args(tmp_path, origin, starts, 3, "--ready-after", "2")
    with FleetProcess(args) as fleet:
        connections = [f"udpout:{h}:{p}" for h, p in (fleet.addresses[k] for k in (1, 2, 3))]
        before = child_pids()
        code = main(["run", str(short), "--seed", "1", "--speedup", "3", "--out", str(out),
                     "--attach", *connections])  # fmt: skip
        assert child_pids() == before, "the GCS left an agent running or ended our fleet"
        # The GCS ended its agents and left the vehicles holding: in GUIDED at a position
        # target (ArduPilot's hold), still armed, come to rest and staying put.
        for k in (1, 2, 3):
            with UdpClient(fleet.addresses[k]) as client:
                client.hello()
                beat = client.wait_type("HEARTBEAT", 10.0, lambda m, k=k: m.get_srcSystem() == k)
                assert beat.custom_mode == 4 and beat.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED
                # Held at the point where the hold found it: braked from cruise at 2.5 m/s^2,
                # back at the point and still within about 10 s (stock ArduCopter's loop).
                first = client.wait_type("GLOBAL_POSITION_INT", 10.0, lambda m: True)
                rest = client.wait_type(
                    "GLOBAL_POSITION_INT", 30.0,
                    lambda m, t=first.time_boot_ms: m.time_boot_ms >= t + 10_000
                    and math.hypot(m.vx, m.vy) < 30,
                )  # fmt: skip
                later = client.wait_type(
                    "GLOBAL_POSITION_INT", 20.0,
                    lambda m, t=rest.time_boot_ms: m.time_boot_ms >= t + 3000,
                )  # fmt: skip
            moved = frames.geodetic_to_enu(position_of(later), position_of(rest))
            assert math.hypot(moved[0], moved[1]) < 1.5, moved
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    assert code == EXIT_OK and summary["outcome"] == "arrived", summary
    run = load_run(out / "run.rrd")
    assert list(run.ids) == [1, 2, 3] and np.isfinite(run.positions).all()
    assert np.linalg.norm(run.positions[-1].mean(axis=0) - scenario.target_array) <= 30.0
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0


@pytest.mark.slow
def test_duration_reached_ends_the_run_as_timeout(tmp_path: Path) -> None:
    short = tmp_path / "short.toml"
    short.write_text(
        S1_N3.read_text().replace("duration_s = 300.0", "duration_s = 10.0", 1)
    )
    assert main(["run", str(short), "--speedup", "5", "--out", str(tmp_path)]) == EXIT_TIMEOUT
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "timeout" and summary["sim_time_s"] >= 10.0
