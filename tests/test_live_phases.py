"""The live ground station's phases and alerts on a fake wall clock: no processes, no sockets.
The vehicles are watched through their agents' states from a scripted bus, and a poll passes
STEP on the fake clock instead of waiting."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from agent import frames
from agent.bus import Bus, wire
from agent.scenario import load_scenario
from gcs.live import (
    BUS_LINK_LOST_S,
    GO_REPEAT_S,
    GO_TIMEOUT_S,
    LINK_WARN_S,
    LOW_SEPARATION,
    MISSION_REPEAT_S,
    STALE_AGENT_S,
    AgentProcesses,
    DiagLog,
    LiveRun,
    MavlinkWatch,
    Vehicle,
    flight,
    flight_step,
    preflight,
)
from gcs.metrics import RunMetrics
from gcs.record import RunRecorder

SCENARIO = load_scenario(
    Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "s1_n3.toml"
)
ORIGIN = frames.GeoPoint(40.8518, 14.2681, 0.0)
START = 100.0
"""The fake clock's first reading."""
STEP = 1.0 / 16.0
"""Fake seconds a poll takes (about the loop's 0.05 s; a binary fraction, so sums are exact)."""
ALERT_LAG = 2 * STEP
"""How late a silence may be warned about: the checks come every ALERT_CHECK_S (0.1 s)."""
APART = np.array([[500.0, 100.0], [540.0, 100.0], [500.0, 140.0]])
"""Far from the target, and from each other."""

NO_AGENTS = cast(
    AgentProcesses,
    SimpleNamespace(swarm="test", agents={}, start_agents=lambda *_: None, exited=list),
)
"""Whoever started the agents: no processes, none exited."""
Script = Callable[[float], dict[int, tuple[wire.AgentStatus, tuple[float, float]]]]
"""Fake wall time -> what each agent reports then (status, position); absent: silent."""


class FakeClock:
    def __init__(self) -> None:
        self.t = START

    def __call__(self) -> float:
        return self.t


class FakeWatch(MavlinkWatch):
    """Every vehicle watched through the bus; each poll passes STEP on the fake clock."""

    def __init__(self, clock: FakeClock) -> None:
        super().__init__({}, ORIGIN, bus_watched=[1, 2, 3])
        self.clock = clock

    def poll(self, timeout_s: float, now: Callable[[], float]) -> bool:
        assert now is self.clock  # the run's one clock
        self.clock.t += STEP
        return False


class FakeBus:
    """The agents' states as `script` says, heard now; what the GCS puts, with when."""

    def __init__(self, clock: FakeClock, script: Script) -> None:
        self.clock, self.script = clock, script
        self.puts: list[tuple[float, str, bytes]] = []
        self.seq = 0

    def take_states(self) -> list[tuple[wire.StateMessage, float]]:
        now = self.clock()
        out = []
        for k, (status, (x, y)) in self.script(now).items():
            self.seq += 1
            state = wire.StateMessage(
                id=k, seq=self.seq, time_boot_ms=round(1000.0 * now), x=x, y=y, lat_deg=0.0,
                lon_deg=0.0, alt_m=30.0, speed=15.0, heading=0.0, vx=15.0, vy=0.0, status=status,
            )  # fmt: skip
            out.append((state, now))
        return out

    def put_raw(self, key: str, payload: bytes) -> None:
        self.puts.append((self.clock(), key, payload))


