"""The SITL fleet core in process on simulated time, no sockets: `Sim` steps it by hand and
talks to it through a ground-station codec (deterministic and fast)."""

from __future__ import annotations

import pytest

from agent import frames
from agent.mavlink.codec import MavCodec, Message, dialect
from agent.mavlink.modes import CopterMode as Mode
from sitl import dynamics
from sitl.fleet import FleetConfig, FleetCore, VehicleSpec

__all__ = ["GUIDED", "HOME", "MASK_POS", "MASK_VEL_YAW", "MASK_VEL_YAWRATE", "Sim"]

HOME = frames.GeoPoint(-35.363261, 149.165230, 584.0)
GUIDED = int(Mode.GUIDED)
MASK_VEL_YAWRATE = 0x05C7  # MAVSDK's body-velocity mask: use vx, vy, vz and yaw rate
MASK_VEL_YAW = 0x09C7  # MAVSDK's NED-velocity mask: use vx, vy, vz and yaw
MASK_POS = 0x0DF8  # position only


class Sim:
    """A fleet core with a ground station codec, stepped by hand."""

    def __init__(self, n: int = 1, **config: object) -> None:
        specs = tuple(VehicleSpec(k + 1, HOME) for k in range(n))
        self.core = FleetCore(FleetConfig(vehicles=specs, **config), wall_clock=lambda: 1.7e9)  # type: ignore[arg-type]
        self.gcs = MavCodec(255, 190)
        self.telemetry: list[list[Message]] = [[] for _ in range(n)]
        self.replies: list[Message] = []

    def send(self, msg: Message, index: int = 0) -> list[Message]:
        return self.send_raw(self.gcs.encode(msg), index)

    def send_raw(self, data: bytes, index: int = 0) -> list[Message]:
        packets, _ = self.core.receive(index, data)
        out: list[Message] = []
        for pkt in packets.to_sender + packets.to_all:
            out.extend(self.gcs.decode(pkt).messages)
        return out

    def ack(self, command: int, *params: float, index: int = 0) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        replies = self.send(
            dialect.MAVLink_command_long_message(index + 1, 1, command, 0, *p), index
        )
        self.replies = replies
        acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        return int(acks[0].result)

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.core.dt)):
            for i, packets in enumerate(self.core.tick()):
                self.telemetry[i].extend(m for p in packets for m in self.gcs.decode(p).messages)

    def last(self, kind: str, index: int = 0) -> Message:
        return next(m for m in reversed(self.telemetry[index]) if m.get_type() == kind)

    def snap(self, index: int = 0) -> dynamics.Snapshot:
        return self.core.snapshot(index)

    def setpoint(self, mask: int, **f: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED; `frame` (default LOCAL_NED) and fields by name."""
        frame = int(f.pop("frame", dialect.MAV_FRAME_LOCAL_NED))
        v = {k: f.get(k, 0.0) for k in ("x", "y", "z", "vx", "vy", "vz", "yaw", "yaw_rate")}
        self.send(
            dialect.MAVLink_set_position_target_local_ned_message(
                0,
                1,
                1,
                frame,
                mask,
                v["x"],
                v["y"],
                v["z"],
                v["vx"],
                v["vy"],
                v["vz"],
                0,
                0,
                0,
                v["yaw"],
                v["yaw_rate"],
            )
        )

    def stream(self, mask: int, seconds: float, rate_hz: float = 5.0, **f: float) -> None:
        """The same setpoint every 1 / rate_hz for `seconds`, as a ground station streams it
        (so a step can settle for longer than GUID_TIMEOUT)."""
        for _ in range(round(seconds * rate_hz)):
            self.setpoint(mask, **f)
            self.run(1.0 / rate_hz)

    def fly(self, alt: float = 10.0) -> None:
        assert self.ack(dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED) == dialect.MAV_RESULT_ACCEPTED
        assert self.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1) == dialect.MAV_RESULT_ACCEPTED
        assert self.ack(dialect.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == 0
        self.run(alt / 2.5 + 4.0)
        assert self.snap().alt == pytest.approx(alt, abs=0.2)
