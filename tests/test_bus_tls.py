"""Bus authentication: Zenoh mutual TLS with certificates from `gcs.certs`, real sessions on
loopback (tls endpoints on free ports, multicast scouting off). Members of one CA exchange
states; sessions with another CA's certificate, with no certificate or with no TLS at all do not
get through, checked over a window in which a member's states keep arriving. The access control
written with the certificates lets a member publish only its own keys: a vehicle's certificate
cannot speak for another vehicle nor send the GCS's commands."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import stat
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID

from agent.bus import Bus, BusSettings, wire
from agent.bus.access import member_publications
from gcs.certs import make_swarm_certificates, zenoh_tls_config
from gcs.cli import EXIT_BAD_INPUT, EXIT_OK, main
from gcs.launch import free_port
from tests.support.bus import SWARM, exchange, state

WARMUP_SEQ_END = 600
"""`exchange` (deadline 10 s, a put every 20 ms) publishes seq numbers below this; windows start
here, which is within the bus filter's allowed jump (1000) of anything it sent."""
WINDOW_S = 3.0
"""How long outsiders get: Zenoh retries a refused connect at about 0, 0.5 and 2.5 s."""
PATH_KEYS = (
    "root_ca_certificate",
    "listen_private_key",
    "listen_certificate",
    "connect_private_key",
    "connect_certificate",
)


def open_bus(own_id: int, config: Path | None, *, listen: int = 0, connect: int = 0) -> Bus:
    return Bus(
        BusSettings(
            listen=(f"tls/127.0.0.1:{listen}",) if listen else (),
            connect=(f"tls/127.0.0.1:{connect}",) if connect else (),
            config_file=config,
        ),
        SWARM, own_id, time.monotonic, forget_after_s=5.0,
    )  # fmt: skip


def write_config(path: Path, tls: dict[str, object]) -> Path:
    path.write_text(json.dumps(tls))
    return path


def heard_during_window(
    receiver: Bus, senders: list[Bus], also: Callable[[int], None] | None = None
) -> dict[int, list[float]]:
    """Every sender publishes every 50 ms for WINDOW_S (and `also(seq)` runs each round);
    {sender id: receive times (monotonic)} of what the receiver accepted."""
    heard: dict[int, list[float]] = {}
    seq = WARMUP_SEQ_END
    end = time.monotonic() + WINDOW_S
    while time.monotonic() < end:
        for sender in senders:
            sender.publish_state(state(sender.own_id, seq))
        if also is not None:
            also(seq)
        seq += 1
        time.sleep(0.05)
        for msg, at in receiver.take_states():
            heard.setdefault(msg.id, []).append(at)
    return heard


def spoof_state_of(spoofer: Bus, victim_id: int) -> Callable[[int], None]:
    """`also` for `heard_during_window`: the spoofer publishes a well-formed state of
    `victim_id` on the victim's own key, which the receiver's StateFilter would accept."""
    return lambda seq: spoofer.put_raw(
        wire.state_key(SWARM, victim_id), wire.encode_state(state(victim_id, seq))
    )


@pytest.fixture
def swarm(tmp_path: Path) -> dict[str, Path]:
    return make_swarm_certificates(
        tmp_path / "swarm", ["gcs", "agent-1", "agent-2", "agent-3", "observer"]
    )


@pytest.fixture
def listener(swarm: dict[str, Path]) -> Iterator[tuple[Bus, int]]:
    port = free_port()
    with open_bus(1, swarm["agent-1"], listen=port) as bus:
        yield bus, port


@pytest.mark.slow
def test_members_of_one_ca_exchange_states(
    swarm: dict[str, Path], listener: tuple[Bus, int]
) -> None:
    a, port = listener
    with open_bus(2, swarm["agent-2"], connect=port) as b:
        assert exchange(b, a, state(2, 0))[0].id == 2
        assert exchange(a, b, state(1, 0))[0].id == 1


