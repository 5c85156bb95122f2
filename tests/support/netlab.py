"""A network lab on this machine: Linux network namespaces joined by veth links to a bridge,
with per-link loss, bandwidth caps and delay, for tests that need a real network (issue 13).

    with NetLab() as lab:                       # or the `netlab` fixture / `open_lab()`
        gcs, uav = lab.add_host("gcs"), lab.add_host("uav1")
        uav.set_loss(0.10)                      # 10 % of packets dropped each way
        uav.set_rate(250)                       # 250 kbit/s each way
        agent = uav.popen([".venv/bin/swarm-agent", ...])

Layout. Every host is a namespace `msl<pid>-<lab>-<name>` (creator pid, a per-process lab
counter, the host's name) with loopback up and one interface `eth0` holding an address of
`LAB_SUBNET` (10.77.0.0/24). The other end of its veth pair, `p<k>`, is a port of the bridge
`br0` in the lab's own switch namespace `msl<pid>-<lab>-switch`, so nothing is added to the
root namespace. Hosts have no default route: the only way out of a host is the lab's subnet
(and its multicast, routed on `eth0` for Zenoh's scouting). IPv6 is off in the lab so no
autoconfiguration chatter rides on capped or lossy links.

Impairments, all of a host's link and changeable while it runs:
- loss (`Host.set_loss`): nftables in the switch's namespace, on the bridge's forward hook,
  `numgen random mod 10000 < N drop` on the packets coming in from the host's port `p<k>` and
  on those going out to it, so a 10 % link drops 10 % of the packets in each direction, each
  independently (a packet between two lossy hosts crosses both links' rules). Dropped there,
  a packet is lost on the wire as on a radio link: the sender never learns of it (a drop in
  the host's own output hook would fail its send() with EPERM, and TCP would take it for a
  local error, not a loss). Only IPv4 is dropped, ARP never (a lost ARP stalls a host for a
  second, which no radio link's MAC does). The kernel's random numbers cannot be seeded: loss
  tests assert statistical bands, not exact counts.
- bandwidth (`Host.set_rate`): `tc qdisc tbf` on the host's `eth0` (its sending direction) and
  on the switch's `p<k>` (its receiving direction), so both directions are capped.
- delay with jitter (`Host.delay_inbound`, `Host.start_relay`): no netem on this kernel, so a
  `tests.support.delay_relay` process on the path; see that module for the placement and the
  one-way delay it gives.

Teardown (`NetLab.close`: the context manager, the fixture's finally and an atexit guard; it is
idempotent) ends every process the lab started by its own pid (its process group), kills what
is still inside the lab's namespaces, closes the sockets it made and deletes every namespace,
which takes the veths and the bridge with it. A lab also deletes leftovers of a crashed earlier
run: namespaces named `msl<pid>-...` whose creator pid is dead, and nothing else.

`lab_unavailable_reason()` says why the lab cannot run here (not root, no `ip netns`, no nft,
no tbf); the `netlab` fixture and `open_lab()` skip the test with it, or fail it when
`NETLAB_REQUIRED=1` is set (for a CI that must not skip silently).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import functools
import ipaddress
import itertools
import json
import os
import re
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

__all__ = [
    "LAB_SUBNET",
    "DelayRelay",
    "Host",
    "NetLab",
    "cleanup_leftover_labs",
    "lab_unavailable_reason",
    "netlab",
    "open_lab",
    "require_netlab",
]

LAB_SUBNET = ipaddress.IPv4Network("10.77.0.0/24")
NAME_PREFIX = "msl"
HOST_IFACE = "eth0"
BRIDGE = "br0"
SWITCH = "switch"
NETNS_DIR = Path("/run/netns")
REPO_ROOT = Path(__file__).resolve().parents[2]

_OUR_NETNS = re.compile(rf"^{NAME_PREFIX}(?P<pid>\d+)-")
_HOST_NAME = re.compile(r"^[a-z][a-z0-9_]{0,23}$")
_SBIN_PATH = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
_COMMAND_TIMEOUT_S = 15.0
_STOP_GRACE_S = 3.0
_RELAY_START_S = 10.0
_CLONE_NEWNET = 0x40000000
_CAP_NET_ADMIN, _CAP_SYS_ADMIN = 12, 21

# tbf: a burst of two full frames (or 10 ms of the rate, if larger) passes a frame whole and
# keeps the line busy between token refills (the kernel needs burst >= rate / HZ; 10 ms covers
# HZ >= 100), while a short burst keeps the cap a cap: at 250 kbit/s, 3 kB is 97 ms of line time.
# The queue behind it holds 100 ms of the rate, but never less than 4 frames so TCP can keep
# the link busy; more would only add queueing delay: a capped link drops the excess, like a
# radio link's short queue.
_NO_IPV6 = ["net.ipv6.conf.all.disable_ipv6=1", "net.ipv6.conf.default.disable_ipv6=1"]
_FRAME_BYTES = 1514
_TBF_BURST_S = 0.010
_TBF_QUEUE_S = 0.100

_lab_numbers = itertools.count(1)


def _tool(name: str) -> str | None:
    return shutil.which(name, path=_SBIN_PATH)


def _cmd(name: str) -> str:
    path = _tool(name)
    if path is None:
        raise FileNotFoundError(f"{name} not found (Debian: apt-get install nftables iproute2)")
    return path


def _run(argv: Sequence[str], *, input: str | None = None) -> subprocess.CompletedProcess[str]:
    """Runs a set-up command; its stderr is in the error when it fails."""
    done = subprocess.run(
        argv, input=input, capture_output=True, text=True, timeout=_COMMAND_TIMEOUT_S, check=False
    )
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({done.returncode}): {done.stderr.strip()}")
    return done


def _in_netns(netns: str, argv: Sequence[str]) -> list[str]:
    return [_cmd("ip"), "netns", "exec", netns, *argv]


# ---------------------------------------------------------------------------------------------
# Can the lab run here?


def _has_capabilities(*caps: int) -> bool:
    status = Path("/proc/self/status").read_text()
    match = re.search(r"^CapEff:\s*([0-9a-f]+)$", status, re.MULTILINE)
    effective = int(match.group(1), 16) if match else 0
    return all(effective >> cap & 1 for cap in caps)


@functools.cache
def lab_unavailable_reason() -> str | None:
    """None if the lab can run here, else why not. Tries it: a namespace, a veth, tbf, nft."""
    if not sys.platform.startswith("linux"):
        return "the network lab needs Linux network namespaces"
    # Root's effective set, checked rather than the uid: a container's root may lack them.
    if not _has_capabilities(_CAP_NET_ADMIN, _CAP_SYS_ADMIN):
        return "the network lab needs root: CAP_NET_ADMIN and CAP_SYS_ADMIN (for `ip netns`)"
    for tool, package in (("ip", "iproute2"), ("tc", "iproute2"), ("nft", "nftables")):
        if _tool(tool) is None:
            return f"the network lab needs `{tool}` (Debian package {package})"
    probe = f"{NAME_PREFIX}{os.getpid()}-probe"
    try:
        _probe(probe)
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        return f"the network lab cannot run here: {exc}"
    finally:
        subprocess.run([_cmd("ip"), "netns", "del", probe], capture_output=True, check=False)
    return None


def _probe(netns: str) -> None:
    ip, tc = _cmd("ip"), _cmd("tc")
    _run([ip, "netns", "add", netns])
    _run([ip, "-n", netns, "link", "add", "probe0", "type", "veth", "peer", "name", "probe1"])
    _run([tc, "-n", netns, "qdisc", "add", "dev", "probe0", "root", *_tbf_args(250.0)])
    _run(_in_netns(netns, [_cmd("nft"), "-f", "-"]), input=_loss_rules("probe0", 0.5))


def require_netlab() -> None:
    """Skips the calling test where the lab cannot run (fails it under NETLAB_REQUIRED=1)."""
    reason = lab_unavailable_reason()
    if reason is None:
        return
    if os.environ.get("NETLAB_REQUIRED") == "1":
        pytest.fail(f"NETLAB_REQUIRED=1 but {reason}")
    pytest.skip(reason)


# ---------------------------------------------------------------------------------------------
# Leftovers of crashed runs


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lab_namespaces() -> list[str]:
    """Names of the namespaces that look like this module's (`msl<pid>-...`)."""
    if not NETNS_DIR.is_dir():
        return []
    return sorted(name for name in os.listdir(NETNS_DIR) if _OUR_NETNS.match(name))