class FakeRecorder:
    """Events with the fake wall time they were logged at; frames and diags only counted."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.events: list[tuple[float, str, str, int | None]] = []
        self.frames = 0

    def log_event(
        self, time_s: float, text: str, *, level: str = "INFO", agent_id: int | None = None
    ) -> None:
        self.events.append((self.clock(), text, level, agent_id))

    def log_frame(self, frame: Any) -> None:
        self.frames += 1

    def log_diag(self, time_s: float, agent_id: int, values: Any) -> None:
        pass

    def first(self, text: str, agent_id: int | None = None) -> float:
        """Fake wall time of the first event containing `text` (of `agent_id` if given)."""
        return next(t for t, what, _, k in self.events if text in what and agent_id in (None, k))


def make_run(script: Script) -> tuple[LiveRun, FakeClock]:
    clock = FakeClock()
    run = LiveRun(
        SCENARIO, NO_AGENTS, cast(Bus, FakeBus(clock, script)), FakeWatch(clock), DiagLog(),
        cast(RunRecorder, FakeRecorder(clock)), io.StringIO(),
        RunMetrics(aircraft_radius=SCENARIO.params.aircraft_radius_m), clock=clock,
    )  # fmt: skip
    return run, clock


def bus(run: LiveRun) -> FakeBus:
    return cast(FakeBus, run.bus)


def recorder(run: LiveRun) -> FakeRecorder:
    return cast(FakeRecorder, run.recorder)


def every(status: wire.AgentStatus, positions: Any = APART) -> dict[int, Any]:
    return {k: (status, tuple(positions[k - 1])) for k in (1, 2, 3)}


def test_link_lost_is_warned_after_link_warn_s_and_ends_the_flight_after_bus_link_lost_s() -> None:
    # These vehicles are watched through their agents' states on the bus: the longer limit.
    run, clock = make_run(lambda now: every("guiding") if now <= START + 0.5 else {})
    while clock() <= START + 0.5:
        run.pump()
    run.start_clock()
    heard = run.agent_heard[1]
    assert heard == START + 0.5
    outcome = None
    while outcome is None:
        assert clock() < heard + BUS_LINK_LOST_S + 10.0, "never ended"
        outcome = flight_step(run)
    assert outcome == "lost_vehicle"
    assert clock() == heard + BUS_LINK_LOST_S + STEP  # the first poll over BUS_LINK_LOST_S
    assert run.reason == (
        f"vehicle 1: no position from its agent for {BUS_LINK_LOST_S + STEP:.1f} s"
    )
    rec = recorder(run)
    for k in (1, 2, 3):
        warned = rec.first("link lost: no position from its agent for over 1 s", k)
        assert heard + LINK_WARN_S < warned <= heard + LINK_WARN_S + ALERT_LAG
    assert sum("link lost" in text for _, text, _, _ in rec.events) == 3  # once each
    assert all(level == "WARN" for _, text, level, _ in rec.events if "link lost" in text)
    assert "WARN t=0.0s vehicle 2: link lost" in cast(io.StringIO, run.status_out).getvalue()


def test_a_stale_agent_is_warned_and_cleared_by_its_diagnostics() -> None:
    run, clock = make_run(lambda now: every("guiding") if now <= START + STEP else {})
    run.pump()
    run.start_clock()
    heard = run.agent_heard[1]
    while clock() < heard + STALE_AGENT_S + 0.5:
        for v in run.watch.vehicles.values():
            v.heard_at = clock()  # the link stays up (as its MAVLink would)
        run.pump()
    rec = recorder(run)
    for k in (1, 2, 3):
        stale = rec.first("agent stale: no state or diagnostics for over 1 s", k)
        assert heard + STALE_AGENT_S < stale <= heard + STALE_AGENT_S + ALERT_LAG
    assert not any("link lost" in text for _, text, _, _ in rec.events)
    diag = wire.DiagMessage(
        id=2, seq=1, time_boot_ms=0, status="guiding", tick_ms=1.0, solver_ms=1.0,
        solver_status="solved", slack_used=False, fallback=False, active_constraints=0,
        visible_neighbours=(), predicted=(), missed_deadlines=0,
    )  # fmt: skip
    run.diags.add(diag, clock())
    told = clock()
    for _ in range(4):
        run.pump()
    assert told < rec.first("agent heard again", 2) <= told + ALERT_LAG
    assert [k for _, text, _, k in rec.events if text == "agent heard again"] == [2]


def test_the_mission_goes_out_every_mission_repeat_s_while_an_agent_waits_for_it() -> None:
    ready_at = START + 2.2
    run, clock = make_run(lambda now: every("waiting_mission" if now < ready_at else "ready"))
    assert preflight(run, b"mission", 30.0) is None
    puts = bus(run).puts
    assert [key for _, key, _ in puts] == [wire.mission_key("test")] * 3
    assert [t for t, _, _ in puts] == [START + i * MISSION_REPEAT_S for i in range(3)]
    assert all(payload == b"mission" for _, _, payload in puts)
    assert clock() == START + 2.25  # the first poll with every agent ready
    assert recorder(run).events == []  # before the go: held back until t = 0


def test_preflight_times_out_while_an_agent_is_not_ready() -> None:
    run, clock = make_run(lambda now: {k: v for k, v in every("ready").items() if k != 3})
    run.watch.vehicles[3].xyz = (0.0, 0.0, 0.0)
    assert preflight(run, b"mission", 5.0) == "timeout"
    assert clock() == START + 5.0 + STEP
    assert run.reason == "preflight not done in 5 s: 1 ready, 2 ready, 3 not heard"


def test_the_go_is_repeated_every_go_repeat_s_until_every_agent_guides() -> None:
    guiding_at = {1: START + 0.6, 2: START + 1.1, 3: START + 1.7}
    last = max(guiding_at.values())
    at_target = np.tile(SCENARIO.target_array, (3, 1)) + APART - APART[0]

    def script(now: float) -> dict[int, Any]:
        positions = at_target if now >= last + 0.3 else APART
        return {
            k: ("guiding" if now >= guiding_at[k] else "ready", tuple(positions[k - 1]))
            for k in (1, 2, 3)
        }

    run, clock = make_run(script)
    run.pump()
    started = clock()
    assert flight(run, b"mission") == "arrived"
    go = wire.encode_command(wire.CommandMessage("go"))
    puts = bus(run).puts
    assert all(key == wire.command_key("test") and payload == go for _, key, payload in puts)
    assert [t for t, _, _ in puts] == [started + i * GO_REPEAT_S for i in range(4)]
    assert last < recorder(run).first("every agent guiding") <= last + STEP
    # At the target from 2.0 s on: arrived at the next tick.
    assert START + 2.0 < clock() <= START + 2.0 + SCENARIO.params.sample_period_s
    assert recorder(run).frames == run.ticks  # a frame a tick, none skipped


def test_the_go_times_out_when_an_agent_never_guides() -> None:
    run, clock = make_run(lambda now: {**every("guiding"), 2: ("ready", (540.0, 100.0))})
    run.pump()
    started = clock()
    assert flight(run, b"mission") == "timeout"
    assert clock() == started + GO_TIMEOUT_S + STEP
    assert run.reason.endswith(" s after the go: 1 guiding, 2 ready, 3 guiding")
    assert len(bus(run).puts) == GO_TIMEOUT_S / GO_REPEAT_S + 1  # at 0, 0.5, ... 20 s


def test_low_separation_is_warned_once_and_cleared_only_beyond_its_margin() -> None:
    run, _ = make_run(lambda now: {})
    run.t0_ms = 0
    limit = LOW_SEPARATION * 2.0 * SCENARIO.params.aircraft_radius_m
    gaps = [30.0, 0.9 * limit, 0.95 * limit, 1.05 * limit, 1.15 * limit, 0.9 * limit]
    for second, gap in enumerate(gaps):
        for v in run.watch.vehicles.values():
            v.time_boot_ms = 1000 * second
        run.observe(np.array([[0.0, 0.0], [gap, 0.0], [0.0, 100.0]]), moved=True, tick=True)
    changes = [(text.split(":")[0], level, k) for _, text, level, k in recorder(run).events]
    assert changes == [
        ("low separation", "WARN", 1),  # at 0.9: warned
        ("separation from vehicle 2 back to 23.00 m", "INFO", 1),  # at 1.15, not at 1.05
        ("low separation", "WARN", 1),
    ]
    assert not run.metrics.collided_pairs


def test_the_status_table_shows_every_system_id_a_bus_watched_ones_from_its_agent() -> None:
    run, clock = make_run(lambda now: {})
    watch = run.watch
    watch.vehicles[3] = Vehicle(system_id=7)  # heard on the GCS's own link (udpout:)

    def state(k: int, mode: str) -> wire.StateMessage:
        return wire.StateMessage(
            id=k, seq=1, time_boot_ms=1000, x=0.0, y=0.0, lat_deg=0.0, lon_deg=0.0, alt_m=30.0,
            speed=0.0, heading=0.0, vx=0.0, vy=0.0, status="ready", mode=mode, armed=True,
        )  # fmt: skip

    assert watch.apply_state(state(1, "GUIDED"), clock())  # its agent hears system id 1
    assert watch.apply_state(state(2, wire.UNKNOWN_MODE), clock())  # not heard its vehicle yet
    rows = [line.split() for line in run.status_table(clock()).splitlines()[2:]]
    assert {int(row[0]): row[1] for row in rows} == {1: "1*", 2: "-", 3: "7"}
    assert watch.system_ids() == {3: 7}  # only those heard on a link of the GCS's own
