"""The tracking MPC (section 5): the condensed prediction model (eq. 13), the output
post-processing (eq. 22, corrected), every hard constraint on every backend, convergence to the
reference, collision avoidance in closed loop (head-on pair, obstacle dead ahead), the fallback
path and the OSQP set-up-once contract.

The exact MIQP ("daqp-miqp") is run on a shortened horizon (n_p = 4, n_c = 2, hexagonal speed
polygons): at the default n_p = 10 with 8-gons one branch-and-bound solve takes up to ~13 s
(see test_miqp_default_solve_is_bounded_in_time), which no closed-loop test can afford.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from dataclasses import replace
from typing import Any

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from agent.guidance.mpc import MpcSolution, PredictionModel, TrackingMpc, output_postprocessing
from agent.guidance.params import ConfigError, GuidanceParams
from agent.guidance.qp import OsqpBackend, SolveStatus
from agent.guidance.sga import GuidanceDemand, reference_trajectory
from agent.guidance.threats import Threat, threat_set
from agent.guidance.tick import Mission, agent_tick
from agent.vehicle import HEADING, SPEED, VehicleLimits
from sitl.model import step_fleet

FloatArray = NDArray[np.float64]

BACKENDS = ["daqp", "osqp", "daqp-miqp"]
LIMITS = VehicleLimits()
NO_OBSTACLES = np.zeros((0, 3))


def params_for(solver: str, **overrides: Any) -> GuidanceParams:
    base = GuidanceParams(solver=solver)  # type: ignore[arg-type]
    if solver == "daqp-miqp":
        base = replace(base, horizon_steps=4, control_steps=2, speed_polygon_sides=6)
    return replace(base, **overrides)


def backend_param(solver: str) -> Any:
    marks = [pytest.mark.slow] if solver == "daqp-miqp" else []
    return pytest.param(solver, marks=marks, id=solver)


ALL_BACKENDS = [backend_param(s) for s in BACKENDS]


def heading_of(angle: float) -> FloatArray:
    return np.array([math.cos(angle), math.sin(angle)])


def along_across(accel: FloatArray, heading: float) -> tuple[float, float]:
    c, s = math.cos(heading), math.sin(heading)
    return c * accel[0] + s * accel[1], -s * accel[0] + c * accel[1]


# ---------------------------------------------------------------- eq. 22


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    speed=st.floats(0.6, 20.0),
    heading=st.floats(-math.pi, math.pi),
    ax=st.floats(-10.0, 10.0),
    ay=st.floats(-10.0, 10.0),
)
def test_output_postprocessing_is_corrected_eq22(
    speed: float, heading: float, ax: float, ay: float
) -> None:
    v = speed * heading_of(heading)
    a = np.array([ax, ay])
    u_speed, u_heading = output_postprocessing(speed, heading, a)
    assert u_speed == pytest.approx(float(v @ a) / np.linalg.norm(v), abs=1e-9)
    assert u_heading == pytest.approx((v[0] * a[1] - v[1] * a[0]) / float(v @ v), abs=1e-9)


def test_output_postprocessing_is_the_rate_of_change_of_speed_and_heading() -> None:
    """Finite differences of |v| and atan2(v) under v' = a agree with (u_V, u_psi)."""
    speed, heading, a = 6.0, 0.7, np.array([1.5, -2.0])
    v = speed * heading_of(heading)
    h = 1e-6
    v2 = v + h * a
    u_speed, u_heading = output_postprocessing(speed, heading, a)
    assert u_speed == pytest.approx((np.linalg.norm(v2) - speed) / h, rel=1e-4)
    assert u_heading == pytest.approx((math.atan2(v2[1], v2[0]) - heading) / h, rel=1e-4)


@pytest.mark.parametrize("speed", [0.0, 1e-12, 0.1])
def test_output_postprocessing_defined_at_zero_speed(speed: float) -> None:
    u_speed, u_heading = output_postprocessing(speed, 0.3, np.array([2.0, -1.0]))
    assert math.isfinite(u_speed) and math.isfinite(u_heading)
    assert u_speed == pytest.approx(2.0 * math.cos(0.3) - math.sin(0.3))
    # The turn uses the speed floor: bounded, and in the direction of the lateral part.
    lateral = -2.0 * math.sin(0.3) - math.cos(0.3)
    assert u_heading == pytest.approx(lateral / 0.5)


