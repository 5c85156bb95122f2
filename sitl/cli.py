"""`sitl-fleet`: N simulated MAVLink 2 multicopters in one process.

Argument parsing builds a validated FleetConfig; `run(config)` serves it until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

import numpy as np

from agent import frames
from agent.mavlink.codec import VEHICLE_KEY_FILE, SigningConfig, parse_key, read_key_file
from sitl.autopilot import VEHICLE_CLASSES
from sitl.fleet import FleetConfig, FleetCore, FleetServer, VehicleSpec

DEFAULT_HOME = frames.GeoPoint(-35.363261, 149.165230, 584.0)  # ArduPilot SITL's CMAC field


class CliError(ValueError):
    """A command-line value was refused; the message says which and why."""


def parse_home(text: str) -> frames.GeoPoint:
    parts = text.split(",")
    if len(parts) != 3:
        raise CliError(f"--home wants LAT,LON,ALT (degrees, degrees, metres), got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
        return frames.GeoPoint(lat, lon, alt)
    except ValueError as exc:
        raise CliError(f"--home {text!r}: {exc}") from exc


MAX_OFFSET_M = 100_000.0
"""Largest east/north offset of a vehicle from --home: one local tangent plane, far from any
limit of the MAVLink integer fields."""


def parse_out(text: str) -> tuple[str, int]:
    body = text.removeprefix("udp:").removeprefix("udpout:")
    host, sep, port_text = body.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not sep or not host or not 0 < port < 65536:
        raise CliError(f"--out wants udp:HOST:PORT, got {text!r}")
    # Resolve once here: a host name handed to sendto would be looked up on every packet.
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise CliError(f"--out {text!r}: cannot resolve {host!r}: {exc}") from exc
    address = infos[0][4]
    return str(address[0]), int(address[1])


def grid_offsets(n: int, spacing_m: float) -> list[tuple[float, float]]:
    """East/north offsets of n vehicles on a square grid, row by row from home."""
    columns = max(1, math.ceil(math.sqrt(n)))
    return [((k % columns) * spacing_m, (k // columns) * spacing_m) for k in range(n)]


def read_positions(path: Path, n: int) -> list[tuple[float, float]]:
    """East/north offsets (metres from --home), one 'EAST,NORTH' or 'EAST NORTH' a line."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise CliError(f"--positions {path}: {exc.strerror}") from exc
    offsets: list[tuple[float, float]] = []
    for number, line in enumerate(lines, start=1):
        body = line.split("#", 1)[0].replace(",", " ").split()
        if not body:
            continue
        try:
            east, north = (float(v) for v in body[:2])
        except ValueError as exc:
            raise CliError(f"--positions {path}:{number}: want EAST,NORTH metres") from exc
        if len(body) > 3 or not math.isfinite(east) or not math.isfinite(north):
            raise CliError(f"--positions {path}:{number}: want EAST,NORTH metres")
        if max(abs(east), abs(north)) > MAX_OFFSET_M:
            raise CliError(
                f"--positions {path}:{number}: offsets beyond {MAX_OFFSET_M:.0f} m of --home "
                "are not a local swarm"
            )
        offsets.append((east, north))
    if len(offsets) < n:
        raise CliError(f"--positions {path} has {len(offsets)} positions for --n {n}")
    return offsets[:n]


