"""Benchmark of the live ground station: does `swarm-gcs run` keep up with 50 vehicles' telemetry
and their agents' bus traffic at speed-up 1, and at what CPU? (issue 5)

- A real `sitl-fleet` hosts 50 vehicles (speed-up 1, default telemetry rates) at a 50-aircraft
  start disc of s1_n10. They stay on the ground: the telemetry rates are the same as in flight.
- 50 agents do not fit on this machine, so one publisher process (this script, `--publisher`)
  emulates their bus traffic: per agent id a StateMessage and a DiagMessage (10 predicted points)
  at 5 Hz, the ids spread over the period, seq increasing by one, over Zenoh on explicit
  loopback tcp endpoints (multicast scouting off).
- This process runs the GCS's own flight loop, `gcs.live.flight_step` (poll, contact checks,
  topology + metrics + frame per tick, recording), on a `LiveRun` built as `swarm-gcs run`
  builds it: `MavlinkWatch` over the 50 UDP links, a Bus session, a `DiagFeed` feeding a
  DiagLog, and `live_recorder` writing a real .rrd. Only the agents are stand-ins.

Drops are counted from sequence numbers: the MAVLink header seq per link (0..255, wrapping; only
this GCS talks to the vehicles, so a gap is a message lost on the way to it) and the state and
diag seq per agent id. GLOBAL_POSITION_INT received against what the vehicle's own clock says it
sent is shown too (a shortfall there without seq gaps is the fleet lagging, not the GCS). The
loop's lag: ticks skipped (a poll that spans several tick periods of vehicle time yields one
frame) and the longest loop iteration; the recorder's own thread, and frames it dropped being
behind. The bar: no message missing by seq, no tick skipped, GCS CPU under 50 % of one core.

--agent-rates asks every vehicle for position and attitude at 20 Hz, as each swarm-agent does in
`swarm-gcs run`; this SITL's rates are per vehicle, so there the GCS gets 20 Hz too.

    .venv/bin/python -m benchmarks.bench_gcs [--window 30] [--warmup 5] [--agent-rates]
                                            [--profile FILE] [--pairwise-max-n N]
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import json
import math
import os
import pstats
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from agent import frames
from agent.bus import Bus, BusSettings, wire
from agent.bus.session import SwarmEmulator
from agent.mavlink.codec import dialect
from agent.mavlink.messages import STREAMED
from agent.scenario import Scenario, initial_states, load_scenario
from gcs.launch import JoinedSwarm, free_port
from gcs.live import (
    GCS_BUS_ID,
    DiagFeed,
    DiagLog,
    LiveRun,
    MavlinkWatch,
    flight_step,
    live_recorder,
    packet_header,
)
from gcs.metrics import RunMetrics
from gcs.sim import mission_geometry
from sitl.process import FleetProcess
from sitl.telemetry import DEFAULT_RATES_HZ
from tests.support.fleet import placed_fleet_args
from tests.support.mavlink import UdpClient
from tests.support.swarm import read_rss_mb

ROOT = Path(__file__).resolve().parents[1]
_TICKS = os.sysconf("SC_CLK_TCK")
AGENT_RATE_HZ = 5.0
"""The agents' tick rate (sample_period_s = 0.2): one state and one diag per tick."""
AGENT_STREAM_HZ = 20.0
"""What each swarm-agent asks its vehicle for (`--stream-rate` default) with --agent-rates."""
CPU_BAR = 0.5
"""GCS CPU bar, fraction of one core: this 2-core machine also hosts the fleet."""
SETUP_TIMEOUT_S = 60.0


