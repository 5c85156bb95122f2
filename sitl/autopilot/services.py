"""The housekeeping a ground station expects of an autopilot: the parameter protocol, legacy
data-stream requests, MAVLink FTP (refused), the mission count and time sync."""

from __future__ import annotations

import struct

from agent.mavlink.codec import Message, dialect
from agent.mavlink.messages import param_name
from sitl import telemetry
from sitl.autopilot.common import Outbox
from sitl.autopilot.state import VehicleState
from sitl.dynamics import Snapshot
from sitl.params import ParamError, ParamStore

# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload) opcodes and errors used to refuse it.
_FTP_HEADER = struct.Struct("<HBBBBBBI")
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_TERMINATE, _FTP_RESET = 1, 2
_FTP_ERR_UNKNOWN_COMMAND, _FTP_ERR_FILE_NOT_FOUND = 7, 10
_FTP_FILE_OPS = frozenset({3, 4, 5, 6, 7})  # list, open ro, read, create, write
_FTP_PAYLOAD_LEN = 251


def param_value(params: ParamStore, index: int) -> Message:
    """The PARAM_VALUE of the parameter at `index` (which must exist)."""
    name = params.name_at(index)
    assert name is not None
    value, kind = params.wire_value(name)
    return dialect.MAVLink_param_value_message(
        name.encode("ascii"), value, kind, len(params), index
    )


def ftp_refusal(payload: bytes) -> bytes | None:
    """The FTP reply payload to a request: no file system here, so a NAK (or the ACK of a
    terminate or reset), that clients fall back on; None for a malformed request."""
    if len(payload) < _FTP_HEADER.size:
        return None
    seq, session, opcode, *_ = _FTP_HEADER.unpack_from(payload)
    if opcode in (_FTP_TERMINATE, _FTP_RESET):
        reply_op, data = _FTP_ACK, b""
    else:
        error = _FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_FILE_OPS else _FTP_ERR_UNKNOWN_COMMAND
        reply_op, data = _FTP_NAK, bytes([error])
    header = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply_op, len(data), opcode, 0, 0, 0)
    return (header + data).ljust(_FTP_PAYLOAD_LEN, b"\x00")


class ServiceHandling(VehicleState):
    """Handlers of the parameter protocol, data streams, FTP, missions and time sync."""

    def _on_param_request_list(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        out.to_sender.extend(param_value(self.params, i) for i in range(len(self.params)))

    def _on_param_request_read(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        index: int | None = msg.param_index
        if index is None or index < 0:
            index = self.params.index_of(param_name(msg.param_id))
        if index is None or self.params.name_at(index) is None:
            self.counters["param_unknown"] += 1
            return
        out.to_sender.append(param_value(self.params, index))

    def _on_param_set(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        name = param_name(msg.param_id)
        index = self.params.index_of(name)
        if index is None:
            self.counters["param_unknown"] += 1
            return
        try:
            self.params.set_from_wire(name, float(msg.param_value))
        except ParamError as exc:
            self.counters["param_refused"] += 1
            self._say(dialect.MAV_SEVERITY_WARNING, str(exc))
            out.to_sender.append(param_value(self.params, index))
            return
        self.params_version += 1
        out.to_all.append(param_value(self.params, index))

    def _on_request_data_stream(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        stream = msg.req_stream_id
        groups = (
            list(telemetry.DATA_STREAMS.values())
            if stream == dialect.MAV_DATA_STREAM_ALL
            else [telemetry.DATA_STREAMS.get(stream, ())]
        )
        if not any(groups):
            self.counters["unknown_data_stream"] += 1
            return
        rate = msg.req_message_rate
        interval = 1.0 / rate if msg.start_stop and rate > 0 else None
        for group in groups:
            for mid in group:
                self._set_interval(mid, interval, now_s)

    def _on_ftp(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        # No file system here: refuse at once so clients fall back (MAVProxy's parameters).
        body = ftp_refusal(bytes(msg.payload))
        if body is None:
            self.counters["ftp_malformed"] += 1
            return
        out.to_sender.append(
            dialect.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(body)
            )
        )

    def _on_mission_request_list(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        out.to_sender.append(
            dialect.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        )

    def _on_timesync(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        if msg.tc1 == 0:
            out.to_sender.append(dialect.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))