# ---------------------------------------------------------------- eq. 13


@pytest.mark.parametrize(("n_p", "n_c"), [(10, 5), (6, 6), (4, 1)])
def test_prediction_model_matches_stepping_eq13(n_p: int, n_c: int) -> None:
    dt = 0.2
    model = PredictionModel.build(n_p, n_c, dt)
    rng = np.random.default_rng(n_p + n_c)
    p0, v0 = rng.normal(size=2) * 10, rng.normal(size=2) * 3
    moves = rng.normal(size=(n_c, 2))
    a_matrix = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    b_matrix = np.vstack((np.zeros((2, 2)), dt * np.eye(2)))
    xi = np.concatenate((p0, v0))
    free_pos, free_vel = model.free_response(p0, v0)
    for p in range(n_p):
        xi = a_matrix @ xi + b_matrix @ moves[min(p, n_c - 1)]  # last move held
        position = free_pos[p] + np.array(
            [model.position_gain[p] @ moves[:, 0], model.position_gain[p] @ moves[:, 1]]
        )
        velocity = free_vel[p] + np.array(
            [model.velocity_gain[p] @ moves[:, 0], model.velocity_gain[p] @ moves[:, 1]]
        )
        np.testing.assert_allclose(position, xi[:2], atol=1e-12)
        np.testing.assert_allclose(velocity, xi[2:], atol=1e-12)


def test_prediction_model_with_velocity_lag_matches_a_fine_simulation() -> None:
    """Moves are setpoint accelerations; the vehicle follows the setpoint as v' = (w - v)/tau."""
    n_p, n_c, dt, tau = 10, 5, 0.2, 0.5
    model = PredictionModel.build(n_p, n_c, dt, tau)
    rng = np.random.default_rng(7)
    p0, v0, w0 = rng.normal(size=2) * 10, rng.normal(size=2) * 3, rng.normal(size=2) * 3
    moves = rng.normal(size=(n_c, 2))
    free_pos, free_vel = model.free_response(p0, v0, w0)
    pos, vel, setpoint = p0.copy(), v0.copy(), w0.copy()
    fine = 2000
    h = dt / fine
    for p in range(n_p):
        for _ in range(fine):  # midpoint steps: exact enough to check the discretisation
            a = moves[min(p, n_c - 1)]
            w_mid = setpoint + 0.5 * h * a
            v_mid = vel + 0.5 * h * (setpoint - vel) / tau
            pos = pos + h * v_mid
            vel = vel + h * (w_mid - v_mid) / tau
            setpoint = setpoint + h * a
        predicted = free_pos[p] + model.position_gain[p] @ moves
        np.testing.assert_allclose(predicted, pos, atol=1e-5)
        np.testing.assert_allclose(free_vel[p] + model.velocity_gain[p] @ moves, vel, atol=1e-5)
    # Without a lag the setpoint is the velocity: the measured one is all that counts.
    ideal = PredictionModel.build(n_p, n_c, dt)
    np.testing.assert_allclose(ideal.free_response(p0, v0, w0)[1], ideal.free_response(p0, v0)[1])


# ---------------------------------------------------------------- hard constraints


def random_problem(
    seed: int, params: GuidanceParams, with_threat: bool
) -> tuple[FloatArray, float, float, FloatArray, float, list[Threat]]:
    rng = np.random.default_rng(seed)
    speed = float(rng.uniform(params.speed_min_mps, params.speed_max_mps))
    heading = float(rng.uniform(-math.pi, math.pi))
    demand = GuidanceDemand(
        float(rng.uniform(-math.pi, math.pi)),
        float(rng.uniform(params.speed_min_mps, params.speed_max_mps)),
    )
    position = rng.uniform(-100.0, 100.0, 2)
    reference = reference_trajectory(position, demand, params)
    threats: list[Threat] = []
    if with_threat:
        bearing = heading + float(rng.uniform(-1.0, 1.0))
        centre = position + float(rng.uniform(30.0, 45.0)) * heading_of(bearing)
        obstacle = np.array([[centre[0], centre[1], float(rng.uniform(5.0, 20.0))]])
        threats = threat_set(position, np.zeros((0, 2)), np.zeros((0, 2)), obstacle, params)
    return position, speed, heading, reference, demand.heading, threats


