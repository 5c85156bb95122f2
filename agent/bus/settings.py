"""How a member joins the Zenoh network: mode, endpoints, an optional JSON5 file (TLS, access
control), checked before a session is opened. Explicit endpoints switch multicast scouting off."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

ZenohMode = Literal["peer", "client", "router"]
"""A member is a peer or a client; only `swarm-gcs router` opens a session as a router."""
CLIENT_CONNECT_TIMEOUT_S = 60.0
"""Zenoh's client gives up on its router at once if the first dial fails; over a lossy radio
link the first handshakes are lost (the lab at 30 % loss: 4 of 10 agents exited so), and a
vehicle's companion computer may boot before the ground station's router."""


class BusConfigError(ValueError):
    """The bus settings were refused; the message says which and why."""


@dataclass(frozen=True)
class BusSettings:
    """How to join the Zenoh network."""

    mode: ZenohMode | None = "peer"
    """peer: talk to other peers directly (one machine, no router); client: through a router;
    None: as the config file says (peer without one)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    connect: tuple[str, ...] = ()
    """Endpoints (peers or a zenohd router) to connect to."""
    config_file: Path | None = None
    """A Zenoh JSON5 configuration file, read first; the fields above then override it."""
    client_connect_timeout_s: float = CLIENT_CONNECT_TIMEOUT_S
    """How long a client keeps dialling its router when its session opens (unless the config
    file says `connect/timeout_ms`)."""

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router", None):
            raise BusConfigError(f"zenoh mode must be peer, client or router, got {self.mode!r}")
        if not (math.isfinite(self.client_connect_timeout_s) and self.client_connect_timeout_s > 0):
            raise BusConfigError("the client's connect timeout must be a positive number of s")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise BusConfigError("client mode needs --zenoh-connect ENDPOINT (a zenohd router)")
        for endpoint in (*self.listen, *self.connect):
            proto, sep, address = endpoint.partition("/")
            if not sep or not proto or not address:
                raise BusConfigError(f"zenoh endpoint {endpoint!r} must look like tcp/HOST:PORT")


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The session configuration: file (if any), then mode and endpoints. Explicit endpoints
    switch multicast scouting and gossip off, so tests and fielded swarms join only whom they
    are told."""
    try:
        config = (
            zenoh.Config.from_file(str(settings.config_file))
            if settings.config_file is not None
            else zenoh.Config()
        )
        if settings.mode is not None or settings.config_file is None:
            config.insert_json5("mode", json.dumps(settings.mode or "peer"))
        if settings.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        if settings.mode == "client" and config.get_json("connect/timeout_ms") == "null":
            # Dial again until the timeout, then fail with a clear error (exit_on_failure).
            timeout_ms = round(settings.client_connect_timeout_s * 1000)
            config.insert_json5("connect/timeout_ms", str(timeout_ms))
            config.insert_json5("connect/exit_on_failure", "true")
        if settings.listen or settings.connect:
            config.insert_json5("scouting/multicast/enabled", "false")
            # Nor does anyone gossip others' locators: every link is configured, and gossip's
            # autoconnect races the configured dial after an outage near the lease time (the
            # lab: a bus cut of 10 s left a pair of five peers deaf to each other for good).
            config.insert_json5("scouting/gossip/enabled", "false")
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise BusConfigError(f"zenoh configuration refused: {exc}") from exc
    return config


def parse_endpoints(values: Sequence[str] | None) -> tuple[str, ...]:
    """Flatten repeated or comma-separated endpoint flags."""
    out: list[str] = []
    for value in values or ():
        out.extend(v.strip() for v in value.split(",") if v.strip())
    return tuple(out)


def add_bus_flags(parser: argparse.ArgumentParser, *, with_mode: bool = True) -> None:
    """The --zenoh-* flags of every program that joins the bus (agent, GCS; the router, which
    has no mode to choose, without --zenoh-mode)."""
    if with_mode:
        parser.add_argument(
            "--zenoh-mode", choices=("peer", "client"), default=None,
            help="peer (the default unless --zenoh-config says otherwise; no router needed) or "
            "client through a router (swarm-gcs router)",
        )  # fmt: skip
    parser.add_argument(
        "--zenoh-connect", action="append", metavar="EP", help="endpoint to connect to, "
        "e.g. tcp/10.0.0.2:7447 (repeatable); explicit endpoints turn multicast scouting off",
    )  # fmt: skip
    parser.add_argument(
        "--zenoh-listen", action="append", metavar="EP", help="endpoint to listen on (repeatable)"
    )
    parser.add_argument(
        "--zenoh-connect-timeout", type=float, default=CLIENT_CONNECT_TIMEOUT_S, metavar="S",
        help="in client mode, how long to keep dialling the router at start before giving up "
        f"(default {CLIENT_CONNECT_TIMEOUT_S:g} s)",
    )  # fmt: skip
    parser.add_argument(
        "--zenoh-config", type=Path, default=None,
        help="Zenoh JSON5 config file, e.g. the member's file from swarm-gcs certs (TLS, access "
        "control); the flags above override it",
    )  # fmt: skip


def settings_from_args(args: argparse.Namespace) -> BusSettings:
    """BusSettings from the flags `add_bus_flags` added; BusConfigError if they are refused."""
    if args.zenoh_config is not None and not Path(args.zenoh_config).is_file():
        raise BusConfigError(f"--zenoh-config {args.zenoh_config}: no such file")
    settings = settings_from_flags(
        getattr(args, "zenoh_mode", "router"), args.zenoh_listen, args.zenoh_connect,
        args.zenoh_config,
    )  # fmt: skip
    return dataclasses.replace(settings, client_connect_timeout_s=args.zenoh_connect_timeout)


def settings_from_flags(
    mode: str | None, listen: Sequence[str] | None, connect: Sequence[str] | None, config: Any
) -> BusSettings:
    if mode is None and not config:
        mode = "peer"
    return BusSettings(
        mode=mode,  # type: ignore[arg-type]  # checked in __post_init__
        listen=parse_endpoints(listen),
        connect=parse_endpoints(connect),
        config_file=Path(config) if config else None,
    )
