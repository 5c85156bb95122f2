"""Real ground stations fly `sitl-fleet`: MAVProxy (headless) and MAVSDK-Python (v4 API).

Each is skipped, with the reason, only when its package is not importable.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from agent.mavlink.codec import dialect
from sitl.params import ARDUPILOT
from sitl.process import FleetProcess
from tests.support.fleet import fleet_args
from tests.support.mavlink import UdpClient

pytestmark = pytest.mark.slow

GUIDED = 4


class MavProxy:
    """A MAVProxy process reading commands from a pipe; its console lines are queued."""

    def __init__(self, master_port: int, workdir: Path, daemon: bool) -> None:
        script = Path(sys.executable).with_name("mavproxy.py")
        args = [
            sys.executable,
            str(script),
            f"--master=udpout:127.0.0.1:{master_port}",
            "--state-basedir",
            str(workdir),
        ]
        self.proc = subprocess.Popen(
            [*args, "--daemon"] if daemon else args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=workdir,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def wait_line(self, text: str, timeout_s: float = 20.0) -> str:
        """A console line containing text, printed so far or until the deadline."""
        deadline = time.monotonic() + timeout_s
        while True:
            for line in list(self.output):
                if text in line:
                    return line
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"MAVProxy never printed {text!r}:\n{''.join(self.output)}")
            with contextlib.suppress(queue.Empty):
                self.lines.get(timeout=remaining)  # wake on the next line

    def command(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()  # EOF ends its input loop
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


@pytest.fixture
def fleet() -> Iterator[FleetProcess]:
    with FleetProcess(fleet_args(2, 2)) as f:
        yield f


@contextlib.contextmanager
def mavproxy(fleet: FleetProcess, k: int, workdir: Path, daemon: bool) -> Iterator[MavProxy]:
    """MAVProxy on vehicle k, once it is online and has read the parameters; stopped after."""
    pytest.importorskip("MAVProxy", reason="MAVProxy (PyPI 'MAVProxy') is not installed")
    mp = MavProxy(fleet.addresses[k][1], workdir, daemon=daemon)
    try:
        mp.wait_line(f"online system {k}")
        # FTP refused at once, then PARAM_REQUEST_LIST: the whole ArduPilot table
        mp.wait_line(f"Received {len(ARDUPILOT.specs)} parameters")
        yield mp
        assert not any("fence breach" in line for line in mp.output)
    finally:
        mp.stop()


def test_mavproxy_daemon_sees_vehicle_mode_position_params(
    fleet: FleetProcess, tmp_path: Path
) -> None:
    with mavproxy(fleet, 1, tmp_path, daemon=True) as mp:
        mp.wait_line("Mode STABILIZE")
        mp.wait_line("GPS lock")


def test_mavproxy_changes_mode_arms_and_takes_off(fleet: FleetProcess, tmp_path: Path) -> None:
    with mavproxy(fleet, 2, tmp_path, daemon=False) as mp:
        mp.command("mode guided")
        mp.wait_line("Mode GUIDED")
        mp.command("arm throttle")
        mp.wait_line("ARMED")
        mp.command("takeoff 6")
        mp.wait_line("NAV_TAKEOFF: ACCEPTED")
        with UdpClient(fleet.addresses[2]) as watcher:  # a second client sees the same vehicle
            watcher.hello()
            watcher.wait_type("GLOBAL_POSITION_INT", 20.0, lambda m: m.relative_alt > 5800)
            hb = watcher.wait_type("HEARTBEAT")
            assert hb.custom_mode == GUIDED and hb.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED
        mp.command("status GLOBAL_POSITION_INT")
        mp.wait_line("relative_alt")


async def _fly_with_mavsdk(port: int, watcher: UdpClient) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import (
        OffboardAsync,
        VelocityBodyYawspeed,
        VelocityNedYaw,
    )
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def first(stream: Any, predicate: Any) -> Any:
        async for item in stream:
            if predicate(item):
                return item
        raise AssertionError("stream ended")

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None and await system.get_system_id() == 1
        telemetry, action, offboard = (
            TelemetryAsync(system),
            ActionAsync(system),
            OffboardAsync(system),
        )
        pos = await first(telemetry.subscribe_position(), lambda p: not math.isnan(p.latitude_deg))
        assert pos.latitude_deg == pytest.approx(-35.363261, abs=1e-6)
        await action.set_takeoff_altitude(5.0)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 4.7)

        await offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0))
        await offboard.start()
        v = await first(
            telemetry.subscribe_velocity_ned(),
            lambda v: v.north_m_s > 1.8 and v.east_m_s < -0.8,
        )
        assert abs(v.down_m_s) < 0.1
        hb = await asyncio.to_thread(
            watcher.wait_type, "HEARTBEAT", 5.0, lambda m: m.custom_mode == GUIDED
        )
        assert hb.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED

        await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))
        await first(telemetry.subscribe_attitude_euler(), lambda a: 20.0 < a.yaw_deg < 90.0)
        await offboard.stop()
        hb = await asyncio.to_thread(
            watcher.wait_type, "HEARTBEAT", 5.0, lambda m: m.custom_mode != GUIDED
        )
        assert hb.custom_mode in (5, 17)  # MAVSDK leaves offboard through LOITER or BRAKE
        await action.land()
        await first(telemetry.subscribe_armed(), lambda armed: not armed)


def test_mavsdk_connects_arms_takes_off_and_flies_offboard(fleet: FleetProcess) -> None:
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (PyPI 'mavsdk') is not installed")
    with UdpClient(fleet.addresses[1]) as watcher:
        watcher.hello()
        asyncio.run(asyncio.wait_for(_fly_with_mavsdk(fleet.addresses[1][1], watcher), 60.0))
