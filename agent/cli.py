"""`swarm-agent`: the on-board guidance process of one vehicle, over MAVLink and Zenoh.

Argument parsing builds a validated `AgentConfig`; `main(config)`-style `run` flies it until
SIGINT/SIGTERM, which leave the vehicle holding.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from agent.bus import BusConfigError, add_bus_flags, settings_from_args, wire
from agent.config import DEFAULT_DIAG_HZ, AgentConfig
from agent.guidance.params import MAX_ACTUATION_DELAY_S, ConfigError
from agent.loop import Agent
from agent.mavlink.codec import SigningConfig, key_from_arg
from agent.mavlink.link import LinkError
from agent.mission import MissionSpec

log = logging.getLogger("swarm-agent")


class CliError(ValueError):
    """A command-line value was refused; the message says which and why."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm-agent",
        description="On-board decentralized mesh-MPC guidance of one vehicle: MAVLink to the "
        "autopilot, Zenoh to the rest of the swarm.",
    )
    p.add_argument("--id", type=int, required=True, help="agent id = MAVLink system id, 1..250")
    p.add_argument(
        "--mavlink",
        required=True,
        metavar="CONN",
        help="pymavlink connection: udpout:HOST:PORT, udpin:HOST:PORT (udp: = udpin), "
        "tcp:HOST:PORT, or a serial device DEV (see --baud)",
    )
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate")
    p.add_argument(
        "--signing-key", default=None, metavar="FILE|HEX",
        help="MAVLink 2 signing of the autopilot link with this vehicle's key (a file, as "
        "swarm-gcs certs --mavlink-keys writes, or 64 hex digits): every packet sent is signed, "
        "and unsigned, wrongly signed or replayed packets from the vehicle are refused",
    )  # fmt: skip
    p.add_argument(
        "--target-system", type=int, default=None, help="vehicle's system id if not --id"
    )
    p.add_argument(
        "--mission",
        type=Path,
        default=None,
        metavar="FILE",
        help="scenario TOML (e.g. configs/scenarios/s1_n3.toml); without it the agent waits "
        "for the mission the GCS publishes on the bus",
    )
    p.add_argument(
        "--wait-go",
        action="store_true",
        help="after preflight, hold at altitude until the GCS sends go (always so for a "
        "mission taken from the bus, so the whole swarm starts together)",
    )
    p.add_argument("--swarm", default="default", help="swarm name (Zenoh key prefix chunk)")
    add_bus_flags(p)
    p.add_argument(
        "--abort-action",
        choices=("hold", "rtl", "land"),
        default="hold",
        help="what a GCS abort makes the vehicle do",
    )
    p.add_argument(
        "--telemetry-timeout", type=float, default=1.0, metavar="S",
        help="wall seconds without position telemetry before the agent stops commanding",
    )  # fmt: skip
    p.add_argument(
        "--peer-stale", type=float, default=1.0, metavar="S",
        help="vehicle seconds after which a silent peer is only predicted",
    )  # fmt: skip
    p.add_argument(
        "--peer-drop", type=float, default=3.0, metavar="S",
        help="vehicle seconds after which a silent peer leaves the mesh (it stays a static "
        "threat for a while)",
    )  # fmt: skip
    p.add_argument(
        "--peer-clock", choices=("own", "shared"), default="own",
        help="shared: every vehicle's time_boot_ms counts from one boot (one sitl-fleet, or "
        "synchronised autopilots), so a peer state's age is known whole; own (default): each "
        "vehicle booted at its own time, and only the delay beyond the least seen is known",
    )  # fmt: skip
    p.add_argument(
        "--stream-rate", type=float, default=20.0, metavar="HZ",
        help="position/attitude telemetry rate to request (>= 10)",
    )  # fmt: skip
    p.add_argument(
        "--diag-hz", type=float, default=DEFAULT_DIAG_HZ, metavar="HZ",
        help="diagnostics sent to the GCS per second of vehicle time, each with every tick "
        f"since the last (default {DEFAULT_DIAG_HZ:g}: about 0.35 kB/s; the tick rate or more: "
        "one per tick, each with the MPC's predicted points)",
    )  # fmt: skip
    p.add_argument(
        "--preflight-timeout", type=float, default=180.0, metavar="S",
        help="wall seconds allowed for guided mode, arming and takeoff",
    )  # fmt: skip
    p.add_argument(
        "--vehicle-model", choices=("read", "mission"), default="read",
        help="read (default): at preflight read the autopilot's velocity-loop parameters "
        "(ArduCopter WPNAV_ACCEL, PSC_JERK_XY, ANGLE_MAX, WPNAV_SPEED; PX4 MPC_ACC_HOR_MAX, "
        "MPC_JERK_MAX, MPC_TILTMAX_AIR, MPC_XY_VEL_MAX) and fly the MPC by them (stock "
        "ArduCopter's, with a warning, when they cannot be read); mission: the mission's "
        "parameters as they are",
    )  # fmt: skip
    p.add_argument(
        "--velocity-lag", type=float, default=None, metavar="S",
        help="time constant of the vehicle's velocity loop, which the MPC predicts with, "
        "replacing what was read or the mission's (default: none given; 0: an ideal vehicle; "
        "at most 5)",
    )  # fmt: skip
    p.add_argument(
        "--actuation-delay", type=float, default=None, metavar="S",
        help="seconds from a position measured to the setpoint computed from it acting on the "
        "vehicle (telemetry latency, the link, the autopilot's loop); the MPC starts from the "
        "state predicted that far ahead (default: the mission's actuation_delay_s, 0 in the "
        "shipped scenarios; at most 2)",
    )  # fmt: skip
    p.add_argument(
        "--realtime-priority", type=int, default=None, metavar="N",
        help="run the guidance loop's thread round-robin real-time at priority N (1-99), as "
        "a companion computer set up for control does; needs CAP_SYS_NICE (refused: a warning, "
        "normal scheduling); the bus threads keep normal priority",
    )  # fmt: skip
    p.add_argument("--log-level", default="INFO", help="logging level")
    return p


