"""Record a run with rerun, on simulation time, and read it back.

One `RunRecorder` per run, wrapping its own `rr.RecordingStream` (never the global one). Two
layers are written:

- for the viewer: `world/...` (map: obstacles, target, the vehicles as the instances of
  `world/uav`, DTG arcs, MPC predictions), `metrics/...`, `distances/...`, `controls/...`,
  `solver/...`, `state/...`, `events`. A per-vehicle quantity is one entity whose instances are
  the vehicles (one named line each in a plot), the distances one entity of every pair
  (`distances/pairs`) or, for a large swarm, of each vehicle's nearest neighbour
  (`distances/nearest`). A live run adds each agent's own diagnostics, `diag/<series>/<id>`
  (`DIAG_SERIES`), on the time of the agent's tick rather than the GCS's (the in-process
  simulator, each agent's `active_constraints`);
- for tools: `trace/mission` (static) and `trace/frame` (one row per tick), the `SwarmFrame`
  fields in float64, so `load_run` gives back exactly what was logged (the viewer layer stores
  positions as float32); `load_run` reads the `diag/` series back too.

Modules: `schema` (the entity layout writer and reader share), `blueprint` (the viewer layout),
`viewer` (live viewer sinks), `writer` (`RunRecorder`, its worker thread), `encode` (what a
batch becomes in rerun), `reader` (`load_run`, `verify_recording`).
"""

from gcs.record.blueprint import default_blueprint
from gcs.record.reader import RunData, load_run, verify_recording
from gcs.record.schema import (
    APPLICATION_ID,
    DIAG_SERIES,
    MIN_DISTANCE_PATH,
    NEAREST_PATH,
    PAIRS_PATH,
    PER_VEHICLE_SERIES,
    PREDICTED_PATH,
    SAFETY_OVERRIDE_EVENT,
    SUBSWARM_COLORS,
    TIMELINE,
    VEHICLES_PATH,
    diag_path,
)
from gcs.record.viewer import SinkFactory, check_viewer_url, viewer_sinks
from gcs.record.writer import RunRecorder

__all__ = [
    "APPLICATION_ID",
    "DIAG_SERIES",
    "MIN_DISTANCE_PATH",
    "NEAREST_PATH",
    "PAIRS_PATH",
    "PER_VEHICLE_SERIES",
    "PREDICTED_PATH",
    "SAFETY_OVERRIDE_EVENT",
    "SUBSWARM_COLORS",
    "TIMELINE",
    "VEHICLES_PATH",
    "RunData",
    "RunRecorder",
    "SinkFactory",
    "check_viewer_url",
    "default_blueprint",
    "diag_path",
    "load_run",
    "verify_recording",
    "viewer_sinks",
]
