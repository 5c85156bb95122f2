"""Round trips and known values of the mission-frame <-> MAVLink converters."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent import frames

finite = st.floats(-1e4, 1e4, allow_nan=False)
angle = st.floats(-10.0, 10.0, allow_nan=False)
origin = st.builds(
    frames.GeoPoint,
    st.floats(-80.0, 80.0),
    st.floats(-179.0, 179.0),
    st.floats(-100.0, 3000.0),
)


def _same_angle(a: float, b: float) -> bool:
    return abs(frames.wrap_pi(a - b)) < 1e-9


@given(finite, finite, finite)
def test_enu_ned_round_trip(e: float, n: float, u: float) -> None:
    assert frames.ned_to_enu(*frames.enu_to_ned(e, n, u)) == (e, n, u)
    assert frames.enu_to_ned(*frames.ned_to_enu(n, e, -u)) == (n, e, -u)


def test_enu_ned_axes() -> None:
    assert frames.enu_to_ned(1.0, 2.0, 3.0) == (2.0, 1.0, -3.0)  # north = y, east = x, down = -up


@given(angle)
def test_heading_round_trip(psi: float) -> None:
    assert _same_angle(frames.yaw_to_psi(frames.psi_to_yaw(psi)), psi)
    assert _same_angle(frames.psi_to_yaw(frames.yaw_to_psi(psi)), psi)


@pytest.mark.parametrize(
    ("psi", "yaw"),
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, -math.pi)],
)
def test_heading_known_values(psi: float, yaw: float) -> None:
    # East (psi 0) is yaw +90 deg; north (psi 90 deg) is yaw 0; yaw is wrapped to [-pi, pi).
    assert _same_angle(frames.psi_to_yaw(psi), yaw)
    assert -math.pi <= frames.psi_to_yaw(psi) < math.pi


@given(angle)
def test_rate_round_trip(rate: float) -> None:
    assert frames.yaw_rate_to_psi_rate(frames.psi_rate_to_yaw_rate(rate)) == rate
    assert frames.psi_rate_to_yaw_rate(1.0) == -1.0  # CCW mission turn is a negative yaw rate


@given(finite, finite, st.floats(-100.0, 1000.0), origin)
def test_geodetic_enu_round_trip(e: float, n: float, u: float, o: frames.GeoPoint) -> None:
    p = frames.enu_to_geodetic(e, n, u, o)
    back = frames.geodetic_to_enu(p, o)
    assert back == pytest.approx((e, n, u), abs=1e-5)


@given(finite, finite, st.floats(-1000.0, 100.0), origin)
def test_geodetic_ned_round_trip(n: float, e: float, d: float, o: frames.GeoPoint) -> None:
    p = frames.ned_to_geodetic(n, e, d, o)
    assert frames.geodetic_to_ned(p, o) == pytest.approx((n, e, d), abs=1e-5)


def test_geodetic_directions() -> None:
    o = frames.GeoPoint(45.0, 7.0, 100.0)
    north = frames.enu_to_geodetic(0.0, 1000.0, 0.0, o)
    east = frames.enu_to_geodetic(1000.0, 0.0, 0.0, o)
    assert north.lat_deg > o.lat_deg and north.lon_deg == pytest.approx(o.lon_deg)
    assert east.lon_deg > o.lon_deg
    # 1 km north is about 1/111.1 degree of latitude at 45 deg.
    assert north.lat_deg - o.lat_deg == pytest.approx(1000.0 / 111_132.0, rel=2e-3)
    assert frames.ned_to_geodetic(0.0, 0.0, -10.0, o).alt_m == pytest.approx(110.0)


@given(st.floats(-180.0, 180.0))
def test_e7_round_trip(deg: float) -> None:
    assert frames.e7_to_deg(frames.deg_to_e7(deg)) == pytest.approx(deg, abs=1e-7)


@pytest.mark.parametrize(
    ("lat", "lon", "alt"),
    [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (math.nan, 0.0, 0.0), (0.0, 0.0, math.inf)],
)
def test_geopoint_refuses_bad_values(lat: float, lon: float, alt: float) -> None:
    with pytest.raises(ValueError, match=r"geodetic|latitude|longitude"):
        frames.GeoPoint(lat, lon, alt)


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, -2.5, math.pi])
def test_body_ned_round_trip_and_meaning(yaw: float) -> None:
    north, east = frames.body_to_ned(3.0, -1.5, yaw)
    forward, right = frames.ned_to_body(north, east, yaw)
    assert (forward, right) == pytest.approx((3.0, -1.5))
    # Facing east (yaw 90 deg), "forward" is east and "right" is south.
    assert frames.body_to_ned(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0))
    assert frames.body_to_ned(0.0, 1.0, math.pi / 2) == pytest.approx((-1.0, 0.0))
