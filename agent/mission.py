"""One mission as every agent flies it: target, obstacles, parameters, arrival radius and the
geodetic frame; from a scenario file (an agent started with `--mission`) or from the GCS's
mission message on the bus, and back to that message."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from agent import frames
from agent.bus import wire
from agent.guidance.params import ConfigError, GuidanceParams, build_dataclass
from agent.guidance.tick import Mission
from agent.scenario import Scenario


@dataclass(frozen=True)
class MissionSpec:
    """Everything the agent needs to fly one mission."""

    name: str
    mission: Mission
    params: GuidanceParams
    arrival_radius_m: float
    origin: frames.GeoPoint
    altitude_m: float
    """Flight altitude above the origin."""
    members: tuple[int, ...] = ()
    """The swarm's agent ids (`wire.MissionMessage.members`): whom an agent must hear before it
    reports ready (empty: no one)."""

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> MissionSpec:
        """What the agents of a scenario are told."""
        lat, lon, alt = scenario.geo.origin
        return cls(
            name=scenario.name,
            mission=Mission(scenario.target_array, scenario.obstacle_array),
            params=scenario.params,
            arrival_radius_m=scenario.arrival_radius_m,
            origin=frames.GeoPoint(lat, lon, alt),
            altitude_m=scenario.geo.altitude_m,
            members=tuple(range(1, scenario.swarm.n + 1)),
        )

    @classmethod
    def from_wire(cls, msg: wire.MissionMessage) -> MissionSpec:
        """From the GCS's mission message; ConfigError if its parameters are refused."""
        params = build_dataclass(GuidanceParams, msg.params, f"mission {msg.mission_id} params")
        try:
            origin = frames.GeoPoint(*msg.origin)
        except ValueError as exc:
            raise ConfigError(f"mission {msg.mission_id}: {exc}") from None
        return cls(
            name=msg.mission_id,
            mission=Mission(np.array(msg.target), np.array(msg.obstacles).reshape(-1, 3)),
            params=params,
            arrival_radius_m=msg.arrival_radius_m,
            origin=origin,
            altitude_m=msg.altitude_m,
            members=msg.members,
        )

    def to_wire(self) -> wire.MissionMessage:
        o = self.origin
        return wire.MissionMessage(
            mission_id=self.name,
            target=(float(self.mission.target[0]), float(self.mission.target[1])),
            obstacles=tuple((float(a), float(b), float(c)) for a, b, c in self.mission.obstacles),
            arrival_radius_m=self.arrival_radius_m,
            origin=(o.lat_deg, o.lon_deg, o.alt_m),
            altitude_m=self.altitude_m,
            params=dataclasses.asdict(self.params),
            members=self.members,
        )