@pytest.mark.slow
def test_a_vehicle_certificate_cannot_speak_for_another_vehicle(
    swarm: dict[str, Path], listener: tuple[Bus, int]
) -> None:
    a, port = listener
    with (
        open_bus(3, swarm["agent-3"], connect=port) as captured,
        open_bus(7, swarm["observer"], connect=port) as observer,
    ):
        exchange(captured, a, state(3, 0))  # its link is up, its own states get through
        # The observer subscribes: agent-1's states reach it (routing to subscribers works).
        assert exchange(a, observer, state(1, 0))[0].id == 1
        began = time.monotonic()
        heard = heard_during_window(a, [captured, observer], also=spoof_state_of(captured, 5))
        assert set(heard) == {3}, f"accepted from agent-3's or the observer's session: {heard}"
        assert len(heard[3]) >= 5 and max(heard[3]) > began + WINDOW_S - 0.5
        assert a.rejected() == {}  # refused by Zenoh's ACL, never seen by the bus's filter


@pytest.mark.slow
def test_without_access_control_a_member_can_spoof(tmp_path: Path) -> None:
    # The same spoof as above with access_control=False gets through: the ACL is what stops it.
    open_swarm = make_swarm_certificates(
        tmp_path / "open", ["agent-1", "agent-3"], access_control=False
    )
    assert "access_control" not in json.loads(open_swarm["agent-1"].read_text())
    port = free_port()
    with (
        open_bus(1, open_swarm["agent-1"], listen=port) as a,
        open_bus(3, open_swarm["agent-3"], connect=port) as captured,
    ):
        exchange(captured, a, state(3, 0))
        spoof = spoof_state_of(captured, 5)
        got: list[wire.StateMessage] = []
        deadline = time.monotonic() + 10.0
        seq = WARMUP_SEQ_END
        while not any(m.id == 5 for m in got):
            assert time.monotonic() < deadline, "the spoofed state never arrived"
            spoof(seq)
            seq += 1
            time.sleep(0.02)
            got.extend(m for m, _ in a.take_states())


@pytest.mark.slow
def test_only_the_gcs_certificate_commands_the_swarm(
    swarm: dict[str, Path], listener: tuple[Bus, int]
) -> None:
    a, port = listener
    mission = wire.MissionMessage("real", (100.0, 0.0), (), 5.0, (40.0, 14.0, 0.0), 20.0)
    forged = wire.MissionMessage("forged", (-100.0, 0.0), (), 5.0, (40.0, 14.0, 0.0), 20.0)
    abort, go = (wire.encode_command(wire.CommandMessage(a)) for a in ("abort", "go"))
    with (
        open_bus(100, swarm["gcs"], connect=port) as gcs,
        open_bus(3, swarm["agent-3"], connect=port) as captured,
    ):
        exchange(captured, a, state(3, 0))  # agent-3's link is up
        assert exchange(a, gcs, state(1, 0))[0].id == 1  # the GCS hears the agents
        commands: list[wire.CommandMessage] = []
        missions: set[str] = set()
        deadline = time.monotonic() + 10.0
        end = None
        while end is None or time.monotonic() < end:
            assert time.monotonic() < deadline, "the GCS's command never arrived"
            captured.put_raw(wire.command_key(SWARM), abort)
            captured.put_raw(wire.mission_key(SWARM), wire.encode_mission(forged))
            gcs.put_raw(wire.command_key(SWARM), go)
            gcs.put_raw(wire.mission_key(SWARM), wire.encode_mission(mission))
            time.sleep(0.05)
            commands += a.take_commands()
            if (heard := a.mission()) is not None:
                missions.add(heard.mission_id)
            if end is None and commands:
                end = time.monotonic() + WINDOW_S  # the GCS gets through: now watch
                deadline = end + 1.0
        assert {c.action for c in commands} == {"go"}, commands
        assert len(commands) >= 5
        assert missions == {"real"}


