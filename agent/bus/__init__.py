"""The one bus adapter of the project (Zenoh, the ADS-B surrogate): the versioned wire schema
(`wire`), how to join (`settings`), admission of payloads (`filters`), the session (`session`)
and who may publish what (`access`). The agent, the ground station and the tests reach Zenoh
only through it."""

from agent.bus.filters import RateLimitedWarner, StateFilter
from agent.bus.session import MAX_QUEUED, Bus, DiagSubscription
from agent.bus.settings import (
    BusConfigError,
    BusSettings,
    add_bus_flags,
    parse_endpoints,
    settings_from_args,
    settings_from_flags,
    zenoh_config,
)

__all__ = [
    "MAX_QUEUED",
    "Bus",
    "BusConfigError",
    "BusSettings",
    "DiagSubscription",
    "RateLimitedWarner",
    "StateFilter",
    "add_bus_flags",
    "parse_endpoints",
    "settings_from_args",
    "settings_from_flags",
    "zenoh_config",
]
