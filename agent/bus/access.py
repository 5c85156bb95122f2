"""Who may publish what on the bus, derived from the wire schema's keys: Zenoh's
``access_control`` section for a swarm whose members are recognised by the common names of
their certificates (`gcs.certs` makes them). The GCS alone publishes the mission and commands;
``agent-<k>`` only agent k's state and diagnostics; the ``router`` forwards what its clients
published (after checking each against its client's certificate); any other member only
subscribes."""

from __future__ import annotations

import re
from collections.abc import Sequence

from agent.bus import wire

GCS_MEMBER = "gcs"
"""The member whose certificate may publish the mission and commands."""
ROUTER_MEMBER = "router"
"""The member whose certificate a `swarm-gcs router` holds. Its clients see only the router's
certificate on their link, so they take every member's puts from it; the router's own section
checked each put against the certificate of the client it came from."""
_AGENT_MEMBER = re.compile(r"agent-([1-9][0-9]{0,2})")
"""``agent-<k>``: the member that may publish agent k's state and diagnostics."""
_ANY_SWARM = "*"
"""One key-expression chunk: any swarm name."""
_ACL_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)  # fmt: skip
"""Every message kind Zenoh 1.10's access control knows."""


def agent_member(agent_id: int) -> str:
    """The member name of agent `agent_id`'s certificate (what `member_publications` reads)."""
    return f"agent-{agent_id}"


def member_publications(member: str) -> tuple[str, ...]:
    """The key expressions a member's certificate may publish on (see the module's docstring)."""
    if member == GCS_MEMBER:
        return (wire.mission_key(_ANY_SWARM), wire.command_key(_ANY_SWARM))
    if member == ROUTER_MEMBER:
        # Every key of a swarm: the mission key's parent, and all below it.
        return (wire.mission_key(_ANY_SWARM).rsplit("/", 1)[0] + "/**",)
    match = _AGENT_MEMBER.fullmatch(member)
    if match is not None and wire.MIN_AGENT_ID <= int(match[1]) <= wire.MAX_AGENT_ID:
        agent_id = int(match[1])
        return (
            wire.state_key(_ANY_SWARM, agent_id),
            wire.diag_key(_ANY_SWARM, agent_id),
            wire.vehicle_key(_ANY_SWARM, agent_id),
        )
    return ()


def zenoh_access_control(members: Sequence[str]) -> dict[str, object]:
    """Zenoh's ``access_control`` section for a swarm of `members` (the same for every member):
    deny by default; to each member, egress of everything and ingress of its subscriptions and
    of the puts `member_publications` lists, recognised by its certificate's common name."""
    names = list(members)
    rules: list[dict[str, object]] = [
        {"id": "egress", "messages": list(_ACL_MESSAGES), "flows": ["egress"],
         "permission": "allow", "key_exprs": ["**"]},
        {"id": "subscribe", "messages": ["declare_subscriber"], "flows": ["ingress"],
         "permission": "allow", "key_exprs": ["**"]},
    ]  # fmt: skip
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for name in names:
        granted = ["egress", "subscribe"]
        keys = member_publications(name)
        if keys:
            rules.append(
                {"id": f"publish:{name}", "messages": ["put"], "flows": ["ingress"],
                 "permission": "allow", "key_exprs": list(keys)}
            )  # fmt: skip
            granted.append(f"publish:{name}")
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "subjects": [name], "rules": granted})
    return {
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    }
