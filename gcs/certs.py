"""Certificates for bus authentication: a swarm CA and one certificate per member, so Zenoh's
mutual TLS lets onto the bus only the holders of a key the swarm's CA signed.

`make_swarm_certificates` writes, into one directory:

- ``ca.pem`` and ``ca-key.pem``: the swarm's CA (EC P-256, CA=True). Keep ``ca-key.pem`` off the
  vehicles: whoever holds it can mint members.
- ``<member>.pem`` and ``<member>-key.pem`` per member: EC P-256, CA=False, signed by the CA,
  extended key usage serverAuth and clientAuth (in peer mode every member both listens and
  connects), subject alternative names from ``hosts``.
- ``<member>.json5``: the TLS part of that member's Zenoh configuration (absolute paths), to pass
  as the bus's config file (``BusSettings(config_file=...)`` or the agents' ``--zenoh-config``)
  with ``tls/HOST:PORT`` endpoints, and (unless ``access_control=False``) its access control.

Access control (`zenoh_access_control`, Zenoh's ``access_control`` section): mTLS proves only
that a peer is a member; the ACL adds what each member may publish. Every member's session
checks what comes in from each remote peer against the common name of that peer's certificate
(the member name, ``cert_common_names`` subjects), deny by default:

- from ``gcs``: puts on ``meshswarm/*/mission`` and ``meshswarm/*/command``;
- from ``agent-<k>`` (k a wire agent id, 1..250, written without leading zeros): puts on
  ``meshswarm/*/uav/<k>/state`` and ``meshswarm/*/uav/<k>/diag`` only, so a captured vehicle's
  certificate can neither speak for another vehicle nor command the swarm;
- from anyone else (observers, recorders, ``agent-0``, ``GCS``, ...): no puts at all;
- from every member: subscriptions (``declare_subscriber`` on anything), so data is routed to
  them;
- deletes, queries, queryables, replies and liveliness from remote peers: refused (the bus uses
  none of them); a peer whose name is not a member of this swarm gets nothing either way.

The session's own outgoing traffic (``egress``, every message kind, to every member) is allowed
explicitly: with deny by default, Zenoh's ACL would otherwise also stop the session's own puts and
the declarations of its own subscriptions, so it would neither send nor receive.

Limits: the ACL is enforced by each receiving peer on its own links, so a member's own process can
still publish what its certificate allows (a captured agent-3 can still lie about vehicle 3), and
a peer running without this section accepts anything from members. A put the ACL refuses is
dropped inside Zenoh: the bus's filter never sees it, so it is not counted in `Bus.rejected`.
``*`` stands for the swarm name, which is not restricted: a member may publish its keys under any
swarm name (one CA's certificates can serve several swarms). The rules follow `agent.wire`'s key
layout. Only peer-to-peer links were tested: through a zenohd router (client mode) a member sees
the router's certificate, not the publisher's, so the section would have to be on the router.
The section is fixed at session start: a member added later needs new configurations for all.

Private keys are written with mode 0o600 (created so, never readable by others in between).
Everything is built in memory first (`_issue`), so a refused argument writes nothing.

`make_vehicle_keys` writes the other secret of a swarm, one per vehicle: ``vehicle-<k>.key``,
the MAVLink 2 signing key shared by vehicle k's autopilot and its agent (32 random bytes as 64
hex digits and a newline, mode 0o600), for ``swarm-agent --signing-key`` and ``sitl-fleet
--signing-key-dir``; on ArduPilot, set the same key with MAVProxy's ``signing setup`` (over a
link you trust: the key travels in clear) or a SETUP_SIGNING message.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import secrets
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agent.bus.access import zenoh_access_control
from agent.mavlink.codec import VEHICLE_KEY_FILE

__all__ = [
    "CA_CERT",
    "CA_KEY",
    "MEMBER_NAME",
    "VERIFY_NAME_ON_CONNECT",
    "make_swarm_certificates",
    "make_vehicle_keys",
    "zenoh_tls_config",
]

CA_CERT = "ca.pem"
CA_KEY = "ca-key.pem"
MEMBER_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""What a member name may be (it becomes part of file names)."""
_RESERVED = frozenset({"ca"})
"""Names whose files would collide with the CA's (``ca.pem``, ``ca-key.pem``)."""
_DNS_NAME = re.compile(r"(?=.{1,253}\Z)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?")  # fmt: skip
_CLOCK_SKEW = dt.timedelta(minutes=10)
"""Certificates are valid from a little before now: vehicles' clocks disagree."""
_ORGANISATION = "meshswarm"
VERIFY_NAME_ON_CONNECT = True
"""Default of Zenoh's ``transport/link/tls/verify_name_on_connect`` in the written configs.

On: the member that connects also checks that the listener's certificate names the address it
dialled (``tls/127.0.0.1:PORT`` must find the IPAddress SAN 127.0.0.1, a DNS name a DNSName).
Zenoh 1.10 (rustls) does match IP literals against IPAddress SANs (tests/test_bus_tls.py), so
addressing peers by IP works, provided ``hosts`` lists every address members are reached at.
Who may join is proven by the CA's signature, checked both ways (mTLS); the name check adds
that a connection goes to the address intended. If the swarm's addresses are not known when
the certificates are made (DHCP, mesh radios), pass ``verify_name_on_connect=False``: every
member's certificate carries the same ``hosts`` anyway, so the CA signature is what keeps
outsiders off either way.
"""


