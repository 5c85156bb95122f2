"""The network lab (`tests.support.netlab`) and its delaying relay (`tests.support.delay_relay`)
measured with plain sockets between lab hosts: reachability and isolation, loss, bandwidth cap,
delay, teardown. Traffic stays inside the namespaces each test makes; the relay's own units
(schedule, backpressure) run on socket pairs, no network at all."""

from __future__ import annotations

import asyncio
import math
import os
import random
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest

from tests.support import netlab as netlab_module
from tests.support.delay_relay import (
    DelaySettings,
    StreamDirection,
    StreamSchedule,
    added_delay_s,
    parse_address,
)
from tests.support.netlab import (
    LAB_SUBNET,
    Host,
    NetLab,
    cleanup_leftover_labs,
    open_lab,
    require_netlab,
)

PORT = 7447  # Zenoh's; any port does, every lab has its own namespaces
SO_RCVBUFFORCE = 33  # Linux's; the socket module does not name it (root may pass rmem_max)


@pytest.fixture
def lab() -> Iterator[NetLab]:
    yield from open_lab()


@pytest.fixture
def pair(lab: NetLab) -> tuple[Host, Host]:
    return lab.add_host("a"), lab.add_host("b")


# ---------------------------------------------------------------------------------------------
# socket helpers (every wait has a timeout, every loop a count)


def tcp_listener(host: Host, ip: str, port: int = PORT) -> socket.socket:
    listener = host.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind((ip, port))
    listener.listen(4)
    listener.settimeout(5.0)
    return listener


