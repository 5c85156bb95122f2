"""Fuzzing (issue 14, deliverable 4), bounded and seeded: `tests.support.fuzz`'s mutants of real
payloads against the bus decoders and their consumers, against the SITL's fleet core and the
agent's MAVLink link in process, and (slow) `benchmarks.bench_fuzz`'s campaign at a small count
against a flying s1_n3 swarm: 0 crashes, 0 hangs, 0 malformed inputs accepted."""

from __future__ import annotations

from collections import Counter

import pytest

from agent.bus import wire
from agent.bus.filters import StateFilter
from agent.mavlink.codec import MavCodec, SigningConfig
from agent.mavlink.messages import AGENT_COMPONENT_ID
from benchmarks.bench_fuzz import run_campaign
from tests.support import fuzz
from tests.support.fleet_sim import HOME, Sim

COUNT = 2000
"""Mutants per target."""
SEED = 14
KEYS = (SigningConfig(bytes(range(32))), SigningConfig(bytes(range(1, 33))))


def test_mutants_are_made_again_from_their_seed_and_index() -> None:
    corpus = fuzz.bus_corpus()
    for kind in fuzz.BUS_KINDS:
        assert fuzz.bus_mutant(corpus, kind, SEED, 7) == fuzz.bus_mutant(corpus, kind, SEED, 7)
        made = {fuzz.bus_mutant(corpus, kind, SEED, i).data for i in range(50)}
        assert len(made) > 40  # and they differ
    packets = fuzz.unsigned(1, AGENT_COMPONENT_ID, fuzz.agent_commands(1, HOME))
    assert fuzz.mavlink_mutant(packets, SEED, 3) == fuzz.mavlink_mutant(packets, SEED, 3)


@pytest.mark.parametrize("kind", fuzz.BUS_KINDS)
def test_bus_mutants_are_refused_or_decode_well_formed(kind: fuzz.BusKind) -> None:
    """Every mutant: refused with a WireError reason, or a message within the schema's bounds
    that its consumer (the mission's parameters, the GCS's diag log) takes without raising."""
    corpus = fuzz.bus_corpus()
    originals = [fuzz.decode_bus(kind, p) for p in corpus[kind]]
    verdicts: Counter[str] = Counter()
    reasons: Counter[str] = Counter()
    admitted = 0
    admission = StateFilter(own_id=1, clock=lambda: 0.0, forget_after_s=3.0)
    for i in range(COUNT):
        mutant = fuzz.bus_mutant(corpus, kind, SEED, i)
        verdict = fuzz.bus_verdict(kind, mutant.data, originals[mutant.origin])
        verdicts[verdict.outcome] += 1
        reasons[verdict.reason] += verdict.outcome == "refused"
        assert verdict.outcome not in ("malformed", "crash"), (i, mutant, verdict)
        if kind == "state":  # what the agent's admission takes is well formed too
            key = wire.state_key("fz", corpus[kind][mutant.origin][2])
            state = admission.admit(key, mutant.data)
            admitted += state is not None
            assert state is None or not fuzz.bus_problems("state", state)
    # The mutations reach past the framing to the field checks, and some stay well formed.
    assert verdicts["refused"] > COUNT / 2 and verdicts["valid"] > 0, verdicts
    assert len([r for r, n in reasons.items() if n]) >= 4, reasons
    assert kind != "state" or admitted > 0


def _telemetry(n: int = 2) -> list[bytes]:
    """Real telemetry of a signed fleet core (what `sitl-fleet` streams)."""
    sim = Sim(n, vehicle_signing=KEYS[:n])
    packets = [p for _ in range(60) for per_vehicle in sim.core.tick() for p in per_vehicle]
    return packets[::5]


def _commands(signing: SigningConfig | None) -> list[bytes]:
    """The agent's own commands to vehicle 1, signed (as a capture 30 s old holds them) or not."""
    messages = fuzz.agent_commands(1, HOME)
    if signing is None:
        return fuzz.unsigned(1, AGENT_COMPONENT_ID, messages)
    codec = MavCodec(1, AGENT_COMPONENT_ID, signing, lambda: 1.7e9 - 30.0)
    return [codec.encode(m) for m in messages]