@dataclass(frozen=True)
class _Issued:
    """One key pair and its certificate, PEM-encoded."""

    key_pem: bytes
    cert_pem: bytes


def _check_members(members: Sequence[str]) -> list[str]:
    if isinstance(members, str):  # a lone name would be taken as a sequence of letters
        raise ValueError(f"members must be a sequence of names, got the string {members!r}")
    names = list(members)
    if not names:
        raise ValueError("no members given: name at least one (e.g. gcs, agent-1)")
    seen: set[str] = set()
    for name in names:
        if not isinstance(name, str) or MEMBER_NAME.fullmatch(name) is None:
            raise ValueError(f"member name {name!r} must be 1 to 64 letters, digits, '_' or '-'")
        if name.lower() in _RESERVED:
            raise ValueError(f"member name {name!r} is reserved (its files would be the CA's)")
        if name.lower().endswith("-key"):
            # <m>-key.pem is member m's private key: a member "m-key" would write its
            # certificate over it (and "ca-key" over the CA's key).
            raise ValueError(f"member name {name!r} must not end in '-key'")
        if name.lower() in seen:  # case-insensitive file systems would merge them
            raise ValueError(f"member name {name!r} given more than once")
        seen.add(name.lower())
    return names


def _subject_alt_names(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    if isinstance(hosts, str):
        raise ValueError(f"hosts must be a sequence of names or addresses, got {hosts!r}")
    entries: list[x509.GeneralName] = []
    for host in hosts:
        if not isinstance(host, str) or not host:
            raise ValueError(f"host {host!r} must be a DNS name or an IP address")
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(host)))
            continue
        except ValueError:
            pass
        if _DNS_NAME.fullmatch(host) is None:
            raise ValueError(f"host {host!r} is neither an IP address nor a DNS name")
        entries.append(x509.DNSName(host.rstrip(".")))
    if not entries:
        raise ValueError("hosts is empty: give at least one DNS name or IP address")
    return x509.SubjectAlternativeName(entries)


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, _ORGANISATION),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _key_usage(*, sign_certificates: bool) -> x509.KeyUsage:
    """A CA signs certificates (and CRLs); a member signs its TLS handshakes (ECDSA)."""
    return x509.KeyUsage(
        digital_signature=not sign_certificates,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=sign_certificates,
        crl_sign=sign_certificates,
        encipher_only=False,
        decipher_only=False,
    )


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _issue(
    members: Sequence[str], valid_days: int, hosts: Sequence[str], now: dt.datetime
) -> tuple[_Issued, dict[str, _Issued]]:
    """A fresh CA and a certificate for each member, all in memory."""
    not_before, not_after = now - _CLOCK_SKEW, now + dt.timedelta(days=valid_days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    # A distinct name per CA: a peer holding another swarm's CA is then told "unknown issuer"
    # rather than "bad signature" (same issuer name, other key), which reads less like a bug.
    ca_name = _name(f"meshswarm swarm CA {secrets.token_hex(4)}")
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(sign_certificates=True), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    san = _subject_alt_names(hosts)
    issued: dict[str, _Issued] = {}
    for member in members:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(member))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(sign_certificates=False), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(san, critical=False)
            .add_extension(
                x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False
            )
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        issued[member] = _Issued(_key_pem(key), cert.public_bytes(serialization.Encoding.PEM))
    ca = _Issued(_key_pem(ca_key), ca_cert.public_bytes(serialization.Encoding.PEM))
    return ca, issued


