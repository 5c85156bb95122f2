"""`swarm-gcs router`: a Zenoh router for the swarm's bus, for links where members should not
all talk to each other directly (a ground station's radio, a mesh with a hub). Agents and the
GCS then join as its clients (`--zenoh-mode client --zenoh-connect tls/ROUTER:7447`).

It is a plain Zenoh session opened in router mode: it routes every key and holds no swarm
logic. Secured, it runs with the ``router`` member's file of `swarm-gcs certs`: mutual TLS keeps
non-members off every link, and its access control (`agent.bus.access`) checks each client's
puts against the common name of that client's certificate, so a captured vehicle cannot speak
for another one through it. Clients see only the router's certificate, so their own sections
let the router (member ``router``) forward every member's puts."""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

from agent.bus import BusConfigError, BusSettings, zenoh_config
from agent.bus.session import close_quietly

ROUTER_POLL_S = 0.2
"""How often the running router looks at its stop request."""


def open_router(settings: BusSettings) -> zenoh.Session:
    """A Zenoh session in router mode on `settings` (listen endpoints, config file)."""
    if settings.mode != "router":
        raise BusConfigError(f"a router's session opens in router mode, not {settings.mode!r}")
    if not settings.listen and settings.config_file is None:
        raise BusConfigError("a router needs --zenoh-listen ENDPOINT for its clients to connect to")
    config = zenoh_config(settings)
    try:
        # Routers stamp every forwarded put with a Zenoh timestamp (about 20 bytes a message):
        # the swarm's messages carry their own vehicle times, so on a radio it is pure cost.
        config.insert_json5("timestamping/enabled", "false")
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BusConfigError(f"the router could not open its session: {exc}") from exc


def serve(
    settings: BusSettings,
    stop: threading.Event,
    on_open: Callable[[zenoh.Session], None] | None = None,
) -> None:
    """Route until `stop` is set (the CLI sets it on SIGINT or SIGTERM); `on_open` is told the
    session once it is up."""
    session = open_router(settings)
    try:
        if on_open is not None:
            on_open(session)
        while not stop.wait(ROUTER_POLL_S):
            pass
    finally:
        close_quietly([], session)
