"""The simulator's communication model: range, latency and loss decide what reaches each agent's
own peer table, which then ages what it heard exactly as on board."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.bus.wire import StateMessage
from agent.decision import Guidance
from agent.guidance.threats import uncertainty_cap
from agent.mission import MissionSpec
from agent.peers import (
    LOST_TRACK_S,
    PEER_BRAKE_MPS2,
    PEER_DROP_S,
    PEER_FORGET_S,
    PEER_STALE_S,
    PeerTable,
)
from agent.scenario import Scenario, SimOptions, SwarmSpec
from gcs.sim import LinkModel, Measured, SimBus, _broadcast, simulate
from tests.support.decisions import Own
from tests.support.strategies import property_settings

DT = 0.2

STOP_X = 5.0 * PEER_DROP_S + 5.0**2 / (2.0 * PEER_BRAKE_MPS2)
"""Where a peer last heard at x = 0 flying east at 5 m/s comes to rest: its last setpoint
flown for the guided timeout, then a stop."""


def bus(n: int, **links: float) -> SimBus:
    return SimBus(LinkModel.uniform(n, **links), DT, np.random.default_rng(0), 125)


def broadcast(tick: int, xs: list[float]) -> list[StateMessage]:
    return _broadcast(tick, 0.2 * tick, [Measured(x, 0.0, 5.0, 0.0, 5.0, 0.0) for x in xs])


def delivered(link: SimBus, tick: int, xs: list[float]) -> list[tuple[int, int, float]]:
    """(receiver row, sender id, sender x) of what arrives at this tick."""
    return sorted((r, m.id, m.x) for r, m in link.deliver(broadcast(tick, xs)))


def test_range_limits_who_is_heard() -> None:
    ranged = bus(3, comm_range_m=100.0)
    # 1 and 2 hear each other (80 m); 3 is out of everyone's range; nobody hears itself.
    assert delivered(ranged, 0, [0.0, 80.0, 300.0]) == [(0, 2, 80.0), (1, 1, 0.0)]


def test_latency_delivers_old_states() -> None:
    slow = bus(2, latency_s=2 * DT)
    assert delivered(slow, 0, [0.0, 50.0]) == []
    assert delivered(slow, 1, [0.0, 51.0]) == []
    assert delivered(slow, 2, [0.0, 52.0]) == [(0, 2, 50.0), (1, 1, 0.0)]  # two ticks old
    assert delivered(slow, 3, [0.0, 53.0]) == [(0, 2, 51.0), (1, 1, 0.0)]


def test_lost_messages_leave_the_peer_predicted_then_lost() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S)
    lossless = bus(2)
    for receiver, state in lossless.deliver(broadcast(0, [0.0, 50.0])):
        if receiver == 0:
            table.update(state, 0.0)
    lost = bus(2, loss_probability=1.0)
    assert delivered(lost, 1, [0.0, 51.0]) == []  # nothing more arrives
    view = table.view(PEER_STALE_S)
    assert view.ids.tolist() == [2] and not view.stale[0]
    assert view.positions[0, 0] == pytest.approx(50.0 + 5.0 * PEER_STALE_S)  # extrapolated
    assert table.view(PEER_STALE_S + 0.01).stale.tolist() == [True]
    view = table.view(PEER_DROP_S + 0.01)
    assert view.ids.tolist() == [] and view.lost_ids.tolist() == [2]  # a static threat now
    assert view.tracked.tolist() == [2]  # lost while it flew: tracked a while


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


# ---------------------------------------------------------------- the peer model: age, silence


def state(x: float, vx: float = 5.0, *, seq: int, sent_s: float, agent_id: int = 2) -> StateMessage:
    return StateMessage(
        agent_id, seq, round(1e3 * sent_s), x, 0.0, 0.0, 0.0, 0.0, abs(vx), 0.0, vx, 0.0,
        "guiding",
    )  # fmt: skip


def test_a_late_state_is_aged_from_when_it_was_measured_on_a_shared_clock() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    table.update(state(100.0, seq=1, sent_s=10.0), heard_s=11.0)  # 1 s latency
    view = table.view(11.0)
    assert view.ages.tolist() == pytest.approx([1.0])
    assert view.positions[0, 0] == pytest.approx(105.0)  # predicted to now, latency included
    assert not view.stale[0]  # heard just now: old, not silent
    assert table.view(11.0 + PEER_STALE_S + 0.01).stale.tolist() == [True]
    # A steady link, however slow, never makes a peer stale or lost.
    for k in range(2, 30):
        table.update(state(100.0 + k, seq=k, sent_s=10.0 + 0.2 * k), heard_s=11.0 + 0.2 * k)
        view = table.view(11.0 + 0.2 * k)
        assert view.ids.tolist() == [2] and not view.stale.any()
        assert view.ages[0] == pytest.approx(1.0)


def test_on_their_own_clocks_a_peer_s_extra_delay_is_seen_not_its_base_latency() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S)  # the agent's default: clocks unknown
    boot = 1234.5  # the peer's clock is this far ahead of ours
    for seq, (sent, delay) in enumerate([(0.0, 0.3), (0.2, 0.2), (0.4, 0.25), (0.6, 0.7)], 1):
        table.update(state(0.0, seq=seq, sent_s=boot + sent), heard_s=sent + delay)
    # The least delay seen (0.2 s) is taken for the clock offset; the last state came 0.5 s
    # later than that, so it is 0.5 s old when heard.
    view = table.view(1.3)
    assert view.ages[0] == pytest.approx(0.5, abs=2e-3)
    assert view.positions[0, 0] == pytest.approx(2.5, abs=0.01)


def test_own_clock_estimate_follows_a_drifting_clock_and_a_reboot() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S)
    drift = 2e-4  # the peer's clock runs 200 ppm slow
    for k in range(1, 5001):  # 1000 s at 5 Hz, 0.1 s latency
        t = 0.2 * k
        table.update(state(0.0, seq=k, sent_s=50.0 + t * (1.0 - drift)), heard_s=t + 0.1)
    assert table.view(1000.1).ages[0] < 0.01  # no age built up by the drift
    # It reboots (clock and sequence from 0) after a silence longer than the drop time.
    table.update(state(0.0, seq=1, sent_s=1.0), heard_s=1005.0)
    assert table.view(1005.0).ages[0] == pytest.approx(0.0)


@property_settings(max_examples=100)
@given(
    delays=st.lists(st.floats(0.0, 2.0), min_size=1, max_size=20),
    boot=st.floats(0.0, 1e4),
    clock=st.sampled_from(["shared", "own"]),
)
def test_a_state_is_never_younger_than_its_silence(
    delays: list[float], boot: float, clock: Literal["shared", "own"]
) -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock=clock)
    offset = 0.0 if clock == "shared" else boot
    heard = 0.0
    for k, delay in enumerate(delays, 1):
        sent = 0.2 * k
        heard = max(heard, sent + delay)
        table.update(state(0.0, seq=k, sent_s=offset + sent), heard_s=heard)
        view = table.view(heard + 0.1)
        if view.ids.size:
            assert view.ages[0] >= 0.1 - 1e-9
            if clock == "shared":
                assert view.ages[0] == pytest.approx(heard + 0.1 - round(sent, 3), abs=1e-3)


def test_a_silent_peer_is_lost_as_a_static_threat_and_by_default_never_forgotten() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    table.update(state(0.0, seq=1, sent_s=0.0), heard_s=0.0)
    assert math.isinf(PEER_FORGET_S)
    for later_s in (LOST_TRACK_S + 1.0, 60.0, 3600.0):  # its vehicle held where it stopped
        np.testing.assert_allclose(table.view(later_s).lost[:, :2], [[STOP_X, 0.0]])
    assert table.dropped_total == 1


def test_a_silent_peer_is_predicted_then_lost_as_a_static_threat_then_forgotten() -> None:
    forget_s = LOST_TRACK_S + 10.0
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared", forget_after_s=forget_s)
    table.update(state(0.0, seq=1, sent_s=0.0), heard_s=0.0)
    assert table.view(2.0).positions[0, 0] == pytest.approx(10.0)  # predicted, stale
    view = table.view(PEER_DROP_S + 1.0)
    assert view.ids.tolist() == [] and table.ids() == [] and table.dropped_total == 1
    # Lost: held where it was predicted at the drop time, its state as old as it is.
    assert view.lost_ids.tolist() == [2]
    np.testing.assert_allclose(view.lost, [[STOP_X, 0.0, PEER_DROP_S + 1.0]])
    later = table.view(forget_s - 1.0)
    np.testing.assert_allclose(later.lost[:, :2], [[STOP_X, 0.0]])
    assert table.dropped_total == 1  # counted once
    assert table.view(forget_s + 0.1).lost.shape == (0, 3)  # forgotten
    # Heard again (restarted, sequence from 1): back in the topology.
    table.update(state(40.0, seq=1, sent_s=forget_s + 1.0), heard_s=forget_s + 1.0)
    view = table.view(forget_s + 1.0)
    assert view.ids.tolist() == [2] and view.lost.shape == (0, 3)


def test_a_lost_peer_heard_again_before_it_is_forgotten_rejoins() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    table.update(state(0.0, seq=1, sent_s=0.0), heard_s=0.0)
    assert table.view(5.0).lost_ids.tolist() == [2]
    table.update(state(30.0, seq=2, sent_s=5.5), heard_s=5.5)
    view = table.view(5.5)
    assert view.ids.tolist() == [2] and view.lost_ids.tolist() == []
    assert view.positions[0, 0] == pytest.approx(30.0)


def test_the_decision_step_avoids_a_lost_peer_and_grows_an_old_one() -> None:
    spec = MissionSpec.from_scenario(_open_field())
    own = Own(0.0, 0.0, 0.0, 5.0)  # flying north at 5 m/s
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    # Peer 2 hovered 25 m ahead and went silent 40 s ago (no longer tracked: it is held
    # there); peer 3 hovers 20.6 m away, heard now, its state 1 s old.
    table.update(hovering(2, 0.0, 25.0, sent_s=0.0), heard_s=0.0)
    table.update(hovering(3, 18.0, 10.0, sent_s=39.0), heard_s=40.0)
    view = table.view(40.0)
    assert view.lost_ids.tolist() == [2] and view.ids.tolist() == [3]
    decision = Guidance(1, spec).step(own, view)
    assert decision.result is not None
    threats = decision.result.threats
    by_index = {t.index: t for t in threats}
    base = 2.0 * spec.params.aircraft_radius_m + spec.params.threat_margin_m
    # Row 0 of the others is peer 3 (1 s old: grown by a 1^2 / 2); row 1 the lost peer 2.
    a = spec.params.accel_normal_max_mps2
    assert by_index[0].radius == pytest.approx(base + 0.5 * a)
    assert by_index[1].radius == pytest.approx(base + uncertainty_cap(spec.params))
    np.testing.assert_allclose(by_index[1].centres, np.tile([0.0, 25.0], (11, 1)))
    # The clearance that orders the threats counts the growth too.
    r, cap = spec.params.aircraft_radius_m, uncertainty_cap(spec.params)
    assert by_index[1].clearance == pytest.approx(25.0 - 2.0 * r - cap)


def hovering(agent_id: int, x: float, y: float, *, sent_s: float) -> StateMessage:
    return StateMessage(
        agent_id, 1, round(1e3 * sent_s), x, y, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "guiding"
    )


def _open_field() -> Scenario:
    return Scenario(
        name="open", duration_s=60.0, target=(0.0, 500.0), arrival_radius_m=10.0,
        swarm=SwarmSpec(n=3, start=(0.0, 0.0), start_radius_m=40.0),
    )  # fmt: skip
