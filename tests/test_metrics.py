"""Swarm metrics (gcs/metrics.py): packing density (eq. 31), order, union, algebraic
connectivity, clearance, smoothness on signals whose answers are known in closed form, and the
per-run accumulator."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.guidance.params import GuidanceParams
from gcs.metrics import (
    AT_LIMIT_TOLERANCE,
    SIGN_DEADBAND,
    SPEED_FLOOR_MPS,
    CommandLimits,
    RunMetrics,
    Smoothness,
    algebraic_connectivity,
    obstacle_clearances,
    order_parameter,
    packing_density,
    pair_distances,
    pair_rows,
    pairwise_distances,
    smoothness,
    union_measure,
)

D_BAR = 40.0


# ---------------------------------------------------------------- packing density


@pytest.mark.parametrize("n", [1, 2, 5, 12])
def test_packing_density_is_one_for_non_overlapping_discs(n: int) -> None:
    positions = np.column_stack((np.arange(n) * (D_BAR + 1.0), np.zeros(n)))
    assert packing_density(positions, D_BAR) == pytest.approx(1.0, abs=1e-9)


def test_packing_density_of_touching_discs_is_one() -> None:
    positions = np.array([[0.0, 0.0], [D_BAR, 0.0], [D_BAR / 2, D_BAR * math.sqrt(3) / 2]])
    assert packing_density(positions, D_BAR) == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("spacing_fraction", [0.0, 0.25, 0.5, 0.9])
def test_packing_density_exceeds_one_for_overlapping_discs(spacing_fraction: float) -> None:
    positions = np.array([[0.0, 0.0], [spacing_fraction * D_BAR, 0.0]])
    density = packing_density(positions, D_BAR)
    assert density > 1.0
    # Closed form: union of two discs of radius r at distance d.
    r, d = D_BAR / 2, spacing_fraction * D_BAR
    lens = 2 * r * r * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r * r - d * d)
    union = 2 * math.pi * r * r - lens
    assert density == pytest.approx(2 * math.pi * r * r / union, rel=2e-3)


def test_packing_density_of_coincident_discs_is_n() -> None:
    assert packing_density(np.zeros((4, 2)), D_BAR) == pytest.approx(4.0)


def test_packing_density_grows_as_a_swarm_is_squeezed() -> None:
    base = np.array(
        [[i * D_BAR + 0.5 * D_BAR * (j % 2), j * D_BAR * 0.866] for i in range(4) for j in range(3)]
    )
    densities = [packing_density(base * s, D_BAR) for s in (1.0, 0.8, 0.6)]
    assert densities[0] == pytest.approx(1.0, abs=1e-2)
    assert densities[0] < densities[1] < densities[2]


# ---------------------------------------------------------------- order


def brute_order(headings: np.ndarray) -> float:
    pairs = list(itertools.permutations(range(len(headings)), 2))
    return float(np.mean([math.cos(headings[i] - headings[j]) for i, j in pairs]))


def test_order_is_one_when_aligned() -> None:
    assert order_parameter(np.full(7, 0.9)) == pytest.approx(1.0)
    assert order_parameter(np.array([0.3])) == 1.0
    assert order_parameter(np.zeros(0)) == 1.0


def test_order_of_opposite_pairs() -> None:
    # Mean pairwise cosine: one opposite pair is -1; many opposite pairs tend to 0 (-1/(N-1)).
    assert order_parameter(np.array([0.0, math.pi])) == pytest.approx(-1.0)
    many = np.tile([0.4, 0.4 + math.pi], 50)
    assert order_parameter(many) == pytest.approx(-1.0 / 99.0)
    assert abs(order_parameter(many)) < 0.02


@settings(derandomize=True, max_examples=100, deadline=None)
@given(headings=st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=12))
def test_order_is_the_mean_pairwise_cosine(headings: list[float]) -> None:
    values = np.array(headings)
    assert order_parameter(values) == pytest.approx(brute_order(values), abs=1e-9)
    assert -1.0 - 1e-9 <= order_parameter(values) <= 1.0 + 1e-9


# ---------------------------------------------------------------- union and connectivity


def test_union_measure() -> None:
    assert union_measure(1, 10) == 1.0
    assert union_measure(10, 10) == 0.0
    assert union_measure(2, 5) == pytest.approx(0.75)
    assert union_measure(1, 1) == 1.0


@pytest.mark.parametrize("n", [2, 3, 5, 10, 30])
def test_algebraic_connectivity_of_a_path(n: int) -> None:
    arcs = np.array([[i, i + 1] for i in range(n - 1)], dtype=np.int64)
    expected = 2.0 * (1.0 - math.cos(math.pi / n)) / n
    assert algebraic_connectivity(n, arcs) == pytest.approx(expected, rel=1e-9)
    # Listing an arc twice or backwards changes nothing.
    doubled = np.vstack((arcs, arcs[:, ::-1]))
    assert algebraic_connectivity(n, doubled) == pytest.approx(expected, rel=1e-9)


def test_algebraic_connectivity_of_complete_and_split_graphs() -> None:
    n = 6
    complete = np.array(list(itertools.combinations(range(n), 2)), dtype=np.int64)
    assert algebraic_connectivity(n, complete) == pytest.approx(1.0)
    split = np.array([[0, 1], [1, 2], [3, 4], [4, 5]], dtype=np.int64)
    assert algebraic_connectivity(n, split) == pytest.approx(0.0, abs=1e-12)
    assert algebraic_connectivity(1, np.zeros((0, 2), dtype=np.int64)) == 1.0


# ---------------------------------------------------------------- distances and the run


def test_pairwise_distances_and_clearances() -> None:
    positions = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(pairwise_distances(positions), [[0.0, 5.0], [5.0, 0.0]])
    clearance = obstacle_clearances(positions, np.array([[0.0, 10.0, 2.0]]), 1.0)
    np.testing.assert_allclose(clearance, [[7.0], [np.hypot(3, 6) - 3.0]])
    assert obstacle_clearances(positions, np.zeros((0, 3)), 1.0).shape == (2, 0)


@settings(max_examples=30, deadline=None)
@given(st.integers(min_value=2, max_value=12), st.integers(min_value=1, max_value=3))
def test_pair_distances_are_the_upper_triangle_of_pairwise(n: int, steps: int) -> None:
    positions = np.random.default_rng(n * 10 + steps).normal(scale=50.0, size=(steps, n, 2))
    rows_i, rows_j = pair_rows(n)
    assert list(zip(rows_i, rows_j, strict=True)) == list(itertools.combinations(range(n), 2))
    full = pairwise_distances(positions)  # (S, N, N) for a stack of positions
    np.testing.assert_allclose(pair_distances(positions), full[:, rows_i, rows_j], atol=1e-12)
    np.testing.assert_allclose(full[0], pairwise_distances(positions[0]), atol=1e-12)
    assert not rows_i.flags.writeable  # cached: shared by every caller


def test_run_metrics_counts_contacts_once_and_keeps_minima() -> None:
    metrics = RunMetrics(aircraft_radius=5.0)
    obstacles = np.array([[100.0, 0.0, 10.0]])
    metrics.observe_positions(np.array([[0.0, 0.0], [9.0, 0.0], [50.0, 0.0]]), obstacles)
    metrics.observe_positions(np.array([[0.0, 0.0], [9.5, 0.0], [86.0, 0.0]]), obstacles)
    assert metrics.collided_pairs == {(0, 1)}
    assert metrics.min_separation_m == pytest.approx(9.0)
    assert metrics.obstacle_hits == {(2, 0)}
    assert metrics.min_obstacle_clearance_m == pytest.approx(-1.0)


def test_run_metrics_d_mean_window_and_averages() -> None:
    metrics = RunMetrics(aircraft_radius=5.0)
    positions = np.array([[0.0, 0.0], [40.0, 0.0]])
    arcs = np.array([[0, 1]], dtype=np.int64)
    for k in range(30):
        d = 30.0 if k < 10 else 40.0
        metrics.observe_tick(float(k), positions, np.zeros(2), arcs, 1, d)
    metrics.observe_tick(30.0, positions, np.zeros(2), arcs, 1, math.nan)
    assert metrics.d_mean_over_last(10.0) == pytest.approx(40.0)  # NaN skipped
    assert metrics.d_mean_over_last(100.0) == pytest.approx((10 * 30 + 20 * 40) / 30)
    averages = metrics.averages()
    assert averages["safety"] == pytest.approx(1.0)
    assert averages["order"] == pytest.approx(1.0)
    assert averages["union"] == pytest.approx(1.0)
    assert averages["connectivity"] == pytest.approx(1.0)  # two nodes, one arc
    assert math.isnan(RunMetrics(aircraft_radius=5.0).d_mean_over_last(10.0))


# ---------------------------------------------------------------- smoothness

DT = 0.2
LIMITS = CommandLimits(-10.0, 10.0, -5.0, 5.0)


def _ticks(duration_s: float, dt: float = DT) -> np.ndarray:
    return np.arange(round(duration_s / dt) + 1) * dt


def _straight(t: np.ndarray, n: int = 1, speed: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, n, 2) positions and velocities of n vehicles flying east side by side."""
    velocities = np.zeros((t.size, n, 2))
    velocities[..., 0] = speed
    positions = velocities * t[:, None, None]
    positions[..., 1] = 50.0 * np.arange(n)
    return positions, velocities


