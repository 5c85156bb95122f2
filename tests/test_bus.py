"""The Zenoh bus adapter: real sessions on loopback (multicast scouting off, explicit tcp
endpoints on free ports), the admission filter and its counters."""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from agent.bus import (
    Bus,
    BusConfigError,
    BusSettings,
    RateLimitedWarner,
    StateFilter,
    parse_endpoints,
    wire,
    zenoh_config,
)
from agent.bus.session import close_quietly
from gcs.launch import free_port
from gcs.router import open_router
from tests.support.bus import SWARM, exchange, state, wait_until
from tests.support.hostile import forge_state, schema3_state

DIAG = wire.DiagMessage(1, 0, 0, "guiding", 0.0, 0.0, "solved", False, False, 0, (), (), 0)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def pair() -> Iterator[tuple[Bus, Bus]]:
    pa, pb = free_port(), free_port()
    a = Bus(
        BusSettings(listen=(f"tcp/127.0.0.1:{pa}",)), SWARM, 1, time.monotonic, forget_after_s=5.0
    )
    b = Bus(
        BusSettings(listen=(f"tcp/127.0.0.1:{pb}",), connect=(f"tcp/127.0.0.1:{pa}",)),
        SWARM,
        2,
        time.monotonic,
        forget_after_s=5.0,
    )
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def test_config_from_flags_turns_multicast_and_gossip_off() -> None:
    settings = BusSettings(listen=("tcp/127.0.0.1:7447",), connect=("tcp/127.0.0.1:7448",))
    cfg = zenoh_config(settings)
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"
    assert "tcp/127.0.0.1:7448" in cfg.get_json("connect/endpoints")
    assert cfg.get_json("mode") == '"peer"'
    default = zenoh_config(BusSettings())
    assert default.get_json("mode") == '"peer"'
    with pytest.raises(BusConfigError):
        BusSettings(mode="client")
    with pytest.raises(BusConfigError):
        BusSettings(connect=("localhost",))
    assert parse_endpoints(["tcp/a:1,tcp/b:2", "tcp/c:3"]) == ("tcp/a:1", "tcp/b:2", "tcp/c:3")


