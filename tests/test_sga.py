"""Swarm guidance (section 4): the neighbour field of eq. 5 with its documented sign correction,
the ahead/behind operator (eq. 6), the desired heading and speed (eqs. 7-9) and the reference
trajectory (eq. 14)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from agent.guidance.geometry import wrap_angle
from agent.guidance.mpc import TrackingMpc
from agent.guidance.params import GuidanceParams
from agent.guidance.sga import (
    GuidanceDemand,
    ahead_weight,
    guidance_demand,
    neighbour_field,
    reference_trajectory,
)
from agent.guidance.tick import Mission, agent_tick
from tests.support.strategies import FloatArray, angles, points, property_settings

PROPERTY = property_settings(max_examples=200)
PARAMS = GuidanceParams(heading_inertia=0.0)  # eqs. 7-8 as printed; the inertia: see the end
D_BAR = PARAMS.desired_distance_m
ORIGIN = np.zeros(2)
FAR_EAST = np.array([10_000.0, 0.0])

point = points(300.0)
angle = angles


def polar(distance: float, bearing: float) -> FloatArray:
    return distance * np.array([math.cos(bearing), math.sin(bearing)])


# ---------------------------------------------------------------- eq. 5


@PROPERTY
@given(own=point, other=point)
def test_gamma_repulsive_inside_attractive_outside(own: FloatArray, other: FloatArray) -> None:
    offset = other - own
    distance = float(np.linalg.norm(offset))
    assume(distance > 1e-3)
    gamma = neighbour_field(own, other[None, :], PARAMS)[0]
    e = offset / distance
    # Along the line of centres.
    assert abs(gamma[0] * e[1] - gamma[1] * e[0]) <= 1e-9 * (1.0 + np.linalg.norm(gamma))
    along = float(gamma @ e)
    if distance < D_BAR:
        assert along < 0.0  # away from j
        assert along == pytest.approx(-PARAMS.k_repulsive * (D_BAR / distance - 1.0))
    elif distance > D_BAR:
        assert along > 0.0  # towards j
        assert along == pytest.approx(PARAMS.k_attractive * (distance / D_BAR - 1.0))


@pytest.mark.parametrize("bearing", np.linspace(-np.pi, np.pi, 9))
def test_gamma_vanishes_at_the_desired_distance_and_is_continuous(bearing: float) -> None:
    at = neighbour_field(ORIGIN, polar(D_BAR, bearing)[None], PARAMS)[0]
    np.testing.assert_allclose(at, 0.0, atol=1e-12)
    inside = neighbour_field(ORIGIN, polar(D_BAR - 1e-6, bearing)[None], PARAMS)[0]
    outside = neighbour_field(ORIGIN, polar(D_BAR + 1e-6, bearing)[None], PARAMS)[0]
    assert np.linalg.norm(inside) < 1e-6 and np.linalg.norm(outside) < 1e-6


def test_gamma_uses_k1_and_k2_separately() -> None:
    params = GuidanceParams(k_repulsive=2.0, k_attractive=7.0)
    near = neighbour_field(ORIGIN, np.array([[20.0, 0.0]]), params)[0]
    far = neighbour_field(ORIGIN, np.array([[80.0, 0.0]]), params)[0]
    np.testing.assert_allclose(near, [-2.0 * (40.0 / 20.0 - 1.0), 0.0])
    np.testing.assert_allclose(far, [7.0 * (80.0 / 40.0 - 1.0), 0.0])


def test_gamma_of_a_coincident_neighbour_is_finite() -> None:
    gamma = neighbour_field(np.array([5.0, 5.0]), np.array([[5.0, 5.0]]), PARAMS)
    assert np.all(np.isfinite(gamma))
    assert np.linalg.norm(gamma) > 0.0  # they still get pushed apart


def test_gamma_of_several_neighbours_row_by_row() -> None:
    others = np.array([[10.0, 0.0], [0.0, 80.0], [-40.0, 0.0]])
    gamma = neighbour_field(ORIGIN, others, PARAMS)
    assert gamma.shape == (3, 2)
    for row, other in enumerate(others):
        np.testing.assert_allclose(gamma[row], neighbour_field(ORIGIN, other[None], PARAMS)[0])


# ---------------------------------------------------------------- eq. 6


@PROPERTY
@given(own=point, other=point, heading=angle)
def test_ahead_operator_is_the_half_plane_in_front(
    own: FloatArray, other: FloatArray, heading: float
) -> None:
    offset = other - own
    assume(np.linalg.norm(offset) > 1e-3)
    forward = float(offset @ np.array([math.cos(heading), math.sin(heading)]))
    assume(abs(forward) > 1e-6 * np.linalg.norm(offset))  # away from the exact beam
    ahead = bool(ahead_weight(own, heading, other[None, :])[0])
    assert ahead == (forward > 0.0)
    # Turning round swaps ahead and behind.
    assert bool(ahead_weight(own, heading + math.pi, other[None, :])[0]) == (not ahead)


@pytest.mark.parametrize("blend_deg", [5.0, 20.0, 45.0])
def test_blended_ahead_operator_ramps_only_around_the_beam(blend_deg: float) -> None:
    blend = math.radians(blend_deg)
    bearings = np.linspace(-math.pi, math.pi, 721)
    others = np.column_stack((np.cos(bearings), np.sin(bearings))) * 40.0
    weight = ahead_weight(ORIGIN, 0.0, others, blend)
    step = ahead_weight(ORIGIN, 0.0, others)
    far_from_beam = np.abs(np.abs(bearings) - math.pi / 2) > blend
    assert np.array_equal(weight[far_from_beam], step[far_from_beam])
    assert np.all((weight >= 0.0) & (weight <= 1.0))
    # Continuous: neighbouring bearings never jump by more than the ramp's slope allows.
    assert np.max(np.abs(np.diff(weight))) <= (bearings[1] - bearings[0]) / (2 * blend) + 1e-9
    assert ahead_weight(ORIGIN, 0.0, polar(40.0, math.pi / 2)[None], blend)[0] == pytest.approx(0.5)


def test_ahead_operator_across_the_wrap() -> None:
    # Heading just below +pi, neighbour at bearing just above -pi: 0.02 rad apart, ahead.
    heading = math.pi - 0.01
    other = polar(50.0, -math.pi + 0.01)
    assert ahead_weight(ORIGIN, heading, other[None])[0]
    assert not ahead_weight(ORIGIN, 0.0, other[None])[0]


# ---------------------------------------------------------------- eqs. 7-9


def test_no_neighbours_heads_for_the_target_at_cruise_speed() -> None:
    target = np.array([300.0, 400.0])
    demand = guidance_demand(np.array([0.0, 0.0]), 2.5, np.zeros((0, 2)), target, PARAMS)
    assert demand.heading == pytest.approx(math.atan2(400.0, 300.0))
    assert demand.speed == pytest.approx(PARAMS.cruise_speed_mps)


@PROPERTY
@given(own=point, target=point, heading=angle)
def test_no_neighbours_heading_points_at_any_target(
    own: FloatArray, target: FloatArray, heading: float
) -> None:
    assume(np.linalg.norm(target - own) > 1e-3)
    demand = guidance_demand(own, heading, np.zeros((0, 2)), target, PARAMS)
    bearing = math.atan2(target[1] - own[1], target[0] - own[0])
    assert abs(float(wrap_angle(demand.heading - bearing))) < 1e-9
    assert -math.pi <= demand.heading < math.pi
    assert demand.speed == PARAMS.cruise_speed_mps


@pytest.mark.parametrize("side", [1.0, -1.0])
@pytest.mark.parametrize("distance", [10.0, 25.0, 39.0])
def test_heading_turns_away_from_a_neighbour_ahead_too_close(side: float, distance: float) -> None:
    """A neighbour ahead on the left (side=+1) turns the heading right, and vice versa."""
    neighbour = polar(distance, side * math.radians(40.0))
    demand = guidance_demand(ORIGIN, 0.0, neighbour[None], FAR_EAST, PARAMS)
    target_bearing = 0.0
    turn = float(wrap_angle(demand.heading - target_bearing))
    assert side * turn < 0.0
    # And the demanded direction has a component away from the neighbour... once the field
    # outweighs the target pull.
    repulsion = PARAMS.k_repulsive * (D_BAR / distance - 1.0)
    if repulsion > PARAMS.k_target:
        assert float(np.array([math.cos(demand.heading), math.sin(demand.heading)]) @ neighbour) < 0


def test_neighbour_behind_does_not_steer_but_counts_in_the_average() -> None:
    """Eq. 7 with the paper's step operator: only neighbours ahead add their field, but card(Q)
    counts all visible ones."""
    params = dataclasses.replace(PARAMS, ahead_blend_deg=0.0)
    ahead = polar(20.0, math.radians(60.0))
    behind = polar(20.0, math.radians(150.0))
    alone = guidance_demand(ORIGIN, 0.0, ahead[None], FAR_EAST, params)
    both = guidance_demand(ORIGIN, 0.0, np.vstack((ahead, behind)), FAR_EAST, params)
    gamma = neighbour_field(ORIGIN, ahead[None], params)[0]
    target_term = params.k_target * np.array([1.0, 0.0])
    assert alone.heading == pytest.approx(math.atan2(*(gamma + target_term)[::-1]))
    assert both.heading == pytest.approx(math.atan2(*(gamma / 2 + target_term)[::-1]))
    only_behind = guidance_demand(ORIGIN, 0.0, behind[None], FAR_EAST, params)
    assert only_behind.heading == pytest.approx(0.0)


def test_blended_operator_weighs_a_neighbour_by_how_far_ahead_it_is() -> None:
    """The default ramp (90 deg): a neighbour at bearing b off the heading weighs 1 - |b|/pi."""
    assert PARAMS.ahead_blend_deg == 90.0
    behind = polar(20.0, math.radians(150.0))
    gamma = neighbour_field(ORIGIN, behind[None], PARAMS)[0]
    demand = guidance_demand(ORIGIN, 0.0, behind[None], FAR_EAST, PARAMS)
    expected = (1.0 - 150.0 / 180.0) * gamma + PARAMS.k_target * np.array([1.0, 0.0])
    assert demand.heading == pytest.approx(math.atan2(expected[1], expected[0]))


@pytest.mark.parametrize(
    ("bearing_deg", "distance", "faster"),
    [
        (0.0, 80.0, True),  # far ahead: catch up
        (180.0, 80.0, False),  # far behind: wait
        (0.0, 25.0, False),  # too close ahead: back off
        (180.0, 25.0, True),  # too close behind: get away
        (60.0, 60.0, True),
        (-120.0, 60.0, False),
    ],
)
def test_eq9_speed_correction(bearing_deg: float, distance: float, faster: bool) -> None:
    params = GuidanceParams(k_speed=0.2, ahead_blend_deg=0.0)  # the paper's step operator
    neighbour = polar(distance, math.radians(bearing_deg))
    demand = guidance_demand(ORIGIN, 0.0, neighbour[None], FAR_EAST, params)
    magnitude = float(np.linalg.norm(neighbour_field(ORIGIN, neighbour[None], params)[0]))
    expected = params.cruise_speed_mps + (1 if faster else -1) * params.k_speed * magnitude
    expected = min(max(expected, params.speed_min_mps), params.speed_max_mps)
    assert demand.speed == pytest.approx(expected)
    assert (demand.speed > params.cruise_speed_mps) == faster
    # The default ramp keeps the direction of the correction, scaled by 2 Xi - 1.
    blended = guidance_demand(ORIGIN, 0.0, neighbour[None], FAR_EAST, GuidanceParams(k_speed=0.2))
    assert (blended.speed > params.cruise_speed_mps) == faster


def test_eq9_sums_without_averaging_and_clips_to_the_speed_limits() -> None:
    params = GuidanceParams(k_speed=0.1, ahead_blend_deg=0.0)
    far_ahead = np.array([[80.0, 0.0], [80.0, 10.0]])
    demand = guidance_demand(ORIGIN, 0.0, far_ahead, FAR_EAST, params)
    magnitudes = np.linalg.norm(neighbour_field(ORIGIN, far_ahead, params), axis=1)
    assert demand.speed == pytest.approx(params.cruise_speed_mps + 0.1 * magnitudes.sum())
    very_far = guidance_demand(ORIGIN, 0.0, np.array([[900.0, 0.0]]), FAR_EAST, PARAMS)
    assert very_far.speed == PARAMS.speed_max_mps
    very_far_behind = guidance_demand(ORIGIN, 0.0, np.array([[-900.0, 0.0]]), FAR_EAST, PARAMS)
    assert very_far_behind.speed == PARAMS.speed_min_mps


def test_neighbour_at_the_desired_distance_changes_nothing() -> None:
    demand = guidance_demand(ORIGIN, 0.3, polar(D_BAR, 0.2)[None], FAR_EAST, PARAMS)
    assert demand.heading == pytest.approx(0.0, abs=1e-12)
    assert demand.speed == pytest.approx(PARAMS.cruise_speed_mps)


def test_balanced_field_at_the_target_keeps_the_heading() -> None:
    """Nothing pulls (no neighbour, sitting on the target): fly straight on."""
    demand = guidance_demand(FAR_EAST, 1.0, np.zeros((0, 2)), FAR_EAST, PARAMS)
    assert demand.heading == pytest.approx(1.0)
    assert math.isfinite(demand.speed)


@PROPERTY
@given(
    own=point,
    heading=angle,
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(0, 6),
    target=point,
)
def test_demand_is_always_finite_and_within_limits(
    own: FloatArray, heading: float, seed: int, k: int, target: FloatArray
) -> None:
    others = np.random.default_rng(seed).uniform(-300.0, 300.0, size=(k, 2))
    demand = guidance_demand(own, heading, others, target, PARAMS)
    assert math.isfinite(demand.heading) and -math.pi <= demand.heading < math.pi
    assert PARAMS.speed_min_mps <= demand.speed <= PARAMS.speed_max_mps


# ---------------------------------------------------------------- eq. 14


@PROPERTY
@given(
    own=point,
    heading=angle,
    speed=st.floats(3.0, 10.0),
    n_p=st.integers(2, 20),
    dt=st.floats(0.05, 1.0),
)
def test_reference_trajectory_integrates_the_demanded_velocity(
    own: FloatArray, heading: float, speed: float, n_p: int, dt: float
) -> None:
    params = GuidanceParams(horizon_steps=n_p, control_steps=min(5, n_p), sample_period_s=dt)
    reference = reference_trajectory(own, GuidanceDemand(heading, speed), params)
    assert reference.shape == (n_p + 1, 4)
    velocity = speed * np.array([math.cos(heading), math.sin(heading)])
    np.testing.assert_allclose(reference[0, :2], own)
    np.testing.assert_allclose(reference[:, 2:], np.tile(velocity, (n_p + 1, 1)), atol=1e-12)
    # Eq. 14 step by step: x(p+1) = x(p) + v(p) dt.
    np.testing.assert_allclose(
        np.diff(reference[:, :2], axis=0), dt * reference[:-1, 2:], rtol=1e-9, atol=1e-9
    )
    np.testing.assert_allclose(reference[-1, :2], own + n_p * dt * velocity, atol=1e-8)


# ---------------------------------------------------------------- eq. 8, continuity

SMOOTH = GuidanceParams()
PAPER_EQ8 = PARAMS


def _formed_mesh_neighbour() -> float:
    """Distance of a neighbour dead ahead whose repulsion cancels the target pull exactly:
    k1 (d_bar / d - 1) = k_Target, the state of a vehicle held in its slot of a formed mesh."""
    return D_BAR / (1.0 + PARAMS.k_target / PARAMS.k_repulsive)


def test_paper_eq8_swings_when_the_field_cancels_and_the_inertia_does_not() -> None:
    """Gamma_i = 0 with the neighbour 1 cm nearer or farther: eq. 8 as printed reverses the
    demanded heading (pi apart); with the heading inertia it does not move."""
    d = _formed_mesh_neighbour()
    headings = {}
    for params in (PAPER_EQ8, SMOOTH):
        near = guidance_demand(ORIGIN, 0.0, polar(d - 0.01, 0.0)[None], FAR_EAST, params)
        far = guidance_demand(ORIGIN, 0.0, polar(d + 0.01, 0.0)[None], FAR_EAST, params)
        headings[params.heading_inertia] = abs(float(wrap_angle(near.heading - far.heading)))
    assert headings[0.0] == pytest.approx(math.pi)
    assert headings[1.0] < 1e-9


def test_inertia_keeps_a_balanced_field_on_the_own_heading() -> None:
    """Gamma_i = 0: the demand is the own heading (what eq. 8's fallback did only at exactly 0)."""
    d = _formed_mesh_neighbour()
    demand = guidance_demand(ORIGIN, 0.4, polar(d, 0.0)[None], FAR_EAST, SMOOTH)
    # The ramp weighs the neighbour by 1 - 0.4/pi now, so the field is not exactly balanced.
    assert abs(float(wrap_angle(demand.heading - 0.4))) < math.radians(1.0)


def test_a_lagging_vehicles_inertia_holds_to_its_last_demand_not_its_heading() -> None:
    """A balanced field with the vehicle still pointing 0.4 rad off its last demand (0.0): with
    h_i the own heading the demand would go back to 0.4; held to the last demand it stays."""
    d = _formed_mesh_neighbour()
    demand = guidance_demand(ORIGIN, 0.4, polar(d, 0.0)[None], FAR_EAST, SMOOTH, 0.0)
    assert abs(float(wrap_angle(demand.heading))) < math.radians(1.0)
    # A field stronger than c (a neighbour close ahead pushes west) turns it from its last
    # demand (2 rad) more than halfway towards the field.
    pushed = guidance_demand(ORIGIN, 0.0, polar(0.2 * d, 0.0)[None], FAR_EAST, SMOOTH, 2.0)
    assert abs(float(wrap_angle(pushed.heading - math.pi))) < 0.5 * (math.pi - 2.0)


@PROPERTY
@given(
    heading=angle,
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(1, 6),
    target_bearing=angle,
    nudge=st.floats(-1.0, 1.0),
)
def test_demanded_heading_moves_a_bounded_angle_when_the_inputs_move_a_little(
    heading: float, seed: int, k: int, target_bearing: float, nudge: float
) -> None:
    """Moving every neighbour by up to 1 cm and the own heading by up to 0.1 deg moves the
    demanded heading by at most 1 deg, wherever the paper's Gamma_i does not point behind the
    vehicle (where it does, a turn through the back is a choice of side, not a small move).

    Bound: with Gamma . h >= 0, |Gamma + c h| >= c, so the direction moves by at most
    asin(|delta Gamma + c delta h| / c); for neighbours 20-120 m away a 1 cm move changes each
    gamma_ij by < 0.01 (|d gamma / d x| < 0.7 per m) and the 0.1 deg term adds c * 1.7e-3."""
    rng = np.random.default_rng(seed)
    distance = rng.uniform(20.0, 120.0, size=k)
    bearing = rng.uniform(-math.pi, math.pi, size=k)
    others = distance[:, None] * np.column_stack((np.cos(bearing), np.sin(bearing)))
    target = polar(1_000.0, target_bearing)
    paper = guidance_demand(ORIGIN, heading, others, target, PAPER_EQ8)
    assume(math.cos(paper.heading - heading) >= 0.0)  # Gamma_i . h >= 0
    moved = others + rng.uniform(-0.01, 0.01, size=others.shape) / math.sqrt(2.0)
    turned = heading + nudge * math.radians(0.1)
    before = guidance_demand(ORIGIN, heading, others, target, SMOOTH)
    after = guidance_demand(ORIGIN, turned, moved, target, SMOOTH)
    assert abs(float(wrap_angle(after.heading - before.heading))) <= math.radians(1.0)
    assert abs(after.speed - before.speed) <= 0.05


# ------------------------------------------------- the backward pull (lagging vehicles)

NO_BACKWARD = dataclasses.replace(PARAMS, swarm_backward_share=0.0)


def test_a_leader_with_its_neighbours_far_behind_slows_but_is_not_turned_back() -> None:
    """The paper's field (share 1) turns a vehicle 60 m ahead of its neighbour round towards it
    (through the ramp's weight of a neighbour behind); with share 0 the neighbour still pulls it
    sideways, the target keeps it going, and eq. 9 alone makes it wait."""
    behind = polar(60.0, math.radians(-130.0))
    paper = guidance_demand(ORIGIN, 0.0, behind[None], FAR_EAST, PARAMS)
    cut = guidance_demand(ORIGIN, 0.0, behind[None], FAR_EAST, NO_BACKWARD)
    assert abs(float(wrap_angle(paper.heading))) > math.pi / 2  # the field points backwards
    assert 0.0 > float(wrap_angle(cut.heading)) > -math.pi / 2  # sideways, towards it, forwards
    assert cut.speed == paper.speed < PARAMS.cruise_speed_mps  # eq. 9 unchanged: it waits


def test_a_neighbour_too_close_ahead_turns_the_vehicle_aside_not_round() -> None:
    """Repulsion from a neighbour 10 m dead ahead points backwards: cut, it leaves the sideways
    part (here none but the target's) and eq. 9 slows the vehicle."""
    ahead = polar(10.0, math.radians(20.0))
    paper = guidance_demand(ORIGIN, 0.0, ahead[None], FAR_EAST, PARAMS)
    cut = guidance_demand(ORIGIN, 0.0, ahead[None], FAR_EAST, NO_BACKWARD)
    assert abs(float(wrap_angle(paper.heading))) > math.pi / 2
    assert -math.pi / 2 < float(wrap_angle(cut.heading)) < 0.0  # away from it, to the right
    assert cut.speed < PARAMS.cruise_speed_mps


def demanded_heading_with_a_neighbour_close_ahead(
    target: FloatArray, params: GuidanceParams
) -> float:
    """One tick of a vehicle flying east at the cruise speed, a neighbour 10 m ahead."""
    positions = np.vstack([ORIGIN, polar(10.0, math.radians(20.0))])
    cruise = np.full(2, params.cruise_speed_mps)
    mission = Mission(target, np.zeros((0, 3)))
    result = agent_tick(0, positions, cruise, np.zeros(2), mission, TrackingMpc(params))
    return float(wrap_angle(result.demand.heading))


def test_near_the_target_the_whole_backward_pull_is_kept() -> None:
    """At arrival a loop costs nothing and the push from a neighbour too close ahead holds the
    mesh open against the target's pull: within backward_pull_full_within_m of the mission's
    target the cut is lifted, beyond it (or with the range 0) it holds."""
    near, far = np.array([60.0, 0.0]), FAR_EAST
    assert abs(demanded_heading_with_a_neighbour_close_ahead(far, NO_BACKWARD)) < math.pi / 2
    assert abs(demanded_heading_with_a_neighbour_close_ahead(near, NO_BACKWARD)) > math.pi / 2
    everywhere = dataclasses.replace(NO_BACKWARD, backward_pull_full_within_m=0.0)
    assert abs(demanded_heading_with_a_neighbour_close_ahead(near, everywhere)) < math.pi / 2


@PROPERTY
@given(
    heading=angle,
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(1, 6),
    share=st.floats(0.0, 1.0),
)
def test_the_cut_only_shortens_the_swarm_terms_pull_against_the_heading(
    heading: float, seed: int, k: int, share: float
) -> None:
    """With the target straight ahead (and no inertia), the demand with any share < 1 is never
    further from the heading than the paper's, and with share 0 it is at most 90 deg off."""
    rng = np.random.default_rng(seed)
    neighbours = rng.uniform(-120.0, 120.0, size=(k, 2))
    assume(np.min(np.linalg.norm(neighbours, axis=1)) > 1.0)
    target = 10_000.0 * np.array([math.cos(heading), math.sin(heading)])
    paper = guidance_demand(ORIGIN, heading, neighbours, target, PARAMS)
    shared = dataclasses.replace(PARAMS, swarm_backward_share=share)
    cut = guidance_demand(ORIGIN, heading, neighbours, target, shared)
    off_paper = abs(float(wrap_angle(paper.heading - heading)))
    off_cut = abs(float(wrap_angle(cut.heading - heading)))
    assert off_cut <= off_paper + 1e-9
    none = guidance_demand(ORIGIN, heading, neighbours, target, NO_BACKWARD)
    assert abs(float(wrap_angle(none.heading - heading))) <= math.pi / 2 + 1e-9
    assert cut.speed == paper.speed  # eq. 9 is not touched
