"""The in-process twin of a fault schedule (`agent.faults`): what each fault does to the
simulated agents, links and vehicles at a tick, for `gcs.sim.simulate`.

What it models, fault by fault (the README's fault table says the same of a live run):
- kill_agent: the agent neither decides nor is heard; restarted after `duration_s` (if given)
  with a fresh guidance and peer table, as a new process takes the mission again;
- freeze_agent: the same for `duration_s`, then it goes on with everything it had;
- cut_mavlink: the agent gets no position and sends no setpoint; it still says its last state,
  old, with status failsafe_telemetry; it resumes when the link is back (the vehicle is still
  in guided mode);
- cut_bus, impair_bus, partition_bus: the named links lose (all, or a share of) the states or
  carry them later; the agents fly on what they hear;
- lose_gcs: obstacle reports from the ground station stop until it is back (the agents need
  nothing else from it in flight);
- reboot_vehicle: the vehicle is down (held where it was, its clock from zero); its agent,
  seeing it out of guided mode, commands it no more and says so (status overridden);
- gps_glitch: the vehicle's reported position is offset; its agent and its peers gate it.

A vehicle nobody commands flies its last velocity setpoint until the autopilot's guided timeout
(GUIDED_TIMEOUT_S, ArduPilot's GUID_TIMEOUT), then holds; the paper's ideal vehicle, which has no
setpoint, flies straight on at its speed meanwhile (`FleetPlant.coast`), then brakes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from agent.bus.wire import StateMessage
from agent.decision import Decision, Kinematics
from agent.faults import Fault
from agent.plausibility import PositionGate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

GUIDED_TIMEOUT_S = 3.0
"""ArduCopter's GUID_TIMEOUT default: a velocity setpoint is flown this long, then the vehicle
stops and holds."""


@dataclass(frozen=True)
class TickFaults:
    """What the faults do at one instant; rows are vehicles 0..n-1."""

    agent_down: BoolArray
    """Agent killed or frozen: it neither decides, nor hears, nor is heard."""
    link_cut: BoolArray
    """Agent cut from its autopilot: no position in, no setpoint out."""
    rebooted: BoolArray
    """Vehicle rebooted (from the fault on): down, its agent not commanding it."""
    offset: FloatArray
    """(n, 2) GPS glitch offset of each vehicle's reported position, metres."""
    gcs_lost: bool
    loss: FloatArray | None
    """(n, n) extra loss share of each path (receiver, sender); None: none."""
    latency_s: FloatArray | None
    """(n, n) extra one-way delay of each path; None: none."""

    @property
    def commanding(self) -> BoolArray:
        """Whose agent decides and sends setpoints this tick."""
        return ~(self.agent_down | self.link_cut | self.rebooted)


@dataclass
class FaultTwin:
    """A schedule's effects over a run of n vehicles."""

    faults: Sequence[Fault]
    n: int
    _started: set[int] = field(default_factory=set)
    _ended: set[int] = field(default_factory=set)

    def at(self, time_s: float) -> TickFaults:
        n = self.n
        down, cut, rebooted = (np.zeros(n, dtype=np.bool_) for _ in range(3))
        offset = np.zeros((n, 2))
        loss: FloatArray | None = None
        latency: FloatArray | None = None
        gcs_lost = False
        for fault in self.faults:
            rows = np.asarray(fault.ids, dtype=np.int64) - 1
            if fault.kind == "reboot_vehicle":
                if time_s >= fault.at_s:
                    rebooted[rows] = True
                continue
            if not fault.active(time_s):
                continue
            kind = fault.kind
            if kind in ("kill_agent", "freeze_agent"):
                down[rows] = True
            elif kind == "cut_mavlink":
                cut[rows] = True
            elif kind == "gps_glitch":
                assert fault.offset_m is not None
                bearing = math.radians(fault.bearing_deg)
                offset[rows] += fault.offset_m * np.array((math.cos(bearing), math.sin(bearing)))
            elif kind == "lose_gcs":
                gcs_lost = True
            else:
                paths = _paths(fault, n)
                share = 1.0 if kind != "impair_bus" else fault.loss_probability or 0.0
                if share > 0.0:
                    loss = np.zeros((n, n)) if loss is None else loss
                    loss = np.where(paths, 1.0 - (1.0 - loss) * (1.0 - share), loss)
                if kind == "impair_bus" and fault.latency_s:
                    latency = np.zeros((n, n)) if latency is None else latency
                    latency = latency + np.where(paths, fault.latency_s, 0.0)
        return TickFaults(down, cut, rebooted, offset, gcs_lost, loss, latency)

    def changes(self, time_s: float) -> list[tuple[Fault, bool]]:
        """Faults that began (True) or ended (False) by `time_s` and were not said before, in
        schedule order: each is said once."""
        said: list[tuple[Fault, bool]] = []
        for k, fault in enumerate(self.faults):
            if k not in self._started and time_s >= fault.at_s:
                self._started.add(k)
                said.append((fault, True))
            ends = fault.ends_at_s if fault.kind != "reboot_vehicle" else math.inf
            if k in self._started and k not in self._ended and time_s >= ends:
                self._ended.add(k)
                said.append((fault, False))
        return said