def tcp_connect(host: Host, ip: str, port: int = PORT) -> socket.socket:
    sock = host.socket()
    sock.settimeout(5.0)
    sock.connect((ip, port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def udp_socket(host: Host, ip: str, port: int = 0) -> socket.socket:
    sock = host.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # Room for every test datagram: a drop must be the lab's, never a full receive buffer.
    sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 8 << 20)
    sock.bind((ip, port))
    return sock


def recv_exactly(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        if not chunk:
            raise ConnectionError(f"closed after {len(data)} of {size} bytes")
        data += chunk
    return data


def count_datagrams(sock: socket.socket, quiet_s: float = 0.3) -> int:
    """Datagrams waiting and arriving until `quiet_s` passes without one."""
    sock.settimeout(quiet_s)
    count = 0
    for _ in range(100_000):
        try:
            sock.recv(2048)
        except TimeoutError:
            return count
        count += 1
    return count


def send_datagrams(sock: socket.socket, to: tuple[str, int], n: int) -> None:
    for k in range(n):
        sock.sendto(k.to_bytes(4, "big") * 8, to)
        if k % 20 == 19:
            time.sleep(0.0005)  # paced: the veth backlog never overflows


@dataclass
class EchoServer:
    """TCP echo on a listener, one thread per connection; notes when each chunk arrived."""

    listener: socket.socket
    arrivals: list[tuple[float, bytes]] = field(default_factory=list)
    threads: list[threading.Thread] = field(default_factory=list)

    def start(self) -> EchoServer:
        self._spawn(self._accept)
        return self

    def _spawn(self, target: object, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, daemon=True)  # type: ignore[arg-type]
        thread.start()
        self.threads.append(thread)

    def _accept(self) -> None:
        for _ in range(8):
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            self._spawn(self._echo, conn)

    def _echo(self, conn: socket.socket) -> None:
        conn.settimeout(10.0)
        with conn:
            for _ in range(10_000):
                try:
                    data = conn.recv(65536)
                except OSError:
                    return
                if not data:
                    return
                self.arrivals.append((time.monotonic(), data))
                conn.sendall(data)


def binomial_band(n: int, p: float, sigmas: float = 5.0) -> tuple[float, float]:
    """The share of `n` Bernoulli(p) trials falls in this band but for odds below 1e-6."""
    spread = sigmas * math.sqrt(p * (1 - p) / n)
    return p - spread, p + spread


# ---------------------------------------------------------------------------------------------
# layout and isolation


def test_hosts_reach_each_other_and_nothing_outside_the_lab(lab: NetLab) -> None:
    root_links_before = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    a, b = lab.add_host("a"), lab.add_host("b")
    assert {a.ip, b.ip} <= {str(ip) for ip in LAB_SUBNET.hosts()} and a.ip != b.ip
    assert a.netns.startswith(lab.prefix) and b.netns.startswith(lab.prefix)

    with tcp_listener(b, b.ip) as listener, tcp_connect(a, b.ip) as client:
        conn, peer = listener.accept()
        with conn:
            client.sendall(b"ping")
            assert recv_exactly(conn, 4) == b"ping" and peer[0] == a.ip

    for host in (a, b):
        routes = host.run(["ip", "-4", "route"]).stdout
        assert "default" not in routes, routes
        assert "127.0.0.1" in host.run(["ip", "-4", "addr", "show", "lo"]).stdout
        # connect() on UDP only asks the routing table: nothing is sent anywhere.
        for outside in ("192.0.2.1", "198.51.100.1", "10.78.0.1"):
            with (
                host.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe,
                pytest.raises(OSError, match="unreachable"),
            ):
                probe.connect((outside, 9))
    # The switch has no address, and the root namespace gained no interface.
    switch_addresses = subprocess.run(
        ["ip", "-n", lab.switch_netns, "-4", "-o", "addr"], capture_output=True, text=True
    ).stdout
    assert not switch_addresses.strip()
    assert subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout == (
        root_links_before
    )


def test_two_labs_at_once_share_addresses_but_never_a_wire(lab: NetLab) -> None:
    a1, b1 = lab.add_host("a"), lab.add_host("b")
    with NetLab() as other:
        a2, b2 = other.add_host("a"), other.add_host("b")
        assert (a1.ip, b1.ip) == (a2.ip, b2.ip) and not set(lab.namespaces) & set(other.namespaces)
        with udp_socket(b1, b1.ip, PORT) as at_b1, udp_socket(b2, b2.ip, PORT) as at_b2:
            with a1.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
                for _ in range(5):
                    sender.sendto(b"lab one", (b1.ip, PORT))
            assert count_datagrams(at_b1, 0.2) == 5
            assert count_datagrams(at_b2, 0.2) == 0


# ---------------------------------------------------------------------------------------------
# loss


def test_loss_share_each_way_and_changed_at_run_time(pair: tuple[Host, Host]) -> None:
    a, b = pair
    n, share = 2000, 0.30
    a.set_loss(share)
    low, high = binomial_band(n, 1 - share)  # nft's random numbers cannot be seeded
    with udp_socket(a, a.ip, PORT) as at_a, udp_socket(b, b.ip, PORT) as at_b:
        send_datagrams(at_a, (b.ip, PORT), n)  # dropped by a's egress rule
        sent_share = count_datagrams(at_b) / n
        send_datagrams(at_b, (a.ip, PORT), n)  # dropped by a's ingress rule
        received_share = count_datagrams(at_a) / n
        print(f"loss 30 %: a->b delivered {sent_share:.3f}, b->a {received_share:.3f}")
        assert low <= sent_share <= high
        assert low <= received_share <= high

        a.set_loss(0.0)  # lifted while the sockets stay open
        send_datagrams(at_a, (b.ip, PORT), 500)
        assert count_datagrams(at_b) == 500


def test_loss_rules_reject_a_share_outside_0_to_1(pair: tuple[Host, Host]) -> None:
    with pytest.raises(ValueError, match="loss share"):
        pair[0].set_loss(1.5)


# ---------------------------------------------------------------------------------------------
# bandwidth


@dataclass(frozen=True)
class Transfer:
    goodput_kbit: float  # from the first 10 % (past the tbf burst and slow start) to the end
    seconds: float  # the whole transfer, connect to last byte


def transfer(sender: Host, receiver: Host, size: int, port: int) -> Transfer:
    """A TCP transfer of `size` bytes from `sender` to `receiver`, timed at the receiver."""
    marks: dict[str, float] = {}
    with tcp_listener(receiver, receiver.ip, port) as listener:

        def receive() -> None:
            conn, _ = listener.accept()
            conn.settimeout(10.0)
            with conn:
                got = 0
                while got < size:
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    got += len(chunk)
                    if got >= size // 10 and "start" not in marks:
                        marks["start"], marks["start_bytes"] = time.monotonic(), got
                marks["end"] = time.monotonic()

        thread = threading.Thread(target=receive, daemon=True)
        thread.start()
        began = time.monotonic()
        with tcp_connect(sender, receiver.ip, port) as client:
            client.settimeout(15.0)
            client.sendall(bytes(size))
            thread.join(15.0)
    assert "end" in marks, "transfer did not finish"
    steady_s = max(marks["end"] - marks["start"], 1e-6)
    goodput = (size - marks["start_bytes"]) * 8 / 1000 / steady_s
    return Transfer(goodput, marks["end"] - began)


@pytest.mark.slow
def test_bandwidth_cap_both_ways(pair: tuple[Host, Host]) -> None:
    a, b = pair
    rate_kbit, size = 250.0, 60_000  # about 2 s each way
    a.set_rate(rate_kbit)
    up = transfer(a, b, size, PORT)  # tbf on a's eth0
    down = transfer(b, a, size, PORT + 1)  # tbf on the switch's port to a
    print(
        f"cap 250 kbit/s: goodput a->b {up.goodput_kbit:.1f} kbit/s, b->a "
        f"{down.goodput_kbit:.1f} kbit/s; 60 kB in {up.seconds:.2f} s, {down.seconds:.2f} s"
    )
    # TCP/IP/Ethernet headers take 4 % of a full frame, so goodput sits a little under the cap.
    for capped in (up, down):
        assert 0.80 * rate_kbit <= capped.goodput_kbit <= 1.02 * rate_kbit
        assert capped.seconds >= 0.9 * size * 8 / 1000 / rate_kbit
    a.set_rate(None)  # lifted: the same transfer takes a blink
    assert transfer(a, b, size, PORT + 2).seconds < 0.1 * up.seconds


# ---------------------------------------------------------------------------------------------
# delay


@pytest.mark.slow
def test_relay_delays_tcp_both_ways_in_order(pair: tuple[Host, Host]) -> None:
    a, b = pair
    relay = b.delay_inbound(PORT, delay_ms=200, jitter_ms=50, seed=13)
    echo = EchoServer(tcp_listener(b, "127.0.0.1")).start()
    one_way, round_trips = [], []
    with tcp_connect(a, b.ip) as client:
        for k in range(10):
            echo.arrivals.clear()
            sent = time.monotonic()
            client.sendall(k.to_bytes(2, "big"))
            assert recv_exactly(client, 2) == k.to_bytes(2, "big")
            round_trips.append(time.monotonic() - sent)
            one_way.append(echo.arrivals[0][0] - sent)
        print(
            f"relay 200 +- 50 ms: one way {1000 * min(one_way):.0f}..{1000 * max(one_way):.0f} "
            f"ms, round trip {1000 * min(round_trips):.0f}..{1000 * max(round_trips):.0f} ms, "
            f"mean {1000 * sum(round_trips) / len(round_trips):.0f} ms"
        )
        assert all(0.150 <= t <= 0.275 for t in one_way), one_way
        assert all(0.300 <= t <= 0.550 for t in round_trips), round_trips
        assert 0.340 <= sum(round_trips) / len(round_trips) <= 0.460

        # Jitter never reorders a stream: 200 numbered chunks sent back to back come back whole.
        stream = b"".join(k.to_bytes(2, "big") * 50 for k in range(200))
        for k in range(200):
            client.sendall(stream[k * 100 : (k + 1) * 100])
        client.settimeout(10.0)
        assert recv_exactly(client, len(stream)) == stream

        # Changed on the running connection.
        relay.set_delay(50, 0)
        sent = time.monotonic()
        client.sendall(b"ok")
        assert recv_exactly(client, 2) == b"ok"
        assert 0.095 <= time.monotonic() - sent <= 0.200
    assert relay.stop() == 0


@pytest.mark.slow
def test_relay_delays_udp_datagrams(pair: tuple[Host, Host]) -> None:
    a, b = pair
    relay = b.delay_inbound(PORT, delay_ms=200, jitter_ms=50, seed=5, udp=True)
    assert relay.udp_address == f"{b.ip}:{PORT}"
    with udp_socket(b, "127.0.0.1", PORT) as service, udp_socket(a, a.ip) as client:
        service.settimeout(2.0)
        client.settimeout(2.0)
        round_trips = []
        for k in range(5):
            sent = time.monotonic()
            client.sendto(bytes([k]), (b.ip, PORT))
            data, origin = service.recvfrom(64)  # from the relay's session socket
            service.sendto(data, origin)
            assert client.recvfrom(64) == (bytes([k]), (b.ip, PORT))
            round_trips.append(time.monotonic() - sent)
    print(f"udp relay 200 +- 50 ms: round trips {[round(1000 * t) for t in round_trips]} ms")
    assert all(0.300 <= t <= 0.550 for t in round_trips), round_trips


def test_relay_survives_a_reset_and_stops_on_sigterm(pair: tuple[Host, Host]) -> None:
    a, b = pair
    relay = b.delay_inbound(PORT, delay_ms=20)
    EchoServer(tcp_listener(b, "127.0.0.1")).start()
    with tcp_connect(a, b.ip) as rude:
        rude.sendall(b"x" * 1000)
        # Linger 0: close() sends a reset instead of a FIN, mid-stream.
        rude.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    time.sleep(0.1)
    assert relay.process.poll() is None
    with tcp_connect(a, b.ip) as polite:
        polite.sendall(b"hello")
        assert recv_exactly(polite, 5) == b"hello"
    started = time.monotonic()
    assert relay.stop() == 0
    assert time.monotonic() - started < 2.0


def test_relay_refuses_by_reset_when_the_service_is_absent(pair: tuple[Host, Host]) -> None:
    a, b = pair
    relay = b.delay_inbound(PORT, delay_ms=10)  # nothing listens on 127.0.0.1:PORT
    with tcp_connect(a, b.ip) as client:
        client.settimeout(3.0)
        with pytest.raises(ConnectionError):
            client.sendall(b"?")
            if not client.recv(1):
                raise ConnectionResetError("closed")
    assert relay.process.poll() is None


# ---------------------------------------------------------------------------------------------
# teardown


def _netns_names() -> set[str]:
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in listing.splitlines() if line.strip()}


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


def test_teardown_leaves_nothing_after_an_exception() -> None:
    require_netlab()
    root_links_before = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    with pytest.raises(RuntimeError, match="inside the lab"), NetLab(stop_grace_s=0.5) as lab:
        a, b = lab.add_host("a"), lab.add_host("b")
        a.set_loss(0.1)
        a.set_rate(500)
        relay = b.delay_inbound(PORT, 100, 10)
        # A process that ignores SIGTERM and one that leaves a child behind in the namespace.
        stubborn = a.popen(["sh", "-c", "trap '' TERM; sleep 60"])
        parent = b.popen(["sh", "-c", "sleep 60 & wait"])
        sock = a.socket()
        time.sleep(0.2)
        orphans = [int(p) for p in b.run(["ip", "netns", "pids", b.netns]).stdout.split()]
        pids = {stubborn.pid, parent.pid, relay.process.pid, *orphans}
        raise RuntimeError("a test failing inside the lab")
    assert lab.closed and sock.fileno() == -1
    assert not {name for name in _netns_names() if name.startswith(lab.prefix)}
    assert not [pid for pid in pids if _alive(pid)]
    assert subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout == (
        root_links_before
    )
    lab.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        lab.add_host("c")


def test_cleanup_removes_only_crashed_labs_namespaces() -> None:
    require_netlab()
    finished = subprocess.Popen(["true"])
    finished.wait()  # its pid is now dead: a crashed lab's creator
    crashed = f"msl{finished.pid}-1-uav"
    live = f"msl{os.getpid()}-9999-uav"
    foreign = f"mslx-not-ours-{finished.pid}"
    made = [crashed, live, foreign]
    try:
        for name in made:
            subprocess.run(["ip", "netns", "add", name], check=True, timeout=10)
        sleeper = subprocess.Popen(["ip", "netns", "exec", crashed, "sleep", "60"])
        time.sleep(0.1)
        removed = cleanup_leftover_labs()
        assert crashed in removed and live not in removed and foreign not in removed
        assert live in _netns_names() and foreign in _netns_names()
        assert sleeper.wait(5) != 0  # what ran in the crashed lab was ended
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def test_skips_with_the_reason_where_the_lab_cannot_run(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(netlab_module, "lab_unavailable_reason", lambda: "no namespaces here")
    monkeypatch.delenv("NETLAB_REQUIRED", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no namespaces here"):
        require_netlab()
    monkeypatch.setenv("NETLAB_REQUIRED", "1")
    with pytest.raises(pytest.fail.Exception, match="NETLAB_REQUIRED=1 but no namespaces"):
        require_netlab()


# ---------------------------------------------------------------------------------------------
# the relay's parts, no network


def test_added_delay_is_delay_plus_jitter_never_negative() -> None:
    rng = random.Random(1)
    draws = [added_delay_s(DelaySettings(200, 50), rng) for _ in range(2000)]
    assert 0.150 <= min(draws) < 0.155 and 0.245 < max(draws) <= 0.250
    assert abs(sum(draws) / len(draws) - 0.200) < 0.003
    assert min(added_delay_s(DelaySettings(10, 50), rng) for _ in range(200)) == 0.0
    with pytest.raises(ValueError):
        DelaySettings(-1)


def test_stream_schedule_keeps_order_under_jitter() -> None:
    schedule = StreamSchedule(DelaySettings(100, 90), random.Random(2))
    arrivals = [k * 0.001 for k in range(500)]
    dues = [schedule.due(t) for t in arrivals]
    assert dues == sorted(dues)
    assert all(due >= t + 0.010 for due, t in zip(dues, arrivals, strict=True))


def test_parse_address() -> None:
    assert parse_address("10.77.0.2:7447") == ("10.77.0.2", 7447)
    with pytest.raises(Exception, match="HOST:PORT"):
        parse_address("7447")


def test_stream_direction_backpressure_bounds_its_queue() -> None:
    """A stalled reader: the direction queues at most its cap, then stops reading; once the
    reader drains, every byte comes out in order and no earlier than the delay."""
    cap, total = 64 * 1024, 1 << 20
    payload = random.Random(3).randbytes(total)

    async def scenario() -> tuple[StreamDirection, bytes, float]:
        loop = asyncio.get_running_loop()
        feed, relay_in = socket.socketpair()
        relay_out, drain = socket.socketpair()
        for sock in (feed, drain):
            sock.setblocking(False)
        # Both pairs kept: a stream writer left to the collector closes its socket.
        reader, reader_w = await asyncio.open_unix_connection(sock=relay_in)
        writer_r, writer = await asyncio.open_unix_connection(sock=relay_out)
        schedule = StreamSchedule(DelaySettings(50), random.Random(4))
        direction = StreamDirection(reader, writer, schedule, max_queued_bytes=cap)
        run = asyncio.create_task(direction.run())
        started = loop.time()
        feeding = asyncio.create_task(loop.sock_sendall(feed, payload))
        await asyncio.sleep(0.5)  # nobody reads `drain` yet
        assert not feeding.done(), "the relay must stop reading while its queue is full"
        received = bytearray()
        first_at = 0.0
        while len(received) < total and loop.time() - started < 10.0:
            chunk = await asyncio.wait_for(loop.sock_recv(drain, 65536), 5.0)
            first_at = first_at or loop.time() - started
            received += chunk
        await feeding
        feed.shutdown(socket.SHUT_WR)
        await asyncio.wait_for(run, 5.0)
        for sock in (feed, drain):
            sock.close()
        writer.close()
        reader_w.close()
        del writer_r
        return direction, bytes(received), first_at

    direction, received, first_at = asyncio.run(scenario())
    assert direction.peak_queued_bytes <= cap
    assert received == payload
    assert first_at >= 0.045
