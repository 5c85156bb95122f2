"""The one pymavlink adapter of the SITL: the dialect, encoding and decoding, signing.

The dialect is chosen here, explicitly (ardupilotmega, MAVLink 2), by importing its generated
module; nothing relies on mavutil's module globals or the MAVLINK20 environment variable. Other
SITL modules build messages through `dialect` and never import pymavlink themselves.

Signing (MAVLink 2, https://mavlink.io/en/guide/message_signing.html): outgoing packets are
signed by pymavlink's encoder, with a timestamp kept at least at the wall clock. Incoming
packets are checked here, not by pymavlink (`check_frame`, `ReplayGuard`): pymavlink records a
stream's timestamp before it has checked the signature, so one forged packet carrying a far
future timestamp would make the genuine stream look like a replay until that time.
"""

from __future__ import annotations

import hashlib
import hmac
import math
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as _ardupilotmega

dialect: Any = _ardupilotmega
"""The generated ardupilotmega MAVLink 2 module: message classes and enum constants."""

Message = Any
"""A decoded or to-be-sent pymavlink message object."""

# The MAVLink signing timestamp counts 10 us units since 2015-01-01T00:00:00Z.
_SIGNING_EPOCH_UNIX_S = 1420070400.0
_SIGNED_FLAG = 0x01
"""MAVLINK_IFLAG_SIGNED: the incompatibility flag of a signed MAVLink 2 packet."""
_SIGNATURE_BLOCK = 13
"""link id (1 byte), timestamp (6 bytes, little-endian), signature (6 bytes)."""
_V2_HEADER = 10
NEW_STREAM_WINDOW = 60 * 100_000
"""How much older than the newest timestamp known a stream never seen before may start (the
spec's one minute, in 10 us units): older, it is taken for traffic recorded and replayed."""

# What ArduPilot accepts unsigned or wrongly signed on a signed link (GCS_Signing.cpp): the
# radio modems' own status messages, which no radio can sign.
DEFAULT_UNSIGNED_ALLOWED: frozenset[int] = frozenset(
    {dialect.MAVLINK_MSG_ID_RADIO_STATUS, dialect.MAVLINK_MSG_ID_RADIO}
)

VEHICLE_KEY_FILE = "vehicle-{}.key"
"""Name of vehicle k's signing key file in a key directory (64 hex digits and a newline)."""

Refusal = Literal["unsigned", "bad_signature", "replayed"]
"""Why a packet was refused on a signed link: no signature; a signature not made with our key
(or a packet changed after signing); a valid signature on a timestamp already seen (not newer
than its stream's last, or a new stream over a minute old)."""
REFUSALS: tuple[Refusal, ...] = ("unsigned", "bad_signature", "replayed")

StreamKey = tuple[int, int, int]
"""(system id, component id, link id): one signed stream, whose timestamps must increase."""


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
class ReplayGuard:
    """The timestamps of the signed streams heard, for the spec's replay rules: on a known
    stream a timestamp must be greater than the last accepted; a new stream may start at most
    NEW_STREAM_WINDOW before the newest timestamp known (ours or any stream's). Only packets
    whose signature was valid are recorded, so nobody without the key can move a stream on."""

    last: dict[StreamKey, int] = field(default_factory=dict)
    newest: int = 0

    def admits(self, stream: StreamKey, timestamp: int, local: int) -> bool:
        last = self.last.get(stream)
        if last is not None:
            return timestamp > last
        return timestamp + NEW_STREAM_WINDOW >= max(local, self.newest)

    def record(self, stream: StreamKey, timestamp: int) -> None:
        self.last[stream] = timestamp
        self.newest = max(self.newest, timestamp)


def frame_signature(secret_key: bytes, frame: bytes) -> bytes:
    """The 6-byte signature of a signed frame: SHA-256 of key + everything before it."""
    return hashlib.sha256(secret_key + frame[:-6]).digest()[:6]


def _msg_id(frame: bytes) -> int | None:
    if len(frame) >= _V2_HEADER and frame[0] == 0xFD:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return None


Verdict = Literal["signed", "allowed", "unsigned", "bad_signature", "replayed"]
"""What signing made of one frame: "signed" (valid signature, new timestamp) and "allowed"
(of the unsigned-allowed messages) are accepted, the others are a `Refusal`."""