def _positive(value: float, flag: str) -> float:
    if not (math.isfinite(value) and value > 0.0):
        raise CliError(f"{flag} must be a positive number, got {value}")
    return value


def _seconds_within(value: float, flag: str, most: float) -> float:
    if not (math.isfinite(value) and 0.0 <= value <= most):
        raise CliError(f"{flag} must lie within [0, {most:g}] s, got {value}")
    return value


def config_from_args(args: argparse.Namespace) -> AgentConfig:
    if not wire.MIN_AGENT_ID <= args.id <= wire.MAX_AGENT_ID:
        raise CliError("--id must be in 1..250 (255 is the GCS)")
    if args.target_system is not None and not 1 <= args.target_system <= 255:
        raise CliError("--target-system must be in 1..255")
    try:
        wire.check_swarm_name(args.swarm)
    except ValueError as exc:
        raise CliError(f"--swarm: {exc}") from None
    if not args.mavlink.strip():
        raise CliError("--mavlink must not be empty")
    stale = _positive(args.peer_stale, "--peer-stale")
    drop = _positive(args.peer_drop, "--peer-drop")
    if drop < stale:
        raise CliError("--peer-drop must be at least --peer-stale")
    if _positive(args.stream_rate, "--stream-rate") < 10.0:
        raise CliError("--stream-rate must be at least 10 Hz")
    mission = None
    if args.mission is not None:
        # Imported here: only a mission file needs the scenario loader.
        from agent.scenario import load_scenario

        try:
            mission = MissionSpec.from_scenario(load_scenario(args.mission))
        except ConfigError as exc:
            raise CliError(f"--mission: {exc}") from None
    try:
        bus = settings_from_args(args)
    except BusConfigError as exc:
        raise CliError(str(exc)) from None
    signing = None
    if args.signing_key is not None:
        try:
            signing = SigningConfig(key_from_arg(args.signing_key))
        except ValueError as exc:
            raise CliError(f"--signing-key: {exc}") from None
    return AgentConfig(
        agent_id=args.id,
        connection=args.mavlink,
        mission=mission,
        swarm=args.swarm,
        bus=bus,
        target_system=args.target_system,
        baud=args.baud,
        abort_action=args.abort_action,
        telemetry_timeout_s=_positive(args.telemetry_timeout, "--telemetry-timeout"),
        peer_stale_s=stale,
        peer_drop_s=drop,
        peer_clock=args.peer_clock,
        stream_rate_hz=args.stream_rate,
        diag_hz=_positive(args.diag_hz, "--diag-hz"),
        preflight_timeout_s=_positive(args.preflight_timeout, "--preflight-timeout"),
        vehicle_model=args.vehicle_model,
        velocity_lag_s=(
            None
            if args.velocity_lag is None
            else _seconds_within(args.velocity_lag, "--velocity-lag", 5.0)
        ),
        actuation_delay_s=(
            None
            if args.actuation_delay is None
            else _seconds_within(args.actuation_delay, "--actuation-delay", MAX_ACTUATION_DELAY_S)
        ),
        wait_go=args.wait_go or mission is None,
        signing=signing,
    )


def _p50_p99(samples: list[float]) -> str:
    if not samples:
        return "-"
    ordered = sorted(samples)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return f"{ordered[len(ordered) // 2]:.2f}/{p99:.2f}"


def _make_realtime(priority: int) -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
        log.info("guidance loop scheduled round-robin real-time at priority %d", priority)
    except (OSError, AttributeError) as exc:
        log.warning("real-time priority refused (%s); normal scheduling", exc)


def run(config: AgentConfig, realtime_priority: int | None = None) -> int:
    """Fly one agent until SIGINT/SIGTERM; returns the exit status."""
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            agent = Agent(config, stop)
        except (LinkError, BusConfigError) as exc:
            print(f"swarm-agent: {exc}", file=sys.stderr)
            return 1
        if realtime_priority is not None:
            # After the bus session started its threads: only this (the loop's) thread turns
            # real-time, the threads it already spawned keep their normal priority.
            _make_realtime(realtime_priority)
        try:
            status = agent.run()
        finally:
            agent.close()
        s = agent.stats
        log.info(
            "agent %d: stopped after %d ticks, %d missed deadlines, tick p50/p99 %s ms, "
            "compute p50/p99 %s ms, bus rejected %s",
            config.agent_id, s.ticks, s.missed_deadlines, _p50_p99(s.tick_ms),
            _p50_p99(s.compute_ms), dict(agent.bus.rejected()),
        )  # fmt: skip
        return status
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s"
    )
    try:
        config = config_from_args(args)
    except CliError as exc:
        print(f"swarm-agent: {exc}", file=sys.stderr)
        return 2
    priority = args.realtime_priority
    if priority is not None and not 1 <= priority <= 99:
        print("swarm-agent: --realtime-priority must lie within 1..99", file=sys.stderr)
        return 2
    return run(config, priority)


if __name__ == "__main__":
    sys.exit(main())
