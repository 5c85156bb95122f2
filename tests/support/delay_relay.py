"""A delaying relay: the network lab's stand-in for netem's `delay D jitter J` (this kernel has
no netem).

    python -m tests.support.delay_relay --listen 10.77.0.2:7447 --forward 127.0.0.1:7447 \
        --delay-ms 200 --jitter-ms 50 --seed 1 [--udp] [--settings FILE]

It accepts TCP connections on `--listen`, opens one connection to `--forward` for each, and
copies bytes both ways. Every chunk read from one side is written to the other at

    due = max(arrival + max(0, delay + uniform(-jitter, +jitter)), due of the previous chunk)

(the second term per direction, per connection), so jitter never reorders a TCP stream: a chunk
that drew a short delay waits for the one before it. With `--udp` it relays UDP datagrams on
the same addresses too, each delayed independently (no max with the previous one: datagrams
may be reordered, as on a radio link). The jitter draws come from one `random.Random(seed)`.
Only data is delayed: the relay accepts a connection at once and then dials the service, so a
TCP handshake gains no delay, and a service that is not there shows as a reset of an accepted
connection rather than as a refusal.

Placement in the lab, and the one-way delay that comes out of it. The host's service listens
on 127.0.0.1 only, inside the host's namespace; the relay listens on the host's lab address
with the same port and forwards to it. Every connection *to* that host then crosses the relay,
and both of its directions are delayed: a request by D, its answer by D again, so a round trip
gains 2 D and the added one-way delay of that host's link is D (the jitter adds a spread of
+-J on each crossing). A message between two hosts is delayed once, by the relay of the host
that accepted the connection, not twice. For a link whose host only dials out (a Zenoh client
of a router), put the relay in front of the remote end instead: in the host's namespace on
127.0.0.1:P forwarding to router:P, with the host's client dialling 127.0.0.1:P; again D one
way. Through a router, agent -> router -> agent crosses two such links: 2 D one way.

Memory is bounded by backpressure, not by dropping: a direction queues at most
`--max-queued-bytes` (default 1 MiB) not yet delivered; while it is full the relay stops reading
that side, so the sender's TCP window closes, as on a slow link. At delay D one direction then
carries at most max_queued_bytes / D (5 MB/s at 200 ms, far above any lab link), and at most
256 connections are relayed at once (more are reset). UDP datagrams over the cap are dropped
(what a full radio queue does), and UDP sessions (one upstream socket per client address) are
capped in number and expire when idle.

SIGTERM or SIGINT stop it cleanly (exit 0); SIGHUP re-reads `--settings` (JSON
`{"delay_ms": D, "jitter_ms": J}`) so the lab changes a running link's delay without
dropping its connections. A peer's reset or refusal ends only that connection. On stdout it
prints one `ready tcp=HOST:PORT [udp=HOST:PORT]` line once listening, and
`settings delay_ms=D jitter_ms=J` after each reload, so a parent can wait for both.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import random
import signal
import socket
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

__all__ = [
    "DEFAULT_MAX_QUEUED_BYTES",
    "DelaySettings",
    "RelayConfig",
    "StreamDirection",
    "StreamSchedule",
    "added_delay_s",
    "main",
    "parse_address",
    "serve",
]

DEFAULT_MAX_QUEUED_BYTES = 1 << 20
CHUNK_BYTES = 64 * 1024  # one read; also the largest single delayed chunk
CONNECT_TIMEOUT_S = 5.0
MAX_CONNECTIONS = 256
MAX_UDP_SESSIONS = 256
UDP_IDLE_S = 60.0
UDP_DATAGRAM_OVERHEAD = 64  # counted per queued datagram so empty ones still cost something

_Deliver = Callable[[bytes], None]


@dataclass
class DelaySettings:
    """The delay every crossing gets, shared by all directions and changeable while running."""

    delay_ms: float
    jitter_ms: float = 0.0

    def __post_init__(self) -> None:
        if self.delay_ms < 0 or self.jitter_ms < 0:
            raise ValueError("delay and jitter must be >= 0 ms")

    @classmethod
    def from_file(cls, path: Path) -> DelaySettings:
        raw = json.loads(path.read_text())
        return cls(float(raw["delay_ms"]), float(raw.get("jitter_ms", 0.0)))


def added_delay_s(settings: DelaySettings, rng: random.Random) -> float:
    """One crossing's added delay: delay + uniform(-jitter, +jitter), never negative."""
    jitter = rng.uniform(-settings.jitter_ms, settings.jitter_ms) if settings.jitter_ms else 0.0
    return max(0.0, settings.delay_ms + jitter) / 1000.0


