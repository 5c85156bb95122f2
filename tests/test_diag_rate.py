"""Diagnostics at a rate fit for a shared link: the agent batches its ticks (`--diag-hz`),
flushes them before a change of status, and carries running counts; the GCS counts the same
whether the diags come every tick, a second apart or some never, and its flight metrics get each
frame's commands even when the diag comes after the frame."""

from __future__ import annotations

import math
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest

from agent import frames
from agent.bus import wire
from agent.cli import CliError, build_parser, config_from_args
from agent.config import DEFAULT_DIAG_HZ, AgentConfig, ticks_per_diag
from agent.guidance.qp import SolveStatus
from agent.loop import Agent
from agent.mavlink.messages import OwnState
from agent.scenario import load_scenario
from gcs.live import AgentProcesses, DiagLog, LiveRun, MavlinkWatch
from gcs.metrics import CommandLimits, RunMetrics
from gcs.record import RunRecorder

S1_N3 = Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "s1_n3.toml"


def test_ticks_per_diag() -> None:
    assert ticks_per_diag(DEFAULT_DIAG_HZ, 0.2) == 5
    assert ticks_per_diag(5.0, 0.2) == ticks_per_diag(50.0, 0.2) == 1  # one per tick
    assert ticks_per_diag(2.0, 0.2) == 2  # 2.5 ticks: rounded to even
    assert ticks_per_diag(1e-6, 0.2) == wire.MAX_DIAG_TICKS


def test_cli_diag_rate() -> None:
    base = ["--id", "1", "--mavlink", "udpout:127.0.0.1:5760"]
    assert config_from_args(build_parser().parse_args(base)).diag_hz == DEFAULT_DIAG_HZ
    assert config_from_args(build_parser().parse_args([*base, "--diag-hz", "5"])).diag_hz == 5.0
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(CliError, match="--diag-hz"):
            config_from_args(build_parser().parse_args([*base, "--diag-hz", bad]))


class _Bus:
    """What the agent publishes, in order."""

    def __init__(self) -> None:
        self.out: list[tuple[str, Any]] = []

    def publish_state(self, state: wire.StateMessage) -> None:
        self.out.append(("state", state))

    def publish_diags(self, batch: list[wire.DiagMessage]) -> None:
        wire.encode_diags(batch)  # it must encode
        self.out.append(("diags", list(batch)))

    def rejected(self) -> dict[str, int]:
        return {"replay": 2}

    def close(self) -> None:
        pass


def _agent(diag_hz: float) -> tuple[Agent, _Bus]:
    bus = _Bus()
    link = SimpleNamespace(fix=None, heartbeat=None, close=lambda: None)
    agent = Agent(
        AgentConfig(1, "udpout:127.0.0.1:1", None, diag_hz=diag_hz), threading.Event(),
        link_factory=lambda _: cast(Any, link), bus_factory=lambda *_: cast(Any, bus),
    )  # fmt: skip
    agent._ticks_per_diag = ticks_per_diag(diag_hz, 0.2)
    return agent, bus


def _own(ms: int) -> OwnState:
    return OwnState(ms, 1.0, 2.0, 20.0, 3.0, 0.0, 3.0, 0.0, frames.GeoPoint(40.0, 14.0, 20.0))


def _decision(slack: bool) -> Any:
    """What `_publish_diag` reads of a guidance step."""
    solution = SimpleNamespace(
        predicted_positions=[[1.0, 2.0], [3.0, 4.0]], solver_ms=0.5, slack_used=slack,
        fallback=False, status=SolveStatus.SOLVED, active_threats=1,
    )  # fmt: skip
    return SimpleNamespace(
        result=SimpleNamespace(solution=solution, u_speed=0.1, u_heading=-0.2),
        neighbour_ids=(2, 3), v_east=1.0, v_north=0.5, arrived=False, safety_override=False,
    )  # fmt: skip


def _tick(agent: Agent, ms: int) -> None:
    agent.own = _own(ms)
    agent.publish_state()
    agent._publish_diag(agent.own, _decision(slack=True), 2.0)


def test_the_agent_sends_its_ticks_in_batches_and_flushes_them_before_a_new_status() -> None:
    agent, bus = _agent(DEFAULT_DIAG_HZ)
    agent.status = "guiding"
    for i in range(7):
        _tick(agent, 200 * i)
    kinds = [kind for kind, _ in bus.out]
    assert kinds == ["state"] * 5 + ["diags"] + ["state"] * 2  # five ticks, then a batch
    batch = bus.out[5][1]
    assert [d.time_boot_ms for d in batch] == [0, 200, 400, 600, 800]
    assert [d.slack_ticks for d in batch] == [1, 2, 3, 4, 5]  # running, over guiding ticks
    assert batch[-1].predicted == ((1.0, 2.0), (3.0, 4.0))
    assert batch[-1].rejected == {"replay": 2}
    agent.status = "holding"  # the GCS said hold between two ticks
    _tick(agent, 1400)
    kind, flushed = bus.out[8]
    assert kind == "diags" and [d.status for d in flushed] == ["guiding", "guiding"]
    assert bus.out[9][0] == "state" and bus.out[9][1].status == "holding"
    agent.shutdown()  # its last tick goes before the stopped state
    assert [kind for kind, _ in bus.out[10:]] == ["diags", "state"]
    assert bus.out[10][1][-1].status == "holding" and bus.out[10][1][-1].slack_ticks == 7
    assert bus.out[11][1].status == "stopped"


