"""A fault schedule acted on a live run (`swarm-gcs run --faults FILE`, or a scenario's
`[[faults]]`): on the processes the GCS started, on the links it owns and, through MAVLink, on
the built-in SITL's vehicles. The in-process twin is `gcs.faults_sim`.

How each fault is injected here:
- kill_agent: SIGKILL to the agent's process (by its pid); with a duration, a new agent process
  is started after it, which takes the mission and the go from the GCS and rejoins;
- freeze_agent: SIGSTOP, then SIGCONT after the duration;
- cut_mavlink: the agent's MAVLink link runs through a relay of the GCS
  (`gcs.linkcut.LinkCutter`, put in only for the vehicles such a fault names), which drops
  every datagram both ways meanwhile;
- lose_gcs: the GCS falls silent on the bus (it publishes nothing, commands nothing, not even
  the end of the flight) and records on over its own MAVLink links, as a ground station whose
  radio dropped would be missed; back after the duration, it republishes the mission;
- reboot_vehicle: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN to the vehicle (the built-in SITL reboots
  it: disarmed, its boot mode, its clock from zero);
- gps_glitch: the built-in SITL's SIM_GPS_GLITCH_E / _N, set and later cleared over MAVLink; the
  GCS's contact checks take the offset out where the vehicle reports it (`LiveFaults.truth`:
  it knows the truth it distorted).
- cut_bus, impair_bus, partition_bus: the GCS owns no bus link; they go to the network's owner
  through `swarm-gcs run --network-hook CMD` (`gcs.live.nethook`; the network lab's is
  `tests.support.labfaults`), and without a hook they are refused before anything starts.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agent.faults import Fault
from agent.guidance.params import ConfigError
from agent.mavlink.codec import Message, dialect
from gcs.faults_sim import FaultRecord, FaultTwin
from gcs.live.nethook import NetworkHook
from gcs.sim import FloatArray

log = logging.getLogger(__name__)

BUS_KINDS = frozenset({"cut_bus", "impair_bus", "partition_bus"})
PROCESS_KINDS = frozenset({"kill_agent", "freeze_agent", "cut_mavlink"})
SITL_KINDS = frozenset({"reboot_vehicle", "gps_glitch"})


def check_live_faults(
    faults: Sequence[Fault], *, joined: bool, attached: bool, network_hook: bool = False
) -> None:
    """Refuse, before anything starts, a fault this kind of live run cannot inject."""
    for fault in faults:
        what = fault.describe()
        if fault.kind in BUS_KINDS and not network_hook:
            raise ConfigError(
                f"fault {what}: the GCS owns no bus link to cut or impair; give the network's "
                "owner as --network-hook CMD, or fly it in the simulator (swarm-gcs sim --faults)"
            )
        if joined and fault.kind in PROCESS_KINDS:
            raise ConfigError(f"fault {what}: joined, the GCS started no agent process")
        if (joined or attached) and fault.kind in SITL_KINDS:
            raise ConfigError(f"fault {what}: needs the built-in SITL the GCS starts")


class Processes(Protocol):
    """What the injector needs of the launcher (`gcs.launch.SwarmLauncher`)."""

    def kill_agent(self, k: int) -> None: ...

    def restart_agent(self, k: int) -> None: ...

    def agent_pid(self, k: int) -> int | None: ...

    def cut_link(self, k: int, cut: bool) -> None: ...


class Vehicles(Protocol):
    """What the injector needs of the GCS's MAVLink watch."""

    def send(self, k: int, msg: Message) -> bool: ...

    def system_id(self, k: int) -> int | None: ...


