"""Running `sitl-fleet` as a child process: started with its arguments, its vehicles' UDP
addresses read from what it prints, ended by its own pid. The ground station launches its
fleet through this, and the tests do the same.
"""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

_ADDRESS = re.compile(r"^vehicle sysid=(\d+) udp:([\d.]+):(\d+)$")


class FleetProcess:
    """A `sitl-fleet` child process; use as a context manager."""

    def __init__(
        self, args: Sequence[str], startup_timeout_s: float = 15.0, new_session: bool = False
    ) -> None:
        """new_session: start the fleet in its own session, so a Ctrl-C meant for the parent
        does not reach it (the parent then ends it by pid)."""
        self.args = [sys.executable, "-m", "sitl.cli", *args]
        self.startup_timeout_s = startup_timeout_s
        self.new_session = new_session
        self.addresses: dict[int, tuple[str, int]] = {}
        self.proc: subprocess.Popen[str] | None = None
        self.output: list[str] = []
        """Lines the fleet printed on stdout (filled by a reader thread)."""
        self._stderr: list[str] = []

    def __enter__(self) -> FleetProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        n = _count_vehicles(self.args)
        self.proc = subprocess.Popen(
            self.args,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=self.new_session,
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, args=(self.proc, lines), daemon=True).start()
        # stderr is drained too, so a chatty fleet never blocks on a full pipe.
        threading.Thread(target=self._pump_stderr, args=(self.proc,), daemon=True).start()
        try:
            self._read_addresses(lines, n)
        except BaseException:  # e.g. Ctrl-C while waiting: no fleet may outlive its parent
            self._kill_and_collect()
            raise

    def _read_addresses(self, lines: queue.Queue[str], n: int) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        while len(self.addresses) < n:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                line = ""
            if not line:
                err = self._kill_and_collect()
                raise RuntimeError(f"sitl-fleet did not start: {err.strip()}")
            match = _ADDRESS.match(line.strip())
            if match:
                self.addresses[int(match[1])] = (match[2], int(match[3]))

    def _pump(self, proc: subprocess.Popen[str], lines: queue.Queue[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.output.append(line)
            lines.put(line)
        lines.put("")

    def _pump_stderr(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            self._stderr.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def _kill_and_collect(self) -> str:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        return self.stderr

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Signal the fleet by its pid and wait; kills it if it does not exit in time."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=timeout_s)
        return int(self.proc.returncode)


def _count_vehicles(args: Sequence[str]) -> int:
    args = list(args)
    for i, arg in enumerate(args):
        if arg == "--n" and i + 1 < len(args):
            return int(args[i + 1])
        if arg.startswith("--n="):
            return int(arg.split("=", 1)[1])
    return 1