def check_frame(
    frame: bytes, signing: SigningConfig, guard: ReplayGuard, local_timestamp: int
) -> Verdict:
    """The verdict on one whole MAVLink frame on a link signed with `signing`; a "signed" one
    has its timestamp recorded in `guard`. Packets of `signing.unsigned_allowed` pass unsigned
    or wrongly signed ("allowed"), as the spec's accept-unsigned callback lets them."""
    refusal: Refusal
    signed = len(frame) >= _V2_HEADER + 2 + _SIGNATURE_BLOCK and frame[0] == 0xFD
    if not signed or not frame[2] & _SIGNED_FLAG:
        refusal = "unsigned"
    elif not hmac.compare_digest(frame_signature(signing.secret_key, frame), frame[-6:]):
        refusal = "bad_signature"
    else:
        block = frame[-_SIGNATURE_BLOCK:]
        stream = (frame[5], frame[6], block[0])
        timestamp = int.from_bytes(block[1:7], "little")
        if guard.admits(stream, timestamp, local_timestamp):
            guard.record(stream, timestamp)
            return "signed"
        refusal = "replayed"
    return "allowed" if _msg_id(frame) in signing.unsigned_allowed else refusal


@dataclass
class DecodeResult:
    """What one datagram held."""

    messages: list[Message] = field(default_factory=list)
    bad: int = 0
    """Packets that failed framing, CRC or payload decoding."""
    refused: Counter[str] = field(default_factory=Counter)
    """Well-formed packets refused by signing, by `Refusal`."""
    unknown: int = 0
    """Well-formed packets of a message id the dialect does not know."""

    @property
    def unsigned_rejected(self) -> int:
        """Packets refused because signing is on and their signature was missing, wrong or
        replayed."""
        return sum(self.refused.values())


