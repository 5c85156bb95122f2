"""Command lines for a `sitl-fleet` child process (`sitl.process.FleetProcess`) in the tests and
benchmarks: vehicles on free ports, optionally placed about a mission origin."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from agent import frames

__all__ = ["fleet_args", "placed_fleet_args"]


def fleet_args(n: int, speedup: float | None = None, *extra: str) -> list[str]:
    """`n` vehicles on ports the system picks (`--base-port 0`), at `speedup` if given."""
    args = ["--n", str(n), "--base-port", "0"]
    if speedup is not None:
        args += ["--speedup", f"{speedup:g}"]
    return [*args, *extra]


def placed_fleet_args(
    workdir: Path,
    origin: frames.GeoPoint,
    starts: Sequence[Sequence[float]],
    speedup: float | None = None,
    *extra: str,
) -> list[str]:
    """One vehicle per (east, north) start about `origin` (written to workdir/positions.txt for
    `--positions`), homes at the origin's latitude, longitude and altitude."""
    positions = workdir / "positions.txt"
    positions.write_text("".join(f"{s[0]},{s[1]}\n" for s in starts))
    home = f"{origin.lat_deg},{origin.lon_deg},{origin.alt_m}"
    return fleet_args(len(starts), speedup, "--home", home, "--positions", str(positions), *extra)
