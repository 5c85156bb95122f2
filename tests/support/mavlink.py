"""A ground station for tests that fly a `sitl-fleet` process over real UDP sockets.

`UdpClient` is a minimal MAVLink 2 ground station on a loopback socket that waits on conditions
with deadlines. The fleet as a child process (`FleetProcess`) lives in `sitl.process`, where the
ground station uses it too.
"""

from __future__ import annotations

import select
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TypeVar

from agent.mavlink.codec import MavCodec, Message, SigningConfig, dialect

__all__ = ["UdpClient"]

T = TypeVar("T")


class UdpClient:
    """A tiny MAVLink 2 ground station (system 255, component 190) on one UDP socket."""

    def __init__(
        self,
        address: tuple[str, int],
        system_id: int = 255,
        component_id: int = 190,
        signing: SigningConfig | None = None,
        bind_port: int = 0,
    ) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.codec = MavCodec(system_id, component_id, signing, time.time)
        self.received: list[Message] = []
        """Every message received, for inspection after the fact."""
        self._inbox: deque[Message] = deque()

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> UdpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, msg: Message) -> None:
        self.sock.sendto(self.codec.encode(msg), self.address)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def hello(self) -> None:
        """Announce ourselves with a GCS heartbeat so the vehicle streams to us."""
        self.send(
            dialect.MAVLink_heartbeat_message(
                dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
            )
        )

    def poll(self, timeout_s: float) -> list[Message]:
        """Receive what arrives within timeout_s (returning early once something arrived);
        the messages are also queued for `wait_for`."""
        ready, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        out: list[Message] = []
        while ready:
            data = self.sock.recv(4096)
            out.extend(self.codec.decode(data).messages)
            ready, _, _ = select.select([self.sock], [], [], 0.0)
        self.received.extend(out)
        self._inbox.extend(out)
        return out

    def wait_for(self, predicate: Callable[[Message], T | None], timeout_s: float) -> T:
        """Consume queued and new messages until predicate(msg) is not None; raises
        TimeoutError at the deadline. Messages it looked at are gone from the queue."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._inbox:
                value = predicate(self._inbox.popleft())
                if value is not None:
                    return value
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no matching message within {timeout_s} s")
            self.poll(remaining)

    def wait_type(
        self,
        kind: str,
        timeout_s: float = 5.0,
        where: Callable[[Message], bool] = lambda m: True,
    ) -> Message:
        return self.wait_for(lambda m: m if m.get_type() == kind and where(m) else None, timeout_s)

    def command(
        self,
        target: int,
        command: int,
        params: Sequence[float] = (),
        timeout_s: float = 5.0,
    ) -> int:
        """Send COMMAND_LONG and return the COMMAND_ACK result."""
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(dialect.MAVLink_command_long_message(target, 1, command, 0, *p))
        ack = self.wait_type("COMMAND_ACK", timeout_s, lambda m: m.command == command)
        return int(ack.result)
