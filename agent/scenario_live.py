"""The scenario tables only live runs read: `[geo]`, where the mission frame sits on Earth, and
`[agent]`, the extra swarm-agent arguments every agent is started with (the launcher's own
wiring flags refused)."""

from __future__ import annotations

from dataclasses import dataclass

from agent.scenario_toml import check_key


@dataclass(frozen=True)
class GeoOptions:
    """Where the mission frame sits on Earth, for live runs (the `[geo]` table)."""

    origin: tuple[float, float, float] = (40.8518, 14.2681, 0.0)
    """Geodetic origin of the mission frame (latitude deg, longitude deg, altitude m)."""
    altitude_m: float = 20.0
    """Flight altitude of the mission above the origin."""

    def __post_init__(self) -> None:
        lat, lon, _ = self.origin
        check_key(-90.0 <= lat <= 90.0, "origin", f"latitude must lie within [-90, 90], got {lat}")
        check_key(
            -180.0 <= lon <= 180.0, "origin", f"longitude must lie within [-180, 180], got {lon}"
        )
        check_key(self.altitude_m > 0.0, "altitude_m", "must be positive")


AGENT_WIRING_FLAGS = (
    "--id", "--mavlink", "--swarm", "--target-system", "--mission", "--signing-key",
    "--zenoh-mode", "--zenoh-connect", "--zenoh-listen", "--zenoh-config",
)  # fmt: skip
"""swarm-agent options the launcher sets itself (its wiring of each agent to its vehicle, its
vehicle's signing key, the bus and the mission): refused in extra agent arguments."""


def refused_agent_arg(arg: str) -> str | None:
    """Why `arg` may not be an extra swarm-agent argument (a wiring flag or an abbreviation of
    one, as argparse would take it; help, which exits the agent), or None if it may."""
    if not arg.strip():
        return "an argument must not be empty"
    if arg == "-h" or (len(arg) > 2 and "--help".startswith(arg)):
        return "help would exit the agent"
    if arg == "--":
        return "the agent takes no positional arguments"
    name = arg.partition("=")[0]
    if name.startswith("--") and len(name) > 2:
        for flag in AGENT_WIRING_FLAGS:
            if flag.startswith(name):
                return f"the launcher sets {flag} itself"
    return None


@dataclass(frozen=True)
class AgentOptions:
    """What every agent of a live run is started with (the `[agent]` table)."""

    args: tuple[str, ...] = ()
    """Extra swarm-agent arguments for every agent, after the launcher's own, e.g.
    ["--abort-action", "land", "--stream-rate", "10"]; the launcher's wiring flags
    (AGENT_WIRING_FLAGS) are refused."""

    def __post_init__(self) -> None:
        for i, arg in enumerate(self.args):
            why = refused_agent_arg(arg)
            check_key(why is None, "args", f"[{i}] = {arg!r} is refused: {why}")