def cpu_seconds(pid: int, tid: int | None = None) -> float:
    """User + system CPU time of a process (or of its thread `tid`), from /proc (Linux)."""
    with open(f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def udp_drops(pid: int) -> int:
    """Datagrams the kernel dropped on the process's UDP sockets (full receive buffers): the
    `drops` column of /proc/net/udp for the socket inodes among the process's fds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
            if link.startswith("socket:["):
                inodes.add(int(link[8:-1]))
    total = 0
    with open(f"/proc/{pid}/net/udp") as f:
        next(f)
        for line in f:
            parts = line.split()
            if int(parts[9]) in inodes:
                total += int(parts[12])
    return total


def load_average() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def bench_scenario(n: int) -> Scenario:
    """s1_n10 with n aircraft, in a start disc wide enough to draw them 20 m apart quickly."""
    base = load_scenario(ROOT / "configs/scenarios/s1_n10.toml")
    swarm = replace(base.swarm, n=n, start_radius_m=max(70.0, 20.0 * math.sqrt(n) + 10.0))
    return replace(base, name=f"bench_n{n}", swarm=swarm, duration_s=1e6)


# --- the emulated agents ------------------------------------------------------------------------


def run_publisher(args: argparse.Namespace) -> int:
    """Publish n agents' states and diags at `rate` Hz each until SIGTERM; print a JSON report."""
    scenario = bench_scenario(args.n)
    starts = initial_states(scenario, args.seed)
    origin = frames.GeoPoint(*scenario.geo.origin)
    altitude = scenario.geo.altitude_m
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    settings = BusSettings(listen=(args.listen,), connect=(args.connect,))
    emulator = SwarmEmulator(settings, args.swarm, range(1, args.n + 1))
    published: Counter[int] = Counter()
    late = 0
    # Agents tick independently: spread the ids evenly over the period instead of bursting.
    slot_s = 1.0 / args.rate / args.n
    started = time.monotonic()
    next_slot = started
    i = 0
    while not stop.is_set():
        delay = next_slot - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif -delay > slot_s:
            late += 1
        k = i % args.n + 1
        x, y, speed, psi = (float(v) for v in starts[k - 1])
        point = frames.enu_to_geodetic(x, y, altitude, origin)
        seq = published[k] + 1
        boot_ms = int((time.monotonic() - started) * 1000.0)
        vx, vy = speed * math.cos(psi), speed * math.sin(psi)
        state = wire.StateMessage(
            k, seq, boot_ms, x, y, point.lat_deg, point.lon_deg, point.alt_m, speed, psi, vx, vy,
            "guiding",
        )  # fmt: skip
        step = 1.0 / args.rate
        predicted = tuple((x + vx * step * j, y + vy * step * j) for j in range(1, 11))
        neighbours = tuple((k + d - 1) % args.n + 1 for d in range(1, 6))
        diag = wire.DiagMessage(
            k, seq, boot_ms, "guiding", tick_ms=2.1, solver_ms=1.4, solver_status="solved",
            slack_used=False, fallback=False, active_constraints=2,
            visible_neighbours=neighbours, predicted=predicted, missed_deadlines=0,
        )  # fmt: skip
        emulator.publish(state, diag)
        published[k] += 1
        i += 1
        next_slot += slot_s
    elapsed = time.monotonic() - started
    emulator.close()
    report = {"published": dict(published), "late_slots": late, "elapsed_s": elapsed}
    print(json.dumps(report), flush=True)
    return 0


# --- counting what the GCS receives -------------------------------------------------------------


@dataclass
class SeqCounter:
    """Messages received and missing (sequence gaps) per sender; thread-safe."""

    modulo: int | None = None
    """MAVLink's seq wraps at 256; the bus's never wraps."""
    received: Counter[int] = field(default_factory=Counter)
    missing: Counter[int] = field(default_factory=Counter)
    last: dict[int, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, sender: int, seq: int) -> None:
        with self.lock:
            self.received[sender] += 1
            last = self.last.get(sender)
            if last is not None:
                gap = seq - last - 1
                if self.modulo is not None:
                    gap %= self.modulo
                self.missing[sender] += max(gap, 0)
            self.last[sender] = seq

    def reset(self) -> None:
        with self.lock:
            self.received.clear()
            self.missing.clear()
            self.last.clear()

    def totals(self) -> tuple[int, int]:
        with self.lock:
            return sum(self.received.values()), sum(self.missing.values())


class CountingWatch(MavlinkWatch):
    """gcs.live's MavlinkWatch, counting every datagram's header seq (this SITL sends one
    packet a datagram) and the GLOBAL_POSITION_INT received against the vehicle's own clock."""

    def __init__(
        self, addresses: dict[int, tuple[str, int]], origin: frames.GeoPoint, gpi_hz: float
    ) -> None:
        super().__init__(addresses, origin)
        self.gpi_period_ms = 1000.0 / gpi_hz
        self.seqs = SeqCounter(modulo=256)
        self.gpi: dict[int, tuple[int, int, int]] = {}
        """Per vehicle: first and last time_boot_ms, count."""

    def receive(self, k: int, data: bytes, now: float) -> bool:
        header = packet_header(data)
        if header is not None:
            self.seqs.add(k, header.seq)
        moved = super().receive(k, data, now)
        if moved:  # a GLOBAL_POSITION_INT: the vehicle's time is its own
            boot_ms = self.vehicles[k].time_boot_ms
            first, _, count = self.gpi.get(k, (boot_ms, boot_ms, 0))
            self.gpi[k] = (first, boot_ms, count + 1)
        return moved

    def reset_counts(self) -> None:
        self.seqs.reset()
        self.gpi.clear()

    def gpi_totals(self) -> tuple[int, int]:
        """(received, expected by vehicle time) over every vehicle."""
        received = sum(count for _, _, count in self.gpi.values())
        expected = sum(
            round((last - first) / self.gpi_period_ms) + 1 for first, last, _ in self.gpi.values()
        )
        return received, expected


class CountingBus(Bus):
    """agent.bus.Bus, counting the seq of the states the GCS loop takes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.seqs = SeqCounter()

    def take_states(self) -> list[tuple[wire.StateMessage, float]]:
        out = super().take_states()
        for state, _ in out:
            self.seqs.add(state.id, state.seq)
        return out


@dataclass
class CountingDiagLog(DiagLog):
    """gcs.live's DiagLog, counting the seq of every diag the subscriber hands it."""

    seqs: SeqCounter = field(default_factory=SeqCounter)

    def add(self, diag: wire.DiagMessage, now: float) -> None:
        self.seqs.add(diag.id, diag.seq)
        super().add(diag, now)


# --- the GCS's flight loop ----------------------------------------------------------------------


PHASES: dict[str, str] = {
    "pump": "run",
    "observe_positions": "metrics",
    "frame": "run",
    "log_frame": "recorder",
}
"""The flight step's phases timed: method name -> which of the run's objects has it."""


@dataclass
class LoopStats:
    frames: int = 0
    skipped_ticks: int = 0
    iterations: int = 0
    iteration_ms: list[float] = field(default_factory=list)
    """Wall time of each loop iteration (the pump's select wait included)."""
    iteration_cpu_ms: list[float] = field(default_factory=list)
    """Main-thread CPU of each iteration."""
    phase_cpu_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))


