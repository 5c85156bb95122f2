"""Helpers for tests that fly a `sitl-fleet` process over real UDP sockets.

`FleetProcess` starts the fleet as a child process and ends it by its own pid; `UdpClient` is a
minimal MAVLink 2 ground station on a loopback socket that waits on conditions with deadlines.
"""

from __future__ import annotations

import math
import queue
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from sitl.mav import MavCodec, Message, SigningConfig, dialect

_ADDRESS = re.compile(r"^vehicle sysid=(\d+) udp:([\d.]+):(\d+)$")
T = TypeVar("T")


class FleetProcess:
    """A `sitl-fleet` child process; use as a context manager."""

    def __init__(
        self, args: Sequence[str], startup_timeout_s: float = 15.0, new_session: bool = False
    ) -> None:
        """new_session: start the fleet in its own session, so a Ctrl-C meant for the parent
        does not reach it (the parent then ends it by pid)."""
        self.args = [sys.executable, "-m", "sitl.cli", *args]
        self.startup_timeout_s = startup_timeout_s
        self.new_session = new_session
        self.addresses: dict[int, tuple[str, int]] = {}
        self.proc: subprocess.Popen[str] | None = None
        self.output: list[str] = []
        """Lines the fleet printed on stdout (filled by a reader thread)."""
        self._stderr: list[str] = []

    def __enter__(self) -> FleetProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        n = _count_vehicles(self.args)
        self.proc = subprocess.Popen(
            self.args,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=self.new_session,
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, args=(self.proc, lines), daemon=True).start()
        # stderr is drained too, so a chatty fleet never blocks on a full pipe.
        threading.Thread(target=self._pump_stderr, args=(self.proc,), daemon=True).start()
        deadline = time.monotonic() + self.startup_timeout_s
        while len(self.addresses) < n:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                line = ""
            if not line:
                err = self._kill_and_collect()
                raise RuntimeError(f"sitl-fleet did not start: {err.strip()}")
            match = _ADDRESS.match(line.strip())
            if match:
                self.addresses[int(match[1])] = (match[2], int(match[3]))

    def _pump(self, proc: subprocess.Popen[str], lines: queue.Queue[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.append(line)
            lines.put(line)
        lines.put("")

    def _pump_stderr(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            self._stderr.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def _kill_and_collect(self) -> str:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        return self.stderr

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Signal the fleet by its pid and wait; kills it if it does not exit in time."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout_s)
        return int(self.proc.returncode)


def _count_vehicles(args: Sequence[str]) -> int:
    args = list(args)
    for i, arg in enumerate(args):
        if arg == "--n" and i + 1 < len(args):
            return int(args[i + 1])
        if arg.startswith("--n="):
            return int(arg.split("=", 1)[1])
    return 1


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


_HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1.0, -1.0, 4.0, 10.0, 21196.0)
_COMMANDS = (400, 22, 21, 20, 176, 511, 512, 510, 520, 410, 519, 246, 65535)


def hostile_message(rng: np.random.Generator, target: int) -> Message:
    """A well-formed message for `target` with hostile or random field values (fuzzing)."""

    def f() -> float:
        return float(_HOSTILE_FLOATS[int(rng.integers(0, len(_HOSTILE_FLOATS)))])

    def i(low: int, high: int) -> int:
        return int(rng.integers(low, high))

    d = dialect
    kind = i(0, 10)
    if kind == 0:
        cmd = _COMMANDS[i(0, len(_COMMANDS))]
        return d.MAVLink_command_long_message(target, 1, cmd, 0, *(f() for _ in range(7)))
    if kind == 1:
        cmd = _COMMANDS[i(0, len(_COMMANDS))]
        return d.MAVLink_command_int_message(
            target, 1, i(0, 256), cmd, 0, 0, f(), f(), f(), f(),
            i(-(2**31), 2**31), i(-(2**31), 2**31), f(),
        )  # fmt: skip
    if kind == 2:
        return d.MAVLink_set_position_target_local_ned_message(
            0, target, 1, i(0, 30), i(0, 65536), *(f() for _ in range(11))
        )
    if kind == 3:
        return d.MAVLink_set_position_target_global_int_message(
            0, target, 1, i(0, 30), i(0, 65536), i(-(2**31), 2**31), i(-(2**31), 2**31),
            *(f() for _ in range(9)),
        )  # fmt: skip
    if kind == 4:
        names = (b"WPNAV_SPEED", b"GUID_TIMEOUT", b"SIM_TAU_SPD", b"SIM_SPD_MIN", b"SYSID_THISMAV")
        name = names[i(0, len(names))] if i(0, 2) else rng.bytes(i(0, 17))
        return d.MAVLink_param_set_message(target, 1, name, f(), i(0, 11))
    if kind == 5:
        return d.MAVLink_param_request_read_message(target, 1, rng.bytes(i(0, 17)), i(-5, 40))
    if kind == 6:
        return d.MAVLink_set_mode_message(target, i(0, 256), i(0, 2**32))
    if kind == 7:
        return d.MAVLink_request_data_stream_message(target, 1, i(0, 256), i(0, 65536), i(0, 3))
    if kind == 8:
        return d.MAVLink_file_transfer_protocol_message(0, target, 1, list(rng.bytes(251)))
    return d.MAVLink_timesync_message(i(0, 2**62), i(-(2**62), 2**62))