def _measure(
    t: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    u_speed: np.ndarray | None = None,
    u_heading: np.ndarray | None = None,
    limits: CommandLimits = LIMITS,
    avoiding: np.ndarray | None = None,
) -> Smoothness:
    zeros = np.zeros(positions.shape[:2])
    return smoothness(
        t, positions, velocities, zeros if u_speed is None else u_speed,
        zeros if u_heading is None else u_heading, limits, avoiding,
    )  # fmt: skip


def _sampled_sine(t: np.ndarray, frequency_hz: float, amplitude: float = 2.0) -> np.ndarray:
    """A sine whose samples (every DT, a whole even number of them a period) sit half a step
    either side of each zero, so every one of its 2 f zero crossings a second is a flip beyond
    SIGN_DEADBAND."""
    return np.asarray(amplitude * np.sin(2 * np.pi * frequency_hz * (t + DT / 2)))


@pytest.mark.parametrize("frequency_hz", [0.05, 0.25, 0.5, 1.25])
def test_a_sine_command_changes_sign_twice_a_period(frequency_hz: float) -> None:
    """u = A sin(2 pi f t) changes sign 2 f times a second: 120 f per vehicle-minute."""
    t = _ticks(60.0)
    positions, velocities = _straight(t)
    sine = _sampled_sine(t, frequency_hz)[:, None]
    result = _measure(t, positions, velocities, u_speed=2.0 * sine, u_heading=sine)
    assert result["vehicle_minutes"] == pytest.approx(1.0)
    assert result["u_psi_sign_changes_per_min"] == pytest.approx(120.0 * frequency_hz)
    assert result["u_v_sign_changes_per_min"] == pytest.approx(120.0 * frequency_hz)
    # the flight is straight whatever was commanded: the flown figures come from the velocities
    assert result["turn_rate_rms_rps"] == 0.0
    assert result["accel_along_rms_mps2"] == 0.0 and result["energy_mean_m2ps3"] == 0.0


