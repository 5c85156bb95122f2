"""Fault schedules: what goes wrong in a run, when, to whom and for how long (`[[faults]]` in a
scenario, or a `--faults FILE` of `[[faults]]` tables).

Pure data, checked at load like the rest of a scenario (`ConfigError` naming the key). Both
shells act on the same schedule: the in-process simulator on its model of the agents, links and
vehicles (`gcs.faults_sim`), a live run on the processes and links it started
(`gcs.live.faults`), so a fault has a live run and an in-process twin.

Times are mission seconds from the go. A fault without `duration_s` lasts to the end of the run.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from agent.guidance.params import ConfigError, build_dataclass

FaultKind = Literal[
    "kill_agent",
    "freeze_agent",
    "cut_mavlink",
    "cut_bus",
    "impair_bus",
    "partition_bus",
    "lose_gcs",
    "reboot_vehicle",
    "gps_glitch",
]
FAULT_KINDS: tuple[FaultKind, ...] = (
    "kill_agent", "freeze_agent", "cut_mavlink", "cut_bus", "impair_bus", "partition_bus",
    "lose_gcs", "reboot_vehicle", "gps_glitch",
)  # fmt: skip

FAILED_KINDS: frozenset[FaultKind] = frozenset(
    {"kill_agent", "freeze_agent", "cut_mavlink", "reboot_vehicle", "gps_glitch"}
)
"""Kinds whose named vehicles have themselves failed (their agent, its link to the autopilot,
the autopilot or its position): they need not arrive. A vehicle whose bus link is cut or
impaired has not failed: it still flies its mission, on what it still hears."""

MAX_FAULTS = 64
"""A schedule longer than this is refused (each fault is an event and a summary row)."""
MAX_GLITCH_M = 10_000.0
"""Largest GPS glitch offset accepted, metres."""


@dataclass(frozen=True)
class Fault:
    """One scheduled fault (a `[[faults]]` table)."""

    kind: FaultKind
    at_s: float
    """Mission time it begins, seconds after the go."""
    ids: tuple[int, ...] = ()
    """The vehicles it strikes (1..n); none for lose_gcs and partition_bus."""
    duration_s: float | None = None
    """How long it lasts; None: to the end of the run (kill_agent: the agent is restarted
    after it; without it, it stays dead)."""
    loss_probability: float | None = None
    """impair_bus: share of the bus messages lost each way on the named vehicles' links."""
    latency_s: float | None = None
    """impair_bus: delay added each way on those links."""
    groups: tuple[tuple[int, ...], ...] = ()
    """partition_bus: the groups that stop hearing each other (two or more, disjoint;
    vehicles not listed hear everyone)."""
    offset_m: float | None = None
    """gps_glitch: how far the reported position jumps."""
    bearing_deg: float = 0.0
    """gps_glitch: which way, degrees counter-clockwise from east."""

    def __post_init__(self) -> None:
        _check(self.at_s >= 0.0, "at_s", "must not be negative")
        if self.duration_s is not None:
            _check(self.duration_s > 0.0, "duration_s", "must be positive")
        _check(all(i >= 1 for i in self.ids), "ids", "must be vehicle ids 1..n")
        _check(len(set(self.ids)) == len(self.ids), "ids", "must not repeat a vehicle")
        kind = self.kind
        if kind in ("lose_gcs", "partition_bus"):
            _check(not self.ids, "ids", f"is not taken by {kind}")
        else:
            _check(bool(self.ids), "ids", f"must name the vehicle(s) {kind} strikes")
        _only(self, kind == "impair_bus", "loss_probability", "latency_s")
        _only(self, kind == "gps_glitch", "offset_m")
        _check(kind == "partition_bus" or not self.groups, "groups", f"is not taken by {kind}")
        _check(
            kind == "gps_glitch" or self.bearing_deg == 0.0, "bearing_deg",
            f"is not taken by {kind}",
        )  # fmt: skip
        if kind == "impair_bus":
            _check(
                self.loss_probability is not None or self.latency_s is not None,
                "loss_probability", "or 'latency_s' must be given for impair_bus",
            )  # fmt: skip
            if self.loss_probability is not None:
                _check(0.0 <= self.loss_probability <= 1.0, "loss_probability",
                       "must lie within [0, 1]")  # fmt: skip
            if self.latency_s is not None:
                _check(0.0 <= self.latency_s <= 60.0, "latency_s", "must lie within [0, 60]")
        if kind == "partition_bus":
            _check(len(self.groups) >= 2, "groups", "must list at least two groups")
            listed = [i for group in self.groups for i in group]
            _check(all(group for group in self.groups), "groups", "must not be empty")
            _check(all(i >= 1 for i in listed), "groups", "must hold vehicle ids 1..n")
            _check(len(set(listed)) == len(listed), "groups", "must not share a vehicle")
        if kind == "gps_glitch":
            _check(self.offset_m is not None, "offset_m", "is required for gps_glitch")
            assert self.offset_m is not None
            _check(0.0 < self.offset_m <= MAX_GLITCH_M, "offset_m",
                   f"must lie within (0, {MAX_GLITCH_M:g}]")  # fmt: skip

    @property
    def ends_at_s(self) -> float:
        """When it is over (inf: never, within the run)."""
        return math.inf if self.duration_s is None else self.at_s + self.duration_s

    def active(self, time_s: float) -> bool:
        return self.at_s <= time_s < self.ends_at_s

    @property
    def vehicles(self) -> tuple[int, ...]:
        """Every vehicle it names, groups included."""
        return self.ids or tuple(i for group in self.groups for i in group)

    @property
    def failed(self) -> tuple[int, ...]:
        """The vehicles that have themselves failed (FAILED_KINDS)."""
        return self.ids if self.kind in FAILED_KINDS else ()

    def describe(self) -> str:
        """One line for events and tables, e.g. "kill_agent [3] at 60 s for 20 s"."""
        whom = f" {list(self.ids)}" if self.ids else ""
        if self.groups:
            whom = " " + " | ".join(str(list(g)) for g in self.groups)
        extra = []
        if self.loss_probability is not None:
            extra.append(f"loss {self.loss_probability:.0%}")
        if self.latency_s is not None:
            extra.append(f"+{self.latency_s:g} s")
        if self.offset_m is not None:
            extra.append(f"{self.offset_m:g} m at {self.bearing_deg:g} deg")
        how = f" ({', '.join(extra)})" if extra else ""
        span = "" if self.duration_s is None else f" for {self.duration_s:g} s"
        return f"{self.kind}{whom}{how} at {self.at_s:g} s{span}"


