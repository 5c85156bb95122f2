"""Collision-avoidance geometry (section 5.2): the threat set of eq. 23, the constant-velocity
prediction, and the signs of the half-planes r1 (eq. 28) and r2 (eq. 29), each returned as
normal . P <= offset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from numpy.typing import NDArray

from agent.guidance.geometry import wrap_angle
from agent.guidance.params import GuidanceParams
from agent.guidance.threats import (
    Threat,
    ThreatKind,
    collision_halfplanes,
    lookahead_halfplanes,
    predict_aircraft,
    threat_set,
    uncertainty_cap,
    uncertainty_growth,
)
from tests.support.strategies import FloatArray, angles, planar, points, property_settings

PROPERTY = property_settings(max_examples=200)
PARAMS = GuidanceParams()
N_P = PARAMS.horizon_steps
CIRCLE = np.linspace(0.0, 2.0 * np.pi, 721)[:-1]

point = points(200.0)
velocity = planar(-10.0, 10.0)
angle = angles


def moving_threat(centre: FloatArray, vel: FloatArray, radius: float) -> Threat:
    centres = predict_aircraft(centre[None], vel[None], N_P, PARAMS.sample_period_s)[0]
    return Threat(ThreatKind.AIRCRAFT, 0, centres, radius, 0.0)


def circle_points(centre: FloatArray, radius: float) -> FloatArray:
    return centre[None, :] + radius * np.column_stack((np.cos(CIRCLE), np.sin(CIRCLE)))


# ---------------------------------------------------------------- r1


@PROPERTY
@given(own=point, centre=point, vel=velocity, radius=st.floats(1.0, 80.0))
def test_r1_excludes_the_whole_inflated_circle(
    own: FloatArray, centre: FloatArray, vel: FloatArray, radius: float
) -> None:
    threat = moving_threat(centre, vel, radius)
    normals, offsets = collision_halfplanes(own, threat)
    assert normals.shape == (N_P + 1, 2) and offsets.shape == (N_P + 1,)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    for p in range(N_P + 1):
        assume(np.linalg.norm(threat.centres[p] - own) > 1e-6)
        values = circle_points(threat.centres[p], radius) @ normals[p]
        tol = 1e-9 * (1.0 + abs(offsets[p]))
        # Every point of the circle violates or touches the line ...
        assert values.min() >= offsets[p] - tol
        # ... and the line does touch it (it is tangent, not merely outside).
        assert values.min() == pytest.approx(offsets[p], abs=radius * 1e-4 + tol)
        # The normal points from the vehicle towards the threat (eq. 25).
        towards = threat.centres[p] - own
        np.testing.assert_allclose(normals[p], towards / np.linalg.norm(towards), atol=1e-9)


@PROPERTY
@given(own=point, centre=point, vel=velocity, radius=st.floats(1.0, 80.0))
def test_r1_contains_the_vehicle_when_it_is_outside_the_circle(
    own: FloatArray, centre: FloatArray, vel: FloatArray, radius: float
) -> None:
    threat = moving_threat(centre, vel, radius)
    normals, offsets = collision_halfplanes(own, threat)
    distance = np.linalg.norm(threat.centres - own, axis=1)
    value = normals @ own
    for p in range(N_P + 1):
        if distance[p] >= radius + 1e-9:
            assert value[p] <= offsets[p] + 1e-9
        elif 1e-6 < distance[p] < radius - 1e-9:
            assert value[p] > offsets[p]  # inside: the current position is on the wrong side


def test_r1_worked_example() -> None:
    threat = Threat(ThreatKind.OBSTACLE, 0, np.tile([100.0, 0.0], (N_P + 1, 1)), 20.0, 0.0)
    normals, offsets = collision_halfplanes(np.array([0.0, 0.0]), threat)
    np.testing.assert_allclose(normals, np.tile([1.0, 0.0], (N_P + 1, 1)))
    np.testing.assert_allclose(offsets, 80.0)  # x <= 80


def test_r1_threat_on_top_of_the_vehicle_is_defined() -> None:
    threat = Threat(ThreatKind.OBSTACLE, 0, np.zeros((N_P + 1, 2)), 5.0, -5.0)
    normals, offsets = collision_halfplanes(np.zeros(2), threat)
    assert np.all(np.isfinite(normals)) and np.all(np.isfinite(offsets))


# ---------------------------------------------------------------- r2


def r2_lines(
    lookahead: FloatArray, heading: float, desired: float, threat: Threat
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    normals, offsets, active = lookahead_halfplanes(lookahead, heading, desired, threat, PARAMS)
    assert normals.shape == (N_P + 1, 2) and offsets.shape == active.shape == (N_P + 1,)
    return normals, offsets, active


@PROPERTY
@given(
    lookahead=point,
    centre=point,
    vel=velocity,
    radius=st.floats(1.0, 80.0),
    desired=angle,
    heading=angle,
)
def test_r2_is_tangent_with_the_centre_on_the_forbidden_side(
    lookahead: FloatArray,
    centre: FloatArray,
    vel: FloatArray,
    radius: float,
    desired: float,
    heading: float,
) -> None:
    threat = moving_threat(centre, vel, radius)
    normals, offsets, _ = r2_lines(lookahead, heading, desired, threat)
    for p in range(N_P + 1):
        c = threat.centres[p]
        assume(np.linalg.norm(c - lookahead) > radius * (1.0 + 1e-6))
        n = normals[p]
        assert np.linalg.norm(n) == pytest.approx(1.0)
        # The line passes through the look-ahead point P*.
        assert float(n @ lookahead) == pytest.approx(offsets[p], abs=1e-9 * (1 + abs(offsets[p])))
        # Tangent: the centre is exactly one radius from the line, on the forbidden side.
        signed = float(n @ c - offsets[p])
        assert signed == pytest.approx(radius, rel=1e-9, abs=1e-9)
        assert signed > 0.0
        # So the whole circle is forbidden (or touches).
        assert (circle_points(c, radius) @ n).min() >= offsets[p] - 1e-7 * (1 + abs(offsets[p]))


@PROPERTY
@given(
    lookahead=point,
    centre=point,
    radius=st.floats(1.0, 80.0),
    deviation=st.floats(0.05, 1.5),
)
def test_r2_both_tangent_choices_follow_the_desired_heading(
    lookahead: FloatArray, centre: FloatArray, radius: float, deviation: float
) -> None:
    """Desired heading to the left of the threat picks the left tangent and vice versa; either
    way the centre is forbidden and P* admissible (eq. 29 with the sign following the side)."""
    offset = centre - lookahead
    distance = float(np.linalg.norm(offset))
    assume(distance > radius * 1.05)
    beta = math.atan2(offset[1], offset[0])
    phi = math.asin(radius / distance)
    threat = moving_threat(centre, np.zeros(2), radius)
    chosen = []
    for side in (1.0, -1.0):
        desired = beta + side * deviation
        normals, offsets, _ = r2_lines(lookahead, beta, desired, threat)
        n, b = normals[0], offsets[0]
        assert n @ centre - b == pytest.approx(radius, rel=1e-9, abs=1e-9)
        # Which tangent: the line direction is perpendicular to n.
        direction = np.array([-n[1], n[0]])
        candidates = {+1.0: beta + phi, -1.0: beta - phi}
        picked = [
            s
            for s, theta in candidates.items()
            if abs(direction @ np.array([math.cos(theta), math.sin(theta)])) > 1 - 1e-9
        ]
        assert len(picked) == 1
        deviations = {s: abs(float(wrap_angle(t - desired))) for s, t in candidates.items()}
        assert deviations[picked[0]] == pytest.approx(min(deviations.values()))
        chosen.append(picked[0])
        # The line touches the circle on the picked side of the bearing (left for +1), so
        # the vehicle is sent round that side.
        touch = centre - radius * n
        cross = offset[0] * (touch - lookahead)[1] - offset[1] * (touch - lookahead)[0]
        assert np.sign(cross) == picked[0]
        assert n @ lookahead <= b + 1e-9
    assert chosen == [1.0, -1.0]


def test_r2_worked_example() -> None:
    # P* at the origin, circle of radius 50 at (100, 0): tangents at +-30 degrees.
    threat = Threat(ThreatKind.OBSTACLE, 0, np.tile([100.0, 0.0], (N_P + 1, 1)), 50.0, 0.0)
    normals, offsets, active = lookahead_halfplanes(
        np.zeros(2), 0.0, math.radians(10.0), threat, PARAMS
    )
    # Left tangent (direction +30 deg): admissible side is above it, -sin30 x + cos30 y >= 0,
    # i.e. normal (sin30, -cos30) . P <= 0.
    np.testing.assert_allclose(
        normals[0], [math.sin(math.radians(30)), -math.cos(math.radians(30))], atol=1e-12
    )
    assert offsets[0] == pytest.approx(0.0, abs=1e-12)
    assert active.all()


def test_r2_activation() -> None:
    threat = Threat(ThreatKind.OBSTACLE, 0, np.tile([100.0, 0.0], (N_P + 1, 1)), 20.0, 0.0)
    limit = PARAMS.lookahead_activation_rad
    for heading, expected in ((0.0, True), (limit - 0.01, True), (limit + 0.01, False)):
        _, _, active = lookahead_halfplanes(np.zeros(2), heading, 0.0, threat, PARAMS)
        assert active.tolist() == [expected] * (N_P + 1), heading
    # P* inside the inflated circle: no tangent, inactive, still finite.
    normals, offsets, active = lookahead_halfplanes(np.array([95.0, 0.0]), 0.0, 0.0, threat, PARAMS)
    assert not active.any()
    assert np.all(np.isfinite(normals)) and np.all(np.isfinite(offsets))


# ---------------------------------------------------------------- prediction and threat set


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(0, 5), steps=st.integers(1, 20))
def test_constant_velocity_prediction(seed: int, m: int, steps: int) -> None:
    rng = np.random.default_rng(seed)
    positions, velocities = rng.normal(size=(m, 2)) * 100, rng.normal(size=(m, 2)) * 5
    dt = 0.2
    predicted = predict_aircraft(positions, velocities, steps, dt)
    assert predicted.shape == (m, steps + 1, 2)
    for j in range(m):
        for k in range(steps + 1):
            np.testing.assert_allclose(predicted[j, k], positions[j] + k * dt * velocities[j])


@PROPERTY
@given(
    seed=st.integers(0, 2**32 - 1),
    n_obstacles=st.integers(0, 8),
    n_aircraft=st.integers(0, 8),
    max_threats=st.integers(1, 5),
)
def test_threat_set_respects_d_safety_orders_nearest_first_and_caps(
    seed: int, n_obstacles: int, n_aircraft: int, max_threats: int
) -> None:
    params = GuidanceParams(max_threats=max_threats)
    rng = np.random.default_rng(seed)
    own = rng.uniform(-20.0, 20.0, 2)
    obstacles = np.column_stack(
        (rng.uniform(-80.0, 80.0, (n_obstacles, 2)), rng.uniform(2.0, 30.0, n_obstacles))
    )
    others = rng.uniform(-60.0, 60.0, (n_aircraft, 2))
    other_vel = rng.uniform(-8.0, 8.0, (n_aircraft, 2))
    threats = threat_set(own, others, other_vel, obstacles, params)

    r = params.aircraft_radius_m
    expected: list[tuple[float, ThreatKind, int]] = []
    for k, (x, y, radius) in enumerate(obstacles):
        clearance = math.hypot(x - own[0], y - own[1]) - radius - r
        if clearance <= params.safety_distance_m:
            expected.append((clearance, ThreatKind.OBSTACLE, k))
    for m, (x, y) in enumerate(others):
        clearance = math.hypot(x - own[0], y - own[1]) - 2.0 * r
        if clearance <= params.safety_distance_m:
            expected.append((clearance, ThreatKind.AIRCRAFT, m))
    expected.sort(key=lambda e: e[0])
    # The nearest, but with a place for the nearest of each kind present (from two places).
    chosen = expected[:max_threats]
    for kind in (ThreatKind.OBSTACLE, ThreatKind.AIRCRAFT):
        nearest = next((e for e in expected if e[1] is kind), None)
        if max_threats >= 2 and nearest is not None and nearest not in chosen:
            chosen = sorted([*chosen[: max_threats - 1], nearest], key=lambda e: e[0])
    expected = chosen
    assert len(threats) == min(len(expected), max_threats)
    clearances = [t.clearance for t in threats]
    assert clearances == sorted(clearances)
    for threat, (clearance, kind, index) in zip(threats, expected, strict=False):
        assert threat.clearance == pytest.approx(clearance)
        assert threat.clearance <= params.safety_distance_m
        assert (threat.kind, threat.index) == (kind, index)  # random floats: no ties
        assert threat.centres.shape == (N_P + 1, 2)
        if threat.kind is ThreatKind.OBSTACLE:
            x, y, radius = obstacles[threat.index]
            np.testing.assert_allclose(threat.centres, np.tile([x, y], (N_P + 1, 1)))
            assert threat.radius == pytest.approx(radius + r + params.threat_margin_m)
        else:
            np.testing.assert_allclose(
                threat.centres,
                predict_aircraft(
                    others[threat.index][None],
                    other_vel[threat.index][None],
                    N_P,
                    params.sample_period_s,
                )[0],
            )
            assert threat.radius == pytest.approx(2.0 * r + params.threat_margin_m)
    # Nothing nearer than the farthest returned threat was left out.
    if threats and len(expected) > len(threats):
        assert expected[len(threats)][0] >= threats[-1].clearance


def test_threat_set_boundary_and_empty() -> None:
    own = np.zeros(2)
    r, d = PARAMS.aircraft_radius_m, PARAMS.safety_distance_m
    # Edge-to-edge exactly d_safety is a threat; a little more is not.
    obstacles = np.array([[10.0 + r + d, 0.0, 10.0], [0.0, 10.0 + r + d + 0.01, 10.0]])
    threats = threat_set(own, np.zeros((0, 2)), np.zeros((0, 2)), obstacles, PARAMS)
    assert [(t.kind, t.index) for t in threats] == [(ThreatKind.OBSTACLE, 0)]
    assert threat_set(own, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3)), PARAMS) == []
    aircraft = np.array([[2 * r + d, 0.0], [0.0, 2 * r + d + 0.01]])
    threats = threat_set(own, aircraft, np.zeros((2, 2)), np.zeros((0, 3)), PARAMS)
    assert [(t.kind, t.index) for t in threats] == [(ThreatKind.AIRCRAFT, 0)]


def test_inflated_circle_prevents_contact() -> None:
    """Outside the inflated circle the two bodies cannot touch: R >= sum of the real radii."""
    own = np.zeros(2)
    threats = threat_set(
        own,
        np.array([[12.0, 0.0]]),
        np.zeros((1, 2)),
        np.array([[0.0, 30.0, 15.0]]),
        PARAMS,
    )
    by_kind = {t.kind: t for t in threats}
    assert by_kind[ThreatKind.AIRCRAFT].radius > 2 * PARAMS.aircraft_radius_m
    assert by_kind[ThreatKind.OBSTACLE].radius > 15.0 + PARAMS.aircraft_radius_m


# ---------------------------------------------------------------- age-grown threats


def test_uncertainty_growth_is_zero_when_fresh_quadratic_then_capped() -> None:
    a = PARAMS.accel_normal_max_mps2
    cap = uncertainty_cap(PARAMS)
    assert cap == pytest.approx(
        PARAMS.desired_distance_m - 2 * PARAMS.aircraft_radius_m - PARAMS.safety_distance_m
    )
    ages = np.array([0.0, 0.2, 1.0, 1.4, 10.0, -1.0])
    np.testing.assert_allclose(
        uncertainty_growth(ages, PARAMS), [0.0, 0.1 * 0.2 * a, 0.5 * a, 0.98 * a, cap, 0.0]
    )


@PROPERTY
@given(ages=st.lists(st.floats(0.0, 60.0), min_size=2, max_size=2))
def test_uncertainty_growth_never_shrinks_with_age(ages: list[float]) -> None:
    young, old = sorted(ages)
    grown = uncertainty_growth(np.array([young, old]), PARAMS)
    assert 0.0 <= grown[0] <= grown[1] <= uncertainty_cap(PARAMS)


def test_an_old_state_grows_the_aircraft_circle_and_brings_it_nearer() -> None:
    own = np.zeros(2)
    other = np.array([[2 * PARAMS.aircraft_radius_m + PARAMS.safety_distance_m + 2.0, 0.0]])
    still = np.zeros((1, 2))
    base = 2.0 * PARAMS.aircraft_radius_m + PARAMS.threat_margin_m
    assert threat_set(own, other, still, np.zeros((0, 3)), PARAMS, np.array([0.0])) == []
    # 1 s old: it may be 2.5 m nearer, so it is a threat, with a circle grown as much.
    (threat,) = threat_set(own, other, still, np.zeros((0, 3)), PARAMS, np.array([1.0]))
    growth = 0.5 * PARAMS.accel_normal_max_mps2
    assert threat.radius == pytest.approx(base + growth)
    assert threat.clearance == pytest.approx(PARAMS.safety_distance_m + 2.0 - growth)


@PROPERTY
@given(age=st.floats(0.0, 100.0), bearing=angle)
def test_uncertainty_alone_never_makes_a_neighbour_at_the_mesh_spacing_a_threat(
    age: float, bearing: float
) -> None:
    d_bar = PARAMS.desired_distance_m + 1e-6
    other = d_bar * np.array([[math.cos(bearing), math.sin(bearing)]])
    threats = threat_set(
        np.zeros(2), other, np.zeros((1, 2)), np.zeros((0, 3)), PARAMS, np.array([age])
    )
    assert threats == []


def test_a_lost_peer_is_a_static_grown_threat_after_the_others() -> None:
    own = np.zeros(2)
    others = np.array([[20.0, 0.0]])
    moving = np.array([[0.0, 5.0]])
    lost = np.array([[0.0, 30.0, 8.0]])  # silent, its last state 8 s old
    threats = threat_set(own, others, moving, np.zeros((0, 3)), PARAMS, np.array([0.0]), lost)
    by_index = {t.index: t for t in threats}
    assert set(by_index) == {0, 1} and all(t.kind is ThreatKind.AIRCRAFT for t in threats)
    np.testing.assert_allclose(by_index[1].centres, np.tile([0.0, 30.0], (N_P + 1, 1)))
    cap = uncertainty_cap(PARAMS)
    assert by_index[1].radius == pytest.approx(
        2 * PARAMS.aircraft_radius_m + PARAMS.threat_margin_m + cap
    )
    assert by_index[1].clearance == pytest.approx(30.0 - 2 * PARAMS.aircraft_radius_m - cap)
    assert threats[0].index == 1  # nearest first: the grown one is the nearer