def test_at_the_tick_rate_every_tick_is_its_own_diag() -> None:
    agent, bus = _agent(5.0)
    agent.status = "guiding"
    for i in range(3):
        _tick(agent, 200 * i)
    assert [kind for kind, _ in bus.out] == ["state", "diags"] * 3
    assert all(len(batch) == 1 for kind, batch in bus.out if kind == "diags")


def _diag(
    k: int, ms: int, *, slack: bool = False, told: int = 0, active: int = 0, **more: Any
) -> wire.DiagMessage:
    return wire.DiagMessage(
        k, ms, ms, "guiding", 1.0, 0.5, "solved", slack, False, active, (), (), 0,
        slack_ticks=told, **more,
    )  # fmt: skip


def test_the_gcs_counts_the_same_whether_diags_come_every_tick_seldom_or_some_never() -> None:
    every, seldom, lossy = DiagLog(), DiagLog(), DiagLog()
    told = 0
    for i in range(20):
        slack = i % 3 == 0
        told += slack
        diag = _diag(1, 200 * i, slack=slack, told=told)
        every.add(diag, 0.0)
        if i % 5 == 4:  # one diag of the batch's newest tick only: the others' counts come in it
            seldom.add(diag, 0.0)
        if i not in (3, 6, 9):  # three ticks lost on the way
            lossy.add(diag, 0.0)
    assert every.slack_ticks == seldom.slack_ticks == lossy.slack_ticks == 7
    assert lossy.slack_by_id == {1: 7}
    # Diags that carry no count of their own (made by hand) are counted as heard.
    plain = DiagLog()
    for i in range(4):
        plain.add(_diag(2, 200 * i, slack=True), 0.0)
    assert plain.slack_ticks == 4 and plain.fallback_ticks == 0


def test_a_diag_stays_current_for_its_agents_interval() -> None:
    log = DiagLog()
    log.add(_diag(1, 0), 10.0)
    log.add(_diag(2, 0, interval_ms=5000), 10.0)
    assert set(log.current(10.9)) == {1, 2}
    assert set(log.current(11.5)) == {2}
    assert set(log.current(16.5)) == set()


def _flown(late: bool) -> RunMetrics:
    """Two agents flying east, agent 1 flipping u_psi every tick, agent 2 holding 1 m/s^2;
    late: their diags come in batches of five, a second after the frames of their ticks."""
    scenario = load_scenario(S1_N3)
    watch = MavlinkWatch({}, frames.GeoPoint(40.0, 14.0, 0.0), bus_watched=[1, 2])
    now = [0.0]
    run = LiveRun(
        scenario, cast(AgentProcesses, SimpleNamespace(swarm="t", agents={}, exited=list)),
        cast(Any, None), watch, DiagLog(), cast(RunRecorder, _NoRecorder()), None,
        RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m), clock=lambda: now[0],
    )  # fmt: skip
    run.t0_ms = 1000
    pending: list[wire.DiagMessage] = []
    for tick in range(30):
        ms = 1000 + 200 * tick
        now[0] = ms / 1000.0
        run.time_s = now[0] - 1.0
        positions = np.array([[5.0 * now[0], 50.0 * k] for k in range(2)])
        for k, v in watch.vehicles.items():
            x, y = (float(c) for c in positions[k - 1])
            v.xyz, v.speed, v.heading, v.time_boot_ms = (x, y, 30.0), 5.0, 0.0, ms
        ticks = [
            _diag(1, ms - 20, command=(0.0, 0.5 * (-1) ** tick), interval_ms=1000),
            _diag(2, ms - 50, command=(1.0, 0.0), interval_ms=1000, active=tick % 2),
        ]
        pending += ticks
        if not late or tick % 5 == 4:
            for diag in pending:
                run.diags.add(diag, now[0])
            pending = []
        if late:
            run._record_diags()  # the pump's: a late tick goes into the frames it belongs to
        run.frame(positions)
        if not late:
            run._record_diags()
    return run.metrics


class _NoRecorder:
    def log_diag(self, *args: Any) -> None:
        pass

    def log_event(self, *args: Any, **kw: Any) -> None:
        pass


def test_a_frames_commands_are_its_agents_ticks_even_when_their_diags_come_late() -> None:
    limits = CommandLimits.of(load_scenario(S1_N3).params)
    on_time, late = _flown(late=False), _flown(late=True)
    assert len(on_time.flight) == len(late.flight) == 30
    for a, b in zip(on_time.flight, late.flight, strict=True):
        for column in (3, 4, 5):  # u_V, u_psi, avoiding
            np.testing.assert_array_equal(a[column], b[column])
    reference = on_time.smoothness(limits)
    assert late.smoothness(limits) == reference
    flips = reference["u_psi_sign_changes_per_min"]
    assert flips is not None and math.isclose(flips, 29 / (2 * 29 * 0.2 / 60))

