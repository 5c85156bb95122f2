"""Trajectory tracking MPC with collision avoidance (section 5): eqs. 13, 15 and 16-29 as one QP,
set up once per agent and then updated and warm-started every tick.

Decision vector z = [a_x(0..n_c-1), a_y(0..n_c-1), s_speed(1..n_p), s_r1(1..K), s_r2(1..K),
s_band(1..K)]:
the accelerations of the n_c control moves (the last one held to the end of the horizon) and
non-negative slacks, priced linearly (exact penalty) and quadratically, so the QP always has a
solution:
- s_speed: one per predicted step, shared by the max-speed polygon and the min-speed facet;
- s_r1:    one per threat, on its collision lines r1 (steps 2..n_p: the position at step 1 does
           not depend on the input, so a row there could only be violated, and would relax the
           others for free);
- s_r2:    one per threat, on its look-ahead lines r2 (cheaper: they only turn the vehicle early);
- s_band:  one per threat, on its collision lines r1 too, bounded by the threat's uncertainty band
           (the growth of an aircraft whose state is old, `Threat.band`) and priced at
           BAND_SLACK_SHARE of a collision slack: the MPC keeps the extra room from a peer it
           has not heard from lately while it is cheap, and gives it up before it would give up
           any clearance of a body (an obstacle's, or the peer's own circle). 0 for a fresh
           state: the paper's constraint.

Speed limits (eq. 16): the max-speed circle is replaced by its inscribed n_v-gon (eq. 17, convex).
The min-speed annulus is non-convex; the convex stand-in keeps each predicted velocity beyond the
tangent facet of the min-speed circle normal to the velocity the previous plan had at that step
(|v| >= n . v >= V_min), the direction being the current heading when there is no plan.
Acceleration limits (eqs. 19-21) bound the components along and across the current heading,
with eq. 20 capping the lateral one when a turn radius is configured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from agent.guidance.geometry import wrap_angle
from agent.guidance.params import GuidanceParams
from agent.guidance.qp import DaqpBackend, OsqpBackend, QpData, QpResult, SolveStatus
from agent.guidance.threats import Threat, collision_halfplanes, lookahead_halfplanes

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

BAND_SLACK_SHARE = 0.1
"""Price of a metre of an uncertainty band given up, as a share of collision_slack_weight: still
far above what tracking the reference gains from it, ten times below an obstacle's metre (at the
full price, a grown peer's band crowded vehicles into obstacles' margins: s2_n10 at 30 % loss
and 1 s latency came within 0.2 m of an obstacle, 2.0 m on clean links)."""

SLACK_ACTIVE_TOL = 1e-2
"""A slack above this (m or m/s) counts as a violated softened constraint."""


@dataclass(frozen=True)
class MpcSolution:
    accel: FloatArray
    """(2,) optimal first move u*(k|k) = [a_x, a_y] in the mission frame."""
    predicted_positions: FloatArray
    """(n_p, 2) predicted positions at steps 1..n_p."""
    predicted_velocities: FloatArray
    """(n_p, 2) predicted velocities at steps 1..n_p."""
    status: SolveStatus
    iterations: int
    solver_ms: float
    """Time the solver reports for update + solve (its own clock), milliseconds."""
    max_collision_slack: float
    max_lookahead_slack: float
    max_band_slack: float
    """Metres of uncertainty band given up (not counted as slack used: a preference)."""
    max_speed_slack: float
    active_threats: int

    @property
    def slack_used(self) -> bool:
        return max(self.max_collision_slack, self.max_speed_slack) > SLACK_ACTIVE_TOL

    @property
    def fallback(self) -> bool:
        return self.status is SolveStatus.FAILED


@dataclass(frozen=True)
class PredictionModel:
    """Condensed prediction over the horizon, per axis, p = 1..n_p, U the n_c moves of that axis:

        v_p = Fv[p-1] . (v0, w0) + Sv[p-1] U,    P_p = P0 + Fp[p-1] . (v0, w0) + Sp[p-1] U

    with v0 the measured velocity and w0 the velocity setpoint in force. Without a lag this is
    eq. 13 (the move is the acceleration flown, w0 = v0, explicit Euler as in the paper). With a
    lag tau the move is the acceleration of the setpoint w, which the vehicle's velocity loop
    follows as v' = (w - v) / tau; that system is discretised exactly (zero-order hold)."""

    velocity_gain: FloatArray  # Sv, (n_p, n_c)
    position_gain: FloatArray  # Sp, (n_p, n_c)
    free_velocity_gain: FloatArray  # Fv, (n_p, 2): on (v0, w0)
    free_position_gain: FloatArray  # Fp, (n_p, 2)
    dt: float

    @classmethod
    def build(cls, n_p: int, n_c: int, dt: float, lag_s: float = 0.0) -> PredictionModel:
        move_at_step = np.zeros((n_p, n_c))
        move_at_step[np.arange(n_p), np.minimum(np.arange(n_p), n_c - 1)] = 1.0
        if lag_s <= 0.0:
            velocity_gain = dt * np.cumsum(move_at_step, axis=0)
            shifted = np.vstack((np.zeros((1, n_c)), velocity_gain[:-1]))
            position_gain = dt * np.cumsum(shifted, axis=0)
            steps = np.arange(1, n_p + 1, dtype=np.float64)
            free_v = np.column_stack((np.ones(n_p), np.zeros(n_p)))
            free_p = np.column_stack((steps * dt, np.zeros(n_p)))
            return cls(velocity_gain, position_gain, free_v, free_p, dt)
        # Per-axis state (P, v, w), input a = w': exact discretisation over one step.
        continuous = np.zeros((4, 4))
        continuous[0, 1] = 1.0
        continuous[1, 1], continuous[1, 2] = -1.0 / lag_s, 1.0 / lag_s
        continuous[2, 3] = 1.0
        discrete = expm(continuous * dt)
        a_d, b_d = discrete[:3, :3], discrete[:3, 3]
        # Responses to each move and to unit v0, w0 (the system is linear: superpose).
        columns = np.zeros((3, n_c + 2))
        columns[1, n_c], columns[2, n_c + 1] = 1.0, 1.0
        velocity_rows, position_rows = [], []
        for step in range(n_p):
            columns = a_d @ columns
            columns[:, :n_c] += np.outer(b_d, move_at_step[step])
            position_rows.append(columns[0].copy())
            velocity_rows.append(columns[1].copy())
        pos, vel = np.array(position_rows), np.array(velocity_rows)
        return cls(vel[:, :n_c], pos[:, :n_c], vel[:, n_c:], pos[:, n_c:], dt)

    def free_response(
        self, position: FloatArray, velocity: FloatArray, setpoint: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Positions and velocities (n_p, 2) at steps 1..n_p with zero input; `setpoint` is
        the velocity setpoint in force (None: the measured velocity)."""
        w0 = velocity if setpoint is None else setpoint
        start = np.vstack((velocity, w0))  # (2, 2): rows v0, w0
        positions = position[None, :] + self.free_position_gain @ start
        return positions, self.free_velocity_gain @ start


def polygon_normals(sides: int) -> FloatArray:
    """Outward unit normals of a regular polygon with one facet normal along +x: (sides, 2)."""
    angles = 2.0 * np.pi * np.arange(sides) / sides
    return np.column_stack((np.cos(angles), np.sin(angles)))


class TrackingMpc:
    """One agent's MPC: build once, then `solve` every tick on new data (fixed sparsity)."""

    def __init__(self, params: GuidanceParams) -> None:
        self.params = params
        n_p, n_c, k = params.horizon_steps, params.control_steps, params.max_threats
        self.model = PredictionModel.build(n_p, n_c, params.sample_period_s, params.velocity_lag_s)
        self._n_c, self._n_p, self._k = n_c, n_p, k
        self._exact_min_speed = params.solver == "daqp-miqp"
        self._speed_facets = polygon_normals(params.speed_polygon_sides)
        n_f = self._speed_facets.shape[0]
        self._speed_apothem = params.speed_max_mps * math.cos(math.pi / n_f)
        # Column offsets.
        self._col_ax, self._col_ay = 0, n_c
        self._col_speed = 2 * n_c
        self._col_r1 = self._col_speed + n_p
        self._col_r2 = self._col_r1 + k
        self._col_band = self._col_r2 + k
        self._col_delta = self._col_band + k
        self._n_var = self._col_delta + (n_p * n_f if self._exact_min_speed else 0)
        # Row offsets.
        self._row_accel = 0
        self._row_vmax = 2 * n_c
        self._row_vmin = self._row_vmax + n_p * n_f
        self._row_r1 = self._row_vmin + (n_p * (n_f + 1) if self._exact_min_speed else n_p)
        self._row_r2 = self._row_r1 + k * (n_p - 1)
        self._n_row = self._row_r2 + k * (n_p - 1)
        # Big-M of eq. 18: no facet product of a feasible velocity exceeds it.
        self._big_m = params.speed_max_mps + params.speed_min_mps + 1.0

        self._base = self._constant_constraints()
        hessian = self._build_hessian()
        binary = np.zeros(self._n_var, dtype=bool)
        binary[self._col_delta :] = True
        self._backend: OsqpBackend | DaqpBackend
        if params.solver == "osqp":
            generic = self._assemble(
                heading=0.3,
                facet_normals=np.full((n_p, 2), 0.7),
                r1_normals=np.full((k, n_p - 1, 2), 0.7),
                r2_normals=np.full((k, n_p - 1, 2), 0.7),
            )
            self._backend = OsqpBackend(hessian, generic, params)
        else:
            self._backend = DaqpBackend(hessian, binary, params)
        self._var_lower = np.zeros(self._n_var)
        self._var_lower[: 2 * n_c] = -np.inf
        self._var_upper = np.full(self._n_var, np.inf)
        self._var_upper[self._col_delta :] = 1.0
        self._var_upper[self._col_band : self._col_delta] = 0.0  # no band unless a threat has one
        self._previous_z: FloatArray | None = None

    # ----- fixed parts -----

    def _build_hessian(self) -> FloatArray:
        p = self.params
        sv, sp = self.model.velocity_gain, self.model.position_gain
        qx, qy, qvx, qvy = p.q_weights
        rx, ry = p.r_weights
        h = np.zeros((self._n_var, self._n_var))
        ax = slice(self._col_ax, self._col_ax + self._n_c)
        ay = slice(self._col_ay, self._col_ay + self._n_c)
        h[ax, ax] = 2.0 * (qx * sp.T @ sp + qvx * sv.T @ sv + rx * np.eye(self._n_c))
        h[ay, ay] = 2.0 * (qy * sp.T @ sp + qvy * sv.T @ sv + ry * np.eye(self._n_c))
        slack = slice(self._col_speed, self._col_delta)
        h[slack, slack] = 2.0 * p.slack_quadratic_weight * np.eye(self._col_delta - self._col_speed)
        if self._exact_min_speed:
            # Binaries carry no cost; a tiny weight keeps the Hessian positive definite.
            delta = slice(self._col_delta, self._n_var)
            h[delta, delta] = 1e-2 * np.eye(self._n_var - self._col_delta)
        return h

    def _constant_constraints(self) -> FloatArray:
        """Rows whose coefficients never change: speed polygons and slack columns."""
        n_c, n_p, n_f = self._n_c, self._n_p, self._speed_facets.shape[0]
        sv = self.model.velocity_gain
        a = np.zeros((self._n_row, self._n_var))
        per_step = np.kron(sv, np.ones((n_f, 1)))  # row (p, f) -> Sv[p]
        facet_x = np.tile(self._speed_facets[:, :1], (n_p, 1))
        facet_y = np.tile(self._speed_facets[:, 1:], (n_p, 1))
        vmax = slice(self._row_vmax, self._row_vmin)
        a[vmax, self._col_ax : self._col_ax + n_c] = per_step * facet_x
        a[vmax, self._col_ay : self._col_ay + n_c] = per_step * facet_y
        steps = np.repeat(np.arange(n_p), n_f)
        a[self._row_vmax + np.arange(n_p * n_f), self._col_speed + steps] = -1.0
        if self._exact_min_speed:
            # Eq. 18: facet f of the polygon around the V_min circle holds where delta = 1:
            #   mu_f . v_p + s_p - M delta_pf >= V_min - M,   sum_f delta_pf = 1.
            rows = slice(self._row_vmin, self._row_vmin + n_p * n_f)
            a[rows, self._col_ax : self._col_ax + n_c] = per_step * facet_x
            a[rows, self._col_ay : self._col_ay + n_c] = per_step * facet_y
            a[self._row_vmin + np.arange(n_p * n_f), self._col_speed + steps] = 1.0
            a[
                self._row_vmin + np.arange(n_p * n_f), self._col_delta + np.arange(n_p * n_f)
            ] = -self._big_m
            sums = self._row_vmin + n_p * n_f + steps
            a[sums, self._col_delta + np.arange(n_p * n_f)] = 1.0
        else:
            a[self._row_vmin + np.arange(n_p), self._col_speed + np.arange(n_p)] = 1.0
        for kind_row, kind_col in (
            (self._row_r1, self._col_r1), (self._row_r2, self._col_r2),
            (self._row_r1, self._col_band),
        ):  # fmt: skip
            for k in range(self._k):
                rows_k = np.arange(kind_row + k * (n_p - 1), kind_row + (k + 1) * (n_p - 1))
                a[rows_k, kind_col + k] = -1.0
        return a

    def _assemble(
        self,
        heading: float,
        facet_normals: FloatArray,
        r1_normals: FloatArray,
        r2_normals: FloatArray,
    ) -> FloatArray:
        """Dense constraint matrix for this tick's geometry (its sparsity never changes)."""
        n_c, n_p = self._n_c, self._n_p
        sv, sp = self.model.velocity_gain, self.model.position_gain
        a = self._base.copy()
        cols_x = np.arange(self._col_ax, self._col_ax + n_c)
        cols_y = np.arange(self._col_ay, self._col_ay + n_c)
        c, s = math.cos(heading), math.sin(heading)
        moves = 2 * np.arange(n_c)
        a[self._row_accel + moves, cols_x] = c
        a[self._row_accel + moves, cols_y] = s
        a[self._row_accel + moves + 1, cols_x] = -s
        a[self._row_accel + moves + 1, cols_y] = c
        if not self._exact_min_speed:
            rows = slice(self._row_vmin, self._row_vmin + n_p)
            a[rows, self._col_ax : self._col_ax + n_c] = sv * facet_normals[:, :1]
            a[rows, self._col_ay : self._col_ay + n_c] = sv * facet_normals[:, 1:]
        sp_tail = sp[1:]
        for kind_row, normals in ((self._row_r1, r1_normals), (self._row_r2, r2_normals)):
            rows = slice(kind_row, kind_row + self._k * (n_p - 1))
            nx = normals[:, :, :1].reshape(-1, 1)
            ny = normals[:, :, 1:].reshape(-1, 1)
            tiled = np.tile(sp_tail, (self._k, 1))
            a[rows, self._col_ax : self._col_ax + n_c] = tiled * nx
            a[rows, self._col_ay : self._col_ay + n_c] = tiled * ny
        return a

    # ----- per tick -----

    def reset(self) -> None:
        """Forget the previous plan (after a pause or a jump in the state)."""
        self._previous_z = None

    def _facet_directions(self, speed: float, heading: float, goal_heading: float) -> FloatArray:
        """Min-speed facet normal at steps 1..n_p: from the current heading towards the goal
        heading at the turn rate the lateral acceleration allows, one step at a time."""
        p = self.params
        # Turn rate at the speed flown, never faster than at 0.5 m/s (V_min may be 0).
        rate = p.accel_normal_max_mps2 / max(speed, p.speed_min_mps, 0.5)
        steps = np.arange(1, self._n_p + 1, dtype=np.float64)
        turn = float(wrap_angle(goal_heading - heading))
        reach = steps * rate * p.sample_period_s
        angles = heading + np.clip(turn, -reach, reach)
        return np.column_stack((np.cos(angles), np.sin(angles)))

    def solve(
        self,
        position: FloatArray,
        speed: float,
        heading: float,
        reference: FloatArray,
        desired_heading: float,
        threats: list[Threat],
        setpoint_velocity: FloatArray | None = None,
    ) -> MpcSolution:
        """One MPC step.

        position: (2,), speed and heading: the measured state; reference: (n_p + 1, 4) from
        eq. 14; threats: nearest first (only the first max_threats are used);
        setpoint_velocity: (2,) the velocity setpoint the vehicle is following, for a model
        with a velocity lag (None: the measured velocity).
        """
        p = self.params
        n_c, n_p, k_max = self._n_c, self._n_p, self._k
        if setpoint_velocity is not None and not np.all(np.isfinite(setpoint_velocity)):
            setpoint_velocity = None
        if not _finite_inputs(position, speed, heading, reference, desired_heading, threats):
            # Never hand a solver NaN: it would poison its warm start for later ticks.
            return self._fallback_solution(heading)
        n_f = self._speed_facets.shape[0]
        velocity = speed * np.array([math.cos(heading), math.sin(heading)])
        free_pos, free_vel = self.model.free_response(position, velocity, setpoint_velocity)
        sv, sp = self.model.velocity_gain, self.model.position_gain

        # Cost (eq. 15): linear term of the condensed tracking error, then slack prices.
        qx, qy, qvx, qvy = p.q_weights
        q = np.zeros(self._n_var)
        err_pos = free_pos - reference[1:, :2]
        err_vel = free_vel - reference[1:, 2:]
        q[self._col_ax : self._col_ax + n_c] = 2.0 * (
            qx * sp.T @ err_pos[:, 0] + qvx * sv.T @ err_vel[:, 0]
        )
        q[self._col_ay : self._col_ay + n_c] = 2.0 * (
            qy * sp.T @ err_pos[:, 1] + qvy * sv.T @ err_vel[:, 1]
        )
        q[self._col_speed : self._col_r1] = p.speed_slack_weight
        q[self._col_r1 : self._col_r2] = p.collision_slack_weight
        q[self._col_r2 : self._col_band] = p.lookahead_slack_weight
        q[self._col_band : self._col_delta] = BAND_SLACK_SHARE * p.collision_slack_weight

        lower = np.full(self._n_row, -np.inf)
        upper = np.full(self._n_row, np.inf)
        # Acceleration along / across the heading (eqs. 19-21).
        normal_max, normal_min = p.accel_normal_max_mps2, p.accel_normal_min_mps2
        if p.turn_radius_min_m > 0.0:
            cap = speed * speed / p.turn_radius_min_m  # eq. 20
            normal_max, normal_min = min(normal_max, cap), max(normal_min, -cap)
        lower[self._row_accel : self._row_vmax : 2] = p.accel_tangential_min_mps2
        upper[self._row_accel : self._row_vmax : 2] = p.accel_tangential_max_mps2
        lower[self._row_accel + 1 : self._row_vmax : 2] = normal_min
        upper[self._row_accel + 1 : self._row_vmax : 2] = normal_max
        # Speed polygons.
        upper[self._row_vmax : self._row_vmin] = (
            self._speed_apothem - free_vel @ self._speed_facets.T
        ).ravel()
        facets = self._facet_directions(speed, heading, desired_heading)
        if self._exact_min_speed:
            rows = slice(self._row_vmin, self._row_vmin + n_p * n_f)
            lower[rows] = (p.speed_min_mps - self._big_m - free_vel @ self._speed_facets.T).ravel()
            lower[self._row_vmin + n_p * n_f : self._row_r1] = 1.0
            upper[self._row_vmin + n_p * n_f : self._row_r1] = 1.0
        else:
            lower[self._row_vmin : self._row_r1] = p.speed_min_mps - np.einsum(
                "pi,pi->p", facets, free_vel
            )
        # Threat lines.
        r1_normals = np.zeros((k_max, n_p - 1, 2))
        r2_normals = np.zeros((k_max, n_p - 1, 2))
        lookahead_point = reference[p.lookahead_step, :2]
        used = threats[:k_max]
        var_upper = self._var_upper
        if any(t.band > 0.0 for t in used):
            var_upper = var_upper.copy()
            var_upper[self._col_band : self._col_band + len(used)] = [t.band for t in used]
        for k, threat in enumerate(used):
            normal, bound = collision_halfplanes(position, threat)
            rows = slice(self._row_r1 + k * (n_p - 1), self._row_r1 + (k + 1) * (n_p - 1))
            r1_normals[k] = normal[2:]
            upper[rows] = bound[2:] - np.einsum("pi,pi->p", normal[2:], free_pos[1:])
            normal2, bound2, active = lookahead_halfplanes(
                lookahead_point, heading, desired_heading, threat, p
            )
            rows = slice(self._row_r2 + k * (n_p - 1), self._row_r2 + (k + 1) * (n_p - 1))
            live = active[2:]
            r2_normals[k] = np.where(live[:, None], normal2[2:], 0.0)
            upper[rows] = np.where(
                live, bound2[2:] - np.einsum("pi,pi->p", normal2[2:], free_pos[1:]), np.inf
            )

        constraints = self._assemble(heading, facets, r1_normals, r2_normals)
        result = self._backend.solve(
            QpData(q, constraints, lower, upper, self._var_lower, var_upper)
        )
        if result.status is SolveStatus.FAILED or result.z is None:
            self._backend.forget()
            return self._fallback_solution(heading, result)
        z = result.z
        ux, uy = z[self._col_ax : self._col_ax + n_c], z[self._col_ay : self._col_ay + n_c]
        pred_pos = free_pos + np.column_stack((sp @ ux, sp @ uy))
        pred_vel = free_vel + np.column_stack((sv @ ux, sv @ uy))
        accel = clip_to_accel_limits(np.array([ux[0], uy[0]]), heading, p, normal_min, normal_max)
        self._previous_z = z
        return MpcSolution(
            accel=accel,
            predicted_positions=pred_pos,
            predicted_velocities=pred_vel,
            status=result.status,
            iterations=result.iterations,
            solver_ms=result.solver_ms,
            max_collision_slack=float(
                np.max(z[self._col_r1 : self._col_r1 + len(used)], initial=0.0)
            ),
            max_lookahead_slack=float(
                np.max(z[self._col_r2 : self._col_r2 + len(used)], initial=0.0)
            ),
            max_band_slack=float(
                np.max(z[self._col_band : self._col_band + len(used)], initial=0.0)
            ),
            max_speed_slack=float(np.max(z[self._col_speed : self._col_r1], initial=0.0)),
            active_threats=len(used),
        )

    def _fallback_solution(self, heading: float, result: QpResult | None = None) -> MpcSolution:
        """The defined fallback: fly on the previous plan shifted by one move (or hold speed and
        heading without one); flagged FAILED so callers count it."""
        z = self._fallback_z()
        self._previous_z = z
        accel = np.array([z[self._col_ax], z[self._col_ay]])
        if math.isfinite(heading):
            p = self.params
            accel = clip_to_accel_limits(
                accel, heading, p, p.accel_normal_min_mps2, p.accel_normal_max_mps2
            )
        else:
            accel = np.zeros(2)
        unknown = np.full((self._n_p, 2), np.nan)
        return MpcSolution(
            accel=accel,
            predicted_positions=unknown,
            predicted_velocities=unknown.copy(),
            status=SolveStatus.FAILED,
            iterations=result.iterations if result else 0,
            solver_ms=result.solver_ms if result else 0.0,
            max_collision_slack=0.0,
            max_lookahead_slack=0.0,
            max_band_slack=0.0,
            max_speed_slack=0.0,
            active_threats=0,
        )

    def _fallback_z(self) -> FloatArray:
        """The rest of the previous plan shifted by one move, or no acceleration at all."""
        z = np.zeros(self._n_var)
        if self._previous_z is not None:
            n_c = self._n_c
            for col in (self._col_ax, self._col_ay):
                prev = self._previous_z[col : col + n_c]
                z[col : col + n_c] = np.concatenate((prev[1:], prev[-1:]))
        return z


def _finite_inputs(
    position: FloatArray,
    speed: float,
    heading: float,
    reference: FloatArray,
    desired_heading: float,
    threats: list[Threat],
) -> bool:
    scalars = (speed, heading, desired_heading, *(t.radius for t in threats))
    arrays = (position, reference, *(t.centres for t in threats))
    return all(math.isfinite(v) for v in scalars) and all(
        bool(np.isfinite(a).all()) for a in arrays
    )


def clip_to_accel_limits(
    accel: FloatArray, heading: float, params: GuidanceParams, normal_min: float, normal_max: float
) -> FloatArray:
    """Hard guard on the first move: clip its along/across-heading parts to eq. 19's box."""
    c, s = math.cos(heading), math.sin(heading)
    along = float(
        np.clip(
            c * accel[0] + s * accel[1],
            params.accel_tangential_min_mps2,
            params.accel_tangential_max_mps2,
        )
    )
    across = float(np.clip(-s * accel[0] + c * accel[1], normal_min, normal_max))
    return np.array([c * along - s * across, s * along + c * across])


def output_postprocessing(
    speed: float, heading: float, accel: FloatArray, speed_floor: float = 0.5
) -> tuple[float, float]:
    """Eq. 22 (corrected): u_V = v . a / |v|, u_psi = (v_x a_y - v_y a_x) / |v|^2.

    Written with the heading vector h (v = V h) so it stays defined at zero speed:
    u_V = h . a and u_psi = (h x a) / V, with V floored at speed_floor for the turn.
    """
    c, s = math.cos(heading), math.sin(heading)
    u_speed = c * float(accel[0]) + s * float(accel[1])
    u_heading = (c * float(accel[1]) - s * float(accel[0])) / max(speed, speed_floor)
    return u_speed, u_heading
