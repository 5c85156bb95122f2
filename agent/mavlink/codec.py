"""The one pymavlink adapter of the SITL: the dialect, encoding and decoding, signing.

The dialect is chosen here, explicitly (ardupilotmega, MAVLink 2), by importing its generated
module; nothing relies on mavutil's module globals or the MAVLINK20 environment variable. Other
SITL modules build messages through `dialect` and never import pymavlink themselves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as _ardupilotmega

dialect: Any = _ardupilotmega
"""The generated ardupilotmega MAVLink 2 module: message classes and enum constants."""

Message = Any
"""A decoded or to-be-sent pymavlink message object."""

# The MAVLink signing timestamp counts 10 us units since 2015-01-01T00:00:00Z.
_SIGNING_EPOCH_UNIX_S = 1420070400.0

# What the MAVLink signing spec lets an autopilot accept unsigned (ArduPilot accepts the same).
DEFAULT_UNSIGNED_ALLOWED: frozenset[int] = frozenset({dialect.MAVLINK_MSG_ID_RADIO_STATUS})


def signing_timestamp(unix_time_s: float) -> int:
    """Wall-clock seconds since the Unix epoch -> MAVLink signing timestamp."""
    return max(0, int((unix_time_s - _SIGNING_EPOCH_UNIX_S) * 1e5))


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing of one vehicle's link."""

    secret_key: bytes
    """The 32-byte shared secret."""
    link_id: int = 0
    """Link id stamped on outgoing signatures."""
    unsigned_allowed: frozenset[int] = DEFAULT_UNSIGNED_ALLOWED
    """Message ids still accepted without a valid signature."""

    def __post_init__(self) -> None:
        if len(self.secret_key) != 32:
            raise ValueError("a MAVLink signing key is exactly 32 bytes")
        if not 0 <= self.link_id <= 255:
            raise ValueError("signing link id must be in 0..255")


@dataclass
class DecodeResult:
    """What one datagram held."""

    messages: list[Message] = field(default_factory=list)
    bad: int = 0
    """Packets that failed framing, CRC or payload decoding."""
    unsigned_rejected: int = 0
    """Packets refused because signing is on and their signature was missing or wrong."""
    unknown: int = 0
    """Well-formed packets of a message id the dialect does not know."""


class _Sink:
    """File-like target for pymavlink's `send`, keeping the last packed packet."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, data: bytes) -> None:
        self.data = bytes(data)


class MavCodec:
    """Encoder and decoder of one MAVLink 2 endpoint (one system id, one component id)."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        signing: SigningConfig | None = None,
        wall_clock: Callable[[], float] | None = None,
    ) -> None:
        self._sink = _Sink()
        self._encoder = dialect.MAVLink(self._sink, srcSystem=system_id, srcComponent=component_id)
        self._signing = signing
        self._wall_clock = wall_clock if signing is not None else None
        if signing is not None:
            if wall_clock is None:
                raise ValueError("signing needs a wall clock for its timestamps")
            state = self._encoder.signing
            state.secret_key = signing.secret_key
            state.link_id = signing.link_id
            state.timestamp = signing_timestamp(wall_clock())
            state.sign_outgoing = True
            allowed = signing.unsigned_allowed
            state.allow_unsigned_callback = lambda _mav, msg_id: msg_id in allowed

    @property
    def signing_enabled(self) -> bool:
        return self._signing is not None

    def encode(self, msg: Message) -> bytes:
        """Pack a message with this endpoint's ids, sequence number and signature."""
        if self._wall_clock is not None:
            # pymavlink only adds 1 per message; keep up with the wall clock, or after a while
            # a newly joining peer would reject our stream as more than a minute old.
            state = self._encoder.signing
            state.timestamp = max(state.timestamp, signing_timestamp(self._wall_clock()))
        self._encoder.send(msg)
        return self._sink.data

    def decode(self, datagram: bytes) -> DecodeResult:
        """Decode every packet of one datagram; never raises on malformed input."""
        # A fresh parser per datagram: a truncated packet cannot poison the next datagram.
        parser = dialect.MAVLink(None)
        parser.robust_parsing = True
        parser.signing = self._encoder.signing  # shared: one replay window per vehicle
        result = DecodeResult()
        try:
            decoded = parser.parse_buffer(datagram) or []
        except Exception:  # pymavlink can raise beyond MAVError on hostile bytes
            result.bad += 1
            return result
        for msg in decoded:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    result.unsigned_rejected += 1
                else:
                    result.bad += 1
            elif kind.startswith("UNKNOWN"):
                result.unknown += 1
            else:
                result.messages.append(msg)
        return result


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte key a passphrase stands for (SHA-256, as MAVProxy's `signing setup`)."""
    import hashlib

    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(text: str) -> bytes:
    """A signing key from 64 hex digits, or else from a passphrase."""
    stripped = text.strip()
    if len(stripped) == 64:
        try:
            return bytes.fromhex(stripped)
        except ValueError:
            pass
    if not stripped:
        raise ValueError("signing key must not be empty")
    return passphrase_key(stripped)


def message_ids(names: Iterable[str]) -> list[int]:
    """MAVLink message ids of the given message names (e.g. 'ATTITUDE')."""
    return [int(getattr(dialect, f"MAVLINK_MSG_ID_{name}")) for name in names]
