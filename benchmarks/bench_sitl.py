"""Benchmark of `sitl-fleet`: CPU of 50 vehicles at speedup 1, and whether 10 sustain speedup 10.

Each case starts a fleet process streaming to one listening ground-station socket (`--out`),
so every message is really built, encoded and sent. CPU is read from /proc/<pid>/stat over a
measuring window after a warm-up; the simulated-time rate from vehicle 1's time_boot_ms.

    .venv/bin/python -m benchmarks.bench_sitl [--window 10]
"""

from __future__ import annotations

import argparse
import os
import socket
import time
from dataclasses import dataclass

from agent.mavlink.codec import MavCodec, dialect
from sitl.process import FleetProcess
from tests.support.fleet import fleet_args

_TICKS = os.sysconf("SC_CLK_TCK")
_GPI = dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


@dataclass
class Result:
    vehicles: int
    speedup: float
    cpu_fraction: float
    sim_rate: float
    packets_per_s: float
    systems_seen: int


def run_case(n: int, speedup: float, warmup_s: float, window_s: float) -> Result:
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(0.2)
    port = listener.getsockname()[1]
    codec = MavCodec(255, 190)
    args = fleet_args(n, speedup)
    args += ["--out", f"udp:127.0.0.1:{port}"]
    with FleetProcess(args) as fleet:
        assert fleet.proc is not None
        pid = fleet.proc.pid

        def drain(until: float) -> tuple[int, set[int], list[tuple[float, int]]]:
            count, systems, stamps = 0, set(), []
            while time.monotonic() < until:
                try:
                    data = listener.recv(4096)
                except TimeoutError:
                    continue
                count += 1
                if len(data) > 10 and data[0] == 0xFD:
                    systems.add(data[5])
                    msg_id = data[7] | (data[8] << 8) | (data[9] << 16)
                    if data[5] == 1 and msg_id == _GPI:
                        for msg in codec.decode(data).messages:
                            stamps.append((time.monotonic(), int(msg.time_boot_ms)))
            return count, systems, stamps

        drain(time.monotonic() + warmup_s)
        cpu0, wall0 = cpu_seconds(pid), time.monotonic()
        count, systems, stamps = drain(wall0 + window_s)
        cpu1, wall1 = cpu_seconds(pid), time.monotonic()
    listener.close()
    sim_rate = 0.0
    if len(stamps) >= 2:
        (w0, s0), (w1, s1) = stamps[0], stamps[-1]
        sim_rate = (s1 - s0) / 1000.0 / (w1 - w0)
    return Result(
        vehicles=n,
        speedup=speedup,
        cpu_fraction=(cpu1 - cpu0) / (wall1 - wall0),
        sim_rate=sim_rate,
        packets_per_s=count / (wall1 - wall0),
        systems_seen=len(systems),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--window", type=float, default=10.0, help="measuring window, s")
    parser.add_argument("--warmup", type=float, default=2.0, help="warm-up before it, s")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores; physics 50 Hz; default telemetry rates")
    big = run_case(50, 1.0, args.warmup, args.window)
    print(
        f"50 vehicles @ speedup 1: CPU {big.cpu_fraction * 100:.1f} % of one core "
        f"({'OK' if big.cpu_fraction < 0.5 else 'OVER'} the 50 % bar), "
        f"{big.packets_per_s:.0f} packets/s to the GCS from {big.systems_seen} systems, "
        f"sim rate {big.sim_rate:.2f}x"
    )
    fast = run_case(10, 10.0, args.warmup, args.window)
    sustained = fast.sim_rate >= 0.95 * fast.speedup
    print(
        f"10 vehicles @ speedup 10: sim rate {fast.sim_rate:.2f}x "
        f"({'sustained' if sustained else 'NOT sustained'}), "
        f"CPU {fast.cpu_fraction * 100:.1f} % of one core, {fast.packets_per_s:.0f} packets/s"
    )


if __name__ == "__main__":
    main()