class _Sink:
    """File-like target for pymavlink's `send`, keeping the last packed packet."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, data: bytes) -> None:
        self.data = bytes(data)


def _parser() -> Any:
    # No key on the parser: it only frames and checks CRCs; signatures are checked here.
    parser = dialect.MAVLink(None)
    parser.robust_parsing = True
    return parser


class MavCodec:
    """Encoder and decoder of one MAVLink 2 endpoint (one system id, one component id).

    With `signing`, every packet sent is signed, and every packet received must be signed with
    the same key on a timestamp newer than its stream's last (`check_frame`); the others are
    counted in `DecodeResult.refused` and dropped. Without it, anything well formed is taken,
    signed or not (a signed vehicle's telemetry reads as any other)."""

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
        self.replay_guard = ReplayGuard()
        self._stream_parser = _parser()
        if signing is not None:
            if wall_clock is None:
                raise ValueError("signing needs a wall clock for its timestamps")
            state = self._encoder.signing
            state.secret_key = signing.secret_key
            state.link_id = signing.link_id
            # From the wall clock, so a restarted endpoint goes on above what it sent before
            # (the spec's rule for systems with a clock, instead of a stored timestamp).
            state.timestamp = signing_timestamp(wall_clock())
            state.sign_outgoing = True

    @property
    def signing_enabled(self) -> bool:
        return self._signing is not None

    def _timestamp(self) -> int:
        """Our signing timestamp now: at least the wall clock's."""
        state = self._encoder.signing
        if self._wall_clock is not None:
            # pymavlink only adds 1 per message; keep up with the wall clock, or after a while
            # a newly joining peer would reject our stream as more than a minute old. We never
            # adopt a peer's (newer) timestamps, as the spec allows: one running ahead of the
            # clock would leave us, restarted, below our own last stream until it caught up.
            state.timestamp = max(state.timestamp, signing_timestamp(self._wall_clock()))
        return int(state.timestamp)

    def encode(self, msg: Message) -> bytes:
        """Pack a message with this endpoint's ids, sequence number and signature."""
        self._timestamp()
        self._encoder.send(msg)
        return self._sink.data

    def check(self, frame: bytes) -> Refusal | None:
        """Why one whole frame is refused by this endpoint's signing (None: accepted, or no
        signing); a frame accepted moves its stream's timestamp on."""
        verdict = self._verdict(frame)
        return verdict if verdict in REFUSALS else None

    def _verdict(self, frame: bytes) -> Verdict | None:
        if self._signing is None:
            return None
        return check_frame(frame, self._signing, self.replay_guard, self._timestamp())

    def decode(self, datagram: bytes) -> DecodeResult:
        """Decode every packet of one datagram; never raises on malformed input."""
        # A fresh parser per datagram: a truncated packet cannot poison the next datagram.
        return self._decode(_parser(), datagram)

    def feed(self, data: bytes) -> DecodeResult:
        """Decode what a byte stream (TCP, serial) delivered; a packet split across reads is
        completed by the next. Never raises on malformed input."""
        return self._decode(self._stream_parser, data)

    def _decode(self, parser: Any, data: bytes) -> DecodeResult:
        result = DecodeResult()
        try:
            decoded = parser.parse_buffer(data) or []
        except Exception:  # pymavlink can raise beyond MAVError on hostile bytes
            result.bad += 1
            if parser is self._stream_parser:
                self._stream_parser = _parser()  # resynchronise on what comes next
            return result
        for msg in decoded:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                result.bad += 1
                continue
            frame = bytes(msg.get_msgbuf())
            verdict = self._verdict(frame)
            if verdict in REFUSALS:
                result.refused[verdict] += 1
            elif kind.startswith("UNKNOWN"):
                result.unknown += 1
            else:
                if verdict == "signed":
                    msg._signed = True  # verified here, not by pymavlink (see the module)
                    msg._link_id = frame[-_SIGNATURE_BLOCK]
                result.messages.append(msg)
        return result


class RefusalLog:
    """Signing refusals counted, and told at most once per `every_s` (a flood of forged
    packets must not flood the log too)."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_s = every_s
        self.total: Counter[str] = Counter()
        self._pending: Counter[str] = Counter()
        self._told_at = -math.inf

    def add(self, refused: Counter[str]) -> None:
        self.total.update(refused)
        self._pending.update(refused)

    def due(self, now: float) -> Counter[str] | None:
        """The refusals not yet told, if it is time to tell them (and then forgets them)."""
        if not self._pending or now - self._told_at < self.every_s:
            return None
        self._told_at = now
        out, self._pending = self._pending, Counter()
        return out


def describe_refusals(refused: Counter[str]) -> str:
    """'3 unsigned, 1 bad_signature, 0 replayed'."""
    return ", ".join(f"{refused.get(r, 0)} {r}" for r in REFUSALS)


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte key a passphrase stands for (SHA-256, as MAVProxy's `signing setup`)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def _hex_key(text: str) -> bytes | None:
    stripped = text.strip()
    if len(stripped) != 64:
        return None
    try:
        return bytes.fromhex(stripped)
    except ValueError:
        return None


def parse_key(text: str) -> bytes:
    """A signing key from 64 hex digits, or else from a passphrase."""
    key = _hex_key(text)
    if key is not None:
        return key
    stripped = text.strip()
    if not stripped:
        raise ValueError("signing key must not be empty")
    return passphrase_key(stripped)


def read_key_file(path: Path) -> bytes:
    """A signing key file: its first line that is not blank or a '#' comment, 64 hex digits
    (as `swarm-gcs certs --mavlink-keys` writes) or else a passphrase (MAVProxy's)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read signing key file {path}: {exc}") from exc
    for line in text.splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            return parse_key(line)
    raise ValueError(f"signing key file {path} holds no key")


def key_from_arg(value: str) -> bytes:
    """A key given on a command line: 64 hex digits, or the path of a key file. Nothing else,
    so a mistyped file name is an error rather than a passphrase nobody else knows."""
    key = _hex_key(value)
    if key is not None:
        return key
    path = Path(value)
    if not path.is_file():
        # Not echoed: a mistyped key is still most of a secret.
        raise ValueError("the key is neither 64 hex digits nor the path of a key file")
    return read_key_file(path)


def message_ids(names: Iterable[str]) -> list[int]:
    """MAVLink message ids of the given message names (e.g. 'ATTITUDE')."""
    return [int(getattr(dialect, f"MAVLINK_MSG_ID_{name}")) for name in names]
