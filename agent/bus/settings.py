"""How a member joins the Zenoh network: mode, endpoints, an optional JSON5 file (TLS, access
control), checked before a session is opened. Explicit endpoints switch multicast scouting off."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

ZenohMode = Literal["peer", "client"]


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

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", None):
            raise BusConfigError(f"zenoh mode must be peer or client, got {self.mode!r}")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise BusConfigError("client mode needs --zenoh-connect ENDPOINT (a zenohd router)")
        for endpoint in (*self.listen, *self.connect):
            proto, sep, address = endpoint.partition("/")
            if not sep or not proto or not address:
                raise BusConfigError(f"zenoh endpoint {endpoint!r} must look like tcp/HOST:PORT")


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The session configuration: file (if any), then mode and endpoints. Explicit endpoints
    switch multicast scouting off, so tests and fielded swarms join only whom they are told."""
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
        if settings.listen or settings.connect:
            config.insert_json5("scouting/multicast/enabled", "false")
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise BusConfigError(f"zenoh configuration refused: {exc}") from exc
    return config


def parse_endpoints(values: Sequence[str] | None) -> tuple[str, ...]:
    """Flatten repeated or comma-separated endpoint flags."""
    out: list[str] = []
    for value in values or ():
        out.extend(v.strip() for v in value.split(",") if v.strip())
    return tuple(out)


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