def check_hard_constraints(
    solution: MpcSolution,
    params: GuidanceParams,
    speed: float,
    heading: float,
    tol: float,
) -> None:
    normal_max, normal_min = params.accel_normal_max_mps2, params.accel_normal_min_mps2
    if params.turn_radius_min_m > 0.0:
        cap = speed * speed / params.turn_radius_min_m
        normal_max, normal_min = min(normal_max, cap), max(normal_min, -cap)
    # The first move, as flown.
    along, across = along_across(solution.accel, heading)
    assert (
        params.accel_tangential_min_mps2 - 1e-9 <= along <= params.accel_tangential_max_mps2 + 1e-9
    )
    assert normal_min - 1e-9 <= across <= normal_max + 1e-9
    # Every planned move, recovered from the predicted velocities (eq. 13).
    dt = params.sample_period_s
    velocities = np.vstack((speed * heading_of(heading), solution.predicted_velocities))
    moves = np.diff(velocities, axis=0)[: params.control_steps] / dt
    for move in moves:
        m_along, m_across = along_across(move, heading)
        assert params.accel_tangential_min_mps2 - tol <= m_along
        assert m_along <= params.accel_tangential_max_mps2 + tol
        assert normal_min - tol <= m_across <= normal_max + tol
    # The move flown is the plan's first move (the clip guard did not hide a violation).
    np.testing.assert_allclose(solution.accel, moves[0], atol=tol)
    # Speeds: within the V_max polygon (so below V_max) unless slack was paid for.
    speeds = np.linalg.norm(solution.predicted_velocities, axis=1)
    assert np.all(speeds <= params.speed_max_mps + solution.max_speed_slack + tol)
    if solution.max_speed_slack <= 1e-6:
        assert np.all(speeds <= params.speed_max_mps + tol)
        assert np.all(speeds >= params.speed_min_mps - tol)


TOLERANCE = {"daqp": 1e-6, "osqp": 2e-2, "daqp-miqp": 1e-5}


@pytest.mark.parametrize("solver", ALL_BACKENDS)
@pytest.mark.parametrize("turn_radius", [0.0, 30.0])
@pytest.mark.parametrize("with_threat", [False, True], ids=["free", "threat"])
def test_every_hard_constraint_is_honoured(
    solver: str, turn_radius: float, with_threat: bool
) -> None:
    params = params_for(solver, turn_radius_min_m=turn_radius)
    mpc = TrackingMpc(params)
    cases = 6 if solver == "daqp-miqp" else 40
    statuses = []
    for seed in range(cases):
        position, speed, heading, reference, desired, threats = random_problem(
            seed, params, with_threat
        )
        solution = mpc.solve(position, speed, heading, reference, desired, threats)
        statuses.append(solution.status)
        assert np.all(np.isfinite(solution.accel))
        if solution.fallback:
            continue
        check_hard_constraints(solution, params, speed, heading, TOLERANCE[solver])
    assert statuses.count(SolveStatus.FAILED) == 0, statuses


@pytest.mark.parametrize("solver", ALL_BACKENDS)
def test_turn_radius_caps_the_lateral_acceleration(solver: str) -> None:
    """Eq. 20: a demanded hard turn at 4 m/s with r = 40 m gets at most V^2 / r = 0.4 m/s^2."""
    params = params_for(solver, turn_radius_min_m=40.0)
    mpc = TrackingMpc(params)
    speed = 4.0
    reference = reference_trajectory(np.zeros(2), GuidanceDemand(math.pi / 2, speed), params)
    solution = mpc.solve(np.zeros(2), speed, 0.0, reference, math.pi / 2, [])
    _, across = along_across(solution.accel, 0.0)
    assert 0.3 < across <= speed**2 / 40.0 + 1e-6
    unlimited = TrackingMpc(params_for(solver)).solve(
        np.zeros(2), speed, 0.0, reference, math.pi / 2, []
    )
    assert along_across(unlimited.accel, 0.0)[1] > 1.0