def test_access_control_grants_each_member_its_own_keys(tmp_path: Path) -> None:
    members = ["gcs", "agent-1", "agent-12", "agent-0", "agent-01", "agent-251", "observer"]
    configs = make_swarm_certificates(tmp_path / "s", members)
    acl = json.loads(configs["agent-1"].read_text())["access_control"]
    assert acl == json.loads(configs["observer"].read_text())["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    by_name = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert by_name == {m: [m] for m in members}
    ingress_puts = {
        p["subjects"][0]: sorted(
            k
            for r in p["rules"]
            if "ingress" in rules[r]["flows"] and "put" in rules[r]["messages"]
            for k in rules[r]["key_exprs"]
        )
        for p in acl["policies"]
    }
    assert ingress_puts == {
        "gcs": ["meshswarm/*/command", "meshswarm/*/mission"],
        "agent-1": [
            "meshswarm/*/uav/1/diag", "meshswarm/*/uav/1/state", "meshswarm/*/uav/1/vehicle"
        ],
        "agent-12": [
            "meshswarm/*/uav/12/diag", "meshswarm/*/uav/12/state", "meshswarm/*/uav/12/vehicle"
        ],
        "agent-0": [], "agent-01": [], "agent-251": [], "observer": [],
    }  # fmt: skip
    assert member_publications("GCS") == member_publications("agent-x") == ()


@pytest.mark.slow
def test_outsiders_cannot_join(
    tmp_path: Path, swarm: dict[str, Path], listener: tuple[Bus, int]
) -> None:
    a, port = listener
    foreign = make_swarm_certificates(tmp_path / "foreign", ["agent-3"])
    ours, theirs = swarm["agent-1"].parent, foreign["agent-3"].parent
    # An outsider knows our CA's certificate (it is public) and trusts it, but holds another
    # CA's certificate, or none: only the listener's own check can stop these two.
    trusting = write_config(
        tmp_path / "trusting.json5",
        zenoh_tls_config(ours / "ca.pem", theirs / "agent-3.pem", theirs / "agent-3-key.pem"),
    )
    anonymous = write_config(
        tmp_path / "anonymous.json5",
        {"transport": {"link": {"tls": {"root_ca_certificate": str(ours / "ca.pem")}}}},
    )
    with contextlib.ExitStack() as stack:
        member = stack.enter_context(open_bus(2, swarm["agent-2"], connect=port))
        outsiders = [
            stack.enter_context(open_bus(own_id, config, connect=port))
            for own_id, config in ((3, foreign["agent-3"]), (4, trusting), (5, anonymous))
        ]
        exchange(member, a, state(2, 0))  # the member's link is up before the window
        began = time.monotonic()
        heard = heard_during_window(a, [member, *outsiders])
        assert set(heard) == {2}, f"outsiders heard: {sorted(set(heard) - {2})}"
        # The member kept getting through to the end, so the silence above is not a dead bus.
        assert len(heard[2]) >= 5  # not a rate: a loaded machine publishes fewer
        assert max(heard[2]) > began + WINDOW_S - 0.5
        # Refused at the handshake: agent-1 has exactly one peer session, the member's.
        peers = {str(zid) for zid in a.session.info.peers_zid()}
        assert peers == {str(member.session.info.zid())}
        assert all(not list(o.session.info.peers_zid()) for o in outsiders)


@pytest.mark.slow
def test_plain_session_cannot_join_a_tls_listener(
    swarm: dict[str, Path], listener: tuple[Bus, int]
) -> None:
    a, port = listener
    with (
        open_bus(2, swarm["agent-2"], connect=port) as member,
        open_bus(6, None, connect=port) as plain,  # default zenoh config, no certificates
    ):
        exchange(member, a, state(2, 0))
        heard = heard_during_window(a, [member, plain])
        assert set(heard) == {2}
        assert not list(plain.session.info.peers_zid())


@pytest.mark.slow
def test_name_verification_checks_the_dialled_address(tmp_path: Path) -> None:
    # Both members' certificates name only 10.0.0.1, yet the listener is dialled at 127.0.0.1:
    # the one that checks names refuses it, the same certificate without the check gets through.
    # No access control: "m" publishes as two ids, which its certificate would not be allowed to.
    configs = make_swarm_certificates(
        tmp_path / "s", ["l", "m"], hosts=("10.0.0.1",), access_control=False
    )
    tls = json.loads(configs["m"].read_text())["transport"]["link"]["tls"]
    assert tls["verify_name_on_connect"] is True
    lax = write_config(
        tmp_path / "lax.json5",
        {"transport": {"link": {"tls": tls | {"verify_name_on_connect": False}}}},
    )
    port = free_port()
    with (
        open_bus(1, configs["l"], listen=port) as a,
        open_bus(2, lax, connect=port) as lax_member,
        open_bus(3, configs["m"], connect=port) as strict_member,
    ):
        exchange(lax_member, a, state(2, 0))  # its handshake done, however slow the machine
        heard = heard_during_window(a, [lax_member, strict_member])
        assert set(heard) == {2}
    off = make_swarm_certificates(tmp_path / "off", ["m"], verify_name_on_connect=False)
    assert (
        json.loads(off["m"].read_text())["transport"]["link"]["tls"]["verify_name_on_connect"]
        is False
    )


def test_certificate_files(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    members = ["gcs", "agent-1", "agent_2"]
    configs = make_swarm_certificates(out, members, valid_days=30)
    assert set(configs) == set(members)
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for key_file in ["ca-key.pem", *(f"{m}-key.pem" for m in members)]:
        assert stat.S_IMODE((out / key_file).stat().st_mode) == 0o600, key_file
    for member in members:
        cert = x509.load_pem_x509_certificate((out / f"{member}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        key = cert.public_key()
        assert isinstance(key, ec.EllipticCurvePublicKey) and key.curve.name == "secp256r1"
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        assert (cert.not_valid_after_utc - cert.not_valid_before_utc).days in (30, 31)
        tls = json.loads(configs[member].read_text())["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True
        assert tls["listen_certificate"] == tls["connect_certificate"] == str(out / f"{member}.pem")
        for k in PATH_KEYS:
            assert Path(tls[k]).is_absolute() and Path(tls[k]).is_file(), k
    # Another CA's certificate does not pass as ours.
    other = make_swarm_certificates(tmp_path / "other", ["x"])
    foreign = x509.load_pem_x509_certificate((other["x"].parent / "x.pem").read_bytes())
    with pytest.raises((ValueError, TypeError)):
        foreign.verify_directly_issued_by(ca)

    bad_members: tuple[list[str] | str, ...] = (
        ["a", "a"], ["bad name"], ["a/b"], [""], ["x" * 65], ["ca"], [], "agent-1",
        ["ca-key"], ["gcs", "gcs-Key"], ["Agent-1", "agent-1"],  # files that would collide
    )  # fmt: skip
    for bad in bad_members:
        with pytest.raises(ValueError):
            make_swarm_certificates(tmp_path / "bad", bad)
    with pytest.raises(ValueError):
        make_swarm_certificates(tmp_path / "bad", ["a"], hosts=("not a host!",))
    assert not (tmp_path / "bad").exists()  # refused before writing anything
    with pytest.raises(ValueError, match="already holds a swarm CA"):
        make_swarm_certificates(out, ["agent-9"])
    first_ca = (out / "ca.pem").read_bytes()
    make_swarm_certificates(out, members, overwrite=True)
    assert (out / "ca.pem").read_bytes() != first_ca
    assert stat.S_IMODE((out / "ca-key.pem").stat().st_mode) == 0o600


def test_swarm_gcs_certs_writes_a_config_per_member_and_refuses_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pki"
    assert main(["certs", str(out), "--agents", "2", "--member", "observer"]) == EXIT_OK
    printed = capsys.readouterr().out
    for name in ("gcs", "agent-1", "agent-2", "observer"):
        assert (out / f"{name}.json5").is_file() and f"{name}: " in printed
    assert not (out / "agent-3.json5").exists()
    # A second run would replace the CA, orphaning every certificate: refused without --overwrite.
    assert main(["certs", str(out), "--agents", "1"]) == EXIT_BAD_INPUT
    assert "overwrite" in capsys.readouterr().err
    assert main(["certs", str(tmp_path / "x"), "--agents", "-1"]) == EXIT_BAD_INPUT
    assert main(["certs", str(tmp_path / "y"), "--member", "bad name"]) == EXIT_BAD_INPUT
    assert not (tmp_path / "y").exists()  # refused before anything was written
