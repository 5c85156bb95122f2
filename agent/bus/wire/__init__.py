"""The bus wire schema: one versioned, validated definition shared by agents, the GCS and tools.

Two encodings under one schema version (`SCHEMA_VERSION`):

- **State and diagnostics are packed binary** (`struct`, little-endian, fixed layouts in
  `agent.bus.wire.binary`).
  They are the bulk of the traffic: every agent's state goes to every peer and the GCS at every
  tick (at N = 10 about 95 state messages a second through each agent), and the link between
  vehicles is a radio of a few hundred kbit/s shared by the whole swarm. Schema 3's JSON state
  was about 300 bytes; the binary one is `STATE_SIZE` = 49, at the resolution of the MAVLink
  telemetry it is made from (GLOBAL_POSITION_INT: 1e-7 deg, 1 mm, 1 cm/s), so guidance loses
  nothing. A diag carries every tick since the agent's previous one (it publishes at its
  `--diag-hz`), with running counts, so a lower rate or a diag lost loses no count. At N = 10
  an agent's traffic went from 35.6 to 7.1 kB/s sent and received (`benchmarks/bench_bus.py`,
  Zenoh's framing included: about 22 bytes a message).
- **The rare messages stay JSON** (mission, command, vehicle model: a few a second at most):
  compact objects with the version `v` and a `kind`, which a person with `z_sub` can read.

A binary payload opens with a tag byte naming its kind (0xA5 state, 0xA6 diag: UTF-8 continuation
bytes, which no text and so no JSON starts with) and the schema version byte. So a JSON state of
an older agent, a future version and garbage are each refused with their own reason ("version"
naming what was expected and what came, "malformed") before any field is read.

Decoders are pure and total: any payload either becomes a frozen dataclass whose every field has
been checked (exact length, ranges, enum codes, reserved bits zero, finite floats) or raises
`WireError` with a short machine-readable `reason` that the bus counts. Encoders check the same
bounds and raise `WireError` (a ValueError) at the sender, so a NaN or an absurd value fails where
the bug is, not at every receiver. What a receiver gets is the message quantised to the wire's
resolution: `quantise_state` and `quantise_diags` say exactly what, so decode(encode(m)) equals
quantise(m).

Key expressions (all under `meshswarm/<swarm>/`):
  uav/<id>/state   StateMessage (binary), every tick of agent <id>
  uav/<id>/diag    DiagMessage batch (binary), the ticks since the previous one, at --diag-hz
  uav/<id>/vehicle VehicleMessage (JSON), when agent <id> starts guiding and every 5 s
  mission          MissionMessage (JSON), republished by the GCS until the swarm flies
  command          CommandMessage (JSON) from the GCS (go after ready; abort; hold at the end)

The package: `schema` (version, bounds, WireError, keys, message types), `binary` (state and
diag), `text` (the JSON messages); everything public is here, so callers import `wire` alone.
"""

from __future__ import annotations

from agent.bus.wire.binary import (
    DIAG_HEAD,
    DIAG_TAG,
    DIAG_TICK,
    STATE_FIELDS,
    STATE_SIZE,
    STATE_STRUCT,
    STATE_TAG,
    decode_diag,
    decode_diags,
    decode_state,
    encode_diag,
    encode_diags,
    encode_state,
    quantise_diags,
    quantise_state,
    sendable_mode,
)
from agent.bus.wire.schema import (
    MAX_ABS_COORD_M,
    MAX_AGENT_ID,
    MAX_ALT_M,
    MAX_DIAG_MS,
    MAX_DIAG_TICKS,
    MAX_INPUT,
    MAX_JSON_INT,
    MAX_LIST,
    MAX_PAYLOAD_BYTES,
    MAX_PREDICTED,
    MAX_SEQ,
    MAX_SPEED_MPS,
    MAX_TIME_BOOT_MS,
    MIN_AGENT_ID,
    MODE_CHARS,
    SCHEMA_VERSION,
    SOLVER_STATUSES,
    UNKNOWN_MODE,
    AbortAction,
    AgentStatus,
    CommandAction,
    CommandMessage,
    DiagMessage,
    MissionMessage,
    StateMessage,
    VehicleMessage,
    WireError,
    agent_id_of_key,
    agent_id_of_state_key,
    all_diags_key,
    all_states_key,
    all_vehicles_key,
    check_swarm_name,
    command_key,
    diag_key,
    mission_key,
    state_key,
    vehicle_key,
)
from agent.bus.wire.text import (
    decode_command,
    decode_mission,
    decode_vehicle,
    encode_command,
    encode_mission,
    encode_vehicle,
)

__all__ = [
    "DIAG_HEAD",
    "DIAG_TAG",
    "DIAG_TICK",
    "MAX_ABS_COORD_M",
    "MAX_AGENT_ID",
    "MAX_ALT_M",
    "MAX_DIAG_MS",
    "MAX_DIAG_TICKS",
    "MAX_INPUT",
    "MAX_JSON_INT",
    "MAX_LIST",
    "MAX_PAYLOAD_BYTES",
    "MAX_PREDICTED",
    "MAX_SEQ",
    "MAX_SPEED_MPS",
    "MAX_TIME_BOOT_MS",
    "MIN_AGENT_ID",
    "MODE_CHARS",
    "SCHEMA_VERSION",
    "SOLVER_STATUSES",
    "STATE_FIELDS",
    "STATE_SIZE",
    "STATE_STRUCT",
    "STATE_TAG",
    "UNKNOWN_MODE",
    "AbortAction",
    "AgentStatus",
    "CommandAction",
    "CommandMessage",
    "DiagMessage",
    "MissionMessage",
    "StateMessage",
    "VehicleMessage",
    "WireError",
    "agent_id_of_key",
    "agent_id_of_state_key",
    "all_diags_key",
    "all_states_key",
    "all_vehicles_key",
    "check_swarm_name",
    "command_key",
    "decode_command",
    "decode_diag",
    "decode_diags",
    "decode_mission",
    "decode_state",
    "decode_vehicle",
    "diag_key",
    "encode_command",
    "encode_diag",
    "encode_diags",
    "encode_mission",
    "encode_state",
    "encode_vehicle",
    "mission_key",
    "quantise_diags",
    "quantise_state",
    "sendable_mode",
    "state_key",
    "vehicle_key",
]