@dataclass
class StreamSchedule:
    """Delivery times of one TCP direction: delayed, but never before the previous chunk's."""

    settings: DelaySettings
    rng: random.Random
    last_due: float = float("-inf")

    def due(self, arrival: float) -> float:
        self.last_due = max(arrival + added_delay_s(self.settings, self.rng), self.last_due)
        return self.last_due


@dataclass
class StreamDirection:
    """Copies one side's bytes to the other on a schedule, queueing at most `max_queued_bytes`.

    Reading and delivering run as two tasks so a chunk's delay starts when it arrives, not when
    the previous one has been written."""

    source: asyncio.StreamReader
    sink: asyncio.StreamWriter
    schedule: StreamSchedule
    max_queued_bytes: int = DEFAULT_MAX_QUEUED_BYTES
    queued_bytes: int = 0
    peak_queued_bytes: int = 0
    # None after the last chunk: the source half-closed.
    _queue: asyncio.Queue[tuple[float, bytes] | None] = field(default_factory=asyncio.Queue)
    _space: asyncio.Event = field(default_factory=asyncio.Event)

    async def run(self) -> None:
        async with asyncio.TaskGroup() as group:
            group.create_task(self._receive())
            group.create_task(self._deliver())

    async def _receive(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            # Backpressure: read nothing while the queue is full, and never read past the cap.
            while self.queued_bytes >= self.max_queued_bytes:
                self._space.clear()
                await self._space.wait()
            room = self.max_queued_bytes - self.queued_bytes
            data = await self.source.read(min(CHUNK_BYTES, room))
            if not data:
                self._queue.put_nowait(None)
                return
            self.queued_bytes += len(data)
            self.peak_queued_bytes = max(self.peak_queued_bytes, self.queued_bytes)
            self._queue.put_nowait((self.schedule.due(loop.time()), data))

    async def _deliver(self) -> None:
        loop = asyncio.get_running_loop()
        while (item := await self._queue.get()) is not None:
            due, data = item
            if (wait := due - loop.time()) > 0:
                await asyncio.sleep(wait)
            self.sink.write(data)
            await self.sink.drain()
            self.queued_bytes -= len(data)
            self._space.set()
        # Pass the half-close on, so the other side sees the end of the stream in order.
        if self.sink.can_write_eof():
            self.sink.write_eof()


@dataclass(frozen=True)
class RelayConfig:
    listen: tuple[str, int]
    forward: tuple[str, int]
    settings: DelaySettings
    seed: int = 0
    udp: bool = False
    max_queued_bytes: int = DEFAULT_MAX_QUEUED_BYTES
    settings_file: Path | None = None


def parse_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _no_delay(writer: asyncio.StreamWriter) -> None:
    # The relay must not add Nagle's wait to the delay it was asked for.
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def _abort(*writers: asyncio.StreamWriter) -> None:
    for writer in writers:
        writer.transport.abort()


class TcpRelay:
    """Accepts connections and relays each through two delayed directions."""

    def __init__(self, config: RelayConfig, rng: random.Random) -> None:
        self.config = config
        self.rng = rng
        self.connections: set[asyncio.Task[None]] = set()

    async def handle(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        if len(self.connections) >= MAX_CONNECTIONS:
            _abort(client_w)  # each connection may queue 2 x max_queued_bytes: bound their number
            return
        self.connections.add(task)
        try:
            await self._relay(client_r, client_w)
        except asyncio.CancelledError:
            pass  # the relay is stopping; ending here keeps asyncio from logging the cancel
        finally:
            self.connections.discard(task)

    async def _relay(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        try:
            server_r, server_w = await asyncio.wait_for(
                asyncio.open_connection(*self.config.forward), CONNECT_TIMEOUT_S
            )
        except (OSError, TimeoutError):
            _abort(client_w)  # the service is not there: refuse by reset, as it would itself
            return
        _no_delay(client_w)
        _no_delay(server_w)
        directions = [
            StreamDirection(src, dst, self._schedule(), self.config.max_queued_bytes)
            for src, dst in ((client_r, server_w), (server_r, client_w))
        ]
        clean = False
        try:
            async with asyncio.TaskGroup() as group:
                for direction in directions:
                    group.create_task(direction.run())
            clean = True
        except* (ConnectionError, OSError):
            pass  # a reset ends this connection only
        finally:
            if clean:
                client_w.close()
                server_w.close()
            else:
                _abort(client_w, server_w)

    def _schedule(self) -> StreamSchedule:
        return StreamSchedule(self.config.settings, self.rng)

    async def stop(self) -> None:
        for task in list(self.connections):
            task.cancel()
        await asyncio.gather(*self.connections, return_exceptions=True)


class _UdpSession:
    """One client address's upstream socket, connected to the forward address."""

    def __init__(self, relay: UdpRelay, client: tuple[str, int]) -> None:
        self.relay = relay
        self.client = client
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.connect(relay.config.forward)
        self.last_used = relay.loop.time()
        relay.loop.add_reader(self.sock.fileno(), self._readable)

    def _readable(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # e.g. an ICMP refusal of an earlier datagram: keep going
            self.last_used = self.relay.loop.time()
            self.relay.delay_datagram(data, self._to_client, upstream=False)

    def send_upstream(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.send(data)

    def _to_client(self, data: bytes) -> None:
        self.relay.send_to_client(data, self.client)

    def close(self) -> None:
        self.relay.loop.remove_reader(self.sock.fileno())
        self.sock.close()


class UdpRelay(asyncio.DatagramProtocol):
    """Relays datagrams from clients to the forward address and back, each delayed on its own."""

    def __init__(self, config: RelayConfig, rng: random.Random) -> None:
        self.config = config
        self.rng = rng
        self.loop = asyncio.get_running_loop()
        self.transport: asyncio.DatagramTransport | None = None
        self.sessions: dict[tuple[str, int], _UdpSession] = {}
        self.queued = {True: 0, False: 0}  # bytes not yet delivered, per direction (upstream?)
        self.timers: set[asyncio.TimerHandle] = set()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # Not a DatagramTransport subclass at run time in 3.11, though it is one in behaviour.
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        client = (str(addr[0]), int(addr[1]))
        session = self.sessions.get(client) or self._open_session(client)
        if session is None:
            return  # too many clients: drop, memory stays bounded
        session.last_used = self.loop.time()
        self.delay_datagram(data, session.send_upstream, upstream=True)

    def error_received(self, exc: Exception) -> None:
        pass  # an ICMP error about an earlier datagram; UDP carries on

    def _open_session(self, client: tuple[str, int]) -> _UdpSession | None:
        self._expire_idle()
        if len(self.sessions) >= MAX_UDP_SESSIONS:
            return None
        try:
            session = _UdpSession(self, client)
        except OSError:
            return None
        self.sessions[client] = session
        return session

    def _expire_idle(self) -> None:
        now = self.loop.time()
        for client, session in list(self.sessions.items()):
            if now - session.last_used > UDP_IDLE_S:
                session.close()
                del self.sessions[client]

    def delay_datagram(self, data: bytes, deliver: _Deliver, *, upstream: bool) -> None:
        cost = len(data) + UDP_DATAGRAM_OVERHEAD
        if self.queued[upstream] + cost > self.config.max_queued_bytes:
            return  # the queue is full: drop, as a full link would
        self.queued[upstream] += cost
        due = self.loop.time() + added_delay_s(self.config.settings, self.rng)

        def fire() -> None:
            self.timers.discard(handle)
            self.queued[upstream] -= cost
            deliver(data)

        handle = self.loop.call_at(due, fire)
        self.timers.add(handle)

    def send_to_client(self, data: bytes, client: tuple[str, int]) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, client)

    def close(self) -> None:
        for handle in self.timers:
            handle.cancel()
        self.timers.clear()
        for session in self.sessions.values():
            session.close()
        self.sessions.clear()
        if self.transport is not None:
            self.transport.close()


async def serve(config: RelayConfig, ready: asyncio.Event | None = None) -> None:
    """Relays until SIGTERM/SIGINT (or until cancelled); SIGHUP reloads the settings file."""
    loop = asyncio.get_running_loop()
    rng = random.Random(config.seed)
    stop = asyncio.Event()
    tcp = TcpRelay(config, rng)
    server = await asyncio.start_server(tcp.handle, *config.listen, reuse_address=True)
    udp: UdpRelay | None = None
    ready_line = f"ready tcp={_bound(server.sockets[0])}"
    if config.udp:
        transport, udp = await loop.create_datagram_endpoint(
            lambda: UdpRelay(config, rng), local_addr=config.listen, reuse_port=False
        )
        ready_line += f" udp={_bound(transport.get_extra_info('socket'))}"
    _install_signals(loop, config, stop)
    print(ready_line, flush=True)
    if ready is not None:
        ready.set()
    try:
        await stop.wait()
    finally:
        server.close()
        await tcp.stop()
        if udp is not None:
            udp.close()
        _remove_signals(loop)


def _bound(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"{host}:{port}"


def _install_signals(
    loop: asyncio.AbstractEventLoop, config: RelayConfig, stop: asyncio.Event
) -> None:
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    # Always handled: SIGHUP's default action would end the relay.
    loop.add_signal_handler(signal.SIGHUP, _reload, config)


def _remove_signals(loop: asyncio.AbstractEventLoop) -> None:
    for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        loop.remove_signal_handler(signum)


def _reload(config: RelayConfig) -> None:
    if config.settings_file is None:
        print("delay_relay: SIGHUP ignored: no --settings file", file=sys.stderr, flush=True)
        return
    try:
        fresh = DelaySettings.from_file(config.settings_file)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"delay_relay: settings not reloaded: {exc}", file=sys.stderr, flush=True)
        return
    # Mutated in place: every schedule holds this one object, so running streams follow it.
    config.settings.delay_ms = fresh.delay_ms
    config.settings.jitter_ms = fresh.jitter_ms
    print(f"settings delay_ms={fresh.delay_ms:g} jitter_ms={fresh.jitter_ms:g}", flush=True)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="delay_relay", description=__doc__.split("\n")[0])
    parser.add_argument("--listen", type=parse_address, required=True, metavar="HOST:PORT")
    parser.add_argument("--forward", type=parse_address, required=True, metavar="HOST:PORT")
    parser.add_argument("--delay-ms", type=float, required=True)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--udp", action="store_true", help="relay UDP on the same addresses too")
    parser.add_argument("--max-queued-bytes", type=int, default=DEFAULT_MAX_QUEUED_BYTES)
    parser.add_argument("--settings", type=Path, help="JSON re-read on SIGHUP")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    config = RelayConfig(
        listen=args.listen,
        forward=args.forward,
        settings=DelaySettings(args.delay_ms, args.jitter_ms),
        seed=args.seed,
        udp=args.udp,
        max_queued_bytes=args.max_queued_bytes,
        settings_file=args.settings,
    )
    asyncio.run(serve(config))
    return 0


if __name__ == "__main__":
    sys.exit(main())
