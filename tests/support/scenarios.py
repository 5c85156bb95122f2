"""Scenarios for the tests: the shipped s1_n3 (three vehicles, the quickest live flight), the
default mission origin, and small scenario files written from parameters."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from agent import frames
from agent.scenario import scenario_dir
from agent.scenario_live import GeoOptions

__all__ = ["ORIGIN", "S1_N3", "s1_n3_of", "scenario_toml"]

S1_N3 = scenario_dir() / "s1_n3.toml"
"""The shipped three-vehicle scenario."""
ORIGIN = frames.GeoPoint(*GeoOptions().origin)
"""The default geodetic origin of the mission frame (a scenario without `[geo]`)."""


def s1_n3_of(directory: Path, n: int) -> Path:
    """s1_n3's file with `n` vehicles, in `directory`: the mission a lone agent can fly (agents
    wait to hear every member the mission names)."""
    text = S1_N3.read_text()
    assert "[swarm]\nn = 3\n" in text
    path = directory / f"s1_n{n}.toml"
    path.write_text(text.replace("[swarm]\nn = 3\n", f"[swarm]\nn = {n}\n"))
    return path


def _vec(v: Sequence[float]) -> str:
    return "[" + ", ".join(repr(float(c)) for c in v) + "]"


def scenario_toml(
    name: str,
    duration_s: float,
    target: Sequence[float],
    arrival_radius_m: float,
    *,
    n: int,
    start: Sequence[float],
    start_radius_m: float,
    obstacles: Iterable[tuple[float, float, float]] = (),
) -> str:
    """A scenario file's text: the top-level keys, `[swarm]` and one `[[obstacles]]` table per
    (east, north, radius); numbers written as floats (`100.0`), as tests edit them by text."""
    text = (
        f'name = "{name}"\nduration_s = {float(duration_s)!r}\ntarget = {_vec(target)}\n'
        f"arrival_radius_m = {float(arrival_radius_m)!r}\n\n"
        f"[swarm]\nn = {n}\nstart = {_vec(start)}\nstart_radius_m = {float(start_radius_m)!r}\n"
    )
    for east, north, radius in obstacles:
        text += f"\n[[obstacles]]\ncenter = {_vec((east, north))}\nradius = {float(radius)!r}\n"
    return text