# ---------------------------------------------------------------- closed loop, one vehicle


def fly(
    mpc: TrackingMpc,
    states: FloatArray,
    missions: list[Mission],
    seconds: float,
) -> tuple[FloatArray, float, float, int]:
    """Fly agents on agent_tick; returns final states, min pair distance, min obstacle
    clearance (aircraft radius included) and fallback ticks."""
    params = mpc.params
    controllers = [mpc] + [TrackingMpc(params) for _ in range(states.shape[0] - 1)]
    dt = params.sample_period_s
    substeps = round(dt / 0.02)
    min_distance = min_clearance = math.inf
    fallbacks = 0
    obstacles = missions[0].obstacles
    for _ in range(round(seconds / dt)):
        results = [
            agent_tick(
                i, states[:, :2], states[:, SPEED], states[:, HEADING], missions[i], controllers[i]
            )
            for i in range(states.shape[0])
        ]
        fallbacks += sum(r.solution.fallback for r in results)
        u_speed = np.array([r.u_speed for r in results])
        u_heading = np.array([r.u_heading for r in results])
        for _ in range(substeps):
            states = step_fleet(states, u_speed, u_heading, LIMITS, dt / substeps)
            if states.shape[0] > 1:
                gap = np.linalg.norm(states[0, :2] - states[1, :2])
                min_distance = min(min_distance, float(gap))
            if obstacles.shape[0]:
                centre = np.linalg.norm(states[:, None, :2] - obstacles[None, :, :2], axis=2)
                clearance = centre - obstacles[None, :, 2] - params.aircraft_radius_m
                min_clearance = min(min_clearance, float(clearance.min()))
    return states, min_distance, min_clearance, fallbacks


CONVERGENCE_CASES = [(1.2, 7.0, 5.0), (-2.5, 3.5, 9.0), (math.pi - 0.05, 5.0, 5.0)]


@pytest.mark.parametrize(
    ("solver", "demand_heading", "demand_speed", "start_speed"),
    [
        pytest.param(solver.values[0], *case, marks=solver.marks, id=f"{solver.id}-{i}")
        for solver in ALL_BACKENDS
        for i, case in enumerate(CONVERGENCE_CASES)
    ],
)
def test_unthreatened_mpc_converges_to_the_reference(
    solver: str, demand_heading: float, demand_speed: float, start_speed: float
) -> None:
    params = params_for(solver)
    mpc = TrackingMpc(params)
    demand = GuidanceDemand(demand_heading, demand_speed)
    states = np.array([[0.0, 0.0, start_speed, 0.0]])
    for _ in range(round(30.0 / params.sample_period_s)):
        position = states[0, :2]
        reference = reference_trajectory(position, demand, params)
        solution = mpc.solve(
            position, states[0, SPEED], states[0, HEADING], reference, demand.heading, []
        )
        assert not solution.fallback
        u_speed, u_heading = output_postprocessing(
            states[0, SPEED], states[0, HEADING], solution.accel
        )
        states = step_fleet(states, np.array([u_speed]), np.array([u_heading]), LIMITS, 0.2)
    heading_error = abs(math.remainder(states[0, HEADING] - demand_heading, 2 * math.pi))
    assert heading_error < 0.01
    assert states[0, SPEED] == pytest.approx(demand_speed, abs=0.05)


@pytest.mark.parametrize("solver", ALL_BACKENDS)
def test_obstacle_dead_ahead_is_avoided(solver: str) -> None:
    params = params_for(solver)
    obstacle = np.array([[150.0, 0.0, 30.0]])
    mission = Mission(np.array([400.0, 0.0]), obstacle)
    states = np.array([[0.0, 0.0, 5.0, 0.0]])
    final, _, clearance, fallbacks = fly(TrackingMpc(params), states, [mission], 60.0)
    assert clearance > 0.0
    assert final[0, 0] > 220.0  # went past it, not stuck in front
    if solver != "daqp-miqp":
        assert fallbacks == 0