def time_phases(run: LiveRun, stats: Callable[[], LoopStats]) -> None:
    """Wrap the phases of `flight_step` on this run's own objects, adding their main-thread
    CPU to the current `stats()`: the loop timed is the GCS's own, not a copy of it."""
    owners = {"run": run, "metrics": run.metrics, "recorder": run.recorder}
    for name, owner in PHASES.items():
        obj = owners[owner]
        inner = getattr(obj, name)

        def timed(*args: Any, _inner: Any = inner, _name: str = name, **kwargs: Any) -> Any:
            c0 = time.thread_time()
            try:
                return _inner(*args, **kwargs)
            finally:
                stats().phase_cpu_s[_name] += time.thread_time() - c0

        setattr(obj, name, timed)


def fly(run: LiveRun, until: float, stats: LoopStats) -> str | None:
    """`gcs.live.flight_step` until the wall time `until`, timing each iteration on the main
    thread's CPU clock; returns why the run failed, or None."""
    ticks0, skipped0 = run.ticks, run.skipped_ticks
    cpu = time.thread_time
    why = None
    while time.monotonic() < until:
        wall0, c0 = time.perf_counter(), cpu()
        outcome = flight_step(run)
        stats.iterations += 1
        stats.iteration_ms.append(1e3 * (time.perf_counter() - wall0))
        stats.iteration_cpu_ms.append(1e3 * (cpu() - c0))
        if outcome is not None:  # far from the target, and no time limit: only a lost vehicle
            why = f"{outcome}: {run.reason}"
            break
    stats.skipped_ticks = run.skipped_ticks - skipped0
    stats.frames = run.ticks - ticks0 - stats.skipped_ticks
    return why