def _paths(fault: Fault, n: int) -> BoolArray:
    """(n, n) the paths (receiver, sender) a bus fault strikes: every path to or from a named
    vehicle; for a partition, every path between two of its groups."""
    paths = np.zeros((n, n), dtype=np.bool_)
    if fault.kind == "partition_bus":
        group = np.full(n, -1)
        for g, members in enumerate(fault.groups):
            group[np.asarray(members, dtype=np.int64) - 1] = g
        listed = group >= 0
        paths = listed[:, None] & listed[None, :] & (group[:, None] != group[None, :])
    else:
        rows = np.asarray(fault.ids, dtype=np.int64) - 1
        paths[rows, :] = True
        paths[:, rows] = True
    np.fill_diagonal(paths, False)
    return paths


@dataclass
class FaultRecord:
    """What one fault did, for the run's summary (`faults` of summary.json)."""

    fault: Fault
    struck: tuple[int, ...]
    """Vehicles named by it."""
    closest_m: float = math.inf
    """Closest any other vehicle came to a struck one (centre to centre), from its start on."""
    window_min_separation_m: float = math.inf
    """Least separation of any pair while it lasted."""
    speed_at_end_mps: dict[int, float] = field(default_factory=dict)
    """Each struck vehicle's speed when it ended (or at the run's end)."""
    moved_m: dict[int, float] = field(default_factory=dict)
    """How far each struck vehicle went while it lasted."""
    _start_xy: dict[int, FloatArray] = field(default_factory=dict)
    _ended: bool = False

    def observe(self, time_s: float, positions: FloatArray, speeds: FloatArray) -> None:
        fault = self.fault
        if time_s < fault.at_s or self._ended:
            return
        if not self._start_xy:
            self._start_xy = {k: positions[k - 1].copy() for k in self.struck}
        gaps = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=2)
        np.fill_diagonal(gaps, np.inf)
        self.window_min_separation_m = min(self.window_min_separation_m, float(gaps.min()))
        for k in self.struck:
            others = np.delete(gaps[k - 1], k - 1)
            if others.size:
                self.closest_m = min(self.closest_m, float(others.min()))
            self.speed_at_end_mps[k] = float(speeds[k - 1])
            self.moved_m[k] = float(np.linalg.norm(positions[k - 1] - self._start_xy[k]))
        if time_s >= fault.ends_at_s:
            self._ended = True

    def row(self, did: dict[int, str]) -> dict[str, object]:
        """Its summary row; `did`: what each struck vehicle was doing at the end."""
        fault = self.fault
        return {
            "fault": fault.describe(),
            **{k: v for k, v in dataclasses.asdict(fault).items() if v not in (None, (), 0.0)},
            "kind": fault.kind,
            "at_s": fault.at_s,
            "vehicles": {
                str(k): {
                    "speed_at_end_mps": round(self.speed_at_end_mps.get(k, math.nan), 3),
                    "moved_m": round(self.moved_m.get(k, math.nan), 2),
                    "at_the_end": did.get(k, "unknown"),
                }
                for k in self.struck
            },
            "closest_approach_m": _finite(self.closest_m),
            "min_separation_during_m": _finite(self.window_min_separation_m),
        }


def _finite(value: float) -> float | None:
    return round(value, 3) if math.isfinite(value) else None


M = TypeVar("M", bound=Kinematics)

HOLD = Decision(0.0, 0.0, 0.0, False, None)
"""What the autopilot flies once nobody commands it: a stop, then a hold."""
HELD_BELOW_MPS = 0.5
"""A struck vehicle slower than this at the end is reported held."""