def test_sign_changes_are_per_vehicle_minute_over_the_commanded_time() -> None:
    """Two vehicles, 0.25 Hz and 0.5 Hz, the second commanded only for the first 30 s: 30 + 30
    sign changes over 1.5 vehicle-minutes."""
    t = _ticks(60.0)
    positions, velocities = _straight(t, n=2)
    u = np.column_stack([_sampled_sine(t, f) for f in (0.25, 0.5)])
    u[t > 30.0 + 1e-9, 1] = np.nan  # no command flown (a live agent no longer guiding)
    result = _measure(t, positions, velocities, u_heading=u)
    assert result["vehicle_minutes"] == pytest.approx(1.5)
    assert result["u_psi_sign_changes_per_min"] == pytest.approx(60.0 / 1.5)


def test_a_sign_change_is_a_flip_between_ticks_beyond_the_deadband() -> None:
    t = _ticks(1.6)  # 9 ticks
    positions, velocities = _straight(t)
    small = 0.9 * SIGN_DEADBAND * (-1.0) ** np.arange(t.size)  # noise about zero
    beyond = 1.1 * SIGN_DEADBAND
    # flips: 1 -> -1, -1 -> 1, 1 -> -beyond, -beyond -> beyond; none through the deadband
    # (-1 -> small -> 1) nor across a tick without a command
    u = np.array([1.0, -1.0, 0.9 * SIGN_DEADBAND, 1.0, np.nan, -1.0, 1.0, -beyond, beyond])
    result = _measure(t, positions, velocities, u_speed=small[:, None], u_heading=u[:, None])
    assert result["u_v_sign_changes_per_min"] == 0.0
    # 6 intervals without the missing tick's two are the exposure
    assert result["u_psi_sign_changes_per_min"] == pytest.approx(4 / (6 * DT / 60.0))