@dataclass
class LiveFaults:
    """The schedule of one live run, stepped on the run's clock (mission seconds)."""

    faults: Sequence[Fault]
    processes: Processes | None
    """The agents' processes (None when joined: no process fault was let in)."""
    vehicles: Vehicles
    network: NetworkHook | None = None
    """Who injects the bus faults (None: none was let in)."""
    records: list[FaultRecord] = field(default_factory=list)
    truth_offsets: dict[int, FloatArray] = field(default_factory=dict)
    """Each vehicle's GPS glitch offset, kept after the glitch too: the vehicle applies and
    clears it when the parameter reaches it, a little after the GCS sent it (`truth`)."""
    _truth: dict[int, FloatArray] = field(default_factory=dict)
    gcs_silent: bool = False
    events: list[tuple[str, str]] = field(default_factory=list)
    """(level, text) said since the last `take_events`."""
    _frozen: set[int] = field(default_factory=set)
    _on_network: set[int] = field(default_factory=set)
    """Indices of the bus faults the hook was told began and not yet that they ended."""
    _twin: FaultTwin = field(init=False)
    """Says which faults begin and end when, as in the simulator."""

    def __post_init__(self) -> None:
        self.records = [FaultRecord(f, f.vehicles) for f in self.faults]
        self._twin = FaultTwin(self.faults, n=0)

    def step(self, time_s: float) -> bool:
        """Begin and end what is due at `time_s`; True if the GCS just came back on the bus
        (it republishes the mission)."""
        back = False
        for fault, begins in self._twin.changes(time_s):
            self._act(fault, begins)
            back |= not begins and fault.kind == "lose_gcs"
        if self.network is not None:
            self.events += [("ERROR", text) for text in self.network.poll()]
        return back

    def observe(self, time_s: float, positions: FloatArray, speeds: FloatArray) -> None:
        for record in self.records:
            record.observe(time_s, positions, speeds)

    def truth(self, k: int, reported: FloatArray) -> FloatArray:
        """Where vehicle k is, from where it says it is: less the glitch offset the GCS injected
        if the vehicle reports it (the reading nearer its last truth: a glitch jumps far beyond
        what it flies between two reports)."""
        offset = self.truth_offsets.get(k)
        last = self._truth.get(k)
        true = reported
        if offset is not None and last is not None:
            corrected = reported - offset
            if np.linalg.norm(corrected - last) < np.linalg.norm(reported - last):
                true = corrected
        self._truth[k] = true
        return true

    def take_events(self) -> list[tuple[str, str]]:
        out, self.events = self.events, []
        return out

    def close(self) -> None:
        """Leave nothing stopped or cut: resume every frozen agent, restore every link."""
        for k in sorted(self._frozen):
            self._signal(k, signal.SIGCONT)
        self._frozen.clear()
        for fault in self.faults:
            if fault.kind == "cut_mavlink" and self.processes is not None:
                for k in fault.ids:
                    self.processes.cut_link(k, False)
        if self.network is not None:
            for index in sorted(self._on_network):
                self._act(self.faults[index], False)
            failures = self.network.wait()
            for text in failures:
                log.error("%s", text)

    def _act(self, fault: Fault, begin: bool) -> None:
        verb = "injected" if begin else "over"
        self.events.append(("WARN" if begin else "INFO", f"fault {verb}: {fault.describe()}"))
        try:
            self._inject(fault, begin)
        except Exception as exc:  # a fault that cannot be injected is said, never a crash
            log.exception("fault %s could not be %s", fault.describe(), verb)
            self.events.append(("ERROR", f"fault {fault.describe()} not {verb}: {exc}"))

    def _inject(self, fault: Fault, begin: bool) -> None:
        kind = fault.kind
        if kind == "lose_gcs":
            self.gcs_silent = begin
            return
        if kind in BUS_KINDS:
            assert self.network is not None  # refused up front without a hook
            index = next(i for i, f in enumerate(self.faults) if f is fault)
            (self._on_network.add if begin else self._on_network.discard)(index)
            self.network.start(index, fault, begin)
            return
        for k in fault.ids:
            if kind == "kill_agent":
                processes = self._processes()
                (processes.kill_agent if begin else processes.restart_agent)(k)
            elif kind == "freeze_agent":
                self._signal(k, signal.SIGSTOP if begin else signal.SIGCONT)
                (self._frozen.add if begin else self._frozen.discard)(k)
            elif kind == "cut_mavlink":
                self._processes().cut_link(k, begin)
            elif kind == "reboot_vehicle":
                self._command(k, dialect.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0)
            elif kind == "gps_glitch":
                assert fault.offset_m is not None
                bearing = math.radians(fault.bearing_deg)
                offset = fault.offset_m * np.array((math.cos(bearing), math.sin(bearing)))
                offset = offset if begin else np.zeros(2)
                self._set_param(k, "SIM_GPS_GLITCH_E", float(offset[0]))
                self._set_param(k, "SIM_GPS_GLITCH_N", float(offset[1]))
                if begin:
                    self.truth_offsets[k] = offset

    def _processes(self) -> Processes:
        if self.processes is None:  # refused up front: a joined GCS started no process
            raise RuntimeError("the GCS started no agent process to act on")
        return self.processes

    def _signal(self, k: int, sig: signal.Signals) -> None:
        pid = self._processes().agent_pid(k)
        if pid is not None:
            with contextlib.suppress(ProcessLookupError):  # it ended meanwhile
                os.kill(pid, sig)

    def _command(self, k: int, command: int, param1: float) -> None:
        sysid = self.vehicles.system_id(k)
        if sysid is None:
            raise RuntimeError(f"vehicle {k} not heard on the GCS's own link")
        msg = dialect.MAVLink_command_long_message(sysid, 1, command, 0, param1, 0, 0, 0, 0, 0, 0)
        if not self.vehicles.send(k, msg):
            raise RuntimeError(f"vehicle {k} has no MAVLink link of the GCS")

    def _set_param(self, k: int, name: str, value: float) -> None:
        sysid = self.vehicles.system_id(k)
        if sysid is None:
            raise RuntimeError(f"vehicle {k} not heard on the GCS's own link")
        msg = dialect.MAVLink_param_set_message(
            sysid, 1, name.encode(), value, dialect.MAV_PARAM_TYPE_REAL32
        )
        if not self.vehicles.send(k, msg):
            raise RuntimeError(f"vehicle {k} has no MAVLink link of the GCS")