class FaultRun:
    """A schedule flown in the simulator: the twin's effects on each tick's measurements,
    messages and decisions, and the record of what every fault did."""

    def __init__(self, faults: Sequence[Fault], n: int) -> None:
        self.twin = FaultTwin(tuple(faults), n)
        self.n = n
        self.records = [FaultRecord(f, f.vehicles) for f in self.twin.faults]
        self.gates = [PositionGate() for _ in range(n)]
        self.now = self.twin.at(-1.0)
        self._last_decision: list[Decision] = [HOLD] * n
        self.coasting = np.zeros(n, dtype=np.bool_)
        """Vehicles flying their last setpoint this tick, nobody commanding them."""
        self._last_command_s = np.full(n, -math.inf)
        self._last_message: list[StateMessage | None] = [None] * n
        self._reboot_s = np.full(n, math.nan)
        self.own_rejected = 0
        """Own positions an agent did not believe (its gate), over the run."""

    @property
    def active(self) -> bool:
        return bool(self.twin.faults)

    def begin(self, time_s: float) -> tuple[list[tuple[Fault, bool]], list[int]]:
        """The faults at this tick: (what began or ended now, rows of agents restarted now)."""
        self.now = self.twin.at(time_s)
        changes = self.twin.changes(time_s)
        restarts = [
            k - 1 for fault, began in changes if not began and fault.kind == "kill_agent"
            for k in fault.ids
        ]  # fmt: skip
        for fault, began in changes:
            if began and fault.kind == "reboot_vehicle":
                for k in fault.ids:
                    self._reboot_s[k - 1] = time_s
        return changes, restarts

    def believe(self, measured: list[M], time_s: float) -> list[M]:
        """What each agent takes its own position to be: the vehicle's report (offset by a
        glitch), through its own plausibility gate."""
        out = []
        for i, m in enumerate(measured):
            dx, dy = self.now.offset[i]
            if self.now.link_cut[i]:
                out.append(m)  # no fix comes in: nothing to gate
                continue
            gated = self.gates[i].check(time_s, m.x + dx, m.y + dy, m.vx, m.vy)
            self.own_rejected += not gated.trusted
            out.append(dataclasses.replace(m, x=gated.x, y=gated.y))  # type: ignore[type-var]
        return out

    def messages(self, broadcast: list[StateMessage], time_s: float) -> list[StateMessage]:
        """The states as the agents say them: a cut agent repeats its last one (old, status
        failsafe_telemetry); a rebooted vehicle's counts its clock from the reboot and says
        overridden."""
        out = []
        for i, msg in enumerate(broadcast):
            last = self._last_message[i]
            if self.now.link_cut[i] and last is not None:
                msg = dataclasses.replace(last, seq=msg.seq, status="failsafe_telemetry")
            elif self.now.rebooted[i]:
                boot_ms = round(1e3 * max(time_s - float(self._reboot_s[i]), 0.0))
                msg = dataclasses.replace(msg, time_boot_ms=boot_ms, status="overridden")
            else:
                self._last_message[i] = msg
            out.append(msg)
        return out

    def uncommanded(self, i: int, time_s: float) -> Decision | None:
        """What vehicle i's autopilot flies this tick if its agent does not command it (its
        last setpoint until the guided timeout, then a hold); None if the agent commands."""
        self.coasting[i] = False
        if self.now.commanding[i]:
            return None
        recent = time_s - self._last_command_s[i] < GUIDED_TIMEOUT_S
        if recent and not self.now.rebooted[i]:
            self.coasting[i] = True
            return self._last_decision[i]
        return HOLD

    def commanded(self, i: int, time_s: float, decision: Decision) -> None:
        self._last_decision[i], self._last_command_s[i] = decision, time_s

    def flying(self) -> NDArray[np.bool_]:
        """Who flies the mission with the swarm now (counted in its arrival)."""
        return self.now.commanding

    def observe(self, time_s: float, positions: FloatArray, speeds: FloatArray) -> None:
        for record in self.records:
            record.observe(time_s, positions, speeds)

    def summary(
        self, positions: FloatArray, speeds: FloatArray, target: FloatArray, reach_m: float
    ) -> dict[str, object]:
        """The run's `faults` block (`fault_summary`), with what each vehicle was doing."""
        status = self.now
        doing = {}
        for k in range(1, self.n + 1):
            i = k - 1
            doing[k] = (
                "vehicle down (rebooted)" if status.rebooted[i]
                else "agent down" if status.agent_down[i]
                else "cut from its autopilot" if status.link_cut[i]
                else "guiding"
            )  # fmt: skip
        block = fault_summary(self.records, doing, positions, speeds, target, reach_m)
        block["own_positions_not_believed"] = self.own_rejected
        return block


def fault_summary(
    records: Sequence[FaultRecord],
    doing: dict[int, str],
    positions: FloatArray,
    speeds: FloatArray,
    target: FloatArray,
    reach_m: float,
) -> dict[str, object]:
    """A run's `faults` block, sim and live alike: each fault's row (what the vehicles it
    struck did), and which vehicles ended within `reach_m` of the target (with the swarm),
    the failed ones apart. `doing`: each vehicle's state at the end, by id."""
    n = positions.shape[0]
    away = np.linalg.norm(positions - target, axis=1)
    did = {}
    for k in range(1, n + 1):
        speed = float(speeds[k - 1])
        motion = "held" if speed < HELD_BELOW_MPS else f"flying at {speed:.1f} m/s"
        did[k] = f"{doing.get(k, 'unknown')}, {motion}, {away[k - 1]:.0f} m from the target"
    failed = sorted({k for r in records for k in r.fault.failed})
    with_swarm = [k for k in range(1, n + 1) if away[k - 1] <= reach_m]
    unfailed = [k for k in range(1, n + 1) if k not in failed]
    return {
        "schedule": [record.row(did) for record in records],
        "failed_vehicles": failed,
        "reach_m": round(reach_m, 2),
        "arrived_vehicles": with_swarm,
        "unfailed_arrived": sum(k in with_swarm for k in unfailed),
        "unfailed": len(unfailed),
    }


def arrival_reach_m(arrival_radius_m: float, desired_distance_m: float, n: int) -> float:
    """How far from the target a vehicle with an arrived swarm may be: the arrival radius plus
    the radius of a triangular mesh of n at the desired distance (about d_bar sqrt(n) / 2) and
    one spacing more for its ragged edge."""
    return arrival_radius_m + desired_distance_m * (0.5 * math.sqrt(n) + 1.0)