@pytest.mark.parametrize("solver", ALL_BACKENDS)
@pytest.mark.parametrize("offset", [0.0, 3.0], ids=["same-line", "offset-3m"])
def test_head_on_pair_separates(solver: str, offset: float) -> None:
    """Two aircraft on the same line flying at each other, each with its own TrackingMpc
    through agent_tick and its own target behind the other."""
    params = params_for(solver)
    states = np.array([[0.0, 0.0, 5.0, 0.0], [200.0, offset, 5.0, math.pi]])
    missions = [
        Mission(np.array([400.0, 0.0]), NO_OBSTACLES),
        Mission(np.array([-200.0, 0.0]), NO_OBSTACLES),
    ]
    final, min_distance, _, fallbacks = fly(TrackingMpc(params), states, missions, 40.0)
    assert min_distance > 2.0 * params.aircraft_radius_m
    if solver != "daqp-miqp":
        # They passed each other: each is now beyond the other along x. (The short-horizon
        # MIQP separates them too, but the pair then flies south side by side, each held by
        # the other's field: an SGA equilibrium of two agents with opposite targets.)
        assert final[0, 0] > final[1, 0]
        assert fallbacks == 0


# ---------------------------------------------------------------- failure path


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
@pytest.mark.parametrize("bad", ["position", "speed", "reference"])
def test_nan_input_falls_back_to_a_finite_flagged_command(solver: str, bad: str) -> None:
    """Behaviour found: no exception; status FAILED (fallback) and a finite command (the rest
    of the previous plan)."""
    params = params_for(solver)
    mpc = TrackingMpc(params)
    position, speed, heading = np.zeros(2), 5.0, 0.0
    reference = reference_trajectory(position, GuidanceDemand(0.5, 6.0), params)
    first = mpc.solve(position, speed, heading, reference, 0.5, [])
    assert not first.fallback
    if bad == "position":
        position = np.array([np.nan, 0.0])
    elif bad == "speed":
        speed = math.nan
    else:
        reference = reference * np.nan
    solution = mpc.solve(position, speed, heading, reference, 0.5, [])
    assert solution.fallback and solution.status is SolveStatus.FAILED
    assert np.all(np.isfinite(solution.accel))
    # The fallback is the previous plan shifted by one move (here still accelerating left).
    assert solution.accel[1] > 0.0
    u_speed, u_heading = output_postprocessing(
        speed if math.isfinite(speed) else 5.0, 0.0, solution.accel
    )
    assert math.isfinite(u_speed) and math.isfinite(u_heading)


def test_fresh_controller_fallback_is_zero_acceleration() -> None:
    mpc = TrackingMpc(params_for("daqp"))
    reference = reference_trajectory(np.zeros(2), GuidanceDemand(0.5, 6.0), mpc.params)
    solution = mpc.solve(np.array([np.nan, np.nan]), 5.0, 0.0, reference, 0.5, [])
    assert solution.fallback
    np.testing.assert_array_equal(solution.accel, [0.0, 0.0])


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_nan_heading_fallback_is_finite(solver: str) -> None:
    params = params_for(solver)
    mpc = TrackingMpc(params)
    reference = reference_trajectory(np.zeros(2), GuidanceDemand(0.5, 6.0), params)
    solution = mpc.solve(np.zeros(2), 5.0, math.nan, reference, 0.5, [])
    assert solution.fallback
    assert np.all(np.isfinite(solution.accel))


@pytest.mark.parametrize("bad", ["position", "reference"])
def test_osqp_recovers_after_a_failed_tick(bad: str) -> None:
    params = params_for("osqp")
    mpc = TrackingMpc(params)
    reference = reference_trajectory(np.zeros(2), GuidanceDemand(0.5, 6.0), params)
    assert not mpc.solve(np.zeros(2), 5.0, 0.0, reference, 0.5, []).fallback
    if bad == "position":
        mpc.solve(np.array([np.nan, 0.0]), 5.0, 0.0, reference, 0.5, [])
    else:
        mpc.solve(np.zeros(2), 5.0, 0.0, reference * np.nan, 0.5, [])
    later = [mpc.solve(np.zeros(2), 5.0, 0.0, reference, 0.5, []) for _ in range(3)]
    assert [s.status for s in later] == [SolveStatus.SOLVED] * 3