@pytest.mark.parametrize("rate_rps, speed", [(0.3, 5.0), (-1.0, 3.0), (0.05, 10.0)])
def test_a_constant_rate_turn_is_flown_at_its_rate(rate_rps: float, speed: float) -> None:
    """A circle flown at speed V and turn rate w, sampled every DT: the turn rate flown is w
    exactly; the velocity's change over a tick is the chord 2 V sin(w DT / 2), square to the mean
    velocity, so the acceleration is all across the path; the path through the samples is n
    chords of the circle of radius V / w."""
    t = _ticks(20.0)
    psi = rate_rps * t
    heading = np.column_stack((np.cos(psi), np.sin(psi)))
    velocities = (speed * heading)[:, None, :]
    radius = speed / rate_rps
    positions = (radius * np.column_stack((np.sin(psi), 1.0 - np.cos(psi))))[:, None, :]
    result = _measure(t, positions, velocities)
    chord_accel = 2.0 * speed * abs(math.sin(rate_rps * DT / 2.0)) / DT
    assert result["turn_rate_rms_rps"] == pytest.approx(abs(rate_rps), rel=1e-9)
    assert result["accel_along_rms_mps2"] == pytest.approx(0.0, abs=1e-9)
    assert result["accel_across_rms_mps2"] == pytest.approx(chord_accel, rel=1e-9)
    assert result["energy_mean_m2ps3"] == pytest.approx(chord_accel**2 * 20.0, rel=1e-9)
    swept = abs(rate_rps) * 20.0
    chords = (t.size - 1) * 2.0 * abs(radius) * math.sin(abs(rate_rps) * DT / 2.0)
    straight = 2.0 * abs(radius) * math.sin(swept / 2.0)
    assert result["path_ratio_mean"] == pytest.approx(chords / abs(straight), rel=1e-9)


def test_a_straight_path_has_ratio_one_and_no_turn() -> None:
    t = _ticks(30.0)
    positions, velocities = _straight(t, n=3, speed=7.0)
    result = _measure(t, positions, velocities)
    assert result["path_ratio_mean"] == pytest.approx(1.0)
    assert result["path_ratio_max"] == pytest.approx(1.0)
    assert result["turn_rate_rms_rps"] == 0.0
    assert result["accel_across_rms_mps2"] == 0.0
    assert result["u_psi_sign_changes_per_min"] == 0.0
    assert result["u_psi_at_limit_share"] == 0.0 and result["avoidance_share"] == 0.0


def test_a_straight_acceleration_is_along_the_path() -> None:
    """Speeding up from 3 to 9 m/s at 0.5 m/s^2 east: along RMS 0.5, across 0, energy a^2 T."""
    t = _ticks(12.0)
    speed = 3.0 + 0.5 * t
    velocities = np.zeros((t.size, 1, 2))
    velocities[:, 0, 0] = speed
    positions = np.zeros_like(velocities)
    positions[:, 0, 0] = 3.0 * t + 0.25 * t**2
    result = _measure(t, positions, velocities)
    assert result["accel_along_rms_mps2"] == pytest.approx(0.5)
    assert result["accel_across_rms_mps2"] == pytest.approx(0.0, abs=1e-12)
    assert result["energy_mean_m2ps3"] == pytest.approx(0.25 * 12.0)
    assert result["path_ratio_mean"] == pytest.approx(1.0)


def test_a_vehicle_back_at_its_start_has_no_path_ratio() -> None:
    t = _ticks(4.0)
    positions, velocities = _straight(t, n=2)
    positions[:, 1] = positions[0, 1]  # the second hovers where it started
    velocities[:, 1] = 0.0
    result = _measure(t, positions, velocities)
    assert result["path_ratio_max"] == pytest.approx(1.0)  # the first alone


