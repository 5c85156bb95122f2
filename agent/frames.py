"""Paired converters between the mission frame and MAVLink's frames.

The mission frame is ENU metres about a geodetic origin with heading psi counter-clockwise from
+x (east), as in the paper. MAVLink speaks NED with yaw clockwise from north. Every function here
has its inverse next to it and a round-trip test; nothing else in meshswarm converts frames.

Angles are radians; geodetic latitude and longitude are degrees (their MAVLink meaning, scaled
by 1e7 on the wire), altitudes metres above the WGS-84 ellipsoid unless a name says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

from agent.guidance.geometry import wrap_angle


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic position: latitude and longitude in degrees, altitude in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.alt_m)):
            raise ValueError(f"geodetic point must be finite, got {self}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"latitude {self.lat_deg} deg is outside [-90, 90]")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"longitude {self.lon_deg} deg is outside [-180, 180]")


def wrap_pi(angle: float) -> float:
    """Wrap an angle into [-pi, pi) (scalar form of the guidance core's wrap_angle)."""
    return float(wrap_angle(angle))


# --- local vectors: ENU (mission) <-> NED (MAVLink). The map is its own inverse. ---------------


def enu_to_ned(east: float, north: float, up: float) -> tuple[float, float, float]:
    """Mission ENU vector (position or velocity) -> MAVLink NED (north, east, down)."""
    return north, east, -up


def ned_to_enu(north: float, east: float, down: float) -> tuple[float, float, float]:
    """MAVLink NED vector (position or velocity) -> mission ENU (east, north, up)."""
    return east, north, -down


def body_to_ned(forward: float, right: float, yaw: float) -> tuple[float, float]:
    """Body-frame horizontal vector (x forward, y right) -> NED (north, east) at this yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * forward - s * right, s * forward + c * right


def ned_to_body(north: float, east: float, yaw: float) -> tuple[float, float]:
    """NED (north, east) -> body frame (forward, right) at this yaw: body_to_ned's inverse."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * north + s * east, -s * north + c * east


# --- heading ----------------------------------------------------------------------------------


def psi_to_yaw(psi: float) -> float:
    """Mission heading (CCW from east) -> MAVLink yaw (CW from north), wrapped to [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - psi)


def yaw_to_psi(yaw: float) -> float:
    """MAVLink yaw (CW from north) -> mission heading (CCW from east), wrapped to [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - yaw)


def psi_rate_to_yaw_rate(psi_dot: float) -> float:
    """Mission turn rate (CCW positive) -> MAVLink yaw rate (CW positive)."""
    return -psi_dot


def yaw_rate_to_psi_rate(yaw_rate: float) -> float:
    """MAVLink yaw rate (CW positive) -> mission turn rate (CCW positive)."""
    return -yaw_rate


# --- geodetic <-> local tangent plane about an origin ----------------------------------------


def geodetic_to_enu(point: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """Geodetic point -> (east, north, up) metres in the tangent plane at origin."""
    e, n, u = pymap3d.geodetic2enu(
        point.lat_deg, point.lon_deg, point.alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return float(e), float(n), float(u)


def enu_to_geodetic(east: float, north: float, up: float, origin: GeoPoint) -> GeoPoint:
    """(east, north, up) metres in the tangent plane at origin -> geodetic point."""
    lat, lon, alt = pymap3d.enu2geodetic(
        east, north, up, origin.lat_deg, origin.lon_deg, origin.alt_m
    )
    return GeoPoint(float(lat), float(lon), float(alt))


def geodetic_to_ned(point: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """Geodetic point -> (north, east, down) metres in the tangent plane at origin."""
    return enu_to_ned(*geodetic_to_enu(point, origin))


def ned_to_geodetic(north: float, east: float, down: float, origin: GeoPoint) -> GeoPoint:
    """(north, east, down) metres in the tangent plane at origin -> geodetic point."""
    return enu_to_geodetic(*ned_to_enu(north, east, down), origin)


# --- MAVLink integer encodings of geodetic fields --------------------------------------------


def deg_to_e7(deg: float) -> int:
    """Degrees -> MAVLink degE7 integer."""
    return round(deg * 1e7)


def e7_to_deg(value: int) -> float:
    """MAVLink degE7 integer -> degrees."""
    return value * 1e-7
