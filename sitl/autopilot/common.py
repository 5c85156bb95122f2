"""What every part of a simulated autopilot uses: the replies to one message, COMMAND_ACK
results, STATUSTEXT."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from agent.mavlink.codec import Message, dialect
from sitl.dynamics import Snapshot

ACCEPTED = dialect.MAV_RESULT_ACCEPTED
DENIED = dialect.MAV_RESULT_DENIED
UNSUPPORTED = dialect.MAV_RESULT_UNSUPPORTED
FAILED = dialect.MAV_RESULT_FAILED
TEMPORARILY_REJECTED = dialect.MAV_RESULT_TEMPORARILY_REJECTED


@dataclass
class Outbox:
    """Replies to one message: to its sender only, or to every client."""

    to_sender: list[Message] = field(default_factory=list)
    to_all: list[Message] = field(default_factory=list)


Handler = Callable[[Message, Snapshot, float, Outbox], None]
"""A vehicle's (bound) handler of one message type: message, snapshot, now_s, replies."""


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def statustext(severity: int, text: str) -> Message:
    return dialect.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"))
