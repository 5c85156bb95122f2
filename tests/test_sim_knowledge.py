"""The simulator's communication model: range, latency and loss decide what reaches each agent's
own peer table, which then ages what it heard exactly as on board."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agent.bus.wire import StateMessage
from agent.peers import PEER_DROP_S, PEER_STALE_S, PeerTable
from agent.scenario import Scenario, SimOptions, SwarmSpec
from gcs.sim import Measured, SimBus, _broadcast, simulate


def broadcast(tick: int, xs: list[float]) -> list[StateMessage]:
    return _broadcast(tick, 0.2 * tick, [Measured(x, 0.0, 5.0, 0.0, 5.0, 0.0) for x in xs])


def delivered(bus: SimBus, tick: int, xs: list[float]) -> list[tuple[int, int, float]]:
    """(receiver row, sender id, sender x) of what arrives at this tick."""
    return sorted((r, m.id, m.x) for r, m in bus.deliver(broadcast(tick, xs)))


def test_range_limits_who_is_heard() -> None:
    bus = SimBus(3, comm_range_m=100.0, delay_ticks=0, loss_probability=0.0,
                 rng=np.random.default_rng(0))  # fmt: skip
    # 1 and 2 hear each other (80 m); 3 is out of everyone's range; nobody hears itself.
    assert delivered(bus, 0, [0.0, 80.0, 300.0]) == [(0, 2, 80.0), (1, 1, 0.0)]


def test_latency_delivers_old_states() -> None:
    bus = SimBus(2, math.inf, delay_ticks=2, loss_probability=0.0, rng=np.random.default_rng(0))
    assert delivered(bus, 0, [0.0, 50.0]) == []
    assert delivered(bus, 1, [0.0, 51.0]) == []
    assert delivered(bus, 2, [0.0, 52.0]) == [(0, 2, 50.0), (1, 1, 0.0)]  # two ticks old
    assert delivered(bus, 3, [0.0, 53.0]) == [(0, 2, 51.0), (1, 1, 0.0)]


def test_lost_messages_leave_the_peer_predicted_then_forgotten() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S)
    lossless = SimBus(2, math.inf, 0, 0.0, np.random.default_rng(0))
    for receiver, state in lossless.deliver(broadcast(0, [0.0, 50.0])):
        if receiver == 0:
            table.update(state, 0.0)
    lost = SimBus(2, math.inf, 0, 1.0, np.random.default_rng(0))
    assert delivered(lost, 1, [0.0, 51.0]) == []  # nothing more arrives
    view = table.view(PEER_STALE_S)
    assert view.ids.tolist() == [2] and not view.stale[0]
    assert view.positions[0, 0] == pytest.approx(50.0 + 5.0 * PEER_STALE_S)  # extrapolated
    assert table.view(PEER_STALE_S + 0.01).stale.tolist() == [True]
    assert table.view(PEER_DROP_S + 0.01).ids.tolist() == []


@pytest.mark.slow
def test_imperfect_links_still_fly_and_change_the_run() -> None:
    base = Scenario(
        name="links",
        duration_s=20.0,
        target=(0.0, 500.0),
        arrival_radius_m=10.0,
        swarm=SwarmSpec(n=4, start=(0.0, 0.0), start_radius_m=40.0),
    )
    lossy = dataclasses.replace(base, sim=SimOptions(latency_s=0.4, loss_probability=0.3))
    perfect_run = simulate(base, 1).summary
    lossy_run = simulate(lossy, 1).summary
    assert lossy_run["collisions_uav"] == 0 and lossy_run["fallback_ticks"] == 0
    assert lossy_run["min_separation_m"] != perfect_run["min_separation_m"]
