"""A bus member for tests across the network lab, run inside a lab host:

    python -m tests.support.bus_probe --id 1 --seconds 8 [--zenoh-* ...] [--spoof 5]
                                      [--last-seconds 10] [--count-after 5]

For `--seconds` it publishes its own state every 50 ms (and, with `--spoof K`, a well-formed
state of agent K on agent K's key, as a captured vehicle would try), takes every state the bus
lets in, and at the end prints one JSON line: {"heard": {id: count}, "rejected": {...},
"heard_last": [the ids heard in the last `--last-seconds`], "max_gap_s": {id: the longest
wait between two of its states}, "first_s": {id: when it was first heard, from the start}};
with `--count-after S`, states taken in the first S seconds count for none of these.
It ends by itself; a bus that cannot be opened prints {"error": ...} and exits 3."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter

from agent.bus import Bus, BusConfigError, add_bus_flags, settings_from_args, wire
from tests.support.bus import SWARM, state

PUBLISH_EVERY_S = 0.05


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--id", type=int, required=True)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--spoof", type=int, default=None, metavar="K")
    parser.add_argument("--last-seconds", type=float, default=1.0, metavar="S")
    parser.add_argument("--count-after", type=float, default=0.0, metavar="S")
    add_bus_flags(parser)
    args = parser.parse_args(argv)
    heard: Counter[int] = Counter()
    last_heard: dict[int, float] = {}
    max_gap: dict[int, float] = {}
    first: dict[int, float] = {}
    try:
        bus = Bus(settings_from_args(args), SWARM, args.id, time.monotonic, forget_after_s=5.0)
    except BusConfigError as exc:
        print(json.dumps({"error": str(exc)}), flush=True)
        return 3
    with bus:
        began = time.monotonic()
        seq = 0
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            seq += 1
            bus.publish_state(state(args.id, seq))
            if args.spoof is not None:
                spoofed = wire.encode_state(state(args.spoof, seq))
                bus.put_raw(wire.state_key(SWARM, args.spoof), spoofed)
            time.sleep(PUBLISH_EVERY_S)
            for msg, _ in bus.take_states():
                now = time.monotonic()
                if now - began < args.count_after:
                    continue
                heard[msg.id] += 1
                if msg.id in last_heard:
                    max_gap[msg.id] = max(max_gap.get(msg.id, 0.0), now - last_heard[msg.id])
                first.setdefault(msg.id, now - began)
                last_heard[msg.id] = now
        rejected = dict(bus.rejected())
    recent = sorted(k for k, t in last_heard.items() if end - t <= args.last_seconds)
    out = {"heard": {str(k): v for k, v in heard.items()}, "rejected": rejected}
    gaps = {str(k): round(v, 3) for k, v in max_gap.items()}
    firsts = {str(k): round(v, 3) for k, v in first.items()}
    print(json.dumps({**out, "heard_last": recent, "max_gap_s": gaps, "first_s": firsts}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