def agent_rates(addresses: dict[int, tuple[str, int]]) -> None:
    """Ask every vehicle for position and attitude at the agents' rate, as each swarm-agent does
    at start-up: this SITL's rates are per vehicle, so the GCS gets them too. The fleet goes on
    streaming to each closed client port for its 30 s client timeout, a stand-in for the agents'
    own links (the fleet's CPU then includes about what it would spend on them)."""
    interval_us = 1e6 / AGENT_STREAM_HZ
    for k, address in addresses.items():
        with UdpClient(address) as client:
            for msg_id in STREAMED:
                result = client.command(
                    k, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us)
                )
                if result != dialect.MAV_RESULT_ACCEPTED:
                    raise RuntimeError(f"SET_MESSAGE_INTERVAL refused by {address}: {result}")


def stop_publisher(proc: subprocess.Popen[str]) -> dict[str, Any] | None:
    """SIGTERM the publisher by its pid; its JSON report, or None if it had none."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=10)
        return None
    lines = [line for line in out.splitlines() if line.startswith("{")]
    return json.loads(lines[-1]) if lines else None


def pct(part: float, whole: float) -> float:
    return 100.0 * part / whole if whole > 0 else math.nan


def run_bench(args: argparse.Namespace) -> int:
    n = args.n
    scenario = bench_scenario(n)
    swarm = f"bench-{uuid.uuid4().hex[:8]}"
    origin = frames.GeoPoint(*scenario.geo.origin)
    print(f"machine: {os.cpu_count()} cores, load average {load_average()} (before the run)")
    rates = (
        f"position and attitude at {AGENT_STREAM_HZ:g} Hz as the agents ask"
        if args.agent_rates
        else "default telemetry rates"
    )
    print(
        f"setup: {n} vehicles (sitl-fleet, speed-up 1, {rates}), {n} emulated agents (state + "
        f"diag with 10 predicted points at {AGENT_RATE_HZ:g} Hz each), {args.warmup:g} s "
        f"warm-up, {args.window:g} s window"
    )
    # Default: the recorder's own default, as run_live leaves it; the option is a what-if.
    recorder_args: dict[str, Any] = {}
    if args.pairwise_max_n is not None:
        recorder_args["record_pairwise_max_n"] = args.pairwise_max_n
        print(f"what-if: pairwise distance series recorded up to n = {args.pairwise_max_n}")
    failures: list[str] = []
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        workdir = Path(tmp)
        starts = initial_states(scenario, args.seed)[:, :2]
        fleet = stack.enter_context(
            FleetProcess(placed_fleet_args(workdir, origin, starts, 1), new_session=True)
        )
        assert fleet.proc is not None
        gcs_endpoint = f"tcp/127.0.0.1:{free_port()}"
        bus = CountingBus(
            BusSettings(listen=(gcs_endpoint,)), swarm, GCS_BUS_ID, time.monotonic, 3.0
        )
        stack.callback(bus.close)
        diags = CountingDiagLog()
        diag_seqs = diags.seqs
        feed = DiagFeed(bus, diags)
        gpi_hz = DEFAULT_RATES_HZ[dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        if args.agent_rates:
            agent_rates(fleet.addresses)
            gpi_hz = AGENT_STREAM_HZ
        watch = CountingWatch(fleet.addresses, origin, gpi_hz)
        stack.callback(watch.close)
        recorder = stack.enter_context(
            live_recorder(workdir / "run.rrd", f"{scenario.name}_bench", **recorder_args)
        )
        recorder.log_mission(mission_geometry(scenario))
        run = LiveRun(
            scenario=scenario,
            launcher=JoinedSwarm(swarm),  # emulated agents: no processes
            bus=bus,
            watch=watch,
            diags=diags,
            diag_feed=feed,
            recorder=recorder,
            status_out=None,
            metrics=RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m),
        )
        publisher_log = stack.enter_context((workdir / "publisher.log").open("w"))
        publisher = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_gcs", "--publisher", "--swarm", swarm,
             "--n", str(n), "--seed", str(args.seed), "--rate", str(AGENT_RATE_HZ),
             "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", gcs_endpoint],
            stdout=subprocess.PIPE, stderr=publisher_log, text=True, start_new_session=True,
            cwd=ROOT,  # where `-m benchmarks.bench_gcs` resolves
        )  # fmt: skip

        def kill_publisher() -> None:  # on any early exit; stop_publisher ends it normally
            if publisher.poll() is None:
                publisher.kill()
                publisher.wait(timeout=10)

        stack.callback(kill_publisher)

        # Preflight: every vehicle's position known, every emulated agent heard guiding.
        deadline = time.monotonic() + SETUP_TIMEOUT_S
        while run.positions() is None or len(run.status) < n:
            if time.monotonic() > deadline or publisher.poll() is not None:
                print(
                    f"setup failed: {sum(v.xyz is not None for v in watch.vehicles.values())} "
                    f"vehicles and {len(run.status)} agents heard in {SETUP_TIMEOUT_S:.0f} s",
                    file=sys.stderr,
                )
                return 1
            run.pump()
        run.start_clock()
        stats = LoopStats()
        time_phases(run, lambda: stats)
        why = fly(run, time.monotonic() + args.warmup, stats)

        # The window: counters from zero, CPU clocks read at both ends.
        watch.reset_counts()
        bus.seqs.reset()
        diag_seqs.reset()
        stats = LoopStats()
        rejected0 = Counter(bus.rejected())
        pids = {"fleet": fleet.proc.pid, "publisher": publisher.pid}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        recorder_tid = recorder.thread_id
        assert recorder_tid is not None
        recorder_cpu0 = cpu_seconds(os.getpid(), recorder_tid)
        dropped0 = recorder.dropped_frames
        drops0 = udp_drops(os.getpid())
        vt0 = run.vehicle_time_ms()
        profiler = cProfile.Profile() if args.profile else None
        wall0, proc0, thread0 = time.monotonic(), time.process_time(), time.thread_time()
        if why is None:
            if profiler is not None:
                profiler.enable()
            why = fly(run, wall0 + args.window, stats)
            if profiler is not None:
                profiler.disable()
        wall = time.monotonic() - wall0
        gcs_cpu, main_cpu = time.process_time() - proc0, time.thread_time() - thread0
        other_cpu = {name: cpu_seconds(pid) - cpu0[name] for name, pid in pids.items()}
        recorder_cpu = cpu_seconds(os.getpid(), recorder_tid) - recorder_cpu0
        recorder_dropped = recorder.dropped_frames - dropped0
        drops = udp_drops(os.getpid()) - drops0
        vehicle_s = (run.vehicle_time_ms() - vt0) / 1000.0
        rejected = Counter(bus.rejected())
        rejected.subtract(rejected0)
        rss_mb = read_rss_mb(os.getpid())
        # Read now: the diag counter keeps counting on Zenoh's thread until the publisher ends.
        mav_received, mav_missing = watch.seqs.totals()
        gpi_received, gpi_expected = watch.gpi_totals()
        state_received, state_missing = bus.seqs.totals()
        diag_received, diag_missing = diag_seqs.totals()
        links, state_ids, diag_ids = (len(c.received) for c in (watch.seqs, bus.seqs, diag_seqs))
        if why is not None:
            failures.append(f"flight loop: {why}")

        report = stop_publisher(publisher)
        if report is None:
            failures.append(f"publisher gave no report (exit {publisher.returncode})")
        recorder.close()
        rrd_mb = recorder.path.stat().st_size / 1e6 if recorder.path.exists() else 0.0
        if recorder.errors or rrd_mb == 0.0:
            failures.append(f"recorder: {recorder.errors} errors, {rrd_mb:.1f} MB written")
        if fleet.proc.poll() is not None:
            failures.append(f"sitl-fleet exited with {fleet.proc.returncode}")

    bad_rejects = {k: v for k, v in rejected.items() if v}
    it = np.asarray(stats.iteration_ms or [0.0])
    it_cpu = np.asarray(stats.iteration_cpu_ms or [0.0])
    phases = ", ".join(f"{name} {pct(stats.phase_cpu_s[name], wall):.1f} %" for name in PHASES)
    print(
        f"GCS CPU: {pct(gcs_cpu, wall):.1f} % of one core ({gcs_cpu:.2f} s CPU in {wall:.1f} s); "
        f"loop thread {pct(main_cpu, wall):.1f} %, recorder thread {pct(recorder_cpu, wall):.1f} "
        f"%, other threads (Zenoh, rerun) {pct(gcs_cpu - main_cpu - recorder_cpu, wall):.1f} %; "
        f"RSS {rss_mb:.0f} MB"
    )
    print(f"GCS loop thread CPU by phase (% of one core): {phases}")
    print(
        f"fleet CPU: {pct(other_cpu['fleet'], wall):.1f} % of one core, vehicle time "
        f"{vehicle_s / wall:.3f}x wall; publisher CPU: {pct(other_cpu['publisher'], wall):.1f} %"
        + (
            f", {sum(report['published'].values()) / n / report['elapsed_s']:.2f} Hz per id "
            f"published, {report['late_slots']} late slots"
            if report is not None
            else ""
        )
    )
    print(
        f"MAVLink: {mav_received} messages on {links} links, {mav_missing} "
        f"missing by seq ({pct(mav_missing, mav_received + mav_missing):.2f} %); "
        f"GLOBAL_POSITION_INT {gpi_received} received / {gpi_expected} sent by vehicle time; "
        f"kernel UDP drops {drops}"
    )
    print(
        f"bus: state {state_received} received, {state_missing} missing by seq "
        f"({state_ids} ids); diag {diag_received} received, {diag_missing} missing "
        f"({diag_ids} ids); bus refusals {bad_rejects or 'none'}"
    )
    print(
        f"GCS loop: {stats.frames} frames logged, {stats.skipped_ticks} ticks skipped "
        f"({stats.frames + stats.skipped_ticks} due by vehicle time); {stats.iterations} "
        f"iterations, wall p50 {np.percentile(it, 50):.2f} p99 {np.percentile(it, 99):.2f} "
        f"max {it.max():.1f} ms, CPU p99 {np.percentile(it_cpu, 99):.2f} max {it_cpu.max():.1f} ms"
    )
    print(
        f"recording: {rrd_mb:.1f} MB .rrd, {recorder.errors} recorder errors, "
        f"{recorder_dropped} frames dropped by the recorder being behind"
    )
    print(f"machine: load average {load_average()} (after the run)")
    if profiler is not None:
        profiler.dump_stats(args.profile)
        print(
            f"profile of the loop thread (CPU figures above include its overhead): {args.profile}"
        )
        pstats.Stats(profiler, stream=sys.stdout).sort_stats("tottime").print_stats(25)
    for failure in failures:
        print(f"FAILED: {failure}", file=sys.stderr)
    if failures:
        return 1
    dropped = mav_missing + state_missing + diag_missing + recorder_dropped
    met = dropped == 0 and stats.skipped_ticks == 0 and gcs_cpu / wall < CPU_BAR
    print(
        f"bar (no message dropped, no tick skipped, GCS CPU < {CPU_BAR * 100:.0f} % of one core): "
        + ("bar met" if met else "bar NOT met")
    )
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--window", type=float, default=30.0, help="measuring window, wall s")
    p.add_argument("--warmup", type=float, default=5.0, help="flight loop before it, wall s")
    p.add_argument("--n", type=int, default=50, help="vehicles and emulated agents")
    p.add_argument("--seed", type=int, default=0, help="start positions' seed")
    p.add_argument(
        "--agent-rates",
        action="store_true",
        help=f"position and attitude at {AGENT_STREAM_HZ:g} Hz, as the agents ask their vehicles",
    )
    p.add_argument(
        "--pairwise-max-n",
        type=int,
        default=None,
        help="what-if: RunRecorder's record_pairwise_max_n (default: as run_live leaves it)",
    )
    p.add_argument("--profile", default=None, help="cProfile the window's loop thread to FILE")
    p.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--swarm", help=argparse.SUPPRESS)
    p.add_argument("--rate", type=float, default=AGENT_RATE_HZ, help=argparse.SUPPRESS)
    p.add_argument("--listen", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    args = p.parse_args()
    return run_publisher(args) if args.publisher else run_bench(args)


if __name__ == "__main__":
    sys.exit(main())