def _check(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"key '{key}' {message}")


def _only(fault: Fault, allowed: bool, *keys: str) -> None:
    for key in keys:
        _check(allowed or getattr(fault, key) is None, key, f"is not taken by {fault.kind}")


def build_faults(tables: Any, where: str) -> tuple[Fault, ...]:
    """The `[[faults]]` array of tables, checked; sorted by start time (stable)."""
    if not isinstance(tables, list) or not all(isinstance(t, Mapping) for t in tables):
        raise ConfigError(f"{where}: 'faults' must be an array of tables ([[faults]])")
    if len(tables) > MAX_FAULTS:
        raise ConfigError(f"{where}: {len(tables)} faults; at most {MAX_FAULTS}")
    faults = [build_dataclass(Fault, t, f"{where} faults[{i}]") for i, t in enumerate(tables)]
    return tuple(sorted(faults, key=lambda f: f.at_s))


def check_fault_ids(faults: Sequence[Fault], n: int, where: str) -> None:
    """Refuse a schedule naming a vehicle beyond the swarm's n."""
    for i, fault in enumerate(faults):
        beyond = sorted(k for k in fault.vehicles if k > n)
        if beyond:
            raise ConfigError(f"{where} faults[{i}]: vehicle(s) {beyond} beyond n = {n}")


def load_faults(path: Path, n: int | None = None) -> tuple[Fault, ...]:
    """A `--faults FILE`: `[[faults]]` tables and nothing else; checked against n if given."""
    path = Path(path)
    try:
        with path.open("rb") as file:
            doc = tomllib.load(file)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    unknown = sorted(set(doc) - {"faults"})
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(repr(k) for k in unknown)}")
    faults = build_faults(doc.get("faults", []), str(path))
    if n is not None:
        check_fault_ids(faults, n, str(path))
    return faults
