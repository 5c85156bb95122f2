"""The live ground station: fly a scenario with real `swarm-agent` processes against `sitl-fleet`
(or attached vehicles), watch every vehicle over MAVLink and every agent over the bus, record and
summarise the run.

The run goes in three steps. (1) Every watched vehicle's heartbeat (its system id, which its
agent is told), then the agents start. (2) The mission goes out on the bus, repeated until no
agent waits for it (a Zenoh put is not retained for late joiners), while every agent arms,
climbs and reports "ready". (3) The go, repeated until every agent reports "guiding"; t = 0 is
the go. The run's clock is the vehicles' own (GLOBAL_POSITION_INT time_boot_ms, of the vehicle
furthest ahead), so the recording and the summary line up with the in-process simulator's;
events before the go are recorded at negative times. Wall times (timeouts, silences, repeats)
are read on one clock injected into `LiveRun` (`time.monotonic` by default).

Joined (`swarm-gcs run --join SWARM`), the GCS starts no process at all: the agents already run
on their vehicles, and it watches every vehicle through its agent's state on the bus.

Attached vehicles given as udpout:HOST:PORT are watched over the GCS's own MAVLink link to that
port (the built-in SITL serves many clients on each vehicle's port). Any other connection
(udp:/udpin:, tcp:, serial) belongs to the agent alone, and the GCS watches that vehicle through
its agent's state on the bus: position, speed and heading, no mode or arming.

Ctrl-C and SIGTERM only request the abort; the loop acts on it at its next poll, so nothing
half-written is cut short, and every process is ended and the summary written before return.

The modules: `watch` (MAVLink), `monitor` (diagnostics, alerts), `table` (the status text),
`state` (`LiveRun`), `phases` (preflight, go, flight, ending), `run` (`run_live`, signals).
"""

from agent.mavlink.messages import packet_header
from gcs.live.monitor import (
    ALERT_CHECK_S,
    BUS_LINK_LOST_S,
    DIAG_FRESH_S,
    DIAG_RING_CAPACITY,
    LINK_LOST_S,
    LINK_WARN_S,
    LOW_SEPARATION,
    SEPARATION_CLEAR,
    STALE_AGENT_S,
    Alert,
    Alerts,
    DiagFeed,
    DiagLog,
    diag_values,
)
from gcs.live.phases import (
    GO_REPEAT_S,
    GO_TIMEOUT_S,
    MISSION_REPEAT_S,
    flight,
    flight_step,
    fly,
    preflight,
)
from gcs.live.run import GCS_BUS_ID, JoinSettings, live_recorder, run_live
from gcs.live.state import (
    CONTACT_CHECK_MS,
    AgentProcesses,
    LiveRun,
    Outcome,
    StopError,
    StopRequest,
)
from gcs.live.table import status_table
from gcs.live.watch import MavlinkWatch, Vehicle

__all__ = [
    "ALERT_CHECK_S",
    "BUS_LINK_LOST_S",
    "CONTACT_CHECK_MS",
    "DIAG_FRESH_S",
    "DIAG_RING_CAPACITY",
    "GCS_BUS_ID",
    "GO_REPEAT_S",
    "GO_TIMEOUT_S",
    "LINK_LOST_S",
    "LINK_WARN_S",
    "LOW_SEPARATION",
    "MISSION_REPEAT_S",
    "SEPARATION_CLEAR",
    "STALE_AGENT_S",
    "AgentProcesses",
    "Alert",
    "Alerts",
    "DiagFeed",
    "DiagLog",
    "JoinSettings",
    "LiveRun",
    "MavlinkWatch",
    "Outcome",
    "StopError",
    "StopRequest",
    "Vehicle",
    "diag_values",
    "flight",
    "flight_step",
    "fly",
    "live_recorder",
    "packet_header",
    "preflight",
    "run_live",
    "status_table",
]