def test_a_signed_vehicle_takes_no_mavlink_mutant() -> None:
    """The fleet core, signed, flying: no mutant of its telemetry or of the agent's commands
    (signed, unsigned) changes it, raises in it or leaves it malformed."""
    signed = _commands(KEYS[0])
    corpus = _telemetry() + signed + _commands(None)
    twin = fuzz.VehicleShadow(2, KEYS)
    twin.prime(0, signed)
    for i in range(COUNT):
        twin.feed(fuzz.mavlink_mutant(corpus, SEED, i, ids=(1, 2)))
    assert twin.bugs == []
    assert twin.outcomes["refused"] > COUNT / 3 and twin.outcomes["bad"] > COUNT / 5
    # What passes signing is a radio's status (unsigned by design) or the vehicle's own packets.
    assert all("RADIO" in k or "(own)" in k for k in twin.ignored), twin.ignored


def test_an_unsigned_vehicle_takes_only_what_is_addressed_to_it() -> None:
    """Unsigned, the mutants that pass the CRC reach the handlers: nothing raises, nothing is
    left non-finite, and only packets addressed to the vehicle change it."""
    corpus = _telemetry() + _commands(None)
    twin = fuzz.VehicleShadow(2)
    for i in range(COUNT):
        twin.feed(fuzz.mavlink_mutant(corpus, SEED, i, ids=(1, 2)), index=i % 2)
    assert twin.bugs == []
    assert twin.outcomes["changed"] > 0 and twin.outcomes["ignored"] > COUNT / 10, twin.outcomes


def test_the_agents_signed_link_takes_no_mavlink_mutant() -> None:
    """The agent's `MavlinkLink` on a loopback socket, signed, after its vehicle's telemetry:
    no mutant changes what it knows of the vehicle."""
    telemetry = _telemetry()
    corpus = telemetry + _commands(KEYS[0]) + _commands(None)
    with fuzz.LinkShadow(1, KEYS[0]) as twin:
        twin.prime(telemetry)
        for i in range(COUNT):
            twin.feed(fuzz.mavlink_mutant(corpus, SEED, i, ids=(1, 2)))
        assert twin.bugs == []
        assert twin.outcomes["refused"] > COUNT / 3, twin.outcomes


@pytest.mark.slow
def test_a_flying_swarm_survives_a_small_campaign() -> None:
    """The benchmark's campaign, small: 2000 MAVLink mutants to each of the flying fleet, the
    agents' links and a spare unsigned fleet, and 4000 bus mutants of every kind to the agents
    and the GCS's monitor, over 15 s of s1_n3's flight."""
    report = run_campaign(
        4000, 3 * COUNT, seed=SEED, speedup=3.0, baseline=False, to_arrival=False,
        fuzz_for_s=15.0,
    )  # fmt: skip
    assert report.crashes == [] and report.hangs == [] and report.wrongly_accepted == []
    assert all(t.sent > 0 and t.verdicts["refused"] > 0 for t in report.bus.values())
    assert [t.sent for t in report.mavlink.values()] == [COUNT] * 3
    assert set(report.flight.statuses.values()) <= {"guiding", "arrived"}, report.flight
    assert all(code == 0 for code in report.flight.exit_codes.values()), report.flight


def test_the_vehicle_shadow_restores_a_rebooted_vehicles_clock_too() -> None:
    """A reboot mutant restarts a vehicle's clock; the shadow's restore (every 200 mutants) must
    take the clock back with the rest, or the vehicle's time runs negative (a HOME_POSITION that
    cannot be packed, counted as a fault of the SITL: 7 in a campaign, none of them the SITL's)."""
    from agent.mavlink.codec import dialect

    shadow = fuzz.VehicleShadow(2)
    gcs = MavCodec(255, 190)
    sysid = shadow.sim.core.vehicles[0].system_id

    def command(number: int, command_id: int, param1: float) -> fuzz.Mutant:
        msg = dialect.MAVLink_command_long_message(
            sysid, 1, command_id, 0, param1, 0, 0, 0, 0, 0, 0
        )
        return fuzz.Mutant(number, "mavlink", 0, "test", gcs.encode(msg))

    home = dialect.MAV_CMD_GET_HOME_POSITION
    for k in range(100):  # the physics ticks on between mutants
        shadow.feed(command(k, home, 0.0))
    shadow.feed(command(100, dialect.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0))
    for k in range(101, 300):  # past the restore to the state saved before the reboot
        shadow.feed(command(k, home, 0.0))
    assert shadow.sim.core.clock_of(0) >= 0.0
    assert not [bug for bug in shadow.bugs if bug[1] == "fault"], shadow.bugs
