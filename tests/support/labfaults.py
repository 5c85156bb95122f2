"""The network lab's network hook (`swarm-gcs run --network-hook`, `gcs.live.nethook`): injects
a live run's bus faults on the lab's links, as a mesh radio network's owner would.

    python -m tests.support.labfaults --lab LAB.json begin|end FAULT_JSON

LAB.json (written by `tests.support.labswarm.LabSwarm`) names the switch's namespace, each
vehicle's bridge port and the delay relays each vehicle's bus links cross. Like the simulator's
twin (`gcs.faults_sim`), a fault strikes the paths between vehicles only; the ground station's
link stays as it was (it watches the swarm on its own radio):
- cut_bus: every packet between a named vehicle's port and another vehicle's is dropped on the
  bridge, both ways;
- impair_bus: the same packets dropped at random with the fault's loss share (nftables
  `numgen random`, as the lab's link loss), and the vehicle's delay relays set to its latency
  (LabSwarm put a relay at 0 ms on every bus connection of such a vehicle: one crossing per
  path, so +latency one way; between two vehicles impaired alike it is crossed twice);
- partition_bus: every packet between two of its groups' ports dropped.
Each fault's rules are a chain of their own, `bridge labfaults f<index>`, added at its begin and
deleted at its end, so faults overlap and end independently. Exit 0 once applied; exit 1 with
the reason on stderr otherwise (the GCS records it as not injected).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from tests.support.netlab import _cmd, _in_netns, _run, _write_settings

TABLE = "bridge labfaults"


def _ports(lab: dict[str, Any], ids: Iterable[int]) -> list[str]:
    try:
        return [str(lab["vehicle_ports"][str(k)]) for k in ids]
    except KeyError as exc:
        raise ValueError(f"vehicle {exc} is not in the lab") from None


def _drops(ours: Sequence[str], theirs: Sequence[str], verdict: str) -> list[str]:
    """Rule bodies matching every packet between a port of `ours` and one of `theirs`."""
    if not ours or not theirs:
        return []
    mine, others = ", ".join(f'"{p}"' for p in ours), ", ".join(f'"{p}"' for p in theirs)
    return [
        f"iifname {{ {mine} }} oifname {{ {others} }} {verdict}",
        f"iifname {{ {others} }} oifname {{ {mine} }} {verdict}",
    ]


def fault_rules(lab: dict[str, Any], fault: dict[str, Any]) -> list[str]:
    """The rule bodies of one bus fault's chain."""
    kind = fault["kind"]
    every = [int(k) for k in lab["vehicle_ports"]]
    if kind == "partition_bus":
        groups = [_ports(lab, g) for g in fault["groups"]]
        rules: list[str] = []
        for a, ours in enumerate(groups):
            for theirs in groups[a + 1 :]:
                rules += _drops(ours, theirs, "drop")
        return rules
    named = [int(k) for k in fault["ids"]]
    ours, theirs = _ports(lab, named), _ports(lab, [k for k in every if k not in named])
    if kind == "cut_bus":
        # Between two named vehicles too: each one's link to every other vehicle is cut.
        return _drops(ours, theirs, "drop") + _drops(ours, ours, "drop")
    if kind == "impair_bus":
        share = fault.get("loss_probability") or 0.0
        if share <= 0.0:
            return []
        verdict = f"numgen random mod 10000 < {round(share * 10000)} drop"
        return _drops(ours, theirs, verdict) + _drops(ours, ours, verdict)
    raise ValueError(f"{kind} is not a bus fault")


def _apply_chain(lab: dict[str, Any], chain: str, rules: list[str]) -> None:
    lines = [
        f"add table {TABLE}",
        f"add chain {TABLE} {chain} {{ type filter hook forward priority -10; policy accept; }}",
        f"flush chain {TABLE} {chain}",
        *(f"add rule {TABLE} {chain} ether type ip {body}" for body in rules),
    ]
    _run(_in_netns(lab["switch"], [_cmd("nft"), "-f", "-"]), input="\n".join(lines) + "\n")


def _delete_chain(lab: dict[str, Any], chain: str) -> None:
    # Added and deleted at once: an end without its begin (it failed) leaves nothing to undo.
    lines = [f"add table {TABLE}", f"add chain {TABLE} {chain}", f"delete chain {TABLE} {chain}"]
    _run(_in_netns(lab["switch"], [_cmd("nft"), "-f", "-"]), input="\n".join(lines) + "\n")


def _set_latency(lab: dict[str, Any], ids: Iterable[int], latency_s: float) -> None:
    for k in ids:
        relays = lab.get("relays", {}).get(str(k))
        if not relays:
            raise ValueError(
                f"vehicle {k}'s bus links cross no delay relay (LabSwarm places them for the "
                "vehicles an impair_bus with latency_s names)"
            )
        for relay in relays:
            _write_settings(Path(relay["settings"]), latency_s * 1000.0, 0.0)
            os.kill(int(relay["pid"]), signal.SIGHUP)


def apply(lab: dict[str, Any], phase: str, fault: dict[str, Any]) -> None:
    chain = f"f{int(fault['index'])}"
    if phase == "begin":
        _apply_chain(lab, chain, fault_rules(lab, fault))
    else:
        _delete_chain(lab, chain)
    if fault["kind"] == "impair_bus" and fault.get("latency_s"):
        _set_latency(lab, fault["ids"], float(fault["latency_s"]) if phase == "begin" else 0.0)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lab", required=True, help="the lab's map (LabSwarm writes it)")
    parser.add_argument("phase", choices=["begin", "end"])
    parser.add_argument("fault", help="the fault as gcs.live.nethook.fault_json writes it")
    args = parser.parse_args(argv)
    try:
        lab = json.loads(Path(args.lab).read_text())
        apply(lab, args.phase, json.loads(args.fault))
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        print(f"labfaults: {args.phase} failed: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