@pytest.mark.slow
def test_two_sessions_exchange_states_both_ways(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    got_b = exchange(a, b, state(1, 0))
    assert got_b[0].id == 1 and got_b[0].x == 10.0
    got_a = exchange(b, a, state(2, 0))
    assert got_a[0].id == 2
    # Own publications are not heard back as peers (nor counted as spoofs).
    assert all(s.id != 1 for s, _ in a.take_states())
    assert a.rejected().get("spoofed_own_id", 0) == 0


@pytest.mark.slow
def test_hostile_payloads_are_rejected_and_counted(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    exchange(a, b, state(1, 0))  # link up
    key1 = wire.state_key(SWARM, 1)
    good = wire.encode_state(state(1, 100))
    hostile = [
        (key1, b"\x00\x01garbage"),
        (key1, good[: len(good) // 2]),
        (key1, schema3_state(state(1, 100))),  # an agent of the JSON schema 3
        (key1, forge_state(state(1, 100), version=99)),
        (key1, forge_state(state(1, 101), x=5 * 10**8)),  # 5000 km, as no encoder sends
        (wire.state_key(SWARM, 2), wire.encode_state(state(2, 1))),  # claims b's own id
        (wire.state_key(SWARM, 7), wire.encode_state(state(1, 102))),  # key says 7, body 1
        (key1, wire.encode_diag(DIAG)),
    ]
    for key, payload in hostile:
        a.put_raw(key, payload)
    a.publish_state(state(1, 200))
    a.publish_state(state(1, 199))  # out of order
    a.publish_state(state(1, 200))  # replay
    a.publish_state(state(1, 201, x=-3.0))  # sentinel
    seen: list[wire.StateMessage] = []

    def sentinel() -> bool:
        seen.extend(s for s, _ in b.take_states())
        return any(s.seq == 201 for s in seen)

    wait_until(sentinel, 30.0)  # generous: a loaded machine delays delivery, never loses it
    rejected = b.rejected()
    assert rejected["malformed"] == 2
    assert rejected["version"] == 2
    assert rejected["out_of_range"] == 1
    assert rejected["spoofed_own_id"] == 1
    assert rejected["key_mismatch"] == 1
    assert rejected["wrong_kind"] == 1
    assert rejected["replay"] == 2
    assert [s.seq for s in seen if s.seq >= 100] == [200, 201]
    assert all(math.isfinite(s.x) for s in seen)


@pytest.mark.slow
def test_a_batch_of_diagnostics_arrives_as_its_ticks(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    exchange(a, b, state(1, 0))
    diags = b.subscribe_diags(64)
    batch = [
        wire.DiagMessage(1, 10 + i, 200 * i, "guiding", 1.0, 0.5, "solved", i == 1, False, 1,
                         (2,), ((1.0, 2.0),) if i == 2 else (), i, slack_ticks=1)
        for i in range(3)
    ]  # fmt: skip
    deadline = time.monotonic() + 10.0
    while not diags.drain():  # until the subscription has reached a
        assert time.monotonic() < deadline, "no diag crossed the bus"
        a.publish_diag(DIAG)
        time.sleep(0.05)
    time.sleep(0.2)
    diags.drain()
    a.put_raw(wire.diag_key(SWARM, 1), b"garbage")
    a.publish_diags(batch)
    a.publish_diag(DIAG)
    got: list[wire.DiagMessage] = []

    def four() -> bool:
        got.extend(diags.drain())
        return len(got) >= 4

    wait_until(four, 10.0)
    assert got == [*wire.quantise_diags(batch), DIAG]
    assert diags.rejected == 1


@pytest.mark.slow
def test_mission_and_commands_cross_the_bus(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    exchange(a, b, state(1, 0))
    mission = wire.MissionMessage("m1", (1.0, 2.0), (), 30.0, (40.0, 14.0, 0.0), 20.0)
    a.put_raw(wire.mission_key(SWARM), b"garbage")
    a.put_raw(wire.command_key(SWARM), wire.encode_command(wire.CommandMessage("abort", 9)))
    a.put_raw(wire.command_key(SWARM), wire.encode_command(wire.CommandMessage("abort", 2)))
    a.put_raw(wire.mission_key(SWARM), wire.encode_mission(mission))
    wait_until(lambda: b.mission() is not None, 10.0)
    assert b.mission() == mission
    wait_until(lambda: bool(b._commands), 5.0)
    assert b.take_commands() == [wire.CommandMessage("abort", 2)]  # not the one for agent 9
    assert b.rejected()["mission_malformed"] == 1


@pytest.mark.slow
def test_peers_vehicle_models_cross_the_bus_under_their_own_key(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    exchange(a, b, state(1, 0))
    model = wire.VehicleMessage(1, "ArduCopter parameters", {}, 2.5, 5.0, 30.0, 10.0, 0.7)
    a.put_raw(wire.vehicle_key(SWARM, 1), wire.encode_vehicle(dataclasses.replace(model, id=4)))
    a.put_raw(wire.vehicle_key(SWARM, 1), b"garbage")
    a.put_raw(wire.vehicle_key(SWARM, 2), wire.encode_vehicle(dataclasses.replace(model, id=2)))
    a.publish_vehicle(model)
    heard: list[wire.VehicleMessage] = []
    wait_until(lambda: bool(heard.extend(b.take_vehicles()) or heard), 10.0)
    assert heard == [model]  # not the one under another's key, nor b's own id
    rejected = b.rejected()
    assert rejected["vehicle_key_mismatch"] == 1 and rejected["vehicle_malformed"] == 1


def test_filter_replay_window_and_restart() -> None:
    clock = Clock()
    f = StateFilter(own_id=1, clock=clock, forget_after_s=3.0)
    key = wire.state_key("s", 2)
    assert f.admit(key, wire.encode_state(state(2, 10))) is not None
    assert f.admit(key, wire.encode_state(state(2, 10))) is None
    assert f.admit(key, wire.encode_state(state(2, 3))) is None
    clock.now = 2.0
    assert f.admit(key, wire.encode_state(state(2, 11))) is not None
    assert f.admit(key, wire.encode_state(state(2, 10**9))) is None  # forged jump
    assert f.admit(key, wire.encode_state(state(2, 12))) is not None  # the real sender goes on
    clock.now = 5.5  # silent for longer than forget_after_s: a restarted agent may start over
    assert f.admit(key, wire.encode_state(state(2, 0))) is not None
    assert f.rejected == {"replay": 2, "seq_jump": 1}
    assert f.accepted == 4


def test_warnings_are_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    warner = RateLimitedWarner(logging.getLogger("t"), clock, interval_s=5.0)
    with caplog.at_level(logging.WARNING):
        results = [warner.warn("malformed", "x") for _ in range(1000)]
        clock.now = 6.0
        results.append(warner.warn("malformed", "x"))
        results.append(warner.warn("replay", "y"))
    assert results.count(True) == 3
    assert "+999 more" in caplog.records[1].getMessage()


@pytest.mark.slow
def test_client_mode_through_a_listening_node() -> None:
    # No zenohd here: a listening peer stands in for the router a client connects to.
    port = free_port()
    with (
        Bus(BusSettings(listen=(f"tcp/127.0.0.1:{port}",)), SWARM, 1, time.monotonic, 5.0) as hub,
        Bus(
            BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",)),
            SWARM, 2, time.monotonic, 5.0,
        ) as client,
    ):  # fmt: skip
        assert exchange(client, hub, state(2, 0))[0].id == 2


def test_client_mode_without_a_router_fails_after_its_connect_timeout() -> None:
    began = time.monotonic()
    with pytest.raises(BusConfigError, match="cannot open"):
        Bus(
            BusSettings(
                mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",),
                client_connect_timeout_s=2.0,
            ),
            SWARM, 2, time.monotonic, 5.0,
        )  # fmt: skip
    assert 1.5 < time.monotonic() - began < 15.0


def test_a_client_started_before_its_router_joins_it_when_it_comes_up() -> None:
    # Zenoh's own client default gives up at the first failed dial (the lab at 30 % loss: 4
    # of 10 agents exited so); ours dials again until its connect timeout.
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sessions: list[zenoh.Session] = []
    router = threading.Timer(
        2.0, lambda: sessions.append(open_router(BusSettings(mode="router", listen=(endpoint,))))
    )
    router.start()
    try:
        began = time.monotonic()
        settings = BusSettings(mode="client", connect=(endpoint,), client_connect_timeout_s=20.0)
        with (
            Bus(settings, SWARM, 2, time.monotonic, 5.0) as client,
            Bus(dataclasses.replace(settings), SWARM, 3, time.monotonic, 5.0) as other,
        ):
            assert time.monotonic() - began > 1.5  # it waited for the router
            assert exchange(client, other, state(2, 0))[0].id == 2
    finally:
        router.join()
        for session in sessions:
            close_quietly([], session)


def test_a_close_that_times_out_is_logged_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    # Seen in the network lab at 30 % loss: Zenoh's close handshake timed out, the ZError
    # escaped the GCS's ending and its summary was never written. Zenoh cannot be made to time
    # out on demand here, so the session and publisher stand in for it.
    class TimesOut:
        closed = undeclared = False

        def close(self) -> None:
            self.closed = True
            raise zenoh.ZError("close operation timed out!")

        def undeclare(self) -> None:
            self.undeclared = True
            raise zenoh.ZError("undeclare timed out")

    session, publisher = TimesOut(), TimesOut()
    with caplog.at_level(logging.WARNING):
        close_quietly([publisher], session)
    assert session.closed and publisher.undeclared
    assert "did not close cleanly" in caplog.text and "undeclare failed" in caplog.text