def read_vehicle_keys(key_dir: Path, system_ids: Sequence[int]) -> tuple[SigningConfig, ...]:
    """Each vehicle's signing from key_dir/vehicle-<system id>.key; a missing or unreadable
    file is an error (a vehicle meant to be signed is never left open)."""
    if not key_dir.is_dir():
        raise CliError(f"--signing-key-dir {key_dir}: not a directory")
    out = []
    for sysid in system_ids:
        try:
            out.append(SigningConfig(read_key_file(key_dir / VEHICLE_KEY_FILE.format(sysid))))
        except ValueError as exc:
            raise CliError(f"--signing-key-dir: {exc}") from exc
    return tuple(out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-fleet", description="N simulated MAVLink 2 multicopters (ArduCopter or PX4)"
    )
    p.add_argument("--n", type=int, default=1, help="number of vehicles (system ids 1..N)")
    p.add_argument(
        "--first-id", type=int, default=1, metavar="K",
        help="system ids K..K+N-1 instead (ArduPilot's SYSID_THISMAV): one vehicle per host, "
        "each with its own id, as on a real swarm",
    )  # fmt: skip
    p.add_argument(
        "--base-port",
        type=int,
        default=5760,
        help="vehicle k listens on udp 127.0.0.1:(P + 10*(k-1)); 0 picks free ports",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument(
        "--out", action="append", default=[], help="also stream to udp:HOST:PORT (repeatable)"
    )
    p.add_argument("--speedup", type=float, default=1.0, help="simulated time / wall time")
    p.add_argument("--home", default=None, help="LAT,LON,ALT of the first vehicle's home")
    layout = p.add_mutually_exclusive_group()
    layout.add_argument("--spacing", type=float, default=10.0, help="grid spacing, m")
    layout.add_argument("--positions", type=Path, help="file of EAST,NORTH offsets from --home")
    p.add_argument("--seed", type=int, default=None, help="randomise initial yaws with this seed")
    p.add_argument(
        "--ready-after",
        type=float,
        default=0.0,
        help="refuse arming and GUIDED for this many simulated seconds (EKF wait)",
    )
    keys = p.add_mutually_exclusive_group()
    keys.add_argument(
        "--signing-key", default=None,
        help="MAVLink 2 signing, one key for every vehicle: 64 hex digits or a passphrase",
    )  # fmt: skip
    keys.add_argument(
        "--signing-key-dir", type=Path, default=None, metavar="DIR",
        help="MAVLink 2 signing, a key per vehicle: DIR/vehicle-K.key for system id K (64 hex "
        "digits, as swarm-gcs certs --mavlink-keys writes; every vehicle needs its file)",
    )  # fmt: skip
    p.add_argument(
        "--autopilot",
        choices=sorted(VEHICLE_CLASSES),
        default="ardupilot",
        help="whose behaviour the vehicles show: ArduPilot Copter (GUIDED) or PX4 (OFFBOARD)",
    )
    p.add_argument("--physics-hz", type=float, default=50.0, help="physics rate, Hz")
    p.add_argument("--log-level", default="WARNING", help="logging level")
    return p


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    if not 1 <= args.n <= 250:
        raise CliError("--n must be in 1..250")
    if not 1 <= args.first_id <= 251 - args.n:
        raise CliError(f"--first-id must be in 1..{251 - args.n} (system ids up to 250)")
    if not (math.isfinite(args.ready_after) and args.ready_after >= 0.0):
        raise CliError("--ready-after must be a non-negative number of seconds")
    home = parse_home(args.home) if args.home else DEFAULT_HOME
    if args.positions is not None:
        offsets = read_positions(args.positions, args.n)
    else:
        if not (math.isfinite(args.spacing) and 0.0 <= args.spacing <= MAX_OFFSET_M / 16):
            raise CliError("--spacing must be a non-negative number of metres")
        offsets = grid_offsets(args.n, args.spacing)
    rng = np.random.default_rng(args.seed) if args.seed is not None else None
    specs = []
    for k, (east, north) in enumerate(offsets):
        vehicle_home = frames.enu_to_geodetic(east, north, 0.0, home)
        yaw = float(rng.uniform(-math.pi, math.pi)) if rng is not None else math.pi / 2.0
        specs.append(VehicleSpec(system_id=args.first_id + k, home=vehicle_home, yaw=yaw))
    signing = SigningConfig(parse_key(args.signing_key)) if args.signing_key else None
    vehicle_signing = (
        read_vehicle_keys(args.signing_key_dir, [s.system_id for s in specs])
        if args.signing_key_dir is not None
        else ()
    )
    try:
        return FleetConfig(
            vehicles=tuple(specs),
            host=args.host,
            base_port=args.base_port,
            outs=tuple(parse_out(o) for o in args.out),
            speedup=args.speedup,
            physics_hz=args.physics_hz,
            ready_after_s=args.ready_after,
            signing=signing,
            vehicle_signing=vehicle_signing,
            autopilot=args.autopilot,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def run(config: FleetConfig) -> int:
    """Serve the fleet until SIGINT or SIGTERM; returns the exit status."""
    server = FleetServer(FleetCore(config))
    try:
        server.open()
    except OSError as exc:
        print(f"sitl-fleet: {exc}", file=sys.stderr)
        return 1

    def _stop(signum: int, frame: FrameType | None) -> None:
        server.stop()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for spec, (host, port) in zip(config.vehicles, server.addresses, strict=True):
            print(f"vehicle sysid={spec.system_id} udp:{host}:{port}", flush=True)
        server.run()
    finally:
        server.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for index in range(len(config.vehicles)):
        summary = server.core.signing_summary(index)
        if summary is not None:  # what signing let through and refused, for the record
            print(summary, flush=True)
    print("sitl-fleet: stopped", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s %(message)s")
    try:
        config = config_from_args(args)
    except CliError as exc:
        print(f"sitl-fleet: {exc}", file=sys.stderr)
        return 2
    return run(config)


if __name__ == "__main__":
    sys.exit(main())
