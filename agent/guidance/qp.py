"""The QP back-ends of the tracking MPC: one QP shape (`QpData`: a fixed Hessian, constraint
rows whose values change each tick on a fixed pattern), solved by OSQP (sparse ADMM, the
paper's solver, warm-started) or DAQP (dense active set, also the exact min-speed MIQP)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import daqp
import numpy as np
import osqp
import scipy.sparse as sparse
from numpy.typing import NDArray

from agent.guidance.params import GuidanceParams

FloatArray = NDArray[np.float64]


class SolveStatus(Enum):
    SOLVED = "solved"
    INACCURATE = "inaccurate"
    """Stopped at the iteration cap or below full accuracy; the iterate is used."""
    FAILED = "failed"
    """No usable solution: the fallback command was flown."""


@dataclass(frozen=True)
class QpData:
    """One tick's QP: min 1/2 z'Hz + q'z  s.t.  lower <= A z <= upper, var_lower <= z <= var_upper
    (H is fixed at set-up)."""

    q: FloatArray
    constraints: FloatArray
    lower: FloatArray
    upper: FloatArray
    var_lower: FloatArray
    var_upper: FloatArray


@dataclass(frozen=True)
class QpResult:
    z: FloatArray | None
    status: SolveStatus
    iterations: int
    solver_ms: float


class OsqpBackend:
    """Sparse ADMM (the paper's solver): fixed sparsity pattern, warm-started every tick."""

    def __init__(
        self,
        hessian: FloatArray,
        generic_constraints: FloatArray,
        params: GuidanceParams,
    ) -> None:
        n_row, n_var = generic_constraints.shape
        stacked = np.vstack((generic_constraints, np.eye(n_var)))
        self._cols, self._rows = np.nonzero(stacked.T)  # CSC order: by column, then row
        indptr = np.searchsorted(self._cols, np.arange(n_var + 1))
        a_matrix = sparse.csc_matrix(
            (stacked[self._rows, self._cols], self._rows, indptr), shape=stacked.shape
        )
        self._solver = osqp.OSQP()
        self._solver.setup(
            sparse.triu(sparse.csc_matrix(hessian), format="csc"),
            np.zeros(n_var),
            a_matrix,
            np.full(n_row + n_var, -np.inf),
            np.full(n_row + n_var, np.inf),
            verbose=False,
            eps_abs=params.solver_eps,
            eps_rel=params.solver_eps,
            max_iter=params.solver_max_iter,
            polishing=True,  # exact on the active set found: fewer iterations for the same answer
            warm_starting=True,
            adaptive_rho=True,
        )
        self._n_var = n_var
        self._n_rows = n_row + n_var
        self._stacked = stacked.copy()

    def solve(self, qp: QpData) -> QpResult:
        # The bound rows (identity) never change: only the constraint block is refreshed.
        self._stacked[: qp.constraints.shape[0]] = qp.constraints
        stacked = self._stacked
        self._solver.update(
            q=qp.q,
            l=np.concatenate((qp.lower, qp.var_lower)),
            u=np.concatenate((qp.upper, qp.var_upper)),
            Ax=stacked[self._rows, self._cols],
        )
        result = self._solver.solve(raise_error=False)
        z = None if result.x is None else np.asarray(result.x, dtype=np.float64)
        usable = z is not None and z.shape == (self._n_var,) and bool(np.all(np.isfinite(z)))
        outcome = osqp.SolverStatus(int(result.info.status_val))
        if outcome is osqp.SolverStatus.OSQP_SOLVED and usable:
            status = SolveStatus.SOLVED
        elif usable and outcome in (
            osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
            osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
        ):
            status = SolveStatus.INACCURATE
        else:
            status = SolveStatus.FAILED
        solver_ms = 1e3 * float(result.info.solve_time + result.info.update_time)
        return QpResult(z if usable else None, status, int(result.info.iter), solver_ms)

    def forget(self) -> None:
        """Drop the warm start after a failed solve, so one bad tick cannot spoil the next."""
        self._solver.warm_start(x=np.zeros(self._n_var), y=np.zeros(self._n_rows))


DAQP_INFINITY = 1e30


class DaqpBackend:
    """Dense dual active-set solver; with binaries it runs branch and bound (the exact MIQP)."""

    def __init__(
        self, hessian: FloatArray, binary: NDArray[np.bool_], params: GuidanceParams
    ) -> None:
        self._hessian = np.ascontiguousarray(hessian)
        self._binary = binary
        # DAQP counts iterations over the whole branch and bound: give the MIQP room.
        scale = 100 if bool(binary.any()) else 1
        self._iter_limit = params.solver_max_iter * scale
        # Branch and bound stops within 1 % of the optimum: ties between facets that all
        # hold would otherwise be explored one by one.
        self._rel_subopt = 1e-2 if bool(binary.any()) else 0.0
        # A tick must end within its period: past it the fallback command flies (0: no limit).
        self._time_limit = params.sample_period_s if bool(binary.any()) else 0.0

    def solve(self, qp: QpData) -> QpResult:
        n_var = qp.q.shape[0]
        sense = np.zeros(n_var + qp.constraints.shape[0], dtype=np.int32)
        sense[:n_var][self._binary] = 16  # DAQP: one of the two bounds holds with equality
        sense[n_var:][qp.lower == qp.upper] = 5  # equality rows
        bupper = np.clip(np.concatenate((qp.var_upper, qp.upper)), -DAQP_INFINITY, DAQP_INFINITY)
        blower = np.clip(np.concatenate((qp.var_lower, qp.lower)), -DAQP_INFINITY, DAQP_INFINITY)
        z, _, exitflag, info = daqp.solve(
            self._hessian,
            qp.q,
            np.ascontiguousarray(qp.constraints),
            bupper,
            blower,
            sense,
            iter_limit=self._iter_limit,
            rel_subopt=self._rel_subopt,
            time_limit=self._time_limit,
        )
        self.last_exitflag = int(exitflag)
        z = np.asarray(z, dtype=np.float64)
        usable = z.shape == (n_var,) and bool(np.all(np.isfinite(z)))
        if exitflag == 1 and usable:
            status = SolveStatus.SOLVED
        elif exitflag == 2 and usable:  # soft optimum: some soft constraint relaxed
            status = SolveStatus.INACCURATE
        else:
            status = SolveStatus.FAILED
        solver_ms = 1e3 * float(info["solve_time"] + info["setup_time"])
        return QpResult(z if usable else None, status, int(info["iterations"]), solver_ms)

    def forget(self) -> None:
        """DAQP solves each tick from scratch: nothing to drop."""