def cleanup_leftover_labs() -> list[str]:
    """Deletes the lab namespaces whose creator process is dead (a crashed run's), with whatever
    still runs inside them; returns their names. Live labs and other namespaces are left alone.
    (A dead creator's pid reused by a new process keeps its namespaces until that one ends.)"""
    removed = []
    for name in _lab_namespaces():
        match = _OUR_NETNS.match(name)
        assert match is not None
        if _pid_alive(int(match["pid"])):
            continue
        _kill_netns_processes(name)
        if _delete_netns(name):
            removed.append(name)
    return removed


def _netns_pids(netns: str) -> list[int]:
    done = subprocess.run(
        [_cmd("ip"), "netns", "pids", netns],
        capture_output=True,
        text=True,
        timeout=_COMMAND_TIMEOUT_S,
        check=False,
    )
    return [int(word) for word in done.stdout.split()] if done.returncode == 0 else []


def _kill_netns_processes(netns: str) -> None:
    """SIGKILLs every process inside one of our namespaces (each by its pid) and waits a little
    for them to go: only lab processes can be there, and they hold the namespace alive."""
    pids = _netns_pids(netns)
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + _STOP_GRACE_S
    while pids and time.monotonic() < deadline:
        # A zombie is gone enough; its parent (maybe a Popen of ours) reaps it, not us.
        pids = [pid for pid in pids if _pid_alive(pid) and not _is_zombie(pid)]
        time.sleep(0.02)


