"""The simulator's link model (`gcs.sim.SimBus`, `LinkModel`): what the network lab injects -
loss per link, delay with jitter that never reorders a link, a bandwidth cap per vehicle link
dropping the excess - and nothing more, deterministic for a seed."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.bus.wire import StateMessage, encode_state
from agent.scenario import LinkOptions, Scenario, SimOptions, SwarmSpec
from gcs.sim import (
    FRAMING_BYTES,
    LinkModel,
    Measured,
    SimBus,
    _broadcast,
    simulate,
    state_wire_bytes,
)
from tests.support.strategies import property_settings

DT = 0.2
MESSAGE = 125
"""Bytes a state takes on the wire in these tests (about today's: 49 + framing)."""


def states(tick: int, n: int) -> list[StateMessage]:
    """Every vehicle's state of a tick, the vehicles 10 m apart on a line."""
    return _broadcast(
        tick, DT * tick, [Measured(10.0 * i, 0.0, 5.0, 0.0, 5.0, 0.0) for i in range(n)]
    )


def fly_bus(bus: SimBus, ticks: int) -> list[tuple[int, int, int, int]]:
    """(delivery tick, receiver id, sender id, sender seq) of everything delivered."""
    out = []
    for tick in range(ticks):
        for receiver, state in bus.deliver(states(tick, bus.n)):
            out.append((tick, receiver + 1, state.id, state.seq))
    return out


def make(links: LinkModel, seed: int = 0, message_bytes: int = MESSAGE) -> SimBus:
    return SimBus(links, DT, np.random.default_rng(seed), message_bytes)


def options(n: int, **sim: object) -> LinkModel:
    return LinkModel.from_options(SimOptions(**sim), n)  # type: ignore[arg-type]


def test_a_clean_bus_delivers_everything_at_once() -> None:
    got = fly_bus(make(LinkModel.uniform(3)), 2)
    expected = [(t, r, s, t + 1) for t in range(2) for r in (1, 2, 3) for s in (1, 2, 3) if r != s]
    assert got == expected


def test_loss_share_per_message_and_receiver() -> None:
    bus = make(LinkModel.uniform(6, loss_probability=0.3), seed=4)
    got = fly_bus(bus, 400)
    offered = 400 * 6 * 5
    share = 1.0 - len(got) / offered
    # Binomial: sd = sqrt(0.3 0.7 / 12000) = 0.004.
    assert share == pytest.approx(0.3, abs=0.02)
    assert bus.lost == offered - len(got) and bus.sent == offered


def test_a_listed_link_is_lossy_both_ways_and_compounds_with_another() -> None:
    sim = SimOptions(links=(LinkOptions(ids=(2, 3), loss_probability=0.5),))
    links = LinkModel.from_options(sim, 4)
    # (receiver, sender): 2 <-> 3 crosses both lossy links; 1 <-> 4 neither.
    assert links.loss[1, 2] == links.loss[2, 1] == pytest.approx(0.75)
    assert links.loss[0, 1] == links.loss[1, 0] == links.loss[3, 2] == pytest.approx(0.5)
    assert links.loss[0, 3] == links.loss[3, 0] == 0.0
    got = fly_bus(make(links, seed=1), 1000)
    heard = {(r, s): 0 for r in range(1, 5) for s in range(1, 5) if r != s}
    for _, r, s, _ in got:
        heard[(r, s)] += 1
    assert heard[(1, 4)] == heard[(4, 1)] == 1000
    assert heard[(1, 2)] / 1000 == pytest.approx(0.5, abs=0.05)
    assert heard[(3, 1)] / 1000 == pytest.approx(0.5, abs=0.05)
    assert heard[(2, 3)] / 1000 == pytest.approx(0.25, abs=0.05)


def test_a_listed_link_replaces_the_default_and_keeps_what_it_does_not_set() -> None:
    sim = SimOptions(
        latency_s=0.2, loss_probability=0.1, jitter_s=0.05, bandwidth_bps=1e5,
        links=(LinkOptions(ids=(1,), latency_s=1.0), LinkOptions(ids=(3,), bandwidth_bps=2e4)),
    )  # fmt: skip
    links = LinkModel.from_options(sim, 3)
    assert links.latency_s[1, 0] == links.latency_s[0, 1] == 1.0  # to and from 1
    assert links.latency_s[2, 1] == 0.2
    assert links.loss[1, 0] == links.loss[2, 1] == pytest.approx(0.1)  # loss not set: default
    assert links.jitter_s[0, 2] == 0.05
    assert links.bandwidth_bps.tolist() == [1e5, 1e5, 2e4]


def test_latency_arrives_at_the_first_tick_at_or_after_it() -> None:
    for latency, ticks in [(0.0, 0), (0.1, 1), (0.2, 1), (0.3, 2), (0.4, 2), (0.5, 3), (1.0, 5)]:
        got = fly_bus(make(LinkModel.uniform(2, latency_s=latency)), 12)
        assert {t - (seq - 1) for t, _, _, seq in got} == {ticks}, latency
        assert len(got) == 2 * (12 - ticks)


@property_settings(max_examples=60)
@given(
    n=st.integers(2, 5),
    latency=st.floats(0.0, 1.5),
    jitter=st.floats(0.0, 1.0),
    loss=st.floats(0.0, 0.6),
    seed=st.integers(0, 2**16),
)
def test_jitter_spreads_the_delay_but_never_reorders_a_link(
    n: int, latency: float, jitter: float, loss: float, seed: int
) -> None:
    links = LinkModel.uniform(n, latency_s=latency, loss_probability=loss, jitter_s=jitter)
    bus = make(links, seed)
    got = fly_bus(bus, 60)
    last: dict[tuple[int, int], int] = {}
    earliest = math.ceil(max(latency - jitter, 0.0) / DT - 1e-9)
    latest = math.ceil((latency + jitter) / DT - 1e-9)
    for tick, receiver, sender, seq in got:
        # A later message never overtakes an earlier one on the same link (TCP's order) ...
        assert seq > last.get((receiver, sender), 0)
        last[(receiver, sender)] = seq
        # ... and waiting for it never takes a message beyond its own latest arrival.
        assert earliest <= tick - (seq - 1) <= latest


def test_jitter_makes_late_messages_bunch_up_behind_earlier_ones() -> None:
    bus = make(LinkModel.uniform(2, latency_s=0.3, jitter_s=0.3), seed=3)
    got = fly_bus(bus, 300)
    delays = [t - (seq - 1) for t, r, _, seq in got if r == 1]
    assert set(delays) == {1, 2, 3}  # (0, 0.6] s, rounded up to ticks
    per_tick: dict[int, int] = {}
    for t, r, _, _ in got:
        if r == 1:
            per_tick[t] = per_tick.get(t, 0) + 1
    assert max(per_tick.values()) >= 2  # a late one and the next arrive together


def test_bandwidth_cap_drops_the_excess_each_way() -> None:
    # 2.5 messages a tick on every link, each way: each vehicle's 5 copies overflow its
    # uplink, and what reaches a vehicle may still overflow its downlink.
    cap = 2.5 * MESSAGE * 8 / DT
    bus = make(LinkModel.uniform(6, bandwidth_bps=cap), seed=2)
    got = fly_bus(bus, 200)
    for vehicle in range(1, 7):
        out = sum(1 for g in got if g[2] == vehicle)
        into = sum(1 for g in got if g[1] == vehicle)
        # The bucket holds a tick's budget and one message: never more than the cap.
        assert out <= 2.5 * 200 + 1 and into <= 2.5 * 200 + 1
        assert out >= 0.7 * 2.5 * 200 and into >= 0.7 * 2.5 * 200
    assert bus.capped == 6 * 5 * 200 - len(got)
    assert all(t == seq - 1 for t, _, _, seq in got)  # dropped, not queued
    # Who is dropped is drawn, not always the same receiver.
    assert {r for _, r, s, _ in got if s == 1} == {2, 3, 4, 5, 6}


def test_bandwidth_cap_on_one_link_limits_what_it_sends_and_receives() -> None:
    sim = SimOptions(links=(LinkOptions(ids=(1,), bandwidth_bps=MESSAGE * 8 / DT),))
    bus = make(LinkModel.from_options(sim, 4), seed=5)
    got = fly_bus(bus, 100)
    from_1 = [g for g in got if g[2] == 1]
    to_1 = [g for g in got if g[1] == 1]
    others = [g for g in got if 1 not in (g[1], g[2])]
    assert len(from_1) == pytest.approx(100, abs=2)  # one copy a tick out of three
    assert len(to_1) == pytest.approx(100, abs=2)  # one state a tick out of three
    assert len(others) == 100 * 3 * 2  # the other links are not capped
    per_tick = {t: sum(1 for g in to_1 if g[0] == t) for t in range(100)}
    assert max(per_tick.values()) <= 2


def test_no_cap_means_no_drop() -> None:
    bus = make(LinkModel.uniform(4, bandwidth_bps=math.inf), seed=2)
    assert len(fly_bus(bus, 10)) == 4 * 3 * 10 and bus.capped == 0


def test_the_message_size_is_the_wire_s_own() -> None:
    state = states(0, 1)[0]
    assert state_wire_bytes() - FRAMING_BYTES == len(encode_state(state))
    assert state_wire_bytes() <= 64 + FRAMING_BYTES  # issue 13's bound on the payload


def test_the_same_seed_gives_the_same_deliveries_and_another_does_not() -> None:
    links = options(
        5, latency_s=0.3, jitter_s=0.2, loss_probability=0.3, bandwidth_bps=3 * MESSAGE * 8 / DT
    )
    first, again, other = (fly_bus(make(links, seed=s), 80) for s in (7, 7, 8))
    assert first == again and first != other


def old_bus_deliveries(
    n: int, delay_ticks: int, loss: float, seed: int, ticks: int
) -> list[tuple[int, int, int, int]]:
    """What the simulator's bus did before the link model (a fixed delay in whole ticks and
    loss per receiver, drawn when delivered), for the results of older configs."""
    rng = np.random.default_rng(seed)
    sent: deque[list[StateMessage]] = deque(maxlen=delay_ticks + 1)
    out = []
    for tick in range(ticks):
        sent.append(states(tick, n))
        if len(sent) <= delay_ticks:
            continue
        received = np.ones((n, n), dtype=bool)
        if loss > 0.0:
            received &= rng.random((n, n)) >= loss
        np.fill_diagonal(received, False)
        for receiver, sender in zip(*np.nonzero(received), strict=True):
            out.append((tick, int(receiver) + 1, int(sender) + 1, sent[0][sender].seq))
    return out


@pytest.mark.parametrize(("latency", "loss"), [(0.0, 0.3), (0.4, 0.3), (1.0, 0.5), (0.6, 0.0)])
def test_older_configs_keep_their_deliveries(latency: float, loss: float) -> None:
    bus = make(LinkModel.uniform(5, latency_s=latency, loss_probability=loss), seed=11)
    assert fly_bus(bus, 40) == old_bus_deliveries(5, round(latency / DT), loss, 11, 40)


def test_range_still_limits_who_is_heard_with_the_rest() -> None:
    links = LinkModel.uniform(3, comm_range_m=15.0, latency_s=0.2)
    got = fly_bus(make(links), 3)
    assert {(r, s) for _, r, s, _ in got} == {(1, 2), (2, 1), (2, 3), (3, 2)}  # 10 m apart


@pytest.mark.slow
def test_a_swarm_flies_impaired_links_about_as_it_flies_clean_ones() -> None:
    """30 % loss, 1 s +- 0.2 s latency, a cap of 3 states a tick on every link and one link
    losing half of its messages more: the states arrive late, thinned and bunched, and the
    swarm still flies to the target as straight and nearly as fast as on clean links, since
    every peer is aged from when it was measured (before, its delayed positions turned the
    field's mesh and the swarm circled: path 2.4 times the straight line, no arrival)."""
    base = Scenario(
        name="links", duration_s=150.0, target=(0.0, 400.0), arrival_radius_m=20.0,
        swarm=SwarmSpec(n=5, start=(0.0, 0.0), start_radius_m=60.0),
    )  # fmt: skip
    impaired = SimOptions(
        latency_s=1.0, loss_probability=0.3, jitter_s=0.2, bandwidth_bps=3 * MESSAGE * 8 / DT,
        links=(LinkOptions(ids=(2,), loss_probability=0.5),),
    )  # fmt: skip
    clean = simulate(base, 1).summary
    run = simulate(dataclasses.replace(base, sim=impaired), 1).summary
    clean_t, t = clean["time_to_target_s"], run["time_to_target_s"]
    path = run["smoothness"]["path_ratio_mean"]
    assert clean_t is not None and t is not None  # both arrived
    separation = run["min_separation_m"]
    assert path is not None and separation is not None
    assert run["collisions_uav"] == 0 and run["fallback_ticks"] == 0
    assert separation > 2.0 * base.params.aircraft_radius_m + 5.0
    assert t <= 1.25 * clean_t
    assert path < 1.4
