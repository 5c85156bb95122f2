"""The bus faults of a live run (cut_bus, impair_bus, partition_bus) handed to whoever owns the
network: `swarm-gcs run --network-hook CMD`. The GCS owns no radio link; a network emulator, a
lab or a mesh radio's management interface does. At each such fault's begin and end the GCS runs

    CMD begin|end FAULT_JSON

where FAULT_JSON is `fault_json(index, fault)`: the fault's index in the run's schedule (so the
hook can name what it adds and take exactly that away again) and its fields. The hook's exit
status says whether it was injected: non-zero, or no answer within HOOK_TIMEOUT_S, is an
error event of the run (the fault is recorded as not injected), never the GCS's crash, and the
GCS's loop never waits for it. At the run's end every bus fault still in force is ended, and
the GCS waits (bounded) for those hooks, so the network is left as it was found.
"""

from __future__ import annotations

import json
import logging
import shlex
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from agent.faults import Fault
from agent.guidance.params import ConfigError

log = logging.getLogger(__name__)

HOOK_TIMEOUT_S = 10.0
"""Wall seconds a hook may take before it is killed and its fault reported not injected."""
STDERR_TAIL = 300
"""Characters of a failed hook's standard error quoted in the run's event."""


def fault_json(index: int, fault: Fault) -> str:
    """What the hook is told of a fault (one line of JSON)."""
    return json.dumps(
        {
            "index": index, "kind": fault.kind, "ids": list(fault.ids),
            "loss_probability": fault.loss_probability, "latency_s": fault.latency_s,
            "groups": [list(g) for g in fault.groups], "duration_s": fault.duration_s,
        },
        separators=(",", ":"),
    )  # fmt: skip


def parse_hook(command: str) -> list[str]:
    """The hook's argv from its command line (shell words, no shell run); ConfigError if it
    has none."""
    try:
        argv = shlex.split(command)
    except ValueError as exc:  # an unclosed quote
        raise ConfigError(f"--network-hook: {exc}") from None
    if not argv:
        raise ConfigError("--network-hook: an empty command")
    return argv


@dataclass
class _Call:
    what: str
    process: subprocess.Popen[bytes]
    started: float


@dataclass
class NetworkHook:
    """Runs the hook without blocking the run's loop; `poll` reports each call's failure."""

    argv: Sequence[str]
    clock: Callable[[], float] = time.monotonic
    timeout_s: float = HOOK_TIMEOUT_S
    _calls: list[_Call] = field(default_factory=list)

    def start(self, index: int, fault: Fault, begin: bool) -> None:
        """Start the hook for this change (raises OSError if it cannot even start)."""
        phase = "begin" if begin else "end"
        process = subprocess.Popen(
            [*self.argv, phase, fault_json(index, fault)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        self._calls.append(_Call(f"{phase} {fault.describe()}", process, self.clock()))

    def poll(self) -> list[str]:
        """Failures of the calls that ended (or timed out) since the last poll."""
        failures: list[str] = []
        pending: list[_Call] = []
        for call in self._calls:
            code = call.process.poll()
            if code is None and self.clock() - call.started < self.timeout_s:
                pending.append(call)
                continue
            if code is None:
                call.process.kill()
                call.process.wait()
                failures.append(f"network hook for {call.what}: no answer in {self.timeout_s:g} s")
            elif code != 0:
                failures.append(f"network hook for {call.what}: exit {code}: {_tail(call)}")
            else:
                _tail(call)  # closes its pipe
        self._calls = pending
        return failures

    def wait(self) -> list[str]:
        """Let every call end (each within its timeout); their failures."""
        failures: list[str] = []
        while self._calls:
            failures += self.poll()
            time.sleep(0.02)
        return failures


def _tail(call: _Call) -> str:
    """The end of an ended call's standard error (its pipe closed)."""
    stream = call.process.stderr
    if stream is None:
        return "(nothing on stderr)"
    with stream:
        text = stream.read().decode(errors="replace").strip()
    return text[-STDERR_TAIL:] or "(nothing on stderr)"
