"""Helpers for tests on the Zenoh swarm bus: a swarm name, a ready-made state message and
waits with deadlines."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

from agent.bus import Bus, wire

__all__ = ["SWARM", "exchange", "state", "wait_until"]

SWARM = "bustest"


def state(agent_id: int, seq: int, **changes: object) -> wire.StateMessage:
    base = wire.StateMessage(
        id=agent_id, seq=seq, time_boot_ms=1000 + seq, x=10.0 * agent_id, y=5.0, lat_deg=40.0,
        lon_deg=14.0, alt_m=20.0, speed=5.0, heading=0.5, vx=4.4, vy=2.4, status="guiding",
    )  # fmt: skip
    return replace(base, **changes)  # type: ignore[arg-type]


def wait_until(condition: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met before the deadline")
        time.sleep(0.01)


def exchange(sender: Bus, receiver: Bus, msg: wire.StateMessage) -> list[wire.StateMessage]:
    """Publish until the receiver hears something (the link may still be coming up)."""
    got: list[wire.StateMessage] = []

    def heard() -> bool:
        got.extend(s for s, _ in receiver.take_states())
        return bool(got)

    deadline = time.monotonic() + 10.0
    while not heard():
        assert time.monotonic() < deadline, "no state crossed the bus"
        sender.publish_state(replace(msg, seq=msg.seq + len(got)))
        msg = replace(msg, seq=msg.seq + 1)
        time.sleep(0.02)
    return got
