"""Admission of bus payloads, pure apart from an injected clock: `StateFilter` refuses and counts
garbage, replays, out-of-order or jumping sequence numbers, key/payload id mismatches and anyone
claiming the receiver's own id; `RateLimitedWarner` keeps a flood out of the log."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

from agent.bus import wire


class RateLimitedWarner:
    """At most one warning per reason per `interval_s` (on the injected clock), with the number
    suppressed since the last one."""

    def __init__(
        self, logger: logging.Logger, clock: Callable[[], float], interval_s: float = 5.0
    ) -> None:
        self.logger, self.clock, self.interval_s = logger, clock, interval_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def warn(self, reason: str, detail: str) -> bool:
        now = self.clock()
        last = self._last.get(reason)
        if last is not None and now - last < self.interval_s:
            self._suppressed[reason] += 1
            return False
        self._last[reason] = now
        suppressed = self._suppressed.pop(reason, 0)
        more = f" (+{suppressed} more since last warning)" if suppressed else ""
        self.logger.warning("bus: rejected %s: %s%s", reason, detail[:200], more)
        return True


class StateFilter:
    """Admission of peers' state payloads. Pure apart from the injected clock (seconds).

    A sequence number must exceed the last accepted one from that id, by at most
    `max_seq_jump` (so one forged huge number cannot lock the real sender out as "replays");
    a peer silent for `forget_after_s` may start again from any number (an agent restarted).
    """

    def __init__(
        self,
        own_id: int,
        clock: Callable[[], float],
        forget_after_s: float,
        warner: RateLimitedWarner | None = None,
        max_seq_jump: int = 1000,
    ) -> None:
        self.own_id = own_id
        self.max_seq_jump = max_seq_jump
        self.clock = clock
        self.forget_after_s = forget_after_s
        self.warner = warner
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self._last: dict[int, tuple[int, float]] = {}

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        if self.warner is not None:
            self.warner.warn(reason, detail)

    def admit(self, key: str, payload: bytes) -> wire.StateMessage | None:
        """The state if accepted, else None (counted under its reason)."""
        try:
            state = wire.decode_state(payload)
        except wire.WireError as exc:
            self._reject(exc.reason, f"{key}: {exc}")
            return None
        if state.id == self.own_id:
            self._reject("spoofed_own_id", f"{key}: claims this agent's id {state.id}")
            return None
        if wire.agent_id_of_state_key(key) != state.id:
            self._reject("key_mismatch", f"{key}: carries id {state.id}")
            return None
        now = self.clock()
        last = self._last.get(state.id)
        if last is not None and now - last[1] < self.forget_after_s:
            if state.seq <= last[0]:
                self._reject("replay", f"id {state.id}: seq {state.seq} after {last[0]}")
                return None
            if state.seq - last[0] > self.max_seq_jump:
                self._reject("seq_jump", f"id {state.id}: seq {state.seq} after {last[0]}")
                return None
        self._last[state.id] = (state.seq, now)
        self.accepted += 1
        return state
