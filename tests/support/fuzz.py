"""Seeded mutation fuzzing of the bus wire and of MAVLink (issue 14, deliverable 4), shared by
`tests/test_fuzz.py` and `benchmarks/bench_fuzz.py`.

Mutators: from a corpus of real payloads (captured, or made by the real encoders), mutant `i`
of campaign `seed` is `bus_mutant(corpus, kind, seed, i)` or `mavlink_mutant(corpus, seed, i)`:
deterministic (its own `random.Random` seeded from (seed, i)), so any mutant a campaign reports
can be made again alone. Bus: bit flips, byte replacement, truncation, extension, splices of
other kinds, struct-aware field extremes and bad counts for the binary state and diag, and
JSON-aware hostile values, wrong types, missing and unknown fields and versions for the mission,
command and vehicle. MAVLink: the same byte mutations (so a wrong CRC), payload and field
mutations with the CRC made right again (so the parser's semantic checks are reached), bad
length fields, wrong target and source ids, wrong message ids, replays and duplicated
sequences, signature garbage, MAVLink 1 reframing, several packets in one datagram, and
`hostile.hostile_message`'s well-formed hostile messages.

Oracles: `bus_verdict` says what the real decoder (and the message's consumer in the agent or
the GCS) made of a bus mutant, checking an accepted message against the schema's bounds with
code of its own (`bus_problems`), not the decoder's. `VehicleShadow` feeds MAVLink mutants to
the SITL's fleet core in process (the code `sitl-fleet` runs) and `LinkShadow` to the agent's
`MavlinkLink` on a loopback socket, each comparing the target's state before and after every
packet: a change by a packet not validly signed, or not addressed to it, is a wrong acceptance.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import random
import re
import socket
import struct
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, Literal, get_args

import numpy as np

from agent import frames
from agent.bus import wire
from agent.guidance.params import ConfigError
from agent.mavlink.codec import MavCodec, Message, SigningConfig, dialect
from agent.mavlink.link import MavlinkLink
from agent.mavlink.messages import (
    AGENT_COMPONENT_ID,
    command_long,
    companion_heartbeat,
    gcs_heartbeat,
    position_hold_setpoint,
    velocity_setpoint,
)
from agent.mission import MissionSpec
from gcs.live.monitor import DiagLog, diag_values
from tests.support.fleet_sim import Sim
from tests.support.hostile import hostile_message

__all__ = [
    "BUS_KINDS",
    "BusKind",
    "LinkShadow",
    "Mutant",
    "VehicleShadow",
    "agent_commands",
    "bus_corpus",
    "bus_mutant",
    "bus_problems",
    "bus_verdict",
    "decode_bus",
    "mavlink_mutant",
    "unsigned",
]

BusKind = Literal["state", "diag", "vehicle", "mission", "command"]
BUS_KINDS: Final[tuple[BusKind, ...]] = get_args(BusKind)
Outcome = Literal["refused", "identical", "valid", "malformed", "crash"]
"""What a decoder made of a bus mutant: refused (WireError, its reason counted); decoded to a
message equal to the one it was made from (a replay, or a mutation of nothing that counts);
decoded to another well-formed message (a spoof a decoder cannot tell: authentication's job);
decoded to a message out of the schema's bounds (a bug); or raised something else (a bug)."""


@dataclass(frozen=True)
class Mutant:
    index: int
    """Its number in the campaign: with the seed, all it takes to make it again."""
    kind: str
    """The bus kind it is sent as, or "mavlink"."""
    origin: int
    """The corpus entry it was made from."""
    mutator: str
    data: bytes


def _rng(seed: int, index: int, domain: str) -> random.Random:
    # A string seed is hashed by Random itself (SHA-512): the same on every run and platform.
    return random.Random(f"{domain}:{seed}:{index}")


# --- generic byte mutators ---------------------------------------------------------------------

_INTERESTING_BYTES: Final = (0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0x7B, 0x22, 0xA5, 0xA6, 0xFD)

ByteMutator = Callable[[random.Random, bytes, Sequence[bytes]], bytes]


def _bit_flip(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    out = bytearray(data)
    for _ in range(rng.choice((1, 1, 1, 2, 3, 8))):
        if out:
            out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def _byte_replace(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        if out:
            value = rng.choice(_INTERESTING_BYTES) if rng.random() < 0.5 else rng.randrange(256)
            out[rng.randrange(len(out))] = value
    return bytes(out)


def _truncate(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    return data[: rng.randrange(len(data))] if data else data


def _extend(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    tail = (
        rng.randbytes(rng.randint(1, 64))
        if rng.random() < 0.5
        else data[rng.randrange(max(len(data), 1)) :]
    )
    return data + tail


def _insert_delete(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    at = rng.randrange(len(data) + 1)
    if rng.random() < 0.5:
        return data[:at] + rng.randbytes(rng.randint(1, 8)) + data[at:]
    return data[:at] + data[at + rng.randint(1, 8) :]


def _splice(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    other = rng.choice(pool) if pool else data
    return data[: rng.randrange(len(data) + 1)] + other[rng.randrange(len(other) + 1) :]


def _other_kind(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    """A whole payload of another kind (or the same), sent where this one goes."""
    return rng.choice(pool) if pool else data


def _random_bytes(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    return rng.randbytes(rng.choice((0, 1, 2, 8, 48, 49, 50, 200, 1500)))


def _oversize(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    """Now and then a payload beyond every size limit (the bus's 64 KiB; cut to 9000 bytes for
    MAVLink: beyond the fleet's 4096-byte reads), the original repeated; else it twice."""
    if rng.random() < 0.1:
        return (data or b"\0") * (70_000 // max(len(data), 1) + 1)
    return data * 2


BYTE_MUTATORS: Final[dict[str, ByteMutator]] = {
    "bit_flip": _bit_flip,
    "byte_replace": _byte_replace,
    "truncate": _truncate,
    "extend": _extend,
    "insert_delete": _insert_delete,
    "splice": _splice,
    "other_kind": _other_kind,
    "random_bytes": _random_bytes,
    "oversize": _oversize,
}

# --- binary bus payloads: fields by layout -----------------------------------------------------

_INT_EXTREMES: Final = {
    "B": (0, 1, 0x7F, 0x80, 0xFE, 0xFF),
    "H": (0, 1, 0x7FFF, 0x8000, 63999, 64000, 0xFFFF),
    "h": (-32768, -32767, -1, 0, 1, 32767),
    "I": (0, 1, 2**31 - 1, 2**31, 2**32 - 1),
    "i": (-(2**31), -(2**31) + 1, -1, 0, 1, 2**31 - 1),
}
_FLOAT_EXTREMES: Final = (
    math.nan, -math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 1000.0, 1000.5, -1001.0,
)  # fmt: skip
_SCHEMA_EDGES: Final = {
    # one step beyond what the schema allows, in wire units: the decoder's range checks
    "id": (0, 251, 255), "status": (len(get_args(wire.AgentStatus)), 0xFF),
    "flags": (0x02, 0x80, 0xFF), "x": (100_000_001, -100_000_001), "y": (100_000_001,),
    "lat": (900_000_001, -900_000_001), "lon": (1_800_000_001, -1_800_000_001),
    "alt": (100_000_001, -100_000_001), "speed": (20_001,), "vx": (20_001, -20_001),
    "vy": (-20_001,), "heading": (-32768, 32767), "tick_us": (4_000_000_001,),
    "solve_us": (4_000_000_001,), "solver": (len(wire.SOLVER_STATUSES), 0xFF),
    "sp": (20_001, -20_001),
}  # fmt: skip

Field = tuple[str, int, str]
"""(name, offset, struct code) of one field of a payload."""


def _struct_fields(layout: struct.Struct, names: Sequence[str], base: int) -> list[Field]:
    codes = [
        c for n, c in re.findall(r"(\d*)([a-zA-Z])", layout.format[1:]) for _ in range(int(n or 1))
    ]
    out, offset = [], base
    for name, code in zip(names, codes, strict=True):
        out.append((name, offset, code))
        offset += struct.calcsize("<" + code)
    return out


_STATE_NAMES: Final = tuple(wire.STATE_FIELDS[:16]) + ("mode",) * 4
_HEAD_NAMES: Final = ("tag", "version", "id", "ticks", "interval", "overrides", "slack",
                      "fallback", "inaccurate", "points", "reasons")  # fmt: skip
_TICK_NAMES: Final = ("boot_ms", "seq", "status", "flags", "solver", "active", "tick_us",
                      "solve_us", "missed", "u", "u", "sp", "sp", "neighbours")  # fmt: skip


def _diag_fields(data: bytes) -> list[Field]:
    """The fields of a well-formed diag payload, walked as the decoder walks it (the counts
    included: a bad count is the mutation)."""
    head = wire.DIAG_HEAD
    if len(data) < head.size:
        return []
    fields = _struct_fields(head, _HEAD_NAMES, 0)
    _, _, _, ticks, _, _, _, _, _, points, reasons = head.unpack_from(data)
    offset = head.size
    for _ in range(points):
        fields += [("point", offset, "i"), ("point", offset + 4, "i")]
        offset += 8
    for _ in range(reasons):
        if offset >= len(data):
            return fields
        fields.append(("reason_len", offset, "B"))
        offset += 1 + data[offset]
        fields.append(("reason_count", offset, "I"))
        offset += 4
    for _ in range(ticks):
        if offset + wire.DIAG_TICK.size > len(data):
            return fields
        fields += _struct_fields(wire.DIAG_TICK, _TICK_NAMES, offset)
        offset += wire.DIAG_TICK.size
        k = data[offset - 1]
        fields += [("neighbour", offset + j, "B") for j in range(k)]
        offset += k
    return fields


def _binary_fields(data: bytes) -> list[Field]:
    if data[:1] == bytes((wire.STATE_TAG,)) and len(data) == wire.STATE_SIZE:
        return _struct_fields(wire.STATE_STRUCT, _STATE_NAMES, 0)
    if data[:1] == bytes((wire.DIAG_TAG,)):
        return _diag_fields(data)
    return []


def _put(data: bytes, offset: int, code: str, value: float) -> bytes:
    out = bytearray(data)
    fmt = "<" + code
    if offset + struct.calcsize(fmt) > len(out):
        return data
    if code in "fd":
        struct.pack_into(fmt, out, offset, value)
    else:  # any integer, as its bit pattern (a negative into an unsigned field, say)
        size = struct.calcsize(fmt)
        out[offset : offset + size] = (int(value) % (1 << (8 * size))).to_bytes(size, "little")
    return bytes(out)


def _field_extreme(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    """One field of a binary payload set to an extreme of its type or one step beyond the
    schema's range; or a count (ticks, points, reasons, neighbours) made wrong."""
    fields = _binary_fields(data)
    if not fields:
        return _byte_replace(rng, data, pool)
    name, offset, code = rng.choice(fields)
    if code == "f":
        value: float = rng.choice(_FLOAT_EXTREMES)
    elif name in _SCHEMA_EDGES and rng.random() < 0.6:
        value = rng.choice(_SCHEMA_EDGES[name])
    else:
        value = rng.choice(_INT_EXTREMES[code])
    return _put(data, offset, code, value)


def _seq_replay(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    """The sequence number (state; a diag's first tick) replayed, repeated, or far ahead."""
    fields = [f for f in _binary_fields(data) if f[0] == "seq"]
    if not fields:
        return data
    _, offset, code = fields[0]
    (seq,) = struct.unpack_from("<I", data, offset)
    return _put(data, offset, code, rng.choice((seq, seq - 1, seq + 1, seq + 1000, seq + 1001,
                                                0, 2**32 - 1)))  # fmt: skip


def _wrong_id(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    if len(data) < 3:
        return data
    out = bytearray(data)
    out[2] = rng.choice((1, 2, 3, 4, 7, 250, 0, 251, 255))
    return bytes(out)


def _tag_version(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    out = bytearray(data[:2].ljust(2, b"\0") + data[2:])
    out[rng.randrange(2)] = rng.choice((0x00, 0x03, 0x05, 0x7B, 0xA5, 0xA6, 0xA7, 0xFF))
    return bytes(out)


BINARY_MUTATORS: Final[dict[str, ByteMutator]] = {
    "field_extreme": _field_extreme,
    "seq_replay": _seq_replay,
    "wrong_id": _wrong_id,
    "tag_version": _tag_version,
}

# --- JSON bus payloads -------------------------------------------------------------------------


@dataclass(frozen=True)
class _Raw:
    """JSON text emitted as is (NaN, 1e400, a 400-digit integer: what json.dumps will not)."""

    text: str


def _emit(value: Any) -> str:
    if isinstance(value, _Raw):
        return value.text
    if isinstance(value, dict):
        return "{" + ",".join(f"{json.dumps(str(k))}:{_emit(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_emit(v) for v in value) + "]"
    return json.dumps(value, allow_nan=True)


_HOSTILE_JSON: Final[tuple[Any, ...]] = (
    _Raw("NaN"), _Raw("Infinity"), _Raw("-Infinity"), _Raw("1e400"), _Raw("-1e400"),
    _Raw("1e-400"), _Raw("1" + "0" * 400), _Raw("-" + "9" * 30), _Raw("9" * 5000), 1e308,
    -1e308, 2**53 + 1, 2**64, -(2**63) - 1, -1, 0, 1, 5e-324, 0.5, -0.0, True, False, None,
    "", "x" * 300, "\u0000\u202e\ud7ff", "go", "hold", "abort", "GO", "go ", [], {}, [1, 2],
    [[1, 2, 3]] * 3, {"a": 1}, _Raw("[" * 300 + "]" * 300), _Raw('{"a":' * 200 + "1" + "}" * 200),
)  # fmt: skip
_VERSIONS: Final[tuple[Any, ...]] = (3, 5, 0, -4, "4", 4.0, True, None, _Raw("4e0"), 2**40)


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path (keys and indices) to a value of the document, containers included."""
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def _set(doc: Any, path: tuple[Any, ...], value: Any) -> None:
    for step in path[:-1]:
        doc = doc[step]
    doc[path[-1]] = value


def _json_doc(data: bytes) -> Any:
    try:
        return json.loads(data)
    except ValueError:
        return None


def _json_mutation(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    """A JSON-aware mutation: a hostile value, a wrong type, a missing or unknown field, a
    duplicated key, another version or kind, deep nesting."""
    doc = _json_doc(data)
    if not isinstance(doc, dict) or not doc:
        return _byte_replace(rng, data, pool)
    doc = copy.deepcopy(doc)
    paths = _paths(doc)
    how = rng.randrange(7)
    if how <= 1:  # a hostile value anywhere (twice as often as the rest)
        _set(doc, rng.choice(paths), rng.choice(_HOSTILE_JSON))
    elif how == 2:
        path = rng.choice(paths)
        parent: Any = doc
        for step in path[:-1]:
            parent = parent[step]
        del parent[path[-1]]
    elif how == 3:
        doc[rng.choice(("extra", "V", "kind ", "id", "target"))] = rng.choice(_HOSTILE_JSON)
    elif how == 4:
        doc["v"] = rng.choice(_VERSIONS)
    elif how == 5:
        doc["kind"] = rng.choice((*BUS_KINDS, "", None, 4, "Mission"))
    else:  # a key twice: which one a parser keeps is its own business, but it must be checked
        key = rng.choice(list(doc))
        text = _emit(doc)
        dup = f"{json.dumps(key)}:{_emit(rng.choice(_HOSTILE_JSON))},"
        return ("{" + dup + text[1:]).encode("utf-8", "surrogatepass")
    return _emit(doc).encode("utf-8", "surrogatepass")


def _json_number(rng: random.Random, data: bytes, pool: Sequence[bytes]) -> bytes:
    """One number of the JSON text rewritten in place (a digit, its sign, a huge exponent)."""
    text = data.decode("utf-8", "replace")
    spans = [m.span() for m in re.finditer(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", text)]
    if not spans:
        return _byte_replace(rng, data, pool)
    a, b = rng.choice(spans)
    new = rng.choice(("-1", "0", "1e999", "-0", "4294967296", "1" * 30, text[a:b] + "0",
                      "9e307", "251", "255", "1.0000000000000002"))  # fmt: skip
    return (text[:a] + new + text[b:]).encode()


JSON_MUTATORS: Final[dict[str, ByteMutator]] = {
    "json_value": _json_mutation,
    "json_number": _json_number,
}

_BINARY_KINDS: Final = frozenset({"state", "diag"})


def bus_mutant(
    corpus: Mapping[str, Sequence[bytes]], kind: BusKind, seed: int, index: int
) -> Mutant:
    """Mutant `index` of `seed` for the bus `kind`, made from one of corpus[kind] (every kind's
    payloads are the pool splices and wrong kinds draw from)."""
    rng = _rng(seed, index, "bus:" + kind)
    own = corpus[kind]
    origin = rng.randrange(len(own))
    special = BINARY_MUTATORS if kind in _BINARY_KINDS else JSON_MUTATORS
    # Half the mutants use the kind's own structure: they get past the framing to the checks.
    table = special if rng.random() < 0.5 else BYTE_MUTATORS
    name = rng.choice(sorted(table))
    pool = [p for payloads in corpus.values() for p in payloads]
    data = table[name](rng, own[origin], pool)
    if rng.random() < 0.15:  # and now and then two mutations on top of each other
        second = rng.choice(sorted(BYTE_MUTATORS))
        data, name = BYTE_MUTATORS[second](rng, data, pool), f"{name}+{second}"
    return Mutant(index, kind, origin, name, data[: wire.MAX_PAYLOAD_BYTES + 16])  # "too_large"


# --- bus oracles -------------------------------------------------------------------------------

_DECODERS: Final[dict[str, Callable[[bytes], Any]]] = {
    "state": wire.decode_state,
    "diag": wire.decode_diags,
    "vehicle": wire.decode_vehicle,
    "mission": wire.decode_mission,
    "command": wire.decode_command,
}
_MODE = re.compile(r"[A-Z0-9_.?]{1,12}")
_REASON = re.compile(r"[a-z0-9_]{1,40}")
_PARAM = re.compile(r"[A-Z0-9_]{1,16}")
_FLOAT_INT = 2**53
"""The largest integer magnitude a JSON number may carry (float64 holds those exactly)."""


def decode_bus(kind: str, payload: bytes) -> Any:
    """The real decoder of `kind`: a message (a tuple of ticks for a diag), or WireError."""
    return _DECODERS[kind](payload)


class _Check:
    """Collects what is wrong with one decoded message."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def real(self, name: str, value: Any, low: float, high: float) -> None:
        if type(value) is not float:
            self.problems.append(f"{name} is {type(value).__name__}, not float")
        elif not (math.isfinite(value) and low <= value <= high):
            self.problems.append(f"{name} = {value!r} outside [{low}, {high}]")

    def integer(self, name: str, value: Any, low: int, high: int) -> None:
        if type(value) is not int or not low <= value <= high:
            self.problems.append(f"{name} = {value!r} not an integer in [{low}, {high}]")

    def flag(self, name: str, value: Any) -> None:
        if type(value) is not bool:
            self.problems.append(f"{name} = {value!r} not a bool")

    def member(self, name: str, value: Any, options: Sequence[Any]) -> None:
        if value not in options:
            self.problems.append(f"{name} = {value!r} not one of the schema's")

    def text(self, name: str, value: Any, pattern: re.Pattern[str] | None, longest: int) -> None:
        if not isinstance(value, str) or len(value) > longest:
            self.problems.append(f"{name} not a string of at most {longest}")
        elif pattern is not None and not pattern.fullmatch(value):
            self.problems.append(f"{name} = {value[:40]!r} not of {pattern.pattern}")

    def json_value(self, name: str, value: Any) -> None:
        """A free-form JSON value (mission params): numbers finite, integers a float holds
        exactly (walked without recursion: the nesting is the sender's)."""
        stack = [(name, value)]
        while stack:
            where, v = stack.pop()
            if isinstance(v, bool) or v is None or isinstance(v, str):
                continue
            if isinstance(v, float):
                if not math.isfinite(v):
                    self.problems.append(f"{where} = {v!r} not finite")
            elif isinstance(v, int):
                if abs(v) > _FLOAT_INT:
                    self.problems.append(f"{where} = an integer of {len(str(v))} digits")
            elif isinstance(v, list):
                stack += [(where, x) for x in v]
            elif isinstance(v, dict):
                stack += [(f"{where}.{k}", x) for k, x in v.items()]
            else:
                self.problems.append(f"{where} of type {type(v).__name__}")


def _state_problems(m: wire.StateMessage, c: _Check) -> None:
    c.integer("id", m.id, wire.MIN_AGENT_ID, wire.MAX_AGENT_ID)
    c.integer("seq", m.seq, 0, wire.MAX_SEQ)
    c.integer("time_boot_ms", m.time_boot_ms, 0, wire.MAX_TIME_BOOT_MS)
    for name in ("x", "y"):
        c.real(name, getattr(m, name), -wire.MAX_ABS_COORD_M, wire.MAX_ABS_COORD_M)
    c.real("lat", m.lat_deg, -90.0, 90.0)
    c.real("lon", m.lon_deg, -180.0, 180.0)
    c.real("alt", m.alt_m, -wire.MAX_ALT_M, wire.MAX_ALT_M)
    c.real("speed", m.speed, 0.0, wire.MAX_SPEED_MPS)
    c.real("heading", m.heading, -math.pi - 1e-9, math.pi + 1e-9)
    c.real("vx", m.vx, -wire.MAX_SPEED_MPS, wire.MAX_SPEED_MPS)
    c.real("vy", m.vy, -wire.MAX_SPEED_MPS, wire.MAX_SPEED_MPS)
    c.member("status", m.status, get_args(wire.AgentStatus))
    c.text("mode", m.mode, _MODE, wire.MODE_CHARS)
    c.flag("armed", m.armed)


def _diag_problems(ticks: tuple[wire.DiagMessage, ...], c: _Check) -> None:
    if not 1 <= len(ticks) <= wire.MAX_DIAG_TICKS:
        c.problems.append(f"{len(ticks)} ticks")
    for d in ticks:
        c.integer("id", d.id, wire.MIN_AGENT_ID, wire.MAX_AGENT_ID)
        c.integer("seq", d.seq, 0, wire.MAX_SEQ)
        c.integer("time_boot_ms", d.time_boot_ms, 0, wire.MAX_TIME_BOOT_MS)
        c.member("status", d.status, get_args(wire.AgentStatus))
        c.real("tick_ms", d.tick_ms, 0.0, wire.MAX_DIAG_MS)
        c.real("solver_ms", d.solver_ms, 0.0, wire.MAX_DIAG_MS)
        c.member("solver_status", d.solver_status, wire.SOLVER_STATUSES)
        for name in ("slack_used", "fallback", "overridden"):
            c.flag(name, getattr(d, name))
        c.integer("active_constraints", d.active_constraints, 0, 255)
        if len(d.visible_neighbours) > wire.MAX_AGENT_ID:
            c.problems.append("too many neighbours")
        for k in d.visible_neighbours:
            c.integer("neighbour", k, wire.MIN_AGENT_ID, wire.MAX_AGENT_ID)
        if len(d.predicted) > wire.MAX_PREDICTED:
            c.problems.append("too many predicted points")
        for px, py in d.predicted:
            c.real("predicted", px, -wire.MAX_ABS_COORD_M, wire.MAX_ABS_COORD_M)
            c.real("predicted", py, -wire.MAX_ABS_COORD_M, wire.MAX_ABS_COORD_M)
        for name in ("missed_deadlines", "safety_overrides", "slack_ticks", "fallback_ticks",
                     "inaccurate_ticks"):  # fmt: skip
            c.integer(name, getattr(d, name), 0, wire.MAX_SEQ)
        c.integer("interval_ms", d.interval_ms, 0, 0xFFFF)
        if len(d.rejected) > 64:
            c.problems.append("too many refusal reasons")
        for reason, count in d.rejected.items():
            c.text("reason", reason, _REASON, 40)
            c.integer("rejected", count, 0, wire.MAX_SEQ)
        for u in d.command:
            c.real("command", u, -wire.MAX_INPUT, wire.MAX_INPUT)
        for v in d.setpoint:
            c.real("setpoint", v, -wire.MAX_SPEED_MPS, wire.MAX_SPEED_MPS)


def _vehicle_problems(m: wire.VehicleMessage, c: _Check) -> None:
    c.integer("id", m.id, wire.MIN_AGENT_ID, wire.MAX_AGENT_ID)
    c.text("source", m.source, None, 64)
    if len(m.read) > 16:
        c.problems.append("too many parameters read")
    for name, value in m.read.items():
        c.text("read", name, _PARAM, 16)
        c.real("read", value, -1e9, 1e9)
    c.real("accel", m.accel_max_mps2, 1e-3, 1e3)
    c.real("jerk", m.jerk_max_mps3, 1e-3, 1e4)
    c.real("lean", m.lean_max_deg, 1e-3, 90.0)
    c.real("speed", m.speed_max_mps, 1e-3, wire.MAX_SPEED_MPS)
    c.real("lag", m.lag_s, 0.0, 60.0)


def _mission_problems(m: wire.MissionMessage, c: _Check) -> None:
    c.text("mission_id", m.mission_id, None, 64)
    for v in m.target:
        c.real("target", v, -wire.MAX_ABS_COORD_M, wire.MAX_ABS_COORD_M)
    if len(m.obstacles) > wire.MAX_LIST:
        c.problems.append("too many obstacles")
    for x, y, r in m.obstacles:
        c.real("obstacle", x, -wire.MAX_ABS_COORD_M, wire.MAX_ABS_COORD_M)
        c.real("obstacle", y, -wire.MAX_ABS_COORD_M, wire.MAX_ABS_COORD_M)
        c.real("obstacle radius", r, math.ulp(0.0), wire.MAX_ABS_COORD_M)  # > 0
    c.real("arrival_radius_m", m.arrival_radius_m, 1e-3, wire.MAX_ABS_COORD_M)
    c.real("origin lat", m.origin[0], -90.0, 90.0)
    c.real("origin lon", m.origin[1], -180.0, 180.0)
    c.real("origin alt", m.origin[2], -wire.MAX_ALT_M, wire.MAX_ALT_M)
    c.real("altitude_m", m.altitude_m, 1e-3, wire.MAX_ALT_M)
    if len(m.members) > wire.MAX_LIST or len(set(m.members)) != len(m.members):
        c.problems.append("members too many or repeated")
    for k in m.members:
        c.integer("members", k, wire.MIN_AGENT_ID, wire.MAX_AGENT_ID)
    if not isinstance(m.params, dict) or len(m.params) > 128:
        c.problems.append("params not an object of at most 128")
    else:
        c.json_value("params", m.params)


def _command_problems(m: wire.CommandMessage, c: _Check) -> None:
    c.member("action", m.action, get_args(wire.CommandAction))
    c.integer("target", m.target_id, 0, wire.MAX_AGENT_ID)


def bus_problems(kind: str, message: Any) -> list[str]:
    """What is wrong with a decoded message by the schema's bounds (empty: well formed)."""
    c = _Check()
    checks: dict[str, Callable[[Any, _Check], None]] = {
        "state": _state_problems, "diag": _diag_problems, "vehicle": _vehicle_problems,
        "mission": _mission_problems, "command": _command_problems,
    }  # fmt: skip
    checks[kind](message, c)
    return c.problems


def _consume(kind: str, message: Any) -> None:
    """What the agent or the GCS does first with a decoded message; ConfigError (a mission
    refused by its parameters) is a refusal, anything else raised is a crash."""
    if kind == "mission":
        with contextlib.suppress(ConfigError):
            MissionSpec.from_wire(message)
    elif kind == "diag":
        log = DiagLog()
        for tick in message:
            log.add(tick, 0.0)
            diag_values(tick)


@dataclass(frozen=True)
class BusVerdict:
    outcome: Outcome
    reason: str
    """The WireError reason, the first problem found, or the exception raised."""
    message: Any = None


def bus_verdict(kind: str, payload: bytes, original: Any) -> BusVerdict:
    """What the real decoder makes of `payload` (and the consumer of what it decodes), against
    `original`, the decoded message the mutant was made from."""
    try:
        message = decode_bus(kind, payload)
    except wire.WireError as exc:
        return BusVerdict("refused", exc.reason)
    except Exception as exc:  # the decoders are total: anything else is a bug
        return BusVerdict("crash", f"decode: {type(exc).__name__}: {exc}"[:200])
    problems = bus_problems(kind, message)
    if problems:
        return BusVerdict("malformed", problems[0], message)
    try:
        _consume(kind, message)
    except Exception as exc:
        return BusVerdict("crash", f"consume: {type(exc).__name__}: {exc}"[:200], message)
    return BusVerdict("identical" if message == original else "valid", "", message)


def bus_corpus(agent_ids: Sequence[int] = (1, 2, 3)) -> dict[str, list[bytes]]:
    """Payloads of every kind from the real encoders, as a flying swarm and its GCS send them:
    states and diags (batches of 1 and 5 ticks) of each agent, its vehicle model, the mission
    of s1_n3 (its real parameters), and the three commands."""
    from agent.scenario import load_scenario
    from tests.support.scenarios import S1_N3

    out: dict[str, list[bytes]] = {k: [] for k in BUS_KINDS}
    for k in agent_ids:
        for seq in (100, 101):
            state = wire.StateMessage(
                id=k, seq=seq, time_boot_ms=61_200 + 200 * seq, x=480.0 + 10 * k, y=250.5,
                lat_deg=40.8540, lon_deg=14.2670 + 1e-4 * k, alt_m=20.013, speed=5.02,
                heading=1.4, vx=0.85, vy=4.95, status="guiding", mode="GUIDED", armed=True,
            )  # fmt: skip
            out["state"].append(wire.encode_state(state))
        ticks = [
            wire.DiagMessage(
                id=k, seq=200 + i, time_boot_ms=80_000 + 200 * i, status="guiding",
                tick_ms=3.21, solver_ms=1.05, solver_status="solved", slack_used=i == 2,
                fallback=False, active_constraints=2,
                visible_neighbours=tuple(j for j in agent_ids if j != k),
                predicted=tuple((480.0 + t, 250.0 + 5.0 * t) for t in range(10)),
                missed_deadlines=1, rejected={"malformed": 3, "replay": 12},
                command=(0.125, -0.03), setpoint=(0.9, 4.9), safety_overrides=4,
                overridden=False, slack_ticks=7, fallback_ticks=0, inaccurate_ticks=1,
                interval_ms=1000,
            )
            for i in range(5)
        ]  # fmt: skip
        out["diag"] += [wire.encode_diags(ticks[-1:]), wire.encode_diags(ticks)]
        out["vehicle"].append(
            wire.encode_vehicle(
                wire.VehicleMessage(
                    id=k, source="autopilot",
                    read={"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0,
                          "WPNAV_SPEED": 1000.0},
                    accel_max_mps2=2.5, jerk_max_mps3=5.0, lean_max_deg=30.0,
                    speed_max_mps=10.0, lag_s=0.66,
                )
            )
        )  # fmt: skip
    spec = MissionSpec.from_scenario(load_scenario(S1_N3))
    out["mission"].append(wire.encode_mission(spec.to_wire()))
    out["command"] += [
        wire.encode_command(wire.CommandMessage(a, t))
        for a in get_args(wire.CommandAction)
        for t in (0, agent_ids[0])
    ]
    return out


# --- MAVLink frames ----------------------------------------------------------------------------

_V2, _V1 = 0xFD, 0xFE
_SIGNED = 0x01
_SIG_LEN = 13


@dataclass(frozen=True)
class Frame:
    """One MAVLink 2 packet taken apart (no check of anything)."""

    incompat: int
    compat: int
    seq: int
    sysid: int
    compid: int
    msgid: int
    payload: bytes
    crc: int
    signature: bytes

    @staticmethod
    def parse(data: bytes) -> Frame | None:
        if len(data) < 12 or data[0] != _V2:
            return None
        n = data[1]
        end = 10 + n
        signature = data[end + 2 : end + 2 + _SIG_LEN] if data[2] & _SIGNED else b""
        if len(data) < end + 2:
            return None
        msgid = data[7] | data[8] << 8 | data[9] << 16
        crc = data[end] | data[end + 1] << 8
        return Frame(data[2], data[3], data[4], data[5], data[6], msgid, data[10:end], crc,
                     signature)  # fmt: skip

    def build(self, fix_crc: bool = True, length: int | None = None) -> bytes:
        """The packet's bytes; its CRC made right for its (msgid, payload) unless told not to;
        `length`: a length field that lies about the payload."""
        header = bytes(
            (
                length if length is not None else len(self.payload),
                self.incompat,
                self.compat,
                self.seq & 0xFF,
                self.sysid & 0xFF,
                self.compid & 0xFF,
            )
        )
        body = header + (self.msgid & 0xFFFFFF).to_bytes(3, "little") + self.payload
        crc = self.crc
        if fix_crc:
            cls = dialect.mavlink_map.get(self.msgid)
            x25 = dialect.x25crc(body)
            x25.accumulate(bytes((cls.crc_extra if cls is not None else 0,)))
            crc = x25.crc
        return bytes((_V2,)) + body + struct.pack("<H", crc) + self.signature


def _layout(msgid: int) -> list[Field]:
    """(name, offset, code) of every payload field of a message id, in wire order (an array
    counts as its first element)."""
    cls = dialect.mavlink_map.get(msgid)
    if cls is None:
        return []
    out, offset = [], 0
    for name, code, count in zip(cls.ordered_fieldnames, cls.native_format[1:].decode(),
                                 cls.array_lengths, strict=True):  # fmt: skip
        out.append((name, offset, code))
        offset += struct.calcsize("<" + code) * max(count, 1)
    return out


def _full_payload(f: Frame) -> bytes:
    """The payload with MAVLink 2's trimmed trailing zeros put back."""
    cls = dialect.mavlink_map.get(f.msgid)
    size = cls.unpacker.size if cls is not None else len(f.payload)
    return f.payload.ljust(size, b"\0")


def _trim(payload: bytes) -> bytes:
    end = len(payload)
    while end > 1 and payload[end - 1] == 0:
        end -= 1
    return payload[:end]


_MAV_FLOATS: Final = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 1e9, -1e9)
_MAV_INTS: Final = {
    "B": (0, 1, 2, 3, 0x7F, 0x80, 0xFE, 0xFF), "b": (-128, -1, 0, 127),
    "H": (0, 1, 0x7FFF, 0x8000, 0xFFFF), "h": (-32768, -1, 0, 32767),
    "I": (0, 1, 2**31 - 1, 2**31, 2**32 - 1), "i": (-(2**31), -1, 0, 2**31 - 1),
    "Q": (0, 2**63, 2**64 - 1), "q": (-(2**63), -1, 0, 2**63 - 1), "c": (0, 0x41, 0xFF),
}  # fmt: skip


def _with_field(f: Frame, name: str | None, rng: random.Random) -> Frame:
    """The frame with one payload field (by name, or any) set to an extreme of its type."""
    fields = _layout(f.msgid)
    if name is not None:
        fields = [x for x in fields if x[0] == name]
    if not fields:
        return f
    field_name, offset, code = rng.choice(fields)
    if code in "fd":
        value: float = rng.choice(_MAV_FLOATS)
    elif field_name in ("target_system", "target_component"):
        value = rng.choice((0, 1, 2, 3, 4, 190, 191, 250, 255))
    else:
        value = rng.choice(_MAV_INTS.get(code, (0, 0xFF)))
    payload = _put(_full_payload(f), offset, code, value)
    return _replace_frame(f, payload=_trim(payload))


def _replace_frame(f: Frame, **changes: Any) -> Frame:
    fields = {k: getattr(f, k) for k in Frame.__dataclass_fields__}
    fields.update(changes)
    return Frame(**fields)


MavMutator = Callable[[random.Random, bytes, Sequence[bytes], Sequence[int]], bytes]


def _as_frame(
    fn: Callable[[random.Random, Frame, Sequence[int]], bytes],
) -> MavMutator:
    """A frame-level mutator; a datagram that is not one MAVLink 2 frame gets a byte mutation."""

    def mutate(rng: random.Random, data: bytes, pool: Sequence[bytes], ids: Sequence[int]) -> bytes:
        frame = Frame.parse(data)
        if frame is None:
            return _byte_replace(rng, data, pool)
        return fn(rng, frame, ids)

    return mutate


def _signature_of(rng: random.Random, f: Frame) -> tuple[int, bytes]:
    """What a mutated packet carries where a signature goes: the original's (now wrong), none,
    garbage, or the flag without the bytes."""
    how = rng.randrange(4)
    if how == 0 and f.signature:
        return f.incompat | _SIGNED, f.signature
    if how == 1:
        return f.incompat & ~_SIGNED, b""
    if how == 2:
        return f.incompat | _SIGNED, rng.randbytes(_SIG_LEN)
    return f.incompat | _SIGNED, b""


def _payload_recrc(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    payload = bytearray(f.payload or b"\0")
    for _ in range(rng.randint(1, 4)):
        payload[rng.randrange(len(payload))] = rng.randrange(256)
    incompat, signature = _signature_of(rng, f)
    return _replace_frame(f, payload=bytes(payload), incompat=incompat,
                          signature=signature).build()  # fmt: skip


def _field_recrc(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    g = _with_field(f, None, rng)
    incompat, signature = _signature_of(rng, g)
    return _replace_frame(g, incompat=incompat, signature=signature).build()


def _wrong_target(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    name = rng.choice(("target_system", "target_system", "target_component"))
    g = _with_field(f, name, rng)
    incompat, signature = _signature_of(rng, g)
    return _replace_frame(g, incompat=incompat, signature=signature).build()


def _wrong_source(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    sysid = rng.choice((*ids, 0, 255, f.sysid))
    compid = rng.choice((1, 0, 190, AGENT_COMPONENT_ID, 255, f.compid))
    return _replace_frame(f, sysid=sysid, compid=compid).build(fix_crc=rng.random() < 0.8)


def _wrong_msgid(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    known = (0, 4, 11, 20, 21, 23, 33, 66, 69, 75, 76, 84, 86, 109, 110, 111, 166, 245, 11000)
    msgid = rng.choice((*known, 0xFFFFFF, 40000, rng.randrange(1 << 24)))
    incompat, signature = _signature_of(rng, f)
    return _replace_frame(f, msgid=msgid, incompat=incompat, signature=signature).build()


def _bad_length(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    how = rng.randrange(4)
    if how == 0:  # the length field lies, CRC computed over what is there
        length = rng.choice((0, 1, len(f.payload) - 1, len(f.payload) + 1, 255)) & 0xFF
        return f.build(length=length)
    if how == 1:  # the length field lies and the CRC is as it was
        return f.build(fix_crc=False, length=(len(f.payload) + rng.choice((-1, 1, 100))) & 0xFF)
    if how == 2:  # a payload longer than the message, CRC right
        extra = rng.randbytes(rng.randint(1, 255 - min(len(f.payload), 254)))
        return _replace_frame(f, payload=(f.payload + extra)[:255]).build()
    return _replace_frame(f, payload=f.payload[: rng.randrange(len(f.payload) + 1)]).build()


def _wrong_crc(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    return _replace_frame(f, crc=f.crc ^ (1 << rng.randrange(16))).build(fix_crc=False)


def _replay(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    """The packet again: as it was, with another sequence number (CRC right), or twice."""
    how = rng.randrange(3)
    if how == 0:
        return f.build(fix_crc=False)
    if how == 1:
        return _replace_frame(f, seq=rng.randrange(256)).build()
    return f.build(fix_crc=False) * 2


def _signature_garbage(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    sig = bytearray(f.signature or rng.randbytes(_SIG_LEN))
    how = rng.randrange(5)
    if how == 0:  # link id
        sig[0] = rng.randrange(256)
    elif how == 1:  # timestamp: far future, zero, one more
        stamp = int.from_bytes(sig[1:7], "little")
        stamp = rng.choice((2**48 - 1, 0, stamp + 1, stamp + 10**9))
        sig[1:7] = (stamp % 2**48).to_bytes(6, "little")
    elif how == 2:
        sig[7:13] = rng.randbytes(6)
    elif how == 3:  # cut short
        sig = sig[: rng.randrange(_SIG_LEN)]
    else:
        sig = bytearray(rng.randbytes(_SIG_LEN))
    return _replace_frame(f, incompat=f.incompat | _SIGNED, signature=bytes(sig)).build(False)


def _incompat_flags(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    incompat = rng.choice((0x02, 0x80, 0xFF, 0x00, 0x01))
    compat = rng.choice((f.compat, 0xFF, 0x01))
    return _replace_frame(f, incompat=incompat, compat=compat).build(fix_crc=rng.random() < 0.8)


def _mavlink1(rng: random.Random, f: Frame, ids: Sequence[int]) -> bytes:
    """The message reframed as MAVLink 1 (0xFE), CRC right (or a v2-only id cut to a byte)."""
    payload = _full_payload(f)
    body = bytes((len(payload) & 0xFF, f.seq, f.sysid, f.compid, f.msgid & 0xFF)) + payload
    cls = dialect.mavlink_map.get(f.msgid & 0xFF)
    x25 = dialect.x25crc(body)
    x25.accumulate(bytes((cls.crc_extra if cls is not None else 0,)))
    return bytes((_V1,)) + body + struct.pack("<H", x25.crc)


def _stacked(rng: random.Random, data: bytes, pool: Sequence[bytes], ids: Sequence[int]) -> bytes:
    """Several packets (some mutated) in one datagram, maybe with garbage between them."""
    parts = []
    for _ in range(rng.randint(2, 5)):
        part = rng.choice(pool) if pool else data
        if rng.random() < 0.5:
            part = rng.choice(list(MAVLINK_MUTATORS.values()))(rng, part, (), ids)
        parts.append(part + (rng.randbytes(rng.randint(0, 4)) if rng.random() < 0.3 else b""))
    return b"".join(parts)[:4096]


def _generic(fn: ByteMutator) -> MavMutator:
    def mutate(rng: random.Random, data: bytes, pool: Sequence[bytes], ids: Sequence[int]) -> bytes:
        return fn(rng, data, pool)

    return mutate


MAVLINK_MUTATORS: Final[dict[str, MavMutator]] = {
    "bit_flip": _generic(_bit_flip),
    "byte_replace": _generic(_byte_replace),
    "truncate": _generic(_truncate),
    "extend": _generic(_extend),
    "random_bytes": _generic(_random_bytes),
    "oversize": _generic(lambda rng, data, pool: _oversize(rng, data, pool)[:9000]),
    "payload_recrc": _as_frame(_payload_recrc),
    "field_extreme_recrc": _as_frame(_field_recrc),
    "wrong_target": _as_frame(_wrong_target),
    "wrong_source": _as_frame(_wrong_source),
    "wrong_msgid": _as_frame(_wrong_msgid),
    "bad_length": _as_frame(_bad_length),
    "wrong_crc": _as_frame(_wrong_crc),
    "replay": _as_frame(_replay),
    "signature_garbage": _as_frame(_signature_garbage),
    "incompat_flags": _as_frame(_incompat_flags),
    "mavlink1": _as_frame(_mavlink1),
}
"""The MAVLink mutators by name; `mavlink_mutant` also draws "stacked" and "hostile"."""

_EXTRA: Final = ("stacked", "hostile", "hostile")
UDP_MAX: Final = 65507
"""The largest UDP datagram (IPv4): a mutant is cut to it."""


def mavlink_mutant(
    corpus: Sequence[bytes],
    seed: int,
    index: int,
    ids: Sequence[int] = (1,),
    hostile_codec: MavCodec | None = None,
) -> Mutant:
    """Mutant `index` of `seed` from one of `corpus` (whole MAVLink datagrams); `ids`: the
    system ids of the swarm, for wrong targets and sources. "hostile" mutants are
    `hostile.hostile_message`s for one of `ids`, encoded by `hostile_codec` (default unsigned,
    from a ground station's ids): well-formed, hostile field values."""
    rng = _rng(seed, index, "mavlink")
    origin = rng.randrange(len(corpus))
    name = rng.choice((*sorted(MAVLINK_MUTATORS), *_EXTRA))
    if name == "hostile":
        codec = hostile_codec or MavCodec(255, 190)
        np_rng = _np_rng(rng)
        data = codec.encode(hostile_message(np_rng, rng.choice(ids)))
    elif name == "stacked":
        data = _stacked(rng, corpus[origin], corpus, ids)
    else:
        data = MAVLINK_MUTATORS[name](rng, corpus[origin], corpus, ids)
    return Mutant(index, "mavlink", origin, name, data[:UDP_MAX])


def _np_rng(rng: random.Random) -> np.random.Generator:
    return np.random.default_rng(rng.getrandbits(64))


def unsigned(codec_sysid: int, codec_compid: int, messages: Sequence[Message]) -> list[bytes]:
    """The messages encoded unsigned from (sysid, compid): what an outsider without the key
    sends."""
    codec = MavCodec(codec_sysid, codec_compid)
    return [codec.encode(m) for m in messages]


def agent_commands(
    target: int, point: frames.GeoPoint, time_boot_ms: int = 60_000
) -> list[Message]:
    """What the agent sends its autopilot, made by the agent's own message builders: its
    heartbeat, the stream requests, guided mode, arming, take-off, velocity setpoints and the
    position hold."""
    d = dialect
    return [
        companion_heartbeat(),
        gcs_heartbeat(),
        command_long(target, d.MAV_CMD_SET_MESSAGE_INTERVAL,
                     (d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5), 0),
        command_long(target, d.MAV_CMD_DO_SET_MODE, (1, 4), 0),
        command_long(target, d.MAV_CMD_COMPONENT_ARM_DISARM, (1,), 0),
        command_long(target, d.MAV_CMD_NAV_TAKEOFF,
                     (0, 0, 0, math.nan, math.nan, math.nan, 20.0), 0),
        velocity_setpoint(target, time_boot_ms, 3.0, 4.0, 0.1),
        velocity_setpoint(target, time_boot_ms + 200, -1.5, 4.8, -0.2, 0.3),
        position_hold_setpoint(target, time_boot_ms + 400, point),
        d.MAVLink_param_request_read_message(target, 1, b"WPNAV_SPEED", -1),
        d.MAVLink_request_data_stream_message(target, 1, d.MAV_DATA_STREAM_POSITION, 10, 1),
    ]  # fmt: skip


# --- MAVLink oracles ---------------------------------------------------------------------------


def _addressed(msg: Message, system_id: int) -> bool:
    """Whether a decoded message may act on vehicle `system_id` (as MAVLink routing reads
    it: no target, or target 0 or ours, on component 0 or 1)."""
    target = getattr(msg, "target_system", 0)
    component = getattr(msg, "target_component", 0)
    return target in (0, system_id) and component in (0, 1)


def _kinds(datagram: bytes, system_id: int) -> str:
    """The message types a datagram decodes to ("A+B"), "(own)" after one from `system_id`'s
    autopilot."""
    return "+".join(
        m.get_type() + (" (own)" if (m.get_srcSystem(), m.get_srcComponent()) == (system_id, 1)
                        else "")
        for m in MavCodec(254, 190).decode(datagram).messages
    )  # fmt: skip


def _finite_vector(v: Any) -> bool:
    return v is None or all(math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,)))


class VehicleShadow:
    """The SITL's fleet core in process (`tests.support.fleet_sim.Sim`: the code `sitl-fleet`
    runs), its vehicle 1 flying in GUIDED at 20 m, fed one mutant at a time. Each packet's
    outcome: "bad" (framing, CRC), "refused" (signing), "unknown" (a message id not in the
    dialect), "ignored" (decoded, the vehicle unchanged), "changed" (a packet addressed to it
    changed it: legitimate on an unsigned vehicle), or a bug: "wrongly_accepted" (changed by a
    packet not validly signed, or not addressed to it), "fault" (an exception inside the
    vehicle), "malformed" (a state or parameter no longer finite or within bounds)."""

    def __init__(self, n: int = 2, signing: Sequence[SigningConfig] | None = None) -> None:
        config: dict[str, Any] = {"vehicle_signing": tuple(signing)} if signing else {}
        self.sim = Sim(n, **config)
        self.signed = bool(signing)
        if signing:
            self.sim.gcs = MavCodec(255, 190, signing[0], lambda: 1.7e9)
        self.sim.fly(20.0)
        self.sim.stream(0x05C7, 1.0, vx=2.0)  # a velocity setpoint being flown
        self.outcomes: Counter[str] = Counter()
        self.bugs: list[tuple[int, str]] = []
        """(mutant index, what happened) of every bug seen."""
        self.ignored: Counter[str] = Counter()
        """What the "ignored" datagrams held (their message types; "own": the vehicle's)."""
        self._flying = self._save()
        self._fed = 0

    def _save(self) -> tuple[Any, ...]:
        # The vehicles, their clocks (a reboot restarts one) and the physics; the codecs (and
        # their replay guards) go on as they are.
        c = self.sim.core
        return copy.deepcopy(
            (c.vehicles, c.state, c.model, c.now_s, c.ticks, c._param_versions, c.booted_s)
        )

    def _restore(self) -> None:
        c = self.sim.core
        (c.vehicles, c.state, c.model, c.now_s, c.ticks, c._param_versions, c.booted_s) = (
            copy.deepcopy(self._flying)
        )

    def prime(self, index: int, packets: Sequence[bytes]) -> None:
        """Legitimate traffic the target heard before the fuzz (so replays are replays)."""
        for data in packets:
            self.sim.core.receive(index, data)
        self._flying = self._save()

    def _fingerprint(self, index: int) -> tuple[Any, ...]:
        v = self.sim.core.vehicles[index]
        return (
            int(v.mode), v.armed, id(v.setpoint), v.params_version, v.home, v._takeoff_alt,
            tuple(sorted(v._intervals.items())),
        )  # fmt: skip

    def _malformed(self, index: int) -> str | None:
        v = self.sim.core.vehicles[index]
        sp = v.setpoint
        if sp is not None and not all(
            _finite_vector(x) for x in (sp.position, sp.velocity, sp.yaw, sp.yaw_rate)
        ):
            return "setpoint not finite"
        if v._takeoff_alt is not None and not math.isfinite(v._takeoff_alt):
            return "take-off altitude not finite"
        if not all(math.isfinite(value) for _, _, value in v.params):
            return "parameter not finite"
        if not all(i is None or (math.isfinite(i) and i > 0) for i in v._intervals.values()):
            return "stream interval not finite"
        return None

    def feed(self, mutant: Mutant, index: int = 0) -> str:
        core = self.sim.core
        self._fed += 1
        if self._fed % 200 == 0:  # back to flying: a legitimate disarm must not end the fuzz
            self._restore()
        if self._fed % 25 == 0:
            core.tick()  # let the physics fly what was accepted (before the fingerprint)
        faults = core.faults[index]
        if faults:  # a fault of that tick: a state some earlier mutant set
            self.bugs.append((mutant.index, "fault"))
            core.faults[index] = 0
        before = self._fingerprint(index)
        counters = Counter(core.link_counters[index])
        core.receive(index, mutant.data)
        delta = core.link_counters[index] - counters
        outcome = self._outcome(index, mutant, before, delta, core.faults[index])
        self.outcomes[outcome] += 1
        if outcome == "ignored":
            self.ignored[_kinds(mutant.data, core.vehicles[index].system_id)] += 1
        if outcome in ("wrongly_accepted", "fault", "malformed"):
            self.bugs.append((mutant.index, outcome))
        return outcome

    def _outcome(
        self, index: int, mutant: Mutant, before: tuple[Any, ...], delta: Counter[str],
        faults: int,
    ) -> str:  # fmt: skip
        if faults:
            return "fault"
        if self._malformed(index) is not None:
            return "malformed"
        if self._fingerprint(index) != before:
            if self.signed:
                return "wrongly_accepted"
            decoded = MavCodec(254, 190).decode(mutant.data).messages
            system_id = self.sim.core.vehicles[index].system_id
            ok = any(_addressed(m, system_id) for m in decoded)
            return "changed" if ok else "wrongly_accepted"
        if delta["messages"]:
            return "ignored"
        if delta["unsigned_rejected"]:
            return "refused"
        if delta["unknown_messages"]:
            return "unknown"
        return "bad"


class LinkShadow:
    """The agent's `MavlinkLink` in process on a loopback socket (udpin), signed with the
    vehicle's key, fed one mutant at a time after the vehicle's real telemetry: its view of the
    vehicle (fix, heartbeat, attitude, landed state, acks, parameters) must not change. Each
    packet's outcome: "bad", "refused", "other_system" (ignored: not its vehicle), "ignored"
    (accepted by signing, no effect: an unsigned-allowed radio message, say), or the bug
    "wrongly_accepted"."""

    def __init__(self, target_system: int, signing: SigningConfig) -> None:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        self.link = MavlinkLink(f"udpin:127.0.0.1:{port}", target_system, target_system,
                                signing=signing)  # fmt: skip
        self.address = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.outcomes: Counter[str] = Counter()
        self.bugs: list[tuple[int, str]] = []
        self.ignored: Counter[str] = Counter()

    def close(self) -> None:
        self.link.close()
        self.sock.close()

    def __enter__(self) -> LinkShadow:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fingerprint(self) -> tuple[Any, ...]:
        link = self.link
        hb = link.heartbeat
        return (
            link.fix, None if hb is None else (hb.autopilot, hb.custom_mode, hb.armed),
            link.yaw, link.landed_state, tuple(link._acks), tuple(link.param_values.items()),
        )  # fmt: skip

    def _deliver(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)
        self.link.poll(0.05)  # returns as soon as the datagram is read

    def prime(self, packets: Sequence[bytes]) -> None:
        for data in packets:
            self._deliver(data)

    def feed(self, mutant: Mutant) -> str:
        before, counters = self._fingerprint(), Counter(self.link.counters)
        self._deliver(mutant.data)
        delta = self.link.counters - counters
        if self._fingerprint() != before:
            outcome = "wrongly_accepted"
            self.bugs.append((mutant.index, outcome))
        elif delta["messages"]:
            outcome = "ignored"
            self.ignored[_kinds(mutant.data, self.link.target_system)] += 1
        elif any(delta[r] for r in ("unsigned", "bad_signature", "replayed")):
            outcome = "refused"
        elif delta["other_system"]:
            outcome = "other_system"
        else:
            outcome = "bad"
        self.outcomes[outcome] += 1
        return outcome