def run_isolated(code: str, timeout_s: float) -> subprocess.CompletedProcess[str] | None:
    """Run a snippet in a child interpreter; None if it had to be killed at the deadline
    (DAQP's branch and bound cannot be interrupted from Python)."""
    try:
        return subprocess.run(
            [sys.executable, "-c", textwrap.dedent(code)],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return None


MIQP_SNIPPET = """
    import numpy as np
    from agent.guidance.mpc import TrackingMpc
    from agent.guidance.params import ConfigError, GuidanceParams
    from agent.guidance.sga import GuidanceDemand, reference_trajectory
    params = GuidanceParams(solver="daqp-miqp")
    mpc = TrackingMpc(params)
    position = np.array({position})
    reference = reference_trajectory(np.zeros(2), GuidanceDemand(0.0, 5.0), params)
    solution = mpc.solve(position, 5.0, 0.0, reference, 0.0, [])
    print(solution.status.name, *solution.accel)
"""


@pytest.mark.slow
def test_miqp_default_solve_is_bounded_in_time() -> None:
    """The default exact MIQP (n_p = 10, 8-gons: 80 binaries) must end within its tick; it
    once searched ~400 000 nodes (~13 s) on a vehicle flying straight on its reference."""
    done = run_isolated(MIQP_SNIPPET.format(position="[0.0, 0.0]"), timeout_s=10.0)
    assert done is not None, "one MIQP solve took more than 10 s"
    assert done.returncode == 0, done.stderr
    status, *accel = done.stdout.split()
    assert status in {"SOLVED", "INACCURATE", "FAILED"}
    assert all(math.isfinite(float(a)) for a in accel)


@pytest.mark.slow
def test_miqp_nan_input_falls_back() -> None:
    """A NaN position once hung DAQP's branch and bound; now the time limit ends it."""
    done = run_isolated(MIQP_SNIPPET.format(position="[float('nan'), 0.0]"), timeout_s=10.0)
    assert done is not None, "the MIQP solve with a NaN position did not return"
    status, *accel = done.stdout.split()
    assert status == "FAILED"
    assert [float(a) for a in accel] == [0.0, 0.0]  # fresh controller: no previous plan


@pytest.mark.parametrize("solver", [backend_param("daqp"), backend_param("daqp-miqp")])
def test_daqp_failure_flies_the_fallback(solver: str, monkeypatch: pytest.MonkeyPatch) -> None:
    params = params_for(solver)
    mpc = TrackingMpc(params)
    turn = reference_trajectory(np.zeros(2), GuidanceDemand(1.0, 6.0), params)
    first = mpc.solve(np.zeros(2), 5.0, 0.0, turn, 1.0, [])
    assert not first.fallback
    # The fallback of the next tick: the first plan's second move.
    second_move = (first.predicted_velocities[1] - first.predicted_velocities[0]) / (
        params.sample_period_s
    )
    real_solve = daqp.solve

    def iteration_limit(*args: Any, **kwargs: Any) -> Any:
        z, value, _, info = real_solve(*args, **kwargs)
        return z, value, -4, info  # DAQP's EXIT_ITERLIMIT, with its (finite) iterate

    monkeypatch.setattr(daqp, "solve", iteration_limit)
    straight = reference_trajectory(np.zeros(2), GuidanceDemand(0.0, 5.0), params)
    solution = mpc.solve(np.zeros(2), 5.0, 0.0, straight, 0.0, [])
    assert solution.fallback
    np.testing.assert_allclose(solution.accel, second_move, atol=1e-6)


# ---------------------------------------------------------------- OSQP set up once


def test_osqp_reuses_one_solver_across_ticks() -> None:
    params = params_for("osqp")
    mpc = TrackingMpc(params)
    reference_mpc = TrackingMpc(params_for("daqp"))
    backend = mpc._backend
    assert isinstance(backend, OsqpBackend)
    solver = backend._solver

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("OSQP set up again after construction")

    solver.setup = refuse
    rng = np.random.default_rng(11)
    agree = 0
    for tick in range(60):
        position, speed, heading, reference, desired, threats = random_problem(
            1000 + tick, params, with_threat=bool(tick % 2)
        )
        # Vary the number of threats (0..3) so the r1/r2 rows switch on and off.
        if tick % 3 == 0 and threats:
            extra = threat_set(
                position,
                position[None] + rng.uniform(-20, 20, (2, 2)),
                rng.uniform(-5, 5, (2, 2)),
                NO_OBSTACLES,
                params,
            )
            threats = sorted(threats + extra, key=lambda t: t.clearance)
        solution = mpc.solve(position, speed, heading, reference, desired, threats)
        assert mpc._backend is backend and backend._solver is solver
        assert not solution.fallback
        expected = reference_mpc.solve(position, speed, heading, reference, desired, threats)
        # Same QP, same answer: the values written into the fixed pattern are the right ones.
        if solution.status is SolveStatus.SOLVED and not expected.slack_used:
            np.testing.assert_allclose(solution.accel, expected.accel, atol=0.05)
            agree += 1
    assert agree >= 20


# ---------------------------------------------------------------- parameters the MPC relies on


@pytest.mark.parametrize(
    ("overrides", "name"),
    [
        ({"speed_min_mps": 11.0}, "speed_min_mps"),
        ({"cruise_speed_mps": 2.0}, "cruise_speed_mps"),
        ({"control_steps": 11}, "control_steps"),
        ({"lookahead_step": 0}, "lookahead_step"),
        ({"speed_polygon_sides": 2}, "speed_polygon_sides"),
        ({"accel_normal_min_mps2": 1.0}, "accel_normal_min_mps2"),
        ({"sample_period_s": math.nan}, "sample_period_s"),
        ({"solver": "cvxpy"}, "solver"),
    ],
)
def test_bad_parameters_are_refused_by_name(overrides: dict[str, Any], name: str) -> None:
    with pytest.raises(ConfigError, match=f"'{name}'"):
        GuidanceParams(**overrides)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_zero_minimum_speed_at_rest_is_solved(solver: str) -> None:
    params = params_for(solver, speed_min_mps=0.0)
    mpc = TrackingMpc(params)
    reference = reference_trajectory(np.zeros(2), GuidanceDemand(0.5, 5.0), params)
    solution = mpc.solve(np.zeros(2), 0.0, 0.0, reference, 0.5, [])
    assert np.all(np.isfinite(solution.accel))


def test_an_uncertainty_band_gives_way_before_an_obstacle() -> None:
    """A peer whose state is 2 s old (grown 10 m) comes head-on north of the vehicle's path, an
    obstacle lies south of it: where they pass, the peer's grown circle and the obstacle's leave
    no room. The MPC gives up the band (the peer may be nearer, it may not) and keeps every hard
    constraint; priced as a body (the band counted as radius) it must give one up (here it
    brakes below the minimum speed)."""
    params = GuidanceParams()
    position, speed, heading = np.zeros(2), 5.0, 0.0
    obstacle = np.array([[10.0, -28.0, 20.0]])  # its margin 1 m south of the path at x = 10
    peer, peer_velocity = np.array([[20.0, 18.0]]), np.array([[-5.0, 0.0]])  # meets at x = 10
    threats = threat_set(position, peer, peer_velocity, obstacle, params, np.array([2.0]))
    aircraft = next(t for t in threats if t.index == 0 and t.band > 0.0)
    assert aircraft.band == pytest.approx(10.0)  # 22 m: it wants the vehicle 4 m south there
    reference = reference_trajectory(position, GuidanceDemand(0.0, 5.0), params)

    def obstacle_violation(solution: MpcSolution) -> float:
        distance = np.linalg.norm(solution.predicted_positions[1:] - obstacle[0, :2], axis=1)
        return float(np.max(params.inflated_aircraft_radius_m + obstacle[0, 2] - distance))

    banded = TrackingMpc(params).solve(position, speed, heading, reference, 0.0, threats)
    assert banded.status is not SolveStatus.FAILED
    assert banded.max_collision_slack < 1e-2 and not banded.slack_used
    assert banded.max_band_slack > 1.0
    assert obstacle_violation(banded) < 0.05
    hard = [replace(t, band=0.0) for t in threats]  # the grown radius priced as a body
    priced = TrackingMpc(params).solve(position, speed, heading, reference, 0.0, hard)
    assert priced.slack_used and priced.max_band_slack == 0.0
