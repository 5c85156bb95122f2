"""A UDP relay between an agent and its vehicle's MAVLink port that a fault can cut
(`gcs.live.faults`, cut_mavlink): the launcher puts one in front of each vehicle a schedule's
cut_mavlink names, and the agent connects to it instead of the vehicle."""

from __future__ import annotations

import selectors
import socket
import threading


class LinkCutter:
    """A UDP relay between an agent and its vehicle's MAVLink port that can cut the link
    (drop every datagram both ways), as a loose connector or a dead serial line would: the
    agent connects to `address` instead of the vehicle. One thread, ended by `close`."""

    def __init__(self, vehicle: tuple[str, int]) -> None:
        self.vehicle = vehicle
        self.cut = False
        self.dropped = 0
        self._agent_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._agent_side.bind(("127.0.0.1", 0))
        self._vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle_side.bind(("127.0.0.1", 0))
        self._agent: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="link-cutter", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._agent_side.getsockname()
        return str(host), int(port)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._agent_side.close()
        self._vehicle_side.close()

    def _run(self) -> None:
        with selectors.DefaultSelector() as selector:
            selector.register(self._agent_side, selectors.EVENT_READ, "agent")
            selector.register(self._vehicle_side, selectors.EVENT_READ, "vehicle")
            while not self._stop.is_set():
                for key, _ in selector.select(0.1):
                    try:
                        self._forward(key.data)
                    except OSError:  # nobody there yet, or port unreachable: the next one
                        continue

    def _forward(self, side: str) -> None:
        if side == "agent":
            data, sender = self._agent_side.recvfrom(65535)
            self._agent = sender
            if self.cut:
                self.dropped += 1
            else:
                self._vehicle_side.sendto(data, self.vehicle)
        else:
            data = self._vehicle_side.recv(65535)
            if self.cut or self._agent is None:
                self.dropped += 1
            else:
                self._agent_side.sendto(data, self._agent)