def zenoh_tls_config(
    ca_cert: Path, cert: Path, key: Path, *, verify_name_on_connect: bool = VERIFY_NAME_ON_CONNECT
) -> dict[str, object]:
    """The TLS part of a Zenoh configuration: this member's key and certificate for both the
    links it listens on and those it opens, the CA to check peers against, mTLS on."""
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": str(ca_cert),
                    "listen_private_key": str(key),
                    "listen_certificate": str(cert),
                    "connect_private_key": str(key),
                    "connect_certificate": str(cert),
                    "enable_mtls": True,
                    "verify_name_on_connect": verify_name_on_connect,
                }
            }
        }
    }


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write `data` to `path` with exactly `mode`: into a temporary file created with that mode
    in the same directory, then renamed over `path`, so no reader sees it partial or looser."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)  # mkstemp makes 0o600; public files get wider
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def make_swarm_certificates(
    out_dir: Path,
    members: Sequence[str],
    *,
    valid_days: int = 365,
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    overwrite: bool = False,
    verify_name_on_connect: bool = VERIFY_NAME_ON_CONNECT,
    access_control: bool = True,
) -> dict[str, Path]:
    """A new swarm CA and, for each member, a key, a certificate signed by the CA and a Zenoh
    JSON5 configuration file (see the module's docstring), written into `out_dir` (created if
    missing). Returns {member: path of its .json5}.

    Member names: 1 to 64 of ``[A-Za-z0-9_-]``, unique, not ``ca``. `hosts` become the members'
    subject alternative names (IP addresses as IPAddress entries, others as DNSName). Refuses
    (ValueError, nothing written) if `out_dir` already holds a CA or any file it would write,
    unless `overwrite`; a new CA makes certificates from an older one useless against it.
    `verify_name_on_connect`: see `VERIFY_NAME_ON_CONNECT`. `access_control`: add to every
    configuration the section `zenoh_access_control` makes (who may publish what); off, any
    member may publish on any key.
    """
    names = _check_members(members)
    if isinstance(valid_days, bool) or not isinstance(valid_days, int) or valid_days < 1:
        raise ValueError(f"valid_days must be a whole number of days >= 1, got {valid_days!r}")
    out_dir = Path(out_dir).resolve()
    ca_cert, ca_key = out_dir / CA_CERT, out_dir / CA_KEY
    files = [ca_cert, ca_key]
    for name in names:
        files += [out_dir / f"{name}.pem", out_dir / f"{name}-key.pem", out_dir / f"{name}.json5"]
    if not overwrite:
        if ca_cert.exists() or ca_key.exists():
            raise ValueError(
                f"{out_dir} already holds a swarm CA; pass overwrite=True to replace it"
            )
        existing = [str(p) for p in files if p.exists()]
        if existing:
            raise ValueError(f"would overwrite {', '.join(existing)}; pass overwrite=True")
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a directory")
    ca, issued = _issue(names, valid_days, hosts, dt.datetime.now(dt.UTC))
    acl = zenoh_access_control(names) if access_control else {}

    out_dir.mkdir(parents=True, exist_ok=True)
    _write(ca_key, ca.key_pem, 0o600)
    _write(ca_cert, ca.cert_pem, 0o644)
    configs: dict[str, Path] = {}
    for name in names:
        cert, key = out_dir / f"{name}.pem", out_dir / f"{name}-key.pem"
        _write(key, issued[name].key_pem, 0o600)
        _write(cert, issued[name].cert_pem, 0o644)
        config = out_dir / f"{name}.json5"
        tls = zenoh_tls_config(ca_cert, cert, key, verify_name_on_connect=verify_name_on_connect)
        text = json.dumps(tls | acl, indent=2) + "\n"
        _write(config, text.encode(), 0o644)
        configs[name] = config
    return configs


def make_vehicle_keys(
    out_dir: Path, vehicles: int | Sequence[int], *, overwrite: bool = False
) -> dict[int, Path]:
    """A fresh MAVLink 2 signing key for each vehicle (1..`vehicles`, or the system ids
    given), written as ``out_dir/vehicle-<k>.key`` (see the module's docstring; `out_dir` is
    created, mode 0o700, if missing). Refuses (ValueError, nothing written) to replace an
    existing key file unless `overwrite`: the vehicle's autopilot would still hold the old one.
    Returns {k: path}."""
    if isinstance(vehicles, bool):
        raise ValueError(f"vehicles must be a count or system ids, got {vehicles!r}")
    ids = list(range(1, vehicles + 1)) if isinstance(vehicles, int) else list(vehicles)
    if not ids or any(isinstance(k, bool) or not 1 <= k <= 255 for k in ids):
        raise ValueError(f"vehicle system ids must lie within 1..255, got {vehicles!r}")
    if len(set(ids)) != len(ids):
        raise ValueError("a vehicle system id given twice")
    out_dir = Path(out_dir).resolve()
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a directory")
    paths = {k: out_dir / VEHICLE_KEY_FILE.format(k) for k in ids}
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing and not overwrite:
        raise ValueError(f"would overwrite {', '.join(existing)}; pass overwrite=True")
    out_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    for path in paths.values():
        _write(path, (secrets.token_hex(32) + "\n").encode("ascii"), 0o600)
    return paths