def test_shares_at_a_limit() -> None:
    """u_V at +-10 m/s^2 (the along bounds, within the tolerance) on 10 of the 40 vehicle-ticks;
    u_psi at the lateral bound over the speed, the speed floored as eq. 22 floors it."""
    t = _ticks(3.8)  # 20 ticks
    positions, velocities = _straight(t, n=2, speed=2.0)
    velocities[:, 1] = 0.1  # slower than SPEED_FLOOR_MPS: u_psi's limit is 5 / floor
    velocities[:, 1, 1] = 0.0
    u_v = np.zeros((t.size, 2))
    u_v[:10:2, 0], u_v[1:10:2, 0] = 10.0, -10.0 * (1.0 - 0.5 * AT_LIMIT_TOLERANCE)
    u_v[10:, 0] = 9.0  # not at the bound
    u_psi = np.zeros((t.size, 2))
    u_psi[:5, 0] = 5.0 / 2.0  # at the bound at 2 m/s
    u_psi[5:10, 0] = -0.9 * 5.0 / 2.0
    u_psi[:4, 1] = -5.0 / SPEED_FLOOR_MPS
    u_psi[4:, 1] = 0.9 * 5.0 / SPEED_FLOOR_MPS  # short of the floored limit
    result = _measure(t, positions, velocities, u_speed=u_v, u_heading=u_psi)
    assert result["u_v_at_limit_share"] == pytest.approx(10 / 40)
    assert result["u_psi_at_limit_share"] == pytest.approx((5 + 4) / 40)


def test_per_vehicle_limits() -> None:
    t = _ticks(1.0)
    positions, velocities = _straight(t, n=2)
    u_v = np.full((t.size, 2), 2.5)
    limits = CommandLimits.stacked([CommandLimits(-2.5, 2.5, -2.5, 2.5), LIMITS])
    result = _measure(t, positions, velocities, u_speed=u_v, limits=limits)
    assert result["u_v_at_limit_share"] == pytest.approx(0.5)  # the first vehicle's bound only


def test_command_limits_of_params_within_an_acceleration() -> None:
    params = GuidanceParams()
    assert CommandLimits.of(params) == CommandLimits(-10.0, 10.0, -5.0, 5.0)
    assert CommandLimits.of(params, 2.5) == CommandLimits(-2.5, 2.5, -2.5, 2.5)
    assert CommandLimits.of(params, 7.0) == CommandLimits(-7.0, 7.0, -5.0, 5.0)


def test_quiet_sign_changes_leave_out_the_avoidance() -> None:
    """A 0.5 Hz command, avoiding for the first 20 s of 60: 40 of its 60 sign changes fall in the
    40 quiet seconds."""
    t = _ticks(60.0)
    positions, velocities = _straight(t)
    u = _sampled_sine(t, 0.5)[:, None]
    avoiding = (t < 20.0 - 1e-9)[:, None]
    result = _measure(t, positions, velocities, u_heading=u, avoiding=avoiding)
    assert result["u_psi_sign_changes_per_min"] == pytest.approx(60.0)
    assert result["u_psi_sign_changes_per_min_quiet"] == pytest.approx(60.0)
    assert result["avoidance_share"] == pytest.approx(100 / 301)
    result = _measure(
        t, positions, velocities, u_heading=np.where(avoiding, u, 0.1), avoiding=avoiding
    )
    assert result["u_psi_sign_changes_per_min_quiet"] == 0.0  # the chatter was all avoidance


def test_nothing_to_measure_gives_none() -> None:
    empty = RunMetrics(aircraft_radius=5.0).smoothness(LIMITS)
    assert empty["vehicle_minutes"] == 0.0
    assert all(v is None for k, v in empty.items() if k != "vehicle_minutes")
    t = np.array([0.0])
    positions, velocities = _straight(t)
    assert _measure(t, positions, velocities)["turn_rate_rms_rps"] is None


def test_run_metrics_collects_the_flight_for_smoothness() -> None:
    t = _ticks(10.0)
    positions, velocities = _straight(t, n=2)
    rng = np.random.default_rng(0)
    u_v, u_psi = rng.normal(size=(2, t.size, 2))
    avoiding = rng.random((t.size, 2)) < 0.3
    metrics = RunMetrics(aircraft_radius=5.0)
    for k in range(t.size):
        metrics.observe_flight(t[k], positions[k], velocities[k], u_v[k], u_psi[k], avoiding[k])
    assert metrics.smoothness(LIMITS) == _measure(
        t, positions, velocities, u_v, u_psi, avoiding=avoiding
    )