def _is_zombie(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rpartition(")")[2].split()[0] == "Z"


def _delete_netns(netns: str) -> bool:
    done = subprocess.run(
        [_cmd("ip"), "netns", "del", netns],
        capture_output=True,
        timeout=_COMMAND_TIMEOUT_S,
        check=False,
    )
    return done.returncode == 0


# ---------------------------------------------------------------------------------------------
# Impairment rules


def _loss_rules(port: str, share: float) -> str:
    """An nft transaction (applied atomically) for the switch's namespace that sets the loss of
    the link behind bridge port `port`, both ways. One base chain per port, so changing one
    link never touches another's rules."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"loss share must be in [0, 1], got {share}")
    # Basis points: whole percents are too coarse for shares like 2.5 %.
    threshold = round(share * 10000)
    chain = f"bridge netlab loss_{port}"
    lines = [
        "add table bridge netlab",
        f"add chain {chain} {{ type filter hook forward priority 0; policy accept; }}",
        f"flush chain {chain}",
    ]
    if threshold > 0:
        drop = f"ether type ip numgen random mod 10000 < {threshold} drop"
        lines += [
            f'add rule {chain} iifname "{port}" {drop}',
            f'add rule {chain} oifname "{port}" {drop}',
        ]
    return "\n".join(lines) + "\n"


def _tbf_args(rate_kbit: float) -> list[str]:
    rate_bytes_s = rate_kbit * 1000.0 / 8.0
    burst = max(2 * _FRAME_BYTES, round(rate_bytes_s * _TBF_BURST_S))
    limit = burst + max(4 * _FRAME_BYTES, round(rate_bytes_s * _TBF_QUEUE_S))
    return ["tbf", "rate", f"{rate_kbit:g}kbit", "burst", str(burst), "limit", str(limit)]


# ---------------------------------------------------------------------------------------------
# Sockets inside a namespace


@functools.cache
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _socket_in_netns(netns: str, family: int, kind: int) -> socket.socket:
    """A socket of the namespace `netns`, made by a short-lived thread that enters it: a socket
    keeps the namespace it was made in, and setns(CLONE_NEWNET) moves only the calling thread,
    so the rest of the process stays where it is."""
    made: list[socket.socket | BaseException] = []

    def make() -> None:
        try:
            fd = os.open(NETNS_DIR / netns, os.O_RDONLY | os.O_CLOEXEC)
            try:
                if _libc().setns(fd, _CLONE_NEWNET) != 0:
                    errno = ctypes.get_errno()
                    raise OSError(errno, f"setns({netns}): {os.strerror(errno)}")
            finally:
                os.close(fd)
            made.append(socket.socket(family, kind))
        except BaseException as exc:  # handed to the caller's thread
            made.append(exc)

    thread = threading.Thread(target=make, name=f"netns-{netns}", daemon=True)
    thread.start()
    thread.join()
    result = made[0]
    if isinstance(result, BaseException):
        raise result
    return result


# ---------------------------------------------------------------------------------------------
# The lab


class _LineReader:
    """Reads a child's stdout line by line with a deadline (no thread, no blocking read)."""

    def __init__(self, stream: Any) -> None:
        self.fd: int = stream.fileno()
        self.buffer = b""

    def line(self, timeout_s: float) -> str | None:
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as selector:
            selector.register(self.fd, selectors.EVENT_READ)
            while b"\n" not in self.buffer:
                left = deadline - time.monotonic()
                if left <= 0 or not selector.select(left):
                    return None
                chunk = os.read(self.fd, 4096)
                if not chunk:
                    return None  # the child closed its stdout (exited)
                self.buffer += chunk
        line, _, self.buffer = self.buffer.partition(b"\n")
        return line.decode(errors="replace")


class DelayRelay:
    """A running `tests.support.delay_relay` in a host's namespace."""

    def __init__(
        self, process: subprocess.Popen[bytes], settings_file: Path, ready_line: str
    ) -> None:
        self.process = process
        self.settings_file = settings_file
        self._stdout = _LineReader(process.stdout)
        fields = dict(word.split("=", 1) for word in ready_line.split()[1:])
        self.tcp_address: str = fields["tcp"]
        self.udp_address: str | None = fields.get("udp")

    @property
    def tcp_port(self) -> int:
        return int(self.tcp_address.rpartition(":")[2])

    def set_delay(self, delay_ms: float, jitter_ms: float = 0.0, timeout_s: float = 5.0) -> None:
        """Changes the delay of the running relay, connections kept; returns once it applies."""
        _write_settings(self.settings_file, delay_ms, jitter_ms)
        self.process.send_signal(signal.SIGHUP)
        expected = f"settings delay_ms={delay_ms:g} jitter_ms={jitter_ms:g}"
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            line = self._stdout.line(left)
            if line == expected:
                return
            if line is None:
                break
        raise RuntimeError(f"the relay did not confirm {expected!r}")

    def stop(self, timeout_s: float = _STOP_GRACE_S) -> int:
        """SIGTERM, then SIGKILL if it does not go; returns its exit code."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                return self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
        return self.process.wait(timeout_s)


def _write_settings(path: Path, delay_ms: float, jitter_ms: float) -> None:
    # Written aside and renamed so the relay never reads half a file.
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps({"delay_ms": delay_ms, "jitter_ms": jitter_ms}))
    partial.replace(path)


class Host:
    """One machine of the lab: a namespace with one link to the switch."""

    def __init__(self, lab: NetLab, name: str, netns: str, ip: str, switch_port: str) -> None:
        self.lab = lab
        self.name = name
        self.netns = netns
        self.ip = ip
        self.iface = HOST_IFACE
        self.switch_port = switch_port
        self.loss_share = 0.0
        self.rate_kbit: float | None = None

    def __repr__(self) -> str:
        return f"Host({self.name!r}, netns={self.netns!r}, ip={self.ip!r})"

    def command(self, argv: Sequence[str]) -> list[str]:
        """`argv` as run inside this host's namespace."""
        return _in_netns(self.netns, argv)

    def run(
        self, argv: Sequence[str], *, check: bool = True, timeout: float = 30.0, **kwargs: Any
    ) -> subprocess.CompletedProcess[str]:
        """Runs `argv` in this host to its end; output captured as text."""
        return subprocess.run(
            self.command(argv),
            check=check,
            timeout=timeout,
            capture_output=True,
            text=True,
            **kwargs,
        )

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        """Starts `argv` in this host (in a session of its own); the lab ends it at teardown."""
        return self.lab._track(self.command(argv), kwargs)

    def popen_python(self, module: str, *args: str, **kwargs: Any) -> subprocess.Popen[Any]:
        """Starts `python -m module args` from this repository in this host."""
        kwargs.setdefault("cwd", REPO_ROOT)
        env = dict(kwargs.pop("env", None) or os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
        return self.popen([sys.executable, "-m", module, *args], env=env, **kwargs)

    def socket(self, family: int = socket.AF_INET, kind: int = socket.SOCK_STREAM) -> socket.socket:
        """A socket of this host's network (closed by the lab at teardown if still open)."""
        return self.lab._track_socket(_socket_in_netns(self.netns, family, kind))

    def set_loss(self, share: float) -> None:
        """Drops a random `share` of the IP packets this host sends and as many it receives."""
        rules = _loss_rules(self.switch_port, share)
        _run(_in_netns(self.lab.switch_netns, [_cmd("nft"), "-f", "-"]), input=rules)
        self.loss_share = share

    def set_rate(self, kbit_s: float | None) -> None:
        """Caps the link at `kbit_s` each way (tbf on both veth ends); None lifts the cap."""
        ends = ((self.netns, self.iface), (self.lab.switch_netns, self.switch_port))
        for netns, dev in ends:
            if kbit_s is None:
                subprocess.run(
                    [_cmd("tc"), "-n", netns, "qdisc", "del", "dev", dev, "root"],
                    capture_output=True,
                    timeout=_COMMAND_TIMEOUT_S,
                    check=False,  # no cap to lift is fine
                )
            else:
                _run(
                    [
                        _cmd("tc"),
                        "-n",
                        netns,
                        "qdisc",
                        "replace",
                        "dev",
                        dev,
                        "root",
                        *_tbf_args(kbit_s),
                    ]
                )
        self.rate_kbit = kbit_s

    def start_relay(
        self,
        listen: str,
        forward: str,
        delay_ms: float,
        jitter_ms: float = 0.0,
        *,
        seed: int = 0,
        udp: bool = False,
    ) -> DelayRelay:
        """Starts a delay relay in this host from `listen` to `forward` (both HOST:PORT, as
        seen from this host); returns once it listens."""
        settings = self.lab.workdir / f"relay-{self.name}-{next(self.lab._relay_numbers)}.json"
        _write_settings(settings, delay_ms, jitter_ms)
        options = {
            "listen": listen,
            "forward": forward,
            "delay-ms": f"{delay_ms:g}",
            "jitter-ms": f"{jitter_ms:g}",
            "seed": str(seed),
            "settings": str(settings),
        }
        args = [word for key, value in options.items() for word in (f"--{key}", value)]
        if udp:
            args.append("--udp")
        process = self.popen_python("tests.support.delay_relay", *args, stdout=subprocess.PIPE)
        ready = _LineReader(process.stdout).line(_RELAY_START_S)
        if ready is None or not ready.startswith("ready "):
            raise RuntimeError(
                f"the delay relay in {self.name} did not start (exit {process.poll()})"
            )
        return DelayRelay(process, settings, ready)

    def delay_inbound(
        self,
        port: int,
        delay_ms: float,
        jitter_ms: float = 0.0,
        *,
        seed: int = 0,
        udp: bool = False,
    ) -> DelayRelay:
        """Delays every connection to this host's `port`, both directions: the service must
        listen on 127.0.0.1:`port` only; the relay takes `ip`:`port` and forwards to it."""
        return self.start_relay(
            f"{self.ip}:{port}", f"127.0.0.1:{port}", delay_ms, jitter_ms, seed=seed, udp=udp
        )


class NetLab:
    """A small lab network; use as a context manager (or `open_lab()`, the `netlab` fixture)."""

    def __init__(
        self, subnet: ipaddress.IPv4Network = LAB_SUBNET, stop_grace_s: float = _STOP_GRACE_S
    ) -> None:
        self.subnet = subnet
        self.stop_grace_s = stop_grace_s  # SIGTERM to SIGKILL at teardown
        self.prefix = f"{NAME_PREFIX}{os.getpid()}-{next(_lab_numbers)}-"
        self.switch_netns = self.prefix + SWITCH
        self.hosts: dict[str, Host] = {}
        self.workdir = Path(tempfile.mkdtemp(prefix=self.prefix))
        self.processes: list[subprocess.Popen[Any]] = []
        self._namespaces: list[str] = []  # recorded before creation, so a half-made one goes too
        self._sockets: list[socket.socket] = []
        self._addresses = iter(subnet.hosts())
        self._port_numbers = itertools.count(1)
        self._relay_numbers = itertools.count(1)
        self._started = False
        self._closed = False
        atexit.register(self.close)

    def __enter__(self) -> NetLab:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def namespaces(self) -> list[str]:
        return list(self._namespaces)

    def start(self) -> None:
        """Deletes crashed runs' leftovers, then makes the switch: a bridge in its namespace."""
        if self._closed:
            raise RuntimeError("this lab is closed")
        if self._started:
            return
        self._started = True
        cleanup_leftover_labs()
        try:
            self._add_netns(self.switch_netns)
            ip = _cmd("ip")
            _run([ip, "-n", self.switch_netns, "link", "add", BRIDGE, "type", "bridge"])
            _run([ip, "-n", self.switch_netns, "link", "set", BRIDGE, "up"])
        except BaseException:
            self.close()
            raise

    def add_host(self, name: str) -> Host:
        """A new host on the switch, with the next free address of the subnet."""
        if not _HOST_NAME.match(name) or name == SWITCH or name in self.hosts:
            raise ValueError(f"bad or taken host name {name!r}")
        self.start()
        netns = self.prefix + name
        port = f"p{next(self._port_numbers)}"
        address = str(next(self._addresses))
        try:
            self._add_netns(netns)
            self._wire_host(netns, port, address)
        except BaseException:
            self.close()
            raise
        host = Host(self, name, netns, address, port)
        self.hosts[name] = host
        return host

    def host(self, name: str) -> Host:
        return self.hosts[name]

    def _add_netns(self, netns: str) -> None:
        self._namespaces.append(netns)
        _run([_cmd("ip"), "netns", "add", netns])
        _run(_in_netns(netns, [_cmd("sysctl"), "-qw", *_NO_IPV6]))

    def _wire_host(self, netns: str, port: str, address: str) -> None:
        ip, sw = _cmd("ip"), self.switch_netns
        prefix_len = self.subnet.prefixlen
        peer = ["peer", "name", HOST_IFACE, "netns", netns]
        steps = [
            [ip, "-n", sw, "link", "add", port, "type", "veth", *peer],
            [ip, "-n", sw, "link", "set", port, "master", BRIDGE, "up"],
            [ip, "-n", netns, "link", "set", "lo", "up"],
            [ip, "-n", netns, "addr", "add", f"{address}/{prefix_len}", "dev", HOST_IFACE],
            [ip, "-n", netns, "link", "set", HOST_IFACE, "up"],
            # Multicast stays on the lab link (Zenoh scouts on 224.0.0.224); still no default.
            [ip, "-n", netns, "route", "add", "224.0.0.0/4", "dev", HOST_IFACE],
        ]
        for step in steps:
            _run(step)

    def _track(self, argv: list[str], kwargs: dict[str, Any]) -> subprocess.Popen[Any]:
        if self._closed:
            raise RuntimeError("this lab is closed")
        # A session of its own: teardown signals its whole process group by the child's pid.
        kwargs["start_new_session"] = True
        process: subprocess.Popen[Any] = subprocess.Popen(argv, **kwargs)
        self.processes.append(process)
        return process

    def _track_socket(self, sock: socket.socket) -> socket.socket:
        self._sockets.append(sock)
        return sock

    def close(self) -> None:
        """Ends the lab's processes, closes its sockets, deletes its namespaces; idempotent.
        Raises after trying everything if a namespace could not be deleted."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self._stop_processes()
        for sock in self._sockets:
            sock.close()
        failed = []
        for netns in reversed(self._namespaces):
            _kill_netns_processes(netns)  # what its processes started and left behind
            if (NETNS_DIR / netns).exists() and not _delete_netns(netns):
                failed.append(netns)
        shutil.rmtree(self.workdir, ignore_errors=True)
        if failed:
            raise RuntimeError(f"network lab: could not delete namespaces {failed}")

    def _stop_processes(self) -> None:
        """SIGTERM to every live process group we started, SIGKILL to what is left after the
        grace time. Groups of already reaped children are skipped: their pid may be reused."""
        live = [p for p in self.processes if p.poll() is None]
        _signal_groups(live, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_grace_s
        for process in live:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(max(0.0, deadline - time.monotonic()))
        stubborn = [p for p in live if p.poll() is None]
        _signal_groups(stubborn, signal.SIGKILL)
        for process in stubborn:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(_STOP_GRACE_S)
        for process in self.processes:
            for stream in (process.stdin, process.stdout, process.stderr):
                if stream is not None:
                    stream.close()


def _signal_groups(processes: Sequence[subprocess.Popen[Any]], signum: int) -> None:
    for process in processes:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signum)


# ---------------------------------------------------------------------------------------------
# pytest


def open_lab() -> Iterator[NetLab]:
    """The body of a lab fixture: `yield from open_lab()`. Skips where the lab cannot run; the
    lab is torn down when the test ends, passed or failed."""
    require_netlab()
    lab = NetLab()
    try:
        lab.start()
        yield lab
    finally:
        lab.close()


@pytest.fixture
def netlab() -> Iterator[NetLab]:
    """A fresh lab per test (for a conftest.py: `from tests.support.netlab import netlab`)."""
    yield from open_lab()
